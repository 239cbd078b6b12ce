//! One vehicle, several flights: one estimate from all of them (`vrwcal replay --pool`).
//!
//! Each flight keeps its own nuisance parameters (latency, feedback noise, biases: its own
//! pipeline run), and its per-axis Ŝ_a is combined in log space, where the project already
//! models an estimate (see [`crate::params::uncertainty`]):
//!
//! ```text
//! ln Ŝ_a,i ~ N(ln S_a, s_a,i²),   s_a,i = σ_a,i / Ŝ_a,i                    (delta method)
//! ln Ŝ_a   = Σ_i w_i ln Ŝ_a,i / Σ_i w_i,   w_i = 1 / s_a,i²,   s_a = (Σ_i w_i)^(-1/2)
//! Q_a      = Σ_i w_i (ln Ŝ_a,i − ln Ŝ_a)²  ~ χ²(k − 1) when the flights agree  (Cochran's Q)
//! ```
//!
//! Assumptions, and how they are held to: (1) the flights are independent (different
//! recordings); (2) each flight's log-normal error is accurate, which the delta method is while
//! s_a,i is small, so a flight is pooled only once its largest axis is at ≤ [`MAX_FLIGHT_REL_STD`]
//! (a flight still converging carries little weight anyway) and its fit passed every model
//! test (a flight whose NIS, whiteness, noise floor … failed has an estimate that is wrong, not
//! uncertain); (3) the vehicle's noise did not change between flights, which Q tests: a p-value
//! below [`HETEROGENEITY_P`] on any axis means the flights disagree beyond their errors, and
//! then nothing is pooled and every flight's figure is reported instead. `tests/pool.rs` checks
//! the combination on simulated flights through the whole pipeline, and the calibration of Q.
//!
//! The pooled parameter then meets the single-flight parameter gates: the axis rule through
//! [`combined_s_v`], the same σ bound [`MAX_TRUSTED_PARAM_REL_STD`], inside the range unclamped.
//! It has no model test of its own (no NIS, whiteness or held-out check runs on the pooled
//! data): each flight's own model tests ([`CheckName::is_model_test`]) stand in for them, which
//! is why a flight that failed one is left out.

use serde::Serialize;

use crate::diagnostics::stats::chi2_sf;
use crate::diagnostics::verdict::{CheckName, CheckState};
use crate::params::uncertainty::{MAX_TRUSTED_PARAM_REL_STD, combined_s_v};
use crate::params::{AxisRule, PARAM_MAX_MPS2, PARAM_MIN_MPS2};
use crate::report::{Recommendation, Summary};

/// A flight is pooled only once its largest relative σ on an axis is at most this: the delta
/// method's log-normal is then within a few percent of the estimate's distribution (and the
/// burn-in of a flight ends at the same level, [`crate::diagnostics::DiagnosticsConfig`]).
pub const MAX_FLIGHT_REL_STD: f64 = 0.5;
/// Flights whose Cochran's Q has a p-value below this on any axis disagree (the level of the
/// project's other tests of the fit).
pub const HETEROGENEITY_P: f64 = 0.001;

/// What pooling needs of one flight.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FlightEstimate {
    /// The flight (its file).
    pub name: String,
    /// Body axes, in order.
    pub axes: Vec<String>,
    /// Ŝ_v per axis (m²/s³).
    pub s_v_m2s3: Vec<f64>,
    /// Its standard error per axis (m²/s³).
    pub std_m2s3: Vec<f64>,
    /// The parameter's name and the EKF prediction interval (s) of this vehicle.
    pub param: Option<(&'static str, f64)>,
    /// The axis rule of the flight's configuration.
    pub axis_rule: AxisRule,
    /// Failed model checks (then the flight is not pooled).
    pub failed_model_checks: Vec<String>,
    /// Epochs of the flight.
    pub epochs: u64,
}

impl FlightEstimate {
    /// The flight as its summary reports it (the axis rule is the one its verdict combined by).
    pub fn from_summary(name: impl Into<String>, summary: &Summary) -> Self {
        let axis_rule = summary.verdict.combined.as_ref().map_or(AxisRule::Max, |c| c.rule);
        let axes: Vec<String> = summary.s_v.keys().cloned().collect();
        let failed_model_checks = CheckName::ALL
            .into_iter()
            .filter(|n| n.is_model_test())
            .map(|n| summary.verdict.check(n))
            .filter(|c| c.state == CheckState::Failed)
            .map(|c| format!("{}: {}", c.name.as_str(), c.detail))
            .collect();
        Self {
            name: name.into(),
            s_v_m2s3: axes.iter().map(|a| summary.s_v[a]).collect(),
            std_m2s3: axes.iter().map(|a| summary.s_v_std[a]).collect(),
            axes,
            param: summary.params.as_ref().map(|p| (p.name, p.dt_s)),
            axis_rule,
            failed_model_checks,
            epochs: summary.epochs,
        }
    }

