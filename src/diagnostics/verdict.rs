//! The verdict: does every diagnostic pass, and if not, what failed and what to look at. A
//! recommendation exists only when the verdict is `ok`.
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
use crate::params::EkfParam;

/// Body-axis names in report order.
pub const AXES: [&str; 3] = ["x", "y", "z"];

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
    /// Why there is no estimate, when there is none.
    pub note: Option<String>,
}

/// The verdict on one run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    /// True when every check passed: only then is there a recommendation.
    pub ok: bool,
    /// One sentence per failed check: what failed and what to look at.
    pub reasons: Vec<String>,
    /// Things worth knowing that do not refuse the estimate (the EKF's balance).
    pub warnings: Vec<String>,
    /// Per body axis.
    pub axes: Vec<AxisReport>,
    /// Everything measured.
    pub diagnostics: Diagnostics,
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
            note: Some(note),
        }
    }
}

/// The verdict from the estimate, the parameter it converts to, and the diagnostics.
pub fn judge(
    estimates: Option<&[SvEstimate; 3]>,
    initial_s_v_m2s3: &[f64; 3],
    param: Option<&EkfParam>,
    diagnostics: Diagnostics,
    config: &DiagnosticsConfig,
) -> Verdict {
    let axes = axis_reports(estimates, initial_s_v_m2s3, config);
    let mut reasons = Vec::new();
    for ax in &axes {
        if let Some(note) = &ax.note {
            reasons.push(format!("no estimate on the {} axis: {note}", ax.axis));
        } else if let Some(rel) = ax.relative_std.filter(|r| *r > config.max_relative_std) {
            let [lo, hi] = [ax.s_v_m2s3.unwrap() * (-rel).exp(), ax.s_v_m2s3.unwrap() * rel.exp()];
            reasons.push(format!(
                "the {} axis is too uncertain: relative standard error {:.0} % (limit {:.0} %), \
                 68 % interval {lo:.2e}–{hi:.2e} m²/s³; fly longer or with more manoeuvring",
                ax.axis,
                100.0 * rel,
                100.0 * config.max_relative_std
            ));
        }
    }
    if let Some(p) = param.filter(|p| p.clamped) {
        reasons.push(format!(
            "{} would be {:.3} m/s², outside its range, and needed clamping to {:.3}: the estimate is \
             not one the EKF can use; check the other reasons",
            p.name, p.unclamped, p.value
        ));
    }
    let d = &diagnostics;
    if d.epochs <= d.burn_in_epochs || d.nis.is_empty() {
        reasons.push(format!(
            "too little data to test the fit: {} epochs, of which the first {} are the estimator's \
             convergence; fly longer",
            d.epochs, d.burn_in_epochs
        ));
    }
    for (c, r) in &d.nis {
        if !r.pass {
            reasons.push(nis_reason(*c, r.mean, r.lower, r.upper, "", "innovations"));
        }
    }
    for (c, w) in &d.whiteness {
        if !w.pass {
            reasons.push(format!(
                "the {} innovations are not white: lag-1 autocorrelation {:+.2}, Ljung–Box p = {:.1e} \
                 (limit {:.1e}): the feedback error is correlated in time (GPS velocity error with a \
                 time constant), the feedback is late (latency), or the attitude is off; the white \
                 model then reads that error as accelerometer noise",
                c.describe(),
                w.autocorrelation.first().copied().unwrap_or(f64::NAN),
                w.p_value,
                w.alpha
            ));
        }
    }
    if let Some(h) = &d.held_out {
        for (c, r) in &h.nis {
            if !r.pass {
                reasons.push(nis_reason(
                    *c,
                    r.mean,
                    r.lower,
                    r.upper,
                    &format!(
                        " on the held-out last {} epochs with S_v frozen at epoch {}",
                        h.held_out_epochs, h.split_epoch
                    ),
                    "held-out innovations",
                ));
            }
        }
    }
    if let Some(ratio) = d.floor_ratio {
        for (a, r) in ratio.iter().enumerate() {
            if *r > config.max_floor_ratio && axes[a].estimated {
                reasons.push(format!(
                    "Ŝ_v on the {} axis is {r:.0}× the accelerometer's own high-band noise floor \
                     {:.2e} m²/s³ (limit {:.0}×): what the estimator fitted is not white sensor noise \
                     but slow error the model lacks (latency, correlated GPS error, optimistic \
                     receiver accuracy, attitude error)",
                    AXES[a],
                    d.noise_floor.as_ref().map_or(f64::NAN, |f| f.s_v_floor_m2s3[a]),
                    config.max_floor_ratio
                ));
            }
        }
    }
    if let Some(s) = d.imu_sampling.as_ref().filter(|s| !s.pass) {
        reasons.push(s.reason());
    }
    if let Some(c) = d.clock.as_ref().filter(|c| !c.pass) {
        reasons.push(ClockCheck::reason(c));
    }
    let warnings = d
        .ekf_balance
        .iter()
        .filter(|b| b.flagged)
        .map(|b| b.warning())
        .collect();
    Verdict {
        ok: reasons.is_empty(),
        reasons,
        warnings,
        axes,
        diagnostics,
    }
}

