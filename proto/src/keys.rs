//! The Zenoh key expressions, all of them (docs/design.md: here and nowhere else).
//!
//! Everything of one vehicle lives under `aerotouch/<vehicle>/`:
//!
//! | key | from → to | payload |
//! |---|---|---|
//! | `cmd/force` | ground → onboard | [`crate::wire`] JSON, [`crate::message::ForceCommand`] |
//! | `cmd/mode` | ground → onboard | JSON, [`crate::message::ModeRequest`] |
//! | `cmd/lease` | ground → onboard | JSON, [`crate::message::LeaseRequest`] |
//! | `cmd/params` | ground ⇄ onboard (queryable) | JSON, [`crate::message::ParamRequest`] → [`crate::message::ParamReply`] |
//! | `telemetry/state` | onboard → ground | JSON, [`crate::message::StateTelemetry`] |
//! | `telemetry/features` | onboard → ground | JSON, [`crate::message::FeaturesTelemetry`] |
//! | `telemetry/image` | onboard → ground | binary frame ([`crate::wire::FrameHeader`]) |
//! | `alive/onboard`, `alive/ground/<ground>` | liveliness tokens (the agent's; one per ground station, named by its `sender`) | — |
//! | `sim/camera` | sim → onboard | binary frame |
//! | `sim/force` | sim → onboard | JSON, [`crate::message::ForceSample`] |
//! | `sim/arm/state`, `sim/arm/cmd` | sim ⇄ onboard | JSON, [`crate::message::ArmState`], [`crate::message::ArmCommand`] |

use std::fmt;

/// The root of every key.
pub const ROOT: &str = "aerotouch";

/// A vehicle name: 1–32 characters of `a–z`, `0–9`, `-` and `_` (no key-expression
/// wildcards or separators can slip into a key).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct VehicleId(String);

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("vehicle name `{0}` must be 1–32 characters of a–z, 0–9, `-` and `_`")]
pub struct BadVehicleId(pub String);

