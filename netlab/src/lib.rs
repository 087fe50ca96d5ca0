//! Hosts on one machine: a lab of Linux network namespaces, one per host, each with an
//! `eth0` on one bridge, its link impaired in user space ([`relay`]).
//!
//! ```text
//!   atl-LAB-ground      atl-LAB-v1          atl-LAB-v2
//!   eth0 10.99.0.1      eth0 10.99.0.2      eth0 10.99.0.3
//!      │ relay             │ relay             │ relay     (delay, jitter, loss, cap, cut)
//!   port `ground`       port `v1`           port `v2`
//!      └────────────────── br0 ────────────────┘          atl-LAB-sw (the switch)
//! ```
//!
//! Every host's `eth0` is a TAP device whose frames this process carries to the host's
//! port on the bridge (another TAP, in the switch's namespace) and back, so a frame
//! between two hosts crosses both hosts' links: the delays add. `lo` is up in every
//! namespace. Needs root (namespaces, `/dev/net/tun`) and iproute2's `ip`.
//!
//! Everything is torn down when the [`Lab`] is dropped (also while a test unwinds from a
//! failure) and by `aerotouch-netlab up` on SIGINT or SIGTERM: the processes left in its
//! namespaces are killed and the namespaces deleted. A lab whose owner was killed outright
//! is found by its pid file and removed by [`sweep`] (`aerotouch-netlab down`, and every
//! `up` of the same lab).

pub mod relay;
mod sys;

pub use relay::{DirectionStats, Impairment};

use anyhow::{bail, Context, Result};
use relay::Counters;
use std::net::Ipv4Addr;
use std::path::PathBuf;
use std::process::Command;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// The lab's subnet: host `i` (from 0, in the order given) is 10.99.0.(i + 1)/24.
pub const SUBNET: [u8; 3] = [10, 99, 0];

/// Where each lab's owner writes its pid.
const STATE_DIR: &str = "/run/aerotouch-netlab";

/// A host to make: its name and what its link does.
#[derive(Debug, Clone, PartialEq)]
pub struct HostSpec {
    pub name: String,
    pub impairment: Impairment,
}

impl FromStr for HostSpec {
    type Err = anyhow::Error;

    /// `NAME` or `NAME:IMPAIRMENT` (`ground:delay=25ms,loss=5%`).
    fn from_str(s: &str) -> Result<Self> {
        let (name, imp) = s.split_once(':').unwrap_or((s, ""));
        check_name("host", name, 15)?;
        // The switch's namespace is atl-LAB-sw, and there each host's port is named
        // after the host, next to `lo` and the bridge `br0`.
        if ["sw", "lo", "br0"].contains(&name) {
            bail!("`{name}` is taken by the lab's switch: name the host otherwise");
        }
        // The whole chain in one message: clap prints only an error's outermost line.
        let impairment = imp
            .parse::<Impairment>()
            .map_err(|e| anyhow::anyhow!("host `{name}`: {e:#}"))?;
        Ok(HostSpec {
            name: name.to_string(),
            impairment,
        })
    }
}

fn check_name(what: &str, name: &str, max: usize) -> Result<()> {
    let ok = !name.is_empty()
        && name.len() <= max
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
    if !ok {
        bail!("{what} name `{name}`: 1 to {max} letters, digits, `-` or `_`");
    }
    Ok(())
}

/// A lab's name: no `-`, so that one lab's namespace prefix (`atl-LAB-`) is never
/// another's.
fn check_lab(name: &str) -> Result<()> {
    check_name("lab", name, 24)?;
    if name.contains('-') {
        bail!("lab name `{name}`: letters, digits and `_` only");
    }
    Ok(())
}

/// The namespace a lab's host lives in.
pub fn netns_name(lab: &str, host: &str) -> String {
    format!("atl-{lab}-{host}")
}

/// A host of a running lab.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Host {
    pub name: String,
    pub netns: String,
    pub address: Ipv4Addr,
}

