//! The agent's safety supervisor: what stands between the ground's commands and the
//! control loop. Pure (time is given), so it runs the same in the agent and in tests.
//!
//! - Every force command is checked before it can matter: the message's own bounds and
//!   Theorem 1's z_f,d = ḟ_d + λ1·f_d > 0 ([`ForceCommand::validate`]), bounds on each
//!   derivative, a rate limit (`stop` is never rate-limited), and, while tracking,
//!   continuity: a sample's value and rate must continue the reference being flown (within
//!   `max_jump_n` and `max_rate_jump_nps` of where the last one's jet predicts them). A
//!   refused command is counted and changes nothing.
//! - A streamed sample is good for its `hold_s`: the agent evaluates its jet forward by
//!   the sample's age on a clock fitted to the ground's stamps, never past the hold (a
//!   stale sample is held, not extrapolated); past it, in track, the stream is lost.
//! - `align` and `approach` need the flight controller armed in offboard mode: until it is,
//!   the command waits and the agent asks for it ([`Decision::request_flight`]); not ready
//!   within `arm_timeout_s` and the command is refused. The agent never asks on its own.
//! - On a lost stream, a lost ground (liveliness), the operator's `stop`, or a profile's
//!   end, while tracking: ramp the reference down from where it is (the C⁴ shaper,
//!   continuing its jet) to `release_force_n`, then command a retreat (detach). Outside
//!   track these mean hold. A lost flight controller, or one that leaves offboard mode or
//!   disarms (a pilot taking over), means hold at once (a retreat in contact).
//!   After any of these the supervisor is latched: force commands are refused, a track is
//!   ended, and nothing resumes until the operator sends a new mode command.
//! - What the loop gets is checked last: the value within [0, the force limit] and
//!   z_f,d > 0, or the value alone, held.

use crate::fc_link::FcStatus;
use aerotouch_proto::message::{ForceCommand, ForceLimits};
pub use aerotouch_proto::mode::{FdSource, Trip};
use aerotouch_proto::param::Spec;
use aerotouch_proto::shaping::C4Shaper;
use aerotouch_proto::{ForceProfile, Jet, Mode, ModeCommand};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SupervisorConfig {
    /// The longest a streamed sample may be held (the ground's `hold_s` is capped by it).
    pub max_hold_s: f64,
    /// Force commands faster than this on average are refused (bursts of a tenth of a
    /// second's worth pass: jitter bunches a steady stream).
    pub max_command_rate_hz: f64,
    /// Largest |ḟ|, |f̈|, |f⃛|, |f⁗| of a sample (N/s, N/s², N/s³, N/s⁴).
    pub max_derivatives: [f64; 4],
    /// In track, a sample's value may differ this much from the reference's prediction…
    pub max_jump_n: f64,
    /// …and its rate this much.
    pub max_rate_jump_nps: f64,
    /// The reference before any stream or profile has come (and in hover, align, approach).
    pub standby_force_n: f64,
    /// The ramp-down ends here, then the agent detaches.
    pub release_force_n: f64,
    /// The ramp-down shaper's stage time constant. Five stages in cascade: half-way after
    /// about 5τ, within the retreat's 0.01 N after 11–13τ (3.4–3.8 s at 0.3 s, measured on
    /// the results page's `supervisor-stream-loss`).
    pub ramp_tau_s: f64,
    /// How long `align`/`approach` wait for the flight controller to be armed in offboard.
    pub arm_timeout_s: f64,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        SupervisorConfig {
            max_hold_s: 0.5,
            max_command_rate_hz: 250.0,
            max_derivatives: [20.0, 400.0, 8000.0, 160_000.0],
            max_jump_n: 0.1,
            max_rate_jump_nps: 2.0,
            standby_force_n: 1.0,
            release_force_n: 0.3,
            ramp_tau_s: 0.3,
            arm_timeout_s: 5.0,
        }
    }
}

impl SupervisorConfig {
    /// The bounds on what the ground may send, and the standby force, are safety limits.
    pub const PARAMS: &'static [Spec] = &[
        Spec::within("max_hold_s", "s", 0.0, 2.0).open_below().safety(),
        Spec::positive("max_command_rate_hz", "Hz").safety(),
        Spec::positive("max_derivatives", "N/sⁿ, n = 1…4").safety(),
        Spec::positive("max_jump_n", "N").safety(),
        Spec::positive("max_rate_jump_nps", "N/s").safety(),
        Spec::positive("standby_force_n", "N").safety(),
        Spec::positive("release_force_n", "N"),
        Spec::within("ramp_tau_s", "s", 0.0, 2.0).open_below(),
        Spec::positive("arm_timeout_s", "s"),
    ];

    /// Every setting in its spec's range, then the rules between them (`force_limit_n`
    /// and `lambda1` are the controller's); the error names the key (`supervisor.…`).
    pub fn validate(&self, force_limit_n: f64, lambda1: f64) -> Result<(), String> {
        aerotouch_proto::param::check("supervisor", self, &[("", Self::PARAMS)]).map_err(|e| e.to_string())?;
        let s = self;
        let checks = [
            (
                "supervisor.standby_force_n",
                s.standby_force_n,
                s.standby_force_n <= force_limit_n,
                "at most the force limit (controller.modes.force_limit_n)",
            ),
            (
                "supervisor.release_force_n",
                s.release_force_n,
                s.release_force_n <= s.standby_force_n,
                "at most standby_force_n",
            ),
            (
                "supervisor.ramp_tau_s",
                s.ramp_tau_s,
                s.ramp_tau_s * lambda1 > 1.0,
                "above 1/lambda1 (controller.gains.lambda1)",
            ),
        ];
        for (name, value, ok, want) in checks {
            if !ok {
                return Err(format!("{name} = {value}: must be {want}"));
            }
        }
        Ok(())
    }
}

