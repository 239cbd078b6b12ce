//! Extended online maximum likelihood (`--method mlx`): S_v estimated jointly with what real
//! feedback does: its white noise (scale of the reported R, horizontal and vertical, position and
//! velocity), a time-correlated GPS velocity error, a slow GPS position error, and the gravity a
//! slightly wrong attitude leaks into the horizontal axes.
//!
//! # Why a separate method
//!
//! `ml` stays the white-noise model on the Cramér–Rao bound ([`crate::crlb`] is its oracle).
//! `mlx` holds that model as a special case (every added σ → 0, every R scale → 1) and costs more
//! (17 states, 15 parameters). It takes the same [`Interval`] and [`Observation`] as every other
//! estimator ([`VrwEstimator`]) and augments them itself, so ingestion does not change.
//!
//! # Model
//!
//! Augmented state (`M = 17`): the base states `[r_j, v_j, b_j]` of up to 3 axes (indices 0–8,
//! unused ones stay zero), then
//!
//! ```text
//! ε_v,j  (9–11)   GPS velocity error of navigation axis j, first-order Gauss–Markov (north
//!                 and east share σ, τ; down has its own: a receiver's vertical velocity is
//!                 noisier and differently correlated, and on real ArduCopter logs one shared
//!                 σ, τ let the vertical misfit leak into the horizontal axes)
//! ε_p,j  (12–14)  GPS position error of navigation axis j, first-order Gauss–Markov (slow)
//! ζ_j    (15–16)  horizontal acceleration error from attitude error, j = north, east
//! ```
//!
//! Per interval of length T (the base F, u, Q come from the [`Interval`]):
//!
//! ```text
//! ε ← φ ε + w,   φ = e^(−T/τ),   Var w = (1 − φ²) σ²                    (each Gauss–Markov state)
//! v_j ← v_j − T ζ_j,   r_j ← r_j − (T²/2) ζ_j                            (ζ acts like a NED bias)
//! position row:  z = r_j + ε_p,j + η,   Var η = κ_pos · r_reported
//! velocity row:  z = v_j + ε_v,j + η,   Var η = κ_vel · r_reported
//! ```
//!
//! Horizontal (axes 0, 1) and vertical (axis 2) rows have their own κ. The receiver's accuracy
//! fields (or the configured defaults) only give r_reported: the starting point and the shape of
//! R over time, never its level.
//!
//! **Attitude error: tilt states, not the body bias.** A tilt error δθ leaks `g × δθ` (0.3° ≈
//! 0.05 m/s²) into the north/east acceleration. It is fixed in the navigation frame, not in the
//! body: a yawing vehicle turns a body-axis bias under it, so the existing body bias states (with
//! their configured σ_ss, τ) would see a rotating error and model it poorly. ζ is a NED-frame
//! Gauss–Markov state whose σ and τ are estimated.
//!
//! **Correlated errors: states, not measurement differencing.** Differencing (z'_k = z_k −
//! φ z_{k−1}, h' = h F − φ h) keeps the state small but is exact only with every row present at
//! every epoch, makes the differenced noise correlated with the process noise (Bryson &
//! Henrikson 1968), and puts φ(τ) into the measurement equation; the six scalar states need
//! none of that, and with F sparse their propagation is cheap. The white model is the special
//! case σ → 0, where the states stay at zero.
//!
//! # Parameters and sensitivities
//!
//! θ (all logarithms, so every parameter stays positive): `ln S_v,a` (3), `ln κ_pos,h`,
//! `ln κ_pos,v`, `ln κ_vel,h`, `ln κ_vel,v`, `ln σ_εv²`, `ln τ_εv` (horizontal), `ln σ_εp²`,
//! `ln τ_εp`, `ln σ_ζ²`, `ln τ_ζ`, then the vertical `ln σ_εv²`, `ln τ_εv`. The recursion is that of [`crate::estimators::ml`] (Gupta & Mehra 1974;
//! Ljung & Söderström 1983: score, Gauss–Newton information, forgetting profile, step applied
//! as `p ← p (1 + Δ)`), generalised to parameters in F and R (`'` = ∂/∂θ_a):
//!
//! ```text
//! predict:  x'⁻ = F x' + F' x,            P'⁻ = F P' Fᵀ + F' P Fᵀ + F P F'ᵀ + Q'
//! row h:    s = hᵀPh + r,  s' = hᵀP'h + r',  e' = −hᵀx',  K = Ph/s,  K' = (P'h − K s')/s
//! update:   x'⁺ = x' + K e' + K' e,       P'⁺ = P' − K yᵀ − y Kᵀ,  y = P'h − s' K/2
//! ∂φ/∂ln τ = φ T/τ,  ∂Q_ε/∂ln σ² = Q_ε,  ∂Q_ε/∂ln τ = −2 φ² (T/τ) σ²,  ∂r/∂ln κ = r
//! ```
//!
//! At the start of a stack the Gauss–Markov states take their stationary variance σ² (so
//! `∂P₀/∂ln σ² = σ²` there) and the first epoch's rows are applied as an ordinary update without
//! likelihood, so the correlated error is not mistaken for the state.
//!
//! **Cost.** F is sparse (≈ 30–60 of 289 entries): `F M Fᵀ` is computed as two sparse products
//! (`2 · nnz · M` multiply-adds instead of `2 M³`) in buffers the estimator keeps, measurement
//! rows touch one or two states, and each P' takes its symmetric rank-two update
//! `P' − K yᵀ − y Kᵀ` on its upper triangle only (mirrored once per epoch). The filter with its
//! 15 sensitivities (≈ 37 kB) is double-buffered: an epoch is computed into the spare buffer,
//! which becomes the filter when the epoch is accepted, so a refused epoch still leaves the
//! estimator as it was without a copy per epoch. An epoch runs the filter's rows first and
//! then the sensitivities one parameter at a time (prediction and every row), which is the same
//! arithmetic in another order (`ExtendedMl::update_rows`). Parameters not estimated carry no
//! sensitivity work (the frozen held-out copies run the 17-state filter alone). `benches/ml.rs`
//! measures the epoch (`mlx_step_3_axes`; it was 44 µs before the sparse products, 23.8 µs
//! with them, which left the results equal to ≈ 1e-14 relative).
//!
//! **Slow parameters' P' refreshed every k-th epoch.** The prediction and row updates of the
//! P' are ≈ 95 % of an epoch (`perf`, issue 21), and the eight Gauss–Markov σ² and τ move
//! slowly. Once [`MlxOptions::slow_sensitivity_after`] epochs have run in full (θ no longer
//! moves fast), their P'_a is propagated only every
//! [`MlxOptions::slow_sensitivity_every`]-th epoch (the parameters take turns, so every epoch
//! costs about the same; default 8), from the value of its last refresh: the recursion is a
//! contraction toward the same fixed point, taken in fewer steps. In between, each row's
//! `P'_a h` and `hᵀ P'_a h` are those of the last refresh, while x'_a, the gain derivative,
//! the score and the information use this epoch's gain and innovation. An epoch whose rows
//! differ from the last refresh's (a missing row, another source) refreshes. S_v, the R scales
//! and every parameter before the warm-up keep the full recursion. Against the full recursion
//! on seeded 20-minute flights with every effect (`mlx/tests.rs`, seeds 16–19): Ŝ_v moved by at
//! most 0.03 of its σ and σ by at most 0.3 % with k from 4 to 16 after 1000 epochs; without
//! the warm-up the same k moved Ŝ_v by up to 5 σ (a stale P' while θ still moves sends the
//! tilt leak and S_v, nearly confounded, to another optimum).
//!
//! **Identifiability.** With ideal data every σ shrinks toward zero, where its information
//! vanishes; the weak prior information R₀ keeps the Gauss–Newton system positive definite, so
//! the S_v standard error stays that of the white model plus what estimating the R scales costs.
//!
//! References: N. K. Gupta and R. K. Mehra, IEEE TAC 19(6), 1974; L. Ljung and T. Söderström,
//! *Theory and Practice of Recursive Identification*, MIT Press, 1983; A. Gelb (ed.), *Applied
//! Optimal Estimation*, MIT Press, 1974, §4.6 (shaping filters for coloured measurement noise).
//!
//! Symbol map: `x`, `p` = x̂, P; `dx[a]`, `dp[a]` = x̂'_a, P'_a; `theta` = θ; `info` = R_k;
//! `kappa` = κ.
#![allow(non_snake_case)]

