//! The session's write policy: a recommendation becomes a proposal ([`write_guard::decide`]), the
//! original is saved, the user asked (`Ask`), the PARAM_SET confirmed by its echo; a parameter
//! changed by someone else stops being written.

use crate::link::param_read::vehicle_prediction_dt_s;
use crate::link::param_write::{ParamWrite, WriteOutcome};
use crate::link::same_f32;
use crate::link::state_file::VehicleKey;
use crate::link::write_guard::{self, BlockReason, GuardInput, Proposal, Recommendation, WaitReason};

use super::*;

impl Session {
    pub(super) fn on_param_value_elsewhere(
        &mut self,
        now_us: u64,
        name: String,
        value: f64,
        out: &mut Vec<SessionAction>,
    ) {
        let Some(&known) = self.params.get(&name) else { return };
        if same_f32(known, value) {
            return;
        }
        if let Some(&(old, new, until_us)) = self.settling.get(&name)
            && now_us <= until_us
            && (same_f32(old, value) || same_f32(new, value))
        {
            return;
        }
        self.params.insert(name.clone(), value);
        self.emit(
            out,
            SessionEvent::ParamChangedElsewhere {
                name: name.clone(),
                expected: known,
                seen: value,
            },
        );
        if self.config.allow_list.contains(&name) {
            self.blocked.insert(
                name,
                BlockReason::ChangedElsewhere {
                    expected: known,
                    seen: value,
                },
            );
        }
    }

    pub(super) fn finish_write(&mut self, now_us: u64, outcome: WriteOutcome, out: &mut Vec<SessionAction>) {
        let Some(InFlight { write, .. }) = self.in_flight.take() else {
            return;
        };
        let (name, old, new, tries) = (write.name().to_string(), write.old(), write.new_value(), write.tries());
        self.settling.insert(name.clone(), (old, new, now_us + SETTLE_US));
        match outcome {
            WriteOutcome::Confirmed { echoed } => {
                self.params.insert(name.clone(), echoed);
                self.writes.push(WriteRecord {
                    name: name.clone(),
                    old,
                    new,
                    tries,
                    confirmed: true,
                    why_not: None,
                });
                self.emit(out, SessionEvent::WriteConfirmed { name, old, new, tries });
            }
            WriteOutcome::Failed(failure) => {
                if let Some(v) = write.last_echo() {
                    self.params.insert(name.clone(), v);
                }
                self.writes.push(WriteRecord {
                    name: name.clone(),
                    old,
                    new,
                    tries,
                    confirmed: false,
                    why_not: Some(failure.clone()),
                });
                self.blocked.insert(
                    name.clone(),
                    BlockReason::WriteFailed {
                        failure: failure.clone(),
                    },
                );
                self.emit(
                    out,
                    SessionEvent::WriteRefused {
                        name,
                        old,
                        new,
                        tries,
                        why: failure,
                    },
                );
            }
        }
        if self.shutting_down {
            self.finished = true;
        }
    }

    pub(super) fn disable_writing(&mut self, why: String, out: &mut Vec<SessionAction>) {
        if self.writing_disabled.is_none() {
            self.writing_disabled = Some(why.clone());
            self.emit(out, SessionEvent::WritingDisabled { why });
        }
    }

    /// Session-level reasons first, then the pure guard (with `allow_armed` as given: the
    /// configured one, or `true` to ask whether only the arming state holds a write back).
    pub(super) fn decide(
        &self,
        now_us: u64,
        recommendation: Option<&Recommendation>,
        allow_armed: bool,
    ) -> Result<Proposal, WaitReason> {
        let vehicle = self.vehicle.ok_or(WaitReason::NoVehicle)?;
        if self.shutting_down {
            return Err(WaitReason::ShuttingDown);
        }
        if self.phase == LinkPhase::Lost {
            return Err(WaitReason::LinkLost);
        }
        if !self.params_done {
            return Err(WaitReason::ReadingParams);
        }
        if let Some(why) = &self.writing_disabled {
            return Err(WaitReason::WritingDisabled { why: why.clone() });
        }
        if self.in_flight.is_some() {
            return Err(WaitReason::WriteInProgress);
        }
        if self.pending_save.is_some() {
            return Err(WaitReason::SavingOriginal);
        }
        if self.pending_ask.is_some() {
            return Err(WaitReason::AwaitingAnswer);
        }
        let name = recommendation.map(|r| r.name).unwrap_or_default();
        write_guard::decide(
            &self.config.guard,
            &GuardInput {
                recommendation,
                current: self.params.get(name).copied(),
                vehicle_dt_s: vehicle_prediction_dt_s(vehicle.autopilot, &self.params),
                armed: self.armed,
                allow_armed,
                allow_list: &self.config.allow_list,
                blocked: self.blocked.get(name),
                last_write_us: self.last_write_us,
                now_us,
            },
        )
    }

