//! `vrwcal simulate`: Monte Carlo of a scenario, the published figures, per-run Ŝ_v
//! trajectories and a JSON summary.

use std::path::PathBuf;

use anyhow::Context;

use crate::config::{Checked, Scenario};
use crate::estimators::Method;
use crate::monte_carlo::{Experiment, draw_figures, run_experiment, state_names, summarize, write_trajectories};
use crate::sim::{Dataset, simulate};

/// Arguments of `vrwcal simulate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenario file (TOML), e.g. config/seed.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Number of Monte Carlo runs.
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Feedback epochs per run (50 000 epochs of 0.1 s: the 5000 s of the published figures).
    #[arg(long, default_value_t = 50_000)]
    pub steps: usize,
    /// Seed of the first run; the same seed gives the same result.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Estimation method.
    #[arg(long, value_enum, default_value_t = super::MethodArg::Cm)]
    pub method: super::MethodArg,
    /// Folder for the figures and CSV files.
    #[arg(long, default_value = "out/simulate")]
    pub out: PathBuf,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also write the first run's raw data in the CSV format `estimate` reads.
    #[arg(long)]
    pub export_csv: Option<PathBuf>,
}

/// Runs `vrwcal simulate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.runs >= 1, "--runs must be at least 1");
    anyhow::ensure!(
        args.steps >= 10,
        "--steps must be at least 10 (the estimators need several epochs)"
    );
    let scenario = Scenario::load(&args.config)?;
    for_axis_count!(scenario.axis_count(), args.config, run_axes(&args, &scenario))
}

fn run_axes<const N: usize, const A: usize>(args: &Args, scenario: &Scenario) -> anyhow::Result<()> {
    let cfg: Checked<A> = scenario.check(&args.config)?;
    let dt_s = cfg.require_dt_s(&args.config)?;
    let truth = cfg.require_truth(&args.config)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let experiment = Experiment {
        method: args.method.into(),
        runs: args.runs,
        steps: args.steps,
        seed: args.seed,
    };
    if let Some(path) = &args.export_csv {
        let data: Dataset<A> = simulate::<N, A>(&cfg, &experiment.spec(dt_s, truth, 0)).data;
        crate::csvio::write(path, &cfg.axes, &data)?;
    }
    let bar = super::progress_bar(args.runs as u64, "runs");
    let results = run_experiment::<N, A>(&cfg, dt_s, truth, &experiment, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let axes = &cfg.axes;
    write_trajectories(&args.out, axes, &results)?;
    draw_figures(&args.out, axes, dt_s, &truth, &results, &state_names::<N, A>(axes))?;
    let summary = summarize::<N, A>(axes, truth, &experiment, &results, &args.out);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!(
        "{} runs × {} steps, method {}, seed {}",
        args.runs,
        args.steps,
        Method::from(args.method),
        args.seed
    );
    println!(
        "{:<6} {:>12} {:>14} {:>14} {:>10}",
        "axis", "truth", "rel err mean", "rel err std", "in ±3σ"
    );
    for (j, axis) in axes.iter().enumerate() {
        println!(
            "{:<6} {:>12.4e} {:>14.4} {:>14.4} {:>10.4}",
            axis,
            truth[j],
            summary.rel_error_mean[axis],
            summary.rel_error_std[axis],
            summary.inside_3sigma_by_axis[axis]
        );
    }
    println!(
        "inside ±3σ after the first 10 %: {:.4} of all state-steps; the column is each axis's worst state",
        summary.inside_3sigma
    );
    println!("figures and Ŝ_v trajectories in {}", args.out.display());
    Ok(())
}
