//! Disturbance-observer-based position controller (ref. [22], reconstructed from
//! docs/control-law.md) producing an attitude and thrust setpoint, as the paper sends to its
//! Pixhawk 4.
//!
//! Per axis, with the nominal model p̈ = u:
//! - u_c = p̈_d + R·K_v·Rᵀ·(c_ff·ṗ_d + v_ff − ṗ − T·n·(n·â)) + R·K_p·Rᵀ·(p_d − p), R = I in free
//!   flight and the contact frame when pressing on a surface ([`gain_frame`]), where the
//!   gains are `contact_kp`/`contact_kv` and T = `contact_velocity_lead_s` (0 in free
//!   flight): â is the acceleration the nominal model expects now, so along the normal n
//!   the damping acts on the velocity T ahead, and with T = τ_a it is not delayed by the
//!   attitude loop's lag; c_ff = `velocity_feedforward`, and v_ff a velocity fed forward in
//!   full (in track, the tilt's lever: the control loop's `force_feedforward`)
//! - d̂ = Q[s²·p] − Q[G_a·u + F_k/m_n + a_θ],  Q(s) = a0 / ((τs)² + a1·τs + a0)
//! - u = u_c − d̂ − a_M − L[a_θ − G_a·a_M],  L(s) = 1/(τ_c·s + 1)
//!
//! Q[s²·p] is realized without differentiating p: z = Q[p] with
//! z̈ = (a0/τ²)(p − z) − (a1/τ)·ż, and Q[s²·p] = z̈. The second term is the acceleration
//! the nominal model expects: the acceleration actually commanded (after the tilt and
//! thrust limits, so saturation does not wind the observer up) through the attitude loop's
//! first-order lag G_a(s) = 1/(τ_a·s + 1), plus a known external force F_k (the measured
//! contact reaction outside track), which is then yielded to rather than compensated. The thrust vector F = m_n·(u + g·e3) gives the attitude (body z
//! along F, heading from the yaw setpoint) and the normalized thrust |F|/T_max.
//!
//! The contact moment's tilt (pressing on a surface only). The tool's reaction acts below
//! the centre of mass, so the contact force tilts the vehicle against the flight
//! controller's stiffness K (MC_PITCH_P × MC_PITCHRATE_P × the unit torque), its rate
//! integrator removes that tilt over T_w = MC_PITCHRATE_P / MC_PITCHRATE_I, and
//! meanwhile the tilted thrust pushes on the surface. For PX4's attitude and rate loops
//! the tilt under a moment M is θ = G_a(s) · T_w·s/(T_w·s + 1) · M/K (the loops' roots are
//! MC_PITCH_P and MC_PITCHRATE_I/MC_PITCHRATE_P; the inertia aside). Two channels
//! compensate it:
//! - a_M, the moment channel: the measured reaction's moment M about the centre of mass
//!   gives a_M = |G_a·u + g·e3| · (washout[M/K] × b3), compensated at once: through the
//!   same lag G_a the command meets the tilt as it comes, with no attitude measurement
//!   and its noise in the path (`attitude_stiffness_nm_per_rad`, `attitude_washout_s`);
//! - a_θ, the thrust-direction channel: the acceleration the thrust adds because the
//!   vehicle does not point where the nominal model says, a_θ = |G_a·u + g·e3|·(R·e3) −
//!   (G_a·u + g·e3) with R the measured attitude. Less the moment channel's prediction
//!   G_a·a_M, it is what the model misses (a flight controller other than the one
//!   assumed, the tip's friction's own moment), compensated through the first-order L.
//!   a_θ is part of the observer's nominal model, so the observer does not count it twice
//!   (without the channel, G_a·a_M takes its place there).
//!
//! With the moment channel τ_c = 1 s: the tilt's fast part no longer goes through L, and a
//! faster L fed the ≈ 1 Hz contact mode's own pitching back (docs/results.md,
//! `error-sources`, and the τ_c rows of `sensitivity-tilt`). Without the moment channel the
//! pitching damped that mode; with it the velocity lead does (docs/control-law.md, "What
//! limits the force loop's bandwidth").
//!
//! Across the board (along its horizontal tangent) d̂ is held, pressing on a surface, at
//! its value when the tool touched (`hold_disturbance_across`): there the tip's friction,
//! which creeps like a damper of μ·F_n/v_slip ≈ 20–75 N·s/m, is most of what the observer
//! would learn, and cancelling a damper through Q's lag leaves an added mass of ≈ 2τ·c
//! (30–100 kg on a 2.8 kg vehicle) that the soft horizontal gains and IBVS's integration
//! turn into a slowly growing oscillation of ≈ 20 s period: with a bare tip and the free
//! flight's damping across (K_v 2.2) 8 of 9 presses of two minutes left track after
//! 54–109 s (docs/results.md, `long-press`). The contact damping across (K_v 8) removes
//! that oscillation, but an observer free across the board still learns the tip's
//! friction while a gust slides the vehicle and pushes with it once the tip sticks again,
//! until the force's low phase lets the tip slip (a bare tip in turbulence, `wind`). A
//! horizontal disturbance that changes while the tool presses (a gust, a push) is then
//! met by the position gains alone, and the tip's friction helps hold it.

