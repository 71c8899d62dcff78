//! `cargo fuzz` target: KITTI calibration files, through `dashpose::fuzzing::calib`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dashpose::fuzzing::calib(data));
