//! `vrwcal accuracy`: every method on identical simulated data, beside the Cramér–Rao bound.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use serde::Serialize;

use crate::config::{Checked, Scenario};
use crate::estimators::{Method, build};
use crate::model::{Interval, Observation};
use crate::plot::{LineStyle, Panel, Series};
use crate::sim::{SimSpec, run_seed, simulate};

use crate::monte_carlo::mean_std;

/// Arguments of `vrwcal accuracy`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Scenario file (TOML) with a `[truth]` section, e.g. config/seed.toml or config/gps.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Feedback epochs per run.
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Number of Monte Carlo runs (each method sees the same runs).
    #[arg(long, default_value_t = 50)]
    pub runs: usize,
    /// Seed of the first run.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print one JSON object on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Folder for accuracy.png.
    #[arg(long, default_value = "out/accuracy")]
    pub out: PathBuf,
}

/// One method's figures at the full run length.
#[derive(Debug, Serialize)]
struct MethodSummary {
    rel_error_mean: BTreeMap<String, f64>,
    rel_error_std: BTreeMap<String, f64>,
    reported_rel_std: BTreeMap<String, f64>,
    std_over_bound: BTreeMap<String, f64>,
}

/// The JSON summary.
#[derive(Debug, Serialize)]
struct Summary {
    steps: usize,
    runs: usize,
    seed: u64,
    truth: BTreeMap<String, f64>,
    crlb_rel_std: BTreeMap<String, f64>,
    methods: BTreeMap<String, MethodSummary>,
}

/// Runs `vrwcal accuracy`.
pub fn run(args: Args) -> anyhow::Result<()> {
    anyhow::ensure!(args.runs >= 2, "--runs must be at least 2 to measure a spread");
    anyhow::ensure!(args.steps >= 100, "--steps must be at least 100");
    let scenario = Scenario::load(&args.config)?;
    for_axis_count!(scenario.axis_count(), args.config, run_axes(&args, &scenario))
}

/// Run lengths at which the estimates are sampled: halvings of `steps` down to 100 epochs.
fn checkpoints(steps: usize) -> Vec<usize> {
    let mut c = vec![steps];
    while *c.last().expect("non-empty") / 2 >= 100 {
        c.push(c.last().expect("non-empty") / 2);
    }
    c.reverse();
    c
}

/// Per method: at each checkpoint, every run's relative error; at the end, reported relative std.
type Samples<const A: usize> = Vec<(Vec<Vec<[f64; A]>>, Vec<[f64; A]>)>;

/// One run's result for one method: relative error at each checkpoint, final reported relative std.
type MethodRun<const A: usize> = (Vec<[f64; A]>, [f64; A]);

