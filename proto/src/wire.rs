//! The encoding on the wire (docs/protocol.md is its written form).
//!
//! **JSON messages.** Every message is one UTF-8 JSON object, an [`Envelope`]:
//! `{"schema": 3, "kind": "state", "sender": "onboard", "seq": 42, "stamp_s": 1765612345.25,
//! "body": {...}}`: the schema version, what the body is, who sent it, the sender's
//! sequence number (from 0, +1 per message on that key) and the sender's clock (Unix time,
//! seconds). Python decodes it with `json.loads`. Decoding checks the version, the kind,
//! the size and every field (unknown fields are errors): a message that fails is
//! rejected with a [`DecodeError`] and never applied.
//!
//! **Binary frames** (camera images): a 40-byte little-endian [`FrameHeader`], then the
//! 8-bit grey pixels row by row. Python: `struct.unpack_from("<4sHHIIQdd", payload)`.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// The version of every message shape in this crate. A receiver rejects other versions.
pub const SCHEMA_VERSION: u32 = 3;

/// The largest JSON message a receiver accepts, bytes.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024;

/// A body's name on the wire.
pub trait Kind {
    const KIND: &'static str;
}

/// Schema version, kind, sender, sequence number and sender time around a body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Envelope<T> {
    pub schema: u32,
    pub kind: String,
    pub sender: String,
    pub seq: u64,
    /// The sender's clock when it sent the message: Unix time, s.
    pub stamp_s: f64,
    pub body: T,
}

/// Why bytes are not a message this receiver can use.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    #[error("message of {0} bytes is over the {MAX_MESSAGE_BYTES}-byte limit")]
    TooLarge(usize),
    #[error("not a message: {0}")]
    Malformed(String),
    #[error("schema version {got}, this build speaks {SCHEMA_VERSION}")]
    Schema { got: u32 },
    #[error("a `{got}` message where `{want}` was expected")]
    WrongKind { got: String, want: &'static str },
    #[error("sender time {0} is not a finite, non-negative Unix time")]
    BadStamp(f64),
    #[error("sender name must be 1–64 printable characters")]
    BadSender,
    #[error("frame: {0}")]
    Frame(String),
}

/// Stamps bodies for one sender on one key: the sequence counts from 0.
#[derive(Debug, Clone)]
pub struct Sender {
    name: String,
    next_seq: u64,
}

impl Sender {
    pub fn new(name: &str) -> Self {
        Sender {
            name: name.to_string(),
            next_seq: 0,
        }
    }

    /// The JSON of `body` in its envelope, with the next sequence number.
    pub fn encode<T: Serialize + Kind>(&mut self, body: &T, stamp_s: f64) -> Vec<u8> {
        let seq = self.next_seq;
        self.next_seq += 1;
        encode(&self.name, seq, stamp_s, body)
    }

    /// The sequence number the next message gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }
}

/// The JSON of one message.
pub fn encode<T: Serialize + Kind>(sender: &str, seq: u64, stamp_s: f64, body: &T) -> Vec<u8> {
    #[derive(Serialize)]
    struct Out<'a, T> {
        schema: u32,
        kind: &'static str,
        sender: &'a str,
        seq: u64,
        stamp_s: f64,
        body: &'a T,
    }
    // Serializing plain data to a Vec cannot fail; an empty message would be rejected.
    serde_json::to_vec(&Out {
        schema: SCHEMA_VERSION,
        kind: T::KIND,
        sender,
        seq,
        stamp_s,
        body,
    })
    .unwrap_or_default()
}

/// Decodes and checks one message of kind `T`.
pub fn decode<T: DeserializeOwned + Kind>(bytes: &[u8]) -> Result<Envelope<T>, DecodeError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::TooLarge(bytes.len()));
    }
    // The header first, so a message of another version or kind says so rather than
    // failing on its body's fields.
    #[derive(Deserialize)]
    struct Head {
        schema: u32,
        kind: String,
    }
    let head: Head = serde_json::from_slice(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if head.schema != SCHEMA_VERSION {
        return Err(DecodeError::Schema { got: head.schema });
    }
    if head.kind != T::KIND {
        return Err(DecodeError::WrongKind {
            got: head.kind,
            want: T::KIND,
        });
    }
    let env: Envelope<T> = serde_json::from_slice(bytes).map_err(|e| DecodeError::Malformed(e.to_string()))?;
    if !(env.stamp_s.is_finite() && env.stamp_s >= 0.0) {
        return Err(DecodeError::BadStamp(env.stamp_s));
    }
    if env.sender.is_empty() || env.sender.len() > 64 || env.sender.chars().any(char::is_control) {
        return Err(DecodeError::BadSender);
    }
    Ok(env)
}