    /// Why this flight cannot be pooled, if it cannot.
    fn exclusion(&self) -> Option<String> {
        if self.s_v_m2s3.is_empty() {
            return Some("no estimate".into());
        }
        if !self.failed_model_checks.is_empty() {
            return Some(format!("its fit failed: {}", self.failed_model_checks.join("; ")));
        }
        let worst = self
            .s_v_m2s3
            .iter()
            .zip(&self.std_m2s3)
            .map(|(s, sd)| {
                if *s > 0.0 && sd.is_finite() {
                    sd / s
                } else {
                    f64::INFINITY
                }
            })
            .fold(0.0, f64::max);
        (worst > MAX_FLIGHT_REL_STD).then(|| {
            format!(
                "too uncertain to pool (±{:.0} % on its worst axis, at most ±{:.0} %)",
                100.0 * worst,
                100.0 * MAX_FLIGHT_REL_STD
            )
        })
    }
}

/// One axis pooled.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PooledAxis {
    /// Body axis.
    pub axis: String,
    /// Pooled Ŝ_v (m²/s³): exp of the weighted mean of ln Ŝ.
    pub s_v_m2s3: f64,
    /// Its standard error (m²/s³), s_a · Ŝ_a.
    pub std_m2s3: f64,
    /// Cochran's Q across the pooled flights.
    pub q: f64,
    /// Its degrees of freedom (flights − 1).
    pub dof: usize,
    /// P(χ²(dof) ≥ Q): small when the flights disagree.
    pub p_value: f64,
}

/// One flight as the pooled table lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoolRow {
    /// The flight.
    pub flight: FlightEstimate,
    /// Pooled, or why not.
    pub pooled: bool,
    /// Why the flight was left out.
    pub excluded_because: Option<String>,
}

/// The flights of one vehicle, pooled.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Pooled {
    /// Every flight, pooled or not.
    pub flights: Vec<PoolRow>,
    /// The pooled axes (empty when fewer than one flight could be pooled).
    pub axes: Vec<PooledAxis>,
    /// True when Cochran's Q says the flights disagree on some axis.
    pub heterogeneous: bool,
    /// The pooled parameter's relative standard error.
    pub param_rel_std: Option<f64>,
    /// The value to write, when the pooled verdict is ok.
    pub recommendation: Option<Recommendation>,
    /// Why there is none.
    pub reasons: Vec<String>,
}

/// Pools `flights` (see the module doc).
pub fn pool(flights: Vec<FlightEstimate>) -> Pooled {
    let rows: Vec<PoolRow> = flights
        .into_iter()
        .map(|f| {
            let why = f.exclusion();
            PoolRow {
                pooled: why.is_none(),
                excluded_because: why,
                flight: f,
            }
        })
        .collect();
    let used: Vec<&FlightEstimate> = rows.iter().filter(|r| r.pooled).map(|r| &r.flight).collect();
    let mut reasons = Vec::new();
    let mut out = Pooled {
        flights: Vec::new(),
        axes: Vec::new(),
        heterogeneous: false,
        param_rel_std: None,
        recommendation: None,
        reasons: Vec::new(),
    };
    if used.is_empty() {
        reasons.push("no flight could be pooled (each row says why)".into());
    } else if used.iter().any(|f| f.axes != used[0].axes || f.param != used[0].param) {
        reasons.push(
            "the flights differ in their axes or their EKF parameter and prediction interval: they are not one \
             vehicle as configured; pool flights of one vehicle with one configuration"
                .into(),
        );
    } else {
        out.axes = pool_axes(&used);
        out.heterogeneous = out.axes.iter().any(|a| a.p_value < HETEROGENEITY_P);
        if out.heterogeneous {
            let worst = out
                .axes
                .iter()
                .min_by(|a, b| a.p_value.total_cmp(&b.p_value))
                .expect("axes are not empty");
            reasons.push(format!(
                "the flights disagree beyond their errors on axis {} (Cochran's Q = {:.1} on {} degrees of freedom, \
                 p = {:.1e}): the vehicle's noise changed between flights (a mount, a propeller, a payload), so \
                 nothing is pooled; see each flight's figure",
                worst.axis, worst.q, worst.dof, worst.p_value
            ));
        } else {
            decide(&used, &mut out, &mut reasons);
        }
    }
    out.flights = rows;
    out.reasons = reasons;
    out
}

