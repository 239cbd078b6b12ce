//! The uncertainty of the one EKF parameter, from the per-axis estimates it is combined from.
//!
//! The EKFs take one accelerometer-noise value for all axes, √(S/dt) with S the per-axis S_v
//! combined by an [`AxisRule`] (the largest by default). The decision to recommend or write is
//! about that number, so its uncertainty is what is tested, not every axis': an axis far below
//! the largest may be as uncertain as it likes, since it does not set the parameter.
//!
//! **Model.** Each axis' estimate is taken as log-normal, ln S_a ~ N(μ_a, s_a²) with
//! μ_a = ln Ŝ_a and s_a = σ_a / Ŝ_a (the delta method's standard error of ln Ŝ; the estimators
//! work on ln S_v or report σ from its Fisher information, and at large relative σ a linear
//! interval misleads: see [`crate::diagnostics::verdict`]). The axes are taken as independent
//! (each estimator reports per-axis standard errors only; the body axes' noises are separate
//! states). For [`AxisRule::Max`] the largest of them has the exact distribution function
//!
//! ```text
//! P(max_a ln S_a ≤ x) = Π_a Φ((x − μ_a) / s_a)
//! ```
//!
//! whose 16/50/84 % quantiles are found by bisection; the probability that axis a is the largest
//! (the one that sets the parameter) is
//!
//! ```text
//! P_a = ∫ φ((x − μ_a)/s_a)/s_a · Π_{b≠a} Φ((x − μ_b)/s_b) dx
//! ```
//!
//! by Simpson's rule. Where one axis dominates this reduces to the delta method on that axis
//! (s_max = s_a, tested); where two axes are close, the chance that either is the maximum widens
//! the upper quantile, which a delta method on the larger point estimate would miss.
//! [`AxisRule::Mean`] uses the delta method on the sum. The parameter √(S/dt) has
//! ln p = ½ (ln S − ln dt), so its relative σ is half that of S: σ_ln(p) = ½ (q₈₄ − q₁₆) / 2 in
//! ln S.

use serde::Serialize;

use super::AxisRule;
use statrs::function::erf::erfc;

/// Relative standard error of the EKF parameter above which it is not fit to tune an EKF with
/// (no recommendation; a live write needs its own, stricter bound): ±25 % in S_v of the axis
/// that sets it, a factor of ±1.5 in S_v at 2σ.
pub const MAX_TRUSTED_PARAM_REL_STD: f64 = 0.125;

/// Quantile of the standard normal at 84.13 % (one σ): the 68 % interval's ends.
const ONE_SIGMA_P: f64 = 0.841_344_746_068_542_9;
/// Bisection steps for a quantile (the bracket is at most ~40 in ln S: 2⁻⁸⁰ of it).
const BISECTION_STEPS: usize = 80;
/// Half-width of the integration range of P_a, in units of s_a.
const SPAN_SIGMAS: f64 = 9.0;
/// Simpson intervals for P_a (even).
const SIMPSON_INTERVALS: usize = 600;

/// Why the combined value has no distribution.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum UncertaintyError {
    /// An axis the rule uses has no usable estimate, so nothing bounds the parameter.
    #[error(
        "axis {axis} has no usable estimate (S_v {s_v_m2s3:e}, σ {std_m2s3:e}) and the rule can take the parameter from it"
    )]
    NoEstimate {
        /// Index of the axis.
        axis: usize,
        /// Its S_v (m²/s³).
        s_v_m2s3: f64,
        /// Its standard error (m²/s³).
        std_m2s3: f64,
    },
    /// No axes at all.
    #[error("no axes to combine")]
    Empty,
}

/// The distribution of the combined S_v = rule(S_v,x, S_v,y, S_v,z).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CombinedSv {
    /// The rule it was combined by.
    pub rule: AxisRule,
    /// The point value: the rule applied to the point estimates (m²/s³).
    pub s_v_m2s3: f64,
    /// The median of the distribution (m²/s³).
    pub median_m2s3: f64,
    /// The 68 % interval, 16 % to 84 % quantile (m²/s³).
    pub interval_68_m2s3: [f64; 2],
    /// Half the 68 % interval's width in ln S (the σ of ln S; ≈ its relative standard error).
    pub sigma_ln: f64,
    /// Per axis: the probability that it sets the combined value (for the mean: its share).
    pub p_sets: Vec<f64>,
}

impl CombinedSv {
    /// The relative standard error of the parameter √(S/dt): half that of S.
    pub fn param_rel_std(&self) -> f64 {
        0.5 * self.sigma_ln
    }

