//! The simulated world: vehicle, flight controller, arm, surface, sensors, camera.
//!
//! One physics step of `1/physics_hz`: [`World::sense`] samples every sensor due at the
//! current time (from the state at that time), the caller may then run its controller
//! and [`World::command`] it, and [`World::step`] runs the flight controller when due and
//! integrates the dynamics. Everything is seeded: one seed, one trajectory.

use crate::arm::Arm;
use crate::collision::{self, Crash};
use crate::config::{WorldConfig, WorldConfigError};
use crate::contact::{contact, ContactState, Plane};
use crate::flight_controller::FlightController;
use crate::render::{BoardFrame, Occluder, Pose};
use crate::rng::Rng;
use crate::sensors::{Camera, CameraFrame, Estimator, ForceSensor};
use crate::vehicle::{Quadrotor, RigidBodyState};
use aerotouch_model::image::GrayImage;
use aerotouch_model::VehicleState;
use aerotouch_model::{AttitudeSetpoint, GRAVITY_MPS2};
use nalgebra::{Matrix3, Vector2, Vector3};

/// Ground truth at one instant, for traces and metrics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub time_s: f64,
    pub body: RigidBodyState,
    pub joint_angles_rad: Vector2<f64>,
    pub contact: ContactState,
    /// The compression along the tool axis the force sensor would read without noise.
    pub axial_force_n: f64,
    /// The camera's depth to the surface along its optical axis, m.
    pub camera_depth_m: f64,
    /// How far the hull's nearest point is from the surface (`collision`), m: negative once
    /// it has struck.
    pub hull_clearance_m: f64,
}

#[derive(Debug)]
pub struct World {
    cfg: WorldConfig,
    dt: f64,
    step_index: u64,
    fc_every: u64,
    camera_every: u64,
    force_every: u64,
    estimator_every: u64,
    vehicle: Quadrotor,
    fc: FlightController,
    arm: Arm,
    plane: Plane,
    force_sensor: ForceSensor,
    force_sampled_s: f64,
    estimator: Estimator,
    camera: Camera,
    /// The camera's pose one physics step ago (its motion blurs the exposure).
    camera_before: Pose,
    contact: ContactState,
    axial_force_n: f64,
    /// The arm's momentum relative to the body one physics step ago (linear, angular about
    /// the centre of mass; body frame): its change is the servos' reaction on the vehicle.
    arm_momentum: Option<(Vector3<f64>, Vector3<f64>)>,
    /// The first time the hull reached the surface.
    crash: Option<Crash>,
    wind: crate::wind::Wind,
}

impl World {
    pub fn new(cfg: WorldConfig, seed: u64) -> Result<Self, WorldConfigError> {
        cfg.validate()?;
        let every = |rate: f64| cfg.divisor(rate).unwrap_or(1);
        let mut jitter = Rng::stream(seed, "initial");
        let init = &cfg.initial;
        let position =
            Vector3::from(init.position_m) + Vector3::from(init.position_jitter_m).map(|j| jitter.range(-j, j));
        let yaw = (init.yaw_deg + jitter.range(-init.yaw_jitter_deg, init.yaw_jitter_deg)).to_radians();
        let body = RigidBodyState::at_rest(position, yaw);
        let plane = Plane::new(&cfg.surface);
        // The board as a viewer in front of it sees it: the camera's right is the
        // board's −left.
        let board_frame = BoardFrame {
            origin_m: plane.point,
            right: -plane.left(),
            up: plane.up(),
            normal: plane.normal(),
        };
        let camera = Camera::new(cfg.camera, &cfg.board, board_frame, seed)
            .map_err(|e| WorldConfigError::new("world.board", e, "a board the renderer can draw"))?;
        let mut world = World {
            dt: 1.0 / cfg.physics_hz,
            step_index: 0,
            fc_every: every(cfg.flight_controller.rate_hz),
            camera_every: every(cfg.camera.rate_hz),
            force_every: every(cfg.force_sensor.rate_hz),
            estimator_every: every(cfg.estimator.rate_hz),
            vehicle: Quadrotor::new(cfg.vehicle, body).ok_or_else(|| {
                WorldConfigError::new(
                    "world.vehicle",
                    "singular rotor allocation",
                    "the mixer must be invertible",
                )
            })?,
            fc: FlightController::new(cfg.flight_controller, seed),
            arm: Arm::new(cfg.arm),
            plane,
            force_sensor: ForceSensor::new(cfg.force_sensor, seed),
            force_sampled_s: f64::NAN,
            estimator: Estimator::new(cfg.estimator, seed),
            camera,
            camera_before: Pose {
                world_from_camera: Matrix3::identity(),
                position_m: Vector3::zeros(),
            },
            contact: ContactState::default(),
            axial_force_n: 0.0,
            arm_momentum: None,
            crash: None,
            wind: crate::wind::Wind::new(cfg.wind, seed),
            cfg,
        };
        world.update_contact();
        world.camera_before = world.camera_pose_seen(0.0);
        Ok(world)
    }

