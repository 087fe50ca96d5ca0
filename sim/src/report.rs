//! What a run leaves behind: the human table, the JSON of the contract in docs/design.md, the
//! CSV trace and the plots.

use crate::metrics::Metrics;
use crate::plot::{Figure, Panel, Series, PALETTE};
use crate::runner::{RunResult, TraceRow};
use crate::scenario::ScenarioSet;
use aerotouch_control::filter::{FilterVariant, OffsetTerm};
use serde_json::{json, Value};
use std::fmt::Write as _;
use std::io::{self, Write};

pub fn filter_name(v: FilterVariant) -> &'static str {
    match v {
        FilterVariant::Risate => "risate",
        FilterVariant::Baseline => "baseline",
    }
}

pub fn offset_name(o: OffsetTerm) -> &'static str {
    match o {
        OffsetTerm::ZF0 => "z_f0",
        OffsetTerm::None => "none",
    }
}

fn metrics_json(m: &Option<Metrics>) -> Value {
    match m {
        Some(m) => json!({
            "max_abs_error_n": m.max_abs_error_n,
            "mean_abs_error_n": m.mean_abs_error_n,
            "std_abs_error_n": m.std_abs_error_n,
            "contact_lost_s": m.contact_lost_s,
        }),
        None => Value::Null,
    }
}

/// The JSON report (the contract in docs/design.md, plus per-run details).
pub fn json_report(set: &ScenarioSet, results: &[RunResult], wall_s: f64) -> Value {
    let runs: Vec<Value> = results
        .iter()
        .zip(&set.runs)
        .map(|(r, spec)| {
            json!({
                "label": r.label,
                "file_stem": slug(&r.label),
                "filter": filter_name(r.filter),
                "offset": offset_name(r.offset),
                "stiffness": spec.scenario.controller.filter.stiffness,
                "gains": r.gains,
                "seed": r.seed,
                "t0_s": r.t0_s,
                "window_s": [spec.scenario.window.start_s, spec.scenario.window.end_s],
                "outcome": r.outcome,
                "metrics": metrics_json(&r.metrics),
                "metrics_true": metrics_json(&r.metrics_true),
                "events": r.events,
                "supervisor_trips": r.trips,
                "counters": r.counters,
                "sim_s": r.sim_s,
                "wall_s": r.wall_s,
            })
        })
        .collect();
    json!({
        "scenario": set.name,
        "seed": set.seed,
        "sim_s": results.iter().map(|r| r.sim_s).sum::<f64>(),
        "wall_s": wall_s,
        "runs": runs,
    })
}

fn cell(m: &Option<Metrics>) -> String {
    match m {
        Some(m) => format!(
            "{:>6.3} {:>6.3} {:>6.3} {:>5.2}",
            m.max_abs_error_n, m.mean_abs_error_n, m.std_abs_error_n, m.contact_lost_s
        ),
        None => format!("{:>6} {:>6} {:>6} {:>5}", "-", "-", "-", "-"),
    }
}

/// The human table: one row per run, measured and true-force metrics side by side.
pub fn table(results: &[RunResult]) -> String {
    let width = results.iter().map(|r| r.label.len()).max().unwrap_or(5).max(5);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:width$}  {:8} {:>8} {:>8} | {:^27} | {:^27} | outcome",
        "run", "filter", "lambda2", "lambda3", "measured: M  mu  sigma lost", "true: M  mu  sigma lost"
    );
    for r in results {
        let _ = writeln!(
            s,
            "{:width$}  {:8} {:>8.3} {:>8.0e} | {} | {} | {}",
            r.label,
            filter_name(r.filter),
            r.gains.lambda2,
            r.gains.lambda3,
            cell(&r.metrics),
            cell(&r.metrics_true),
            r.outcome.label()
        );
    }
    s
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.6}")).unwrap_or_default()
}

/// IBVS's camera twist as six columns (empty when it did not run).
fn twist(v: Option<[f64; 6]>) -> String {
    match v {
        Some(t) => t.map(|x| format!("{x:.5}")).join(","),
        None => ",,,,,".into(),
    }
}

