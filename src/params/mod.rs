//! From the estimated accelerometer white-noise PSD S_v to the autopilot EKF's accelerometer-noise
//! parameter.
//!
//! Both EKFs add the accelerometer noise to the covariance once per prediction step of length dt
//! as a delta-velocity variance:
//!
//! ```text
//! ArduPilot EKF3:  dvVar = (dt · EK3_ACC_P_NSE)²,   dt = n / SCHED_LOOP_RATE,
//!                  n = max(1, round(EKF_TARGET_DT · SCHED_LOOP_RATE)),  EKF_TARGET_DT = 0.012 s
//! PX4 EKF2:        d_vel_var = (dt · EKF2_ACC_NOISE)²,  dt = EKF2_PREDICT_US · 10⁻⁶ s (default 10 000 µs)
//! ```
//!
//! (ArduPilot `libraries/AP_NavEKF3/AP_NavEKF3_core.cpp`, `CovariancePrediction`, and
//! `AP_NavEKF3_core.h`, `EKF_TARGET_DT`; PX4 `src/modules/ekf2/EKF/covariance.cpp`.) EKF3 does not
//! predict every `EKF_TARGET_DT`: it accumulates whole IMU frames (one per main-loop tick) and
//! predicts once `n` frames have been summed, `n` being the smallest count with
//! `n · frame ≥ EKF_TARGET_DT − frame / 2` (`readIMUData`; the frontend's `_framesPerPrediction =
//! uint8_t(EKF_TARGET_DT / frame + 0.5)` in `AP_NavEKF3.cpp` is the same rounding). The dt is
//! therefore 12.5 ms at 400 Hz (5 frames), 13.3 ms at 300 Hz (4), 20 ms at 50 Hz (1): never exactly
//! 12 ms at the usual loop rates. See [`ardupilot_frames_per_prediction`]. A white noise
//! of PSD S_v gives a delta-velocity variance S_v · dt over dt, so the parameter that makes the EKF
//! assume the measured noise is
//!
//! ```text
//! parameter = √(S_v / dt)   (m/s²)
//! ```
//!
//! The EKFs use one value for all three axes; [`AxisRule`] says which per-axis S_v it is taken
//! from (the largest by default: an EKF that assumes less noise than an axis has is
//! over-confident on that axis). Both parameters are documented with the range 0.01 … 1.0 m/s²;
//! a value outside is clamped to it and the result says so. [`uncertainty`] gives the
//! distribution of that one value from the per-axis estimates, on which the decision rests.

pub mod uncertainty;

use serde::{Deserialize, Serialize};

/// ArduPilot's `EKF_TARGET_DT` (s): the prediction interval EKF3 aims at; the interval it runs is a
/// whole number of IMU frames near it ([`ardupilot_prediction_dt_s`]).
pub const ARDUPILOT_EKF_TARGET_DT_S: f64 = 0.012;
/// ArduCopter's default main-loop rate `SCHED_LOOP_RATE` (Hz).
pub const ARDUCOPTER_DEFAULT_LOOP_RATE_HZ: f64 = 400.0;
/// PX4's default `EKF2_PREDICT_US` (µs).
pub const PX4_DEFAULT_PREDICT_US: u32 = 10_000;
/// Lower end of the documented range of EK3_ACC_P_NSE and EKF2_ACC_NOISE (m/s²).
pub const PARAM_MIN_MPS2: f64 = 0.01;
/// Upper end of the documented range of EK3_ACC_P_NSE and EKF2_ACC_NOISE (m/s²).
pub const PARAM_MAX_MPS2: f64 = 1.0;
/// The default value of both parameters (m/s²).
pub const PARAM_DEFAULT_MPS2: f64 = 0.35;

