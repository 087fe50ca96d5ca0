//! Track: press on the surface with f_d. From first contact t0 the RISATE filter moves
//! s_z,d (paper Sec. V, eq. 11), IBVS runs with the paper's contact gains, and on our
//! force path the position controller is told the measured reaction, fed f_d forward and
//! leans the yaw setpoint against the contact's moment.

use super::{Decision, ModeInputs, ModeMachine};
use crate::config::ForcePath;
use crate::control::{smoothstep, wrap_angle, ControlLoop, DepthReference, LoopInput, Tick};
use crate::filter::{FilterInput, ImpedanceFilter};
use crate::stiffness::StiffnessEstimator;
use aerotouch_proto::{Jet, Mode, ModeCommand as C, TransitionReason as R};
use nalgebra::Vector3;

/// The most the contact yaw compensation leans the yaw setpoint away from yaw_d, rad
/// (17°): a bound on what a bad force reading can ask of the flight controller. At 3 N
/// (S/K ≈ 3.4 with the default arm and yaw stiffness) it covers deviations up to 5°; the
/// long presses on the results page stay within 0.3°.
const MAX_CONTACT_YAW_LEAN_RAD: f64 = 0.3;

/// Displaced (slid or turned beyond the limits: checked first, so that a push ends in this
/// retreat before it takes the features out of view), features lost, detached longer than
/// `max_detach_s`, or a stop command (the
/// supervisor's too, after its ramp-down): retreat. A shorter detachment is no mode
/// change: by Theorem 1 (z_f,d > 0) the filter drives the tool back onto the surface.
pub(in crate::control) fn next(m: &ModeMachine, input: &ModeInputs) -> Decision {
    if input.displaced {
        return (Some((Mode::Retreat, R::Displaced)), None);
    }
    if !input.features_fresh {
        return (Some((Mode::Retreat, R::FeatureLoss)), None);
    }
    if m.detached_for_s > m.params.max_detach_s {
        return (Some((Mode::Retreat, R::ContactLost)), None);
    }
    match input.command {
        Some(C::Retreat | C::Hold) => (Some((Mode::Retreat, R::Commanded)), None),
        Some(c @ (C::Align | C::Approach)) => (None, Some(m.not_applicable(c))),
        None => (None, None),
    }
}

impl ControlLoop {
    /// Entry at t0: latch C so that s_z(t0) = l_cee, re-initialize s_t,d from the new
    /// s_t, and start the filter with s_z,d(t0) = s_z(t0).
    pub(in crate::control) fn enter_track(&mut self, tick: &Tick, input: &LoopInput) {
        let cfg = self.cfg;
        if let Some(fs) = tick.features {
            self.c_scale = fs.scale_for_depth(cfg.arm.l_cee());
            self.s_t_des = fs.s_t(self.c_scale);
        }
        self.t0_s = Some(input.time_s);
        self.stiffness = StiffnessEstimator::new();
        self.track_anchor = Some((input.state.position_m, tick.euler.z));
        let start = input.force_ref;
        self.filter = Some(ImpedanceFilter::start(
            cfg.filter_params(),
            &FilterInput {
                force_n: input.force_n,
                force_rate_est_nps: tick.force_rate,
                desired_n: start.value(),
                desired_rate_nps: start.rate(),
                s_z: self.s_t_des.z,
            },
        ));
    }

    /// Guard: the vehicle has slid along the surface (its displacement from first contact
    /// with the part along the surface's normal taken out) or turned in yaw beyond the
    /// limits, or the features are about to leave the image. Pressing moves it along the
    /// normal only (the filter's depth), so what moves it across is a push the loop did not
    /// hold.
    pub(in crate::control) fn displaced(&self, tick: &Tick, input: &LoopInput) -> bool {
        let Some((at, yaw)) = self.track_anchor else {
            return false;
        };
        let m = &self.cfg.modes;
        let normal = self
            .surface_normal_world
            .unwrap_or_else(|| -tick.optical_axis(&self.cfg.arm));
        let moved = input.state.position_m - at;
        let slide = (moved - normal * moved.dot(&normal)).norm();
        let camera = &self.cfg.camera;
        let (w, h, margin) = (
            f64::from(camera.width_px),
            f64::from(camera.height_px),
            m.min_edge_margin_px,
        );
        let near_edge = tick.fresh
            && tick.features.is_some_and(|fs| {
                fs.points.iter().any(|p| {
                    let px = camera.project(p);
                    px.x < margin || px.y < margin || px.x > w - margin || px.y > h - margin
                })
            });
        slide > m.max_slide_m || wrap_angle(tick.euler.z - yaw).abs() > m.max_yaw_deviation_rad || near_edge
    }

    /// s_z,d and ṡ_z,d from the filter (eq. 11) and its ẑ_f; held without a filter or a
    /// reference.
    pub(in crate::control) fn track_reference(
        &mut self,
        tick: &Tick,
        input: &LoopInput,
        jet: Option<Jet>,
        s_z: f64,
        dt: f64,
    ) -> DepthReference {
        match (self.filter.as_mut(), jet) {
            (Some(filter), Some(j)) => {
                let f = filter.update(
                    &FilterInput {
                        force_n: input.force_n,
                        force_rate_est_nps: tick.force_rate,
                        desired_n: j.value(),
                        desired_rate_nps: j.rate(),
                        s_z,
                    },
                    dt,
                );
                DepthReference {
                    s_z_d: f.s_d,
                    rate: f.s_d_rate,
                    z_f: Some(f.z_f),
                }
            }
            _ => DepthReference::hold(self.s_t_des.z),
        }
    }

