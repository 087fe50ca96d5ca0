//! One tick of the vehicle's agent, pure: what arrived (commands), what the devices read,
//! the time → the supervisor's decision → the control loop → setpoint, joint targets and
//! telemetry. The real-time agent (`aerotouch-onboard`) and the lockstep runner
//! (`aerotouch-sim`) both call [`AgentCore::tick`], so what the results page measures is
//! what flies: the supervisor's checks, ramp-downs and watchdogs included.
//!
//! The tick's own rules, before the loop's: a reading older than `state_timeout_s` (by
//! its arrival on our clock), or stamped more than that ahead of it (a sender whose clock
//! is off), is not used: the loop gets NaN for it and its input rules apply (hold, then a
//! sensor fault). Each inbound command goes to the supervisor in arrival order; a refused
//! one is counted and changes nothing.

use crate::control::{ControlLoop, LoopError, LoopInput, LoopOutput, PointObservation};
use crate::supervisor::{Decision, Links, Refusal, Supervisor, SupervisorConfig};
use crate::ControllerConfig;
use aerotouch_model::VehicleState;
use aerotouch_proto::message::ForceCommand;
use aerotouch_proto::{Mode, ModeCommand};
use nalgebra::{UnitQuaternion, Vector2, Vector3};

/// How old a reading may be before the tick treats it as missing, s (the agent's
/// `agent.state_timeout_s` default: ten control ticks at 200 Hz).
pub const DEFAULT_STATE_TIMEOUT_S: f64 = 0.05;

/// A reading and when it was taken or arrived, on the agent's clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped<T> {
    pub time_s: f64,
    pub value: T,
}

/// What the devices last reported (`None`: nothing yet).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Readings {
    /// The flight controller's attitude (world from body) and body rate.
    pub attitude: Option<Stamped<(UnitQuaternion<f64>, Vector3<f64>)>>,
    /// The state estimate's position and velocity, world.
    pub position: Option<Stamped<(Vector3<f64>, Vector3<f64>)>>,
    /// The arm's joint angles (θ1, θ2), rad.
    pub joints: Option<Stamped<Vector2<f64>>>,
    /// The force sensor, N (stamped with its sample time).
    pub force: Option<Stamped<f64>>,
    /// A camera frame's points, when one arrived since the last tick.
    pub frame: Option<PointObservation>,
    pub links: Links,
}

/// A command from the ground (or a scenario), with its times.
#[derive(Debug, Clone, PartialEq)]
pub enum Inbound {
    /// `stamp_s` on the sender's clock, `received_s` on ours; `restarted`: the sender's
    /// sequence restarted (a new stream).
    Force {
        command: ForceCommand,
        stamp_s: f64,
        received_s: f64,
        restarted: bool,
    },
    Mode {
        command: ModeCommand,
        received_s: f64,
    },
}

/// One tick's result.
#[derive(Debug, Clone, PartialEq)]
pub struct TickOut {
    pub output: LoopOutput,
    pub decision: Decision,
    /// What the loop was given (after the staleness rules).
    pub input: LoopInput,
    /// Commands refused this tick, and the last refusal's reason.
    pub refused_now: u32,
    pub last_refusal: Option<Refusal>,
}

/// The supervisor in front of the control loop, with the tick's input rules.
#[derive(Debug, Clone)]
pub struct AgentCore {
    supervisor: Supervisor,
    control: ControlLoop,
    state_timeout_s: f64,
    mode: Mode,
    t0_s: Option<f64>,
}

impl AgentCore {
    /// Validates the controller's configuration.
    pub fn new(
        controller: ControllerConfig,
        supervisor: SupervisorConfig,
        state_timeout_s: f64,
    ) -> Result<Self, LoopError> {
        Ok(AgentCore {
            control: ControlLoop::new(controller)?,
            supervisor: Supervisor::new(supervisor, controller.modes.force_limit_n, controller.gains.lambda1),
            state_timeout_s,
            mode: Mode::Hover,
            t0_s: None,
        })
    }

    /// A new configuration (in hover: the loop starts afresh; the supervisor keeps its
    /// latch and counters).
    pub fn reconfigure(
        &mut self,
        controller: ControllerConfig,
        supervisor: SupervisorConfig,
        state_timeout_s: f64,
    ) -> Result<(), LoopError> {
        let fresh = AgentCore::new(controller, supervisor, state_timeout_s)?;
        self.control = fresh.control;
        self.supervisor
            .reconfigure(supervisor, controller.modes.force_limit_n, controller.gains.lambda1);
        self.state_timeout_s = state_timeout_s;
        self.mode = Mode::Hover;
        self.t0_s = None;
        Ok(())
    }

