//! One tick of the operator's side: the handle's sample in; the target f_d to stream, the
//! force to render and the energy balance out.
//!
//! - **Engage** is a dead-man switch: while it is held the handle drives f_d, from where it
//!   was when it was pressed (so engaging never jumps f_d); released, there is no target
//!   (the runtime stops streaming, and the agent ramps down as for a lost stream) and the
//!   device goes limp.
//! - **E-STOP** is reported once per press; it also disengages, until engage is released
//!   and pressed again.
//! - The reflected force is the contact force while the vehicle reports contact and its
//!   report is fresh, the mapping's virtual spring otherwise; everything rendered goes
//!   through the passivity controller (or only its observer, when it is off).

use nalgebra::Vector3;

use crate::device::HandleState;
use crate::mapping::{Contact, Mapping, MappingConfig, MappingError};
use crate::passivity::{PassivityConfig, PassivityController, PassivityStep};

/// What the vehicle last said about the contact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Remote {
    /// The measured contact force, N.
    pub force_n: f64,
    pub in_contact: bool,
    /// How old that report is now, s.
    pub age_s: f64,
}

/// A remote report older than this (s) is not reflected: the spring stands in.
pub const REMOTE_FRESH_S: f64 = 0.25;

/// What one tick decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopOutput {
    pub engaged: bool,
    /// The target to stream, N (None: not engaged).
    pub f_d_target_n: Option<f64>,
    /// E-STOP was pressed on this sample.
    pub estop: bool,
    /// The handle's displacement along the tool axis from where it engaged, m (0 when
    /// not engaged).
    pub displacement_m: f64,
    /// The mapping's force along the axis, N (positive: pushing back): the scaled contact
    /// force, or the virtual spring.
    pub reflected_n: f64,
    /// Whether that is the contact force (false: the virtual spring, or nothing).
    pub reflecting_contact: bool,
    /// What the hand feels along the axis, N: the reflected force with the passivity
    /// controller's damping.
    pub rendered_n: f64,
    /// The force to render, and the balance.
    pub passivity: PassivityStep,
}

/// The operator's side.
#[derive(Debug, Clone)]
pub struct Teleop {
    mapping: Mapping,
    pc: PassivityController,
    origin_m: Option<Vector3<f64>>,
    /// The origin every engagement starts from, if not where the handle is (a pad's
    /// trigger: its f_d is where it is, not how far it moved).
    fixed_origin_m: Option<Vector3<f64>>,
    /// Disengaged by an E-STOP: engage must be released first.
    estop_latched: bool,
    estop_held: bool,
    last_time_s: Option<f64>,
    period_s: f64,
    /// Samples whose time did not move forward (not integrated).
    pub stale_samples: u64,
    pub estops: u64,
}

impl Teleop {
    /// For a device of `rate_hz` rendering at most `max_force_n`.
    pub fn new(
        mapping: MappingConfig,
        passivity: PassivityConfig,
        rate_hz: f64,
        max_force_n: f64,
    ) -> Result<Self, MappingError> {
        Ok(Teleop {
            mapping: Mapping::new(mapping)?,
            pc: PassivityController::new(max_force_n, passivity),
            origin_m: None,
            fixed_origin_m: None,
            estop_latched: false,
            estop_held: false,
            last_time_s: None,
            period_s: if rate_hz.is_finite() && rate_hz > 0.0 {
                1.0 / rate_hz
            } else {
                1e-3
            },
            stale_samples: 0,
            estops: 0,
        })
    }

    /// Engagements map the handle from `origin_m` rather than from where it was when
    /// engaged (a device whose position is the command itself: a pad's trigger).
    pub fn with_fixed_origin(mut self, origin_m: Vector3<f64>) -> Self {
        self.fixed_origin_m = Some(origin_m);
        self
    }

    pub fn mapping(&self) -> &Mapping {
        &self.mapping
    }

    pub fn passivity(&self) -> &PassivityController {
        &self.pc
    }

