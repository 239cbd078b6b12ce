//! Feedback latency, estimated and compensated: a likelihood profile over parallel
//! assembler + estimator chains at different `feedback_delay_s`, refined online.
//!
//! GPS data arrive 0.10–0.15 s late relative to the IMU; ignored under 1–2 m/s² manoeuvres that
//! makes the white-model S_v several times too large (`/work/shared/notes/domain.md`). A feedback
//! sample stamped t describes the vehicle at t − d; each [`Assembler`] applies one constant d.
//!
//! # Method
//!
//! [`LatencyTracker`] runs chains, each an [`Assembler`] at one delay with its own estimator;
//! every event goes to every chain, and each estimator reports the log-likelihood its epochs add
//! ([`VrwEstimator::log_likelihood`]). Chains are compared on the same feedback samples only:
//! an epoch is keyed by its feedback sample's message time (effective time + d), and a key
//! counts once every chain of the group has it (keys some chain lacks, at a restart for example,
//! are dropped). Each chain adapts its own parameters, so a chain's sum ℓ(d) is the profile
//! likelihood at d (prequential, as the recursion runs).
//!
//! - **Coarse grid**: K chains (default 5) evenly over the configured range (default 0–0.3 s),
//!   for the whole record.
//! - **Fine chains**: once the coarse profile has `settle_epochs` common epochs, three chains at
//!   the coarse vertex and ± `fine_spacing_s` (default 10 ms), copies of the nearest chain's
//!   estimator (its learned parameters and information; its state restarts) behind fresh
//!   assemblers with the sources it had chosen. They move when a profile puts the latency
//!   outside them by more than max(spacing, 3σ) of that profile: the fine one once it has
//!   settled, else the coarse one (so they do not wander on noise: 30 s of a 10 Hz GPS under
//!   1–2 m/s² manoeuvres pin the latency to ≈ 20 ms, 20 minutes to ≈ 3 ms).
//!
//! A profile's vertex and σ come from the parabola through its best chain and the two
//! neighbours (at an edge: the edge and the next two; the vertex is clamped into the range):
//!
//! ```text
//! D₂ = ℓ₊ − 2ℓ₀ + ℓ₋ < 0,   d̂ = d₀ − h (ℓ₊ − ℓ₋) / (2 D₂),   σ_d² = −h² / D₂
//! ```
//!
//! (ℓ(d) ≈ ℓ_max − (d − d̂)²/(2σ_d²): σ from the curvature, as for any maximum-likelihood
//! estimate). σ_d is the larger of that and the batch-means (sandwich)
//! standard error of the score over 30 s batches: a slowly varying acceleration error ζ looks
//! like a latency (a shift d of the trajectory is the input error −d·ȧ in velocity and
//! position alike), so with the tilt-leak states in the model the curvature alone measured
//! 3–4 ms where runs with different seeds scattered by 15 ms. The latency reported is the fine
//! profile's vertex once it has settled (else the coarse one's).
//!
//! # Which estimator the profile runs, and which one is reported
//!
//! By default every chain runs the method asked for. The S_v reported is that of the fine centre
//! chain once placed (the latency is then compensated to within max(spacing, 3σ), where its
//! effect on S_v is below a few per cent), before that of the coarse chain nearest the latency
//! estimate; that chain is the one diagnosed ([`crate::diagnostics`]): every coarse chain until
//! the fine ones are placed, then the fine centre chain.
//!
//! **White profile** ([`LatencyOptions::white_profile`], off by default). With `mlx` the chains
//! run `ml` instead, and one `mlx` estimator, the **reporter**, runs on its own assembler at the
//! latency estimate: its S_v is the one reported and it alone is diagnosed. Until the coarse
//! profile first settles it runs in the middle of the range; at the first placement of the fine
//! chains a fresh one starts at the coarse vertex (what was learned at a latency the profile
//! then rules out is not kept); after that it follows the estimate, moving once it is more than
//! max(spacing / 2, σ_d) away, as a copy of itself (parameters and information kept, state
//! restarted, its diagnostics told of the break as of a feedback gap). It costs one `mlx` and
//! eight `ml` chains instead of eight `mlx` chains (an `ml` epoch is ≈ 1/5 of an `mlx` one).
//! Why it is not the default: the white model's profile is biased where the feedback has errors
//! it does not model. On the six 20-minute `make_tlog` scenarios of the README it put the
//! latency within 2σ of the truth in all six, but with accuracy fields claiming half the real
//! error its σ was 46 ms and the fine chains moved 12 times (reported x, y 0.82, 0.84 of the
//! truth, σ 11 %; 1.00, 0.98 with the `mlx` profile), and with every effect at once its σ was
//! 12 ms (5 ms for the `mlx` profile). On the exact generator of
//! `tests/real_feedback.rs` it failed outright: with a Gauss–Markov GPS velocity error of
//! 0.08 m/s it put the latency at 115 ± 74 ms (truth 0) and the reported S_v fell to 1/24 of the
//! truth; with every effect at once it found 0 ± 4 ms (truth 120 ms).
//!
//! **Thinning the coarse grid** once the fine profile settled (keeping only the three chains its
//! vertex is read from) was tried and dropped: the coarse parabola then flips between two
//! neighbouring triples as the best chain changes, and with a 0.12 s latency the fine chains
//! were moved 20 times instead of 5.
//!
//! **Cost.** K + 3 chains of the method (8 by default) after the fine chains are placed, each an
//! assembler and an estimator, plus the diagnostics of the reported one (and up to three frozen
//! held-out copies of it). With a fixed latency ([`LatencyMode::Fixed`]) there is one chain and
//! no overhead. `benches/replay.rs` measures it (`pipeline/default_per_feedback_epoch`).
//!
//! **Counts.** Every chain gets the same events, so [`LatencyTracker::stats`] (what ingestion
//! saw, used, skipped and restarted) is the first coarse chain's, which sees the whole stream
//! and never retires. Fine chains are replaced when they move: the samples in flight in a
//! retired chain's reorder queue (at most `reorder_window_s` + d of data) are finished there
//! and not seen by the new chains. The fine chains and the reporter have their sources fixed to
//! those the coarse chain had chosen, so a later source upgrade is not followed by the estimate
//! (the counts follow it). Estimator refusals ([`RestartReason::EstimatorError`]) are those of
//! the reported estimator (the reporter's, when there is one).

