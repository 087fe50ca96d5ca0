//! A host's link, in user space: every Ethernet frame between the host's `eth0` and its
//! port on the lab's bridge passes through here, where it is delayed, jittered, dropped
//! or queued behind a bandwidth cap. This kernel has no netem; a relay of frames covers
//! UDP (the QUIC links), TCP and ARP alike, in both directions, with one seeded random
//! stream per direction.
//!
//! The scheduling ([`Direction::admit`]) is a pure function of the arrival time, the
//! frame's size and the impairment: the threads only read, wait and write.

use crate::sys;
use anyhow::{bail, Context, Result};
use std::fmt;
use std::fs::File;
use std::io::{Read, Write};
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// The most a bandwidth cap queues before it drops (tail drop), as a router's buffer
/// does: 200 ms at the capped rate.
pub const QUEUE_LIMIT_S: f64 = 0.2;

/// Frames in flight per direction at most (a bounded queue: beyond it a frame is dropped
/// and counted as capped): 4096 full frames, 6 MB, 2 s at 25 Mbit/s.
const IN_FLIGHT_FRAMES: usize = 4096;

/// What a host's link does to each frame, the same in both directions.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Impairment {
    /// Added to every frame, each way (a round trip through this link gets twice it).
    pub delay: Duration,
    /// Each frame's delay varies uniformly by ± this much; frames keep their order.
    pub jitter: Duration,
    /// The probability that a frame is dropped, each way (0 to 1).
    pub loss: f64,
    /// A bandwidth cap, bits per second, each way; frames beyond [`QUEUE_LIMIT_S`] of
    /// queue are dropped.
    pub rate_bps: Option<u64>,
    /// The link is cut: every frame is dropped.
    pub down: bool,
}

impl Impairment {
    pub fn is_clean(&self) -> bool {
        *self == Impairment::default()
    }
}

impl FromStr for Impairment {
    type Err = anyhow::Error;

    /// `delay=25ms,jitter=5ms,loss=5%,rate=10mbit`, any of them in any order; `down`
    /// for a cut link; `clean` (or nothing) for none.
    fn from_str(s: &str) -> Result<Self> {
        let mut imp = Impairment::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            if part == "down" {
                imp.down = true;
                continue;
            }
            if part == "clean" {
                continue;
            }
            let Some((key, value)) = part.split_once('=') else {
                bail!("`{part}`: expected delay=…, jitter=…, loss=…, rate=…, down or clean");
            };
            match key {
                "delay" => imp.delay = parse_duration(value)?,
                "jitter" => imp.jitter = parse_duration(value)?,
                "loss" => imp.loss = parse_loss(value)?,
                "rate" => imp.rate_bps = Some(parse_rate(value)?),
                _ => bail!("`{key}`: unknown impairment (delay, jitter, loss, rate, down)"),
            }
        }
        if imp.jitter > imp.delay {
            bail!(
                "jitter {:?} is more than the delay {:?}: a frame cannot leave before it came",
                imp.jitter,
                imp.delay
            );
        }
        Ok(imp)
    }
}

impl fmt::Display for Impairment {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        if self.down {
            parts.push("down".to_string());
        }
        if !self.delay.is_zero() {
            parts.push(format!("delay={}ms", self.delay.as_secs_f64() * 1e3));
        }
        if !self.jitter.is_zero() {
            parts.push(format!("jitter={}ms", self.jitter.as_secs_f64() * 1e3));
        }
        if self.loss > 0.0 {
            parts.push(format!("loss={}%", self.loss * 100.0));
        }
        if let Some(r) = self.rate_bps {
            parts.push(format!("rate={}kbit", r as f64 / 1e3));
        }
        if parts.is_empty() {
            parts.push("clean".to_string());
        }
        write!(f, "{}", parts.join(","))
    }
}

fn parse_duration(v: &str) -> Result<Duration> {
    let (num, scale) = if let Some(n) = v.strip_suffix("ms") {
        (n, 1e-3)
    } else if let Some(n) = v.strip_suffix("us") {
        (n, 1e-6)
    } else if let Some(n) = v.strip_suffix('s') {
        (n, 1.0)
    } else {
        bail!("`{v}`: a duration needs its unit (ms, us or s)");
    };
    let x: f64 = num.parse().with_context(|| format!("`{v}`: not a number"))?;
    if !(0.0..=10.0).contains(&(x * scale)) {
        bail!("`{v}`: a delay from 0 to 10 s");
    }
    Ok(Duration::from_secs_f64(x * scale))
}

fn parse_loss(v: &str) -> Result<f64> {
    let x: f64 = match v.strip_suffix('%') {
        Some(n) => n.parse::<f64>().with_context(|| format!("`{v}`: not a number"))? / 100.0,
        None => v.parse().with_context(|| format!("`{v}`: not a number"))?,
    };
    if !(0.0..=1.0).contains(&x) {
        bail!("`{v}`: a loss from 0 to 100 %");
    }
    Ok(x)
}

