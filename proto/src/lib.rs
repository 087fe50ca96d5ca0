//! aerotouch-proto: what the parts of aerotouch say to each other.
//!
//! Pure data and pure functions, no I/O: the force profiles (evaluated with
//! derivatives, checked for C⁴ and Theorem 1's condition), the mode vocabulary, the
//! messages ([`message`]), their encoding on the wire ([`wire`]: JSON in an envelope with
//! schema version, sender, sequence number and sender time; binary camera frames) and
//! the Zenoh key expressions ([`keys`]), the command lease ([`lease`]: one commander per
//! vehicle), and the paper's tracking metrics ([`metrics`]),
//! which the lockstep runner and the ground station both compute, and the configurations'
//! parameter specs ([`param`]). docs/protocol.md is the written schema.

pub mod keys;
pub mod lease;
pub mod message;
pub mod metrics;
pub mod mode;
pub mod param;
pub mod profile;
pub mod shaping;
pub mod validate;
pub mod wire;

pub use mode::{Mode, ModeCommand, TransitionReason};
pub use profile::{ForceProfile, Jet, ProfileError};
