//! Forward and inverse kinematics of the quadrotor + 2-DOF arm (paper eqs. 1–4, 13).
//!
//! Arm (our parametrization, docs/control-law.md): joint 1 rolls about body x, joint 2 pitches
//! about the joint-1-rotated y; both axes pass through the arm base `base_in_body_m`
//! (p_ba). `tool_from_body = Rx(θ1)·Ry(θ2)`; at θ = 0 the tool frame is the body frame
//! (FLU). The tool points along its x axis, and so does the camera's optical axis:
//! `R_ac = [[0,0,1],[−1,0,0],[0,−1,0]]` (camera x right = −tool y, camera y down =
//! −tool z). Symbols: R_bc/p_bc camera in body, J_bc^c the camera angular Jacobian in the
//! camera frame, J_t,bc the camera translational Jacobian in the body frame.

use crate::geometry::{euler_rate_matrix, q_rp, q_y, rot_x, rot_y, skew};
use aerotouch_proto::param::Spec;
use nalgebra::{Matrix3, Matrix3x2, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Where the arm, the tool tip and the camera are.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArmGeometry {
    /// Arm base (both joint axes) in the body frame, metres (p_ba).
    pub base_in_body_m: [f64; 3],
    /// Camera centre in the tool frame, metres (p_ac).
    pub camera_in_tool_m: [f64; 3],
    /// Tool tip in the tool frame, metres.
    pub tip_in_tool_m: [f64; 3],
}

impl Default for ArmGeometry {
    /// docs/control-law.md estimates: base 12 cm ahead and 8 cm below the centre of mass, tool tip
    /// 0.5 m from the pitch joint, camera 0.2 m along the tool and 5 cm above its axis
    /// (so the tool stays out of the view): l_cee = 0.3 m.
    fn default() -> Self {
        ArmGeometry {
            base_in_body_m: [0.12, 0.0, -0.08],
            camera_in_tool_m: [0.2, 0.0, 0.05],
            tip_in_tool_m: [0.5, 0.0, 0.0],
        }
    }
}

/// R_ac: camera axes in the tool frame (columns: camera x, y, z).
pub fn camera_in_tool_rotation() -> Matrix3<f64> {
    Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0)
}

impl ArmGeometry {
    pub const PARAMS: &'static [Spec] = &[
        Spec::finite("base_in_body_m", "m").fixed(),
        Spec::finite("camera_in_tool_m", "m").fixed(),
        Spec::finite("tip_in_tool_m", "m").fixed(),
    ];

    /// Finite coordinates, and the tool tip ahead of the camera along the tool.
    pub fn validate(&self, key: &str) -> Result<(), aerotouch_proto::validate::Invalid> {
        aerotouch_proto::param::check(key, self, &[("", Self::PARAMS)])?;
        aerotouch_proto::validate::positive(&format!("{key} l_cee (tip x − camera x)"), &[self.l_cee()])
    }

    pub fn p_ba(&self) -> Vector3<f64> {
        Vector3::from(self.base_in_body_m)
    }

    pub fn p_ac(&self) -> Vector3<f64> {
        Vector3::from(self.camera_in_tool_m)
    }

    pub fn p_at(&self) -> Vector3<f64> {
        Vector3::from(self.tip_in_tool_m)
    }

    /// l_cee: the axial distance (along the optical axis) from the camera centre to the
    /// tool tip, i.e. the camera depth of a surface the tip touches squarely.
    pub fn l_cee(&self) -> f64 {
        self.tip_in_tool_m[0] - self.camera_in_tool_m[0]
    }

    /// R_ba = Rx(θ1)·Ry(θ2).
    pub fn tool_rotation(&self, theta: &Vector2<f64>) -> Matrix3<f64> {
        rot_x(theta.x) * rot_y(theta.y)
    }

    /// (R_bc, p_bc): the camera pose in the body frame.
    pub fn camera_in_body(&self, theta: &Vector2<f64>) -> (Matrix3<f64>, Vector3<f64>) {
        let r_ba = self.tool_rotation(theta);
        (r_ba * camera_in_tool_rotation(), self.p_ba() + r_ba * self.p_ac())
    }

    /// The tool tip in the body frame.
    pub fn tip_in_body(&self, theta: &Vector2<f64>) -> Vector3<f64> {
        self.p_ba() + self.tool_rotation(theta) * self.p_at()
    }

    /// J_bc^c: ω_bc^c = J_bc^c·θ̇.
    pub fn camera_rotation_jacobian(&self, theta: &Vector2<f64>) -> Matrix3x2<f64> {
        let (r_bc, _) = self.camera_in_body(theta);
        let axes = Matrix3x2::from_columns(&[Vector3::x(), rot_x(theta.x) * Vector3::y()]);
        r_bc.transpose() * axes
    }

    /// J_t,bc: ṗ_bc^b = J_t,bc·θ̇.
    pub fn camera_translation_jacobian(&self, theta: &Vector2<f64>) -> Matrix3x2<f64> {
        self.point_jacobian(theta, &self.p_ac())
    }

    /// d/dt (body position of a point fixed in the tool frame) = J·θ̇.
    pub fn point_jacobian(&self, theta: &Vector2<f64>, point_in_tool: &Vector3<f64>) -> Matrix3x2<f64> {
        let (rx, ry) = (rot_x(theta.x), rot_y(theta.y));
        Matrix3x2::from_columns(&[
            skew(&Vector3::x()) * rx * ry * point_in_tool,
            rx * skew(&Vector3::y()) * ry * point_in_tool,
        ])
    }
}

