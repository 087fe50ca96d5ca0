//! The distributed system as separate OS processes on loopback: `aerotouch-sim serve`
//! (the vehicle's hardware and its flight controller on MAVLink/UDP), `aerotouch-onboard
//! run` (the agent, the vehicle's Zenoh router) and `aerotouch-ground` (the operator's
//! router), plus a raw Zenoh client of the test's own that watches the agent's telemetry
//! and plays the attacker. Zenoh over mutual TLS with certificates from `aerotouch-ground
//! keys init` and both routers' access control, as a user deploys it; the test's client
//! holds the ground's certificate (and the simulator's, to inject faults on the vehicle).
//! Free ports for every run; a deadline on every wait.
//!
//! These run one at a time (a lock): each is a real-time system sharing two cores.

use aerotouch_e2e::{binary, free_udp_port, run_with_deadline, serial, Proc, TempDir};
use aerotouch_link::security::Identity;
use aerotouch_link::zenoh::Wait;
use aerotouch_link::{decode_sample, unix_now_s, LinkConfig, Principal, Role, Security};
use aerotouch_proto::keys::{GroundId, Keys, VehicleId};
use aerotouch_proto::message::{
    ForceCommand, LeaseAction, LeaseRequest, ModeRequest, ParamReply, ParamRequest, SimFault, StateTelemetry,
};
use aerotouch_proto::mode::{FdSource, Trip};
use aerotouch_proto::wire::Sender;
use aerotouch_proto::{Mode, ModeCommand};
use std::collections::BTreeMap;
use std::net::{SocketAddr, UdpSocket};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The vehicle: agent and simulator, and where the ground must listen.
struct Vehicle {
    keys: Keys,
    ground: String,
    onboard_endpoint: String,
    onboard: Proc,
    sim: Proc,
    key_dir: TempDir,
}

impl Vehicle {
    fn start(name: &str) -> Vehicle {
        let mavlink = format!("127.0.0.1:{}", free_udp_port());
        Vehicle::spawn(name, &mavlink, &mavlink)
    }

    /// The agent told its flight controller is at `agent_fc`, the simulator's listening at
    /// `sim_fc` (the same address, unless something sits between them). Both sign MAVLink
    /// with a key made for this vehicle by `aerotouch-onboard mavlink-key`, as a user would;
    /// Zenoh's certificates come from `aerotouch-ground keys init`.
    fn spawn(name: &str, agent_fc: &str, sim_fc: &str) -> Vehicle {
        let ground = format!("quic/127.0.0.1:{}", free_udp_port());
        let onboard_endpoint = format!("quic/127.0.0.1:{}", free_udp_port());
        let key_dir = TempDir::new(&format!("{name}-key"));
        aerotouch_e2e::zenoh_keys(key_dir.path(), name);
        let zenoh_keys = key_dir.path().to_str().expect("utf-8 path").to_string();
        let key = key_dir.path().join("fc.key");
        let key = key.to_str().expect("utf-8 path");
        let made = run_with_deadline(
            Command::new(binary("aerotouch-onboard")).args(["mavlink-key", key]),
            Duration::from_secs(30),
        );
        assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let onboard = Proc::spawn(
            "onboard",
            &binary("aerotouch-onboard"),
            &s(&[
                "run",
                "--vehicle",
                name,
                "--listen",
                &onboard_endpoint,
                "--connect",
                &ground,
                "--fc",
                agent_fc,
                "--fc-key",
                key,
                "--keys",
                &zenoh_keys,
                "--status-every",
                "2",
                "--exit-on-stdin-close",
            ]),
        );
        let sim = Proc::spawn(
            "sim",
            &binary("aerotouch-sim"),
            &s(&[
                "serve",
                "--vehicle",
                name,
                "--connect",
                &onboard_endpoint,
                "--mavlink",
                sim_fc,
                "--mavlink-key",
                key,
                "--keys",
                &zenoh_keys,
                "--status-every",
                "2",
                "--exit-on-stdin-close",
            ]),
        );
        Vehicle {
            keys: Keys::new(VehicleId::new(name).expect("name")),
            ground,
            onboard_endpoint,
            onboard,
            sim,
            key_dir,
        }
    }

    /// A Zenoh client of the test's own on the vehicle's router, presenting `principal`'s
    /// certificate.
    fn session(&self, principal: Principal) -> aerotouch_link::zenoh::Session {
        LinkConfig {
            role: Role::Client,
            listen: Vec::new(),
            connect: vec![self.onboard_endpoint.clone()],
            lease_ms: 1000,
            security: Security {
                tls: Some(Identity::from_dir(self.key_dir.path(), principal).expect("identity")),
                ..Security::default()
            },
        }
        .open()
        .expect("test client session")
    }

    /// A publisher with the simulator's certificate: how a fault is injected on the vehicle
    /// (the access control refuses `sim/*` from anyone else).
    fn on_vehicle_publisher(
        &self,
        key: &str,
    ) -> (
        aerotouch_link::zenoh::Session,
        aerotouch_link::zenoh::pubsub::Publisher<'static>,
    ) {
        let session = self.session(Principal::Sim(self.keys.vehicle().clone()));
        let publisher = session.declare_publisher(key.to_string()).wait().expect("publisher");
        (session, publisher)
    }

    fn logs(&self) -> String {
        format!(
            "--- onboard ---\n{}\n--- sim ---\n{}",
            self.onboard.log(),
            self.sim.log()
        )
    }

    /// `aerotouch-ground <command> ...` on this vehicle, listening where the agent connects.
    fn ground(&self, command: &str, args: &[&str]) -> Proc {
        self.ground_at(command, &["--listen", &self.ground], args)
    }

    /// A second operator's `aerotouch-ground <command> ...`: a client of the vehicle's
    /// router (the first ground's router has the agent's connection).
    fn second_ground(&self, command: &str, args: &[&str]) -> Proc {
        self.ground_at(
            command,
            &["--role", "client", "--connect", &self.onboard_endpoint],
            args,
        )
    }

    /// Without Rerun and the panel, unless `args` asks for them.
    fn ground_at(&self, command: &str, link: &[&str], args: &[&str]) -> Proc {
        let mut all = vec![command];
        for view in ["--rerun", "--panel"] {
            if !args.contains(&view) {
                all.extend([view, "off"]);
            }
        }
        all.extend([
            "--vehicle",
            self.keys.vehicle().as_str(),
            "--keys",
            self.key_dir.path().to_str().expect("utf-8 path"),
        ]);
        all.extend_from_slice(link);
        all.extend_from_slice(args);
        let args: Vec<String> = all.iter().map(|x| x.to_string()).collect();
        Proc::spawn("ground", &binary("aerotouch-ground"), &args)
    }
}

impl Drop for Vehicle {
    fn drop(&mut self) {
        self.sim.stop();
        self.onboard.stop();
    }
}

/// The test's own Zenoh client on the vehicle's router: records the agent's telemetry.
struct Watcher {
    session: aerotouch_link::zenoh::Session,
    rows: Arc<Mutex<Vec<(f64, StateTelemetry)>>>,
    _sub: aerotouch_link::zenoh::pubsub::Subscriber<()>,
}

impl Watcher {
    fn new(v: &Vehicle) -> Watcher {
        let session = v.session(Principal::Ground);
        let rows = Arc::new(Mutex::new(Vec::new()));
        let r = rows.clone();
        let sub = session
            .declare_subscriber(v.keys.telemetry_state())
            .callback(move |s| {
                if let Ok(env) = decode_sample::<StateTelemetry>(&s) {
                    if let Ok(mut g) = r.lock() {
                        g.push((unix_now_s(), env.body));
                    }
                }
            })
            .wait()
            .expect("subscribe");
        Watcher {
            session,
            rows,
            _sub: sub,
        }
    }

