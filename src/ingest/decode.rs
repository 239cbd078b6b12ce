//! MAVLink message → ingestion [`Event`]: a pure function, units converted to SI, bad values
//! rejected with a reason.
//!
//! Units and fields follow the message definitions in `common.xml` / `standard.xml` of the
//! MAVLink repository (as generated into the `mavlink` crate 0.21):
//!
//! | message | time | content |
//! | --- | --- | --- |
//! | RAW_IMU (27) | `time_usec` µs | `xacc..zacc` raw; ArduPilot: milli-g = accel·1000/9.80665; `xgyro..zgyro` mrad/s (with the milli-g convention) |
//! | SCALED_IMU/2/3 (26/116/129) | `time_boot_ms` | `xacc..zacc` mG, `xgyro..zgyro` mrad/s |
//! | HIGHRES_IMU (105) | `time_usec` µs | `xacc..zacc` m/s², `xgyro..zgyro` rad/s, `fields_updated` bits 0-2 = accel, 3-5 = gyro |
//! | ATTITUDE_QUATERNION (31) | `time_boot_ms` | `q1..q4` = w, x, y, z, body FRD → NED |
//! | ATTITUDE (30) | `time_boot_ms` | roll, pitch, yaw rad, ZYX intrinsic |
//! | GPS_RAW_INT (24) | `time_usec` µs | lat/lon degE7, alt mm MSL, vel cm/s, cog cdeg (UINT16_MAX = unknown), h_acc/v_acc mm, vel_acc mm/s (0 = unknown) |
//! | LOCAL_POSITION_NED (32) | `time_boot_ms` | x, y, z m; vx, vy, vz m/s |
//! | GLOBAL_POSITION_INT (33) | `time_boot_ms` | lat/lon degE7, alt mm MSL, vx, vy, vz cm/s NED |
//! | ODOMETRY (331) | `time_usec` µs | x, y, z m in `frame_id`; vx, vy, vz m/s in `child_frame_id`; q; covariances |
//! | ATT_POS_MOCAP (138) | `time_usec` µs | x, y, z m NED; `covariance` (NaN first = unknown) |
//! | VISION_POSITION_ESTIMATE (102) | `usec` µs | x, y, z m (local NED); `covariance` |
//!
//! GPS_RAW_INT's `eph`/`epv` are HDOP/VDOP·100, dimensionless, and are never used as a standard
//! deviation. Every time becomes µs since boot. MAVLink lets `time_usec` be Unix time instead
//! ("the receiving end can infer the format from the magnitude"); such a time is moved onto boot
//! time with [`DecodeOptions::unix_time_at_boot_us`] when the caller knows it, and rejected
//! ([`Reject::UnixTime`]) otherwise.

use mavlink::dialects::ardupilotmega::{HighresImuUpdatedFlags, MavFrame, MavMessage};

use crate::ingest::event::{AttitudeSample, Event, FeedbackSample, FeedbackSource, ImuSample, ImuSource, Position};
use crate::ingest::quaternion::{quaternion_from_euler_zyx, rotate};

/// Standard gravity used by ArduPilot to convert m/s² to milli-g (AP_Math `GRAVITY_MSS`), m/s².
pub const GRAVITY_MSS: f64 = crate::units::STANDARD_GRAVITY_MPS2;
/// One milli-g in m/s².
pub const MILLI_G_MPS2: f64 = GRAVITY_MSS / 1000.0;
/// One mrad/s (the gyro LSB of RAW_IMU on ArduPilot and of SCALED_IMU*), rad/s.
pub const MILLI_RAD_PER_S: f64 = 1e-3;
/// `time_usec` values at or above this (µs, ≈ 31.7 years of uptime) are Unix time, not boot time;
/// MAVLink lets senders use either and says to tell them apart by magnitude.
pub const UNIX_TIME_THRESHOLD_US: u64 = 1_000_000_000_000_000;
/// Largest plausible local position component (m).
pub const MAX_POSITION_M: f64 = 1.0e7;
/// Largest plausible speed (m/s).
pub const MAX_SPEED_MPS: f64 = 300.0;
/// Quaternions whose norm differs from 1 by more than this are rejected; smaller deviations
/// (float32 rounding, sender-side drift) are normalised away.
pub const QUATERNION_NORM_TOLERANCE: f64 = 0.1;

