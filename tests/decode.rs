//! MAVLink message → ingestion event: every conversion against hand-computed SI values, and
//! every rejection reason.

use mavlink::dialects::ardupilotmega::{
    ATT_POS_MOCAP_DATA, ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, GLOBAL_POSITION_INT_DATA, GPS_RAW_INT_DATA,
    GpsFixType, HEARTBEAT_DATA, HIGHRES_IMU_DATA, HighresImuUpdatedFlags, LOCAL_POSITION_NED_DATA, MavFrame,
    MavMessage, ODOMETRY_DATA, RAW_IMU_DATA, SCALED_IMU_DATA, SCALED_IMU2_DATA, SCALED_IMU3_DATA,
    VISION_POSITION_ESTIMATE_DATA,
};
use vrwcal::ingest::decode::{DecodeOptions, Decoded, Reject, decode};
use vrwcal::ingest::event::{AttitudeSample, Event, FeedbackSample, FeedbackSource, ImuSample, ImuSource, Position};

const TOL: f64 = 1e-12;

fn ardupilot() -> DecodeOptions {
    DecodeOptions::default()
}

fn imu(msg: MavMessage) -> ImuSample {
    match decode(&msg, &ardupilot()) {
        Decoded::Event(Event::Imu(s)) => s,
        other => panic!("expected an IMU event, got {other:?}"),
    }
}

fn attitude(msg: MavMessage) -> AttitudeSample {
    match decode(&msg, &ardupilot()) {
        Decoded::Event(Event::Attitude(s)) => s,
        other => panic!("expected an attitude event, got {other:?}"),
    }
}

fn feedback(msg: MavMessage) -> FeedbackSample {
    match decode(&msg, &ardupilot()) {
        Decoded::Event(Event::Feedback(s)) => s,
        other => panic!("expected a feedback event, got {other:?}"),
    }
}

