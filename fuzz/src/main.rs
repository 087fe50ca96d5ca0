//! `aerotouch-fuzz`: every decoder that takes bytes from outside the process, under
//! generated and mutated input, on stable Rust. Each target starts from valid inputs (its
//! seeds: a message of each kind, real MAVLink frames, the built-in scenarios, the agent's
//! default configuration, a profile CSV), and a seeded mutator bends them: bit flips,
//! interesting bytes and numbers, insertions, deletions, duplications, truncations,
//! splices; one case in ten is random bytes. A panic is a crash: it is reported with its
//! input and written to a file. The same seed gives the same cases.

use aerotouch_fc::{self as fc, FcIds, Framing, SigningKey};
use aerotouch_model::AttitudeSetpoint;
use aerotouch_proto::message::{
    AgentCounters, ArmCommand, ArmState, ControlTelemetry, FeaturesTelemetry, ForceCommand, ForceLimits, ForceSample,
    LatencyStats, LeaseAction, LeaseRequest, LeaseTelemetry, LinkHealth, ModeRequest, ParamReply, ParamRequest,
    SimFault, SimTruth, StateTelemetry,
};
use aerotouch_proto::mode::FdSource;
use aerotouch_proto::wire::{self, FrameHeader, Kind, Sender};
use aerotouch_proto::{ForceProfile, Mode, ModeCommand};
use anyhow::{bail, Context, Result};
use clap::Parser;
use nalgebra::{UnitQuaternion, Vector3};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, Parser)]
#[command(
    name = "aerotouch-fuzz",
    version,
    about = "aerotouch's decoders under generated and mutated input"
)]
struct Args {
    /// Cases per target.
    #[arg(long, default_value_t = 1_000_000)]
    cases: u64,
    /// The mutator's seed (the same seed, the same cases).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Only the targets whose name contains this.
    #[arg(long)]
    target: Option<String>,
    /// Where a crash's input is written.
    #[arg(long, default_value = "target/fuzz-crashes")]
    crashes: PathBuf,
    /// List the targets and exit.
    #[arg(long)]
    list: bool,
}

/// The path a received input takes through a decoder.
type Decoder = Box<dyn FnMut(&[u8])>;
/// Makes one well-formed input with random contents.
type Generator = Box<dyn FnMut(&mut Rng) -> Vec<u8>>;

/// One decoder: its seeds and the path a received input takes through it.
struct Target {
    name: &'static str,
    seeds: Vec<Vec<u8>>,
    /// Text formats get text-aware mutations (numbers, structure characters) too.
    text: bool,
    /// Well-formed inputs with random contents, one case in three where there is one (a
    /// mutated MAVLink frame rarely keeps its checksum, so its fields are seldom read).
    generate: Option<Generator>,
    run: Decoder,
}

