//! A simulated ArduCopter on a [`Link`], for tests and `vrwcal demo`: known truth in, MAVLink out.
//!
//! Physics (SI; NED world, FRD body), the same kinematics as `sitl/make_tlog.py`:
//! - position p(t) = [20 sin(2πt/60), 15 sin(2πt/45 + 0.7), 2 sin(2πt/30)] m;
//! - attitude yaw = 20° + 3°/s·t, roll = 10° sin(2πt/20), pitch = 10° sin(2πt/27 + 0.5), ZYX;
//! - specific force f_b = R_nbᵀ (a_n − g_n), g_n = [0, 0, 9.80665] m/s² (gravity is in it);
//! - accelerometer f_b + b + n, n white per body axis with per-sample std √(S_v·rate) at the
//!   RAW_IMU rate in force (discrete white noise of two-sided PSD S_v, m²/s³), b constant;
//! - gyro (RAW_IMU, mrad/s) while standing still: white per body axis, per-sample std
//!   √(S_g·rate) (two-sided PSD S_g, rad²/s); in flight 0 (the trajectory's rates are not sent);
//! - GPS_RAW_INT: position + white N(0, pos_std²) per axis through an exact WGS-84 tangent plane,
//!   horizontal velocity + white N(0, vel_std²), h_acc/v_acc/vel_acc = the stds; each fix at
//!   its nominal 10 Hz time plus 0–9 whole ms (uniform), describing the vehicle at its stamp (no
//!   latency), so that fixes fall at every phase of the IMU's sampling (see
//!   [`GPS_STAMP_JITTER_MS`]).
//!
//! ArduPilot behaviour imitated where the calibrator depends on it (see domain notes): HEARTBEAT
//! as ArduCopter with the armed flag in base_mode; RAW_IMU in milli-g; PARAM_REQUEST_READ by name
//! answered with the real index, an unknown name not answered; PARAM_SET echoed with param_index
//! 65535; SET_MESSAGE_INTERVAL answered with COMMAND_ACK and the interval in force (capped at the
//! loop rate); EXTENDED_SYS_STATE on request; REQUEST_DATA_STREAM sets whole groups. Options: armed, ignore PARAM_SET, reject one
//! parameter (echo of the old value plus a STATUSTEXT), a link cut (both directions), standing
//! still (`stationary`: p = 0, level, yaw 20°, on the ground; f_b = −R_nbᵀ g).
//!
//! Time ([`Pace`]): simulated time runs `speed` times the tokio clock (`vrwcal demo`, for people
//! watching), or in lockstep with the ground station (tests): TIMESYNC requests every 0.1 s
//! simulated and never more than a window ahead of the newest answered one, as
//! `sitl/mock_vehicle.py --pace lockstep` (see [`crate::link::timesync`]). Message timestamps are
//! simulated boot time.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

// REQUEST_DATA_STREAM is deprecated in MAVLink but ArduPilot still answers it (and Mission
// Planner still sends it), so the vehicle must too.
#[allow(deprecated)]
use mavlink::dialects::ardupilotmega::{
    ATTITUDE_QUATERNION_DATA, COMMAND_ACK_DATA, EXTENDED_SYS_STATE_DATA, GPS_RAW_INT_DATA, GpsFixType, HEARTBEAT_DATA,
    MavAutopilot, MavCmd, MavDataStream, MavLandedState, MavMessage, MavModeFlag, MavParamType, MavResult, MavSeverity,
    MavState, MavType, MavVtolState, PARAM_VALUE_DATA, RAW_IMU_DATA, STATUSTEXT_DATA, TIMESYNC_DATA,
};
use nalgebra::{Matrix3, Vector3};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

use crate::ingest::geodetic::{WGS84_A_M, WGS84_E2, ecef_to_ned_rotation, geodetic_to_ecef_m};
use crate::link::connection::{Link, LinkError};

/// ArduPilot's standard gravity (AP_Math GRAVITY_MSS), m/s².
pub const GRAVITY_MSS: f64 = 9.80665;
/// The fake vehicle's system id.
pub const VEHICLE_SYSTEM_ID: u8 = 1;
/// The fake vehicle's component id (MAV_COMP_ID_AUTOPILOT1).
pub const VEHICLE_COMPONENT_ID: u8 = 1;
/// param_index ArduPilot puts in the PARAM_VALUE that answers a PARAM_SET.
pub const PARAM_SET_ECHO_INDEX: u16 = 65535;
/// ArduPilot EKF3's target prediction interval, s (AP_NavEKF3.cpp EKF_TARGET_DT).
pub const EKF3_TARGET_DT_S: f64 = 0.012;

/// Default [`FakeVehicleConfig::gps_stamp_jitter_ms`]: one IMU period at the 100 Hz `run` asks
/// for, so that the fixes fall at every phase of the IMU's sampling.
///
/// Why the fixes must not all fall at one phase of the IMU samples: the assembler holds each IMU
/// sample over its own period (midpoint rule) and cuts the hold at an epoch, while its noise
/// model is continuous white noise, whose variance over a piece is S_v × its length. A held
/// sample's noise over a fraction α of its hold has variance α² × the hold's, not α: an epoch
/// that splits a hold in half leaves ½ S_v Δt less velocity noise in the interval than the model
/// says (Δt the IMU period), and an epoch on a hold boundary leaves none. With every fix on the
/// IMU grid (as this vehicle sent them, 10 Hz GPS on the 100 Hz grid, both from boot), a chain
/// whose latency puts the epochs mid-hold (d a whole number of IMU periods) gained that on every
/// epoch over one whose latency puts them on boundaries (d ≡ 5 ms mod 10 ms): the profile
/// zig-zagged with the IMU period, 10–15 in ℓ per 600 s between latencies 5 ms apart (8 of 8
/// seeds), 20–40 over a flight, more than the fake vehicle's gentle manoeuvres tell latencies
/// apart by (the profile at 1 % of the IMU noise is a clean parabola at 0). The coarse grid
/// (0, 75, 150, 225, 300 ms) alternates the two phases, so its profile was not concave, its
/// vertex wandered over the whole range (0.008–0.276 s on 8 seeds at 600 s) with a curvature σ
/// of 3–11 ms, and the range-end check withdrew recommendations when it reached 0.3 s. A real
/// autopilot does not phase-lock the two: ArduPilot stamps GPS_RAW_INT with the boot time in ms
/// at which the driver took the fix (`last_fix_time_ms`), asynchronous to the IMU's sends.
pub const GPS_STAMP_JITTER_MS: u32 = 10;

/// MAVLink message ids the vehicle streams.
const ID_RAW_IMU: u32 = 27;
const ID_ATTITUDE_QUATERNION: u32 = 31;
const ID_GPS_RAW_INT: u32 = 24;
const ID_HEARTBEAT: u32 = 0;
const ID_EXTENDED_SYS_STATE: u32 = 245;

