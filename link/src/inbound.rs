//! The autopilot's MAVLink stream in: framing, CRC, signature, and the few messages pilotage
//! reads (HEARTBEAT, ATTITUDE, ALTITUDE, GLOBAL_POSITION_INT, GPS_RAW_INT, TIMESYNC).
//!
//! [`Parser`] takes bytes as they come (a serial or TCP stream in any chunks, or UDP
//! datagrams) and never fails: garbage bytes, truncated frames, wrong CRCs, unknown message
//! ids (ArduPilot's and PX4's own dialects), frames with incompatibility flags it does not know
//! and, when a key is set, unsigned frames and wrong signatures are each skipped and counted in
//! [`Counters`]. Frames of MAVLink 1 and 2 are read. The buffer holds at most one frame
//! (280 bytes) beyond what has been parsed, so a flood costs time, never memory.

use ::mavlink::dialects::common::MavMessage;
use ::mavlink::{MAVLinkV2MessageRaw, MavlinkVersion, Message, SigningConfig, SigningData};

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const IFLAG_SIGNED: u8 = 0x01;
const SIGNATURE_LEN: usize = 13;
/// The longest frame: MAVLink 2 header 10, payload 255, CRC 2, signature 13.
pub const MAX_FRAME: usize = 280;

/// What the parser skipped and why, and what it read.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    pub bytes: u64,
    /// Frames whose CRC held, of a known message id, accepted (signature checked when
    /// required).
    pub frames: u64,
    pub v1_frames: u64,
    /// Bytes outside any frame (noise before a start marker, or a false start skipped).
    pub garbage_bytes: u64,
    pub crc_errors: u64,
    /// Frames of a message id the common dialect does not have, skipped whole.
    pub unknown_ids: u64,
    /// Frames with an incompatibility flag other than signing: not readable, skipped.
    pub unknown_flags: u64,
    /// Datagrams that ended inside a frame (its bytes count as garbage).
    pub truncated: u64,
    /// Known ids whose payload did not decode (an enum value out of range, for example).
    pub undecodable: u64,
    /// With a key: frames whose signature failed, and unsigned frames (MAVLink 1 included).
    pub bad_signatures: u64,
    pub unsigned_rejected: u64,
    /// Frames missing by the senders' sequence numbers, per sender.
    pub sequence_gaps: u64,
}

/// One accepted message and its header.
#[derive(Debug, Clone, PartialEq)]
pub struct Received {
    pub system_id: u8,
    pub component_id: u8,
    pub sequence: u8,
    pub signed: bool,
    pub version: MavlinkVersion,
    pub message: MavMessage,
}

/// The stream parser.
pub struct Parser {
    buf: Vec<u8>,
    signing: Option<SigningData>,
    counters: Counters,
    last_sequence: std::collections::HashMap<(u8, u8), u8>,
    /// A start marker whose frame the datagram's end cut off, with no frame read after it.
    cut_off: bool,
}

enum Step {
    /// Need more bytes.
    More,
    /// Not a frame here: skip one byte.
    Skip,
    /// A frame of this length, accepted or rejected (counted).
    Frame(usize, Option<Box<Received>>),
}

