//! The flight-controller link's frames against an independent MAVLink implementation:
//! pymavlink (2.4.50, MAVLink 2, common dialect) parses what the agent sends, and the
//! agent reads what pymavlink sends as a PX4 would.

use aerotouch_e2e::{run_with_deadline, TempDir};
use aerotouch_onboard::fc::{self, FcIds, FcReading};
use aerotouch_onboard::position::AttitudeSetpoint;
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
