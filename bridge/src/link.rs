//! MAVLink framing with counted errors: a streaming frame parser that never panics on bad
//! input, an encoder with its own sequence numbers, and [`LinkStats`].
//!
//! rust-mavlink's readers skip CRC failures silently and stop at the first I/O error; the
//! bridge needs every bad byte counted and the link kept alive, so frames are cut here and only
//! the payload is handed to `MavMessage::parse`. Without a key both MAVLink 2 (with or without
//! signature; signatures are then not checked) and MAVLink 1 frames are accepted; with a key
//! ([`FrameParser::signed`]) only MAVLink 2 frames signed with it, newer than their stream's
//! last (`crate::signing`), and the rest is dropped and counted. We send MAVLink 2, signed when
//! the encoder has a key ([`Encoder::signed`]). Signing time is an input (`set_clock`), as
//! everything else here: the transport sets it from the wall clock.
//!
//! On a byte stream a truncated frame cannot be told from a corrupt one until more bytes come:
//! it shows up as a CRC error (the parser then resynchronises one byte after the bad start
//! marker, so the next good frame is still found). Bytes left over at the end of a UDP datagram
//! or of a TCP connection count as a truncated frame.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};
use serde::{Deserialize, Serialize};

use crate::signing::{Rejection, SIGNATURE_LEN, SecretKey, Signer, Verifier};

/// Per-link counters, written to `link-stats.json` at the end of a run.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct LinkStats {
    /// Frames decoded into messages.
    pub frames_rx: u64,
    /// Frames sent.
    pub frames_tx: u64,
    /// Bytes received.
    pub bytes_rx: u64,
    /// Bytes sent.
    pub bytes_tx: u64,
    /// Bytes skipped while looking for a start marker.
    pub garbage_bytes: u64,
    /// Frames whose checksum did not match.
    pub crc_errors: u64,
    /// Incomplete frames at the end of a datagram or connection.
    pub truncated_frames: u64,
    /// Frames with a message id outside the common dialect.
    pub unknown_ids: u64,
    /// Frames with a good checksum whose payload did not decode (bad enum value, too long).
    pub parse_errors: u64,
    /// MAVLink 1 frames received (accepted).
    pub v1_frames: u64,
    /// Signed MAVLink 2 frames received and accepted (verified when the link has a key).
    pub signed_frames: u64,
    /// With a key: unsigned frames (MAVLink 1 included), dropped unread.
    pub unsigned_dropped: u64,
    /// With a key: frames whose signature does not match it, dropped unread.
    pub bad_signatures: u64,
    /// With a key: signed frames with an old timestamp (replays), dropped unread.
    pub replayed_frames: u64,
    /// Messages rejected for out-of-range or non-finite fields.
    pub invalid_values: u64,
    /// Values clamped into range (message still used).
    pub clamped_values: u64,
    /// Peers that connected (TCP) or were first heard from (UDP).
    pub connects: u64,
    /// UDP datagrams from an address other than the pinned sender's (dropped unread).
    pub foreign_datagrams: u64,
    /// Peers lost (closed, reset, timed out).
    pub disconnects: u64,
    /// Sends that failed (the link is then treated as down).
    pub send_errors: u64,
    /// Lockstep answers that did not arrive in time.
    pub timeouts: u64,
}

impl LinkStats {
    /// Sum of every error counter.
    pub fn errors(&self) -> u64 {
        self.garbage_bytes
            + self.crc_errors
            + self.truncated_frames
            + self.unknown_ids
            + self.parse_errors
            + self.invalid_values
            + self.send_errors
            + self.timeouts
            + self.unsigned_dropped
            + self.bad_signatures
            + self.replayed_frames
    }
}

const STX_V2: u8 = 0xFD;
const STX_V1: u8 = 0xFE;
const V2_HEADER: usize = 10;
const V1_HEADER: usize = 6;
const FLAG_SIGNED: u8 = 0x01;