fn rejected(msg: MavMessage, opts: &DecodeOptions) -> Reject {
    match decode(&msg, opts) {
        Decoded::Rejected(r) => r,
        other => panic!("expected a rejection, got {other:?}"),
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= TOL * (1.0 + b.abs())
}

fn assert_vec(actual: [f64; 3], expected: [f64; 3]) {
    assert!(
        actual.iter().zip(&expected).all(|(a, b)| close(*a, *b)),
        "{actual:?} != {expected:?}"
    );
}

fn assert_some_vec(actual: [Option<f64>; 3], expected: [Option<f64>; 3]) {
    for (a, e) in actual.iter().zip(&expected) {
        match (a, e) {
            (Some(a), Some(e)) => assert!(close(*a, *e), "{actual:?} != {expected:?}"),
            (None, None) => {}
            _ => panic!("{actual:?} != {expected:?}"),
        }
    }
}

fn raw_imu(x: i16, y: i16, z: i16) -> RAW_IMU_DATA {
    RAW_IMU_DATA {
        time_usec: 12_345_678,
        xacc: x,
        yacc: y,
        zacc: z,
        ..Default::default()
    }
}

// ---------------------------------------------------------------- IMU

#[test]
fn raw_imu_milli_g_to_mps2() {
    let s = imu(MavMessage::RAW_IMU(raw_imu(10, -20, -1000)));
    assert_eq!(s.time_us, 12_345_678);
    assert_eq!(s.source, ImuSource::RawImu);
    // 1 milli-g = 9.80665e-3 m/s² (ArduPilot: accel·1000/GRAVITY_MSS, GRAVITY_MSS = 9.80665).
    assert_vec(s.specific_force_body_mps2, [0.0980665, -0.196133, -9.80665]);
}

#[test]
fn raw_imu_with_a_configured_scale() {
    let opts = DecodeOptions {
        raw_imu_scale_mps2_per_lsb: Some(0.01),
        raw_imu_is_milli_g: false,
        ..DecodeOptions::default()
    };
    let Decoded::Event(Event::Imu(s)) = decode(&MavMessage::RAW_IMU(raw_imu(1, 2, -1000)), &opts) else {
        panic!()
    };
    assert_vec(s.specific_force_body_mps2, [0.01, 0.02, -10.0]);
}

#[test]
fn raw_imu_without_a_scale_is_unknown_scale() {
    let opts = DecodeOptions {
        raw_imu_is_milli_g: false,
        ..DecodeOptions::default()
    };
    let msg = MavMessage::RAW_IMU(raw_imu(0, 0, -1000));
    assert_eq!(rejected(msg.clone(), &opts), Reject::UnknownScale);
    let bad_scale = DecodeOptions {
        raw_imu_scale_mps2_per_lsb: Some(f64::NAN),
        ..DecodeOptions::default()
    };
    assert_eq!(rejected(msg, &bad_scale), Reject::UnknownScale);
}

#[test]
fn raw_imu_of_a_second_imu_is_ignored() {
    let msg = MavMessage::RAW_IMU(RAW_IMU_DATA {
        id: 1,
        ..raw_imu(0, 0, -1000)
    });
    assert_eq!(decode(&msg, &ardupilot()), Decoded::Ignored);
}

#[test]
fn scaled_imus_are_milli_g_with_boot_ms() {
    let s = imu(MavMessage::SCALED_IMU(SCALED_IMU_DATA {
        time_boot_ms: 1234,
        xacc: 500,
        yacc: 0,
        zacc: -1000,
        ..Default::default()
    }));
    assert_eq!(s.time_us, 1_234_000);
    assert_eq!(s.source, ImuSource::ScaledImu);
    assert_vec(s.specific_force_body_mps2, [4.903325, 0.0, -9.80665]);

    let s = imu(MavMessage::SCALED_IMU2(SCALED_IMU2_DATA {
        time_boot_ms: 7,
        zacc: 2000,
        ..Default::default()
    }));
    assert_eq!((s.time_us, s.source), (7000, ImuSource::ScaledImu2));
    assert_vec(s.specific_force_body_mps2, [0.0, 0.0, 19.6133]);

    let s = imu(MavMessage::SCALED_IMU3(SCALED_IMU3_DATA {
        time_boot_ms: u32::MAX,
        xacc: -1,
        ..Default::default()
    }));
    // u32::MAX ms = 4 294 967 295 000 µs: no overflow in µs.
    assert_eq!(s.time_us, 4_294_967_295_000);
    assert_eq!(s.source, ImuSource::ScaledImu3);
    assert_vec(s.specific_force_body_mps2, [-0.00980665, 0.0, 0.0]);
}

#[test]
fn highres_imu_is_mps2_and_honours_fields_updated() {
    let base = HIGHRES_IMU_DATA {
        time_usec: 99_000_000,
        xacc: 0.25,
        yacc: -0.5,
        zacc: -9.75,
        fields_updated: HighresImuUpdatedFlags::from_bits_retain(0b111_111), // accel + gyro
        ..Default::default()
    };
    let s = imu(MavMessage::HIGHRES_IMU(base.clone()));
    assert_eq!(s.time_us, 99_000_000);
    assert_eq!(s.source, ImuSource::HighresImu);
    assert_vec(s.specific_force_body_mps2, [0.25, -0.5, -9.75]);
    // Only gyro fields fresh: no new accelerometer sample.
    let gyro_only = HIGHRES_IMU_DATA {
        fields_updated: HighresImuUpdatedFlags::from_bits_retain(0b111_000),
        ..base.clone()
    };
    assert_eq!(
        decode(&MavMessage::HIGHRES_IMU(gyro_only), &ardupilot()),
        Decoded::Ignored
    );
    // fields_updated = 0: a sender that does not fill it in; the sample is used.
    let unset = HIGHRES_IMU_DATA {
        fields_updated: HighresImuUpdatedFlags::from_bits_retain(0),
        ..base.clone()
    };
    assert!(matches!(
        decode(&MavMessage::HIGHRES_IMU(unset), &ardupilot()),
        Decoded::Event(Event::Imu(_))
    ));
    let nan = HIGHRES_IMU_DATA {
        yacc: f32::NAN,
        ..base.clone()
    };
    assert_eq!(rejected(MavMessage::HIGHRES_IMU(nan), &ardupilot()), Reject::NonFinite);
    let inf = HIGHRES_IMU_DATA {
        zacc: f32::NEG_INFINITY,
        ..base
    };
    assert_eq!(rejected(MavMessage::HIGHRES_IMU(inf), &ardupilot()), Reject::NonFinite);
}

#[test]
fn saturated_accelerometers_are_rejected() {
    // 16 000 mG = 156.9064 m/s² ≥ the 156.9 default limit; 15 999 mG = 156.8966 is below it.
    let opts = ardupilot();
    assert_eq!(
        rejected(MavMessage::RAW_IMU(raw_imu(16_000, 0, 0)), &opts),
        Reject::Saturated
    );
    assert!(matches!(
        decode(&MavMessage::RAW_IMU(raw_imu(-15_999, 0, 0)), &opts),
        Decoded::Event(_)
    ));
    // The ends of the i16 range are clipping, whatever the scale.
    let tiny_scale = DecodeOptions {
        raw_imu_scale_mps2_per_lsb: Some(1e-4),
        ..DecodeOptions::default()
    };
    for clipped in [i16::MAX, i16::MIN, -i16::MAX] {
        assert_eq!(
            rejected(MavMessage::RAW_IMU(raw_imu(0, clipped, 0)), &tiny_scale),
            Reject::Saturated
        );
    }
    let hi = HIGHRES_IMU_DATA {
        zacc: -160.0,
        fields_updated: HighresImuUpdatedFlags::from_bits_retain(0b111),
        ..Default::default()
    };
    assert_eq!(rejected(MavMessage::HIGHRES_IMU(hi), &opts), Reject::Saturated);
    // A lower, configured limit (8 g part).
    let eight_g = DecodeOptions {
        accel_limit_mps2: 78.45,
        ..DecodeOptions::default()
    };
    assert_eq!(
        rejected(MavMessage::RAW_IMU(raw_imu(0, 0, 8000)), &eight_g),
        Reject::Saturated
    );
}

#[test]
fn unix_epoch_time_usec_moves_onto_boot_time_when_the_boot_instant_is_known() {
    // MAVLink lets GPS_RAW_INT.time_usec be Unix time; knowing when boot time was zero aligns it.
    let boot_at = 1_700_000_000_000_000;
    let opts = DecodeOptions {
        unix_time_at_boot_us: Some(boot_at),
        ..ardupilot()
    };
    let gps = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        time_usec: boot_at + 42_000_000,
        ..gps_fix()
    });
    match decode(&gps, &opts) {
        Decoded::Event(Event::Feedback(f)) => assert_eq!(f.time_us, 42_000_000),
        other => panic!("expected a feedback event, got {other:?}"),
    }
    // A Unix time before the boot instant cannot be a time since boot.
    let early = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        time_usec: boot_at - 1,
        ..gps_fix()
    });
    assert_eq!(rejected(early, &opts), Reject::UnixTime);
}

