//! Physical constants and the unit conversions every report uses.
//!
//! S_v (m²/s³) is the two-sided power spectral density of the accelerometer's white noise; the
//! velocity random walk N = √S_v is in m/s/√s, and Allan-variance tables quote it in m/s/√h
//! (1 m/s/√h = 1/60 m/s/√s). Datasheets give a one-sided density N₁ in µg/√Hz, with
//! S_v = N₁²/2 for N₁ in (m/s²)/√Hz.

/// Standard gravity (m/s²), the default magnitude of g and ArduPilot's `GRAVITY_MSS`.
pub const STANDARD_GRAVITY_MPS2: f64 = 9.806_65;

/// Velocity random walk in m/s/√h of a two-sided PSD S_v (m²/s³): 60·√S_v.
pub fn vrw_mps_per_rthour(s_v_m2s3: f64) -> f64 {
    60.0 * s_v_m2s3.max(0.0).sqrt()
}

/// Datasheet (one-sided) noise density in µg/√Hz of a two-sided PSD S_v (m²/s³):
/// N₁ = √(2·S_v) (m/s²)/√Hz, divided by 1 µg = 9.80665e-6 m/s².
pub fn density_ug_per_rthz(s_v_m2s3: f64) -> f64 {
    (2.0 * s_v_m2s3.max(0.0)).sqrt() / (STANDARD_GRAVITY_MPS2 * 1e-6)
}

/// S_v (m²/s³) from a datasheet density in µg/√Hz: the inverse of [`density_ug_per_rthz`].
pub fn s_v_from_density_ug_per_rthz(density: f64) -> f64 {
    let n1 = density * STANDARD_GRAVITY_MPS2 * 1e-6;
    n1 * n1 / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_follow_the_definitions() {
        // 1 m/s/√h is 1/60 m/s/√s, i.e. S_v = 1/3600 m²/s³.
        assert!((vrw_mps_per_rthour(1.0 / 3600.0) - 1.0).abs() < 1e-12);
        // 100 µg/√Hz one-sided: N₁ = 9.80665e-4 (m/s²)/√Hz, S_v = N₁²/2.
        let n1 = 100.0 * STANDARD_GRAVITY_MPS2 * 1e-6;
        assert!((density_ug_per_rthz(n1 * n1 / 2.0) - 100.0).abs() < 1e-9);
    }
}
