//! aerotouch-viz: the Rerun recording of a flight, the same from the live ground station
//! and from the lockstep runner.
//!
//! What it logs, on the `time` timeline (the vehicle's clock: Unix time live, seconds from
//! the start in lockstep):
//! - `plots/force/{f,f_d}`, `plots/depth/{s_z,s_z_d}`, `plots/error/e_s_t/{x,y,z}`,
//!   `plots/error/e_s_r/{x,y,z}`, `plots/tool_pitch_deg` (φ2 + θ2) and `plots/mode` (the
//!   mode's index, 0 hover … 4 retreat), at most [`Throttle::SERIES_HZ`] per second;
//!   `events` (mode changes, as text).
//! - `world/vehicle` (pose), its `body`, `arm`, `tool`, `force` (the contact force on the
//!   tool, red, 5 cm/N) and `f_d` (the desired one, green), `world/vehicle/camera` (a pinhole:
//!   the frustum) with the `surface` patch it sees, and `world/setpoint`, at most
//!   [`Throttle::SCENE_HZ`] per second.
//! - `world/vehicle/camera/image` (the camera, halved, at most [`Throttle::IMAGE_HZ`] per
//!   second) with `points` (detected, yellow) and `desired` (cyan) over it, and the
//!   `surface` patch they lie on, at most [`Throttle::FEATURES_HZ`] per second.
//!
//! Throttling bounds the data rate (about 0.1 MB/s of scalars and poses, 90 KB/s of
//! image); the viewer spawned by [`Sink::Spawn`] drops its oldest data past its memory
//! limit. The 2-D and 3-D views' updates cost the viewer far more memory than their data
//! (README, "The operator's views"), so they are the slowest.

pub mod scene;

use aerotouch_proto::message::{ControlTelemetry, FeaturesTelemetry, StateTelemetry};
use aerotouch_proto::Mode;
use anyhow::{anyhow, bail, Context, Result};
use nalgebra::{UnitQuaternion, Vector3};
use rerun::RecordingStream;
use scene::Geometry;
use std::path::PathBuf;

/// Where the recording goes: `--rerun spawn|off|save:PATH|connect:URL`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Sink {
    Off,
    /// Start a viewer (the `rerun` program on PATH, PyPI's rerun-sdk) and stream to it.
    Spawn,
    /// Write an .rrd file (`rerun FILE` opens it).
    Save(PathBuf),
    /// Stream to a running viewer or server (`rerun+http://127.0.0.1:9876/proxy`).
    Connect(String),
}

impl std::str::FromStr for Sink {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.split_once(':') {
            None if s == "off" => Ok(Sink::Off),
            None if s == "spawn" => Ok(Sink::Spawn),
            None if s == "connect" => Ok(Sink::Connect(DEFAULT_URL.into())),
            Some(("save", path)) if !path.is_empty() => Ok(Sink::Save(PathBuf::from(path))),
            Some(("connect", url)) if url.starts_with("rerun") => Ok(Sink::Connect(url.into())),
            _ => Err(format!(
                "`{s}`: one of off, spawn, save:PATH, connect[:URL] (a URL like {DEFAULT_URL})"
            )),
        }
    }
}

/// A viewer's default gRPC address.
pub const DEFAULT_URL: &str = "rerun+http://127.0.0.1:9876/proxy";

impl Sink {
    /// Opens the recording (`None` for [`Sink::Off`]). `memory_limit` caps a spawned
    /// viewer (`"1GB"`, `"25%"`); the viewer drops its oldest data past it.
    pub fn open(
        &self,
        application: &'static str,
        recording: &str,
        memory_limit: &str,
    ) -> Result<Option<RecordingStream>> {
        self.open_for(application, recording, memory_limit, &[])
    }

