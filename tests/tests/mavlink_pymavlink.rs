//! The flight-controller link's frames against an independent MAVLink implementation:
//! pymavlink (2.4.50, MAVLink 2, common dialect) parses what the agent sends, and the
//! agent reads what pymavlink sends as a PX4 would.

use aerotouch_e2e::{run_with_deadline, TempDir};
use aerotouch_fc::{self as fc, FcIds, FcReading};
use aerotouch_model::AttitudeSetpoint;
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use std::process::Command;
use std::time::Duration;

const PEER: &str = r#"
import json, os, sys
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav
# 1. Parse the agent's frames.
parser = mav.MAVLink(None)
parser.robust_parsing = False  # a bad CRC or header raises
got = []
for m in parser.parse_buffer(open(sys.argv[1], "rb").read()) or []:
    d = m.to_dict()
    d["_sys"], d["_comp"] = m.get_srcSystem(), m.get_srcComponent()
    got.append(d)
print(json.dumps(got))
# 2. Send what PX4 sends: HEARTBEAT (armed, offboard), ATTITUDE, LOCAL_POSITION_NED.
class Out:
    def __init__(self): self.buf = b""
    def write(self, b): self.buf += b
out = Out()
px4 = mav.MAVLink(out, srcSystem=1, srcComponent=1)
px4.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                   mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16, mav.MAV_STATE_ACTIVE)
px4.attitude_send(1000, 0.1, -0.2, 1.2, 0.01, 0.02, 0.03)
px4.local_position_ned_send(1000, 1.0, 2.0, -1.5, 0.1, 0.2, -0.3)
open(sys.argv[2], "wb").write(out.buf)
"#;

#[test]
fn pymavlink_and_the_agent_understand_each_other() {
    let dir = TempDir::new("mavlink");
    let ids = FcIds::default();
    let setpoint = AttitudeSetpoint {
        world_from_body: UnitQuaternion::from_euler_angles(0.05, -0.1, 0.4),
        thrust: 0.47,
    };
    let mut ours = Vec::new();
    ours.extend(fc::encode(&ids, 0, &fc::heartbeat()));
    ours.extend(fc::encode(
        &ids,
        1,
        &fc::attitude_target(&setpoint, 4321, &ids).expect("finite"),
    ));
    ours.extend(fc::encode(&ids, 2, &fc::arm(&ids, true)));
    ours.extend(fc::encode(&ids, 3, &fc::offboard(&ids)));
    let (ours_path, theirs_path) = (dir.path().join("agent.bin"), dir.path().join("px4.bin"));
    std::fs::write(&ours_path, &ours).expect("write");
    let out = run_with_deadline(
        Command::new("python3")
            .arg("-c")
            .arg(PEER)
            .arg(&ours_path)
            .arg(&theirs_path),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).expect("json");
    let types: Vec<&str> = got.iter().filter_map(|m| m["mavpackettype"].as_str()).collect();
    assert_eq!(
        types,
        ["HEARTBEAT", "SET_ATTITUDE_TARGET", "COMMAND_LONG", "COMMAND_LONG"]
    );
    assert!(got.iter().all(|m| m["_sys"] == 1 && m["_comp"] == 191));
    assert_eq!(got[0]["type"], 18, "MAV_TYPE_ONBOARD_CONTROLLER");
    let sat = &got[1];
    assert_eq!(
        (sat["target_system"].as_u64(), sat["target_component"].as_u64()),
        (Some(1), Some(1))
    );
    assert_eq!(sat["time_boot_ms"], 4321);
    assert_eq!(sat["type_mask"], 7, "body rates ignored, attitude and thrust used");
    assert!((sat["thrust"].as_f64().expect("thrust") - 0.47).abs() < 1e-6);
    let q: Vec<f64> = sat["q"]
        .as_array()
        .expect("q")
        .iter()
        .map(|v| v.as_f64().expect("f"))
        .collect();
    let q_ned = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
    assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-6);
    assert!(fc::enu_flu_from_ned_frd(&q_ned).angle_to(&setpoint.world_from_body) < 1e-6);
    assert_eq!(
        (got[2]["command"].as_u64(), got[2]["param1"].as_f64()),
        (Some(400), Some(1.0))
    );
    assert_eq!(
        (got[3]["command"].as_u64(), got[3]["param2"].as_f64()),
        (Some(176), Some(6.0))
    );

    // What pymavlink sent as PX4.
    let theirs = std::fs::read(&theirs_path).expect("px4 frames");
    let mut readings = Vec::new();
    let mut rest = &theirs[..];
    while !rest.is_empty() {
        let len = 12 + usize::from(rest[1]); // MAVLink 2: 10-byte header + payload + 2-byte CRC
        let (frame, tail) = rest.split_at(len);
        let (header, msg) = fc::decode(frame).expect("a valid frame");
        assert_eq!((header.system_id, header.component_id), (1, 1));
        readings.push(fc::read(&msg));
        rest = tail;
    }
    assert_eq!(
        readings[0],
        FcReading::Heartbeat {
            armed: true,
            offboard: true
        }
    );
    match readings[1] {
        FcReading::Attitude {
            world_from_body,
            body_rate_radps,
            ..
        } => {
            let ned = UnitQuaternion::from_euler_angles(0.1, -0.2, 1.2);
            assert!(world_from_body.angle_to(&fc::enu_flu_from_ned_frd(&ned)) < 1e-6);
            assert!((body_rate_radps - Vector3::new(0.01, -0.02, -0.03)).norm() < 1e-6);
        }
        other => panic!("{other:?}"),
    }
    match readings[2] {
        FcReading::LocalPosition {
            position_m,
            velocity_mps,
            ..
        } => {
            assert!((position_m - Vector3::new(2.0, 1.0, 1.5)).norm() < 1e-6);
            assert!((velocity_mps - Vector3::new(0.2, 0.1, 0.3)).norm() < 1e-6);
        }
        other => panic!("{other:?}"),
    }
}

