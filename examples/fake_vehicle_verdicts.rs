//! How often does the verdict refuse the fake vehicle's data, and why? The fake vehicle's stream
//! (no link: `fake_vehicle::generate`) goes through the library pipeline for several seeds; the
//! summary is evaluated every `STEP_S` of simulated time, as the live driver does at every tick.
//!
//! `cargo run --release --example fake_vehicle_verdicts -- [SEEDS] [DURATION_S] [IMU_HZ] [METHOD] [FIRST_SEED]`
//! prints one line per seed (first recommendation, time to ±25 % and ±10 %, refused checkpoints
//! after the first recommendation, the state at the end) and a tally of the refusal reasons.
//! POS_STD_M, VEL_STD_MPS and GPS_HZ in the environment change the vehicle's GPS. With VERBOSE
//! set, every refused checkpoint prints the latency and its coarse profile (ℓ relative to the
//! zero-latency chain) to stderr; with PROFILE set, every 100 s prints both profiles and S_v.

use std::collections::BTreeMap;

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{EXTENDED_SYS_STATE_DATA, MavLandedState, MavMessage, MavVtolState};
use vrwcal::estimators::Method;
use vrwcal::link::fake_vehicle::{FakeVehicleConfig, generate};
use vrwcal::params::Autopilot;
use vrwcal::pipeline::{Pipeline, PipelineConfig};

/// A latency profile as `delay:ℓ` pairs, ℓ relative to its first point.
fn relative_profile(points: &[vrwcal::ingest::latency_options::ProfilePoint]) -> String {
    let first = points.first().map_or(0.0, |p| p.log_likelihood);
    let pairs: Vec<String> = points
        .iter()
        .map(|p| format!("{:.3}:{:.1}", p.delay_s, p.log_likelihood - first))
        .collect();
    pairs.join(" ")
}

