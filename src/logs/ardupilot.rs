//! ArduPilot DataFlash records to ingestion events.
//!
//! | record | becomes | notes |
//! | --- | --- | --- |
//! | IMU / IMU2 / IMU3 (`AccX/Y/Z`, m/s², body FRD) | [`Event::Imu`] of the chosen instance | instance from the `I` field (ArduPilot ≥ 3.7) or the name; every instance is counted |
//! | ATT (`Roll`, `Pitch`, `Yaw`, degrees) | [`Event::Attitude`] | ZYX Euler → quaternion body → NED |
//! | GPS (+ GPA) | [`Event::Feedback`] | `Status` ≥ 3 (3-D fix); `Spd`/`GCrs`/`VZ` → NED velocity; GPA's `HAcc`/`VAcc`/`SAcc` as the receiver's σ |
//! | PARM | [`LogItem::Param`] | |
//! | EV, ARM | [`Event::Flight`] | EV 10/15 armed, 11 disarmed, 16 take-off complete and 28 not landed (in the air), 18 landed |
//! | MSG | the vehicle's firmware string | the first `Ardu…`/`APM…` message |
//! | ISBH + ISBD (batch sampler, `type` 0 = accelerometer) | [`LogItem::BatchAccel`] | `x/y/z[32]` ÷ `mul` (m/s²), sample i at `SampleUS` + i / `smp_rate`; counted per instance; gyro batches counted |
//! | XKF3 / NKF3 / EKF3, XKF4 / NKF4 | [`LogItem::Ekf`] | the onboard EKF's innovations and test ratios ([`crate::logs::onboard_ekf`]) |
//! | VIBE (`VibeX/Y/Z`, m/s²; `Clip` or `Clip0..2`, cumulative) | [`LogStats::vibration`](crate::logs::LogStats::vibration) | levels of the IMU in use (every record in 3.x logs, which have no `IMU` field); clipping of every IMU ([`crate::logs::vibration`]) |
//!
//! Times are boot time: `TimeUS`, or `TimeMS` × 1000 in 2014-era logs.
//!
//! **Attitude between ATT records** is the attitude store's interpolation, not the gyro
//! propagated: IMU records' `GyrX/Y/Z` (rad/s) ride along in the IMU event for the at-rest
//! gyro figures only, and on real ArduCopter flights propagating with the gyro between
//! attitude samples changed S_v by < 2 % (shared notes, domain.md). Worth adding only with ATT
//! below ~10 Hz under fast rotation.
//!
//! **GPS time.** A GPS record carries two times: when the autopilot logged it (`TimeUS`; `T` in
//! 2014-era logs, whose `TimeMS` is the GPS time of week) and the receiver's own GPS week / time
//! of week (`GWk`/`GMS`). The logged boot time is used: it is on the IMU's clock, which is the
//! one that matters, while week / time of week would need an offset to boot time that can only
//! be estimated from the same arrival times. Its constant part (the receiver's and the serial
//! link's latency, 0.1-0.15 s on uBlox at 5 Hz) is what `[ingest]`'s feedback latency setting
//! removes. Week / time of week is used to drop a fix logged twice (`duplicate`).

use std::collections::VecDeque;
use std::io::Read;

use nalgebra::UnitQuaternion;

use crate::ingest::decode::Reject;
use crate::ingest::event::{
    AttitudeSample, Event, FeedbackSample, FeedbackSource, FlightState, ImuSample, ImuSource, LandedState, Position,
};
use crate::ingest::reason::SkipReason;
use crate::logs::dataflash::{
    DataflashError, DataflashReader, DataflashSkip, FMT_TYPE, FieldKind, Item, Record, Value,
};
use crate::logs::onboard_ekf::{EkfRecord, OnboardFilter};
use crate::logs::{BatchSample, ImuInstance, LogItem, LogOptions, LogStats};
use crate::tlog::TlogSkip;

