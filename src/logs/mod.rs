//! Onboard flight logs read directly: ArduPilot DataFlash (.bin) and PX4 ULog (.ulg).
//!
//! - [`detect`]: what a file is, from its first bytes (never its extension).
//! - [`dataflash`]: the streaming DataFlash record reader (FMT / FMTU / MULT discovery).
//! - [`ardupilot`]: DataFlash records to ingestion events (IMU, ATT, GPS/GPA, PARM, EV).
//! - [`onboard_ekf`]: the vehicle's own EKF innovations (XKF3/XKF4, NKF3/NKF4, PX4's
//!   estimator_innovations), summarised.
//! - [`ulog`]: the streaming ULog visitor over PX4's `px4-ulog` parser.
//! - [`px4`]: ULog topics to ingestion events.
//! - [`px4_gps`]: one GPS receiver's fixes from PX4's two GPS topics as one feedback stream.
//! - [`replay`]: one file or a fleet of files through the pipeline, with the at-rest calibration.
//!
//! Both readers give [`LogItem`]s in file order: an ingestion [`Event`] (IMU, attitude,
//! feedback, flight state), a vehicle parameter, or a counted skip. Memory does not grow with
//! the log: the readers hold a fixed buffer, the formats, and per-instance counters.

pub mod advice;
pub mod ardupilot;
pub mod dataflash;
pub mod detect;
pub mod onboard_ekf;
pub mod pool;
pub mod px4;
pub mod px4_gps;
pub mod replay;
pub mod ulog;
pub mod vibration;

use std::collections::BTreeMap;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use crate::ingest::event::Event;
use crate::ingest::reason::SkipReason;

pub use detect::{LogKind, detect_bytes, detect_file};

/// One thing a log says.
#[derive(Debug, Clone, PartialEq)]
pub enum LogItem {
    /// An ingestion event (IMU, attitude, feedback, or flight state: armed, landed).
    Event(Event),
    /// A vehicle parameter (PARM record, ULog parameter).
    Param {
        /// Its name.
        name: String,
        /// Its value.
        value: f64,
    },
    /// An accelerometer sample of the IMU batch sampler (ArduPilot ISBH/ISBD: the sensor at its
    /// full rate, in bursts); not an ingestion event, as the bursts have gaps between them.
    BatchAccel(BatchSample),
    /// A record of the vehicle's own EKF (its innovations), for [`onboard_ekf`].
    Ekf(onboard_ekf::EkfRecord),
    /// Something that could not be used, counted by reason.
    Skipped(SkipReason),
}

/// How to read a log.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LogOptions {
    /// Which IMU instance becomes IMU events (`--imu N`); every instance is counted in
    /// [`LogStats::imu`].
    pub imu_instance: u8,
    /// Stop reading at the first IMU sample of that instance later than this (µs since boot):
    /// a second pass that needs only an early part of a log (logs are written in time order).
    pub stop_after_us: Option<u64>,
}

/// One IMU instance present in a log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct ImuInstance {
    /// Samples logged.
    pub samples: u64,
    /// First sample time (µs since boot).
    pub first_us: u64,
    /// Last sample time (µs since boot).
    pub last_us: u64,
}

impl ImuInstance {
    /// The mean logged rate (Hz), `None` with fewer than two samples.
    pub fn rate_hz(&self) -> Option<f64> {
        (self.samples > 1 && self.last_us > self.first_us)
            .then(|| (self.samples - 1) as f64 / ((self.last_us - self.first_us) as f64 * 1e-6))
    }
}

/// One accelerometer sample of a batch (ArduPilot's IMU batch sampler).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatchSample {
    /// Sample time (µs since boot).
    pub time_us: u64,
    /// Accelerometer instance.
    pub instance: u8,
    /// Specific force (m/s², body FRD).
    pub specific_force_body_mps2: [f64; 3],
}

