//! The airframe against the board. The world's contact model is the tool's tip only (the
//! force sensor's spring–damper, `contact`); the rest of the vehicle is a hull of its four
//! rotor discs (a propeller sweeps a disc: whatever reaches the board first breaks it) and the
//! frame's box (centre plate, computer, batteries). A hull part reaching the surface is a
//! crash: the run ends there, with the impact speed of the point that struck.
//!
//! A disc of centre c, axis a (the body's z) and radius r reaches furthest along the inward
//! normal n at c + r·u, u the unit projection of n on the disc's plane, so its penetration is
//! (c − p)·n + r·|n − (n·a)·a|; a box's deepest corner is c + Σ sign(n·e_i)·h_i·e_i.

use crate::config::VehicleConfig;
use crate::contact::Plane;
use crate::vehicle::RigidBodyState;
use nalgebra::Vector3;
use serde::Serialize;

/// The hull part that struck.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HullPart {
    /// A rotor's disc, numbered as the mixer numbers them (1–4).
    Rotor(u8),
    Frame,
}

impl HullPart {
    pub fn label(&self) -> String {
        match self {
            HullPart::Rotor(i) => format!("rotor {i}"),
            HullPart::Frame => "frame".into(),
        }
    }
}

/// The first time the hull reached the surface.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Crash {
    pub time_s: f64,
    pub part: HullPart,
    /// The struck point's speed into the surface, m/s.
    pub impact_speed_mps: f64,
}

/// The hull part reaching deepest toward the surface: its penetration (positive: through
/// the surface) and the point, world frame.
pub fn deepest(cfg: &VehicleConfig, body: &RigidBodyState, plane: &Plane) -> (HullPart, f64, Vector3<f64>) {
    let r = body.world_from_body.to_rotation_matrix().into_inner();
    let n = plane.normal();
    let axis = r.column(2).into_owned();
    let across = n - axis * n.dot(&axis);
    let reach = across.try_normalize(1e-12).unwrap_or_else(Vector3::zeros) * cfg.prop_radius_m;
    let mut worst = (HullPart::Frame, f64::NEG_INFINITY, body.position_m);
    for (i, (x, y)) in crate::vehicle::rotor_positions(cfg.rotor_arm_m).into_iter().enumerate() {
        let centre = body.position_m + r * Vector3::new(x, y, cfg.rotor_height_m);
        let point = centre + reach;
        let depth = plane.penetration(&point);
        if depth > worst.1 {
            worst = (HullPart::Rotor(i as u8 + 1), depth, point);
        }
    }
    let h = cfg.frame_half_extents_m;
    let mut corner = body.position_m;
    for (k, half) in h.iter().enumerate() {
        let e = r.column(k).into_owned();
        corner += e * (half * n.dot(&e).signum());
    }
    let depth = plane.penetration(&corner);
    if depth > worst.1 {
        worst = (HullPart::Frame, depth, corner);
    }
    worst
}

/// `Some` when the hull has reached the surface: which part, and how fast its point moves
/// into the surface.
pub fn check(cfg: &VehicleConfig, body: &RigidBodyState, plane: &Plane, time_s: f64) -> Option<Crash> {
    let (part, depth, point) = deepest(cfg, body, plane);
    if depth <= 0.0 {
        return None;
    }
    let omega = body.world_from_body * body.body_rate_radps;
    let v = body.velocity_mps + omega.cross(&(point - body.position_m));
    Some(Crash {
        time_s,
        part,
        impact_speed_mps: v.dot(&plane.normal()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SurfaceConfig;
    use nalgebra::UnitQuaternion;

    fn wall() -> Plane {
        // The vertical board 1 m ahead, its inward normal +x.
        Plane::new(&SurfaceConfig {
            tilt_deg: 0.0,
            point_m: [1.0, 0.0, 1.5],
            ..SurfaceConfig::default()
        })
    }

    #[test]
    fn a_level_vehicle_reaches_the_wall_with_its_front_rotors_edge() {
        let cfg = VehicleConfig::default();
        let plane = wall();
        // The front rotors' centres are rotor_arm·cos 45° ahead; their discs reach r further.
        let reach = cfg.rotor_arm_m * std::f64::consts::FRAC_1_SQRT_2 + cfg.prop_radius_m;
        let at = |x: f64| RigidBodyState::at_rest(Vector3::new(x, 0.0, 1.5), 0.0);
        let (part, depth, _) = deepest(&cfg, &at(0.0), &plane);
        assert!(matches!(part, HullPart::Rotor(_)));
        assert!((depth - (reach - 1.0)).abs() < 1e-12, "{depth}");
        assert!(check(&cfg, &at(1.0 - reach - 1e-6), &plane, 0.0).is_none());
        let mut moving = at(1.0 - reach + 1e-6);
        moving.velocity_mps = Vector3::new(0.4, 0.3, 0.0);
        let crash = check(&cfg, &moving, &plane, 2.0).expect("a crash");
        assert!((crash.impact_speed_mps - 0.4).abs() < 1e-12);
        assert_eq!(crash.time_s, 2.0);
    }

    #[test]
    fn a_tilted_disc_reaches_further_and_a_yaw_moves_the_rotor_that_leads() {
        let cfg = VehicleConfig::default();
        let plane = wall();
        let level = RigidBodyState::at_rest(Vector3::new(0.0, 0.0, 1.5), 0.0);
        let (_, flat, _) = deepest(&cfg, &level, &plane);
        // Pitched forward 20°: the front discs lean toward the wall, their tips reach ahead.
        let mut pitched = level;
        pitched.world_from_body = UnitQuaternion::from_euler_angles(0.0, 20f64.to_radians(), 0.0);
        let (_, leaning, _) = deepest(&cfg, &pitched, &plane);
        // By brute force over the disc's rim, the closed form is the deepest point.
        let r = pitched.world_from_body.to_rotation_matrix().into_inner();
        let mut best = f64::NEG_INFINITY;
        for (x, y) in crate::vehicle::rotor_positions(cfg.rotor_arm_m) {
            let c = pitched.position_m + r * Vector3::new(x, y, cfg.rotor_height_m);
            for k in 0..3600 {
                let a = f64::from(k) * std::f64::consts::TAU / 3600.0;
                let rim = c + r * Vector3::new(a.cos(), a.sin(), 0.0) * cfg.prop_radius_m;
                best = best.max(plane.penetration(&rim));
            }
        }
        assert!((leaning - best).abs() < 1e-6, "{leaning} vs {best}");
        assert!((leaning - flat).abs() > 1e-3, "pitching moves the deepest point");
        // Yawed 45°: one rotor points straight at the wall.
        let mut yawed = level;
        yawed.world_from_body = UnitQuaternion::from_euler_angles(0.0, 0.0, 45f64.to_radians());
        let (_, depth, _) = deepest(&cfg, &yawed, &plane);
        assert!((depth - (cfg.rotor_arm_m + cfg.prop_radius_m - 1.0)).abs() < 1e-12);
    }
}
