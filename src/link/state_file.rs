//! The original parameter values saved before vrwcal's first write of each, and the revert that
//! restores them.
//!
//! The file is JSON (`serde_json`, already a dependency; a person can read and fix it):
//!
//! ```json
//! { "version": 1, "vehicles": { "ardupilot-sys1": { "EK3_ACC_P_NSE": 0.35 } } }
//! ```
//!
//! keyed by vehicle (autopilot and system id: two vehicles on one link keep apart) and parameter.
//! Only the first original of a parameter is kept: a later run that writes again must not
//! overwrite the value the vehicle had before vrwcal ever touched it. The file is written
//! atomically ([`save_atomic`]: a temporary file in the same directory, fsync, rename, fsync of
//! the directory), so a crash leaves the old or the new file, never half of one.
//!
//! The default location ([`default_path`]) is `vrwcal/state.json` in the user's data directory
//! from the `dirs` crate (`$XDG_DATA_HOME` or `~/.local/share` on Linux, `~/Library/Application
//! Support` on macOS, `%APPDATA%` on Windows): `dirs` is the small crate that answers exactly this
//! one question; `directories` adds project-qualified paths vrwcal does not need.
//!
//! [`RevertSession`] is the pure machine behind `vrwcal revert`: find the vehicle, PARAM_SET every
//! saved value with the same confirmation as a write ([`ParamWrite`]), report which were restored.

use std::collections::{BTreeMap, VecDeque};
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{MavMessage, MavModeFlag, MavType};
use serde::{Deserialize, Serialize};

use crate::link::events::{SessionAction, SessionEvent, WriteRecord};
use crate::link::param_write::{ParamWrite, WriteConfig, WriteFailure, WriteOutcome};
use crate::link::vehicle::{HEARTBEAT_PERIOD_US, VehicleInfo};
use crate::params::Autopilot;

/// The state file format version written.
pub const STATE_FILE_VERSION: u32 = 1;

/// Why the state file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum StateFileError {
    /// Reading failed (other than the file not existing, which is an empty state).
    #[error("cannot read the state file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// The content is not a vrwcal state file.
    #[error("the state file {path} is not valid ({message}); fix or move it, it holds the original parameter values")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Writing failed.
    #[error("cannot write the state file {path}: {source}")]
    Write {
        /// The file (or its temporary sibling).
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// No user data directory is known (no HOME); give `--state FILE`.
    #[error("no user data directory is known on this system; give the state file with --state FILE")]
    NoDataDir,
}

/// Which vehicle a saved value belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VehicleKey {
    /// MAVLink system id.
    pub system_id: u8,
    /// Autopilot.
    pub autopilot: Autopilot,
}

impl VehicleKey {
    /// The key in the file: `ardupilot-sys1`, `px4-sys42`.
    pub fn as_key(&self) -> String {
        let ap = match self.autopilot {
            Autopilot::Ardupilot => "ardupilot",
            Autopilot::Px4 => "px4",
        };
        format!("{ap}-sys{}", self.system_id)
    }
}

/// The saved original values of every vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedParams {
    /// Format version.
    pub version: u32,
    /// Vehicle key ([`VehicleKey::as_key`]) → parameter → original value.
    pub vehicles: BTreeMap<String, BTreeMap<String, f64>>,
}

impl Default for SavedParams {
    fn default() -> Self {
        Self {
            version: STATE_FILE_VERSION,
            vehicles: BTreeMap::new(),
        }
    }
}

impl SavedParams {
    /// The original of `name` on `vehicle`, if saved.
    pub fn original(&self, vehicle: &VehicleKey, name: &str) -> Option<f64> {
        self.vehicles.get(&vehicle.as_key())?.get(name).copied()
    }

    /// Saves `value` as the original of `name` unless one is saved already; true when inserted.
    pub fn insert(&mut self, vehicle: &VehicleKey, name: &str, value: f64) -> bool {
        let params = self.vehicles.entry(vehicle.as_key()).or_default();
        if params.contains_key(name) {
            return false;
        }
        params.insert(name.to_string(), value);
        true
    }

