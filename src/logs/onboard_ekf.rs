//! What the vehicle's own EKF saw with its current parameters: its logged innovations,
//! summarised beside vrwcal's estimate.
//!
//! | log | records | fields |
//! | --- | --- | --- |
//! | ArduPilot EKF3 | XKF3 (innovations), XKF4 (test ratios) | `C` core; `IVN IVE IVD` (m/s), `IPN IPE IPD` (m); `SV SP SH` |
//! | ArduPilot EKF2 | NKF3, NKF4 | the same fields |
//! | ArduPilot EKF (3.2-3.3) | EKF3 | `IVN … IPD` only (no core, no test ratios used) |
//! | PX4 EKF2 | `estimator_innovations`, `estimator_innovation_variances` | `gps_hvel[0..1]`, `gps_vvel` (m/s), `gps_hpos[0..1]`, `gps_vpos` (m) |
//!
//! Field names and scales: ArduPilot's `libraries/AP_NavEKF3/LogStructure.h` (XKF3 innovations
//! are `c`, ×0.01, so the reader already gives m/s and m; XKF4's `SV`/`SP`/`SH` are `H` with
//! the FMTU multiplier 0.01 that DataFlash readers do not apply, hence the `/100` below, while
//! NKF4's (EKF2, `libraries/AP_NavEKF2/LogStructure.h`) are `c` and come out scaled already).
//!
//! **Normalised innovations.** A consistent filter's innovation ν with variance S has
//! E[ν²/S] = 1. PX4 logs S per component, so the mean of ν²/S is computed per component.
//! ArduPilot logs only the square root of its gate test ratio per group
//! (`AP_NavEKF3_PosVelFusion.cpp`, FuseVelPosNED):
//!
//! ```text
//! velTestRatio = Σ_i ν_i² / (Σ_i S_i · g_v²)     over N, E, D       g_v = max(0.01·EK3_VEL_I_GATE, 1)
//! posTestRatio = (ν_N² + ν_E²) / ((S_N + S_E) · g_p²)                g_p = max(0.01·EK3_POS_I_GATE, 1)
//! hgtTestRatio = ν_D² / (S_D · g_h²)                                 g_h = max(0.01·EK3_HGT_I_GATE, 1)
//! SV = 100·√velTestRatio, SP = 100·√posTestRatio, SH = 100·√hgtTestRatio
//! ```
//!
//! so (SV/100)²·g_v² = Σν²/ΣS, whose mean is 1 for a consistent filter: the group's mean
//! normalised innovation squared (NIS). Above 1: the EKF is overconfident (its process or
//! measurement noise too small); well below 1: too cautious.

use std::collections::BTreeMap;

use crate::ingest::event::{Event, LandedState};
use crate::logs::LogItem;

/// Which onboard filter wrote the records.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OnboardFilter {
    /// ArduPilot EKF3 (XKF3 / XKF4).
    ArdupilotEkf3,
    /// ArduPilot EKF2 (NKF3 / NKF4).
    ArdupilotEkf2,
    /// ArduPilot's first EKF (EKF3 records of ArduCopter 3.2-3.3).
    ArdupilotEkf1,
    /// PX4 EKF2 (estimator_innovations / estimator_innovation_variances).
    Px4Ekf2,
}

impl OnboardFilter {
    /// The records it is read from.
    pub fn records(self) -> &'static str {
        match self {
            OnboardFilter::ArdupilotEkf3 => "XKF3/XKF4",
            OnboardFilter::ArdupilotEkf2 => "NKF3/NKF4",
            OnboardFilter::ArdupilotEkf1 => "EKF3",
            OnboardFilter::Px4Ekf2 => "estimator_innovations/estimator_innovation_variances",
        }
    }

    /// The parameter prefix of its innovation gates (`EK3_`), `None` where not used.
    fn gate_prefix(self) -> Option<&'static str> {
        match self {
            OnboardFilter::ArdupilotEkf3 => Some("EK3_"),
            OnboardFilter::ArdupilotEkf2 => Some("EK2_"),
            _ => None,
        }
    }
}

/// The components, in the order of [`EkfRecord::Innovations`]'s values.
pub const COMPONENTS: [&str; 6] = ["vel_n", "vel_e", "vel_d", "pos_n", "pos_e", "pos_d"];
/// The groups of ArduPilot's test ratios.
pub const TEST_RATIO_GROUPS: [&str; 3] = ["vel", "pos_ne", "hgt"];
/// Gate parameters (percent of σ; ArduPilot's default 500 = 5 σ), by group.
const GATE_PARAMS: [&str; 3] = ["VEL_I_GATE", "POS_I_GATE", "HGT_I_GATE"];
/// ArduPilot's default innovation gate (percent).
const DEFAULT_GATE_PERCENT: f64 = 500.0;