    pub fn update(&mut self, handle: &HandleState, remote: Option<Remote>) -> TeleopOutput {
        let dt = match self.last_time_s {
            None => self.period_s,
            Some(last) => handle.time_s - last,
        };
        let fresh = dt.is_finite() && dt > 0.0 && handle.time_s.is_finite();
        if fresh {
            self.last_time_s = Some(handle.time_s);
        } else {
            self.stale_samples += 1;
        }
        let b = handle.buttons;
        let estop = b.estop && !self.estop_held;
        self.estop_held = b.estop;
        if estop {
            self.estops += 1;
            self.estop_latched = true;
        }
        // Released only with both let go (a latching E-STOP button still down keeps it).
        if !b.engage && !b.estop {
            self.estop_latched = false;
        }
        let engaged = b.engage && !self.estop_latched;
        if !engaged {
            self.origin_m = None;
        } else if self.origin_m.is_none() {
            self.origin_m = Some(self.fixed_origin_m.unwrap_or(handle.position_m));
            self.mapping.reset();
        }
        let (force, f_d, displacement, reflecting_contact) = match self.origin_m {
            Some(origin) => {
                let d = self.mapping.displacement_m(&handle.position_m, &origin);
                let contact = remote
                    .filter(|r| r.in_contact && r.age_s.is_finite() && r.age_s <= REMOTE_FRESH_S)
                    .map(|r| Contact { force_n: r.force_n });
                let dt_filter = if fresh { dt } else { 0.0 };
                let force =
                    self.mapping
                        .handle_force(&handle.position_m, &handle.velocity_mps, &origin, contact, dt_filter);
                (force, Some(self.mapping.f_d_n(d)), d, contact.is_some())
            }
            None => (Vector3::zeros(), None, 0.0, false),
        };
        // Disengaged, the device is limp: no force at all, the controller's damping
        // included (the port does no work, and W stays where it is).
        let step = if engaged {
            self.pc.step(&force, &handle.velocity_mps, if fresh { dt } else { 0.0 })
        } else {
            PassivityStep {
                force_n: Vector3::zeros(),
                observed_j: self.pc.observed_j(),
                alpha_nspm: 0.0,
            }
        };
        TeleopOutput {
            engaged,
            f_d_target_n: f_d,
            estop,
            displacement_m: displacement,
            reflected_n: -self.mapping.axis().dot(&force),
            rendered_n: -self.mapping.axis().dot(&step.force_n),
            reflecting_contact,
            passivity: step,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::device::Buttons;

    fn sample(t: f64, y: f64, engage: bool, estop: bool) -> HandleState {
        HandleState {
            time_s: t,
            position_m: Vector3::new(0.0, y, 0.0),
            velocity_mps: Vector3::zeros(),
            buttons: Buttons { engage, estop },
        }
    }

    fn teleop() -> Teleop {
        Teleop::new(MappingConfig::default(), PassivityConfig::default(), 1000.0, 10.0).unwrap()
    }

    #[test]
    fn engaging_starts_from_where_the_handle_is() {
        let mut t = teleop();
        let out = t.update(&sample(0.0, 0.05, false, false), None);
        assert_eq!(out.f_d_target_n, None);
        assert_eq!(out.passivity.force_n, Vector3::zeros());
        let out = t.update(&sample(0.001, 0.05, true, false), None);
        assert_eq!(out.f_d_target_n, Some(0.5));
        // 2.3 cm further: 0.5 N and 2 N past the dead band, felt at half.
        let out = t.update(&sample(0.002, 0.073, true, false), None);
        assert!((out.f_d_target_n.unwrap() - 2.5).abs() < 1e-9);
        assert!((out.reflected_n - 1.25).abs() < 1e-9);
        assert!(!out.reflecting_contact);
        // Released: no target, nothing rendered.
        let out = t.update(&sample(0.003, 0.073, false, false), None);
        assert_eq!(out.f_d_target_n, None);
        assert!(!out.engaged);
    }

    #[test]
    fn an_estop_is_reported_once_and_disengages_until_engage_is_pressed_again() {
        let mut t = teleop();
        t.update(&sample(0.0, 0.0, true, false), None);
        let a = t.update(&sample(0.001, 0.02, true, true), None);
        let b = t.update(&sample(0.002, 0.02, true, true), None);
        assert!(a.estop && !b.estop);
        assert!(!a.engaged && !b.engaged);
        assert_eq!(a.f_d_target_n, None);
        // Engage still held: still out.
        assert!(!t.update(&sample(0.003, 0.02, true, true), None).engaged);
        // Engage let go while the (latching) E-STOP is still down, then pressed: still out.
        t.update(&sample(0.0035, 0.02, false, true), None);
        assert!(!t.update(&sample(0.0037, 0.02, true, true), None).engaged);
        assert!(!t.update(&sample(0.0039, 0.02, true, false), None).engaged);
        // Released, pressed again: engaged, from where the handle is now.
        t.update(&sample(0.004, 0.02, false, false), None);
        let c = t.update(&sample(0.005, 0.02, true, false), None);
        assert!(c.engaged);
        assert_eq!(c.f_d_target_n, Some(0.5));
        assert_eq!(t.estops, 1);
    }

    #[test]
    fn only_a_fresh_contact_report_is_reflected() {
        let mut t = teleop();
        t.update(&sample(0.0, 0.0, true, false), None);
        let remote = |age_s| {
            Some(Remote {
                force_n: 3.0,
                in_contact: true,
                age_s,
            })
        };
        let out = t.update(&sample(0.001, 0.023, true, false), remote(0.3));
        assert!(!out.reflecting_contact);
        assert!((out.reflected_n - 1.25).abs() < 1e-9);
        let out = t.update(&sample(0.002, 0.023, true, false), remote(0.01));
        assert!(out.reflecting_contact);
        let not_touching = Some(Remote {
            force_n: 3.0,
            in_contact: false,
            age_s: 0.0,
        });
        assert!(
            !t.update(&sample(0.003, 0.023, true, false), not_touching)
                .reflecting_contact
        );
    }

    #[test]
    fn disengaged_the_device_is_limp_whatever_the_balance() {
        let mut t = teleop();
        t.update(&sample(0.0, 0.0, true, false), None);
        // A deficit: the handle pulled back against the preload, then let go of.
        let mut s = sample(0.001, -0.05, true, false);
        s.velocity_mps = Vector3::new(0.0, -1.0, 0.0);
        t.update(&s, None);
        let mut s = sample(0.002, -0.05, false, false);
        s.velocity_mps = Vector3::new(0.0, -1.0, 0.0);
        let out = t.update(&s, None);
        assert_eq!(out.passivity.force_n, Vector3::zeros());
        assert_eq!(out.passivity.alpha_nspm, 0.0);
    }

    #[test]
    fn a_sample_that_does_not_move_time_forward_is_counted_not_integrated() {
        let mut t = teleop();
        t.update(&sample(0.0, 0.0, true, false), None);
        let w = t.passivity().observed_j();
        let mut s = sample(0.0, 0.03, true, false);
        s.velocity_mps = Vector3::new(0.0, 1.0, 0.0);
        t.update(&s, None);
        assert_eq!(t.stale_samples, 1);
        assert_eq!(t.passivity().observed_j(), w);
    }
}