/// Both directions of a host's link.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct LinkStats {
    /// Frames the host sent, as they fared on the way to the bridge.
    pub from_host: DirectionStats,
    /// Frames toward the host.
    pub to_host: DirectionStats,
}

#[derive(Debug)]
struct Link {
    impairment: Arc<Mutex<Impairment>>,
    from_host: Arc<Counters>,
    to_host: Arc<Counters>,
}

/// A running lab; dropping it tears everything down.
#[derive(Debug)]
pub struct Lab {
    name: String,
    hosts: Vec<Host>,
    links: Vec<Link>,
    threads: Vec<std::thread::JoinHandle<()>>,
    stop: Arc<AtomicBool>,
    down: bool,
}

impl Lab {
    /// Makes the lab `name` with `hosts` (at most 253), their links seeded from `seed`.
    /// A lab of that name left by an owner that no longer runs is removed first; one whose
    /// owner runs is an error.
    pub fn up(name: &str, hosts: &[HostSpec], seed: u64) -> Result<Lab> {
        check_lab(name)?;
        if hosts.is_empty() || hosts.len() > 253 {
            bail!("a lab has 1 to 253 hosts, not {}", hosts.len());
        }
        for (i, h) in hosts.iter().enumerate() {
            if hosts[..i].iter().any(|o| o.name == h.name) {
                bail!("host `{}` is given twice", h.name);
            }
        }
        if let Some(pid) = owner_alive(name) {
            bail!("lab `{name}` is up (pid {pid}): stop that one, or pick another --lab");
        }
        sweep(name)?;
        std::fs::create_dir_all(STATE_DIR).with_context(|| format!("creating {STATE_DIR}"))?;
        let me = std::process::id();
        let started = start_time(me).context("reading this process's start time")?;
        std::fs::write(pid_file(name), format!("{me} {started}\n"))
            .with_context(|| format!("writing {}", pid_file(name).display()))?;
        let mut lab = Lab {
            name: name.to_string(),
            hosts: Vec::new(),
            links: Vec::new(),
            threads: Vec::new(),
            stop: Arc::new(AtomicBool::new(false)),
            down: false,
        };
        // On any error below, dropping `lab` removes what was made so far.
        let sw = netns_name(name, "sw");
        ip(&["netns", "add", &sw])?;
        ip(&["-n", &sw, "link", "set", "dev", "lo", "up"])?;
        ip(&["-n", &sw, "link", "add", "br0", "type", "bridge"])?;
        ip(&["-n", &sw, "link", "set", "dev", "br0", "up"])?;
        for (i, spec) in hosts.iter().enumerate() {
            lab.add_host(i, spec, seed)?;
        }
        Ok(lab)
    }

    fn add_host(&mut self, i: usize, spec: &HostSpec, seed: u64) -> Result<()> {
        let netns = netns_name(&self.name, &spec.name);
        let sw = netns_name(&self.name, "sw");
        ip(&["netns", "add", &netns])?;
        self.hosts.push(Host {
            name: spec.name.clone(),
            netns: netns.clone(),
            address: Ipv4Addr::new(SUBNET[0], SUBNET[1], SUBNET[2], (i + 1) as u8),
        });
        ip(&["-n", &netns, "link", "set", "dev", "lo", "up"])?;
        let host_tap = in_netns(&netns, || sys::open_tap("eth0"))?;
        let port_tap = in_netns(&sw, || sys::open_tap(&spec.name))?;
        let address = format!("{}/24", self.hosts[i].address);
        ip(&["-n", &netns, "addr", "add", &address, "dev", "eth0"])?;
        ip(&["-n", &netns, "link", "set", "dev", "eth0", "up"])?;
        ip(&["-n", &sw, "link", "set", "dev", &spec.name, "master", "br0"])?;
        ip(&["-n", &sw, "link", "set", "dev", &spec.name, "up"])?;
        let impairment = Arc::new(Mutex::new(spec.impairment));
        let (from_host, to_host) = (Arc::new(Counters::default()), Arc::new(Counters::default()));
        let seed = seed.wrapping_mul(0x100_0000_01B3).wrapping_add(2 * i as u64);
        let reverse = (
            host_tap.try_clone().context("duplicating a TAP")?,
            port_tap.try_clone().context("duplicating a TAP")?,
        );
        self.threads.extend(relay::spawn_direction(
            format!("{} out", spec.name),
            host_tap,
            port_tap,
            impairment.clone(),
            seed,
            from_host.clone(),
            self.stop.clone(),
        )?);
        self.threads.extend(relay::spawn_direction(
            format!("{} in", spec.name),
            reverse.1,
            reverse.0,
            impairment.clone(),
            seed + 1,
            to_host.clone(),
            self.stop.clone(),
        )?);
        self.links.push(Link {
            impairment,
            from_host,
            to_host,
        });
        Ok(())
    }

