//! The ground station's link to one vehicle: a Zenoh session (a router by default, the
//! one the vehicle connects to), the liveliness token the agent watches, mode commands,
//! the f_d stream (a thread publishing C⁴ samples at a fixed rate from a profile, a CSV
//! table or live input through the shaper), and the telemetry it records.

use aerotouch_link::tracing::{info, warn};
use aerotouch_link::zenoh::sample::SampleKind;
use aerotouch_link::zenoh::Wait;
use aerotouch_link::{decode_sample, unix_now_s, LinkConfig, Outlet, Ticker};
use aerotouch_proto::keys::{GroundId, Keys};
use aerotouch_proto::message::{
    ContactTelemetry, ControlTelemetry, FeaturesTelemetry, ForceCommand, LeaseAction, LeaseRequest, ModeRequest,
    ParamReply, ParamRequest, SimTruth, StateTelemetry,
};
use aerotouch_proto::mode::FdSource;
use aerotouch_proto::shaping::C4Shaper;
use aerotouch_proto::wire::{Envelope, FrameHeader, Kind, Sender};
use aerotouch_proto::{ForceProfile, Jet, ModeCommand};
use anyhow::{anyhow, Context, Result};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The f_d stream's rate and each sample's hold time (the agent's watchdog: no sample for
/// this long while tracking and it ramps down).
pub const STREAM_HZ: f64 = 50.0;
pub const SAMPLE_HOLD_S: f64 = 0.25;
/// The slowest and fastest stream a station sends ([`Station::set_stream_hz`]).
pub const MIN_STREAM_HZ: f64 = 20.0;
pub const MAX_STREAM_HZ: f64 = 200.0;

/// Where the streamed f_d comes from.
#[derive(Debug, Clone)]
pub enum Source {
    /// Nothing streamed.
    Off,
    /// A constant, with zero derivatives (waiting for contact).
    Hold(f64),
    /// A profile from `start_s` (ground clock).
    Profile { profile: ForceProfile, start_s: f64 },
    /// Targets (a slider, a key) through the C⁴ shaper.
    Shaped(C4Shaper),
    /// A table of (time from `start_s`, target) through the C⁴ shaper: each target holds
    /// from its time to the next one's.
    Table {
        rows: Vec<(f64, f64)>,
        start_s: f64,
        shaper: C4Shaper,
    },
    /// A device's live target through the C⁴ shaper (a haptic handle): nothing while it
    /// has no target, and nothing ever again once it went silent or was ended.
    Live { input: Arc<LiveInput>, shaper: C4Shaper },
}

impl Source {
    /// The jet now (`dt_s` since the last call, for the shaper).
    pub(crate) fn jet(&mut self, now_s: f64, dt_s: f64) -> Option<Jet> {
        match self {
            Source::Off => None,
            Source::Hold(f) => Some(Jet::constant(*f)),
            Source::Profile { profile, start_s } => Some(profile.eval((now_s - *start_s).max(0.0))),
            Source::Shaped(s) => Some(s.step(dt_s)),
            Source::Table { rows, start_s, shaper } => {
                let tau = now_s - *start_s;
                if let Some(&(_, f)) = rows.iter().rev().find(|(t, _)| *t <= tau) {
                    shaper.set_target(f);
                }
                Some(shaper.step(dt_s))
            }
            Source::Live { input, shaper } => {
                let target = input.target(now_s)?;
                shaper.set_target(target);
                Some(shaper.step(dt_s))
            }
        }
    }
}

/// What the station hears from the vehicle, for its observers (the Rerun recorder, the
/// web panel): see [`Station::tap`].
#[derive(Debug, Clone)]
pub enum Update {
    /// A telemetry message and the agent's send time (Unix s).
    State {
        stamp_s: f64,
        body: Arc<StateTelemetry>,
    },
    Features(FeaturesTelemetry),
    /// A camera frame: its header and grey pixels.
    Image {
        header: FrameHeader,
        pixels: Arc<[u8]>,
    },
    /// The agent's liveliness token appeared (true) or went (false).
    Agent(bool),
    /// A haptic device's loop driving this vehicle from this station (`aerotouch-ground
    /// haptic`), at 50 Hz.
    Haptic(crate::haptic::HapticStatus),
}

/// The observers' queues; a full one loses the update (counted), a closed one is dropped.
#[derive(Debug, Default)]
struct Taps {
    senders: Mutex<Vec<SyncSender<Update>>>,
    dropped: AtomicU64,
}

impl Taps {
    fn send(&self, update: &Update) {
        let Ok(mut senders) = self.senders.lock() else { return };
        senders.retain(|tx| match tx.try_send(update.clone()) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) => {
                self.dropped.fetch_add(1, Ordering::Relaxed);
                true
            }
            Err(TrySendError::Disconnected(_)) => false,
        });
    }
}

