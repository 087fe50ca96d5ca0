//! Hosts on one machine (`aerotouch-netlab`): each host's link delays, drops and cuts as
//! told, nothing is left behind (also after the lab's owner is killed outright), and the
//! system flies across it: the ground on one host, the vehicle (agent and simulator) on
//! another, over QUIC with certificates that name the hosts' addresses, Zenoh's shared
//! memory off so that every payload crosses the emulated link.
//!
//! Network namespaces need root; CI runs as root. Elsewhere these tests say they were
//! skipped (and fail under CI=true rather than skip).

use aerotouch_e2e::{binary, run_with_deadline, serial, Proc, TempDir};
use aerotouch_netlab::{namespaces, HostSpec, Impairment, Lab};
use std::net::{SocketAddr, UdpSocket};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// This test's turn with the machine (the tests of this binary take turns), or `None`
/// (skipped) where there is no root.
fn turn() -> Option<std::sync::MutexGuard<'static, ()>> {
    let out = Command::new("id").arg("-u").output().expect("id -u");
    if String::from_utf8_lossy(&out.stdout).trim() == "0" {
        return Some(serial());
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "the netlab tests need root, and CI runs them as root"
    );
    eprintln!("skipped: the netlab tests need root (network namespaces)");
    None
}

fn hosts(specs: &[&str]) -> Vec<HostSpec> {
    specs.iter().map(|s| s.parse().expect("host spec")).collect()
}

/// A lab name of this test process's own: parallel test binaries never share one.
fn lab_name(tag: &str) -> String {
    format!("{tag}{}", std::process::id())
}

/// A UDP echo on `host`:9000 (a port of the lab's own namespace) until the returned flag is set.
fn echo(lab: &Lab, host: &str) -> Arc<AtomicBool> {
    let socket = lab
        .in_host(host, || Ok(UdpSocket::bind("0.0.0.0:9000")?))
        .expect("echo socket");
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    std::thread::spawn(move || {
        let mut buf = [0u8; 64];
        while !s.load(Ordering::Relaxed) {
            if let Ok((n, from)) = socket.recv_from(&mut buf) {
                let _ = socket.send_to(&buf[..n], from);
            }
        }
    });
    stop
}

/// Probes from `from` to `to`:9000, `n` of them 5 ms apart: the round trips of those
/// answered within 1 s, sorted, in ms.
fn probe(lab: &Lab, from: &str, to: &str, n: u32) -> Vec<f64> {
    let socket = lab
        .in_host(from, || Ok(UdpSocket::bind("0.0.0.0:0")?))
        .expect("probe socket");
    socket
        .set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let target = SocketAddr::new(lab.host(to).expect("host").address.into(), 9000);
    let sent: Arc<Mutex<Vec<Option<Instant>>>> = Arc::new(Mutex::new(vec![None; n as usize]));
    let receiver = {
        let (socket, sent) = (socket.try_clone().expect("clone"), sent.clone());
        std::thread::spawn(move || {
            let mut rtts = Vec::new();
            let mut buf = [0u8; 64];
            let start = Instant::now();
            while start.elapsed() < Duration::from_millis(5 * n as u64 + 1000) {
                if let Ok((4, _)) = socket.recv_from(&mut buf) {
                    let i = u32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]) as usize;
                    if let Some(Some(t)) = sent.lock().expect("lock").get_mut(i).map(Option::take) {
                        rtts.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                }
            }
            rtts
        })
    };
    for i in 0..n {
        sent.lock().expect("lock")[i as usize] = Some(Instant::now());
        socket.send_to(&i.to_le_bytes(), target).expect("send");
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut rtts = receiver.join().expect("receiver");
    rtts.sort_by(f64::total_cmp);
    rtts
}

fn p50(v: &[f64]) -> f64 {
    v[v.len() / 2]
}

