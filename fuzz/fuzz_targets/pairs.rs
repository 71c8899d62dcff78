//! `cargo fuzz` target: dashpose pair files, through `dashpose::fuzzing::pairs`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dashpose::fuzzing::pairs(data));
