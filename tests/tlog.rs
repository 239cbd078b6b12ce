//! .tlog reader and writer: round trips, chunked input, corruption, parity with the `mavlink`
//! crate's and pymavlink's parsers, and a hand-written byte fixture.

mod common;
use common::{Lcg, mutate};
use std::io::{self, Read};

use mavlink::dialects::ardupilotmega::{
    ATTITUDE_QUATERNION_DATA, GPS_RAW_INT_DATA, GpsFixType, HEARTBEAT_DATA, MavAutopilot, MavMessage, MavModeFlag,
    MavState, MavType, ODOMETRY_DATA, RAW_IMU_DATA,
};
use mavlink::{MavHeader, MavlinkVersion, Message};
use vrwcal::tlog::{TlogItem, TlogReader, TlogRecord, TlogSkip, TlogWriter};

// The fuzz target's body, shared so CI exercises it on stable without cargo-fuzz.
include!("../fuzz/fuzz_body.rs");

/// 2023-11-14T22:13:20Z in µs since the Unix epoch.
const T0_UNIX_US: u64 = 1_700_000_000_000_000;

fn header(seq: u8) -> MavHeader {
    MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: seq,
    }
}

/// Message `i` of a mixed stream; `v1` leaves MAVLink 2 extension fields at zero (MAVLink 1
/// frames cannot carry them) and uses no message id above 255.
fn mixed_message(i: u32, v1: bool) -> MavMessage {
    let t_us = 1_000_000 + u64::from(i) * 10_000;
    match i % 5 {
        0 | 3 => MavMessage::RAW_IMU(RAW_IMU_DATA {
            time_usec: t_us,
            xacc: (i % 200) as i16 - 100,
            yacc: 7,
            zacc: -1000,
            xgyro: 1,
            ygyro: -2,
            zgyro: 3,
            xmag: 200,
            ymag: -50,
            zmag: 400,
            id: if v1 { 0 } else { 1 },
            temperature: if v1 { 0 } else { 4500 },
        }),
        1 => MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
            time_boot_ms: (t_us / 1000) as u32,
            q1: 0.9,
            q2: 0.1,
            q3: -0.2,
            q4: 0.3,
            ..Default::default()
        }),
        2 if !v1 && i % 10 == 2 => MavMessage::ODOMETRY(ODOMETRY_DATA {
            time_usec: t_us,
            x: 1.0,
            y: 2.0,
            z: -3.0,
            q: [1.0, 0.0, 0.0, 0.0],
            ..Default::default()
        }),
        2 => MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            time_usec: t_us,
            lat: 302_672_000 + i as i32,
            lon: -977_431_000,
            alt: 150_000,
            eph: 120,
            epv: 180,
            vel: 250,
            cog: 9000,
            fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
            satellites_visible: 12,
            h_acc: if v1 { 0 } else { 1500 },
            v_acc: if v1 { 0 } else { 2500 },
            vel_acc: if v1 { 0 } else { 300 },
            ..Default::default()
        }),
        _ => MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 4,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
    }
}

/// A tlog of `n` mixed records; returns the bytes and each record's byte range.
fn make_tlog(n: u32, version: MavlinkVersion) -> (Vec<u8>, Vec<std::ops::Range<usize>>) {
    let mut w = TlogWriter::new(Vec::new());
    let mut ranges = Vec::new();
    let mut start = 0;
    for i in 0..n {
        let msg = mixed_message(i, version == MavlinkVersion::V1);
        w.write(T0_UNIX_US + u64::from(i) * 10_000, &header(i as u8), &msg, version)
            .unwrap();
        let end = w.get_ref().len();
        ranges.push(start..end);
        start = end;
    }
    (w.into_inner(), ranges)
}

fn read_all<R: Read>(r: R) -> Vec<TlogItem> {
    TlogReader::new(r).map(|item| item.unwrap()).collect()
}

fn records(items: &[TlogItem]) -> Vec<&TlogRecord> {
    items
        .iter()
        .filter_map(|item| match item {
            TlogItem::Record(r) => Some(r),
            TlogItem::Skipped(_) => None,
        })
        .collect()
}

