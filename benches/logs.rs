//! Throughput of the DataFlash reader, alone and with every record turned into ingestion events,
//! on an in-memory log of 60 s of a current-format ArduPilot log: two IMUs at 400 Hz, ATT at
//! 50 Hz, GPS + GPA at 5 Hz (≈ 52 000 records, 2.5 MB). The side-by-side with pymavlink's
//! DFReader on a 30-minute log is in docs/performance.md.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;

use vrwcal::logs::LogOptions;
use vrwcal::logs::ardupilot::DataflashEvents;
use vrwcal::logs::dataflash::{DataflashReader, Item};

/// Appends a FMT record.
fn fmt(out: &mut Vec<u8>, type_id: u8, name: &str, format: &str, labels: &str, len: u8) {
    out.extend_from_slice(&[0xA3, 0x95, 0x80, type_id, len]);
    let mut field = |s: &str, n: usize| {
        let mut b = s.as_bytes().to_vec();
        b.resize(n, 0);
        out.extend_from_slice(&b);
    };
    field(name, 4);
    field(format, 16);
    field(labels, 64);
}

fn log_60s() -> Vec<u8> {
    let mut out = Vec::with_capacity(3 << 20);
    fmt(&mut out, 0x80, "FMT", "BBnNZ", "Type,Length,Name,Format,Labels", 89);
    fmt(
        &mut out,
        0x81,
        "IMU",
        "QBffffff",
        "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ",
        3 + 8 + 1 + 24,
    );
    fmt(
        &mut out,
        0x82,
        "ATT",
        "QccccCC",
        "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw",
        3 + 8 + 12,
    );
    fmt(
        &mut out,
        0x83,
        "GPS",
        "QBBIHBcLLeffffB",
        "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U",
        3 + 48,
    );
    fmt(
        &mut out,
        0x84,
        "GPA",
        "QBCCCCfBIH",
        "TimeUS,I,VDop,HAcc,VAcc,SAcc,YAcc,VV,SMS,Delta",
        3 + 28,
    );
    for k in 0..60 * 400u64 {
        let t = 10_000_000 + k * 2500;
        for inst in 0..2u8 {
            out.extend_from_slice(&[0xA3, 0x95, 0x81]);
            out.extend_from_slice(&t.to_le_bytes());
            out.push(inst);
            for v in [0.001f32, -0.002, 0.0, 0.1 + (k % 7) as f32 * 0.01, -0.05, -9.8] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        if k % 8 == 0 {
            out.extend_from_slice(&[0xA3, 0x95, 0x82]);
            out.extend_from_slice(&t.to_le_bytes());
            for v in [0i16, 150, 0, -200] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&2000u16.to_le_bytes());
            out.extend_from_slice(&2000u16.to_le_bytes());
        }
        if k % 80 == 0 {
            out.extend_from_slice(&[0xA3, 0x95, 0x83]);
            out.extend_from_slice(&t.to_le_bytes());
            out.extend_from_slice(&[0, 3]); // I, Status
            out.extend_from_slice(&((100_000_000 + k * 2500 / 1000) as u32).to_le_bytes()); // GMS
            out.extend_from_slice(&2300u16.to_le_bytes()); // GWk
            out.push(14); // NSats
            out.extend_from_slice(&80i16.to_le_bytes()); // HDop
            out.extend_from_slice(&(302_672_000i32 + k as i32).to_le_bytes()); // Lat
            out.extend_from_slice(&(-977_431_000i32).to_le_bytes()); // Lng
            out.extend_from_slice(&15_000i32.to_le_bytes()); // Alt (cm)
            for v in [1.0f32, 45.0, -0.1, 0.0] {
                out.extend_from_slice(&v.to_le_bytes()); // Spd, GCrs, VZ, Yaw
            }
            out.push(1); // U
            out.extend_from_slice(&[0xA3, 0x95, 0x84]);
            out.extend_from_slice(&t.to_le_bytes());
            out.push(0); // I
            for v in [120u16, 30, 45, 5] {
                out.extend_from_slice(&v.to_le_bytes()); // VDop, HAcc, VAcc, SAcc (×0.01)
            }
            out.extend_from_slice(&0f32.to_le_bytes()); // YAcc
            out.push(1); // VV
            out.extend_from_slice(&0u32.to_le_bytes()); // SMS
            out.extend_from_slice(&200u16.to_le_bytes()); // Delta
        }
    }
    out
}

fn bench(c: &mut Criterion) {
    let log = log_60s();
    let mut g = c.benchmark_group("dataflash_60s_400hz_2imu");
    g.throughput(Throughput::Bytes(log.len() as u64));
    g.bench_function("records", |b| {
        b.iter(|| {
            let mut r = DataflashReader::new(black_box(&log[..]));
            let mut n = 0u64;
            while let Some(item) = r.next_item().unwrap() {
                if let Item::Record(rec) = item {
                    n += rec.payload.len() as u64;
                }
            }
            n
        })
    });
    g.bench_function("events", |b| {
        b.iter(|| DataflashEvents::new(black_box(&log[..]), LogOptions::default()).count())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
