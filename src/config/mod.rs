//! Scenario files (TOML): the model the estimators assume, the feedback noise, and for
//! simulation the truth.
//!
//! Unknown keys are refused, and every error names the file and the key. Arrays hold one value
//! per axis, in the order of `model.axes`; units are in the key names.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::model::BiasModel;
use crate::params::{Autopilot, EkfConfig};

pub use crate::ingest::config::IngestConfig;

/// The embedded scenario for ArduPilot telemetry (`config/ardupilot.toml`).
pub const ARDUPILOT_TOML: &str = include_str!("../../config/ardupilot.toml");
/// The embedded scenario for PX4 telemetry (`config/px4.toml`).
pub const PX4_TOML: &str = include_str!("../../config/px4.toml");

/// Why a scenario file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML for a scenario (unknown key, wrong type, missing key).
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message, which names the key and the line.
        message: String,
    },
    /// The values are inconsistent or out of range.
    #[error("config {path}: `{key}` {problem}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The offending key.
        key: String,
        /// What is wrong with it and what to do.
        problem: String,
    },
}

/// A whole scenario file.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// The model every estimator assumes.
    pub model: ModelConfig,
    /// Feedback noise (simulation and CSV input; real-vehicle sources may override it).
    #[serde(default)]
    pub feedback: FeedbackConfig,
    /// The truth, used only to simulate; no estimator reads it.
    pub truth: Option<TruthConfig>,
    /// How `simulate` moves the vehicle.
    #[serde(default)]
    pub trajectory: TrajectoryConfig,
    /// How `replay` turns MAVLink data into epochs (sources, gaps, latency, fallback noise).
    #[serde(default)]
    pub ingest: IngestConfig,
    /// The autopilot EKF the estimate is converted for (`replay`'s `params`); absent: none.
    pub ekf: Option<EkfConfig>,
}

/// The estimator's model: axes, feedback period, bias model, initial guess.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Names of the estimated axes ("x", "y", "z"), 1 to 3 of them.
    pub axes: Vec<String>,
    /// Feedback period T (s) of simulated and CSV data.
    pub dt_s: Option<f64>,
    /// Bias correlation time τ per axis (s).
    pub bias_tau_s: Vec<f64>,
    /// Bias driving-noise variance per feedback step Q_b (m²/s⁴), as the paper states it;
    /// give this or `bias_sigma_ss_mps2`.
    pub bias_q_m2s4: Option<Vec<f64>>,
    /// Bias steady-state standard deviation σ_ss (m/s²); give this or `bias_q_m2s4`.
    pub bias_sigma_ss_mps2: Option<Vec<f64>>,
    /// Initial Ŝ_v per axis (m²/s³), used until the data give a positive estimate.
    pub initial_s_v_m2s3: Vec<f64>,
    /// Prior standard deviation of an axis's position when the first epoch does not measure it (m).
    #[serde(default = "default_prior_pos_std_m")]
    pub prior_pos_std_m: f64,
    /// Prior standard deviation of an axis's velocity when the first epoch does not measure it (m/s).
    #[serde(default = "default_prior_vel_std_mps")]
    pub prior_vel_std_mps: f64,
}

fn default_prior_pos_std_m() -> f64 {
    100.0
}

fn default_prior_vel_std_mps() -> f64 {
    10.0
}

/// Measurement-noise variances of the feedback, per axis.
#[derive(Debug, Clone, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct FeedbackConfig {
    /// Position noise variance per axis (m²); absent means no position feedback.
    pub pos_var_m2: Option<Vec<f64>>,
    /// Velocity noise variance per axis (m²/s²); absent means no velocity feedback.
    pub vel_var_m2s2: Option<Vec<f64>>,
}

/// The simulated truth.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TruthConfig {
    /// True accelerometer white-noise PSD per axis (m²/s³).
    pub s_v_m2s3: Vec<f64>,
}

/// The simulated manoeuvre: a sum of sinusoidal accelerations per axis.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryConfig {
    /// Acceleration amplitude of each sinusoid (m/s²).
    pub accel_amplitude_mps2: f64,
    /// Periods of the sinusoids (s).
    pub periods_s: Vec<f64>,
}

impl Default for TrajectoryConfig {
    fn default() -> Self {
        Self {
            accel_amplitude_mps2: 0.2,
            periods_s: vec![60.0, 17.0, 7.0],
        }
    }
}

/// A scenario checked for consistency, with the per-axis values as fixed-size arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct Checked<const A: usize> {
    /// Axis names.
    pub axes: [String; A],
    /// Feedback period (s), when the file gives one.
    pub dt_s: Option<f64>,
    /// Bias model per axis.
    pub bias: [BiasModel; A],
    /// Initial Ŝ_v per axis (m²/s³).
    pub initial_s_v_m2s3: [f64; A],
    /// Prior std of unmeasured position and velocity (m, m/s).
    pub prior_pos_std_m: f64,
    /// See [`ModelConfig::prior_vel_std_mps`].
    pub prior_vel_std_mps: f64,
    /// Position noise variance per axis (m²), if positions are fed back.
    pub pos_var_m2: Option<[f64; A]>,
    /// Velocity noise variance per axis (m²/s²), if velocities are fed back.
    pub vel_var_m2s2: Option<[f64; A]>,
    /// True S_v per axis (m²/s³), if the file has a truth section.
    pub truth_s_v_m2s3: Option<[f64; A]>,
    /// The simulated manoeuvre.
    pub trajectory: TrajectoryConfig,
}

