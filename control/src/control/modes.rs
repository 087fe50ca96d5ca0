//! The mode state machine: hover → align → approach → track → retreat → hover.
//!
//! Pure: it sees booleans and the measured force, keeps its own timers from the `dt` it
//! is given, and says which mode the loop is in and why it changed. Each mode is in one
//! file, `modes/<mode>.rs`: its transitions out (for the machine), and what the loop does
//! in it (its guards, its entry actions and its reference s_z,d). This file has what all
//! modes share: the contact debounce, the dwell timers and the safety checks that win
//! over every mode's own rules.
//!
//! | from | to | when |
//! |---|---|---|
//! | hover | align | `Align` command, features fresh (else rejected: `NoFeatures`) |
//! | align | approach | `Approach` command or auto-advance, aligned for the dwell time (else `NotAligned`) |
//! | align | hover | `Hold`/`Retreat` command; features lost (`FeatureLoss`) |
//! | approach | track | contact: force above threshold for the debounce time, in new samples (t0 latched) |
//! | approach | hover | `Hold` command; features lost |
//! | approach | retreat | contact with the features lost |
//! | approach | retreat | `Retreat` command; past the expected contact depth (`NoContact`); sensor fault |
//! | track | retreat | `Retreat`/`Hold` command (the supervisor's too: a profile's end, after its ramp-down); over force; slid or turned from where it pressed beyond `max_slide_m` / `max_yaw_deviation_rad` (`Displaced`); features lost; detached longer than allowed; sensor fault |
//! | align | hover | sensor fault (force or state estimate unusable for `input_timeout_s`) |
//! | hover, retreat | — | sensor fault: `Align`/`Approach` refused (`SensorFault`) |
//! | retreat | hover | stand-off reached; `Hold` once out of contact (refused while touching: `InContact`) |
//!
//! In track a short detachment is not a mode change: the filter keeps running and, by
//! Theorem 1 (z_f,d > 0), drives the tool back onto the surface. Over-force is checked
//! in every mode that can touch (approach, track) and wins over everything else.

use aerotouch_proto::param::Spec;
use aerotouch_proto::{Mode, ModeCommand, TransitionReason};
use serde::{Deserialize, Serialize};

pub(super) mod align;
pub(super) mod approach;
pub(super) mod hover;
pub(super) mod retreat;
pub(super) mod track;

