//! The real-time agent: the pure loop ([`aerotouch_control::ControlLoop`]) and the
//! supervisor ([`aerotouch_control::supervisor`]) wired to the devices, the flight
//! controller (MAVLink 2 over UDP) and the ground (Zenoh). Threads:
//!
//! - camera: waits for frames, runs the extractor, hands the newest observation to the
//!   loop and publishes `telemetry/features` (and a throttled `telemetry/image`);
//! - MAVLink reader (in [`mavlink_udp`]); Zenoh's own threads run the subscriptions;
//! - control: a tick at the fixed rate, and at once when a camera frame's features are in
//!   (so a frame reaches the flight controller without waiting for the next tick): drain
//!   the commands, read the devices, supervise, one loop update, send the setpoint and the
//!   joint targets, publish `telemetry/state`.

pub mod context;
pub mod devices;
pub mod mavlink_udp;
pub mod params;
pub mod stats;

use aerotouch_control::agent_core::{AgentCore, Inbound as CoreInbound, Readings, TickOut};
use aerotouch_control::control::PointObservation;
use aerotouch_control::fc_link::FcStatus;
use aerotouch_control::supervisor::{Links, SupervisorConfig};
use aerotouch_control::ControllerConfig;
use aerotouch_fc::{self as fc, FcIds};
use aerotouch_link::tracing::{error, info, warn};
use aerotouch_link::zenoh::sample::SampleKind;
use aerotouch_link::zenoh::Wait;
use aerotouch_link::{unix_now_s, LinkConfig, Outlet, Ticker};
use aerotouch_model::board::BoardSpec;
use aerotouch_proto::keys::Keys;
use aerotouch_proto::lease::{CommandLease, Granted, LeaseRefusal};
use aerotouch_proto::message::{
    AgentCounters, ContactTelemetry, FeaturesTelemetry, ForceCommand, LatencyStats, LeaseAction, LeaseRequest,
    LinkHealth, ModeRequest, ParamReply, ParamRequest, StateTelemetry,
};
use aerotouch_proto::mode::TransitionReason;
use aerotouch_proto::param::{self, Spec};
use aerotouch_proto::wire::{decode, Admitted, CommandGate, FrameHeader};
use aerotouch_proto::{Mode, ModeCommand};
use aerotouch_vision::source::{FrameSource, SourceError};
use aerotouch_vision::{Extraction, Extractor, LossReason};
use anyhow::{anyhow, Context, Result};
use context::LogContext;
use devices::Rejects;
use mavlink_udp::FlightController;
use serde::{Deserialize, Serialize};
use stats::LatencyWindow;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Everything the agent is configured with (`aerotouch-onboard config` prints it).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AgentConfig {
    pub agent: RuntimeConfig,
    pub controller: ControllerConfig,
    /// The board the camera looks for.
    pub board: BoardSpec,
    pub supervisor: SupervisorConfig,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// The control tick, Hz (the setpoint rate to the flight controller).
    pub control_hz: f64,
    /// `telemetry/state` rate, Hz. Each message is about 2 kB of JSON, and the link to the
    /// ground is shared with the fleet's other vehicles and may be Wi-Fi: 25 Hz is 50 kB/s,
    /// a third of what one QUIC link carries at 50 ms and 5 % loss (README, "Several
    /// hosts"); 100 Hz outran it. The panel and Rerun draw at 25 Hz.
    pub telemetry_hz: f64,
    /// `telemetry/contact` rate, Hz (0: none): the measured force alone (about 150 bytes),
    /// for a haptic device's reflected force. Its router forwards it only to a ground that
    /// subscribes (a haptic station).
    pub contact_hz: f64,
    /// `telemetry/image` rate, Hz (0: none).
    pub image_hz: f64,
    /// A reading (attitude, position, force, joints) older than this is not used: the loop
    /// sees it as missing and applies its own input rules.
    pub state_timeout_s: f64,
    /// No flight-controller HEARTBEAT for this long: lost (PX4 sends at 1 Hz).
    pub heartbeat_timeout_s: f64,
    /// A command (`cmd/force`, `cmd/mode`) stamped further than this from the agent's
    /// clock, either way, is refused as stale or replayed: the ground's clock must agree
    /// with the vehicle's to within it (NTP), s.
    pub max_command_age_s: f64,
    /// The command lease lapses after this long without a command from its holder while
    /// the vehicle hovers (docs/protocol.md, "The command lease"), s.
    pub command_lease_s: f64,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            control_hz: 200.0,
            telemetry_hz: 25.0,
            contact_hz: 200.0,
            image_hz: 2.0,
            state_timeout_s: aerotouch_control::agent_core::DEFAULT_STATE_TIMEOUT_S,
            heartbeat_timeout_s: 1.5,
            max_command_age_s: 2.0,
            command_lease_s: aerotouch_proto::lease::DEFAULT_LAPSE_S,
        }
    }
}