fn skips(items: &[TlogItem]) -> Vec<TlogSkip> {
    items
        .iter()
        .filter_map(|item| match item {
            TlogItem::Skipped(s) => Some(*s),
            TlogItem::Record(_) => None,
        })
        .collect()
}

/// A `Read` that hands out 1-7 bytes per call (sizes from a seeded generator).
struct Chunky<'a> {
    data: &'a [u8],
    rng: Lcg,
}
impl Read for Chunky<'_> {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let n = (1 + self.rng.below(7) as usize).min(buf.len()).min(self.data.len());
        buf[..n].copy_from_slice(&self.data[..n]);
        self.data = &self.data[n..];
        Ok(n)
    }
}

fn assert_round_trip(version: MavlinkVersion) {
    let n = 500;
    let (bytes, _) = make_tlog(n, version);
    let items = read_all(&bytes[..]);
    assert!(skips(&items).is_empty(), "{:?}", skips(&items));
    let recs = records(&items);
    assert_eq!(recs.len(), n as usize);
    for (i, r) in recs.iter().enumerate() {
        let i = i as u32;
        assert_eq!(r.unix_us, T0_UNIX_US + u64::from(i) * 10_000);
        assert_eq!(r.header, header(i as u8));
        assert_eq!(r.message, mixed_message(i, version == MavlinkVersion::V1));
    }
}

#[test]
fn round_trip_v1() {
    assert_round_trip(MavlinkVersion::V1);
}

#[test]
fn round_trip_v2() {
    assert_round_trip(MavlinkVersion::V2);
}

#[test]
fn round_trip_signed_v2_and_mixed_versions() {
    let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new([42u8; 32], 3, true, false));
    let mut w = TlogWriter::new(Vec::new());
    let mut expected = Vec::new();
    for i in 0..300u32 {
        let unix_us = T0_UNIX_US + u64::from(i) * 1000;
        let msg = mixed_message(i, i % 3 == 1);
        match i % 3 {
            0 => w.write_signed(unix_us, &header(i as u8), &msg, &signing),
            1 => w.write(unix_us, &header(i as u8), &msg, MavlinkVersion::V1),
            _ => w.write(unix_us, &header(i as u8), &msg, MavlinkVersion::V2),
        }
        .unwrap();
        expected.push((unix_us, msg));
    }
    let bytes = w.into_inner();
    // Signed frames really are signed: flag set, 13 trailing bytes.
    assert_eq!(bytes[8], 0xFD);
    assert_eq!(bytes[10] & 0x01, 0x01);
    let items = read_all(&bytes[..]);
    assert!(skips(&items).is_empty());
    let recs = records(&items);
    assert_eq!(recs.len(), expected.len());
    for (r, (unix_us, msg)) in recs.iter().zip(&expected) {
        assert_eq!(r.unix_us, *unix_us);
        assert_eq!(&r.message, msg);
    }
}

#[test]
fn round_trip_32_bit_system_id() {
    let h = MavHeader {
        system_id: 70_000,
        component_id: 9,
        sequence: 200,
    };
    let mut w = TlogWriter::new(Vec::new());
    w.write(T0_UNIX_US, &h, &mixed_message(0, false), MavlinkVersion::V2)
        .unwrap();
    let items = read_all(&w.into_inner()[..]);
    assert_eq!(records(&items)[0].header, h);
}

#[test]
fn v1_rejects_ids_it_cannot_carry() {
    let mut w = TlogWriter::new(Vec::new());
    let odometry = mixed_message(2, false);
    assert_eq!(odometry.message_id(), 331);
    let err = w
        .write(T0_UNIX_US, &header(0), &odometry, MavlinkVersion::V1)
        .unwrap_err();
    assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
    let big_sys = MavHeader {
        system_id: 300,
        ..header(0)
    };
    let err = w
        .write(T0_UNIX_US, &big_sys, &mixed_message(0, true), MavlinkVersion::V1)
        .unwrap_err();
    assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
    assert!(w.into_inner().is_empty());
}

