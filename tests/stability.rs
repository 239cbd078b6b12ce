//! Within-flight stability of the recommendation on the fake vehicle (issue 17 item 5).
//!
//! Each flight is the message stream `vrwcal run` / `demo` receive from the fake vehicle (the
//! rates `run` asks for, [`StreamRatesHz::as_run_asks`]; the vehicle's parameters as the session
//! reads them), fed to the pipeline the driver builds, with the driver's 100 ms tick judging the
//! summary into a [`RecommendationHistory`]. The pipeline's output is a function of the messages
//! and their timestamps only, so this is what a live run does, without the link.
//!
//! Claims: withdrawals after the first recommendation in ≤ 5 % of flights, no recommendation at
//! the end in ≤ 1 %; asserted within the binomial allowance for the flights run
//! (`VRWCAL_STABILITY_FLIGHTS`, default 6; 80 for the full study; `VRWCAL_STABILITY_SECONDS`,
//! default 1500 s simulated per flight; `VRWCAL_STABILITY_THREADS` flights at a time, default 1).
//! A flight costs ≈ 50 s in release, nearly all of it the 15 000 summaries of the ticks.
//!
//! Measured (2026-12-21, seeds 1–50 of the 80-flight study, after the GPS-stamp and jackknife
//! changes; the study was stopped there for time): withdrawals in 30 of 50 flights, no
//! recommendation at the end in 2 (seeds 6 and 11, latency vertex at the range end). Reasons of
//! the withdrawals, by flights: the latency range-end check 21 (its Λ against zero is read as
//! χ²₁, but the profile's roughness makes Λ of 10–40 without any latency), the parameter's σ gate
//! 18 (±12.5–12.7 % against a 12.5 % limit for up to 30 s after it first passes), held-out NIS in
//! 4 + 3 + 2 (north, east, down), whiteness of position down 2. Both leading causes flicker at a threshold; their fixes need
//! state across ticks or a field the pipeline reads, see the report of issue 17 item 5. Before the
//! changes, seeds 1–4: withdrawals in 3 (9, 35, 62 times), latency range end and σ gate.
//!
//! `latency_profile_over_time` (ignored) prints the latency profile of a few seeds over a flight,
//! with knobs for the grid, the method and the simulated vehicle; it is how the IMU-period
//! zig-zag of the profile was found (see [`vrwcal::link::fake_vehicle::GPS_STAMP_JITTER_MS`]).

use std::collections::BTreeMap;

use mavlink::MavHeader;
use mavlink::dialects::ardupilotmega::{MavMessage, PARAM_VALUE_DATA};
use vrwcal::estimators::Method;
use vrwcal::link::fake_vehicle::{
    FakeVehicleConfig, StreamRatesHz, VEHICLE_COMPONENT_ID, VEHICLE_SYSTEM_ID, ekf3_dt_s, generate_at,
};
use vrwcal::link::recommendation_history::{RecommendationHistory, reason_kind};
use vrwcal::params::Autopilot;
use vrwcal::pipeline::{Pipeline, PipelineConfig};

/// Simulated seconds between two judgements (the driver's tick).
const TICK_S: f64 = 0.1;
/// Unix time of the vehicle's boot (the rx stamp is boot time + this; the pipeline uses it only
/// for GPS stamped in Unix time).
const BOOT_UNIX_US: u64 = 1_700_000_000_000_000;

/// The smallest k with P(X ≤ k) ≥ 0.999 for X ~ Binomial(n, p): more than k of n is evidence
/// against a rate of p at the 0.1 % level.
fn binomial_allowance(n: u64, p: f64) -> u64 {
    let mut cdf = 0.0;
    let mut pmf = (1.0 - p).powi(n as i32);
    for k in 0..=n {
        cdf += pmf;
        if cdf >= 0.999 {
            return k;
        }
        pmf *= (n - k) as f64 / (k + 1) as f64 * p / (1.0 - p);
    }
    n
}

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// What one flight did.
#[derive(Debug)]
struct Flight {
    seed: u64,
    history: RecommendationHistory,
    /// Reasons at every withdrawal (time s, reasons).
    withdrawals: Vec<(f64, Vec<String>)>,
    recommended_at_end: bool,
    end_reasons: Vec<String>,
    /// Final S_v estimate and σ per axis, and the truth.
    s_v: Vec<(f64, f64)>,
    truth: [f64; 3],
    param: Option<f64>,
    truth_param: f64,
    latency: String,
    /// The coarse and fine latency profiles at the end: (delay s, ℓ).
    profiles: [Vec<(f64, f64)>; 2],
}