    /// [`Sink::open`] for a recording of several vehicles, each logged under its name
    /// ([`Recorder::under`]): the layout has a tab per vehicle. None or one: the plain one.
    pub fn open_for(
        &self,
        application: &'static str,
        recording: &str,
        memory_limit: &str,
        vehicles: &[String],
    ) -> Result<Option<RecordingStream>> {
        let layout = match vehicles {
            [] | [_] => blueprint(),
            several => fleet_blueprint(several),
        };
        let builder = rerun::RecordingStreamBuilder::new(application)
            .recording_name(recording)
            .with_blueprint(layout);
        let rec = match self {
            Sink::Off => return Ok(None),
            Sink::Spawn => {
                let opts = rerun::SpawnOptions {
                    memory_limit: memory_limit.to_string(),
                    ..Default::default()
                };
                builder.spawn_opts(&opts).map_err(|e| {
                    anyhow!(
                        "could not start the Rerun viewer ({e}); install it with `pip install rerun-sdk==0.36.3`, or use --rerun save:FILE.rrd or --rerun off"
                    )
                })?
            }
            Sink::Save(path) => builder
                .save(path)
                .with_context(|| format!("cannot write the Rerun recording {}", path.display()))?,
            Sink::Connect(url) => builder
                .connect_grpc_opts(url.clone())
                .with_context(|| format!("cannot connect to Rerun at {url}"))?,
        };
        Ok(Some(rec))
    }
}

/// The layout the recording opens with: the camera and the 3-D scene on the left, the
/// time series on the right, the event log under them.
pub fn blueprint() -> rerun::blueprint::Blueprint {
    rerun::blueprint::Blueprint::new(vehicle_layout(""))
}

/// A tab per vehicle, each [`blueprint`]'s layout under the vehicle's name.
pub fn fleet_blueprint(vehicles: &[String]) -> rerun::blueprint::Blueprint {
    let tabs = vehicles
        .iter()
        .map(|v| rerun::blueprint::ContainerLike::from(vehicle_layout(&format!("{v}/")).with_name(v.clone())));
    rerun::blueprint::Blueprint::new(rerun::blueprint::Tabs::new(tabs))
}

/// One vehicle's views, its entities under `prefix` ("" or `name/`).
fn vehicle_layout(prefix: &str) -> rerun::blueprint::Horizontal {
    use rerun::blueprint::{Horizontal, Spatial2DView, Spatial3DView, TextLogView, TimeSeriesView, Vertical};
    let at = |path: &str| format!("{prefix}{path}");
    let left = Vertical::new([
        Spatial2DView::new("camera")
            .with_origin(at("world/vehicle/camera"))
            .into(),
        Spatial3DView::new("scene").with_origin(at("world")).into(),
    ]);
    let right = Vertical::new([
        TimeSeriesView::new("force f, f_d (N)")
            .with_origin(at("plots/force"))
            .into(),
        TimeSeriesView::new("depth s_z, s_z,d")
            .with_origin(at("plots/depth"))
            .into(),
        TimeSeriesView::new("feature errors e_s,t, e_s,r")
            .with_origin(at("plots/error"))
            .into(),
        TimeSeriesView::new("tool pitch φ2+θ2 (°), mode")
            .with_contents([at("plots/tool_pitch_deg"), at("plots/mode")])
            .into(),
        TimeSeriesView::new("haptic: handle (mm), f_d asked, reflected, felt (N), W (mJ)")
            .with_origin(at("plots/haptic"))
            .into(),
        TextLogView::new("events").with_origin(at("events")).into(),
    ])
    .with_row_shares([1.0, 1.0, 1.0, 1.0, 1.0, 0.6]);
    Horizontal::new([left.into(), right.into()]).with_column_shares([1.0, 1.0])
}

/// One sample of a haptic device's loop on the ground (`aerotouch-ground haptic`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HapticSample {
    /// Unix s (or the simulation's s).
    pub time_s: f64,
    /// The handle's displacement along the tool axis from where it engaged, m.
    pub displacement_m: f64,
    /// The f_d the handle asks for, N (None: not engaged).
    pub f_d_target_n: Option<f64>,
    /// The force reflected (the scaled contact force, or the virtual spring) and what the
    /// hand feels with the passivity controller's damping, N.
    pub reflected_n: f64,
    pub rendered_n: f64,
    /// The passivity observer's W, J.
    pub observed_j: f64,
}

/// What one telemetry sample shows: the loop's record, and the vehicle's pose (the live
/// agent's estimate from its [`StateTelemetry`], or a lockstep run's truth).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct State {
    pub control: ControlTelemetry,
    pub pose: Pose,
}

/// Where the vehicle and its arm are; each part null while unknown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub position_m: Option<[f64; 3]>,
    pub attitude_wxyz: Option<[f64; 4]>,
    pub joints_rad: Option<[f64; 2]>,
}

