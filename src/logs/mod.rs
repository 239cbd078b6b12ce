//! Onboard flight logs read directly: ArduPilot DataFlash (.bin) and PX4 ULog (.ulg).
//!
//! - [`detect`]: what a file is, from its first bytes (never its extension).
//! - [`dataflash`]: the streaming DataFlash record reader (FMT / FMTU / MULT discovery).
//! - [`ulog`]: the streaming ULog visitor over PX4's `px4-ulog` parser.

pub mod dataflash;
pub mod detect;
pub mod ulog;
