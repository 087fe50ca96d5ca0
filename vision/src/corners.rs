//! Corner features: the grid's X-corners and the ArUco markers' centres (see `mod.rs`).

use super::board::{BoardSpec, ARUCO_CELLS, ARUCO_DICTIONARY};
use super::{Candidate, LossReason, VisionConfig, VisionError};
use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_model::image::GrayImage;
use nalgebra::Vector2;
use opencv::boxed_ref::BoxedRef;
use opencv::core::{self, Mat, Point2f, Ptr, Rect, Size, TermCriteria, Vector};
use opencv::prelude::*;
use opencv::{aruco, calib3d, imgproc};

type Found<T> = Result<Result<T, LossReason>, VisionError>;

/// Bilinear sample, or `None` outside the image.
fn sample(image: &GrayImage, p: Vector2<f64>) -> Option<f64> {
    let (x0, y0) = (p.x.floor(), p.y.floor());
    let inside =
        x0 >= 0.0 && y0 >= 0.0 && x0 + 1.0 < f64::from(image.width_px()) && y0 + 1.0 < f64::from(image.height_px());
    if !inside {
        return None; // also for NaN
    }
    let (fx, fy) = (p.x - x0, p.y - y0);
    let (x, y) = (x0 as u32, y0 as u32);
    let v = |dx, dy| f64::from(image.get(x + dx, y + dy));
    Some((v(0, 0) * (1.0 - fx) + v(1, 0) * fx) * (1.0 - fy) + (v(0, 1) * (1.0 - fx) + v(1, 1) * fx) * fy)
}

/// Whether `p` is an X-corner: on a circle around it the grey level alternates
/// light/dark in four sectors, with `min_contrast` between them.
fn is_x_corner(image: &GrayImage, p: Vector2<f64>, radius: f64, min_contrast: f64) -> Result<(), LossReason> {
    const N: usize = 24;
    let mut values = [0.0; N];
    for (k, v) in values.iter_mut().enumerate() {
        let a = std::f64::consts::TAU * k as f64 / N as f64;
        *v = sample(image, p + Vector2::new(a.cos(), a.sin()) * radius).ok_or(LossReason::AtBorder)?;
    }
    let mut sorted = values;
    sorted.sort_by(f64::total_cmp);
    let contrast =
        sorted[N / 2..].iter().sum::<f64>() / (N / 2) as f64 - sorted[..N / 2].iter().sum::<f64>() / (N / 2) as f64;
    if contrast < min_contrast {
        return Err(LossReason::LowContrast);
    }
    let mid = 0.5 * (sorted[N / 2 - 1] + sorted[N / 2]);
    let light: Vec<bool> = values.iter().map(|v| *v > mid).collect();
    let changes = (0..N).filter(|&k| light[k] != light[(k + 1) % N]).count();
    // Four sectors, none of them a sliver (a sector spans about a quarter turn).
    let mut runs = Vec::new();
    let start = (0..N).find(|&k| light[k] != light[(k + N - 1) % N]).unwrap_or(0);
    let mut len = 0;
    for i in 0..N {
        let k = (start + i) % N;
        if i > 0 && light[k] != light[(k + N - 1) % N] {
            runs.push(len);
            len = 0;
        }
        len += 1;
    }
    runs.push(len);
    // At the corner itself the pattern is point-symmetric: opposite samples agree.
    // (Samples on an edge may go either way: one pair per edge line.)
    let symmetric = (0..N / 2).filter(|&k| light[k] == light[k + N / 2]).count();
    if changes == 4 && runs.iter().all(|&r| r >= 2) && symmetric + 2 >= N / 2 {
        Ok(())
    } else {
        Err(LossReason::NotACorner)
    }
}

fn criteria() -> opencv::Result<TermCriteria> {
    TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 30, 0.005)
}

/// `cornerSubPix` on `points` in place, with a window of half-size `win`.
fn refine(mat: &BoxedRef<'_, Mat>, points: &mut [Vector2<f64>], win: i32) -> opencv::Result<()> {
    let mut v: Vector<Point2f> = points.iter().map(|p| Point2f::new(p.x as f32, p.y as f32)).collect();
    imgproc::corner_sub_pix(mat, &mut v, Size::new(win, win), Size::new(-1, -1), criteria()?)?;
    for (p, q) in points.iter_mut().zip(v.iter()) {
        *p = Vector2::new(f64::from(q.x), f64::from(q.y));
    }
    Ok(())
}