/// How many IMU frames (main-loop ticks at `loop_rate_hz` = SCHED_LOOP_RATE) ArduPilot EKF3 sums
/// into one prediction: the smallest n ≥ 1 with n / rate ≥ EKF_TARGET_DT − 0.5 / rate, i.e.
/// n = max(1, ⌈EKF_TARGET_DT · rate − ½⌉), which is max(1, round(0.012 · rate)) except at exact ties
/// (125, 375, 625 Hz), where the core's `>=` takes the lower count.
///
/// Computed as ⌈(24 · rate / 1000 − 1) / 2⌉ so that integer loop rates stay exact in f64.
pub fn ardupilot_frames_per_prediction(loop_rate_hz: f64) -> u32 {
    // n ≥ 0.012·rate − 0.5  ⇔  n ≥ (0.024·rate − 1) / 2, with 0.024 = 24/1000 exactly.
    let n = ((24.0 * loop_rate_hz / 1000.0 - 1.0) / 2.0).ceil();
    if n.is_finite() && n >= 1.0 { n as u32 } else { 1 }
}

/// ArduPilot EKF3's prediction interval (s) at main-loop rate `loop_rate_hz` (SCHED_LOOP_RATE):
/// [`ardupilot_frames_per_prediction`] frames of 1 / rate each.
pub fn ardupilot_prediction_dt_s(loop_rate_hz: f64) -> f64 {
    f64::from(ardupilot_frames_per_prediction(loop_rate_hz)) / loop_rate_hz
}

/// PX4 EKF2's prediction interval (s) for EKF2_PREDICT_US (µs).
pub fn px4_prediction_dt_s(predict_us: u32) -> f64 {
    f64::from(predict_us) * 1e-6
}

/// Why a parameter could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamsError {
    /// The S_v given was not positive and finite.
    #[error("S_v of axis {axis} is {s_v_m2s3}; it must be positive and finite to convert")]
    BadSv {
        /// Index of the offending axis.
        axis: usize,
        /// The value (m²/s³).
        s_v_m2s3: f64,
    },
    /// The configuration does not describe a usable prediction interval.
    #[error("`ekf.{key}` {problem}")]
    BadConfig {
        /// The key (within `[ekf]`).
        key: &'static str,
        /// What is wrong.
        problem: String,
    },
}

/// Which autopilot's EKF the parameter is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    /// ArduPilot EKF3: EK3_ACC_P_NSE.
    Ardupilot,
    /// PX4 EKF2: EKF2_ACC_NOISE.
    Px4,
}

impl Autopilot {
    /// The autopilot a HEARTBEAT's `autopilot` field names, if it is one this tool knows (the one
    /// place this mapping is made: the pipeline, `run` and `revert` all use it).
    pub fn from_mav(autopilot: mavlink::dialects::ardupilotmega::MavAutopilot) -> Option<Self> {
        use mavlink::dialects::ardupilotmega::MavAutopilot;
        match autopilot {
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Self::Ardupilot),
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Self::Px4),
            _ => None,
        }
    }
}

/// How the single EKF parameter is derived from the per-axis S_v.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AxisRule {
    /// The largest S_v of all axes (conservative).
    #[default]
    Max,
    /// The mean S_v of all axes.
    Mean,
    /// The larger of the x and y (horizontal body) axes, for vehicles whose vertical axis is
    /// dominated by vibration the EKF handles elsewhere.
    HorizontalMax,
}

/// The `[ekf]` section of a scenario file: which EKF the estimate is converted for.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EkfConfig {
    /// The autopilot.
    pub autopilot: Autopilot,
    /// ArduPilot's SCHED_LOOP_RATE (Hz); defaults to ArduCopter's 400.
    pub sched_loop_rate_hz: Option<f64>,
    /// PX4's EKF2_PREDICT_US (µs); defaults to 10 000.
    pub ekf2_predict_us: Option<u32>,
    /// How the per-axis S_v become one parameter.
    #[serde(default)]
    pub axis_rule: AxisRule,
}

impl EkfConfig {
    /// The autopilot's defaults.
    pub fn defaults_for(autopilot: Autopilot) -> Self {
        Self {
            autopilot,
            sched_loop_rate_hz: None,
            ekf2_predict_us: None,
            axis_rule: AxisRule::Max,
        }
    }