impl From<&StateTelemetry> for State {
    fn from(s: &StateTelemetry) -> Self {
        State {
            control: s.control,
            pose: Pose {
                position_m: s.position_m,
                attitude_wxyz: s.attitude_wxyz,
                joints_rad: s.joints_rad,
            },
        }
    }
}

/// At most one event per `1/hz` seconds of the recording's time, on a fixed grid so that
/// jittery input still comes out at the rate (time going backwards, a restarted agent,
/// starts it over).
#[derive(Debug, Clone, Copy)]
pub struct Throttle {
    every_s: f64,
    /// When the next event is due, and the last one's time.
    due_s: Option<(f64, f64)>,
}

impl Throttle {
    pub const SERIES_HZ: f64 = 25.0;
    pub const SCENE_HZ: f64 = 10.0;
    pub const FEATURES_HZ: f64 = 10.0;
    pub const IMAGE_HZ: f64 = 1.0;
    pub const HAPTIC_HZ: f64 = 50.0;

    pub fn new(hz: f64) -> Self {
        Throttle {
            every_s: 1.0 / hz,
            due_s: None,
        }
    }

    pub fn ready(&mut self, t_s: f64) -> bool {
        match self.due_s {
            Some((due, last)) if t_s >= last && t_s < due - 1e-9 => false,
            Some((due, last)) if t_s >= last && t_s < due + self.every_s => {
                self.due_s = Some((due + self.every_s, t_s));
                true
            }
            // The first, after a gap, or after time went back.
            _ => {
                self.due_s = Some((t_s + self.every_s, t_s));
                true
            }
        }
    }
}

/// Counts of what was logged.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Logged {
    pub series: u64,
    pub scenes: u64,
    pub images: u64,
    pub features: u64,
    pub errors: u64,
}

/// What the recording's `time` is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clock {
    /// Unix time, s (the live agent's clock): shown as date and time.
    Unix,
    /// Seconds from the start of a simulation: shown as a duration.
    Sim,
}

/// A recording stream whose entity paths all start with a prefix (a fleet's vehicle:
/// `uav-1/world/vehicle`, `uav-1/plots/force/f`), or with nothing (one vehicle).
#[derive(Debug, Clone)]
struct Paths {
    rec: RecordingStream,
    prefix: String,
}

impl Paths {
    fn log<A: ?Sized + rerun::AsComponents>(&self, path: impl AsRef<str>, a: &A) -> rerun::RecordingStreamResult<()> {
        self.rec.log(format!("{}{}", self.prefix, path.as_ref()), a)
    }

    fn log_static<A: ?Sized + rerun::AsComponents>(
        &self,
        path: impl AsRef<str>,
        a: &A,
    ) -> rerun::RecordingStreamResult<()> {
        self.rec.log_static(format!("{}{}", self.prefix, path.as_ref()), a)
    }
}

/// Logs one flight to a recording.
#[derive(Debug)]
pub struct Recorder {
    rec: Paths,
    clock: Clock,
    geometry: Option<Geometry>,
    series: Throttle,
    scene: Throttle,
    image: Throttle,
    features: Throttle,
    haptic: Throttle,
    last_mode: Option<Mode>,
    /// The latest s_z and e_s,t, for the desired points.
    latest: Option<(f64, [f64; 3])>,
    pub logged: Logged,
}

const TIMELINE: &str = "time";
const RED: [u8; 3] = [230, 60, 50];
const GREEN: [u8; 3] = [60, 170, 90];
const YELLOW: [u8; 3] = [250, 200, 40];
const CYAN: [u8; 3] = [60, 200, 230];
/// Contact force arrows, m per N.
const ARROW_M_PER_N: f64 = 0.05;

impl Recorder {
    pub fn new(rec: RecordingStream, clock: Clock) -> Result<Self> {
        Recorder::under(rec, clock, "")
    }

