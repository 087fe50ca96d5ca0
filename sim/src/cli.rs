//! The `aerotouch-sim` command line.

use crate::progress::Progress;
use crate::report;
use crate::runner::{self, RunOptions, RunResult};
use crate::scenario::{self, ScenarioSet};
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

#[derive(Debug, Parser)]
#[command(
    name = "aerotouch-sim",
    version,
    about = "The aerotouch world and its deterministic lockstep scenario runner"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Log events as JSON lines on stderr (one object per event); `RUST_LOG` filters them.
    #[arg(long, global = true)]
    pub log_json: bool,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run a scenario in lockstep: progress on stderr, a table on stdout.
    Run(RunArgs),
    /// List the built-in scenarios.
    List,
    /// Print the reference scenario file: every key, its default and what it means.
    Defaults,
    /// Regenerate the results page (docs/results.md and its plots) from the built-in scenarios.
    Results(ResultsArgs),
    /// Time the control tick, the whole-scenario speed and the feature extractor.
    Bench(BenchArgs),
    /// Write rendered camera frames (PNG) of an approach to a board, with the true
    /// feature points, to check the extractor (`aerotouch-onboard features`) on.
    Render(RenderArgs),
    /// Run the world in real time as the vehicle for `aerotouch-onboard run`: a MAVLink
    /// flight controller on UDP, camera, force sensor and arm over Zenoh.
    Serve(crate::serve::ServeArgs),
    /// A stand-in for Haply's Inverse Service: one simulated Inverse3 with a wireless
    /// VerseGrip and a simulated operator's hand on it, on a WebSocket, for
    /// `aerotouch-ground haptic --device inverse3` without the device.
    HaplyService(HaplyServiceArgs),
}

