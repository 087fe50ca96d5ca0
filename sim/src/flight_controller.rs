//! PX4's multicopter attitude and rate controllers, in PX4's parameters and units
//! ([`Px4Params`]), as `mc_att_control` and `mc_rate_control` compute them:
//!
//! - attitude (PX4 `AttitudeControl`): the thrust direction first, yaw weighted by
//!   MC_YAW_WEIGHT; ω_sp = P ⊙ 2·vec(q⁻¹ ⊗ q_d) with the yaw gain divided by the weight,
//!   clipped to MC_*RATE_MAX;
//! - rates (PX4 `RateControl`): u = K·(P·e + I·∫e − D·ω̇_f) + FF·ω_sp in normalized torque,
//!   the integrator scaled down for large errors (1 − (e/400°/s)²) and bounded by
//!   MC_*_INT_LIM, ω̇_f the gyro's derivative low-passed at IMU_DGYRO_CUTOFF; u is clipped
//!   to ±1;
//! - mixer: u becomes N·m through this airframe's normalized torque
//!   (`Quadrotor::normalized_torque_nm`, PX4's control-allocator normalization), the
//!   collective thrust is the setpoint times the vehicle's maximum (a linear thrust model,
//!   PX4's THR_MDL_FAC = 0), and the rotors clip.
//!
//! Without a fresh setpoint (older than `setpoint_timeout_s`) it levels the vehicle at
//! its last heading and holds hover thrust, as a flight controller leaving offboard mode
//! would.

use crate::config::{FlightControllerConfig, Px4Params};
use crate::rng::Rng;
use crate::vehicle::Quadrotor;
use aerotouch_model::{AttitudeSetpoint, GRAVITY_MPS2};
use nalgebra::{UnitQuaternion, Vector3, Vector4};

/// PX4 scales the rate integrator's input by 1 − (e / 400°/s)² (no wind-up on flips).
const INTEGRATOR_ERROR_SCALE_RADPS: f64 = 400.0 * std::f64::consts::PI / 180.0;

#[derive(Debug, Clone)]
pub struct FlightController {
    cfg: FlightControllerConfig,
    setpoint: Option<(AttitudeSetpoint, f64)>,
    /// The rate integrator, normalized torque.
    integral: Vector3<f64>,
    last_gyro: Option<Vector3<f64>>,
    /// The low-passed angular acceleration the D term uses, rad/s².
    angular_accel: Vector3<f64>,
    noise: Rng,
}

/// PX4's attitude law: the body-rate setpoint for attitude `q` and setpoint `q_d`.
pub fn attitude_rate_setpoint(p: &Px4Params, q: &UnitQuaternion<f64>, q_d: &UnitQuaternion<f64>) -> Vector3<f64> {
    let yaw_w = p.mc_yaw_weight;
    let mut gain = Vector3::from(p.attitude_p());
    if yaw_w > 1e-4 {
        gain.z /= yaw_w;
    }
    // The reduced attitude: the rotation that brings the body z axis onto the desired one
    // by the shortest way, then the yaw about it, weighted.
    let e_z = q * Vector3::z();
    let e_z_d = q_d * Vector3::z();
    let q_red = match UnitQuaternion::rotation_between(&e_z, &e_z_d) {
        Some(r) if r.i.abs() < 1.0 - 1e-5 && r.j.abs() < 1.0 - 1e-5 => r * q,
        _ => *q_d,
    };
    let mut q_mix = q_red.inverse() * q_d;
    if q_mix.w < 0.0 {
        q_mix = UnitQuaternion::new_unchecked(-q_mix.into_inner());
    }
    let (w, z) = (q_mix.w.clamp(-1.0, 1.0), q_mix.k.clamp(-1.0, 1.0));
    let yaw_part = nalgebra::Quaternion::new((yaw_w * w.acos()).cos(), 0.0, 0.0, (yaw_w * z.asin()).sin());
    let q_goal = q_red * UnitQuaternion::new_normalize(yaw_part);
    let mut q_err = q.inverse() * q_goal;
    if q_err.w < 0.0 {
        q_err = UnitQuaternion::new_unchecked(-q_err.into_inner());
    }
    let max = Vector3::from(p.max_rate_radps());
    (q_err.imag() * 2.0)
        .component_mul(&gain)
        .zip_map(&max, |r, m| r.clamp(-m, m))
}

impl FlightController {
    pub fn new(cfg: FlightControllerConfig, seed: u64) -> Self {
        FlightController {
            cfg,
            setpoint: None,
            integral: Vector3::zeros(),
            last_gyro: None,
            angular_accel: Vector3::zeros(),
            noise: Rng::stream(seed, "flight_controller"),
        }
    }

    pub fn set_setpoint(&mut self, sp: AttitudeSetpoint, time_s: f64) {
        self.setpoint = Some((sp, time_s));
    }

