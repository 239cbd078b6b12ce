//! `vrwcal simulate`: Monte Carlo of a scenario, the published figures, per-run Ŝ_v
//! trajectories and a JSON summary.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use crate::config::{Checked, Scenario};
use crate::estimators::{Method, build};
use crate::model::STATES_PER_AXIS;
use crate::plot::{LineStyle, Panel, Series};
use crate::sim::{Dataset, SimSpec, run_seed, simulate};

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

/// What one run leaves behind.
struct RunResult<const A: usize> {
    /// Ŝ_v and its standard error at the recorded steps.
    s_v: Vec<(usize, [f64; A], [f64; A])>,
    /// Per state: steps after the burn-in, and how many of them had |error| ≤ 3σ.
    inside: Vec<(u64, u64)>,
    /// Steps after the burn-in with every state's |error| ≤ 3σ at once.
    inside_all: u64,
    /// Error and σ of every state at every step, kept for the first run only.
    errors: Option<Vec<(Vec<f64>, Vec<f64>)>>,
}

/// The JSON summary.
#[derive(Debug, Serialize)]
struct Summary {
    method: Method,
    runs: usize,
    steps: usize,
    seed: u64,
    truth: BTreeMap<String, f64>,
    #[serde(rename = "final")]
    final_s_v: Vec<BTreeMap<String, f64>>,
    final_std: Vec<BTreeMap<String, f64>>,
    rel_error_mean: BTreeMap<String, f64>,
    rel_error_std: BTreeMap<String, f64>,
    /// Fraction of (run, step, state) after the first 10 % with |error| ≤ 3σ.
    inside_3sigma: f64,
    /// Fraction of (run, step) after the first 10 % with every state's |error| ≤ 3σ at once.
    inside_3sigma_all_states: f64,
    /// Per axis, the smallest of its states' fractions.
    inside_3sigma_by_axis: BTreeMap<String, f64>,
    /// Per state (`px`, `vx`, `bx`, …), its fraction.
    inside_3sigma_by_state: BTreeMap<String, f64>,
    out_dir: PathBuf,
}

