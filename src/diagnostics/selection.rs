//! What data count: a pure filter the pipeline asks about every event before the assembler sees
//! it. In-air segments only, an optional `--from/--to` window, and no data while the attitude is
//! beyond a limit (a crash); every exclusion is counted by reason.
//!
//! **In air.** When the vehicle reports its landed state (EXTENDED_SYS_STATE), only `InAir`
//! counts (take-off and landing are ground contact and ground effect). Otherwise, when it reports
//! whether it is armed (HEARTBEAT), an armed vehicle counts once it has moved — a feedback speed
//! above [`SelectionConfig::moving_speed_mps`] or a climb of [`SelectionConfig::moving_climb_m`]
//! above where it armed — until it disarms. A vehicle that reports neither: everything counts,
//! and the report says the flight state was unknown.
//!
//! **Attitude.** A tilt (angle between body down and NED down) beyond
//! [`SelectionConfig::max_tilt_deg`] excludes data from that sample until
//! [`SelectionConfig::tilt_hold_s`] after the attitude is back within the limit.
//!
//! **Window.** `from_s`/`to_s` are seconds since the first event's time (the log's start in the
//! vehicle's clock).
//!
//! Excluded events are dropped before the assembler, so its chain breaks at each excluded
//! stretch (a feedback gap) and restarts after it.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::ingest::event::{Event, FlightState, LandedState, Position};

/// Which data count.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SelectionConfig {
    /// Keep data from this many seconds after the first event (`--from`).
    pub from_s: Option<f64>,
    /// Keep data up to this many seconds after the first event (`--to`).
    pub to_s: Option<f64>,
    /// Largest tilt counted (deg).
    pub max_tilt_deg: f64,
    /// Time excluded after the tilt is back within the limit (s).
    pub tilt_hold_s: f64,
    /// Feedback speed that says an armed vehicle is flying (m/s).
    pub moving_speed_mps: f64,
    /// Climb above the armed altitude that says an armed vehicle is flying (m).
    pub moving_climb_m: f64,
    /// Count only in-air data (false: ground and disarmed data count too, for bench logs; the
    /// verdict still judges what they give).
    pub in_air_only: bool,
}

impl Default for SelectionConfig {
    fn default() -> Self {
        Self {
            from_s: None,
            to_s: None,
            max_tilt_deg: 60.0,
            tilt_hold_s: 2.0,
            moving_speed_mps: 0.5,
            moving_climb_m: 1.0,
            in_air_only: true,
        }
    }
}

/// Why an event was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Exclusion {
    /// Before `--from` or after `--to`.
    OutsideWindow,
    /// The vehicle reported itself on the ground.
    OnGround,
    /// Taking off or landing.
    TakeoffOrLanding,
    /// Not armed (no landed state reported).
    Disarmed,
    /// Armed but not yet moving (no landed state reported).
    NotYetMoving,
    /// Tilt beyond the limit, or within the hold time after it.
    AttitudeLimit,
}

impl Exclusion {
    /// Every reason, in report order.
    pub const ALL: [Exclusion; 6] = [
        Exclusion::OutsideWindow,
        Exclusion::OnGround,
        Exclusion::TakeoffOrLanding,
        Exclusion::Disarmed,
        Exclusion::NotYetMoving,
        Exclusion::AttitudeLimit,
    ];
}

/// How the selector knew whether the vehicle was flying.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FlightStateSource {
    /// EXTENDED_SYS_STATE's landed state.
    LandedState,
    /// Armed (HEARTBEAT) and moving.
    ArmedAndMoving,
    /// Neither was reported: every event counted.
    Unknown,
}

/// What was kept and what was excluded, by reason.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SelectionReport {
    /// How in-air was decided.
    pub flight_state: FlightStateSource,
    /// Events passed on.
    pub kept_events: u64,
    /// Feedback samples passed on.
    pub kept_feedback: u64,
    /// Events excluded, by reason.
    pub excluded_events: BTreeMap<Exclusion, u64>,
    /// Feedback samples excluded, by reason (a measure of the time lost: feedback rate × s).
    pub excluded_feedback: BTreeMap<Exclusion, u64>,
    /// Largest tilt seen (deg).
    pub max_tilt_seen_deg: f64,
}

/// The pure data selector.
#[derive(Debug, Clone)]
pub struct DataSelector {
    config: SelectionConfig,
    start_us: Option<u64>,
    landed: Option<LandedState>,
    armed: Option<bool>,
    /// Armed and seen moving (cleared at disarm).
    airborne: bool,
    armed_altitude_m: Option<f64>,
    /// Excluded up to this time after an attitude beyond the limit.
    tilt_hold_until_us: Option<u64>,
    tilt_now_beyond: bool,
    max_tilt_deg: f64,
    kept: u64,
    kept_feedback: u64,
    excluded: BTreeMap<Exclusion, u64>,
    excluded_feedback: BTreeMap<Exclusion, u64>,
}