#[test]
fn unix_epoch_time_usec_is_rejected() {
    // 2023-11-14 as µs since the Unix epoch: without the boot instant it cannot be aligned.
    let msg = MavMessage::RAW_IMU(RAW_IMU_DATA {
        time_usec: 1_700_000_000_000_000,
        ..raw_imu(0, 0, -1000)
    });
    assert_eq!(rejected(msg, &ardupilot()), Reject::UnixTime);
    let gps = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        time_usec: 1_700_000_000_000_000,
        ..gps_fix()
    });
    assert_eq!(rejected(gps, &ardupilot()), Reject::UnixTime);
}

// ---------------------------------------------------------------- attitude

/// R = Rz(yaw) Ry(pitch) Rx(roll), written out element by element.
fn zyx_matrix(roll: f64, pitch: f64, yaw: f64) -> [[f64; 3]; 3] {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    let rz = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]];
    let ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]];
    mat_mul(&mat_mul(&rz, &ry), &rx)
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// The rotation matrix of a unit quaternion (w, x, y, z).
fn quat_matrix(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [w, x, y, z] = q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

fn euler(roll: f32, pitch: f32, yaw: f32) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 500,
        roll,
        pitch,
        yaw,
        ..Default::default()
    })
}

#[test]
fn attitude_euler_to_quaternion_by_hand() {
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let right_angle = std::f32::consts::FRAC_PI_2;
    // Yaw 90°: q = (cos 45°, 0, 0, sin 45°); body forward points east.
    let s = attitude(euler(0.0, 0.0, right_angle));
    assert_eq!(s.time_us, 500_000);
    let q = s.q_body_to_ned;
    assert!(
        (q[0] - h).abs() < 1e-7 && q[1] == 0.0 && q[2] == 0.0 && (q[3] - h).abs() < 1e-7,
        "{q:?}"
    );
    let m = quat_matrix(q);
    assert!(m[0][0].abs() < 1e-7 && (m[1][0] - 1.0).abs() < 1e-7 && m[2][0].abs() < 1e-7);
    // Pitch 90° (nose up): body forward points up (NED down = −1).
    let m = quat_matrix(attitude(euler(0.0, right_angle, 0.0)).q_body_to_ned);
    assert!((m[2][0] + 1.0).abs() < 1e-7, "{m:?}");
    // Roll 90° (right wing down): body right points down.
    let m = quat_matrix(attitude(euler(right_angle, 0.0, 0.0)).q_body_to_ned);
    assert!((m[2][1] - 1.0).abs() < 1e-7, "{m:?}");
}

