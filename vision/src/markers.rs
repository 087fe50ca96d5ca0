//! Round markers: blobs, sub-pixel centres, and the perspective checks (see `mod.rs`).

use super::board::BoardSpec;
use super::{apply, homography, Candidate, LossReason, VisionConfig, VisionError};
use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_model::image::GrayImage;
use aerotouch_model::quad::order_points;
use nalgebra::{Matrix2, Matrix3, Vector2};
use opencv::boxed_ref::BoxedRef;
use opencv::core::{self, Mat, Point, Rect, Vector};
use opencv::imgproc;

type Found<T> = Result<Result<T, LossReason>, VisionError>;

/// Rim width beyond the fitted outline that the grey-level centroid integrates, px (the
/// anti-aliased edge plus blur), and the width of the background ring beyond it.
const RIM_PX: f64 = 3.0;
const RING_PX: f64 = 3.0;
/// Whole-image search: more blob candidates than this is clutter, not a board.
const MAX_CANDIDATES: usize = 8;

pub(super) fn find(
    cfg: &VisionConfig,
    board: &BoardSpec,
    k: &CameraIntrinsics,
    mat: &BoxedRef<'_, Mat>,
    image: &GrayImage,
    prev: Option<&[Candidate; 4]>,
    scratch: &mut Mat,
) -> Found<[Candidate; 4]> {
    if let Some(prev) = prev {
        let mut out = *prev;
        for (slot, p) in out.iter_mut().zip(prev) {
            // A window around the predicted position, grown with the last motion; a
            // marker that leaves it is found again by the whole-image search.
            let half = 2.5 * p.size_px + 8.0 + 1.5 * p.motion_px.norm();
            match blob_around(cfg, mat, image, p.predicted(), half, scratch)? {
                Ok(c) => *slot = c,
                Err(reason) => return Ok(Err(reason)),
            }
        }
        return Ok(Ok(out));
    }
    // Whole image: coarse blobs from an adaptive threshold, each refined in its window.
    let mut binary = Mat::default();
    imgproc::adaptive_threshold(
        mat,
        &mut binary,
        255.0,
        imgproc::ADAPTIVE_THRESH_MEAN_C,
        imgproc::THRESH_BINARY_INV,
        31,
        cfg.min_contrast_dn * 0.5,
    )?;
    let mut contours: Vector<Vector<Point>> = Vector::new();
    imgproc::find_contours(
        &binary,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_NONE,
        Point::new(0, 0),
    )?;
    let mut coarse = Vec::new();
    for c in contours.iter() {
        let area = imgproc::contour_area(&c, false)?;
        if area < cfg.min_marker_area_px {
            continue;
        }
        let perimeter = imgproc::arc_length(&c, true)?;
        let circularity = 4.0 * std::f64::consts::PI * area / (perimeter * perimeter).max(1e-9);
        if circularity < 0.5 {
            continue;
        }
        let r = imgproc::bounding_rect(&c)?;
        coarse.push((
            Vector2::new(
                f64::from(r.x) + 0.5 * f64::from(r.width - 1),
                f64::from(r.y) + 0.5 * f64::from(r.height - 1),
            ),
            0.5 * f64::from(r.width.max(r.height)),
        ));
    }
    if coarse.len() > 3 * MAX_CANDIDATES {
        return Ok(Err(LossReason::Ambiguous));
    }
    let mut refined = Vec::new();
    let mut first_failure = None;
    for (centre, radius) in coarse {
        match blob_around(cfg, mat, image, centre, 2.0 * radius + 4.0, scratch)? {
            Ok(c) if !refined.iter().any(|r: &Candidate| (r.px - c.px).norm() < 2.0) => refined.push(c),
            Ok(_) => {}
            Err(reason) => {
                first_failure.get_or_insert(reason);
            }
        }
    }
    if refined.len() < 4 {
        return Ok(Err(first_failure
            .filter(|_| refined.len() == 3)
            .unwrap_or(LossReason::TooFew)));
    }
    if refined.len() > MAX_CANDIDATES {
        return Ok(Err(LossReason::Ambiguous));
    }
    // Every four of the candidates that make a board; exactly one may.
    let n = refined.len();
    let mut fits = Vec::new();
    for a in 0..n {
        for b in a + 1..n {
            for c in b + 1..n {
                for d in c + 1..n {
                    let four = [refined[a], refined[b], refined[c], refined[d]];
                    if let Some(ordered) = in_board_order(k, four) {
                        let norm = ordered.map(|c| k.normalize(&c.px));
                        if correct(cfg, board, k, ordered, norm).is_ok() {
                            fits.push(ordered);
                        }
                    }
                }
            }
        }
    }
    Ok(match fits.as_slice() {
        [one] => Ok(*one),
        [] if n == 4 => {
            in_board_order(k, [refined[0], refined[1], refined[2], refined[3]]).ok_or(LossReason::BadLayout)
        }
        [] => Err(LossReason::TooFew),
        _ => Err(LossReason::Ambiguous),
    })
}