use nalgebra::{SMatrix, SVector};

mod shadow;
pub use shadow::{EpochGains, MeanInput, MlxShadow};

use super::{EstimateError, Method, RowInnovation, Setup, SvEstimate, VrwEstimator};
use crate::kalman::{FilterError, Innovation, KalmanState};
use crate::model::{Interval, Observation, POS, STATES_PER_AXIS, VEL};

/// Number of augmented states.
pub const STATES: usize = 17;
/// Number of parameters.
pub const PARAMS: usize = 15;

const BASE_AXES: usize = 3;
const GV: usize = 9;
const GP: usize = 12;
const TILT: usize = 15;
/// Horizontal axes, which the tilt error reaches.
const TILT_AXES: usize = 2;
/// The first of the slow parameters (the Gauss–Markov σ² and τ, [`Param::VelGmVar`] on), whose
/// P' is refreshed every [`MlxOptions::slow_sensitivity_every`]-th epoch.
const FIRST_SLOW: usize = Param::VelGmVar.index();

type V = SVector<f64, STATES>;
type Mat = SMatrix<f64, STATES, STATES>;
type PVec = SVector<f64, PARAMS>;
type PMat = SMatrix<f64, PARAMS, PARAMS>;

/// The default [`MlxOptions::slow_sensitivity_every`].
pub const SLOW_SENSITIVITY_EVERY: u32 = 8;
/// The default [`MlxOptions::slow_sensitivity_after`].
pub const SLOW_SENSITIVITY_AFTER: u64 = 1000;

/// The parameters, by index into θ.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Param {
    /// ln S_v of accelerometer axis `a` (m²/s³).
    SV(usize),
    /// ln of the scale of the reported position variance, horizontal rows.
    PosScaleH,
    /// ln of the scale of the reported position variance, vertical rows.
    PosScaleV,
    /// ln of the scale of the reported velocity variance, horizontal rows.
    VelScaleH,
    /// ln of the scale of the reported velocity variance, vertical rows.
    VelScaleV,
    /// ln σ² of the Gauss–Markov velocity error, horizontal axes (m²/s²).
    VelGmVar,
    /// ln τ of the Gauss–Markov velocity error, horizontal axes (s).
    VelGmTau,
    /// ln σ² of the Gauss–Markov position error (m²).
    PosGmVar,
    /// ln τ of the Gauss–Markov position error (s).
    PosGmTau,
    /// ln σ² of the horizontal tilt-leak acceleration error (m²/s⁴).
    TiltVar,
    /// ln τ of the tilt-leak acceleration error (s).
    TiltTau,
    /// ln σ² of the Gauss–Markov velocity error, vertical axis (m²/s²).
    VelGmVarV,
    /// ln τ of the Gauss–Markov velocity error, vertical axis (s).
    VelGmTauV,
}

impl Param {
    /// Index of the parameter in θ.
    pub const fn index(self) -> usize {
        match self {
            Param::SV(a) => a,
            Param::PosScaleH => 3,
            Param::PosScaleV => 4,
            Param::VelScaleH => 5,
            Param::VelScaleV => 6,
            Param::VelGmVar => 7,
            Param::VelGmTau => 8,
            Param::PosGmVar => 9,
            Param::PosGmTau => 10,
            Param::TiltVar => 11,
            Param::TiltTau => 12,
            Param::VelGmVarV => 13,
            Param::VelGmTauV => 14,
        }
    }
}

/// Start and limits of one first-order Gauss–Markov error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GaussMarkovStart {
    /// Initial steady-state standard deviation (m/s, m or m/s²).
    pub sigma: f64,
    /// Initial correlation time (s).
    pub tau_s: f64,
    /// Range τ is kept in (s).
    pub tau_range_s: (f64, f64),
}

/// Which effects `mlx` models and how its recursion is tuned; the defaults are what
/// `--method mlx` uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MlxOptions {
    /// Estimate the four R scales κ (otherwise κ = 1: the reported noise is taken as truth).
    pub estimate_r: bool,
    /// The GPS velocity error (`None`: not modelled).
    pub vel_gm: Option<GaussMarkovStart>,
    /// The slow GPS position error (`None`: not modelled).
    pub pos_gm: Option<GaussMarkovStart>,
    /// The tilt leak (`None`: not modelled).
    pub tilt: Option<GaussMarkovStart>,
    /// Prior standard deviation of every logarithmic parameter but the τ's (R₀ = 1/σ²).
    pub prior_std_ln: f64,
    /// Prior standard deviation of ln τ.
    pub prior_std_ln_tau: f64,
    /// Largest change of any parameter's logarithm in one epoch.
    pub max_step_ln: f64,
    /// Forgetting 1 − λ₁ at the first epoch.
    pub forgetting_initial: f64,
    /// Decay λ₀ of the forgetting per epoch.
    pub forgetting_decay: f64,
    /// Keep θ fixed: the filter, likelihood, score and information still run.
    pub frozen: bool,
    /// The covariance sensitivities P' of the slow parameters (the Gauss–Markov σ² and τ) are
    /// propagated every this many epochs (1: every epoch, the full recursion); in between, each
    /// row's P' h is that of the last refresh and x' runs in full. See the module doc.
    pub slow_sensitivity_every: u32,
    /// Epochs of full recursion before the slow parameters' refreshes begin: while θ still
    /// moves fast, a stale P' sends it elsewhere (see the module doc).
    pub slow_sensitivity_after: u64,
}

impl Default for MlxOptions {
    fn default() -> Self {
        Self {
            estimate_r: true,
            vel_gm: Some(GaussMarkovStart {
                sigma: 0.05,
                tau_s: 1.0,
                tau_range_s: (0.1, 30.0),
            }),
            pos_gm: Some(GaussMarkovStart {
                sigma: 0.05,
                tau_s: 30.0,
                tau_range_s: (2.0, 1000.0),
            }),
            tilt: Some(GaussMarkovStart {
                sigma: 0.01,
                tau_s: 30.0,
                tau_range_s: (2.0, 1000.0),
            }),
            prior_std_ln: 2.0,
            prior_std_ln_tau: 1.0,
            max_step_ln: 0.5,
            forgetting_initial: 0.1,
            forgetting_decay: 0.99,
            frozen: false,
            slow_sensitivity_every: SLOW_SENSITIVITY_EVERY,
            slow_sensitivity_after: SLOW_SENSITIVITY_AFTER,
        }
    }
}

