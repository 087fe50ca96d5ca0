//! aerotouch-onboard: the vehicle agent's laws.
//!
//! Pure code, no clock and no I/O (DESIGN.md): each law is a struct with an `update`
//! that takes its inputs and `dt`. [`control::ControlLoop`] wires them into the paper's
//! loop; the simulator and (later) the real-time agent drive it.
//!
//! Conventions (all modules): world ENU, body FLU, camera x right / y down / z optical
//! axis; ZYX Euler angles (roll φ1, pitch φ2, yaw φ3); SI units and radians unless a
//! name says otherwise (`_deg`).

pub mod agent;
pub mod camera;
pub mod config;
pub mod control;
pub mod fc;
pub mod features;
pub mod filter;
pub mod geometry;
pub mod ibvs;
pub mod image;
pub mod kinematics;
pub mod modes;
pub mod position;
pub mod supervisor;
pub mod vision;

pub use config::ControllerConfig;
pub use control::{ControlLoop, LoopInput, LoopOutput, PointObservation, Telemetry, VehicleState};
