//! Sensors: the 1-axis force sensor, the state estimate, and the pinhole camera (which in
//! this version reports the projected centres of the four markers, with noise,
//! visibility checks, latency and occlusion).

use crate::config::{CameraConfig, EstimatorConfig, ForceSensorConfig};
use crate::rng::Rng;
use crate::vehicle::RigidBodyState;
use aerotouch_onboard::{PointObservation, VehicleState};
use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};
use std::collections::VecDeque;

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

/// What the camera does with each marker in one exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Visibility {
    Visible(Vector2<f64>),
    BehindCamera,
    OutOfFrame,
    BackFacing,
}

/// The pinhole camera with latency. Frames become available `latency_s` after capture;
/// the queue is bounded (latency × rate + 2 frames) and never grows.
#[derive(Debug, Clone)]
pub struct Camera {
    cfg: CameraConfig,
    rng: Rng,
    queue: VecDeque<PointObservation>,
    capacity: usize,
    pub frames_captured: u64,
    pub frames_without_points: u64,
}

impl Camera {
    pub fn new(cfg: CameraConfig, seed: u64) -> Self {
        let capacity = (cfg.latency_s * cfg.rate_hz).ceil() as usize + 2;
        Camera {
            cfg,
            rng: Rng::stream(seed, "camera"),
            queue: VecDeque::with_capacity(capacity),
            capacity,
            frames_captured: 0,
            frames_without_points: 0,
        }
    }

    /// Where a world point lands in the image, or why it does not.
    pub fn image_of(
        &self,
        world_from_camera: &Matrix3<f64>,
        camera_position: &Vector3<f64>,
        point: &Vector3<f64>,
        radius_m: f64,
    ) -> Visibility {
        let pc = world_from_camera.transpose() * (point - camera_position);
        if pc.z < self.cfg.min_depth_m {
            return Visibility::BehindCamera;
        }
        let px = self.cfg.intrinsics.project(&Vector2::new(pc.x / pc.z, pc.y / pc.z));
        let radius_px = self.cfg.intrinsics.fx_px * radius_m / pc.z;
        if !self.cfg.intrinsics.contains(&px, radius_px) {
            return Visibility::OutOfFrame;
        }
        Visibility::Visible(px)
    }

    /// An exposure at `time_s`: the four markers (world), the board's inward normal (a
    /// marker is only seen from the front), and whether something blocks the view.
    #[allow(clippy::too_many_arguments)]
    pub fn capture(
        &mut self,
        time_s: f64,
        world_from_camera: &Matrix3<f64>,
        camera_position: &Vector3<f64>,
        markers: &[Vector3<f64>; 4],
        board_normal: &Vector3<f64>,
        marker_radius_m: f64,
        occluded: bool,
    ) {
        let mut points = [Vector2::zeros(); 4];
        let mut all = !occluded;
        for (slot, m) in points.iter_mut().zip(markers) {
            let front = (m - camera_position).dot(board_normal) > 0.0;
            match self.image_of(world_from_camera, camera_position, m, marker_radius_m) {
                Visibility::Visible(px) if front => {
                    let noise = Vector2::new(
                        self.rng.gaussian(self.cfg.pixel_noise_px),
                        self.rng.gaussian(self.cfg.pixel_noise_px),
                    );
                    *slot = px + noise;
                }
                _ => all = false,
            }
        }
        self.frames_captured += 1;
        if !all {
            self.frames_without_points += 1;
        }
        if self.queue.len() == self.capacity {
            self.queue.pop_front();
        }
        self.queue.push_back(PointObservation {
            capture_time_s: time_s,
            points_px: all.then_some(points),
        });
    }

    /// The newest frame whose latency has elapsed by `time_s` (older ready frames are
    /// dropped, as a driver that always hands out the latest frame does).
    pub fn take_ready(&mut self, time_s: f64) -> Option<PointObservation> {
        let mut latest = None;
        while let Some(f) = self.queue.front() {
            if f.capture_time_s + self.cfg.latency_s <= time_s + 1e-9 {
                latest = self.queue.pop_front();
            } else {
                break;
            }
        }
        latest
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::CameraConfig;
    use aerotouch_onboard::camera::CameraIntrinsics;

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

    fn camera() -> Camera {
        Camera::new(
            CameraConfig {
                intrinsics: CameraIntrinsics {
                    k1: 0.0,
                    ..CameraIntrinsics::default()
                },
                pixel_noise_px: 0.0,
                ..CameraConfig::default()
            },
            1,
        )
    }

    #[test]
    fn projection_visibility_and_latency() {
        let mut cam = camera();
        // Camera at the origin looking along world +x (camera z), image x = −world y.
        let r = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let o = Vector3::zeros();
        let on_axis = cam.image_of(&r, &o, &Vector3::new(1.0, 0.0, 0.0), 0.01);
        assert_eq!(on_axis, Visibility::Visible(Vector2::new(376.0, 240.0)));
        // 0.1 m left at 1 m: 46 px left of centre.
        match cam.image_of(&r, &o, &Vector3::new(1.0, 0.1, 0.0), 0.01) {
            Visibility::Visible(px) => assert!((px.x - (376.0 - 46.0)).abs() < 1e-9),
            other => panic!("{other:?}"),
        }
        assert_eq!(
            cam.image_of(&r, &o, &Vector3::new(-1.0, 0.0, 0.0), 0.01),
            Visibility::BehindCamera
        );
        assert_eq!(
            cam.image_of(&r, &o, &Vector3::new(1.0, 1.0, 0.0), 0.01),
            Visibility::OutOfFrame
        );
        // A marker whose disc crosses the border is not counted as visible.
        let edge_y = (376.0 - 2.0) / 460.0;
        assert_eq!(
            cam.image_of(&r, &o, &Vector3::new(1.0, edge_y, 0.0), 0.02),
            Visibility::OutOfFrame
        );

        let markers =
            [(0.05, -0.05), (0.05, 0.05), (-0.05, 0.05), (-0.05, -0.05)].map(|(y, z)| Vector3::new(1.0, y, z));
        let normal = Vector3::x();
        cam.capture(0.0, &r, &o, &markers, &normal, 0.01, false);
        assert_eq!(cam.take_ready(0.039), None);
        let f = cam.take_ready(0.040).expect("ready after the latency");
        assert!(f.points_px.is_some());
        // From behind the board: not seen. Occluded: not seen.
        cam.capture(0.05, &r, &o, &markers, &(-normal), 0.01, false);
        cam.capture(0.10, &r, &o, &markers, &normal, 0.01, true);
        let f = cam.take_ready(1.0).expect("ready");
        assert_eq!(f.capture_time_s, 0.10, "the newest ready frame wins");
        assert_eq!(f.points_px, None);
        assert_eq!(cam.frames_without_points, 2);
    }
}
