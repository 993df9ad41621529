#![no_main]
//! See `dce::fuzzing::bag_ros1`: the body is in the library so the corpus replay test runs it too.

libfuzzer_sys::fuzz_target!(|data: &[u8]| dce::fuzzing::bag_ros1(data));
