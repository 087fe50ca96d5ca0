//! The Zenoh side of every aerotouch process: how a session is configured (router, peer or
//! client; endpoints; no multicast scouting; a short lease so a frozen peer is noticed),
//! typed publishing of [`aerotouch_proto::wire`] envelopes, and the clock all processes
//! stamp with. Blocking API (`zenoh::Wait`): each process runs plain threads.

use aerotouch_proto::wire::{self, DecodeError, Envelope, Kind, Sender};
use anyhow::{anyhow, Context, Result};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use zenoh::Wait;

pub use zenoh;

pub mod logging;
pub mod security;
pub use security::{Principal, Security, SecurityArgs};
pub use tracing;

/// Seconds since the Unix epoch: the time base of every stamp on the wire (one host, or
/// hosts kept in step by NTP/PTP).
pub fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// A flag set by SIGINT or SIGTERM (Ctrl-C, or a parent stopping us): the process's
/// loops watch it and end cleanly. A second signal ends the process at once.
pub fn stop_on_signal() -> Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    use std::sync::atomic::{AtomicBool, Ordering};
    let stop = std::sync::Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || {
        if flag.swap(true, Ordering::SeqCst) {
            std::process::exit(130);
        }
    })
    .context("installing the SIGINT/SIGTERM handler")?;
    Ok(stop)
}

/// Sets `stop` when standard input reaches its end: a parent process (the demo) stops its
/// children by closing their stdin, with no signal needed.
pub fn stop_when_stdin_closes(stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> Result<()> {
    std::thread::Builder::new()
        .name("stdin watch".into())
        .spawn(move || {
            use std::io::Read;
            let mut sink = [0u8; 256];
            let mut stdin = std::io::stdin();
            while matches!(stdin.read(&mut sink), Ok(n) if n > 0) {}
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        })
        .context("starting the stdin watch")?;
    Ok(())
}

/// How a process joins the Zenoh network.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Routes for the others (the ground station by default).
    Router,
    Peer,
    /// Talks only through the router it connects to.
    Client,
}

impl std::str::FromStr for Role {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "router" => Ok(Role::Router),
            "peer" => Ok(Role::Peer),
            "client" => Ok(Role::Client),
            _ => Err(format!("`{s}`: the Zenoh role is router, peer or client")),
        }
    }
}

/// A session's configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkConfig {
    pub role: Role,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// The link lease: a peer silent this long is gone (its liveliness tokens with it).
    pub lease_ms: u64,
    /// Certificates, access control, logins (none: plain TCP, loopback only).
    pub security: Security,
}

/// The lease every aerotouch session announces: a frozen peer is declared gone within a
/// second (Zenoh's default is 10 s). Keep-alives go out four times per lease.
pub const DEFAULT_LEASE_MS: u64 = 1000;

impl LinkConfig {
    pub fn client(connect: &str) -> Self {
        LinkConfig {
            role: Role::Client,
            listen: Vec::new(),
            connect: vec![connect.to_string()],
            lease_ms: DEFAULT_LEASE_MS,
            security: Security::default(),
        }
    }

    pub fn router(listen: &str) -> Self {
        LinkConfig {
            role: Role::Router,
            listen: vec![listen.to_string()],
            connect: Vec::new(),
            lease_ms: DEFAULT_LEASE_MS,
            security: Security::default(),
        }
    }

    fn zenoh_config(&self) -> Result<zenoh::Config> {
        let mut c = zenoh::Config::default();
        let role = match self.role {
            Role::Router => "router",
            Role::Peer => "peer",
            Role::Client => "client",
        };
        let mut set = |key: &str, value: String| {
            c.insert_json5(key, &value)
                .map_err(|e| anyhow!("zenoh config {key}: {e}"))
        };
        set("mode", format!("{role:?}"))?;
        let ordered = |es: &[String]| es.iter().map(|e| quic_link_endpoint(e)).collect::<Vec<_>>();
        set("listen/endpoints", json_list(&ordered(&self.listen)))?;
        set("connect/endpoints", json_list(&ordered(&self.connect)))?;
        // Only the endpoints given: no multicast or gossip discovery on the vehicle's
        // network (and none between parallel tests on one host).
        set("scouting/multicast/enabled", "false".into())?;
        set("scouting/gossip/enabled", "false".into())?;
        set("transport/link/tx/lease", self.lease_ms.to_string())?;
        set("transport/link/tx/keep_alive", "4".into())?;
        // Keep trying the endpoints (the other side may start later, or restart): for
        // ever, every second at most, without giving up the process.
        set("connect/timeout_ms", "-1".into())?;
        set("connect/exit_on_failure", "false".into())?;
        set(
            "connect/retry",
            r#"{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}"#.into(),
        )?;
        self.security.apply(&mut set)?;
        Ok(c)
    }

    /// Opens the session. Endpoints its security does not allow are refused (plain text
    /// off loopback without `--insecure`, TLS without certificates); the risks it runs
    /// are logged.
    pub fn open(&self) -> Result<zenoh::Session> {
        self.open_warning(|w| tracing::warn!("{w}"))
    }