#[test]
fn small_chunks_give_the_same_items() {
    let (mut bytes, ranges) = make_tlog(400, MavlinkVersion::V2);
    // Some corruption too, so the resynchronisation path is chunked as well.
    bytes[ranges[50].start + 15] ^= 0x55;
    let garbage: Vec<u8> = (0..37u8).map(|b| b.wrapping_mul(91)).collect();
    bytes.splice(ranges[200].start..ranges[200].start, garbage);
    let whole = read_all(&bytes[..]);
    for seed in 0..5 {
        let chunked = read_all(Chunky {
            data: &bytes,
            rng: Lcg(seed),
        });
        assert_eq!(chunked, whole, "seed {seed}");
    }
    assert_eq!(records(&whole).len(), 399);
}

#[test]
fn truncated_last_frame_is_reported_at_every_cut() {
    let (bytes, ranges) = make_tlog(20, MavlinkVersion::V2);
    let last = ranges.last().unwrap().clone();
    for cut in last.start + 1..last.end {
        let items = read_all(&bytes[..cut]);
        assert_eq!(records(&items).len(), 19, "cut at {cut}");
        assert_eq!(skips(&items), vec![TlogSkip::Truncated], "cut at {cut}");
        let mut reader = TlogReader::new(&bytes[..cut]);
        reader.by_ref().for_each(drop);
        assert_eq!(reader.bytes_consumed(), cut as u64);
    }
}

#[test]
fn flipped_byte_is_bad_crc_then_the_next_frame_is_found() {
    let (bytes, ranges) = make_tlog(100, MavlinkVersion::V2);
    let r = &ranges[40];
    // Every byte of the frame after the timestamp: STX, header, payload, CRC.
    for at in r.start + 8..r.end {
        let mut bad = bytes.clone();
        bad[at] ^= 0x10;
        let items = read_all(&bad[..]);
        let recs = records(&items);
        assert_eq!(recs.len(), 99, "flip at {}", at - r.start);
        assert!(
            recs.iter().all(|rec| rec.unix_us != T0_UNIX_US + 40 * 10_000),
            "flip at {}",
            at - r.start
        );
        assert_eq!(skips(&items).len(), 1, "flip at {}", at - r.start);
        // Record 41 is the one right after the damage.
        let pos = items.iter().position(|i| matches!(i, TlogItem::Skipped(_))).unwrap();
        let TlogItem::Record(next) = &items[pos + 1] else {
            panic!("no record after the skip");
        };
        assert_eq!(next.unix_us, T0_UNIX_US + 41 * 10_000);
    }
    // A flip in the payload is reported as a bad CRC.
    let mut bad = bytes.clone();
    bad[r.start + 8 + 20] ^= 0x01;
    assert_eq!(skips(&read_all(&bad[..])), vec![TlogSkip::BadCrc]);
}

#[test]
fn garbage_between_frames_is_skipped_once() {
    let (bytes, ranges) = make_tlog(60, MavlinkVersion::V1);
    let mut rng = Lcg(7);
    for len in [1usize, 5, 9, 50, 300, 3000] {
        let mut bad = bytes.clone();
        let garbage: Vec<u8> = (0..len).map(|_| rng.next_u32() as u8).collect();
        bad.splice(ranges[30].start..ranges[30].start, garbage);
        let items = read_all(&bad[..]);
        assert_eq!(records(&items).len(), 60, "garbage of {len}");
        assert_eq!(skips(&items).len(), 1, "garbage of {len}");
    }
    // Leading and trailing garbage too.
    let mut bad = vec![0u8; 100];
    bad.extend_from_slice(&bytes);
    bad.extend_from_slice(&[0xFD; 40]);
    let items = read_all(&bad[..]);
    assert_eq!(records(&items).len(), 60);
    assert_eq!(skips(&items).first(), Some(&TlogSkip::Garbage));
}