/// A received wire message of kind `T`: decoded, then checked as its receiver checks it.
fn wire_target<T, F>(name: &'static str, bodies: Vec<T>, check: F) -> Target
where
    T: Serialize + DeserializeOwned + Kind + 'static,
    F: Fn(&T) + 'static,
{
    let mut sender = Sender::new("fuzz");
    let seeds = bodies.iter().map(|b| sender.encode(b, 1.0e9)).collect();
    Target {
        name,
        seeds,
        text: true,
        generate: None,
        run: Box::new(move |bytes| {
            if let Ok(env) = wire::decode::<T>(bytes) {
                check(&env.body);
            }
        }),
    }
}

fn targets() -> Result<Vec<Target>> {
    let limits = ForceLimits {
        max_force_n: 8.0,
        lambda1: 60.0,
        max_hold_s: 1.0,
    };
    let state = StateTelemetry {
        control: ControlTelemetry::at_rest(12.5, Mode::Track),
        mode_reason: None,
        position_m: Some([0.1, 0.2, 1.4]),
        velocity_mps: Some([0.0, -0.01, 0.02]),
        attitude_wxyz: Some([1.0, 0.0, 0.0, 0.0]),
        joints_rad: Some([0.0, -0.1]),
        link: LinkHealth::default(),
        counters: AgentCounters::default(),
        safing: None,
        f_d_source: FdSource::Stream,
        latency: LatencyStats::default(),
        lease: LeaseTelemetry::default(),
    };
    let mut t = vec![
        wire_target(
            "wire: cmd/force",
            vec![
                ForceCommand::Sample {
                    jet: [2.0, 0.1, 0.0, 0.0, 0.0],
                    hold_s: 0.25,
                },
                ForceCommand::Profile {
                    profile: ForceProfile::paper_sine(30.0),
                },
                ForceCommand::Stop,
            ],
            move |c: &ForceCommand| {
                let _ = c.validate(&limits);
            },
        ),
        wire_target(
            "wire: cmd/mode",
            vec![
                ModeRequest {
                    command: ModeCommand::Align,
                },
                ModeRequest {
                    command: ModeCommand::Hold,
                },
            ],
            |_| {},
        ),
        wire_target(
            "wire: cmd/lease",
            vec![
                LeaseRequest {
                    action: LeaseAction::TakeOver,
                },
                LeaseRequest {
                    action: LeaseAction::Release,
                },
            ],
            |_| {},
        ),
        wire_target(
            "wire: param_request",
            vec![
                ParamRequest::Get {
                    names: vec!["controller.gains.lambda3".into()],
                },
                ParamRequest::Set {
                    values: BTreeMap::from([("controller.modes.force_limit_n".into(), 6.0)]),
                },
            ],
            |_| {},
        ),
        wire_target(
            "wire: param_reply",
            vec![ParamReply {
                values: BTreeMap::from([("controller.gains.lambda3".into(), 0.5)]),
                rejected: BTreeMap::from([("nope".into(), "unknown".into())]),
                specs: BTreeMap::new(),
            }],
            |_| {},
        ),
        wire_target("wire: telemetry/state", vec![state], |_| {}),
        wire_target(
            "wire: telemetry/features",
            vec![FeaturesTelemetry {
                capture_time_s: 3.0,
                points_px: Some([[300.0, 200.0], [400.0, 200.0], [400.0, 300.0], [300.0, 300.0]]),
                desired_px: None,
                loss: Some("too_few".into()),
            }],
            |_| {},
        ),
        wire_target(
            "wire: sim/force",
            vec![ForceSample {
                time_s: 1.0,
                force_n: 2.0,
            }],
            |_| {},
        ),
        wire_target(
            "wire: sim/arm/state",
            vec![ArmState {
                time_s: 1.0,
                joints_rad: [0.0, -0.1],
                rates_radps: [0.0, 0.0],
            }],
            |_| {},
        ),
        wire_target(
            "wire: sim/arm/cmd",
            vec![ArmCommand {
                joints_rad: [0.0, -0.1],
            }],
            |_| {},
        ),
        wire_target(
            "wire: sim/truth",
            vec![SimTruth {
                time_s: 1.0,
                axial_force_n: 2.0,
                in_contact: true,
                position_m: [0.5, 0.0, 1.4],
                penetration_m: 0.001,
            }],
            |_| {},
        ),
        wire_target(
            "wire: sim/fault",
            vec![SimFault {
                fc_silent: Some(true),
                camera_off: None,
            }],
            |_| {},
        ),
    ];
    let header = FrameHeader {
        width_px: 8,
        height_px: 4,
        seq: 7,
        stamp_s: 1.0e9,
        capture_time_s: 3.0,
    };
    t.push(Target {
        name: "camera frame header",
        seeds: vec![header.encode(&[128; 32]), header.encode(&[0; 32])[..40].to_vec()],
        text: false,
        generate: None,
        run: Box::new(|bytes| {
            let _ = FrameHeader::decode(bytes);
        }),
    });
    t.extend(mavlink_targets()?);
    t.push(Target {
        name: "scenario TOML",
        seeds: aerotouch_sim::scenario::BUILTIN
            .iter()
            .map(|(_, text)| text.as_bytes().to_vec())
            .collect(),
        text: true,
        generate: None,
        run: Box::new(|bytes| {
            if let Ok(text) = std::str::from_utf8(bytes) {
                let _ = aerotouch_sim::scenario::parse(text, "fuzz", Some(1));
            }
        }),
    });
    let config = toml::to_string(&aerotouch_onboard::agent::AgentConfig::default()).context("the default config")?;
    t.push(Target {
        name: "agent config TOML",
        seeds: vec![config.into_bytes()],
        text: true,
        generate: None,
        run: Box::new(|bytes| {
            if let Ok(text) = std::str::from_utf8(bytes) {
                if let Ok(cfg) = toml::from_str::<aerotouch_onboard::agent::AgentConfig>(text) {
                    let _ = cfg.validate();
                }
            }
        }),
    });
    t.push(Target {
        name: "profile CSV",
        seeds: vec![
            b"t_s,f_n\n0,1\n2.5,2\n5,3.5\n10,1\n".to_vec(),
            b"# targets\n0, 2\n1e1, 4\n".to_vec(),
        ],
        text: true,
        generate: None,
        run: Box::new(|bytes| {
            if let Ok(text) = std::str::from_utf8(bytes) {
                let _ = aerotouch_ground::parse_targets(text, 8.0);
            }
        }),
    });
    Ok(t)
}

/// The MAVLink read path of both ends: a datagram through the framing (plain, and signed
/// with its replay state), then the agent's reading of it and the flight controller's.
fn mavlink_targets() -> Result<Vec<Target>> {
    let ours = FcIds::default();
    let autopilot = FcIds {
        system: 1,
        component: 1,
        target_system: 1,
        target_component: 191,
    };
    let key = SigningKey::from_hex(&"5a".repeat(32)).map_err(anyhow::Error::msg)?;
    let sp = fc::attitude_target(
        &AttitudeSetpoint {
            world_from_body: UnitQuaternion::from_euler_angles(0.05, -0.1, 0.4),
            thrust: 0.47,
        },
        4321,
        &ours,
    );
    let mut messages: Vec<(FcIds, mavlink::dialects::common::MavMessage)> = vec![
        (ours, fc::heartbeat()),
        (ours, fc::arm(&ours, true)),
        (ours, fc::offboard(&ours)),
        (autopilot, fc::autopilot_heartbeat(true, true)),
        (
            autopilot,
            fc::attitude_report(1000, &UnitQuaternion::identity(), &Vector3::new(0.01, 0.0, 0.0)),
        ),
        (
            autopilot,
            fc::local_position_report(1000, &Vector3::new(1.0, 2.0, 1.5), &Vector3::zeros()),
        ),
        (
            autopilot,
            fc::command_ack(mavlink::dialects::common::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, true),
        ),
    ];
    if let Some(sp) = sp {
        messages.push((ours, sp));
    }
    let plain = Framing::unsigned();
    let signer = Framing::signed(&key, 1);
    let plain_seeds: Vec<Vec<u8>> = messages
        .iter()
        .enumerate()
        .map(|(i, (ids, m))| plain.encode(ids, i as u8, m))
        .collect();
    let signed_seeds: Vec<Vec<u8>> = messages
        .iter()
        .enumerate()
        .map(|(i, (ids, m))| signer.encode(ids, i as u8, m))
        .collect();
    // The flight controller's ids as the simulator has them: it takes what targets 1/1.
    let flight_controller = FcIds {
        system: 1,
        component: 1,
        target_system: 1,
        target_component: 1,
    };
    let read = move |framing: &Framing, bytes: &[u8]| {
        if let Ok((_, msg)) = framing.decode(bytes) {
            let _ = fc::read(&msg);
            let _ = fc::request(&msg, &flight_controller);
        }
    };
    let receiver = Framing::signed(&key, 2);
    let mut all = plain_seeds.clone();
    all.extend(signed_seeds.iter().cloned());
    Ok(vec![
        Target {
            name: "MAVLink, unsigned link",
            seeds: all.clone(),
            text: false,
            generate: Some(frames(Framing::unsigned(), autopilot)),
            run: Box::new(move |bytes| read(&plain, bytes)),
        },
        Target {
            name: "MAVLink, signed link",
            seeds: all,
            text: false,
            generate: Some(frames(signer, autopilot)),
            run: Box::new(move |bytes| read(&receiver, bytes)),
        },
    ])
}

/// Whole frames of the messages the two ends read, their payloads random (NaN and
/// infinite floats among them), framed (and signed) properly.
fn frames(framing: Framing, ids: FcIds) -> Generator {
    use mavlink::Message;
    // HEARTBEAT, ATTITUDE, LOCAL_POSITION_NED, COMMAND_LONG, COMMAND_ACK, SET_ATTITUDE_TARGET.
    const READ: [u32; 6] = [0, 30, 32, 76, 77, 82];
    let mut sequence = 0u8;
    Box::new(move |rng| {
        let id = READ[rng.below(READ.len())];
        let mut payload: Vec<u8> = (0..rng.below(64)).map(|_| rng.next() as u8).collect();
        if payload.len() >= 4 && rng.below(2) == 0 {
            let at = rng.below(payload.len() / 4) * 4;
            let special = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX, 0.0][rng.below(5)];
            payload[at..at + 4].copy_from_slice(&special.to_le_bytes());
        }
        sequence = sequence.wrapping_add(1);
        match mavlink::dialects::common::MavMessage::parse(mavlink::MavlinkVersion::V2, id, &payload) {
            Ok(msg) => framing.encode(&ids, sequence, &msg),
            Err(_) => payload,
        }
    })
}