/// The camera twist in the camera frame: `(ṗ_Ic^c, ω_Ic^c)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraTwist {
    pub linear_mps: Vector3<f64>,
    pub angular_radps: Vector3<f64>,
}

/// Forward kinematics (eqs. 3, 4): the camera twist from the vehicle's velocity (world),
/// attitude and Euler rates and the joint angles and rates.
pub fn camera_twist(
    arm: &ArmGeometry,
    world_from_body: &Matrix3<f64>,
    euler: &Vector3<f64>,
    velocity_world: &Vector3<f64>,
    euler_rate: &Vector3<f64>,
    theta: &Vector2<f64>,
    theta_rate: &Vector2<f64>,
) -> CameraTwist {
    let (r_bc, p_bc) = arm.camera_in_body(theta);
    let omega_b = euler_rate_matrix(euler) * euler_rate;
    let angular = r_bc.transpose() * omega_b + arm.camera_rotation_jacobian(theta) * theta_rate;
    let linear = r_bc.transpose()
        * (world_from_body.transpose() * velocity_world - skew(&p_bc) * omega_b
            + arm.camera_translation_jacobian(theta) * theta_rate);
    CameraTwist {
        linear_mps: linear,
        angular_radps: angular,
    }
}

/// Eq. 13, first line: `[φ̇_d3; θ̇_d] = [R_bcᵀ·Q_y, J_bc^c]⁻¹ (ω_d − R_bcᵀ·Q_rp·[φ̇1; φ̇2])`.
/// For the 2-DOF arm the matrix is 3×3 (the paper's "n_a > 2" is a typo for ≥ 2), so the
/// pseudo-inverse is an inverse. Returns `None` where it is singular.
pub fn solve_rates(
    arm: &ArmGeometry,
    euler: &Vector3<f64>,
    roll_pitch_rate: &Vector2<f64>,
    theta: &Vector2<f64>,
    angular_des: &Vector3<f64>,
) -> Option<(f64, Vector2<f64>)> {
    let (r_bc, _) = arm.camera_in_body(theta);
    let j = arm.camera_rotation_jacobian(theta);
    let m = Matrix3::from_columns(&[
        r_bc.transpose() * q_y(euler),
        j.column(0).into_owned(),
        j.column(1).into_owned(),
    ]);
    if m.determinant().abs() < 1e-6 {
        return None;
    }
    let rhs = angular_des - r_bc.transpose() * q_rp(euler) * roll_pitch_rate;
    let sol = m.try_inverse()? * rhs;
    Some((sol.x, Vector2::new(sol.y, sol.z)))
}

