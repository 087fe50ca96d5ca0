//! Sensors: the 1-axis force sensor, the state estimate, and the camera: rendered
//! frames ([`crate::render`]) or, in points mode, the projected feature points with
//! noise; both with visibility checks, latency, occlusion and ground truth.

use crate::config::{CameraConfig, CameraMode, EstimatorConfig, ForceSensorConfig};
use crate::render::{BoardFrame, Occluder, Pose, Renderer};
use crate::rng::Rng;
use crate::vehicle::RigidBodyState;
use aerotouch_model::board::{BoardKind, BoardSpec};
use aerotouch_model::image::GrayImage;
use aerotouch_model::VehicleState;
use nalgebra::{Rotation3, UnitQuaternion, Vector2, Vector3};
use std::collections::VecDeque;
use std::sync::mpsc;

/// A compression-only load cell along the tool: noise, bias, saturation at both ends.
#[derive(Debug, Clone)]
pub struct ForceSensor {
    cfg: ForceSensorConfig,
    rng: Rng,
    reading_n: f64,
}

impl ForceSensor {
    pub fn new(cfg: ForceSensorConfig, seed: u64) -> Self {
        ForceSensor {
            cfg,
            rng: Rng::stream(seed, "force_sensor"),
            reading_n: 0.0,
        }
    }

    /// Takes a sample of the true axial compression force.
    pub fn sample(&mut self, true_force_n: f64) -> f64 {
        let raw = true_force_n + self.cfg.bias_n + self.rng.gaussian(self.cfg.noise_n);
        self.reading_n = raw.clamp(0.0, self.cfg.saturation_n);
        self.reading_n
    }

    /// The latest sample (held between samples).
    pub fn reading_n(&self) -> f64 {
        self.reading_n
    }
}

/// The state estimate: truth plus white noise at the estimator's rate.
#[derive(Debug, Clone)]
pub struct Estimator {
    cfg: EstimatorConfig,
    rng: Rng,
    estimate: Option<VehicleState>,
}

impl Estimator {
    pub fn new(cfg: EstimatorConfig, seed: u64) -> Self {
        Estimator {
            cfg,
            rng: Rng::stream(seed, "estimator"),
            estimate: None,
        }
    }

    fn noise3(&mut self, sigma: f64) -> Vector3<f64> {
        Vector3::new(
            self.rng.gaussian(sigma),
            self.rng.gaussian(sigma),
            self.rng.gaussian(sigma),
        )
    }

    pub fn sample(&mut self, truth: &RigidBodyState) -> VehicleState {
        let c = self.cfg;
        let est = VehicleState {
            position_m: truth.position_m + self.noise3(c.position_noise_m),
            velocity_mps: truth.velocity_mps + self.noise3(c.velocity_noise_mps),
            world_from_body: truth.world_from_body
                * UnitQuaternion::from_scaled_axis(self.noise3(c.attitude_noise_rad)),
            body_rate_radps: truth.body_rate_radps + self.noise3(c.rate_noise_radps),
        };
        self.estimate = Some(est);
        est
    }

    /// The latest estimate; before the first sample, the truth's layout with no noise.
    pub fn estimate(&self) -> Option<VehicleState> {
        self.estimate
    }
}

/// What the camera does with each feature point in one exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Visibility {
    Visible(Vector2<f64>),
    BehindCamera,
    OutOfFrame,
    BackFacing,
}

/// What a frame carries.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameContent {
    /// Points mode: the four projected points with noise, or `None` when one is hidden.
    Points(Option<[Vector2<f64>; 4]>),
    /// Pixels mode: the rendered image.
    Image(GrayImage),
}

