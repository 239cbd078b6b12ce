//! Strapdown integration of real IMU samples into the linear model of one feedback interval
//! (3 axes, body-frame accelerometer noise and bias), and the attitude track it needs.
//!
//! # Model
//!
//! State, per axis block j = 0, 1, 2 (offsets 0, 3, 6): `[r_j, v_j, b_j]` with r, v the NED
//! position (m) and velocity (m/s) and b_j the accelerometer bias (m/s²) of BODY axis j (FRD).
//! The unknowns S_v,l are the white-noise PSDs (m²/s³) of body axes l = x, y, z.
//!
//! Between feedback epochs t_{k−1} and t_k (T = t_k − t_{k−1}, irregular) the IMU samples are
//! cut into pieces that tile [t_{k−1}, t_k). Each sample is a point sample of the specific force
//! at its own time and is held over a centred span, from half way after the previous sample to
//! half way before the next (midpoint rule); a piece is cut where an epoch falls inside a span
//! ([`crate::ingest::assemble`] does the timing). Piece i has duration dt_i, mid time m_i (offset
//! from t_{k−1}), the held specific force f_i (body, m/s²) and the attitude R_i (body → NED)
//! slerped to the sample's time, the instant f_i describes. With g = [0, 0, 9.80665] m/s² (NED,
//! down positive; a level accelerometer at rest reads f = −g, so R f + g = 0):
//!
//! ```text
//! a_i  = R_i f_i + g                                  (kinematic acceleration, NED)
//! Δv   = Σ a_i dt_i,   Δp = Σ a_i dt_i (T − m_i)      (exact for piecewise-constant a)
//! W₀   = Σ R_i dt_i,   W₁ = Σ R_i dt_i (T − m_i)      (3×3, NED row × body column)
//! u    = [Δp_j, Δv_j, 0]_j
//! F    : r_j += T v_j;  v_j −= Σ_l W₀[j,l] b_l;  r_j −= Σ_l W₁[j,l] b_l;  b_l *= e^(−T/τ_l)
//! ∂Q/∂S_v,l = Σ_i [dt_i c_i c_iᵀ + (dt_i³/12) d_i d_iᵀ]
//!   c_i: r_j entry (T − m_i)(R_i)_{j,l}, v_j entry (R_i)_{j,l};  d_i: r_j entry (R_i)_{j,l}
//! q_b  : (1 − e^(−2T/τ_l)) σ_ss,l² on b_l
//! ```
//!
//! The bias is held at its value at t_{k−1} through the interval, as in the published model
//! (Moghe, Zanetti and Akella 2018); with τ of an hour the error is O(T/τ).
//!
//! **Noise shape: continuous white noise, not its sampled version.** S_v is the PSD of a
//! continuous white noise n(t): its velocity effect over a piece is ∫ n dt (variance S_v dt_i) and
//! its position effect at t_k is ∫ n(s)(t_k − s) ds, whose variance over a piece is
//! S_v [dt_i (T − m_i)² + dt_i³/12]. The purely discrete form (the noise held constant per sample,
//! `Σ dt_i c_i c_iᵀ`) lacks the `dt_i³/12` term; it is included here so that a level, fixed-heading
//! interval reduces exactly to the published `S_v [[T³/3, T²/2], [T²/2, T]]` however it is cut
//! into pieces. For n equal pieces the two forms differ by 1/(4n²) of the (r, r) entry (1.6·10⁻⁴
//! at 40 pieces per interval): negligible either way, so data simulated with held samples are
//! fine.
//!
//! **Lost samples.** A hold stretched over lost samples carries more noise than its duration
//! says under this model; the assembler scales such pieces' shape by a weight
//! ([`IntervalAccumulator::add_weighted_piece`], `crate::ingest::assemble::bridge`).
//!
//! **Simplifications.** Local-level frame without Earth rotation, transport rate or Coriolis terms
//! (2 Ω v ≈ 1.5·10⁻³ m/s² at 10 m/s: slowly varying, so it is absorbed like a bias rather than
//! read as white noise), constant gravity magnitude (configurable; a wrong magnitude
//! looks like a vertical bias), attitude taken as truth (attitude error leaks gravity into the
//! horizontal axes, see `/work/shared/notes/domain.md`).
//!
//! Everything here is pure and allocation-free per sample; [`IntervalAccumulator`] keeps running
//! sums, so memory does not depend on the number of samples in an interval.
#![allow(non_snake_case)]

