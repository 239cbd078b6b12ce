//! Pure tests of real-vehicle ingestion: strapdown intervals against closed forms and the
//! published model, WGS-84 against hand-computed points, the assembler's restarts and skips, and
//! the EKF parameter conversion.

use std::path::Path;

use mavlink::dialects::ardupilotmega::{MavMessage, MavParamType, PARAM_SET_DATA};
use mavlink::{MavHeader, MavlinkVersion};
use nalgebra::{Matrix3, SVector, Vector3};
use vrwcal::config::IngestConfig;
use vrwcal::config::Scenario;
use vrwcal::ingest::assemble::{Action, Assembler, Epoch, IngestStats, NoiseOverride, RestartReason};
use vrwcal::ingest::event::{AttitudeSample, Event, FeedbackSample, FeedbackSource, ImuSample, ImuSource, Position};
use vrwcal::ingest::geodetic::{LocalTangentPlane, WGS84_A_M, WGS84_E2};
use vrwcal::ingest::quaternion::{quaternion_from_euler_zyx, rotation_from_quaternion};
use vrwcal::ingest::reason::SkipReason;
use vrwcal::ingest::strapdown::{IntervalAccumulator, STANDARD_GRAVITY_MPS2};
use vrwcal::model::{BiasModel, Interval};
use vrwcal::params::{Autopilot, AxisRule, EkfConfig, ParamsError, ekf_param};

const G: f64 = STANDARD_GRAVITY_MPS2;

fn bias3() -> [BiasModel; 3] {
    [BiasModel {
        tau_s: 3600.0,
        sigma_ss_mps2: 0.05,
    }; 3]
}

/// Cuts [0, T) into uneven pieces: the shape of real IMU timing.
fn uneven_pieces(t_s: f64, n: usize) -> Vec<(f64, f64)> {
    let weights: Vec<f64> = (0..n).map(|i| 1.0 + 0.5 * ((i * 7 % 5) as f64)).collect();
    let total: f64 = weights.iter().sum();
    let mut start = 0.0;
    weights
        .iter()
        .map(|w| {
            let dt = t_s * w / total;
            let p = (start, dt);
            start += dt;
            p
        })
        .collect()
}

fn max_abs_diff<const R: usize, const C: usize>(
    a: &nalgebra::SMatrix<f64, R, C>,
    b: &nalgebra::SMatrix<f64, R, C>,
) -> f64 {
    (a - b).abs().max()
}

// ---------------------------------------------------------------- strapdown

#[test]
fn level_fixed_heading_reduces_to_the_published_model() {
    // Level, heading north (body = NED), constant specific force: the x/y blocks must be the
    // published per-axis model, whatever the piecing.
    let t_s = 0.2;
    let a_ned = Vector3::new(0.3, -0.7, 0.0);
    let f_body = a_ned - Vector3::new(0.0, 0.0, G);
    let mut acc = IntervalAccumulator::new(G);
    for (start, dt) in uneven_pieces(t_s, 37) {
        acc.add_piece(start, dt, &f_body, &Matrix3::identity());
    }
    let iv = acc.finish(t_s, &bias3());
    let published = Interval::<6, 2>::published(t_s, &[a_ned[0] * t_s, a_ned[1] * t_s], &[bias3()[0]; 2]);
    let xy = |m: &nalgebra::SMatrix<f64, 9, 9>| m.fixed_view::<6, 6>(0, 0).into_owned();
    assert!(
        max_abs_diff(&xy(&iv.f), &published.f) < 1e-15,
        "F\n{}\n{}",
        xy(&iv.f),
        published.f
    );
    let u6: SVector<f64, 6> = iv.u.fixed_rows::<6>(0).into_owned();
    assert!((u6 - published.u).abs().max() < 1e-15, "u {u6} vs {}", published.u);
    for l in 0..2 {
        let d = max_abs_diff(&xy(&iv.q_a_shape[l]), &published.q_a_shape[l]);
        assert!(d < 1e-15 * t_s.powi(3) * 1e3, "axis {l}: {d:e}");
    }
    assert!(max_abs_diff(&xy(&iv.q_b), &published.q_b) < 1e-22);
    // The z axis has no cross terms with x/y.
    assert_eq!(iv.q_a_shape[2].fixed_view::<6, 6>(0, 0).norm(), 0.0);
}

