//! `aerotouch-sim serve`: the simulated vehicle in real time, as its own process, for the
//! agent to fly as it would fly the real one.
//!
//! - a flight controller on MAVLink 2 over UDP, the way PX4 SITL offers one to a companion
//!   computer: it answers the first address it hears from (another only once that one has
//!   been silent for 3 s), signs and verifies frames as PX4 does when given a key
//!   (`--mavlink-key`: unsigned, forged and replayed frames dropped and counted), streams HEARTBEAT (1 Hz), ATTITUDE and
//!   LOCAL_POSITION_NED (the state estimate, at configurable rates), takes
//!   SET_ATTITUDE_TARGET, arming and offboard mode (COMMAND_LONG, acknowledged). Until it is
//!   armed in offboard mode the airframe stays where it starts (on its stand), while the
//!   arm and every sensor run;
//! - over Zenoh: camera frames (`sim/camera`, binary), force samples (`sim/force`), the
//!   arm's joints (`sim/arm/state`) and its targets (`sim/arm/cmd`), ground truth for
//!   scoring (`sim/truth`), and fault injection (`sim/fault`).
//!
//! Physics runs in steps of the world's `physics_hz`, caught up to the wall clock between
//! network polls; every stamp is the shared Unix clock (`start + simulated time`).

use crate::scenario;
use crate::world::World;
use aerotouch_fc::{self as fc, FcIds, FcRequest};
use aerotouch_link::tracing::{error, info, warn};
use aerotouch_link::zenoh::Wait;
use aerotouch_link::{decode_sample, unix_now_s, LinkConfig, Outlet};
use aerotouch_proto::keys::{Keys, VehicleId};
use aerotouch_proto::message::{ArmCommand, ArmState, ForceSample, SimFault, SimTruth};
use aerotouch_proto::wire::FrameHeader;
use anyhow::{anyhow, bail, Context, Result};
use mavlink::dialects::common::MavMessage;
use nalgebra::Vector2;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// The world: a built-in scenario or a scenario file (its `world` table and seed).
    #[arg(long, default_value = "reproducibility-markers")]
    pub scenario: String,
    /// Which of the scenario's runs (its label; default the first).
    #[arg(long)]
    pub run: Option<String>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// The vehicle's name (keys under aerotouch/<vehicle>/).
    #[arg(long, default_value = "demo")]
    pub vehicle: String,
    /// The Zenoh router to connect to (the agent's, on the vehicle): HOST:PORT takes tls/
    /// with --keys, tcp/ without; or give tls/… or tcp/….
    #[arg(long, default_value = "127.0.0.1:7448")]
    pub connect: String,
    #[arg(long, default_value = "client")]
    pub role: aerotouch_link::Role,
    /// Zenoh security: the simulator presents the `sim-<vehicle>` certificate.
    #[command(flatten)]
    pub security: aerotouch_link::SecurityArgs,
    /// Where the flight controller listens for its companion computer (MAVLink 2, UDP).
    #[arg(long, default_value = "127.0.0.1:14580")]
    pub mavlink: SocketAddr,
    /// The MAVLink 2 signing key shared with the companion (64 hex digits, mode 0600), as
    /// PX4 holds one: every frame sent is signed, unsigned, forged and replayed ones are
    /// dropped and counted.
    #[arg(long, value_name = "FILE")]
    pub mavlink_key: Option<std::path::PathBuf>,
    /// The flight controller's link id in its signatures.
    #[arg(long, default_value_t = 0)]
    pub mavlink_link_id: u8,
    /// ATTITUDE rate, Hz.
    #[arg(long, default_value_t = 200.0)]
    pub attitude_hz: f64,
    /// LOCAL_POSITION_NED rate, Hz.
    #[arg(long, default_value_t = 200.0)]
    pub position_hz: f64,
    /// `sim/truth` rate, Hz (for scoring: every telemetry row at 25 Hz finds a truth
    /// sample within 10 ms).
    #[arg(long, default_value_t = 50.0)]
    pub truth_hz: f64,
    /// Seconds between status lines on stderr (0: none).
    #[arg(long, default_value_t = 5.0)]
    pub status_every: f64,
    /// Stop when standard input closes (how `aerotouch-ground demo` stops its children).
    #[arg(long)]
    pub exit_on_stdin_close: bool,
}