/// The inverse-variance mean of ln Ŝ per axis and Cochran's Q.
fn pool_axes(used: &[&FlightEstimate]) -> Vec<PooledAxis> {
    (0..used[0].axes.len())
        .map(|a| {
            let terms: Vec<(f64, f64)> = used
                .iter()
                .map(|f| {
                    let s = f.s_v_m2s3[a];
                    let s_ln = f.std_m2s3[a] / s;
                    (s.ln(), 1.0 / (s_ln * s_ln))
                })
                .collect();
            let w_sum: f64 = terms.iter().map(|t| t.1).sum();
            let mean_ln = terms.iter().map(|(x, w)| w * x).sum::<f64>() / w_sum;
            let q: f64 = terms.iter().map(|(x, w)| w * (x - mean_ln).powi(2)).sum();
            let dof = used.len() - 1;
            let s_v = mean_ln.exp();
            PooledAxis {
                axis: used[0].axes[a].clone(),
                s_v_m2s3: s_v,
                std_m2s3: s_v / w_sum.sqrt(),
                q,
                dof,
                p_value: if dof == 0 { 1.0 } else { chi2_sf(q, dof as f64) },
            }
        })
        .collect()
}

/// The pooled parameter and the recommendation, by the single-flight parameter gates.
fn decide(used: &[&FlightEstimate], out: &mut Pooled, reasons: &mut Vec<String>) {
    let Some((name, dt_s)) = used[0].param else {
        reasons.push("no EKF parameter: the flights' configuration names no EKF".into());
        return;
    };
    let s: Vec<f64> = out.axes.iter().map(|a| a.s_v_m2s3).collect();
    let sd: Vec<f64> = out.axes.iter().map(|a| a.std_m2s3).collect();
    let combined = match combined_s_v(&s, &sd, used[0].axis_rule) {
        Ok(c) => c,
        Err(e) => {
            reasons.push(format!("the pooled parameter's uncertainty could not be computed: {e}"));
            return;
        }
    };
    let rel_std = combined.param_rel_std();
    out.param_rel_std = Some(rel_std);
    let value = (combined.s_v_m2s3 / dt_s).sqrt();
    if rel_std > MAX_TRUSTED_PARAM_REL_STD {
        reasons.push(format!(
            "the pooled {name} is known to ±{:.1} % (at most ±{:.1} %): fly longer or pool more flights",
            100.0 * rel_std,
            100.0 * MAX_TRUSTED_PARAM_REL_STD
        ));
    }
    if !(PARAM_MIN_MPS2..=PARAM_MAX_MPS2).contains(&value) {
        reasons.push(format!(
            "the pooled {name} would be {value:.3} m/s², outside its range [{PARAM_MIN_MPS2}, {PARAM_MAX_MPS2}]: \
             never written clamped"
        ));
    }
    if !reasons.is_empty() {
        return;
    }
    out.recommendation = Some(Recommendation {
        name,
        value,
        dt_s,
        s_v_m2s3: combined.s_v_m2s3,
        rel_std,
        interval_68: combined.param_interval_68_mps2(dt_s),
        p_sets: out
            .axes
            .iter()
            .map(|a| a.axis.clone())
            .zip(combined.p_sets.iter().copied())
            .collect(),
        s_v_rel_std_max: out.axes.iter().map(|a| a.std_m2s3 / a.s_v_m2s3).fold(0.0, f64::max),
    });
}