/// The accelerometer batches of one instance in a log.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct BatchInstance {
    /// Batches (ISBH records).
    pub batches: u64,
    /// Samples read from their ISBD records.
    pub samples: u64,
    /// Sensor rate of the last batch (Hz).
    pub rate_hz: f64,
    /// Its multiplier (raw counts per m/s²).
    pub multiplier: f64,
    /// First batch start (µs since boot).
    pub first_us: Option<u64>,
    /// Last batch start (µs since boot).
    pub last_us: u64,
}

/// What reading a log found besides its items.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct LogStats {
    /// Records read (DataFlash records, ULog data and parameter messages).
    pub records: u64,
    /// Bytes that did not make a record.
    pub bytes_skipped: u64,
    /// Logger dropouts (ULog).
    pub dropouts: u64,
    /// Every IMU instance present, by instance number.
    pub imu: BTreeMap<u8, ImuInstance>,
    /// Accelerometer batches of the batch sampler, by instance (ArduPilot ISBH/ISBD).
    pub accel_batches: BTreeMap<u8, BatchInstance>,
    /// Gyro batches (counted, not read).
    pub gyro_batches: u64,
    /// Every GPS receiver of a ULog with its 3-D fixes, the one used marked ([`px4_gps`]).
    pub gps_receivers: Vec<px4_gps::GpsReceiverReport>,
    /// The vehicle's firmware description (`ArduCopter V3.1.3 (92cdd2a3)`, `PX4_FMU_V5 …`).
    pub vehicle: Option<String>,
    /// How the log ended when not cleanly.
    pub end_note: Option<String>,
    /// The vibration levels and clipping counts the log recorded ([`vibration`]); in the
    /// summary as its report.
    #[serde(skip)]
    pub vibration: vibration::VibrationStats,
}

/// Why a log could not be read at all.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// Its kind could not be told (empty, unreadable, unknown).
    #[error(transparent)]
    Detect(#[from] detect::DetectError),
    /// The file could not be opened.
    #[error("cannot open {path}: {source}")]
    Open {
        /// The log.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A DataFlash log failed to read.
    #[error("{path}: {source}")]
    Dataflash {
        /// The log.
        path: PathBuf,
        /// What failed.
        source: dataflash::DataflashError,
    },
    /// A ULog failed to read.
    #[error("{path}: {source}")]
    Ulog {
        /// The log.
        path: PathBuf,
        /// What failed.
        source: ulog::UlogError,
    },
    /// A .tlog was given to the onboard-log reader.
    #[error("{path} is a .tlog, not an onboard log")]
    Tlog {
        /// The log.
        path: PathBuf,
    },
}

/// Reads the onboard log at `path` (DataFlash or ULog, told by content), giving every item to
/// `sink` in file order, and `progress(bytes_read)` now and then.
pub fn read_log(
    path: &Path,
    options: &LogOptions,
    sink: &mut dyn FnMut(LogItem),
    progress: &mut dyn FnMut(u64),
) -> Result<(LogKind, LogStats), LogError> {
    let kind = detect_file(path)?;
    let open = || {
        std::fs::File::open(path).map_err(|source| LogError::Open {
            path: path.into(),
            source,
        })
    };
    match kind {
        LogKind::Dataflash => {
            let mut events = ardupilot::DataflashEvents::new(open()?, *options);
            let mut n = 0u64;
            while let Some(item) = events.next() {
                let item = item.map_err(|source| LogError::Dataflash {
                    path: path.into(),
                    source,
                })?;
                sink(item);
                n += 1;
                if n.is_multiple_of(65_536) {
                    progress(events.bytes_consumed());
                }
            }
            progress(events.bytes_consumed());
            Ok((kind, events.stats().clone()))
        }
        LogKind::Ulog => {
            let stats = px4::read_ulog(BufReader::new(open()?), options, sink).map_err(|source| LogError::Ulog {
                path: path.into(),
                source,
            })?;
            progress(std::fs::metadata(path).map(|m| m.len()).unwrap_or(0));
            Ok((kind, stats))
        }
        LogKind::Tlog => Err(LogError::Tlog { path: path.into() }),
    }
}
