//! Shadows: the means of the `mlx` filter at other feedback latencies, run with the gains of one
//! full estimator ([`crate::pipeline::latency`] profiles the latency with them).
//!
//! # Why the gains can be shared
//!
//! For a given θ the Kalman covariance recursion — P, the gains K and the innovation variances
//! s — depends on the interval lengths, the attitude history (through F and Q) and the
//! reported accuracies, not on the measured values. Chains at feedback latencies d and d′ see
//! the same feedback samples over intervals of the same length; what differs is the IMU input
//! over the shifted intervals (u, and the attitude in F). A shadow therefore runs the mean alone,
//!
//! ```text
//! x⁻ = F x + u                     (its own interval: F and u at its latency; the augmented
//!                                   entries of F — φ, tilt coupling — from the full filter)
//! e  = z − hᵀx⁻,   x⁺ = x⁻ + K e   (each row: K, s of the full filter for the same sample)
//! ℓ  = −½ Σ (ln 2πs + e²/s)
//! ```
//!
//! at ≈ 1/50 of an epoch of the full estimator. Its ℓ is the likelihood of the data at latency
//! d under the full filter's θ and covariance: a conditional profile, equal to the full
//! filter's own ℓ at the same latency, and a pseudo-likelihood elsewhere (the covariance of the
//! full filter ignores the small change of attitude over the shift). Latency is a parameter of
//! the mean and θ one of the covariance, so for Gaussian innovations their cross information is
//! zero at the optimum: conditioning on θ̂ leaves the curvature in d (and so σ_d) as the joint
//! likelihood has it, and following the latency estimate with the full filter is coordinate
//! ascent towards the joint maximum. The profile's batch-means σ (see `latency`) covers what
//! the pseudo-likelihood misses.
//!
//! # Synchronisation
//!
//! A shadow starts unsynchronised. At a gain record that starts a stack (the full filter's
//! first epoch after a restart) it starts as the full filter did (the same prior mean, then the
//! rows with their gains and its own z), keeping its own slow error states (GPS position error,
//! tilt leak) as the full filter keeps its own across a restart. A shadow whose own stream broke while the full
//! filter's did not (a fine chain placed mid-stream) starts from the full filter's x⁻ moved by
//! the latency difference δ = d_full − d (r += δ v, v += δ Δv/T) and withholds its likelihood
//! for [`RESYNC_EPOCHS`] epochs, while the remaining error of that start decays.

use nalgebra::{SMatrix, SVector};

use super::{BASE_AXES, GP, Row, TILT, TILT_AXES, V};
use crate::model::{Interval, Observation, POS, STATES_PER_AXIS, VEL};

/// What a shadow's mean needs of an interval: its length, the base F and the IMU input u.
#[derive(Debug, Clone, PartialEq)]
pub struct MeanInput<const N: usize> {
    /// Length of the interval (s).
    pub dt_s: f64,
    /// State transition F of the base states.
    pub f: SMatrix<f64, N, N>,
    /// Known effect of the accelerometer input, G Δṽ.
    pub u: SVector<f64, N>,
}

impl<const N: usize> MeanInput<N> {
    /// The mean part of an estimator's interval.
    pub fn of<const A: usize>(iv: &Interval<N, A>) -> Self {
        Self {
            dt_s: iv.dt_s,
            f: iv.f,
            u: iv.u,
        }
    }
}

/// Epochs a shadow started from the full filter's moved state contributes no likelihood.
pub const RESYNC_EPOCHS: usize = 50;

/// What a shadow needs of one epoch of the full filter: recorded by
/// [`super::ExtendedMl::record_gains`].
#[derive(Debug, Clone, PartialEq)]
pub struct EpochGains {
    /// The epoch started a stack: `prior` is the start and the rows carry no likelihood.
    pub(super) first: bool,
    /// The augmented entries of F beyond the base block (Gauss–Markov φ, tilt coupling).
    pub(super) extras: Vec<(usize, usize, f64)>,
    /// x before the rows: x̂⁻, or the start of a stack.
    pub(super) prior: V,
    /// Per row: the index of its first nonzero h entry (a check that the rows correspond), K, s.
    pub(super) rows: Vec<(usize, V, f64)>,
}

impl EpochGains {
    pub(super) fn start(prior: V) -> Self {
        Self {
            first: true,
            extras: Vec::new(),
            prior,
            rows: Vec::with_capacity(6),
        }
    }

    pub(super) fn push_row(&mut self, row: &Row, gain: V, s: f64) {
        self.rows.push((row_key(row), gain, s));
    }

    /// True when this epoch started a stack of the full filter.
    pub fn starts_stack(&self) -> bool {
        self.first
    }
}

fn row_key(row: &Row) -> usize {
    if row.dense.is_some() || row.len == 0 {
        usize::MAX
    } else {
        row.idx[0]
    }
}