    pub fn hosts(&self) -> &[Host] {
        &self.hosts
    }

    pub fn host(&self, name: &str) -> Result<&Host> {
        self.index(name).map(|i| &self.hosts[i])
    }

    fn index(&self, name: &str) -> Result<usize> {
        self.hosts.iter().position(|h| h.name == name).with_context(|| {
            let names: Vec<&str> = self.hosts.iter().map(|h| h.name.as_str()).collect();
            format!("no host `{name}` in lab `{}` (hosts: {})", self.name, names.join(", "))
        })
    }

    /// Runs `f` on a thread inside `host`'s namespace: sockets it makes belong to that
    /// host, also after it returns.
    pub fn in_host<T: Send>(&self, host: &str, f: impl FnOnce() -> Result<T> + Send) -> Result<T> {
        in_netns(&self.host(host)?.netns, f)
    }

    pub fn impairment(&self, host: &str) -> Result<Impairment> {
        let link = &self.links[self.index(host)?];
        Ok(link.impairment.lock().map(|g| *g).unwrap_or_default())
    }

    /// Changes what `host`'s link does, from the next frame on.
    pub fn impair(&self, host: &str, impairment: Impairment) -> Result<()> {
        let link = &self.links[self.index(host)?];
        let mut g = link
            .impairment
            .lock()
            .map_err(|_| anyhow::anyhow!("link state poisoned"))?;
        *g = impairment;
        Ok(())
    }

    /// Cuts `host`'s link (every frame dropped, both ways), keeping its impairment for
    /// [`Lab::restore`].
    pub fn cut(&self, host: &str) -> Result<()> {
        let imp = self.impairment(host)?;
        self.impair(host, Impairment { down: true, ..imp })
    }

    pub fn restore(&self, host: &str) -> Result<()> {
        let imp = self.impairment(host)?;
        self.impair(host, Impairment { down: false, ..imp })
    }

    pub fn stats(&self, host: &str) -> Result<LinkStats> {
        let link = &self.links[self.index(host)?];
        Ok(LinkStats {
            from_host: link.from_host.snapshot(),
            to_host: link.to_host.snapshot(),
        })
    }

    /// Tears the lab down now, saying what could not be removed.
    pub fn down(mut self) -> Result<()> {
        self.teardown()
    }

    fn teardown(&mut self) -> Result<()> {
        if self.down {
            return Ok(());
        }
        self.down = true;
        let result = remove_lab(&self.name);
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        result
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        if let Err(e) = self.teardown() {
            eprintln!("netlab: tearing lab `{}` down: {e:#}", self.name);
        }
    }
}

/// Runs `f` on a new thread inside the namespace `netns`.
fn in_netns<T: Send>(netns: &str, f: impl FnOnce() -> Result<T> + Send) -> Result<T> {
    std::thread::scope(|s| {
        s.spawn(|| {
            sys::enter_netns(netns)?;
            f()
        })
        .join()
        .unwrap_or_else(|_| bail!("a thread in {netns} panicked"))
    })
}