use std::collections::VecDeque;

use crate::config::IngestConfig;
use crate::diagnostics::{DiagnosticsConfig, FitMonitor};
use crate::estimators::cm::CovarianceMatching;
use crate::estimators::ml::MaximumLikelihood;
use crate::estimators::mlx::ExtendedMl;
use crate::estimators::{Method, Setup, SvEstimate, VrwEstimator};
use crate::ingest::assemble::{Action, Assembler, Epoch, IngestStats, NoiseOverride};
use crate::ingest::event::Event;
use crate::ingest::reason::{RestartReason, SkipReason};
use crate::ingest::strapdown::{AXES, STATES};
use crate::model::BiasModel;

/// Largest number of keyed log-likelihood terms a chain holds while waiting for the others.
const MAX_PENDING: usize = 4096;
/// Largest number of restarts held between two [`LatencyTracker::drain_restarts`] calls.
const MAX_RESTARTS: usize = 256;

/// A callback that sees every epoch fed to an estimator (tests and diagnostics).
pub type EpochObserver = Box<dyn FnMut(&Epoch) + Send>;

/// Whether the latency is estimated or given.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LatencyMode {
    /// Estimated from the likelihood profile (the default).
    Estimate,
    /// Taken as known (s): one chain.
    Fixed(f64),
}

/// How the latency is estimated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatencyOptions {
    /// Estimated or fixed.
    pub mode: LatencyMode,
    /// Range the latency is searched in (s).
    pub range_s: (f64, f64),
    /// Number of coarse chains spread evenly over the range (at least 3).
    pub chains: usize,
    /// Common epochs a profile needs before its vertex is used.
    pub settle_epochs: usize,
    /// Spacing of the three fine chains (s).
    pub fine_spacing_s: f64,
    /// Profile with `ml` chains when the method is `mlx`, with one `mlx` reporter at the
    /// estimate (≈ 3× cheaper; biased where the feedback has errors the white model misses: see
    /// the module documentation). Off by default.
    pub white_profile: bool,
}

impl Default for LatencyOptions {
    fn default() -> Self {
        Self {
            mode: LatencyMode::Estimate,
            range_s: (0.0, 0.3),
            chains: 5,
            settle_epochs: 300,
            fine_spacing_s: 0.01,
            white_profile: false,
        }
    }
}

/// Why a tracker could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LatencyError {
    /// The method has no likelihood to profile.
    #[error(
        "method {method} has no likelihood, so the latency cannot be estimated with it; use ml or mlx, or give a fixed latency"
    )]
    NoLikelihood {
        /// The method asked for.
        method: Method,
    },
    /// The options do not describe a usable search.
    #[error("latency search {what}; give a range within 0–5 s, at least 3 chains and a positive spacing")]
    BadOptions {
        /// What is wrong.
        what: String,
    },
}

/// One point of the latency profile.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ProfilePoint {
    /// The chain's delay (s).
    pub delay_s: f64,
    /// Its log-likelihood over the common epochs of its group.
    pub log_likelihood: f64,
}

/// The latency estimate.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LatencyEstimate {
    /// Whether it was estimated (else fixed by the configuration).
    pub estimated: bool,
    /// The estimated latency (s): the vertex of the fine profile once it has settled, else of
    /// the coarse one.
    pub delay_s: f64,
    /// Its standard error from the profile's curvature (s); infinite while no profile is
    /// concave, 0 for a fixed latency.
    pub std_s: f64,
    /// The latency of the chain whose S_v is reported (s): within half the fine spacing of
    /// `delay_s` once settled.
    pub compensated_s: f64,
    /// How many times the fine chains were placed.
    pub placements: usize,
    /// The coarse profile (whole record).
    pub coarse: Vec<ProfilePoint>,
    /// The fine profile (since the fine chains were last placed); empty before.
    pub fine: Vec<ProfilePoint>,
}

impl std::fmt::Display for LatencyEstimate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if !self.estimated {
            return write!(
                f,
                "feedback latency: {:.3} s (fixed by the configuration)",
                self.delay_s
            );
        }
        if self.std_s.is_finite() {
            write!(
                f,
                "feedback latency: {:.3} ± {:.3} s (estimated; S_v from the chain at {:.3} s)",
                self.delay_s, self.std_s, self.compensated_s
            )
        } else {
            write!(
                f,
                "feedback latency: not yet determined (profile not concave; S_v from the chain at {:.3} s)",
                self.compensated_s
            )
        }
    }
}

