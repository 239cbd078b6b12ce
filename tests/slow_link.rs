//! A link that cannot carry the streams (issue 16, item 6): the in-process fake ArduCopter behind
//! a loopback UDP relay that passes at most a set number of bytes per second of the vehicle's own
//! simulated time (a token bucket with a 50 ms buffer, like a telemetry radio's; what does not fit
//! is dropped). The calibrator must measure what the link carries, ask for rates that fit, and say
//! so and what follows from it.
//!
//! The bucket is filled by the vehicle's simulated clock, not the wall clock, so what the link
//! carries per vehicle second does not depend on how busy the machine is. Loopback only; the relay
//! stops by itself at its deadline and every wait has a timeout.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use vrwcal::estimators::Method;
use vrwcal::ingest::assemble::NoiseOverride;
use vrwcal::link::capacity::MARGIN;
use vrwcal::link::driver::{self, PipelineChoice, RunOptions};
use vrwcal::link::fake_vehicle::{FakeVehicle, FakeVehicleConfig, VehicleLog, loopback_ground_station};
use vrwcal::link::session::{SessionConfig, WriteMode};

/// Simulated seconds per wall second.
const SPEED: f64 = 4.0;
/// What the relay carries from the vehicle (bytes per simulated second): a slow radio, below the
/// ≈ 6.5 kB/s the default streams need.
const CAP_BYTES_PER_S: f64 = 4_000.0;
/// The relay's buffer (simulated seconds of the cap).
const BUFFER_S: f64 = 0.05;
/// Upper bound on the test's run (CI must never hang).
const RUN_LIMIT: Duration = Duration::from_secs(120);

/// What the relay passed and dropped from the vehicle.
#[derive(Debug, Default, Clone, Copy)]
struct RelayCounts {
    passed_bytes: u64,
    dropped_datagrams: u64,
}

