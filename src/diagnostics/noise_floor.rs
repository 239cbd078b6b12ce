//! The accelerometer's high-band noise floor from the IMU alone: the specific force's power
//! spectral density above the feedback bandwidth, as a white-equivalent S_v per body axis.
//!
//! Welch's method (P. D. Welch, IEEE Trans. Audio Electroacoustics 15(2), 1967): segments of
//! N = 2^k samples (about [`SEGMENT_S`] long), 50 % overlap, a least-squares line removed (the
//! manoeuvres and gravity), a Hann window w, and the **two-sided** density
//!
//! ```text
//! P(f_k) = dt · |Σ_i w_i x_i e^{−2πi ik/N}|² / Σ_i w_i²     (m²/s⁴/Hz = m²/s³)
//! ```
//!
//! averaged over segments; white samples of variance σ² give P = σ²·dt = S_v (a datasheet's
//! one-sided density would be 2·S_v). The band is [min(f_N/4, f_hi/2), f_hi] with f_N the IMU's
//! Nyquist frequency and f_hi = min(0.9 f_N, the frequency where the accelerometer filter's
//! |H|² falls to 0.1); there the feedback (5–10 Hz GPS) says nothing and the vehicle's motion
//! has no power, so what is left is sensor noise and vibration. Each bin is divided by the
//! aliased filter gain Σ_m |H(f_k + m f_s)|² (the sampled spectrum of filtered white noise), so
//! the floor is the PSD of the white noise *before* the filter, the quantity S_v stands for.
//!
//! An estimate far above the floor says the residual the estimator fitted is not white sensor
//! noise (latency, correlated feedback error, attitude error, a wrong noise model): on real
//! flights the fitted S_v was 17–745 × the floor.

use std::sync::Arc;

use realfft::{RealFftPlanner, RealToComplex};
use serde::Serialize;

use super::imu_sampling::butterworth_power_gain;

/// Target segment length (s).
pub const SEGMENT_S: f64 = 2.5;
/// Samples used to measure the sample period before the first segment.
const RATE_PROBE: usize = 33;
/// Most consecutive lost samples a segment is bridged over ([`NoiseFloor::push`]).
pub const MAX_FILLED_SAMPLES: usize = 3;
/// Aliases summed on each side in the filter correction.
const ALIASES: i32 = 50;

/// The floor per body axis and how it was measured.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoiseFloorResult {
    /// Mean IMU sample rate over the segments used (Hz).
    pub rate_hz: f64,
    /// Segment length (samples).
    pub segment_samples: usize,
    /// Segments averaged.
    pub segments: u64,
    /// Segments dropped because a sample spacing was irregular (a gap or a duplicate).
    pub broken_segments: u64,
    /// Lost samples bridged by interpolation (a lossy link).
    pub filled_samples: u64,
    /// Times the IMU stream changed rate; the floor is measured at the last rate only.
    pub rate_changes: u64,
    /// Frequency band used (Hz).
    pub band_hz: [f64; 2],
    /// White-equivalent two-sided PSD per body axis before the accelerometer filter (m²/s³).
    pub s_v_floor_m2s3: [f64; 3],
}

/// Online Welch estimate of the specific force's spectrum; memory: one segment per axis and one
/// spectrum sum per axis.
pub struct NoiseFloor {
    /// Sample period measured from the first samples (s), once known.
    nominal_dt_s: Option<f64>,
    n: usize,
    fft: Option<Arc<dyn RealToComplex<f64>>>,
    window: Vec<f64>,
    times_us: Vec<u64>,
    samples: [Vec<f64>; 3],
    psd_sum: [Vec<f64>; 3],
    segments: u64,
    broken: u64,
    dt_sum_s: f64,
    /// Consecutive samples spaced alike but off the nominal period (a new stream rate).
    off_rate_run: usize,
    /// The spacing of that run (s).
    off_rate_dt_s: f64,
    /// Times the stream rate changed and the estimate started again at the new one.
    rate_changes: u64,
    /// Lost samples filled by interpolation.
    filled: u64,
}

impl Default for NoiseFloor {
    fn default() -> Self {
        Self::new()
    }
}