#[test]
fn isotropic_noise_is_heading_and_tilt_invariant() {
    // Σ_l ∂Q/∂S_v,l = Σ_l c_l c_lᵀ does not depend on the attitude, since R Rᵀ = I: equal S_v on
    // all body axes adds the published Q to every NED axis.
    let t_s = 0.2;
    let mut acc = IntervalAccumulator::new(G);
    for (i, (start, dt)) in uneven_pieces(t_s, 40).into_iter().enumerate() {
        let q = quaternion_from_euler_zyx(0.3 + 0.01 * i as f64, -0.2, 1.0 + 0.05 * i as f64);
        acc.add_piece(start, dt, &Vector3::zeros(), &rotation_from_quaternion(q));
    }
    let iv = acc.finish(t_s, &bias3());
    let total = iv.q_a_shape[0] + iv.q_a_shape[1] + iv.q_a_shape[2];
    let published = Interval::<9, 3>::published(t_s, &[0.0; 3], &bias3());
    let reference = published.q_a_shape[0] + published.q_a_shape[1] + published.q_a_shape[2];
    assert!(max_abs_diff(&total, &reference) < 1e-14, "\n{total}\n{reference}");
}

#[test]
fn constant_acceleration_integrates_exactly() {
    let t_s = 0.3;
    let a_ned = Vector3::new(1.5, -2.0, 0.25);
    let r = rotation_from_quaternion(quaternion_from_euler_zyx(0.2, -0.1, 2.5));
    // Specific force that produces `a_ned` at this attitude: f = Rᵀ (a − g).
    let f_body = r.transpose() * (a_ned - Vector3::new(0.0, 0.0, G));
    let mut acc = IntervalAccumulator::new(G);
    for (start, dt) in uneven_pieces(t_s, 23) {
        acc.add_piece(start, dt, &f_body, &r);
    }
    let iv = acc.finish(t_s, &bias3());
    for j in 0..3 {
        assert!((iv.u[3 * j + 1] - a_ned[j] * t_s).abs() < 1e-12, "Δv axis {j}");
        assert!((iv.u[3 * j] - a_ned[j] * t_s * t_s / 2.0).abs() < 1e-12, "Δp axis {j}");
    }
}

#[test]
fn piecewise_acceleration_integrates_to_its_closed_form() {
    // a(t) = a_i on piece i: Δp = Σ a_i [dt_i (T − s_i) − dt_i²/2] (s_i the piece start), the
    // exact double integral of the piecewise-constant function.
    let t_s = 0.25;
    let pieces = uneven_pieces(t_s, 11);
    let mut acc = IntervalAccumulator::new(G);
    let (mut dv, mut dp) = (0.0, 0.0);
    for (i, (start, dt)) in pieces.iter().enumerate() {
        let a = (i as f64 * 0.7).sin();
        acc.add_piece(*start, *dt, &Vector3::new(a, 0.0, -G), &Matrix3::identity());
        dv += a * dt;
        dp += a * (dt * (t_s - start) - dt * dt / 2.0);
    }
    let iv = acc.finish(t_s, &bias3());
    assert!(
        (iv.u[1] - dv).abs() < 1e-14 && (iv.u[0] - dp).abs() < 1e-14,
        "{} {}",
        iv.u[0],
        dp
    );
}

#[test]
fn rotated_frame_maps_body_axes_to_ned() {
    // Heading east (yaw 90°): body x is NED east, body y is NED south (−north).
    let t_s = 0.2;
    let r = rotation_from_quaternion(quaternion_from_euler_zyx(0.0, 0.0, std::f64::consts::FRAC_PI_2));
    let mut acc = IntervalAccumulator::new(G);
    for (start, dt) in uneven_pieces(t_s, 10) {
        acc.add_piece(start, dt, &Vector3::new(1.0, 0.0, -G), &r);
    }
    let iv = acc.finish(t_s, &bias3());
    assert!(iv.u[1].abs() < 1e-14 && (iv.u[4] - t_s).abs() < 1e-14, "{}", iv.u);
    // Bias of body x drives east velocity: F[v_east, b_x] = −T; of body y, north: +T.
    assert!((iv.f[(4, 2)] + t_s).abs() < 1e-14);
    assert!((iv.f[(1, 5)] - t_s).abs() < 1e-14);
    assert!((iv.f[(3, 2)] + t_s * t_s / 2.0).abs() < 1e-14);
    // Noise of body x appears on east velocity only.
    assert!((iv.q_a_shape[0][(4, 4)] - t_s).abs() < 1e-14 && iv.q_a_shape[0][(1, 1)].abs() < 1e-14);
}

