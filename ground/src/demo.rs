//! `aerotouch-ground demo`: the whole system on this machine as separate processes:
//! the simulated vehicle (`aerotouch-sim serve`), the agent (`aerotouch-onboard run`) and
//! this ground station, each its own Zenoh session over loopback, the agent talking
//! MAVLink 2 over UDP to the simulated flight controller.
//!
//! Topology, as on a real vehicle: the ground is a Zenoh router (the operator's network);
//! the agent is a router on the vehicle that connects to it; the simulator (standing in
//! for the vehicle's hardware) connects to the agent. Losing the ground does not cut the
//! agent from its camera and sensors.

use aerotouch_link::tracing::warn;
use anyhow::{bail, Context, Result};
use std::io::{BufRead, BufReader};
use std::net::{TcpListener, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::time::{Duration, Instant};

/// New certificates for one run in `dir` (the last run's removed): a CA, the ground's and
/// the vehicle's and its simulator's, as `aerotouch-ground keys init` makes them.
pub fn fresh_keys(dir: &Path, vehicles: &[String]) -> Result<()> {
    match std::fs::remove_dir_all(dir) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
            return Err(e).with_context(|| format!("removing the last run's {}", dir.display()))
        }
        _ => {}
    }
    crate::keys::init(
        dir,
        &crate::keys::Request {
            vehicles: vehicles
                .iter()
                .map(|v| aerotouch_proto::keys::VehicleId::new(v))
                .collect::<Result<_, _>>()?,
            ground: true,
            hosts: Vec::new(),
            days: 2,
        },
    )?;
    Ok(())
}

/// A free port on 127.0.0.1 (TCP or UDP), for this run.
pub fn free_tcp_port() -> Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

