//! One unattended force-tracking task flown from the ground over the live link: wait for
//! the vehicle, align (the agent advances to approach and into contact by itself), stream
//! the profile from first contact, retreat, and score it from the telemetry as the
//! lockstep runner scores its trace (the paper's M, μ, σ over t0 + start .. t0 + end).

use crate::station::{wait_for, Source, Station};
use aerotouch_link::tracing::warn;
use aerotouch_link::unix_now_s;
use aerotouch_proto::message::{ControlTelemetry, LatencyStats, SimTruth, StateTelemetry};
use aerotouch_proto::metrics::{Metrics, MetricsAccumulator};
use aerotouch_proto::shaping::C4Shaper;
use aerotouch_proto::{ForceProfile, Mode, ModeCommand};
use anyhow::{bail, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What f_d the flight streams from first contact.
#[derive(Debug, Clone)]
pub enum Plan {
    Profile(ForceProfile),
    /// Targets over time (a CSV file), shaped to C⁴ on the ground.
    Table {
        rows: Vec<(f64, f64)>,
        shaper: C4Shaper,
    },
}

impl Plan {
    fn start_force(&self) -> f64 {
        match self {
            Plan::Profile(p) => p.eval(0.0).value(),
            Plan::Table { shaper, .. } => shaper.jet().value(),
        }
    }

    /// How long to stream: the profile's duration, or the table's last time plus the
    /// shaper's settling (12 τ).
    pub fn duration_s(&self) -> f64 {
        match self {
            Plan::Profile(p) => p.duration_s(),
            Plan::Table { rows, shaper } => rows.last().map_or(0.0, |r| r.0) + 12.0 * shaper.tau_s(),
        }
    }

    /// The stream of this plan started at `start_s` (ground clock).
    pub fn source(&self, start_s: f64) -> Source {
        match self {
            Plan::Profile(profile) => Source::Profile {
                profile: profile.clone(),
                start_s,
            },
            Plan::Table { rows, shaper } => Source::Table {
                rows: rows.clone(),
                start_s,
                shaper: shaper.clone(),
            },
        }
    }
}

#[derive(Debug, Clone)]
pub struct FlyOptions {
    pub plan: Plan,
    /// The metric window after first contact, s.
    pub window_s: (f64, f64),
    /// How long to wait for the vehicle to be ready (features, flight controller armed in
    /// offboard), and for contact after the align command.
    pub ready_timeout: Duration,
    pub contact_timeout: Duration,
    /// Progress lines on stderr every this many seconds.
    pub progress_every_s: f64,
    /// Take the vehicle's command lease from the ground that holds it (otherwise such a
    /// vehicle is an error: it is another operator's).
    pub take_over: bool,
    /// Several vehicles' profiles start together ([`fly_fleet`]); None: at contact.
    pub common_start: Option<Arc<CommonStart>>,
}

/// A profile started on several vehicles at one time: each vehicle arrives in contact (or
/// drops out before it), and once every one still flying is in contact they all start at
/// the same instant, each holding the profile's first value until then.
#[derive(Debug)]
pub struct CommonStart {
    state: Mutex<StartState>,
    /// How long the first in contact waits for the others before they start without them.
    pub wait_s: f64,
}

#[derive(Debug)]
struct StartState {
    expected: usize,
    arrived: usize,
    first_arrival_s: Option<f64>,
    start_s: Option<f64>,
}

/// After the last arrival, the start is this far ahead, so that every stream has it (ground
/// clock, s).
const START_MARGIN_S: f64 = 0.1;

impl CommonStart {
    pub fn new(vehicles: usize, wait_s: f64) -> Self {
        CommonStart {
            state: Mutex::new(StartState {
                expected: vehicles,
                arrived: 0,
                first_arrival_s: None,
                start_s: None,
            }),
            wait_s,
        }
    }

    fn update(&self, f: impl FnOnce(&mut StartState)) {
        if let Ok(mut s) = self.state.lock() {
            f(&mut s);
            if s.start_s.is_none() && s.arrived >= s.expected && s.expected > 0 {
                s.start_s = Some(unix_now_s() + START_MARGIN_S);
            }
        }
    }

    /// This vehicle is in contact.
    fn arrive(&self) {
        self.update(|s| {
            s.arrived += 1;
            s.first_arrival_s.get_or_insert(unix_now_s());
        });
    }

    /// This vehicle will not arrive (it failed before contact).
    fn leave(&self) {
        self.update(|s| s.expected = s.expected.saturating_sub(1));
    }

    /// The common start, once known; after `wait_s` from the first arrival it is set for
    /// whoever is in contact then.
    fn start_s(&self) -> Option<f64> {
        let mut s = self.state.lock().ok()?;
        if s.start_s.is_none() && s.first_arrival_s.is_some_and(|t| unix_now_s() - t > self.wait_s) {
            s.start_s = Some(unix_now_s() + START_MARGIN_S);
        }
        s.start_s
    }
}

/// Leaves the common start on the way out of [`fly`] unless the vehicle arrived.
struct Arrival<'a> {
    start: Option<&'a CommonStart>,
    arrived: bool,
}

