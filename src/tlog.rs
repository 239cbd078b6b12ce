//! Telemetry logs (.tlog): a streaming reader that survives corruption, and a writer.
//!
//! A .tlog is what ground stations (MAVProxy, Mission Planner, QGroundControl) record: a plain
//! concatenation of records, each
//!
//! ```text
//! u64 big-endian: receive time, µs since the Unix epoch
//! one raw MAVLink frame: v1 (STX 0xFE) or v2 (STX 0xFD, 13 signature bytes more when
//!                        incompat_flags & 0x01)
//! ```
//!
//! with no file header, index or record length. [`TlogReader`] frames it itself (sans-IO: the
//! framing core only ever looks at a byte slice; the reader refills a fixed 64 KiB buffer
//! from any [`Read`], so memory does not grow with the file), checks every frame's CRC with the
//! dialect's CRC_EXTRA and parses the payload with the `mavlink` crate. Frames that fail are
//! reported as [`TlogItem::Skipped`] with a [`TlogSkip`] reason and the reader resynchronises on
//! the next CRC-valid frame whose timestamp is within a day of the last good one (or, when the
//! clock has jumped, one that is followed by a second valid frame), so one bad byte costs one
//! frame, not the file.
//!
//! MAVLink 2 signatures are skipped over, not verified: a log has no key, and a signed frame's
//! CRC still protects its content.
//!
//! The `mavlink` crate's own `IFLAG_SYSID32` (incompat flag 0x02, 32-bit system id; not part of
//! the MAVLink standard) is accepted as that crate writes it, so that what [`TlogWriter`] writes
//! reads back.

use std::io::{self, Read, Write};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::ParserError;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// Bytes of the record timestamp that precedes every frame.
const TS_LEN: usize = 8;
/// MAVLink 1 start-of-frame marker.
const STX_V1: u8 = 0xFE;
/// MAVLink 2 start-of-frame marker.
const STX_V2: u8 = 0xFD;
/// MAVLink 1 header after STX: len, seq, sysid, compid, msgid.
const V1_HEADER_LEN: usize = 5;
/// MAVLink 2 header after STX: len, incompat, compat, seq, sysid, compid, msgid (3 bytes).
const V2_HEADER_LEN: usize = 9;
/// Extra header bytes when the `mavlink` crate's 32-bit system id flag is set.
const V2_SYSID32_EXTRA: usize = 3;
/// MAVLink 2 signed-frame flag.
const IFLAG_SIGNED: u8 = 0x01;
/// The `mavlink` crate's 32-bit system id flag.
const IFLAG_SYSID32: u8 = 0x02;
/// Incompatibility flags this reader understands; a frame with any other is not one.
const SUPPORTED_IFLAGS: u8 = IFLAG_SIGNED | IFLAG_SYSID32;
/// MAVLink 2 signature: link id (1), timestamp (6), signature (6).
const SIGNATURE_LEN: usize = 13;
/// CRC bytes.
const CRC_LEN: usize = 2;
/// Largest frame: STX + v2 header with 32-bit sysid + 255 payload + CRC + signature.
const MAX_FRAME_LEN: usize = 1 + V2_HEADER_LEN + V2_SYSID32_EXTRA + 255 + CRC_LEN + SIGNATURE_LEN;
/// A resynchronisation candidate's timestamp must be this close to the last good one (1 day, µs).
const PLAUSIBLE_WINDOW_US: u64 = 86_400 * 1_000_000;
/// Size of the reader's refill buffer (bytes); memory use is bounded by it.
pub const READ_BUFFER_BYTES: usize = 64 * 1024;

/// One good record of a .tlog: when the ground station received it, who sent it, and what.
#[derive(Debug, Clone, PartialEq)]
pub struct TlogRecord {
    /// Receive time stamped by the logger, µs since the Unix epoch (the ground station's clock,
    /// not the vehicle's).
    pub unix_us: u64,
    /// Sender and sequence number from the frame header.
    pub header: MavHeader,
    /// The parsed message.
    pub message: MavMessage,
}

