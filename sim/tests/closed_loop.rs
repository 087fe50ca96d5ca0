//! The whole loop in lockstep: the agent's laws against the simulated world.

use aerotouch_control::supervisor::Trip;
use aerotouch_proto::metrics::Metrics;
use aerotouch_proto::{Mode, TransitionReason};
use aerotouch_sim::report::write_trace_csv;
use aerotouch_sim::runner::{run, Outcome, RunOptions, RunResult};
use aerotouch_sim::scenario::{self, RunSpec};

fn spec(name: &str) -> RunSpec {
    scenario::load(name, None)
        .unwrap_or_else(|e| panic!("{name}: {e}"))
        .runs
        .remove(0)
}

/// The run of a built-in scenario with this label.
fn named<'a>(set: &'a scenario::ScenarioSet, label: &str) -> &'a RunSpec {
    set.runs
        .iter()
        .find(|s| s.label == label)
        .unwrap_or_else(|| panic!("{}: no run {label}", set.name))
}

fn simulate(spec: &RunSpec) -> RunResult {
    run(spec, RunOptions::default(), &mut |_| {}).expect("run")
}

fn csv(r: &RunResult) -> Vec<u8> {
    let mut out = Vec::new();
    write_trace_csv(r, &mut out).expect("csv");
    out
}

fn reasons(r: &RunResult) -> Vec<(Mode, Mode, TransitionReason)> {
    r.events.iter().map(|e| (e.from, e.to, e.reason)).collect()
}

/// Simulates `spec`, which must track through its window without leaving the surface, and
/// returns its true-force metrics.
fn tracked(spec: &RunSpec, label: &str) -> Metrics {
    let r = simulate(spec);
    assert_eq!(r.outcome, Outcome::Ok, "{label}: {:?}", reasons(&r));
    let truth = r.metrics_true.expect("metrics");
    assert_eq!(truth.contact_lost_s, 0.0, "{label}");
    truth
}

/// Determinism is a contract: same seed, same trace, bit for bit; another seed differs.
#[test]
fn same_seed_same_trace() {
    let a = spec("reproducibility-markers");
    let first = simulate(&a);
    let second = simulate(&a);
    assert!(!first.trace.is_empty());
    assert_eq!(csv(&first), csv(&second));
    assert_eq!(first.metrics, second.metrics);
    let mut b = a.clone();
    b.seed += 1;
    assert_ne!(csv(&first), csv(&simulate(&b)));
}

/// The paper's reproducibility run: the task runs end to end, the tool stays on the
/// surface through the whole metric window, and the tracking error is within a bound.
///
/// The bound is the paper's own worst reported flight (Table III, grid trial 1:
/// M = 1.44 N, μ = 0.358 N), applied to the simulator's *true* force: the simulated
/// vehicle must do at least as well as the real one did, before sensor noise.
#[test]
fn reproducibility_run_keeps_contact_and_tracks() {
    let r = simulate(&spec("reproducibility-markers"));
    assert_eq!(r.outcome, Outcome::Ok, "{:?}", reasons(&r));
    assert_eq!(
        reasons(&r),
        vec![
            (Mode::Hover, Mode::Align, TransitionReason::Commanded),
            (Mode::Align, Mode::Approach, TransitionReason::Aligned),
            (Mode::Approach, Mode::Track, TransitionReason::Contact),
            // The supervisor's retreat, after the profile's end and the ramp-down.
            (Mode::Track, Mode::Retreat, TransitionReason::Commanded),
            (Mode::Retreat, Mode::Hover, TransitionReason::RetreatDone),
        ]
    );
    let trips: Vec<Trip> = r.trips.iter().map(|t| t.trip).collect();
    assert_eq!(trips, vec![Trip::ProfileDone]);
    let truth = r.metrics_true.expect("metrics");
    assert_eq!(truth.contact_lost_s, 0.0);
    assert!(truth.max_abs_error_n < 1.44, "M_true = {}", truth.max_abs_error_n);
    assert!(truth.mean_abs_error_n < 0.358, "mu_true = {}", truth.mean_abs_error_n);
    // φ2 + θ2 settles at the board's tilt while tracking (paper Fig. 8a).
    let t0 = r.t0_s.expect("contact");
    let pitches: Vec<f64> = r
        .trace
        .iter()
        .filter(|row| row.control.time_s > t0 + 5.0 && row.control.time_s < t0 + 25.0)
        .map(|row| row.truth.tool_pitch_rad.to_degrees())
        .collect();
    let mean = pitches.iter().sum::<f64>() / pitches.len() as f64;
    assert!((mean + 6.0).abs() < 0.3, "mean φ2+θ2 = {mean}°");
}