impl Parser {
    /// A parser; with `key`, only frames signed with it are accepted.
    pub fn new(key: Option<[u8; 32]>) -> Self {
        Self {
            buf: Vec::with_capacity(2 * MAX_FRAME),
            signing: key.map(|k| SigningData::from_config(SigningConfig::new(k, 0, false, false))),
            counters: Counters::default(),
            last_sequence: Default::default(),
            cut_off: false,
        }
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// Bytes of a stream (any chunking); the accepted messages are appended to `out`.
    pub fn push(&mut self, bytes: &[u8], out: &mut Vec<Received>) {
        self.counters.bytes += bytes.len() as u64;
        let mut rest = bytes;
        while !rest.is_empty() {
            let room = (2 * MAX_FRAME - self.buf.len()).max(1);
            let (now, later) = rest.split_at(room.min(rest.len()));
            self.buf.extend_from_slice(now);
            rest = later;
            self.drain(out, false);
        }
    }

    /// One UDP datagram: like [`Parser::push`], and whatever is left at its end is a frame
    /// cut off (counted as truncated) or garbage.
    pub fn datagram(&mut self, bytes: &[u8], out: &mut Vec<Received>) {
        self.push(bytes, out);
        self.drain(out, true);
        debug_assert!(self.buf.is_empty());
        self.buf.clear();
        if std::mem::take(&mut self.cut_off) {
            self.counters.truncated += 1;
        }
    }

    fn drain(&mut self, out: &mut Vec<Received>, at_end: bool) {
        let mut start = 0;
        loop {
            let b = &self.buf[start..];
            let Some(stx) = b.iter().position(|&c| c == STX_V1 || c == STX_V2) else {
                self.counters.garbage_bytes += b.len() as u64;
                start = self.buf.len();
                break;
            };
            self.counters.garbage_bytes += stx as u64;
            start += stx;
            match self.step(start, at_end) {
                Step::More => break,
                Step::Skip => {
                    self.counters.garbage_bytes += 1;
                    start += 1;
                }
                Step::Frame(len, got) => {
                    start += len;
                    if let Some(r) = got {
                        out.push(*r);
                    }
                }
            }
        }
        self.buf.drain(..start);
    }

    /// The frame at `at` in the buffer (which starts with a start marker).
    fn step(&mut self, at: usize, at_end: bool) -> Step {
        let b = &self.buf[at..];
        let v2 = b[0] == STX_V2;
        let header = if v2 { 10 } else { 6 };
        // At a datagram's end a frame that does not fit is cut off, or a false start: its
        // bytes are skipped one by one (any frame after it is still found).
        let short = |cut_off: &mut bool| {
            if at_end {
                *cut_off = true;
                Step::Skip
            } else {
                Step::More
            }
        };
        if b.len() < header {
            return short(&mut self.cut_off);
        }
        let len = usize::from(b[1]);
        let flags = if v2 { b[2] } else { 0 };
        let total = header + len + 2 + if flags & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 };
        if b.len() < total {
            return short(&mut self.cut_off);
        }
        let (seq, sys, comp, id) = if v2 {
            (b[4], b[5], b[6], u32::from_le_bytes([b[7], b[8], b[9], 0]))
        } else {
            (b[2], b[3], b[4], u32::from(b[5]))
        };
        let frame = &b[..total];
        if MavMessage::default_message_from_id(id).is_none() {
            // No CRC extra to check it by: skipped whole only where a frame plausibly ends
            // (the next byte a start marker, or the datagram's end) and no frame that checks
            // out starts inside it; else a false start.
            if (1..total).any(|k| known_frame_at(&b[k..])) {
                return Step::Skip;
            }
            return match b.get(total) {
                Some(&c) if c == STX_V1 || c == STX_V2 => {
                    self.counters.unknown_ids += 1;
                    Step::Frame(total, None)
                }
                Some(_) => Step::Skip,
                None if at_end => {
                    self.counters.unknown_ids += 1;
                    Step::Frame(total, None)
                }
                None => Step::More,
            };
        }
        let crc_at = header + len;
        let crc = u16::from_le_bytes([frame[crc_at], frame[crc_at + 1]]);
        if ::mavlink::calculate_crc(&frame[1..crc_at], MavMessage::extra_crc(id)) != crc {
            self.counters.crc_errors += 1;
            return Step::Skip;
        }
        if flags & !IFLAG_SIGNED != 0 {
            self.counters.unknown_flags += 1;
            return Step::Frame(total, None);
        }
        let signed = flags & IFLAG_SIGNED != 0;
        if let Some(s) = &self.signing {
            if !signed {
                self.counters.unsigned_rejected += 1;
                return Step::Frame(total, None);
            }
            let mut raw = MAVLinkV2MessageRaw::new();
            raw.as_mut_slice()[..total].copy_from_slice(frame);
            if !s.verify_signature(&raw) {
                self.counters.bad_signatures += 1;
                return Step::Frame(total, None);
            }
        }
        let version = if v2 { MavlinkVersion::V2 } else { MavlinkVersion::V1 };
        let message = match MavMessage::parse(version, id, &frame[header..header + len]) {
            Ok(m) => m,
            Err(_) => {
                self.counters.undecodable += 1;
                return Step::Frame(total, None);
            }
        };
        if let Some(last) = self.last_sequence.insert((sys, comp), seq) {
            // A step back (a duplicate or a reordered datagram) is not a gap.
            let missing = seq.wrapping_sub(last).wrapping_sub(1);
            if missing < 128 {
                self.counters.sequence_gaps += u64::from(missing);
            }
        }
        self.counters.frames += 1;
        self.counters.v1_frames += u64::from(!v2);
        self.cut_off = false;
        Step::Frame(
            total,
            Some(Box::new(Received {
                system_id: sys,
                component_id: comp,
                sequence: seq,
                signed,
                version,
                message,
            })),
        )
    }
}

/// Whether a complete frame of a known id with a valid CRC starts at `b[0]`.
fn known_frame_at(b: &[u8]) -> bool {
    let v2 = match b.first() {
        Some(&STX_V2) => true,
        Some(&STX_V1) => false,
        _ => return false,
    };
    let header = if v2 { 10 } else { 6 };
    if b.len() < header {
        return false;
    }
    let len = usize::from(b[1]);
    let id = if v2 { u32::from_le_bytes([b[7], b[8], b[9], 0]) } else { u32::from(b[5]) };
    let crc_at = header + len;
    if b.len() < crc_at + 2 || MavMessage::default_message_from_id(id).is_none() {
        return false;
    }
    ::mavlink::calculate_crc(&b[1..crc_at], MavMessage::extra_crc(id))
        == u16::from_le_bytes([b[crc_at], b[crc_at + 1]])
}
