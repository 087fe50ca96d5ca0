//! Rotations and Euler angles.
//!
//! Frames: world ENU (x east, y north, z up), body FLU (x forward, y left, z up).
//! Euler angles are ZYX: φ = (roll φ1, pitch φ2, yaw φ3) and
//! `world_from_body = Rz(φ3)·Ry(φ2)·Rx(φ1)`. With FLU, positive pitch is nose down.

use nalgebra::{Matrix3, Matrix3x2, Vector3};

/// `a` in [−π, π).
pub fn wrap_angle(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

pub fn rot_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

pub fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

pub fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// `[v]×`, so that `skew(a) * b == a.cross(&b)`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// `Rz(φ3)·Ry(φ2)·Rx(φ1)` for `euler = (φ1, φ2, φ3)`.
pub fn rotation_from_euler(euler: &Vector3<f64>) -> Matrix3<f64> {
    rot_z(euler.z) * rot_y(euler.y) * rot_x(euler.x)
}

/// The ZYX Euler angles (roll, pitch, yaw) of a rotation matrix; pitch in [−π/2, π/2].
pub fn euler_from_rotation(r: &Matrix3<f64>) -> Vector3<f64> {
    let pitch = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    let roll = r[(2, 1)].atan2(r[(2, 2)]);
    let yaw = r[(1, 0)].atan2(r[(0, 0)]);
    Vector3::new(roll, pitch, yaw)
}

/// W(φ) with `ω_body = W(φ)·φ̇` (paper eq. 3: Q_rp = its first two columns, Q_y the third).
pub fn euler_rate_matrix(euler: &Vector3<f64>) -> Matrix3<f64> {
    let (s1, c1) = euler.x.sin_cos();
    let (s2, c2) = euler.y.sin_cos();
    Matrix3::new(1.0, 0.0, -s2, 0.0, c1, s1 * c2, 0.0, -s1, c1 * c2)
}

/// Q_rp(φ1, φ2): maps (φ̇1, φ̇2) to body angular velocity.
pub fn q_rp(euler: &Vector3<f64>) -> Matrix3x2<f64> {
    euler_rate_matrix(euler).fixed_columns::<2>(0).into_owned()
}

/// Q_y(φ1, φ2): maps φ̇3 to body angular velocity.
pub fn q_y(euler: &Vector3<f64>) -> Vector3<f64> {
    euler_rate_matrix(euler).column(2).into_owned()
}

/// Euler rates from a body angular velocity; `None` at gimbal lock (|pitch| → 90°).
pub fn euler_rates(euler: &Vector3<f64>, body_rate: &Vector3<f64>) -> Option<Vector3<f64>> {
    if euler.y.cos().abs() < 1e-6 {
        return None;
    }
    euler_rate_matrix(euler).try_inverse().map(|w| w * body_rate)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_rng::TestRng;

    #[test]
    fn euler_round_trip() {
        let mut rng = TestRng::new(1);
        for _ in 0..1000 {
            let e = Vector3::new(rng.range(-1.2, 1.2), rng.range(-1.4, 1.4), rng.range(-3.1, 3.1));
            let back = euler_from_rotation(&rotation_from_euler(&e));
            assert!((back - e).norm() < 1e-9, "{e} -> {back}");
        }
    }

    /// ω_body from R^T·Ṙ = [ω]× by central differences equals W(φ)·φ̇.
    #[test]
    fn euler_rate_matrix_matches_finite_differences() {
        let mut rng = TestRng::new(2);
        let h = 1e-6;
        for _ in 0..500 {
            let e = Vector3::new(rng.range(-0.6, 0.6), rng.range(-0.6, 0.6), rng.range(-3.0, 3.0));
            let de = Vector3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0));
            let r = rotation_from_euler(&e);
            let rdot = (rotation_from_euler(&(e + de * h)) - rotation_from_euler(&(e - de * h))) / (2.0 * h);
            let omega_x = r.transpose() * rdot;
            let omega = Vector3::new(omega_x[(2, 1)], omega_x[(0, 2)], omega_x[(1, 0)]);
            let expect = euler_rate_matrix(&e) * de;
            assert!((omega - expect).norm() < 1e-7, "{omega} vs {expect}");
            let split = q_rp(&e) * de.fixed_rows::<2>(0) + q_y(&e) * de.z;
            assert!((split - expect).norm() < 1e-12);
            let back = euler_rates(&e, &expect).expect("not at gimbal lock");
            assert!((back - de).norm() < 1e-9);
        }
    }

    #[test]
    fn skew_is_the_cross_product() {
        let a = Vector3::new(0.3, -1.2, 2.0);
        let b = Vector3::new(-0.7, 0.4, 1.1);
        assert!((skew(&a) * b - a.cross(&b)).norm() < 1e-15);
    }

    #[test]
    fn flu_pitch_positive_is_nose_down() {
        let nose = rotation_from_euler(&Vector3::new(0.0, 0.1, 0.0)) * Vector3::x();
        assert!(nose.z < 0.0);
    }
}