    /// Whether the last setpoint is older than the timeout (failsafe hover).
    pub fn setpoint_stale(&self, time_s: f64) -> bool {
        self.setpoint
            .is_none_or(|(_, t)| time_s - t > self.cfg.setpoint_timeout_s)
    }

    /// PX4's rate law: normalized torque for a rate setpoint and the gyro, advancing the
    /// integrator and the D term's filter by `dt`.
    fn rate_control(&mut self, rate_sp: &Vector3<f64>, gyro: &Vector3<f64>, dt: f64) -> Vector3<f64> {
        let p = &self.cfg.px4;
        let [kp, ki, kd] = p.rate_pid().map(Vector3::from);
        let ff = Vector3::from(p.rate_ff());
        let raw_accel = self.last_gyro.map_or(Vector3::zeros(), |g| (gyro - g) / dt);
        self.last_gyro = Some(*gyro);
        let alpha = 1.0 - (-2.0 * std::f64::consts::PI * p.imu_dgyro_cutoff * dt).exp();
        self.angular_accel += (raw_accel - self.angular_accel) * alpha;
        let err = rate_sp - gyro;
        let torque =
            kp.component_mul(&err) + self.integral - kd.component_mul(&self.angular_accel) + ff.component_mul(rate_sp);
        let limit = Vector3::from(p.integrator_limit());
        for i in 0..3 {
            let scale = (1.0 - (err[i] / INTEGRATOR_ERROR_SCALE_RADPS).powi(2)).max(0.0);
            self.integral[i] = (self.integral[i] + scale * ki[i] * err[i] * dt).clamp(-limit[i], limit[i]);
        }
        torque.map(|u| u.clamp(-1.0, 1.0))
    }

