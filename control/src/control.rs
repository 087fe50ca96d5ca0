//! The closed loop of one control tick, as pure code:
//! features → mode machine → s_z,d (RISATE filter in track) → IBVS → inverse kinematics
//! → integrated setpoints → DOB position controller → attitude + thrust setpoint and the
//! arm's joint targets.
//!
//! [`ControlLoop::update`] takes everything it needs as an argument (time included) and
//! allocates nothing; the lockstep simulator, the real-time agent and the tests all drive
//! the same code.
//!
//! Sec. VI-B of the paper, as implemented: θ_d1 = −φ1 (roll compensation), θ_d2
//! integrates θ̇_d2 from eq. 13 (the other two solved rates are not applied), the yaw rate
//! comes from eq. 13 unless the operator commands one ([`YawSource`]), p_Ib,d integrates
//! ṗ_Ib,d. Eq. 13 is evaluated with the measured φ̇ and joint angles and the joint rates
//! actually commanded (θ̇1 = −φ̇1, θ̇_d2).

use crate::config::{ConfigError, ControllerConfig, ForcePath, YawSource};
use crate::features::{FeatureError, FeatureSet};
use crate::filter::{DirtyDerivative, ImpedanceFilter};
use crate::ibvs::{Ibvs, IbvsOutput, IbvsReference};
use crate::modes::{ModeInputs, ModeMachine, ModeStep, Rejection, Transition};
use crate::position::{PositionController, PositionInput};
use crate::stiffness::StiffnessEstimator;
use aerotouch_model::geometry::{euler_from_rotation, euler_rates};
use aerotouch_model::kinematics::{body_velocity, solve_rates};
use aerotouch_model::{AttitudeSetpoint, VehicleState};
use aerotouch_proto::message::ControlTelemetry;
use aerotouch_proto::{Jet, Mode, ModeCommand};
use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};

mod input_guard;
pub mod modes;
mod telemetry;

use input_guard::{Checked, InputGuard};
use modes::retreat::RetreatPath;
use telemetry::Done;

/// The four marker points of one camera frame, in pixels (any order), or `None` when the
/// camera or the extractor could not find all four.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointObservation {
    pub capture_time_s: f64,
    pub points_px: Option<[Vector2<f64>; 4]>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopInput {
    /// The injected clock, s.
    pub time_s: f64,
    pub state: VehicleState,
    /// Measured joint angles (θ1 roll, θ2 pitch), rad.
    pub joint_angles_rad: Vector2<f64>,
    /// Latest force-sensor sample, N.
    pub force_n: f64,
    /// When that sample was taken (or arrived), s: a tick whose stamp equals the previous
    /// tick's holds the same sample, which the contact debounce does not count again.
    pub force_sample_s: f64,
    /// A camera frame that arrived since the last tick.
    pub frame: Option<PointObservation>,
    pub command: Option<ModeCommand>,
    /// The operator's yaw-rate command, rad/s.
    pub yaw_rate_cmd_radps: f64,
    /// The desired force now and its derivatives: the supervisor's reference (the
    /// ground's stream, a profile from t0, or a ramp-down). The loop flies it in track; one
    /// that is not finite or outside [0, the force limit] is replaced by the last good one.
    pub force_ref: Jet,
}

/// Why the latest frame gave no features.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FeatureIssue {
    /// Fewer than four points visible.
    NotVisible,
    /// Four points that do not make a valid quadrilateral.
    Invalid(FeatureError),
}

