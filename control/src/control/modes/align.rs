//! Align: square the camera on the board at the stand-off depth, with the free-flight
//! IBVS gains (s_z,d held at `standoff_m`, s_t,d(1:2) at the desired centroid).

use super::{Decision, ModeInputs, ModeMachine, Rejection};
use crate::config::ControllerConfig;
use crate::control::{ControlLoop, Tick};
use aerotouch_proto::{Mode, ModeCommand as C, TransitionReason as R};
use nalgebra::Vector3;

/// Features lost or a stop command: back to hover. Aligned for the dwell time: on to the
/// approach when commanded, or by itself with `auto_advance`.
pub(in crate::control) fn next(m: &ModeMachine, input: &ModeInputs) -> Decision {
    if !input.features_fresh {
        return (Some((Mode::Hover, R::FeatureLoss)), None);
    }
    let aligned = m.aligned_for_s >= m.params.aligned_dwell_s;
    match input.command {
        Some(C::Hold | C::Retreat) => (Some((Mode::Hover, R::Commanded)), None),
        Some(C::Approach) if aligned => (Some((Mode::Approach, R::Commanded)), None),
        Some(C::Approach) => (None, Some(Rejection::NotAligned)),
        Some(C::Align) => (None, None),
        None if m.params.auto_advance && aligned => (Some((Mode::Approach, R::Aligned)), None),
        None => (None, None),
    }
}

impl ControlLoop {
    /// s_t,d in align: the desired centroid at the stand-off depth.
    pub(in crate::control) fn align_reference(cfg: &ControllerConfig) -> Vector3<f64> {
        let c = cfg.target.centroid_desired_m;
        Vector3::new(c[0], c[1], cfg.modes.standoff_m)
    }

    /// Guard: both feature errors within their tolerances now (the machine counts the
    /// dwell).
    pub(in crate::control) fn aligned(&self, tick: &Tick) -> bool {
        let cfg = &self.cfg;
        let s_r_des = Vector3::from(cfg.target.s_r_desired);
        tick.features.is_some_and(|fs| {
            (s_r_des - fs.s_r).amax() < cfg.modes.aligned_rot_tol_rad
                && (self.s_t_des - fs.s_t(self.c_scale)).amax() < cfg.modes.aligned_trans_tol_m
        })
    }

    /// Entry: the scale C is provisional again until the next first contact, and the
    /// references start over.
    pub(in crate::control) fn enter_align(&mut self) {
        self.ibvs.reset();
        self.c_scale = self.cfg.target.marker_diagonal_m;
        self.s_t_des = Self::align_reference(&self.cfg);
        self.t0_s = None;
    }
}
