//! Held-out check: the S_v fitted on the first part of the record, frozen, tested by the NIS of a
//! filter run on the rest.
//!
//! The record's length is not known online, so frozen filters start at checkpoints c_j = c₀·1.5^j
//! epochs, each with the estimate in force then, and run to the end; at most [`LIVE_FILTERS`] of
//! them are kept (the newest). The report uses the one whose checkpoint is nearest to
//! [`FIT_FRACTION`] of the epochs seen, so about the last third is held out (between 1/4 and
//! 4/9 of the record, by the spacing of the checkpoints). The frozen filter is the ordinary
//! estimator's own model when it offers a frozen copy of itself
//! ([`VrwEstimator::frozen_copy`]: `ml` and `mlx`, whose `mlx` copy keeps its estimated feedback
//! noise, Gauss–Markov and tilt states), else the ordinary Kalman filter of [`crate::kalman`]
//! with the white model, initialised like the estimators' (at the first epoch of each stack from
//! the observation and the prior). Either way its innovations are what the estimator would have
//! produced had it stopped learning at the checkpoint: testing `mlx`'s S_v with the white model
//! would refuse every flight whose feedback error `mlx` models.
//!
//! **The frozen value is itself uncertain.** A relative error ε of the frozen Ŝ_v moves the
//! held-out NIS by ≈ −c·ε, with c = mean((s − r)/s) the share of the innovation variance that the
//! state's uncertainty (driven by S_v) makes up. The acceptance interval therefore uses
//! Var(mean) = 2(1 + 2Σρ²)/n + (c·σ_ln)², σ_ln the largest relative standard error of Ŝ_v at the
//! freeze; without that term seeded good flights were refused about twice as often as the level
//! says.

use std::collections::BTreeMap;

use nalgebra::SVector;
use serde::Serialize;

use super::Component;
use super::nis::{NisAccumulator, NisResult};
use crate::estimators::{SvEstimate, VrwEstimator};
use crate::kalman::KalmanState;
use crate::model::{Interval, Observation};

/// Fraction of the record fitted before the held-out part.
pub const FIT_FRACTION: f64 = 2.0 / 3.0;
/// Frozen filters kept at once.
pub const LIVE_FILTERS: usize = 3;
/// Ratio between successive checkpoints.
const CHECKPOINT_RATIO: f64 = 1.5;

/// A copy of the estimator that no longer learns.
pub type FrozenEstimator<const N: usize, const A: usize> = Box<dyn VrwEstimator<N, A> + Send>;

struct Frozen<const N: usize, const A: usize> {
    start_epoch: u64,
    s_v_m2s3: [f64; A],
    /// Largest relative standard error of the frozen Ŝ_v.
    rel_std: f64,
    /// The estimator's own model, frozen; `None`: the white model in `kf`.
    model: Option<FrozenEstimator<N, A>>,
    kf: Option<KalmanState<N>>,
    nis: [NisAccumulator; Component::COUNT],
    /// Σ (s − r)/s per component.
    state_share: [f64; Component::COUNT],
}

/// The held-out NIS of the chosen split.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HeldOutResult {
    /// Epoch at which S_v was frozen.
    pub split_epoch: u64,
    /// Epochs after the split.
    pub held_out_epochs: u64,
    /// The frozen S_v per axis (m²/s³).
    pub frozen_s_v_m2s3: Vec<f64>,
    /// NIS per feedback component over the held-out part.
    pub nis: BTreeMap<Component, NisResult>,
}

impl<const N: usize, const A: usize> std::fmt::Debug for Frozen<N, A> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frozen")
            .field("start_epoch", &self.start_epoch)
            .field("s_v_m2s3", &self.s_v_m2s3)
            .field("own_model", &self.model.is_some())
            .finish_non_exhaustive()
    }
}

/// Frozen filters started at checkpoints.
#[derive(Debug)]
pub struct HeldOut<const N: usize, const A: usize> {
    prior_std: SVector<f64, N>,
    epochs: u64,
    next_checkpoint: f64,
    filters: Vec<Frozen<N, A>>,
}