/// Largest accelerometer value accepted (m/s², 16 g as the decoder's default).
const ACCEL_LIMIT_MPS2: f64 = 156.9;
/// Largest GPS speed accepted (m/s).
const MAX_SPEED_MPS: f64 = 300.0;
/// Instances the IMU event sources can name.
pub const MAX_IMU_INSTANCES: u8 = 3;

/// What a record type means, with its field indexes looked up once.
#[derive(Debug, Clone, Copy)]
enum Kind {
    /// VIBE: `IMU` instance (4.x; absent in 3.x, where `Clip0..2` count the three IMUs),
    /// `VibeX/Y/Z` (m/s²), the cumulative clipping counts.
    Vibe {
        instance: Option<usize>,
        levels: [usize; 3],
        clips: [Option<usize>; 3],
    },
    Imu {
        instance: Option<usize>,
        fixed: u8,
        acc: [usize; 3],
        /// GyrX/Y/Z (rad/s), when the format has them.
        gyr: Option<[usize; 3]>,
    },
    Att {
        rpy: [usize; 3],
    },
    Gps(GpsColumns),
    Gpa {
        instance: Option<usize>,
        h_acc: usize,
        v_acc: usize,
        s_acc: usize,
    },
    Parm {
        name: usize,
        value: usize,
    },
    Ev {
        id: usize,
    },
    Arm {
        state: usize,
    },
    Msg {
        message: usize,
    },
    Isbh {
        n: usize,
        sensor: usize,
        instance: usize,
        mul: usize,
        count: usize,
        sample_us: usize,
        rate: usize,
    },
    Isbd {
        n: usize,
        seqno: usize,
        xyz: [usize; 3],
    },
    EkfInnov {
        filter: OnboardFilter,
        core: Option<usize>,
        values: [usize; 6],
    },
    EkfRatios {
        filter: OnboardFilter,
        core: Option<usize>,
        ratios: [usize; 3],
        /// To √(test ratio): 0.01 for the integer `H` fields of XKF4 (FMTU multiplier 0.01, not
        /// applied by the reader), 1 for the `c` fields of NKF4 and early XKF4 (×0.01 already).
        scale: f64,
    },
    Other,
}

#[derive(Debug, Clone, Copy)]
struct GpsColumns {
    instance: Option<usize>,
    fixed: u8,
    status: usize,
    /// Boot time field: `T` (ms) in 2014-era logs; `None` when `TimeUS` is.
    boot_ms: Option<usize>,
    tow_ms: Option<usize>,
    week: Option<usize>,
    lat: usize,
    lng: usize,
    alt: usize,
    spd: usize,
    crs: usize,
    vz: Option<usize>,
}