impl RuntimeConfig {
    /// PX4 needs setpoints at 50 Hz or more in offboard; it sends heartbeats at 1 Hz.
    pub const PARAMS: &'static [Spec] = &[
        Spec::within("control_hz", "Hz", 50.0, 1000.0).fixed(),
        Spec::positive("telemetry_hz", "Hz").fixed(),
        Spec::within("contact_hz", "Hz", 0.0, 1000.0).fixed(),
        Spec::within("image_hz", "Hz", 0.0, 30.0).fixed(),
        Spec::within("state_timeout_s", "s", 0.0, 1.0).open_below().fixed(),
        Spec::at_least("heartbeat_timeout_s", "s", 0.5).fixed(),
        Spec::within("max_command_age_s", "s", 0.0, 60.0)
            .open_below()
            .fixed()
            .safety(),
        Spec::within("command_lease_s", "s", 1.0, 3600.0).fixed(),
    ];
}

impl AgentConfig {
    /// The specs of every number, by full name (`controller.gains.lambda3`).
    pub fn param_specs() -> BTreeMap<String, Spec> {
        let mut specs = param::by_name("controller", ControllerConfig::PARAM_GROUPS);
        specs.extend(param::by_name(
            "",
            &[
                ("agent", RuntimeConfig::PARAMS),
                ("board", BoardSpec::PARAMS),
                ("supervisor", SupervisorConfig::PARAMS),
            ],
        ));
        specs
    }

    pub fn validate(&self) -> Result<(), String> {
        self.controller.validate().map_err(|e| e.to_string())?;
        self.board.validate("board").map_err(|e| e.to_string())?;
        self.supervisor
            .validate(self.controller.modes.force_limit_n, self.controller.gains.lambda1)?;
        param::check("agent", &self.agent, &[("", RuntimeConfig::PARAMS)]).map_err(|e| e.to_string())?;
        let a = &self.agent;
        for (name, hz) in [("telemetry_hz", a.telemetry_hz), ("contact_hz", a.contact_hz)] {
            if hz > a.control_hz {
                return Err(format!(
                    "agent.{name} = {hz}: must be at most agent.control_hz = {}",
                    a.control_hz
                ));
            }
        }
        Ok(())
    }
}

/// Where the agent connects.
#[derive(Debug, Clone)]
pub struct AgentLinks {
    pub keys: Keys,
    pub zenoh: LinkConfig,
    /// The flight controller's MAVLink UDP address, and the local address to bind.
    pub fc_peer: SocketAddr,
    pub fc_bind: SocketAddr,
    /// The MAVLink signing key shared with the flight controller, and this link's id in
    /// the signatures; without a key the link is plain MAVLink 2 (a warning says so).
    pub fc_key: Option<fc::SigningKey>,
    pub fc_link_id: u8,
    /// Print a status line every this many seconds (0: never).
    pub status_every_s: f64,
}

/// What the camera thread hands the control thread.
#[derive(Debug, Clone, Copy)]
struct Observation {
    obs: PointObservation,
    arrived_s: f64,
}

/// Commands waiting for the control thread, at most (more are dropped and counted).
const COMMAND_QUEUE: usize = 64;

/// Messages from Zenoh callbacks to the control thread.
enum Inbound {
    Force(ForceCommand, f64, bool),
    Mode(ModeRequest),
}

/// The agent's counters shared with Zenoh callbacks.
#[derive(Debug)]
struct Shared {
    context: Arc<LogContext>,
    /// Messages that did not decode, or did not fit in the command queue.
    rejects: Rejects,
    /// Who commands the vehicle, and which grounds are alive.
    lease: Mutex<CommandLease>,
    frames: AtomicU64,
    frames_lost: AtomicU64,
    /// The lost frames by the extractor's reason (`LossReason::ALL`'s order), then the
    /// frames OpenCV itself failed on.
    frames_lost_by: [AtomicU64; LossReason::ALL.len() + 1],
}

impl Shared {
    fn new(context: Arc<LogContext>, lease_lapse_s: f64) -> Self {
        Shared {
            rejects: Rejects::new(context.clone()),
            context,
            lease: Mutex::new(CommandLease::new(lease_lapse_s)),
            frames: AtomicU64::new(0),
            frames_lost: AtomicU64::new(0),
            frames_lost_by: std::array::from_fn(|_| AtomicU64::new(0)),
        }
    }

    /// Logs a command the lease refused: the first few, then every 500th.
    fn lease_refused(&self, what: &str, e: &LeaseRefusal, count: u64) {
        if count <= 5 || count % 500 == 0 {
            let c = &self.context;
            warn!(vehicle = c.vehicle(), mode = c.mode(), what, refused = count, error = %e, "refused {what} #{count}: {e}");
        }
    }