fn parse_rate(v: &str) -> Result<u64> {
    let lower = v.to_ascii_lowercase();
    let (num, scale) = if let Some(n) = lower.strip_suffix("mbit") {
        (n.to_string(), 1e6)
    } else if let Some(n) = lower.strip_suffix("kbit") {
        (n.to_string(), 1e3)
    } else if let Some(n) = lower.strip_suffix("bit") {
        (n.to_string(), 1.0)
    } else {
        bail!("`{v}`: a rate needs its unit (kbit or mbit, per second)");
    };
    let x: f64 = num.parse().with_context(|| format!("`{v}`: not a number"))?;
    let bps = x * scale;
    if !(8e3..=1e10).contains(&bps) {
        bail!("`{v}`: a rate from 8 kbit to 10000 mbit");
    }
    Ok(bps.round() as u64)
}

/// SplitMix64: one seeded stream per direction, so a lab's drops repeat with its seed
/// (given the same frames in the same order).
#[derive(Debug, Clone)]
struct SplitMix(u64);

impl SplitMix {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// What becomes of one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fate {
    /// Dropped at random (the loss), or the link is cut.
    Lost,
    /// Dropped by the bandwidth cap's full queue.
    Capped,
    /// Sent on at this time (seconds on the direction's clock).
    Release(f64),
}

/// One direction of a link: its random stream and its queue's state.
#[derive(Debug, Clone)]
pub struct Direction {
    rng: SplitMix,
    /// When the capped sender is free again.
    tx_free_s: f64,
    /// The last frame's release: no frame overtakes another.
    last_release_s: f64,
}

impl Direction {
    pub fn new(seed: u64) -> Self {
        Direction {
            rng: SplitMix(seed),
            tx_free_s: f64::NEG_INFINITY,
            last_release_s: f64::NEG_INFINITY,
        }
    }

    /// The fate of a frame of `bytes` that arrives at `now_s`.
    pub fn admit(&mut self, now_s: f64, bytes: usize, imp: &Impairment) -> Fate {
        if imp.down {
            return Fate::Lost;
        }
        if imp.loss > 0.0 && self.rng.next_f64() < imp.loss {
            return Fate::Lost;
        }
        let mut sent_s = now_s;
        if let Some(rate) = imp.rate_bps {
            let start = self.tx_free_s.max(now_s);
            if start - now_s > QUEUE_LIMIT_S {
                return Fate::Capped;
            }
            self.tx_free_s = start + (bytes * 8) as f64 / rate as f64;
            sent_s = self.tx_free_s;
        }
        let jitter = imp.jitter.as_secs_f64() * (2.0 * self.rng.next_f64() - 1.0);
        let release = (sent_s + imp.delay.as_secs_f64() + jitter)
            .max(self.last_release_s)
            .max(now_s);
        self.last_release_s = release;
        Fate::Release(release)
    }
}

/// Frame counters of one direction.
#[derive(Debug, Default)]
pub struct Counters {
    pub frames: AtomicU64,
    pub bytes: AtomicU64,
    pub lost: AtomicU64,
    pub capped: AtomicU64,
    pub delivered: AtomicU64,
}

/// A snapshot of [`Counters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DirectionStats {
    pub frames: u64,
    pub bytes: u64,
    pub lost: u64,
    pub capped: u64,
    pub delivered: u64,
}

impl Counters {
    pub fn snapshot(&self) -> DirectionStats {
        DirectionStats {
            frames: self.frames.load(Ordering::Relaxed),
            bytes: self.bytes.load(Ordering::Relaxed),
            lost: self.lost.load(Ordering::Relaxed),
            capped: self.capped.load(Ordering::Relaxed),
            delivered: self.delivered.load(Ordering::Relaxed),
        }
    }
}