    /// [`LinkConfig::open`], with the risks it runs given to `warn` (to log with the
    /// caller's context).
    pub fn open_warning(&self, mut warn: impl FnMut(&str)) -> Result<zenoh::Session> {
        for w in security::check_endpoints(&self.listen, &self.connect, &self.security)? {
            warn(&w);
        }
        if self.role != Role::Client && self.security.tls.is_some() && self.security.acl.is_none() {
            warn("certificates but no access control here: every certified peer may send anything (a router of ours enforces one; a peer does not)");
        }
        if self.role == Role::Router && self.security.login.is_some() && self.security.users.is_none() {
            anyhow::bail!("a router with --zenoh-login also needs --zenoh-users: Zenoh asks everyone who connects to a router with a login for one");
        }
        let config = self.zenoh_config()?;
        zenoh::open(config).wait().map_err(|e| anyhow!(e)).with_context(|| {
            format!(
                "opening a Zenoh {:?} session (listen {:?}, connect {:?})",
                self.role, self.listen, self.connect
            )
        })
    }
}

/// A `quic/` endpoint with `multistream=0` and `mixed_rel=auto` added to its metadata,
/// each unless it names that key itself; other endpoints are returned as they are.
///
/// - `multistream=0`: Zenoh 1.10.2's QUIC link otherwise negotiates one stream per
///   priority, and a message on the data stream can then overtake the declarations on the
///   control stream before it: a fresh session's first put was lost in 25 of 60 tries, and
///   in 0 of 60 on one stream (one stream keeps TCP's order, and its head-of-line
///   blocking).
/// - `mixed_rel=auto`: best-effort messages ([`Outlet::put_latest`]) go as QUIC datagrams
///   beside that stream, when the other end offers the same (it falls back to the one
///   stream otherwise). A lost datagram is not sent again and holds nothing up; on the one
///   stream a sample behind a lost packet waits for its retransmission: with 50 ms of
///   round trip and 5 % loss the f_d stream's latency was 0.12–0.42 s at p99 in 20 s
///   tracks, 2 of 11 of them ended `stream_lost` (README, "Several hosts").
pub fn quic_link_endpoint(endpoint: &str) -> String {
    if !endpoint.starts_with("quic/") {
        return endpoint.to_string();
    }
    let (locator, config) = match endpoint.split_once('#') {
        Some((l, c)) => (l, Some(c)),
        None => (endpoint, None),
    };
    let (address, metadata) = locator.split_once('?').unwrap_or((locator, ""));
    let mut pairs: Vec<&str> = metadata.split(';').filter(|kv| !kv.is_empty()).collect();
    for default in ["multistream=0", "mixed_rel=auto"] {
        let key = default.split('=').next().unwrap_or(default);
        if !pairs.iter().any(|kv| kv.split('=').next() == Some(key)) {
            pairs.push(default);
        }
    }
    let with = format!("{address}?{}", pairs.join(";"));
    match config {
        Some(c) => format!("{with}#{c}"),
        None => with,
    }
}

/// A JSON array of strings (endpoints have no quotes or backslashes to escape).
fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// A publisher of one message kind on one key, with its own sequence numbers.
pub struct Outlet {
    publisher: zenoh::pubsub::Publisher<'static>,
    /// The same key best-effort (see [`Outlet::put_latest`]), when asked for.
    latest: Option<zenoh::pubsub::Publisher<'static>>,
    sender: Sender,
    key: String,
}

impl std::fmt::Debug for Outlet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outlet").field("key", &self.key).finish_non_exhaustive()
    }
}

impl Outlet {
    /// `express`: send at once rather than batch (the control-path messages).
    pub fn new(session: &zenoh::Session, key: &str, sender: &str, express: bool) -> Result<Self> {
        let publisher = session
            .declare_publisher(key.to_string())
            .express(express)
            .wait()
            .map_err(|e| anyhow!(e))
            .with_context(|| format!("declaring a publisher on {key}"))?;
        Ok(Outlet {
            publisher,
            latest: None,
            sender: Sender::new(sender),
            key: key.to_string(),
        })
    }

    /// An express outlet that can also send best-effort ([`Outlet::put_latest`]): for a
    /// stream whose every message supersedes the one before.
    pub fn streaming(session: &zenoh::Session, key: &str, sender: &str) -> Result<Self> {
        let mut outlet = Outlet::new(session, key, sender, true)?;
        let latest = session
            .declare_publisher(key.to_string())
            .express(true)
            .reliability(zenoh::qos::Reliability::BestEffort)
            .congestion_control(zenoh::qos::CongestionControl::Drop)
            .wait()
            .map_err(|e| anyhow!(e))
            .with_context(|| format!("declaring a best-effort publisher on {key}"))?;
        outlet.latest = Some(latest);
        Ok(outlet)
    }

