//! What the loop measures and what it commands: the vehicle's state estimate and the
//! attitude setpoint to the flight controller.

use nalgebra::{UnitQuaternion, Vector3};

/// Standard gravity, m/s².
pub const GRAVITY_MPS2: f64 = 9.80665;

/// The vehicle's state estimate (motion capture / EKF), world ENU, body FLU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    pub position_m: Vector3<f64>,
    pub velocity_mps: Vector3<f64>,
    pub world_from_body: UnitQuaternion<f64>,
    pub body_rate_radps: Vector3<f64>,
}

/// What goes to the flight controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSetpoint {
    /// Desired attitude, world (ENU) from body (FLU).
    pub world_from_body: UnitQuaternion<f64>,
    /// Collective thrust in [0, 1] of the vehicle's maximum.
    pub thrust: f64,
}
