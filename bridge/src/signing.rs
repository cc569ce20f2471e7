//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>): the secret
//! key and its file, a [`Signer`] for our frames and a [`Verifier`] that accepts a signed frame
//! only with the right signature and a timestamp newer than its stream's last.
//!
//! The signature itself (SHA-256 over key, frame and signature header, first 6 bytes) is the
//! `mavlink` crate's (`MAVLinkV2MessageRaw::calculate_signature`). Its `SigningData` is not
//! used because it reads the wall clock itself and answers a bare `bool`: here the clock is an
//! argument (the transport passes the wall clock, tests pass what they need), and a rejection
//! says why, so that unsigned, forged and replayed frames are counted apart.
//!
//! Timestamps are in units of 10 µs since 2015-01-01 00:00 UTC, 48 bits, as the spec says.
//! Our own never repeat: each frame's is `max(clock, previous + 1)`. The accepting rules:
//! 1. a frame of a stream `(link id, system, component)` seen before must carry a timestamp
//!    greater than the stream's last accepted one (a replay is refused);
//! 2. a new stream's first frame may be at most [`NEW_STREAM_WINDOW`] older than our local
//!    time, which is the clock or the newest timestamp accepted, whichever is later;
//! 3. the signature must match; only then is the stream's timestamp updated.

use std::collections::HashMap;
use std::path::Path;

use mavlink::MAVLinkV2MessageRaw;

use crate::error::ConfigError;

/// Length of the secret key \[bytes\].
pub const KEY_LEN: usize = 32;
/// The signature block of a signed frame: link id (1), timestamp (6), signature (6).
pub const SIGNATURE_LEN: usize = 13;
/// How far a new stream's first timestamp may lag our local time: one minute, in 10 µs units.
pub const NEW_STREAM_WINDOW: u64 = 60 * 100_000;
/// Seconds from the Unix epoch to 2015-01-01 00:00 UTC, the signing timestamps' epoch.
pub const EPOCH_2015_S: u64 = 1_420_070_400;

const FLAG_SIGNED: u8 = 0x01;
const HEADER_LEN: usize = 10;

/// A 32-byte MAVLink signing key. `Debug` does not print it.
#[derive(Clone, PartialEq, Eq)]
pub struct SecretKey([u8; KEY_LEN]);

impl std::fmt::Debug for SecretKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SecretKey(..)")
    }
}

impl SecretKey {
    /// A key from its 32 bytes.
    pub fn new(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// Reads a key file: 32 raw bytes, or 64 hexadecimal digits (a trailing newline allowed).
    /// The file must be readable and writable by its owner only (as ssh asks of its keys):
    /// a file that its group or others may read is refused. Every refusal names `key` (the
    /// config key that names the file) and the path, never the key's bytes.
    pub fn from_file(path: &Path, key: &str) -> Result<Self, ConfigError> {
        use std::os::unix::fs::PermissionsExt;
        let refuse = |why: String| ConfigError::new(key, path.display().to_string(), &why);
        let meta =
            std::fs::metadata(path).map_err(|e| refuse(format!("a readable key file ({e})")))?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(refuse(format!(
                "a key file only its owner can read (it has mode {mode:04o}; chmod 600 it)"
            )));
        }
        let bytes =
            std::fs::read(path).map_err(|e| refuse(format!("a readable key file ({e})")))?;
        Self::from_bytes(&bytes).ok_or_else(|| {
            refuse(format!(
                "a key file of 32 bytes or 64 hexadecimal digits (it holds {} bytes)",
                bytes.len()
            ))
        })
    }

    /// A key from a key file's contents (see [`SecretKey::from_file`]).
    pub fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if let Ok(raw) = <[u8; KEY_LEN]>::try_from(bytes) {
            return Some(Self(raw));
        }
        let text = std::str::from_utf8(bytes)
            .ok()?
            .trim_end_matches(['\n', '\r']);
        if text.len() != 2 * KEY_LEN || !text.is_ascii() {
            return None;
        }
        let mut out = [0u8; KEY_LEN];
        for (i, b) in out.iter_mut().enumerate() {
            *b = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).ok()?;
        }
        Some(Self(out))
    }

    /// The key's bytes.
    pub fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }
}

/// The signing timestamp of a wall-clock time given as microseconds since the Unix epoch.
pub fn timestamp_from_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(EPOCH_2015_S * 1_000_000) / 10
}

/// Why a frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Not signed (MAVLink 1, or MAVLink 2 without a signature).
    Unsigned,
    /// Signed, but not with our key (or altered on the way).
    BadSignature,
    /// A timestamp not newer than its stream's last, or a new stream too far in the past.
    Replayed,
}

