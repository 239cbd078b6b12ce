//! The Monte Carlo experiment of a simulated scenario (`vrwcal simulate`): independent runs of
//! the published scenario ([`crate::sim`]) through an estimator, their statistics (relative error
//! of Ŝ_v, how often every state's error stays inside its ±3σ), the per-run Ŝ_v trajectories and
//! the published figures. The CLI only parses its arguments and prints [`MonteCarloSummary`].

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::config::Checked;
use crate::estimators::{EstimateError, Method, build};
use crate::model::STATES_PER_AXIS;
use crate::plot::{LineStyle, Panel, PlotError, Series};
use crate::sim::{SimSpec, run_seed, simulate};

/// What to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Experiment {
    /// Estimation method.
    pub method: Method,
    /// Number of runs (at least 1).
    pub runs: usize,
    /// Feedback epochs per run.
    pub steps: usize,
    /// Seed of the first run ([`run_seed`] derives each run's).
    pub seed: u64,
}

impl Experiment {
    /// The simulation of run `run`.
    pub fn spec<const A: usize>(&self, dt_s: f64, truth: [f64; A], run: usize) -> SimSpec<A> {
        SimSpec {
            dt_s,
            steps: self.steps,
            s_v_m2s3: truth,
            seed: run_seed(self.seed, run),
            dt_jitter: 0.0,
        }
    }
}

