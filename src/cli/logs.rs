//! Printing onboard-log and fleet replays (`vrwcal replay` with .bin / .ulg files, several
//! files or folders). Parses nothing and computes nothing: [`crate::logs::replay`] does.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::logs::pool::{FlightEstimate, pool};
use crate::logs::replay::{
    FileOptions, FleetRow, collect_logs, file_json, fleet_csv, fleet_table, replay_file, replay_files,
};

/// What `replay` prints and writes besides the summary.
#[derive(Debug, Clone, Copy, Default)]
pub struct Outputs<'a> {
    /// JSON instead of the table.
    pub json: bool,
    /// CSV rows (several files).
    pub csv: bool,
    /// Figure folder.
    pub out: Option<&'a Path>,
    /// Kalibr imu.yaml of the at-rest figures (one file only).
    pub imu_yaml: Option<&'a Path>,
}

/// Writes Kalibr's imu.yaml of `at_rest` to `path`, or fails with why there is none.
pub fn write_imu_yaml(
    path: &Path,
    at_rest: Option<&crate::at_rest::AtRest>,
    reason: Option<&str>,
) -> anyhow::Result<()> {
    let a = at_rest.ok_or_else(|| {
        anyhow::anyhow!(
            "--imu-yaml: no at-rest figures to write ({})",
            reason.unwrap_or("no at-rest calibration")
        )
    })?;
    std::fs::write(path, a.kalibr().to_yaml()).with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}

/// Replays `paths` and prints one summary (one onboard file) or the fleet table / JSON / CSV;
/// with `out`, draws the figures there. Fails (after printing) when any file failed, naming how
/// many.
pub fn run(paths: &[PathBuf], options: &FileOptions, outputs: &Outputs<'_>) -> anyhow::Result<()> {
    let Outputs {
        json,
        csv,
        out,
        imu_yaml,
    } = *outputs;
    let files = collect_logs(paths).context("listing the logs")?;
    anyhow::ensure!(
        !files.is_empty(),
        "no logs found under {paths:?} (files are recognised by content)"
    );
    anyhow::ensure!(
        imu_yaml.is_none() || (files.len() == 1 && !csv),
        "--imu-yaml takes one log ({} found under {paths:?})",
        files.len()
    );
    if let Some(dir) = out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create --out {}", dir.display()))?;
    }
    if files.len() == 1 && !csv {
        let bar = super::progress_bar(0, "bytes");
        let r = replay_file(&files[0], options, &|done, total| {
            bar.set_length(total);
            bar.set_position(done);
        });
        bar.finish_and_clear();
        let s = r?;
        if let Some(dir) = out {
            draw_figures(&s, &dir.join("allan.png"))?;
        }
        if let Some(path) = imu_yaml {
            write_imu_yaml(path, s.at_rest.as_ref(), s.at_rest_reason.as_deref())?;
        }
        if json {
            println!("{}", serde_json::to_string_pretty(&s)?);
        } else {
            print!("{}", s.summary);
            print_log_extras(&s);
        }
        return Ok(());
    }
    let bar = super::progress_bar(files.len() as u64, "files");
    let results = replay_files(&files, options, 0, &|_| bar.inc(1));
    bar.finish_and_clear();
    if let Some(dir) = out {
        for (path, r) in files.iter().zip(&results) {
            if let Ok(s) = r {
                let name = path
                    .file_name()
                    .map_or("log".into(), |n| n.to_string_lossy().into_owned());
                draw_figures(s, &dir.join(format!("{name}.allan.png")))?;
            }
        }
    }
    if json {
        let all: Vec<serde_json::Value> = files.iter().zip(&results).map(|(p, r)| file_json(p, r)).collect();
        println!("{}", serde_json::to_string_pretty(&all)?);
    } else {
        let rows: Vec<FleetRow> = files.iter().zip(&results).map(|(p, r)| FleetRow::new(p, r)).collect();
        print!("{}", if csv { fleet_csv(&rows) } else { fleet_table(&rows) });
    }
    let failed = results.iter().filter(|r| r.is_err()).count();
    anyhow::ensure!(
        failed == 0,
        "{failed} of {} files could not be replayed (their rows say why)",
        files.len()
    );
    Ok(())
}

