//! The message bodies (each goes on the wire in a [`crate::wire::Envelope`]; the keys
//! are in [`crate::keys`]). Angles in radians, SI units; the names say the unit.

use crate::mode::{FdSource, Trip};
use crate::profile::ForceProfile;
use crate::validate::{ensure, finite, Invalid};
use crate::wire::Kind;
use crate::{Mode, ModeCommand, TransitionReason};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// ground → onboard, `cmd/force`: what the force should do.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ForceCommand {
    /// One sample of a live f_d stream, shaped to C⁴ by the sender: f_d and its first
    /// four derivatives [N, N/s, N/s², N/s³, N/s⁴]. It holds for `hold_s` after it
    /// arrives; a stream that stops for longer is a lost stream.
    Sample { jet: [f64; 5], hold_s: f64 },
    /// Run a whole profile onboard, from first contact (or from now when in contact).
    Profile { profile: ForceProfile },
    /// Ramp the force down and detach.
    Stop,
}

impl Kind for ForceCommand {
    const KIND: &'static str = "force";
}

/// The bounds the agent holds every force command to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ForceLimits {
    /// f_d stays in [0, max_force_n].
    pub max_force_n: f64,
    /// λ1 of the filter: z_f,d = ḟ_d + λ1·f_d must stay positive (Theorem 1).
    pub lambda1: f64,
    /// The longest a stream sample may hold, s.
    pub max_hold_s: f64,
}

impl ForceCommand {
    /// Checks a command against the agent's bounds (profiles are checked whole).
    pub fn validate(&self, limits: &ForceLimits) -> Result<(), Invalid> {
        match self {
            ForceCommand::Sample { jet, hold_s } => {
                finite("cmd/force.jet", jet)?;
                ensure(
                    (0.0..=limits.max_force_n).contains(&jet[0]),
                    "cmd/force.jet[0]",
                    jet[0],
                    "f_d must be within [0, the force limit]",
                )?;
                ensure(
                    jet[1] + limits.lambda1 * jet[0] > 0.0,
                    "cmd/force.jet",
                    format!("{jet:?}"),
                    "z_f,d = f_d' + lambda1 f_d must be > 0",
                )?;
                ensure(
                    hold_s.is_finite() && *hold_s > 0.0 && *hold_s <= limits.max_hold_s,
                    "cmd/force.hold_s",
                    hold_s,
                    "must be in (0, max_hold_s]",
                )
            }
            ForceCommand::Profile { profile } => profile
                .validate(0.0, limits.max_force_n, limits.lambda1)
                .map_err(|e| Invalid::new("cmd/force.profile", e, "a profile the agent can fly")),
            ForceCommand::Stop => Ok(()),
        }
    }
}

/// ground → onboard, `cmd/mode`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModeRequest {
    pub command: ModeCommand,
}

impl Kind for ModeRequest {
    const KIND: &'static str = "mode";
}

/// ground → onboard, `cmd/lease`: the command lease ([`crate::lease`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaseRequest {
    pub action: LeaseAction,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LeaseAction {
    /// Take the lease from whoever holds it (an explicit operator action; the holder sees
    /// it in the telemetry, and its commands are refused from then on).
    TakeOver,
    /// Give it up (a station exiting; only from the holder).
    Release,
}

impl Kind for LeaseRequest {
    const KIND: &'static str = "lease";
}

/// ground → onboard, a query on `cmd/params`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum ParamRequest {
    /// The named parameters (`controller.gains.lambda3`); none: all of them.
    Get { names: Vec<String> },
    /// Set these; each is checked on its own, and either all apply or none.
    Set { values: BTreeMap<String, f64> },
}

impl Kind for ParamRequest {
    const KIND: &'static str = "param_request";
}

/// onboard → ground, the reply to a [`ParamRequest`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamReply {
    /// The values now in effect (of the names asked for, or set).
    pub values: BTreeMap<String, f64>,
    /// Names refused, with why (unknown, fixed while running, out of range, above a safety
    /// limit's ceiling); a set with any refusal applies nothing.
    pub rejected: BTreeMap<String, String>,
    /// The spec of each name in `values`: unit, range, live, ceiling.
    #[serde(default)]
    pub specs: BTreeMap<String, crate::param::ParamSpec>,
}

impl Kind for ParamReply {
    const KIND: &'static str = "param_reply";
}

/// How fresh each link is, seconds since its last message (`None`: never heard).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkHealth {
    pub flight_controller_age_s: Option<f64>,
    pub ground_age_s: Option<f64>,
    pub force_stream_age_s: Option<f64>,
    pub camera_age_s: Option<f64>,
    /// The flight controller's last heartbeat said armed, and in offboard mode.
    pub fc_armed: bool,
    pub fc_offboard: bool,
}

/// What the agent counted since it started (bad input is counted, never applied).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AgentCounters {
    pub frames: u64,
    pub frames_lost: u64,
    pub frames_invalid: u64,
    pub inputs_rejected: u64,
    pub commands_rejected: u64,
    /// Messages that failed to decode or validate.
    pub messages_rejected: u64,
}

