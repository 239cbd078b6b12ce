//! `vrwcal run --tlog FILE`: the pipeline's input as a .tlog, so that `vrwcal replay FILE` gives
//! the live run's estimate, verdict and recommendation exactly.
//!
//! Each record is one message the driver gave the pipeline, in that order, stamped with the
//! receive time (Unix µs) the pipeline was given with it. Messages the pipeline never saw are not
//! in it: those before the vehicle's first HEARTBEAT (there was no pipeline yet) and the IMU
//! samples held back until the IMU stream request was answered (see [`super::driver`]); what
//! was withheld live is withheld from the replay by construction, whatever decided it.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MavHeader, MavlinkVersion};

use crate::tlog::TlogWriter;

/// The recording of one run's pipeline input.
pub struct InputRecorder {
    path: PathBuf,
    out: TlogWriter<BufWriter<File>>,
}

impl std::fmt::Debug for InputRecorder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InputRecorder").field("path", &self.path).finish()
    }
}

impl InputRecorder {
    /// Creates (truncates) the file at `path`.
    pub fn create(path: &Path) -> std::io::Result<Self> {
        Ok(Self {
            path: path.to_path_buf(),
            out: TlogWriter::new(BufWriter::new(File::create(path)?)),
        })
    }

    /// The file written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends `msg` from `header`, received at `rx_unix_us`, as a MAVLink 2 frame.
    pub fn record(&mut self, rx_unix_us: u64, header: &MavHeader, msg: &MavMessage) -> std::io::Result<()> {
        self.out.write(rx_unix_us, header, msg, MavlinkVersion::V2)
    }

    /// Writes out what is buffered.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}
