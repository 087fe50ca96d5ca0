//! The Haply Inverse3 behind [`HapticDevice`]: through Haply's `haply` crate, a client of
//! the Inverse Service (Haply's local service, a WebSocket on `ws://localhost:10001`).
//!
//! The service answers each message with one state frame, so the device loop's rate is
//! its rate: every `set_force` sends the force (`set_cursor_force`), and the next `read`
//! takes the state that answer brought. Nothing of the crate's types (its nalgebra 0.27
//! among them) leaves this module.
//!
//! - **Frame.** The service's application space, Haply's default basis: +x right, +y
//!   forward (away from the operator), +z up, metres, newtons. The mapping's default tool
//!   axis is +y: pushing the handle forward presses.
//! - **Buttons** are on the VerseGrip (the Inverse3 has none): on a wireless (or custom)
//!   grip, engage and E-STOP are the buttons [`Inverse3Options::engage`] and
//!   [`Inverse3Options::estop`] name; a wired grip's one button is engage, and it has no
//!   E-STOP (letting go of engage ends the task with a retreat). Without a grip there is
//!   no dead-man switch, and the device is refused.
//! - **Lost.** A send that fails (the service closed), the device gone from the service's
//!   list, a message unanswered for [`Inverse3Options::stale_s`]: the device is disconnected, and
//!   stays so (the loop ends the live input; the agent ramps f_d down). Its client is
//!   dropped at once (the crate's listener spins on a closed socket until it is).

use std::time::{Duration, Instant};

use aerotouch_haptic::{Buttons, DeviceError, DeviceLimits, HandleState, HapticDevice};
use anyhow::{anyhow, bail, Context, Result};
use haply::device_model as hm;
use nalgebra::Vector3;

/// A grip button, by the service's name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GripButton {
    A,
    B,
    C,
}

impl GripButton {
    fn of(self, b: &hm::Buttons) -> bool {
        match self {
            GripButton::A => b.a,
            GripButton::B => b.b,
            GripButton::C => b.c,
        }
    }
}

/// How to reach the device and read it.
#[derive(Debug, Clone, PartialEq)]
pub struct Inverse3Options {
    /// The service's WebSocket.
    pub url: String,
    /// The Inverse3 to drive (its `device_id`); None: the only one the service has.
    pub device_id: Option<String>,
    /// The wireless grip's engage (dead-man) and E-STOP buttons.
    pub engage: GripButton,
    pub estop: GripButton,
    /// The largest force rendered on the handle, N.
    pub max_force_n: f64,
    /// The device loop's rate, Hz (the service answers each message: this is its rate).
    pub rate_hz: f64,
    /// A message unanswered for this long: the device is lost, s.
    pub stale_s: f64,
    /// How long to wait for the service and the device's first state.
    pub connect_timeout: Duration,
}

impl Default for Inverse3Options {
    fn default() -> Self {
        Inverse3Options {
            url: "ws://localhost:10001".into(),
            device_id: None,
            engage: GripButton::A,
            estop: GripButton::B,
            max_force_n: 3.0,
            rate_hz: 1000.0,
            stale_s: 0.1,
            connect_timeout: Duration::from_secs(5),
        }
    }
}

/// Where the buttons come from.
#[derive(Debug, Clone, PartialEq)]
enum Grip {
    /// A wireless or custom VerseGrip, by id.
    Wireless(String),
    Custom(String),
    /// A wired VerseGrip: its button is engage.
    Wired(String),
}

/// A connected Inverse3.
pub struct Inverse3 {
    rt: tokio::runtime::Runtime,
    /// None once lost (dropping it stops the crate's listener).
    client: Option<haply::HaplyDevice>,
    device_id: String,
    grip: Grip,
    name: String,
    opts: Inverse3Options,
    /// The loop's clock: `HandleState::time_s` counts from here.
    epoch: Instant,
    /// When the oldest message still unanswered was sent (the service answers each one).
    unanswered: Option<Instant>,
    lost: Option<String>,
}

impl std::fmt::Debug for Inverse3 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Inverse3")
            .field("name", &self.name)
            .field("grip", &self.grip)
            .field("lost", &self.lost)
            .finish_non_exhaustive()
    }
}