/// How the fake vehicle's simulated time moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// `speed` simulated seconds per second of the tokio clock.
    Clock,
    /// As fast as the ground station takes the data in: a TIMESYNC request every
    /// [`LOCKSTEP_SYNC_S`] simulated, never more than `window_s` simulated seconds ahead of the
    /// newest answered one, the last request again every [`LOCKSTEP_RESEND`] while blocked. A
    /// silent stretch (link cut) has nothing to pace by and runs at `speed`.
    Lockstep {
        /// Simulated seconds the vehicle may run ahead of the newest answer.
        window_s: f64,
    },
}

impl Pace {
    /// Strict lockstep (what the tests use): one request interval of data, then wait for its
    /// answer. Everything the ground station sent while taking that interval in (a rate
    /// request, a parameter read) reaches the vehicle before the answer does, so the vehicle acts
    /// on it at the end of that interval in every run: the data are a function of the messages,
    /// never of how fast the machine runs. (A one-second window let a rate request land anywhere
    /// in ten intervals; the live at-rest tests then saw a different noise draw in one run of
    /// ten and failed at 3 σ.)
    pub const LOCKSTEP: Pace = Pace::Lockstep {
        window_s: LOCKSTEP_SYNC_S,
    };
}

/// At most this many requests are kept in [`VehicleLog::requests`] (a bound on a long run).
const MAX_REQUESTS_LOGGED: usize = 10_000;

/// Simulated seconds between a lockstep vehicle's TIMESYNC requests.
pub const LOCKSTEP_SYNC_S: f64 = 0.1;
/// Wall time after which a blocked lockstep vehicle sends its last request again (a datagram
/// can be lost).
pub const LOCKSTEP_RESEND: Duration = Duration::from_millis(500);

/// What the fake vehicle simulates and how it behaves.
#[derive(Debug, Clone)]
pub struct FakeVehicleConfig {
    /// Seed of the noise.
    pub seed: u64,
    /// Simulated seconds per wall-clock second ([`Pace::Clock`], and a lockstep vehicle's silent
    /// stretches).
    pub speed: f64,
    /// How simulated time moves.
    pub pace: Pace,
    /// True accelerometer white-noise PSD per body axis (two-sided), m²/s³.
    pub s_v_m2s3: [f64; 3],
    /// Constant accelerometer bias per body axis, m/s².
    pub bias_mps2: [f64; 3],
    /// Gyro white-noise PSD per body axis (two-sided), rad²/s, sent in RAW_IMU (mrad/s) while
    /// `stationary` (in flight the gyro fields stay 0: the trajectory's rates are not modelled).
    pub gyro_s_g_rad2ps: [f64; 3],
    /// GPS position noise std per axis, m (also sent as h_acc/v_acc).
    pub pos_std_m: f64,
    /// GPS velocity noise std per axis, m/s (also sent as vel_acc).
    pub vel_std_mps: f64,
    /// RAW_IMU and ATTITUDE_QUATERNION rate before anyone asks for another, Hz (0 = off).
    pub initial_imu_rate_hz: f64,
    /// GPS_RAW_INT rate before anyone asks, Hz; also the receiver's maximum.
    pub gps_rate_hz: f64,
    /// Each GPS fix is stamped (and describes the vehicle) this much after its nominal time at
    /// most, ms: uniform, in whole ms (0 = every fix on the nominal grid).
    pub gps_stamp_jitter_ms: u32,
    /// Armed from the start.
    pub armed: bool,
    /// Arm at this simulated time since start, s.
    pub arm_at_s: Option<f64>,
    /// Never answer PARAM_SET (nor echo).
    pub ignore_param_set: bool,
    /// Refuse to change this parameter: echo the old value and send a STATUSTEXT.
    pub reject_param: Option<String>,
    /// No frame in either direction in [start, end) of simulated time since start, s.
    pub link_cut_s: Option<(f64, f64)>,
    /// Parameters and their values at boot.
    pub params: Vec<(String, f32, MavParamType)>,
    /// Boot time of the first sample, s (so boot times are never near zero).
    pub boot_offset_s: f64,
    /// WGS-84 origin of the tangent plane: latitude °, longitude °, ellipsoidal height m.
    pub origin: [f64; 3],
    /// Standing still on the bench instead of flying: at the origin, level at the trajectory's
    /// initial heading (20°), EXTENDED_SYS_STATE on the ground (for `vrwcal run --at-rest`).
    pub stationary: bool,
}

impl Default for FakeVehicleConfig {
    /// An ArduCopter with ArduPilot's defaults (SCHED_LOOP_RATE 400, EK3_ACC_P_NSE 0.35,
    /// INS_ACCEL_FILTER 20 Hz, EKF3 on), a noisy accelerometer and a good GPS.
    fn default() -> Self {
        Self {
            seed: 1,
            speed: 1.0,
            pace: Pace::Clock,
            s_v_m2s3: [2.0e-3, 2.0e-3, 4.0e-3],
            bias_mps2: [0.02, -0.015, 0.03],
            // Per-sample 3-4.5 mrad/s at 100 Hz: several of RAW_IMU's 1 mrad/s steps.
            gyro_s_g_rad2ps: [1.0e-7, 1.0e-7, 2.0e-7],
            pos_std_m: 0.3,
            vel_std_mps: 0.05,
            initial_imu_rate_hz: 50.0,
            gps_rate_hz: 10.0,
            gps_stamp_jitter_ms: GPS_STAMP_JITTER_MS,
            armed: false,
            arm_at_s: None,
            ignore_param_set: false,
            reject_param: None,
            link_cut_s: None,
            params: ardupilot_default_params(),
            boot_offset_s: 10.0,
            origin: [30.2672, -97.7431, 150.0],
            stationary: false,
        }
    }
}

/// The parameters of the live issue with ArduCopter's defaults and types.
pub fn ardupilot_default_params() -> Vec<(String, f32, MavParamType)> {
    [
        ("AHRS_EKF_TYPE", 3.0, MavParamType::MAV_PARAM_TYPE_INT8),
        ("EK3_ENABLE", 1.0, MavParamType::MAV_PARAM_TYPE_INT8),
        ("SCHED_LOOP_RATE", 400.0, MavParamType::MAV_PARAM_TYPE_INT16),
        ("INS_ACCEL_FILTER", 20.0, MavParamType::MAV_PARAM_TYPE_INT16),
        ("EK3_ACC_P_NSE", 0.35, MavParamType::MAV_PARAM_TYPE_REAL32),
        ("EK3_VELNE_M_NSE", 0.5, MavParamType::MAV_PARAM_TYPE_REAL32),
        ("EK3_POSNE_M_NSE", 0.5, MavParamType::MAV_PARAM_TYPE_REAL32),
    ]
    .into_iter()
    .map(|(n, v, t)| (n.to_string(), v, t))
    .collect()
}