#[test]
fn noise_shape_matches_direct_sum_with_rotating_attitude() {
    // Direct evaluation of ∂Q/∂S_v,l = Σ dt c cᵀ + (dt³/12) d dᵀ against the running sums.
    let t_s = 0.2;
    let pieces = uneven_pieces(t_s, 17);
    let mut acc = IntervalAccumulator::new(G);
    let mut direct = [nalgebra::SMatrix::<f64, 9, 9>::zeros(); 3];
    for (i, (start, dt)) in pieces.iter().enumerate() {
        let r = rotation_from_quaternion(quaternion_from_euler_zyx(0.4 * i as f64, 0.1, -0.3 * i as f64));
        acc.add_piece(*start, *dt, &Vector3::zeros(), &r);
        let m = start + dt / 2.0;
        for (l, d) in direct.iter_mut().enumerate() {
            let mut c = SVector::<f64, 9>::zeros();
            let mut e = SVector::<f64, 9>::zeros();
            for j in 0..3 {
                c[3 * j] = (t_s - m) * r[(j, l)];
                c[3 * j + 1] = r[(j, l)];
                e[3 * j] = r[(j, l)];
            }
            *d += c * c.transpose() * *dt + e * e.transpose() * (dt * dt * dt / 12.0);
        }
    }
    let iv = acc.finish(t_s, &bias3());
    for (l, d) in direct.iter().enumerate() {
        assert!(max_abs_diff(&iv.q_a_shape[l], d) < 1e-15, "axis {l}");
        assert!(max_abs_diff(&iv.q_a_shape[l], &iv.q_a_shape[l].transpose()) == 0.0);
    }
}

#[test]
fn gravity_is_removed_at_rest_at_any_attitude() {
    let t_s = 0.2;
    for (roll, pitch, yaw) in [(0.0, 0.0, 0.0), (0.3, -0.2, 2.0), (-1.2, 0.7, -2.9)] {
        let r = rotation_from_quaternion(quaternion_from_euler_zyx(roll, pitch, yaw));
        let f = r.transpose() * Vector3::new(0.0, 0.0, -G);
        let mut acc = IntervalAccumulator::new(G);
        for (start, dt) in uneven_pieces(t_s, 40) {
            acc.add_piece(start, dt, &f, &r);
        }
        let iv = acc.finish(t_s, &bias3());
        assert!(iv.u.abs().max() < 1e-12, "attitude ({roll}, {pitch}, {yaw}): {}", iv.u);
    }
}

// ---------------------------------------------------------------- geodetic

#[test]
fn geodetic_points_1km_east_and_north_of_the_equator_origin() {
    // Hand-computed (40 digits, mpmath): at (0°, 0°, 0 m) north is ECEF z, east y, down −x.
    // 0.009° east:  east = a sin Δλ = 1001.875413019 m, down = a (1 − cos Δλ) = 0.078687111 m.
    // 0.009° north: north = R_E (1 − e²) sin φ = 995.168478384 m, down = a − R_E cos φ = 0.078160350 m.
    let ltp = LocalTangentPlane::new(0.0, 0.0, 0.0).unwrap();
    let e = ltp.to_ned_m(0.0, 0.009, 0.0).unwrap();
    assert!(e[0].abs() < 1e-9 && (e[1] - 1_001.875_413_019_4).abs() < 1e-6 && (e[2] - 0.078_687_111_1).abs() < 1e-6);
    let n = ltp.to_ned_m(0.009, 0.0, 0.0).unwrap();
    assert!((n[0] - 995.168_478_384_1).abs() < 1e-6 && n[1].abs() < 1e-9 && (n[2] - 0.078_160_349_7).abs() < 1e-6);
    // Mid-latitude, with height: (45°, 0°, 0) → (45.009°, 0.0127°, 100 m).
    let ltp = LocalTangentPlane::new(45.0, 0.0, 0.0).unwrap();
    let p = ltp.to_ned_m(45.009, 0.0127, 100.0).unwrap();
    let want = [1_000.280_954_670_1, 1_001.213_691_911_6, -99.842_981_626_3];
    assert!(p.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-6), "{p:?}");
}

#[test]
fn geodetic_agrees_with_the_small_angle_formula() {
    // north ≈ Δφ M(φ), east ≈ Δλ N(φ) cos φ, down ≈ −Δh. Over 1 km the exact conversion differs by
    // the Earth's curvature, d²/(2R) ≈ 8 cm, mostly in "down" and (east offsets at latitude φ)
    // in north, d² tan φ / (2R).
    for lat0 in [-60.0_f64, -10.0, 0.0, 33.0, 47.5, 70.0] {
        let (lon0, h0) = (8.5, 400.0);
        let phi = lat0.to_radians();
        let w = (1.0 - WGS84_E2 * phi.sin().powi(2)).sqrt();
        let m = WGS84_A_M * (1.0 - WGS84_E2) / w.powi(3);
        let nr = WGS84_A_M / w;
        let (dn, de, dh) = (700.0, -650.0, 12.0);
        let dlat = (dn / (m + h0)).to_degrees();
        let dlon = (de / ((nr + h0) * phi.cos())).to_degrees();
        let ltp = LocalTangentPlane::new(lat0, lon0, h0).unwrap();
        let p = ltp.to_ned_m(lat0 + dlat, lon0 + dlon, h0 + dh).unwrap();
        let curvature = (dn * dn + de * de) / WGS84_A_M * (1.0 + phi.tan().abs());
        assert!((p[0] - dn).abs() < curvature, "lat {lat0}: north {} vs {dn}", p[0]);
        assert!((p[1] - de).abs() < curvature, "lat {lat0}: east {} vs {de}", p[1]);
        assert!((p[2] + dh).abs() < curvature, "lat {lat0}: down {} vs {}", p[2], -dh);
    }
}