/// The modes' thresholds and speeds (`[controller.modes]`). The machine uses the
/// thresholds; the loop uses the speeds and distances of each mode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModesConfig {
    /// Camera depth s_z,d to align at and retreat to, m.
    pub standoff_m: f64,
    /// ṡ_z,d during approach (docs/control-law.md: ≤ 5 cm/s), m/s.
    pub approach_speed_mps: f64,
    /// The last stretch of the approach: once s_z,d is within `touchdown_zone_m` of the
    /// expected contact depth l_cee it moves at `touchdown_speed_mps` (a guarded move).
    /// The tip meets the board at the vehicle's speed, and the impact's overshoot,
    /// ≈ v·√(k_e·m), is what the force loop then spends seconds working off.
    pub touchdown_zone_m: f64,
    pub touchdown_speed_mps: f64,
    /// In track with the feed-forward force path, f_d's feed-forward rises from nothing at
    /// contact to f_d over this long (a quintic smoothstep, 0: at once), s. A step would pitch the
    /// vehicle forward at once to push, and the pitching swings the tool's tip back off the
    /// surface that it touches with only ≈ 2 mm at the contact threshold: the arm's base
    /// sits 8 cm below the centre of mass, so 2° of pitch takes the tool ≈ 3 mm back. In 18
    /// runs of the paper's comparison task from t0 (3 tilts × 6 seeds) a step lifted the tool
    /// in 3 (true M 1.07–1.31 N) and a 0.75 s blend in none (0.99–1.06 N; true μ from t0
    /// 0.157 → 0.152 N), measured with the bare tip of friction 0.3; with a PTFE tip a step
    /// lifted it in 1 of 18 and 0.5, 0.75 and 1 s in none.
    pub touchdown_blend_s: f64,
    /// Give up the approach this far past the expected contact depth l_cee, m.
    pub approach_overtravel_m: f64,
    pub retreat_speed_mps: f64,
    /// Blind retreat (no fresh features when it starts): back off this far along the
    /// surface's last known normal, m.
    pub blind_retreat_m: f64,
    /// Contact: measured force above this for `contact_debounce_s` of new samples.
    pub contact_threshold_n: f64,
    pub contact_debounce_s: f64,
    /// Detached: measured force below this for `contact_debounce_s`.
    pub release_threshold_n: f64,
    /// Longest detachment tolerated in track before retreating.
    pub max_detach_s: f64,
    /// Retreat at once above this measured force.
    pub force_limit_n: f64,
    /// In track, retreat at once (`displaced`) when the vehicle has slid further than this
    /// along the surface from where it was at first contact, m ...
    pub max_slide_m: f64,
    /// ... or turned further than this in yaw, rad ...
    pub max_yaw_deviation_rad: f64,
    /// ... or a feature point came nearer than this to the image's border, px: past these
    /// a push has taken the vehicle, and what comes next (the features leaving the image,
    /// a rotor nearing the board) would end the task worse. Fixed at start-up.
    pub min_edge_margin_px: f64,
    /// Aligned: |e_s,r|∞ below this (rad) and |e_s,t|∞ below `aligned_trans_tol_m` ...
    pub aligned_rot_tol_rad: f64,
    pub aligned_trans_tol_m: f64,
    /// ... for this long.
    pub aligned_dwell_s: f64,
    /// Features older than this are stale (feature loss), s.
    pub feature_timeout_s: f64,
    /// A force sample or state estimate unusable for longer than this is a sensor fault, s.
    pub input_timeout_s: f64,
    /// Advance align → approach and track → retreat without operator commands.
    pub auto_advance: bool,
}

impl ModesConfig {
    /// The safety limits: the force limit, the speeds into the surface, and how long the
    /// machine tolerates a detachment, stale features or unusable inputs.
    pub const PARAMS: &'static [Spec] = &[
        Spec::positive("standoff_m", "m"),
        Spec::positive("approach_speed_mps", "m/s").safety(),
        Spec::non_negative("touchdown_zone_m", "m"),
        Spec::positive("touchdown_speed_mps", "m/s").safety(),
        Spec::non_negative("touchdown_blend_s", "s"),
        Spec::positive("approach_overtravel_m", "m").safety(),
        Spec::positive("retreat_speed_mps", "m/s"),
        Spec::positive("blind_retreat_m", "m"),
        Spec::positive("contact_threshold_n", "N"),
        Spec::non_negative("contact_debounce_s", "s"),
        Spec::non_negative("release_threshold_n", "N"),
        Spec::positive("max_detach_s", "s").safety(),
        Spec::positive("force_limit_n", "N").safety(),
        Spec::positive("max_slide_m", "m").safety(),
        Spec::positive("max_yaw_deviation_rad", "rad").safety(),
        // A margin is weakened by lowering it, which `safety` would allow over the link.
        Spec::non_negative("min_edge_margin_px", "px").fixed(),
        Spec::positive("aligned_rot_tol_rad", "rad"),
        Spec::positive("aligned_trans_tol_m", "m"),
        Spec::non_negative("aligned_dwell_s", "s"),
        Spec::positive("feature_timeout_s", "s").safety(),
        Spec::positive("input_timeout_s", "s").safety(),
    ];
}