#[derive(Debug, Default)]
struct Telemetry {
    latest: Option<StateTelemetry>,
    received: u64,
    /// The loop's records while recording, for scoring.
    rows: Vec<ControlTelemetry>,
    truth: Vec<SimTruth>,
    recording: bool,
}

/// A subscription that exists only while someone wants it, and how many do.
#[derive(Default)]
struct Wanted {
    wanted: usize,
    subscriber: Option<aerotouch_link::zenoh::pubsub::Subscriber<()>>,
}

impl std::fmt::Debug for Wanted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Wanted")
            .field("wanted", &self.wanted)
            .finish_non_exhaustive()
    }
}

/// An interest in an optional subscription ([`Station::want_images`],
/// [`Station::want_contact`]); the last one dropped ends it.
#[derive(Debug)]
pub struct Interest(Arc<Mutex<Wanted>>);

impl Drop for Interest {
    fn drop(&mut self) {
        if let Ok(mut w) = self.0.lock() {
            w.wanted = w.wanted.saturating_sub(1);
            if w.wanted == 0 {
                w.subscriber = None;
            }
        }
    }
}

/// The latest `telemetry/contact` report and when it arrived (Unix s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactReport {
    pub body: ContactTelemetry,
    /// The agent's send stamp and this station's arrival time, Unix s.
    pub stamp_s: f64,
    pub arrived_s: f64,
}

/// What [`Station::held_target`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Held {
    /// A new held input streams (from the jet streaming now).
    Started,
    /// The held input streaming took the new target.
    Updated,
    /// The shaper refused the target.
    Refused,
}

/// A live input's latest target ([`Source::Live`]): set by its device loop, read by the
/// stream. Once the input has been silent for longer than `stale_after_s`, or has been
/// ended, the stream streams nothing from it ever again (the agent ramps down as for a
/// lost stream): a device that comes back must be engaged anew.
#[derive(Debug)]
pub struct LiveInput {
    state: Mutex<LiveState>,
    pub stale_after_s: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct LiveState {
    /// The target and when it was set (Unix s); None: no target (disengaged).
    target: Option<(f64, f64)>,
    ended: Option<LiveEnd>,
}

/// Why a live input streams no more.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LiveEnd {
    /// Its loop set no target for longer than `stale_after_s`.
    Stale,
    /// Its loop ended it (disengaged, E-STOP, the device lost).
    Ended,
}

impl LiveInput {
    pub fn new(stale_after_s: f64) -> Arc<Self> {
        Arc::new(LiveInput {
            state: Mutex::new(LiveState::default()),
            stale_after_s,
        })
    }

    /// The target now (at `now_s`, Unix), for the stream; ignored once ended.
    pub fn set(&self, target_n: f64, now_s: f64) {
        if let Ok(mut g) = self.state.lock() {
            if g.ended.is_none() {
                g.target = Some((target_n, now_s));
            }
        }
    }

    /// Ends it: the stream sends nothing more from it.
    pub fn end(&self) {
        if let Ok(mut g) = self.state.lock() {
            g.ended.get_or_insert(LiveEnd::Ended);
            g.target = None;
        }
    }

    /// Why it streams no more (None: it still does).
    pub fn ended(&self) -> Option<LiveEnd> {
        self.state.lock().ok().and_then(|g| g.ended)
    }

    /// The target for a stream sample at `now_s`; a stale one ends the input.
    fn target(&self, now_s: f64) -> Option<f64> {
        let mut g = self.state.lock().ok()?;
        if g.ended.is_some() {
            return None;
        }
        let (target, at) = g.target?;
        if now_s - at > self.stale_after_s {
            g.ended = Some(LiveEnd::Stale);
            g.target = None;
            return None;
        }
        Some(target)
    }
}

/// Messages and payload bytes received on one key.
#[derive(Debug, Default)]
struct Count {
    messages: AtomicU64,
    bytes: AtomicU64,
}

