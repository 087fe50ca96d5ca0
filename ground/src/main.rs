use aerotouch_proto::ForceProfile;
use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::io::Write;
use std::path::PathBuf;

/// The aerotouch operator station.
#[derive(Debug, Parser)]
#[command(name = "aerotouch-ground", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Check a force profile as the agent will and preview it with its derivatives.
    Profile(ProfileArgs),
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
    #[arg(long, default_value_t = 2.0)]
    mean: f64,
    #[arg(long, default_value_t = 1.0)]
    amplitude: f64,
    #[arg(long, default_value_t = 10.0)]
    period: f64,
}

#[derive(Debug, Subcommand)]
enum Kind {
    /// The paper's f_sine: mean − amplitude·cos(2π t / period).
    Sine {
        #[command(flatten)]
        wave: Wave,
        #[arg(long, default_value_t = 30.0)]
        duration: f64,
    },
    /// The paper's smoothed trapezoid, made C⁴ by degree-9 blends of `blend` seconds.
    Trapezoid {
        #[command(flatten)]
        wave: Wave,
        #[arg(long, default_value_t = 10.0)]
        hold: f64,
        #[arg(long, default_value_t = 1.0)]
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

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Profile(args) => profile_command(args),
    };
    match result {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}
