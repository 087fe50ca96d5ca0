//! aerotouch-haptic: a haptic device sets f_d, and the operator feels the contact.
//!
//! The pieces, each pure (time injected, no I/O) so the lockstep simulator, the ground's
//! real-time loop and the tests run the same code:
//! - [`device`]: what any device gives and takes ([`HapticDevice`]: the handle's position,
//!   velocity and buttons; a force on it), and its limits.
//! - [`sim`]: a simulated 3-DOF device with a simulated operator's hand on it (a
//!   mass-spring-damper pursuing an intended force or position).
//! - [`mapping`]: the handle's displacement along the tool axis → the target f_d (scale,
//!   dead band, limit), and the force the operator feels: the measured contact force
//!   (scaled, filtered) in contact, a virtual spring that matches it before contact.
//! - [`passivity`]: the time-domain passivity observer and controller (Hannaford & Ryu
//!   2002) on the handle's port, so that delay, loss and the remote loop's lag cannot
//!   create energy the operator's hand would have to absorb.
//! - [`gamepad`]: a gamepad as a unilateral input (its trigger a handle's travel; nothing
//!   felt), for the terminal's pad and the panel's.
//! - [`teleop`]: one tick of the operator's side: buttons (engage, E-STOP), mapping,
//!   passivity, what to send and what to feel.
//!
//! Conventions (the device frame, as Haply's Inverse3 reports it): metres, newtons,
//! seconds; +X right, +Y forward (away from the operator), +Z up, the origin at the
//! workspace's centre. The tool axis is a unit vector in that frame (+Y by default):
//! pushing the handle along it presses the tool on the surface.

pub mod device;
pub mod gamepad;
pub mod mapping;
pub mod passivity;
pub mod sim;
pub mod teleop;

pub use device::{Buttons, DeviceError, DeviceLimits, HandleState, HapticDevice};
pub use mapping::{Mapping, MappingConfig, MappingError};
pub use passivity::{PassivityConfig, PassivityController, PassivityStep};
pub use sim::{ButtonScript, Intent, OperatorConfig, SimDevice, SimDeviceConfig};
pub use teleop::{Remote, Teleop, TeleopOutput};
