//! A DataFlash log and the telemetry log of the same flight give the same estimate.
//!
//! `sitl/parity/make_bin.py` writes a simulated onboard log with known truth (both the current and
//! the 2014 record formats); `sitl/bin_to_tlog.py` turns it into the .tlog a ground station would
//! have recorded, reading it with pymavlink's DFReader and writing with pymavlink's encoder, so
//! neither side of the comparison is vrwcal's own reader. `vrwcal replay` of the .bin must see at
//! least the IMU samples of the .tlog and land on the same horizontal S_v. The two are the same
//! samples, except that GPS_RAW_INT carries no vertical velocity, so the .tlog's estimate has a
//! little less information.
//!
//! The two estimates are not independent: they come from the same samples, so they are compared
//! with the standard deviation of their difference, not with their combined standard errors (at
//! 15–100 % relative σ each, three combined ones allowed a converter or reader bias of 65–440 %).
//! The difference has a spread only through what the conversion changes; see
//! [`conversion_loss`]. Both are replayed with the white model (`--method ml`, fixed noise): the
//! default `mlx` re-estimates the GPS error model on each, which moved the estimates apart by
//! 11–14 % on the current-format flight for reasons that are no reader's.

mod common;
use common::{replay_json, run_python};

use serde_json::Value;

fn num(v: &Value, what: &str) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("{what} is not a number: {v}"))
}

fn bin_and_its_tlog_agree(style: &str, seed: &str) {
    let dir = tempfile::tempdir().unwrap();
    let bin = dir.path().join(format!("{style}.bin"));
    let tlog = dir.path().join(format!("{style}.tlog"));
    let truth = dir.path().join(format!("{style}.json"));
    run_python(
        "sitl/parity/make_bin.py",
        &[
            "--out",
            bin.to_str().unwrap(),
            "--truth-out",
            truth.to_str().unwrap(),
            "--style",
            style,
            "--duration-s",
            "300",
            "--still-s",
            "20",
            "--seed",
            seed,
        ],
    );
    run_python("sitl/bin_to_tlog.py", &[bin.to_str().unwrap(), tlog.to_str().unwrap()]);
    // The .bin's vertical velocity weighted out (σ 1 km/s), as the tlog has none.
    let (b, t) = (
        replay_json(&bin, &["--method", "ml", "--vel-std-v", "1000"]),
        replay_json(&tlog, &["--method", "ml"]),
    );
    let (nb, nt) = (
        num(&b["imu_samples"], "imu_samples"),
        num(&t["imu_samples"], "imu_samples"),
    );
    assert!(nt > 0.9 * nb, "the tlog lost IMU samples: {nt} of {nb}");
    assert!(
        nb >= nt,
        "the .bin replay saw fewer IMU samples ({nb}) than its tlog ({nt})"
    );
    let (eb_n, et_n) = (num(&b["epochs"], "epochs"), num(&t["epochs"], "epochs"));
    let f = conversion_loss(eb_n, et_n, nb, nt);
    for axis in ["x", "y"] {
        let (sb, st) = (num(&b["s_v"][axis], "s_v"), num(&t["s_v"][axis], "s_v"));
        let eb = num(&b["s_v_std"][axis], "s_v_std");
        // Var(Ŝ_tlog − Ŝ_bin) = σ²·f/(1 − f) for an estimate from a fraction 1 − f of the
        // information (the full-data estimate is efficient, so the difference is uncorrelated with
        // it); two-sided 99.9 %.
        let sd_diff = (eb / sb) * (f / (1.0 - f)).sqrt();
        let rel = st / sb - 1.0;
        eprintln!(
            "{style} {axis}: .bin {sb:.4e} ± {:.1} %, .tlog {st:.4e}: {:+.2} % (allowed ±{:.2} %, \
             information lost {:.2} %)",
            100.0 * eb / sb,
            100.0 * rel,
            100.0 * 3.29 * sd_diff,
            100.0 * f
        );
        assert!(
            rel.abs() <= 3.29 * sd_diff,
            "{style} {axis}: the .tlog's S_v {st:.4e} is {:+.1} % off the .bin's {sb:.4e} (± {:.1} %); \
             their difference may be ±{:.1} % (3.29 σ of the difference: {:.2} % of the information \
             differs)",
            100.0 * rel,
            100.0 * eb / sb,
            100.0 * 3.29 * sd_diff,
            100.0 * f
        );
    }
}

/// The fraction of the .bin's information on S_v that its .tlog does not hold, from what the
/// conversion legitimately changes (measured on these flights, seeds 4 and 5):
/// - samples: the .tlog's replay has 6 of 1 400 epochs and 401 of 112 000 in-air IMU samples
///   fewer (the RAW_IMU stream has 81 gaps the replay skips); the larger fraction lost, 0.43 %,
///   counts whole;
/// - quantisation, as added white noise, a loss of at most the variance it adds: GPS_RAW_INT's
///   velocity in cm/s, (0.01/√12)² against the flights' 0.05 m/s σ, 0.33 %; position in 1e-7° and
///   mm, 1e-4; RAW_IMU in milli-g, (9.81e-3)²/12 · 2.5 ms = 2e-8 m²/s³ against S_v 1e-3, 2e-5;
/// - the vertical velocity, which the .bin's replay weights out.
///
/// So f ≈ 0.8 %, and the difference's σ is σ_rel·√(f/(1 − f)) ≈ 0.088·σ_rel: ±4.5–4.8 % at
/// 3.29 σ on the current-format flight (σ_rel 16 %), ±15–30 % on the 2014 one (σ_rel 50–100 %).
/// The measured differences are 0.4–1.1 %; a 40 % bias in either reader or the converter fails
/// all four axes, and one of 5 % the current-format flight.
fn conversion_loss(epochs_bin: f64, epochs_tlog: f64, imu_bin: f64, imu_tlog: f64) -> f64 {
    let lost = (1.0 - epochs_tlog / epochs_bin).max(1.0 - imu_tlog / imu_bin).max(0.0);
    const VEL_QUANT: f64 = 0.01 * 0.01 / 12.0 / (0.05 * 0.05);
    const POS_QUANT: f64 = 1e-4;
    const IMU_QUANT: f64 = 2e-5;
    lost + VEL_QUANT + POS_QUANT + IMU_QUANT
}

#[test]
fn a_current_bin_and_its_tlog_give_the_same_horizontal_s_v() {
    bin_and_its_tlog_agree("current", "4");
}

#[test]
fn a_2014_bin_and_its_tlog_give_the_same_horizontal_s_v() {
    bin_and_its_tlog_agree("2014", "5");
}
