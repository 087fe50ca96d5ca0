//! aerotouch-sim: the world the agent flies in when there is no vehicle, and the
//! deterministic lockstep scenario runner.

pub mod arm;
pub mod bench;
pub mod cli;
pub mod config;
pub mod contact;
pub mod flight_controller;
/// The tracking metrics live in proto (the ground computes them from live telemetry too).
pub use aerotouch_proto::metrics;
pub mod plot;
pub mod progress;
pub mod render;
pub mod report;
pub mod response;
pub mod results;
pub mod rng;
pub mod runner;
pub mod scenario;
pub mod sensors;
pub mod serve;
pub mod vehicle;
pub mod world;
