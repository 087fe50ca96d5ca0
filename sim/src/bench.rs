//! `aerotouch-sim bench`: the control tick time, the whole-scenario speed, and the
//! feature extractor's time per frame for each board beside OpenCV's
//! SimpleBlobDetector on the same frames.
//!
//! Figures, not assertions: the machines are shared and noisy, so nothing here fails on
//! a slow run; it prints what it measured.

use crate::cli::{BenchArgs, BenchPart};
use crate::config::{CameraConfig, CameraMode};
use crate::render::{approach_pose, bench_board, Renderer};
use crate::runner::{self, RunOptions};
use crate::scenario;
use aerotouch_model::board::{BoardKind, BoardSpec};
use aerotouch_model::image::GrayImage;
use aerotouch_vision::{Extraction, Extractor, VisionConfig};
use anyhow::{anyhow, Context, Result};
use nalgebra::Vector2;
use opencv::core::{KeyPoint, Mat, Vector};
use opencv::features2d::{SimpleBlobDetector, SimpleBlobDetector_Params};
use opencv::prelude::*;
use std::time::Instant;

fn percentile(sorted: &[u32], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    f64::from(sorted[i])
}

pub fn bench_command(args: &BenchArgs) -> Result<i32> {
    if args.only != Some(BenchPart::Vision) {
        loop_bench(args)?;
    }
    if args.only != Some(BenchPart::Loop) {
        vision_bench(args.frames)?;
    }
    Ok(0)
}

fn loop_bench(args: &BenchArgs) -> Result<()> {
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
        let timed = runner::run(
            spec,
            RunOptions {
                time_ticks: true,
                ..RunOptions::default()
            },
            &mut |_| {},
        )?;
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
        "whole scenario (world at {:.0} Hz, flight controller at {:.0} Hz, agent at {:.0} Hz, camera in {:?} \
         mode, one run at a time, its frames drawn on rayon's {} threads): median {:.0} simulated s per wall s \
         over {} runs (min {:.0}, max {:.0})",
        sc.world.physics_hz,
        sc.world.flight_controller.rate_hz,
        sc.control_hz,
        sc.world.camera.mode,
        rayon::current_num_threads(),
        median_speed,
        speeds.len(),
        speeds[0],
        speeds[speeds.len() - 1]
    );
    if sc.world.camera.mode == CameraMode::Pixels {
        // The same run on projected points: what the rendering and the extraction cost.
        let mut points = spec.clone();
        points.scenario.world.camera.mode = CameraMode::Points;
        let mut speeds = Vec::new();
        for _ in 0..args.repeat.max(1) {
            let r = runner::run(&points, RunOptions::default(), &mut |_| {})?;
            speeds.push(r.sim_s / r.wall_s);
        }
        speeds.sort_by(f64::total_cmp);
        println!(
            "the same on projected points (no rendering, no extraction): median {:.0} simulated s per wall s",
            speeds[speeds.len() / 2]
        );
    }
    Ok(())
}

fn ms(sorted_ns: &[u32], p: f64) -> f64 {
    percentile(sorted_ns, p) / 1e6
}

fn elapsed_ns(start: Instant) -> u32 {
    start.elapsed().as_nanos().min(u128::from(u32::MAX)) as u32
}

/// Per-point error statistics against the truth: (mean, max) px.
fn error_stats(errors: &[f64]) -> (f64, f64) {
    if errors.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    (
        errors.iter().sum::<f64>() / errors.len() as f64,
        errors.iter().copied().fold(0.0, f64::max),
    )
}

