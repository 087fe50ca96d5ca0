//! `aerotouch-netlab`: hosts on one machine as network namespaces (see the library).

use aerotouch_netlab::{sweep, HostSpec, Impairment, Lab};
use anyhow::{bail, Context, Result};
use clap::Parser;
use std::io::BufRead;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(
    name = "aerotouch-netlab",
    version,
    about = "Hosts on one machine: Linux network namespaces on one bridge, each host's link delayed, jittered, lossy or capped in user space (needs root)"
)]
enum Cli {
    /// Makes the lab and holds it until SIGINT or SIGTERM (or `quit` on stdin), then tears
    /// it down. Host i (from 0) is 10.99.0.(i+1). While it runs, stdin takes `cut HOST`,
    /// `restore HOST`, `impair HOST SPEC`, `stats` and `quit`.
    Up {
        #[command(flatten)]
        lab: LabArg,
        /// Seed of the links' random drops and jitter.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// NAME or NAME:SPEC, SPEC = delay=25ms,jitter=5ms,loss=5%,rate=10mbit (each way
        /// on that host's link; any subset, in any order).
        #[arg(required = true, value_name = "HOST")]
        hosts: Vec<HostSpec>,
    },
    /// Runs a command on a host of a running lab (`ip netns exec atl-LAB-HOST ...`).
    Exec {
        #[command(flatten)]
        lab: LabArg,
        host: String,
        #[arg(
            required = true,
            trailing_var_arg = true,
            allow_hyphen_values = true,
            value_name = "COMMAND"
        )]
        command: Vec<String>,
    },
    /// Removes what a lab killed outright (SIGKILL) left behind: its processes and
    /// namespaces.
    Down {
        #[command(flatten)]
        lab: LabArg,
    },
}

#[derive(Debug, clap::Args)]
struct LabArg {
    /// The lab's name: its namespaces are atl-LAB-HOST and atl-LAB-sw.
    #[arg(long = "lab", default_value = "lab")]
    name: String,
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("aerotouch-netlab: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli {
        Cli::Up { lab, seed, hosts } => up(&lab.name, &hosts, seed),
        Cli::Exec { lab, host, command } => {
            let netns = aerotouch_netlab::netns_name(&lab.name, &host);
            if !std::path::Path::new("/run/netns").join(&netns).exists() {
                bail!(
                    "no host `{host}` in a running lab `{}` (no namespace {netns})",
                    lab.name
                );
            }
            let status = std::process::Command::new("ip")
                .args(["netns", "exec", &netns])
                .args(&command)
                .status()
                .context("running `ip netns exec`")?;
            std::process::exit(status.code().unwrap_or(1));
        }
        Cli::Down { lab } => {
            let removed = sweep(&lab.name)?;
            if removed.is_empty() {
                println!("nothing of lab `{}` was left", lab.name);
            } else {
                println!("removed {}", removed.join(", "));
            }
            Ok(())
        }
    }
}

fn up(name: &str, hosts: &[HostSpec], seed: u64) -> Result<()> {
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::Relaxed)).context("installing the signal handler")?;
    }
    let lab = Lab::up(name, hosts, seed)?;
    println!("{:<16} {:<24} {:<12} link", "host", "namespace", "address");
    for (h, spec) in lab.hosts().iter().zip(hosts) {
        println!("{:<16} {:<24} {:<12} {}", h.name, h.netns, h.address, spec.impairment);
    }
    println!("ready: lab `{name}` is up; `aerotouch-netlab exec --lab {name} HOST -- COMMAND` runs on a host; Ctrl-C tears it down");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in std::io::stdin().lock().lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    while !stop.load(Ordering::Relaxed) {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(line) => match command(&lab, line.trim()) {
                Ok(true) => break,
                Ok(false) => {}
                Err(e) => println!("error: {e:#}"),
            },
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            // stdin closed: keep the lab until a signal.
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
    println!("tearing lab `{name}` down");
    lab.down()
}

/// One line of stdin; `Ok(true)` to quit.
fn command(lab: &Lab, line: &str) -> Result<bool> {
    let mut words = line.split_whitespace();
    match (words.next(), words.next(), words.next()) {
        (None, ..) => {}
        (Some("quit"), None, None) => return Ok(true),
        (Some("cut"), Some(host), None) => {
            lab.cut(host)?;
            println!("{host}: cut");
        }
        (Some("restore"), Some(host), None) => {
            lab.restore(host)?;
            println!("{host}: {}", lab.impairment(host)?);
        }
        (Some("impair"), Some(host), Some(spec)) if words.next().is_none() => {
            lab.impair(host, spec.parse::<Impairment>()?)?;
            println!("{host}: {}", lab.impairment(host)?);
        }
        (Some("stats"), None, None) => {
            println!(
                "{:<16} {:>10} {:>12} {:>8} {:>8} {:>10} {:>12} {:>8} {:>8}",
                "host", "out frames", "out bytes", "lost", "capped", "in frames", "in bytes", "lost", "capped"
            );
            for h in lab.hosts() {
                let s = lab.stats(&h.name)?;
                println!(
                    "{:<16} {:>10} {:>12} {:>8} {:>8} {:>10} {:>12} {:>8} {:>8}",
                    h.name,
                    s.from_host.frames,
                    s.from_host.bytes,
                    s.from_host.lost,
                    s.from_host.capped,
                    s.to_host.frames,
                    s.to_host.bytes,
                    s.to_host.lost,
                    s.to_host.capped
                );
            }
        }
        _ => bail!("`{line}`: commands are cut HOST, restore HOST, impair HOST SPEC, stats, quit"),
    }
    Ok(false)
}
