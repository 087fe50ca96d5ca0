//! Tool-tip contact with a plane: compression-only spring–damper along the normal and
//! regularized Coulomb friction along the surface.
//!
//! Penetration δ = (tip − point)·n with n the inward normal (into the board). While
//! δ > 0: F_n = max(0, k_e·δ + c_e·δ̇) (a damper cannot pull), the surface pushes the
//! tip with −F_n·n, and friction opposes the tangential slip velocity v_t with
//! μ·F_n·v_t/√(|v_t|² + v_s²) (viscous below the slip speed v_s, Coulomb above).
//! This is the paper's contact model (eq. 15) in the world frame.

use crate::config::SurfaceConfig;
use aerotouch_model::geometry::{rot_y, rot_z};
use nalgebra::{Matrix3, Vector3};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub point: Vector3<f64>,
    /// Board axes in the world: columns (inward normal, left, up).
    pub axes: Matrix3<f64>,
}

impl Plane {
    pub fn new(cfg: &SurfaceConfig) -> Self {
        Plane {
            point: Vector3::from(cfg.point_m),
            axes: rot_z(cfg.yaw_deg.to_radians()) * rot_y(cfg.tilt_deg.to_radians()),
        }
    }

    pub fn normal(&self) -> Vector3<f64> {
        self.axes.column(0).into_owned()
    }

    pub fn left(&self) -> Vector3<f64> {
        self.axes.column(1).into_owned()
    }

    pub fn up(&self) -> Vector3<f64> {
        self.axes.column(2).into_owned()
    }

    /// Signed distance of `p` beyond the surface (positive: inside the board).
    pub fn penetration(&self, p: &Vector3<f64>) -> f64 {
        (p - self.point).dot(&self.normal())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ContactState {
    /// Force of the surface on the tool tip, world, N.
    pub force_world_n: Vector3<f64>,
    /// Normal force magnitude F_n, N.
    pub normal_force_n: f64,
    pub penetration_m: f64,
    /// Tangential slip speed, m/s.
    pub slip_mps: f64,
}

pub fn contact(plane: &Plane, cfg: &SurfaceConfig, tip: &Vector3<f64>, tip_velocity: &Vector3<f64>) -> ContactState {
    let depth = plane.penetration(tip);
    if depth <= 0.0 {
        return ContactState {
            penetration_m: depth,
            ..Default::default()
        };
    }
    let n = plane.normal();
    let normal_rate = tip_velocity.dot(&n);
    let f_n = (cfg.stiffness_npm * depth + cfg.damping_nspm * normal_rate).max(0.0);
    let v_t = tip_velocity - n * normal_rate;
    let slip = v_t.norm();
    let friction = -v_t * (cfg.friction * f_n / (slip * slip + cfg.friction_slip_mps * cfg.friction_slip_mps).sqrt());
    ContactState {
        force_world_n: -n * f_n + friction,
        normal_force_n: f_n,
        penetration_m: depth,
        slip_mps: slip,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spring_damper_friction_and_compression_only() {
        let cfg = SurfaceConfig {
            tilt_deg: -6.0,
            friction: 0.3,
            ..SurfaceConfig::default()
        };
        let plane = Plane::new(&cfg);
        let n = plane.normal();
        // 1 cm in, at rest: 1 N at 100 N/m, pushing back along −n.
        let tip = plane.point + n * 0.01;
        let c = contact(&plane, &cfg, &tip, &Vector3::zeros());
        assert!((c.normal_force_n - 1.0).abs() < 1e-12);
        assert!((c.force_world_n + n).norm() < 1e-12);
        // Outside: nothing.
        let out = contact(&plane, &cfg, &(plane.point - n * 0.01), &Vector3::zeros());
        assert_eq!(out.force_world_n, Vector3::zeros());
        // Pulling out fast: the damper may not pull the tip in.
        let c = contact(&plane, &cfg, &tip, &(-n * 10.0));
        assert_eq!(c.normal_force_n, 0.0);
        // Sliding up: friction points down along the surface, magnitude μ·F_n.
        let c = contact(&plane, &cfg, &tip, &(plane.up() * 1.0));
        let friction = c.force_world_n + n * c.normal_force_n;
        assert!(friction.dot(&plane.up()) < 0.0);
        assert!((friction.norm() - 0.3 * c.normal_force_n).abs() < 1e-4);
        // The −6° board's inward normal points forward and up (a leaning board).
        assert!(n.x > 0.99 && n.z > 0.1);
    }
}
