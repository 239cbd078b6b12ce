//! Bias instability and rate random walk ([`vrwcal::imu_noise`]) on simulated stationary IMUs:
//! the Allan minimum against `allantools` (sitl/parity/allan_min_oracle.py, an independent
//! implementation), the rate random walk against the closed form σ²(τ) = S/τ + K²τ/3 of white
//! noise plus a bias random walk, and the reasons a record too short to show a term gives.

mod common;

use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use vrwcal::allan::{AllanPoint, fit_white_noise, octave_factors, overlapping_adev};
use vrwcal::imu_noise::{BiasTerm, FLICKER_FLOOR_FACTOR, bias_terms};

/// A stationary sensor at `rate` Hz: white noise of two-sided PSD `s_white`, a first-order
/// Gauss-Markov bias (σ, τ) standing in for bias instability, and a bias random walk of density
/// `k` (unit/s/√Hz: the bias's variance grows as k²·t).
fn series(n: usize, rate: f64, s_white: f64, gm: Option<(f64, f64)>, k: f64, seed: u64) -> Vec<f64> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let dt = 1.0 / rate;
    let white = Normal::new(0.0, (s_white * rate).sqrt()).unwrap();
    let unit = Normal::new(0.0, 1.0).unwrap();
    let (phi, gm_step) = gm.map_or((0.0, 0.0), |(s, tau)| {
        let phi = (-dt / tau).exp();
        (phi, s * (1.0 - phi * phi).sqrt())
    });
    let (mut b_gm, mut b_rw) = (gm.map_or(0.0, |(s, _)| s * unit.sample(&mut rng)), 0.0);
    (0..n)
        .map(|_| {
            b_gm = phi * b_gm + gm_step * unit.sample(&mut rng);
            b_rw += k * dt.sqrt() * unit.sample(&mut rng);
            9.80665 + b_gm + b_rw + white.sample(&mut rng)
        })
        .collect()
}

fn curve(y: &[f64], rate: f64) -> Vec<AllanPoint> {
    overlapping_adev(y, rate, &octave_factors(y.len())).unwrap()
}

fn terms(y: &[f64], rate: f64) -> (Vec<AllanPoint>, BiasTerm, BiasTerm) {
    let pts = curve(y, rate);
    let fit = fit_white_noise(&pts).ok();
    let (b, k) = bias_terms(&pts, fit.as_ref(), y.len() as f64 / rate);
    (pts, b, k)
}

#[test]
fn the_allan_minimum_and_the_bias_instability_read_from_it_match_allantools() {
    common::require_python_modules("allantools, numpy");
    // 5.6 h at 10 Hz: white noise (1e-6 m²/s³) and a Gauss-Markov bias (σ 2e-4 m/s², τ 200 s).
    let rate = 10.0;
    let y = series(200_000, rate, 1e-6, Some((2e-4, 200.0)), 0.0, 7);
    let (pts, b, _) = terms(&y, rate);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("series.txt");
    std::fs::write(&file, y.iter().map(|v| format!("{v:.17e}\n")).collect::<String>()).unwrap();
    let factors: Vec<String> = pts.iter().map(|p| p.m.to_string()).collect();
    let out = common::run_python(
        "sitl/parity/allan_min_oracle.py",
        &[file.as_os_str(), rate.to_string().as_ref(), factors.join(",").as_ref()],
    );
    let oracle: serde_json::Value = serde_json::from_slice(&out).unwrap();
    for (p, a) in pts.iter().zip(oracle["adev"].as_array().unwrap()) {
        let a = a.as_f64().unwrap();
        assert!(
            (p.adev / a - 1.0).abs() < 1e-9,
            "τ {}: {} vs allantools {a}",
            p.tau_s,
            p.adev
        );
    }
    let (tau, adev) = (
        oracle["min_tau_s"].as_f64().unwrap(),
        oracle["min_adev"].as_f64().unwrap(),
    );
    let value = b.value.unwrap_or_else(|| panic!("no bias instability: {:?}", b.reason));
    assert!(
        (value * FLICKER_FLOOR_FACTOR / adev - 1.0).abs() < 1e-9,
        "{value} vs {adev}/0.664"
    );
    assert_eq!(b.tau_s, Some(tau));
    // Its σ counts the clusters at τ_min: 1/√(T/τ).
    let rel = b.std.unwrap() / value;
    assert!((rel - (tau / 20_000.0).sqrt()).abs() < 1e-9, "{rel}");
}

