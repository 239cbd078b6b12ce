//! What a session did, as the run summary lists it.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::link::capacity::LinkCapacity;
use crate::link::events::{LinkState, WriteRecord};
use crate::link::streams::StreamStatus;
use crate::link::vehicle::VehicleInfo;
use crate::link::write_guard::BlockReason;

/// A parameter that is not written again in this run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Refusal {
    /// Parameter.
    pub name: String,
    /// Why.
    #[serde(flatten)]
    pub why: BlockReason,
}

/// What the session learned and did (serde, for the final summary).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionReport {
    /// The target, once found.
    pub vehicle: Option<VehicleInfo>,
    /// Link phase and why the next write waits.
    pub link: LinkState,
    /// Armed at the last HEARTBEAT.
    pub armed: Option<bool>,
    /// The streams: requested and measured rates.
    pub rates: Vec<StreamStatus>,
    /// Vehicle parameters read (latest values).
    pub vehicle_params: BTreeMap<String, f64>,
    /// Parameters that got no answer.
    pub missing_params: Vec<String>,
    /// Why writing is off for the run, if it is.
    pub writing_disabled: Option<String>,
    /// Every write.
    pub writes: Vec<WriteRecord>,
    /// Parameters not written again in this run, and why.
    pub refusals: Vec<Refusal>,
    /// Link losses.
    pub link_losses: u32,
    /// Reboots seen.
    pub reboots: u32,
    /// Events emitted.
    pub events: u64,
    /// Ticks on which the guard let a write through, or would have but for `--write off`/`ask`
    /// or the vehicle being armed: how long a value stood ready to be written.
    pub write_ready_ticks: u64,
    /// What the link carries and what follows from it.
    pub link_capacity: LinkCapacity,
}