/// The four outermost inner corners of the checkerboard, in board order.
pub(super) fn find_grid(
    cfg: &VisionConfig,
    board: &BoardSpec,
    k: &aerotouch_model::camera::CameraIntrinsics,
    mat: &BoxedRef<'_, Mat>,
    image: &GrayImage,
    prev: Option<&[Candidate; 4]>,
) -> Found<[Candidate; 4]> {
    let squares = board.marker_spacing_m.map(|s| (s / board.grid_square_m).round());
    let (mut points, mut size) = match prev {
        Some(prev) => (prev.map(|c| c.predicted()), prev.map(|c| c.size_px)),
        None => {
            let [nx, ny] = board.grid_squares().map(|n| n as i32);
            let pattern = Size::new(nx - 1, ny - 1);
            let expected = ((nx - 1) * (ny - 1)) as usize;
            let mut corners: Vector<Point2f> = Vector::new();
            // The search on a half-size image first (about 4× faster; the refinement
            // below works at full size), then at full size if the grid is too small there.
            let mut half = Mat::default();
            imgproc::resize(mat, &mut half, Size::new(0, 0), 0.5, 0.5, imgproc::INTER_AREA)?;
            let (found, scale) = if calib3d::find_chessboard_corners_sb(
                &half,
                pattern,
                &mut corners,
                calib3d::CALIB_CB_NORMALIZE_IMAGE,
            )? && corners.len() == expected
            {
                (true, 2.0)
            } else {
                let found =
                    calib3d::find_chessboard_corners_sb(mat, pattern, &mut corners, calib3d::CALIB_CB_NORMALIZE_IMAGE)?;
                (found && corners.len() == expected, 1.0)
            };
            if !found {
                return Ok(Err(LossReason::TooFew));
            }
            // Half-size pixel i covers full-size pixels 2i and 2i + 1: centre 2i + ½.
            let offset = 0.5 * (scale - 1.0);
            let at = |i: i32| -> opencv::Result<Vector2<f64>> {
                let p = corners.get(i as usize)?;
                Ok(Vector2::new(
                    f64::from(p.x) * scale + offset,
                    f64::from(p.y) * scale + offset,
                ))
            };
            let last_row = (ny - 2) * (nx - 1);
            let extremes = [at(0)?, at(nx - 2)?, at(last_row)?, at(last_row + nx - 2)?];
            let cands = extremes.map(|px| Candidate {
                px,
                ..Candidate::default()
            });
            let Some(ordered) = super::markers::in_board_order(k, cands) else {
                return Ok(Err(LossReason::BadLayout));
            };
            let pts = ordered.map(|c| c.px);
            (pts, square_sizes(&pts, squares))
        }
    };
    let start = points;
    // A wide window first (the corner may have moved; neighbours are a square away),
    // then a tight one.
    let smallest = size.iter().copied().fold(f64::INFINITY, f64::min);
    refine(mat, &mut points, ((0.45 * smallest) as i32).clamp(3, 15))?;
    refine(
        mat,
        &mut points,
        ((0.3 * smallest) as i32).clamp(2, cfg.corner_window_px),
    )?;
    for (p, s) in points.iter().zip(&start) {
        if (p - s).norm() > cfg.max_jump_px {
            return Ok(Err(LossReason::Jump));
        }
    }
    size = square_sizes(&points, squares);
    for (p, s) in points.iter().zip(&size) {
        // Near (the refinement's scale) and far (most of the squares around it).
        for radius in [(0.2 * s).max(2.5), (0.4 * s).max(3.0)] {
            if let Err(reason) = is_x_corner(image, *p, radius, cfg.min_contrast_dn) {
                return Ok(Err(reason));
            }
        }
    }
    Ok(Ok([0, 1, 2, 3].map(|i| Candidate {
        px: points[i],
        size_px: size[i],
        ..Candidate::default()
    })))
}

/// Each corner's square side in px: its shorter adjacent edge over the squares it spans.
fn square_sizes(points: &[Vector2<f64>; 4], squares: [f64; 2]) -> [f64; 4] {
    // Edges 0–1 and 2–3 are vertical (y squares), 1–2 and 3–0 horizontal (x squares).
    let vertical = |a: usize, b: usize| (points[a] - points[b]).norm() / squares[1];
    let horizontal = |a: usize, b: usize| (points[a] - points[b]).norm() / squares[0];
    [
        vertical(0, 1).min(horizontal(3, 0)),
        vertical(0, 1).min(horizontal(1, 2)),
        vertical(2, 3).min(horizontal(1, 2)),
        vertical(2, 3).min(horizontal(3, 0)),
    ]
}