/// An estimator a chain can hold, copy and make forget.
trait ChainEstimator: VrwEstimator<STATES, AXES> + Send {
    fn clone_box(&self) -> Box<dyn ChainEstimator>;
    fn as_estimator(&self) -> &dyn VrwEstimator<STATES, AXES>;
}

impl ChainEstimator for CovarianceMatching<STATES, AXES> {
    fn clone_box(&self) -> Box<dyn ChainEstimator> {
        Box::new(self.clone())
    }
    fn as_estimator(&self) -> &dyn VrwEstimator<STATES, AXES> {
        self
    }
}

impl ChainEstimator for MaximumLikelihood<STATES, AXES> {
    fn clone_box(&self) -> Box<dyn ChainEstimator> {
        Box::new(self.clone())
    }
    fn as_estimator(&self) -> &dyn VrwEstimator<STATES, AXES> {
        self
    }
}

impl ChainEstimator for ExtendedMl<STATES, AXES> {
    fn clone_box(&self) -> Box<dyn ChainEstimator> {
        Box::new(self.clone())
    }
    fn as_estimator(&self) -> &dyn VrwEstimator<STATES, AXES> {
        self
    }
}

fn build_chain_estimator(method: Method, setup: &Setup<STATES, AXES>) -> Box<dyn ChainEstimator> {
    match method {
        Method::Cm => Box::new(CovarianceMatching::new(setup)),
        Method::Ml => Box::new(MaximumLikelihood::new(setup)),
        Method::Mlx => Box::new(ExtendedMl::new(setup)),
    }
}

/// One assembler + estimator at one delay.
struct Chain {
    delay_s: f64,
    delay_us: u64,
    asm: Assembler,
    est: Box<dyn ChainEstimator>,
    actions: Vec<Action>,
    /// (feedback message time µs, log-likelihood of that epoch) not yet matched.
    pending: VecDeque<(u64, f64)>,
    /// ℓ over the group's common epochs.
    ll: f64,
    /// The diagnostics of this chain's fit, while it may be reported.
    fit: Option<FitMonitor<STATES, AXES>>,
    /// Whether the chain's log-likelihood terms are keyed for a profile (not for the reporter).
    profiled: bool,
    /// Sees every epoch before the estimator does (installed on one chain).
    observer: Option<EpochObserver>,
    /// Restarts (reason, stream time µs) since the last drain, kept by one chain.
    restarts: Option<VecDeque<(RestartReason, u64)>>,
    /// Whether `restarts` records the stream's restarts (else only the refusals of `est`).
    log_stream_restarts: bool,
    /// Whether `restarts` records the refusals of `est`.
    log_estimator_errors: bool,
    /// Epochs `est` took since the chain was made.
    epochs_taken: u64,
}

impl Chain {
    fn new(
        ingest: &IngestConfig,
        delay_s: f64,
        bias: [BiasModel; 3],
        noise: NoiseOverride,
        est: Box<dyn ChainEstimator>,
    ) -> Self {
        let config = IngestConfig {
            feedback_delay_s: delay_s,
            ..ingest.clone()
        };
        Self {
            delay_s,
            delay_us: config.feedback_delay_us(),
            asm: Assembler::new(&config, bias, noise),
            est,
            actions: Vec::new(),
            pending: VecDeque::new(),
            ll: 0.0,
            fit: None,
            profiled: true,
            observer: None,
            restarts: None,
            log_stream_restarts: true,
            log_estimator_errors: true,
            epochs_taken: 0,
        }
    }

    fn note_restart(&mut self, reason: RestartReason, time_us: u64) {
        let wanted = if reason == RestartReason::EstimatorError {
            self.log_estimator_errors
        } else {
            self.log_stream_restarts
        };
        if !wanted {
            return;
        }
        if let Some(r) = self.restarts.as_mut() {
            if r.len() >= MAX_RESTARTS {
                r.pop_front();
            }
            r.push_back((reason, time_us));
        }
    }

    fn push(&mut self, event: Event) {
        self.asm.push(event, &mut self.actions);
        self.apply();
    }

    /// Feeds the actions to the estimator (an epoch it refuses restarts it), keys the
    /// log-likelihood each epoch added, and shows each accepted epoch to the diagnostics.
    fn apply(&mut self) {
        let mut actions = std::mem::take(&mut self.actions);
        for action in actions.drain(..) {
            match action {
                Action::Epoch(ep) => {
                    if let Some(obs) = self.observer.as_mut() {
                        obs(&ep);
                    }
                    let before = self.est.log_likelihood();
                    match self.est.step(ep.interval.as_ref(), &ep.obs) {
                        Ok(()) => {
                            self.epochs_taken += 1;
                            if let (true, Some(b), Some(a), true) =
                                (self.profiled, before, self.est.log_likelihood(), ep.interval.is_some())
                            {
                                self.pending.push_back((ep.time_us + self.delay_us, a - b));
                                if self.pending.len() > MAX_PENDING {
                                    self.pending.pop_front();
                                }
                            }
                            if let Some(fit) = self.fit.as_mut() {
                                let est = &self.est;
                                fit.epoch(ep.interval.as_ref(), &ep.obs, est.as_estimator());
                            }
                        }
                        Err(e) => {
                            tracing::debug!(error = %e, time_us = ep.time_us, delay_s = self.delay_s, "estimator refused an epoch; restarting it");
                            self.est.restart();
                            if let Some(fit) = self.fit.as_mut() {
                                fit.restart();
                            }
                            self.asm.estimator_failed();
                            self.note_restart(RestartReason::EstimatorError, ep.time_us);
                        }
                    }
                }
                Action::Restart { reason, time_us } => {
                    self.est.restart();
                    if let Some(fit) = self.fit.as_mut() {
                        fit.restart();
                    }
                    self.note_restart(reason, time_us);
                }
            }
        }
        self.actions = actions;
    }
}