    /// A recorder whose entities are all under `vehicle/` (one of several vehicles in one
    /// recording); "" for none.
    pub fn under(rec: RecordingStream, clock: Clock, vehicle: &str) -> Result<Self> {
        let rec = Paths {
            rec,
            prefix: if vehicle.is_empty() {
                String::new()
            } else {
                format!("{vehicle}/")
            },
        };
        rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
        rec.log_static(
            "world/vehicle/body",
            &rerun::Boxes3D::from_half_sizes([(0.25, 0.25, 0.04)]).with_colors([rerun::Color::from_rgb(150, 150, 160)]),
        )?;
        for (path, name, rgb) in [
            ("plots/force/f", "f", [230, 80, 60]),
            ("plots/force/f_d", "f_d", [60, 170, 90]),
            ("plots/depth/s_z", "s_z", [230, 80, 60]),
            ("plots/depth/s_z_d", "s_z,d", [60, 170, 90]),
            ("plots/tool_pitch_deg", "φ2+θ2 (°)", [90, 120, 230]),
            (
                "plots/mode",
                "mode (0 hover, 1 align, 2 approach, 3 track, 4 retreat)",
                [120, 120, 120],
            ),
        ] {
            rec.log_static(
                path,
                &rerun::SeriesLines::new()
                    .with_names([name])
                    .with_colors([rerun::Color::from_rgb(rgb[0], rgb[1], rgb[2])]),
            )?;
        }
        // The scene's styling, once; each sample logs only what moves.
        let rgb = |c: [u8; 3]| rerun::Color::from_rgb(c[0], c[1], c[2]);
        rec.log_static(
            "world/setpoint",
            &rerun::Points3D::update_fields()
                .with_radii([0.02])
                .with_colors([rgb(GREEN)]),
        )?;
        rec.log_static(
            "world/vehicle/arm",
            &rerun::LineStrips3D::update_fields()
                .with_radii([0.008])
                .with_colors([rgb([200, 200, 210])]),
        )?;
        rec.log_static(
            "world/vehicle/tool",
            &rerun::Points3D::update_fields()
                .with_radii([0.012])
                .with_colors([rgb(YELLOW)]),
        )?;
        rec.log_static(
            "world/vehicle/force",
            &rerun::Arrows3D::update_fields().with_colors([rgb(RED)]),
        )?;
        rec.log_static(
            "world/vehicle/f_d",
            &rerun::Arrows3D::update_fields()
                .with_radii([0.003])
                .with_colors([rgb(GREEN)]),
        )?;
        rec.log_static(
            "world/vehicle/camera/image/points",
            &rerun::Points2D::update_fields()
                .with_radii([4.0])
                .with_labels(["1", "2", "3", "4"])
                .with_colors([rgb(YELLOW)]),
        )?;
        rec.log_static(
            "world/vehicle/camera/image/points/outline",
            &rerun::LineStrips2D::update_fields().with_colors([rgb(YELLOW)]),
        )?;
        rec.log_static(
            "world/vehicle/camera/image/desired",
            &rerun::LineStrips2D::update_fields().with_colors([rgb(CYAN)]),
        )?;
        rec.log_static(
            "world/vehicle/camera/surface",
            &rerun::LineStrips3D::update_fields()
                .with_radii([0.002])
                .with_colors([rgb([120, 160, 220])]),
        )?;
        for group in ["e_s_t", "e_s_r"] {
            for axis in ["x", "y", "z"] {
                rec.log_static(
                    format!("plots/error/{group}/{axis}"),
                    &rerun::SeriesLines::new().with_names([format!("{group} {axis}")]),
                )?;
            }
        }
        Ok(Recorder {
            rec,
            clock,
            geometry: None,
            series: Throttle::new(Throttle::SERIES_HZ),
            scene: Throttle::new(Throttle::SCENE_HZ),
            image: Throttle::new(Throttle::IMAGE_HZ),
            features: Throttle::new(Throttle::FEATURES_HZ),
            haptic: Throttle::new(Throttle::HAPTIC_HZ),
            last_mode: None,
            latest: None,
            logged: Logged::default(),
        })
    }

    /// The vehicle's geometry: the arm, the camera's frustum. Until it is known the scene
    /// shows the vehicle's pose only.
    pub fn set_geometry(&mut self, g: Geometry) {
        let c = g.camera;
        let pinhole = rerun::Pinhole::from_focal_length_and_resolution(
            [c.fx_px as f32, c.fy_px as f32],
            [c.width_px as f32, c.height_px as f32],
        )
        .with_principal_point([c.cx_px as f32, c.cy_px as f32])
        .with_image_plane_distance(0.15);
        if let Err(e) = self.rec.log_static("world/vehicle/camera", &pinhole) {
            self.error(&e.into());
        }
        self.geometry = Some(g);
    }

