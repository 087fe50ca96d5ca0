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
//! comes from the operator (or from eq. 13 with [`YawSource::Ibvs`]), p_Ib,d integrates
//! ṗ_Ib,d. Eq. 13 is evaluated with the measured φ̇ and joint angles and the joint rates
//! actually commanded (θ̇1 = −φ̇1, θ̇_d2).

use crate::config::{ConfigError, ControllerConfig, YawSource};
use crate::features::{FeatureError, FeatureSet};
use crate::filter::{DirtyDerivative, FilterInput, ImpedanceFilter};
use crate::geometry::{euler_from_rotation, euler_rates};
use crate::ibvs::{Ibvs, IbvsReference};
use crate::kinematics::{body_velocity, solve_rates};
use crate::modes::{ModeInputs, ModeMachine, Rejection, Transition};
use crate::position::{AttitudeSetpoint, PositionController, PositionInput};
use aerotouch_proto::{ForceProfile, Mode, ModeCommand, ProfileError, TransitionReason};
use nalgebra::{UnitQuaternion, Vector2, Vector3};

/// The vehicle's state estimate (motion capture / EKF), world ENU, body FLU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    pub position_m: Vector3<f64>,
    pub velocity_mps: Vector3<f64>,
    pub world_from_body: UnitQuaternion<f64>,
    pub body_rate_radps: Vector3<f64>,
}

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
    /// A camera frame that arrived since the last tick.
    pub frame: Option<PointObservation>,
    pub command: Option<ModeCommand>,
    /// The operator's yaw-rate command, rad/s.
    pub yaw_rate_cmd_radps: f64,
}

/// Why the latest frame gave no features.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FeatureIssue {
    /// Fewer than four points visible.
    NotVisible,
    /// Four points that do not make a valid quadrilateral.
    Invalid(FeatureError),
}

/// Everything the loop did this tick, for logs, traces and the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Telemetry {
    pub time_s: f64,
    pub mode: Mode,
    pub transition: Option<Transition>,
    pub rejected: Option<Rejection>,
    /// First-contact time of the current track, s.
    pub t0_s: Option<f64>,
    pub force_n: f64,
    pub force_rate_nps: f64,
    /// f_d and ḟ_d (zero outside track).
    pub f_d_n: f64,
    pub f_d_rate_nps: f64,
    /// ẑ_f in track.
    pub z_f: Option<f64>,
    /// s_z from the latest features.
    pub s_z: Option<f64>,
    pub s_z_d: f64,
    pub s_z_d_rate: f64,
    pub e_s_t: Option<Vector3<f64>>,
    pub e_s_r: Option<Vector3<f64>>,
    pub features_fresh: bool,
    pub feature_issue: Option<FeatureIssue>,
    pub in_contact: bool,
    pub detached: bool,
    pub blind_retreat: bool,
    pub ibvs_singular: bool,
    /// φ2 + θ2: converges to the surface tilt when aligned (paper Fig. 8a).
    pub tool_pitch_rad: f64,
    pub p_d_m: Vector3<f64>,
    pub v_d_mps: Vector3<f64>,
    pub yaw_d_rad: f64,
    pub accel_cmd_mps2: Vector3<f64>,
    pub disturbance_mps2: Vector3<f64>,
    /// The s_t scale C in use (provisional before first contact).
    pub c_scale: f64,
    pub frames_invalid: u64,
    pub commands_rejected: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopOutput {
    pub setpoint: AttitudeSetpoint,
    pub joint_target_rad: Vector2<f64>,
    pub telemetry: Telemetry,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LoopError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("force profile: {0}")]
    Profile(#[from] ProfileError),
}

#[derive(Debug, Clone, Copy)]
struct BlindRetreat {
    direction_world: Vector3<f64>,
    travelled_m: f64,
}