    /// Forgets the original of `name` (after it was restored).
    pub fn remove(&mut self, vehicle: &VehicleKey, name: &str) {
        let key = vehicle.as_key();
        if let Some(params) = self.vehicles.get_mut(&key) {
            params.remove(name);
            if params.is_empty() {
                self.vehicles.remove(&key);
            }
        }
    }

    /// Every saved (name, value) of `vehicle`.
    pub fn for_vehicle(&self, vehicle: &VehicleKey) -> Vec<(String, f64)> {
        self.vehicles
            .get(&vehicle.as_key())
            .map(|p| p.iter().map(|(n, v)| (n.clone(), *v)).collect())
            .unwrap_or_default()
    }
}

/// `vrwcal/state.json` in the user's data directory.
pub fn default_path() -> Result<PathBuf, StateFileError> {
    dirs::data_dir()
        .map(|d| d.join("vrwcal").join("state.json"))
        .ok_or(StateFileError::NoDataDir)
}

/// Reads the state file; a file that does not exist is an empty state.
pub fn load(path: &Path) -> Result<SavedParams, StateFileError> {
    let text = match fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(SavedParams::default()),
        Err(source) => {
            return Err(StateFileError::Read {
                path: path.to_path_buf(),
                source,
            });
        }
    };
    let saved: SavedParams = serde_json::from_str(&text).map_err(|e| StateFileError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    if saved.version != STATE_FILE_VERSION {
        return Err(StateFileError::Parse {
            path: path.to_path_buf(),
            message: format!("version {} (this vrwcal writes {STATE_FILE_VERSION})", saved.version),
        });
    }
    Ok(saved)
}

/// Writes the state file atomically: a temporary file in the same directory (created with the
/// directory if needed), fsync, rename over the old one, fsync of the directory.
pub fn save_atomic(path: &Path, saved: &SavedParams) -> Result<(), StateFileError> {
    let werr = |p: &Path| {
        let p = p.to_path_buf();
        move |source| StateFileError::Write { path: p, source }
    };
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&dir).map_err(werr(&dir))?;
    let file_name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{file_name}.tmp-{}", std::process::id()));
    let json = serde_json::to_string_pretty(saved).expect("SavedParams always serializes");
    let result = (|| {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(json.as_bytes())?;
        f.write_all(b"\n")?;
        f.sync_all()?;
        fs::rename(&tmp, path)?;
        // The rename is durable only once the directory entry is.
        #[cfg(unix)]
        fs::File::open(&dir)?.sync_all()?;
        Ok(())
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result.map_err(werr(path))
}

/// Settings of a revert.
#[derive(Debug, Clone, PartialEq)]
pub struct RevertConfig {
    /// Our system id (default 255); the driver sends with [`RevertSession::own_header`].
    pub own_system_id: u8,
    /// Our component id (default 191).
    pub own_component_id: u8,
    /// Only this (system, component) is the vehicle (component 0: any component of that system,
    /// as `run` takes it: [`VehicleInfo::from_heartbeat`]); `None`: the first autopilot HEARTBEAT.
    pub target: Option<(u8, u8)>,
    /// Our HEARTBEAT's type.
    pub heartbeat_type: MavType,
    /// Write retries.
    pub write_retry: WriteConfig,
}

impl Default for RevertConfig {
    fn default() -> Self {
        Self {
            own_system_id: 255,
            own_component_id: 191,
            target: None,
            heartbeat_type: MavType::MAV_TYPE_GCS,
            write_retry: WriteConfig::default(),
        }
    }
}

/// What a revert did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RevertReport {
    /// The vehicle, once found.
    pub vehicle: Option<VehicleInfo>,
    /// One record per saved value: `old` is NaN (the value before the restore is not read),
    /// `new` the restored original.
    pub restores: Vec<WriteRecord>,
    /// Every saved value was restored and confirmed (true when nothing was saved).
    pub all_confirmed: bool,
}

