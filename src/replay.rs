//! Replaying a recorded log through the [`Pipeline`]: open, choose the configuration, stream every
//! record, and summarise.
//!
//! Without an explicit configuration, the autopilot is learned from the log's first autopilot
//! HEARTBEAT (a first pass that stops there) and the matching embedded configuration is used;
//! the summary says which. A log without one is read as ArduPilot's, with a warning.

use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

use crate::diagnostics::selection::SelectionConfig;
use crate::estimators::Method;
use crate::ingest::assemble::NoiseOverride;
use crate::ingest::decode::autopilot_of;
use crate::ingest::latency_options::LatencyMode;
use crate::ingest::reason::SkipReason;
use crate::params::Autopilot;
use crate::pipeline::{IngestError, Pipeline, PipelineConfig};
use crate::report::Summary;
use crate::tlog::{TlogItem, TlogReader};

/// Why a log could not be replayed.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The file could not be opened.
    #[error("cannot open {path}: {source}")]
    Open {
        /// The log.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// Reading failed part way.
    #[error("reading {path} failed: {source}")]
    Read {
        /// The log.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The log gave no estimate.
    #[error("{path}: {source}")]
    Ingest {
        /// The log.
        path: PathBuf,
        /// What was missing.
        source: IngestError,
    },
}

/// How to replay: the configuration (or `None`: embedded, by the log's autopilot), the method
/// and the command-line noise overrides.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// An explicit, already checked configuration; `None` chooses the embedded one.
    pub config: Option<PipelineConfig>,
    /// The estimation method (used when `config` is `None`; an explicit config carries its own).
    pub method: Method,
    /// Noise overrides (used when `config` is `None`; an explicit config carries its own).
    pub noise: NoiseOverride,
    /// Which data count (`--from/--to`, attitude limit); applied to either configuration.
    pub selection: SelectionConfig,
    /// `--latency` (used when `config` is `None`; an explicit config carries its own).
    pub latency: Option<LatencyMode>,
}

/// The autopilot named by the first autopilot HEARTBEAT of a tlog, reading no further.
pub fn detect_autopilot<R: Read>(source: R) -> Result<Option<Autopilot>, std::io::Error> {
    for item in TlogReader::new(source) {
        if let TlogItem::Record(r) = item?
            && let Some(ap) = autopilot_of(&r.message)
        {
            return Ok(Some(ap));
        }
    }
    Ok(None)
}

/// The configuration a tlog is replayed with: the explicit one, or the embedded one of the
/// autopilot its first HEARTBEAT names; the second value is the warning when it names none.
pub fn tlog_config(path: &Path, options: &ReplayOptions) -> Result<(PipelineConfig, Option<String>), ReplayError> {
    let mut warning = None;
    let config = match &options.config {
        Some(c) => c.clone(),
        None => {
            let file = File::open(path).map_err(|source| ReplayError::Open {
                path: path.into(),
                source,
            })?;
            let autopilot = detect_autopilot(BufReader::new(file)).map_err(|source| ReplayError::Read {
                path: path.into(),
                source,
            })?;
            let ap = autopilot.unwrap_or_else(|| {
                warning = Some(
                    "the log has no autopilot HEARTBEAT: read as ArduPilot telemetry; give --config for another \
                     autopilot"
                        .to_string(),
                );
                Autopilot::Ardupilot
            });
            PipelineConfig::embedded(ap, options.method)
                .with_noise(options.noise)
                .with_latency_mode(options.latency)
        }
    }
    .with_selection(options.selection);
    Ok((config, warning))
}

/// One pass over the tlog at `path`: every item (an intact record, or why bytes were skipped) to
/// `on_item` in file order, which returns `false` to end the pass there; `progress(bytes_read,
/// total_bytes)` every few thousand records and at the end.
pub fn read_tlog(
    path: &Path,
    on_item: &mut dyn FnMut(&TlogItem) -> bool,
    progress: &mut dyn FnMut(u64, u64),
) -> Result<(), ReplayError> {
    let file = File::open(path).map_err(|source| ReplayError::Open {
        path: path.into(),
        source,
    })?;
    let total = file.metadata().map(|m| m.len()).unwrap_or(0);
    let mut reader = TlogReader::new(file);
    let mut records = 0u64;
    while let Some(item) = reader.next() {
        let item = item.map_err(|source| ReplayError::Read {
            path: path.into(),
            source,
        })?;
        if !on_item(&item) {
            break;
        }
        if matches!(item, TlogItem::Record(_)) {
            records += 1;
            if records.is_multiple_of(16_384) {
                progress(reader.bytes_read(), total);
            }
        }
    }
    progress(total, total);
    Ok(())
}

/// Replays the tlog at `path` in flight only (no at-rest calibration: that is
/// [`crate::logs::replay::replay_file`], for every kind of log); `progress(bytes_read,
/// total_bytes)` is called every few thousand records.
pub fn replay_tlog(path: &Path, options: ReplayOptions, progress: &dyn Fn(u64, u64)) -> Result<Summary, ReplayError> {
    let (config, extra_warning) = tlog_config(path, &options)?;
    let mut pipeline = Pipeline::new(config, path.display().to_string());
    read_tlog(
        path,
        &mut |item| {
            match item {
                TlogItem::Record(r) => pipeline.push_message(r.unix_us, &r.header, &r.message),
                TlogItem::Skipped(k) => pipeline.count_skipped(SkipReason::Corrupt(*k), 1),
            }
            true
        },
        &mut |done, total| progress(done, total),
    )?;
    pipeline.finish();
    pipeline.check_usable().map_err(|source| ReplayError::Ingest {
        path: path.into(),
        source,
    })?;
    let mut summary = pipeline.summary();
    summary.warnings.extend(extra_warning);
    Ok(summary)
}
