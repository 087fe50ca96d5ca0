//! The 2-DOF arm's servos (Dynamixel XH540-class in position mode): a first-order
//! response to the target with a rate limit and joint limits, and quantized encoders.
//!
//! The arm is kinematic: its servos hold the commanded angles against the contact force
//! (stall torque ≈ 10 N·m against ≈ 1.5 N·m at 3 N on a 0.5 m tool), its mass is part of
//! the vehicle's, and what the servos do to move and hold it acts on the vehicle (see
//! `world`): the gravity torque of its centre of mass moving with the joints, and the
//! reaction to accelerating it (the change of its momentum relative to the body).

use crate::config::ArmConfig;
use nalgebra::Vector2;

#[derive(Debug, Clone)]
pub struct Arm {
    cfg: ArmConfig,
    angle_rad: Vector2<f64>,
    rate_radps: Vector2<f64>,
    target_rad: Vector2<f64>,
}

impl Arm {
    pub fn new(cfg: ArmConfig) -> Self {
        Arm {
            cfg,
            angle_rad: Vector2::zeros(),
            rate_radps: Vector2::zeros(),
            target_rad: Vector2::zeros(),
        }
    }

    pub fn config(&self) -> &ArmConfig {
        &self.cfg
    }

    pub fn set_target(&mut self, target_rad: Vector2<f64>) {
        self.target_rad = target_rad;
    }

    pub fn angle_rad(&self) -> Vector2<f64> {
        self.angle_rad
    }

    pub fn rate_radps(&self) -> Vector2<f64> {
        self.rate_radps
    }

    /// The encoder reading: the angle quantized to the encoder's counts.
    pub fn encoder_rad(&self) -> Vector2<f64> {
        let q = 2.0 * std::f64::consts::PI / self.cfg.encoder_counts_per_rev;
        self.angle_rad.map(|a| (a / q).round() * q)
    }

    pub fn step(&mut self, dt: f64) {
        let limits = [self.cfg.roll_limits_deg, self.cfg.pitch_limits_deg];
        for (i, limit) in limits.iter().enumerate() {
            let [lo, hi] = limit.map(f64::to_radians);
            let target = self.target_rad[i].clamp(lo, hi);
            let max = self.cfg.servo_max_rate_radps;
            let rate = ((target - self.angle_rad[i]) / self.cfg.servo_time_constant_s).clamp(-max, max);
            let next = (self.angle_rad[i] + rate * dt).clamp(lo, hi);
            self.rate_radps[i] = (next - self.angle_rad[i]) / dt;
            self.angle_rad[i] = next;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn servo_lags_and_is_rate_limited() {
        let mut arm = Arm::new(ArmConfig::default());
        arm.set_target(Vector2::new(0.0, 1.0));
        arm.step(1e-3);
        // 1 rad away: the rate limit (4.8 rad/s) binds, not the 30 ms lag (33 rad/s).
        assert!((arm.rate_radps().y - 4.8).abs() < 1e-9);
        for _ in 0..2000 {
            arm.step(1e-3);
        }
        assert!((arm.angle_rad().y - 1.0).abs() < 1e-6);
        // Limits hold.
        arm.set_target(Vector2::new(3.0, -3.0));
        for _ in 0..3000 {
            arm.step(1e-3);
        }
        assert!((arm.angle_rad().x - 60f64.to_radians()).abs() < 1e-9);
        assert!((arm.angle_rad().y + 90f64.to_radians()).abs() < 1e-9);
        let q = 2.0 * std::f64::consts::PI / 4096.0;
        assert!((arm.encoder_rad().x - arm.angle_rad().x).abs() <= q / 2.0);
    }
}