#[test]
fn rate_random_walk_is_read_on_the_plus_half_slope_within_its_cluster_count() {
    // 5.6 h at 10 Hz, white 1e-6 m²/s³ and a bias random walk K = 1e-5 m/s³/√Hz: the curves
    // cross at τ = √(3S)/K = 173 s, the +1/2 line is clean from ~700 s to the longest τ (~5 000 s).
    // An Allan point at τ has about T/τ independent clusters (7-28 here), so a single record's
    // K scatters by 10-20 %; over four seeds the mean must be within 3 of its standard errors
    // (the seeds' own spread), and a K read without the √3 of σ² = K²τ/3 (1.73×) fails it.
    let (rate, k_true) = (10.0, 1e-5);
    let ks: Vec<f64> = (0..4u64)
        .map(|seed| {
            let y = series(200_000, rate, 1e-6, None, k_true, 20 + seed);
            let (_, b, k) = terms(&y, rate);
            // White plus random walk has a minimum, which B reports (the definition, not a
            // flicker floor): it is where the curves cross.
            let tau_b = b.tau_s.unwrap_or_else(|| panic!("seed {seed}: {b:?}"));
            assert!((50.0..=800.0).contains(&tau_b), "{b:?}");
            let v = k.value.unwrap_or_else(|| panic!("seed {seed}: {:?}", k.reason));
            assert!(k.tau_s.unwrap() >= tau_b, "{k:?}");
            // Each record within 3 of its own reported σ.
            let z = (v - k_true) / k.std.unwrap();
            assert!(
                z.abs() < 3.0,
                "seed {seed}: K {v:.3e} ± {:.1e} ({z:.1} σ)",
                k.std.unwrap()
            );
            v / k_true
        })
        .collect();
    let mean = ks.iter().sum::<f64>() / ks.len() as f64;
    let sd = (ks.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / (ks.len() - 1) as f64).sqrt();
    eprintln!("K / truth per seed {ks:?}: mean {mean:.3}, sd {sd:.3}");
    let se = (sd / (ks.len() as f64).sqrt()).max(0.03);
    assert!((mean - 1.0).abs() < 3.0 * se, "K / truth {mean:.3} ± {se:.3}: {ks:?}");
    assert!(((mean * 3f64.sqrt()) - 1.0).abs() > 3.0 * se * 3f64.sqrt());
}

#[test]
fn a_record_too_short_for_the_bias_terms_says_how_long_one_must_be() {
    // 10 minutes at 100 Hz of the same sensor as above: white noise rules every τ.
    let rate = 100.0;
    let y = series(60_000, rate, 1e-6, None, 1e-5, 3);
    let (pts, b, k) = terms(&y, rate);
    let tau_last = pts.last().unwrap().tau_s;
    for t in [&b, &k] {
        assert!(t.value.is_none() && t.std.is_none(), "{t:?}");
        let why = t.reason.as_deref().unwrap();
        assert!(why.contains("is needed"), "{why}");
        // The length asked for is beyond this record.
        let secs: f64 = why
            .split("at least ")
            .nth(1)
            .and_then(|s| s.split(' ').next())
            .and_then(|s| s.parse().ok())
            .unwrap_or_else(|| panic!("no length in {why}"));
        assert!(
            secs > 4.0 * tau_last,
            "{secs} s for a record whose longest τ is {tau_last} s"
        );
    }
}

/// The live bench path gets the gyro for free: the standing fake vehicle's RAW_IMU (unfiltered
/// white noise, although it advertises INS_ACCEL_FILTER 20 Hz: its samples say so, and nothing is
/// corrected) through [`vrwcal::at_rest::LiveAtRest`], as `vrwcal run --at-rest` feeds it. The
/// truth of the gyro is S_g plus the 1 mrad/s rounding's LSB²/(12·rate). Measured over seeds 1-8
/// (24 axes): zero-rate S_g 0.96-1.06× (relative σ 2.6 %), Allan 0.988-1.016×.
#[test]
fn the_standing_fake_vehicles_gyro_white_noise_comes_out_of_the_live_calibration() {
    use vrwcal::at_rest::{AtRestEstimator, LiveAtRest, StopRule};
    use vrwcal::link::fake_vehicle::{FakeVehicleConfig, generate};
    use vrwcal::params::Autopilot;
    let config = FakeVehicleConfig {
        stationary: true,
        seed: 4,
        ..FakeVehicleConfig::default()
    };
    let rate = 100.0;
    let header = mavlink::MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let calibrate = |config: &FakeVehicleConfig| {
        let mut live = LiveAtRest::new(Autopilot::Ardupilot, "fake", StopRule::default());
        for (boot_us, msg) in generate(config, rate, 300.0) {
            live.push_message(1_700_000_000_000_000 + boot_us, &header, &msg);
        }
        live
    };
    let live = calibrate(&config);
    let (r, _warnings) = live.finish();
    let r = r.unwrap();
    assert_eq!(r.estimator, AtRestEstimator::CovarianceMatching);
    let check = r.accel_filter.as_ref().expect("ArduPilot's default model is checked");
    assert!(!check.applied, "{check:?}");
    let g = r.gyro.as_ref().unwrap_or_else(|| panic!("{:?}", r.gyro_reason));
    for j in 0..3 {
        let truth = config.gyro_s_g_rad2ps[j] + 1e-6 / (12.0 * rate);
        let z = (g.s_g[j] - truth) / g.s_g_std[j];
        eprintln!(
            "gyro {j}: {:.4}× truth ({z:+.2} σ, rel σ {:.3})",
            g.s_g[j] / truth,
            g.s_g_std[j] / g.s_g[j]
        );
        assert!(z.abs() < 3.0, "axis {j}: {} ± {} vs {truth}", g.s_g[j], g.s_g_std[j]);
        assert!(g.s_g_std[j] / g.s_g[j] <= 0.05);
        let allan = g.allan_s_g[j].unwrap();
        assert!((allan / truth - 1.0).abs() < 0.10, "axis {j}: Allan {allan} vs {truth}");
    }
    assert!(!g.filter.as_ref().unwrap().applied);
    // The table names the gyro and the EKF parameters it implies, as floors.
    let table = r.to_string();
    assert!(
        table.contains("gyro x: S_g") && table.contains("EK3_GYRO_P_NSE"),
        "{table}"
    );
    assert!(table.contains("never written"), "{table}");
}
