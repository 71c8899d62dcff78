//! `cargo fuzz` target: SuperGlue-style pair files, through `dashpose::fuzzing::superglue_pairs`.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| dashpose::fuzzing::superglue_pairs(data));
