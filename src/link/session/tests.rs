//! The session state machine driven by a scripted vehicle.

use super::*;
use crate::link::param_write::WriteFailure;
use crate::link::state_file::VehicleKey;
use crate::link::test_support::{hdr, heartbeat, param_value};
use mavlink::dialects::ardupilotmega::MavType;
use mavlink::dialects::ardupilotmega::{ATTITUDE_DATA, PARAM_SET_DATA};

const S: u64 = 1_000_000;
const TICK: u64 = 100_000;

fn ardupilot_params() -> Vec<(&'static str, f32)> {
    vec![
        ("AHRS_EKF_TYPE", 3.0),
        ("EK3_ENABLE", 1.0),
        ("SCHED_LOOP_RATE", 400.0),
        ("INS_ACCEL_FILTER", 20.0),
        ("EK3_ACC_P_NSE", 0.35),
        ("EK3_VELNE_M_NSE", 0.5),
        ("EK3_POSNE_M_NSE", 0.5),
    ]
}

fn rec(value: f64) -> Recommendation {
    Recommendation::test_value(value)
}

/// A scripted ArduPilot vehicle (system 1, component 1) and a session, advanced in 100 ms ticks.
struct Rig {
    s: Session,
    t: u64,
    out: Vec<SessionAction>,
    armed: bool,
    params: Vec<(&'static str, f32)>,
    heartbeats: bool,
}

impl Rig {
    fn new(config: SessionConfig) -> Self {
        Self {
            s: Session::new(config),
            t: 0,
            out: Vec::new(),
            armed: false,
            params: ardupilot_params(),
            heartbeats: true,
        }
    }

    fn msg(&mut self, sys: u32, comp: u8, m: MavMessage) {
        let mut out = Vec::new();
        self.s.on_message(self.t, &hdr(sys, comp), &m, &mut out);
        self.react(out);
    }

    /// The driver's part: a SaveOriginal is saved at once.
    fn react(&mut self, out: Vec<SessionAction>) {
        let save = out.iter().any(|a| matches!(a, SessionAction::SaveOriginal { .. }));
        self.out.extend(out);
        if save {
            let mut more = Vec::new();
            self.s.on_save_result(self.t, Ok(()), &mut more);
            self.out.extend(more);
        }
    }

    /// The vehicle answers every PARAM_REQUEST_READ in `out[from..]` (unless it is silent).
    fn answer_reads(&mut self, from: usize) {
        if !self.heartbeats {
            return;
        }
        let reads: Vec<String> = self.out[from..]
            .iter()
            .filter_map(|a| match a {
                SessionAction::Send(MavMessage::PARAM_REQUEST_READ(r)) => Some(param_name(&r.param_id)),
                _ => None,
            })
            .collect();
        for name in reads {
            if let Some(&(n, v)) = self.params.iter().find(|(n, _)| *n == name) {
                self.msg(1, 1, param_value(n, v));
            }
        }
    }

    /// `n` ticks of 100 ms with `rec`, a vehicle HEARTBEAT every second (when on).
    fn run(&mut self, n: u64, rec: Option<&Recommendation>) {
        for _ in 0..n {
            self.t += TICK;
            if self.heartbeats && self.t.is_multiple_of(S) {
                let armed = self.armed;
                self.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, armed));
            }
            let from = self.out.len();
            let mut out = Vec::new();
            self.s.on_tick(self.t, rec, &mut out);
            self.react(out);
            self.answer_reads(from);
        }
    }

    /// Found, parameters read, streams asked for.
    fn connected(config: SessionConfig) -> Self {
        let mut rig = Self::new(config);
        rig.connect();
        rig
    }

    fn connect(&mut self) {
        let from = self.out.len();
        let armed = self.armed;
        self.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, armed));
        self.answer_reads(from);
        self.run(1, None);
    }

    fn param_sets(&self) -> Vec<PARAM_SET_DATA> {
        self.out
            .iter()
            .filter_map(|a| match a {
                SessionAction::Send(MavMessage::PARAM_SET(p)) => Some(p.clone()),
                _ => None,
            })
            .collect()
    }

    fn events(&self) -> Vec<&SessionEvent> {
        self.out
            .iter()
            .filter_map(|a| match a {
                SessionAction::Event(e) => Some(e),
                _ => None,
            })
            .collect()
    }

    /// The vehicle echoes every PARAM_SET sent since `from` with `value`.
    fn echo_sets_since(&mut self, from: usize, value: impl Fn(f32) -> f32) {
        let sets: Vec<(String, f32)> = self.out[from..]
            .iter()
            .filter_map(|a| match a {
                SessionAction::Send(MavMessage::PARAM_SET(p)) => Some((param_name(&p.param_id), p.param_value)),
                _ => None,
            })
            .collect();
        for (n, v) in sets {
            self.msg(1, 1, param_value(&n, value(v)));
        }
    }
}