/// The mean of the `mlx` filter at another latency, run with a full filter's gains; see the
/// module documentation.
#[derive(Debug, Clone, PartialEq)]
pub struct MlxShadow<const N: usize, const A: usize> {
    x: V,
    synced: bool,
    /// Epochs whose likelihood is still withheld after a moved start.
    withhold: usize,
}

impl<const N: usize, const A: usize> Default for MlxShadow<N, A> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize, const A: usize> MlxShadow<N, A> {
    /// An unsynchronised shadow.
    pub fn new() -> Self {
        Self {
            x: V::zeros(),
            synced: false,
            withhold: 0,
        }
    }

    /// A shadow at the augmented state `x` (the full filter's, at the same latency).
    pub(super) fn at(x: V) -> Self {
        Self {
            x,
            synced: true,
            withhold: 0,
        }
    }

    /// Whether the shadow follows a full filter.
    pub fn is_synced(&self) -> bool {
        self.synced
    }

    /// Its own stream broke (a gap, a restart, a missing gain record): it waits for the next
    /// record to start again.
    pub fn desync(&mut self) {
        self.synced = false;
    }

    /// One epoch: `interval` (its own; `None` at the start of its stream) and `obs` for the
    /// feedback sample whose full-filter epoch `gains` recorded; `lead_s` = d_full − d. Returns
    /// the epoch's log-likelihood when it counts.
    pub fn step(
        &mut self,
        interval: Option<&MeanInput<N>>,
        obs: &Observation<N>,
        gains: &EpochGains,
        lead_s: f64,
    ) -> Option<f64> {
        let rows: Vec<Row> = obs.rows.iter().map(|o| Row::new(&o.h, o.z, o.r, A)).collect();
        if rows.len() != gains.rows.len() || rows.iter().zip(&gains.rows).any(|(r, g)| row_key(r) != g.0) {
            // Not the rows the gains are for (a source change): start again at the next record.
            self.synced = false;
            return None;
        }
        let counts = match (gains.first, self.synced, interval) {
            (true, synced, _) => {
                // The full filter's start: the prior mean, with the slow error states it carried
                // over its restart. A shadow that was following carries its own instead (they
                // are what its latency has learned: the tilt leak in particular absorbs what is
                // left of a latency error, so the full chain's are wrong at another latency and
                // would decay only over their τ).
                let own = self.x;
                self.x = gains.prior;
                if synced {
                    for i in (GP..GP + BASE_AXES).chain(TILT..TILT + TILT_AXES) {
                        self.x[i] = own[i];
                    }
                }
                self.withhold = 0;
                false
            }
            (false, true, Some(iv)) => {
                self.predict(iv, gains);
                true
            }
            (false, false, Some(iv)) => {
                self.x = moved::<N, A>(&gains.prior, iv, lead_s);
                self.withhold = RESYNC_EPOCHS;
                false
            }
            (false, _, None) => {
                self.synced = false;
                return None;
            }
        };
        let mut ll = 0.0;
        for (row, (_, k, s)) in rows.iter().zip(&gains.rows) {
            let e = row.z - row.dot(&self.x);
            self.x += k * e;
            ll -= 0.5 * ((2.0 * std::f64::consts::PI * s).ln() + e * e / s);
        }
        if !(ll.is_finite() && self.x.iter().all(|v| v.is_finite())) {
            self.synced = false;
            return None;
        }
        self.synced = true;
        if !counts {
            return None;
        }
        if self.withhold > 0 {
            self.withhold -= 1;
            return None;
        }
        Some(ll)
    }

    /// x⁻ = F x + u: the base block from `iv`, the augmented entries from the full filter.
    fn predict(&mut self, iv: &MeanInput<N>, gains: &EpochGains) {
        let mut next = V::zeros();
        let base = iv.f * self.x.fixed_rows::<N>(0) + iv.u;
        next.fixed_rows_mut::<N>(0).copy_from(&base);
        for &(i, j, f) in &gains.extras {
            next[i] += f * self.x[j];
        }
        self.x = next;
    }
}

