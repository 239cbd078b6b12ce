//! Lossy links (issue 17, item 4): frames lost at random on the link must not move S_v, and the
//! summary must say what was lost.
//!
//! The oracle is outside the code under test: `sitl/make_tlog.py --drop-fraction P` (pymavlink +
//! numpy) drops frames after their sequence number was given, from its own random stream, so the
//! lossy tlog holds exactly the lossless one's frames less the dropped ones, and its truth JSON
//! counts them by message. The tolerance is the σ the lossy run reports itself.
//!
//! Why this broke (measured): a lost IMU sample was bridged by its neighbours' holds (each 1.5
//! periods) with the noise shape of the continuous white model, S_v·2p for the two periods,
//! where held white samples have 3.5·S_v·p (see `ingest::assemble::bridge`); at rest that read
//! S_v high, by 16 % on one axis (3.6 σ) on a live link that lost datagrams.

mod common;

use std::path::Path;

use common::{replay_json, simulate_log};
use serde_json::Value;

/// S_v of the stationary bench tlog the at-rest tests use (per body axis, m²/s³).
const S_V: [&str; 3] = ["3e-6", "4e-6", "6e-6"];

/// A tlog from `make_tlog.py` with `args`, replayed: (summary, truth).
fn replay(dir: &Path, name: &str, args: &[&str]) -> (Value, Value) {
    let (tlog, truth) = simulate_log("sitl/make_tlog.py", dir, name, "tlog", args);
    (replay_json(&tlog, &[] as &[&str]), truth)
}

/// (S_v, σ) per axis of `figure` (`summary["at_rest"]` or the summary itself).
fn s_v(figure: &Value) -> Vec<(f64, f64)> {
    let get = |key: &str, j: usize| match &figure[key] {
        Value::Array(a) => a[j].as_f64().unwrap(),
        Value::Object(o) => o.values().nth(j).unwrap().as_f64().unwrap(),
        other => panic!("no {key}: {other}"),
    };
    (0..3).map(|j| (get("s_v", j), get("s_v_std", j))).collect()
}

/// Asserts the lossy estimate is within `k` of its own σ of the lossless one, per axis.
fn assert_same_s_v(lossless: &[(f64, f64)], lossy: &[(f64, f64)], k: f64, what: &str) {
    for (j, ((a, _), (b, sb))) in lossless.iter().zip(lossy).enumerate() {
        let z = (b - a) / sb;
        eprintln!("{what} axis {j}: lossless {a:.4e}, lossy {b:.4e} ± {sb:.2e} ({z:+.2} σ)");
        assert!(
            z.abs() < k,
            "{what} axis {j}: lossy {b:.4e} ± {sb:.2e} vs lossless {a:.4e} ({z:+.2} σ)"
        );
    }
}

/// The summary's sequence gaps against the generator's count of dropped frames: every drop but
/// those at the very start or end of the log is seen, and the IMU's are claimed by RAW_IMU.
fn assert_gaps_counted(s: &Value, truth: &Value, in_flight: bool) {
    let gaps = &s["sequence_gaps"];
    let dropped = truth["counts"]["frames_dropped"].as_u64().unwrap();
    let imu_dropped = truth["counts"]["dropped_by_message"]["RAW_IMU"].as_u64().unwrap();
    let sender = gaps["senders"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["system_id"] == 1 && x["component_id"] == 1)
        .expect("the vehicle's sender");
    let lost = sender["lost_frames"].as_u64().unwrap();
    assert!(lost <= dropped && lost + 3 >= dropped, "lost {lost}, dropped {dropped}");
    let imu = gaps["streams"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["message"] == "RAW_IMU")
        .expect("RAW_IMU stream");
    let imu_lost = imu["lost_frames"].as_u64().unwrap();
    assert!(
        imu_lost <= imu_dropped && imu_lost as f64 >= 0.98 * imu_dropped as f64,
        "RAW_IMU lost {imu_lost}, dropped {imu_dropped}"
    );
    assert_eq!(imu["not_sent"], 0);
    // In flight, the assembler bridged the same samples (it sees them on the IMU's time grid;
    // at rest the in-flight pipeline integrates nothing: the vehicle is landed).
    if in_flight {
        let bridged = gaps["imu_bridged_samples"].as_u64().unwrap();
        assert!(
            bridged.abs_diff(imu_dropped) <= 3,
            "bridged {bridged}, dropped {imu_dropped}"
        );
    }
}

#[test]
fn two_percent_loss_at_rest_gives_the_lossless_s_v_within_its_sigma() {
    let dir = tempfile::tempdir().unwrap();
    for seed in ["3", "8"] {
        let base = [
            &["--stationary", "--duration-s", "300", "--imu-rate-hz", "100", "--s-v"][..],
            &S_V[..],
            &["--seed", seed][..],
        ]
        .concat();
        let (lossless, _) = replay(dir.path(), &format!("rest{seed}"), &base);
        let lossy_args = [&base[..], &["--drop-fraction", "0.02"][..]].concat();
        let (lossy, truth) = replay(dir.path(), &format!("rest{seed}_lossy"), &lossy_args);
        assert_same_s_v(
            &s_v(&lossless["at_rest"]),
            &s_v(&lossy["at_rest"]),
            1.0,
            &format!("at rest, seed {seed}"),
        );
        assert_gaps_counted(&lossy, &truth, false);
        assert_eq!(lossless["sequence_gaps"]["senders"][0]["lost_frames"], 0);
    }
}

#[test]
fn two_percent_loss_in_flight_gives_the_lossless_s_v_within_its_sigma() {
    let dir = tempfile::tempdir().unwrap();
    // Precise feedback (2 mm, 2 mm/s at 10 Hz) so that σ is small enough to see a loss bias.
    let base = [
        "--duration-s",
        "300",
        "--imu-rate-hz",
        "100",
        "--seed",
        "5",
        "--feedback",
        "local",
        "--feedback-rate-hz",
        "10",
        "--pos-std",
        "0.002",
        "--vel-std",
        "0.002",
        "--s-v",
        "4e-4",
        "4e-4",
        "4e-4",
    ];
    let (lossless, _) = replay(dir.path(), "flight", &base);
    let lossy_args = [&base[..], &["--drop-fraction", "0.02"][..]].concat();
    let (lossy, truth) = replay(dir.path(), "flight_lossy", &lossy_args);
    assert_same_s_v(&s_v(&lossless), &s_v(&lossy), 1.0, "in flight");
    assert_gaps_counted(&lossy, &truth, true);
}

/// The table names the loss (only when there is one).
#[test]
fn the_table_says_what_the_link_lost() {
    let dir = tempfile::tempdir().unwrap();
    let args = [
        "--stationary",
        "--duration-s",
        "60",
        "--drop-fraction",
        "0.05",
        "--seed",
        "2",
    ];
    let (tlog, _) = simulate_log("sitl/make_tlog.py", dir.path(), "t", "tlog", &args);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vrwcal"))
        .arg("replay")
        .arg(&tlog)
        .output()
        .expect("vrwcal runs");
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{table}");
    let line = table
        .lines()
        .find(|l| l.starts_with("link loss:"))
        .expect("a link-loss line");
    assert!(line.contains("sender 1/1 lost"), "{line}");
    assert!(line.contains("RAW_IMU"), "{line}");
    assert!(line.contains("IMU samples bridged"), "{line}");
}
