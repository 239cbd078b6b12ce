//! Throughput of the whole replay path: .tlog bytes → `TlogReader` → `decode` → `Assembler` →
//! estimator (3 body axes), in messages per second, with `replay`'s default configuration
//! (`mlx`, the latency estimated); and the default pipeline's cost per feedback epoch.
//!
//! The input is an in-memory tlog written with `TlogWriter` at bench start: a simulated vehicle
//! (the trajectory and attitude of `sitl/make_tlog.py`) with RAW_IMU and ATTITUDE_QUATERNION at
//! the IMU rate, GPS_RAW_INT at 5 Hz and HEARTBEAT at 1 Hz. Environment variables:
//!
//! - `VRWCAL_BENCH_TLOG=path`: use this file instead (e.g. one from `sitl/make_tlog.py`, to compare
//!   with `sitl/bench_pymavlink.py` on identical bytes);
//! - `VRWCAL_BENCH_DURATION_S` (default 3600) and `VRWCAL_BENCH_IMU_HZ` (default 200) size the
//!   generated log;
//! - `VRWCAL_BENCH_METHOD` (`cm`, `ml`, `mlx`; default `mlx`) and `VRWCAL_BENCH_LATENCY_S` (a
//!   fixed latency: one chain; default: estimated) pick the configuration;
//!   `VRWCAL_BENCH_CHAINS` the number of coarse latency chains (default 5, the config's).
//!
//! `pipeline/default_per_feedback_epoch` is issue 10's budget (≤ 50 µs per feedback epoch for 3
//! axes): the default pipeline on a generated 100 Hz IMU / 10 Hz GPS flight, timed per feedback
//! epoch (one GPS_RAW_INT) after two minutes of flight, when the fine latency chains are placed
//! (5 coarse + 3 fine `mlx` chains; this gentle trajectory leaves the profile flat, so the
//! reported chain stays the fine centre) and the held-out filters run. Everything a message goes
//! through is in it: tlog framing, decoding, selection, every chain's assembler and estimator,
//! the diagnostics.
//!
//! `pipeline/judge` is what judging the decision costs on that pipeline (every check of the
//! verdict: what `Pipeline::decision` does at most every `DECISION_EVERY_EPOCHS` epochs and
//! `summary()` at every call).
//!
//! Besides criterion's estimates, the bench prints the median of its own timed runs, the
//! largest reorder-queue and attitude-track sizes seen (memory does not grow with log length) and
//! the estimate, so a run doubles as a sanity check.