/// Starts relaying frames from `from` to `to`: a reader that admits each frame and a
/// writer that sends it on at its release time. Both end when `stop` is set or a device
/// goes away.
pub fn spawn_direction(
    what: String,
    from: File,
    to: File,
    impairment: Arc<Mutex<Impairment>>,
    seed: u64,
    counters: Arc<Counters>,
    stop: Arc<AtomicBool>,
) -> Result<Vec<std::thread::JoinHandle<()>>> {
    let (tx, rx) = mpsc::sync_channel::<(Instant, Vec<u8>)>(IN_FLIGHT_FRAMES);
    let epoch = Instant::now();
    let reader = {
        let (stop, counters, what) = (stop.clone(), counters.clone(), what.clone());
        std::thread::Builder::new()
            .name(format!("netlab {what} in"))
            .spawn(move || {
                let mut from = from;
                let mut dir = Direction::new(seed);
                let mut buf = vec![0u8; 65536];
                while !stop.load(Ordering::Relaxed) {
                    match sys::readable(&from, Duration::from_millis(50)) {
                        Ok(false) => continue,
                        Ok(true) => {}
                        Err(_) => break,
                    }
                    let n = match from.read(&mut buf) {
                        Ok(0) | Err(_) => break,
                        Ok(n) => n,
                    };
                    counters.frames.fetch_add(1, Ordering::Relaxed);
                    counters.bytes.fetch_add(n as u64, Ordering::Relaxed);
                    let imp = impairment.lock().map(|g| *g).unwrap_or_default();
                    let now = epoch.elapsed().as_secs_f64();
                    match dir.admit(now, n, &imp) {
                        Fate::Lost => {
                            counters.lost.fetch_add(1, Ordering::Relaxed);
                        }
                        Fate::Capped => {
                            counters.capped.fetch_add(1, Ordering::Relaxed);
                        }
                        Fate::Release(at) => {
                            let at = epoch + Duration::from_secs_f64(at);
                            if tx.try_send((at, buf[..n].to_vec())).is_err() {
                                counters.capped.fetch_add(1, Ordering::Relaxed);
                            }
                        }
                    }
                }
            })
            .context("starting a relay thread")?
    };
    let writer = std::thread::Builder::new()
        .name(format!("netlab {what} out"))
        .spawn(move || {
            let mut to = to;
            while !stop.load(Ordering::Relaxed) {
                let Ok((at, frame)) = rx.recv_timeout(Duration::from_millis(50)) else {
                    if reader_gone(&rx) {
                        break;
                    }
                    continue;
                };
                let now = Instant::now();
                if at > now {
                    std::thread::sleep(at - now);
                }
                if to.write(&frame).is_err() {
                    break;
                }
                counters.delivered.fetch_add(1, Ordering::Relaxed);
            }
        })
        .context("starting a relay thread")?;
    Ok(vec![reader, writer])
}

/// Whether the reader has ended (its sender dropped and nothing left queued).
fn reader_gone<T>(rx: &mpsc::Receiver<T>) -> bool {
    matches!(rx.try_recv(), Err(mpsc::TryRecvError::Disconnected))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn impairments_parse_print_and_refuse_nonsense() {
        let imp: Impairment = "delay=25ms,jitter=5ms,loss=5%,rate=10mbit".parse().expect("parses");
        assert_eq!(imp.delay, Duration::from_millis(25));
        assert_eq!(imp.jitter, Duration::from_millis(5));
        assert!((imp.loss - 0.05).abs() < 1e-12);
        assert_eq!(imp.rate_bps, Some(10_000_000));
        assert_eq!(imp.to_string().parse::<Impairment>().expect("round trip"), imp);
        assert!("".parse::<Impairment>().expect("clean").is_clean());
        assert!("down".parse::<Impairment>().expect("down").down);
        for bad in [
            "delay=25",
            "loss=120%",
            "jitter=10ms,delay=5ms",
            "rate=1bit",
            "latency=5ms",
            "delay",
        ] {
            assert!(bad.parse::<Impairment>().is_err(), "{bad} was accepted");
        }
    }

    #[test]
    fn frames_are_delayed_in_order_and_within_the_jitter() {
        let imp: Impairment = "delay=25ms,jitter=5ms".parse().expect("parses");
        let mut d = Direction::new(7);
        let mut last = f64::NEG_INFINITY;
        for i in 0..1000 {
            let now = i as f64 * 1e-4; // 10 kHz of frames: jitter would reorder them
            let Fate::Release(at) = d.admit(now, 100, &imp) else {
                panic!("dropped")
            };
            assert!(at >= last, "frame {i} overtook the one before");
            assert!(
                at - now >= 0.020 - 1e-9 && at - now <= 0.030 + 1e-4,
                "frame {i}: {}",
                at - now
            );
            last = at;
        }
    }

    #[test]
    fn the_loss_drops_its_share_and_a_cut_link_drops_everything() {
        let mut d = Direction::new(1);
        let imp: Impairment = "loss=5%".parse().expect("parses");
        let lost = (0..100_000)
            .filter(|&i| d.admit(i as f64, 100, &imp) == Fate::Lost)
            .count();
        // Binomial(100000, 0.05): σ ≈ 69 frames.
        assert!((4700..5300).contains(&lost), "{lost}");
        let down = Impairment { down: true, ..imp };
        assert!((0..100).all(|i| d.admit(i as f64, 100, &down) == Fate::Lost));
    }

    #[test]
    fn the_cap_spaces_frames_by_their_size_and_drops_beyond_its_queue() {
        let imp: Impairment = "rate=1mbit".parse().expect("parses");
        let mut d = Direction::new(1);
        // 1100-byte frames all at t = 0: each takes 8.8 ms at 1 Mbit/s.
        let fates: Vec<Fate> = (0..40).map(|_| d.admit(0.0, 1100, &imp)).collect();
        for (i, f) in fates.iter().take(23).enumerate() {
            let Fate::Release(at) = f else {
                panic!("frame {i}: {f:?}")
            };
            assert!((at - 0.0088 * (i + 1) as f64).abs() < 1e-9, "frame {i}: {at}");
        }
        // Past 200 ms of queue (frame 23 would wait 202 ms), tail drop.
        assert!(fates[23..].iter().all(|f| *f == Fate::Capped), "{fates:?}");
    }
}
