//! The web panel on a network it does not control, tried as an outsider would with raw
//! sockets against the station's real server: requests for another host and pages from
//! another site get 403 (a WebSocket upgrade included), every answer carries the browser's
//! security headers, the connection cap holds, idle and trickling connections are closed
//! within their timeouts, and the token is in no log line.

use aerotouch_e2e::{binary, free_udp_port, serial, Proc};
use std::io::{ErrorKind, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// The panel's limits as docs/panel.md gives them (ground/src/panel/http.rs).
const MAX_CONNECTIONS: usize = 128;
const HEADER_TIMEOUT: Duration = Duration::from_secs(10);
const IDLE_TIMEOUT: Duration = Duration::from_secs(30);
/// How late a close may come past its timeout on a shared two-core machine.
const SLACK: Duration = Duration::from_secs(3);

/// Sends `request` on a new connection; the answer's head (through the blank line) and
/// whatever body came with it before the server closed or paused.
fn exchange(addr: &str, request: &str) -> String {
    let mut s = TcpStream::connect(addr).expect("connect to the panel");
    s.set_read_timeout(Some(Duration::from_secs(5))).expect("timeout");
    s.write_all(request.as_bytes()).expect("send");
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                got.extend_from_slice(&buf[..n]);
                if answer_complete(&got) {
                    break;
                }
            }
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => break,
            Err(e) => panic!("reading the answer: {e}"),
        }
    }
    String::from_utf8_lossy(&got).to_string()
}

/// The head is in and, unless it is a 101 (the connection stays, its head is all there
/// is), as much body as its Content-Length says.
fn answer_complete(got: &[u8]) -> bool {
    let Some(end) = got.windows(4).position(|w| w == b"\r\n\r\n") else {
        return false;
    };
    let head = String::from_utf8_lossy(&got[..end]).to_lowercase();
    if head.starts_with("http/1.1 101") {
        return true;
    }
    let length = head
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|v| v.trim().parse::<usize>().ok());
    length.is_some_and(|n| got.len() >= end + 4 + n)
}

fn status(answer: &str) -> u16 {
    answer
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status in {answer:?}"))
}

fn get(addr: &str, path: &str, host: &str, extra: &str) -> String {
    exchange(
        addr,
        &format!("GET {path} HTTP/1.1\r\nHost: {host}\r\n{extra}Connection: close\r\n\r\n"),
    )
}