impl std::fmt::Display for Pooled {
    /// The per-flight table, the pooled line per axis and the decision.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{:<40} {:>7}  S_v per axis (m²/s³) ± σ, or why not pooled",
            "flight", "epochs"
        )?;
        for r in &self.flights {
            let fl = &r.flight;
            let values: Vec<String> = fl
                .axes
                .iter()
                .zip(fl.s_v_m2s3.iter().zip(&fl.std_m2s3))
                .map(|(a, (s, sd))| format!("{a} {s:.3e} ± {:.0} %", 100.0 * sd / s))
                .collect();
            let note = r
                .excluded_because
                .as_deref()
                .map_or(String::new(), |w| format!("  (not pooled: {w})"));
            writeln!(f, "{:<40} {:>7}  {}{note}", fl.name, fl.epochs, values.join(", "))?;
        }
        for a in &self.axes {
            writeln!(
                f,
                "pooled {}: {:.4e} ± {:.1} %  (Q = {:.2} on {} dof, p = {:.3})",
                a.axis,
                a.s_v_m2s3,
                100.0 * a.std_m2s3 / a.s_v_m2s3,
                a.q,
                a.dof,
                a.p_value
            )?;
        }
        match &self.recommendation {
            Some(r) => writeln!(
                f,
                "recommended {} = {:.4} m/s² ± {:.1} % (68 %: {:.4}–{:.4}), from {} flights",
                r.name,
                r.value,
                100.0 * r.rel_std,
                r.interval_68[0],
                r.interval_68[1],
                self.flights.iter().filter(|r| r.pooled).count()
            ),
            None => {
                writeln!(f, "no pooled recommendation:")?;
                self.reasons.iter().try_for_each(|r| writeln!(f, "  - {r}"))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    fn flight(name: &str, s_v: [f64; 3], rel: [f64; 3]) -> FlightEstimate {
        FlightEstimate {
            name: name.into(),
            axes: vec!["x".into(), "y".into(), "z".into()],
            s_v_m2s3: s_v.to_vec(),
            std_m2s3: s_v.iter().zip(rel).map(|(s, r)| s * r).collect(),
            param: Some(("EK3_ACC_P_NSE", 0.0125)),
            axis_rule: AxisRule::Max,
            failed_model_checks: Vec::new(),
            epochs: 1000,
        }
    }

    #[test]
    fn two_equal_flights_halve_the_variance_and_agree() {
        let p = pool(vec![
            flight("a", [1e-3, 1e-3, 2e-3], [0.1; 3]),
            flight("b", [1e-3, 1e-3, 2e-3], [0.1; 3]),
        ]);
        assert!(!p.heterogeneous);
        for a in &p.axes {
            assert!((a.std_m2s3 / a.s_v_m2s3 - 0.1 / 2f64.sqrt()).abs() < 1e-12);
            assert!(a.q.abs() < 1e-12);
        }
        assert!((p.axes[2].s_v_m2s3 - 2e-3).abs() < 1e-15);
        let r = p.recommendation.expect("known to ±5 %");
        assert!((r.value - (2e-3f64 / 0.0125).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn the_weighted_mean_is_in_log_space() {
        // Weights 1/0.1² and 1/0.2²: ln Ŝ = (100 ln 1 + 25 ln 2)/125 → Ŝ = 2^(1/5).
        let p = pool(vec![
            flight("a", [1.0e-3; 3], [0.1; 3]),
            flight("b", [2.0e-3; 3], [0.2; 3]),
        ]);
        assert!((p.axes[0].s_v_m2s3 / 1e-3 - 2f64.powf(0.2)).abs() < 1e-12);
    }

    #[test]
    fn a_step_between_flights_is_heterogeneous_and_nothing_is_pooled() {
        let p = pool(vec![
            flight("before", [1e-3; 3], [0.05; 3]),
            flight("after", [2e-3, 1e-3, 1e-3], [0.05; 3]),
        ]);
        assert!(p.heterogeneous);
        assert!(p.recommendation.is_none());
        assert!(p.reasons[0].contains("axis x"), "{:?}", p.reasons);
    }

    #[test]
    fn failed_or_too_uncertain_flights_are_left_out_with_their_reason() {
        let mut bad = flight("bad", [1e-3; 3], [0.1; 3]);
        bad.failed_model_checks = vec!["nis: 3.2".into()];
        let p = pool(vec![
            bad,
            flight("short", [1e-3; 3], [0.9; 3]),
            flight("good", [1e-3; 3], [0.04; 3]),
        ]);
        let why: Vec<Option<&str>> = p.flights.iter().map(|r| r.excluded_because.as_deref()).collect();
        assert!(why[0].is_some_and(|w| w.contains("nis")));
        assert!(why[1].is_some_and(|w| w.contains("too uncertain")));
        assert_eq!(why[2], None);
        assert_eq!(p.axes[0].dof, 0);
    }

    /// Q's calibration: k flights drawn log-normal around one truth with their stated σ; the
    /// rejection rate at α = 0.05 over 4 000 sets is α within its binomial 99.9 % band.
    #[test]
    fn cochrans_q_rejects_agreeing_flights_at_its_level() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let (sets, alpha) = (4000, 0.05);
        let mut rejected = 0;
        for _ in 0..sets {
            let flights: Vec<FlightEstimate> = (0..4)
                .map(|i| {
                    let rel = [0.05, 0.1, 0.2, 0.3][i];
                    let s: [f64; 3] = std::array::from_fn(|_| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        1e-3 * (rel * z).exp()
                    });
                    let mut f = flight("f", s, [rel; 3]);
                    // The σ a flight reports is its Ŝ times its relative σ.
                    f.std_m2s3 = s.iter().map(|v| v * rel).collect();
                    f
                })
                .collect();
            let p = pool(flights);
            rejected += u32::from(p.axes[0].p_value < alpha);
        }
        let rate = f64::from(rejected) / f64::from(sets);
        let band = 3.29 * (alpha * (1.0 - alpha) / f64::from(sets)).sqrt();
        assert!(
            (rate - alpha).abs() < band,
            "rejection rate {rate} at α = {alpha} (±{band})"
        );
    }
}