/// One PARAM_SET the vehicle received.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ParamSetRecord {
    /// Simulated time since start, s.
    pub sim_time_s: f64,
    /// Parameter name.
    pub name: String,
    /// Value asked for.
    pub value: f32,
    /// Whether the vehicle took it (false: ignored, rejected, unknown, or during a cut).
    pub applied: bool,
}

/// The truth the vehicle simulated.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Truth {
    /// Accelerometer white-noise PSD per body axis, m²/s³.
    pub s_v: [f64; 3],
    /// The EK3_ACC_P_NSE it implies, √(max S_v / dt), m/s².
    pub param: f64,
    /// EKF3's prediction interval dt, s.
    pub dt_s: f64,
}

/// What the vehicle saw and holds; shared with its [`FakeVehicle`] handle while it runs.
#[derive(Debug, Clone, Default)]
pub struct VehicleLog {
    /// Parameter values now in force.
    pub params: BTreeMap<String, f32>,
    /// Every PARAM_SET received, in order.
    pub param_sets: Vec<ParamSetRecord>,
    /// Simulated time since start, s.
    pub sim_time_s: f64,
    /// Frames sent.
    pub frames_sent: u64,
    /// RAW_IMU rate in force, Hz.
    pub imu_rate_hz: f64,
    /// Every request received (all but HEARTBEAT and TIMESYNC), in order, with the simulated
    /// time (s) it took effect: what a lockstep test compares to show the vehicle's side did
    /// not depend on the wall clock.
    pub requests: Vec<(f64, &'static str)>,
}

/// A running fake vehicle.
#[derive(Debug)]
pub struct FakeVehicle {
    log: Arc<Mutex<VehicleLog>>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), LinkError>>,
    truth: Truth,
}

impl FakeVehicle {
    /// A fake vehicle listening on a free loopback UDP port (as SITL listens for its ground
    /// station), with the vehicle's ids and `signing`; returns it and the address a ground
    /// station sends to ([`loopback_ground_station`]). What the tests, the benches and `demo` use.
    pub async fn on_loopback(
        config: FakeVehicleConfig,
        signing: Option<crate::link::connection::Signing>,
    ) -> Result<(Self, std::net::SocketAddr), LinkError> {
        let open_failed = |source| LinkError::Open {
            address: "udpin:127.0.0.1:0".into(),
            source,
        };
        let socket = std::net::UdpSocket::bind("127.0.0.1:0").map_err(open_failed)?;
        let addr = socket.local_addr().map_err(open_failed)?;
        let link = Link::udp_in_from_socket(
            socket,
            crate::link::connection::LinkOptions {
                system_id: VEHICLE_SYSTEM_ID,
                component_id: VEHICLE_COMPONENT_ID,
                signing,
            },
        )
        .await?;
        Ok((Self::spawn(link, config), addr))
    }

    /// Starts the vehicle on `link` (a tokio task).
    pub fn spawn(link: Link, config: FakeVehicleConfig) -> Self {
        let truth = truth_of(&config);
        let log = Arc::new(Mutex::new(VehicleLog {
            params: config.params.iter().map(|(n, v, _)| (n.clone(), *v)).collect(),
            imu_rate_hz: config.initial_imu_rate_hz,
            ..VehicleLog::default()
        }));
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel();
        let task = tokio::spawn(run_vehicle(link, config, log.clone(), stop_rx));
        Self {
            log,
            stop: Some(stop_tx),
            task,
            truth,
        }
    }

    /// The simulated truth.
    pub fn truth(&self) -> &Truth {
        &self.truth
    }

    /// A copy of what the vehicle saw so far.
    pub fn log(&self) -> VehicleLog {
        self.log.lock().expect("vehicle log lock").clone()
    }

    /// The shared log itself, for a caller that watches it from another task.
    pub fn log_handle(&self) -> Arc<Mutex<VehicleLog>> {
        self.log.clone()
    }

    /// Stops the vehicle and returns what it saw.
    pub async fn stop(mut self) -> Result<VehicleLog, LinkError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        match tokio::time::timeout(Duration::from_secs(5), &mut self.task).await {
            Ok(Ok(result)) => result?,
            Ok(Err(join)) => return Err(LinkError::Closed(format!("fake vehicle task failed: {join}"))),
            Err(_) => {
                self.task.abort();
                return Err(LinkError::Closed("fake vehicle did not stop within 5 s".into()));
            }
        }
        Ok(self.log())
    }
}

/// EKF3's prediction interval at a loop rate: round(0.012 s × rate) frames, at least one
/// (AP_NavEKF3.cpp InitialiseFilter), so 12.5 ms at 400 Hz.
pub fn ekf3_dt_s(loop_rate_hz: f64) -> f64 {
    (EKF3_TARGET_DT_S * loop_rate_hz).round().max(1.0) / loop_rate_hz
}

fn truth_of(config: &FakeVehicleConfig) -> Truth {
    let loop_rate = config
        .params
        .iter()
        .find(|(n, _, _)| n == "SCHED_LOOP_RATE")
        .map_or(400.0, |(_, v, _)| f64::from(*v));
    let dt_s = ekf3_dt_s(loop_rate);
    let s_max = config.s_v_m2s3.iter().copied().fold(0.0, f64::max);
    Truth {
        s_v: config.s_v_m2s3,
        param: (s_max / dt_s).sqrt(),
        dt_s,
    }
}

/// NED position (m), velocity (m/s), acceleration (m/s²) of the trajectory at simulated time t.
fn trajectory(t_s: f64) -> [Vector3<f64>; 3] {
    let amp = Vector3::new(20.0, 15.0, 2.0);
    let w = Vector3::new(60.0f64, 45.0, 30.0).map(|p| 2.0 * std::f64::consts::PI / p);
    let ph = Vector3::new(0.0, 0.7, 0.0);
    let arg = w * t_s + ph;
    let pos = amp.component_mul(&arg.map(f64::sin));
    let vel = amp.component_mul(&w).component_mul(&arg.map(f64::cos));
    let acc = -amp
        .component_mul(&w)
        .component_mul(&w)
        .component_mul(&arg.map(f64::sin));
    [pos, vel, acc]
}

/// Attitude at t: the ZYX rotation body → NED and its quaternion (w, x, y, z).
fn attitude(t_s: f64) -> (Matrix3<f64>, [f64; 4]) {
    let tilt = 10.0f64.to_radians();
    let yaw = 20.0f64.to_radians() + 3.0f64.to_radians() * t_s;
    let roll = tilt * (2.0 * std::f64::consts::PI * t_s / 20.0).sin();
    let pitch = tilt * (2.0 * std::f64::consts::PI * t_s / 27.0 + 0.5).sin();
    let r = nalgebra::Rotation3::from_euler_angles(roll, pitch, yaw);
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
    (*r.matrix(), [q.w, q.i, q.j, q.k])
}