/// Where the force reference comes from.
#[derive(Debug, Clone, PartialEq)]
enum Source {
    /// Nothing yet: the standby force.
    Standby,
    /// Streamed samples; `at_s` is the newest one's time on our clock.
    Stream { jet: Jet, at_s: f64, hold_s: f64 },
    /// A whole profile, flown from t0 (the loop's track start).
    Profile { profile: ForceProfile },
    /// Ramping down to the release force; then a retreat.
    RampDown { shaper: C4Shaper, last_s: f64, why: Trip },
    /// Ramped down (or tripped outside track): waiting for the operator's next mode command.
    Latched { why: Trip },
}

impl Source {
    fn name(&self) -> FdSource {
        match self {
            Source::Standby => FdSource::Standby,
            Source::Stream { .. } => FdSource::Stream,
            Source::Profile { .. } => FdSource::Profile,
            Source::RampDown { .. } => FdSource::RampDown,
            Source::Latched { .. } => FdSource::Latched,
        }
    }
}

/// Why a command was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("{0}")]
    Invalid(String),
    #[error("commands faster than {0} Hz")]
    TooFast(f64),
    #[error("d{order}f/dt{order} = {value} is over the bound {bound}")]
    TooSteep { order: usize, value: f64, bound: f64 },
    #[error("f_d {got:.3} N, {rate:.3} N/s does not continue the reference {want:.3} N, {want_rate:.3} N/s being tracked: shape the stream (C4)")]
    Jump {
        got: f64,
        rate: f64,
        want: f64,
        want_rate: f64,
    },
    #[error("latched after {0}: send a mode command first")]
    Latched(&'static str),
    #[error("the flight controller is lost")]
    NoFlightController,
    #[error("the flight controller was not armed in offboard mode within {0} s")]
    NotArmed(f64),
}

/// The links as the agent sees them this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Links {
    /// The ground's liveliness token is present.
    pub ground_alive: bool,
    pub flight_controller: FcStatus,
    /// The flight controller's last heartbeat says armed and in offboard mode.
    pub fc_ready: bool,
}

/// One tick's decision.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The desired force for the loop (always set: the agent never flies its own profile).
    pub force_ref: Jet,
    /// A mode command for the loop (the operator's, passed on, or the supervisor's own).
    pub command: Option<ModeCommand>,
    /// Ask the flight controller for offboard mode and arming (a flight command waits).
    pub request_flight: bool,
    /// Set on the tick the supervisor took over.
    pub tripped: Option<Trip>,
    /// Set on the tick a waiting command was given up.
    pub refused: Option<Refusal>,
    /// Ramping down or latched, and why.
    pub safing: Option<Trip>,
    /// Where the reference comes from.
    pub source: FdSource,
}

/// How many recent samples the stamp → clock offset is the smallest lag of (5 s at 50 Hz).
const OFFSET_WINDOW: usize = 250;

#[derive(Debug, Clone)]
pub struct Supervisor {
    cfg: SupervisorConfig,
    limits: ForceLimits,
    source: Source,
    /// The lags (receive − stamp) of the stream's recent samples; their smallest maps the
    /// ground's stamps onto our clock (the least-delayed sample), forgetting old ones.
    lags: Vec<f64>,
    next_lag: usize,
    /// Token bucket of the command rate: tokens and when it was last filled.
    bucket: (f64, Option<f64>),
    /// An operator's mode command for the next tick; a flight command may wait (until the
    /// deadline) for the flight controller to be ready.
    pending: Option<(ModeCommand, Option<f64>)>,
    /// The reference of the last tick (continuity is checked against it).
    last_ref: Jet,
    last_mode: Mode,
    t0_s: Option<f64>,
    fc_was_alive: bool,
    fc_was_ready: bool,
    pub commands_refused: u64,
}