/// The control loop's record of one tick: every signal it computes, in SI units and
/// radians (world ENU). One record from the law to every edge: the loop fills it, the agent
/// publishes it (in [`StateTelemetry::control`]), the lockstep trace keeps one per tick, and
/// only the edges format it (the trace's CSV and SVG in degrees, the Rerun recorder, the
/// panel). A new signal is a field here, its value in the loop, and its formatters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlTelemetry {
    /// The loop's time (the injected clock), s.
    pub time_s: f64,
    pub mode: Mode,
    /// First-contact time of the current track, s.
    pub t0_s: Option<f64>,
    /// Measured force along the tool and its filtered rate ḟ̂.
    pub force_n: f64,
    pub force_rate_nps: f64,
    /// f_d and ḟ_d (zero outside track).
    pub f_d_n: f64,
    pub f_d_rate_nps: f64,
    /// ẑ_f in track.
    pub z_f: Option<f64>,
    /// s_z from the latest features (depth-like, m); null without features.
    pub s_z: Option<f64>,
    /// s_z,d and ṡ_z,d.
    pub s_z_d: f64,
    pub s_z_d_rate: f64,
    /// e_s,t and e_s,r; null without features.
    pub e_s_t: Option<[f64; 3]>,
    pub e_s_r: Option<[f64; 3]>,
    pub features_fresh: bool,
    pub in_contact: bool,
    pub detached: bool,
    /// Retreating along the optical axis without features.
    pub blind_retreat: bool,
    /// L_rr is singular: ω_d held.
    pub ibvs_singular: bool,
    /// The camera twist IBVS asks for (eq. 12: v_c in m/s, then ω_c in rad/s, camera
    /// frame), before the loop's safety caps; null when IBVS did not run this tick.
    pub camera_twist: Option<[f64; 6]>,
    /// φ2 + θ2 as the loop measures it: converges to the surface tilt when aligned (paper
    /// Fig. 8a).
    pub tool_pitch_rad: f64,
    /// The desired position p_Ib,d, its velocity and the desired yaw.
    pub p_d_m: [f64; 3],
    pub v_d_mps: [f64; 3],
    pub yaw_d_rad: f64,
    /// The position controller's commanded acceleration and disturbance estimate.
    pub accel_cmd_mps2: [f64; 3],
    pub disturbance_mps2: [f64; 3],
    /// The normalized thrust sent and the arm's joint targets (θ1 roll, θ2 pitch).
    pub thrust: f64,
    pub joint_target_rad: [f64; 2],
    /// The s_t scale C in use (provisional before first contact).
    pub c_scale: f64,
    /// The force sample or the state estimate has been unusable for longer than the input
    /// timeout.
    pub sensor_fault: bool,
    /// Frames with an invalid point set or an impossible capture time.
    pub frames_invalid: u64,
    /// Mode commands the loop refused.
    pub commands_rejected: u64,
    /// Ticks with any unusable input: a non-finite state, joint, force, time or yaw-rate
    /// value, or a dt that is not finite, negative or longer than 0.1 s.
    pub inputs_rejected: u64,
}

impl ControlTelemetry {
    /// A tick that knows nothing but its time and mode: every signal at rest.
    pub fn at_rest(time_s: f64, mode: Mode) -> Self {
        ControlTelemetry {
            time_s,
            mode,
            t0_s: None,
            force_n: 0.0,
            force_rate_nps: 0.0,
            f_d_n: 0.0,
            f_d_rate_nps: 0.0,
            z_f: None,
            s_z: None,
            s_z_d: 0.0,
            s_z_d_rate: 0.0,
            e_s_t: None,
            e_s_r: None,
            features_fresh: false,
            in_contact: false,
            detached: false,
            blind_retreat: false,
            ibvs_singular: false,
            camera_twist: None,
            tool_pitch_rad: 0.0,
            p_d_m: [0.0; 3],
            v_d_mps: [0.0; 3],
            yaw_d_rad: 0.0,
            accel_cmd_mps2: [0.0; 3],
            disturbance_mps2: [0.0; 3],
            thrust: 0.0,
            joint_target_rad: [0.0; 2],
            c_scale: 0.0,
            sensor_fault: false,
            frames_invalid: 0,
            commands_rejected: 0,
            inputs_rejected: 0,
        }
    }
}

