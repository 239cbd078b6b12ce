//! The verdict: does every check pass, and if not, what failed and what to look at. A
//! recommendation exists only when the verdict is `ok`.
//!
//! **Every check is accounted for.** [`judge`] builds one [`Check`] for every [`CheckName`], in
//! the order of [`CheckName::ALL`], through an exhaustive `match`: a check that could not be
//! computed is `not_run` with why, and refuses when its inputs exist (a check that vanished
//! once let a value 4× too high through). It does not refuse only where its input is absent by
//! construction (no EKF configured, a fixed latency, a method without a feedback model, a test
//! that feeds no IMU stream), and it says so.
//!
//! **The decision is on the parameter.** The EKF takes one value, √(S/dt), with S the per-axis
//! S_v combined by the [`AxisRule`] (the largest by default); the
//! [`CheckName::ParameterUncertainty`] check tests that value's relative standard error
//! ([`crate::params::uncertainty`]), so an axis that cannot set it does not block, while an
//! axis that might (even at a small chance) widens its interval by that chance.
//!
//! Per axis the estimate is reported honestly: "no estimate" when the estimator never left its
//! initial value or has no finite standard error; above
//! [`super::DiagnosticsConfig::log_interval_above`] relative standard error, a multiplicative
//! 68 % interval [Ŝ e^(−σ_ln), Ŝ e^(+σ_ln)] with σ_ln = σ/Ŝ (the delta method's standard error
//! of ln Ŝ), because a symmetric linear σ at low information misleads: a static vehicle gave
//! estimates 0.06–0.5× the truth with a "1σ" that put the truth 2–10 σ away, while in log space
//! they were within 2σ.

use serde::Serialize;

use super::clock::ClockCheck;
use super::{Component, Diagnostics, DiagnosticsConfig};
use crate::estimators::SvEstimate;
use crate::params::uncertainty::{CombinedSv, combined_s_v};
use crate::params::{AxisRule, EkfParam};

/// Body-axis names in report order.
pub const AXES: [&str; 3] = ["x", "y", "z"];

/// Fewest epochs tested after the burn-in: the whiteness test then has 4 lags (5 innovations
/// per lag, [`super::whiteness::SAMPLES_PER_LAG`]) and the NIS 20 samples per component.
pub const MIN_TESTED_EPOCHS: u64 = 20;

/// What the report says about one body axis.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AxisReport {
    /// "x", "y" or "z" (body frame).
    pub axis: &'static str,
    /// False when the estimator produced no estimate on this axis.
    pub estimated: bool,
    /// Ŝ_v (m²/s³), when estimated.
    pub s_v_m2s3: Option<f64>,
    /// Its standard error (m²/s³), when finite.
    pub std_m2s3: Option<f64>,
    /// σ/Ŝ.
    pub relative_std: Option<f64>,
    /// The multiplicative 68 % interval (m²/s³), when the relative σ is large.
    pub s_v_interval: Option<[f64; 2]>,
    /// The probability that this axis sets the EKF parameter (under the axis rule), when every
    /// axis the rule uses has an estimate.
    pub p_sets_parameter: Option<f64>,
    /// Why there is no estimate, when there is none.
    pub note: Option<String>,
}

/// Every check the verdict consults.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CheckName {
    /// Every axis the axis rule can take the parameter from has an estimate.
    AxisEstimates,
    /// The parameter's relative standard error is within the bound.
    ParameterUncertainty,
    /// The parameter lies inside the autopilot's range without clamping.
    ParameterRange,
    /// The estimator converged and enough epochs were tested after it did.
    Convergence,
    /// Normalised innovation squared per feedback component.
    Nis,
    /// Whiteness (Ljung–Box) of the innovations per feedback component.
    Whiteness,
    /// NIS on the held-out end of the record with S_v frozen.
    HeldOut,
    /// Ŝ_v against the accelerometer's own high-band noise floor.
    NoiseFloor,
    /// The IMU's sample rate against its low-pass filter (aliasing).
    ImuSampling,
    /// The IMU's clock against the feedback clock.
    Clock,
    /// The feedback is not the autopilot's own filter output.
    IndependentFeedback,
    /// The estimated latency is not stuck at the end of its search range.
    LatencyRange,
    /// The latency estimate settled early enough for the diagnostics to test its chain.
    LatencySettled,
    /// `mlx`'s feedback noise factors are not at the limit of their range.
    NoiseFactors,
}

impl CheckName {
    /// Every check, in the order the verdict lists them.
    pub const ALL: [CheckName; 14] = [
        CheckName::AxisEstimates,
        CheckName::ParameterUncertainty,
        CheckName::ParameterRange,
        CheckName::Convergence,
        CheckName::Nis,
        CheckName::Whiteness,
        CheckName::HeldOut,
        CheckName::NoiseFloor,
        CheckName::ImuSampling,
        CheckName::Clock,
        CheckName::IndependentFeedback,
        CheckName::LatencyRange,
        CheckName::LatencySettled,
        CheckName::NoiseFactors,
    ];

