//! Fuzz target: `hotgp_fuzz::rule` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hotgp_fuzz::rule(data));
