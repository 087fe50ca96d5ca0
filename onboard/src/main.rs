//! `aerotouch-onboard`: the vehicle agent's command line: `run` (the agent), `config`
//! (its configuration with every default), `features` (the feature extractor on a
//! directory of images).

use aerotouch_link::LinkConfig;
use aerotouch_model::camera::CameraIntrinsics;
use aerotouch_onboard::agent::{AgentConfig, AgentLinks};
use aerotouch_proto::keys::{Keys, VehicleId};
use aerotouch_vision::board::{BoardKind, BoardSpec};
use aerotouch_vision::source::{FrameSource, ImageDir, SourceError};
use aerotouch_vision::{Extraction, Extractor, LossReason, VisionConfig};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(name = "aerotouch-onboard", version, about = "The aerotouch vehicle agent")]
struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Log events as JSON lines on stderr (one object per event); `RUST_LOG` filters them.
    #[arg(long, global = true)]
    log_json: bool,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the agent: camera → features → control loop → flight controller, commanded
    /// from the ground over Zenoh.
    Run(Box<RunArgs>),
    /// Print the agent's configuration (TOML, every key with its default, or FILE merged).
    Config {
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Run the feature extractor on every image file in a directory (sorted by name).
    Features(FeaturesArgs),
    /// Make a MAVLink 2 signing key: 32 random bytes as 64 hex digits in a new file (mode
    /// 0600), for `run --fc-key` and the flight controller (PX4 takes it by SETUP_SIGNING).
    MavlinkKey {
        /// The file to create (an existing one is not overwritten).
        file: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
struct RunArgs {
    /// The Zenoh link's lease, ms: the ground silent this long is gone (a `ground_lost`
    /// trip). Longer for a long, lossy link, whose one reliable stream can stall past a
    /// second behind its retransmissions (docs/fleet.md, "A long, lossy link").
    #[arg(long, default_value_t = aerotouch_link::DEFAULT_LEASE_MS, value_parser = clap::value_parser!(u64).range(500..=10_000))]
    lease_ms: u64,
    /// The vehicle's name: its keys are under aerotouch/<vehicle>/.
    #[arg(long, default_value = "demo")]
    vehicle: String,
    /// The ground station's Zenoh router: HOST:PORT takes tls/ with --keys, tcp/ without;
    /// or give tls/… or tcp/….
    #[arg(long, default_value = "127.0.0.1:7447")]
    connect: String,
    /// The Zenoh role: router (the vehicle's own, which the simulator or the drivers
    /// connect to), peer or client.
    #[arg(long, default_value = "router")]
    role: aerotouch_link::Role,
    /// Where the vehicle's router listens (router or peer role).
    #[arg(long, default_value = "127.0.0.1:7448")]
    listen: String,
    /// Zenoh security: the agent presents the `vehicle-<name>` certificate, and its router
    /// lets through only the ground's commands and the simulator's sensors.
    #[command(flatten)]
    security: aerotouch_link::SecurityArgs,
    /// The flight controller's MAVLink UDP address (PX4 SITL's onboard port is 14580).
    #[arg(long, default_value = "127.0.0.1:14580")]
    fc: std::net::SocketAddr,
    /// The local MAVLink address (port 0: any free port). Default: the address of the
    /// interface that routes to the flight controller (127.0.0.1 for a local one).
    #[arg(long)]
    fc_bind: Option<std::net::SocketAddr>,
    /// The MAVLink 2 signing key shared with the flight controller (a file of 64 hex
    /// digits, mode 0600; `aerotouch-onboard mavlink-key FILE` makes one). Every frame is
    /// then signed, and unsigned, forged or replayed frames are dropped and counted.
    #[arg(long, value_name = "FILE")]
    fc_key: Option<PathBuf>,
    /// This link's id in the signatures (one per physical link to the flight controller).
    #[arg(long, default_value_t = 1)]
    fc_link_id: u8,
    /// The agent's configuration (TOML; `aerotouch-onboard config` prints every key).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Seconds between status lines on stderr (0: none).
    #[arg(long, default_value_t = 5.0)]
    status_every: f64,
    /// Stop when standard input closes (how `aerotouch-ground demo` stops its children).
    #[arg(long)]
    exit_on_stdin_close: bool,
}

fn load_config(path: Option<&PathBuf>) -> Result<AgentConfig> {
    let cfg = match path {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            toml::from_str::<AgentConfig>(&text).with_context(|| format!("{}", path.display()))?
        }
        None => AgentConfig::default(),
    };
    cfg.validate().map_err(|e| anyhow::anyhow!("configuration: {e}"))?;
    Ok(cfg)
}

fn run(args: &RunArgs) -> Result<i32> {
    let cfg = load_config(args.config.as_ref())?;
    let vehicle = VehicleId::new(&args.vehicle)?;
    let mut zenoh = LinkConfig::client(&args.security.endpoint(&args.connect));
    zenoh.role = args.role;
    zenoh.lease_ms = args.lease_ms;
    if args.role != aerotouch_link::Role::Client {
        zenoh.listen = vec![args.security.endpoint(&args.listen)];
    }
    let acl = (args.role == aerotouch_link::Role::Router).then(|| {
        aerotouch_link::security::access_control(
            aerotouch_link::security::RouterKind::Vehicle,
            std::slice::from_ref(&vehicle),
        )
    });
    zenoh.security = args
        .security
        .security(aerotouch_link::Principal::Vehicle(vehicle.clone()), acl)?;
    let stop = aerotouch_link::stop_on_signal()?;
    if args.exit_on_stdin_close {
        aerotouch_link::stop_when_stdin_closes(stop.clone())?;
    }
    aerotouch_onboard::agent::run(
        cfg,
        AgentLinks {
            keys: Keys::new(vehicle),
            zenoh,
            fc_peer: args.fc,
            fc_bind: match args.fc_bind {
                Some(a) => a,
                None => aerotouch_onboard::agent::mavlink_udp::bind_towards(args.fc)?,
            },
            fc_key: args
                .fc_key
                .as_deref()
                .map(aerotouch_fc::SigningKey::load)
                .transpose()
                .map_err(|e| anyhow::anyhow!(e))?,
            fc_link_id: args.fc_link_id,
            status_every_s: args.status_every,
        },
        // No drivers for real devices yet: the simulator's, over Zenoh.
        &aerotouch_onboard::agent::devices::SimDevices::new(),
        stop,
    )?;
    Ok(0)
}

#[derive(Debug, clap::Args)]
struct FeaturesArgs {
    /// The directory of images (PNG, JPEG, BMP, TIFF, PGM).
    #[arg(long)]
    images: PathBuf,
    /// One JSON object per image on stdout instead of a table.
    #[arg(long)]
    json: bool,
    /// The board to look for (overrides the config file's).
    #[arg(long, value_enum)]
    board: Option<BoardArg>,
    /// A TOML file with any of the tables [board], [camera] (intrinsics) and [vision]
    /// (thresholds), with the keys of a scenario's world.board, world.camera.intrinsics
    /// and controller.vision.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Treat the files as a video: track from one image to the next (default: search
    /// every image on its own).
    #[arg(long)]
    track: bool,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
enum BoardArg {
    Markers,
    Grid,
    Aruco,
}

#[derive(Debug, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct FeaturesConfig {
    board: BoardSpec,
    camera: Option<CameraIntrinsics>,
    vision: VisionConfig,
}

/// The contract line (docs/design.md): one per image.
#[derive(Debug, Serialize)]
struct Line {
    file: String,
    points_px: Option<[[f64; 2]; 4]>,
    reason: Option<String>,
}

/// Intrinsics for an image of this size when none are configured: the default camera's
/// field of view, centred, without distortion.
fn assumed_intrinsics(width_px: u32, height_px: u32) -> CameraIntrinsics {
    let d = CameraIntrinsics::default();
    let f = d.fx_px * f64::from(width_px) / f64::from(d.width_px);
    CameraIntrinsics {
        width_px,
        height_px,
        fx_px: f,
        fy_px: f,
        cx_px: 0.5 * f64::from(width_px - 1),
        cy_px: 0.5 * f64::from(height_px - 1),
        k1: 0.0,
        k2: 0.0,
        p1: 0.0,
        p2: 0.0,
    }
}

fn features(args: &FeaturesArgs) -> Result<i32> {
    let mut cfg = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
            toml::from_str::<FeaturesConfig>(&text).with_context(|| format!("{}", path.display()))?
        }
        None => FeaturesConfig::default(),
    };
    if let Some(b) = args.board {
        cfg.board.kind = match b {
            BoardArg::Markers => BoardKind::Markers,
            BoardArg::Grid => BoardKind::Grid,
            BoardArg::Aruco => BoardKind::Aruco,
        };
    }
    cfg.board.validate("board").map_err(|e| anyhow::anyhow!("{e}"))?;
    cfg.vision.validate("vision").map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut source = ImageDir::open(&args.images, 0.05)?;
    if source.is_empty() {
        bail!("no image files in {}", args.images.display());
    }
    if !args.json {
        eprintln!(
            "{}: looking for the {} board",
            source.describe(),
            cfg.board.kind.as_str()
        );
    }
    let mut extractor: Option<(CameraIntrinsics, Extractor)> = None;
    let (mut found, mut unreadable) = (0usize, 0usize);
    let mut losses: BTreeMap<&'static str, usize> = BTreeMap::new();
    let mut index = 0;
    let mut out = std::io::stdout().lock();
    loop {
        index += 1;
        let line = match source.next_frame() {
            Ok(None) => break,
            Err(SourceError::Frame { label, message }) => {
                unreadable += 1;
                Line {
                    file: label,
                    points_px: None,
                    reason: Some(format!("unreadable: {message}")),
                }
            }
            Err(e) => return Err(e.into()),
            Ok(Some(frame)) => {
                let (w, h) = (frame.image.width_px(), frame.image.height_px());
                // Configured intrinsics hold for every image (another size is reported);
                // assumed ones follow the image size.
                let intrinsics = cfg.camera.unwrap_or_else(|| assumed_intrinsics(w, h));
                if extractor.as_ref().is_none_or(|(k, _)| *k != intrinsics) {
                    extractor = Some((intrinsics, Extractor::new(cfg.vision, cfg.board, intrinsics)?));
                }
                let (_, ex) = extractor.as_mut().context("extractor")?;
                if !args.track {
                    ex.reset();
                }
                match ex.extract(&frame.image) {
                    Ok(Extraction::Found(d)) => {
                        found += 1;
                        Line {
                            file: frame.label,
                            points_px: Some(d.points_px.map(|p| [p.x, p.y])),
                            reason: None,
                        }
                    }
                    Ok(Extraction::Lost(reason)) => {
                        *losses.entry(reason.as_str()).or_default() += 1;
                        Line {
                            file: frame.label,
                            points_px: None,
                            reason: Some(reason.as_str().to_string()),
                        }
                    }
                    Err(e) => {
                        unreadable += 1;
                        Line {
                            file: frame.label,
                            points_px: None,
                            reason: Some(format!("unusable: {e}")),
                        }
                    }
                }
            }
        };
        let text = if args.json {
            serde_json::to_string(&line)?
        } else {
            let result = match (&line.points_px, &line.reason) {
                (Some(p), _) => p
                    .iter()
                    .map(|[x, y]| format!("({x:7.2}, {y:7.2})"))
                    .collect::<Vec<_>>()
                    .join(" "),
                (None, Some(r)) => match LossReason::ALL.iter().find(|l| l.as_str() == r) {
                    Some(l) => format!("lost: {l}"),
                    None => r.clone(),
                },
                (None, None) => String::new(),
            };
            format!("{:>4}  {:<32} {result}", index, line.file)
        };
        if let Err(e) = writeln!(out, "{text}") {
            // A closed pipe (`| head`) ends the listing; anything else is an error.
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                return Ok(0);
            }
            return Err(e.into());
        }
    }
    if !args.json {
        let total = source.len();
        let lost: Vec<String> = losses.iter().map(|(r, n)| format!("{r} {n}")).collect();
        eprintln!(
            "{total} images: {found} found, {} lost{}, {unreadable} unreadable",
            losses.values().sum::<usize>(),
            if lost.is_empty() {
                String::new()
            } else {
                format!(" ({})", lost.join(", "))
            }
        );
    }
    Ok(0)
}

fn main() {
    let cli = Cli::parse();
    aerotouch_link::logging::init(aerotouch_link::logging::LogFormat::json(cli.log_json));
    let result = match &cli.command {
        Command::Run(args) => run(args),
        Command::Config { config } => load_config(config.as_ref()).and_then(|c| {
            print!("{}", toml::to_string(&c)?);
            Ok(0)
        }),
        Command::Features(args) => features(args),
        Command::MavlinkKey { file } => aerotouch_fc::SigningKey::generate()
            .and_then(|k| k.save_new(file))
            .with_context(|| format!("writing the MAVLink key {}", file.display()))
            .map(|()| {
                println!("{}: a new MAVLink signing key (mode 0600)", file.display());
                0
            }),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}