fn auto_config() -> SessionConfig {
    SessionConfig {
        write_mode: WriteMode::Auto,
        ..SessionConfig::default()
    }
}

#[test]
fn own_heartbeat_at_1_hz_from_gcs() {
    let mut rig = Rig::new(SessionConfig::default());
    rig.heartbeats = false;
    rig.run(50, None);
    let hbs: Vec<&HEARTBEAT_DATA> = rig
        .out
        .iter()
        .filter_map(|a| match a {
            SessionAction::Send(MavMessage::HEARTBEAT(h)) => Some(h),
            _ => None,
        })
        .collect();
    assert_eq!(hbs.len(), 5);
    assert_eq!(hbs[0].mavtype, MavType::MAV_TYPE_GCS);
    assert_eq!(hbs[0].autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
    assert_eq!(rig.s.state().phase, LinkPhase::Searching);
}

#[test]
fn target_is_the_first_autopilot_heartbeat_and_names_the_autopilot() {
    let mut rig = Rig::new(SessionConfig::default());
    // a ground station and a camera (autopilot INVALID) first
    let mut gcs = heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false);
    if let MavMessage::HEARTBEAT(h) = &mut gcs {
        h.mavtype = MavType::MAV_TYPE_GCS;
    }
    rig.msg(200, 190, gcs);
    rig.msg(1, 100, heartbeat(MavAutopilot::MAV_AUTOPILOT_INVALID, false));
    assert!(rig.s.vehicle().is_none());
    rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, false));
    assert_eq!(
        rig.s.vehicle(),
        Some(VehicleInfo {
            system_id: 1,
            component_id: 1,
            autopilot: Autopilot::Px4
        })
    );
    assert!(rig.out.contains(&SessionAction::Autopilot(Autopilot::Px4)));
    // PX4's parameters are read
    let reads = rig
        .out
        .iter()
        .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(_))))
        .count();
    assert_eq!(reads, 5);
    // a second autopilot does not take over
    rig.msg(2, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
    assert_eq!(rig.s.vehicle().unwrap().system_id, 1);
}