    pub(super) fn vehicle_key(&self) -> Option<VehicleKey> {
        self.vehicle.map(|v| VehicleKey {
            system_id: v.system_id,
            autopilot: v.autopilot,
        })
    }

    /// Saves the original first (unless an earlier run saved it), then writes.
    pub(super) fn begin_write(&mut self, now_us: u64, p: Proposal, out: &mut Vec<SessionAction>) {
        let Some(key) = self.vehicle_key() else { return };
        if self.config.saved.original(&key, &p.name).is_some() {
            self.start_write(now_us, p, out);
        } else {
            out.push(SessionAction::SaveOriginal {
                name: p.name.clone(),
                value: p.old,
            });
            self.pending_save = Some(p);
            self.waiting = Some(WaitReason::SavingOriginal);
        }
    }

    pub(super) fn start_write(&mut self, now_us: u64, p: Proposal, out: &mut Vec<SessionAction>) {
        let Some(target) = self.target() else { return };
        let mut msgs = Vec::new();
        let write = ParamWrite::start(
            now_us,
            target,
            &p.name,
            p.old,
            p.new,
            self.config.write_retry,
            &mut msgs,
        );
        self.last_write_us = Some(now_us);
        Self::send_all(out, msgs);
        self.emit(
            out,
            SessionEvent::WriteAttempted {
                name: p.name.clone(),
                old: p.old,
                new: write.new_value(),
                attempt: 1,
            },
        );
        self.in_flight = Some(InFlight { write });
        self.waiting = Some(WaitReason::WriteInProgress);
    }

    /// The driver's answer to [`SessionAction::SaveOriginal`]: `Ok` once the state file holds
    /// the value (the write then starts), `Err(message)` when it could not be written (writing is
    /// then off for the run: nothing is written without a saved original).
    pub fn on_save_result(&mut self, now_us: u64, result: Result<(), String>, out: &mut Vec<SessionAction>) {
        let Some(p) = self.pending_save.take() else { return };
        match result {
            Ok(()) => {
                if let Some(key) = self.vehicle_key() {
                    self.config.saved.insert(&key, &p.name, p.old);
                }
                if self.shutting_down || self.phase != LinkPhase::Connected {
                    return;
                }
                self.start_write(now_us, p, out);
            }
            Err(e) => self.disable_writing(
                format!("the state file could not be written ({e}); nothing is written without the original saved"),
                out,
            ),
        }
    }

    /// The user's answer to [`SessionAction::Ask`]. A yes starts the write if nothing changed
    /// meanwhile (link, arming, blocks); a no waits for the write interval before asking again.
    pub fn on_user_answer(&mut self, now_us: u64, approved: bool, out: &mut Vec<SessionAction>) {
        let Some(p) = self.pending_ask.take() else { return };
        if !approved {
            self.last_write_us = Some(now_us);
            self.emit(
                out,
                SessionEvent::WriteDeclined {
                    name: p.name,
                    new: p.new,
                },
            );
            return;
        }
        let still_ok = !self.shutting_down
            && self.phase == LinkPhase::Connected
            && self.writing_disabled.is_none()
            && self.in_flight.is_none()
            && !self.blocked.contains_key(&p.name)
            && (self.config.allow_armed || self.armed == Some(false))
            && self.params.get(&p.name).is_some_and(|&v| same_f32(v, p.old));
        if still_ok {
            self.begin_write(now_us, p, out);
        }
    }
}