/// Eq. 13, second line: the vehicle velocity (world) that gives the desired camera
/// velocity `linear_des` (camera frame) given the body rates and joint rates actually
/// applied: ṗ_Ib,d = R_Ib·(R_bc·ṗ_c,d + [p_bc]×·ω_b − J_t,bc·θ̇).
pub fn body_velocity(
    arm: &ArmGeometry,
    world_from_body: &Matrix3<f64>,
    euler: &Vector3<f64>,
    euler_rate: &Vector3<f64>,
    theta: &Vector2<f64>,
    theta_rate: &Vector2<f64>,
    linear_des: &Vector3<f64>,
) -> Vector3<f64> {
    let (r_bc, p_bc) = arm.camera_in_body(theta);
    let omega_b = euler_rate_matrix(euler) * euler_rate;
    world_from_body * (r_bc * linear_des + skew(&p_bc) * omega_b - arm.camera_translation_jacobian(theta) * theta_rate)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rotation_from_euler;
    use crate::test_rng::TestRng;

    struct Pose {
        euler: Vector3<f64>,
        euler_rate: Vector3<f64>,
        velocity: Vector3<f64>,
        theta: Vector2<f64>,
        theta_rate: Vector2<f64>,
    }

    fn random_pose(rng: &mut TestRng) -> Pose {
        let tilt = 20f64.to_radians();
        Pose {
            euler: Vector3::new(rng.range(-tilt, tilt), rng.range(-tilt, tilt), rng.range(-3.0, 3.0)),
            euler_rate: Vector3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)),
            velocity: Vector3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)),
            theta: Vector2::new(rng.range(-tilt, tilt), rng.range(-0.8, 0.8)),
            theta_rate: Vector2::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0)),
        }
    }

    /// World pose of the camera at time t along the straight-line motion of the pose.
    fn camera_pose(arm: &ArmGeometry, p: &Pose, t: f64) -> (Matrix3<f64>, Vector3<f64>) {
        let r_ib = rotation_from_euler(&(p.euler + p.euler_rate * t));
        let (r_bc, p_bc) = arm.camera_in_body(&(p.theta + p.theta_rate * t));
        (r_ib * r_bc, p.velocity * t + r_ib * p_bc)
    }

    #[test]
    fn camera_twist_matches_finite_differences() {
        let arm = ArmGeometry::default();
        let mut rng = TestRng::new(21);
        let h = 1e-6;
        for _ in 0..500 {
            let p = random_pose(&mut rng);
            let (r0, _) = camera_pose(&arm, &p, 0.0);
            let (rp, pp) = camera_pose(&arm, &p, h);
            let (rm, pm) = camera_pose(&arm, &p, -h);
            let w = r0.transpose() * (rp - rm) / (2.0 * h);
            let angular = Vector3::new(w[(2, 1)], w[(0, 2)], w[(1, 0)]);
            let linear = r0.transpose() * (pp - pm) / (2.0 * h);
            let r_ib = rotation_from_euler(&p.euler);
            let tw = camera_twist(
                &arm,
                &r_ib,
                &p.euler,
                &p.velocity,
                &p.euler_rate,
                &p.theta,
                &p.theta_rate,
            );
            assert!(
                (tw.angular_radps - angular).norm() < 1e-7,
                "{} vs {angular}",
                tw.angular_radps
            );
            assert!((tw.linear_mps - linear).norm() < 1e-7, "{} vs {linear}", tw.linear_mps);
        }
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let arm = ArmGeometry::default();
        let mut rng = TestRng::new(22);
        let h = 1e-6;
        for _ in 0..300 {
            let p = random_pose(&mut rng);
            let (r0, _) = arm.camera_in_body(&p.theta);
            let (rp, pp) = arm.camera_in_body(&(p.theta + p.theta_rate * h));
            let (rm, pm) = arm.camera_in_body(&(p.theta - p.theta_rate * h));
            let w = r0.transpose() * (rp - rm) / (2.0 * h);
            let angular = Vector3::new(w[(2, 1)], w[(0, 2)], w[(1, 0)]);
            assert!((arm.camera_rotation_jacobian(&p.theta) * p.theta_rate - angular).norm() < 1e-7);
            let linear = (pp - pm) / (2.0 * h);
            assert!((arm.camera_translation_jacobian(&p.theta) * p.theta_rate - linear).norm() < 1e-7);
        }
    }

    /// IK then FK reproduces the desired camera twist when all three solved rates are applied.
    #[test]
    fn inverse_kinematics_inverts_forward_kinematics() {
        let arm = ArmGeometry::default();
        let mut rng = TestRng::new(23);
        for _ in 0..500 {
            let p = random_pose(&mut rng);
            let r_ib = rotation_from_euler(&p.euler);
            let v_des = Vector3::new(rng.range(-0.5, 0.5), rng.range(-0.5, 0.5), rng.range(-0.5, 0.5));
            let w_des = Vector3::new(rng.range(-0.5, 0.5), rng.range(-0.5, 0.5), rng.range(-0.5, 0.5));
            let rp = Vector2::new(p.euler_rate.x, p.euler_rate.y);
            let (yaw_rate, theta_rate) = solve_rates(&arm, &p.euler, &rp, &p.theta, &w_des).expect("regular");
            let euler_rate = Vector3::new(rp.x, rp.y, yaw_rate);
            let vel = body_velocity(&arm, &r_ib, &p.euler, &euler_rate, &p.theta, &theta_rate, &v_des);
            let tw = camera_twist(&arm, &r_ib, &p.euler, &vel, &euler_rate, &p.theta, &theta_rate);
            assert!((tw.angular_radps - w_des).norm() < 1e-9);
            assert!((tw.linear_mps - v_des).norm() < 1e-9);
        }
    }

    /// Eq. 14 with Sec. VI-B's roll compensation: with θ1 = −φ1 the tool axis in the world
    /// is Rz(φ3)·Ry(φ2 + θ2)·e1, so φ2 + θ2 alone sets the tool's pitch.
    #[test]
    fn roll_compensation_leaves_the_tool_pitch_to_phi2_plus_theta2() {
        let arm = ArmGeometry::default();
        let mut rng = TestRng::new(24);
        for _ in 0..500 {
            let p = random_pose(&mut rng);
            let theta = Vector2::new(-p.euler.x, p.theta.y);
            let axis = rotation_from_euler(&p.euler) * arm.tool_rotation(&theta) * Vector3::x();
            let expect = crate::geometry::rot_z(p.euler.z) * rot_y(p.euler.y + theta.y) * Vector3::x();
            assert!((axis - expect).norm() < 1e-12, "{axis} vs {expect}");
            // Without the compensation the roll leaks into the tool axis.
            let uncompensated =
                rotation_from_euler(&p.euler) * arm.tool_rotation(&Vector2::new(0.0, theta.y)) * Vector3::x();
            if p.euler.x.abs() > 0.05 && theta.y.abs() > 0.1 {
                assert!((uncompensated - expect).norm() > 1e-4);
            }
        }
    }

    #[test]
    fn nominal_geometry() {
        let arm = ArmGeometry::default();
        assert!((arm.l_cee() - 0.3).abs() < 1e-12);
        let (r_bc, _) = arm.camera_in_body(&Vector2::zeros());
        // Optical axis forward, image x to the right (−y), image y down (−z).
        assert_eq!(r_bc * Vector3::z(), Vector3::x());
        assert_eq!(r_bc * Vector3::x(), -Vector3::y());
        assert_eq!(r_bc * Vector3::y(), -Vector3::z());
    }
}