// ---------------------------------------------------------------- assembler

const T0_US: u64 = 100_000_000;

/// A synthetic stream: IMU at 200 Hz, attitude at 50 Hz, feedback at 5 Hz (offset 0.1 s), level,
/// at rest, with NED position feedback from GPS_RAW_INT-like samples.
#[derive(Clone, Copy)]
struct Stream {
    start_us: u64,
    duration_s: f64,
    imu_period_us: u64,
    att_period_us: u64,
    fb_period_us: u64,
}

impl Stream {
    fn new(start_us: u64, duration_s: f64) -> Self {
        Self {
            start_us,
            duration_s,
            imu_period_us: 5_000,
            att_period_us: 20_000,
            fb_period_us: 200_000,
        }
    }

    fn events(&self) -> Vec<Event> {
        let end = self.start_us + (self.duration_s * 1e6) as u64;
        let mut out = Vec::new();
        let mut t = self.start_us;
        while t < end {
            if (t - self.start_us).is_multiple_of(self.att_period_us) {
                out.push(attitude(t));
            }
            if (t - self.start_us).is_multiple_of(self.imu_period_us) {
                out.push(imu(t));
            }
            if (t - self.start_us) % self.fb_period_us == self.fb_period_us / 2 {
                out.push(feedback(t, FeedbackSource::GpsRawInt));
            }
            t += 2_500;
        }
        out
    }
}

fn imu(t: u64) -> Event {
    Event::Imu(ImuSample {
        time_us: t,
        source: ImuSource::HighresImu,
        specific_force_body_mps2: [0.0, 0.0, -G],
        angular_rate_body_radps: None,
    })
}

fn attitude(t: u64) -> Event {
    Event::Attitude(AttitudeSample {
        time_us: t,
        q_body_to_ned: [1.0, 0.0, 0.0, 0.0],
    })
}

fn feedback(t: u64, source: FeedbackSource) -> Event {
    Event::Feedback(FeedbackSample {
        time_us: t,
        source,
        position: Some(Position::Ned([0.0; 3])),
        vel_ned_mps: [Some(0.0), Some(0.0), None],
        pos_std_m: Some([0.5, 0.5, 1.0]),
        vel_std_mps: Some(0.1),
    })
}

fn run(config: &IngestConfig, events: impl IntoIterator<Item = Event>) -> (Vec<Action>, IngestStats) {
    let mut asm = Assembler::new(config, bias3(), NoiseOverride::default());
    let mut out = Vec::new();
    for e in events {
        asm.push(e, &mut out);
    }
    asm.finish(&mut out);
    (out, asm.stats())
}

fn epochs(actions: &[Action]) -> Vec<&Epoch> {
    actions
        .iter()
        .filter_map(|a| match a {
            Action::Epoch(e) => Some(e),
            Action::Restart { .. } => None,
        })
        .collect()
}

fn restarts(actions: &[Action]) -> Vec<RestartReason> {
    actions
        .iter()
        .filter_map(|a| match a {
            Action::Restart { reason, .. } => Some(*reason),
            Action::Epoch(_) => None,
        })
        .collect()
}

/// Every chain starts with an epoch without interval, and every such epoch is followed by one
/// with an interval (the assembler holds first epochs back until the interval after proves good).
fn assert_chains_well_formed(actions: &[Action]) {
    let mut need_first = true;
    let mut last_was_first = false;
    for a in actions {
        match a {
            Action::Restart { .. } => {
                assert!(!last_was_first, "restart right after a chain's first epoch");
                need_first = true;
            }
            Action::Epoch(e) => {
                assert_eq!(e.interval.is_none(), need_first, "epoch at {} µs", e.time_us);
                if let Some(iv) = &e.interval {
                    assert!(iv.dt_s > 0.0);
                }
                last_was_first = need_first;
                need_first = false;
            }
        }
    }
}

