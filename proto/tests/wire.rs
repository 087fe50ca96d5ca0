//! Every message round-trips through its encoding (randomized, seeded), and every way a
//! message can be wrong is a decode error, never a wrong value.

use aerotouch_proto::message::*;
use aerotouch_proto::mode::{FdSource, Trip};
use aerotouch_proto::wire::{
    decode, encode, DecodeError, Envelope, FrameHeader, Kind, Sender, SeqTracker, FRAME_HEADER_BYTES,
    MAX_MESSAGE_BYTES, SCHEMA_VERSION,
};
use aerotouch_proto::{ForceProfile, Mode, ModeCommand, TransitionReason};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Debug;

/// A seeded generator: the same cases every run.
struct Gen(u64);

impl Gen {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z ^ (z >> 31)
    }

    /// Any finite f64: ordinary values, extremes, subnormals, signed zeros.
    fn f64(&mut self) -> f64 {
        match self.next() % 8 {
            0 => 0.0,
            1 => -0.0,
            2 => f64::MAX * if self.next() % 2 == 0 { 1.0 } else { -1.0 },
            3 => f64::MIN_POSITIVE / 8.0,
            _ => loop {
                let v = f64::from_bits(self.next());
                if v.is_finite() {
                    break v;
                }
            },
        }
    }

    fn small(&mut self) -> f64 {
        (self.next() % 2_000_001) as f64 / 1000.0 - 1000.0
    }

    fn opt(&mut self) -> Option<f64> {
        (self.next() % 3 != 0).then(|| self.f64())
    }

    fn arr<const N: usize>(&mut self) -> [f64; N] {
        std::array::from_fn(|_| self.f64())
    }

    fn bool(&mut self) -> bool {
        self.next() % 2 == 0
    }

    fn name(&mut self) -> String {
        let pool = ["controller.gains.lambda3", "k_e", "λ2", "a\"b\\c", "tab\there", "ü"];
        let n = self.next() as usize;
        format!("{}{}", pool[n % pool.len()], n % 97)
    }

    fn mode(&mut self) -> Mode {
        Mode::ALL[(self.next() % 5) as usize]
    }
}

fn control(g: &mut Gen) -> ControlTelemetry {
    ControlTelemetry {
        time_s: g.f64(),
        mode: g.mode(),
        t0_s: g.opt(),
        force_n: g.f64(),
        force_rate_nps: g.f64(),
        f_d_n: g.f64(),
        f_d_rate_nps: g.f64(),
        z_f: g.opt(),
        s_z: g.opt(),
        s_z_d: g.f64(),
        s_z_d_rate: g.f64(),
        e_s_t: g.bool().then(|| g.arr()),
        e_s_r: g.bool().then(|| g.arr()),
        features_fresh: g.bool(),
        in_contact: g.bool(),
        detached: g.bool(),
        blind_retreat: g.bool(),
        ibvs_singular: g.bool(),
        camera_twist: g.bool().then(|| g.arr()),
        tool_pitch_rad: g.f64(),
        p_d_m: g.arr(),
        v_d_mps: g.arr(),
        yaw_d_rad: g.f64(),
        accel_cmd_mps2: g.arr(),
        disturbance_mps2: g.arr(),
        thrust: g.f64(),
        joint_target_rad: g.arr(),
        c_scale: g.f64(),
        sensor_fault: g.bool(),
        frames_invalid: g.next(),
        commands_rejected: g.next(),
        inputs_rejected: g.next(),
    }
}

fn state(g: &mut Gen) -> StateTelemetry {
    StateTelemetry {
        control: control(g),
        mode_reason: g.bool().then_some(TransitionReason::FeatureLoss),
        position_m: g.bool().then(|| g.arr()),
        velocity_mps: g.bool().then(|| g.arr()),
        attitude_wxyz: g.bool().then(|| g.arr()),
        joints_rad: g.bool().then(|| g.arr()),
        link: LinkHealth {
            flight_controller_age_s: g.opt(),
            ground_age_s: g.opt(),
            force_stream_age_s: g.opt(),
            camera_age_s: g.opt(),
            fc_armed: g.bool(),
            fc_offboard: g.bool(),
        },
        counters: AgentCounters {
            frames: g.next(),
            frames_lost: g.next(),
            frames_invalid: g.next(),
            inputs_rejected: g.next(),
            commands_rejected: g.next(),
            messages_rejected: g.next(),
        },
        safing: g.bool().then(|| Trip::ALL[(g.next() % 6) as usize]),
        f_d_source: FdSource::ALL[(g.next() % 5) as usize],
        latency: LatencyStats {
            f_d_ms: g.bool().then(|| g.arr()),
            frame_to_setpoint_ms: g.bool().then(|| g.arr()),
            capture_to_setpoint_ms: g.bool().then(|| g.arr()),
        },
        lease: LeaseTelemetry {
            holder: g.bool().then(|| format!("ground-{}", g.next())),
            grounds: g.next(),
            refused: g.next(),
            takeovers: g.next(),
            last_refusal: g.bool().then(|| "held by ground-1".to_string()),
        },
    }
}

