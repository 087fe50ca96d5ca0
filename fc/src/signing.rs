//! MAVLink 2 message signing (mavlink.io/en/guide/message_signing.html), as PX4 does it:
//! both ends hold one 32-byte secret; every frame carries a link id, a 48-bit timestamp
//! (10 µs units since 1 January 2015) and the first 6 bytes of SHA-256 over the secret, the
//! frame, the link id and the timestamp. A signing end takes only frames signed with its
//! key whose timestamp is newer than the last it took from the same (link, system,
//! component), and, for a stream it has not heard before, no more than a minute older than
//! its own clock; it refuses unsigned frames and MAVLink 1 (which cannot be signed).

use crate::FcIds;
use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, SigningConfig, SigningData};
use std::path::Path;

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
/// MAVLink 2's incompatibility flags are the frame's third byte; bit 0 says "signed".
const IFLAGS_OFFSET: usize = 2;
const IFLAG_SIGNED: u8 = 0x01;

/// The secret both ends of a signed link hold. A file holds it as 64 hex digits, readable
/// by its owner only; it is never printed.
#[derive(Clone)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(…)")
    }
}

impl SigningKey {
    /// 64 hex digits (surrounding white space ignored).
    pub fn from_hex(text: &str) -> Result<Self, String> {
        let t = text.trim();
        if t.len() != 64 || !t.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(format!(
                "a MAVLink signing key is 64 hex digits (32 bytes); this is {} characters{}",
                t.chars().count(),
                if t.bytes().all(|b| b.is_ascii_hexdigit()) {
                    ""
                } else {
                    ", not all hex"
                }
            ));
        }
        let mut key = [0u8; 32];
        for (i, k) in key.iter_mut().enumerate() {
            *k = u8::from_str_radix(&t[2 * i..2 * i + 2], 16).map_err(|e| e.to_string())?;
        }
        Ok(SigningKey(key))
    }

    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// 32 bytes from the operating system's random source.
    pub fn generate() -> std::io::Result<Self> {
        use std::io::Read;
        let mut key = [0u8; 32];
        std::fs::File::open("/dev/urandom")?.read_exact(&mut key)?;
        Ok(SigningKey(key))
    }

    /// Reads a key file, refusing one that anyone but its owner may read.
    pub fn load(path: &Path) -> Result<Self, String> {
        use std::os::unix::fs::PermissionsExt;
        let meta = std::fs::metadata(path).map_err(|e| format!("the MAVLink key {}: {e}", path.display()))?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(format!(
                "the MAVLink key {} may be read by others (mode {mode:03o}): chmod 600 it",
                path.display()
            ));
        }
        let text = std::fs::read_to_string(path).map_err(|e| format!("the MAVLink key {}: {e}", path.display()))?;
        Self::from_hex(&text).map_err(|e| format!("the MAVLink key {}: {e}", path.display()))
    }

    /// Writes a new key file (mode 0600); an existing file is not overwritten.
    pub fn save_new(&self, path: &Path) -> std::io::Result<()> {
        use std::io::Write;
        use std::os::unix::fs::OpenOptionsExt;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)?;
        writeln!(f, "{}", self.to_hex())
    }
}

/// Why a datagram was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameRefusal {
    /// Not one whole MAVLink frame of the common dialect with a good CRC.
    Malformed,
    /// A well-formed frame without a signature, on a signed link.
    Unsigned,
    /// Signed, but not with our key, or not newer than the last from its stream (a replay).
    Forged,
}

impl FrameRefusal {
    pub fn as_str(self) -> &'static str {
        match self {
            FrameRefusal::Malformed => "malformed",
            FrameRefusal::Unsigned => "unsigned",
            FrameRefusal::Forged => "forged or replayed",
        }
    }
}

/// Frames a link refused, by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Refused {
    pub malformed: u64,
    pub unsigned: u64,
    pub forged: u64,
}