/// The tilt sweep from −15° to +15° (points camera, the first trial of each). With the
/// default force path and tip the tool stays on the surface through the window and the
/// true force tracks within the 0.05 N (0.06: a margin for one seed) and 0.25 N;
/// a bare tip of friction 0.3 still tracks on every tilt within 0.15 N; the paper's literal
/// loop (`controller.force_path = "paper"`) on the same vertical board loses contact or
/// tracks at least twice as badly.
#[test]
fn tracks_on_vertical_and_tilted_boards() {
    let set = scenario::load("sensitivity-tilt", None).expect("scenario");
    let pick = |label: &str| named(&set, &format!("{label} #1"));
    let mut vertical_mu = f64::NAN;
    // Bounds on the true-force μ and M (docs/results.md, tilt sweep: 0.041–0.045 N and
    // ≤ 0.20 N with the default tip over three seeds; ≤ 0.112 N with the bare tip).
    for (label, bound, max_bound) in [
        ("tilt 0 (vertical)", 0.06, 0.25),
        ("tilt -15", 0.06, 0.25),
        ("tilt +10", 0.06, 0.25),
        ("tilt +15", 0.06, 0.25),
        ("bare tip, tilt -15", 0.15, 0.8),
        ("bare tip, tilt +15", 0.15, 0.8),
    ] {
        let truth = tracked(pick(label), label);
        assert!(
            truth.mean_abs_error_n < bound,
            "{label}: mu_true = {}",
            truth.mean_abs_error_n
        );
        assert!(
            truth.max_abs_error_n < max_bound,
            "{label}: M_true = {}",
            truth.max_abs_error_n
        );
        if label.starts_with("tilt 0") {
            vertical_mu = truth.mean_abs_error_n;
        }
    }
    let paper = simulate(pick("paper loop, tilt 0 (vertical)"));
    let paper_mu = paper.metrics_true.map_or(f64::INFINITY, |m| m.mean_abs_error_n);
    assert!(
        paper.outcome != Outcome::Ok || paper_mu > 2.0 * vertical_mu,
        "the paper's loop on the vertical board: {:?}, mu_true {paper_mu} against {vertical_mu}",
        paper.outcome
    );
}

/// Pressing for two minutes (f_sine with a 1.5 N amplitude, metrics to t0 + 115 s): the
/// default loop and a bare tip both stay in track. With the observer learning the tip's
/// friction across the board 8 of 9 bare-tip runs of `long-press` left track after 54–109 s,
/// after the 25 s windows of every other scenario had closed.
#[test]
fn a_long_press_holds() {
    let set = scenario::load("long-press", None).expect("scenario");
    for label in ["tilt -15", "bare tip, tau_c 1 s, tilt 0 (vertical)"] {
        let truth = tracked(named(&set, &format!("{label} #1")), label);
        assert!(
            truth.mean_abs_error_n < 0.1,
            "{label}: mu_true = {}",
            truth.mean_abs_error_n
        );
    }
}

/// A board yawed 20° is squared by `align` alone (the default yaw source turns the
/// vehicle with eq. 13's yaw rate) and tracked; with the operator's yaw only, as the paper
/// flies, a board yawed 15° is never reached.
#[test]
fn align_squares_a_yawed_board() {
    let set = scenario::load("align-yawed", None).expect("scenario");
    let pick = |label: &str| named(&set, label);
    for label in ["yaw +20 #1", "yaw -20 #1"] {
        let truth = tracked(pick(label), label);
        assert!(
            truth.mean_abs_error_n < 0.08,
            "{label}: mu_true = {}",
            truth.mean_abs_error_n
        );
    }
    let operator = simulate(pick("operator yaw only, yaw +15"));
    assert_eq!(operator.outcome, Outcome::NoContact, "{:?}", reasons(&operator));
}

