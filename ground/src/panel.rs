//! The web panel's server (docs/panel.md is its API): the static files in `web/static/`,
//! JSON reads and token-guarded commands for each of the station's vehicles and for all of
//! them at once, and a WebSocket per browser that pushes one vehicle's telemetry, features
//! and camera thumbnails and the whole fleet's overview. The server holds the state, so
//! every browser sees the same thing.
//!
//! Two tokens: the command token (reads and commands) and a read-only one for observers.
//! Everything under `/api/` needs one of them; the page's own files do not (they hold no
//! data).
//!
//! Threads: a hub per vehicle takes what its station hears ([`Station::tap`]), keeps the
//! snapshot and the plot history and broadcasts to the WebSocket clients watching it; a
//! fleet thread broadcasts every vehicle's summary twice a second; a one-thread Tokio
//! runtime runs axum behind [`http`]'s connection guard (a cap, a share per address, header
//! and idle timeouts, Host and Origin checks, security headers). Commands call the stations
//! on Tokio's blocking pool.

mod http;

pub use http::Hardening;

use crate::station::{Source, Station, Update};
use crate::viewer::GeometryWatch;
use aerotouch_link::tracing::{error, info};
use aerotouch_proto::message::{FeaturesTelemetry, StateTelemetry};
use aerotouch_proto::{ForceProfile, Mode, ModeCommand};
use aerotouch_viz::Throttle;
use anyhow::{anyhow, Context, Result};
use axum::body::Bytes;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Request, State};
use axum::http::{HeaderMap, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Extension, Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::broadcast;

/// Pushes to the browsers: state at most this often, features at most this often.
pub const STATE_PUSH_HZ: f64 = 50.0;
pub const FEATURES_PUSH_HZ: f64 = 15.0;
/// A haptic device's status (`aerotouch-ground haptic`), at most this often.
pub const HAPTIC_PUSH_HZ: f64 = 10.0;
/// The fleet overview's rate.
pub const FLEET_PUSH_HZ: f64 = 2.0;
/// Plot history kept (s) and its rate (rows per second).
pub const HISTORY_S: f64 = 60.0;
pub const HISTORY_HZ: f64 = 50.0;
/// A vehicle's link is `late` in the overview when its latest telemetry arrived longer
/// ago than this (the agent sends it at 25 Hz).
pub const LINK_LATE_S: f64 = 0.5;
/// Events kept for `/api/vehicles/{vehicle}/state`.
const EVENTS_KEPT: usize = 50;
/// The largest message a browser may send on the WebSocket.
const WS_MAX_MESSAGE_BYTES: usize = 4096;
/// Camera thumbnails are the frame shrunk by this factor.
const THUMBNAIL_DIVISOR: usize = 4;
/// The WebSocket subprotocol the panel speaks; a browser, which cannot set headers on a
/// WebSocket, sends its token as a second one, `aerotouch.token.<token>`.
pub const WS_PROTOCOL: &str = "aerotouch";
const WS_TOKEN_PROTOCOL: &str = "aerotouch.token.";

/// What the panel checks commands against (the agent checks them again).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Limits {
    pub max_force_n: f64,
    pub lambda1: f64,
    /// The shaper's stage time constant for live targets, s.
    pub tau_s: f64,
    /// How a gamepad's trigger maps to f_d (the browser maps it: docs/panel.md).
    pub gamepad: aerotouch_haptic::gamepad::PadMapping,
}

#[derive(Debug, Clone)]
pub struct PanelConfig {
    pub addr: SocketAddr,
    pub web_root: PathBuf,
    /// Reads and commands: the operator's.
    pub token: String,
    /// Reads only: an observer's.
    pub read_token: String,
    pub limits: Limits,
    pub hardening: Hardening,
}

/// What a request's token lets it do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
enum Access {
    Read,
    Command,
}

/// A running panel server; dropping it stops it.
#[derive(Debug)]
pub struct Panel {
    /// Where it listens (the port is the real one when 0 was asked for).
    pub addr: SocketAddr,
    stop: Arc<AtomicBool>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

/// A fresh random token: 128 bits from the OS, as hex.
pub fn new_token() -> Result<String> {
    use std::io::Read;
    let mut bytes = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut bytes))
        .context("reading /dev/urandom for the panel token")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

#[derive(Debug, Default)]
struct Counters {
    accepted: AtomicU64,
    refused: AtomicU64,
    unauthorized: AtomicU64,
    clients: AtomicU64,
}

#[derive(Debug, Clone, Copy, Serialize)]
struct HistoryRow {
    t: f64,
    f: f64,
    f_d: f64,
    s_z: Option<f64>,
    s_z_d: f64,
}

/// The latest telemetry: the agent's stamp, when it arrived here (both Unix s), the body.
#[derive(Debug, Clone)]
struct Latest {
    stamp_s: f64,
    received_s: f64,
    body: Arc<StateTelemetry>,
}

/// Telemetry messages per second, over windows of two seconds.
#[derive(Debug, Default)]
struct RateMeter {
    since_s: Option<f64>,
    count: u64,
    hz: Option<f64>,
}

impl RateMeter {
    fn tick(&mut self, now_s: f64) {
        let since = *self.since_s.get_or_insert(now_s);
        self.count += 1;
        if now_s - since >= 2.0 {
            self.hz = Some(self.count as f64 / (now_s - since));
            (self.since_s, self.count) = (Some(now_s), 0);
        }
    }
}

#[derive(Debug, Default)]
struct Snapshot {
    latest: Option<Latest>,
    features: Option<FeaturesTelemetry>,
    history: VecDeque<HistoryRow>,
    agent_connected: bool,
    rate: RateMeter,
}

/// One vehicle as the panel holds it: its station, what it last heard, and the channel to
/// the browsers watching it.
#[derive(Debug)]
struct Vehicle {
    name: String,
    station: Arc<Station>,
    snapshot: Mutex<Snapshot>,
    out: broadcast::Sender<Message>,
}

#[derive(Debug, Clone)]
struct Event {
    time_s: f64,
    /// The vehicle it is about; None for the panel's own (a refused request).
    vehicle: Option<String>,
    text: String,
}

impl Event {
    fn json(&self) -> Value {
        json!({"time_s": self.time_s, "vehicle": self.vehicle, "text": self.text})
    }
}

#[derive(Debug)]
struct Shared {
    /// In name order.
    vehicles: Vec<Arc<Vehicle>>,
    /// The name this station commands as (the same for every vehicle).
    identity: String,
    token: String,
    read_token: String,
    limits: Limits,
    counters: Counters,
    connections: Arc<http::ConnectionCounters>,
    hosts: Vec<String>,
    events: Mutex<VecDeque<Event>>,
    /// Events and the fleet overview, to every browser.
    fleet_out: broadcast::Sender<Message>,
    /// When a refusal was last put in the event list, and how many have not been since.
    refusals: Mutex<(Option<f64>, u64)>,
}

