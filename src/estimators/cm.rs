//! The covariance-matching Kalman filter of Moghe, Zanetti and Akella ("Covariance Matching
//! Filter for IMU Error Estimation", AAS/AIAA 2018; method from CDC 2018).
//!
//! The filter is the ordinary Kalman filter ([`crate::kalman`]) run with the most recent positive
//! estimate Q̂_a. The estimate comes from raw measurements only, never from the filter:
//!
//! ```text
//! Y_k = [z_k; …; z_{k−p+1}] − M_a Δṽ          M_o = [H F^{p−1}; …; H F; H]   (full column rank)
//! 𝒵_k = M_o⁺ Y_k − F M_o⁺ Y_{k−1} − G Δṽ_{k−p}
//! Cov(𝒵) = Σ_j A_j Q_a A_jᵀ + Cov(𝒲) + Cov(ℰ)
//! ```
//!
//! With `p = 2` this is the paper's construction: `A₁ = −M_o⁺ M_v`, `A₂ = F M_o⁺ M_v − I`. Here
//! the noise that each 𝒵_k contains is written out source by source: every process-noise sample
//! ξ_j = −ν_j + Λ w_j of the `p` intervals involved and every measurement-noise sample of the
//! `p + 1` epochs involved gets its own coefficient matrix `C`, so
//! `Cov(𝒵_k) = Σ_a S_v,a M_a + D` with `M_a = Σ_j C_j ∂Q_a/∂S_v,a C_jᵀ` and
//! `D = Σ_j C_j Λ Q_b Λᵀ C_jᵀ + Σ_rows C_η r C_ηᵀ`. The cross terms of Cov(ℰ) (ℰ_k and ℰ_{k−1}
//! share η_{k−1}) are in `D` because one η sample has one coefficient. `p` is the smallest stack
//! that makes `M_o` full rank (2 for position-and-velocity feedback, 3 for position only).
//!
//! Q̂_a is the least-squares fit of `Σ_a S_v,a M_a` to `Ĉov(𝒵)_k − D` in the Frobenius norm:
//! `Σ_b ⟨M_a, M_b⟩ Ŝ_b = ⟨M_a, Ĉov(𝒵)_k − D⟩`. The sample covariance `Ĉov(𝒵)_k = (1/k) Σ 𝒵_i 𝒵_iᵀ` is
//! kept recursively; the normal equations are accumulated as sums over epochs, which is the same
//! fit when the model is constant and stays the natural one when it is not.
//!
//! **Time-varying T.** When the intervals differ (irregular feedback, real IMU sample times,
//! changing attitude) `M_o`, its pseudo-inverse and every `C` are rebuilt from the actual models of
//! the epochs in the stack, and each epoch contributes its own `⟨M_a,k, M_b,k⟩` and
//! `𝒵_kᵀ M_a,k 𝒵_k − ⟨M_a,k, D_k⟩` to the normal equations. With a constant model the work is
//! cached and only 𝒵_k is computed per epoch.
//!
//! **Standard error.** Ŝ is linear in `g_k = [𝒵_kᵀ M_a 𝒵_k − ⟨M_a, D⟩]_a`, and 𝒵_k is a moving
//! average over `p + 1` epochs, so `g_k` and `g_{k−l}` are independent beyond lag `p`. The
//! variance of Ŝ is `N⁻¹ Ω N⁻¹` with `N = Σ G_k` and `Ω = Σ_{|l|≤p} Σ_k r_k r_{k−l}ᵀ`,
//! `r_k = g_k − G_k Ŝ`, evaluated exactly at the current Ŝ from running sums of products.
#![allow(non_snake_case)]

use std::collections::VecDeque;

use nalgebra::{DMatrix, DVector, SMatrix, SVector};

use super::{EstimateError, Method, RowInnovation, Setup, SvEstimate, VrwEstimator};
use crate::kalman::KalmanState;
use crate::model::{Interval, Observation};

/// Relative singular-value tolerance below which M_o is treated as rank deficient.
const RANK_RTOL: f64 = 1e-10;

/// One epoch as the stack sees it: the interval that led to it (none for the first of a stack)
/// and its feedback.
#[derive(Debug, Clone)]
struct StackedEpoch<const N: usize, const A: usize> {
    interval: Option<Interval<N, A>>,
    obs: Observation<N>,
}