/// Conventions the decoder needs that the messages themselves do not state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodeOptions {
    /// RAW_IMU accelerometer scale (m/s² per LSB). `None` falls back to
    /// [`DecodeOptions::raw_imu_is_milli_g`].
    pub raw_imu_scale_mps2_per_lsb: Option<f64>,
    /// RAW_IMU accelerations are milli-g (ArduPilot); used when no explicit scale is given. With
    /// neither, RAW_IMU (raw sensor counts on PX4) is rejected as [`Reject::UnknownScale`].
    pub raw_imu_is_milli_g: bool,
    /// An accelerometer component whose magnitude is at or above this (m/s²) is taken as
    /// saturated/clipped; default 156.9 (16 g, the common MEMS full-scale range).
    pub accel_limit_mps2: f64,
    /// The Unix time (µs) at which the vehicle's boot clock read zero, if known (a log reader
    /// estimates it from the messages stamped in boot time and the log's own timestamps). A Unix
    /// `time_usec` is then converted to boot time; without it, such a message is rejected.
    pub unix_time_at_boot_us: Option<u64>,
}

impl Default for DecodeOptions {
    /// ArduPilot conventions: RAW_IMU in milli-g, 16 g full scale.
    fn default() -> Self {
        Self {
            raw_imu_scale_mps2_per_lsb: None,
            raw_imu_is_milli_g: true,
            accel_limit_mps2: 156.9,
            unix_time_at_boot_us: None,
        }
    }
}

/// Why a message that ingestion uses was not turned into an event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reject {
    /// A NaN or infinite value in a field that is used.
    NonFinite,
    /// An accelerometer value at or beyond the configured limit (or the integer field's end).
    Saturated,
    /// A value outside what a vehicle can report (latitude beyond ±90°, position beyond 1e7 m,
    /// speed beyond 300 m/s, course beyond 360°).
    OutOfRange,
    /// GPS_RAW_INT with `fix_type` < 3 (no 3D fix).
    NoFix,
    /// RAW_IMU while no scale is configured and the vehicle is not taken to send milli-g.
    UnknownScale,
    /// A quaternion whose norm is far from 1 (or zero).
    BadQuaternion,
    /// A `time_usec` that is Unix time (≥ [`UNIX_TIME_THRESHOLD_US`]), which cannot be aligned
    /// with boot time. Addition to the original interface (else it would be `OutOfRange`).
    UnixTime,
    /// ODOMETRY whose pose is not in a local NED frame. Addition to the original interface.
    UnsupportedFrame,
}

impl Reject {
    /// The name used in summaries (snake case, as serialised).
    pub fn as_str(self) -> &'static str {
        match self {
            Reject::NonFinite => "non_finite",
            Reject::Saturated => "saturated",
            Reject::OutOfRange => "out_of_range",
            Reject::NoFix => "no_fix",
            Reject::UnknownScale => "unknown_scale",
            Reject::BadQuaternion => "bad_quaternion",
            Reject::UnixTime => "unix_time",
            Reject::UnsupportedFrame => "unsupported_frame",
        }
    }
}

/// What one message means for ingestion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decoded {
    /// The message's content, in SI units and boot time.
    Event(Event),
    /// A message ingestion does not use (HEARTBEAT, …), or one that carries no new sample
    /// (HIGHRES_IMU without fresh accelerometer data; an IMU other than the first).
    Ignored,
    /// A message ingestion uses, with content that cannot be trusted.
    Rejected(Reject),
}

/// Converts one MAVLink message to an ingestion event (pure: no state, no I/O).
pub fn decode(msg: &MavMessage, opts: &DecodeOptions) -> Decoded {
    match into_event(msg, opts) {
        Ok(Some(event)) => Decoded::Event(event),
        Ok(None) => Decoded::Ignored,
        Err(reject) => Decoded::Rejected(reject),
    }
}

type Outcome = Result<Option<Event>, Reject>;