#[test]
fn attitude_euler_matches_the_zyx_matrix() {
    for (roll, pitch, yaw) in [(0.5f32, 0.35f32, -1.05f32), (-2.0, -1.2, 3.0), (3.1, 0.0, 0.1)] {
        let q = attitude(euler(roll, pitch, yaw)).q_body_to_ned;
        let norm: f64 = q.iter().map(|c| c * c).sum();
        assert!((norm - 1.0).abs() < 1e-12);
        let got = quat_matrix(q);
        let want = zyx_matrix(f64::from(roll), f64::from(pitch), f64::from(yaw));
        for i in 0..3 {
            for j in 0..3 {
                assert!((got[i][j] - want[i][j]).abs() < 1e-12, "{got:?} vs {want:?}");
            }
        }
    }
    assert_eq!(rejected(euler(f32::NAN, 0.0, 0.0), &ardupilot()), Reject::NonFinite);
}

fn quat_msg(q: [f32; 4]) -> MavMessage {
    MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
        time_boot_ms: 2500,
        q1: q[0],
        q2: q[1],
        q3: q[2],
        q4: q[3],
        ..Default::default()
    })
}

#[test]
fn attitude_quaternion_is_normalised_or_rejected() {
    // (0.6, 0.8, 0, 0)·1.02: norm 1.02, normalised to (0.6, 0.8, 0, 0).
    let s = attitude(quat_msg([0.612, 0.816, 0.0, 0.0]));
    assert_eq!(s.time_us, 2_500_000);
    let q = s.q_body_to_ned;
    assert!((q[0] - 0.6).abs() < 1e-7 && (q[1] - 0.8).abs() < 1e-7, "{q:?}");
    assert!(q[2] == 0.0 && q[3] == 0.0);
    let opts = ardupilot();
    assert_eq!(rejected(quat_msg([0.5, 0.0, 0.0, 0.0]), &opts), Reject::BadQuaternion);
    assert_eq!(rejected(quat_msg([0.0; 4]), &opts), Reject::BadQuaternion);
    assert_eq!(rejected(quat_msg([1.0, f32::NAN, 0.0, 0.0]), &opts), Reject::NonFinite);
}

// ---------------------------------------------------------------- feedback

fn gps_fix() -> GPS_RAW_INT_DATA {
    GPS_RAW_INT_DATA {
        time_usec: 42_000_000,
        fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
        lat: 302_672_000,
        lon: -977_431_000,
        alt: 150_250,
        eph: 120,
        epv: 180,
        vel: 100,
        cog: 9000,
        satellites_visible: 14,
        h_acc: 1500,
        v_acc: 2500,
        vel_acc: 300,
        ..Default::default()
    }
}

