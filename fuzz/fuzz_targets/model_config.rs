//! Fuzz target: `hotgp_fuzz::model_config` (see its docs).
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| hotgp_fuzz::model_config(data));
