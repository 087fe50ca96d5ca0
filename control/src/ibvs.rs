//! Image-based visual servoing (paper eq. 12).
//!
//! ω_d = L_rr⁻¹·(ṡ_r,d + K_r·(s_r,d − s_r))
//! v_d = −(ṡ_t,d + K_t·(s_t,d − s_t)) + L_tr·ω_d,  K_t = diag(k_t1, k_t2, k1)
//!
//! The desired twist is of the camera, in the camera frame. Where L_rr is near-singular
//! ω_d is not updated (the paper's rule): the previous ω_d is kept.

use crate::features::FeatureSet;
use nalgebra::{Matrix3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IbvsGains {
    /// K_t diagonal: (k_t1, k_t2, k1).
    pub k_t: Vector3<f64>,
    /// K_r diagonal: (k_r1, k_r2, k_r3).
    pub k_r: Vector3<f64>,
    /// |det L_rr| below this counts as singular.
    pub min_det: f64,
}

/// The references for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IbvsReference {
    pub s_r: Vector3<f64>,
    pub s_r_rate: Vector3<f64>,
    pub s_t: Vector3<f64>,
    pub s_t_rate: Vector3<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IbvsOutput {
    /// Desired camera linear velocity (camera frame), m/s.
    pub linear_mps: Vector3<f64>,
    /// Desired camera angular velocity (camera frame), rad/s.
    pub angular_radps: Vector3<f64>,
    /// e_s,t = s_t,d − s_t.
    pub e_s_t: Vector3<f64>,
    /// e_s,r = s_r,d − s_r.
    pub e_s_r: Vector3<f64>,
    /// L_rr was singular this tick (ω_d held).
    pub singular: bool,
}

/// The law's only state is the held ω_d; the gains come with each call (the loop uses
/// the paper's gains in contact and faster ones in free flight).
#[derive(Debug, Clone, Copy, Default)]
pub struct Ibvs {
    last_angular: Vector3<f64>,
}

impl Ibvs {
    pub fn new() -> Self {
        Ibvs::default()
    }

    /// Forgets the held ω_d (on entering a servoing mode).
    pub fn reset(&mut self) {
        self.last_angular = Vector3::zeros();
    }

    pub fn update(
        &mut self,
        features: &FeatureSet,
        c_scale: f64,
        reference: &IbvsReference,
        gains: &IbvsGains,
    ) -> IbvsOutput {
        let e_s_r = reference.s_r - features.s_r;
        let s_t = features.s_t(c_scale);
        let e_s_t = reference.s_t - s_t;
        let l_rr: &Matrix3<f64> = &features.l_rr;
        let singular = l_rr.determinant().abs() < gains.min_det;
        let angular = if singular {
            self.last_angular
        } else {
            match l_rr.try_inverse() {
                Some(inv) => inv * (reference.s_r_rate + gains.k_r.component_mul(&e_s_r)),
                None => self.last_angular,
            }
        };
        self.last_angular = angular;
        let linear = -(reference.s_t_rate + gains.k_t.component_mul(&e_s_t)) + features.l_tr(c_scale) * angular;
        IbvsOutput {
            linear_mps: linear,
            angular_radps: angular,
            e_s_t,
            e_s_r,
            singular,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerotouch_model::geometry::{rot_x, rot_y, rot_z};
    use nalgebra::Vector2;

    /// Four markers (side 0.14 m) on a plane; camera starts rotated 15°/−12°/8° and offset,
    /// and is moved exactly by the commanded twist. Both feature errors must vanish.
    #[test]
    fn converges_from_a_rotated_pose() {
        let h = 0.07;
        let world = [(-h, h), (-h, -h), (h, -h), (h, h)].map(|(x, y)| Vector3::new(x, y, 0.0));
        // Camera pose in the marker frame (marker plane z = 0, camera looking along +z
        // towards it from z = −0.6).
        let mut r = rot_x(15f64.to_radians()) * rot_y(-12f64.to_radians()) * rot_z(8f64.to_radians());
        let mut p = Vector3::new(0.05, -0.04, -0.6);
        let gains = IbvsGains {
            k_t: Vector3::new(1.0, 1.0, 1.0),
            k_r: Vector3::new(1.0, 1.0, 1.0),
            min_det: 1e-6,
        };
        let mut ibvs = Ibvs::new();
        let reference = IbvsReference {
            s_r: Vector3::zeros(),
            s_r_rate: Vector3::zeros(),
            s_t: Vector3::new(0.0, 0.0, 0.4),
            s_t_rate: Vector3::zeros(),
        };
        let c_scale = (2.0f64 * 0.14 * 0.14).sqrt();
        let dt = 0.01;
        let mut last = None;
        for _ in 0..1500 {
            let pts = world.map(|w| {
                let c = r.transpose() * (w - p);
                Vector2::new(c.x / c.z, c.y / c.z)
            });
            let fs = FeatureSet::new(&pts).expect("valid view");
            let out = ibvs.update(&fs, c_scale, &reference, &gains);
            // Integrate the camera pose under the body-frame twist.
            p += r * out.linear_mps * dt;
            let w = out.angular_radps * dt;
            let angle = w.norm();
            if angle > 0.0 {
                r *= nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(w), angle).into_inner();
            }
            last = Some(out);
        }
        let out = last.expect("ran");
        assert!(out.e_s_r.norm() < 1e-4, "e_s_r {}", out.e_s_r);
        assert!(out.e_s_t.norm() < 1e-4, "e_s_t {}", out.e_s_t);
        // Aligned: optical axis along the marker normal, at the requested depth.
        assert!((r * Vector3::z() - Vector3::z()).norm() < 1e-3);
        assert!((p.z + 0.4).abs() < 1e-3);
    }

    #[test]
    fn singular_l_rr_keeps_the_previous_rate() {
        let gains = IbvsGains {
            k_t: Vector3::repeat(0.2),
            k_r: Vector3::repeat(0.2),
            min_det: 1e-4,
        };
        let mut ibvs = Ibvs::new();
        let good = FeatureSet::new(&[
            Vector2::new(-0.1, 0.12),
            Vector2::new(-0.1, -0.1),
            Vector2::new(0.1, -0.1),
            Vector2::new(0.1, 0.1),
        ])
        .expect("valid");
        let reference = IbvsReference {
            s_r: Vector3::zeros(),
            s_r_rate: Vector3::zeros(),
            s_t: Vector3::new(0.0, 0.0, 0.4),
            s_t_rate: Vector3::zeros(),
        };
        let first = ibvs.update(&good, 0.2, &reference, &gains);
        assert!(!first.singular && first.angular_radps.norm() > 0.0);
        // A tiny (far away) quadrilateral: det L_rr = h̄² → 0.
        let tiny = FeatureSet::new(&good.points.map(|p| p * 1e-3)).expect("valid");
        let second = ibvs.update(&tiny, 0.2, &reference, &gains);
        assert!(second.singular);
        assert_eq!(second.angular_radps, first.angular_radps);
    }
}