fn round_trip<T: Serialize + DeserializeOwned + Kind + PartialEq + Debug>(body: T, g: &mut Gen) {
    let (seq, stamp) = (g.next(), g.small().abs());
    let bytes = encode("onboard", seq, stamp, &body);
    let env: Envelope<T> = decode(&bytes).unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&bytes)));
    assert_eq!(env.body, body);
    assert_eq!(
        (env.schema, env.kind.as_str(), env.seq, env.stamp_s),
        (SCHEMA_VERSION, T::KIND, seq, stamp)
    );
    assert_eq!(env.sender, "onboard");
    // Bit for bit, signed zeros included.
    let again = encode("onboard", seq, stamp, &env.body);
    assert_eq!(again, bytes);
}

#[test]
fn every_message_round_trips() {
    let mut g = Gen(7);
    for _ in 0..500 {
        round_trip(state(&mut g), &mut g);
        round_trip(
            FeaturesTelemetry {
                capture_time_s: g.f64(),
                points_px: g.bool().then(|| std::array::from_fn(|_| g.arr())),
                desired_px: g.bool().then(|| std::array::from_fn(|_| g.arr())),
                loss: g.bool().then(|| g.name()),
            },
            &mut g,
        );
        round_trip(
            ForceCommand::Sample {
                jet: g.arr(),
                hold_s: g.f64(),
            },
            &mut g,
        );
        round_trip(ForceCommand::Stop, &mut g);
        round_trip(
            ForceCommand::Profile {
                profile: ForceProfile::paper_sine(g.small().abs() + 1.0),
            },
            &mut g,
        );
        let command = [
            ModeCommand::Align,
            ModeCommand::Approach,
            ModeCommand::Retreat,
            ModeCommand::Hold,
        ][(g.next() % 4) as usize];
        round_trip(ModeRequest { command }, &mut g);
        let action = [LeaseAction::TakeOver, LeaseAction::Release][(g.next() % 2) as usize];
        round_trip(LeaseRequest { action }, &mut g);
        let names: Vec<String> = (0..g.next() % 4).map(|_| g.name()).collect();
        round_trip(ParamRequest::Get { names }, &mut g);
        let values: BTreeMap<String, f64> = (0..g.next() % 4).map(|_| (g.name(), g.f64())).collect();
        round_trip(ParamRequest::Set { values: values.clone() }, &mut g);
        let rejected = (0..g.next() % 3).map(|_| (g.name(), g.name())).collect();
        let specs = values
            .keys()
            .map(|k| {
                let spec = aerotouch_proto::param::ParamSpec {
                    unit: g.name(),
                    min: (g.next() % 2 == 0).then(|| g.f64()),
                    min_exclusive: g.next() % 2 == 0,
                    max: (g.next() % 2 == 0).then(|| g.f64()),
                    max_exclusive: g.next() % 2 == 0,
                    live: g.next() % 2 == 0,
                    ceiling: (g.next() % 2 == 0).then(|| g.f64()),
                };
                (k.clone(), spec)
            })
            .collect();
        round_trip(
            ParamReply {
                values,
                rejected,
                specs,
            },
            &mut g,
        );
        round_trip(
            ForceSample {
                time_s: g.f64(),
                force_n: g.f64(),
            },
            &mut g,
        );
        round_trip(
            ArmState {
                time_s: g.f64(),
                joints_rad: g.arr(),
                rates_radps: g.arr(),
            },
            &mut g,
        );
        round_trip(ArmCommand { joints_rad: g.arr() }, &mut g);
        round_trip(
            SimTruth {
                time_s: g.f64(),
                axial_force_n: g.f64(),
                in_contact: g.bool(),
                position_m: g.arr(),
                penetration_m: g.f64(),
            },
            &mut g,
        );
        let flag = |g: &mut Gen| g.bool().then(|| g.bool());
        round_trip(
            SimFault {
                fc_silent: flag(&mut g),
                camera_off: flag(&mut g),
            },
            &mut g,
        );
    }
}

#[test]
fn a_sender_numbers_its_messages() {
    let mut s = Sender::new("ground");
    let a = s.encode(
        &ModeRequest {
            command: ModeCommand::Align,
        },
        1.0,
    );
    let b = s.encode(
        &ModeRequest {
            command: ModeCommand::Hold,
        },
        2.0,
    );
    let seqs: Vec<u64> = [a, b]
        .iter()
        .map(|m| decode::<ModeRequest>(m).expect("decodes").seq)
        .collect();
    assert_eq!((seqs, s.next_seq()), (vec![0, 1], 2));
}