/// Restores every saved original of the vehicle (see the module doc). Actions are
/// [`SessionAction::Send`] and [`SessionAction::Event`] (write_attempted / write_confirmed /
/// write_refused, vehicle_found).
#[derive(Debug, Clone)]
pub struct RevertSession {
    config: RevertConfig,
    saved: SavedParams,
    vehicle: Option<VehicleInfo>,
    queue: VecDeque<(String, f64)>,
    current: Option<ParamWrite>,
    restores: Vec<WriteRecord>,
    last_own_heartbeat_us: Option<u64>,
    done: bool,
}

impl RevertSession {
    /// A revert of the values in `saved`.
    pub fn new(config: RevertConfig, saved: SavedParams) -> Self {
        Self {
            config,
            saved,
            vehicle: None,
            queue: VecDeque::new(),
            current: None,
            restores: Vec::new(),
            last_own_heartbeat_us: None,
            done: false,
        }
    }

    /// One received message.
    pub fn on_message(&mut self, now_us: u64, header: &MavHeader, msg: &MavMessage, out: &mut Vec<SessionAction>) {
        if self.done || header.system_id > 255 {
            return;
        }
        if self.vehicle.is_none() {
            if let MavMessage::HEARTBEAT(hb) = msg {
                let Some(v) = VehicleInfo::from_heartbeat(header, hb, self.config.target) else {
                    return;
                };
                let (sys, comp, autopilot) = (v.system_id, v.component_id, v.autopilot);
                self.vehicle = Some(v);
                out.push(SessionAction::Event(SessionEvent::VehicleFound {
                    system_id: sys,
                    component_id: comp,
                    autopilot,
                }));
                self.queue = self
                    .saved
                    .for_vehicle(&VehicleKey {
                        system_id: sys,
                        autopilot,
                    })
                    .into();
                self.next(now_us, out);
            }
            return;
        }
        if let Some(w) = &mut self.current
            && let Some(outcome) = w.on_message(header, msg)
        {
            self.finish(outcome, out);
            self.next(now_us, out);
        }
    }

    /// Time passing: own HEARTBEAT at 1 Hz, retries.
    pub fn on_tick(&mut self, now_us: u64, out: &mut Vec<SessionAction>) {
        if self
            .last_own_heartbeat_us
            .is_none_or(|t| now_us.saturating_sub(t) >= HEARTBEAT_PERIOD_US)
        {
            self.last_own_heartbeat_us = Some(now_us);
            out.push(SessionAction::Send(MavMessage::HEARTBEAT(
                mavlink::dialects::ardupilotmega::HEARTBEAT_DATA {
                    custom_mode: 0,
                    mavtype: self.config.heartbeat_type,
                    autopilot: mavlink::dialects::ardupilotmega::MavAutopilot::MAV_AUTOPILOT_INVALID,
                    base_mode: MavModeFlag::empty(),
                    system_status: mavlink::dialects::ardupilotmega::MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                },
            )));
        }
        let Some(w) = &mut self.current else { return };
        let before = w.tries();
        let mut msgs = Vec::new();
        let outcome = w.on_tick(now_us, &mut msgs);
        if w.tries() > before {
            out.push(SessionAction::Event(SessionEvent::WriteAttempted {
                name: w.name().to_string(),
                old: w.old(),
                new: w.new_value(),
                attempt: w.tries(),
            }));
        }
        out.extend(msgs.into_iter().map(SessionAction::Send));
        if let Some(o) = outcome {
            self.finish(o, out);
            self.next(now_us, out);
        }
    }

