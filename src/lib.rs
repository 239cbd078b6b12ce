//! vrwcal: online calibration of an accelerometer's velocity random walk (VRW) from IMU delta-v
//! and position/velocity feedback.
//!
//! # Layout
//! - [`model`]: the linear kinematic model of one feedback interval, with the process noise
//!   linear in the unknown PSDs S_v.
//! - [`kalman`]: the Kalman filter every estimator runs (Joseph form, scalar updates).
//! - [`estimators`]: the S_v estimators (`cm`: the published covariance matching; `ml`: maximum
//!   likelihood on the bound; `mlx`: `ml` with the real-feedback model).
//! - [`crlb`]: the Cramér–Rao bound on S_v from the filter's sensitivity equations.
//! - [`sensitivity`]: the covariance sensitivities ∂P/∂ln S_v shared by `ml` and `crlb`.
//! - [`config`]: TOML scenario files, unknown keys refused.
//! - [`sim`]: Monte Carlo simulation of the published scenario.
//! - [`csvio`]: the raw-data CSV format that `simulate --export-csv` writes and `estimate` reads.
//! - [`at_rest`]: at-rest segments and the zero-velocity calibration of the accelerometer's own noise
//!   (logs of every kind, and a live bench run).
//! - [`allan`]: overlapping Allan deviation and the velocity random walk read at τ = 1 s.
//! - [`imu_noise`]: the rest of the IMU noise model at rest: a filtered stream's correction, the
//!   gyro's white noise, bias instability and rate random walk, implied EKF noises, Kalibr's imu.yaml.
//! - [`ingest`]: real-vehicle data: MAVLink messages to estimator epochs.
//! - [`logs`]: onboard logs (ArduPilot DataFlash .bin, PX4 ULog .ulg) read directly.
//! - [`tlog`]: .tlog telemetry logs: a streaming, corruption-tolerant reader and a writer.
//! - [`diagnostics`]: tests of every fit (NIS, whiteness, held-out, noise floor, clocks, IMU
//!   sampling, data selection) and the verdict that gates a recommendation.
//! - [`link`]: the live MAVLink link, sans-IO: session, parameter read/write, streams, write guard, state file;
//!   and its I/O edge: connection, tokio driver, a fake vehicle.
//! - [`params`]: S_v to the autopilot's EKF accelerometer-noise parameter (ArduPilot EKF3, PX4 EKF2).
//! - [`replay`]: a recorded log through the pipeline, with the configuration its autopilot implies.
//! - [`report`]: the summary `replay` and `run` print, its JSON form and its table.
//! - [`units`]: physical constants and unit conversions (S_v, VRW, datasheet densities).
//! - [`plot`]: PNG figures (lines, bands, vertical markers, log axes) drawn by plotters, text by
//!   `ab_glyph` with a font shipped in `assets/`.
//! - [`cli`]: the subcommands of the `vrwcal` binary.

pub mod allan;
pub mod at_rest;
pub mod cli;
pub mod config;
pub mod crlb;
pub mod csvio;
pub mod diagnostics;
pub mod estimators;
pub mod imu_noise;
pub mod ingest;
pub mod kalman;
pub mod link;
pub mod logs;
pub mod model;
pub mod monte_carlo;
pub mod params;
pub mod pipeline;
pub mod plot;
pub mod replay;
pub mod report;
pub mod sensitivity;
pub mod sim;
pub mod tlog;
pub mod units;
