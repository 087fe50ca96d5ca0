use aerotouch_ground::demo::{self, Vehicle};
use aerotouch_ground::fleet::{self, Fleet, Selection};
use aerotouch_ground::fly::{self, FlightRun, FlyOptions, Plan};
use aerotouch_ground::haptic::{self, HapticOptions, HapticRun};
use aerotouch_ground::panel::{self, Limits, Panel, PanelConfig};
use aerotouch_ground::station::Station;
use aerotouch_ground::viewer::Viewer;
use aerotouch_link::LinkConfig;
use aerotouch_proto::keys::VehicleId;
use aerotouch_proto::profile::defaults;
use aerotouch_proto::shaping::C4Shaper;
use aerotouch_proto::{ForceProfile, ModeCommand};
use aerotouch_viz::Sink;
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The aerotouch operator station.
#[derive(Debug, Parser)]
#[command(name = "aerotouch-ground", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log events as JSON lines on stderr (one object per event); `RUST_LOG` filters them.
    #[arg(long, global = true)]
    log_json: bool,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Check a force profile as the agent will and preview it with its derivatives.
    Profile(ProfileArgs),
    /// Run the whole system here: simulated vehicle, onboard agent and this station as
    /// separate processes over loopback (Zenoh; MAVLink over UDP). `--headless` flies one
    /// profile through contact and writes the metrics.
    Demo(DemoArgs),
    /// Fly one profile through contact on a vehicle that is already up, and score it.
    Fly(FlyArgs),
    /// Connect to a vehicle and command it from the terminal (type `help`).
    Station(StationArgs),
    /// Drive one vehicle from a haptic device through one contact: the handle sets f_d,
    /// the hand feels the contact force (docs/haptics.md); scored like `fly`.
    Haptic(HapticArgs),
    /// The certificates of a deployment: a CA and one per role (docs/security.md).
    #[command(subcommand)]
    Keys(KeysCommand),
}

#[derive(Debug, Subcommand)]
enum KeysCommand {
    /// Make a new CA in DIR and certificates for the ground and each vehicle (its agent
    /// and its simulator).
    Init(KeysArgs),
    /// Sign more certificates with DIR's CA (a new vehicle, or one made anew).
    Add(KeysArgs),
}

#[derive(Debug, clap::Args)]
struct KeysArgs {
    /// The key directory (ca.pem, ca.key, <role>.pem, <role>.key).
    dir: PathBuf,
    /// A vehicle: certificates `vehicle-NAME` and `sim-NAME` (repeat for more).
    #[arg(long = "vehicle", value_name = "NAME")]
    vehicles: Vec<String>,
    /// A host name or IP address the routers are reached at, besides localhost and
    /// 127.0.0.1 (repeat for more): a connecting side checks the router's certificate
    /// names the address it dialled.
    #[arg(long = "host", value_name = "NAME")]
    hosts: Vec<String>,
    /// Days the role certificates are valid (1 to 3650; the CA: ten years).
    #[arg(long, default_value_t = 365)]
    days: u32,
    /// `add`: also a `ground` certificate (`init` always makes one, unless --no-ground).
    #[arg(long, conflicts_with = "no_ground")]
    ground: bool,
    /// `init`: leave out the ground's certificate.
    #[arg(long)]
    no_ground: bool,
}

/// The vehicles and the Zenoh session.
#[derive(Debug, clap::Args)]
struct LinkArgs {
    /// A vehicle's name (keys under aerotouch/<vehicle>/); repeat for several (default:
    /// demo).
    #[arg(long = "vehicle", value_name = "NAME")]
    vehicles: Vec<String>,
    /// Every vehicle that is up (found by its agent's liveliness within a few seconds).
    #[arg(long, conflicts_with = "vehicles")]
    all: bool,
    /// The station's Zenoh role (router: the vehicle connects to it).
    #[arg(long, default_value = "router")]
    role: aerotouch_link::Role,
    /// Where the station listens (router or peer): HOST:PORT takes quic/ with --keys,
    /// tcp/ without; or give quic/…, tls/… or tcp/….
    #[arg(long, default_value = "127.0.0.1:7447")]
    listen: String,
    /// Endpoints to connect to (client or peer role).
    #[arg(long)]
    connect: Vec<String>,
    #[command(flatten)]
    security: aerotouch_link::SecurityArgs,
    /// The f_d stream's rate, Hz (20…200; lower for a link that carries little:
    /// docs/fleet.md, "A long, lossy link").
    #[arg(long, default_value_t = aerotouch_ground::station::STREAM_HZ)]
    stream_hz: f64,
    /// The Zenoh link's lease, ms: a vehicle silent this long is gone. Longer for a long,
    /// lossy link (docs/fleet.md, "A long, lossy link").
    #[arg(long, default_value_t = aerotouch_link::DEFAULT_LEASE_MS, value_parser = clap::value_parser!(u64).range(500..=10_000))]
    lease_ms: u64,
}

impl LinkArgs {
    fn selection(&self) -> Result<Selection> {
        if self.all {
            return Ok(Selection::All);
        }
        let names = if self.vehicles.is_empty() {
            vec!["demo".to_string()]
        } else {
            self.vehicles.clone()
        };
        Ok(Selection::Named(
            names.iter().map(|n| VehicleId::new(n)).collect::<Result<_, _>>()?,
        ))
    }

    /// The ground's session and the stations of the selected vehicles.
    fn open(&self, stop: &AtomicBool) -> Result<(Fleet, Vec<Arc<Station>>)> {
        let selection = self.selection()?;
        {
            use aerotouch_ground::station::{MAX_STREAM_HZ, MIN_STREAM_HZ};
            anyhow::ensure!(
                self.stream_hz.is_finite() && (MIN_STREAM_HZ..=MAX_STREAM_HZ).contains(&self.stream_hz),
                "--stream-hz {}: must be {MIN_STREAM_HZ}…{MAX_STREAM_HZ} Hz",
                self.stream_hz
            );
        }
        // The station's router lets through only the conversations with its vehicles:
        // those named, or (--all) every vehicle with a certificate of the deployment.
        let allowed = match (&selection, &self.security.keys) {
            (Selection::Named(v), _) => v.clone(),
            (Selection::All, Some(dir)) => aerotouch_ground::keys::vehicles_in(dir)?,
            (Selection::All, None) => Vec::new(),
        };
        let acl = (self.role == aerotouch_link::Role::Router)
            .then(|| aerotouch_link::security::access_control(aerotouch_link::security::RouterKind::Ground, &allowed));
        let link = LinkConfig {
            role: self.role,
            listen: if self.role == aerotouch_link::Role::Client {
                Vec::new()
            } else {
                vec![self.security.endpoint(&self.listen)]
            },
            connect: self.connect.iter().map(|e| self.security.endpoint(e)).collect(),
            lease_ms: self.lease_ms,
            security: self.security.security(aerotouch_link::Principal::Ground, acl)?,
        };
        let mut fleet = Fleet::open(&link)?;
        let stations = fleet.select(&selection, Duration::from_secs_f64(fleet::DISCOVERY_S), stop)?;
        for s in &stations {
            s.set_stream_hz(self.stream_hz)?;
        }
        if stations.len() > 1 {
            let names: Vec<String> = stations.iter().map(|s| s.keys.vehicle().to_string()).collect();
            eprintln!(
                "aerotouch-ground: {} vehicles: {}; this station is {}",
                names.len(),
                names.join(", "),
                fleet.identity
            );
        }
        Ok((fleet, stations))
    }
}