#[test]
fn unknown_message_id_is_skipped_and_the_stream_continues() {
    let (bytes, ranges) = make_tlog(10, MavlinkVersion::V2);
    // A well-formed MAVLink 2 frame with message id 0x0ABCDE, which no dialect defines.
    let mut unknown = (T0_UNIX_US + 45_000).to_be_bytes().to_vec();
    unknown.extend_from_slice(&[
        0xFD, // STX v2
        0x03, // payload length
        0x00, // incompat flags
        0x00, // compat flags
        0x05, // sequence
        0x01, // system id
        0x01, // component id
        0xDE, 0xBC, 0x0A, // message id, little-endian 24 bit
        0x01, 0x02, 0x03, // payload
        0x12, 0x34, // CRC (cannot be checked without the CRC_EXTRA)
    ]);
    let mut with_unknown = bytes.clone();
    with_unknown.splice(ranges[5].start..ranges[5].start, unknown.clone());
    let items = read_all(&with_unknown[..]);
    assert_eq!(records(&items).len(), 10);
    assert_eq!(skips(&items), vec![TlogSkip::UnknownMessage]);
    // Also as the very last record.
    let mut at_end = bytes;
    at_end.extend_from_slice(&unknown);
    assert_eq!(skips(&read_all(&at_end[..])), vec![TlogSkip::UnknownMessage]);
}

#[test]
fn frame_count_agrees_with_the_mavlink_crate_parser() {
    // Mixed v1, v2 and signed v2 frames.
    let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new([1u8; 32], 0, true, true));
    let mut w = TlogWriter::new(Vec::new());
    for i in 0..2000u32 {
        let unix_us = T0_UNIX_US + u64::from(i) * 5000;
        match i % 7 {
            0 => w.write_signed(unix_us, &header(i as u8), &mixed_message(i, false), &signing),
            1 | 4 => w.write(unix_us, &header(i as u8), &mixed_message(i, true), MavlinkVersion::V1),
            _ => w.write(unix_us, &header(i as u8), &mixed_message(i, false), MavlinkVersion::V2),
        }
        .unwrap();
    }
    let tlog = w.into_inner();
    let ours = read_all(&tlog[..]);
    assert!(skips(&ours).is_empty());

    // Strip the timestamps, so the crate's stream parser sees only frames.
    let mut frames = Vec::new();
    let mut at = 0;
    while at < tlog.len() {
        let stx = tlog[at + 8];
        let len = usize::from(tlog[at + 9]);
        let frame_len = if stx == 0xFE {
            8 + len
        } else {
            12 + len + if tlog[at + 10] & 1 != 0 { 13 } else { 0 }
        };
        frames.extend_from_slice(&tlog[at + 8..at + 8 + frame_len]);
        at += 8 + frame_len;
    }
    let theirs = crate_parser_messages(&frames);
    assert_eq!(theirs.len(), records(&ours).len());
    for (r, (h, m)) in records(&ours).iter().zip(&theirs) {
        assert_eq!(&r.header, h);
        assert_eq!(&r.message, m);
    }
}

/// Everything the `mavlink` crate's own reader parses from a frame stream (no timestamps).
fn crate_parser_messages(frames: &[u8]) -> Vec<(MavHeader, MavMessage)> {
    let mut reader = mavlink::MavlinkReader::new(frames);
    let mut out = Vec::new();
    loop {
        match reader.read_any_message::<MavMessage>() {
            Ok(hm) => out.push(hm),
            Err(mavlink::error::MessageReadError::Io(_)) => break,
            Err(_) => {}
        }
    }
    out
}

