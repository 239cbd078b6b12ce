//! The EKF's balance: the feedback noise measured from the innovations beside the measurement
//! noise the vehicle's EKF is configured with.
//!
//! The EKF's gain depends on the ratio of its process noise (the accelerometer parameter) to its
//! measurement noise, not on either alone: writing a measured S_v into an EKF whose GPS noise
//! settings are several times the real noise changes the balance it was tuned for. The measured
//! noise is the innovation-based estimate (Mehra, "On the identification of variances and
//! adaptive Kalman filtering", IEEE Trans. Automatic Control 15(2), 1970): `E(e²) = h P⁻ hᵀ + r`,
//! so
//!
//! ```text
//! r̂ = mean(e²) − mean(h P⁻ hᵀ) = mean(e²) − mean(s − r)
//! ```
//!
//! over the component's innovations (exact when the filter's P⁻ is the true prediction-error
//! covariance; a joint estimate of R replaces it where the estimator has one). Parameters:
//! ArduPilot EKF3 `EK3_VELNE_M_NSE`, `EK3_VELD_M_NSE` (m/s), `EK3_POSNE_M_NSE`, `EK3_ALT_M_NSE`
//! (m); PX4 EKF2 `EKF2_GPS_V_NOISE` (m/s), `EKF2_GPS_P_NOISE` (m), each for horizontal and
//! vertical. Both EKFs use them as lower bounds on the receiver's reported accuracy.

use std::collections::BTreeMap;

use serde::Serialize;

use super::Component;

/// Ratio beyond which the configured noise is flagged.
pub const MAX_RATIO: f64 = 2.0;

/// Running sums for r̂ of one component.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NoiseSums {
    samples: u64,
    sum_e2: f64,
    sum_hph: f64,
    sum_r: f64,
}

impl NoiseSums {
    /// Adds one innovation e with variance s, of which r is measurement noise.
    pub fn push(&mut self, e: f64, s: f64, r: f64) {
        self.samples += 1;
        self.sum_e2 += e * e;
        self.sum_hph += s - r;
        self.sum_r += r;
    }

    /// Adds `other`'s sums.
    pub fn merge(&mut self, other: &Self) {
        self.samples += other.samples;
        self.sum_e2 += other.sum_e2;
        self.sum_hph += other.sum_hph;
        self.sum_r += other.sum_r;
    }
}

/// One group of feedback components (horizontal or vertical, position or velocity).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BalanceRow {
    /// "horizontal velocity", "vertical position", ...
    pub group: &'static str,
    /// Innovations used.
    pub samples: u64,
    /// Measured noise std √r̂ (m or m/s); `None` when r̂ ≤ 0 (the innovations are smaller than
    /// the filter's own uncertainty: not measurable this way).
    pub measured_std: Option<f64>,
    /// The std the estimator assumed (√mean r): the receiver's report or the configuration.
    pub assumed_std: f64,
    /// The EKF parameter and its value, when the vehicle reported it.
    pub ekf_param: Option<(String, f64)>,
    /// EKF value / measured; `None` without both.
    pub ratio: Option<f64>,
    /// True when the ratio is beyond [`MAX_RATIO`] either way.
    pub flagged: bool,
}

/// Groups: name, components, ArduPilot parameter, PX4 parameter.
const GROUPS: [(&str, [Component; 2], &str, &str); 4] = [
    (
        "horizontal velocity",
        [Component::VelN, Component::VelE],
        "EK3_VELNE_M_NSE",
        "EKF2_GPS_V_NOISE",
    ),
    (
        "vertical velocity",
        [Component::VelD, Component::VelD],
        "EK3_VELD_M_NSE",
        "EKF2_GPS_V_NOISE",
    ),
    (
        "horizontal position",
        [Component::PosN, Component::PosE],
        "EK3_POSNE_M_NSE",
        "EKF2_GPS_P_NOISE",
    ),
    (
        "vertical position",
        [Component::PosD, Component::PosD],
        "EK3_ALT_M_NSE",
        "EKF2_GPS_P_NOISE",
    ),
];