/// The operator's views: the Rerun recording and the web panel.
#[derive(Debug, clap::Args)]
struct SurfaceArgs {
    /// Rerun: `spawn` (start a viewer: `rerun` from PyPI's rerun-sdk on PATH), `off`,
    /// `save:PATH` (an .rrd file), `connect[:URL]` (a running viewer). Default: spawn when
    /// there is a display, else off.
    #[arg(long)]
    rerun: Option<Sink>,
    /// The spawned viewer's memory limit ("1GB", "25%"): past it, it drops its oldest data.
    #[arg(long, default_value = "1GB")]
    rerun_memory_limit: String,
    /// The web panel's address, or `off`. It prints two addresses with tokens: the
    /// operator's (reads and commands) and the observers' (reads only).
    #[arg(long, default_value = "127.0.0.1:8080")]
    panel: String,
    /// Also write the panel's command token to this file (mode 0600).
    #[arg(long)]
    panel_token_file: Option<PathBuf>,
    /// Also write the panel's read-only token (for observers) to this file (mode 0600).
    #[arg(long)]
    panel_read_token_file: Option<PathBuf>,
    /// A host name the panel answers to, besides IP addresses and localhost (repeat for
    /// more): a request naming any other host gets 403.
    #[arg(long = "panel-host", value_name = "NAME")]
    panel_hosts: Vec<String>,
    /// The panel's files (default: web/static of this source tree).
    #[arg(long)]
    web_root: Option<PathBuf>,
}

/// The running views; dropping them stops the panel and flushes the recording.
#[derive(Debug)]
struct Surfaces {
    _panel: Option<Panel>,
    _viewer: Option<Viewer>,
}

impl SurfaceArgs {
    /// Starts what was asked for. A view that cannot start is reported and left out: the
    /// flight does not depend on it.
    fn start(&self, stations: &[Arc<Station>], plan: &PlanArgs) -> Result<Surfaces> {
        let sink = match &self.rerun {
            Some(s) => s.clone(),
            None if std::env::var_os("DISPLAY").is_some() || std::env::var_os("WAYLAND_DISPLAY").is_some() => {
                Sink::Spawn
            }
            None => {
                eprintln!(
                    "aerotouch-ground: no display, so no Rerun viewer (--rerun save:FILE.rrd or connect:URL to record)"
                );
                Sink::Off
            }
        };
        let viewer = match Viewer::start(stations, &sink, &self.rerun_memory_limit) {
            Ok(v) => {
                if v.is_some() {
                    eprintln!("aerotouch-ground: logging to Rerun ({sink:?})");
                }
                v
            }
            Err(e) => {
                eprintln!("aerotouch-ground: rerun: {e:#}");
                None
            }
        };
        let panel = match panel::parse_panel(&self.panel)? {
            None => None,
            Some(addr) => {
                let (token, read_token) = (panel::new_token()?, panel::new_token()?);
                if let Some(path) = &self.panel_token_file {
                    write_secret(path, &token)?;
                }
                if let Some(path) = &self.panel_read_token_file {
                    write_secret(path, &read_token)?;
                }
                let cfg = PanelConfig {
                    addr,
                    web_root: self.web_root.clone().unwrap_or_else(panel::default_web_root),
                    token: token.clone(),
                    read_token: read_token.clone(),
                    limits: Limits {
                        max_force_n: plan.max_force,
                        lambda1: plan.lambda1,
                        tau_s: plan.tau,
                        gamepad: aerotouch_haptic::gamepad::PadMapping::new(
                            &aerotouch_haptic::MappingConfig::default(),
                            plan.max_force,
                        ),
                    },
                    hardening: panel::Hardening {
                        hosts: self.panel_hosts.clone(),
                        ..panel::Hardening::default()
                    },
                };
                match Panel::start(stations, cfg) {
                    Ok(p) => {
                        eprintln!(
                            "aerotouch-ground: panel on http://{}/#token={token}  (the operator's: reads and commands)",
                            p.addr
                        );
                        eprintln!(
                            "aerotouch-ground: observers (read-only): http://{}/#token={read_token}",
                            p.addr
                        );
                        Some(p)
                    }
                    Err(e) => {
                        eprintln!("aerotouch-ground: no panel: {e:#}");
                        None
                    }
                }
            }
        };
        Ok(Surfaces {
            _panel: panel,
            _viewer: viewer,
        })
    }
}

/// Writes a secret readable by this user only.
fn write_secret(path: &std::path::Path, text: &str) -> Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("writing {}", path.display()))?;
    f.write_all(text.as_bytes())?;
    Ok(())
}

/// Which f_d to stream from first contact.
#[derive(Debug, clap::Args)]
struct PlanArgs {
    /// sine (the paper's f_sine), trapezoid (its smoothed trapezoid), constant, ramp, or csv.
    #[arg(long, default_value = "sine")]
    profile: String,
    /// How long to stream it, s (sine, constant, ramp).
    #[arg(long, default_value_t = defaults::DURATION_S)]
    duration: f64,
    /// sine: mean − amplitude·cos(2π t / period).
    #[command(flatten)]
    wave: Wave,
    /// constant: the force, N.
    #[arg(long, default_value_t = defaults::FORCE_N)]
    force: f64,
    /// ramp: from, to (N) over `--ramp` seconds.
    #[arg(long, default_value_t = defaults::FROM_N)]
    from: f64,
    #[arg(long, default_value_t = defaults::TO_N)]
    to: f64,
    #[arg(long, default_value_t = defaults::RAMP_S)]
    ramp: f64,
    /// csv: a file of `t_s,f_n` rows (targets, shaped to C⁴ with `--tau`).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// The shaper's stage time constant for csv targets, s.
    #[arg(long, default_value_t = 0.2)]
    tau: f64,
    /// The metric window after first contact, "start,end" in seconds (default 5,25 or
    /// what fits the profile).
    #[arg(long)]
    window: Option<String>,
    /// The agent's force limit and λ1, to check the profile before sending (as it will).
    #[arg(long, default_value_t = 8.0)]
    max_force: f64,
    #[arg(long, default_value_t = 60.0)]
    lambda1: f64,
}

