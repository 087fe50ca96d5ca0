//! aerotouch-proto: what the parts of aerotouch say to each other.
//!
//! Pure data and pure functions, no I/O. This scope is the force profiles
//! (evaluated with derivatives, checked for C⁴ and Theorem 1's condition) and the mode
//! vocabulary; the Zenoh key expressions and the telemetry messages join them with the
//! distributed runtime.

pub mod mode;
pub mod profile;
pub mod validate;

pub use mode::{Mode, ModeCommand, TransitionReason};
pub use profile::{ForceProfile, Jet, ProfileError};
