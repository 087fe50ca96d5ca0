//! Flight modes of the onboard agent and the operator's mode commands.
//!
//! The sequence of one force-tracking task is
//! `Hover → Align → Approach → Track → Retreat → Hover`; the onboard mode machine
//! (`aerotouch_control::modes`) owns the transitions and their guards.

use serde::{Deserialize, Serialize};

/// What the agent is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Hold the current position; no visual servoing.
    Hover,
    /// IBVS in free flight to the stand-off pose in front of the surface.
    Align,
    /// Move slowly along the optical axis until contact is detected.
    Approach,
    /// In contact: the impedance filter drives s_z,d so that f follows f_d.
    Track,
    /// Back away from the surface to the stand-off, then hover.
    Retreat,
}

impl Mode {
    pub const ALL: [Mode; 5] = [Mode::Hover, Mode::Align, Mode::Approach, Mode::Track, Mode::Retreat];

    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Hover => "hover",
            Mode::Align => "align",
            Mode::Approach => "approach",
            Mode::Track => "track",
            Mode::Retreat => "retreat",
        }
    }

    /// A small integer for traces and plots (the order of [`Mode::ALL`]).
    pub fn index(self) -> u8 {
        match self {
            Mode::Hover => 0,
            Mode::Align => 1,
            Mode::Approach => 2,
            Mode::Track => 3,
            Mode::Retreat => 4,
        }
    }
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An operator's request. The mode machine may refuse it (see its guards).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeCommand {
    /// Stop where you are. In contact this becomes a retreat: holding position while
    /// touching the surface without force control is not a safe state.
    Hold,
    /// Start visual servoing to the stand-off pose (needs valid features).
    Align,
    /// Approach the surface (needs to be aligned).
    Approach,
    /// Leave the surface and return to the stand-off.
    Retreat,
}

/// Why a transition happened; carried in telemetry and traces.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TransitionReason {
    /// An operator command.
    Commanded,
    /// Alignment errors stayed below their thresholds for the dwell time (auto-advance).
    Aligned,
    /// The force sensor saw contact during the approach.
    Contact,
    /// The force profile finished (auto-advance).
    ProfileDone,
    /// The measured force exceeded the force limit.
    OverForce,
    /// Contact was lost for longer than allowed.
    ContactLost,
    /// The four point features were lost for longer than allowed.
    FeatureLoss,
    /// The retreat reached the stand-off (or its blind distance).
    RetreatDone,
    /// The approach went past the expected contact depth without touching.
    NoContact,
    /// The force sample or the state estimate was unusable (not finite) for too long.
    SensorFault,
    /// Pressing, the vehicle slid along the surface or turned from where it pressed
    /// beyond the limits (a push or a gust the loop did not hold).
    Displaced,
}

impl TransitionReason {
    pub fn as_str(self) -> &'static str {
        match self {
            TransitionReason::Commanded => "commanded",
            TransitionReason::Aligned => "aligned",
            TransitionReason::Contact => "contact",
            TransitionReason::ProfileDone => "profile_done",
            TransitionReason::OverForce => "over_force",
            TransitionReason::ContactLost => "contact_lost",
            TransitionReason::FeatureLoss => "feature_loss",
            TransitionReason::RetreatDone => "retreat_done",
            TransitionReason::NoContact => "no_contact",
            TransitionReason::SensorFault => "sensor_fault",
            TransitionReason::Displaced => "displaced",
        }
    }

    /// True for the safety reasons (as opposed to normal progress).
    pub fn is_fault(self) -> bool {
        matches!(
            self,
            TransitionReason::OverForce
                | TransitionReason::ContactLost
                | TransitionReason::FeatureLoss
                | TransitionReason::NoContact
                | TransitionReason::SensorFault
                | TransitionReason::Displaced
        )
    }
}

/// What made the agent's supervisor take over (`StateTelemetry::safing`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trip {
    /// No new sample within its hold time.
    StreamLost,
    /// The ground's liveliness token went away.
    GroundLost,
    /// The operator's `stop`.
    Stopped,
    /// The flight controller's heartbeat stopped.
    FlightControllerLost,
    /// The flight controller left offboard mode or disarmed (a pilot took over).
    FlightControllerLeftOffboard,
    /// A profile ran to its end.
    ProfileDone,
}

impl Trip {
    pub const ALL: [Trip; 6] = [
        Trip::StreamLost,
        Trip::GroundLost,
        Trip::Stopped,
        Trip::FlightControllerLost,
        Trip::FlightControllerLeftOffboard,
        Trip::ProfileDone,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Trip::StreamLost => "stream_lost",
            Trip::GroundLost => "ground_lost",
            Trip::Stopped => "stopped",
            Trip::FlightControllerLost => "flight_controller_lost",
            Trip::FlightControllerLeftOffboard => "flight_controller_left_offboard",
            Trip::ProfileDone => "profile_done",
        }
    }
}

/// Where the agent's f_d comes from (`StateTelemetry::f_d_source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FdSource {
    /// Nothing yet: the supervisor's standby force.
    Standby,
    /// The ground's stream of samples.
    Stream,
    /// A whole profile, flown from first contact.
    Profile,
    /// The supervisor ramping f_d down to the release force (then a retreat).
    RampDown,
    /// After a trip: held until the operator's next mode command.
    Latched,
}

impl FdSource {
    pub const ALL: [FdSource; 5] = [
        FdSource::Standby,
        FdSource::Stream,
        FdSource::Profile,
        FdSource::RampDown,
        FdSource::Latched,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            FdSource::Standby => "standby",
            FdSource::Stream => "stream",
            FdSource::Profile => "profile",
            FdSource::RampDown => "ramp_down",
            FdSource::Latched => "latched",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trips_and_sources_are_named_as_on_the_wire() {
        for t in Trip::ALL {
            assert_eq!(serde_json::to_string(&t).expect("json"), format!("\"{}\"", t.as_str()));
        }
        for f in FdSource::ALL {
            assert_eq!(serde_json::to_string(&f).expect("json"), format!("\"{}\"", f.as_str()));
        }
    }

    #[test]
    fn names_are_stable_and_round_trip() {
        for m in Mode::ALL {
            let json = serde_json::to_string(&m).expect("serialize");
            assert_eq!(json, format!("\"{}\"", m.as_str()));
            let back: Mode = serde_json::from_str(&json).expect("parse");
            assert_eq!(back, m);
            assert_eq!(Mode::ALL[usize::from(m.index())], m);
        }
        let c: ModeCommand = serde_json::from_str("\"approach\"").expect("parse");
        assert_eq!(c, ModeCommand::Approach);
        assert!(serde_json::from_str::<ModeCommand>("\"fly_away\"").is_err());
    }
}
