//! aerotouch-control: the vehicle's control laws and its supervisor.
//!
//! Pure code, no clock and no I/O: each law is a struct with an `update` that takes its
//! inputs and `dt`. [`control::ControlLoop`] wires them into the paper's loop, and
//! [`agent_core::AgentCore`] puts the supervisor in front of it: one tick of the vehicle's
//! agent, which the lockstep simulator and the real-time agent both call. The crate depends on the
//! model, the protocol's messages, nalgebra and serde only: no OpenCV, Zenoh, MAVLink,
//! Rerun or HTTP, so `cargo test -p aerotouch-control` runs on a machine without them.
//!
//! Conventions: as in `aerotouch-model` (world ENU, body FLU, ZYX Euler angles, SI).

pub mod agent_core;
pub mod config;
pub mod control;
pub mod fc_link;
pub mod features;
pub mod filter;
pub mod ibvs;
pub mod position;
pub mod stiffness;
pub mod supervisor;

pub use aerotouch_model::{AttitudeSetpoint, VehicleState, GRAVITY_MPS2};
pub use config::ControllerConfig;
pub use control::modes;
pub use control::{ControlLoop, LoopEvents, LoopInput, LoopOutput, PointObservation};