impl<const N: usize, const A: usize> HeldOut<N, A> {
    /// Checks with filters started from `prior_std` as the estimators are; no checkpoint until
    /// [`HeldOut::start`] places the first (the estimator has converged).
    pub fn new(prior_std: SVector<f64, N>) -> Self {
        Self {
            prior_std,
            epochs: 0,
            next_checkpoint: f64::INFINITY,
            filters: Vec::with_capacity(LIVE_FILTERS + 1),
        }
    }

    /// Places the first checkpoint at epoch `first_checkpoint` (later ones follow at ×1.5).
    pub fn start(&mut self, first_checkpoint: u64) {
        self.next_checkpoint = first_checkpoint.max(self.epochs + 1) as f64;
    }

    /// One epoch as the estimator saw it; `estimate` gives the estimate in force after it (asked
    /// only at a checkpoint). The frozen filters use the white model.
    pub fn step(
        &mut self,
        interval: Option<&Interval<N, A>>,
        obs: &Observation<N>,
        estimate: impl FnOnce() -> [SvEstimate; A],
    ) {
        self.step_with_model(interval, obs, estimate, || None);
    }

    /// As [`HeldOut::step`], with `frozen_copy` giving (at a checkpoint) the estimator frozen
    /// in its own model, when it has one.
    pub fn step_with_model(
        &mut self,
        interval: Option<&Interval<N, A>>,
        obs: &Observation<N>,
        estimate: impl FnOnce() -> [SvEstimate; A],
        frozen_copy: impl FnOnce() -> Option<FrozenEstimator<N, A>>,
    ) {
        self.epochs += 1;
        for f in &mut self.filters {
            f.step(interval, obs, &self.prior_std);
        }
        if self.epochs as f64 >= self.next_checkpoint {
            self.next_checkpoint *= CHECKPOINT_RATIO;
            let estimate = estimate();
            let s_v_m2s3 = estimate.map(|e| e.s_v_m2s3);
            let rel_std = estimate.iter().map(|e| e.std_m2s3 / e.s_v_m2s3).fold(0.0, f64::max);
            if s_v_m2s3.iter().all(|s| s.is_finite() && *s > 0.0) && rel_std.is_finite() {
                self.filters.push(Frozen {
                    start_epoch: self.epochs,
                    s_v_m2s3,
                    rel_std,
                    model: frozen_copy(),
                    kf: None,
                    nis: Default::default(),
                    state_share: [0.0; Component::COUNT],
                });
                if self.filters.len() > LIVE_FILTERS {
                    self.filters.remove(0);
                }
            }
        }
    }

    /// The chain broke: every frozen filter starts its state again at the next epoch.
    pub fn restart(&mut self) {
        for f in &mut self.filters {
            f.kf = None;
            if let Some(m) = f.model.as_mut() {
                m.restart();
            }
        }
    }

    /// The check at level `alpha` per component, `sum_r2` giving each component's Σρ_k² for
    /// its effective sample size; `None` before a split has held-out data.
    pub fn result(&self, alpha: f64, sum_r2: impl Fn(Component) -> f64) -> Option<HeldOutResult> {
        let target = FIT_FRACTION * self.epochs as f64;
        let f = self
            .filters
            .iter()
            .filter(|f| f.nis.iter().any(|n| n.samples() > 0))
            .min_by(|a, b| {
                (a.start_epoch as f64 - target)
                    .abs()
                    .total_cmp(&(b.start_epoch as f64 - target).abs())
            })?;
        Some(HeldOutResult {
            split_epoch: f.start_epoch,
            held_out_epochs: self.epochs - f.start_epoch,
            frozen_s_v_m2s3: f.s_v_m2s3.to_vec(),
            nis: Component::ALL
                .iter()
                .filter_map(|&c| {
                    let n = f.nis[c as usize];
                    let share = f.state_share[c as usize] / n.samples().max(1) as f64;
                    n.result_with_extra_variance(sum_r2(c), (share * f.rel_std).powi(2), alpha)
                        .map(|r| (c, r))
                })
                .collect(),
        })
    }
}