impl Arrival<'_> {
    fn arrive(&mut self) {
        if let Some(s) = self.start.filter(|_| !self.arrived) {
            s.arrive();
            self.arrived = true;
        }
    }
}

impl Drop for Arrival<'_> {
    fn drop(&mut self) {
        if let Some(s) = self.start.filter(|_| !self.arrived) {
            s.leave();
        }
    }
}

/// Flies `opts.plan` on every station at once, the profiles starting together
/// ([`CommonStart`]): one thread each. The runs in the stations' order; a vehicle that
/// failed is a run with its error as the outcome.
pub fn fly_fleet(stations: &[Arc<Station>], opts: &FlyOptions, stop: &Arc<AtomicBool>) -> Vec<FlightRun> {
    let start = Arc::new(CommonStart::new(stations.len(), opts.contact_timeout.as_secs_f64()));
    let threads: Vec<_> = stations
        .iter()
        .map(|station| {
            let (station, stop) = (station.clone(), stop.clone());
            let opts = FlyOptions {
                common_start: Some(start.clone()),
                ..opts.clone()
            };
            std::thread::spawn(move || {
                let name = station.keys.vehicle().to_string();
                fly(&station, &opts, &stop, &mut || Ok(())).unwrap_or_else(|e| {
                    eprintln!("aerotouch-ground: vehicle {name}: {e:#}");
                    FlightRun::failed(&name, &format!("{e:#}"))
                })
            })
        })
        .collect();
    threads
        .into_iter()
        .zip(stations)
        .map(|(t, s)| {
            t.join()
                .unwrap_or_else(|_| FlightRun::failed(s.keys.vehicle().as_str(), "its thread panicked"))
        })
        .collect()
}

/// The JSON run entry, with the keys of the lockstep runner's.
#[derive(Debug, Clone, Serialize)]
pub struct FlightRun {
    pub label: String,
    pub filter: &'static str,
    pub gains: BTreeMap<String, f64>,
    pub metrics: Option<Metrics>,
    pub metrics_true: Option<Metrics>,
    pub outcome: String,
    /// First contact on the shared clock, s.
    pub t0_s: Option<f64>,
    /// Telemetry rows in the window, and truth samples paired with them.
    pub samples: usize,
    pub truth_samples: usize,
    /// The agent's last figures.
    pub latency: LatencyStats,
    pub counters: aerotouch_proto::message::AgentCounters,
    pub events: Vec<ModeEvent>,
}