use std::collections::VecDeque;

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::ingest::quaternion::{normalize_quaternion, rotation_from_quaternion, slerp};
use crate::model::{BIAS, BiasModel, Interval, POS, STATES_PER_AXIS, VEL};

pub use crate::units::STANDARD_GRAVITY_MPS2;

/// Number of states of the 3-axis strapdown model.
pub const STATES: usize = 9;
/// Number of axes (and unknown PSDs) of the strapdown model.
pub const AXES: usize = 3;

/// The 3-axis interval model real-vehicle ingestion produces.
pub type Interval3 = Interval<STATES, AXES>;

/// Why no attitude was available for a time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AttitudeError {
    /// The nearest attitude sample is further from the requested time than the allowed age.
    #[error("attitude is stale: nearest sample {age_us} µs away (limit {limit_us} µs)")]
    Stale {
        /// Distance to the nearest sample (µs); `u64::MAX` when there is none.
        age_us: u64,
        /// The allowed distance (µs).
        limit_us: u64,
    },
}

/// A time-ordered, bounded window of attitude samples, interpolated on request.
///
/// Samples are kept from just before the oldest time still needed up to the newest one
/// received; the capacity bounds memory even when nothing is ever asked of it.
#[derive(Debug, Clone)]
pub struct AttitudeTrack {
    samples: VecDeque<(u64, [f64; 4])>,
    capacity: usize,
}

/// Result of inserting an attitude sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttitudeInsert {
    /// Stored.
    Stored,
    /// A sample with the same time is already stored; this one was dropped.
    Duplicate,
    /// The quaternion was not finite or had zero norm; dropped.
    Invalid,
}

impl AttitudeTrack {
    /// An empty track holding at most `capacity` samples (at least 2).
    pub fn new(capacity: usize) -> Self {
        Self {
            samples: VecDeque::with_capacity(capacity.clamp(2, 4096)),
            capacity: capacity.max(2),
        }
    }

    /// Number of samples held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// True when no sample is held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Forgets every sample (after a reboot or a jump of the clock).
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// Inserts a sample at its place in time (samples mostly arrive in order, so this is O(1)
    /// then); the oldest sample goes when the track is full.
    pub fn insert(&mut self, time_us: u64, q_body_to_ned: [f64; 4]) -> AttitudeInsert {
        let Some(q) = normalize_quaternion(q_body_to_ned) else {
            return AttitudeInsert::Invalid;
        };
        let pos = self.samples.iter().rposition(|(t, _)| *t <= time_us);
        if let Some(i) = pos
            && self.samples[i].0 == time_us
        {
            return AttitudeInsert::Duplicate;
        }
        let at = pos.map_or(0, |i| i + 1);
        self.samples.insert(at, (time_us, q));
        while self.samples.len() > self.capacity {
            self.samples.pop_front();
        }
        AttitudeInsert::Stored
    }

    /// Drops samples that no request at or after `time_us` can need: all but the newest one at or
    /// before `time_us`.
    pub fn prune_before(&mut self, time_us: u64) {
        while self.samples.len() >= 2 && self.samples[1].0 <= time_us {
            self.samples.pop_front();
        }
    }

    /// The attitude (body → NED rotation) at `time_us`: slerp between the samples around it, or
    /// the nearest sample when the time is outside the track; an error when the nearest sample is
    /// more than `max_age_us` away.
    pub fn rotation_at(&self, time_us: u64, max_age_us: u64) -> Result<Matrix3<f64>, AttitudeError> {
        self.quaternion_at(time_us, max_age_us).map(rotation_from_quaternion)
    }

