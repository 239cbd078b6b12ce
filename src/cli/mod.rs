//! The subcommands of the `vrwcal` binary. Each module owns one subcommand: its arguments (whose
//! `///` docs are the help text) and its `run`.

/// Calls `$run::<N, A>($args…)` with the state and axis counts of a scenario with `$axes` axes
/// (1 to 3), or fails naming the config file `$path`.
macro_rules! for_axis_count {
    ($axes:expr, $path:expr, $run:ident($($arg:expr),* $(,)?)) => {
        match $axes {
            1 => $run::<3, 1>($($arg),*),
            2 => $run::<6, 2>($($arg),*),
            3 => $run::<9, 3>($($arg),*),
            n => anyhow::bail!("{}: `model.axes` names {n} axes; 1 to 3 are supported", $path.display()),
        }
    };
}

pub mod accuracy;
pub mod estimate;
pub mod replay;
pub mod simulate;

use clap::{Parser, Subcommand, ValueEnum};

use crate::estimators::Method;

/// The estimation method, as the command line names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Covariance matching, as published (Moghe, Zanetti, Akella 2018).
    Cm,
    /// Recursive maximum likelihood, near the Cramér–Rao bound.
    Ml,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Cm => Method::Cm,
            MethodArg::Ml => Method::Ml,
        }
    }
}

/// Online calibration of accelerometer velocity random walk (VRW) for EKF tuning.
#[derive(Debug, Parser)]
#[command(name = "vrwcal", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Monte Carlo of a scenario: figures, per-run Ŝ_v trajectories, a JSON summary.
    Simulate(simulate::Args),
    /// Estimate S_v from a raw-data CSV file.
    Estimate(estimate::Args),
    /// Compare every method's accuracy on identical simulated data with the Cramér–Rao bound.
    Accuracy(accuracy::Args),
    /// Estimate S_v from recorded telemetry (.tlog) and the EKF parameters it implies.
    Replay(replay::Args),
}

impl Cli {
    /// Runs the chosen subcommand.
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Simulate(a) => simulate::run(a),
            Command::Estimate(a) => estimate::run(a),
            Command::Accuracy(a) => accuracy::run(a),
            Command::Replay(a) => replay::run(a),
        }
    }
}

/// Whether stderr is a terminal, so progress bars are drawn there only.
pub fn stderr_is_terminal() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal()
}

/// A progress bar on stderr when it is a terminal, hidden otherwise.
pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    if !stderr_is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} ({eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}
