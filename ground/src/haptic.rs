//! A haptic device drives one vehicle over the live link (`aerotouch-ground haptic`): the
//! operator's side of `aerotouch-haptic` in real time.
//!
//! Two threads:
//! - **the device loop**, at the device's rate (1 kHz): read the handle; the latest contact
//!   report from the agent (`telemetry/contact`, 200 Hz) is the remote force; one
//!   [`Teleop`] tick (buttons, mapping, passivity); render the force; hand the engaged
//!   handle's target to the station's stream ([`Source::Live`], through the C⁴ shaper);
//!   a sample row every 10 ms.
//! - **the task** (the caller's thread): wait for the vehicle and for the operator to
//!   engage; align (the agent approaches on its own); watch, and end the task when the
//!   operator lets go (a retreat), presses E-STOP (a force stop, a hold before contact), or
//!   the device is lost (nothing: the stream stops, so the agent ramps down as for a lost
//!   stream and retreats); then score.
//!
//! The stream carries the handle's target only while the device loop keeps it fresh: a
//! loop that stalls for [`LIVE_STALE_S`] ends it for good ([`LiveInput`]), whatever the
//! thread that failed.

use crate::fly::{self, claim_command, ready};
use crate::station::{wait_for, LiveInput, Source, Station};
use aerotouch_haptic::{
    ButtonScript, DeviceError, DeviceLimits, HandleState, HapticDevice, Intent, MappingConfig, OperatorConfig,
    PassivityConfig, Remote, SimDevice, SimDeviceConfig, Teleop,
};
use aerotouch_link::tracing::warn;
use aerotouch_link::{unix_now_s, Ticker};
use aerotouch_proto::message::{ControlTelemetry, SimTruth};
use aerotouch_proto::metrics::Metrics;
use aerotouch_proto::shaping::C4Shaper;
use aerotouch_proto::{ForceProfile, Mode, ModeCommand};
use anyhow::{bail, Context, Result};
use nalgebra::Vector3;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The device loop's target goes stale after this long without a new one (s): the stream
/// stops for good (50 missed samples of a 1 kHz device).
pub const LIVE_STALE_S: f64 = 0.05;

/// A sample row every this many seconds.
const ROW_EVERY_S: f64 = 0.01;

/// The views (Rerun, the panel) get the loop's status every this many seconds.
const VIEW_EVERY_S: f64 = 0.02;

/// A device the loop drives, with what a simulated operator adds.
pub trait Driver: HapticDevice {
    /// The operator sees the vehicle touch down (the first contact report), at `unix_s`.
    fn contact_seen(&mut self, _unix_s: f64) {}
    /// The force the operator means at `unix_s`, N, when it is known (a simulated
    /// operator's intent; a person's is not).
    fn intended_n(&self, _unix_s: f64) -> Option<f64> {
        None
    }
}

/// The simulated device and operator in real time: stepped to the wall clock at every
/// read (the loop's sleep jitter is the device's jitter). The operator engages
/// `engage_after_s` after the start, means `profile` from the touch-down it sees, and lets
/// go when the profile has ended; `unplug_after_s` after the touch-down (if set) the
/// device is unplugged (a test of a lost device).
#[derive(Debug)]
pub struct RealtimeSim {
    device: SimDevice,
    epoch_s: f64,
    duration_s: f64,
    unplug_after_s: Option<f64>,
    unplug_at_s: Option<f64>,
}

impl RealtimeSim {
    pub fn new(
        device: SimDeviceConfig,
        operator: OperatorConfig,
        mapping: &MappingConfig,
        profile: &ForceProfile,
        engage_after_s: f64,
        unplug_after_s: Option<f64>,
    ) -> Self {
        let intent = Intent::Force {
            profile: profile.clone(),
            start_s: f64::INFINITY,
            axis: Vector3::from(mapping.axis).normalize(),
            feel_n_per_n: mapping.reflect_n_per_n,
        };
        let buttons = ButtonScript {
            engage_from_s: Some(engage_after_s),
            release_at_s: None,
            estop_at_s: None,
        };
        RealtimeSim {
            device: SimDevice::new(device, operator, intent, buttons),
            epoch_s: unix_now_s(),
            duration_s: profile.duration_s(),
            unplug_after_s,
            unplug_at_s: None,
        }
    }