pub fn free_udp_port() -> Result<u16> {
    Ok(UdpSocket::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Where the vehicle's processes listen.
#[derive(Debug, Clone)]
pub struct VehiclePorts {
    /// The ground's router, which the agent connects to.
    pub ground_endpoint: String,
    /// The run's certificates ([`fresh_keys`]).
    pub key_dir: PathBuf,
    /// The agent's router on the vehicle, which the simulator connects to.
    pub onboard_port: u16,
    /// The simulated flight controller's MAVLink UDP port.
    pub mavlink_port: u16,
}

/// One child process, its stdin held open (closing it asks the child to stop) and its
/// stderr copied, line by line, to ours with a prefix and to a log file.
#[derive(Debug)]
struct Proc {
    name: &'static str,
    child: Child,
    stdin: Option<ChildStdin>,
    log: PathBuf,
}

/// The simulated vehicle and its agent, as child processes.
#[derive(Debug)]
pub struct Vehicle {
    procs: Vec<Proc>,
}

/// The binary `name` next to this one (cargo builds them side by side).
pub fn sibling(name: &str) -> Result<PathBuf> {
    let me = std::env::current_exe().context("locating this executable")?;
    let path = me.with_file_name(name);
    if !path.exists() {
        bail!(
            "{} not found next to {} (build the workspace: cargo build --workspace)",
            name,
            me.display()
        );
    }
    Ok(path)
}

/// The nice value of the vehicle's processes when this process may raise priorities.
///
/// They stand in for computers of their own (the flight controller, the sensors, the
/// vehicle's companion computer), which an operator's browser or a build on this machine
/// would never slow down; sharing its cores with them, the simulator falls behind the wall
/// clock and the agent rightly treats its late samples as sensor faults.
pub const VEHICLE_NICE: i32 = -10;

/// True when this process has CAP_SYS_NICE (root, or granted), read from
/// /proc/self/status; false where that cannot be read.
pub fn may_raise_priority() -> bool {
    const CAP_SYS_NICE: u32 = 23;
    std::fs::read_to_string("/proc/self/status").is_ok_and(|s| {
        s.lines()
            .find_map(|l| l.strip_prefix("CapEff:"))
            .and_then(|hex| u64::from_str_radix(hex.trim(), 16).ok())
            .is_some_and(|caps| caps & (1 << CAP_SYS_NICE) != 0)
    })
}

impl Vehicle {
    /// Starts the agent, then the simulator. `echo`: copy their stderr to ours.
    pub fn spawn(
        vehicle: &str,
        scenario: &str,
        ports: &VehiclePorts,
        logs: &Path,
        echo: bool,
        agent_config: Option<&Path>,
    ) -> Result<Self> {
        std::fs::create_dir_all(logs).with_context(|| format!("creating {}", logs.display()))?;
        let onboard_listen = format!("quic/127.0.0.1:{}", ports.onboard_port);
        let key_dir = ports.key_dir.display().to_string();
        let mavlink = format!("127.0.0.1:{}", ports.mavlink_port);
        // A fresh MAVLink signing key for this run, shared by the agent and the simulated
        // flight controller (`aerotouch-onboard mavlink-key`, as a user makes one).
        let key = logs.join("mavlink.key");
        match std::fs::remove_file(&key) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(e).with_context(|| format!("removing the last run's {}", key.display()))
            }
            _ => {}
        }
        let made = Command::new(sibling("aerotouch-onboard")?)
            .arg("mavlink-key")
            .arg(&key)
            .output()
            .context("running aerotouch-onboard mavlink-key")?;
        if !made.status.success() {
            bail!(
                "aerotouch-onboard mavlink-key: {}",
                String::from_utf8_lossy(&made.stderr).trim()
            );
        }
        let key = key.display().to_string();
        let mut onboard = vec![
            "run".to_string(),
            "--vehicle".into(),
            vehicle.into(),
            "--role".into(),
            "router".into(),
            "--listen".into(),
            onboard_listen.clone(),
            "--connect".into(),
            ports.ground_endpoint.clone(),
            "--fc".into(),
            mavlink.clone(),
            "--fc-key".into(),
            key.clone(),
            "--keys".into(),
            key_dir.clone(),
            "--exit-on-stdin-close".into(),
        ];
        if let Some(c) = agent_config {
            onboard.push("--config".into());
            onboard.push(c.display().to_string());
        }
        let sim = vec![
            "serve".to_string(),
            "--scenario".into(),
            scenario.into(),
            "--vehicle".into(),
            vehicle.into(),
            "--connect".into(),
            onboard_listen,
            "--mavlink".into(),
            mavlink,
            "--mavlink-key".into(),
            key,
            "--keys".into(),
            key_dir,
            "--exit-on-stdin-close".into(),
        ];
        let raise = may_raise_priority();
        if raise {
            eprintln!("aerotouch-ground: the agent and the simulator run at nice {VEHICLE_NICE} (they stand in for the vehicle's own computers)");
        } else {
            eprintln!("aerotouch-ground: the agent and the simulator run at normal priority (no CAP_SYS_NICE): a busy machine can make the simulator fall behind the wall clock, which the agent treats as sensor faults");
        }
        let mut v = Vehicle { procs: Vec::new() };
        v.start("onboard", &sibling("aerotouch-onboard")?, &onboard, logs, echo, raise)?;
        v.start("sim", &sibling("aerotouch-sim")?, &sim, logs, echo, raise)?;
        Ok(v)
    }

    /// `raise`: start it at [`VEHICLE_NICE`] (through `nice`, which execs it: same pid).
    fn start(
        &mut self,
        name: &'static str,
        exe: &Path,
        args: &[String],
        logs: &Path,
        echo: bool,
        raise: bool,
    ) -> Result<()> {
        let log = logs.join(format!("{name}.log"));
        let mut cmd = if raise {
            let mut c = Command::new("nice");
            c.args(["-n", &VEHICLE_NICE.to_string()]).arg(exe);
            c
        } else {
            Command::new(exe)
        };
        let log_format = aerotouch_link::logging::format();
        let mut child = cmd
            .args(args)
            .env(
                aerotouch_link::logging::FORMAT_ENV,
                aerotouch_link::logging::format_env_value(log_format),
            )
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", exe.display()))?;
        let stderr = child.stderr.take().context("child stderr")?;
        let mut file = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        std::thread::Builder::new().name(format!("{name} log")).spawn(move || {
            use std::io::Write;
            for line in BufReader::new(stderr).lines() {
                let Ok(line) = line else { break };
                let _ = writeln!(file, "{line}");
                if echo {
                    eprintln!("[{name}] {line}");
                }
            }
        })?;
        self.procs.push(Proc {
            name,
            stdin: child.stdin.take(),
            child,
            log,
        });
        Ok(())
    }

    /// An error if a process has exited (with the end of its log).
    pub fn check(&mut self) -> Result<()> {
        for p in &mut self.procs {
            if let Some(status) = p.child.try_wait()? {
                let text = std::fs::read_to_string(&p.log).unwrap_or_default();
                let tail: Vec<&str> = text.lines().rev().take(8).collect();
                let tail: Vec<&str> = tail.into_iter().rev().collect();
                bail!(
                    "{} exited ({status}); the end of {}:\n{}",
                    p.name,
                    p.log.display(),
                    tail.join("\n")
                );
            }
        }
        Ok(())
    }

    /// CPU time so far of each process, s (Linux /proc; USER_HZ = 100).
    pub fn cpu_s(&self) -> Vec<(&'static str, f64)> {
        self.procs
            .iter()
            .filter_map(|p| cpu_time_s(p.child.id()).map(|t| (p.name, t)))
            .collect()
    }

    /// Asks every process to stop (stdin closed), waits up to `timeout`, then kills.
    pub fn stop(&mut self, timeout: Duration) {
        for p in &mut self.procs {
            p.stdin.take();
        }
        let start = Instant::now();
        for p in &mut self.procs {
            loop {
                match p.child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if start.elapsed() > timeout => {
                        warn!(process = p.name, "{} did not stop in time, killing it", p.name);
                        let _ = p.child.kill();
                        let _ = p.child.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                }
            }
        }
    }
}

impl Drop for Vehicle {
    fn drop(&mut self) {
        self.stop(Duration::from_secs(5));
    }
}

/// User + system CPU time of a process, s, from /proc/<pid>/stat.
pub fn cpu_time_s(pid: u32) -> Option<f64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name is in parentheses and may hold spaces: count from after it.
    let rest = &text[text.rfind(')')? + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // Fields 14 and 15 of the line (utime, stime) are the 12th and 13th after the name.
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn own_cpu_time_is_read() {
        let before = cpu_time_s(std::process::id()).expect("readable");
        // Burn a little CPU.
        let mut x = 0u64;
        for i in 0..30_000_000u64 {
            x = x.wrapping_add(i * i);
        }
        assert!(x > 0);
        let after = cpu_time_s(std::process::id()).expect("readable");
        assert!(after >= before);
        assert!(free_tcp_port().expect("port") > 0 && free_udp_port().expect("port") > 0);
    }
}