/// What the model-only part of 𝒵 depends on for one epoch: its interval without the input, and
/// its measurement rows.
type EpochGeometry<const N: usize, const A: usize> = (Option<Interval<N, A>>, Observation<N>);

/// The linear maps of one p-epoch window, depending only on the models (not the values).
#[derive(Debug, Clone)]
struct WindowMaps {
    /// M_o⁺ (N × rows).
    m_pinv: DMatrix<f64>,
    /// L_i (rows × N): how the process noise of the i-th interval inside the window (i = 1..p−1)
    /// reaches the stacked measurements.
    l_process: Vec<DMatrix<f64>>,
}

/// Everything about the noise of 𝒵_k that depends on the models only; recomputed when they change.
#[derive(Debug, Clone)]
struct ZModel<const N: usize, const A: usize> {
    /// Maps of the newer window (epochs s … k).
    newer: WindowMaps,
    /// M_a = ∂Cov(𝒵)/∂S_v,a.
    m: [SMatrix<f64, N, N>; A],
    /// ⟨M_a, D⟩_F.
    m_dot_d: [f64; A],
    /// ⟨M_a, M_b⟩_F.
    gram: SMatrix<f64, A, A>,
}

/// One epoch's contribution to the normal equations.
#[derive(Debug, Clone, Copy)]
struct Contribution<const A: usize> {
    g: SVector<f64, A>,
    gram: SMatrix<f64, A, A>,
}

/// Running sums of products of contributions `lag` epochs apart, for the standard error.
#[derive(Debug, Clone)]
struct LagSums<const A: usize> {
    /// Σ g_k g_{k−l}ᵀ.
    gg: SMatrix<f64, A, A>,
    /// Σ g_k[a] G_{k−l}[b, c], indexed [a][b][c].
    g_gram: [[[f64; A]; A]; A],
    /// Σ G_k[a, c] g_{k−l}[b], indexed [a][c][b].
    gram_g: [[[f64; A]; A]; A],
    /// Σ G_k[a, c] G_{k−l}[b, d], indexed [a][c][b][d].
    gram_gram: [[[[f64; A]; A]; A]; A],
}

impl<const A: usize> LagSums<A> {
    fn zero() -> Self {
        Self {
            gg: SMatrix::zeros(),
            g_gram: [[[0.0; A]; A]; A],
            gram_g: [[[0.0; A]; A]; A],
            gram_gram: [[[[0.0; A]; A]; A]; A],
        }
    }

    fn add(&mut self, now: &Contribution<A>, then: &Contribution<A>) {
        self.gg += now.g * then.g.transpose();
        for a in 0..A {
            for b in 0..A {
                for c in 0..A {
                    self.g_gram[a][b][c] += now.g[a] * then.gram[(b, c)];
                    self.gram_g[a][c][b] += now.gram[(a, c)] * then.g[b];
                    for d in 0..A {
                        self.gram_gram[a][c][b][d] += now.gram[(a, c)] * then.gram[(b, d)];
                    }
                }
            }
        }
    }

    /// Σ_k r_k r_{k−l}ᵀ with r = g − G s.
    fn residual_product(&self, s: &SVector<f64, A>) -> SMatrix<f64, A, A> {
        let mut out = self.gg;
        for a in 0..A {
            for b in 0..A {
                let mut acc = 0.0;
                for c in 0..A {
                    acc -= self.g_gram[a][b][c] * s[c] + self.gram_g[a][c][b] * s[c];
                    for d in 0..A {
                        acc += self.gram_gram[a][c][b][d] * s[c] * s[d];
                    }
                }
                out[(a, b)] += acc;
            }
        }
        out
    }
}

