//! The web panel's server (docs/panel.md is its API): the static files in `web/static/`,
//! JSON reads, token-guarded commands and a WebSocket that pushes telemetry, features and
//! camera thumbnails. The server holds the state, so every browser sees the same thing.
//!
//! Threads: a hub takes what the station hears ([`Station::tap`]), keeps the snapshot and
//! the plot history, and broadcasts to the WebSocket clients; a one-thread Tokio runtime
//! runs axum behind [`http`]'s connection guard (a cap, header and idle timeouts, Host and
//! Origin checks, security headers). Commands call the station on Tokio's blocking pool.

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
use axum::extract::{Request, State};
use axum::http::{HeaderMap, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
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
/// Plot history kept (s) and its rate (rows per second).
pub const HISTORY_S: f64 = 60.0;
pub const HISTORY_HZ: f64 = 50.0;
/// Events kept for `/api/state`.
const EVENTS_KEPT: usize = 50;
/// The largest message a browser may send on the WebSocket.
const WS_MAX_MESSAGE_BYTES: usize = 4096;
/// Camera thumbnails are the frame shrunk by this factor.
const THUMBNAIL_DIVISOR: usize = 4;

/// What the panel checks commands against (the agent checks them again).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Limits {
    pub max_force_n: f64,
    pub lambda1: f64,
    /// The shaper's stage time constant for live targets, s.
    pub tau_s: f64,
}

#[derive(Debug, Clone)]
pub struct PanelConfig {
    pub addr: SocketAddr,
    pub web_root: PathBuf,
    pub token: String,
    pub limits: Limits,
    pub hardening: Hardening,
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

#[derive(Debug, Default)]
struct Snapshot {
    latest: Option<(f64, Arc<StateTelemetry>)>,
    features: Option<FeaturesTelemetry>,
    history: VecDeque<HistoryRow>,
    events: VecDeque<(f64, String)>,
    agent_connected: bool,
}

#[derive(Debug)]
struct Shared {
    station: Arc<Station>,
    token: String,
    limits: Limits,
    counters: Counters,
    connections: Arc<http::ConnectionCounters>,
    hosts: Vec<String>,
    snapshot: Mutex<Snapshot>,
    out: broadcast::Sender<Message>,
    /// When a refusal was last put in the event list, and how many have not been since.
    refusals: Mutex<(Option<f64>, u64)>,
}

impl Shared {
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
            Some(0) => self.event(text),
            Some(n) => self.event(format!(
                "{text} (and {n} more refused since the last shown; all are in the log)"
            )),
            None => {
                let mode = self
                    .snapshot
                    .lock()
                    .ok()
                    .and_then(|s| s.latest.as_ref().map(|(_, t)| t.control.mode.as_str()))
                    .unwrap_or("unknown");
                info!(
                    vehicle = self.station.keys.vehicle().as_str(),
                    mode,
                    panel = true,
                    "{text}"
                );
            }
        }
    }

    /// An event for the panel's list, and the same event in the log.
    fn event(&self, text: String) {
        let now = aerotouch_link::unix_now_s();
        if let Ok(mut s) = self.snapshot.lock() {
            let mode = s.latest.as_ref().map_or("unknown", |(_, t)| t.control.mode.as_str());
            info!(
                vehicle = self.station.keys.vehicle().as_str(),
                mode,
                panel = true,
                "{text}"
            );
            s.events.push_back((now, text.clone()));
            while s.events.len() > EVENTS_KEPT {
                s.events.pop_front();
            }
        }
        let _ = self.out.send(Message::Text(
            json!({"type": "event", "time_s": now, "text": text}).to_string().into(),
        ));
    }

    fn ground(&self) -> Value {
        let (received, rejected) = self.station.telemetry_counts();
        let (c, n) = (&self.counters, &self.connections);
        json!({
            "identity": self.station.identity,
            "f_d_source": self.station.source_name(),
            "telemetry_received": received,
            "telemetry_rejected": rejected,
            "commands_accepted": c.accepted.load(Ordering::Relaxed),
            "commands_refused": c.refused.load(Ordering::Relaxed),
            "unauthorized": c.unauthorized.load(Ordering::Relaxed),
            "clients": c.clients.load(Ordering::Relaxed),
            "forbidden": n.forbidden.load(Ordering::Relaxed),
            "connections_open": n.open.load(Ordering::Relaxed),
            "connections_refused": n.refused.load(Ordering::Relaxed),
            "connections_timed_out": n.timed_out.load(Ordering::Relaxed),
            "updates_dropped": self.station.updates_dropped(),
        })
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

    fn state(&self) -> Value {
        let s = self.snapshot.lock();
        let (latest, features, events, connected) = match &s {
            Ok(s) => (
                s.latest.clone(),
                s.features.clone(),
                s.events
                    .iter()
                    .map(|(t, text)| json!({"time_s": t, "text": text}))
                    .collect::<Vec<_>>(),
                s.agent_connected,
            ),
            Err(_) => (None, None, Vec::new(), false),
        };
        drop(s);
        json!({
            "vehicle": self.station.keys.vehicle().as_str(),
            "agent_connected": connected,
            "telemetry": latest.as_ref().map(|l| &*l.1),
            "telemetry_stamp_s": latest.as_ref().map(|l| l.0),
            "features": features,
            "ground": self.ground(),
            "limits": self.limits,
            "events": events,
        })
    }
}