#[test]
fn real_ardupilot_log_matches_pymavlink() {
    // tests/fixtures/tlog/README.md: pymavlink 2.4.50 reads 1426 messages from this file.
    let bytes = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/tlog/rust-mavlink-log.tlog"
    ))
    .unwrap();
    let items = read_all(&bytes[..]);
    assert!(skips(&items).is_empty(), "{:?}", skips(&items));
    let recs = records(&items);
    assert_eq!(recs.len(), 1426);
    let count = |name: &str| recs.iter().filter(|r| r.message.message_name() == name).count();
    assert_eq!(count("RAW_IMU"), 37);
    assert_eq!(count("SCALED_IMU2"), 37);
    assert_eq!(count("GPS_RAW_INT"), 37);
    assert_eq!(count("ATTITUDE"), 36);
    assert_eq!(count("GLOBAL_POSITION_INT"), 36);
    assert_eq!(count("HEARTBEAT"), 46);
    // Timestamps are monotone wall-clock µs.
    assert!(recs.windows(2).all(|w| w[0].unix_us <= w[1].unix_us));
    assert!(recs[0].unix_us > 1_000_000_000_000_000);
}

#[test]
fn hand_written_raw_imu_v1_record() {
    #[rustfmt::skip]
    let record: [u8; 42] = [
        // Record timestamp: u64 big-endian µs since the Unix epoch = 1_700_000_000_000_000.
        0x00, 0x06, 0x0A, 0x24, 0x18, 0x1E, 0x40, 0x00,
        0xFE,       // STX: MAVLink 1
        0x1A,       // payload length: 26
        0x07,       // sequence: 7
        0x01,       // system id: 1
        0x01,       // component id: 1
        0x1B,       // message id: 27 = RAW_IMU
        // Payload, little-endian, fields in wire order (largest type first):
        0x15, 0xCD, 0x5B, 0x07, 0x00, 0x00, 0x00, 0x00, // time_usec: u64 = 123_456_789
        0x0A, 0x00, // xacc: i16 = 10
        0xEC, 0xFF, // yacc: i16 = -20
        0x18, 0xFC, // zacc: i16 = -1000
        0x01, 0x00, // xgyro: i16 = 1
        0x02, 0x00, // ygyro: i16 = 2
        0x03, 0x00, // zgyro: i16 = 3
        0x64, 0x00, // xmag: i16 = 100
        0x9C, 0xFF, // ymag: i16 = -100
        0x2C, 0x01, // zmag: i16 = 300
        // CRC-16/MCRF4XX over length..payload then CRC_EXTRA 144, little-endian = 0xFC21
        // (value from pymavlink 2.4.50's raw_imu_encode(...).pack()).
        0x21, 0xFC,
    ];
    let expected = MavMessage::RAW_IMU(RAW_IMU_DATA {
        time_usec: 123_456_789,
        xacc: 10,
        yacc: -20,
        zacc: -1000,
        xgyro: 1,
        ygyro: 2,
        zgyro: 3,
        xmag: 100,
        ymag: -100,
        zmag: 300,
        id: 0,
        temperature: 0,
    });
    let items = read_all(&record[..]);
    assert_eq!(
        items,
        vec![TlogItem::Record(TlogRecord {
            unix_us: 1_700_000_000_000_000,
            header: header(7),
            message: expected.clone(),
        })]
    );
    // And the writer produces exactly these bytes.
    let mut w = TlogWriter::new(Vec::new());
    w.write(1_700_000_000_000_000, &header(7), &expected, MavlinkVersion::V1)
        .unwrap();
    assert_eq!(w.into_inner(), record);
}

#[test]
fn io_errors_surface_and_interrupts_are_retried() {
    struct Flaky<'a> {
        data: &'a [u8],
        calls: u32,
    }
    impl Read for Flaky<'_> {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            self.calls += 1;
            match self.calls {
                1 => Err(io::Error::from(io::ErrorKind::Interrupted)),
                3 => Err(io::Error::other("disk on fire")),
                _ => {
                    let n = buf.len().min(self.data.len()).min(100);
                    buf[..n].copy_from_slice(&self.data[..n]);
                    self.data = &self.data[n..];
                    Ok(n)
                }
            }
        }
    }
    let (bytes, _) = make_tlog(50, MavlinkVersion::V2);
    let mut errors = 0;
    let mut recs = 0;
    for item in TlogReader::new(Flaky { data: &bytes, calls: 0 }) {
        match item {
            Ok(TlogItem::Record(_)) => recs += 1,
            Ok(TlogItem::Skipped(s)) => panic!("unexpected skip {s:?}"),
            Err(e) => {
                assert_eq!(e.to_string(), "disk on fire");
                errors += 1;
            }
        }
    }
    assert_eq!(errors, 1);
    // After the error the reader goes on where it was.
    assert_eq!(recs, 50);
}

