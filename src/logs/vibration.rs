//! The vibration evidence an onboard log holds: ArduPilot's VIBE records (the accelerometer's
//! vibration level per body axis, m/s², and its cumulative clipping count per IMU), PX4's
//! `vehicle_imu_status` (`accel_vibration_metric`, m/s², and the cumulative `accel_clipping[3]`).
//!
//! vrwcal does not judge the estimate with these: S_v is measured from the data, and vibration
//! is one of the things that raise it. They are the evidence that goes beside an in-flight noise
//! beyond what the EKF parameter can express, so the finding names its likely cause.
//!
//! ArduPilot's guidance (the "Measuring Vibration" page of its documentation): levels below
//! 30 m/s² are normally acceptable, above 30 m/s² may cause problems with position and altitude
//! hold, above 60 m/s² nearly always do; any clipping (the accelerometer at its range limit)
//! is a problem. PX4's metric is a different quantity (a running mean of the high-passed
//! magnitude), so it is reported without ArduPilot's thresholds; clipping means the same on both.

use std::collections::BTreeMap;

use serde::Serialize;

/// ArduPilot: vibration above this level (m/s²) may cause problems with position hold.
pub const ARDUPILOT_VIBE_HIGH_MPS2: f64 = 30.0;
/// ArduPilot: vibration above this level (m/s²) nearly always causes problems.
pub const ARDUPILOT_VIBE_SEVERE_MPS2: f64 = 60.0;
/// At most this many level samples are kept for the percentiles (10 Hz VIBE: 5.5 hours).
const MAX_SAMPLES: usize = 200_000;

/// Which vibration record the log holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum VibrationSource {
    /// ArduPilot's VIBE record (per body axis).
    ArdupilotVibe,
    /// PX4's `vehicle_imu_status.accel_vibration_metric` (one value, the same on every axis).
    Px4ImuStatus,
}

/// The vibration records of one log, as they are read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VibrationStats {
    source: Option<VibrationSource>,
    /// Level samples per body axis (m/s²), of the IMU in use (or the only one logged).
    levels_mps2: [Vec<f32>; 3],
    /// The newest cumulative clipping count per IMU instance (and axis, for PX4).
    clips: BTreeMap<(u8, u8), u64>,
}

impl VibrationStats {
    /// One level sample of `source`: per body axis (m/s²).
    pub fn push_levels(&mut self, source: VibrationSource, levels_mps2: [f64; 3]) {
        self.source.get_or_insert(source);
        if levels_mps2.iter().any(|v| !v.is_finite() || *v < 0.0) || self.levels_mps2[0].len() >= MAX_SAMPLES {
            return;
        }
        for (axis, v) in levels_mps2.iter().enumerate() {
            self.levels_mps2[axis].push(*v as f32);
        }
    }

    /// A cumulative clipping count of IMU `instance` (and `axis`; 0 where the log counts per
    /// IMU only). The counts are cumulative: the largest seen is kept.
    pub fn push_clips(&mut self, source: VibrationSource, instance: u8, axis: u8, count: u64) {
        self.source.get_or_insert(source);
        let c = self.clips.entry((instance, axis)).or_insert(0);
        *c = (*c).max(count);
    }

    /// What the log held, or `None` when it held no vibration record.
    pub fn report(&self) -> Option<VibrationReport> {
        let source = self.source?;
        let n = self.levels_mps2[0].len();
        let per_axis = |q: f64| -> Option<[f64; 3]> {
            (n > 0).then(|| {
                std::array::from_fn(|axis| {
                    let mut v = self.levels_mps2[axis].clone();
                    v.sort_unstable_by(f32::total_cmp);
                    f64::from(v[((n - 1) as f64 * q).round() as usize])
                })
            })
        };
        let mut clipping_per_imu: BTreeMap<u8, u64> = BTreeMap::new();
        for (&(instance, _), &c) in &self.clips {
            *clipping_per_imu.entry(instance).or_insert(0) += c;
        }
        Some(VibrationReport {
            source,
            samples: n as u64,
            median_mps2: per_axis(0.5),
            p95_mps2: per_axis(0.95),
            max_mps2: per_axis(1.0),
            clipping_per_imu,
        })
    }
}

/// The vibration a log recorded (over the whole log: on the ground it is low, so the 95th
/// percentile and the maximum are the in-flight figures).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VibrationReport {
    /// The record it came from.
    pub source: VibrationSource,
    /// Level samples read.
    pub samples: u64,
    /// Median level per body axis (m/s²); `None` without level samples.
    pub median_mps2: Option<[f64; 3]>,
    /// 95th percentile per body axis (m/s²).
    pub p95_mps2: Option<[f64; 3]>,
    /// Largest level per body axis (m/s²).
    pub max_mps2: Option<[f64; 3]>,
    /// Accelerometer clipping events per IMU instance (summed over axes), at the end of the log.
    pub clipping_per_imu: BTreeMap<u8, u64>,
}

impl VibrationReport {
    /// Total clipping events over every IMU.
    pub fn clipping(&self) -> u64 {
        self.clipping_per_imu.values().sum()
    }