    fn set_time(&self, t_s: f64) {
        match self.clock {
            Clock::Unix => self.rec.rec.set_timestamp_secs_since_epoch(TIMELINE, t_s),
            Clock::Sim => self.rec.rec.set_duration_secs(TIMELINE, t_s),
        }
    }

    fn error(&mut self, e: &anyhow::Error) {
        self.logged.errors += 1;
        if self.logged.errors <= 3 {
            tracing::warn!("rerun: {e:#}");
        }
    }

    /// One telemetry sample (throttled).
    pub fn state(&mut self, s: &State) {
        if let (Some(z), Some(e)) = (s.control.s_z, s.control.e_s_t) {
            self.latest = Some((z, e));
        }
        let series = self.series.ready(s.control.time_s);
        let scene = self.scene.ready(s.control.time_s);
        let mode_changed = self.last_mode != Some(s.control.mode);
        if !(series || scene || mode_changed) {
            return;
        }
        self.set_time(s.control.time_s);
        if mode_changed {
            let text = match self.last_mode {
                Some(from) => format!("{} → {}", from.as_str(), s.control.mode.as_str()),
                None => format!("mode {}", s.control.mode.as_str()),
            };
            self.last_mode = Some(s.control.mode);
            if let Err(e) = self.rec.log("events", &rerun::TextLog::new(text)) {
                self.error(&e.into());
            }
        }
        if series || mode_changed {
            if let Err(e) = self.log_series(s) {
                self.error(&e);
            }
        }
        if scene {
            if let Err(e) = self.log_scene(s) {
                self.error(&e);
            }
        }
    }

    fn log_series(&mut self, s: &State) -> Result<()> {
        let r = &self.rec;
        r.log("plots/force/f", &rerun::Scalars::single(s.control.force_n))?;
        r.log("plots/force/f_d", &rerun::Scalars::single(s.control.f_d_n))?;
        if let Some(z) = s.control.s_z {
            r.log("plots/depth/s_z", &rerun::Scalars::single(z))?;
        }
        r.log("plots/depth/s_z_d", &rerun::Scalars::single(s.control.s_z_d))?;
        for (group, e) in [("e_s_t", s.control.e_s_t), ("e_s_r", s.control.e_s_r)] {
            if let Some(e) = e {
                for (axis, v) in ["x", "y", "z"].iter().zip(e) {
                    r.log(format!("plots/error/{group}/{axis}"), &rerun::Scalars::single(v))?;
                }
            }
        }
        r.log(
            "plots/tool_pitch_deg",
            &rerun::Scalars::single(s.control.tool_pitch_rad.to_degrees()),
        )?;
        let index = Mode::ALL.iter().position(|m| *m == s.control.mode).unwrap_or(0);
        r.log("plots/mode", &rerun::Scalars::single(index as f64))?;
        self.logged.series += 1;
        Ok(())
    }