fn err(e: Box<dyn std::error::Error + Send + Sync>) -> anyhow::Error {
    anyhow!(e)
}

impl Inverse3 {
    /// Connects to the service, finds the device and its grip, and checks that the device
    /// is ready (calibrated, powered, started).
    pub fn connect(opts: Inverse3Options) -> Result<Self> {
        anyhow::ensure!(
            opts.max_force_n.is_finite() && opts.max_force_n > 0.0,
            "the Inverse3's force limit {} N: must be > 0",
            opts.max_force_n
        );
        anyhow::ensure!(
            opts.rate_hz.is_finite() && (10.0..=4000.0).contains(&opts.rate_hz),
            "the Inverse3's rate {} Hz: must be 10…4000 Hz",
            opts.rate_hz
        );
        anyhow::ensure!(
            opts.engage != opts.estop,
            "engage and E-STOP must be different grip buttons"
        );
        // Its own runtime with one worker for the crate's listener; the device loop's
        // thread drives the sends (`block_on`).
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("inverse3")
            .enable_all()
            .build()
            .context("the Inverse3 client's runtime")?;
        let url = opts.url.clone();
        let http = url.replacen("ws://", "http://", 1).replacen("wss://", "https://", 1);
        let timeout = opts.connect_timeout;
        let mut client = rt
            .block_on(async { tokio::time::timeout(timeout, haply::HaplyDevice::new(&http, &url)).await })
            .map_err(|_| anyhow!("no answer from the Inverse Service at {url} within {:.0?}", timeout))?
            .map_err(err)
            .with_context(|| format!("the Inverse Service at {url} (is it running?)"))?;
        // Its first state: the inventory it sends on connect, or the answer to a request
        // for the full state.
        let data = rt
            .block_on(client.force_read_full_state(Some(timeout)))
            .map_err(err)
            .with_context(|| format!("the Inverse Service at {url} sent no state"))?;
        let device = pick_device(&data, opts.device_id.as_deref())?;
        let st = &device.status;
        if !(st.calibrated && st.power_supply && st.ready && st.started) {
            bail!(
                "the Inverse3 {} is not ready (calibrated {}, powered {}, ready {}, started {}): \
                 calibrate it and start it in Haply Hub",
                device.device_id,
                st.calibrated,
                st.power_supply,
                st.ready,
                st.started
            );
        }
        let grip = pick_grip(&data)?;
        let device_id = device.device_id.clone();
        let name = match &grip {
            Grip::Wireless(g) | Grip::Custom(g) => format!("inverse3 {device_id} (grip {g})"),
            Grip::Wired(g) => format!("inverse3 {device_id} (wired grip {g}, no E-STOP button)"),
        };
        Ok(Inverse3 {
            rt,
            client: Some(client),
            device_id,
            grip,
            name,
            opts,
            epoch: Instant::now(),
            unanswered: None,
            lost: None,
        })
    }

    fn lose(&mut self, why: String) -> DeviceError {
        // Dropping the client aborts its listener.
        self.client = None;
        self.lost.get_or_insert(why.clone());
        DeviceError::Disconnected(why)
    }
}

fn pick_device<'a>(data: &'a hm::ServiceData, id: Option<&str>) -> Result<&'a hm::Inverse3Device> {
    let ids: Vec<&str> = data.inverse3.iter().map(|d| d.device_id.as_str()).collect();
    match id {
        Some(id) => data
            .inverse3
            .iter()
            .find(|d| d.device_id == id)
            .ok_or_else(|| anyhow!("no Inverse3 {id} at the service (it has {ids:?})")),
        None => match data.inverse3.as_slice() {
            [one] => Ok(one),
            [] => bail!("the Inverse Service has no Inverse3 (is it plugged in and on?)"),
            _ => bail!("the Inverse Service has several Inverse3s ({ids:?}): name one with --inverse3-id"),
        },
    }
}

fn pick_grip(data: &hm::ServiceData) -> Result<Grip> {
    if let Some(g) = data.wireless_verse_grip.first() {
        return Ok(Grip::Wireless(g.device_id.clone()));
    }
    if let Some(g) = data.custom_verse_grip.first() {
        return Ok(Grip::Custom(g.device_id.clone()));
    }
    if let Some(g) = data.verse_grip.first() {
        return Ok(Grip::Wired(g.device_id.clone()));
    }
    bail!("the Inverse Service has no VerseGrip: its buttons are the engage (dead-man) switch and the E-STOP")
}

