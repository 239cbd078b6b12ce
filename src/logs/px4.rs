//! PX4 ULog topics to ingestion events.
//!
//! | topic | becomes | notes |
//! | --- | --- | --- |
//! | sensor_combined (`accelerometer_m_s2[3]`, m/s², body FRD) | [`Event::Imu`] | time = `timestamp` + `accelerometer_timestamp_relative` |
//! | vehicle_attitude (`q[4]`, w x y z, body FRD → NED) | [`Event::Attitude`] | `timestamp_sample` when logged |
//! | sensor_gps, vehicle_gps_position | [`Event::Feedback`], one receiver's fixes as one stream ([`px4_gps`](crate::logs::px4_gps)) | `fix_type` ≥ 3; `vel_n/e/d_m_s`; `eph`/`epv`, `s_variance_m_s` (a speed σ, m/s, despite its name) as the receiver's σ |
//! | vehicle_land_detected (`landed`) | [`Event::Flight`] | |
//! | vehicle_status (`arming_state` 2 = armed) | [`Event::Flight`] | |
//! | parameters | [`LogItem::Param`] | initial values and changes |
//! | estimator_innovations, estimator_innovation_variances (`gps_hvel[2]`, `gps_vvel`, `gps_hpos[2]`, `gps_vpos`) | [`LogItem::Ekf`] | the onboard EKF's GPS innovations; 0 (not fused) is left out |
//! | vehicle_imu_status (`accel_vibration_metric`, m/s²; `accel_clipping[3]`, cumulative) | [`LogStats::vibration`](crate::logs::LogStats::vibration) | the IMU in use; clipping of every IMU ([`crate::logs::vibration`]) |
//! | info `sys_name`, `ver_sw` | the vehicle's description | |
//!
//! PX4's `sensor_combined` accelerometer is the integrated delta velocity over
//! `accelerometer_integral_dt` divided by it (PX4's `VehicleIMU`), so it is an average over its
//! interval rather than a filtered point sample; its time is the interval's end.
//!
//! The log is read twice: a first pass counts the GPS receivers' fixes ([`GpsCensus`]) so the
//! second, which gives the items, uses one receiver from its first fix on.

use std::io::{Read, Seek};

use px4_ulog::stream_parser::DataMessage;

use crate::ingest::decode::Reject;
use crate::ingest::event::{
    AttitudeSample, Event, FeedbackSample, FeedbackSource, FlightState, ImuSample, ImuSource, LandedState, Position,
};
use crate::ingest::reason::SkipReason;
use crate::logs::onboard_ekf::{EkfRecord, OnboardFilter};
use crate::logs::px4_gps::{GpsCensus, GpsHeader, GpsTopic, Receiver, RecentFixes, SampleTime};
use crate::logs::ulog::{self, UlogEnd, UlogError, UlogMsg, field_f64, field_u64};
use crate::logs::{LogItem, LogOptions, LogStats};
use crate::tlog::TlogSkip;

/// The GPS innovation fields of `estimator_innovations` (and `_variances`), in the order of
/// [`crate::logs::onboard_ekf::COMPONENTS`].
const PX4_INNOVATION_FIELDS: [&str; 6] = [
    "gps_hvel[0]",
    "gps_hvel[1]",
    "gps_vvel",
    "gps_hpos[0]",
    "gps_hpos[1]",
    "gps_vpos",
];

/// uORB's marker for an invalid relative timestamp.
const RELATIVE_TIMESTAMP_INVALID: f64 = 2_147_483_647.0;
/// Largest accelerometer value accepted (m/s²).
const ACCEL_LIMIT_MPS2: f64 = 156.9;

/// Reads the ULog `source`, giving every item to `sink` in file order; returns what was read.
pub fn read_ulog<R: Read + Seek>(
    mut source: R,
    options: &LogOptions,
    sink: &mut dyn FnMut(LogItem),
) -> Result<LogStats, UlogError> {
    let mut census = GpsCensus::default();
    ulog::visit(&mut source, &mut |m| {
        if let UlogMsg::Data(d) = m
            && let Some(h) = gps_header(d)
        {
            census.count(&h);
        }
    })?;
    let mut stats = LogStats {
        gps_receivers: census.reports(),
        ..LogStats::default()
    };
    let mut gps = GpsMerge {
        receiver: census.chosen(),
        recent: RecentFixes::default(),
    };
    let mut sys_name = None;
    let mut ver_sw = None;
    let end = ulog::visit(&mut source, &mut |m| match m {
        UlogMsg::Data(d) => {
            stats.records += 1;
            if let Some(item) = data_item(d, options, &mut stats, &mut gps) {
                sink(item);
            }
        }
        UlogMsg::Param { name, value } => {
            stats.records += 1;
            sink(LogItem::Param {
                name: name.to_string(),
                value,
            })
        }
        UlogMsg::Info { key, value } => match key {
            "sys_name" => sys_name = Some(String::from_utf8_lossy(value).trim_end_matches('\0').to_string()),
            "ver_sw" => ver_sw = Some(String::from_utf8_lossy(value).trim_end_matches('\0').to_string()),
            _ => {}
        },
        UlogMsg::Dropout { .. } => stats.dropouts += 1,
    })?;
    stats.vehicle = match (sys_name, ver_sw) {
        (Some(n), Some(v)) => Some(format!("{n} {}", &v[..v.len().min(8)])),
        (n, v) => n.or(v),
    };
    match end {
        UlogEnd::Complete => {}
        UlogEnd::Truncated => {
            stats.end_note = Some("the log ends inside a record (truncated)".into());
            sink(LogItem::Skipped(SkipReason::Corrupt(TlogSkip::Truncated)));
        }
        UlogEnd::Malformed { reason, bytes_unread } => {
            stats.bytes_skipped += bytes_unread;
            stats.end_note = Some(format!(
                "a malformed record stopped the reading, {bytes_unread} bytes were not read: {reason}"
            ));
            sink(LogItem::Skipped(SkipReason::Corrupt(TlogSkip::InvalidPayload)));
        }
    }
    Ok(stats)
}

