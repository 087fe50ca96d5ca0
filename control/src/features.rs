//! Image features from four points (paper Sec. III, docs/control-law.md).
//!
//! Points are normalized image coordinates (camera frame x right, y down), in the order
//! eq. 6 needs: 1 = bottom-left, 2 = top-left, 3 = top-right, 4 = bottom-right
//! (index 0..3 here). [`order_points`] puts any four points of a convex quadrilateral in
//! that order.
//!
//! - s_r (eq. 6) from segment angles, with ṡ_r = L_rv·v + L_rr·ω.
//! - s_t (eq. 8) from point moments about the **centroid** (the paper prints a sum: a
//!   typo), with ṡ_t = L_tv·v + L_tr·ω.
//!
//! L_rr and L_tr need no depth. L_rv and L_tv need the plane 1/Z = A·x + B·y + C
//! ([`PlaneInverseDepth`]); the control law does not use them (eq. 12 takes L_rv = 0,
//! L_tv = −I, exact for a plane parallel to the image), but they are here so the tests
//! can check the whole interaction and the telemetry can report the coupling.

pub use aerotouch_model::quad::{order_points, FeatureError};
use nalgebra::{Matrix3, Vector2, Vector3};

/// The plane seen by the camera, as inverse depth: 1/Z = a·x + b·y + c.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneInverseDepth {
    pub a: f64,
    pub b: f64,
    pub c: f64,
}

impl PlaneInverseDepth {
    /// From the plane n·X = d in the camera frame (n unit, d > 0 the distance).
    pub fn from_normal_distance(normal: &Vector3<f64>, distance_m: f64) -> Self {
        PlaneInverseDepth {
            a: normal.x / distance_m,
            b: normal.y / distance_m,
            c: normal.z / distance_m,
        }
    }

    pub fn inverse_depth(&self, p: &Vector2<f64>) -> f64 {
        self.a * p.x + self.b * p.y + self.c
    }

    pub fn parallel(depth_m: f64) -> Self {
        PlaneInverseDepth {
            a: 0.0,
            b: 0.0,
            c: 1.0 / depth_m,
        }
    }
}

/// The angle of segment a→b and its interaction rows (docs/control-law.md, *derived*).
struct Segment {
    angle: f64,
    g_omega: Vector3<f64>,
    /// g^v divided by the plane factor: g^v = (A·Δx + B·Δy)/ℓ² · [Δy, −Δx, −c].
    dir: Vector3<f64>,
    dx: f64,
    dy: f64,
    l2: f64,
}

fn segment(a: &Vector2<f64>, b: &Vector2<f64>) -> Segment {
    let (dx, dy) = (b.x - a.x, b.y - a.y);
    let l2 = dx * dx + dy * dy;
    let c = a.x * b.y - b.x * a.y;
    Segment {
        angle: dy.atan2(dx),
        g_omega: Vector3::new(-dy * c / l2, dx * c / l2, -1.0),
        dir: Vector3::new(dy, -dx, -c),
        dx,
        dy,
        l2,
    }
}

impl Segment {
    fn g_v(&self, plane: &PlaneInverseDepth) -> Vector3<f64> {
        self.dir * ((plane.a * self.dx + plane.b * self.dy) / self.l2)
    }
}

/// Central moments of the four points (normalized by 1/4) about their centroid.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PointMoments {
    pub x_g: f64,
    pub y_g: f64,
    pub n20: f64,
    pub n11: f64,
    pub n02: f64,
    pub n30: f64,
    pub n21: f64,
    pub n12: f64,
    pub n03: f64,
}

impl PointMoments {
    pub fn of(points: &[Vector2<f64>; 4]) -> Self {
        let x_g = points.iter().map(|p| p.x).sum::<f64>() / 4.0;
        let y_g = points.iter().map(|p| p.y).sum::<f64>() / 4.0;
        let mut m = PointMoments {
            x_g,
            y_g,
            ..Default::default()
        };
        for p in points {
            let (dx, dy) = (p.x - x_g, p.y - y_g);
            m.n20 += dx * dx / 4.0;
            m.n11 += dx * dy / 4.0;
            m.n02 += dy * dy / 4.0;
            m.n30 += dx * dx * dx / 4.0;
            m.n21 += dx * dx * dy / 4.0;
            m.n12 += dx * dy * dy / 4.0;
            m.n03 += dy * dy * dy / 4.0;
        }
        m
    }