/// A relay between a calibrator (sending to the returned address) and `vehicle`: everything to
/// the vehicle passes, what comes back passes while the bucket, filled at `cap_bytes_per_s` of
/// the vehicle's simulated time, holds enough bytes. Stops after `deadline` of wall time.
async fn relay(
    vehicle: SocketAddr,
    log: Arc<Mutex<VehicleLog>>,
    cap_bytes_per_s: f64,
    deadline: Duration,
) -> (SocketAddr, tokio::task::JoinHandle<RelayCounts>) {
    let front = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let back = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    back.connect(vehicle).await.unwrap();
    let addr = front.local_addr().unwrap();
    let task = tokio::spawn(async move {
        let mut counts = RelayCounts::default();
        let mut client: Option<SocketAddr> = None;
        let (mut a, mut b) = ([0u8; 2048], [0u8; 2048]);
        let burst = cap_bytes_per_s * BUFFER_S;
        let mut tokens = burst;
        let mut last_sim_s = 0.0;
        let end = tokio::time::sleep(deadline);
        tokio::pin!(end);
        loop {
            tokio::select! {
                _ = &mut end => break,
                r = front.recv_from(&mut a) => {
                    let Ok((n, from)) = r else { break };
                    client = Some(from);
                    let _ = back.send(&a[..n]).await;
                }
                r = back.recv(&mut b) => {
                    let Ok(n) = r else { break };
                    let sim_s = log.lock().unwrap().sim_time_s;
                    tokens = (tokens + (sim_s - last_sim_s).max(0.0) * cap_bytes_per_s).min(burst);
                    last_sim_s = sim_s;
                    match client {
                        Some(c) if tokens >= n as f64 => {
                            tokens -= n as f64;
                            counts.passed_bytes += n as u64;
                            let _ = front.send_to(&b[..n], c).await;
                        }
                        _ => counts.dropped_datagrams += 1,
                    }
                }
            }
        }
        counts
    });
    (addr, task)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_link_is_measured_and_the_streams_are_fitted_to_it() {
    let (v, vehicle_addr) = FakeVehicle::on_loopback(
        FakeVehicleConfig {
            speed: SPEED,
            seed: 3,
            ..FakeVehicleConfig::default()
        },
        None,
    )
    .await
    .unwrap();
    let log = v.log_handle();
    let (relay_addr, relay_task) = relay(vehicle_addr, log.clone(), CAP_BYTES_PER_S, RUN_LIMIT).await;

    let calibrator = Arc::new(loopback_ground_station(relay_addr, None).await.unwrap());
    // 60 s of the vehicle's time: the first window after the requests shows the shortfall, the
    // next ones run at the fitted rates.
    let stop_log = log.clone();
    let stop = async move {
        loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if stop_log.lock().unwrap().sim_time_s >= 60.0 {
                return;
            }
        }
    };
    let options = RunOptions {
        input: "slow link".to_string(),
        session: SessionConfig {
            write_mode: WriteMode::Off,
            ..SessionConfig::default()
        },
        pipeline: PipelineChoice::Embedded {
            method: Method::Ml,
            noise: NoiseOverride::default(),
            latency: None,
        },
        duration: None,
        connect_timeout: Duration::from_secs(10),
        state_file: None,
        log: None,
        tlog: None,
        status_line: false,
        asker: None,
    };
    let report = tokio::time::timeout(RUN_LIMIT, driver::run(calibrator, stop, options))
        .await
        .expect("run ended within its limit")
        .expect("run succeeded");
    relay_task.abort();
    let _ = v.stop().await;

    let c = &report.session.link_capacity;
    eprintln!("{c:#?}");
    assert!(c.saturated, "{c:?}");
    // What the link carried is what the relay let through: the capacity is its cap (the radio's
    // buffer adds a little, frames of other streams fill the bucket's gaps).
    let cap = c.capacity_bytes_per_s.expect("a capacity");
    assert!(
        (0.7 * CAP_BYTES_PER_S..=1.1 * CAP_BYTES_PER_S).contains(&cap),
        "capacity {cap} vs cap {CAP_BYTES_PER_S}"
    );
    // The fitted rates fit the measured capacity with the margin, by the frame sizes the link saw:
    // attitude gave way first, the IMU keeps a rate the sampling check accepts.
    let f = c.fitted.expect("fitted rates");
    let wanted = c.wanted.expect("wanted rates");
    assert!(f.attitude_hz < wanted.attitude_hz, "{f:?} vs {wanted:?}");
    assert!(f.imu_hz >= 50.0, "{f:?}");
    assert!(c.imu_variance_factor.unwrap() <= vrwcal::diagnostics::imu_sampling::MAX_VARIANCE_FACTOR);
    // At the fitted rates the link carries what is asked for: the last window needed no more
    // than the margin of the capacity (frame sizes as received), and arrived.
    let needed = c.needed_bytes_per_s.unwrap();
    assert!(needed <= MARGIN * cap * 1.05, "needed {needed} of capacity {cap}");
    assert!(c.received_bytes_per_s.unwrap() >= 0.9 * needed, "{c:?}");
    // The streams were asked for again at the fitted rates.
    let rate = |m: &str| {
        report
            .session
            .rates
            .iter()
            .find(|r| r.message == m)
            .unwrap()
            .requested_hz
    };
    assert_eq!(rate("RAW_IMU"), f.imu_hz);
    assert_eq!(rate("ATTITUDE_QUATERNION"), f.attitude_hz);
    assert_eq!(rate("GPS_RAW_INT"), f.gps_hz);
    // The summary says what the link carries and what follows.
    let table = c.to_string();
    assert!(table.contains("too slow for the streams"), "{table}");
    assert!(
        c.notes.iter().any(|n| n.contains("the link carries about")),
        "{:?}",
        c.notes
    );
    if f.gps_hz < wanted.gps_hz {
        assert!(c.notes.iter().any(|n| n.contains("as long")), "{:?}", c.notes);
    }
    let json = serde_json::to_value(vrwcal::cli::run::summary_of(&report)).unwrap();
    assert_eq!(json["link_capacity"]["saturated"], true, "{}", json["link_capacity"]);
}