fn ip(args: &[&str]) -> Result<()> {
    let out = Command::new("ip")
        .args(args)
        .output()
        .context("running `ip` (iproute2; the lab needs it and root)")?;
    if !out.status.success() {
        bail!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(())
}

fn pid_file(lab: &str) -> PathBuf {
    PathBuf::from(STATE_DIR).join(format!("{lab}.pid"))
}

/// The owner of lab `lab` as its pid file names it: pid and start time.
fn owner(lab: &str) -> Option<(u32, u64)> {
    let text = std::fs::read_to_string(pid_file(lab)).ok()?;
    let mut words = text.split_whitespace();
    Some((words.next()?.parse().ok()?, words.next()?.parse().ok()?))
}

/// A process's start time (clock ticks after boot), `None` if it is gone or a zombie:
/// with the pid it names one process, never a later one that reused the pid.
fn start_time(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // After the command's closing parenthesis: state, then 18 fields to the start time.
    let rest = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    if fields.first() == Some(&"Z") {
        return None;
    }
    fields.get(19)?.parse().ok()
}

fn owner_alive(lab: &str) -> Option<u32> {
    let (pid, started) = owner(lab)?;
    (start_time(pid) == Some(started)).then_some(pid)
}

/// The namespaces of lab `lab` that exist now.
pub fn namespaces(lab: &str) -> Result<Vec<String>> {
    let prefix = netns_name(lab, "");
    let mut found = Vec::new();
    let dir = match std::fs::read_dir("/run/netns") {
        Ok(d) => d,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(found),
        Err(e) => return Err(e).context("reading /run/netns"),
    };
    for entry in dir {
        let name = entry
            .context("reading /run/netns")?
            .file_name()
            .to_string_lossy()
            .into_owned();
        if name.starts_with(&prefix) {
            found.push(name);
        }
    }
    found.sort();
    Ok(found)
}

/// Removes lab `lab` if its owner no longer runs (killed outright): the processes in its
/// namespaces, the namespaces, its pid file. Returns the namespaces removed.
pub fn sweep(lab: &str) -> Result<Vec<String>> {
    check_lab(lab)?;
    if let Some(pid) = owner_alive(lab).filter(|&p| p != std::process::id()) {
        bail!("lab `{lab}` is up (pid {pid}): stop that process (SIGINT or SIGTERM) to tear it down");
    }
    let found = namespaces(lab)?;
    remove_lab(lab)?;
    Ok(found)
}

fn remove_lab(lab: &str) -> Result<()> {
    let mut failed = Vec::new();
    for ns in namespaces(lab)? {
        kill_processes_in(&ns);
        if let Err(e) = ip(&["netns", "delete", &ns]) {
            failed.push(format!("{e:#}"));
        }
    }
    let _ = std::fs::remove_file(pid_file(lab));
    if !failed.is_empty() {
        bail!("{}", failed.join("; "));
    }
    Ok(())
}

/// SIGKILL to every process in namespace `ns` but this one.
fn kill_processes_in(ns: &str) {
    let Ok(out) = Command::new("ip").args(["netns", "pids", ns]).output() else {
        return;
    };
    let me = std::process::id();
    for pid in String::from_utf8_lossy(&out.stdout).split_whitespace() {
        match pid.parse::<u32>() {
            Ok(pid) if pid != me => {
                if let Err(e) = sys::kill(pid) {
                    eprintln!("netlab: {e:#}");
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_specs_name_a_host_and_its_link() {
        let h: HostSpec = "ground:delay=25ms,loss=5%".parse().expect("parses");
        assert_eq!(h.name, "ground");
        assert_eq!(h.impairment.delay, std::time::Duration::from_millis(25));
        assert!("v1".parse::<HostSpec>().expect("plain").impairment.is_clean());
        for bad in ["", "sw", "lo", "br0", "a b", "sixteen-chars-xx", "v1:delay=5"] {
            assert!(bad.parse::<HostSpec>().is_err(), "{bad:?} was accepted");
        }
    }
}