impl Supervisor {
    pub fn new(cfg: SupervisorConfig, force_limit_n: f64, lambda1: f64) -> Self {
        Supervisor {
            limits: ForceLimits {
                max_force_n: force_limit_n,
                lambda1,
                max_hold_s: cfg.max_hold_s,
            },
            source: Source::Standby,
            lags: Vec::with_capacity(OFFSET_WINDOW),
            next_lag: 0,
            bucket: (0.0, None),
            pending: None,
            last_ref: Jet::constant(cfg.standby_force_n),
            last_mode: Mode::Hover,
            t0_s: None,
            fc_was_alive: false,
            fc_was_ready: false,
            commands_refused: 0,
            cfg,
        }
    }

    /// New limits and settings, keeping the state (a latch stays latched, counters count on).
    pub fn reconfigure(&mut self, cfg: SupervisorConfig, force_limit_n: f64, lambda1: f64) {
        self.cfg = cfg;
        self.limits = ForceLimits {
            max_force_n: force_limit_n,
            lambda1,
            max_hold_s: cfg.max_hold_s,
        };
    }

    fn refuse(&mut self, r: Refusal) -> Result<(), Refusal> {
        self.commands_refused += 1;
        Err(r)
    }

    /// In contact, a new reference must continue the one being flown: its value and rate
    /// within the jump bounds of `want`'s (refused and counted otherwise).
    fn continues(&mut self, got: &Jet, want: &Jet) -> Result<(), Refusal> {
        if (got.value() - want.value()).abs() > self.cfg.max_jump_n
            || (got.rate() - want.rate()).abs() > self.cfg.max_rate_jump_nps
        {
            return self.refuse(Refusal::Jump {
                got: got.value(),
                rate: got.rate(),
                want: want.value(),
                want_rate: want.rate(),
            });
        }
        Ok(())
    }

    /// The stamp → clock offset if a sample with `lag` were kept: the smallest lag of the
    /// window with it in place of the oldest.
    fn offset_with(&self, lag: f64) -> f64 {
        let replaced = (self.lags.len() == OFFSET_WINDOW).then_some(self.next_lag);
        self.lags
            .iter()
            .enumerate()
            .filter(|(i, _)| Some(*i) != replaced)
            .map(|(_, l)| *l)
            .fold(lag, f64::min)
    }

    fn keep_lag(&mut self, lag: f64) {
        if self.lags.len() < OFFSET_WINDOW {
            self.lags.push(lag);
        } else {
            self.lags[self.next_lag] = lag;
        }
        self.next_lag = (self.next_lag + 1) % OFFSET_WINDOW;
    }

    /// A force command, sent at `stamp_s` on the ground's clock and received at `now_s` on
    /// ours. `restarted`: the sender's sequence restarted (a new stream: refit the clock).
    pub fn force_command(
        &mut self,
        cmd: &ForceCommand,
        stamp_s: f64,
        now_s: f64,
        restarted: bool,
    ) -> Result<(), Refusal> {
        if let Source::Latched { why } | Source::RampDown { why, .. } = &self.source {
            let why = why.as_str();
            return self.refuse(Refusal::Latched(why));
        }
        if let ForceCommand::Stop = cmd {
            // Never rate-limited, never refused: the operator's release. In hover it also
            // drops a flight command still waiting (for arming, or for the next tick): a
            // stop ends what was asked, it does not let an `align` fly on into contact.
            match self.trip(Trip::Stopped, now_s) {
                Some(c) => self.pending = Some((c, None)),
                None if matches!(self.pending, Some((ModeCommand::Align | ModeCommand::Approach, _))) => {
                    self.pending = None;
                }
                None => {}
            }
            return Ok(());
        }
        if let Err(e) = cmd.validate(&self.limits) {
            return self.refuse(Refusal::Invalid(e.to_string()));
        }
        let rate = self.cfg.max_command_rate_hz;
        let burst = (rate * 0.1).max(2.0);
        let (tokens, filled) = self.bucket;
        let tokens = filled.map_or(burst, |t| (tokens + (now_s - t).max(0.0) * rate).min(burst));
        if tokens < 1.0 {
            self.bucket = (tokens, Some(now_s));
            return self.refuse(Refusal::TooFast(rate));
        }
        self.bucket = (tokens - 1.0, Some(now_s));
        match cmd {
            ForceCommand::Sample { jet, hold_s } => {
                let jet = Jet(*jet);
                for (k, (d, bound)) in jet.0[1..].iter().zip(self.cfg.max_derivatives).enumerate() {
                    if d.abs() > bound {
                        return self.refuse(Refusal::TooSteep {
                            order: k + 1,
                            value: *d,
                            bound,
                        });
                    }
                }
                if restarted || !matches!(self.source, Source::Stream { .. }) {
                    self.lags.clear();
                    self.next_lag = 0;
                }
                let lag = now_s - stamp_s;
                let at_s = (stamp_s + self.offset_with(lag)).min(now_s);
                if self.last_mode == Mode::Track {
                    let want = self.reference_at(at_s);
                    self.continues(&jet, &want)?;
                }
                self.keep_lag(lag);
                self.source = Source::Stream {
                    jet,
                    at_s,
                    hold_s: hold_s.min(self.cfg.max_hold_s),
                };
            }
            ForceCommand::Profile { profile } => {
                if self.last_mode == Mode::Track {
                    let want = self.last_ref;
                    self.continues(&profile.eval(0.0), &want)?;
                    // In track already: the profile starts now.
                    self.t0_s = Some(now_s);
                }
                self.source = Source::Profile {
                    profile: profile.clone(),
                };
            }
            ForceCommand::Stop => {}
        }
        Ok(())
    }