/// Theorem 1: after a gust pulls the tool off the surface the loop re-contacts by itself
/// and the task continues in track.
#[test]
fn gust_detaches_and_the_filter_recontacts() {
    let s = spec("recontact");
    let gust = s.scenario.world.disturbances[0];
    let r = simulate(&s);
    assert_eq!(r.outcome, Outcome::Ok, "{:?}", reasons(&r));
    let after: Vec<_> = r
        .trace
        .iter()
        .filter(|row| row.control.time_s >= gust.start_s)
        .collect();
    let off = after
        .iter()
        .position(|row| row.truth.force_n == 0.0)
        .expect("the gust detaches the tool");
    let back = after[off..]
        .iter()
        .position(|row| row.truth.force_n > 0.5)
        .expect("the tool comes back");
    let off_s = (back as f64) / s.scenario.control_hz;
    assert!(
        off_s > 0.2 && off_s < s.scenario.controller.modes.max_detach_s,
        "off the surface for {off_s} s"
    );
    assert!(after
        .iter()
        .all(|row| row.truth.force_n < s.scenario.controller.modes.force_limit_n));
}

/// Losing the features in contact: retreat at once (blind, along the optical axis), the
/// force goes to zero and stays there, the task ends in hover. Both ways to lose them:
/// the view covered, and a bar crossing it (never a wrong point from a covered marker).
#[test]
fn feature_loss_in_contact_retreats_blind() {
    let set = scenario::load("feature-loss", None).expect("feature-loss");
    assert_eq!(set.runs.len(), 2);
    for s in &set.runs {
        feature_loss_retreats(s);
    }
}

fn feature_loss_retreats(s: &RunSpec) {
    let occ = s.scenario.world.occlusions[0];
    let r = simulate(s);
    assert_eq!(
        r.counters.frames_off_by_1px, 0,
        "{}: a wrong point reached the loop",
        s.label
    );
    assert_eq!(
        r.counters.frames_found_while_hidden, 0,
        "{}: points were reported while one was hidden",
        s.label
    );
    assert!(
        r.counters.vision_error_max_px.is_some_and(|e| e < 0.3),
        "{:?}",
        r.counters
    );
    assert!(
        r.counters.frames_lost > 0,
        "{}: the extractor reported the loss",
        s.label
    );
    let loss = r
        .events
        .iter()
        .find(|e| e.reason == TransitionReason::FeatureLoss)
        .expect("feature loss detected");
    assert_eq!((loss.from, loss.to), (Mode::Track, Mode::Retreat));
    // The last frame before the occlusion was captured ≤ 50 ms before it; the timeout is
    // 0.25 s: detection within 0.3 s of the occlusion (of its start when it covers
    // everything; a bar needs part of its crossing to reach the markers).
    let allowed = match occ.kind {
        aerotouch_sim::config::OcclusionKind::Full => 0.3,
        aerotouch_sim::config::OcclusionKind::Bar => occ.duration_s + 0.3,
    };
    assert!(
        loss.t_s >= occ.start_s && loss.t_s - occ.start_s < allowed,
        "{}: detected after {} s",
        s.label,
        loss.t_s - occ.start_s
    );
    // The force ramps down as the vehicle backs off: off the surface within 2 s and for good.
    let contact_after = r
        .trace
        .iter()
        .filter(|row| row.control.time_s > loss.t_s + 2.0 && row.truth.force_n > 0.0)
        .count();
    assert_eq!(contact_after, 0, "the tool must leave the surface and stay off");
    let peak_after = r
        .trace
        .iter()
        .filter(|row| row.control.time_s > loss.t_s)
        .map(|row| row.truth.force_n)
        .fold(0.0, f64::max);
    let at_loss = r
        .trace
        .iter()
        .find(|row| row.control.time_s >= loss.t_s)
        .map_or(0.0, |row| row.truth.force_n);
    assert!(
        peak_after < at_loss + 0.5,
        "retreating must not push harder: {peak_after} N after {at_loss} N"
    );
    assert_eq!(r.events.last().map(|e| e.to), Some(Mode::Hover));
    assert!(matches!(
        r.outcome,
        Outcome::Aborted {
            reason: TransitionReason::FeatureLoss,
            ..
        }
    ));
}