impl Default for ModesConfig {
    fn default() -> Self {
        ModesConfig {
            standoff_m: 0.5,
            approach_speed_mps: 0.05,
            touchdown_zone_m: 0.1,
            touchdown_speed_mps: 0.02,
            touchdown_blend_s: 0.75,
            approach_overtravel_m: 0.1,
            retreat_speed_mps: 0.05,
            blind_retreat_m: 0.2,
            contact_threshold_n: 0.3,
            contact_debounce_s: 0.015,
            release_threshold_n: 0.1,
            max_detach_s: 2.0,
            force_limit_n: 8.0,
            max_slide_m: 0.1,
            max_yaw_deviation_rad: 0.14,
            min_edge_margin_px: 40.0,
            aligned_rot_tol_rad: 0.03,
            aligned_trans_tol_m: 0.02,
            aligned_dwell_s: 1.0,
            feature_timeout_s: 0.25,
            input_timeout_s: 0.1,
            auto_advance: true,
        }
    }
}

/// What the machine looks at each tick.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ModeInputs {
    pub command: Option<ModeCommand>,
    /// A valid feature set arrived within the feature timeout.
    pub features_fresh: bool,
    /// Alignment errors are below their tolerances now.
    pub aligned: bool,
    /// Measured contact force, N.
    pub force_n: f64,
    /// `force_n` is a new sample (false: the last one, held because no new one came): only
    /// new samples count towards the contact and release debounces, so one noisy sample
    /// that a late sensor stream holds for several ticks is not a contact.
    pub force_fresh: bool,
    /// The retreat has reached the stand-off (or its blind distance).
    pub retreat_done: bool,
    /// The approach passed the expected contact depth without touching.
    pub approach_exhausted: bool,
    /// The force sample or the state estimate has been unusable for too long.
    pub sensor_fault: bool,
    /// In track: slid or turned beyond `max_slide_m` / `max_yaw_deviation_rad`, or a feature
    /// within `min_edge_margin_px` of the image's border.
    pub displaced: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    pub from: Mode,
    pub to: Mode,
    pub reason: TransitionReason,
}

/// Why a command was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Rejection {
    #[error("no valid features: cannot align")]
    NoFeatures,
    #[error("not aligned yet: cannot approach")]
    NotAligned,
    #[error("in contact: retreat first")]
    InContact,
    #[error("sensor fault: force or state estimate unusable")]
    SensorFault,
    #[error("command {command:?} does not apply in mode {mode}")]
    NotApplicable { mode: Mode, command: ModeCommand },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModeStep {
    pub mode: Mode,
    pub transition: Option<Transition>,
    pub rejected: Option<Rejection>,
    /// Debounced contact state.
    pub in_contact: bool,
    /// In track but out of contact (the Theorem 1 re-contact phase).
    pub detached: bool,
}

#[derive(Debug, Clone, Copy)]
pub struct ModeMachine {
    params: ModesConfig,
    mode: Mode,
    aligned_for_s: f64,
    above_for_s: f64,
    below_for_s: f64,
    in_contact: bool,
    detached_for_s: f64,
}