/// What the reader yields: a record, or a note that some bytes could not be used.
// Records are nearly every item; boxing them would cost an allocation per frame.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum TlogItem {
    /// A CRC-valid, parsed record.
    Record(TlogRecord),
    /// Bytes that did not make a record, and why.
    Skipped(TlogSkip),
}

/// Why bytes of a .tlog were skipped; one per skipped frame or resynchronisation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TlogSkip {
    /// A plausible record start whose frame failed its CRC (or whose header was impossible).
    BadCrc,
    /// A well-delimited frame whose message id is not in the ardupilotmega dialect.
    UnknownMessage,
    /// A frame cut off by the end of the input.
    Truncated,
    /// Bytes that are not a record start; counted once per resynchronisation.
    Garbage,
    /// A CRC-valid frame of a known message whose payload the dialect rejects (e.g. an enum value
    /// newer than the dialect). Addition to the original interface.
    InvalidPayload,
}

impl TlogSkip {
    /// The name used in summaries (snake case, as serialised).
    pub fn as_str(self) -> &'static str {
        match self {
            TlogSkip::BadCrc => "bad_crc",
            TlogSkip::UnknownMessage => "unknown_message",
            TlogSkip::Truncated => "truncated",
            TlogSkip::Garbage => "garbage",
            TlogSkip::InvalidPayload => "invalid_payload",
        }
    }
}

/// What the framer wants the reader to do next.
#[allow(clippy::large_enum_variant)] // as TlogItem: moved once per record, never stored
#[derive(Debug)]
enum Step {
    /// The slice ends inside a record and more input may come.
    NeedMore,
    /// The input is exhausted.
    End,
    /// Drop `consumed` bytes silently (resynchronisation in progress).
    Consumed(usize),
    /// Drop `consumed` bytes and yield `item`.
    Item { consumed: usize, item: TlogItem },
}

/// How a frame starting at its STX byte looks.
#[derive(Debug)]
enum FrameCheck {
    /// More bytes are needed to see the whole frame.
    NeedMore,
    /// The frame would extend past the end of the input.
    PastEof,
    /// Not a frame: unsupported incompatibility flags.
    BadHeader,
    /// A delimited frame; `crc_ok` says whether it checks.
    Frame(FrameInfo),
}

/// A delimited frame inside a slice that starts at its STX byte.
#[derive(Debug, Clone, Copy)]
struct FrameInfo {
    version: MavlinkVersion,
    /// Whole frame length including STX, CRC and any signature.
    len: usize,
    /// Offset of the payload from STX.
    payload_start: usize,
    payload_len: usize,
    msg_id: u32,
    header: MavHeader,
    crc_ok: bool,
}

/// CRC-16/MCRF4XX table (reflected polynomial 0x8408, as MAVLink's `crc_accumulate`).
const CRC_TABLE: [u16; 256] = {
    let mut table = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = i as u16;
        let mut bit = 0;
        while bit < 8 {
            crc = if crc & 1 != 0 { (crc >> 1) ^ 0x8408 } else { crc >> 1 };
            bit += 1;
        }
        table[i] = crc;
        i += 1;
    }
    table
};

/// MAVLink frame checksum of `data` (header and payload, without STX) followed by `extra`
/// (the message's CRC_EXTRA); same value as `mavlink::calculate_crc`, table-driven.
fn mavlink_crc(data: &[u8], extra: u8) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in data {
        crc = (crc >> 8) ^ CRC_TABLE[usize::from((crc as u8) ^ b)];
    }
    (crc >> 8) ^ CRC_TABLE[usize::from((crc as u8) ^ extra)]
}