use aerotouch_model::{AttitudeSetpoint, GRAVITY_MPS2};
use aerotouch_proto::param::Spec;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// The controller's gains and limits (`[controller.position]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PositionGains {
    /// K_p, K_v per world axis (x, y, z), outside track.
    pub kp: [f64; 3],
    pub kv: [f64; 3],
    /// K_p, K_v pressing on a surface, along the contact frame's axes (normal, across the
    /// board, along its slope; [`gain_frame`]). Across the board the default damps hard
    /// (K_v 8) and stays soft in K_p: the damping loads the tip only while the vehicle
    /// slides, a stiffness loads the pinned tip statically (docs/control-law.md).
    pub contact_kp: [f64; 3],
    pub contact_kv: [f64; 3],
    /// Pressing on a surface, the velocity the K_v term acts on is the one predicted this
    /// far ahead, v + T·â with â the nominal model's acceleration plus d̂, s (0: v itself).
    pub contact_velocity_lead_s: f64,
    /// c_ff: the share of ṗ_d fed forward, in [0, 1] (0: track the integrated p_Ib,d only).
    pub velocity_feedforward: f64,
    /// Q filter time constant τ and coefficients (a1, a0).
    pub dob_tau_s: f64,
    pub dob_a1: f64,
    pub dob_a0: f64,
    /// τ_a: the nominal model's first-order lag from commanded to actual acceleration, s.
    pub attitude_lag_s: f64,
    /// T: how much of that lag is the flight controller's inner loops (its rate loop and
    /// the motors, inside the angle loop), which delay rather than smooth, s. Its attitude
    /// follows the setpoint as 1/(1 + τ_a·s·e^{sT}) (the angle P loop, τ_a = 1/MC_PITCH_P,
    /// around a delay T); f_d's feed-forward inverts that from f_d's jet (the control
    /// loop's `force_feedforward`, docs/control-law.md). 0: the first-order lag alone.
    pub attitude_delay_s: f64,
    /// τ_c of the thrust-direction channel, s (0 disables it): pressing on a surface, the
    /// acceleration the measured attitude adds to the nominal model's (see the module
    /// docs), low-passed with τ_c and compensated.
    pub thrust_direction_tau_s: f64,
    /// Pressing on a surface, hold d̂ across the board (see the module docs).
    pub hold_disturbance_across: bool,
    /// The flight controller's roll and pitch stiffness against a moment, N·m/rad:
    /// MC_PITCH_P × MC_PITCHRATE_P × the airframe's unit roll/pitch torque (PX4's defaults
    /// on an S500: 6.5 × 0.18 × 7.2 N·m = 8.4). Pressing on a surface, the contact moment's
    /// tilt is predicted from the measured force with it (the moment channel, see the
    /// module docs); 0 disables that prediction.
    pub attitude_stiffness_nm_per_rad: f64,
    /// How long the flight controller's rate integrator takes to remove a steady moment's
    /// tilt, s: MC_PITCHRATE_P / MC_PITCHRATE_I (0.18 / 0.15 = 1.2 s), the slow root of
    /// the attitude and rate loops' response to a moment.
    pub attitude_washout_s: f64,
    /// The flight controller's yaw stiffness, N·m/rad: the torque it returns per radian of
    /// yaw setpoint error, MC_YAW_P × MC_YAWRATE_P × the airframe's unit yaw torque (PX4's
    /// defaults on an S500: 2.8 × 0.2 × 0.96 N·m = 0.54). Pressing on a surface, the
    /// contact force turns a yawed vehicle further and the yaw setpoint leans against that
    /// by this (the control loop's `contact_yaw_setpoint`); 0 disables it.
    pub yaw_stiffness_nm_per_rad: f64,
    /// Pressing on a surface with our force path, feed forward the spring's motion that f_d
    /// asks for: the tip ḟ_d/k̂_e faster, K_v damping toward that velocity, with k̂_e the
    /// contact's stiffness estimated while pressing ([`crate::stiffness`]).
    pub spring_feedforward: bool,
    /// The share of the spring's inertial force m_n·f̈_d/k̂_e fed forward with it, in [0, 1]
    /// (docs/control-law.md, "The spring's motion fed forward").
    pub contact_inertia_feedforward: f64,
    /// Pressing on a surface with our force path, feed forward the motion of the centre of
    /// mass that keeps the arm's base still while f_d's feed-forward tilts the vehicle: the
    /// base sits ahead of the centre of mass, the tilt swings it along the board, and the
    /// pinned tip's friction would carry that (docs/control-law.md, "The tilt's lever and the attitude's delay").
    pub lever_feedforward: bool,
    /// Bound on |d̂| per axis, m/s² (0 disables the observer).
    pub max_disturbance_mps2: f64,
    /// The controller's model of the vehicle.
    pub nominal_mass_kg: f64,
    /// Total thrust at full throttle (normalized thrust 1.0), N.
    pub max_thrust_n: f64,
    /// Largest tilt of the thrust vector from vertical, deg.
    pub max_tilt_deg: f64,
    /// Bound on the horizontal and vertical commanded acceleration, m/s².
    pub max_accel_mps2: f64,
    /// Bound on the velocity setpoint the loop integrates into p_d, m/s.
    pub max_speed_mps: f64,
    /// The loop keeps p_d within this distance of the vehicle (no wind-up when the vehicle
    /// cannot follow), m.
    pub max_position_error_m: f64,
}

impl PositionGains {
    pub const PARAMS: &'static [Spec] = &[
        Spec::positive("kp", "1/s²"),
        Spec::positive("kv", "1/s"),
        Spec::positive("contact_kp", "1/s²"),
        Spec::positive("contact_kv", "1/s"),
        Spec::non_negative("contact_velocity_lead_s", "s"),
        Spec::within("velocity_feedforward", "", 0.0, 1.0),
        Spec::positive("dob_tau_s", "s"),
        Spec::positive("dob_a1", ""),
        Spec::positive("dob_a0", ""),
        Spec::non_negative("attitude_lag_s", "s"),
        Spec::within("attitude_delay_s", "s", 0.0, 0.2),
        Spec::non_negative("thrust_direction_tau_s", "s"),
        Spec::non_negative("attitude_stiffness_nm_per_rad", "N·m/rad"),
        Spec::positive("attitude_washout_s", "s"),
        Spec::non_negative("yaw_stiffness_nm_per_rad", "N·m/rad"),
        Spec::within("contact_inertia_feedforward", "", 0.0, 1.0),
        Spec::non_negative("max_disturbance_mps2", "m/s²"),
        Spec::positive("nominal_mass_kg", "kg"),
        Spec::positive("max_thrust_n", "N"),
        Spec::within("max_tilt_deg", "deg", 0.0, 60.0)
            .open_below()
            .open_above()
            .safety(),
        Spec::positive("max_accel_mps2", "m/s²").safety(),
        Spec::positive("max_speed_mps", "m/s").safety(),
        Spec::positive("max_position_error_m", "m").safety(),
    ];
}