impl PlanArgs {
    fn plan(&self) -> Result<Plan> {
        let profile = match self.profile.as_str() {
            "sine" => ForceProfile::Sine {
                mean_n: self.wave.mean,
                amplitude_n: self.wave.amplitude,
                period_s: self.wave.period,
                duration_s: self.duration,
            },
            "trapezoid" => ForceProfile::paper_trapezoid(1.0),
            "constant" => ForceProfile::Constant {
                force_n: self.force,
                duration_s: self.duration,
            },
            "ramp" => ForceProfile::Ramp {
                from_n: self.from,
                to_n: self.to,
                ramp_s: self.ramp,
                duration_s: self.duration,
            },
            "csv" => {
                let path = self.csv.as_ref().context("--profile csv needs --csv FILE")?;
                let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
                let rows = aerotouch_ground::parse_targets(&text, self.max_force)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
                let first = rows.first().map_or(0.0, |r| r.1);
                let shaper = C4Shaper::new(self.tau, self.lambda1, self.max_force, first)?;
                return Ok(Plan::Table { rows, shaper });
            }
            other => bail!("--profile {other}: one of sine, trapezoid, constant, ramp, csv"),
        };
        aerotouch_ground::check(&profile, self.max_force, self.lambda1)
            .map_err(|e| anyhow::anyhow!("the profile would be refused: {e}"))?;
        Ok(Plan::Profile(profile))
    }

    fn window(&self, plan: &Plan) -> Result<(f64, f64)> {
        match &self.window {
            Some(w) => {
                let parts: Vec<f64> = w
                    .split(',')
                    .map(|p| p.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .with_context(|| format!("--window {w}: two numbers, start,end"))?;
                match parts[..] {
                    [a, b] if a >= 0.0 && b > a => Ok((a, b)),
                    _ => bail!("--window {w}: start,end with 0 <= start < end"),
                }
            }
            None => {
                let d = plan.duration_s();
                Ok(if d >= 25.0 { (5.0, 25.0) } else { (d * 0.2, d) })
            }
        }
    }
}

#[derive(Debug, clap::Args)]
struct DemoArgs {
    /// Fly one profile through contact unattended, write the metrics, and exit.
    #[arg(long)]
    headless: bool,
    #[command(flatten)]
    plan: PlanArgs,
    /// Write the metrics JSON here (headless, --haptic).
    #[arg(long)]
    json: Option<PathBuf>,
    /// Fly one task from a haptic device (`--device`, the simulated one by default)
    /// instead of the profile, print it and exit.
    #[arg(long)]
    haptic: bool,
    #[command(flatten)]
    device: DeviceArgs,
    /// The simulated world (a built-in scenario or a scenario file).
    #[arg(long, default_value = "reproducibility-markers")]
    scenario: String,
    /// The agent's configuration file (default: its built-in one).
    #[arg(long)]
    agent_config: Option<PathBuf>,
    #[arg(long, default_value = "demo")]
    vehicle: String,
    /// How many simulated vehicles (each its agent, simulator and certificates; named
    /// VEHICLE-1 … VEHICLE-N when more than one), flown together.
    #[arg(long, default_value_t = 1)]
    vehicles: usize,
    /// The ground's Zenoh port on 127.0.0.1 (UDP: QUIC with the run's certificates; 0:
    /// any free port).
    #[arg(long, default_value_t = 7447)]
    zenoh_port: u16,
    /// Where the processes' logs go.
    #[arg(long, default_value = "target/demo-logs")]
    logs: PathBuf,
    /// Copy the vehicle processes' output to this terminal.
    #[arg(long)]
    verbose: bool,
    #[command(flatten)]
    surfaces: SurfaceArgs,
}

#[derive(Debug, clap::Args)]
struct FlyArgs {
    #[command(flatten)]
    link: LinkArgs,
    #[command(flatten)]
    plan: PlanArgs,
    #[arg(long)]
    json: Option<PathBuf>,
    /// Seconds to wait for the vehicle to be ready.
    #[arg(long, default_value_t = 60.0)]
    ready_timeout: f64,
    /// Take command of a vehicle another ground commands (its command lease); without it
    /// such a vehicle is an error.
    #[arg(long)]
    take_over: bool,
    #[command(flatten)]
    surfaces: SurfaceArgs,
}

/// The haptic devices this build drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum DeviceKind {
    /// A simulated 1 kHz device with a simulated operator's hand on it: the operator
    /// engages, means `--profile` from the touch-down they see, and lets go at its end.
    Sim,
    /// A Haply Inverse3 with a VerseGrip, through Haply's Inverse Service
    /// (`--inverse3-url`); `aerotouch-sim haply-service` stands in for both.
    Inverse3,
    /// A gamepad on this machine (gilrs): RB held and RT set f_d, B is E-STOP; nothing
    /// is felt.
    Gamepad,
}

/// A haptic device and how it drives f_d.
#[derive(Debug, clap::Args)]
#[cfg_attr(not(all(feature = "inverse3", feature = "gamepad")), allow(dead_code))]
struct DeviceArgs {
    /// The device: `sim`, `inverse3` or `gamepad` (docs/haptics.md).
    #[arg(long, value_enum, default_value = "sim")]
    device: DeviceKind,
    /// inverse3: the Inverse Service's WebSocket.
    #[arg(long, default_value = "ws://localhost:10001")]
    inverse3_url: String,
    /// inverse3: the device to drive, by its id (default: the only one there).
    #[arg(long)]
    inverse3_id: Option<String>,
    /// inverse3: the wireless VerseGrip's engage (dead-man) button.
    #[arg(long, value_enum, default_value = "a")]
    inverse3_engage: GripButtonArg,
    /// inverse3: the wireless VerseGrip's E-STOP button.
    #[arg(long, value_enum, default_value = "b")]
    inverse3_estop: GripButtonArg,
    /// inverse3: the largest force rendered on the handle, N.
    #[arg(long, default_value_t = 3.0)]
    inverse3_max_force: f64,
    /// gamepad: the pad whose name contains this (default: the first one connected).
    #[arg(long, value_name = "NAME")]
    gamepad: Option<String>,
    /// f_d per metre of handle travel past the dead band, N/m.
    #[arg(long, default_value_t = aerotouch_haptic::MappingConfig::default().scale_n_per_m)]
    scale: f64,
    /// N felt on the hand per N of contact force.
    #[arg(long, default_value_t = aerotouch_haptic::MappingConfig::default().reflect_n_per_n)]
    reflect: f64,
    /// Only observe the energy balance: no passivity controller (to compare; unsafe under
    /// delay, docs/haptics.md).
    #[arg(long)]
    no_passivity: bool,
    /// The C⁴ shaper's stage time constant for the handle's target, s (> 1/λ1).
    #[arg(long, default_value_t = 0.03)]
    shaper_tau: f64,
    /// sim: the operator engages this long after the start, s.
    #[arg(long, default_value_t = 0.5)]
    sim_engage_after: f64,
    /// sim: the device is unplugged this long after the touch-down, s (a lost device).
    #[arg(long)]
    sim_unplug_after: Option<f64>,
    /// sim: the operator presses E-STOP on the handle this long after the touch-down, s.
    #[arg(long)]
    sim_estop_after: Option<f64>,
    /// Write the device loop's rows (every 10 ms: intent, target, handle, reflected and
    /// felt force, W) as CSV here.
    #[arg(long, value_name = "CSV")]
    rows: Option<PathBuf>,
}