impl VehicleId {
    pub fn new(name: &str) -> Result<Self, BadVehicleId> {
        if chunk_ok(name, 32) {
            Ok(VehicleId(name.to_string()))
        } else {
            Err(BadVehicleId(name.to_string()))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for VehicleId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A ground station's name: its commands' `sender` and the last chunk of its liveliness
/// key, 1–64 characters of `a–z`, `0–9`, `-` and `_`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct GroundId(String);

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("ground name `{0}` must be 1–64 characters of a–z, 0–9, `-` and `_`")]
pub struct BadGroundId(pub String);

impl GroundId {
    pub fn new(name: &str) -> Result<Self, BadGroundId> {
        if chunk_ok(name, 64) {
            Ok(GroundId(name.to_string()))
        } else {
            Err(BadGroundId(name.to_string()))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for GroundId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// 1–`max` characters of `a–z`, `0–9`, `-`, `_`: one key chunk, no wildcard or separator.
fn chunk_ok(name: &str, max: usize) -> bool {
    (1..=max).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
}

/// The keys of one vehicle.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    vehicle: VehicleId,
}

impl Keys {
    pub fn new(vehicle: VehicleId) -> Self {
        Keys { vehicle }
    }

    pub fn vehicle(&self) -> &VehicleId {
        &self.vehicle
    }

    fn key(&self, tail: &str) -> String {
        format!("{ROOT}/{}/{tail}", self.vehicle)
    }

    pub fn cmd_force(&self) -> String {
        self.key("cmd/force")
    }

    pub fn cmd_mode(&self) -> String {
        self.key("cmd/mode")
    }

    pub fn cmd_lease(&self) -> String {
        self.key("cmd/lease")
    }

    pub fn cmd_params(&self) -> String {
        self.key("cmd/params")
    }

    pub fn telemetry_state(&self) -> String {
        self.key("telemetry/state")
    }

    pub fn telemetry_features(&self) -> String {
        self.key("telemetry/features")
    }

    /// The measured contact force at a haptic rate ([`crate::message::ContactTelemetry`]).
    pub fn telemetry_contact(&self) -> String {
        self.key("telemetry/contact")
    }

    pub fn telemetry_image(&self) -> String {
        self.key("telemetry/image")
    }

    /// Every telemetry key (a subscriber's expression).
    pub fn telemetry_all(&self) -> String {
        self.key("telemetry/**")
    }

    pub fn alive_onboard(&self) -> String {
        self.key("alive/onboard")
    }

    /// One ground station's liveliness token.
    pub fn alive_ground(&self, ground: &GroundId) -> String {
        self.key(&format!("alive/ground/{ground}"))
    }

    /// Every ground station's token (the agent's subscription; the ACL's key).
    pub fn alive_grounds(&self) -> String {
        self.key("alive/ground/*")
    }

    /// The ground name in a key of [`Keys::alive_grounds`].
    pub fn ground_of<'a>(&self, key: &'a str) -> Option<&'a str> {
        key.strip_prefix(&self.key("alive/ground/"))
            .filter(|name| GroundId::new(name).is_ok())
    }

    pub fn sim_camera(&self) -> String {
        self.key("sim/camera")
    }

    pub fn sim_force(&self) -> String {
        self.key("sim/force")
    }

    pub fn sim_arm_state(&self) -> String {
        self.key("sim/arm/state")
    }

    pub fn sim_arm_cmd(&self) -> String {
        self.key("sim/arm/cmd")
    }

    /// The simulator's ground truth (not a sensor: for scoring and plots only).
    pub fn sim_truth(&self) -> String {
        self.key("sim/truth")
    }

    /// Faults to inject into the simulator (tests and demos of the safe behaviour).
    pub fn sim_fault(&self) -> String {
        self.key("sim/fault")
    }

    /// Every key above (for checks and docs).
    pub fn all(&self) -> [String; 16] {
        [
            self.cmd_force(),
            self.cmd_mode(),
            self.cmd_lease(),
            self.cmd_params(),
            self.telemetry_state(),
            self.telemetry_features(),
            self.telemetry_contact(),
            self.telemetry_image(),
            self.alive_onboard(),
            self.alive_grounds(),
            self.sim_camera(),
            self.sim_force(),
            self.sim_arm_state(),
            self.sim_arm_cmd(),
            self.sim_truth(),
            self.sim_fault(),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicle_names_cannot_inject_key_syntax() {
        for bad in ["", "a/b", "*", "**", "a$b", "A", "x y", &"v".repeat(33)] {
            assert!(VehicleId::new(bad).is_err(), "{bad:?}");
        }
        let keys = Keys::new(VehicleId::new("uav-1").expect("valid"));
        assert_eq!(keys.cmd_force(), "aerotouch/uav-1/cmd/force");
        assert_eq!(keys.telemetry_all(), "aerotouch/uav-1/telemetry/**");
        assert_eq!(keys.sim_arm_cmd(), "aerotouch/uav-1/sim/arm/cmd");
        let g = GroundId::new("ground-1f").expect("valid");
        assert_eq!(keys.alive_ground(&g), "aerotouch/uav-1/alive/ground/ground-1f");
        assert_eq!(keys.ground_of(&keys.alive_ground(&g)), Some("ground-1f"));
        assert_eq!(keys.ground_of("aerotouch/uav-2/alive/ground/ground-1f"), None);
        for bad in ["", "a/b", "*", "G", &"g".repeat(65)] {
            assert!(GroundId::new(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn every_key_is_distinct() {
        let k = Keys::new(VehicleId::new("v").expect("valid"));
        let all = k.all();
        let unique: std::collections::BTreeSet<_> = all.iter().collect();
        assert_eq!(unique.len(), all.len());
        assert!(all.iter().all(|key| key.starts_with("aerotouch/v/")));
    }
}
