//! Real-vehicle ingestion: MAVLink messages in, estimator epochs out (sans-IO).
//!
//! - [`event`]: the SI-unit events a MAVLink message turns into.
//! - [`decode`]: the pure function from one MAVLink message to an event (units, rejections).
//! - [`config`]: the `[ingest]` section of a scenario file (sources, gaps, latency, fallback noise).
//! - [`geodetic`]: WGS-84 latitude/longitude/altitude to a local NED tangent plane, exactly.
//! - [`strapdown`]: IMU samples and attitude integrated into the 3-axis model of one interval.
//! - [`assemble`]: the state machine from time-ordered events to estimator epochs and restarts.
//! - [`latency`]: the feedback latency estimated from a likelihood profile over parallel chains.

pub mod assemble;
pub mod config;
pub mod decode;
pub mod event;
pub mod geodetic;
pub mod latency;
pub mod strapdown;