/// The full filter's x⁻ at latency d_full moved to d = d_full − `lead_s`: the state then
/// describes the vehicle `lead_s` later, r += δ v and v += δ a with a = Δv/T of the interval.
fn moved<const N: usize, const A: usize>(x: &V, iv: &MeanInput<N>, lead_s: f64) -> V {
    let mut out = *x;
    for j in 0..A.min(BASE_AXES) {
        let o = STATES_PER_AXIS * j;
        let accel = if iv.dt_s > 0.0 { iv.u[o + VEL] / iv.dt_s } else { 0.0 };
        out[o + POS] += lead_s * x[o + VEL];
        out[o + VEL] += lead_s * accel;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::mlx::ExtendedMl;
    use crate::estimators::{Setup, VrwEstimator};
    use crate::model::BiasModel;
    use rand::SeedableRng;
    use rand::rngs::StdRng;
    use rand_distr::{Distribution, Normal};

    /// A three-axis record with a varying input and noisy position and velocity rows.
    fn record(epochs: usize, seed: u64) -> Vec<(Interval<9, 3>, Observation<9>)> {
        let mut rng = StdRng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 1.0).expect("valid normal");
        let bias = [BiasModel {
            tau_s: 3600.0,
            sigma_ss_mps2: 0.01,
        }; 3];
        (0..epochs)
            .map(|k| {
                let dv = [0.01 * (k as f64 * 0.1).sin(), 0.02 * (k as f64 * 0.03).cos(), -0.005];
                let iv = Interval::published(0.1, &dv, &bias);
                let pos: Vec<_> = (0..3).map(|_| Some((0.5 * noise.sample(&mut rng), 0.25))).collect();
                let vel: Vec<_> = (0..3).map(|_| Some((0.1 * noise.sample(&mut rng), 0.01))).collect();
                (iv, Observation::pos_vel(&pos, &vel))
            })
            .collect()
    }

    fn setup() -> Setup<9, 3> {
        let mut prior = nalgebra::SVector::<f64, 9>::zeros();
        for j in 0..3 {
            prior[3 * j] = 100.0;
            prior[3 * j + 1] = 10.0;
            prior[3 * j + 2] = 0.01;
        }
        Setup {
            initial_s_v_m2s3: [3e-3; 3],
            prior_std: prior,
        }
    }

    /// At the full filter's own latency a shadow is the full filter's mean: the same state and
    /// the same log-likelihood every epoch, while θ moves under it. It starts at a stack start
    /// (the first epoch, a restart of the full filter) like the full filter; after its own stream
    /// broke it starts from the full filter's state (here not moved: the same latency) and
    /// withholds its likelihood for `RESYNC_EPOCHS`.
    #[test]
    fn a_shadow_at_the_same_latency_reproduces_the_full_filter() {
        let data = record(400, 7);
        let mut full = ExtendedMl::new(&setup());
        full.record_gains();
        let mut shadow = MlxShadow::<9, 3>::new();
        let mut compared = 0;
        for (k, (iv, obs)) in data.iter().enumerate() {
            let interval = (k > 0 && k != 300).then_some(iv);
            if k == 300 {
                full.restart();
            }
            if k == 100 {
                shadow.desync();
            }
            let before = full.total_log_likelihood();
            full.step(interval, obs).expect("epoch");
            let gains = full.gains().expect("recorded").clone();
            assert_eq!(gains.starts_stack(), k == 0 || k == 300, "epoch {k}");
            let mean = interval.map(MeanInput::of);
            let ll = shadow.step(mean.as_ref(), obs, &gains, 0.0);
            assert!(shadow.is_synced(), "epoch {k}");
            let x = full.state().x;
            let dx = (shadow.x.fixed_rows::<9>(0) - x).amax();
            assert!(dx <= 1e-9 * x.amax().max(1.0), "epoch {k}: state differs by {dx}");
            let withheld = (100..=100 + RESYNC_EPOCHS).contains(&k);
            if gains.starts_stack() || withheld {
                assert_eq!(ll, None, "epoch {k}");
                continue;
            }
            let (ll, want) = (ll.expect("a likelihood"), full.total_log_likelihood() - before);
            assert!(
                (ll - want).abs() <= 1e-9 * want.abs().max(1.0),
                "epoch {k}: {ll} vs {want}"
            );
            compared += 1;
        }
        assert_eq!(compared, 400 - 2 - (RESYNC_EPOCHS + 1));
    }

    /// A shadow that lost its stream while the full filter went on starts from the full filter's
    /// state moved by the latency difference and withholds its likelihood meanwhile.
    #[test]
    fn a_shadow_started_mid_stream_withholds_its_likelihood() {
        let data = record(120, 3);
        let mut full = ExtendedMl::new(&setup());
        full.record_gains();
        let mut shadow = MlxShadow::<9, 3>::new();
        let mut counted = 0;
        for (k, (iv, obs)) in data.iter().enumerate() {
            let interval = (k > 0).then_some(iv);
            full.step(interval, obs).expect("epoch");
            if k < 10 {
                continue;
            }
            let gains = full.gains().expect("recorded").clone();
            let mean = interval.map(MeanInput::of);
            let ll = shadow.step(mean.as_ref(), obs, &gains, 0.02);
            assert!(shadow.is_synced());
            counted += usize::from(ll.is_some());
            assert_eq!(ll.is_some(), k >= 10 + 1 + RESYNC_EPOCHS, "epoch {k}");
        }
        assert_eq!(counted, 120 - 11 - RESYNC_EPOCHS);
    }
}