    /// "jump 25, at_border 4": the reasons frames were lost, most frequent first.
    fn loss_reasons(&self) -> String {
        let mut by: Vec<(&str, u64)> = LossReason::ALL
            .iter()
            .map(|r| r.as_str())
            .chain(["opencv_error"])
            .zip(self.frames_lost_by.iter().map(|n| n.load(Ordering::Relaxed)))
            .filter(|(_, n)| *n > 0)
            .collect();
        by.sort_by_key(|(_, n)| std::cmp::Reverse(*n));
        by.iter()
            .map(|(r, n)| format!("{r} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// Runs the agent until `stop` is set, with the devices `devices` opens (the simulator's:
/// [`devices::SimDevices`]). Errors only for what prevents starting.
pub fn run(cfg: AgentConfig, links: AgentLinks, devices: &dyn devices::DeviceSet, stop: Arc<AtomicBool>) -> Result<()> {
    cfg.validate().map_err(|e| anyhow!("configuration: {e}"))?;
    let keys = links.keys.clone();
    let context = Arc::new(LogContext::new(keys.vehicle().as_str()));
    let session = links
        .zenoh
        .open_warning(|w| warn!(vehicle = context.vehicle(), mode = context.mode(), "{w}"))?;
    let shared = Arc::new(Shared::new(context.clone(), cfg.agent.command_lease_s));
    let rejects = Arc::new(Rejects::new(context.clone()));
    // Bounded: a flood of commands is dropped (and counted) in the callback, never queued
    // in front of the control thread.
    let (tx, rx) = mpsc::sync_channel::<(Inbound, f64)>(COMMAND_QUEUE);

    // Commands: decoded in the callback, passed through a gate (age, sequence, session),
    // counted when bad.
    let max_age_s = cfg.agent.max_command_age_s;
    let _force_sub = {
        let (tx, shared) = (tx.clone(), shared.clone());
        let gate = Mutex::new(CommandGate::default());
        session
            .declare_subscriber(keys.cmd_force())
            .callback(move |sample| {
                let now = unix_now_s();
                match admit(&sample, &gate, &shared, now, max_age_s, |c: &ForceCommand| {
                    matches!(c, ForceCommand::Stop)
                }) {
                    Ok((env, a)) => {
                        if tx
                            .try_send((Inbound::Force(env.body, env.stamp_s, a.new_session), now))
                            .is_err()
                        {
                            shared.rejects.add("cmd/force (queue full)", &"dropped");
                        }
                    }
                    Err(Refused::Message(e)) => shared.rejects.add("cmd/force", &e),
                    Err(Refused::Lease(e, n)) => shared.lease_refused("cmd/force", &e, n),
                }
            })
            .wait()
            .map_err(|e| anyhow!(e))?
    };
    let _mode_sub = {
        let (tx, shared) = (tx.clone(), shared.clone());
        let gate = Mutex::new(CommandGate::default());
        session
            .declare_subscriber(keys.cmd_mode())
            .callback(move |sample| {
                let now = unix_now_s();
                match admit(&sample, &gate, &shared, now, max_age_s, |m: &ModeRequest| {
                    matches!(m.command, ModeCommand::Hold | ModeCommand::Retreat)
                }) {
                    Ok((env, _)) => {
                        if tx.try_send((Inbound::Mode(env.body), now)).is_err() {
                            shared.rejects.add("cmd/mode (queue full)", &"dropped");
                        }
                    }
                    Err(Refused::Message(e)) => shared.rejects.add("cmd/mode", &e),
                    Err(Refused::Lease(e, n)) => shared.lease_refused("cmd/mode", &e, n),
                }
            })
            .wait()
            .map_err(|e| anyhow!(e))?
    };
    // Takeovers and releases: through their own gate (age, sequence), then the lease.
    let _lease_sub = {
        let shared = shared.clone();
        let gate = Mutex::new(CommandGate::default());
        session
            .declare_subscriber(keys.cmd_lease())
            .callback(move |sample| {
                let now = unix_now_s();
                let env = match aerotouch_link::decode_sample::<LeaseRequest>(&sample)
                    .map_err(|e| e.to_string())
                    .and_then(|env| {
                        let mut g = gate.lock().map_err(|e| e.to_string())?;
                        g.admit(&env.sender, env.seq, env.stamp_s, now, max_age_s)
                            .map_err(|e| e.to_string())?;
                        Ok(env)
                    }) {
                    Ok(env) => env,
                    Err(e) => return shared.rejects.add("cmd/lease", &e),
                };
                let Ok(mut lease) = shared.lease.lock() else { return };
                let result = match env.body.action {
                    LeaseAction::TakeOver => lease.take_over(&env.sender, now).map(Some),
                    LeaseAction::Release => lease.release(&env.sender).map(|()| None),
                };
                let (count, c) = (lease.refused(), &shared.context);
                drop(lease);
                match result {
                    Ok(Some(Granted::TookOver { from })) => warn!(
                        vehicle = c.vehicle(),
                        mode = c.mode(),
                        holder = env.sender.as_str(),
                        from = from.as_str(),
                        "{} took command over from {from}",
                        env.sender
                    ),
                    Ok(Some(_)) => info!(
                        vehicle = c.vehicle(),
                        mode = c.mode(),
                        holder = env.sender.as_str(),
                        "{} holds the command lease",
                        env.sender
                    ),
                    Ok(None) => info!(
                        vehicle = c.vehicle(),
                        mode = c.mode(),
                        "{} released the command lease",
                        env.sender
                    ),
                    Err(e) => shared.lease_refused("cmd/lease", &e, count),
                }
            })
            .wait()
            .map_err(|e| anyhow!(e))?
    };
    let params = session
        .declare_queryable(keys.cmd_params())
        .wait()
        .map_err(|e| anyhow!(e))?;
    // Every ground's token: the commander's going ends the lease (and is "ground lost" to
    // the supervisor); an observer's coming and going changes nothing.
    let _ground_sub = {
        let (shared, keys) = (shared.clone(), keys.clone());
        session
            .liveliness()
            .declare_subscriber(keys.alive_grounds())
            .history(true)
            .callback(move |sample| {
                let Some(ground) = keys.ground_of(sample.key_expr().as_str()) else {
                    return shared.rejects.add("alive/ground", &"not a ground name");
                };
                let alive = sample.kind() == SampleKind::Put;
                let Ok(mut lease) = shared.lease.lock() else { return };
                let was_commander = if alive {
                    lease.ground_up(ground);
                    false
                } else {
                    lease.ground_down(ground)
                };
                drop(lease);
                let c = &shared.context;
                info!(
                    vehicle = c.vehicle(),
                    mode = c.mode(),
                    ground,
                    alive,
                    "ground {}: {ground}{}",
                    if alive { "connected" } else { "gone" },
                    if was_commander {
                        " (it held the command lease)"
                    } else {
                        ""
                    }
                );
            })
            .wait()
            .map_err(|e| anyhow!(e))?
    };
    let _token = session
        .liveliness()
        .declare_token(keys.alive_onboard())
        .wait()
        .map_err(|e| anyhow!(e))?;

    let devices::Devices {
        camera,
        force: mut force_sensor,
        mut servos,
    } = devices.open(&session, &keys, &rejects)?;
    let framing = match &links.fc_key {
        Some(key) => fc::Framing::signed(key, links.fc_link_id),
        None => {
            warn!(
                vehicle = context.vehicle(),
                mode = context.mode(),
                "MAVLink unsigned (no --fc-key): anything that reaches the flight controller's port can command it, and a frame from its address is believed"
            );
            fc::Framing::unsigned()
        }
    };
    let mut fc = mavlink_udp::MavlinkUdp::open(
        links.fc_bind,
        links.fc_peer,
        FcIds::default(),
        cfg.agent.heartbeat_timeout_s,
        framing,
        context.clone(),
    )?;

    // The camera thread; a new observation wakes the control thread at once (the loop is
    // driven by the frames, with the fixed-rate tick in between).
    let latest: Arc<Mutex<Option<Observation>>> = Arc::new(Mutex::new(None));
    let (wake_tx, wake_rx) = mpsc::sync_channel::<()>(1);
    let camera = {
        let features = Outlet::new(&session, &keys.telemetry_features(), "onboard", false)?;
        let image = Outlet::new(&session, &keys.telemetry_image(), "onboard", false)?;
        let extractor = Extractor::new(cfg.controller.vision, cfg.board, cfg.controller.camera)
            .context("the feature extractor's configuration")?;
        let (latest, shared, stop) = (latest.clone(), shared.clone(), stop.clone());
        let image_every_s = if cfg.agent.image_hz > 0.0 {
            1.0 / cfg.agent.image_hz
        } else {
            f64::INFINITY
        };
        std::thread::Builder::new().name("camera".into()).spawn(move || {
            camera_loop(
                camera,
                extractor,
                features,
                image,
                image_every_s,
                &latest,
                &wake_tx,
                &shared,
                &stop,
            );
        })?
    };

    let mut state_out = Outlet::new(&session, &keys.telemetry_state(), "onboard", false)?;
    // Best-effort and express: each report supersedes the one before.
    let mut contact_out = Outlet::streaming(&session, &keys.telemetry_contact(), "onboard")?;
    let contact_period_s = if cfg.agent.contact_hz > 0.0 {
        1.0 / cfg.agent.contact_hz
    } else {
        f64::INFINITY
    };
    let mut last_contact_s = f64::NEG_INFINITY;
    let mut agent_cfg = cfg;
    // The safety limits' ceilings are the values the agent starts with.
    let catalog = params::Catalog::new(&agent_cfg);
    let mut core = new_core(&agent_cfg)?;
    let mut inbound: Vec<CoreInbound> = Vec::with_capacity(COMMAND_QUEUE);
    let mut ticker = Ticker::new(agent_cfg.agent.control_hz);
    let telemetry_period_s = 1.0 / agent_cfg.agent.telemetry_hz;
    let mut last_telemetry_s = f64::NEG_INFINITY;
    // Why the current mode was entered, for the telemetry.
    let mut mode_reason = None;
    let mut f_d_latency = LatencyWindow::new(500);
    let mut frame_latency = LatencyWindow::new(500);
    let mut capture_latency = LatencyWindow::new(500);
    let mut last_now = unix_now_s();
    let mut last_ground_msg_s: Option<f64> = None;
    let mut last_force_cmd_s: Option<f64> = None;
    let mut last_frame_s: Option<f64> = None;
    let mut tick: u64 = 0;
    let mut last_status = unix_now_s();
    let started = unix_now_s();
    info!(
        vehicle = context.vehicle(),
        mode = context.mode(),
        flight_controller = %links.fc_peer,
        control_hz = agent_cfg.agent.control_hz,
        "vehicle {} up; flight controller {} (MAVLink 2/UDP), control {} Hz",
        keys.vehicle(),
        links.fc_peer,
        agent_cfg.agent.control_hz
    );

    while !stop.load(Ordering::Relaxed) {
        ticker.wait_or(&wake_rx);
        let now = unix_now_s();
        let dt = (now - last_now).max(0.0);
        last_now = now;
        let fc_status = fc.status(now);
        let view = fc.view();
        let mode = core.mode();
        // Per tick only what costs nothing (the lease's view, with its names, is taken
        // when the telemetry goes out).
        let (commander_alive, lease_refused, lapsed) = match shared.lease.lock() {
            Ok(mut lease) => {
                let lapsed = lease.tick(now, mode == Mode::Hover);
                (lease.commander_alive(), lease.refused(), lapsed)
            }
            Err(_) => (false, 0, None),
        };
        if let Some(lapsed) = lapsed {
            info!(
                vehicle = context.vehicle(),
                mode = mode.as_str(),
                "the command lease of {lapsed} lapsed (no command for {} s)",
                agent_cfg.agent.command_lease_s
            );
        }
        let link_state = Links {
            ground_alive: commander_alive,
            flight_controller: fc_status,
            fc_ready: view.armed && view.offboard,
        };
        // Commands in arrival order.
        inbound.clear();
        while let Ok((msg, recv_s)) = rx.try_recv() {
            last_ground_msg_s = Some(recv_s);
            inbound.push(match msg {
                Inbound::Force(command, stamp_s, restarted) => {
                    f_d_latency.push_s(recv_s - stamp_s);
                    last_force_cmd_s = Some(recv_s);
                    CoreInbound::Force {
                        command,
                        stamp_s,
                        received_s: recv_s,
                        restarted,
                    }
                }
                Inbound::Mode(req) => CoreInbound::Mode {
                    command: req.command,
                    received_s: recv_s,
                },
            });
        }
        let observation = latest.lock().ok().and_then(|mut g| g.take());
        if let Some(o) = &observation {
            last_frame_s = Some(o.arrived_s);
        }
        let readings = Readings {
            attitude: view
                .attitude
                .map(|(time_s, q, w)| devices::Stamped { time_s, value: (q, w) }),
            position: view
                .position
                .map(|(time_s, p, v)| devices::Stamped { time_s, value: (p, v) }),
            joints: servos.joints(),
            force: force_sensor.latest(),
            frame: observation.as_ref().map(|o| o.obs),
            links: link_state,
        };
        let TickOut {
            output: out,
            decision,
            input,
            refused_now,
            last_refusal,
        } = core.tick(now, dt, &readings, &inbound);
        if let Some(e) = &last_refusal {
            let n = core.supervisor().commands_refused;
            if n <= 5 || (n % 500) < u64::from(refused_now) {
                warn!(vehicle = context.vehicle(), mode = mode.as_str(), refused = n, error = %e, "refused command #{n}: {e}");
            }
        }
        if let Some(why) = decision.tripped {
            warn!(
                vehicle = context.vehicle(),
                mode = mode.as_str(),
                trip = why.as_str(),
                "supervisor took over at {now:.3}: {}",
                why.as_str()
            );
        }
        if let Some(why) = &decision.refused {
            warn!(vehicle = context.vehicle(), mode = mode.as_str(), error = %why, "refused the waiting command: {why}");
        }
        fc.request_flight(decision.request_flight);
        let have_state = input.state.position_m.iter().all(|v| v.is_finite());
        context.set_mode(out.telemetry.mode);
        if let Err(e) = fc.send_setpoint(&out.setpoint, now) {
            error!(vehicle = context.vehicle(), mode = context.mode(), "{e:#}");
        }
        if let Err(e) = servos.command(&out.joint_target_rad) {
            error!(vehicle = context.vehicle(), mode = context.mode(), "{e:#}");
        }
        if let Some(o) = &observation {
            let sent = unix_now_s();
            frame_latency.push_s(sent - o.arrived_s);
            capture_latency.push_s(sent - o.obs.capture_time_s);
        }
        if let Some(tr) = out.events.transition {
            mode_reason = Some(tr.reason);
            // A feature loss says why the frames were lost (the extractor's reasons so far).
            let why = match tr.reason {
                TransitionReason::FeatureLoss => format!("; frames lost so far: {}", shared.loss_reasons()),
                _ => String::new(),
            };
            info!(
                vehicle = context.vehicle(),
                mode = tr.to.as_str(),
                from = tr.from.as_str(),
                to = tr.to.as_str(),
                reason = tr.reason.as_str(),
                "{} → {} ({}) at {:.3}{why}",
                tr.from,
                tr.to,
                tr.reason.as_str(),
                now - started
            );
        }
        // Parameter queries, answered between ticks.
        // One per tick: a flood of queries cannot delay the setpoints.
        if let Ok(Some(query)) = params.try_recv() {
            let reply = answer_params(&query, &catalog, &mut agent_cfg, out.telemetry.mode, &mut core, &shared);
            let bytes = aerotouch_proto::wire::encode("onboard", tick, unix_now_s(), &reply);
            if let Err(e) = query.reply(keys.cmd_params(), bytes).wait() {
                warn!(
                    vehicle = context.vehicle(),
                    mode = context.mode(),
                    "parameter reply: {e}"
                );
            }
        }
        if contact_period_s.is_finite() && now - last_contact_s >= contact_period_s - 1e-4 {
            // On its grid, as the state below.
            last_contact_s = if now - last_contact_s < 2.0 * contact_period_s {
                last_contact_s + contact_period_s
            } else {
                now
            };
            let tel = &out.telemetry;
            let report = ContactTelemetry {
                time_s: tel.time_s,
                force_n: tel.force_n,
                f_d_n: tel.f_d_n,
                in_contact: tel.mode == Mode::Track && !tel.detached,
                mode: tel.mode,
            };
            if let Err(e) = contact_out.put_latest(&report) {
                warn!(vehicle = context.vehicle(), mode = context.mode(), "{e:#}");
            }
        }
        let telemetry_due = now - last_telemetry_s >= telemetry_period_s - 1e-4;
        if telemetry_due || out.events.transition.is_some() || decision.tripped.is_some() {
            // On a grid of telemetry periods, so jitter in the ticks (and the extra tick
            // per camera frame) does not thin the stream out: a tick 9.9 ms after the last
            // sample would otherwise wait for the next, 15 ms after it. Far behind (a
            // stall): start the grid again from now.
            last_telemetry_s = if telemetry_due && now - last_telemetry_s < 2.0 * telemetry_period_s {
                last_telemetry_s + telemetry_period_s
            } else {
                now
            };
            let age = |t: Option<f64>| t.map(|t| now - t);
            let tel = &out.telemetry;
            let body = StateTelemetry {
                control: *tel,
                mode_reason,
                position_m: have_state.then(|| input.state.position_m.into()),
                velocity_mps: have_state.then(|| input.state.velocity_mps.into()),
                attitude_wxyz: have_state.then(|| {
                    let q = input.state.world_from_body;
                    [q.w, q.i, q.j, q.k]
                }),
                joints_rad: input
                    .joint_angles_rad
                    .iter()
                    .all(|v| v.is_finite())
                    .then(|| input.joint_angles_rad.into()),
                link: LinkHealth {
                    flight_controller_age_s: age(view.last_heartbeat_s),
                    ground_age_s: age(last_ground_msg_s),
                    force_stream_age_s: age(last_force_cmd_s),
                    camera_age_s: age(last_frame_s),
                    fc_armed: view.armed,
                    fc_offboard: view.offboard,
                },
                counters: AgentCounters {
                    frames: shared.frames.load(Ordering::Relaxed),
                    frames_lost: shared.frames_lost.load(Ordering::Relaxed),
                    frames_invalid: tel.frames_invalid,
                    inputs_rejected: tel.inputs_rejected,
                    commands_rejected: tel.commands_rejected + core.supervisor().commands_refused + lease_refused,
                    messages_rejected: shared.rejects.count() + rejects.count() + view.rejected,
                },
                safing: decision.safing,
                f_d_source: decision.source,
                latency: LatencyStats {
                    f_d_ms: f_d_latency.p50_p99(),
                    frame_to_setpoint_ms: frame_latency.p50_p99(),
                    capture_to_setpoint_ms: capture_latency.p50_p99(),
                },
                lease: shared.lease.lock().map(|l| l.telemetry()).unwrap_or_default(),
            };
            // The state and joints are null when unusable; the loop's outputs are finite
            // (its input rules replace what is not).
            if let Err(e) = state_out.put(&body) {
                warn!(vehicle = context.vehicle(), mode = context.mode(), "{e:#}");
            }
        }
        if links.status_every_s > 0.0 && now - last_status >= links.status_every_s {
            last_status = now;
            let fc_text = match fc_status {
                FcStatus::Waiting => "waiting".to_string(),
                FcStatus::Alive { .. } => format!(
                    "ok{}{}",
                    if view.armed { " armed" } else { "" },
                    if view.offboard { " offboard" } else { "" }
                ),
                FcStatus::Lost { age_s } => format!("LOST {age_s:.1} s"),
            };
            let fc_text = if view.refused.unsigned + view.refused.forged > 0 {
                format!(
                    "{fc_text} (dropped {} unsigned, {} forged)",
                    view.refused.unsigned, view.refused.forged
                )
            } else {
                fc_text
            };
            let lost = shared.frames_lost.load(Ordering::Relaxed);
            let lost_text = if lost == 0 {
                "0".to_string()
            } else {
                format!("{lost} ({})", shared.loss_reasons())
            };
            info!(
                vehicle = context.vehicle(),
                mode = out.telemetry.mode.as_str(),
                "{} f {:.2} N f_d {:.2} N | fc {} | ground {} | frames {} lost {} | refused {} rejected {}",
                out.telemetry.mode,
                out.telemetry.force_n,
                out.telemetry.f_d_n,
                fc_text,
                if link_state.ground_alive { "ok" } else { "none" },
                shared.frames.load(Ordering::Relaxed),
                lost_text,
                core.supervisor().commands_refused + out.telemetry.commands_rejected + lease_refused,
                shared.rejects.count() + rejects.count(),
            );
        }
        tick += 1;
    }
    let _ = camera.join();
    info!(
        vehicle = context.vehicle(),
        mode = context.mode(),
        "stopped after {:.1} s",
        unix_now_s() - started
    );
    Ok(())
}

/// Why a command was not let through.
enum Refused {
    /// It did not decode, or its stamp or sequence was refused (`messages_rejected`).
    Message(String),
    /// The command lease refused its sender, the lease's refusal count so far.
    Lease(LeaseRefusal, u64),
}

/// A command decoded, fresh, from the lease's holder (or taking a free lease) and through
/// its key's gate, or why not. In this order: a replay is a replay whoever holds the lease,
/// and a refused sender never reaches the gate (it would restart the holder's stream).
/// `ends_task`: a command that only ends a task (stop, hold, retreat), which any live
/// ground may send, holder or not (the lease stays where it is).
fn admit<T: serde::de::DeserializeOwned + aerotouch_proto::wire::Kind>(
    sample: &aerotouch_link::zenoh::sample::Sample,
    gate: &Mutex<CommandGate>,
    shared: &Shared,
    now_s: f64,
    max_age_s: f64,
    ends_task: impl Fn(&T) -> bool,
) -> Result<(aerotouch_proto::wire::Envelope<T>, Admitted), Refused> {
    let message = |e: &dyn std::fmt::Display| Refused::Message(e.to_string());
    let env = aerotouch_link::decode_sample::<T>(sample).map_err(|e| message(&e))?;
    aerotouch_proto::wire::check_age(env.stamp_s, now_s, max_age_s).map_err(|e| message(&e))?;
    let mut lease = shared.lease.lock().map_err(|e| message(&e))?;
    let leased = if ends_task(&env.body) {
        lease.check_stop(&env.sender)
    } else {
        lease.check(&env.sender).map(|()| true)
    };
    let leased = match leased {
        Ok(leased) => leased,
        Err(e) => return Err(Refused::Lease(e, lease.refused())),
    };
    let mut gate = gate.lock().map_err(|e| message(&e))?;
    let admitted = gate
        .admit(&env.sender, env.seq, env.stamp_s, now_s, max_age_s)
        .map_err(|e| message(&e))?;
    drop(gate);
    let acquired = leased && lease.renew(&env.sender, now_s) == Granted::Acquired;
    let holder = lease.holder().map(str::to_string);
    drop(lease);
    let c = &shared.context;
    if acquired {
        info!(
            vehicle = c.vehicle(),
            mode = c.mode(),
            holder = env.sender.as_str(),
            "{} holds the command lease",
            env.sender
        );
    } else if !leased {
        warn!(
            vehicle = c.vehicle(),
            mode = c.mode(),
            sender = env.sender.as_str(),
            "a command that ends the task from {}, who does not hold the lease ({}): taken, as any live ground's stop is",
            env.sender,
            holder.as_deref().unwrap_or("free")
        );
    }
    Ok((env, admitted))
}

/// The supervisor and the loop for a configuration.
fn new_core(cfg: &AgentConfig) -> Result<AgentCore> {
    AgentCore::new(cfg.controller, cfg.supervisor, cfg.agent.state_timeout_s).map_err(|e| anyhow!("controller: {e}"))
}

fn answer_params(
    query: &aerotouch_link::zenoh::query::Query,
    catalog: &params::Catalog,
    cfg: &mut AgentConfig,
    mode: Mode,
    core: &mut AgentCore,
    shared: &Shared,
) -> ParamReply {
    let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    // A set commands the vehicle: only from the lease's holder (or taking a free one, once
    // it applied).
    let mut setter = None;
    let request = match decode::<ParamRequest>(&bytes) {
        Ok(env) if matches!(env.body, ParamRequest::Set { .. }) => {
            let allowed = shared
                .lease
                .lock()
                .map_err(|e| e.to_string())
                .and_then(|mut lease| lease.check(&env.sender).map_err(|e| e.to_string()));
            if let Err(e) = allowed {
                return ParamReply {
                    values: BTreeMap::new(),
                    rejected: BTreeMap::from([("*".to_string(), e)]),
                    specs: BTreeMap::new(),
                };
            }
            setter = Some(env.sender);
            env.body
        }
        Ok(env) => env.body,
        Err(e) => {
            return ParamReply {
                values: BTreeMap::new(),
                rejected: BTreeMap::from([("*".to_string(), e.to_string())]),
                specs: BTreeMap::new(),
            }
        }
    };
    let answer = catalog.answer(cfg, mode, &request);
    let Some(new) = answer.applied else {
        return answer.reply;
    };
    match core.reconfigure(new.controller, new.supervisor, new.agent.state_timeout_s) {
        Ok(()) => {
            // In hover nothing is integrated that matters: the loop starts afresh.
            *cfg = new;
            if let (Some(sender), Ok(mut lease)) = (setter, shared.lease.lock()) {
                lease.renew(&sender, unix_now_s());
            }
            answer.reply
        }
        Err(e) => ParamReply {
            values: BTreeMap::new(),
            rejected: BTreeMap::from([("*".to_string(), e.to_string())]),
            specs: BTreeMap::new(),
        },
    }
}

#[allow(clippy::too_many_arguments)]
fn camera_loop(
    mut camera: Box<dyn FrameSource + Send>,
    mut extractor: Extractor,
    mut features: Outlet,
    image: Outlet,
    image_every_s: f64,
    latest: &Mutex<Option<Observation>>,
    wake: &mpsc::SyncSender<()>,
    shared: &Shared,
    stop: &AtomicBool,
) {
    // One OpenCV thread: the control thread has the other core.
    let _ = opencv::core::set_num_threads(1);
    let mut last_image_s = f64::NEG_INFINITY;
    let mut image_seq = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let frame = match camera.next_frame() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            // No frame within the timeout: the loop's feature timeout handles it.
            Err(SourceError::Frame { .. }) => continue,
            // The subscription itself failed: say so, and do not spin.
            Err(e) => {
                let c = &shared.context;
                error!(vehicle = c.vehicle(), mode = c.mode(), "camera: {e}");
                std::thread::sleep(Duration::from_millis(200));
                continue;
            }
        };
        let arrived_s = unix_now_s();
        shared.frames.fetch_add(1, Ordering::Relaxed);
        let (points, loss, reason_index) = match extractor.extract(&frame.image) {
            Ok(Extraction::Found(d)) => (Some(d.points_px), None, None),
            Ok(Extraction::Lost(reason)) => (
                None,
                Some(reason.as_str().to_string()),
                LossReason::ALL.iter().position(|r| *r == reason),
            ),
            Err(e) => (None, Some(format!("opencv: {e}")), Some(LossReason::ALL.len())),
        };
        if points.is_none() {
            shared.frames_lost.fetch_add(1, Ordering::Relaxed);
            if let Some(i) = reason_index {
                shared.frames_lost_by[i].fetch_add(1, Ordering::Relaxed);
            }
        }
        if let Ok(mut g) = latest.lock() {
            *g = Some(Observation {
                obs: PointObservation {
                    capture_time_s: frame.capture_time_s,
                    points_px: points,
                },
                arrived_s,
            });
        }
        // Full: a wake-up is already pending.
        let _ = wake.try_send(());
        let _ = features.put(&FeaturesTelemetry {
            capture_time_s: frame.capture_time_s,
            points_px: points.map(|p| p.map(|v| [v.x, v.y])),
            desired_px: None,
            loss,
        });
        if arrived_s - last_image_s >= image_every_s {
            last_image_s = arrived_s;
            let header = FrameHeader {
                width_px: frame.image.width_px(),
                height_px: frame.image.height_px(),
                seq: image_seq,
                stamp_s: arrived_s,
                capture_time_s: frame.capture_time_s,
            };
            image_seq += 1;
            let _ = image.put_bytes(header.encode(frame.image.pixels()));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The status line's loss reasons: most frequent first, OpenCV's own failures last in
    /// the table but counted like the others, nothing for reasons that did not occur.
    #[test]
    fn loss_reasons_are_counted_by_name() {
        let shared = Shared::new(Arc::new(LogContext::new("v1")), 30.0);
        assert_eq!(shared.loss_reasons(), "");
        let at = |r: LossReason| LossReason::ALL.iter().position(|x| *x == r).expect("listed");
        shared.frames_lost_by[at(LossReason::AtBorder)].fetch_add(1, Ordering::Relaxed);
        shared.frames_lost_by[at(LossReason::TooFew)].fetch_add(3, Ordering::Relaxed);
        shared.frames_lost_by[LossReason::ALL.len()].fetch_add(2, Ordering::Relaxed);
        assert_eq!(shared.loss_reasons(), "too_few 3, opencv_error 2, at_border 1");
    }
}