/// Looks at one frame that starts at `f[0]` (an STX byte) without copying it.
fn check_frame(f: &[u8], eof: bool) -> FrameCheck {
    let short = || {
        if eof { FrameCheck::PastEof } else { FrameCheck::NeedMore }
    };
    if f.len() < 3 {
        return short();
    }
    let payload_len = usize::from(f[1]);
    let (version, header_len, sig_len) = match f[0] {
        STX_V1 => (MavlinkVersion::V1, V1_HEADER_LEN, 0),
        _ => {
            let iflags = f[2];
            if iflags & !SUPPORTED_IFLAGS != 0 {
                return FrameCheck::BadHeader;
            }
            let extra = if iflags & IFLAG_SYSID32 != 0 {
                V2_SYSID32_EXTRA
            } else {
                0
            };
            let sig = if iflags & IFLAG_SIGNED != 0 { SIGNATURE_LEN } else { 0 };
            (MavlinkVersion::V2, V2_HEADER_LEN + extra, sig)
        }
    };
    let payload_start = 1 + header_len;
    let crc_at = payload_start + payload_len;
    let len = crc_at + CRC_LEN + sig_len;
    if f.len() < len {
        return short();
    }
    let (header, msg_id) = match version {
        MavlinkVersion::V1 => (
            MavHeader {
                sequence: f[2],
                system_id: u32::from(f[3]),
                component_id: f[4],
            },
            u32::from(f[5]),
        ),
        MavlinkVersion::V2 => {
            if header_len > V2_HEADER_LEN {
                (
                    MavHeader {
                        sequence: f[4],
                        system_id: u32::from_le_bytes([f[5], f[6], f[7], f[8]]),
                        component_id: f[9],
                    },
                    u32::from_le_bytes([f[10], f[11], f[12], 0]),
                )
            } else {
                (
                    MavHeader {
                        sequence: f[4],
                        system_id: u32::from(f[5]),
                        component_id: f[6],
                    },
                    u32::from_le_bytes([f[7], f[8], f[9], 0]),
                )
            }
        }
    };
    let expected = u16::from_le_bytes([f[crc_at], f[crc_at + 1]]);
    let crc_ok = mavlink_crc(&f[1..crc_at], MavMessage::extra_crc(msg_id)) == expected;
    FrameCheck::Frame(FrameInfo {
        version,
        len,
        payload_start,
        payload_len,
        msg_id,
        header,
        crc_ok,
    })
}

/// True when `msg_id` is not in the ardupilotmega dialect (only asked on the rare CRC-failure
/// path: the generated `extra_crc` answers 0 for unknown ids, which a real message may also have).
fn is_unknown_id(msg_id: u32) -> bool {
    MavMessage::default_message_from_id(msg_id).is_none()
}

/// Sans-IO .tlog framing: turns a byte slice into records and skips, keeping only the state
/// needed between calls (last good timestamp, whether a resynchronisation is in progress).
#[derive(Debug, Default, Clone)]
struct Framer {
    /// Timestamp of the last CRC-valid record (µs since the Unix epoch).
    last_good_unix_us: Option<u64>,
    /// A skip was reported; drop bytes silently until the next valid record.
    resyncing: bool,
}

impl Framer {
    /// Whether `unix_us` could be the timestamp of the record after the last good one.
    fn plausible(&self, unix_us: u64) -> bool {
        self.last_good_unix_us
            .is_none_or(|t| t.abs_diff(unix_us) <= PLAUSIBLE_WINDOW_US)
    }

    /// Whether `buf[at..]` starts with a plausible (timestamp, STX) pair; `None` if too short.
    fn plausible_start(&self, buf: &[u8], at: usize) -> Option<bool> {
        let rec = buf.get(at..at + TS_LEN + 1)?;
        let ts = read_ts(rec);
        Some(matches!(rec[TS_LEN], STX_V1 | STX_V2) && self.plausible(ts))
    }