/// The trace as CSV; `t_rel_s` is the time from first contact (empty before any). Angles
/// in degrees here (for reading); the trace holds radians.
pub fn write_trace_csv(run: &RunResult, mut w: impl Write) -> io::Result<()> {
    writeln!(
        w,
        "t_s,t_rel_s,mode,f_d_n,f_meas_n,f_true_n,s_z,s_z_d,e_st_x,e_st_y,e_st_z,e_sr_1,e_sr_2,e_sr_3,tool_pitch_deg,\
         p_d_x_m,p_d_y_m,p_d_z_m,p_x_m,p_y_m,p_z_m,roll_deg,pitch_deg,yaw_deg,theta1_deg,theta2_deg,thrust,\
         accel_cmd_x,accel_cmd_y,accel_cmd_z,dist_x,dist_y,dist_z,camera_depth_m,penetration_m,hull_clearance_m,in_contact,features_fresh,\
         v_c_x,v_c_y,v_c_z,w_c_x,w_c_y,w_c_z"
    )?;
    for r in &run.trace {
        let rel = run.t0_s.map(|t0| r.control.time_s - t0);
        let e3 = |e: Option<[f64; 3]>| match e {
            Some([a, b, c]) => format!("{a:.6},{b:.6},{c:.6}"),
            None => ",,".into(),
        };
        writeln!(
            w,
            "{:.3},{},{},{:.4},{:.4},{:.4},{},{:.6},{},{},{:.3},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.5},{:.4},{},{},{}",
            r.control.time_s,
            opt(rel),
            r.control.mode,
            r.control.f_d_n,
            r.control.force_n,
            r.truth.force_n,
            opt(r.control.s_z),
            r.control.s_z_d,
            e3(r.control.e_s_t),
            e3(r.control.e_s_r),
            r.truth.tool_pitch_rad.to_degrees(),
            r.control.p_d_m[0],
            r.control.p_d_m[1],
            r.control.p_d_m[2],
            r.truth.position_m[0],
            r.truth.position_m[1],
            r.truth.position_m[2],
            r.truth.rpy_rad[0].to_degrees(),
            r.truth.rpy_rad[1].to_degrees(),
            r.truth.rpy_rad[2].to_degrees(),
            r.truth.joints_rad[0].to_degrees(),
            r.truth.joints_rad[1].to_degrees(),
            r.control.thrust,
            r.control.accel_cmd_mps2[0],
            r.control.accel_cmd_mps2[1],
            r.control.accel_cmd_mps2[2],
            r.control.disturbance_mps2[0],
            r.control.disturbance_mps2[1],
            r.control.disturbance_mps2[2],
            r.truth.camera_depth_m,
            r.truth.penetration_m,
            r.truth.hull_clearance_m,
            u8::from(r.control.in_contact),
            u8::from(r.control.features_fresh),
            twist(r.control.camera_twist)
        )?;
    }
    Ok(())
}

/// A haptic run's figures on one line.
pub fn haptic_line(h: &crate::haptic::HapticSummary) -> String {
    let n = |v: Option<f64>, d: usize| v.map_or("-".to_string(), |v| format!("{v:.d$}"));
    format!(
        "haptic, round trip {:.0} ms, loss {:.0} %, passivity {}: f_d − intent rms {} N, reflected − contact rms {} N, \
         damping force rms {} N, ripple f_d {} N, force {} N, contact lost {} %, handle speed rms {} max {} m/s; \
         W ≥ {:.4} J, dissipated {:.3} J (damping {:.1} % of samples); lost {} up, {} down",
        h.round_trip_s * 1e3,
        h.loss * 100.0,
        if h.passivity { "on" } else { "off" },
        n(h.f_d_error_rms_n, 3),
        n(h.reflected_error_rms_n, 3),
        n(h.damping_force_rms_n, 3),
        n(h.f_d_ripple_n, 3),
        n(h.force_ripple_n, 3),
        n(h.contact_lost_share.map(|s| s * 100.0), 1),
        n(h.speed_rms_mps, 4),
        n(h.speed_max_mps, 3),
        h.min_observed_j,
        h.dissipated_j,
        h.pc_active_share * 100.0,
        h.samples_lost,
        h.reports_lost
    )
}

