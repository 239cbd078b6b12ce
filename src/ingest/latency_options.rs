//! The feedback latency as data: how it is chosen ([`LatencyOptions`]) and what was found
//! ([`LatencyEstimate`]). The search itself is `crate::pipeline::latency`; these types live on
//! the ingest floor because the configuration, the diagnostics and the report read them.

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
}

impl Default for LatencyOptions {
    fn default() -> Self {
        Self {
            mode: LatencyMode::Estimate,
            range_s: (0.0, 0.3),
            chains: 5,
            settle_epochs: 300,
            fine_spacing_s: 0.01,
        }
    }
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