    /// The parameter's 68 % interval (m/s²) for the prediction interval `dt_s`.
    pub fn param_interval_68_mps2(&self, dt_s: f64) -> [f64; 2] {
        self.interval_68_m2s3.map(|s| (s / dt_s).sqrt())
    }
}

/// The standard normal distribution function Φ(z).
fn normal_cdf(z: f64) -> f64 {
    0.5 * erfc(-z / std::f64::consts::SQRT_2)
}

/// The standard normal density φ(z).
fn normal_pdf(z: f64) -> f64 {
    (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

/// The distribution of the per-axis estimates `s_v_m2s3` (with standard errors `std_m2s3`)
/// combined by `rule`. Axes the rule ignores ([`AxisRule::HorizontalMax`]: beyond the first two)
/// may be missing or unusable; the others must be positive and finite with a positive finite σ.
pub fn combined_s_v(s_v_m2s3: &[f64], std_m2s3: &[f64], rule: AxisRule) -> Result<CombinedSv, UncertaintyError> {
    let used = match rule {
        AxisRule::HorizontalMax => s_v_m2s3.len().min(2),
        AxisRule::Max | AxisRule::Mean => s_v_m2s3.len(),
    };
    if used == 0 {
        return Err(UncertaintyError::Empty);
    }
    let mut mu = Vec::with_capacity(used);
    let mut sigma = Vec::with_capacity(used);
    for (axis, &s) in s_v_m2s3.iter().enumerate().take(used) {
        let sd = std_m2s3.get(axis).copied().unwrap_or(f64::NAN);
        if !(s.is_finite() && s > 0.0 && sd.is_finite() && sd > 0.0) {
            return Err(UncertaintyError::NoEstimate {
                axis,
                s_v_m2s3: s,
                std_m2s3: sd,
            });
        }
        mu.push(s.ln());
        sigma.push(sd / s);
    }
    let mut p_sets = vec![0.0; s_v_m2s3.len()];
    if rule == AxisRule::Mean {
        // Delta method on the sum: Var(ΣS) = Σσ², independent axes.
        let sum: f64 = s_v_m2s3.iter().sum();
        let var: f64 = std_m2s3.iter().map(|s| s * s).sum();
        let mean = sum / used as f64;
        let sigma_ln = var.sqrt() / sum;
        for (p, s) in p_sets.iter_mut().zip(s_v_m2s3) {
            *p = s / sum;
        }
        return Ok(CombinedSv {
            rule,
            s_v_m2s3: mean,
            median_m2s3: mean,
            interval_68_m2s3: [mean * (-sigma_ln).exp(), mean * sigma_ln.exp()],
            sigma_ln,
            p_sets,
        });
    }
    // The largest ln S: its distribution function is the product of the axes'.
    let cdf = |x: f64| -> f64 { mu.iter().zip(&sigma).map(|(m, s)| normal_cdf((x - m) / s)).product() };
    let lo = mu
        .iter()
        .zip(&sigma)
        .map(|(m, s)| m - 12.0 * s)
        .fold(f64::INFINITY, f64::min);
    let hi = mu
        .iter()
        .zip(&sigma)
        .map(|(m, s)| m + 12.0 * s)
        .fold(f64::NEG_INFINITY, f64::max);
    let quantile = |p: f64| -> f64 {
        let (mut a, mut b) = (lo, hi);
        for _ in 0..BISECTION_STEPS {
            let mid = 0.5 * (a + b);
            if cdf(mid) < p {
                a = mid;
            } else {
                b = mid;
            }
        }
        0.5 * (a + b)
    };
    let (q16, q50, q84) = (quantile(1.0 - ONE_SIGMA_P), quantile(0.5), quantile(ONE_SIGMA_P));
    for a in 0..used {
        // P_a = ∫ φ_a(x) Π_{b≠a} Φ_b(x) dx over μ_a ± SPAN_SIGMAS·s_a (Simpson).
        let (m, s) = (mu[a], sigma[a]);
        let h = 2.0 * SPAN_SIGMAS * s / SIMPSON_INTERVALS as f64;
        let integrand = |x: f64| -> f64 {
            let others: f64 = (0..used)
                .filter(|&b| b != a)
                .map(|b| normal_cdf((x - mu[b]) / sigma[b]))
                .product();
            normal_pdf((x - m) / s) / s * others
        };
        let x0 = m - SPAN_SIGMAS * s;
        let sum: f64 = (0..=SIMPSON_INTERVALS)
            .map(|i| {
                let w = if i == 0 || i == SIMPSON_INTERVALS {
                    1.0
                } else if i % 2 == 1 {
                    4.0
                } else {
                    2.0
                };
                w * integrand(x0 + i as f64 * h)
            })
            .sum();
        p_sets[a] = sum * h / 3.0;
    }
    let total: f64 = p_sets.iter().sum();
    if total > 0.0 {
        for p in &mut p_sets {
            *p /= total;
        }
    }
    Ok(CombinedSv {
        rule,
        s_v_m2s3: mu.iter().copied().fold(f64::NEG_INFINITY, f64::max).exp(),
        median_m2s3: q50.exp(),
        interval_68_m2s3: [q16.exp(), q84.exp()],
        sigma_ln: 0.5 * (q84 - q16),
        p_sets,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol * b.abs().max(1e-300)
    }

    #[test]
    fn one_dominant_axis_is_the_delta_method_on_it() {
        // z is 1/100 of x at 10 % σ: it cannot be the max; y is 1/3 of x.
        let c = combined_s_v(&[3e-3, 1e-3, 3e-5], &[3e-4, 1e-4, 3e-6], AxisRule::Max).unwrap();
        assert!(close(c.sigma_ln, 0.1, 1e-6), "{c:?}");
        assert!(close(c.median_m2s3, 3e-3, 1e-6) && close(c.s_v_m2s3, 3e-3, 1e-15));
        assert!(close(c.interval_68_m2s3[0], 3e-3 * (-0.1f64).exp(), 1e-6));
        assert!(close(c.param_rel_std(), 0.05, 1e-6));
        assert!(c.p_sets[0] > 0.999_999 && c.p_sets[2] < 1e-12, "{:?}", c.p_sets);
    }

    /// Two equal axes: P(max ≤ x) = Φ(z)², so the median is at Φ(z) = 1/√2, z = 0.544 95, the
    /// 84 % quantile at Φ(z) = √0.841 34, z = 1.386 80, the 16 % one at Φ(z) = √0.158 66,
    /// z = −0.257 71 (scipy.stats.norm.ppf); each axis sets the parameter half the time.
    #[test]
    fn two_equal_axes_follow_the_closed_form_of_the_max_of_two_normals() {
        let s = 0.2;
        let c = combined_s_v(&[1e-3, 1e-3], &[s * 1e-3, s * 1e-3], AxisRule::Max).unwrap();
        let z50 = (c.median_m2s3 / 1e-3).ln() / s;
        let z84 = (c.interval_68_m2s3[1] / 1e-3).ln() / s;
        let z16 = (c.interval_68_m2s3[0] / 1e-3).ln() / s;
        assert!((z50 - 0.544_95).abs() < 1e-5, "{z50}");
        assert!((z84 - 1.386_80).abs() < 1e-5, "{z84}");
        assert!((z16 + 0.257_71).abs() < 1e-5, "{z16}");
        assert!((c.p_sets[0] - 0.5).abs() < 1e-9 && (c.p_sets[1] - 0.5).abs() < 1e-9);
    }

    #[test]
    fn an_uncertain_quiet_axis_widens_the_upper_end_only_as_its_chance_of_being_the_max() {
        // The quiet-z flight of the issue: x, y at 15 %, z one third of them at 46 %.
        let c = combined_s_v(&[6e-4, 5.8e-4, 2e-4], &[0.9e-4, 0.87e-4, 0.92e-4], AxisRule::Max).unwrap();
        assert!(c.p_sets[2] < 0.02, "{:?}", c.p_sets);
        // Not much wider than x and y alone.
        let xy = combined_s_v(&[6e-4, 5.8e-4], &[0.9e-4, 0.87e-4], AxisRule::Max).unwrap();
        assert!(c.sigma_ln < 1.05 * xy.sigma_ln, "{} vs {}", c.sigma_ln, xy.sigma_ln);
    }

    #[test]
    fn an_axis_without_an_estimate_blocks_only_when_the_rule_uses_it() {
        let s = [6e-4, 5e-4, f64::NAN];
        let sd = [6e-5, 5e-5, f64::INFINITY];
        assert!(matches!(
            combined_s_v(&s, &sd, AxisRule::Max),
            Err(UncertaintyError::NoEstimate { axis: 2, .. })
        ));
        let h = combined_s_v(&s, &sd, AxisRule::HorizontalMax).unwrap();
        assert!(h.sigma_ln > 0.0 && h.p_sets[2] == 0.0);
    }

    #[test]
    fn the_mean_rule_is_the_delta_method_on_the_sum() {
        let c = combined_s_v(&[1e-3, 2e-3, 3e-3], &[1e-4, 2e-4, 2e-4], AxisRule::Mean).unwrap();
        assert!(close(c.s_v_m2s3, 2e-3, 1e-12));
        assert!(close(c.sigma_ln, (9e-8f64).sqrt() / 6e-3, 1e-12));
    }
}