    /// The attitude quaternion at `time_us`; see [`AttitudeTrack::rotation_at`].
    pub fn quaternion_at(&self, time_us: u64, max_age_us: u64) -> Result<[f64; 4], AttitudeError> {
        let stale = |age_us| {
            Err(AttitudeError::Stale {
                age_us,
                limit_us: max_age_us,
            })
        };
        // Index of the first sample after `time_us`; requests are near the front, so a binary
        // search beats a scan only for long tracks, and costs nothing for short ones.
        let after = self.samples.partition_point(|(t, _)| *t <= time_us);
        let before = after.checked_sub(1).map(|i| self.samples[i]);
        let next = self.samples.get(after).copied();
        match (before, next) {
            (None, None) => stale(u64::MAX),
            (Some((t0, q0)), None) => {
                let age = time_us - t0;
                if age <= max_age_us { Ok(q0) } else { stale(age) }
            }
            (None, Some((t1, q1))) => {
                let age = t1 - time_us;
                if age <= max_age_us { Ok(q1) } else { stale(age) }
            }
            (Some((t0, q0)), Some((t1, q1))) => {
                let age = (time_us - t0).min(t1 - time_us);
                if age > max_age_us {
                    return stale(age);
                }
                if time_us == t0 {
                    return Ok(q0);
                }
                let frac = (time_us - t0) as f64 / (t1 - t0) as f64;
                Ok(slerp(q0, q1, frac))
            }
        }
    }
}

/// Running sums of one feedback interval's IMU pieces, from which [`IntervalAccumulator::finish`]
/// builds the [`Interval3`] model of the module documentation.
///
/// Times are offsets (s) from the interval's start t_{k−1}. The sums are kept in a form that does
/// not need T until the end: Σ a dt (T − m) = T Σ a dt − Σ a dt m, and likewise for the others.
#[derive(Debug, Clone, PartialEq)]
pub struct IntervalAccumulator {
    gravity_mps2: f64,
    pieces: usize,
    covered_s: f64,
    // Plain arrays rather than nalgebra types: this runs twice per IMU sample, and unoptimised
    // (debug, test) builds are several times faster this way.
    /// Σ a dt and Σ a dt m (NED).
    a_dt: [f64; 3],
    a_dt_m: [f64; 3],
    /// Σ R dt and Σ R dt m, row-major.
    r_dt: [[f64; 3]; 3],
    r_dt_m: [[f64; 3]; 3],
    /// Per body axis l, with c = R[:, l] and the upper triangle (00, 01, 02, 11, 12, 22) of c cᵀ:
    /// Σ dt c cᵀ, Σ dt m c cᵀ, Σ (dt m² + dt³/12) c cᵀ.
    cc0: [[f64; 6]; 3],
    cc1: [[f64; 6]; 3],
    cc2: [[f64; 6]; 3],
}

/// Row and column of each entry of the packed upper triangle.
const UPPER: [(usize, usize); 6] = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)];

impl IntervalAccumulator {
    /// An empty interval with gravity of magnitude `gravity_mps2` (down).
    pub fn new(gravity_mps2: f64) -> Self {
        Self {
            gravity_mps2,
            pieces: 0,
            covered_s: 0.0,
            a_dt: [0.0; 3],
            a_dt_m: [0.0; 3],
            r_dt: [[0.0; 3]; 3],
            r_dt_m: [[0.0; 3]; 3],
            cc0: [[0.0; 6]; 3],
            cc1: [[0.0; 6]; 3],
            cc2: [[0.0; 6]; 3],
        }
    }

    /// Empties the sums for a new interval.
    pub fn reset(&mut self) {
        *self = Self::new(self.gravity_mps2);
    }

    /// Number of pieces added since the last reset.
    pub fn pieces(&self) -> usize {
        self.pieces
    }

    /// Total duration of the pieces added (s); equals T when they tile the interval.
    pub fn covered_s(&self) -> f64 {
        self.covered_s
    }

    /// The kinematic acceleration R f + g (NED, m/s²) of specific force `f_body_mps2` at attitude
    /// `r_body_to_ned`.
    pub fn acceleration_ned_mps2(&self, f_body_mps2: &Vector3<f64>, r_body_to_ned: &Matrix3<f64>) -> Vector3<f64> {
        let mut a = [0.0, 0.0, self.gravity_mps2];
        for (j, aj) in a.iter_mut().enumerate() {
            for l in 0..3 {
                *aj += r_body_to_ned[(j, l)] * f_body_mps2[l];
            }
        }
        Vector3::from(a)
    }