use std::hint::black_box;
use std::path::Path;
use std::time::Instant;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use mavlink::dialects::ardupilotmega::{
    ATTITUDE_QUATERNION_DATA, GPS_RAW_INT_DATA, GpsFixType, HEARTBEAT_DATA, MavAutopilot, MavMessage, MavModeFlag,
    MavState, MavType, RAW_IMU_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use vrwcal::estimators::Method;
use vrwcal::ingest::decode::{DecodeOptions, Decoded, decode};
use vrwcal::ingest::geodetic::{LocalTangentPlane, WGS84_A_M, WGS84_E2};
use vrwcal::ingest::latency_options::{LatencyMode, LatencyOptions};
use vrwcal::ingest::quaternion::{quaternion_from_euler_zyx, rotation_from_quaternion};
use vrwcal::ingest::strapdown::STANDARD_GRAVITY_MPS2;
use vrwcal::pipeline::{Pipeline, PipelineConfig};
use vrwcal::tlog::{TlogItem, TlogReader, TlogWriter};

const UNIX_START_US: u64 = 1_700_000_000_000_000;

fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// NED position, velocity and acceleration of `sitl/make_tlog.py`'s trajectory.
fn trajectory(t: f64) -> ([f64; 3], [f64; 3], [f64; 3]) {
    let amp = [20.0, 15.0, 2.0];
    let w = [60.0, 45.0, 30.0].map(|p: f64| 2.0 * std::f64::consts::PI / p);
    let ph = [0.0, 0.7, 0.0];
    let p = std::array::from_fn(|j| amp[j] * (w[j] * t + ph[j]).sin());
    let v = std::array::from_fn(|j| amp[j] * w[j] * (w[j] * t + ph[j]).cos());
    let a = std::array::from_fn(|j| -amp[j] * w[j] * w[j] * (w[j] * t + ph[j]).sin());
    (p, v, a)
}

/// Latitude, longitude of a small NED offset from `origin` (first order; exactness does not
/// matter for throughput).
fn to_geodetic(origin: [f64; 3], ned: [f64; 3]) -> (f64, f64, f64) {
    let phi = origin[0].to_radians();
    let w = (1.0 - WGS84_E2 * phi.sin().powi(2)).sqrt();
    let m = WGS84_A_M * (1.0 - WGS84_E2) / w.powi(3);
    let n = WGS84_A_M / w;
    (
        origin[0] + (ned[0] / m).to_degrees(),
        origin[1] + (ned[1] / (n * phi.cos())).to_degrees(),
        origin[2] - ned[2],
    )
}

/// A simulated ArduPilot-like tlog of `duration_s` at `imu_hz`; returns the bytes and the number
/// of records.
fn generate(duration_s: f64, imu_hz: f64, feedback_hz: f64) -> (Vec<u8>, u64) {
    let g = STANDARD_GRAVITY_MPS2;
    let s_v = [1.5e-3, 1.5e-3, 3e-3];
    let (pos_std, vel_std) = (0.5, 0.1);
    let origin = [30.2672, -97.7431, 150.0];
    let _ = LocalTangentPlane::new(origin[0], origin[1], origin[2]).expect("valid origin");
    let mut rng = StdRng::seed_from_u64(7);
    let mut normal = move || -> f64 { StandardNormal.sample(&mut rng) };
    let mut w = TlogWriter::new(Vec::with_capacity((duration_s * imu_hz * 80.0) as usize));
    let mut seq = 0u8;
    let mut records = 0u64;
    let mut write = |w: &mut TlogWriter<Vec<u8>>, t_us: u64, msg: &MavMessage| {
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq,
        };
        seq = seq.wrapping_add(1);
        w.write(UNIX_START_US + t_us, &header, msg, MavlinkVersion::V2)
            .expect("in-memory write");
        records += 1;
    };
    let n_imu = (duration_s * imu_hz) as u64;
    let fb_every = (imu_hz / feedback_hz).round().max(1.0) as u64;
    let hb_every = imu_hz.round().max(1.0) as u64;
    let boot_s = 10.0;
    for i in 0..n_imu {
        let t = boot_s + i as f64 / imu_hz;
        let t_us = (t * 1e6).round() as u64;
        let (p, v, a) = trajectory(t);
        let tilt = 10f64.to_radians();
        let q = quaternion_from_euler_zyx(
            tilt * (2.0 * std::f64::consts::PI * t / 20.0).sin(),
            tilt * (2.0 * std::f64::consts::PI * t / 27.0 + 0.5).sin(),
            20f64.to_radians() + 3f64.to_radians() * t,
        );
        let r = rotation_from_quaternion(q);
        let f_ned = nalgebra::Vector3::new(a[0], a[1], a[2] - g);
        let f_body = r.transpose() * f_ned;
        let acc: [i16; 3] = std::array::from_fn(|j| {
            let f = f_body[j] + normal() * (s_v[j] * imu_hz).sqrt();
            (f * 1000.0 / g).round().clamp(-32768.0, 32767.0) as i16
        });
        let imu = MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: t_us,
            xacc: acc[0],
            yacc: acc[1],
            zacc: acc[2],
            ..Default::default()
        });
        write(&mut w, t_us, &imu);
        let att = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: (t_us / 1000) as u32,
            q1: q[0] as f32,
            q2: q[1] as f32,
            q3: q[2] as f32,
            q4: q[3] as f32,
            ..Default::default()
        });
        write(&mut w, t_us, &att);
        if i % fb_every == 0 {
            let pn = std::array::from_fn(|j| p[j] + normal() * pos_std);
            let (lat, lon, alt) = to_geodetic(origin, pn);
            let (vn, ve) = (v[0] + normal() * vel_std, v[1] + normal() * vel_std);
            let gps = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                time_usec: t_us,
                fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
                lat: (lat * 1e7).round() as i32,
                lon: (lon * 1e7).round() as i32,
                alt: (alt * 1000.0).round() as i32,
                eph: 120,
                epv: 180,
                vel: (vn.hypot(ve) * 100.0).round() as u16,
                cog: ((ve.atan2(vn).to_degrees().rem_euclid(360.0)) * 100.0).round() as u16 % 36000,
                satellites_visible: 14,
                h_acc: (pos_std * 1000.0) as u32,
                v_acc: (pos_std * 1000.0) as u32,
                vel_acc: (vel_std * 1000.0) as u32,
                ..Default::default()
            });
            write(&mut w, t_us, &gps);
        }
        if i % hb_every == 0 {
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                // Armed (and moving): the default selection counts the flight.
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            });
            write(&mut w, t_us, &hb);
        }
    }
    (w.into_inner(), records)
}