/// Common epochs per batch of the batch-means score variance.
const SCORE_BATCH_EPOCHS: usize = 300;
/// Batches needed before the batch-means variance is used.
const MIN_SCORE_BATCHES: usize = 8;

/// Chains whose likelihoods are compared on common epochs.
struct Group {
    chains: Vec<Chain>,
    /// Common epochs summed into every chain's ℓ.
    epochs: usize,
    /// Every chain's ℓ over the batch being summed, and over every completed batch.
    batch_ll: Vec<f64>,
    batches: Vec<Vec<f64>>,
}

impl Group {
    fn new(chains: Vec<Chain>) -> Self {
        Self {
            epochs: 0,
            batch_ll: vec![0.0; chains.len()],
            batches: Vec::new(),
            chains,
        }
    }

    /// The batch-means (sandwich) standard error of the vertex of chains `mid` ± 1,
    /// J⁻¹ √Var(Σ g): with g_b = (ℓ₊ − ℓ₋)_b / 2h the score of batch b at the centre and
    /// J = −D₂/h², `Var(Σ g) = B/(B−1) Σ_b (g_b − ḡ)²`. Equal to the curvature's σ when the
    /// model holds; larger when the score is correlated over time or the model misses
    /// something that mimics a latency (a slowly varying acceleration error looks like −d·ȧ).
    fn batch_std(&self, mid: usize, h: f64, d2: f64) -> Option<f64> {
        let b = self.batches.len();
        if b < MIN_SCORE_BATCHES || d2 >= 0.0 || h <= 0.0 {
            return None;
        }
        let g: Vec<f64> = self
            .batches
            .iter()
            .map(|ll| (ll[mid + 1] - ll[mid - 1]) / (2.0 * h))
            .collect();
        let mean = g.iter().sum::<f64>() / b as f64;
        let var_sum = g.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() * b as f64 / (b - 1) as f64;
        Some(var_sum.sqrt() / (-d2 / (h * h)))
    }

    fn push(&mut self, event: Event) {
        for c in &mut self.chains {
            c.push(event);
        }
        self.match_epochs();
    }

    fn finish(&mut self) {
        for c in &mut self.chains {
            c.asm.finish(&mut c.actions);
            c.apply();
        }
        self.match_epochs();
    }

    fn flush(&mut self) {
        for c in &mut self.chains {
            c.asm.flush(&mut c.actions);
            c.apply();
        }
        self.match_epochs();
    }

    /// Adds the terms of keys every chain has; drops keys some chain lacks.
    fn match_epochs(&mut self) {
        if self.chains.len() == 1 {
            self.chains[0].pending.clear();
            return;
        }
        loop {
            let mut min = u64::MAX;
            let mut max = 0;
            for c in &self.chains {
                let Some(&(t, _)) = c.pending.front() else {
                    return;
                };
                min = min.min(t);
                max = max.max(t);
            }
            if min == max {
                for (c, batch) in self.chains.iter_mut().zip(self.batch_ll.iter_mut()) {
                    let (_, ll) = c.pending.pop_front().expect("front exists");
                    c.ll += ll;
                    *batch += ll;
                }
                self.epochs += 1;
                if self.epochs.is_multiple_of(SCORE_BATCH_EPOCHS) {
                    let k = self.chains.len();
                    self.batches.push(std::mem::replace(&mut self.batch_ll, vec![0.0; k]));
                }
            } else {
                for c in &mut self.chains {
                    if c.pending.front().is_some_and(|p| p.0 == min) {
                        c.pending.pop_front();
                    }
                }
            }
        }
    }

    /// The vertex of the parabola through the best chain and its neighbours (at an edge: the
    /// edge and the next two), clamped into `range`, with its σ: the larger of the curvature's
    /// and the batch-means one (`None` when the three points are not concave).
    fn vertex(&self, range: (f64, f64)) -> (f64, Option<f64>) {
        let (mid, d_best) = self.best_run_index();
        let Some(mid) = mid else {
            return (d_best, None);
        };
        let ll = |i: usize| self.chains[i].ll;
        let h = self.chains[mid + 1].delay_s - self.chains[mid].delay_s;
        let d2 = ll(mid + 1) - 2.0 * ll(mid) + ll(mid - 1);
        if d2 >= 0.0 || h <= 0.0 {
            return (d_best, None);
        }
        let vertex = self.chains[mid].delay_s - h * (ll(mid + 1) - ll(mid - 1)) / (2.0 * d2);
        let curvature_std = h / (-d2).sqrt();
        let std = curvature_std.max(self.batch_std(mid, h, d2).unwrap_or(0.0));
        (vertex.clamp(range.0, range.1), Some(std))
    }