#[test]
fn each_hosts_link_delays_drops_and_cuts_as_told_and_nothing_is_left_behind() {
    let Some(_one) = turn() else { return };
    let name = lab_name("links");
    let lab = Lab::up(&name, &hosts(&["ground:delay=25ms,loss=5%", "v1", "v2"]), 1).expect("lab up");
    let stops = [echo(&lab, "v1"), echo(&lab, "v2")];

    // Across the ground's link and back: 2 × 25 ms, and a 5 % loss each way.
    let far = probe(&lab, "ground", "v1", 400);
    let answered = far.len() as f64 / 400.0;
    eprintln!(
        "ground → v1: {} of 400 answered, rtt min {:.1} p50 {:.1} max {:.1} ms",
        far.len(),
        far[0],
        p50(&far),
        far[far.len() - 1]
    );
    assert!(
        far[0] >= 50.0,
        "a round trip faster than the links' delay: {:.1} ms",
        far[0]
    );
    // The ceilings only tell the delay from a doubled one or from none: a loaded machine
    // adds to a round trip, never takes from it.
    assert!(p50(&far) < 75.0, "p50 {:.1} ms", p50(&far));
    // 0.95² = 0.9025 answered; ± 3σ of 400 probes is ± 0.045.
    assert!((0.855..0.95).contains(&answered), "{answered}");
    let ground = lab.stats("ground").expect("stats");
    assert!(ground.from_host.lost > 0 && ground.to_host.lost > 0, "{ground:?}");

    // Between two clean links: nothing lost, no delay to speak of.
    let near = probe(&lab, "v2", "v1", 400);
    eprintln!("v2 → v1: {} of 400 answered, rtt p50 {:.2} ms", near.len(), p50(&near));
    assert_eq!(near.len(), 400);
    assert!(p50(&near) < 20.0, "p50 {:.2} ms", p50(&near));

    // A cut link carries nothing, both ways; restored, it carries again.
    lab.cut("v1").expect("cut");
    assert!(probe(&lab, "v2", "v1", 100).is_empty(), "a cut link answered");
    lab.restore("v1").expect("restore");
    assert_eq!(probe(&lab, "v2", "v1", 100).len(), 100);

    for s in &stops {
        s.store(true, Ordering::Relaxed);
    }
    assert_eq!(namespaces(&name).expect("list").len(), 4, "three hosts and the switch");
    lab.down().expect("teardown");
    assert_eq!(namespaces(&name).expect("list"), Vec::<String>::new());
    assert!(!std::path::Path::new(&format!("/run/aerotouch-netlab/{name}.pid")).exists());
}