#[derive(Debug, clap::Args)]
pub struct HaplyServiceArgs {
    /// Where the service listens (Haply's own is ws://localhost:10001).
    #[arg(long, default_value = "127.0.0.1:10001")]
    pub listen: std::net::SocketAddr,
    /// The operator takes the grip's engage button (a) this long after the client
    /// connects, s.
    #[arg(long, default_value_t = 0.5)]
    pub engage_after: f64,
    /// What the operator means: the paper's f_sine or trapezoid, held at its first value
    /// until `--press-after`.
    #[arg(long, value_enum, default_value = "sine")]
    pub intent: HaplyIntent,
    /// The operator starts the intended profile this long after the client connects, s.
    #[arg(long, default_value_t = 20.0)]
    pub press_after: f64,
    /// N the operator feels per N of contact they mean (the ground's `--reflect`).
    #[arg(long, default_value_t = aerotouch_haptic::MappingConfig::default().reflect_n_per_n)]
    pub reflect: f64,
    /// The operator lets go of engage this long after the client connects, s (default:
    /// a second after the profile ends).
    #[arg(long)]
    pub release_after: Option<f64>,
    /// The operator presses E-STOP (b) this long after the client connects, s.
    #[arg(long)]
    pub estop_after: Option<f64>,
    /// The service quits this long after the client connects, s (a service that goes away).
    #[arg(long)]
    pub die_after: Option<f64>,
    /// The service stops answering this long after the client connects, s (a service
    /// that hangs, its socket open).
    #[arg(long)]
    pub mute_after: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum HaplyIntent {
    Sine,
    Trapezoid,
}

#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    #[arg(long, value_enum, default_value = "markers")]
    pub board: RenderBoard,
    /// How many frames (an approach from 0.6 to 0.3 m with sway).
    #[arg(long, default_value_t = 40)]
    pub frames: usize,
    /// Output directory (frame_NNNN.png and truth.jsonl).
    #[arg(long)]
    pub out: PathBuf,
    /// A bar crosses the view during the middle third of the frames.
    #[arg(long)]
    pub occlude: bool,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RenderBoard {
    Markers,
    Grid,
    Aruco,
}

#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// A built-in scenario name (see `list`) or a path to a scenario .toml file.
    #[arg(long)]
    pub scenario: String,
    /// Base seed (overrides the file's); trials use consecutive seeds from it.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write the JSON report here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write each run's trace (CSV) and plots (SVG) into this directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write each run as a Rerun recording: `save:PATH` (one run: PATH; several:
    /// PATH's stem + `-<label>.rrd`). The same entities as the live ground station's.
    #[arg(long)]
    pub rerun: Option<aerotouch_viz::Sink>,
    /// Runs simulated in parallel (default: the number of CPUs). Results do not depend on it.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// No progress output.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct ResultsArgs {
    /// Directory of the results page.
    #[arg(long, default_value = "docs")]
    pub dir: PathBuf,
    /// Regenerate in memory and fail if the files on disk differ.
    #[arg(long)]
    pub check: bool,
    #[arg(long)]
    pub jobs: Option<usize>,
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[arg(long, default_value = "reproducibility-markers")]
    pub scenario: String,
    /// How many times to run the scenario's first run.
    #[arg(long, default_value_t = 5)]
    pub repeat: usize,
    /// Rendered frames per board for the vision figures.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Only one part: the control loop or the vision figures.
    #[arg(long, value_enum)]
    pub only: Option<BenchPart>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchPart {
    Loop,
    Vision,
}

pub fn main_with(cli: Cli) -> Result<i32> {
    match cli.command {
        Command::Run(args) => run_command(&args),
        Command::List => {
            for (name, text) in scenario::BUILTIN {
                let set = scenario::parse(text, name, None)?;
                println!("{name:24} {} run(s)  {}", set.runs.len(), set.description);
            }
            Ok(0)
        }
        Command::Defaults => {
            print!("{}", scenario::DEFAULT_TOML);
            Ok(0)
        }
        Command::Results(args) => crate::results::results_command(&args),
        Command::Bench(args) => crate::bench::bench_command(&args),
        Command::Render(args) => render_command(&args),
        Command::Serve(args) => crate::serve::serve_command(&args),
        Command::HaplyService(args) => haply_service_command(&args),
    }
}

fn haply_service_command(args: &HaplyServiceArgs) -> Result<i32> {
    use crate::haply_service::{Service, ServiceConfig};
    use aerotouch_haptic::{ButtonScript, Intent};
    use aerotouch_proto::ForceProfile;
    for (name, v) in [
        ("--engage-after", Some(args.engage_after)),
        ("--press-after", Some(args.press_after)),
        ("--reflect", Some(args.reflect)),
        ("--release-after", args.release_after),
        ("--estop-after", args.estop_after),
        ("--die-after", args.die_after),
        ("--mute-after", args.mute_after),
    ] {
        if let Some(v) = v {
            anyhow::ensure!(v.is_finite() && v >= 0.0, "{name} {v}: must be ≥ 0");
        }
    }
    let profile = match args.intent {
        HaplyIntent::Sine => ForceProfile::operator_defaults()[0].clone(),
        HaplyIntent::Trapezoid => ForceProfile::operator_defaults()[1].clone(),
    };
    let release = args
        .release_after
        .unwrap_or(args.press_after + profile.duration_s() + 1.0);
    let axis = nalgebra::Vector3::from(aerotouch_haptic::MappingConfig::default().axis);
    let config = ServiceConfig {
        intent: Intent::Force {
            profile,
            start_s: args.press_after,
            axis,
            feel_n_per_n: args.reflect,
        },
        buttons: ButtonScript {
            engage_from_s: Some(args.engage_after),
            release_at_s: Some(release),
            estop_at_s: args.estop_after,
        },
        die_after_s: args.die_after,
        mute_after_s: args.mute_after,
        ..ServiceConfig::default()
    };
    let service = Service::start(args.listen, config).with_context(|| format!("listening on {}", args.listen))?;
    eprintln!(
        "aerotouch-sim: Inverse Service stand-in on {} (Inverse3 049D, wireless VerseGrip 1102: a = engage, b = E-STOP)",
        service.url()
    );
    let mut last = service.stats();
    while service.running() {
        std::thread::sleep(std::time::Duration::from_secs(5));
        let s = service.stats();
        if s.connections > 0 {
            eprintln!(
                "aerotouch-sim: device t {:.1} s, {} messages ({:.0}/s), {} malformed, force ({:.2}, {:.2}, {:.2}) N",
                s.device_time_s,
                s.messages,
                (s.messages - last.messages) as f64 / 5.0,
                s.malformed,
                s.last_force_n[0],
                s.last_force_n[1],
                s.last_force_n[2]
            );
        }
        last = s;
    }
    eprintln!("aerotouch-sim: the stand-in quit (--die-after)");
    Ok(0)
}

fn render_command(args: &RenderArgs) -> Result<i32> {
    use crate::render::{approach_pose, bench_board, Occluder, RenderedSource, Renderer};
    use aerotouch_model::board::{BoardKind, BoardSpec};
    use aerotouch_vision::source::FrameSource;
    use opencv::core::{Mat, Vector};
    use std::io::Write;
    let board = BoardSpec {
        kind: match args.board {
            RenderBoard::Markers => BoardKind::Markers,
            RenderBoard::Grid => BoardKind::Grid,
            RenderBoard::Aruco => BoardKind::Aruco,
        },
        ..BoardSpec::default()
    };
    let cfg = crate::config::CameraConfig::default();
    let n = args.frames.max(1);
    let (occlude, width_px) = (args.occlude, f64::from(cfg.intrinsics.width_px));
    // A 120 px bar crosses the view during the middle third.
    let path = move |i: usize| {
        let third = n as f64 / 3.0;
        let occluder = (occlude && (i as f64) >= third && (i as f64) < 2.0 * third).then(|| {
            let left = -120.0 + (width_px + 120.0) * (i as f64 - third) / third;
            Occluder::Bar {
                left_px: left,
                right_px: left + 120.0,
                albedo: 0.15,
            }
        });
        (approach_pose(i, n), occluder)
    };
    let renderer = Renderer::new(&cfg, &board, bench_board(), args.seed)?;
    let mut source = RenderedSource::new(renderer, board, n, 1.0 / cfg.rate_hz, path);
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let truth_path = args.out.join("truth.jsonl");
    let mut truth_file = std::io::BufWriter::new(
        std::fs::File::create(&truth_path).with_context(|| format!("cannot write {}", truth_path.display()))?,
    );
    let mut index = 0;
    while let Some(frame) = source.next_frame()? {
        let image = &frame.image;
        let file = format!("{}.png", frame.label);
        let mat = Mat::new_rows_cols_with_data(image.height_px() as i32, image.width_px() as i32, image.pixels())?;
        let path = args.out.join(&file);
        if !opencv::imgcodecs::imwrite(&path, &mat, &Vector::new())? {
            bail!("cannot write {}", path.display());
        }
        let (truth, covered) = source.truth(index);
        let points: Vec<Option<[f64; 2]>> = truth.iter().map(|p| p.map(|p| [p.x, p.y])).collect();
        writeln!(
            truth_file,
            "{}",
            serde_json::json!({"file": file, "points_px": points, "occluder_over_a_point": covered})
        )?;
        index += 1;
    }
    truth_file.flush()?;
    eprintln!(
        "wrote {index} frames ({}) and truth.jsonl to {}",
        source.describe(),
        args.out.display()
    );
    Ok(0)
}

/// Runs every run of a set, `jobs` at a time, in the set's order.
pub fn run_set(set: &ScenarioSet, jobs: Option<usize>, quiet: bool, options: RunOptions) -> Result<Vec<RunResult>> {
    let n = set.runs.len();
    let jobs = jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |p| p.get()))
        .clamp(1, n.max(1));
    let progress = Progress::new(set.runs.iter().map(|r| r.label.clone()).collect(), quiet);
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<RunResult, runner::RunError>>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..jobs {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                let spec = &set.runs[i];
                let result = runner::run(spec, options, &mut |f| progress.update(i, f));
                let summary = match &result {
                    Ok(r) => match (&r.metrics, &r.metrics_true) {
                        (Some(m), Some(t)) => format!(
                            "M {:.3} N, mu {:.3} N (true mu {:.3} N), {}",
                            m.max_abs_error_n,
                            m.mean_abs_error_n,
                            t.mean_abs_error_n,
                            r.outcome.label()
                        ),
                        _ => r.outcome.label(),
                    },
                    Err(e) => format!("error: {e}"),
                };
                progress.finished(i, &summary);
                results.lock().unwrap_or_else(std::sync::PoisonError::into_inner)[i] = Some(result);
            });
        }
    });
    let all = results.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner);
    all.into_iter()
        .zip(&set.runs)
        .map(|(r, spec)| match r {
            Some(Ok(r)) => Ok(r),
            Some(Err(e)) => Err(anyhow::anyhow!("run `{}`: {e}", spec.label)),
            None => Err(anyhow::anyhow!("run `{}` did not finish", spec.label)),
        })
        .collect()
}