#[test]
fn gps_raw_int_to_si() {
    let s = feedback(MavMessage::GPS_RAW_INT(gps_fix()));
    assert_eq!(s.time_us, 42_000_000);
    assert_eq!(s.source, FeedbackSource::GpsRawInt);
    let Some(Position::Geodetic {
        lat_deg,
        lon_deg,
        alt_m,
    }) = s.position
    else {
        panic!("{:?}", s.position)
    };
    assert!(close(lat_deg, 30.2672) && close(lon_deg, -97.7431) && close(alt_m, 150.25));
    // vel 100 cm/s at course 90.00°: 1.0 m/s east, no vertical velocity.
    let v = s.vel_ned_mps;
    assert!(v[0].unwrap().abs() < 1e-15 && close(v[1].unwrap(), 1.0) && v[2].is_none());
    // h_acc/v_acc mm, vel_acc mm/s; eph/epv (DOP·100) are not used.
    assert_eq!(s.pos_std_m, Some([1.5, 1.5, 2.5]));
    assert_eq!(s.vel_std_mps, Some(0.3));

    let north = feedback(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        vel: 250,
        cog: 0,
        ..gps_fix()
    }));
    assert_some_vec(north.vel_ned_mps, [Some(2.5), Some(0.0), None]);
    let south_west = feedback(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        vel: 200,
        cog: 22_500,
        ..gps_fix()
    }));
    let s2 = std::f64::consts::SQRT_2;
    assert_some_vec(south_west.vel_ned_mps, [Some(-s2), Some(-s2), None]);
}

#[test]
fn gps_raw_int_unknown_fields_stay_unknown() {
    for (vel, cog) in [(u16::MAX, 9000), (100, u16::MAX)] {
        let s = feedback(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA { vel, cog, ..gps_fix() }));
        assert_eq!(s.vel_ned_mps, [None, None, None]);
    }
    // A MAVLink 1 frame (or an old receiver) leaves the accuracy extensions at 0.
    let s = feedback(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
        h_acc: 0,
        v_acc: 0,
        vel_acc: 0,
        ..gps_fix()
    }));
    assert_eq!((s.pos_std_m, s.vel_std_mps), (None, None));
    let half = feedback(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA { v_acc: 0, ..gps_fix() }));
    assert_eq!(half.pos_std_m, None);
}

#[test]
fn gps_raw_int_rejections() {
    let opts = ardupilot();
    for fix in [
        GpsFixType::GPS_FIX_TYPE_NO_GPS,
        GpsFixType::GPS_FIX_TYPE_NO_FIX,
        GpsFixType::GPS_FIX_TYPE_2D_FIX,
    ] {
        let msg = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            fix_type: fix,
            ..gps_fix()
        });
        assert_eq!(rejected(msg, &opts), Reject::NoFix);
    }
    for fix in [GpsFixType::GPS_FIX_TYPE_DGPS, GpsFixType::GPS_FIX_TYPE_RTK_FIXED] {
        let msg = MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            fix_type: fix,
            ..gps_fix()
        });
        assert!(matches!(decode(&msg, &opts), Decoded::Event(_)));
    }
    let out_of_range = [
        GPS_RAW_INT_DATA {
            lat: 900_000_001,
            ..gps_fix()
        },
        GPS_RAW_INT_DATA {
            lon: -1_800_000_001,
            ..gps_fix()
        },
        GPS_RAW_INT_DATA {
            vel: 30_001, // 300.01 m/s
            ..gps_fix()
        },
        GPS_RAW_INT_DATA {
            cog: 36_001,
            ..gps_fix()
        },
    ];
    for m in out_of_range {
        assert_eq!(rejected(MavMessage::GPS_RAW_INT(m), &opts), Reject::OutOfRange);
    }
}

