//! A DataFlash log and the telemetry log of the same flight give the same estimate.
//!
//! `sitl/parity/make_bin.py` writes a simulated onboard log with known truth (both the current and
//! the 2014 record formats); `sitl/bin_to_tlog.py` turns it into the .tlog a ground station would
//! have recorded, reading it with pymavlink's DFReader and writing with pymavlink's encoder, so
//! neither side of the comparison is vrwcal's own reader. `vrwcal replay` of the .bin must see at
//! least the IMU samples of the .tlog and land on the same horizontal S_v. The two are the same
//! samples, except that GPS_RAW_INT carries no vertical velocity, so the .tlog's estimate has a
//! little less information; they are compared within three combined standard errors (they are
//! strongly correlated, so a real difference such as a unit or time-base error in either reader,
//! a factor of 10 or 100 in S_v, is far outside).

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
    let no_args: [&str; 0] = [];
    let (b, t) = (replay_json(&bin, &no_args), replay_json(&tlog, &no_args));
    let (nb, nt) = (
        num(&b["imu_samples"], "imu_samples"),
        num(&t["imu_samples"], "imu_samples"),
    );
    assert!(nt > 0.9 * nb, "the tlog lost IMU samples: {nt} of {nb}");
    assert!(
        nb >= nt,
        "the .bin replay saw fewer IMU samples ({nb}) than its tlog ({nt})"
    );
    for axis in ["x", "y"] {
        let (sb, st) = (num(&b["s_v"][axis], "s_v"), num(&t["s_v"][axis], "s_v"));
        let (eb, et) = (num(&b["s_v_std"][axis], "s_v_std"), num(&t["s_v_std"][axis], "s_v_std"));
        let allowed = 3.0 * eb.hypot(et);
        assert!(
            (sb - st).abs() <= allowed,
            "{style} {axis}: .bin S_v {sb:.3e} ± {eb:.1e}, .tlog {st:.3e} ± {et:.1e}"
        );
    }
}

#[test]
fn a_current_bin_and_its_tlog_give_the_same_horizontal_s_v() {
    bin_and_its_tlog_agree("current", "4");
}

#[test]
fn a_2014_bin_and_its_tlog_give_the_same_horizontal_s_v() {
    bin_and_its_tlog_agree("2014", "5");
}