    /// An operator's mode command, acted on at the next tick. Clears a latch (the operator
    /// has seen what happened). `align` and `approach` wait for the flight controller to
    /// be armed in offboard mode, for at most `arm_timeout_s` from `now_s`.
    pub fn mode_command(&mut self, cmd: ModeCommand, links: &Links, now_s: f64) -> Result<(), Refusal> {
        let wants_flight = matches!(cmd, ModeCommand::Align | ModeCommand::Approach);
        if wants_flight && matches!(links.flight_controller, FcStatus::Lost { .. } | FcStatus::Waiting) {
            return self.refuse(Refusal::NoFlightController);
        }
        if matches!(self.source, Source::Latched { .. }) {
            self.source = Source::Standby;
            self.last_ref = Jet::constant(self.cfg.standby_force_n);
        }
        let wait = (wants_flight && !links.fc_ready).then_some(now_s + self.cfg.arm_timeout_s);
        self.pending = Some((cmd, wait));
        Ok(())
    }

    /// Takes over: ramp down in track, latch (and hold) elsewhere.
    fn trip(&mut self, why: Trip, now_s: f64) -> Option<ModeCommand> {
        let in_track = self.last_mode == Mode::Track;
        let at_once = matches!(why, Trip::FlightControllerLost | Trip::FlightControllerLeftOffboard);
        if in_track && !at_once {
            let shaper = C4Shaper::continuing(
                &self.last_ref,
                self.cfg.release_force_n.min(self.last_ref.value()),
                self.cfg.ramp_tau_s,
                self.limits.lambda1,
                self.limits.max_force_n,
            )
            .ok()
            .flatten();
            if let Some(shaper) = shaper {
                self.source = Source::RampDown {
                    shaper,
                    last_s: now_s,
                    why,
                };
                return None;
            }
        }
        self.source = Source::Latched { why };
        match self.last_mode {
            Mode::Hover => None,
            // Hold: in contact the mode machine makes it a retreat.
            _ => Some(ModeCommand::Hold),
        }
    }

    /// The reference at `t_s` from the current source (no state change).
    fn reference_at(&self, t_s: f64) -> Jet {
        match &self.source {
            Source::Standby => Jet::constant(self.cfg.standby_force_n),
            // Forward by the sample's age, never past its hold: a stale sample is held,
            // not extrapolated.
            Source::Stream { jet, at_s, hold_s } => taylor(jet, (t_s - at_s).clamp(0.0, *hold_s)),
            Source::Profile { profile } => match self.t0_s {
                Some(t0) => profile.eval((t_s - t0).max(0.0)),
                None => profile.eval(0.0),
            },
            Source::RampDown { shaper, .. } => shaper.jet(),
            Source::Latched { .. } => Jet::constant(self.cfg.release_force_n.min(self.last_ref.value())),
        }
    }