fn run_axes<const N: usize, const A: usize>(args: &Args, scenario: &Scenario) -> anyhow::Result<()> {
    let cfg: Checked<A> = scenario.check(&args.config)?;
    let dt_s = cfg.require_dt_s(&args.config)?;
    let truth = cfg.require_truth(&args.config)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let stride = args.steps.div_ceil(5000).max(1);
    let burn_in = args.steps / 10;

    let spec = |run: usize| SimSpec {
        dt_s,
        steps: args.steps,
        s_v_m2s3: truth,
        seed: run_seed(args.seed, run),
        dt_jitter: 0.0,
    };
    if let Some(path) = &args.export_csv {
        let data: Dataset<A> = simulate::<N, A>(&cfg, &spec(0)).data;
        crate::csvio::write(path, &cfg.axes, &data)?;
    }

    let bar = super::progress_bar(args.runs as u64, "runs");
    let one_run = |run: usize| -> anyhow::Result<RunResult<A>> {
        let sim = simulate::<N, A>(&cfg, &spec(run));
        let mut est = build::<N, A>(args.method.into(), &cfg.setup());
        let mut res = RunResult {
            s_v: Vec::new(),
            inside: vec![(0, 0); N],
            inside_all: 0,
            errors: (run == 0).then(Vec::new),
        };
        sim.data
            .feed(&cfg, est.as_mut(), |k, e| {
                let st = e.state();
                let err = sim.truth[k] - st.x;
                if k >= burn_in {
                    for i in 0..N {
                        res.inside[i].0 += 1;
                        res.inside[i].1 += u64::from(err[i].abs() <= 3.0 * st.std(i));
                    }
                    res.inside_all += u64::from((0..N).all(|i| err[i].abs() <= 3.0 * st.std(i)));
                }
                if let Some(errors) = res.errors.as_mut() {
                    errors.push((err.iter().copied().collect(), (0..N).map(|i| st.std(i)).collect()));
                }
                if k % stride == 0 || k + 1 == args.steps {
                    let s = e.s_v();
                    res.s_v.push((k, s.map(|x| x.s_v_m2s3), s.map(|x| x.std_m2s3)));
                }
            })
            .with_context(|| format!("run {run} (seed {}) failed", spec(run).seed))?;
        bar.inc(1);
        Ok(res)
    };
    // Two worker threads: the machines this runs on have two cores.
    let results: Vec<RunResult<A>> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..2)
            .map(|w| scope.spawn(move || (w..args.runs).step_by(2).map(|r| (r, one_run(r))).collect::<Vec<_>>()))
            .collect();
        let mut all: Vec<_> = workers
            .into_iter()
            .flat_map(|h| h.join().expect("simulation thread panicked"))
            .collect();
        all.sort_by_key(|(r, _)| *r);
        all.into_iter().map(|(_, r)| r).collect::<anyhow::Result<Vec<_>>>()
    })?;
    bar.finish_and_clear();

    let axes = &cfg.axes;
    let per_axis = |v: [f64; A]| -> BTreeMap<String, f64> { axes.iter().cloned().zip(v).collect() };
    let finals: Vec<[f64; A]> = results
        .iter()
        .map(|r| r.s_v.last().expect("at least one step").1)
        .collect();
    let final_std: Vec<[f64; A]> = results
        .iter()
        .map(|r| r.s_v.last().expect("at least one step").2)
        .collect();
    let rel: Vec<[f64; A]> = finals
        .iter()
        .map(|f| std::array::from_fn(|j| f[j] / truth[j] - 1.0))
        .collect();
    let (mean, std) = mean_std(&rel);
    let state_names: Vec<String> = (0..N)
        .map(|i| format!("{}{}", ["p", "v", "b"][i % STATES_PER_AXIS], axes[i / STATES_PER_AXIS]))
        .collect();
    let inside_by_state: Vec<f64> = (0..N)
        .map(|i| {
            let (n, k) = results
                .iter()
                .fold((0, 0), |(n, k), r| (n + r.inside[i].0, k + r.inside[i].1));
            k as f64 / n.max(1) as f64
        })
        .collect();
    let inside_pooled = inside_by_state.iter().sum::<f64>() / N as f64;
    let counted: u64 = results.iter().map(|r| r.inside[0].0).sum();
    let inside_all = results.iter().map(|r| r.inside_all).sum::<u64>() as f64 / counted.max(1) as f64;
    let inside_axis: [f64; A] = std::array::from_fn(|j| {
        (0..STATES_PER_AXIS)
            .map(|s| inside_by_state[STATES_PER_AXIS * j + s])
            .fold(f64::INFINITY, f64::min)
    });

    write_trajectories(&args.out, axes, &results)?;
    draw_figures(&args.out, axes, dt_s, &truth, &results, &state_names)?;

    let summary = Summary {
        method: args.method.into(),
        runs: args.runs,
        steps: args.steps,
        seed: args.seed,
        truth: per_axis(truth),
        final_s_v: finals.iter().map(|f| per_axis(*f)).collect(),
        final_std: final_std.iter().map(|f| per_axis(*f)).collect(),
        rel_error_mean: per_axis(mean),
        rel_error_std: per_axis(std),
        inside_3sigma: inside_pooled,
        inside_3sigma_all_states: inside_all,
        inside_3sigma_by_axis: per_axis(inside_axis),
        inside_3sigma_by_state: state_names
            .iter()
            .cloned()
            .zip(inside_by_state.iter().copied())
            .collect(),
        out_dir: args.out.clone(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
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
        for j in 0..A {
            println!(
                "{:<6} {:>12.4e} {:>14.4} {:>14.4} {:>10.4}",
                axes[j], truth[j], mean[j], std[j], inside_axis[j]
            );
        }
        println!(
            "inside ±3σ after the first 10 %: {inside_pooled:.4} of all state-steps; the column is each axis's worst state"
        );
        println!("figures and Ŝ_v trajectories in {}", args.out.display());
    }
    Ok(())
}

