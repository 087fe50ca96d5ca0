//! Retreat: leave the surface along its last known normal, in the world frame, on the state
//! estimate alone, with the yaw held where it was. The camera only says how far: with fresh
//! features at the start, back to the stand-off depth (`standoff_m` − s_z); without them (lost
//! in contact, or never there), `blind_retreat_m`. Nothing the camera sees after the start
//! steers it, so features that are gone, partly seen or mistaken cannot turn the vehicle
//! toward the surface, and the velocity reference is only ever along the normal, away.

use super::{Decision, ModeInputs, ModeMachine, Rejection};
use crate::control::{ControlLoop, LoopInput, Servo, Setpoints, Tick};
use aerotouch_proto::{Mode, ModeCommand as C, TransitionReason as R};
use nalgebra::Vector3;

/// How close to the planned distance the vehicle itself must have come (not only its
/// setpoint) for the retreat to be done, m.
const ARRIVED_WITHIN_M: f64 = 0.02;

/// The retreat's plan: a straight line away from the surface.
#[derive(Debug, Clone, Copy)]
pub(in crate::control) struct RetreatPath {
    /// Unit vector out of the surface (its normal, toward the vehicle), world frame.
    away_world: Vector3<f64>,
    /// Where the vehicle was when the retreat began.
    start_m: Vector3<f64>,
    /// How far to back off, m.
    distance_m: f64,
    /// How far the setpoint has moved, m.
    travelled_m: f64,
    /// Planned without features (the distance is `blind_retreat_m`).
    pub(in crate::control) blind: bool,
}

impl RetreatPath {
    /// The vehicle's own progress along the path, m.
    fn progress_m(&self, position_m: &Vector3<f64>) -> f64 {
        (position_m - self.start_m).dot(&self.away_world)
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
    /// Guard: the setpoint has gone the whole distance and the vehicle has followed it.
    pub(in crate::control) fn retreat_done(&self, input: &LoopInput) -> bool {
        self.retreat.is_some_and(|r| {
            r.travelled_m >= r.distance_m && r.progress_m(&input.state.position_m) >= r.distance_m - ARRIVED_WITHIN_M
        })
    }

    /// Entry: plan the line out of the surface from where the vehicle is (not from a
    /// setpoint wound into the surface), hold the yaw it has now, and stop compensating the
    /// contact reaction being left (the observer would otherwise hold the tool on the
    /// surface).
    pub(in crate::control) fn enter_retreat(&mut self, tick: &Tick, input: &LoopInput, sp: &mut Setpoints) {
        sp.p_d = input.state.position_m;
        sp.yaw_d = tick.euler.z;
        let known = self.known_force(Mode::Retreat, input.force_n, tick);
        self.position
            .forget_horizontal_disturbance(&input.state.position_m, &input.state.velocity_mps, &known);
        self.filter = None;
        let m = &self.cfg.modes;
        let depth = tick.features.filter(|_| tick.fresh).map(|fs| fs.s_t(self.c_scale).z);
        if let Some(z) = depth {
            self.s_t_des.z = z;
        }
        self.retreat = Some(RetreatPath {
            away_world: self.away_from_surface(tick),
            start_m: input.state.position_m,
            distance_m: depth.map_or(m.blind_retreat_m, |z| (m.standoff_m - z).max(0.0)),
            travelled_m: 0.0,
            blind: depth.is_none(),
        });
    }

    /// The retreat's velocity fed forward through K_v (free-flight gains): the vehicle
    /// starts out of the surface on the first tick, instead of only once p_d has drawn
    /// ahead of it (the K_v term alone would damp the start of the retreat).
    pub(in crate::control) fn retreat_feedforward(&self, mode: Mode, v_world: &Vector3<f64>) -> Vector3<f64> {
        match mode {
            Mode::Retreat => Vector3::from(self.cfg.position.kv).component_mul(v_world),
            _ => Vector3::zeros(),
        }
    }

    /// The direction out of the surface: its last estimated normal (from the features,
    /// rotated into the world when they were seen), else back along the optical axis.
    fn away_from_surface(&self, tick: &Tick) -> Vector3<f64> {
        self.surface_normal_world
            .unwrap_or_else(|| -tick.optical_axis(&self.cfg.arm))
    }

    /// The velocity along the path, the distance counted, the yaw held. The tool keeps its
    /// pitch in the world while the vehicle levels out (θ1 = −φ1 does the same for roll):
    /// the tip backs off along its axis instead of scraping over the surface.
    pub(in crate::control) fn retreat_servo(&mut self, tick: &Tick, sp: &mut Setpoints, dt: f64, out: &mut Servo) {
        let speed = self.cfg.modes.retreat_speed_mps;
        out.yaw_rate = 0.0;
        if let Some(r) = self.retreat.as_mut() {
            let step = (r.distance_m - r.travelled_m).clamp(0.0, speed * dt);
            out.v_world = r.away_world * (step / dt);
            r.travelled_m += step;
            sp.theta2_d -= tick.euler_rate.y * dt;
            if !r.blind {
                // The depth the plan expects, for the record (nothing servoes on it).
                self.s_t_des.z += step;
                out.s_z_d_rate = step / dt;
            }
        }
    }
}
