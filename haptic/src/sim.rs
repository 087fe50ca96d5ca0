//! A simulated 3-DOF device with a simulated operator's hand on it.
//!
//! The handle is a point mass with the device's own damping, inside a box-shaped workspace
//! whose mechanical stops are stiff springs; the force it is commanded is rendered up to
//! the device's limit. The operator's hand holds it: a mass-spring-damper (its mass moves
//! with the handle) pulling the handle towards a rest point the operator moves:
//!
//! ```text
//!   (m_handle + m_hand)·ẍ = F_device + K_hand·(r − x) − B_hand·ẋ − b_device·ẋ + F_stops
//! ```
//!
//! The rest point r is the operator's intent: held where it is ([`Intent::Hold`]), or
//! moved along the tool axis so that the force felt there reaches an intended force
//! ([`Intent::Force`]): ṙ = (goal − felt)/(K_hand·T_correct), the way a hand leans in until
//! the push feels right, with T_correct how quickly it corrects. The hand feels only the
//! device; what the vehicle does reaches it through the reflected force.
//!
//! Time is injected: [`SimDevice::step`] advances it. The real-time loop calls it at the
//! device's rate (its sleep's jitter is the jitter); the lockstep runner at jittered steps
//! it draws from its own seeded generator.

use aerotouch_proto::ForceProfile;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::device::{saturate, Buttons, DeviceError, DeviceLimits, HandleState, HapticDevice};

/// The device. Defaults: a 1 kHz device of the Inverse3's class (±10 cm of reach, a
/// handle of 0.2 kg, 10 N at most), its stops at 3 kN/m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimDeviceConfig {
    pub rate_hz: f64,
    pub handle_mass_kg: f64,
    pub damping_nspm: f64,
    pub workspace_half_m: [f64; 3],
    pub stop_n_per_m: f64,
    pub max_force_n: f64,
}

impl Default for SimDeviceConfig {
    fn default() -> Self {
        SimDeviceConfig {
            rate_hz: 1000.0,
            handle_mass_kg: 0.2,
            damping_nspm: 0.5,
            workspace_half_m: [0.1; 3],
            stop_n_per_m: 3000.0,
            max_force_n: 10.0,
        }
    }
}

/// The operator's hand. Defaults: half a kilogram of hand and forearm moving with the
/// handle, a relaxed grip (200 N/m, 5 N·s/m), correcting a felt-force error in 0.2 s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OperatorConfig {
    pub hand_mass_kg: f64,
    pub hand_stiffness_n_per_m: f64,
    pub hand_damping_nspm: f64,
    pub correction_s: f64,
}

impl Default for OperatorConfig {
    fn default() -> Self {
        OperatorConfig {
            hand_mass_kg: 0.5,
            hand_stiffness_n_per_m: 200.0,
            hand_damping_nspm: 5.0,
            correction_s: 0.2,
        }
    }
}

/// What the operator wants.
#[derive(Debug, Clone, PartialEq)]
pub enum Intent {
    /// The hand rests at a point (device frame, m).
    Hold { at_m: Vector3<f64> },
    /// The hand leans along `axis` until the force felt there is `feel_n_per_n` times the
    /// profile's value at (t − start), its first value before `start_s`: the operator
    /// means that contact force and knows the device renders it at that scale.
    Force {
        profile: ForceProfile,
        start_s: f64,
        axis: Vector3<f64>,
        feel_n_per_n: f64,
    },
}

impl Intent {
    /// The force the operator means at `t_s`, N (None: holding a point).
    pub fn intended_force_n(&self, t_s: f64) -> Option<f64> {
        match self {
            Intent::Hold { .. } => None,
            Intent::Force { profile, start_s, .. } => {
                // Before its start, the profile's first value (the touch it begins from).
                let tau = (t_s - start_s).clamp(0.0, profile.duration_s());
                Some(profile.eval(tau).value())
            }
        }
    }
}

/// When the operator presses the buttons (s on the device's clock).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ButtonScript {
    /// Engage held from here…
    pub engage_from_s: Option<f64>,
    /// …until here.
    pub release_at_s: Option<f64>,
    /// E-STOP pressed at, held for [`ESTOP_PRESS_S`].
    pub estop_at_s: Option<f64>,
}

/// How long a scripted E-STOP press holds the button down, s: a person's press, long
/// enough that a real-time loop whose samples come late does not miss it.
pub const ESTOP_PRESS_S: f64 = 0.1;

/// The simulated device with its operator.
#[derive(Debug, Clone)]
pub struct SimDevice {
    device: SimDeviceConfig,
    operator: OperatorConfig,
    intent: Intent,
    buttons: ButtonScript,
    time_s: f64,
    position_m: Vector3<f64>,
    velocity_mps: Vector3<f64>,
    rest_m: Vector3<f64>,
    /// The force commanded, as rendered (within the limit).
    force_n: Vector3<f64>,
    /// Unplugged: reads and commands fail (for tests of a lost device).
    unplugged: bool,
}

/// The longest step the integrator takes (s); longer steps are split.
const MAX_SUBSTEP_S: f64 = 2.5e-4;

