//! Fuzz target: `hotgp_fuzz::array` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hotgp_fuzz::array(data));
