//! aerotouch-sim: the world the agent flies in when there is no vehicle, and the
//! deterministic lockstep scenario runner.
//!
//! The world (`arm`, `config`, `contact`, `flight_controller`, `render`, `rng`,
//! `sensors`, `vehicle`, `world`) is built on `aerotouch-model` and never on the
//! controller (`tests/tests/layers.rs` checks it); the runner (`scenario`, `runner`,
//! `report`, `results`, `response`, `bench`, `serve`, `cli`) drives the controller and
//! the extractor against it.

pub mod arm;
pub mod bench;
pub mod cli;
pub mod collision;
pub mod config;
pub mod contact;
pub mod flight_controller;
pub mod haply_service;
pub mod haptic;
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
pub mod wind;
pub mod world;
