//! Fuzz target: `hotgp_fuzz::rollout` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hotgp_fuzz::rollout(data));