impl Shared {
    fn vehicle(&self, name: &str) -> Result<Arc<Vehicle>, Response> {
        self.vehicles.iter().find(|v| v.name == name).cloned().ok_or_else(|| {
            let names: Vec<&str> = self.vehicles.iter().map(|v| v.name.as_str()).collect();
            reply(
                StatusCode::NOT_FOUND,
                json!({"ok": false, "error": format!(
                    "no vehicle `{}` on this panel (its vehicles: {})",
                    http::clip(name),
                    names.join(", ")
                )}),
            )
        })
    }

    /// A refused request: always in the log, in the event list at most once a second (a
    /// flood of refusals would push the real events out of its 50), saying how many were
    /// left out since the last one shown.
    fn refusal(&self, text: String) {
        let now = aerotouch_link::unix_now_s();
        let left_out = self.refusals.lock().map_or(Some(0), |mut r| {
            if r.0.is_some_and(|t| now - t < 1.0) {
                r.1 += 1;
                None
            } else {
                r.0 = Some(now);
                Some(std::mem::take(&mut r.1))
            }
        });
        match left_out {
            Some(0) => self.event(None, text),
            Some(n) => self.event(
                None,
                format!("{text} (and {n} more refused since the last shown; all are in the log)"),
            ),
            None => info!(panel = true, "{text}"),
        }
    }

    /// An event for the panel's list, and the same event in the log.
    fn event(&self, vehicle: Option<&Vehicle>, text: String) {
        let now = aerotouch_link::unix_now_s();
        match vehicle {
            Some(v) => {
                let mode = v.mode();
                info!(vehicle = v.name.as_str(), mode, panel = true, "{text}");
            }
            None => info!(panel = true, "{text}"),
        }
        let event = Event {
            time_s: now,
            vehicle: vehicle.map(|v| v.name.clone()),
            text,
        };
        let msg = json!({"type": "event", "time_s": now, "vehicle": event.vehicle, "text": event.text});
        if let Ok(mut events) = self.events.lock() {
            events.push_back(event);
            while events.len() > EVENTS_KEPT {
                events.pop_front();
            }
        }
        let _ = self.fleet_out.send(Message::Text(msg.to_string().into()));
    }

    fn ground(&self, v: &Vehicle) -> Value {
        let (received, rejected) = v.station.telemetry_counts();
        let (c, n) = (&self.counters, &self.connections);
        json!({
            "identity": self.identity,
            "f_d_source": v.station.source_name(),
            "telemetry_received": received,
            "telemetry_rejected": rejected,
            "commands_accepted": c.accepted.load(Ordering::Relaxed),
            "commands_refused": c.refused.load(Ordering::Relaxed),
            "unauthorized": c.unauthorized.load(Ordering::Relaxed),
            "clients": c.clients.load(Ordering::Relaxed),
            "forbidden": n.forbidden.load(Ordering::Relaxed),
            "connections_open": n.open.load(Ordering::Relaxed),
            "connections_refused": n.refused.load(Ordering::Relaxed),
            "connections_refused_per_address": n.refused_per_address.load(Ordering::Relaxed),
            "connections_timed_out": n.timed_out.load(Ordering::Relaxed),
            "updates_dropped": v.station.updates_dropped(),
        })
    }

    fn events(&self) -> Vec<Value> {
        self.events
            .lock()
            .map(|e| e.iter().map(Event::json).collect())
            .unwrap_or_default()
    }

    fn state(&self, v: &Vehicle, access: Access) -> Value {
        let s = v.snapshot.lock();
        let (latest, features, connected) = match &s {
            Ok(s) => (s.latest.clone(), s.features.clone(), s.agent_connected),
            Err(_) => (None, None, false),
        };
        drop(s);
        json!({
            "vehicle": v.name,
            "vehicles": self.names(),
            "access": access,
            "agent_connected": connected,
            "telemetry": latest.as_ref().map(|l| &*l.body),
            "telemetry_stamp_s": latest.as_ref().map(|l| l.stamp_s),
            "features": features,
            "ground": self.ground(v),
            "limits": self.limits,
            "events": self.events(),
        })
    }

    fn names(&self) -> Vec<&str> {
        self.vehicles.iter().map(|v| v.name.as_str()).collect()
    }

    /// The fleet overview: each vehicle's mode, force and link health.
    fn fleet(&self, access: Option<Access>) -> Value {
        let now = aerotouch_link::unix_now_s();
        let vehicles: Vec<Value> = self.vehicles.iter().map(|v| v.summary(now, &self.identity)).collect();
        let mut out = json!({"type": "fleet", "time_s": now, "identity": self.identity, "vehicles": vehicles});
        if let Some(a) = access {
            out["access"] = json!(a);
        }
        out
    }
}

impl Vehicle {
    fn mode(&self) -> &'static str {
        self.snapshot
            .lock()
            .ok()
            .and_then(|s| s.latest.as_ref().map(|l| l.body.control.mode.as_str()))
            .unwrap_or("unknown")
    }

    fn history(&self) -> Value {
        let s = self.snapshot.lock();
        let rows: Vec<HistoryRow> = s.map(|s| s.history.iter().copied().collect()).unwrap_or_default();
        json!({
            "t": rows.iter().map(|r| r.t).collect::<Vec<_>>(),
            "f": rows.iter().map(|r| r.f).collect::<Vec<_>>(),
            "f_d": rows.iter().map(|r| r.f_d).collect::<Vec<_>>(),
            "s_z": rows.iter().map(|r| r.s_z).collect::<Vec<_>>(),
            "s_z_d": rows.iter().map(|r| r.s_z_d).collect::<Vec<_>>(),
        })
    }

    /// One row of the fleet overview at `now_s`.
    fn summary(&self, now_s: f64, identity: &str) -> Value {
        let s = self.snapshot.lock();
        let (latest, connected, hz) = match &s {
            Ok(s) => (s.latest.clone(), s.agent_connected, s.rate.hz),
            Err(_) => (None, false, None),
        };
        drop(s);
        let age = latest.as_ref().map(|l| now_s - l.received_s);
        let tel = latest.as_ref().map(|l| &*l.body);
        let ground_age = tel.and_then(|t| t.link.ground_age_s);
        let health = match age {
            _ if !connected => "lost",
            None => "no telemetry",
            Some(a) if a > LINK_LATE_S => "late",
            Some(_) => "ok",
        };
        let holder = tel.and_then(|t| t.lease.holder.clone());
        json!({
            "vehicle": self.name,
            "agent_connected": connected,
            "mode": tel.map(|t| t.control.mode.as_str()),
            "safing": tel.and_then(|t| t.safing),
            "f_d_source": tel.map(|t| t.f_d_source),
            "force_n": tel.map(|t| t.control.force_n),
            "f_d_n": tel.map(|t| t.control.f_d_n),
            "in_contact": tel.map(|t| t.control.in_contact),
            "lease_holder": holder,
            "commanded_here": holder.as_deref() == Some(identity),
            "link": {
                "health": health,
                "telemetry_age_s": age.filter(|_| connected),
                // No telemetry for two windows: no rate to speak of.
                "telemetry_hz": if age.is_some_and(|a| a < 4.0) { hz } else { Some(0.0) },
                "delay_s": latest.as_ref().map(|l| l.received_s - l.stamp_s),
                "ground_age_s": ground_age,
                "f_d_ms": tel.and_then(|t| t.latency.f_d_ms),
            },
        })
    }
}