    fn device_time(&self, unix_s: f64) -> f64 {
        unix_s - self.epoch_s
    }
}

impl HapticDevice for RealtimeSim {
    fn name(&self) -> &str {
        "sim"
    }

    fn limits(&self) -> DeviceLimits {
        self.device.limits()
    }

    fn read(&mut self) -> Result<HandleState, DeviceError> {
        let t = self.device_time(unix_now_s());
        let dt = t - self.device.time_s();
        if dt > 0.0 {
            self.device.step(dt);
        }
        if self.unplug_at_s.is_some_and(|at| t >= at) {
            self.device.set_unplugged(true);
        }
        self.device.read()
    }

    fn set_force(&mut self, force_n: &Vector3<f64>) -> Result<(), DeviceError> {
        self.device.set_force(force_n)
    }
}

impl Driver for RealtimeSim {
    fn contact_seen(&mut self, unix_s: f64) {
        let t = self.device_time(unix_s);
        self.device.start_intent_at(t);
        self.device.release_at(t + self.duration_s);
        self.unplug_at_s = self.unplug_after_s.map(|after| t + after);
    }

    fn intended_n(&self, unix_s: f64) -> Option<f64> {
        self.device.intent().intended_force_n(self.device_time(unix_s))
    }
}

/// How the haptic task runs.
#[derive(Debug, Clone)]
pub struct HapticOptions {
    pub mapping: MappingConfig,
    pub passivity: PassivityConfig,
    /// The ground's shaper stage time constant, s (must exceed 1/λ1).
    pub shaper_tau_s: f64,
    /// The agent's λ1 and force limit (the shaper's bounds).
    pub lambda1: f64,
    pub max_force_n: f64,
    /// The metric window after first contact, s.
    pub window_s: (f64, f64),
    pub ready_timeout: Duration,
    /// How long to wait for the operator to engage, and for contact after the align.
    pub engage_timeout: Duration,
    pub contact_timeout: Duration,
    pub progress_every_s: f64,
    pub take_over: bool,
}

/// What the device loop shows the task (and the views).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct HapticStatus {
    /// The latest sample's time, Unix s.
    pub time_s: f64,
    pub engaged: bool,
    /// Engage has been held at least once.
    pub was_engaged: bool,
    pub estops: u64,
    pub f_d_target_n: Option<f64>,
    pub displacement_m: f64,
    pub reflected_n: f64,
    pub reflecting_contact: bool,
    pub rendered_n: f64,
    /// The passivity observer's W and its lowest, J; what the controller dissipated, J.
    pub observed_j: f64,
    pub min_observed_j: f64,
    pub dissipated_j: f64,
    pub samples: u64,
    /// Device samples the loop took later than one period after the one before.
    pub late_samples: u64,
    /// The first contact report the loop saw (Unix s).
    pub contact_seen_s: Option<f64>,
}

/// One row of the device loop, every 10 ms.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HapticRow {
    /// Unix s.
    pub t_s: f64,
    pub intended_n: Option<f64>,
    pub engaged: bool,
    pub f_d_target_n: Option<f64>,
    pub displacement_m: f64,
    pub speed_mps: f64,
    pub reflected_n: f64,
    pub reflecting_contact: bool,
    pub rendered_n: f64,
    /// The contact report in use: its force, contact and age, s.
    pub remote_force_n: Option<f64>,
    pub remote_in_contact: bool,
    pub remote_age_s: Option<f64>,
    pub observed_j: f64,
    pub alpha_nspm: f64,
}

#[derive(Debug, Default)]
struct LoopShared {
    status: Mutex<HapticStatus>,
    rows: Mutex<Vec<HapticRow>>,
    /// Why the loop ended early (the device lost), once it did.
    lost: Mutex<Option<String>>,
    stop: AtomicBool,
}

/// The device loop, running.
pub struct DeviceLoop {
    shared: Arc<LoopShared>,
    thread: Option<std::thread::JoinHandle<()>>,
    pub live: Arc<LiveInput>,
    pub name: String,
    pub limits: DeviceLimits,
}