/// A decoded message with its header and MAVLink version.
#[derive(Debug, Clone)]
pub struct Received {
    /// Sender and sequence.
    pub header: MavHeader,
    /// The message.
    pub msg: MavMessage,
    /// MAVLink 1 or 2.
    pub version: MavlinkVersion,
}

/// A frame the parser dropped for its signature: why, and who it claimed to be from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refused {
    /// Why.
    pub why: Rejection,
    /// The frame's system id.
    pub system_id: u8,
    /// The frame's component id.
    pub component_id: u8,
}

/// Streaming MAVLink frame parser: push bytes in, pull messages out.
#[derive(Debug, Default)]
pub struct FrameParser {
    buf: Vec<u8>,
    verifier: Option<Verifier>,
    clock: u64,
    refused: Option<Refused>,
}

/// Checksum over `data` with the message's CRC_EXTRA (X.25 / MCRF4XX, as MAVLink).
fn crc(data: &[u8], extra: u8) -> u16 {
    mavlink::calculate_crc(data, extra)
}

fn known(id: u32) -> bool {
    MavMessage::default_message_from_id(id).is_some()
}

impl FrameParser {
    /// An empty parser that accepts unsigned and signed frames alike (signatures unchecked).
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty parser that accepts only frames signed with `key` (MAVLink 2 signing).
    pub fn signed(key: SecretKey) -> Self {
        Self {
            verifier: Some(Verifier::new(key)),
            ..Self::default()
        }
    }

    /// The same parser with its buffer emptied (a new connection), its signing streams kept:
    /// a replay stays a replay across reconnects.
    pub fn reset(&mut self) {
        self.buf.clear();
    }

    /// Sets the signing clock: 10 µs units since 2015 (`crate::signing`). Only a parser with
    /// a key reads it.
    pub fn set_clock(&mut self, now: u64) {
        self.clock = now;
    }