fn run_command(args: &RunArgs) -> Result<i32> {
    if let Some(sink) = &args.rerun {
        aerotouch_viz::require_file(sink)?;
    }
    let set = scenario::load(&args.scenario, args.seed)?;
    if !args.quiet {
        eprintln!("{}: {} run(s), seed {}", set.name, set.runs.len(), set.seed);
    }
    let started = Instant::now();
    // A recording keeps a camera image a second (the live recording's rate).
    let options = RunOptions {
        keep_frames_every_s: args.rerun.is_some().then_some(1.0 / aerotouch_viz::Throttle::IMAGE_HZ),
        ..RunOptions::default()
    };
    let results = run_set(&set, args.jobs, args.quiet, options)?;
    let wall_s = started.elapsed().as_secs_f64();
    print!("{}", report::table(&results));
    let extracted: u64 = results.iter().map(|r| r.counters.frames_extracted).sum();
    if extracted > 0 {
        let lost: u64 = results.iter().map(|r| r.counters.frames_lost).sum();
        let off: u64 = results.iter().map(|r| r.counters.frames_off_by_1px).sum();
        let worst = results
            .iter()
            .filter_map(|r| r.counters.vision_error_max_px)
            .fold(0.0, f64::max);
        println!(
            "vision: {extracted} frames extracted, {lost} lost, {off} with a point more than 1 px off; \
             worst point {worst:.3} px from the truth"
        );
    }
    for r in &results {
        if let Some(h) = &r.haptic {
            println!("{}: {}", r.label, report::haptic_line(&h.summary));
        }
    }
    let sim_s: f64 = results.iter().map(|r| r.sim_s).sum();
    println!(
        "{:.1} s simulated in {:.2} s wall ({:.0}× real time)",
        sim_s,
        wall_s,
        sim_s / wall_s.max(1e-9)
    );
    if let Some(path) = &args.json {
        let json = report::json_report(&set, &results, wall_s);
        write_file(path, &serde_json::to_string_pretty(&json)?)?;
    }
    if let Some(dir) = &args.out {
        write_outputs(dir, &set, &results)?;
        println!("traces and plots in {}", dir.display());
    }
    if let Some(aerotouch_viz::Sink::Save(path)) = &args.rerun {
        for written in write_recordings(path, &set, &results)? {
            println!(
                "Rerun recording in {} (open it with `rerun {}`)",
                written.display(),
                written.display()
            );
        }
    }
    let failed = results.iter().filter(|r| r.metrics.is_none()).count();
    if failed > 0 {
        eprintln!("{failed} run(s) never reached contact: no metrics");
        return Ok(1);
    }
    Ok(0)
}