/// One logged record of the onboard EKF.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EkfRecord {
    /// Innovations, [vel N, E, D (m/s), pos N, E, D (m)].
    Innovations {
        /// Filter.
        filter: OnboardFilter,
        /// Boot time (µs).
        time_us: u64,
        /// EKF core (lane).
        core: u8,
        /// The innovations, `None` where not logged.
        values: [Option<f64>; 6],
    },
    /// Innovation variances in the same order (PX4): m²/s², m².
    Variances {
        /// Filter.
        filter: OnboardFilter,
        /// Boot time (µs).
        time_us: u64,
        /// Core.
        core: u8,
        /// The variances.
        values: [Option<f64>; 6],
    },
    /// √(test ratio) of velocity, horizontal position and height (XKF4 SV, SP, SH / 100).
    TestRatios {
        /// Filter.
        filter: OnboardFilter,
        /// Boot time (µs).
        time_us: u64,
        /// Core.
        core: u8,
        /// √(test ratio) per group.
        sqrt_ratio: [Option<f64>; 3],
    },
}

/// Running sums of one statistic per key.
#[derive(Debug, Clone, Default)]
struct Moments {
    n: BTreeMap<&'static str, u64>,
    sum_sq: BTreeMap<&'static str, f64>,
}

impl Moments {
    fn add(&mut self, key: &'static str, v: f64) {
        if v.is_finite() {
            *self.n.entry(key).or_default() += 1;
            *self.sum_sq.entry(key).or_default() += v;
        }
    }

    fn means(&self) -> BTreeMap<String, f64> {
        self.n
            .iter()
            .map(|(k, n)| ((*k).to_string(), self.sum_sq[k] / *n as f64))
            .collect()
    }
}

/// Sums of one core within one scope (in the air, armed, or the whole log).
#[derive(Debug, Clone, Default)]
struct CoreSums {
    records: u64,
    /// ν² per component.
    innov_sq: Moments,
    /// ν²/S per component (PX4).
    nis: Moments,
    /// (√ratio)² per group, before the gate.
    ratio: Moments,
}

/// The summary of one EKF core.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CoreInnovations {
    /// Core (lane) number.
    pub core: u8,
    /// Innovation records used.
    pub records: u64,
    /// RMS innovation per component (`vel_n` … m/s, `pos_n` … m).
    pub rms: BTreeMap<String, f64>,
    /// Mean normalised innovation squared (1 for a consistent filter): per component (PX4) or
    /// per test-ratio group `vel`, `pos_ne`, `hgt` (ArduPilot).
    pub mean_nis: BTreeMap<String, f64>,
}

/// What the onboard EKF saw (`onboard_ekf_innovations` in the summary JSON).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct OnboardInnovations {
    /// The filter.
    pub filter: OnboardFilter,
    /// The records read.
    pub records: &'static str,
    /// Which samples count: `in_air` (the log's landed state), `armed`, or `whole_log`.
    pub scope: &'static str,
    /// The innovation gates used to turn test ratios into NIS, per group (σ), ArduPilot only.
    pub gates_sigma: BTreeMap<String, f64>,
    /// Per core.
    pub cores: Vec<CoreInnovations>,
}

/// Collects the onboard EKF's records of a log (and its flight state and parameters).
#[derive(Debug, Clone, Default)]
pub struct OnboardEkfSummary {
    filter: Option<OnboardFilter>,
    in_air: Option<bool>,
    armed: Option<bool>,
    landed_known: bool,
    armed_known: bool,
    /// Per scope (0 in air, 1 armed, 2 all) and core.
    sums: [BTreeMap<u8, CoreSums>; 3],
    params: BTreeMap<String, f64>,
    /// The last innovations and variances per core (PX4 logs them as two topics).
    last_innov: BTreeMap<u8, (u64, [Option<f64>; 6])>,
    last_var: BTreeMap<u8, (u64, [Option<f64>; 6])>,
}

impl OnboardEkfSummary {
    /// One item of the log, in file order.
    pub fn push(&mut self, item: &LogItem) {
        match item {
            LogItem::Event(Event::Flight(f)) => {
                if let Some(l) = f.landed {
                    self.landed_known = true;
                    self.in_air = Some(l != LandedState::OnGround);
                }
                if let Some(a) = f.armed {
                    self.armed_known = true;
                    self.armed = Some(a);
                }
            }
            LogItem::Param { name, value } => self.push_param(name, *value),
            LogItem::Ekf(r) => self.push_record(r),
            _ => {}
        }
    }

