//! ArduPilot DataFlash logs (.bin): a streaming record reader with FMT / FMTU / MULT discovery.
//!
//! A .bin is a concatenation of records, each
//!
//! ```text
//! 0xA3 0x95   magic
//! u8          message type (0-255), defined by an earlier FMT record
//! payload     Length - 3 bytes, little-endian fields as the FMT's format string says
//! ```
//!
//! The first record is a FMT that defines FMT itself (type 128, length 89, format `BBnNZ`:
//! Type, Length, Name, Format, Labels). Every other type is defined by a FMT before its first
//! record. Since ArduPilot 3.5 FMTU records (TimeUS, FmtType, UnitIds, MultIds) attach a unit and a
//! multiplier to each field, by ids that UNIT and MULT records define; 2014-era logs (ArduCopter
//! 3.1) have none of them and time their records in `TimeMS` instead of `TimeUS`.
//!
//! Field values follow pymavlink's `DFReader` exactly (so the parity test can compare them):
//! the format character alone sets the scale (`c`/`C`/`e`/`E` ×0.01, `L` ×1e-7); FMTU
//! multipliers are discovered and exposed ([`Format::multiplier`]) but not applied, as
//! DFReader applies them only to unit names.
//!
//! Why not the `ardupilot-binlog` crate (0.2, MIT/Apache, evaluated first): it streams, but
//! (1) a FMT whose Length is below 3 makes it compute `Length - 3` in `usize` and panic (or, in
//! release, allocate ~2⁶⁴ bytes), so a hostile or corrupt log can abort the program; (2) bytes it
//! cannot frame are dropped without any count and after 256 consecutive errors it ends the file
//! silently, while vrwcal must account for every byte it skips; (3) it allocates a `String` and a
//! `Vec` of values per record (9 600 records/s for three IMUs at 400 Hz... plus strings), where
//! this reader hands out borrowed views; (4) it has no FMTU/MULT and no half-float (`g`) fields.
//! The framing below mirrors DFReader's own recovery (skip a byte and look for the next magic).

use std::io::{self, Read};

/// The two magic bytes that start every record.
pub const MAGIC: [u8; 2] = [0xA3, 0x95];
/// The message type of FMT records.
pub const FMT_TYPE: u8 = 0x80;
/// Total length of a FMT record (header included).
const FMT_LEN: usize = 89;
/// Record header: magic (2) and type (1).
const HEADER_LEN: usize = 3;
/// Size of the refill buffer; memory use is bounded by it (a record is at most 255 bytes).
pub const READ_BUFFER_BYTES: usize = 64 * 1024;

/// Errors of the DataFlash reader itself (everything in the data is a counted skip instead).
#[derive(Debug, thiserror::Error)]
pub enum DataflashError {
    /// The underlying reader failed.
    #[error("reading the log failed: {0}")]
    Io(#[from] io::Error),
}

/// How one field is stored, from its format character.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldKind {
    /// `b`: i8.
    I8,
    /// `B`: u8.
    U8,
    /// `M`: flight mode, u8 in ArduPilot (DFReader reads it as a signed byte).
    Mode,
    /// `h`: i16.
    I16,
    /// `H`: u16.
    U16,
    /// `i`: i32.
    I32,
    /// `I`: u32.
    U32,
    /// `q`: i64.
    I64,
    /// `Q`: u64.
    U64,
    /// `g`: IEEE half float.
    F16,
    /// `f`: f32.
    F32,
    /// `d`: f64.
    F64,
    /// `c`: i16 ×0.01.
    I16Centi,
    /// `C`: u16 ×0.01.
    U16Centi,
    /// `e`: i32 ×0.01.
    I32Centi,
    /// `E`: u32 ×0.01.
    U32Centi,
    /// `L`: i32 ×1e-7 (latitude / longitude in degrees).
    LatLon,
    /// `n`: 4-byte string.
    Char4,
    /// `N`: 16-byte string.
    Char16,
    /// `Z`: 64-byte string.
    Char64,
    /// `a`: 32 × i16.
    I16Array32,
}