impl std::fmt::Debug for DeviceLoop {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DeviceLoop")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

impl DeviceLoop {
    /// Starts the loop on `driver` for `station`'s vehicle (its contact reports in, the
    /// handle's target out through `live`).
    pub fn start(mut driver: Box<dyn Driver>, station: Arc<Station>, opts: &HapticOptions) -> Result<DeviceLoop> {
        let limits = driver.limits();
        anyhow::ensure!(
            limits.rate_hz.is_finite() && (10.0..=10_000.0).contains(&limits.rate_hz),
            "device {}: rate {} Hz is not in [10, 10000]",
            driver.name(),
            limits.rate_hz
        );
        let mapping = MappingConfig {
            max_f_d_n: opts.mapping.max_f_d_n.min(opts.max_force_n),
            ..opts.mapping
        };
        let mut teleop = Teleop::new(mapping, opts.passivity, limits.rate_hz, limits.max_force_n)
            .map_err(|e| anyhow::anyhow!("haptic {e}"))?;
        let name = driver.name().to_string();
        let live = LiveInput::new(LIVE_STALE_S);
        let shared = Arc::new(LoopShared::default());
        let interest = station.want_contact()?;
        let thread = {
            let (shared, live) = (shared.clone(), live.clone());
            std::thread::Builder::new()
                .name("haptic device".into())
                .spawn(move || {
                    let _interest = interest;
                    let mut ticker = Ticker::new(limits.rate_hz);
                    let period = 1.0 / limits.rate_hz;
                    let mut last_row_s = f64::NEG_INFINITY;
                    let mut last_view_s = f64::NEG_INFINITY;
                    let mut last_sample_s: Option<f64> = None;
                    let mut was_engaged = false;
                    while !shared.stop.load(Ordering::Relaxed) {
                        ticker.wait();
                        let now = unix_now_s();
                        let handle = match driver.read() {
                            Ok(h) => h,
                            Err(e) => {
                                lose(&shared, &live, &e);
                                break;
                            }
                        };
                        let report = station.latest_contact();
                        let remote = report.map(|r| Remote {
                            force_n: r.body.force_n,
                            in_contact: r.body.in_contact,
                            age_s: now - r.arrived_s,
                        });
                        let out = teleop.update(&handle, remote);
                        if let Err(e) = driver.set_force(&out.passivity.force_n) {
                            lose(&shared, &live, &e);
                            break;
                        }
                        let mut contact_seen = None;
                        if let Ok(mut st) = shared.status.lock() {
                            if st.contact_seen_s.is_none() && report.is_some_and(|r| r.body.in_contact) {
                                st.contact_seen_s = Some(now);
                                contact_seen = Some(now);
                            }
                            let pc = teleop.passivity();
                            st.time_s = now;
                            st.engaged = out.engaged;
                            st.was_engaged |= out.engaged;
                            st.estops = teleop.estops;
                            st.f_d_target_n = out.f_d_target_n;
                            st.displacement_m = out.displacement_m;
                            st.reflected_n = out.reflected_n;
                            st.reflecting_contact = out.reflecting_contact;
                            st.rendered_n = out.rendered_n;
                            st.observed_j = pc.observed_j();
                            st.min_observed_j = pc.min_observed_j();
                            st.dissipated_j = pc.dissipated_j();
                            st.samples += 1;
                            if last_sample_s.is_some_and(|l| now - l > 2.0 * period) {
                                st.late_samples += 1;
                            }
                        }
                        last_sample_s = Some(now);
                        if now - last_view_s >= VIEW_EVERY_S - 1e-4 {
                            last_view_s = now;
                            if let Ok(st) = shared.status.lock() {
                                station.tell(&crate::station::Update::Haptic(*st));
                            }
                        }
                        if let Some(t) = contact_seen {
                            driver.contact_seen(t);
                        }
                        // The target only while engaged; letting go (or an E-STOP) ends the
                        // live input for good: the task ends.
                        match out.f_d_target_n {
                            Some(target) if out.engaged => live.set(target, now),
                            _ if was_engaged => live.end(),
                            _ => {}
                        }
                        was_engaged |= out.engaged;
                        if now - last_row_s >= ROW_EVERY_S - 1e-4 {
                            last_row_s = now;
                            let row = HapticRow {
                                t_s: now,
                                intended_n: driver.intended_n(now),
                                engaged: out.engaged,
                                f_d_target_n: out.f_d_target_n,
                                displacement_m: out.displacement_m,
                                speed_mps: handle.velocity_mps.norm(),
                                reflected_n: out.reflected_n,
                                reflecting_contact: out.reflecting_contact,
                                rendered_n: out.rendered_n,
                                remote_force_n: remote.map(|r| r.force_n),
                                remote_in_contact: remote.is_some_and(|r| r.in_contact),
                                remote_age_s: remote.map(|r| r.age_s),
                                observed_j: teleop.passivity().observed_j(),
                                alpha_nspm: out.passivity.alpha_nspm,
                            };
                            if let Ok(mut rows) = shared.rows.lock() {
                                rows.push(row);
                            }
                        }
                    }
                    // Limp on the way out.
                    let _ = driver.set_force(&Vector3::zeros());
                    live.end();
                })?
        };
        Ok(DeviceLoop {
            shared,
            thread: Some(thread),
            live,
            name,
            limits,
        })
    }