fn kind_of(rec: &Record<'_>) -> Kind {
    let f = rec.format;
    let ix = |l: &str| f.index(l);
    let name = f.name.as_str();
    let numbered = |base: &str| -> Option<u8> {
        match name.strip_prefix(base)? {
            "" => Some(0),
            "2" => Some(1),
            "3" => Some(2),
            _ => None,
        }
    };
    if let Some(fixed) = numbered("IMU")
        && let (Some(x), Some(y), Some(z)) = (ix("AccX"), ix("AccY"), ix("AccZ"))
        && rec.time_us().is_some()
    {
        return Kind::Imu {
            instance: ix("I"),
            fixed,
            acc: [x, y, z],
            gyr: match (ix("GyrX"), ix("GyrY"), ix("GyrZ")) {
                (Some(a), Some(b), Some(c)) => Some([a, b, c]),
                _ => None,
            },
        };
    }
    if let Some(fixed) = numbered("GPS")
        && let (Some(status), Some(lat), Some(lng), Some(alt), Some(spd), Some(crs)) =
            (ix("Status"), ix("Lat"), ix("Lng"), ix("Alt"), ix("Spd"), ix("GCrs"))
    {
        // 2014-era GPS: TimeMS is GPS time of week, T is boot time (ms).
        let old = f.fields.first().is_some_and(|x| x.label != "TimeUS");
        let boot_ms = if old { ix("T") } else { None };
        if old && boot_ms.is_none() {
            return Kind::Other;
        }
        return Kind::Gps(GpsColumns {
            instance: ix("I"),
            fixed,
            status,
            boot_ms,
            tow_ms: if old { ix("TimeMS") } else { ix("GMS") },
            week: ix("GWk").or(ix("Week")),
            lat,
            lng,
            alt,
            spd,
            crs,
            vz: ix("VZ"),
        });
    }
    match name {
        "ATT" => match (ix("Roll"), ix("Pitch"), ix("Yaw")) {
            (Some(r), Some(p), Some(y)) if rec.time_us().is_some() => Kind::Att { rpy: [r, p, y] },
            _ => Kind::Other,
        },
        "GPA" => match (ix("HAcc"), ix("VAcc"), ix("SAcc")) {
            (Some(h_acc), Some(v_acc), Some(s_acc)) => Kind::Gpa {
                instance: ix("I"),
                h_acc,
                v_acc,
                s_acc,
            },
            _ => Kind::Other,
        },
        "PARM" => match (ix("Name"), ix("Value")) {
            (Some(name), Some(value)) => Kind::Parm { name, value },
            _ => Kind::Other,
        },
        "EV" => ix("Id").map_or(Kind::Other, |id| Kind::Ev { id }),
        "VIBE" => match ["VibeX", "VibeY", "VibeZ"].map(ix) {
            [Some(x), Some(y), Some(z)] => Kind::Vibe {
                instance: ix("IMU"),
                levels: [x, y, z],
                clips: match ix("Clip") {
                    Some(c) => [Some(c), None, None],
                    None => [ix("Clip0"), ix("Clip1"), ix("Clip2")],
                },
            },
            _ => Kind::Other,
        },
        "ARM" => ix("ArmState").map_or(Kind::Other, |state| Kind::Arm { state }),
        "MSG" => ix("Message").map_or(Kind::Other, |message| Kind::Msg { message }),
        "XKF3" | "NKF3" | "EKF3" => {
            let filter = match name {
                "XKF3" => OnboardFilter::ArdupilotEkf3,
                "NKF3" => OnboardFilter::ArdupilotEkf2,
                _ => OnboardFilter::ArdupilotEkf1,
            };
            match ["IVN", "IVE", "IVD", "IPN", "IPE", "IPD"].map(ix) {
                [Some(a), Some(b), Some(c), Some(d), Some(e), Some(g)] if rec.time_us().is_some() => Kind::EkfInnov {
                    filter,
                    core: ix("C"),
                    values: [a, b, c, d, e, g],
                },
                _ => Kind::Other,
            }
        }
        "ISBH" => match ["N", "type", "instance", "mul", "smp_cnt", "SampleUS", "smp_rate"].map(ix) {
            [
                Some(n),
                Some(sensor),
                Some(instance),
                Some(mul),
                Some(count),
                Some(sample_us),
                Some(rate),
            ] => Kind::Isbh {
                n,
                sensor,
                instance,
                mul,
                count,
                sample_us,
                rate,
            },
            _ => Kind::Other,
        },
        "ISBD" => match ["N", "seqno", "x", "y", "z"].map(ix) {
            [Some(n), Some(seqno), Some(x), Some(y), Some(z)]
                if [x, y, z]
                    .iter()
                    .all(|&i| f.fields[i].kind == crate::logs::dataflash::FieldKind::I16Array32) =>
            {
                Kind::Isbd {
                    n,
                    seqno,
                    xyz: [x, y, z],
                }
            }
            _ => Kind::Other,
        },
        "XKF4" | "NKF4" => match ["SV", "SP", "SH"].map(ix) {
            [Some(a), Some(b), Some(c)] if rec.time_us().is_some() => Kind::EkfRatios {
                filter: if name == "XKF4" {
                    OnboardFilter::ArdupilotEkf3
                } else {
                    OnboardFilter::ArdupilotEkf2
                },
                core: ix("C"),
                ratios: [a, b, c],
                scale: match f.fields[a].kind {
                    FieldKind::U16 | FieldKind::I16 => 0.01,
                    _ => 1.0,
                },
            },
            _ => Kind::Other,
        },
        _ => Kind::Other,
    }
}