impl Panel {
    /// Binds `cfg.addr` and serves `stations` (one per vehicle) until dropped.
    pub fn start(stations: &[Arc<Station>], cfg: PanelConfig) -> Result<Panel> {
        anyhow::ensure!(!stations.is_empty(), "the panel needs a vehicle");
        anyhow::ensure!(
            cfg.web_root.join("index.html").is_file(),
            "the panel's files are not in {} (no index.html); give --web-root DIR",
            cfg.web_root.display()
        );
        anyhow::ensure!(
            !cfg.token.is_empty() && !cfg.read_token.is_empty() && cfg.token != cfg.read_token,
            "the panel's command and read tokens must be two different, non-empty ones"
        );
        let listener = std::net::TcpListener::bind(cfg.addr).with_context(|| {
            format!(
                "the panel cannot listen on {} (in use? try --panel 127.0.0.1:0)",
                cfg.addr
            )
        })?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let mut vehicles: Vec<Arc<Vehicle>> = stations
            .iter()
            .map(|station| {
                Arc::new(Vehicle {
                    name: station.keys.vehicle().to_string(),
                    station: station.clone(),
                    snapshot: Mutex::new(Snapshot::default()),
                    out: broadcast::channel(256).0,
                })
            })
            .collect();
        vehicles.sort_by(|a, b| a.name.cmp(&b.name));
        vehicles.dedup_by(|a, b| a.name == b.name);
        let shared = Arc::new(Shared {
            identity: stations[0].identity.clone(),
            vehicles,
            token: cfg.token,
            read_token: cfg.read_token,
            limits: cfg.limits,
            counters: Counters::default(),
            connections: Arc::default(),
            hosts: cfg.hardening.hosts.clone(),
            events: Mutex::new(VecDeque::new()),
            fleet_out: broadcast::channel(256).0,
            refusals: Mutex::new((None, 0)),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        for v in &shared.vehicles {
            let (shared, v, stop, updates) = (shared.clone(), v.clone(), stop.clone(), v.station.tap(1024));
            // The panel draws the camera's features for as long as it serves.
            let features = v.station.want_features()?;
            threads.push(
                std::thread::Builder::new()
                    .name(format!("panel hub {}", v.name))
                    .spawn(move || {
                        let _features = features;
                        hub(&shared, &v, &updates, &stop)
                    })?,
            );
        }
        {
            let (shared, stop) = (shared.clone(), stop.clone());
            threads.push(std::thread::Builder::new().name("panel fleet".into()).spawn(move || {
                let period = Duration::from_secs_f64(1.0 / FLEET_PUSH_HZ);
                while !stop.load(Ordering::Relaxed) {
                    std::thread::sleep(period);
                    if shared.fleet_out.receiver_count() > 0 {
                        let msg = shared.fleet(None).to_string();
                        let _ = shared.fleet_out.send(Message::Text(msg.into()));
                    }
                }
            })?);
        }
        let (shutdown, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
        let app = Router::new()
            .route(
                "/api/vehicles",
                get(
                    |State(sh): State<Arc<Shared>>, Extension(access): Extension<Access>| async move {
                        Json(sh.fleet(Some(access)))
                    },
                ),
            )
            .route("/api/profiles", get(|| async { Json(profile_defaults()) }))
            .route("/api/fleet/mode", fleet_command("mode (all vehicles)", mode_one))
            .route("/api/fleet/profile/start", post(fleet_profile_start))
            .route("/api/fleet/estop", fleet_command("E-STOP (all vehicles)", estop_one))
            .route("/api/vehicles/{vehicle}/state", get(state))
            .route("/api/vehicles/{vehicle}/history", get(history))
            .route(
                "/api/vehicles/{vehicle}/params",
                get(get_params).merge(vehicle_command("params", set_params_one)),
            )
            .route("/api/vehicles/{vehicle}/ws", get(ws))
            .route("/api/vehicles/{vehicle}/mode", vehicle_command("mode", mode_one))
            .route(
                "/api/vehicles/{vehicle}/profile/start",
                vehicle_command("profile start", |sh, v, b: &ProfileBody| {
                    start_profile(sh, v, &b.0, aerotouch_link::unix_now_s())
                }),
            )
            .route(
                "/api/vehicles/{vehicle}/profile/stop",
                vehicle_command("profile stop", profile_stop_one),
            )
            .route("/api/vehicles/{vehicle}/force", vehicle_command("force", force_one))
            .route("/api/vehicles/{vehicle}/estop", vehicle_command("E-STOP", estop_one))
            .route(
                "/api/vehicles/{vehicle}/lease/take-over",
                vehicle_command("take over", take_over_one),
            )
            .fallback_service(tower_http::services::ServeDir::new(&cfg.web_root))
            .layer(axum::middleware::from_fn_with_state(shared.clone(), guard))
            .layer(axum::middleware::from_fn(http::security_headers))
            .with_state(shared.clone());
        let (hardening, connections) = (cfg.hardening, shared.connections.clone());
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .context("the panel's runtime")?;
        threads.push(std::thread::Builder::new().name("panel http".into()).spawn(move || {
            runtime.block_on(async move {
                let listener = match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => l,
                    Err(e) => {
                        error!("panel: {e}");
                        return;
                    }
                };
                http::serve(listener, app, hardening, connections, async {
                    let _ = shutdown_rx.await;
                })
                .await;
            });
        })?);
        Ok(Panel {
            addr,
            stop,
            shutdown: Some(shutdown),
            threads,
        })
    }
}

impl Drop for Panel {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(s) = self.shutdown.take() {
            let _ = s.send(());
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Keeps `v`'s snapshot and history, and broadcasts to its clients at the push rates.
fn hub(sh: &Shared, v: &Vehicle, updates: &std::sync::mpsc::Receiver<Update>, stop: &AtomicBool) {
    let mut geometry = GeometryWatch::default();
    let mut camera = None;
    // On fixed grids, so 100 Hz telemetry with jitter still comes out at the push rate.
    let mut push = Throttle::new(STATE_PUSH_HZ);
    let mut push_features = Throttle::new(FEATURES_PUSH_HZ);
    let mut push_haptic = Throttle::new(HAPTIC_PUSH_HZ);
    let mut row = Throttle::new(HISTORY_HZ);
    let mut last_mode: Option<Mode> = None;
    while !stop.load(Ordering::Relaxed) {
        let Ok(update) = updates.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let now = aerotouch_link::unix_now_s();
        match update {
            Update::State { stamp_s, body } => {
                if let Some(g) = geometry.poll(&v.station) {
                    camera = Some(g.camera);
                }
                let mode_changed = last_mode.filter(|m| *m != body.control.mode);
                if let Ok(mut s) = v.snapshot.lock() {
                    s.agent_connected = true;
                    s.rate.tick(now);
                    if row.ready(stamp_s) {
                        s.history.push_back(HistoryRow {
                            t: stamp_s,
                            f: body.control.force_n,
                            f_d: body.control.f_d_n,
                            s_z: body.control.s_z,
                            s_z_d: body.control.s_z_d,
                        });
                        while s.history.front().is_some_and(|r| r.t < stamp_s - HISTORY_S) {
                            s.history.pop_front();
                        }
                    }
                    s.latest = Some(Latest {
                        stamp_s,
                        received_s: now,
                        body: body.clone(),
                    });
                }
                if let Some(from) = mode_changed {
                    let why = body.mode_reason.map_or(String::new(), |r| format!(" ({})", r.as_str()));
                    sh.event(
                        Some(v),
                        format!("mode {} → {}{why}", from.as_str(), body.control.mode.as_str()),
                    );
                }
                last_mode = Some(body.control.mode);
                if push.ready(now) && v.out.receiver_count() > 0 {
                    let msg = json!({
                        "type": "state",
                        "vehicle": v.name,
                        "stamp_s": stamp_s,
                        "sent_s": now,
                        "agent_connected": true,
                        "telemetry": &*body,
                        "ground": sh.ground(v),
                    });
                    let _ = v.out.send(Message::Text(msg.to_string().into()));
                }
            }
            Update::Features(mut f) => {
                if f.desired_px.is_none() {
                    let latest = v.snapshot.lock().ok().and_then(|s| s.latest.clone());
                    if let (Some(points), Some(cam), Some(l)) = (f.points_px, camera, latest) {
                        if let (Some(z), Some(e)) = (l.body.control.s_z, l.body.control.e_s_t) {
                            f.desired_px = aerotouch_viz::scene::desired_points_px(&points, z, e, &cam);
                        }
                    }
                }
                if let Ok(mut s) = v.snapshot.lock() {
                    s.features = Some(f.clone());
                }
                if push_features.ready(now) && v.out.receiver_count() > 0 {
                    let msg = json!({"type": "features", "vehicle": v.name, "features": f});
                    let _ = v.out.send(Message::Text(msg.to_string().into()));
                }
            }
            Update::Image { header, pixels } => {
                if v.out.receiver_count() > 0 {
                    if let Some(thumb) = thumbnail(header.width_px, header.height_px, &pixels) {
                        let _ = v.out.send(Message::Binary(Bytes::from(thumb)));
                    }
                }
            }
            Update::Haptic(h) => {
                if push_haptic.ready(now) && v.out.receiver_count() > 0 {
                    let msg = json!({"type": "haptic", "vehicle": v.name, "haptic": h});
                    let _ = v.out.send(Message::Text(msg.to_string().into()));
                }
            }
            Update::Agent(up) => {
                if let Ok(mut s) = v.snapshot.lock() {
                    s.agent_connected = up;
                }
                if !up {
                    geometry.reset();
                }
                sh.event(
                    Some(v),
                    format!("vehicle agent {}", if up { "connected" } else { "gone" }),
                );
            }
        }
    }
}

/// The binary thumbnail frame (docs/panel.md): "AT1G", u16 w, h, full w, full h, pixels.
fn thumbnail(width_px: u32, height_px: u32, pixels: &[u8]) -> Option<Vec<u8>> {
    let (fw, fh) = (width_px as usize, height_px as usize);
    if pixels.len() != fw * fh || fw > u16::MAX as usize || fh > u16::MAX as usize {
        return None;
    }
    let k = THUMBNAIL_DIVISOR;
    let (w, h) = (fw / k, fh / k);
    let mut out = Vec::with_capacity(12 + w * h);
    out.extend_from_slice(b"AT1G");
    for v in [w, h, fw, fh] {
        out.extend_from_slice(&(v as u16).to_le_bytes());
    }
    for y in 0..h {
        for x in 0..w {
            let mut sum = 0u32;
            for dy in 0..k {
                let row = (y * k + dy) * fw + x * k;
                sum += pixels[row..row + k].iter().map(|&p| u32::from(p)).sum::<u32>();
            }
            out.push((sum / (k * k) as u32) as u8);
        }
    }
    Some(out)
}

/// Answers 403 to a request for another host or from another site's page
/// ([`http::refusal`]); under `/api/`, 401 to one without a token (or with a wrong one) and
/// 403 to a command with the read-only token, before its body is read. What the token
/// allows goes on to the handler as an [`Access`].
async fn guard(State(sh): State<Arc<Shared>>, mut req: Request, next: Next) -> Response {
    if let Some(why) = http::refusal(req.headers(), &sh.hosts) {
        sh.connections.forbidden.fetch_add(1, Ordering::Relaxed);
        sh.refusal(format!(
            "{} {} refused: {why}",
            req.method(),
            http::clip(req.uri().path())
        ));
        return http::forbidden(&why);
    }
    if req.uri().path().starts_with("/api/") {
        let what = format!("{} {}", req.method(), http::clip(req.uri().path()));
        match access(req.headers(), &sh.token, &sh.read_token) {
            None => return unauthorized(&sh, &what),
            Some(Access::Read) if !matches!(*req.method(), axum::http::Method::GET | axum::http::Method::HEAD) => {
                sh.counters.unauthorized.fetch_add(1, Ordering::Relaxed);
                sh.refusal(format!("{what} refused: the read-only token"));
                return reply(
                    StatusCode::FORBIDDEN,
                    json!({"ok": false, "error": "this is the read-only (observer) token: commands need the command token"}),
                );
            }
            Some(a) => {
                req.extensions_mut().insert(a);
            }
        }
    }
    next.run(req).await
}

/// What the request's token allows: `Authorization: Bearer <token>`, or (a browser's
/// WebSocket) a `Sec-WebSocket-Protocol` of `aerotouch.token.<token>`; each compared in
/// constant time.
fn access(headers: &HeaderMap, token: &str, read_token: &str) -> Option<Access> {
    let bearer = headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .map(str::trim);
    let protocol = headers
        .get_all(axum::http::header::SEC_WEBSOCKET_PROTOCOL)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .find_map(|p| p.trim().strip_prefix(WS_TOKEN_PROTOCOL));
    let given = bearer.or(protocol)?;
    if same(given, token) {
        Some(Access::Command)
    } else if same(given, read_token) {
        Some(Access::Read)
    } else {
        None
    }
}

/// Equal strings, compared in time that depends on their lengths only.
fn same(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The 401 of a request without a token (or with a wrong one), counted.
fn unauthorized(sh: &Shared, what: &str) -> Response {
    sh.counters.unauthorized.fetch_add(1, Ordering::Relaxed);
    sh.refusal(format!("{what} refused: no or wrong token"));
    reply(
        StatusCode::UNAUTHORIZED,
        json!({"ok": false, "error": "the panel's API needs a token (Authorization: Bearer <token>): the command token or the read-only one, printed when the station starts"}),
    )
}

async fn state(
    State(sh): State<Arc<Shared>>,
    Extension(access): Extension<Access>,
    Path(vehicle): Path<String>,
) -> Response {
    match sh.vehicle(&vehicle) {
        Ok(v) => Json(sh.state(&v, access)).into_response(),
        Err(r) => r,
    }
}

async fn history(State(sh): State<Arc<Shared>>, Path(vehicle): Path<String>) -> Response {
    match sh.vehicle(&vehicle) {
        Ok(v) => Json(v.history()).into_response(),
        Err(r) => r,
    }
}

async fn ws(
    State(sh): State<Arc<Shared>>,
    Extension(access): Extension<Access>,
    Path(vehicle): Path<String>,
    upgrade: WebSocketUpgrade,
) -> Response {
    let v = match sh.vehicle(&vehicle) {
        Ok(v) => v,
        Err(r) => return r,
    };
    // The browser sends nothing but its answers to the pings: a large message is not one.
    upgrade
        .protocols([WS_PROTOCOL])
        .max_message_size(WS_MAX_MESSAGE_BYTES)
        .max_frame_size(WS_MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| client(socket, sh, v, access))
}

/// One browser watching `v`: its telemetry, features and thumbnails, every event and the
/// fleet overview. The camera frames are subscribed to while someone watches.
async fn client(mut socket: WebSocket, sh: Arc<Shared>, v: Arc<Vehicle>, access: Access) {
    let station = v.station.clone();
    // Zenoh's declarations block: not on the runtime's one thread.
    let images = tokio::task::spawn_blocking(move || station.want_images())
        .await
        .ok()
        .and_then(|r| {
            r.map_err(|e| error!("panel: the camera frames of {}: {e:#}", v.name))
                .ok()
        });
    let mut rx = v.out.subscribe();
    let mut fleet = sh.fleet_out.subscribe();
    sh.counters.clients.fetch_add(1, Ordering::Relaxed);
    let hello = json!({
        "type": "hello",
        "vehicle": v.name,
        "vehicles": sh.names(),
        "access": access,
        "identity": sh.identity,
        "limits": sh.limits,
        "history": v.history(),
        "fleet": sh.fleet(None),
    });
    if socket.send(Message::Text(hello.to_string().into())).await.is_ok() {
        // Pings keep a quiet link (no telemetry) inside the idle timeout; a browser answers them.
        let mut ping = tokio::time::interval(http::WS_PING);
        ping.tick().await;
        loop {
            let msg = tokio::select! {
                _ = ping.tick() => Some(Message::Ping(Bytes::new())),
                msg = rx.recv() => match msg {
                    Ok(m) => Some(m),
                    // A slow browser skips what it missed.
                    Err(broadcast::error::RecvError::Lagged(_)) => None,
                    Err(broadcast::error::RecvError::Closed) => break,
                },
                msg = fleet.recv() => match msg {
                    Ok(m) => Some(m),
                    Err(broadcast::error::RecvError::Lagged(_)) => None,
                    Err(broadcast::error::RecvError::Closed) => break,
                },
                incoming = socket.recv() => match incoming {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                    Some(Ok(_)) => None,
                },
            };
            if let Some(m) = msg {
                if socket.send(m).await.is_err() {
                    break;
                }
            }
        }
    }
    sh.counters.clients.fetch_sub(1, Ordering::Relaxed);
    let _ = tokio::task::spawn_blocking(move || drop(images)).await;
}

/// Why a command was not sent on.
#[derive(Debug)]
enum Refusal {
    /// 400: the command itself is wrong.
    Bad(String),
    /// 400: parameters the agent refused, with why.
    Rejected(BTreeMap<String, String>),
    /// 503: the vehicle cannot be reached.
    Unavailable(String),
}

impl From<anyhow::Error> for Refusal {
    fn from(e: anyhow::Error) -> Self {
        Refusal::Unavailable(format!("{e:#}"))
    }
}

fn reply(status: StatusCode, body: Value) -> Response {
    (status, Json(body)).into_response()
}

/// Which vehicles a command is for.
enum Target {
    One(Arc<Vehicle>),
    /// Every vehicle of the panel.
    All,
}

fn status_of(r: &Refusal) -> StatusCode {
    match r {
        Refusal::Bad(_) | Refusal::Rejected(_) => StatusCode::BAD_REQUEST,
        Refusal::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
    }
}

fn describe_refusal(r: Refusal) -> (String, Option<BTreeMap<String, String>>) {
    match r {
        Refusal::Bad(t) | Refusal::Unavailable(t) => (t, None),
        Refusal::Rejected(map) => {
            let why: Vec<String> = map.iter().map(|(k, v)| format!("{k}: {v}")).collect();
            (format!("nothing applied; refused {}", why.join("; ")), Some(map))
        }
    }
}

/// Checks the token, parses the body, runs `f` for the target's vehicles on the blocking
/// pool (one after the other, for `All`) and answers. Each vehicle's outcome is an event of
/// its own; `All` answers 200 only if every vehicle took it, with each one's outcome.
async fn command<B, F>(
    sh: Arc<Shared>,
    headers: &HeaderMap,
    name: &'static str,
    target: Target,
    body: &[u8],
    f: F,
) -> Response
where
    B: serde::de::DeserializeOwned + Send + 'static,
    F: Fn(&Shared, &Vehicle, &B) -> Result<Value, Refusal> + Send + 'static,
{
    if access(headers, &sh.token, &sh.read_token) != Some(Access::Command) {
        return unauthorized(&sh, name);
    }
    let body = if body.iter().all(u8::is_ascii_whitespace) {
        b"{}"
    } else {
        body
    };
    let parsed: B = match serde_json::from_slice(body) {
        Ok(b) => b,
        Err(e) => {
            sh.counters.refused.fetch_add(1, Ordering::Relaxed);
            let vehicle = match &target {
                Target::One(v) => Some(&**v),
                Target::All => None,
            };
            sh.event(vehicle, format!("{name} refused: {e}"));
            return reply(
                StatusCode::BAD_REQUEST,
                json!({"ok": false, "error": format!("{name}: {e}")}),
            );
        }
    };
    let vehicles = match &target {
        Target::One(v) => vec![v.clone()],
        Target::All => sh.vehicles.clone(),
    };
    let shared = sh.clone();
    let results = match tokio::task::spawn_blocking(move || {
        vehicles
            .iter()
            .map(|v| (v.clone(), f(&shared, v, &parsed)))
            .collect::<Vec<_>>()
    })
    .await
    {
        Ok(r) => r,
        Err(e) => {
            // Not one vehicle's answer: none of them is known to have taken it.
            error!("panel: {name} failed: {e}");
            sh.event(None, format!("{name} failed: {e}"));
            return reply(
                StatusCode::INTERNAL_SERVER_ERROR,
                json!({"ok": false, "error": format!("{name} failed: {e}")}),
            );
        }
    };
    let mut answers = serde_json::Map::new();
    let mut failed: Vec<(StatusCode, String)> = Vec::new();
    let mut one: Option<Response> = None;
    for (v, result) in results {
        match result {
            Ok(mut value) => {
                sh.counters.accepted.fetch_add(1, Ordering::Relaxed);
                let detail = value.get("event").and_then(Value::as_str).map(str::to_string);
                if value.get("quiet") != Some(&Value::Bool(true)) {
                    sh.event(Some(&v), detail.unwrap_or_else(|| name.to_string()));
                }
                if let Some(m) = value.as_object_mut() {
                    m.remove("event");
                    m.remove("quiet");
                    m.insert("ok".into(), Value::Bool(true));
                }
                one = Some(reply(StatusCode::OK, value.clone()));
                answers.insert(v.name.clone(), value);
            }
            Err(r) => {
                sh.counters.refused.fetch_add(1, Ordering::Relaxed);
                let status = status_of(&r);
                let (text, rejected) = describe_refusal(r);
                sh.event(Some(&v), format!("{name} refused: {text}"));
                let mut body = json!({"ok": false, "error": text});
                if let Some(map) = rejected {
                    body["rejected"] = json!(map);
                }
                one = Some(reply(status, body.clone()));
                failed.push((status, format!("{}: {text}", v.name)));
                answers.insert(v.name.clone(), body);
            }
        }
    }
    if matches!(target, Target::One(_)) {
        return one.unwrap_or_else(|| {
            reply(
                StatusCode::SERVICE_UNAVAILABLE,
                json!({"ok": false, "error": format!("{name}: the command failed")}),
            )
        });
    }
    match failed.first() {
        None => reply(StatusCode::OK, json!({"ok": true, "vehicles": answers})),
        Some((status, _)) => {
            let why: Vec<&str> = failed.iter().map(|(_, t)| t.as_str()).collect();
            reply(
                *status,
                json!({"ok": false, "error": why.join("; "), "vehicles": answers}),
            )
        }
    }
}

/// The route of a command for the vehicle in its path.
fn vehicle_command<B, F>(name: &'static str, f: F) -> axum::routing::MethodRouter<Arc<Shared>>
where
    B: serde::de::DeserializeOwned + Send + 'static,
    F: Fn(&Shared, &Vehicle, &B) -> Result<Value, Refusal> + Clone + Send + Sync + 'static,
{
    post(
        move |State(sh): State<Arc<Shared>>, Path(vehicle): Path<String>, headers: HeaderMap, body: Bytes| async move {
            match sh.vehicle(&vehicle) {
                Ok(v) => command(sh, &headers, name, Target::One(v), &body, f).await,
                Err(r) => r,
            }
        },
    )
}

/// The route of a command for every vehicle of the panel.
fn fleet_command<B, F>(name: &'static str, f: F) -> axum::routing::MethodRouter<Arc<Shared>>
where
    B: serde::de::DeserializeOwned + Send + 'static,
    F: Fn(&Shared, &Vehicle, &B) -> Result<Value, Refusal> + Clone + Send + Sync + 'static,
{
    post(
        move |State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes| async move {
            command(sh, &headers, name, Target::All, &body, f).await
        },
    )
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModeBody {
    command: ModeCommand,
}

fn mode_one(_: &Shared, v: &Vehicle, b: &ModeBody) -> Result<Value, Refusal> {
    v.station.mode(b.command)?;
    Ok(json!({"event": format!("mode command {}", format!("{:?}", b.command).to_lowercase())}))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Empty {}

/// A profile command: `profile` names the kind, any of its fields may follow; a field left
/// out is the operator default's (`ForceProfile::operator_defaults`, as `GET /api/profiles`
/// shows them).
#[derive(Debug)]
struct ProfileBody(ForceProfile);

impl<'de> Deserialize<'de> for ProfileBody {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let mut fields = serde_json::Map::<String, Value>::deserialize(d)?;
        let kind = match fields.remove("profile") {
            Some(Value::String(k)) => k,
            _ => return Err(D::Error::custom("missing `profile` (sine, trapezoid, constant, ramp)")),
        };
        let default = ForceProfile::operator_default(&kind)
            .ok_or_else(|| D::Error::custom(format!("unknown profile `{kind}` (sine, trapezoid, constant, ramp)")))?;
        let Ok(Value::Object(mut merged)) = serde_json::to_value(&default) else {
            return Err(D::Error::custom("the default profile does not serialize"));
        };
        for (name, value) in fields {
            if name == "kind" || !merged.contains_key(&name) {
                let known: Vec<&str> = merged.keys().filter(|k| *k != "kind").map(String::as_str).collect();
                return Err(D::Error::custom(format!(
                    "unknown field `{name}` of a {kind} profile (its fields: {})",
                    known.join(", ")
                )));
            }
            merged.insert(name, value);
        }
        serde_json::from_value(Value::Object(merged))
            .map(ProfileBody)
            .map_err(D::Error::custom)
    }
}

/// The operator's profiles and their defaults: kind → field → value.
fn profile_defaults() -> Value {
    let mut out = serde_json::Map::new();
    for p in ForceProfile::operator_defaults() {
        if let Ok(Value::Object(mut fields)) = serde_json::to_value(&p) {
            fields.remove("kind");
            out.insert(p.kind().to_string(), Value::Object(fields));
        }
    }
    Value::Object(out)
}

/// The profile on every vehicle, from one start time.
async fn fleet_profile_start(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    let start_s = aerotouch_link::unix_now_s();
    command(
        sh,
        &headers,
        "profile start (all vehicles)",
        Target::All,
        &body,
        move |sh, v, b: &ProfileBody| start_profile(sh, v, &b.0, start_s),
    )
    .await
}

fn start_profile(sh: &Shared, v: &Vehicle, profile: &ForceProfile, start_s: f64) -> Result<Value, Refusal> {
    may_stream(v)?;
    let summary = crate::check(profile, sh.limits.max_force_n, sh.limits.lambda1)
        .map_err(|e| Refusal::Bad(format!("the profile would be refused: {e}")))?;
    v.station.set_source(Source::Profile {
        profile: profile.clone(),
        start_s,
    });
    Ok(json!({
        "event": format!("profile started: {}", describe(profile)),
        "start_s": start_s,
        "duration_s": summary.duration_s,
        "min_n": summary.min_n,
        "max_n": summary.max_n,
    }))
}

fn profile_stop_one(sh: &Shared, v: &Vehicle, _: &Empty) -> Result<Value, Refusal> {
    let Some(jet) = v.station.streamed_jet() else {
        return Err(Refusal::Bad("no f_d is streaming".into()));
    };
    let held = jet.value().clamp(0.0, sh.limits.max_force_n);
    live_target(sh, v, held)?;
    Ok(json!({"event": format!("profile stopped: f_d held at {held:.2} N"), "f_d_n": held}))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ForceBody {
    f_d_n: f64,
    /// Held only this long past the last (an input that keeps sending: the gamepad), s.
    #[serde(default)]
    hold_s: Option<f64>,
}

/// The range of a held target's hold, s: at least two of the panel's sends, at most the
/// agent's own longest hold's order.
const HOLD_RANGE_S: std::ops::RangeInclusive<f64> = 0.25..=2.0;

/// Why f_d must not be streamed now: another ground commands the vehicle, or the agent is
/// latched after a trip (it would ignore it).
fn may_stream(v: &Vehicle) -> Result<(), Refusal> {
    if let Some(holder) = v.station.commanded_by_other() {
        return Err(Refusal::Bad(format!(
            "{} is commanded by {holder} (its command lease): take over first",
            v.name
        )));
    }
    v.station.agent_latched().map_or(Ok(()), |why| Err(Refusal::Bad(why)))
}

fn live_target(sh: &Shared, v: &Vehicle, f_d_n: f64) -> Result<(), Refusal> {
    may_stream(v)?;
    let l = sh.limits;
    if !(f_d_n.is_finite() && (0.0..=l.max_force_n).contains(&f_d_n)) {
        return Err(Refusal::Bad(format!(
            "f_d {f_d_n} N: must be in [0, {}] N",
            l.max_force_n
        )));
    }
    match v.station.live_target(f_d_n, l.tau_s, l.lambda1, l.max_force_n) {
        Ok(true) => Ok(()),
        Ok(false) => Err(Refusal::Bad(format!("f_d {f_d_n} N refused by the shaper"))),
        Err(e) => Err(Refusal::Bad(format!("{e:#}"))),
    }
}

fn force_one(sh: &Shared, v: &Vehicle, b: &ForceBody) -> Result<Value, Refusal> {
    let Some(hold_s) = b.hold_s else {
        live_target(sh, v, b.f_d_n)?;
        return Ok(json!({"event": format!("live f_d target {:.2} N", b.f_d_n)}));
    };
    if !(hold_s.is_finite() && HOLD_RANGE_S.contains(&hold_s)) {
        return Err(Refusal::Bad(format!(
            "hold_s {hold_s}: must be in [{}, {}] s",
            HOLD_RANGE_S.start(),
            HOLD_RANGE_S.end()
        )));
    }
    may_stream(v)?;
    let l = sh.limits;
    if !(b.f_d_n.is_finite() && (0.0..=l.max_force_n).contains(&b.f_d_n)) {
        return Err(Refusal::Bad(format!(
            "f_d {} N: must be in [0, {}] N",
            b.f_d_n, l.max_force_n
        )));
    }
    use crate::station::Held;
    match v
        .station
        .held_target(b.f_d_n, hold_s, l.tau_s, l.lambda1, l.max_force_n)
    {
        Ok(Held::Started) => {
            Ok(json!({"event": format!("held f_d target from {:.2} N (held {hold_s:.2} s past each)", b.f_d_n)}))
        }
        // The next of a stream of them: not an event of its own (the events would be
        // nothing else).
        Ok(Held::Updated) => Ok(json!({"quiet": true})),
        Ok(Held::Refused) => Err(Refusal::Bad(format!("f_d {} N refused by the shaper", b.f_d_n))),
        Err(e) => Err(Refusal::Bad(format!("{e:#}"))),
    }
}

fn estop_one(_: &Shared, v: &Vehicle, _: &Empty) -> Result<Value, Refusal> {
    v.station.stop_force();
    // Out of contact a stop has nothing to ramp down: hold where it is.
    let mode = v.station.latest().map(|s| s.control.mode);
    if matches!(mode, Some(Mode::Align | Mode::Approach)) {
        v.station.mode(ModeCommand::Hold)?;
    }
    Ok(json!({"event": "E-STOP: f_d stream stopped, force ramping down, then retreat"}))
}

fn take_over_one(_: &Shared, v: &Vehicle, _: &Empty) -> Result<Value, Refusal> {
    let from = v.station.commanded_by_other();
    v.station.take_over()?;
    Ok(
        json!({"event": format!("take over: command of {} asked for{}", v.name, from.map_or(String::new(), |f| format!(" from {f}")))}),
    )
}

async fn get_params(State(sh): State<Arc<Shared>>, Path(vehicle): Path<String>) -> Response {
    let v = match sh.vehicle(&vehicle) {
        Ok(v) => v,
        Err(r) => return r,
    };
    let result = tokio::task::spawn_blocking(move || v.station.get_params(&[], Duration::from_secs(1))).await;
    match result {
        Ok(Ok(r)) => reply(StatusCode::OK, json!({"values": r.values, "specs": r.specs})),
        Ok(Err(e)) => reply(
            StatusCode::GATEWAY_TIMEOUT,
            json!({"ok": false, "error": format!("{e:#}")}),
        ),
        Err(e) => reply(
            StatusCode::INTERNAL_SERVER_ERROR,
            json!({"ok": false, "error": e.to_string()}),
        ),
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ParamsBody {
    values: BTreeMap<String, f64>,
}

fn set_params_one(_: &Shared, v: &Vehicle, b: &ParamsBody) -> Result<Value, Refusal> {
    if b.values.is_empty() {
        return Err(Refusal::Bad("no values to set".into()));
    }
    let r = v.station.set_params(&b.values, Duration::from_secs(1))?;
    if !r.rejected.is_empty() {
        return Err(Refusal::Rejected(r.rejected));
    }
    Ok(
        json!({"event": format!("params set: {}", b.values.keys().cloned().collect::<Vec<_>>().join(", ")), "values": r.values}),
    )
}

/// A profile in words, for the event list.
fn describe(p: &ForceProfile) -> String {
    match *p {
        ForceProfile::Sine {
            mean_n,
            amplitude_n,
            period_s,
            duration_s,
        } => format!("sine {mean_n} ± {amplitude_n} N, period {period_s} s, {duration_s} s"),
        ForceProfile::Trapezoid {
            mean_n,
            amplitude_n,
            period_s,
            hold_s,
            blend_s,
        } => format!("trapezoid {mean_n} ± {amplitude_n} N, period {period_s} s, hold {hold_s} s, blend {blend_s} s"),
        ForceProfile::Constant { force_n, duration_s } => format!("constant {force_n} N, {duration_s} s"),
        ForceProfile::Ramp {
            from_n,
            to_n,
            ramp_s,
            duration_s,
        } => format!("ramp {from_n} → {to_n} N in {ramp_s} s, {duration_s} s"),
        ForceProfile::Chirp {
            mean_n,
            amplitude_n,
            start_hz,
            end_hz,
            duration_s,
            ..
        } => format!("chirp {mean_n} ± {amplitude_n} N, {start_hz} → {end_hz} Hz, {duration_s} s"),
    }
}

/// The panel's files: `web/static` of the source tree this was built from, unless given.
pub fn default_web_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../web/static")
}

/// Parses `--panel`: `off`, or an address to listen on.
pub fn parse_panel(s: &str) -> Result<Option<SocketAddr>> {
    if s == "off" {
        return Ok(None);
    }
    s.parse::<SocketAddr>()
        .map(Some)
        .map_err(|_| anyhow!("--panel {s}: `off` or an address like 127.0.0.1:8080"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thumbnails_average_blocks_and_say_their_sizes() {
        let (w, h) = (8u32, 4u32);
        let pixels: Vec<u8> = (0..32).map(|i| if i % 8 < 4 { 40 } else { 200 }).collect();
        let t = thumbnail(w, h, &pixels).expect("valid");
        assert_eq!(&t[..4], b"AT1G");
        let u16_at = |i: usize| u16::from_le_bytes([t[i], t[i + 1]]);
        assert_eq!((u16_at(4), u16_at(6), u16_at(8), u16_at(10)), (2, 1, 8, 4));
        assert_eq!(&t[12..], &[40, 200]);
        assert!(thumbnail(w, h, &pixels[1..]).is_none());
    }

    #[test]
    fn the_tokens_are_checked_exactly() {
        let mut h = HeaderMap::new();
        assert_eq!(access(&h, "abc", "xyz"), None);
        h.insert("authorization", "Bearer abc".parse().expect("header"));
        assert_eq!(access(&h, "abc", "xyz"), Some(Access::Command));
        h.insert("authorization", "Bearer xyz".parse().expect("header"));
        assert_eq!(access(&h, "abc", "xyz"), Some(Access::Read));
        for wrong in [
            "Bearer ab",
            "Bearer abd",
            "abc",
            "Bearer abcd",
            "Basic abc",
            "Bearer xy",
        ] {
            h.insert("authorization", wrong.parse().expect("header"));
            assert_eq!(access(&h, "abc", "xyz"), None, "{wrong}");
        }
        // A browser's WebSocket: the token as a subprotocol beside the panel's own.
        let mut ws = HeaderMap::new();
        ws.insert(
            "sec-websocket-protocol",
            "aerotouch, aerotouch.token.xyz".parse().expect("header"),
        );
        assert_eq!(access(&ws, "abc", "xyz"), Some(Access::Read));
        ws.insert("sec-websocket-protocol", "aerotouch.token.abc".parse().expect("header"));
        assert_eq!(access(&ws, "abc", "xyz"), Some(Access::Command));
        ws.insert("sec-websocket-protocol", "aerotouch, abc".parse().expect("header"));
        assert_eq!(access(&ws, "abc", "xyz"), None);
    }

    #[test]
    fn the_rate_meter_counts_over_two_second_windows() {
        let mut r = RateMeter::default();
        for i in 0..=50 {
            r.tick(100.0 + f64::from(i) * 0.04);
        }
        assert_eq!(r.hz, Some(25.5), "51 messages over 2 s (the first opens the window)");
    }

    #[test]
    fn profile_bodies_take_defaults_and_refuse_unknown_fields() {
        let b: ProfileBody = serde_json::from_str(r#"{"profile": "sine", "period_s": 6}"#).expect("valid");
        assert_eq!(
            b.0,
            ForceProfile::Sine {
                mean_n: 2.0,
                amplitude_n: 1.0,
                period_s: 6.0,
                duration_s: 30.0
            }
        );
        let e = serde_json::from_str::<ProfileBody>(r#"{"profile": "sine", "speed": 6}"#).unwrap_err();
        assert!(
            e.to_string().contains("amplitude_n, duration_s, mean_n, period_s"),
            "{e}"
        );
        assert!(serde_json::from_str::<ProfileBody>(r#"{"profile": "sine", "kind": "ramp"}"#).is_err());
        assert!(serde_json::from_str::<ProfileBody>(r#"{"profile": "sine", "period_s": "6"}"#).is_err());
        assert!(serde_json::from_str::<ProfileBody>(r#"{"profile": "square"}"#).is_err());
        assert!(serde_json::from_str::<ProfileBody>(r#"{"period_s": 6}"#).is_err());
        // What the form is built from: every kind a body may name, with its defaults.
        let defaults = profile_defaults();
        for p in ForceProfile::operator_defaults() {
            let fields = defaults[p.kind()].clone();
            let mut body = fields.as_object().expect("fields").clone();
            body.insert("profile".into(), p.kind().into());
            let b: ProfileBody = serde_json::from_value(Value::Object(body)).expect("the defaults parse");
            assert_eq!(b.0, p);
        }
        assert!(serde_json::from_str::<ModeBody>(r#"{"command": "land"}"#).is_err());
    }

    #[test]
    fn panel_addresses() {
        assert_eq!(parse_panel("off").expect("off"), None);
        assert!(parse_panel("127.0.0.1:8080").expect("addr").is_some());
        assert!(parse_panel("8080").is_err());
    }
}