/// xorshift64*: small, seeded, good enough to choose mutations.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

const INTERESTING_BYTES: &[u8] = &[
    0x00, 0x01, 0x7f, 0x80, 0xfe, 0xff, 0xfd, b'{', b'}', b'[', b']', b'"', b'\\', b',', b':', b'\n', b'=', b'#', b'-',
    b'.', b'e', b'0',
];
const INTERESTING_TOKENS: &[&str] = &[
    "0",
    "-0",
    "1e308",
    "-1e308",
    "1e-320",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "18446744073709551616",
    "-9223372036854775809",
    "4294967296",
    "65536",
    "null",
    "true",
    "\"\"",
    "[]",
    "{}",
    "1.7976931348623157e309",
    "0.000000000000000000001",
];

/// One case from `seeds`: a seed bent one to four times, or (one in ten) random bytes.
fn mutate(rng: &mut Rng, seeds: &[Vec<u8>], text: bool) -> Vec<u8> {
    if rng.below(10) == 0 || seeds.is_empty() {
        let n = rng.below(512);
        return (0..n).map(|_| rng.next() as u8).collect();
    }
    let mut v = seeds[rng.below(seeds.len())].clone();
    for _ in 0..1 + rng.below(4) {
        let len = v.len();
        match rng.below(if text { 10 } else { 8 }) {
            0 if len > 0 => {
                let i = rng.below(len);
                v[i] ^= 1 << rng.below(8);
            }
            1 if len > 0 => {
                let i = rng.below(len);
                v[i] = INTERESTING_BYTES[rng.below(INTERESTING_BYTES.len())];
            }
            2 => {
                let i = rng.below(len + 1);
                let n = 1 + rng.below(8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                v.splice(i..i, bytes);
            }
            3 if len > 0 => {
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(32));
                v.drain(i..i + n);
            }
            4 if len > 0 => {
                let i = rng.below(len);
                let n = 1 + rng.below((len - i).min(64));
                let chunk = v[i..i + n].to_vec();
                let at = rng.below(len + 1);
                v.splice(at..at, chunk);
            }
            5 if len > 0 => v.truncate(rng.below(len)),
            6 => {
                let other = &seeds[rng.below(seeds.len())];
                let (a, b) = (rng.below(len + 1), rng.below(other.len() + 1));
                v.truncate(a);
                v.extend_from_slice(&other[b..]);
            }
            7 if len > 0 => {
                // A little-endian word of extremes somewhere (binary lengths, counts, floats).
                let i = rng.below(len);
                let word: [u8; 8] = match rng.below(4) {
                    0 => u64::MAX.to_le_bytes(),
                    1 => f64::NAN.to_le_bytes(),
                    2 => f64::INFINITY.to_le_bytes(),
                    _ => (u32::MAX as u64).to_le_bytes(),
                };
                let n = (len - i).min(1 + rng.below(8));
                v[i..i + n].copy_from_slice(&word[..n]);
            }
            8 => {
                // A number replaced by an interesting token.
                let digits: Vec<usize> = (0..len).filter(|&i| v[i].is_ascii_digit()).collect();
                if let Some(&i) = digits.get(rng.below(digits.len())) {
                    let mut j = i;
                    while j < len && (v[j].is_ascii_digit() || matches!(v[j], b'.' | b'e' | b'-' | b'+')) {
                        j += 1;
                    }
                    let token = INTERESTING_TOKENS[rng.below(INTERESTING_TOKENS.len())];
                    v.splice(i..j, token.bytes());
                }
            }
            9 => {
                let i = rng.below(len + 1);
                let token = INTERESTING_TOKENS[rng.below(INTERESTING_TOKENS.len())];
                v.splice(i..i, token.bytes());
            }
            _ => {}
        }
    }
    v
}