    /// One tick: `mode` and `t0_s` are the loop's, from its last output.
    pub fn tick(&mut self, now_s: f64, mode: Mode, t0_s: Option<f64>, links: &Links) -> Decision {
        let entered_track = mode == Mode::Track && self.last_mode != Mode::Track;
        self.last_mode = mode;
        if mode == Mode::Track {
            if entered_track || self.t0_s.is_none() {
                self.t0_s = t0_s.or(Some(now_s));
            }
        } else {
            self.t0_s = None;
        }
        // The operator's command, once the flight controller is ready for it.
        let mut command = None;
        let mut request_flight = false;
        let mut refused = None;
        if let Some((cmd, wait)) = self.pending {
            match wait {
                Some(_) if links.fc_ready => command = Some(cmd),
                Some(deadline) if now_s > deadline => {
                    self.commands_refused += 1;
                    refused = Some(Refusal::NotArmed(self.cfg.arm_timeout_s));
                }
                Some(_) => request_flight = true,
                None => command = Some(cmd),
            }
            if !request_flight {
                self.pending = None;
            }
        }
        let mut tripped = None;
        let fc_alive = matches!(links.flight_controller, FcStatus::Alive { .. });
        let fc_lost = self.fc_was_alive && !fc_alive;
        let left_offboard = fc_alive && self.fc_was_ready && !links.fc_ready && mode != Mode::Hover;
        self.fc_was_alive = fc_alive;
        self.fc_was_ready = fc_alive && links.fc_ready;
        let latched = matches!(self.source, Source::Latched { .. } | Source::RampDown { .. });
        let trip_now = if fc_lost {
            Some(Trip::FlightControllerLost)
        } else if left_offboard {
            Some(Trip::FlightControllerLeftOffboard)
        } else if latched {
            None
        } else if !links.ground_alive && mode != Mode::Hover {
            Some(Trip::GroundLost)
        } else {
            match &self.source {
                Source::Stream { at_s, hold_s, .. } if now_s - at_s > *hold_s && mode == Mode::Track => {
                    Some(Trip::StreamLost)
                }
                Source::Profile { profile } if mode == Mode::Track => self
                    .t0_s
                    .filter(|t0| now_s - t0 >= profile.duration_s())
                    .map(|_| Trip::ProfileDone),
                _ => None,
            }
        };
        if let Some(why) = trip_now {
            tripped = Some(why);
            // A trip overrides whatever the operator asked this tick.
            self.pending = None;
            request_flight = false;
            command = self.trip(why, now_s);
        }
        // The ramp-down advances and ends in a retreat.
        if let Source::RampDown { shaper, last_s, why } = &mut self.source {
            let dt = now_s - *last_s;
            *last_s = now_s;
            let jet = shaper.step(dt.max(0.0));
            let why = *why;
            if mode != Mode::Track {
                self.source = Source::Latched { why };
            } else if (jet.value() - shaper.target_n()).abs() < 0.01 && jet.rate().abs() < 0.05 {
                self.source = Source::Latched { why };
                command = Some(ModeCommand::Retreat);
            }
        } else if matches!(self.source, Source::Latched { .. }) && mode == Mode::Track && command.is_none() {
            // Latched (a stop or a loss outside track) and yet in contact: end the track.
            command = Some(ModeCommand::Retreat);
        }
        let force_ref = checked(self.reference_at(now_s), self.limits.max_force_n, self.limits.lambda1);
        self.last_ref = force_ref;
        let safing = match &self.source {
            Source::RampDown { why, .. } | Source::Latched { why } => Some(*why),
            _ => None,
        };
        Decision {
            force_ref,
            command,
            request_flight,
            tripped,
            refused,
            safing,
            source: self.source.name(),
        }
    }
}

/// The jet evaluated `h` seconds on (its own Taylor polynomial, to the fourth order).
pub fn taylor(jet: &Jet, h: f64) -> Jet {
    let d = &jet.0;
    let mut out = [0.0; 5];
    for (n, slot) in out.iter_mut().enumerate() {
        let mut term = 1.0;
        let mut sum = 0.0;
        for (k, dk) in d.iter().enumerate().skip(n) {
            sum += dk * term;
            term *= h / (k - n + 1) as f64;
        }
        *slot = sum;
    }
    Jet(out)
}

