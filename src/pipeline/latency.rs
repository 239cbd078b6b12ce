//! Feedback latency, estimated and compensated: a likelihood profile over parallel
//! assembler + estimator chains at different `feedback_delay_s`, refined online.
//!
//! GPS data arrive 0.10–0.15 s late relative to the IMU; ignored under 1–2 m/s² manoeuvres that
//! makes the white-model S_v several times too large (`/work/shared/notes/domain.md`). A feedback
//! sample stamped t describes the vehicle at t − d; each [`Assembler`] applies one constant d.
//!
//! # Method
//!
//! [`LatencyTracker`] runs chains, each an [`Assembler`] at one delay with its own estimator (or,
//! once the latency is located, a shadow of one: see below); every event goes to every chain,
//! and each reports the log-likelihood its epochs add ([`VrwEstimator::log_likelihood`]).
//! Chains are compared on the same feedback samples only: an epoch is keyed by its feedback
//! sample's message time (effective time + d), and a key counts once every chain of the group
//! has it (keys some chain lacks, at a restart for example, are dropped). A chain's sum ℓ(d) is
//! the (prequential) likelihood at d.
//!
//! - **Coarse grid**: K chains (default 5) evenly over the configured range (default 0–0.3 s),
//!   for the whole record.
//! - **Fine chains**: once the coarse profile has `settle_epochs` common epochs, three chains at
//!   the coarse vertex and ± `fine_spacing_s` (default 10 ms), copies of the nearest chain's
//!   estimator (its learned parameters and information; its state restarts) behind fresh
//!   assemblers with the sources it had chosen. They move when a profile puts the latency
//!   outside them by more than max(spacing, 3σ) of that profile: the fine one once it has
//!   settled, else the coarse one (so they do not wander on noise: 30 s of a 10 Hz GPS under
//!   1–2 m/s² manoeuvres pin the latency to ≈ 20 ms, 20 minutes to ≈ 3 ms). A profile moves
//!   them only once its σ includes the batch-means check below (8 batches of 300 common
//!   epochs, 4 minutes of a 10 Hz GPS): the curvature alone understates the scatter, and on a
//!   vehicle without latency (the edge of the range) the chains then moved on noise, 0.05 →
//!   0.01 → 0.08 → 0.035 → 0.01 s within the first 200 s of a soak flight; the full estimator,
//!   moved with them, learned at 80 ms what took the rest of the flight to unlearn (its S_v
//!   0.7 of the truth with twice the σ of a run whose chains stayed, on the same simulated
//!   flight).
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
//! **Until the latency is first located** every coarse chain runs the method asked for, and the
//! S_v reported is that of the coarse chain nearest the latency estimate (every coarse chain is
//! diagnosed, [`crate::diagnostics`]). At the first placement the fine centre chain starts as a
//! copy of the nearest coarse chain's estimator (its learned parameters and information; its
//! state restarts).
//!
//! **From then on, with `mlx`, one estimator runs** — the fine centre chain's, the one reported
//! and diagnosed — and every other chain of both profiles is a **shadow** of it
//! ([`crate::estimators::mlx::MlxShadow`]): the mean of the filter alone at its own delay, run
//! with the full estimator's gains for the same feedback sample. A shadow integrates no IMU: its
//! interval's Δv and Δp come from running integrals of the first chain's IMU pieces
//! ([`crate::ingest::accel_log`]; exact for the piecewise-constant holds the assemblers
//! integrate), and F and the feedback rows from the full chain's epoch (F differs between
//! latencies only through the attitude over the shift, in the bias coupling). For a
//! given θ the filter's covariance does not depend on the measured values, so a shadow's ℓ(d) is
//! the likelihood at d under the full estimator's θ (a conditional profile; latency is a
//! parameter of the mean and θ one of the covariance, so their cross information vanishes at the
//! optimum and the curvature in d is that of the joint likelihood). Following the latency
//! estimate with the full estimator is then coordinate ascent. Every epoch of the full chain is
//! a gain record handed to every shadow, which runs it once the first chain's IMU covers the
//! window at its own delay. When the fine chains move, the full estimator
//! moves with them (parameters and information kept, state restarted, its diagnostics carried
//! across the move as across a feedback gap: a move is within max(spacing, 3σ) of the
//! latency). Why not one estimator from the start: what `mlx` learns at a latency far from the
//! truth (an S_v and Gauss–Markov errors that absorb the misalignment) takes long to unlearn.
//! Run from the middle of the range and moved at the first placement, it read 0.85 of the truth
//! on the Gauss–Markov case of `tests/real_feedback.rs` (1.02 with the start above).
//!
//! `ml` has no shadows (its filter is not laid out for them, and an epoch of it is a fifth of
//! an `mlx` one): all its chains run the estimator, the fine centre chain is reported once
//! placed and fed, and its diagnostics also carry across moves.
//!
//! **Tried and dropped.** *A white profile* (`ml` chains, with one `mlx` estimator at the
//! estimate): the white model's profile is biased where the feedback has errors it does not
//! model; on the exact generator of `tests/real_feedback.rs` it put the latency at 115 ± 74 ms
//! for a true 0 with a Gauss–Markov GPS velocity error, and at 0 ± 4 ms for a true 120 ms with
//! every effect at once. *Thinning the coarse grid* once the fine profile settled (keeping only
//! the three chains its vertex is read from): the coarse parabola then flips between two
//! neighbouring triples as the best chain changes, and with a 0.12 s latency the fine chains
//! were moved 20 times instead of 5.
//!
//! **Cost.** After the first placement: one `mlx` estimator with its diagnostics (and up to
//! three frozen held-out copies of it), plus K + 3 assemblers (8 by default) and K + 2 shadows
//! (≈ 1/50 of an `mlx` epoch each); before it, K `mlx` chains. With a fixed latency
//! ([`LatencyMode::Fixed`]) there is one chain and no overhead. `benches/replay.rs` measures it
//! (`pipeline/default_per_feedback_epoch`).
//!
//! **Counts.** Every chain that runs an assembler gets the same events, so
//! [`LatencyTracker::stats`] (what ingestion saw, used, skipped and restarted) is the first
//! coarse chain's, whose assembler runs throughout and sees the whole stream
//! and never retires. Fine chains are replaced when they move: the samples in flight in a
//! retired chain's reorder queue (at most `reorder_window_s` + d of data) are finished there
//! and not seen by the new chains. The fine chains have their sources fixed to
//! those the coarse chain had chosen, so a later source upgrade is not followed by the estimate
//! (the counts follow it). Estimator refusals ([`RestartReason::EstimatorError`]) are those of
//! the reported estimator.

