//! `cargo fuzz` target: zip/tar frame-archive listing (traversal, links, bombs, frame count),
//! through `dashpose::fuzzing::archive`, which takes the bytes from a scratch file.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;

/// One scratch directory per process (never dropped: libFuzzer exits without running
/// destructors, so it stays under `$TMPDIR`; `scripts/fuzz.sh` points `TMPDIR` at a dir it removes).
static SCRATCH: OnceLock<tempfile::TempDir> = OnceLock::new();

fuzz_target!(|data: &[u8]| {
    let dir = SCRATCH.get_or_init(|| {
        tempfile::Builder::new()
            .prefix("dashpose-fuzz-archive-")
            .tempdir()
            .expect("scratch dir")
    });
    dashpose::fuzzing::archive(&dir.path().join("clip"), data).expect("write scratch");
});