    /// Ends now: a restore in flight and the ones not started are reported as unconfirmed.
    pub fn on_shutdown(&mut self, out: &mut Vec<SessionAction>) {
        if let Some(w) = &self.current {
            let o = w.abandon();
            self.finish(o, out);
        }
        while let Some((name, value)) = self.queue.pop_front() {
            self.restores.push(WriteRecord {
                name,
                old: f64::NAN,
                new: value,
                tries: 0,
                confirmed: false,
                why_not: Some(WriteFailure::Unconfirmed { last_echo: None }),
            });
        }
        self.done = true;
    }

    fn next(&mut self, now_us: u64, out: &mut Vec<SessionAction>) {
        let Some(v) = self.vehicle else { return };
        let Some((name, value)) = self.queue.pop_front() else {
            self.done = true;
            return;
        };
        let mut msgs = Vec::new();
        let w = ParamWrite::start(
            now_us,
            (v.system_id, v.component_id),
            &name,
            f64::NAN,
            value,
            self.config.write_retry,
            &mut msgs,
        );
        out.push(SessionAction::Event(SessionEvent::WriteAttempted {
            name,
            old: f64::NAN,
            new: w.new_value(),
            attempt: 1,
        }));
        out.extend(msgs.into_iter().map(SessionAction::Send));
        self.current = Some(w);
    }

    fn finish(&mut self, outcome: WriteOutcome, out: &mut Vec<SessionAction>) {
        let Some(w) = self.current.take() else { return };
        let (name, new, tries) = (w.name().to_string(), w.new_value(), w.tries());
        let (confirmed, why_not) = match outcome {
            WriteOutcome::Confirmed { .. } => (true, None),
            WriteOutcome::Failed(f) => (false, Some(f)),
        };
        if confirmed {
            if let Some(v) = self.vehicle {
                self.saved.remove(
                    &VehicleKey {
                        system_id: v.system_id,
                        autopilot: v.autopilot,
                    },
                    &name,
                );
            }
            out.push(SessionAction::Event(SessionEvent::WriteConfirmed {
                name: name.clone(),
                old: f64::NAN,
                new,
                tries,
            }));
        } else if let Some(why) = why_not.clone() {
            out.push(SessionAction::Event(SessionEvent::WriteRefused {
                name: name.clone(),
                old: f64::NAN,
                new,
                tries,
                why,
            }));
        }
        self.restores.push(WriteRecord {
            name,
            old: f64::NAN,
            new,
            tries,
            confirmed,
            why_not,
        });
    }

    /// The header to send with (own ids; the connection fills in the sequence number).
    pub fn own_header(&self) -> MavHeader {
        MavHeader {
            system_id: u32::from(self.config.own_system_id),
            component_id: self.config.own_component_id,
            sequence: 0,
        }
    }

