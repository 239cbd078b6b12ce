//! PX4 ULog (.ulg): a streaming visitor over PX4's own parser, the `px4-ulog` crate.
//!
//! Crates evaluated: `px4-ulog` (PX4's, MIT, sans-IO `consume_bytes` with zero-copy field
//! offsets, a valid prefix recovered from truncated or malformed logs, corruption tests),
//! `yule_log` (MIT, streaming iterator, but it prints to stdout for some formats and allocates
//! the field values of every message) and `ulog-rs`. `px4-ulog` is used; this module only drives
//! it from any `Read + Seek` in bounded chunks (its own driver takes a path) and funnels its
//! callbacks into one [`UlogMsg`] visitor.

use std::cell::RefCell;
use std::io::{self, Read, Seek, SeekFrom};

use px4_ulog::stream_parser::{DataMessage, LogParser, ParameterMessage};

/// Bytes read per chunk; memory is bounded by it plus the parser's 64 KiB record buffer.
pub const READ_CHUNK_BYTES: usize = 256 * 1024;

/// What the visitor sees.
pub enum UlogMsg<'a> {
    /// One logged sample of a subscribed topic.
    Data(&'a DataMessage<'a>),
    /// A parameter (initial or changed in flight).
    Param {
        /// Name.
        name: &'a str,
        /// Value (int32 parameters as f64).
        value: f64,
    },
    /// An information message (`sys_name`, `ver_hw`, …) with its raw value.
    Info {
        /// The key, type stripped (`sys_name`).
        key: &'a str,
        /// The value bytes.
        value: &'a [u8],
    },
    /// The logger lost data for this long.
    Dropout {
        /// Gap length (ms).
        duration_ms: u16,
    },
}

/// How a ULog ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum UlogEnd {
    /// On a record boundary: nothing lost.
    Complete,
    /// Cut inside a record (power loss, yanked SD card): the last record is lost.
    Truncated,
    /// A record failed to parse; everything before it was delivered, the rest not.
    Malformed {
        /// The parser's description.
        reason: String,
        /// Bytes of the file after the bad record, not read.
        bytes_unread: u64,
    },
}

