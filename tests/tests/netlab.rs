//! Hosts on one machine (`aerotouch-netlab`): each host's link delays, drops and cuts as
//! told, nothing is left behind (also after the lab's owner is killed outright), and the
//! system flies across it: the ground on one host, the vehicle (agent and simulator) on
//! another, over QUIC with certificates that name the hosts' addresses, Zenoh's shared
//! memory off so that every payload crosses the emulated link.
//!
//! Network namespaces need root; CI runs as root. Elsewhere these tests say they were
//! skipped (and fail under CI=true rather than skip).

use aerotouch_e2e::{binary, run_with_deadline, serial, Proc, TempDir};
use aerotouch_netlab::{namespaces, HostSpec, Lab};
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

impl VehicleHost {
    fn start(lab: &Lab, host: &str) -> VehicleHost {
        let ground_ip = lab.host("ground").expect("ground").address;
        let vehicle_ip = lab.host(host).expect("host").address;
        let dir = TempDir::new(&format!("netlab-{host}"));
        let keys = dir.path().join("keys").to_str().expect("utf-8 path").to_string();
        let made = run_with_deadline(
            Command::new(binary("aerotouch-ground"))
                .args(["keys", "init", &keys, "--vehicle", host, "--host"])
                .arg(ground_ip.to_string())
                .arg("--host")
                .arg(vehicle_ip.to_string()),
            Duration::from_secs(30),
        );
        assert!(made.status.success(), "{made:?}");
        let fc_key = format!("{keys}/fc.key");
        let made = run_with_deadline(
            Command::new(binary("aerotouch-onboard")).args(["mavlink-key", &fc_key]),
            Duration::from_secs(30),
        );
        assert!(made.status.success(), "{made:?}");
        // Fixed ports: each is on an address of this lab's own namespaces, which nothing
        // else uses, and the tests take turns.
        let ground_endpoint = format!("quic/{ground_ip}:7447");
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

    /// `aerotouch-ground fly` on the ground host: the sine for `duration_s`, the report
    /// to `json`.
    fn fly(&self, lab: &Lab, vehicle: &str, duration_s: u32, json: &std::path::Path) -> Proc {
        spawn_on(
            lab,
            "ground",
            "ground",
            "aerotouch-ground",
            &[
                "fly",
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
                "--profile",
                "sine",
                "--duration",
                &duration_s.to_string(),
                "--json",
                json.to_str().expect("utf-8 path"),
            ],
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
    // 2 % loss, not the 5 % of the fleet's target: at 5 % the link's one reliable stream
    // (the telemetry toward the ground) once stalled past the 1 s lease (README, "Several
    // hosts"); that case is still open.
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