#[test]
fn a_lab_killed_outright_is_removed_by_down_with_what_ran_on_it() {
    let Some(_one) = turn() else { return };
    let name = lab_name("killed");
    let netlab = binary("aerotouch-netlab");
    let mut up = Proc::spawn(
        "netlab",
        &netlab,
        &["up", "--lab", &name, "a", "b:delay=5ms"].map(String::from),
    );
    let start = Instant::now();
    while !up.log().contains("ready:") {
        assert!(up.exited().is_none(), "netlab up ended: {}", up.log());
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "netlab up never got ready: {}",
            up.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(up.log().contains("10.99.0.2"), "{}", up.log());
    // Something running on a host, as a vehicle's processes would be.
    let mut sleeper = Proc::spawn(
        "sleeper",
        &netlab,
        &["exec", "--lab", &name, "b", "--", "sleep", "600"].map(String::from),
    );
    let addr = run_with_deadline(
        Command::new(&netlab).args([
            "exec", "--lab", &name, "a", "--", "ip", "-brief", "addr", "show", "dev", "eth0",
        ]),
        Duration::from_secs(10),
    );
    assert!(
        String::from_utf8_lossy(&addr.stdout).contains("10.99.0.1/24"),
        "{addr:?}"
    );
    assert!(
        sleeper.exited().is_none(),
        "exec did not start its command: {}",
        sleeper.log()
    );
    // While its owner runs, `down` refuses and names it.
    let refused = run_with_deadline(
        Command::new(&netlab).args(["down", "--lab", &name]),
        Duration::from_secs(10),
    );
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("is up (pid"),
        "{refused:?}"
    );

    up.kill();
    assert_eq!(
        namespaces(&name).expect("list").len(),
        3,
        "SIGKILL leaves the namespaces"
    );
    let down = run_with_deadline(
        Command::new(&netlab).args(["down", "--lab", &name]),
        Duration::from_secs(20),
    );
    assert!(down.status.success(), "{down:?}");
    assert_eq!(namespaces(&name).expect("list"), Vec::<String>::new());
    // What ran on the host went with it.
    let start = Instant::now();
    while sleeper.exited().is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "a process on a removed host still runs"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// `program args` on `host`, as a long-running child.
fn spawn_on(lab: &Lab, host: &str, name: &str, program: &str, args: &[&str]) -> Proc {
    let mut all = vec![
        "netns".to_string(),
        "exec".into(),
        lab.host(host).expect("host").netns.clone(),
    ];
    all.push(binary(program).to_str().expect("utf-8 path").to_string());
    all.extend(args.iter().map(|a| a.to_string()));
    Proc::spawn(name, std::path::Path::new("ip"), &all)
}

/// A vehicle (agent and simulator) on `host`, its certificates naming the ground's and
/// its own address, and the endpoint where the ground must listen.
struct VehicleHost {
    dir: TempDir,
    keys: String,
    ground_endpoint: String,
    onboard: Proc,
    sim: Proc,
}

/// One deployment's certificates in `dir`: one CA, the ground's, and each of `vehicles`',
/// naming every host's address.
fn fleet_keys(lab: &Lab, dir: &TempDir, vehicles: &[&str]) -> String {
    let keys = dir.path().join("keys").to_str().expect("utf-8 path").to_string();
    let mut cmd = Command::new(binary("aerotouch-ground"));
    cmd.args(["keys", "init", &keys]);
    for v in vehicles {
        cmd.args(["--vehicle", v]);
    }
    for h in lab.hosts() {
        cmd.arg("--host").arg(h.address.to_string());
    }
    let made = run_with_deadline(&mut cmd, Duration::from_secs(30));
    assert!(made.status.success(), "{made:?}");
    keys
}

impl VehicleHost {
    fn start(lab: &Lab, host: &str) -> VehicleHost {
        let dir = TempDir::new(&format!("netlab-{host}"));
        let keys = fleet_keys(lab, &dir, &[host]);
        VehicleHost::start_with(lab, host, dir, keys)
    }

    /// The vehicle on `host` with the deployment's certificates in `keys`; its own files
    /// (the MAVLink key) in `dir`.
    fn start_with(lab: &Lab, host: &str, dir: TempDir, keys: String) -> VehicleHost {
        VehicleHost::start_budgeted(lab, host, dir, keys, None)
    }

    /// The same, the agent's telemetry on `budget` (`[agent]` keys: docs/fleet.md, "A
    /// long, lossy link") and the simulator's truth at 5 Hz when one is given.
    fn start_budgeted(lab: &Lab, host: &str, dir: TempDir, keys: String, budget: Option<&str>) -> VehicleHost {
        let ground_ip = lab.host("ground").expect("ground").address;
        let fc_key = dir.path().join("fc.key").to_str().expect("utf-8 path").to_string();
        let made = run_with_deadline(
            Command::new(binary("aerotouch-onboard")).args(["mavlink-key", &fc_key]),
            Duration::from_secs(30),
        );
        assert!(made.status.success(), "{made:?}");
        // Fixed ports: each is on an address of this lab's own namespaces, which nothing
        // else uses, and the tests take turns.
        let ground_endpoint = format!("quic/{ground_ip}:7447");
        let config = dir.path().join("agent.toml").to_str().expect("utf-8 path").to_string();
        std::fs::write(&config, budget.unwrap_or("")).expect("agent config");
        let truth_hz = if budget.is_some() { "5" } else { "50" };
        // The agent is the vehicle's router; the simulator reaches it on the vehicle's own
        // loopback (one host: shared memory is theirs to use).
        let onboard = spawn_on(
            lab,
            host,
            "onboard",
            "aerotouch-onboard",
            &[
                "run",
                "--vehicle",
                host,
                "--listen",
                "quic/127.0.0.1:7448",
                "--connect",
                &ground_endpoint,
                "--fc",
                "127.0.0.1:14550",
                "--fc-key",
                &fc_key,
                "--keys",
                &keys,
                "--no-shared-memory",
                "--config",
                &config,
                "--lease-ms",
                if budget.is_some() { "8000" } else { "1000" },
                "--status-every",
                "5",
                "--exit-on-stdin-close",
            ],
        );
        let sim = spawn_on(
            lab,
            host,
            "sim",
            "aerotouch-sim",
            &[
                "serve",
                "--vehicle",
                host,
                "--connect",
                "quic/127.0.0.1:7448",
                "--mavlink",
                "127.0.0.1:14550",
                "--mavlink-key",
                &fc_key,
                "--keys",
                &keys,
                "--truth-hz",
                truth_hz,
                "--status-every",
                "5",
                "--exit-on-stdin-close",
            ],
        );
        VehicleHost {
            dir,
            keys,
            ground_endpoint,
            onboard,
            sim,
        }
    }

    /// `aerotouch-ground COMMAND` for `vehicle` on the ground host, listening where the
    /// agent connects, with no views; then `args`.
    fn ground(&self, lab: &Lab, command: &str, vehicle: &str, args: &[&str]) -> Proc {
        let mut all = vec![
            command,
            "--rerun",
            "off",
            "--panel",
            "off",
            "--vehicle",
            vehicle,
            "--listen",
            &self.ground_endpoint,
            "--keys",
            &self.keys,
            "--no-shared-memory",
        ];
        all.extend_from_slice(args);
        spawn_on(lab, "ground", "ground", "aerotouch-ground", &all)
    }

    /// `aerotouch-ground fly` on the ground host: the sine for `duration_s`, the report
    /// to `json`.
    fn fly(&self, lab: &Lab, vehicle: &str, duration_s: u32, json: &std::path::Path) -> Proc {
        let duration = duration_s.to_string();
        let json = json.to_str().expect("utf-8 path");
        self.ground(
            lab,
            "fly",
            vehicle,
            &["--profile", "sine", "--duration", &duration, "--json", json],
        )
    }

    fn logs(&self) -> String {
        format!(
            "--- onboard ---\n{}\n--- sim ---\n{}",
            self.onboard.log(),
            self.sim.log()
        )
    }
}

impl Drop for VehicleHost {
    fn drop(&mut self) {
        self.sim.stop();
        self.onboard.stop();
    }
}

#[test]
fn a_vehicle_on_its_own_host_tracks_a_sine_over_50_ms_and_2_percent_loss() {
    let Some(_one) = turn() else { return };
    // One vehicle at 2 % loss; the fleet's test below has three at 5 %.
    let lab = Lab::up(&lab_name("fly"), &hosts(&["ground:delay=25ms,loss=2%", "v1"]), 3).expect("lab up");
    let v = VehicleHost::start(&lab, "v1");
    let json = v.dir.path().join("fly.json");
    let mut ground = v.fly(&lab, "v1", 20, &json);
    let status = ground.wait(Duration::from_secs(150));
    let logs = format!("{}\n{}", ground.log(), v.logs());
    assert!(status.success(), "ground failed: {status}\n{logs}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parses");
    let run = &report["runs"][0];
    let link = lab.stats("ground").expect("stats");
    eprintln!(
        "outcome {}\nmeasured {}\ntrue {}\nlatency {}\nground's link: {link:?}",
        run["outcome"], run["metrics"], run["metrics_true"], run["latency"]
    );
    assert_eq!(run["outcome"], "ok", "{run}\n{logs}");
    // The same class as on loopback (distributed.rs: the lockstep runner's μ ≈ 0.24 N
    // for this world, and a real-time run over sockets must stay in it).
    let t = &run["metrics_true"];
    assert!(t["mean_abs_error_n"].as_f64().expect("true μ") < 0.45, "{t}");
    assert_eq!(t["contact_lost_s"].as_f64(), Some(0.0), "{t}");
    // The stream really crossed the emulated link: its 25 ms is the least it took, and
    // the link dropped some of it.
    let p50_ms = run["latency"]["f_d_ms"][0].as_f64().expect("f_d latency p50");
    assert!(p50_ms >= 25.0, "f_d latency p50 {p50_ms} ms: around the link?");
    assert!(link.from_host.lost > 0 && link.to_host.lost > 0, "{link:?}");
}

/// A haptic device drives a vehicle on its own host (`aerotouch-ground haptic --device
/// sim`, the simulated operator meaning the sine from the touch-down they see) over the
/// ground's link at 100 and 300 ms round trip: each task flown to its end, the intent
/// tracked, the reflected force following the contact force, the passivity observer never
/// below its bound and the handle calm (no sustained oscillation). Not with 10 % loss at
/// 300 ms: such a link carries about 15 kB/s reliably, a fifth of the telemetry
/// (docs/haptics.md), and the session drops.
#[test]
fn a_haptic_device_drives_a_vehicle_over_100_and_300_ms_round_trip() {
    let Some(_one) = turn() else { return };
    let lab = Lab::up(&lab_name("haptic"), &hosts(&["ground", "v1"]), 7).expect("lab up");
    let v = VehicleHost::start(&lab, "v1");
    for (delay_ms, loss) in [(50u64, 0.0), (150, 0.0)] {
        haptic_case(&lab, &v, delay_ms, loss, &[]);
    }
    eprintln!("ground's link: {:?}", lab.stats("ground").expect("stats"));
}

/// The same loop over a long, lossy link (300 ms round trip, 10 % of the frames dropped
/// each way) on the telemetry budget for such a link (docs/fleet.md, "A long, lossy
/// link"): the state at 2 Hz, the contact reports at 25 Hz, the simulator's truth at 5 Hz,
/// the f_d stream at 20 Hz, an 8 s lease. The session holds through the task and, however
/// it ends, the vehicle leaves the surface and hovers. It does not yet end well: QUIC's
/// congestion control holds the stream's datagrams back (p99 0.43–0.66 s), past the
/// samples' 0.25 s hold, and the agent trips on the lost stream 2–5 s into contact
/// (docs/haptics.md); the figures are printed.
#[test]
fn over_a_long_lossy_link_on_its_budget_the_session_holds_and_the_task_ends_safely() {
    let Some(_one) = turn() else { return };
    let lab = Lab::up(&lab_name("hlossy"), &hosts(&["ground", "v1"]), 7).expect("lab up");
    let dir = TempDir::new("netlab-v1");
    let keys = fleet_keys(&lab, &dir, &["v1"]);
    let v = VehicleHost::start_budgeted(&lab, "v1", dir, keys, Some(LONG_LINK_BUDGET));
    lab.impair(
        "ground",
        Impairment {
            delay: Duration::from_millis(150),
            loss: 0.10,
            ..Impairment::default()
        },
    )
    .expect("impair");
    let json = v.dir.path().join("haptic-lossy.json");
    let json_s = json.to_str().expect("utf-8 path");
    let hovers = count(&v.onboard.log(), "→ hover");
    let mut args = SIM_SINE_20.to_vec();
    args.extend_from_slice(&["--json", json_s, "--stream-hz", "20", "--lease-ms", "8000"]);
    let mut ground = v.ground(&lab, "haptic", "v1", &args);
    let status = ground.wait(Duration::from_secs(180));
    let logs = format!("{}\n{}", ground.log(), v.logs());
    // The task ran (0: to its end; 1: the agent or the device ended it), the link never
    // went: neither side lost the other.
    assert!(matches!(status.code(), Some(0 | 1)), "ground failed: {status}\n{logs}");
    assert!(!ground.log().contains("is gone"), "the session dropped\n{logs}");
    assert_eq!(count(&v.onboard.log(), "ground gone"), 0, "the session dropped\n{logs}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parses");
    let run = &report["runs"][0];
    assert!(
        run["t0_s"].as_f64().is_some(),
        "the vehicle never touched down: {run}\n{logs}"
    );
    // However it ended, off the surface and hovering, flyable.
    wait_log(&v, "→ hover", hovers, Duration::from_secs(60));
    assert_eq!(count(&v.sim.log(), "crashed"), 0, "{logs}");
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let over = f(&run["received_over_s"]);
    let kbps = |k: &str| f(&run["received"][k]["bytes"]) / 1e3 / over;
    eprintln!(
        "300 ms round trip, 10 % loss, on the budget: {} (ended by {}), contact lost {:.2} s; f_d latency p50 {:.0} p99 {:.0} ms; from the vehicle over {over:.0} s: state {:.1}, truth {:.1}, features {:.1}, contact {:.1} kB/s",
        run["outcome"],
        run["ended_by"],
        f(&run["metrics_true"]["contact_lost_s"]),
        f(&run["latency"]["f_d_ms"][0]),
        f(&run["latency"]["f_d_ms"][1]),
        kbps("state"),
        kbps("truth"),
        kbps("features"),
        kbps("contact"),
    );
    if let Some(trip) = v.onboard.log().lines().rfind(|l| l.contains("supervisor took over")) {
        eprintln!("the agent: {trip}");
    }
    eprintln!("ground's link: {:?}", lab.stats("ground").expect("stats"));
}

/// A haptic task from the simulated operator: 20 s of the paper's sine.
const SIM_SINE_20: [&str; 6] = ["--device", "sim", "--profile", "sine", "--duration", "20"];

/// The agent's telemetry for a long, lossy link (docs/fleet.md).
const LONG_LINK_BUDGET: &str = "[agent]\ntelemetry_hz = 2.0\ncontact_hz = 25.0\n";

/// One haptic task over `lab`'s ground link delayed `delay_ms` each way and dropping `loss`
/// of its frames, the ground given `args` too; checked, and the run returned.
fn haptic_case(lab: &Lab, v: &VehicleHost, delay_ms: u64, loss: f64, args: &[&str]) -> serde_json::Value {
    lab.impair(
        "ground",
        Impairment {
            delay: Duration::from_millis(delay_ms),
            loss,
            ..Impairment::default()
        },
    )
    .expect("impair");
    let case = format!("{} ms round trip, {:.0} % loss", 2 * delay_ms, loss * 100.0);
    let json = v
        .dir
        .path()
        .join(format!("haptic-{delay_ms}-{}.json", (loss * 100.0) as u32));
    let json_s = json.to_str().expect("utf-8 path");
    let mut all = SIM_SINE_20.to_vec();
    all.extend_from_slice(&["--json", json_s]);
    all.extend_from_slice(args);
    let mut ground = v.ground(lab, "haptic", "v1", &all);
    let status = ground.wait(Duration::from_secs(180));
    let logs = format!("{}\n{}", ground.log(), v.logs());
    assert!(status.success(), "{case}: ground failed: {status}\n{logs}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parses");
    let run = &report["runs"][0];
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let intent = &run["intent_metrics_true"];
    let st = &run["status"];
    eprintln!(
        "{case}: intent − true μ {:.3} N (contact lost {:.2} s), f_d − true μ {:.3} N, reflected − true rms {:.3} N, handle speed rms {:.1} max {:.1} mm/s, min W {:.1} mJ, dissipated {:.1} mJ, f_d latency p50 {:.1} ms",
        f(&intent["mean_abs_error_n"]),
        f(&intent["contact_lost_s"]),
        f(&run["metrics_true"]["mean_abs_error_n"]),
        f(&run["reflected_error_rms_n"]),
        f(&run["speed_rms_mps"]) * 1e3,
        f(&run["speed_max_mps"]) * 1e3,
        f(&st["min_observed_j"]) * 1e3,
        f(&st["dissipated_j"]) * 1e3,
        f(&run["latency"]["f_d_ms"][0]),
    );
    // What the vehicle's side sent the ground, by key (kB/s over the task).
    let over = f(&run["received_over_s"]);
    let kbps = |k: &str| f(&run["received"][k]["bytes"]) / 1e3 / over;
    eprintln!(
        "{case}: from the vehicle over {over:.0} s: state {:.1}, truth {:.1}, features {:.1}, contact {:.1}, image {:.1} kB/s",
        kbps("state"),
        kbps("truth"),
        kbps("features"),
        kbps("contact"),
        kbps("image"),
    );
    assert_eq!(run["outcome"], "ok", "{case}: {run}\n{logs}");
    // The lockstep runner measures 0.53–0.58 N at these delays with the controller
    // (docs/haptics.md), loopback 0.60–0.74 N.
    assert!(f(&intent["mean_abs_error_n"]) < 1.0, "{case}: {intent}");
    assert!(f(&intent["contact_lost_s"]) < 1.0, "{case}: {intent}");
    // The link's delay is in the reflected force (lockstep: 0.13 N at 100 ms, 0.33 N at
    // 300 ms with 10 % loss).
    assert!(f(&run["reflected_error_rms_n"]) < 0.6, "{case}: {run}");
    assert!(f(&st["min_observed_j"]) >= -0.0201, "{case}: {st}");
    // Calm: the loop without the controller moves the handle at 13–21 mm/s rms.
    assert!(f(&run["speed_rms_mps"]) < 0.015, "{case}: {run}");
    // The stream really crossed the emulated link.
    assert!(
        f(&run["latency"]["f_d_ms"][0]) >= delay_ms as f64,
        "{case}: f_d latency {}",
        run["latency"]
    );
    run.clone()
}

/// How many of `log`'s lines contain `what`.
fn count(log: &str, what: &str) -> usize {
    log.lines().filter(|l| l.contains(what)).count()
}

/// Waits up to `timeout` for `what` to appear in `proc`'s output more than `before` times.
fn wait_log(v: &VehicleHost, what: &str, before: usize, timeout: Duration) {
    let start = Instant::now();
    while count(&v.onboard.log(), what) <= before {
        assert!(
            start.elapsed() < timeout,
            "no `{what}` within {timeout:?}\n{}",
            v.logs()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn cutting_the_vehicles_link_in_contact_ramps_down_retreats_and_it_waits_when_the_link_returns() {
    let Some(_one) = turn() else { return };
    let lab = Lab::up(&lab_name("cut"), &hosts(&["ground:delay=25ms", "v1"]), 5).expect("lab up");
    let v = VehicleHost::start(&lab, "v1");
    let json = v.dir.path().join("fly.json");
    let mut ground = v.fly(&lab, "v1", 60, &json);
    wait_log(&v, "→ track (contact)", 0, Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(4));

    // The vehicle's link cut in contact: the agent's supervisor takes over (the stream
    // silent past its hold, or the ground's liveliness gone), ramps f_d down, retreats and
    // hovers, on its own host, without the ground.
    let connected = count(&v.onboard.log(), "ground connected");
    lab.cut("v1").expect("cut");
    let cut_at = Instant::now();
    wait_log(&v, "supervisor took over", 0, Duration::from_secs(5));
    let took_over_s = cut_at.elapsed().as_secs_f64();
    wait_log(&v, "retreat → hover", 0, Duration::from_secs(30));
    let hover_s = cut_at.elapsed().as_secs_f64();
    let log = v.onboard.log();
    assert!(log.contains("stream_lost") || log.contains("ground_lost"), "{log}");
    assert_eq!(
        count(&log, "ground connected"),
        connected,
        "a cut link connected: {log}"
    );

    // Restored: the link comes back, and the agent waits for the operator: no new task.
    lab.restore("v1").expect("restore");
    let restored_at = Instant::now();
    wait_log(&v, "ground connected", connected, Duration::from_secs(10));
    let back_s = restored_at.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_secs(3));
    let after = v.onboard.log();
    let after = &after[after.rfind("retreat → hover").expect("hover")..];
    for task in ["→ align", "→ approach", "→ track"] {
        assert!(!after.contains(task), "`{task}` after the link came back:\n{after}");
    }
    eprintln!(
        "supervisor took over {took_over_s:.2} s after the cut, hover after {hover_s:.2} s; ground back {back_s:.2} s after the restore"
    );
    // The ground's flight ended without its window: aborted (exit code 1), not an error.
    let status = ground.wait(Duration::from_secs(60));
    assert_eq!(status.code(), Some(1), "{}\n{}", ground.log(), v.logs());
}

/// `aerotouch-ground fly` on the ground host for every vehicle of `keys`, at once: the sine
/// for `duration_s`, the report to `json`.
fn fly_fleet(
    lab: &Lab,
    endpoint: &str,
    keys: &str,
    vehicles: &[&str],
    duration_s: u32,
    json: &std::path::Path,
) -> Proc {
    let duration = duration_s.to_string();
    let mut args = vec![
        "fly",
        "--rerun",
        "off",
        "--panel",
        "off",
        "--listen",
        endpoint,
        "--keys",
        keys,
        "--no-shared-memory",
        "--profile",
        "sine",
        "--duration",
        &duration,
        "--json",
        json.to_str().expect("utf-8 path"),
    ];
    for v in vehicles {
        args.extend(["--vehicle", v]);
    }
    spawn_on(lab, "ground", "ground", "aerotouch-ground", &args)
}

/// A run's true μ, N.
fn true_mu(run: &serde_json::Value) -> f64 {
    run["metrics_true"]["mean_abs_error_n"]
        .as_f64()
        .unwrap_or_else(|| panic!("no true μ: {run}"))
}

/// The done-when of a fleet on a bad link: the ground on a host whose link has 50 ms of
/// round trip and 5 % loss each way, three vehicle hosts, a second operator's host.
/// All three track a sine at once; one vehicle's link cut in contact: only it ramps down
/// and retreats, the others track on (their true μ no worse than 120 % of the three's
/// before), and restored, it reconnects and waits; a second ground's command to a leased
/// vehicle is refused and counted, and its takeover works and is seen by the holder; the
/// namespaces are gone after.
#[test]
fn three_vehicles_over_a_lossy_ground_link_track_at_once_and_a_cut_one_alone_retreats() {
    let Some(_one) = turn() else { return };
    let name = lab_name("fleet");
    let lab = Lab::up(
        &name,
        &hosts(&["ground:delay=25ms,loss=5%", "v1", "v2", "v3", "ops2"]),
        11,
    )
    .expect("lab up");
    let names = ["v1", "v2", "v3"];
    let key_dir = TempDir::new("netlab-fleet");
    let keys = fleet_keys(&lab, &key_dir, &names);
    let vs: Vec<VehicleHost> = names
        .iter()
        .map(|n| VehicleHost::start_with(&lab, n, TempDir::new(&format!("netlab-fleet-{n}")), keys.clone()))
        .collect();
    let endpoint = vs[0].ground_endpoint.clone();
    let logs = |vs: &[VehicleHost]| -> String {
        vs.iter()
            .zip(names)
            .map(|(v, n)| format!("===== {n}\n{}", v.logs()))
            .collect::<Vec<_>>()
            .join("\n")
    };

    // All three at once.
    let json = key_dir.path().join("fleet.json");
    let before: Vec<_> = names.iter().map(|n| lab.stats(n).expect("stats")).collect();
    let started = Instant::now();
    let mut ground = fly_fleet(&lab, &endpoint, &keys, &names, 20, &json);
    let status = ground.wait(Duration::from_secs(240));
    let elapsed_s = started.elapsed().as_secs_f64();
    assert!(
        status.success(),
        "ground failed: {status}\n{}\n{}",
        ground.log(),
        logs(&vs)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parses");
    let mut baseline = Vec::new();
    for (i, run) in report["runs"].as_array().expect("runs").iter().enumerate() {
        let after = lab.stats(names[i]).expect("stats");
        let up = (after.from_host.bytes - before[i].from_host.bytes) as f64 / elapsed_s;
        let down = (after.to_host.bytes - before[i].to_host.bytes) as f64 / elapsed_s;
        eprintln!(
            "{}: {} true {} f_d latency p50/p99 {} ms; link {:.0} kB/s from the vehicle, {:.0} kB/s to it",
            run["label"],
            run["outcome"],
            run["metrics_true"],
            run["latency"]["f_d_ms"],
            up / 1e3,
            down / 1e3
        );
        assert_eq!(run["label"], names[i]);
        assert_eq!(run["outcome"], "ok", "{run}\n{}", ground.log());
        assert!(true_mu(run) < 0.45, "{run}");
        assert_eq!(run["metrics_true"]["contact_lost_s"].as_f64(), Some(0.0), "{run}");
        let p50_ms = run["latency"]["f_d_ms"][0].as_f64().expect("f_d latency p50");
        assert!(p50_ms >= 25.0, "f_d latency p50 {p50_ms} ms: around the link?");
        baseline.push(true_mu(run));
    }
    eprintln!(
        "ground CPU {} % of one core for the three; ground link {:?}",
        report["cpu_percent"]["ground"],
        lab.stats("ground").expect("stats")
    );

    // Again, and v3's link cut in contact.
    let count_in = |v: &VehicleHost, what: &str| count(&v.onboard.log(), what);
    let tracks: Vec<usize> = vs.iter().map(|v| count_in(v, "→ track (contact)")).collect();
    let json = key_dir.path().join("fleet-cut.json");
    let mut ground = fly_fleet(&lab, &endpoint, &keys, &names, 30, &json);
    for (v, n) in vs.iter().zip(&tracks) {
        wait_log(v, "→ track (contact)", *n, Duration::from_secs(120));
    }
    // Into the profile (it starts once all three are in contact).
    std::thread::sleep(Duration::from_secs(6));
    let v3 = &vs[2];
    let (took, hovered, connected) = (
        count_in(v3, "supervisor took over"),
        count_in(v3, "retreat → hover"),
        count_in(v3, "ground connected"),
    );
    let others_took: Vec<usize> = vs[..2].iter().map(|v| count_in(v, "supervisor took over")).collect();
    lab.cut("v3").expect("cut");
    let cut_at = Instant::now();
    wait_log(v3, "supervisor took over", took, Duration::from_secs(5));
    let took_over_s = cut_at.elapsed().as_secs_f64();
    wait_log(v3, "retreat → hover", hovered, Duration::from_secs(30));
    let hover_s = cut_at.elapsed().as_secs_f64();
    lab.restore("v3").expect("restore");
    let restored_at = Instant::now();
    wait_log(v3, "ground connected", connected, Duration::from_secs(15));
    let back_s = restored_at.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_secs(3));
    let after = v3.onboard.log();
    let after = &after[after.rfind("retreat → hover").expect("hover")..];
    for task in ["→ align", "→ approach", "→ track"] {
        assert!(!after.contains(task), "v3: `{task}` after the link came back:\n{after}");
    }
    eprintln!(
        "v3 cut in contact: supervisor took over after {took_over_s:.2} s, hover after {hover_s:.2} s; back {back_s:.2} s after the restore, no new task"
    );
    // The fleet's flight: v1 and v2 tracked through it, v3 aborted (exit code 1).
    let status = ground.wait(Duration::from_secs(120));
    assert_eq!(status.code(), Some(1), "{}\n{}", ground.log(), logs(&vs));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("parses");
    let runs = report["runs"].as_array().expect("runs");
    assert!(
        runs[2]["outcome"].as_str().is_some_and(|o| o.starts_with("aborted")),
        "{}",
        runs[2]
    );
    for (v, n) in vs[..2].iter().zip(&others_took) {
        assert_eq!(count_in(v, "supervisor took over"), *n, "{}", v.logs());
    }
    let others: Vec<f64> = runs[..2]
        .iter()
        .map(|run| {
            assert_eq!(run["outcome"], "ok", "{run}\n{}", ground.log());
            true_mu(run)
        })
        .collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let ratio = mean(&others) / mean(&baseline);
    eprintln!(
        "true μ: the three before {baseline:.3?} N, v1 and v2 with v3 cut {others:.3?} N: {:.0} % of before",
        ratio * 100.0
    );
    assert!(ratio <= 1.2, "the others tracked worse with v3 cut: {ratio:.2}");

    // Two operators: a station on the ground host commands v1; one on ops2 is refused by
    // the agent, counted, until it takes over; the first sees it.
    let station = |host: &str, connect: &[&str]| {
        let mut args = vec![
            "station",
            "--rerun",
            "off",
            "--panel",
            "off",
            "--vehicle",
            "v1",
            "--keys",
            &keys,
            "--no-shared-memory",
        ];
        args.extend_from_slice(connect);
        spawn_on(&lab, host, host, "aerotouch-ground", &args)
    };
    let ground_client = format!("quic/{}:7447", lab.host("ground").expect("ground").address);
    let v1 = &vs[0];
    let connected = count_in(v1, "ground connected");
    let mut first = station("ground", &["--listen", &endpoint]);
    wait_log(v1, "ground connected", connected, Duration::from_secs(20));
    let wait_for = |p: &Proc, what: &str| {
        let start = Instant::now();
        while !p.log().contains(what) {
            assert!(start.elapsed() < Duration::from_secs(20), "no `{what}`:\n{}", p.log());
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    // `hold` in hover moves nothing, and takes the free lease.
    wait_for(&first, "command free");
    first.send_line("hold");
    wait_for(&first, "command this station");
    let mut second = station("ops2", &["--role", "client", "--connect", &ground_client]);
    // It has v1's telemetry when its status line names who commands.
    wait_for(&second, "command ground-");
    let (refused, aligns) = (count_in(v1, "refused cmd/mode"), count_in(v1, "hover → align"));
    second.send_line("align");
    wait_log(v1, "refused cmd/mode", refused, Duration::from_secs(5));
    assert!(
        v1.onboard.log().contains("vehicle commanded by ground-"),
        "{}",
        v1.logs()
    );
    wait_for(&second, "the agent will refuse this");
    // A stop is taken from any operator, holder or not (in hover `hold` moves nothing).
    second.send_line("hold");
    wait_log(v1, "a command that ends the task from", 0, Duration::from_secs(5));
    wait_for(&second, "sent as a stop");
    second.send_line("take-over");
    wait_log(v1, "took command over from", 0, Duration::from_secs(5));
    wait_for(&first, "took command of vehicle v1 over");
    assert_eq!(count_in(v1, "hover → align"), aligns, "the refused align was applied");
    // The new commander is obeyed.
    second.send_line("align");
    wait_log(v1, "hover → align", aligns, Duration::from_secs(10));
    second.send_line("hold");
    second.send_line("quit");
    first.send_line("quit");
    second.wait(Duration::from_secs(10));
    first.wait(Duration::from_secs(10));
    drop(vs);
    drop(lab);
    assert_eq!(
        namespaces(&name).expect("list"),
        Vec::<String>::new(),
        "the lab is gone"
    );
}