/// The covariance-matching filter for `A` axes with `N = 3·A` states.
#[derive(Debug, Clone)]
pub struct CovarianceMatching<const N: usize, const A: usize> {
    prior_std: SVector<f64, N>,
    filter: Option<KalmanState<N>>,
    /// Ŝ_v in use by the filter: the most recent positive estimate of each axis.
    s_v_in_use: [f64; A],
    /// Epochs needed to make M_o full rank; found at the first interval.
    p: Option<usize>,
    /// The last p + 1 epochs of the current stack.
    stack: VecDeque<StackedEpoch<N, A>>,
    /// Cache of the model-only part of 𝒵's covariance and the models it was built from.
    z_model: Option<(Vec<EpochGeometry<N, A>>, ZModel<N, A>)>,
    /// M_o⁺ Y of the previous epoch's window: the stacked estimate of x at its first epoch.
    prev_window_state: Option<SVector<f64, N>>,
    /// Recursive sample covariance (1/k) Σ 𝒵_i 𝒵_iᵀ and its count k.
    z_cov: SMatrix<f64, N, N>,
    z_count: u64,
    /// Normal equations Σ G_k and Σ g_k.
    normal: SMatrix<f64, A, A>,
    rhs: SVector<f64, A>,
    /// The contributions of the last p epochs of this stack, newest first.
    recent: VecDeque<Contribution<A>>,
    /// Lag-product sums, index = lag 0..=p.
    lags: Vec<LagSums<A>>,
    /// The last epoch's innovations, for the diagnostics.
    innovations: Vec<RowInnovation>,
}

impl<const N: usize, const A: usize> CovarianceMatching<N, A> {
    /// A filter that starts from `setup`'s initial Ŝ_v and prior.
    pub fn new(setup: &Setup<N, A>) -> Self {
        Self {
            prior_std: setup.prior_std,
            filter: None,
            s_v_in_use: setup.initial_s_v_m2s3,
            p: None,
            stack: VecDeque::new(),
            z_model: None,
            prev_window_state: None,
            z_cov: SMatrix::zeros(),
            z_count: 0,
            normal: SMatrix::zeros(),
            rhs: SVector::zeros(),
            recent: VecDeque::new(),
            lags: Vec::new(),
            innovations: Vec::new(),
        }
    }

    /// The least-squares Ŝ_v from all epochs so far, not yet restricted to positive values;
    /// `None` before the first 𝒵.
    pub fn raw_estimate(&self) -> Option<SVector<f64, A>> {
        if self.z_count == 0 {
            return None;
        }
        self.normal.cholesky().map(|c| c.solve(&self.rhs))
    }

    /// The recursive sample covariance (1/k) Σ 𝒵_i 𝒵_iᵀ and k.
    pub fn sample_covariance(&self) -> (SMatrix<f64, N, N>, u64) {
        (self.z_cov, self.z_count)
    }

    /// Number of epochs stacked to make M_o full rank, once known.
    pub fn stack_depth(&self) -> Option<usize> {
        self.p
    }

    /// Covariance of the raw estimate, N⁻¹ Ω N⁻¹.
    fn raw_covariance(&self, s: &SVector<f64, A>) -> Option<SMatrix<f64, A, A>> {
        let n_inv = self.normal.try_inverse()?;
        let mut omega = SMatrix::<f64, A, A>::zeros();
        for (lag, sums) in self.lags.iter().enumerate() {
            let o = sums.residual_product(s);
            omega += if lag == 0 { o } else { o + o.transpose() };
        }
        // Truncated lag sums can come out indefinite on very short records; the lag-0 term alone
        // is then the honest fallback.
        if (0..A).any(|a| omega[(a, a)] <= 0.0) {
            omega = self.lags.first()?.residual_product(s);
        }
        Some(n_inv * omega * n_inv)
    }

    fn find_stack_depth(interval: &Interval<N, A>, obs: &Observation<N>) -> Result<usize, EstimateError> {
        let mut rank = 0;
        for p in 2..=N + 1 {
            let epochs: Vec<_> = (0..p)
                .map(|i| StackedEpoch {
                    interval: (i > 0).then(|| interval.clone()),
                    obs: obs.clone(),
                })
                .collect();
            let rows: usize = epochs.iter().map(|e| e.obs.rows.len()).sum();
            if rows < N {
                continue;
            }
            let m_o = stacked_observability(&epochs);
            rank = m_o.rank(RANK_RTOL * m_o.norm());
            if rank == N {
                return Ok(p);
            }
        }
        Err(EstimateError::NotObservable {
            states: N,
            rank,
            max_stack: N + 1,
        })
    }