fn reasons(summary: &vrwcal::report::Summary) -> Vec<String> {
    summary
        .verdict
        .reasons
        .iter()
        .chain(&summary.warnings)
        .cloned()
        .collect()
}

fn fly(seed: u64, duration_s: f64) -> Flight {
    let config = FakeVehicleConfig {
        seed,
        ..FakeVehicleConfig::default()
    };
    let rates = StreamRatesHz::as_run_asks(&config);
    let messages = generate_at(&config, rates, duration_s);
    let mut pipeline = Pipeline::new(
        PipelineConfig::embedded(Autopilot::Ardupilot, Method::Mlx),
        format!("fake vehicle seed {seed}"),
    );
    let mut seq = 0u8;
    let mut header = || {
        seq = seq.wrapping_add(1);
        MavHeader {
            system_id: u32::from(VEHICLE_SYSTEM_ID),
            component_id: VEHICLE_COMPONENT_ID,
            sequence: seq,
        }
    };
    let boot0_us = messages.first().map_or(0, |m| m.0);
    let mut params_sent = false;
    let mut history = RecommendationHistory::default();
    let mut withdrawals = Vec::new();
    let mut next_tick_us = boot0_us + (TICK_S * 1e6) as u64;
    // The driver's tick: the pipeline's decision, brought up to date when an epoch arrived.
    let mut judge = |pipeline: &mut Pipeline, history: &mut RecommendationHistory, t_s: f64| {
        let decision = pipeline.decision().clone();
        if !decision.has_estimate {
            return;
        }
        let before = history.withdrawals;
        history.observe(t_s, decision.recommendation.is_some(), || decision.reasons);
        if history.withdrawals > before {
            withdrawals.push((t_s, history.last_withdrawal_reasons.clone()));
        }
    };
    for (boot_us, msg) in &messages {
        while *boot_us >= next_tick_us {
            judge(&mut pipeline, &mut history, (next_tick_us - boot0_us) as f64 * 1e-6);
            next_tick_us += (TICK_S * 1e6) as u64;
        }
        pipeline.push_message(BOOT_UNIX_US + boot_us, &header(), msg);
        // The session reads the vehicle's parameters once the HEARTBEAT is in.
        if !params_sent && matches!(msg, MavMessage::HEARTBEAT(_)) {
            params_sent = true;
            let n = config.params.len() as u16;
            for (i, (name, value, kind)) in config.params.iter().enumerate() {
                let pv = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                    param_value: *value,
                    param_count: n,
                    param_index: i as u16,
                    param_id: name.as_str().into(),
                    param_type: *kind,
                });
                pipeline.push_message(BOOT_UNIX_US + boot_us, &header(), &pv);
            }
        }
    }
    judge(&mut pipeline, &mut history, duration_s);
    let summary = pipeline.summary();
    let s_v = summary
        .s_v
        .iter()
        .map(|(axis, v)| (*v, summary.s_v_std.get(axis).copied().unwrap_or(f64::NAN)))
        .collect();
    let s_max = config.s_v_m2s3.iter().copied().fold(0.0, f64::max);
    Flight {
        seed,
        recommended_at_end: summary.recommendation.is_some(),
        end_reasons: if summary.recommendation.is_some() {
            Vec::new()
        } else {
            reasons(&summary)
        },
        param: summary.recommendation.as_ref().map(|r| r.value),
        truth_param: (s_max / ekf3_dt_s(400.0)).sqrt(),
        latency: format!("{}", summary.latency),
        profiles: [&summary.latency.coarse, &summary.latency.fine]
            .map(|p| p.iter().map(|q| (q.delay_s, q.log_likelihood)).collect()),
        history,
        withdrawals,
        s_v,
        truth: config.s_v_m2s3,
    }
}

