//! The flight controller's link as the supervisor sees it: a heartbeat monitor, pure
//! (the agent feeds it what `aerotouch-fc` decodes, with its clock).

/// Whether the flight controller is still there: its HEARTBEAT must keep coming.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FcMonitor {
    timeout_s: f64,
    last_heartbeat_s: Option<f64>,
}

/// The flight controller's link as the agent sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FcStatus {
    /// No heartbeat yet.
    Waiting,
    /// The last heartbeat is `age_s` old, within the timeout.
    Alive { age_s: f64 },
    /// No heartbeat for `age_s` > the timeout: lost.
    Lost { age_s: f64 },
}

impl FcMonitor {
    /// PX4 sends HEARTBEAT at 1 Hz; no heartbeat for `timeout_s` is a lost link (the
    /// agent uses 1.5 s: a second one missed).
    pub fn new(timeout_s: f64) -> Self {
        FcMonitor {
            timeout_s,
            last_heartbeat_s: None,
        }
    }

    pub fn heartbeat(&mut self, now_s: f64) {
        self.last_heartbeat_s = Some(now_s);
    }

    pub fn status(&self, now_s: f64) -> FcStatus {
        match self.last_heartbeat_s {
            None => FcStatus::Waiting,
            Some(t) if now_s - t <= self.timeout_s => FcStatus::Alive { age_s: now_s - t },
            Some(t) => FcStatus::Lost { age_s: now_s - t },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_silent_flight_controller_is_lost_after_the_timeout() {
        let mut m = FcMonitor::new(3.0);
        assert_eq!(m.status(0.0), FcStatus::Waiting);
        m.heartbeat(1.0);
        assert_eq!(m.status(3.5), FcStatus::Alive { age_s: 2.5 });
        assert_eq!(m.status(4.5), FcStatus::Lost { age_s: 3.5 });
        m.heartbeat(5.0);
        assert!(matches!(m.status(5.1), FcStatus::Alive { .. }));
    }
}
