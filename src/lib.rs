//! vrwcal: online calibration of an accelerometer's velocity random walk (VRW) from IMU delta-v
//! and position/velocity feedback.
//!
//! # Layout
//! - [`model`]: the linear kinematic model of one feedback interval, with the process noise
//!   linear in the unknown PSDs S_v.
//! - [`kalman`]: the Kalman filter every estimator runs (Joseph form, scalar updates).
//! - [`estimators`]: the S_v estimators (`cm`: the published covariance matching).
//! - [`config`]: TOML scenario files, unknown keys refused.
//! - [`sim`]: Monte Carlo simulation of the published scenario.
//! - [`csvio`]: the raw-data CSV format that `simulate --export-csv` writes and `estimate` reads.
//! - [`ingest`]: real-vehicle data: MAVLink messages to estimator epochs.
//! - [`cli`]: the subcommands of the `vrwcal` binary.

pub mod cli;
pub mod config;
pub mod csvio;
pub mod estimators;
pub mod ingest;
pub mod kalman;
pub mod model;
pub mod sim;