/// The second pass's GPS state: the receiver in use and its fixes already given.
struct GpsMerge {
    receiver: Option<Receiver>,
    recent: RecentFixes,
}

/// The merge's view of a GPS message (`None` for other topics and messages without a
/// `timestamp`).
fn gps_header(d: &DataMessage<'_>) -> Option<GpsHeader> {
    let topic = match d.flattened_format.message_name() {
        "sensor_gps" => GpsTopic::SensorGps,
        "vehicle_gps_position" => GpsTopic::VehicleGpsPosition,
        _ => return None,
    };
    // device_id is a uint32: read through f64, exact for every u32.
    let receiver = match field_f64(d, "device_id").filter(|&id| id > 0.0) {
        Some(id) => Receiver::Device(id as u32),
        None if topic == GpsTopic::SensorGps => Receiver::Instance(d.multi_id.value()),
        None => Receiver::Instance(0),
    };
    let sample_time = match (field_u64(d, "timestamp_sample"), field_u64(d, "time_utc_usec")) {
        (Some(t), _) if t > 0 => Some(SampleTime::Boot(t)),
        (_, Some(t)) if t > 0 => Some(SampleTime::Utc(t)),
        _ => None,
    };
    let position = ["lat", "lon", "alt"].map(|f| field_f64(d, f).unwrap_or(f64::NAN));
    let position = if position.iter().all(|v| v.is_finite()) {
        position
    } else {
        ["latitude_deg", "longitude_deg", "altitude_msl_m"].map(|f| field_f64(d, f).unwrap_or(f64::NAN))
    };
    Some(GpsHeader {
        topic,
        receiver,
        sample_time,
        log_time_us: field_u64(d, "timestamp")?,
        position,
        has_3d_fix: field_f64(d, "fix_type").unwrap_or(0.0) >= 3.0,
    })
}