#[test]
fn clean_stream_gives_one_chain_of_regular_intervals() {
    let (actions, stats) = run(&IngestConfig::default(), Stream::new(T0_US, 20.0).events());
    assert!(restarts(&actions).is_empty(), "{:?}", stats.restarts);
    assert!(stats.skipped.is_empty(), "{:?}", stats.skipped);
    let ep = epochs(&actions);
    // 100 feedback samples; the last ones are still in the reorder queue at the end and
    // released by `finish`.
    assert_eq!(ep.len(), 100);
    assert_chains_well_formed(&actions);
    for e in &ep[1..] {
        let iv = e.interval.as_ref().unwrap();
        assert!((iv.dt_s - 0.2).abs() < 1e-12);
        assert!(iv.u.abs().max() < 1e-12, "at rest the input is zero: {}", iv.u);
        // Position (3) and horizontal velocity (2) rows with the source's own accuracy.
        assert_eq!(e.obs.rows.len(), 5);
        assert!((e.obs.rows[0].r - 0.25).abs() < 1e-15 && (e.obs.rows[1].r - 0.01).abs() < 1e-15);
    }
    assert_eq!(stats.imu_source, Some(ImuSource::HighresImu));
    assert_eq!(stats.feedback_source, Some(FeedbackSource::GpsRawInt));
    assert_eq!(stats.imu_samples, 4000);
    assert!(!stats.used_autopilot_output);
}

#[test]
fn feedback_gap_restarts_once_and_counts_the_lost_samples() {
    let ev: Vec<Event> = Stream::new(T0_US, 30.0)
        .events()
        .into_iter()
        .filter(|e| !matches!(e, Event::Feedback(f) if (T0_US + 10_000_000..T0_US + 12_500_000).contains(&f.time_us)))
        .collect();
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert_eq!(restarts(&actions), vec![RestartReason::FeedbackGap]);
    assert_eq!(stats.restarts.get(&RestartReason::FeedbackGap), Some(&1));
    // The IMU samples of the 2.6 s interval across the gap were not used.
    assert_eq!(
        stats.skipped.get(&SkipReason::Broken(RestartReason::FeedbackGap)),
        Some(&520)
    );
    assert_chains_well_formed(&actions);
}

#[test]
fn a_1_hz_gps_restarts_only_at_its_real_gaps() {
    // PX4's logged GPS: 1 Hz with a few ms of jitter either way (the old fixed 1 s limit broke
    // every interval over 1.000 s). Fix 20 is lost (a 2 s interval: still a valid one, under the
    // 3 s ceiling), fixes 40-43 too (a 5 s interval: a real gap).
    let base = Stream {
        fb_period_us: 1_000_000,
        ..Stream::new(T0_US, 60.0)
    };
    let mut k = 0u64;
    let ev: Vec<Event> = base
        .events()
        .into_iter()
        .filter_map(|e| match e {
            Event::Feedback(mut f) => {
                k += 1;
                if k == 20 || (40..=43).contains(&k) {
                    return None;
                }
                // Jitter of ±4 ms, alternating, on the IMU's 2.5 ms grid or off it.
                f.time_us = if k.is_multiple_of(2) {
                    f.time_us + 4_000
                } else {
                    f.time_us - 4_000
                };
                Some(Event::Feedback(f))
            }
            e => Some(e),
        })
        .collect();
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert_eq!(
        restarts(&actions),
        vec![RestartReason::FeedbackGap],
        "{:?}",
        stats.restarts
    );
    // 60 fixes less 5 lost; the one after the 5 s gap starts a chain, the interval across it is
    // the only one lost.
    assert_eq!(stats.feedback_samples, 55);
    assert_eq!(stats.epochs, 55);
    assert_chains_well_formed(&actions);
}

#[test]
fn reboot_restarts_and_forgets_the_clock() {
    // 20 s at boot time 100 s, then the vehicle reboots: its clock starts again at 3 s.
    let mut ev = Stream::new(T0_US, 20.0).events();
    ev.extend(Stream::new(3_000_000, 20.0).events());
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert_eq!(restarts(&actions), vec![RestartReason::Reboot]);
    assert_eq!(stats.restarts.get(&RestartReason::Reboot), Some(&1));
    assert_chains_well_formed(&actions);
    // Both halves give a full chain (the second half's last epochs are released by `finish`).
    assert_eq!(epochs(&actions).len(), 200);
}

#[test]
fn time_going_backwards_restarts() {
    let mut ev = Stream::new(T0_US, 20.0).events();
    // From 120 s back to 80 s: too late in the boot to be a reboot.
    ev.extend(Stream::new(T0_US - 20_000_000, 20.0).events());
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert_eq!(restarts(&actions), vec![RestartReason::TimeBackwards]);
    assert_eq!(stats.restarts.get(&RestartReason::TimeBackwards), Some(&1));
    assert_chains_well_formed(&actions);
}

