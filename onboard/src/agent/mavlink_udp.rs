//! The flight-controller link: MAVLink 2 over UDP, as a companion computer talks to PX4
//! (or to `aerotouch-sim serve`). We send first (PX4's `udpin` end answers the address it
//! hears from): HEARTBEAT at 1 Hz and SET_ATTITUDE_TARGET every control tick. Offboard mode
//! and arming (COMMAND_LONG, once a second until its heartbeat says so, and only once
//! setpoints have streamed for a second, as PX4 requires) are asked for only while the
//! agent is told to ([`FlightController::request_flight`]: an operator's flight command
//! waiting), never on its own: a pilot who switches out of offboard or disarms is not
//! overridden. A reader thread turns what comes back from the flight controller (its
//! address, system and component only) into the latest attitude, position and heartbeat.
//!
//! With a signing key ([`fc::Framing::signed`]) every frame we send is signed, and a frame
//! that comes back unsigned, signed with another key or replayed is dropped and counted:
//! a forged HEARTBEAT cannot end a track.

use super::context::LogContext;
use aerotouch_control::fc_link::{FcMonitor, FcStatus};
use aerotouch_fc::{self as fc, FcIds, FcReading};
use aerotouch_link::tracing::warn;
use aerotouch_link::unix_now_s;
use aerotouch_model::AttitudeSetpoint;
use anyhow::{Context, Result};
use nalgebra::{UnitQuaternion, Vector3};
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// What the flight controller last told us, with arrival times (shared clock).
#[derive(Debug, Clone, Copy, Default)]
pub struct FcView {
    pub attitude: Option<(f64, UnitQuaternion<f64>, Vector3<f64>)>,
    pub position: Option<(f64, Vector3<f64>, Vector3<f64>)>,
    pub armed: bool,
    pub offboard: bool,
    pub last_heartbeat_s: Option<f64>,
    /// Frames that did not parse, came from another address, failed the signature check or
    /// carried non-finite values (counted, not applied).
    pub rejected: u64,
    /// Of those, the ones the framing refused (on a signed link: unsigned, and signed with
    /// another key or replayed).
    pub refused: fc::Refused,
    pub received: u64,
}

/// The flight controller as the agent uses it.
pub trait FlightController: Send {
    /// What it last reported.
    fn view(&self) -> FcView;
    fn status(&self, now_s: f64) -> FcStatus;
    /// One control tick's output; also keeps the heartbeat going and, while asked to, the
    /// offboard and arming requests.
    fn send_setpoint(&mut self, setpoint: &AttitudeSetpoint, now_s: f64) -> Result<()>;
    /// Whether to ask for offboard mode and arming.
    fn request_flight(&mut self, on: bool);
}

#[derive(Debug)]
pub struct MavlinkUdp {
    socket: UdpSocket,
    peer: SocketAddr,
    ids: FcIds,
    framing: Arc<fc::Framing>,
    shared: Arc<Mutex<FcView>>,
    stop: Arc<AtomicBool>,
    reader: Option<std::thread::JoinHandle<()>>,
    monitor_timeout_s: f64,
    started: Instant,
    sequence: u8,
    last_heartbeat_sent: Option<Instant>,
    last_request_sent: Option<Instant>,
    streaming_since: Option<Instant>,
    requesting: bool,
    /// Setpoints sent, and those not sent because they were not finite or in range.
    pub setpoints_sent: u64,
    pub setpoints_refused: u64,
}