/// The ingestion source of IMU instance `i` (0-2).
pub fn imu_source(instance: u8) -> Option<ImuSource> {
    match instance {
        0 => Some(ImuSource::DataflashImu0),
        1 => Some(ImuSource::DataflashImu1),
        2 => Some(ImuSource::DataflashImu2),
        _ => None,
    }
}

/// A GPS fix waiting for the GPA record logged right after it.
#[derive(Debug, Clone, Copy)]
struct PendingGps {
    instance: u8,
    time_us: u64,
    sample: FeedbackSample,
}

/// DataFlash records in, [`LogItem`]s out: an iterator over a streaming [`DataflashReader`].
pub struct DataflashEvents<R> {
    reader: DataflashReader<R>,
    options: LogOptions,
    kinds: Vec<Option<Kind>>,
    queue: VecDeque<LogItem>,
    pending_gps: Option<PendingGps>,
    last_tow: [Option<(u64, u64)>; 2],
    last_time_us: u64,
    stats: LogStats,
    stopped: bool,
    batch: Option<BatchHeader>,
}

/// ISBH's sensor type of accelerometer batches (AP_InertialSensor: 0 accel, 1 gyro).
const ISB_SENSOR_ACCEL: u8 = 0;
/// Samples per axis in one ISBD record (`int16_t x[32]`).
const ISB_SAMPLES_PER_RECORD: u64 = 32;

/// The batch the ISBD records that follow belong to.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BatchHeader {
    seq: u16,
    accel: bool,
    instance: u8,
    multiplier: f64,
    samples: u32,
    sample_us: u64,
    rate_hz: f64,
}

impl<R: Read> DataflashEvents<R> {
    /// Events of the log read from `source`.
    pub fn new(source: R, options: LogOptions) -> Self {
        DataflashEvents {
            reader: DataflashReader::new(source),
            options,
            kinds: vec![None; 256],
            queue: VecDeque::new(),
            pending_gps: None,
            last_tow: [None; 2],
            last_time_us: 0,
            stats: LogStats::default(),
            stopped: false,
            batch: None,
        }
    }

    /// What was read so far (IMU instances, records, bytes).
    pub fn stats(&self) -> &LogStats {
        &self.stats
    }

    /// Bytes consumed so far.
    pub fn bytes_consumed(&self) -> u64 {
        self.reader.bytes_consumed()
    }

    fn flush_gps(&mut self) {
        if let Some(p) = self.pending_gps.take() {
            self.queue.push_back(LogItem::Event(Event::Feedback(p.sample)));
        }
    }