fn vector(v: &hm::Vec3D) -> Vector3<f64> {
    Vector3::new(f64::from(v.x), f64::from(v.y), f64::from(v.z))
}

/// The buttons in `data` for `grip`; None: the grip is gone.
fn buttons(data: &hm::ServiceData, grip: &Grip, opts: &Inverse3Options) -> Option<Buttons> {
    let from = |b: Option<hm::Buttons>| {
        let b = b.unwrap_or_default();
        Buttons {
            engage: opts.engage.of(&b),
            estop: opts.estop.of(&b),
        }
    };
    match grip {
        Grip::Wireless(id) => data
            .wireless_verse_grip
            .iter()
            .find(|g| &g.device_id == id)
            .map(|g| from(g.state.buttons)),
        Grip::Custom(id) => data
            .custom_verse_grip
            .iter()
            .find(|g| &g.device_id == id)
            .map(|g| from(g.state.buttons)),
        Grip::Wired(id) => data.verse_grip.iter().find(|g| &g.device_id == id).map(|g| Buttons {
            engage: g.state.button.unwrap_or(false),
            estop: false,
        }),
    }
}

impl HapticDevice for Inverse3 {
    fn name(&self) -> &str {
        &self.name
    }

    fn limits(&self) -> DeviceLimits {
        DeviceLimits {
            rate_hz: self.opts.rate_hz,
            max_force_n: self.opts.max_force_n,
            // The Inverse3's reach from its centre is larger; the mapping's 7.8 cm to the
            // limit fits this.
            workspace_half_m: Vector3::repeat(0.1),
            renders_force: true,
        }
    }

    fn read(&mut self) -> Result<HandleState, DeviceError> {
        if let Some(why) = &self.lost {
            return Err(DeviceError::Disconnected(why.clone()));
        }
        let Some(client) = &self.client else {
            return Err(self.lose("the client is gone".into()));
        };
        let (data, stamp) = self.rt.block_on(async {
            let s = client.state.lock().await;
            (s.data.clone(), s.timestamp)
        });
        // Stale: a message the service has not answered for longer than it may take (a
        // device idle between tasks is not stale; its state is the last answer's).
        if let Some(sent) = self.unanswered {
            if stamp >= sent {
                self.unanswered = None;
            } else if sent.elapsed().as_secs_f64() > self.opts.stale_s {
                let age = sent.elapsed().as_secs_f64();
                self.lose(format!("the Inverse Service has not answered for {age:.3} s"));
                return Err(DeviceError::Stale { age_s: age });
            }
        }
        let Some(dev) = data.inverse3.iter().find(|d| d.device_id == self.device_id) else {
            return Err(self.lose(format!("the Inverse3 {} left the service", self.device_id)));
        };
        let Some(b) = buttons(&data, &self.grip, &self.opts) else {
            return Err(self.lose("the VerseGrip left the service".into()));
        };
        if !(dev.status.ready && dev.status.power_supply) {
            return Err(self.lose(format!(
                "the Inverse3 {} is no longer ready (ready {}, powered {})",
                self.device_id, dev.status.ready, dev.status.power_supply
            )));
        }
        let (Some(p), Some(v)) = (dev.state.cursor_position, dev.state.cursor_velocity) else {
            return Err(DeviceError::Fault(
                "a state without the cursor's position and velocity".into(),
            ));
        };
        let (position_m, velocity_mps) = (vector(&p), vector(&v));
        if !(position_m.iter().chain(velocity_mps.iter()).all(|x| x.is_finite())) {
            return Err(DeviceError::Fault(
                "a cursor position or velocity that is not finite".into(),
            ));
        }
        Ok(HandleState {
            time_s: stamp.saturating_duration_since(self.epoch).as_secs_f64(),
            position_m,
            velocity_mps,
            buttons: b,
        })
    }