impl Panel {
    /// Binds `cfg.addr` and serves until dropped.
    pub fn start(station: Arc<Station>, cfg: PanelConfig) -> Result<Panel> {
        anyhow::ensure!(
            cfg.web_root.join("index.html").is_file(),
            "the panel's files are not in {} (no index.html); give --web-root DIR",
            cfg.web_root.display()
        );
        let listener = std::net::TcpListener::bind(cfg.addr).with_context(|| {
            format!(
                "the panel cannot listen on {} (in use? try --panel 127.0.0.1:0)",
                cfg.addr
            )
        })?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let (out, _) = broadcast::channel(256);
        let shared = Arc::new(Shared {
            station: station.clone(),
            token: cfg.token,
            limits: cfg.limits,
            counters: Counters::default(),
            connections: Arc::default(),
            hosts: cfg.hardening.hosts.clone(),
            snapshot: Mutex::new(Snapshot::default()),
            out,
            refusals: Mutex::new((None, 0)),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let mut threads = Vec::new();
        {
            let (shared, stop, updates) = (shared.clone(), stop.clone(), station.tap(1024));
            // The camera thumbnail.
            station.want_images()?;
            threads.push(
                std::thread::Builder::new()
                    .name("panel hub".into())
                    .spawn(move || hub(&shared, &updates, &stop))?,
            );
        }
        let (shutdown, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
        let app = Router::new()
            .route(
                "/api/state",
                get(|State(sh): State<Arc<Shared>>| async move { Json(sh.state()) }),
            )
            .route(
                "/api/history",
                get(|State(sh): State<Arc<Shared>>| async move { Json(sh.history()) }),
            )
            .route("/api/profiles", get(|| async { Json(profile_defaults()) }))
            .route("/api/params", get(get_params).post(set_params))
            .route("/api/ws", get(ws))
            .route("/api/mode", post(mode))
            .route("/api/profile/start", post(profile_start))
            .route("/api/profile/stop", post(profile_stop))
            .route("/api/force", post(force))
            .route("/api/estop", post(estop))
            .route("/api/lease/take-over", post(take_over))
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

/// Keeps the snapshot and history, and broadcasts to the clients at the push rates.
fn hub(sh: &Shared, updates: &std::sync::mpsc::Receiver<Update>, stop: &AtomicBool) {
    let mut geometry = GeometryWatch::default();
    let mut camera = None;
    // On fixed grids, so 100 Hz telemetry with jitter still comes out at the push rate.
    let mut push = Throttle::new(STATE_PUSH_HZ);
    let mut push_features = Throttle::new(FEATURES_PUSH_HZ);
    let mut row = Throttle::new(HISTORY_HZ);
    let mut last_mode: Option<Mode> = None;
    while !stop.load(Ordering::Relaxed) {
        let Ok(update) = updates.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let now = aerotouch_link::unix_now_s();
        match update {
            Update::State { stamp_s, body } => {
                if let Some(g) = geometry.poll(&sh.station) {
                    camera = Some(g.camera);
                }
                if last_mode != Some(body.control.mode) {
                    if let Some(from) = last_mode {
                        let why = body.mode_reason.map_or(String::new(), |r| format!(" ({})", r.as_str()));
                        sh.event(format!("mode {} → {}{why}", from.as_str(), body.control.mode.as_str()));
                    }
                    last_mode = Some(body.control.mode);
                }
                if let Ok(mut s) = sh.snapshot.lock() {
                    s.agent_connected = true;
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
                    s.latest = Some((stamp_s, body.clone()));
                }
                if push.ready(now) {
                    let msg = json!({
                        "type": "state",
                        "stamp_s": stamp_s,
                        "sent_s": now,
                        "agent_connected": true,
                        "telemetry": &*body,
                        "ground": sh.ground(),
                    });
                    let _ = sh.out.send(Message::Text(msg.to_string().into()));
                }
            }
            Update::Features(mut f) => {
                if f.desired_px.is_none() {
                    let latest = sh.snapshot.lock().ok().and_then(|s| s.latest.clone());
                    if let (Some(points), Some(cam), Some((_, st))) = (f.points_px, camera, latest) {
                        if let (Some(z), Some(e)) = (st.control.s_z, st.control.e_s_t) {
                            f.desired_px = aerotouch_viz::scene::desired_points_px(&points, z, e, &cam);
                        }
                    }
                }
                if let Ok(mut s) = sh.snapshot.lock() {
                    s.features = Some(f.clone());
                }
                if push_features.ready(now) {
                    let msg = json!({"type": "features", "features": f});
                    let _ = sh.out.send(Message::Text(msg.to_string().into()));
                }
            }
            Update::Image { header, pixels } => {
                if let Some(thumb) = thumbnail(header.width_px, header.height_px, &pixels) {
                    let _ = sh.out.send(Message::Binary(Bytes::from(thumb)));
                }
            }
            Update::Agent(up) => {
                if let Ok(mut s) = sh.snapshot.lock() {
                    s.agent_connected = up;
                }
                if !up {
                    geometry.reset();
                }
                sh.event(format!("vehicle agent {}", if up { "connected" } else { "gone" }));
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
/// ([`http::refusal`]), and 401 to a command without the token before its body is read.
async fn guard(State(sh): State<Arc<Shared>>, req: Request, next: Next) -> Response {
    if req.method() == axum::http::Method::POST && !authorized(req.headers(), &sh.token) {
        return unauthorized(&sh, req.uri().path());
    }
    if let Some(why) = http::refusal(req.headers(), &sh.hosts) {
        sh.connections.forbidden.fetch_add(1, Ordering::Relaxed);
        sh.refusal(format!(
            "{} {} refused: {why}",
            req.method(),
            http::clip(req.uri().path())
        ));
        return http::forbidden(&why);
    }
    next.run(req).await
}

async fn ws(State(sh): State<Arc<Shared>>, upgrade: WebSocketUpgrade) -> Response {
    // The browser sends nothing but its answers to the pings: a large message is not one.
    upgrade
        .max_message_size(WS_MAX_MESSAGE_BYTES)
        .max_frame_size(WS_MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| client(socket, sh))
}

async fn client(mut socket: WebSocket, sh: Arc<Shared>) {
    let mut rx = sh.out.subscribe();
    sh.counters.clients.fetch_add(1, Ordering::Relaxed);
    let hello = json!({
        "type": "hello",
        "vehicle": sh.station.keys.vehicle().as_str(),
        "limits": sh.limits,
        "history": sh.history(),
    });
    if socket.send(Message::Text(hello.to_string().into())).await.is_ok() {
        // Pings keep a quiet link (no telemetry) inside the idle timeout; a browser answers them.
        let mut ping = tokio::time::interval(http::WS_PING);
        ping.tick().await;
        loop {
            tokio::select! {
                _ = ping.tick() => {
                    if socket.send(Message::Ping(Bytes::new())).await.is_err() {
                        break;
                    }
                }
                msg = rx.recv() => match msg {
                    Ok(m) => {
                        if socket.send(m).await.is_err() {
                            break;
                        }
                    }
                    // A slow browser skips what it missed.
                    Err(broadcast::error::RecvError::Lagged(_)) => {}
                    Err(broadcast::error::RecvError::Closed) => break,
                },
                incoming = socket.recv() => match incoming {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                    Some(Ok(_)) => {}
                },
            }
        }
    }
    sh.counters.clients.fetch_sub(1, Ordering::Relaxed);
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

/// Checks the token, parses the body, runs `f` on the blocking pool and answers.
async fn command<B, F>(sh: Arc<Shared>, headers: &HeaderMap, name: &'static str, body: &[u8], f: F) -> Response
where
    B: serde::de::DeserializeOwned + Send + 'static,
    F: FnOnce(&Shared, B) -> Result<Value, Refusal> + Send + 'static,
{
    if !authorized(headers, &sh.token) {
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
            sh.event(format!("{name} refused: {e}"));
            return reply(
                StatusCode::BAD_REQUEST,
                json!({"ok": false, "error": format!("{name}: {e}")}),
            );
        }
    };
    let shared = sh.clone();
    let result = tokio::task::spawn_blocking(move || f(&shared, parsed))
        .await
        .unwrap_or_else(|e| Err(Refusal::Unavailable(format!("the command failed: {e}"))));
    match result {
        Ok(mut v) => {
            sh.counters.accepted.fetch_add(1, Ordering::Relaxed);
            let detail = v.get("event").and_then(Value::as_str).map(str::to_string);
            sh.event(detail.unwrap_or_else(|| name.to_string()));
            if let Some(m) = v.as_object_mut() {
                m.remove("event");
                m.insert("ok".into(), Value::Bool(true));
            }
            reply(StatusCode::OK, v)
        }
        Err(r) => {
            sh.counters.refused.fetch_add(1, Ordering::Relaxed);
            let (status, text, rejected) = match r {
                Refusal::Bad(t) => (StatusCode::BAD_REQUEST, t, None),
                Refusal::Rejected(map) => {
                    let why: Vec<String> = map.iter().map(|(k, v)| format!("{k}: {v}")).collect();
                    (
                        StatusCode::BAD_REQUEST,
                        format!("nothing applied; refused {}", why.join("; ")),
                        Some(map),
                    )
                }
                Refusal::Unavailable(t) => (StatusCode::SERVICE_UNAVAILABLE, t, None),
            };
            sh.event(format!("{name} refused: {text}"));
            let mut body = json!({"ok": false, "error": text});
            if let Some(map) = rejected {
                body["rejected"] = json!(map);
            }
            reply(status, body)
        }
    }
}

/// The 401 of a command without the token (or with a wrong one), counted.
fn unauthorized(sh: &Shared, what: &str) -> Response {
    sh.counters.unauthorized.fetch_add(1, Ordering::Relaxed);
    sh.refusal(format!("{} refused: no or wrong token", http::clip(what)));
    reply(
        StatusCode::UNAUTHORIZED,
        json!({"ok": false, "error": "commands need the panel token (Authorization: Bearer <token>), printed when the station starts"}),
    )
}

/// `Authorization: Bearer <token>`, compared in constant time.
fn authorized(headers: &HeaderMap, token: &str) -> bool {
    let Some(given) = headers
        .get(axum::http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
    else {
        return false;
    };
    let (a, b) = (given.trim().as_bytes(), token.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ModeBody {
    command: ModeCommand,
}

async fn mode(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    command(sh, &headers, "mode", &body, |sh, b: ModeBody| {
        sh.station.mode(b.command)?;
        Ok(json!({"event": format!("mode command {}", format!("{:?}", b.command).to_lowercase())}))
    })
    .await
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

async fn profile_start(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    command(
        sh,
        &headers,
        "profile start",
        &body,
        |sh, ProfileBody(profile): ProfileBody| {
            may_stream(sh)?;
            let summary = crate::check(&profile, sh.limits.max_force_n, sh.limits.lambda1)
                .map_err(|e| Refusal::Bad(format!("the profile would be refused: {e}")))?;
            sh.station.set_source(Source::Profile {
                profile: profile.clone(),
                start_s: aerotouch_link::unix_now_s(),
            });
            Ok(json!({
                "event": format!("profile started: {}", describe(&profile)),
                "duration_s": summary.duration_s,
                "min_n": summary.min_n,
                "max_n": summary.max_n,
            }))
        },
    )
    .await
}

async fn profile_stop(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    command(sh, &headers, "profile stop", &body, |sh, _: Empty| {
        let Some(jet) = sh.station.streamed_jet() else {
            return Err(Refusal::Bad("no f_d is streaming".into()));
        };
        let held = jet.value().clamp(0.0, sh.limits.max_force_n);
        live_target(sh, held)?;
        Ok(json!({"event": format!("profile stopped: f_d held at {held:.2} N"), "f_d_n": held}))
    })
    .await
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ForceBody {
    f_d_n: f64,
}

/// Refuses f_d commands while the agent would ignore them ([`Station::agent_latched`]).
/// Why f_d must not be streamed now: another ground commands the vehicle, or the agent is
/// latched after a trip (it would ignore it).
fn may_stream(sh: &Shared) -> Result<(), Refusal> {
    if let Some(holder) = sh.station.commanded_by_other() {
        return Err(Refusal::Bad(format!(
            "the vehicle is commanded by {holder} (its command lease): take over first"
        )));
    }
    sh.station.agent_latched().map_or(Ok(()), |why| Err(Refusal::Bad(why)))
}

fn live_target(sh: &Shared, f_d_n: f64) -> Result<(), Refusal> {
    may_stream(sh)?;
    let l = sh.limits;
    if !(f_d_n.is_finite() && (0.0..=l.max_force_n).contains(&f_d_n)) {
        return Err(Refusal::Bad(format!(
            "f_d {f_d_n} N: must be in [0, {}] N",
            l.max_force_n
        )));
    }
    match sh.station.live_target(f_d_n, l.tau_s, l.lambda1, l.max_force_n) {
        Ok(true) => Ok(()),
        Ok(false) => Err(Refusal::Bad(format!("f_d {f_d_n} N refused by the shaper"))),
        Err(e) => Err(Refusal::Bad(format!("{e:#}"))),
    }
}

async fn force(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    command(sh, &headers, "force", &body, |sh, b: ForceBody| {
        live_target(sh, b.f_d_n)?;
        Ok(json!({"event": format!("live f_d target {:.2} N", b.f_d_n)}))
    })
    .await
}

async fn estop(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    command(sh, &headers, "E-STOP", &body, |sh, _: Empty| {
        sh.station.stop_force();
        // Out of contact a stop has nothing to ramp down: hold where it is.
        let mode = sh.station.latest().map(|s| s.control.mode);
        if matches!(mode, Some(Mode::Align | Mode::Approach)) {
            sh.station.mode(ModeCommand::Hold)?;
        }
        Ok(json!({"event": "E-STOP: f_d stream stopped, force ramping down, then retreat"}))
    })
    .await
}

async fn take_over(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    command(sh, &headers, "take over", &body, |sh, _: Empty| {
        let from = sh.station.commanded_by_other();
        sh.station.take_over()?;
        Ok(json!({"event": format!("take over: command of the vehicle asked for{}", from.map_or(String::new(), |f| format!(" from {f}")))}))
    })
    .await
}

async fn get_params(State(sh): State<Arc<Shared>>) -> Response {
    let result = tokio::task::spawn_blocking(move || sh.station.get_params(&[], Duration::from_secs(1))).await;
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

async fn set_params(State(sh): State<Arc<Shared>>, headers: HeaderMap, body: Bytes) -> Response {
    command(sh, &headers, "params", &body, |sh, b: ParamsBody| {
        if b.values.is_empty() {
            return Err(Refusal::Bad("no values to set".into()));
        }
        let r = sh.station.set_params(&b.values, Duration::from_secs(1))?;
        if !r.rejected.is_empty() {
            return Err(Refusal::Rejected(r.rejected));
        }
        Ok(json!({"event": format!("params set: {}", b.values.keys().cloned().collect::<Vec<_>>().join(", ")), "values": r.values}))
    })
    .await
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
    fn the_token_is_checked_exactly() {
        let mut h = HeaderMap::new();
        assert!(!authorized(&h, "abc"));
        h.insert("authorization", "Bearer abc".parse().expect("header"));
        assert!(authorized(&h, "abc"));
        for wrong in ["Bearer ab", "Bearer abd", "abc", "Bearer abcd", "Basic abc"] {
            h.insert("authorization", wrong.parse().expect("header"));
            assert!(!authorized(&h, "abc"), "{wrong}");
        }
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
