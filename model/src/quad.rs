//! Four image points in the order the features need (eq. 6): bottom-left, top-left,
//! top-right, bottom-right, image y down. The extractor orders what it finds with
//! [`order_points`]; the features (`aerotouch-control`) refuse what it refuses. Its tests
//! are the features' (they share the projection helpers).

use crate::geometry::wrap_angle;
use nalgebra::Vector2;

/// Why four points do not make a usable feature set.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum FeatureError {
    #[error("points are (nearly) coincident: smallest separation {0:.2e}")]
    Degenerate(f64),
    #[error("points do not form a convex quadrilateral")]
    NotConvex,
    #[error("a point is not finite")]
    NotFinite,
}

/// Orders four points as eq. 6 expects: bottom-left, top-left, top-right, bottom-right
/// (image y down). Works for any in-plane rotation below 45°; beyond that the feature
/// s_r is singular anyway (docs/control-law.md).
pub fn order_points(points: &[Vector2<f64>; 4]) -> Result<[Vector2<f64>; 4], FeatureError> {
    if points.iter().any(|p| !p.x.is_finite() || !p.y.is_finite()) {
        return Err(FeatureError::NotFinite);
    }
    let centroid = points.iter().fold(Vector2::zeros(), |acc, p| acc + p) / 4.0;
    let mut min_sep = f64::INFINITY;
    for i in 0..4 {
        for j in (i + 1)..4 {
            min_sep = min_sep.min((points[i] - points[j]).norm());
        }
    }
    let scale = points.iter().map(|p| (p - centroid).norm()).fold(0.0, f64::max);
    if !(min_sep > 1e-9 && min_sep > 1e-3 * scale) {
        return Err(FeatureError::Degenerate(min_sep));
    }
    let angle = |p: &Vector2<f64>| (p.y - centroid.y).atan2(p.x - centroid.x);
    let mut idx = [0usize, 1, 2, 3];
    idx.sort_by(|&i, &j| angle(&points[i]).total_cmp(&angle(&points[j])));
    // Bottom-left sits at +135° about the centroid (x left, y down); the others follow in
    // increasing angle: top-left (−135°), top-right (−45°), bottom-right (+45°).
    let target = 0.75 * std::f64::consts::PI;
    let start = (0..4)
        .min_by(|&a, &b| {
            wrap_angle(angle(&points[idx[a]]) - target)
                .abs()
                .total_cmp(&wrap_angle(angle(&points[idx[b]]) - target).abs())
        })
        .unwrap_or(0);
    let ordered = [0, 1, 2, 3].map(|k| points[idx[(start + k) % 4]]);
    // Convexity: every turn has the same sign.
    let mut sign = 0.0;
    for k in 0..4 {
        let (a, b, c) = (ordered[k], ordered[(k + 1) % 4], ordered[(k + 2) % 4]);
        let e1 = b - a;
        let e2 = c - b;
        let cross = e1.x * e2.y - e1.y * e2.x;
        if cross == 0.0 || (sign != 0.0 && cross.signum() != sign) {
            return Err(FeatureError::NotConvex);
        }
        sign = cross.signum();
    }
    Ok(ordered)
}
