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
    /// Time the control tick and the whole-scenario speed.
    Bench(BenchArgs),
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
    }
}

/// Runs every run of a set, `jobs` at a time, in the set's order.
pub fn run_set(set: &ScenarioSet, jobs: Option<usize>, quiet: bool) -> Result<Vec<RunResult>> {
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
                let result = runner::run(spec, RunOptions::default(), &mut |f| progress.update(i, f));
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
    let set = scenario::load(&args.scenario, args.seed)?;
    if !args.quiet {
        eprintln!("{}: {} run(s), seed {}", set.name, set.runs.len(), set.seed);
    }
    let started = Instant::now();
    let results = run_set(&set, args.jobs, args.quiet)?;
    let wall_s = started.elapsed().as_secs_f64();
    print!("{}", report::table(&results));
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