impl<const N: usize, const A: usize> Frozen<N, A> {
    fn step(&mut self, interval: Option<&Interval<N, A>>, obs: &Observation<N>, prior_std: &SVector<f64, N>) {
        if let Some(model) = self.model.as_mut() {
            if model.step(interval, obs).is_err() {
                // The frozen model cannot process this epoch: start over at the next one.
                model.restart();
                return;
            }
            for row in model.innovations() {
                if let Some(c) = row.state.and_then(Component::of_state) {
                    let inn = row.innovation;
                    self.nis[c as usize].push(inn.e, inn.s);
                    self.state_share[c as usize] += (inn.s - row.r) / inn.s;
                }
            }
            return;
        }
        let (Some(kf), Some(iv)) = (self.kf.as_mut(), interval) else {
            self.kf = Some(KalmanState::from_first_observation(obs, prior_std));
            return;
        };
        let mut next = kf.clone();
        next.predict_interval(iv, &self.s_v_m2s3);
        let mut rows = Vec::with_capacity(obs.rows.len());
        for (i, row) in obs.rows.iter().enumerate() {
            match next.update_scalar(row, i) {
                Ok(inn) => rows.push((row.h.iter().position(|v| *v == 1.0), inn, row.r)),
                Err(_) => {
                    // The frozen model cannot process this epoch: start over at the next one.
                    self.kf = None;
                    return;
                }
            }
        }
        *kf = next;
        for (state, inn, r) in rows {
            if let Some(c) = state.and_then(Component::of_state) {
                self.nis[c as usize].push(inn.e, inn.s);
                self.state_share[c as usize] += (inn.s - r) / inn.s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::BiasModel;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    /// One axis: random-walk velocity with PSD `s_true`, position and velocity measured.
    fn record(s_true: f64, epochs: usize, seed: u64) -> Vec<(Interval<3, 1>, Observation<3>)> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let dt = 0.1;
        let bias = [BiasModel {
            tau_s: 1e6,
            sigma_ss_mps2: 1e-9,
        }];
        let (pos_std, vel_std) = (0.05, 0.03);
        let (mut p, mut v) = (0.0, 0.0);
        (0..epochs)
            .map(|_| {
                let n: f64 = StandardNormal.sample(&mut rng);
                let dv = n * (s_true * dt).sqrt();
                // Integrated white noise inside the interval: position gains the exact share.
                let m: f64 = StandardNormal.sample(&mut rng);
                let dp_extra = dv * dt / 2.0 + m * (s_true * dt.powi(3) / 12.0).sqrt();
                p += v * dt + dp_extra;
                v += dv;
                let e1: f64 = StandardNormal.sample(&mut rng);
                let e2: f64 = StandardNormal.sample(&mut rng);
                let obs = Observation::pos_vel(
                    &[Some((p + pos_std * e1, pos_std * pos_std))],
                    &[Some((v + vel_std * e2, vel_std * vel_std))],
                );
                (Interval::published(dt, &[0.0], &bias), obs)
            })
            .collect()
    }

    fn run(s_frozen: f64, s_true: f64) -> HeldOutResult {
        let data = record(s_true, 3000, 21);
        let mut h = HeldOut::<3, 1>::new(SVector::repeat(1.0));
        h.start(600);
        for (k, (iv, obs)) in data.iter().enumerate() {
            h.step((k > 0).then_some(iv), obs, || {
                [SvEstimate {
                    s_v_m2s3: s_frozen,
                    std_m2s3: 0.0,
                }]
            });
        }
        h.result(0.01, |_| 0.0).unwrap()
    }

    #[test]
    fn the_right_s_v_passes_and_a_tenfold_wrong_one_fails() {
        let good = run(1e-3, 1e-3);
        // Checkpoints 600, 900, 1350, 2025 (the last three kept); 2/3 of 3000 is nearest 2025.
        assert_eq!((good.split_epoch, good.held_out_epochs), (2025, 975));
        assert_eq!(good.nis.len(), 2);
        assert!(good.nis.iter().all(|(_, r)| r.pass), "{good:?}");
        let bad = run(1e-2, 1e-3);
        assert!(bad.nis.iter().any(|(_, r)| !r.pass), "{bad:?}");
    }
}