#[test]
fn local_position_ned_to_si() {
    let s = feedback(MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: 61_000,
        x: 1.5,
        y: -2.25,
        z: -10.0,
        vx: 0.5,
        vy: -0.25,
        vz: 0.125,
    }));
    assert_eq!(s.time_us, 61_000_000);
    assert_eq!(s.source, FeedbackSource::LocalPositionNed);
    assert!(s.source.is_autopilot_filter_output());
    assert_eq!(s.position, Some(Position::Ned([1.5, -2.25, -10.0])));
    assert_eq!(s.vel_ned_mps, [Some(0.5), Some(-0.25), Some(0.125)]);
    assert_eq!((s.pos_std_m, s.vel_std_mps), (None, None));

    let opts = ardupilot();
    let far = LOCAL_POSITION_NED_DATA {
        x: 2.0e7,
        ..Default::default()
    };
    assert_eq!(rejected(MavMessage::LOCAL_POSITION_NED(far), &opts), Reject::OutOfRange);
    let fast = LOCAL_POSITION_NED_DATA {
        vx: 250.0,
        vy: 250.0,
        ..Default::default()
    };
    assert_eq!(
        rejected(MavMessage::LOCAL_POSITION_NED(fast), &opts),
        Reject::OutOfRange
    );
    let nan = LOCAL_POSITION_NED_DATA {
        vz: f32::NAN,
        ..Default::default()
    };
    assert_eq!(rejected(MavMessage::LOCAL_POSITION_NED(nan), &opts), Reject::NonFinite);
}

#[test]
fn global_position_int_to_si() {
    let s = feedback(MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: 3_000,
        lat: -338_688_000,
        lon: 1_512_093_000,
        alt: 58_000,
        relative_alt: 3_000,
        vx: 150,
        vy: -75,
        vz: -20,
        hdg: 9000,
    }));
    assert_eq!(s.time_us, 3_000_000);
    assert_eq!(s.source, FeedbackSource::GlobalPositionInt);
    assert!(s.source.is_autopilot_filter_output());
    let Some(Position::Geodetic {
        lat_deg,
        lon_deg,
        alt_m,
    }) = s.position
    else {
        panic!()
    };
    assert!(close(lat_deg, -33.8688) && close(lon_deg, 151.2093) && close(alt_m, 58.0));
    assert_some_vec(s.vel_ned_mps, [Some(1.5), Some(-0.75), Some(-0.2)]);
    let bad = GLOBAL_POSITION_INT_DATA {
        lat: 910_000_000,
        ..Default::default()
    };
    assert_eq!(
        rejected(MavMessage::GLOBAL_POSITION_INT(bad), &ardupilot()),
        Reject::OutOfRange
    );
}

fn nan_cov() -> [f32; 21] {
    let mut c = [0.0f32; 21];
    c[0] = f32::NAN;
    c
}

fn diag_cov(x: f32, y: f32, z: f32) -> [f32; 21] {
    let mut c = [0.0f32; 21];
    c[0] = x; // (x, x)
    c[6] = y; // (y, y): row 1 starts at 6
    c[11] = z; // (z, z): row 2 starts at 11
    c[1] = 0.01; // an off-diagonal term, not used
    c
}

fn odometry() -> ODOMETRY_DATA {
    ODOMETRY_DATA {
        time_usec: 5_000_000,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        x: 1.0,
        y: 2.0,
        z: -3.0,
        q: [1.0, 0.0, 0.0, 0.0],
        vx: 0.5,
        vy: -0.5,
        vz: 0.25,
        pose_covariance: diag_cov(0.04, 0.09, 0.16),
        velocity_covariance: diag_cov(0.01, 0.0025, 0.0016),
        ..Default::default()
    }
}

#[test]
fn odometry_local_ned() {
    let s = feedback(MavMessage::ODOMETRY(odometry()));
    assert_eq!(s.time_us, 5_000_000);
    assert_eq!(s.source, FeedbackSource::Odometry);
    assert_eq!(s.position, Some(Position::Ned([1.0, 2.0, -3.0])));
    assert_eq!(s.vel_ned_mps, [Some(0.5), Some(-0.5), Some(0.25)]);
    // Variances 0.04, 0.09, 0.16 m² (as f32) → 0.2, 0.3, 0.4 m.
    let std = s.pos_std_m.unwrap();
    assert!(
        std.iter().zip([0.2, 0.3, 0.4]).all(|(a, b)| (a - b).abs() < 1e-8),
        "{std:?}"
    );
    // The largest velocity variance, 0.01 m²/s² → 0.1 m/s.
    assert!((s.vel_std_mps.unwrap() - 0.1).abs() < 1e-8);

    let unknown = feedback(MavMessage::ODOMETRY(ODOMETRY_DATA {
        pose_covariance: nan_cov(),
        velocity_covariance: nan_cov(),
        ..odometry()
    }));
    assert_eq!((unknown.pos_std_m, unknown.vel_std_mps), (None, None));
}

