// Shared by `fuzz/fuzz_targets/tlog_decode.rs` (cargo-fuzz) and `tests/tlog.rs` (stable CI), via
// `include!`, so both exercise exactly the same checks.

/// A `Read` that returns 1-7 bytes per call, sizes drawn from the input itself (both fuzz bodies
/// read every input whole and in these chunks).
#[allow(dead_code)]
struct Chunks<'a> {
    data: &'a [u8],
    state: u32,
}

impl std::io::Read for Chunks<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.state = self.state.wrapping_mul(1_103_515_245).wrapping_add(12_345);
        let n = (1 + (self.state >> 16) as usize % 7)
            .min(buf.len())
            .min(self.data.len());
        buf[..n].copy_from_slice(&self.data[..n]);
        self.data = &self.data[n..];
        Ok(n)
    }
}

/// The fuzz body for the .tlog reader and the decoder: any bytes, read whole and in 1-7 byte
/// chunks, must give the same items, account for every byte, decode without panicking, and never
/// panic anywhere.
#[allow(dead_code)] // each includer uses one of the bodies
pub fn tlog_fuzz_body(data: &[u8]) {
    use vrwcal::ingest::decode::{DecodeOptions, decode};
    use vrwcal::tlog::{TlogItem, TlogReader};

    let options = [
        DecodeOptions::default(),
        DecodeOptions {
            raw_imu_scale_mps2_per_lsb: Some(1.0 / 2048.0),
            raw_imu_is_milli_g: false,
            accel_limit_mps2: 78.45,
            unix_time_at_boot_us: Some(1_600_000_000_000_000),
        },
    ];
    // Debug strings compare NaN payloads as equal, which `PartialEq` on f32 fields does not.
    let mut whole = Vec::new();
    let mut reader = TlogReader::new(data);
    for item in reader.by_ref() {
        let item = item.expect("reading a slice cannot fail");
        if let TlogItem::Record(record) = &item {
            for opts in &options {
                let _ = decode(&record.message, opts);
            }
        }
        whole.push(format!("{item:?}"));
    }
    assert_eq!(reader.bytes_consumed(), data.len() as u64);

    let seed = data
        .iter()
        .take(4)
        .fold(7u32, |s, &b| s.wrapping_mul(31) ^ u32::from(b));
    let chunked: Vec<String> = TlogReader::new(Chunks { data, state: seed })
        .map(|item| format!("{:?}", item.expect("reading a slice cannot fail")))
        .collect();
    assert_eq!(whole, chunked);
}

/// The fuzz body for the onboard-log readers: any bytes through the DataFlash reader (whole and
/// in 1-7 byte chunks, which must agree and account for every byte), its event conversion, the
/// ULog visitor and its event conversion, and content detection; nothing may panic.
#[allow(dead_code)] // each includer uses one of the bodies
pub fn logs_fuzz_body(data: &[u8]) {
    use std::io::Read;

    use vrwcal::logs::ardupilot::DataflashEvents;
    use vrwcal::logs::dataflash::{DataflashReader, Item};
    use vrwcal::logs::{LogOptions, detect_bytes, px4, ulog};

    fn describe<R: Read>(mut r: DataflashReader<R>) -> (Vec<String>, u64) {
        let mut out = Vec::new();
        while let Some(item) = r.next_item().expect("reading a slice cannot fail") {
            out.push(match item {
                Item::Record(rec) => {
                    let values: Vec<String> = (0..rec.format.fields.len())
                        .map(|i| format!("{:?}", rec.value(i)))
                        .collect();
                    format!("{} {:?} {}", rec.format.name, rec.time_us(), values.join(","))
                }
                Item::Skipped { reason, bytes } => format!("skip {reason:?} {bytes}"),
            });
        }
        (out, r.bytes_consumed())
    }

    let _ = detect_bytes(data);
    let (whole, consumed) = describe(DataflashReader::new(data));
    assert_eq!(consumed, data.len() as u64);
    let seed = data
        .iter()
        .take(4)
        .fold(7u32, |s, &b| s.wrapping_mul(31) ^ u32::from(b));
    let (chunked, _) = describe(DataflashReader::new(Chunks { data, state: seed }));
    assert_eq!(whole, chunked);
    for imu_instance in [0, 1] {
        let options = LogOptions { imu_instance, stop_after_us: None };
        for item in DataflashEvents::new(data, options) {
            let _ = item.expect("reading a slice cannot fail");
        }
        let _ = px4::read_ulog(std::io::Cursor::new(data), &options, &mut |_| {});
    }
    let _ = ulog::visit(std::io::Cursor::new(data), &mut |_| {});
}