impl Scenario {
    /// Reads and parses `path`.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.into(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses `text`; `path` is only used in messages.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.into(),
            message: e.to_string(),
        })
    }

    /// The scenario compiled into the binary for `autopilot`'s telemetry.
    pub fn embedded(autopilot: Autopilot) -> Self {
        let (text, name) = match autopilot {
            Autopilot::Ardupilot => (ARDUPILOT_TOML, "config/ardupilot.toml"),
            Autopilot::Px4 => (PX4_TOML, "config/px4.toml"),
        };
        Self::parse(text, Path::new(name)).expect("the embedded configurations parse (tested)")
    }

    /// Number of axes the file describes.
    pub fn axis_count(&self) -> usize {
        self.model.axes.len()
    }

    /// Checks every section's values and fixes the axis count at `A`: the one validation every
    /// command runs, so none can forget a section.
    pub fn check<const A: usize>(&self, path: &Path) -> Result<Checked<A>, ConfigError> {
        let invalid = |key: &str, problem: String| ConfigError::Invalid {
            path: path.into(),
            key: key.into(),
            problem,
        };
        let per_axis = |key: &str, v: &[f64]| -> Result<[f64; A], ConfigError> {
            let arr: [f64; A] = v.try_into().map_err(|_| {
                invalid(
                    key,
                    format!(
                        "has {} values but `model.axes` names {A} axes; give one per axis",
                        v.len()
                    ),
                )
            })?;
            if let Some(bad) = arr.iter().find(|x| !x.is_finite() || **x <= 0.0) {
                return Err(invalid(
                    key,
                    format!("holds {bad}, but every value must be positive and finite"),
                ));
            }
            Ok(arr)
        };
        let m = &self.model;
        if m.axes.len() != A {
            return Err(invalid(
                "model.axes",
                format!("names {} axes; this command needs {A}", m.axes.len()),
            ));
        }
        let axes: [String; A] = m.axes.clone().try_into().expect("length checked");
        if let Some(dt) = m.dt_s
            && !(dt.is_finite() && dt > 0.0)
        {
            return Err(invalid(
                "model.dt_s",
                format!("is {dt}; the feedback period must be positive"),
            ));
        }
        let tau = per_axis("model.bias_tau_s", &m.bias_tau_s)?;
        let bias = match (&m.bias_q_m2s4, &m.bias_sigma_ss_mps2) {
            (Some(q), None) => {
                let q = per_axis("model.bias_q_m2s4", q)?;
                let dt = m.dt_s.ok_or_else(|| {
                    invalid(
                        "model.bias_q_m2s4",
                        "is a per-step variance, so `model.dt_s` must be given too".into(),
                    )
                })?;
                std::array::from_fn(|j| BiasModel::from_step_variance(tau[j], q[j], dt))
            }
            (None, Some(s)) => {
                let s = per_axis("model.bias_sigma_ss_mps2", s)?;
                std::array::from_fn(|j| BiasModel {
                    tau_s: tau[j],
                    sigma_ss_mps2: s[j],
                })
            }
            _ => {
                return Err(invalid(
                    "model.bias_q_m2s4",
                    "and `model.bias_sigma_ss_mps2`: give exactly one of the two".into(),
                ));
            }
        };
        let initial = per_axis("model.initial_s_v_m2s3", &m.initial_s_v_m2s3)?;
        for (key, v) in [
            ("model.prior_pos_std_m", m.prior_pos_std_m),
            ("model.prior_vel_std_mps", m.prior_vel_std_mps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(key, format!("is {v}; it must be positive")));
            }
        }
        let pos = self
            .feedback
            .pos_var_m2
            .as_deref()
            .map(|v| per_axis("feedback.pos_var_m2", v))
            .transpose()?;
        let vel = self
            .feedback
            .vel_var_m2s2
            .as_deref()
            .map(|v| per_axis("feedback.vel_var_m2s2", v))
            .transpose()?;
        let truth = self
            .truth
            .as_ref()
            .map(|t| per_axis("truth.s_v_m2s3", &t.s_v_m2s3))
            .transpose()?;
        self.ingest.check().map_err(|e| ConfigError::Invalid {
            path: path.into(),
            key: e.key,
            problem: e.problem,
        })?;
        if let Some(ekf) = &self.ekf {
            ekf.check().map_err(|e| match e {
                crate::params::ParamsError::BadConfig { key, problem } => invalid(&format!("ekf.{key}"), problem),
                other => invalid("ekf", other.to_string()),
            })?;
        }
        Ok(Checked {
            axes,
            dt_s: m.dt_s,
            bias,
            initial_s_v_m2s3: initial,
            prior_pos_std_m: m.prior_pos_std_m,
            prior_vel_std_mps: m.prior_vel_std_mps,
            pos_var_m2: pos,
            vel_var_m2s2: vel,
            truth_s_v_m2s3: truth,
            trajectory: self.trajectory.clone(),
        })
    }
}

