//! Throughput and memory of the tlog reader + decoder on a real file, for the side-by-side
//! comparison with pymavlink's parse-only loop (`sitl/bench_pymavlink.py`):
//! `cargo run --release --example tlog_throughput -- FILE.tlog` prints one JSON line
//! (messages, seconds, messages_per_s, max_rss_kib).

use vrwcal::tlog::{TlogItem, TlogReader};

fn main() {
    use std::collections::BTreeMap;
    use vrwcal::ingest::decode::{DecodeOptions, Decoded, decode};

    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: tlog_throughput FILE.tlog");
        std::process::exit(2);
    };
    let file = std::fs::File::open(&path).unwrap();
    let opts = DecodeOptions::default();
    let started = std::time::Instant::now();
    let mut skipped: BTreeMap<String, u64> = BTreeMap::new();
    let (mut messages, mut events, mut rejected) = (0u64, 0u64, 0u64);
    let mut reader = TlogReader::new(file);
    for item in reader.by_ref() {
        match item.unwrap() {
            TlogItem::Record(r) => {
                messages += 1;
                match decode(&r.message, &opts) {
                    Decoded::Event(e) => {
                        std::hint::black_box(e);
                        events += 1;
                    }
                    Decoded::Rejected(_) => rejected += 1,
                    Decoded::Ignored => {}
                }
            }
            TlogItem::Skipped(s) => *skipped.entry(format!("{s:?}")).or_default() += 1,
        }
    }
    let seconds = started.elapsed().as_secs_f64();
    // Peak resident set size (KiB) from /proc (Linux only).
    let max_rss_kib: Option<u64> = std::fs::read_to_string("/proc/self/status").ok().and_then(|s| {
        s.lines()
            .find(|l| l.starts_with("VmHWM:"))
            .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
    });
    println!(
        "{}",
        serde_json::json!({
            "file": path,
            "bytes": reader.bytes_read(),
            "messages": messages,
            "events": events,
            "rejected": rejected,
            "skipped": skipped,
            "seconds": seconds,
            "messages_per_s": messages as f64 / seconds,
            "max_rss_kib": max_rss_kib,
        })
    );
}