impl FieldKind {
    /// The kind of a format character, `None` for one DataFlash does not define.
    pub fn from_char(c: u8) -> Option<FieldKind> {
        Some(match c {
            b'b' => FieldKind::I8,
            b'B' => FieldKind::U8,
            b'M' => FieldKind::Mode,
            b'h' => FieldKind::I16,
            b'H' => FieldKind::U16,
            b'i' => FieldKind::I32,
            b'I' => FieldKind::U32,
            b'q' => FieldKind::I64,
            b'Q' => FieldKind::U64,
            b'g' => FieldKind::F16,
            b'f' => FieldKind::F32,
            b'd' => FieldKind::F64,
            b'c' => FieldKind::I16Centi,
            b'C' => FieldKind::U16Centi,
            b'e' => FieldKind::I32Centi,
            b'E' => FieldKind::U32Centi,
            b'L' => FieldKind::LatLon,
            b'n' => FieldKind::Char4,
            b'N' => FieldKind::Char16,
            b'Z' => FieldKind::Char64,
            b'a' => FieldKind::I16Array32,
            _ => return None,
        })
    }

    /// Bytes the field occupies.
    pub fn size(self) -> usize {
        match self {
            FieldKind::I8 | FieldKind::U8 | FieldKind::Mode => 1,
            FieldKind::I16 | FieldKind::U16 | FieldKind::F16 | FieldKind::I16Centi | FieldKind::U16Centi => 2,
            FieldKind::I32
            | FieldKind::U32
            | FieldKind::F32
            | FieldKind::I32Centi
            | FieldKind::U32Centi
            | FieldKind::LatLon
            | FieldKind::Char4 => 4,
            FieldKind::I64 | FieldKind::U64 | FieldKind::F64 => 8,
            FieldKind::Char16 => 16,
            FieldKind::Char64 | FieldKind::I16Array32 => 64,
        }
    }
}

/// One field of a format: its label, how it is stored and where.
#[derive(Debug, Clone, PartialEq)]
pub struct Field {
    /// The label (`TimeUS`, `AccX`, …).
    pub label: String,
    /// How it is stored.
    pub kind: FieldKind,
    /// Byte offset in the payload (after the 3-byte header).
    pub offset: usize,
    /// FMTU unit id character, once a FMTU record named it.
    pub unit_id: Option<u8>,
    /// FMTU multiplier id character, once a FMTU record named it.
    pub mult_id: Option<u8>,
}

/// A message format learned from a FMT record.
#[derive(Debug, Clone, PartialEq)]
pub struct Format {
    /// Message type (the third header byte).
    pub type_id: u8,
    /// Total record length in bytes, header included.
    pub len: usize,
    /// Message name (`IMU`, `GPS`, …).
    pub name: String,
    /// The format string as logged.
    pub format: String,
    /// The fields, in order.
    pub fields: Vec<Field>,
}

impl Format {
    /// The index of the field with this label.
    pub fn index(&self, label: &str) -> Option<usize> {
        self.fields.iter().position(|f| f.label == label)
    }

    /// The FMTU multiplier of field `i` (from the MULT table), if both were logged.
    pub fn multiplier(&self, i: usize, mults: &MultTable) -> Option<f64> {
        let id = self.fields.get(i)?.mult_id?;
        mults.get(id)
    }

    /// Builds a format from a FMT payload, or says why it cannot frame or decode records.
    fn from_fmt_payload(p: &[u8]) -> Result<Format, BadFormat> {
        let type_id = p[0];
        let len = usize::from(p[1]);
        let name = c_string(&p[2..6]).to_string();
        let format = c_string(&p[6..22]).to_string();
        let labels = c_string(&p[22..86]);
        if len < HEADER_LEN {
            return Err(BadFormat::LengthBelowHeader { type_id, len });
        }
        let mut fields = Vec::with_capacity(format.len());
        let mut offset = 0;
        let mut label_iter = labels.split(',');
        for &c in format.as_bytes() {
            let kind = FieldKind::from_char(c).ok_or(BadFormat::UnknownFieldType { type_id, c })?;
            let label = label_iter
                .next()
                .map(str::to_string)
                .unwrap_or_else(|| format!("field_{}", fields.len()));
            fields.push(Field {
                label,
                kind,
                offset,
                unit_id: None,
                mult_id: None,
            });
            offset += kind.size();
        }
        if offset != len - HEADER_LEN {
            return Err(BadFormat::SizeMismatch {
                type_id,
                len,
                fields_bytes: offset,
            });
        }
        Ok(Format {
            type_id,
            len,
            name,
            format,
            fields,
        })
    }
}