impl Default for PositionGains {
    /// Soft horizontal gains (PX4's defaults are similar: MPC_XY_P ≈ 0.95 with
    /// MPC_XY_VEL_P_ACC ≈ 1.8). With the paper's filter gains K_p = 1–2 track; from
    /// K_p = 3 the tool bounces off the surface (docs/results.md, "Sensitivity").
    fn default() -> Self {
        PositionGains {
            kp: [1.2, 1.2, 6.0],
            kv: [2.2, 2.2, 5.0],
            contact_kp: [1.2, 1.2, 16.0],
            contact_kv: [2.2, 8.0, 8.0],
            contact_velocity_lead_s: 0.15,
            velocity_feedforward: 0.0,
            dob_tau_s: 0.7,
            dob_a1: 2.0,
            dob_a0: 1.0,
            attitude_lag_s: 0.15,
            attitude_delay_s: 0.045,
            thrust_direction_tau_s: 1.0,
            hold_disturbance_across: true,
            attitude_stiffness_nm_per_rad: 8.4,
            attitude_washout_s: 1.2,
            yaw_stiffness_nm_per_rad: 0.54,
            spring_feedforward: true,
            contact_inertia_feedforward: 0.75,
            lever_feedforward: true,
            max_disturbance_mps2: 4.0,
            nominal_mass_kg: 2.8,
            max_thrust_n: 60.0,
            max_tilt_deg: 25.0,
            max_accel_mps2: 4.0,
            max_speed_mps: 0.5,
            max_position_error_m: 0.3,
        }
    }
}

/// One tick's references and measurements (world frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionInput {
    pub p_d: Vector3<f64>,
    pub v_d: Vector3<f64>,
    /// A velocity fed forward in full besides c_ff·v_d, which K_v damps toward: in track,
    /// the lever's (the control loop's `force_feedforward`), m/s.
    pub v_ff: Vector3<f64>,
    pub a_d: Vector3<f64>,
    pub yaw_d: f64,
    pub p: Vector3<f64>,
    pub v: Vector3<f64>,
    /// External force the nominal model should include (zero: none known), N.
    pub known_force_n: Vector3<f64>,
    /// The contact normal (unit, world; the tool axis in track, square to the board),
    /// when the tool presses on a surface: the gains then act in the contact frame instead
    /// of the world's axes (see [`gain_frame`]).
    pub contact_normal: Option<Vector3<f64>>,
    /// The measured attitude (world from body), for the thrust-direction channel.
    pub world_from_body: Option<UnitQuaternion<f64>>,
    /// The known contact reaction's moment about the centre of mass (world), N·m, for the
    /// moment channel; zero: none.
    pub contact_moment_nm: Vector3<f64>,
}