    /// True for the checks whose failure means the estimate is wrong (the model does not fit
    /// the data, or the data are not what they claim), not merely uncertain, out of range or not
    /// yet settled. Pooling flights drops a flight that fails one of these.
    pub fn is_model_test(self) -> bool {
        match self {
            CheckName::Nis
            | CheckName::Whiteness
            | CheckName::HeldOut
            | CheckName::NoiseFloor
            | CheckName::ImuSampling
            | CheckName::Clock
            | CheckName::IndependentFeedback
            | CheckName::NoiseFactors => true,
            CheckName::AxisEstimates
            | CheckName::ParameterUncertainty
            | CheckName::ParameterRange
            | CheckName::Convergence
            | CheckName::LatencyRange
            | CheckName::LatencySettled => false,
        }
    }

    /// The JSON name ("axis_estimates", ...).
    pub fn as_str(self) -> &'static str {
        match self {
            CheckName::AxisEstimates => "axis_estimates",
            CheckName::ParameterUncertainty => "parameter_uncertainty",
            CheckName::ParameterRange => "parameter_range",
            CheckName::Convergence => "convergence",
            CheckName::Nis => "nis",
            CheckName::Whiteness => "whiteness",
            CheckName::HeldOut => "held_out",
            CheckName::NoiseFloor => "noise_floor",
            CheckName::ImuSampling => "imu_sampling",
            CheckName::Clock => "clock",
            CheckName::IndependentFeedback => "independent_feedback",
            CheckName::LatencyRange => "latency_range",
            CheckName::LatencySettled => "latency_settled",
            CheckName::NoiseFactors => "noise_factors",
        }
    }
}

/// What became of one check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CheckState {
    /// Computed, and the data pass.
    Passed,
    /// Computed, and the data fail: refuses.
    Failed,
    /// Not computed (`detail` says why); refuses unless its input is absent by construction.
    NotRun,
}

/// One check of the verdict.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Check {
    /// Which.
    pub name: CheckName,
    /// Passed, failed or not run.
    pub state: CheckState,
    /// True when this check stops a recommendation.
    pub refuses: bool,
    /// The numbers, or why it was not run.
    pub detail: String,
    /// The sentence a refusal gives (failed, or not run with `refuses`).
    pub reason: Option<String>,
}

impl Check {
    /// A check that passed with `detail`.
    pub fn passed(name: CheckName, detail: impl Into<String>) -> Self {
        Self {
            name,
            state: CheckState::Passed,
            refuses: false,
            detail: detail.into(),
            reason: None,
        }
    }

    /// A check that failed with `detail`, refusing with `reason`.
    pub fn failed(name: CheckName, detail: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            name,
            state: CheckState::Failed,
            refuses: true,
            detail: detail.into(),
            reason: Some(reason.into()),
        }
    }

    /// A check whose inputs exist but that could not be computed: refuses, saying `why`.
    pub fn not_computed(name: CheckName, why: impl Into<String>) -> Self {
        let why = why.into();
        Self {
            name,
            state: CheckState::NotRun,
            refuses: true,
            reason: Some(format!("the {} check could not be computed: {why}", name.as_str())),
            detail: why,
        }
    }

    /// A check whose input is absent by construction (`why`): not run, not refusing.
    pub fn not_applicable(name: CheckName, why: impl Into<String>) -> Self {
        Self {
            name,
            state: CheckState::NotRun,
            refuses: false,
            detail: why.into(),
            reason: None,
        }
    }

    /// Not run because `cause` refused first (its reason covers this one).
    fn blocked(name: CheckName, cause: CheckName) -> Self {
        Self {
            name,
            state: CheckState::NotRun,
            refuses: true,
            detail: format!("not run: waits for the {} check", cause.as_str()),
            reason: None,
        }
    }

    /// `passed` or `failed` by `pass`.
    fn pass_or_fail(name: CheckName, pass: bool, detail: String, reasons: Vec<String>) -> Self {
        if pass {
            Self::passed(name, detail)
        } else {
            Self::failed(name, detail, reasons.join("; "))
        }
    }
}

/// The checks only the pipeline that ran the stream can compute (latency search, feedback
/// source, `mlx`'s feedback model), computed there and handed to [`judge`].
#[derive(Debug, Clone, PartialEq)]
pub struct StreamChecks {
    /// [`CheckName::IndependentFeedback`].
    pub independent_feedback: Check,
    /// [`CheckName::LatencyRange`].
    pub latency_range: Check,
    /// [`CheckName::LatencySettled`].
    pub latency_settled: Check,
    /// [`CheckName::NoiseFactors`].
    pub noise_factors: Check,
}

impl StreamChecks {
    /// For a fit judged without a pipeline (a test feeding epochs to an estimator directly):
    /// every stream check not applicable, saying so.
    pub fn without_pipeline() -> Self {
        let na = |name| Check::not_applicable(name, "no pipeline: the epochs were given directly");
        Self {
            independent_feedback: na(CheckName::IndependentFeedback),
            latency_range: na(CheckName::LatencyRange),
            latency_settled: na(CheckName::LatencySettled),
            noise_factors: na(CheckName::NoiseFactors),
        }
    }
}