    fn set_force(&mut self, force_n: &Vector3<f64>) -> Result<(), DeviceError> {
        if let Some(why) = &self.lost {
            return Err(DeviceError::Disconnected(why.clone()));
        }
        let f = aerotouch_haptic::device::saturate(force_n, self.opts.max_force_n);
        let input = hm::ForceInput {
            device_id: self.device_id.clone(),
            forces: hm::Vec3D {
                x: f.x as f32,
                y: f.y as f32,
                z: f.z as f32,
            },
        };
        let Some(client) = &mut self.client else {
            return Err(self.lose("the client is gone".into()));
        };
        let at = Instant::now();
        let sent = self
            .rt
            .block_on(client.update_force(vec![input], Some(true), Some(true)));
        match sent {
            Ok(()) => {
                self.unanswered.get_or_insert(at);
                Ok(())
            }
            Err(e) => Err(self.lose(format!("the Inverse Service closed: {e}"))),
        }
    }
}

impl crate::haptic::Driver for Inverse3 {}

impl Drop for Inverse3 {
    fn drop(&mut self) {
        // Limp, then gone: the service idles a device whose commands stop.
        if let Some(client) = &mut self.client {
            let zero = hm::ForceInput {
                device_id: self.device_id.clone(),
                forces: hm::Vec3D::default(),
            };
            let _ = self.rt.block_on(async {
                tokio::time::timeout(
                    Duration::from_millis(100),
                    client.update_force(vec![zero], Some(true), Some(true)),
                )
                .await
            });
        }
        self.client = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use aerotouch_haptic::ButtonScript;
    use aerotouch_sim::haply_service::{Service, ServiceConfig};

    fn service(config: ServiceConfig) -> Service {
        Service::start("127.0.0.1:0".parse().expect("addr"), config).expect("the stand-in listens")
    }

    fn options(url: String) -> Inverse3Options {
        Inverse3Options {
            url,
            ..Inverse3Options::default()
        }
    }

    /// Reads and commands at about 1 kHz for `secs`, each read's handle given to `each`.
    fn drive(dev: &mut Inverse3, force: Vector3<f64>, secs: f64, mut each: impl FnMut(&HandleState)) {
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < secs {
            let h = dev.read().expect("a sample");
            each(&h);
            dev.set_force(&force).expect("the force is sent");
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn an_inverse3_reads_the_handle_and_its_grip_and_renders_the_force_through_the_service() {
        let svc = service(ServiceConfig {
            buttons: ButtonScript {
                engage_from_s: Some(0.2),
                estop_at_s: Some(0.6),
                ..Default::default()
            },
            ..ServiceConfig::default()
        });
        let origin = ServiceConfig::default().origin_m;
        let mut dev = Inverse3::connect(options(svc.url())).expect("connects");
        assert_eq!(dev.name(), "inverse3 049D (grip 1102)");
        assert_eq!(dev.limits().max_force_n, 3.0);
        // At rest, the handle where the device's cursor rests (the service's frame).
        let h = dev.read().expect("a sample");
        assert!((h.position_m - origin).norm() < 1e-6, "{:?}", h.position_m);
        assert_eq!(h.buttons, Buttons::default());
        // 1 N forward against a 200 N/m hand: the handle settles 5 mm forward.
        let (mut engaged, mut estops, mut last_t) = (false, 0, -1.0);
        let mut prev_estop = false;
        drive(&mut dev, Vector3::new(0.0, 1.0, 0.0), 1.0, |h| {
            assert!(h.time_s >= last_t, "time runs forward");
            last_t = h.time_s;
            engaged |= h.buttons.engage;
            estops += usize::from(h.buttons.estop && !prev_estop);
            prev_estop = h.buttons.estop;
        });
        let h = dev.read().expect("a sample");
        let moved = h.position_m - origin;
        assert!((moved.y - 0.005).abs() < 0.001, "moved {moved:?}");
        assert!(moved.x.abs() < 1e-6 && moved.z.abs() < 1e-6, "moved {moved:?}");
        assert!(h.velocity_mps.norm() < 0.01, "settled: {:?}", h.velocity_mps);
        assert!(engaged, "the grip's a is engage");
        assert_eq!(estops, 1, "the grip's b is E-STOP, pressed once");
        let s = svc.stats();
        assert_eq!(s.last_force_n, [0.0, 1.0, 0.0]);
        assert!(s.messages > 300, "about 1 kHz: {} messages in 1 s", s.messages);
        assert_eq!(s.malformed, 0);
        // More than the limit is rendered at the limit, its direction kept.
        drive(&mut dev, Vector3::new(0.0, 6.0, -8.0), 0.05, |_| {});
        let s = svc.stats();
        assert!((s.max_force_asked_n - 3.0).abs() < 1e-5, "{}", s.max_force_asked_n);
        assert!((s.last_force_n[1] / s.last_force_n[2] + 0.75).abs() < 1e-5);
        // Limp when dropped.
        drop(dev);
        assert_eq!(svc.stats().last_force_n, [0.0; 3]);
    }

    #[test]
    fn an_inverse3_whose_service_goes_away_is_lost_and_stays_lost() {
        let svc = service(ServiceConfig {
            die_after_s: Some(0.3),
            ..ServiceConfig::default()
        });
        let mut dev = Inverse3::connect(options(svc.url())).expect("connects");
        let t0 = Instant::now();
        let err = loop {
            let r = dev.read().and_then(|_| dev.set_force(&Vector3::zeros()));
            if let Err(e) = r {
                break e;
            }
            assert!(t0.elapsed() < Duration::from_secs(3), "the loss is seen");
            std::thread::sleep(Duration::from_millis(1));
        };
        let seen = t0.elapsed().as_secs_f64();
        // The service's clock starts at the connection, a little before t0.
        assert!((0.2..0.3 + 0.5).contains(&seen), "lost after {seen:.3} s: {err}");
        assert!(
            matches!(err, DeviceError::Disconnected(_) | DeviceError::Stale { .. }),
            "{err}"
        );
        // For good: no sample and no command once lost.
        assert!(matches!(dev.read(), Err(DeviceError::Disconnected(_))));
        assert!(matches!(
            dev.set_force(&Vector3::zeros()),
            Err(DeviceError::Disconnected(_))
        ));
    }

    #[test]
    fn an_inverse3_whose_service_stops_answering_is_stale_within_its_bound() {
        let svc = service(ServiceConfig {
            mute_after_s: Some(0.3),
            ..ServiceConfig::default()
        });
        let mut dev = Inverse3::connect(options(svc.url())).expect("connects");
        let t0 = Instant::now();
        let mut answered = 0.0_f64;
        let err = loop {
            match dev.read().and_then(|h| dev.set_force(&Vector3::zeros()).map(|()| h)) {
                Ok(h) => answered = answered.max(h.time_s),
                Err(e) => break e,
            }
            assert!(t0.elapsed() < Duration::from_secs(3), "the silence is seen");
            std::thread::sleep(Duration::from_millis(1));
        };
        let DeviceError::Stale { age_s } = err else {
            panic!("{err}");
        };
        // The bound, plus a tick or two of the loop.
        assert!((0.1..0.13).contains(&age_s), "stale after {age_s:.3} s");
        assert!(answered > 0.15, "answered until the service went mute: {answered:.3} s");
        assert!(matches!(dev.read(), Err(DeviceError::Disconnected(_))));
    }

    #[test]
    fn no_service_or_a_bad_option_is_a_clear_error() {
        // A port nothing listens on.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let t0 = Instant::now();
        let e = Inverse3::connect(options(format!("ws://127.0.0.1:{port}"))).expect_err("nothing there");
        assert!(
            format!("{e:#}").contains("the Inverse Service at ws://127.0.0.1:"),
            "{e:#}"
        );
        assert!(t0.elapsed() < Duration::from_secs(6));
        let svc = service(ServiceConfig::default());
        for (opts, says) in [
            (
                Inverse3Options {
                    device_id: Some("FFFF".into()),
                    ..options(svc.url())
                },
                "no Inverse3 FFFF at the service (it has [\"049D\"])",
            ),
            (
                Inverse3Options {
                    max_force_n: f64::NAN,
                    ..options(svc.url())
                },
                "force limit",
            ),
            (
                Inverse3Options {
                    estop: GripButton::A,
                    ..options(svc.url())
                },
                "different grip buttons",
            ),
        ] {
            let e = Inverse3::connect(opts).expect_err("refused");
            assert!(format!("{e:#}").contains(says), "{e:#}");
        }
    }
}