    /// Reads one record and queues what it means; `false` at the end of the input.
    fn step(&mut self) -> Result<bool, DataflashError> {
        if self.stopped {
            return Ok(false);
        }
        let Some(item) = self.reader.next_item()? else {
            self.flush_gps();
            return Ok(false);
        };
        let rec = match item {
            Item::Skipped { reason, bytes } => {
                self.stats.bytes_skipped += bytes;
                let kind = match reason {
                    DataflashSkip::Garbage => TlogSkip::Garbage,
                    DataflashSkip::UnknownType => TlogSkip::UnknownMessage,
                    DataflashSkip::Truncated => TlogSkip::Truncated,
                    DataflashSkip::BadFormat | DataflashSkip::BadFmtRecord => TlogSkip::InvalidPayload,
                };
                self.queue.push_back(LogItem::Skipped(SkipReason::Corrupt(kind)));
                return Ok(true);
            }
            Item::Record(rec) => rec,
        };
        self.stats.records += 1;
        let type_id = rec.format.type_id;
        if type_id == FMT_TYPE {
            // A FMT (re)defines a type: forget what its columns were.
            let defined = rec.payload[0];
            self.kinds[usize::from(defined)] = None;
            return Ok(true);
        }
        let kind = *self.kinds[usize::from(type_id)].get_or_insert_with(|| kind_of(&rec));
        if let Some(t) = rec.time_us() {
            self.last_time_us = t;
        }
        // A GPA belongs to the GPS just before it; anything else closes that GPS.
        if !matches!(kind, Kind::Gpa { .. }) {
            let pending = self.pending_gps.take();
            if let Some(p) = pending {
                self.queue.push_back(LogItem::Event(Event::Feedback(p.sample)));
            }
        }
        let mut out: Option<LogItem> = None;
        match kind {
            Kind::Imu {
                instance,
                fixed,
                acc,
                gyr,
            } => {
                let inst = instance.and_then(|i| rec.f64(i)).map_or(fixed, |v| v as u8);
                let time_us = rec.time_us().unwrap_or(self.last_time_us);
                self.stats.imu_seen(inst, time_us);
                if inst == self.options.imu_instance && self.options.stop_after_us.is_some_and(|s| time_us > s) {
                    self.stopped = true;
                    self.pending_gps = None;
                    return Ok(false);
                }
                if inst == self.options.imu_instance {
                    let f = [rec.f64(acc[0]), rec.f64(acc[1]), rec.f64(acc[2])];
                    let w = gyr.and_then(|g| match [rec.f64(g[0]), rec.f64(g[1]), rec.f64(g[2])] {
                        [Some(x), Some(y), Some(z)] if x.is_finite() && y.is_finite() && z.is_finite() => {
                            Some([x, y, z])
                        }
                        _ => None,
                    });
                    out = Some(match f {
                        [Some(x), Some(y), Some(z)] => imu_event(time_us, inst, [x, y, z], w),
                        _ => LogItem::Skipped(SkipReason::Rejected(Reject::NonFinite)),
                    });
                }
            }
            Kind::Att { rpy } => {
                let time_us = rec.time_us().unwrap_or(self.last_time_us);
                out = Some(match (rec.f64(rpy[0]), rec.f64(rpy[1]), rec.f64(rpy[2])) {
                    (Some(r), Some(p), Some(y)) if r.is_finite() && p.is_finite() && y.is_finite() => {
                        let q = UnitQuaternion::from_euler_angles(r.to_radians(), p.to_radians(), y.to_radians());
                        LogItem::Event(Event::Attitude(AttitudeSample {
                            time_us,
                            q_body_to_ned: [q.w, q.i, q.j, q.k],
                        }))
                    }
                    _ => LogItem::Skipped(SkipReason::Rejected(Reject::NonFinite)),
                });
            }
            Kind::Gps(c) => {
                let inst = c.instance.and_then(|i| rec.f64(i)).map_or(c.fixed, |v| v as u8);
                match gps_sample(&rec, &c, inst, &mut self.last_tow) {
                    Ok(Some(sample)) => {
                        self.pending_gps = Some(PendingGps {
                            instance: inst,
                            time_us: rec.time_us().unwrap_or(sample.time_us),
                            sample,
                        })
                    }
                    Ok(None) => {}
                    Err(reason) => out = Some(LogItem::Skipped(reason)),
                }
            }
            Kind::Gpa {
                instance,
                h_acc,
                v_acc,
                s_acc,
            } => {
                let inst = instance.and_then(|i| rec.f64(i)).map_or(0, |v| v as u8);
                let matches_pending = self
                    .pending_gps
                    .as_ref()
                    .is_some_and(|p| p.instance == inst && Some(p.time_us) == rec.time_us());
                if matches_pending && let Some(mut p) = self.pending_gps.take() {
                    let (h, v, s) = (rec.f64(h_acc), rec.f64(v_acc), rec.f64(s_acc));
                    if let (Some(h), Some(v)) = (h, v)
                        && h > 0.0
                        && v > 0.0
                        && h.is_finite()
                        && v.is_finite()
                    {
                        p.sample.pos_std_m = Some([h, h, v]);
                    }
                    if let Some(s) = s
                        && s > 0.0
                        && s.is_finite()
                    {
                        p.sample.vel_std_mps = Some(s);
                    }
                    out = Some(LogItem::Event(Event::Feedback(p.sample)));
                } else if let Some(p) = self.pending_gps.take() {
                    out = Some(LogItem::Event(Event::Feedback(p.sample)));
                }
            }
            Kind::Parm { name, value } => {
                if let (Some(crate::logs::dataflash::Value::Str(n)), Some(v)) = (rec.value(name), rec.f64(value)) {
                    out = Some(LogItem::Param {
                        name: String::from_utf8_lossy(n).into_owned(),
                        value: v,
                    });
                }
            }
            Kind::Ev { id } => {
                let time_us = rec.time_us().unwrap_or(self.last_time_us);
                let (armed, landed) = match rec.f64(id).map(|v| v as i64) {
                    Some(10 | 15) => (Some(true), None),
                    Some(11) => (Some(false), None),
                    // DATA_TAKEOFF: ArduCopter logs it from set_takeoff_complete(true), once the
                    // vehicle has left the ground (in 3.1.3 logs it follows NOT_LANDED by 1-3 s):
                    // in the air, not "taking off". As Takeoff it kept the whole flight excluded.
                    Some(16) => (None, Some(LandedState::InAir)),
                    Some(18) => (None, Some(LandedState::OnGround)),
                    Some(28) => (None, Some(LandedState::InAir)),
                    _ => (None, None),
                };
                if armed.is_some() || landed.is_some() {
                    out = Some(LogItem::Event(Event::Flight(FlightState { time_us, armed, landed })));
                }
            }
            Kind::Arm { state } => {
                let time_us = rec.time_us().unwrap_or(self.last_time_us);
                if let Some(s) = rec.f64(state) {
                    out = Some(LogItem::Event(Event::Flight(FlightState {
                        time_us,
                        armed: Some(s != 0.0),
                        landed: None,
                    })));
                }
            }
            Kind::Msg { message } => {
                if self.stats.vehicle.is_none()
                    && let Some(crate::logs::dataflash::Value::Str(m)) = rec.value(message)
                {
                    let m = String::from_utf8_lossy(m);
                    if m.starts_with("Ardu") || m.starts_with("APM") {
                        self.stats.vehicle = Some(m.trim().to_string());
                    }
                }
            }
            Kind::Isbh {
                n,
                sensor,
                instance,
                mul,
                count,
                sample_us,
                rate,
            } => {
                let get = |i: usize| rec.f64(i).filter(|v| v.is_finite());
                self.batch = match [n, sensor, instance, mul, count, sample_us, rate].map(get) {
                    [
                        Some(n),
                        Some(sensor),
                        Some(instance),
                        Some(mul),
                        Some(count),
                        Some(t0),
                        Some(rate),
                    ] if mul > 0.0 && rate > 0.0 => {
                        let header = BatchHeader {
                            seq: n as u16,
                            accel: sensor == f64::from(ISB_SENSOR_ACCEL),
                            instance: instance as u8,
                            multiplier: mul,
                            samples: count as u32,
                            sample_us: t0 as u64,
                            rate_hz: rate,
                        };
                        self.stats.batch_seen(&header);
                        Some(header)
                    }
                    _ => None,
                };
            }
            Kind::Isbd { n, seqno, xyz } => {
                if let Some(h) = self.batch
                    && h.accel
                    && rec.f64(n) == Some(f64::from(h.seq))
                    && let Some(seqno) = rec.f64(seqno)
                    && let [Some(Value::Array(x)), Some(Value::Array(y)), Some(Value::Array(z))] =
                        xyz.map(|i| rec.value(i))
                {
                    let first = seqno as u64 * ISB_SAMPLES_PER_RECORD;
                    for k in 0..ISB_SAMPLES_PER_RECORD as usize {
                        let index = first + k as u64;
                        if index >= u64::from(h.samples) {
                            break;
                        }
                        let raw = |a: &[u8]| f64::from(i16::from_le_bytes([a[2 * k], a[2 * k + 1]]));
                        // ArduPilot's Tools/scripts/extract_batch.py: value = raw / mul, sample i of
                        // the batch at SampleUS + i / smp_rate.
                        let time_us = h
                            .sample_us
                            .saturating_add((index as f64 * 1e6 / h.rate_hz).round() as u64);
                        let f = [raw(x), raw(y), raw(z)].map(|v| v / h.multiplier);
                        self.stats.batch_sample(h.instance);
                        self.queue.push_back(LogItem::BatchAccel(BatchSample {
                            time_us,
                            instance: h.instance,
                            specific_force_body_mps2: f,
                        }));
                    }
                }
            }
            Kind::EkfInnov { filter, core, values } => {
                let core = core.and_then(|i| rec.f64(i)).map_or(0, |v| v as u8);
                out = Some(LogItem::Ekf(EkfRecord::Innovations {
                    filter,
                    time_us: rec.time_us().unwrap_or(self.last_time_us),
                    core,
                    values: values.map(|i| rec.f64(i).filter(|v| v.is_finite())),
                }));
            }
            Kind::EkfRatios {
                filter,
                core,
                ratios,
                scale,
            } => {
                let core = core.and_then(|i| rec.f64(i)).map_or(0, |v| v as u8);
                out = Some(LogItem::Ekf(EkfRecord::TestRatios {
                    filter,
                    time_us: rec.time_us().unwrap_or(self.last_time_us),
                    core,
                    sqrt_ratio: ratios.map(|i| rec.f64(i).filter(|v| v.is_finite()).map(|v| v * scale)),
                }));
            }
            Kind::Vibe {
                instance,
                levels,
                clips,
            } => {
                use crate::logs::vibration::VibrationSource::ArdupilotVibe;
                let inst = instance.and_then(|i| rec.f64(i)).map(|v| v as u8);
                if inst.is_none_or(|i| i == self.options.imu_instance)
                    && let [Some(x), Some(y), Some(z)] = levels.map(|i| rec.f64(i))
                {
                    self.stats.vibration.push_levels(ArdupilotVibe, [x, y, z]);
                }
                for (k, c) in clips.iter().enumerate() {
                    if let Some(count) = c.and_then(|i| rec.f64(i)).filter(|v| v.is_finite() && *v >= 0.0) {
                        // 4.x: one count for the record's IMU; 3.x: Clip0..2 for IMUs 0..2.
                        let imu = inst.unwrap_or(k as u8);
                        self.stats.vibration.push_clips(ArdupilotVibe, imu, 0, count as u64);
                    }
                }
            }
            Kind::Other => {}
        }
        if let Some(item) = out {
            self.queue.push_back(item);
        }
        Ok(true)
    }
}