fn into_event(msg: &MavMessage, opts: &DecodeOptions) -> Outcome {
    match msg {
        MavMessage::RAW_IMU(m) => {
            // The `id` extension (MAVLink 2) names the IMU; only the first is used, so samples
            // of different IMUs never interleave. ArduPilot sends IMU 0 only.
            if m.id != 0 {
                return Ok(None);
            }
            let scale = match (opts.raw_imu_scale_mps2_per_lsb, opts.raw_imu_is_milli_g) {
                (Some(s), _) => s,
                (None, true) => MILLI_G_MPS2,
                (None, false) => return Err(Reject::UnknownScale),
            };
            if !scale.is_finite() || scale <= 0.0 {
                return Err(Reject::UnknownScale);
            }
            // The gyro is mrad/s only under ArduPilot's convention; an explicit accelerometer
            // scale says the fields are counts, whose gyro scale nobody gave.
            let gyro = (opts.raw_imu_scale_mps2_per_lsb.is_none() && opts.raw_imu_is_milli_g)
                .then(|| mrad_per_s([m.xgyro, m.ygyro, m.zgyro]));
            imu_from_counts(
                boot_us(m.time_usec, opts)?,
                ImuSource::RawImu,
                [m.xacc, m.yacc, m.zacc],
                scale,
                gyro,
                opts,
            )
        }
        MavMessage::SCALED_IMU(m) => imu_from_counts(
            ms_to_us(m.time_boot_ms),
            ImuSource::ScaledImu,
            [m.xacc, m.yacc, m.zacc],
            MILLI_G_MPS2,
            Some(mrad_per_s([m.xgyro, m.ygyro, m.zgyro])),
            opts,
        ),
        MavMessage::SCALED_IMU2(m) => imu_from_counts(
            ms_to_us(m.time_boot_ms),
            ImuSource::ScaledImu2,
            [m.xacc, m.yacc, m.zacc],
            MILLI_G_MPS2,
            Some(mrad_per_s([m.xgyro, m.ygyro, m.zgyro])),
            opts,
        ),
        MavMessage::SCALED_IMU3(m) => imu_from_counts(
            ms_to_us(m.time_boot_ms),
            ImuSource::ScaledImu3,
            [m.xacc, m.yacc, m.zacc],
            MILLI_G_MPS2,
            Some(mrad_per_s([m.xgyro, m.ygyro, m.zgyro])),
            opts,
        ),
        MavMessage::HIGHRES_IMU(m) => {
            if m.id != 0 {
                return Ok(None);
            }
            // fields_updated says which fields are fresh; 0 is taken as "not filled in" (older
            // senders) rather than "nothing new".
            let accel = HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XACC
                | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_YACC
                | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_ZACC;
            if m.fields_updated.bits() != 0 && !m.fields_updated.contains(accel) {
                return Ok(None);
            }
            let f = [f64::from(m.xacc), f64::from(m.yacc), f64::from(m.zacc)];
            let gyro_bits = HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XGYRO
                | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_YGYRO
                | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_ZGYRO;
            let w = [f64::from(m.xgyro), f64::from(m.ygyro), f64::from(m.zgyro)];
            let gyro = (m.fields_updated.bits() == 0 || m.fields_updated.contains(gyro_bits))
                .then_some(w)
                .filter(|w| w.iter().all(|v| v.is_finite()));
            imu_event(boot_us(m.time_usec, opts)?, ImuSource::HighresImu, f, gyro, opts)
        }
        MavMessage::ATTITUDE_QUATERNION(m) => {
            let q = unit_quaternion([f64::from(m.q1), f64::from(m.q2), f64::from(m.q3), f64::from(m.q4)])?;
            Ok(Some(Event::Attitude(AttitudeSample {
                time_us: ms_to_us(m.time_boot_ms),
                q_body_to_ned: q,
            })))
        }
        MavMessage::ATTITUDE(m) => {
            let (roll, pitch, yaw) = (f64::from(m.roll), f64::from(m.pitch), f64::from(m.yaw));
            if ![roll, pitch, yaw].iter().all(|a| a.is_finite()) {
                return Err(Reject::NonFinite);
            }
            Ok(Some(Event::Attitude(AttitudeSample {
                time_us: ms_to_us(m.time_boot_ms),
                q_body_to_ned: quaternion_from_euler_zyx(roll, pitch, yaw),
            })))
        }
        MavMessage::GPS_RAW_INT(m) => {
            if (m.fix_type as u8) < 3 {
                return Err(Reject::NoFix);
            }
            let time_us = boot_us(m.time_usec, opts)?;
            let position = geodetic(m.lat, m.lon, m.alt)?;
            // Ground speed and course over ground give north/east; GPS_RAW_INT has no vertical
            // velocity.
            let vel_ned_mps = if m.vel == u16::MAX || m.cog == u16::MAX {
                [None, None, None]
            } else {
                if m.cog > 36_000 {
                    return Err(Reject::OutOfRange);
                }
                let speed = f64::from(m.vel) / 100.0;
                if speed > MAX_SPEED_MPS {
                    return Err(Reject::OutOfRange);
                }
                let course = (f64::from(m.cog) / 100.0).to_radians();
                [Some(speed * course.cos()), Some(speed * course.sin()), None]
            };
            // h_acc/v_acc (mm) and vel_acc (mm/s) are MAVLink 2 extensions; 0 = not reported.
            // They are the receiver's own, usually optimistic, 1-sigma figures.
            let pos_std_m = (m.h_acc > 0 && m.v_acc > 0).then(|| {
                let h = f64::from(m.h_acc) / 1000.0;
                [h, h, f64::from(m.v_acc) / 1000.0]
            });
            let vel_std_mps = (m.vel_acc > 0).then(|| f64::from(m.vel_acc) / 1000.0);
            Ok(Some(Event::Feedback(FeedbackSample {
                time_us,
                source: FeedbackSource::GpsRawInt,
                position: Some(position),
                vel_ned_mps,
                pos_std_m,
                vel_std_mps,
            })))
        }
        MavMessage::LOCAL_POSITION_NED(m) => {
            let pos = local_position([m.x, m.y, m.z])?;
            let vel = velocity([m.vx, m.vy, m.vz])?;
            feedback(
                ms_to_us(m.time_boot_ms),
                FeedbackSource::LocalPositionNed,
                Some(Position::Ned(pos)),
                vel.map(Some),
                None,
                None,
            )
        }
        MavMessage::GLOBAL_POSITION_INT(m) => {
            let position = geodetic(m.lat, m.lon, m.alt)?;
            let vel = [m.vx, m.vy, m.vz].map(|v| f64::from(v) / 100.0);
            check_speed(&vel)?;
            feedback(
                ms_to_us(m.time_boot_ms),
                FeedbackSource::GlobalPositionInt,
                Some(position),
                vel.map(Some),
                None,
                None,
            )
        }
        MavMessage::ODOMETRY(m) => {
            let time_us = boot_us(m.time_usec, opts)?;
            // Pose frame: a local, earth-fixed NED frame. LOCAL_FRD/FLU are heading-aligned, not
            // north-aligned, and are refused.
            if !is_local_ned(m.frame_id) {
                return Err(Reject::UnsupportedFrame);
            }
            let pos = local_position([m.x, m.y, m.z])?;
            let pos_std_m = covariance_std(&m.pose_covariance);
            // Velocity is in child_frame_id: NED frames as they are; body FRD (and the
            // deprecated BODY_NED / BODY_OFFSET_NED, which mean body FRD for velocities) rotated
            // into NED by the pose quaternion. Unknown (NaN) or otherwise-framed velocity is left
            // out rather than guessed.
            let v = [m.vx, m.vy, m.vz].map(f64::from);
            let vel_ned = if !v.iter().all(|c| c.is_finite()) {
                None
            } else if is_local_ned(m.child_frame_id) {
                Some(v)
            } else if is_body_frd_for_velocity(m.child_frame_id) {
                unit_quaternion(m.q.map(f64::from)).ok().map(|q| rotate(q, v))
            } else {
                None
            };
            if let Some(v) = &vel_ned {
                check_speed(v)?;
            }
            // One number for all components: the largest variance (rotation into NED mixes
            // the body-axis ones).
            let vel_std_mps =
                vel_ned.and_then(|_| covariance_std(&m.velocity_covariance).map(|s| s[0].max(s[1]).max(s[2])));
            feedback(
                time_us,
                FeedbackSource::Odometry,
                Some(Position::Ned(pos)),
                vel_ned.map_or([None; 3], |v| v.map(Some)),
                pos_std_m,
                vel_std_mps,
            )
        }
        MavMessage::ATT_POS_MOCAP(m) => {
            // Position only: the mocap attitude `q` is not used as an attitude source.
            let pos = local_position([m.x, m.y, m.z])?;
            feedback(
                boot_us(m.time_usec, opts)?,
                FeedbackSource::AttPosMocap,
                Some(Position::Ned(pos)),
                [None; 3],
                covariance_std(&m.covariance),
                None,
            )
        }
        MavMessage::VISION_POSITION_ESTIMATE(m) => {
            let pos = local_position([m.x, m.y, m.z])?;
            feedback(
                boot_us(m.usec, opts)?,
                FeedbackSource::VisionPositionEstimate,
                Some(Position::Ned(pos)),
                [None; 3],
                covariance_std(&m.covariance),
                None,
            )
        }
        _ => Ok(None),
    }
}