/// Everything [`judge`] decides on.
#[derive(Debug, Clone)]
pub struct JudgeInput<'a> {
    /// The estimate per body axis, when there is one.
    pub estimates: Option<&'a [SvEstimate; 3]>,
    /// The estimator's initial S_v (an axis still there never moved).
    pub initial_s_v_m2s3: &'a [f64; 3],
    /// The EKF parameter the estimate converts to, when an EKF is configured.
    pub param: Option<&'a EkfParam>,
    /// How the axes become the parameter.
    pub axis_rule: AxisRule,
    /// The diagnostics measured.
    pub diagnostics: Diagnostics,
    /// Whether the stream fed the diagnostics an IMU stream (the noise floor, IMU-sampling and
    /// clock checks need one).
    pub imu_stream_given: bool,
    /// The checks of the pipeline.
    pub stream: StreamChecks,
}

/// The verdict on one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    /// True when no check refuses: only then is there a recommendation.
    pub ok: bool,
    /// One sentence per refusing check: what failed and what to look at.
    pub reasons: Vec<String>,
    /// Things worth knowing that do not refuse the estimate (the EKF's balance).
    pub warnings: Vec<String>,
    /// Every check, in the order of [`CheckName::ALL`].
    pub checks: Vec<Check>,
    /// The distribution of the combined S_v the parameter is taken from, when every axis the
    /// rule uses has an estimate.
    pub combined: Option<CombinedSv>,
    /// Per body axis.
    pub axes: Vec<AxisReport>,
    /// Everything measured.
    pub diagnostics: Diagnostics,
}

impl Verdict {
    /// The check named `name` (always present).
    pub fn check(&self, name: CheckName) -> &Check {
        self.checks
            .iter()
            .find(|c| c.name == name)
            .expect("judge builds every check")
    }
}

/// The axis reports for `estimates`, given the estimator's `initial_s_v_m2s3`.
pub fn axis_reports(
    estimates: Option<&[SvEstimate; 3]>,
    initial_s_v_m2s3: &[f64; 3],
    config: &DiagnosticsConfig,
) -> Vec<AxisReport> {
    (0..3)
        .map(|a| {
            let axis = AXES[a];
            let Some(e) = estimates.map(|e| e[a]) else {
                return AxisReport::no_estimate(axis, "no epoch reached the estimator".into());
            };
            let never_moved = e.s_v_m2s3 == initial_s_v_m2s3[a];
            let finite = e.s_v_m2s3.is_finite() && e.s_v_m2s3 > 0.0 && e.std_m2s3.is_finite();
            if never_moved || !finite {
                let note = if never_moved {
                    format!(
                        "the estimator never left its initial value {:.3e} m²/s³",
                        initial_s_v_m2s3[a]
                    )
                } else {
                    "the estimator has no finite standard error on this axis".to_string()
                };
                return AxisReport::no_estimate(axis, note);
            }
            let rel = e.std_m2s3 / e.s_v_m2s3;
            AxisReport {
                axis,
                estimated: true,
                s_v_m2s3: Some(e.s_v_m2s3),
                std_m2s3: Some(e.std_m2s3),
                relative_std: Some(rel),
                s_v_interval: (rel > config.log_interval_above)
                    .then(|| [e.s_v_m2s3 * (-rel).exp(), e.s_v_m2s3 * rel.exp()]),
                p_sets_parameter: None,
                note: None,
            }
        })
        .collect()
}

impl AxisReport {
    /// An axis without an estimate, and why.
    fn no_estimate(axis: &'static str, note: String) -> Self {
        Self {
            axis,
            estimated: false,
            s_v_m2s3: None,
            std_m2s3: None,
            relative_std: None,
            s_v_interval: None,
            p_sets_parameter: None,
            note: Some(note),
        }
    }
}

/// Whether `rule` can take the parameter from axis `a`.
fn rule_uses(rule: AxisRule, a: usize) -> bool {
    !(rule == AxisRule::HorizontalMax && a >= 2)
}