/// Why a FMT record was refused (its records are then counted as skips).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BadFormat {
    /// A Length below the 3-byte header: no record of it can be framed.
    LengthBelowHeader {
        /// Type defined.
        type_id: u8,
        /// Its claimed length.
        len: usize,
    },
    /// A format character DataFlash does not define.
    UnknownFieldType {
        /// Type defined.
        type_id: u8,
        /// The character.
        c: u8,
    },
    /// The fields' sizes do not add up to Length − 3.
    SizeMismatch {
        /// Type defined.
        type_id: u8,
        /// Its claimed length.
        len: usize,
        /// What the format string adds up to.
        fields_bytes: usize,
    },
}

/// Multipliers defined by MULT records (id character → factor).
#[derive(Debug, Clone, Default)]
pub struct MultTable {
    table: Vec<(u8, f64)>,
}

impl MultTable {
    /// The factor of a multiplier id.
    pub fn get(&self, id: u8) -> Option<f64> {
        self.table.iter().find(|(i, _)| *i == id).map(|(_, m)| *m)
    }
    fn set(&mut self, id: u8, mult: f64) {
        match self.table.iter_mut().find(|(i, _)| *i == id) {
            Some(e) => e.1 = mult,
            None => self.table.push((id, mult)),
        }
    }
}

/// A decoded field value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value<'a> {
    /// Any integer field (u64 fields above `i64::MAX` come as [`Value::UInt`]).
    Int(i64),
    /// A `Q` field.
    UInt(u64),
    /// A float or scaled field.
    Float(f64),
    /// A string field, NUL padding removed (bytes as logged; usually ASCII).
    Str(&'a [u8]),
    /// An `a` field.
    Array(&'a [u8]),
}

impl Value<'_> {
    /// The value as a number (`None` for strings and arrays).
    pub fn as_f64(self) -> Option<f64> {
        match self {
            Value::Int(v) => Some(v as f64),
            Value::UInt(v) => Some(v as f64),
            Value::Float(v) => Some(v),
            Value::Str(_) | Value::Array(_) => None,
        }
    }
}

/// One record: its format and its payload, borrowed from the reader until the next call.
#[derive(Debug, Clone, Copy)]
pub struct Record<'a> {
    /// The record's format.
    pub format: &'a Format,
    /// The payload (Length − 3 bytes).
    pub payload: &'a [u8],
}

impl<'a> Record<'a> {
    /// Field `i`'s value (`None` past the last field).
    pub fn value(&self, i: usize) -> Option<Value<'a>> {
        let f = self.format.fields.get(i)?;
        let b = &self.payload[f.offset..f.offset + f.kind.size()];
        let le2 = || [b[0], b[1]];
        let le4 = || [b[0], b[1], b[2], b[3]];
        let le8 = || [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]];
        Some(match f.kind {
            FieldKind::I8 | FieldKind::Mode => Value::Int(i64::from(b[0] as i8)),
            FieldKind::U8 => Value::Int(i64::from(b[0])),
            FieldKind::I16 => Value::Int(i64::from(i16::from_le_bytes(le2()))),
            FieldKind::U16 => Value::Int(i64::from(u16::from_le_bytes(le2()))),
            FieldKind::I32 => Value::Int(i64::from(i32::from_le_bytes(le4()))),
            FieldKind::U32 => Value::Int(i64::from(u32::from_le_bytes(le4()))),
            FieldKind::I64 => Value::Int(i64::from_le_bytes(le8())),
            FieldKind::U64 => Value::UInt(u64::from_le_bytes(le8())),
            FieldKind::F16 => Value::Float(f16_to_f64(u16::from_le_bytes(le2()))),
            FieldKind::F32 => Value::Float(f64::from(f32::from_le_bytes(le4()))),
            FieldKind::F64 => Value::Float(f64::from_le_bytes(le8())),
            // DFReader divides by 100 / 1e7 rather than multiplying, for the nearest double.
            FieldKind::I16Centi => Value::Float(f64::from(i16::from_le_bytes(le2())) / 100.0),
            FieldKind::U16Centi => Value::Float(f64::from(u16::from_le_bytes(le2())) / 100.0),
            FieldKind::I32Centi => Value::Float(f64::from(i32::from_le_bytes(le4())) / 100.0),
            FieldKind::U32Centi => Value::Float(f64::from(u32::from_le_bytes(le4())) / 100.0),
            FieldKind::LatLon => Value::Float(f64::from(i32::from_le_bytes(le4())) / 1e7),
            FieldKind::Char4 | FieldKind::Char16 | FieldKind::Char64 => {
                let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
                Value::Str(&b[..end])
            }
            FieldKind::I16Array32 => Value::Array(b),
        })
    }

    /// Field `i` as a number.
    pub fn f64(&self, i: usize) -> Option<f64> {
        self.value(i).and_then(Value::as_f64)
    }

    /// The field with this label as a number (a linear search; hot paths cache the index).
    pub fn get_f64(&self, label: &str) -> Option<f64> {
        self.f64(self.format.index(label)?)
    }

    /// The field with this label as a string (lossy UTF-8).
    pub fn get_str(&self, label: &str) -> Option<std::borrow::Cow<'a, str>> {
        match self.value(self.format.index(label)?)? {
            Value::Str(s) => Some(String::from_utf8_lossy(s)),
            _ => None,
        }
    }

    /// The record's boot time in µs: a `TimeUS` field, or `TimeMS` × 1000 (2014-era logs).
    /// `None` for records without either (2014 EV, PARM, FMT, …). GPS records of 2014-era logs
    /// carry GPS time of week in `TimeMS`; callers that care use their `T` field instead.
    pub fn time_us(&self) -> Option<u64> {
        let first = self.format.fields.first()?;
        match (first.label.as_str(), first.kind) {
            ("TimeUS", FieldKind::U64) => match self.value(0)? {
                Value::UInt(t) => Some(t),
                _ => None,
            },
            ("TimeUS" | "TimeMS", _) => {
                let v = self.value(0)?.as_f64()?;
                let scale = if first.label == "TimeMS" { 1000.0 } else { 1.0 };
                (v >= 0.0).then_some((v * scale) as u64)
            }
            _ => None,
        }
    }
}