/// What one pass over the log produced.
struct Pass {
    messages: u64,
    epochs: u64,
    max_queue: usize,
    max_attitude: usize,
    s_v: [f64; 3],
}

/// Reader and decoder only.
fn read_decode(bytes: &[u8]) -> u64 {
    let opts = DecodeOptions::default();
    let mut events = 0u64;
    for item in TlogReader::new(bytes) {
        if let Ok(TlogItem::Record(r)) = item
            && let Decoded::Event(e) = decode(&r.message, &opts)
        {
            events += black_box(e).time_us() & 1;
        }
    }
    events
}

/// The whole path, as `vrwcal replay` runs it: the library pipeline, record by record.
fn full_path(bytes: &[u8], config: &PipelineConfig) -> Pass {
    let mut pipeline = Pipeline::new(config.clone(), "bench");
    let mut pass = Pass {
        messages: 0,
        epochs: 0,
        max_queue: 0,
        max_attitude: 0,
        s_v: [0.0; 3],
    };
    for item in TlogReader::new(bytes) {
        let Ok(TlogItem::Record(r)) = item else {
            continue;
        };
        pass.messages += 1;
        pipeline.push_message(r.unix_us, &r.header, &r.message);
        if pass.messages.is_multiple_of(1024) {
            let (queue, attitude) = pipeline.buffered();
            pass.max_queue = pass.max_queue.max(queue);
            pass.max_attitude = pass.max_attitude.max(attitude);
        }
    }
    pipeline.finish();
    pass.epochs = pipeline.ingest_stats().epochs;
    pass.s_v = pipeline.estimate().map_or([f64::NAN; 3], |e| e.map(|e| e.s_v_m2s3));
    pass
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cfg_path = root.join("config/ardupilot.toml");
    let method = match std::env::var("VRWCAL_BENCH_METHOD").as_deref() {
        Ok("cm") => Method::Cm,
        Ok("ml") => Method::Ml,
        _ => Method::Mlx,
    };
    let config = PipelineConfig::from_file(&cfg_path, method).expect("config/ardupilot.toml is valid");
    let config = match std::env::var("VRWCAL_BENCH_LATENCY_S")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        Some(d) => {
            let options = LatencyOptions {
                mode: LatencyMode::Fixed(d),
                ..*config.latency()
            };
            config.with_latency(options)
        }
        None => config,
    };
    let config = match std::env::var("VRWCAL_BENCH_CHAINS").ok().and_then(|v| v.parse().ok()) {
        Some(chains) => {
            let options = LatencyOptions {
                chains,
                ..*config.latency()
            };
            config.with_latency(options)
        }
        None => config,
    };
    let chains = if config.latency().mode == LatencyMode::Estimate {
        "latency estimated"
    } else {
        "latency fixed"
    };

    let (bytes, label) = match std::env::var("VRWCAL_BENCH_TLOG") {
        Ok(p) => (std::fs::read(&p).expect("VRWCAL_BENCH_TLOG readable"), p),
        Err(_) => {
            let duration = env_f64("VRWCAL_BENCH_DURATION_S", 3600.0);
            let imu_hz = env_f64("VRWCAL_BENCH_IMU_HZ", 200.0);
            let t = Instant::now();
            let (b, n) = generate(duration, imu_hz, 5.0);
            eprintln!(
                "generated {n} records ({} bytes) in {:.1} s",
                b.len(),
                t.elapsed().as_secs_f64()
            );
            (b, format!("generated {duration} s at {imu_hz} Hz"))
        }
    };
    let check = full_path(&bytes, &config);
    let messages = check.messages;

    // Own timing, for a median to put next to pymavlink's.
    let runs = 5;
    let mut decode_rate = Vec::new();
    let mut full_rate = Vec::new();
    for _ in 0..runs {
        let t = Instant::now();
        black_box(read_decode(&bytes));
        decode_rate.push(messages as f64 / t.elapsed().as_secs_f64());
        let t = Instant::now();
        black_box(full_path(&bytes, &config).epochs);
        full_rate.push(messages as f64 / t.elapsed().as_secs_f64());
    }
    eprintln!(
        "replay bench on {label}: {messages} messages, {} epochs, method {method}, {chains}\n  \
         median of {runs}: read+decode {:.3e} msg/s, full path {:.3e} msg/s\n  \
         largest reorder queue {} events, attitude track {} samples; S_v = {:.3e} {:.3e} {:.3e} m²/s³",
        check.epochs,
        median(decode_rate),
        median(full_rate),
        check.max_queue,
        check.max_attitude,
        check.s_v[0],
        check.s_v[1],
        check.s_v[2],
    );

    let mut group = c.benchmark_group("replay");
    group.sample_size(10);
    group.throughput(Throughput::Elements(messages));
    group.bench_function("read_decode", |b| b.iter(|| black_box(read_decode(&bytes))));
    group.bench_function(format!("full_path_{method}"), |b| {
        b.iter(|| black_box(full_path(&bytes, &config).epochs))
    });
    group.finish();
}

