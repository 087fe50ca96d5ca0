//! The OpenCV extractor against the renderer's ground truth: many poses (tilt up to 20°,
//! 0.25–0.7 m, in-plane rotation), sensor noise, optics and motion blur, for each board;
//! occlusion and leaving the view must give feature loss, never a wrong point.

use aerotouch_model::board::{BoardKind, BoardSpec};
use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_model::image::GrayImage;
use aerotouch_sim::config::CameraConfig;
use aerotouch_sim::render::{bench_board, BoardFrame, Occluder, Pose, Renderer};
use aerotouch_vision::{Extraction, Extractor, VisionConfig};
use nalgebra::{Rotation3, Vector2, Vector3};

/// The error bound on every point the extractor reports, px, for every board (the
/// measured worst cases are in docs/testing.md).
fn bound_px(_kind: BoardKind) -> f64 {
    0.25
}

fn board_frame() -> BoardFrame {
    bench_board()
}

/// A small deterministic generator (the tests must not depend on the sim's streams).
struct Lcg(u64);

impl Lcg {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        lo + (hi - lo) * ((self.0 >> 11) as f64 / (1u64 << 53) as f64)
    }
}

fn look_at(target: Vector3<f64>, distance: f64, tilt_deg: f64, azimuth: f64, roll_deg: f64) -> Pose {
    Pose::look_at(
        &bench_board(),
        [target.x, -target.y],
        distance,
        tilt_deg,
        azimuth,
        roll_deg,
    )
}

/// The pose `tau` s later at a constant twist (world linear, camera-frame angular).
fn moved(p: &Pose, v: &Vector3<f64>, w: &Vector3<f64>, tau: f64) -> Pose {
    Pose {
        world_from_camera: p.world_from_camera * Rotation3::from_scaled_axis(w * tau).into_inner(),
        position_m: p.position_m + v * tau,
    }
}

struct Bench {
    renderer: Renderer,
    extractor: Extractor,
    board: BoardSpec,
    intrinsics: CameraIntrinsics,
    image: GrayImage,
}

impl Bench {
    fn new(kind: BoardKind, blur_px: f64) -> Self {
        let cfg = CameraConfig {
            blur_px,
            ..CameraConfig::default()
        };
        let board = BoardSpec {
            kind,
            ..BoardSpec::default()
        };
        Bench {
            renderer: Renderer::new(&cfg, &board, board_frame(), 7).expect("renderer"),
            extractor: Extractor::new(VisionConfig::default(), board, cfg.intrinsics).expect("extractor"),
            board,
            intrinsics: cfg.intrinsics,
            image: GrayImage::new(752, 480),
        }
    }

    fn truth(&self, pose: &Pose) -> [Vector2<f64>; 4] {
        let f = board_frame();
        self.board
            .feature_points_m()
            .map(|q| self.renderer.project(pose, &f.world_point(q)).expect("in front"))
    }

    /// Renders an exposure over `poses` and extracts; the truth is the middle pose's.
    fn shoot(&mut self, poses: &[Pose], occluder: Option<Occluder>) -> (Extraction, [Vector2<f64>; 4]) {
        self.renderer.render(poses, occluder, &mut self.image);
        let truth = self.truth(&poses[poses.len() / 2]);
        (self.extractor.extract(&self.image).expect("extract"), truth)
    }
}

fn worst_error(e: &Extraction, truth: &[Vector2<f64>; 4]) -> Option<f64> {
    e.points_px()
        .map(|p| p.iter().zip(truth).map(|(a, b)| (a - b).norm()).fold(0.0, f64::max))
}

/// Random poses with every point well inside the image (margin for the print's size).
fn poses(kind: BoardKind, n: usize, seed: u64) -> Vec<(Vec<Pose>, Vec<Pose>, f64)> {
    let mut rng = Lcg(seed);
    let probe = Bench::new(kind, 0.5);
    let mut out = Vec::new();
    while out.len() < n {
        let target = Vector3::new(rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.0);
        let distance = rng.uniform(0.25, 0.7);
        let pose = look_at(
            target,
            distance,
            rng.uniform(0.0, 20.0),
            rng.uniform(0.0, std::f64::consts::TAU),
            rng.uniform(-15.0, 15.0),
        );
        let margin = match kind {
            BoardKind::Markers => 0.03,
            BoardKind::Grid => 0.06,
            BoardKind::Aruco => 0.05,
        } * 460.0
            / distance;
        if !probe.truth(&pose).iter().all(|p| probe.intrinsics.contains(p, margin)) {
            continue;
        }
        // A camera moving at up to 0.2 m/s and 0.4 rad/s per axis: an exposure of 4 ms
        // in 9 sub-poses, the middle one at mid-exposure (where the truth is taken).
        let v = Vector3::new(rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2));
        let w = Vector3::new(rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4));
        let exposure = |start: f64| {
            (0..9)
                .map(|k| moved(&pose, &v, &w, start + 0.0005 * k as f64))
                .collect()
        };
        out.push((exposure(0.0), exposure(0.05), rng.uniform(0.0, 1.5)));
    }
    out
}