#[test]
fn odometry_body_velocity_is_rotated_into_ned() {
    // Yaw 90°: body forward = east. 2 m/s forward, 1 m/s right → 2 east, −1 north.
    let h = std::f32::consts::FRAC_1_SQRT_2;
    let s = feedback(MavMessage::ODOMETRY(ODOMETRY_DATA {
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
        q: [h, 0.0, 0.0, h],
        vx: 2.0,
        vy: 1.0,
        vz: 0.0,
        ..odometry()
    }));
    let v = s.vel_ned_mps.map(Option::unwrap);
    assert!(
        (v[0] + 1.0).abs() < 1e-6 && (v[1] - 2.0).abs() < 1e-6 && v[2].abs() < 1e-6,
        "{v:?}"
    );
    // Unknown (NaN) velocity, or one in a frame the decoder does not know, is left out.
    let nan_vel = feedback(MavMessage::ODOMETRY(ODOMETRY_DATA {
        vx: f32::NAN,
        ..odometry()
    }));
    assert_eq!(nan_vel.vel_ned_mps, [None; 3]);
    assert_eq!(nan_vel.vel_std_mps, None);
    let flu = feedback(MavMessage::ODOMETRY(ODOMETRY_DATA {
        child_frame_id: MavFrame::MAV_FRAME_LOCAL_FLU,
        ..odometry()
    }));
    assert_eq!(flu.vel_ned_mps, [None; 3]);
}

#[test]
fn odometry_rejections() {
    let opts = ardupilot();
    let frd = ODOMETRY_DATA {
        frame_id: MavFrame::MAV_FRAME_LOCAL_FRD,
        ..odometry()
    };
    assert_eq!(rejected(MavMessage::ODOMETRY(frd), &opts), Reject::UnsupportedFrame);
    let nan = ODOMETRY_DATA {
        y: f32::NAN,
        ..odometry()
    };
    assert_eq!(rejected(MavMessage::ODOMETRY(nan), &opts), Reject::NonFinite);
    let unix = ODOMETRY_DATA {
        time_usec: 1_700_000_000_000_000,
        ..odometry()
    };
    assert_eq!(rejected(MavMessage::ODOMETRY(unix), &opts), Reject::UnixTime);
}

#[test]
fn att_pos_mocap_position_only() {
    let m = ATT_POS_MOCAP_DATA {
        time_usec: 8_000_000,
        q: [1.0, 0.0, 0.0, 0.0],
        x: -4.0,
        y: 5.0,
        z: -1.0,
        covariance: diag_cov(0.0001, 0.0004, 0.0009),
    };
    let s = feedback(MavMessage::ATT_POS_MOCAP(m.clone()));
    assert_eq!(s.time_us, 8_000_000);
    assert_eq!(s.source, FeedbackSource::AttPosMocap);
    assert_eq!(s.position, Some(Position::Ned([-4.0, 5.0, -1.0])));
    assert_eq!(s.vel_ned_mps, [None; 3]);
    let std = s.pos_std_m.unwrap();
    assert!((std[0] - 0.01).abs() < 1e-8 && (std[1] - 0.02).abs() < 1e-8);
    assert!((std[2] - 0.03).abs() < 1e-8);
    // NaN first (MAVLink's "unknown") and all zeros (extension not sent) are both unknown.
    for cov in [nan_cov(), [0.0; 21]] {
        let s = feedback(MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
            covariance: cov,
            ..m.clone()
        }));
        assert_eq!(s.pos_std_m, None);
    }
}