/// The reference as the loop may fly it: finite, in [0, max], with z_f,d > 0; otherwise
/// its value alone (clamped), held with zero derivatives.
fn checked(jet: Jet, max: f64, lambda1: f64) -> Jet {
    let finite = jet.0.iter().all(|v| v.is_finite());
    let in_range = (0.0..=max).contains(&jet.value());
    if finite && in_range && jet.rate() + lambda1 * jet.value() > 0.0 {
        return jet;
    }
    let v = if jet.value().is_finite() {
        jet.value().clamp(0.0, max)
    } else {
        0.0
    };
    Jet::constant(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMIT: f64 = 8.0;
    const LAMBDA1: f64 = 60.0;

    fn links() -> Links {
        Links {
            ground_alive: true,
            flight_controller: FcStatus::Alive { age_s: 0.1 },
            fc_ready: true,
        }
    }

    fn sample(f: f64, rate: f64) -> ForceCommand {
        ForceCommand::Sample {
            jet: [f, rate, 0.0, 0.0, 0.0],
            hold_s: 0.2,
        }
    }

    #[test]
    fn taylor_is_exact_on_a_quartic() {
        // f = 1 + 2t + 3t² + 4t³ + 5t⁴ at 0, evaluated at h.
        let jet = Jet([1.0, 2.0, 6.0, 24.0, 120.0]);
        let h = 0.37;
        let f = |t: f64| 1.0 + 2.0 * t + 3.0 * t * t + 4.0 * t.powi(3) + 5.0 * t.powi(4);
        let df = |t: f64| 2.0 + 6.0 * t + 12.0 * t * t + 20.0 * t.powi(3);
        let j = taylor(&jet, h);
        assert!((j.0[0] - f(h)).abs() < 1e-12 && (j.0[1] - df(h)).abs() < 1e-12);
        assert!((j.0[4] - 120.0).abs() < 1e-12);
    }

    #[test]
    fn a_stream_is_flown_and_its_loss_ramps_down_then_detaches() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        let l = links();
        // 50 Hz samples of a slow ramp, 2 ms late; the loop is in track from t = 1 s.
        let mut t = 0.0;
        let mut detached_at = None;
        let mut min_z = f64::INFINITY;
        let mut last: Option<Jet> = None;
        let mut max_step = 0.0_f64;
        for k in 0..2000 {
            t = f64::from(k) * 0.005;
            if k % 4 == 0 && t < 3.0 {
                let f = 1.0 + 0.5 * t;
                s.force_command(&sample(f, 0.5), t, t + 0.002, k == 0)
                    .expect("a good sample");
            }
            let mode = if t >= 1.0 && detached_at.is_none() {
                Mode::Track
            } else {
                Mode::Retreat
            };
            let d = s.tick(t, mode, Some(1.0), &l);
            if mode == Mode::Track {
                min_z = min_z.min(d.force_ref.rate() + LAMBDA1 * d.force_ref.value());
                if let Some(p) = last {
                    max_step = max_step.max((d.force_ref.value() - p.value()).abs());
                }
                last = Some(d.force_ref);
            }
            if t < 3.0 {
                assert!(
                    (d.force_ref.value() - (1.0 + 0.5 * t)).abs() < 0.01,
                    "{t}: {:?}",
                    d.force_ref
                );
                assert_eq!(d.command, None);
            }
            if d.command == Some(ModeCommand::Retreat) {
                detached_at = Some(t);
                assert_eq!(d.safing, Some(Trip::StreamLost));
            }
        }
        // Lost 0.2 s after the last sample at 2.992 s, then a C⁴ ramp from 2.5 N to 0.3 N.
        let at = detached_at.expect("detached");
        assert!(at > 3.3 && at < 8.0, "detached at {at}");
        assert!(min_z > 0.0, "z_f,d {min_z}");
        assert!(max_step < 0.02, "reference step {max_step}");
        // Latched: samples are refused until a mode command.
        assert!(matches!(
            s.force_command(&sample(1.0, 0.0), t, t, false),
            Err(Refusal::Latched(_))
        ));
        s.mode_command(ModeCommand::Align, &l, t).expect("accepted");
        s.force_command(&sample(1.0, 0.0), t + 0.1, t + 0.1, false)
            .expect("accepted again");
    }

    #[test]
    fn a_stop_outside_track_holds_and_a_latched_track_is_ended() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        s.tick(0.0, Mode::Approach, None, &links());
        s.force_command(&ForceCommand::Stop, 0.0, 0.001, true)
            .expect("stop is always taken");
        let d = s.tick(0.005, Mode::Approach, None, &links());
        assert_eq!((d.command, d.safing), (Some(ModeCommand::Hold), Some(Trip::Stopped)));
        // Contact all the same (the hold came a tick late): the track is ended at once.
        let d = s.tick(0.01, Mode::Track, Some(0.01), &links());
        assert_eq!(d.command, Some(ModeCommand::Retreat));
        assert_eq!(d.source, FdSource::Latched);
    }

    #[test]
    fn a_stop_in_hover_drops_a_flight_command_still_waiting() {
        let not_ready = Links {
            fc_ready: false,
            ..links()
        };
        // Waiting for arming, or only for the next tick: the stop drops it either way.
        for (waiting, ready_at) in [(&not_ready, &links()), (&links(), &links())] {
            let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
            s.tick(0.0, Mode::Hover, None, waiting);
            s.mode_command(ModeCommand::Align, waiting, 0.0).expect("accepted");
            s.force_command(&ForceCommand::Stop, 0.0, 0.001, true)
                .expect("stop is always taken");
            for k in 1..50 {
                let d = s.tick(f64::from(k) * 0.01, Mode::Hover, None, ready_at);
                assert_eq!((d.command, d.request_flight), (None, false), "tick {k}");
            }
            // A new command is obeyed (and clears the latch).
            s.mode_command(ModeCommand::Align, ready_at, 0.5).expect("accepted");
            let d = s.tick(0.51, Mode::Hover, None, ready_at);
            assert_eq!(d.command, Some(ModeCommand::Align));
        }
        // A hold waiting is kept (it moves nothing).
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        s.tick(0.0, Mode::Hover, None, &links());
        s.mode_command(ModeCommand::Hold, &links(), 0.0).expect("accepted");
        s.force_command(&ForceCommand::Stop, 0.0, 0.001, true)
            .expect("stop is always taken");
        assert_eq!(
            s.tick(0.01, Mode::Hover, None, &links()).command,
            Some(ModeCommand::Hold)
        );
    }

    #[test]
    fn steep_or_discontinuous_samples_are_refused_and_stop_is_not_rate_limited() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        // A value in range with a huge rate: z_f,d > 0, but steeper than any shaped stream.
        let steep = ForceCommand::Sample {
            jet: [1.0, 1e6, 0.0, 0.0, 0.0],
            hold_s: 0.2,
        };
        assert!(matches!(
            s.force_command(&steep, 0.0, 0.0, true),
            Err(Refusal::TooSteep { order: 1, .. })
        ));
        s.force_command(&sample(1.0, 0.0), 0.0, 0.0, true).expect("ok");
        s.tick(0.005, Mode::Track, Some(0.0), &links());
        // In contact, the rate must continue too.
        assert!(matches!(
            s.force_command(&sample(1.0, 5.0), 0.01, 0.01, false),
            Err(Refusal::Jump { .. })
        ));
        // A flood uses up the bucket; stop still gets through.
        for k in 0..200 {
            let t = 0.02 + f64::from(k) * 1e-5;
            let _ = s.force_command(&sample(1.0, 0.0), t, t, false);
        }
        s.force_command(&ForceCommand::Stop, 0.03, 0.03, false)
            .expect("stop is never rate-limited");
        let d = s.tick(0.035, Mode::Track, Some(0.0), &links());
        assert_eq!(d.safing, Some(Trip::Stopped));
        assert_eq!(d.source, FdSource::RampDown);
    }

    #[test]
    fn flight_commands_wait_for_offboard_and_a_pilot_taking_over_is_a_trip() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        let not_ready = Links {
            fc_ready: false,
            ..links()
        };
        s.tick(0.0, Mode::Hover, None, &not_ready);
        s.mode_command(ModeCommand::Align, &not_ready, 0.0).expect("accepted");
        // Waiting: the agent asks for offboard and arming, the loop gets nothing yet.
        for k in 1..100 {
            let d = s.tick(f64::from(k) * 0.01, Mode::Hover, None, &not_ready);
            assert!(d.request_flight && d.command.is_none());
        }
        let d = s.tick(1.0, Mode::Hover, None, &links());
        assert_eq!((d.command, d.request_flight), (Some(ModeCommand::Align), false));
        // The pilot switches out of offboard during the align: hold, latched.
        s.tick(1.1, Mode::Align, None, &links());
        let d = s.tick(1.2, Mode::Align, None, &not_ready);
        assert_eq!(d.tripped, Some(Trip::FlightControllerLeftOffboard));
        assert_eq!(d.command, Some(ModeCommand::Hold));
        // Never ready: the waiting command is given up after the timeout, and counted.
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        s.mode_command(ModeCommand::Approach, &not_ready, 0.0)
            .expect("accepted");
        let refused: Vec<_> = (1..700)
            .filter_map(|k| s.tick(f64::from(k) * 0.01, Mode::Hover, None, &not_ready).refused)
            .collect();
        assert_eq!(refused, vec![Refusal::NotArmed(5.0)]);
        assert_eq!(s.commands_refused, 1);
    }

    #[test]
    fn the_reference_handed_to_the_loop_is_checked() {
        assert_eq!(
            checked(Jet([0.5, -100.0, 0.0, 0.0, 0.0]), LIMIT, LAMBDA1),
            Jet::constant(0.5)
        );
        assert_eq!(
            checked(Jet([9.0, 0.0, 0.0, 0.0, 0.0]), LIMIT, LAMBDA1),
            Jet::constant(LIMIT)
        );
        assert_eq!(
            checked(Jet([f64::NAN, 0.0, 0.0, 0.0, 0.0]), LIMIT, LAMBDA1),
            Jet::constant(0.0)
        );
        let fine = Jet([2.0, 0.5, 0.1, 0.0, 0.0]);
        assert_eq!(checked(fine, LIMIT, LAMBDA1), fine);
    }

    #[test]
    fn a_stale_sample_is_held_not_extrapolated() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        // A rising sample, then silence while still approaching.
        s.force_command(&sample(1.0, 0.5), 0.0, 0.0, true).expect("ok");
        let d = s.tick(10.0, Mode::Approach, None, &links());
        assert!(
            (d.force_ref.value() - (1.0 + 0.5 * 0.2)).abs() < 1e-9,
            "{:?}",
            d.force_ref
        );
        // Contact long after: the stream is lost, the ramp starts from the held value.
        let d = s.tick(10.005, Mode::Track, Some(10.005), &links());
        assert_eq!(d.tripped, Some(Trip::StreamLost));
        assert!(d.force_ref.value() <= 1.1 + 1e-6, "{:?}", d.force_ref);
    }

    #[test]
    fn bad_commands_are_refused_counted_and_change_nothing() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        let l = links();
        s.force_command(&sample(1.0, 0.0), 0.0, 0.0, true).expect("ok");
        let d = s.tick(0.01, Mode::Track, Some(0.0), &l);
        assert!((d.force_ref.value() - 1.0).abs() < 1e-9);
        let bad = [
            sample(LIMIT + 1.0, 0.0),
            sample(f64::NAN, 0.0),
            sample(1.0, -70.0), // z_f,d < 0
            ForceCommand::Sample {
                jet: [1.0, 0.0, 0.0, 0.0, 0.0],
                hold_s: 5.0,
            },
            sample(2.0, 0.0), // a 1 N jump in track
        ];
        for (k, cmd) in bad.iter().enumerate() {
            let t = 0.1 + k as f64 * 0.1;
            assert!(s.force_command(cmd, t, t, false).is_err(), "{cmd:?}");
        }
        assert_eq!(s.commands_refused, bad.len() as u64);
        let d = s.tick(0.1, Mode::Track, Some(0.0), &l);
        assert!((d.force_ref.value() - 1.0).abs() < 1e-9);
        // Too fast: a burst of 25 passes (jitter), a flood does not.
        let refused_before = s.commands_refused;
        let flood: Vec<bool> = (0..100)
            .map(|k| {
                let t = 0.6 + f64::from(k) * 1e-5;
                s.force_command(&sample(1.0, 0.0), t, t, false).is_ok()
            })
            .collect();
        let passed = flood.iter().filter(|ok| **ok).count();
        assert!((25..=27).contains(&passed), "{passed} of a flood passed");
        assert_eq!(s.commands_refused - refused_before, 100 - passed as u64);
    }

    #[test]
    fn ground_loss_ramps_down_in_track_and_holds_elsewhere() {
        let l = links();
        let lost = Links {
            ground_alive: false,
            ..l
        };
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        let d = s.tick(0.0, Mode::Align, None, &lost);
        assert_eq!(
            (d.tripped, d.command),
            (Some(Trip::GroundLost), Some(ModeCommand::Hold))
        );

        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        s.force_command(&sample(2.0, 0.0), 0.0, 0.0, true).expect("ok");
        s.tick(0.0, Mode::Track, Some(0.0), &l);
        let d = s.tick(0.005, Mode::Track, Some(0.0), &lost);
        assert_eq!((d.tripped, d.command), (Some(Trip::GroundLost), None));
        let mut t = 0.005;
        let mut prev = d.force_ref.value();
        let end = loop {
            t += 0.005;
            let d = s.tick(t, Mode::Track, Some(0.0), &lost);
            assert!(d.force_ref.value() <= prev + 1e-9, "ramps down");
            prev = d.force_ref.value();
            if d.command.is_some() {
                break (t, d.command);
            }
            assert!(t < 10.0);
        };
        assert_eq!(end.1, Some(ModeCommand::Retreat));
        assert!((prev - 0.3).abs() < 0.02);
        // The ground coming back does not resume anything.
        let d = s.tick(t + 1.0, Mode::Hover, None, &l);
        assert_eq!(d.command, None);
        assert_eq!(d.safing, Some(Trip::GroundLost));
    }

    #[test]
    fn a_lost_flight_controller_holds_at_once_and_blocks_flight_commands() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        s.force_command(&sample(2.0, 0.0), 0.0, 0.0, true).expect("ok");
        s.tick(0.0, Mode::Track, Some(0.0), &links());
        let lost = Links {
            ground_alive: true,
            flight_controller: FcStatus::Lost { age_s: 3.1 },
            fc_ready: false,
        };
        let d = s.tick(0.005, Mode::Track, Some(0.0), &lost);
        assert_eq!(
            (d.tripped, d.command),
            (Some(Trip::FlightControllerLost), Some(ModeCommand::Hold))
        );
        assert_eq!(
            s.mode_command(ModeCommand::Approach, &lost, 0.01),
            Err(Refusal::NoFlightController)
        );
        assert_eq!(s.commands_refused, 1);
    }

    #[test]
    fn a_profile_is_flown_from_t0_and_ends_in_a_retreat() {
        let mut s = Supervisor::new(SupervisorConfig::default(), LIMIT, LAMBDA1);
        let profile = ForceProfile::Constant {
            force_n: 1.5,
            duration_s: 2.0,
        };
        s.force_command(&ForceCommand::Profile { profile }, 0.0, 0.0, true)
            .expect("ok");
        let d = s.tick(0.5, Mode::Approach, None, &links());
        assert!((d.force_ref.value() - 1.5).abs() < 1e-9);
        let mut retreat = None;
        let mut tripped = None;
        for k in 0..2000 {
            let t = 1.0 + f64::from(k) * 0.005;
            let d = s.tick(t, Mode::Track, Some(1.0), &links());
            if d.tripped.is_some() {
                tripped = Some((t, d.tripped));
            }
            if t < 3.0 - 1e-9 {
                assert!((d.force_ref.value() - 1.5).abs() < 1e-9);
            }
            if d.command == Some(ModeCommand::Retreat) {
                retreat = Some((t, d.force_ref.value()));
                break;
            }
        }
        // At the profile's end the force is ramped down from 1.5 N, then the tool detaches.
        let (t_trip, why) = tripped.expect("tripped");
        assert_eq!(why, Some(Trip::ProfileDone));
        assert!((t_trip - 3.0).abs() < 0.01, "{t_trip}");
        let (at, f) = retreat.expect("retreats");
        assert!(at > 3.5 && at < 8.0 && (f - 0.3).abs() < 0.02, "{at} {f}");
    }
}