/// The verdict on `input` with the limits of `config`: every check of [`CheckName::ALL`].
pub fn judge(input: JudgeInput<'_>, config: &DiagnosticsConfig) -> Verdict {
    let mut axes = axis_reports(input.estimates, input.initial_s_v_m2s3, config);
    let rule = input.axis_rule;
    // The combined S_v's distribution from the axes the rule uses (an axis without an estimate
    // enters as NaN and makes it unavailable when the rule uses it).
    let s_v: Vec<f64> = axes.iter().map(|a| a.s_v_m2s3.unwrap_or(f64::NAN)).collect();
    let sd: Vec<f64> = axes.iter().map(|a| a.std_m2s3.unwrap_or(f64::NAN)).collect();
    let combined = combined_s_v(&s_v, &sd, rule).ok();
    if let Some(c) = &combined {
        for (a, p) in axes.iter_mut().zip(&c.p_sets) {
            a.p_sets_parameter = Some(*p);
        }
    }
    let d = &input.diagnostics;
    let converged = convergence(d);
    let fit_blocked = (converged.state != CheckState::Passed).then_some(CheckName::Convergence);
    let mut checks = Vec::with_capacity(CheckName::ALL.len());
    let mut stream = Some(input.stream);
    for name in CheckName::ALL {
        let check = match name {
            CheckName::AxisEstimates => axis_estimates(&axes, rule),
            CheckName::ParameterUncertainty => parameter_uncertainty(combined.as_ref(), input.param, config),
            CheckName::ParameterRange => parameter_range(input.param, input.estimates.is_some()),
            CheckName::Convergence => converged.clone(),
            CheckName::Nis => match fit_blocked {
                Some(cause) => Check::blocked(name, cause),
                None => nis(d),
            },
            CheckName::Whiteness => match fit_blocked {
                Some(cause) => Check::blocked(name, cause),
                None => whiteness(d),
            },
            CheckName::HeldOut => match fit_blocked {
                Some(cause) => Check::blocked(name, cause),
                None => held_out(d),
            },
            CheckName::NoiseFloor => noise_floor(d, &axes, input.imu_stream_given, config),
            CheckName::ImuSampling => imu_sampling(d, input.imu_stream_given),
            CheckName::Clock => clock(d, input.imu_stream_given),
            CheckName::IndependentFeedback => stream.as_ref().map(|s| s.independent_feedback.clone()).unwrap(),
            CheckName::LatencyRange => stream.as_ref().map(|s| s.latency_range.clone()).unwrap(),
            CheckName::LatencySettled => stream.as_ref().map(|s| s.latency_settled.clone()).unwrap(),
            CheckName::NoiseFactors => stream.take().map(|s| s.noise_factors).unwrap(),
        };
        debug_assert_eq!(check.name, name, "a check built under another name");
        checks.push(check);
    }
    let mut reasons: Vec<String> = Vec::new();
    // Out of range is a finding about the vehicle, not a lack of data: it is said first.
    let range_first = checks
        .iter()
        .filter(|c| c.name == CheckName::ParameterRange)
        .chain(checks.iter().filter(|c| c.name != CheckName::ParameterRange));
    for r in range_first.filter(|c| c.refuses).filter_map(|c| c.reason.clone()) {
        if !reasons.contains(&r) {
            reasons.push(r);
        }
    }
    let warnings = d
        .ekf_balance
        .iter()
        .filter(|b| b.flagged)
        .map(|b| b.warning())
        .collect();
    Verdict {
        ok: !checks.iter().any(|c| c.refuses),
        reasons,
        warnings,
        checks,
        combined,
        axes,
        diagnostics: input.diagnostics,
    }
}

fn axis_estimates(axes: &[AxisReport], rule: AxisRule) -> Check {
    let name = CheckName::AxisEstimates;
    let missing: Vec<&AxisReport> = axes
        .iter()
        .enumerate()
        .filter(|(a, r)| !r.estimated && rule_uses(rule, *a))
        .map(|(_, r)| r)
        .collect();
    let estimated: Vec<&str> = axes.iter().filter(|a| a.estimated).map(|a| a.axis).collect();
    let detail = format!(
        "estimated: {}",
        if estimated.is_empty() {
            "none".to_string()
        } else {
            estimated.join(", ")
        }
    );
    let reasons = missing
        .iter()
        .map(|r| {
            format!(
                "no estimate on the {} axis: {}; the parameter could be set by it, so nothing bounds it",
                r.axis,
                r.note.as_deref().unwrap_or("-")
            )
        })
        .collect();
    Check::pass_or_fail(name, missing.is_empty(), detail, reasons)
}

fn parameter_uncertainty(combined: Option<&CombinedSv>, param: Option<&EkfParam>, config: &DiagnosticsConfig) -> Check {
    let name = CheckName::ParameterUncertainty;
    let Some(c) = combined else {
        return Check::blocked(name, CheckName::AxisEstimates);
    };
    let rel = c.param_rel_std();
    let sets: Vec<String> = c
        .p_sets
        .iter()
        .zip(AXES)
        .filter(|(p, _)| **p >= 0.001)
        .map(|(p, a)| format!("{a} {:.1} %", 100.0 * p))
        .collect();
    let interval = match param {
        Some(p) => {
            let [lo, hi] = c.param_interval_68_mps2(p.dt_s);
            format!("{} 68 % interval {lo:.3}–{hi:.3} m/s²", p.name)
        }
        None => {
            let [lo, hi] = c.interval_68_m2s3;
            format!("combined S_v 68 % interval {lo:.2e}–{hi:.2e} m²/s³")
        }
    };
    let detail = format!(
        "parameter ±{:.1} % at 1σ (limit ±{:.1} %), {interval}; set by {}",
        100.0 * rel,
        100.0 * config.max_param_rel_std,
        sets.join(", ")
    );
    let pass = rel.is_finite() && rel <= config.max_param_rel_std;
    // σ falls as 1/√(information), and information grows with flight time at the manoeuvring
    // seen: the flight needed is (σ / limit)² times what was flown.
    let more = if rel.is_finite() {
        format!(
            "about {:.1}× this flight's data in all, with the manoeuvring seen (σ falls as 1/√time)",
            (rel / config.max_param_rel_std).powi(2).max(1.0)
        )
    } else {
        "longer, with more manoeuvring".to_string()
    };
    let reason = format!(
        "the EKF parameter is too uncertain: ±{:.1} % at 1σ (limit ±{:.1} %), {interval}, set by {}; fly \
         {more}",
        100.0 * rel,
        100.0 * config.max_param_rel_std,
        sets.join(", ")
    );
    Check::pass_or_fail(name, pass, detail, vec![reason])
}

