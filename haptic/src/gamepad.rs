//! A gamepad as a unilateral input: its trigger sets f_d, nothing is felt.
//!
//! The trigger (0 released … 1 fully pulled) is a handle of [`trigger_travel_m`] along the
//! tool axis, so the handle's mapping turns it into f_d with the same dead band and limits:
//!
//! ```text
//!   f_d = min_f_d + (max_f_d − min_f_d)·clamp((trigger − dead_band) / (1 − dead_band), 0, 1)
//! ```
//!
//! `dead_band` the mapping's dead band as a share of that travel. Buttons: one held as the
//! engage (dead-man) switch, one as E-STOP. A pad renders no force: it flies with
//! [`unilateral`]'s mapping (nothing reflected, no centring) and without the passivity
//! controller (no energy reaches the hand through it). The web panel flies the same numbers
//! through the browser's Gamepad API ([`PadMapping`] is what it is sent); the terminal's
//! pad reaches this through [`PadHandle`].

use nalgebra::Vector3;
use serde::Serialize;

use crate::device::{Buttons, DeviceError, HandleState};
use crate::mapping::MappingConfig;

/// The trigger's travel as handle travel along the tool axis, m: fully pulled is the
/// mapping's largest f_d.
pub fn trigger_travel_m(m: &MappingConfig) -> f64 {
    m.dead_band_m + (m.max_f_d_n - m.min_f_d_n) / m.scale_n_per_m
}

/// The pad's numbers, for a client that maps the trigger itself (the panel).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PadMapping {
    /// The share of the trigger's travel that commands nothing more than `min_f_d_n`.
    pub dead_band: f64,
    /// f_d with the trigger released and engage held, N.
    pub min_f_d_n: f64,
    /// f_d with the trigger fully pulled, N.
    pub max_f_d_n: f64,
}

impl PadMapping {
    /// The handle's mapping as a trigger's, its top at most `max_force_n`.
    pub fn new(m: &MappingConfig, max_force_n: f64) -> Self {
        PadMapping {
            dead_band: m.dead_band_m / trigger_travel_m(m),
            min_f_d_n: m.min_f_d_n,
            max_f_d_n: m.max_f_d_n.min(max_force_n),
        }
    }

    /// f_d for the trigger at `trigger` (0…1), N; a value that is not finite is released.
    pub fn f_d_n(&self, trigger: f64) -> f64 {
        let t = if trigger.is_finite() { trigger } else { 0.0 };
        let share = ((t - self.dead_band) / (1.0 - self.dead_band)).clamp(0.0, 1.0);
        self.min_f_d_n + (self.max_f_d_n - self.min_f_d_n) * share
    }
}

/// The mapping a pad flies with: the handle's, with nothing reflected and no centring
/// spring (a pad renders no force).
pub fn unilateral(m: MappingConfig) -> MappingConfig {
    MappingConfig {
        reflect_n_per_n: 0.0,
        centring_n_per_m: 0.0,
        centring_damping_nspm: 0.0,
        ..m
    }
}

/// One reading of a pad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PadSample {
    /// When it was read, s (the loop's clock).
    pub time_s: f64,
    /// The trigger, 0 (released) … 1 (fully pulled).
    pub trigger: f64,
    pub engage: bool,
    pub estop: bool,
}

/// A pad's readings as a handle's states.
#[derive(Debug, Clone, PartialEq)]
pub struct PadHandle {
    axis: Vector3<f64>,
    travel_m: f64,
    last: Option<(f64, f64)>,
}

impl PadHandle {
    /// For `mapping` (its axis and travel; an axis that is not a finite, non-zero vector
    /// is +y).
    pub fn new(mapping: &MappingConfig) -> Self {
        let axis = Vector3::from(mapping.axis);
        let norm = axis.norm();
        let axis = if norm.is_finite() && norm > 1e-9 {
            axis / norm
        } else {
            Vector3::y()
        };
        PadHandle {
            axis,
            travel_m: trigger_travel_m(mapping),
            last: None,
        }
    }