impl SimDevice {
    /// The handle at the workspace's centre, at rest, the hand relaxed there.
    pub fn new(device: SimDeviceConfig, operator: OperatorConfig, intent: Intent, buttons: ButtonScript) -> Self {
        let rest = match &intent {
            Intent::Hold { at_m } => *at_m,
            Intent::Force { .. } => Vector3::zeros(),
        };
        SimDevice {
            device,
            operator,
            intent,
            buttons,
            time_s: 0.0,
            position_m: rest,
            velocity_mps: Vector3::zeros(),
            rest_m: rest,
            force_n: Vector3::zeros(),
            unplugged: false,
        }
    }

    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    pub fn intent(&self) -> &Intent {
        &self.intent
    }

    /// The force the hand feels along the intent's axis, N (what the device pushes back).
    pub fn felt_n(&self) -> f64 {
        match &self.intent {
            Intent::Force { axis, .. } => -axis.dot(&self.force_n),
            Intent::Hold { .. } => self.force_n.norm(),
        }
    }

    /// Starts the intended profile at `t_s` (the operator saw the tool touch down).
    pub fn start_intent_at(&mut self, t_s: f64) {
        if let Intent::Force { start_s, .. } = &mut self.intent {
            *start_s = t_s;
        }
    }

    /// The operator lets go of engage at `t_s` (the task is over).
    pub fn release_at(&mut self, t_s: f64) {
        self.buttons.release_at_s = Some(t_s);
    }

    /// The operator presses E-STOP at `t_s`.
    pub fn estop_at(&mut self, t_s: f64) {
        self.buttons.estop_at_s = Some(t_s);
    }

    /// Unplugs (true) or plugs the device back in.
    pub fn set_unplugged(&mut self, unplugged: bool) {
        self.unplugged = unplugged;
    }

    /// Advances the device and the hand by `dt_s`, the commanded force held.
    pub fn step(&mut self, dt_s: f64) {
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return;
        }
        let n = (dt_s / MAX_SUBSTEP_S).ceil().max(1.0) as usize;
        let h = dt_s / n as f64;
        let d = self.device;
        let o = self.operator;
        let mass = d.handle_mass_kg + o.hand_mass_kg;
        let half = Vector3::from(d.workspace_half_m);
        for _ in 0..n {
            let t = self.time_s;
            // The hand leans only while it holds engage (before, it rests where it took
            // the handle).
            let engaged = self.buttons_now().engage;
            if let (true, Intent::Force { axis, feel_n_per_n, .. }) = (engaged, &self.intent) {
                let goal = feel_n_per_n * self.intent.intended_force_n(t).unwrap_or(0.0);
                let felt = -axis.dot(&self.force_n);
                let rate = (goal - felt) / (o.hand_stiffness_n_per_m * o.correction_s);
                self.rest_m += axis * (rate * h);
                // The hand does not lean past the device's stops.
                self.rest_m = self.rest_m.zip_map(&half, |r, lim| r.clamp(-lim, lim));
            }
            let stops = self.position_m.zip_map(&half, |x, lim| {
                if x > lim {
                    -d.stop_n_per_m * (x - lim)
                } else if x < -lim {
                    d.stop_n_per_m * (-lim - x)
                } else {
                    0.0
                }
            });
            let hand = (self.rest_m - self.position_m) * o.hand_stiffness_n_per_m
                - self.velocity_mps * (o.hand_damping_nspm + d.damping_nspm);
            let accel = (self.force_n + hand + stops) / mass;
            // Semi-implicit Euler: stable for these stiffnesses at this step.
            self.velocity_mps += accel * h;
            self.position_m += self.velocity_mps * h;
            self.time_s += h;
        }
    }

    fn buttons_now(&self) -> Buttons {
        let t = self.time_s;
        let b = &self.buttons;
        let engage = b.engage_from_s.is_some_and(|from| t >= from) && b.release_at_s.is_none_or(|until| t < until);
        let estop = b.estop_at_s.is_some_and(|at| t >= at && t < at + ESTOP_PRESS_S);
        Buttons { engage, estop }
    }
}

impl HapticDevice for SimDevice {
    fn name(&self) -> &str {
        "sim"
    }

    fn limits(&self) -> DeviceLimits {
        DeviceLimits {
            rate_hz: self.device.rate_hz,
            max_force_n: self.device.max_force_n,
            workspace_half_m: Vector3::from(self.device.workspace_half_m),
            renders_force: true,
        }
    }

    fn read(&mut self) -> Result<HandleState, DeviceError> {
        if self.unplugged {
            return Err(DeviceError::Disconnected("the simulated device is unplugged".into()));
        }
        Ok(HandleState {
            time_s: self.time_s,
            position_m: self.position_m,
            velocity_mps: self.velocity_mps,
            buttons: self.buttons_now(),
        })
    }