fn parameter_range(param: Option<&EkfParam>, estimated: bool) -> Check {
    let name = CheckName::ParameterRange;
    match param {
        Some(p) if p.clamped && p.unclamped > p.value => Check::failed(
            name,
            format!("{} = {:.3} m/s², clamped to {:.3}", p.name, p.unclamped, p.value),
            format!(
                "effective in-flight accelerometer noise {:.1}× what {} can express: the data need {:.3} m/s², \
                 its maximum is {:.3}, so the vehicle's vibration (or error the model does not know) exceeds what \
                 the EKF can be told, and nothing is written clamped; isolate the flight controller, balance the \
                 propellers, look for loose parts (the EKF integrates unfiltered delta velocities: notch filters \
                 and {} do not lower it)",
                p.unclamped / p.value,
                p.name,
                p.unclamped,
                p.value,
                if p.name == "EKF2_ACC_NOISE" {
                    "IMU_ACCEL_CUTOFF"
                } else {
                    "INS_ACCEL_FILTER"
                }
            ),
        ),
        Some(p) if p.clamped => Check::failed(
            name,
            format!("{} = {:.4} m/s², clamped to {:.3}", p.name, p.unclamped, p.value),
            format!(
                "{} would be {:.4} m/s², below its minimum {:.3}: the accelerometer is quieter than the EKF can be \
                 told; nothing is written clamped (check that the feedback is not the autopilot's own output)",
                p.name, p.unclamped, p.value
            ),
        ),
        Some(p) => Check::passed(name, format!("{} = {:.4} m/s² inside its range", p.name, p.value)),
        None if !estimated => Check::blocked(name, CheckName::AxisEstimates),
        None => Check::not_applicable(name, "no EKF configured: there is no parameter to convert to"),
    }
}

fn convergence(d: &Diagnostics) -> Check {
    let name = CheckName::Convergence;
    match d.burn_in_epochs {
        None => {
            let now = d
                .converging_rel_std
                .filter(|r| r.is_finite())
                .map_or("no finite σ yet".to_string(), |r| format!("±{:.0} %", 100.0 * r));
            Check::failed(
                name,
                format!("{} epochs, not converged ({now})", d.epochs),
                format!(
                    "too little data to test the fit: after {} epochs the estimator has not converged (the \
                     largest axis at {now}; the tests start at ±{:.0} %); fly longer or with more manoeuvring",
                    d.epochs,
                    100.0 * d.burn_in_rel_std
                ),
            )
        }
        Some(b) => {
            let tested = d.epochs.saturating_sub(b);
            let detail = format!("converged at epoch {b}, {tested} epochs tested");
            if tested >= MIN_TESTED_EPOCHS && !d.nis.is_empty() {
                Check::passed(name, detail)
            } else {
                Check::failed(
                    name,
                    detail,
                    format!(
                        "too little data to test the fit: the estimator converged at epoch {b} and only {tested} \
                         epochs followed (at least {MIN_TESTED_EPOCHS} are tested); fly longer"
                    ),
                )
            }
        }
    }
}

fn nis(d: &Diagnostics) -> Check {
    let name = CheckName::Nis;
    if d.nis.is_empty() {
        return Check::not_computed(name, "no innovation of a feedback component reached the test");
    }
    let detail = d
        .nis
        .iter()
        .map(|(c, r)| format!("{} {:.3} [{:.3}, {:.3}]", c.describe(), r.mean, r.lower, r.upper))
        .collect::<Vec<_>>()
        .join(", ");
    let reasons = d
        .nis
        .iter()
        .filter(|(_, r)| !r.pass)
        .map(|(c, r)| nis_reason(*c, r.mean, r.lower, r.upper, "", "innovations"))
        .collect::<Vec<_>>();
    Check::pass_or_fail(name, reasons.is_empty(), detail, reasons)
}

fn whiteness(d: &Diagnostics) -> Check {
    let name = CheckName::Whiteness;
    // Every component with tested innovations must have its whiteness computed.
    let missing: Vec<&str> = d
        .nis
        .keys()
        .filter(|c| !d.whiteness.contains_key(c))
        .map(|c| c.describe())
        .collect();
    if !missing.is_empty() {
        return Check::not_computed(
            name,
            format!(
                "too few innovations for the Ljung–Box test on {} (5 per lag needed)",
                missing.join(", ")
            ),
        );
    }
    let detail = d
        .whiteness
        .iter()
        .map(|(c, w)| format!("{} p {:.1e}", c.describe(), w.p_value))
        .collect::<Vec<_>>()
        .join(", ");
    let reasons = d
        .whiteness
        .iter()
        .filter(|(_, w)| !w.pass)
        .map(|(c, w)| {
            format!(
                "the {} innovations are not white: lag-1 autocorrelation {:+.2}, Ljung–Box p = {:.1e} \
                 (limit {:.1e}): the feedback error is correlated in time (GPS velocity error with a \
                 time constant), the feedback is late (latency), or the attitude is off; the white \
                 model then reads that error as accelerometer noise",
                c.describe(),
                w.autocorrelation.first().copied().unwrap_or(f64::NAN),
                w.p_value,
                w.alpha
            )
        })
        .collect::<Vec<_>>();
    Check::pass_or_fail(name, reasons.is_empty(), detail, reasons)
}