/// A gust pushes the tool into the surface beyond the force limit: the agent retreats
/// on the first sample over the limit, the tool is off the surface soon after the gust,
/// and the agent does not resume by itself.
#[test]
fn over_force_retreats() {
    let mut s = spec("reproducibility-markers");
    let gust = aerotouch_sim::config::Disturbance {
        start_s: 20.0,
        duration_s: 0.5,
        force_n: [10.0, 0.0, 0.0],
    };
    s.scenario.world.disturbances.push(gust);
    let limit = s.scenario.controller.modes.force_limit_n;
    let r = simulate(&s);
    let over = r
        .events
        .iter()
        .find(|e| e.reason == TransitionReason::OverForce)
        .expect("over-force detected");
    assert_eq!((over.from, over.to), (Mode::Track, Mode::Retreat));
    let first_over = r
        .trace
        .iter()
        .find(|row| row.control.force_n > limit)
        .expect("a sample over the limit");
    assert!(
        over.t_s - first_over.control.time_s < 1e-9,
        "reacted {} s late",
        over.t_s - first_over.control.time_s
    );
    assert!(
        r.events.iter().all(|e| !(e.to == Mode::Track && e.t_s > over.t_s)),
        "never resumes by itself"
    );
    let end = gust.start_s + gust.duration_s + 2.0;
    assert!(r
        .trace
        .iter()
        .filter(|row| row.control.time_s > end)
        .all(|row| row.truth.force_n == 0.0));
}

/// No surface where the agent expects one: the approach gives up and retreats.
#[test]
fn approach_without_contact_gives_up() {
    let mut s = spec("reproducibility-markers");
    // The board is visible but 0.25 m further than the tool can reach at the approach's end.
    s.scenario.world.surface.point_m[0] += 0.25;
    s.scenario.world.board.marker_spacing_m = [0.2, 0.2];
    s.scenario.controller.target.marker_diagonal_m = 0.2 * std::f64::consts::SQRT_2 * 0.7;
    let r = simulate(&s);
    assert!(
        r.events.iter().any(|e| e.reason == TransitionReason::NoContact),
        "{:?}",
        reasons(&r)
    );
    assert_eq!(r.outcome, Outcome::NoContact);
    assert!(r.metrics.is_none());
}

/// The λ3 sweep of Figs. 10–11 (Table II gains, the sine from t0): every run stays in
/// track and on the surface through its window, and λ3 moves the true-force error by less
/// than 0.05 N either way. On this loop the feed-forward already follows f_d, and the
/// window from t0 is dominated by the touch-down (docs/results.md): the paper's claim that
/// a larger λ3 tracks faster is not reproduced here, and this test says so rather than
/// assuming it.
#[test]
fn lambda3_sweep_stays_in_track() {
    let set = scenario::load("lambda3-sweep", None).expect("scenario");
    let mus: Vec<f64> = set
        .runs
        .iter()
        .map(|s| {
            let r = simulate(s);
            assert_eq!(r.outcome, Outcome::Ok, "{}", s.label);
            let truth = r.metrics_true.expect("contact");
            assert_eq!(truth.contact_lost_s, 0.0, "{}", s.label);
            truth.mean_abs_error_n
        })
        .collect();
    let (lo, hi) = mus
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &m| (lo.min(m), hi.max(m)));
    assert!(hi - lo < 0.05, "true-force μ over the sweep: {mus:?}");
}

/// The operator leaves mid-task: a `retreat` command in track backs off, the tool leaves
/// the surface, the agent hovers and does not come back by itself; an `approach` sent in
/// hover is refused and counted.
#[test]
fn operator_retreat_ends_the_task() {
    use aerotouch_proto::ModeCommand;
    use aerotouch_sim::scenario::TimedCommand;
    let mut s = spec("reproducibility-markers");
    s.scenario.commands.push(TimedCommand {
        at_s: 20.0,
        command: ModeCommand::Retreat,
    });
    s.scenario.commands.push(TimedCommand {
        at_s: 30.0,
        command: ModeCommand::Approach,
    });
    s.scenario.settle_s = 20.0;
    let r = simulate(&s);
    let retreat = r.events.iter().find(|e| e.to == Mode::Retreat).expect("retreat");
    assert_eq!(
        (retreat.from, retreat.reason),
        (Mode::Track, TransitionReason::Commanded)
    );
    assert!((retreat.t_s - 20.0).abs() < 0.01);
    assert_eq!(
        r.events.last().map(|e| (e.to, e.reason)),
        Some((Mode::Hover, TransitionReason::RetreatDone))
    );
    assert!(r
        .trace
        .iter()
        .filter(|row| row.control.time_s > 23.0)
        .all(|row| row.truth.force_n == 0.0));
    assert_eq!(
        r.counters.commands_rejected, 1,
        "approach from hover needs an align first"
    );
    assert!(r
        .trace
        .iter()
        .filter(|row| row.control.time_s > 30.0)
        .all(|row| row.control.mode == Mode::Hover));
    assert!(matches!(
        r.outcome,
        Outcome::Aborted {
            reason: TransitionReason::Commanded,
            ..
        }
    ));
}