impl Rejection {
    /// What the log says.
    pub fn describe(self) -> &'static str {
        match self {
            Rejection::Unsigned => "unsigned (the link requires MAVLink 2 signing)",
            Rejection::BadSignature => "its signature does not match the key",
            Rejection::Replayed => "its signing timestamp is old (a replay)",
        }
    }
}

/// A signed frame's signature block, read from the frame.
fn signature_fields(frame: &[u8]) -> Option<(u8, u64)> {
    let n = frame.len();
    if n < HEADER_LEN + 2 + SIGNATURE_LEN || frame[2] & FLAG_SIGNED == 0 {
        return None;
    }
    let block = &frame[n - SIGNATURE_LEN..];
    let mut ts = [0u8; 8];
    ts[..6].copy_from_slice(&block[1..7]);
    Some((block[0], u64::from_le_bytes(ts)))
}

/// The 6-byte signature `frame` should carry under `key` (its own signature bytes ignored).
fn expected_signature(key: &SecretKey, frame: &[u8]) -> [u8; 6] {
    let mut raw = MAVLinkV2MessageRaw::new();
    let n = frame.len().min(raw.as_mut_slice().len());
    raw.as_mut_slice()[..n].copy_from_slice(&frame[..n]);
    let mut sig = [0u8; 6];
    raw.calculate_signature(key.bytes(), &mut sig);
    sig
}

/// Signs our outgoing MAVLink 2 frames on one link.
#[derive(Debug, Clone)]
pub struct Signer {
    key: SecretKey,
    link_id: u8,
    last: u64,
}

impl Signer {
    /// A signer with `key` for the link numbered `link_id`.
    pub fn new(key: SecretKey, link_id: u8) -> Self {
        Self {
            key,
            link_id,
            last: 0,
        }
    }

    /// Signs `raw` (serialised with `serialize_message_for_signing`, so flagged as signed) at
    /// signing time `now`: link id, a timestamp newer than every earlier one, the signature.
    pub fn sign(&mut self, raw: &mut MAVLinkV2MessageRaw, now: u64) {
        let ts = now.max(self.last + 1) & 0xFFFF_FFFF_FFFF;
        self.last = ts;
        *raw.signature_link_id_mut() = self.link_id;
        raw.signature_timestamp_bytes_mut()
            .copy_from_slice(&ts.to_le_bytes()[..6]);
        let mut sig = [0u8; 6];
        raw.calculate_signature(self.key.bytes(), &mut sig);
        raw.signature_value_mut().copy_from_slice(&sig);
    }
}

/// Checks incoming frames on one link against the key and the timestamp rules.
#[derive(Debug, Clone)]
pub struct Verifier {
    key: SecretKey,
    streams: HashMap<(u8, u8, u8), u64>,
    local: u64,
}

impl Verifier {
    /// A verifier with `key` and no stream seen yet.
    pub fn new(key: SecretKey) -> Self {
        Self {
            key,
            streams: HashMap::new(),
            local: 0,
        }
    }

    /// Accepts or refuses one complete frame (checksum already good) at signing time `now`.
    pub fn check(&mut self, frame: &[u8], now: u64) -> Result<(), Rejection> {
        if frame.first() != Some(&0xFD) {
            return Err(Rejection::Unsigned);
        }
        let (link_id, ts) = signature_fields(frame).ok_or(Rejection::Unsigned)?;
        self.local = self.local.max(now);
        let stream = (link_id, frame[5], frame[6]);
        match self.streams.get(&stream) {
            Some(&last) if ts <= last => return Err(Rejection::Replayed),
            None if ts + NEW_STREAM_WINDOW < self.local => return Err(Rejection::Replayed),
            _ => {}
        }
        let n = frame.len();
        if expected_signature(&self.key, frame) != frame[n - 6..] {
            return Err(Rejection::BadSignature);
        }
        self.streams.insert(stream, ts);
        self.local = self.local.max(ts);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::MavHeader;
    use mavlink::dialects::common::{HEARTBEAT_DATA, MavMessage};

    const NOW: u64 = 40_000_000_000; // 2027, in 10 µs units since 2015

    fn key(b: u8) -> SecretKey {
        SecretKey::new([b; KEY_LEN])
    }

    fn signed(signer: &mut Signer, seq: u8, now: u64) -> Vec<u8> {
        let mut raw = MAVLinkV2MessageRaw::new();
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq,
        };
        raw.serialize_message_for_signing(
            header,
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        );
        signer.sign(&mut raw, now);
        raw.raw_bytes().to_vec()
    }