fn held_out(d: &Diagnostics) -> Check {
    let name = CheckName::HeldOut;
    let Some(h) = &d.held_out else {
        let first = d.burn_in_epochs.map_or(0, |b| 2 * b);
        return Check::not_computed(
            name,
            format!(
                "no held-out part yet: the first split is at epoch {first} and {} epochs were seen",
                d.epochs
            ),
        );
    };
    let detail = format!(
        "last {} epochs, S_v frozen at epoch {}: NIS {}",
        h.held_out_epochs,
        h.split_epoch,
        h.nis
            .values()
            .map(|r| format!("{:.2}", r.mean))
            .collect::<Vec<_>>()
            .join(" ")
    );
    let reasons = h
        .nis
        .iter()
        .filter(|(_, r)| !r.pass)
        .map(|(c, r)| {
            nis_reason(
                *c,
                r.mean,
                r.lower,
                r.upper,
                &format!(
                    " on the held-out last {} epochs with S_v frozen at epoch {}",
                    h.held_out_epochs, h.split_epoch
                ),
                "held-out innovations",
            )
        })
        .collect::<Vec<_>>();
    if h.nis.is_empty() {
        return Check::not_computed(name, "the held-out part has no innovations");
    }
    Check::pass_or_fail(name, reasons.is_empty(), detail, reasons)
}

fn noise_floor(d: &Diagnostics, axes: &[AxisReport], imu_stream_given: bool, config: &DiagnosticsConfig) -> Check {
    let name = CheckName::NoiseFloor;
    let (Some(fl), Some(ratio)) = (&d.noise_floor, d.floor_ratio) else {
        if !imu_stream_given {
            return Check::not_applicable(name, "no IMU stream was given to the diagnostics");
        }
        let why = match (&d.noise_floor, &d.imu_sampling) {
            (Some(_), _) => "there is no estimate to compare with the floor".to_string(),
            (None, Some(s)) => format!(
                "the IMU at {:.1} Hz gives no whole spectrum segment with bins above the feedback bandwidth \
                 (behind its {:.0} Hz filter)",
                s.rate_hz, s.cutoff_hz
            ),
            (None, None) => "too few IMU samples to measure the rate".to_string(),
        };
        return Check::not_computed(name, why);
    };
    let detail = format!(
        "floor {:.1}–{:.1} Hz: {:.2e} {:.2e} {:.2e} m²/s³; estimate/floor {:.1} {:.1} {:.1} (limit {:.0})",
        fl.band_hz[0],
        fl.band_hz[1],
        fl.s_v_floor_m2s3[0],
        fl.s_v_floor_m2s3[1],
        fl.s_v_floor_m2s3[2],
        ratio[0],
        ratio[1],
        ratio[2],
        config.max_floor_ratio
    );
    let reasons = ratio
        .iter()
        .enumerate()
        .filter(|(a, r)| **r > config.max_floor_ratio && axes[*a].estimated)
        .map(|(a, r)| {
            format!(
                "Ŝ_v on the {} axis is {r:.0}× the accelerometer's own high-band noise floor \
                 {:.2e} m²/s³ (limit {:.0}×): what the estimator fitted is not white sensor noise \
                 but slow error the model lacks (latency, correlated GPS error, optimistic \
                 receiver accuracy, attitude error)",
                AXES[a], fl.s_v_floor_m2s3[a], config.max_floor_ratio
            )
        })
        .collect::<Vec<_>>();
    Check::pass_or_fail(name, reasons.is_empty(), detail, reasons)
}

fn imu_sampling(d: &Diagnostics, imu_stream_given: bool) -> Check {
    let name = CheckName::ImuSampling;
    match &d.imu_sampling {
        Some(s) => Check::pass_or_fail(
            name,
            s.pass,
            format!(
                "IMU {:.1} Hz behind {:.0} Hz low-pass: variance factor {:.3} (limit {:.2})",
                s.rate_hz, s.cutoff_hz, s.variance_factor, s.max_variance_factor
            ),
            vec![s.reason()],
        ),
        None if !imu_stream_given => Check::not_applicable(name, "no IMU stream was given to the diagnostics"),
        None => Check::not_computed(name, "too few IMU samples to measure the IMU's rate"),
    }
}

fn clock(d: &Diagnostics, imu_stream_given: bool) -> Check {
    let name = CheckName::Clock;
    match &d.clock {
        Some(c) => Check::pass_or_fail(
            name,
            c.pass,
            format!(
                "IMU {:.2} Hz on feedback time, {:.2} Hz own ({:+.3} %)",
                c.imu_rate_on_feedback_clock_hz,
                c.imu_rate_own_clock_hz,
                100.0 * c.relative_drift
            ),
            vec![ClockCheck::reason(c)],
        ),
        None if !imu_stream_given => Check::not_applicable(name, "no IMU stream was given to the diagnostics"),
        None => Check::not_computed(
            name,
            format!(
                "fewer than {:.0} s of feedback with IMU samples",
                super::clock::MIN_SPAN_S
            ),
        ),
    }
}