/// Simulated seconds between two evaluations of the summary.
const STEP_S: f64 = 2.5;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let seeds: u64 = args.first().map_or(20, |s| s.parse().expect("SEEDS"));
    let duration_s: f64 = args.get(1).map_or(1500.0, |s| s.parse().expect("DURATION_S"));
    let imu_hz: f64 = args.get(2).map_or(100.0, |s| s.parse().expect("IMU_HZ"));
    let method = match args.get(3).map_or("ml", String::as_str) {
        "cm" => Method::Cm,
        "ml" => Method::Ml,
        "mlx" => Method::Mlx,
        other => panic!("unknown method {other}"),
    };
    let header = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let mut reasons_tally: BTreeMap<String, u64> = BTreeMap::new();
    let (mut refused_at_end, mut refused_any) = (0, 0);
    // Relative error of the recommended parameter when the estimate first met the 10 % bound.
    let mut errors_at_10: Vec<f64> = Vec::new();
    let first_seed: u64 = args.get(4).map_or(1, |s| s.parse().expect("FIRST_SEED"));
    for seed in first_seed..first_seed + seeds {
        let base = FakeVehicleConfig::default();
        let env = |name: &str, default: f64| std::env::var(name).map_or(default, |v| v.parse().expect(name));
        let config = FakeVehicleConfig {
            seed,
            pos_std_m: env("POS_STD_M", base.pos_std_m),
            vel_std_mps: env("VEL_STD_MPS", base.vel_std_mps),
            gps_rate_hz: env("GPS_HZ", base.gps_rate_hz),
            ..base
        };
        // SWITCH_AT_S: the IMU at 50 Hz (the fake vehicle's rate before anyone asks) until then,
        // as when the calibrator's SET_MESSAGE_INTERVAL arrives late.
        let stream = match std::env::var("SWITCH_AT_S")
            .ok()
            .map(|v| v.parse::<f64>().expect("SWITCH_AT_S"))
        {
            Some(switch_s) => {
                let mut first = generate(&config, config.initial_imu_rate_hz, switch_s);
                let later = FakeVehicleConfig {
                    boot_offset_s: config.boot_offset_s + switch_s + 0.005,
                    ..config.clone()
                };
                first.extend(generate(&later, imu_hz, duration_s - switch_s));
                first
            }
            None => generate(&config, imu_hz, duration_s),
        };
        let mut p = Pipeline::new(PipelineConfig::embedded(Autopilot::Ardupilot, method), "fake");
        for (name, value, _) in &config.params {
            p.push_param(name, f64::from(*value));
        }
        let in_air = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
        });
        p.push_message(0, &header, &in_air);
        let boot0_us = (config.boot_offset_s * 1e6) as u64;
        let mut next_check_us = boot0_us;
        let (mut first_rec, mut at_25, mut at_10) = (None, None, None);
        let (mut checks_after, mut refused_after) = (0u64, 0u64);
        let mut withdrawals = 0u64;
        let mut had = false;
        for (t_us, msg) in &stream {
            p.push_message(1_700_000_000_000_000 + t_us, &header, msg);
            if *t_us < next_check_us {
                continue;
            }
            next_check_us += (STEP_S * 1e6) as u64;
            let t_s = (t_us - boot0_us) as f64 * 1e-6;
            let s = p.summary();
            if std::env::var("PROFILE").is_ok() && (t_s as u64).is_multiple_of(100) {
                let l = &s.latency;
                eprintln!(
                    "  t {t_s:.0} s: {l} coarse [{}] fine [{}] S_v {:?}",
                    relative_profile(&l.coarse),
                    relative_profile(&l.fine),
                    s.s_v
                );
            }
            let rel = s.recommendation.as_ref().map(|r| r.s_v_rel_std_max);
            if let Some(r) = rel {
                first_rec.get_or_insert(t_s);
                if r <= 0.25 {
                    at_25.get_or_insert(t_s);
                }
                if r <= 0.10 && at_10.is_none() {
                    at_10 = Some(t_s);
                    let truth = vrwcal::link::fake_vehicle::ekf3_dt_s(400.0);
                    let truth = (config.s_v_m2s3.iter().copied().fold(0.0, f64::max) / truth).sqrt();
                    let value = s.recommendation.as_ref().map_or(f64::NAN, |r| r.value);
                    errors_at_10.push((value - truth) / truth);
                }
            }
            if first_rec.is_some() {
                checks_after += 1;
                if s.recommendation.is_none() {
                    refused_after += 1;
                    if std::env::var("VERBOSE").is_ok() {
                        let l = &s.latency;
                        eprintln!(
                            "  t {t_s:.0} s: {l} coarse [{}] reasons {:?}",
                            relative_profile(&l.coarse),
                            s.verdict.reasons.iter().map(|r| shorten(r)).collect::<Vec<_>>()
                        );
                    }
                    for r in &s.verdict.reasons {
                        *reasons_tally.entry(shorten(r)).or_default() += 1;
                    }
                    for w in &s.warnings {
                        *reasons_tally.entry(format!("warning: {}", shorten(w))).or_default() += 1;
                    }
                }
            }
            if had && s.recommendation.is_none() {
                withdrawals += 1;
            }
            had = s.recommendation.is_some();
        }
        p.finish();
        let end = p.summary();
        if end.recommendation.is_none() {
            refused_at_end += 1;
        }
        if refused_after > 0 {
            refused_any += 1;
        }
        let rel_end: Vec<String> = end
            .s_v
            .iter()
            .map(|(a, v)| format!("{a} {:.1}%", 100.0 * end.s_v_std[a] / v))
            .collect();
        println!(
            "seed {seed:3}: first rec {:>7} s, ≤25% {:>7} s, ≤10% {:>7} s, refused {refused_after}/{checks_after} \
             checkpoints after ({withdrawals} withdrawals), end: {} [{}] {}",
            fmt(first_rec),
            fmt(at_25),
            fmt(at_10),
            if end.recommendation.is_some() { "ok" } else { "REFUSED" },
            rel_end.join(", "),
            end.verdict.reasons.join(" | ")
        );
    }
    println!(
        "refused at the end: {refused_at_end}/{seeds}; seeds with any refusal after the first recommendation: {refused_any}/{seeds}"
    );
    if !errors_at_10.is_empty() {
        let n = errors_at_10.len() as f64;
        let mean = errors_at_10.iter().sum::<f64>() / n;
        let sd = (errors_at_10.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
        let beyond = errors_at_10.iter().filter(|e| e.abs() > 0.10).count();
        println!(
            "parameter error at the first ≤10 % point: mean {:+.1} %, sd {:.1} %, |error| > 10 %: {beyond}/{}",
            100.0 * mean,
            100.0 * sd,
            errors_at_10.len()
        );
    }
    for (r, n) in &reasons_tally {
        println!("{n:6}  {r}");
    }
}

fn fmt(t: Option<f64>) -> String {
    t.map_or("-".into(), |t| format!("{t:.0}"))
}

/// The reason up to its first colon (the kind of check), so tallies group.
fn shorten(r: &str) -> String {
    r.split(':').next().unwrap_or(r).chars().take(90).collect()
}