    fn log_scene(&mut self, s: &State) -> Result<()> {
        let r = &self.rec;
        let (Some(p), Some(q)) = (s.pose.position_m, s.pose.attitude_wxyz) else {
            return Ok(());
        };
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        r.log(
            "world/vehicle",
            &rerun::Transform3D::from_translation_rotation(
                f32x3(&Vector3::from(p)),
                rerun::Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32]),
            ),
        )?;
        let sp = s.control.p_d_m;
        r.log(
            "world/setpoint",
            &rerun::Points3D::update_fields().with_positions([(sp[0] as f32, sp[1] as f32, sp[2] as f32)]),
        )?;
        if let (Some(g), Some(joints)) = (self.geometry, s.pose.joints_rad) {
            let base = Vector3::from(g.base_in_body_m);
            let tip = g.tip_in_body(joints);
            r.log(
                "world/vehicle/arm",
                &rerun::LineStrips3D::update_fields().with_strips([[
                    f32x3(&Vector3::zeros()),
                    f32x3(&base),
                    f32x3(&tip),
                ]]),
            )?;
            r.log(
                "world/vehicle/tool",
                &rerun::Points3D::update_fields().with_positions([f32x3(&tip)]),
            )?;
            let axis = g.tool_axis_in_body(joints);
            let arrow = |n: f64| f32x3(&(-axis * n * ARROW_M_PER_N));
            r.log(
                "world/vehicle/force",
                &rerun::Arrows3D::update_fields()
                    .with_vectors([arrow(s.control.force_n.max(0.0))])
                    .with_origins([f32x3(&tip)]),
            )?;
            r.log(
                "world/vehicle/f_d",
                &rerun::Arrows3D::update_fields()
                    .with_vectors([arrow(s.control.f_d_n.max(0.0))])
                    .with_origins([f32x3(&(tip + Vector3::new(0.0, 0.0, 0.01)))]),
            )?;
            let (r_bc, p_bc) = g.camera_in_body(joints);
            r.log(
                "world/vehicle/camera",
                &rerun::Transform3D::from_translation_mat3x3(f32x3(&p_bc), mat3(&r_bc)),
            )?;
        }
        self.logged.scenes += 1;
        Ok(())
    }

    /// One sample of a haptic device's loop (throttled): `plots/haptic/…`.
    pub fn haptic(&mut self, h: &HapticSample) {
        if !self.haptic.ready(h.time_s) {
            return;
        }
        self.set_time(h.time_s);
        let r = &self.rec;
        let logged = (|| -> rerun::RecordingStreamResult<()> {
            r.log(
                "plots/haptic/handle_mm",
                &rerun::Scalars::single(h.displacement_m * 1e3),
            )?;
            if let Some(f) = h.f_d_target_n {
                r.log("plots/haptic/f_d_asked", &rerun::Scalars::single(f))?;
            }
            r.log("plots/haptic/reflected", &rerun::Scalars::single(h.reflected_n))?;
            r.log("plots/haptic/felt", &rerun::Scalars::single(h.rendered_n))?;
            r.log("plots/haptic/energy_mj", &rerun::Scalars::single(h.observed_j * 1e3))
        })();
        match logged {
            Ok(()) => self.logged.series += 1,
            Err(e) => self.error(&e.into()),
        }
    }

    /// The four points of a frame (the desired ones from the latest s_z and e_s,t), and the
    /// surface patch they lie on.
    pub fn features(&mut self, f: &FeaturesTelemetry) {
        if !self.features.ready(f.capture_time_s) {
            return;
        }
        self.set_time(f.capture_time_s);
        if let Err(e) = self.log_features(f) {
            self.error(&e);
        }
    }

    fn log_features(&mut self, f: &FeaturesTelemetry) -> Result<()> {
        let r = &self.rec;
        let (Some(points), Some(g)) = (f.points_px, self.geometry) else {
            // No points (feature loss): draw none.
            let none: [[f32; 2]; 0] = [];
            let no_strip: [Vec<[f32; 2]>; 0] = [];
            r.log(
                "world/vehicle/camera/image/points",
                &rerun::Points2D::update_fields().with_positions(none),
            )?;
            for path in [
                "world/vehicle/camera/image/points/outline",
                "world/vehicle/camera/image/desired",
            ] {
                r.log(
                    path,
                    &rerun::LineStrips2D::update_fields().with_strips(no_strip.clone()),
                )?;
            }
            return Ok(());
        };
        let quad = |p: &[[f64; 2]; 4]| -> Vec<[f32; 2]> {
            p.iter()
                .chain(std::iter::once(&p[0]))
                .map(|v| [v[0] as f32, v[1] as f32])
                .collect()
        };
        r.log(
            "world/vehicle/camera/image/points",
            &rerun::Points2D::update_fields().with_positions(points.map(|p| [p[0] as f32, p[1] as f32])),
        )?;
        r.log(
            "world/vehicle/camera/image/points/outline",
            &rerun::LineStrips2D::update_fields().with_strips([quad(&points)]),
        )?;
        let desired = f.desired_px.or_else(|| {
            self.latest
                .and_then(|(z, e)| scene::desired_points_px(&points, z, e, &g.camera))
        });
        if let Some(d) = desired {
            r.log(
                "world/vehicle/camera/image/desired",
                &rerun::LineStrips2D::update_fields().with_strips([quad(&d)]),
            )?;
        }
        if let Some((z, _)) = self.latest {
            let s = scene::surface_in_camera(&points, z, &g.camera);
            let c: Vec<[f32; 3]> = s.iter().map(|p| p.map(|v| v as f32)).collect();
            // The patch's outline and its diagonals (lines: cheaper in the viewer than a mesh).
            r.log(
                "world/vehicle/camera/surface",
                &rerun::LineStrips3D::update_fields()
                    .with_strips([vec![c[0], c[1], c[2], c[3], c[0], c[2]], vec![c[1], c[3]]]),
            )?;
        }
        self.logged.features += 1;
        Ok(())
    }

    /// A camera frame (8-bit grey, row by row), halved and throttled.
    pub fn image(&mut self, capture_time_s: f64, width_px: u32, height_px: u32, pixels: &[u8]) {
        if !self.image.ready(capture_time_s) {
            return;
        }
        if pixels.len() != width_px as usize * height_px as usize {
            self.error(&anyhow!("a {width_px}×{height_px} frame of {} bytes", pixels.len()));
            return;
        }
        self.set_time(capture_time_s);
        let (w, h, half) = halve(width_px, height_px, pixels);
        // The image is drawn in full-frame pixels (the pinhole's), scaled up ×2.
        let result = self
            .rec
            .log("world/vehicle/camera/image", &rerun::Image::from_l8(half, [w, h]))
            .map_err(anyhow::Error::from)
            .and_then(|()| {
                self.rec
                    .log(
                        "world/vehicle/camera/image",
                        &rerun::Transform3D::from_scale([
                            width_px as f32 / w.max(1) as f32,
                            height_px as f32 / h.max(1) as f32,
                            1.0,
                        ]),
                    )
                    .map_err(anyhow::Error::from)
            });
        match result {
            Ok(()) => self.logged.images += 1,
            Err(e) => self.error(&e),
        }
    }

    /// Waits until what was logged has reached the sink (a file is complete after this).
    pub fn flush(&self) -> Result<()> {
        self.rec.rec.flush_blocking().map_err(|e| anyhow!("rerun: {e}"))
    }
}