    pub fn status(&self) -> HapticStatus {
        self.shared.status.lock().map(|s| *s).unwrap_or_default()
    }

    /// Why the device was lost, if it was.
    pub fn lost(&self) -> Option<String> {
        self.shared.lost.lock().ok().and_then(|l| l.clone())
    }

    /// Whether the loop still runs.
    pub fn running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    pub fn rows(&self) -> Vec<HapticRow> {
        self.shared.rows.lock().map(|r| r.clone()).unwrap_or_default()
    }
}

impl Drop for DeviceLoop {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The device is gone: the stream ends (the agent ramps down as for a lost stream).
fn lose(shared: &LoopShared, live: &LiveInput, e: &DeviceError) {
    // Said before the stream ends, so the task never takes it for a release.
    if let Ok(mut l) = shared.lost.lock() {
        l.get_or_insert_with(|| e.to_string());
    }
    live.end();
    warn!("haptic device lost: {e}");
}

/// How a haptic task went, as JSON.
#[derive(Debug, Clone, Serialize)]
pub struct HapticRun {
    pub label: String,
    pub device: String,
    pub passivity: bool,
    pub outcome: String,
    /// Why the task ended: `released`, `estop`, `device lost: …`, `agent left track
    /// (…)`, `interrupted`.
    pub ended_by: String,
    pub t0_s: Option<f64>,
    /// The agent's f_d against its measured and the true contact force (as `fly`).
    pub metrics: Option<Metrics>,
    pub metrics_true: Option<Metrics>,
    /// The operator's intent (a simulated operator's) against the true contact force.
    pub intent_metrics_true: Option<Metrics>,
    /// In the window: the RMS of (reflected / reflect scale − true contact force) while
    /// reflecting the contact, N; the handle's speed RMS and largest, m/s.
    pub reflected_error_rms_n: Option<f64>,
    pub speed_rms_mps: Option<f64>,
    pub speed_max_mps: Option<f64>,
    pub status: HapticStatus,
    pub rows: usize,
    pub counters: aerotouch_proto::message::AgentCounters,
    pub latency: aerotouch_proto::message::LatencyStats,
}

/// The task: `device` drives `station`'s vehicle through one contact. `stop` (Ctrl-C)
/// ends it early with a retreat. Returns the run and the device loop's rows.
pub fn fly_haptic(
    station: &Arc<Station>,
    device: Box<dyn Driver>,
    opts: &HapticOptions,
    stop: &AtomicBool,
    health: &mut dyn FnMut() -> Result<()>,
) -> Result<(HapticRun, Vec<HapticRow>)> {
    let vehicle = station.keys.vehicle().to_string();
    eprintln!("aerotouch-ground: waiting for vehicle {vehicle} (agent, flight controller, features)");
    wait_for("the vehicle to be ready", opts.ready_timeout, stop, health, || {
        station.onboard_alive() && ready(&station.latest())
    })?;
    claim_command(station, opts.take_over, stop, health)?;
    // The shaper is checked before anything moves.
    C4Shaper::new(opts.shaper_tau_s, opts.lambda1, opts.max_force_n, 0.0)
        .context("the haptic stream's shaper (--shaper-tau must exceed 1/λ1)")?;
    let dev = DeviceLoop::start(device, station.clone(), opts)?;
    eprintln!(
        "aerotouch-ground: device {} at {:.0} Hz; hold engage to start (E-STOP on the handle stops the task)",
        dev.name, dev.limits.rate_hz
    );
    wait_for("the operator to engage", opts.engage_timeout, stop, health, || {
        dev.status().engaged || !dev.running()
    })?;
    if let Some(lost) = dev.lost() {
        bail!("the device was lost before the task began: {lost}");
    }
    let first = dev.status().f_d_target_n.unwrap_or(opts.mapping.min_f_d_n);
    let shaper = C4Shaper::new(opts.shaper_tau_s, opts.lambda1, opts.max_force_n, first)?;
    station.set_source(Source::Live {
        input: dev.live.clone(),
        shaper,
    });
    station.record(true);
    let commanded = unix_now_s();
    station.mode(ModeCommand::Align)?;
    eprintln!("aerotouch-ground: engaged; align (the agent approaches on its own and tracks from contact)");
    let mut last_mode = Mode::Hover;
    let mut t0: Option<f64> = None;
    let mut last_progress = commanded;
    let mut held = false;
    let ended_by = loop {
        std::thread::sleep(Duration::from_millis(10));
        let now = unix_now_s();
        let s = station.latest();
        if let Some(s) = &s {
            if s.control.mode != last_mode {
                last_mode = s.control.mode;
                let why = s.mode_reason.map_or(String::new(), |r| format!(" ({})", r.as_str()));
                eprintln!(
                    "aerotouch-ground: mode {}{why} at {:.2} s",
                    s.control.mode,
                    now - commanded
                );
                if last_mode == Mode::Track && t0.is_none() {
                    t0 = Some(now);
                }
            }
        }
        held |= station.holds_lease();
        if let Some(other) = station.commanded_by_other().filter(|_| held) {
            dev.live.end();
            station.set_source(Source::Off);
            bail!("{other} took command of vehicle {vehicle} over");
        }
        // The live input's end first: the loop says why (E-STOP, lost) before it ends it.
        let ended = dev.live.ended();
        let st = dev.status();
        if st.estops > 0 {
            // As the panel's E-STOP: the stream stops, the force ramps down, then a retreat;
            // before contact there is nothing to ramp: hold.
            dev.live.end();
            station.stop_force();
            if matches!(last_mode, Mode::Align | Mode::Approach) {
                station.mode(ModeCommand::Hold)?;
            }
            break "estop".to_string();
        }
        if station.source_name() != "live" {
            // The panel's E-STOP or slider, or the terminal, took the stream over: the
            // vehicle is theirs now, so nothing more is sent from here.
            dev.live.end();
            break format!(
                "the stream was taken over on this station (now `{}`)",
                station.source_name()
            );
        }
        if let Some(lost) = dev.lost() {
            // Nothing sent: the stream has stopped, and the agent ramps down as for a lost
            // stream (then retreats).
            break format!("device lost: {lost}");
        }
        if ended.is_some() {
            // Let go of the handle (or its loop stalled): the task ends as `fly` ends it.
            station.mode(ModeCommand::Retreat)?;
            break "released".to_string();
        }
        if t0.is_some() && s.as_ref().is_some_and(|s| s.control.mode != Mode::Track) {
            dev.live.end();
            break format!("agent left track ({})", s.map_or("?", |s| s.control.mode.as_str()));
        }
        if t0.is_none() && now - commanded > opts.contact_timeout.as_secs_f64() {
            dev.live.end();
            station.set_source(Source::Off);
            let _ = station.mode(ModeCommand::Retreat);
            bail!("no contact {:.0} s after the align", opts.contact_timeout.as_secs_f64());
        }
        if stop.load(Ordering::Relaxed) {
            dev.live.end();
            let _ = station.mode(ModeCommand::Retreat);
            break "interrupted".to_string();
        }
        if let Err(e) = health() {
            dev.live.end();
            let _ = station.mode(ModeCommand::Retreat);
            return Err(e);
        }
        if let (Some(t0), Some(s)) = (t0, &s) {
            if now - last_progress >= opts.progress_every_s {
                last_progress = now;
                eprintln!(
                    "aerotouch-ground: τ {:5.1} s  f {:5.2} N  f_d {:5.2} N  handle {:+6.1} mm  felt {:5.2} N  W {:+7.1} mJ (min {:+.1})",
                    now - t0,
                    s.control.force_n,
                    s.control.f_d_n,
                    st.displacement_m * 1e3,
                    st.rendered_n,
                    st.observed_j * 1e3,
                    st.min_observed_j * 1e3,
                );
            }
        }
    };
    eprintln!("aerotouch-ground: the task ended: {ended_by}");
    let back = wait_for(
        "the vehicle back in hover",
        Duration::from_secs(30),
        &AtomicBool::new(false),
        health,
        || station.latest().is_some_and(|s| s.control.mode == Mode::Hover),
    );
    station.set_source(Source::Off);
    station.record(false);
    if let Err(e) = back {
        warn!(vehicle = vehicle.as_str(), "{e:#}");
    }
    let status = dev.status();
    let name = dev.name.clone();
    let rows = dev.rows();
    drop(dev);
    let (telemetry, truth) = station.recorded();
    let last = station.latest();
    let run = score_haptic(
        &vehicle,
        &name,
        opts,
        &telemetry,
        &truth,
        &rows,
        status,
        ended_by,
        last.as_ref(),
    );
    Ok((run, rows))
}

#[allow(clippy::too_many_arguments)]
fn score_haptic(
    vehicle: &str,
    device: &str,
    opts: &HapticOptions,
    telemetry: &[ControlTelemetry],
    truth: &[SimTruth],
    rows: &[HapticRow],
    status: HapticStatus,
    ended_by: String,
    last: Option<&aerotouch_proto::message::StateTelemetry>,
) -> HapticRun {
    let t0 = telemetry.iter().find(|r| r.mode == Mode::Track).map(|r| r.time_s);
    let (metrics, metrics_true) = match t0 {
        Some(t0) => {
            let (m, t, _, _) = fly::score(telemetry, truth, t0, opts.window_s);
            (m, t)
        }
        None => (None, None),
    };
    // The operator's intent, at each device row, against the true force nearest in time.
    let window = t0.map(|t0| (t0 + opts.window_s.0, t0 + opts.window_s.1));
    let in_window: Vec<&HapticRow> = rows
        .iter()
        .filter(|r| window.is_some_and(|(a, b)| r.t_s >= a && r.t_s <= b))
        .collect();
    let nearest = |t: f64| -> Option<&SimTruth> {
        let i = truth.partition_point(|s| s.time_s < t);
        [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|k| truth.get(k))
            .filter(|s| (s.time_s - t).abs() <= 0.02)
            .min_by(|a, b| (a.time_s - t).abs().total_cmp(&(b.time_s - t).abs()))
    };
    let mut intent_acc = aerotouch_proto::metrics::MetricsAccumulator::new(ROW_EVERY_S, in_window.len());
    let (mut reflected, mut speed) = (Rms::default(), Rms::default());
    let mut speed_max: Option<f64> = None;
    let reflect = opts.mapping.reflect_n_per_n;
    let mut paired = 0;
    for r in &in_window {
        speed.push(r.speed_mps);
        speed_max = Some(speed_max.map_or(r.speed_mps, |m: f64| m.max(r.speed_mps)));
        if let Some(s) = nearest(r.t_s) {
            paired += 1;
            if let Some(intent) = r.intended_n {
                intent_acc.push(intent, s.axial_force_n, !s.in_contact);
            }
            if r.reflecting_contact && reflect > 0.0 {
                reflected.push(r.reflected_n / reflect - s.axial_force_n);
            }
        }
    }
    let enough_truth = paired * 10 >= in_window.len() * 9;
    let outcome = match (t0, ended_by.as_str()) {
        (None, _) => "no contact".to_string(),
        (Some(t0), "released") => {
            let left = telemetry
                .iter()
                .filter(|r| r.time_s > t0)
                .find(|r| r.mode != Mode::Track)
                .map(|r| r.time_s - t0);
            match left {
                Some(at) if at < opts.window_s.1 => format!("ended early at {at:.2} s"),
                _ => "ok".to_string(),
            }
        }
        (Some(_), other) => other.to_string(),
    };
    HapticRun {
        label: vehicle.to_string(),
        device: device.to_string(),
        passivity: opts.passivity.enabled,
        outcome,
        ended_by,
        t0_s: t0,
        metrics,
        metrics_true,
        intent_metrics_true: enough_truth.then(|| intent_acc.finish()).flatten(),
        reflected_error_rms_n: enough_truth.then(|| reflected.rms()).flatten(),
        speed_rms_mps: speed.rms(),
        speed_max_mps: speed_max,
        status,
        rows: rows.len(),
        counters: last.map(|s| s.counters).unwrap_or_default(),
        latency: last.map(|s| s.latency).unwrap_or_default(),
    }
}

#[derive(Debug, Default)]
struct Rms {
    sum: f64,
    n: usize,
}

impl Rms {
    fn push(&mut self, v: f64) {
        self.sum += v * v;
        self.n += 1;
    }