#[test]
#[ignore = "a study (≈ 50 s a flight) whose claims are not met yet (issue 17 item 5): run with --ignored"]
fn recommendations_stand_once_given() {
    let n: u64 = env_or("VRWCAL_STABILITY_FLIGHTS", 6);
    let duration_s: f64 = env_or("VRWCAL_STABILITY_SECONDS", 1500.0);
    let first_seed: u64 = env_or("VRWCAL_STABILITY_FIRST_SEED", 1);
    // Flights are independent: `VRWCAL_STABILITY_THREADS` of them at a time (default 1).
    let threads: u64 = env_or::<u64>("VRWCAL_STABILITY_THREADS", 1).clamp(1, n.max(1));
    let seeds: Vec<u64> = (first_seed..first_seed + n).collect();
    let mut flown: Vec<(Flight, f64)> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|w| {
                let mine: Vec<u64> = seeds
                    .iter()
                    .copied()
                    .skip(w as usize)
                    .step_by(threads as usize)
                    .collect();
                scope.spawn(move || {
                    mine.into_iter()
                        .map(|seed| {
                            let started = std::time::Instant::now();
                            let f = fly(seed, duration_s);
                            eprintln!(
                                "flight {seed} done: first {:?} s, withdrawals {}, end {}, {}",
                                f.history.first_s,
                                f.history.withdrawals,
                                if f.recommended_at_end { "recommended" } else { "REFUSED" },
                                f.withdrawals
                                    .iter()
                                    .map(|(t, r)| format!(
                                        "{t:.1} s: {}",
                                        r.iter().map(|x| reason_kind(x)).collect::<Vec<_>>().join(" | ")
                                    ))
                                    .collect::<Vec<_>>()
                                    .join(" ; ")
                            );
                            (f, started.elapsed().as_secs_f64())
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        workers
            .into_iter()
            .flat_map(|w| w.join().expect("flight thread"))
            .collect()
    });
    flown.sort_by_key(|(f, _)| f.seed);
    let mut flights = Vec::new();
    for (f, wall_s) in flown {
        let sv: Vec<String> = f
            .s_v
            .iter()
            .zip(f.truth)
            .map(|((v, s), t)| format!("{:.3}±{:.3}", v / t, s / t))
            .collect();
        println!(
            "seed {:3}: first {:>7} s, withdrawals {}, end {}, S_v/truth [{}], param {} (truth {:.4}), {}, {:.1} s wall",
            f.seed,
            f.history.first_s.map_or("-".into(), |t| format!("{t:.1}")),
            f.history.withdrawals,
            if f.recommended_at_end { "recommended" } else { "REFUSED" },
            sv.join(", "),
            f.param.map_or("-".into(), |p| format!("{p:.4}")),
            f.truth_param,
            f.latency,
            wall_s,
        );
        for (name, p) in ["coarse", "fine"].iter().zip(&f.profiles) {
            let top = p.iter().map(|q| q.1).fold(f64::NEG_INFINITY, f64::max);
            let pts: Vec<String> = p
                .iter()
                .map(|(d, l)| format!("{:.0} ms {:+.1}", d * 1e3, l - top))
                .collect();
            println!("    {name} profile: {}", pts.join(", "));
        }
        for (t, r) in &f.withdrawals {
            println!("    withdrawn at {t:.1} s: {}", r.join(" | "));
        }
        if !f.recommended_at_end {
            println!("    refused at the end: {}", f.end_reasons.join(" | "));
        }
        flights.push(f);
    }
    let withdrawn = flights.iter().filter(|f| f.history.withdrawals > 0).count() as u64;
    let refused = flights.iter().filter(|f| !f.recommended_at_end).count() as u64;
    let mut kinds: BTreeMap<String, u64> = BTreeMap::new();
    for f in &flights {
        for (_, r) in &f.withdrawals {
            for reason in r {
                *kinds.entry(reason_kind(reason)).or_default() += 1;
            }
        }
    }
    println!("flights {n}: withdrawn in {withdrawn}, refused at the end {refused}");
    for (k, c) in &kinds {
        println!("  withdrawal reason {c:3} × {k}");
    }
    let (allow_w, allow_r) = (binomial_allowance(n, 0.05), binomial_allowance(n, 0.01));
    assert!(
        withdrawn <= allow_w,
        "withdrawals in {withdrawn} of {n} flights (allowance {allow_w} at a 5 % rate)"
    );
    assert!(
        refused <= allow_r,
        "refused at the end in {refused} of {n} flights (allowance {allow_r} at a 1 % rate)"
    );
}

/// The latency profile over a flight, every 100 s (`--ignored --nocapture`; knobs
/// `VRWCAL_PROFILE_SEEDS`, `VRWCAL_PROFILE_SECONDS`, `VRWCAL_PROFILE_ATT_HZ`).
#[test]
#[ignore = "a measurement: prints the latency profile over time"]
fn latency_profile_over_time() {
    let seeds: u64 = env_or("VRWCAL_PROFILE_SEEDS", 3);
    let duration_s: f64 = env_or("VRWCAL_PROFILE_SECONDS", 600.0);
    for seed in 1..=seeds {
        let d = FakeVehicleConfig::default();
        let bias_scale: f64 = env_or("VRWCAL_PROFILE_BIAS_SCALE", 1.0);
        let config = FakeVehicleConfig {
            seed,
            bias_mps2: d.bias_mps2.map(|b| b * bias_scale),
            pos_std_m: env_or("VRWCAL_PROFILE_POS_STD", d.pos_std_m),
            vel_std_mps: env_or("VRWCAL_PROFILE_VEL_STD", d.vel_std_mps),
            stationary: env_or("VRWCAL_PROFILE_STATIONARY", false),
            s_v_m2s3: d.s_v_m2s3.map(|v| v * env_or("VRWCAL_PROFILE_SV_SCALE", 1.0)),
            ..d
        };
        let mut rates = StreamRatesHz::as_run_asks(&config);
        rates.attitude = env_or("VRWCAL_PROFILE_ATT_HZ", rates.attitude);
        rates.imu = env_or("VRWCAL_PROFILE_IMU_HZ", rates.imu);
        let messages = generate_at(&config, rates, duration_s);
        let method = if std::env::var("VRWCAL_PROFILE_METHOD").is_ok_and(|m| m == "ml") {
            Method::Ml
        } else {
            Method::Mlx
        };
        let pc = PipelineConfig::embedded(Autopilot::Ardupilot, method);
        let options = vrwcal::ingest::latency_options::LatencyOptions {
            fine_spacing_s: env_or("VRWCAL_PROFILE_FINE_SPACING", pc.latency().fine_spacing_s),
            chains: env_or("VRWCAL_PROFILE_CHAINS", pc.latency().chains),
            range_s: (0.0, env_or("VRWCAL_PROFILE_RANGE_S", pc.latency().range_s.1)),
            ..*pc.latency()
        };
        let mut pipeline = Pipeline::new(pc.with_latency(options), "profile");
        let header = MavHeader {
            system_id: u32::from(VEHICLE_SYSTEM_ID),
            component_id: VEHICLE_COMPONENT_ID,
            sequence: 0,
        };
        let boot0_us = messages.first().map_or(0, |m| m.0);
        let every_us: u64 = env_or("VRWCAL_PROFILE_EVERY_S", 100) * 1_000_000;
        let mut next_us = boot0_us + every_us;
        println!("seed {seed} ({rates:?})");
        for (boot_us, msg) in &messages {
            if *boot_us >= next_us {
                next_us += every_us;
                let l = pipeline.summary().latency;
                let show = |p: &[vrwcal::ingest::latency_options::ProfilePoint]| {
                    let top = p.iter().map(|q| q.log_likelihood).fold(f64::NEG_INFINITY, f64::max);
                    p.iter()
                        .map(|q| format!("{:.0}:{:+.1}", q.delay_s * 1e3, q.log_likelihood - top))
                        .collect::<Vec<_>>()
                        .join(" ")
                };
                println!(
                    "  {:5.0} s: {:.3} ± {:.3} s, placements {}; coarse {}; fine {}",
                    (boot_us - boot0_us) as f64 * 1e-6,
                    l.delay_s,
                    l.std_s,
                    l.placements,
                    show(&l.coarse),
                    show(&l.fine)
                );
            }
            pipeline.push_message(BOOT_UNIX_US + boot_us, &header, msg);
        }
    }
}
