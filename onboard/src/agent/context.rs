//! What every log event of the agent carries: the vehicle's name and the loop's mode as
//! of the last tick, readable from any thread (Zenoh's callbacks included).

use aerotouch_proto::Mode;
use std::sync::atomic::{AtomicU8, Ordering};

#[derive(Debug)]
pub struct LogContext {
    vehicle: String,
    /// The mode's index in `Mode::ALL`.
    mode: AtomicU8,
}

impl LogContext {
    pub fn new(vehicle: &str) -> Self {
        LogContext {
            vehicle: vehicle.to_string(),
            mode: AtomicU8::new(0),
        }
    }

    pub fn vehicle(&self) -> &str {
        &self.vehicle
    }

    pub fn mode(&self) -> &'static str {
        Mode::ALL
            .get(self.mode.load(Ordering::Relaxed) as usize)
            .map_or("hover", |m| m.as_str())
    }

    pub fn set_mode(&self, mode: Mode) {
        let i = Mode::ALL.iter().position(|m| *m == mode).unwrap_or(0);
        self.mode.store(i as u8, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mode_set_is_the_mode_read() {
        let c = LogContext::new("v1");
        assert_eq!((c.vehicle(), c.mode()), ("v1", "hover"));
        for m in Mode::ALL {
            c.set_mode(m);
            assert_eq!(c.mode(), m.as_str());
        }
    }
}