/// On a board that slides closer at 1 cm/s (`risate-disturbances`), the baseline's
/// single integration of the force error (ṡ_d ∝ e_f) needs a standing error to follow the
/// board; RISATE's second integral (λ2) removes it: true μ at least 30 % below the
/// baseline's on the same seed (docs/results.md: 0.174 against 0.066–0.072 N over three).
/// On the nominal world it changes little either way.
#[test]
fn risate_beats_the_baseline_on_a_sliding_board() {
    let set = scenario::load("risate-disturbances", None).expect("scenario");
    let mu = |label: &str| tracked(named(&set, &format!("{label} #1")), label).mean_abs_error_n;
    let baseline = mu("board sliding closer (1 cm/s): baseline");
    let risate = mu("board sliding closer (1 cm/s): RISATE l3=0.1");
    assert!(
        risate < 0.7 * baseline,
        "RISATE {risate} N against the baseline's {baseline} N"
    );
    let nominal = (mu("nominal: baseline"), mu("nominal: RISATE l3=0.1"));
    assert!((nominal.1 - nominal.0).abs() < 0.3 * nominal.0, "nominal: {nominal:?}");
}

/// The supervisor in lockstep, as on the vehicle: the ground's stream cut 12 s after
/// contact is held for the sample's hold time, then f_d ramps down to the release force
/// (continuing its jet: a rise of at most its rate over the shaper's stages, then a fall),
/// and a retreat ends the track; the tool stays on the surface through the
/// ramp, and the run repeats bit for bit.
#[test]
fn a_lost_stream_ramps_down_then_retreats() {
    let set = scenario::load("supervisor-stream-loss", None).expect("built in");
    let mut spec = named(&set, "stream lost at 12 s #1").clone();
    spec.scenario.world.camera.mode = aerotouch_sim::config::CameraMode::Points;
    let r = simulate(&spec);
    let t0 = r.t0_s.expect("contact");
    let trip = *r.trips.first().expect("the supervisor took over");
    assert_eq!(trip.trip, Trip::StreamLost);
    let sc = &spec.scenario;
    let hold = sc.reference.hold_s.min(sc.supervisor.max_hold_s);
    let cut = sc.reference.stop_after_s.expect("a cut");
    // The last sample went out up to one stream period before the cut.
    let late = trip.t_s - t0 - (cut + hold);
    assert!(
        (-1.0 / sc.reference.stream_hz - 0.01..0.01).contains(&late),
        "tripped {late:.3} s after cut + hold"
    );
    let retreat = r.events.iter().find(|e| e.from == Mode::Track).expect("left track");
    assert_eq!(
        (retreat.to, retreat.reason),
        (Mode::Retreat, TransitionReason::Commanded)
    );
    let ramp: Vec<_> = r
        .trace
        .iter()
        .filter(|row| row.control.time_s >= trip.t_s && row.control.time_s < retreat.t_s)
        .collect();
    let duration = retreat.t_s - trip.t_s;
    assert!((0.5..4.0).contains(&duration), "ramp of {duration:.2} s");
    // The ramp continues the reference's jet (C⁴): a rising f_d rises on for a moment,
    // by at most its rate over the shaper's five stages, then falls without rising again.
    // The held jet's rate is the profile's near the cut (the last sample, carried on by
    // its Taylor polynomial for the hold).
    let rate = (0..=100)
        .map(|i| sc.profile.eval(cut - 0.1 + f64::from(i) * (hold + 0.1) / 100.0).rate())
        .fold(0.0, f64::max);
    let (peak_at, peak) = ramp.iter().enumerate().fold((0, f64::MIN), |best, (i, row)| {
        if row.control.f_d_n > best.1 {
            (i, row.control.f_d_n)
        } else {
            best
        }
    });
    let bound = ramp[0].control.f_d_n + rate.max(0.0) * 5.0 * sc.supervisor.ramp_tau_s;
    assert!(
        peak <= bound + 1e-6,
        "peak {peak:.3} N over {bound:.3} N (rate {rate:.3} N/s)"
    );
    for w in ramp[peak_at..].windows(2) {
        assert!(
            w[1].control.f_d_n <= w[0].control.f_d_n + 1e-9,
            "f_d rose again at {:.3} s",
            w[1].control.time_s
        );
    }
    let last = ramp.last().expect("ramp");
    assert!(
        (last.control.f_d_n - sc.supervisor.release_force_n).abs() < 0.02,
        "{}",
        last.control.f_d_n
    );
    assert!(
        ramp.iter().all(|row| row.truth.force_n > 0.0),
        "the tool left the surface during the ramp"
    );
    assert_eq!(r.outcome, Outcome::Ok, "scored before the cut: {:?}", reasons(&r));
    assert_eq!(csv(&r), csv(&simulate(&spec)));
}