impl Refused {
    /// Counts one; for an unsigned or forged frame, its reason's count when it is worth a
    /// log line (the first five, then every hundredth: a flood is counted, not logged).
    pub fn count(&mut self, why: FrameRefusal) -> Option<u64> {
        let n = match why {
            FrameRefusal::Malformed => {
                self.malformed += 1;
                return None;
            }
            FrameRefusal::Unsigned => &mut self.unsigned,
            FrameRefusal::Forged => &mut self.forged,
        };
        *n += 1;
        (*n <= 5 || *n % 100 == 0).then_some(*n)
    }
}

/// One end's framing: with a key it signs what it sends and takes only frames signed with
/// that key; without one, plain MAVLink 2. Shared between a link's sender and its reader
/// (the signing clock and the streams' last timestamps are behind a lock inside).
pub struct Framing {
    signing: Option<SigningData>,
}

impl std::fmt::Debug for Framing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Framing").field("signed", &self.is_signed()).finish()
    }
}

impl Framing {
    pub fn unsigned() -> Self {
        Framing { signing: None }
    }

    /// Signs with `key`, as link `link_id` (the signature's link id: one per physical link).
    pub fn signed(key: &SigningKey, link_id: u8) -> Self {
        Framing {
            signing: Some(SigningData::from_config(SigningConfig::new(
                key.0, link_id, true, false,
            ))),
        }
    }

    pub fn is_signed(&self) -> bool {
        self.signing.is_some()
    }

    /// One MAVLink 2 frame, signed when this end has a key.
    pub fn encode(&self, ids: &FcIds, sequence: u8, msg: &MavMessage) -> Vec<u8> {
        let Some(signing) = &self.signing else {
            return crate::encode(ids, sequence, msg);
        };
        let header = MavHeader {
            system_id: u32::from(ids.system),
            component_id: ids.component,
            sequence,
        };
        let mut out = Vec::with_capacity(292);
        // Writing to a Vec cannot fail.
        let _ = mavlink::write_v2_msg_signed(&mut out, header, msg, Some(signing));
        out
    }