    /// The centre of the three chains the vertex is read from (the best one, or its neighbour
    /// at an edge; `None` for fewer than three), and the best chain's delay.
    fn best_run_index(&self) -> (Option<usize>, f64) {
        let k = self.chains.len();
        let best = (0..k)
            .max_by(|a, b| self.chains[*a].ll.total_cmp(&self.chains[*b].ll))
            .expect("chains exist");
        let d_best = self.chains[best].delay_s;
        if k < 3 {
            return (None, d_best);
        }
        (Some(best.clamp(1, k - 2)), d_best)
    }

    fn profile(&self) -> Vec<ProfilePoint> {
        self.chains
            .iter()
            .map(|c| ProfilePoint {
                delay_s: c.delay_s,
                log_likelihood: c.ll,
            })
            .collect()
    }
}

/// The feedback latency estimated online; holds what one assembler + estimator pair would.
/// See the module documentation.
pub struct LatencyTracker {
    ingest: IngestConfig,
    bias: [BiasModel; 3],
    noise: NoiseOverride,
    options: LatencyOptions,
    /// The fixed grid over the whole range (or the single chain of a fixed latency).
    coarse: Group,
    /// Three chains at `fine_centre_s` and ± the fine spacing, once placed.
    fine: Option<Group>,
    fine_centre_s: f64,
    /// Fine groups placed so far.
    placements: usize,
    /// The reported estimator's own chain when the profile runs a cheaper method (`mlx` over
    /// `ml` profile chains), at the latency estimate.
    reporter: Option<Chain>,
    /// The reported method and its start, for the reporter.
    method: Method,
    setup: Setup<STATES, AXES>,
    /// Common epochs of the profiles when the reporter's place was last checked.
    checked_epochs: usize,
    /// Refusals of the reporter at its earlier places.
    reporter_errors_before: u64,
    /// How the chain that may be reported is diagnosed (levels, and the prior of its held-out
    /// filters).
    fit_template: Option<(DiagnosticsConfig, nalgebra::SVector<f64, STATES>)>,
}

impl std::fmt::Debug for LatencyTracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LatencyTracker")
            .field("latency", &self.latency())
            .finish_non_exhaustive()
    }
}

