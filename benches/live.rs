//! The live per-message path and the CPU cost of a live run.
//!
//! 1. `live_per_message` (criterion): raw MAVLink 2 frame bytes → frame parse and decode
//!    (`MavlinkReader`, the crate's own reader) → `Pipeline::push_message` → `Pipeline::estimate`,
//!    on a recorded 400 Hz stream of the fake vehicle (RAW_IMU + ATTITUDE_QUATERNION at 400 Hz,
//!    GPS_RAW_INT at 10 Hz, HEARTBEAT at 1 Hz). Target ≤ 2 µs per message.
//! 2. With `VRWCAL_BENCH_CPU_S=60`: a `run` against the fake vehicle at real speed for that many
//!    seconds, the session asking for RAW_IMU and ATTITUDE_QUATERNION at 400 Hz (the session caps
//!    the request as ArduPilot does; the rates measured are printed) and GPS at 10 Hz. The
//!    calibrator runs alone on a current-thread runtime in its own OS thread, whose CPU time
//!    (utime + stime from /proc/thread-self/stat) is printed as a fraction of one core. Target
//!    < 2 %. One chain (`ml`, `--latency 0`) unless `VRWCAL_BENCH_CPU_DEFAULT` is set, which
//!    runs the default (`mlx`, the latency estimated).

use std::hint::black_box;
use std::net::UdpSocket;
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{Criterion, Throughput, criterion_group};
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkReader};
use vrwcal::estimators::Method;
use vrwcal::ingest::assemble::NoiseOverride;
use vrwcal::link::connection::{Link, LinkOptions};
use vrwcal::link::driver::{self, PipelineChoice, RunOptions};
use vrwcal::link::fake_vehicle::{FakeVehicle, FakeVehicleConfig, VEHICLE_COMPONENT_ID, VEHICLE_SYSTEM_ID, generate};
use vrwcal::link::session::{SessionConfig, WriteMode};
use vrwcal::params::Autopilot;
use vrwcal::pipeline::{Pipeline, PipelineConfig};

/// The recorded stream as the bytes a socket would deliver, and its message count.
fn recorded_stream(duration_s: f64) -> (Vec<u8>, usize) {
    let messages = generate(&FakeVehicleConfig::default(), 400.0, duration_s);
    let mut bytes = Vec::new();
    for (i, (_, msg)) in messages.iter().enumerate() {
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: i as u8,
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(header, msg);
        bytes.extend_from_slice(raw.raw_bytes());
    }
    (bytes, messages.len())
}

fn live_per_message(c: &mut Criterion) {
    let (bytes, n) = recorded_stream(60.0);
    let mut group = c.benchmark_group("live");
    group.throughput(Throughput::Elements(n as u64));
    group.sample_size(10);
    group.bench_function("per_message_400hz_60s", |b| {
        b.iter(|| {
            let mut pipeline = Pipeline::new(
                single_chain(PipelineConfig::embedded(Autopilot::Ardupilot, Method::Ml)),
                "recorded",
            );
            let mut reader = MavlinkReader::new(&bytes[..]);
            let mut rx_us = 1_700_000_000_000_000u64;
            let mut last = None;
            while let Ok((header, msg)) = reader.read_any_message::<MavMessage>() {
                rx_us += 1000;
                pipeline.push_message(rx_us, &header, &msg);
                last = pipeline.estimate();
            }
            black_box(last)
        });
    });
    group.finish();
    // One timed pass for a plain number.
    let t = Instant::now();
    let mut pipeline = Pipeline::new(
        single_chain(PipelineConfig::embedded(Autopilot::Ardupilot, Method::Ml)),
        "recorded",
    );
    let mut reader = MavlinkReader::new(&bytes[..]);
    let mut count = 0u64;
    while let Ok((header, msg)) = reader.read_any_message::<MavMessage>() {
        pipeline.push_message(count, &header, &msg);
        black_box(pipeline.estimate());
        count += 1;
    }
    let per = t.elapsed().as_secs_f64() / count as f64;
    println!(
        "live per-message path: {count} messages, {:.3} µs per message",
        per * 1e6
    );
}