impl ModeMachine {
    pub fn new(params: ModesConfig) -> Self {
        ModeMachine {
            params,
            mode: Mode::Hover,
            aligned_for_s: 0.0,
            above_for_s: 0.0,
            below_for_s: 0.0,
            in_contact: false,
            detached_for_s: 0.0,
        }
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    pub fn in_contact(&self) -> bool {
        self.in_contact
    }

    pub fn update(&mut self, input: &ModeInputs, dt: f64) -> ModeStep {
        let p = self.params;
        // Debounced contact, over new samples only.
        if input.force_fresh {
            self.above_for_s = if input.force_n > p.contact_threshold_n {
                self.above_for_s + dt
            } else {
                0.0
            };
            self.below_for_s = if input.force_n < p.release_threshold_n {
                self.below_for_s + dt
            } else {
                0.0
            };
        }
        if self.above_for_s >= p.contact_debounce_s {
            self.in_contact = true;
        }
        if self.below_for_s >= p.contact_debounce_s {
            self.in_contact = false;
        }
        self.aligned_for_s = if self.mode == Mode::Align && input.aligned && input.features_fresh {
            self.aligned_for_s + dt
        } else {
            0.0
        };
        self.detached_for_s = if self.mode == Mode::Track && !self.in_contact {
            self.detached_for_s + dt
        } else {
            0.0
        };

        let (next, rejected) = self.decide(input);
        let transition = next.map(|(to, reason)| Transition {
            from: self.mode,
            to,
            reason,
        });
        if let Some(t) = transition {
            self.mode = t.to;
            self.aligned_for_s = 0.0;
            self.detached_for_s = 0.0;
        }
        ModeStep {
            mode: self.mode,
            transition,
            rejected,
            in_contact: self.in_contact,
            detached: self.mode == Mode::Track && !self.in_contact,
        }
    }

    /// Safety first (over-force in a mode that may touch, then blind sensors), then the
    /// current mode's own transitions (its file: `modes/<mode>.rs`).
    fn decide(&self, input: &ModeInputs) -> Decision {
        use Mode::*;
        use ModeCommand as C;
        use TransitionReason as R;
        let p = self.params;
        if matches!(self.mode, Approach | Track) && input.force_n > p.force_limit_n {
            return (Some((Retreat, R::OverForce)), None);
        }
        if input.sensor_fault {
            match self.mode {
                Approach | Track => return (Some((Retreat, R::SensorFault)), None),
                Align => return (Some((Hover, R::SensorFault)), None),
                Hover | Retreat => {}
            }
            // Only commands that stop something still apply.
            if input.command.is_some_and(|c| !matches!(c, C::Hold | C::Retreat)) {
                return (None, Some(Rejection::SensorFault));
            }
        }
        match self.mode {
            Hover => hover::next(self, input),
            Align => align::next(self, input),
            Approach => approach::next(self, input),
            Track => track::next(self, input),
            Retreat => retreat::next(self, input),
        }
    }

    /// A command that does not apply in the current mode.
    fn not_applicable(&self, command: ModeCommand) -> Rejection {
        Rejection::NotApplicable {
            mode: self.mode,
            command,
        }
    }
}

/// The next mode and why, or why a command was refused.
type Decision = (Option<(Mode, TransitionReason)>, Option<Rejection>);

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.005;

    fn params() -> ModesConfig {
        ModesConfig {
            auto_advance: false,
            ..ModesConfig::default()
        }
    }

    fn ok() -> ModeInputs {
        ModeInputs {
            features_fresh: true,
            force_fresh: true,
            ..Default::default()
        }
    }

    /// Drives the machine `seconds` with the same inputs; returns the first transition.
    fn run(m: &mut ModeMachine, input: ModeInputs, seconds: f64) -> Option<Transition> {
        let mut first = None;
        let mut inp = input;
        for _ in 0..((seconds / DT).round() as usize).max(1) {
            let step = m.update(&inp, DT);
            first = first.or(step.transition);
            inp.command = None;
        }
        first
    }

    fn cmd(c: ModeCommand) -> ModeInputs {
        ModeInputs {
            command: Some(c),
            ..ok()
        }
    }

    /// A machine brought to `mode` through the normal sequence.
    fn machine_in(mode: Mode) -> ModeMachine {
        let mut m = ModeMachine::new(params());
        if mode == Mode::Hover {
            return m;
        }
        run(&mut m, cmd(ModeCommand::Align), DT);
        if mode == Mode::Align {
            return m;
        }
        run(&mut m, ModeInputs { aligned: true, ..ok() }, 1.1);
        run(
            &mut m,
            ModeInputs {
                aligned: true,
                ..cmd(ModeCommand::Approach)
            },
            DT,
        );
        if mode == Mode::Approach {
            return m;
        }
        run(&mut m, ModeInputs { force_n: 1.0, ..ok() }, 0.05);
        if mode == Mode::Track {
            return m;
        }
        run(
            &mut m,
            ModeInputs {
                force_n: 1.0,
                ..cmd(ModeCommand::Retreat)
            },
            DT,
        );
        assert_eq!(m.mode(), Mode::Retreat);
        m
    }

    fn expect(t: Option<Transition>, from: Mode, to: Mode, reason: TransitionReason) {
        assert_eq!(t, Some(Transition { from, to, reason }));
    }