impl DeviceArgs {
    fn options(
        &self,
        plan: &PlanArgs,
        window_s: (f64, f64),
        ready_timeout: f64,
        take_over: bool,
    ) -> Result<HapticOptions> {
        let mapping = aerotouch_haptic::MappingConfig {
            scale_n_per_m: self.scale,
            reflect_n_per_n: self.reflect,
            ..Default::default()
        };
        aerotouch_haptic::Mapping::new(mapping).map_err(|e| anyhow::anyhow!("--scale/--reflect: {e}"))?;
        Ok(HapticOptions {
            mapping,
            passivity: aerotouch_haptic::PassivityConfig {
                // A pad renders no force: nothing for the controller to act through.
                enabled: !self.no_passivity && self.device != DeviceKind::Gamepad,
                ..Default::default()
            },
            shaper_tau_s: self.shaper_tau,
            lambda1: plan.lambda1,
            max_force_n: plan.max_force,
            window_s,
            ready_timeout: Duration::from_secs_f64(ready_timeout),
            engage_timeout: Duration::from_secs(30),
            contact_timeout: Duration::from_secs(90),
            progress_every_s: 5.0,
            take_over,
        })
    }

    /// The device, for an operator who means `profile` (the simulated one).
    fn open(&self, opts: &HapticOptions, profile: &ForceProfile) -> Result<Box<dyn haptic::Driver>> {
        if self.device != DeviceKind::Sim {
            for (name, given) in [
                ("--sim-unplug-after", self.sim_unplug_after.is_some()),
                ("--sim-estop-after", self.sim_estop_after.is_some()),
            ] {
                anyhow::ensure!(!given, "{name} is for --device sim (the simulated operator's)");
            }
        }
        match self.device {
            DeviceKind::Inverse3 => self.open_inverse3(),
            DeviceKind::Gamepad => self.open_gamepad(&opts.mapping),
            DeviceKind::Sim => {
                for (name, v) in [
                    ("--sim-engage-after", Some(self.sim_engage_after)),
                    ("--sim-unplug-after", self.sim_unplug_after),
                    ("--sim-estop-after", self.sim_estop_after),
                ] {
                    if let Some(v) = v {
                        anyhow::ensure!(v.is_finite() && v >= 0.0, "{name} {v}: must be ≥ 0 s");
                    }
                }
                Ok(Box::new(haptic::RealtimeSim::new(
                    Default::default(),
                    Default::default(),
                    &opts.mapping,
                    profile,
                    self.sim_engage_after,
                    haptic::SimFaults {
                        estop_after_s: self.sim_estop_after,
                        unplug_after_s: self.sim_unplug_after,
                    },
                )))
            }
        }
    }
}

/// A VerseGrip button, by the Inverse Service's name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
#[cfg_attr(not(feature = "inverse3"), allow(dead_code))]
enum GripButtonArg {
    A,
    B,
    C,
}

impl DeviceArgs {
    #[cfg(feature = "inverse3")]
    fn open_inverse3(&self) -> Result<Box<dyn haptic::Driver>> {
        use aerotouch_ground::inverse3::{GripButton, Inverse3, Inverse3Options};
        let button = |b: GripButtonArg| match b {
            GripButtonArg::A => GripButton::A,
            GripButtonArg::B => GripButton::B,
            GripButtonArg::C => GripButton::C,
        };
        eprintln!(
            "aerotouch-ground: connecting to the Inverse Service at {}",
            self.inverse3_url
        );
        let dev = Inverse3::connect(Inverse3Options {
            url: self.inverse3_url.clone(),
            device_id: self.inverse3_id.clone(),
            engage: button(self.inverse3_engage),
            estop: button(self.inverse3_estop),
            max_force_n: self.inverse3_max_force,
            ..Inverse3Options::default()
        })?;
        Ok(Box::new(dev))
    }

    #[cfg(not(feature = "inverse3"))]
    fn open_inverse3(&self) -> Result<Box<dyn haptic::Driver>> {
        bail!("this build has no Inverse3 backend: build aerotouch-ground with its feature `inverse3` (on by default)")
    }

    #[cfg(feature = "gamepad")]
    fn open_gamepad(&self, mapping: &aerotouch_haptic::MappingConfig) -> Result<Box<dyn haptic::Driver>> {
        use aerotouch_ground::gamepad::{Gamepad, Gilrs, PadSource};
        let pad = Gilrs::open(self.gamepad.as_deref()).context("--device gamepad")?;
        eprintln!(
            "aerotouch-ground: gamepad {:?}: hold RB and pull RT for f_d; B is E-STOP",
            pad.name()
        );
        Ok(Box::new(Gamepad::new(Box::new(pad), mapping)))
    }

    #[cfg(not(feature = "gamepad"))]
    fn open_gamepad(&self, _mapping: &aerotouch_haptic::MappingConfig) -> Result<Box<dyn haptic::Driver>> {
        bail!("this build has no gamepad backend: build aerotouch-ground with its feature `gamepad` (on by default)")
    }
}

#[derive(Debug, clap::Args)]
struct HapticArgs {
    #[command(flatten)]
    link: LinkArgs,
    #[command(flatten)]
    device: DeviceArgs,
    #[command(flatten)]
    plan: PlanArgs,
    /// Write the run as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Seconds to wait for the vehicle to be ready.
    #[arg(long, default_value_t = 60.0)]
    ready_timeout: f64,
    /// Take command of a vehicle another ground commands (its command lease).
    #[arg(long)]
    take_over: bool,
    #[command(flatten)]
    surfaces: SurfaceArgs,
}

#[derive(Debug, clap::Args)]
struct StationArgs {
    #[command(flatten)]
    link: LinkArgs,
    #[command(flatten)]
    plan: PlanArgs,
    #[command(flatten)]
    surfaces: SurfaceArgs,
}

#[derive(Debug, clap::Args)]
struct ProfileArgs {
    #[command(subcommand)]
    kind: Kind,
    /// λ1 of the filter that will track it (Theorem 1 needs ḟ_d + λ1·f_d > 0).
    #[arg(long, default_value_t = 60.0, global = true)]
    lambda1: f64,
    /// The agent's force limit, N.
    #[arg(long, default_value_t = 8.0, global = true)]
    max_force: f64,
    /// Write t, f, ḟ, f̈, f⃛, f⁗, z_f,d as CSV to this file.
    #[arg(long, global = true)]
    csv: Option<PathBuf>,
    /// Sample rate of the CSV, Hz.
    #[arg(long, default_value_t = 100.0, global = true)]
    rate: f64,
}

/// The raised cosine both paper profiles are made of.
#[derive(Debug, clap::Args)]
struct Wave {
    #[arg(long, default_value_t = defaults::MEAN_N)]
    mean: f64,
    #[arg(long, default_value_t = defaults::AMPLITUDE_N)]
    amplitude: f64,
    #[arg(long, default_value_t = defaults::PERIOD_S)]
    period: f64,
}