/// The table a person reads: one line per diagnostic, then the reasons and warnings.
impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = &self.diagnostics;
        let mark = |pass: bool| if pass { "ok" } else { "FAIL" };
        writeln!(
            f,
            "diagnostics: {} epochs ({} burn-in), {} tests at {:.1e} each (family {:.0} %)",
            d.epochs,
            d.burn_in_epochs,
            d.tests,
            d.per_test_alpha,
            100.0 * d.family_alpha
        )?;
        for (c, r) in &d.nis {
            let w = d.whiteness.get(c);
            write!(
                f,
                "  {:<16} NIS {:>6.3} [{:.3}, {:.3}] {:<4}",
                c.describe(),
                r.mean,
                r.lower,
                r.upper,
                mark(r.pass)
            )?;
            match w {
                Some(w) => writeln!(
                    f,
                    "  r1 {:+.2}  Ljung–Box p {:.1e} {}",
                    w.autocorrelation.first().copied().unwrap_or(f64::NAN),
                    w.p_value,
                    mark(w.pass)
                )?,
                None => writeln!(f)?,
            }
        }
        if let Some(h) = &d.held_out {
            let pass = h.nis.values().all(|r| r.pass);
            let means: Vec<String> = h.nis.values().map(|r| format!("{:.2}", r.mean)).collect();
            writeln!(
                f,
                "  held-out (last {} epochs, S_v frozen at epoch {}): NIS {} {}",
                h.held_out_epochs,
                h.split_epoch,
                means.join(" "),
                mark(pass)
            )?;
        }
        if let (Some(fl), Some(ratio)) = (&d.noise_floor, d.floor_ratio) {
            writeln!(
                f,
                "  noise floor {:.1}–{:.1} Hz: {:.2e} {:.2e} {:.2e} m²/s³; estimate/floor {:.1} {:.1} {:.1}",
                fl.band_hz[0],
                fl.band_hz[1],
                fl.s_v_floor_m2s3[0],
                fl.s_v_floor_m2s3[1],
                fl.s_v_floor_m2s3[2],
                ratio[0],
                ratio[1],
                ratio[2]
            )?;
        }
        if let Some(s) = &d.imu_sampling {
            writeln!(
                f,
                "  IMU {:.1} Hz behind {:.0} Hz low-pass: variance factor {:.3} {}",
                s.rate_hz,
                s.cutoff_hz,
                s.variance_factor,
                mark(s.pass)
            )?;
        }
        if let Some(c) = &d.clock {
            writeln!(
                f,
                "  clock: IMU {:.2} Hz on feedback time, {:.2} Hz own ({:+.3} %) {}",
                c.imu_rate_on_feedback_clock_hz,
                c.imu_rate_own_clock_hz,
                100.0 * c.relative_drift,
                mark(c.pass)
            )?;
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

    fn empty_diagnostics(epochs: u64) -> Diagnostics {
        Diagnostics {
            epochs,
            burn_in_epochs: 300,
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

    #[test]
    fn large_relative_sigma_gets_a_log_interval_and_refuses() {
        let cfg = DiagnosticsConfig::default();
        let e = [est(1e-3, 5e-4), est(1e-3, 1e-4), est(1e-3, 1e-4)];
        let axes = axis_reports(Some(&e), &[1.0; 3], &cfg);
        let [lo, hi] = axes[0].s_v_interval.unwrap();
        assert!((lo - 1e-3 * (-0.5f64).exp()).abs() < 1e-15 && (hi - 1e-3 * 0.5f64.exp()).abs() < 1e-15);
        let v = judge(Some(&e), &[1.0; 3], None, empty_diagnostics(1000), &cfg);
        assert!(!v.ok);
        assert!(
            v.reasons.iter().any(|r| r.contains("x axis is too uncertain")),
            "{:?}",
            v.reasons
        );
    }

    #[test]
    fn a_clamped_parameter_and_too_little_data_are_reasons() {
        let cfg = DiagnosticsConfig::default();
        let e = [est(1e-3, 1e-4); 3];
        let p = EkfParam {
            name: "EK3_ACC_P_NSE",
            value: 1.0,
            unclamped: 2.3,
            clamped: true,
            s_v_m2s3: 1e-3,
            dt_s: 0.0125,
        };
        let v = judge(Some(&e), &[1.0; 3], Some(&p), empty_diagnostics(100), &cfg);
        assert!(!v.ok && v.reasons.len() == 2, "{:?}", v.reasons);
        assert!(v.reasons[0].contains("EK3_ACC_P_NSE") && v.reasons[1].contains("too little data"));
        let json = serde_json::to_value(&v).unwrap();
        assert_eq!(json["ok"], false);
        assert!(json["axes"][0]["s_v_interval"].is_null());
    }
}
