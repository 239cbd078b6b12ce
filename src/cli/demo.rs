//! `vrwcal demo`: a simulated ArduCopter ([`crate::link::fake_vehicle`]) and the calibrator
//! (`vrwcal run --write auto`) in one process over loopback UDP, at a speed-up. It shows the
//! estimate converging (status line), the confirmed write, and draws out/demo/demo.png.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use serde::Serialize;

use crate::cli::Exit;
use crate::cli::run::{RunSummary, bad_args, link_runtime, summary_of};
use crate::estimators::Method;
use crate::ingest::assemble::NoiseOverride;
use crate::link::driver::{self, PipelineChoice, RunOptions};
use crate::link::fake_vehicle::{FakeVehicle, FakeVehicleConfig, Truth, loopback_ground_station};
use crate::link::run_figure::draw_run_figure;
use crate::link::session::{SessionConfig, WriteMode};

/// Arguments of `vrwcal demo`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Simulated seconds per wall-clock second.
    #[arg(long, default_value_t = 20.0)]
    pub speed: f64,
    /// Seed of the simulated noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Stop after this many wall-clock seconds even without a confirmed write.
    #[arg(long, value_name = "S", default_value_t = 170.0)]
    pub max_duration: f64,
    /// Directory for the figure (demo.png), the event log (demo.jsonl) and the demo's state file.
    #[arg(long, value_name = "DIR", default_value = "out/demo")]
    pub out: PathBuf,
    /// Print one JSON object (`truth`, `written`, `run`) on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The write as the demo reports it.
#[derive(Debug, Serialize)]
pub struct Written {
    /// Parameter.
    pub name: String,
    /// Value written (as the calibrator sent it).
    pub value: f64,
    /// Confirmed by the vehicle's echo.
    pub confirmed: bool,
    /// The value the simulated vehicle holds at the end.
    pub vehicle_value: Option<f64>,
    /// (value − truth.param) / truth.param.
    pub error_rel: f64,
}

/// What `demo --json` prints.
#[derive(Debug, Serialize)]
pub struct DemoSummary<'a> {
    /// The simulated truth: `s_v` per axis and the EK3_ACC_P_NSE it implies.
    pub truth: &'a Truth,
    /// The last confirmed write, else the last attempted, else null.
    pub written: Option<Written>,
    /// The calibrator's summary.
    pub run: RunSummary<'a>,
}

/// Runs `vrwcal demo`.
pub fn run(args: Args) -> anyhow::Result<()> {
    if !(args.speed.is_finite() && args.speed > 0.0 && args.speed <= 100.0) {
        return Err(bad_args(anyhow::anyhow!(
            "--speed is {}; give a factor in (0, 100]",
            args.speed
        )));
    }
    if !(args.max_duration.is_finite() && args.max_duration > 0.0) {
        return Err(bad_args(anyhow::anyhow!(
            "--max-duration is {}; give positive seconds",
            args.max_duration
        )));
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    let state = args.out.join("state.json");
    // A fresh demo starts from the vehicle's default, not from an earlier demo's originals.
    let _ = std::fs::remove_file(&state);
    let runtime = link_runtime()?;
    let vehicle_config = FakeVehicleConfig {
        seed: args.seed,
        speed: args.speed,
        ..FakeVehicleConfig::default()
    };
    let (report, truth, vehicle_log) = runtime.block_on(async {
        // The vehicle listens on a free loopback port, as SITL listens for its ground station;
        // the calibrator sends to it.
        let (vehicle, vehicle_addr) = FakeVehicle::on_loopback(vehicle_config, None).await?;
        let calibrator = loopback_ground_station(vehicle_addr, None).await?;
        let truth = vehicle.truth().clone();
        let options = RunOptions {
            input: "loopback".to_string(),
            session: SessionConfig {
                write_mode: WriteMode::Auto,
                ..SessionConfig::default()
            },
            pipeline: PipelineChoice::Embedded {
                // `run`'s default method.
                method: Method::Mlx,
                noise: NoiseOverride::default(),
                latency: None,
            },
            duration: Some(Duration::from_secs_f64(args.max_duration)),
            connect_timeout: Duration::from_secs(10),
            state_file: Some(state.clone()),
            log: Some(args.out.join("demo.jsonl")),
            tlog: None,
            status_line: crate::cli::stderr_is_terminal(),
            asker: None,
        };
        let log = vehicle.log_handle();
        // End once the vehicle took a PARAM_SET (seen from the vehicle's side), after a short
        // settle so the echo is confirmed; or on Ctrl-C.
        let done = async move {
            loop {
                tokio::time::sleep(Duration::from_millis(200)).await;
                if log
                    .lock()
                    .expect("vehicle log lock")
                    .param_sets
                    .iter()
                    .any(|s| s.applied)
                {
                    tokio::time::sleep(Duration::from_secs(2)).await;
                    return;
                }
            }
        };
        let shutdown = async move {
            tokio::select! {
                () = done => {}
                () = crate::cli::run::ctrl_c() => {}
            }
        };
        let report = driver::run(Arc::new(calibrator), shutdown, options)
            .await
            .map_err(crate::cli::run::run_error)?;
        let vehicle_log = vehicle.stop().await?;
        anyhow::Ok((report, truth, vehicle_log))
    })?;
    draw_run_figure(&args.out.join("demo.png"), &report, Some(truth.s_v))?;
    let write = report
        .session
        .writes
        .iter()
        .rev()
        .find(|w| w.confirmed)
        .or_else(|| report.session.writes.last());
    let written = write.map(|w| Written {
        name: w.name.clone(),
        value: w.new,
        confirmed: w.confirmed,
        vehicle_value: vehicle_log.params.get(&w.name).map(|v| f64::from(*v)),
        error_rel: (w.new - truth.param) / truth.param,
    });
    let summary = DemoSummary {
        truth: &truth,
        written,
        run: summary_of(&report),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "truth        S_v = [{:.2e}, {:.2e}, {:.2e}] m²/s³ → EK3_ACC_P_NSE {:.4} (dt {:.4} s)",
            truth.s_v[0], truth.s_v[1], truth.s_v[2], truth.param, truth.dt_s
        );
        match &summary.written {
            Some(w) => println!(
                "written      {} = {:.4}, {}, {:+.1} % from the truth",
                w.name,
                w.value,
                if w.confirmed { "confirmed" } else { "NOT confirmed" },
                100.0 * w.error_rel
            ),
            None => println!("written      nothing"),
        }
        println!("figure       {}", args.out.join("demo.png").display());
    }
    match &summary.written {
        Some(w) if w.confirmed => Ok(()),
        _ => Err(Exit::new(
            1,
            anyhow::anyhow!(
                "no confirmed write within {:.0} s (see {})",
                args.max_duration,
                args.out.join("demo.jsonl").display()
            ),
        )
        .into()),
    }
}