impl Count {
    fn add(&self, bytes: usize) {
        self.messages.fetch_add(1, Ordering::Relaxed);
        self.bytes.fetch_add(bytes as u64, Ordering::Relaxed);
    }

    fn get(&self) -> Traffic {
        Traffic {
            messages: self.messages.load(Ordering::Relaxed),
            bytes: self.bytes.load(Ordering::Relaxed),
        }
    }
}

#[derive(Debug, Default)]
struct Received {
    state: Arc<Count>,
    truth: Arc<Count>,
    features: Arc<Count>,
    contact: Arc<Count>,
    image: Arc<Count>,
}

/// Messages and payload bytes (what the link carried, before its framing).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Traffic {
    pub messages: u64,
    pub bytes: u64,
}

impl std::ops::Sub for Traffic {
    type Output = Traffic;
    fn sub(self, o: Traffic) -> Traffic {
        Traffic {
            messages: self.messages.saturating_sub(o.messages),
            bytes: self.bytes.saturating_sub(o.bytes),
        }
    }
}

/// What a station received from its vehicle, by key, since it started: `telemetry/state`,
/// `sim/truth` (the simulator's, for scoring), `telemetry/features`, `telemetry/contact`
/// and `telemetry/image`. Only what a subscriber asked for crosses the link.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ReceivedTraffic {
    pub state: Traffic,
    pub truth: Traffic,
    pub features: Traffic,
    pub contact: Traffic,
    pub image: Traffic,
}

impl ReceivedTraffic {
    /// What arrived between `earlier` and this.
    pub fn since(&self, earlier: &ReceivedTraffic) -> ReceivedTraffic {
        ReceivedTraffic {
            state: self.state - earlier.state,
            truth: self.truth - earlier.truth,
            features: self.features - earlier.features,
            contact: self.contact - earlier.contact,
            image: self.image - earlier.image,
        }
    }

    pub fn total_bytes(&self) -> u64 {
        [self.state, self.truth, self.features, self.contact, self.image]
            .iter()
            .map(|t| t.bytes)
            .sum()
    }
}

pub struct Station {
    pub keys: Keys,
    /// The `sender` of this station's commands and the name of its liveliness token
    /// (`alive/ground/<identity>`): `ground-<random>`, new at every start.
    pub identity: String,
    session: aerotouch_link::zenoh::Session,
    mode_out: Mutex<Outlet>,
    lease_out: Mutex<Outlet>,
    taps: Arc<Taps>,
    telemetry: Arc<Mutex<Telemetry>>,
    onboard_alive: Arc<AtomicBool>,
    /// Telemetry messages that did not decode.
    pub rejected: Arc<AtomicU64>,
    /// What arrived from the vehicle, by key (what its link spends).
    received: Arc<Received>,
    source: Arc<Mutex<Source>>,
    /// The jet the stream sent last.
    last_jet: Arc<Mutex<Option<Jet>>>,
    stop_stream: Arc<AtomicBool>,
    streamer: Option<std::thread::JoinHandle<()>>,
    /// The stream's rate, Hz (f64 bits; [`Station::set_stream_hz`]).
    stream_hz: Arc<AtomicU64>,
    /// The input of the last [`Station::held_target`].
    held: Mutex<Option<Arc<LiveInput>>>,
    /// One-shot force commands (stop, profile) for the stream thread to send in order.
    oneshot: Arc<Mutex<Vec<ForceCommand>>>,
    /// The camera frames' subscription while a view wants them ([`Station::want_images`]).
    images: Arc<Mutex<Wanted>>,
    /// The contact reports' subscription while a haptic loop wants them, and the latest.
    contact: Arc<Mutex<Wanted>>,
    /// The camera features' subscription while a view wants them ([`Station::want_features`]).
    features: Arc<Mutex<Wanted>>,
    latest_contact: Arc<Mutex<Option<ContactReport>>>,
    _token: aerotouch_link::zenoh::liveliness::LivelinessToken,
    _subs: Vec<aerotouch_link::zenoh::pubsub::Subscriber<()>>,
}

/// `ground-` and 16 hex digits from the process's randomly seeded hasher: a station
/// restarted on the same host is another session.
fn session_identity() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    h.write_u32(std::process::id());
    format!("ground-{:016x}", h.finish())
}

impl std::fmt::Debug for Station {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Station")
            .field("vehicle", self.keys.vehicle())
            .finish_non_exhaustive()
    }
}

