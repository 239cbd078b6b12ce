//! The raw-data CSV format: what `simulate --export-csv` writes and `estimate` reads.
//!
//! Header `t,dv_x,dv_y,z_px,z_vx,z_py,z_vy` for axes x, y (in general `t`, one `dv_<axis>` per
//! axis, then `z_p<axis>,z_v<axis>` per axis), units s, m/s, m, m/s. Row k holds the feedback
//! taken at t_k and the accelerometer delta-v accumulated over `[t_k, t_{k+1})`; the last row's
//! delta-v is unused. A bad row is an error naming its line; nothing is dropped silently.

use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use crate::sim::Dataset;

/// Why a CSV file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CsvError {
    /// The file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The header is not the one the scenario's axes imply.
    #[error("{path}:1: header is `{found}`, expected `{expected}`")]
    Header {
        /// The file.
        path: PathBuf,
        /// The header found.
        found: String,
        /// The header expected.
        expected: String,
    },
    /// A data row is malformed.
    #[error("{path}:{line}: {problem}")]
    Row {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        problem: String,
    },
    /// The file has fewer than the rows an estimate needs.
    #[error("{path}: {rows} data rows; at least {needed} are needed")]
    TooShort {
        /// The file.
        path: PathBuf,
        /// Rows found.
        rows: usize,
        /// Rows needed.
        needed: usize,
    },
}

/// The header line for the axes `axes`.
pub fn header<S: AsRef<str>>(axes: &[S]) -> String {
    let mut cols = vec!["t".to_string()];
    cols.extend(axes.iter().map(|a| format!("dv_{}", a.as_ref())));
    for a in axes {
        cols.push(format!("z_p{}", a.as_ref()));
        cols.push(format!("z_v{}", a.as_ref()));
    }
    cols.join(",")
}

/// Writes `data` to `path`.
pub fn write<const A: usize>(path: &Path, axes: &[String; A], data: &Dataset<A>) -> Result<(), CsvError> {
    let io = |source| CsvError::Io {
        path: path.into(),
        source,
    };
    let mut w = std::io::BufWriter::new(std::fs::File::create(path).map_err(io)?);
    writeln!(w, "{}", header(axes)).map_err(io)?;
    for k in 0..data.len() {
        let mut line = format!("{:?}", data.t_s[k]);
        for v in data.dv_mps[k] {
            line.push_str(&format!(",{v:?}"));
        }
        for j in 0..A {
            line.push_str(&format!(",{:?},{:?}", data.pos_m[k][j], data.vel_mps[k][j]));
        }
        writeln!(w, "{line}").map_err(io)?;
    }
    w.flush().map_err(io)
}

/// Reads `path`, whose header must match `axes`.
pub fn read<const A: usize>(path: &Path, axes: &[String; A]) -> Result<Dataset<A>, CsvError> {
    let io = |source| CsvError::Io {
        path: path.into(),
        source,
    };
    let reader = BufReader::new(std::fs::File::open(path).map_err(io)?);
    let mut lines = reader.lines();
    let expected = header(axes);
    let found = lines.next().transpose().map_err(io)?.unwrap_or_default();
    if found.trim() != expected {
        return Err(CsvError::Header {
            path: path.into(),
            found: found.trim().into(),
            expected,
        });
    }
    let columns = 1 + 3 * A;
    let mut data = Dataset::<A>::default();
    for (i, line) in lines.enumerate() {
        let line_no = i + 2;
        let line = line.map_err(io)?;
        let row_err = |problem: String| CsvError::Row {
            path: path.into(),
            line: line_no,
            problem,
        };
        if line.trim().is_empty() {
            return Err(row_err("empty line".into()));
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if cells.len() != columns {
            return Err(row_err(format!("{} columns, expected {columns}", cells.len())));
        }
        let mut values = Vec::with_capacity(columns);
        for (c, cell) in cells.iter().enumerate() {
            let v: f64 = cell
                .parse()
                .map_err(|_| row_err(format!("column {} (`{cell}`) is not a number", c + 1)))?;
            if !v.is_finite() {
                return Err(row_err(format!("column {} is {v}; values must be finite", c + 1)));
            }
            values.push(v);
        }
        if let Some(&prev) = data.t_s.last()
            && values[0] <= prev
        {
            return Err(row_err(format!(
                "time {} does not increase (previous row {prev})",
                values[0]
            )));
        }
        data.t_s.push(values[0]);
        data.dv_mps.push(std::array::from_fn(|j| values[1 + j]));
        data.pos_m.push(std::array::from_fn(|j| values[1 + A + 2 * j]));
        data.vel_mps.push(std::array::from_fn(|j| values[2 + A + 2 * j]));
    }
    Ok(data)
}