    /// One controller period: reads the vehicle's (noisy) attitude and gyro and commands
    /// its rotors.
    pub fn update(&mut self, vehicle: &mut Quadrotor, time_s: f64, dt: f64) {
        let c = self.cfg;
        let s = vehicle.state;
        let att_noise = Vector3::new(
            self.noise.gaussian(c.attitude_noise_rad),
            self.noise.gaussian(c.attitude_noise_rad),
            self.noise.gaussian(c.attitude_noise_rad),
        );
        let q = s.world_from_body * UnitQuaternion::from_scaled_axis(att_noise);
        let gyro = s.body_rate_radps
            + Vector3::new(
                self.noise.gaussian(c.gyro_noise_radps),
                self.noise.gaussian(c.gyro_noise_radps),
                self.noise.gaussian(c.gyro_noise_radps),
            );
        let (q_sp, thrust_n) = match self.setpoint {
            Some((sp, _)) if !self.setpoint_stale(time_s) => {
                (sp.world_from_body, sp.thrust * vehicle.max_total_thrust_n())
            }
            _ => {
                let (_, _, yaw) = q.euler_angles();
                let hover = vehicle.config().mass_kg * GRAVITY_MPS2;
                (UnitQuaternion::from_euler_angles(0.0, 0.0, yaw), hover)
            }
        };
        let rate_sp = attitude_rate_setpoint(&c.px4, &q, &q_sp);
        let normalized = self.rate_control(&rate_sp, &gyro, dt);
        let torque = normalized.component_mul(&vehicle.normalized_torque_nm());
        let rotors: Vector4<f64> = vehicle.mix(thrust_n, &torque);
        vehicle.command(rotors);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::VehicleConfig;
    use crate::vehicle::RigidBodyState;

    fn hover_vehicle() -> Quadrotor {
        Quadrotor::new(
            VehicleConfig::default(),
            RigidBodyState::at_rest(Vector3::new(0.0, 0.0, 1.0), 0.0),
        )
        .expect("valid vehicle")
    }

    /// Flies `target` for `steps` ms under a constant body `torque_nm`; returns the pitch
    /// history, deg.
    fn fly(
        fc_cfg: FlightControllerConfig,
        target: UnitQuaternion<f64>,
        torque_nm: Vector3<f64>,
        steps: usize,
    ) -> Vec<f64> {
        let mut v = hover_vehicle();
        let mut fc = FlightController::new(fc_cfg, 1);
        let hover = v.config().mass_kg * GRAVITY_MPS2 / v.max_total_thrust_n();
        let (dt, fc_every) = (1e-3, 2);
        let mut pitch = Vec::with_capacity(steps);
        for k in 0..steps {
            let t = k as f64 * dt;
            fc.set_setpoint(
                AttitudeSetpoint {
                    world_from_body: target,
                    thrust: hover,
                },
                t,
            );
            if k % fc_every == 0 {
                fc.update(&mut v, t, dt * fc_every as f64);
            }
            v.step(dt, &Vector3::zeros(), &torque_nm);
            pitch.push(v.state.world_from_body.euler_angles().1.to_degrees());
        }
        pitch
    }

    /// A 10° pitch step settles within 0.5 s with < 20 % overshoot: PX4's S500 response.
    #[test]
    fn attitude_step_response() {
        let target = UnitQuaternion::from_euler_angles(0.0, 10f64.to_radians(), 0.0);
        let pitch = fly(FlightControllerConfig::default(), target, Vector3::zeros(), 1000);
        let peak = pitch.iter().copied().fold(f64::MIN, f64::max);
        assert!((pitch[500] - 10.0).abs() < 1.0, "pitch at 0.5 s: {}", pitch[500]);
        assert!(peak < 12.0, "overshoot to {peak}");
    }

    /// Given a constant 1.5 N·m pitch moment (a 3 N contact force 0.5 m below the centre
    /// of mass), the P path holds the attitude within moment / stiffness, stiffness =
    /// MC_PITCH_P × MC_PITCHRATE_P × the unit torque, and the integrator then removes the
    /// error, as long as the moment is inside MC_PR_INT_LIM.
    #[test]
    fn a_contact_moment_is_held_by_the_stiffness_then_integrated_away() {
        let cfg = FlightControllerConfig::default();
        let moment = 1.5;
        let pitch = fly(cfg, UnitQuaternion::identity(), Vector3::new(0.0, moment, 0.0), 8000);
        let unit = hover_vehicle().normalized_torque_nm().y;
        let stiffness = cfg.px4.mc_pitch_p * cfg.px4.mc_pitchrate_p * unit;
        let bound = (moment / stiffness).to_degrees();
        let worst = pitch.iter().map(|p| p.abs()).fold(0.0, f64::max);
        assert!(worst < bound * 1.3, "worst {worst}° against the P bound {bound}°");
        assert!(pitch[7999].abs() < 0.1, "the integrator leaves {}°", pitch[7999]);
        // The same moment with the integrator capped below it: the P error remains.
        let mut weak = cfg;
        weak.px4.mc_pr_int_lim = 0.02;
        let pitch = fly(weak, UnitQuaternion::identity(), Vector3::new(0.0, moment, 0.0), 8000);
        let left = (moment - 0.02 * unit) / stiffness;
        assert!(
            (pitch[7999].abs() - left.to_degrees()).abs() < 0.3 * left.to_degrees(),
            "{}",
            pitch[7999]
        );
    }

    #[test]
    fn stale_setpoint_levels_the_vehicle() {
        let mut v = hover_vehicle();
        v.state.world_from_body = UnitQuaternion::from_euler_angles(0.2, -0.1, 0.5);
        let mut fc = FlightController::new(FlightControllerConfig::default(), 2);
        assert!(fc.setpoint_stale(0.0));
        for k in 0..3000 {
            let t = k as f64 * 1e-3;
            if k % 2 == 0 {
                fc.update(&mut v, t, 2e-3);
            }
            v.step(1e-3, &Vector3::zeros(), &Vector3::zeros());
        }
        let (r, p, y) = v.state.world_from_body.euler_angles();
        assert!(r.abs() < 0.01 && p.abs() < 0.01, "roll {r} pitch {p}");
        assert!((y - 0.5).abs() < 0.05, "yaw {y}");
        assert!(v.state.velocity_mps.z.abs() < 0.2);
    }

    /// The attitude law against a hand calculation: a pure 0.1 rad pitch error gives
    /// MC_PITCH_P × 0.1 rad/s (2·sin(0.05) ≈ 0.1); a pure yaw error of 0.2 rad gives
    /// MC_YAW_P / w × 2·sin(w·0.1) ≈ MC_YAW_P × 0.2 (w = MC_YAW_WEIGHT); large errors clip at
    /// MC_*RATE_MAX.
    #[test]
    fn attitude_law_matches_a_hand_calculation() {
        let p = Px4Params::default();
        let q = UnitQuaternion::identity();
        let pitch = attitude_rate_setpoint(&p, &q, &UnitQuaternion::from_euler_angles(0.0, 0.1, 0.0));
        assert!((pitch.y - 6.5 * 2.0 * 0.05f64.sin()).abs() < 1e-9, "{pitch}");
        assert!(pitch.x.abs() < 1e-12 && pitch.z.abs() < 1e-12);
        let yaw = attitude_rate_setpoint(&p, &q, &UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2));
        let w = p.mc_yaw_weight;
        assert!((yaw.z - 2.8 / w * 2.0 * (w * 0.1f64).sin()).abs() < 1e-9, "{yaw}");
        let big = attitude_rate_setpoint(&p, &q, &UnitQuaternion::from_euler_angles(1.5, 0.0, 0.0));
        assert!((big.x - 220f64.to_radians()).abs() < 1e-12);
    }
}