impl Station {
    /// A session of its own and a new identity: one vehicle.
    pub fn open(keys: Keys, link: &LinkConfig) -> Result<Self> {
        Station::attach(link.open()?, keys, &session_identity())
    }

    /// A new ground identity, `ground-<16 hex digits>` (docs/protocol.md, `seq`).
    pub fn new_identity() -> String {
        session_identity()
    }

    /// The link to `keys`' vehicle on a session shared with others (a fleet), commanding
    /// as `identity` (the same name for every vehicle of one station).
    pub fn attach(session: aerotouch_link::zenoh::Session, keys: Keys, identity: &str) -> Result<Self> {
        let telemetry = Arc::new(Mutex::new(Telemetry::default()));
        let rejected = Arc::new(AtomicU64::new(0));
        let received = Arc::new(Received::default());
        let onboard_alive = Arc::new(AtomicBool::new(false));
        let taps = Arc::new(Taps::default());
        let mut subs = Vec::new();
        {
            let (t, taps) = (telemetry.clone(), taps.clone());
            subs.push(subscribe_json(
                &session,
                keys.telemetry_state(),
                &rejected,
                &received.state,
                move |env: Envelope<StateTelemetry>| {
                    let b = env.body;
                    if let Ok(mut g) = t.lock() {
                        g.received += 1;
                        if g.recording {
                            g.rows.push(b.control);
                        }
                        g.latest = Some(b.clone());
                    }
                    taps.send(&Update::State {
                        stamp_s: env.stamp_s,
                        body: Arc::new(b),
                    });
                },
            )?);
        }
        {
            let t = telemetry.clone();
            subs.push(subscribe_json(
                &session,
                keys.sim_truth(),
                &rejected,
                &received.truth,
                move |env: Envelope<SimTruth>| {
                    if let Ok(mut g) = t.lock() {
                        if g.recording {
                            g.truth.push(env.body);
                        }
                    }
                },
            )?);
        }
        {
            let (alive, taps) = (onboard_alive.clone(), taps.clone());
            let vehicle = keys.vehicle().as_str().to_string();
            subs.push(
                session
                    .liveliness()
                    .declare_subscriber(keys.alive_onboard())
                    .history(true)
                    .callback(move |s| {
                        let up = s.kind() == SampleKind::Put;
                        if alive.swap(up, Ordering::Relaxed) != up {
                            taps.send(&Update::Agent(up));
                            info!(
                                vehicle,
                                agent = up,
                                "vehicle agent {}",
                                if up { "connected" } else { "gone" }
                            );
                        }
                    })
                    .wait()
                    .map_err(|e| anyhow!(e))?,
            );
        }
        // A new identity at every start: the agent takes a restarted sender only as a new
        // session (docs/protocol.md, `seq`). Its token tells the agent this station is
        // alive; the agent obeys only the live ground that holds its command lease.
        let identity = identity.to_string();
        let ground = GroundId::new(&identity)?;
        let token = session
            .liveliness()
            .declare_token(keys.alive_ground(&ground))
            .wait()
            .map_err(|e| anyhow!(e))?;
        let mode_out = Mutex::new(Outlet::new(&session, &keys.cmd_mode(), &identity, true)?);
        let lease_out = Mutex::new(Outlet::new(&session, &keys.cmd_lease(), &identity, true)?);
        // Samples best-effort (each supersedes the one before; a lost one is not worth
        // holding the next behind its retransmission), `stop` reliable.
        let force_out = Outlet::streaming(&session, &keys.cmd_force(), &identity)?;
        let source = Arc::new(Mutex::new(Source::Off));
        let stop_stream = Arc::new(AtomicBool::new(false));
        let oneshot = Arc::new(Mutex::new(Vec::new()));
        let last_jet = Arc::new(Mutex::new(None));
        let stream_hz = Arc::new(AtomicU64::new(STREAM_HZ.to_bits()));
        let streamer = {
            let (source, stop, oneshot, last, rate) = (
                source.clone(),
                stop_stream.clone(),
                oneshot.clone(),
                last_jet.clone(),
                stream_hz.clone(),
            );
            let vehicle = keys.vehicle().as_str().to_string();
            std::thread::Builder::new()
                .name("f_d stream".into())
                .spawn(move || stream_loop(force_out, &vehicle, &source, &oneshot, &last, &rate, &stop))?
        };
        Ok(Station {
            identity,
            keys,
            session,
            mode_out,
            lease_out,
            taps,
            telemetry,
            onboard_alive,
            rejected,
            received,
            source,
            last_jet,
            stop_stream,
            streamer: Some(streamer),
            stream_hz,
            held: Mutex::new(None),
            oneshot,
            images: Arc::default(),
            contact: Arc::default(),
            features: Arc::default(),
            latest_contact: Arc::default(),
            _token: token,
            _subs: subs,
        })
    }