    #[test]
    fn the_normal_sequence() {
        for mode in Mode::ALL {
            assert_eq!(machine_in(mode).mode(), mode);
        }
        let mut m = machine_in(Mode::Retreat);
        expect(
            run(
                &mut m,
                ModeInputs {
                    retreat_done: true,
                    ..ok()
                },
                DT,
            ),
            Mode::Retreat,
            Mode::Hover,
            TransitionReason::RetreatDone,
        );
    }

    #[test]
    fn align_needs_features() {
        let mut m = ModeMachine::new(params());
        let step = m.update(
            &ModeInputs {
                command: Some(ModeCommand::Align),
                ..Default::default()
            },
            DT,
        );
        assert_eq!(step.rejected, Some(Rejection::NoFeatures));
        assert_eq!(step.mode, Mode::Hover);
        let step = m.update(&cmd(ModeCommand::Approach), DT);
        assert_eq!(step.rejected, Some(Rejection::NotAligned));
    }

    #[test]
    fn approach_needs_the_full_dwell() {
        let mut m = machine_in(Mode::Align);
        run(&mut m, ModeInputs { aligned: true, ..ok() }, 0.5);
        let step = m.update(
            &ModeInputs {
                aligned: true,
                ..cmd(ModeCommand::Approach)
            },
            DT,
        );
        assert_eq!(step.rejected, Some(Rejection::NotAligned));
        // A glitch resets the dwell.
        run(&mut m, ModeInputs { aligned: true, ..ok() }, 0.7);
        run(&mut m, ok(), DT);
        run(&mut m, ModeInputs { aligned: true, ..ok() }, 0.7);
        let step = m.update(
            &ModeInputs {
                aligned: true,
                ..cmd(ModeCommand::Approach)
            },
            DT,
        );
        assert_eq!(step.rejected, Some(Rejection::NotAligned));
        run(&mut m, ModeInputs { aligned: true, ..ok() }, 0.4);
        let step = m.update(
            &ModeInputs {
                aligned: true,
                ..cmd(ModeCommand::Approach)
            },
            DT,
        );
        assert_eq!(step.mode, Mode::Approach);
    }

    #[test]
    fn auto_advance_runs_the_task_without_commands() {
        let mut m = ModeMachine::new(ModesConfig {
            auto_advance: true,
            ..params()
        });
        run(&mut m, cmd(ModeCommand::Align), DT);
        expect(
            run(&mut m, ModeInputs { aligned: true, ..ok() }, 1.2),
            Mode::Align,
            Mode::Approach,
            TransitionReason::Aligned,
        );
        run(&mut m, ModeInputs { force_n: 1.0, ..ok() }, 0.05);
        assert_eq!(m.mode(), Mode::Track);
        // The track's end is the supervisor's (a profile's end is a ramp-down, then a
        // retreat command): the machine keeps tracking.
        assert_eq!(run(&mut m, ModeInputs { force_n: 1.0, ..ok() }, 40.0), None);
    }

    #[test]
    fn contact_is_debounced() {
        let mut m = machine_in(Mode::Approach);
        // One noisy sample above threshold is not contact.
        run(&mut m, ModeInputs { force_n: 0.5, ..ok() }, DT);
        assert_eq!(run(&mut m, ok(), 0.1), None);
        expect(
            run(&mut m, ModeInputs { force_n: 0.5, ..ok() }, 0.03),
            Mode::Approach,
            Mode::Track,
            TransitionReason::Contact,
        );
    }

