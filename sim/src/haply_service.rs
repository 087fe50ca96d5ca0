//! A stand-in for Haply's Inverse Service (3.5), for the Inverse3 backend when no device is
//! here: one simulated Inverse3 with a wireless VerseGrip, the simulated operator's hand
//! on it ([`aerotouch_haptic::SimDevice`]), on a WebSocket.
//!
//! What it speaks is the documented protocol, as far as a client sees it:
//! - JSON in text frames on a plain WebSocket (any path);
//! - on connect, one inventory frame: every device's `config`, `state` and `status`;
//! - then exactly one state frame (`state` and `status`, no `config`) for every message
//!   received, `{}` included; with `config` again when the message asked for
//!   `session.force_render_full_state`;
//! - `inverse3[i].commands.set_cursor_force.vector` (N) is rendered until the next message;
//!   a message without it (or with `execute: false`) renders none (the device idles when
//!   its commands stop);
//! - positions in metres in the default basis (+x right, +y forward, +z up, from the
//!   device's base): the handle's simulated position plus [`ServiceConfig::origin_m`].
//!
//! The device's time runs on the wall clock from the first connection; each message steps
//! it to now. One client at a time (the service's own rule for a device); a frame it cannot
//! parse is counted and answered, as the service does.

use std::io;
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use aerotouch_haptic::{ButtonScript, HapticDevice, Intent, OperatorConfig, SimDevice, SimDeviceConfig};
use nalgebra::Vector3;
use serde_json::{json, Value};

/// The device and operator the stand-in simulates.
#[derive(Debug, Clone)]
pub struct ServiceConfig {
    pub device: SimDeviceConfig,
    pub operator: OperatorConfig,
    pub intent: Intent,
    pub buttons: ButtonScript,
    /// Where the workspace's centre is from the device's base, m (a real Inverse3's
    /// cursor rests away from its base).
    pub origin_m: Vector3<f64>,
    pub device_id: String,
    pub grip_id: String,
    /// The service closes the connection this long after the first one opened, s (a
    /// service that goes away).
    pub die_after_s: Option<f64>,
    /// The service stops answering (its socket open) this long after the first
    /// connection, s (a service that hangs).
    pub mute_after_s: Option<f64>,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            device: SimDeviceConfig::default(),
            operator: OperatorConfig::default(),
            intent: Intent::Hold { at_m: Vector3::zeros() },
            buttons: ButtonScript::default(),
            origin_m: Vector3::new(0.0, -0.12, 0.15),
            device_id: "049D".into(),
            grip_id: "1102".into(),
            die_after_s: None,
            mute_after_s: None,
        }
    }
}

/// What the stand-in saw.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ServiceStats {
    pub connections: u64,
    /// Text frames answered.
    pub messages: u64,
    /// Frames that were not JSON objects.
    pub malformed: u64,
    /// Messages that carried a force for the device.
    pub forces: u64,
    /// The last force rendered, N (in the service's frame).
    pub last_force_n: [f64; 3],
    /// The largest force magnitude asked for, N (before the device's limit).
    pub max_force_asked_n: f64,
    /// The device's time, s.
    pub device_time_s: f64,
}