#[test]
fn configured_target_is_the_only_one_taken() {
    let mut rig = Rig::new(SessionConfig {
        target: Some((7, 1)),
        ..SessionConfig::default()
    });
    rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
    assert!(rig.s.vehicle().is_none());
    rig.msg(7, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
    assert_eq!(rig.s.vehicle().unwrap().system_id, 7);
}

#[test]
fn configured_component_zero_takes_the_systems_autopilot() {
    let mut rig = Rig::new(SessionConfig {
        target: Some((7, 0)),
        ..SessionConfig::default()
    });
    rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
    rig.msg(7, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
    assert_eq!(rig.s.vehicle().map(|v| (v.system_id, v.component_id)), Some((7, 1)));
}

#[test]
fn imu_is_asked_for_at_four_times_the_filter_cutoff() {
    let mut rig = Rig::new(SessionConfig::default());
    rig.params[3].1 = 30.0; // INS_ACCEL_FILTER = 30 Hz
    rig.connect();
    let first = rig.out.iter().find_map(|a| match a {
        SessionAction::Send(MavMessage::COMMAND_LONG(c)) => Some(c.clone()),
        _ => None,
    });
    let c = first.unwrap();
    // RAW_IMU at 120 Hz: 8333 µs
    assert_eq!((c.param1, c.param2), (27.0, 8333.0));
    assert_eq!((c.target_system, c.target_component), (1, 1));
}

#[test]
fn px4_is_written_as_real32_with_its_bytewise_predict_interval() {
    let mut rig = Rig::new(auto_config());
    rig.heartbeats = false;
    rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4, false));
    let int32 = |name: &str, v: i32| {
        MavMessage::PARAM_VALUE(mavlink::dialects::ardupilotmega::PARAM_VALUE_DATA {
            param_value: f32::from_bits(v as u32),
            param_count: 900,
            param_index: 10,
            param_id: crate::link::param_id(name),
            param_type: mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_INT32,
        })
    };
    rig.msg(1, 1, int32("EKF2_PREDICT_US", 10_000));
    for (n, v) in [
        ("IMU_ACCEL_CUTOFF", 30.0),
        ("EKF2_ACC_NOISE", 0.35),
        ("EKF2_GPS_V_NOISE", 0.3),
        ("EKF2_GPS_P_NOISE", 0.5),
    ] {
        rig.msg(1, 1, param_value(n, v));
    }
    assert_eq!(rig.s.report().vehicle_params["EKF2_PREDICT_US"], 10_000.0);
    rig.heartbeats = true;
    let r = Recommendation {
        name: "EKF2_ACC_NOISE",
        dt_s: 0.01,
        s_v_m2s3: 0.2 * 0.2 * 0.01,
        ..Recommendation::test_value(0.2)
    };
    rig.run(10, Some(&r));
    let sets = rig.param_sets();
    assert!(!sets.is_empty(), "{:?}", rig.s.state());
    assert_eq!(param_name(&sets[0].param_id), "EKF2_ACC_NOISE");
    assert_eq!(
        sets[0].param_type,
        mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32
    );
    assert_eq!(sets[0].param_value, 0.2);
}

#[test]
fn converged_recommendation_is_saved_then_written_and_confirmed() {
    let mut rig = Rig::connected(auto_config());
    let r = rec(0.5);
    let from = rig.out.len();
    rig.run(1, Some(&r));
    // SaveOriginal comes before the PARAM_SET
    let save = rig.out[from..]
        .iter()
        .position(|a| matches!(a, SessionAction::SaveOriginal { name, value } if name == "EK3_ACC_P_NSE" && (*value - 0.35).abs() < 1e-6));
    let set = rig.out[from..]
        .iter()
        .position(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_SET(_))));
    assert!(save.unwrap() < set.unwrap());
    rig.echo_sets_since(from, |v| v);
    rig.run(5, Some(&r));
    let rep = rig.s.report();
    assert_eq!(rep.writes.len(), 1);
    let w = &rep.writes[0];
    assert!(w.confirmed && w.tries == 1 && (w.new - 0.5).abs() < 1e-6 && (w.old - 0.35).abs() < 1e-6);
    assert_eq!(rig.param_sets().len(), 1);
    assert!(rig.s.saved().vehicles["ardupilot-sys1"].contains_key("EK3_ACC_P_NSE"));
    // the value is where the recommendation is: no second write
    rig.run(400, Some(&r));
    assert_eq!(rig.param_sets().len(), 1);
    assert!(matches!(rig.s.state().waiting, Some(WaitReason::ChangeTooSmall { .. })));
}

#[test]
fn write_mode_off_only_reports() {
    let mut rig = Rig::connected(SessionConfig::default());
    rig.run(10, Some(&rec(0.5)));
    assert!(rig.param_sets().is_empty());
    assert_eq!(rig.s.state().waiting, Some(WaitReason::WriteOff));
    // Every one of those ticks would have written in auto mode.
    assert_eq!(rig.s.report().write_ready_ticks, 10);
    // Without a recommendation nothing is ready.
    rig.run(5, None);
    assert_eq!(rig.s.report().write_ready_ticks, 10);
}

