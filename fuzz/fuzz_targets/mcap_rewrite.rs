#![no_main]
//! See `dce::fuzzing::mcap_rewrite`: the body is in the library so the corpus replay test runs it too.

libfuzzer_sys::fuzz_target!(|data: &[u8]| dce::fuzzing::mcap_rewrite(data));
