//! cargo-fuzz target: arbitrary bytes through the DataFlash and ULog readers and their event
//! conversions.
#![no_main]

use libfuzzer_sys::fuzz_target;

include!("../fuzz_body.rs");

fuzz_target!(|data: &[u8]| {
    logs_fuzz_body(data);
});