    pub fn onboard_alive(&self) -> bool {
        self.onboard_alive.load(Ordering::Relaxed)
    }

    pub fn latest(&self) -> Option<StateTelemetry> {
        self.telemetry.lock().ok().and_then(|g| g.latest.clone())
    }

    pub fn mode(&self, command: ModeCommand) -> Result<()> {
        self.mode_out
            .lock()
            .map_err(|_| anyhow!("mode outlet poisoned"))?
            .put(&ModeRequest { command })
    }

    /// Subscribes to the vehicle's camera frames (`telemetry/image`) while the returned
    /// interest lives, for the views that show them (the panel while a browser watches
    /// this vehicle, Rerun): without a subscriber the vehicle's router sends none over the
    /// link (a frame is 361 kB; `fly` alone never asks).
    pub fn want_images(&self) -> Result<Interest> {
        let mut images = self.images.lock().map_err(|_| anyhow!("image subscription poisoned"))?;
        if images.subscriber.is_none() {
            let (r, taps, count) = (self.rejected.clone(), self.taps.clone(), self.received.image.clone());
            images.subscriber = Some(
                self.session
                    .declare_subscriber(self.keys.telemetry_image())
                    .callback(move |s| {
                        let bytes = s.payload().to_bytes();
                        count.add(bytes.len());
                        match FrameHeader::decode(&bytes) {
                            Ok((header, pixels)) => taps.send(&Update::Image {
                                header,
                                pixels: Arc::from(pixels),
                            }),
                            Err(_) => {
                                r.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    })
                    .wait()
                    .map_err(|e| anyhow!(e))?,
            );
        }
        images.wanted += 1;
        Ok(Interest(self.images.clone()))
    }

    /// Subscribes to the agent's contact reports (`telemetry/contact`, at the agent's
    /// `contact_hz`) while the returned interest lives, for a haptic device's reflected
    /// force ([`Station::latest_contact`]).
    pub fn want_contact(&self) -> Result<Interest> {
        let mut contact = self
            .contact
            .lock()
            .map_err(|_| anyhow!("contact subscription poisoned"))?;
        if contact.subscriber.is_none() {
            let latest = self.latest_contact.clone();
            contact.subscriber = Some(subscribe_json(
                &self.session,
                self.keys.telemetry_contact(),
                &self.rejected,
                &self.received.contact,
                move |env: Envelope<ContactTelemetry>| {
                    let report = ContactReport {
                        body: env.body,
                        stamp_s: env.stamp_s,
                        arrived_s: unix_now_s(),
                    };
                    if let Ok(mut g) = latest.lock() {
                        *g = Some(report);
                    }
                },
            )?);
        }
        contact.wanted += 1;
        Ok(Interest(self.contact.clone()))
    }

    /// Subscribes to the camera's features (`telemetry/features`) while the returned
    /// interest lives, for the views that draw them (the panel, Rerun): without a
    /// subscriber the vehicle's router sends none over the link (about 7 kB/s at the
    /// camera's rate; `fly` and `haptic` alone never ask).
    pub fn want_features(&self) -> Result<Interest> {
        let mut features = self
            .features
            .lock()
            .map_err(|_| anyhow!("features subscription poisoned"))?;
        if features.subscriber.is_none() {
            let taps = self.taps.clone();
            features.subscriber = Some(subscribe_json(
                &self.session,
                self.keys.telemetry_features(),
                &self.rejected,
                &self.received.features,
                move |env: Envelope<FeaturesTelemetry>| taps.send(&Update::Features(env.body)),
            )?);
        }
        features.wanted += 1;
        Ok(Interest(self.features.clone()))
    }

    /// The f_d stream's rate, Hz: [`STREAM_HZ`] by default, lower for a link that carries
    /// little (docs/fleet.md, "A long, lossy link"). At least [`MIN_STREAM_HZ`]: each
    /// sample is held for [`SAMPLE_HOLD_S`], so at 20 Hz it takes five lost in a row to
    /// starve the agent.
    pub fn set_stream_hz(&self, hz: f64) -> Result<()> {
        anyhow::ensure!(
            hz.is_finite() && (MIN_STREAM_HZ..=MAX_STREAM_HZ).contains(&hz),
            "the f_d stream's rate {hz} Hz: must be {MIN_STREAM_HZ}…{MAX_STREAM_HZ} Hz"
        );
        self.stream_hz.store(hz.to_bits(), Ordering::Relaxed);
        Ok(())
    }

    /// What arrived from the vehicle so far, by key.
    pub fn received(&self) -> ReceivedTraffic {
        let r = &self.received;
        ReceivedTraffic {
            state: r.state.get(),
            truth: r.truth.get(),
            features: r.features.get(),
            contact: r.contact.get(),
            image: r.image.get(),
        }
    }

    /// The latest contact report ([`Station::want_contact`]).
    pub fn latest_contact(&self) -> Option<ContactReport> {
        self.latest_contact.lock().ok().and_then(|g| *g)
    }

    /// Who holds the vehicle's command lease, as its latest telemetry says (None: free, or
    /// no telemetry yet).
    pub fn lease_holder(&self) -> Option<String> {
        self.latest().and_then(|s| s.lease.holder)
    }

    /// Whether this station commands the vehicle (holds its lease).
    pub fn holds_lease(&self) -> bool {
        self.lease_holder().as_deref() == Some(self.identity.as_str())
    }

    /// Why this station would be refused now: another ground holds the lease.
    pub fn commanded_by_other(&self) -> Option<String> {
        self.lease_holder().filter(|h| *h != self.identity)
    }

    /// Takes the vehicle's command lease from whoever holds it (an operator's explicit
    /// action; the holder sees it in the telemetry and its commands are refused after).
    pub fn take_over(&self) -> Result<()> {
        self.lease(LeaseAction::TakeOver)
    }

    fn lease(&self, action: LeaseAction) -> Result<()> {
        self.lease_out
            .lock()
            .map_err(|_| anyhow!("lease outlet poisoned"))?
            .put(&LeaseRequest { action })
    }

    /// A queue of what the station hears from now on, `depth` deep: an observer that falls
    /// behind loses updates (counted in [`Station::updates_dropped`]), never the station.
    pub fn tap(&self, depth: usize) -> Receiver<Update> {
        let (tx, rx) = std::sync::mpsc::sync_channel(depth);
        if let Ok(mut g) = self.taps.senders.lock() {
            g.push(tx);
        }
        rx
    }

    /// Hands `update` to the observers (what this station does itself: a haptic loop).
    pub(crate) fn tell(&self, update: &Update) {
        self.taps.send(update);
    }

    pub fn updates_dropped(&self) -> u64 {
        self.taps.dropped.load(Ordering::Relaxed)
    }

    /// Telemetry messages received, and those that did not decode.
    pub fn telemetry_counts(&self) -> (u64, u64) {
        let received = self.telemetry.lock().map_or(0, |g| g.received);
        (received, self.rejected.load(Ordering::Relaxed))
    }

    /// Where the streamed f_d comes from now: `off`, `hold`, `profile`, `shaped`, `table`,
    /// `live`.
    pub fn source_name(&self) -> &'static str {
        match self.source.lock().as_deref() {
            Ok(Source::Off) | Err(_) => "off",
            Ok(Source::Hold(_)) => "hold",
            Ok(Source::Profile { .. }) => "profile",
            Ok(Source::Shaped(_)) => "shaped",
            Ok(Source::Table { .. }) => "table",
            Ok(Source::Live { .. }) => "live",
        }
    }

    /// The jet the stream sent last (none while it streams nothing).
    pub fn streamed_jet(&self) -> Option<Jet> {
        self.last_jet.lock().ok().and_then(|j| *j)
    }

    pub fn set_source(&self, source: Source) {
        if let Ok(mut g) = self.source.lock() {
            *g = source;
        }
    }

    /// Why the agent would ignore f_d now: its supervisor is latched after a trip (until
    /// the next mode command). Commands that stream f_d are refused then, rather than
    /// streamed into the void.
    pub fn agent_latched(&self) -> Option<String> {
        self.latest().filter(|s| s.f_d_source == FdSource::Latched).map(|s| {
            format!(
                "the agent is latched after `{}`: it takes f_d again after the next mode command (align, approach)",
                s.safing.map_or("a trip", |t| t.as_str())
            )
        })
    }

    /// A live target (a key, a slider): the stream moves to it through the C⁴ shaper,
    /// continuing from the jet it is streaming now (or, when it streams nothing, at rest
    /// from the f_d the agent last reported), so the agent sees one smooth signal. False if
    /// refused (out of range).
    pub fn live_target(&self, target_n: f64, tau_s: f64, lambda1: f64, max_force_n: f64) -> Result<bool> {
        let from_n = self.latest().map_or(target_n, |s| s.control.f_d_n.max(0.0));
        let mut src = self.source.lock().map_err(|_| anyhow!("stream state poisoned"))?;
        if let Source::Shaped(s) = &mut *src {
            return Ok(s.set_target(target_n));
        }
        let start = self.start_jet(&src, from_n, max_force_n);
        match C4Shaper::continuing(&start, target_n, tau_s, lambda1, max_force_n)? {
            Some(s) => {
                *src = Source::Shaped(s);
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// Where a new shaper starts: the jet streaming now, or, with nothing streaming, the
    /// f_d the agent last reported (`from_n`).
    fn start_jet(&self, src: &Source, from_n: f64, max_force_n: f64) -> Jet {
        self.last_jet
            .lock()
            .ok()
            .and_then(|j| *j)
            .filter(|_| !matches!(*src, Source::Off))
            .unwrap_or(Jet::constant(from_n.clamp(0.0, max_force_n)))
    }

    /// A target from an input that must keep sending it (the panel's gamepad): shaped as
    /// [`Station::live_target`]'s, but held only `hold_s` past the last one. When they
    /// stop (the tab closed or hidden, the operator's network gone) nothing more is
    /// streamed, and the agent ramps down as for any lost stream. A held target from
    /// another input (a haptic device's) is replaced, as any target replaces it.
    pub fn held_target(&self, target_n: f64, hold_s: f64, tau_s: f64, lambda1: f64, max_force_n: f64) -> Result<Held> {
        let now_s = unix_now_s();
        let from_n = self.latest().map_or(target_n, |s| s.control.f_d_n.max(0.0));
        let mut held = self.held.lock().map_err(|_| anyhow!("held input poisoned"))?;
        let mut src = self.source.lock().map_err(|_| anyhow!("stream state poisoned"))?;
        if let (Source::Live { input, .. }, Some(mine)) = (&*src, held.as_ref()) {
            if Arc::ptr_eq(input, mine) && input.ended().is_none() {
                input.set(target_n, now_s);
                return Ok(Held::Updated);
            }
        }
        let start = self.start_jet(&src, from_n, max_force_n);
        let Some(shaper) = C4Shaper::continuing(&start, target_n, tau_s, lambda1, max_force_n)? else {
            return Ok(Held::Refused);
        };
        let input = LiveInput::new(hold_s);
        input.set(target_n, now_s);
        *held = Some(input.clone());
        *src = Source::Live { input, shaper };
        Ok(Held::Started)
    }

    /// Stops streaming and asks the agent to ramp down and detach.
    pub fn stop_force(&self) {
        self.set_source(Source::Off);
        if let Ok(mut g) = self.oneshot.lock() {
            g.push(ForceCommand::Stop);
        }
    }

    /// Starts (or stops) keeping telemetry rows and truth for scoring.
    pub fn record(&self, on: bool) {
        if let Ok(mut g) = self.telemetry.lock() {
            g.recording = on;
        }
    }

    /// The rows and truth recorded so far.
    pub fn recorded(&self) -> (Vec<ControlTelemetry>, Vec<SimTruth>) {
        self.telemetry
            .lock()
            .map(|g| (g.rows.clone(), g.truth.clone()))
            .unwrap_or_default()
    }

    /// Reads parameters from the agent (`cmd/params` queryable).
    pub fn get_params(&self, names: &[String], timeout: Duration) -> Result<ParamReply> {
        self.params(&ParamRequest::Get { names: names.to_vec() }, timeout)
    }

    /// Sets parameters on the agent: it checks each and applies all or none.
    pub fn set_params(
        &self,
        values: &std::collections::BTreeMap<String, f64>,
        timeout: Duration,
    ) -> Result<ParamReply> {
        self.params(&ParamRequest::Set { values: values.clone() }, timeout)
    }

    fn params(&self, request: &ParamRequest, timeout: Duration) -> Result<ParamReply> {
        let bytes = Sender::new(&self.identity).encode(request, unix_now_s());
        let replies = self
            .session
            .get(self.keys.cmd_params())
            .payload(bytes)
            .timeout(timeout)
            .wait()
            .map_err(|e| anyhow!(e))?;
        let reply = replies
            .recv_timeout(timeout)
            .map_err(|e| anyhow!(e))?
            .context("no answer from the agent's parameter queryable")?;
        let sample = reply
            .result()
            .map_err(|e| anyhow!("the agent answered with an error: {e:?}"))?;
        Ok(decode_sample::<ParamReply>(sample)?.body)
    }
}

impl Drop for Station {
    fn drop(&mut self) {
        self.stop_stream.store(true, Ordering::Relaxed);
        if let Some(s) = self.streamer.take() {
            let _ = s.join();
        }
        // At once, rather than when the token's withdrawal reaches the agent (both end the
        // lease; a killed station only the latter, after the link's lease).
        if self.holds_lease() {
            let _ = self.lease(LeaseAction::Release);
        }
    }
}

/// Subscribes to JSON messages of one kind on `key`; those that do not decode are counted
/// in `rejected` (the first five printed) and never handed on.
fn subscribe_json<T>(
    session: &aerotouch_link::zenoh::Session,
    key: String,
    rejected: &Arc<AtomicU64>,
    count: &Arc<Count>,
    on_message: impl Fn(Envelope<T>) + Send + Sync + 'static,
) -> Result<aerotouch_link::zenoh::pubsub::Subscriber<()>>
where
    T: serde::de::DeserializeOwned + Kind + Send + 'static,
{
    let (rejected, count) = (rejected.clone(), count.clone());
    session
        .declare_subscriber(key.clone())
        .callback(move |s| {
            count.add(s.payload().len());
            match decode_sample::<T>(&s) {
                Ok(env) => on_message(env),
                Err(e) => {
                    if rejected.fetch_add(1, Ordering::Relaxed) < 5 {
                        warn!(key = %key, error = %e, "rejected a message on {key}: {e}");
                    }
                }
            }
        })
        .wait()
        .map_err(|e| anyhow!(e))
}

#[allow(clippy::too_many_arguments)]
fn stream_loop(
    mut out: Outlet,
    vehicle: &str,
    source: &Mutex<Source>,
    oneshot: &Mutex<Vec<ForceCommand>>,
    last_jet: &Mutex<Option<Jet>>,
    rate_hz: &AtomicU64,
    stop: &AtomicBool,
) {
    let mut hz = f64::from_bits(rate_hz.load(Ordering::Relaxed));
    let mut ticker = Ticker::new(hz);
    let mut last = unix_now_s();
    while !stop.load(Ordering::Relaxed) {
        let now_hz = f64::from_bits(rate_hz.load(Ordering::Relaxed));
        if now_hz != hz {
            hz = now_hz;
            ticker = Ticker::new(hz);
        }
        ticker.wait();
        let now = unix_now_s();
        let pending: Vec<ForceCommand> = oneshot.lock().map(|mut g| std::mem::take(&mut *g)).unwrap_or_default();
        for cmd in pending {
            if let Err(e) = out.put(&cmd) {
                warn!(vehicle, "f_d stream: {e:#}");
            }
        }
        let jet = source.lock().ok().and_then(|mut s| s.jet(now, now - last));
        last = now;
        if let Ok(mut l) = last_jet.lock() {
            *l = jet;
        }
        if let Some(jet) = jet {
            let cmd = ForceCommand::Sample {
                jet: jet.0,
                hold_s: SAMPLE_HOLD_S,
            };
            if let Err(e) = out.put_latest(&cmd) {
                warn!(vehicle, "f_d stream: {e:#}");
            }
        }
    }
}

/// Waits until `done` holds (polling every 10 ms), up to `timeout`; `what` names it in the
/// error; `health` failing ends the wait with its error.
pub fn wait_for(
    what: &str,
    timeout: Duration,
    stop: &AtomicBool,
    health: &mut dyn FnMut() -> Result<()>,
    mut done: impl FnMut() -> bool,
) -> Result<()> {
    let start = std::time::Instant::now();
    while !done() {
        health()?;
        if stop.load(Ordering::Relaxed) {
            anyhow::bail!("interrupted while waiting for {what}");
        }
        if start.elapsed() > timeout {
            anyhow::bail!("timed out after {:.0} s waiting for {what}", timeout.as_secs_f64());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(())
}
