//! Real-vehicle ingestion: MAVLink messages in, estimator epochs out (sans-IO).
//!
//! - [`event`]: the SI-unit events a MAVLink message turns into.

pub mod event;