#[test]
fn armed_vehicle_gets_no_write() {
    let mut rig = Rig::new(auto_config());
    rig.armed = true;
    rig.connect();
    rig.run(100, Some(&rec(0.5)));
    assert!(rig.param_sets().is_empty());
    assert_eq!(rig.s.state().waiting, Some(WaitReason::Armed));
    // only the arming state held the write back, at every tick once connected
    assert_eq!(rig.s.report().write_ready_ticks, 100);
    // a change too small is not "ready" even though armed would also refuse it
    rig.run(10, Some(&rec(0.36)));
    assert_eq!(rig.s.report().write_ready_ticks, 100);
    // disarming lets it through
    rig.armed = false;
    rig.run(20, Some(&rec(0.5)));
    assert!(!rig.param_sets().is_empty());
    assert_eq!(rig.param_sets()[0].param_value, 0.5);
}

#[test]
fn big_change_goes_in_bounded_steps_an_interval_apart() {
    let mut rig = Rig::connected(auto_config());
    let r = rec(0.9);
    let mut confirmed_at = Vec::new();
    for _ in 0..1000 {
        let from = rig.out.len();
        rig.run(1, Some(&r));
        rig.echo_sets_since(from, |v| v);
        if rig.out[from..]
            .iter()
            .any(|a| matches!(a, SessionAction::Event(SessionEvent::WriteConfirmed { .. })))
        {
            confirmed_at.push(rig.t);
        }
    }
    let values: Vec<f32> = rig.param_sets().iter().map(|p| p.param_value).collect();
    // 0.35 → 0.7 (2×), then 0.9
    assert_eq!(values, [0.7_f32, 0.9_f32]);
    assert!(confirmed_at[1] - confirmed_at[0] >= 30 * S);
}

#[test]
fn vehicle_that_never_echoes_gets_three_tries_and_no_more() {
    let mut rig = Rig::connected(auto_config());
    rig.run(600, Some(&rec(0.5)));
    assert_eq!(rig.param_sets().len(), 3);
    let rep = rig.s.report();
    assert_eq!(rep.writes.len(), 1);
    assert_eq!(rep.writes[0].why_not, Some(WriteFailure::NoEcho));
    assert_eq!(rep.writes[0].tries, 3);
    assert!(matches!(rig.s.state().waiting, Some(WaitReason::Blocked { .. })));
    assert_eq!(rep.refusals.len(), 1);
}

#[test]
fn vehicle_that_rejects_is_not_retried() {
    let mut rig = Rig::connected(auto_config());
    for _ in 0..600 {
        let from = rig.out.len();
        rig.run(1, Some(&rec(0.5)));
        // the vehicle keeps its old value
        rig.echo_sets_since(from, |_| 0.35);
    }
    // The first echo of the old value may be a stale one queued before the PARAM_SET, so one
    // more try goes out; its echo with the old value again is the refusal. Never a third.
    assert_eq!(rig.param_sets().len(), 2);
    let rep = rig.s.report();
    assert_eq!(rep.writes.len(), 1);
    assert!(matches!(rep.writes[0].why_not, Some(WriteFailure::EchoedOld { .. })));
}

#[test]
fn echoes_from_another_system_do_not_confirm() {
    let mut rig = Rig::connected(auto_config());
    let from = rig.out.len();
    rig.run(1, Some(&rec(0.5)));
    rig.msg(2, 1, param_value("EK3_ACC_P_NSE", 0.5));
    rig.run(1, Some(&rec(0.5)));
    assert!(rig.s.report().writes.is_empty());
    rig.echo_sets_since(from, |v| v);
    assert!(rig.s.report().writes[0].confirmed);
}