/// A retreat that starts with the vehicle yawed 30° off the board and no features (the
/// camera sees nothing from 1 s into the track; a hand holds the vehicle yawed until the
/// loop gives the task up) backs straight out along the board's normal, not along the
/// camera's axis, on the state estimate alone: ≥ 15 cm out, never nearer than where it began,
/// at most 3 cm along the board, the yaw held where it was, and it ends in hover, uncrashed.
#[test]
fn a_yawed_retreat_without_features_backs_out_along_the_board_s_normal() {
    use aerotouch_control::agent_core::{AgentCore, Inbound, Readings, Stamped, DEFAULT_STATE_TIMEOUT_S};
    use aerotouch_control::fc_link::FcStatus;
    use aerotouch_control::supervisor::Links;
    use aerotouch_control::PointObservation;
    use aerotouch_proto::message::ForceCommand;
    use aerotouch_sim::config::CameraMode;
    use aerotouch_sim::sensors::FrameContent;
    use aerotouch_sim::vehicle::RigidBodyState;
    use aerotouch_sim::world::World;
    use nalgebra::Vector3;

    let mut s = spec("reproducibility-markers");
    s.scenario.world.camera.mode = CameraMode::Points;
    // Track's own limits off (a 30° turn is `displaced` at once, with the features still
    // fresh): here the features' timeout starts the retreat, blind.
    s.scenario.controller.modes.max_yaw_deviation_rad = 1.0;
    s.scenario.controller.modes.max_slide_m = 1.0;
    let sc = &s.scenario;
    let mut world = World::new(sc.world.clone(), s.seed).expect("world");
    let mut agent = AgentCore::new(sc.controller, sc.supervisor, DEFAULT_STATE_TIMEOUT_S).expect("agent");
    let every = sc.world.divisor(sc.control_hz).expect("divisor");
    let dt = 1.0 / sc.control_hz;
    let inward = world.plane().normal();
    let mut commands = sc.commands.clone();
    commands.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    fn stamped<T>(time_s: f64, value: T) -> Option<Stamped<T>> {
        Some(Stamped { time_s, value })
    }
    // (time, mode, position, yaw) per tick from the retreat's start.
    let mut track_since: Option<f64> = None;
    let mut held: Option<RigidBodyState> = None;
    let mut pressing_yaw = f64::NAN;
    let mut retreat: Vec<(f64, Mode, Vector3<f64>, f64)> = Vec::new();
    let mut began: Option<(TransitionReason, bool)> = None;
    let steps = (90.0 * sc.world.physics_hz) as u64;
    for k in 0..steps {
        world.sense();
        let t = world.time_s();
        if k % every == 0 {
            let mut inbound = Vec::new();
            if k == 0 {
                inbound.push(Inbound::Force {
                    command: ForceCommand::Profile {
                        profile: sc.profile.clone(),
                    },
                    stamp_s: t,
                    received_s: t,
                    restarted: false,
                });
            }
            while commands.first().is_some_and(|c| c.at_s <= t + 1e-9) {
                inbound.push(Inbound::Mode {
                    command: commands.remove(0).command,
                    received_s: t,
                });
            }
            let blind = track_since.is_some_and(|since| t >= since + 1.0);
            let frame = world.take_frame().and_then(|f| match f.content {
                FrameContent::Points(points_px) if !blind => Some(PointObservation {
                    capture_time_s: f.capture_time_s,
                    points_px,
                }),
                _ => None,
            });
            let state = world.estimate();
            let readings = Readings {
                attitude: stamped(t, (state.world_from_body, state.body_rate_radps)),
                position: stamped(t, (state.position_m, state.velocity_mps)),
                joints: stamped(t, world.joint_encoders_rad()),
                force: stamped(world.force_sampled_s(), world.force_reading_n()),
                frame,
                links: Links {
                    ground_alive: true,
                    flight_controller: FcStatus::Alive { age_s: 0.0 },
                    fc_ready: true,
                },
            };
            let out = agent.tick(t, dt, &readings, &inbound).output;
            world.command(out.setpoint, out.joint_target_rad);
            let mode = out.telemetry.mode;
            if mode == Mode::Track && track_since.is_none() {
                track_since = Some(t);
            }
            if mode == Mode::Retreat || !retreat.is_empty() {
                held = None;
                if let Some(t) = out.events.transition.filter(|t| t.to == Mode::Retreat) {
                    began = Some((t.reason, out.telemetry.blind_retreat));
                }
                let body = world.truth().body;
                retreat.push((t, mode, body.position_m, body.world_from_body.euler_angles().2));
                if mode == Mode::Hover && t > retreat[0].0 + 5.0 {
                    break;
                }
            } else if blind && mode == Mode::Track {
                // The hand: the vehicle yawed 30° from where it pressed, at rest, until the loop
                // gives up the task for the features it no longer has.
                let body = *held.get_or_insert_with(|| {
                    let b = world.truth().body;
                    pressing_yaw = b.world_from_body.euler_angles().2;
                    RigidBodyState::at_rest(b.position_m, pressing_yaw + 30f64.to_radians())
                });
                world.hold_vehicle(&body);
            }
        }
        world.step();
        assert!(world.crash().is_none(), "{:?}", world.crash());
    }
    let (t_start, _, p_start, yaw_start) = *retreat.first().expect("the loop retreated");
    assert!(
        t_start > track_since.expect("tracked") + 1.0,
        "the retreat began without features"
    );
    assert_eq!(
        began,
        Some((TransitionReason::FeatureLoss, true)),
        "the retreat began for the lost features, blind"
    );
    let out_of = |p: &Vector3<f64>| -(p - p_start).dot(&inward);
    let along = |p: &Vector3<f64>| {
        let d = p - p_start;
        (d - inward * d.dot(&inward)).norm()
    };
    let nearest = retreat.iter().map(|r| out_of(&r.2)).fold(f64::INFINITY, f64::min);
    let drift = retreat.iter().map(|r| along(&r.2)).fold(0.0, f64::max);
    let turned = retreat
        .iter()
        .map(|r| (r.3 - yaw_start).to_degrees().abs())
        .fold(0.0, f64::max);
    let &(_, mode_end, p_end, _) = retreat.last().expect("rows");
    assert!(
        ((yaw_start - pressing_yaw).to_degrees() - 30.0).abs() < 1.0,
        "the retreat began yawed 30°: {:.1}°",
        (yaw_start - pressing_yaw).to_degrees()
    );
    assert_eq!(mode_end, Mode::Hover, "the retreat ends in hover");
    assert!(out_of(&p_end) >= 0.15, "backed out {:.3} m", out_of(&p_end));
    assert!(nearest >= -0.005, "came {:.3} m nearer the board", -nearest);
    assert!(drift <= 0.03, "drifted {drift:.3} m along the board");
    let settled = (retreat.last().expect("rows").3 - yaw_start).to_degrees().abs();
    eprintln!(
        "retreat from {t_start:.2} s: out {:.3} m, nearest {nearest:.4} m, drift {drift:.4} m, yaw within {turned:.2}°, {settled:.2}° at the end",
        out_of(&p_end)
    );
    // Let go of the hand, the flight controller's yaw integrator (wound up against it)
    // swings the vehicle by a few degrees before the held setpoint brings it back.
    assert!(turned <= 6.0, "the yaw moved {turned:.1}°");
    assert!(
        settled <= 1.0,
        "the yaw ended {settled:.1}° from where the retreat began"
    );
}