/// Feedback epochs of flight before the timed part of `per_epoch` (two minutes at 10 Hz).
const WARM_EPOCHS: u64 = 1200;

/// The default pipeline per feedback epoch, after [`WARM_EPOCHS`]: `iters` epochs are timed,
/// over as many fresh pipelines as the generated flight needs.
fn per_epoch(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = PipelineConfig::from_file(&root.join("config/ardupilot.toml"), Method::Mlx)
        .expect("config/ardupilot.toml is valid");
    let (bytes, _) = generate(1200.0, 100.0, 10.0);
    let records: Vec<_> = TlogReader::new(&bytes[..])
        .filter_map(|item| match item {
            Ok(TlogItem::Record(r)) => Some(r),
            _ => None,
        })
        .collect();
    let is_feedback = |m: &MavMessage| matches!(m, MavMessage::GPS_RAW_INT(_));
    let available = records.iter().filter(|r| is_feedback(&r.message)).count() as u64 - WARM_EPOCHS;
    {
        // What the timed epochs run: the latency search after the warm-up.
        let mut pipeline = Pipeline::new(config.clone(), "bench");
        let mut epochs = 0u64;
        for r in &records {
            pipeline.push_message(r.unix_us, &r.header, &r.message);
            epochs += u64::from(is_feedback(&r.message));
            if epochs == WARM_EPOCHS {
                break;
            }
        }
        let latency = pipeline.summary().latency;
        eprintln!(
            "per-epoch bench: after {WARM_EPOCHS} feedback epochs: {latency}; {} coarse and {} fine chains, \
             placed {} times",
            latency.coarse.len(),
            latency.fine.len(),
            latency.placements
        );
        // What `Pipeline::decision` costs when it judges (the whole verdict on every
        // diagnostic, as `summary()` does), on this pipeline after two minutes of flight.
        let mut group = c.benchmark_group("pipeline");
        group.sample_size(10);
        group.bench_function("judge", |b| b.iter(|| black_box(pipeline.summary())));
        group.finish();
    }
    let mut group = c.benchmark_group("pipeline");
    group.sample_size(10);
    group.bench_function("default_per_feedback_epoch", |b| {
        b.iter_custom(|iters| {
            let mut elapsed = std::time::Duration::ZERO;
            let mut left = iters;
            while left > 0 {
                let timed = left.min(available);
                left -= timed;
                let mut pipeline = Pipeline::new(config.clone(), "bench");
                let mut epochs = 0u64;
                let mut records = records.iter();
                for r in records.by_ref() {
                    pipeline.push_message(r.unix_us, &r.header, &r.message);
                    epochs += u64::from(is_feedback(&r.message));
                    if epochs == WARM_EPOCHS {
                        break;
                    }
                }
                let t = Instant::now();
                let mut done = 0;
                for r in records {
                    pipeline.push_message(r.unix_us, &r.header, &r.message);
                    if is_feedback(&r.message) {
                        done += 1;
                        if done == timed {
                            break;
                        }
                    }
                }
                elapsed += t.elapsed();
                black_box(pipeline.estimate());
            }
            elapsed
        })
    });
    group.finish();
}

criterion_group!(benches, per_epoch, bench);
criterion_main!(benches);
