//! The rendered camera: 8-bit frames of the board as the pinhole camera with lens
//! distortion sees it.
//!
//! Each pixel's ray (undistorted once per camera, [`Renderer::new`]) meets the board
//! plane through a homography per pose. The print is drawn with analytic anti-aliasing:
//! the pixel's footprint and the optics are one Gaussian spot of σ = √(1/12 + blur²) px,
//! so a disc's edge is Φ(−d/σ) of its signed distance d and a grid of cells blends its
//! neighbours separably — true perspective ellipses and sharp-cornered squares, with no
//! supersampling. Motion blur averages the print over poses spread across the exposure.
//! Then the light: an illumination gradient and vignetting over the image, white level,
//! read and shot noise from a counter-based hash (deterministic per seed and frame),
//! rounding and clipping to 8 bits. The board is a whiteboard that fills the view.
//!
//! Every pixel is a function of its own index alone (its ray, its gain, its noise hash),
//! so the rows are drawn in parallel on rayon's pool (the cores a run leaves idle) and the
//! frame is the same bit for bit on any number of threads (`render::tests`).

use crate::config::{CameraConfig, Occlusion, OcclusionKind};
use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_model::image::GrayImage;
use aerotouch_vision::board::{aruco_cells, BoardKind, BoardSpec, ARUCO_CELLS};
use aerotouch_vision::source::{Frame, FrameSource, SourceError};
use nalgebra::{Matrix3, RowVector3, Vector2, Vector3};
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

/// Rows per parallel task: ≈ 12 k pixels, tens of µs of work, so that the pool's
/// overhead stays small and both cores still get work from the smallest element box.
const ROWS_PER_TASK: usize = 16;

/// A camera pose: the camera's axes and position in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub world_from_camera: Matrix3<f64>,
    pub position_m: Vector3<f64>,
}

impl Pose {
    /// A camera `distance_m` from the board point `target` (board coordinates), its
    /// axis `tilt_deg` off the board's normal towards azimuth `azimuth_rad` (in the
    /// board plane, from its right), rolled by `roll_deg` about its axis; image x
    /// follows the board's right when untilted and unrolled.
    pub fn look_at(
        board: &BoardFrame,
        target: [f64; 2],
        distance_m: f64,
        tilt_deg: f64,
        azimuth_rad: f64,
        roll_deg: f64,
    ) -> Pose {
        let tilt = tilt_deg.to_radians();
        let z =
            board.normal * tilt.cos() + (board.right * azimuth_rad.cos() + board.up * azimuth_rad.sin()) * tilt.sin();
        let x0 = (board.right - z * z.dot(&board.right)).normalize();
        let x = nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(z), roll_deg.to_radians()) * x0;
        Pose {
            world_from_camera: Matrix3::from_columns(&[x, z.cross(&x), z]),
            position_m: board.world_point(target) - z * distance_m,
        }
    }
}

/// A board seen from −z: its plane is world z = 0, right = x, up = −y, normal = +z (so
/// camera axes at the untilted pose are world axes). For tests, benchmarks and images.
pub fn bench_board() -> BoardFrame {
    BoardFrame {
        origin_m: Vector3::zeros(),
        right: Vector3::x(),
        up: -Vector3::y(),
        normal: Vector3::z(),
    }
}

/// Frame `i` of `n` of an approach from 0.6 m to 0.3 m with a sway in position, tilt
/// and roll: what the camera sees on the way to contact.
pub fn approach_pose(i: usize, n: usize) -> Pose {
    let s = i as f64 / (n.max(2) - 1) as f64;
    let wave = |cycles: f64| (std::f64::consts::TAU * cycles * s).sin();
    Pose::look_at(
        &bench_board(),
        [0.02 * wave(1.5), 0.015 * wave(2.0)],
        0.6 - 0.3 * s,
        6.0 + 4.0 * wave(3.0),
        0.3,
        3.0 * wave(2.0),
    )
}

/// The renderer behind the agent's camera-source trait: the frames of a pose path (one
/// pose and occluder per frame), as a camera driver would deliver them.
pub struct RenderedSource {
    renderer: Renderer,
    board: BoardSpec,
    path: Box<dyn Fn(usize) -> (Pose, Option<Occluder>)>,
    next: usize,
    frames: usize,
    period_s: f64,
}

impl std::fmt::Debug for RenderedSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RenderedSource({} frames)", self.frames)
    }
}

impl RenderedSource {
    pub fn new(
        renderer: Renderer,
        board: BoardSpec,
        frames: usize,
        period_s: f64,
        path: impl Fn(usize) -> (Pose, Option<Occluder>) + 'static,
    ) -> Self {
        RenderedSource {
            renderer,
            board,
            path: Box::new(path),
            next: 0,
            frames,
            period_s,
        }
    }

