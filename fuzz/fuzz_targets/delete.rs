//! Fuzz target: `hotgp_fuzz::delete` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hotgp_fuzz::delete(data));