/// The flight controller's state as the companion sees it.
#[derive(Debug, Default)]
struct FcSide {
    peer: Option<SocketAddr>,
    armed: bool,
    offboard: bool,
    last_setpoint: Option<Instant>,
    sequence: u8,
    setpoints: u64,
    rejected: u64,
    /// When the companion last sent a frame we took.
    last_heard: Option<Instant>,
    /// Dropped: what the framing refused (on a signed link: unsigned and forged frames),
    /// and frames from an address other than the companion's while it talks.
    refused: fc::Refused,
    other_address: u64,
    /// Frames from its own system and component: its own, sent back.
    reflected: u64,
}

/// How long the companion must have been silent before another address takes its place
/// (an agent restarted on a new port); a live companion is never displaced.
const COMPANION_SILENT_S: f64 = 3.0;

pub fn serve_command(args: &ServeArgs) -> Result<i32> {
    let set = scenario::load(&args.scenario, args.seed)?;
    let spec = match &args.run {
        Some(label) => set
            .runs
            .iter()
            .find(|r| &r.label == label)
            .with_context(|| format!("scenario {} has no run `{label}`", set.name))?,
        None => set.runs.first().context("the scenario has no runs")?,
    };
    let world_cfg = spec.scenario.world.clone();
    if world_cfg.camera.mode != crate::config::CameraMode::Pixels {
        bail!("serve renders camera frames: the scenario's world.camera.mode must be \"pixels\"");
    }
    let every = |name: &str, rate: f64| -> Result<u64> {
        if !(rate.is_finite() && rate > 0.0 && rate <= world_cfg.physics_hz) {
            bail!("--{name} {rate}: must be in (0, physics_hz = {}]", world_cfg.physics_hz);
        }
        Ok(((world_cfg.physics_hz / rate).round() as u64).max(1))
    };
    let attitude_every = every("attitude-hz", args.attitude_hz)?;
    let position_every = every("position-hz", args.position_hz)?;
    let truth_every = every("truth-hz", args.truth_hz)?;
    let heartbeat_every = every("heartbeat", 1.0)?;
    let mut world = World::new(world_cfg, spec.seed)?;
    // Drawing a frame inline would hold the physics ≈ 12 ms behind the wall clock.
    world.render_frames_on_a_thread()?;
    opencv::core::set_num_threads(1)?;

    let keys = Keys::new(VehicleId::new(&args.vehicle)?);
    let mut link = LinkConfig::client(&args.security.endpoint(&args.connect));
    link.role = args.role;
    link.security = args
        .security
        .security(aerotouch_link::Principal::Sim(keys.vehicle().clone()), None)?;
    let session = link.open()?;
    let stop = aerotouch_link::stop_on_signal()?;
    if args.exit_on_stdin_close {
        aerotouch_link::stop_when_stdin_closes(stop.clone())?;
    }
    let camera_out = Outlet::new(&session, &keys.sim_camera(), "sim", false)?;
    let mut force_out = Outlet::new(&session, &keys.sim_force(), "sim", true)?;
    let mut arm_out = Outlet::new(&session, &keys.sim_arm_state(), "sim", true)?;
    let mut truth_out = Outlet::new(&session, &keys.sim_truth(), "sim", false)?;
    let arm_cmd: Arc<Mutex<Option<Vector2<f64>>>> = Arc::new(Mutex::new(None));
    let faults: Arc<Mutex<SimFault>> = Arc::new(Mutex::new(SimFault::default()));
    let rejected_zenoh = Arc::new(AtomicU64::new(0));
    let _arm_sub = {
        let (slot, rejected) = (arm_cmd.clone(), rejected_zenoh.clone());
        session
            .declare_subscriber(keys.sim_arm_cmd())
            .callback(move |s| match decode_sample::<ArmCommand>(&s) {
                Ok(env) if env.body.joints_rad.iter().all(|v| v.is_finite()) => {
                    if let Ok(mut g) = slot.lock() {
                        *g = Some(Vector2::from(env.body.joints_rad));
                    }
                }
                _ => {
                    rejected.fetch_add(1, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| anyhow!(e))?
    };
    let _fault_sub = {
        let (slot, rejected, vehicle) = (faults.clone(), rejected_zenoh.clone(), args.vehicle.clone());
        session
            .declare_subscriber(keys.sim_fault())
            .callback(move |s| match decode_sample::<SimFault>(&s) {
                Ok(env) => {
                    if let Ok(mut g) = slot.lock() {
                        let f = env.body;
                        g.fc_silent = f.fc_silent.or(g.fc_silent);
                        g.camera_off = f.camera_off.or(g.camera_off);
                        warn!(vehicle = %vehicle, fault = ?f, "fault injected: {f:?}");
                    }
                }
                Err(e) => {
                    rejected.fetch_add(1, Ordering::Relaxed);
                    warn!(vehicle = %vehicle, error = %e, "rejected sim/fault message: {e}");
                }
            })
            .wait()
            .map_err(|e| anyhow!(e))?
    };

    let socket = UdpSocket::bind(args.mavlink).with_context(|| format!("binding the MAVLink port {}", args.mavlink))?;
    socket.set_nonblocking(true)?;
    // The flight controller is system 1, component 1 (PX4); it talks to component 191.
    let fc_ids = FcIds {
        system: 1,
        component: 1,
        target_system: 1,
        target_component: 1,
    };
    let framing = match &args.mavlink_key {
        Some(path) => fc::Framing::signed(
            &fc::SigningKey::load(path).map_err(|e| anyhow!(e))?,
            args.mavlink_link_id,
        ),
        None => {
            warn!(vehicle = %args.vehicle, "MAVLink unsigned (no --mavlink-key): any sender's frames are taken");
            fc::Framing::unsigned()
        }
    };
    let mut side = FcSide::default();
    let on_stand = world.truth().body;
    let mut flying = false;
    let mut wreck: Option<crate::vehicle::RigidBodyState> = None;
    let started = Instant::now();
    let epoch = unix_now_s();
    let mut last_status = Instant::now();
    let mut last_joints: Option<(f64, Vector2<f64>)> = None;
    let mut frame_seq = 0u64;
    let mut max_lag_s: f64 = 0.0;
    // Where the lag comes from: the longest catch-up pass and the longest sleep (a sleep
    // far over its 0.5 ms is this process waiting for a core).
    let mut max_pass_s: f64 = 0.0;
    let mut max_sleep_s: f64 = 0.0;
    // The camera hands its frames to the link from a thread of its own, as a camera
    // driver does: a frame's put measured up to 13–27 ms inside this loop (0.4–1.5 ms on
    // its own thread), holding the physics. At most two wait; a frame the link cannot
    // take (or a link thread gone) is dropped and counted.
    let longest_put_us = Arc::new(AtomicU64::new(0));
    let (frames_to_link, frames_in) = std::sync::mpsc::sync_channel::<Vec<u8>>(2);
    {
        let longest = longest_put_us.clone();
        std::thread::Builder::new().name("camera link".into()).spawn(move || {
            for bytes in frames_in {
                let started = Instant::now();
                let _ = camera_out.put_bytes(bytes);
                longest.fetch_max(started.elapsed().as_micros() as u64, Ordering::Relaxed);
            }
        })?;
    }
    let mut frames_dropped = 0u64;
    info!(
        vehicle = %args.vehicle,
        "serving {} (run {}, seed {}) as vehicle {}; flight controller on udp {}",
        set.name,
        spec.label,
        spec.seed,
        keys.vehicle(),
        args.mavlink
    );
    let mut buf = [0u8; 512];
    while !stop.load(Ordering::Relaxed) {
        let fault = faults.lock().map(|g| *g).unwrap_or_default();
        let silent = fault.fc_silent == Some(true);
        // MAVLink in.
        loop {
            let (n, from) = match socket.recv_from(&mut buf) {
                Ok(x) => x,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) => {
                    error!(vehicle = %args.vehicle, "MAVLink socket: {e}");
                    break;
                }
            };
            if silent {
                continue;
            }
            let (header, msg) = match framing.decode(&buf[..n]) {
                Ok(frame) => frame,
                Err(why) => {
                    side.rejected += 1;
                    if let Some(n) = side.refused.count(why) {
                        warn!(vehicle = %args.vehicle, from = %from, "MAVLink frame dropped: {} (#{n})", why.as_str());
                    }
                    continue;
                }
            };
            // Its own frames sent back (signed by itself, so they verify) are not a
            // companion: they neither pin an address nor keep one.
            if (header.system_id, header.component_id) == (u32::from(fc_ids.system), fc_ids.component) {
                side.rejected += 1;
                side.reflected += 1;
                if side.reflected <= 5 || side.reflected % 100 == 0 {
                    warn!(vehicle = %args.vehicle, from = %from, "MAVLink frame dropped: the flight controller's own, sent back (#{})", side.reflected);
                }
                continue;
            }
            // The first companion is kept while it talks.
            if side.peer != Some(from) {
                let silent_s = side.last_heard.map(|t| t.elapsed().as_secs_f64());
                if side.peer.is_some() && silent_s.is_some_and(|s| s < COMPANION_SILENT_S) {
                    side.rejected += 1;
                    side.other_address += 1;
                    if side.other_address <= 5 || side.other_address % 100 == 0 {
                        warn!(vehicle = %args.vehicle, from = %from, "MAVLink frame from {from} dropped: the companion is {} (#{})",
                            side.peer.map_or(String::new(), |p| p.to_string()), side.other_address);
                    }
                    continue;
                }
                match (side.peer, silent_s) {
                    (Some(old), Some(s)) => {
                        info!(vehicle = %args.vehicle, "companion computer at {from} (the one at {old} silent for {s:.1} s)")
                    }
                    _ => info!(vehicle = %args.vehicle, "companion computer at {from}"),
                }
                side.peer = Some(from);
            }
            side.last_heard = Some(Instant::now());
            let reply = match fc::request(&msg, &fc_ids) {
                None | Some(FcRequest::Other) | Some(FcRequest::Heartbeat) => None,
                Some(FcRequest::Setpoint(Some(sp))) => {
                    world.command_attitude(sp);
                    side.last_setpoint = Some(Instant::now());
                    side.setpoints += 1;
                    None
                }
                Some(FcRequest::Setpoint(None)) => {
                    side.rejected += 1;
                    None
                }
                Some(FcRequest::Arm(arm)) => {
                    side.armed = arm;
                    info!(vehicle = %args.vehicle, "{}", if arm { "armed" } else { "disarmed" });
                    Some(fc::command_ack(
                        mavlink::dialects::common::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                        true,
                    ))
                }
                Some(FcRequest::Offboard) => {
                    // As PX4: offboard only with setpoints streaming.
                    let streaming = side
                        .last_setpoint
                        .is_some_and(|t| t.elapsed() < Duration::from_millis(500));
                    if streaming && !side.offboard {
                        info!(vehicle = %args.vehicle, "offboard mode");
                    }
                    side.offboard |= streaming;
                    Some(fc::command_ack(
                        mavlink::dialects::common::MavCmd::MAV_CMD_DO_SET_MODE,
                        streaming,
                    ))
                }
                Some(FcRequest::UnsupportedCommand(c)) => Some(fc::command_ack(c, false)),
            };
            if let Some(r) = reply {
                send(&socket, &framing, &mut side, &fc_ids, &r);
            }
        }
        if let Some(j) = arm_cmd.lock().ok().and_then(|mut g| g.take()) {
            world.command_joints(j);
        }
        if !flying && side.armed && side.offboard {
            flying = true;
            info!(vehicle = %args.vehicle, "flying at {:.2} s", world.time_s());
        }
        // Physics up to the wall clock.
        let target = started.elapsed().as_secs_f64();
        max_lag_s = max_lag_s.max(target - world.time_s());
        let pass_started = Instant::now();
        while world.time_s() < target {
            world.sense();
            let k = world.step_index();
            let t = world.time_s();
            let stamp = epoch + t;
            let (force_due, _) = world.sampled_now();
            if force_due {
                let _ = force_out.put(&ForceSample {
                    time_s: stamp,
                    force_n: world.force_reading_n(),
                });
                let joints = world.joint_encoders_rad();
                let rates = last_joints.map_or(Vector2::zeros(), |(t0, j0)| (joints - j0) / (t - t0).max(1e-6));
                last_joints = Some((t, joints));
                let _ = arm_out.put(&ArmState {
                    time_s: stamp,
                    joints_rad: joints.into(),
                    rates_radps: rates.into(),
                });
            }
            if k % truth_every == 0 {
                let truth = world.truth();
                let _ = truth_out.put(&SimTruth {
                    time_s: stamp,
                    axial_force_n: truth.axial_force_n,
                    in_contact: truth.contact.normal_force_n > 0.0,
                    position_m: truth.body.position_m.into(),
                    penetration_m: truth.contact.penetration_m,
                });
            }
            if !silent && side.peer.is_some() {
                let ms = (t * 1e3) as u32;
                let est = world.estimate();
                if k % heartbeat_every == 0 {
                    let m = fc::autopilot_heartbeat(side.armed, side.offboard);
                    send(&socket, &framing, &mut side, &fc_ids, &m);
                }
                if k % attitude_every == 0 {
                    let m = fc::attitude_report(ms, &est.world_from_body, &est.body_rate_radps);
                    send(&socket, &framing, &mut side, &fc_ids, &m);
                }
                if k % position_every == 0 {
                    let m = fc::local_position_report(ms, &est.position_m, &est.velocity_mps);
                    send(&socket, &framing, &mut side, &fc_ids, &m);
                }
            }
            if let Some(frame) = world.take_frame() {
                if let crate::sensors::FrameContent::Image(image) = frame.content {
                    if fault.camera_off != Some(true) {
                        let header = FrameHeader {
                            width_px: image.width_px(),
                            height_px: image.height_px(),
                            seq: frame_seq,
                            stamp_s: unix_now_s(),
                            capture_time_s: epoch + frame.capture_time_s,
                        };
                        frame_seq += 1;
                        if frames_to_link.try_send(header.encode(image.pixels())).is_err() {
                            frames_dropped += 1;
                        }
                    }
                    world.recycle(image);
                }
            }
            world.step();
            if let (Some(c), None) = (world.crash(), wreck) {
                error!(
                    vehicle = %args.vehicle,
                    "crashed at {:.2} s: the {} struck the board at {:.2} m/s; the vehicle stays where it struck",
                    c.time_s,
                    c.part.label(),
                    c.impact_speed_mps
                );
                wreck = Some(crate::vehicle::RigidBodyState {
                    velocity_mps: nalgebra::Vector3::zeros(),
                    body_rate_radps: nalgebra::Vector3::zeros(),
                    ..world.truth().body
                });
            }
            match (wreck, flying) {
                // A crashed vehicle does not fly on (its propeller broke on the board).
                (Some(w), _) => world.hold_vehicle(&w),
                (None, false) => world.hold_vehicle(&on_stand),
                (None, true) => {}
            }
        }
        max_pass_s = max_pass_s.max(pass_started.elapsed().as_secs_f64());
        if args.status_every > 0.0 && last_status.elapsed().as_secs_f64() >= args.status_every {
            last_status = Instant::now();
            let truth = world.truth();
            info!(
                vehicle = %args.vehicle,
                "t {:.1} s | {} | setpoints {} | force {:.2} N | at ({:.3}, {:.3}, {:.3}) m, yaw {:.1}° | frames {} (dropped {}) | behind by up to {:.1} ms (longest pass {:.1} ms, sleep {:.1} ms; frame put {:.1} ms) | rejected {}{}",
                world.time_s(),
                match (side.peer.is_some(), flying) {
                    (false, _) => "no companion yet",
                    (true, false) => "on the stand",
                    (true, true) => "flying",
                },
                side.setpoints,
                truth.axial_force_n,
                truth.body.position_m.x,
                truth.body.position_m.y,
                truth.body.position_m.z,
                truth.body.world_from_body.euler_angles().2.to_degrees(),
                frame_seq,
                frames_dropped,
                max_lag_s * 1e3,
                max_pass_s * 1e3,
                max_sleep_s * 1e3,
                longest_put_us.swap(0, Ordering::Relaxed) as f64 * 1e-3,
                side.rejected + rejected_zenoh.load(Ordering::Relaxed),
                if side.refused.unsigned + side.refused.forged + side.other_address + side.reflected > 0 {
                    format!(
                        " (MAVLink: {} unsigned, {} forged, {} from another address, {} its own sent back)",
                        side.refused.unsigned, side.refused.forged, side.other_address, side.reflected
                    )
                } else {
                    String::new()
                },
            );
            max_lag_s = 0.0;
            max_pass_s = 0.0;
            max_sleep_s = 0.0;
        }
        let slept = Instant::now();
        std::thread::sleep(Duration::from_micros(500));
        max_sleep_s = max_sleep_s.max(slept.elapsed().as_secs_f64());
    }
    info!(vehicle = %args.vehicle, "stopped at {:.1} s", world.time_s());
    Ok(0)
}

fn send(socket: &UdpSocket, framing: &fc::Framing, side: &mut FcSide, ids: &FcIds, msg: &MavMessage) {
    let Some(peer) = side.peer else { return };
    let bytes = framing.encode(ids, side.sequence, msg);
    side.sequence = side.sequence.wrapping_add(1);
    // A full socket buffer drops a stream message, as a serial link would.
    let _ = socket.send_to(&bytes, peer);
}
