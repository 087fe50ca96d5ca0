//! The agent's devices behind traits: what a real driver implements, and the simulated
//! implementations that talk to `aerotouch-sim serve` over Zenoh. The camera is a
//! [`FrameSource`] like the V4L2 camera; the flight controller is MAVLink over UDP for
//! real and for the simulator alike ([`super::mavlink_udp`]).

use super::context::LogContext;
use aerotouch_link::tracing::warn;
use aerotouch_link::zenoh::handlers::RingChannelHandler;
use aerotouch_link::zenoh::sample::Sample;
use aerotouch_link::zenoh::Wait;
use aerotouch_link::{decode_sample, Outlet};
use aerotouch_model::image::GrayImage;
use aerotouch_proto::keys::Keys;
use aerotouch_proto::message::{ArmCommand, ArmState, ForceSample};
use aerotouch_proto::wire::FrameHeader;
use aerotouch_vision::source::{Frame, FrameSource, SourceError};
use anyhow::{anyhow, Result};
use nalgebra::Vector2;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A value with the time it was measured (the shared clock, s).
pub use aerotouch_control::agent_core::Stamped;

/// The wrist force sensor.
pub trait ForceSensor: Send {
    /// The newest sample, if there has been one.
    fn latest(&mut self) -> Option<Stamped<f64>>;
}

/// The arm's two servos.
pub trait Servos: Send {
    /// The newest joint reading (θ1 roll, θ2 pitch), rad.
    fn joints(&mut self) -> Option<Stamped<Vector2<f64>>>;
    /// Sends joint targets, rad.
    fn command(&mut self, target_rad: &Vector2<f64>) -> Result<()>;
}

/// The vehicle's devices as the agent uses them, each behind the trait a real driver
/// implements (a V4L2 camera is `aerotouch_vision::source::V4l2Camera`).
pub struct Devices {
    pub camera: Box<dyn FrameSource + Send>,
    pub force: Box<dyn ForceSensor>,
    pub servos: Box<dyn Servos>,
}

impl std::fmt::Debug for Devices {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Devices")
            .field("camera", &self.camera.describe())
            .finish_non_exhaustive()
    }
}

/// Opens the devices once the agent's Zenoh session is up (the simulator's talk over it);
/// what they send that cannot be used is counted in `rejects`.
pub trait DeviceSet {
    fn open(&self, session: &aerotouch_link::zenoh::Session, keys: &Keys, rejects: &Arc<Rejects>) -> Result<Devices>;
}

/// The simulated vehicle's devices over Zenoh (`aerotouch-sim serve`): camera frames,
/// force samples, the arm's state and commands.
#[derive(Debug, Clone, Copy, Default)]
pub struct SimDevices {
    /// How long the camera waits for a frame before it reports none.
    pub frame_timeout: Duration,
}

impl SimDevices {
    pub fn new() -> Self {
        SimDevices {
            frame_timeout: Duration::from_millis(250),
        }
    }
}

impl DeviceSet for SimDevices {
    fn open(&self, session: &aerotouch_link::zenoh::Session, keys: &Keys, rejects: &Arc<Rejects>) -> Result<Devices> {
        Ok(Devices {
            camera: Box::new(ZenohCamera::new(
                session,
                &keys.sim_camera(),
                self.frame_timeout,
                rejects,
            )?),
            force: Box::new(SimForceSensor::new(session, &keys.sim_force(), rejects)?),
            servos: Box::new(SimServos::new(
                session,
                &keys.sim_arm_state(),
                &keys.sim_arm_cmd(),
                rejects,
            )?),
        })
    }
}

/// Messages from a simulated device (or the ground) that could not be used: counted,
/// never applied.
#[derive(Debug)]
pub struct Rejects {
    n: AtomicU64,
    context: Arc<LogContext>,
}

impl Rejects {
    pub fn new(context: Arc<LogContext>) -> Self {
        Rejects {
            n: AtomicU64::new(0),
            context,
        }
    }

    pub fn count(&self) -> u64 {
        self.n.load(Ordering::Relaxed)
    }

    /// Counts one, and logs the first few in full, then every thousandth.
    pub fn add(&self, what: &str, e: &dyn std::fmt::Display) {
        let n = self.n.fetch_add(1, Ordering::Relaxed);
        if n < 5 || n % 1000 == 0 {
            let c = &self.context;
            warn!(vehicle = c.vehicle(), mode = c.mode(), what, count = n + 1, error = %e, "rejected {what} message #{}: {e}", n + 1);
        }
    }
}

type Slot<T> = Arc<Mutex<Option<T>>>;

fn subscribe_latest<T, F>(
    session: &aerotouch_link::zenoh::Session,
    key: &str,
    what: &'static str,
    rejects: &Arc<Rejects>,
    convert: F,
) -> Result<(Slot<T>, aerotouch_link::zenoh::pubsub::Subscriber<()>)>
where
    T: Send + 'static,
    F: Fn(&Sample) -> Result<T, String> + Send + Sync + 'static,
{
    let slot: Slot<T> = Arc::new(Mutex::new(None));
    let (s, r) = (slot.clone(), rejects.clone());
    let sub = session
        .declare_subscriber(key.to_string())
        .callback(move |sample| match convert(&sample) {
            Ok(v) => {
                if let Ok(mut g) = s.lock() {
                    *g = Some(v);
                }
            }
            Err(e) => r.add(what, &e),
        })
        .wait()
        .map_err(|e| anyhow!("subscribing to {key}: {e}"))?;
    Ok((slot, sub))
}

