//! `cargo fuzz` target: KITTI pose files, through `dashpose::fuzzing::poses`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dashpose::fuzzing::poses(data));