    fn rms(&self) -> Option<f64> {
        (self.n > 0).then(|| (self.sum / self.n as f64).sqrt())
    }
}

/// The device loop's rows as CSV.
pub fn rows_csv(rows: &[HapticRow]) -> String {
    let mut out = String::from(
        "t_s,intended_n,engaged,f_d_target_n,displacement_m,speed_mps,reflected_n,reflecting_contact,rendered_n,remote_force_n,remote_in_contact,remote_age_s,observed_j,alpha_nspm\n",
    );
    let o = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.6}"));
    for r in rows {
        out.push_str(&format!(
            "{:.4},{},{},{},{:.6},{:.6},{:.6},{},{:.6},{},{},{},{:.6},{:.4}\n",
            r.t_s,
            o(r.intended_n),
            u8::from(r.engaged),
            o(r.f_d_target_n),
            r.displacement_m,
            r.speed_mps,
            r.reflected_n,
            u8::from(r.reflecting_contact),
            r.rendered_n,
            o(r.remote_force_n),
            u8::from(r.remote_in_contact),
            o(r.remote_age_s),
            r.observed_j,
            r.alpha_nspm
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_input_streams_only_while_fresh_and_never_after_it_ended() {
        let live = LiveInput::new(0.05);
        let mut src = Source::Live {
            input: live.clone(),
            shaper: C4Shaper::new(0.03, 60.0, 8.0, 1.0).expect("shaper"),
        };
        // No target yet: nothing.
        assert!(src.jet(10.0, 0.02).is_none());
        live.set(2.0, 10.0);
        let j = src.jet(10.02, 0.02).expect("a sample");
        assert!(j.value() > 1.0 && j.value() < 2.0, "{j:?}");
        // Silent for longer than the stale time: ended for good, even if set again.
        assert!(src.jet(10.1, 0.02).is_none());
        assert_eq!(live.ended(), Some(crate::station::LiveEnd::Stale));
        live.set(2.0, 10.1);
        assert!(src.jet(10.11, 0.02).is_none());
        // Ended explicitly.
        let live = LiveInput::new(0.05);
        live.set(2.0, 0.0);
        live.end();
        assert_eq!(live.ended(), Some(crate::station::LiveEnd::Ended));
    }

    #[test]
    fn the_realtime_sim_engages_then_leans_from_the_touch_down_and_lets_go_at_the_end() {
        let profile = ForceProfile::Constant {
            force_n: 2.0,
            duration_s: 1.0,
        };
        let mapping = MappingConfig::default();
        let mut sim = RealtimeSim::new(
            SimDeviceConfig::default(),
            OperatorConfig::default(),
            &mapping,
            &profile,
            0.0,
            Some(0.5),
        );
        let now = unix_now_s();
        assert!(sim.read().expect("plugged").buttons.engage);
        sim.contact_seen(now);
        assert_eq!(sim.intended_n(now + 0.5), Some(2.0));
        // Unplugged half a second after the touch-down.
        sim.epoch_s -= 0.6;
        assert!(matches!(sim.read(), Err(DeviceError::Disconnected(_))));
    }
}