/// Earth-fixed, north-aligned local frames: MAV_FRAME_LOCAL_NED and the deprecated MOCAP_NED
/// (14), VISION_NED (16) and ESTIM_NED (18) that older senders still use.
#[allow(deprecated)]
fn is_local_ned(frame: MavFrame) -> bool {
    matches!(
        frame,
        MavFrame::MAV_FRAME_LOCAL_NED
            | MavFrame::MAV_FRAME_RESERVED_14
            | MavFrame::MAV_FRAME_RESERVED_16
            | MavFrame::MAV_FRAME_RESERVED_18
    )
}

/// Frames that mean body FRD axes for a velocity: BODY_FRD, and the deprecated BODY_NED and
/// BODY_OFFSET_NED ("same as MAV_FRAME_BODY_FRD when used with velocity").
#[allow(deprecated)]
fn is_body_frd_for_velocity(frame: MavFrame) -> bool {
    matches!(
        frame,
        MavFrame::MAV_FRAME_BODY_FRD | MavFrame::MAV_FRAME_BODY_NED | MavFrame::MAV_FRAME_BODY_OFFSET_NED
    )
}

/// µs since boot from a `time_usec` field; Unix time is converted with
/// [`DecodeOptions::unix_time_at_boot_us`], or refused when that is unknown (or later than the
/// time itself).
fn boot_us(time_usec: u64, opts: &DecodeOptions) -> Result<u64, Reject> {
    if time_usec < UNIX_TIME_THRESHOLD_US {
        return Ok(time_usec);
    }
    opts.unix_time_at_boot_us
        .and_then(|boot| time_usec.checked_sub(boot))
        .ok_or(Reject::UnixTime)
}