/// Four candidates sorted into eq. 6's order by their undistorted positions.
pub(super) fn in_board_order(k: &CameraIntrinsics, four: [Candidate; 4]) -> Option<[Candidate; 4]> {
    let norm = four.map(|c| k.normalize(&c.px));
    let ordered = order_points(&norm).ok()?;
    let mut out = four;
    for (slot, p) in out.iter_mut().zip(&ordered) {
        *slot = four[norm.iter().position(|n| n == p)?];
    }
    Some(out)
}

/// The marker in a square window of half-size `half` around `centre`.
fn blob_around(
    cfg: &VisionConfig,
    mat: &BoxedRef<'_, Mat>,
    image: &GrayImage,
    centre: Vector2<f64>,
    half: f64,
    scratch: &mut Mat,
) -> Found<Candidate> {
    let (w, h) = (image.width_px() as i32, image.height_px() as i32);
    let x0 = ((centre.x - half).floor() as i32).clamp(0, w - 1);
    let y0 = ((centre.y - half).floor() as i32).clamp(0, h - 1);
    let x1 = ((centre.x + half).ceil() as i32 + 1).clamp(x0 + 1, w);
    let y1 = ((centre.y + half).ceil() as i32 + 1).clamp(y0 + 1, h);
    if x1 - x0 < 5 || y1 - y0 < 5 {
        return Ok(Err(LossReason::AtBorder));
    }
    let rect = Rect::new(x0, y0, x1 - x0, y1 - y0);
    let roi = Mat::roi(mat, rect)?;
    let (mut lo, mut hi) = (0.0, 0.0);
    core::min_max_loc(&roi, Some(&mut lo), Some(&mut hi), None, None, &core::no_array())?;
    if hi - lo < cfg.min_contrast_dn {
        return Ok(Err(LossReason::LowContrast));
    }
    imgproc::threshold(
        &roi,
        scratch,
        0.0,
        255.0,
        imgproc::THRESH_BINARY_INV | imgproc::THRESH_OTSU,
    )?;
    let mut contours: Vector<Vector<Point>> = Vector::new();
    imgproc::find_contours(
        scratch,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_NONE,
        Point::new(x0, y0),
    )?;
    // The blob nearest the window's centre; others may only be clutter at the border.
    let touches = |r: &Rect| r.x <= x0 || r.y <= y0 || r.x + r.width >= x1 || r.y + r.height >= y1;
    let mut best: Option<(f64, f64, Rect, Vector<Point>)> = None;
    let mut areas = Vec::new();
    for c in contours.iter() {
        let area = imgproc::contour_area(&c, false)?;
        if area < cfg.min_marker_area_px {
            continue;
        }
        let r = imgproc::bounding_rect(&c)?;
        let mid = Vector2::new(
            f64::from(r.x) + 0.5 * f64::from(r.width),
            f64::from(r.y) + 0.5 * f64::from(r.height),
        );
        let d = (mid - centre).norm();
        areas.push((area, touches(&r)));
        if best.as_ref().is_none_or(|b| d < b.0) {
            best = Some((d, area, r, c));
        }
    }
    let Some((_, area, r, contour)) = best else {
        return Ok(Err(LossReason::TooFew));
    };
    if touches(&r) {
        return Ok(Err(LossReason::AtBorder));
    }
    if areas.iter().filter(|(a, t)| !t && *a >= 0.3 * area).count() > 1 {
        return Ok(Err(LossReason::Ambiguous));
    }
    if contour.len() < 6 {
        return Ok(Err(LossReason::BadShape));
    }
    let ellipse = imgproc::fit_ellipse(&contour)?;
    let (ew, eh) = (
        f64::from(ellipse.size.width) * 0.5,
        f64::from(ellipse.size.height) * 0.5,
    );
    let (major, minor) = (ew.max(eh), ew.min(eh));
    if !(minor > 0.5 && minor / major >= cfg.min_axis_ratio) {
        return Ok(Err(LossReason::BadShape));
    }
    let c = Vector2::new(f64::from(ellipse.center.x), f64::from(ellipse.center.y));
    let angle = f64::from(ellipse.angle).to_radians();
    let (cos, sin) = (angle.cos(), angle.sin());
    // ρ(p, m): the normalized radius of p for the fitted ellipse grown by m px.
    let rho = |p: Vector2<f64>, m: f64| {
        let d = p - c;
        let (x, y) = (d.x * cos + d.y * sin, -d.x * sin + d.y * cos);
        ((x / (ew + m)).powi(2) + (y / (eh + m)).powi(2)).sqrt()
    };
    // ρ² for the three ellipses the pixel loop tests (core, rim, ring).
    let inv2 = |m: f64| (1.0 / ((ew + m) * (ew + m)), 1.0 / ((eh + m) * (eh + m)));
    let (core_x, core_y) = inv2(0.0);
    let (rim_x, rim_y) = inv2(RIM_PX);
    let (ring_x, ring_y) = inv2(RIM_PX + RING_PX);
    let tolerance = cfg.max_outline_residual_px + 0.05 * minor;
    for p in contour.iter() {
        let p = Vector2::new(f64::from(p.x), f64::from(p.y));
        let q = rho(p, 0.0);
        let residual = (p - c).norm() * (1.0 - 1.0 / q.max(1e-9)).abs();
        if residual > tolerance {
            return Ok(Err(LossReason::BadShape));
        }
    }
    // The region: the outline grown by the rim; the ring beyond it is the background.
    let reach = RIM_PX + RING_PX;
    let (bx0, by0) = (
        (c.x - major - reach).floor() as i64,
        (c.y - major - reach).floor() as i64,
    );
    let (bx1, by1) = ((c.x + major + reach).ceil() as i64, (c.y + major + reach).ceil() as i64);
    if bx0 < 0 || by0 < 0 || bx1 >= i64::from(w) || by1 >= i64::from(h) {
        return Ok(Err(LossReason::AtBorder));
    }
    let (mut ring_sum, mut ring_n, mut core_sum, mut core_n) = (0.0, 0u32, 0.0, 0u32);
    let mut ring_min = f64::INFINITY;
    let mut inside: Vec<(Vector2<f64>, f64)> = Vec::with_capacity(((bx1 - bx0) * (by1 - by0)) as usize);
    let width = image.width_px() as usize;
    let pixels = image.pixels();
    for y in by0..=by1 {
        let dy = y as f64 - c.y;
        let row = &pixels[y as usize * width..(y as usize + 1) * width];
        for x in bx0..=bx1 {
            let dx = x as f64 - c.x;
            let (ex, ey) = (dx * cos + dy * sin, -dx * sin + dy * cos);
            let (ex2, ey2) = (ex * ex, ey * ey);
            let value = f64::from(row[x as usize]);
            if ex2 * rim_x + ey2 * rim_y <= 1.0 {
                inside.push((Vector2::new(x as f64, y as f64), value));
                if ex2 * core_x + ey2 * core_y <= 0.25 {
                    core_sum += value;
                    core_n += 1;
                }
            } else if ex2 * ring_x + ey2 * ring_y <= 1.0 {
                ring_sum += value;
                ring_n += 1;
                ring_min = ring_min.min(value);
            }
        }
    }
    let bg = ring_sum / f64::from(ring_n.max(1));
    let fg = if core_n > 0 {
        core_sum / f64::from(core_n)
    } else {
        inside.iter().map(|(_, v)| *v).fold(f64::INFINITY, f64::min)
    };
    let contrast = bg - fg;
    if ring_n == 0 || contrast < cfg.min_contrast_dn {
        return Ok(Err(LossReason::LowContrast));
    }
    // Something dark next to the marker spoils the background: not a lone marker.
    if ring_min < fg + 0.5 * contrast {
        return Ok(Err(LossReason::BadShape));
    }
    let (mut sum, mut sx, mut sy) = (0.0, 0.0, 0.0);
    for (p, value) in &inside {
        let weight = (bg - value) / contrast;
        sum += weight;
        sx += weight * p.x;
        sy += weight * p.y;
    }
    if sum < cfg.min_marker_area_px {
        return Ok(Err(LossReason::TooFew));
    }
    Ok(Ok(Candidate {
        px: Vector2::new(sx / sum, sy / sum),
        area_px: sum,
        size_px: (sum / std::f64::consts::PI).sqrt(),
        motion_px: Vector2::zeros(),
    }))
}