#[derive(Debug, Subcommand)]
enum Kind {
    /// The paper's f_sine: mean − amplitude·cos(2π t / period).
    Sine {
        #[command(flatten)]
        wave: Wave,
        #[arg(long, default_value_t = defaults::DURATION_S)]
        duration: f64,
    },
    /// The paper's smoothed trapezoid, made C⁴ by degree-9 blends of `blend` seconds.
    Trapezoid {
        #[command(flatten)]
        wave: Wave,
        #[arg(long, default_value_t = defaults::HOLD_S)]
        hold: f64,
        #[arg(long, default_value_t = defaults::BLEND_S)]
        blend: f64,
    },
    /// A constant force.
    Constant {
        #[arg(long)]
        force: f64,
        #[arg(long)]
        duration: f64,
    },
    /// A C⁴ ramp from one force to another.
    Ramp {
        #[arg(long)]
        from: f64,
        #[arg(long)]
        to: f64,
        #[arg(long)]
        ramp: f64,
        #[arg(long)]
        duration: f64,
    },
}

fn profile_of(kind: &Kind) -> ForceProfile {
    match *kind {
        Kind::Sine { ref wave, duration } => ForceProfile::Sine {
            mean_n: wave.mean,
            amplitude_n: wave.amplitude,
            period_s: wave.period,
            duration_s: duration,
        },
        Kind::Trapezoid { ref wave, hold, blend } => ForceProfile::Trapezoid {
            mean_n: wave.mean,
            amplitude_n: wave.amplitude,
            period_s: wave.period,
            hold_s: hold,
            blend_s: blend,
        },
        Kind::Constant { force, duration } => ForceProfile::Constant {
            force_n: force,
            duration_s: duration,
        },
        Kind::Ramp {
            from,
            to,
            ramp,
            duration,
        } => ForceProfile::Ramp {
            from_n: from,
            to_n: to,
            ramp_s: ramp,
            duration_s: duration,
        },
    }
}

fn profile_command(args: &ProfileArgs) -> Result<i32> {
    let profile = profile_of(&args.kind);
    let summary = match aerotouch_ground::check(&profile, args.max_force, args.lambda1) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("rejected: {e}");
            return Ok(1);
        }
    };
    println!("profile: {profile:?}");
    println!(
        "ok: {:.2} s, f_d in [{:.3}, {:.3}] N, max |ḟ| {:.3} N/s, |f̈| {:.3}, |f⃛| {:.3}, |f⁗| {:.3}; min z_f,d {:.3} (λ1 = {})",
        summary.duration_s,
        summary.min_n,
        summary.max_n,
        summary.max_abs_derivative[0],
        summary.max_abs_derivative[1],
        summary.max_abs_derivative[2],
        summary.max_abs_derivative[3],
        summary.min_z_fd,
        args.lambda1
    );
    if let Some(path) = &args.csv {
        anyhow::ensure!(
            args.rate > 0.0 && args.rate <= 10_000.0,
            "--rate must be in (0, 10000] Hz, got {}",
            args.rate
        );
        let mut out = std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        );
        writeln!(out, "t_s,f_n,df_nps,d2f,d3f,d4f,z_fd")?;
        for r in aerotouch_ground::samples(&profile, args.rate, args.lambda1) {
            writeln!(
                out,
                "{:.4},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}",
                r[0], r[1], r[2], r[3], r[4], r[5], r[6]
            )?;
        }
        out.flush()?;
        println!("samples in {}", path.display());
    }
    Ok(0)
}

/// The JSON report, with the lockstep runner's keys, plus the live link's figures.
#[derive(Debug, serde::Serialize)]
struct Report {
    scenario: String,
    seed: u64,
    sim_s: f64,
    wall_s: f64,
    runs: Vec<FlightRun>,
    /// CPU use of each process during the tracking flight, % of one core.
    cpu_percent: BTreeMap<String, f64>,
}

fn fly_options(plan: &PlanArgs, ready_timeout: f64, take_over: bool) -> Result<FlyOptions> {
    let p = plan.plan()?;
    let window_s = plan.window(&p)?;
    Ok(FlyOptions {
        plan: p,
        window_s,
        ready_timeout: Duration::from_secs_f64(ready_timeout),
        contact_timeout: Duration::from_secs(90),
        progress_every_s: 5.0,
        take_over,
        common_start: None,
    })
}

fn print_run(run: &FlightRun) {
    let m = |m: &Option<aerotouch_proto::metrics::Metrics>| {
        m.map_or("-".to_string(), |m| {
            format!(
                "M {:.3}  μ {:.3}  σ {:.3}  lost {:.2} s",
                m.max_abs_error_n, m.mean_abs_error_n, m.std_abs_error_n, m.contact_lost_s
            )
        })
    };
    println!("vehicle {}: outcome: {}", run.label, run.outcome);
    println!("measured force: {}", m(&run.metrics));
    println!("true force:     {}", m(&run.metrics_true));
    let l = |v: Option<[f64; 2]>| v.map_or("-".to_string(), |v| format!("{:.2} / {:.2} ms", v[0], v[1]));
    println!("f_d latency ground → agent p50/p99: {}", l(run.latency.f_d_ms));
    println!(
        "camera frame → setpoint p50/p99:    {}",
        l(run.latency.frame_to_setpoint_ms)
    );
    println!(
        "capture → setpoint p50/p99:         {}",
        l(run.latency.capture_to_setpoint_ms)
    );
}

fn write_report(path: &Option<PathBuf>, report: &Report) -> Result<()> {
    if let Some(path) = path {
        let text = serde_json::to_string_pretty(report)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        eprintln!("aerotouch-ground: metrics in {}", path.display());
    }
    Ok(())
}

fn keys_command(command: &KeysCommand) -> Result<i32> {
    use aerotouch_ground::keys;
    let (args, init) = match command {
        KeysCommand::Init(a) => (a, true),
        KeysCommand::Add(a) => (a, false),
    };
    let req = keys::Request {
        vehicles: args
            .vehicles
            .iter()
            .map(|v| VehicleId::new(v))
            .collect::<Result<_, _>>()?,
        ground: if init { !args.no_ground } else { args.ground },
        hosts: args.hosts.clone(),
        days: args.days,
    };
    if init && args.ground {
        bail!("keys init always makes the ground's certificate (--no-ground leaves it out)");
    }
    if !init && args.no_ground {
        bail!("keys add makes the ground's certificate only with --ground");
    }
    let made = if init {
        keys::init(&args.dir, &req)?
    } else {
        if req.vehicles.is_empty() && !req.ground {
            bail!("nothing to add: give --vehicle NAME or --ground");
        }
        keys::add(&args.dir, &req)?
    };
    for path in &made {
        println!("{}", path.display());
    }
    eprintln!(
        "aerotouch-ground: {} files in {}; keep ca.key off the vehicles (a vehicle needs ca.pem, vehicle-NAME.* and sim-NAME.*)",
        made.len(),
        args.dir.display()
    );
    Ok(0)
}