/// The balance rows for the groups that had innovations.
pub fn balance(sums: &[NoiseSums; Component::COUNT], params: &BTreeMap<String, f64>) -> Vec<BalanceRow> {
    GROUPS
        .iter()
        .filter_map(|(group, comps, ardupilot, px4)| {
            let mut s = sums[comps[0] as usize];
            if comps[1] != comps[0] {
                s.merge(&sums[comps[1] as usize]);
            }
            if s.samples == 0 {
                return None;
            }
            let n = s.samples as f64;
            let r_hat = (s.sum_e2 - s.sum_hph) / n;
            let measured_std = (r_hat > 0.0).then(|| r_hat.sqrt());
            let ekf_param = [*ardupilot, *px4]
                .iter()
                .find_map(|name| params.get(*name).map(|v| (name.to_string(), *v)));
            let ratio = match (&ekf_param, measured_std) {
                (Some((_, v)), Some(m)) => Some(v / m),
                _ => None,
            };
            Some(BalanceRow {
                group,
                samples: s.samples,
                measured_std,
                assumed_std: (s.sum_r / n).sqrt(),
                ekf_param,
                ratio,
                flagged: ratio.is_some_and(|r| !(1.0 / MAX_RATIO..=MAX_RATIO).contains(&r)),
            })
        })
        .collect()
}

impl BalanceRow {
    /// The sentence a flagged row gives.
    pub fn warning(&self) -> String {
        let (name, value) = self.ekf_param.clone().unwrap_or_default();
        format!(
            "the EKF assumes {} noise {name} = {value:.3} but the innovations measure {:.3} ({:.1}×): \
             its gain depends on the ratio of the accelerometer noise to this; set {name} to the \
             measured value together with the accelerometer parameter, or keep both",
            self.group,
            self.measured_std.unwrap_or(f64::NAN),
            self.ratio.unwrap_or(f64::NAN)
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn innovation_estimate_recovers_r_and_flags_a_threefold_setting() {
        // e = x + η with x ~ N(0, p) the prediction error (hPhᵀ = p) and η ~ N(0, r_true); the
        // filter assumes r = 0.01². r̂ = mean(e²) − p; 20 000 samples: rel. std of r̂ ≈
        // √(2/n)·(p + r)/r ≈ 2.6 %; accept 4σ on the std (half of that).
        let (p, r_true, r_assumed) = (0.02_f64.powi(2), 0.1_f64.powi(2), 0.01_f64.powi(2));
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let mut sums = [NoiseSums::default(); Component::COUNT];
        for _ in 0..20_000 {
            for c in [Component::VelN, Component::VelE] {
                let x: f64 = StandardNormal.sample(&mut rng);
                let eta: f64 = StandardNormal.sample(&mut rng);
                let e = x * p.sqrt() + eta * r_true.sqrt();
                sums[c as usize].push(e, p + r_assumed, r_assumed);
            }
        }
        let params = BTreeMap::from([("EK3_VELNE_M_NSE".to_string(), 0.3)]);
        let rows = balance(&sums, &params);
        assert_eq!(rows.len(), 1);
        let row = &rows[0];
        assert!(
            (row.measured_std.unwrap() / 0.1 - 1.0).abs() < 4.0 * 0.013 / 2.0 + 0.01,
            "{row:?}"
        );
        assert!((row.assumed_std - 0.01).abs() < 1e-12);
        assert!(row.flagged && (row.ratio.unwrap() - 3.0).abs() < 0.15);
        assert!(row.warning().contains("EK3_VELNE_M_NSE"));
        let px4 = balance(&sums, &BTreeMap::from([("EKF2_GPS_V_NOISE".to_string(), 0.15)]));
        assert!(!px4[0].flagged);
        assert!(balance(&sums, &BTreeMap::new())[0].ratio.is_none());
    }
}
