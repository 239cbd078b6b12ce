//! Which real-feedback effects the data show: the latency by a likelihood ratio against zero
//! latency, the effects `mlx` models by a Wald statistic on their fitted size.
//!
//! - **Latency**: the coarse profile holds ℓ(d) at every chain over the same epochs, so
//!   `Λ = 2 (ℓ(d_best) − ℓ(0))` is the likelihood-ratio statistic of "no latency" (χ²₁ under it).
//!   Until the latency is first located each chain adapts its own θ (a profile likelihood
//!   ratio); after that the chains are shadows of one estimator, so the terms are at its θ̂
//!   (conditional; latency and θ are asymptotically orthogonal, see `pipeline::latency`). Only when
//!   the search range starts at 0.
//! - **`mlx`'s effects**: a noise-scale factor f (true white noise / reported) against 1,
//!   `z = (f − 1)/σ_f`; a Gauss–Markov error's σ against 0, `z = σ/σ_σ`. σ on the boundary of its
//!   range makes the Wald statistic approximate (Self & Liang 1987); it is reported as a size with
//!   its evidence, not as a test the verdict uses.
//! - **A factor at the end of its range** ([`factor_at_limit`]) has no Wald statistic: the fit
//!   stopped at the bound, so its σ says nothing about the distance to 1. It is reported with
//!   `test = "at range limit"` and no statistic or p-value; the verdict names it.

use serde::Serialize;

use super::stats::chi2_sf;
use crate::estimators::mlx::{FeedbackModelEstimate, GaussMarkovEstimate, ValueStd};
use crate::ingest::latency_options::LatencyEstimate;

/// |z| (or the χ²₁ equivalent) beyond which an effect is called significant: a two-sided 0.27 %.
pub const SIGNIFICANT_Z: f64 = 3.0;

/// One effect and the evidence for it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Effect {
    /// What it is.
    pub effect: &'static str,
    /// Its fitted size (s, a factor, m/s, m or m/s²).
    pub value: f64,
    /// Standard error of the size.
    pub std: f64,
    /// "likelihood ratio", "wald", or "at range limit" (no test possible).
    pub test: &'static str,
    /// The statistic: Λ for a likelihood ratio, z for Wald; `None` at a range limit.
    pub statistic: Option<f64>,
    /// p-value of "no such effect" (χ²₁ for Λ, two-sided normal for z); `None` at a range limit.
    pub p_value: Option<f64>,
    /// Beyond [`SIGNIFICANT_Z`], or at a range limit (the data pushed the fit to its bound).
    pub significant: bool,
}

/// The effects the fit shows, in a fixed order.
pub fn effects(latency: &LatencyEstimate, model: Option<&FeedbackModelEstimate>) -> Vec<Effect> {
    let mut out = Vec::new();
    if latency.estimated
        && let (Some(zero), Some(best)) = (
            latency.coarse.iter().find(|p| p.delay_s == 0.0),
            latency
                .coarse
                .iter()
                .max_by(|a, b| a.log_likelihood.total_cmp(&b.log_likelihood)),
        )
    {
        let lr = (2.0 * (best.log_likelihood - zero.log_likelihood)).max(0.0);
        out.push(Effect {
            effect: "feedback latency",
            value: latency.delay_s,
            std: latency.std_s,
            test: "likelihood ratio",
            statistic: Some(lr),
            p_value: Some(chi2_sf(lr, 1.0)),
            significant: lr > SIGNIFICANT_Z * SIGNIFICANT_Z,
        });
    }
    let Some(m) = model else {
        return out;
    };
    let factor = |effect, v: ValueStd| {
        if factor_at_limit(v.value) {
            Effect {
                effect,
                value: v.value,
                std: v.std,
                test: "at range limit",
                statistic: None,
                p_value: None,
                significant: true,
            }
        } else {
            wald(effect, v, v.value - 1.0)
        }
    };
    out.push(factor("position noise / reported, horizontal", m.pos_std_factor_h));
    out.push(factor("position noise / reported, vertical", m.pos_std_factor_v));
    out.push(factor("velocity noise / reported, horizontal", m.vel_std_factor_h));
    out.push(factor("velocity noise / reported, vertical", m.vel_std_factor_v));
    let gm = |effect, g: Option<GaussMarkovEstimate>| g.map(|g| wald(effect, g.sigma, g.sigma.value));
    out.extend(gm("Gauss–Markov GPS velocity error σ, horizontal (m/s)", m.vel_gm));
    out.extend(gm("Gauss–Markov GPS velocity error σ, vertical (m/s)", m.vel_gm_v));
    out.extend(gm("Gauss–Markov GPS position error σ (m)", m.pos_gm));
    out.extend(gm("attitude-error acceleration leak σ (m/s²)", m.tilt));
    out
}

