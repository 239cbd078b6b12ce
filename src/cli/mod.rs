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
pub mod demo;
pub mod estimate;
pub mod ingest_args;
pub mod logs;
pub mod ports;
pub mod replay;
pub mod revert;
pub mod run;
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
    /// Maximum likelihood with the real-feedback model (estimated R, Gauss–Markov GPS errors,
    /// attitude-error leak).
    Mlx,
}

impl From<MethodArg> for Method {
    fn from(m: MethodArg) -> Self {
        match m {
            MethodArg::Cm => Method::Cm,
            MethodArg::Ml => Method::Ml,
            MethodArg::Mlx => Method::Mlx,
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
    /// Live calibrator: estimate S_v from a vehicle over MAVLink and (optionally) write the EKF
    /// parameter back, guarded and confirmed.
    Run(run::Args),
    /// Restore the parameter values `run` saved before its first write.
    Revert(revert::Args),
    /// List serial ports (with USB vendor/product where known).
    Ports(ports::Args),
    /// A simulated ArduCopter and the calibrator in one process: watch it converge and write.
    Demo(demo::Args),
}

impl Cli {
    /// Runs the chosen subcommand.
    pub fn run(self) -> anyhow::Result<()> {
        match self.command {
            Command::Simulate(a) => simulate::run(a),
            Command::Estimate(a) => estimate::run(a),
            Command::Accuracy(a) => accuracy::run(a),
            Command::Replay(a) => replay::run(a),
            Command::Run(a) => run::run(a),
            Command::Revert(a) => revert::run(a),
            Command::Ports(a) => ports::run(a),
            Command::Demo(a) => demo::run(a),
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

/// An error that carries the process exit code (see [`run::EXIT_CODES_HELP`]); `main` looks for
/// it in the error chain, other errors exit with 1.
#[derive(Debug, thiserror::Error)]
#[error("{error:#}")]
pub struct Exit {
    /// The exit code.
    pub code: u8,
    /// What went wrong (displayed whole; not a `source`, so it is not printed twice).
    pub error: anyhow::Error,
}

impl Exit {
    /// An error with exit code `code`.
    pub fn new(code: u8, error: anyhow::Error) -> Self {
        Self { code, error }
    }
}

/// The exit code for an error: the first [`Exit`] in its chain, else 1.
pub fn exit_code(e: &anyhow::Error) -> u8 {
    e.chain().find_map(|c| c.downcast_ref::<Exit>()).map_or(1, |x| x.code)
}