impl LatencyTracker {
    /// Chains for `options` behind assemblers configured by `ingest` (its `feedback_delay_s` is
    /// replaced by each chain's), estimators of `method` starting from `setup`.
    pub fn new(
        ingest: &IngestConfig,
        bias: [BiasModel; 3],
        noise: NoiseOverride,
        method: Method,
        setup: &Setup<STATES, AXES>,
        options: LatencyOptions,
    ) -> Result<Self, LatencyError> {
        // With `white_profile` the profile runs `ml` for `mlx` (see the module documentation):
        // one `mlx` reporter.
        let profile_method = match (method, options.mode, options.white_profile) {
            (Method::Mlx, LatencyMode::Estimate, true) => Method::Ml,
            _ => method,
        };
        let est = build_chain_estimator(profile_method, setup);
        let delays = match options.mode {
            LatencyMode::Fixed(d) => {
                if !(d.is_finite() && (0.0..=5.0).contains(&d)) {
                    return Err(LatencyError::BadOptions {
                        what: format!("has a fixed latency of {d} s"),
                    });
                }
                vec![d]
            }
            LatencyMode::Estimate => {
                let (lo, hi) = options.range_s;
                if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi && hi <= 5.0) {
                    return Err(LatencyError::BadOptions {
                        what: format!("has the range {lo}–{hi} s"),
                    });
                }
                let fine_ok = options.fine_spacing_s > 0.0 && 2.0 * options.fine_spacing_s < hi - lo;
                if options.chains < 3 || options.settle_epochs < 10 || !fine_ok {
                    return Err(LatencyError::BadOptions {
                        what: format!(
                            "has {} chains, {} settling epochs, fine spacing {} s",
                            options.chains, options.settle_epochs, options.fine_spacing_s
                        ),
                    });
                }
                if est.log_likelihood().is_none() {
                    return Err(LatencyError::NoLikelihood { method });
                }
                let h = (hi - lo) / (options.chains - 1) as f64;
                (0..options.chains).map(|i| lo + i as f64 * h).collect()
            }
        };
        let mut chains: Vec<Chain> = delays
            .iter()
            .map(|d| Chain::new(ingest, *d, bias, noise, est.clone_box()))
            .collect();
        // The first chain sees every event from the start and never retires: it reports the
        // restarts (they come from the stream, the same in every chain).
        chains[0].restarts = Some(VecDeque::new());
        let reporter = (profile_method != method).then(|| {
            // Until the latency is first located the reporter runs in the middle of the range
            // (the least wrong a priori); a fresh one starts at the first placement.
            chains[0].log_estimator_errors = false;
            let mid = (options.range_s.0 + options.range_s.1) / 2.0;
            Self::reporter_chain(ingest, mid, bias, noise, build_chain_estimator(method, setup))
        });
        Ok(Self {
            ingest: ingest.clone(),
            bias,
            noise,
            options,
            coarse: Group::new(chains),
            fine: None,
            fine_centre_s: delays[0],
            placements: 0,
            reporter,
            method,
            setup: setup.clone(),
            checked_epochs: 0,
            reporter_errors_before: 0,
            fit_template: None,
        })
    }

    /// Diagnoses the fit of every chain that may be reported ([`FitMonitor`] with `config`,
    /// held-out filters started from `prior_std`): the reporter when there is one, else the
    /// coarse chains until the fine ones are placed, then the fine centre chain from its
    /// placement on.
    pub fn with_diagnostics(mut self, config: DiagnosticsConfig, prior_std: nalgebra::SVector<f64, STATES>) -> Self {
        if let Some(rep) = self.reporter.as_mut() {
            rep.fit = Some(FitMonitor::new(config, prior_std));
        } else {
            match self.fine.as_mut() {
                Some(f) => f.chains[1].fit = Some(FitMonitor::new(config, prior_std)),
                None => {
                    for c in &mut self.coarse.chains {
                        c.fit = Some(FitMonitor::new(config, prior_std));
                    }
                }
            }
        }
        self.fit_template = Some((config, prior_std));
        self
    }

    /// Calls `observer` with every epoch before the estimator sees it, on the first coarse
    /// chain (the fixed latency, or the lower end of the search range).
    pub fn observe_epochs(&mut self, observer: EpochObserver) {
        self.coarse.chains[0].observer = Some(observer);
    }

    /// The restarts (reason, stream time µs) since the last call, oldest first.
    pub fn drain_restarts(&mut self) -> impl Iterator<Item = (RestartReason, u64)> + '_ {
        let mut all: Vec<(RestartReason, u64)> = self.coarse.chains[0]
            .restarts
            .iter_mut()
            .flat_map(|r| r.drain(..))
            .collect();
        if let Some(r) = self.reporter.as_mut().and_then(|c| c.restarts.as_mut()) {
            all.extend(r.drain(..));
            all.sort_by_key(|r| r.1);
        }
        all.into_iter()
    }

    /// The diagnostics of the reported chain's fit, when diagnosed.
    pub fn fit(&self) -> Option<&FitMonitor<STATES, AXES>> {
        self.reported().fit.as_ref()
    }

    /// Events waiting in the reported chain's reorder queue and the attitude samples it holds.
    pub fn buffered(&self) -> (usize, usize) {
        let c = self.reported();
        (c.asm.queued_events(), c.asm.attitude_samples_held())
    }

    /// Takes one event, in the order received (as [`Assembler::push`]), and runs every chain's
    /// estimator on what it produced.
    pub fn push(&mut self, event: Event) {
        self.coarse.push(event);
        if let Some(f) = self.fine.as_mut() {
            f.push(event);
        }
        if let Some(r) = self.reporter.as_mut() {
            r.push(event);
        }
        self.place_fine();
        self.place_reporter();
    }

    /// Counts messages skipped outside ingestion (as [`Assembler::count_skipped`]).
    pub fn count_skipped(&mut self, reason: SkipReason, n: u64) {
        let fine = self.fine.iter_mut().flat_map(|g| g.chains.iter_mut());
        for c in self.coarse.chains.iter_mut().chain(fine).chain(self.reporter.as_mut()) {
            c.asm.count_skipped(reason, n);
        }
    }

    /// Ends the stream (as [`Assembler::finish`]).
    pub fn finish(&mut self) {
        self.coarse.finish();
        if let Some(f) = self.fine.as_mut() {
            f.finish();
        }
        if let Some(c) = self.reporter.as_mut() {
            c.asm.finish(&mut c.actions);
            c.apply();
        }
    }

    /// The link went quiet (as [`Assembler::flush`]): every chain releases its queue and breaks
    /// its chain of epochs.
    pub fn flush(&mut self) {
        self.coarse.flush();
        if let Some(f) = self.fine.as_mut() {
            f.flush();
        }
        if let Some(c) = self.reporter.as_mut() {
            c.asm.flush(&mut c.actions);
            c.apply();
        }
    }

    /// The estimate of the chain at the compensated latency; `None` before its first epoch.
    pub fn estimate(&self) -> Option<[SvEstimate; AXES]> {
        let c = self.reported();
        (c.asm.stats().epochs > 0).then(|| self.estimator().s_v())
    }

    /// The estimator of the chain at the compensated latency.
    pub fn estimator(&self) -> &dyn VrwEstimator<STATES, AXES> {
        self.reported().est.as_estimator()
    }

    /// What ingestion saw, used, skipped and restarted, counted by the first coarse chain: it
    /// sees the whole stream and never retires, and every chain gets the same events. Refusals
    /// are those of the reported estimator.
    pub fn stats(&self) -> IngestStats {
        let mut stats = self.coarse.chains[0].asm.stats();
        if let Some(rep) = &self.reporter {
            stats.restarts.remove(&RestartReason::EstimatorError);
            let now = rep.asm.stats().restarts.get(&RestartReason::EstimatorError).copied();
            let n = self.reporter_errors_before + now.unwrap_or(0);
            if n > 0 {
                stats.restarts.insert(RestartReason::EstimatorError, n);
            }
        }
        stats
    }

    /// The latency estimate and the profiles.
    pub fn latency(&self) -> LatencyEstimate {
        let (delay_s, std_s) = self.delay_estimate();
        LatencyEstimate {
            estimated: self.options.mode == LatencyMode::Estimate,
            delay_s,
            std_s,
            compensated_s: self.reported().delay_s,
            placements: self.placements,
            coarse: self.coarse.profile(),
            fine: self.fine.as_ref().map(Group::profile).unwrap_or_default(),
        }
    }

    /// The delays (s) of every chain running: the coarse grid, then the fine chains if placed.
    pub fn delays_s(&self) -> Vec<f64> {
        let fine = self.fine.iter().flat_map(|g| g.chains.iter());
        self.coarse.chains.iter().chain(fine).map(|c| c.delay_s).collect()
    }

    /// The latency and its σ: the fine profile's vertex once it has settled and is concave,
    /// else the coarse one's; 0 σ for a fixed latency.
    fn delay_estimate(&self) -> (f64, f64) {
        if let LatencyMode::Fixed(d) = self.options.mode {
            return (d, 0.0);
        }
        let range = self.options.range_s;
        let std = |sigma: Option<f64>| sigma.unwrap_or(f64::INFINITY);
        let (cv, ci) = self.coarse.vertex(range);
        let coarse = (cv, std(ci));
        match &self.fine {
            Some(f) if f.epochs >= self.options.settle_epochs => {
                let (fv, fi) = f.vertex(range);
                // The larger of the curvature's and the batch-means σ (see `Group::batch_std`).
                match fi {
                    Some(sigma) => (fv, sigma),
                    None => coarse,
                }
            }
            _ => coarse,
        }
    }

    /// The chain whose estimate is reported: the fine centre chain once placed and fed (the
    /// fine chains re-centre when the latency leaves it by more than max(spacing, 3σ)), else
    /// the coarse chain nearest the latency estimate.
    fn reported(&self) -> &Chain {
        if let Some(rep) = &self.reporter {
            return rep;
        }
        // Fine chains placed at the very end of a record have no epoch yet: their estimate
        // would be "none" (seen on a real 150 s log whose fine chains moved at its last epoch).
        if let Some(f) = self.fine.as_ref().filter(|f| f.chains[1].epochs_taken > 0) {
            return &f.chains[1];
        }
        let v = self.delay_estimate().0;
        let dist = |c: &Chain| (c.delay_s - v).abs();
        self.coarse
            .chains
            .iter()
            .min_by(|a, b| dist(a).total_cmp(&dist(b)))
            .expect("chains exist")
    }

    /// Places the fine chains at the coarse vertex once the coarse profile has settled, and
    /// moves them when a profile puts the latency outside them by more than 3 of its σ (so
    /// they do not wander on noise: a 30 s profile is worth ≈ 20 ms, 20 min ≈ 3 ms).
    fn place_fine(&mut self) {
        if self.options.mode != LatencyMode::Estimate || self.coarse.epochs < self.options.settle_epochs {
            return;
        }
        let range = self.options.range_s;
        let h = self.options.fine_spacing_s;
        let std = |sigma: Option<f64>| sigma.unwrap_or(f64::INFINITY);
        let (coarse_v, coarse_info) = self.coarse.vertex(range);
        let target = match &self.fine {
            None => Some(coarse_v),
            Some(f) => {
                let c = self.fine_centre_s;
                let (fine_v, fine_info) = f.vertex(range);
                let fine_settled = f.epochs >= self.options.settle_epochs && fine_info.is_some();
                if fine_settled && (fine_v - c).abs() > h.max(3.0 * std(fine_info)) {
                    Some(fine_v)
                } else if (coarse_v - c).abs() > h.max(3.0 * std(coarse_info)) {
                    Some(coarse_v)
                } else {
                    None
                }
            }
        };
        let Some(centre) = target else {
            return;
        };
        let centre = centre.clamp(range.0 + h, range.1 - h);
        // The estimator to copy: the fine centre (it has learned at the nearest delay), else the
        // coarse chain nearest the new centre.
        let (template, sources) = {
            let source = match &self.fine {
                Some(f) => &f.chains[1],
                None => {
                    let dist = |c: &Chain| (c.delay_s - centre).abs();
                    self.coarse
                        .chains
                        .iter()
                        .min_by(|a, b| dist(a).total_cmp(&dist(b)))
                        .expect("chains exist")
                }
            };
            let st = source.asm.stats();
            (source.est.clone_box(), (st.imu_source, st.feedback_source))
        };
        if let Some(mut old) = self.fine.take() {
            // What is in flight in the old centre chain's reorder queue goes to its estimator
            // (it no longer counts towards the profile).
            let mut c = old.chains.swap_remove(1);
            c.asm.finish(&mut c.actions);
            c.apply();
        }
        let ingest = IngestConfig {
            imu_source: sources.0.or(self.ingest.imu_source),
            feedback_source: sources.1.or(self.ingest.feedback_source),
            ..self.ingest.clone()
        };
        let mut chains: Vec<Chain> = [centre - h, centre, centre + h]
            .iter()
            .map(|d| {
                let mut est = template.clone_box();
                est.restart();
                Chain::new(&ingest, *d, self.bias, self.noise, est)
            })
            .collect();
        if self.reporter.is_none() {
            chains[1].fit = self.fit_template.map(|(config, prior)| FitMonitor::new(config, prior));
        } else if self.placements == 0 {
            // The latency is located: the reporter starts afresh there (what it learned in the
            // middle of the range was learned at the wrong latency).
            let est = build_chain_estimator(self.method, &self.setup);
            let mut rep = Self::reporter_chain(&ingest, centre, self.bias, self.noise, est);
            rep.fit = self.fit_template.map(|(config, prior)| FitMonitor::new(config, prior));
            self.reporter = Some(rep);
        }
        // Only fine chains are reported from now on.
        for c in &mut self.coarse.chains {
            c.fit = None;
        }
        tracing::debug!(centre_s = centre, spacing_s = h, "latency fine chains placed");
        self.fine = Some(Group::new(chains));
        self.fine_centre_s = centre;
        self.placements += 1;
    }
}