/// Two haptic runs side by side (with the passivity controller and without): the
/// operator's intent and the true contact force, W at the handle, and the handle's
/// displacement, from first contact.
pub fn haptic_figure(scenario: &str, with: &RunResult, without: &RunResult) -> Figure {
    let mut force = Panel::new("force [N]");
    let mut energy = Panel::new("W [mJ]");
    let mut handle = Panel::new("handle [mm]");
    for (run, color) in [(with, PALETTE[0]), (without, PALETTE[1])] {
        let (t0, rows) = contact_rows(run);
        let label = run.label.clone();
        force = force.with(
            Series::new(
                format!("{label}: true force"),
                color,
                series(&rows, t0, |r| Some(r.truth.force_n)),
            )
            .width(1.0),
        );
        let h: Vec<_> = run
            .haptic
            .iter()
            .flat_map(|h| &h.rows)
            .filter(|r| r.t_s >= t0 - 2.0)
            .collect();
        let at = |f: &dyn Fn(&crate::haptic::HapticRow) -> f64| -> Vec<(f64, f64)> {
            h.iter().map(|r| (r.t_s - t0, f(r))).collect()
        };
        energy = energy.with(Series::new(label.clone(), color, at(&|r| r.observed_j * 1e3)).width(1.0));
        handle = handle.with(Series::new(label, color, at(&|r| r.displacement_m * 1e3)).width(1.0));
    }
    let (t0, _) = contact_rows(with);
    let intent: Vec<(f64, f64)> = with
        .haptic
        .iter()
        .flat_map(|h| &h.rows)
        .filter(|r| r.t_s >= t0 - 2.0)
        .map(|r| (r.t_s - t0, r.intended_n))
        .collect();
    force = force.with(Series::new("intent", "#000000", intent).dashed().width(1.4));
    Figure {
        title: format!("{scenario}: {} and {}", with.label, without.label),
        x_label: "time from first contact t − t0 [s]".into(),
        panels: vec![force, energy, handle],
        width: 700.0,
        panel_height: 180.0,
    }
}

/// A haptic run's rows as CSV (one per control tick, beside the trace's).
pub fn write_haptic_csv(run: &RunResult, mut w: impl Write) -> io::Result<()> {
    writeln!(
        w,
        "t_s,t_rel_s,intended_n,f_d_sent_n,displacement_m,reflected_n,reflecting_contact,rendered_n,agent_in_contact,speed_mps,observed_j,alpha_nspm"
    )?;
    for r in run.haptic.iter().flat_map(|h| &h.rows) {
        let rel = run.t0_s.map(|t0| r.t_s - t0);
        writeln!(
            w,
            "{:.3},{},{:.4},{},{:.5},{:.4},{},{:.4},{},{:.5},{:.6},{:.3}",
            r.t_s,
            opt(rel),
            r.intended_n,
            opt(r.f_d_sent_n),
            r.displacement_m,
            r.reflected_n,
            u8::from(r.reflecting_contact),
            r.rendered_n,
            u8::from(r.agent_in_contact),
            r.speed_mps,
            r.observed_j,
            r.alpha_nspm
        )?;
    }
    Ok(())
}

/// Rows from 2 s before first contact to 2 s after the track ends, with time from t0.
fn contact_rows(run: &RunResult) -> (f64, Vec<&TraceRow>) {
    let t0 = run.t0_s.unwrap_or(0.0);
    let end = run
        .events
        .iter()
        .find(|e| e.from == aerotouch_proto::Mode::Track)
        .map_or(f64::INFINITY, |e| e.t_s);
    let rows = run
        .trace
        .iter()
        .filter(|r| r.control.time_s >= t0 - 2.0 && r.control.time_s <= end + 2.0)
        .collect();
    (t0, rows)
}

fn series(rows: &[&TraceRow], t0: f64, f: impl Fn(&TraceRow) -> Option<f64>) -> Vec<(f64, f64)> {
    rows.iter()
        .map(|r| (r.control.time_s - t0, f(r).unwrap_or(f64::NAN)))
        .collect()
}

