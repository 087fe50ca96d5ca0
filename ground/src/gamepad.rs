//! A gamepad on the terminal station: a unilateral input (its trigger sets f_d, nothing is
//! felt), behind [`HapticDevice`] as any handle is ([`aerotouch_haptic::gamepad`]: the
//! trigger as a handle's travel along the tool axis).
//!
//! The layout is the usual one (gilrs's names): RB (`RightTrigger`) held is the engage
//! (dead-man) switch, RT (`RightTrigger2`, 0…1) sets f_d, B (`East`) is E-STOP. Readings
//! come from a [`PadSource`]: [`Gilrs`] reads a pad on this machine (feature `gamepad`,
//! through gilrs: evdev and udev, `libudev-dev` to build); a test gives its own.

use std::time::Instant;

use aerotouch_haptic::gamepad::{PadHandle, PadSample};
use aerotouch_haptic::{DeviceError, DeviceLimits, HandleState, HapticDevice, MappingConfig};
use nalgebra::Vector3;

/// One reading of a pad's controls.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PadReading {
    /// RT, 0 (released) … 1 (fully pulled).
    pub trigger: f64,
    /// RB held.
    pub engage: bool,
    /// B pressed.
    pub estop: bool,
}

/// Where a pad's readings come from.
pub trait PadSource: Send {
    /// The pad's latest reading; an error when it is gone (unplugged, its reader stopped).
    fn poll(&mut self) -> Result<PadReading, String>;
    /// The pad's name.
    fn name(&self) -> &str;
}

/// The loop's rate for a pad, Hz (a pad reports at 125–1000 Hz; f_d needs far less).
pub const PAD_RATE_HZ: f64 = 250.0;

/// A pad as a [`HapticDevice`] without force output.
pub struct Gamepad {
    source: Box<dyn PadSource>,
    handle: PadHandle,
    epoch: Instant,
    name: String,
    lost: Option<String>,
}

impl std::fmt::Debug for Gamepad {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gamepad")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

impl Gamepad {
    /// `source`'s pad, its trigger spanning `mapping`'s travel.
    pub fn new(source: Box<dyn PadSource>, mapping: &MappingConfig) -> Self {
        let name = format!("gamepad {}", source.name());
        Gamepad {
            source,
            handle: PadHandle::new(mapping),
            epoch: Instant::now(),
            name,
            lost: None,
        }
    }
}

impl HapticDevice for Gamepad {
    fn name(&self) -> &str {
        &self.name
    }

    fn limits(&self) -> DeviceLimits {
        DeviceLimits {
            rate_hz: PAD_RATE_HZ,
            max_force_n: 0.0,
            workspace_half_m: Vector3::repeat(0.1),
            renders_force: false,
        }
    }

    fn read(&mut self) -> Result<HandleState, DeviceError> {
        if let Some(why) = &self.lost {
            return Err(DeviceError::Disconnected(why.clone()));
        }
        let r = match self.source.poll() {
            Ok(r) => r,
            Err(why) => {
                self.lost = Some(why.clone());
                return Err(DeviceError::Disconnected(why));
            }
        };
        self.handle.handle(&PadSample {
            time_s: self.epoch.elapsed().as_secs_f64(),
            trigger: r.trigger,
            engage: r.engage,
            estop: r.estop,
        })
    }

    fn set_force(&mut self, _force_n: &Vector3<f64>) -> Result<(), DeviceError> {
        // Nothing to render; a lost pad takes no command either.
        match &self.lost {
            Some(why) => Err(DeviceError::Disconnected(why.clone())),
            None => Ok(()),
        }
    }
}

impl crate::haptic::Driver for Gamepad {}

#[cfg(feature = "gamepad")]
pub use self::gilrs_pad::Gilrs;

#[cfg(feature = "gamepad")]
mod gilrs_pad {
    use super::{PadReading, PadSource};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, Mutex};
    use std::time::Duration;

    /// A pad on this machine through gilrs, read on a thread of its own (gilrs's context
    /// stays there); the latest reading is what [`PadSource::poll`] gives.
    #[derive(Debug)]
    pub struct Gilrs {
        name: String,
        latest: Arc<Mutex<Result<PadReading, String>>>,
        stop: Arc<AtomicBool>,
        thread: Option<std::thread::JoinHandle<()>>,
    }

    impl Gilrs {
        /// The pad named (a part of its name), or the first one connected.
        pub fn open(name_part: Option<&str>) -> anyhow::Result<Gilrs> {
            let (tx, rx) = std::sync::mpsc::channel::<Result<String, String>>();
            let latest = Arc::new(Mutex::new(Err("no reading yet".to_string())));
            let stop = Arc::new(AtomicBool::new(false));
            let want = name_part.map(str::to_lowercase);
            let thread = {
                let (latest, stop) = (latest.clone(), stop.clone());
                std::thread::Builder::new()
                    .name("gamepad".into())
                    .spawn(move || read_pad(want, &tx, &latest, &stop))?
            };
            let name = rx
                .recv_timeout(Duration::from_secs(5))
                .map_err(|_| anyhow::anyhow!("the gamepad reader did not start"))?
                .map_err(|e| anyhow::anyhow!(e))?;
            Ok(Gilrs {
                name,
                latest,
                stop,
                thread: Some(thread),
            })
        }
    }

    impl Drop for Gilrs {
        fn drop(&mut self) {
            self.stop.store(true, Ordering::Relaxed);
            if let Some(t) = self.thread.take() {
                let _ = t.join();
            }
        }
    }

    impl PadSource for Gilrs {
        fn poll(&mut self) -> Result<PadReading, String> {
            if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                return Err("the gamepad reader stopped".into());
            }
            self.latest
                .lock()
                .map_err(|_| "the gamepad reader panicked".to_string())?
                .clone()
        }