/// The demo's vehicles' names: `--vehicle`, or with `--vehicles N` (N > 1) `NAME-1` …
/// `NAME-N`.
fn demo_vehicles(name: &str, n: usize) -> Result<Vec<String>> {
    match n {
        0 => bail!("--vehicles 0: at least one"),
        1 => Ok(vec![name.to_string()]),
        n => (1..=n)
            .map(|i| {
                let v = format!("{name}-{i}");
                VehicleId::new(&v).map(|_| v).map_err(Into::into)
            })
            .collect(),
    }
}

fn demo_command(args: &DemoArgs) -> Result<i32> {
    let stop = aerotouch_link::stop_on_signal()?;
    let opts = fly_options(&args.plan, 60.0, false)?;
    let names = demo_vehicles(&args.vehicle, args.vehicles)?;
    let port = if args.zenoh_port == 0 {
        demo::free_udp_port()?
    } else {
        args.zenoh_port
    };
    let listen = format!("quic/127.0.0.1:{port}");
    let started = Instant::now();
    // Certificates for this run (`aerotouch-ground keys init`, as a user makes them), one
    // CA and each vehicle's own: the links are mutual TLS and both routers enforce their
    // access control, on loopback too.
    let key_dir = args.logs.join("keys");
    demo::fresh_keys(&key_dir, &names)?;
    // The ground first: its router is what the vehicles connect to.
    let link = LinkArgs {
        vehicles: names.clone(),
        all: false,
        role: aerotouch_link::Role::Router,
        listen: listen.clone(),
        connect: Vec::new(),
        security: aerotouch_link::SecurityArgs {
            keys: Some(key_dir.clone()),
            ..Default::default()
        },
        stream_hz: aerotouch_ground::station::STREAM_HZ,
        lease_ms: aerotouch_link::DEFAULT_LEASE_MS,
    };
    let (fleet, stations) = link
        .open(&stop)
        .with_context(|| format!("is port {port} in use? try --zenoh-port 0"))?;
    let surfaces = args.surfaces.start(&stations, &args.plan)?;
    let mut vehicles = Vec::new();
    for name in &names {
        let ports = demo::VehiclePorts {
            ground_endpoint: listen.clone(),
            key_dir: key_dir.clone(),
            onboard_port: demo::free_udp_port()?,
            mavlink_port: demo::free_udp_port()?,
        };
        // One vehicle's logs where they always were; several: a directory each.
        let logs = if names.len() == 1 {
            args.logs.clone()
        } else {
            args.logs.join(name)
        };
        eprintln!(
            "aerotouch-ground: ground router on {listen}; starting vehicle {name}: the agent (router on :{}) and the simulated vehicle (flight controller on udp :{}); logs in {}",
            ports.onboard_port,
            ports.mavlink_port,
            logs.display()
        );
        vehicles.push(Vehicle::spawn(
            name,
            &args.scenario,
            &ports,
            &logs,
            args.verbose,
            args.agent_config.as_deref(),
        )?);
    }
    if args.haptic {
        let result = match vehicles.first_mut() {
            Some(v) => {
                let task = HapticTask {
                    device: &args.device,
                    plan: &args.plan,
                    json: &args.json,
                    ready_timeout: 60.0,
                    take_over: false,
                };
                haptic_task(&stations, &task, &stop, &mut || v.check())
            }
            None => Err(anyhow::anyhow!("no vehicle")),
        };
        for v in &mut vehicles {
            v.stop(Duration::from_secs(5));
        }
        drop(surfaces);
        return result;
    }
    if !args.headless {
        let result = interactive_loop(&fleet, &stations, &mut vehicles, &args.plan, &stop);
        for v in &mut vehicles {
            v.stop(Duration::from_secs(5));
        }
        drop(surfaces);
        return result.map(|()| 0);
    }
    // CPU over the flight, each process.
    let cpu = |vehicles: &[Vehicle]| -> Vec<(String, f64)> {
        let mut all = Vec::new();
        for (name, v) in names.iter().zip(vehicles) {
            for (process, t) in v.cpu_s() {
                all.push((
                    if names.len() == 1 {
                        process.to_string()
                    } else {
                        format!("{name}/{process}")
                    },
                    t,
                ));
            }
        }
        all
    };
    let cpu_before = (cpu(&vehicles), demo::cpu_time_s(std::process::id()));
    let flight_start = Instant::now();
    let result = match &stations[..] {
        [one] => {
            let v = vehicles.first_mut().context("no vehicle")?;
            fly::fly(one, &opts, &stop, &mut || v.check()).map(|r| vec![r])
        }
        several => Ok(fly::fly_fleet(several, &opts, &stop)),
    };
    let flight_s = flight_start.elapsed().as_secs_f64();
    let cpu_after = (cpu(&vehicles), demo::cpu_time_s(std::process::id()));
    let runs = match result {
        Ok(runs) => runs,
        Err(e) => {
            for v in &mut vehicles {
                v.stop(Duration::from_secs(5));
            }
            return Err(e);
        }
    };
    let mut cpu_percent = BTreeMap::new();
    for ((name, before), (_, after)) in cpu_before.0.iter().zip(&cpu_after.0) {
        cpu_percent.insert(name.clone(), 100.0 * (after - before) / flight_s);
    }
    if let (Some(a), Some(b)) = (cpu_before.1, cpu_after.1) {
        cpu_percent.insert("ground".into(), 100.0 * (b - a) / flight_s);
    }
    for v in &mut vehicles {
        v.stop(Duration::from_secs(5));
    }
    drop(surfaces);
    for run in &runs {
        print_run(run);
    }
    let cpu: Vec<String> = cpu_percent.iter().map(|(k, v)| format!("{k} {v:.0} %")).collect();
    println!("CPU (of one core) during the flight: {}", cpu.join(", "));
    let ok = runs.iter().all(|r| r.outcome == "ok");
    let report = Report {
        scenario: format!("demo:{}", args.scenario),
        seed: 1,
        sim_s: flight_s,
        wall_s: started.elapsed().as_secs_f64(),
        runs,
        cpu_percent,
    };
    write_report(&args.json, &report)?;
    Ok(if ok { 0 } else { 1 })
}