/// pymavlink as the flight controller, listening on UDP as PX4 does: what the running
/// agent sends over a real socket (rates, ids, well-formed setpoints, no mode change of its own).
const FC_SIDE: &str = r#"
import json, math, os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav
conn = mavutil.mavlink_connection("udpin:127.0.0.1:" + sys.argv[1], source_system=1, source_component=1)
seen = {"heartbeat": [], "setpoint": [], "commands": [], "ids": set(), "targets": set(), "masks": set(),
        "q_err": 0.0, "thrust": [], "senders": set()}
start = None
last_hb = 0.0
while True:
    m = conn.recv_match(blocking=True, timeout=0.1)
    now = time.time()
    if start is not None and now - start > float(sys.argv[2]):
        break
    if start is None and now - float(sys.argv[3]) > 30:
        print(json.dumps({"error": "nothing received in 30 s"}))
        sys.exit(1)
    if m is not None and m.get_type() != "BAD_DATA":
        if start is None:
            start = now
        seen["senders"].add((m.get_srcSystem(), m.get_srcComponent()))
        t = m.get_type()
        if t == "HEARTBEAT":
            seen["heartbeat"].append(now)
            seen["ids"].add(m.type)
        elif t == "SET_ATTITUDE_TARGET":
            seen["setpoint"].append(now)
            seen["targets"].add((m.target_system, m.target_component))
            seen["masks"].add(m.type_mask)
            seen["q_err"] = max(seen["q_err"], abs(math.sqrt(sum(v * v for v in m.q)) - 1.0))
            seen["thrust"].append(m.thrust)
        elif t == "COMMAND_LONG":
            seen["commands"].append([m.command, m.param1, m.param2, m.target_system, m.target_component])
    # Answer as a disarmed PX4 in another mode, twice a second, once we know the peer.
    if start is not None and now - last_hb > 0.5:
        last_hb = now
        conn.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 3 << 16, mav.MAV_STATE_STANDBY)
span = lambda ts: (ts[-1] - ts[0]) if len(ts) > 1 else 0.0
print(json.dumps({
    "heartbeats": len(seen["heartbeat"]), "heartbeat_span_s": span(seen["heartbeat"]),
    "setpoints": len(seen["setpoint"]), "setpoint_span_s": span(seen["setpoint"]),
    "max_setpoint_gap_s": max((b - a for a, b in zip(seen["setpoint"], seen["setpoint"][1:])), default=None),
    "types": sorted(seen["ids"]), "targets": sorted(seen["targets"]), "masks": sorted(seen["masks"]),
    "q_err": seen["q_err"], "thrust_min": min(seen["thrust"]), "thrust_max": max(seen["thrust"]),
    "commands": seen["commands"], "senders": sorted(seen["senders"]),
    "receive_errors": conn.mav.total_receive_errors,
}))
"#;

