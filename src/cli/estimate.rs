//! `vrwcal estimate`: S_v from a raw-data CSV file (the format `simulate --export-csv` writes).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::Context;
use serde::Serialize;

use crate::config::{Checked, Scenario};
use crate::estimators::{Method, build};

/// Arguments of `vrwcal estimate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Raw-data CSV file: header `t,dv_x,dv_y,z_px,z_vx,z_py,z_vy` for axes x, y.
    #[arg(long)]
    pub input: PathBuf,
    /// Scenario file (TOML) with the model and the feedback noise.
    #[arg(long)]
    pub config: PathBuf,
    /// Estimation method.
    #[arg(long, value_enum, default_value_t = super::MethodArg::Cm)]
    pub method: super::MethodArg,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The JSON summary.
#[derive(Debug, Serialize)]
struct Summary {
    method: Method,
    samples: usize,
    s_v: BTreeMap<String, f64>,
    s_v_std: BTreeMap<String, f64>,
}

/// Runs `vrwcal estimate`.
pub fn run(args: Args) -> anyhow::Result<()> {
    let scenario = Scenario::load(&args.config)?;
    for_axis_count!(scenario.axis_count(), args.config, run_axes(&args, &scenario))
}

fn run_axes<const N: usize, const A: usize>(args: &Args, scenario: &Scenario) -> anyhow::Result<()> {
    let cfg: Checked<A> = scenario.check(&args.config)?;
    anyhow::ensure!(
        cfg.pos_var_m2.is_some() || cfg.vel_var_m2s2.is_some(),
        "{}: `[feedback]` declares neither `pos_var_m2` nor `vel_var_m2s2`; the CSV's feedback needs its noise",
        args.config.display()
    );
    let data = crate::csvio::read::<A>(&args.input, &cfg.axes)?;
    if data.len() < 4 {
        return Err(crate::csvio::CsvError::TooShort {
            path: args.input.clone(),
            rows: data.len(),
            needed: 4,
        }
        .into());
    }
    let mut est = build::<N, A>(args.method.into(), &cfg.setup());
    let bar = super::progress_bar(data.len() as u64, "epochs");
    data.feed(&cfg, est.as_mut(), |k, _| {
        if k % 4096 == 0 {
            bar.set_position(k as u64);
        }
    })
    .with_context(|| format!("estimation from {} failed", args.input.display()))?;
    bar.finish_and_clear();
    let s = est.s_v();
    let summary = Summary {
        method: args.method.into(),
        samples: data.len(),
        s_v: cfg.axes.iter().cloned().zip(s.iter().map(|e| e.s_v_m2s3)).collect(),
        s_v_std: cfg.axes.iter().cloned().zip(s.iter().map(|e| e.std_m2s3)).collect(),
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "{} epochs from {}, method {}",
            data.len(),
            args.input.display(),
            Method::from(args.method)
        );
        println!(
            "{:<6} {:>14} {:>14} {:>16}",
            "axis", "S_v (m²/s³)", "std (m²/s³)", "VRW (m/s/√h)"
        );
        for (j, e) in s.iter().enumerate() {
            println!(
                "{:<6} {:>14.4e} {:>14.4e} {:>16.4e}",
                cfg.axes[j],
                e.s_v_m2s3,
                e.std_m2s3,
                e.s_v_m2s3.sqrt() * 60.0
            );
        }
    }
    Ok(())
}