/// One run, as the paper's Fig. 8: force, s_z, feature errors and the tool pitch.
pub fn run_figure(scenario: &str, run: &RunResult, tilt_deg: f64) -> Figure {
    let (t0, rows) = contact_rows(run);
    let in_track = |r: &TraceRow| r.control.mode == aerotouch_proto::Mode::Track;
    let f_d = series(&rows, t0, |r| in_track(r).then_some(r.control.f_d_n));
    let mut panels = vec![
        Panel::new("force [N]")
            .with(Series::new("f measured", "#9a9a9a", series(&rows, t0, |r| Some(r.control.force_n))).width(0.8))
            .with(Series::new(
                "f true",
                PALETTE[0],
                series(&rows, t0, |r| Some(r.truth.force_n)),
            ))
            .with(Series::new("f_d", "#000000", f_d).dashed()),
        Panel::new("s_z [m]")
            .with(Series::new("s_z", PALETTE[0], series(&rows, t0, |r| r.control.s_z)))
            .with(Series::new("s_z,d", PALETTE[1], series(&rows, t0, |r| Some(r.control.s_z_d))).dashed()),
    ];
    let mut e_t = Panel::new("e_s,t");
    let mut e_r = Panel::new("e_s,r [rad]");
    for (i, name) in ["1", "2", "3"].iter().enumerate() {
        e_t = e_t.with(Series::new(
            format!("e_s,t{name}"),
            PALETTE[i],
            series(&rows, t0, |r| r.control.e_s_t.map(|e| e[i])),
        ));
        e_r = e_r.with(Series::new(
            format!("e_s,r{name}"),
            PALETTE[i],
            series(&rows, t0, |r| r.control.e_s_r.map(|e| e[i])),
        ));
    }
    panels.push(e_t);
    panels.push(e_r);
    panels.push(
        Panel::new("φ2+θ2 [deg]")
            .with(Series::new(
                "φ2+θ2",
                PALETTE[0],
                series(&rows, t0, |r| Some(r.truth.tool_pitch_rad.to_degrees())),
            ))
            .with(Series::new("surface tilt", "#000000", series(&rows, t0, |_| Some(tilt_deg))).dashed()),
    );
    Figure {
        title: format!("{scenario}: {} (seed {})", run.label, run.seed),
        x_label: "time from first contact t − t0 [s]".into(),
        panels,
        width: 700.0,
        panel_height: 120.0,
    }
}

/// All runs of a scenario on one force plot (the desired force once, from the first run).
pub fn overlay_figure(scenario: &str, runs: &[RunResult], true_force: bool) -> Figure {
    let mut force = Panel::new(if true_force {
        "true force [N]"
    } else {
        "measured force [N]"
    });
    let mut s_z = Panel::new("s_z,d [m]");
    let many = runs.len() > PALETTE.len() - 1;
    for (i, run) in runs.iter().enumerate() {
        let (t0, rows) = contact_rows(run);
        let color = PALETTE[i % (PALETTE.len() - 1)];
        let label = match (many, i) {
            (true, 0) => format!("{} runs", runs.len()),
            (true, _) => String::new(),
            (false, _) => run.label.clone(),
        };
        let f = series(&rows, t0, |r| {
            Some(if true_force { r.truth.force_n } else { r.control.force_n })
        });
        force = force.with(
            Series::new(label.clone(), color, f)
                .width(if many { 0.8 } else { 1.2 })
                .opacity(if many { 0.6 } else { 1.0 }),
        );
        s_z = s_z.with(Series::new(label, color, series(&rows, t0, |r| Some(r.control.s_z_d))).width(0.8));
    }
    if let Some(first) = runs.first() {
        let (t0, rows) = contact_rows(first);
        let f_d = series(&rows, t0, |r| {
            (r.control.mode == aerotouch_proto::Mode::Track).then_some(r.control.f_d_n)
        });
        force = force.with(Series::new("f_d", "#000000", f_d).dashed().width(1.6));
    }
    Figure {
        title: format!("{scenario}: {} runs", runs.len()),
        x_label: "time from first contact t − t0 [s]".into(),
        panels: vec![force, s_z],
        width: 700.0,
        panel_height: 200.0,
    }
}

/// A file-name-safe version of a run label.
pub fn slug(label: &str) -> String {
    let mut s: String = label
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '.' || c == '-' {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect();
    while s.contains("__") {
        s = s.replace("__", "_");
    }
    s.trim_matches('_').to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slugs_are_file_names() {
        assert_eq!(slug("risate l3=1e-2"), "risate_l3_1e-2");
        assert_eq!(slug("trial #10"), "trial_10");
        assert_eq!(slug("baseline+z_f0"), "baseline_z_f0");
    }
}