#[test]
fn reader_memory_is_bounded_by_its_buffer() {
    // A 40 MB stream generated on the fly never needs more than the reader's fixed buffer: the
    // reader asks for at most READ_BUFFER_BYTES per call, and reads through all of it.
    struct Endless {
        record: Vec<u8>,
        at: usize,
        left: u64,
        biggest_request: usize,
    }
    impl Read for Endless {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            self.biggest_request = self.biggest_request.max(buf.len());
            let mut n = 0;
            while n < buf.len() && self.left > 0 {
                buf[n] = self.record[self.at];
                self.at = (self.at + 1) % self.record.len();
                self.left -= 1;
                n += 1;
            }
            Ok(n)
        }
    }
    let (one, _) = make_tlog(1, MavlinkVersion::V2);
    let total = 40_000_000 / one.len() as u64 * one.len() as u64;
    let mut src = Endless {
        record: one.clone(),
        at: 0,
        left: total,
        biggest_request: 0,
    };
    let n = TlogReader::new(&mut src).count();
    assert_eq!(n as u64, total / one.len() as u64);
    assert!(src.biggest_request <= vrwcal::tlog::READ_BUFFER_BYTES);
}

#[test]
fn fuzz_body_on_random_and_mutated_inputs() {
    let mut rng = Lcg(2024);
    // Pure noise, and noise made of frame-ish bytes.
    for _ in 0..1500 {
        let len = rng.below(700) as usize;
        let alphabet_small = rng.below(2) == 0;
        let data: Vec<u8> = (0..len)
            .map(|_| {
                let b = rng.next_u32() as u8;
                if alphabet_small {
                    [0x00, 0xFE, 0xFD, 0x01, 0x06, b][rng.below(6) as usize]
                } else {
                    b
                }
            })
            .collect();
        tlog_fuzz_body(&data);
    }
    // Valid logs (v1, v2, signed) with a few mutations each.
    let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new([9u8; 32], 1, true, true));
    let mut w = TlogWriter::new(Vec::new());
    for i in 0..40u32 {
        let unix_us = T0_UNIX_US + u64::from(i) * 2000;
        match i % 3 {
            0 => w.write_signed(unix_us, &header(i as u8), &mixed_message(i, false), &signing),
            1 => w.write(unix_us, &header(i as u8), &mixed_message(i, true), MavlinkVersion::V1),
            _ => w.write(unix_us, &header(i as u8), &mixed_message(i, false), MavlinkVersion::V2),
        }
        .unwrap();
    }
    let valid = w.into_inner();
    tlog_fuzz_body(&valid);
    for _ in 0..2500 {
        tlog_fuzz_body(&mutate(&valid, &mut rng));
    }
}

/// Runs `sitl/make_tlog.py` (the independent Python vehicle); fails with the install command when
/// python3 with pymavlink and numpy is missing.
fn run_sim(args: &[&str]) -> (Vec<u8>, serde_json::Value) {
    let dir = tempfile::tempdir().unwrap();
    let (log, truth) = common::simulate_log("sitl/make_tlog.py", dir.path(), "sim", "tlog", args);
    (std::fs::read(log).unwrap(), truth)
}