    /// The frame most recently dropped for its signature, taken (the transport logs the first).
    pub fn take_refused(&mut self) -> Option<Refused> {
        self.refused.take()
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8], stats: &mut LinkStats) {
        stats.bytes_rx += bytes.len() as u64;
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes waiting for the rest of their frame.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Drops an incomplete tail (end of a datagram or connection) and counts it.
    pub fn end_of_input(&mut self, stats: &mut LinkStats) {
        if !self.buf.is_empty() {
            if self.buf.iter().any(|&b| b == STX_V2 || b == STX_V1) {
                stats.truncated_frames += 1;
            } else {
                stats.garbage_bytes += self.buf.len() as u64;
            }
            self.buf.clear();
        }
    }

    /// The next complete message, counting whatever bad input precedes it.
    pub fn next(&mut self, stats: &mut LinkStats) -> Option<Received> {
        loop {
            if !self.skip_to_start_marker(stats) {
                return None;
            }
            let frame = match self.cut() {
                Cut::Incomplete => return None,
                Cut::Unreadable => {
                    // Unknown incompatibility flag: not a frame we can read; resync.
                    stats.garbage_bytes += 1;
                    self.buf.drain(..1);
                    continue;
                }
                Cut::Frame(frame) => frame,
            };
            if !known(frame.id) {
                self.skip_unknown(&frame, stats);
                continue;
            }
            if !self.crc_matches(&frame) {
                stats.crc_errors += 1;
                self.buf.drain(..1);
                continue;
            }
            if self.refuse_by_signature(&frame, stats) {
                continue;
            }
            if let Some(received) = self.decode(&frame, stats) {
                return Some(received);
            }
        }
    }

    /// Drops (and counts as garbage) the bytes before the first start marker; false if there
    /// is none, the buffer then emptied.
    fn skip_to_start_marker(&mut self, stats: &mut LinkStats) -> bool {
        // Skip to a start marker.
        let start = self.buf.iter().position(|&b| b == STX_V2 || b == STX_V1);
        match start {
            None => {
                stats.garbage_bytes += self.buf.len() as u64;
                self.buf.clear();
                return false;
            }
            Some(0) => {}
            Some(n) => {
                stats.garbage_bytes += n as u64;
                self.buf.drain(..n);
            }
        }
        true
    }

    /// Reads the header of the frame at the start of the buffer (which holds a start marker
    /// there) and tells where the frame ends, if all of it is in the buffer.
    fn cut(&self) -> Cut {
        let v2 = self.buf[0] == STX_V2;
        let header_len = if v2 { V2_HEADER } else { V1_HEADER };
        if self.buf.len() < header_len {
            return Cut::Incomplete;
        }
        let len = usize::from(self.buf[1]);
        let (signed, id) = if v2 {
            let incompat = self.buf[2];
            if incompat & !FLAG_SIGNED != 0 {
                return Cut::Unreadable;
            }
            let id = u32::from(self.buf[7])
                | (u32::from(self.buf[8]) << 8)
                | (u32::from(self.buf[9]) << 16);
            (incompat & FLAG_SIGNED != 0, id)
        } else {
            (false, u32::from(self.buf[5]))
        };
        let total = header_len + len + 2 + if signed { SIGNATURE_LEN } else { 0 };
        if self.buf.len() < total {
            return Cut::Incomplete;
        }
        Cut::Frame(Frame {
            v2,
            signed,
            id,
            header_len,
            body_end: header_len + len,
            total,
        })
    }

    /// Drops `frame`, whose message id is outside the common dialect: whole and counted as an
    /// unknown id if a start marker or the end of the input follows it, else only its first
    /// byte, counted as a CRC error.
    fn skip_unknown(&mut self, frame: &Frame, stats: &mut LinkStats) {
        let total = frame.total;
        // Without CRC_EXTRA the checksum cannot be checked. Trust the length only if a
        // start marker (or the end of the input so far) follows the frame: then it is an
        // unknown message, skipped whole. Otherwise it is a corrupt or truncated header
        // (counted with the CRC errors) and we resync one byte on, so a good frame
        // behind it is never swallowed.
        let framed =
            self.buf.len() == total || matches!(self.buf.get(total), Some(&STX_V2) | Some(&STX_V1));
        if framed {
            stats.unknown_ids += 1;
            self.buf.drain(..total);
        } else {
            stats.crc_errors += 1;
            self.buf.drain(..1);
        }
    }

    /// Does the checksum `frame` carries match its bytes (its message id known)?
    fn crc_matches(&self, frame: &Frame) -> bool {
        let body_end = frame.body_end;
        let got = u16::from_le_bytes([self.buf[body_end], self.buf[body_end + 1]]);
        let want = crc(&self.buf[1..body_end], MavMessage::extra_crc(frame.id));
        got == want
    }

    /// With a key: checks the signature of `frame` (which advances its signing stream) and,
    /// if it is refused, counts why, keeps it for [`FrameParser::take_refused`], drops the
    /// frame and returns true. Without a key: false.
    fn refuse_by_signature(&mut self, frame: &Frame, stats: &mut LinkStats) -> bool {
        let Some(v) = &mut self.verifier else {
            return false;
        };
        let Err(why) = v.check(&self.buf[..frame.total], self.clock) else {
            return false;
        };
        match why {
            Rejection::Unsigned => stats.unsigned_dropped += 1,
            Rejection::BadSignature => stats.bad_signatures += 1,
            Rejection::Replayed => stats.replayed_frames += 1,
        }
        let (system_id, component_id) = if frame.v2 {
            (self.buf[5], self.buf[6])
        } else {
            (self.buf[3], self.buf[4])
        };
        self.refused = Some(Refused {
            why,
            system_id,
            component_id,
        });
        self.buf.drain(..frame.total);
        true
    }

    /// Drops `frame` (checksum and signature good) from the buffer and decodes its payload:
    /// the message, counted as received, or `None` with the unknown id or parse error counted.
    fn decode(&mut self, frame: &Frame, stats: &mut LinkStats) -> Option<Received> {
        let v2 = frame.v2;
        let version = if v2 {
            MavlinkVersion::V2
        } else {
            MavlinkVersion::V1
        };
        let header = if v2 {
            MavHeader {
                sequence: self.buf[4],
                system_id: u32::from(self.buf[5]),
                component_id: self.buf[6],
            }
        } else {
            MavHeader {
                sequence: self.buf[2],
                system_id: u32::from(self.buf[3]),
                component_id: self.buf[4],
            }
        };
        let parsed = MavMessage::parse(
            version,
            frame.id,
            &self.buf[frame.header_len..frame.body_end],
        );
        self.buf.drain(..frame.total);
        match parsed {
            Ok(msg) => {
                stats.frames_rx += 1;
                stats.v1_frames += u64::from(!v2);
                stats.signed_frames += u64::from(frame.signed);
                Some(Received {
                    header,
                    msg,
                    version,
                })
            }
            Err(mavlink::error::ParserError::UnknownMessage { .. }) => {
                stats.unknown_ids += 1;
                None
            }
            Err(_) => {
                stats.parse_errors += 1;
                None
            }
        }
    }
}