/// The onboard control loop.
#[derive(Debug, Clone)]
pub struct ControlLoop {
    cfg: ControllerConfig,
    profile: ForceProfile,
    modes: ModeMachine,
    ibvs: Ibvs,
    position: PositionController,
    force_rate: DirtyDerivative,
    filter: Option<ImpedanceFilter>,
    features: Option<(FeatureSet, f64)>,
    c_scale: f64,
    s_t_des: Vector3<f64>,
    setpoint: Option<Setpoints>,
    t0_s: Option<f64>,
    blind: Option<BlindRetreat>,
    frames_invalid: u64,
    commands_rejected: u64,
    surface: SurfaceMemory,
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

/// The integrated references p_Ib,d, φ_d3 and θ_d2.
#[derive(Debug, Clone, Copy)]
struct Setpoints {
    p_d: Vector3<f64>,
    yaw_d: f64,
    theta2_d: f64,
}

impl ControlLoop {
    /// Validates the configuration and the profile (force range up to the force limit,
    /// Theorem 1's z_f,d > 0 with this λ1, ends flat).
    pub fn new(cfg: ControllerConfig, profile: ForceProfile) -> Result<Self, LoopError> {
        cfg.validate()?;
        profile.validate(0.0, cfg.modes.force_limit_n, cfg.gains.lambda1)?;
        Ok(ControlLoop {
            modes: ModeMachine::new(cfg.mode_params()),
            ibvs: Ibvs::new(),
            position: PositionController::new(cfg.position_gains()),
            force_rate: DirtyDerivative::new(cfg.filter.force_rate_tau_s),
            filter: None,
            features: None,
            c_scale: cfg.target.marker_diagonal_m,
            s_t_des: Self::align_reference(&cfg),
            setpoint: None,
            t0_s: None,
            blind: None,
            frames_invalid: 0,
            commands_rejected: 0,
            surface: SurfaceMemory::Clear,
            profile,
            cfg,
        })
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    pub fn mode(&self) -> Mode {
        self.modes.mode()
    }

    fn align_reference(cfg: &ControllerConfig) -> Vector3<f64> {
        let c = cfg.target.centroid_desired_m;
        Vector3::new(c[0], c[1], cfg.modes.standoff_m)
    }

    /// One control tick of `dt` seconds.
    pub fn update(&mut self, input: &LoopInput, dt: f64) -> LoopOutput {
        let cfg = self.cfg;
        let r_ib = input.state.world_from_body.to_rotation_matrix().into_inner();
        let euler = euler_from_rotation(&r_ib);
        let euler_rate = euler_rates(&euler, &input.state.body_rate_radps).unwrap_or_else(Vector3::zeros);
        let theta = input.joint_angles_rad;
        let mut sp = *self.setpoint.get_or_insert(Setpoints {
            p_d: input.state.position_m,
            yaw_d: euler.z,
            theta2_d: theta.y,
        });

        // Features of a new frame replace the held ones only when valid.
        let mut feature_issue = None;
        if let Some(obs) = &input.frame {
            match obs.points_px {
                None => feature_issue = Some(FeatureIssue::NotVisible),
                Some(px) => match FeatureSet::new(&px.map(|p| cfg.camera.normalize(&p))) {
                    Ok(fs) => self.features = Some((fs, obs.capture_time_s)),
                    Err(e) => {
                        self.frames_invalid += 1;
                        feature_issue = Some(FeatureIssue::Invalid(e));
                    }
                },
            }
        }
        let fresh = self
            .features
            .is_some_and(|(_, t)| input.time_s - t <= cfg.modes.feature_timeout_s);
        let current = self.features.map(|(fs, _)| fs);
        let force_rate = self.force_rate.update(input.force_n, dt);

        // Mode machine.
        let mode = self.modes.mode();
        let s_r_des = Vector3::from(cfg.target.s_r_desired);
        let aligned = mode == Mode::Align
            && current.is_some_and(|fs| {
                (s_r_des - fs.s_r).amax() < cfg.modes.aligned_rot_tol_rad
                    && (self.s_t_des - fs.s_t(self.c_scale)).amax() < cfg.modes.aligned_trans_tol_m
            });
        let s_z_now = current.map(|fs| fs.s_t(self.c_scale).z);
        let retreat_done = mode == Mode::Retreat
            && match self.blind {
                Some(b) => b.travelled_m >= cfg.modes.blind_retreat_m,
                None => fresh && s_z_now.is_some_and(|s| s >= cfg.modes.standoff_m - 0.01),
            };
        let step = self.modes.update(
            &ModeInputs {
                command: input.command,
                features_fresh: fresh,
                aligned,
                force_n: input.force_n,
                profile_done: self
                    .t0_s
                    .is_some_and(|t0| input.time_s - t0 >= self.profile.duration_s()),
                retreat_done,
                approach_exhausted: mode == Mode::Approach
                    && self.s_t_des.z < cfg.arm.l_cee() - cfg.modes.approach_overtravel_m,
            },
            dt,
        );
        if step.rejected.is_some() {
            self.commands_rejected += 1;
        }
        if let Some(t) = step.transition {
            self.setpoint = Some(sp);
            self.enter(&t, input, current, fresh, force_rate, &r_ib, &theta);
            sp = self.setpoint.unwrap_or(sp);
        }
        // The tool left the surface (a detachment in track, or a retreat): once that lasts,
        // the contact reaction is no longer there to compensate.
        self.surface = match (step.in_contact, self.surface) {
            (true, _) => SurfaceMemory::Touching,
            (false, SurfaceMemory::Touching) => SurfaceMemory::Left { for_s: 0.0 },
            (false, SurfaceMemory::Left { for_s }) if for_s + dt >= FORGET_CONTACT_AFTER_S => {
                let known = self.known_force(step.mode, input.force_n, &r_ib, &theta);
                self.position
                    .forget_horizontal_disturbance(&input.state.position_m, &known);
                SurfaceMemory::Clear
            }
            (false, SurfaceMemory::Left { for_s }) => SurfaceMemory::Left { for_s: for_s + dt },
            (false, SurfaceMemory::Clear) => SurfaceMemory::Clear,
        };
        if step.mode == Mode::Retreat && !fresh && self.blind.is_none() {
            self.blind = Some(self.blind_retreat(&r_ib, &theta));
        }

        // The force reference (track only).
        let jet = match (step.mode, self.t0_s) {
            (Mode::Track, Some(t0)) => Some(self.profile.eval(input.time_s - t0)),
            _ => None,
        };

        // References, IBVS and inverse kinematics.
        let mut v_world = Vector3::zeros();
        let mut yaw_rate = match cfg.yaw {
            YawSource::Operator => input.yaw_rate_cmd_radps,
            YawSource::Ibvs => 0.0,
        };
        let mut s_z_d_rate = 0.0;
        let mut z_f = None;
        let mut ibvs_out = None;
        match (step.mode, self.blind.as_mut(), current) {
            (Mode::Retreat, Some(b), _) => {
                v_world = b.direction_world * cfg.modes.retreat_speed_mps;
                b.travelled_m += cfg.modes.retreat_speed_mps * dt;
                // Keep the tool's pitch in the world while the vehicle levels out (θ1 = −φ1
                // does the same for roll): the tip backs off along its axis instead of
                // scraping over the surface.
                sp.theta2_d -= euler_rate.y * dt;
            }
            (Mode::Align | Mode::Approach | Mode::Track | Mode::Retreat, None, Some(fs)) if fresh => {
                let s_z = fs.s_t(self.c_scale).z;
                let (s_z_d, rate) = match step.mode {
                    Mode::Approach => (
                        self.s_t_des.z - cfg.modes.approach_speed_mps * dt,
                        -cfg.modes.approach_speed_mps,
                    ),
                    Mode::Track => match (self.filter.as_mut(), jet) {
                        (Some(filter), Some(j)) => {
                            let out = filter.update(
                                &FilterInput {
                                    force_n: input.force_n,
                                    force_rate_est_nps: force_rate,
                                    desired_n: j.value(),
                                    desired_rate_nps: j.rate(),
                                    s_z,
                                },
                                dt,
                            );
                            z_f = Some(out.z_f);
                            (out.s_d, out.s_d_rate)
                        }
                        _ => (self.s_t_des.z, 0.0),
                    },
                    Mode::Retreat if self.s_t_des.z < cfg.modes.standoff_m => (
                        (self.s_t_des.z + cfg.modes.retreat_speed_mps * dt).min(cfg.modes.standoff_m),
                        cfg.modes.retreat_speed_mps,
                    ),
                    _ => (self.s_t_des.z, 0.0),
                };
                self.s_t_des.z = s_z_d;
                s_z_d_rate = rate;
                let reference = IbvsReference {
                    s_r: s_r_des,
                    s_r_rate: Vector3::zeros(),
                    s_t: self.s_t_des,
                    s_t_rate: Vector3::new(0.0, 0.0, rate),
                };
                let gains = if step.mode == Mode::Track {
                    cfg.ibvs_gains()
                } else {
                    cfg.free_flight_ibvs_gains()
                };
                let out = self.ibvs.update(&fs, self.c_scale, &reference, &gains);
                let linear = cap_norm(out.linear_mps, cfg.ibvs.max_linear_mps);
                let angular = cap_norm(out.angular_radps, cfg.ibvs.max_angular_radps);
                let roll_pitch_rate = Vector2::new(euler_rate.x, euler_rate.y);
                let (yaw_rate_ik, theta_rate) = solve_rates(&cfg.arm, &euler, &roll_pitch_rate, &theta, &angular)
                    .unwrap_or((0.0, Vector2::zeros()));
                if cfg.yaw == YawSource::Ibvs {
                    yaw_rate = yaw_rate_ik;
                }
                let applied_theta_rate = Vector2::new(-euler_rate.x, theta_rate.y);
                let applied_euler_rate = Vector3::new(euler_rate.x, euler_rate.y, yaw_rate);
                v_world = body_velocity(
                    &cfg.arm,
                    &r_ib,
                    &euler,
                    &applied_euler_rate,
                    &theta,
                    &applied_theta_rate,
                    &linear,
                );
                sp.theta2_d += theta_rate.y * dt;
                ibvs_out = Some(out);
            }
            _ => {}
        }
        sp.yaw_d += yaw_rate * dt;
        let pitch_limits = cfg.joints.pitch_deg.map(f64::to_radians);
        sp.theta2_d = sp.theta2_d.clamp(pitch_limits[0], pitch_limits[1]);

        // Integrate the position setpoint, leashed to the vehicle.
        let v_world = cap_norm(v_world, cfg.position.max_speed_mps);
        sp.p_d += v_world * dt;
        let lag = sp.p_d - input.state.position_m;
        if lag.norm() > cfg.position.max_position_error_m {
            sp.p_d = input.state.position_m + lag * (cfg.position.max_position_error_m / lag.norm());
        }
        // In track the observer compensates the contact reaction (that is what makes the
        // vehicle a stiff position source at low frequency); in every other mode the
        // measured reaction is a known force, so a touch is yielded to, not fought.
        let known_force_n = self.known_force(step.mode, input.force_n, &r_ib, &theta);
        let pos = self.position.update(
            &PositionInput {
                p_d: sp.p_d,
                v_d: v_world,
                a_d: Vector3::zeros(),
                yaw_d: sp.yaw_d,
                p: input.state.position_m,
                v: input.state.velocity_mps,
                known_force_n,
            },
            dt,
        );
        self.setpoint = Some(sp);
        let roll_limits = cfg.joints.roll_deg.map(f64::to_radians);
        let joint_target = Vector2::new((-euler.x).clamp(roll_limits[0], roll_limits[1]), sp.theta2_d);

        LoopOutput {
            setpoint: pos.setpoint,
            joint_target_rad: joint_target,
            telemetry: Telemetry {
                time_s: input.time_s,
                mode: step.mode,
                transition: step.transition,
                rejected: step.rejected,
                t0_s: self.t0_s,
                force_n: input.force_n,
                force_rate_nps: force_rate,
                f_d_n: jet.map_or(0.0, |j| j.value()),
                f_d_rate_nps: jet.map_or(0.0, |j| j.rate()),
                z_f,
                s_z: current.map(|fs| fs.s_t(self.c_scale).z),
                s_z_d: self.s_t_des.z,
                s_z_d_rate,
                e_s_t: ibvs_out.map(|o| o.e_s_t),
                e_s_r: ibvs_out.map(|o| o.e_s_r),
                features_fresh: fresh,
                feature_issue,
                in_contact: step.in_contact,
                detached: step.detached,
                blind_retreat: self.blind.is_some(),
                ibvs_singular: ibvs_out.is_some_and(|o| o.singular),
                tool_pitch_rad: euler.y + theta.y,
                p_d_m: sp.p_d,
                v_d_mps: v_world,
                yaw_d_rad: sp.yaw_d,
                accel_cmd_mps2: pos.accel_cmd_mps2,
                disturbance_mps2: pos.disturbance_mps2,
                c_scale: self.c_scale,
                frames_invalid: self.frames_invalid,
                commands_rejected: self.commands_rejected,
            },
        }
    }

    /// Entry actions of a transition.
    #[allow(clippy::too_many_arguments)]
    fn enter(
        &mut self,
        t: &Transition,
        input: &LoopInput,
        current: Option<FeatureSet>,
        fresh: bool,
        force_rate: f64,
        r_ib: &nalgebra::Matrix3<f64>,
        theta: &Vector2<f64>,
    ) {
        let cfg = self.cfg;
        match t.to {
            Mode::Align => {
                // C is provisional again until the next first contact.
                self.ibvs.reset();
                self.c_scale = cfg.target.marker_diagonal_m;
                self.s_t_des = Self::align_reference(&cfg);
                self.t0_s = None;
            }
            Mode::Approach => {}
            Mode::Track => {
                // t0: latch C so that s_z(t0) = l_cee, re-initialize s_t,d from the new
                // s_t, start the filter with s_z,d(t0) = s_z(t0).
                if let Some(fs) = current {
                    self.c_scale = fs.scale_for_depth(cfg.arm.l_cee());
                    self.s_t_des = fs.s_t(self.c_scale);
                }
                self.t0_s = Some(input.time_s);
                let start = self.profile.eval(0.0);
                self.filter = Some(ImpedanceFilter::start(
                    cfg.filter_params(),
                    &FilterInput {
                        force_n: input.force_n,
                        force_rate_est_nps: force_rate,
                        desired_n: start.value(),
                        desired_rate_nps: start.rate(),
                        s_z: self.s_t_des.z,
                    },
                ));
            }
            Mode::Retreat => {
                // Start backing off from where the vehicle is, not from a setpoint wound
                // into the surface, and stop compensating the contact reaction we are
                // leaving (the observer would otherwise hold the tool on the surface).
                self.reset_position_setpoint(input);
                let known = self.known_force(Mode::Retreat, input.force_n, r_ib, theta);
                self.position
                    .forget_horizontal_disturbance(&input.state.position_m, &known);
                self.filter = None;
                if let Some(fs) = current {
                    self.s_t_des.z = fs.s_t(self.c_scale).z;
                }
                self.blind = (!fresh).then(|| self.blind_retreat(r_ib, theta));
            }
            Mode::Hover => {
                self.reset_position_setpoint(input);
                self.filter = None;
                self.blind = None;
            }
        }
        if t.reason == TransitionReason::RetreatDone {
            self.blind = None;
        }
    }

    /// The contact reaction as a known force for the position observer: zero in track
    /// (where the observer compensates it), the measured reaction along −tool axis
    /// otherwise.
    fn known_force(
        &self,
        mode: Mode,
        force_n: f64,
        r_ib: &nalgebra::Matrix3<f64>,
        theta: &Vector2<f64>,
    ) -> Vector3<f64> {
        if mode == Mode::Track {
            return Vector3::zeros();
        }
        let (r_bc, _) = self.cfg.arm.camera_in_body(theta);
        -(r_ib * r_bc * Vector3::z()) * force_n
    }

    fn reset_position_setpoint(&mut self, input: &LoopInput) {
        if let Some(sp) = self.setpoint.as_mut() {
            sp.p_d = input.state.position_m;
        }
    }

    /// Back off along the optical axis as it points now.
    fn blind_retreat(&self, r_ib: &nalgebra::Matrix3<f64>, theta: &Vector2<f64>) -> BlindRetreat {
        let (r_bc, _) = self.cfg.arm.camera_in_body(theta);
        BlindRetreat {
            direction_world: -(r_ib * r_bc * Vector3::z()),
            travelled_m: 0.0,
        }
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