/// Errors that leave nothing usable.
#[derive(Debug, thiserror::Error)]
pub enum UlogError {
    /// Reading failed.
    #[error("reading the ULog failed: {0}")]
    Io(#[from] io::Error),
    /// The header or definitions section is broken.
    #[error("not a readable ULog (header or definitions broken): {0}")]
    Definitions(String),
}

/// Reads a whole ULog, calling `visit` for every data sample, parameter, info and dropout in
/// file order (the appended sections after the main one, if the flag bits name any).
pub fn visit<R: Read + Seek>(mut reader: R, visit: &mut dyn FnMut(UlogMsg<'_>)) -> Result<UlogEnd, UlogError> {
    let visit = RefCell::new(visit);
    let mut on_data = |m: &DataMessage| (visit.borrow_mut())(UlogMsg::Data(m));
    let mut on_param = |m: &ParameterMessage| {
        let (name, value) = match m {
            ParameterMessage::Float(n, v, _) => (*n, f64::from(*v)),
            ParameterMessage::Int32(n, v, _) => (*n, f64::from(*v)),
        };
        (visit.borrow_mut())(UlogMsg::Param { name, value });
    };
    let mut on_info = |m: &px4_ulog::stream_parser::model::InfoMessage| {
        (visit.borrow_mut())(UlogMsg::Info {
            key: m.key,
            value: m.value,
        })
    };
    let mut on_dropout = |m: &px4_ulog::stream_parser::model::DropoutMessage| {
        (visit.borrow_mut())(UlogMsg::Dropout {
            duration_ms: m.duration_ms,
        })
    };
    let mut parser = LogParser::default();
    parser.set_data_message_callback(&mut on_data);
    parser.set_parameter_message_callback(&mut on_param);
    parser.set_info_message_callback(&mut on_info);
    parser.set_dropout_message_callback(&mut on_dropout);

    let total = reader.seek(SeekFrom::End(0))?;
    reader.seek(SeekFrom::Start(0))?;
    let mut framer = Framer {
        buf: Vec::with_capacity(READ_CHUNK_BYTES),
        start: 0,
        pos: 0,
    };
    let mut chunk = vec![0u8; READ_CHUNK_BYTES];
    let mut header_fed = false;
    // Sections: the main one, then each appended one (the flag bits name them).
    let mut section_end: Option<u64> = None;
    let mut sections_done: Vec<u64> = Vec::new();
    loop {
        // Frame and feed every whole message buffered.
        loop {
            let limit = section_end.unwrap_or(total);
            if framer.pos >= limit {
                break;
            }
            let need = if header_fed { 3 } else { 16 };
            let Some(avail) = framer.available(need) else { break };
            let len = if header_fed {
                let size = usize::from(u16::from_le_bytes([avail[0], avail[1]]));
                if framer.available(3 + size).is_none() {
                    break;
                }
                let msg = framer.available(3 + size).expect("checked");
                if let Err(why) = check_message(msg[2], &msg[3..]) {
                    return malformed(&parser, why, framer.pos, total);
                }
                3 + size
            } else {
                16
            };
            let msg = &framer.buf[framer.start..framer.start + len];
            if let Err(e) = parser.consume_bytes(msg) {
                return malformed(&parser, e.to_string(), framer.pos, total);
            }
            header_fed = true;
            framer.start += len;
            framer.pos += len as u64;
            if section_end.is_none() && parser.header_complete() {
                let first = parser.appended_offsets().iter().copied().filter(|&o| o != 0).min();
                section_end = Some(first.unwrap_or(total).min(total).max(framer.pos));
            }
        }
        let limit = section_end.unwrap_or(total);
        if framer.pos < limit {
            framer.compact();
            let want = ((limit - framer.pos) as usize)
                .saturating_sub(framer.buf.len())
                .min(READ_CHUNK_BYTES);
            let n = if want == 0 { 0 } else { reader.read(&mut chunk[..want])? };
            if n > 0 {
                framer.buf.extend_from_slice(&chunk[..n]);
                continue;
            }
        }
        // End of this section: a partial message left is a truncation.
        let leftover = framer.buf.len() - framer.start > 0 && framer.pos < limit;
        let next = parser
            .appended_offsets()
            .iter()
            .copied()
            .filter(|&o| o != 0 && o < total && o >= framer.pos && !sections_done.contains(&o))
            .min();
        match next {
            Some(start) if !leftover => {
                sections_done.push(start);
                reader.seek(SeekFrom::Start(start))?;
                framer = Framer {
                    buf: Vec::with_capacity(READ_CHUNK_BYTES),
                    start: 0,
                    pos: start,
                };
                let after = parser
                    .appended_offsets()
                    .iter()
                    .copied()
                    .filter(|&o| o > start)
                    .min()
                    .unwrap_or(total);
                section_end = Some(after.min(total));
            }
            _ => {
                if !parser.in_data() && !parser.header_complete() {
                    return Err(UlogError::Definitions(
                        "the file ends before the ULog header and definitions".into(),
                    ));
                }
                return Ok(if leftover {
                    UlogEnd::Truncated
                } else {
                    UlogEnd::Complete
                });
            }
        }
    }
}

/// The bytes read but not yet fed to the parser, and the file position of the first.
struct Framer {
    buf: Vec<u8>,
    start: usize,
    pos: u64,
}

impl Framer {
    /// The next `n` unfed bytes, if buffered.
    fn available(&self, n: usize) -> Option<&[u8]> {
        self.buf.get(self.start..self.start + n)
    }
    /// Drops the fed bytes.
    fn compact(&mut self) {
        self.buf.drain(..self.start);
        self.start = 0;
    }
}

fn malformed(parser: &LogParser, reason: String, pos: u64, total: u64) -> Result<UlogEnd, UlogError> {
    if parser.in_data() {
        Ok(UlogEnd::Malformed {
            reason,
            bytes_unread: total.saturating_sub(pos),
        })
    } else {
        Err(UlogError::Definitions(reason))
    }
}

/// Checks the lengths the parser indexes without checking (px4-ulog 0.6 slices the payload of
/// these message types by their own length fields and panics when they lie).
fn check_message(msg_type: u8, p: &[u8]) -> Result<(), String> {
    let min = match msg_type {
        b'A' => 3,
        b'P' | b'I' => 1 + usize::from(p.first().copied().unwrap_or(0)),
        b'M' | b'Q' => 2 + usize::from(p.get(1).copied().unwrap_or(0)),
        b'L' => 9,
        b'C' => 11,
        b'D' | b'R' | b'O' => 2,
        b'S' => 8,
        b'B' => 40,
        _ => 0,
    };
    if p.len() < min {
        return Err(format!(
            "message '{}' of {} bytes is shorter than its fields ({min} bytes)",
            char::from(msg_type),
            p.len()
        ));
    }
    Ok(())
}

/// Field `name` of a data sample as f64, whatever its numeric type (`None` when absent).
pub fn field_f64(msg: &DataMessage<'_>, name: &str) -> Option<f64> {
    use px4_ulog::stream_parser::model::FlattenedFieldType as T;
    let f = msg
        .flattened_format
        .fields
        .iter()
        .find(|f| f.flattened_field_name == name)?;
    let off = usize::from(f.offset);
    let b = msg.data.get(off..)?;
    let get = |n: usize| b.get(..n);
    Some(match f.field_type {
        T::Int8 => f64::from(*get(1)?.first()? as i8),
        T::UInt8 | T::Bool | T::Char => f64::from(*get(1)?.first()?),
        T::Int16 => f64::from(i16::from_le_bytes(get(2)?.try_into().ok()?)),
        T::UInt16 => f64::from(u16::from_le_bytes(get(2)?.try_into().ok()?)),
        T::Int32 => f64::from(i32::from_le_bytes(get(4)?.try_into().ok()?)),
        T::UInt32 => f64::from(u32::from_le_bytes(get(4)?.try_into().ok()?)),
        T::Int64 => i64::from_le_bytes(get(8)?.try_into().ok()?) as f64,
        T::UInt64 => u64::from_le_bytes(get(8)?.try_into().ok()?) as f64,
        T::Float => f64::from(f32::from_le_bytes(get(4)?.try_into().ok()?)),
        T::Double => f64::from_le_bytes(get(8)?.try_into().ok()?),
    })
}

/// Field `name` as u64 when it is an unsigned 64-bit field (timestamps), exactly.
pub fn field_u64(msg: &DataMessage<'_>, name: &str) -> Option<u64> {
    use px4_ulog::stream_parser::model::FlattenedFieldType as T;
    let f = msg
        .flattened_format
        .fields
        .iter()
        .find(|f| f.flattened_field_name == name && f.field_type == T::UInt64)?;
    let off = usize::from(f.offset);
    Some(u64::from_le_bytes(msg.data.get(off..off + 8)?.try_into().ok()?))
}