    /// Every saved value restored or failed (or nothing to restore for the vehicle found).
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The state left: the saved values minus the ones restored and confirmed (the driver writes
    /// it back with [`save_atomic`]).
    pub fn remaining(&self) -> &SavedParams {
        &self.saved
    }

    /// What was restored.
    pub fn report(&self) -> RevertReport {
        RevertReport {
            vehicle: self.vehicle,
            restores: self.restores.clone(),
            all_confirmed: self.restores.iter().all(|r| r.confirmed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::param_name;
    use crate::link::test_support::{hdr, heartbeat, param_value};
    use mavlink::dialects::ardupilotmega::MavAutopilot;

    const AP1: VehicleKey = VehicleKey {
        system_id: 1,
        autopilot: Autopilot::Ardupilot,
    };

    #[test]
    fn first_original_is_kept() {
        let mut s = SavedParams::default();
        assert!(s.insert(&AP1, "EK3_ACC_P_NSE", 0.35));
        assert!(!s.insert(&AP1, "EK3_ACC_P_NSE", 0.5));
        assert_eq!(s.original(&AP1, "EK3_ACC_P_NSE"), Some(0.35));
        let px4 = VehicleKey {
            system_id: 1,
            autopilot: Autopilot::Px4,
        };
        assert_eq!(s.original(&px4, "EK3_ACC_P_NSE"), None);
    }

    #[test]
    fn saves_atomically_and_loads_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sub").join("state.json");
        assert_eq!(load(&path).unwrap(), SavedParams::default());
        let mut s = SavedParams::default();
        s.insert(&AP1, "EK3_ACC_P_NSE", 0.35);
        save_atomic(&path, &s).unwrap();
        assert_eq!(load(&path).unwrap(), s);
        let text = fs::read_to_string(&path).unwrap();
        assert!(text.contains("\"ardupilot-sys1\"") && text.contains("EK3_ACC_P_NSE"));
        // no temporary left beside it
        let names: Vec<_> = fs::read_dir(path.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names.len(), 1);
        fs::write(&path, "{ not json").unwrap();
        assert!(matches!(load(&path), Err(StateFileError::Parse { .. })));
    }

    #[test]
    fn default_path_is_in_the_user_data_directory() {
        let p = default_path().unwrap();
        assert!(p.ends_with("vrwcal/state.json"), "{}", p.display());
        assert_eq!(p.parent().unwrap().parent(), dirs::data_dir().as_deref());
    }

    #[test]
    fn nothing_saved_for_the_vehicle_is_done_at_once_and_confirmed() {
        let mut s = SavedParams::default();
        s.insert(
            &VehicleKey {
                system_id: 2,
                autopilot: Autopilot::Ardupilot,
            },
            "EK3_ACC_P_NSE",
            0.35,
        );
        let mut r = RevertSession::new(RevertConfig::default(), s);
        let mut out = Vec::new();
        r.on_message(
            0,
            &hdr(1, 1),
            &heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false),
            &mut out,
        );
        assert!(r.is_done() && r.report().all_confirmed && r.report().restores.is_empty());
        assert!(sends(&out).is_empty());
    }

    fn sends(out: &[SessionAction]) -> Vec<(String, f32)> {
        out.iter()
            .filter_map(|a| match a {
                SessionAction::Send(MavMessage::PARAM_SET(p)) => Some((param_name(&p.param_id), p.param_value)),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn revert_restores_every_saved_value_with_confirmation() {
        let mut s = SavedParams::default();
        s.insert(&AP1, "EK3_ACC_P_NSE", 0.35);
        s.insert(&AP1, "EK3_VELNE_M_NSE", 0.5);
        let mut r = RevertSession::new(RevertConfig::default(), s);
        let mut out = Vec::new();
        r.on_message(
            0,
            &hdr(1, 1),
            &heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false),
            &mut out,
        );
        assert_eq!(sends(&out), [("EK3_ACC_P_NSE".to_string(), 0.35)]);
        r.on_message(1000, &hdr(1, 1), &param_value("EK3_ACC_P_NSE", 0.35), &mut out);
        assert_eq!(sends(&out).len(), 2);
        r.on_message(2000, &hdr(1, 1), &param_value("EK3_VELNE_M_NSE", 0.5), &mut out);
        assert!(r.is_done());
        let rep = r.report();
        assert!(rep.all_confirmed && rep.restores.len() == 2);
        assert!(r.remaining().vehicles.is_empty());
    }

    #[test]
    fn revert_unconfirmed_is_reported_and_kept() {
        let mut s = SavedParams::default();
        s.insert(&AP1, "EK3_ACC_P_NSE", 0.35);
        let mut r = RevertSession::new(RevertConfig::default(), s.clone());
        let mut out = Vec::new();
        r.on_message(
            0,
            &hdr(1, 1),
            &heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false),
            &mut out,
        );
        for k in 1..=40 {
            r.on_tick(k * 100_000, &mut out);
        }
        assert!(r.is_done());
        assert_eq!(sends(&out).len(), 3);
        let rep = r.report();
        assert!(!rep.all_confirmed);
        assert_eq!(rep.restores[0].why_not, Some(WriteFailure::NoEcho));
        assert_eq!(r.remaining(), &s);
    }
}
