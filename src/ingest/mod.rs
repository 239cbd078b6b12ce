//! Real-vehicle ingestion: MAVLink messages in, estimator epochs out (sans-IO).
//!
//! - [`event`]: the SI-unit events a MAVLink message turns into.
//! - [`decode`]: the pure function from one MAVLink message to an event (units, rejections).
//! - [`geodetic`]: WGS-84 latitude/longitude/altitude to a local NED tangent plane, exactly.
//! - [`quaternion`]: attitude quaternions to rotations, Euler angles, slerp (nalgebra).
//! - [`strapdown`]: IMU samples and attitude integrated into the 3-axis model of one interval.
//! - [`reason`]: typed reasons for skipped data and broken chains.
//! - [`sequence`]: MAVLink sequence gaps per sender, attributed to the streams that lost samples.
//! - [`messages`]: a vehicle's MAVLink messages to events (the pipeline's front half), for at-rest calibration.
//! - [`assemble`]: the state machine from time-ordered events to estimator epochs and restarts.
//! - [`latency_options`]: the feedback latency as data (how it is chosen, what was found); the
//!   search is `crate::pipeline::latency`.
//! - [`config`]: the `[ingest]` keys; [`imu_filter`]: the IMU low-pass as a model.

pub mod accel_log;
pub mod assemble;
pub mod config;
pub mod decode;
pub mod event;
pub mod geodetic;
pub mod imu_filter;
pub mod latency_options;
pub mod messages;
pub mod quaternion;
pub mod reason;
pub mod sequence;
pub mod strapdown;
