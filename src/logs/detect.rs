//! What kind of log a file is, from its content.
//!
//! A DataFlash log starts with the FMT record that defines FMT (`A3 95 80 80 59`); a ULog with
//! the magic `ULog` `01 12 35`; a .tlog with a big-endian Unix time in µs followed by a MAVLink
//! start-of-frame byte (`FE` or `FD`).

use std::io::Read;
use std::path::Path;

/// The log formats vrwcal reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LogKind {
    /// Ground-station telemetry log (.tlog).
    Tlog,
    /// ArduPilot onboard DataFlash log (.bin).
    Dataflash,
    /// PX4 onboard ULog (.ulg).
    Ulog,
}

impl LogKind {
    /// A short name for tables.
    pub fn as_str(self) -> &'static str {
        match self {
            LogKind::Tlog => "tlog",
            LogKind::Dataflash => "dataflash",
            LogKind::Ulog => "ulog",
        }
    }
}

/// Why a file's kind could not be told.
#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        source: std::io::Error,
    },
    /// The file has no bytes.
    #[error("{path} is empty (0 bytes): nothing to replay")]
    Empty {
        /// The file.
        path: std::path::PathBuf,
    },
    /// The first bytes match no format vrwcal reads.
    #[error(
        "{path} is not a .tlog, DataFlash .bin or ULog .ulg (first bytes {head}); \
         vrwcal tells logs apart by content, not by extension"
    )]
    Unknown {
        /// The file.
        path: std::path::PathBuf,
        /// The first bytes, in hex.
        head: String,
    },
}

/// Bytes [`detect_bytes`] looks at.
pub const HEAD_LEN: usize = 16;

/// The ULog file magic (`ULog` then 0x01 0x12 0x35).
pub const ULOG_MAGIC: [u8; 7] = [b'U', b'L', b'o', b'g', 0x01, 0x12, 0x35];

/// The kind of a log from its first bytes (up to [`HEAD_LEN`]), `None` when none fits.
pub fn detect_bytes(head: &[u8]) -> Option<LogKind> {
    if head.starts_with(&ULOG_MAGIC) {
        return Some(LogKind::Ulog);
    }
    // DataFlash: magic, type FMT (0x80), then the FMT of FMT: Type 0x80, Length 89.
    if head.len() >= 5 && head[..5] == [0xA3, 0x95, 0x80, 0x80, 89] {
        return Some(LogKind::Dataflash);
    }
    if head.len() >= 9 && (head[8] == 0xFE || head[8] == 0xFD) {
        let unix_us = u64::from_be_bytes(head[..8].try_into().expect("8 bytes"));
        // 2000-01-01 to 2100-01-01, µs since the Unix epoch.
        if (946_684_800_000_000..4_102_444_800_000_000).contains(&unix_us) {
            return Some(LogKind::Tlog);
        }
    }
    None
}

/// The kind of the log at `path`, from its content.
pub fn detect_file(path: &Path) -> Result<LogKind, DetectError> {
    let io = |source| DetectError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut file = std::fs::File::open(path).map_err(io)?;
    let mut head = Vec::with_capacity(HEAD_LEN);
    file.by_ref().take(HEAD_LEN as u64).read_to_end(&mut head).map_err(io)?;
    if head.is_empty() {
        return Err(DetectError::Empty {
            path: path.to_path_buf(),
        });
    }
    detect_bytes(&head).ok_or_else(|| DetectError::Unknown {
        path: path.to_path_buf(),
        head: head.iter().map(|b| format!("{b:02x}")).collect::<Vec<_>>().join(" "),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tells_the_three_formats_apart_and_refuses_others() {
        assert_eq!(
            detect_bytes(b"ULog\x01\x12\x35\x01\0\0\0\0\0\0\0\0"),
            Some(LogKind::Ulog)
        );
        assert_eq!(
            detect_bytes(&[0xA3, 0x95, 0x80, 0x80, 89, 0x46]),
            Some(LogKind::Dataflash)
        );
        let mut tlog = 1_700_000_000_000_000u64.to_be_bytes().to_vec();
        tlog.push(0xFD);
        assert_eq!(detect_bytes(&tlog), Some(LogKind::Tlog));
        tlog[8] = 0x00;
        assert_eq!(detect_bytes(&tlog), None);
        assert_eq!(detect_bytes(b"hello world, not a log"), None);
        assert_eq!(detect_bytes(&[]), None);
    }

    #[test]
    fn an_empty_file_is_its_own_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("empty.bin");
        std::fs::write(&p, b"").unwrap();
        assert!(matches!(detect_file(&p), Err(DetectError::Empty { .. })));
        std::fs::write(&p, b"garbage!").unwrap();
        assert!(matches!(detect_file(&p), Err(DetectError::Unknown { .. })));
    }
}