/// What happened in a tick beyond its signals, for the agent's log and the run's events.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LoopEvents {
    pub transition: Option<Transition>,
    pub rejected: Option<Rejection>,
    /// Why the latest frame gave no features.
    pub feature_issue: Option<FeatureIssue>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopOutput {
    pub setpoint: AttitudeSetpoint,
    pub joint_target_rad: Vector2<f64>,
    /// Every signal of the tick: the one telemetry record (proto's), formatted only at the
    /// edges.
    pub telemetry: ControlTelemetry,
    pub events: LoopEvents,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoopError {
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// The onboard control loop.
#[derive(Debug, Clone)]
pub struct ControlLoop {
    cfg: ControllerConfig,
    modes: ModeMachine,
    ibvs: Ibvs,
    position: PositionController,
    force_rate: DirtyDerivative,
    /// In track, the contact's compliance from the measured force against the tip's depth.
    stiffness: StiffnessEstimator,
    filter: Option<ImpedanceFilter>,
    features: Option<(FeatureSet, f64)>,
    c_scale: f64,
    s_t_des: Vector3<f64>,
    setpoint: Option<Setpoints>,
    t0_s: Option<f64>,
    retreat: Option<RetreatPath>,
    /// The surface's unit normal out of it (toward the vehicle), world frame, as the last
    /// frames estimated it ([`FeatureSet::surface_normal`]): the retreat's direction.
    surface_normal_world: Option<Vector3<f64>>,
    /// Where the vehicle was and its yaw at first contact (track's limits on sliding and
    /// turning are measured from here).
    track_anchor: Option<(Vector3<f64>, f64)>,
    frames_invalid: u64,
    commands_rejected: u64,
    surface: SurfaceMemory,
    guard: InputGuard,
    /// The previous tick's force sample stamp (a new sample has another).
    last_force_sample_s: f64,
    /// What the last tick with a usable state commanded (held through a short state
    /// dropout).
    last_output: Option<LoopOutput>,
}

/// Whether the observer may still hold a contact reaction.
#[derive(Debug, Clone, Copy, PartialEq)]
enum SurfaceMemory {
    /// Not touched since the observer last forgot.
    Clear,
    Touching,
    /// Off the surface for this long.
    Left {
        for_s: f64,
    },
}

/// How long the tool must be off the surface before the observer forgets the contact
/// reaction (a noisy dip to zero force must not reset it).
const FORGET_CONTACT_AFTER_S: f64 = 0.5;

/// A surface normal further off the optical axis than this is not believed, rad.
const NORMAL_MAX_OFF_AXIS_RAD: f64 = std::f64::consts::FRAC_PI_3;

/// Each frame's weight in the surface normal (an exponential average over ≈ 5 frames).
const NORMAL_SMOOTHING: f64 = 0.2;

/// The integrated references p_Ib,d, φ_d3 and θ_d2.
#[derive(Debug, Clone, Copy)]
struct Setpoints {
    p_d: Vector3<f64>,
    yaw_d: f64,
    theta2_d: f64,
}

/// What one tick derives from its input before deciding anything.
#[derive(Debug, Clone, Copy)]
struct Tick {
    r_ib: Matrix3<f64>,
    euler: Vector3<f64>,
    euler_rate: Vector3<f64>,
    theta: Vector2<f64>,
    /// The held features, if any, and whether they are recent enough to use.
    features: Option<FeatureSet>,
    fresh: bool,
    force_rate: f64,
}

impl Tick {
    /// The optical axis (= tool axis) in the world.
    fn optical_axis(&self, arm: &aerotouch_model::kinematics::ArmGeometry) -> Vector3<f64> {
        let (r_bc, _) = arm.camera_in_body(&self.theta);
        self.r_ib * r_bc * Vector3::z()
    }
}

/// What the servoing step of a tick produced.
#[derive(Debug, Clone, Copy, Default)]
struct Servo {
    v_world: Vector3<f64>,
    yaw_rate: f64,
    s_z_d_rate: f64,
    z_f: Option<f64>,
    ibvs: Option<IbvsOutput>,
}

/// A mode's depth reference for one tick: s_z,d, ṡ_z,d, and the filter's ẑ_f in track.
#[derive(Debug, Clone, Copy)]
struct DepthReference {
    s_z_d: f64,
    rate: f64,
    z_f: Option<f64>,
}

impl DepthReference {
    /// s_z,d held where it is.
    fn hold(s_z_d: f64) -> Self {
        DepthReference {
            s_z_d,
            rate: 0.0,
            z_f: None,
        }
    }
}

impl ControlLoop {
    /// Validates the configuration.
    pub fn new(cfg: ControllerConfig) -> Result<Self, LoopError> {
        cfg.validate()?;
        Ok(ControlLoop {
            modes: ModeMachine::new(cfg.modes),
            ibvs: Ibvs::new(),
            position: PositionController::new(cfg.position_gains()),
            force_rate: DirtyDerivative::new(cfg.filter.force_rate_tau_s),
            stiffness: StiffnessEstimator::new(),
            filter: None,
            features: None,
            c_scale: cfg.target.marker_diagonal_m,
            s_t_des: Self::align_reference(&cfg),
            setpoint: None,
            t0_s: None,
            retreat: None,
            surface_normal_world: None,
            track_anchor: None,
            frames_invalid: 0,
            commands_rejected: 0,
            surface: SurfaceMemory::Clear,
            guard: InputGuard::default(),
            last_force_sample_s: f64::NAN,
            last_output: None,
            cfg,
        })
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    pub fn mode(&self) -> Mode {
        self.modes.mode()
    }

    /// No usable state estimate: level at hover thrust, arm at rest. After a loss the mode
    /// machine still runs (a sensor fault ends what may touch) and everything integrated is
    /// dropped, so the loop starts over where the vehicle is once the estimate returns.
    fn without_state(&mut self, raw: &LoopInput, time_s: f64, dt: f64, fault: bool) -> LoopOutput {
        let cfg = self.cfg;
        let step = fault.then(|| {
            let step = self.modes.update(
                &ModeInputs {
                    command: raw.command,
                    force_n: self.guard.force_n,
                    sensor_fault: true,
                    ..ModeInputs::default()
                },
                dt,
            );
            if step.rejected.is_some() {
                self.commands_rejected += 1;
            }
            self.setpoint = None;
            self.filter = None;
            self.retreat = None;
            // The normal is in the estimate's world frame, which a new estimate may not share.
            self.surface_normal_world = None;
            self.last_output = None;
            self.surface = SurfaceMemory::Clear;
            self.position = PositionController::new(cfg.position_gains());
            step
        });
        let dropped = (!fault && raw.command.is_some()).then_some(Rejection::SensorFault);
        if dropped.is_some() {
            self.commands_rejected += 1;
        }
        let hover = cfg.position.nominal_mass_kg * aerotouch_model::GRAVITY_MPS2 / cfg.position.max_thrust_n;
        LoopOutput {
            setpoint: AttitudeSetpoint {
                world_from_body: UnitQuaternion::identity(),
                thrust: hover.clamp(0.0, 1.0),
            },
            joint_target_rad: Vector2::zeros(),
            telemetry: self.record_without_state(time_s, hover.clamp(0.0, 1.0), step.is_some()),
            events: LoopEvents {
                transition: step.and_then(|s| s.transition),
                rejected: dropped.or(step.and_then(|s| s.rejected)),
                feature_issue: None,
            },
        }
    }

    /// One control tick of `dt` seconds:
    /// 1. the input guard (`input_guard.rs`): each input checked, an unusable one replaced
    ///    or, without a state estimate, the tick held or levelled;
    /// 2. the features of a new frame, and what the tick derives (attitude, rates, freshness);
    /// 3. the mode machine, fed each mode's guard, and the entry action of a mode entered
    ///    (`modes/<mode>.rs`);
    /// 4. the mode's reference s_z,d (the RISATE filter in track) → IBVS → eq. 13;
    /// 5. the integrated setpoints → the position controller (with track's contact terms) →
    ///    attitude and thrust, and the arm's joint targets;
    /// 6. the tick's record (`telemetry.rs`).
    pub fn update(&mut self, raw: &LoopInput, dt: f64) -> LoopOutput {
        let cfg = self.cfg;
        // NaN stamps (no sample) differ from everything, so they count as new.
        let force_fresh = raw.force_sample_s != self.last_force_sample_s;
        self.last_force_sample_s = raw.force_sample_s;
        // 1. The input guard.
        let (clean, dt, force_fault) = match self.check(raw, dt) {
            Checked::Usable { input, dt, force_fault } => (input, dt, force_fault),
            Checked::NoState { time_s, dt, fault } => return self.without_state(raw, time_s, dt, fault),
            Checked::Hold { time_s } => {
                let Some(mut held) = self.last_output else {
                    return self.without_state(raw, time_s, dt, false);
                };
                // A command in a state dropout is not acted on: say so.
                held.events = LoopEvents {
                    rejected: raw.command.map(|_| Rejection::SensorFault),
                    ..LoopEvents::default()
                };
                if raw.command.is_some() {
                    self.commands_rejected += 1;
                }
                self.restamp(&mut held.telemetry, time_s);
                return held;
            }
        };
        self.guard.state_lost = false;
        let sensor_fault = force_fault;
        let input = &clean;
        // 2. Features and what the tick derives.
        let feature_issue = self.ingest(input);
        let tick = self.derive(input, dt);
        if input.frame.is_some() && feature_issue.is_none() {
            self.learn_surface_normal(&tick);
        }
        let mut sp = *self.setpoint.get_or_insert(Setpoints {
            p_d: input.state.position_m,
            yaw_d: tick.euler.z,
            theta2_d: tick.theta.y,
        });
        // 3. The mode machine and the entry action of the mode entered.
        let step = self.decide(&tick, input, force_fresh, sensor_fault, dt);
        if let Some(t) = step.transition {
            self.enter(&t, &tick, input, &mut sp);
        }
        self.remember_surface(&step, &tick, input, dt);
        // The compliance is the spring feed-forward's (our force path's) alone.
        if step.mode == Mode::Track && cfg.force_path == ForcePath::Feedforward && cfg.position.spring_feedforward {
            let tip = input.state.position_m + tick.r_ib * cfg.arm.tip_in_body(&tick.theta);
            self.stiffness
                .update(input.force_n, &tip, &tick.optical_axis(&cfg.arm), dt);
        }
        // 4. The mode's reference → IBVS → eq. 13.
        let jet = match (step.mode, self.t0_s) {
            (Mode::Track, Some(_)) => Some(input.force_ref),
            _ => None,
        };
        let servo = self.servo(step.mode, &tick, input, jet, &mut sp, dt);

        // 5. Integrated setpoints → position controller; joint targets.
        sp.yaw_d += servo.yaw_rate * dt;
        let pitch_limits = cfg.joints.pitch_deg.map(f64::to_radians);
        sp.theta2_d = sp.theta2_d.clamp(pitch_limits[0], pitch_limits[1]);
        // Integrate the position setpoint, leashed to the vehicle.
        let v_world = cap_norm(servo.v_world, cfg.position.max_speed_mps);
        sp.p_d += v_world * dt;
        let lag = sp.p_d - input.state.position_m;
        if lag.norm() > cfg.position.max_position_error_m {
            sp.p_d = input.state.position_m + lag * (cfg.position.max_position_error_m / lag.norm());
        }
        let force_ff = self.force_feedforward(step.mode, jet, input.time_s, &tick);
        let pos = self.position.update(
            &PositionInput {
                p_d: sp.p_d,
                v_d: v_world,
                v_ff: force_ff.velocity,
                a_d: force_ff.accel + self.retreat_feedforward(step.mode, &v_world),
                yaw_d: self.contact_yaw_setpoint(step.mode, &tick, input.force_n, sp.yaw_d),
                p: input.state.position_m,
                v: input.state.velocity_mps,
                known_force_n: self.known_force(step.mode, input.force_n, &tick),
                contact_normal: (step.mode == Mode::Track).then(|| tick.optical_axis(&cfg.arm)),
                // The thrust-direction channel belongs to our force path, not the paper's loop.
                world_from_body: (cfg.force_path == ForcePath::Feedforward).then_some(input.state.world_from_body),
                contact_moment_nm: self.contact_moment(step.mode, input.force_n, input.time_s, &tick),
            },
            dt,
        );
        self.setpoint = Some(sp);
        let roll_limits = cfg.joints.roll_deg.map(f64::to_radians);
        let joint_target = Vector2::new((-tick.euler.x).clamp(roll_limits[0], roll_limits[1]), sp.theta2_d);

        // 6. The record.
        let telemetry = self.record(&Done {
            input,
            tick: &tick,
            step: &step,
            jet,
            servo: &servo,
            sp: &sp,
            v_world,
            pos: &pos,
            joint_target,
            sensor_fault,
        });
        let out = LoopOutput {
            setpoint: pos.setpoint,
            joint_target_rad: joint_target,
            telemetry,
            events: LoopEvents {
                transition: step.transition,
                rejected: step.rejected,
                feature_issue,
            },
        };
        self.last_output = Some(out);
        out
    }

    /// A new frame's estimate of the surface normal, into the world with the camera's
    /// attitude now (the frame's latency turns the vehicle by a fraction of a degree),
    /// low-passed over frames. One more than 60° off the optical axis is not a board the
    /// camera servoes on (a mistaken frame), and is left out.
    fn learn_surface_normal(&mut self, tick: &Tick) {
        let Some(n_c) = self.features.and_then(|(fs, _)| fs.surface_normal()) else {
            return;
        };
        if -n_c.z < NORMAL_MAX_OFF_AXIS_RAD.cos() {
            return;
        }
        let (r_bc, _) = self.cfg.arm.camera_in_body(&tick.theta);
        let n = tick.r_ib * r_bc * n_c;
        self.surface_normal_world = Some(match self.surface_normal_world {
            Some(old) => (old + (n - old) * NORMAL_SMOOTHING).normalize(),
            None => n,
        });
    }

    /// A new frame's features replace the held ones only when valid.
    fn ingest(&mut self, input: &LoopInput) -> Option<FeatureIssue> {
        let obs = input.frame.as_ref()?;
        let Some(px) = obs.points_px else {
            return Some(FeatureIssue::NotVisible);
        };
        match FeatureSet::new(&px.map(|p| self.cfg.camera.normalize(&p))) {
            Ok(fs) => {
                self.features = Some((fs, obs.capture_time_s));
                None
            }
            Err(e) => {
                self.frames_invalid += 1;
                Some(FeatureIssue::Invalid(e))
            }
        }
    }

    fn derive(&mut self, input: &LoopInput, dt: f64) -> Tick {
        let r_ib = input.state.world_from_body.to_rotation_matrix().into_inner();
        let euler = euler_from_rotation(&r_ib);
        Tick {
            r_ib,
            euler,
            euler_rate: euler_rates(&euler, &input.state.body_rate_radps).unwrap_or_else(Vector3::zeros),
            theta: input.joint_angles_rad,
            features: self.features.map(|(fs, _)| fs),
            fresh: self
                .features
                .is_some_and(|(_, t)| input.time_s - t <= self.cfg.modes.feature_timeout_s),
            force_rate: self.force_rate.update(input.force_n, dt),
        }
    }

    /// The mode machine's inputs (each mode's guard is in its file), and its step.
    fn decide(&mut self, tick: &Tick, input: &LoopInput, force_fresh: bool, sensor_fault: bool, dt: f64) -> ModeStep {
        let mode = self.modes.mode();
        let step = self.modes.update(
            &ModeInputs {
                command: input.command,
                features_fresh: tick.fresh,
                aligned: mode == Mode::Align && self.aligned(tick),
                force_n: input.force_n,
                force_fresh,
                retreat_done: mode == Mode::Retreat && self.retreat_done(input),
                approach_exhausted: mode == Mode::Approach && self.approach_exhausted(),
                sensor_fault,
                displaced: mode == Mode::Track && self.displaced(tick, input),
            },
            dt,
        );
        if step.rejected.is_some() {
            self.commands_rejected += 1;
        }
        step
    }

    /// The observer learns the contact reaction as a disturbance while touching; once the
    /// tool has been off the surface for a while it forgets it.
    fn remember_surface(&mut self, step: &ModeStep, tick: &Tick, input: &LoopInput, dt: f64) {
        self.surface = match (step.in_contact, self.surface) {
            (true, _) => SurfaceMemory::Touching,
            (false, SurfaceMemory::Touching) => SurfaceMemory::Left { for_s: 0.0 },
            (false, SurfaceMemory::Left { for_s }) if for_s + dt >= FORGET_CONTACT_AFTER_S => {
                let known = self.known_force(step.mode, input.force_n, tick);
                self.position
                    .forget_horizontal_disturbance(&input.state.position_m, &input.state.velocity_mps, &known);
                SurfaceMemory::Clear
            }
            (false, SurfaceMemory::Left { for_s }) => SurfaceMemory::Left { for_s: for_s + dt },
            (false, SurfaceMemory::Clear) => SurfaceMemory::Clear,
        };
    }

    /// s_z,d for the mode, IBVS, and eq. 13: the velocity, yaw-rate and θ2 references.
    fn servo(
        &mut self,
        mode: Mode,
        tick: &Tick,
        input: &LoopInput,
        jet: Option<Jet>,
        sp: &mut Setpoints,
        dt: f64,
    ) -> Servo {
        let cfg = self.cfg;
        let mut out = Servo {
            yaw_rate: match cfg.yaw {
                YawSource::Operator | YawSource::Auto => input.yaw_rate_cmd_radps,
                YawSource::Ibvs => 0.0,
            },
            ..Servo::default()
        };
        match (mode, tick.features) {
            (Mode::Retreat, _) => self.retreat_servo(tick, sp, dt, &mut out),
            (Mode::Align | Mode::Approach | Mode::Track, Some(fs)) if tick.fresh => {
                let s_z = fs.s_t(self.c_scale).z;
                let DepthReference { s_z_d, rate, z_f } = match mode {
                    Mode::Approach => self.approach_reference(dt),
                    Mode::Track => self.track_reference(tick, input, jet, s_z, dt),
                    // Align holds s_z,d at the stand-off (hover servoes nothing).
                    _ => DepthReference::hold(self.s_t_des.z),
                };
                out.z_f = z_f;
                self.s_t_des.z = s_z_d;
                out.s_z_d_rate = rate;
                let reference = IbvsReference {
                    s_r: Vector3::from(cfg.target.s_r_desired),
                    s_r_rate: Vector3::zeros(),
                    s_t: self.s_t_des,
                    s_t_rate: Vector3::new(0.0, 0.0, rate),
                };
                let gains = if mode == Mode::Track {
                    cfg.ibvs_gains()
                } else {
                    cfg.free_flight_ibvs_gains()
                };
                let ibvs = self.ibvs.update(&fs, self.c_scale, &reference, &gains);
                let linear = cap_norm(ibvs.linear_mps, cfg.ibvs.max_linear_mps);
                let angular = cap_norm(ibvs.angular_radps, cfg.ibvs.max_angular_radps);
                let roll_pitch_rate = Vector2::new(tick.euler_rate.x, tick.euler_rate.y);
                let (yaw_rate_ik, theta_rate) =
                    solve_rates(&cfg.arm, &tick.euler, &roll_pitch_rate, &tick.theta, &angular)
                        .unwrap_or((0.0, Vector2::zeros()));
                let operator_yaws = input.yaw_rate_cmd_radps != 0.0;
                if cfg.yaw == YawSource::Ibvs || (cfg.yaw == YawSource::Auto && !operator_yaws) {
                    out.yaw_rate = yaw_rate_ik;
                }
                // Sec. VI-B: θ̇1 = −φ̇1 is what the roll compensation applies; θ̇2 from eq. 13.
                let applied_theta_rate = Vector2::new(-tick.euler_rate.x, theta_rate.y);
                let applied_euler_rate = Vector3::new(tick.euler_rate.x, tick.euler_rate.y, out.yaw_rate);
                out.v_world = body_velocity(
                    &cfg.arm,
                    &tick.r_ib,
                    &tick.euler,
                    &applied_euler_rate,
                    &tick.theta,
                    &applied_theta_rate,
                    &linear,
                );
                sp.theta2_d += theta_rate.y * dt;
                out.ibvs = Some(ibvs);
            }
            _ => {}
        }
        out
    }

    /// The entry action of the mode a transition enters (each in its mode's file).
    fn enter(&mut self, t: &Transition, tick: &Tick, input: &LoopInput, sp: &mut Setpoints) {
        match t.to {
            Mode::Hover => self.enter_hover(input, sp),
            Mode::Align => self.enter_align(),
            Mode::Approach => self.enter_approach(),
            Mode::Track => self.enter_track(tick, input),
            Mode::Retreat => self.enter_retreat(tick, input, sp),
        }
    }
}

/// The touch-down blend w(s) = 10s³ − 15s⁴ + 6s⁵ of s = t/T in [0, 1] (0 before, 1 after), as a jet
/// [w, ẇ, ẅ, w⃛, w⁗]: from 0 to 1 with its slope and its second derivative zero at both
/// ends, so that the blended f_d's jet (w·f_d, [`Jet::mul`]) starts without a step in f̈,
/// which the attitude's inverse and the tilt's lever feed forward. T = 0: 1 at once.
fn smoothstep(t: f64, duration: f64) -> Jet {
    if duration <= 0.0 || t >= duration {
        return Jet::constant(1.0);
    }
    if t < 0.0 {
        return Jet::constant(0.0);
    }
    let (s, d) = (t / duration, duration);
    Jet([
        s * s * s * (10.0 - 15.0 * s + 6.0 * s * s),
        30.0 * s * s * (1.0 - s) * (1.0 - s) / d,
        60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (d * d),
        (60.0 - 360.0 * s + 360.0 * s * s) / (d * d * d),
        (720.0 * s - 360.0) / (d * d * d * d),
    ])
}

/// `a` in (−π, π]. (Not `geometry::wrap_angle`, [−π, π): the two round differently in
/// the last bit, and the results page is checked bit for bit.)
fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI {
        w - two_pi
    } else {
        w
    }
}

fn cap_norm(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let n = v.norm();
    if n > max {
        v * (max / n)
    } else {
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerotouch_proto::TransitionReason;

    /// Four markers (0.14 m square) seen square-on at `depth_m`, as pixels.
    fn view(cfg: &ControllerConfig, depth_m: f64) -> [Vector2<f64>; 4] {
        let h = 0.07;
        [(-h, h), (-h, -h), (h, -h), (h, h)].map(|(x, y)| cfg.camera.project(&Vector2::new(x / depth_m, y / depth_m)))
    }

    fn hover_state() -> VehicleState {
        VehicleState {
            position_m: Vector3::new(0.0, 0.0, 1.5),
            velocity_mps: Vector3::zeros(),
            world_from_body: UnitQuaternion::identity(),
            body_rate_radps: Vector3::zeros(),
        }
    }

    /// The desired force the tests fly (the supervisor's reference), N.
    const REFERENCE_N: f64 = 2.0;

    fn input(cfg: &ControllerConfig, k: u32, force_n: f64, command: Option<ModeCommand>) -> LoopInput {
        let t = f64::from(k) * 0.005;
        LoopInput {
            time_s: t,
            state: hover_state(),
            joint_angles_rad: Vector2::zeros(),
            force_n,
            force_sample_s: t,
            frame: (k % 10 == 0).then_some(PointObservation {
                capture_time_s: t,
                points_px: Some(view(cfg, cfg.modes.standoff_m)),
            }),
            command,
            yaw_rate_cmd_radps: 0.0,
            force_ref: Jet::constant(REFERENCE_N),
        }
    }

    /// Drives a loop through align and approach into track (the features never change, so
    /// it aligns at once; a 1 N force from tick 1000 is the contact).
    fn in_track() -> (ControlLoop, u32) {
        let cfg = ControllerConfig::default();
        let mut agent = ControlLoop::new(cfg).expect("valid");
        for k in 0..1200 {
            let force = if k >= 1000 { 1.0 } else { 0.0 };
            let out = agent.update(&input(&cfg, k, force, (k == 1).then_some(ModeCommand::Align)), 0.005);
            if out.telemetry.mode == Mode::Track {
                return (agent, k + 1);
            }
        }
        panic!("never reached track");
    }

    /// Given a contact at 0.4 N and f_d = 2 N, when track begins, then the feed-forward
    /// rises from nothing over `touchdown_blend_s` instead of stepping: the
    /// commanded acceleration along the tool moves by under 10 mm/s² at the first tick
    /// where without the blend it steps by f_d / m_n = 2 N / m_n at once.
    #[test]
    fn the_feed_forward_blends_in_at_contact() {
        let step_at_entry = |blend_s: f64| {
            let mut cfg = ControllerConfig::default();
            cfg.modes.touchdown_blend_s = blend_s;
            // The velocity lead, which starts with track too, moves the command at entry by
            // K_v·T·(F/m_n) along the tool (here 2.2 × 0.15 s × 0.4 N / 2.8 kg ≈ 0.05 m/s²):
            // left out, so that the feed-forward's step is what is measured.
            cfg.position.contact_velocity_lead_s = 0.0;
            let mut agent = ControlLoop::new(cfg).expect("valid");
            let mut before = f64::NAN;
            for k in 0..1400 {
                let force = if k >= 1000 { 0.4 } else { 0.0 };
                let out = agent.update(&input(&cfg, k, force, (k == 1).then_some(ModeCommand::Align)), 0.005);
                let a = out.telemetry.accel_cmd_mps2[0];
                if out.telemetry.mode == Mode::Track {
                    return a - before;
                }
                before = a;
            }
            panic!("never reached track");
        };
        let stepped = step_at_entry(0.0);
        let blended = step_at_entry(0.5);
        let m = ControllerConfig::default().position.nominal_mass_kg;
        assert!((stepped - 2.0 / m).abs() < 0.05, "without the blend: {stepped} m/s²");
        assert!(blended.abs() < 0.01, "with the blend: {blended} m/s²");
    }

    /// Pressing with 3 N, the vehicle yawed 0.05 rad from yaw_d: the contact's turning
    /// stiffness is S = F·l for the tip l ahead of the centre of mass, and the yaw setpoint
    /// leans against the deviation by S/K of it (K the flight controller's stiffness).
    /// With K = 0 the compensation is off and the setpoint is yaw_d.
    #[test]
    fn the_yaw_setpoint_leans_against_the_contact_moment() {
        let lean = |stiffness: f64| {
            let (mut agent, k0) = in_track();
            agent.cfg.position.yaw_stiffness_nm_per_rad = stiffness;
            let cfg = agent.cfg;
            let mut inp = input(&cfg, k0, 3.0, None);
            inp.state.world_from_body = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.05);
            let out = agent.update(&inp, 0.005);
            assert_eq!(out.telemetry.mode, Mode::Track);
            // The heading the setpoint was built from (horizontal, in the plane of body x
            // and z), exactly: the tilted frame's Euler yaw differs from it by the tilt.
            let (b1, b3) = (
                out.setpoint.world_from_body * Vector3::x(),
                out.setpoint.world_from_body * Vector3::z(),
            );
            let heading = b1 - b3 * (b1.z / b3.z);
            let sent = heading.y.atan2(heading.x);
            (sent - out.telemetry.yaw_d_rad, 0.05 - out.telemetry.yaw_d_rad)
        };
        let cfg = ControllerConfig::default();
        let k = cfg.position.yaw_stiffness_nm_per_rad;
        let l = cfg.arm.tip_in_body(&Vector2::zeros()).x;
        let (leaned, deviation) = lean(k);
        let expected = -3.0 * l / k * deviation;
        assert!(deviation > 0.04, "yaw_d stays near the board's normal: {deviation}");
        assert!(
            (leaned - expected).abs() < 2e-3,
            "lean {leaned} rad, expected {expected}"
        );
        let (off, _) = lean(0.0);
        assert!(off.abs() < 1e-3, "no compensation: {off}");
    }

    #[test]
    fn smoothstep_rises_from_rest_to_rest() {
        assert_eq!(smoothstep(-0.1, 0.5).0, [0.0; 5]);
        assert_eq!(smoothstep(0.5, 0.5).0, [1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(smoothstep(0.0, 0.0).0, [1.0, 0.0, 0.0, 0.0, 0.0]);
        let mid = smoothstep(0.25, 0.5);
        assert!((mid.value() - 0.5).abs() < 1e-12 && (mid.rate() - 3.75).abs() < 1e-12);
        // No step in ẅ at either end.
        assert!(smoothstep(1e-9, 0.5).0[2].abs() < 1e-6 && smoothstep(0.5 - 1e-9, 0.5).0[2].abs() < 1e-6);
        // Each entry is the derivative of the one before: central differences agree.
        let h = 1e-6;
        for t in [0.03, 0.2, 0.33, 0.47] {
            let (lo, hi, at) = (smoothstep(t - h, 0.5).0, smoothstep(t + h, 0.5).0, smoothstep(t, 0.5).0);
            for k in 0..4 {
                let fd = (hi[k] - lo[k]) / (2.0 * h);
                assert!(
                    (fd - at[k + 1]).abs() < 1e-5 * (1.0 + at[k + 1].abs()),
                    "t {t}, order {k}: {fd} against {}",
                    at[k + 1]
                );
            }
        }
    }

    /// The approach reference runs at the approach speed until it is within the touchdown
    /// zone of the expected contact depth, then at the touchdown speed.
    #[test]
    fn the_approach_slows_for_the_touchdown() {
        let cfg = ControllerConfig::default();
        let m = cfg.modes;
        assert!(m.touchdown_speed_mps < m.approach_speed_mps);
        let zone_edge = cfg.arm.l_cee() + m.touchdown_zone_m;
        let mut agent = ControlLoop::new(cfg).expect("valid");
        let (mut fast, mut slow, mut before) = (0, 0, f64::NAN);
        for k in 0..6000 {
            let t = agent
                .update(&input(&cfg, k, 0.0, (k == 1).then_some(ModeCommand::Align)), 0.005)
                .telemetry;
            let s_z_d_before = std::mem::replace(&mut before, t.s_z_d);
            if t.mode != Mode::Approach || !t.features_fresh || s_z_d_before.is_nan() {
                continue;
            }
            if s_z_d_before > zone_edge {
                assert_eq!(t.s_z_d_rate, -m.approach_speed_mps, "at s_z,d = {}", t.s_z_d);
                fast += 1;
            } else {
                assert_eq!(t.s_z_d_rate, -m.touchdown_speed_mps, "at s_z,d = {}", t.s_z_d);
                slow += 1;
            }
        }
        assert!(fast > 100 && slow > 100, "{fast} fast and {slow} slow approach ticks");
    }

    fn finite(out: &LoopOutput) -> bool {
        out.setpoint.world_from_body.coords.iter().all(|x| x.is_finite())
            && out.setpoint.thrust.is_finite()
            && out.joint_target_rad.iter().all(|x| x.is_finite())
            && out.telemetry.p_d_m.iter().all(|x| x.is_finite())
    }

    /// Given a reference, the loop flies it for as long as it comes (the track's end is the
    /// supervisor's); a non-finite or out-of-range one is counted and the last good one
    /// flown.
    #[test]
    fn the_reference_is_flown_and_a_bad_one_replaced() {
        let (mut agent, k0) = in_track();
        let cfg = *agent.config();
        let live = |f: f64| Jet([f, 0.1, 0.0, 0.0, 0.0]);
        let mut k = k0;
        // 35 s: still tracking the reference.
        for _ in 0..7000 {
            let mut i = input(&cfg, k, 1.0, None);
            i.force_ref = live(1.25);
            let out = agent.update(&i, 0.005);
            assert_eq!(out.telemetry.mode, Mode::Track, "at tick {k}");
            assert_eq!((out.telemetry.f_d_n, out.telemetry.f_d_rate_nps), (1.25, 0.1));
            k += 1;
        }
        let mut i = input(&cfg, k, 1.0, None);
        i.force_ref = live(1.25);
        let before = agent.update(&i, 0.005).telemetry.inputs_rejected;
        for bad in [f64::NAN, -0.5, cfg.modes.force_limit_n + 1.0] {
            k += 1;
            let mut i = input(&cfg, k, 1.0, None);
            i.force_ref = live(bad);
            let out = agent.update(&i, 0.005);
            assert_eq!(out.telemetry.f_d_n, 1.25, "{bad} replaced by the last good reference");
        }
        let mut i = input(&cfg, k + 1, 1.0, None);
        i.force_ref = live(1.25);
        let out = agent.update(&i, 0.005);
        assert_eq!(out.telemetry.inputs_rejected - before, 3);
        assert_eq!(out.telemetry.mode, Mode::Track);
    }

    /// Given a NaN force for a few ticks, when the loop runs on, then the bad samples are
    /// counted, never integrated, and the filter keeps working on the next good ones.
    #[test]
    fn a_nan_force_is_counted_and_not_used() {
        let (mut agent, k0) = in_track();
        let cfg = *agent.config();
        for k in k0..k0 + 5 {
            let out = agent.update(&input(&cfg, k, f64::NAN, None), 0.005);
            assert!(finite(&out), "{out:?}");
            assert_eq!(out.telemetry.mode, Mode::Track);
        }
        let out = agent.update(&input(&cfg, k0 + 5, 1.0, None), 0.005);
        assert_eq!(out.telemetry.inputs_rejected, 5);
        assert!(finite(&out) && out.telemetry.s_z_d.is_finite() && out.telemetry.z_f.is_some_and(f64::is_finite));
    }

    /// Given a force sensor that keeps returning NaN in track, then after the input timeout
    /// the loop retreats with a sensor fault.
    #[test]
    fn a_dead_force_sensor_is_a_fault() {
        let (mut agent, k0) = in_track();
        let cfg = *agent.config();
        let mut fault = None;
        for k in k0..k0 + 100 {
            let out = agent.update(&input(&cfg, k, f64::NAN, None), 0.005);
            if let Some(t) = out.events.transition {
                fault = Some((k - k0, t));
                break;
            }
        }
        let (ticks, t) = fault.expect("a transition");
        assert_eq!(
            (t.from, t.to, t.reason),
            (Mode::Track, Mode::Retreat, TransitionReason::SensorFault)
        );
        // `ticks` bad samples before this one: the fault comes once they span the timeout.
        let after_s = f64::from(ticks + 1) * 0.005;
        assert!(
            after_s >= cfg.modes.input_timeout_s - 1e-9 && after_s < cfg.modes.input_timeout_s + 0.02,
            "{after_s}"
        );
    }

    /// Before any usable state estimate the loop holds level at hover thrust and does not
    /// initialize its setpoint from garbage.
    #[test]
    fn no_state_estimate_yet_means_a_level_hover_command() {
        let cfg = ControllerConfig::default();
        let mut agent = ControlLoop::new(cfg).expect("valid");
        let mut bad = input(&cfg, 0, 0.0, None);
        bad.state.position_m.x = f64::NAN;
        let out = agent.update(&bad, 0.005);
        assert_eq!(out.setpoint.world_from_body, UnitQuaternion::identity());
        assert!((out.setpoint.thrust - 2.8 * aerotouch_model::GRAVITY_MPS2 / 60.0).abs() < 1e-12);
        assert_eq!(out.telemetry.inputs_rejected, 1);
        // The first good estimate initializes the setpoint where the vehicle is.
        let out = agent.update(&input(&cfg, 1, 0.0, None), 0.005);
        assert_eq!(Vector3::from(out.telemetry.p_d_m), hover_state().position_m);
    }

    /// Unusable time steps are counted and integrate nothing absurd.
    #[test]
    fn bad_time_steps_are_cut_and_counted() {
        let cfg = ControllerConfig::default();
        let mut agent = ControlLoop::new(cfg).expect("valid");
        for (k, dt) in [(0, 0.005), (1, f64::NAN), (2, -1.0), (3, 5.0), (4, f64::INFINITY)] {
            let out = agent.update(&input(&cfg, k, 0.0, None), dt);
            assert!(finite(&out));
        }
        let out = agent.update(&input(&cfg, 5, 0.0, None), 0.005);
        assert_eq!(out.telemetry.inputs_rejected, 4);
        assert!((Vector3::from(out.telemetry.p_d_m) - hover_state().position_m).norm() < 1e-9);
    }

    /// Given a state estimate that goes bad in track, then for up to the input timeout the
    /// last command is held and a command is refused; after it the loop levels at hover
    /// thrust and retreats with a sensor fault; once the estimate returns it restarts from
    /// where the vehicle is.
    #[test]
    fn a_lost_state_estimate_holds_then_levels_then_restarts() {
        let (mut agent, k0) = in_track();
        let cfg = *agent.config();
        let before = agent.update(&input(&cfg, k0, 1.0, None), 0.005);
        let mut bad = input(&cfg, k0 + 1, 1.0, Some(ModeCommand::Align));
        bad.state.velocity_mps.z = f64::NAN;
        let held = agent.update(&bad, 0.005);
        assert_eq!(held.setpoint, before.setpoint);
        assert_eq!(held.joint_target_rad, before.joint_target_rad);
        assert_eq!(held.events.rejected, Some(Rejection::SensorFault));
        assert_eq!(held.telemetry.mode, Mode::Track);
        let mut transition = None;
        for k in k0 + 2..k0 + 60 {
            bad.time_s = f64::from(k) * 0.005;
            bad.command = None;
            let out = agent.update(&bad, 0.005);
            transition = transition.or(out.events.transition);
            if out.telemetry.sensor_fault {
                assert_eq!(out.setpoint.world_from_body, UnitQuaternion::identity());
            }
        }
        let t = transition.expect("a sensor-fault transition");
        assert_eq!(
            (t.from, t.to, t.reason),
            (Mode::Track, Mode::Retreat, TransitionReason::SensorFault)
        );
        let mut moved = hover_state();
        moved.position_m.x += 0.3;
        let mut good = input(&cfg, k0 + 60, 0.0, None);
        good.state = moved;
        let out = agent.update(&good, 0.005);
        assert!(!out.telemetry.sensor_fault && finite(&out));
        assert!(
            (Vector3::from(out.telemetry.p_d_m) - moved.position_m).norm() < 0.01,
            "{:?}",
            out.telemetry.p_d_m
        );
    }

    /// Frames stamped in the future or with a non-finite time are dropped and counted; a
    /// non-finite yaw-rate command is replaced by zero.
    #[test]
    fn impossible_frames_and_yaw_commands_are_rejected() {
        let cfg = ControllerConfig::default();
        let mut agent = ControlLoop::new(cfg).expect("valid");
        let mut i = input(&cfg, 0, 0.0, None);
        for t in [f64::NAN, 1.0] {
            i.frame = Some(PointObservation {
                capture_time_s: t,
                points_px: Some(view(&cfg, cfg.modes.standoff_m)),
            });
            let out = agent.update(&i, 0.005);
            assert!(!out.telemetry.features_fresh);
        }
        i.frame = None;
        i.yaw_rate_cmd_radps = f64::INFINITY;
        let out = agent.update(&i, 0.005);
        assert!(finite(&out) && out.telemetry.yaw_d_rad.is_finite());
        assert_eq!((out.telemetry.frames_invalid, out.telemetry.inputs_rejected), (2, 1));
    }
}