impl DataSelector {
    /// A selector with `config`.
    pub fn new(config: SelectionConfig) -> Self {
        Self {
            config,
            start_us: None,
            landed: None,
            armed: None,
            airborne: false,
            armed_altitude_m: None,
            tilt_hold_until_us: None,
            tilt_now_beyond: false,
            max_tilt_deg: 0.0,
            kept: 0,
            kept_feedback: 0,
            excluded: BTreeMap::new(),
            excluded_feedback: BTreeMap::new(),
        }
    }

    /// The vehicle's flight state: whether it is armed and its landed state, each when the
    /// message carried it.
    pub fn flight_state(&mut self, state: &FlightState) {
        if let Some(l) = state.landed {
            self.landed = Some(l);
        }
        if let Some(arm) = state.armed {
            if !arm {
                self.airborne = false;
                self.armed_altitude_m = None;
            }
            self.armed = Some(arm);
        }
    }

    /// Whether `event` counts; counts it either way. A flight-state event updates the selector
    /// and always passes (it is no data).
    pub fn admit(&mut self, event: &Event) -> bool {
        if let Event::Flight(f) = event {
            self.flight_state(f);
            return true;
        }
        let time_us = event.time_us();
        let start = *self.start_us.get_or_insert(time_us);
        if let Event::Attitude(a) = event {
            let [_, x, y, _] = a.q_body_to_ned;
            let norm2: f64 = a.q_body_to_ned.iter().map(|v| v * v).sum();
            let cos_tilt = (1.0 - 2.0 * (x * x + y * y) / norm2).clamp(-1.0, 1.0);
            let tilt_deg = cos_tilt.acos().to_degrees();
            self.max_tilt_deg = self.max_tilt_deg.max(tilt_deg);
            self.tilt_now_beyond = tilt_deg > self.config.max_tilt_deg;
            if self.tilt_now_beyond {
                self.tilt_hold_until_us = Some(time_us + (self.config.tilt_hold_s * 1e6) as u64);
            }
        }
        if let Event::Feedback(fb) = event {
            self.track_motion(fb);
        }
        let verdict = self.exclusion(time_us, start);
        let is_feedback = matches!(event, Event::Feedback(_));
        match verdict {
            None => {
                self.kept += 1;
                self.kept_feedback += is_feedback as u64;
                true
            }
            Some(reason) => {
                *self.excluded.entry(reason).or_default() += 1;
                if is_feedback {
                    *self.excluded_feedback.entry(reason).or_default() += 1;
                }
                false
            }
        }
    }

    fn track_motion(&mut self, fb: &crate::ingest::event::FeedbackSample) {
        if self.armed != Some(true) {
            return;
        }
        let altitude_m = match fb.position {
            Some(Position::Ned(p)) => Some(-p[2]),
            Some(Position::Geodetic { alt_m, .. }) => Some(alt_m),
            None => None,
        };
        if let Some(alt) = altitude_m {
            let base = *self.armed_altitude_m.get_or_insert(alt);
            if alt - base > self.config.moving_climb_m {
                self.airborne = true;
            }
        }
        let speed2: f64 = fb.vel_ned_mps.iter().flatten().map(|v| v * v).sum();
        if speed2.sqrt() > self.config.moving_speed_mps {
            self.airborne = true;
        }
    }

    fn exclusion(&self, time_us: u64, start_us: u64) -> Option<Exclusion> {
        let t_s = time_us.saturating_sub(start_us) as f64 * 1e-6;
        if self.config.from_s.is_some_and(|f| t_s < f) || self.config.to_s.is_some_and(|t| t_s > t) {
            return Some(Exclusion::OutsideWindow);
        }
        match self.landed.filter(|_| self.config.in_air_only) {
            Some(LandedState::OnGround) => return Some(Exclusion::OnGround),
            Some(LandedState::Takeoff | LandedState::Landing) => return Some(Exclusion::TakeoffOrLanding),
            Some(LandedState::InAir) => {}
            None => match self.armed.filter(|_| self.config.in_air_only) {
                Some(false) => return Some(Exclusion::Disarmed),
                Some(true) if !self.airborne => return Some(Exclusion::NotYetMoving),
                _ => {}
            },
        }
        if self.tilt_now_beyond || self.tilt_hold_until_us.is_some_and(|t| time_us <= t) {
            return Some(Exclusion::AttitudeLimit);
        }
        None
    }