    pub fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }

    /// The loop's mode as of the last tick.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// One tick at `now_s` (the agent's clock), `dt_s` after the last.
    pub fn tick(&mut self, now_s: f64, dt_s: f64, readings: &Readings, inbound: &[Inbound]) -> TickOut {
        let links = &readings.links;
        let mut refused_now = 0;
        let mut last_refusal = None;
        for msg in inbound {
            let result = match msg {
                Inbound::Force {
                    command,
                    stamp_s,
                    received_s,
                    restarted,
                } => self
                    .supervisor
                    .force_command(command, *stamp_s, *received_s, *restarted),
                Inbound::Mode { command, received_s } => self.supervisor.mode_command(*command, links, *received_s),
            };
            if let Err(e) = result {
                refused_now += 1;
                last_refusal = Some(e);
            }
        }
        // The supervisor sees the loop's mode as of the last tick.
        let decision = self.supervisor.tick(now_s, self.mode, self.t0_s, links);
        let input = self.loop_input(now_s, readings, &decision);
        let output = self.control.update(&input, dt_s);
        self.mode = output.telemetry.mode;
        self.t0_s = output.telemetry.t0_s;
        TickOut {
            output,
            decision,
            input,
            refused_now,
            last_refusal,
        }
    }

    fn loop_input(&self, now_s: f64, r: &Readings, decision: &Decision) -> LoopInput {
        let fresh = |t: f64| (now_s - t).abs() <= self.state_timeout_s;
        let state = match (r.attitude, r.position) {
            (Some(a), Some(p)) if fresh(a.time_s) && fresh(p.time_s) => VehicleState {
                position_m: p.value.0,
                velocity_mps: p.value.1,
                world_from_body: a.value.0,
                body_rate_radps: a.value.1,
            },
            // Unknown or stale: the loop holds, then levels (its own input rules).
            _ => VehicleState {
                position_m: Vector3::repeat(f64::NAN),
                velocity_mps: Vector3::zeros(),
                world_from_body: UnitQuaternion::identity(),
                body_rate_radps: Vector3::zeros(),
            },
        };
        LoopInput {
            time_s: now_s,
            state,
            joint_angles_rad: match r.joints {
                Some(j) if fresh(j.time_s) => j.value,
                _ => Vector2::repeat(f64::NAN),
            },
            force_n: match r.force {
                Some(f) if fresh(f.time_s) => f.value,
                _ => f64::NAN,
            },
            force_sample_s: r.force.map_or(f64::NAN, |f| f.time_s),
            frame: r.frame,
            command: decision.command,
            yaw_rate_cmd_radps: 0.0,
            force_ref: decision.force_ref,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fc_link::FcStatus;
    use crate::supervisor::Trip;
    use aerotouch_proto::Jet;

    const ALL_GOOD: Links = Links {
        ground_alive: true,
        flight_controller: FcStatus::Alive { age_s: 0.0 },
        fc_ready: true,
    };

    fn hovering(now_s: f64) -> Readings {
        Readings {
            attitude: Some(Stamped {
                time_s: now_s,
                value: (UnitQuaternion::identity(), Vector3::zeros()),
            }),
            position: Some(Stamped {
                time_s: now_s,
                value: (Vector3::new(0.0, 0.0, 1.0), Vector3::zeros()),
            }),
            joints: Some(Stamped {
                time_s: now_s,
                value: Vector2::zeros(),
            }),
            force: Some(Stamped {
                time_s: now_s,
                value: 0.0,
            }),
            frame: None,
            links: ALL_GOOD,
        }
    }

    fn core() -> AgentCore {
        AgentCore::new(
            ControllerConfig::default(),
            SupervisorConfig::default(),
            DEFAULT_STATE_TIMEOUT_S,
        )
        .expect("valid")
    }

    #[test]
    fn a_stale_reading_reaches_the_loop_as_missing() {
        let mut c = core();
        let mut r = hovering(10.0);
        let out = c.tick(10.0, 0.005, &r, &[]);
        assert!(out.input.state.position_m.iter().all(|v| v.is_finite()));
        assert_eq!(out.input.force_n, 0.0);
        // The force sample and the joints are 0.06 s old, the attitude stamped ahead.
        r.force = Some(Stamped {
            time_s: 9.94,
            value: 2.0,
        });
        r.joints = Some(Stamped {
            time_s: 9.94,
            value: Vector2::zeros(),
        });
        r.attitude = r.attitude.map(|a| Stamped { time_s: 10.06, ..a });
        let out = c.tick(10.0, 0.005, &r, &[]);
        assert!(out.input.force_n.is_nan());
        assert_eq!(out.input.force_sample_s, 9.94);
        assert!(out.input.joint_angles_rad.iter().all(|v| v.is_nan()));
        assert!(out.input.state.position_m.iter().all(|v| v.is_nan()));
        r.attitude = None;
        assert!(c
            .tick(10.005, 0.005, &r, &[])
            .input
            .state
            .position_m
            .iter()
            .all(|v| v.is_nan()));
    }

    #[test]
    fn commands_go_through_the_supervisor_and_refusals_are_counted() {
        let mut c = core();
        let r = hovering(1.0);
        let bad = Inbound::Force {
            command: ForceCommand::Sample {
                jet: [f64::NAN, 0.0, 0.0, 0.0, 0.0],
                hold_s: 0.1,
            },
            stamp_s: 1.0,
            received_s: 1.0,
            restarted: true,
        };
        let good = Inbound::Force {
            command: ForceCommand::Sample {
                jet: [1.5, 0.0, 0.0, 0.0, 0.0],
                hold_s: 0.1,
            },
            stamp_s: 1.0,
            received_s: 1.0,
            restarted: false,
        };
        let align = Inbound::Mode {
            command: ModeCommand::Align,
            received_s: 1.0,
        };
        let out = c.tick(1.0, 0.005, &r, &[bad, good, align]);
        assert_eq!(out.refused_now, 1);
        assert!(out.last_refusal.is_some());
        assert_eq!(c.supervisor().commands_refused, 1);
        // The good sample is the reference, and the mode command reached the loop.
        assert_eq!(out.input.force_ref, Jet::constant(1.5));
        assert_eq!(out.input.command, Some(ModeCommand::Align));
        assert_eq!(out.decision.source, aerotouch_proto::mode::FdSource::Stream);
        assert_eq!(c.mode(), out.output.telemetry.mode);
    }

    #[test]
    fn a_lost_flight_controller_trips_the_supervisor_in_the_tick() {
        let mut c = core();
        let mut r = hovering(0.0);
        c.tick(0.0, 0.005, &r, &[]);
        r.links.flight_controller = FcStatus::Lost { age_s: 2.0 };
        let out = c.tick(0.005, 0.005, &r, &[]);
        assert_eq!(out.decision.tripped, Some(Trip::FlightControllerLost));
    }
}