impl LatencyTracker {
    /// A chain for the reporter: not part of any profile; it logs its estimator's refusals.
    fn reporter_chain(
        ingest: &IngestConfig,
        delay_s: f64,
        bias: [BiasModel; 3],
        noise: NoiseOverride,
        est: Box<dyn ChainEstimator>,
    ) -> Chain {
        let mut c = Chain::new(ingest, delay_s, bias, noise, est);
        c.profiled = false;
        c.restarts = Some(VecDeque::new());
        c.log_stream_restarts = false;
        c
    }

    /// Moves the reporter to the latency estimate once it is more than max(spacing / 2, σ)
    /// away (checked when a profile gained common epochs): a copy of itself, parameters and
    /// information kept, state restarted, its diagnostics told of the break.
    fn place_reporter(&mut self) {
        let epochs = self.coarse.epochs + self.fine.as_ref().map_or(0, |f| f.epochs);
        if self.placements == 0 || epochs == self.checked_epochs {
            return;
        }
        self.checked_epochs = epochs;
        let Some(rep) = self.reporter.as_ref() else {
            return;
        };
        let (delay_s, std_s) = self.delay_estimate();
        let h = self.options.fine_spacing_s;
        if !std_s.is_finite() || (delay_s - rep.delay_s).abs() <= (0.5 * h).max(std_s) {
            return;
        }
        let mut old = self.reporter.take().expect("checked");
        old.asm.finish(&mut old.actions);
        old.apply();
        let st = self.coarse.chains[0].asm.stats();
        let ingest = IngestConfig {
            imu_source: st.imu_source.or(self.ingest.imu_source),
            feedback_source: st.feedback_source.or(self.ingest.feedback_source),
            ..self.ingest.clone()
        };
        self.reporter_errors_before += old
            .asm
            .stats()
            .restarts
            .get(&RestartReason::EstimatorError)
            .copied()
            .unwrap_or(0);
        let mut est = old.est;
        est.restart();
        let mut rep = Self::reporter_chain(&ingest, delay_s, self.bias, self.noise, est);
        rep.fit = old.fit.map(|mut f| {
            f.restart();
            f
        });
        rep.restarts = old.restarts;
        tracing::debug!(delay_s, std_s, "reported estimator moved to the latency estimate");
        self.reporter = Some(rep);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fixed_latency_needs_no_likelihood_but_estimation_does() {
        let setup = Setup {
            initial_s_v_m2s3: [1e-3; 3],
            prior_std: nalgebra::SVector::repeat(1.0),
        };
        let cfg = IngestConfig::default();
        let bias = [BiasModel {
            tau_s: 3600.0,
            sigma_ss_mps2: 1e-3,
        }; 3];
        let fixed = LatencyOptions {
            mode: LatencyMode::Fixed(0.1),
            ..LatencyOptions::default()
        };
        let t = LatencyTracker::new(&cfg, bias, NoiseOverride::default(), Method::Cm, &setup, fixed).unwrap();
        assert_eq!(t.delays_s(), vec![0.1]);
        let err = LatencyTracker::new(
            &cfg,
            bias,
            NoiseOverride::default(),
            Method::Cm,
            &setup,
            LatencyOptions::default(),
        )
        .unwrap_err();
        assert!(matches!(err, LatencyError::NoLikelihood { method: Method::Cm }));
        let t = LatencyTracker::new(
            &cfg,
            bias,
            NoiseOverride::default(),
            Method::Mlx,
            &setup,
            LatencyOptions::default(),
        )
        .unwrap();
        assert_eq!(t.delays_s().len(), 5);
        assert!(t.coarse.chains.iter().all(|c| c.est.method() == Method::Mlx));
        assert!(t.reporter.is_none());
        // The white profile runs ml; the reported estimator is the one mlx, in the middle of the
        // range until the latency is first located.
        let white = LatencyOptions {
            white_profile: true,
            ..LatencyOptions::default()
        };
        let t = LatencyTracker::new(&cfg, bias, NoiseOverride::default(), Method::Mlx, &setup, white).unwrap();
        assert_eq!(t.estimator().method(), Method::Mlx);
        assert!((t.latency().compensated_s - 0.15).abs() < 1e-12);
        assert!(t.coarse.chains.iter().all(|c| c.est.method() == Method::Ml));
        let t = LatencyTracker::new(
            &cfg,
            bias,
            NoiseOverride::default(),
            Method::Mlx,
            &setup,
            LatencyOptions {
                mode: LatencyMode::Fixed(0.1),
                ..LatencyOptions::default()
            },
        )
        .unwrap();
        assert_eq!(t.estimator().method(), Method::Mlx);
        assert!(t.coarse.chains.iter().all(|c| c.est.method() == Method::Mlx));
    }
}