/// IEEE 754 binary16 to f64 (format character `g`).
fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1F);
    let frac = f64::from(h & 0x3FF);
    match exp {
        0 => sign * frac * 2f64.powi(-24),
        31 if frac == 0.0 => sign * f64::INFINITY,
        31 => f64::NAN,
        _ => sign * (1.0 + frac / 1024.0) * 2f64.powi(exp - 15),
    }
}

/// The bytes up to the first NUL, as UTF-8 (lossy characters dropped to `?`-free ASCII).
fn c_string(b: &[u8]) -> &str {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    std::str::from_utf8(&b[..end]).unwrap_or("").trim_end()
}

/// Why bytes of a log did not make a record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DataflashSkip {
    /// Bytes that are not a record start, counted once per resynchronisation.
    Garbage,
    /// A magic followed by a type no FMT has defined (one byte is skipped, as DFReader does).
    UnknownType,
    /// A record of a type whose FMT was refused ([`BadFormat`]).
    BadFormat,
    /// A FMT record that was refused.
    BadFmtRecord,
    /// A record cut off by the end of the input.
    Truncated,
}

impl DataflashSkip {
    /// The name used in summaries.
    pub fn as_str(self) -> &'static str {
        match self {
            DataflashSkip::Garbage => "garbage",
            DataflashSkip::UnknownType => "unknown_type",
            DataflashSkip::BadFormat => "bad_format",
            DataflashSkip::BadFmtRecord => "bad_fmt_record",
            DataflashSkip::Truncated => "truncated",
        }
    }
}

/// What the reader yields.
#[derive(Debug, Clone, Copy)]
pub enum Item<'a> {
    /// A record (FMT, FMTU, MULT and UNIT records included, already applied).
    Record(Record<'a>),
    /// Bytes that did not make a record.
    Skipped {
        /// Why.
        reason: DataflashSkip,
        /// How many bytes.
        bytes: u64,
    },
}

/// State of one format slot.
#[derive(Debug, Clone)]
enum Slot {
    Empty,
    Known(Box<Format>),
    /// A FMT was refused; its records are skipped by this length when it could frame them.
    Refused {
        len: usize,
    },
}