#[test]
fn param_error_for_another_ground_station_is_not_ours() {
    let mut rig = Rig::connected(auto_config());
    rig.run(1, Some(&rec(0.5)));
    let err = |target_system| {
        MavMessage::PARAM_ERROR(mavlink::dialects::ardupilotmega::PARAM_ERROR_DATA {
            param_index: -1,
            target_system,
            target_component: 0,
            param_id: crate::link::param_id("EK3_ACC_P_NSE"),
            error: mavlink::dialects::ardupilotmega::MavParamError::MAV_PARAM_ERROR_READ_ONLY,
        })
    };
    rig.msg(1, 1, err(254));
    assert!(rig.s.report().writes.is_empty());
    rig.msg(1, 1, err(255));
    let w = &rig.s.report().writes[0];
    assert_eq!(
        w.why_not,
        Some(WriteFailure::ParamError {
            error: "read_only".into()
        })
    );
    assert_eq!(w.tries, 1);
}

#[test]
fn parameter_changed_elsewhere_stops_writing_it() {
    let mut rig = Rig::connected(auto_config());
    // another ground station sets 0.2 before vrwcal writes
    rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.2));
    rig.run(600, Some(&rec(0.5)));
    assert!(rig.param_sets().is_empty());
    assert!(
        rig.events()
            .iter()
            .any(|e| matches!(e, SessionEvent::ParamChangedElsewhere { name, .. } if name == "EK3_ACC_P_NSE"))
    );
    assert!(matches!(
        rig.s.state().waiting,
        Some(WaitReason::Blocked {
            why: BlockReason::ChangedElsewhere { .. },
            ..
        })
    ));
}

#[test]
fn changed_elsewhere_after_our_write_stops_writing_but_late_echoes_do_not() {
    let mut rig = Rig::connected(auto_config());
    let from = rig.out.len();
    rig.run(1, Some(&rec(0.5)));
    rig.echo_sets_since(from, |v| v);
    // a late duplicate echo of the old value inside the settle time is not someone else
    rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.35));
    assert!(rig.s.report().refusals.is_empty());
    rig.run(100, Some(&rec(0.5)));
    rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.3));
    rig.run(400, Some(&rec(0.8)));
    assert_eq!(rig.param_sets().len(), 1);
    assert_eq!(rig.s.report().refusals.len(), 1);
}

#[test]
fn link_lost_means_no_write_until_heartbeats_are_back() {
    let mut rig = Rig::connected(auto_config());
    rig.heartbeats = false;
    rig.run(1200, None);
    let quiet = rig.out.iter().filter(|a| matches!(a, SessionAction::LinkQuiet)).count();
    assert_eq!(quiet, 1);
    assert_eq!(rig.s.state().phase, LinkPhase::Lost);
    // converged during the cut: still nothing written
    rig.run(300, Some(&rec(0.5)));
    assert!(rig.param_sets().is_empty());
    assert_eq!(rig.s.state().waiting, Some(WaitReason::LinkLost));
    rig.heartbeats = true;
    let from = rig.out.len();
    rig.run(20, Some(&rec(0.5)));
    let back = rig.out[from..]
        .iter()
        .position(|a| matches!(a, SessionAction::Event(SessionEvent::LinkBack { .. })));
    let set = rig.out[from..]
        .iter()
        .position(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_SET(_))));
    assert!(back.unwrap() < set.unwrap());
    // what was learned is kept: no second parameter read
    let reads = rig
        .out
        .iter()
        .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(_))))
        .count();
    assert_eq!(reads, 7);
    assert_eq!(rig.s.report().link_losses, 1);
}

#[test]
fn link_lost_during_the_parameter_read_does_not_make_them_missing() {
    let mut rig = Rig::new(auto_config());
    rig.heartbeats = false;
    // found, but the vehicle goes silent before any parameter answer
    rig.msg(1, 1, heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, false));
    rig.run(1200, None);
    // the first read and at most one retry inside the fresh-heartbeat time, then none
    let reads = rig
        .out
        .iter()
        .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(r)) if param_name(&r.param_id) == "EK3_ACC_P_NSE"))
        .count();
    assert_eq!(reads, 2);
    assert_eq!(rig.s.state().phase, LinkPhase::Lost);
    assert!(rig.s.report().missing_params.is_empty());
    rig.heartbeats = true;
    rig.run(30, Some(&rec(0.5)));
    assert!(
        rig.s.report().missing_params.is_empty(),
        "{:?}",
        rig.s.report().missing_params
    );
    assert_eq!(rig.s.report().vehicle_params.len(), 7);
    assert!(!rig.param_sets().is_empty());
}

