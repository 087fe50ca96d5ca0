//! `aerotouch-sim bench`: the control tick time and the whole-scenario speed.
//!
//! Figures, not assertions: the machines are shared and noisy, so nothing here fails on
//! a slow run; it prints what it measured.

use crate::cli::BenchArgs;
use crate::runner::{self, RunOptions};
use crate::scenario;
use anyhow::{Context, Result};

fn percentile(sorted: &[u32], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    f64::from(sorted[i])
}

pub fn bench_command(args: &BenchArgs) -> Result<i32> {
    let set = scenario::load(&args.scenario, None)?;
    let spec = set.runs.first().context("the scenario has no runs")?;
    let mut ticks: Vec<u32> = Vec::new();
    let mut speeds = Vec::new();
    let mut sim_s = 0.0;
    // One untimed run to warm caches and the allocator.
    runner::run(spec, RunOptions::default(), &mut |_| {})?;
    for i in 0..args.repeat.max(1) {
        let r = runner::run(spec, RunOptions::default(), &mut |_| {})?;
        speeds.push(r.sim_s / r.wall_s);
        sim_s = r.sim_s;
        // A separate pass with per-tick timing (Instant::now around each update costs
        // ~40 ns twice per tick; it must not count in the speed figure).
        let timed = runner::run(spec, RunOptions { time_ticks: true }, &mut |_| {})?;
        ticks.extend(timed.tick_ns);
        eprintln!(
            "  pass {}/{}: {:.0}× real time",
            i + 1,
            args.repeat.max(1),
            r.sim_s / r.wall_s
        );
    }
    ticks.sort_unstable();
    speeds.sort_by(f64::total_cmp);
    let median_speed = speeds[speeds.len() / 2];
    let sc = &spec.scenario;
    println!(
        "scenario {} (`{}`), {:.1} s simulated per run",
        set.name, spec.label, sim_s
    );
    println!(
        "control tick (ControlLoop::update), {} ticks: p50 {:.2} µs, p99 {:.2} µs, max {:.1} µs",
        ticks.len(),
        percentile(&ticks, 0.5) / 1e3,
        percentile(&ticks, 0.99) / 1e3,
        percentile(&ticks, 1.0) / 1e3
    );
    println!(
        "whole scenario (world at {:.0} Hz, flight controller at {:.0} Hz, agent at {:.0} Hz, one thread): \
         median {:.0} simulated s per wall s over {} runs (min {:.0}, max {:.0})",
        sc.world.physics_hz,
        sc.world.flight_controller.rate_hz,
        sc.control_hz,
        median_speed,
        speeds.len(),
        speeds[0],
        speeds[speeds.len() - 1]
    );
    Ok(0)
}