impl FlightRun {
    /// A vehicle's flight that ended in `error` (no telemetry scored).
    pub fn failed(vehicle: &str, error: &str) -> Self {
        FlightRun {
            label: vehicle.to_string(),
            filter: "risate",
            gains: BTreeMap::new(),
            metrics: None,
            metrics_true: None,
            outcome: format!("failed: {error}"),
            t0_s: None,
            samples: 0,
            truth_samples: 0,
            latency: LatencyStats::default(),
            counters: Default::default(),
            events: Vec::new(),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ModeEvent {
    /// Seconds after the align command.
    pub t_s: f64,
    pub mode: Mode,
}

/// The agent sees the board and has the flight controller's heartbeat and state (it asks
/// for offboard mode and arming itself once told to align).
pub fn ready(s: &Option<StateTelemetry>) -> bool {
    s.as_ref().is_some_and(|s| {
        s.control.features_fresh && s.position_m.is_some() && s.link.flight_controller_age_s.is_some_and(|a| a < 1.5)
    })
}

/// Makes sure this station may command the vehicle: free or ours, or (`take_over`) taken
/// from the ground that holds its command lease; otherwise an error naming that ground.
pub fn claim_command(
    station: &Station,
    take_over: bool,
    stop: &AtomicBool,
    health: &mut dyn FnMut() -> Result<()>,
) -> Result<()> {
    if let Some(holder) = station.commanded_by_other() {
        if !take_over {
            bail!(
                "vehicle {} is commanded by {holder} (it holds the command lease); --take-over takes command from it",
                station.keys.vehicle()
            );
        }
        station.take_over()?;
        wait_for(
            "the command lease after the takeover",
            Duration::from_secs(5),
            stop,
            health,
            || station.holds_lease(),
        )?;
        eprintln!(
            "aerotouch-ground: took command of vehicle {} over from {holder}",
            station.keys.vehicle()
        );
    }
    Ok(())
}

/// Flies `opts.profile` once. `stop` (Ctrl-C) ends it early with an error, after a retreat.
/// `health` is asked often and ends the flight with its error (a vehicle process that
/// died, in the demo).
pub fn fly(
    station: &Station,
    opts: &FlyOptions,
    stop: &AtomicBool,
    health: &mut dyn FnMut() -> Result<()>,
) -> Result<FlightRun> {
    let mut arrival = Arrival {
        start: opts.common_start.as_deref(),
        arrived: false,
    };
    // With others, each line says whose it is.
    let who = if opts.common_start.is_some() {
        format!("{}: ", station.keys.vehicle())
    } else {
        String::new()
    };
    eprintln!(
        "aerotouch-ground: waiting for vehicle {} (agent, flight controller, features)",
        station.keys.vehicle()
    );
    wait_for("the vehicle to be ready", opts.ready_timeout, stop, health, || {
        station.onboard_alive() && ready(&station.latest())
    })?;
    let gains = station
        .get_params(&[], Duration::from_secs(2))
        .map(|r| {
            r.values
                .into_iter()
                .filter_map(|(k, v)| k.strip_prefix("controller.gains.").map(|g| (g.to_string(), v)))
                .collect::<BTreeMap<_, _>>()
        })
        .unwrap_or_else(|e| {
            warn!(
                vehicle = station.keys.vehicle().as_str(),
                "could not read the agent's gains: {e:#}"
            );
            BTreeMap::new()
        });
    let filter = match (gains.get("lambda2"), gains.get("lambda3")) {
        (Some(a), Some(b)) if *a == 0.0 && *b == 0.0 => "baseline",
        _ => "risate",
    };
    claim_command(station, opts.take_over, stop, health)?;
    let start_force = opts.plan.start_force();
    station.set_source(Source::Hold(start_force));
    station.record(true);
    let commanded = unix_now_s();
    station.mode(ModeCommand::Align)?;
    eprintln!("aerotouch-ground: {who}align; the agent approaches on its own and tracks from contact");
    let mut events = Vec::new();
    let mut last_mode = Mode::Hover;
    let mut note_mode = |s: &Option<StateTelemetry>, events: &mut Vec<ModeEvent>| {
        if let Some(s) = s {
            if s.control.mode != last_mode {
                last_mode = s.control.mode;
                events.push(ModeEvent {
                    t_s: unix_now_s() - commanded,
                    mode: s.control.mode,
                });
                let why = s.mode_reason.map_or(String::new(), |r| format!(" ({})", r.as_str()));
                eprintln!(
                    "aerotouch-ground: {who}mode {}{why} at {:.2} s",
                    s.control.mode,
                    unix_now_s() - commanded
                );
            }
        }
    };
    // Taken over from here on: stop, and command nothing more (the vehicle is the other
    // ground's; its supervisor ramps down our stream's end). Held is noted whenever the
    // telemetry is looked at, from the align on.
    let held = std::cell::Cell::new(false);
    let taken_by = |station: &Station| -> Option<String> {
        held.set(held.get() || station.holds_lease());
        station.commanded_by_other().filter(|_| held.get())
    };
    let taken = |station: &Station| -> Result<()> {
        match taken_by(station) {
            Some(other) => {
                station.set_source(Source::Off);
                bail!("{other} took command of vehicle {} over", station.keys.vehicle())
            }
            None => Ok(()),
        }
    };
    let contact = wait_for("contact (mode track)", opts.contact_timeout, stop, health, || {
        let s = station.latest();
        note_mode(&s, &mut events);
        taken_by(station).is_some() || s.is_some_and(|s| s.control.mode == Mode::Track)
    })
    .and_then(|()| taken(station));
    if let Err(e) = contact {
        station.set_source(Source::Off);
        if taken_by(station).is_none() {
            let _ = station.mode(ModeCommand::Retreat);
        }
        return Err(e);
    }
    // With others: hold the profile's first value in contact until all are in contact.
    let started = match &opts.common_start {
        None => unix_now_s(),
        Some(common) => {
            arrival.arrive();
            let mut start = None;
            let waited = wait_for(
                "the common start",
                Duration::from_secs_f64(common.wait_s + 1.0),
                stop,
                health,
                || {
                    start = common.start_s();
                    start.is_some() || station.latest().is_some_and(|s| s.control.mode != Mode::Track)
                },
            )
            .and_then(|()| taken(station));
            if let Err(e) = waited {
                if taken_by(station).is_none() {
                    let _ = station.mode(ModeCommand::Retreat);
                }
                station.set_source(Source::Off);
                return Err(e);
            }
            // In contact after the others had started without it: its own start, never one
            // in the past (the profile would step).
            match start {
                Some(t) if t >= unix_now_s() => t,
                Some(_) => {
                    eprintln!("aerotouch-ground: {who}in contact after the common start; starting the profile now");
                    unix_now_s()
                }
                None => unix_now_s(),
            }
        }
    };
    station.set_source(opts.plan.source(started));
    let duration = opts.plan.duration_s();
    eprintln!(
        "aerotouch-ground: {} in contact; streaming the profile for {duration:.0} s{}",
        station.keys.vehicle(),
        if opts.common_start.is_some() {
            " from the common start"
        } else {
            ""
        }
    );
    let mut last_progress = started;
    let mut left_track: Option<f64> = None;
    while unix_now_s() - started < duration {
        std::thread::sleep(Duration::from_millis(20));
        let s = station.latest();
        note_mode(&s, &mut events);
        let now = unix_now_s();
        if let Some(s) = &s {
            if s.control.mode != Mode::Track {
                left_track = Some(now - started);
                eprintln!(
                    "aerotouch-ground: {who}the agent left track ({}) at τ = {:.2} s",
                    s.control.mode,
                    now - started
                );
                break;
            }
            if now - last_progress >= opts.progress_every_s {
                last_progress = now;
                eprintln!(
                    "aerotouch-ground: {who}τ {:5.1} / {duration:.0} s  f {:5.2} N  f_d {:5.2} N  s_z {}  f_d latency p50/p99 {}",
                    now - started,
                    s.control.force_n,
                    s.control.f_d_n,
                    s.control.s_z.map_or("-".into(), |z| format!("{z:.3}")),
                    s.latency.f_d_ms.map_or("-".into(), |l| format!("{:.2}/{:.2} ms", l[0], l[1]))
                );
            }
        }
        if stop.load(std::sync::atomic::Ordering::Relaxed) {
            break;
        }
        if let Err(e) = health().and_then(|()| taken(station)) {
            station.set_source(Source::Off);
            if taken_by(station).is_none() {
                let _ = station.mode(ModeCommand::Retreat);
            }
            return Err(e);
        }
    }
    // The retreat first, the stream on (its last value) until the agent has left track:
    // on a lossy link the retreat may arrive after a retransmission, and a stream that
    // ended first would be a lost stream to the agent.
    station.mode(ModeCommand::Retreat)?;
    let _ = wait_for(
        "the agent to leave track",
        Duration::from_secs(2),
        &AtomicBool::new(false),
        &mut || Ok(()),
        || station.latest().is_some_and(|s| s.control.mode != Mode::Track),
    );
    station.set_source(Source::Off);
    let back = wait_for(
        "the retreat to end in hover",
        Duration::from_secs(30),
        &AtomicBool::new(false),
        health,
        || {
            let s = station.latest();
            note_mode(&s, &mut events);
            s.is_some_and(|s| s.control.mode == Mode::Hover)
        },
    );
    station.record(false);
    if let Err(e) = back {
        warn!(vehicle = station.keys.vehicle().as_str(), "{e:#}");
    }
    if stop.load(std::sync::atomic::Ordering::Relaxed) {
        bail!("interrupted");
    }
    let (rows, truth) = station.recorded();
    let last = station.latest();
    let t0 = rows.iter().find(|r| r.mode == Mode::Track).map(|r| r.time_s);
    // The window counts from the profile's start: first contact, or the common start
    // (the agent's clock and the ground's agree: one host, or NTP).
    let window_from = t0.map(|t0| {
        if opts.common_start.is_some() {
            t0.max(started)
        } else {
            t0
        }
    });
    let (metrics, metrics_true, samples, truth_samples) = match window_from {
        Some(t0) => score(&rows, &truth, t0, opts.window_s),
        None => (None, None, 0, 0),
    };
    let window_end = opts.window_s.1;
    let outcome = match (t0, left_track) {
        (None, _) => "no contact".to_string(),
        (Some(_), Some(at)) if at < window_end => format!("aborted at {at:.2} s"),
        (Some(_), _) => "ok".to_string(),
    };
    Ok(FlightRun {
        label: station.keys.vehicle().to_string(),
        filter,
        gains,
        metrics,
        metrics_true,
        outcome,
        t0_s: t0,
        samples,
        truth_samples,
        latency: last.as_ref().map(|s| s.latency).unwrap_or_default(),
        counters: last.as_ref().map(|s| s.counters).unwrap_or_default(),
        events,
    })
}

/// The paper's metrics over the window on the telemetry (measured force) and on the
/// simulator's truth nearest in time to each row (when it published truth).
pub fn score(
    rows: &[ControlTelemetry],
    truth: &[SimTruth],
    t0: f64,
    window_s: (f64, f64),
) -> (Option<Metrics>, Option<Metrics>, usize, usize) {
    let in_window: Vec<&ControlTelemetry> = rows
        .iter()
        .filter(|r| r.time_s >= t0 + window_s.0 - 1e-9 && r.time_s <= t0 + window_s.1 + 1e-9)
        .collect();
    if in_window.len() < 2 {
        return (None, None, in_window.len(), 0);
    }
    let dt = (in_window[in_window.len() - 1].time_s - in_window[0].time_s) / (in_window.len() - 1) as f64;
    let mut measured = MetricsAccumulator::new(dt, in_window.len());
    let mut true_acc = MetricsAccumulator::new(dt, in_window.len());
    let mut j = 0;
    let mut paired = 0;
    for r in &in_window {
        measured.push(r.f_d_n, r.force_n, r.mode != Mode::Track || r.detached);
        while j + 1 < truth.len() && (truth[j + 1].time_s - r.time_s).abs() <= (truth[j].time_s - r.time_s).abs() {
            j += 1;
        }
        // Truth at 50 Hz: the nearest sample is within 10 ms when it is there at all.
        if let Some(t) = truth.get(j).filter(|t| (t.time_s - r.time_s).abs() <= 0.02) {
            true_acc.push(r.f_d_n, t.axial_force_n, !t.in_contact);
            paired += 1;
        }
    }
    let true_metrics = if paired * 10 >= in_window.len() * 9 {
        true_acc.finish()
    } else {
        None
    };
    (measured.finish(), true_metrics, in_window.len(), paired)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scoring_takes_the_window_and_pairs_truth_by_time() {
        let rows: Vec<ControlTelemetry> = (0..3000)
            .map(|k| {
                let t = 100.0 + f64::from(k) * 0.01;
                ControlTelemetry {
                    f_d_n: 2.0,
                    force_n: if k % 2 == 0 { 1.5 } else { 2.5 },
                    ..ControlTelemetry::at_rest(t, Mode::Track)
                }
            })
            .collect();
        let truth: Vec<SimTruth> = (0..3000)
            .map(|k| SimTruth {
                time_s: 100.003 + f64::from(k) * 0.01,
                axial_force_n: 2.25,
                in_contact: true,
                position_m: [0.0; 3],
                penetration_m: 0.0,
            })
            .collect();
        let (m, t, n, paired) = score(&rows, &truth, 100.0, (5.0, 25.0));
        let m = m.expect("metrics");
        assert!((m.mean_abs_error_n - 0.5).abs() < 1e-12 && (m.max_abs_error_n - 0.5).abs() < 1e-12);
        assert_eq!(m.contact_lost_s, 0.0);
        assert!((1999..=2002).contains(&n), "{n}");
        assert_eq!(paired, n);
        assert!((t.expect("truth").mean_abs_error_n - 0.25).abs() < 1e-12);
        // No truth: no true metrics.
        assert!(score(&rows, &[], 100.0, (5.0, 25.0)).1.is_none());
    }
}