fn write_file(path: &Path, text: &str) -> Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Each run's trace as a Rerun recording (time series, the 3-D scene, the camera with its
/// points, mode changes): the
/// file itself for one run, `<stem>-<label>.rrd` beside it for several.
pub fn write_recordings(path: &Path, set: &ScenarioSet, results: &[RunResult]) -> Result<Vec<PathBuf>> {
    use aerotouch_viz::{Clock, Pose, Recorder, Sink, State};
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    }
    let mut written = Vec::new();
    for (r, spec) in results.iter().zip(&set.runs) {
        let file = if results.len() == 1 {
            path.to_path_buf()
        } else {
            let stem = path
                .file_stem()
                .map_or("run".into(), |s| s.to_string_lossy().into_owned());
            path.with_file_name(format!("{stem}-{}.rrd", report::slug(&r.label)))
        };
        let name = format!("lockstep {} / {} (seed {})", set.name, r.label, r.seed);
        let rec = Sink::Save(file.clone())
            .open("aerotouch", &name, "")?
            .context("a file sink always opens")?;
        let mut recorder = Recorder::new(rec, Clock::Sim)?;
        let c = &spec.scenario.controller;
        recorder.set_geometry(aerotouch_viz::scene::Geometry {
            base_in_body_m: c.arm.base_in_body_m,
            camera_in_tool_m: c.arm.camera_in_tool_m,
            tip_in_tool_m: c.arm.tip_in_tool_m,
            camera: aerotouch_viz::scene::Intrinsics {
                width_px: c.camera.width_px,
                height_px: c.camera.height_px,
                fx_px: c.camera.fx_px,
                fy_px: c.camera.fy_px,
                cx_px: c.camera.cx_px,
                cy_px: c.camera.cy_px,
            },
        });
        // Trace rows and camera frames in time order, so each frame's desired points use
        // the e_s,t of its time.
        let mut frames = r.frames.iter().peekable();
        for row in &r.trace {
            while let Some(f) = frames.next_if(|f| f.capture_time_s <= row.control.time_s) {
                log_frame(&mut recorder, f);
            }
            let [roll, pitch, yaw] = row.truth.rpy_rad;
            let q = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, yaw);
            recorder.state(&State {
                control: row.control,
                pose: Pose {
                    position_m: Some(row.truth.position_m),
                    attitude_wxyz: Some([q.w, q.i, q.j, q.k]),
                    joints_rad: Some(row.truth.joints_rad),
                },
            });
        }
        for f in frames {
            log_frame(&mut recorder, f);
        }
        recorder.flush()?;
        written.push(file);
    }
    Ok(written)
}