/// What a receiver makes of the sequence numbers of one sender on one key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SeqStats {
    pub received: u64,
    /// Messages that never arrived (gaps in the sequence).
    pub missed: u64,
    /// Messages older than one already received (reordered or repeated): dropped.
    pub stale: u64,
    /// The sender started over (a sequence far below the last: a restart).
    pub restarts: u64,
}

/// Tracks one sender's sequence: which messages are new, which were missed.
#[derive(Debug, Clone, Default)]
pub struct SeqTracker {
    last: Option<u64>,
    stats: SeqStats,
}

/// A sequence this far below the last one is a restarted sender, not a late message.
const RESTART_GAP: u64 = 1000;

impl SeqTracker {
    /// Whether the message with `seq` is new (apply it) or stale (drop it).
    pub fn accept(&mut self, seq: u64) -> bool {
        let fresh = match self.last {
            None => true,
            Some(last) if seq > last => {
                self.stats.missed += seq - last - 1;
                true
            }
            // Sequence 0 again, or far below the last: the sender restarted.
            Some(last) if (seq == 0 && last > 0) || last - seq >= RESTART_GAP => {
                self.stats.restarts += 1;
                true
            }
            Some(_) => false,
        };
        if fresh {
            self.stats.received += 1;
            self.last = Some(seq);
        } else {
            self.stats.stale += 1;
        }
        fresh
    }

    pub fn stats(&self) -> SeqStats {
        self.stats
    }
}

/// What a receiver of commands takes: a message stamped within its age limit of the
/// receiver's clock (either way; sender and receiver clocks must agree to within it, as
/// NTP keeps them), and, from the session it is following, only a sequence number above
/// the last one taken. A sender starts over only as a new session: a new `sender`
/// identity (the ground's is `ground-<random>`, new at every start). The same identity at
/// a sequence it has passed is a replay, however far back.
#[derive(Debug, Clone, Default)]
pub struct CommandGate {
    session: Option<(String, u64)>,
}

/// A command the gate let through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Admitted {
    /// The first message of a session the gate was not following (a new stream).
    pub new_session: bool,
}

/// Why the gate refused a command (counted, never applied).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GateError {
    #[error(
        "stamped {age_s:.3} s from this clock, beyond the {max_age_s} s allowed: stale or replayed (clocks apart?)"
    )]
    Stale { age_s: f64, max_age_s: f64 },
    #[error(
        "sequence {seq} from {sender} after {last}: repeated or replayed (a restarted sender needs a new identity)"
    )]
    Replayed { sender: String, seq: u64, last: u64 },
}

impl CommandGate {
    /// Whether the message `sender`/`seq`, stamped `stamp_s` on its sender's clock, may be
    /// applied at `now_s` on ours.
    pub fn admit(
        &mut self,
        sender: &str,
        seq: u64,
        stamp_s: f64,
        now_s: f64,
        max_age_s: f64,
    ) -> Result<Admitted, GateError> {
        check_age(stamp_s, now_s, max_age_s)?;
        match &mut self.session {
            Some((current, last)) if current == sender => {
                if seq <= *last {
                    return Err(GateError::Replayed {
                        sender: sender.to_string(),
                        seq,
                        last: *last,
                    });
                }
                *last = seq;
                Ok(Admitted { new_session: false })
            }
            _ => {
                self.session = Some((sender.to_string(), seq));
                Ok(Admitted { new_session: true })
            }
        }
    }
}