    /// A late sensor stream holds one noisy sample for several ticks: that is still one
    /// sample, not a contact; the same force in new samples is.
    #[test]
    fn a_held_sample_is_not_counted_again() {
        let mut m = machine_in(Mode::Approach);
        run(&mut m, ModeInputs { force_n: 0.5, ..ok() }, DT);
        let held = ModeInputs {
            force_n: 0.5,
            force_fresh: false,
            ..ok()
        };
        assert_eq!(run(&mut m, held, 0.1), None, "a held sample made a contact");
        expect(
            run(&mut m, ModeInputs { force_n: 0.5, ..ok() }, 0.03),
            Mode::Approach,
            Mode::Track,
            TransitionReason::Contact,
        );
        // Out of contact the same way: a held low sample is not a release.
        let mut m = machine_in(Mode::Track);
        let low_held = ModeInputs {
            force_n: 0.0,
            force_fresh: false,
            ..ok()
        };
        run(&mut m, ModeInputs { force_n: 1.0, ..ok() }, 0.05);
        run(&mut m, ModeInputs { force_n: 0.0, ..ok() }, DT);
        run(&mut m, low_held, 0.1);
        assert!(m.in_contact(), "a held sample released the contact");
    }

    #[test]
    fn over_force_retreats_from_approach_and_track() {
        for mode in [Mode::Approach, Mode::Track] {
            let mut m = machine_in(mode);
            expect(
                run(&mut m, ModeInputs { force_n: 9.0, ..ok() }, DT),
                mode,
                Mode::Retreat,
                TransitionReason::OverForce,
            );
        }
    }

    #[test]
    fn short_detachment_is_tolerated_long_one_is_not() {
        let mut m = machine_in(Mode::Track);
        let step = {
            run(&mut m, ok(), 1.0);
            m.update(&ok(), DT)
        };
        assert!(step.detached && step.mode == Mode::Track);
        // Re-contact (Theorem 1) clears the timer.
        run(&mut m, ModeInputs { force_n: 1.0, ..ok() }, 0.05);
        assert_eq!(run(&mut m, ok(), 1.9), None);
        run(&mut m, ModeInputs { force_n: 1.0, ..ok() }, 0.05);
        expect(
            run(&mut m, ok(), 2.2),
            Mode::Track,
            Mode::Retreat,
            TransitionReason::ContactLost,
        );
    }

    /// Displaced in track: a retreat, before the features it is about to lose count (a
    /// push ends in the defined retreat, not in a feature loss); outside track it means nothing.
    #[test]
    fn a_displaced_vehicle_retreats_before_its_features_are_lost() {
        let mut m = machine_in(Mode::Track);
        let displaced = ModeInputs {
            displaced: true,
            features_fresh: false,
            ..ok()
        };
        expect(
            run(&mut m, displaced, DT),
            Mode::Track,
            Mode::Retreat,
            TransitionReason::Displaced,
        );
        for mode in [Mode::Hover, Mode::Align, Mode::Approach, Mode::Retreat] {
            let mut m = machine_in(mode);
            let still = ModeInputs {
                displaced: true,
                ..ok()
            };
            assert_eq!(run(&mut m, still, 0.5).map(|t| t.reason), None, "{mode:?}");
        }
    }

    #[test]
    fn feature_loss_is_safe_in_every_mode() {
        let lost = ModeInputs {
            features_fresh: false,
            force_n: 1.0,
            force_fresh: true,
            ..Default::default()
        };
        let mut m = machine_in(Mode::Align);
        expect(
            run(&mut m, lost, DT),
            Mode::Align,
            Mode::Hover,
            TransitionReason::FeatureLoss,
        );
        let mut m = machine_in(Mode::Approach);
        expect(
            run(&mut m, ModeInputs { force_n: 0.0, ..lost }, DT),
            Mode::Approach,
            Mode::Hover,
            TransitionReason::FeatureLoss,
        );
        let mut m = machine_in(Mode::Track);
        expect(
            run(&mut m, lost, DT),
            Mode::Track,
            Mode::Retreat,
            TransitionReason::FeatureLoss,
        );
        // Retreat continues blind (the loop backs off along the surface's last normal).
        let mut m = machine_in(Mode::Retreat);
        assert_eq!(run(&mut m, lost, 0.5), None);
    }

