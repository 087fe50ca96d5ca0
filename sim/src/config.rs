//! The world's configuration: `[world]` in a scenario file.
//!
//! Defaults describe the paper's hardware (Sec. VI-A) as docs/control-law.md estimates it; each
//! field says where its number comes from. `sim/scenarios/default.toml` lists every key
//! with its default and a test keeps the two identical.

use aerotouch_model::board::BoardSpec;
use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_model::kinematics::ArmGeometry;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct WorldConfig {
    /// Rigid-body integration rate, Hz (the flight controller, sensors and the control loop
    /// run at divisors of it).
    pub physics_hz: f64,
    pub vehicle: VehicleConfig,
    pub flight_controller: FlightControllerConfig,
    pub arm: ArmConfig,
    pub surface: SurfaceConfig,
    pub board: BoardConfig,
    pub camera: CameraConfig,
    pub force_sensor: ForceSensorConfig,
    pub estimator: EstimatorConfig,
    pub initial: InitialConfig,
    /// External pushes on the vehicle (gusts, a bump), world frame.
    pub disturbances: Vec<Disturbance>,
    /// The air: a mean wind and Dryden turbulence (`wind`), through the vehicle's drag.
    pub wind: crate::wind::WindConfig,
    /// Intervals in which something blocks the camera's view of the markers.
    pub occlusions: Vec<Occlusion>,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            physics_hz: 1000.0,
            vehicle: VehicleConfig::default(),
            flight_controller: FlightControllerConfig::default(),
            arm: ArmConfig::default(),
            surface: SurfaceConfig::default(),
            board: BoardConfig::default(),
            camera: CameraConfig::default(),
            force_sensor: ForceSensorConfig::default(),
            estimator: EstimatorConfig::default(),
            initial: InitialConfig::default(),
            disturbances: Vec::new(),
            wind: crate::wind::WindConfig::default(),
            occlusions: Vec::new(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleConfig {
    /// DJI S500 frame, four U3-KV700 motors, Intel NUC, 4S + 6S LiPo, 2-DOF arm:
    /// docs/control-law.md estimates 2.6–2.9 kg all-up.
    pub mass_kg: f64,
    /// Principal moments of inertia, kg·m² (S500-class with batteries).
    pub inertia_kgm2: [f64; 3],
    /// Rotor distance from the centre: 480 mm wheelbase / 2.
    pub rotor_arm_m: f64,
    /// 11-inch props on U3-KV700 at 6S: ≈ 1.5 kgf each, ≈ 60 N total.
    pub max_thrust_per_rotor_n: f64,
    /// ESC/motor/prop response, first order (11-inch props are slow: 30–50 ms).
    pub motor_time_constant_s: f64,
    /// Reaction torque per newton of thrust (propeller drag), m.
    pub yaw_moment_per_thrust_m: f64,
    /// Linear aerodynamic drag, N per m/s.
    pub drag_nspm: f64,
    /// Rotational damping, N·m per rad/s.
    pub angular_damping_nmsprad: f64,
    /// The hull the board may strike (`collision`): the propellers' radius (11-inch props),
    /// m ...
    pub prop_radius_m: f64,
    /// ... the rotor discs' height above the centre of mass (motors on top of the arms, the
    /// batteries below), m ...
    pub rotor_height_m: f64,
    /// ... and the frame's box about the centre of mass (centre plates, computer,
    /// batteries), half extents along body x, y, z, m.
    pub frame_half_extents_m: [f64; 3],
}

impl Default for VehicleConfig {
    fn default() -> Self {
        VehicleConfig {
            mass_kg: 2.8,
            inertia_kgm2: [0.035, 0.035, 0.06],
            rotor_arm_m: 0.24,
            max_thrust_per_rotor_n: 15.0,
            motor_time_constant_s: 0.04,
            yaw_moment_per_thrust_m: 0.016,
            drag_nspm: 0.3,
            angular_damping_nmsprad: 0.005,
            prop_radius_m: 0.14,
            rotor_height_m: 0.05,
            frame_half_extents_m: [0.1, 0.1, 0.1],
        }
    }
}

/// PX4's multicopter attitude and rate controllers (`mc_att_control`, `mc_rate_control`)
/// with PX4's own parameters, names and units, so a vehicle's parameters can be pasted
/// into `[world.flight_controller.px4]`: attitude P → body-rate setpoint → rate PID in
/// normalized torque → PX4's normalized mixer → rotors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FlightControllerConfig {
    /// Loop rate, Hz (PX4 runs the rate loop at the gyro rate, the attitude loop at
    /// 250 Hz or more; one rate for both here).
    pub rate_hz: f64,
    pub px4: Px4Params,
    /// Gyro and attitude-estimate noise seen by the flight controller.
    pub gyro_noise_radps: f64,
    pub attitude_noise_rad: f64,
    /// Setpoint timeout: with no setpoint for this long the controller levels out and
    /// holds hover thrust (PX4 leaves offboard mode after 0.5 s).
    pub setpoint_timeout_s: f64,
}

impl Default for FlightControllerConfig {
    fn default() -> Self {
        FlightControllerConfig {
            rate_hz: 500.0,
            px4: Px4Params::default(),
            gyro_noise_radps: 0.003,
            attitude_noise_rad: 0.001,
            setpoint_timeout_s: 0.5,
        }
    }
}

/// PX4 parameters of the multicopter attitude and rate controllers, in PX4's units: the
/// attitude gains in 1/s, the rate gains in *normalized torque* (PX4's actuator control,
/// ±1) per rad/s (P), per rad (I), per rad/s² (D), the integrator limits in normalized
/// torque, the rate limits in deg/s.
///
/// Normalized torque becomes N·m through this airframe's mixer, normalized the way PX4's
/// control allocator normalizes it (`Quadrotor::normalized_torque_nm`): a unit roll or
/// pitch torque is 2·T_max·l (7.2 N·m for the default S500: 15 N rotors on a 0.24 m arm),
/// a unit yaw torque 4·T_max·k_m (0.96 N·m). So MC_PITCHRATE_P 0.18 is 0.18 × 7.2 / 0.035
/// = 37 rad/s² of angular acceleration per rad/s of rate error.
///
/// Defaults: PX4's multicopter defaults with its S500 airframe's rate gains (airframe
/// 4014 "S500 Generic": MC_ROLLRATE_P/MC_PITCHRATE_P 0.18, _I 0.15, _D 0.003), the
/// vehicle of the paper. The attitude stiffness against a moment they give is
/// MC_PITCH_P × MC_PITCHRATE_P × 7.2 N·m ≈ 8.4 N·m/rad, while the rate integrator (up to
/// MC_PR_INT_LIM × 7.2 = 2.2 N·m) removes a steady moment altogether.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "SCREAMING_SNAKE_CASE")]
pub struct Px4Params {
    pub mc_roll_p: f64,
    pub mc_pitch_p: f64,
    pub mc_yaw_p: f64,
    /// Weight of yaw against roll and pitch in the attitude error (reduced attitude first).
    pub mc_yaw_weight: f64,
    pub mc_rollrate_p: f64,
    pub mc_rollrate_i: f64,
    pub mc_rollrate_d: f64,
    pub mc_rollrate_ff: f64,
    /// Gain multiplier of P, I and D (PX4's "K" form).
    pub mc_rollrate_k: f64,
    pub mc_rr_int_lim: f64,
    pub mc_pitchrate_p: f64,
    pub mc_pitchrate_i: f64,
    pub mc_pitchrate_d: f64,
    pub mc_pitchrate_ff: f64,
    pub mc_pitchrate_k: f64,
    pub mc_pr_int_lim: f64,
    pub mc_yawrate_p: f64,
    pub mc_yawrate_i: f64,
    pub mc_yawrate_d: f64,
    pub mc_yawrate_ff: f64,
    pub mc_yawrate_k: f64,
    pub mc_yr_int_lim: f64,
    /// Body-rate setpoint limits, deg/s.
    pub mc_rollrate_max: f64,
    pub mc_pitchrate_max: f64,
    pub mc_yawrate_max: f64,
    /// Low-pass cutoff of the angular acceleration the D term differentiates, Hz.
    pub imu_dgyro_cutoff: f64,
}

impl Default for Px4Params {
    fn default() -> Self {
        Px4Params {
            mc_roll_p: 6.5,
            mc_pitch_p: 6.5,
            mc_yaw_p: 2.8,
            mc_yaw_weight: 0.4,
            mc_rollrate_p: 0.18,
            mc_rollrate_i: 0.15,
            mc_rollrate_d: 0.003,
            mc_rollrate_ff: 0.0,
            mc_rollrate_k: 1.0,
            mc_rr_int_lim: 0.3,
            mc_pitchrate_p: 0.18,
            mc_pitchrate_i: 0.15,
            mc_pitchrate_d: 0.003,
            mc_pitchrate_ff: 0.0,
            mc_pitchrate_k: 1.0,
            mc_pr_int_lim: 0.3,
            mc_yawrate_p: 0.2,
            mc_yawrate_i: 0.1,
            mc_yawrate_d: 0.0,
            mc_yawrate_ff: 0.0,
            mc_yawrate_k: 1.0,
            mc_yr_int_lim: 0.3,
            mc_rollrate_max: 220.0,
            mc_pitchrate_max: 220.0,
            mc_yawrate_max: 200.0,
            imu_dgyro_cutoff: 30.0,
        }
    }
}

impl Px4Params {
    /// Attitude P per axis (roll, pitch, yaw), 1/s.
    pub fn attitude_p(&self) -> [f64; 3] {
        [self.mc_roll_p, self.mc_pitch_p, self.mc_yaw_p]
    }

    /// Rate P, I, D per axis with the K multiplier applied, normalized torque.
    pub fn rate_pid(&self) -> [[f64; 3]; 3] {
        let k = [self.mc_rollrate_k, self.mc_pitchrate_k, self.mc_yawrate_k];
        [
            [
                k[0] * self.mc_rollrate_p,
                k[1] * self.mc_pitchrate_p,
                k[2] * self.mc_yawrate_p,
            ],
            [
                k[0] * self.mc_rollrate_i,
                k[1] * self.mc_pitchrate_i,
                k[2] * self.mc_yawrate_i,
            ],
            [
                k[0] * self.mc_rollrate_d,
                k[1] * self.mc_pitchrate_d,
                k[2] * self.mc_yawrate_d,
            ],
        ]
    }

    pub fn rate_ff(&self) -> [f64; 3] {
        [self.mc_rollrate_ff, self.mc_pitchrate_ff, self.mc_yawrate_ff]
    }

    pub fn integrator_limit(&self) -> [f64; 3] {
        [self.mc_rr_int_lim, self.mc_pr_int_lim, self.mc_yr_int_lim]
    }

    /// Body-rate limits, rad/s.
    pub fn max_rate_radps(&self) -> [f64; 3] {
        [self.mc_rollrate_max, self.mc_pitchrate_max, self.mc_yawrate_max].map(f64::to_radians)
    }

    fn validate(&self) -> Result<(), WorldConfigError> {
        use aerotouch_proto::validate::{ensure, non_negative, positive};
        let key = "world.flight_controller.px4";
        positive(&format!("{key}.MC_ROLL_P/MC_PITCH_P/MC_YAW_P"), &self.attitude_p())?;
        let [p, i, d] = self.rate_pid();
        positive(&format!("{key}.MC_*RATE_P (times MC_*RATE_K)"), &p)?;
        non_negative(&format!("{key}.MC_*RATE_I"), &i)?;
        non_negative(&format!("{key}.MC_*RATE_D"), &d)?;
        non_negative(&format!("{key}.MC_*RATE_FF"), &self.rate_ff())?;
        non_negative(&format!("{key}.MC_RR/PR/YR_INT_LIM"), &self.integrator_limit())?;
        positive(&format!("{key}.MC_*RATE_MAX"), &self.max_rate_radps())?;
        positive(&format!("{key}.IMU_DGYRO_CUTOFF"), &[self.imu_dgyro_cutoff])?;
        ensure(
            (0.0..=1.0).contains(&self.mc_yaw_weight),
            &format!("{key}.MC_YAW_WEIGHT"),
            self.mc_yaw_weight,
            "must be in [0, 1]",
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ArmConfig {
    /// The true geometry (the controller has its own, possibly different, copy).
    pub geometry: ArmGeometry,
    /// The mass that swings with the joints, kg: the tool beyond joint 2 (link tube,
    /// camera, force sensor and tip; the arm's 0.45 kg less its two servos, XH540 165 g and
    /// XM430 82 g, whose bodies sit on the joint axes and so move no centre of mass). Its
    /// centre of mass is halfway along the tool; the vehicle is balanced at θ = 0. It sets
    /// the arm's gravity torque and the servos' reaction on the vehicle (`world`).
    pub mass_kg: f64,
    /// Dynamixel position loop, first order, s.
    pub servo_time_constant_s: f64,
    /// XH540-W270 no-load speed at 12 V: 46 rpm ≈ 4.8 rad/s.
    pub servo_max_rate_radps: f64,
    /// Encoder resolution: 4096 counts per turn.
    pub encoder_counts_per_rev: f64,
    pub roll_limits_deg: [f64; 2],
    pub pitch_limits_deg: [f64; 2],
}

impl Default for ArmConfig {
    fn default() -> Self {
        ArmConfig {
            geometry: ArmGeometry::default(),
            mass_kg: 0.2,
            servo_time_constant_s: 0.03,
            servo_max_rate_radps: 4.8,
            encoder_counts_per_rev: 4096.0,
            roll_limits_deg: [-60.0, 60.0],
            pitch_limits_deg: [-90.0, 90.0],
        }
    }
}

/// The contact surface: an infinite plane through `point_m` whose inward normal (into the
/// board, away from the vehicle) is Rz(yaw)·Ry(tilt)·x. With FLU pitch, an aligned tool
/// has φ2 + θ2 = tilt (the paper's −6° board).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SurfaceConfig {
    /// A point of the plane (the centre of the marker pattern), world ENU, m.
    pub point_m: [f64; 3],
    pub tilt_deg: f64,
    pub yaw_deg: f64,
    /// Normal stiffness k_e, N/m: a whiteboard on a stand. docs/control-law.md: 50–300 N/m; the
    /// paper's gains are unstable at ~1000 N/m.
    pub stiffness_npm: f64,
    /// Normal damping, N·s/m.
    pub damping_nspm: f64,
    /// Coulomb friction coefficient of the tool tip on the board: 0.1, the default tool's
    /// PTFE cap on a whiteboard's lacquer (PTFE on hard smooth surfaces: ≈ 0.05–0.15; a
    /// bare aluminium or printed tip: ≈ 0.3). The tip's friction acts on a lever of ≈ 0.6 m
    /// about the centre of mass, which is why a contact tool wants a low-friction tip:
    /// across the board's slope it turns the pressing vehicle, so it couples the board's
    /// tilt into the force loop. With 0.3 every tilt still tracks, worse on boards tilted
    /// forward (docs/results.md, the tilt and friction sweeps).
    pub friction: f64,
    /// Speed below which friction is regularized (viscous), m/s.
    pub friction_slip_mps: f64,
    /// The surface moving along its normal (a flexing panel, a swaying structure):
    /// displacement A·sin(2π·f·t) into the board, amplitude m and frequency Hz (0: still).
    pub normal_motion_amplitude_m: f64,
    pub normal_motion_hz: f64,
    /// The surface drifting along its normal at a constant speed from t = 0, positive away
    /// from the vehicle (a board on a stand that slides as it is pushed), m/s (0: still).
    pub normal_drift_mps: f64,
    /// A stiffness seam in time: from `at_s` on, k_e is `stiffness_npm` (the tool moved
    /// onto a stiffer or softer part of the structure). None: k_e never changes.
    pub stiffness_step: Option<StiffnessStep>,
}

/// A change of the contact stiffness at a time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StiffnessStep {
    /// From the start of the run, s.
    pub at_s: f64,
    pub stiffness_npm: f64,
}

impl Default for SurfaceConfig {
    fn default() -> Self {
        SurfaceConfig {
            // The camera hovers 0.6 m in front of the markers at start (see InitialConfig).
            point_m: [0.92, 0.0, 1.47],
            tilt_deg: 0.0,
            yaw_deg: 0.0,
            stiffness_npm: 100.0,
            damping_nspm: 2.0,
            friction: 0.1,
            friction_slip_mps: 0.01,
            normal_motion_amplitude_m: 0.0,
            normal_motion_hz: 0.0,
            normal_drift_mps: 0.0,
            stiffness_step: None,
        }
    }
}

/// The board and its print: `[world.board]` (the same description the agent is given).
pub type BoardConfig = BoardSpec;

/// What the simulated camera delivers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CameraMode {
    /// Rendered 8-bit frames; the agent's OpenCV extractor finds the points.
    Pixels,
    /// The projected feature points with Gaussian noise (no image): the cost of vision
    /// can be measured against it.
    Points,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    pub mode: CameraMode,
    /// The true intrinsics.
    pub intrinsics: CameraIntrinsics,
    /// The paper: 752×480 at 20 fps.
    pub rate_hz: f64,
    /// Exposure + transfer + extraction: 30–50 ms (docs/control-law.md).
    pub latency_s: f64,
    /// Points mode: noise per point coordinate, px.
    pub pixel_noise_px: f64,
    /// Points closer than this to the camera plane are not imaged, m.
    pub min_depth_m: f64,
    /// Pixels mode: exposure time, s; the print is averaged over the camera's motion
    /// during it (motion blur). Frames are stamped at mid-exposure.
    pub exposure_s: f64,
    /// Optics blur (Gaussian PSF), σ in px, on top of the pixel's own footprint.
    pub blur_px: f64,
    /// The white board's level at the image centre, DN (0–255).
    pub white_dn: f64,
    /// Illumination change across the image: relative gain from the centre to the right
    /// edge (x) and to the bottom edge (y), ×2 (0.2 = 10 % brighter on the right).
    pub lighting_gradient: [f64; 2],
    /// Relative fall-off of the light at the image corners.
    pub vignetting: f64,
    /// Read noise, DN (σ).
    pub read_noise_dn: f64,
    /// Shot noise: variance per DN of signal.
    pub shot_noise_dn: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            mode: CameraMode::Pixels,
            intrinsics: CameraIntrinsics::default(),
            rate_hz: 20.0,
            latency_s: 0.04,
            pixel_noise_px: 0.5,
            min_depth_m: 0.05,
            // An indoor machine-vision exposure; a mild lens blur; MT9V034-like noise.
            exposure_s: 0.004,
            blur_px: 0.5,
            white_dn: 200.0,
            lighting_gradient: [0.2, -0.1],
            vignetting: 0.2,
            read_noise_dn: 2.0,
            shot_noise_dn: 0.05,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ForceSensorConfig {
    pub rate_hz: f64,
    /// Gaussian noise, N (docs/control-law.md: 0.05–0.2 N).
    pub noise_n: f64,
    pub bias_n: f64,
    /// Honeywell FSS2000NSB: 2000 gf ≈ 19.6 N full scale, compression only.
    pub saturation_n: f64,
}

impl Default for ForceSensorConfig {
    fn default() -> Self {
        ForceSensorConfig {
            rate_hz: 200.0,
            noise_n: 0.1,
            bias_n: 0.0,
            saturation_n: 19.6,
        }
    }
}

/// The state estimate the agent gets (OptiTrack through the flight controller's EKF).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorConfig {
    pub rate_hz: f64,
    pub position_noise_m: f64,
    pub velocity_noise_mps: f64,
    pub attitude_noise_rad: f64,
    pub rate_noise_radps: f64,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            rate_hz: 200.0,
            position_noise_m: 0.0005,
            velocity_noise_mps: 0.005,
            attitude_noise_rad: 0.002,
            rate_noise_radps: 0.005,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InitialConfig {
    /// Hover position at t = 0, world ENU, m.
    pub position_m: [f64; 3],
    pub yaw_deg: f64,
    /// Uniform random offsets per seed (± this much), m and deg: so trials differ the way
    /// real take-offs do.
    pub position_jitter_m: [f64; 3],
    pub yaw_jitter_deg: f64,
}

impl Default for InitialConfig {
    fn default() -> Self {
        InitialConfig {
            position_m: [0.0, 0.0, 1.5],
            yaw_deg: 0.0,
            position_jitter_m: [0.03, 0.03, 0.03],
            yaw_jitter_deg: 2.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disturbance {
    /// Start time from the beginning of the run, s.
    pub start_s: f64,
    pub duration_s: f64,
    /// Force on the vehicle's centre of mass, world ENU, N.
    pub force_n: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OcclusionKind {
    /// Everything is covered (a hand over the lens).
    #[default]
    Full,
    /// A vertical bar of `width_px` crosses the image from left to right during the
    /// interval (an object passing between camera and board).
    Bar,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Occlusion {
    pub start_s: f64,
    pub duration_s: f64,
    #[serde(default)]
    pub kind: OcclusionKind,
    /// Bar width, px.
    #[serde(default = "default_occluder_width")]
    pub width_px: f64,
    /// Reflectance of the occluder (relative to the white board).
    #[serde(default = "default_occluder_albedo")]
    pub albedo: f64,
}

fn default_occluder_width() -> f64 {
    120.0
}

fn default_occluder_albedo() -> f64 {
    0.15
}

/// A world value that cannot work (keys are full: `world.camera.rate_hz`).
pub type WorldConfigError = aerotouch_proto::validate::Invalid;

impl WorldConfig {
    /// Checks every value; rates must divide the physics rate.
    pub fn validate(&self) -> Result<(), WorldConfigError> {
        use aerotouch_proto::validate::{ensure, finite, non_negative, positive, symmetric_range};
        positive("world.physics_hz", &[self.physics_hz])?;
        ensure(
            self.physics_hz <= 10_000.0,
            "world.physics_hz",
            self.physics_hz,
            "must be at most 10000",
        )?;
        for (key, rate) in [
            ("world.flight_controller.rate_hz", self.flight_controller.rate_hz),
            ("world.camera.rate_hz", self.camera.rate_hz),
            ("world.force_sensor.rate_hz", self.force_sensor.rate_hz),
            ("world.estimator.rate_hz", self.estimator.rate_hz),
        ] {
            positive(key, &[rate])?;
            ensure(self.divisor(rate).is_some(), key, rate, "must divide world.physics_hz")?;
        }
        let v = &self.vehicle;
        positive("world.vehicle.inertia_kgm2", &v.inertia_kgm2)?;
        positive("world.vehicle.frame_half_extents_m", &v.frame_half_extents_m)?;
        finite("world.vehicle.rotor_height_m", &[v.rotor_height_m])?;
        for (key, x) in [
            ("world.vehicle.mass_kg", v.mass_kg),
            ("world.vehicle.rotor_arm_m", v.rotor_arm_m),
            ("world.vehicle.max_thrust_per_rotor_n", v.max_thrust_per_rotor_n),
            ("world.vehicle.motor_time_constant_s", v.motor_time_constant_s),
            ("world.vehicle.prop_radius_m", v.prop_radius_m),
        ] {
            positive(key, &[x])?;
        }
        for (key, x) in [
            ("world.vehicle.yaw_moment_per_thrust_m", v.yaw_moment_per_thrust_m),
            ("world.vehicle.drag_nspm", v.drag_nspm),
            ("world.vehicle.angular_damping_nmsprad", v.angular_damping_nmsprad),
        ] {
            non_negative(key, &[x])?;
        }
        ensure(
            4.0 * v.max_thrust_per_rotor_n > v.mass_kg * 9.81 * 1.2,
            "world.vehicle.max_thrust_per_rotor_n",
            v.max_thrust_per_rotor_n,
            "four rotors must lift at least 1.2 × the weight",
        )?;
        let fc = &self.flight_controller;
        fc.px4.validate()?;
        for (key, x) in [
            ("world.flight_controller.gyro_noise_radps", fc.gyro_noise_radps),
            ("world.flight_controller.attitude_noise_rad", fc.attitude_noise_rad),
        ] {
            non_negative(key, &[x])?;
        }
        positive("world.flight_controller.setpoint_timeout_s", &[fc.setpoint_timeout_s])?;
        let a = &self.arm;
        a.geometry.validate("world.arm.geometry")?;
        non_negative("world.arm.mass_kg", &[a.mass_kg])?;
        for (key, x) in [
            ("world.arm.servo_time_constant_s", a.servo_time_constant_s),
            ("world.arm.servo_max_rate_radps", a.servo_max_rate_radps),
            ("world.arm.encoder_counts_per_rev", a.encoder_counts_per_rev),
        ] {
            positive(key, &[x])?;
        }
        symmetric_range("world.arm.roll_limits_deg", a.roll_limits_deg)?;
        symmetric_range("world.arm.pitch_limits_deg", a.pitch_limits_deg)?;
        let s = &self.surface;
        finite("world.surface.point_m", &s.point_m)?;
        ensure(
            s.tilt_deg.abs() < 60.0,
            "world.surface.tilt_deg",
            s.tilt_deg,
            "must be within ±60",
        )?;
        ensure(
            s.yaw_deg.abs() < 90.0,
            "world.surface.yaw_deg",
            s.yaw_deg,
            "must be within ±90",
        )?;
        positive("world.surface.stiffness_npm", &[s.stiffness_npm])?;
        positive("world.surface.friction_slip_mps", &[s.friction_slip_mps])?;
        non_negative("world.surface.damping_nspm", &[s.damping_nspm])?;
        non_negative("world.surface.friction", &[s.friction])?;
        non_negative(
            "world.surface.normal_motion_amplitude_m/normal_motion_hz",
            &[s.normal_motion_amplitude_m, s.normal_motion_hz],
        )?;
        ensure(
            s.normal_motion_amplitude_m <= 0.1,
            "world.surface.normal_motion_amplitude_m",
            s.normal_motion_amplitude_m,
            "must be at most 0.1 m",
        )?;
        ensure(
            s.normal_drift_mps.is_finite() && s.normal_drift_mps.abs() <= 0.05,
            "world.surface.normal_drift_mps",
            s.normal_drift_mps,
            "must be within ±0.05 m/s",
        )?;
        if let Some(step) = s.stiffness_step {
            non_negative("world.surface.stiffness_step.at_s", &[step.at_s])?;
            positive("world.surface.stiffness_step.stiffness_npm", &[step.stiffness_npm])?;
        }
        self.board.validate("world.board")?;
        let c = &self.camera;
        c.intrinsics.validate("world.camera.intrinsics")?;
        non_negative("world.camera.latency_s", &[c.latency_s])?;
        ensure(
            c.latency_s <= 1.0,
            "world.camera.latency_s",
            c.latency_s,
            "must be at most 1 s",
        )?;
        non_negative("world.camera.pixel_noise_px", &[c.pixel_noise_px])?;
        non_negative("world.camera.exposure_s", &[c.exposure_s])?;
        ensure(
            c.exposure_s * c.rate_hz <= 1.0,
            "world.camera.exposure_s",
            c.exposure_s,
            "must fit in one frame period",
        )?;
        non_negative(
            "world.camera noise and blur",
            &[c.blur_px, c.read_noise_dn, c.shot_noise_dn, c.vignetting],
        )?;
        ensure(
            c.white_dn > 0.0 && c.white_dn <= 255.0,
            "world.camera.white_dn",
            c.white_dn,
            "must be in (0, 255]",
        )?;
        finite("world.camera.lighting_gradient", &c.lighting_gradient)?;
        ensure(
            c.lighting_gradient[0].abs() + c.lighting_gradient[1].abs() < 2.0,
            "world.camera.lighting_gradient",
            format!("{:?}", c.lighting_gradient),
            "the light must stay positive across the image (|gx| + |gy| < 2)",
        )?;
        ensure(
            c.vignetting < 1.0,
            "world.camera.vignetting",
            c.vignetting,
            "must be below 1 (the corners keep some light)",
        )?;
        positive("world.camera.min_depth_m", &[c.min_depth_m])?;
        let f = &self.force_sensor;
        non_negative("world.force_sensor.noise_n", &[f.noise_n])?;
        finite("world.force_sensor.bias_n", &[f.bias_n])?;
        positive("world.force_sensor.saturation_n", &[f.saturation_n])?;
        let e = &self.estimator;
        non_negative(
            "world.estimator noise",
            &[
                e.position_noise_m,
                e.velocity_noise_mps,
                e.attitude_noise_rad,
                e.rate_noise_radps,
            ],
        )?;
        let i = &self.initial;
        finite("world.initial.position_m", &i.position_m)?;
        non_negative("world.initial.position_jitter_m", &i.position_jitter_m)?;
        finite("world.initial.yaw_deg", &[i.yaw_deg])?;
        non_negative("world.initial.yaw_jitter_deg", &[i.yaw_jitter_deg])?;
        self.wind.validate(1.0 / self.physics_hz)?;
        for d in &self.disturbances {
            non_negative("world.disturbances.start_s/duration_s", &[d.start_s, d.duration_s])?;
            finite("world.disturbances.force_n", &d.force_n)?;
        }
        for o in &self.occlusions {
            non_negative("world.occlusions.start_s/duration_s", &[o.start_s, o.duration_s])?;
            positive("world.occlusions.width_px", &[o.width_px])?;
            ensure(
                (0.0..=1.0).contains(&o.albedo),
                "world.occlusions.albedo",
                o.albedo,
                "must be in [0, 1]",
            )?;
        }
        Ok(())
    }

    /// Physics steps per period of `rate_hz`, when it divides the physics rate exactly.
    pub fn divisor(&self, rate_hz: f64) -> Option<u64> {
        let ratio = self.physics_hz / rate_hz;
        let n = ratio.round();
        ((ratio - n).abs() < 1e-9 && n >= 1.0).then_some(n as u64)
    }
}