use std::collections::VecDeque;
use std::sync::Arc;

use nalgebra::{SMatrix, SVector};

use crate::diagnostics::{DiagnosticsConfig, FitMonitor};
use crate::estimators::cm::CovarianceMatching;
use crate::estimators::ml::MaximumLikelihood;
use crate::estimators::mlx::{EpochGains, ExtendedMl, MeanInput, MlxShadow};
use crate::estimators::{Method, Setup, SvEstimate, VrwEstimator};
use crate::ingest::accel_log::{AccelerationLog, Window};
use crate::ingest::assemble::{Action, Assembler, Epoch, IngestStats, NoiseOverride};
use crate::ingest::config::IngestConfig;
use crate::ingest::event::Event;
use crate::ingest::latency_options::{LatencyEstimate, LatencyMode, LatencyOptions, ProfilePoint};
use crate::ingest::reason::{RestartReason, SkipReason};
use crate::ingest::strapdown::{AXES, STATES};
use crate::model::{BiasModel, Observation, POS, STATES_PER_AXIS, VEL};

/// Largest number of keyed log-likelihood terms a chain holds while waiting for the others.
const MAX_PENDING: usize = 4096;
/// Largest number of restarts held between two [`LatencyTracker::drain_restarts`] calls.
const MAX_RESTARTS: usize = 256;

/// A callback that sees every epoch fed to an estimator (tests and diagnostics).
pub type EpochObserver = Box<dyn FnMut(&Epoch) + Send>;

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

/// An estimator a chain can hold, copy and make forget.
trait ChainEstimator: VrwEstimator<STATES, AXES> + Send {
    fn clone_box(&self) -> Box<dyn ChainEstimator>;
    fn as_estimator(&self) -> &dyn VrwEstimator<STATES, AXES>;
    /// Records gains for shadows from now on; false when the method has no shadows.
    fn record_gains(&mut self) -> bool {
        false
    }
    /// The last epoch's gains, when recorded and taken.
    fn gains(&self) -> Option<&EpochGains> {
        None
    }
    /// A shadow at the estimator's current state.
    fn shadow(&self) -> Option<Shadow> {
        None
    }
}

/// The shadow of the full chain's estimator at another latency.
type Shadow = MlxShadow<STATES, AXES>;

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
    fn record_gains(&mut self) -> bool {
        ExtendedMl::record_gains(self);
        true
    }
    fn gains(&self) -> Option<&EpochGains> {
        ExtendedMl::gains(self)
    }
    fn shadow(&self) -> Option<Shadow> {
        Some(ExtendedMl::shadow(self))
    }
}

fn build_chain_estimator(method: Method, setup: &Setup<STATES, AXES>) -> Box<dyn ChainEstimator> {
    match method {
        Method::Cm => Box::new(CovarianceMatching::new(setup)),
        Method::Ml => Box::new(MaximumLikelihood::new(setup)),
        Method::Mlx => Box::new(ExtendedMl::new(setup)),
    }
}

/// What shadows need of one epoch of the full chain: its feedback sample and its gains.
struct GainRecord {
    /// The feedback sample's message time (µs): effective time + delay.
    key_us: u64,
    /// The previous epoch's key, when this one continues a stack.
    prev_key_us: Option<u64>,
    /// The full chain's delay (s).
    delay_s: f64,
    /// The base F of the full chain's interval: it differs from a shadow's only through the
    /// attitude over the shift, in the bias coupling (≈ 1e-5 m/s per epoch for a bias of
    /// 1 mm/s² turning 10° within the shift), which a shadow ignores.
    f: SMatrix<f64, STATES, STATES>,
    /// The feedback rows: the same sample, on the plane every chain shares.
    obs: Observation<STATES>,
    gains: EpochGains,
}