impl MlxOptions {
    /// The white-noise model: nothing but S_v is estimated and no error state is added (the
    /// special case `mlx` reduces to; it equals `ml` up to the first epoch's initialisation).
    pub fn white() -> Self {
        Self {
            estimate_r: false,
            vel_gm: None,
            pos_gm: None,
            tilt: None,
            ..Self::default()
        }
    }
}

/// A parameter estimate with its standard error (delta method from θ's covariance).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ValueStd {
    /// The value in use.
    pub value: f64,
    /// Its standard error; infinite before any data.
    pub std: f64,
}

/// One Gauss–Markov error's estimate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GaussMarkovEstimate {
    /// Steady-state standard deviation (m/s, m or m/s²).
    pub sigma: ValueStd,
    /// Correlation time (s).
    pub tau_s: ValueStd,
}

/// Everything `mlx` estimates besides S_v.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FeedbackModelEstimate {
    /// √κ: the factor by which the true white position noise exceeds the reported one, horizontal.
    pub pos_std_factor_h: ValueStd,
    /// The same, vertical.
    pub pos_std_factor_v: ValueStd,
    /// √κ for velocity, horizontal.
    pub vel_std_factor_h: ValueStd,
    /// √κ for velocity, vertical.
    pub vel_std_factor_v: ValueStd,
    /// The GPS velocity error of the horizontal axes, if modelled.
    pub vel_gm: Option<GaussMarkovEstimate>,
    /// The GPS velocity error of the vertical axis, if modelled (and the vertical axis is).
    pub vel_gm_v: Option<GaussMarkovEstimate>,
    /// The GPS position error, if modelled.
    pub pos_gm: Option<GaussMarkovEstimate>,
    /// The tilt-leak acceleration error, if modelled.
    pub tilt: Option<GaussMarkovEstimate>,
}

/// The nonzero entries (row, column, value) of a sparse F.
#[derive(Debug, Clone, Default)]
struct SparseF {
    entries: Vec<(usize, usize, f64)>,
    /// How many of `entries` are those of the base N × N block (the rest are the augmented
    /// states': Gauss–Markov φ and the tilt coupling).
    base_entries: usize,
}

impl SparseF {
    /// `out` = F M Fᵀ for symmetric M, symmetrised against round-off, with `t` = M Fᵀ left
    /// behind: T = M Fᵀ and C = (F M) Fᵀ = Tᵀ Fᵀ, each by column axpys (`nnz · M`
    /// multiply-adds each), in the caller's buffers.
    fn sandwich_into(&self, m: &Mat, t: &mut Mat, tt: &mut Mat, out: &mut Mat) {
        self.times_transpose_into(m, t);
        t.transpose_to(tt);
        self.times_transpose_into(tt, out);
        symmetrise(out);
    }

    /// The upper triangle (i ≤ j) of F M Fᵀ for symmetric M, into `out` (its lower triangle is
    /// left stale): as [`Self::sandwich_into`], with the second product restricted to the
    /// upper triangle and no symmetrising. For the sensitivities P', whose epoch reads only
    /// their upper triangles and mirrors them at its end.
    fn sandwich_upper_into(&self, m: &Mat, t: &mut Mat, tt: &mut Mat, out: &mut Mat) {
        self.times_transpose_into(m, t);
        t.transpose_to(tt);
        out.as_mut_slice().fill(0.0);
        let (src, dst) = (tt.as_slice(), out.as_mut_slice());
        for &(k, j, f) in &self.entries {
            let col = &src[j * STATES..j * STATES + k + 1];
            let out = &mut dst[k * STATES..k * STATES + k + 1];
            for (o, c) in out.iter_mut().zip(col) {
                *o += f * c;
            }
        }
    }

    /// `t` = M Fᵀ: column k is Σ_j F[k, j] M[:, j].
    fn times_transpose_into(&self, m: &Mat, t: &mut Mat) {
        t.as_mut_slice().fill(0.0);
        let (src, dst) = (m.as_slice(), t.as_mut_slice());
        for &(k, j, f) in &self.entries {
            let col = &src[j * STATES..(j + 1) * STATES];
            let out = &mut dst[k * STATES..(k + 1) * STATES];
            for (o, c) in out.iter_mut().zip(col) {
                *o += f * c;
            }
        }
    }

    /// F v.
    fn times(&self, v: &V) -> V {
        let mut out = V::zeros();
        for &(i, j, f) in &self.entries {
            out[i] += f * v[j];
        }
        out
    }
}