/// The ArUco detector of the board's dictionary.
pub(super) struct Aruco {
    dictionary: Ptr<aruco::Dictionary>,
    params: Ptr<aruco::DetectorParameters>,
}

impl std::fmt::Debug for Aruco {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Aruco(4x4_50)")
    }
}

impl Aruco {
    pub(super) fn new() -> opencv::Result<Self> {
        let mut params = aruco::DetectorParameters::create()?;
        // Corners are refined here, with cornerSubPix on the whole frame.
        params.set_corner_refinement_method(aruco::CORNER_REFINE_NONE);
        Ok(Aruco {
            dictionary: aruco::get_predefined_dictionary(ARUCO_DICTIONARY)?,
            params,
        })
    }

    /// Markers 0–3 (board order), each as its centre.
    pub(super) fn find(
        &mut self,
        cfg: &VisionConfig,
        k: &CameraIntrinsics,
        mat: &BoxedRef<'_, Mat>,
        image: &GrayImage,
        prev: Option<&[Candidate; 4]>,
    ) -> Found<[Candidate; 4]> {
        let (w, h) = (mat.cols(), mat.rows());
        let rect = match prev {
            None => Rect::new(0, 0, w, h),
            Some(prev) => {
                // Around the predicted markers, grown with the last motion.
                let (mut x0, mut y0, mut x1, mut y1) =
                    (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
                for c in prev {
                    let reach = 0.75 * c.size_px + 10.0 + 1.5 * c.motion_px.norm();
                    let p = c.predicted();
                    x0 = x0.min(p.x - reach);
                    y0 = y0.min(p.y - reach);
                    x1 = x1.max(p.x + reach);
                    y1 = y1.max(p.y + reach);
                }
                let (x0, y0) = ((x0.floor() as i32).clamp(0, w - 1), (y0.floor() as i32).clamp(0, h - 1));
                let (x1, y1) = ((x1.ceil() as i32).clamp(x0 + 1, w), (y1.ceil() as i32).clamp(y0 + 1, h));
                Rect::new(x0, y0, x1 - x0, y1 - y0)
            }
        };
        let roi = Mat::roi(mat, rect)?;
        let mut corners: Vector<Vector<Point2f>> = Vector::new();
        let mut ids: Vector<i32> = Vector::new();
        let mut rejected: Vector<Vector<Point2f>> = Vector::new();
        aruco::detect_markers(
            &roi,
            &self.dictionary,
            &mut corners,
            &mut ids,
            &self.params,
            &mut rejected,
        )?;
        let mut out = [Candidate::default(); 4];
        for (id, slot) in out.iter_mut().enumerate() {
            let matches: Vec<usize> = (0..ids.len()).filter(|&i| ids.get(i).ok() == Some(id as i32)).collect();
            let i = match matches.as_slice() {
                [i] => *i,
                [] => return Ok(Err(LossReason::TooFew)),
                _ => return Ok(Err(LossReason::Ambiguous)),
            };
            let quad = corners.get(i)?;
            if quad.len() != 4 {
                return Ok(Err(LossReason::BadShape));
            }
            let mut pts = [Vector2::zeros(); 4];
            for (p, q) in pts.iter_mut().zip(quad.iter()) {
                *p = Vector2::new(f64::from(q.x + rect.x as f32), f64::from(q.y + rect.y as f32));
            }
            if let Err(reason) = quiet_zone(image, &pts, cfg.min_contrast_dn) {
                return Ok(Err(reason));
            }
            let side = (0..4).map(|j| (pts[j] - pts[(j + 1) % 4]).norm()).sum::<f64>() / 4.0;
            let cell = side / ARUCO_CELLS as f64;
            let win = ((0.5 * cell) as i32).clamp(2, cfg.corner_window_px);
            refine(mat, &mut pts, win)?;
            // Blur pulls an L-corner inward; the edges stay put. The corners are where
            // the four outer edges, fitted to sub-pixel edge points, meet.
            let Some(corners) = edge_corners(image, k, &pts, cell) else {
                return Ok(Err(LossReason::BadShape));
            };
            if corners
                .iter()
                .zip(&pts)
                .any(|(c, p)| (k.project(c) - p).norm() >= 0.5 * cell)
            {
                return Ok(Err(LossReason::BadShape));
            }
            let Some(centre) = diagonal_crossing(&corners) else {
                return Ok(Err(LossReason::BadShape));
            };
            *slot = Candidate {
                px: k.project(&centre),
                size_px: side,
                ..Candidate::default()
            };
        }
        Ok(Ok(out))
    }
}

/// Sub-pixel points (pixels) on the edge a→b (dark on the side of `inside`, light
/// beyond), where the grey level crosses halfway between the two.
fn edge_points(
    image: &GrayImage,
    a: Vector2<f64>,
    b: Vector2<f64>,
    inside: Vector2<f64>,
    cell: f64,
) -> Option<Vec<Vector2<f64>>> {
    let dir = (b - a).normalize();
    let mut normal = Vector2::new(-dir.y, dir.x);
    if normal.dot(&(inside - a)) > 0.0 {
        normal = -normal; // pointing outward, to the light side
    }
    // From the middle of the black border cell inward to a cell out into the white
    // margin: both ends on their plateaus even under a few px of blur.
    let (inner, outer) = (0.5 * cell, cell.max(3.0));
    const STEP: f64 = 0.25;
    let steps = ((inner + outer) / STEP).round() as usize;
    let mut points = Vec::new();
    for k in 1..12 {
        let t = 0.15 + 0.7 * f64::from(k) / 12.0;
        let base = a + (b - a) * t;
        let profile: Vec<f64> = (0..=steps)
            .map(|i| sample(image, base + normal * (-inner + STEP * i as f64)))
            .collect::<Option<_>>()?;
        let (dark, light) = (profile[0], profile[steps]);
        if light - dark < 10.0 {
            continue;
        }
        let half = 0.5 * (dark + light);
        if let Some(i) = (0..steps).find(|&i| profile[i] < half && profile[i + 1] >= half) {
            let f = (half - profile[i]) / (profile[i + 1] - profile[i]);
            points.push(base + normal * (-inner + STEP * (i as f64 + f)));
        }
    }
    (points.len() >= 6).then_some(points)
}

/// The least-squares line through points, as (point, unit direction).
fn fit_line(points: &[Vector2<f64>]) -> (Vector2<f64>, Vector2<f64>) {
    let mean = points.iter().fold(Vector2::zeros(), |s, p| s + p) / points.len() as f64;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let d = p - mean;
        sxx += d.x * d.x;
        sxy += d.x * d.y;
        syy += d.y * d.y;
    }
    // The principal direction of the scatter.
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    (mean, Vector2::new(angle.cos(), angle.sin()))
}

