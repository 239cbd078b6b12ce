//! The ingestion options `replay` and `run` share: measurement-noise overrides, horizontal and
//! vertical apart, and how the feedback latency is found.

use crate::ingest::assemble::NoiseOverride;
use crate::ingest::latency_options::LatencyMode;
use crate::pipeline::PipelineConfig;

/// `--latency`: estimated, or a fixed value in seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LatencyArg {
    /// Estimated from the likelihood profile.
    Estimate,
    /// Fixed (s).
    Fixed(f64),
}

impl std::str::FromStr for LatencyArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "estimate" {
            return Ok(Self::Estimate);
        }
        match s.parse::<f64>() {
            Ok(d) if d.is_finite() && (0.0..=5.0).contains(&d) => Ok(Self::Fixed(d)),
            _ => Err(format!(
                "'{s}' is neither 'estimate' nor a latency in seconds between 0 and 5"
            )),
        }
    }
}

/// Noise and latency options of `replay` and `run`.
#[derive(Debug, Clone, clap::Args)]
pub struct IngestArgs {
    /// Position noise standard deviation (m) on every axis, overriding the source's own accuracy
    /// and the config (--pos-std-h / --pos-std-v set one of them).
    #[arg(long, value_name = "M")]
    pub pos_std: Option<f64>,
    /// Horizontal (north, east) position noise standard deviation (m).
    #[arg(long, value_name = "M")]
    pub pos_std_h: Option<f64>,
    /// Vertical (down) position noise standard deviation (m).
    #[arg(long, value_name = "M")]
    pub pos_std_v: Option<f64>,
    /// Velocity noise standard deviation (m/s) on every axis, overriding the source's own
    /// accuracy and the config (--vel-std-h / --vel-std-v set one of them).
    #[arg(long, value_name = "M/S")]
    pub vel_std: Option<f64>,
    /// Horizontal (north, east) velocity noise standard deviation (m/s).
    #[arg(long, value_name = "M/S")]
    pub vel_std_h: Option<f64>,
    /// Vertical (down) velocity noise standard deviation (m/s).
    #[arg(long, value_name = "M/S")]
    pub vel_std_v: Option<f64>,
    /// Feedback latency: `estimate` (the config's default: a likelihood profile over
    /// `ingest.latency_range_s`) or a fixed value in seconds, such as 0.12.
    #[arg(long, value_name = "estimate|S")]
    pub latency: Option<LatencyArg>,
}

impl IngestArgs {
    /// The noise overrides, every value checked positive; the specific flags win over
    /// --pos-std / --vel-std.
    pub fn noise(&self) -> anyhow::Result<NoiseOverride> {
        let checked = |flag: &str, v: Option<f64>| -> anyhow::Result<Option<f64>> {
            match v {
                Some(x) if !(x.is_finite() && x > 0.0) => {
                    anyhow::bail!("--{flag} is {x}; a standard deviation must be positive")
                }
                _ => Ok(v),
            }
        };
        let pos = checked("pos-std", self.pos_std)?;
        let vel = checked("vel-std", self.vel_std)?;
        Ok(NoiseOverride {
            pos_h_std_m: checked("pos-std-h", self.pos_std_h)?.or(pos),
            pos_v_std_m: checked("pos-std-v", self.pos_std_v)?.or(pos),
            vel_h_std_mps: checked("vel-std-h", self.vel_std_h)?.or(vel),
            vel_v_std_mps: checked("vel-std-v", self.vel_std_v)?.or(vel),
        })
    }

    /// The latency mode `--latency` asks for, if it asks.
    pub fn latency_mode(&self) -> Option<LatencyMode> {
        self.latency.map(|l| match l {
            LatencyArg::Estimate => LatencyMode::Estimate,
            LatencyArg::Fixed(d) => LatencyMode::Fixed(d),
        })
    }

    /// `config` with these overrides applied.
    pub fn apply(&self, config: PipelineConfig) -> anyhow::Result<PipelineConfig> {
        Ok(config.with_noise(self.noise()?).with_latency_mode(self.latency_mode()))
    }
}
