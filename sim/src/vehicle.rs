//! The quadrotor: a 6-DOF rigid body with four first-order rotors in X configuration.
//!
//! World ENU, body FLU, `world_from_body` as a unit quaternion; the body origin is the
//! centre of mass. Rotors sit at ±45° and ±135° from the nose at `rotor_arm_m`.
//! Integration is semi-implicit Euler at the physics rate (1 kHz by default: the
//! fastest dynamics, the rotor lag and the rate loop, are ≥ 25× slower).

use crate::config::VehicleConfig;
use aerotouch_model::GRAVITY_MPS2;
use nalgebra::{Matrix3, Matrix4, UnitQuaternion, Vector3, Vector4};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidBodyState {
    pub position_m: Vector3<f64>,
    pub velocity_mps: Vector3<f64>,
    pub world_from_body: UnitQuaternion<f64>,
    pub body_rate_radps: Vector3<f64>,
}

impl RigidBodyState {
    /// Level, still, at `position_m`, heading `yaw_rad`.
    pub fn at_rest(position_m: Vector3<f64>, yaw_rad: f64) -> Self {
        RigidBodyState {
            position_m,
            velocity_mps: Vector3::zeros(),
            world_from_body: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
            body_rate_radps: Vector3::zeros(),
        }
    }
}

/// The rotors: (angle from the nose, degrees; spin reaction sign). Diagonal pairs spin alike.
const ROTORS: [(f64, f64); 4] = [(45.0, 1.0), (-45.0, -1.0), (135.0, -1.0), (-135.0, 1.0)];

/// The rotors' centres in the body's x–y plane, m, for rotors `arm_m` from the centre.
pub fn rotor_positions(arm_m: f64) -> [(f64, f64); 4] {
    ROTORS.map(|(deg, _)| {
        let (s, c) = f64::to_radians(deg).sin_cos();
        (arm_m * c, arm_m * s)
    })
}

#[derive(Debug, Clone)]
pub struct Quadrotor {
    cfg: VehicleConfig,
    pub state: RigidBodyState,
    /// Current rotor thrusts, N.
    thrust_n: Vector4<f64>,
    /// Commanded rotor thrusts, N.
    command_n: Vector4<f64>,
    /// [total thrust; τx; τy; τz] = allocation · rotor thrusts.
    allocation: Matrix4<f64>,
    mixer: Matrix4<f64>,
    inertia: Matrix3<f64>,
    inertia_inv: Matrix3<f64>,
    /// N·m per unit normalized torque (see [`Self::normalized_torque_nm`]).
    torque_unit_nm: Vector3<f64>,
}

impl Quadrotor {
    /// `None` when the rotor layout cannot produce every wrench (a zero yaw moment or arm,
    /// or a zero inertia): the world refuses such a vehicle instead of flying a zero mixer.
    pub fn new(cfg: VehicleConfig, state: RigidBodyState) -> Option<Self> {
        let l = cfg.rotor_arm_m;
        let km = cfg.yaw_moment_per_thrust_m;
        let mut allocation = Matrix4::zeros();
        for (i, ((x, y), (_, spin))) in rotor_positions(l).into_iter().zip(ROTORS).enumerate() {
            // Torque of a thrust T along body z at (x, y, 0): (y·T, −x·T, 0).
            allocation[(0, i)] = 1.0;
            allocation[(1, i)] = y;
            allocation[(2, i)] = -x;
            allocation[(3, i)] = spin * km;
        }
        let mixer = allocation.try_inverse()?;
        let inertia = Matrix3::from_diagonal(&Vector3::from(cfg.inertia_kgm2));
        let inertia_inv = inertia.try_inverse()?;
        let hover = cfg.mass_kg * GRAVITY_MPS2 / 4.0;
        // PX4's normalization of the mix matrix, in rotor outputs (thrust / T_max) per N·m.
        let mix = mixer * cfg.max_thrust_per_rotor_n.recip();
        let col_sq = |j: usize| mix.column(j).norm_squared();
        let rp_scale = (col_sq(1).max(col_sq(2)) / 2.0).sqrt(); // n/2 = 2 for four rotors
        let yaw_scale = mix.column(3).amax();
        Some(Quadrotor {
            cfg,
            state,
            thrust_n: Vector4::repeat(hover),
            command_n: Vector4::repeat(hover),
            allocation,
            mixer,
            inertia,
            inertia_inv,
            torque_unit_nm: Vector3::new(rp_scale.recip(), rp_scale.recip(), yaw_scale.recip()),
        })
    }

    pub fn config(&self) -> &VehicleConfig {
        &self.cfg
    }

    pub fn inertia(&self) -> &Matrix3<f64> {
        &self.inertia
    }

    pub fn max_total_thrust_n(&self) -> f64 {
        4.0 * self.cfg.max_thrust_per_rotor_n
    }

    /// The torque, N·m per axis, of a unit normalized torque command: the airframe's mixer
    /// normalized as PX4's control allocator does it (`ControlAllocationPseudoInverse`).
    /// With the mix matrix in rotor outputs (thrust / T_max) per N·m, roll and pitch share
    /// the scale √(max(|roll column|², |pitch column|²) / (n/2)), yaw takes its column's
    /// largest entry; a unit command is 1/scale N·m. For a symmetric quad X of arm l this
    /// is 2·T_max·l in roll and pitch and 4·T_max·k_m in yaw.
    pub fn normalized_torque_nm(&self) -> Vector3<f64> {
        self.torque_unit_nm
    }