    /// What was kept and excluded so far.
    pub fn report(&self) -> SelectionReport {
        SelectionReport {
            flight_state: match (self.landed, self.armed) {
                (Some(_), _) => FlightStateSource::LandedState,
                (None, Some(_)) => FlightStateSource::ArmedAndMoving,
                (None, None) => FlightStateSource::Unknown,
            },
            kept_events: self.kept,
            kept_feedback: self.kept_feedback,
            excluded_events: self.excluded.clone(),
            excluded_feedback: self.excluded_feedback.clone(),
            max_tilt_seen_deg: self.max_tilt_deg,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::event::{AttitudeSample, FeedbackSample, FeedbackSource};
    use crate::ingest::quaternion::quaternion_from_euler_zyx;

    fn fb(time_us: u64, speed: f64, down_m: f64) -> Event {
        Event::Feedback(FeedbackSample {
            time_us,
            source: FeedbackSource::GpsRawInt,
            position: Some(Position::Ned([0.0, 0.0, down_m])),
            vel_ned_mps: [Some(speed), Some(0.0), None],
            pos_std_m: None,
            vel_std_mps: None,
        })
    }

    fn state(armed: Option<bool>, landed: Option<LandedState>) -> Event {
        Event::Flight(FlightState {
            time_us: 0,
            armed,
            landed,
        })
    }

    fn att(time_us: u64, roll_deg: f64) -> Event {
        Event::Attitude(AttitudeSample {
            time_us,
            q_body_to_ned: quaternion_from_euler_zyx(roll_deg.to_radians(), 0.0, 1.0),
        })
    }

    #[test]
    fn landed_state_decides_and_every_exclusion_is_counted() {
        let mut s = DataSelector::new(SelectionConfig::default());
        assert!(s.admit(&state(Some(true), Some(LandedState::OnGround))));
        assert!(!s.admit(&fb(0, 3.0, 0.0)));
        s.admit(&state(None, Some(LandedState::Takeoff)));
        assert!(!s.admit(&fb(100_000, 3.0, 0.0)));
        s.admit(&state(None, Some(LandedState::InAir)));
        assert!(s.admit(&fb(200_000, 0.0, 0.0)), "in air counts even hovering");
        let r = s.report();
        assert_eq!(r.flight_state, FlightStateSource::LandedState);
        assert_eq!(r.excluded_feedback[&Exclusion::OnGround], 1);
        assert_eq!(r.excluded_feedback[&Exclusion::TakeoffOrLanding], 1);
        assert_eq!((r.kept_events, r.kept_feedback), (1, 1));
    }

    #[test]
    fn armed_counts_once_moving_until_disarmed() {
        let mut s = DataSelector::new(SelectionConfig::default());
        s.admit(&state(Some(false), None));
        assert!(!s.admit(&fb(0, 0.0, 0.0)));
        s.admit(&state(Some(true), None));
        assert!(!s.admit(&fb(100_000, 0.1, 0.0)), "armed, standing");
        assert!(s.admit(&fb(200_000, 0.1, -1.5)), "climbed 1.5 m");
        assert!(s.admit(&fb(300_000, 0.0, -1.5)), "hovering still counts");
        s.admit(&state(Some(false), None));
        assert!(!s.admit(&fb(400_000, 0.0, 0.0)));
        let r = s.report();
        assert_eq!(r.excluded_feedback[&Exclusion::Disarmed], 2);
        assert_eq!(r.excluded_feedback[&Exclusion::NotYetMoving], 1);
        assert_eq!(r.flight_state, FlightStateSource::ArmedAndMoving);
    }

    #[test]
    fn a_crash_tilt_excludes_until_the_hold_has_passed() {
        let mut s = DataSelector::new(SelectionConfig::default());
        assert!(s.admit(&att(0, 30.0)));
        assert!(s.admit(&fb(10, 1.0, 0.0)));
        assert!(!s.admit(&att(1_000_000, 75.0)));
        assert!(!s.admit(&fb(1_000_010, 1.0, 0.0)));
        assert!(!s.admit(&att(2_000_000, 10.0)), "within the 2 s hold");
        assert!(s.admit(&att(3_100_000, 10.0)));
        let r = s.report();
        assert!((r.max_tilt_seen_deg - 75.0).abs() < 1e-9);
        assert_eq!(r.excluded_events[&Exclusion::AttitudeLimit], 3);
        assert_eq!(r.flight_state, FlightStateSource::Unknown);
    }

    #[test]
    fn ground_data_count_when_asked() {
        let mut s = DataSelector::new(SelectionConfig {
            in_air_only: false,
            ..Default::default()
        });
        s.admit(&state(Some(false), Some(LandedState::OnGround)));
        assert!(s.admit(&fb(0, 0.0, 0.0)));
    }

    #[test]
    fn window_is_seconds_since_the_first_event() {
        let cfg = SelectionConfig {
            from_s: Some(10.0),
            to_s: Some(20.0),
            ..Default::default()
        };
        let mut s = DataSelector::new(cfg);
        let t0 = 50_000_000;
        assert!(!s.admit(&fb(t0, 0.0, 0.0)));
        assert!(s.admit(&fb(t0 + 15_000_000, 0.0, 0.0)));
        assert!(!s.admit(&fb(t0 + 21_000_000, 0.0, 0.0)));
        assert_eq!(s.report().excluded_feedback[&Exclusion::OutsideWindow], 2);
    }
}