/// 2×2 box-filtered half-size copy of a grey image.
pub fn halve(width_px: u32, height_px: u32, pixels: &[u8]) -> (u32, u32, Vec<u8>) {
    let (w, h) = (width_px / 2, height_px / 2);
    let stride = width_px as usize;
    let mut out = Vec::with_capacity(w as usize * h as usize);
    for y in 0..h as usize {
        for x in 0..w as usize {
            let i = 2 * y * stride + 2 * x;
            let sum = u16::from(pixels[i])
                + u16::from(pixels[i + 1])
                + u16::from(pixels[i + stride])
                + u16::from(pixels[i + stride + 1]);
            out.push(((sum + 2) / 4) as u8);
        }
    }
    (w, h, out)
}

fn f32x3(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// Column-major, as Rerun takes a 3×3.
fn mat3(m: &nalgebra::Matrix3<f64>) -> rerun::datatypes::Mat3x3 {
    rerun::datatypes::Mat3x3::from([
        m[(0, 0)] as f32,
        m[(1, 0)] as f32,
        m[(2, 0)] as f32,
        m[(0, 1)] as f32,
        m[(1, 1)] as f32,
        m[(2, 1)] as f32,
        m[(0, 2)] as f32,
        m[(1, 2)] as f32,
        m[(2, 2)] as f32,
    ])
}

/// Rejects a sink a given command cannot use.
pub fn require_file(sink: &Sink) -> Result<()> {
    match sink {
        Sink::Off | Sink::Save(_) => Ok(()),
        other => bail!("{other:?}: this command writes a recording file only (--rerun save:PATH)"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sinks_parse() {
        assert_eq!("off".parse(), Ok(Sink::Off));
        assert_eq!("spawn".parse(), Ok(Sink::Spawn));
        assert_eq!("save:a/b.rrd".parse(), Ok(Sink::Save("a/b.rrd".into())));
        assert_eq!("connect".parse(), Ok(Sink::Connect(DEFAULT_URL.into())));
        assert_eq!(
            "connect:rerun+http://10.0.0.2:9876/proxy".parse(),
            Ok(Sink::Connect("rerun+http://10.0.0.2:9876/proxy".into()))
        );
        for bad in ["", "save:", "connect:http://x", "view", "spawn:1"] {
            assert!(bad.parse::<Sink>().is_err(), "{bad}");
        }
    }

    #[test]
    fn throttle_passes_one_per_period() {
        let mut t = Throttle::new(10.0);
        let passed = (0..100).filter(|i| t.ready(*i as f64 * 0.01)).count();
        assert_eq!(passed, 10);
        // A clock that goes back (a restarted agent) starts over at once.
        assert!(t.ready(0.0));
        // Samples at 100 Hz with ±3 ms of jitter still give 25 Hz, not fewer.
        let mut t = Throttle::new(25.0);
        let jitter = |i: i32| f64::from((i * 7919) % 7 - 3) * 1e-3;
        let passed = (0..1000).filter(|&i| t.ready(f64::from(i) * 0.01 + jitter(i))).count();
        assert!((248..=251).contains(&passed), "{passed}");
        // A gap does not make a burst.
        let mut t = Throttle::new(10.0);
        assert!(t.ready(0.0) && t.ready(0.1));
        let after_gap = (0..10).filter(|i| t.ready(5.0 + *i as f64 * 0.01)).count();
        assert_eq!(after_gap, 1);
    }

    #[test]
    fn halving_averages_blocks() {
        let pixels = [0u8, 4, 8, 12, 100, 100, 200, 200];
        let (w, h, out) = halve(4, 2, &pixels);
        assert_eq!((w, h), (2, 1));
        assert_eq!(out, vec![51, 105]);
    }

    #[test]
    fn a_recording_holds_what_was_logged() {
        let (rec, storage) = rerun::RecordingStreamBuilder::new("test")
            .memory()
            .expect("memory sink");
        let mut r = Recorder::new(rec, Clock::Sim).expect("recorder");
        for i in 0..100 {
            let t = i as f64 * 0.01;
            r.state(&State {
                control: ControlTelemetry {
                    force_n: 1.0,
                    f_d_n: 1.0,
                    s_z: Some(0.3),
                    s_z_d: 0.3,
                    e_s_t: Some([0.0; 3]),
                    e_s_r: Some([0.0; 3]),
                    p_d_m: [0.0, 0.0, 1.0],
                    in_contact: i >= 50,
                    ..ControlTelemetry::at_rest(t, if i < 50 { Mode::Align } else { Mode::Track })
                },
                pose: Pose {
                    position_m: Some([0.0, 0.0, 1.0]),
                    attitude_wxyz: Some([1.0, 0.0, 0.0, 0.0]),
                    joints_rad: Some([0.0, 0.0]),
                },
            });
        }
        // 1 s at 100 Hz: 25 series rows plus the mode change's, 10 scenes.
        assert_eq!(r.logged.series, 26);
        assert_eq!(r.logged.scenes, 10);
        r.image(0.5, 4, 2, &[0u8; 8]);
        r.image(0.6, 4, 2, &[0u8; 7]);
        assert_eq!((r.logged.images, r.logged.errors), (1, 0), "the second is throttled");
        r.image(2.0, 4, 2, &[0u8; 7]);
        assert_eq!(r.logged.errors, 1, "a frame of the wrong size is an error");
        r.flush().expect("flush");
        assert!(!storage.take().is_empty());
    }

    /// A fleet's vehicles each log under their own name, nothing outside it.
    #[test]
    fn a_vehicle_of_several_logs_under_its_name() {
        let (rec, storage) = rerun::RecordingStreamBuilder::new("test")
            .memory()
            .expect("memory sink");
        let mut r = Recorder::under(rec, Clock::Sim, "uav-2").expect("recorder");
        r.state(&State {
            control: ControlTelemetry::at_rest(0.0, Mode::Hover),
            pose: Pose {
                position_m: Some([0.0, 0.0, 1.0]),
                attitude_wxyz: Some([1.0, 0.0, 0.0, 0.0]),
                joints_rad: None,
            },
        });
        r.flush().expect("flush");
        let text = format!("{:?}", storage.take());
        for path in ["uav-2/plots/force/f", "uav-2/world/vehicle", "uav-2/events"] {
            assert!(text.contains(path), "{path} not logged");
        }
        assert!(!text.contains("\"/plots/force/f\""), "a path outside the vehicle's");
    }
}
