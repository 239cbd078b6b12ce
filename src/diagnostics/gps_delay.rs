//! The feedback latency found beside the GPS delay the vehicle's EKF is configured with
//! (ArduPilot `GPS1_DELAY_MS` / `GPS_DELAY_MS`, PX4 `EKF2_GPS_DELAY`): reported, never written.
//! A large difference says the EKF fuses its GPS at the wrong time, which inflates the
//! accelerometer noise it needs under manoeuvres.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::ingest::latency_options::LatencyEstimate;

/// A difference is flagged when it exceeds both this many of the estimate's σ …
pub const FLAG_SIGMAS: f64 = 2.0;
/// … and this (s): finer than the EKF's own 10–20 ms timing does not matter to it.
pub const FLAG_MIN_S: f64 = 0.020;

/// The vehicle's GPS delay parameters, in the order they are looked for (all in ms).
const DELAY_PARAMS: [&str; 3] = ["EKF2_GPS_DELAY", "GPS1_DELAY_MS", "GPS_DELAY_MS"];

/// The comparison.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GpsDelayComparison {
    /// The vehicle parameter compared with.
    pub param: &'static str,
    /// Its value (s).
    pub configured_s: f64,
    /// The latency estimated from the data (s).
    pub estimated_s: f64,
    /// Its standard error (s).
    pub estimated_std_s: f64,
    /// True when they differ by more than [`FLAG_SIGMAS`] σ and [`FLAG_MIN_S`].
    pub differs: bool,
}

impl std::fmt::Display for GpsDelayComparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "GPS delay: {} = {:.0} ms on the vehicle, {:.0} ± {:.0} ms in the data",
            self.param,
            1e3 * self.configured_s,
            1e3 * self.estimated_s,
            1e3 * self.estimated_std_s
        )?;
        if self.differs {
            write!(
                f,
                " — they differ by {:.0} ms: check {} (reported, not written)",
                1e3 * (self.estimated_s - self.configured_s).abs(),
                self.param
            )?;
        }
        Ok(())
    }
}

/// The comparison, or why there is none (said in the summary, so a missing line is never read
/// as a comparison that passed): the latency fixed rather than estimated, its σ not finite, no
/// GPS delay parameter seen, or ArduPilot's 0 ("the receiver driver's default", which the log
/// does not hold).
pub fn compare(
    vehicle_params: &BTreeMap<String, f64>,
    latency: &LatencyEstimate,
) -> Result<GpsDelayComparison, String> {
    if !latency.estimated {
        return Err("the latency was fixed, not estimated".into());
    }
    if !latency.std_s.is_finite() {
        return Err("the latency's standard error could not be computed".into());
    }
    let (param, ms) = DELAY_PARAMS
        .iter()
        .find_map(|&p| vehicle_params.get(p).map(|&v| (p, v)))
        .ok_or_else(|| format!("the vehicle's parameters hold none of {}", DELAY_PARAMS.join(", ")))?;
    if !(ms.is_finite() && ms > 0.0) {
        return Err(format!(
            "{param} is {ms} (the receiver driver's default delay, which the log does not hold)"
        ));
    }
    let configured_s = ms * 1e-3;
    let diff = (latency.delay_s - configured_s).abs();
    Ok(GpsDelayComparison {
        param,
        configured_s,
        estimated_s: latency.delay_s,
        estimated_std_s: latency.std_s,
        differs: diff > FLAG_SIGMAS * latency.std_s && diff > FLAG_MIN_S,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn latency(delay_s: f64, std_s: f64) -> LatencyEstimate {
        LatencyEstimate {
            estimated: true,
            delay_s,
            std_s,
            compensated_s: delay_s,
            placements: 1,
            coarse: Vec::new(),
            fine: Vec::new(),
        }
    }

    #[test]
    fn flagged_only_beyond_two_sigma_and_twenty_ms() {
        let params = BTreeMap::from([("EKF2_GPS_DELAY".to_string(), 110.0)]);
        let near = compare(&params, &latency(0.125, 0.005)).unwrap();
        assert!(!near.differs, "15 ms: under 20 ms");
        let far = compare(&params, &latency(0.200, 0.010)).unwrap();
        assert!(far.differs, "90 ms at 10 ms σ");
        assert!(far.to_string().contains("differ by 90 ms"), "{far}");
        let vague = compare(&params, &latency(0.200, 0.050)).unwrap();
        assert!(!vague.differs, "90 ms at 50 ms σ is under 2σ");
    }

    #[test]
    fn nothing_to_compare_without_a_parameter_an_estimate_or_with_ardupilots_zero() {
        let none = BTreeMap::new();
        assert!(
            compare(&none, &latency(0.1, 0.01))
                .unwrap_err()
                .contains("none of EKF2_GPS_DELAY")
        );
        let zero = BTreeMap::from([("GPS_DELAY_MS".to_string(), 0.0)]);
        assert!(
            compare(&zero, &latency(0.1, 0.01))
                .unwrap_err()
                .contains("default delay")
        );
        let p = BTreeMap::from([("GPS1_DELAY_MS".to_string(), 200.0)]);
        assert!(
            compare(&p, &latency(0.1, f64::INFINITY))
                .unwrap_err()
                .contains("standard error")
        );
        let mut fixed = latency(0.1, 0.0);
        fixed.estimated = false;
        assert!(compare(&p, &fixed).unwrap_err().contains("fixed"));
    }
}
