//! Observation building: a feedback sample's position (on the local tangent plane) and velocity
//! rows with their noise: command-line overrides, then the source's own accuracy, then the
//! configured defaults.

use tracing::debug;

use super::Assembler;
use crate::ingest::event::{FeedbackSample, Position};
use crate::ingest::geodetic::LocalTangentPlane;
use crate::ingest::reason::SkipReason;
use crate::ingest::strapdown::STATES;
use crate::model::Observation;

impl Assembler {
    /// Standard deviations (m, m/s) of the rows of a feedback sample, north, east, down.
    pub(super) fn row_std(&self, f: &FeedbackSample) -> ([f64; 3], [f64; 3]) {
        let good = |v: &[f64; 3]| v.iter().all(|x| x.is_finite() && *x > 0.0);
        let pos = f.pos_std_m.filter(good).unwrap_or(self.config.default_pos_std_m);
        let vel = f
            .vel_std_mps
            .map(|s| [s; 3])
            .filter(good)
            .unwrap_or(self.config.default_vel_std_mps);
        let overridden = |base: [f64; 3], over: [Option<f64>; 3]| std::array::from_fn(|j| over[j].unwrap_or(base[j]));
        (
            overridden(pos, self.noise.pos_ned_m()),
            overridden(vel, self.noise.vel_ned_mps()),
        )
    }

    /// The observation rows of a feedback sample: NED position and the velocity components it
    /// has; `None` (and counted) when it has none usable.
    pub(super) fn observation(&mut self, f: &FeedbackSample) -> Option<Observation<STATES>> {
        let pos = match f.position {
            None => None,
            Some(Position::Ned(p)) => Some(p),
            Some(Position::Geodetic {
                lat_deg,
                lon_deg,
                alt_m,
            }) => {
                let ltp = match self.ltp {
                    Some(l) => Ok(l),
                    None => LocalTangentPlane::new(lat_deg, lon_deg, alt_m).inspect(|l| self.ltp = Some(*l)),
                };
                match ltp.and_then(|l| l.to_ned_m(lat_deg, lon_deg, alt_m)) {
                    Ok(p) => Some(p),
                    Err(e) => {
                        debug!(error = %e, "feedback position dropped");
                        self.count_skipped(SkipReason::BadPosition, 1);
                        return None;
                    }
                }
            }
        };
        let (pos_std, vel_std) = self.row_std(f);
        let pos_rows: [Option<(f64, f64)>; 3] = std::array::from_fn(|j| {
            pos.map(|p| (p[j], pos_std[j] * pos_std[j]))
                .filter(|(z, _)| z.is_finite())
        });
        let vel_rows: [Option<(f64, f64)>; 3] = std::array::from_fn(|j| {
            f.vel_ned_mps[j]
                .filter(|v| v.is_finite())
                .map(|v| (v, vel_std[j] * vel_std[j]))
        });
        let obs = Observation::pos_vel(&pos_rows, &vel_rows);
        if obs.rows.is_empty() {
            self.count_skipped(SkipReason::NoFeedbackRows, 1);
            return None;
        }
        Some(obs)
    }
}