    /// Checks that the keys given belong to the autopilot and are in range.
    pub fn check(&self) -> Result<(), ParamsError> {
        match self.autopilot {
            Autopilot::Ardupilot => {
                if self.ekf2_predict_us.is_some() {
                    return Err(ParamsError::BadConfig {
                        key: "ekf2_predict_us",
                        problem: "is a PX4 parameter; ArduPilot takes `sched_loop_rate_hz`".into(),
                    });
                }
                if let Some(r) = self.sched_loop_rate_hz
                    && !(r.is_finite() && r > 0.0 && r <= 10_000.0)
                {
                    return Err(ParamsError::BadConfig {
                        key: "sched_loop_rate_hz",
                        problem: format!("is {r}; give the loop rate in Hz (ArduCopter: 400)"),
                    });
                }
            }
            Autopilot::Px4 => {
                if self.sched_loop_rate_hz.is_some() {
                    return Err(ParamsError::BadConfig {
                        key: "sched_loop_rate_hz",
                        problem: "is an ArduPilot parameter; PX4 takes `ekf2_predict_us`".into(),
                    });
                }
                if self.ekf2_predict_us == Some(0) {
                    return Err(ParamsError::BadConfig {
                        key: "ekf2_predict_us",
                        problem: "is 0; give the prediction interval in µs (default 10000)".into(),
                    });
                }
            }
        }
        Ok(())
    }

    /// The EKF's prediction interval dt (s).
    pub fn prediction_dt_s(&self) -> f64 {
        match self.autopilot {
            Autopilot::Ardupilot => {
                ardupilot_prediction_dt_s(self.sched_loop_rate_hz.unwrap_or(ARDUCOPTER_DEFAULT_LOOP_RATE_HZ))
            }
            Autopilot::Px4 => px4_prediction_dt_s(self.ekf2_predict_us.unwrap_or(PX4_DEFAULT_PREDICT_US)),
        }
    }

    /// The name of the accelerometer-noise parameter.
    pub fn param_name(&self) -> &'static str {
        match self.autopilot {
            Autopilot::Ardupilot => "EK3_ACC_P_NSE",
            Autopilot::Px4 => "EKF2_ACC_NOISE",
        }
    }

    /// The S_v (m²/s³) that the parameter's default 0.35 m/s² stands for: 0.35² · dt
    /// (1.53e-3 m²/s³ for ArduCopter at 400 Hz, 1.23e-3 for PX4 at 10 ms).
    pub fn default_s_v_m2s3(&self) -> f64 {
        PARAM_DEFAULT_MPS2 * PARAM_DEFAULT_MPS2 * self.prediction_dt_s()
    }
}

/// An EKF parameter value derived from S_v, with what clamping did to it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EkfParam {
    /// Parameter name (EK3_ACC_P_NSE or EKF2_ACC_NOISE).
    pub name: &'static str,
    /// The value to write (m/s²), inside the documented range.
    pub value: f64,
    /// √(S_v / dt) before clamping (m/s²).
    pub unclamped: f64,
    /// True when `value` differs from `unclamped`.
    pub clamped: bool,
    /// The S_v the value was computed from (m²/s³), after the axis rule.
    pub s_v_m2s3: f64,
    /// The EKF prediction interval used (s).
    pub dt_s: f64,
}

impl EkfParam {
    /// The value as the single-precision float a MAVLink PARAM_SET carries.
    pub fn value_f32(&self) -> f32 {
        self.value as f32
    }
}

/// Combines per-axis S_v (m²/s³) into one by `rule`; axes beyond the first two are ignored by
/// [`AxisRule::HorizontalMax`].
pub fn combine_axes(s_v_m2s3: &[f64], rule: AxisRule) -> Result<f64, ParamsError> {
    if let Some((axis, &s)) = s_v_m2s3.iter().enumerate().find(|(_, s)| !(s.is_finite() && **s > 0.0)) {
        return Err(ParamsError::BadSv { axis, s_v_m2s3: s });
    }
    if s_v_m2s3.is_empty() {
        return Err(ParamsError::BadSv {
            axis: 0,
            s_v_m2s3: f64::NAN,
        });
    }
    let max = |v: &[f64]| v.iter().copied().fold(f64::MIN, f64::max);
    Ok(match rule {
        AxisRule::Max => max(s_v_m2s3),
        AxisRule::Mean => s_v_m2s3.iter().sum::<f64>() / s_v_m2s3.len() as f64,
        AxisRule::HorizontalMax => max(&s_v_m2s3[..s_v_m2s3.len().min(2)]),
    })
}