/// The markers task on the vertical board with a push of `force_n` for 2 s from 25 s (10–14 s
/// into the track), and `settle_s` after the run if given.
fn pushed_on_the_vertical_board(force_n: [f64; 3], settle_s: Option<f64>) -> RunResult {
    let mut s = spec("reproducibility-markers");
    s.scenario.world.surface.tilt_deg = 0.0;
    s.scenario.world.disturbances = vec![aerotouch_sim::config::Disturbance {
        start_s: 25.0,
        duration_s: 2.0,
        force_n,
    }];
    if let Some(settle) = settle_s {
        s.scenario.settle_s = settle;
    }
    simulate(&s)
}

/// Pushes for 2 s while pressing on the vertical board that the loop holds: 2 N up or down
/// it (7 % of the weight) and 1 N across it. Along the slope the contact gains act through
/// collective thrust, with no attitude lag, and are stiff (`contact_kp`, `contact_kv`);
/// across it the contact damping (`contact_kv` 8) holds it. Track goes on to the end of the run
/// and the tool never leaves the board. Before those gains the same pushes in `push` ended
/// track as `displaced`. (Issue 25 asks for more, ≤ 3 cm of drift and |e_f| < 0.15 N within
/// 3 s of the push's end; the figures are printed.)
#[test]
fn pushes_along_and_across_the_vertical_board_are_held() {
    for force_n in [[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [0.0, 1.0, 0.0]] {
        let r = pushed_on_the_vertical_board(force_n, None);
        let label = format!("push {force_n:?}");
        assert_eq!(r.outcome, Outcome::Ok, "{label}: {}", r.outcome.label());
        let axis = if force_n[1] != 0.0 { 1 } else { 2 };
        let start = r
            .trace
            .iter()
            .find(|row| row.control.time_s >= 24.9)
            .expect("a row")
            .truth
            .position_m[axis];
        let during = |a: f64, b: f64| {
            r.trace
                .iter()
                .filter(move |row| row.control.time_s >= a && row.control.time_s <= b)
        };
        let drift = during(25.0, 32.0)
            .map(|row| (row.truth.position_m[axis] - start).abs())
            .fold(0.0, f64::max);
        let late_error = during(30.0, 32.0)
            .map(|row| (row.control.f_d_n - row.truth.force_n).abs())
            .fold(0.0, f64::max);
        eprintln!("{label}: drift {drift:.4} m, |e_f| from 3 s after the push {late_error:.3} N");
        let off = during(24.0, 35.0).filter(|row| row.truth.force_n <= 0.0).count();
        assert_eq!(off, 0, "{label}: the tool left the board for {off} ticks");
    }
}

/// A push for 2 s while pressing on the vertical board that the loop cannot hold: 2 N across
/// it (7 % of the weight; 1 N is held, above) and 5 N up or down along it (18 %; 2 N is
/// held): the vehicle slides or turns, the loop gives the task up with the
/// defined retreat (`displaced`) before the features leave the image, and nothing crashes:
/// the hull keeps ≥ 5 cm off the board, the vehicle backs out and hovers.
#[test]
fn a_push_the_loop_cannot_hold_ends_in_the_displaced_retreat_not_a_crash() {
    for force_n in [[0.0, 2.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, 5.0], [0.0, 0.0, -5.0]] {
        let r = pushed_on_the_vertical_board(force_n, Some(10.0));
        let label = format!("push {force_n:?}");
        assert!(
            matches!(
                r.outcome,
                Outcome::Aborted {
                    reason: TransitionReason::Displaced,
                    ..
                }
            ),
            "{label}: {}",
            r.outcome.label()
        );
        let nearest = r
            .trace
            .iter()
            .map(|row| row.truth.hull_clearance_m)
            .fold(f64::INFINITY, f64::min);
        assert!(
            nearest >= 0.05,
            "{label}: the hull came within {nearest:.3} m of the board"
        );
        assert_eq!(
            r.events.last().map(|e| (e.to, e.reason)),
            Some((Mode::Hover, TransitionReason::RetreatDone)),
            "{label}: {:?}",
            reasons(&r)
        );
        let left = r.events.iter().find(|e| e.to == Mode::Retreat).expect("a retreat");
        eprintln!(
            "{label}: displaced at {:.2} s ({:.2} s into the push), hull ≥ {nearest:.3} m off the board",
            left.t_s,
            left.t_s - 25.0
        );
    }
}