#[test]
fn duplicates_are_dropped_and_counted() {
    let clean = Stream::new(T0_US, 10.0).events();
    let mut dup = Vec::new();
    let mut n_dup = 0;
    for (i, e) in clean.iter().enumerate() {
        dup.push(*e);
        if i % 7 == 0 {
            dup.push(*e);
            n_dup += 1;
        }
    }
    let (a_clean, _) = run(&IngestConfig::default(), clean);
    let (a_dup, stats) = run(&IngestConfig::default(), dup);
    assert_eq!(stats.skipped.get(&SkipReason::Duplicate), Some(&n_dup));
    assert_eq!(a_clean, a_dup, "duplicates must not change the epochs");
}

#[test]
fn imu_gap_breaks_the_interval() {
    let ev: Vec<Event> = Stream::new(T0_US, 20.0)
        .events()
        .into_iter()
        .filter(|e| !matches!(e, Event::Imu(s) if (T0_US + 10_000_000..T0_US + 10_050_000).contains(&s.time_us)))
        .collect();
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert_eq!(restarts(&actions), vec![RestartReason::ImuGap]);
    assert!(
        stats
            .skipped
            .get(&SkipReason::Broken(RestartReason::ImuGap))
            .is_some_and(|n| *n > 0)
    );
    assert_chains_well_formed(&actions);
}

#[test]
fn stale_attitude_breaks_the_interval() {
    let ev: Vec<Event> = Stream::new(T0_US, 20.0)
        .events()
        .into_iter()
        .filter(|e| !matches!(e, Event::Attitude(a) if (T0_US + 10_000_000..T0_US + 11_000_000).contains(&a.time_us)))
        .collect();
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert_eq!(restarts(&actions), vec![RestartReason::StaleAttitude]);
    assert!(
        stats
            .skipped
            .get(&SkipReason::Broken(RestartReason::StaleAttitude))
            .is_some_and(|n| *n > 0)
    );
    assert_chains_well_formed(&actions);
}

#[test]
fn feedback_delay_shifts_epoch_times() {
    let cfg = IngestConfig {
        feedback_delay_s: 0.12,
        ..Default::default()
    };
    let (actions, _) = run(&cfg, Stream::new(T0_US, 10.0).events());
    let ep = epochs(&actions);
    // The first feedback (100.1 s) describes 99.98 s, before the first IMU sample (100 s): its
    // interval is not covered, so the chain starts at the second one.
    assert_eq!(ep[0].time_us, T0_US + 300_000 - 120_000);
    assert!(ep.windows(2).all(|w| w[1].time_us - w[0].time_us == 200_000));
}

#[test]
fn out_of_order_feedback_is_reordered() {
    // Feedback messages received 0.3 s after the IMU messages of the same time.
    let clean = Stream::new(T0_US, 10.0).events();
    let mut late: Vec<(u64, Event)> = clean
        .iter()
        .map(|e| {
            (
                e.time_us() + if matches!(e, Event::Feedback(_)) { 300_000 } else { 0 },
                *e,
            )
        })
        .collect();
    late.sort_by_key(|(t, _)| *t);
    let (a_clean, _) = run(&IngestConfig::default(), clean);
    let (a_late, stats) = run(&IngestConfig::default(), late.into_iter().map(|(_, e)| e));
    assert!(stats.skipped.is_empty(), "{:?}", stats.skipped);
    assert_eq!(a_clean, a_late);
}

#[test]
fn raw_feedback_is_preferred_and_upgraded_to_when_it_appears() {
    // GLOBAL_POSITION_INT-like output from the start, GPS_RAW_INT only after 10 s.
    let mut ev = Vec::new();
    for e in Stream::new(T0_US, 30.0).events() {
        if let Event::Feedback(f) = e {
            ev.push(feedback(f.time_us, FeedbackSource::LocalPositionNed));
            if f.time_us >= T0_US + 10_000_000 {
                ev.push(e);
            }
        } else {
            ev.push(e);
        }
    }
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert_eq!(restarts(&actions), vec![RestartReason::SourceSwitch]);
    assert_eq!(stats.feedback_source, Some(FeedbackSource::GpsRawInt));
    assert!(stats.used_autopilot_output);
    assert_eq!(stats.seen_feedback.get("LOCAL_POSITION_NED"), Some(&150));
    assert_chains_well_formed(&actions);

    // With both present from the start, the raw source is chosen and nothing restarts.
    let mut ev = Vec::new();
    for e in Stream::new(T0_US, 10.0).events() {
        if let Event::Feedback(f) = e {
            ev.push(feedback(f.time_us, FeedbackSource::GlobalPositionInt));
        }
        ev.push(e);
    }
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert!(restarts(&actions).is_empty());
    assert_eq!(stats.feedback_source, Some(FeedbackSource::GpsRawInt));
    assert!(!stats.used_autopilot_output);
}