impl PositionInput {
    /// Hold `p_d` with no feed-forward and no known force.
    pub fn hold(p_d: Vector3<f64>, p: Vector3<f64>, v: Vector3<f64>, yaw_d: f64) -> Self {
        PositionInput {
            p_d,
            v_d: Vector3::zeros(),
            v_ff: Vector3::zeros(),
            a_d: Vector3::zeros(),
            yaw_d,
            p,
            v,
            known_force_n: Vector3::zeros(),
            contact_normal: None,
            world_from_body: None,
            contact_moment_nm: Vector3::zeros(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionOutput {
    pub setpoint: AttitudeSetpoint,
    /// The acceleration commanded after limits (u), m/s².
    pub accel_cmd_mps2: Vector3<f64>,
    /// The disturbance estimate d̂, m/s².
    pub disturbance_mps2: Vector3<f64>,
}

/// A second-order low-pass Q with states (z, ż), integrated with semi-implicit Euler.
#[derive(Debug, Clone, Copy)]
struct QFilter {
    z: Vector3<f64>,
    zdot: Vector3<f64>,
}

impl QFilter {
    fn accel(&self, input: &Vector3<f64>, g: &PositionGains) -> Vector3<f64> {
        let tau = g.dob_tau_s;
        (input - self.z) * (g.dob_a0 / (tau * tau)) - self.zdot * (g.dob_a1 / tau)
    }

    fn step(&mut self, input: &Vector3<f64>, g: &PositionGains, dt: f64) {
        let zddot = self.accel(input, g);
        self.zdot += zddot * dt;
        self.z += self.zdot * dt;
    }
}

#[derive(Debug, Clone, Copy)]
pub struct PositionController {
    gains: PositionGains,
    q_p: Option<QFilter>,
    q_u: QFilter,
    /// G_a·u: the commanded acceleration through the nominal lag.
    u_lagged: Vector3<f64>,
    /// The thrust-direction channel's low-passed acceleration error.
    thrust_direction_error: Vector3<f64>,
    /// The moment channel: the quasi-static tilt's acceleration low-passed over the
    /// washout (what the rate integrator has removed), and the predicted acceleration
    /// through the nominal attitude lag (what the measured attitude should show of it).
    moment_removed: Vector3<f64>,
    moment_predicted: Vector3<f64>,
    /// Pressing on a surface: d̂ across the board (along its horizontal tangent) as it was
    /// when the tool touched, held there (see the module docs).
    held_across_mps2: Option<f64>,
}

impl PositionController {
    pub fn new(gains: PositionGains) -> Self {
        PositionController {
            gains,
            q_p: None,
            q_u: QFilter {
                z: Vector3::zeros(),
                zdot: Vector3::zeros(),
            },
            u_lagged: Vector3::zeros(),
            thrust_direction_error: Vector3::zeros(),
            moment_removed: Vector3::zeros(),
            moment_predicted: Vector3::zeros(),
            held_across_mps2: None,
        }
    }

    pub fn gains(&self) -> &PositionGains {
        &self.gains
    }

    /// Drops the horizontal part of the disturbance estimate (d̂_x = d̂_y = 0 now, and its
    /// rate too) and keeps the vertical part (weight and thrust-model error). Called when
    /// the tool leaves the surface: the observer has learnt the contact reaction as a
    /// disturbance, and compensating a force that is no longer there would throw the
    /// vehicle at the surface while the estimate decays (~τ). A real horizontal
    /// disturbance (wind) is forgotten with it and relearnt within ~τ. The thrust-direction
    /// channel's estimate goes too: it compensates the contact's pitching, and off the
    /// surface the observer, whose nominal model no longer includes it, takes over.
    ///
    /// `p` and `v` are the vehicle's position and velocity now; `known_force_n` is the
    /// known force the next updates will pass: the observer's state is set as if thrust
    /// had produced p̈ − F_k/m all along.
    pub fn forget_horizontal_disturbance(&mut self, p: &Vector3<f64>, v: &Vector3<f64>, known_force_n: &Vector3<f64>) {
        let g = self.gains;
        self.thrust_direction_error = Vector3::zeros();
        let Some(q_p) = self.q_p.as_ref() else {
            return;
        };
        let tau = g.dob_tau_s;
        let zddot = q_p.accel(p, &g);
        // d/dt Q[s²·p] = (a0/τ²)(ṗ − ż) − (a1/τ)·z̈
        let jerk = (v - q_p.zdot) * (g.dob_a0 / (tau * tau)) - zddot * (g.dob_a1 / tau);
        for i in 0..2 {
            self.q_u.z[i] = zddot[i];
            self.q_u.zdot[i] = jerk[i];
            self.u_lagged[i] = zddot[i] - known_force_n[i] / g.nominal_mass_kg;
        }
    }

    pub fn update(&mut self, input: &PositionInput, dt: f64) -> PositionOutput {
        let g = self.gains;
        let PositionInput {
            p_d,
            v_d,
            v_ff,
            a_d,
            yaw_d,
            p,
            v,
            known_force_n,
            contact_normal,
            world_from_body,
            contact_moment_nm,
        } = *input;
        let (p, p_d) = (&p, &p_d);
        // Q[p] starts at rest at the current position, so d̂ starts at zero.
        let q_p = self.q_p.get_or_insert(QFilter {
            z: *p,
            zdot: Vector3::zeros(),
        });
        let mut d_hat =
            (q_p.accel(p, &g) - self.q_u.z).map(|d| d.clamp(-g.max_disturbance_mps2, g.max_disturbance_mps2));
        let frame = gain_frame(contact_normal.as_ref());
        match contact_normal.as_ref().and_then(across_board) {
            Some(across) if g.hold_disturbance_across => {
                let held = *self.held_across_mps2.get_or_insert(d_hat.dot(&across));
                d_hat += across * (held - d_hat.dot(&across));
            }
            _ => self.held_across_mps2 = None,
        }
        // The acceleration the thrust adds beyond the nominal model's because the vehicle
        // does not point where the model says it does (|u_a + g·e3|·(R·e3 − b3_nominal)).
        let nominal_thrust = self.u_lagged + Vector3::z() * GRAVITY_MPS2;
        let direction_error = match world_from_body {
            Some(q) if g.thrust_direction_tau_s > 0.0 && contact_normal.is_some() => {
                (q * Vector3::z()) * nominal_thrust.norm() - nominal_thrust
            }
            _ => Vector3::zeros(),
        };
        let (kp, kv, v_fb) = match contact_normal {
            Some(n) => {
                let a_hat = self.u_lagged
                    + known_force_n / g.nominal_mass_kg
                    + self.moment_predicted
                    + self.thrust_direction_error
                    + d_hat;
                (
                    Vector3::from(g.contact_kp),
                    Vector3::from(g.contact_kv),
                    v + n * (n.dot(&a_hat) * g.contact_velocity_lead_s),
                )
            }
            None => (Vector3::from(g.kp), Vector3::from(g.kv), v),
        };
        let in_frame = |k: &Vector3<f64>, e: Vector3<f64>| frame * k.component_mul(&(frame.transpose() * e));
        let u_c = a_d + in_frame(&kv, v_d * g.velocity_feedforward + v_ff - v_fb) + in_frame(&kp, p_d - p);
        // The moment channel: the tilt the contact moment gives against the flight
        // controller's stiffness, less what its rate integrator has removed (a washout),
        // compensated at once; the measured attitude's part of it is taken out of the
        // thrust-direction channel, which then corrects only what the prediction misses.
        let moment_accel = match contact_normal {
            Some(_) if g.attitude_stiffness_nm_per_rad > 0.0 => {
                let b3 = nominal_thrust.normalize();
                let tilt = (contact_moment_nm - b3 * b3.dot(&contact_moment_nm)) / g.attitude_stiffness_nm_per_rad;
                let quasi_static = tilt.cross(&b3) * nominal_thrust.norm();
                lag_toward(&mut self.moment_removed, &quasi_static, g.attitude_washout_s, dt);
                quasi_static - self.moment_removed
            }
            _ => {
                self.moment_removed = Vector3::zeros();
                self.moment_predicted = Vector3::zeros();
                Vector3::zeros()
            }
        };
        let measured_tilt = g.thrust_direction_tau_s > 0.0 && contact_normal.is_some() && world_from_body.is_some();
        if g.thrust_direction_tau_s > 0.0 {
            let residual = if measured_tilt {
                direction_error - self.moment_predicted
            } else {
                Vector3::zeros()
            };
            lag_toward(
                &mut self.thrust_direction_error,
                &residual,
                g.thrust_direction_tau_s,
                dt,
            );
        }
        let u = limit_accel(&(u_c - d_hat - moment_accel - self.thrust_direction_error), &g);
        lag_toward(&mut self.moment_predicted, &moment_accel, g.attitude_lag_s, dt);
        // Advance both Q filters with this tick's inputs (Q[G_a·u]'s output is its z).
        q_p.step(p, &g, dt);
        lag_toward(&mut self.u_lagged, &u, g.attitude_lag_s, dt);
        // The tilt the model expects: as measured where the thrust-direction channel runs,
        // as the moment channel predicts it elsewhere (so the observer does not learn it too).
        let tilt_accel = if measured_tilt {
            direction_error
        } else {
            self.moment_predicted
        };
        let nominal_accel = self.u_lagged + known_force_n / g.nominal_mass_kg + tilt_accel;
        self.q_u.step(&nominal_accel, &g, dt);

        let thrust_vec = (u + Vector3::z() * GRAVITY_MPS2) * g.nominal_mass_kg;
        let thrust_n = thrust_vec.norm();
        let b3 = thrust_vec / thrust_n;
        let heading = Vector3::new(yaw_d.cos(), yaw_d.sin(), 0.0);
        let b2 = b3.cross(&heading).normalize();
        let b1 = b2.cross(&b3);
        let r = Matrix3::from_columns(&[b1, b2, b3]);
        let q = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(r));
        PositionOutput {
            setpoint: AttitudeSetpoint {
                world_from_body: q,
                thrust: (thrust_n / g.max_thrust_n).clamp(0.0, 1.0),
            },
            accel_cmd_mps2: u,
            disturbance_mps2: d_hat,
        }
    }
}

/// One step of the first-order lag 1/(τs + 1) from `state` toward `target`, exact for a
/// target held over the step; τ ≤ 0 is no lag.
fn lag_toward(state: &mut Vector3<f64>, target: &Vector3<f64>, tau_s: f64, dt: f64) {
    if tau_s > 0.0 {
        *state += (target - *state) * (1.0 - (-dt / tau_s).exp());
    } else {
        *state = *target;
    }
}

/// The axes the gains act along, as the columns of a rotation (world from gain frame).
///
/// In free flight the world's: x and y (the soft horizontal gains), z (the stiff vertical
/// ones). Pressing on a surface with normal n, the frame turns about the horizontal
/// tangent t_h = e3 × n / |e3 × n| so that its first axis is n and its third the tangent
/// t_v = n × t_h that climbs along the surface: the soft gains act along the normal (the
/// force path) and across the board horizontally, the stiff ones along the board's slope.
/// On a vertical board this is the world frame. With world-axis gains on a tilted board
/// the vehicle's answer to the normal force would not be along the normal — z resists,
/// x yields — and the tip would slide: its friction then damped the loop on boards tilted
/// back and drove it on boards tilted forward (docs/results.md, the tilt and friction
/// sweeps). A normal within 30° of vertical (a floor or a ceiling, which the world does
/// not model) keeps the world frame.
pub fn gain_frame(contact_normal: Option<&Vector3<f64>>) -> Matrix3<f64> {
    match contact_normal.and_then(|n| Some((n, across_board(n)?))) {
        Some((n, t_h)) => Matrix3::from_columns(&[*n, t_h, n.cross(&t_h)]),
        None => Matrix3::identity(),
    }
}

/// The board's horizontal tangent t_h = e3 × n / |e3 × n| for a unit normal n; none for a
/// normal within 30° of vertical.
fn across_board(n: &Vector3<f64>) -> Option<Vector3<f64>> {
    let t_h = Vector3::z().cross(n);
    (t_h.norm() >= 0.5 && (n.norm() - 1.0).abs() <= 1e-6).then(|| t_h.normalize())
}

/// Bounds the commanded acceleration: each axis to ±max_accel, then the tilt of
/// u + g·e3 to max_tilt (keeping the vertical part), and never below 20 % of hover
/// thrust (a vehicle that cuts thrust to zero cannot recover).
fn limit_accel(u: &Vector3<f64>, g: &PositionGains) -> Vector3<f64> {
    let mut u = u.map(|a| a.clamp(-g.max_accel_mps2, g.max_accel_mps2));
    u.z = u.z.max(-0.8 * GRAVITY_MPS2);
    let vertical = u.z + GRAVITY_MPS2;
    let horizontal = (u.x * u.x + u.y * u.y).sqrt();
    let max_h = vertical * g.max_tilt_deg.to_radians().tan();
    if horizontal > max_h {
        let s = max_h / horizontal;
        u.x *= s;
        u.y *= s;
    }
    u
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gains() -> PositionGains {
        PositionGains {
            kp: [4.0; 3],
            kv: [4.0; 3],
            velocity_feedforward: 1.0,
            dob_tau_s: 0.2,
            attitude_lag_s: 0.0,
            nominal_mass_kg: 2.7,
            max_tilt_deg: 0.5f64.to_degrees(),
            max_accel_mps2: 5.0,
            max_disturbance_mps2: 5.0,
            ..PositionGains::default()
        }
    }

    /// A point mass p̈ = a_true(thrust) + d with an unknown constant push d and a 10 %
    /// mass error: the DOB removes the steady position error a plain PD would keep.
    #[test]
    fn dob_rejects_a_constant_disturbance() {
        let run = |use_dob: bool| {
            let mut g = gains();
            if !use_dob {
                g.max_disturbance_mps2 = 0.0;
            }
            let mut ctl = PositionController::new(g);
            let true_mass = 2.7 * 1.1;
            let push = Vector3::new(-3.0, 1.0, 0.0); // N, e.g. a contact reaction
            let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
            let dt = 0.005;
            for _ in 0..4000 {
                let out = ctl.update(&PositionInput::hold(Vector3::zeros(), p, v, 0.0), dt);
                let f = out.setpoint.world_from_body * Vector3::z() * (out.setpoint.thrust * 60.0);
                let a = (f + push) / true_mass - Vector3::z() * GRAVITY_MPS2;
                v += a * dt;
                p += v * dt;
            }
            p.norm()
        };
        let with = run(true);
        let without = run(false);
        assert!(with < 1e-3, "DOB steady error {with}");
        assert!(without > 0.1, "plain PD should keep an offset, got {without}");
    }

    /// Pressing on a surface, the flight controller leaves the vehicle pitched 2° beyond
    /// what it was asked (a contact moment its integrator has not removed yet): the tilted
    /// thrust pushes the vehicle off its setpoint. The thrust-direction channel sees the
    /// error in the measured attitude and cancels it sooner than the observer alone (here
    /// 26 % less integrated position error), and it is not counted twice (the vehicle
    /// settles on its setpoint, not beyond it).
    #[test]
    fn the_thrust_direction_channel_cancels_an_attitude_error_once() {
        let run = |tau_c: f64| {
            let g = PositionGains {
                thrust_direction_tau_s: tau_c,
                ..PositionGains::default()
            };
            let mut ctl = PositionController::new(g);
            let bias = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 2f64.to_radians());
            let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
            let mut attitude = UnitQuaternion::identity();
            let dt = 0.005;
            let mut integrated_error = 0.0;
            for _ in 0..6000 {
                let mut inp = PositionInput::hold(Vector3::zeros(), p, v, 0.0);
                inp.contact_normal = Some(Vector3::x());
                inp.world_from_body = Some(attitude);
                let o = ctl.update(&inp, dt);
                // The attitude loop: the nominal first-order lag, then the unrejected bias.
                let lagged = attitude * bias.inverse();
                let lagged = lagged.slerp(&o.setpoint.world_from_body, 1.0 - (-dt / g.attitude_lag_s).exp());
                attitude = bias * lagged;
                let f = attitude * Vector3::z() * (o.setpoint.thrust * g.max_thrust_n);
                let a = f / g.nominal_mass_kg - Vector3::z() * GRAVITY_MPS2;
                v += a * dt;
                p += v * dt;
                integrated_error += p.norm() * dt;
            }
            (integrated_error, p.norm())
        };
        let (off, off_final) = run(0.0);
        let (on, on_final) = run(1.0);
        assert!(
            off_final < 2e-3 && on_final < 2e-3,
            "both settle: {off_final} {on_final}"
        );
        assert!(
            on < 0.85 * off,
            "integrated position error {on} with the channel, {off} without"
        );
        // Leaving the surface drops the channel's estimate with the observer's.
        let mut ctl = PositionController::new(PositionGains::default());
        let mut inp = PositionInput::hold(Vector3::zeros(), Vector3::zeros(), Vector3::zeros(), 0.0);
        inp.contact_normal = Some(Vector3::x());
        inp.world_from_body = Some(UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.05));
        for _ in 0..200 {
            ctl.update(&inp, 0.005);
        }
        assert!(
            ctl.thrust_direction_error.norm() > 0.1,
            "{}",
            ctl.thrust_direction_error
        );
        ctl.forget_horizontal_disturbance(&Vector3::zeros(), &Vector3::zeros(), &Vector3::zeros());
        assert_eq!(ctl.thrust_direction_error, Vector3::zeros());
    }

    /// Pressing on a vertical board (normal x), the tip creeps across it (y) against its
    /// friction, a damper of c = μ·F_n/v_slip = 0.3 × 2.5 N / 0.01 m/s, and the feature error
    /// moves p_d toward the board's centre at IBVS's k_t = 0.2/s; a 1 N side wind blew
    /// before the tool touched. With the soft damping across the board that free flight
    /// has (K_v 2.2), an observer that learns the friction as a disturbance cancels the
    /// damper and the loop oscillates, growing; held across the board the offset settles
    /// and the wind learnt before contact is still compensated. The default contact
    /// damping across (K_v 8) settles even with the observer free.
    #[test]
    fn the_observer_holds_across_the_board_while_pressing() {
        let run = |hold: bool, kv_across: f64| {
            let mut g = PositionGains {
                hold_disturbance_across: hold,
                attitude_lag_s: 0.0,
                ..PositionGains::default()
            };
            g.contact_kv[1] = kv_across;
            let mut ctl = PositionController::new(g);
            let (damper, wind, dt) = (75.0, 1.0, 0.005);
            let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
            // The board's centre, 1 cm to the side of where the tool touched.
            let centre = 0.01;
            let mut p_d = Vector3::zeros();
            let mut late_peak = 0.0_f64;
            let mut d_across = 0.0;
            for k in 0..40_000 {
                let pressing = k >= 4000;
                let mut inp = PositionInput::hold(p_d, p, v, 0.0);
                if pressing {
                    inp.contact_normal = Some(Vector3::x());
                    p_d.y += -0.2 * (p.y - centre) * dt;
                }
                let o = ctl.update(&inp, dt);
                d_across = o.disturbance_mps2.y;
                let f = o.setpoint.world_from_body * Vector3::z() * (o.setpoint.thrust * g.max_thrust_n);
                let friction = if pressing { -damper * v.y } else { 0.0 };
                let a = (f + Vector3::new(0.0, wind + friction, 0.0)) / g.nominal_mass_kg - Vector3::z() * GRAVITY_MPS2;
                v += a * dt;
                p += v * dt;
                if k >= 30_000 {
                    late_peak = late_peak.max((p.y - centre).abs());
                }
            }
            (late_peak, d_across, wind / g.nominal_mass_kg)
        };
        let default_kv = PositionGains::default().contact_kv[1];
        let (held_peak, held_d, wind_accel) = run(true, 2.2);
        let (free_peak, ..) = run(false, 2.2);
        assert!(held_peak < 2e-3, "held: {held_peak} m late in the press");
        assert!(
            free_peak > 5.0 * held_peak.max(1e-3),
            "learning the friction: {free_peak} m"
        );
        assert!(
            (held_d - wind_accel).abs() < 0.03,
            "the wind stays compensated: {held_d}"
        );
        let (damped_free_peak, ..) = run(false, default_kv);
        let (damped_held_peak, ..) = run(true, default_kv);
        assert!(
            damped_free_peak < free_peak / 5.0 && damped_held_peak < 2e-3,
            "K_v {default_kv} across: {damped_free_peak} m free, {damped_held_peak} m held (K_v 2.2 free: {free_peak} m)"
        );
    }

    #[test]
    fn forgetting_the_horizontal_disturbance_zeroes_it_and_keeps_the_vertical() {
        let mut ctl = PositionController::new(gains());
        let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
        let push = Vector3::new(-3.0, 0.0, 0.0);
        let dt = 0.005;
        let mut out = None;
        for _ in 0..2000 {
            let o = ctl.update(&PositionInput::hold(Vector3::zeros(), p, v, 0.0), dt);
            let f = o.setpoint.world_from_body * Vector3::z() * (o.setpoint.thrust * 60.0);
            let a = (f + push) / (2.7 * 1.1) - Vector3::z() * GRAVITY_MPS2;
            v += a * dt;
            p += v * dt;
            out = Some(o);
        }
        let before = out.expect("ran").disturbance_mps2;
        assert!(
            before.x < -0.9 && before.z.abs() > 0.5,
            "learnt push and weight error: {before}"
        );
        // The push goes away (the tool left the surface) and the observer forgets it:
        // the estimate stays near zero instead of decaying from −3/m over ~τ.
        ctl.forget_horizontal_disturbance(&p, &v, &Vector3::zeros());
        let mut worst = 0.0_f64;
        for k in 0..200 {
            let o = ctl.update(&PositionInput::hold(Vector3::zeros(), p, v, 0.0), dt);
            if k == 0 {
                assert!((o.disturbance_mps2.z - before.z).abs() < 0.05, "{}", o.disturbance_mps2);
            }
            worst = worst.max(o.disturbance_mps2.x.abs());
            let f = o.setpoint.world_from_body * Vector3::z() * (o.setpoint.thrust * 60.0);
            let a = f / (2.7 * 1.1) - Vector3::z() * GRAVITY_MPS2;
            v += a * dt;
            p += v * dt;
        }
        assert!(worst < 0.1, "d̂_x after forgetting peaked at {worst}");
    }

    /// A known (measured) external force is not a disturbance: the observer leaves it to
    /// the PD, so the vehicle yields to it instead of fighting it.
    #[test]
    fn a_known_force_is_not_compensated() {
        let run = |known: bool| {
            let mut ctl = PositionController::new(gains());
            let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
            let push = Vector3::new(-2.7, 0.0, 0.0);
            let dt = 0.005;
            for _ in 0..4000 {
                let mut inp = PositionInput::hold(Vector3::zeros(), p, v, 0.0);
                if known {
                    inp.known_force_n = push;
                }
                let o = ctl.update(&inp, dt);
                let f = o.setpoint.world_from_body * Vector3::z() * (o.setpoint.thrust * 60.0);
                let a = (f + push) / 2.7 - Vector3::z() * GRAVITY_MPS2;
                v += a * dt;
                p += v * dt;
            }
            p.x
        };
        assert!(run(false).abs() < 1e-3, "unknown push is rejected");
        // Known: the PD alone holds it, deflecting by F/(m·K_p) = 1/4 m.
        assert!((run(true) + 0.25).abs() < 0.01, "{}", run(true));
    }

    /// Pressing on a board tilted 15°, the gains act in the contact frame: a known push
    /// along the normal deflects the vehicle along the normal only, where world-axis gains
    /// (soft x, stiff z) would also move it along the board, and the tip would slide.
    #[test]
    fn contact_frame_gains_yield_along_the_normal_only() {
        let tilt = 15f64.to_radians();
        let n = Vector3::new(tilt.cos(), 0.0, tilt.sin());
        let frame = gain_frame(Some(&n));
        assert!(
            (frame.determinant() - 1.0).abs() < 1e-12
                && (frame.transpose() * frame - Matrix3::identity()).norm() < 1e-12
        );
        assert!((frame.column(0) - n).norm() < 1e-12 && frame.column(2).z > 0.9 && frame.column(1).z.abs() < 1e-12);
        assert_eq!(
            gain_frame(Some(&Vector3::x())),
            Matrix3::identity(),
            "a vertical board keeps the world's axes"
        );
        let run = |normal: Option<Vector3<f64>>| {
            let mut ctl = PositionController::new(PositionGains::default());
            let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
            let push = -n; // 1 N of contact reaction, measured
            let dt = 0.005;
            for _ in 0..8000 {
                let mut inp = PositionInput::hold(Vector3::zeros(), p, v, 0.0);
                inp.known_force_n = push;
                inp.contact_normal = normal;
                let o = ctl.update(&inp, dt);
                let f = o.setpoint.world_from_body * Vector3::z() * (o.setpoint.thrust * 60.0);
                let a = (f + push) / 2.8 - Vector3::z() * GRAVITY_MPS2;
                v += a * dt;
                p += v * dt;
            }
            (p.dot(&n), (p - n * p.dot(&n)).norm())
        };
        let (along, across) = run(Some(n));
        // K_p along the normal is the horizontal 1.2: 1 N / (2.8 kg · 1.2 s⁻²).
        assert!(
            (along + 1.0 / (2.8 * 1.2)).abs() < 2e-3 && across < 1e-3,
            "contact frame: {along} along, {across} across"
        );
        let (_, across_world) = run(None);
        assert!(
            across_world > 0.05,
            "world axes slide along the board by {across_world} m"
        );
    }

    /// A tool on a spring (k_e = 100 N/m, measured and passed as known) on a vehicle whose
    /// thrust follows its setpoint through exactly the nominal lag τ_a = 0.15 s, let go 2 cm
    /// from its setpoint along the normal. Without the lead, K_v = 4 acts through the lag and
    /// damps the contact mode to ζ ≈ 0.12 (0.14 from the roots of τ_a·s³ + s² + (τ_a·k_e/m + K_v)·s +
    /// k_e/m + K_p), the observer aside); with the lead T = τ_a it acts on the velocity the lag will deliver, and
    /// the mode is the lag-free one, ζ = K_v / (2·√(K_p + k_e/m)) = 0.33.
    #[test]
    fn the_velocity_lead_takes_the_attitude_lag_out_of_the_contact_damping() {
        let (k_e, m, tau_a) = (100.0, 2.8, 0.15);
        let damping = |lead: f64| {
            let g = PositionGains {
                contact_kv: [4.0, 2.2, 5.0],
                contact_velocity_lead_s: lead,
                attitude_lag_s: tau_a,
                nominal_mass_kg: m,
                ..PositionGains::default()
            };
            let mut ctl = PositionController::new(g);
            let (mut p, mut v) = (Vector3::new(0.02, 0.0, 0.0), Vector3::zeros());
            let mut thrust = Vector3::z() * (m * GRAVITY_MPS2);
            let dt = 0.001;
            let mut peaks = Vec::new();
            let mut last_v = 0.0;
            for _ in 0..6000 {
                let reaction = -Vector3::x() * (k_e * p.x);
                let mut inp = PositionInput::hold(Vector3::zeros(), p, v, 0.0);
                inp.known_force_n = reaction;
                inp.contact_normal = Some(Vector3::x());
                let o = ctl.update(&inp, dt);
                let f = o.setpoint.world_from_body * Vector3::z() * (o.setpoint.thrust * g.max_thrust_n);
                thrust += (f - thrust) * (1.0 - (-dt / tau_a).exp());
                let a = (thrust + reaction) / m - Vector3::z() * GRAVITY_MPS2;
                v += a * dt;
                p += v * dt;
                if last_v * v.x < 0.0 {
                    peaks.push(p.x.abs());
                }
                last_v = v.x;
            }
            // Logarithmic decrement over successive half periods.
            let delta = (peaks[0] / peaks[1]).ln();
            delta / (std::f64::consts::PI.powi(2) + delta * delta).sqrt()
        };
        let (lagged, led) = (damping(0.0), damping(tau_a));
        let ideal = 4.0 / (2.0 * (1.2 + k_e / m).sqrt());
        assert!(lagged < 0.2, "through the lag: ζ = {lagged}");
        assert!((led - ideal).abs() < 0.04, "with the lead: ζ = {led}, lag-free {ideal}");
    }

    /// A contact force of 2 N rising over 1 s, fed forward and known, on a vehicle whose
    /// flight controller tilts under the force's moment the way PX4's attitude and rate
    /// loops do (tilt = G_a · washout · M/K: the P stiffness K = 8.4 N·m/rad at once, the
    /// rate integrator removing it over 1.2 s, both behind the attitude lag), the tip 0.6 m
    /// ahead and 0.09 m below the centre of mass. The tilted thrust pushes the vehicle toward
    /// the board; the thrust-direction channel alone sees that only in the measured attitude
    /// and through τ_c, the moment channel predicts it from the force.
    #[test]
    fn the_moment_channel_cancels_the_contact_moment_s_tilt() {
        let (m, tau_a, k_att, washout) = (2.8, 0.15, 8.4, 1.2);
        let lever = Vector3::new(0.6, 0.0, -0.09);
        let run = |stiffness: f64| {
            let g = PositionGains {
                attitude_stiffness_nm_per_rad: stiffness,
                attitude_washout_s: washout,
                ..PositionGains::default()
            };
            let mut ctl = PositionController::new(g);
            let (mut p, mut v) = (Vector3::zeros(), Vector3::zeros());
            let mut thrust = Vector3::z() * (m * GRAVITY_MPS2);
            let (mut removed, mut tilt) = (Vector3::zeros(), Vector3::zeros());
            let dt = 0.001;
            let mut worst: f64 = 0.0;
            for i in 0..8000 {
                let t = i as f64 * dt;
                let (f, f_rate) = if t < 1.0 { (2.0 * t, 2.0) } else { (2.0, 0.0) };
                let reaction = -Vector3::x() * f;
                let moment = lever.cross(&reaction);
                let b3 = thrust.normalize();
                let q = UnitQuaternion::from_scaled_axis(tilt)
                    * UnitQuaternion::rotation_between(&Vector3::z(), &b3).unwrap();
                let mut inp = PositionInput::hold(Vector3::zeros(), p, v, 0.0);
                inp.a_d = Vector3::x() * ((f + g.attitude_lag_s * f_rate) / m);
                inp.known_force_n = reaction;
                inp.contact_normal = Some(Vector3::x());
                inp.world_from_body = Some(q);
                inp.contact_moment_nm = moment;
                let o = ctl.update(&inp, dt);
                let cmd = o.setpoint.world_from_body * Vector3::z() * (o.setpoint.thrust * g.max_thrust_n);
                thrust += (cmd - thrust) * (1.0 - (-dt / tau_a).exp());
                let quasi_static = (moment - b3 * b3.dot(&moment)) / k_att;
                removed += (quasi_static - removed) * (1.0 - (-dt / washout).exp());
                tilt += (quasi_static - removed - tilt) * (1.0 - (-dt / tau_a).exp());
                let a = (q * Vector3::z() * thrust.norm() + reaction) / m - Vector3::z() * GRAVITY_MPS2;
                v += a * dt;
                p += v * dt;
                worst = worst.max(p.x.abs());
            }
            worst
        };
        let (without, with) = (run(0.0), run(k_att));
        assert!(without > 0.01, "the tilt pushes the vehicle by {without} m");
        assert!(
            with < 0.2 * without,
            "with the moment channel {with} m, without {without} m"
        );
    }

    #[test]
    fn setpoint_respects_tilt_and_yaw() {
        let mut ctl = PositionController::new(gains());
        let far = Vector3::new(100.0, 0.0, 0.0);
        let out = ctl.update(
            &PositionInput::hold(far, Vector3::zeros(), Vector3::zeros(), 0.7),
            0.005,
        );
        let z = out.setpoint.world_from_body * Vector3::z();
        let tilt = z.z.acos();
        assert!(tilt <= 0.5 + 1e-9, "tilt {tilt}");
        let x = out.setpoint.world_from_body * Vector3::x();
        assert!((x.y.atan2(x.x) - 0.7).abs() < 0.15);
        // Hover: level, thrust = m·g/T_max.
        let mut ctl = PositionController::new(gains());
        let out = ctl.update(
            &PositionInput::hold(Vector3::zeros(), Vector3::zeros(), Vector3::zeros(), 0.0),
            0.005,
        );
        assert!((out.setpoint.thrust - 2.7 * GRAVITY_MPS2 / 60.0).abs() < 1e-12);
        assert!(out.setpoint.world_from_body.angle() < 1e-12);
    }
}
