//! Helpers for the end-to-end tests: find the workspace's binaries and run them as
//! separate processes with a deadline.
//!
//! The binaries come from the same build as the tests (`cargo build --workspace --bins`
//! before `cargo test`; the test script does both with one profile).

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Held for the length of a test that flies in real time (or fills the cores), so the
/// tests of one test binary take turns: on a 2-core machine a simulator that shares its
/// cores with another flight, or with a lockstep run, falls behind the wall clock, and the
/// agent rightly treats the stale frames and readings as faults.
pub fn serial() -> MutexGuard<'static, ()> {
    static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// The path of a workspace binary built with the same profile as this test.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe.parent().and_then(Path::parent).expect("target directory");
    let path = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        path.exists(),
        "{} is missing: build the binaries first (`cargo build --workspace --bins`, or run scripts/test)",
        path.display()
    );
    path
}

/// Runs `cmd` to completion, failing the test if it takes longer than `deadline`.
pub fn run_with_deadline(cmd: &mut Command, deadline: Duration) -> Output {
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let started = Instant::now();
    // Drain the pipes on threads so a chatty child cannot block on a full pipe.
    let mut stdout = child.stdout.take().expect("stdout");
    let mut stderr = child.stderr.take().expect("stderr");
    let out = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = std::io::Read::read_to_end(&mut stdout, &mut v);
        v
    });
    let err = std::thread::spawn(move || {
        let mut v = Vec::new();
        let _ = std::io::Read::read_to_end(&mut stderr, &mut v);
        v
    });
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        if started.elapsed() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            let said = err.join().unwrap_or_default();
            panic!(
                "{cmd:?} did not finish within {deadline:?}; its stderr:\n{}",
                String::from_utf8_lossy(&said)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Output {
        status,
        stdout: out.join().expect("stdout thread"),
        stderr: err.join().expect("stderr thread"),
    }
}