/// The item one data sample makes, if any.
fn data_item(d: &DataMessage<'_>, options: &LogOptions, stats: &mut LogStats, gps: &mut GpsMerge) -> Option<LogItem> {
    let reject = |r| Some(LogItem::Skipped(SkipReason::Rejected(r)));
    let timestamp = field_u64(d, "timestamp")?;
    let sample_time = || field_u64(d, "timestamp_sample").filter(|&t| t > 0).unwrap_or(timestamp);
    match d.flattened_format.message_name() {
        "sensor_combined" => {
            let rel = field_f64(d, "accelerometer_timestamp_relative").unwrap_or(0.0);
            if rel == RELATIVE_TIMESTAMP_INVALID {
                return None;
            }
            let time_us = (timestamp as i64 + rel as i64).max(0) as u64;
            let instance = d.multi_id.value();
            stats.imu_seen(instance, time_us);
            if instance != options.imu_instance || options.stop_after_us.is_some_and(|s| time_us > s) {
                return None;
            }
            let f = [
                field_f64(d, "accelerometer_m_s2[0]")?,
                field_f64(d, "accelerometer_m_s2[1]")?,
                field_f64(d, "accelerometer_m_s2[2]")?,
            ];
            if f.iter().any(|v| !v.is_finite()) {
                return reject(Reject::NonFinite);
            }
            if f.iter().any(|v| v.abs() >= ACCEL_LIMIT_MPS2) {
                return reject(Reject::Saturated);
            }
            // gyro_rad: the mean rate over the gyro's own integration interval (rad/s).
            let w = match [
                field_f64(d, "gyro_rad[0]"),
                field_f64(d, "gyro_rad[1]"),
                field_f64(d, "gyro_rad[2]"),
            ] {
                [Some(x), Some(y), Some(z)] if x.is_finite() && y.is_finite() && z.is_finite() => Some([x, y, z]),
                _ => None,
            };
            Some(LogItem::Event(Event::Imu(ImuSample {
                time_us,
                source: ImuSource::UlogSensorCombined,
                specific_force_body_mps2: f,
                angular_rate_body_radps: w,
            })))
        }
        "vehicle_attitude" => {
            if d.multi_id.value() != 0 {
                return None;
            }
            let q = [
                field_f64(d, "q[0]")?,
                field_f64(d, "q[1]")?,
                field_f64(d, "q[2]")?,
                field_f64(d, "q[3]")?,
            ];
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !norm.is_finite() {
                return reject(Reject::NonFinite);
            }
            if (norm - 1.0).abs() > 0.01 {
                return reject(Reject::BadQuaternion);
            }
            Some(LogItem::Event(Event::Attitude(AttitudeSample {
                time_us: sample_time(),
                q_body_to_ned: q.map(|v| v / norm),
            })))
        }
        "sensor_gps" | "vehicle_gps_position" => {
            let header = gps_header(d)?;
            match gps.receiver {
                // No 3-D fix in the whole log: every GPS message says so.
                None => return reject(Reject::NoFix),
                // Another receiver's: reported in `gps_receivers`, not used.
                Some(r) if r != header.receiver => return None,
                Some(_) => {}
            }
            if !header.has_3d_fix {
                return reject(Reject::NoFix);
            }
            let (lat, lon, alt) = match (field_f64(d, "latitude_deg"), field_f64(d, "longitude_deg")) {
                (Some(lat), Some(lon)) => (lat, lon, field_f64(d, "altitude_msl_m")?),
                _ => (
                    field_f64(d, "lat")? * 1e-7,
                    field_f64(d, "lon")? * 1e-7,
                    field_f64(d, "alt")? * 1e-3,
                ),
            };
            let vel_valid = field_f64(d, "vel_ned_valid").is_none_or(|v| v != 0.0);
            let vel = [
                field_f64(d, "vel_n_m_s"),
                field_f64(d, "vel_e_m_s"),
                field_f64(d, "vel_d_m_s"),
            ]
            .map(|v| v.filter(|_| vel_valid));
            if ![lat, lon, alt].iter().all(|v| v.is_finite()) || vel.iter().flatten().any(|v| !v.is_finite()) {
                return reject(Reject::NonFinite);
            }
            if lat.abs() > 90.0 || lon.abs() > 180.0 {
                return reject(Reject::OutOfRange);
            }
            let pos_std_m = match (field_f64(d, "eph"), field_f64(d, "epv")) {
                (Some(h), Some(v)) if h > 0.0 && v > 0.0 && h.is_finite() && v.is_finite() => Some([h, h, v]),
                _ => None,
            };
            let vel_std_mps = field_f64(d, "s_variance_m_s").filter(|s| *s > 0.0 && s.is_finite());
            if gps.recent.is_duplicate(&header) {
                return Some(LogItem::Skipped(SkipReason::Duplicate));
            }
            Some(LogItem::Event(Event::Feedback(FeedbackSample {
                time_us: sample_time(),
                source: FeedbackSource::UlogGps,
                position: Some(Position::Geodetic {
                    lat_deg: lat,
                    lon_deg: lon,
                    alt_m: alt,
                }),
                vel_ned_mps: vel,
                pos_std_m,
                vel_std_mps,
            })))
        }
        name @ ("estimator_innovations" | "estimator_innovation_variances") => {
            // A component PX4 did not fuse is logged as exactly 0 (innovation and variance).
            let values = PX4_INNOVATION_FIELDS.map(|f| field_f64(d, f).filter(|v| v.is_finite() && *v != 0.0));
            let (filter, core) = (OnboardFilter::Px4Ekf2, d.multi_id.value());
            Some(LogItem::Ekf(if name == "estimator_innovations" {
                EkfRecord::Innovations {
                    filter,
                    time_us: timestamp,
                    core,
                    values,
                }
            } else {
                EkfRecord::Variances {
                    filter,
                    time_us: timestamp,
                    core,
                    values,
                }
            }))
        }
        "vehicle_land_detected" => {
            let landed = field_f64(d, "landed")?;
            Some(LogItem::Event(Event::Flight(FlightState {
                time_us: timestamp,
                armed: None,
                landed: Some(if landed != 0.0 {
                    LandedState::OnGround
                } else {
                    LandedState::InAir
                }),
            })))
        }
        "vehicle_imu_status" => {
            use crate::logs::vibration::VibrationSource::Px4ImuStatus;
            let instance = d.multi_id.value();
            if instance == options.imu_instance
                && let Some(v) = field_f64(d, "accel_vibration_metric")
            {
                stats.vibration.push_levels(Px4ImuStatus, [v; 3]);
            }
            for axis in 0..3u8 {
                if let Some(c) = field_f64(d, &format!("accel_clipping[{axis}]")).filter(|c| c.is_finite() && *c >= 0.0)
                {
                    stats.vibration.push_clips(Px4ImuStatus, instance, axis, c as u64);
                }
            }
            None
        }
        "vehicle_status" => {
            let arming = field_f64(d, "arming_state")?;
            Some(LogItem::Event(Event::Flight(FlightState {
                time_us: timestamp,
                armed: Some(arming == 2.0),
                landed: None,
            })))
        }
        _ => None,
    }
}
