//! Estimators of the accelerometer white-noise PSD `S_v`, each a Kalman filter that tunes its own
//! process noise online.
//!
//! - [`cm`]: the published covariance-matching filter (Moghe, Zanetti, Akella 2018).
//! - [`ml`]: recursive maximum likelihood on the innovations (prediction error, Gauss–Newton).
//! - [`mlx`]: `ml` extended with what real feedback does (estimated R, Gauss–Markov GPS errors,
//!   attitude-error leak); the white model is its special case.
//!
//! Every estimator is pure: epochs go in through [`VrwEstimator::step`], estimates come out; no
//! I/O, no clocks, no MAVLink types.

pub mod cm;
pub mod ml;
pub mod mlx;

use nalgebra::SVector;

use crate::kalman::{FilterError, Innovation, KalmanState};
use crate::model::{Interval, Observation, ScalarObs};

/// The estimation methods the tool offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Covariance matching, as published.
    Cm,
    /// Recursive maximum likelihood (prediction error with the filter's sensitivities).
    Ml,
    /// Recursive maximum likelihood with the real-feedback model: S_v jointly with the feedback
    /// noise, Gauss–Markov GPS errors and the attitude-error leak.
    Mlx,
}

impl Method {
    /// The name used on the command line and in JSON output.
    pub fn name(self) -> &'static str {
        match self {
            Method::Cm => "cm",
            Method::Ml => "ml",
            Method::Mlx => "mlx",
        }
    }

    /// Every method, in the order reports list them.
    pub const ALL: [Method; 3] = [Method::Cm, Method::Ml, Method::Mlx];
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why an estimator refused an epoch.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EstimateError {
    /// The Kalman filter refused the data.
    #[error(transparent)]
    Filter(#[from] FilterError),
    /// The feedback does not determine the state even when `max_stack` epochs are stacked.
    #[error(
        "the feedback does not make the {states}-state model observable: stacking {max_stack} epochs \
         reaches rank {rank}; add velocity or position feedback on every axis"
    )]
    NotObservable {
        /// Number of states.
        states: usize,
        /// Rank reached with the largest stack tried.
        rank: usize,
        /// Largest number of epochs stacked.
        max_stack: usize,
    },
}

/// An estimate of one axis's accelerometer white-noise PSD with its standard error.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SvEstimate {
    /// Ŝ_v (m²/s³): the value the filter uses now.
    pub s_v_m2s3: f64,
    /// Standard error of Ŝ_v (m²/s³) from the data seen so far; infinite before there is any.
    pub std_m2s3: f64,
}

/// One scalar update of an epoch as the diagnostics need it: which state the row measured, its
/// innovation e with predicted variance s, and the measurement-noise variance r it assumed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowInnovation {
    /// Index of the state the row measures directly (the first entry of h equal to 1), `None` for
    /// a row that is not a direct measurement of one state.
    pub state: Option<usize>,
    /// e = z − h x̂⁻ and s = h P⁻ hᵀ + r.
    pub innovation: Innovation,
    /// r (m² or m²/s²).
    pub r: f64,
}

impl RowInnovation {
    /// The record of `innovation`, produced by the update with `obs`.
    pub fn of<const N: usize>(obs: &ScalarObs<N>, innovation: Innovation) -> Self {
        Self {
            state: obs.h.iter().position(|v| *v == 1.0),
            innovation,
            r: obs.r,
        }
    }
}

/// What every estimator needs to start: the initial guess and the prior of unmeasured states.
#[derive(Debug, Clone, PartialEq)]
pub struct Setup<const N: usize, const A: usize> {
    /// Initial Ŝ_v per axis (m²/s³), used until the data say otherwise.
    pub initial_s_v_m2s3: [f64; A],
    /// Prior standard deviation of each state not measured at the first epoch (m, m/s, m/s²).
    pub prior_std: SVector<f64, N>,
}

/// An online estimator of S_v driven one feedback epoch at a time.
pub trait VrwEstimator<const N: usize, const A: usize> {
    /// Processes epoch k: `interval` is the model from epoch k−1 to k (`None` at the first epoch
    /// of a stack), `obs` the feedback taken at epoch k.
    fn step(&mut self, interval: Option<&Interval<N, A>>, obs: &Observation<N>) -> Result<(), EstimateError>;

    /// Breaks the chain of epochs (a feedback gap, time going backwards, a reboot): the next
    /// epoch starts a new stack and re-initialises the state, keeping what was learned of S_v.
    fn restart(&mut self);

    /// The current estimate of every axis.
    fn s_v(&self) -> [SvEstimate; A];

    /// The filter's current belief about the state.
    fn state(&self) -> &KalmanState<N>;

    /// Which method this is.
    fn method(&self) -> Method;

    /// The log-likelihood of every epoch so far (each at the parameters in use at its epoch), for
    /// methods that have one (`None` for covariance matching). Differences between epochs give a
    /// likelihood profile over anything the epochs were built with, such as the feedback latency
    /// ([`crate::pipeline::latency`]).
    fn log_likelihood(&self) -> Option<f64> {
        None
    }
    /// A copy that no longer learns: its parameters stay where they are now while its filter
    /// runs on from the current state (the held-out check, [`crate::diagnostics::held_out`]).
    /// `None` for a method without one (the white-model filter is used then).
    fn frozen_copy(&self) -> Option<Box<dyn VrwEstimator<N, A> + Send>> {
        None
    }

    /// What the method estimates of the feedback besides S_v (`mlx`), with standard errors.
    fn feedback_model(&self) -> Option<mlx::FeedbackModelEstimate> {
        None
    }

    /// The innovations of the last epoch's updates, in row order (empty after the first epoch of
    /// a stack, which only initialises the state); what [`crate::diagnostics`] tests.
    fn innovations(&self) -> &[RowInnovation];
}

/// Builds the estimator for `method`.
pub fn build<const N: usize, const A: usize>(
    method: Method,
    setup: &Setup<N, A>,
) -> Box<dyn VrwEstimator<N, A> + Send> {
    match method {
        Method::Cm => Box::new(cm::CovarianceMatching::new(setup)),
        Method::Ml => Box::new(ml::MaximumLikelihood::new(setup)),
        Method::Mlx => Box::new(mlx::ExtendedMl::new(setup)),
    }
}