/// Largest number of gain records a shadow holds waiting for the IMU to cover its window.
const MAX_QUEUED: usize = 256;

/// What a chain runs: the estimator itself, or a shadow of the full chain's.
enum Engine {
    Full(Box<dyn ChainEstimator>),
    Shadow(Box<ShadowEngine>),
}

/// A shadow and the full chain's records it holds until the IMU covers their windows at its
/// delay.
struct ShadowEngine {
    filter: Shadow,
    queue: VecDeque<Arc<GainRecord>>,
}

impl ShadowEngine {
    fn new(filter: Shadow) -> Box<Self> {
        Box::new(Self {
            filter,
            queue: VecDeque::new(),
        })
    }
}

/// One assembler + estimator (or shadow) at one delay.
struct Chain {
    delay_s: f64,
    delay_us: u64,
    asm: Assembler,
    engine: Engine,
    actions: Vec<Action>,
    /// (feedback message time µs, log-likelihood of that epoch) not yet matched.
    pending: VecDeque<(u64, f64)>,
    /// ℓ over the group's common epochs.
    ll: f64,
    /// The diagnostics of this chain's fit, while it may be reported.
    fit: Option<FitMonitor<STATES, AXES>>,
    /// Sees every epoch before the estimator does (installed on one chain).
    observer: Option<EpochObserver>,
    /// Restarts (reason, stream time µs) since the last drain, kept by one chain.
    restarts: Option<VecDeque<(RestartReason, u64)>>,
    /// Whether `restarts` records the stream's restarts (else only the refusals of the
    /// estimator).
    log_stream_restarts: bool,
    /// Whether `restarts` records the refusals of the estimator.
    log_estimator_errors: bool,
    /// Epochs the estimator took (carried with it when it moves to another chain), or the
    /// shadow took.
    epochs_taken: u64,
    /// Whether events go to this chain's assembler: every chain running the estimator, and the
    /// first chain (the stream's counts, restarts and IMU pieces); other shadows integrate no
    /// IMU themselves.
    listens: bool,
    /// The key of the full estimator's last epoch in this chain's stack.
    last_key_us: Option<u64>,
}

impl Chain {
    fn new(ingest: &IngestConfig, delay_s: f64, bias: [BiasModel; 3], noise: NoiseOverride, engine: Engine) -> Self {
        let config = IngestConfig {
            feedback_delay_s: delay_s,
            ..ingest.clone()
        };
        Self {
            delay_s,
            delay_us: config.feedback_delay_us(),
            asm: Assembler::new(&config, bias, noise),
            engine,
            actions: Vec::new(),
            pending: VecDeque::new(),
            ll: 0.0,
            fit: None,
            observer: None,
            restarts: None,
            log_stream_restarts: true,
            log_estimator_errors: true,
            epochs_taken: 0,
            listens: true,
            last_key_us: None,
        }
    }

    fn full(
        ingest: &IngestConfig,
        delay_s: f64,
        bias: [BiasModel; 3],
        noise: NoiseOverride,
        est: Box<dyn ChainEstimator>,
    ) -> Self {
        Self::new(ingest, delay_s, bias, noise, Engine::Full(est))
    }

    fn estimator(&self) -> Option<&dyn ChainEstimator> {
        match &self.engine {
            Engine::Full(est) => Some(est.as_ref()),
            Engine::Shadow(_) => None,
        }
    }

