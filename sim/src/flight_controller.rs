//! A Pixhawk-like attitude controller (PX4's multicopter structure, physical units):
//!
//! - attitude: q_err = q⁻¹ ⊗ q_sp (shortest way), ω_sp = K_att ⊙ 2·vec(q_err), clipped
//!   to the rate limits;
//! - rates: α = K_p·e + K_i·∫e + K_d·d/dt(−ω) (derivative on the measurement), torque
//!   τ = J·α + ω × J·ω, then the mixer;
//! - thrust: the normalized collective of the setpoint times the vehicle's maximum (PX4
//!   with a linear thrust model).
//!
//! Without a fresh setpoint (older than `setpoint_timeout_s`) it levels the vehicle at
//! its last heading and holds hover thrust, as a flight controller leaving offboard mode
//! would.

use crate::config::FlightControllerConfig;
use crate::rng::Rng;
use crate::vehicle::Quadrotor;
use aerotouch_onboard::position::{AttitudeSetpoint, GRAVITY_MPS2};
use nalgebra::{UnitQuaternion, Vector3, Vector4};

#[derive(Debug, Clone)]
pub struct FlightController {
    cfg: FlightControllerConfig,
    setpoint: Option<(AttitudeSetpoint, f64)>,
    integral: Vector3<f64>,
    last_gyro: Option<Vector3<f64>>,
    noise: Rng,
}

impl FlightController {
    pub fn new(cfg: FlightControllerConfig, seed: u64) -> Self {
        FlightController {
            cfg,
            setpoint: None,
            integral: Vector3::zeros(),
            last_gyro: None,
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
        let mut q_err = q.inverse() * q_sp;
        if q_err.w < 0.0 {
            q_err = UnitQuaternion::new_unchecked(-q_err.into_inner());
        }
        let e = q_err.imag() * 2.0;
        let max_rate = Vector3::from(c.max_rate_dps).map(f64::to_radians);
        let rate_sp = Vector3::from(c.attitude_p)
            .component_mul(&e)
            .zip_map(&max_rate, |r, m| r.clamp(-m, m));
        let err = rate_sp - gyro;
        self.integral = (self.integral + Vector3::from(c.rate_i).component_mul(&err) * dt)
            .map(|x| x.clamp(-c.rate_i_limit, c.rate_i_limit));
        let gyro_rate = self.last_gyro.map_or(Vector3::zeros(), |g| (gyro - g) / dt);
        self.last_gyro = Some(gyro);
        let alpha = Vector3::from(c.rate_p).component_mul(&err) + self.integral
            - Vector3::from(c.rate_d).component_mul(&gyro_rate);
        let j = vehicle.inertia();
        let torque = j * alpha + gyro.cross(&(j * gyro));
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

    /// A 10° pitch step settles within 0.5 s with < 20 % overshoot: a PX4-like response.
    #[test]
    fn attitude_step_response() {
        let mut v = hover_vehicle();
        let mut fc = FlightController::new(FlightControllerConfig::default(), 1);
        let target = UnitQuaternion::from_euler_angles(0.0, 10f64.to_radians(), 0.0);
        let hover = v.config().mass_kg * GRAVITY_MPS2 / v.max_total_thrust_n();
        let (dt, fc_every) = (1e-3, 2);
        let mut peak: f64 = 0.0;
        let mut at_half = 0.0;
        for k in 0..1000 {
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
            v.step(dt, &Vector3::zeros(), &Vector3::zeros());
            let pitch = v.state.world_from_body.euler_angles().1.to_degrees();
            peak = peak.max(pitch);
            if k == 500 {
                at_half = pitch;
            }
        }
        assert!((at_half - 10.0).abs() < 1.0, "pitch at 0.5 s: {at_half}");
        assert!(peak < 12.0, "overshoot to {peak}");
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
}