fn text<T: Serialize + Kind>(body: &T) -> serde_json::Value {
    serde_json::from_slice(&encode("ground", 3, 10.0, body)).expect("json")
}

fn decode_value<T: DeserializeOwned + Kind>(v: &serde_json::Value) -> Result<Envelope<T>, DecodeError> {
    decode::<T>(&serde_json::to_vec(v).expect("json"))
}

#[test]
fn wrong_messages_are_errors() {
    let good = text(&ModeRequest {
        command: ModeCommand::Align,
    });
    assert!(decode_value::<ModeRequest>(&good).is_ok());
    let with = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut v = good.clone();
        f(&mut v);
        decode_value::<ModeRequest>(&v)
    };
    let other = SCHEMA_VERSION + 1;
    assert_eq!(
        with(&|v| v["schema"] = other.into()),
        Err(DecodeError::Schema { got: other })
    );
    assert!(matches!(
        with(&|v| v["kind"] = "state".into()),
        Err(DecodeError::WrongKind { .. })
    ));
    assert!(matches!(
        with(&|v| v["body"]["command"] = "fly".into()),
        Err(DecodeError::Malformed(_))
    ));
    assert!(matches!(
        with(&|v| v["body"]["extra"] = 1.into()),
        Err(DecodeError::Malformed(_))
    ));
    assert!(matches!(
        with(&|v| v["surprise"] = 1.into()),
        Err(DecodeError::Malformed(_))
    ));
    assert!(matches!(
        with(&|v| v["seq"] = (-1).into()),
        Err(DecodeError::Malformed(_))
    ));
    assert!(matches!(
        with(&|v| v["stamp_s"] = (-5.0).into()),
        Err(DecodeError::BadStamp(_))
    ));
    assert!(matches!(
        with(&|v| v["sender"] = "".into()),
        Err(DecodeError::BadSender)
    ));
    assert!(matches!(
        with(&|v| v["sender"] = "a\nb".into()),
        Err(DecodeError::BadSender)
    ));
    assert!(matches!(
        with(&|v| {
            v.as_object_mut().expect("object").remove("body");
        }),
        Err(DecodeError::Malformed(_))
    ));
    for junk in [&b""[..], b"{", b"null", b"[1,2]", b"\xff\xfe", b"{\"schema\":1}"] {
        assert!(decode::<ModeRequest>(junk).is_err(), "{junk:?}");
    }
    let huge = vec![b' '; MAX_MESSAGE_BYTES + 1];
    assert_eq!(
        decode::<ModeRequest>(&huge),
        Err(DecodeError::TooLarge(MAX_MESSAGE_BYTES + 1))
    );
    // A non-finite number cannot be sent as one (JSON has none): it arrives as null and
    // is refused where a number is required.
    let nan = encode(
        "onboard",
        0,
        1.0,
        &ForceSample {
            time_s: 1.0,
            force_n: f64::NAN,
        },
    );
    assert!(matches!(decode::<ForceSample>(&nan), Err(DecodeError::Malformed(_))));
}

#[test]
fn force_commands_are_held_to_the_agents_bounds() {
    let limits = ForceLimits {
        max_force_n: 8.0,
        lambda1: 10.0,
        max_hold_s: 0.5,
    };
    let sample = |jet: [f64; 5], hold_s: f64| ForceCommand::Sample { jet, hold_s }.validate(&limits);
    assert!(sample([2.0, 1.0, 0.0, 0.0, 0.0], 0.1).is_ok());
    assert!(sample([9.0, 0.0, 0.0, 0.0, 0.0], 0.1).is_err(), "over the limit");
    assert!(sample([-0.1, 0.0, 0.0, 0.0, 0.0], 0.1).is_err(), "pulling");
    assert!(sample([1.0, -10.0, 0.0, 0.0, 0.0], 0.1).is_err(), "z_f,d <= 0");
    assert!(sample([1.0, 0.0, f64::NAN, 0.0, 0.0], 0.1).is_err(), "not finite");
    assert!(sample([1.0, 0.0, 0.0, 0.0, 0.0], 0.0).is_err(), "no hold");
    assert!(sample([1.0, 0.0, 0.0, 0.0, 0.0], 2.0).is_err(), "holds too long");
    assert!(ForceCommand::Stop.validate(&limits).is_ok());
    let ok = ForceCommand::Profile {
        profile: ForceProfile::paper_sine(30.0),
    };
    assert!(ok.validate(&limits).is_ok());
    let too_strong = ForceCommand::Profile {
        profile: ForceProfile::paper_sine(30.0),
    };
    assert!(too_strong
        .validate(&ForceLimits {
            max_force_n: 2.5,
            ..limits
        })
        .is_err());
}