fn take_latest<T: Copy>(slot: &Slot<T>) -> Option<T> {
    slot.lock().ok().and_then(|g| *g)
}

/// The simulator's force sensor (`sim/force`).
pub struct SimForceSensor {
    slot: Slot<Stamped<f64>>,
    _sub: aerotouch_link::zenoh::pubsub::Subscriber<()>,
}

impl std::fmt::Debug for SimForceSensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SimForceSensor")
    }
}

impl SimForceSensor {
    pub fn new(session: &aerotouch_link::zenoh::Session, key: &str, rejects: &Arc<Rejects>) -> Result<Self> {
        let (slot, sub) = subscribe_latest(session, key, "force sample", rejects, |sample| {
            let env = decode_sample::<ForceSample>(sample).map_err(|e| e.to_string())?;
            let b = env.body;
            if !(b.time_s.is_finite() && b.force_n.is_finite()) {
                return Err(format!("non-finite force sample {b:?}"));
            }
            Ok(Stamped {
                time_s: b.time_s,
                value: b.force_n,
            })
        })?;
        Ok(SimForceSensor { slot, _sub: sub })
    }
}

impl ForceSensor for SimForceSensor {
    fn latest(&mut self) -> Option<Stamped<f64>> {
        take_latest(&self.slot)
    }
}

/// The simulator's servos (`sim/arm/state` in, `sim/arm/cmd` out).
pub struct SimServos {
    slot: Slot<Stamped<Vector2<f64>>>,
    _sub: aerotouch_link::zenoh::pubsub::Subscriber<()>,
    out: Outlet,
}

impl std::fmt::Debug for SimServos {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SimServos")
    }
}

impl SimServos {
    pub fn new(
        session: &aerotouch_link::zenoh::Session,
        state_key: &str,
        cmd_key: &str,
        rejects: &Arc<Rejects>,
    ) -> Result<Self> {
        let (slot, sub) = subscribe_latest(session, state_key, "arm state", rejects, |sample| {
            let b = decode_sample::<ArmState>(sample).map_err(|e| e.to_string())?.body;
            if !(b.time_s.is_finite() && b.joints_rad.iter().all(|v| v.is_finite())) {
                return Err(format!("non-finite arm state {b:?}"));
            }
            Ok(Stamped {
                time_s: b.time_s,
                value: Vector2::from(b.joints_rad),
            })
        })?;
        Ok(SimServos {
            slot,
            _sub: sub,
            out: Outlet::new(session, cmd_key, "onboard", true)?,
        })
    }
}

impl Servos for SimServos {
    fn joints(&mut self) -> Option<Stamped<Vector2<f64>>> {
        take_latest(&self.slot)
    }

    fn command(&mut self, target_rad: &Vector2<f64>) -> Result<()> {
        self.out.put(&ArmCommand {
            joints_rad: [target_rad.x, target_rad.y],
        })
    }
}

/// The simulator's camera (`sim/camera`, binary frames) as a frame source. Keeps only the
/// newest frames (a slow reader drops, never queues, old ones).
pub struct ZenohCamera {
    sub: aerotouch_link::zenoh::pubsub::Subscriber<RingChannelHandler<Sample>>,
    key: String,
    timeout: Duration,
    rejects: Arc<Rejects>,
    /// Frames received and decoded.
    pub received: u64,
}

impl std::fmt::Debug for ZenohCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohCamera")
            .field("key", &self.key)
            .finish_non_exhaustive()
    }
}

impl ZenohCamera {
    /// `timeout`: how long [`FrameSource::next_frame`] waits before it reports no frame
    /// (as an error the caller may treat as "nothing yet").
    pub fn new(
        session: &aerotouch_link::zenoh::Session,
        key: &str,
        timeout: Duration,
        rejects: &Arc<Rejects>,
    ) -> Result<Self> {
        let sub = session
            .declare_subscriber(key.to_string())
            .with(aerotouch_link::zenoh::handlers::RingChannel::new(2))
            .wait()
            .map_err(|e| anyhow!("subscribing to {key}: {e}"))?;
        Ok(ZenohCamera {
            sub,
            key: key.to_string(),
            timeout,
            rejects: rejects.clone(),
            received: 0,
        })
    }
}

impl FrameSource for ZenohCamera {
    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        loop {
            let sample = match self.sub.recv_timeout(self.timeout) {
                Ok(Some(s)) => s,
                Ok(None) => {
                    return Err(SourceError::Frame {
                        label: self.key.clone(),
                        message: format!("no frame for {:.1} s", self.timeout.as_secs_f64()),
                    })
                }
                Err(e) => return Err(SourceError::Open(format!("{}: {e}", self.key))),
            };
            let bytes = sample.payload().to_bytes();
            match FrameHeader::decode(&bytes) {
                Ok((h, pixels)) => {
                    self.received += 1;
                    let image = GrayImage::from_pixels(h.width_px, h.height_px, pixels.to_vec()).map_err(|e| {
                        SourceError::Frame {
                            label: self.key.clone(),
                            message: e.to_string(),
                        }
                    })?;
                    return Ok(Some(Frame {
                        capture_time_s: h.capture_time_s,
                        image,
                        label: format!("frame {}", h.seq),
                    }));
                }
                // A bad frame is counted and skipped; the next one may be good.
                Err(e) => self.rejects.add("camera frame", &e),
            }
        }
    }

    fn describe(&self) -> String {
        format!("zenoh {}", self.key)
    }
}