    fn set_force(&mut self, force_n: &Vector3<f64>) -> Result<(), DeviceError> {
        if self.unplugged {
            self.force_n = Vector3::zeros();
            return Err(DeviceError::Disconnected("the simulated device is unplugged".into()));
        }
        self.force_n = saturate(force_n, self.device.max_force_n);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hold() -> SimDevice {
        SimDevice::new(
            SimDeviceConfig::default(),
            OperatorConfig::default(),
            Intent::Hold { at_m: Vector3::zeros() },
            ButtonScript::default(),
        )
    }

    /// Given a constant force on a held handle, it settles where the hand's spring
    /// balances it (F/K), and its free response is the mass-spring-damper's: the period
    /// 2π/ω_d of ω_d = √(K/m − (B/2m)²).
    #[test]
    fn the_handle_is_a_mass_spring_damper() {
        let mut dev = hold();
        dev.set_force(&Vector3::new(0.0, 2.0, 0.0)).unwrap();
        let mut ys = Vec::new();
        for _ in 0..5000 {
            dev.step(1e-3);
            ys.push(dev.read().unwrap().position_m.y);
        }
        let k = 200.0;
        assert!((ys[4999] - 2.0 / k).abs() < 1e-5, "settled at {}", ys[4999]);
        // The first two peaks of the step response are one damped period apart.
        let peaks: Vec<usize> = (1..ys.len() - 1)
            .filter(|&i| ys[i] > ys[i - 1] && ys[i] >= ys[i + 1])
            .collect();
        let (m, b) = (0.7, 5.5);
        let wd = (k / m - (b / (2.0 * m)).powi(2)).sqrt();
        let period = (peaks[1] - peaks[0]) as f64 * 1e-3;
        assert!(
            (period - 2.0 * std::f64::consts::PI / wd).abs() < 2e-3,
            "period {period}"
        );
    }

    #[test]
    fn the_force_is_rendered_up_to_the_limit_and_the_stops_hold() {
        let mut dev = SimDevice::new(
            SimDeviceConfig {
                max_force_n: 50.0,
                ..Default::default()
            },
            OperatorConfig::default(),
            Intent::Hold { at_m: Vector3::zeros() },
            ButtonScript::default(),
        );
        dev.set_force(&Vector3::new(0.0, 0.0, 100.0)).unwrap();
        for _ in 0..5000 {
            dev.step(1e-3);
        }
        // 50 N rendered, against the hand (200 N/m) and the stop at 0.1 m (3 kN/m).
        let z = dev.read().unwrap().position_m.z;
        let expected = (50.0 + 3000.0 * 0.1) / (200.0 + 3000.0);
        assert!((z - expected).abs() < 1e-5, "{z} against {expected}");
    }

    /// An operator meaning 2 N along +y, felt at 0.5 N/N, who holds engage from
    /// `engage_from_s`.
    fn meaning_2_n(engage_from_s: f64) -> SimDevice {
        SimDevice::new(
            SimDeviceConfig::default(),
            OperatorConfig::default(),
            Intent::Force {
                profile: ForceProfile::Constant {
                    force_n: 2.0,
                    duration_s: 10.0,
                },
                start_s: 0.5,
                axis: Vector3::new(0.0, 1.0, 0.0),
                feel_n_per_n: 0.5,
            },
            ButtonScript {
                engage_from_s: Some(engage_from_s),
                ..ButtonScript::default()
            },
        )
    }

    #[test]
    fn the_operator_leans_in_until_the_push_feels_right() {
        // A wall the device renders at the centre (1 kN/m along +y): the operator leans
        // until the wall pushes back 1 N.
        let mut dev = meaning_2_n(0.0);
        for _ in 0..5000 {
            let y = dev.read().unwrap().position_m.y;
            dev.set_force(&Vector3::new(0.0, -1000.0 * y.max(0.0), 0.0)).unwrap();
            dev.step(1e-3);
        }
        assert!((dev.felt_n() - 1.0).abs() < 0.01, "felt {}", dev.felt_n());
    }

    #[test]
    fn the_operator_does_not_lean_before_engaging() {
        let mut dev = meaning_2_n(1.0);
        for _ in 0..999 {
            dev.step(1e-3);
        }
        assert_eq!(dev.read().unwrap().position_m, Vector3::zeros());
        for _ in 0..100 {
            dev.step(1e-3);
        }
        assert!(dev.read().unwrap().position_m.y > 0.0);
    }

    #[test]
    fn buttons_follow_their_script_and_a_lost_device_says_so() {
        let mut dev = SimDevice::new(
            SimDeviceConfig::default(),
            OperatorConfig::default(),
            Intent::Hold { at_m: Vector3::zeros() },
            ButtonScript {
                engage_from_s: Some(0.1),
                release_at_s: Some(0.3),
                estop_at_s: Some(0.2),
            },
        );
        let mut engaged = 0;
        let mut estops = 0;
        for _ in 0..400 {
            dev.step(1e-3);
            let b = dev.read().unwrap().buttons;
            engaged += usize::from(b.engage);
            estops += usize::from(b.estop);
        }
        assert!((199..=201).contains(&engaged), "{engaged}");
        assert!((99..=101).contains(&estops), "{estops}");
        dev.set_unplugged(true);
        assert!(matches!(dev.read(), Err(DeviceError::Disconnected(_))));
        assert!(dev.set_force(&Vector3::zeros()).is_err());
    }
}