/// One camera frame and the truth about it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Mid-exposure time, s.
    pub capture_time_s: f64,
    pub content: FrameContent,
    /// Where the four feature points really were at mid-exposure (distorted pixels), when
    /// all four were in view and uncovered (with the margin of the print's size).
    pub truth_px: Option<[Vector2<f64>; 4]>,
    /// Some feature point itself was hidden at mid-exposure: behind the camera, outside
    /// the image or under the occluder. A frame like this must not yield points.
    pub hidden: bool,
    /// When the agent has the frame: exposure end + latency, s.
    pub ready_s: f64,
}

/// One exposure for the render thread: its sub-poses, the occluder, the image to draw in.
struct RenderJob {
    poses: Vec<Pose>,
    occluder: Option<Occluder>,
    image: GrayImage,
}

/// A renderer on a thread of its own: jobs in, drawn images out, in the same order.
#[derive(Debug)]
struct RenderThread {
    jobs: Option<mpsc::Sender<RenderJob>>,
    done: mpsc::Receiver<GrayImage>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl RenderThread {
    fn start(mut renderer: Renderer) -> std::io::Result<Self> {
        let (jobs, inbox) = mpsc::channel::<RenderJob>();
        let (outbox, done) = mpsc::channel();
        let handle = std::thread::Builder::new().name("render".into()).spawn(move || {
            for mut job in inbox {
                renderer.render(&job.poses, job.occluder, &mut job.image);
                if outbox.send(job.image).is_err() {
                    break;
                }
            }
        })?;
        Ok(RenderThread {
            jobs: Some(jobs),
            done,
            handle: Some(handle),
        })
    }

    /// Queues an exposure; the job back if the thread is gone (it panicked).
    fn submit(&self, job: RenderJob) -> Result<(), RenderJob> {
        match &self.jobs {
            Some(j) => j.send(job).map_err(|e| e.0),
            None => Err(job),
        }
    }

    /// The oldest submitted image, waiting for it if it is still being drawn.
    fn finish(&self) -> Option<GrayImage> {
        self.done.recv().ok()
    }
}

impl Drop for RenderThread {
    fn drop(&mut self) {
        self.jobs = None; // ends the thread's loop
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// A captured frame in the latency queue; `drawing`: its image is still on the render
/// thread.
#[derive(Debug)]
struct Queued {
    frame: CameraFrame,
    drawing: bool,
}

/// The camera with latency. Frames become available `latency_s` after capture; the
/// queue is bounded (latency × rate + 2 frames) and never grows; images are recycled.
#[derive(Debug)]
pub struct Camera {
    cfg: CameraConfig,
    rng: Rng,
    queue: VecDeque<Queued>,
    /// Pixels mode in real time: the frames are drawn here, within the camera's latency,
    /// so a frame does not hold up the physics (see [`Camera::render_on_a_thread`]).
    render_thread: Option<RenderThread>,
    capacity: usize,
    renderer: Option<Renderer>,
    spare: Vec<GrayImage>,
    points_m: [Vector3<f64>; 4],
    normal: Vector3<f64>,
    /// How far around a feature point must be in view for it to count as visible, m.
    feature_radius_m: f64,
    pub frames_captured: u64,
    pub frames_without_points: u64,
}

impl Camera {
    pub fn new(cfg: CameraConfig, board: &BoardSpec, frame: BoardFrame, seed: u64) -> opencv::Result<Self> {
        let capacity = (cfg.latency_s * cfg.rate_hz).ceil() as usize + 2;
        let renderer = match cfg.mode {
            CameraMode::Pixels => Some(Renderer::new(&cfg, board, frame, seed)?),
            CameraMode::Points => None,
        };
        let feature_radius_m = match board.kind {
            BoardKind::Markers => board.marker_radius_m,
            BoardKind::Grid => 0.5 * board.grid_square_m,
            BoardKind::Aruco => board.aruco_side_m * std::f64::consts::FRAC_1_SQRT_2,
        };
        Ok(Camera {
            cfg,
            rng: Rng::stream(seed, "camera"),
            queue: VecDeque::with_capacity(capacity),
            capacity,
            renderer,
            render_thread: None,
            spare: Vec::new(),
            points_m: board.feature_points_m().map(|p| frame.world_point(p)),
            normal: frame.normal,
            feature_radius_m,
            frames_captured: 0,
            frames_without_points: 0,
        })
    }

    /// Draws the frames on a thread of their own from now on (pixels mode; nothing to do
    /// in points mode). For the real-time simulator: drawing a frame takes ≈ 12 ms, which
    /// inline holds the physics and every sensor behind the wall clock, while the camera's
    /// latency (40 ms by default) leaves the time to draw it beside them. A frame is waited
    /// for when it falls due, so the frames and their order are the same.
    pub fn render_on_a_thread(&mut self) -> std::io::Result<()> {
        if self.render_thread.is_none() {
            if let Some(r) = &self.renderer {
                self.render_thread = Some(RenderThread::start(r.clone())?);
            }
        }
        Ok(())
    }

    /// The frame's image, once the render thread has drawn it.
    fn settle(&mut self, q: Queued) -> CameraFrame {
        let mut frame = q.frame;
        if q.drawing {
            if let Some(image) = self.render_thread.as_ref().and_then(RenderThread::finish) {
                frame.content = FrameContent::Image(image);
            }
        }
        frame
    }

    /// The feature points in the world.
    pub fn points_m(&self) -> &[Vector3<f64>; 4] {
        &self.points_m
    }

    /// Where a world point lands in the image, or why it does not.
    pub fn image_of(&self, pose: &Pose, point: &Vector3<f64>, radius_m: f64) -> Visibility {
        let pc = pose.world_from_camera.transpose() * (point - pose.position_m);
        if pc.z < self.cfg.min_depth_m {
            return Visibility::BehindCamera;
        }
        if (point - pose.position_m).dot(&self.normal) <= 0.0 {
            return Visibility::BackFacing;
        }
        let px = self.cfg.intrinsics.project(&Vector2::new(pc.x / pc.z, pc.y / pc.z));
        let radius_px = self.cfg.intrinsics.fx_px * radius_m / pc.z;
        if !self.cfg.intrinsics.contains(&px, radius_px) {
            return Visibility::OutOfFrame;
        }
        Visibility::Visible(px)
    }

    /// Whether some feature point itself (its centre) is out of sight at `pose`.
    fn any_hidden(&self, pose: &Pose, occluder: Option<&Occluder>) -> bool {
        self.points_m.iter().any(|p| match self.image_of(pose, p, 0.0) {
            Visibility::Visible(px) => occluder.is_some_and(|o| o.covers(&px, 0.0)),
            _ => true,
        })
    }

    /// The four points at `pose` if all are visible and none is covered.
    fn visible_points(&self, pose: &Pose, occluder: Option<&Occluder>) -> Option<[Vector2<f64>; 4]> {
        let mut out = [Vector2::zeros(); 4];
        for (slot, p) in out.iter_mut().zip(&self.points_m) {
            let Visibility::Visible(px) = self.image_of(pose, p, self.feature_radius_m) else {
                return None;
            };
            let pc = pose.world_from_camera.transpose() * (p - pose.position_m);
            let radius_px = self.cfg.intrinsics.fx_px * self.feature_radius_m / pc.z;
            if occluder.is_some_and(|o| o.covers(&px, radius_px)) {
                return None;
            }
            *slot = px;
        }
        Some(out)
    }

    /// An exposure ending at `time_s` with the camera at `now`; `before` is its pose
    /// `dt_s` earlier (the camera's motion, for the blur).
    pub fn capture(&mut self, time_s: f64, now: &Pose, before: &Pose, dt_s: f64, occluder: Option<Occluder>) {
        let (capture_time_s, content, truth_px, hidden, drawing) = match self.renderer.is_some() {
            false => {
                let truth = self.visible_points(now, occluder.as_ref());
                let hidden = self.any_hidden(now, occluder.as_ref());
                let noisy = truth.map(|pts| {
                    pts.map(|px| {
                        px + Vector2::new(
                            self.rng.gaussian(self.cfg.pixel_noise_px),
                            self.rng.gaussian(self.cfg.pixel_noise_px),
                        )
                    })
                });
                (time_s, FrameContent::Points(noisy), truth, hidden, false)
            }
            true => {
                let exposure = self.cfg.exposure_s;
                let at = |tau: f64| extrapolate(now, before, dt_s, tau);
                // Enough sub-poses that the print moves at most ¼ px between two.
                let travel = self
                    .points_m
                    .iter()
                    .filter_map(|p| {
                        let a = self.renderer.as_ref()?.project(&at(-exposure), p)?;
                        let b = self.renderer.as_ref()?.project(now, p)?;
                        Some((a - b).norm())
                    })
                    .fold(0.0, f64::max);
                let n = ((travel / 0.25).ceil() as usize).clamp(1, 16);
                let poses: Vec<Pose> = (0..n)
                    .map(|k| at(-exposure + exposure * (k as f64 + 0.5) / n as f64))
                    .collect();
                let mid = at(-0.5 * exposure);
                let truth = self.visible_points(&mid, occluder.as_ref());
                let hidden = self.any_hidden(&mid, occluder.as_ref());
                let (w, h) = (self.cfg.intrinsics.width_px, self.cfg.intrinsics.height_px);
                let image = self.spare.pop().unwrap_or_else(|| GrayImage::new(w, h));
                let mut drawing = false;
                let job = RenderJob { poses, occluder, image };
                let job = match &self.render_thread {
                    // The image travels with the job; the frame gets it back when due.
                    Some(t) => t.submit(job).err(),
                    None => Some(job),
                };
                let image = match job {
                    None => {
                        drawing = true;
                        GrayImage::new(0, 0)
                    }
                    Some(mut job) => {
                        if let Some(r) = self.renderer.as_mut() {
                            r.render(&job.poses, job.occluder, &mut job.image);
                        }
                        job.image
                    }
                };
                (
                    time_s - 0.5 * exposure,
                    FrameContent::Image(image),
                    truth,
                    hidden,
                    drawing,
                )
            }
        };
        self.frames_captured += 1;
        if truth_px.is_none() {
            self.frames_without_points += 1;
        }
        if self.queue.len() == self.capacity {
            if let Some(q) = self.queue.pop_front() {
                if let FrameContent::Image(img) = self.settle(q).content {
                    self.spare.push(img);
                }
            }
        }
        self.queue.push_back(Queued {
            frame: CameraFrame {
                capture_time_s,
                content,
                truth_px,
                hidden,
                // The exposure ends at `time_s` (points mode has no exposure).
                ready_s: time_s + self.cfg.latency_s,
            },
            drawing,
        });
    }

    /// The newest frame whose latency has elapsed by `time_s` (older ready frames are
    /// dropped, as a driver that always hands out the latest frame does).
    pub fn take_ready(&mut self, time_s: f64) -> Option<CameraFrame> {
        let mut latest: Option<CameraFrame> = None;
        while let Some(q) = self.queue.front() {
            if q.frame.ready_s <= time_s + 1e-9 {
                if let Some(CameraFrame {
                    content: FrameContent::Image(img),
                    ..
                }) = latest.take()
                {
                    self.spare.push(img);
                }
                latest = self.queue.pop_front().map(|q| self.settle(q));
            } else {
                break;
            }
        }
        latest
    }

    /// Gives an image back for reuse (no allocation per frame).
    pub fn recycle(&mut self, image: GrayImage) {
        if self.spare.len() < self.capacity {
            self.spare.push(image);
        }
    }
}

/// The pose `tau` seconds from `now` (τ ≤ 0), at the constant velocity and rate between
/// `before` and `now`.
pub fn extrapolate(now: &Pose, before: &Pose, dt_s: f64, tau: f64) -> Pose {
    if dt_s <= 0.0 || tau == 0.0 {
        return *now;
    }
    let v = (now.position_m - before.position_m) / dt_s;
    let rel = Rotation3::from_matrix_unchecked(before.world_from_camera.transpose() * now.world_from_camera);
    let omega = rel.scaled_axis() / dt_s;
    Pose {
        world_from_camera: now.world_from_camera * Rotation3::from_scaled_axis(omega * tau).into_inner(),
        position_m: now.position_m + v * tau,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::CameraConfig;
    use aerotouch_model::camera::CameraIntrinsics;
    use nalgebra::Matrix3;

    #[test]
    fn force_sensor_noise_bias_and_saturation() {
        let cfg = ForceSensorConfig {
            noise_n: 0.1,
            bias_n: 0.05,
            ..ForceSensorConfig::default()
        };
        let mut s = ForceSensor::new(cfg, 3);
        let n = 50_000;
        let xs: Vec<f64> = (0..n).map(|_| s.sample(2.0)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
        assert!((mean - 2.05).abs() < 0.003, "{mean}");
        assert!((sd - 0.1).abs() < 0.003, "{sd}");
        assert_eq!(s.sample(100.0), 19.6);
        assert_eq!(s.sample(-5.0), 0.0);
    }

    fn frame() -> BoardFrame {
        // A board 1 m ahead along world +x; the viewer's right is world −y.
        BoardFrame {
            origin_m: Vector3::new(1.0, 0.0, 0.0),
            right: -Vector3::y(),
            up: Vector3::z(),
            normal: Vector3::x(),
        }
    }

    fn camera(mode: CameraMode) -> Camera {
        Camera::new(
            CameraConfig {
                mode,
                intrinsics: CameraIntrinsics {
                    k1: 0.0,
                    ..CameraIntrinsics::default()
                },
                pixel_noise_px: 0.0,
                ..CameraConfig::default()
            },
            &BoardSpec {
                marker_spacing_m: [0.1, 0.1],
                marker_radius_m: 0.01,
                ..BoardSpec::default()
            },
            frame(),
            1,
        )
        .expect("camera")
    }

    /// Camera at the origin looking along world +x (camera z), image x = −world y.
    fn pose() -> Pose {
        Pose {
            world_from_camera: Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0),
            position_m: Vector3::zeros(),
        }
    }

    #[test]
    fn projection_visibility_and_latency() {
        let mut cam = camera(CameraMode::Points);
        let o = pose();
        let on_axis = cam.image_of(&o, &Vector3::new(1.0, 0.0, 0.0), 0.01);
        assert_eq!(on_axis, Visibility::Visible(Vector2::new(376.0, 240.0)));
        // 0.1 m left at 1 m: 46 px left of centre.
        match cam.image_of(&o, &Vector3::new(1.0, 0.1, 0.0), 0.01) {
            Visibility::Visible(px) => assert!((px.x - (376.0 - 46.0)).abs() < 1e-9),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            cam.image_of(&o, &Vector3::new(-1.0, 0.0, 0.0), 0.01),
            Visibility::BehindCamera
        );
        assert_eq!(
            cam.image_of(&o, &Vector3::new(1.0, 1.0, 0.0), 0.01),
            Visibility::OutOfFrame
        );
        // A marker whose disc crosses the border is not counted as visible.
        let edge_y = (376.0 - 2.0) / 460.0;
        assert_eq!(
            cam.image_of(&o, &Vector3::new(1.0, edge_y, 0.0), 0.02),
            Visibility::OutOfFrame
        );
        // From behind the board: not seen.
        let behind = Pose {
            position_m: Vector3::new(2.0, 0.0, 0.0),
            world_from_camera: -o.world_from_camera,
        };
        assert_eq!(
            cam.image_of(&behind, &Vector3::new(1.0, 0.0, 0.0), 0.01),
            Visibility::BackFacing
        );

        cam.capture(0.0, &o, &o, 0.001, None);
        assert!(cam.take_ready(0.039).is_none());
        let f = cam.take_ready(0.040).expect("ready after the latency");
        assert!(matches!(f.content, FrameContent::Points(Some(_))));
        // A full cover hides everything.
        cam.capture(0.05, &o, &o, 0.001, Some(Occluder::Full { albedo: 0.1 }));
        let f = cam.take_ready(1.0).expect("ready");
        assert_eq!(f.capture_time_s, 0.05, "the newest ready frame wins");
        assert_eq!(f.content, FrameContent::Points(None));
        assert!(f.hidden);
        assert_eq!(cam.frames_without_points, 1);
    }

    #[test]
    fn pixels_mode_renders_and_stamps_mid_exposure() {
        let mut cam = camera(CameraMode::Pixels);
        let o = pose();
        cam.capture(0.0, &o, &o, 0.001, None);
        assert!(
            cam.take_ready(0.0399).is_none(),
            "latency counts from the exposure's end"
        );
        let f = cam.take_ready(0.04).expect("frame");
        assert!((f.capture_time_s + 0.002).abs() < 1e-12);
        assert!(!f.hidden);
        let truth = f.truth_px.expect("all four in view");
        let FrameContent::Image(img) = f.content else {
            panic!("an image")
        };
        // The marker centre is dark, the board between the markers white.
        let c = truth[0];
        assert!(img.get(c.x.round() as u32, c.y.round() as u32) < 60);
        assert!(img.get(376, 240) > 150);
        cam.recycle(img);
    }

    #[test]
    fn the_render_thread_gives_the_same_frames_in_the_same_order() {
        let mut inline = camera(CameraMode::Pixels);
        let mut threaded = camera(CameraMode::Pixels);
        threaded.render_on_a_thread().expect("thread");
        let mut got = 0;
        // 30 frames at 20 Hz with a 40 ms latency, the camera moving; taken late now and
        // then, so older ready frames are dropped and the queue overflows on both.
        for k in 0..30u32 {
            let t = f64::from(k) * 0.05;
            let at = |dx: f64| Pose {
                position_m: pose().position_m + Vector3::new(dx, 0.002 * dx, 0.0),
                ..pose()
            };
            let (now, before) = (at(0.01 * f64::from(k)), at(0.01 * f64::from(k) - 0.0005));
            inline.capture(t, &now, &before, 0.001, None);
            threaded.capture(t, &now, &before, 0.001, None);
            if k % 7 == 6 {
                continue;
            }
            let (a, b) = (inline.take_ready(t + 0.02), threaded.take_ready(t + 0.02));
            assert_eq!(a.is_some(), b.is_some(), "frame {k}");
            if let (Some(a), Some(b)) = (a, b) {
                assert_eq!(a.capture_time_s, b.capture_time_s);
                let (FrameContent::Image(ia), FrameContent::Image(ib)) = (a.content, b.content) else {
                    panic!("images")
                };
                assert_eq!((ib.width_px(), ib.height_px()), (ia.width_px(), ia.height_px()));
                assert!(ia.pixels() == ib.pixels(), "frame {k}: the pixels differ");
                got += 1;
                inline.recycle(ia);
                threaded.recycle(ib);
            }
        }
        assert!(got >= 20, "{got} frames compared");
    }

    #[test]
    fn extrapolation_follows_the_motion() {
        let now = pose();
        let before = Pose {
            position_m: Vector3::new(-0.001, 0.0, 0.0),
            world_from_camera: now.world_from_camera
                * Rotation3::from_scaled_axis(Vector3::new(0.0, -0.002, 0.0)).into_inner(),
        };
        let back = extrapolate(&now, &before, 0.001, -0.001);
        assert!((back.position_m - before.position_m).norm() < 1e-12);
        assert!((back.world_from_camera - before.world_from_camera).norm() < 1e-9);
    }
}