/// NED offset (m) from `origin` (lat °, lon °, h m) → geodetic, exact WGS-84 (Bowring iteration).
fn ned_to_geodetic(ned_m: &Vector3<f64>, origin: [f64; 3]) -> [f64; 3] {
    let ecef0 = geodetic_to_ecef_m(origin[0], origin[1], origin[2]).expect("valid origin");
    // ecef_to_ned_rotation maps ECEF vectors to NED; its transpose maps back.
    let ecef = ecef0 + ecef_to_ned_rotation(origin[0], origin[1]).transpose() * ned_m;
    let (x, y, z) = (ecef.x, ecef.y, ecef.z);
    let lon = y.atan2(x);
    let p = x.hypot(y);
    let mut lat = z.atan2(p * (1.0 - WGS84_E2));
    let mut h = 0.0;
    for _ in 0..6 {
        let n = WGS84_A_M / (1.0 - WGS84_E2 * lat.sin().powi(2)).sqrt();
        h = p / lat.cos() - n;
        lat = z.atan2(p * (1.0 - WGS84_E2 * n / (n + h)));
    }
    [lat.to_degrees(), lon.to_degrees(), h]
}

/// One periodic stream: its interval in simulated µs (0 = off) and when it is next due.
#[derive(Debug, Clone, Copy)]
struct Stream {
    interval_us: u64,
    next_us: u64,
}

impl Stream {
    fn at_rate(rate_hz: f64, now_us: u64) -> Self {
        let interval_us = if rate_hz > 0.0 {
            (1e6 / rate_hz).round() as u64
        } else {
            0
        };
        Self {
            interval_us,
            next_us: now_us,
        }
    }
}

struct Sim {
    config: FakeVehicleConfig,
    rng: StdRng,
    armed: bool,
    param_types: BTreeMap<String, MavParamType>,
    imu: Stream,
    attitude: Stream,
    gps: Stream,
    heartbeat: Stream,
    ext_state: Stream,
    max_imu_rate_hz: f64,
    gps_stamp: GpsStamp,
}

/// When the next GPS fix is taken: its nominal time (the stream's) plus a delay drawn uniformly in
/// whole ms below the configured jitter, from its own generator so that the noise sequence does
/// not depend on it. The fix describes the vehicle at the time it is stamped with (no latency).
struct GpsStamp {
    rng: StdRng,
    jitter_ms: u32,
    delay_us: u64,
}

impl GpsStamp {
    fn new(config: &FakeVehicleConfig) -> Self {
        let mut s = Self {
            rng: StdRng::seed_from_u64(config.seed ^ 0x6750_5f73_7461_6d70),
            jitter_ms: config.gps_stamp_jitter_ms,
            delay_us: 0,
        };
        s.draw();
        s
    }

    fn draw(&mut self) {
        self.delay_us = if self.jitter_ms > 0 {
            u64::from(self.rng.random_range(0..self.jitter_ms)) * 1000
        } else {
            0
        };
    }
}

impl Sim {
    /// The trajectory at t, or at rest.
    fn kinematics(&self, t_s: f64) -> [Vector3<f64>; 3] {
        if self.config.stationary {
            [Vector3::zeros(); 3]
        } else {
            trajectory(t_s)
        }
    }

    /// The attitude at t, or the level one at the initial heading.
    fn orientation(&self, t_s: f64) -> (Matrix3<f64>, [f64; 4]) {
        if self.config.stationary {
            let r = nalgebra::Rotation3::from_euler_angles(0.0, 0.0, 20.0f64.to_radians());
            let q = nalgebra::UnitQuaternion::from_rotation_matrix(&r);
            (*r.matrix(), [q.w, q.i, q.j, q.k])
        } else {
            attitude(t_s)
        }
    }

    fn noise(&mut self) -> f64 {
        StandardNormal.sample(&mut self.rng)
    }