    /// a = n20 + n02: the spread of the points, ∝ 1/Z² for a parallel plane.
    pub fn area(&self) -> f64 {
        self.n20 + self.n02
    }
}

/// The four-point features of one camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureSet {
    /// Ordered, normalized points.
    pub points: [Vector2<f64>; 4],
    /// Rotational feature s_r (eq. 6), radians.
    pub s_r: Vector3<f64>,
    /// L_rr: ṡ_r = L_rr·ω for a parallel plane (and the ω part in general).
    pub l_rr: Matrix3<f64>,
    pub moments: PointMoments,
}

impl FeatureSet {
    /// Orders the points and computes s_r, L_rr and the moments.
    pub fn new(points: &[Vector2<f64>; 4]) -> Result<Self, FeatureError> {
        let p = order_points(points)?;
        Ok(Self::from_ordered(p))
    }

    /// As [`Self::new`] for points already in eq. 6's order.
    pub fn from_ordered(p: [Vector2<f64>; 4]) -> Self {
        let s12 = segment(&p[0], &p[1]);
        let s43 = segment(&p[3], &p[2]);
        let s23 = segment(&p[1], &p[2]);
        let s14 = segment(&p[0], &p[3]);
        let s_r = Vector3::new(
            0.5 * (s12.angle - s43.angle),
            0.5 * (s23.angle - s14.angle),
            -0.5 * (s14.angle + s23.angle),
        );
        let r1 = (s12.g_omega - s43.g_omega) * 0.5;
        let r2 = (s23.g_omega - s14.g_omega) * 0.5;
        let r3 = (s14.g_omega + s23.g_omega) * -0.5;
        let l_rr = Matrix3::from_rows(&[r1.transpose(), r2.transpose(), r3.transpose()]);
        FeatureSet {
            points: p,
            s_r,
            l_rr,
            moments: PointMoments::of(&p),
        }
    }

    /// The plane's unit normal in the camera frame, pointing back at the camera (z < 0),
    /// for four points that are the corners of a parallelogram on the plane (the board's
    /// markers are a square): the vanishing point of two parallel lines, as a homogeneous
    /// vector of normalized coordinates, is their direction in the camera frame, so the
    /// cross product of the two sides' directions is the normal. It needs no depth and no
    /// size, holds for any tilt, and is exact without noise; `None` for degenerate points.
    pub fn surface_normal(&self) -> Option<Vector3<f64>> {
        let h = self.points.map(|p| Vector3::new(p.x, p.y, 1.0));
        // Sides 1–2 ∥ 4–3 (left, right) and 2–3 ∥ 1–4 (top, bottom).
        let up = h[0].cross(&h[1]).cross(&h[3].cross(&h[2]));
        let across = h[1].cross(&h[2]).cross(&h[0].cross(&h[3]));
        let n = up.cross(&across).try_normalize(f64::MIN_POSITIVE)?;
        Some(if n.z > 0.0 { -n } else { n })
    }

    /// L_rv: the translational coupling of s_r (zero for a parallel plane).
    pub fn l_rv(&self, plane: &PlaneInverseDepth) -> Matrix3<f64> {
        let p = &self.points;
        let s12 = segment(&p[0], &p[1]);
        let s43 = segment(&p[3], &p[2]);
        let s23 = segment(&p[1], &p[2]);
        let s14 = segment(&p[0], &p[3]);
        let r1 = (s12.g_v(plane) - s43.g_v(plane)) * 0.5;
        let r2 = (s23.g_v(plane) - s14.g_v(plane)) * 0.5;
        let r3 = (s14.g_v(plane) + s23.g_v(plane)) * -0.5;
        Matrix3::from_rows(&[r1.transpose(), r2.transpose(), r3.transpose()])
    }

    /// a_n = C / (2√a): the depth-like scale of s_t for scale constant `c_scale`.
    pub fn a_n(&self, c_scale: f64) -> f64 {
        c_scale / (2.0 * self.moments.area().sqrt())
    }

    /// s_t = C/(2√a)·[x_g; y_g; 1] (eq. 8 with the centroid).
    pub fn s_t(&self, c_scale: f64) -> Vector3<f64> {
        let a_n = self.a_n(c_scale);
        Vector3::new(a_n * self.moments.x_g, a_n * self.moments.y_g, a_n)
    }

