//! The chi-square distribution the tests use, from `statrs` (its regularised incomplete gamma
//! function), with the degrees of freedom allowed to be fractional (effective sample sizes).

use statrs::distribution::{ChiSquared, ContinuousCDF};

/// P(X > x) for X ~ χ²(dof); 1 for x ≤ 0, NaN for a non-positive or non-finite `dof`.
pub fn chi2_sf(x: f64, dof: f64) -> f64 {
    match ChiSquared::new(dof) {
        Ok(d) if x > 0.0 => d.sf(x),
        Ok(_) => 1.0,
        Err(_) => f64::NAN,
    }
}

/// The p-quantile of χ²(dof); NaN for a non-positive or non-finite `dof` or p outside (0, 1).
///
/// By bisection on the CDF (or, above the median, the survival function, which keeps its
/// relative accuracy in the tail): statrs 0.18's own `inverse_cdf` returns 0 or NaN for one
/// degree of freedom at small p, which would put an acceptance interval's lower end at 0.
pub fn chi2_quantile(p: f64, dof: f64) -> f64 {
    let Ok(d) = ChiSquared::new(dof) else {
        return f64::NAN;
    };
    if !(p > 0.0 && p < 1.0) {
        return f64::NAN;
    }
    // Bracket [lo, hi] with cdf(lo) ≤ p ≤ cdf(hi), then bisect in ln x.
    let (mut lo, mut hi) = (f64::MIN_POSITIVE, dof.max(1.0));
    while d.cdf(hi) < p {
        hi *= 2.0;
    }
    let below = |x: f64| if p <= 0.5 { d.cdf(x) < p } else { d.sf(x) > 1.0 - p };
    for _ in 0..200 {
        let mid = (lo.ln() + 0.5 * (hi.ln() - lo.ln())).exp();
        if below(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-14 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Šidák's per-test level for `tests` independent tests that together may refuse with
/// probability `family_alpha`: 1 − (1 − α)^(1/m).
pub fn sidak_alpha(family_alpha: f64, tests: usize) -> f64 {
    if tests == 0 {
        return family_alpha;
    }
    -((-family_alpha).ln_1p() / tests as f64).exp_m1()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Closed form for even degrees of freedom 2m: P(χ² > x) = e^(−x/2) Σ_{j<m} (x/2)^j / j!.
    fn sf_even(x: f64, m: u32) -> f64 {
        let h = x / 2.0;
        let mut term = 1.0;
        let mut sum = 0.0;
        for j in 0..m {
            if j > 0 {
                term *= h / j as f64;
            }
            sum += term;
        }
        (-h).exp() * sum
    }

    #[test]
    fn survival_matches_the_even_dof_closed_form() {
        for &(x, m) in &[(3.0, 1), (18.307, 5), (25.0, 5), (40.0, 5), (2.0, 10), (60.0, 15)] {
            let exact = sf_even(x, m);
            let got = chi2_sf(x, 2.0 * m as f64);
            assert!(
                (got - exact).abs() <= 1e-10 * exact.max(1e-300) + 1e-14,
                "x {x} dof {}: {got} vs {exact}",
                2 * m
            );
        }
        assert_eq!(chi2_sf(0.0, 3.0), 1.0);
        assert_eq!(chi2_sf(-1.0, 3.0), 1.0);
        assert!(chi2_sf(1.0, 0.0).is_nan());
    }

    #[test]
    fn quantile_inverts_the_survival() {
        for &dof in &[1.0, 2.5, 10.0, 3000.0] {
            for &p in &[0.001, 0.05, 0.5, 0.995] {
                let q = chi2_quantile(p, dof);
                let back = 1.0 - chi2_sf(q, dof);
                assert!((back - p).abs() < 1e-6 * p, "dof {dof} p {p}: {back}");
            }
        }
    }

    #[test]
    fn sidak_level_makes_the_family_level() {
        let a = sidak_alpha(0.01, 20);
        assert!(((1.0 - a).powi(20) - 0.99).abs() < 1e-12);
        assert!((sidak_alpha(0.01, 1) - 0.01).abs() < 1e-15);
    }
}