/// µs since boot from a `time_boot_ms` field.
fn ms_to_us(time_boot_ms: u32) -> u64 {
    u64::from(time_boot_ms) * 1000
}

/// Gyro fields in whole mrad/s as rad/s; a clipped one (the integer range's ends) is dropped
/// with the whole gyro sample, never the accelerometer's.
fn mrad_per_s(counts: [i16; 3]) -> Option<[f64; 3]> {
    (!counts.iter().any(|&c| c == i16::MAX || c == i16::MIN || c == -i16::MAX))
        .then(|| counts.map(|c| f64::from(c) * MILLI_RAD_PER_S))
}

/// An IMU event from integer accelerometer fields times `scale` (m/s² per LSB).
fn imu_from_counts(
    time_us: u64,
    source: ImuSource,
    counts: [i16; 3],
    scale: f64,
    gyro: Option<Option<[f64; 3]>>,
    opts: &DecodeOptions,
) -> Outcome {
    // The ends of the integer range mean the sender clipped the value.
    if counts.iter().any(|&c| c == i16::MAX || c == i16::MIN || c == -i16::MAX) {
        return Err(Reject::Saturated);
    }
    imu_event(
        time_us,
        source,
        counts.map(|c| f64::from(c) * scale),
        gyro.flatten(),
        opts,
    )
}

fn imu_event(time_us: u64, source: ImuSource, f: [f64; 3], gyro: Option<[f64; 3]>, opts: &DecodeOptions) -> Outcome {
    if !f.iter().all(|c| c.is_finite()) {
        return Err(Reject::NonFinite);
    }
    if f.iter().any(|c| c.abs() >= opts.accel_limit_mps2) {
        return Err(Reject::Saturated);
    }
    Ok(Some(Event::Imu(ImuSample {
        time_us,
        source,
        specific_force_body_mps2: f,
        angular_rate_body_radps: gyro,
    })))
}

fn feedback(
    time_us: u64,
    source: FeedbackSource,
    position: Option<Position>,
    vel_ned_mps: [Option<f64>; 3],
    pos_std_m: Option<[f64; 3]>,
    vel_std_mps: Option<f64>,
) -> Outcome {
    Ok(Some(Event::Feedback(FeedbackSample {
        time_us,
        source,
        position,
        vel_ned_mps,
        pos_std_m,
        vel_std_mps,
    })))
}