    /// The scale C that makes s_z = `depth_m` now: C = 2·depth·√a. At first contact the
    /// paper latches C = 2·l_cee·√a(t0).
    pub fn scale_for_depth(&self, depth_m: f64) -> f64 {
        2.0 * depth_m * self.moments.area().sqrt()
    }

    fn eps(&self) -> (f64, f64) {
        let m = &self.moments;
        let a = m.area();
        let (e20, e11, e02) = (m.n20 / a, m.n11 / a, m.n02 / a);
        let (e30, e21, e12, e03) = (m.n30 / a, m.n21 / a, m.n12 / a, m.n03 / a);
        let eps1 = e21 + e03 + m.x_g * e11 + m.y_g * e02;
        let eps2 = e30 + e12 + m.x_g * e20 + m.y_g * e11;
        (eps1, eps2)
    }

    /// L_tr: the rotational block of ṡ_t (no depth needed).
    pub fn l_tr(&self, c_scale: f64) -> Matrix3<f64> {
        let m = &self.moments;
        let s = self.s_t(c_scale);
        let (x_n, y_n, a_n) = (s.x, s.y, s.z);
        let (eps1, eps2) = self.eps();
        Matrix3::new(
            a_n * m.n11 - x_n * eps1,
            -a_n * (1.0 + m.n20) + x_n * eps2,
            y_n,
            a_n * (1.0 + m.n02) - y_n * eps1,
            -a_n * m.n11 + y_n * eps2,
            -x_n,
            -a_n * eps1 - y_n,
            a_n * eps2 + x_n,
            0.0,
        )
    }

