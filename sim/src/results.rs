//! `aerotouch-sim results`: the results page, regenerated from the built-in scenarios.
//!
//! Everything on the page is computed here from deterministic runs, so the page and its
//! plots regenerate byte for byte; `--check` proves it (CI runs it).

use crate::cli::{run_set, ResultsArgs};
use crate::config::WorldConfig;
use crate::metrics::Metrics;
use crate::report;
use crate::runner::{Outcome, RunResult};
use crate::scenario::{self, ScenarioSet};
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;

/// The paper's Table III (real flights).
const PAPER_TABLE_III: [(&str, f64, f64, f64); 4] = [
    ("four markers, tilted −6°, trials 1–5 (avg)", 0.892, 0.229, 0.169),
    ("four markers, tilted −6°, trials 6–10 (avg)", 1.11, 0.280, 0.226),
    ("grid pattern, vertical, trial 1", 1.44, 0.358, 0.268),
    ("grid pattern, vertical, trial 2", 0.721, 0.179, 0.133),
];

/// The scenarios on the page, in order.
const SCENARIOS: [&str; 23] = [
    "reproducibility-markers",
    "reproducibility-grid",
    "reproducibility-paper-loop",
    "vision-cost",
    "sensitivity-tilt",
    "long-press",
    "error-sources",
    "align-yawed",
    "filter-variants",
    "comparison-sine",
    "comparison-trapezoid",
    "lambda3-sweep",
    "recontact",
    "push",
    "wind",
    "supervisor-stream-loss",
    "sensitivity-position",
    "sensitivity-stiffness",
    "sensitivity-friction",
    "sensitivity-attitude",
    "risate-disturbances",
    "frequency-response",
    "haptic-delay",
];

fn mean_metrics(ms: &[Metrics]) -> Option<Metrics> {
    if ms.is_empty() {
        return None;
    }
    let n = ms.len() as f64;
    Some(Metrics {
        max_abs_error_n: ms.iter().map(|m| m.max_abs_error_n).sum::<f64>() / n,
        mean_abs_error_n: ms.iter().map(|m| m.mean_abs_error_n).sum::<f64>() / n,
        std_abs_error_n: ms.iter().map(|m| m.std_abs_error_n).sum::<f64>() / n,
        contact_lost_s: ms.iter().map(|m| m.contact_lost_s).sum::<f64>() / n,
    })
}

fn m3(m: Option<Metrics>) -> String {
    match m {
        Some(m) => format!(
            "{:.3} | {:.3} | {:.3}",
            m.max_abs_error_n, m.mean_abs_error_n, m.std_abs_error_n
        ),
        None => "– | – | –".into(),
    }
}

fn lost(m: Option<Metrics>) -> String {
    m.map_or("–".into(), |m| format!("{:.2}", m.contact_lost_s))
}

fn run_table(s: &mut String, runs: &[RunResult]) {
    let _ = writeln!(
        s,
        "| run | filter | offset | λ2 | λ3 | M [N] | μ [N] | σ [N] | M true | μ true | σ true | off surface [s] | outcome |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in runs {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.label,
            report::filter_name(r.filter),
            report::offset_name(r.offset),
            r.gains.lambda2,
            r.gains.lambda3,
            m3(r.metrics),
            m3(r.metrics_true),
            lost(r.metrics_true),
            r.outcome.label()
        );
    }
    let _ = writeln!(s);
}

/// The group a run belongs to: its label before ` #` (the trial number).
fn group_key(label: &str) -> &str {
    label.split(" #").next().unwrap_or(label)
}

/// The runs by label prefix (the part before ` #`), in order of first appearance.
fn groups(runs: &[RunResult]) -> Vec<(String, Vec<&RunResult>)> {
    groups_by(runs, |r| &r.label)
}

/// `items` by the label prefix of each (the part before ` #`), in order of first appearance.
fn groups_by<T>(items: &[T], label: impl Fn(&T) -> &str) -> Vec<(String, Vec<&T>)> {
    let mut groups: Vec<(String, Vec<&T>)> = Vec::new();
    for item in items {
        let key = group_key(label(item));
        match groups.iter_mut().find(|(k, _)| k == key) {
            Some((_, v)) => v.push(item),
            None => groups.push((key.to_string(), vec![item])),
        }
    }
    groups
}

/// Averages per label prefix (the part before ` #`), in order of first appearance.
fn group_table(s: &mut String, runs: &[RunResult]) {
    let groups = groups(runs);
    let _ = writeln!(
        s,
        "| variant | trials | M [N] | μ [N] | σ [N] | M true | μ true | σ true | trials off the surface |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    for (key, rs) in &groups {
        let measured: Vec<Metrics> = rs.iter().filter_map(|r| r.metrics).collect();
        let truth: Vec<Metrics> = rs.iter().filter_map(|r| r.metrics_true).collect();
        let off = truth.iter().filter(|m| m.contact_lost_s > 0.0).count();
        let _ = writeln!(
            s,
            "| {key} | {} | {} | {} | {off} |",
            rs.len(),
            m3(mean_metrics(&measured)),
            m3(mean_metrics(&truth))
        );
    }
    let _ = writeln!(s);
}

/// What a push did to one run: measured on its trace from the push's start.
struct PushEffect {
    /// The largest true |e_f| in track from the push's start, N.
    peak_error_n: f64,
    /// From the push's end until true |e_f| is under 0.15 N and stays there for 1 s, s
    /// (`None`: never, in track).
    recovery_s: Option<f64>,
    /// The largest slide along the board from where the vehicle was at the push's start, m.
    slide_m: f64,
    /// The largest yaw change from the push's start, rad.
    yaw_rad: f64,
}

/// The issue's push criterion: contact kept, true |e_f| back under PUSH_RECOVERED_N within
/// PUSH_RECOVERY_S of the push's end, and a slide along the board of at most PUSH_SLIDE_M.
const PUSH_RECOVERED_N: f64 = 0.15;
const PUSH_RECOVERY_S: f64 = 3.0;
const PUSH_SLIDE_M: f64 = 0.03;