    /// Makes sure the cached model-only part matches the current `p + 1` epochs; false when the
    /// stack is not observable.
    fn refresh_z_model(&mut self) -> bool {
        let same = self.z_model.as_ref().is_some_and(|(key, _)| {
            key.len() == self.stack.len()
                && key
                    .iter()
                    .zip(&self.stack)
                    .all(|((iv, ob), e)| match (iv.as_ref(), e.interval.as_ref()) {
                        (None, None) => true,
                        (Some(a), Some(b)) => a.same_model(b),
                        _ => false,
                    } && ob.same_geometry(&e.obs))
        });
        if same {
            return true;
        }
        let stack = self.stack.make_contiguous();
        self.z_model = build_z_model(stack).map(|built| {
            let key = stack
                .iter()
                .map(|e| (e.interval.as_ref().map(Interval::without_input), e.obs.clone()))
                .collect();
            (key, built)
        });
        self.z_model.is_some()
    }

    /// Forms 𝒵_k once the stack holds `p + 1` epochs and learns from it.
    fn learn(&mut self) {
        let Some(p) = self.p else { return };
        if self.stack.len() < p {
            return;
        }
        let full = self.stack.len() == p + 1;
        let cached = full && self.refresh_z_model();
        let stack = self.stack.make_contiguous();
        let newer = &stack[stack.len() - p..];
        let y = stacked_values(newer) - stacked_known_input(newer);
        // M_o⁺ Y_k: the stacked estimate of the state at the window's first epoch.
        let x = match (&self.z_model, cached) {
            (Some((_, zm)), true) => Some(&zm.newer.m_pinv * &y),
            _ => {
                let m_o = stacked_observability(newer);
                let tol = RANK_RTOL * m_o.norm();
                m_o.pseudo_inverse(tol).ok().map(|pinv| pinv * &y)
            }
        };
        let Some(x) = x else {
            self.prev_window_state = None;
            return;
        };
        let newer_state = SVector::<f64, N>::from_iterator(x.iter().copied());
        if let (Some(older_state), true) = (self.prev_window_state, full) {
            let first = stack[1]
                .interval
                .as_ref()
                .expect("every epoch after the first has an interval");
            // 𝒵_k = M_o⁺ Y_k − F M_o⁺ Y_{k−1} − G Δṽ
            let z = newer_state - first.f * older_state - first.u;
            self.absorb(z);
        }
        self.prev_window_state = Some(newer_state);
    }

    fn absorb(&mut self, z: SVector<f64, N>) {
        let Some((_, zm)) = self.z_model.as_ref() else { return };
        self.z_count += 1;
        self.z_cov += (z * z.transpose() - self.z_cov) / self.z_count as f64;
        let g = SVector::<f64, A>::from_fn(|a, _| (z.transpose() * zm.m[a] * z)[0] - zm.m_dot_d[a]);
        let now = Contribution { g, gram: zm.gram };
        let _ = zm;
        self.normal += now.gram;
        self.rhs += now.g;
        let p = self.p.unwrap_or(2);
        if self.lags.len() != p + 1 {
            self.lags = (0..=p).map(|_| LagSums::zero()).collect();
        }
        self.lags[0].add(&now, &now);
        for (lag, then) in self.recent.iter().enumerate() {
            self.lags[lag + 1].add(&now, then);
        }
        self.recent.push_front(now);
        self.recent.truncate(p);
        if let Some(s) = self.raw_estimate() {
            for a in 0..A {
                if s[a] > 0.0 && s[a].is_finite() {
                    self.s_v_in_use[a] = s[a];
                }
            }
        }
    }
}

impl<const N: usize, const A: usize> VrwEstimator<N, A> for CovarianceMatching<N, A> {
    fn step(&mut self, interval: Option<&Interval<N, A>>, obs: &Observation<N>) -> Result<(), EstimateError> {
        let mut filter = match (self.filter.clone(), interval) {
            (Some(mut f), Some(iv)) => {
                f.predict_interval(iv, &self.s_v_in_use);
                f
            }
            _ => KalmanState::from_first_observation(obs, &self.prior_std),
        };
        let fresh = self.filter.is_none() || interval.is_none();
        // Reuse the buffer; a refused epoch leaves it empty.
        let mut innovations = std::mem::take(&mut self.innovations);
        innovations.clear();
        if !fresh {
            for (i, row) in obs.rows.iter().enumerate() {
                innovations.push(RowInnovation::of(row, filter.update_scalar(row, i)?));
            }
        }
        self.innovations = innovations;
        self.filter = Some(filter);

        if let (None, Some(iv)) = (self.p, interval) {
            self.p = Some(Self::find_stack_depth(iv, obs)?);
        }
        if interval.is_none() {
            self.stack.clear();
            self.prev_window_state = None;
            self.recent.clear();
        }
        self.stack.push_back(StackedEpoch {
            interval: interval.cloned(),
            obs: obs.clone(),
        });
        if let Some(p) = self.p {
            while self.stack.len() > p + 1 {
                self.stack.pop_front();
            }
            // The oldest epoch's interval lies outside the window; dropping it keeps the cache
            // key to what the window depends on.
            if self.stack.len() == p + 1 {
                self.stack[0].interval = None;
            }
        }
        self.learn();
        Ok(())
    }