#[test]
fn sequence_tracking_counts_gaps_stale_and_restarts() {
    let mut t = SeqTracker::default();
    let fresh: Vec<bool> = [0, 1, 2, 5, 4, 5, 6, 0, 1, 5000, 10]
        .iter()
        .map(|&s| t.accept(s))
        .collect();
    assert_eq!(
        fresh,
        [true, true, true, true, false, false, true, true, true, true, true]
    );
    let s = t.stats();
    // Missed 3 and 4 (4 came late and was dropped), 2..4998 after the restart; 10 after
    // 5000 is a restart (far below).
    assert_eq!((s.received, s.stale, s.restarts), (9, 2, 2));
    assert_eq!(s.missed, 2 + 4998);
}

#[test]
fn frames_round_trip_and_bad_frames_are_errors() {
    let pixels: Vec<u8> = (0..6 * 4).map(|i| i as u8).collect();
    let header = FrameHeader {
        width_px: 6,
        height_px: 4,
        seq: 9,
        stamp_s: 1.765e9,
        capture_time_s: 12.5,
    };
    let payload = header.encode(&pixels);
    assert_eq!(payload.len(), FRAME_HEADER_BYTES + 24);
    let (h, p) = FrameHeader::decode(&payload).expect("frame");
    assert_eq!((h, p), (header, &pixels[..]));
    let corrupt = |f: &dyn Fn(&mut Vec<u8>)| {
        let mut v = payload.clone();
        f(&mut v);
        FrameHeader::decode(&v).map(|_| ())
    };
    assert!(corrupt(&|v| v[0] = b'X').is_err(), "magic");
    assert!(matches!(corrupt(&|v| v[4] = 9), Err(DecodeError::Schema { got: 9 })));
    assert!(corrupt(&|v| v[6] = 3).is_err(), "pixel format");
    assert!(corrupt(&|v| v.truncate(FRAME_HEADER_BYTES + 23)).is_err(), "short");
    assert!(corrupt(&|v| v.push(0)).is_err(), "long");
    assert!(
        corrupt(&|v| v[8..12].copy_from_slice(&0u32.to_le_bytes())).is_err(),
        "empty"
    );
    assert!(
        corrupt(&|v| v[8..12].copy_from_slice(&u32::MAX.to_le_bytes())).is_err(),
        "huge"
    );
    assert!(
        corrupt(&|v| v[24..32].copy_from_slice(&f64::NAN.to_le_bytes())).is_err(),
        "stamp"
    );
    assert!(FrameHeader::decode(&payload[..10]).is_err());
}

#[test]
fn the_command_gate_refuses_stale_and_replayed_commands() {
    use aerotouch_proto::wire::{Admitted, CommandGate, GateError};
    let now = 1_765_612_345.0;
    let mut gate = CommandGate::default();
    // Given a session followed from sequence 5,
    assert_eq!(
        gate.admit("ground-a", 5, now, now, 2.0),
        Ok(Admitted { new_session: true })
    );
    assert_eq!(
        gate.admit("ground-a", 6, now + 0.1, now + 0.1, 2.0),
        Ok(Admitted { new_session: false })
    );
    // a message an hour old is refused, whatever its sequence or sender;
    assert!(matches!(
        gate.admit("ground-a", 7, now - 3600.0, now, 2.0),
        Err(GateError::Stale { .. })
    ));
    assert!(matches!(
        gate.admit("old", 0, now - 3600.0, now, 2.0),
        Err(GateError::Stale { .. })
    ));
    // so is one stamped ahead of this clock by more than the limit, and a NaN stamp;
    assert!(matches!(
        gate.admit("ground-a", 7, now + 5.0, now, 2.0),
        Err(GateError::Stale { .. })
    ));
    assert!(matches!(
        gate.admit("ground-a", 7, f64::NAN, now, 2.0),
        Err(GateError::Stale { .. })
    ));
    // the same identity starting over at 0, or repeating a sequence, is a replay;
    assert!(matches!(
        gate.admit("ground-a", 0, now, now, 2.0),
        Err(GateError::Replayed { last: 6, .. })
    ));
    assert!(matches!(
        gate.admit("ground-a", 6, now, now, 2.0),
        Err(GateError::Replayed { .. })
    ));
    // and a refusal leaves the session where it was.
    assert_eq!(
        gate.admit("ground-a", 7, now, now, 2.0),
        Ok(Admitted { new_session: false })
    );
    // A new identity is a new session, from any sequence.
    assert_eq!(
        gate.admit("ground-b", 0, now, now, 2.0),
        Ok(Admitted { new_session: true })
    );
    assert_eq!(
        gate.admit("ground-b", 1, now, now, 2.0),
        Ok(Admitted { new_session: false })
    );
}