/// Latitude/longitude (degE7) and altitude (mm) to a geodetic position, range-checked.
fn geodetic(lat_e7: i32, lon_e7: i32, alt_mm: i32) -> Result<Position, Reject> {
    let lat_deg = f64::from(lat_e7) * 1e-7;
    let lon_deg = f64::from(lon_e7) * 1e-7;
    let alt_m = f64::from(alt_mm) / 1000.0;
    if lat_deg.abs() > 90.0 || lon_deg.abs() > 180.0 {
        return Err(Reject::OutOfRange);
    }
    Ok(Position::Geodetic {
        lat_deg,
        lon_deg,
        alt_m,
    })
}

/// A local position (m), finite and within [`MAX_POSITION_M`].
fn local_position(p: [f32; 3]) -> Result<[f64; 3], Reject> {
    let p = p.map(f64::from);
    if !p.iter().all(|c| c.is_finite()) {
        return Err(Reject::NonFinite);
    }
    if p.iter().any(|c| c.abs() > MAX_POSITION_M) {
        return Err(Reject::OutOfRange);
    }
    Ok(p)
}

/// A velocity (m/s), finite and within [`MAX_SPEED_MPS`].
fn velocity(v: [f32; 3]) -> Result<[f64; 3], Reject> {
    let v = v.map(f64::from);
    if !v.iter().all(|c| c.is_finite()) {
        return Err(Reject::NonFinite);
    }
    check_speed(&v)?;
    Ok(v)
}

fn check_speed(v: &[f64; 3]) -> Result<(), Reject> {
    if v.iter().map(|c| c * c).sum::<f64>().sqrt() > MAX_SPEED_MPS {
        Err(Reject::OutOfRange)
    } else {
        Ok(())
    }
}

/// Per-axis standard deviations from a MAVLink 6×6 upper-triangle covariance (row-major: the
/// x, y, z variances are entries 0, 6 and 11). `None` when unknown: NaN first entry (the
/// MAVLink convention), or any variance not positive (all zeros is what a sender that omits the
/// extension field leaves).
fn covariance_std(cov: &[f32; 21]) -> Option<[f64; 3]> {
    let var = [cov[0], cov[6], cov[11]].map(f64::from);
    var.iter()
        .all(|v| v.is_finite() && *v > 0.0)
        .then(|| var.map(f64::sqrt))
}

/// `q` (w, x, y, z) normalised, if its norm is within [`QUATERNION_NORM_TOLERANCE`] of 1.
fn unit_quaternion(q: [f64; 4]) -> Result<[f64; 4], Reject> {
    if !q.iter().all(|c| c.is_finite()) {
        return Err(Reject::NonFinite);
    }
    let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(Reject::BadQuaternion);
    }
    Ok(q.map(|c| c / norm))
}
/// A PARAM_VALUE's value as a number: the float for REAL32 (and for every type on ArduPilot),
/// the integer whose bytes the float field carries for PX4's integer types.
pub fn param_value(autopilot: crate::params::Autopilot, v: &mavlink::dialects::ardupilotmega::PARAM_VALUE_DATA) -> f64 {
    let bits = v.param_value.to_bits();
    match (autopilot, v.param_type) {
        (crate::params::Autopilot::Ardupilot, _)
        | (_, mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_REAL32) => f64::from(v.param_value),
        (crate::params::Autopilot::Px4, mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_UINT8) => {
            f64::from(bits as u8)
        }
        (crate::params::Autopilot::Px4, mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_INT8) => {
            f64::from(bits as u8 as i8)
        }
        (crate::params::Autopilot::Px4, mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_UINT16) => {
            f64::from(bits as u16)
        }
        (crate::params::Autopilot::Px4, mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_INT16) => {
            f64::from(bits as u16 as i16)
        }
        (crate::params::Autopilot::Px4, mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_UINT32) => {
            f64::from(bits)
        }
        (crate::params::Autopilot::Px4, mavlink::dialects::ardupilotmega::MavParamType::MAV_PARAM_TYPE_INT32) => {
            f64::from(bits as i32)
        }
        // 64-bit types do not fit in the float field; take the float as sent.
        (crate::params::Autopilot::Px4, _) => f64::from(v.param_value),
    }
}

/// The autopilot a HEARTBEAT names, if it is one this tool knows; `None` for any other message.
pub fn autopilot_of(msg: &MavMessage) -> Option<crate::params::Autopilot> {
    match msg {
        MavMessage::HEARTBEAT(h) => crate::params::Autopilot::from_mav(h.autopilot),
        _ => None,
    }
}