fn run_axes<const N: usize, const A: usize>(args: &Args, scenario: &Scenario) -> anyhow::Result<()> {
    let cfg: Checked<A> = scenario.check(&args.config)?;
    let dt_s = cfg.require_dt_s(&args.config)?;
    let truth = cfg.require_truth(&args.config)?;
    anyhow::ensure!(
        cfg.pos_var_m2.is_some() || cfg.vel_var_m2s2.is_some(),
        "{}: `[feedback]` declares neither `pos_var_m2` nor `vel_var_m2s2`",
        args.config.display()
    );
    let checkpoints = checkpoints(args.steps);
    let methods = Method::ALL;

    // The bound for the configured model at every checkpoint.
    let template = Interval::<N, A>::published(dt_s, &[0.0; A], &cfg.bias);
    let pos: [Option<(f64, f64)>; A] = std::array::from_fn(|j| cfg.pos_var_m2.map(|r| (0.0, r[j])));
    let vel: [Option<(f64, f64)>; A] = std::array::from_fn(|j| cfg.vel_var_m2s2.map(|r| (0.0, r[j])));
    let obs = Observation::<N>::pos_vel(&pos, &vel);
    let setup = cfg.setup::<N>();
    let bounds: Vec<[f64; A]> = checkpoints
        .iter()
        .map(|&k| {
            let info = crate::crlb::fisher_information_constant(&template, &obs, k, &truth, &setup.prior_std)?;
            crate::crlb::relative_std_bound(&info)
        })
        .collect::<Result<_, _>>()
        .context("cannot compute the Cramér–Rao bound for this scenario")?;

    let bar = super::progress_bar(args.runs as u64, "runs");
    let one_run = |run: usize| -> anyhow::Result<Vec<MethodRun<A>>> {
        let spec = SimSpec {
            dt_s,
            steps: args.steps,
            s_v_m2s3: truth,
            seed: run_seed(args.seed, run),
            dt_jitter: 0.0,
        };
        let sim = simulate::<N, A>(&cfg, &spec);
        let per_method = methods
            .iter()
            .map(|&method| {
                let mut est = build::<N, A>(method, &setup);
                let mut at = Vec::with_capacity(checkpoints.len());
                let mut reported = [f64::NAN; A];
                sim.data.feed(&cfg, est.as_mut(), |k, e| {
                    if checkpoints.contains(&(k + 1)) {
                        let s = e.s_v();
                        at.push(std::array::from_fn(|j| s[j].s_v_m2s3 / truth[j] - 1.0));
                        reported = std::array::from_fn(|j| s[j].std_m2s3 / truth[j]);
                    }
                })?;
                Ok((at, reported))
            })
            .collect::<Result<Vec<_>, crate::estimators::EstimateError>>()
            .with_context(|| format!("run {run} (seed {}) failed", spec.seed))?;
        bar.inc(1);
        Ok(per_method)
    };
    // Two worker threads: the machines this runs on have two cores.
    let mut runs: Vec<(usize, anyhow::Result<_>)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..2)
            .map(|w| scope.spawn(move || (w..args.runs).step_by(2).map(|r| (r, one_run(r))).collect::<Vec<_>>()))
            .collect();
        workers
            .into_iter()
            .flat_map(|h| h.join().expect("simulation thread panicked"))
            .collect()
    });
    bar.finish_and_clear();
    runs.sort_by_key(|(r, _)| *r);
    let runs: Vec<_> = runs.into_iter().map(|(_, r)| r).collect::<anyhow::Result<_>>()?;

    // Regroup by method: samples[m].0[c][run], samples[m].1[run].
    let mut samples: Samples<A> = methods
        .iter()
        .map(|_| (vec![Vec::new(); checkpoints.len()], Vec::new()))
        .collect();
    for run in &runs {
        for (m, (at, reported)) in run.iter().enumerate() {
            for (c, rel) in at.iter().enumerate() {
                samples[m].0[c].push(*rel);
            }
            samples[m].1.push(*reported);
        }
    }

    let axes = &cfg.axes;
    let per_axis = |v: [f64; A]| -> BTreeMap<String, f64> { axes.iter().cloned().zip(v).collect() };
    let bound = *bounds.last().expect("at least one checkpoint");
    let mut summaries = BTreeMap::new();
    for (m, method) in methods.iter().enumerate() {
        let (mean, std) = mean_std(samples[m].0.last().expect("at least one checkpoint"));
        let (reported, _) = mean_std(&samples[m].1);
        summaries.insert(
            method.name().to_string(),
            MethodSummary {
                rel_error_mean: per_axis(mean),
                rel_error_std: per_axis(std),
                reported_rel_std: per_axis(reported),
                std_over_bound: per_axis(std::array::from_fn(|j| std[j] / bound[j])),
            },
        );
    }

    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let panels: Vec<Panel> = (0..A)
        .map(|j| {
            let mut series: Vec<Series> = methods
                .iter()
                .enumerate()
                .map(|(m, method)| Series {
                    label: method.name().into(),
                    points: checkpoints
                        .iter()
                        .enumerate()
                        .map(|(c, &k)| (k as f64, mean_std(&samples[m].0[c]).1[j]))
                        .collect(),
                    style: LineStyle::Solid(m),
                })
                .collect();
            series.push(Series {
                label: "Cramér–Rao bound".into(),
                points: checkpoints
                    .iter()
                    .zip(&bounds)
                    .map(|(&k, b)| (k as f64, b[j]))
                    .collect(),
                style: LineStyle::Dashed(7),
            });
            Panel {
                title: format!("axis {}: spread of Ŝ_v over {} runs", axes[j], args.runs),
                x_label: "feedback epochs".into(),
                y_label: "std of Ŝ_v / S_v − 1".into(),
                log_x: true,
                log_y: true,
                series,
                legend: true,
                ..Panel::default()
            }
        })
        .collect();
    let png = args.out.join("accuracy.png");
    crate::plot::draw_png(&png, &panels, 1000, 420).with_context(|| format!("cannot draw {}", png.display()))?;

    let summary = Summary {
        steps: args.steps,
        runs: args.runs,
        seed: args.seed,
        truth: per_axis(truth),
        crlb_rel_std: per_axis(bound),
        methods: summaries,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!(
        "{}: {} runs × {} steps, seed {}",
        args.config.display(),
        args.runs,
        args.steps,
        args.seed
    );
    println!(
        "| method | axis | steps | mean rel. error | std of rel. error | bound | std / bound | mean reported std |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (name, s) in &summary.methods {
        for axis in axes {
            println!(
                "| {name} | {axis} | {} | {:+.4} | {:.4} | {:.4} | {:.2} | {:.4} |",
                args.steps,
                s.rel_error_mean[axis],
                s.rel_error_std[axis],
                summary.crlb_rel_std[axis],
                s.std_over_bound[axis],
                s.reported_rel_std[axis]
            );
        }
    }
    println!("figure: {}", png.display());
    Ok(())
}