/// M ← (M + Mᵀ)/2 in place.
fn symmetrise(m: &mut Mat) {
    for j in 0..STATES {
        for i in 0..j {
            let v = (m[(i, j)] + m[(j, i)]) * 0.5;
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

/// The upper triangle (i ≤ j) of M ← M − K yᵀ − y Kᵀ, in one pass, each entry rounded as the
/// two rank-one updates (`ger`) in turn would leave it. The result is symmetric, so the lower
/// triangle is left stale and copied once per epoch ([`mirror_upper`]).
fn rank_two_downdate_upper(m: &mut Mat, k: &V, y: &V) {
    let (ks, ys) = (k.as_slice(), y.as_slice());
    for (j, col) in m.as_mut_slice().chunks_exact_mut(STATES).enumerate() {
        let (yj, kj) = (ys[j], ks[j]);
        for ((c, ki), yi) in col[..=j].iter_mut().zip(ks).zip(ys) {
            *c = (*c - ki * yj) - yi * kj;
        }
    }
}

/// Copies the upper triangle of M onto the lower one.
fn mirror_upper(m: &mut Mat) {
    for j in 0..STATES {
        for i in 0..j {
            m[(j, i)] = m[(i, j)];
        }
    }
}

/// Which class a measurement row belongs to.
#[derive(Debug, Clone, Copy, PartialEq)]
enum RowKind {
    /// Position of axis j.
    Pos(usize),
    /// Velocity of axis j.
    Vel(usize),
    /// Anything else: no error state, r as given.
    Other,
}

/// A sparse row's nonzero states, their number and their values' bits ([`Row::key`]).
type RowKey = ([usize; 2], usize, [u64; 2]);

/// One augmented measurement row: the nonzero entries of h, the reported r, and its class.
#[derive(Debug, Clone, Copy)]
struct Row {
    idx: [usize; 2],
    val: [f64; 2],
    len: usize,
    /// For rows with more than two nonzeros, the dense h.
    dense: Option<V>,
    z: f64,
    r_reported: f64,
    kind: RowKind,
}

impl Row {
    fn new<const N: usize>(h: &SVector<f64, N>, z: f64, r: f64, axes: usize) -> Self {
        let mut first = [usize::MAX; 2];
        let mut count = 0;
        for i in (0..N).filter(|i| h[*i] != 0.0) {
            if count < 2 {
                first[count] = i;
            }
            count += 1;
        }
        let nz = &first[..count.min(2)];
        let unit = count == 1 && h[nz[0]] == 1.0;
        let kind = match (unit, nz.first()) {
            (true, Some(&i)) if i / STATES_PER_AXIS < axes && i % STATES_PER_AXIS == POS => {
                RowKind::Pos(i / STATES_PER_AXIS)
            }
            (true, Some(&i)) if i / STATES_PER_AXIS < axes && i % STATES_PER_AXIS == VEL => {
                RowKind::Vel(i / STATES_PER_AXIS)
            }
            _ => RowKind::Other,
        };
        let mut row = Row {
            idx: [0; 2],
            val: [0.0; 2],
            len: 0,
            dense: None,
            z,
            r_reported: r,
            kind,
        };
        match kind {
            RowKind::Pos(j) | RowKind::Vel(j) => {
                let err = if matches!(kind, RowKind::Pos(_)) { GP } else { GV };
                row.idx = [nz[0], err + j];
                row.val = [1.0, 1.0];
                row.len = 2;
            }
            RowKind::Other if count <= 2 => {
                for (k, &i) in nz.iter().enumerate() {
                    row.idx[k] = i;
                    row.val[k] = h[i];
                }
                row.len = nz.len();
            }
            RowKind::Other => {
                let mut d = V::zeros();
                d.fixed_rows_mut::<N>(0).copy_from(h);
                row.dense = Some(d);
            }
        }
        row
    }

    /// What identifies the row between epochs (its nonzero states and their values); `None`
    /// for a dense row.
    fn key(&self) -> Option<RowKey> {
        self.dense
            .is_none()
            .then_some((self.idx, self.len, self.val.map(f64::to_bits)))
    }

    /// M h.
    fn apply(&self, m: &Mat) -> V {
        if let Some(d) = &self.dense {
            return m * d;
        }
        let mut out = V::zeros();
        for k in 0..self.len {
            out.axpy(self.val[k], &m.column(self.idx[k]), 1.0);
        }
        out
    }

    /// M h for a symmetric M of which only the upper triangle is current (a dense row needs M
    /// whole: its caller mirrors it first), into `out` (zero on entry).
    fn apply_upper_into(&self, m: &Mat, out: &mut V) {
        if let Some(d) = &self.dense {
            m.mul_to(d, out);
            return;
        }
        for k in 0..self.len {
            let (c, v) = (self.idx[k], self.val[k]);
            for i in 0..=c {
                out[i] += v * m[(i, c)];
            }
            for i in c + 1..STATES {
                out[i] += v * m[(c, i)];
            }
        }
    }

    /// hᵀ v.
    fn dot(&self, v: &V) -> f64 {
        if let Some(d) = &self.dense {
            return d.dot(v);
        }
        (0..self.len).map(|k| self.val[k] * v[self.idx[k]]).sum()
    }

    /// The parameter whose exponential scales this row's r.
    fn scale_param(&self, axes_vertical: usize) -> Option<Param> {
        match self.kind {
            RowKind::Pos(j) if j < axes_vertical => Some(Param::PosScaleH),
            RowKind::Pos(_) => Some(Param::PosScaleV),
            RowKind::Vel(j) if j < axes_vertical => Some(Param::VelScaleH),
            RowKind::Vel(_) => Some(Param::VelScaleV),
            RowKind::Other => None,
        }
    }
}

/// Per-epoch quantities that depend on θ.
#[derive(Debug, Clone, Copy)]
struct Resolved {
    s_v: [f64; BASE_AXES],
    /// κ for PosScaleH, PosScaleV, VelScaleH, VelScaleV.
    kappa: [f64; 4],
    /// (σ², τ) of velocity error, position error, tilt.
    gm: [(f64, f64); 4],
}

/// The augmented filter with its sensitivities (≈ 32 kB: kept boxed and double-buffered, so
/// an epoch neither copies nor allocates it).
#[derive(Debug, Clone)]
struct Filter {
    x: V,
    p: Mat,
    dx: [V; PARAMS],
    dp: [Mat; PARAMS],
}

impl Filter {
    fn zeros() -> Box<Self> {
        Box::new(Self {
            x: V::zeros(),
            p: Mat::zeros(),
            dx: [V::zeros(); PARAMS],
            dp: [Mat::zeros(); PARAMS],
        })
    }
}

/// Buffers of the prediction's sparse products (each overwritten whole when used).
#[derive(Debug, Clone)]
struct Work {
    /// P Fᵀ.
    pft: Mat,
    /// A transposed product.
    tt: Mat,
    /// P' Fᵀ.
    scratch: Mat,
}

/// Likelihood terms of one epoch.
#[derive(Debug, Clone, Copy)]
struct Terms {
    log_likelihood: f64,
    score: PVec,
    information: PMat,
}

impl Terms {
    fn zero() -> Self {
        Self {
            log_likelihood: 0.0,
            score: PVec::zeros(),
            information: PMat::zeros(),
        }
    }
}

/// What one row's filter update leaves for the sensitivities ([`ExtendedMl::update_rows`]).
#[derive(Debug, Clone, Copy)]
struct RowPass {
    row: Row,
    /// The prior gain P h / s.
    K: V,
    /// Innovation e and its variance s.
    e: f64,
    s: f64,
    /// The r used (κ · r_reported).
    r: f64,
    /// Index of the parameter scaling this row's r.
    scale: Option<usize>,
}

/// What the sensitivities' prediction needs of the filter's ([`ExtendedMl::predict`]): the
/// Gauss–Markov classes, ∂φ/∂ln τ, ∂Q/∂ln σ², ∂Q/∂ln τ per state and the previous x.
#[derive(Debug, Clone, Copy)]
struct Derivatives {
    classes: [(usize, usize, Param, Param, bool); 4],
    dphi: [f64; STATES],
    dq_var: [f64; STATES],
    dq_tau: [f64; STATES],
    x_prev: V,
}

/// The extended recursive maximum-likelihood estimator; see the module documentation.
#[derive(Debug, Clone)]
pub struct ExtendedMl<const N: usize, const A: usize> {
    options: MlxOptions,
    prior_std: SVector<f64, N>,
    filter: Option<Box<Filter>>,
    /// The buffer the next epoch is computed in (swapped with `filter` when it is accepted, so
    /// a refused epoch leaves the estimator as it was).
    spare: Option<Box<Filter>>,
    /// The filter before the last restart, whose slow error states the next stack keeps.
    carried: Option<Box<Filter>>,
    /// The base part of the filter, for [`VrwEstimator::state`].
    base: KalmanState<N>,
    theta: PVec,
    theta_min: PVec,
    theta_max: PVec,
    active: [bool; PARAMS],
    prior_info: PMat,
    info: PMat,
    forgetting: f64,
    rows_used: u64,
    last_log_likelihood: Option<f64>,
    /// The last epoch's innovations (full model: R scaled, error states included), for the
    /// diagnostics.
    innovations: Vec<RowInnovation>,
    /// The buffer the next epoch's innovations are collected in.
    innovations_spare: Vec<RowInnovation>,
    total_log_likelihood: f64,
    sparse: SparseF,
    /// Buffers of the prediction's products.
    work: Box<Work>,
    /// What shadows of this estimator need of its last epoch, when recorded
    /// ([`Self::record_gains`]): `Some(None)` while recording, before an epoch or after a
    /// refused one.
    gains: Option<Option<EpochGains>>,
    /// The current epoch's rows as the filter took them (a buffer reused every epoch).
    passes: Vec<RowPass>,
    /// The current epoch's (s'_a, e'_a) per row (a buffer reused every epoch).
    row_terms: Vec<(PVec, PVec)>,
    /// Epochs the sensitivities were run for (which slow parameters refresh when).
    sensitivity_epochs: u64,
    /// Per slow parameter, its last refresh's rows: (row key, P'_a h, hᵀ P'_a h).
    kept_rows: [Vec<(RowKey, V, f64)>; PARAMS],
}

/// Smallest and largest S_v (m²/s³), as in `ml`.
const S_V_RANGE: (f64, f64) = (super::ml::MIN_S_V_M2S3, super::ml::MAX_S_V_M2S3);
/// Range of the R scales κ.
pub const KAPPA_RANGE: (f64, f64) = (1e-4, 1e4);
/// Range of the Gauss–Markov variances (relative to their start).
const GM_VAR_RANGE: (f64, f64) = (1e-8, 1e4);

impl<const N: usize, const A: usize> ExtendedMl<N, A> {
    /// An estimator with the default options.
    pub fn new(setup: &Setup<N, A>) -> Self {
        Self::with_options(setup, MlxOptions::default())
    }

    /// An estimator with explicit options.
    pub fn with_options(setup: &Setup<N, A>, options: MlxOptions) -> Self {
        assert!(
            A <= BASE_AXES && N == STATES_PER_AXIS * A,
            "mlx needs 3 states per axis and at most 3 axes"
        );
        let mut theta = PVec::zeros();
        let mut lo = PVec::repeat(-1e3);
        let mut hi = PVec::repeat(1e3);
        let mut active = [false; PARAMS];
        let mut prior = PVec::repeat(1.0);
        let ln_prior = 1.0 / (options.prior_std_ln * options.prior_std_ln);
        let tau_prior = 1.0 / (options.prior_std_ln_tau * options.prior_std_ln_tau);
        for a in 0..A {
            theta[a] = setup.initial_s_v_m2s3[a].ln();
            (lo[a], hi[a]) = (S_V_RANGE.0.ln(), S_V_RANGE.1.ln());
            active[a] = true;
            prior[a] = ln_prior;
        }
        let horizontal_axes = A.min(TILT_AXES);
        let scales = [
            (Param::PosScaleH, horizontal_axes > 0),
            (Param::PosScaleV, A > TILT_AXES),
            (Param::VelScaleH, horizontal_axes > 0),
            (Param::VelScaleV, A > TILT_AXES),
        ];
        for (p, present) in scales {
            let i = p.index();
            (lo[i], hi[i]) = (KAPPA_RANGE.0.ln(), KAPPA_RANGE.1.ln());
            active[i] = options.estimate_r && present;
            prior[i] = ln_prior;
        }
        let gms = [
            (options.vel_gm, Param::VelGmVar, Param::VelGmTau),
            (
                options.vel_gm.filter(|_| A > TILT_AXES),
                Param::VelGmVarV,
                Param::VelGmTauV,
            ),
            (options.pos_gm, Param::PosGmVar, Param::PosGmTau),
            (options.tilt, Param::TiltVar, Param::TiltTau),
        ];
        for (gm, var, tau) in gms {
            let (iv, it) = (var.index(), tau.index());
            if let Some(g) = gm {
                let var0 = g.sigma * g.sigma;
                theta[iv] = var0.ln();
                (lo[iv], hi[iv]) = ((var0 * GM_VAR_RANGE.0).ln(), (var0 * GM_VAR_RANGE.1).ln());
                theta[it] = g.tau_s.ln();
                (lo[it], hi[it]) = (g.tau_range_s.0.ln(), g.tau_range_s.1.ln());
                active[iv] = true;
                active[it] = true;
                prior[iv] = ln_prior;
                prior[it] = tau_prior;
            }
        }
        let prior_info = PMat::from_diagonal(&prior);
        let mut sparse = SparseF::default();
        sparse.entries.reserve(STATES * 6);
        Self {
            options,
            prior_std: setup.prior_std,
            filter: None,
            spare: None,
            carried: None,
            base: KalmanState {
                x: SVector::zeros(),
                p: SMatrix::zeros(),
            },
            theta: theta.zip_zip_map(&lo, &hi, |t, l, h| t.clamp(l, h)),
            theta_min: lo,
            theta_max: hi,
            active,
            prior_info,
            info: prior_info,
            forgetting: options.forgetting_initial,
            rows_used: 0,
            last_log_likelihood: None,
            innovations: Vec::new(),
            innovations_spare: Vec::new(),
            total_log_likelihood: 0.0,
            sparse,
            work: Box::new(Work {
                pft: Mat::zeros(),
                tt: Mat::zeros(),
                scratch: Mat::zeros(),
            }),
            gains: None,
            passes: Vec::new(),
            row_terms: Vec::new(),
            sensitivity_epochs: 0,
            kept_rows: std::array::from_fn(|_| Vec::new()),
        }
    }

    /// Records, from the next epoch on, what [`MlxShadow`]s need of every epoch (its gains),
    /// readable with [`Self::gains`].
    pub fn record_gains(&mut self) {
        if self.gains.is_none() {
            self.gains = Some(None);
        }
    }

    /// The gains of the last epoch, if recorded and the epoch was taken.
    pub fn gains(&self) -> Option<&EpochGains> {
        self.gains.as_ref().and_then(Option::as_ref)
    }

    /// A shadow that continues from this estimator's current state (unsynchronised before the
    /// first epoch).
    pub fn shadow(&self) -> MlxShadow<N, A> {
        match &self.filter {
            Some(f) => MlxShadow::at(f.x),
            None => MlxShadow::new(),
        }
    }

    /// θ (logarithms of every parameter; see [`Param`]).
    pub fn theta(&self) -> PVec {
        self.theta
    }

    /// True when the parameter is estimated.
    pub fn is_active(&self, p: Param) -> bool {
        self.active[p.index()]
    }

    /// The accumulated (discounted) information in θ; its inverse is θ̂'s covariance.
    pub fn information(&self) -> PMat {
        self.info
    }

    /// The log-likelihood the last epoch added (at the θ then in use); `None` for a first epoch
    /// of a stack, which adds none.
    pub fn last_log_likelihood(&self) -> Option<f64> {
        self.last_log_likelihood
    }

    /// The log-likelihood summed over every epoch so far, each at the θ in use at its epoch.
    pub fn total_log_likelihood(&self) -> f64 {
        self.total_log_likelihood
    }

    /// Everything estimated besides S_v, with standard errors.
    pub fn feedback_model(&self) -> FeedbackModelEstimate {
        let var = self.theta_variance();
        let exp_half = |p: Param| {
            let i = p.index();
            let v = (0.5 * self.theta[i]).exp();
            ValueStd {
                value: v,
                std: if self.active[i] { 0.5 * v * var[i].sqrt() } else { 0.0 },
            }
        };
        let gm = |var_p: Param, tau_p: Param| {
            self.active[var_p.index()].then(|| {
                let t = tau_p.index();
                let tau = self.theta[t].exp();
                GaussMarkovEstimate {
                    sigma: exp_half(var_p),
                    tau_s: ValueStd {
                        value: tau,
                        std: tau * var[t].sqrt(),
                    },
                }
            })
        };
        FeedbackModelEstimate {
            pos_std_factor_h: exp_half(Param::PosScaleH),
            pos_std_factor_v: exp_half(Param::PosScaleV),
            vel_std_factor_h: exp_half(Param::VelScaleH),
            vel_std_factor_v: exp_half(Param::VelScaleV),
            vel_gm: gm(Param::VelGmVar, Param::VelGmTau),
            vel_gm_v: gm(Param::VelGmVarV, Param::VelGmTauV),
            pos_gm: gm(Param::PosGmVar, Param::PosGmTau),
            tilt: gm(Param::TiltVar, Param::TiltTau),
        }
    }

    /// Diagonal of θ̂'s covariance, R_k⁻¹; infinite before any data.
    fn theta_variance(&self) -> PVec {
        match (self.rows_used, self.info.cholesky()) {
            (1.., Some(chol)) => chol.inverse().diagonal().map(|v| v.max(0.0)),
            _ => PVec::repeat(f64::INFINITY),
        }
    }

    /// The first `A` entries of that diagonal (those of ln S_v), without the whole inverse:
    /// ‖L⁻¹ e_a‖² by forward substitution in the Cholesky factor. [`VrwEstimator::s_v`] is read
    /// at every epoch until the fit has burnt in, and the 15 × 15 inverse was ≈ 6 % of the
    /// default pipeline's per-epoch profile (issue 21).
    fn s_v_variance(&self) -> [f64; A] {
        let chol = match (self.rows_used, self.info.cholesky()) {
            (1.., Some(chol)) => chol,
            _ => return [f64::INFINITY; A],
        };
        let l = chol.l_dirty();
        std::array::from_fn(|a| {
            // L y = e_a: y is zero above a.
            let mut y = [0.0; PARAMS];
            y[a] = 1.0 / l[(a, a)];
            for i in a + 1..PARAMS {
                let s: f64 = (a..i).map(|k| l[(i, k)] * y[k]).sum();
                y[i] = -s / l[(i, i)];
            }
            y.iter().map(|v| v * v).sum::<f64>().max(0.0)
        })
    }

    fn resolved(&self) -> Resolved {
        let e = |p: Param| self.theta[p.index()].exp();
        Resolved {
            s_v: std::array::from_fn(|a| if a < A { self.theta[a].exp() } else { 0.0 }),
            kappa: [
                e(Param::PosScaleH),
                e(Param::PosScaleV),
                e(Param::VelScaleH),
                e(Param::VelScaleV),
            ],
            gm: [
                (e(Param::VelGmVar), e(Param::VelGmTau)),
                (e(Param::VelGmVarV), e(Param::VelGmTauV)),
                (e(Param::PosGmVar), e(Param::PosGmTau)),
                (e(Param::TiltVar), e(Param::TiltTau)),
            ],
        }
    }

    /// The Gauss–Markov classes in use: (first state, number of states, σ² parameter, τ parameter).
    fn gm_classes(&self) -> [(usize, usize, Param, Param, bool); 4] {
        let vel = self.options.vel_gm.is_some();
        [
            (GV, A.min(TILT_AXES), Param::VelGmVar, Param::VelGmTau, vel),
            (
                GV + TILT_AXES,
                A.saturating_sub(TILT_AXES),
                Param::VelGmVarV,
                Param::VelGmTauV,
                vel && A > TILT_AXES,
            ),
            (GP, A, Param::PosGmVar, Param::PosGmTau, self.options.pos_gm.is_some()),
            (
                TILT,
                A.min(TILT_AXES),
                Param::TiltVar,
                Param::TiltTau,
                self.options.tilt.is_some(),
            ),
        ]
    }

    fn rows(obs: &Observation<N>) -> impl Iterator<Item = Row> + '_ {
        obs.rows.iter().map(|o| Row::new(&o.h, o.z, o.r, A))
    }

    /// A filter at the start of a stack: the prior, then the first epoch's rows without likelihood.
    fn first(&mut self, obs: &Observation<N>) -> Result<Box<Filter>, FilterError> {
        let res = self.resolved();
        let mut f = Filter::zeros();
        for i in 0..N {
            f.p[(i, i)] = self.prior_std[i] * self.prior_std[i];
        }
        for (c, (start, n, var_p, _, on)) in self.gm_classes().into_iter().enumerate() {
            if !on {
                continue;
            }
            for i in start..start + n {
                f.p[(i, i)] = res.gm[c].0;
                // ∂σ²/∂ln σ² = σ².
                f.dp[var_p.index()][(i, i)] = res.gm[c].0;
            }
        }
        if let Some(old) = &self.carried {
            // A restart breaks the chain of intervals, not the receiver's slow position error
            // nor the attitude error: both outlive a short gap, so their estimates, variances
            // and sensitivities carry over (their cross terms with the re-initialised states
            // are dropped).
            for start in [GP, TILT] {
                for i in start..start + BASE_AXES.min(STATES - start) {
                    f.x[i] = old.x[i];
                    for a in 0..PARAMS {
                        f.dx[a][i] = old.dx[a][i];
                    }
                    for j in start..start + BASE_AXES.min(STATES - start) {
                        f.p[(i, j)] = old.p[(i, j)];
                        for a in 0..PARAMS {
                            f.dp[a][(i, j)] = old.dp[a][(i, j)];
                        }
                    }
                }
            }
        }
        let mut gains = self.gains.as_ref().map(|_| EpochGains::start(f.x));
        self.update_rows(&mut f, None, obs, &res, &mut Terms::zero())?;
        if let Some(g) = gains.as_mut() {
            for p in &self.passes {
                g.push_row(&p.row, p.K, p.s);
            }
        }
        if let (Some(slot), Some(g)) = (self.gains.as_mut(), gains) {
            *slot = Some(g);
        }
        Ok(f)
    }

    /// The augmented F (sparse, into `self.sparse`), u, Q and the derivatives of F and Q: the
    /// filter part of `f` (x, P) predicted over `iv` into `next`; what the sensitivities'
    /// prediction needs besides is returned ([`Self::predict_sensitivity`]).
    fn predict(&mut self, f: &Filter, next: &mut Filter, iv: &Interval<N, A>, res: &Resolved) -> Derivatives {
        let T = iv.dt_s;
        let classes = self.gm_classes();
        let entries = &mut self.sparse.entries;
        entries.clear();
        for i in 0..N {
            for j in 0..N {
                let v = iv.f[(i, j)];
                if v != 0.0 {
                    entries.push((i, j, v));
                }
            }
        }
        self.sparse.base_entries = entries.len();
        let mut q = Mat::zeros();
        q.fixed_view_mut::<N, N>(0, 0).copy_from(&iv.q_b);
        for a in 0..A {
            let mut view = q.fixed_view_mut::<N, N>(0, 0);
            view += iv.q_a_shape[a] * res.s_v[a];
        }
        // Derivatives: F' is diagonal on each Gauss–Markov class (∂φ/∂ln τ); Q' diagonal too.
        let mut d = Derivatives {
            classes,
            dphi: [0.0; STATES],
            dq_var: [0.0; STATES],
            dq_tau: [0.0; STATES],
            x_prev: f.x,
        };
        for (c, &(start, n, _, _, on)) in classes.iter().enumerate() {
            if !on {
                continue;
            }
            let (var, tau) = res.gm[c];
            let phi = (-T / tau).exp();
            let qv = -(-2.0 * T / tau).exp_m1() * var;
            for i in start..start + n {
                entries.push((i, i, phi));
                q[(i, i)] = qv;
                d.dphi[i] = phi * T / tau;
                d.dq_var[i] = qv;
                d.dq_tau[i] = -2.0 * phi * phi * (T / tau) * var;
            }
            if start == TILT {
                // v_j ← v_j − T ζ_j, r_j ← r_j − (T²/2) ζ_j.
                for j in 0..n {
                    let o = STATES_PER_AXIS * j;
                    entries.push((o + VEL, TILT + j, -T));
                    entries.push((o + POS, TILT + j, -0.5 * T * T));
                }
            }
        }
        let sp = &self.sparse;
        let mut u = V::zeros();
        u.fixed_rows_mut::<N>(0).copy_from(&iv.u);
        next.x = sp.times(&f.x) + u;
        // P Fᵀ is needed for the F' terms; F P Fᵀ = (F (P Fᵀ)) reuses it. The products overwrite
        // the buffers whole.
        let Work { pft, tt, .. } = &mut *self.work;
        sp.sandwich_into(&f.p, pft, tt, &mut next.p);
        next.p += q;
        d
    }

    /// The prediction of parameter `a`'s sensitivities x'_a, P'_a (of P'_a the upper triangle:
    /// the rows read no more, and [`Self::sensitivity_rows`] mirrors it at the epoch's end) from
    /// `f` into `next`, with the F and P Fᵀ that [`Self::predict`] left behind. Without
    /// `covariance`, P'_a is carried over as it was (a slow parameter between two refreshes,
    /// [`MlxOptions::slow_sensitivity_every`]) and only x'_a is predicted.
    #[allow(clippy::too_many_arguments)]
    fn predict_sensitivity(
        sp: &SparseF,
        work: &mut Work,
        a: usize,
        f: &Filter,
        next: &mut Filter,
        iv: &Interval<N, A>,
        res: &Resolved,
        d: &Derivatives,
        covariance: bool,
    ) {
        let Work { pft, tt, scratch } = work;
        let (dp, dx) = (&mut next.dp[a], &mut next.dx[a]);
        if covariance {
            sp.sandwich_upper_into(&f.dp[a], scratch, tt, dp);
        } else {
            dp.copy_from(&f.dp[a]);
        }
        *dx = sp.times(&f.dx[a]);
        match a {
            _ if a < A => {
                if covariance {
                    let mut view = dp.fixed_view_mut::<N, N>(0, 0);
                    view += iv.q_a_shape[a] * res.s_v[a];
                }
            }
            _ => {
                for &(start, n, var_p, tau_p, on) in &d.classes {
                    if !on {
                        continue;
                    }
                    if a == var_p.index() && covariance {
                        for i in start..start + n {
                            dp[(i, i)] += d.dq_var[i];
                        }
                    } else if a == tau_p.index() {
                        for i in start..start + n {
                            if covariance {
                                // F' P Fᵀ + F P F'ᵀ: row and column i of P Fᵀ scaled by ∂φ.
                                for k in 0..STATES {
                                    let v = d.dphi[i] * pft[(i, k)];
                                    dp[(i, k)] += v;
                                    dp[(k, i)] += v;
                                }
                                dp[(i, i)] += d.dq_tau[i];
                            }
                            dx[i] += d.dphi[i] * d.x_prev[i];
                        }
                    }
                }
            }
        }
    }

    /// An epoch's rows: first the filter's update by each row in turn (its likelihood added to
    /// `sum`, what the sensitivities need of it kept in `self.passes`), then, one parameter at a
    /// time, that parameter's prediction (when `prev` gives the epoch's start and its interval)
    /// and its updates by every row, and last each row's score and information terms.
    ///
    /// The sensitivities of a row read only the filter's prior gain and innovation of that row,
    /// never another parameter's sensitivities, so taking the parameters in the outer loop does
    /// the same arithmetic as taking the rows there (the results are identical to the bit) while
    /// one P'_a (2.3 kB) stays in the cache for its whole epoch instead of all fifteen (35 kB,
    /// more than a 32 kB L1) being swept once per row. Errors come in the order the rows would
    /// give them: a sensitivity that is not finite at a row before the filter's first refused row
    /// is reported first.
    fn update_rows(
        &mut self,
        f: &mut Filter,
        prev: Option<(&Filter, &Interval<N, A>, &Derivatives)>,
        obs: &Observation<N>,
        res: &Resolved,
        sum: &mut Terms,
    ) -> Result<(), FilterError> {
        let mut passes = std::mem::take(&mut self.passes);
        passes.clear();
        let mut refused = None;
        for (i, row) in Self::rows(obs).enumerate() {
            match self.filter_row(f, row, i, res, sum) {
                Ok(p) => passes.push(p),
                Err(e) => {
                    refused = Some(e);
                    break;
                }
            }
        }
        self.passes = passes;
        if self.active.iter().any(|a| *a) {
            self.sensitivity_rows(f, prev, res, sum)?;
        }
        refused.map_or(Ok(()), Err)
    }

    /// One scalar row's filter update: its log-likelihood (added to `sum`), x and P updated.
    fn filter_row(
        &self,
        f: &mut Filter,
        row: Row,
        index: usize,
        res: &Resolved,
        sum: &mut Terms,
    ) -> Result<RowPass, FilterError> {
        let scale = row.scale_param(A.min(TILT_AXES));
        let kappa = scale.map_or(1.0, |p| res.kappa[p.index() - Param::PosScaleH.index()]);
        let r = row.r_reported * kappa;
        let ph = row.apply(&f.p);
        let s = row.dot(&ph) + r;
        let e = row.z - row.dot(&f.x);
        if !s.is_finite() || !e.is_finite() {
            return Err(FilterError::NonFinite { what: "innovation" });
        }
        if s <= 0.0 {
            return Err(FilterError::NotPositiveDefinite { row: index, value: s });
        }
        let K = ph / s;
        let log_likelihood = -0.5 * ((2.0 * std::f64::consts::PI * s).ln() + e * e / s);
        if !log_likelihood.is_finite() {
            return Err(FilterError::NonFinite { what: "likelihood" });
        }
        f.x += K * e;
        f.p.ger(-1.0 / s, &ph, &ph, 1.0);
        sum.log_likelihood += log_likelihood;
        Ok(RowPass {
            row,
            K,
            e,
            s,
            r,
            scale: scale.map(Param::index),
        })
    }

    /// The sensitivity part of an epoch's rows (see [`Self::update_rows`]): per active
    /// parameter, its prediction from `prev`, then per row of `self.passes` the row's s'_a and
    /// e'_a and the updates of x'_a and of the upper triangle of P'_a, which is mirrored at the
    /// end; then each row's score and information terms, added to `sum`.
    fn sensitivity_rows(
        &mut self,
        f: &mut Filter,
        prev: Option<(&Filter, &Interval<N, A>, &Derivatives)>,
        res: &Resolved,
        sum: &mut Terms,
    ) -> Result<(), FilterError> {
        let passes = &self.passes;
        let terms = &mut self.row_terms;
        terms.clear();
        terms.resize(passes.len(), (PVec::zeros(), PVec::zeros()));
        let every = u64::from(self.options.slow_sensitivity_every.max(1));
        let epoch = self.sensitivity_epochs;
        self.sensitivity_epochs += 1;
        for a in (0..PARAMS).filter(|a| self.active[*a]) {
            let slow = every > 1 && a >= FIRST_SLOW && epoch >= self.options.slow_sensitivity_after;
            let kept = &mut self.kept_rows[a];
            // A slow parameter's P'_a is refreshed every `every`-th epoch (the parameters take
            // turns, so every epoch costs about the same), at the start of a stack, and whenever
            // the rows differ from those of its last refresh.
            let refresh = !slow
                || prev.is_none()
                || (epoch + a as u64).is_multiple_of(every)
                || kept.len() != passes.len()
                || kept.iter().zip(passes).any(|(k, p)| Some(k.0) != p.row.key());
            if let Some((old, iv, d)) = prev {
                Self::predict_sensitivity(&self.sparse, &mut self.work, a, old, f, iv, res, d, refresh);
            }
            let (dp, dx) = (&mut f.dp[a], &mut f.dx[a]);
            if !refresh {
                // Between refreshes: each row's P'_a h (and hᵀ P'_a h) as at the last refresh,
                // with this epoch's gain and innovation; x'_a in full.
                for ((p, (ds, de)), (_, w, hw)) in passes.iter().zip(terms.iter_mut()).zip(kept.iter()) {
                    ds[a] = hw + if p.scale == Some(a) { p.r } else { 0.0 };
                    de[a] = -p.row.dot(dx);
                    let dK = (w - p.K * ds[a]) / p.s;
                    *dx += p.K * de[a] + dK * p.e;
                }
                continue;
            }
            if slow {
                kept.clear();
            }
            for (p, (ds, de)) in passes.iter().zip(terms.iter_mut()) {
                if p.row.dense.is_some() {
                    mirror_upper(dp);
                }
                let mut w = V::zeros();
                p.row.apply_upper_into(dp, &mut w);
                let hw = p.row.dot(&w);
                ds[a] = hw + if p.scale == Some(a) { p.r } else { 0.0 };
                de[a] = -p.row.dot(dx);
                if slow && let Some(key) = p.row.key() {
                    kept.push((key, w, hw));
                }
                let dK = (w - p.K * ds[a]) / p.s;
                *dx += p.K * de[a] + dK * p.e;
                let y = w - p.K * (0.5 * ds[a]);
                // P' ← P' − K yᵀ − y Kᵀ, in place (two rank-one updates, no temporaries).
                rank_two_downdate_upper(dp, &p.K, &y);
            }
            mirror_upper(dp);
        }
        for (p, (ds, de)) in passes.iter().zip(terms.iter()) {
            let (e, s) = (p.e, p.s);
            let score = -0.5 * (ds / s + de * (2.0 * e / s) - ds * (e * e / (s * s)));
            // ds dsᵀ / (2 s²) + de deᵀ / s, finite when its largest entries are.
            let (ws, we) = (0.5 / (s * s), 1.0 / s);
            let largest = ds.amax().powi(2) * ws + de.amax().powi(2) * we;
            if !(largest.is_finite() && score.iter().all(|v| v.is_finite())) {
                return Err(FilterError::NonFinite {
                    what: "likelihood sensitivity",
                });
            }
            sum.score += score;
            sum.information.ger(ws, ds, ds, 1.0);
            sum.information.ger(we, de, de, 1.0);
        }
        Ok(())
    }

    /// Forgets the information accumulated so far (R_k ← R₀, forgetting profile from its start)
    /// and keeps θ: the estimator learns again from θ, for example after the data it sees changed
    /// (a new feedback latency).
    pub fn forget_information(&mut self) {
        self.info = self.prior_info;
        self.forgetting = self.options.forgetting_initial;
        self.rows_used = 0;
    }

    /// R_k = λ_k (R_{k−1} − R₀) + R₀ + I_k.
    fn accumulate(&mut self, information: &PMat) {
        let lambda = 1.0 - self.forgetting;
        self.forgetting *= self.options.forgetting_decay;
        self.info = (self.info - self.prior_info) * lambda + self.prior_info + information;
    }

    /// One Gauss–Newton step Δ = R_k⁻¹ g_k, applied as p ← p (1 + Δ) with |Δ ln p| clamped.
    fn update_theta(&mut self, score: &PVec) {
        let Some(chol) = self.info.cholesky() else {
            return;
        };
        let step = chol.solve(score);
        let max = self.options.max_step_ln;
        for a in (0..PARAMS).filter(|a| self.active[*a]) {
            if step[a].is_nan() {
                continue;
            }
            let ratio = 1.0 + step[a];
            let d = if ratio > 0.0 { ratio.ln().clamp(-max, max) } else { -max };
            self.theta[a] = (self.theta[a] + d).clamp(self.theta_min[a], self.theta_max[a]);
        }
    }

    fn refresh_base(&mut self) {
        if let Some(f) = &self.filter {
            self.base.x = f.x.fixed_rows::<N>(0).into_owned();
            self.base.p = f.p.fixed_view::<N, N>(0, 0).into_owned();
        }
    }
}

impl<const N: usize, const A: usize> VrwEstimator<N, A> for ExtendedMl<N, A> {
    fn step(&mut self, interval: Option<&Interval<N, A>>, obs: &Observation<N>) -> Result<(), EstimateError> {
        if let Some(slot) = self.gains.as_mut() {
            *slot = None;
        }
        let (Some(filter), Some(iv)) = (self.filter.take(), interval) else {
            self.filter = Some(self.first(obs)?);
            self.last_log_likelihood = None;
            self.innovations.clear();
            self.refresh_base();
            return Ok(());
        };
        // The epoch is computed into the spare buffer, so a refused epoch leaves the estimator
        // as it was.
        let mut next = self.spare.take().unwrap_or_else(Filter::zeros);
        let res = self.resolved();
        let derivatives = self.predict(&filter, &mut next, iv, &res);
        let mut gains = self.gains.as_ref().map(|_| {
            let mut g = EpochGains::start(next.x);
            g.first = false;
            g.extras
                .extend_from_slice(&self.sparse.entries[self.sparse.base_entries..]);
            g
        });
        let mut terms = Terms::zero();
        if let Err(e) = self.update_rows(&mut next, Some((&filter, iv, &derivatives)), obs, &res, &mut terms) {
            self.filter = Some(filter);
            self.spare = Some(next);
            return Err(e.into());
        }
        let mut innovations = std::mem::take(&mut self.innovations_spare);
        innovations.clear();
        for (p, o) in self.passes.iter().zip(&obs.rows) {
            if let Some(g) = gains.as_mut() {
                g.push_row(&p.row, p.K, p.s);
            }
            innovations.push(RowInnovation {
                r: p.r,
                ..RowInnovation::of(o, Innovation { e: p.e, s: p.s })
            });
        }
        self.filter = Some(next);
        self.spare = Some(filter);
        if let (Some(slot), Some(g)) = (self.gains.as_mut(), gains) {
            *slot = Some(g);
        }
        self.innovations_spare = std::mem::replace(&mut self.innovations, innovations);
        self.accumulate(&terms.information);
        self.rows_used += obs.rows.len() as u64;
        self.last_log_likelihood = Some(terms.log_likelihood);
        self.total_log_likelihood += terms.log_likelihood;
        if !self.options.frozen {
            self.update_theta(&terms.score);
        }
        self.refresh_base();
        Ok(())
    }

    fn restart(&mut self) {
        if let Some(f) = self.filter.take() {
            self.carried = Some(f);
        }
        self.last_log_likelihood = None;
    }

    fn s_v(&self) -> [SvEstimate; A] {
        let var = self.s_v_variance();
        std::array::from_fn(|a| {
            let s = self.theta[a].exp();
            SvEstimate {
                s_v_m2s3: s,
                std_m2s3: s * var[a].sqrt(),
            }
        })
    }

    fn frozen_copy(&self) -> Option<Box<dyn VrwEstimator<N, A> + Send>> {
        let mut copy = self.clone();
        copy.options.frozen = true;
        // No parameter moves, so no sensitivity is needed: the copy runs the 17-state filter
        // alone (its own σ are then not reported; the held-out check reads the live ones).
        copy.active = [false; PARAMS];
        copy.gains = None;
        Some(Box::new(copy))
    }

    fn feedback_model(&self) -> Option<FeedbackModelEstimate> {
        Some(ExtendedMl::feedback_model(self))
    }

    fn innovations(&self) -> &[RowInnovation] {
        &self.innovations
    }

    fn state(&self) -> &KalmanState<N> {
        assert!(self.filter.is_some(), "state() is called after the first step");
        &self.base
    }

    fn method(&self) -> Method {
        Method::Mlx
    }

    fn log_likelihood(&self) -> Option<f64> {
        Some(self.total_log_likelihood)
    }
}

#[cfg(test)]
mod tests;