#[test]
fn ekf3_disabled_turns_writing_off_but_the_run_goes_on() {
    let mut rig = Rig::new(auto_config());
    rig.params[0].1 = 2.0; // AHRS_EKF_TYPE = 2
    rig.connect();
    rig.run(100, Some(&rec(0.5)));
    assert!(rig.param_sets().is_empty());
    assert!(
        matches!(rig.s.state().waiting, Some(WaitReason::WritingDisabled { why }) if why.contains("AHRS_EKF_TYPE"))
    );
    // streams are still asked for
    assert!(
        rig.out
            .iter()
            .any(|a| matches!(a, SessionAction::Send(MavMessage::COMMAND_LONG(_))))
    );
}

#[test]
fn unanswered_parameter_is_missing_and_disables_writing() {
    let mut rig = Rig::new(auto_config());
    rig.params.retain(|(n, _)| *n != "EK3_ACC_P_NSE");
    rig.connect();
    rig.run(60, Some(&rec(0.5)));
    assert!(
        rig.events()
            .iter()
            .any(|e| matches!(e, SessionEvent::ParamMissing { name, required: true } if name == "EK3_ACC_P_NSE"))
    );
    let reads = rig
        .out
        .iter()
        .filter(|a| matches!(a, SessionAction::Send(MavMessage::PARAM_REQUEST_READ(r)) if param_name(&r.param_id) == "EK3_ACC_P_NSE"))
        .count();
    assert_eq!(reads, 3);
    assert!(rig.param_sets().is_empty());
    assert_eq!(rig.s.report().missing_params, ["EK3_ACC_P_NSE".to_string()]);
}

#[test]
fn reboot_is_reported_and_streams_asked_for_again() {
    let mut rig = Rig::connected(SessionConfig::default());
    let att = |ms| {
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: ms,
            ..ATTITUDE_DATA::default()
        })
    };
    rig.msg(1, 1, att(600_000));
    rig.msg(1, 1, att(600_020));
    rig.msg(1, 1, att(599_990)); // reordering, not a reboot
    assert_eq!(rig.s.report().reboots, 0);
    let from = rig.out.len();
    rig.msg(1, 1, att(1_500));
    rig.run(1, None);
    assert_eq!(rig.s.report().reboots, 1);
    assert!(rig.out[from..].iter().any(|a| matches!(
        a,
        SessionAction::Event(SessionEvent::Reboot {
            boot_ms_before: 600_020,
            boot_ms_after: 1_500
        })
    )));
    assert!(
        rig.out[from..]
            .iter()
            .any(|a| matches!(a, SessionAction::Send(MavMessage::COMMAND_LONG(_))))
    );
}

#[test]
fn ask_mode_writes_only_after_yes() {
    let mut rig = Rig::connected(SessionConfig {
        write_mode: WriteMode::Ask,
        ..SessionConfig::default()
    });
    rig.run(5, Some(&rec(0.5)));
    let asks = rig
        .out
        .iter()
        .filter(|a| matches!(a, SessionAction::Ask { .. }))
        .count();
    assert_eq!(asks, 1);
    assert!(rig.param_sets().is_empty());
    let mut out = Vec::new();
    rig.s.on_user_answer(rig.t, false, &mut out);
    rig.out.extend(out);
    rig.run(100, Some(&rec(0.5)));
    assert!(rig.param_sets().is_empty());
    // asked again after the interval; yes this time
    rig.run(250, Some(&rec(0.5)));
    assert_eq!(
        rig.out
            .iter()
            .filter(|a| matches!(a, SessionAction::Ask { .. }))
            .count(),
        2
    );
    let mut out = Vec::new();
    rig.s.on_user_answer(rig.t, true, &mut out);
    rig.react(out);
    assert_eq!(rig.param_sets().len(), 1);
}

