//! `cargo fuzz` target: the whole multipart ingest, `POST /clips` through the router on a SQLite
//! store, through `dashpose::fuzzing::Ingest::check` (a 5xx answer panics, which libFuzzer reports).
#![no_main]

use std::sync::OnceLock;

use dashpose::fuzzing::Ingest;
use libfuzzer_sys::fuzz_target;
use tokio::runtime::Runtime;

/// The runtime, the store/blob directory and the router are built once per process, on the first
/// input. The directory is never dropped (libFuzzer exits without running destructors) and grows by
/// about one seed per accepted upload; `scripts/fuzz.sh` points `TMPDIR` at a dir it removes.
struct Harness {
    runtime: Runtime,
    ingest: Ingest,
    _dir: tempfile::TempDir,
}

static HARNESS: OnceLock<Harness> = OnceLock::new();

fn harness() -> &'static Harness {
    HARNESS.get_or_init(|| {
        // One thread drives the router; blocking work (sniffing, archive listing, SQLite) goes to
        // tokio's blocking pool and sqlx's connection threads as in the service.
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("tokio runtime");
        let dir = tempfile::Builder::new()
            .prefix("dashpose-fuzz-multipart-")
            .tempdir()
            .expect("scratch dir");
        let ingest = runtime
            .block_on(Ingest::open(dir.path()))
            .expect("fuzz ingest");
        Harness {
            runtime,
            ingest,
            _dir: dir,
        }
    })
}

fuzz_target!(|data: &[u8]| {
    let harness = harness();
    harness
        .runtime
        .block_on(harness.ingest.check(data.to_vec()));
});