    fn latest(&self) -> Option<StateTelemetry> {
        self.rows.lock().ok().and_then(|g| g.last().map(|r| r.1.clone()))
    }

    fn since(&self, t: f64) -> Vec<(f64, StateTelemetry)> {
        self.rows
            .lock()
            .map(|g| g.iter().filter(|r| r.0 >= t).cloned().collect())
            .unwrap_or_default()
    }

    /// Waits for a telemetry message that satisfies `pred`; returns when it arrived.
    fn wait_for(&self, what: &str, timeout: Duration, v: &Vehicle, pred: impl Fn(&StateTelemetry) -> bool) -> f64 {
        let start = Instant::now();
        let from = unix_now_s() - 0.001;
        loop {
            if let Some((t, _)) = self.since(from).into_iter().find(|(_, s)| pred(s)) {
                return t;
            }
            assert!(
                start.elapsed() < timeout,
                "timed out after {timeout:?} waiting for {what}; last telemetry {:?}\n{}",
                self.latest(),
                v.logs()
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn publisher(&self, key: &str) -> aerotouch_link::zenoh::pubsub::Publisher<'static> {
        self.session
            .declare_publisher(key.to_string())
            .wait()
            .expect("publisher")
    }

    /// A ground of the test's own on this session: its liveliness token (the agent obeys
    /// only a live ground, docs/protocol.md "The command lease") and its sender, once the
    /// agent counts the token.
    fn ground(&self, v: &Vehicle, name: &str) -> (aerotouch_link::zenoh::liveliness::LivelinessToken, Sender) {
        let before = self.latest().map_or(0, |s| s.lease.grounds);
        let token = self
            .session
            .liveliness()
            .declare_token(v.keys.alive_ground(&GroundId::new(name).expect("a ground name")))
            .wait()
            .expect("token");
        self.wait_for("the agent to see the test's ground", Duration::from_secs(5), v, |s| {
            s.lease.grounds > before
        });
        (token, Sender::new(name))
    }
}

fn ready(s: &StateTelemetry) -> bool {
    s.control.features_fresh && s.position_m.is_some() && s.link.flight_controller_age_s.is_some()
}

/// Sine through contact, as a user flies it: the ground's `fly` writes the metrics.
#[test]
fn a_sine_is_tracked_through_contact_across_processes() {
    let _one = serial();
    let v = Vehicle::start("e2e-sine");
    let dir = aerotouch_e2e::TempDir::new("e2e-sine");
    let json = dir.path().join("fly.json");
    let mut ground = v.ground(
        "fly",
        &[
            "--profile",
            "sine",
            "--duration",
            "20",
            "--json",
            json.to_str().expect("utf-8 path"),
        ],
    );
    let status = ground.wait(Duration::from_secs(150));
    let log = ground.log();
    assert!(status.success(), "ground failed: {status}\n{log}\n{}", v.logs());
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parses");
    let run = &report["runs"][0];
    assert_eq!(run["outcome"], "ok", "{run}");
    let m = &run["metrics"];
    let t = &run["metrics_true"];
    eprintln!("measured {m}\ntrue {t}\nlatency {}", run["latency"]);
    // The lockstep runner's figures for this world are M ≈ 0.77, μ ≈ 0.24 N (measured);
    // a real-time run over sockets must stay in that class.
    assert!(m["mean_abs_error_n"].as_f64().expect("μ") < 0.45, "{m}");
    assert!(m["max_abs_error_n"].as_f64().expect("M") < 1.5, "{m}");
    assert!(t["mean_abs_error_n"].as_f64().expect("true μ") < 0.45, "{t}");
    // The tool never left the surface; the agent may believe itself detached for a moment
    // in a force dip (a CI run measured 0.34 s of 20: real time is not deterministic).
    assert_eq!(t["contact_lost_s"].as_f64(), Some(0.0), "{t}");
    assert!(m["contact_lost_s"].as_f64().expect("lost") < 1.0, "{m}");
    // The window's rows: 20 s at the agent's 25 Hz telemetry is 500; three quarters at least.
    assert!(run["samples"].as_u64().expect("samples") > 375, "{run}");
    // Nothing was rejected on a clean run.
    assert_eq!(run["counters"]["messages_rejected"], 0, "{run}");
}

/// The `haptic` messages on `vehicle`'s panel WebSocket at `addr` over `listen` (a
/// minimal client: no extensions asked, so the server's text frames are plain JSON in the
/// byte stream, `{"haptic":{…},"type":"haptic",…}` with its keys sorted).
fn panel_haptic_messages(addr: &str, vehicle: &str, token: &str, listen: Duration) -> Vec<String> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).expect("connect to the panel");
    s.set_read_timeout(Some(Duration::from_millis(100))).expect("timeout");
    let request = format!(
        "GET /api/vehicles/{vehicle}/ws HTTP/1.1\r\nHost: {addr}\r\nSec-WebSocket-Protocol: aerotouch, aerotouch.token.{token}\r\n\
         Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    );
    s.write_all(request.as_bytes()).expect("send");
    let start = Instant::now();
    let mut got = Vec::new();
    let mut buf = [0u8; 65536];
    while start.elapsed() < listen {
        if let Ok(n) = s.read(&mut buf) {
            got.extend_from_slice(&buf[..n]);
        }
    }
    let text = String::from_utf8_lossy(&got);
    assert!(text.starts_with("HTTP/1.1 101"), "{}", &text[..text.len().min(200)]);
    let tail = "\"type\":\"haptic\"";
    text.match_indices(tail)
        .filter_map(|(end, _)| {
            let from = text[..end].rfind("{\"haptic\":")?;
            Some(text[from..end + tail.len()].to_string())
        })
        .collect()
}

/// A haptic device drives the vehicle (`aerotouch-ground haptic --device sim`): the
/// simulated operator engages, means the sine from the touch-down they see and lets go at
/// its end; the hand feels the contact force. Then the device is unplugged mid-contact,
/// and the agent ramps down as for a lost stream; then E-STOP is pressed on the handle, and
/// the agent takes the stop.
#[test]
fn a_haptic_device_drives_the_force_and_a_lost_device_or_an_estop_ends_it() {
    let _one = serial();
    let v = Vehicle::start("e2e-haptic");
    let w = Watcher::new(&v);
    let dir = aerotouch_e2e::TempDir::new("e2e-haptic");
    let json = dir.path().join("haptic.json");
    let rows = dir.path().join("rows.csv");
    let path = |p: &std::path::Path| p.to_str().expect("utf-8 path").to_string();
    let rrd = dir.path().join("haptic.rrd");
    let (json_s, rows_s, rerun_s) = (path(&json), path(&rows), format!("save:{}", path(&rrd)));
    let mut ground = v.ground(
        "haptic",
        &[
            "--device",
            "sim",
            "--profile",
            "sine",
            "--duration",
            "20",
            "--json",
            &json_s,
            "--rows",
            &rows_s,
            "--rerun",
            &rerun_s,
            "--panel",
            "127.0.0.1:0",
        ],
    );
    // The panel shows the device's status: its WebSocket carries `haptic` messages.
    w.wait_for("track", Duration::from_secs(90), &v, |s| s.control.mode == Mode::Track);
    let panel = ground
        .log()
        .lines()
        .find_map(|l| l.split_once("panel on http://").map(|(_, r)| r.to_string()))
        .expect("the panel's address");
    let (addr, token) = panel
        .split_once("/#token=")
        .map(|(a, t)| {
            (
                a.to_string(),
                t.split_whitespace().next().unwrap_or_default().to_string(),
            )
        })
        .expect("address and token");
    let haptic = panel_haptic_messages(&addr, v.keys.vehicle().as_str(), &token, Duration::from_secs(2));
    eprintln!("{} haptic messages on the panel's WebSocket in 2 s", haptic.len());
    assert!(
        (12..=25).contains(&haptic.len()),
        "{} haptic messages in 2 s: {haptic:?}",
        haptic.len()
    );
    assert!(haptic.iter().any(|m| m.contains("\"engaged\":true")), "{haptic:?}");
    // And a browser shows them: the panel's "Haptic device" box, engaged, its figures moving.
    let web = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../web");
    let box_json = dir.path().join("haptic-box.json");
    let out = run_with_deadline(
        aerotouch_e2e::browser_command()
            .arg(web.join("tests/haptic.mjs"))
            .args([
                "--url",
                &format!("http://{addr}/"),
                "--token",
                &token,
                "--json",
                &path(&box_json),
            ]),
        Duration::from_secs(90),
    );
    assert!(
        out.status.success(),
        "the panel's haptic box:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprint!("{}", String::from_utf8_lossy(&out.stdout));
    let status = ground.wait(Duration::from_secs(150));
    let log = ground.log();
    assert!(status.success(), "ground failed: {status}\n{log}\n{}", v.logs());
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parses");
    let run = &report["runs"][0];
    eprintln!("{run:#}");
    assert_eq!(run["outcome"], "ok", "{run}");
    assert_eq!(run["ended_by"], "released", "{run}");
    let intent = &run["intent_metrics_true"];
    // The operator's intent against the true contact force, the whole loop's error (hand
    // included): the lockstep runner measures 0.58 N for this loop without delay.
    assert!(intent["mean_abs_error_n"].as_f64().expect("μ") < 1.0, "{intent}");
    assert_eq!(intent["contact_lost_s"].as_f64(), Some(0.0), "{intent}");
    // The hand feels the contact force (scaled back), lagging by the filter and the link.
    let reflected = run["reflected_error_rms_n"].as_f64().expect("reflected error");
    assert!(reflected < 0.2, "reflected − true rms {reflected} N");
    // The passivity controller holds W at its bound, 20 mJ below zero, and the handle does
    // not swing (the loop without the controller moves it at 13–21 mm/s rms in lockstep).
    let st = &run["status"];
    assert!(st["min_observed_j"].as_f64().expect("W") >= -0.0201, "{st}");
    assert!(run["speed_rms_mps"].as_f64().expect("speed") < 0.015, "{run}");
    // The device loop ran at its rate: ~1000 samples a second, rows every 10 ms.
    let samples = st["samples"].as_u64().expect("samples");
    let csv = std::fs::read_to_string(&rows).expect("rows");
    let lines = csv.lines().count() as u64;
    assert!(
        samples > 0 && lines * 10 > samples * 9 / 10 && lines * 10 < samples * 11 / 10 + 100,
        "{samples} samples, {lines} rows"
    );
    assert!(csv.starts_with("t_s,intended_n,engaged,f_d_target_n"), "{}", &csv[..80]);
    // Rerun has the haptic series, at 50 Hz, over the task (PyPI's rerun-sdk reads it).
    let rrd_report = aerotouch_e2e::check_rrd(&rrd, &["--kind", "live", "--min-span", "20", "--haptic", "20"]);
    eprintln!("{rrd_report}");
    w.wait_for("hover after the haptic task", Duration::from_secs(30), &v, |s| {
        s.control.mode == Mode::Hover
    });

    // 3 s into contact, the device lost (an Inverse3 through the stand-in for Haply's
    // Inverse Service, killed: its socket gone): nothing more is streamed, and the agent
    // trips on the lost stream (its 0.25 s hold); E-STOP pressed on the handle: a force stop
    // goes out. Either way the agent ramps down, retreats and hovers, and the task failed.
    for (fault, trip, says, within_s) in [
        ("inverse3 service killed", Trip::StreamLost, "device lost", 1.5),
        ("--sim-estop-after", Trip::Stopped, "the task ended: estop", 1.0),
    ] {
        let json = path(&dir.path().join("fault.json"));
        let mut service = None;
        let mut args: Vec<String> = ["--profile", "sine", "--duration", "20", "--json", &json]
            .map(String::from)
            .to_vec();
        if fault.starts_with("inverse3") {
            let port = aerotouch_e2e::free_tcp_port();
            let svc = Proc::spawn(
                "haply-service",
                &binary("aerotouch-sim"),
                &["haply-service".into(), "--listen".into(), format!("127.0.0.1:{port}")],
            );
            // Listening once it says so.
            let t = Instant::now();
            while !svc.log().contains("stand-in on ws://") {
                assert!(t.elapsed() < Duration::from_secs(10), "the stand-in: {}", svc.log());
                std::thread::sleep(Duration::from_millis(20));
            }
            service = Some(svc);
            args.extend([
                "--device".into(),
                "inverse3".into(),
                "--inverse3-url".into(),
                format!("ws://127.0.0.1:{port}"),
            ]);
        } else {
            args.extend(["--device", "sim", fault, "3"].map(String::from));
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut ground = v.ground("haptic", &args);
        let in_track = w.wait_for("track", Duration::from_secs(90), &v, |s| s.control.mode == Mode::Track);
        if let Some(svc) = &mut service {
            std::thread::sleep(Duration::from_secs_f64((in_track + 3.0 - unix_now_s()).max(0.0)));
            svc.kill();
        }
        let noticed = w.wait_for(&format!("the agent's {trip:?}"), Duration::from_secs(10), &v, |s| {
            s.safing == Some(trip)
        });
        let status = ground.wait(Duration::from_secs(60));
        let log = ground.log();
        assert_eq!(status.code(), Some(1), "{fault}: the task failed\n{log}");
        assert!(log.contains(says), "{log}");
        let hover = w.wait_for("hover", Duration::from_secs(30), &v, |s| s.control.mode == Mode::Hover);
        assert!(
            w.since(in_track)
                .iter()
                .any(|(_, s)| s.f_d_source == FdSource::RampDown),
            "{fault}: no ramp-down"
        );
        eprintln!(
            "{fault} 3 s into contact: the agent's {trip:?} {:.2} s after the touch-down, hover {:.1} s after that",
            noticed - in_track,
            hover - noticed
        );
        assert!(
            noticed - in_track < 3.0 + within_s,
            "{fault}: {:.2} s after the touch-down",
            noticed - in_track
        );
    }
}

/// Kill the ground mid-contact: the agent notices, ramps the force down, detaches and
/// hovers, and stays there; a new ground connects and commands it again.
#[test]
fn losing_the_ground_ramps_down_detaches_and_waits_for_a_new_command() {
    let _one = serial();
    let v = Vehicle::start("e2e-ground-loss");
    let w = Watcher::new(&v);
    let mut ground = v.ground("fly", &["--profile", "sine", "--duration", "60"]);
    let in_track = w.wait_for("track", Duration::from_secs(90), &v, |s| s.control.mode == Mode::Track);
    std::thread::sleep(Duration::from_secs(3));
    let killed = unix_now_s();
    ground.kill();
    // Over QUIC (UDP) a killed ground closes nothing: the agent notices either the f_d
    // stream's hold running out (0.25 s) or the ground's lease (1 s), whichever is first;
    // both are the ground gone, and both ramp down.
    let noticed = w.wait_for("the agent to notice", Duration::from_secs(5), &v, |s| {
        matches!(s.safing, Some(Trip::GroundLost | Trip::StreamLost))
    });
    let hover = w.wait_for("hover after the retreat", Duration::from_secs(30), &v, |s| {
        s.control.mode == Mode::Hover
    });
    let rows = w.since(killed);
    // While still tracking after the loss, f_d is ramped down to the release force with
    // its derivatives continuous: a reference rising when the ground died rises on a little
    // (ḟ·τ), then only falls.
    let ramp: Vec<f64> = rows
        .iter()
        .filter(|(t, s)| *t >= noticed && s.control.mode == Mode::Track)
        .map(|(_, s)| s.control.f_d_n)
        .collect();
    assert!(ramp.len() > 20, "a ramp, not a jump: {} rows", ramp.len());
    let peak = ramp
        .iter()
        .copied()
        .enumerate()
        .fold((0, f64::MIN), |a, (i, f)| if f > a.1 { (i, f) } else { a });
    assert!(peak.1 <= ramp[0] + 0.4, "f_d rose from {} to {} N", ramp[0], peak.1);
    assert!(
        ramp[peak.0..].windows(2).all(|p| p[1] <= p[0] + 1e-6),
        "f_d rose again during the ramp-down: {ramp:?}"
    );
    let last = *ramp.last().expect("rows");
    assert!((0.25..=0.4).contains(&last), "ramped down to {last} N");
    let left = rows
        .iter()
        .find(|(_, s)| s.control.mode == Mode::Retreat)
        .expect("a retreat");
    eprintln!(
        "ground killed {:.1} s into track; loss noticed after {:.0} ms; ramp-down {:.2} s; hover {:.1} s after the kill",
        killed - in_track,
        (noticed - killed) * 1e3,
        left.0 - noticed,
        hover - killed
    );
    assert!(noticed - killed < 1.5, "noticed after {:.2} s", noticed - killed);
    // It does not resume on its own.
    std::thread::sleep(Duration::from_secs(3));
    assert!(
        w.since(hover).iter().all(|(_, s)| s.control.mode == Mode::Hover),
        "it moved without a command"
    );
    // A new ground reconnects and is obeyed.
    let mut station = v.ground("station", &[]);
    let start = Instant::now();
    while !v.onboard.log().matches("ground connected").count().ge(&2) {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "the agent never saw the new ground\n{}",
            v.logs()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_secs(1));
    assert!(
        w.since(hover).iter().all(|(_, s)| s.control.mode == Mode::Hover),
        "it moved when the ground came back"
    );
    station.send_line("align");
    w.wait_for("align from the new ground", Duration::from_secs(10), &v, |s| {
        s.control.mode == Mode::Align
    });
    w.wait_for("the latch cleared", Duration::from_secs(5), &v, |s| s.safing.is_none());
    station.send_line("quit");
    station.wait(Duration::from_secs(10));
}

/// The flight controller goes silent mid-contact: the agent leaves the surface, says why,
/// and refuses to fly again until it is back.
#[test]
fn a_silent_flight_controller_stops_the_task_and_blocks_new_ones() {
    let _one = serial();
    let v = Vehicle::start("e2e-fc-loss");
    let w = Watcher::new(&v);
    // Declared at the start, as a station declares its publishers (used below).
    let mode = w.publisher(&v.keys.cmd_mode());
    let lease = w.publisher(&v.keys.cmd_lease());
    let _ground = v.ground("fly", &["--profile", "sine", "--duration", "60"]);
    w.wait_for("track", Duration::from_secs(90), &v, |s| s.control.mode == Mode::Track);
    std::thread::sleep(Duration::from_secs(2));
    let (_on_vehicle, fault) = v.on_vehicle_publisher(&v.keys.sim_fault());
    let mut sender = Sender::new("test");
    let silenced = unix_now_s();
    fault
        .put(sender.encode(
            &SimFault {
                fc_silent: Some(true),
                camera_off: None,
            },
            unix_now_s(),
        ))
        .wait()
        .expect("put");
    let left = w.wait_for("leaving track", Duration::from_secs(5), &v, |s| {
        s.control.mode != Mode::Track
    });
    let lost = w.wait_for("flight controller lost", Duration::from_secs(5), &v, |s| {
        s.safing == Some(Trip::FlightControllerLost)
    });
    eprintln!(
        "flight controller silenced: track left after {:.0} ms (stale state), heartbeat loss declared after {:.0} ms",
        (left - silenced) * 1e3,
        (lost - silenced) * 1e3
    );
    assert!(left - silenced < 0.5, "left track after {:.2} s", left - silenced);
    assert!(lost - silenced < 3.0);
    let after = w.since(left);
    assert!(
        after.iter().all(|(_, s)| s.control.mode != Mode::Track),
        "tracked on without a flight controller"
    );
    // Align is refused while it is lost, from whoever commands: the test takes command
    // over from the flying ground first.
    let (_token, mut ground) = w.ground(&v, "test-ground");
    lease
        .put(ground.encode(
            &LeaseRequest {
                action: LeaseAction::TakeOver,
            },
            unix_now_s(),
        ))
        .wait()
        .expect("put");
    w.wait_for("the takeover", Duration::from_secs(3), &v, |s| {
        s.lease.holder.as_deref() == Some("test-ground")
    });
    let before = w.latest().expect("telemetry").counters.commands_rejected;
    // Pressed once: it must arrive (a CI run once lost a first align on a fresh publisher,
    // before the QUIC links kept to one stream, `aerotouch_link::quic_link_endpoint`).
    mode.put(ground.encode(
        &aerotouch_proto::message::ModeRequest {
            command: aerotouch_proto::ModeCommand::Align,
        },
        unix_now_s(),
    ))
    .wait()
    .expect("put");
    w.wait_for("the align refused", Duration::from_secs(2), &v, |s| {
        s.counters.commands_rejected > before
    });
    assert!(
        v.onboard.log().contains("the flight controller is lost"),
        "refused for another reason:\n{}",
        v.onboard.log()
    );
    std::thread::sleep(Duration::from_millis(500));
    assert!(w
        .latest()
        .is_some_and(|s| s.control.mode != Mode::Align && s.control.mode != Mode::Track));
}

/// Two operators, one vehicle: the flying ground holds the command lease; a second live
/// ground's commands are refused, counted and named, and leave the flight alone; a second
/// station says who commands and takes over only when told; the first sees it and stops;
/// the vehicle ramps down and retreats, and then obeys the new commander.
#[test]
fn a_second_ground_is_refused_until_it_takes_over() {
    let _one = serial();
    let v = Vehicle::start("e2e-lease");
    let w = Watcher::new(&v);
    let (mode, force) = (w.publisher(&v.keys.cmd_mode()), w.publisher(&v.keys.cmd_force()));
    let mut first = v.ground("fly", &["--profile", "sine", "--duration", "60"]);
    w.wait_for("track", Duration::from_secs(90), &v, |s| s.control.mode == Mode::Track);
    let holder = w
        .latest()
        .and_then(|s| s.lease.holder)
        .expect("the flying ground holds the lease");
    assert!(holder.starts_with("ground-"), "{holder}");

    // A second live ground commands: an approach, a sample, a parameter set. All refused.
    let (_token, mut second) = w.ground(&v, "second-ground");
    let before = w.latest().expect("telemetry");
    let commanded = unix_now_s();
    let approach = ModeRequest {
        command: ModeCommand::Approach,
    };
    mode.put(second.encode(&approach, unix_now_s())).wait().expect("put");
    let sample = ForceCommand::Sample {
        jet: [6.0, 0.0, 0.0, 0.0, 0.0],
        hold_s: 0.25,
    };
    force.put(second.encode(&sample, unix_now_s())).wait().expect("put");
    let set = ParamRequest::Set {
        values: BTreeMap::from([("controller.gains.lambda3".to_string(), 0.5)]),
    };
    let replies = w
        .session
        .get(v.keys.cmd_params())
        .payload(second.encode(&set, unix_now_s()))
        .timeout(Duration::from_secs(3))
        .wait()
        .expect("get");
    let reply = decode_sample::<ParamReply>(
        replies
            .recv_timeout(Duration::from_secs(3))
            .expect("recv")
            .expect("a reply")
            .result()
            .expect("ok"),
    )
    .expect("decodes")
    .body;
    assert!(
        reply.values.is_empty() && reply.rejected["*"].contains(&holder),
        "{reply:?}"
    );
    w.wait_for("the refusals counted", Duration::from_secs(3), &v, |s| {
        s.lease.refused >= before.lease.refused + 3
    });
    std::thread::sleep(Duration::from_millis(500));
    let after = w.latest().expect("telemetry");
    assert_eq!(after.lease.refused - before.lease.refused, 3, "{:?}", after.lease);
    assert!(
        after.counters.commands_rejected >= before.counters.commands_rejected + 3,
        "{:?}",
        after.counters
    );
    let why = after.lease.last_refusal.clone().unwrap_or_default();
    assert!(why.contains(&holder), "the refusal names the holder: {why}");
    assert_eq!(after.lease.holder.as_deref(), Some(holder.as_str()));
    // The flight went on: tracking, the holder's stream (the sine's 1–3 N), never the
    // second's 6 N.
    let disturbed = w
        .since(commanded)
        .into_iter()
        .find(|(_, s)| s.control.mode != Mode::Track || s.f_d_source != FdSource::Stream || s.control.f_d_n > 3.05);
    assert!(disturbed.is_none(), "the flight was disturbed: {disturbed:?}");

    // A second operator's station says who commands: its `align` goes out and the agent
    // refuses it; it streams no f_d into a refusal; it commands after `take-over`.
    let mut station = v.second_ground("station", &[]);
    w.wait_for("the station's token", Duration::from_secs(20), &v, |s| {
        s.lease.grounds >= 3
    });
    let said = |station: &Proc, what: &str, n: usize| {
        let start = Instant::now();
        while station.log().matches(what).count() < n {
            assert!(
                start.elapsed() < Duration::from_secs(5),
                "the station did not say `{what}`:\n{}",
                station.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    let commanded_by = format!("is commanded by {holder}");
    // Its status line names the holder: it has the vehicle's telemetry.
    said(&station, &format!("command {holder}"), 1);
    station.send_line("align");
    said(&station, &commanded_by, 1);
    w.wait_for("the station's align refused", Duration::from_secs(3), &v, |s| {
        s.lease.refused == after.lease.refused + 1
    });
    station.send_line("f 2.5");
    said(&station, &commanded_by, 2);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(
        w.latest().expect("telemetry").lease.refused,
        after.lease.refused + 1,
        "f_d streamed into a refusal"
    );
    let asked = unix_now_s();
    station.send_line("take-over");
    let took = w.wait_for("the takeover", Duration::from_secs(5), &v, |s| {
        s.lease
            .holder
            .as_ref()
            .is_some_and(|h| *h != holder && h.starts_with("ground-"))
    });
    let new_holder = w.latest().and_then(|s| s.lease.holder).expect("a holder");
    assert_eq!(w.latest().expect("telemetry").lease.takeovers, 1);
    // The old holder sees it and stops; its stream ends, so the vehicle ramps down and
    // retreats (the new commander streams nothing).
    let status = first.wait(Duration::from_secs(30));
    assert!(!status.success(), "the flight ended as if nothing happened");
    assert!(
        first
            .log()
            .contains(&format!("{new_holder} took command of vehicle e2e-lease over")),
        "{}",
        first.log()
    );
    w.wait_for("hover after the retreat", Duration::from_secs(30), &v, |s| {
        s.control.mode == Mode::Hover
    });
    let lost = w
        .since(took)
        .into_iter()
        .find(|(_, s)| s.safing == Some(Trip::StreamLost))
        .map(|(t, _)| t)
        .expect("the old stream's end: stream_lost");
    eprintln!(
        "takeover: {:.0} ms from the operator's command to the agent's telemetry; stream lost {:.0} ms later",
        (took - asked) * 1e3,
        (lost - took) * 1e3
    );
    // The new commander is obeyed.
    station.send_line("align");
    w.wait_for("align from the new commander", Duration::from_secs(10), &v, |s| {
        s.control.mode == Mode::Align
    });
    station.send_line("hold");
    station.send_line("quit");
    station.wait(Duration::from_secs(10));
    // It released the lease on the way out.
    w.wait_for("the lease released", Duration::from_secs(5), &v, |s| {
        s.lease.holder.is_none()
    });
}

/// Garbage and out-of-range commands from a raw Zenoh client: each rejected and counted,
/// nothing applied, the agent unharmed.
#[test]
fn malformed_and_out_of_range_commands_are_rejected_counted_and_not_applied() {
    let _one = serial();
    let v = Vehicle::start("e2e-bad-input");
    let w = Watcher::new(&v);
    w.wait_for("the vehicle ready", Duration::from_secs(60), &v, ready);
    let before = w.latest().expect("telemetry");
    let force = w.publisher(&v.keys.cmd_force());
    let mode = w.publisher(&v.keys.cmd_mode());
    let put = |p: &aerotouch_link::zenoh::pubsub::Publisher<'static>, bytes: Vec<u8>| {
        p.put(bytes).wait().expect("put");
        std::thread::sleep(Duration::from_millis(20));
    };
    let now = unix_now_s();
    let envelope = |kind: &str, body: &str, schema: u32| {
        format!(r#"{{"schema":{schema},"kind":"{kind}","sender":"attacker","seq":1,"stamp_s":{now},"body":{body}}}"#)
            .into_bytes()
    };
    // Malformed: each a decode error (counted as messages_rejected).
    const CURRENT: u32 = aerotouch_proto::wire::SCHEMA_VERSION;
    const WRONG: u32 = CURRENT + 1;
    let malformed: Vec<(&aerotouch_link::zenoh::pubsub::Publisher<'static>, Vec<u8>)> = vec![
        (&force, b"not json".to_vec()),
        (&force, vec![0xff, 0x00, 0x13]),
        (
            &force,
            envelope("force", r#"{"type":"sample","jet":[1,0,0,0,0],"hold_s":0.2}"#, WRONG),
        ),
        (&force, envelope("mode", r#"{"command":"align"}"#, CURRENT)),
        (
            &force,
            envelope(
                "force",
                r#"{"type":"sample","jet":[null,0,0,0,0],"hold_s":0.2}"#,
                CURRENT,
            ),
        ),
        (
            &force,
            envelope(
                "force",
                r#"{"type":"sample","jet":[1,0,0,0,0],"hold_s":0.2,"x":1}"#,
                CURRENT,
            ),
        ),
        (&force, vec![b' '; 100 * 1024]),
        (&mode, envelope("mode", r#"{"command":"fly_away"}"#, CURRENT)),
        (&mode, b"{}".to_vec()),
    ];
    for (p, bytes) in &malformed {
        put(p, bytes.clone());
    }
    // Well-formed but refused by the supervisor (counted as commands_rejected), from a
    // live ground (the lease would refuse any other before the supervisor saw it).
    let (token, mut s) = w.ground(&v, "attacker-2");
    let refused = [
        r#"{"type":"sample","jet":[100.0,0,0,0,0],"hold_s":0.2}"#,
        r#"{"type":"sample","jet":[1.0,-100.0,0,0,0],"hold_s":0.2}"#,
        r#"{"type":"sample","jet":[1.0,0,0,0,0],"hold_s":30.0}"#,
        r#"{"type":"profile","profile":{"kind":"constant","force_n":50.0,"duration_s":5.0}}"#,
    ];
    for body in refused {
        let cmd: aerotouch_proto::message::ForceCommand = serde_json::from_str(body).expect("a force command");
        put(&force, s.encode(&cmd, unix_now_s()));
    }
    let n_malformed = malformed.len() as u64;
    let n_refused = refused.len() as u64;
    w.wait_for("the counters", Duration::from_secs(5), &v, |s| {
        s.counters.messages_rejected >= before.counters.messages_rejected + n_malformed
            && s.counters.commands_rejected >= before.counters.commands_rejected + n_refused
    });
    std::thread::sleep(Duration::from_millis(500));
    let after = w.latest().expect("telemetry");
    assert_eq!(
        after.counters.messages_rejected - before.counters.messages_rejected,
        n_malformed,
        "{after:?}"
    );
    assert_eq!(
        after.counters.commands_rejected - before.counters.commands_rejected,
        n_refused,
        "{after:?}"
    );
    // Nothing applied: still hovering, no stream taken, the flight controller left alone.
    assert_eq!(
        (after.control.mode, after.f_d_source),
        (Mode::Hover, FdSource::Standby),
        "{after:?}"
    );
    assert!(!after.link.fc_armed, "armed without an operator's command");
    // (A good sample is taken: the check above can tell.)
    put(
        &force,
        s.encode(
            &aerotouch_proto::message::ForceCommand::Sample {
                jet: [1.0, 0.0, 0.0, 0.0, 0.0],
                hold_s: 0.2,
            },
            unix_now_s(),
        ),
    );
    w.wait_for("the good sample taken", Duration::from_secs(3), &v, |s| {
        s.f_d_source == FdSource::Stream
    });
    assert!(
        v.onboard.log().contains("rejected cmd/force message"),
        "{}",
        v.onboard.log()
    );
    // Parameters: a bad set is refused with its reason, a get answers.
    let query = |req: &ParamRequest| -> ParamReply {
        let replies = w
            .session
            .get(v.keys.cmd_params())
            .payload(Sender::new("attacker-2").encode(req, unix_now_s()))
            .timeout(Duration::from_secs(3))
            .wait()
            .expect("get");
        let reply = replies
            .recv_timeout(Duration::from_secs(3))
            .expect("recv")
            .expect("a reply");
        decode_sample::<ParamReply>(reply.result().expect("ok"))
            .expect("decodes")
            .body
    };
    let bad = query(&ParamRequest::Set {
        values: BTreeMap::from([("controller.gains.m_d".to_string(), -1.0), ("nope".to_string(), 1.0)]),
    });
    assert!(bad.values.is_empty() && bad.rejected.contains_key("nope"), "{bad:?}");
    let got = query(&ParamRequest::Get {
        names: vec!["controller.gains.m_d".into()],
    });
    assert_eq!(got.values.get("controller.gains.m_d"), Some(&2.0), "{got:?}");
    assert!(got.specs["controller.gains.m_d"].live, "{got:?}");
    // A safety limit cannot be raised over the link (in hover, in range, a valid config).
    let up = query(&ParamRequest::Set {
        values: BTreeMap::from([("controller.modes.force_limit_n".to_string(), 30.0)]),
    });
    assert!(
        up.values.is_empty() && up.rejected["controller.modes.force_limit_n"].contains("safety limit"),
        "{up:?}"
    );
    let limit = query(&ParamRequest::Get {
        names: vec!["controller.modes.force_limit_n".into()],
    });
    assert_eq!(
        limit.values["controller.modes.force_limit_n"],
        limit.specs["controller.modes.force_limit_n"]
            .ceiling
            .expect("a ceiling"),
        "{limit:?}"
    );
    // Replayed mode commands are refused and counted, nothing applied: an hour-old align
    // (an outsider replaying a capture), and an align repeating a sequence its sender has
    // passed (the same identity at 0 again).
    // attacker-2 leaves (its lease ends with its token), the replayer is a live ground.
    drop(token);
    w.wait_for("the lease free", Duration::from_secs(5), &v, |s| {
        s.lease.holder.is_none()
    });
    let (_replayer_token, mut replayer) = w.ground(&v, "replayer");
    let before = w.latest().expect("telemetry");
    let hold = ModeRequest {
        command: ModeCommand::Hold,
    };
    let align = ModeRequest {
        command: ModeCommand::Align,
    };
    put(&mode, replayer.encode(&hold, unix_now_s()));
    put(&mode, replayer.encode(&hold, unix_now_s()));
    put(&mode, Sender::new("old-ground").encode(&align, unix_now_s() - 3600.0));
    put(&mode, Sender::new("replayer").encode(&align, unix_now_s()));
    w.wait_for("the replays counted", Duration::from_secs(5), &v, |s| {
        s.counters.messages_rejected >= before.counters.messages_rejected + 2
    });
    std::thread::sleep(Duration::from_millis(300));
    let after = w.latest().expect("telemetry");
    assert_eq!(
        after.counters.messages_rejected - before.counters.messages_rejected,
        2,
        "{after:?}"
    );
    assert_eq!(after.control.mode, Mode::Hover, "a replayed align was applied");
    // A fresh session's first message arrives (over QUIC with a stream per priority, 25 of
    // 60 were lost: the put overtook the declarations; see `quic_link_endpoint`). Each of
    // these sessions opens, declares a publisher and sends one undecodable message at once.
    let fresh = 12;
    let mut lost = 0;
    for _ in 0..fresh {
        let before = w.latest().expect("telemetry").counters.messages_rejected;
        let session = v.session(Principal::Ground);
        let p = session.declare_publisher(v.keys.cmd_force()).wait().expect("publisher");
        p.put(b"not json".to_vec()).wait().expect("put");
        // A lost message never arrives: the wait is generous, and short when it does.
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline && w.latest().is_some_and(|s| s.counters.messages_rejected == before) {
            std::thread::sleep(Duration::from_millis(10));
        }
        if w.latest().is_some_and(|s| s.counters.messages_rejected == before) {
            lost += 1;
        }
    }
    assert_eq!(lost, 0, "{lost} of {fresh} fresh sessions' first message never arrived");
    // Still alive and well.
    let t = unix_now_s();
    w.wait_for("telemetry after all that", Duration::from_secs(2), &v, |_| {
        unix_now_s() > t
    });
}

/// A UDP relay on the MAVLink link, where a forger on the vehicle's network would sit: it
/// forwards both ways, keeps the flight controller's frames to replay them later, and sends
/// frames of its own from the address each end pins (the agent's "flight controller", the
/// simulator's "companion").
struct Relay {
    to_agent: UdpSocket,
    to_fc: UdpSocket,
    fc: SocketAddr,
    agent: Arc<Mutex<Option<SocketAddr>>>,
    heard_from_fc: Arc<Mutex<Vec<Vec<u8>>>>,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Relay {
    /// Listens where the agent is told its flight controller is; forwards to `fc`.
    fn start(fc: SocketAddr) -> (Relay, SocketAddr) {
        let to_agent = UdpSocket::bind("127.0.0.1:0").expect("bind");
        let to_fc = UdpSocket::bind("127.0.0.1:0").expect("bind");
        let listen = to_agent.local_addr().expect("addr");
        let stop = Arc::new(AtomicBool::new(false));
        let agent = Arc::new(Mutex::new(None));
        let heard_from_fc = Arc::new(Mutex::new(Vec::new()));
        let mut threads = Vec::new();
        for (from, to, toward_fc) in [
            (
                to_agent.try_clone().expect("clone"),
                to_fc.try_clone().expect("clone"),
                true,
            ),
            (
                to_fc.try_clone().expect("clone"),
                to_agent.try_clone().expect("clone"),
                false,
            ),
        ] {
            let (stop, agent, heard) = (stop.clone(), agent.clone(), heard_from_fc.clone());
            from.set_read_timeout(Some(Duration::from_millis(100)))
                .expect("timeout");
            threads.push(std::thread::spawn(move || {
                let mut buf = [0u8; 600];
                while !stop.load(Ordering::Relaxed) {
                    let Ok((n, src)) = from.recv_from(&mut buf) else {
                        continue;
                    };
                    if toward_fc {
                        *agent.lock().expect("lock") = Some(src);
                        let _ = to.send_to(&buf[..n], fc);
                    } else if let Some(a) = *agent.lock().expect("lock") {
                        heard.lock().expect("lock").push(buf[..n].to_vec());
                        let _ = to.send_to(&buf[..n], a);
                    }
                }
            }));
        }
        let relay = Relay {
            to_agent,
            to_fc,
            fc,
            agent,
            heard_from_fc,
            stop,
            threads,
        };
        (relay, listen)
    }

    /// A datagram to the agent from its flight controller's address.
    fn forge_to_agent(&self, bytes: &[u8]) {
        let agent = self.agent.lock().expect("lock").expect("the agent has spoken");
        self.to_agent.send_to(bytes, agent).expect("send");
    }

    /// A datagram to the flight controller from its companion's address.
    fn forge_to_fc(&self, bytes: &[u8]) {
        self.to_fc.send_to(bytes, self.fc).expect("send");
    }

    /// What the flight controller sent, oldest first.
    fn heard_from_fc(&self) -> Vec<Vec<u8>> {
        self.heard_from_fc.lock().expect("lock").clone()
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// Forged MAVLink from the addresses each end trusts, mid-contact, in both directions:
/// unsigned frames, frames signed with another key, and replays of the flight controller's
/// own (to the agent, and back to the flight controller itself). A disarmed heartbeat
/// believed by the agent would end the track at once (before signing, one did in 5 ms); a
/// zero-thrust setpoint believed by the flight controller would drop the vehicle. Every one
/// is dropped and counted, and the vehicle keeps tracking.
#[test]
fn forged_mavlink_is_dropped_and_counted_and_the_track_goes_on() {
    let _one = serial();
    let fc: SocketAddr = format!("127.0.0.1:{}", free_udp_port()).parse().expect("addr");
    let (relay, agent_fc) = Relay::start(fc);
    let v = Vehicle::spawn("e2e-forged-mavlink", &agent_fc.to_string(), &fc.to_string());
    let w = Watcher::new(&v);
    let _ground = v.ground("fly", &["--profile", "sine", "--duration", "60"]);
    w.wait_for("track", Duration::from_secs(90), &v, |s| s.control.mode == Mode::Track);
    std::thread::sleep(Duration::from_secs(2));
    let before = w.latest().expect("telemetry").counters.messages_rejected;

    let autopilot = aerotouch_fc::FcIds {
        system: 1,
        component: 1,
        target_system: 1,
        target_component: 191,
    };
    let companion = aerotouch_fc::FcIds::default();
    let wrong = aerotouch_fc::Framing::signed(&aerotouch_fc::SigningKey::generate().expect("key"), 0);
    let disarmed = aerotouch_fc::autopilot_heartbeat(false, false);
    let falling = aerotouch_fc::attitude_target(
        &aerotouch_model::AttitudeSetpoint {
            world_from_body: nalgebra::UnitQuaternion::identity(),
            thrust: 0.0,
        },
        0,
        &companion,
    )
    .expect("finite");
    // Replays: the flight controller's frames of a second ago, oldest first.
    let mut old: Vec<Vec<u8>> = relay.heard_from_fc().into_iter().rev().skip(400).take(20).collect();
    old.reverse();
    assert_eq!(old.len(), 20, "the relay heard too little from the flight controller");
    let forged_at = unix_now_s();
    for i in 0..20u8 {
        relay.forge_to_agent(&aerotouch_fc::encode(&autopilot, i, &disarmed));
        relay.forge_to_agent(&wrong.encode(&autopilot, i, &disarmed));
        relay.forge_to_agent(&old[usize::from(i)]);
        relay.forge_to_fc(&aerotouch_fc::encode(&companion, i, &falling));
        relay.forge_to_fc(&wrong.encode(&companion, i, &falling));
        // Its own frames sent back: signed with the key, so only their source tells.
        relay.forge_to_fc(&old[usize::from(i)]);
        std::thread::sleep(Duration::from_millis(50));
    }
    let counted = w.wait_for("the 60 forged frames counted", Duration::from_secs(5), &v, |s| {
        s.counters.messages_rejected >= before + 60
    });
    std::thread::sleep(Duration::from_secs(3));
    let after = w.since(forged_at);
    let rejected = w.latest().expect("telemetry").counters.messages_rejected - before;
    let worst = after
        .iter()
        .map(|(_, s)| (s.control.force_n - s.control.f_d_n).abs())
        .fold(0.0_f64, f64::max);
    eprintln!(
        "forged: 60 frames to the agent, 60 to the flight controller over 1 s; the agent counted {rejected} \
         ({:.0} ms after the first); {} telemetry messages since, all in track: {}; largest measured |f − f_d| {worst:.2} N",
        (counted - forged_at) * 1e3,
        after.len(),
        after.iter().all(|(_, s)| s.control.mode == Mode::Track),
    );
    assert_eq!(rejected, 60, "exactly the forged frames are refused");
    assert!(
        after.iter().all(|(_, s)| s.control.mode == Mode::Track),
        "the track ended:\n{}",
        v.logs()
    );
    assert!(after.len() > 100, "telemetry stalled: {}", after.len());
    let (agent_log, sim_log) = (v.onboard.log(), v.sim.log());
    assert!(agent_log.contains("dropped: unsigned"), "{agent_log}");
    assert!(agent_log.contains("dropped: forged or replayed"), "{agent_log}");
    assert!(sim_log.contains("MAVLink frame dropped: unsigned"), "{sim_log}");
    assert!(
        sim_log.contains("MAVLink frame dropped: forged or replayed"),
        "{sim_log}"
    );
    // The simulator's status line (every 2 s) counts them: 20, 20 and 20.
    let counts = "(MAVLink: 20 unsigned, 20 forged, 0 from another address, 20 its own sent back)";
    let start = Instant::now();
    while !v.sim.log().contains(counts) {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "no status line with {counts}:\n{}",
            v.sim.log()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Tried as an outsider would, with a Python eclipse-zenoh client (PyPI; code nobody here
/// wrote), against both routers while the vehicle hovers: without a certificate, with one
/// from another CA, and with plain TCP, no session opens; with the ground's own
/// certificate, a parameter read works but fake telemetry, a fake liveliness token, an
/// impostor parameter service, a wide subscription, simulator faults and fake force
/// readings all go nowhere; the simulator's certificate from off the vehicle injects
/// nothing either. Vehicle state, parameters, mode and the simulator's faults are
/// unchanged, and the ground's certificate still commands the vehicle.
#[test]
fn only_certified_peers_connect_and_each_sends_only_what_its_role_may() {
    let _one = serial();
    let v = Vehicle::start("e2e-acl");
    let w = Watcher::new(&v);
    let mut station = v.ground("station", &[]);
    w.wait_for("the vehicle ready", Duration::from_secs(60), &v, ready);
    // What the ground's clients see through the ground's router.
    let ground_side = LinkConfig {
        role: Role::Client,
        listen: Vec::new(),
        connect: vec![v.ground.clone()],
        lease_ms: 1000,
        security: Security {
            tls: Some(Identity::from_dir(v.key_dir.path(), Principal::Ground).expect("identity")),
            ..Security::default()
        },
    }
    .open()
    .expect("a ground client on the ground's router");
    let via_ground: Arc<Mutex<Vec<StateTelemetry>>> = Arc::new(Mutex::new(Vec::new()));
    let sink = via_ground.clone();
    let _via_ground_sub = ground_side
        .declare_subscriber(v.keys.telemetry_state())
        .callback(move |s| {
            if let (Ok(env), Ok(mut g)) = (decode_sample::<StateTelemetry>(&s), sink.lock()) {
                g.push(env.body);
            }
        })
        .wait()
        .expect("subscribe");
    let query_all = || -> Vec<Option<ParamReply>> {
        let replies = w
            .session
            .get(v.keys.cmd_params())
            .payload(Sender::new("test").encode(&ParamRequest::Get { names: Vec::new() }, unix_now_s()))
            .timeout(Duration::from_secs(3))
            .wait()
            .expect("get");
        // An impostor's reply decodes as nothing (`None`): counted, compared.
        std::iter::from_fn(|| replies.recv().ok())
            .map(|r| {
                r.result()
                    .ok()
                    .and_then(|s| decode_sample::<ParamReply>(s).ok())
                    .map(|e| e.body)
            })
            .collect::<Vec<_>>()
    };
    let params_before = query_all();
    assert_eq!(params_before.len(), 1, "one parameter service: the agent's");
    let before = w.latest().expect("telemetry");
    let start = unix_now_s();

    // The outsider's material: our CA's certificate (public), the ground's and the
    // simulator's identities, and a ground identity from another CA.
    let foreign = TempDir::new("e2e-acl-foreign");
    aerotouch_e2e::zenoh_keys(foreign.path(), "e2e-acl");
    // Another vehicle of the same CA (`keys add`, as a user adds one).
    let added = run_with_deadline(
        Command::new(binary("aerotouch-ground"))
            .args(["keys", "add"])
            .arg(v.key_dir.path())
            .args(["--vehicle", "e2e-other"]),
        Duration::from_secs(30),
    );
    assert!(added.status.success(), "{}", String::from_utf8_lossy(&added.stderr));
    let kd = |dir: &TempDir, name: &str| -> [String; 2] {
        ["pem", "key"].map(|ext| dir.path().join(format!("{name}.{ext}")).display().to_string())
    };
    let hex = |bytes: Vec<u8>| bytes.iter().map(|b| format!("{b:02x}")).collect::<String>();
    let mut outsider = Sender::new("outsider");
    let payloads = serde_json::json!({
        "get": hex(outsider.encode(&ParamRequest::Get { names: Vec::new() }, unix_now_s())),
        "set_limit": hex(outsider.encode(&ParamRequest::Set {
            values: BTreeMap::from([("controller.modes.force_limit_n".to_string(), 30.0)]),
        }, unix_now_s())),
        "align": hex(outsider.encode(&ModeRequest { command: ModeCommand::Align }, unix_now_s())),
        "force_cmd": hex(outsider.encode(&aerotouch_proto::message::ForceCommand::Sample {
            jet: [7.5, 0.0, 0.0, 0.0, 0.0],
            hold_s: 0.25,
        }, unix_now_s())),
        "camera_off": hex(outsider.encode(&SimFault { fc_silent: None, camera_off: Some(true) }, unix_now_s())),
        "sim_force": hex(outsider.encode(&aerotouch_proto::message::ForceSample { time_s: 0.0, force_n: 42.0 }, unix_now_s())),
    });
    let args = TempDir::new("e2e-acl-args");
    let args_file = args.path().join("args.json");
    std::fs::write(
        &args_file,
        serde_json::json!({
            "routers": { "vehicle": v.onboard_endpoint, "ground": v.ground },
            "ca": v.key_dir.path().join("ca.pem").display().to_string(),
            "ground": kd(&v.key_dir, "ground"),
            "sim": kd(&v.key_dir, "sim-e2e-acl"),
            "foreign": kd(&foreign, "ground"),
            "other_vehicle": kd(&v.key_dir, "vehicle-e2e-other"),
            "vehicle": "e2e-acl",
            "payloads": payloads,
        })
        .to_string(),
    )
    .expect("args");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/py/zenoh_outsider.py");
    let mut attacker = Proc::spawn(
        "outsider",
        std::path::Path::new("python3"),
        &[script.to_string(), args_file.display().to_string()],
    );
    let waited = Instant::now();
    let got: serde_json::Value = loop {
        if let Some(line) = attacker
            .log()
            .lines()
            .find_map(|l| l.strip_prefix("RESULT ").map(str::to_string))
        {
            break serde_json::from_str(&line).expect("the script's JSON");
        }
        assert!(
            attacker.exited().is_none() && waited.elapsed() < Duration::from_secs(150),
            "the outsider's script failed or hung:\n{}\n{}",
            attacker.log(),
            v.logs()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    eprintln!("outsider: {got:#}");
    // Every way it got through, collected (so a run without the access control names them
    // all), then asserted.
    let mut through: Vec<String> = Vec::new();
    for router in ["vehicle", "ground"] {
        for attempt in ["plain-tcp", "no-certificate", "foreign-ca"] {
            let r = got[format!("{router}-{attempt}")].as_str().unwrap_or("");
            if !r.starts_with("refused") {
                through.push(format!("{router}'s router, {attempt}: {r}"));
            }
        }
        assert_eq!(
            got[format!("{router}-ground-get-replies")],
            1,
            "the ground may read parameters: {got}"
        );
        assert_eq!(got[format!("{router}-ground-heard-telemetry")], true, "{got}");
        let wide = &got[format!("{router}-ground-wide-subscription-samples")];
        if wide != 0 {
            through.push(format!(
                "{router}'s router: a subscription to aerotouch/e2e-acl/** got {wide} samples"
            ));
        }
    }
    // Nothing applied: no fake telemetry anywhere, no fault, no fake force, the same mode
    // and parameters, one parameter service and one vehicle alive.
    let rows = w.since(start);
    assert!(rows.len() > 100, "telemetry all along: {}", rows.len());
    let fake = |s: &StateTelemetry| s.control.force_n > 40.0 || s.control.f_d_n > 40.0;
    let n = rows.iter().filter(|(_, s)| fake(s)).count();
    if n > 0 {
        through.push(format!("{n} fake telemetry messages at the vehicle's router"));
    }
    let seen = via_ground.lock().expect("rows").clone();
    assert!(
        seen.len() > 100,
        "telemetry through the ground's router: {}",
        seen.len()
    );
    let n = seen.iter().filter(|s| fake(s)).count();
    if n > 0 {
        through.push(format!("{n} fake telemetry messages at the ground's router"));
    }
    let real: Vec<_> = rows.iter().map(|(_, s)| s).filter(|s| !fake(s)).collect();
    if let Some(s) = real.iter().find(|s| !s.control.features_fresh) {
        through.push(format!("the camera went off: {:?}", s.link));
    }
    if let Some(s) = real
        .iter()
        .find(|s| s.control.mode != before.control.mode || s.safing.is_some())
    {
        through.push(format!("the mode changed: {:?} {:?}", s.control.mode, s.safing));
    }
    if let Some(s) = real.iter().find(|s| s.control.force_n.abs() > 5.0) {
        through.push(format!("a fake force reading: {} N", s.control.force_n));
    }
    let params_after = query_all();
    if params_after != params_before {
        through.push(format!("the parameter service changed: {} replies", params_after.len()));
    }
    let alive = {
        let replies = w
            .session
            .liveliness()
            .get(v.keys.alive_onboard())
            .timeout(Duration::from_secs(2))
            .wait()
            .expect("liveliness get");
        std::iter::from_fn(|| replies.recv().ok()).count()
    };
    if alive != 1 {
        through.push(format!("{alive} onboard liveliness tokens"));
    }
    if v.sim.log().contains("fault injected") {
        through.push("the simulator took a fault".into());
    }
    let after = w.latest().expect("telemetry");
    if after.counters.messages_rejected != before.counters.messages_rejected {
        through.push(format!(
            "{} messages reached the agent (and were rejected there)",
            after.counters.messages_rejected - before.counters.messages_rejected
        ));
    }
    // The script's sessions (the fake token, the impostor service) are still open here.
    assert!(
        attacker.exited().is_none(),
        "the outsider left early:\n{}",
        attacker.log()
    );
    attacker.stop();
    assert!(through.is_empty(), "got through:\n{}\n{}", through.join("\n"), v.logs());
    // The ground's certificate still commands the vehicle through both routers.
    station.send_line("align");
    w.wait_for("align from the station", Duration::from_secs(10), &v, |s| {
        s.control.mode == Mode::Align
    });
    station.send_line("quit");
    station.wait(Duration::from_secs(10));
}