    pub fn config(&self) -> &WorldConfig {
        &self.cfg
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn time_s(&self) -> f64 {
        self.step_index as f64 * self.dt
    }

    pub fn step_index(&self) -> u64 {
        self.step_index
    }

    pub fn plane(&self) -> &Plane {
        &self.plane
    }

    /// How far the surface has moved along its inward normal now, and how fast (m, m/s).
    fn surface_motion(&self, t: f64) -> (f64, f64) {
        let s = &self.cfg.surface;
        let w = 2.0 * std::f64::consts::PI * s.normal_motion_hz;
        let a = s.normal_motion_amplitude_m;
        let v = s.normal_drift_mps;
        (a * (w * t).sin() + v * t, a * w * (w * t).cos() + v)
    }

    /// The surface as it is at `t`: the plane moved along its normal, and its stiffness.
    fn surface_at(&self, t: f64) -> (Plane, crate::config::SurfaceConfig) {
        let (d, _) = self.surface_motion(t);
        let mut plane = self.plane;
        plane.point += plane.normal() * d;
        let mut surface = self.cfg.surface;
        if let Some(step) = surface.stiffness_step.filter(|s| t >= s.at_s) {
            surface.stiffness_npm = step.stiffness_npm;
        }
        (plane, surface)
    }

    /// The camera's pose relative to the board as drawn at rest: a board moved by d along
    /// its normal looks, to the camera, like the camera moved by −d.
    fn camera_pose_seen(&self, t: f64) -> Pose {
        let mut pose = self.camera_pose();
        pose.position_m -= self.plane.normal() * self.surface_motion(t).0;
        pose
    }

    /// The board's four feature points in the world.
    pub fn feature_points(&self) -> &[Vector3<f64>; 4] {
        self.camera.points_m()
    }

    /// World pose of the tool frame and the camera.
    fn tool_rotation_world(&self) -> Matrix3<f64> {
        self.vehicle.state.world_from_body.to_rotation_matrix().into_inner()
            * self.cfg.arm.geometry.tool_rotation(&self.arm.angle_rad())
    }

    pub fn camera_pose(&self) -> Pose {
        let r_ib = self.vehicle.state.world_from_body.to_rotation_matrix().into_inner();
        let (r_bc, p_bc) = self.cfg.arm.geometry.camera_in_body(&self.arm.angle_rad());
        Pose {
            world_from_camera: r_ib * r_bc,
            position_m: self.vehicle.state.position_m + r_ib * p_bc,
        }
    }

    fn update_contact(&mut self) {
        let s = &self.vehicle.state;
        let r_ib = s.world_from_body.to_rotation_matrix().into_inner();
        let geometry = &self.cfg.arm.geometry;
        let theta = self.arm.angle_rad();
        let tip_b = geometry.tip_in_body(&theta);
        let tip = s.position_m + r_ib * tip_b;
        let tip_rate_b =
            s.body_rate_radps.cross(&tip_b) + geometry.point_jacobian(&theta, &geometry.p_at()) * self.arm.rate_radps();
        let t = self.time_s();
        let (plane, surface) = self.surface_at(t);
        // Relative to the moving surface.
        let tip_velocity = s.velocity_mps + r_ib * tip_rate_b - plane.normal() * self.surface_motion(t).1;
        self.contact = contact(&plane, &surface, &tip, &tip_velocity);
        let tool_axis = self.tool_rotation_world() * Vector3::x();
        self.axial_force_n = -self.contact.force_world_n.dot(&tool_axis);
        if self.crash.is_none() {
            self.crash = collision::check(&self.cfg.vehicle, s, &plane, t).map(|mut c| {
                c.impact_speed_mps -= self.surface_motion(t).1;
                c
            });
        }
    }

    /// The first time the vehicle's hull reached the surface: the flight is over (a real
    /// vehicle's propeller breaks on it), whatever the loop does next.
    pub fn crash(&self) -> Option<Crash> {
        self.crash
    }

    /// What covers the camera's view at `t` (the first active occlusion).
    fn occluder(&self, t: f64) -> Option<Occluder> {
        self.cfg
            .occlusions
            .iter()
            .find(|o| t >= o.start_s && t < o.start_s + o.duration_s)
            .map(|o| {
                Occluder::of(
                    o,
                    (t - o.start_s) / o.duration_s.max(1e-9),
                    self.cfg.camera.intrinsics.width_px,
                )
            })
    }

    /// Samples every sensor due at the current time.
    pub fn sense(&mut self) {
        let k = self.step_index;
        let t = self.time_s();
        if k % self.force_every == 0 {
            self.force_sensor.sample(self.axial_force_n);
            self.force_sampled_s = t;
        }
        if k % self.estimator_every == 0 {
            self.estimator.sample(&self.vehicle.state);
        }
        if k % self.camera_every == 0 {
            let now = self.camera_pose_seen(t);
            let occluder = self.occluder(t);
            self.camera.capture(t, &now, &self.camera_before, self.dt, occluder);
        }
    }

    /// The latest state estimate (sensed at least once by [`Self::sense`] at t = 0).
    pub fn estimate(&self) -> VehicleState {
        self.estimator.estimate().unwrap_or(VehicleState {
            position_m: self.vehicle.state.position_m,
            velocity_mps: self.vehicle.state.velocity_mps,
            world_from_body: self.vehicle.state.world_from_body,
            body_rate_radps: self.vehicle.state.body_rate_radps,
        })
    }

    pub fn force_reading_n(&self) -> f64 {
        self.force_sensor.reading_n()
    }

    /// When the force sensor last sampled, s (NaN before its first sample).
    pub fn force_sampled_s(&self) -> f64 {
        self.force_sampled_s
    }

    pub fn joint_encoders_rad(&self) -> Vector2<f64> {
        self.arm.encoder_rad()
    }

    /// Draws the camera's frames on a thread of their own (the real-time simulator; see
    /// [`crate::sensors::Camera::render_on_a_thread`]).
    pub fn render_frames_on_a_thread(&mut self) -> std::io::Result<()> {
        self.camera.render_on_a_thread()
    }

    /// The newest camera frame available now (after its latency), if a new one is.
    pub fn take_frame(&mut self) -> Option<CameraFrame> {
        let t = self.time_s();
        self.camera.take_ready(t)
    }

    /// Returns a frame's image to the camera for reuse.
    pub fn recycle(&mut self, image: GrayImage) {
        self.camera.recycle(image);
    }

    pub fn camera_counters(&self) -> (u64, u64) {
        (self.camera.frames_captured, self.camera.frames_without_points)
    }

    /// The agent's outputs: an attitude setpoint to the flight controller, joint targets
    /// to the servos.
    pub fn command(&mut self, setpoint: AttitudeSetpoint, joint_target_rad: Vector2<f64>) {
        let t = self.time_s();
        self.fc.set_setpoint(setpoint, t);
        self.arm.set_target(joint_target_rad);
    }

    /// The flight controller's setpoint alone (the real-time server gets it over MAVLink).
    pub fn command_attitude(&mut self, setpoint: AttitudeSetpoint) {
        let t = self.time_s();
        self.fc.set_setpoint(setpoint, t);
    }

    /// The servos' targets alone.
    pub fn command_joints(&mut self, joint_target_rad: Vector2<f64>) {
        self.arm.set_target(joint_target_rad);
    }

    /// Which sensors [`Self::sense`] sampled at the current step: (force, state estimate).
    pub fn sampled_now(&self) -> (bool, bool) {
        let k = self.step_index;
        (k % self.force_every == 0, k % self.estimator_every == 0)
    }

    /// Puts the vehicle back at `body` at rest (a vehicle on its stand before the flight
    /// controller is armed: the arm and the sensors go on, the airframe does not move).
    pub fn hold_vehicle(&mut self, body: &RigidBodyState) {
        self.vehicle.state = *body;
        self.update_contact();
    }

    pub fn truth(&self) -> Truth {
        let Pose {
            world_from_camera: r,
            position_m: p,
        } = self.camera_pose();
        let (plane, _) = self.surface_at(self.time_s());
        let axis = r * Vector3::z();
        let along = axis.dot(&plane.normal());
        let depth = if along > 1e-6 {
            -(p - plane.point).dot(&plane.normal()) / along
        } else {
            f64::INFINITY
        };
        Truth {
            time_s: self.time_s(),
            body: self.vehicle.state,
            joint_angles_rad: self.arm.angle_rad(),
            contact: self.contact,
            axial_force_n: self.axial_force_n,
            camera_depth_m: depth,
            hull_clearance_m: -collision::deepest(&self.cfg.vehicle, &self.vehicle.state, &plane).1,
        }
    }

    /// One physics step.
    pub fn step(&mut self) {
        let t = self.time_s();
        self.camera_before = self.camera_pose_seen(t);
        if self.step_index % self.fc_every == 0 {
            let fc_dt = self.dt * self.fc_every as f64;
            self.fc.update(&mut self.vehicle, t, fc_dt);
        }
        let s = self.vehicle.state;
        let r_ib = s.world_from_body.to_rotation_matrix().into_inner();
        let geometry = self.cfg.arm.geometry;
        let theta = self.arm.angle_rad();
        // Contact wrench at the tool tip.
        let tip_b = geometry.tip_in_body(&theta);
        let contact_b = r_ib.transpose() * self.contact.force_world_n;
        let mut torque_b = tip_b.cross(&contact_b);
        // Gravity of the arm's centre of mass (halfway along the tool), relative to the
        // balanced pose θ = 0.
        let com = |th: &Vector2<f64>| geometry.p_ba() + geometry.tool_rotation(th) * (geometry.p_at() * 0.5);
        let arm_weight_b = r_ib.transpose() * Vector3::new(0.0, 0.0, -self.cfg.arm.mass_kg * GRAVITY_MPS2);
        torque_b += (com(&theta) - com(&Vector2::zeros())).cross(&arm_weight_b);
        let mut force = self.contact.force_world_n;
        // The servos' reaction: what accelerates the arm relative to the body pushes the
        // body back (−dp/dt, −dh/dt of the arm's relative momentum).
        let momentum = arm_momentum(&self.cfg.arm, &theta, &self.arm.rate_radps());
        if let Some((p0, h0)) = self.arm_momentum.replace(momentum) {
            force -= r_ib * (momentum.0 - p0) / self.dt;
            torque_b -= (momentum.1 - h0) / self.dt;
        }
        for d in &self.cfg.disturbances {
            if t >= d.start_s && t < d.start_s + d.duration_s {
                force += Vector3::from(d.force_n);
            }
        }
        // The air's velocity through the linear drag (the body's own, −c·v, is the
        // vehicle's): c·(v_air − v) in all.
        force += self.wind.velocity_mps() * self.cfg.vehicle.drag_nspm;
        self.wind.step(self.dt);
        self.vehicle.step(self.dt, &force, &torque_b);
        self.arm.step(self.dt);
        self.step_index += 1;
        self.update_contact();
    }
}

/// The arm's momentum relative to the body, body frame: linear m·v_c and angular about
/// the body origin (the vehicle's centre of mass) m·c × v_c + I_c·ω_arm, for a uniform rod
/// of the arm's mass along the tool (centre of mass c halfway along it, I_c = m·L²/12
/// across it). Terms of the body's own rotation (ω × h) are left out: the arm's momentum
/// is small against the vehicle's and the vehicle turns slowly in contact.
pub fn arm_momentum(
    arm: &crate::config::ArmConfig,
    theta: &Vector2<f64>,
    theta_rate: &Vector2<f64>,
) -> (Vector3<f64>, Vector3<f64>) {
    let g = &arm.geometry;
    let half = g.p_at() * 0.5;
    let com = g.p_ba() + g.tool_rotation(theta) * half;
    let v_com = g.point_jacobian(theta, &half) * theta_rate;
    let omega = Vector3::x() * theta_rate.x + aerotouch_model::geometry::rot_x(theta.x) * Vector3::y() * theta_rate.y;
    let r = g.tool_rotation(theta);
    let length = g.p_at().norm();
    let across = arm.mass_kg * length * length / 12.0;
    let inertia = r * Matrix3::from_diagonal(&Vector3::new(0.0, across, across)) * r.transpose();
    let linear = v_com * arm.mass_kg;
    (linear, com.cross(&linear) + inertia * omega)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    /// The arm's momentum against finite differences of its centre of mass, and a pitch
    /// swing of the arm pitches the vehicle the other way.
    #[test]
    fn the_arm_pushes_the_vehicle_back() {
        let cfg = WorldConfig::default();
        let theta = Vector2::new(0.1, -0.2);
        let rate = Vector2::new(0.3, 0.5);
        let (p, _) = arm_momentum(&cfg.arm, &theta, &rate);
        let g = &cfg.arm.geometry;
        let com = |th: &Vector2<f64>| g.p_ba() + g.tool_rotation(th) * (g.p_at() * 0.5);
        let h = 1e-6;
        let fd = (com(&(theta + rate * h)) - com(&(theta - rate * h))) / (2.0 * h) * cfg.arm.mass_kg;
        assert!((p - fd).norm() < 1e-8, "{p} against {fd}");
        // Swing the tool up (θ2 < 0 pitches it up in FLU) under a levelling flight
        // controller: the body pitches the other way (nose down, positive pitch rate). The
        // arm's weight moving back pitches it nose up, so only the reaction can do this.
        let mut cfg = WorldConfig::default();
        cfg.initial.position_jitter_m = [0.0; 3];
        cfg.initial.yaw_jitter_deg = 0.0;
        cfg.flight_controller.setpoint_timeout_s = 1e-3;
        let mut w = World::new(cfg, 1).expect("valid");
        w.command_joints(Vector2::new(0.0, -0.5));
        let mut peak: f64 = 0.0;
        for _ in 0..40 {
            w.step();
            peak = peak.max(w.truth().body.body_rate_radps.y);
        }
        assert!(peak > 0.01, "body pitch rate from the arm's swing: {peak}");
    }

    /// Under its own flight controller with a level hover setpoint the vehicle stays put.
    #[test]
    fn level_hover_holds_station() {
        let mut cfg = WorldConfig::default();
        cfg.initial.position_jitter_m = [0.0; 3];
        cfg.initial.yaw_jitter_deg = 0.0;
        let mut w = World::new(cfg, 1).expect("valid");
        let hover = w.config().vehicle.mass_kg * GRAVITY_MPS2 / 60.0;
        for _ in 0..2000 {
            w.sense();
            w.command(
                AttitudeSetpoint {
                    world_from_body: UnitQuaternion::identity(),
                    thrust: hover,
                },
                Vector2::zeros(),
            );
            w.step();
        }
        let t = w.truth();
        // Open-loop in position: only noise-driven drift is allowed.
        assert!((t.body.position_m - Vector3::new(0.0, 0.0, 1.5)).norm() < 0.05);
        assert_eq!(t.contact.normal_force_n, 0.0);
        // The markers are in view, 0.6 m ahead.
        assert!((t.camera_depth_m - 0.6).abs() < 1e-3, "{}", t.camera_depth_m);
        let frame = {
            let mut last = None;
            for _ in 0..100 {
                w.sense();
                w.step();
                last = w.take_frame().or(last);
            }
            last.expect("frames arrive")
        };
        assert!(frame.truth_px.is_some());
        assert!(matches!(frame.content, crate::sensors::FrameContent::Image(_)));
    }

    /// A tool held still against a board that moves along its normal feels k_e·A·sin(ωt)
    /// on top of its static force; a stiffness step changes the force at its time.
    #[test]
    fn a_moving_board_and_a_stiffness_step_reach_the_tool() {
        let mut cfg = WorldConfig::default();
        cfg.initial.position_jitter_m = [0.0; 3];
        cfg.initial.yaw_jitter_deg = 0.0;
        cfg.surface.damping_nspm = 0.0;
        cfg.surface.normal_motion_amplitude_m = 0.005;
        cfg.surface.normal_motion_hz = 1.0;
        cfg.surface.stiffness_step = Some(crate::config::StiffnessStep {
            at_s: 2.0,
            stiffness_npm: 200.0,
        });
        let mut w = World::new(cfg, 1).expect("valid");
        let tip = w.config().arm.geometry.tip_in_body(&Vector2::zeros());
        // 2 cm into the board at rest.
        let x = w.plane().point.x - tip.x + 0.02;
        let body = RigidBodyState::at_rest(Vector3::new(x, 0.0, w.plane().point.z - tip.z), 0.0);
        let at = |w: &mut World, t: f64| {
            while w.time_s() < t - 1e-9 {
                w.hold_vehicle(&body);
                w.step();
            }
            w.hold_vehicle(&body);
            w.truth().contact.normal_force_n
        };
        // k_e·(0.02 − A·sin ωt): 2 N at t = 0.5 s, 1.5 N at 0.25 s, 2.5 N at 0.75 s.
        for (t, f) in [(0.25, 1.5), (0.5, 2.0), (0.75, 2.5)] {
            let got = at(&mut w, t);
            assert!((got - f).abs() < 0.02, "t = {t}: {got} N against {f} N");
        }
        let got = at(&mut w, 2.5);
        assert!((got - 4.0).abs() < 0.04, "after the step: {got} N");
        // A board sliding away at 1 cm/s: k_e·(0.02 − v·t), 1.5 N after 0.5 s, 1 N after 1 s.
        let mut cfg = w.config().clone();
        cfg.surface.normal_motion_amplitude_m = 0.0;
        cfg.surface.stiffness_step = None;
        cfg.surface.normal_drift_mps = 0.01;
        let mut w = World::new(cfg, 1).expect("valid");
        for (t, f) in [(0.5, 1.5), (1.0, 1.0)] {
            let got = at(&mut w, t);
            assert!((got - f).abs() < 0.02, "sliding, t = {t}: {got} N against {f} N");
        }
    }

    #[test]
    fn same_seed_same_world() {
        let run = |seed| {
            let mut w = World::new(WorldConfig::default(), seed).expect("valid");
            let mut readings = Vec::new();
            for _ in 0..500 {
                w.sense();
                readings.push(w.estimate().position_m.x);
                w.step();
            }
            (readings, w.truth().body.position_m)
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5).0, run(6).0);
    }

    #[test]
    fn rates_must_divide_the_physics_rate() {
        let mut cfg = WorldConfig::default();
        cfg.camera.rate_hz = 30.0;
        let err = World::new(cfg, 1).expect_err("1000/30 is not an integer");
        assert_eq!(err.key, "world.camera.rate_hz");
    }
}