    /// Where the four feature points really are in frame `index` (distorted pixels),
    /// and whether the occluder is over one of them.
    pub fn truth(&self, index: usize) -> ([Option<Vector2<f64>>; 4], bool) {
        let (pose, occluder) = (self.path)(index);
        let frame = self.renderer.frame;
        let points = self
            .board
            .feature_points_m()
            .map(|q| self.renderer.project(&pose, &frame.world_point(q)));
        let covered = occluder.is_some_and(|o| points.iter().flatten().any(|p| o.covers(p, 0.0)));
        (points, covered)
    }
}

impl FrameSource for RenderedSource {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.next >= self.frames {
            return Ok(None);
        }
        let index = self.next;
        self.next += 1;
        let (pose, occluder) = (self.path)(index);
        let k = self.renderer.intrinsics;
        let mut image = GrayImage::new(k.width_px, k.height_px);
        self.renderer.render(&[pose], occluder, &mut image);
        Ok(Some(Frame {
            capture_time_s: index as f64 * self.period_s,
            image,
            label: format!("frame_{index:04}"),
        }))
    }

    fn describe(&self) -> String {
        format!("rendered {:?} board, {} frames", self.board.kind, self.frames)
    }
}

/// The board plane in the world: a point (the board's origin) and its axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardFrame {
    pub origin_m: Vector3<f64>,
    /// The viewer's right and up on the board, and the normal into the board.
    pub right: Vector3<f64>,
    pub up: Vector3<f64>,
    pub normal: Vector3<f64>,
}

impl BoardFrame {
    pub fn world_point(&self, p: [f64; 2]) -> Vector3<f64> {
        self.origin_m + self.right * p[0] + self.up * p[1]
    }
}

/// One printed item, in board coordinates.
#[derive(Debug, Clone)]
enum Element {
    Disc {
        centre: [f64; 2],
        radius_m: f64,
    },
    /// `nx × ny` cells of side `cell_m` from `origin` (lower-left corner), row-major from
    /// the bottom row; outside the grid the board is white.
    Cells {
        origin: [f64; 2],
        cell_m: f64,
        nx: usize,
        ny: usize,
        albedo: Vec<f32>,
    },
}

impl Element {
    fn bounds(&self) -> ([f64; 2], [f64; 2]) {
        match self {
            Element::Disc { centre, radius_m } => (
                [centre[0] - radius_m, centre[1] - radius_m],
                [centre[0] + radius_m, centre[1] + radius_m],
            ),
            Element::Cells {
                origin, cell_m, nx, ny, ..
            } => (
                *origin,
                [origin[0] + *nx as f64 * cell_m, origin[1] + *ny as f64 * cell_m],
            ),
        }
    }

    /// Reflectance at board point `q` seen through a Gaussian spot of `sigma_m`.
    fn albedo(&self, q: [f64; 2], sigma_m: f64, ink: f64) -> f64 {
        match self {
            Element::Disc { centre, radius_m } => {
                let d = (q[0] - centre[0]).hypot(q[1] - centre[1]) - radius_m;
                1.0 - (1.0 - ink) * phi(-d / sigma_m)
            }
            Element::Cells {
                origin,
                cell_m,
                nx,
                ny,
                albedo,
            } => {
                // The nearest cell boundary on each axis, and the weight of the cell on
                // its far side.
                let axis = |x: f64| {
                    let f = x / cell_m;
                    let b = round_half_away(f);
                    (b as i64, phi((f - b) * cell_m / sigma_m))
                };
                let (bx, wx) = axis(q[0] - origin[0]);
                let (by, wy) = axis(q[1] - origin[1]);
                let cell = |i: i64, j: i64| -> f64 {
                    if i < 0 || j < 0 || i >= *nx as i64 || j >= *ny as i64 {
                        1.0
                    } else {
                        f64::from(albedo[j as usize * nx + i as usize])
                    }
                };
                let (x0, x1) = (cell(bx - 1, by - 1), cell(bx, by - 1));
                let (y0, y1) = (cell(bx - 1, by), cell(bx, by));
                let bottom = x0 + (x1 - x0) * wx;
                let top = y0 + (y1 - y0) * wx;
                bottom + (top - bottom) * wy
            }
        }
    }
}

/// `x.round()` (half away from zero) without libm's call, the same value: below 2⁵¹ in
/// magnitude, x + 1.5·2⁵² − 1.5·2⁵² is x rounded to the nearest integer with ties to even,
/// and a tie that went towards zero is moved one away. Larger values are integers already,
/// and they, infinities and NaN go to `round` itself. (A −0.0 comes back as +0.0, which
/// no caller can tell apart: both are cell 0 and leave `x − b` alike.)
fn round_half_away(x: f64) -> f64 {
    const SHIFT: f64 = 6_755_399_441_055_744.0; // 1.5·2⁵²
    if x.is_nan() || x.abs() >= 2_251_799_813_685_248.0 {
        return x.round(); // |x| ≥ 2⁵¹
    }
    let nearest = (x + SHIFT) - SHIFT;
    let d = x - nearest;
    if d == 0.5 && x > 0.0 {
        nearest + 1.0
    } else if d == -0.5 && x < 0.0 {
        nearest - 1.0
    } else {
        nearest
    }
}