    #[test]
    fn a_signed_frame_is_accepted_once_and_its_replay_refused() {
        let mut s = Signer::new(key(7), 3);
        let mut v = Verifier::new(key(7));
        let a = signed(&mut s, 0, NOW);
        let b = signed(&mut s, 1, NOW); // same clock: the timestamp still moves on
        assert_eq!(signature_fields(&b).map(|f| f.1), Some(NOW + 1));
        assert_eq!(v.check(&a, NOW), Ok(()));
        assert_eq!(v.check(&b, NOW), Ok(()));
        assert_eq!(v.check(&a, NOW + 10), Err(Rejection::Replayed));
        assert_eq!(v.check(&b, NOW + 10), Err(Rejection::Replayed));
    }

    #[test]
    fn wrong_key_altered_bytes_and_unsigned_frames_are_refused() {
        let mut s = Signer::new(key(7), 0);
        let mut v = Verifier::new(key(8));
        assert_eq!(
            v.check(&signed(&mut s, 0, NOW), NOW),
            Err(Rejection::BadSignature)
        );
        let mut v = Verifier::new(key(7));
        let good = signed(&mut s, 1, NOW);
        for i in 0..good.len() {
            let mut bad = good.clone();
            bad[i] ^= 0x10;
            assert!(v.check(&bad, NOW).is_err(), "byte {i} altered and accepted");
        }
        let mut unsigned = good[..good.len() - SIGNATURE_LEN].to_vec();
        unsigned[2] = 0;
        assert_eq!(v.check(&unsigned, NOW), Err(Rejection::Unsigned));
        assert_eq!(v.check(&good, NOW), Ok(()), "the original still passes");
    }

    #[test]
    fn a_new_stream_may_lag_one_minute_and_no_more() {
        let mut s = Signer::new(key(1), 0);
        let old = signed(&mut s, 0, NOW - NEW_STREAM_WINDOW - 1);
        assert_eq!(
            Verifier::new(key(1)).check(&old, NOW),
            Err(Rejection::Replayed)
        );
        let mut s = Signer::new(key(1), 0);
        let recent = signed(&mut s, 0, NOW - NEW_STREAM_WINDOW);
        assert_eq!(Verifier::new(key(1)).check(&recent, NOW), Ok(()));
    }

    #[test]
    fn streams_are_told_apart_by_link_id() {
        let (mut s0, mut s1) = (Signer::new(key(2), 0), Signer::new(key(2), 1));
        let mut v = Verifier::new(key(2));
        assert_eq!(v.check(&signed(&mut s0, 0, NOW + 5), NOW), Ok(()));
        // an older timestamp on another link is another stream: accepted
        assert_eq!(v.check(&signed(&mut s1, 0, NOW), NOW), Ok(()));
    }

    #[test]
    fn key_files_hex_or_raw_owner_only() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("quadrig-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, bytes: &[u8], mode: u32| {
            let p = dir.join(name);
            std::fs::write(&p, bytes).unwrap();
            std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
            p
        };
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF\n";
        let k =
            SecretKey::from_file(&write("hex", hex.as_bytes(), 0o600), "signing.key_file").unwrap();
        assert_eq!(k.bytes()[1], 0x11);
        assert_eq!(k.bytes()[31], 0xFF);
        let raw = SecretKey::from_file(&write("raw", &[9u8; 32], 0o400), "k").unwrap();
        assert_eq!(raw, key(9));
        let e = SecretKey::from_file(&write("open", hex.as_bytes(), 0o644), "signing.key_file")
            .unwrap_err();
        assert_eq!(e.key, "signing.key_file");
        assert!(e.allowed.contains("0644"), "{e}");
        let e = SecretKey::from_file(&write("short", b"abcd", 0o600), "k").unwrap_err();
        assert!(e.allowed.contains("4 bytes"), "{e}");
        let e = SecretKey::from_file(&dir.join("missing"), "k").unwrap_err();
        assert!(e.value.contains("missing"), "{e}");
        assert!(!format!("{k:?}").contains("11"), "Debug hides the key");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn timestamps_count_from_2015() {
        assert_eq!(timestamp_from_unix_us(EPOCH_2015_S * 1_000_000), 0);
        assert_eq!(
            timestamp_from_unix_us(EPOCH_2015_S * 1_000_000 + 1_000_000),
            100_000
        );
        assert_eq!(timestamp_from_unix_us(0), 0);
    }
}
