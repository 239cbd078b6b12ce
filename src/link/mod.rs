//! The live MAVLink link: the connection, the sans-IO session that decides what to send, and the
//! tokio driver that runs them.

pub mod connection;
pub mod fake_vehicle;
pub mod driver;
