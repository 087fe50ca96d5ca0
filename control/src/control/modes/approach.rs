//! Approach: move in along the optical axis until contact, s_z,d falling at
//! `approach_speed_mps`, then at `touchdown_speed_mps` for the last `touchdown_zone_m`
//! before the expected contact depth l_cee (a guarded move).

use super::{Decision, ModeInputs, ModeMachine};
use crate::control::{ControlLoop, DepthReference};
use aerotouch_proto::{Mode, ModeCommand as C, TransitionReason as R};

/// Contact: track (or a retreat when touching without features: no scale to latch).
/// Features lost: hover. Past the expected contact depth by `approach_overtravel_m`
/// without touching: retreat.
pub(in crate::control) fn next(m: &ModeMachine, input: &ModeInputs) -> Decision {
    if m.in_contact && !input.features_fresh {
        return (Some((Mode::Retreat, R::FeatureLoss)), None);
    }
    if m.in_contact {
        return (Some((Mode::Track, R::Contact)), None);
    }
    if !input.features_fresh {
        return (Some((Mode::Hover, R::FeatureLoss)), None);
    }
    match input.command {
        Some(C::Hold) => (Some((Mode::Hover, R::Commanded)), None),
        Some(C::Retreat) => (Some((Mode::Retreat, R::Commanded)), None),
        Some(c @ C::Align) => (None, Some(m.not_applicable(c))),
        Some(C::Approach) | None if input.approach_exhausted => (Some((Mode::Retreat, R::NoContact)), None),
        Some(C::Approach) | None => (None, None),
    }
}

impl ControlLoop {
    /// Guard: s_z,d is past the expected contact depth by the overtravel.
    pub(in crate::control) fn approach_exhausted(&self) -> bool {
        let cfg = &self.cfg;
        self.s_t_des.z < cfg.arm.l_cee() - cfg.modes.approach_overtravel_m
    }

    /// Entry: nothing; the approach starts from align's references.
    pub(in crate::control) fn enter_approach(&mut self) {}

    /// s_z,d falls at the approach speed, slower within the touchdown zone.
    pub(in crate::control) fn approach_reference(&self, dt: f64) -> DepthReference {
        let m = &self.cfg.modes;
        let speed = if self.s_t_des.z > self.cfg.arm.l_cee() + m.touchdown_zone_m {
            m.approach_speed_mps
        } else {
            m.touchdown_speed_mps
        };
        DepthReference {
            s_z_d: self.s_t_des.z - speed * dt,
            rate: -speed,
            z_f: None,
        }
    }
}