/// Φ, the standard normal CDF (logistic-cubic approximation, |error| < 2e-4).
fn phi(x: f64) -> f64 {
    if x > 5.0 {
        1.0
    } else if x < -5.0 {
        0.0
    } else {
        1.0 / (1.0 + (-1.5976 * x - 0.070566 * x * x * x).exp())
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A unit Gaussian from one hash (Irwin–Hall of four 16-bit uniforms: mean 0, σ 1).
#[cfg(test)]
fn gaussian(h: u64) -> f32 {
    gaussian_of_sum(uniform_sum(h))
}

/// The sum of a hash's four 16-bit fields, < 2¹⁸.
fn uniform_sum(h: u64) -> u32 {
    ((h & 0xffff) + ((h >> 16) & 0xffff) + ((h >> 32) & 0xffff) + (h >> 48)) as u32
}

/// The Irwin–Hall sum scaled to mean 0 and σ 1 (exact in an f32: the sum has 18 bits).
fn gaussian_of_sum(s: u32) -> f32 {
    (s as f32 / 65536.0 - 2.0) * 3f32.sqrt()
}

/// `x.round().clamp(0.0, 255.0) as u8` bit for bit (round half away from zero, NaN → 0),
/// in operations the compiler vectorizes: no libm `roundf` call (a sixth of a lockstep run
/// on pixels once) and no float-to-integer conversion. Clipped to [0, 255] first (NaN → 0,
/// as both `max` and the cast make it), c + 2²³ rounds to the integer nearest c, ties to
/// even, and holds it in its low mantissa bits; a tie that went down is bumped up.
// `max` then `min`, not `clamp`: clamp keeps a NaN, max makes it 0.
#[allow(clippy::manual_clamp)]
fn round_to_u8(x: f32) -> u8 {
    const TWO_23: f32 = 8_388_608.0;
    let c = x.max(0.0).min(255.0);
    let shifted = c + TWO_23;
    let nearest = shifted - TWO_23;
    let tie_down = u32::from(c - nearest == 0.5);
    (shifted.to_bits().wrapping_sub(TWO_23.to_bits()).wrapping_add(tie_down)) as u8
}

/// The sensor over a run of pixels whose first has index `first`: each pixel's signal
/// (gain × radiance) with read and shot noise from its own hash, rounded and clipped to 8
/// bits. Two passes over each block, so that the compiler vectorizes both: the hashes
/// (64-bit integer arithmetic), then the floating point.
fn expose_pixels(frame_key: u64, first: usize, out: &mut [u8], radiance: &[f32], gain: &[f32], read2: f32, shot: f32) {
    const BLOCK: usize = 256;
    let mut sums = [0u32; BLOCK];
    let blocks = out
        .chunks_mut(BLOCK)
        .zip(radiance.chunks(BLOCK))
        .zip(gain.chunks(BLOCK));
    for (b, ((out, radiance), gain)) in blocks.enumerate() {
        let start = (first + b * BLOCK) as u64;
        // A bounded range: no overflow check inside the loop to keep it from vectorizing.
        for (s, i) in sums.iter_mut().zip(start..start + out.len() as u64) {
            *s = uniform_sum(splitmix(frame_key ^ i));
        }
        for (((o, &r), &g), &s) in out.iter_mut().zip(radiance).zip(gain).zip(&sums) {
            let signal = g * r;
            let sigma = (read2 + shot * signal).sqrt();
            *o = round_to_u8(signal + sigma * gaussian_of_sum(s));
        }
    }
}

/// What is in front of the board during an exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Occluder {
    /// The whole view is covered (a hand over the lens): reflectance everywhere.
    Full { albedo: f64 },
    /// A vertical bar crossing the image: left and right edges in pixels.
    Bar { left_px: f64, right_px: f64, albedo: f64 },
}

impl Occluder {
    /// The occluder of `o` at `fraction` ∈ [0, 1] of its interval: a bar sweeps from
    /// beyond the left edge to beyond the right edge.
    pub fn of(o: &Occlusion, fraction: f64, width_px: u32) -> Self {
        match o.kind {
            OcclusionKind::Full => Occluder::Full { albedo: o.albedo },
            OcclusionKind::Bar => {
                let travel = f64::from(width_px) + o.width_px;
                let left = -o.width_px + travel * fraction.clamp(0.0, 1.0);
                Occluder::Bar {
                    left_px: left,
                    right_px: left + o.width_px,
                    albedo: o.albedo,
                }
            }
        }
    }

    /// Whether a disc of `radius_px` at `px` is (partly) covered.
    pub fn covers(&self, px: &Vector2<f64>, radius_px: f64) -> bool {
        match *self {
            Occluder::Full { .. } => true,
            Occluder::Bar { left_px, right_px, .. } => px.x + radius_px >= left_px && px.x - radius_px <= right_px,
        }
    }
}

/// Undistorted normalized coordinates of every pixel centre, row after row.
type Rays = Arc<[[f64; 2]]>;

/// Every pixel centre's undistorted normalized coordinates for camera `k`: an iterative
/// undistortion per pixel (the rows in parallel), worked out once per camera and process,
/// so that the runs of a set (ten trials, one camera) share it.
fn rays_of(k: &CameraIntrinsics) -> Rays {
    static MADE: Mutex<Vec<(CameraIntrinsics, Rays)>> = Mutex::new(Vec::new());
    let made = || MADE.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some((_, rays)) = made().iter().find(|(c, _)| c == k) {
        return Arc::clone(rays);
    }
    // Worked out without the lock held: the work goes to the pool, whose threads must
    // never wait for this lock (two runs that race here both work it out, alike).
    let w = k.width_px as usize;
    let rays: Rays = (0..w * k.height_px as usize)
        .into_par_iter()
        .with_min_len(w * ROWS_PER_TASK)
        .map(|i| {
            let n = k.normalize(&Vector2::new((i % w) as f64, (i / w) as f64));
            [n.x, n.y]
        })
        .collect::<Vec<_>>()
        .into();
    let mut made = made();
    if !made.iter().any(|(c, _)| c == k) {
        // A handful of cameras at most per process; the oldest goes beyond eight.
        if made.len() == 8 {
            made.remove(0);
        }
        made.push((*k, Arc::clone(&rays)));
    }
    rays
}

#[derive(Debug, Clone)]
pub struct Renderer {
    intrinsics: CameraIntrinsics,
    cfg: CameraConfig,
    board: BoardSpec,
    frame: BoardFrame,
    elements: Vec<Element>,
    /// Undistorted normalized coordinates of every pixel centre (shared by every renderer
    /// of the same camera in the process: [`rays_of`]).
    rays: Rays,
    /// White level × illumination × vignetting per pixel, DN.
    gain: Vec<f32>,
    radiance: Vec<f32>,
    seed: u64,
    frames: u64,
}

impl Renderer {
    pub fn new(cfg: &CameraConfig, board: &BoardSpec, frame: BoardFrame, seed: u64) -> opencv::Result<Self> {
        let k = cfg.intrinsics;
        let (w, h) = (k.width_px as usize, k.height_px as usize);
        let r_max2 = (f64::from(k.width_px) * 0.5).powi(2) + (f64::from(k.height_px) * 0.5).powi(2);
        // Each pixel's gain, the rows in parallel.
        let gain = (0..w * h)
            .into_par_iter()
            .with_min_len(w * ROWS_PER_TASK)
            .map(|i| {
                let (u, v) = (i % w, i / w);
                let (du, dv) = (u as f64 - 0.5 * w as f64, v as f64 - 0.5 * h as f64);
                let light = 1.0 + cfg.lighting_gradient[0] * du / w as f64 + cfg.lighting_gradient[1] * dv / h as f64;
                let vignette = 1.0 - cfg.vignetting * (du * du + dv * dv) / r_max2;
                (cfg.white_dn * light * vignette) as f32
            })
            .collect();
        let rays = rays_of(&k);
        Ok(Renderer {
            intrinsics: k,
            cfg: *cfg,
            board: *board,
            frame,
            elements: elements(board)?,
            rays,
            gain,
            radiance: vec![1.0; w * h],
            seed,
            frames: 0,
        })
    }

    /// Read noise², DN², and the shot-noise factor, DN per DN of signal.
    fn noise_terms(cfg: &CameraConfig) -> (f32, f32) {
        ((cfg.read_noise_dn * cfg.read_noise_dn) as f32, cfg.shot_noise_dn as f32)
    }

    pub fn board_frame(&self) -> &BoardFrame {
        &self.frame
    }

    /// Where a world point lands in the image (distorted pixels), if in front.
    pub fn project(&self, pose: &Pose, point: &Vector3<f64>) -> Option<Vector2<f64>> {
        let pc = pose.world_from_camera.transpose() * (point - pose.position_m);
        (pc.z > 1e-6).then(|| self.intrinsics.project(&Vector2::new(pc.x / pc.z, pc.y / pc.z)))
    }

    /// The homography from normalized camera coordinates to board coordinates: rows x, y, w.
    fn homography(&self, pose: &Pose) -> Option<[RowVector3<f64>; 3]> {
        let f = &self.frame;
        let r = &pose.world_from_camera;
        let k = (f.origin_m - pose.position_m).dot(&f.normal);
        if k <= 0.0 {
            return None; // behind the board
        }
        let d = pose.position_m - f.origin_m;
        let n_r = f.normal.transpose() * r;
        Some([
            n_r * d.dot(&f.right) + f.right.transpose() * r * k,
            n_r * d.dot(&f.up) + f.up.transpose() * r * k,
            n_r,
        ])
    }

    /// Renders one frame into `out`, the print averaged over `poses` (the exposure).
    pub fn render(&mut self, poses: &[Pose], occluder: Option<Occluder>, out: &mut GrayImage) {
        let (w, h) = (self.intrinsics.width_px as usize, self.intrinsics.height_px as usize);
        assert_eq!((out.width_px() as usize, out.height_px() as usize), (w, h));
        self.radiance.fill(1.0);
        let sigma_px = (1.0 / 12.0 + self.cfg.blur_px * self.cfg.blur_px).sqrt();
        let ink = self.board.ink_albedo;
        let homographies: Vec<_> = poses.iter().filter_map(|p| self.homography(p)).collect();
        if homographies.len() == poses.len() && !poses.is_empty() {
            for e in &self.elements {
                let Some((u0, u1, v0, v1)) = self.element_box(e, poses, 3.0 * sigma_px + 2.0) else {
                    continue;
                };
                // Board metres per pixel at the box centre, per pose.
                let centre = ((v0 + v1) / 2) * w + (u0 + u1) / 2;
                let sigmas: Vec<f64> = homographies
                    .iter()
                    .map(|hm| sigma_px * self.scale_at(hm, centre, w))
                    .collect();
                let inv_n = 1.0 / homographies.len() as f64;
                let rays = &self.rays;
                self.radiance[v0 * w..v1 * w]
                    .par_chunks_mut(w)
                    .with_min_len(ROWS_PER_TASK)
                    .enumerate()
                    .for_each(|(dv, row)| {
                        let v = v0 + dv;
                        for u in u0..u1 {
                            let [x, y] = rays[v * w + u];
                            let m = Vector3::new(x, y, 1.0);
                            let mut sum = 0.0;
                            for (hm, &s) in homographies.iter().zip(&sigmas) {
                                let z = hm[2].dot(&m.transpose());
                                if z <= 0.0 {
                                    sum += 1.0; // the ray misses the board: nothing printed
                                    continue;
                                }
                                let q = [hm[0].dot(&m.transpose()) / z, hm[1].dot(&m.transpose()) / z];
                                sum += e.albedo(q, s, ink);
                            }
                            row[u] *= (sum * inv_n) as f32;
                        }
                    });
            }
        } else {
            // Behind the board or no pose: nothing of the print is seen.
            self.radiance.fill(0.3);
        }
        match occluder {
            None => {}
            Some(Occluder::Full { albedo }) => self.radiance.fill(albedo as f32),
            Some(Occluder::Bar {
                left_px,
                right_px,
                albedo,
            }) => {
                let coverage: Vec<f32> = (0..w)
                    .map(|u| {
                        let x = u as f64;
                        (phi((x - left_px) / sigma_px) * phi((right_px - x) / sigma_px)) as f32
                    })
                    .collect();
                for row in self.radiance.chunks_exact_mut(w) {
                    for (r, &c) in row.iter_mut().zip(&coverage) {
                        *r += (albedo as f32 - *r) * c;
                    }
                }
            }
        }
        let frame_key = splitmix(self.seed ^ splitmix(self.frames));
        self.frames += 1;
        let (read2, shot) = Self::noise_terms(&self.cfg);
        let task = w * ROWS_PER_TASK;
        out.pixels_mut()
            .par_chunks_mut(task)
            .zip(self.radiance.par_chunks(task))
            .zip(self.gain.par_chunks(task))
            .enumerate()
            .for_each(|(t, ((out, radiance), gain))| {
                expose_pixels(frame_key, t * task, out, radiance, gain, read2, shot);
            });
    }

    /// The last frame's sensor pass written out plainly, pixel after pixel on one thread,
    /// with libm's rounding: what [`Renderer::render`]'s parallel pass must equal bit for
    /// bit (`tests`), and its reference in `aerotouch-sim bench`. Redraws `out` from the
    /// radiance the last [`Renderer::render`] left.
    pub fn expose_plainly(&self, out: &mut GrayImage) {
        let frame_key = splitmix(self.seed ^ splitmix(self.frames.saturating_sub(1)));
        let (read2, shot) = Self::noise_terms(&self.cfg);
        for (i, ((o, &r), &g)) in out
            .pixels_mut()
            .iter_mut()
            .zip(&self.radiance)
            .zip(&self.gain)
            .enumerate()
        {
            let signal = g * r;
            let sigma = (read2 + shot * signal).sqrt();
            let h = splitmix(frame_key ^ i as u64);
            let s = (h & 0xffff) + ((h >> 16) & 0xffff) + ((h >> 32) & 0xffff) + (h >> 48);
            let value = signal + sigma * ((s as f32 / 65536.0 - 2.0) * 3f32.sqrt());
            *o = value.round().clamp(0.0, 255.0) as u8;
        }
    }

    /// Board metres per pixel near pixel `i` (√|det J| of pixel → board).
    fn scale_at(&self, hm: &[RowVector3<f64>; 3], i: usize, w: usize) -> f64 {
        let at = |j: usize| {
            let [x, y] = self.rays[j];
            let m = Vector3::new(x, y, 1.0);
            let z = hm[2].dot(&m.transpose());
            Vector2::new(hm[0].dot(&m.transpose()) / z, hm[1].dot(&m.transpose()) / z)
        };
        // Neighbours to the right and below (left and above at the image's last column/row).
        let n = self.rays.len();
        let right = if (i + 1) % w != 0 { i + 1 } else { i.saturating_sub(1) };
        let below = if i + w < n { i + w } else { i.saturating_sub(w) };
        let (q, qu, qv) = (at(i), at(right), at(below));
        let (a, b) = (qu - q, qv - q);
        (a.x * b.y - a.y * b.x).abs().sqrt()
    }

    /// The pixel box (u0..u1, v0..v1) an element can touch over all poses, or `None`
    /// when it is out of view.
    fn element_box(&self, e: &Element, poses: &[Pose], margin_px: f64) -> Option<(usize, usize, usize, usize)> {
        let (lo, hi) = e.bounds();
        let (w, h) = (
            f64::from(self.intrinsics.width_px),
            f64::from(self.intrinsics.height_px),
        );
        let (mut umin, mut umax, mut vmin, mut vmax) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        const STEPS: usize = 8;
        for pose in poses {
            for s in 0..=STEPS {
                let t = s as f64 / STEPS as f64;
                for p in [
                    [lo[0] + (hi[0] - lo[0]) * t, lo[1]],
                    [lo[0] + (hi[0] - lo[0]) * t, hi[1]],
                    [lo[0], lo[1] + (hi[1] - lo[1]) * t],
                    [hi[0], lo[1] + (hi[1] - lo[1]) * t],
                ] {
                    let world = self.frame.world_point(p);
                    let pc = pose.world_from_camera.transpose() * (world - pose.position_m);
                    if pc.z < 0.01 {
                        // Part of the element is behind the camera: draw it everywhere.
                        return Some((0, w as usize, 0, h as usize));
                    }
                    let n = Vector2::new(pc.x / pc.z, pc.y / pc.z);
                    // Far outside the image the distortion model folds back: clamp.
                    let px = if n.norm() < 2.0 {
                        self.intrinsics.project(&n)
                    } else {
                        Vector2::new(self.intrinsics.cx_px, self.intrinsics.cy_px) + n * 1e4
                    };
                    umin = umin.min(px.x);
                    umax = umax.max(px.x);
                    vmin = vmin.min(px.y);
                    vmax = vmax.max(px.y);
                }
            }
        }
        let u0 = (umin - margin_px).floor().max(0.0);
        let u1 = (umax + margin_px).ceil().min(w);
        let v0 = (vmin - margin_px).floor().max(0.0);
        let v1 = (vmax + margin_px).ceil().min(h);
        (u0 < u1 && v0 < v1).then_some((u0 as usize, u1 as usize, v0 as usize, v1 as usize))
    }
}

/// The print of a board.
fn elements(board: &BoardSpec) -> opencv::Result<Vec<Element>> {
    let ink = board.ink_albedo as f32;
    let points = board.feature_points_m();
    Ok(match board.kind {
        BoardKind::Markers => points
            .iter()
            .map(|&centre| Element::Disc {
                centre,
                radius_m: board.marker_radius_m,
            })
            .collect(),
        BoardKind::Grid => {
            let [nx, ny] = board.grid_squares().map(|n| n as usize);
            let s = board.grid_square_m;
            let albedo = (0..nx * ny)
                .map(|k| if (k % nx + k / nx) % 2 == 0 { ink } else { 1.0 })
                .collect();
            vec![Element::Cells {
                origin: [-0.5 * nx as f64 * s, -0.5 * ny as f64 * s],
                cell_m: s,
                nx,
                ny,
                albedo,
            }]
        }
        BoardKind::Aruco => {
            let cell = board.aruco_side_m / ARUCO_CELLS as f64;
            let mut out = Vec::with_capacity(4);
            for (id, centre) in points.iter().enumerate() {
                let bits = aruco_cells(id as i32)?;
                // Row 0 of the marker is its top; the element's rows start at the bottom.
                let albedo = (0..ARUCO_CELLS * ARUCO_CELLS)
                    .map(|k| {
                        let (col, row_from_bottom) = (k % ARUCO_CELLS, k / ARUCO_CELLS);
                        if bits[ARUCO_CELLS - 1 - row_from_bottom][col] {
                            1.0
                        } else {
                            ink
                        }
                    })
                    .collect();
                out.push(Element::Cells {
                    origin: [
                        centre[0] - 0.5 * board.aruco_side_m,
                        centre[1] - 0.5 * board.aruco_side_m,
                    ],
                    cell_m: cell,
                    nx: ARUCO_CELLS,
                    ny: ARUCO_CELLS,
                    albedo,
                });
            }
            out
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> BoardFrame {
        // Board 0.5 m ahead of a camera at the origin looking along world +z… in camera
        // axes directly: right = x, up = −y, normal = +z.
        BoardFrame {
            origin_m: Vector3::new(0.0, 0.0, 0.5),
            right: Vector3::x(),
            up: -Vector3::y(),
            normal: Vector3::z(),
        }
    }

    fn pose() -> Pose {
        Pose {
            world_from_camera: Matrix3::identity(),
            position_m: Vector3::zeros(),
        }
    }

    fn quiet() -> CameraConfig {
        CameraConfig {
            intrinsics: CameraIntrinsics {
                k1: 0.0,
                ..CameraIntrinsics::default()
            },
            read_noise_dn: 0.0,
            shot_noise_dn: 0.0,
            lighting_gradient: [0.0, 0.0],
            vignetting: 0.0,
            blur_px: 0.0,
            ..CameraConfig::default()
        }
    }

    #[test]
    fn phi_is_a_cdf() {
        assert!((phi(0.0) - 0.5).abs() < 1e-12);
        assert!((phi(1.0) - 0.841_344_7).abs() < 2e-4);
        assert!((phi(-2.0) - 0.022_750_1).abs() < 2e-4);
        let mut last = 0.0;
        for i in -60..=60 {
            let p = phi(f64::from(i) / 10.0);
            assert!(p >= last);
            last = p;
        }
    }

    #[test]
    fn gaussian_hash_has_unit_variance() {
        let n = 200_000u64;
        let xs: Vec<f64> = (0..n).map(|i| f64::from(gaussian(splitmix(i)))).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01 && (var - 1.0).abs() < 0.01, "{mean} {var}");
    }

    #[test]
    fn a_disc_renders_with_its_area_and_centre() {
        let cfg = quiet();
        let board = BoardSpec::default();
        let mut r = Renderer::new(&cfg, &board, frame(), 1).expect("renderer");
        let mut img = GrayImage::new(752, 480);
        r.render(&[pose()], None, &mut img);
        // Marker 3 (bottom-right as seen) is at board (0.07, −0.07): camera (0.07, 0.07, 0.5).
        let c = r.project(&pose(), &Vector3::new(0.07, 0.07, 0.5)).expect("in front");
        let radius_px = 460.0 * 0.012 / 0.5;
        // Integrate the darkness in a window around it: area and centroid.
        let white = cfg.white_dn;
        let (mut sum, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for v in (c.y as u32 - 20)..(c.y as u32 + 20) {
            for u in (c.x as u32 - 20)..(c.x as u32 + 20) {
                let d = (white - f64::from(img.get(u, v))) / (white * (1.0 - board.ink_albedo));
                sum += d;
                sx += d * f64::from(u);
                sy += d * f64::from(v);
            }
        }
        let area = std::f64::consts::PI * radius_px * radius_px;
        assert!((sum - area).abs() < 0.01 * area, "area {sum} vs {area}");
        assert!((sx / sum - c.x).abs() < 0.02 && (sy / sum - c.y).abs() < 0.02);
        // Far from the print the board is white.
        assert_eq!(f64::from(img.get(376, 240)), white.round());
    }

    #[test]
    fn noise_is_deterministic_per_seed_and_frame() {
        let cfg = CameraConfig::default();
        let board = BoardSpec::default();
        let render = |seed| {
            let mut r = Renderer::new(&cfg, &board, frame(), seed).expect("renderer");
            let mut a = GrayImage::new(752, 480);
            let mut b = GrayImage::new(752, 480);
            r.render(&[pose()], None, &mut a);
            r.render(&[pose()], None, &mut b);
            (a, b)
        };
        let (a1, b1) = render(5);
        let (a2, _) = render(5);
        let (a3, _) = render(6);
        assert_eq!(a1, a2);
        assert_ne!(a1, b1, "each frame has its own noise");
        assert_ne!(a1, a3);
    }

    #[test]
    fn rounding_a_cell_coordinate_is_libms_round() {
        let mut cases = vec![
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
            f64::MIN,
            0.0,
            -0.0,
        ];
        for k in -300..=300 {
            for x in [k as f64, k as f64 + 0.5, k as f64 + 0.25, k as f64 * 1e9 + 0.5] {
                let bits = x.to_bits();
                cases.extend([x, f64::from_bits(bits + 1), f64::from_bits(bits.wrapping_sub(1))]);
            }
        }
        for e in 45..56 {
            let big = f64::from(2u32).powi(e);
            cases.extend([big - 0.5, big + 0.5, -big - 0.5, big - 1.5, big + 1.0]);
        }
        let mut h = 1u64;
        cases.extend((0..2_000_000).map(|_| {
            h = splitmix(h);
            f64::from_bits(h)
        }));
        cases.extend((0..2_000_000).map(|i| -40.0 + 80.0 * (f64::from(i) / 2e6)));
        for x in cases {
            let (ours, libm) = (round_half_away(x), x.round());
            // Equal, or both NaN; a zero may differ in sign only.
            assert!(
                ours == libm || (ours.is_nan() && libm.is_nan()),
                "{x:e}: {ours} vs {libm}"
            );
            assert!(ours != 0.0 || libm == 0.0);
        }
    }

    #[test]
    fn rounding_to_8_bits_is_libms_round_then_clip() {
        let plain = |x: f32| x.round().clamp(0.0, 255.0) as u8;
        let mut cases = vec![
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            -0.0,
            0.0,
        ];
        for k in -3..=260 {
            for x in [k as f32, k as f32 + 0.5, k as f32 - 0.5, k as f32 + 0.25] {
                // x and its neighbours on either side.
                let bits = x.to_bits();
                cases.extend([x, f32::from_bits(bits + 1), f32::from_bits(bits.wrapping_sub(1))]);
            }
        }
        // And every kind of bit pattern: subnormals, huge values, NaNs.
        let mut h = 0u64;
        cases.extend((0..2_000_000).map(|_| {
            h = splitmix(h);
            f32::from_bits(h as u32)
        }));
        // Dense near the range, where the sensor's values are.
        cases.extend((0..2_000_000).map(|i| -2.0 + 262.0 * (i as f32 / 2e6)));
        for x in cases {
            assert_eq!(round_to_u8(x), plain(x), "{x:e} ({:#010x})", x.to_bits());
        }
    }

    /// Markers, grid and ArUco, each seen moving (five sub-poses), with and without a bar
    /// across.
    fn busy_boards() -> (CameraConfig, Vec<BoardSpec>, Vec<Pose>, Occluder) {
        let boards = [BoardKind::Markers, BoardKind::Grid, BoardKind::Aruco]
            .into_iter()
            .map(|kind| BoardSpec {
                kind,
                ..BoardSpec::default()
            })
            .collect();
        let poses = (0..5).map(|k| approach_pose(40 + k, 100)).collect();
        let bar = Occluder::Bar {
            left_px: 100.0,
            right_px: 160.0,
            albedo: 0.4,
        };
        (CameraConfig::default(), boards, poses, bar)
    }

    #[test]
    fn the_sensor_pass_is_the_plain_formula_bit_for_bit() {
        let (cfg, boards, poses, bar) = busy_boards();
        for board in boards {
            let mut r = Renderer::new(&cfg, &board, bench_board(), 3).expect("renderer");
            let mut fast = GrayImage::new(752, 480);
            let mut plain = GrayImage::new(752, 480);
            for occluder in [None, Some(bar)] {
                r.render(&poses, occluder, &mut fast);
                r.expose_plainly(&mut plain);
                assert!(fast == plain, "{:?}", board.kind);
            }
        }
    }

    #[test]
    fn a_frame_is_the_same_on_any_number_of_threads() {
        let (cfg, boards, poses, bar) = busy_boards();
        for board in boards {
            // The renderer made and two frames drawn on a pool of `threads`.
            let draw = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .expect("pool");
                pool.install(|| {
                    let mut r = Renderer::new(&cfg, &board, bench_board(), 3).expect("renderer");
                    let mut frames = [GrayImage::new(752, 480), GrayImage::new(752, 480)];
                    r.render(&poses, None, &mut frames[0]);
                    r.render(&poses, Some(bar), &mut frames[1]);
                    frames
                })
            };
            let one = draw(1);
            assert!(one[0] != one[1]);
            for threads in [2, 3, 8] {
                assert!(draw(threads) == one, "{:?} on {threads} threads", board.kind);
            }
        }
    }

    #[test]
    fn a_bar_covers_what_it_crosses() {
        let cfg = quiet();
        let mut r = Renderer::new(&cfg, &BoardSpec::default(), frame(), 1).expect("renderer");
        let mut img = GrayImage::new(752, 480);
        let bar = Occluder::Bar {
            left_px: 300.0,
            right_px: 400.0,
            albedo: 0.5,
        };
        r.render(&[pose()], Some(bar), &mut img);
        assert_eq!(f64::from(img.get(350, 10)), (0.5 * cfg.white_dn).round());
        assert_eq!(f64::from(img.get(500, 10)), cfg.white_dn.round());
        assert!(bar.covers(&Vector2::new(295.0, 0.0), 6.0));
        assert!(!bar.covers(&Vector2::new(290.0, 0.0), 6.0));
    }
}
