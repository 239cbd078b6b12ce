//! `run --log FILE`: the run's events, notes and estimates as JSON lines.

use std::io::Write;
use std::path::PathBuf;
use std::time::{SystemTime, UNIX_EPOCH};

/// The event log could not be created or written.
#[derive(Debug, thiserror::Error)]
#[error("event log {}: {source}", path.display())]
pub struct EventLogError {
    /// The log file.
    pub path: PathBuf,
    /// The error.
    #[source]
    pub source: std::io::Error,
}

/// JSONL event log: one object per line, `t_s` (since start) and `unix_us` on each.
pub struct EventLog {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl EventLog {
    /// Creates (truncates) the log at `path`.
    pub fn create(path: PathBuf) -> Result<Self, EventLogError> {
        let file = match std::fs::File::create(&path) {
            Ok(file) => file,
            Err(source) => return Err(EventLogError { path, source }),
        };
        Ok(Self {
            path,
            out: std::io::BufWriter::new(file),
        })
    }

    /// The log's path.
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    /// One line: `t_s`, `unix_us`, `kind`, then the fields of `body`; flushed, so a run that
    /// is killed keeps every line written.
    pub fn line(&mut self, t_s: f64, kind: &str, body: serde_json::Value) -> Result<(), EventLogError> {
        let mut obj = serde_json::Map::new();
        obj.insert("t_s".into(), serde_json::json!((t_s * 1e3).round() / 1e3));
        obj.insert("unix_us".into(), serde_json::json!(unix_now_us()));
        obj.insert("kind".into(), serde_json::json!(kind));
        if let serde_json::Value::Object(fields) = body {
            obj.extend(fields);
        }
        let text = serde_json::Value::Object(obj).to_string();
        writeln!(self.out, "{text}")
            .and_then(|()| self.out.flush())
            .map_err(|source| EventLogError {
                path: self.path.clone(),
                source,
            })
    }
}

/// Microseconds since the Unix epoch (the receive stamp of a live message).
pub fn unix_now_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// A JSON number, or null where JSON has none (NaN, ±∞).
pub fn finite_or_null(x: f64) -> serde_json::Value {
    if x.is_finite() {
        serde_json::json!(x)
    } else {
        serde_json::Value::Null
    }
}