    /// L_tv: the translational block of ṡ_t (−I·a_n/Z̄ for a parallel plane, i.e. −I at
    /// the contact depth once C is latched).
    pub fn l_tv(&self, c_scale: f64, plane: &PlaneInverseDepth) -> Matrix3<f64> {
        let m = &self.moments;
        let s = self.s_t(c_scale);
        let (x_n, y_n, a_n) = (s.x, s.y, s.z);
        let a = m.area();
        let (e20, e11, e02) = (m.n20 / a, m.n11 / a, m.n02 / a);
        let (eps1, eps2) = self.eps();
        let inv_z = plane.a * m.x_g + plane.b * m.y_g + plane.c;
        let p = plane.a * e20 + plane.b * e11;
        let q = plane.a * e11 + plane.b * e02;
        let r = plane.a * eps2 + plane.b * eps1;
        Matrix3::new(
            -a_n * inv_z + x_n * p,
            x_n * q,
            a_n * (plane.a * m.n20 + plane.b * m.n11) - x_n * r,
            y_n * p,
            -a_n * inv_z + y_n * q,
            a_n * (plane.a * m.n11 + plane.b * m.n02) - y_n * r,
            a_n * p,
            a_n * q,
            -a_n * (inv_z + r),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerotouch_model::geometry::{rot_x, rot_y, rot_z};
    use aerotouch_model::test_rng::TestRng;

    /// A random view of a rectangle of markers: camera-frame 3-D points and the plane.
    struct View {
        points_3d: [Vector3<f64>; 4],
        normal: Vector3<f64>,
        distance: f64,
    }

    fn random_view(rng: &mut TestRng) -> View {
        let tilt = 20f64.to_radians();
        // Plane normal within 20° of the optical axis.
        let r = rot_x(rng.range(-tilt, tilt)) * rot_y(rng.range(-tilt, tilt));
        let normal = r * Vector3::z();
        let distance = rng.range(0.25, 1.2);
        // Rectangle on the plane, rotated in-plane by up to ±20°, shifted off-axis.
        let (w, h) = (rng.range(0.08, 0.2), rng.range(0.08, 0.2));
        let spin = rot_z(rng.range(-0.35, 0.35));
        let centre = r * Vector3::new(rng.range(-0.08, 0.08), rng.range(-0.08, 0.08), 0.0) + normal * distance;
        let corners = [(-w, h), (-w, -h), (w, -h), (w, h)];
        let points_3d = corners.map(|(x, y)| centre + r * spin * Vector3::new(0.5 * x, 0.5 * y, 0.0));
        View {
            points_3d,
            normal,
            distance,
        }
    }

    #[test]
    fn surface_normal_is_the_plane_s_normal_for_any_view() {
        let mut rng = TestRng::new(31);
        for _ in 0..2000 {
            let view = random_view(&mut rng);
            let fs = FeatureSet::new(&project(&view.points_3d)).unwrap();
            let n = fs.surface_normal().expect("a normal");
            assert!((n + view.normal).norm() < 1e-9, "{n} vs {}", -view.normal);
        }
        // Square-on: straight back along the optical axis.
        let square = [(-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (1.0, 1.0)].map(|(x, y)| Vector2::new(0.2 * x, 0.2 * y));
        let n = FeatureSet::from_ordered(square).surface_normal().unwrap();
        assert!((n + Vector3::z()).norm() < 1e-12);
    }

    /// The estimate under pixel noise, as the retreat uses it: the board's 0.1 m square of
    /// markers seen from the contact depth to the stand-off (0.25–0.6 m), tilted up to 20°,
    /// each point off by up to 0.2 px (5× the largest error of the extractor on rendered
    /// frames, docs/results.md) at f = 460 px. The retreat needs a direction away from the
    /// board, not a precise one, and it averages ≈ 5 frames.
    #[test]
    fn surface_normal_under_pixel_noise() {
        let mut rng = TestRng::new(32);
        let noise = 0.2 / 460.0;
        let mut errors = Vec::new();
        for _ in 0..5000 {
            let tilt = 20f64.to_radians();
            let r = rot_x(rng.range(-tilt, tilt)) * rot_y(rng.range(-tilt, tilt)) * rot_z(rng.range(-0.35, 0.35));
            let normal = r * Vector3::z();
            let centre = Vector3::new(rng.range(-0.03, 0.03), rng.range(-0.03, 0.03), rng.range(0.25, 0.6));
            let corners = [(-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (1.0, 1.0)];
            let points_3d = corners.map(|(x, y)| centre + r * Vector3::new(0.05 * x, 0.05 * y, 0.0));
            let points =
                project(&points_3d).map(|p| p + Vector2::new(rng.range(-noise, noise), rng.range(-noise, noise)));
            let n = FeatureSet::new(&points).unwrap().surface_normal().expect("a normal");
            errors.push((-n).angle(&normal).to_degrees());
        }
        errors.sort_by(f64::total_cmp);
        let (p50, p99, worst) = (errors[2500], errors[4950], errors[4999]);
        eprintln!("surface normal under ±0.2 px: p50 {p50:.2}°, p99 {p99:.2}°, worst {worst:.2}°");
        assert!(
            p50 < 1.0 && p99 < 3.0 && worst < 5.0,
            "p50 {p50:.2}°, p99 {p99:.2}°, worst {worst:.2}°"
        );
    }

    fn project(points: &[Vector3<f64>; 4]) -> [Vector2<f64>; 4] {
        points.map(|p| Vector2::new(p.x / p.z, p.y / p.z))
    }

    /// Camera-frame velocity of a static point under camera twist (v, ω): Ẋ = −v − ω×X.
    fn moved(points: &[Vector3<f64>; 4], v: &Vector3<f64>, w: &Vector3<f64>, h: f64) -> [Vector3<f64>; 4] {
        points.map(|p| p + (-v - w.cross(&p)) * h)
    }

    fn random_twist(rng: &mut TestRng) -> (Vector3<f64>, Vector3<f64>) {
        let v = Vector3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0));
        let w = Vector3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), rng.range(-1.0, 1.0));
        (v, w)
    }

    /// Directional derivative of a feature along the twist, by central differences.
    fn fd<F: Fn(&FeatureSet) -> Vector3<f64>>(view: &View, v: &Vector3<f64>, w: &Vector3<f64>, f: F) -> Vector3<f64> {
        let h = 1e-6;
        let plus = FeatureSet::from_ordered(project(&moved(&view.points_3d, v, w, h)));
        let minus = FeatureSet::from_ordered(project(&moved(&view.points_3d, v, w, -h)));
        (f(&plus) - f(&minus)) / (2.0 * h)
    }