    /// Publishes `body` stamped now, best-effort: over QUIC a datagram, never sent again
    /// and never holding up what follows; lost, it is superseded by the next. The
    /// sequence numbers are the outlet's one series, so a receiver that takes only a
    /// higher one refuses a reliable message that a later best-effort one overtook.
    /// Reliable on an outlet made with [`Outlet::new`].
    pub fn put_latest<T: Serialize + Kind>(&mut self, body: &T) -> Result<()> {
        let bytes = self.sender.encode(body, unix_now_s());
        let publisher = self.latest.as_ref().unwrap_or(&self.publisher);
        publisher
            .put(bytes)
            .wait()
            .map_err(|e| anyhow!(e))
            .with_context(|| format!("publishing on {}", self.key))
    }

    /// Publishes `body` stamped now. A failed put is returned, not retried.
    pub fn put<T: Serialize + Kind>(&mut self, body: &T) -> Result<()> {
        let bytes = self.sender.encode(body, unix_now_s());
        self.put_bytes(bytes)
    }

    /// Publishes raw bytes (binary frames).
    pub fn put_bytes(&self, bytes: Vec<u8>) -> Result<()> {
        self.publisher
            .put(bytes)
            .wait()
            .map_err(|e| anyhow!(e))
            .with_context(|| format!("publishing on {}", self.key))
    }

    pub fn key(&self) -> &str {
        &self.key
    }
}

/// Decodes a sample's payload as an envelope of `T`.
pub fn decode_sample<T: DeserializeOwned + Kind>(sample: &zenoh::sample::Sample) -> Result<Envelope<T>, DecodeError> {
    let bytes = sample.payload().to_bytes();
    wire::decode::<T>(&bytes)
}

/// Sleeps until `deadline` (no-op when past), for fixed-rate loops.
pub fn sleep_until(deadline: std::time::Instant) {
    let now = std::time::Instant::now();
    if deadline > now {
        std::thread::sleep(deadline - now);
    }
}

/// A fixed-rate ticker that does not drift and, after a stall, skips rather than bursts.
#[derive(Debug)]
pub struct Ticker {
    period: Duration,
    next: std::time::Instant,
    /// Periods skipped because the caller was late by more than one.
    pub skipped: u64,
}

impl Ticker {
    pub fn new(rate_hz: f64) -> Self {
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        Ticker {
            period,
            next: std::time::Instant::now() + period,
            skipped: 0,
        }
    }

    /// Waits for the next tick, or less: returns `true` as soon as `wake` delivers (an
    /// event to act on at once, such as a camera frame; the schedule is kept), `false` on
    /// the tick.
    pub fn wait_or<T>(&mut self, wake: &std::sync::mpsc::Receiver<T>) -> bool {
        loop {
            let now = std::time::Instant::now();
            if now >= self.next {
                self.advance(now);
                return false;
            }
            match wake.recv_timeout(self.next - now) {
                Ok(_) => return true,
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                    sleep_until(self.next);
                }
            }
        }
    }

    fn advance(&mut self, now: std::time::Instant) {
        self.next += self.period;
        while self.next + self.period < now {
            self.next += self.period;
            self.skipped += 1;
        }
    }

    /// Waits for the next tick.
    pub fn wait(&mut self) {
        sleep_until(self.next);
        self.advance(std::time::Instant::now());
    }
}

#[cfg(test)]
mod tests {
    use super::{quic_link_endpoint, LinkConfig, Security};

    #[test]
    fn shared_memory_is_on_unless_turned_off() {
        let shm = |c: &LinkConfig| {
            c.zenoh_config()
                .expect("config")
                .get_json("transport/shared_memory/enabled")
                .expect("key")
        };
        let mut c = LinkConfig::client("tcp/127.0.0.1:7447");
        assert_eq!(shm(&c), "true");
        c.security = Security {
            no_shared_memory: true,
            ..Security::default()
        };
        assert_eq!(shm(&c), "false");
    }

    #[test]
    fn quic_endpoints_keep_one_stream_and_offer_datagrams_unless_they_say_otherwise() {
        let cases = [
            (
                "quic/127.0.0.1:7447",
                "quic/127.0.0.1:7447?multistream=0;mixed_rel=auto",
            ),
            (
                "quic/[::1]:7447?iface=lo",
                "quic/[::1]:7447?iface=lo;multistream=0;mixed_rel=auto",
            ),
            ("quic/h:1?", "quic/h:1?multistream=0;mixed_rel=auto"),
            (
                "quic/h:1#retry_period_init_ms=5",
                "quic/h:1?multistream=0;mixed_rel=auto#retry_period_init_ms=5",
            ),
            ("quic/h:1?multistream=auto", "quic/h:1?multistream=auto;mixed_rel=auto"),
            ("quic/h:1?mixed_rel=0", "quic/h:1?mixed_rel=0;multistream=0"),
            (
                "quic/h:1?a=1;multistream=1#x=2",
                "quic/h:1?a=1;multistream=1;mixed_rel=auto#x=2",
            ),
            ("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7447"),
            ("tls/h:1", "tls/h:1"),
        ];
        for (given, want) in cases {
            assert_eq!(quic_link_endpoint(given), want, "{given}");
            let e: zenoh::config::EndPoint = want.parse().expect(want);
            if given.starts_with("quic/") {
                assert!(e.metadata().get("multistream").is_some(), "{want}");
                assert!(e.metadata().get("mixed_rel").is_some(), "{want}");
            }
        }
    }
}