    /// Decides what to do with `buf`, which starts where the previous step left off; `eof` says
    /// no bytes will follow `buf`.
    fn step(&mut self, buf: &[u8], eof: bool) -> Step {
        if buf.is_empty() {
            return if eof { Step::End } else { Step::NeedMore };
        }
        if self.resyncing {
            return self.resync(buf, eof);
        }
        if buf.len() < TS_LEN + 1 {
            return if eof {
                self.resyncing = true;
                Step::Item {
                    consumed: buf.len(),
                    item: TlogItem::Skipped(TlogSkip::Truncated),
                }
            } else {
                Step::NeedMore
            };
        }
        let ts = read_ts(buf);
        let plausible = self.plausible(ts);
        if !matches!(buf[TS_LEN], STX_V1 | STX_V2) {
            return self.skip(TlogSkip::Garbage);
        }
        let info = match check_frame(&buf[TS_LEN..], eof) {
            FrameCheck::NeedMore => return Step::NeedMore,
            FrameCheck::PastEof => return self.skip(TlogSkip::Truncated),
            FrameCheck::BadHeader => {
                return self.skip(if plausible { TlogSkip::BadCrc } else { TlogSkip::Garbage });
            }
            FrameCheck::Frame(info) => info,
        };
        let consumed = TS_LEN + info.len;
        if info.crc_ok {
            // In step, a CRC-valid frame is accepted whatever its timestamp: the logger's clock
            // may jump, and only resynchronisation needs the timestamp as evidence.
            self.last_good_unix_us = Some(ts);
            let payload = &buf[TS_LEN + info.payload_start..][..info.payload_len];
            let item = match MavMessage::parse(info.version, info.msg_id, payload) {
                Ok(message) => TlogItem::Record(TlogRecord {
                    unix_us: ts,
                    header: info.header,
                    message,
                }),
                Err(ParserError::UnknownMessage { .. }) => TlogItem::Skipped(TlogSkip::UnknownMessage),
                Err(_) => TlogItem::Skipped(TlogSkip::InvalidPayload),
            };
            return Step::Item { consumed, item };
        }
        if plausible && is_unknown_id(info.msg_id) {
            // Its CRC cannot be checked; accept the frame boundary if the next record starts
            // right after it (or the input ends there).
            let next_ok = match self.plausible_start(buf, consumed) {
                Some(ok) => ok,
                None if eof => buf.len() == consumed,
                None => return Step::NeedMore,
            };
            if next_ok {
                return Step::Item {
                    consumed,
                    item: TlogItem::Skipped(TlogSkip::UnknownMessage),
                };
            }
        }
        self.skip(if plausible { TlogSkip::BadCrc } else { TlogSkip::Garbage })
    }

    /// Reports `why`, drops the first byte and starts resynchronising.
    fn skip(&mut self, why: TlogSkip) -> Step {
        self.resyncing = true;
        Step::Item {
            consumed: 1,
            item: TlogItem::Skipped(why),
        }
    }

    /// Scans `buf` for the next plausible (timestamp, STX) pair that starts a CRC-valid frame of a
    /// known message; drops everything before it silently.
    fn resync(&mut self, buf: &[u8], eof: bool) -> Step {
        let mut at = 0;
        while at + TS_LEN < buf.len() {
            let Some(off) = buf[at + TS_LEN..].iter().position(|&b| b == STX_V1 || b == STX_V2) else {
                at = buf.len() - TS_LEN;
                break;
            };
            at += off;
            let found = match check_frame(&buf[at + TS_LEN..], eof) {
                FrameCheck::NeedMore => return consumed_or_need_more(at),
                FrameCheck::Frame(info) if info.crc_ok && !is_unknown_id(info.msg_id) => {
                    if self.plausible(read_ts(&buf[at..])) {
                        true
                    } else {
                        // The timestamp is not near the last good one: the logger's clock may
                        // have jumped, or the last good timestamp itself was damaged (timestamps
                        // have no CRC). Accept only if the next record is a valid frame too.
                        match valid_frame_at(buf, at + TS_LEN + info.len, eof) {
                            Some(ok) => ok,
                            None => return consumed_or_need_more(at),
                        }
                    }
                }
                _ => false,
            };
            if found {
                self.resyncing = false;
                return if at == 0 {
                    self.step(buf, eof)
                } else {
                    Step::Consumed(at)
                };
            }
            at += 1;
        }
        if eof {
            Step::Consumed(buf.len())
        } else {
            consumed_or_need_more(at)
        }
    }
}