/// Replays `paths` as flights of one vehicle and prints the pooled table (or its JSON). Fails
/// (after printing) when a file could not be replayed.
pub fn run_pooled(paths: &[PathBuf], options: &FileOptions, json: bool) -> anyhow::Result<()> {
    let files = collect_logs(paths).context("listing the logs")?;
    anyhow::ensure!(
        files.len() >= 2,
        "--pool needs at least two flights; {} found under {paths:?}",
        files.len()
    );
    let bar = super::progress_bar(files.len() as u64, "files");
    let results = replay_files(&files, options, 0, &|_| bar.inc(1));
    bar.finish_and_clear();
    let flights = files
        .iter()
        .zip(&results)
        .filter_map(|(p, r)| {
            r.as_ref()
                .ok()
                .map(|s| FlightEstimate::from_summary(p.display().to_string(), &s.summary))
        })
        .collect();
    let pooled = pool(flights);
    if json {
        println!("{}", serde_json::to_string_pretty(&pooled)?);
    } else {
        print!("{pooled}");
    }
    let failed: Vec<String> = files
        .iter()
        .zip(&results)
        .filter_map(|(p, r)| r.as_ref().err().map(|e| format!("{}: {e}", p.display())))
        .collect();
    anyhow::ensure!(
        failed.is_empty(),
        "{} of {} files could not be replayed:\n{}",
        failed.len(),
        files.len(),
        failed.join("\n")
    );
    Ok(())
}

/// Draws the Allan figure of one file at `png`, or says on stderr why there is none.
fn draw_figures(s: &crate::logs::replay::FileSummary, png: &Path) -> anyhow::Result<()> {
    match s
        .draw_allan(png)
        .with_context(|| format!("cannot draw {}", png.display()))?
    {
        None => eprintln!("wrote {}", png.display()),
        Some(reason) => eprintln!("no {}: {reason}", png.display()),
    }
    Ok(())
}

/// The lines an onboard log adds to the summary table.
fn print_log_extras(s: &crate::logs::replay::FileSummary) {
    for e in &s.out_of_range_evidence {
        println!("out of range: {e}");
    }
    if let Some(v) = s.vibration.as_ref().filter(|_| s.out_of_range_evidence.is_empty()) {
        println!("{v}");
    }
    for a in &s.next_flight {
        println!("next flight: {a}");
    }
    if let Some(v) = &s.vehicle {
        println!("vehicle: {v}");
    }
    for i in &s.imu_instances {
        let used = if s.imu_used == Some(i.instance) { " (used)" } else { "" };
        let rate = i.rate_hz.map_or("-".into(), |r| format!("{r:.1} Hz"));
        println!("IMU {}: {} samples at {rate}{used}", i.instance, i.samples);
    }
    for (instance, b) in &s.accel_batches {
        println!(
            "accelerometer batches {instance}: {} batches, {} samples at {:.0} Hz (multiplier {})",
            b.batches, b.samples, b.rate_hz, b.multiplier
        );
    }
    if s.gyro_batches > 0 {
        println!("gyro batches: {}", s.gyro_batches);
    }
    for g in &s.gps_receivers {
        let id = match (g.device_id, g.instance) {
            (Some(d), _) => format!("device {d}"),
            (None, Some(i)) => format!("instance {i}"),
            (None, None) => "-".into(),
        };
        let used = if g.used { " (used)" } else { "" };
        println!(
            "GPS {id}: {} fixes ({} in vehicle_gps_position, {} in sensor_gps){used}",
            g.distinct_fixes, g.vehicle_gps_position_fixes, g.sensor_gps_fixes
        );
    }
    if let Some(t) = s.time_in_air_s {
        println!("time in air: {t:.0} s");
    }
    match (&s.at_rest, &s.at_rest_reason) {
        (Some(a), _) => print!("{a}"),
        (None, Some(r)) => println!("at rest: none ({r})"),
        (None, None) => {}
    }
    match (&s.onboard_ekf_innovations, &s.onboard_ekf_reason) {
        (Some(o), _) => {
            println!(
                "onboard EKF ({}, {}, {}): what it saw with its own parameters",
                serde_json::to_value(o.filter).map_or_else(|_| "-".into(), |v| v.as_str().unwrap_or("-").to_string()),
                o.records,
                o.scope
            );
            // Three decimals, or two significant digits for small values (a 6 mm innovation).
            let num = |v: f64| {
                if v.abs() >= 0.01 || v == 0.0 {
                    format!("{v:.3}")
                } else {
                    format!("{v:.1e}")
                }
            };
            let list = |m: &std::collections::BTreeMap<String, f64>, keys: &[&str]| {
                keys.iter()
                    .map(|k| m.get(*k).map_or("-".into(), |v| num(*v)))
                    .collect::<Vec<_>>()
                    .join("/")
            };
            for c in &o.cores {
                let nis: Vec<String> = c.mean_nis.iter().map(|(k, v)| format!("{k} {}", num(*v))).collect();
                println!(
                    "  core {}: {} records; RMS innovation vel N/E/D {} m/s, pos N/E/D {} m; mean NIS {}",
                    c.core,
                    c.records,
                    list(&c.rms, &["vel_n", "vel_e", "vel_d"]),
                    list(&c.rms, &["pos_n", "pos_e", "pos_d"]),
                    if nis.is_empty() { "-".into() } else { nis.join(", ") }
                );
            }
        }
        (None, Some(r)) => println!("onboard EKF: none ({r})"),
        (None, None) => {}
    }
}