/// The table a person reads: the diagnostics' headline, one line per check, then the reasons
/// and warnings.
impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = &self.diagnostics;
        let burn_in = match d.burn_in_epochs {
            Some(b) => format!(
                "tested from epoch {b}, when the largest axis reached ±{:.0} %",
                100.0 * d.burn_in_rel_std
            ),
            None => "not converged: untested".to_string(),
        };
        writeln!(
            f,
            "diagnostics: {} epochs ({burn_in}), {} tests at {:.1e} each (family {:.1} %)",
            d.epochs,
            d.tests,
            d.per_test_alpha,
            100.0 * d.family_alpha
        )?;
        for c in &self.checks {
            let state = match (c.state, c.refuses) {
                (CheckState::Passed, _) => "ok",
                (CheckState::Failed, _) => "FAIL",
                (CheckState::NotRun, true) => "NOT RUN",
                (CheckState::NotRun, false) => "n/a",
            };
            writeln!(f, "  {:<22} {state:<7} {}", c.name.as_str(), c.detail)?;
        }
        for b in &d.ekf_balance {
            let ekf = b
                .ekf_param
                .as_ref()
                .map_or("-".to_string(), |(n, v)| format!("{n} {v:.3}"));
            let measured = b.measured_std.map_or("-".to_string(), |m| format!("{m:.3}"));
            writeln!(
                f,
                "  {:<20} measured {measured}, assumed {:.3}, EKF {ekf}{}",
                b.group,
                b.assumed_std,
                if b.flagged { "  (> 2× apart)" } else { "" }
            )?;
        }
        if let Some(sel) = &d.selection {
            let excluded: Vec<String> = sel
                .excluded_feedback
                .iter()
                .map(|(k, v)| format!("{k:?} {v}"))
                .collect();
            writeln!(
                f,
                "  data: {} feedback samples kept; excluded: {}",
                sel.kept_feedback,
                if excluded.is_empty() {
                    "none".to_string()
                } else {
                    excluded.join(", ")
                }
            )?;
        }
        writeln!(f, "verdict: {}", if self.ok { "ok" } else { "refused" })?;
        for r in &self.reasons {
            writeln!(f, "  reason: {r}")?;
        }
        for w in &self.warnings {
            writeln!(f, "  warning: {w}")?;
        }
        Ok(())
    }
}