fn log_frame(recorder: &mut aerotouch_viz::Recorder, f: &runner::KeptFrame) {
    if let Some((w, h, pixels)) = &f.image {
        recorder.image(f.capture_time_s, *w, *h, pixels);
    }
    recorder.features(&aerotouch_proto::message::FeaturesTelemetry {
        capture_time_s: f.capture_time_s,
        points_px: f.points_px,
        desired_px: None,
        loss: None,
    });
}

/// Per run: `<label>.csv` and `<label>.svg`; for several runs also `force.svg`.
pub fn write_outputs(dir: &Path, set: &ScenarioSet, results: &[RunResult]) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut used = std::collections::BTreeSet::new();
    for (r, spec) in results.iter().zip(&set.runs) {
        let slug = report::slug(&r.label);
        if !used.insert(slug.clone()) {
            bail!("two runs share the file name `{slug}`: give them distinct labels");
        }
        if results.len() > 1 && slug == "force" {
            bail!(
                "run `{}` would overwrite the overlay plot force.svg: give it another label",
                r.label
            );
        }
        let csv_path = dir.join(format!("{slug}.csv"));
        let file = std::fs::File::create(&csv_path).with_context(|| format!("writing {}", csv_path.display()))?;
        report::write_trace_csv(r, std::io::BufWriter::new(file))?;
        if r.haptic.is_some() {
            let path = dir.join(format!("{slug}-haptic.csv"));
            let file = std::fs::File::create(&path).with_context(|| format!("writing {}", path.display()))?;
            report::write_haptic_csv(r, std::io::BufWriter::new(file))?;
        }
        let fig = report::run_figure(&set.name, r, spec.scenario.world.surface.tilt_deg);
        write_file(&dir.join(format!("{slug}.svg")), &fig.to_svg())?;
    }
    if results.len() > 1 {
        write_file(
            &dir.join("force.svg"),
            &report::overlay_figure(&set.name, results, false).to_svg(),
        )?;
    }
    Ok(())
}