    /// Rotor thrusts for a collective thrust and body torque, each clipped to
    /// [5 %, 100 %] of the rotor maximum (rotors idle but never stop in flight).
    pub fn mix(&self, total_thrust_n: f64, torque_body: &Vector3<f64>) -> Vector4<f64> {
        let t = self.mixer * Vector4::new(total_thrust_n, torque_body.x, torque_body.y, torque_body.z);
        let max = self.cfg.max_thrust_per_rotor_n;
        t.map(|x| x.clamp(0.05 * max, max))
    }

    pub fn command(&mut self, rotor_thrust_n: Vector4<f64>) {
        self.command_n = rotor_thrust_n;
    }

    pub fn rotor_thrust_n(&self) -> Vector4<f64> {
        self.thrust_n
    }

    /// Advances by `dt` under an external force (world, through the centre of mass) and
    /// an external torque (body).
    pub fn step(&mut self, dt: f64, force_world: &Vector3<f64>, torque_body: &Vector3<f64>) {
        let alpha = 1.0 - (-dt / self.cfg.motor_time_constant_s).exp();
        self.thrust_n += (self.command_n - self.thrust_n) * alpha;
        let wrench = self.allocation * self.thrust_n;
        let s = &mut self.state;
        let thrust_world = s.world_from_body * Vector3::new(0.0, 0.0, wrench[0]);
        let accel = (thrust_world + force_world - s.velocity_mps * self.cfg.drag_nspm) / self.cfg.mass_kg
            - Vector3::z() * GRAVITY_MPS2;
        s.velocity_mps += accel * dt;
        s.position_m += s.velocity_mps * dt;
        let w = s.body_rate_radps;
        let torque = Vector3::new(wrench[1], wrench[2], wrench[3]) + torque_body
            - w * self.cfg.angular_damping_nmsprad
            - w.cross(&(self.inertia * w));
        s.body_rate_radps += self.inertia_inv * torque * dt;
        s.world_from_body *= UnitQuaternion::from_scaled_axis(s.body_rate_radps * dt);
        s.world_from_body.renormalize();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_rest() -> RigidBodyState {
        RigidBodyState::at_rest(Vector3::new(0.0, 0.0, 1.0), 0.0)
    }

    #[test]
    fn hover_thrust_holds_the_vehicle() {
        let cfg = VehicleConfig::default();
        let mut q = Quadrotor::new(cfg, at_rest()).expect("valid vehicle");
        let cmd = q.mix(cfg.mass_kg * GRAVITY_MPS2, &Vector3::zeros());
        q.command(cmd);
        for _ in 0..5000 {
            q.step(1e-3, &Vector3::zeros(), &Vector3::zeros());
        }
        assert!((q.state.position_m - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-9);
    }

    #[test]
    fn mixer_inverts_the_allocation_and_torques_turn_the_right_way() {
        let cfg = VehicleConfig::default();
        let q = Quadrotor::new(cfg, at_rest()).expect("valid vehicle");
        let torque = Vector3::new(0.3, -0.2, 0.05);
        let t = q.mix(27.0, &torque);
        let w = q.allocation * t;
        assert!((w - Vector4::new(27.0, 0.3, -0.2, 0.05)).norm() < 1e-9);
        // Positive roll torque spins the vehicle about +x.
        let mut q = Quadrotor::new(cfg, at_rest()).expect("valid vehicle");
        q.command(q.mix(27.0, &Vector3::new(0.2, 0.0, 0.0)));
        for _ in 0..100 {
            q.step(1e-3, &Vector3::zeros(), &Vector3::zeros());
        }
        assert!(q.state.body_rate_radps.x > 0.0);
        assert!(q.state.body_rate_radps.y.abs() < 1e-9);
    }

    /// PX4's normalization against a hand calculation for the default S500: a unit roll or
    /// pitch command is 2 × 15 N × 0.24 m = 7.2 N·m, a unit yaw 4 × 15 N × 0.016 m = 0.96 N·m.
    #[test]
    fn normalized_torque_matches_a_hand_calculation() {
        let q = Quadrotor::new(VehicleConfig::default(), at_rest()).expect("valid vehicle");
        let unit = q.normalized_torque_nm();
        assert!((unit.x - 7.2).abs() < 1e-9 && (unit.y - 7.2).abs() < 1e-9, "{unit}");
        assert!((unit.z - 0.96).abs() < 1e-9, "{unit}");
        // MC_PITCHRATE_P 0.18 on J = 0.035 kg·m²: 37.0 rad/s² per rad/s.
        assert!((0.18 * unit.y / 0.035 - 37.028_571).abs() < 1e-5);
    }

    #[test]
    fn free_fall_without_thrust() {
        let cfg = VehicleConfig {
            drag_nspm: 0.0,
            ..VehicleConfig::default()
        };
        let mut q = Quadrotor::new(cfg, at_rest()).expect("valid vehicle");
        // Rotors stopped (command() does not clip; the mixer would).
        q.command(Vector4::zeros());
        q.thrust_n = Vector4::zeros();
        for _ in 0..1000 {
            q.step(1e-3, &Vector3::zeros(), &Vector3::zeros());
        }
        // z(1 s) = 1 − g/2 (semi-implicit Euler adds g·dt/2).
        let z = q.state.position_m.z;
        assert!((z - (1.0 - 0.5 * GRAVITY_MPS2)).abs() < 0.01, "{z}");
    }
}