    /// Adds one piece: `dt_s` long, starting `start_s` after the interval's start, with specific
    /// force `f_body_mps2` held over it and the attitude `r_body_to_ned` that goes with it.
    pub fn add_piece(&mut self, start_s: f64, dt_s: f64, f_body_mps2: &Vector3<f64>, r_body_to_ned: &Matrix3<f64>) {
        self.add_weighted_piece(start_s, dt_s, f_body_mps2, r_body_to_ned, 1.0);
    }

    /// [`Self::add_piece`] with the piece's noise shape scaled by `noise_weight`: a hold over
    /// lost samples carries more noise than the continuous-white model gives its duration (the
    /// weight is the assembler's, see `crate::ingest::assemble::bridge`). Δv, Δp and the bias
    /// terms do not depend on it.
    pub fn add_weighted_piece(
        &mut self,
        start_s: f64,
        dt_s: f64,
        f_body_mps2: &Vector3<f64>,
        r_body_to_ned: &Matrix3<f64>,
        noise_weight: f64,
    ) {
        if dt_s <= 0.0 {
            return;
        }
        let m = start_s + dt_s / 2.0;
        let dt_m = dt_s * m;
        let w2 = dt_m * m + dt_s * dt_s * dt_s / 12.0;
        let r: [[f64; 3]; 3] = std::array::from_fn(|j| std::array::from_fn(|l| r_body_to_ned[(j, l)]));
        for (j, row) in r.iter().enumerate() {
            let a = row[0] * f_body_mps2[0]
                + row[1] * f_body_mps2[1]
                + row[2] * f_body_mps2[2]
                + if j == 2 { self.gravity_mps2 } else { 0.0 };
            self.a_dt[j] += a * dt_s;
            self.a_dt_m[j] += a * dt_m;
            for (l, r_jl) in row.iter().enumerate() {
                self.r_dt[j][l] += r_jl * dt_s;
                self.r_dt_m[j][l] += r_jl * dt_m;
            }
        }
        let sums = self.cc0.iter_mut().zip(self.cc1.iter_mut()).zip(self.cc2.iter_mut());
        for (l, ((c0, c1), c2)) in sums.enumerate() {
            for (k, (a, b)) in UPPER.iter().enumerate() {
                let cc = r[*a][l] * r[*b][l] * noise_weight;
                c0[k] += cc * dt_s;
                c1[k] += cc * dt_m;
                c2[k] += cc * w2;
            }
        }
        self.pieces += 1;
        self.covered_s += dt_s;
    }

    /// Velocity change Δv = Σ a dt (NED, m/s) so far.
    pub fn delta_v_mps(&self) -> Vector3<f64> {
        Vector3::from(self.a_dt)
    }