/// A streaming DataFlash reader over any [`Read`]; memory is bounded by
/// [`READ_BUFFER_BYTES`] plus at most 256 formats.
pub struct DataflashReader<R> {
    inner: R,
    buf: Box<[u8]>,
    start: usize,
    end: usize,
    eof: bool,
    consumed: u64,
    formats: Vec<Slot>,
    mults: MultTable,
    /// Garbage bytes skipped but not yet reported (reported as one item when a record starts).
    pending_garbage: u64,
    /// The last FMT refusal, for diagnostics.
    last_bad_format: Option<BadFormat>,
}

impl<R: Read> DataflashReader<R> {
    /// A reader at the start of a log.
    pub fn new(inner: R) -> Self {
        let mut formats = vec![Slot::Empty; 256];
        formats[usize::from(FMT_TYPE)] = Slot::Known(Box::new(fmt_of_fmt()));
        DataflashReader {
            inner,
            buf: vec![0u8; READ_BUFFER_BYTES].into_boxed_slice(),
            start: 0,
            end: 0,
            eof: false,
            consumed: 0,
            formats,
            mults: MultTable::default(),
            pending_garbage: 0,
            last_bad_format: None,
        }
    }

    /// Bytes consumed so far (records and skips); equals the input length at the end.
    pub fn bytes_consumed(&self) -> u64 {
        self.consumed
    }

    /// The format of a type, once its FMT was read.
    pub fn format(&self, type_id: u8) -> Option<&Format> {
        match &self.formats[usize::from(type_id)] {
            Slot::Known(f) => Some(f),
            _ => None,
        }
    }

    /// Every format known so far.
    pub fn formats(&self) -> impl Iterator<Item = &Format> {
        self.formats.iter().filter_map(|s| match s {
            Slot::Known(f) => Some(&**f),
            _ => None,
        })
    }

    /// The MULT table learned so far.
    pub fn mults(&self) -> &MultTable {
        &self.mults
    }

    /// The last FMT record that was refused, and why.
    pub fn last_bad_format(&self) -> Option<BadFormat> {
        self.last_bad_format
    }