    #[test]
    fn sensor_faults_stop_what_may_touch() {
        let fault = ModeInputs {
            sensor_fault: true,
            ..ok()
        };
        for (mode, to) in [
            (Mode::Align, Mode::Hover),
            (Mode::Approach, Mode::Retreat),
            (Mode::Track, Mode::Retreat),
        ] {
            let mut m = machine_in(mode);
            expect(
                run(
                    &mut m,
                    ModeInputs {
                        force_n: if mode == Mode::Track { 1.0 } else { 0.0 },
                        ..fault
                    },
                    DT,
                ),
                mode,
                to,
                TransitionReason::SensorFault,
            );
        }
        let mut m = machine_in(Mode::Hover);
        assert_eq!(run(&mut m, fault, 0.5), None);
        // While the fault lasts nothing new starts; stopping commands still apply.
        let step = m.update(
            &ModeInputs {
                command: Some(ModeCommand::Align),
                ..fault
            },
            DT,
        );
        assert_eq!((step.mode, step.rejected), (Mode::Hover, Some(Rejection::SensorFault)));
        let mut m = machine_in(Mode::Retreat);
        run(&mut m, ModeInputs { force_n: 0.0, ..fault }, 0.05);
        let step = m.update(
            &ModeInputs {
                command: Some(ModeCommand::Hold),
                force_n: 0.0,
                ..fault
            },
            DT,
        );
        assert_eq!((step.mode, step.rejected), (Mode::Hover, None));
        // Contact confirmed in the tick the features go stale: retreat, not track.
        let mut m = machine_in(Mode::Approach);
        run(&mut m, ModeInputs { force_n: 1.0, ..ok() }, 2.0 * DT);
        let blind_touch = ModeInputs {
            force_n: 1.0,
            force_fresh: true,
            ..Default::default()
        };
        expect(
            run(&mut m, blind_touch, DT),
            Mode::Approach,
            Mode::Retreat,
            TransitionReason::FeatureLoss,
        );
    }

    #[test]
    fn approach_without_contact_gives_up() {
        let mut m = machine_in(Mode::Approach);
        expect(
            run(
                &mut m,
                ModeInputs {
                    approach_exhausted: true,
                    ..ok()
                },
                DT,
            ),
            Mode::Approach,
            Mode::Retreat,
            TransitionReason::NoContact,
        );
    }

    #[test]
    fn hold_in_contact_means_retreat() {
        let mut m = machine_in(Mode::Track);
        expect(
            run(
                &mut m,
                ModeInputs {
                    force_n: 1.0,
                    ..cmd(ModeCommand::Hold)
                },
                DT,
            ),
            Mode::Track,
            Mode::Retreat,
            TransitionReason::Commanded,
        );
        let step = m.update(
            &ModeInputs {
                force_n: 1.0,
                ..cmd(ModeCommand::Hold)
            },
            DT,
        );
        assert_eq!(step.rejected, Some(Rejection::InContact));
        run(&mut m, ok(), 0.05);
        let step = m.update(&cmd(ModeCommand::Hold), DT);
        assert_eq!(step.mode, Mode::Hover);
    }

    /// Every (mode, command) pair gives a transition, a rejection, or a deliberate no-op,
    /// and never leaves the mode set.
    #[test]
    fn every_command_in_every_mode_is_defined() {
        let commands = [
            ModeCommand::Hold,
            ModeCommand::Align,
            ModeCommand::Approach,
            ModeCommand::Retreat,
        ];
        for mode in Mode::ALL {
            for c in commands {
                let mut m = machine_in(mode);
                let force = if matches!(mode, Mode::Track | Mode::Retreat) {
                    1.0
                } else {
                    0.0
                };
                let step = m.update(
                    &ModeInputs {
                        force_n: force,
                        ..cmd(c)
                    },
                    DT,
                );
                let noop = step.transition.is_none() && step.rejected.is_none();
                let expected_noop = matches!(
                    (mode, c),
                    (Mode::Hover, ModeCommand::Hold)
                        | (Mode::Align, ModeCommand::Align)
                        | (Mode::Approach, ModeCommand::Approach)
                        | (Mode::Retreat, ModeCommand::Retreat)
                );
                assert_eq!(noop, expected_noop, "{mode} {c:?}: {step:?}");
            }
        }
    }
}
