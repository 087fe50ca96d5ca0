//! Track: press on the surface with f_d. From first contact t0 the RISATE filter moves
//! s_z,d (paper Sec. V, eq. 11), IBVS runs with the paper's contact gains, and on our
//! force path the position controller is told the measured reaction, fed f_d forward and
//! leans the yaw setpoint against the contact's moment.

use super::{Decision, ModeInputs, ModeMachine};
use crate::config::ForcePath;
use crate::control::{smoothstep, wrap_angle, ControlLoop, DepthReference, LoopInput, Tick};
use crate::filter::{FilterInput, ImpedanceFilter};
use crate::stiffness::StiffnessEstimator;
use aerotouch_model::GRAVITY_MPS2;
use aerotouch_proto::{Jet, Mode, ModeCommand as C, TransitionReason as R};
use nalgebra::{Matrix3, Vector3};

/// What the force feed-forward hands the position controller: an acceleration (its a_d)
/// and a velocity its damping acts toward (its v_ff).
#[derive(Debug, Clone, Copy, Default)]
pub(in crate::control) struct Feedforward {
    pub accel: Vector3<f64>,
    pub velocity: Vector3<f64>,
}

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
                let w = smoothstep(time_s - t0, self.cfg.modes.touchdown_blend_s).value();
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

    /// The feed-forward that presses with f_d (track, our force path): an acceleration and a
    /// velocity for the position controller, zero elsewhere.
    ///
    /// - Along the tool axis n_f, f through the inverse of the flight controller's attitude
    ///   response 1/(1 + τ_a·s·e^{sT}): (f + τ_a·ḟ(t + T))/m_n, ḟ(t + T) ≈ ḟ + T·f̈
    ///   (τ_a = `attitude_lag_s`, T = `attitude_delay_s`), with f = w·f_d rising from
    ///   nothing at t0 (before track nothing is fed forward) to f_d, w the smoothstep of
    ///   (t − t0)/T_b over `modes.touchdown_blend_s` = T_b (w = 1 for T_b = 0); f's jet is
    ///   the product's whole (the control loop's `smoothstep`).
    /// - With `position.spring_feedforward`, plus the spring's motion that f asks for,
    ///   ĉ·[K_v·(ḟ + T_v·f̈) + c_m·(f̈ + τ_a·(f⃛ + T·f⁗))]: the normal's damping K_v acts toward
    ///   the tip's velocity ḟ/k̂_e (predicted T_v = `contact_velocity_lead_s` ahead, as the
    ///   lead predicts the vehicle's) instead of toward rest, and a share c_m =
    ///   `contact_inertia_feedforward` of the spring's inertia goes through the attitude's
    ///   inverse; ĉ = 1/k̂_e is the compliance estimated since t0 ([`StiffnessEstimator`]),
    ///   zero until the tip has moved (docs/control-law.md, "The spring's motion fed
    ///   forward").
    /// - With `position.lever_feedforward`, the lever's motion: the acceleration the
    ///   vehicle makes along n_f, A = f/m_n + ĉ·(K_v·ḟ + c_m·f̈), tilts its thrust by
    ///   (b3 × n_f)·A/g, which swings the arm's base r_b about the centre of mass; the
    ///   centre of mass moves against that swing, v = −((b3 × n_f) × r_b)·Ȧ/g with its
    ///   rate as the acceleration, across the tool axis only (along it the swing is part
    ///   of the spring's depth, which k̂_e measures), so that the base and the pinned tip
    ///   stay put (docs/control-law.md, "The tilt's lever and the attitude's delay").
    pub(in crate::control) fn force_feedforward(
        &self,
        mode: Mode,
        jet: Option<Jet>,
        time_s: f64,
        tick: &Tick,
    ) -> Feedforward {
        let p = &self.cfg.position;
        match (mode, jet, self.cfg.force_path, self.t0_s) {
            (Mode::Track, Some(j), ForcePath::Feedforward, Some(t0)) => {
                let [f, f_rate, f2, f3, f4] = smoothstep(time_s - t0, self.cfg.modes.touchdown_blend_s).mul(&j).0;
                let (tau, delay, m) = (p.attitude_lag_s, p.attitude_delay_s, p.nominal_mass_kg);
                let c = if p.spring_feedforward {
                    self.stiffness.compliance_mpn()
                } else {
                    0.0
                };
                let (kv, c_m) = (p.contact_kv[0], p.contact_inertia_feedforward);
                // The spring's motion: the tip ḟ/k̂ faster (where K_v damps toward, T_v ahead)
                // and a share of its inertia m·f̈/k̂, through the attitude's inverse.
                let inverse = |x: [f64; 3]| attitude_inverse(x, tau, delay);
                let spring = c * (c_m * inverse([f2, f3, f4]) + kv * (f_rate + p.contact_velocity_lead_s * f2));
                let n = tick.optical_axis(&self.cfg.arm);
                let push = n * (inverse([f, f_rate, f2]) / m + spring);
                if !p.lever_feedforward {
                    return Feedforward {
                        accel: push,
                        velocity: Vector3::zeros(),
                    };
                }
                let swing = lever_swing(&tick.r_ib, &n, &self.cfg.arm.p_ba());
                let a_rate = f_rate / m + c * (kv * f2 + c_m * f3);
                let a_accel = f2 / m + c * (kv * f3 + c_m * f4);
                Feedforward {
                    accel: push - swing * (a_accel / GRAVITY_MPS2),
                    velocity: -swing * (a_rate / GRAVITY_MPS2),
                }
            }
            _ => Feedforward::default(),
        }
    }
}