#[test]
fn the_running_agent_streams_well_formed_mavlink_to_a_pymavlink_flight_controller() {
    let port = aerotouch_e2e::free_udp_port();
    let listen = format!("quic/127.0.0.1:{}", aerotouch_e2e::free_udp_port());
    let ground = format!("quic/127.0.0.1:{}", aerotouch_e2e::free_udp_port());
    let keys = aerotouch_e2e::TempDir::new("mavlink-pymavlink-keys");
    aerotouch_e2e::zenoh_keys(keys.path(), "e2e-mavlink");
    let started = aerotouch_link::unix_now_s();
    let mut fc_side = Command::new("python3");
    fc_side
        .arg("-c")
        .arg(FC_SIDE)
        .arg(port.to_string())
        .arg("5")
        .arg(started.to_string());
    // The listener counts from the first frame it hears; frames the agent sends before it
    // is bound are lost as on any UDP link, and the stream goes on.
    let fc = std::thread::spawn(move || run_with_deadline(&mut fc_side, Duration::from_secs(60)));
    let args: Vec<String> = [
        "run",
        "--vehicle",
        "e2e-mavlink",
        "--listen",
        &listen,
        "--connect",
        &ground,
        "--keys",
        keys.path().to_str().expect("utf-8 path"),
        "--fc",
        &format!("127.0.0.1:{port}"),
        "--status-every",
        "0",
        "--exit-on-stdin-close",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut agent = aerotouch_e2e::Proc::spawn("onboard", &aerotouch_e2e::binary("aerotouch-onboard"), &args);
    let out = fc.join().expect("fc thread");
    agent.stop();
    assert!(
        out.status.success(),
        "{}\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
        agent.log()
    );
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    eprintln!("{r}");
    let rate = r["setpoints"].as_f64().expect("n") / r["setpoint_span_s"].as_f64().expect("span");
    assert!(rate >= 50.0, "SET_ATTITUDE_TARGET at {rate:.0} Hz: {r}");
    // HEARTBEAT at 1 Hz: 4 to 6 in 5 s.
    let hb = r["heartbeats"].as_u64().expect("n");
    assert!((4..=6).contains(&hb), "{hb} heartbeats in 5 s: {r}");
    assert_eq!(r["types"], serde_json::json!([18]), "MAV_TYPE_ONBOARD_CONTROLLER");
    assert_eq!(r["senders"], serde_json::json!([[1, 191]]));
    assert_eq!(r["targets"], serde_json::json!([[1, 1]]));
    assert_eq!(r["masks"], serde_json::json!([7]));
    assert!(r["q_err"].as_f64().expect("q") < 1e-6, "{r}");
    let (lo, hi) = (
        r["thrust_min"].as_f64().expect("t"),
        r["thrust_max"].as_f64().expect("t"),
    );
    assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi), "{r}");
    assert_eq!(r["receive_errors"], 0, "{r}");
    // Heard a flight controller that is not in offboard mode, and no operator asked to fly:
    // it neither switches modes nor arms (a pilot in another mode is not overridden).
    assert_eq!(r["commands"], serde_json::json!([]), "{r}");
}

/// Signing against pymavlink (the reference implementation of MAVLink's signing): each side
/// takes the other's signed frames and refuses unsigned, wrongly keyed, replayed and
/// tampered ones.
const SIGNED_PEER: &str = r#"
import json, os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav
key = bytes.fromhex(sys.argv[1])
def signing(m, secret, link_id):
    m.signing.secret_key = secret
    m.signing.link_id = link_id
    m.signing.sign_outgoing = True
    m.signing.timestamp = int((time.time() - 1420070400) * 100000)  # 10 µs since 2015
    return m
# 1. Our frames, one by one: taken or refused, with the signature's link id.
parser = mav.MAVLink(None)
parser.robust_parsing = False
parser.signing.secret_key = key  # no allow_unsigned_callback: unsigned is refused
verdicts = []
for frame in json.loads(open(sys.argv[2]).read()):
    try:
        got = parser.parse_buffer(bytes.fromhex(frame)) or []
        verdicts.append([m.get_type() + (" signed link %d" % m._link_id if m._signed else " unsigned") for m in got])
    except mav.MAVError as e:
        verdicts.append("refused: " + str(e))
print(json.dumps({"verdicts": verdicts, "goodsig": parser.signing.goodsig_count, "badsig": parser.signing.badsig_count}))
# 2. What a signing PX4 sends, and what a forger would.
class Out:
    def __init__(self): self.frames = []
    def write(self, b): self.frames.append(bytes(b).hex())