/// Whether a command stamped `stamp_s` (its sender's clock) is within `max_age_s` of
/// `now_s` (ours), either way: the gate's first check, stateless (the agent makes it before
/// the command lease's, so a replay is a replay whoever holds the lease).
pub fn check_age(stamp_s: f64, now_s: f64, max_age_s: f64) -> Result<(), GateError> {
    let age_s = now_s - stamp_s;
    // NaN (no usable stamp) is stale too.
    if age_s.abs() <= max_age_s {
        Ok(())
    } else {
        Err(GateError::Stale { age_s, max_age_s })
    }
}

/// The header of a binary camera frame, 40 bytes, little-endian:
/// magic `ATFR`, schema (u16), pixel format (u16, 1 = 8-bit grey), width, height (u32),
/// sequence (u64), sender time (f64, Unix s), capture time (f64, the source's clock, s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameHeader {
    pub width_px: u32,
    pub height_px: u32,
    pub seq: u64,
    pub stamp_s: f64,
    pub capture_time_s: f64,
}

pub const FRAME_MAGIC: &[u8; 4] = b"ATFR";
pub const FRAME_HEADER_BYTES: usize = 40;
/// Pixel format 1: 8-bit grey, rows top to bottom, no padding.
pub const PIXEL_FORMAT_GRAY8: u16 = 1;
/// The largest frame a receiver accepts, pixels (4096 × 4096).
pub const MAX_FRAME_PIXELS: u64 = 4096 * 4096;

impl FrameHeader {
    /// The header and the pixels, as one payload.
    pub fn encode(&self, pixels: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(FRAME_HEADER_BYTES + pixels.len());
        out.extend_from_slice(FRAME_MAGIC);
        out.extend_from_slice(&(SCHEMA_VERSION as u16).to_le_bytes());
        out.extend_from_slice(&PIXEL_FORMAT_GRAY8.to_le_bytes());
        out.extend_from_slice(&self.width_px.to_le_bytes());
        out.extend_from_slice(&self.height_px.to_le_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        out.extend_from_slice(&self.stamp_s.to_le_bytes());
        out.extend_from_slice(&self.capture_time_s.to_le_bytes());
        out.extend_from_slice(pixels);
        out
    }

    /// The header and the pixels of a payload, checked.
    pub fn decode(payload: &[u8]) -> Result<(FrameHeader, &[u8]), DecodeError> {
        let bad = |m: String| DecodeError::Frame(m);
        if payload.len() < FRAME_HEADER_BYTES {
            return Err(bad(format!("{} bytes is shorter than the header", payload.len())));
        }
        let (head, pixels) = payload.split_at(FRAME_HEADER_BYTES);
        if &head[0..4] != FRAME_MAGIC {
            return Err(bad("not an aerotouch frame (magic)".into()));
        }
        let u16_at = |i: usize| u16::from_le_bytes([head[i], head[i + 1]]);
        let u32_at = |i: usize| u32::from_le_bytes([head[i], head[i + 1], head[i + 2], head[i + 3]]);
        let u64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&head[i..i + 8]);
            u64::from_le_bytes(b)
        };
        let schema = u16_at(4);
        if u32::from(schema) != SCHEMA_VERSION {
            return Err(DecodeError::Schema { got: u32::from(schema) });
        }
        if u16_at(6) != PIXEL_FORMAT_GRAY8 {
            return Err(bad(format!("pixel format {} (only 1, grey 8-bit)", u16_at(6))));
        }
        let header = FrameHeader {
            width_px: u32_at(8),
            height_px: u32_at(12),
            seq: u64_at(16),
            stamp_s: f64::from_bits(u64_at(24)),
            capture_time_s: f64::from_bits(u64_at(32)),
        };
        let n = u64::from(header.width_px) * u64::from(header.height_px);
        if n == 0 || n > MAX_FRAME_PIXELS {
            return Err(bad(format!("{}×{} pixels", header.width_px, header.height_px)));
        }
        if pixels.len() as u64 != n {
            return Err(bad(format!(
                "{} pixel bytes for a {}×{} frame",
                pixels.len(),
                header.width_px,
                header.height_px
            )));
        }
        if !(header.stamp_s.is_finite() && header.stamp_s >= 0.0) {
            return Err(DecodeError::BadStamp(header.stamp_s));
        }
        if !header.capture_time_s.is_finite() {
            return Err(bad("capture time is not finite".into()));
        }
        Ok((header, pixels))
    }
}