/// utime + stime of the calling thread, s (clock ticks of 10 ms).
fn thread_cpu_s() -> f64 {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
    // Fields after the parenthesised name: state is field 3; utime 14, stime 15 (1-based).
    let after = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| fields.get(i).and_then(|f| f.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn cpu_of_a_live_run(seconds: f64, default_config: bool) {
    let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = socket.local_addr().unwrap();
    let vehicle_thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let link = Link::udp_in_from_socket(
                socket,
                LinkOptions {
                    system_id: VEHICLE_SYSTEM_ID,
                    component_id: VEHICLE_COMPONENT_ID,
                    signing: None,
                },
            )
            .await
            .unwrap();
            // 400 Hz from the start, and the session's request (100 Hz) is raised back below.
            let v = FakeVehicle::spawn(
                link,
                FakeVehicleConfig {
                    initial_imu_rate_hz: 400.0,
                    ..FakeVehicleConfig::default()
                },
            );
            tokio::time::sleep(Duration::from_secs_f64(seconds + 5.0)).await;
            v.stop().await.unwrap()
        })
    });
    let calibrator_thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let s = UdpSocket::bind("127.0.0.1:0").unwrap();
            s.connect(addr).unwrap();
            let link = Arc::new(Link::udp_out_from_socket(s, LinkOptions::default()).await.unwrap());
            let mut session = SessionConfig {
                write_mode: WriteMode::Off,
                ..SessionConfig::default()
            };
            session.stream_rates_hz.imu_hz = 400.0;
            session.stream_rates_hz.attitude_hz = 400.0;
            let options = RunOptions {
                input: "loopback".to_string(),
                session,
                pipeline: if default_config {
                    // What a user runs: mlx with the latency estimated.
                    PipelineChoice::Embedded {
                        method: Method::Mlx,
                        noise: NoiseOverride::default(),
                        latency: None,
                    }
                } else {
                    PipelineChoice::Embedded {
                        method: Method::Ml,
                        noise: NoiseOverride::default(),
                        latency: Some(vrwcal::ingest::latency_options::LatencyMode::Fixed(0.0)), // one chain: what the docs/performance.md row measures
                    }
                },
                duration: Some(Duration::from_secs_f64(seconds)),
                connect_timeout: Duration::from_secs(10),
                state_file: None,
                log: None,
                tlog: None,
                status_line: false,
                asker: None,
            };
            let cpu0 = thread_cpu_s();
            let t0 = Instant::now();
            let report = driver::run(link, std::future::pending(), options).await.unwrap();
            (thread_cpu_s() - cpu0, t0.elapsed().as_secs_f64(), report)
        })
    });
    let (cpu_s, wall_s, report) = calibrator_thread.join().unwrap();
    let vehicle_log = vehicle_thread.join().unwrap();
    let rates: Vec<String> = report
        .session
        .rates
        .iter()
        .map(|r| format!("{} {:.0} Hz", r.measured_message, r.measured_hz.unwrap_or(0.0)))
        .collect();
    println!(
        "live run at real speed ({}): {:.1} s wall, calibrator CPU {:.2} s = {:.2} % of one core; {} frames in ({}), vehicle IMU at {:.0} Hz",
        if default_config {
            "default: mlx, latency estimated"
        } else {
            "ml, --latency 0"
        },
        wall_s,
        cpu_s,
        100.0 * cpu_s / wall_s,
        report.link.frames_accepted,
        rates.join(", "),
        vehicle_log.imu_rate_hz
    );
}

criterion_group!(benches, live_per_message);

fn main() {
    benches();
    if let Some(s) = std::env::var("VRWCAL_BENCH_CPU_S")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
    {
        cpu_of_a_live_run(s, std::env::var_os("VRWCAL_BENCH_CPU_DEFAULT").is_some());
    }
    Criterion::default().configure_from_args().final_summary();
}

/// The per-message path with one estimator chain (the latency fixed, as `--latency 0`): what the
/// performance table of docs/performance.md measures. The default estimates the latency with 8 chains; its
/// cost per feedback epoch is in docs/real-data-and-verdict.md.
fn single_chain(config: PipelineConfig) -> PipelineConfig {
    config.with_latency(vrwcal::ingest::latency_options::LatencyOptions {
        mode: vrwcal::ingest::latency_options::LatencyMode::Fixed(0.0),
        ..Default::default()
    })
}