/// Why the experiment could not be carried out.
#[derive(Debug, thiserror::Error)]
pub enum MonteCarloError {
    /// A run's estimator failed.
    #[error("run {run} (seed {seed}) failed: {source}")]
    Run {
        /// The run.
        run: usize,
        /// Its seed.
        seed: u64,
        /// The estimator's error.
        source: EstimateError,
    },
    /// An output file could not be written.
    #[error("cannot write {}: {source}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// A figure could not be drawn.
    #[error(transparent)]
    Draw(#[from] PlotError),
}

/// What one run leaves behind.
pub struct RunResult<const A: usize> {
    /// Ŝ_v and its standard error at the recorded steps.
    pub s_v: Vec<(usize, [f64; A], [f64; A])>,
    /// Per state: steps after the burn-in, and how many of them had |error| ≤ 3σ.
    pub inside: Vec<(u64, u64)>,
    /// Steps after the burn-in with every state's |error| ≤ 3σ at once.
    pub inside_all: u64,
    /// Error and σ of every state at every step, kept for the first run only.
    pub errors: Option<Vec<(Vec<f64>, Vec<f64>)>>,
}

/// The experiment's result as `simulate --json` prints it.
#[derive(Debug, Serialize)]
pub struct MonteCarloSummary {
    /// Estimation method.
    pub method: Method,
    /// Runs.
    pub runs: usize,
    /// Feedback epochs per run.
    pub steps: usize,
    /// Seed of the first run.
    pub seed: u64,
    /// True S_v per axis (m²/s³).
    pub truth: BTreeMap<String, f64>,
    /// Final Ŝ_v per run and axis (m²/s³).
    #[serde(rename = "final")]
    pub final_s_v: Vec<BTreeMap<String, f64>>,
    /// Final standard error per run and axis (m²/s³).
    pub final_std: Vec<BTreeMap<String, f64>>,
    /// Mean over runs of Ŝ_v/S_v − 1 per axis.
    pub rel_error_mean: BTreeMap<String, f64>,
    /// Sample standard deviation over runs of Ŝ_v/S_v − 1 per axis.
    pub rel_error_std: BTreeMap<String, f64>,
    /// Fraction of (run, step, state) after the first 10 % with |error| ≤ 3σ.
    pub inside_3sigma: f64,
    /// Fraction of (run, step) after the first 10 % with every state's |error| ≤ 3σ at once.
    pub inside_3sigma_all_states: f64,
    /// Per axis, the smallest of its states' fractions.
    pub inside_3sigma_by_axis: BTreeMap<String, f64>,
    /// Per state (`px`, `vx`, `bx`, …), its fraction.
    pub inside_3sigma_by_state: BTreeMap<String, f64>,
    /// Where the figures and trajectories are.
    pub out_dir: PathBuf,
}

/// Runs the experiment on two worker threads (the machines this runs on have two cores), in
/// run order in the result whatever the scheduling; `on_run_done` is called after each run
/// (a progress bar). Run 0 keeps every step's errors for the figures.
pub fn run_experiment<const N: usize, const A: usize>(
    cfg: &Checked<A>,
    dt_s: f64,
    truth: [f64; A],
    experiment: &Experiment,
    on_run_done: &(dyn Fn() + Sync),
) -> Result<Vec<RunResult<A>>, MonteCarloError> {
    let steps = experiment.steps;
    let stride = steps.div_ceil(5000).max(1);
    let burn_in = steps / 10;
    let one_run = |run: usize| -> Result<RunResult<A>, MonteCarloError> {
        let spec = experiment.spec(dt_s, truth, run);
        let sim = simulate::<N, A>(cfg, &spec);
        let mut est = build::<N, A>(experiment.method, &cfg.setup());
        let mut res = RunResult {
            s_v: Vec::new(),
            inside: vec![(0, 0); N],
            inside_all: 0,
            errors: (run == 0).then(Vec::new),
        };
        sim.data
            .feed(cfg, est.as_mut(), |k, e| {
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
                if k % stride == 0 || k + 1 == steps {
                    let s = e.s_v();
                    res.s_v.push((k, s.map(|x| x.s_v_m2s3), s.map(|x| x.std_m2s3)));
                }
            })
            .map_err(|source| MonteCarloError::Run {
                run,
                seed: spec.seed,
                source,
            })?;
        on_run_done();
        Ok(res)
    };
    let runs = experiment.runs;
    std::thread::scope(|scope| {
        let one_run = &one_run;
        let workers: Vec<_> = (0..2)
            .map(|w| scope.spawn(move || (w..runs).step_by(2).map(|r| (r, one_run(r))).collect::<Vec<_>>()))
            .collect();
        let mut all: Vec<_> = workers
            .into_iter()
            .flat_map(|h| h.join().expect("simulation thread panicked"))
            .collect();
        all.sort_by_key(|(r, _)| *r);
        all.into_iter().map(|(_, r)| r).collect()
    })
}

/// The statistics of `results` (see [`MonteCarloSummary`]).
pub fn summarize<const N: usize, const A: usize>(
    axes: &[String; A],
    truth: [f64; A],
    experiment: &Experiment,
    results: &[RunResult<A>],
    out_dir: &Path,
) -> MonteCarloSummary {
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
    let state_names = state_names::<N, A>(axes);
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
    MonteCarloSummary {
        method: experiment.method,
        runs: experiment.runs,
        steps: experiment.steps,
        seed: experiment.seed,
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
        out_dir: out_dir.to_path_buf(),
    }
}

/// `px`, `vx`, `bx`, `py`, … : the states' names.
pub fn state_names<const N: usize, const A: usize>(axes: &[String; A]) -> Vec<String> {
    (0..N)
        .map(|i| format!("{}{}", ["p", "v", "b"][i % STATES_PER_AXIS], axes[i / STATES_PER_AXIS]))
        .collect()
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

/// `s_v_runs.csv` in `out`: every run's recorded Ŝ_v and standard error per axis.
pub fn write_trajectories<const A: usize>(
    out: &Path,
    axes: &[String; A],
    results: &[RunResult<A>],
) -> Result<(), MonteCarloError> {
    use std::io::Write;
    let path = out.join("s_v_runs.csv");
    let failed = |source| MonteCarloError::Write {
        path: path.clone(),
        source,
    };
    let mut w = std::io::BufWriter::new(std::fs::File::create(&path).map_err(failed)?);
    let mut header = vec!["run".to_string(), "step".to_string()];
    header.extend(axes.iter().map(|a| format!("s_v_{a}_m2s3")));
    header.extend(axes.iter().map(|a| format!("s_v_std_{a}_m2s3")));
    writeln!(w, "{}", header.join(",")).map_err(failed)?;
    for (run, r) in results.iter().enumerate() {
        for (k, s, sd) in &r.s_v {
            let cells: Vec<String> = s.iter().chain(sd).map(|v| format!("{v:e}")).collect();
            writeln!(w, "{run},{k},{}", cells.join(",")).map_err(failed)?;
        }
    }
    w.flush().map_err(failed)
}

/// The published figures in `out`: run 0's position, velocity and bias errors with ±3σ, and
/// every run's Ŝ_v error.
pub fn draw_figures<const A: usize>(
    out: &Path,
    axes: &[String; A],
    dt_s: f64,
    truth: &[f64; A],
    results: &[RunResult<A>],
    state_names: &[String],
) -> Result<(), MonteCarloError> {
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
        crate::plot::draw_png(&path, &panels, 1000, 320)?;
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
    crate::plot::draw_png(&path, &panels, 1000, 360)?;
    Ok(())
}
