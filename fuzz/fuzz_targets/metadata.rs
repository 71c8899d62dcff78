//! `cargo fuzz` target: upload metadata JSON (video and frame-archive checks), through `dashpose::fuzzing::metadata`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dashpose::fuzzing::metadata(data));