#[test]
fn simulated_vehicle_log_reads_back_with_its_truth() {
    use vrwcal::ingest::decode::{DecodeOptions, Decoded, decode};
    use vrwcal::ingest::event::Event;

    let (bytes, truth) = run_sim(&[
        "--duration-s",
        "60",
        "--imu-rate-hz",
        "100",
        "--s-v",
        "1e-3",
        "2e-3",
        "4e-3",
        "--corrupt-fraction",
        "0.02",
        "--mavlink2",
        "--seed",
        "11",
    ]);
    let items = read_all(&bytes[..]);
    // Every frame the simulator wrote intact is read back; nothing it damaged is.
    let intact = truth["counts"]["intact_by_message"].as_object().unwrap();
    let recs = records(&items);
    for (name, n) in intact {
        let ours = recs.iter().filter(|r| r.message.message_name() == name).count();
        assert_eq!(ours as u64, n.as_u64().unwrap(), "{name}");
    }
    assert_eq!(
        recs.len() as u64,
        intact.values().map(|n| n.as_u64().unwrap()).sum::<u64>()
    );
    assert!(!skips(&items).is_empty());

    // The accelerometer noise, through the milli-g conversion: the true specific force is smooth
    // (changes < 0.01 m/s² per sample), so var(f[k+1] − f[k]) / 2 estimates the per-sample noise
    // variance S_j · rate. Consecutive differences are correlated (lag-1 ρ = −1/2), so the
    // estimate's relative std is √(3/N); allow 5 of them.
    let opts = DecodeOptions::default();
    let f: Vec<[f64; 3]> = recs
        .iter()
        .filter_map(|r| match decode(&r.message, &opts) {
            Decoded::Event(Event::Imu(s)) => Some(s.specific_force_body_mps2),
            _ => None,
        })
        .collect();
    let rate = truth["imu_rate_hz"].as_f64().unwrap();
    for axis in 0..3 {
        // A damaged frame only widens a difference to two sample periods: still smooth.
        let d: Vec<f64> = f.windows(2).map(|w| w[1][axis] - w[0][axis]).collect();
        let n = d.len() as f64;
        let mean = d.iter().sum::<f64>() / n;
        let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) / 2.0;
        let s_v = truth["s_v_body_m2ps3"][axis].as_f64().unwrap();
        let expected = s_v * rate + truth["accel_quantisation_psd_m2ps3"].as_f64().unwrap() * rate;
        let tol = 5.0 * (3.0 / n).sqrt();
        assert!(
            (var / expected - 1.0).abs() < tol,
            "axis {axis}: {var} vs {expected} (tol {tol})"
        );
    }
}

#[test]
fn resync_survives_a_clock_jump_and_a_damaged_timestamp() {
    // Regression guard: the resync window is relative to the last good timestamp, which a clock
    // jump moves and a damaged timestamp (no CRC covers it) corrupts; neither may lose the rest
    // of the file.
    let (bytes, ranges) = make_tlog(60, MavlinkVersion::V2);

    // The logger's clock jumps 10 days forward at record 30, whose frame is also damaged.
    let mut jumped = Vec::new();
    for (i, r) in ranges.iter().enumerate() {
        let mut rec = bytes[r.clone()].to_vec();
        if i >= 30 {
            let ts = u64::from_be_bytes(rec[..8].try_into().unwrap()) + 10 * 86_400_000_000;
            rec[..8].copy_from_slice(&ts.to_be_bytes());
        }
        if i == 30 {
            rec[20] ^= 0x40;
        }
        jumped.extend_from_slice(&rec);
    }
    let items = read_all(&jumped[..]);
    assert_eq!(records(&items).len(), 59);
    // Its timestamp is a day off the last good one, so it does not look like a record: Garbage.
    assert_eq!(skips(&items), vec![TlogSkip::Garbage]);

    // Record 20's timestamp is damaged (its frame still checks) and record 21's frame is too.
    let mut bad = bytes.clone();
    bad[ranges[20].start] ^= 0x7F;
    bad[ranges[21].start + 20] ^= 0x01;
    let items = read_all(&bad[..]);
    assert_eq!(records(&items).len(), 59);
    // Judged against the damaged timestamp, record 21 does not look like a record either.
    assert_eq!(skips(&items), vec![TlogSkip::Garbage]);
    // Chunked input agrees.
    assert_eq!(
        read_all(Chunky {
            data: &bad,
            rng: Lcg(3)
        }),
        items
    );
}
