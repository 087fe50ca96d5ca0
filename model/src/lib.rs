//! aerotouch-model: the types every layer shares, with their math and nothing else.
//!
//! Rotations and Euler angles ([`geometry`]), the camera ([`camera`]), the arm and its
//! kinematics ([`kinematics`]), the board the camera looks at ([`board`]), grey images
//! ([`image`]), four image points in order ([`quad`]), the vehicle's state and the
//! attitude setpoint ([`state`]), and the extractor's thresholds as data ([`vision`]).
//! The control laws (`aerotouch-control`), the extractor (`aerotouch-vision`), the
//! flight-controller protocol (`aerotouch-fc`) and the simulated world (`aerotouch-sim`)
//! all build on these; this crate depends on none of them.
//!
//! Conventions (all crates): world ENU, body FLU, camera x right / y down / z optical
//! axis; ZYX Euler angles (roll φ1, pitch φ2, yaw φ3); SI units and radians unless a
//! name says otherwise (`_deg`).

pub mod board;
pub mod camera;
pub mod geometry;
pub mod image;
pub mod kinematics;
pub mod quad;
pub mod state;
pub mod test_rng;
pub mod vision;

pub use state::{AttitudeSetpoint, VehicleState, GRAVITY_MPS2};