        fn name(&self) -> &str {
            &self.name
        }
    }

    fn read_pad(
        want: Option<String>,
        started: &std::sync::mpsc::Sender<Result<String, String>>,
        latest: &Mutex<Result<PadReading, String>>,
        stop: &AtomicBool,
    ) {
        use gilrs::Button;
        let mut gilrs = match gilrs::Gilrs::new() {
            Ok(g) => g,
            Err(e) => {
                let _ = started.send(Err(format!(
                    "no gamepad input on this machine ({e}): is /dev/input readable by this user?"
                )));
                return;
            }
        };
        let pads: Vec<(gilrs::GamepadId, String)> =
            gilrs.gamepads().map(|(id, g)| (id, g.name().to_string())).collect();
        let found = pads
            .iter()
            .find(|(_, n)| want.as_ref().is_none_or(|w| n.to_lowercase().contains(w)))
            .cloned();
        let Some((id, name)) = found else {
            let names: Vec<&str> = pads.iter().map(|(_, n)| n.as_str()).collect();
            let _ = started.send(Err(match &want {
                Some(w) => format!("no gamepad named like {w:?} (connected: {names:?})"),
                None => "no gamepad connected (plug one in; is /dev/input readable by this user?)".into(),
            }));
            return;
        };
        let _ = started.send(Ok(name));
        while !stop.load(Ordering::Relaxed) {
            // Events update gilrs's cached state; the reading is taken from it.
            while gilrs.next_event_blocking(Some(Duration::from_millis(2))).is_some() {}
            let reading = match gilrs.connected_gamepad(id) {
                Some(g) => Ok(PadReading {
                    trigger: g
                        .button_data(Button::RightTrigger2)
                        .map_or(0.0, |d| f64::from(d.value())),
                    engage: g.is_pressed(Button::RightTrigger),
                    estop: g.is_pressed(Button::East),
                }),
                None => Err("the gamepad was unplugged".to_string()),
            };
            let gone = reading.is_err();
            if let Ok(mut l) = latest.lock() {
                *l = reading;
            }
            if gone {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerotouch_haptic::gamepad::PadMapping;
    use aerotouch_haptic::{Remote, Teleop};
    use std::sync::{Arc, Mutex};

    /// A pad the test moves.
    struct Scripted(Arc<Mutex<Result<PadReading, String>>>);

    impl PadSource for Scripted {
        fn poll(&mut self) -> Result<PadReading, String> {
            self.0.lock().unwrap().clone()
        }
        fn name(&self) -> &str {
            "scripted"
        }
    }

    #[test]
    fn a_pad_drives_f_d_through_the_handles_path_and_a_lost_pad_stays_lost() {
        let mapping = aerotouch_haptic::gamepad::unilateral(MappingConfig::default());
        let pad = Arc::new(Mutex::new(Ok(PadReading {
            trigger: 0.0,
            engage: false,
            estop: false,
        })));
        let mut dev = Gamepad::new(Box::new(Scripted(pad.clone())), &mapping);
        assert_eq!(dev.name(), "gamepad scripted");
        assert!(!dev.limits().renders_force);
        let mut teleop = Teleop::new(
            mapping,
            aerotouch_haptic::PassivityConfig {
                enabled: false,
                ..Default::default()
            },
            PAD_RATE_HZ,
            dev.limits().max_force_n,
        )
        .unwrap()
        .with_fixed_origin(Vector3::zeros());
        let set = |trigger: f64, engage: bool, estop: bool| {
            *pad.lock().unwrap() = Ok(PadReading { trigger, engage, estop });
        };
        let expect = PadMapping::new(&MappingConfig::default(), 8.0);
        let mut tick = |dev: &mut Gamepad| {
            std::thread::sleep(std::time::Duration::from_millis(2));
            let h = dev.read().expect("a reading");
            teleop.update(
                &h,
                Some(Remote {
                    force_n: 3.0,
                    in_contact: true,
                    age_s: 0.0,
                }),
            )
        };
        // Not engaged: no target.
        assert_eq!(tick(&mut dev).f_d_target_n, None);
        // RB pressed with RT already half pulled: that trigger's f_d at once (the trigger's
        // position is the command, not how far it moved since).
        set(0.5, true, false);
        let f = tick(&mut dev).f_d_target_n.expect("engaged");
        assert!((f - expect.f_d_n(0.5)).abs() < 1e-9, "{f}");
        // RB held: the trigger's f_d, the panel's formula; nothing rendered.
        for trigger in [0.0, 0.25, 0.5, 1.0] {
            set(trigger, true, false);
            let out = tick(&mut dev);
            let f = out.f_d_target_n.expect("engaged");
            assert!((f - expect.f_d_n(trigger)).abs() < 1e-9, "{trigger}: {f}");
            assert_eq!(out.passivity.force_n, Vector3::zeros(), "a pad feels nothing");
        }
        // B: E-STOP, and disengaged.
        set(1.0, true, true);
        let out = tick(&mut dev);
        assert_eq!(out.f_d_target_n, None);
        assert_eq!(teleop.estops, 1);
        // A reading no trigger gives: a fault, never a force.
        set(f64::NAN, true, false);
        assert!(matches!(dev.read(), Err(DeviceError::Fault(_))));
        // Unplugged: lost for good.
        *pad.lock().unwrap() = Err("the gamepad was unplugged".into());
        assert!(matches!(dev.read(), Err(DeviceError::Disconnected(_))));
        set(0.5, true, false);
        assert!(matches!(dev.read(), Err(DeviceError::Disconnected(_))));
        assert!(dev.set_force(&Vector3::zeros()).is_err());
    }
}