/// x(t) through the inverse of the flight controller's attitude response
/// 1/(1 + τ·s·e^{sT}) (its angle P loop, τ = 1/MC_PITCH_P, around inner loops that act as
/// a delay T): x + τ·ẋ(t + T), with ẋ(t + T) ≈ ẋ + T·ẍ from x's jet `[x, ẋ, ẍ]`.
pub(in crate::control) fn attitude_inverse(x: [f64; 3], tau_s: f64, delay_s: f64) -> f64 {
    x[0] + tau_s * (x[1] + delay_s * x[2])
}

/// The arm base's velocity across the tool axis n (world, unit) per unit of Ȧ/g, A the
/// vehicle's acceleration along n: the thrust tilts toward n by (b3 × n)·A/g (b3 the body
/// z axis; n's part along b3 is collective thrust, which does not tilt), which turns the
/// base r_b about the centre of mass at ((b3 × n) × r_b)·Ȧ/g. Along n that swing moves
/// the tip into the spring and is part of the depth the stiffness estimate measures; across
/// n it drags the pinned tip along the board, and the centre of mass moving at minus it
/// keeps the base still.
pub(in crate::control) fn lever_swing(
    world_from_body: &Matrix3<f64>,
    n: &Vector3<f64>,
    base_in_body: &Vector3<f64>,
) -> Vector3<f64> {
    let b3 = world_from_body * Vector3::z();
    let swing = b3.cross(n).cross(&(world_from_body * base_in_body));
    swing - n * n.dot(&swing)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    /// An angle P loop (τ = 0.15 s) around inner loops that delay by T = 0.045 s,
    /// ẏ(t) = (u(t − T) − y(t − T))/τ, i.e. 1/(1 + τ·s·e^{sT}), driven by a 1 Hz sine through
    /// the inverse: with T it follows the sine to a few per cent, the first-order inverse
    /// (T = 0) leaves about a fifth of it (0.03 and 0.23 from the transfer functions).
    #[test]
    fn the_attitude_inverse_undoes_an_angle_loop_around_a_delay() {
        let (tau, delay, hz): (f64, f64, f64) = (0.15, 0.045, 1.0);
        let w = 2.0 * std::f64::consts::PI * hz;
        let error = |t_inverse: f64| {
            let dt: f64 = 1e-4;
            let lag = (delay / dt).round() as usize;
            let (mut u_hist, mut y_hist) = (vec![0.0; lag + 1], vec![0.0; lag + 1]);
            let mut y = 0.0;
            let mut worst: f64 = 0.0;
            for i in 0..60_000 {
                let t = i as f64 * dt;
                let x = [(w * t).sin(), w * (w * t).cos(), -w * w * (w * t).sin()];
                let u = attitude_inverse(x, tau, t_inverse);
                u_hist.push(u);
                y_hist.push(y);
                let (u_late, y_late) = (u_hist[u_hist.len() - 1 - lag], y_hist[y_hist.len() - 1 - lag]);
                y += (u_late - y_late) / tau * dt;
                if t > 4.0 {
                    worst = worst.max((y - ((w * (t + dt)).sin())).abs());
                }
            }
            worst
        };
        let (with, without) = (error(delay), error(0.0));
        assert!(with < 0.06, "with the delay: {with}");
        assert!(without > 0.15, "first-order inverse: {without}");
    }

    /// Tilting the thrust by (b3 × n)·ε, as an acceleration ε·g along n asks, while the centre
    /// of mass moves by −ε·`lever_swing` leaves the arm base where it was across n, to
    /// first order in ε (checked with the finite rotation, for boards square, tilted and
    /// yawed and a vehicle already tilted).
    #[test]
    fn the_lever_keeps_the_arm_base_still_across_the_tool_axis() {
        let base = Vector3::new(0.12, 0.0, -0.08);
        for (tilt_deg, yaw_deg, roll, pitch) in
            [(0.0, 0.0, 0.0, 0.0), (15.0, 0.0, 0.02, 0.05), (-15.0, 20.0, -0.03, 0.1)]
        {
            let (tilt, yaw) = (f64::to_radians(tilt_deg), f64::to_radians(yaw_deg));
            let n = Rotation3::from_euler_angles(0.0, 0.0, yaw) * Vector3::new(tilt.cos(), 0.0, tilt.sin());
            let r = *Rotation3::from_euler_angles(roll, pitch, yaw).matrix();
            let swing = lever_swing(&r, &n, &base);
            let b3 = r * Vector3::z();
            for eps in [1e-3, 1e-4] {
                let turned = Rotation3::from_scaled_axis(b3.cross(&n) * eps) * (r * base);
                let moved = turned - r * base - swing * eps;
                let across = (moved - n * n.dot(&moved)).norm();
                assert!(across < 0.2 * eps * eps, "tilt {tilt_deg}°, ε {eps}: {across} m across");
            }
            if tilt_deg == 0.0 && roll == 0.0 {
                // Square to a vertical board the base drops by 0.12·ε: the centre of mass rises.
                assert!((swing - Vector3::new(0.0, 0.0, -0.12)).norm() < 1e-12, "{swing}");
            }
        }
    }
}