    fn restart(&mut self) {
        self.filter = None;
        self.stack.clear();
        self.prev_window_state = None;
        self.recent.clear();
    }

    fn s_v(&self) -> [SvEstimate; A] {
        let std = self
            .raw_estimate()
            .and_then(|s| self.raw_covariance(&s))
            .map(|c| SVector::<f64, A>::from_fn(|a, _| c[(a, a)].max(0.0).sqrt()))
            .unwrap_or(SVector::repeat(f64::INFINITY));
        std::array::from_fn(|a| SvEstimate {
            s_v_m2s3: self.s_v_in_use[a],
            std_m2s3: std[a],
        })
    }

    fn state(&self) -> &KalmanState<N> {
        self.filter.as_ref().expect("state() is called after the first step")
    }

    fn method(&self) -> Method {
        Method::Cm
    }

    fn innovations(&self) -> &[RowInnovation] {
        &self.innovations
    }
}

/// Stacks `window` (oldest first) into `M_o`: rows newest first, columns the state at the
/// window's first epoch.
fn stacked_observability<const N: usize, const A: usize>(window: &[StackedEpoch<N, A>]) -> DMatrix<f64> {
    let rows: usize = window.iter().map(|e| e.obs.rows.len()).sum();
    let mut m_o = DMatrix::<f64>::zeros(rows, N);
    let mut phi = SMatrix::<f64, N, N>::identity();
    let mut row = rows;
    for (i, e) in window.iter().enumerate() {
        if i > 0 {
            phi = e
                .interval
                .as_ref()
                .expect("every epoch after a window's first has an interval")
                .f
                * phi;
        }
        row -= e.obs.rows.len();
        for (r, ob) in e.obs.rows.iter().enumerate() {
            m_o.row_mut(row + r).copy_from(&(ob.h.transpose() * phi));
        }
    }
    m_o
}

/// The known part `M_a Δṽ` of the stacked measurements of `window`, stacked like
/// [`stacked_observability`].
fn stacked_known_input<const N: usize, const A: usize>(window: &[StackedEpoch<N, A>]) -> DVector<f64> {
    let rows: usize = window.iter().map(|e| e.obs.rows.len()).sum();
    let mut known = DVector::<f64>::zeros(rows);
    let mut d = SVector::<f64, N>::zeros();
    let mut row = rows;
    for (i, e) in window.iter().enumerate() {
        if i > 0 {
            let iv = e
                .interval
                .as_ref()
                .expect("every epoch after a window's first has an interval");
            d = iv.f * d + iv.u;
        }
        row -= e.obs.rows.len();
        for (r, ob) in e.obs.rows.iter().enumerate() {
            known[row + r] = ob.h.dot(&d);
        }
    }
    known
}

/// The measured values of `window`, stacked newest first like [`stacked_observability`].
fn stacked_values<const N: usize, const A: usize>(window: &[StackedEpoch<N, A>]) -> DVector<f64> {
    let values: Vec<f64> = window
        .iter()
        .rev()
        .flat_map(|e| e.obs.rows.iter().map(|r| r.z))
        .collect();
    DVector::from_vec(values)
}

/// Row offset (in a window stacked newest first) of each epoch of `window`.
fn row_offsets<const N: usize, const A: usize>(window: &[StackedEpoch<N, A>]) -> Vec<usize> {
    let mut offsets = vec![0; window.len()];
    let mut row = 0;
    for i in (0..window.len()).rev() {
        offsets[i] = row;
        row += window[i].obs.rows.len();
    }
    offsets
}