impl std::fmt::Debug for NoiseFloor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("NoiseFloor")
            .field("segment_samples", &self.n)
            .field("segments", &self.segments)
            .finish_non_exhaustive()
    }
}

impl NoiseFloor {
    /// An empty estimate; the accelerometer filter is given when the result is taken (a vehicle
    /// parameter may arrive after the first samples).
    pub fn new() -> Self {
        Self {
            nominal_dt_s: None,
            n: 0,
            fft: None,
            window: Vec::new(),
            times_us: Vec::new(),
            samples: Default::default(),
            psd_sum: Default::default(),
            segments: 0,
            broken: 0,
            dt_sum_s: 0.0,
            off_rate_run: 0,
            off_rate_dt_s: 0.0,
            rate_changes: 0,
            filled: 0,
        }
    }

    /// Adds one IMU sample (time µs, specific force in the body frame, m/s²).
    ///
    /// A gap of up to [`MAX_FILLED_SAMPLES`] lost samples (a lossy link drops single frames) is
    /// filled by linear interpolation between its neighbours, so a segment survives it: at 2–5 %
    /// random loss no segment of 256 samples is ever whole (0.95²⁵⁶ ≈ 2e-6), and the check
    /// could not be computed at all. An interpolated sample carries half a white sample's
    /// variance, so the floor reads low by about half the loss fraction (2.5 % at 5 % loss),
    /// against a 30× limit.
    pub fn push(&mut self, time_us: u64, f_body_mps2: [f64; 3]) {
        if let (Some(&last), Some(dt)) = (self.times_us.last(), self.nominal_dt_s) {
            let step_s = time_us as f64 * 1e-6 - last as f64 * 1e-6;
            let periods = (step_s / dt).round();
            if periods >= 2.0 && periods <= (MAX_FILLED_SAMPLES + 1) as f64 && (step_s / dt - periods).abs() < 0.5 {
                let previous: [f64; 3] = std::array::from_fn(|a| *self.samples[a].last().expect("with the time"));
                let k = periods as u64;
                for j in 1..k {
                    let w = j as f64 / k as f64;
                    let t = last + (j * (time_us - last)) / k;
                    self.filled += 1;
                    self.append(
                        t,
                        std::array::from_fn(|a| previous[a] + w * (f_body_mps2[a] - previous[a])),
                    );
                }
                self.off_rate_run = 0;
                self.append(time_us, f_body_mps2);
                return;
            }
            if !(step_s > 0.5 * dt && step_s < 1.5 * dt) {
                if self.times_us.len() > 1 {
                    self.broken += 1;
                }
                self.clear();
                self.note_off_rate(step_s);
            } else {
                self.off_rate_run = 0;
            }
        } else if let Some(&last) = self.times_us.last()
            && time_us <= last
        {
            self.clear();
        }
        self.append(time_us, f_body_mps2);
    }

    /// Appends one sample and processes a segment once one is whole.
    fn append(&mut self, time_us: u64, f_body_mps2: [f64; 3]) {
        self.times_us.push(time_us);
        for (buf, v) in self.samples.iter_mut().zip(f_body_mps2) {
            buf.push(v);
        }
        if self.nominal_dt_s.is_none() && self.times_us.len() == RATE_PROBE {
            self.set_rate();
        }
        if self.n > 0 && self.times_us.len() == self.n {
            self.process_segment();
            let half = self.n / 2;
            self.times_us.drain(..half);
            for buf in &mut self.samples {
                buf.drain(..half);
            }
        }
    }

    /// A step off the nominal period: [`RATE_PROBE`] of them in a row, spaced alike, mean the
    /// stream now runs at another rate (a rate request answered, another ground station's
    /// change). The estimate then starts again at the new rate: the newest rate is the one the
    /// estimator integrates, and a spectrum summed over two rates means neither.
    fn note_off_rate(&mut self, step_s: f64) {
        let alike = self.off_rate_run > 0 && step_s > 0.5 * self.off_rate_dt_s && step_s < 1.5 * self.off_rate_dt_s;
        if !alike {
            self.off_rate_run = 0;
            self.off_rate_dt_s = step_s;
        }
        self.off_rate_run += 1;
        if self.off_rate_run >= RATE_PROBE && step_s > 0.0 {
            // The sample being pushed starts the new rate's probe.
            let (broken, changes, filled) = (self.broken, self.rate_changes + 1, self.filled);
            *self = Self::new();
            self.broken = broken;
            self.rate_changes = changes;
            self.filled = filled;
        }
    }