    fn heartbeat(&self) -> MavMessage {
        let mut base_mode =
            MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        if self.armed {
            base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode,
            system_status: if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        })
    }

    /// EXTENDED_SYS_STATE: in the air, always. The trajectory is flown whether armed or not (the
    /// armed flag is only the write guard's knob), and the pipeline counts in-air data only, so
    /// reporting ON_GROUND while disarmed would exclude every sample (as sitl/mock_vehicle.py,
    /// whose landed state is independent of the armed flag).
    fn extended_sys_state(&self) -> MavMessage {
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: if self.config.stationary {
                MavLandedState::MAV_LANDED_STATE_ON_GROUND
            } else {
                MavLandedState::MAV_LANDED_STATE_IN_AIR
            },
        })
    }

    fn raw_imu(&mut self, boot_us: u64) -> MavMessage {
        let t = boot_us as f64 * 1e-6;
        let [_, _, acc_n] = self.kinematics(t);
        let (r_nb, _) = self.orientation(t);
        let f_b = r_nb.transpose() * (acc_n - Vector3::new(0.0, 0.0, GRAVITY_MSS));
        let rate_hz = 1e6 / self.imu.interval_us as f64;
        let mut mg = [0i16; 3];
        for (axis, out) in mg.iter_mut().enumerate() {
            let sample_std = (self.config.s_v_m2s3[axis] * rate_hz).sqrt();
            let f = f_b[axis] + self.config.bias_mps2[axis] + sample_std * self.noise();
            *out = (f * 1000.0 / GRAVITY_MSS).round().clamp(-32768.0, 32767.0) as i16;
        }
        // Gyro noise from its own generator, keyed by the sample time, so that the
        // accelerometer's sequence (and every test built on it) is what it was without a gyro.
        let mut mrad = [0i16; 3];
        if self.config.stationary {
            let mut g =
                StdRng::seed_from_u64(self.config.seed ^ 0x6779_726f ^ boot_us.wrapping_mul(0x9e37_79b9_7f4a_7c15));
            for (axis, out) in mrad.iter_mut().enumerate() {
                let w: f64 = StandardNormal.sample(&mut g);
                let std = (self.config.gyro_s_g_rad2ps[axis] * rate_hz).sqrt();
                *out = (w * std * 1000.0).round().clamp(-32767.0, 32766.0) as i16;
            }
        }
        MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: boot_us,
            xacc: mg[0],
            yacc: mg[1],
            zacc: mg[2],
            xgyro: mrad[0],
            ygyro: mrad[1],
            zgyro: mrad[2],
            ..RAW_IMU_DATA::DEFAULT
        })
    }

    fn attitude_quaternion(&self, boot_us: u64) -> MavMessage {
        let (_, q) = self.orientation(boot_us as f64 * 1e-6);
        MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: (boot_us / 1000) as u32,
            q1: q[0] as f32,
            q2: q[1] as f32,
            q3: q[2] as f32,
            q4: q[3] as f32,
            ..ATTITUDE_QUATERNION_DATA::DEFAULT
        })
    }

    fn gps_raw_int(&mut self, boot_us: u64) -> MavMessage {
        let [pos, vel, _] = self.kinematics(boot_us as f64 * 1e-6);
        let (ps, vs) = (self.config.pos_std_m, self.config.vel_std_mps);
        let pos = pos + Vector3::new(self.noise(), self.noise(), self.noise()) * ps;
        let vel = vel + Vector3::new(self.noise(), self.noise(), self.noise()) * vs;
        let [lat, lon, h] = ned_to_geodetic(&pos, self.config.origin);
        let speed = vel.x.hypot(vel.y);
        let cog_cdeg = (vel.y.atan2(vel.x).to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000;
        let alt_mm = (h * 1000.0).round() as i32;
        MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            time_usec: boot_us,
            fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
            lat: (lat * 1e7).round() as i32,
            lon: (lon * 1e7).round() as i32,
            alt: alt_mm,
            alt_ellipsoid: alt_mm,
            eph: 120,
            epv: 180,
            vel: (speed * 100.0).round().min(65534.0) as u16,
            cog: cog_cdeg,
            satellites_visible: 14,
            h_acc: (ps * 1000.0).round() as u32,
            v_acc: (ps * 1000.0).round() as u32,
            vel_acc: (vs * 1000.0).round() as u32,
            ..GPS_RAW_INT_DATA::DEFAULT
        })
    }

    fn param_value(&self, log: &VehicleLog, name: &str, index: u16) -> Option<MavMessage> {
        let value = *log.params.get(name)?;
        Some(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: value,
            param_count: log.params.len() as u16,
            param_index: index,
            param_id: name.into(),
            param_type: self
                .param_types
                .get(name)
                .copied()
                .unwrap_or(MavParamType::MAV_PARAM_TYPE_REAL32),
        }))
    }

    /// What the vehicle answers to one received message (and its effect on the log).
    #[allow(deprecated)] // REQUEST_DATA_STREAM, see the import
    fn answer(
        &mut self,
        msg: &MavMessage,
        sender: (u8, u8),
        log: &mut VehicleLog,
        sim_s: f64,
        now_us: u64,
    ) -> Vec<MavMessage> {
        if !matches!(msg, MavMessage::HEARTBEAT(_) | MavMessage::TIMESYNC(_))
            && log.requests.len() < MAX_REQUESTS_LOGGED
        {
            log.requests.push((sim_s, mavlink::Message::message_name(msg)));
        }
        let for_us = |target_system: u8| target_system == VEHICLE_SYSTEM_ID || target_system == 0;
        let index_of = |log: &VehicleLog, name: &str| log.params.keys().position(|k| k == name).map(|i| i as u16);
        match msg {
            MavMessage::PARAM_REQUEST_READ(m) if for_us(m.target_system) => {
                let name = if m.param_index >= 0 {
                    log.params.keys().nth(m.param_index as usize).cloned()
                } else {
                    m.param_id.to_str().ok().map(str::to_string)
                };
                // ArduPilot does not answer an unknown name at all.
                name.and_then(|n| {
                    let index = index_of(log, &n)?;
                    self.param_value(log, &n, index)
                })
                .into_iter()
                .collect()
            }
            MavMessage::PARAM_REQUEST_LIST(m) if for_us(m.target_system) => {
                let names: Vec<String> = log.params.keys().cloned().collect();
                names
                    .iter()
                    .enumerate()
                    .filter_map(|(i, n)| self.param_value(log, n, i as u16))
                    .collect()
            }
            MavMessage::PARAM_SET(m) if for_us(m.target_system) => {
                let name = m.param_id.to_str().unwrap_or_default().to_string();
                let known = log.params.contains_key(&name);
                let rejected = self.config.reject_param.as_deref() == Some(name.as_str());
                let applied = known && !rejected && !self.config.ignore_param_set;
                log.param_sets.push(ParamSetRecord {
                    sim_time_s: sim_s,
                    name: name.clone(),
                    value: m.param_value,
                    applied,
                });
                if self.config.ignore_param_set || !known {
                    return Vec::new();
                }
                let mut out = Vec::new();
                if rejected {
                    out.push(MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                        severity: MavSeverity::MAV_SEVERITY_WARNING,
                        text: format!("Param write denied ({name})").as_str().into(),
                        ..STATUSTEXT_DATA::DEFAULT
                    }));
                } else {
                    log.params.insert(name.clone(), m.param_value);
                }
                out.extend(self.param_value(log, &name, PARAM_SET_ECHO_INDEX));
                out
            }
            MavMessage::COMMAND_LONG(m) if for_us(m.target_system) => {
                let result = match m.command {
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => self.set_interval(m.param1 as u32, m.param2, now_us, log),
                    _ => MavResult::MAV_RESULT_UNSUPPORTED,
                };
                vec![MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: m.command,
                    result,
                    target_system: sender.0,
                    target_component: sender.1,
                    ..COMMAND_ACK_DATA::DEFAULT
                })]
            }
            MavMessage::REQUEST_DATA_STREAM(m) if for_us(m.target_system) => {
                let rate = if m.start_stop == 0 {
                    0.0
                } else {
                    f64::from(m.req_message_rate)
                };
                let interval = if rate > 0.0 { 1e6 / rate } else { -1.0 };
                match m.req_stream_id {
                    MavDataStream::MAV_DATA_STREAM_RAW_SENSORS => {
                        self.set_interval(ID_RAW_IMU, interval as f32, now_us, log);
                    }
                    MavDataStream::MAV_DATA_STREAM_EXTRA1 => {
                        self.set_interval(ID_ATTITUDE_QUATERNION, interval as f32, now_us, log);
                    }
                    MavDataStream::MAV_DATA_STREAM_POSITION => {
                        self.set_interval(ID_GPS_RAW_INT, interval as f32, now_us, log);
                    }
                    MavDataStream::MAV_DATA_STREAM_ALL => {
                        for id in [ID_RAW_IMU, ID_ATTITUDE_QUATERNION, ID_GPS_RAW_INT] {
                            self.set_interval(id, interval as f32, now_us, log);
                        }
                    }
                    _ => {}
                }
                Vec::new()
            }
            _ => Vec::new(),
        }
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL: param2 µs, −1 off, 0 default; capped at the loop rate for
    /// the IMU (ArduPilot cannot send faster than it runs) and at the receiver rate for GPS.
    fn set_interval(&mut self, id: u32, interval_us: f32, now_us: u64, log: &mut VehicleLog) -> MavResult {
        let requested_hz = if interval_us < 0.0 {
            0.0
        } else if interval_us == 0.0 {
            match id {
                ID_GPS_RAW_INT => self.config.gps_rate_hz,
                ID_EXTENDED_SYS_STATE => 1.0,
                _ => self.config.initial_imu_rate_hz,
            }
        } else {
            1e6 / f64::from(interval_us)
        };
        match id {
            ID_RAW_IMU | ID_ATTITUDE_QUATERNION => {
                let rate = requested_hz.min(self.max_imu_rate_hz);
                let stream = Stream::at_rate(rate, now_us);
                if id == ID_RAW_IMU {
                    self.imu = stream;
                    log.imu_rate_hz = rate;
                } else {
                    self.attitude = stream;
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            ID_GPS_RAW_INT => {
                self.gps = Stream::at_rate(requested_hz.min(self.config.gps_rate_hz), now_us);
                MavResult::MAV_RESULT_ACCEPTED
            }
            ID_EXTENDED_SYS_STATE => {
                self.ext_state = Stream::at_rate(requested_hz.min(50.0), now_us);
                MavResult::MAV_RESULT_ACCEPTED
            }
            ID_HEARTBEAT => MavResult::MAV_RESULT_ACCEPTED,
            _ => MavResult::MAV_RESULT_DENIED,
        }
    }
}

/// The messages the vehicle would stream over `duration_s` of simulated time with RAW_IMU and
/// ATTITUDE_QUATERNION at `imu_rate_hz` and GPS at the configured rate, without a link (for
/// benches and recordings), each with the simulated boot time (µs) of the 5 ms step that sent it.
pub fn generate(config: &FakeVehicleConfig, imu_rate_hz: f64, duration_s: f64) -> Vec<(u64, MavMessage)> {
    generate_at(
        config,
        StreamRatesHz {
            imu: imu_rate_hz,
            attitude: imu_rate_hz,
            gps: config.gps_rate_hz,
            ext_state: 0.0,
        },
        duration_s,
    )
}

/// The rates of the streams [`generate_at`] sends (Hz; 0 = off).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamRatesHz {
    /// RAW_IMU.
    pub imu: f64,
    /// ATTITUDE_QUATERNION.
    pub attitude: f64,
    /// GPS_RAW_INT (capped at the receiver's rate).
    pub gps: f64,
    /// EXTENDED_SYS_STATE.
    pub ext_state: f64,
}

