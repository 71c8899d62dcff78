//! A stable-Rust randomized harness over the parsers that take outside input: KITTI poses,
//! calibration, the two pair-file formats, upload metadata, frame archives (zip/tar listing) and
//! the whole multipart ingest (`POST /clips` through the router). It calls the same entry points
//! (`dashpose::fuzzing`) as the coverage-guided `cargo fuzz` targets in `fuzz/` (nightly,
//! libFuzzer; `scripts/fuzz.sh`), and is the fast check that runs with the suite on stable.
//!
//! Each target starts from the committed seed corpus `fuzz/corpus/<target>/` and applies seeded
//! mutations (bit flips, byte insertions and deletions, truncation, chunk duplication, splices
//! with other seeds, and numbers swapped for boundary values). The property is the one every
//! parser owes hostile input: it returns (an error is fine) and never panics; the ingest never
//! answers 5xx. A short run is part of the suite; `DASHPOSE_FUZZ_ITERS=N` runs N per target.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use axum::http::StatusCode;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use dashpose::fuzzing::{self, Ingest};

/// Mutations per target in the suite's short run (each a few microseconds, the ingest ~1 ms).
const DEFAULT_ITERS: usize = 3000;
/// The ingest goes through the router and the store: fewer.
const DEFAULT_INGEST_ITERS: usize = 300;
/// Boundary values spliced over numbers.
const INTERESTING: &[&str] = &[
    "0",
    "-0",
    "-1",
    "1e309",
    "-1e309",
    "NaN",
    "inf",
    "4294967296",
    "18446744073709551616",
    "9999999999999999999999",
    "1e-320",
    "",
    "null",
    "[]",
    "{}",
    "\"x\"",
];

fn iterations(default: usize) -> usize {
    std::env::var("DASHPOSE_FUZZ_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn corpus_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus")
}

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = corpus_root().join(target);
    let mut seeds: Vec<(PathBuf, Vec<u8>)> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .map(|p| {
            let bytes = std::fs::read(&p).expect("seed");
            (p, bytes)
        })
        .collect();
    seeds.sort();
    assert!(!seeds.is_empty(), "no seeds in {}", dir.display());
    seeds.into_iter().map(|(_, b)| b).collect()
}

/// One seeded mutation of a seed (several edits stacked).
fn mutate(rng: &mut ChaCha8Rng, seeds: &[Vec<u8>]) -> Vec<u8> {
    let mut data = seeds[rng.gen_range(0..seeds.len())].clone();
    for _ in 0..rng.gen_range(1..=4) {
        let len = data.len();
        match rng.gen_range(0..7) {
            0 if len > 0 => {
                let i = rng.gen_range(0..len);
                data[i] ^= 1 << rng.gen_range(0..8);
            }
            1 => {
                let i = rng.gen_range(0..=len);
                data.insert(i, rng.gen());
            }
            2 if len > 0 => {
                let i = rng.gen_range(0..len);
                let n = rng.gen_range(1..=(len - i).min(64));
                data.drain(i..i + n);
            }
            3 => data.truncate(rng.gen_range(0..=len)),
            4 if len > 0 => {
                let i = rng.gen_range(0..len);
                let n = rng.gen_range(1..=(len - i).min(256));
                let chunk = data[i..i + n].to_vec();
                let at = rng.gen_range(0..=data.len());
                data.splice(at..at, chunk);
            }
            5 => {
                let other = &seeds[rng.gen_range(0..seeds.len())];
                let cut = rng.gen_range(0..=data.len());
                let from = rng.gen_range(0..=other.len());
                data.truncate(cut);
                data.extend_from_slice(&other[from..]);
            }
            _ => {
                // Replace the first number at or after a random place with a boundary value.
                let start = rng.gen_range(0..=len);
                if let Some(i) = data[start..].iter().position(|b| b.is_ascii_digit()) {
                    let i = start + i;
                    let end = data[i..]
                        .iter()
                        .position(|b| !(b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'-')))
                        .map_or(data.len(), |n| i + n);
                    let value = INTERESTING[rng.gen_range(0..INTERESTING.len())];
                    data.splice(i..end, value.bytes());
                }
            }
        }
    }
    data
}

/// Runs `parse` on the seeds and on `iters` mutations; fails with the input that panicked.
fn fuzz(target: &str, seed: u64, iters: usize, mut parse: impl FnMut(&[u8])) {
    let seeds = corpus(target);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let inputs = seeds
        .clone()
        .into_iter()
        .chain((0..iters).map(|_| mutate(&mut rng, &seeds)));
    for (k, input) in inputs.enumerate() {
        if catch_unwind(AssertUnwindSafe(|| parse(&input))).is_err() {
            let path = std::env::temp_dir().join(format!("dashpose-fuzz-{target}-{k}.bin"));
            let _ = std::fs::write(&path, &input);
            panic!("{target}: input {k} panicked; saved to {}", path.display());
        }
    }
}

#[test]
fn every_corpus_folder_has_a_cargo_fuzz_target_and_an_entry_point() {
    let names = |dir: PathBuf, strip: &str| {
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().into_string().ok())
            .filter_map(|n| n.strip_suffix(strip).map(str::to_owned))
            .collect();
        names.sort();
        names
    };
    let folders = names(corpus_root(), "");
    let targets = names(corpus_root().join("../fuzz_targets"), ".rs");
    assert_eq!(
        folders,
        fuzzing::TARGETS,
        "corpus folders vs dashpose::fuzzing::TARGETS"
    );
    assert_eq!(
        targets,
        fuzzing::TARGETS,
        "fuzz/fuzz_targets/*.rs vs dashpose::fuzzing::TARGETS"
    );
}

#[test]
fn text_parsers_return_errors_and_never_panic_on_mutated_input() {
    let iters = iterations(DEFAULT_ITERS);
    fuzz("poses", 1, iters, fuzzing::poses);
    fuzz("calib", 2, iters, fuzzing::calib);
    fuzz("pairs", 3, iters, fuzzing::pairs);
    fuzz("superglue_pairs", 4, iters, fuzzing::superglue_pairs);
    fuzz("metadata", 5, iters, fuzzing::metadata);
}

#[test]
fn archive_listing_returns_errors_and_never_panics_on_mutated_archives() {
    let dir = tempfile::tempdir().expect("dir");
    let path = dir.path().join("clip");
    fuzz("archive", 6, iterations(DEFAULT_ITERS / 3), |b| {
        fuzzing::archive(&path, b).expect("write scratch");
    });
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn multipart_ingest_never_answers_5xx_on_mutated_uploads() {
    let dir = tempfile::tempdir().expect("dir");
    let ingest = Ingest::open(dir.path()).await.expect("ingest");
    let seeds = corpus("multipart");
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut statuses = std::collections::BTreeMap::new();
    for k in 0..iterations(DEFAULT_INGEST_ITERS) {
        let body = if k < seeds.len() {
            seeds[k].clone()
        } else {
            mutate(&mut rng, &seeds)
        };
        let status = ingest.post(body.clone()).await;
        *statuses.entry(status.as_u16()).or_insert(0u32) += 1;
        if status.is_server_error() {
            let path = std::env::temp_dir().join(format!("dashpose-fuzz-multipart-{k}.bin"));
            let _ = std::fs::write(&path, &body);
            panic!("input {k} answered {status}; saved to {}", path.display());
        }
        if k == 0 {
            assert_eq!(
                status,
                StatusCode::ACCEPTED,
                "the seed itself is a valid upload"
            );
        }
    }
    eprintln!("multipart ingest statuses: {statuses:?}");
}