#[test]
fn configured_sources_are_used_even_when_worse() {
    let mut ev = Vec::new();
    for e in Stream::new(T0_US, 10.0).events() {
        if let Event::Feedback(f) = e {
            ev.push(feedback(f.time_us, FeedbackSource::LocalPositionNed));
        }
        ev.push(e);
    }
    let cfg = IngestConfig {
        imu_source: Some(ImuSource::HighresImu),
        feedback_source: Some(FeedbackSource::LocalPositionNed),
        ..Default::default()
    };
    let (actions, stats) = run(&cfg, ev);
    assert_eq!(stats.feedback_source, Some(FeedbackSource::LocalPositionNed));
    assert!(stats.used_autopilot_output);
    assert_eq!(epochs(&actions).len(), 50);
}

#[test]
fn noise_override_beats_the_source_accuracy() {
    let mut asm = Assembler::new(
        &IngestConfig::default(),
        bias3(),
        NoiseOverride::every_axis(Some(2.0), Some(0.2)),
    );
    let mut out = Vec::new();
    for e in Stream::new(T0_US, 3.0).events() {
        asm.push(e, &mut out);
    }
    asm.finish(&mut out);
    let ep = epochs(&out);
    assert!(
        ep[1]
            .obs
            .rows
            .iter()
            .all(|r| (r.r - 4.0).abs() < 1e-12 || (r.r - 0.04).abs() < 1e-12)
    );
}

#[test]
fn geodetic_feedback_is_converted_around_the_first_fix() {
    // GPS fixes moving 1 m north per epoch from (47°, 8°): positions must advance ≈ 1 m north.
    let mut ev = Vec::new();
    let mut k = 0.0;
    for e in Stream::new(T0_US, 5.0).events() {
        if let Event::Feedback(mut f) = e {
            f.position = Some(Position::Geodetic {
                lat_deg: 47.0 + k * 1.0 / 111_200.0,
                lon_deg: 8.0,
                alt_m: 500.0,
            });
            k += 1.0;
            ev.push(Event::Feedback(f));
        } else {
            ev.push(e);
        }
    }
    let (actions, _) = run(&IngestConfig::default(), ev);
    let ep = epochs(&actions);
    assert!(ep[0].obs.rows[0].z.abs() < 1e-9);
    for w in ep.windows(2) {
        let d = w[1].obs.rows[0].z - w[0].obs.rows[0].z;
        assert!((d - 1.0).abs() < 0.01, "{d}");
    }
}

#[test]
fn memory_stays_bounded_on_a_long_stream() {
    // One hour at 200 Hz, generated on the fly.
    let mut asm = Assembler::new(&IngestConfig::default(), bias3(), NoiseOverride::default());
    let mut out = Vec::new();
    let (mut max_queue, mut max_att) = (0, 0);
    let mut n_epochs = 0;
    for chunk in 0..360u64 {
        for e in Stream::new(T0_US + chunk * 10_000_000, 10.0).events() {
            asm.push(e, &mut out);
            n_epochs += out.len();
            out.clear();
            max_queue = max_queue.max(asm.queued_events());
            max_att = max_att.max(asm.attitude_samples_held());
        }
    }
    assert!(n_epochs > 17_000);
    // 2 s of selection look-ahead at 205 events/s, then the 0.5 s reorder window.
    assert!(max_queue < 600, "queue grew to {max_queue}");
    assert!(max_att < 200, "attitude track grew to {max_att}");
    assert!(asm.stats().restarts.is_empty());
}

// ---------------------------------------------------------------- params

/// EKF3 at 400 Hz predicts every 5 IMU frames = 12.5 ms (it was taken as 12 ms before).
#[test]
fn ardupilot_at_400_hz_maps_1_53e_3_to_0_35() {
    let c = EkfConfig {
        sched_loop_rate_hz: Some(400.0),
        ..EkfConfig::defaults_for(Autopilot::Ardupilot)
    };
    let s_v = 0.35 * 0.35 * 0.0125;
    let p = ekf_param(&c, &[1.0e-3, s_v, 0.5e-3]).unwrap();
    assert_eq!(p.name, "EK3_ACC_P_NSE");
    assert!((p.value - 0.35).abs() < 1e-12 && !p.clamped && p.dt_s == 0.0125);
    // A slow loop (50 Hz) makes dt = one frame = 20 ms, longer than EKF_TARGET_DT.
    let c50 = EkfConfig {
        sched_loop_rate_hz: Some(50.0),
        ..c.clone()
    };
    assert!((ekf_param(&c50, &[1.47e-3]).unwrap().value - (1.47e-3_f64 / 0.02).sqrt()).abs() < 1e-12);
}