fn window_maps<const N: usize, const A: usize>(window: &[StackedEpoch<N, A>]) -> Option<WindowMaps> {
    let m_o = stacked_observability(window);
    if m_o.rank(RANK_RTOL * m_o.norm()) < N {
        return None;
    }
    let rows = m_o.nrows();
    let m_pinv = {
        let tol = RANK_RTOL * m_o.norm();
        m_o.pseudo_inverse(tol)
    }
    .ok()?;
    let offsets = row_offsets(window);
    // Process noise of the interval into window epoch j (j ≥ 1) reaches epoch i ≥ j through
    // Φ(i, j) = F_i ⋯ F_{j+1}.
    let l_process = (1..window.len())
        .map(|j| {
            let mut l = DMatrix::<f64>::zeros(rows, N);
            let mut phi = SMatrix::<f64, N, N>::identity();
            for i in j..window.len() {
                if i > j {
                    phi = window[i].interval.as_ref().expect("interval").f * phi;
                }
                for (r, ob) in window[i].obs.rows.iter().enumerate() {
                    l.row_mut(offsets[i] + r).copy_from(&(ob.h.transpose() * phi));
                }
            }
            l
        })
        .collect();
    Some(WindowMaps { m_pinv, l_process })
}

fn to_static<const N: usize>(m: &DMatrix<f64>) -> SMatrix<f64, N, N> {
    SMatrix::<f64, N, N>::from_fn(|i, j| m[(i, j)])
}