/// The marker's corners from its four outer edges, in undistorted normalized
/// coordinates (where the edges are straight and the diagonals cross at the image of
/// the centre): edge points found in the image, undistorted, and fitted with lines.
fn edge_corners(
    image: &GrayImage,
    k: &CameraIntrinsics,
    q: &[Vector2<f64>; 4],
    cell: f64,
) -> Option<[Vector2<f64>; 4]> {
    let centre = q.iter().fold(Vector2::zeros(), |s, p| s + p) / 4.0;
    let mut lines = [(Vector2::zeros(), Vector2::zeros()); 4];
    for (j, line) in lines.iter_mut().enumerate() {
        let points: Vec<Vector2<f64>> = edge_points(image, q[j], q[(j + 1) % 4], centre, cell)?
            .iter()
            .map(|p| k.normalize(p))
            .collect();
        *line = fit_line(&points);
    }
    let meet = |(p, d): (Vector2<f64>, Vector2<f64>), (r, e): (Vector2<f64>, Vector2<f64>)| {
        let denom = d.x * e.y - d.y * e.x;
        (denom.abs() > 1e-6).then(|| {
            let w = r - p;
            p + d * ((w.x * e.y - w.y * e.x) / denom)
        })
    };
    // Corner j is where edge j−1 (into it) meets edge j (out of it).
    let mut out = [Vector2::zeros(); 4];
    for (j, slot) in out.iter_mut().enumerate() {
        *slot = meet(lines[(j + 3) % 4], lines[j])?;
    }
    Some(out)
}

