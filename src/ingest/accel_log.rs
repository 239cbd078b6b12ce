//! Running integrals of the kinematic acceleration of the recent IMU pieces, so the velocity
//! and position change over any recent window cost a lookup instead of an integration.
//!
//! The latency profile's shadow chains ([`crate::pipeline::latency`]) need, for every feedback
//! epoch, the IMU input over the interval between two feedback samples shifted by their own
//! delay. The IMU stream is the same for every delay, so one assembler logs its pieces here
//! (`a = R f + g`, NED, held constant over each piece: the same pieces its own intervals
//! integrate) and every shadow reads its windows from the log. With
//!
//! ```text
//! A(t) = ∫₀ᵗ a ds,   B(t) = ∫₀ᵗ A ds
//! Δv[t₀, t₁] = A(t₁) − A(t₀),   Δp[t₀, t₁] = ∫_{t₀}^{t₁} a(s) (t₁ − s) ds = B(t₁) − B(t₀) − A(t₀) (t₁ − t₀)
//! ```
//!
//! (the second by parts), which are the `Δv` and `Δp` of [`crate::ingest::strapdown`] exactly
//! for piecewise-constant `a`. A and B are evaluated inside a piece from its start values:
//! `A(s + τ) = A(s) + a τ`, `B(s + τ) = B(s) + A(s) τ + a τ²/2`. Over a long record A stays of
//! the order of the velocity and B of the displacement, so f64 keeps them to ≈ 1e-12 m.
//!
//! Pieces without usable IMU data (a gap, a stale attitude) are kept as holes: a window that
//! touches one is [`Window::Missing`]. Memory is bounded by the time kept.

use std::collections::VecDeque;

use nalgebra::Vector3;

/// One piece: [start, end) with its constant acceleration (`None`: no data) and the running
/// integrals at its start.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Piece {
    start_us: u64,
    end_us: u64,
    accel_mps2: Option<Vector3<f64>>,
    /// A at the start (m/s).
    a_int: Vector3<f64>,
    /// B at the start (m).
    b_int: Vector3<f64>,
    /// Holes before this piece, counted from the log's start.
    holes_before: u64,
}

impl Piece {
    fn accel(&self) -> Vector3<f64> {
        self.accel_mps2.unwrap_or_else(Vector3::zeros)
    }

    /// (A, B) at `t_us` within the piece.
    fn integrals_at(&self, t_us: u64) -> (Vector3<f64>, Vector3<f64>) {
        let tau = t_us.saturating_sub(self.start_us) as f64 * 1e-6;
        let a = self.accel();
        (
            self.a_int + a * tau,
            self.b_int + self.a_int * tau + a * (0.5 * tau * tau),
        )
    }

    fn end_integrals(&self) -> (Vector3<f64>, Vector3<f64>) {
        self.integrals_at(self.end_us)
    }
}

/// What the log can say of a window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Window {
    /// The IMU has not reached the window's end yet.
    NotYet,
    /// Part of the window has no usable IMU data, or is older than the log.
    Missing,
    /// The position and velocity change over the window (NED, m and m/s).
    Change {
        /// Δp (m).
        delta_p_m: Vector3<f64>,
        /// Δv (m/s).
        delta_v_mps: Vector3<f64>,
    },
}

/// The log; see the module documentation.
#[derive(Debug, Clone)]
pub struct AccelerationLog {
    pieces: VecDeque<Piece>,
    keep_us: u64,
}

impl AccelerationLog {
    /// A log that keeps the last `keep_s` seconds of pieces.
    pub fn new(keep_s: f64) -> Self {
        Self {
            pieces: VecDeque::new(),
            keep_us: (keep_s.max(0.0) * 1e6) as u64,
        }
    }

    /// Forgets every piece (the stream's clock was reset).
    pub fn clear(&mut self) {
        self.pieces.clear();
    }

    /// Appends the piece [`from_us`, `to_us`) with acceleration `accel_mps2` (`None`: no usable
    /// data). A piece that does not follow the last one leaves a hole between them; one that
    /// starts before the last one's end (the clock went back) starts the log again.
    pub fn push(&mut self, from_us: u64, to_us: u64, accel_mps2: Option<Vector3<f64>>) {
        if to_us <= from_us {
            return;
        }
        let next = match self.pieces.back() {
            None => Piece {
                start_us: from_us,
                end_us: to_us,
                accel_mps2,
                a_int: Vector3::zeros(),
                b_int: Vector3::zeros(),
                holes_before: 0,
            },
            Some(last) if from_us < last.end_us => {
                self.pieces.clear();
                return self.push(from_us, to_us, accel_mps2);
            }
            Some(last) => {
                if from_us > last.end_us {
                    self.push(last.end_us, from_us, None);
                    return self.push(from_us, to_us, accel_mps2);
                }
                let (a_int, b_int) = last.end_integrals();
                Piece {
                    start_us: from_us,
                    end_us: to_us,
                    accel_mps2,
                    a_int,
                    b_int,
                    holes_before: last.holes_before + u64::from(last.accel_mps2.is_none()),
                }
            }
        };
        self.pieces.push_back(next);
        while self.pieces.front().is_some_and(|p| p.end_us + self.keep_us < to_us) {
            self.pieces.pop_front();
        }
    }