    /// The handle for `s`: at `trigger · travel` along the axis, its velocity the
    /// difference from the last reading. A trigger outside 0…1 (beyond a reading's noise)
    /// or not finite is a fault, never a force.
    pub fn handle(&mut self, s: &PadSample) -> Result<HandleState, DeviceError> {
        if !(s.trigger.is_finite() && (-0.05..=1.05).contains(&s.trigger)) {
            return Err(DeviceError::Fault(format!("trigger {} outside 0…1", s.trigger)));
        }
        if !s.time_s.is_finite() {
            return Err(DeviceError::Fault(format!("a reading at t = {}", s.time_s)));
        }
        let along = s.trigger.clamp(0.0, 1.0) * self.travel_m;
        let speed = match self.last {
            Some((t, x)) if s.time_s > t => (along - x) / (s.time_s - t),
            _ => 0.0,
        };
        self.last = Some((s.time_s, along));
        Ok(HandleState {
            time_s: s.time_s,
            position_m: self.axis * along,
            velocity_mps: self.axis * speed,
            buttons: Buttons {
                engage: s.engage,
                estop: s.estop,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mapping::Mapping;

    #[test]
    fn the_trigger_commands_what_the_handle_would_over_its_travel() {
        let m = MappingConfig::default();
        let pad = PadMapping::new(&m, 8.0);
        let handle = Mapping::new(m).unwrap();
        let mut h = PadHandle::new(&m);
        // The handle's mapping and the panel's formula agree at every trigger position.
        for i in 0..=100 {
            let trigger = f64::from(i) / 100.0;
            let state = h
                .handle(&PadSample {
                    time_s: f64::from(i) * 0.01,
                    trigger,
                    engage: true,
                    estop: false,
                })
                .unwrap();
            let via_handle = handle.f_d_n(handle.displacement_m(&state.position_m, &Vector3::zeros()));
            assert!(
                (via_handle - pad.f_d_n(trigger)).abs() < 1e-9,
                "{trigger}: {via_handle}"
            );
        }
        // Released: the light touch; fully pulled: the limit; the dead band: 3 mm of 7.8 cm.
        assert_eq!(pad.f_d_n(0.0), 0.5);
        assert!((pad.f_d_n(1.0) - 8.0).abs() < 1e-12);
        assert!((pad.dead_band - 0.003 / 0.078).abs() < 1e-12);
        assert_eq!(pad.f_d_n(pad.dead_band), 0.5);
        assert!((pad.f_d_n(0.5) - (0.5 + 7.5 * (0.5 - pad.dead_band) / (1.0 - pad.dead_band))).abs() < 1e-12);
        // A lower agent limit is the top; NaN is released.
        assert_eq!(PadMapping::new(&m, 5.0).f_d_n(1.0), 5.0);
        assert_eq!(pad.f_d_n(f64::NAN), 0.5);
    }

    #[test]
    fn a_pad_handle_moves_with_the_trigger_and_refuses_what_no_trigger_reads() {
        let m = MappingConfig::default();
        let mut h = PadHandle::new(&m);
        let at = |t: f64, trigger: f64| PadSample {
            time_s: t,
            trigger,
            engage: true,
            estop: false,
        };
        let a = h.handle(&at(0.0, 0.0)).unwrap();
        assert_eq!(a.velocity_mps, Vector3::zeros());
        let b = h.handle(&at(0.1, 0.5)).unwrap();
        let travel = trigger_travel_m(&m);
        assert!((b.position_m.y - 0.5 * travel).abs() < 1e-12 && b.position_m.x == 0.0);
        assert!((b.velocity_mps.y - 0.5 * travel / 0.1).abs() < 1e-9);
        assert!(b.buttons.engage && !b.buttons.estop);
        for bad in [f64::NAN, f64::INFINITY, 1.5, -0.2] {
            assert!(matches!(h.handle(&at(0.2, bad)), Err(DeviceError::Fault(_))), "{bad}");
        }
        // Noise just past the ends reads as the end.
        assert_eq!(h.handle(&at(0.3, 1.02)).unwrap().position_m.y, travel);
        let u = unilateral(m);
        assert_eq!(
            (u.reflect_n_per_n, u.centring_n_per_m, u.centring_damping_nspm),
            (0.0, 0.0, 0.0)
        );
        assert_eq!(u.scale_n_per_m, m.scale_n_per_m);
    }
}