/// One GPS record as feedback, `Ok(None)` for a repeat of the last fix.
fn gps_sample(
    rec: &Record<'_>,
    c: &GpsColumns,
    inst: u8,
    last_tow: &mut [Option<(u64, u64)>; 2],
) -> Result<Option<FeedbackSample>, SkipReason> {
    let rejected = |r| SkipReason::Rejected(r);
    let status = rec.f64(c.status).unwrap_or(0.0);
    if status < 3.0 {
        return Err(rejected(Reject::NoFix));
    }
    let time_us = match c.boot_ms {
        Some(i) => rec.f64(i).filter(|v| *v >= 0.0).map(|ms| (ms * 1000.0) as u64),
        None => rec.time_us(),
    }
    .ok_or(rejected(Reject::OutOfRange))?;
    let source = match inst {
        0 => FeedbackSource::DataflashGps0,
        1 => FeedbackSource::DataflashGps1,
        _ => return Ok(None),
    };
    // The same fix logged again (same week and time of week): not new information.
    if let (Some(w), Some(t)) = (c.week.and_then(|i| rec.f64(i)), c.tow_ms.and_then(|i| rec.f64(i))) {
        let key = (w as u64, t as u64);
        let slot = &mut last_tow[usize::from(inst.min(1))];
        if *slot == Some(key) {
            return Err(SkipReason::Duplicate);
        }
        *slot = Some(key);
    }
    let get = |i: usize| rec.f64(i).ok_or(rejected(Reject::NonFinite));
    let (lat, lon, alt) = (get(c.lat)?, get(c.lng)?, get(c.alt)?);
    let (spd, crs) = (get(c.spd)?, get(c.crs)?);
    let vz = c.vz.and_then(|i| rec.f64(i));
    if ![lat, lon, alt, spd, crs].iter().all(|v| v.is_finite()) || vz.is_some_and(|v| !v.is_finite()) {
        return Err(rejected(Reject::NonFinite));
    }
    if lat.abs() > 90.0 || lon.abs() > 180.0 || spd.abs() > MAX_SPEED_MPS || !(-360.0..=360.0).contains(&crs) {
        return Err(rejected(Reject::OutOfRange));
    }
    let course = crs.to_radians();
    Ok(Some(FeedbackSample {
        time_us,
        source,
        position: Some(Position::Geodetic {
            lat_deg: lat,
            lon_deg: lon,
            alt_m: alt,
        }),
        vel_ned_mps: [Some(spd * course.cos()), Some(spd * course.sin()), vz],
        pos_std_m: None,
        vel_std_mps: None,
    }))
}

