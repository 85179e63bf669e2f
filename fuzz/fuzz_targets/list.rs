//! Fuzz target: `hotgp_fuzz::list` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hotgp_fuzz::list(data));