impl MavlinkUdp {
    /// Binds `bind` (port 0: any) and talks to the flight controller at `peer`, framing
    /// (signing, verifying) with `framing`. The heartbeat timeout declares it lost.
    pub fn open(
        bind: SocketAddr,
        peer: SocketAddr,
        ids: FcIds,
        heartbeat_timeout_s: f64,
        framing: fc::Framing,
        context: Arc<LogContext>,
    ) -> Result<Self> {
        let socket = UdpSocket::bind(bind).with_context(|| format!("binding the MAVLink socket {bind}"))?;
        socket.set_read_timeout(Some(Duration::from_millis(100)))?;
        let shared = Arc::new(Mutex::new(FcView::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let framing = Arc::new(framing);
        let reader = {
            let socket = socket.try_clone()?;
            let (shared, stop, framing) = (shared.clone(), stop.clone(), framing.clone());
            let fc = (ids.target_system, ids.target_component);
            std::thread::Builder::new()
                .name("mavlink-rx".into())
                .spawn(move || read_loop(&socket, peer, fc, &framing, &context, &shared, &stop))?
        };
        Ok(MavlinkUdp {
            socket,
            peer,
            ids,
            framing,
            shared,
            stop,
            reader: Some(reader),
            monitor_timeout_s: heartbeat_timeout_s,
            started: Instant::now(),
            sequence: 0,
            last_heartbeat_sent: None,
            last_request_sent: None,
            streaming_since: None,
            requesting: false,
            setpoints_sent: 0,
            setpoints_refused: 0,
        })
    }

    fn send(&mut self, msg: &mavlink::dialects::common::MavMessage) -> Result<()> {
        let bytes = self.framing.encode(&self.ids, self.sequence, msg);
        self.sequence = self.sequence.wrapping_add(1);
        self.socket
            .send_to(&bytes, self.peer)
            .with_context(|| format!("sending to the flight controller at {}", self.peer))?;
        Ok(())
    }

    fn time_boot_ms(&self) -> u32 {
        self.started.elapsed().as_millis().min(u128::from(u32::MAX)) as u32
    }
}

/// The local address to bind when none is given: the one the kernel routes towards the
/// flight controller (127.0.0.1 for a local one), any port. Not every interface.
pub fn bind_towards(peer: SocketAddr) -> Result<SocketAddr> {
    let any: SocketAddr = if peer.is_ipv4() {
        ([0, 0, 0, 0], 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let probe = UdpSocket::bind(any).context("a socket to find the route to the flight controller")?;
    probe
        .connect(peer)
        .with_context(|| format!("no route to the flight controller at {peer}"))?;
    Ok(SocketAddr::new(probe.local_addr()?.ip(), 0))
}

fn read_loop(
    socket: &UdpSocket,
    peer: SocketAddr,
    fc: (u8, u8),
    framing: &fc::Framing,
    context: &LogContext,
    shared: &Mutex<FcView>,
    stop: &AtomicBool,
) {
    let mut buf = [0u8; 512];
    while !stop.load(Ordering::Relaxed) {
        let Ok((n, from)) = socket.recv_from(&mut buf) else {
            continue;
        };
        let now = unix_now_s();
        let Ok(mut v) = shared.lock() else { return };
        // Only the flight controller we talk to.
        if from != peer {
            v.rejected += 1;
            continue;
        }
        let (header, msg) = match framing.decode(&buf[..n]) {
            Ok(frame) => frame,
            Err(why) => {
                v.rejected += 1;
                if let Some(n) = v.refused.count(why) {
                    warn!(vehicle = context.vehicle(), mode = context.mode(), from = %from, count = n, "MAVLink frame from the flight controller's address dropped: {} (#{n})", why.as_str());
                }
                continue;
            }
        };
        // The flight controller itself, not a gimbal or a camera on the same system.
        if (header.system_id, header.component_id) != (u32::from(fc.0), fc.1) {
            continue;
        }
        v.received += 1;
        match fc::read(&msg) {
            FcReading::Heartbeat { armed, offboard } => {
                v.armed = armed;
                v.offboard = offboard;
                v.last_heartbeat_s = Some(now);
            }
            FcReading::Attitude {
                world_from_body,
                body_rate_radps,
                ..
            } => v.attitude = Some((now, world_from_body, body_rate_radps)),
            FcReading::LocalPosition {
                position_m,
                velocity_mps,
                ..
            } => v.position = Some((now, position_m, velocity_mps)),
            FcReading::Invalid => v.rejected += 1,
            FcReading::Other => {}
        }
    }
}

impl FlightController for MavlinkUdp {
    fn view(&self) -> FcView {
        self.shared.lock().map(|v| *v).unwrap_or_default()
    }

    fn status(&self, now_s: f64) -> FcStatus {
        let mut m = FcMonitor::new(self.monitor_timeout_s);
        if let Some(t) = self.view().last_heartbeat_s {
            m.heartbeat(t);
        }
        m.status(now_s)
    }

    fn send_setpoint(&mut self, setpoint: &AttitudeSetpoint, now_s: f64) -> Result<()> {
        let now = Instant::now();
        if self
            .last_heartbeat_sent
            .is_none_or(|t| now - t >= Duration::from_secs(1))
        {
            self.last_heartbeat_sent = Some(now);
            self.send(&fc::heartbeat())?;
        }
        match fc::attitude_target(setpoint, self.time_boot_ms(), &self.ids) {
            Some(msg) => {
                self.send(&msg)?;
                self.setpoints_sent += 1;
                self.streaming_since.get_or_insert(now);
            }
            None => self.setpoints_refused += 1,
        }
        // PX4 takes offboard only with setpoints already streaming; then arm.
        let v = self.view();
        let alive = matches!(self.status(now_s), FcStatus::Alive { .. });
        let streamed = self.streaming_since.is_some_and(|t| now - t >= Duration::from_secs(1));
        let due = self.last_request_sent.is_none_or(|t| now - t >= Duration::from_secs(1));
        if self.requesting && alive && streamed && due && !(v.offboard && v.armed) {
            self.last_request_sent = Some(now);
            if !v.offboard {
                self.send(&fc::offboard(&self.ids))?;
            } else {
                self.send(&fc::arm(&self.ids, true))?;
            }
        }
        Ok(())
    }

    fn request_flight(&mut self, on: bool) {
        self.requesting = on;
    }
}

impl Drop for MavlinkUdp {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_bind_is_the_interface_towards_the_flight_controller() {
        let local = bind_towards("127.0.0.1:14580".parse().expect("addr")).expect("a route");
        assert_eq!(local, "127.0.0.1:0".parse::<SocketAddr>().expect("addr"));
        let local6 = bind_towards("[::1]:14580".parse().expect("addr"));
        // Where the machine has IPv6 loopback, the same rule holds.
        if let Ok(a) = local6 {
            assert_eq!(a, "[::1]:0".parse::<SocketAddr>().expect("addr"));
        }
    }
}