    /// Makes at least `n` bytes available from `start`, unless the input ends first.
    fn fill(&mut self, n: usize) -> Result<(), DataflashError> {
        while self.end - self.start < n && !self.eof {
            if self.start > 0 {
                self.buf.copy_within(self.start..self.end, 0);
                self.end -= self.start;
                self.start = 0;
            }
            match self.inner.read(&mut self.buf[self.end..]) {
                Ok(0) => self.eof = true,
                Ok(k) => self.end += k,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e.into()),
            }
        }
        Ok(())
    }

    fn advance(&mut self, n: usize) {
        self.start += n;
        self.consumed += n as u64;
    }

    /// The next record or skip; `Ok(None)` at the end of the input.
    pub fn next_item(&mut self) -> Result<Option<Item<'_>>, DataflashError> {
        loop {
            self.fill(HEADER_LEN)?;
            let avail = self.end - self.start;
            if avail < HEADER_LEN {
                // The end. A byte that cannot start a record is garbage, whatever the chunking
                // was; what is left after that is a truncated header (or nothing).
                let b = &self.buf[self.start..self.end];
                if avail > 0 && (b[0] != MAGIC[0] || (avail > 1 && b[1] != MAGIC[1])) {
                    self.pending_garbage += 1;
                    self.advance(1);
                    continue;
                }
                let garbage = std::mem::take(&mut self.pending_garbage);
                if garbage > 0 {
                    return Ok(Some(Item::Skipped {
                        reason: DataflashSkip::Garbage,
                        bytes: garbage,
                    }));
                }
                if avail == 0 {
                    return Ok(None);
                }
                self.advance(avail);
                return Ok(Some(Item::Skipped {
                    reason: DataflashSkip::Truncated,
                    bytes: avail as u64,
                }));
            }
            let b = &self.buf[self.start..self.end];
            if b[0] != MAGIC[0] || b[1] != MAGIC[1] {
                // Skip to the next possible magic start within what is buffered.
                let skip = b[1..].iter().position(|&c| c == MAGIC[0]).map_or(b.len(), |p| p + 1);
                self.pending_garbage += skip as u64;
                self.advance(skip);
                continue;
            }
            if self.pending_garbage > 0 {
                let bytes = std::mem::take(&mut self.pending_garbage);
                return Ok(Some(Item::Skipped {
                    reason: DataflashSkip::Garbage,
                    bytes,
                }));
            }
            let type_id = b[2];
            let len = match &self.formats[usize::from(type_id)] {
                Slot::Known(f) => f.len,
                Slot::Refused { len } => *len,
                Slot::Empty => {
                    self.advance(1);
                    return Ok(Some(Item::Skipped {
                        reason: DataflashSkip::UnknownType,
                        bytes: 1,
                    }));
                }
            };
            self.fill(len)?;
            let avail = self.end - self.start;
            if avail < len {
                self.advance(avail);
                return Ok(Some(Item::Skipped {
                    reason: DataflashSkip::Truncated,
                    bytes: avail as u64,
                }));
            }
            if matches!(self.formats[usize::from(type_id)], Slot::Refused { .. }) {
                self.advance(len);
                return Ok(Some(Item::Skipped {
                    reason: DataflashSkip::BadFormat,
                    bytes: len as u64,
                }));
            }
            let at = self.start;
            self.advance(len);
            let payload_range = at + HEADER_LEN..at + len;
            if type_id == FMT_TYPE {
                if let Some(skip) = self.apply_fmt(payload_range.clone()) {
                    return Ok(Some(skip));
                }
            } else {
                self.apply_meta(type_id, payload_range.clone());
            }
            let Slot::Known(format) = &self.formats[usize::from(type_id)] else {
                unreachable!("the slot was checked to be Known above and FMT keeps FMT Known")
            };
            return Ok(Some(Item::Record(Record {
                format,
                payload: &self.buf[payload_range],
            })));
        }
    }

    /// Learns a FMT record; a refused one is returned as a skip.
    fn apply_fmt(&mut self, range: std::ops::Range<usize>) -> Option<Item<'static>> {
        let payload = &self.buf[range];
        match Format::from_fmt_payload(payload) {
            Ok(f) if f.type_id == FMT_TYPE && f.len != FMT_LEN => {
                // A FMT redefining FMT with another length would make the rest unreadable.
                self.last_bad_format = Some(BadFormat::SizeMismatch {
                    type_id: FMT_TYPE,
                    len: f.len,
                    fields_bytes: FMT_LEN - HEADER_LEN,
                });
                Some(Item::Skipped {
                    reason: DataflashSkip::BadFmtRecord,
                    bytes: FMT_LEN as u64,
                })
            }
            Ok(f) => {
                let slot = usize::from(f.type_id);
                self.formats[slot] = Slot::Known(Box::new(f));
                None
            }
            Err(bad) => {
                let (type_id, len) = match bad {
                    BadFormat::LengthBelowHeader { type_id, .. } => (type_id, None),
                    BadFormat::UnknownFieldType { type_id, .. } => (type_id, Some(usize::from(payload[1]))),
                    BadFormat::SizeMismatch { type_id, len, .. } => (type_id, Some(len)),
                };
                if type_id != FMT_TYPE {
                    self.formats[usize::from(type_id)] = match len {
                        Some(len) => Slot::Refused { len },
                        None => Slot::Empty,
                    };
                }
                self.last_bad_format = Some(bad);
                Some(Item::Skipped {
                    reason: DataflashSkip::BadFmtRecord,
                    bytes: FMT_LEN as u64,
                })
            }
        }
    }

    /// Applies FMTU (units and multipliers of a format's fields) and MULT records.
    fn apply_meta(&mut self, type_id: u8, range: std::ops::Range<usize>) {
        let Slot::Known(format) = &self.formats[usize::from(type_id)] else {
            return;
        };
        let record = Record {
            format,
            payload: &self.buf[range],
        };
        match format.name.as_str() {
            "FMTU" => {
                let (Some(target), Some(units), Some(mults)) = (
                    record.get_f64("FmtType"),
                    record.get_str("UnitIds").map(|s| s.into_owned()),
                    record.get_str("MultIds").map(|s| s.into_owned()),
                ) else {
                    return;
                };
                if let Slot::Known(f) = &mut self.formats[(target as usize) & 0xFF] {
                    for (i, field) in f.fields.iter_mut().enumerate() {
                        field.unit_id = units.as_bytes().get(i).copied();
                        field.mult_id = mults.as_bytes().get(i).copied();
                    }
                }
            }
            "MULT" => {
                if let (Some(id), Some(mult)) = (record.get_f64("Id"), record.get_f64("Mult")) {
                    self.mults.set(id as u8, mult);
                }
            }
            _ => {}
        }
    }
}