/// Whether an `mlx` noise-scale factor (σ true / σ reported) sits at the end of the range the
/// model lets it take ([`crate::estimators::mlx::KAPPA_RANGE`] on the variance scale κ = f²),
/// to within 1 %.
pub fn factor_at_limit(factor: f64) -> bool {
    let (lo, hi) = crate::estimators::mlx::KAPPA_RANGE;
    factor <= 1.01 * lo.sqrt() || factor >= 0.99 * hi.sqrt()
}

fn wald(effect: &'static str, v: ValueStd, distance: f64) -> Effect {
    let z = if v.std > 0.0 { distance / v.std } else { 0.0 };
    Effect {
        effect,
        value: v.value,
        std: v.std,
        test: "wald",
        statistic: Some(z),
        p_value: Some(chi2_sf(z * z, 1.0)),
        significant: z.abs() > SIGNIFICANT_Z,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::latency_options::ProfilePoint;

    fn latency(ll: [f64; 3]) -> LatencyEstimate {
        LatencyEstimate {
            estimated: true,
            delay_s: 0.1,
            std_s: 0.01,
            compensated_s: 0.1,
            placements: 1,
            coarse: [0.0, 0.1, 0.2]
                .iter()
                .zip(ll)
                .map(|(&delay_s, log_likelihood)| ProfilePoint {
                    delay_s,
                    log_likelihood,
                })
                .collect(),
            fine: Vec::new(),
        }
    }

    #[test]
    fn the_latency_ratio_is_twice_the_gain_over_zero_and_its_p_value_is_chi_square() {
        let e = &effects(&latency([-100.0, -90.0, -95.0]), None)[0];
        assert_eq!(e.statistic, Some(20.0));
        // χ²₁ survival at 20 = erfc(√10) = 7.74e-6 (closed form).
        let p = e.p_value.unwrap();
        assert!((p - 7.744e-6).abs() < 1e-8, "{p}");
        assert!(e.significant);
        let flat = &effects(&latency([-100.0, -99.5, -101.0]), None)[0];
        assert!(!flat.significant && (flat.statistic.unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_factor_is_tested_against_one_and_a_sigma_against_zero() {
        let one = ValueStd { value: 1.02, std: 0.01 };
        let model = FeedbackModelEstimate {
            pos_std_factor_h: ValueStd { value: 2.0, std: 0.1 },
            pos_std_factor_v: one,
            vel_std_factor_h: one,
            vel_std_factor_v: one,
            vel_gm: Some(GaussMarkovEstimate {
                sigma: ValueStd { value: 0.08, std: 0.01 },
                tau_s: ValueStd { value: 1.0, std: 0.1 },
            }),
            vel_gm_v: None,
            pos_gm: None,
            tilt: None,
        };
        let mut fixed = latency([0.0; 3]);
        fixed.estimated = false;
        let e = effects(&fixed, Some(&model));
        assert_eq!(e.len(), 5);
        let z = |i: usize| e[i].statistic.unwrap();
        assert!((z(0) - 10.0).abs() < 1e-9 && e[0].significant);
        assert!((z(1) - 2.0).abs() < 1e-9 && !e[1].significant);
        assert!((z(4) - 8.0).abs() < 1e-9 && e[4].significant);
    }

    #[test]
    fn a_factor_at_its_range_limit_has_no_statistic() {
        let one = ValueStd { value: 1.0, std: 0.01 };
        let floor = crate::estimators::mlx::KAPPA_RANGE.0.sqrt();
        let model = FeedbackModelEstimate {
            pos_std_factor_h: ValueStd {
                value: floor,
                std: 1e-5,
            },
            pos_std_factor_v: one,
            vel_std_factor_h: one,
            vel_std_factor_v: one,
            vel_gm: None,
            vel_gm_v: None,
            pos_gm: None,
            tilt: None,
        };
        let mut fixed = latency([0.0; 3]);
        fixed.estimated = false;
        let e = effects(&fixed, Some(&model));
        assert_eq!(e[0].test, "at range limit");
        assert_eq!((e[0].statistic, e[0].p_value), (None, None));
        assert!(e[0].significant);
        assert_eq!(e[1].test, "wald");
        assert!(factor_at_limit(floor) && !factor_at_limit(10.0 * floor) && factor_at_limit(1.0 / floor));
    }
}
