//! docs/protocol.md names every key and every message kind the code has.

use aerotouch_proto::keys::{Keys, VehicleId};
use aerotouch_proto::message::*;
use aerotouch_proto::wire::{Kind, FRAME_HEADER_BYTES, SCHEMA_VERSION};

#[test]
fn the_protocol_page_names_every_key_and_kind() {
    let doc = include_str!("../../docs/protocol.md");
    assert!(doc.contains(&format!("schema version {SCHEMA_VERSION}")));
    assert!(doc.contains(&format!("{FRAME_HEADER_BYTES}-byte")));
    let k = Keys::new(VehicleId::new("v").expect("valid"));
    for key in k.all() {
        let tail = key.trim_start_matches("aerotouch/v/");
        assert!(
            doc.contains(&format!("`{tail}`")),
            "docs/protocol.md does not name `{tail}`"
        );
    }
    for kind in [
        ForceCommand::KIND,
        ModeRequest::KIND,
        LeaseRequest::KIND,
        ParamRequest::KIND,
        ParamReply::KIND,
        StateTelemetry::KIND,
        FeaturesTelemetry::KIND,
        ContactTelemetry::KIND,
        ForceSample::KIND,
        ArmState::KIND,
        ArmCommand::KIND,
        SimTruth::KIND,
        SimFault::KIND,
    ] {
        assert!(
            doc.contains(&format!("**`{kind}`**")),
            "docs/protocol.md does not describe `{kind}`"
        );
    }
}

/// Every field of every body is named on the page (as `name`).
#[test]
fn the_protocol_page_names_every_field() {
    let doc = include_str!("../../docs/protocol.md");
    let state = StateTelemetry {
        control: ControlTelemetry::at_rest(0.0, aerotouch_proto::Mode::Hover),
        mode_reason: None,
        position_m: None,
        velocity_mps: None,
        attitude_wxyz: None,
        joints_rad: None,
        link: LinkHealth::default(),
        counters: AgentCounters::default(),
        safing: None,
        f_d_source: aerotouch_proto::mode::FdSource::Standby,
        latency: LatencyStats::default(),
        lease: LeaseTelemetry::default(),
    };
    let features = FeaturesTelemetry {
        capture_time_s: 0.0,
        points_px: None,
        desired_px: None,
        loss: None,
    };
    let bodies = [
        serde_json::to_value(&state).expect("json"),
        serde_json::to_value(state.control).expect("json"),
        serde_json::to_value(state.link).expect("json"),
        serde_json::to_value(state.counters).expect("json"),
        serde_json::to_value(state.latency).expect("json"),
        serde_json::to_value(&state.lease).expect("json"),
        serde_json::to_value(LeaseRequest {
            action: LeaseAction::TakeOver,
        })
        .expect("json"),
        serde_json::to_value(SimTruth {
            time_s: 0.0,
            axial_force_n: 0.0,
            in_contact: false,
            position_m: [0.0; 3],
            penetration_m: 0.0,
        })
        .expect("json"),
        serde_json::to_value(SimFault::default()).expect("json"),
        serde_json::to_value(&features).expect("json"),
        serde_json::to_value(ContactTelemetry {
            time_s: 0.0,
            force_n: 0.0,
            f_d_n: 0.0,
            in_contact: false,
            mode: aerotouch_proto::Mode::Hover,
        })
        .expect("json"),
        serde_json::to_value(ForceSample {
            time_s: 0.0,
            force_n: 0.0,
        })
        .expect("json"),
        serde_json::to_value(ArmState {
            time_s: 0.0,
            joints_rad: [0.0; 2],
            rates_radps: [0.0; 2],
        })
        .expect("json"),
    ];
    for body in &bodies {
        for field in body.as_object().expect("object").keys() {
            assert!(
                doc.contains(&format!("`{field}`")),
                "docs/protocol.md does not name `{field}`"
            );
        }
    }
}