/// The EKF parameter for per-axis S_v (m²/s³): √(S_v / dt), clamped to [0.01, 1.0].
pub fn ekf_param(config: &EkfConfig, s_v_m2s3: &[f64]) -> Result<EkfParam, ParamsError> {
    config.check()?;
    let s_v = combine_axes(s_v_m2s3, config.axis_rule)?;
    let dt_s = config.prediction_dt_s();
    let unclamped = (s_v / dt_s).sqrt();
    let value = unclamped.clamp(PARAM_MIN_MPS2, PARAM_MAX_MPS2);
    Ok(EkfParam {
        name: config.param_name(),
        value,
        unclamped,
        clamped: value != unclamped,
        s_v_m2s3: s_v,
        dt_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Regression: the ArduPilot prediction interval was `max(1/rate, 0.012 s)`, i.e. 12 ms at the
    /// default 400 Hz, where EKF3 really predicts every 5 frames = 12.5 ms (4 % too small a dt,
    /// 2 % too large an EK3_ACC_P_NSE). The expected intervals are the frame counts worked out by
    /// hand from `readIMUData`'s `n · frame ≥ 0.012 − frame / 2`.
    #[test]
    fn ardupilot_dt_is_whole_imu_frames_not_0_012() {
        for (rate_hz, frames, dt_s) in [
            (400.0, 5, 0.0125),
            (300.0, 4, 4.0 / 300.0),
            (50.0, 1, 0.02),
            (1000.0, 12, 0.012),
            (250.0, 3, 0.012),
            (200.0, 2, 0.01),
            (20.0, 1, 0.05),
            // exact tie 0.012 · 375 = 4.5: the core's `>=` stops at 4 frames
            (375.0, 4, 4.0 / 375.0),
        ] {
            assert_eq!(ardupilot_frames_per_prediction(rate_hz), frames, "{rate_hz} Hz");
            assert!(
                (ardupilot_prediction_dt_s(rate_hz) - dt_s).abs() < 1e-15,
                "{rate_hz} Hz"
            );
        }
        let c = EkfConfig::defaults_for(Autopilot::Ardupilot);
        assert_eq!(c.prediction_dt_s(), 0.0125);
    }

    #[test]
    fn ardupilot_default_0_35_stands_for_1_53e_3_at_400_hz() {
        let c = EkfConfig::defaults_for(Autopilot::Ardupilot);
        // 0.35² · 0.0125 s
        let s_v = 0.35 * 0.35 * 0.0125;
        assert!((c.default_s_v_m2s3() - s_v).abs() < 1e-15);
        let p = ekf_param(&c, &[s_v, 1.0e-3, 1.2e-3]).unwrap();
        assert!((p.value - 0.35).abs() < 1e-12, "{p:?}");
        assert!(!p.clamped);
        assert_eq!(p.name, "EK3_ACC_P_NSE");
    }

    #[test]
    fn px4_uses_predict_interval() {
        let c = EkfConfig {
            ekf2_predict_us: Some(5000),
            ..EkfConfig::defaults_for(Autopilot::Px4)
        };
        let p = ekf_param(&c, &[0.35 * 0.35 * 0.005; 3]).unwrap();
        assert!((p.value - 0.35).abs() < 1e-12 && p.name == "EKF2_ACC_NOISE");
    }

    #[test]
    fn mismatched_key_is_refused() {
        let c = EkfConfig {
            sched_loop_rate_hz: Some(400.0),
            ..EkfConfig::defaults_for(Autopilot::Px4)
        };
        assert!(matches!(
            c.check(),
            Err(ParamsError::BadConfig {
                key: "sched_loop_rate_hz",
                ..
            })
        ));
    }
}