/// A running stand-in.
#[derive(Debug)]
pub struct Service {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    stats: Arc<Mutex<ServiceStats>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Service {
    /// Listens on `bind` (port 0: any) and serves until dropped.
    pub fn start(bind: SocketAddr, config: ServiceConfig) -> io::Result<Service> {
        let listener = TcpListener::bind(bind)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let stop = Arc::new(AtomicBool::new(false));
        let stats = Arc::new(Mutex::new(ServiceStats::default()));
        let thread = {
            let (stop, stats) = (stop.clone(), stats.clone());
            std::thread::Builder::new()
                .name("haply-service".into())
                .spawn(move || serve(&listener, config, &stop, &stats))?
        };
        Ok(Service {
            addr,
            stop,
            stats,
            thread: Some(thread),
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The WebSocket URL a client connects to.
    pub fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }

    pub fn stats(&self) -> ServiceStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Whether it still serves (it stops at `die_after_s`).
    pub fn running(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct World {
    device: SimDevice,
    config: ServiceConfig,
    /// The wall-clock time of the device's t = 0 (the first connection).
    epoch: Option<Instant>,
}

impl World {
    fn step_to_now(&mut self) {
        let epoch = *self.epoch.get_or_insert_with(Instant::now);
        let dt = epoch.elapsed().as_secs_f64() - self.device.time_s();
        // A long gap (no client) is stepped at once: the hand and handle settle.
        self.device.step(dt);
    }

    fn frame(&mut self, full: bool) -> Value {
        let c = &self.config;
        let h = self.device.read().ok();
        let (p, v, b) = h.map_or((Vector3::zeros(), Vector3::zeros(), Default::default()), |h| {
            (h.position_m + c.origin_m, h.velocity_mps, h.buttons)
        });
        let vec3 = |v: Vector3<f64>| json!({"x": v.x, "y": v.y, "z": v.z});
        let mut inverse3 = json!({
            "device_id": c.device_id,
            "state": {
                "cursor_position": vec3(p),
                "cursor_velocity": vec3(v),
                "mode": "position",
                "control_domain": "cartesian",
                "control_mode": "force",
            },
            "status": {"calibrated": true, "in_use": true, "power_supply": true, "ready": true, "started": true},
        });
        let mut grip = json!({
            "device_id": c.grip_id,
            "state": {"buttons": {"a": b.engage, "b": b.estop, "c": false}, "hall": 0, "battery_level": 0.9},
            "status": {"connected": true, "awake": true, "ready": true},
        });
        if full {
            inverse3["config"] = json!({
                "type": "inverse3",
                "device_info": {"id": c.device_id, "major_version": 7, "minor_version": 1, "device_type": "inverse3",
                                "uuid": "00000000-aerotouch-stand-in"},
                "port": "stand-in",
                "extended_device_id": c.device_id,
                "extended_firmware_version": "stand-in",
                "gravity_compensation": {"enabled": true, "scaling_factor": 0.75},
                "handedness": "right",
                "torque_scaling": {"enabled": true},
                "basis": {"permutation": "XYZ"},
            });
            grip["config"] = json!({
                "type": "wireless_verse_grip", "port": "stand-in",
                "major_version": 1, "minor_version": 0, "hardware_version": 1,
            });
        }
        json!({"session_id": 1, "inverse3": [inverse3], "wireless_verse_grip": [grip]})
    }

    /// Applies one client message; returns whether it carried a force and asked for the
    /// full state.
    fn apply(&mut self, msg: &Value, stats: &mut ServiceStats) -> bool {
        let full = msg.pointer("/session/force_render_full_state").is_some();
        let cmd = msg.get("inverse3").and_then(Value::as_array).and_then(|devs| {
            devs.iter()
                .find(|d| d.get("device_id").and_then(Value::as_str) == Some(self.config.device_id.as_str()))
                .and_then(|d| d.pointer("/commands/set_cursor_force"))
        });
        let force = cmd
            .filter(|c| c.get("execute").and_then(Value::as_bool) != Some(false))
            .and_then(|c| c.get("vector"))
            .and_then(|v| {
                let axis = |k: &str| v.get(k).and_then(Value::as_f64);
                Some(Vector3::new(axis("x")?, axis("y")?, axis("z")?))
            });
        if let Some(f) = force {
            stats.forces += 1;
            stats.max_force_asked_n = stats.max_force_asked_n.max(f.norm());
        }
        let f = force.unwrap_or_else(Vector3::zeros);
        let _ = self.device.set_force(&f);
        stats.last_force_n = [f.x, f.y, f.z];
        full
    }
}

fn serve(listener: &TcpListener, config: ServiceConfig, stop: &AtomicBool, stats: &Mutex<ServiceStats>) {
    let mut world = World {
        device: SimDevice::new(config.device, config.operator, config.intent.clone(), config.buttons),
        config,
        epoch: None,
    };
    while !stop.load(Ordering::Relaxed) && !dead(&world) {
        match listener.accept() {
            Ok((stream, _)) => {
                if let Ok(mut s) = stats.lock() {
                    s.connections += 1;
                }
                // A client that fails the handshake or drops is simply gone.
                let _ = session(stream, &mut world, stop, stats);
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(5)),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

fn dead(world: &World) -> bool {
    past(world, world.config.die_after_s)
}

fn past(world: &World, after_s: Option<f64>) -> bool {
    match (after_s, world.epoch) {
        (Some(after), Some(epoch)) => epoch.elapsed().as_secs_f64() >= after,
        _ => false,
    }
}

fn session(
    stream: TcpStream,
    world: &mut World,
    stop: &AtomicBool,
    stats: &Mutex<ServiceStats>,
) -> Result<(), tungstenite::Error> {
    stream.set_nonblocking(false)?;
    stream.set_nodelay(true)?;
    // Reads wake up to see a stop or the service's death.
    stream.set_read_timeout(Some(Duration::from_millis(20)))?;
    let mut ws = tungstenite::accept(stream).map_err(|e| match e {
        tungstenite::HandshakeError::Failure(e) => e,
        tungstenite::HandshakeError::Interrupted(_) => tungstenite::Error::ConnectionClosed,
    })?;
    world.step_to_now();
    let inventory = world.frame(true);
    ws.send(tungstenite::Message::text(inventory.to_string()))?;
    loop {
        if stop.load(Ordering::Relaxed) || dead(world) {
            // Gone, as a service that quits is: the socket closes under the client.
            return Ok(());
        }
        let msg = match ws.read() {
            Ok(m) => m,
            Err(tungstenite::Error::Io(e))
                if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) =>
            {
                continue
            }
            Err(e) => return Err(e),
        };
        let text = match msg {
            tungstenite::Message::Text(t) => t,
            tungstenite::Message::Close(_) => return Ok(()),
            _ => continue,
        };
        if past(world, world.config.mute_after_s) {
            continue;
        }
        let mut s = *stats.lock().unwrap_or_else(|e| e.into_inner());
        world.step_to_now();
        let full = match serde_json::from_str::<Value>(text.as_str()) {
            Ok(v) if v.is_object() => world.apply(&v, &mut s),
            _ => {
                s.malformed += 1;
                false
            }
        };
        s.messages += 1;
        s.device_time_s = world.device.time_s();
        *stats.lock().unwrap_or_else(|e| e.into_inner()) = s;
        let frame = world.frame(full);
        ws.send(tungstenite::Message::text(frame.to_string()))?;
    }
}