/// An input as a person can read it back: the text where it is text, escaped.
fn show(input: &[u8]) -> String {
    let text: String = String::from_utf8_lossy(input).escape_debug().collect();
    if text.chars().count() > 600 {
        format!(
            "{}… ({} bytes)",
            text.chars().take(600).collect::<String>(),
            input.len()
        )
    } else {
        text
    }
}

#[derive(Debug, Default)]
struct Tally {
    cases: u64,
    crashes: u64,
    slowest: Duration,
    elapsed: Duration,
}

fn main() {
    let args = Args::parse();
    match run(&args) {
        Ok(0) => {}
        Ok(crashes) => {
            eprintln!(
                "aerotouch-fuzz: {crashes} crashes (inputs in {})",
                args.crashes.display()
            );
            std::process::exit(1);
        }
        Err(e) => {
            eprintln!("aerotouch-fuzz: {e:#}");
            std::process::exit(2);
        }
    }
}

fn run(args: &Args) -> Result<u64> {
    let mut all = targets()?;
    if args.list {
        for t in &all {
            println!("{} ({} seeds)", t.name, t.seeds.len());
        }
        return Ok(0);
    }
    if let Some(f) = &args.target {
        all.retain(|t| t.name.contains(f.as_str()));
        if all.is_empty() {
            bail!("no target's name contains `{f}` (--list shows them)");
        }
    }
    if args.cases == 0 {
        bail!("--cases must be at least 1");
    }
    // A panic's message, kept for the report instead of printed.
    let last_panic: Arc<Mutex<String>> = Arc::new(Mutex::new(String::new()));
    {
        let last = last_panic.clone();
        std::panic::set_hook(Box::new(move |info| {
            if let Ok(mut g) = last.lock() {
                *g = info.to_string();
            }
        }));
    }
    println!(
        "aerotouch-fuzz: {} targets, {} cases each, seed {}",
        all.len(),
        args.cases,
        args.seed
    );
    let mut total = Tally::default();
    for (k, target) in all.iter_mut().enumerate() {
        // Every target's seeds must pass before their mutants mean anything.
        for seed in &target.seeds {
            if catch_unwind(AssertUnwindSafe(|| (target.run)(seed))).is_err() {
                bail!("{}: a valid seed panics: {}", target.name, show(seed));
            }
        }
        let mut rng = Rng::new(args.seed ^ ((k as u64 + 1) << 32));
        let mut tally = Tally::default();
        let started = Instant::now();
        let mut shown = Instant::now();
        for case in 0..args.cases {
            let input = match target.generate.as_mut() {
                Some(generate) if rng.below(3) == 0 => generate(&mut rng),
                _ => mutate(&mut rng, &target.seeds, target.text),
            };
            let t0 = Instant::now();
            let outcome = catch_unwind(AssertUnwindSafe(|| (target.run)(&input)));
            tally.slowest = tally.slowest.max(t0.elapsed());
            tally.cases += 1;
            if outcome.is_err() {
                tally.crashes += 1;
                let why = last_panic.lock().map(|g| g.clone()).unwrap_or_default();
                eprintln!(
                    "CRASH in {} (case {case}): {why}\n  input: {}",
                    target.name,
                    show(&input)
                );
                std::fs::create_dir_all(&args.crashes)
                    .with_context(|| format!("creating {}", args.crashes.display()))?;
                let file = args.crashes.join(format!(
                    "{}-seed{}-case{case}.bin",
                    target.name.replace([' ', ':', '/', ','], "_"),
                    args.seed
                ));
                std::fs::write(&file, &input).with_context(|| format!("writing {}", file.display()))?;
            }
            if shown.elapsed() > Duration::from_secs(5) {
                shown = Instant::now();
                eprintln!(
                    "  {}: {case} of {} cases, {:.0} cases/s",
                    target.name,
                    args.cases,
                    case as f64 / started.elapsed().as_secs_f64()
                );
            }
        }
        tally.elapsed = started.elapsed();
        total.cases += tally.cases;
        total.crashes += tally.crashes;
        total.elapsed += tally.elapsed;
        total.slowest = total.slowest.max(tally.slowest);
        println!(
            "{:<28} {:>9} cases {:>9.0} cases/s  slowest {:>7.2} ms  crashes {}",
            target.name,
            tally.cases,
            tally.cases as f64 / tally.elapsed.as_secs_f64(),
            tally.slowest.as_secs_f64() * 1e3,
            tally.crashes
        );
    }
    println!(
        "{:<28} {:>9} cases {:>9.0} cases/s  slowest {:>7.2} ms  crashes {}  ({:.1} s)",
        "all",
        total.cases,
        total.cases as f64 / total.elapsed.as_secs_f64(),
        total.slowest.as_secs_f64() * 1e3,
        total.crashes,
        total.elapsed.as_secs_f64()
    );
    let _ = std::panic::take_hook();
    Ok(total.crashes)
}