out = Out()
px4 = signing(mav.MAVLink(out, srcSystem=1, srcComponent=1), key, 0)
px4.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                   mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6 << 16, mav.MAV_STATE_ACTIVE)
px4.attitude_send(1000, 0.1, -0.2, 1.2, 0.01, 0.02, 0.03)
good = list(out.frames)
out.frames.clear()
forger = signing(mav.MAVLink(out, srcSystem=1, srcComponent=1), bytes(32), 0)
forger.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
plain = mav.MAVLink(out, srcSystem=1, srcComponent=1)
plain.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
px4.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
bent = bytearray(bytes.fromhex(out.frames[-1]))
bent[-1] ^= 0x01  # the signature's last byte (the CRC does not cover it)
bad = {"other key": out.frames[0], "unsigned": out.frames[1], "bent signature": bytes(bent).hex(), "replayed": good[1]}
open(sys.argv[3], "w").write(json.dumps({"good": good, "bad": bad}))
"#;

#[test]
fn signed_frames_pass_between_pymavlink_and_us_and_forgeries_do_not() {
    let dir = TempDir::new("mavlink-signed");
    let ids = FcIds::default();
    let key = fc::SigningKey::generate().expect("key");
    let ours = fc::Framing::signed(&key, 3);
    let other = fc::Framing::signed(&fc::SigningKey::from_hex(&"ab".repeat(32)).expect("hex"), 3);
    let setpoint = AttitudeSetpoint {
        world_from_body: UnitQuaternion::from_euler_angles(0.05, -0.1, 0.4),
        thrust: 0.47,
    };
    let sat = fc::attitude_target(&setpoint, 4321, &ids).expect("finite");
    // In the order they are signed: each signature's timestamp is newer than the last.
    let mut frames: Vec<Vec<u8>> = vec![
        ours.encode(&ids, 0, &fc::heartbeat()),
        ours.encode(&ids, 1, &sat),
        ours.encode(&ids, 2, &fc::arm(&ids, true)),
        fc::encode(&ids, 3, &fc::heartbeat()),
        other.encode(&ids, 4, &fc::heartbeat()),
    ];
    let mut bent = ours.encode(&ids, 5, &fc::heartbeat());
    let last = bent.len() - 1;
    bent[last] ^= 0x01; // the signature's last byte (the CRC does not cover it)
    frames.push(bent);
    frames.push(frames[1].clone()); // a replay of the setpoint
    let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
    let frames_path = dir.path().join("ours.json");
    let theirs_path = dir.path().join("theirs.json");
    std::fs::write(
        &frames_path,
        serde_json::to_string(&frames.iter().map(|f| hex(f)).collect::<Vec<_>>()).expect("json"),
    )
    .expect("write");
    let out = run_with_deadline(
        Command::new("python3")
            .arg("-c")
            .arg(SIGNED_PEER)
            .arg(key.to_hex())
            .arg(&frames_path)
            .arg(&theirs_path),
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    eprintln!("pymavlink on our frames: {r}");
    let v = &r["verdicts"];
    assert_eq!(v[0], serde_json::json!(["HEARTBEAT signed link 3"]), "{r}");
    assert_eq!(v[1], serde_json::json!(["SET_ATTITUDE_TARGET signed link 3"]), "{r}");
    assert_eq!(v[2], serde_json::json!(["COMMAND_LONG signed link 3"]), "{r}");
    for (i, what) in [
        (3, "an unsigned frame"),
        (4, "another key"),
        (5, "a bent signature"),
        (6, "a replay"),
    ] {
        assert!(
            v[i].as_str().is_some_and(|s| s.starts_with("refused")),
            "pymavlink took {what}: {r}"
        );
    }

    // Theirs: a signing PX4's frames are taken, the forger's are not.
    let theirs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&theirs_path).expect("theirs")).expect("json");
    let unhex = |s: &serde_json::Value| -> Vec<u8> {
        let s = s.as_str().expect("hex");
        (0..s.len() / 2)
            .map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).expect("hex"))
            .collect()
    };
    let reader = fc::Framing::signed(&key, 0);
    let good: Vec<FcReading> = theirs["good"]
        .as_array()
        .expect("good")
        .iter()
        .map(|f| fc::read(&reader.decode(&unhex(f)).expect("a signing PX4's frame").1))
        .collect();
    assert_eq!(
        good[0],
        FcReading::Heartbeat {
            armed: true,
            offboard: true
        }
    );
    assert!(matches!(good[1], FcReading::Attitude { .. }), "{:?}", good[1]);
    let bad = theirs["bad"].as_object().expect("bad");
    for (what, expected) in [
        ("other key", fc::FrameRefusal::Forged),
        ("unsigned", fc::FrameRefusal::Unsigned),
        ("bent signature", fc::FrameRefusal::Forged),
        ("replayed", fc::FrameRefusal::Forged),
    ] {
        assert_eq!(reader.decode(&unhex(&bad[what])).map(|_| ()), Err(expected), "{what}");
    }
}