    /// A vehicle parameter (the innovation gates are read from them).
    pub fn push_param(&mut self, name: &str, value: f64) {
        if name.ends_with("_I_GATE") {
            self.params.insert(name.to_string(), value);
        }
    }

    fn scopes(&self) -> [bool; 3] {
        [self.in_air == Some(true), self.armed == Some(true), true]
    }

    fn each_scope(&mut self, core: u8, f: impl Fn(&mut CoreSums)) {
        let on = self.scopes();
        for (s, on) in self.sums.iter_mut().zip(on) {
            if on {
                f(s.entry(core).or_default());
            }
        }
    }

    fn push_record(&mut self, r: &EkfRecord) {
        match *r {
            EkfRecord::Innovations {
                filter,
                time_us,
                core,
                values,
            } => {
                self.filter.get_or_insert(filter);
                self.each_scope(core, |s| {
                    s.records += 1;
                    for (k, v) in COMPONENTS.iter().zip(values) {
                        if let Some(v) = v {
                            s.innov_sq.add(k, v * v);
                        }
                    }
                });
                self.last_innov.insert(core, (time_us, values));
                self.pair(core);
            }
            EkfRecord::Variances {
                filter,
                time_us,
                core,
                values,
            } => {
                self.filter.get_or_insert(filter);
                self.last_var.insert(core, (time_us, values));
                self.pair(core);
            }
            EkfRecord::TestRatios {
                filter,
                core,
                sqrt_ratio,
                ..
            } => {
                self.filter.get_or_insert(filter);
                self.each_scope(core, |s| {
                    for (k, v) in TEST_RATIO_GROUPS.iter().zip(sqrt_ratio) {
                        if let Some(v) = v {
                            s.ratio.add(k, v * v);
                        }
                    }
                });
            }
        }
    }

    /// ν²/S when the innovations and variances of the same instant are both in.
    fn pair(&mut self, core: u8) {
        let (Some((ti, innov)), Some((tv, var))) = (self.last_innov.get(&core), self.last_var.get(&core)) else {
            return;
        };
        if ti != tv {
            return;
        }
        let (innov, var) = (*innov, *var);
        self.last_var.remove(&core);
        self.each_scope(core, |s| {
            for (j, k) in COMPONENTS.iter().enumerate() {
                if let (Some(v), Some(var)) = (innov[j], var[j])
                    && var > 0.0
                {
                    s.nis.add(k, v * v / var);
                }
            }
        });
    }

    /// The gate (σ) of group `j`: max(0.01·EKn_*_I_GATE, 1) (ArduPilot ≥ EKF2).
    fn gate_sigma(&self, filter: OnboardFilter, j: usize) -> Option<f64> {
        let prefix = filter.gate_prefix()?;
        let percent = self
            .params
            .get(&format!("{prefix}{}", GATE_PARAMS[j]))
            .copied()
            .unwrap_or(DEFAULT_GATE_PERCENT);
        Some((0.01 * percent).max(1.0))
    }