/// An IMU sample, refused when saturated or not finite.
fn imu_event(time_us: u64, instance: u8, f: [f64; 3], gyro: Option<[f64; 3]>) -> LogItem {
    if f.iter().any(|v| !v.is_finite()) {
        return LogItem::Skipped(SkipReason::Rejected(Reject::NonFinite));
    }
    if f.iter().any(|v| v.abs() >= ACCEL_LIMIT_MPS2) {
        return LogItem::Skipped(SkipReason::Rejected(Reject::Saturated));
    }
    let Some(source) = imu_source(instance) else {
        return LogItem::Skipped(SkipReason::Rejected(Reject::OutOfRange));
    };
    LogItem::Event(Event::Imu(ImuSample {
        time_us,
        source,
        specific_force_body_mps2: f,
        angular_rate_body_radps: gyro,
    }))
}

impl<R: Read> Iterator for DataflashEvents<R> {
    type Item = Result<LogItem, DataflashError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(item) = self.queue.pop_front() {
                return Some(Ok(item));
            }
            match self.step() {
                Ok(true) => {}
                Ok(false) => return self.queue.pop_front().map(Ok),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

impl LogStats {
    fn batch_seen(&mut self, h: &BatchHeader) {
        if !h.accel {
            self.gyro_batches += 1;
            return;
        }
        let e = self.accel_batches.entry(h.instance).or_default();
        e.batches += 1;
        e.rate_hz = h.rate_hz;
        e.multiplier = h.multiplier;
        e.first_us.get_or_insert(h.sample_us);
        e.last_us = h.sample_us;
    }

    fn batch_sample(&mut self, instance: u8) {
        if let Some(e) = self.accel_batches.get_mut(&instance) {
            e.samples += 1;
        }
    }

    pub(crate) fn imu_seen(&mut self, instance: u8, time_us: u64) {
        let e = self.imu.entry(instance).or_insert(ImuInstance {
            samples: 0,
            first_us: time_us,
            last_us: time_us,
        });
        e.samples += 1;
        e.first_us = e.first_us.min(time_us);
        e.last_us = e.last_us.max(time_us);
    }
}