/// The bootstrap definition of FMT (type 128, 89 bytes, `BBnNZ`).
fn fmt_of_fmt() -> Format {
    let mut p = [0u8; FMT_LEN - HEADER_LEN];
    p[0] = FMT_TYPE;
    p[1] = FMT_LEN as u8;
    p[2..5].copy_from_slice(b"FMT");
    p[6..11].copy_from_slice(b"BBnNZ");
    let labels = b"Type,Length,Name,Format,Labels";
    p[22..22 + labels.len()].copy_from_slice(labels);
    Format::from_fmt_payload(&p).expect("the FMT of FMT is well formed")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A FMT record defining `type_id`.
    pub(crate) fn fmt_record(type_id: u8, len: u8, name: &str, format: &str, labels: &str) -> Vec<u8> {
        let mut r = vec![MAGIC[0], MAGIC[1], FMT_TYPE];
        let mut p = [0u8; FMT_LEN - HEADER_LEN];
        p[0] = type_id; // Type
        p[1] = len; // Length (header included)
        p[2..2 + name.len()].copy_from_slice(name.as_bytes()); // Name, char[4]
        p[6..6 + format.len()].copy_from_slice(format.as_bytes()); // Format, char[16]
        p[22..22 + labels.len()].copy_from_slice(labels.as_bytes()); // Labels, char[64]
        r.extend_from_slice(&p);
        r
    }

    fn record(type_id: u8, payload: &[u8]) -> Vec<u8> {
        let mut r = vec![MAGIC[0], MAGIC[1], type_id];
        r.extend_from_slice(payload);
        r
    }

    /// Reads everything, as (name, first numeric field) or skip (reason, bytes).
    fn read_all(data: &[u8]) -> (Vec<String>, u64) {
        let mut r = DataflashReader::new(data);
        let mut out = Vec::new();
        while let Some(item) = r.next_item().unwrap() {
            out.push(match item {
                Item::Record(rec) => format!("{}:{:?}", rec.format.name, rec.f64(0)),
                Item::Skipped { reason, bytes } => format!("skip {}:{bytes}", reason.as_str()),
            });
        }
        (out, r.bytes_consumed())
    }

    #[test]
    fn reads_records_of_a_learned_format_with_scaled_fields() {
        let mut data = fmt_record(0x81, 3 + 8 + 2 + 4, "TST", "QcL", "TimeUS,Roll,Lat");
        let mut p = 1_500_000u64.to_le_bytes().to_vec(); // TimeUS
        p.extend_from_slice(&(-4512i16).to_le_bytes()); // Roll, centidegrees
        p.extend_from_slice(&(301_557_346i32).to_le_bytes()); // Lat, 1e-7 deg
        data.extend(record(0x81, &p));
        let mut r = DataflashReader::new(&data[..]);
        assert!(matches!(r.next_item().unwrap(), Some(Item::Record(rec)) if rec.format.name == "FMT"));
        let Some(Item::Record(rec)) = r.next_item().unwrap() else {
            panic!("expected the TST record")
        };
        assert_eq!(rec.time_us(), Some(1_500_000));
        assert_eq!(rec.get_f64("Roll"), Some(-45.12));
        assert_eq!(rec.get_f64("Lat"), Some(30.1557346));
        assert!(r.next_item().unwrap().is_none());
        assert_eq!(r.bytes_consumed(), data.len() as u64);
    }

    #[test]
    fn garbage_unknown_types_and_truncation_are_counted_not_lost() {
        let mut data = fmt_record(0x81, 11, "TST", "Q", "TimeUS");
        data.extend(record(0x81, &100u64.to_le_bytes()));
        data.extend([0x11; 5]); // garbage
        data.extend([MAGIC[0], MAGIC[1], 0x99]); // unknown type
        data.extend(record(0x81, &200u64.to_le_bytes()));
        data.extend(&record(0x81, &300u64.to_le_bytes())[..6]); // truncated
        let (items, consumed) = read_all(&data);
        assert_eq!(
            items,
            [
                "FMT:Some(129.0)",
                "TST:Some(100.0)",
                "skip garbage:5",
                "skip unknown_type:1",
                "skip garbage:2",
                "TST:Some(200.0)",
                "skip truncated:6"
            ]
        );
        assert_eq!(consumed, data.len() as u64);
    }

    #[test]
    fn fmt_with_length_below_the_header_is_refused_without_panic() {
        // Regression for the ardupilot-binlog crate's `Length - 3` underflow.
        let mut data = fmt_record(0x81, 2, "BAD", "Q", "TimeUS");
        data.extend(record(0x81, &[0u8; 8]));
        let mut r = DataflashReader::new(&data[..]);
        assert!(matches!(
            r.next_item().unwrap(),
            Some(Item::Skipped {
                reason: DataflashSkip::BadFmtRecord,
                ..
            })
        ));
        assert!(matches!(r.last_bad_format(), Some(BadFormat::LengthBelowHeader { .. })));
        while r.next_item().unwrap().is_some() {}
        assert_eq!(r.bytes_consumed(), data.len() as u64);
    }

    #[test]
    fn fmt_contradicting_its_length_makes_its_records_counted_skips() {
        // Format says 8 bytes of fields, Length says 3 + 12.
        let mut data = fmt_record(0x81, 15, "BAD", "Q", "TimeUS");
        data.extend(record(0x81, &[0u8; 12]));
        let (items, consumed) = read_all(&data);
        assert_eq!(items, ["skip bad_fmt_record:89", "skip bad_format:15"]);
        assert_eq!(consumed, data.len() as u64);
    }

    #[test]
    fn fmtu_and_mult_attach_units_and_multipliers() {
        let mut data = fmt_record(0x81, 3 + 8 + 4, "TST", "Qf", "TimeUS,AccX");
        data.extend(fmt_record(0x82, 3 + 8 + 1 + 8, "MULT", "QBd", "TimeUS,Id,Mult"));
        data.extend(fmt_record(
            0x83,
            3 + 8 + 1 + 16 + 16,
            "FMTU",
            "QBNN",
            "TimeUS,FmtType,UnitIds,MultIds",
        ));
        let mut mult = 0u64.to_le_bytes().to_vec();
        mult.push(b'C'); // Id
        mult.extend_from_slice(&1e-3f64.to_le_bytes()); // Mult
        data.extend(record(0x82, &mult));
        let mut fmtu = 0u64.to_le_bytes().to_vec();
        fmtu.push(0x81); // FmtType
        fmtu.extend_from_slice(b"so\0\0\0\0\0\0\0\0\0\0\0\0\0\0"); // UnitIds
        fmtu.extend_from_slice(b"FC\0\0\0\0\0\0\0\0\0\0\0\0\0\0"); // MultIds
        data.extend(record(0x83, &fmtu));
        let mut r = DataflashReader::new(&data[..]);
        while r.next_item().unwrap().is_some() {}
        let f = r.format(0x81).unwrap();
        assert_eq!(f.fields[1].unit_id, Some(b'o'));
        assert_eq!(f.multiplier(1, r.mults()), Some(1e-3));
        assert_eq!(f.multiplier(0, r.mults()), None, "no MULT record defined F");
    }

    #[test]
    fn half_floats_decode() {
        assert_eq!(f16_to_f64(0x3C00), 1.0);
        assert_eq!(f16_to_f64(0xC000), -2.0);
        assert_eq!(f16_to_f64(0x7BFF), 65504.0);
        assert_eq!(f16_to_f64(0x0001), 2f64.powi(-24));
    }

    #[test]
    fn reading_in_one_byte_chunks_gives_the_same_items() {
        struct OneByte<'a>(&'a [u8]);
        impl Read for OneByte<'_> {
            fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
                if self.0.is_empty() || buf.is_empty() {
                    return Ok(0);
                }
                buf[0] = self.0[0];
                self.0 = &self.0[1..];
                Ok(1)
            }
        }
        let mut data = fmt_record(0x81, 11, "TST", "Q", "TimeUS");
        for t in 0..10u64 {
            data.extend(record(0x81, &t.to_le_bytes()));
            data.push(0x42);
        }
        let (whole, _) = read_all(&data);
        let mut r = DataflashReader::new(OneByte(&data));
        let mut chunked = Vec::new();
        while let Some(item) = r.next_item().unwrap() {
            chunked.push(match item {
                Item::Record(rec) => format!("{}:{:?}", rec.format.name, rec.f64(0)),
                Item::Skipped { reason, bytes } => format!("skip {}:{bytes}", reason.as_str()),
            });
        }
        assert_eq!(whole, chunked);
    }
}