/// Whether a record at `buf[at..]` holds a CRC-valid frame of a known message (its timestamp
/// is not judged); `None` when more input is needed to tell.
fn valid_frame_at(buf: &[u8], at: usize, eof: bool) -> Option<bool> {
    let Some(&stx) = buf.get(at + TS_LEN) else {
        return if eof { Some(false) } else { None };
    };
    if !matches!(stx, STX_V1 | STX_V2) {
        return Some(false);
    }
    match check_frame(&buf[at + TS_LEN..], eof) {
        FrameCheck::NeedMore => None,
        FrameCheck::Frame(info) => Some(info.crc_ok && !is_unknown_id(info.msg_id)),
        FrameCheck::PastEof | FrameCheck::BadHeader => Some(false),
    }
}

/// `Consumed(n)` when there is something to drop, else `NeedMore`.
fn consumed_or_need_more(n: usize) -> Step {
    if n == 0 { Step::NeedMore } else { Step::Consumed(n) }
}

/// The big-endian record timestamp at the start of `b` (at least 8 bytes).
fn read_ts(b: &[u8]) -> u64 {
    let mut ts = [0u8; TS_LEN];
    ts.copy_from_slice(&b[..TS_LEN]);
    u64::from_be_bytes(ts)
}

/// Streaming .tlog reader: an iterator of records and skips over any [`Read`], in bounded memory.
///
/// Yields `Err` only for I/O errors of the source; malformed bytes become
/// [`TlogItem::Skipped`]. Wrap a file in nothing: the reader buffers itself.
pub struct TlogReader<R: Read> {
    source: R,
    buf: Box<[u8]>,
    start: usize,
    end: usize,
    eof: bool,
    framer: Framer,
    bytes_read: u64,
    bytes_consumed: u64,
}

impl<R: Read> TlogReader<R> {
    /// A reader over `source` with a [`READ_BUFFER_BYTES`] buffer.
    pub fn new(source: R) -> Self {
        Self {
            source,
            buf: vec![0u8; READ_BUFFER_BYTES].into_boxed_slice(),
            start: 0,
            end: 0,
            eof: false,
            framer: Framer::default(),
            bytes_read: 0,
            bytes_consumed: 0,
        }
    }

    /// Bytes pulled from the source so far (for progress reports; runs ahead of what was yielded
    /// by at most the buffer size).
    pub fn bytes_read(&self) -> u64 {
        self.bytes_read
    }

    /// Bytes of the input accounted for by the items yielded so far (the offset just past the last
    /// item).
    pub fn bytes_consumed(&self) -> u64 {
        self.bytes_consumed
    }

    /// The source back, dropping any bytes buffered but not yet yielded.
    pub fn into_inner(self) -> R {
        self.source
    }

    fn advance(&mut self, n: usize) {
        self.start += n;
        self.bytes_consumed += n as u64;
        if self.start == self.end {
            self.start = 0;
            self.end = 0;
        }
    }

    /// Moves the unread bytes to the front and reads more after them.
    fn fill(&mut self) -> io::Result<()> {
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        if self.end == self.buf.len() {
            // The framer never needs more than one record (< 300 bytes) to decide.
            return Err(io::Error::other("tlog framer stalled with a full buffer"));
        }
        loop {
            match self.source.read(&mut self.buf[self.end..]) {
                Ok(0) => {
                    self.eof = true;
                    return Ok(());
                }
                Ok(n) => {
                    self.end += n;
                    self.bytes_read += n as u64;
                    return Ok(());
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }
}

impl<R: Read> Iterator for TlogReader<R> {
    type Item = io::Result<TlogItem>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            match self.framer.step(&self.buf[self.start..self.end], self.eof) {
                Step::Item { consumed, item } => {
                    self.advance(consumed);
                    return Some(Ok(item));
                }
                Step::Consumed(n) => self.advance(n),
                Step::End => return None,
                Step::NeedMore => {
                    if self.eof {
                        // Unreachable: with eof the framer never asks for more.
                        return None;
                    }
                    if let Err(e) = self.fill() {
                        return Some(Err(e));
                    }
                }
            }
        }
    }
}

/// .tlog writer: one (timestamp, frame) record per call, each with a single `write_all`.
///
/// Wrap a file in a [`std::io::BufWriter`]; call [`TlogWriter::flush`] before dropping it to see
/// write errors.
pub struct TlogWriter<W: Write> {
    sink: W,
}

impl<W: Write> TlogWriter<W> {
    /// A writer appending records to `sink`.
    pub fn new(sink: W) -> Self {
        Self { sink }
    }