    /// One datagram, one frame from its first byte: the message, or why it is refused.
    pub fn decode(&self, bytes: &[u8]) -> Result<(MavHeader, MavMessage), FrameRefusal> {
        let Some(signing) = &self.signing else {
            return crate::decode(bytes).map_err(|_| FrameRefusal::Malformed);
        };
        match bytes.first() {
            Some(&STX_V2) if bytes.len() > IFLAGS_OFFSET => {}
            Some(&STX_V1) => {
                return Err(match crate::decode(bytes) {
                    Ok(_) => FrameRefusal::Unsigned,
                    Err(_) => FrameRefusal::Malformed,
                })
            }
            _ => return Err(FrameRefusal::Malformed),
        }
        // Exactly one frame: its length from its header (10 bytes, payload, CRC, and the
        // 13-byte signature when flagged) is the datagram's.
        let signature = if bytes[IFLAGS_OFFSET] & IFLAG_SIGNED != 0 {
            13
        } else {
            0
        };
        if bytes.len() != 12 + usize::from(bytes[1]) + signature {
            return Err(FrameRefusal::Malformed);
        }
        // The CRC first, so a damaged frame is malformed rather than forged.
        crate::decode(bytes).map_err(|_| FrameRefusal::Malformed)?;
        if bytes[IFLAGS_OFFSET] & IFLAG_SIGNED == 0 {
            return Err(FrameRefusal::Unsigned);
        }
        mavlink::MavlinkReader::new(bytes)
            .read_any_message_signed::<MavMessage>(Some(signing))
            .map_err(|_| FrameRefusal::Forged)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(byte: u8) -> SigningKey {
        SigningKey([byte; 32])
    }

    #[test]
    fn keys_read_back_and_refuse_what_is_not_one() {
        let k = SigningKey::generate().expect("random");
        assert_eq!(SigningKey::from_hex(&format!(" {}\n", k.to_hex())).expect("hex").0, k.0);
        assert!(SigningKey::from_hex("abcd").is_err());
        assert!(SigningKey::from_hex(&"g".repeat(64)).is_err());
        assert_eq!(format!("{k:?}"), "SigningKey(…)");
        let dir = std::env::temp_dir().join(format!("aerotouch-key-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("fc.key");
        k.save_new(&path).expect("saved");
        assert!(k.save_new(&path).is_err(), "an existing key is not overwritten");
        assert_eq!(SigningKey::load(&path).expect("loads").0, k.0);
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let e = SigningKey::load(&path).unwrap_err();
        assert!(e.contains("chmod 600"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_signed_link_takes_only_fresh_frames_signed_with_its_key() {
        let ids = FcIds::default();
        let (sender, receiver) = (Framing::signed(&key(7), 1), Framing::signed(&key(7), 2));
        let frame = sender.encode(&ids, 0, &crate::heartbeat());
        assert_eq!(frame.len(), crate::encode(&ids, 0, &crate::heartbeat()).len() + 13);
        let (header, msg) = receiver.decode(&frame).expect("signed with the key");
        assert_eq!((header.system_id, header.component_id), (1, 191));
        assert_eq!(msg, crate::heartbeat());
        // The same frame again: its timestamp is not newer.
        assert_eq!(receiver.decode(&frame), Err(FrameRefusal::Forged));
        // A later frame is.
        assert!(receiver.decode(&sender.encode(&ids, 1, &crate::heartbeat())).is_ok());
        // Another key, on a stream of its own (a new link id): its timestamp would pass,
        // its signature does not.
        let other = Framing::signed(&key(8), 9);
        assert_eq!(
            receiver.decode(&other.encode(&ids, 2, &crate::heartbeat())),
            Err(FrameRefusal::Forged)
        );
        // A good frame with anything after it, or two frames in one datagram.
        let mut tail = sender.encode(&ids, 3, &crate::heartbeat());
        tail.push(0);
        assert_eq!(receiver.decode(&tail), Err(FrameRefusal::Malformed));
        let mut two = crate::encode(&ids, 3, &crate::heartbeat());
        two.extend(sender.encode(&ids, 3, &crate::heartbeat()));
        assert_eq!(receiver.decode(&two), Err(FrameRefusal::Malformed));
        assert_eq!(
            receiver.decode(&crate::encode(&ids, 3, &crate::heartbeat())),
            Err(FrameRefusal::Unsigned)
        );
        let mut bent = sender.encode(&ids, 4, &crate::heartbeat());
        bent[12] ^= 0x01;
        assert_eq!(receiver.decode(&bent), Err(FrameRefusal::Malformed), "CRC");
        let mut resigned = sender.encode(&ids, 5, &crate::heartbeat());
        let last = resigned.len() - 1;
        resigned[last] ^= 0x01; // the signature's last byte
        assert_eq!(receiver.decode(&resigned), Err(FrameRefusal::Forged));
        assert_eq!(receiver.decode(b"\xfd\x00"), Err(FrameRefusal::Malformed));
        assert_eq!(receiver.decode(b""), Err(FrameRefusal::Malformed));
        // Counted by reason, a flood logged sparsely.
        let mut refused = Refused::default();
        let logged: Vec<u64> = (0..300).filter_map(|_| refused.count(FrameRefusal::Forged)).collect();
        assert_eq!(logged, [1, 2, 3, 4, 5, 100, 200, 300]);
        assert_eq!(refused.count(FrameRefusal::Malformed), None);
        assert_eq!(refused.count(FrameRefusal::Unsigned), Some(1));
        assert_eq!((refused.malformed, refused.unsigned, refused.forged), (1, 1, 300));
        // An unsigned end reads signed frames (it does not check them) and plain ones.
        let plain = Framing::unsigned();
        assert!(plain.decode(&sender.encode(&ids, 6, &crate::heartbeat())).is_ok());
        assert!(plain.decode(&plain.encode(&ids, 7, &crate::heartbeat())).is_ok());
    }
}