fn nis_reason(c: Component, mean: f64, lower: f64, upper: f64, where_: &str, what: &str) -> String {
    let look = if mean > upper {
        "the feedback noise is larger than assumed (receiver accuracy fields optimistic? \
         --pos-std/--vel-std too small?) or there is error the model lacks"
    } else {
        "the feedback noise is smaller than assumed (--pos-std/--vel-std too large?) or the \
         estimate is too high"
    };
    format!(
        "the {} {what} do not match their predicted variance{where_}: NIS {mean:.2}, expected \
         {lower:.2}–{upper:.2}: {look}",
        c.describe()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn empty_diagnostics(epochs: u64, burn_in: Option<u64>) -> Diagnostics {
        Diagnostics {
            epochs,
            burn_in_epochs: burn_in,
            burn_in_rel_std: 0.5,
            converging_rel_std: None,
            family_alpha: 0.01,
            tests: 0,
            per_test_alpha: 0.01,
            nis: BTreeMap::new(),
            whiteness: BTreeMap::new(),
            held_out: None,
            noise_floor: None,
            floor_ratio: None,
            imu_sampling: None,
            clock: None,
            ekf_balance: Vec::new(),
            selection: None,
        }
    }

    fn est(s: f64, std: f64) -> SvEstimate {
        SvEstimate {
            s_v_m2s3: s,
            std_m2s3: std,
        }
    }

    fn input<'a>(
        e: Option<&'a [SvEstimate; 3]>,
        initial: &'a [f64; 3],
        param: Option<&'a EkfParam>,
        d: Diagnostics,
        imu_stream_given: bool,
    ) -> JudgeInput<'a> {
        JudgeInput {
            estimates: e,
            initial_s_v_m2s3: initial,
            param,
            axis_rule: AxisRule::Max,
            diagnostics: d,
            imu_stream_given,
            stream: StreamChecks::without_pipeline(),
        }
    }

    #[test]
    fn an_axis_that_never_moved_or_has_no_sigma_is_no_estimate() {
        let cfg = DiagnosticsConfig::default();
        let e = [est(1e-3, 1e-4), est(5e-3, 1e-4), est(2e-3, f64::INFINITY)];
        let axes = axis_reports(Some(&e), &[1.5e-3, 5e-3, 1.5e-3], &cfg);
        assert!(axes[0].estimated && axes[0].s_v_interval.is_none());
        assert!(
            !axes[1].estimated && axes[1].s_v_m2s3.is_none() && axes[1].note.as_ref().unwrap().contains("never left")
        );
        assert!(!axes[2].estimated && axes[2].note.as_ref().unwrap().contains("finite"));
    }

    /// Every check of [`CheckName::ALL`] is in every verdict, in order, whatever was computed:
    /// none can be silently absent (regression: an IMU-sampling check that could not be computed
    /// vanished, and a value 4× too high was recommended).
    #[test]
    fn every_check_is_listed_in_every_verdict_and_none_computable_is_skipped() {
        let cfg = DiagnosticsConfig::default();
        let e = [est(1e-3, 1e-5); 3];
        for (estimates, d, imu) in [
            (None, empty_diagnostics(0, None), false),
            (Some(&e), empty_diagnostics(1000, Some(30)), true),
            (Some(&e), empty_diagnostics(10, None), true),
        ] {
            let v = judge(input(estimates, &[1.0; 3], None, d, imu), &cfg);
            let names: Vec<CheckName> = v.checks.iter().map(|c| c.name).collect();
            assert_eq!(names, CheckName::ALL.to_vec());
            // Not run with its inputs present refuses: the verdict is never ok on it.
            assert!(!v.ok);
            if imu {
                for n in [CheckName::ImuSampling, CheckName::NoiseFloor, CheckName::Clock] {
                    let c = v.check(n);
                    assert!(c.state == CheckState::NotRun && c.refuses, "{c:?}");
                }
            }
            let json = serde_json::to_value(&v).unwrap();
            assert_eq!(json["checks"].as_array().unwrap().len(), CheckName::ALL.len());
            assert!(json["checks"][8]["state"] == "not_run" || json["checks"][8]["state"] == "passed");
        }
    }

    #[test]
    fn a_quiet_uncertain_axis_does_not_block_but_an_uncertain_max_axis_does() {
        let cfg = DiagnosticsConfig::default();
        // z a third of x/y at 46 %: it cannot block; x/y at 15 % give the parameter ±7.5 %.
        let quiet_z = [est(6e-4, 0.9e-4), est(5.8e-4, 0.87e-4), est(2e-4, 0.92e-4)];
        let v = judge(
            input(
                Some(&quiet_z),
                &[1.0; 3],
                None,
                empty_diagnostics(1000, Some(30)),
                false,
            ),
            &cfg,
        );
        let c = v.check(CheckName::ParameterUncertainty);
        assert_eq!(c.state, CheckState::Passed, "{c:?}");
        assert!(v.axes[2].p_sets_parameter.unwrap() < 0.02);
        // x at 30 %: the parameter at ±15 % > 12.5 %.
        let loud_x = [est(6e-4, 1.8e-4), est(3e-4, 0.3e-4), est(2e-4, 0.2e-4)];
        let v = judge(
            input(Some(&loud_x), &[1.0; 3], None, empty_diagnostics(1000, Some(30)), false),
            &cfg,
        );
        let c = v.check(CheckName::ParameterUncertainty);
        assert_eq!(c.state, CheckState::Failed, "{c:?}");
        assert!(
            v.reasons.iter().any(|r| r.contains("parameter is too uncertain")),
            "{:?}",
            v.reasons
        );
    }

    #[test]
    fn too_uncertain_says_how_much_more_flight_reaches_the_bound() {
        let cfg = DiagnosticsConfig::default();
        let c = crate::params::uncertainty::combined_s_v(&[1e-3; 3], &[6e-4, 1e-5, 1e-5], AxisRule::Max).unwrap();
        let check = parameter_uncertainty(Some(&c), None, &cfg);
        assert_eq!(check.state, CheckState::Failed);
        let want = (c.param_rel_std() / cfg.max_param_rel_std).powi(2);
        let reason = check.reason.unwrap();
        assert!(
            reason.contains(&format!("about {want:.1}× this flight's data")),
            "{reason}"
        );
    }

    #[test]
    fn large_relative_sigma_gets_a_log_interval() {
        let cfg = DiagnosticsConfig::default();
        let e = [est(1e-3, 5e-4), est(1e-3, 1e-4), est(1e-3, 1e-4)];
        let axes = axis_reports(Some(&e), &[1.0; 3], &cfg);
        let [lo, hi] = axes[0].s_v_interval.unwrap();
        assert!((lo - 1e-3 * (-0.5f64).exp()).abs() < 1e-15 && (hi - 1e-3 * 0.5f64.exp()).abs() < 1e-15);
    }

    #[test]
    fn a_clamped_parameter_and_too_little_data_are_reasons() {
        let cfg = DiagnosticsConfig::default();
        let e = [est(1e-3, 1e-5); 3];
        let p = EkfParam {
            name: "EK3_ACC_P_NSE",
            value: 1.0,
            unclamped: 2.3,
            clamped: true,
            s_v_m2s3: 1e-3,
            dt_s: 0.0125,
        };
        let v = judge(
            input(Some(&e), &[1.0; 3], Some(&p), empty_diagnostics(100, None), false),
            &cfg,
        );
        assert!(!v.ok && v.reasons.len() == 2, "{:?}", v.reasons);
        // Out of range is said first, as what it is, with the factor.
        assert!(
            v.reasons[0].starts_with("effective in-flight accelerometer noise 2.3× what EK3_ACC_P_NSE can express"),
            "{}",
            v.reasons[0]
        );
        assert!(v.reasons[1].contains("too little data"));
        let json = serde_json::to_value(&v).unwrap();
        assert_eq!(json["ok"], false);
        assert!(json["axes"][0]["s_v_interval"].is_null());
    }
}