    #[test]
    fn rotational_interaction_matches_finite_differences() {
        let mut rng = TestRng::new(11);
        for _ in 0..500 {
            let view = random_view(&mut rng);
            let (v, w) = random_twist(&mut rng);
            let fs = FeatureSet::from_ordered(project(&view.points_3d));
            let plane = PlaneInverseDepth::from_normal_distance(&view.normal, view.distance);
            let predicted = fs.l_rv(&plane) * v + fs.l_rr * w;
            let numeric = fd(&view, &v, &w, |f| f.s_r);
            assert!(
                (predicted - numeric).norm() < 1e-6 * (1.0 + numeric.norm()),
                "predicted {predicted} numeric {numeric}"
            );
            assert_eq!(fs.l_rr.column(2), Vector3::new(0.0, 0.0, 1.0));
        }
    }

    #[test]
    fn translational_interaction_matches_finite_differences() {
        let mut rng = TestRng::new(12);
        for _ in 0..500 {
            let view = random_view(&mut rng);
            let (v, w) = random_twist(&mut rng);
            let fs = FeatureSet::from_ordered(project(&view.points_3d));
            let plane = PlaneInverseDepth::from_normal_distance(&view.normal, view.distance);
            let c_scale = rng.range(0.05, 0.5);
            let predicted = fs.l_tv(c_scale, &plane) * v + fs.l_tr(c_scale) * w;
            // C is a constant: evaluate s_t of the moved points with the same C.
            let numeric = fd(&view, &v, &w, |f| f.s_t(c_scale));
            assert!(
                (predicted - numeric).norm() < 1e-6 * (1.0 + numeric.norm()),
                "predicted {predicted} numeric {numeric}"
            );
        }
    }

    #[test]
    fn parallel_square_has_the_textbook_matrices() {
        // Centred square of half-side 0.1 m at depth 0.5 m: h̄ = 0.2.
        let z = 0.5;
        let pts = [(-0.1, 0.1), (-0.1, -0.1), (0.1, -0.1), (0.1, 0.1)].map(|(x, y)| Vector2::new(x / z, y / z));
        let fs = FeatureSet::from_ordered(pts);
        assert!((fs.l_rr - Matrix3::from_diagonal(&Vector3::new(0.2, 0.2, 1.0))).norm() < 1e-12);
        assert!(fs.s_r.norm() < 1e-12);
        let c_scale = fs.scale_for_depth(z);
        assert!((fs.s_t(c_scale) - Vector3::new(0.0, 0.0, z)).norm() < 1e-12);
        let plane = PlaneInverseDepth::parallel(z);
        assert!((fs.l_tv(c_scale, &plane) + Matrix3::identity()).norm() < 1e-12);
        assert!(fs.l_rv(&plane).norm() < 1e-12);
        // The marker diagonal is the provisional C: s_z is the metric depth.
        let diagonal = (0.2f64 * 0.2 + 0.2 * 0.2).sqrt();
        assert!((fs.s_t(diagonal).z - z).abs() < 1e-12);
    }

    #[test]
    fn ordering_recovers_eq6_order_from_any_permutation() {
        let mut rng = TestRng::new(13);
        let perms = [
            [0, 1, 2, 3],
            [3, 2, 1, 0],
            [2, 0, 3, 1],
            [1, 3, 0, 2],
            [0, 2, 1, 3],
            [3, 0, 2, 1],
        ];
        for _ in 0..300 {
            let view = random_view(&mut rng);
            let truth = project(&view.points_3d);
            for perm in perms {
                let shuffled = perm.map(|i| truth[i]);
                let ordered = order_points(&shuffled).expect("convex");
                assert_eq!(ordered, truth);
            }
        }
    }

    #[test]
    fn ordering_rejects_bad_quadrilaterals() {
        let collapsed = [Vector2::new(0.0, 0.0); 4];
        assert!(matches!(order_points(&collapsed), Err(FeatureError::Degenerate(_))));
        let arrow = [
            Vector2::new(-1.0, 1.0),
            Vector2::new(0.0, -1.0),
            Vector2::new(1.0, 1.0),
            Vector2::new(0.0, 0.5),
        ];
        assert_eq!(order_points(&arrow), Err(FeatureError::NotConvex));
        let nan = [
            Vector2::new(f64::NAN, 0.0),
            Vector2::new(0.0, 1.0),
            Vector2::new(1.0, 1.0),
            Vector2::new(1.0, 0.0),
        ];
        assert_eq!(order_points(&nan), Err(FeatureError::NotFinite));
    }
}