impl<const A: usize> Checked<A> {
    /// The feedback period, or an error naming the key when the file has none.
    pub fn require_dt_s(&self, path: &Path) -> Result<f64, ConfigError> {
        self.dt_s.ok_or_else(|| ConfigError::Invalid {
            path: path.into(),
            key: "model.dt_s".into(),
            problem: "is missing; simulated and CSV data need the feedback period".into(),
        })
    }

    /// The true S_v, or an error naming the key when the file has no truth.
    pub fn require_truth(&self, path: &Path) -> Result<[f64; A], ConfigError> {
        self.truth_s_v_m2s3.ok_or_else(|| ConfigError::Invalid {
            path: path.into(),
            key: "truth.s_v_m2s3".into(),
            problem: "is missing; simulation needs the true PSD".into(),
        })
    }

    /// The estimator set-up: initial Ŝ_v and the prior of unmeasured states.
    pub fn setup<const N: usize>(&self) -> crate::estimators::Setup<N, A> {
        use crate::model::{BIAS, POS, STATES_PER_AXIS, VEL};
        let mut prior_std = nalgebra::SVector::<f64, N>::zeros();
        for j in 0..A {
            let o = STATES_PER_AXIS * j;
            prior_std[o + POS] = self.prior_pos_std_m;
            prior_std[o + VEL] = self.prior_vel_std_mps;
            prior_std[o + BIAS] = self.bias[j].sigma_ss_mps2;
        }
        crate::estimators::Setup {
            initial_s_v_m2s3: self.initial_s_v_m2s3,
            prior_std,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SEED: &str = include_str!("../../config/seed.toml");

    #[test]
    fn seed_config_holds_the_published_parameters() {
        let s = Scenario::parse(SEED, Path::new("seed.toml")).unwrap();
        let c = s.check::<2>(Path::new("seed.toml")).unwrap();
        assert_eq!(c.dt_s, Some(0.1));
        assert_eq!(c.truth_s_v_m2s3, Some([1e-6, 1e-6]));
        assert_eq!(c.initial_s_v_m2s3, [2e-6, 2e-6]);
        assert_eq!(c.pos_var_m2, Some([1e-8, 1e-8]));
        assert_eq!(c.vel_var_m2s2, Some([1e-6, 1e-6]));
        assert!((c.bias[0].step_variance_m2s4(0.1) - 5.55e-11).abs() < 1e-20);
    }

    #[test]
    fn embedded_configurations_are_valid_three_axis_scenarios_for_their_autopilot() {
        for ap in [Autopilot::Ardupilot, Autopilot::Px4] {
            let s = Scenario::embedded(ap);
            s.check::<3>(Path::new("embedded")).unwrap();
            assert_eq!(s.ekf.as_ref().map(|e| e.autopilot), Some(ap));
        }
    }

    #[test]
    fn check_covers_the_ekf_section() {
        let text = ARDUPILOT_TOML.replace(
            "autopilot = \"ardupilot\"",
            "autopilot = \"ardupilot\"\nekf2_predict_us = 10000",
        );
        let err = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap()
            .check::<3>(Path::new("x.toml"))
            .unwrap_err();
        assert!(
            matches!(&err, ConfigError::Invalid { key, .. } if key == "ekf.ekf2_predict_us"),
            "{err}"
        );
    }

    #[test]
    fn unknown_key_is_refused_with_its_name() {
        let text = SEED.replace("dt_s = 0.1", "dt_s = 0.1\nsample_rate = 10");
        let err = Scenario::parse(&text, Path::new("x.toml")).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, ConfigError::Parse { .. }));
        assert!(msg.contains("x.toml") && msg.contains("sample_rate"), "{msg}");
    }

    #[test]
    fn wrong_axis_count_names_the_key() {
        let text = SEED.replace("initial_s_v_m2s3 = [2e-6, 2e-6]", "initial_s_v_m2s3 = [2e-6]");
        let err = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap()
            .check::<2>(Path::new("x.toml"))
            .unwrap_err();
        assert!(
            matches!(&err, ConfigError::Invalid { key, .. } if key == "model.initial_s_v_m2s3"),
            "{err}"
        );
    }

    #[test]
    fn negative_variance_is_refused() {
        let text = SEED.replace("pos_var_m2 = [1e-8, 1e-8]", "pos_var_m2 = [1e-8, -1e-8]");
        let err = Scenario::parse(&text, Path::new("x.toml"))
            .unwrap()
            .check::<2>(Path::new("x.toml"))
            .unwrap_err();
        assert!(
            matches!(&err, ConfigError::Invalid { key, .. } if key == "feedback.pos_var_m2"),
            "{err}"
        );
    }
}