#[test]
fn failed_state_file_write_means_no_write() {
    let mut rig = Rig::connected(auto_config());
    let mut out = Vec::new();
    rig.t += TICK;
    rig.s.on_tick(rig.t, Some(&rec(0.5)), &mut out);
    assert!(out.iter().any(|a| matches!(a, SessionAction::SaveOriginal { .. })));
    rig.s.on_save_result(rig.t, Err("disk full".into()), &mut out);
    rig.out.extend(out);
    rig.run(100, Some(&rec(0.5)));
    assert!(rig.param_sets().is_empty());
    assert!(matches!(rig.s.state().waiting, Some(WaitReason::WritingDisabled { why }) if why.contains("disk full")));
}

#[test]
fn original_saved_by_an_earlier_run_is_not_saved_again() {
    let mut saved = SavedParams::default();
    let key = VehicleKey {
        system_id: 1,
        autopilot: Autopilot::Ardupilot,
    };
    saved.insert(&key, "EK3_ACC_P_NSE", 0.3);
    let mut rig = Rig::connected(SessionConfig { saved, ..auto_config() });
    rig.run(1, Some(&rec(0.5)));
    assert!(!rig.out.iter().any(|a| matches!(a, SessionAction::SaveOriginal { .. })));
    assert_eq!(rig.param_sets().len(), 1);
    assert_eq!(rig.s.saved().original(&key, "EK3_ACC_P_NSE"), Some(0.3));
}

#[test]
fn shutdown_lets_a_write_finish_or_reports_it_unconfirmed() {
    // finishes: the echo comes after the shutdown request
    let mut rig = Rig::connected(auto_config());
    let from = rig.out.len();
    rig.run(1, Some(&rec(0.5)));
    let mut out = Vec::new();
    rig.s.on_shutdown(rig.t, &mut out);
    assert!(!rig.s.is_finished());
    rig.echo_sets_since(from, |v| v);
    assert!(rig.s.is_finished());
    assert!(rig.s.report().writes[0].confirmed);

    // abandoned: a second shutdown call with the write still unconfirmed
    let mut rig = Rig::connected(auto_config());
    rig.run(1, Some(&rec(0.5)));
    rig.msg(1, 1, param_value("EK3_ACC_P_NSE", 0.35));
    let mut out = Vec::new();
    rig.s.on_shutdown(rig.t, &mut out);
    rig.s.on_shutdown(rig.t, &mut out);
    assert!(rig.s.is_finished());
    let w = &rig.s.report().writes[0];
    assert!(!w.confirmed);
    assert!(matches!(w.why_not, Some(WriteFailure::Unconfirmed { last_echo: Some(v) }) if (v - 0.35).abs() < 1e-6));
    // nothing new after shutdown
    rig.run(100, Some(&rec(0.5)));
    assert_eq!(rig.param_sets().len(), 1);
}

#[test]
fn bad_settings_are_refused_before_the_link_opens() {
    assert_eq!(SessionConfig::default().check(), Ok(()));
    let short = SessionConfig {
        link_timeout_us: 500_000,
        ..SessionConfig::default()
    };
    assert!(matches!(
        short.check(),
        Err(LinkConfigError::Bad {
            field: "link_timeout",
            ..
        })
    ));
    let broadcast = SessionConfig {
        target: Some((0, 1)),
        ..SessionConfig::default()
    };
    assert!(matches!(
        broadcast.check(),
        Err(LinkConfigError::Bad { field: "target", .. })
    ));
    let mut rates = SessionConfig::default();
    rates.stream_rates_hz.imu_hz = f64::NAN;
    assert!(matches!(
        rates.check(),
        Err(LinkConfigError::Bad {
            field: "stream_rates.imu_hz",
            ..
        })
    ));
}

