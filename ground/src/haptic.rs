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
use crate::station::{wait_for, LiveEnd, LiveInput, Source, Station};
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
/// stops for good (100 missed samples of a 1 kHz device; the agent's own hold is 0.25 s).
pub const LIVE_STALE_S: f64 = 0.1;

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
/// read (the loop's sleep jitter is the device's jitter), its clock starting at the first
/// read (when the device loop starts). The operator engages `engage_after_s` after that, means `profile` from the touch-down it sees, and lets
/// go when the profile has ended. After the touch-down, `faults` may press E-STOP or
/// unplug the device (tests of the ways a task ends).
#[derive(Debug)]
pub struct RealtimeSim {
    device: SimDevice,
    /// The Unix time of the device's t = 0 (its first read).
    epoch_s: Option<f64>,
    duration_s: f64,
    faults: SimFaults,
    unplug_at_s: Option<f64>,
}

/// What the simulated operator or device does after the touch-down, s after it.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SimFaults {
    /// The operator presses E-STOP.
    pub estop_after_s: Option<f64>,
    /// The device is unplugged.
    pub unplug_after_s: Option<f64>,
}

impl RealtimeSim {
    pub fn new(
        device: SimDeviceConfig,
        operator: OperatorConfig,
        mapping: &MappingConfig,
        profile: &ForceProfile,
        engage_after_s: f64,
        faults: SimFaults,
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
            epoch_s: None,
            duration_s: profile.duration_s(),
            faults,
            unplug_at_s: None,
        }
    }

    fn device_time(&self, unix_s: f64) -> f64 {
        unix_s - self.epoch_s.unwrap_or(unix_s)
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
        let now = unix_now_s();
        self.epoch_s.get_or_insert(now);
        let t = self.device_time(now);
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
        if let Some(after) = self.faults.estop_after_s {
            self.device.estop_at(t + after);
        }
        self.unplug_at_s = self.faults.unplug_after_s.map(|after| t + after);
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
    /// Device samples taken more than two periods after the one before.
    pub late_samples: u64,
    /// Samples whose time did not move on (a device repeating itself).
    pub repeated_samples: u64,
    /// Rows not kept (past an hour of them).
    pub rows_dropped: u64,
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
    pub fn start(driver: Box<dyn Driver>, station: Arc<Station>, opts: &HapticOptions) -> Result<DeviceLoop> {
        let limits = driver.limits();
        anyhow::ensure!(
            limits.rate_hz.is_finite() && (10.0..=10_000.0).contains(&limits.rate_hz),
            "device {}: rate {} Hz is not in [10, 10000]",
            driver.name(),
            limits.rate_hz
        );
        let mut mapping = MappingConfig {
            max_f_d_n: opts.mapping.max_f_d_n.min(opts.max_force_n),
            ..opts.mapping
        };
        let mut passivity = opts.passivity;
        if !limits.renders_force {
            // A pad: nothing to feel, no energy through the hand, and its trigger's
            // position is the command (from the device's zero, not from where it engaged).
            mapping = aerotouch_haptic::gamepad::unilateral(mapping);
            passivity.enabled = false;
        }
        let mut teleop = Teleop::new(mapping, passivity, limits.rate_hz, limits.max_force_n)
            .map_err(|e| anyhow::anyhow!("haptic {e}"))?;
        if !limits.renders_force {
            teleop = teleop.with_fixed_origin(Vector3::zeros());
        }
        let name = driver.name().to_string();
        let live = LiveInput::new(LIVE_STALE_S);
        let shared = Arc::new(LoopShared::default());
        let interest = station.want_contact()?;
        let thread = {
            let guard = LoopGuard {
                driver,
                shared: shared.clone(),
                live: live.clone(),
            };
            std::thread::Builder::new()
                .name("haptic device".into())
                .spawn(move || device_loop(guard, teleop, &station, interest, limits))?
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

/// The device loop's own: the driver, what it shares with the task, the live input. However
/// the loop ends (asked to, the device lost, a panic), the device goes limp and the live
/// input ends; an end nobody asked for is the device lost.
struct LoopGuard {
    driver: Box<dyn Driver>,
    shared: Arc<LoopShared>,
    live: Arc<LiveInput>,
}

impl Drop for LoopGuard {
    fn drop(&mut self) {
        if !self.shared.stop.load(Ordering::Relaxed) {
            if let Ok(mut l) = self.shared.lost.lock() {
                l.get_or_insert_with(|| "the device loop ended (it panicked)".to_string());
            }
        }
        let _ = self.driver.set_force(&Vector3::zeros());
        self.live.end();
    }
}

/// At most this many rows are kept (an hour at 100 Hz); later ones are counted, not kept.
const MAX_ROWS: usize = 360_000;

fn device_loop(
    mut g: LoopGuard,
    mut teleop: Teleop,
    station: &Station,
    _interest: crate::station::Interest,
    limits: DeviceLimits,
) {
    let mut ticker = Ticker::new(limits.rate_hz);
    let period = 1.0 / limits.rate_hz;
    let mut next_row_s = f64::NEG_INFINITY;
    let mut next_view_s = f64::NEG_INFINITY;
    let mut last_sample_s: Option<f64> = None;
    let mut last_handle_s: Option<f64> = None;
    let mut was_engaged = false;
    while !g.shared.stop.load(Ordering::Relaxed) {
        ticker.wait();
        let handle = match g.driver.read() {
            Ok(h) => h,
            Err(e) => {
                lose(&g.shared, &g.live, &e);
                return;
            }
        };
        let report = station.latest_contact();
        let now = unix_now_s();
        // Freshness by arrival: a report that stopped coming is not reflected, whatever
        // its delay.
        let remote = report.map(|r| Remote {
            force_n: r.body.force_n,
            in_contact: r.body.in_contact,
            age_s: (now - r.arrived_s).max(0.0),
        });
        let out = teleop.update(&handle, remote);
        if let Err(e) = g.driver.set_force(&out.passivity.force_n) {
            lose(&g.shared, &g.live, &e);
            return;
        }
        // A sample that did not move the device's time on is not a new one: it does not
        // keep the target fresh (a device that repeats itself goes stale).
        let new_sample = last_handle_s.is_none_or(|t| handle.time_s > t);
        last_handle_s = Some(handle.time_s);
        let mut contact_seen = None;
        if let Ok(mut st) = g.shared.status.lock() {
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
            if !new_sample {
                st.repeated_samples += 1;
            }
        }
        last_sample_s = Some(now);
        if now >= next_view_s {
            next_view_s = grid(next_view_s, now, VIEW_EVERY_S);
            if let Ok(st) = g.shared.status.lock() {
                station.tell(&crate::station::Update::Haptic(*st));
            }
        }
        if let Some(t) = contact_seen {
            g.driver.contact_seen(t);
        }
        // The target only while engaged; letting go (or an E-STOP) ends the live input
        // for good: the task ends.
        match out.f_d_target_n {
            Some(target) if out.engaged && new_sample => g.live.set(target, now),
            Some(_) if out.engaged => {}
            _ if was_engaged => g.live.end(),
            _ => {}
        }
        was_engaged |= out.engaged;
        if now >= next_row_s {
            next_row_s = grid(next_row_s, now, ROW_EVERY_S);
            let row = HapticRow {
                t_s: now,
                intended_n: g.driver.intended_n(now),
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
            if let Ok(mut rows) = g.shared.rows.lock() {
                if rows.len() < MAX_ROWS {
                    rows.push(row);
                } else if let Ok(mut st) = g.shared.status.lock() {
                    st.rows_dropped += 1;
                }
            }
        }
    }
}

/// The next due time on a grid of `every_s` after `due_s`, or from `now_s` when far
/// behind (a stall), so jitter does not thin the events out.
fn grid(due_s: f64, now_s: f64, every_s: f64) -> f64 {
    if now_s - due_s < every_s {
        due_s + every_s
    } else {
        now_s + every_s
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

/// Why a haptic task ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ended {
    /// The operator let go of engage: the stream stops and a `retreat` goes out (the
    /// agent ramps down as for a lost stream, and retreats).
    Released,
    /// E-STOP on the handle: the stream stops and a force `stop` goes out (and a `hold`
    /// before contact).
    Estop,
    /// The device was lost (unplugged, its service gone, its loop ended): the stream
    /// stops; in contact the agent ramps down as for a lost stream; before contact a
    /// `stop` and a `hold` go out (the agent's lost-stream rule acts only in contact).
    DeviceLost(String),
    /// The device loop set no new target for [`LIVE_STALE_S`]: as a lost device.
    Stalled,
    /// Another input on this station took the stream (`off`: the panel's E-STOP; a
    /// profile or the slider): nothing more is sent from the device.
    StreamTakenOver(&'static str),
    /// The agent left track on its own (a trip): it retreats.
    AgentLeftTrack(Mode),
    /// Ctrl-C: a `retreat`.
    Interrupted,
}

impl std::fmt::Display for Ended {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Ended::Released => write!(f, "released"),
            Ended::Estop => write!(f, "estop"),
            Ended::DeviceLost(why) => write!(f, "device lost: {why}"),
            Ended::Stalled => write!(f, "device loop stalled"),
            Ended::StreamTakenOver(by) => write!(f, "the stream was taken over on this station (now `{by}`)"),
            Ended::AgentLeftTrack(m) => write!(f, "agent left track ({m})"),
            Ended::Interrupted => write!(f, "interrupted"),
        }
    }
}

/// What the task sends when it ends.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Send {
    /// A force `stop` (the stream off first).
    pub stop_force: bool,
    /// A `hold` (before contact there is nothing to ramp down).
    pub hold: bool,
    pub retreat: bool,
}

/// What the task sees on one look.
#[derive(Debug, Clone, PartialEq)]
pub struct Observed {
    /// E-STOP presses since the operator engaged for this task.
    pub new_estops: u64,
    /// The device lost (its loop's word).
    pub lost: Option<String>,
    pub live_ended: Option<LiveEnd>,
    /// The station's stream source (`live` while the device drives).
    pub source: &'static str,
    /// The agent has tracked (contact) in this task, and its mode now.
    pub contact_seen: bool,
    pub mode: Option<Mode>,
    pub interrupted: bool,
}

/// Whether the task ends now, why, and what it sends: the first that holds of E-STOP, the
/// device lost or stalled, the stream taken by another input, a release, the agent out of
/// track after contact, Ctrl-C.
pub fn ending(o: &Observed) -> Option<(Ended, Send)> {
    let before_contact = !o.contact_seen;
    let stop_and_hold = Send {
        stop_force: true,
        hold: before_contact,
        retreat: false,
    };
    // In contact a lost device sends nothing: its stream stops, and the agent's
    // lost-stream rule ramps down, whatever else has failed on the ground.
    let lost_send = if before_contact { stop_and_hold } else { Send::default() };
    if o.new_estops > 0 {
        return Some((Ended::Estop, stop_and_hold));
    }
    if let Some(why) = &o.lost {
        return Some((Ended::DeviceLost(why.clone()), lost_send));
    }
    if o.live_ended == Some(LiveEnd::Stale) {
        return Some((Ended::Stalled, lost_send));
    }
    if o.source != "live" {
        return Some((Ended::StreamTakenOver(o.source), Send::default()));
    }
    if o.live_ended == Some(LiveEnd::Ended) {
        let retreat = Send {
            retreat: true,
            ..Send::default()
        };
        return Some((Ended::Released, retreat));
    }
    if let Some(m) = o.mode.filter(|m| o.contact_seen && *m != Mode::Track) {
        return Some((Ended::AgentLeftTrack(m), Send::default()));
    }
    if o.interrupted {
        let retreat = Send {
            retreat: true,
            ..Send::default()
        };
        return Some((Ended::Interrupted, retreat));
    }
    None
}

/// How a haptic task went, as JSON.
#[derive(Debug, Clone, Serialize)]
pub struct HapticRun {
    pub label: String,
    pub device: String,
    pub passivity: bool,
    /// `ok` (released after the window, the whole window in track), `no contact`,
    /// `ended early at … s` (released sooner), or why it ended otherwise.
    pub outcome: String,
    /// Why the task ended ([`Ended`]'s text).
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
    /// The force limit and λ1 the task used (the agent's, when it answered).
    pub max_force_n: f64,
    pub lambda1: f64,
    pub status: HapticStatus,
    pub rows: usize,
    pub counters: aerotouch_proto::message::AgentCounters,
    pub latency: aerotouch_proto::message::LatencyStats,
    /// What arrived from the vehicle from the align to the end, by key, and over how long
    /// (s): what the link spent.
    pub received: crate::station::ReceivedTraffic,
    pub received_over_s: f64,
}

/// The agent's force limit and λ1 (the stream's bounds), or `opts`' when it does not
/// answer (said once).
fn agent_bounds(station: &Station, opts: &HapticOptions) -> (f64, f64) {
    let names = ["controller.modes.force_limit_n", "controller.gains.lambda1"].map(String::from);
    match station.get_params(&names, Duration::from_secs(2)) {
        Ok(r) => match (r.values.get(&names[0]), r.values.get(&names[1])) {
            (Some(&max), Some(&l1)) => (max, l1),
            _ => (opts.max_force_n, opts.lambda1),
        },
        Err(e) => {
            warn!(
                vehicle = station.keys.vehicle().as_str(),
                "could not read the agent's force limit and λ1, using --max-force and --lambda1: {e:#}"
            );
            (opts.max_force_n, opts.lambda1)
        }
    }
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
    let (max_force_n, lambda1) = agent_bounds(station, opts);
    let opts = &HapticOptions {
        max_force_n: max_force_n.min(opts.max_force_n),
        lambda1,
        ..opts.clone()
    };
    // The shaper is checked before anything moves.
    C4Shaper::new(opts.shaper_tau_s, opts.lambda1, opts.max_force_n, 0.0)
        .context("the haptic stream's shaper (--shaper-tau must exceed the agent's 1/λ1)")?;
    let dev = DeviceLoop::start(device, station.clone(), opts)?;
    eprintln!(
        "aerotouch-ground: device {} at {:.0} Hz; hold engage to start (E-STOP on the handle stops the task)",
        dev.name, dev.limits.rate_hz
    );
    wait_for("the operator to engage", opts.engage_timeout, stop, health, || {
        dev.status().engaged || !dev.running()
    })?;
    if !dev.running() {
        bail!(
            "the device was lost before the task began: {}",
            dev.lost().unwrap_or_else(|| "its loop ended".into())
        );
    }
    // Presses from here on end the task (one made before engaging does not).
    let engaged = dev.status();
    // From the light touch, whatever the first target: a pad engaged with its trigger
    // pulled asks for more at once, and the shaper brings f_d there smoothly.
    let first = opts.mapping.min_f_d_n;
    let shaper = C4Shaper::new(opts.shaper_tau_s, opts.lambda1, opts.max_force_n, first)?;
    station.set_source(Source::Live {
        input: dev.live.clone(),
        shaper,
    });
    station.record(true);
    let received_before = station.received();
    let commanded = unix_now_s();
    if let Err(e) = station.mode(ModeCommand::Align) {
        dev.live.end();
        station.set_source(Source::Off);
        return Err(e);
    }
    eprintln!("aerotouch-ground: engaged; align (the agent approaches on its own and tracks from contact)");
    let mut last_mode = Mode::Hover;
    let mut t0: Option<f64> = None;
    let mut last_progress = commanded;
    let mut held = false;
    let ended = loop {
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
        if !station.onboard_alive() {
            // The agent is gone (its liveliness): nothing it would obey is left to send;
            // its own supervisor, or the flight controller's offboard loss, takes over.
            dev.live.end();
            station.set_source(Source::Off);
            bail!("the agent of vehicle {vehicle} is gone (its liveliness token went)");
        }
        held |= station.holds_lease();
        if let Some(other) = station.commanded_by_other().filter(|_| held) {
            dev.live.end();
            station.set_source(Source::Off);
            bail!("{other} took command of vehicle {vehicle} over");
        }
        if let Err(e) = health() {
            dev.live.end();
            let _ = station.mode(ModeCommand::Retreat);
            return Err(e);
        }
        if t0.is_none() && now - commanded > opts.contact_timeout.as_secs_f64() {
            dev.live.end();
            station.set_source(Source::Off);
            let _ = station.mode(ModeCommand::Retreat);
            bail!("no contact {:.0} s after the align", opts.contact_timeout.as_secs_f64());
        }
        // The live input's end first: the loop says why (E-STOP, lost) before it ends it.
        let live_ended = dev.live.ended();
        let st = dev.status();
        let observed = Observed {
            new_estops: st.estops - engaged.estops,
            lost: dev.lost(),
            live_ended,
            source: station.source_name(),
            contact_seen: t0.is_some(),
            mode: s.as_ref().map(|s| s.control.mode),
            interrupted: stop.load(Ordering::Relaxed),
        };
        if let Some((ended, send)) = ending(&observed) {
            if matches!(ended, Ended::StreamTakenOver(_)) {
                // Theirs now: the device only lets go of it.
                dev.live.end();
            } else {
                dev.live.end();
                if send.stop_force {
                    station.stop_force();
                }
                if send.hold {
                    station.mode(ModeCommand::Hold)?;
                }
                if send.retreat {
                    station.mode(ModeCommand::Retreat)?;
                }
            }
            break ended;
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
    eprintln!("aerotouch-ground: the task ended: {ended}");
    // Taken over: the other input drives until the vehicle is back in hover (the panel
    // lives as long as this process does), so there is no time limit but Ctrl-C.
    let wait = match ended {
        Ended::StreamTakenOver(_) => Duration::from_secs(86_400),
        _ => Duration::from_secs(30),
    };
    let never = AtomicBool::new(false);
    let wait_stop = if matches!(ended, Ended::StreamTakenOver(_)) {
        stop
    } else {
        &never
    };
    let back = wait_for("the vehicle back in hover", wait, wait_stop, health, || {
        station.latest().is_some_and(|s| s.control.mode == Mode::Hover)
    });
    // Only the device's own stream is switched off (another input's is theirs).
    if station.source_name() == "live" {
        station.set_source(Source::Off);
    }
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
    let received = station.received().since(&received_before);
    let received_over_s = unix_now_s() - commanded;
    let mut run = score_haptic(
        &vehicle,
        &name,
        opts,
        &telemetry,
        &truth,
        &rows,
        status,
        &ended,
        last.as_ref(),
    );
    run.received = received;
    run.received_over_s = received_over_s;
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
    ended: &Ended,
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
    let outcome = match (t0, ended) {
        (None, _) => "no contact".to_string(),
        (Some(t0), Ended::Released) => {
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
    let ended_by = ended.to_string();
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
        max_force_n: opts.max_force_n,
        lambda1: opts.lambda1,
        status,
        rows: rows.len(),
        counters: last.map(|s| s.counters).unwrap_or_default(),
        latency: last.map(|s| s.latency).unwrap_or_default(),
        received: Default::default(),
        received_over_s: 0.0,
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

    fn look() -> Observed {
        Observed {
            new_estops: 0,
            lost: None,
            live_ended: None,
            source: "live",
            contact_seen: false,
            mode: Some(Mode::Approach),
            interrupted: false,
        }
    }

    #[test]
    fn every_end_of_a_task_sends_what_takes_the_vehicle_off_the_surface() {
        let none = Send::default();
        let stop_hold = Send {
            stop_force: true,
            hold: true,
            retreat: false,
        };
        let stop = Send {
            hold: false,
            ..stop_hold
        };
        let retreat = Send { retreat: true, ..none };
        // Nothing to end: engaged, streaming, before and in contact.
        assert_eq!(ending(&look()), None);
        let in_track = Observed {
            contact_seen: true,
            mode: Some(Mode::Track),
            ..look()
        };
        assert_eq!(ending(&in_track), None);
        // E-STOP: a stop, and a hold before contact; first of all.
        let estop = Observed {
            new_estops: 1,
            lost: Some("x".into()),
            live_ended: Some(LiveEnd::Ended),
            ..look()
        };
        assert_eq!(ending(&estop), Some((Ended::Estop, stop_hold)));
        assert_eq!(
            ending(&Observed {
                new_estops: 1,
                ..in_track.clone()
            }),
            Some((Ended::Estop, stop))
        );
        // The device lost or stalled: in contact nothing (the agent's lost-stream rule),
        // before contact a stop and a hold (that rule acts only in contact).
        let lost = |o: &Observed| Observed {
            lost: Some("unplugged".into()),
            live_ended: Some(LiveEnd::Ended),
            ..o.clone()
        };
        assert_eq!(
            ending(&lost(&in_track)),
            Some((Ended::DeviceLost("unplugged".into()), none))
        );
        assert_eq!(
            ending(&lost(&look())),
            Some((Ended::DeviceLost("unplugged".into()), stop_hold))
        );
        let live_ended = |o: &Observed, end| Observed {
            live_ended: Some(end),
            ..o.clone()
        };
        assert_eq!(
            ending(&live_ended(&in_track, LiveEnd::Stale)),
            Some((Ended::Stalled, none))
        );
        assert_eq!(
            ending(&live_ended(&look(), LiveEnd::Stale)),
            Some((Ended::Stalled, stop_hold))
        );
        // Another input took the stream: nothing from here, even if the handle let go.
        let taken = Observed {
            source: "shaped",
            live_ended: Some(LiveEnd::Ended),
            ..in_track.clone()
        };
        assert_eq!(ending(&taken), Some((Ended::StreamTakenOver("shaped"), none)));
        // Let go: a retreat, before contact too.
        for o in [&in_track, &look()] {
            assert_eq!(ending(&live_ended(o, LiveEnd::Ended)), Some((Ended::Released, retreat)));
        }
        // The agent out of track after contact (a trip): it retreats on its own. Before
        // contact, align and approach are not an end.
        let left = Observed {
            mode: Some(Mode::Retreat),
            ..in_track.clone()
        };
        assert_eq!(ending(&left), Some((Ended::AgentLeftTrack(Mode::Retreat), none)));
        assert_eq!(
            ending(&Observed {
                mode: Some(Mode::Align),
                ..look()
            }),
            None
        );
        // Ctrl-C: a retreat.
        assert_eq!(
            ending(&Observed {
                interrupted: true,
                ..in_track
            }),
            Some((Ended::Interrupted, retreat))
        );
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
            SimFaults {
                estop_after_s: None,
                unplug_after_s: Some(0.5),
            },
        );
        let now = unix_now_s();
        assert!(sim.read().expect("plugged").buttons.engage);
        sim.contact_seen(now);
        assert_eq!(sim.intended_n(now + 0.5), Some(2.0));
        // Unplugged half a second after the touch-down.
        sim.epoch_s = sim.epoch_s.map(|e| e - 0.6);
        assert!(matches!(sim.read(), Err(DeviceError::Disconnected(_))));
    }
}
