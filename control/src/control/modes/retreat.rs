//! Retreat: back off to the stand-off depth, s_z,d rising at `retreat_speed_mps`; without
//! features (lost in contact, or during the retreat), blind along the optical axis as it
//! pointed, for `blind_retreat_m`.

use super::{Decision, ModeInputs, ModeMachine, Rejection};
use crate::control::{ControlLoop, DepthReference, LoopInput, Servo, Setpoints, Tick};
use aerotouch_proto::{Mode, ModeCommand as C, TransitionReason as R};
use nalgebra::Vector3;

/// Backing off without features: along the optical axis as it was when they went.
#[derive(Debug, Clone, Copy)]
pub(in crate::control) struct BlindRetreat {
    direction_world: Vector3<f64>,
    travelled_m: f64,
}

impl BlindRetreat {
    /// Back off along the optical axis as it points now.
    fn along(optical_axis_world: &Vector3<f64>) -> Self {
        BlindRetreat {
            direction_world: -optical_axis_world,
            travelled_m: 0.0,
        }
    }
}

/// At the stand-off (or the blind distance): hover. `Hold` ends it early once out of
/// contact (refused while touching).
pub(in crate::control) fn next(m: &ModeMachine, input: &ModeInputs) -> Decision {
    if input.retreat_done {
        return (Some((Mode::Hover, R::RetreatDone)), None);
    }
    match input.command {
        Some(C::Hold) if m.in_contact => (None, Some(Rejection::InContact)),
        Some(C::Hold) => (Some((Mode::Hover, R::Commanded)), None),
        Some(c @ (C::Align | C::Approach)) => (None, Some(m.not_applicable(c))),
        Some(C::Retreat) | None => (None, None),
    }
}

impl ControlLoop {
    /// Guard: the blind distance travelled, or fresh features at the stand-off depth.
    pub(in crate::control) fn retreat_done(&self, tick: &Tick) -> bool {
        let cfg = &self.cfg;
        match self.blind {
            Some(b) => b.travelled_m >= cfg.modes.blind_retreat_m,
            None => {
                tick.fresh
                    && tick
                        .features
                        .is_some_and(|fs| fs.s_t(self.c_scale).z >= cfg.modes.standoff_m - 0.01)
            }
        }
    }

    /// Entry: start backing off from where the vehicle is, not from a setpoint wound into
    /// the surface, and stop compensating the contact reaction being left (the observer
    /// would otherwise hold the tool on the surface); blind if the features are gone.
    pub(in crate::control) fn enter_retreat(&mut self, tick: &Tick, input: &LoopInput, sp: &mut Setpoints) {
        sp.p_d = input.state.position_m;
        let known = self.known_force(Mode::Retreat, input.force_n, tick);
        self.position
            .forget_horizontal_disturbance(&input.state.position_m, &input.state.velocity_mps, &known);
        self.filter = None;
        if let Some(fs) = tick.features {
            self.s_t_des.z = fs.s_t(self.c_scale).z;
        }
        self.blind = (!tick.fresh).then(|| BlindRetreat::along(&tick.optical_axis(&self.cfg.arm)));
    }

    /// Features lost during the retreat: go on blind.
    pub(in crate::control) fn retreat_without_features(&mut self, tick: &Tick) {
        if !tick.fresh && self.blind.is_none() {
            self.blind = Some(BlindRetreat::along(&tick.optical_axis(&self.cfg.arm)));
        }
    }

    /// Blind: the velocity along the remembered axis, the distance counted. The tool keeps
    /// its pitch in the world while the vehicle levels out (θ1 = −φ1 does the same for
    /// roll): the tip backs off along its axis instead of scraping over the surface.
    pub(in crate::control) fn blind_retreat(&mut self, tick: &Tick, sp: &mut Setpoints, dt: f64, out: &mut Servo) {
        let speed = self.cfg.modes.retreat_speed_mps;
        if let Some(b) = self.blind.as_mut() {
            out.v_world = b.direction_world * speed;
            b.travelled_m += speed * dt;
            sp.theta2_d -= tick.euler_rate.y * dt;
        }
    }

    /// s_z,d rises at the retreat speed to the stand-off, then holds.
    pub(in crate::control) fn retreat_reference(&self, dt: f64) -> DepthReference {
        let m = &self.cfg.modes;
        if self.s_t_des.z < m.standoff_m {
            DepthReference {
                s_z_d: (self.s_t_des.z + m.retreat_speed_mps * dt).min(m.standoff_m),
                rate: m.retreat_speed_mps,
                z_f: None,
            }
        } else {
            DepthReference::hold(self.s_t_des.z)
        }
    }
}