    /// How the levels compare with ArduPilot's guidance (None for PX4's metric, which is another
    /// quantity, and without level samples).
    pub fn ardupilot_grade(&self) -> Option<&'static str> {
        if self.source != VibrationSource::ArdupilotVibe {
            return None;
        }
        let worst = self.p95_mps2?.into_iter().fold(0.0, f64::max);
        Some(if worst > ARDUPILOT_VIBE_SEVERE_MPS2 {
            "severe (above 60 m/s²)"
        } else if worst > ARDUPILOT_VIBE_HIGH_MPS2 {
            "high (above 30 m/s²)"
        } else {
            "acceptable (below 30 m/s²)"
        })
    }

    /// True when the log shows vibration worth acting on: clipping, or ArduPilot levels above
    /// 30 m/s² at the 95th percentile.
    pub fn is_a_problem(&self) -> bool {
        self.clipping() > 0 || self.ardupilot_grade().is_some_and(|g| !g.starts_with("acceptable"))
    }
}

impl std::fmt::Display for VibrationReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let name = match self.source {
            VibrationSource::ArdupilotVibe => "VIBE",
            VibrationSource::Px4ImuStatus => "vehicle_imu_status accel_vibration_metric",
        };
        write!(f, "vibration ({name}, {} samples)", self.samples)?;
        if let (Some(m), Some(p), Some(x)) = (self.median_mps2, self.p95_mps2, self.max_mps2) {
            let axes = |v: [f64; 3]| format!("{:.1}/{:.1}/{:.1}", v[0], v[1], v[2]);
            write!(f, ": x/y/z median {} m/s², 95 % {}, max {}", axes(m), axes(p), axes(x))?;
            if let Some(g) = self.ardupilot_grade() {
                write!(f, ", {g} by ArduPilot's guidance")?;
            }
        }
        let clips = self.clipping();
        if self.clipping_per_imu.is_empty() {
            write!(f, "; no clipping counts logged")
        } else if clips == 0 {
            write!(f, "; no accelerometer clipping")
        } else {
            let per: Vec<String> = self
                .clipping_per_imu
                .iter()
                .map(|(i, c)| format!("IMU {i}: {c}"))
                .collect();
            write!(f, "; accelerometer clipping {clips} ({})", per.join(", "))
        }
    }
}

/// What people do about vibration that the EKF cannot be told about: said beside an in-flight
/// noise beyond the parameter's range.
pub const WHAT_TO_DO: &str = "isolate the flight controller (soft mounts or foam), balance and replace damaged \
     propellers, tighten the frame and arms; the EKF uses the unfiltered delta velocities, so notch filters and \
     INS_ACCEL_FILTER / IMU_ACCEL_CUTOFF do not help it";

/// The evidence that goes beside an in-flight noise beyond the parameter's maximum (the
/// verdict's out-of-range finding): the vibration the log recorded and what people do about
/// it, or that the log recorded none. Empty when the parameter is not clamped from above.
pub fn out_of_range_evidence(summary: &crate::report::Summary, report: Option<&VibrationReport>) -> Vec<String> {
    let Some(p) = summary.params.as_ref().filter(|p| p.clamped && p.unclamped > p.value) else {
        return Vec::new();
    };
    let mut lines = Vec::new();
    match report {
        Some(r) => {
            let cause = if r.is_a_problem() {
                "consistent with the noise found"
            } else {
                "not high by the log's own measure: look for unmodelled error as well (GPS glitches, \
                 a wrong GPS delay, a moving magnetometer reference)"
            };
            lines.push(format!("{r}: {cause}"));
        }
        None => lines.push(
            "the log holds no vibration record (VIBE; PX4 vehicle_imu_status): log it to see whether vibration \
             raises the noise"
                .to_string(),
        ),
    }
    lines.push(format!(
        "{} would need {:.2} m/s² (its maximum is {:.2}): what people do: {WHAT_TO_DO}",
        p.name, p.unclamped, p.value
    ));
    lines
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_clipping_and_grade_of_a_vibe_record_set() {
        let mut s = VibrationStats::default();
        for k in 0..100 {
            let x = f64::from(k); // 0..99 m/s²
            s.push_levels(VibrationSource::ArdupilotVibe, [x, x / 2.0, 10.0]);
        }
        s.push_clips(VibrationSource::ArdupilotVibe, 0, 0, 3);
        s.push_clips(VibrationSource::ArdupilotVibe, 0, 0, 7);
        s.push_clips(VibrationSource::ArdupilotVibe, 1, 0, 0);
        let r = s.report().unwrap();
        assert_eq!(r.samples, 100);
        let m = r.median_mps2.unwrap();
        assert!(
            (m[0] - 50.0).abs() <= 1.0 && (m[1] - 25.0).abs() <= 0.5 && m[2] == 10.0,
            "{m:?}"
        );
        assert_eq!(r.max_mps2.unwrap()[0], 99.0);
        assert!((r.p95_mps2.unwrap()[0] - 94.0).abs() <= 1.0);
        assert_eq!(r.clipping(), 7);
        assert_eq!(r.ardupilot_grade(), Some("severe (above 60 m/s²)"));
        assert!(r.is_a_problem());
        let text = r.to_string();
        assert!(text.contains("accelerometer clipping 7 (IMU 0: 7, IMU 1: 0)"), "{text}");
    }

    #[test]
    fn quiet_px4_metric_is_reported_without_ardupilot_thresholds() {
        let mut s = VibrationStats::default();
        for _ in 0..10 {
            s.push_levels(VibrationSource::Px4ImuStatus, [80.0; 3]);
        }
        s.push_clips(VibrationSource::Px4ImuStatus, 0, 2, 0);
        let r = s.report().unwrap();
        assert_eq!(r.ardupilot_grade(), None);
        assert!(!r.is_a_problem());
        assert!(r.to_string().contains("no accelerometer clipping"));
        assert!(VibrationStats::default().report().is_none());
    }
}
