//! A Python client with nothing but the standard library (`json`, `struct`) decodes what
//! aerotouch sends: the contract of docs/protocol.md, checked against a real interpreter.

use aerotouch_e2e::{run_with_deadline, TempDir};
use aerotouch_proto::message::{
    AgentCounters, ControlTelemetry, FeaturesTelemetry, LatencyStats, LinkHealth, StateTelemetry,
};
use aerotouch_proto::wire::{FrameHeader, Sender, SCHEMA_VERSION};
use aerotouch_proto::{Mode, TransitionReason};
use std::process::Command;
use std::time::Duration;

const DECODER: &str = r#"
import json, struct, sys
state = json.loads(open(sys.argv[1], "rb").read())
features = json.loads(open(sys.argv[2], "rb").read())
frame = open(sys.argv[3], "rb").read()
magic, schema, fmt, w, h, seq, stamp, capture = struct.unpack_from("<4sHHIIQdd", frame)
pixels = frame[40:]
assert magic == b"ATFR" and len(pixels) == w * h, (magic, len(pixels), w, h)
print(json.dumps({
    "schema": state["schema"], "kind": state["kind"], "seq": state["seq"],
    "mode": state["body"]["control"]["mode"], "force_n": state["body"]["control"]["force_n"],
    "s_z": state["body"]["control"]["s_z"], "ground_age_s": state["body"]["link"]["ground_age_s"],
    "points": features["body"]["points_px"], "loss": features["body"]["loss"],
    "frame": [schema, fmt, w, h, seq, stamp, capture, pixels[5]],
}))
"#;

#[test]
fn python_decodes_messages_and_frames_with_the_standard_library() {
    let dir = TempDir::new("protocol-python");
    let mut sender = Sender::new("onboard");
    let state = StateTelemetry {
        control: ControlTelemetry {
            force_n: 2.0625,
            f_d_n: 2.1,
            s_z: None,
            s_z_d: 0.31,
            e_s_t: Some([0.001, -0.002, 0.0]),
            tool_pitch_rad: -0.1047,
            p_d_m: [0.35, 0.0, 1.5],
            thrust: 0.47,
            in_contact: true,
            features_fresh: true,
            ..ControlTelemetry::at_rest(12.5, Mode::Track)
        },
        mode_reason: Some(TransitionReason::Contact),
        position_m: Some([0.3, 0.0, 1.5]),
        velocity_mps: Some([0.0; 3]),
        attitude_wxyz: Some([1.0, 0.0, 0.0, 0.0]),
        joints_rad: Some([0.0, -0.1]),
        link: LinkHealth {
            flight_controller_age_s: Some(0.01),
            ground_age_s: Some(0.25),
            force_stream_age_s: None,
            camera_age_s: Some(0.04),
            fc_armed: true,
            fc_offboard: true,
        },
        counters: AgentCounters::default(),
        safing: None,
        f_d_source: aerotouch_proto::mode::FdSource::Standby,
        latency: LatencyStats::default(),
        lease: Default::default(),
    };
    sender.encode(&state, 1.0); // seq 0
    let state_bytes = sender.encode(&state, 1_765_612_345.25); // seq 1
    let features = FeaturesTelemetry {
        capture_time_s: 12.45,
        points_px: None,
        desired_px: None,
        loss: Some("at_border".into()),
    };
    let features_bytes = Sender::new("onboard").encode(&features, 2.0);
    let pixels: Vec<u8> = (0..12u8).collect();
    let frame = FrameHeader {
        width_px: 4,
        height_px: 3,
        seq: 77,
        stamp_s: 3.5,
        capture_time_s: 12.45,
    }
    .encode(&pixels);
    let paths = ["state.json", "features.json", "frame.bin"].map(|n| dir.path().join(n));
    for (path, bytes) in paths.iter().zip([&state_bytes, &features_bytes, &frame]) {
        std::fs::write(path, bytes).expect("write");
    }
    let out = run_with_deadline(
        Command::new("python3")
            .arg("-c")
            .arg(DECODER)
            .args(paths.iter().map(|p| p.as_os_str())),
        Duration::from_secs(30),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).expect("python printed JSON");
    assert_eq!(
        got,
        serde_json::json!({
            "schema": SCHEMA_VERSION, "kind": "state", "seq": 1, "mode": "track", "force_n": 2.0625,
            "s_z": null, "ground_age_s": 0.25, "points": null, "loss": "at_border",
            "frame": [SCHEMA_VERSION, 1, 4, 3, 77, 3.5, 12.45, 5],
        })
    );
}