/// A fresh directory under the system temp dir, removed on drop.
#[derive(Debug)]
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let dir = std::env::temp_dir().join(format!("aerotouch-{tag}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        TempDir(dir)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Reads a Rerun recording back with `tests/python/check_rrd.py` (PyPI's rerun-sdk) and
/// `args`; fails the test if a check failed. Its JSON report.
pub fn check_rrd(path: &Path, args: &[&str]) -> String {
    let mut cmd = Command::new("python3");
    cmd.arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/check_rrd.py"))
        .arg(path)
        .args(args);
    let out = run_with_deadline(&mut cmd, Duration::from_secs(120));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "check_rrd.py {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The last `lines` lines of every `*.log` in `dir`, each under its file name: what a
/// failing test prints so the processes' own account of the failure reaches the CI log.
pub fn log_tails(dir: &Path, lines: usize) -> String {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return format!("(no logs in {})", dir.display());
    };
    // A fleet's logs are a directory per vehicle.
    let mut paths: Vec<PathBuf> = Vec::new();
    for path in entries.filter_map(|e| e.ok().map(|e| e.path())) {
        if path.is_dir() {
            if let Ok(sub) = std::fs::read_dir(&path) {
                paths.extend(sub.filter_map(|e| e.ok().map(|e| e.path())));
            }
        } else {
            paths.push(path);
        }
    }
    paths.retain(|p| p.extension().is_some_and(|x| x == "log"));
    paths.sort();
    let mut out = String::new();
    for path in paths {
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        let all: Vec<&str> = text.lines().collect();
        let from = all.len().saturating_sub(lines);
        let name = path
            .strip_prefix(dir)
            .map_or_else(|_| path.display().to_string(), |p| p.display().to_string());
        out.push_str(&format!(
            "--- {name} (last {} of {} lines) ---\n",
            all.len() - from,
            all.len()
        ));
        for line in &all[from..] {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// A free port on 127.0.0.1 (the OS picks it; it is free when this returns).
pub fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free TCP port")
        .port()
}

pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .expect("a free UDP port")
        .port()
}

/// A long-running child process: stdin held open (closing it stops our binaries that
/// take `--exit-on-stdin-close`), stderr collected for the test's messages. Killed on drop.
#[derive(Debug)]
pub struct Proc {
    pub name: String,
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
    log: std::sync::Arc<std::sync::Mutex<String>>,
}

impl Proc {
    pub fn spawn(name: &str, exe: &Path, args: &[String]) -> Self {
        let mut child = Command::new(exe)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {}: {e}", exe.display()));
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        for pipe in [
            child
                .stderr
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
            child
                .stdout
                .take()
                .map(|p| Box::new(p) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let log = log.clone();
            std::thread::spawn(move || {
                use std::io::BufRead;
                for line in std::io::BufReader::new(pipe).lines() {
                    let Ok(line) = line else { break };
                    if let Ok(mut l) = log.lock() {
                        l.push_str(&line);
                        l.push('\n');
                    }
                }
            });
        }
        Proc {
            name: name.to_string(),
            stdin: child.stdin.take(),
            child,
            log,
        }
    }

    /// What it has printed so far (stderr and stdout, interleaved by line).
    pub fn log(&self) -> String {
        self.log.lock().map(|l| l.clone()).unwrap_or_default()
    }

    /// Writes a line to its stdin.
    pub fn send_line(&mut self, line: &str) {
        use std::io::Write;
        let stdin = self.stdin.as_mut().expect("stdin open");
        writeln!(stdin, "{line}").expect("write to stdin");
        stdin.flush().expect("flush");
    }

    pub fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().expect("wait")
    }

    /// SIGKILL: a crash, no goodbye.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits for it to exit by itself, up to `deadline`.
    pub fn wait(&mut self, deadline: Duration) -> std::process::ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(s) = self.exited() {
                return s;
            }
            if start.elapsed() > deadline {
                let log = self.log();
                self.kill();
                panic!("{} did not finish within {deadline:?}; its output:\n{log}", self.name);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Closes stdin and waits up to 5 s, then kills.
    pub fn stop(&mut self) {
        self.stdin.take();
        let start = Instant::now();
        while self.exited().is_none() {
            if start.elapsed() > Duration::from_secs(5) {
                self.kill();
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.exited().is_none() {
            self.kill();
        }
    }
}

/// Makes a deployment's certificates in `dir` with `aerotouch-ground keys init DIR
/// --vehicle NAME`, as a user would (a CA; `ground`, `vehicle-NAME`, `sim-NAME`).
pub fn zenoh_keys(dir: &Path, vehicle: &str) {
    let out = run_with_deadline(
        Command::new(binary("aerotouch-ground"))
            .args(["keys", "init"])
            .arg(dir)
            .args(["--vehicle", vehicle]),
        Duration::from_secs(30),
    );
    assert!(
        out.status.success(),
        "keys init: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `node` for a browser test (`web/tests/*.mjs`), at a lower CPU priority than the vehicle's processes.
///
/// On a vehicle the operator's browser is on another computer; here it shares two cores
/// with the real-time simulator and the agent, and a panel page opening once starved the
/// simulator until the agent declared its flight controller lost. `nice` alone is not
/// enough as root: Chromium sets its compositor and display threads to nice −8 itself
/// (seen in `top` during this test), above the simulator. Without CAP_SYS_NICE in its
/// bounding set (`setpriv`, util-linux) it cannot; a user other than root cannot anyway.
pub fn browser_command() -> Command {
    use std::os::unix::fs::MetadataExt;
    let root = std::fs::metadata("/proc/self").is_ok_and(|m| m.uid() == 0);
    let mut cmd = if root {
        let mut c = Command::new("setpriv");
        c.args(["--bounding-set", "-sys_nice", "--", "nice"]);
        c
    } else {
        Command::new("nice")
    };
    cmd.args(["-n", "10", "node"]);
    cmd
}