    /// The interval model for an interval of length `dt_s` (T) with the given per-body-axis bias
    /// models.
    pub fn finish(&self, dt_s: f64, bias: &[BiasModel; 3]) -> Interval3 {
        let T = dt_s;
        let mut f = SMatrix::<f64, STATES, STATES>::identity();
        let mut u = SVector::<f64, STATES>::zeros();
        let mut q_b = SMatrix::<f64, STATES, STATES>::zeros();
        let mut q_a_shape = [SMatrix::<f64, STATES, STATES>::zeros(); AXES];
        let o = |j: usize| STATES_PER_AXIS * j;
        for j in 0..3 {
            u[o(j) + POS] = self.a_dt[j] * T - self.a_dt_m[j];
            u[o(j) + VEL] = self.a_dt[j];
            f[(o(j) + POS, o(j) + VEL)] = T;
            for l in 0..3 {
                f[(o(j) + VEL, o(l) + BIAS)] = -self.r_dt[j][l];
                f[(o(j) + POS, o(l) + BIAS)] = -(self.r_dt[j][l] * T - self.r_dt_m[j][l]);
            }
        }
        for l in 0..3 {
            f[(o(l) + BIAS, o(l) + BIAS)] = (-T / bias[l].tau_s).exp();
            q_b[(o(l) + BIAS, o(l) + BIAS)] = bias[l].step_variance_m2s4(T);
            let shape = &mut q_a_shape[l];
            for (k, (j, i)) in UPPER.iter().copied().enumerate() {
                let rr = self.cc0[l][k] * (T * T) - self.cc1[l][k] * (2.0 * T) + self.cc2[l][k];
                let rv = self.cc0[l][k] * T - self.cc1[l][k];
                let vv = self.cc0[l][k];
                for (a, b) in [(j, i), (i, j)] {
                    shape[(o(a) + POS, o(b) + POS)] = rr;
                    shape[(o(a) + POS, o(b) + VEL)] = rv;
                    shape[(o(a) + VEL, o(b) + POS)] = rv;
                    shape[(o(a) + VEL, o(b) + VEL)] = vv;
                }
            }
        }
        Interval {
            dt_s: T,
            f,
            u,
            q_a_shape,
            q_b,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::quaternion::quaternion_from_euler_zyx;

    #[test]
    fn quaternion_rotation_is_orthonormal_and_matches_euler_yaw() {
        let q = quaternion_from_euler_zyx(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let r = rotation_from_quaternion(q);
        // Yaw 90°: body forward (x) points east.
        assert!((r * Vector3::x() - Vector3::y()).norm() < 1e-15);
        let q = normalize_quaternion([0.3, -0.2, 0.9, 0.1]).unwrap();
        let r = rotation_from_quaternion(q);
        assert!((r * r.transpose() - Matrix3::identity()).norm() < 1e-14);
        assert!((r.determinant() - 1.0).abs() < 1e-14);
    }

    #[test]
    fn slerp_halfway_is_half_the_angle_and_takes_the_short_arc() {
        let q0 = quaternion_from_euler_zyx(0.0, 0.0, 0.0);
        let q1 = quaternion_from_euler_zyx(0.0, 0.0, 1.0);
        let h = slerp(q0, q1, 0.5);
        let e = quaternion_from_euler_zyx(0.0, 0.0, 0.5);
        assert!(h.iter().zip(&e).all(|(a, b)| (a - b).abs() < 1e-12), "{h:?}");
        // −q1 is the same rotation: the result must be too.
        let h2 = slerp(q0, q1.map(|v| -v), 0.5);
        assert!(h2.iter().zip(&e).all(|(a, b)| (a - b).abs() < 1e-12), "{h2:?}");
    }

    #[test]
    fn attitude_track_interpolates_holds_and_refuses_stale() {
        let mut tr = AttitudeTrack::new(16);
        assert_eq!(
            tr.insert(1_000_000, quaternion_from_euler_zyx(0.0, 0.0, 0.0)),
            AttitudeInsert::Stored
        );
        assert_eq!(
            tr.insert(1_100_000, quaternion_from_euler_zyx(0.0, 0.0, 0.2)),
            AttitudeInsert::Stored
        );
        assert_eq!(
            tr.insert(1_100_000, quaternion_from_euler_zyx(0.0, 0.0, 0.2)),
            AttitudeInsert::Duplicate
        );
        assert_eq!(tr.insert(1_050_000, [f64::NAN, 0.0, 0.0, 0.0]), AttitudeInsert::Invalid);
        let q = tr.quaternion_at(1_050_000, 100_000).unwrap();
        let e = quaternion_from_euler_zyx(0.0, 0.0, 0.1);
        assert!(q.iter().zip(&e).all(|(a, b)| (a - b).abs() < 1e-12));
        assert!(tr.quaternion_at(1_150_000, 100_000).is_ok());
        assert!(matches!(
            tr.quaternion_at(1_300_000, 100_000),
            Err(AttitudeError::Stale { age_us: 200_000, .. })
        ));
        tr.prune_before(1_100_000);
        assert_eq!(tr.len(), 1);
    }

    #[test]
    fn attitude_track_is_bounded() {
        let mut tr = AttitudeTrack::new(8);
        for i in 0..100u64 {
            tr.insert(i * 1000, [1.0, 0.0, 0.0, 0.0]);
        }
        assert_eq!(tr.len(), 8);
    }
}