fn fly_command(args: &FlyArgs) -> Result<i32> {
    let stop = aerotouch_link::stop_on_signal()?;
    let opts = fly_options(&args.plan, args.ready_timeout, args.take_over)?;
    let started = Instant::now();
    let (_fleet, stations) = args.link.open(&stop)?;
    let surfaces = args.surfaces.start(&stations, &args.plan)?;
    let cpu_before = demo::cpu_time_s(std::process::id());
    let flight_start = Instant::now();
    // One vehicle: its errors are the command's; several: each flies on, its error its
    // run's outcome.
    let runs = match &stations[..] {
        [one] => vec![fly::fly(one, &opts, &stop, &mut || Ok(()))?],
        several => fly::fly_fleet(several, &opts, &stop),
    };
    // This station's own CPU over the flight, % of one core.
    let mut cpu_percent = BTreeMap::new();
    if let (Some(a), Some(b)) = (cpu_before, demo::cpu_time_s(std::process::id())) {
        cpu_percent.insert(
            "ground".to_string(),
            100.0 * (b - a) / flight_start.elapsed().as_secs_f64(),
        );
    }
    drop(surfaces);
    for run in &runs {
        print_run(run);
    }
    let ok = runs.iter().all(|r| r.outcome == "ok");
    let names: Vec<&str> = runs.iter().map(|r| r.label.as_str()).collect();
    write_report(
        &args.json,
        &Report {
            scenario: format!("fly:{}", names.join(",")),
            seed: 0,
            sim_s: started.elapsed().as_secs_f64(),
            wall_s: started.elapsed().as_secs_f64(),
            runs,
            cpu_percent,
        },
    )?;
    Ok(if ok { 0 } else { 1 })
}

/// The sim operator's intent: a profile (not a CSV table).
fn haptic_profile(plan: &PlanArgs) -> Result<ForceProfile> {
    match plan.plan()? {
        Plan::Profile(p) => Ok(p),
        Plan::Table { .. } => bail!("--device sim means a profile (sine, trapezoid, constant, ramp), not a csv table"),
    }
}

/// The haptic report: one run, with the lockstep runner's keys where they fit.
#[derive(Debug, serde::Serialize)]
struct HapticReport {
    scenario: String,
    wall_s: f64,
    runs: Vec<HapticRun>,
}

fn print_haptic(run: &HapticRun) {
    let m = |m: &Option<aerotouch_proto::metrics::Metrics>| {
        m.map_or("-".to_string(), |m| {
            format!(
                "M {:.3}  μ {:.3}  σ {:.3}  lost {:.2} s",
                m.max_abs_error_n, m.mean_abs_error_n, m.std_abs_error_n, m.contact_lost_s
            )
        })
    };
    let o = |v: Option<f64>, k: f64, unit: &str| v.map_or("-".to_string(), |v| format!("{:.3} {unit}", v * k));
    println!(
        "vehicle {} ({} device, passivity controller {}): outcome: {}{}",
        run.label,
        run.device,
        if run.passivity { "on" } else { "off" },
        run.outcome,
        if run.outcome == run.ended_by || run.outcome == "ok" {
            String::new()
        } else {
            format!(" (ended by {})", run.ended_by)
        }
    );
    println!("f_d vs measured force:  {}", m(&run.metrics));
    println!("f_d vs true force:      {}", m(&run.metrics_true));
    println!("intent vs true force:   {}", m(&run.intent_metrics_true));
    println!(
        "reflected − true force rms {}; handle speed rms {}, max {}",
        o(run.reflected_error_rms_n, 1.0, "N"),
        o(run.speed_rms_mps, 1e3, "mm/s"),
        o(run.speed_max_mps, 1e3, "mm/s")
    );
    println!(
        "energy: W min {:.1} mJ (end {:.1}), dissipated {:.1} mJ; {} device samples, {} late",
        run.status.min_observed_j * 1e3,
        run.status.observed_j * 1e3,
        run.status.dissipated_j * 1e3,
        run.status.samples,
        run.status.late_samples
    );
    let r = &run.received;
    let kbps = |bytes: u64| bytes as f64 / 1e3 / run.received_over_s.max(1e-9);
    println!(
        "from the vehicle: {:.1} kB/s over {:.0} s (state {:.1}, truth {:.1}, features {:.1}, contact {:.1}, image {:.1} kB/s)",
        kbps(r.total_bytes()),
        run.received_over_s,
        kbps(r.state.bytes),
        kbps(r.truth.bytes),
        kbps(r.features.bytes),
        kbps(r.contact.bytes),
        kbps(r.image.bytes)
    );
}

/// What one haptic task is flown with.
struct HapticTask<'a> {
    device: &'a DeviceArgs,
    plan: &'a PlanArgs,
    json: &'a Option<PathBuf>,
    ready_timeout: f64,
    take_over: bool,
}

/// Flies one haptic task on the one vehicle of `stations`; prints it and writes what was
/// asked for. Exit code 0 when it went to its end.
fn haptic_task(
    stations: &[Arc<Station>],
    task: &HapticTask,
    stop: &AtomicBool,
    health: &mut dyn FnMut() -> Result<()>,
) -> Result<i32> {
    let HapticTask {
        device,
        plan,
        json,
        ready_timeout,
        take_over,
    } = *task;
    let [station] = stations else {
        bail!(
            "a haptic device drives one vehicle, here {}: give one --vehicle (demo: --vehicles 1)",
            stations.len()
        );
    };
    let profile = haptic_profile(plan)?;
    let window = plan.window(&Plan::Profile(profile.clone()))?;
    let opts = device.options(plan, window, ready_timeout, take_over)?;
    let driver = device.open(&opts, &profile)?;
    let started = Instant::now();
    let (run, rows) = haptic::fly_haptic(station, driver, &opts, stop, health)?;
    print_haptic(&run);
    if let Some(path) = &device.rows {
        std::fs::write(path, haptic::rows_csv(&rows)).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("aerotouch-ground: the device loop's rows in {}", path.display());
    }
    let ok = run.outcome == "ok";
    if let Some(path) = json {
        let report = HapticReport {
            scenario: format!("haptic:{}", run.label),
            wall_s: started.elapsed().as_secs_f64(),
            runs: vec![run],
        };
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        eprintln!("aerotouch-ground: metrics in {}", path.display());
    }
    Ok(if ok { 0 } else { 1 })
}

fn haptic_command(args: &HapticArgs) -> Result<i32> {
    let stop = aerotouch_link::stop_on_signal()?;
    // Checked before anything connects.
    let profile = haptic_profile(&args.plan)?;
    args.device.options(
        &args.plan,
        args.plan.window(&Plan::Profile(profile))?,
        args.ready_timeout,
        args.take_over,
    )?;
    let (_fleet, stations) = args.link.open(&stop)?;
    let _surfaces = args.surfaces.start(&stations, &args.plan)?;
    let task = HapticTask {
        device: &args.device,
        plan: &args.plan,
        json: &args.json,
        ready_timeout: args.ready_timeout,
        take_over: args.take_over,
    };
    haptic_task(&stations, &task, &stop, &mut || Ok(()))
}

fn station_command(args: &StationArgs) -> Result<i32> {
    let stop = aerotouch_link::stop_on_signal()?;
    let (fleet, stations) = args.link.open(&stop)?;
    let _surfaces = args.surfaces.start(&stations, &args.plan)?;
    interactive_loop(&fleet, &stations, &mut [], &args.plan, &stop)?;
    Ok(0)
}

const HELP: &str = "commands (to every vehicle, or to one: VEHICLE COMMAND): align | approach | retreat | hold | f <newtons> (live f_d, shaped) | profile (stream --profile from now) | stop (ramp down, detach) | take-over (command a vehicle another ground commands) | status | vehicles (those up) | quit";