/// Builds the noise model of 𝒵_k from the `p + 1` epochs `stack` (oldest first).
fn build_z_model<const N: usize, const A: usize>(stack: &[StackedEpoch<N, A>]) -> Option<ZModel<N, A>> {
    let p = stack.len() - 1;
    let older = window_maps(&stack[..p])?;
    let newer = window_maps(&stack[1..])?;
    let f1 = stack[1].interval.as_ref()?.f;
    let f1_d = DMatrix::<f64>::from_fn(N, N, |i, j| f1[(i, j)]);
    let older_pinv = &f1_d * &older.m_pinv;

    let mut m = [SMatrix::<f64, N, N>::zeros(); A];
    let mut d = SMatrix::<f64, N, N>::zeros();
    // Process noise of the interval into stack epoch j = 1..p.
    for (j, epoch) in stack.iter().enumerate().skip(1) {
        let mut c = DMatrix::<f64>::zeros(N, N);
        if j == 1 {
            c += DMatrix::<f64>::identity(N, N);
        }
        // In the newer window (stack epochs 1..=p) this interval is its (j−1)-th.
        if j >= 2 {
            c += &newer.m_pinv * &newer.l_process[j - 2];
        }
        // In the older window (stack epochs 0..p) it is the j-th.
        if j < p {
            c -= &older_pinv * &older.l_process[j - 1];
        }
        let c = to_static::<N>(&c);
        let iv = epoch.interval.as_ref()?;
        for (m_a, shape) in m.iter_mut().zip(&iv.q_a_shape) {
            *m_a += c * shape * c.transpose();
        }
        d += c * iv.q_b * c.transpose();
    }
    // Measurement noise of stack epochs 0..=p: one coefficient per sample, so the samples the two
    // windows share get their cross terms.
    let older_offsets = row_offsets(&stack[..p]);
    let newer_offsets = row_offsets(&stack[1..]);
    for (i, e) in stack.iter().enumerate() {
        for (r, ob) in e.obs.rows.iter().enumerate() {
            let mut c = SVector::<f64, N>::zeros();
            if i >= 1 {
                let col = newer.m_pinv.column(newer_offsets[i - 1] + r);
                c += SVector::<f64, N>::from_iterator(col.iter().copied());
            }
            if i < p {
                let col = older_pinv.column(older_offsets[i] + r);
                c -= SVector::<f64, N>::from_iterator(col.iter().copied());
            }
            d += c * c.transpose() * ob.r;
        }
    }
    let m_dot_d = std::array::from_fn(|a| m[a].dot(&d));
    let gram = SMatrix::<f64, A, A>::from_fn(|a, b| m[a].dot(&m[b]));
    Some(ZModel {
        newer,
        m,
        m_dot_d,
        gram,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{BiasModel, STATES_PER_AXIS};
    use nalgebra::{Matrix3, SMatrix};

    const T: f64 = 0.1;
    const R_POS: f64 = 1e-8;
    const R_VEL: f64 = 1e-6;

    fn bias() -> BiasModel {
        BiasModel::from_step_variance(3600.0, 5.55e-11, T)
    }

    fn epoch(first: bool, pos_only: bool) -> StackedEpoch<3, 1> {
        let pos = [Some((0.0, R_POS))];
        let vel = [(!pos_only).then_some((0.0, R_VEL))];
        StackedEpoch {
            interval: (!first).then(|| Interval::<3, 1>::published(T, &[0.0], &[bias()])),
            obs: Observation::pos_vel(&pos, &vel),
        }
    }

    #[test]
    fn position_and_velocity_need_two_epochs_position_alone_three() {
        let iv = Interval::<3, 1>::published(T, &[0.0], &[bias()]);
        let pv = epoch(false, false).obs;
        let p = epoch(false, true).obs;
        assert_eq!(CovarianceMatching::<3, 1>::find_stack_depth(&iv, &pv).unwrap(), 2);
        assert_eq!(CovarianceMatching::<3, 1>::find_stack_depth(&iv, &p).unwrap(), 3);
        // Velocity alone never determines position.
        let v = Observation {
            rows: vec![crate::model::ScalarObs::of_state(1, 0.0, R_VEL)],
        };
        let err = CovarianceMatching::<3, 1>::find_stack_depth(&iv, &v).unwrap_err();
        assert!(
            matches!(err, EstimateError::NotObservable { states: 3, rank: 2, .. }),
            "{err}"
        );
    }

    #[test]
    fn stacked_observability_is_hf_over_h() {
        // M_o = [HF; H] for the published H = [[1,0,0],[0,1,0]].
        let window = [epoch(true, false), epoch(false, false)];
        let m_o = stacked_observability(&window);
        let F = crate::model::axis_transition(T, 3600.0);
        let expected = [F.row(0), F.row(1)];
        for (r, row) in expected.iter().enumerate() {
            for c in 0..3 {
                assert!((m_o[(r, c)] - row[c]).abs() < 1e-15);
            }
        }
        assert_eq!(
            m_o.fixed_view::<2, 3>(2, 0),
            nalgebra::Matrix2x3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
        );
        assert_eq!(m_o.rank(1e-12), STATES_PER_AXIS);
    }

    /// The paper's closed forms for p = 2, computed independently of the per-source construction:
    /// A₁ = −M_o⁺ M_v, A₂ = F M_o⁺ M_v − I, Cov(𝒲) = Λ Q_b Λᵀ (M_w = 0 as H does not see the
    /// bias), and ℰ_k = M_o⁺ E_k − F M_o⁺ E_{k−1} with E_k, E_{k−1} sharing η_{k−1}.
    #[test]
    fn noise_model_matches_the_published_closed_forms() {
        let stack = [epoch(true, false), epoch(false, false), epoch(false, false)];
        let zm = build_z_model(&stack).unwrap();

        let F = crate::model::axis_transition(T, 3600.0);
        let H = nalgebra::Matrix2x3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0);
        let mut m_o = SMatrix::<f64, 4, 3>::zeros();
        m_o.fixed_view_mut::<2, 3>(0, 0).copy_from(&(H * F));
        m_o.fixed_view_mut::<2, 3>(2, 0).copy_from(&H);
        let pinv = (m_o.transpose() * m_o).try_inverse().unwrap() * m_o.transpose();
        let mut m_v = SMatrix::<f64, 4, 3>::zeros();
        m_v.fixed_view_mut::<2, 3>(0, 0).copy_from(&H);
        let A1 = -pinv * m_v;
        let A2 = F * pinv * m_v - Matrix3::identity();
        let q = crate::model::axis_accel_noise_shape(T);
        let m_expected = A1 * q * A1.transpose() + A2 * q * A2.transpose();
        assert!(
            (zm.m[0] - m_expected).norm() <= 1e-9 * m_expected.norm(),
            "{} vs {}",
            zm.m[0],
            m_expected
        );

        let R = nalgebra::Matrix2::new(R_POS, 0.0, 0.0, R_VEL);
        let top = pinv.fixed_view::<3, 2>(0, 0).into_owned();
        let bottom = pinv.fixed_view::<3, 2>(0, 2).into_owned();
        let (c0, c1, c2) = (top, bottom - F * top, -F * bottom);
        let cov_e = c0 * R * c0.transpose() + c1 * R * c1.transpose() + c2 * R * c2.transpose();
        let mut cov_w = Matrix3::zeros();
        cov_w[(2, 2)] = bias().step_variance_m2s4(T);
        let d_expected = cov_e + cov_w;
        let d_dot = zm.m[0].dot(&d_expected);
        assert!((zm.m_dot_d[0] - d_dot).abs() <= 1e-9 * d_dot.abs());
        assert!((zm.gram[(0, 0)] - m_expected.norm_squared()).abs() <= 1e-9 * m_expected.norm_squared());
    }

    /// With unequal intervals every 𝒵 has its own model; a Monte Carlo of the model itself must
    /// give E[𝒵ᵀ M 𝒵] − ⟨M, D⟩ = S ⟨M, M⟩ for that one epoch (per-epoch exactness is what keeps
    /// the estimate unbiased and its standard error honest).
    #[test]
    fn time_varying_noise_model_is_exact_for_one_epoch() {
        use rand::{SeedableRng, rngs::StdRng};
        use rand_distr::{Distribution, StandardNormal};
        let (s_v, r_pos, r_vel): (f64, f64, f64) = (1e-2, 1e-4, 1e-4);
        let bias = [BiasModel {
            tau_s: 100.0,
            sigma_ss_mps2: 1e-2,
        }];
        let dts = [0.07, 0.13];
        let intervals: Vec<Interval<3, 1>> = dts.iter().map(|dt| Interval::published(*dt, &[0.0], &bias)).collect();
        let mut rng = StdRng::seed_from_u64(17);
        let mut normal = move || -> f64 { StandardNormal.sample(&mut rng) };
        let reps = 40_000;
        let (mut sum_g, mut sum_g2) = (0.0, 0.0);
        let mut model = None;
        for _ in 0..reps {
            let setup = Setup {
                initial_s_v_m2s3: [s_v],
                prior_std: SVector::<f64, 3>::new(1.0, 1.0, 1e-2),
            };
            let mut cm = CovarianceMatching::<3, 1>::new(&setup);
            let mut x = SVector::<f64, 3>::zeros();
            for k in 0..3 {
                if k > 0 {
                    let iv = &intervals[k - 1];
                    let q = iv.process_noise(&[s_v]);
                    let l = q.cholesky().map(|c| c.l()).unwrap_or_else(|| {
                        // Q is singular in the bias-free directions; factor the (r, v) block and the bias apart.
                        let mut l = SMatrix::<f64, 3, 3>::zeros();
                        let rv = q.fixed_view::<2, 2>(0, 0).into_owned().cholesky().unwrap().l();
                        l.fixed_view_mut::<2, 2>(0, 0).copy_from(&rv);
                        l[(2, 2)] = q[(2, 2)].sqrt();
                        l
                    });
                    x = iv.f * x + l * SVector::<f64, 3>::from_fn(|_, _| normal());
                }
                let obs = Observation::pos_vel(
                    &[Some((x[0] + r_pos.sqrt() * normal(), r_pos))],
                    &[Some((x[1] + r_vel.sqrt() * normal(), r_vel))],
                );
                cm.step((k > 0).then(|| &intervals[k - 1]), &obs).unwrap();
            }
            let zm = cm.z_model.as_ref().map(|(_, m)| m.clone()).unwrap();
            let (zz, count) = cm.sample_covariance();
            assert_eq!(count, 1);
            let g = zm.m[0].dot(&zz) - zm.m_dot_d[0];
            sum_g += g;
            sum_g2 += g * g;
            model = Some(zm);
        }
        let zm = model.unwrap();
        let mean = sum_g / reps as f64;
        let sd = (sum_g2 / reps as f64 - mean * mean).sqrt();
        let expected = s_v * zm.gram[(0, 0)];
        assert!(
            (mean - expected).abs() < 4.0 * sd / (reps as f64).sqrt(),
            "E[g] = {mean:e} ± {:e}, model {expected:e}",
            sd / (reps as f64).sqrt()
        );
    }
}