/// The image conic of the board circle (centre `q`, radius `r`) under `h`: its centre
/// and area (normalized image units).
fn image_of_circle(h: &Matrix3<f64>, q: [f64; 2], r: f64) -> Option<(Vector2<f64>, f64)> {
    let circle = Matrix3::new(
        1.0,
        0.0,
        -q[0],
        0.0,
        1.0,
        -q[1],
        -q[0],
        -q[1],
        q[0] * q[0] + q[1] * q[1] - r * r,
    );
    let h_inv = h.try_inverse()?;
    let conic = h_inv.transpose() * circle * h_inv;
    let m = Matrix2::new(conic[(0, 0)], conic[(0, 1)], conic[(1, 0)], conic[(1, 1)]);
    let det = m.determinant();
    if det <= 0.0 {
        return None; // not an ellipse: the circle crosses the camera's plane
    }
    let centre = m.try_inverse()? * -Vector2::new(conic[(0, 2)], conic[(1, 2)]);
    let k = centre.dot(&(m * centre)) - conic[(2, 2)];
    Some((centre, std::f64::consts::PI * k.abs() / det.sqrt()))
}

/// The perspective checks and correction of four marker centres (board order):
/// returns the corrected normalized points.
pub(super) fn correct(
    cfg: &VisionConfig,
    board: &BoardSpec,
    k: &CameraIntrinsics,
    cands: [Candidate; 4],
    norm: [Vector2<f64>; 4],
) -> Result<([Vector2<f64>; 4], [Candidate; 4]), LossReason> {
    let q = board.feature_points_m();
    let h = homography(&q, &norm).ok_or(LossReason::BadLayout)?;
    let mut out = norm;
    for i in 0..4 {
        let (centre, predicted) = image_of_circle(&h, q[i], board.marker_radius_m).ok_or(LossReason::BadLayout)?;
        // The dark area in normalized units: px² times the local |det| of pixel → normalized.
        let p = cands[i].px;
        let du = k.normalize(&(p + Vector2::new(0.5, 0.0))) - k.normalize(&(p - Vector2::new(0.5, 0.0)));
        let dv = k.normalize(&(p + Vector2::new(0.0, 0.5))) - k.normalize(&(p - Vector2::new(0.0, 0.5)));
        let measured = cands[i].area_px * (du.x * dv.y - du.y * dv.x).abs();
        if (measured / predicted - 1.0).abs() > cfg.max_area_error {
            return Err(LossReason::AreaMismatch);
        }
        // A disc's image centroid is the conic's centre, not the projection of the
        // disc's centre: move by their difference.
        out[i] = norm[i] + (apply(&h, q[i]) - centre);
    }
    Ok((out, cands))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_conic_of_a_fronto_parallel_view_is_a_scaled_circle() {
        // Board at depth 0.5 m, camera axes = board axes with y flipped: x = X/0.5, y = −Y/0.5.
        let h = Matrix3::new(2.0, 0.0, 0.0, 0.0, -2.0, 0.0, 0.0, 0.0, 1.0);
        let (c, area) = image_of_circle(&h, [0.07, -0.07], 0.012).expect("ellipse");
        assert!((c - Vector2::new(0.14, 0.14)).norm() < 1e-12);
        assert!((area - std::f64::consts::PI * 0.024 * 0.024).abs() < 1e-12);
    }

    #[test]
    fn tilted_circle_centroid_is_offset_from_the_projected_centre() {
        // A tilt makes the conic's centre differ from H(centre): the offset the
        // correction removes. Check it against sampling the ellipse's area centroid.
        let h = Matrix3::new(2.0, 0.0, 0.0, 0.0, -2.0, 0.0, 0.8, 0.0, 1.0);
        let (c, area) = image_of_circle(&h, [0.07, 0.0], 0.02).expect("ellipse");
        let projected = apply(&h, [0.07, 0.0]);
        assert!((c - projected).norm() > 1e-4);
        let (mut n, mut sx, mut sy) = (0.0, 0.0, 0.0);
        let steps = 2000;
        for i in 0..steps {
            for j in 0..steps {
                let x = 0.07 + 0.02 * (2.0 * (f64::from(i) + 0.5) / f64::from(steps) - 1.0);
                let y = 0.02 * (2.0 * (f64::from(j) + 0.5) / f64::from(steps) - 1.0);
                if (x - 0.07).powi(2) + y * y > 0.0004 {
                    continue;
                }
                // Image-plane area element: |det J| of the homography at (x, y).
                let p = apply(&h, [x, y]);
                let e = 1e-6;
                let px = (apply(&h, [x + e, y]) - p) / e;
                let py = (apply(&h, [x, y + e]) - p) / e;
                let jac = (px.x * py.y - px.y * py.x).abs();
                n += jac;
                sx += jac * p.x;
                sy += jac * p.y;
            }
        }
        let cell = (0.04 / f64::from(steps)).powi(2);
        assert!((n * cell - area).abs() < 1e-3 * area, "{} vs {area}", n * cell);
        // The sampled centroid is the conic's centre, not the projected centre.
        let sampled = Vector2::new(sx / n, sy / n);
        assert!(
            (sampled - c).norm() < 0.05 * (c - projected).norm(),
            "{sampled} vs {c} (projected {projected})"
        );
    }
}