#[test]
fn parameter_is_clamped_at_both_ends_and_says_so() {
    let c = EkfConfig::defaults_for(Autopilot::Px4);
    let low = ekf_param(&c, &[1e-9; 3]).unwrap();
    assert!(low.clamped && low.value == 0.01 && (low.unclamped - (1e-9_f64 / 0.01).sqrt()).abs() < 1e-15);
    let high = ekf_param(&c, &[0.5; 3]).unwrap();
    assert!(high.clamped && high.value == 1.0 && high.unclamped > 7.0);
    assert!(matches!(
        ekf_param(&c, &[1e-3, f64::NAN, 1e-3]),
        Err(ParamsError::BadSv { axis: 1, .. })
    ));
    assert!(matches!(
        ekf_param(&c, &[1e-3, -1.0, 1e-3]),
        Err(ParamsError::BadSv { axis: 1, .. })
    ));
}

#[test]
fn parameter_goes_out_in_a_param_set_frame_and_reads_back_as_sent() {
    // The live link writes the value as PARAM_SET's f32 and matches the vehicle's PARAM_VALUE by
    // name: the frame the mavlink crate builds from an `EkfParam` must carry the full name and
    // the f32 nearest the computed value (0.12 travels as 0.1199999973), for both autopilots.
    for autopilot in [Autopilot::Ardupilot, Autopilot::Px4] {
        let c = EkfConfig::defaults_for(autopilot);
        let p = ekf_param(&c, &[0.12 * 0.12 * c.prediction_dt_s()]).unwrap();
        let msg = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: p.value_f32(),
            target_system: 1,
            target_component: 1,
            param_id: p.name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        let mut frame = Vec::new();
        mavlink::write_versioned_msg(&mut frame, MavlinkVersion::V2, MavHeader::default(), &msg).unwrap();
        let (_, back) = mavlink::MavlinkReader::new(&frame[..])
            .read_any_message::<MavMessage>()
            .unwrap();
        let MavMessage::PARAM_SET(back) = back else {
            panic!("{back:?} is not a PARAM_SET");
        };
        assert_eq!(back.param_id.to_str().unwrap(), p.name);
        // Round to nearest: at most half an f32 ulp (≤ ε·|x|/2) from the computed value.
        let sent = f64::from(back.param_value);
        assert!(
            (sent - p.value).abs() <= f64::from(f32::EPSILON) * p.value / 2.0,
            "{}: sent {sent} for {}",
            p.name,
            p.value
        );
    }
}

#[test]
fn axis_rules_combine_as_documented() {
    let s = [1e-3, 2e-3, 6e-3];
    let with = |rule| {
        let c = EkfConfig {
            axis_rule: rule,
            ..EkfConfig::defaults_for(Autopilot::Px4)
        };
        ekf_param(&c, &s).unwrap().s_v_m2s3
    };
    assert_eq!(with(AxisRule::Max), 6e-3);
    assert!((with(AxisRule::Mean) - 3e-3).abs() < 1e-18);
    assert_eq!(with(AxisRule::HorizontalMax), 2e-3);
}

#[test]
fn replay_configs_start_from_the_default_parameter() {
    for (file, name) in [
        ("config/ardupilot.toml", "EK3_ACC_P_NSE"),
        ("config/px4.toml", "EKF2_ACC_NOISE"),
    ] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(file);
        let sc = Scenario::load(&path).unwrap();
        let checked = sc.check::<3>(&path).unwrap();
        sc.ingest.check().unwrap();
        let ekf = sc.ekf.clone().expect("[ekf] section");
        let p = ekf_param(&ekf, &checked.initial_s_v_m2s3).unwrap();
        assert_eq!(p.name, name);
        assert!(
            (p.value - 0.35).abs() < 0.005,
            "{file}: initial Ŝ_v maps to {}",
            p.value
        );
    }
}

#[test]
fn unused_streams_do_not_restart_the_chain() {
    // A worse feedback source whose clock is on another base (jumping around) must neither
    // restart anything nor count as duplicates: only the streams in use are checked.
    let mut ev = Vec::new();
    for (i, e) in Stream::new(T0_US, 10.0).events().into_iter().enumerate() {
        if let Event::Feedback(f) = e {
            let t = if i % 2 == 0 {
                5_000_000
            } else {
                f.time_us + 7_000_000_000
            };
            ev.push(feedback(t, FeedbackSource::GlobalPositionInt));
        }
        ev.push(e);
    }
    let (actions, stats) = run(&IngestConfig::default(), ev);
    assert!(restarts(&actions).is_empty());
    assert!(stats.skipped.is_empty(), "{:?}", stats.skipped);
    assert_eq!(stats.seen_feedback.get("GLOBAL_POSITION_INT"), Some(&50));
}
