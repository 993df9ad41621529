#![no_main]
//! See `dce::fuzzing::bag_ros2`: the body is in the library so the corpus replay test runs it too.

libfuzzer_sys::fuzz_target!(|data: &[u8]| dce::fuzzing::bag_ros2(data));