    fn estimator_errors(&self) -> u64 {
        self.asm
            .stats()
            .restarts
            .get(&RestartReason::EstimatorError)
            .copied()
            .unwrap_or(0)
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

    fn push(&mut self, event: Event, records: &mut Vec<Arc<GainRecord>>) {
        if self.listens {
            self.asm.push(event, &mut self.actions);
            self.apply(records);
        }
    }

    /// Feeds the actions to the estimator (an epoch it refuses restarts it), keys the
    /// log-likelihood each epoch added, appends its gain records to `records` when it has
    /// shadows, and shows each accepted epoch to the diagnostics. A shadow's own epochs only
    /// reach the observer: it runs on the full chain's records ([`Self::drain`]).
    fn apply(&mut self, records: &mut Vec<Arc<GainRecord>>) {
        let mut actions = std::mem::take(&mut self.actions);
        for action in actions.drain(..) {
            match action {
                Action::Epoch(ep) => {
                    if let Some(obs) = self.observer.as_mut() {
                        obs(&ep);
                    }
                    match &mut self.engine {
                        Engine::Full(est) => {
                            let before = est.log_likelihood();
                            match est.step(ep.interval.as_ref(), &ep.obs) {
                                Ok(()) => {
                                    self.epochs_taken += 1;
                                    let key_us = ep.time_us + self.delay_us;
                                    if let (Some(b), Some(a), true) =
                                        (before, est.log_likelihood(), ep.interval.is_some())
                                    {
                                        self.pending.push_back((key_us, a - b));
                                        if self.pending.len() > MAX_PENDING {
                                            self.pending.pop_front();
                                        }
                                    }
                                    if let Some(g) = est.gains() {
                                        let prev_key_us = if g.starts_stack() { None } else { self.last_key_us };
                                        records.push(Arc::new(GainRecord {
                                            key_us,
                                            prev_key_us,
                                            delay_s: self.delay_s,
                                            f: ep.interval.as_ref().map_or_else(SMatrix::identity, |iv| iv.f),
                                            obs: ep.obs.clone(),
                                            gains: g.clone(),
                                        }));
                                    }
                                    self.last_key_us = Some(key_us);
                                    if let Some(fit) = self.fit.as_mut() {
                                        fit.epoch(ep.interval.as_ref(), &ep.obs, est.as_estimator());
                                    }
                                }
                                Err(e) => {
                                    tracing::debug!(error = %e, time_us = ep.time_us, delay_s = self.delay_s, "estimator refused an epoch; restarting it");
                                    est.restart();
                                    self.last_key_us = None;
                                    if let Some(fit) = self.fit.as_mut() {
                                        fit.restart();
                                    }
                                    self.asm.estimator_failed();
                                    self.note_restart(RestartReason::EstimatorError, ep.time_us);
                                }
                            }
                        }
                        Engine::Shadow(_) => {}
                    }
                }
                Action::Restart { reason, time_us } => {
                    match &mut self.engine {
                        Engine::Full(est) => {
                            est.restart();
                            self.last_key_us = None;
                            if let Some(fit) = self.fit.as_mut() {
                                fit.restart();
                            }
                        }
                        Engine::Shadow(_) => {}
                    }
                    self.note_restart(reason, time_us);
                }
            }
        }
        self.actions = actions;
    }

    /// Hands a shadow the full chain's new records.
    fn receive(&mut self, records: &[Arc<GainRecord>]) {
        if let Engine::Shadow(sh) = &mut self.engine {
            sh.queue.extend(records.iter().cloned());
            while sh.queue.len() > MAX_QUEUED {
                sh.queue.pop_front();
                sh.filter.desync();
            }
        }
    }
}

/// Runs a shadow at `delay_us` on its queued records whose windows `log` covers, keying their
/// log-likelihood in `pending`; returns the epochs it took. A window without IMU data breaks
/// the shadow's chain.
fn drain_shadow(
    sh: &mut ShadowEngine,
    log: &AccelerationLog,
    delay_us: u64,
    pending: &mut VecDeque<(u64, f64)>,
) -> u64 {
    let delay_s = delay_us as f64 * 1e-6;
    let mut taken = 0;
    while let Some(rec) = sh.queue.front() {
        let lead_s = rec.delay_s - delay_s;
        let ll = match rec.prev_key_us {
            _ if rec.gains.starts_stack() => sh.filter.step(None, &rec.obs, &rec.gains, lead_s),
            None => {
                sh.filter.desync();
                None
            }
            Some(prev_us) => {
                let (t0, t1) = (prev_us.saturating_sub(delay_us), rec.key_us.saturating_sub(delay_us));
                match log.window(t0, t1) {
                    Window::NotYet => break,
                    Window::Missing => {
                        sh.filter.desync();
                        None
                    }
                    Window::Change { delta_p_m, delta_v_mps } => {
                        let mut u = SVector::<f64, STATES>::zeros();
                        for j in 0..AXES {
                            u[STATES_PER_AXIS * j + POS] = delta_p_m[j];
                            u[STATES_PER_AXIS * j + VEL] = delta_v_mps[j];
                        }
                        let mean = MeanInput {
                            dt_s: (rec.key_us - prev_us) as f64 * 1e-6,
                            f: rec.f,
                            u,
                        };
                        sh.filter.step(Some(&mean), &rec.obs, &rec.gains, lead_s)
                    }
                }
            }
        };
        if let Some(ll) = ll {
            pending.push_back((rec.key_us, ll));
            if pending.len() > MAX_PENDING {
                pending.pop_front();
            }
        }
        taken += 1;
        sh.queue.pop_front();
    }
    taken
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

    /// Whether the profile's σ includes the batch-means check ([`MIN_SCORE_BATCHES`] batches):
    /// before that it is the curvature's alone, which understates the scatter (see
    /// [`Self::batch_std`]), and a move on it is a move on noise.
    fn batch_checked(&self) -> bool {
        self.batches.len() >= MIN_SCORE_BATCHES
    }

    fn push(&mut self, event: Event, records: &mut Vec<Arc<GainRecord>>) {
        for c in &mut self.chains {
            c.push(event, records);
        }
    }

    fn finish(&mut self, records: &mut Vec<Arc<GainRecord>>) {
        for c in self.chains.iter_mut().filter(|c| c.listens) {
            c.asm.finish(&mut c.actions);
            c.apply(records);
        }
    }

    /// Runs the shadows on the full chain's records (their IMU windows from `log`), then sums
    /// the common epochs.
    fn drain(&mut self, records: &[Arc<GainRecord>], log: Option<&AccelerationLog>) {
        for c in &mut self.chains {
            c.receive(records);
            if let (Engine::Shadow(sh), Some(log)) = (&mut c.engine, log) {
                c.epochs_taken += drain_shadow(sh, log, c.delay_us, &mut c.pending);
            }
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
    /// edge and the next two), clamped into `range`, with its σ: the largest of the curvature's,
    /// the batch-means one and the batch jackknife of the vertex itself (`None` when the three
    /// points are not concave).
    ///
    /// The jackknife ([`Self::jackknife_std`]) is there because the profile is not always a
    /// parabola at the scale of its chains. The IMU noise that a shift of d moves from one
    /// interval into the next makes ℓ(d) a rough random function of d (its steps grow as √N,
    /// the latency's curvature as N): on the fake vehicle (no latency, 1–2 mm/s² of jerk, IMU
    /// noise 0.45 m/s² per sample) 25 ms apart chains differed by 12–17 in ℓ after 600 s at
    /// random, the vertex of 8 seeds spread over 0–0.28 s, and the three-point curvature
    /// (and the batch-means σ, which takes the curvature as known) read 3–11 ms. A vertex read
    /// off such a curvature moved the fine chains on noise and put the latency at the range end
    /// with a σ small enough for the range-end check to refuse. The jackknife's σ is the scatter
    /// of the vertex over the data's own batches, curvature included: equal to the others where
    /// the profile is a parabola (asymptotically, for a smooth function of batch sums), as large
    /// as the vertex's wandering where it is not.
    fn vertex(&self, range: (f64, f64)) -> (f64, Option<f64>) {
        let ll: Vec<f64> = self.chains.iter().map(|c| c.ll).collect();
        let Some((vertex, mid, h, d2)) = self.parabola(&ll, range) else {
            return (self.best_delay(), None);
        };
        let curvature_std = h / (-d2).sqrt();
        let std = curvature_std
            .max(self.batch_std(mid, h, d2).unwrap_or(0.0))
            .max(self.jackknife_std(&ll, range).unwrap_or(0.0));
        (vertex, Some(std))
    }

    /// The vertex (clamped into `range`) of the parabola through the best of `ll` (one per
    /// chain) and its neighbours, with the centre index, spacing and second difference; `None`
    /// for fewer than three chains or three points that are not concave.
    fn parabola(&self, ll: &[f64], range: (f64, f64)) -> Option<(f64, usize, f64, f64)> {
        let k = self.chains.len();
        if k < 3 {
            return None;
        }
        let best = (0..k).max_by(|a, b| ll[*a].total_cmp(&ll[*b])).expect("chains exist");
        let mid = best.clamp(1, k - 2);
        let h = self.chains[mid + 1].delay_s - self.chains[mid].delay_s;
        let d2 = ll[mid + 1] - 2.0 * ll[mid] + ll[mid - 1];
        if d2 >= 0.0 || h <= 0.0 {
            return None;
        }
        let vertex = self.chains[mid].delay_s - h * (ll[mid + 1] - ll[mid - 1]) / (2.0 * d2);
        Some((vertex.clamp(range.0, range.1), mid, h, d2))
    }

    /// The delete-one-batch jackknife σ of the vertex ([`MIN_SCORE_BATCHES`] batches or more):
    /// with v₍b₎ the vertex of the profile without batch b (the best chain's delay where that
    /// profile is not concave), `σ² = (B−1)/B Σ_b (v₍b₎ − v̄)²`.
    fn jackknife_std(&self, ll: &[f64], range: (f64, f64)) -> Option<f64> {
        let b = self.batches.len();
        if b < MIN_SCORE_BATCHES {
            return None;
        }
        let mut without = vec![0.0; ll.len()];
        let vertices: Vec<f64> = self
            .batches
            .iter()
            .map(|batch| {
                for ((w, l), x) in without.iter_mut().zip(ll).zip(batch) {
                    *w = l - x;
                }
                match self.parabola(&without, range) {
                    Some((v, ..)) => v,
                    None => {
                        let best = (0..ll.len()).max_by(|i, j| without[*i].total_cmp(&without[*j]));
                        self.chains[best.expect("chains exist")].delay_s
                    }
                }
            })
            .collect();
        let mean = vertices.iter().sum::<f64>() / b as f64;
        let ss = vertices.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>();
        Some((ss * (b - 1) as f64 / b as f64).sqrt())
    }

    /// The best chain's delay.
    fn best_delay(&self) -> f64 {
        let best = self
            .chains
            .iter()
            .max_by(|a, b| a.ll.total_cmp(&b.ll))
            .expect("chains exist");
        best.delay_s
    }

    /// The chain whose delay is nearest `delay_s`.
    fn nearest(&self, delay_s: f64) -> &Chain {
        let dist = |c: &Chain| (c.delay_s - delay_s).abs();
        self.chains
            .iter()
            .min_by(|a, b| dist(a).total_cmp(&dist(b)))
            .expect("chains exist")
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
    /// Whether the profile runs one full chain and shadows of it (`mlx`), else every chain
    /// runs the method.
    shadowed: bool,
    /// The full chain's gain records not yet handed to the shadows.
    records: Vec<Arc<GainRecord>>,
    /// Refusals of the full estimator in chains it has left.
    full_errors_before: u64,
    /// Common epochs of the profiles when the fine chains' place was last checked.
    checked_epochs: usize,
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

/// What the IMU acceleration log keeps beyond the latency range, the reorder window and the
/// longest feedback interval (s).
const ACCEL_LOG_MARGIN_S: f64 = 5.0;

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
        let est = build_chain_estimator(method, setup);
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
        let shadowed = options.mode == LatencyMode::Estimate && est.clone_box().record_gains();
        let mut chains: Vec<Chain> = delays
            .iter()
            .map(|d| Chain::full(ingest, *d, bias, noise, est.clone_box()))
            .collect();
        // The first chain sees every event from the start and never retires: it reports the
        // restarts (they come from the stream, the same in every chain; once shadows run, the
        // full chain reports its estimator's refusals).
        chains[0].restarts = Some(VecDeque::new());
        if shadowed {
            // The first chain's IMU pieces give the shadows their windows.
            let keep_s = options.range_s.1 + ingest.reorder_window_s + ingest.max_gap_s + ACCEL_LOG_MARGIN_S;
            chains[0].asm.log_accelerations(keep_s);
        }
        Ok(Self {
            ingest: ingest.clone(),
            bias,
            noise,
            options,
            coarse: Group::new(chains),
            fine: None,
            fine_centre_s: delays[0],
            placements: 0,
            shadowed,
            records: Vec::new(),
            full_errors_before: 0,
            checked_epochs: 0,
            fit_template: None,
        })
    }

    /// Diagnoses the fit of every chain that may be reported ([`FitMonitor`] with `config`,
    /// held-out filters started from `prior_std`): the coarse chains until the fine ones are
    /// placed, then the fine centre chain from its placement on.
    pub fn with_diagnostics(mut self, config: DiagnosticsConfig, prior_std: nalgebra::SVector<f64, STATES>) -> Self {
        let monitor = || Some(FitMonitor::new(config, prior_std));
        match self.fine.as_mut() {
            Some(f) => f.chains[1].fit = monitor(),
            None => {
                for c in &mut self.coarse.chains {
                    c.fit = monitor();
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
        if let Some(r) = self.full_chain_mut().and_then(|c| c.restarts.as_mut()) {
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
    /// estimator (or shadow) on what it produced.
    pub fn push(&mut self, event: Event) {
        self.coarse.push(event, &mut self.records);
        if let Some(f) = self.fine.as_mut() {
            f.push(event, &mut self.records);
        }
        self.drain();
        self.place_fine();
    }

    /// The shadows take the full chain's new records and run what the IMU covers; the profiles
    /// sum their common epochs.
    fn drain(&mut self) {
        let records = std::mem::take(&mut self.records);
        // The first chain's acceleration log is lent to every shadow, its own included.
        let log = self.coarse.chains[0].asm.take_acceleration_log();
        self.coarse.drain(&records, log.as_ref());
        if let Some(f) = self.fine.as_mut() {
            f.drain(&records, log.as_ref());
        }
        self.coarse.chains[0].asm.put_acceleration_log(log);
        self.records = records;
        self.records.clear();
    }

    /// Counts messages skipped outside ingestion (as [`Assembler::count_skipped`]).
    pub fn count_skipped(&mut self, reason: SkipReason, n: u64) {
        let fine = self.fine.iter_mut().flat_map(|g| g.chains.iter_mut());
        for c in self.coarse.chains.iter_mut().chain(fine) {
            c.asm.count_skipped(reason, n);
        }
    }

    /// Ends the stream (as [`Assembler::finish`]).
    pub fn finish(&mut self) {
        self.coarse.finish(&mut self.records);
        if let Some(f) = self.fine.as_mut() {
            f.finish(&mut self.records);
        }
        self.drain();
    }

    /// The estimate of the reported estimator; `None` before its first epoch.
    pub fn estimate(&self) -> Option<[SvEstimate; AXES]> {
        (self.reported().epochs_taken > 0).then(|| self.estimator().s_v())
    }

    /// The estimator of the chain at the compensated latency.
    pub fn estimator(&self) -> &dyn VrwEstimator<STATES, AXES> {
        self.reported()
            .estimator()
            .expect("the reported chain runs the estimator")
            .as_estimator()
    }

    /// What ingestion saw, used, skipped and restarted, counted by the first coarse chain: it
    /// sees the whole stream and never retires, and every chain gets the same events. Refusals
    /// are those of the reported estimator.
    pub fn stats(&self) -> IngestStats {
        let mut stats = self.coarse.chains[0].asm.stats();
        if let Some(full) = self.full_chain() {
            stats.restarts.remove(&RestartReason::EstimatorError);
            let n = self.full_errors_before + full.estimator_errors();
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

    /// Once shadows run: the chain running the estimator they follow, the fine centre.
    fn full_chain(&self) -> Option<&Chain> {
        self.fine.as_ref().filter(|_| self.shadowed).map(|f| &f.chains[1])
    }

    fn full_chain_mut(&mut self) -> Option<&mut Chain> {
        self.fine.as_mut().filter(|_| self.shadowed).map(|f| &mut f.chains[1])
    }

    /// The chain whose estimate is reported: once shadows run the full chain; else the fine
    /// centre chain once placed and fed (the fine chains re-centre when the latency leaves it
    /// by more than max(spacing, 3σ)), else the coarse chain nearest the latency estimate.
    fn reported(&self) -> &Chain {
        if let Some(full) = self.full_chain() {
            return full;
        }
        // Fine chains placed at the very end of a record have no epoch yet: their estimate
        // would be "none" (seen on a real 150 s log whose fine chains moved at its last epoch).
        if let Some(f) = self.fine.as_ref().filter(|f| f.chains[1].epochs_taken > 0) {
            return &f.chains[1];
        }
        self.coarse.nearest(self.delay_estimate().0)
    }

    /// Where the fine chains should be centred now, if they should move: at the coarse vertex
    /// once the coarse profile has settled, then wherever a profile puts the latency outside
    /// them by more than max(spacing, 3σ) of that profile (so they do not wander on noise: a
    /// 30 s profile is worth ≈ 20 ms, 20 min ≈ 3 ms).
    fn fine_target(&mut self) -> Option<f64> {
        if self.options.mode != LatencyMode::Estimate || self.coarse.epochs < self.options.settle_epochs {
            return None;
        }
        // The profiles change only when they gain common epochs.
        let epochs = self.coarse.epochs + self.fine.as_ref().map_or(0, |f| f.epochs);
        if epochs == self.checked_epochs {
            return None;
        }
        self.checked_epochs = epochs;
        let range = self.options.range_s;
        let h = self.options.fine_spacing_s;
        let std = |sigma: Option<f64>| sigma.unwrap_or(f64::INFINITY);
        let (coarse_v, coarse_info) = self.coarse.vertex(range);
        let target = match &self.fine {
            None => Some(coarse_v),
            Some(f) => {
                let c = self.fine_centre_s;
                let (fine_v, fine_info) = f.vertex(range);
                let fine_settled = f.epochs >= self.options.settle_epochs && fine_info.is_some() && f.batch_checked();
                if fine_settled && (fine_v - c).abs() > h.max(3.0 * std(fine_info)) {
                    Some(fine_v)
                } else if self.coarse.batch_checked() && (coarse_v - c).abs() > h.max(3.0 * std(coarse_info)) {
                    Some(coarse_v)
                } else {
                    None
                }
            }
        };
        target.map(|t| t.clamp(range.0 + h, range.1 - h))
    }

    /// Places (or moves) the fine chains when [`Self::fine_target`] says so.
    fn place_fine(&mut self) {
        let Some(centre) = self.fine_target() else {
            return;
        };
        let h = self.options.fine_spacing_s;
        let first = self.fine.is_none();
        // Every chain expresses positions on the first chain's plane.
        let plane = self.coarse.chains[0].asm.tangent_plane();
        let (centre_chain, sources) = if self.shadowed && !first {
            self.move_full_estimator()
        } else {
            self.copy_nearest_estimator(centre)
        };
        let ingest = IngestConfig {
            imu_source: sources.0.or(self.ingest.imu_source),
            feedback_source: sources.1.or(self.ingest.feedback_source),
            ..self.ingest.clone()
        };
        let (mut est, fit, restarts, epochs_taken) = centre_chain;
        est.restart();
        if first && self.shadowed {
            self.shadow_coarse_chains();
            est.record_gains();
        }
        let side = |d: f64| {
            let engine = if self.shadowed {
                Engine::Shadow(ShadowEngine::new(Shadow::new()))
            } else {
                let mut copy = est.clone_box();
                copy.restart();
                Engine::Full(copy)
            };
            let mut c = Chain::new(&ingest, d, self.bias, self.noise, engine);
            c.listens = !self.shadowed;
            c
        };
        let mut chains = vec![side(centre - h), side(centre + h)];
        let mut centre_chain = Chain::full(&ingest, centre, self.bias, self.noise, est);
        // The diagnostics start afresh at the first placement (what they saw was at a latency
        // the profile may rule out) and carry across later moves, which are within max(spacing,
        // 3σ) of the latency: they are told of the break as of a feedback gap.
        centre_chain.fit = match (first, fit) {
            (false, Some(mut f)) => {
                f.restart();
                Some(f)
            }
            _ => self.fit_template.map(|(config, prior)| FitMonitor::new(config, prior)),
        };
        if self.shadowed {
            centre_chain.restarts = restarts.or_else(|| Some(VecDeque::new()));
            centre_chain.log_estimator_errors = true;
            centre_chain.log_stream_restarts = false;
            centre_chain.epochs_taken = epochs_taken;
        }
        chains.insert(1, centre_chain);
        for c in &mut chains {
            c.asm.share_tangent_plane(plane);
        }
        // Only fine chains are reported from now on.
        for c in &mut self.coarse.chains {
            c.fit = None;
        }
        tracing::debug!(
            centre_s = centre,
            spacing_s = h,
            coarse_epochs = self.coarse.epochs,
            coarse_vertex = ?self.coarse.vertex(self.options.range_s),
            "latency fine chains placed"
        );
        self.fine = Some(Group::new(chains));
        self.fine_centre_s = centre;
        self.placements += 1;
    }

    /// Takes the full estimator out of the fine centre chain, which retires, with its
    /// diagnostics, restart log, epoch count and the sources its chain had chosen.
    fn move_full_estimator(&mut self) -> (CentreParts, Sources) {
        let mut old = self.fine.take().expect("the fine chains are placed");
        // What is in flight in the old centre chain's reorder queue goes to its estimator (and
        // its records to the shadows; it no longer counts towards the profile).
        let mut c = old.chains.swap_remove(1);
        c.asm.finish(&mut c.actions);
        c.apply(&mut self.records);
        self.full_errors_before += c.estimator_errors();
        let st = c.asm.stats();
        Self::centre_parts(c, (st.imu_source, st.feedback_source))
    }

    fn centre_parts(chain: Chain, sources: Sources) -> (CentreParts, Sources) {
        let Engine::Full(est) = chain.engine else {
            unreachable!("the centre chain runs the estimator");
        };
        ((est, chain.fit, chain.restarts, chain.epochs_taken), sources)
    }

    /// Without shadows: a copy of the estimator nearest the new centre (the fine centre, which
    /// has learned at the nearest delay, else the nearest coarse chain), with the old centre's
    /// diagnostics; the old fine chains retire.
    fn copy_nearest_estimator(&mut self, centre: f64) -> (CentreParts, Sources) {
        let source = match &self.fine {
            Some(f) => &f.chains[1],
            None => self.coarse.nearest(centre),
        };
        let st = source.asm.stats();
        let epochs_taken = source.epochs_taken;
        let est = source
            .estimator()
            .expect("before shadows every chain runs the estimator")
            .clone_box();
        let mut fit = None;
        if let Some(mut old) = self.fine.take() {
            // What is in flight in the old centre chain's reorder queue goes to its estimator
            // (it no longer counts towards the profile).
            let mut c = old.chains.swap_remove(1);
            c.asm.finish(&mut c.actions);
            c.apply(&mut self.records);
            fit = c.fit.take();
        }
        ((est, fit, None, epochs_taken), (st.imu_source, st.feedback_source))
    }

    /// From the first placement on, the coarse chains are shadows of the fine centre's
    /// estimator, each continuing from its own estimator's state; the first chain's refusals
    /// before then are those of the reported estimator.
    fn shadow_coarse_chains(&mut self) {
        self.full_errors_before = self.coarse.chains[0].estimator_errors();
        for (i, c) in self.coarse.chains.iter_mut().enumerate() {
            let shadow = c.estimator().and_then(|est| est.shadow()).unwrap_or_default();
            c.engine = Engine::Shadow(ShadowEngine::new(shadow));
            c.log_estimator_errors = false;
            // Only the first keeps its assembler running (the stream's counts and IMU pieces).
            c.listens = i == 0;
        }
    }
}

/// What the fine centre chain takes over: the estimator, its diagnostics, restart log and
/// epoch count.
type CentreParts = (
    Box<dyn ChainEstimator>,
    Option<FitMonitor<STATES, AXES>>,
    Option<VecDeque<(RestartReason, u64)>>,
    u64,
);

/// The IMU and feedback sources a chain had chosen.
type Sources = (
    Option<crate::ingest::event::ImuSource>,
    Option<crate::ingest::event::FeedbackSource>,
);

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
        // mlx runs on every chain until the latency is located, then shadows follow one.
        assert!(t.shadowed);
        assert!(
            t.coarse
                .chains
                .iter()
                .all(|c| c.estimator().is_some_and(|e| e.method() == Method::Mlx))
        );
        assert_eq!(t.estimator().method(), Method::Mlx);
        // ml has no shadows: every chain runs it.
        let t = LatencyTracker::new(
            &cfg,
            bias,
            NoiseOverride::default(),
            Method::Ml,
            &setup,
            LatencyOptions::default(),
        )
        .unwrap();
        assert!(!t.shadowed);
        assert!(
            t.coarse
                .chains
                .iter()
                .all(|c| c.estimator().is_some_and(|e| e.method() == Method::Ml))
        );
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
        assert!(!t.shadowed);
        assert_eq!(t.coarse.chains.len(), 1);
    }
}