/// onboard → ground, `telemetry/state`, at the telemetry rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateTelemetry {
    /// The loop's record of its latest tick (its time is the agent's loop time).
    pub control: ControlTelemetry,
    /// Why the agent entered its current mode (null before its first transition).
    pub mode_reason: Option<TransitionReason>,
    /// The vehicle's state estimate: world ENU position and velocity, attitude (w, x, y,
    /// z); null while the agent has none that is fresh.
    pub position_m: Option<[f64; 3]>,
    pub velocity_mps: Option<[f64; 3]>,
    pub attitude_wxyz: Option<[f64; 4]>,
    /// The servos' reading; null while there is none.
    pub joints_rad: Option<[f64; 2]>,
    pub link: LinkHealth,
    pub counters: AgentCounters,
    /// The supervisor has taken over (ramping down or latched), and why: `stream_lost`,
    /// `ground_lost`, `stopped`, `flight_controller_lost`, `flight_controller_left_offboard`,
    /// `profile_done`.
    pub safing: Option<Trip>,
    /// Where the agent's f_d comes from: `standby`, `stream`, `profile`, `ramp_down`,
    /// `latched`.
    pub f_d_source: FdSource,
    pub latency: LatencyStats,
    /// Who commands the vehicle ([`crate::lease`]).
    #[serde(default)]
    pub lease: LeaseTelemetry,
}

/// The command lease as the agent sees it.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LeaseTelemetry {
    /// The ground that holds the lease (its `sender` name), null when free.
    pub holder: Option<String>,
    /// Ground liveliness tokens up (the holder and observers that declare one).
    pub grounds: u64,
    /// Commands refused because another ground holds the lease (or the sender is not a
    /// live ground), since the agent started.
    pub refused: u64,
    /// Takeovers since the agent started.
    pub takeovers: u64,
    /// The last refusal's reason.
    pub last_refusal: Option<String>,
}

/// The agent's latencies over its last few hundred events, each as [p50, p99] in
/// milliseconds (`null` before the first).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyStats {
    /// A force command: the ground's stamp to its arrival here (one clock: same host or
    /// synchronized hosts).
    pub f_d_ms: Option<[f64; 2]>,
    /// A camera frame's arrival to the flight-controller setpoint computed from it.
    pub frame_to_setpoint_ms: Option<[f64; 2]>,
    /// A camera frame's capture (mid-exposure) to that setpoint.
    pub capture_to_setpoint_ms: Option<[f64; 2]>,
}

impl Kind for StateTelemetry {
    const KIND: &'static str = "state";
}

/// onboard → ground, `telemetry/features`, per camera frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeaturesTelemetry {
    /// The frame's capture time on the agent's clock, s.
    pub capture_time_s: f64,
    /// The four points in eq. 6's order, pixels; `None` on feature loss.
    pub points_px: Option<[[f64; 2]; 4]>,
    /// Where the desired features put them, pixels (when known).
    pub desired_px: Option<[[f64; 2]; 4]>,
    /// The loss code when there are no points (`too_few`, `at_border`, ...).
    pub loss: Option<String>,
}

impl Kind for FeaturesTelemetry {
    const KIND: &'static str = "features";
}

/// onboard → ground, `telemetry/contact`, at `agent.contact_hz`: the measured contact force
/// alone, small enough to go at a haptic device's rate (the reflected force: a `state` is
/// 2 kB at 25 Hz). A router forwards it only to a ground that subscribes (the haptic
/// station), so it costs the link nothing otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ContactTelemetry {
    /// The loop's time of the tick, s.
    pub time_s: f64,
    /// The measured force along the tool, N, and the f_d the loop tracks (0 outside track).
    pub force_n: f64,
    pub f_d_n: f64,
    /// In contact: tracking and not detached.
    pub in_contact: bool,
    pub mode: Mode,
}

impl Kind for ContactTelemetry {
    const KIND: &'static str = "contact";
}

/// sim → onboard, `sim/force`: one force-sensor sample.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ForceSample {
    /// The sensor's sample time, s.
    pub time_s: f64,
    pub force_n: f64,
}

impl Kind for ForceSample {
    const KIND: &'static str = "force_sample";
}

/// sim → onboard, `sim/arm/state`: the joint encoders.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmState {
    pub time_s: f64,
    pub joints_rad: [f64; 2],
    pub rates_radps: [f64; 2],
}

impl Kind for ArmState {
    const KIND: &'static str = "arm_state";
}

/// onboard → sim, `sim/arm/cmd`: joint targets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmCommand {
    pub joints_rad: [f64; 2],
}

impl Kind for ArmCommand {
    const KIND: &'static str = "arm_command";
}

/// The simulator's ground truth at one instant: what the agent cannot measure, for
/// scoring (the ground's `metrics_true`) and plots. Never an input to the agent.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimTruth {
    /// Simulation time on the shared (Unix) clock, s.
    pub time_s: f64,
    /// The contact force along the tool axis (what the sensor would read without noise), N.
    pub axial_force_n: f64,
    pub in_contact: bool,
    pub position_m: [f64; 3],
    pub penetration_m: f64,
}

impl Kind for SimTruth {
    const KIND: &'static str = "sim_truth";
}

/// A fault to inject into the simulator; each field left out keeps its state.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimFault {
    /// The flight controller stops sending anything (heartbeat, attitude, position).
    pub fc_silent: Option<bool>,
    /// The camera stops publishing frames.
    pub camera_off: Option<bool>,
}

impl Kind for SimFault {
    const KIND: &'static str = "sim_fault";
}