impl StreamRatesHz {
    /// What `vrwcal run` / `demo` ask this vehicle for with the default
    /// [`crate::link::StreamRates`]: the IMU at max(100, 4 × INS_ACCEL_FILTER) capped at
    /// 0.8 × SCHED_LOOP_RATE (100 Hz with the defaults), attitude 50 Hz, GPS 10 Hz,
    /// EXTENDED_SYS_STATE 2 Hz.
    pub fn as_run_asks(config: &FakeVehicleConfig) -> Self {
        let rates = crate::link::StreamRates::default();
        let params = config
            .params
            .iter()
            .map(|(n, v, _)| (n.clone(), f64::from(*v)))
            .collect();
        let (imu, _) = crate::link::streams::imu_request_hz(crate::params::Autopilot::Ardupilot, rates.imu_hz, &params);
        Self {
            imu,
            attitude: rates.attitude_hz,
            gps: rates.gps_hz,
            ext_state: rates.ext_sys_state_hz,
        }
    }
}

/// [`generate`] with each stream at its own rate.
pub fn generate_at(config: &FakeVehicleConfig, rates: StreamRatesHz, duration_s: f64) -> Vec<(u64, MavMessage)> {
    let boot0_us = (config.boot_offset_s * 1e6) as u64;
    let mut sim = Sim {
        rng: StdRng::seed_from_u64(config.seed),
        armed: config.armed,
        param_types: BTreeMap::new(),
        imu: Stream::at_rate(rates.imu, boot0_us),
        attitude: Stream::at_rate(rates.attitude, boot0_us),
        gps: Stream::at_rate(rates.gps.min(config.gps_rate_hz), boot0_us),
        heartbeat: Stream::at_rate(1.0, boot0_us),
        ext_state: Stream::at_rate(rates.ext_state, boot0_us),
        max_imu_rate_hz: rates.imu,
        gps_stamp: GpsStamp::new(config),
        config: config.clone(),
    };
    let mut out = Vec::new();
    let mut step = Vec::new();
    let end_us = boot0_us + (duration_s * 1e6) as u64;
    let mut now_us = boot0_us;
    while now_us <= end_us {
        emit_due(&mut sim, now_us, false, &mut step);
        out.extend(step.drain(..).map(|m| (now_us, m)));
        now_us += 5_000;
    }
    out
}

/// Wall-clock step of the simulation loop.
const STEP: Duration = Duration::from_millis(5);

async fn run_vehicle(
    link: Link,
    config: FakeVehicleConfig,
    log: Arc<Mutex<VehicleLog>>,
    mut stop: tokio::sync::oneshot::Receiver<()>,
) -> Result<(), LinkError> {
    let boot0_us = (config.boot_offset_s * 1e6) as u64;
    let max_imu_rate_hz = config
        .params
        .iter()
        .find(|(n, _, _)| n == "SCHED_LOOP_RATE")
        .map_or(400.0, |(_, v, _)| f64::from(*v));
    let mut sim = Sim {
        rng: StdRng::seed_from_u64(config.seed),
        armed: config.armed,
        param_types: config.params.iter().map(|(n, _, t)| (n.clone(), *t)).collect(),
        imu: Stream::at_rate(config.initial_imu_rate_hz, boot0_us),
        attitude: Stream::at_rate(config.initial_imu_rate_hz, boot0_us),
        gps: Stream::at_rate(config.gps_rate_hz, boot0_us),
        heartbeat: Stream::at_rate(1.0, boot0_us),
        ext_state: Stream::at_rate(0.0, boot0_us),
        max_imu_rate_hz,
        gps_stamp: GpsStamp::new(&config),
        config,
    };
    if let Pace::Lockstep { window_s } = sim.config.pace {
        return run_lockstep(link, sim, boot0_us, window_s, log, stop).await;
    }
    let started = tokio::time::Instant::now();
    let mut ticker = tokio::time::interval(STEP);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut outbox: Vec<MavMessage> = Vec::new();
    loop {
        let cut = |sim_s: f64, c: &FakeVehicleConfig| c.link_cut_s.is_some_and(|(a, b)| sim_s >= a && sim_s < b);
        tokio::select! {
            _ = &mut stop => return Ok(()),
            received = link.recv() => {
                let (header, msg) = received?;
                let sim_s = started.elapsed().as_secs_f64() * sim.config.speed;
                if cut(sim_s, &sim.config) {
                    continue;
                }
                let now_us = boot0_us + (sim_s * 1e6) as u64;
                let sender = (header.system_id as u8, header.component_id);
                let answers = {
                    let mut log = log.lock().expect("vehicle log lock");
                    sim.answer(&msg, sender, &mut log, sim_s, now_us)
                };
                outbox.extend(answers);
            }
            _ = ticker.tick() => {
                let sim_s = started.elapsed().as_secs_f64() * sim.config.speed;
                if let Some(t) = sim.config.arm_at_s && sim_s >= t {
                    sim.armed = true;
                }
                let now_us = boot0_us + (sim_s * 1e6) as u64;
                let silent = cut(sim_s, &sim.config);
                emit_due(&mut sim, now_us, silent, &mut outbox);
                log.lock().expect("vehicle log lock").sim_time_s = sim_s;
            }
        }
        // Sends happen here, outside `select!` (the crate's send is not cancel-safe).
        let n = outbox.len() as u64;
        for msg in outbox.drain(..) {
            // A datagram that cannot be sent (nobody listening yet) is lost, as on a radio.
            let _ = link.send(&msg).await;
        }
        log.lock().expect("vehicle log lock").frames_sent += n;
    }
}