fn accuracy(kind: BoardKind, n: usize) {
    let mut found = 0;
    let mut worst: f64 = 0.0;
    let mut sum = 0.0;
    let mut count = 0;
    for (i, (first, second, blur)) in poses(kind, n, 11 + kind as u64).into_iter().enumerate() {
        let mut bench = Bench::new(kind, blur);
        // First frame: a whole-image search; second (50 ms later): tracking.
        for (frame, poses) in [&first, &second].into_iter().enumerate() {
            let (e, truth) = bench.shoot(poses, None);
            if let Extraction::Lost(reason) = e {
                eprintln!("{kind:?} pose {i} frame {frame} blur {blur:.2}: lost ({reason:?})");
            }
            if let Some(err) = worst_error(&e, &truth) {
                found += 1;
                worst = worst.max(err);
                sum += err;
                count += 1;
                assert!(
                    err <= bound_px(kind),
                    "{kind:?} pose {i} frame {frame} blur {blur:.2}: error {err:.3} px > {} ({e:?} vs {truth:?})",
                    bound_px(kind)
                );
            }
        }
    }
    let rate = found as f64 / (2 * n) as f64;
    eprintln!(
        "{kind:?}: found {found}/{} frames, worst error {worst:.3} px, mean {:.3} px",
        2 * n,
        sum / count as f64
    );
    assert!(rate >= 0.97, "{kind:?}: found only {:.1} % of the frames", 100.0 * rate);
}

#[test]
fn markers_are_found_to_sub_pixel_accuracy() {
    accuracy(BoardKind::Markers, 120);
}

#[test]
fn grid_corners_are_found_to_sub_pixel_accuracy() {
    accuracy(BoardKind::Grid, 60);
}

#[test]
fn aruco_centres_are_found_to_sub_pixel_accuracy() {
    accuracy(BoardKind::Aruco, 80);
}

/// Frames of a sweep, tracked: `frame(step, bench)` gives the pose, the occluder and
/// whether a feature is hidden (then the frame must be a loss); every reported point
/// must be right, and the sweep must both find and lose.
fn sweep(kind: BoardKind, what: &str, steps: u32, frame: impl Fn(u32, &Bench) -> (Pose, Option<Occluder>, bool)) {
    let mut bench = Bench::new(kind, 0.5);
    let (mut lost, mut found) = (0, 0);
    for step in 0..=steps {
        let (pose, occluder, hidden) = frame(step, &bench);
        let (e, truth) = bench.shoot(&[pose], occluder);
        match worst_error(&e, &truth) {
            Some(err) => {
                found += 1;
                assert!(
                    !hidden,
                    "{kind:?} {what}, step {step}: a hidden point was reported ({err:.3} px off)"
                );
                assert!(err <= bound_px(kind), "{kind:?} {what}, step {step}: error {err:.3} px");
            }
            None => lost += 1,
        }
    }
    eprintln!("{kind:?} {what}: {found} found, {lost} lost");
    assert!(found > 10 && lost > 10, "{kind:?} {what}: {found} found, {lost} lost");
}

/// A 60 px bar sweeps across the view while the extractor tracks: a feature the bar
/// covers by more than 1.5 px makes the frame a loss.
fn occlusion(kind: BoardKind, feature_radius_m: f64) {
    let pose = look_at(Vector3::zeros(), 0.45, 10.0, 0.5, 5.0);
    let radius_px = 460.0 * feature_radius_m / 0.45;
    sweep(kind, "occlusion sweep", 150, |step, bench| {
        let left = -150.0 + 6.0 * f64::from(step);
        let bar = Occluder::Bar {
            left_px: left,
            right_px: left + 60.0,
            albedo: 0.15,
        };
        let hidden = bench
            .truth(&pose)
            .iter()
            .any(|p| p.x + radius_px - 1.5 >= left && p.x - radius_px + 1.5 <= left + 60.0);
        (pose, Some(bar), hidden)
    });
}

#[test]
fn a_covered_marker_is_a_loss_not_a_wrong_point() {
    occlusion(BoardKind::Markers, 0.012);
}

#[test]
fn a_covered_grid_corner_is_a_loss_not_a_wrong_point() {
    // A corner is covered once the bar reaches its X.
    occlusion(BoardKind::Grid, 0.0);
}

#[test]
fn a_covered_aruco_marker_is_a_loss_not_a_wrong_point() {
    occlusion(BoardKind::Aruco, 0.025);
}

/// The camera slides sideways until the board leaves the image: once a feature crosses
/// the border by more than 1.5 px the frame is a loss.
fn out_of_view(kind: BoardKind, feature_radius_m: f64) {
    let radius_px = 460.0 * feature_radius_m / 0.4;
    sweep(kind, "leaving the view", 120, |step, bench| {
        let pose = look_at(Vector3::new(0.004 * f64::from(step), 0.0, 0.0), 0.4, 5.0, 1.0, 0.0);
        let hidden = bench
            .truth(&pose)
            .iter()
            .any(|p| !bench.intrinsics.contains(p, radius_px - 1.5));
        (pose, None, hidden)
    });
}

#[test]
fn markers_leaving_the_view_are_a_loss() {
    out_of_view(BoardKind::Markers, 0.012);
}

#[test]
fn grid_leaving_the_view_is_a_loss() {
    out_of_view(BoardKind::Grid, 0.0);
}

#[test]
fn aruco_leaving_the_view_is_a_loss() {
    out_of_view(BoardKind::Aruco, 0.025);
}

#[test]
fn a_wrong_size_image_is_an_error_not_a_loss() {
    let mut bench = Bench::new(BoardKind::Markers, 0.5);
    let err = bench
        .extractor
        .extract(&GrayImage::new(640, 480))
        .expect_err("size mismatch");
    assert!(err.to_string().contains("640×480"), "{err}");
}