/// Where a frame at the start of a [`FrameParser`]'s buffer ends, as its header tells.
#[derive(Debug, Clone, Copy)]
struct Frame {
    /// MAVLink 2 (else 1).
    v2: bool,
    /// Has a signature (MAVLink 2 only).
    signed: bool,
    /// Message id.
    id: u32,
    /// Bytes before the payload.
    header_len: usize,
    /// Offset of the checksum (the end of the payload).
    body_end: usize,
    /// Bytes in the whole frame, checksum and signature included.
    total: usize,
}

/// What the bytes from a start marker on are, by their header.
#[derive(Debug, Clone, Copy)]
enum Cut {
    /// Not all of the frame is in the buffer yet.
    Incomplete,
    /// A MAVLink 2 header with an unknown incompatibility flag.
    Unreadable,
    /// A whole frame.
    Frame(Frame),
}

/// MAVLink 2 encoder for one sender (system, component) with its own sequence counter.
#[derive(Debug, Clone)]
pub struct Encoder {
    /// Our system id.
    pub system_id: u8,
    /// Our component id.
    pub component_id: u8,
    seq: u8,
    signer: Option<Signer>,
    clock: u64,
}

impl Encoder {
    /// An encoder sending as `system_id`/`component_id`, sequence from 0, unsigned.
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self {
            system_id,
            component_id,
            seq: 0,
            signer: None,
            clock: 0,
        }
    }

    /// The same, signing every frame with `key` as link `link_id`.
    pub fn signed(system_id: u8, component_id: u8, key: SecretKey, link_id: u8) -> Self {
        Self {
            signer: Some(Signer::new(key, link_id)),
            ..Self::new(system_id, component_id)
        }
    }

    /// Sets the signing clock (as [`FrameParser::set_clock`]); only a signing encoder reads it.
    pub fn set_clock(&mut self, now: u64) {
        self.clock = now;
    }

    /// One MAVLink 2 frame (payload trailing zeros truncated as the spec requires), signed if
    /// the encoder has a key.
    pub fn encode(&mut self, msg: &MavMessage) -> Vec<u8> {
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let mut raw = MAVLinkV2MessageRaw::new();
        match &mut self.signer {
            Some(signer) => {
                raw.serialize_message_for_signing(header, msg);
                signer.sign(&mut raw, self.clock);
            }
            None => raw.serialize_message(header, msg),
        }
        raw.raw_bytes().to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, MavMessage};

    fn hb() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA::default())
    }

    fn frames(n: usize) -> Vec<Vec<u8>> {
        let mut e = Encoder::new(1, 1);
        (0..n).map(|_| e.encode(&hb())).collect()
    }

    #[test]
    fn good_frames_decode_in_any_chunking() {
        let bytes: Vec<u8> = frames(5).concat();
        for chunk in [1, 2, 7, 1000] {
            let (mut p, mut s) = (FrameParser::new(), LinkStats::default());
            let mut n = 0;
            for c in bytes.chunks(chunk) {
                p.push(c, &mut s);
                while let Some(r) = p.next(&mut s) {
                    assert_eq!(r.header.sequence as usize, n);
                    n += 1;
                }
            }
            assert_eq!(n, 5);
            assert_eq!(s.errors(), 0);
        }
    }

    #[test]
    fn garbage_crc_unknown_are_counted_and_good_frames_survive() {
        let f = frames(3);
        let mut bad_crc = f[1].clone();
        let last = bad_crc.len() - 1;
        bad_crc[last] ^= 0xFF;
        let mut unknown = f[2].clone();
        unknown[7] = 0xAB;
        unknown[8] = 0xCD; // id 0x00CDAB
        let mut input = vec![0x00, 0x11, 0x22];
        input.extend(&f[0]);
        input.extend(&bad_crc);
        input.extend(&unknown);
        input.extend(&f[0]);
        let (mut p, mut s) = (FrameParser::new(), LinkStats::default());
        p.push(&input, &mut s);
        let mut got = 0;
        while p.next(&mut s).is_some() {
            got += 1;
        }
        assert_eq!(got, 2);
        assert_eq!(s.crc_errors, 1);
        assert_eq!(s.unknown_ids, 1);
        assert!(s.garbage_bytes >= 3);
    }

    #[test]
    fn truncated_tail_is_counted() {
        let f = frames(1);
        let (mut p, mut s) = (FrameParser::new(), LinkStats::default());
        p.push(&f[0][..f[0].len() - 3], &mut s);
        assert!(p.next(&mut s).is_none());
        p.end_of_input(&mut s);
        assert_eq!(s.truncated_frames, 1);
    }

    #[test]
    fn a_signing_parser_takes_only_frames_signed_with_its_key() {
        use crate::signing::SecretKey;
        let now = 40_000_000_000;
        let key = SecretKey::new([5; 32]);
        let mut good = Encoder::signed(1, 1, key.clone(), 2);
        good.set_clock(now);
        let mut forger = Encoder::signed(1, 1, SecretKey::new([6; 32]), 2);
        forger.set_clock(now + 100); // newer than the stream's last: refused for its signature
        let first = good.encode(&hb());
        let mut input = first.clone();
        input.extend(Encoder::new(1, 1).encode(&hb())); // unsigned
        input.extend(forger.encode(&hb())); // wrong key
        input.extend(good.encode(&hb()));
        input.extend(&first); // replayed
        let (mut p, mut s) = (FrameParser::signed(key.clone()), LinkStats::default());
        p.set_clock(now);
        p.push(&input, &mut s);
        let mut seqs = Vec::new();
        while let Some(r) = p.next(&mut s) {
            seqs.push(r.header.sequence);
        }
        assert_eq!(seqs, [0, 1], "the two good frames, in order");
        assert_eq!(
            (
                s.unsigned_dropped,
                s.bad_signatures,
                s.replayed_frames,
                s.signed_frames
            ),
            (1, 1, 1, 2)
        );
        assert_eq!(s.errors(), 3);
        assert_eq!(p.take_refused().map(|r| r.why), Some(Rejection::Replayed));
        // a new connection keeps the streams: the replay is still one
        p.reset();
        p.push(&first, &mut s);
        assert!(p.next(&mut s).is_none());
        assert_eq!(s.replayed_frames, 2);
        // without a key the same bytes are all read (signatures unchecked)
        let (mut p, mut s) = (FrameParser::new(), LinkStats::default());
        p.push(&input, &mut s);
        let mut n = 0;
        while p.next(&mut s).is_some() {
            n += 1;
        }
        assert_eq!((n, s.signed_frames, s.errors()), (5, 4, 0));
    }

    proptest::proptest! {
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..2000)) {
            let (mut p, mut s) = (FrameParser::new(), LinkStats::default());
            p.push(&bytes, &mut s);
            while p.next(&mut s).is_some() {}
            p.end_of_input(&mut s);
        }
    }
}