/// A point of a marker's quadrilateral at marker coordinates (u, v), (0, 0) at corner 0,
/// (1, 0) at corner 1, (1, 1) at corner 2 (bilinear: enough for a check).
fn at_marker(q: &[Vector2<f64>; 4], u: f64, v: f64) -> Vector2<f64> {
    let top = q[0] + (q[1] - q[0]) * u;
    let bottom = q[3] + (q[2] - q[3]) * u;
    top + (bottom - top) * v
}

/// The white margin around a marker must be white: something dark next to it would
/// pull its corners. Samples half a cell and one cell outside each edge and corner,
/// against the black border half a cell inside.
fn quiet_zone(image: &GrayImage, q: &[Vector2<f64>; 4], min_contrast: f64) -> Result<(), LossReason> {
    let cell = 1.0 / ARUCO_CELLS as f64;
    let mut inside = Vec::new();
    let mut outside = Vec::new();
    for k in 0..=8 {
        let t = k as f64 / 8.0;
        for (u, v) in [(t, 0.0), (t, 1.0), (0.0, t), (1.0, t)] {
            let (du, dv) = (
                if u == 0.0 {
                    -1.0
                } else if u == 1.0 {
                    1.0
                } else {
                    0.0
                },
                if v == 0.0 {
                    -1.0
                } else if v == 1.0 {
                    1.0
                } else {
                    0.0
                },
            );
            let edge = |d: f64| at_marker(q, u + du * d, v + dv * d);
            inside.push(sample(image, edge(-0.5 * cell)).ok_or(LossReason::AtBorder)?);
            for d in [0.5 * cell, cell] {
                outside.push(sample(image, edge(d)).ok_or(LossReason::AtBorder)?);
            }
        }
    }
    let black = inside.iter().sum::<f64>() / inside.len() as f64;
    let mut sorted = outside.clone();
    sorted.sort_by(f64::total_cmp);
    let white = sorted[sorted.len() / 2];
    if white - black < min_contrast {
        return Err(LossReason::LowContrast);
    }
    if sorted[0] < black + 0.5 * (white - black) {
        return Err(LossReason::BadShape);
    }
    Ok(())
}

/// Where the diagonals 0–2 and 1–3 of a quadrilateral cross, if inside both.
fn diagonal_crossing(p: &[Vector2<f64>; 4]) -> Option<Vector2<f64>> {
    let (d1, d2) = (p[2] - p[0], p[3] - p[1]);
    let denom = d1.x * d2.y - d1.y * d2.x;
    if denom.abs() < 1e-9 {
        return None;
    }
    let r = p[1] - p[0];
    let t = (r.x * d2.y - r.y * d2.x) / denom;
    let u = (r.x * d1.y - r.y * d1.x) / denom;
    ((0.0..=1.0).contains(&t) && (0.0..=1.0).contains(&u)).then(|| p[0] + d1 * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonals_of_a_square_cross_at_its_centre() {
        let sq = [
            Vector2::new(0.0, 0.0),
            Vector2::new(2.0, 0.0),
            Vector2::new(2.0, 2.0),
            Vector2::new(0.0, 2.0),
        ];
        assert_eq!(diagonal_crossing(&sq), Some(Vector2::new(1.0, 1.0)));
        let bow = [sq[0], sq[2], sq[1], sq[3]];
        assert_eq!(diagonal_crossing(&bow), None);
    }

    #[test]
    fn x_corner_test_tells_a_saddle_from_an_edge() {
        let mut img = GrayImage::new(40, 40);
        for y in 0..40u32 {
            for x in 0..40u32 {
                let dark = (x < 20) ^ (y < 20);
                img.pixels_mut()[(y * 40 + x) as usize] = if dark { 20 } else { 200 };
            }
        }
        assert_eq!(is_x_corner(&img, Vector2::new(19.5, 19.5), 6.0, 25.0), Ok(()));
        assert_eq!(
            is_x_corner(&img, Vector2::new(10.0, 19.5), 6.0, 25.0),
            Err(LossReason::NotACorner)
        );
        assert_eq!(
            is_x_corner(&img, Vector2::new(10.0, 10.0), 6.0, 25.0),
            Err(LossReason::LowContrast)
        );
        assert_eq!(
            is_x_corner(&img, Vector2::new(2.0, 19.5), 6.0, 25.0),
            Err(LossReason::AtBorder)
        );
    }
}