/// Mean and sample standard deviation of each component over runs.
pub fn mean_std<const A: usize>(values: &[[f64; A]]) -> ([f64; A], [f64; A]) {
    let n = values.len() as f64;
    let mean: [f64; A] = std::array::from_fn(|j| values.iter().map(|v| v[j]).sum::<f64>() / n);
    let std = std::array::from_fn(|j| {
        if values.len() < 2 {
            return f64::NAN;
        }
        (values.iter().map(|v| (v[j] - mean[j]).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    });
    (mean, std)
}

fn write_trajectories<const A: usize>(out: &Path, axes: &[String; A], results: &[RunResult<A>]) -> anyhow::Result<()> {
    use std::io::Write;
    let path = out.join("s_v_runs.csv");
    let mut w = std::io::BufWriter::new(
        std::fs::File::create(&path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    let mut header = vec!["run".to_string(), "step".to_string()];
    header.extend(axes.iter().map(|a| format!("s_v_{a}_m2s3")));
    header.extend(axes.iter().map(|a| format!("s_v_std_{a}_m2s3")));
    writeln!(w, "{}", header.join(","))?;
    for (run, r) in results.iter().enumerate() {
        for (k, s, sd) in &r.s_v {
            let cells: Vec<String> = s.iter().chain(sd).map(|v| format!("{v:e}")).collect();
            writeln!(w, "{run},{k},{}", cells.join(","))?;
        }
    }
    w.flush().with_context(|| format!("cannot write {}", path.display()))
}

fn draw_figures<const A: usize>(
    out: &Path,
    axes: &[String; A],
    dt_s: f64,
    truth: &[f64; A],
    results: &[RunResult<A>],
    state_names: &[String],
) -> anyhow::Result<()> {
    let errors = results[0].errors.as_ref().expect("the first run keeps its errors");
    let t = |k: usize| k as f64 * dt_s;
    let state_panel = |i: usize, what: &str, unit: &str| Panel {
        title: format!("{what} estimation error, {} (run 0)", state_names[i]),
        x_label: "time (s)".into(),
        y_label: format!("error ({unit})"),
        log_x: false,
        log_y: false,
        series: vec![
            Series {
                label: "error".into(),
                points: errors.iter().enumerate().map(|(k, (e, _))| (t(k), e[i])).collect(),
                style: LineStyle::Solid(0),
            },
            Series {
                label: "+3σ".into(),
                points: errors
                    .iter()
                    .enumerate()
                    .map(|(k, (_, s))| (t(k), 3.0 * s[i]))
                    .collect(),
                style: LineStyle::Dashed(1),
            },
            Series {
                label: "−3σ".into(),
                points: errors
                    .iter()
                    .enumerate()
                    .map(|(k, (_, s))| (t(k), -3.0 * s[i]))
                    .collect(),
                style: LineStyle::Dashed(1),
            },
        ],
        legend: true,
        ..Panel::default()
    };
    for (offset, file, what, unit) in [
        (0, "position_error.png", "position", "m"),
        (1, "velocity_error.png", "velocity", "m/s"),
        (2, "bias_error.png", "bias", "m/s²"),
    ] {
        let panels: Vec<Panel> = (0..A)
            .map(|j| state_panel(STATES_PER_AXIS * j + offset, what, unit))
            .collect();
        let path = out.join(file);
        crate::plot::draw_png(&path, &panels, 1000, 320).with_context(|| format!("cannot draw {}", path.display()))?;
    }
    // The first estimates are off by orders of magnitude; clipping keeps the converged part
    // readable, as in the published figure.
    let clip = |e: f64, j: usize| e.clamp(-4.0 * truth[j], 4.0 * truth[j]);
    let panels: Vec<Panel> = (0..A)
        .map(|j| Panel {
            title: format!(
                "S_v,{} estimation error, {} Monte Carlo runs (clipped at ±4 S_v)",
                axes[j],
                results.len()
            ),
            x_label: "time (s)".into(),
            y_label: "Ŝ_v − S_v (m²/s³)".into(),
            log_x: false,
            log_y: false,
            series: results
                .iter()
                .enumerate()
                .map(|(run, r)| Series {
                    label: format!("run {run}"),
                    points: r
                        .s_v
                        .iter()
                        .map(|(k, s, _)| (t(*k), clip(s[j] - truth[j], j)))
                        .collect(),
                    style: LineStyle::Thin(run),
                })
                .collect(),
            legend: false,
            ..Panel::default()
        })
        .collect();
    let path = out.join("s_v_error.png");
    crate::plot::draw_png(&path, &panels, 1000, 360).with_context(|| format!("cannot draw {}", path.display()))?;
    Ok(())
}