#[test]
fn report_and_events_serialize() {
    let mut rig = Rig::connected(auto_config());
    rig.run(1, Some(&rec(0.5)));
    let v = serde_json::to_value(rig.s.report()).unwrap();
    assert_eq!(v["vehicle"]["autopilot"], "ardupilot");
    assert_eq!(v["link"]["phase"], "connected");
    assert!(v["vehicle_params"]["SCHED_LOOP_RATE"].as_f64() == Some(400.0));
    let e = serde_json::to_value(SessionEvent::LinkLost { silent_s: 3.1 }).unwrap();
    assert_eq!(e["event"], "link_lost");
    let st = LinkState {
        phase: LinkPhase::Connected,
        waiting: Some(WaitReason::Armed),
    };
    assert_eq!(st.to_string(), "connected, waiting for: disarm");
}

/// Issue 16, item 6, sans-IO: a link that passes 3 of every 5 frames for want of bytes.
/// The window shows the shortfall with sequence gaps as the evidence; the session asks for
/// rates that fit, and says that the IMU rate left is too low for its filter.
#[test]
fn a_link_that_loses_frames_for_want_of_bytes_gets_rates_that_fit() {
    use mavlink::dialects::ardupilotmega::{ATTITUDE_QUATERNION_DATA, GPS_RAW_INT_DATA, RAW_IMU_DATA};
    let mut rig = Rig::connected(SessionConfig::default());
    let (mut seq, mut sent) = (0u8, 0u64);
    // Two windows of 5 s: one short window alone could be a burst of loss.
    for i in 0..1_200u64 {
        rig.t += 10_000;
        let t_us = 10_000_000 + i * 10_000;
        // The vehicle sends what was asked for: IMU 100 Hz, attitude 50 Hz, GPS 10 Hz.
        let mut frames = vec![MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: t_us,
            xacc: 12,
            yacc: -7,
            zacc: -1000,
            ..RAW_IMU_DATA::DEFAULT
        })];
        if i % 2 == 0 {
            frames.push(MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms: (t_us / 1000) as u32,
                q1: 1.0,
                q4: 0.01,
                ..ATTITUDE_QUATERNION_DATA::DEFAULT
            }));
        }
        if i % 10 == 0 {
            frames.push(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                time_usec: t_us,
                lat: 302_672_000,
                lon: -977_431_000,
                alt: 150_000,
                vel: 120,
                ..GPS_RAW_INT_DATA::DEFAULT
            }));
        }
        for m in frames {
            // The link passes 3 of every 5 frames.
            if sent % 5 < 3 {
                let header = MavHeader {
                    system_id: 1,
                    component_id: 1,
                    sequence: seq,
                };
                let mut out = Vec::new();
                rig.s.on_message(rig.t, &header, &m, &mut out);
                rig.react(out);
            }
            seq = seq.wrapping_add(1);
            sent += 1;
        }
    }
    assert!(
        rig.events()
            .iter()
            .any(|e| matches!(e, SessionEvent::LinkLimited { .. })),
        "{:?}",
        rig.events()
    );
    let c = rig.s.report().link_capacity;
    assert!(c.saturated);
    assert!((c.lost_fraction.unwrap() - 0.4).abs() < 0.02, "{c:?}");
    let f = c.fitted.unwrap();
    // Attitude gave way first, then GPS; the IMU keeps most of its rate, enough for its
    // 20 Hz filter; fewer GPS epochs make a result take longer.
    assert_eq!(f.attitude_hz, capacity::MIN_ATTITUDE_HZ, "{f:?}");
    assert!(f.gps_hz < 10.0 && f.imu_hz >= 50.0, "{f:?}");
    assert!(c.imu_variance_factor.unwrap() < crate::diagnostics::imu_sampling::MAX_VARIANCE_FACTOR);
    assert!(c.notes.iter().any(|n| n.contains("as long")), "{:?}", c.notes);
    assert!(c.status().unwrap().starts_with("link ≤ "));
    let imu = rig
        .s
        .report()
        .rates
        .into_iter()
        .find(|r| r.message == "RAW_IMU")
        .unwrap();
    assert_eq!(imu.requested_hz, f.imu_hz);
}