    /// Writes `msg` from `header` as a `version` frame stamped `unix_us` (µs since the Unix
    /// epoch). MAVLink 1 cannot carry message ids or system ids above 255: `InvalidInput`.
    pub fn write(
        &mut self,
        unix_us: u64,
        header: &MavHeader,
        msg: &MavMessage,
        version: MavlinkVersion,
    ) -> io::Result<()> {
        let mut rec = [0u8; TS_LEN + MAX_FRAME_LEN];
        rec[..TS_LEN].copy_from_slice(&unix_us.to_be_bytes());
        let frame_len = match version {
            MavlinkVersion::V1 => {
                if msg.message_id() > 255 || header.system_id > 255 {
                    return Err(io::Error::new(
                        io::ErrorKind::InvalidInput,
                        "MAVLink 1 carries only message and system ids up to 255",
                    ));
                }
                let mut raw = MAVLinkV1MessageRaw::new();
                raw.serialize_message(*header, msg);
                copy_frame(&mut rec, raw.raw_bytes())
            }
            MavlinkVersion::V2 => {
                let mut raw = MAVLinkV2MessageRaw::new();
                raw.serialize_message(*header, msg);
                copy_frame(&mut rec, raw.raw_bytes())
            }
        };
        self.sink.write_all(&rec[..TS_LEN + frame_len])
    }

    /// Writes `msg` as a signed MAVLink 2 frame (signature from `signing`, whose link id and key
    /// are used; the signature timestamp is the signing clock's, not `unix_us`). Addition to the
    /// original interface, for tests and tools that need signed logs.
    pub fn write_signed(
        &mut self,
        unix_us: u64,
        header: &MavHeader,
        msg: &MavMessage,
        signing: &mavlink::SigningData,
    ) -> io::Result<()> {
        let mut rec = [0u8; TS_LEN + MAX_FRAME_LEN];
        rec[..TS_LEN].copy_from_slice(&unix_us.to_be_bytes());
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message_for_signing(*header, msg);
        signing.sign_message(&mut raw);
        let frame_len = copy_frame(&mut rec, raw.raw_bytes());
        self.sink.write_all(&rec[..TS_LEN + frame_len])
    }

    /// The sink, e.g. to see how many bytes were written to a `Vec<u8>`.
    pub fn get_ref(&self) -> &W {
        &self.sink
    }

    /// Flushes the sink.
    pub fn flush(&mut self) -> io::Result<()> {
        self.sink.flush()
    }

    /// The sink back (not flushed).
    pub fn into_inner(self) -> W {
        self.sink
    }
}

/// Copies a serialised frame after the timestamp in `rec`; returns its length.
fn copy_frame(rec: &mut [u8; TS_LEN + MAX_FRAME_LEN], frame: &[u8]) -> usize {
    rec[TS_LEN..TS_LEN + frame.len()].copy_from_slice(frame);
    frame.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_the_mavlink_crate() {
        let data: Vec<u8> = (0u16..300).map(|i| (i * 37 % 251) as u8).collect();
        for n in [0, 1, 5, 9, 40, 300] {
            for extra in [0u8, 50, 255] {
                assert_eq!(
                    mavlink_crc(&data[..n], extra),
                    mavlink::calculate_crc(&data[..n], extra)
                );
            }
        }
    }

    #[test]
    fn unknown_id_is_detected() {
        assert!(is_unknown_id(0xABCDE));
        assert!(!is_unknown_id(27)); // RAW_IMU
    }
}
