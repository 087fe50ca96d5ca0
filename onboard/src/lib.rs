//! aerotouch-onboard: the vehicle's real-time agent, the laws of `aerotouch-control`
//! wired to the camera (`aerotouch-vision`), the flight controller (`aerotouch-fc`, MAVLink
//! 2 over UDP), the arm's servos, the force sensor and the ground (Zenoh).

pub mod agent;