/// The lockstep loop of [`Pace::Lockstep`]: produce while within the window, else wait for an
/// answer (re-sending the last request every [`LOCKSTEP_RESEND`]); the link is served all along.
async fn run_lockstep(
    link: Link,
    mut sim: Sim,
    boot0_us: u64,
    window_s: f64,
    log: Arc<Mutex<VehicleLog>>,
    mut stop: tokio::sync::oneshot::Receiver<()>,
) -> Result<(), LinkError> {
    let cut = |sim_s: f64, c: &FakeVehicleConfig| c.link_cut_s.is_some_and(|(a, b)| sim_s >= a && sim_s < b);
    // Simulated time in whole steps: with a float clock, 0.005 added twenty times fell short of
    // 0.1, the interval ended one step early without its request, and the vehicle waited for
    // the wall-clock resend while commands piled in (they then took effect at a time that
    // depended on the scheduler).
    let step_s = STEP.as_secs_f64();
    let step_ns = STEP.as_nanos() as i64;
    let sync_steps = (LOCKSTEP_SYNC_S / step_s).round().max(1.0) as u64;
    let window_steps = ((window_s / step_s).round() as u64).max(sync_steps);
    let seconds = |steps: u64| steps as f64 * step_s;
    let mut steps = 0u64;
    let mut answered_steps = 0u64;
    let mut next_sync_steps = 0u64;
    let mut last_request: Option<(u64, tokio::time::Instant)> = None;
    // Where a silent stretch began (steps, wall instant): it runs at `speed` from there.
    let mut silent_from: Option<(u64, tokio::time::Instant)> = None;
    let mut outbox: Vec<MavMessage> = Vec::new();
    // The clock starts with the ground station's first datagram: before it, the vehicle has no
    // peer to send to, and whether its first interval (with the first HEARTBEAT) were lost would
    // depend on which task the scheduler ran first.
    let (header, msg) = tokio::select! {
        biased;
        _ = &mut stop => return Ok(()),
        received = link.recv() => received?,
    };
    let answers = {
        let mut log = log.lock().expect("vehicle log lock");
        sim.answer(
            &msg,
            (header.system_id as u8, header.component_id),
            &mut log,
            0.0,
            boot0_us,
        )
    };
    outbox.extend(answers);
    loop {
        let silent = cut(seconds(steps), &sim.config);
        let target_steps = if silent {
            let (t0, w0) = *silent_from.get_or_insert((steps, tokio::time::Instant::now()));
            t0 + (w0.elapsed().as_secs_f64() * sim.config.speed / step_s) as u64
        } else {
            silent_from = None;
            answered_steps + window_steps
        };
        let blocked = steps + 1 > target_steps;
        if !blocked {
            // Up to one request interval of simulated time, in the clock loop's 5 ms steps.
            let until = target_steps.min(steps + sync_steps);
            while steps < until {
                steps += 1;
                let sim_s = seconds(steps);
                if let Some(t) = sim.config.arm_at_s
                    && sim_s >= t
                {
                    sim.armed = true;
                }
                let now_us = boot0_us + steps * STEP.as_micros() as u64;
                let silent = cut(sim_s, &sim.config);
                emit_due(&mut sim, now_us, silent, &mut outbox);
            }
            log.lock().expect("vehicle log lock").sim_time_s = seconds(steps);
        }
        let resend_due = last_request.is_none_or(|(t, at)| t != steps || at.elapsed() >= LOCKSTEP_RESEND);
        if !cut(seconds(steps), &sim.config) && (steps >= next_sync_steps || (blocked && resend_due)) {
            outbox.push(MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1: steps as i64 * step_ns,
                ..TIMESYNC_DATA::DEFAULT
            }));
            last_request = Some((steps, tokio::time::Instant::now()));
            next_sync_steps = steps + sync_steps;
        }
        let n = outbox.len() as u64;
        for msg in outbox.drain(..) {
            // A datagram that cannot be sent (nobody listening yet) is lost, as on a radio.
            let _ = link.send(&msg).await;
        }
        log.lock().expect("vehicle log lock").frames_sent += n;
        // Serve the link: whatever has arrived, without waiting while there is work; while
        // blocked, until the answer arrives or the resend is due.
        let mut wait = if blocked { STEP * 4 } else { Duration::ZERO };
        loop {
            let received = tokio::select! {
                biased;
                _ = &mut stop => return Ok(()),
                received = link.recv() => Some(received?),
                () = tokio::time::sleep(wait) => None,
            };
            let Some((header, msg)) = received else { break };
            let sim_s = seconds(steps);
            if cut(sim_s, &sim.config) {
                continue;
            }
            if let MavMessage::TIMESYNC(t) = &msg
                && t.tc1 != 0
            {
                let answered = u64::try_from(t.ts1 / step_ns).unwrap_or(0);
                if last_request.is_some_and(|(sent, _)| answered <= sent) && answered > answered_steps {
                    answered_steps = answered;
                    // What arrives after the answer was sent on the next interval's data: it is
                    // taken at the end of that interval, not now (draining it here would make
                    // the time a command takes effect depend on the scheduler).
                    break;
                }
                continue;
            }
            // Take in what else has arrived without waiting long once something came; while
            // blocked keep waiting for the answer.
            if !blocked {
                wait = Duration::ZERO;
            }
            let now_us = boot0_us + steps * STEP.as_micros() as u64;
            let sender = (header.system_id as u8, header.component_id);
            let answers = {
                let mut log = log.lock().expect("vehicle log lock");
                sim.answer(&msg, sender, &mut log, sim_s, now_us)
            };
            for msg in answers {
                let _ = link.send(&msg).await;
            }
        }
    }
}

/// Appends every stream sample due up to `now_us` (simulated boot time) to `out`; when `silent`
/// (link cut) the samples are generated (the noise sequence does not depend on the cut) and
/// dropped.
fn emit_due(sim: &mut Sim, now_us: u64, silent: bool, out: &mut Vec<MavMessage>) {
    let start = out.len();
    while sim.heartbeat.interval_us > 0 && sim.heartbeat.next_us <= now_us {
        out.push(sim.heartbeat());
        sim.heartbeat.next_us += sim.heartbeat.interval_us;
    }
    while sim.ext_state.interval_us > 0 && sim.ext_state.next_us <= now_us {
        out.push(sim.extended_sys_state());
        sim.ext_state.next_us += sim.ext_state.interval_us;
    }
    // IMU, attitude and GPS in time order within this step.
    loop {
        let next = [
            (sim.imu.interval_us > 0).then_some((sim.imu.next_us, 0)),
            (sim.attitude.interval_us > 0).then_some((sim.attitude.next_us, 1)),
            (sim.gps.interval_us > 0).then_some((sim.gps.next_us + sim.gps_stamp.delay_us, 2)),
        ]
        .into_iter()
        .flatten()
        .filter(|(t, _)| *t <= now_us)
        .min();
        let Some((t, which)) = next else { break };
        match which {
            0 => {
                out.push(sim.raw_imu(t));
                sim.imu.next_us += sim.imu.interval_us;
            }
            1 => {
                out.push(sim.attitude_quaternion(t));
                sim.attitude.next_us += sim.attitude.interval_us;
            }
            _ => {
                out.push(sim.gps_raw_int(t));
                sim.gps.next_us += sim.gps.interval_us;
                sim.gps_stamp.draw();
            }
        }
    }
    if silent {
        out.truncate(start);
    }
}