/// The terminal station: a status line per vehicle every 2 s; commands on stdin (`help`),
/// each to every vehicle of the station or, after a vehicle's name, to that one.
fn interactive_loop(
    fleet: &Fleet,
    stations: &[Arc<Station>],
    vehicles: &mut [Vehicle],
    plan: &PlanArgs,
    stop: &AtomicBool,
) -> Result<()> {
    eprintln!("aerotouch-ground: {HELP}; Ctrl-C quits");
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::Builder::new().name("stdin".into()).spawn(move || {
        for line in std::io::stdin().lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                break;
            }
        }
    })?;
    let several = stations.len() > 1;
    let mut last_status = Instant::now();
    // Who commanded each vehicle at the last look: a takeover from this station is said.
    let mut holders: Vec<Option<String>> = vec![None; stations.len()];
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(20));
        for v in vehicles.iter_mut() {
            v.check()?;
        }
        while let Ok(line) = rx.try_recv() {
            let words: Vec<&str> = line.split_whitespace().collect();
            let (targets, words): (Vec<&Arc<Station>>, &[&str]) = match words.split_first() {
                Some((first, rest)) if stations.iter().any(|s| s.keys.vehicle().as_str() == *first) => (
                    stations
                        .iter()
                        .filter(|s| s.keys.vehicle().as_str() == *first)
                        .collect(),
                    rest,
                ),
                _ => (stations.iter().collect(), &words[..]),
            };
            match words {
                ["quit"] | ["exit"] => return Ok(()),
                ["status"] => {
                    last_status = Instant::now() - Duration::from_secs(10);
                    continue;
                }
                ["vehicles"] => {
                    let up: Vec<String> = fleet.up().iter().map(ToString::to_string).collect();
                    eprintln!(
                        "aerotouch-ground: vehicles up: {}",
                        if up.is_empty() {
                            "none".to_string()
                        } else {
                            up.join(", ")
                        }
                    );
                    continue;
                }
                [] => continue,
                _ => {}
            }
            for station in targets {
                let name = station.keys.vehicle();
                let result = command_one(station, words, plan);
                if let Err(e) = result {
                    if several {
                        eprintln!("aerotouch-ground: {name}: {e:#}");
                    } else {
                        eprintln!("aerotouch-ground: {e:#}");
                    }
                }
            }
        }
        for (station, last) in stations.iter().zip(holders.iter_mut()) {
            let now = station.lease_holder();
            if *last == Some(station.identity.clone()) && now.as_ref().is_some_and(|h| *h != station.identity) {
                eprintln!(
                    "aerotouch-ground: {} took command of vehicle {} over",
                    now.as_deref().unwrap_or_default(),
                    station.keys.vehicle()
                );
            }
            *last = now;
        }
        if last_status.elapsed() >= Duration::from_secs(2) {
            last_status = Instant::now();
            for station in stations {
                let prefix = if several {
                    format!("{:<10} ", station.keys.vehicle().as_str())
                } else {
                    String::new()
                };
                match station.latest() {
                    Some(s) => eprintln!(
                        "{prefix}{:<8} f {:5.2} N  f_d {:5.2} N  s_z {}  contact {}  features {}  fc {}  {}frames {} lost {}  refused {} rejected {}  command {}",
                        s.control.mode.as_str(),
                        s.control.force_n,
                        s.control.f_d_n,
                        s.control.s_z.map_or("  -  ".into(), |z| format!("{z:.3}")),
                        if s.control.in_contact { "yes" } else { "no" },
                        if s.control.features_fresh { "ok" } else { "none" },
                        if s.link.fc_armed && s.link.fc_offboard { "offboard" } else { "not ready" },
                        s.safing.map_or(String::new(), |w| format!("SAFING ({})  ", w.as_str())),
                        s.counters.frames,
                        s.counters.frames_lost,
                        s.counters.commands_rejected,
                        s.counters.messages_rejected,
                        match &s.lease.holder {
                            Some(h) if *h == station.identity => "this station".to_string(),
                            Some(h) => h.clone(),
                            None => "free".to_string(),
                        },
                    ),
                    None => eprintln!(
                        "{prefix}no telemetry from vehicle {} yet (agent {})",
                        station.keys.vehicle(),
                        if station.onboard_alive() { "connected" } else { "not connected" }
                    ),
                }
            }
        }
    }
    Ok(())
}

/// One terminal command to one vehicle.
fn command_one(station: &Station, words: &[&str], plan: &PlanArgs) -> Result<()> {
    // Another ground commands it: a stop (`stop`, `hold`, `retreat`) is taken from any
    // live ground; `align` and `approach` are sent and the agent refuses them (and counts
    // them, naming the holder in its telemetry); f_d is never streamed into a refusal.
    if let Some(holder) = station.commanded_by_other() {
        let v = station.keys.vehicle();
        match words {
            ["align" | "approach"] => eprintln!(
                "aerotouch-ground: vehicle {v} is commanded by {holder} (its command lease): the agent will refuse this; `take-over` to take command"
            ),
            ["stop" | "hold" | "retreat"] => eprintln!(
                "aerotouch-ground: vehicle {v} is commanded by {holder}: sent as a stop, which the agent takes from any operator"
            ),
            ["f" | "profile", ..] => bail!(
                "vehicle {v} is commanded by {holder} (its command lease): `take-over` to take command"
            ),
            _ => {}
        }
    }
    let latched = station.agent_latched();
    match words {
        ["align"] => station.mode(ModeCommand::Align),
        ["approach"] => station.mode(ModeCommand::Approach),
        ["retreat"] => station.mode(ModeCommand::Retreat),
        ["hold"] => station.mode(ModeCommand::Hold),
        ["stop"] => {
            station.stop_force();
            Ok(())
        }
        // The agent would ignore f_d now: say so rather than stream it.
        ["f" | "profile", ..] if latched.is_some() => bail!("{}", latched.unwrap_or_default()),
        ["f", value] => match value.parse::<f64>() {
            Ok(f) => match station.live_target(f, plan.tau, plan.lambda1, plan.max_force) {
                Ok(true) => Ok(()),
                Ok(false) => bail!("f_d {f} N: must be in [0, {}] N", plan.max_force),
                Err(e) => Err(e),
            },
            Err(_) => bail!("f <newtons>: `{value}` is not a number"),
        },
        ["profile"] => plan
            .plan()
            .map(|p| station.set_source(p.source(aerotouch_link::unix_now_s()))),
        ["take-over"] => station.take_over(),
        _ => {
            eprintln!("{HELP}");
            Ok(())
        }
    }
}

fn main() {
    let cli = Cli::parse();
    aerotouch_link::logging::init(aerotouch_link::logging::LogFormat::json(cli.log_json));
    let result = match &cli.command {
        Command::Profile(args) => profile_command(args),
        Command::Demo(args) => demo_command(args),
        Command::Fly(args) => fly_command(args),
        Command::Station(args) => station_command(args),
        Command::Haptic(args) => haptic_command(args),
        Command::Keys(command) => keys_command(command),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}
