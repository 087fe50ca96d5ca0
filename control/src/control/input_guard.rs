//! The input guard: every input of a tick checked on its own before the loop uses it. An
//! unusable value is replaced by its last usable one and the tick counted
//! (`inputs_rejected`); a state estimate unusable for longer than the input timeout, or
//! never had, makes the tick one without a state (see `ControlLoop::without_state`).

use super::{ControlLoop, LoopInput};
use aerotouch_model::VehicleState;
use aerotouch_proto::Jet;
use nalgebra::Vector2;

/// The last usable value of each input, and how long the force and the state have been
/// unusable.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct InputGuard {
    state: Option<VehicleState>,
    state_bad_for_s: f64,
    /// The state was lost for longer than the timeout: the loop restarts from it.
    pub(super) state_lost: bool,
    pub(super) force_n: f64,
    force_bad_for_s: f64,
    joints_rad: Option<Vector2<f64>>,
    force_ref: Option<Jet>,
    time_s: Option<f64>,
    dt_s: f64,
    pub(super) rejected: u64,
}

/// What the guard made of one tick's input.
// Lives on the stack for one tick; boxing the large variant would allocate every tick.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy)]
pub(super) enum Checked {
    /// Usable (bad parts replaced by their last usable values).
    Usable {
        input: LoopInput,
        dt: f64,
        force_fault: bool,
    },
    /// The state estimate is unusable, but not for longer than the timeout: hold.
    Hold { time_s: f64 },
    /// No usable state estimate: never had one, or lost it for longer than the timeout.
    NoState { time_s: f64, dt: f64, fault: bool },
}

/// The longest tick the loop integrates; a longer `dt` (a stalled caller) is cut to this.
pub(super) const MAX_DT_S: f64 = 0.1;

impl ControlLoop {
    /// Checks every input on its own and replaces an unusable one by its last usable
    /// value, counting the tick: a non-finite time by the last time + dt; a non-finite dt
    /// by the last usable dt (a negative one by 0, a longer one by 0.1 s); joints by the
    /// last good joints; a non-finite yaw-rate command by 0; a force by the last good force
    /// (by 0 once it has been bad for `input_timeout_s`, which is a fault). A frame with an
    /// impossible capture time is dropped as invalid.
    pub(super) fn check(&mut self, raw: &LoopInput, dt: f64) -> Checked {
        let timeout = self.cfg.modes.input_timeout_s;
        let g = &mut self.guard;
        let mut bad = false;
        let dt = if (0.0..=MAX_DT_S).contains(&dt) {
            g.dt_s = dt;
            dt
        } else {
            bad = true;
            if dt.is_finite() {
                dt.clamp(0.0, MAX_DT_S)
            } else {
                g.dt_s
            }
        };
        let mut input = *raw;
        if !input.time_s.is_finite() {
            bad = true;
            input.time_s = g.time_s.map_or(0.0, |t| t + dt);
        }
        g.time_s = Some(input.time_s);
        if !input.yaw_rate_cmd_radps.is_finite() {
            bad = true;
            input.yaw_rate_cmd_radps = 0.0;
        }
        if let Some(frame) = input.frame {
            let t = frame.capture_time_s;
            if !t.is_finite() || t > input.time_s + 1e-9 {
                self.frames_invalid += 1;
                input.frame = None;
            }
        }
        let jet = input.force_ref;
        let limit = self.cfg.modes.force_limit_n;
        if jet.0.iter().all(|x| x.is_finite()) && (0.0..=limit).contains(&jet.value()) {
            g.force_ref = Some(jet);
        } else {
            // The supervisor checks the reference; this is the last line: a bad one is
            // replaced by the last good one (nothing good yet: no force).
            bad = true;
            input.force_ref = g.force_ref.unwrap_or(Jet::constant(0.0));
        }
        if input.joint_angles_rad.iter().all(|x| x.is_finite()) {
            g.joints_rad = Some(input.joint_angles_rad);
        } else {
            bad = true;
            input.joint_angles_rad = g.joints_rad.unwrap_or_else(Vector2::zeros);
        }
        if input.force_n.is_finite() {
            g.force_n = input.force_n;
            g.force_bad_for_s = 0.0;
        } else {
            bad = true;
            g.force_bad_for_s += dt;
            input.force_n = g.force_n;
        }
        let force_fault = g.force_bad_for_s > timeout;
        if force_fault {
            input.force_n = 0.0;
        }
        let s = &input.state;
        let state_ok = s.position_m.iter().all(|x| x.is_finite())
            && s.velocity_mps.iter().all(|x| x.is_finite())
            && s.body_rate_radps.iter().all(|x| x.is_finite())
            && s.world_from_body
                .coords
                .iter()
                .all(|x| x.is_finite() && x.abs() <= 1.0 + 1e-6);
        bad |= !state_ok;
        if bad {
            g.rejected += 1;
        }
        if state_ok {
            g.state = Some(input.state);
            g.state_bad_for_s = 0.0;
            return Checked::Usable { input, dt, force_fault };
        }
        g.state_bad_for_s += dt;
        if g.state.is_none() || g.state_bad_for_s > timeout {
            g.state = None;
            let fault = std::mem::replace(&mut g.state_lost, true) || g.state_bad_for_s > timeout;
            return Checked::NoState {
                time_s: input.time_s,
                dt,
                fault,
            };
        }
        Checked::Hold { time_s: input.time_s }
    }
}