    /// The end of the newest piece (µs), if any.
    pub fn covered_until_us(&self) -> Option<u64> {
        self.pieces.back().map(|p| p.end_us)
    }

    /// The position and velocity change over [`t0_us`, `t1_us`].
    pub fn window(&self, t0_us: u64, t1_us: u64) -> Window {
        let (Some(first), Some(last)) = (self.pieces.front(), self.pieces.back()) else {
            return Window::NotYet;
        };
        if t1_us > last.end_us {
            return Window::NotYet;
        }
        if t0_us < first.start_us || t1_us < t0_us {
            return Window::Missing;
        }
        // The piece holding t: the last one starting at or before it (t1 at a piece's end
        // belongs to that piece).
        let at = |t: u64, closed_end: bool| {
            let i = self.pieces.partition_point(|p| p.start_us <= t);
            let i = i.saturating_sub(1);
            if closed_end && i > 0 && self.pieces[i].start_us == t {
                i - 1
            } else {
                i
            }
        };
        let (i0, i1) = (at(t0_us, false), at(t1_us, t1_us > t0_us));
        let (p0, p1) = (&self.pieces[i0], &self.pieces[i1]);
        let holes = p1.holes_before - p0.holes_before + u64::from(p1.accel_mps2.is_none());
        if holes > 0 || p0.accel_mps2.is_none() {
            return Window::Missing;
        }
        let (a0, b0) = p0.integrals_at(t0_us);
        let (a1, b1) = p1.integrals_at(t1_us);
        let dt_s = (t1_us - t0_us) as f64 * 1e-6;
        Window::Change {
            delta_p_m: b1 - b0 - a0 * dt_s,
            delta_v_mps: a1 - a0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct integration of piecewise-constant pieces over a window: the oracle.
    fn direct(pieces: &[(u64, u64, Vector3<f64>)], t0: u64, t1: u64) -> (Vector3<f64>, Vector3<f64>) {
        let t1_s = t1 as f64 * 1e-6;
        let (mut dp, mut dv) = (Vector3::zeros(), Vector3::zeros());
        for &(s, e, a) in pieces {
            let (s, e) = (s.max(t0), e.min(t1));
            if e <= s {
                continue;
            }
            let (s_s, e_s) = (s as f64 * 1e-6, e as f64 * 1e-6);
            let dt = e_s - s_s;
            let mid = 0.5 * (s_s + e_s);
            dv += a * dt;
            dp += a * dt * (t1_s - mid);
        }
        (dp, dv)
    }

    #[test]
    fn windows_match_direct_integration_and_holes_are_missing() {
        let mut log = AccelerationLog::new(100.0);
        let mut pieces = Vec::new();
        let mut t = 1_000_000u64;
        for k in 0..400u64 {
            let dt = 2_500 + (k * 37 % 11) * 100;
            let a = Vector3::new(
                (k as f64 * 0.1).sin(),
                (k as f64 * 0.07).cos() * 2.0,
                -0.3 + 0.01 * k as f64,
            );
            log.push(t, t + dt, Some(a));
            pieces.push((t, t + dt, a));
            t += dt;
        }
        for (t0, t1) in [
            (1_000_000, 1_100_000),
            (1_012_345, 1_734_567),
            (1_500_000, 1_500_000 + 2_500),
        ] {
            let (dp, dv) = direct(&pieces, t0, t1);
            let Window::Change { delta_p_m, delta_v_mps } = log.window(t0, t1) else {
                panic!("window {t0}–{t1} not available");
            };
            assert!((delta_v_mps - dv).amax() < 1e-12, "{delta_v_mps} vs {dv}");
            assert!((delta_p_m - dp).amax() < 1e-12, "{delta_p_m} vs {dp}");
        }
        assert_eq!(log.window(t - 10, t + 10), Window::NotYet);
        assert_eq!(log.window(500_000, 1_100_000), Window::Missing);
        // A hole: a piece that does not follow the last one.
        log.push(t + 10_000, t + 20_000, Some(Vector3::zeros()));
        assert_eq!(log.window(t - 5_000, t + 15_000), Window::Missing);
        assert!(matches!(log.window(t + 11_000, t + 19_000), Window::Change { .. }));
        assert!(matches!(log.window(t - 5_000, t), Window::Change { .. }));
        // No data in a piece.
        log.push(t + 20_000, t + 30_000, None);
        assert_eq!(log.window(t + 15_000, t + 25_000), Window::Missing);
        // The clock went back: the log starts again.
        log.push(10, 20, Some(Vector3::zeros()));
        assert_eq!(log.covered_until_us(), Some(20));
    }

    #[test]
    fn old_pieces_are_dropped() {
        let mut log = AccelerationLog::new(1.0);
        for k in 0..1000u64 {
            log.push(k * 10_000, (k + 1) * 10_000, Some(Vector3::zeros()));
        }
        assert!(log.pieces.len() <= 102, "{} pieces kept", log.pieces.len());
        assert_eq!(log.window(0, 10_000), Window::Missing);
    }
}
