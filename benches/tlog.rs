//! Throughput of the .tlog reader, alone and with every record decoded to an ingestion event,
//! on an in-memory log of 200 000 mixed RAW_IMU / ATTITUDE_QUATERNION / GPS_RAW_INT frames
//! (MAVLink 2, 100 Hz IMU + attitude, 5 Hz GPS). Target: ≥ 20× pymavlink's parse-only loop on
//! the same data (sitl/README.md has the side-by-side measurement).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;

use mavlink::dialects::ardupilotmega::{
    ATTITUDE_QUATERNION_DATA, GPS_RAW_INT_DATA, GpsFixType, MavMessage, RAW_IMU_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use vrwcal::ingest::decode::{DecodeOptions, Decoded, decode};
use vrwcal::tlog::{TlogItem, TlogReader, TlogWriter};

const FRAMES: u64 = 200_000;

fn mixed_tlog() -> Vec<u8> {
    let mut w = TlogWriter::new(Vec::with_capacity(FRAMES as usize * 60));
    let mut written = 0u64;
    let mut tick = 0u64;
    while written < FRAMES {
        let t_us = 10_000_000 + tick * 10_000;
        let header = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: written as u8,
        };
        let imu = MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: t_us,
            xacc: (tick % 97) as i16 - 48,
            yacc: (tick % 89) as i16 - 44,
            zacc: -1000 + (tick % 13) as i16,
            ..Default::default()
        });
        let att = MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: (t_us / 1000) as u32,
            q1: 0.99,
            q2: 0.01,
            q3: -0.02,
            q4: (tick as f32 * 1e-4).sin() * 0.1,
            ..Default::default()
        });
        let mut msgs = vec![imu, att];
        if tick.is_multiple_of(20) {
            msgs.push(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                time_usec: t_us,
                fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
                lat: 302_672_000 + tick as i32,
                lon: -977_431_000,
                alt: 150_000,
                vel: 250,
                cog: 4500,
                h_acc: 800,
                v_acc: 1200,
                vel_acc: 150,
                ..Default::default()
            }));
        }
        for m in msgs {
            if written < FRAMES {
                w.write(1_700_000_000_000_000 + t_us, &header, &m, MavlinkVersion::V2)
                    .unwrap();
                written += 1;
            }
        }
        tick += 1;
    }
    w.into_inner()
}

fn tlog(c: &mut Criterion) {
    let bytes = mixed_tlog();
    let opts = DecodeOptions::default();
    let mut group = c.benchmark_group("tlog");
    group.throughput(Throughput::Elements(FRAMES));
    group.sample_size(20);
    group.bench_function("read", |b| {
        b.iter(|| {
            let n = TlogReader::new(black_box(&bytes[..]))
                .filter(|i| matches!(i, Ok(TlogItem::Record(_))))
                .count();
            assert_eq!(n as u64, FRAMES);
        })
    });
    group.bench_function("read_and_decode", |b| {
        b.iter(|| {
            let mut events = 0u64;
            for item in TlogReader::new(black_box(&bytes[..])) {
                if let Ok(TlogItem::Record(r)) = item
                    && let Decoded::Event(e) = decode(&r.message, &opts)
                {
                    black_box(e);
                    events += 1;
                }
            }
            assert_eq!(events, FRAMES);
        })
    });
    group.finish();
}

criterion_group!(benches, tlog);
criterion_main!(benches);