fn push_effect(set_run: &scenario::RunSpec, r: &RunResult) -> Option<PushEffect> {
    let d = set_run.scenario.world.disturbances.first()?;
    let normal = crate::contact::Plane::new(&set_run.scenario.world.surface).normal();
    let (start, end) = (d.start_s, d.start_s + d.duration_s);
    let rows: Vec<_> = r.trace.iter().filter(|row| row.control.time_s >= start).collect();
    let first = rows.first()?;
    let p0 = nalgebra::Vector3::from(first.truth.position_m);
    let yaw0 = first.truth.rpy_rad[2];
    let mut effect = PushEffect {
        peak_error_n: 0.0,
        recovery_s: None,
        slide_m: 0.0,
        yaw_rad: 0.0,
    };
    let mut under_since: Option<f64> = None;
    for row in &rows {
        let t = row.control.time_s;
        let moved = nalgebra::Vector3::from(row.truth.position_m) - p0;
        effect.slide_m = effect.slide_m.max((moved - normal * moved.dot(&normal)).norm());
        let yaw = (row.truth.rpy_rad[2] - yaw0 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        effect.yaw_rad = effect.yaw_rad.max(yaw.abs());
        if row.control.mode != aerotouch_proto::Mode::Track {
            break;
        }
        let error = (row.control.f_d_n - row.truth.force_n).abs();
        effect.peak_error_n = effect.peak_error_n.max(error);
        if t < end {
            continue;
        }
        if error < PUSH_RECOVERED_N {
            let since = *under_since.get_or_insert(t);
            if t - since >= 1.0 {
                effect.recovery_s = Some(since - end);
                break;
            }
        } else {
            under_since = None;
        }
    }
    Some(effect)
}

/// "a" for equal figures, "a–b" otherwise, each with `decimals`.
fn span(values: &[f64], decimals: usize) -> String {
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let (a, b) = (format!("{lo:.decimals$}"), format!("{hi:.decimals$}"));
    if a == b {
        a
    } else {
        format!("{a}–{b}")
    }
}

/// The push table: a row per push (its seeds together: how many kept the contact, the
/// others' outcomes, and the spread of what the push did), where the loop lets go, and
/// how many seeds met the issue's criterion (contact kept, back under 0.15 N within 3 s,
/// slide ≤ 3 cm).
fn push_table(s: &mut String, set: &ScenarioSet, rs: &[RunResult]) {
    let _ = writeln!(
        s,
        "| push | seeds in track to the end | the others | peak true \\|e_f\\| from the push [N] | back under {PUSH_RECOVERED_N} N for 1 s, after the push's end [s] | largest slide along the board [cm] | largest yaw change [°] |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    // The smallest push that ended a track, per direction ("tilt …, <direction>, <N> N").
    let mut lets_go: Vec<(String, f64, String)> = Vec::new();
    let (mut seeds, mut met, mut met_2n, mut seeds_2n) = (0, 0, 0, 0);
    let effects: Vec<(&RunResult, PushEffect)> = set
        .runs
        .iter()
        .zip(rs)
        .filter_map(|(spec, r)| push_effect(spec, r).map(|e| (r, e)))
        .collect();
    for (key, group) in groups_by(&effects, |(r, _)| &r.label) {
        let key = key.as_str();
        let kept = group.iter().filter(|(r, _)| r.outcome == Outcome::Ok).count();
        // The others by outcome: "3 displaced at 26.28–26.39 s" (other outcomes by label).
        let mut ended: Vec<(String, usize, Vec<f64>)> = Vec::new();
        for (r, _) in group.iter().filter(|(r, _)| r.outcome != Outcome::Ok) {
            let (why, at) = match &r.outcome {
                Outcome::Aborted { at_s, reason } => (reason.as_str().to_string(), Some(*at_s)),
                o => (o.label(), None),
            };
            match ended.iter_mut().find(|(w, _, _)| *w == why) {
                Some((_, n, ats)) => {
                    *n += 1;
                    ats.extend(at);
                }
                None => ended.push((why, 1, at.into_iter().collect())),
            }
        }
        let others: Vec<String> = ended
            .iter()
            .map(|(why, n, ats)| {
                if ats.is_empty() {
                    format!("{n} {why}")
                } else {
                    format!("{n} {why} at {} s", span(ats, 2))
                }
            })
            .collect();
        let recovered: Vec<f64> = group.iter().filter_map(|(_, e)| e.recovery_s).collect();
        let never = group.len() - recovered.len();
        let recovery = match (recovered.is_empty(), never) {
            (true, _) => "never".to_string(),
            (false, 0) => span(&recovered, 2),
            (false, n) => format!("{}; never in {n}", span(&recovered, 2)),
        };
        let peaks: Vec<f64> = group.iter().map(|(_, e)| e.peak_error_n).collect();
        let slides: Vec<f64> = group.iter().map(|(_, e)| e.slide_m * 100.0).collect();
        let yaw = group.iter().map(|(_, e)| e.yaw_rad.to_degrees()).fold(0.0, f64::max);
        let _ = writeln!(
            s,
            "| {key} | {kept} of {} | {} | {} | {recovery} | {} | {yaw:.1} |",
            group.len(),
            if others.is_empty() {
                "–".to_string()
            } else {
                others.join(", ")
            },
            span(&peaks, 2),
            span(&slides, 1),
        );
        let mut parts = key.rsplitn(2, ", ");
        let magnitude = parts
            .next()
            .unwrap_or("")
            .trim_end_matches(" N")
            .parse::<f64>()
            .unwrap_or(f64::NAN);
        let direction = parts.next().unwrap_or("").to_string();
        for (r, e) in &group {
            let ok = r.outcome == Outcome::Ok
                && e.recovery_s.is_some_and(|t| t <= PUSH_RECOVERY_S)
                && e.slide_m <= PUSH_SLIDE_M;
            seeds += 1;
            met += usize::from(ok);
            if magnitude >= 2.0 {
                seeds_2n += 1;
                met_2n += usize::from(ok);
            }
            if r.outcome != Outcome::Ok {
                let why = match &r.outcome {
                    Outcome::Aborted { reason, .. } => reason.as_str().to_string(),
                    o => o.label(),
                };
                match lets_go.iter_mut().find(|(d, _, _)| *d == direction) {
                    Some(entry) if magnitude < entry.1 => *entry = (direction.clone(), magnitude, why),
                    Some(_) => {}
                    None => lets_go.push((direction.clone(), magnitude, why)),
                }
            }
        }
    }
    let _ = writeln!(s);
    if lets_go.is_empty() {
        let _ = writeln!(s, "Every push was held: contact kept through the window.\n");
    } else {
        let list: Vec<String> = lets_go
            .iter()
            .map(|(d, m, why)| format!("{d}: from {m} N ({why})"))
            .collect();
        let _ = writeln!(
            s,
            "Where the loop lets go, the smallest push that ended a track: {}.\n",
            list.join("; ")
        );
    }
    let _ = writeln!(
        s,
        "Contact kept, true |e_f| back under {PUSH_RECOVERED_N} N within {PUSH_RECOVERY_S} s of the push's end and a slide of at most {} cm: {met} of {seeds} runs ({met_2n} of the {seeds_2n} with 2 N).\n",
        PUSH_SLIDE_M * 100.0
    );
}

/// The page's crash count: every run of every set, and how near the hull came to the board.
fn crashes(md: &mut String, sets: &BTreeMap<&str, (ScenarioSet, Vec<RunResult>)>, world: &WorldConfig) {
    let runs: Vec<&RunResult> = sets.values().flat_map(|(_, rs)| rs).collect();
    let crashed: Vec<String> = runs
        .iter()
        .filter(|r| matches!(r.outcome, Outcome::Crashed { .. }))
        .map(|r| format!("`{}` ({})", r.label, r.outcome.label()))
        .collect();
    let nearest = runs
        .iter()
        .flat_map(|r| r.trace.iter().map(|row| row.truth.hull_clearance_m))
        .fold(f64::INFINITY, f64::min);
    let v = &world.vehicle;
    let _ = write!(
        md,
        "**Crashes.** The world models the vehicle's hull against the board, not only the tool's tip: four rotor \
         discs of {} m radius {} m from the centre and the frame's box (`sim/src/collision.rs`). A hull part \
         reaching the surface ends the run as `crashed`, with its impact speed. ",
        v.prop_radius_m, v.rotor_arm_m
    );
    if crashed.is_empty() {
        let _ = write!(md, "None of the {} runs on this page crashed", runs.len());
    } else {
        let _ = write!(
            md,
            "{} of the {} runs on this page crashed: {}",
            crashed.len(),
            runs.len(),
            crashed.join(", ")
        );
    }
    let _ = writeln!(
        md,
        "; the nearest the hull came to the board in any of them was {nearest:.3} m.\n"
    );
}

/// The runs that did not track through the window, as "`label` (outcome)".
fn did_not_track(runs: &[RunResult]) -> Vec<String> {
    runs.iter()
        .filter(|r| r.outcome != Outcome::Ok)
        .map(|r| format!("`{}` ({})", r.label, r.outcome.label()))
        .collect()
}

/// Computed sentences: the run with the lowest true μ among those that tracked through
/// the window (and the baseline's), and which runs did not.
fn ranking(s: &mut String, runs: &[RunResult]) {
    let mu = |r: &RunResult| r.metrics_true.map_or(f64::INFINITY, |m| m.mean_abs_error_n);
    let ok = runs.iter().filter(|r| r.outcome == Outcome::Ok);
    if let Some(best) = ok.min_by(|a, b| mu(a).total_cmp(&mu(b))) {
        let _ = write!(
            s,
            "Lowest true-force μ among the runs that tracked through the window: `{}` ({:.3} N)",
            best.label,
            mu(best)
        );
        if let Some(base) = runs.iter().find(|r| r.label == "baseline" && r.label != best.label) {
            let _ = write!(s, "; the baseline (no offset): {:.3} N", mu(base));
        }
        let _ = writeln!(s, ".");
    }
    let failed = did_not_track(runs);
    if !failed.is_empty() {
        let _ = writeln!(s, "Did not track through the window: {}.", failed.join(", "));
    }
    let _ = writeln!(s);
}

/// The largest |s_z,d − s_z| in track, m.
fn depth_swing(run: &RunResult, within_s: Option<(f64, f64)>) -> Option<f64> {
    let t0 = run.t0_s.unwrap_or(0.0);
    run.trace
        .iter()
        .filter(|r| r.control.mode == aerotouch_proto::Mode::Track)
        .filter(|r| within_s.is_none_or(|(a, b)| r.control.time_s >= t0 + a && r.control.time_s < t0 + b))
        .filter_map(|r| r.control.s_z.map(|s_z| (r.control.s_z_d - s_z).abs()))
        .reduce(f64::max)
}

/// The largest true force and the largest f_d of the track phase.
fn track_peaks(run: &RunResult) -> Option<(f64, f64)> {
    let track = run
        .trace
        .iter()
        .filter(|r| r.control.mode == aerotouch_proto::Mode::Track);
    let (f, fd) = track.fold((f64::NEG_INFINITY, f64::NEG_INFINITY), |(f, fd), r| {
        (f.max(r.truth.force_n), fd.max(r.control.f_d_n))
    });
    (f.is_finite() && fd.is_finite()).then_some((f, fd))
}

/// Per group: frames extracted, lost, and the extraction error against the truth.
fn vision_table(s: &mut String, runs: &[RunResult]) {
    let groups = groups(runs);
    let _ = writeln!(
        s,
        "| variant | frames extracted | frames lost | frames found with a point hidden | frames with a point > 1 px off | \
         point error mean [px] | point error max [px] |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    for (key, rs) in &groups {
        let sum = |f: fn(&RunResult) -> u64| rs.iter().map(|r| f(r)).sum::<u64>();
        let extracted = sum(|r| r.counters.frames_extracted);
        if extracted == 0 {
            let _ = writeln!(s, "| {key} | points mode: no image | | | | | |");
            continue;
        }
        let means: Vec<f64> = rs.iter().filter_map(|r| r.counters.vision_error_mean_px).collect();
        let max = rs
            .iter()
            .filter_map(|r| r.counters.vision_error_max_px)
            .fold(f64::NAN, f64::max);
        let mean = if means.is_empty() {
            f64::NAN
        } else {
            means.iter().sum::<f64>() / means.len() as f64
        };
        let _ = writeln!(
            s,
            "| {key} | {extracted} | {} | {} | {} | {mean:.3} | {max:.3} |",
            sum(|r| r.counters.frames_lost),
            sum(|r| r.counters.frames_found_while_hidden),
            sum(|r| r.counters.frames_off_by_1px),
        );
    }
    let _ = writeln!(s);
}

/// What the grid trials did, computed: which tracked, and why the others stopped, and
/// whether the vertical board fails on projected points too (`tilt`: the tilt sweep).
fn grid_note(s: &mut String, runs: &[RunResult], tilt: &[RunResult]) {
    let ok: Vec<&str> = runs
        .iter()
        .filter(|r| r.outcome == Outcome::Ok)
        .map(|r| r.label.as_str())
        .collect();
    let failed = did_not_track(runs);
    let lost: u64 = runs.iter().map(|r| r.counters.frames_lost).sum();
    let hidden: u64 = runs.iter().map(|r| r.counters.frames_found_while_hidden).sum();
    let worst = runs
        .iter()
        .filter_map(|r| r.counters.vision_error_max_px)
        .fold(0.0, f64::max);
    let _ = write!(
        s,
        "The grid rows run on rendered pixels (the checkerboard's four outermost inner corners, found by OpenCV): \
         the extractor lost {lost} frames in all, reported corners in {hidden} frames where one was hidden, and \
         no reported corner was more than {worst:.2} px from the truth. "
    );
    if !failed.is_empty() {
        let _ = write!(
            s,
            "Did not track through the window: {}; tracked: {}. ",
            failed.join(", "),
            if ok.is_empty() {
                "none".to_string()
            } else {
                ok.iter().map(|l| format!("`{l}`")).collect::<Vec<_>>().join(", ")
            }
        );
        let vertical: Vec<&RunResult> = tilt.iter().filter(|r| r.label.starts_with("tilt 0")).collect();
        let vertical_failed = vertical.iter().filter(|r| r.outcome != Outcome::Ok).count();
        if !vertical.is_empty() {
            let _ = write!(
                s,
                "On projected points (no image, `sensitivity-tilt` below) {vertical_failed} of {} vertical-board \
                 trials fail too{}",
                vertical.len(),
                if vertical_failed == vertical.len() {
                    ": the loop, not the vision, fails on the vertical board."
                } else {
                    "."
                }
            );
        }
    }
    let _ = writeln!(s, "\n");
}

/// RISATE against the baseline per disturbance case (labels `CASE: VARIANT #i`): the mean
/// true-force μ of each variant, the best RISATE's gain over the baseline, and which
/// cases it helps by at least 30 %.
fn risate_table(s: &mut String, runs: &[RunResult]) {
    /// (variant, mean true μ, runs that did not track, runs).
    type Variant = (String, f64, usize, usize);
    let mut cases: Vec<(String, Vec<Variant>)> = Vec::new();
    for (key, rs) in groups(runs) {
        let (case, variant) = key.split_once(": ").unwrap_or((key.as_str(), ""));
        let mus: Vec<f64> = rs
            .iter()
            .filter_map(|r| r.metrics_true)
            .map(|m| m.mean_abs_error_n)
            .collect();
        let mean = mus.iter().sum::<f64>() / mus.len().max(1) as f64;
        let failed = rs.iter().filter(|r| r.outcome != Outcome::Ok).count();
        let entry = (variant.to_string(), mean, failed, rs.len());
        match cases.iter_mut().find(|(c, _)| c == case) {
            Some((_, v)) => v.push(entry),
            None => cases.push((case.to_string(), vec![entry])),
        }
    }
    let Some((_, first)) = cases.first() else {
        return;
    };
    let variants: Vec<String> = first.iter().map(|v| v.0.clone()).collect();
    let _ = writeln!(
        s,
        "| case | {} | best RISATE against the baseline |",
        variants
            .iter()
            .map(|v| format!("{v}: μ true [N]"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    let _ = writeln!(s, "|---|{}---|", "---|".repeat(variants.len()));
    let mut helped = Vec::new();
    let mut not = Vec::new();
    for (case, vs) in &cases {
        let cells: Vec<String> = vs
            .iter()
            .map(|(_, mu, failed, n)| match failed {
                0 => format!("{mu:.3}"),
                f => format!("{mu:.3} ({f} of {n} did not track)"),
            })
            .collect();
        let base = vs.iter().find(|v| v.0 == "baseline").map(|v| v.1);
        let best = vs
            .iter()
            .filter(|v| v.0 != "baseline")
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let gain = match (base, best) {
            (Some(b), Some(r)) if b > 0.0 => {
                let g = (b - r.1) / b * 100.0;
                if g >= 30.0 {
                    helped.push(format!("{case} ({g:.0} %)"));
                } else {
                    not.push(format!("{case} ({g:+.0} %)"));
                }
                format!("{g:+.0} % (`{}`)", r.0)
            }
            _ => "–".into(),
        };
        let _ = writeln!(s, "| {case} | {} | {gain} |", cells.join(" | "));
    }
    let list = |v: &[String]| if v.is_empty() { "none".to_string() } else { v.join(", ") };
    let _ = writeln!(
        s,
        "\nRISATE (the better of its two rows) lowers the true-force μ by at least 30 % on: {}. \
         It does not, on: {} (a positive figure: RISATE's μ that much lower; negative: higher).\n",
        list(&helped),
        list(&not)
    );
}

/// Where the default loop's true-force error lies, per tilt (the `sensitivity-tilt` runs
/// on our force path): at f_d's own frequency (gain and phase) or in what the loop adds,
/// and how much of that is in the band of the contact mode.
fn error_split_table(s: &mut String, set: &ScenarioSet, runs: &[RunResult], explain: bool) {
    const BAND_HZ: (f64, f64) = (0.5, 2.0);
    let mut groups: Vec<(String, Vec<crate::response::ErrorSplit>, Vec<f64>)> = Vec::new();
    for (spec, run) in set.runs.iter().zip(runs) {
        let (aerotouch_proto::ForceProfile::Sine { period_s, .. }, Some(t0), Some(m)) =
            (&spec.scenario.profile, run.t0_s, run.metrics_true)
        else {
            continue;
        };
        if run.outcome != Outcome::Ok || run.label.starts_with("paper loop") {
            continue;
        }
        let w = spec.scenario.window;
        let Some(split) =
            crate::response::split_error(&run.trace, 1.0 / period_s, t0 + w.start_s, t0 + w.end_s, BAND_HZ)
        else {
            continue;
        };
        let key = group_key(&run.label);
        match groups.iter_mut().find(|(k, _, _)| k == key) {
            Some((_, v, mu)) => {
                v.push(split);
                mu.push(m.mean_abs_error_n);
            }
            None => groups.push((key.to_string(), vec![split], vec![m.mean_abs_error_n])),
        }
    }
    if groups.is_empty() {
        return;
    }
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    let of = |splits: &[crate::response::ErrorSplit], f: fn(&crate::response::ErrorSplit) -> f64| {
        mean(&splits.iter().map(f).collect::<Vec<_>>())
    };
    if !explain {
        let _ = writeln!(
            s,
            "The true-force error split as in the tilt sweep above, averaged over the trials:\n"
        );
    } else {
        let _ = writeln!(
            s,
            "Where the true-force error of our force path lies. Each trial's true force is fitted at f_d's own \
             frequency (mean and sinusoid, least squares over the window): the part of e_f at that frequency is the \
             loop's gain and phase there (f_d minus the fit); the rest (f minus the fit) is what the loop adds on its \
             own, with the share of its variance between {} and {} Hz, the band of the contact mode that the \
             frequency response below peaks in. Each part as a mean |·| like μ (they do not add up to μ), averaged \
             over the trials:\n",
            BAND_HZ.0, BAND_HZ.1
        );
    }
    let _ = writeln!(
        s,
        "| variant | gain at f_d's frequency | phase [deg] | μ true [N] | μ at f_d's frequency [N] | μ of the rest [N] | rest in {}–{} Hz |\n\
         |---|---|---|---|---|---|---|",
        BAND_HZ.0, BAND_HZ.1
    );
    let mut worse_rest = Vec::new();
    for (key, splits, mus) in &groups {
        let profile = of(splits, |x| x.mu_profile_n);
        let rest = of(splits, |x| x.mu_rest_n);
        let _ = writeln!(
            s,
            "| {key} | {:.3} | {:+.1} | {:.3} | {profile:.3} | {rest:.3} | {:.0} % |",
            of(splits, |x| x.at_profile.gain),
            of(splits, |x| x.at_profile.phase_deg),
            mean(mus),
            100.0 * of(splits, |x| x.rest_band_share),
        );
        if rest > profile {
            worse_rest.push(format!("`{key}`"));
        }
    }
    let list = |v: &[String]| if v.is_empty() { "none".to_string() } else { v.join(", ") };
    let _ = writeln!(
        s,
        "\nThe rest is the larger part on: {}. A positive phase is a lead: f runs ahead of f_d.\n",
        list(&worse_rest)
    );
}

/// The frequency response of the `frequency-response` runs (a sine each, fitted over its
/// window), per variant (the label before its last ", ": "paper loop, 0.5 Hz"; a bare
/// "0.5 Hz" is the default force path), with the true μ of each run and the −3 dB
/// bandwidth.
fn response_table(s: &mut String, set: &ScenarioSet, runs: &[RunResult]) {
    type Row = (crate::response::ResponsePoint, Option<f64>);
    let mut variants: Vec<(String, Vec<Row>)> = Vec::new();
    let mut missing = Vec::new();
    for (spec, run) in set.runs.iter().zip(runs) {
        let aerotouch_proto::ForceProfile::Sine { period_s, .. } = spec.scenario.profile else {
            continue;
        };
        let w = spec.scenario.window;
        let variant = run.label.rsplit_once(", ").map_or("default force path", |(v, _)| v);
        match crate::response::of_run(run, 1.0 / period_s, (w.start_s, w.end_s)) {
            Some(p) if run.outcome == Outcome::Ok => {
                let row = (p, run.metrics_true.map(|m| m.mean_abs_error_n));
                match variants.iter_mut().find(|(k, _)| k == variant) {
                    Some((_, v)) => v.push(row),
                    None => variants.push((variant.to_string(), vec![row])),
                }
            }
            _ => missing.push(format!("`{}` ({})", run.label, run.outcome.label())),
        }
    }
    let hz = |f: f64| {
        let t = format!("{f:.3}");
        t.trim_end_matches('0').trim_end_matches('.').to_string()
    };
    for (variant, rows) in &variants {
        let _ = writeln!(
            s,
            "**{variant}**\n\n| f [Hz] | \\|f/f_d\\| [dB] | phase [deg] | μ true [N] |\n|---|---|---|---|"
        );
        for (p, mu) in rows {
            let mu = mu.map_or("–".to_string(), |m| format!("{m:.3}"));
            let _ = writeln!(
                s,
                "| {} | {:.2} | {:.1} | {mu} |",
                hz(p.frequency_hz),
                p.gain_db(),
                p.phase_deg
            );
        }
        let points: Vec<_> = rows.iter().map(|(p, _)| *p).collect();
        let band = |f: Option<f64>| f.map_or("above the highest frequency".to_string(), |b| format!("{b:.2} Hz"));
        let bw = band(crate::response::bandwidth_hz(&points));
        let flat = band(crate::response::flat_band_hz(&points));
        let peak = crate::response::peak(&points).map_or("–".to_string(), |p| {
            format!("{:.1} dB at {} Hz", p.gain_db(), hz(p.frequency_hz))
        });
        let _ = writeln!(
            s,
            "\n−3 dB bandwidth: {bw}. f follows f_d within ±3 dB up to {flat}; the largest gain is {peak}.\n"
        );
    }
    if !missing.is_empty() {
        let _ = writeln!(
            s,
            "Not fitted (did not track through the window): {}.\n",
            missing.join(", ")
        );
    }
}

fn heading(s: &mut String, title: &str, set: &ScenarioSet) {
    let _ = writeln!(s, "## {title} — `{}`\n\n{}.\n", set.name, set.description);
}

fn window_note(s: &mut String, set: &ScenarioSet) {
    let w = &set.runs[0].scenario.window;
    let _ = writeln!(s, "Metric window: t0 + {} s to t0 + {} s.\n", w.start_s, w.end_s);
}

/// The λ3 sweep beside the 1-D check of docs/control-law.md, and the trend, both as computed.
fn lambda3_notes(md: &mut String, rs: &[RunResult]) {
    let mu_true = |label: &str| {
        rs.iter()
            .find(|r| r.label == label)
            .and_then(|r| r.metrics_true)
            .map_or("–".to_string(), |m| format!("{:.3}", m.mean_abs_error_n))
    };
    let _ = write!(
        md,
        "The 1-D check of these gains (docs/control-law.md) (velocity-tracking lag 0.1 s, k_e = 100 N/m) predicts \
         μ = 0.087 / 0.071 / 0.016 N for λ3 = 0 / 1e-2 / 1e-1; the simulated vehicle gives true-force \
         μ = {} / {} / {} N.",
        mu_true("l3=0"),
        mu_true("l3=1e-2"),
        mu_true("l3=1e-1"),
    );
    let mut by_lambda3: Vec<(f64, f64)> = rs
        .iter()
        .filter_map(|r| r.metrics_true.map(|m| (r.gains.lambda3, m.mean_abs_error_n)))
        .collect();
    by_lambda3.sort_by(|a, b| a.0.total_cmp(&b.0));
    let monotone = by_lambda3.windows(2).all(|w| w[1].1 <= w[0].1);
    if let (Some(first), Some(last)) = (by_lambda3.first(), by_lambda3.last()) {
        let trend = if monotone {
            "falls with every step of λ3"
        } else {
            "does not fall with every step of λ3"
        };
        let _ = write!(
            md,
            " True-force μ {trend}: {:.3} N at λ3 = {} to {:.3} N at λ3 = {}.",
            first.1, first.0, last.1, last.0
        );
    }
    if let Some((f, fd)) = rs.iter().find(|r| r.label == "l3=1e-1").and_then(track_peaks) {
        let verb = if f > fd { "overshoots" } else { "stays below" };
        let _ = write!(
            md,
            " With λ3 = 1e-1 the true force peaks at {f:.2} N: it {verb} f_d's peak of {fd:.2} N."
        );
    }
    let _ = writeln!(md, "\n");
}

/// What happened around the recontact scenario's gust, from the run's events and trace.
fn recontact_note(md: &mut String, set: &ScenarioSet, r: &RunResult) {
    let gust = set.runs[0].scenario.world.disturbances.first();
    let left_track = r.events.iter().find(|e| e.from == aerotouch_proto::Mode::Track);
    let off = r.metrics_true.map_or(0.0, |m| m.contact_lost_s);
    if let Some(g) = gust {
        let _ = write!(
            md,
            "A {:.1} N gust from t = {} s for {} s took the tool off the surface for {off:.2} s of the window. ",
            nalgebra::Vector3::from(g.force_n).norm(),
            g.start_s,
            g.duration_s
        );
    }
    let _ = match left_track {
        Some(e) => writeln!(
            md,
            "The loop left track at t = {:.2} s ({}).\n",
            e.t_s,
            e.reason.as_str()
        ),
        None => writeln!(md, "The loop never left track.\n"),
    };
}

/// The supervisor's part of each run: when it took over, the ramp-down it flew, and the
/// detachment after it (from the run's trips, events and trace).
fn supervisor_table(md: &mut String, runs: &[RunResult]) {
    let _ = writeln!(
        md,
        "| run | true μ [N] | outcome | took over (τ, s) | f_d at the trip → its peak → at the retreat [N] | ramp [s] | largest true \\|e_f\\| in the ramp [N] | tool off the surface (τ, s) |"
    );
    let _ = writeln!(md, "|---|---|---|---|---|---|---|---|");
    for r in runs {
        let mu = r
            .metrics_true
            .map_or("–".into(), |m| format!("{:.3}", m.mean_abs_error_n));
        let (Some(t0), Some(trip)) = (r.t0_s, r.trips.first()) else {
            let _ = writeln!(md, "| {} | {} | {} | none | | | | |", r.label, mu, r.outcome.label());
            continue;
        };
        let retreat = r
            .events
            .iter()
            .find(|e| e.from == aerotouch_proto::Mode::Track && e.t_s >= trip.t_s);
        let ramp: Vec<&crate::runner::TraceRow> = r
            .trace
            .iter()
            .filter(|row| row.control.time_s >= trip.t_s && retreat.is_none_or(|e| row.control.time_s < e.t_s))
            .collect();
        let f_at =
            |row: Option<&&crate::runner::TraceRow>| row.map_or("-".into(), |row| format!("{:.2}", row.control.f_d_n));
        let worst = ramp
            .iter()
            .map(|row| (row.control.f_d_n - row.truth.force_n).abs())
            .fold(None, |m: Option<f64>, e| Some(m.map_or(e, |m| m.max(e))));
        let off = retreat.and_then(|e| {
            r.trace
                .iter()
                .find(|row| row.control.time_s >= e.t_s && row.truth.force_n <= 0.0)
        });
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.2} ({}) | {} → {:.2} → {} | {} | {} | {} |",
            r.label,
            mu,
            r.outcome.label(),
            trip.t_s - t0,
            trip.trip.as_str(),
            f_at(ramp.first()),
            ramp.iter().map(|row| row.control.f_d_n).fold(f64::NAN, f64::max),
            f_at(ramp.last()),
            retreat.map_or("-".into(), |e| format!("{:.2}", e.t_s - trip.t_s)),
            worst.map_or("-".into(), |w| format!("{w:.3}")),
            off.map_or("-".into(), |row| format!("{:.2}", row.control.time_s - t0)),
        );
    }
    let _ = writeln!(md);
}

/// Builds every file of the page: path relative to the page's directory → contents.
/// The haptic runs: the whole loop against the operator's intent, and what the hand and
/// the energy balance saw.
fn haptic_table(s: &mut String, runs: &[RunResult]) {
    let _ = writeln!(
        s,
        "| run | M true [N] | μ true [N] | reflected − contact rms [N] | handle speed rms [mm/s] | f_d ripple [N] | force ripple [N] | contact lost | min W [mJ] | dissipated [mJ] | outcome |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
    let n = |v: Option<f64>, k: f64, d: usize| v.map_or("–".to_string(), |v| format!("{:.d$}", v * k));
    for r in runs {
        let Some(h) = r.haptic.as_ref().map(|h| h.summary) else {
            continue;
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} | {} % | {:.1} | {:.1} | {} |",
            r.label,
            n(r.metrics_true.map(|m| m.max_abs_error_n), 1.0, 3),
            n(r.metrics_true.map(|m| m.mean_abs_error_n), 1.0, 3),
            n(h.reflected_error_rms_n, 1.0, 3),
            n(h.speed_rms_mps, 1e3, 1),
            n(h.f_d_ripple_n, 1.0, 3),
            n(h.force_ripple_n, 1.0, 3),
            n(h.contact_lost_share, 100.0, 1),
            h.min_observed_j * 1e3,
            h.dissipated_j * 1e3,
            r.outcome.label()
        );
    }
    let _ = writeln!(s);
}

pub fn build(jobs: Option<usize>) -> Result<BTreeMap<String, String>> {
    let mut files = BTreeMap::new();
    let mut sets: BTreeMap<&str, (ScenarioSet, Vec<RunResult>)> = BTreeMap::new();
    for name in SCENARIOS {
        let set = scenario::load(name, None)?;
        let started = std::time::Instant::now();
        let results = run_set(&set, jobs, true, crate::runner::RunOptions::default())?;
        eprintln!(
            "{name}: {} run(s) in {:.1} s",
            set.runs.len(),
            started.elapsed().as_secs_f64()
        );
        sets.insert(name, (set, results));
    }
    let plot = |files: &mut BTreeMap<String, String>, md: &mut String, name: &str, true_force: bool| {
        let (set, rs) = &sets[name];
        let rel = format!("results/{name}.svg");
        files.insert(rel.clone(), report::overlay_figure(&set.name, rs, true_force).to_svg());
        let _ = writeln!(md, "![{name}]({rel})\n");
    };

    let mut md = String::new();
    let _ = writeln!(md, "# Results: the paper's experiments in the lockstep simulator\n");
    let _ = writeln!(
        md,
        "Every number and plot on this page comes from one command, run on the built-in scenario files in \
         `sim/scenarios/`, deterministically (same seed, same trace, bit for bit):\n\n\
         ```sh\ncargo run --bin aerotouch-sim -- results          # rewrites docs/results.md and docs/results/*.svg\n\
         cargo run --bin aerotouch-sim -- results --check  # regenerates in memory, fails if this page is stale (CI runs it)\n```\n\n\
         Each section names its scenario: `cargo run --bin aerotouch-sim -- run --scenario NAME` prints the same numbers \
         as a table (`--json FILE` and `--out DIR` add the JSON report, the CSV traces and per-run plots).\n"
    );
    let world = WorldConfig::default();
    let _ = writeln!(
        md,
        "**The camera.** Unless a section says otherwise the loop runs on pixels: the simulator renders each \
         {}×{} frame and the agent's OpenCV extractor finds the four points (`vision/src`); \
         `world.camera.mode = \"points\"` hands over projected points instead, and the vision section below \
         compares the two.\n",
        world.camera.intrinsics.width_px, world.camera.intrinsics.height_px
    );
    let _ = writeln!(
        md,
        "**What the numbers are.** M = max |e_f|, μ = mean |e_f|, σ = standard deviation of |e_f| over the window, \
         e_f = f_d − f, as the paper computes them, on the raw measured force (the simulated sensor has σ = {} N of \
         noise, sampled at {} Hz). The *true* columns are the same on the simulator's noise-free contact force; \
         \"off surface\" is the time the tool was not touching inside the window. The world and the controller are \
         the defaults of `sim/scenarios/default.toml` ({} kg vehicle under PX4's attitude and rate controllers with its S500 gains, 2-DOF arm \
         with a PTFE-capped tool of friction {} on the board, whiteboard with k_e = {} N/m, {} fps camera with {} ms \
         latency) unless a scenario says otherwise.\n",
        world.force_sensor.noise_n,
        world.force_sensor.rate_hz,
        world.vehicle.mass_kg,
        world.surface.friction,
        world.surface.stiffness_npm,
        world.camera.rate_hz,
        world.camera.latency_s * 1e3,
    );

    crashes(&mut md, &sets, &world);

    // Reproducibility, beside Table III.
    {
        let (set, rep) = &sets["reproducibility-markers"];
        heading(&mut md, "Reproducibility (paper Table III)", set);
        window_note(&mut md, set);
        let of = |rs: &[RunResult], true_force: bool| -> Vec<Metrics> {
            rs.iter()
                .filter_map(|r| if true_force { r.metrics_true } else { r.metrics })
                .collect()
        };
        let (first, second) = rep.split_at(rep.len().min(5));
        let _ = writeln!(md, "| | M [N] | μ [N] | σ [N] |\n|---|---|---|---|");
        for (label, m, mu, sd) in PAPER_TABLE_III.iter().take(2) {
            let _ = writeln!(md, "| paper, real flight: {label} | {m:.3} | {mu:.3} | {sd:.3} |");
        }
        for (label, rs) in [("trials 1–5 (avg)", first), ("trials 6–10 (avg)", second)] {
            let _ = writeln!(
                md,
                "| ours, measured force: {label} | {} |",
                m3(mean_metrics(&of(rs, false)))
            );
            let _ = writeln!(
                md,
                "| ours, true force: {label} | {} |",
                m3(mean_metrics(&of(rs, true)))
            );
        }
        for (label, m, mu, sd) in PAPER_TABLE_III.iter().skip(2) {
            let _ = writeln!(md, "| paper, real flight: {label} | {m:.3} | {mu:.3} | {sd:.3} |");
        }
        let (_, grid) = &sets["reproducibility-grid"];
        for r in grid {
            let _ = writeln!(
                md,
                "| ours, measured (true force): grid `{}` | {} ({}) | {} |",
                r.label,
                r.metrics.map_or("–".into(), |m| format!("{:.3}", m.max_abs_error_n)),
                r.metrics_true
                    .map_or("–".into(), |m| format!("{:.3}", m.max_abs_error_n)),
                match (r.metrics, r.metrics_true) {
                    (Some(m), Some(t)) => format!(
                        "{:.3} ({:.3}) | {:.3} ({:.3})",
                        m.mean_abs_error_n, t.mean_abs_error_n, m.std_abs_error_n, t.std_abs_error_n
                    ),
                    _ => "– | –".into(),
                }
            );
        }
        let (_, literal) = &sets["reproducibility-paper-loop"];
        for (key, rs) in groups(literal) {
            let measured: Vec<Metrics> = rs.iter().filter_map(|r| r.metrics).collect();
            let truth: Vec<Metrics> = rs.iter().filter_map(|r| r.metrics_true).collect();
            let _ = writeln!(
                md,
                "| the paper's literal loop (`force_path = \"paper\"`), measured force: {key}, {} trials (avg) | {} |",
                rs.len(),
                m3(mean_metrics(&measured))
            );
            let _ = writeln!(
                md,
                "| the paper's literal loop, true force: {key}, {} trials (avg) | {} |",
                rs.len(),
                m3(mean_metrics(&truth))
            );
        }
        let _ = writeln!(md);
        let failed = did_not_track(literal);
        if !failed.is_empty() {
            let _ = writeln!(
                md,
                "The paper's literal loop did not track through the window in: {} (`reproducibility-paper-loop`).\n",
                failed.join(", ")
            );
        }
        grid_note(&mut md, grid, &sets["sensitivity-tilt"].1);
        let _ = writeln!(
            md,
            "Per trial (the trials differ in their seed: take-off jitter and every noise stream):\n"
        );
        run_table(&mut md, rep);
        plot(&mut files, &mut md, "reproducibility-markers", false);
        let best = rep.iter().filter(|r| r.metrics.is_some()).min_by(|a, b| {
            let key = |r: &RunResult| r.metrics.map_or(f64::INFINITY, |m| m.mean_abs_error_n);
            key(a).total_cmp(&key(b))
        });
        if let Some(best) = best {
            let tilt = set.runs[0].scenario.world.surface.tilt_deg;
            files.insert(
                "results/reproducibility-best.svg".into(),
                report::run_figure(&set.name, best, tilt).to_svg(),
            );
            let cm = |m: Option<f64>| m.map_or("–".into(), |m| format!("{:.1} cm", m * 100.0));
            let w = set.runs[0].scenario.window;
            let swing = cm(depth_swing(best, None));
            let in_window = cm(depth_swing(best, Some((w.start_s, w.end_s))));
            let _ = writeln!(
                md,
                "The best trial (`{}`, lowest measured μ) in detail, as the paper's Fig. 8: the force, s_z against \
                 s_z,d, the feature errors e_s,t and e_s,r, and φ2 + θ2 settling at the board's {tilt}°. In track \
                 s_z,d is up to {swing} from s_z ({in_window} inside the metric window): the gap through which the \
                 filter → IBVS → p_Ib,d chain presses, on top of the force feed-forward.\n\n\
                 ![best trial](results/reproducibility-best.svg)\n",
                best.label
            );
        }
    }

    {
        let (set, rs) = &sets["reproducibility-grid"];
        heading(&mut md, "Reproducibility on the grid board (paper Fig. 9)", set);
        window_note(&mut md, set);
        run_table(&mut md, rs);
        vision_table(&mut md, rs);
        plot(&mut files, &mut md, "reproducibility-grid", true);
    }

    {
        let (set, rs) = &sets["vision-cost"];
        heading(&mut md, "Pixels against points: the cost of vision", set);
        window_note(&mut md, set);
        let cam = &set.runs[0].scenario.world.camera;
        let _ = writeln!(
            md,
            "In pixels mode every frame is rendered ({}×{}, {} ms exposure with the motion blur it causes, optics \
             blur σ = {} px, light gradient and vignetting, read noise σ = {} DN and shot noise) and the agent's \
             OpenCV extractor finds the four points; in points mode the camera hands over the projected points \
             with σ = {} px of noise. The vision columns compare every point the extractor reported with where the \
             point really was at mid-exposure. Averages over the five seeds of each group:\n",
            cam.intrinsics.width_px,
            cam.intrinsics.height_px,
            cam.exposure_s * 1e3,
            cam.blur_px,
            cam.read_noise_dn,
            cam.pixel_noise_px,
        );
        group_table(&mut md, rs);
        vision_table(&mut md, rs);
    }

    {
        let (set, rs) = &sets["sensitivity-tilt"];
        heading(&mut md, "Sensitivity: the board's tilt", set);
        window_note(&mut md, set);
        group_table(&mut md, rs);
        ranking(&mut md, rs);
        error_split_table(&mut md, set, rs, true);
        plot(&mut files, &mut md, "sensitivity-tilt", true);
    }

    {
        let (set, rs) = &sets["long-press"];
        heading(&mut md, "Long presses", set);
        window_note(&mut md, set);
        group_table(&mut md, rs);
    }

    {
        let (set, rs) = &sets["error-sources"];
        heading(&mut md, "Where the error comes from", set);
        window_note(&mut md, set);
        group_table(&mut md, rs);
        error_split_table(&mut md, set, rs, false);
    }

    {
        let (set, rs) = &sets["align-yawed"];
        heading(&mut md, "Align on a yawed board", set);
        window_note(&mut md, set);
        run_table(&mut md, rs);
        ranking(&mut md, rs);
    }

    {
        let (set, rs) = &sets["filter-variants"];
        heading(&mut md, "The two choices in eq. 11", set);
        window_note(&mut md, set);
        let _ = writeln!(
            md,
            "Eq. 16's sign is a typo (docs/control-law.md): with the IBVS law of eq. 12 the error obeys ė_s = −k1·e_s, so the \
             printed stiffness −k1(b_d + k1·m_d) does not cancel as the proof of Theorem 2 assumes; \
             +k1(b_d − k1·m_d) does. We use the consistent one by default (every other section) and keep the \
             printed one as `controller.filter.stiffness = \"printed\"`: with a vehicle that lags its setpoint \
             the printed term is positive feedback on s_z,d − s_z. The z_f0 offset of eq. 11 is the other choice \
             (`controller.filter.offset`): as printed it leaves e_f = z_f0/λ1 until λ2 removes it, so the \
             default is without it (compare the rows below). Averages over the trials:\n"
        );
        group_table(&mut md, rs);
    }

    for (name, title, true_force) in [
        (
            "comparison-sine",
            "Comparison, sinusoidal profile (paper Fig. 10)",
            true,
        ),
        (
            "comparison-trapezoid",
            "Comparison, smoothed trapezoid (paper Fig. 11)",
            true,
        ),
        ("lambda3-sweep", "The λ3 trend (paper Figs. 10–11)", true),
    ] {
        let (set, rs) = &sets[name];
        heading(&mut md, title, set);
        window_note(&mut md, set);
        run_table(&mut md, rs);
        ranking(&mut md, rs);
        if name == "lambda3-sweep" {
            lambda3_notes(&mut md, rs);
        }
        plot(&mut files, &mut md, name, true_force);
    }

    {
        let (set, rs) = &sets["recontact"];
        heading(&mut md, "Re-contact after a detachment (Theorem 1)", set);
        window_note(&mut md, set);
        run_table(&mut md, rs);
        if let Some(r) = rs.first() {
            let tilt = set.runs[0].scenario.world.surface.tilt_deg;
            files.insert(
                "results/recontact.svg".into(),
                report::run_figure(&set.name, r, tilt).to_svg(),
            );
            recontact_note(&mut md, set, r);
            let _ = writeln!(md, "![recontact](results/recontact.svg)\n");
        }
    }

    {
        let (set, rs) = &sets["push"];
        heading(&mut md, "Pushes while pressing", set);
        window_note(&mut md, set);
        push_table(&mut md, set, rs);
    }

    {
        let (set, rs) = &sets["wind"];
        heading(&mut md, "Wind and turbulence while pressing", set);
        window_note(&mut md, set);
        group_table(&mut md, rs);
        let failed = did_not_track(rs);
        if failed.is_empty() {
            let _ = writeln!(md, "Every run tracked through its window.\n");
        } else {
            let _ = writeln!(md, "Did not track through the window: {}.\n", failed.join(", "));
        }
        plot(&mut files, &mut md, "wind", true);
    }

    {
        let (set, rs) = &sets["supervisor-stream-loss"];
        heading(&mut md, "The supervisor in the loop: a lost f_d stream", set);
        let lost = set.runs.iter().find(|r| r.scenario.reference.stop_after_s.is_some());
        window_note(&mut md, set);
        let _ =
            writeln!(
            md,
            "Every run on this page flies through the agent's supervisor, as on the vehicle: the scenario's profile \
             reaches it as a profile command (every other section) or, here, also as the ground's 50 Hz stream of \
             samples (each held at most {} s). With the stream cut, the supervisor waits out the last sample's hold, \
             ramps f_d from where it is to the release force with the C⁴ shaper (stage time constant {} s), then \
             commands the retreat; a profile's end (the profile-command rows) is ramped down the same way. \
             The lost-stream runs are scored on t0 + {} s to t0 + {} s, before the cut.\n",
            set.runs[0].scenario.reference.hold_s.min(set.runs[0].scenario.supervisor.max_hold_s),
            set.runs[0].scenario.supervisor.ramp_tau_s,
            lost.map_or(f64::NAN, |r| r.scenario.window.start_s),
            lost.map_or(f64::NAN, |r| r.scenario.window.end_s),
        );
        group_table(&mut md, rs);
        supervisor_table(&mut md, rs);
    }

    {
        let (set, rs) = &sets["risate-disturbances"];
        heading(&mut md, "RISATE against the baseline, on disturbances", set);
        window_note(&mut md, set);
        let _ = writeln!(
            md,
            "The same loop and the same gains in every column; only λ2 and λ3 differ (the baseline is \
             eq. 11 with λ2 = λ3 = 0). The window starts 5 s after contact, past the touch-down transient \
             that dominates the paper's comparison windows above. Averages over the trials:\n"
        );
        risate_table(&mut md, rs);
    }
    {
        let (set, rs) = &sets["frequency-response"];
        heading(&mut md, "The force loop's frequency response", set);
        let _ = writeln!(
            md,
            "Each run flies one sine; the true force and f_d are fitted at the sine's frequency over whole \
             periods after the loop has settled (each run's window), means removed; μ true is the run's \
             mean |f_d − f| over the same window, the loop's own oscillation included. The variants \
             (`controller.position.lever_feedforward`, `attitude_delay_s`, `spring_feedforward`, \
             `contact_inertia_feedforward`, `attitude_stiffness_nm_per_rad`, `contact_velocity_lead_s`, \
             `thrust_direction_tau_s`, `contact_kv`) show what changed and what limits the bandwidth: \
             docs/control-law.md, \"What limits the force loop's bandwidth\".\n"
        );
        response_table(&mut md, set, rs);
    }

    {
        let (set, rs) = &sets["haptic-delay"];
        heading(&mut md, "Haptic teleoperation over a delayed, lossy link", set);
        window_note(&mut md, set);
        let _ = writeln!(
            md,
            "A simulated operator's hand on a simulated 1 kHz device means f_sine from the touch-down it sees; \
             the handle's displacement sets f_d (through the ground's C⁴ shaper), the hand feels half the \
             contact force, and the link delays both ways by half the round trip and loses stream samples and \
             force reports (docs/haptics.md). M and μ true are against the operator's intent, so they are the whole \
             loop's, hand included. \"no PC\": the passivity controller off, its observer still counting W = \
             Σ −F·v·Δt at the handle; with it, W is held above −{:.0} mJ. Ripple is what moves faster than about 1 Hz \
             (RMS about a 1 s moving mean); contact lost is the window's share.\n",
            set.runs[0].scenario.haptic.passivity.energy_bound_j * 1e3
        );
        haptic_table(&mut md, rs);
        // The case for the controller: at 300 ms with 10 % loss, without it the vehicle
        // bounces off the board and aborts; with it, it stays on.
        let with = rs.iter().find(|r| r.label == "300 ms, 10 % loss");
        let without = rs.iter().find(|r| r.label == "300 ms, 10 % loss, no PC");
        if let (Some(a), Some(b)) = (with, without) {
            let rel = "results/haptic-delay.svg".to_string();
            files.insert(rel.clone(), report::haptic_figure(&set.name, a, b).to_svg());
            let _ = writeln!(
                md,
                "At 300 ms round trip with 10 % loss, with the controller and without it: the operator's intent \
                 and the true contact force, the energy balance W at the handle, and the handle's displacement.\n\n\
                 ![haptic-delay]({rel})\n"
            );
        }
    }

    for (name, title) in [
        ("sensitivity-position", "Sensitivity: the position loop's stiffness"),
        ("sensitivity-stiffness", "Sensitivity: the surface's stiffness"),
        ("sensitivity-friction", "Sensitivity: the tip's friction"),
        (
            "sensitivity-attitude",
            "Sensitivity: the flight controller's attitude stiffness",
        ),
    ] {
        let (set, rs) = &sets[name];
        heading(&mut md, title, set);
        window_note(&mut md, set);
        run_table(&mut md, rs);
        ranking(&mut md, rs);
        plot(&mut files, &mut md, name, true);
    }

    files.insert("results.md".into(), md);
    Ok(files)
}

pub fn results_command(args: &ResultsArgs) -> Result<i32> {
    let files = build(args.jobs)?;
    if args.check {
        let mut stale = Vec::new();
        for (rel, content) in &files {
            let path = args.dir.join(rel);
            match std::fs::read_to_string(&path) {
                Ok(on_disk) if on_disk == *content => {}
                Ok(_) => stale.push(format!("{} differs", path.display())),
                Err(_) => stale.push(format!("{} is missing", path.display())),
            }
        }
        if stale.is_empty() {
            println!("{} files in {} are up to date", files.len(), args.dir.display());
            return Ok(0);
        }
        for s in &stale {
            eprintln!("stale: {s}");
        }
        eprintln!("regenerate with `cargo run --bin aerotouch-sim -- results`");
        return Ok(1);
    }
    for (rel, content) in &files {
        let path = args.dir.join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
        std::fs::write(&path, content).with_context(|| format!("writing {}", path.display()))?;
    }
    println!("wrote {} files under {}", files.len(), args.dir.display());
    Ok(0)
}