    /// The summary, or why there is none.
    pub fn finish(self) -> Result<OnboardInnovations, String> {
        let Some(filter) = self.filter else {
            return Err("the log has no onboard EKF innovation records (XKF3, NKF3, estimator_innovations)".into());
        };
        let (scope, idx) = if self.landed_known && !self.sums[0].is_empty() {
            ("in_air", 0)
        } else if self.armed_known && !self.sums[1].is_empty() {
            ("armed", 1)
        } else {
            ("whole_log", 2)
        };
        let gates: Vec<Option<f64>> = (0..3).map(|j| self.gate_sigma(filter, j)).collect();
        let cores = self.sums[idx]
            .iter()
            .filter(|(_, s)| s.records > 0)
            .map(|(core, s)| {
                let mut mean_nis = s.nis.means();
                for (k, r) in s.ratio.means() {
                    let j = TEST_RATIO_GROUPS.iter().position(|g| *g == k).expect("a group name");
                    if let Some(g) = gates[j] {
                        mean_nis.insert(k, r * g * g);
                    }
                }
                CoreInnovations {
                    core: *core,
                    records: s.records,
                    rms: s.innov_sq.means().into_iter().map(|(k, v)| (k, v.sqrt())).collect(),
                    mean_nis,
                }
            })
            .collect();
        Ok(OnboardInnovations {
            filter,
            records: filter.records(),
            scope,
            gates_sigma: TEST_RATIO_GROUPS
                .iter()
                .zip(&gates)
                .filter_map(|(k, g)| g.map(|g| ((*k).to_string(), g)))
                .collect(),
            cores,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::event::FlightState;

    fn flight(landed: LandedState) -> LogItem {
        LogItem::Event(Event::Flight(FlightState {
            time_us: 0,
            armed: None,
            landed: Some(landed),
        }))
    }

    #[test]
    fn rms_counts_only_in_air_records_when_the_log_says_when_it_flew() {
        let mut s = OnboardEkfSummary::default();
        let innov = |v: f64| {
            LogItem::Ekf(EkfRecord::Innovations {
                filter: OnboardFilter::ArdupilotEkf3,
                time_us: 0,
                core: 0,
                values: [Some(v), Some(-v), None, Some(2.0 * v), None, None],
            })
        };
        s.push(&flight(LandedState::OnGround));
        s.push(&innov(100.0));
        s.push(&flight(LandedState::InAir));
        s.push(&innov(0.3));
        s.push(&innov(-0.4));
        let r = s.finish().unwrap();
        assert_eq!(r.scope, "in_air");
        let c = &r.cores[0];
        assert_eq!(c.records, 2);
        // √((0.09 + 0.16)/2)
        assert!((c.rms["vel_n"] - 0.125f64.sqrt()).abs() < 1e-12);
        assert!((c.rms["pos_n"] - 2.0 * 0.125f64.sqrt()).abs() < 1e-12);
        assert!(!c.rms.contains_key("vel_d"));
    }

    #[test]
    fn test_ratios_become_nis_through_the_logged_gate() {
        let mut s = OnboardEkfSummary::default();
        s.push(&LogItem::Param {
            name: "EK3_VEL_I_GATE".into(),
            value: 300.0,
        });
        s.push(&LogItem::Ekf(EkfRecord::Innovations {
            filter: OnboardFilter::ArdupilotEkf3,
            time_us: 0,
            core: 1,
            values: [Some(0.1); 6],
        }));
        for sv in [0.2, 0.4] {
            s.push(&LogItem::Ekf(EkfRecord::TestRatios {
                filter: OnboardFilter::ArdupilotEkf3,
                time_us: 0,
                core: 1,
                sqrt_ratio: [Some(sv), Some(0.1), None],
            }));
        }
        let r = s.finish().unwrap();
        assert_eq!(r.scope, "whole_log");
        assert_eq!(r.gates_sigma["vel"], 3.0);
        assert_eq!(r.gates_sigma["pos_ne"], 5.0);
        let c = &r.cores[0];
        assert_eq!(c.core, 1);
        // mean(0.04, 0.16) · 3²
        assert!((c.mean_nis["vel"] - 0.9).abs() < 1e-12);
        assert!((c.mean_nis["pos_ne"] - 0.25).abs() < 1e-12);
        assert!(!c.mean_nis.contains_key("hgt"));
    }

    #[test]
    fn px4_pairs_innovations_with_the_variances_of_the_same_instant() {
        let mut s = OnboardEkfSummary::default();
        let rec = |var: bool, t: u64, v: f64| {
            let values = [Some(v), None, None, None, None, None];
            LogItem::Ekf(if var {
                EkfRecord::Variances {
                    filter: OnboardFilter::Px4Ekf2,
                    time_us: t,
                    core: 0,
                    values,
                }
            } else {
                EkfRecord::Innovations {
                    filter: OnboardFilter::Px4Ekf2,
                    time_us: t,
                    core: 0,
                    values,
                }
            })
        };
        s.push(&rec(false, 1, 0.2));
        s.push(&rec(true, 1, 0.01)); // ν²/S = 4
        s.push(&rec(true, 2, 0.04)); // variance first, then its innovation: 0.1²/0.04 = 0.25
        s.push(&rec(false, 2, 0.1));
        s.push(&rec(false, 3, 9.0)); // no variance of its own: no NIS
        let r = s.finish().unwrap();
        let c = &r.cores[0];
        assert!((c.mean_nis["vel_n"] - (4.0 + 0.25) / 2.0).abs() < 1e-12, "{c:?}");
        assert!(r.gates_sigma.is_empty());
    }

    #[test]
    fn a_log_without_ekf_records_says_so() {
        let s = OnboardEkfSummary::default();
        assert!(s.finish().unwrap_err().contains("XKF3"));
    }
}