/// A ground station's link (our default ids, `signing`) to a vehicle listening at `vehicle` on
/// loopback ([`FakeVehicle::on_loopback`]).
pub async fn loopback_ground_station(
    vehicle: std::net::SocketAddr,
    signing: Option<crate::link::connection::Signing>,
) -> Result<Link, LinkError> {
    let open_failed = |source| LinkError::Open {
        address: format!("udpout:{vehicle}"),
        source,
    };
    let socket = std::net::UdpSocket::bind("127.0.0.1:0").map_err(open_failed)?;
    socket.connect(vehicle).map_err(open_failed)?;
    Link::udp_out_from_socket(
        socket,
        crate::link::connection::LinkOptions {
            signing,
            ..crate::link::connection::LinkOptions::default()
        },
    )
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ekf3_prediction_interval_follows_the_frame_rounding() {
        // AP_NavEKF3: round(0.012 · rate) frames per prediction.
        assert!((ekf3_dt_s(400.0) - 0.0125).abs() < 1e-12);
        assert!((ekf3_dt_s(300.0) - 4.0 / 300.0).abs() < 1e-12);
        assert!((ekf3_dt_s(50.0) - 0.02).abs() < 1e-12);
    }

    #[test]
    fn tangent_plane_inverse_round_trips() {
        let origin = [30.2672, -97.7431, 150.0];
        let ned = Vector3::new(120.0, -35.0, 4.0);
        let [lat, lon, h] = ned_to_geodetic(&ned, origin);
        let plane = crate::ingest::geodetic::LocalTangentPlane::new(origin[0], origin[1], origin[2]).unwrap();
        let back = plane.to_ned_m(lat, lon, h).unwrap();
        for i in 0..3 {
            assert!((back[i] - ned[i]).abs() < 1e-6, "{back:?} vs {ned:?}");
        }
    }

    #[test]
    fn quaternion_matches_rotation() {
        let (r, q) = attitude(7.3);
        let rq = crate::ingest::quaternion::rotation_from_quaternion(q);
        assert!((r - rq).abs().max() < 1e-12);
    }

    #[test]
    fn imu_noise_has_the_per_sample_std_of_the_psd() {
        // Per-sample std √(S_v·rate): check the sample variance of the noise against it, with a
        // 5σ tolerance from the χ² spread (relative std of a variance estimate: √(2/n)).
        let config = FakeVehicleConfig {
            bias_mps2: [0.0; 3],
            ..FakeVehicleConfig::default()
        };
        let mut sim = Sim {
            rng: StdRng::seed_from_u64(3),
            armed: false,
            param_types: BTreeMap::new(),
            imu: Stream::at_rate(400.0, 0),
            attitude: Stream::at_rate(0.0, 0),
            gps: Stream::at_rate(0.0, 0),
            heartbeat: Stream::at_rate(0.0, 0),
            ext_state: Stream::at_rate(0.0, 0),
            max_imu_rate_hz: 400.0,
            gps_stamp: GpsStamp::new(&config),
            config,
        };
        let n = 20_000;
        let mut sum_sq = [0.0f64; 3];
        for k in 0..n {
            let t_us = 10_000_000 + k * 2500;
            let MavMessage::RAW_IMU(m) = sim.raw_imu(t_us) else {
                unreachable!()
            };
            let t = t_us as f64 * 1e-6;
            let [_, _, acc_n] = trajectory(t);
            let (r_nb, _) = attitude(t);
            let f_b = r_nb.transpose() * (acc_n - Vector3::new(0.0, 0.0, GRAVITY_MSS));
            for (axis, raw) in [m.xacc, m.yacc, m.zacc].into_iter().enumerate() {
                let e = f64::from(raw) * GRAVITY_MSS / 1000.0 - f_b[axis];
                sum_sq[axis] += e * e;
            }
        }
        for (axis, sum) in sum_sq.iter().enumerate() {
            // Quantisation to 1 mg adds (9.80665e-3)²/12 of variance.
            let expected = sim.config.s_v_m2s3[axis] * 400.0 + (GRAVITY_MSS / 1000.0).powi(2) / 12.0;
            let got = sum / n as f64;
            let tol = 5.0 * (2.0 / n as f64).sqrt() * expected;
            assert!((got - expected).abs() < tol, "axis {axis}: {got} vs {expected} ± {tol}");
        }
    }

    #[test]
    fn a_standing_vehicles_gyro_has_the_per_sample_std_of_its_psd() {
        // As the accelerometer's test: sample variance against √(S_g·rate)² plus the 1 mrad/s
        // rounding's 1e-6/12, 5σ of the χ² spread.
        let config = FakeVehicleConfig {
            stationary: true,
            ..FakeVehicleConfig::default()
        };
        let mut sim = Sim {
            rng: StdRng::seed_from_u64(3),
            armed: false,
            param_types: BTreeMap::new(),
            imu: Stream::at_rate(100.0, 0),
            attitude: Stream::at_rate(0.0, 0),
            gps: Stream::at_rate(0.0, 0),
            heartbeat: Stream::at_rate(0.0, 0),
            ext_state: Stream::at_rate(0.0, 0),
            max_imu_rate_hz: 400.0,
            gps_stamp: GpsStamp::new(&config),
            config,
        };
        let n = 20_000;
        let mut sum_sq = [0.0f64; 3];
        for k in 0..n {
            let MavMessage::RAW_IMU(m) = sim.raw_imu(10_000_000 + k * 10_000) else {
                unreachable!()
            };
            for (axis, raw) in [m.xgyro, m.ygyro, m.zgyro].into_iter().enumerate() {
                sum_sq[axis] += (f64::from(raw) * 1e-3).powi(2);
            }
        }
        for (axis, sum) in sum_sq.iter().enumerate() {
            let expected = sim.config.gyro_s_g_rad2ps[axis] * 100.0 + 1e-6 / 12.0;
            let got = sum / n as f64;
            let tol = 5.0 * (2.0 / n as f64).sqrt() * expected;
            assert!((got - expected).abs() < tol, "axis {axis}: {got} vs {expected} ± {tol}");
        }
    }
}