fn websocket(addr: &str, host: &str, origin: Option<&str>) -> String {
    let origin = origin.map_or(String::new(), |o| format!("Origin: {o}\r\n"));
    exchange(
        addr,
        &format!(
            "GET /api/ws HTTP/1.1\r\nHost: {host}\r\n{origin}Upgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ),
    )
}

fn post(addr: &str, path: &str, token: &str, origin: Option<&str>, body: &str) -> String {
    let origin = origin.map_or(String::new(), |o| format!("Origin: {o}\r\n"));
    exchange(
        addr,
        &format!(
            "POST {path} HTTP/1.1\r\nHost: {addr}\r\n{origin}Authorization: Bearer {token}\r\n\
             Content-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        ),
    )
}

/// A connection watched for its close: when it came, measured from its own connect (a
/// connect may wait while the listener's backlog is full).
struct Watched {
    stream: TcpStream,
    opened: Instant,
    closed_after: Option<Duration>,
}

impl Watched {
    fn open(addr: &str) -> Watched {
        let stream = TcpStream::connect(addr)
            .unwrap_or_else(|e| panic!("connect: {e} (the test holds about 1000 sockets: is `ulimit -n` too low?)"));
        stream.set_nonblocking(true).expect("nonblocking");
        Watched {
            stream,
            opened: Instant::now(),
            closed_after: None,
        }
    }

    /// Reads what is there; notes the close.
    fn poll(&mut self) {
        if self.closed_after.is_some() {
            return;
        }
        let mut buf = [0u8; 4096];
        loop {
            match self.stream.read(&mut buf) {
                Ok(0) => break,
                Ok(_) => continue,
                Err(e) if e.kind() == ErrorKind::WouldBlock => return,
                Err(_) => break,
            }
        }
        self.closed_after = Some(self.opened.elapsed());
    }
}

#[test]
fn the_panel_refuses_other_sites_and_closes_idle_connections() {
    let _one = serial();
    let zenoh = format!("quic/127.0.0.1:{}", free_udp_port());
    let keys = aerotouch_e2e::TempDir::new("panel-security-keys");
    aerotouch_e2e::zenoh_keys(keys.path(), "demo");
    let args: Vec<String> = [
        "station",
        "--log-json",
        "--listen",
        &zenoh,
        "--keys",
        keys.path().to_str().expect("utf-8 path"),
        "--panel",
        "127.0.0.1:0",
        "--rerun",
        "off",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut ground = Proc::spawn("ground station", &binary("aerotouch-ground"), &args);
    let start = Instant::now();
    // The panel's line: "panel on http://ADDR/#token=TOKEN", the port the one it got.
    let (addr, token) = loop {
        let log = ground.log();
        if let Some(found) = log.lines().find_map(|l| {
            let (_, rest) = l.split_once("panel on http://")?;
            let (addr, rest) = rest.split_once("/#token=")?;
            Some((addr.to_string(), rest.split_whitespace().next()?.to_string()))
        }) {
            break found;
        }
        assert!(ground.exited().is_none(), "the station exited:\n{log}");
        assert!(start.elapsed() < Duration::from_secs(30), "no panel line:\n{log}");
        std::thread::sleep(Duration::from_millis(50));
    };
    let panel_port = addr.rsplit_once(':').map(|(_, p)| p.to_string()).expect("a port");
    let own = format!("http://{addr}");

    // Every answer carries the security headers, a refusal too.
    let page = get(&addr, "/", &addr, "").to_lowercase();
    assert_eq!(status(&page), 200, "{page}");
    for h in [
        "content-security-policy: default-src 'self'; script-src 'self'",
        "frame-ancestors 'none'",
        "x-content-type-options: nosniff",
        "x-frame-options: deny",
        "referrer-policy: no-referrer",
    ] {
        assert!(page.contains(h), "`{h}` missing from:\n{page}");
    }
    // Another host's name (DNS rebinding): refused, headers and all.
    let rebound = get(&addr, "/api/state", &format!("evil.example:{panel_port}"), "").to_lowercase();
    assert_eq!(status(&rebound), 403, "{rebound}");
    assert!(rebound.contains("content-security-policy"), "{rebound}");
    assert_eq!(
        status(&get(&addr, "/api/state", &format!("localhost:{panel_port}"), "")),
        200
    );

    // The WebSocket: its own page and a non-browser client connect, another site's page does not.
    assert_eq!(status(&websocket(&addr, &addr, Some(&own))), 101);
    assert_eq!(status(&websocket(&addr, &addr, None)), 101);
    for origin in ["http://evil.example", "null", &format!("http://localhost:{panel_port}")] {
        let answer = websocket(&addr, &addr, Some(origin));
        assert_eq!(status(&answer), 403, "Origin {origin}: {answer}");
    }
    // A command from another site's page, even with the token: refused before it is read.
    let answer = post(
        &addr,
        "/api/mode",
        &token,
        Some("http://evil.example"),
        r#"{"command":"hold"}"#,
    );
    assert_eq!(status(&answer), 403, "{answer}");
    // A wrong token is unauthorized; the right one from the panel's own page goes through
    // (a mode command is sent whether or not a vehicle listens).
    let last = if token.ends_with('0') { '1' } else { '0' };
    let near = format!("{}{last}", &token[..token.len() - 1]);
    assert_eq!(
        status(&post(&addr, "/api/mode", &near, None, r#"{"command":"hold"}"#)),
        401
    );
    let answer = post(&addr, "/api/mode", &token, Some(&own), r#"{"command":"hold"}"#);
    assert_eq!(status(&answer), 200, "{answer}");

    // Slowloris: one header byte every 0.5 s keeps bytes moving, so only the header
    // timeout ends it. A keep-alive connection left idle after one answer, and a WebSocket
    // whose client never answers the pings. Then 1000 silent connections on top: the cap
    // keeps what the three left, the rest are closed as they are accepted.
    let opened = Instant::now();
    let request = format!(
        "GET /api/state HTTP/1.1\r\nHost: {addr}\r\nX-Padding: {}\r\n\r\n",
        "a".repeat(200)
    );
    let mut trickle = Watched::open(&addr);
    trickle.stream.write_all(&request.as_bytes()[..1]).expect("send");
    let mut sent = 1;
    let mut next_byte = Instant::now() + Duration::from_millis(500);
    let mut keepalive = Watched::open(&addr);
    keepalive
        .stream
        .write_all(format!("GET /api/state HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes())
        .expect("send");
    let mut deaf = Watched::open(&addr);
    deaf.stream
        .write_all(
            format!(
                "GET /api/ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
                 Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
            )
            .as_bytes(),
        )
        .expect("send");
    let mut silent: Vec<Watched> = (0..1000).map(|_| Watched::open(&addr)).collect();
    let connected = Instant::now();
    let connecting = connected - opened;
    // Before any header timeout: how many of the 1000 are still open.
    let mut open_at_5s = None;
    let mut all_closed_at = None;
    while opened.elapsed() < IDLE_TIMEOUT + SLACK * 2 {
        if trickle.closed_after.is_none() && Instant::now() >= next_byte && sent < request.len() {
            if trickle.stream.write_all(&request.as_bytes()[sent..sent + 1]).is_ok() {
                sent += 1;
            }
            next_byte += Duration::from_millis(500);
        }
        trickle.poll();
        keepalive.poll();
        deaf.poll();
        for s in &mut silent {
            s.poll();
        }
        if open_at_5s.is_none() && connected.elapsed() >= Duration::from_secs(5) {
            open_at_5s = Some(silent.iter().filter(|s| s.closed_after.is_none()).count());
        }
        if trickle.closed_after.is_some()
            && keepalive.closed_after.is_some()
            && deaf.closed_after.is_some()
            && silent.iter().all(|s| s.closed_after.is_some())
        {
            all_closed_at = Some(opened.elapsed());
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let last_silent = silent.iter().filter_map(|s| s.closed_after).max();
    println!(
        "trickled request closed after {:?} ({sent} of {} bytes sent); idle keep-alive closed after {:?}; \
         deaf WebSocket closed after {:?}; 1000 silent connections made in {connecting:?}, {open_at_5s:?} of them open 5 s later, \
         the longest open {last_silent:?}; all closed {all_closed_at:?} after the first connect",
        trickle.closed_after,
        request.len(),
        keepalive.closed_after,
        deaf.closed_after,
    );
    let trickled = trickle.closed_after.expect("the trickled request was never closed");
    assert!(trickled <= HEADER_TIMEOUT + SLACK, "{trickled:?}");
    assert!(sent < request.len(), "the whole request got through: {sent} bytes");
    // It was trickling, not silent, when it was cut off (a byte each 0.5 s for 10 s).
    assert!(
        sent >= 10,
        "only {sent} bytes trickled: the connects took too long to tell"
    );
    // hyper's header timer runs between requests too: an idle keep-alive ends with it.
    assert!(keepalive.closed_after.expect("the keep-alive connection stayed open") <= HEADER_TIMEOUT + SLACK);
    let deaf_after = deaf.closed_after.expect("the deaf WebSocket stayed open");
    assert!(
        deaf_after >= IDLE_TIMEOUT - SLACK && deaf_after <= IDLE_TIMEOUT + SLACK,
        "{deaf_after:?}"
    );
    let held = open_at_5s.expect("measured");
    assert!(
        held <= MAX_CONNECTIONS,
        "{held} of 1000 open at once: the cap of {MAX_CONNECTIONS} did not hold"
    );
    assert!(all_closed_at.is_some(), "some connections were never closed");
    let longest = last_silent.expect("closed");
    assert!(longest <= IDLE_TIMEOUT + SLACK, "{longest:?}");
    drop(silent);

    // The panel still serves, and counted what it refused.
    let state = get(&addr, "/api/state", &addr, "");
    assert_eq!(status(&state), 200, "{state}");
    let body = state.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    let v: serde_json::Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {body}"));
    let g = &v["ground"];
    println!("panel counters: {g}");
    assert_eq!(g["forbidden"].as_u64(), Some(5), "{g}");
    assert!(
        g["connections_refused"].as_u64() >= Some((1000 - MAX_CONNECTIONS) as u64),
        "{g}"
    );
    assert!(g["connections_timed_out"].as_u64() >= Some(1), "{g}");
    assert_eq!(g["unauthorized"].as_u64(), Some(1), "{g}");
    // The six refusals came within about a second: the event list shows few of them, the
    // log all (below).
    let listed = v["events"]
        .as_array()
        .expect("events")
        .iter()
        .filter(|e| e["text"].as_str().is_some_and(|t| t.contains("refused")))
        .count();
    println!("refusal events listed: {listed} of 6");
    assert!(listed < 6, "{}", v["events"]);

    ground.send_line("quit");
    let exit = ground.wait(Duration::from_secs(30));
    let log = ground.log();
    assert!(exit.success(), "{exit}\n{log}");
    // The token is printed once, for the operator, and in no log line.
    assert_eq!(log.matches(token.as_str()).count(), 1, "{log}");
    let logged: Vec<&str> = log.lines().filter(|l| l.starts_with('{')).collect();
    let refusals_logged = logged.iter().filter(|l| l.contains(" refused: ")).count();
    assert!(refusals_logged >= 6, "{refusals_logged} refusals logged:\n{log}");
    assert!(logged.iter().all(|l| !l.contains(&token)), "{log}");
}