    /// The contact reaction as a known force for the position observer: the measured
    /// reaction along −tool axis, so a touch is yielded to, not fought; in track with the
    /// paper's force path zero (the observer compensates it, which is what makes the
    /// vehicle a stiff position source at low frequency in the paper's loop).
    pub(in crate::control) fn known_force(&self, mode: Mode, force_n: f64, tick: &Tick) -> Vector3<f64> {
        if mode == Mode::Track && self.cfg.force_path == ForcePath::Paper {
            return Vector3::zeros();
        }
        -tick.optical_axis(&self.cfg.arm) * force_n
    }

    /// The known contact reaction's moment about the centre of mass (world), for the
    /// position controller's moment channel: in track with our force path (where the
    /// thrust-direction channel runs too), blended in over `modes.touchdown_blend_s` from
    /// t0 like the force feed-forward, so that entering track does not step the command;
    /// zero elsewhere (a retreat is flown without it: a prediction it cannot check must not
    /// push toward the surface).
    pub(in crate::control) fn contact_moment(
        &self,
        mode: Mode,
        force_n: f64,
        time_s: f64,
        tick: &Tick,
    ) -> Vector3<f64> {
        match (mode, self.cfg.force_path, self.t0_s) {
            (Mode::Track, ForcePath::Feedforward, Some(t0)) => {
                let (w, _) = smoothstep(time_s - t0, self.cfg.modes.touchdown_blend_s);
                let lever = tick.r_ib * self.cfg.arm.tip_in_body(&tick.theta);
                lever.cross(&self.known_force(mode, force_n, tick)) * w
            }
            _ => Vector3::zeros(),
        }
    }

    /// The yaw setpoint for the flight controller. Pressing on a surface (track, our force
    /// path), the contact force F·(−n) on the tip's lever r turns a vehicle yawed by δψ
    /// further, by S·δψ with S = F·((e_z × r) × (−n))_z (F·l for a tip l ahead of the centre
    /// of mass, n the tool axis); the flight controller returns K·δψ, K =
    /// `position.yaw_stiffness_nm_per_rad`. On this vehicle S > K from F ≈ 1 N: the yaw
    /// buckles like a stick pushed against a wall, held back by the tip's friction and the
    /// flight controller's rate integrator (docs/results.md, `long-press`). So
    /// the setpoint leans against the deviation from yaw_d by (S/K)·δψ, which cancels the
    /// contact's stiffness and leaves the flight controller's own; the lean is bounded by
    /// `MAX_CONTACT_YAW_LEAN_RAD`.
    pub(in crate::control) fn contact_yaw_setpoint(&self, mode: Mode, tick: &Tick, force_n: f64, yaw_d: f64) -> f64 {
        let cfg = self.cfg;
        let k = cfg.position.yaw_stiffness_nm_per_rad;
        if mode != Mode::Track || cfg.force_path != ForcePath::Feedforward || k <= 0.0 {
            return yaw_d;
        }
        let lever = tick.r_ib * cfg.arm.tip_in_body(&tick.theta);
        let push = -tick.optical_axis(&cfg.arm) * force_n.max(0.0);
        let s = Vector3::z().cross(&lever).cross(&push).z;
        let deviation = wrap_angle(tick.euler.z - yaw_d);
        yaw_d - (s.max(0.0) / k * deviation).clamp(-MAX_CONTACT_YAW_LEAN_RAD, MAX_CONTACT_YAW_LEAN_RAD)
    }

    /// The acceleration that pushes with f_d along the tool axis (track, feed-forward force
    /// path): n_f·(f + τ_a·ḟ)/m_n, f through the inverse of the nominal attitude lag, with
    /// f = w·f_d rising from nothing at t0 (before track nothing is fed forward) to f_d, w the
    /// smoothstep of (t − t0)/T over `modes.touchdown_blend_s` = T (w = 1 for T = 0).
    /// With `position.spring_feedforward`, plus the spring's motion that f asks for,
    /// ĉ·[K_v·(ḟ + T·f̈) + c_m·(f̈ + τ_a·f⃛)]: the normal's damping K_v acts toward the
    /// tip's velocity ḟ/k̂_e (predicted T = `contact_velocity_lead_s` ahead, as the lead
    /// predicts the vehicle's) instead of toward rest, and a share c_m =
    /// `contact_inertia_feedforward` of the spring's inertia goes through the lag's inverse;
    /// ĉ = 1/k̂_e is the compliance estimated since t0 ([`StiffnessEstimator`]), zero until
    /// the tip has moved (docs/control-law.md, "The spring's motion fed forward").
    pub(in crate::control) fn force_feedforward(
        &self,
        mode: Mode,
        jet: Option<Jet>,
        time_s: f64,
        tick: &Tick,
    ) -> Vector3<f64> {
        let p = &self.cfg.position;
        match (mode, jet, self.cfg.force_path, self.t0_s) {
            (Mode::Track, Some(j), ForcePath::Feedforward, Some(t0)) => {
                let (w, w_rate) = smoothstep(time_s - t0, self.cfg.modes.touchdown_blend_s);
                let f = w * j.value();
                let f_rate = w * j.rate() + w_rate * j.value();
                // The spring's motion: the tip ḟ/k̂ faster (where K_v damps toward, T ahead)
                // and a share of its inertia m·f̈/k̂, through the lag's inverse.
                let (f2, f3) = (w * j.0[2], w * j.0[3]);
                let c = if p.spring_feedforward {
                    self.stiffness.compliance_mpn()
                } else {
                    0.0
                };
                let spring = c
                    * (p.contact_inertia_feedforward * (f2 + p.attitude_lag_s * f3)
                        + p.contact_kv[0] * (f_rate + p.contact_velocity_lead_s * f2));
                tick.optical_axis(&self.cfg.arm) * ((f + p.attitude_lag_s * f_rate) / p.nominal_mass_kg + spring)
            }
            _ => Vector3::zeros(),
        }
    }
}