#[test]
fn vision_position_estimate_position_only() {
    let s = feedback(MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec: 9_500_000,
        x: 0.5,
        y: 0.25,
        z: -2.0,
        roll: 0.1,
        ..Default::default()
    }));
    assert_eq!(s.time_us, 9_500_000);
    assert_eq!(s.source, FeedbackSource::VisionPositionEstimate);
    assert_eq!(s.position, Some(Position::Ned([0.5, 0.25, -2.0])));
    assert_eq!(s.vel_ned_mps, [None; 3]);
    assert_eq!(s.pos_std_m, None);
    let far = VISION_POSITION_ESTIMATE_DATA {
        z: -1.0e8,
        ..Default::default()
    };
    assert_eq!(
        rejected(MavMessage::VISION_POSITION_ESTIMATE(far), &ardupilot()),
        Reject::OutOfRange
    );
}

#[test]
fn other_messages_are_ignored() {
    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
    assert_eq!(decode(&hb, &ardupilot()), Decoded::Ignored);
}

#[test]
fn reject_reasons_serialise_in_snake_case() {
    assert_eq!(
        serde_json::to_string(&Reject::BadQuaternion).unwrap(),
        "\"bad_quaternion\""
    );
    assert_eq!(serde_json::to_string(&Reject::NoFix).unwrap(), "\"no_fix\"");
}

/// The gyro rides along in the IMU event: RAW_IMU and SCALED_IMU* in mrad/s (ArduPilot), HIGHRES_IMU
/// in rad/s when its gyro bits are set; PX4's RAW_IMU counts (an explicit accelerometer scale)
/// have no known gyro scale, and a clipped gyro field drops the gyro, never the sample.
#[test]
fn imu_events_carry_the_angular_rate_in_rad_per_s() {
    let raw = RAW_IMU_DATA {
        xgyro: 12,
        ygyro: -3,
        zgyro: 1000,
        ..raw_imu(0, 0, -1000)
    };
    let w = imu(MavMessage::RAW_IMU(raw.clone())).angular_rate_body_radps.unwrap();
    assert_vec(w, [0.012, -0.003, 1.0]);
    let counts = DecodeOptions {
        raw_imu_scale_mps2_per_lsb: Some(0.01),
        ..ardupilot()
    };
    match decode(&MavMessage::RAW_IMU(raw.clone()), &counts) {
        Decoded::Event(Event::Imu(s)) => assert_eq!(s.angular_rate_body_radps, None),
        other => panic!("{other:?}"),
    }
    let clipped = RAW_IMU_DATA { xgyro: i16::MAX, ..raw };
    let s = imu(MavMessage::RAW_IMU(clipped));
    assert_eq!(s.angular_rate_body_radps, None);
    assert!((s.specific_force_body_mps2[2] + 9.80665).abs() < 1e-9);
    let s2 = imu(MavMessage::SCALED_IMU2(SCALED_IMU2_DATA {
        time_boot_ms: 5,
        zacc: -1000,
        xgyro: -7,
        ..SCALED_IMU2_DATA::DEFAULT
    }));
    assert_vec(s2.angular_rate_body_radps.unwrap(), [-0.007, 0.0, 0.0]);
    let hi = HIGHRES_IMU_DATA {
        time_usec: 1_000_000,
        zacc: -9.8,
        xgyro: 0.25,
        ygyro: -0.5,
        zgyro: 0.125,
        // Not filled in (0): every field taken as fresh. (The bitflags' DEFAULT is XACC alone.)
        fields_updated: HighresImuUpdatedFlags::from_bits_retain(0),
        ..HIGHRES_IMU_DATA::DEFAULT
    };
    assert_vec(
        imu(MavMessage::HIGHRES_IMU(hi.clone()))
            .angular_rate_body_radps
            .unwrap(),
        [0.25, -0.5, 0.125],
    );
    let accel_only = HIGHRES_IMU_DATA {
        fields_updated: HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_XACC
            | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_YACC
            | HighresImuUpdatedFlags::HIGHRES_IMU_UPDATED_ZACC,
        ..hi
    };
    assert_eq!(imu(MavMessage::HIGHRES_IMU(accel_only)).angular_rate_body_radps, None);
}