/// Renders `frames` frames of an approach for each board (default camera: noise, blur,
/// light gradient) and times the extractor on them, tracking and searching the whole
/// image, on one OpenCV thread; SimpleBlobDetector runs on the marker frames.
fn vision_bench(frames: usize) -> Result<()> {
    opencv::core::set_num_threads(1)?;
    let cfg = CameraConfig::default();
    let frames = frames.max(10);
    let threads = rayon::current_num_threads();
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    println!(
        "vision: {frames} frames of {}×{} per board, an approach from 0.6 to 0.3 m with sway; the extractor \
         on one thread, the renderer on rayon's {threads}",
        cfg.intrinsics.width_px, cfg.intrinsics.height_px
    );
    let mut marker_frames = Vec::new();
    for kind in [BoardKind::Markers, BoardKind::Grid, BoardKind::Aruco] {
        let board = BoardSpec {
            kind,
            ..BoardSpec::default()
        };
        let mut renderer = Renderer::new(&cfg, &board, bench_board(), 1)?;
        // The same frames drawn again on one thread, and their sensor pass written plainly
        // (the reference the renderer's must equal bit for bit), for the ratios.
        let mut alone = renderer.clone();
        let mut scratch = GrayImage::new(cfg.intrinsics.width_px, cfg.intrinsics.height_px);
        let (mut render_ns, mut alone_ns, mut plain_ns) = (Vec::new(), Vec::new(), Vec::new());
        let mut shots = Vec::with_capacity(frames);
        for i in 0..frames {
            let pose = approach_pose(i, frames);
            let mut image = GrayImage::new(cfg.intrinsics.width_px, cfg.intrinsics.height_px);
            let start = Instant::now();
            renderer.render(&[pose], None, &mut image);
            render_ns.push(elapsed_ns(start));
            let start = Instant::now();
            one_thread.install(|| alone.render(&[pose], None, &mut scratch));
            alone_ns.push(elapsed_ns(start));
            let start = Instant::now();
            alone.expose_plainly(&mut scratch);
            plain_ns.push(elapsed_ns(start));
            let truth = board.feature_points_m().map(|q| {
                renderer
                    .project(&pose, &bench_board().world_point(q))
                    .unwrap_or_default()
            });
            shots.push((image, truth));
        }
        let mut extractor = Extractor::new(VisionConfig::default(), board, cfg.intrinsics)?;
        // Warm-up: caches, OpenCV's lazy initialisation.
        for (image, _) in shots.iter().take(5) {
            extractor.extract(image)?;
        }
        extractor.reset();
        let (mut tracking_ns, mut search_ns, mut errors) = (Vec::new(), Vec::new(), Vec::new());
        let mut found = 0;
        for (image, truth) in &shots {
            let start = Instant::now();
            let e = extractor.extract(image)?;
            tracking_ns.push(elapsed_ns(start));
            if let Extraction::Found(d) = e {
                found += 1;
                errors.extend(d.points_px.iter().zip(truth).map(|(p, t)| (p - t).norm()));
            }
        }
        for (image, _) in &shots {
            extractor.reset();
            let start = Instant::now();
            extractor.extract(image)?;
            search_ns.push(elapsed_ns(start));
        }
        for v in [
            &mut tracking_ns,
            &mut search_ns,
            &mut render_ns,
            &mut alone_ns,
            &mut plain_ns,
        ] {
            v.sort_unstable();
        }
        let (mean, max) = error_stats(&errors);
        println!(
            "  {:<8} tracking p50 {:.3} ms, p99 {:.3} ms | whole-image search p50 {:.2} ms, p99 {:.2} ms | \
             found {found}/{frames}, error mean {mean:.3} px, max {max:.3} px",
            kind.as_str(),
            ms(&tracking_ns, 0.5),
            ms(&tracking_ns, 0.99),
            ms(&search_ns, 0.5),
            ms(&search_ns, 0.99),
        );
        println!(
            "           render p50 {:.2} ms on {threads} threads, {:.2} ms on one ({:.1}×); \
             the sensor pass alone written plainly (libm's rounding, one thread) {:.2} ms",
            ms(&render_ns, 0.5),
            ms(&alone_ns, 0.5),
            ms(&alone_ns, 0.5) / ms(&render_ns, 0.5),
            ms(&plain_ns, 0.5),
        );
        if kind == BoardKind::Markers {
            marker_frames = shots;
        }
    }
    blob_detector_bench(&marker_frames)
}

/// OpenCV's SimpleBlobDetector on the marker frames: with its default parameters, and
/// set up for dark round blobs.
fn blob_detector_bench(shots: &[(GrayImage, [Vector2<f64>; 4])]) -> Result<()> {
    let defaults = SimpleBlobDetector_Params::default()?;
    let mut tuned = defaults;
    tuned.filter_by_color = true;
    tuned.blob_color = 0;
    tuned.filter_by_area = true;
    tuned.min_area = 12.0;
    tuned.max_area = 20_000.0;
    tuned.filter_by_circularity = true;
    tuned.min_circularity = 0.7;
    for (name, params) in [("default parameters", defaults), ("dark round blobs", tuned)] {
        blob_detector_pass(shots, name, params)?;
    }
    Ok(())
}

fn blob_detector_pass(
    shots: &[(GrayImage, [Vector2<f64>; 4])],
    name: &str,
    params: SimpleBlobDetector_Params,
) -> Result<()> {
    let mut detector = SimpleBlobDetector::create(params)?;
    let mut times = Vec::with_capacity(shots.len());
    let mut errors = Vec::new();
    let mut four = 0;
    for (image, truth) in shots {
        let mat = Mat::new_rows_cols_with_data(image.height_px() as i32, image.width_px() as i32, image.pixels())?;
        let mut keypoints: Vector<KeyPoint> = Vector::new();
        let start = Instant::now();
        detector.detect(&mat, &mut keypoints, &Mat::default())?;
        times.push(elapsed_ns(start));
        if keypoints.len() == 4 {
            four += 1;
            for t in truth {
                let nearest = keypoints
                    .iter()
                    .map(|k| (Vector2::new(f64::from(k.pt().x), f64::from(k.pt().y)) - t).norm())
                    .fold(f64::INFINITY, f64::min);
                errors.push(nearest);
            }
        }
    }
    if times.is_empty() {
        return Err(anyhow!("no frames for SimpleBlobDetector"));
    }
    times.sort_unstable();
    let (mean, max) = error_stats(&errors);
    println!(
        "  SimpleBlobDetector ({name}, {} thresholds) on the marker frames: p50 {:.2} ms, p99 {:.2} ms | \
         four blobs in {four}/{} frames, error mean {mean:.3} px, max {max:.3} px",
        ((params.max_threshold - params.min_threshold) / params.threshold_step).ceil() as u32,
        ms(&times, 0.5),
        ms(&times, 0.99),
        shots.len()
    );
    Ok(())
}
