//! cargo-fuzz target: arbitrary bytes through the .tlog reader and the message decoder.
#![no_main]

use libfuzzer_sys::fuzz_target;

include!("../fuzz_body.rs");

fuzz_target!(|data: &[u8]| {
    tlog_fuzz_body(data);
});