    fn clear(&mut self) {
        self.times_us.clear();
        for buf in &mut self.samples {
            buf.clear();
        }
    }

    /// Measures the period from the probe (median spacing) and plans the FFT.
    fn set_rate(&mut self) {
        let mut steps: Vec<f64> = self.times_us.windows(2).map(|w| (w[1] - w[0]) as f64 * 1e-6).collect();
        steps.sort_by(f64::total_cmp);
        let dt = steps[steps.len() / 2];
        if dt <= 0.0 {
            self.clear();
            return;
        }
        self.nominal_dt_s = Some(dt);
        self.n = ((SEGMENT_S / dt).round() as usize).next_power_of_two().clamp(32, 8192);
        self.fft = Some(RealFftPlanner::<f64>::new().plan_fft_forward(self.n));
        // Hann window.
        self.window = (0..self.n)
            .map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / self.n as f64).cos())
            .collect();
        for sum in &mut self.psd_sum {
            *sum = vec![0.0; self.n / 2 + 1];
        }
        // Samples of the probe with an odd spacing start over.
        let ok = self.times_us.windows(2).all(|w| {
            let s = (w[1] - w[0]) as f64 * 1e-6;
            s > 0.5 * dt && s < 1.5 * dt
        });
        if !ok {
            self.clear();
        }
    }

    fn process_segment(&mut self) {
        let n = self.n;
        let fft = self.fft.as_ref().expect("planned with the rate").clone();
        let dt = (self.times_us[n - 1] - self.times_us[0]) as f64 * 1e-6 / (n - 1) as f64;
        let w2: f64 = self.window.iter().map(|w| w * w).sum();
        // Least-squares line against the sample index: x̄ and slope Σ(i−ī)(x−x̄)/Σ(i−ī)².
        let i_mean = (n - 1) as f64 / 2.0;
        let i_var: f64 = (0..n).map(|i| (i as f64 - i_mean).powi(2)).sum();
        let mut input = fft.make_input_vec();
        let mut spectrum = fft.make_output_vec();
        for axis in 0..3 {
            let x = &self.samples[axis];
            let mean = x.iter().sum::<f64>() / n as f64;
            let slope = x
                .iter()
                .enumerate()
                .map(|(i, v)| (i as f64 - i_mean) * (v - mean))
                .sum::<f64>()
                / i_var;
            for (i, slot) in input.iter_mut().enumerate() {
                *slot = (x[i] - mean - slope * (i as f64 - i_mean)) * self.window[i];
            }
            fft.process(&mut input, &mut spectrum).expect("buffers from the plan");
            for (sum, c) in self.psd_sum[axis].iter_mut().zip(&spectrum) {
                *sum += dt * c.norm_sqr() / w2;
            }
        }
        self.segments += 1;
        self.dt_sum_s += dt;
    }

    /// The IMU's sample rate (Hz): the median spacing of the first samples at the rate now in
    /// force; `None` before the first 33 samples. Known long before the first whole segment,
    /// and whatever the band holds, so the IMU-sampling check never waits for the spectrum.
    pub fn sample_rate_hz(&self) -> Option<f64> {
        self.nominal_dt_s.map(|dt| 1.0 / dt)
    }

    /// The band [low, high] (Hz) used at sample rate `rate_hz` behind an `order`-th order
    /// low-pass at `cutoff_hz`.
    pub fn band_hz(rate_hz: f64, cutoff_hz: f64, order: u32) -> [f64; 2] {
        let nyquist = rate_hz / 2.0;
        // |H|² = 0.1 at f_c · 9^(1/2n).
        let attenuated = cutoff_hz * 9f64.powf(1.0 / (2.0 * order as f64));
        let high = (0.9 * nyquist).min(attenuated);
        [(nyquist / 4.0).min(high / 2.0), high]
    }

    /// The floor for an accelerometer behind an `order`-th order Butterworth low-pass at
    /// `cutoff_hz` (`f64::INFINITY` for none); `None` before the first whole segment.
    pub fn result(&self, cutoff_hz: f64, order: u32) -> Option<NoiseFloorResult> {
        if self.segments == 0 {
            return None;
        }
        let dt = self.dt_sum_s / self.segments as f64;
        let rate_hz = 1.0 / dt;
        let band = Self::band_hz(rate_hz, cutoff_hz, order);
        let df = rate_hz / self.n as f64;
        let bins: Vec<usize> = (1..self.n / 2)
            .filter(|&k| (k as f64 * df) >= band[0] && (k as f64 * df) <= band[1])
            .collect();
        if bins.is_empty() {
            return None;
        }
        let aliased_gain = |f: f64| -> f64 {
            if cutoff_hz.is_infinite() {
                // No filter: the samples are the sensor's, white at σ²·dt.
                return 1.0;
            }
            (-ALIASES..=ALIASES)
                .map(|m| butterworth_power_gain(f + m as f64 * rate_hz, cutoff_hz, order))
                .sum()
        };
        let s_v_floor_m2s3 = std::array::from_fn(|axis| {
            bins.iter()
                .map(|&k| self.psd_sum[axis][k] / self.segments as f64 / aliased_gain(k as f64 * df))
                .sum::<f64>()
                / bins.len() as f64
        });
        Some(NoiseFloorResult {
            rate_hz,
            segment_samples: self.n,
            segments: self.segments,
            broken_segments: self.broken,
            filled_samples: self.filled,
            rate_changes: self.rate_changes,
            band_hz: band,
            s_v_floor_m2s3,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stream_that_changes_rate_is_measured_at_its_new_rate() {
        // 50 Hz for 20 s (a vehicle's default), then 200 Hz (the request answered).
        let mut floor = NoiseFloor::new();
        let mut t_us = 0u64;
        for _ in 0..1000 {
            floor.push(t_us, [0.0, 0.0, -9.8]);
            t_us += 20_000;
        }
        for i in 0..40_000u64 {
            let x = if i % 2 == 0 { 0.01 } else { -0.01 };
            floor.push(t_us, [x, 0.0, -9.8]);
            t_us += 5_000;
        }
        let r = floor.result(f64::INFINITY, 2).expect("segments at 200 Hz");
        assert!((r.rate_hz - 200.0).abs() < 1e-6, "{}", r.rate_hz);
        assert_eq!(r.rate_changes, 1);
    }
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    /// Regression (issue 16/17): at 5 % random frame loss no 256-sample segment was ever whole,
    /// the floor was never computed, and the verdict (which now refuses a check it cannot
    /// compute) refused every lossy flight. Single lost samples are bridged: the floor is
    /// computed and reads the white PSD within the interpolation's ~½·loss low bias and the
    /// estimate's own spread (≈ 1/√(segments · bins) ≈ 1 %).
    #[test]
    fn a_lossy_stream_still_gives_its_floor() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let (rate, s_v) = (100.0f64, 1e-3);
        let sd = (s_v * rate).sqrt();
        let mut floor = NoiseFloor::new();
        let mut dropped = 0u64;
        for i in 0..60_000u64 {
            let n: [f64; 3] = std::array::from_fn(|_| {
                let z: f64 = StandardNormal.sample(&mut rng);
                sd * z
            });
            let u: f64 = rand::RngExt::random(&mut rng);
            if i > 100 && u < 0.05 {
                dropped += 1;
                continue;
            }
            floor.push(i * 10_000, [n[0], n[1], -9.8 + n[2]]);
        }
        let r = floor.result(f64::INFINITY, 2).expect("the floor of a lossy stream");
        assert!(r.filled_samples > dropped * 9 / 10, "{} of {dropped}", r.filled_samples);
        for a in 0..3 {
            let ratio = r.s_v_floor_m2s3[a] / s_v;
            assert!((0.93..1.03).contains(&ratio), "axis {a}: {ratio}");
        }
    }

    #[test]
    fn white_noise_of_known_psd_gives_its_two_sided_psd() {
        // 100 Hz, S_v = (2e-3, 5e-4, 1e-2) m²/s³ → per-sample std √(S_v · rate), 600 s, with a
        // large slow manoeuvre and gravity on z that the detrend and band must ignore. Segments
        // of 256 (2.56 s) with 50 % overlap: ~468 segments × ~77 bins; Hann-overlapped averages
        // have relative std ≈ 1/√(bins·segments·0.5) < 1 %; accept 5 %.
        let rate = 100.0;
        let s_v = [2e-3, 5e-4, 1e-2];
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let mut floor = NoiseFloor::new();
        for i in 0..60_000u64 {
            let t = i as f64 / rate;
            let f = std::array::from_fn(|a| {
                let n: f64 = StandardNormal.sample(&mut rng);
                let motion = 2.0 * (2.0 * std::f64::consts::PI * t / 20.0 + a as f64).sin();
                let g = if a == 2 { -9.80665 } else { 0.0 };
                g + motion + n * (s_v[a] * rate).sqrt()
            });
            floor.push(1_000_000 + (t * 1e6).round() as u64, f);
        }
        let r = floor.result(f64::INFINITY, 2).unwrap();
        assert!((r.rate_hz - rate).abs() < 1e-6 && r.segment_samples == 256 && r.broken_segments == 0);
        assert!((r.band_hz[0] - 12.5).abs() < 1e-9 && (r.band_hz[1] - 45.0).abs() < 1e-9);
        for (a, (got, want)) in r.s_v_floor_m2s3.iter().zip(s_v).enumerate() {
            assert!((got / want - 1.0).abs() < 0.05, "axis {a}: {:?}", r.s_v_floor_m2s3);
        }
    }

    #[test]
    fn filtered_sampled_noise_is_corrected_to_the_sensor_psd() {
        // White noise of PSD 1e-3 at 1 kHz through a 20 Hz 2nd-order Butterworth (bilinear),
        // sampled at 50 Hz (every 20th value): the floor undoes the filter and its aliases.
        // Band 6.25–22.5 Hz, ~300 segments of 128: accept 6 %.
        let (fs, fc, decim, s_v) = (1000.0_f64, 20.0_f64, 20usize, 1e-3_f64);
        let ([b0, b1, b2], [a1, a2]) = crate::diagnostics::butterworth2_bilinear(fs, fc);
        let mut rng = rand::rngs::StdRng::seed_from_u64(6);
        let mut state = [[0.0_f64; 4]; 3];
        let mut floor = NoiseFloor::new();
        for i in 0..400_000usize {
            let mut out = [0.0; 3];
            for (a, st) in state.iter_mut().enumerate() {
                let x: f64 = StandardNormal.sample(&mut rng);
                let x = x * (s_v * fs).sqrt();
                let y = b0 * x + b1 * st[0] + b2 * st[1] - a1 * st[2] - a2 * st[3];
                *st = [x, st[0], y, st[2]];
                out[a] = y;
            }
            if i % decim == 0 {
                floor.push(1000 * i as u64, out);
            }
        }
        let r = floor.result(fc, 2).unwrap();
        for a in 0..3 {
            assert!(
                (r.s_v_floor_m2s3[a] / s_v - 1.0).abs() < 0.06,
                "axis {a}: {:?} band {:?}",
                r.s_v_floor_m2s3,
                r.band_hz
            );
        }
    }

    #[test]
    fn a_gap_breaks_the_segment_and_is_counted() {
        let mut floor = NoiseFloor::new();
        // Two runs of 300 samples at 100 Hz (segments of 256) with a 2 s gap: one segment each.
        for i in 0..300u64 {
            floor.push(i * 10_000, [0.0; 3]);
        }
        for i in 0..300u64 {
            floor.push(5_000_000 + i * 10_000, [0.0; 3]);
        }
        let r = floor.result(f64::INFINITY, 2).unwrap();
        assert_eq!((r.segments, r.broken_segments), (2, 1), "{r:?}");
    }
}
