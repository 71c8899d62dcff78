//! Fuzz entry points: one function per parser that takes outside input, each fed arbitrary bytes.
//! The `cargo fuzz` targets (`fuzz/fuzz_targets/`, libFuzzer, nightly) and the stable in-suite
//! harness (`tests/it/fuzz.rs`, seeded mutations) both call exactly these, so the two drive the same
//! code. The property every entry point checks is the one parsers owe hostile input: they return (an
//! error is fine) and never panic, and the ingest never answers 5xx (it panics when it does, which
//! is what a fuzzer reports). Target names match the seed corpus folders `fuzz/corpus/<target>/`.
//!
//! Sits above everything it exercises (`api`, `store`, `blobs`, `dataset`, `pipeline::decode`);
//! nothing in the crate uses it.

use std::path::Path;

use axum::body::Body;
use axum::http::{Request, StatusCode};
use axum::Router;
use tower::ServiceExt;

use crate::api::{self, AppState};
use crate::blobs::{BlobError, Blobs};
use crate::domain::spec::ClipSource;
use crate::domain::Scope;
use crate::pipeline::decode::{inspect_archive, sniff_format, DecodeLimits};
use crate::store::{Store, StoreError, StoreOptions};

/// The targets, in the order of the corpus folders' listing.
pub const TARGETS: &[&str] = &[
    "archive",
    "calib",
    "metadata",
    "multipart",
    "pairs",
    "poses",
    "superglue_pairs",
];

/// The multipart boundary every `multipart` seed uses (the content type the ingest is sent with).
pub const MULTIPART_BOUNDARY: &str = "fuzz-boundary";

/// Upload body limit of the fuzzed ingest, bytes: far above any seed, so the limit layer is not
/// what rejects a mutation (its own 413 is tested in `tests/it/api.rs`).
const INGEST_MAX_UPLOAD_BYTES: u64 = 1 << 20;

/// Text parsers see the bytes as UTF-8 with invalid sequences replaced, so mutations reach the
/// parser instead of stopping at the encoding check of the caller.
fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// KITTI pose file (`dataset::parse_poses`).
pub fn poses(data: &[u8]) {
    let _ = crate::dataset::parse_poses(&text(data), "poses.txt");
}

/// KITTI calibration file (`dataset::parse_calib`).
pub fn calib(data: &[u8]) {
    let _ = crate::dataset::parse_calib(&text(data), "calib.txt");
}

/// dashpose pair file (`dataset::parse_pairs`).
pub fn pairs(data: &[u8]) {
    let _ = crate::dataset::parse_pairs(&text(data), "pairs.txt");
}

/// SuperGlue-style pair file (`dataset::parse_superglue_pairs`).
pub fn superglue_pairs(data: &[u8]) {
    let _ = crate::dataset::parse_superglue_pairs(&text(data), "pairs.txt");
}

/// Upload metadata JSON, validated for a video and for a frame archive (the checks differ).
pub fn metadata(data: &[u8]) {
    for source in [ClipSource::Video, ClipSource::Zip] {
        let _ = api::metadata::validate_metadata(data, source);
    }
}

/// Frame archive listing (zip/tar: traversal, links, bombs, frame count) as the ingest runs it:
/// the bytes are written to `scratch` (both take a path), sniffed, and listed when an archive.
pub fn archive(scratch: &Path, data: &[u8]) -> std::io::Result<()> {
    std::fs::write(scratch, data)?;
    if let Ok(format) = sniff_format(scratch) {
        let _ = inspect_archive(scratch, format, &DecodeLimits::default());
    }
    Ok(())
}

/// Why the fuzzed ingest could not be set up (never caused by a fuzz input).
#[derive(Debug, thiserror::Error)]
pub enum IngestSetupError {
    #[error("fuzz ingest store: {0}")]
    Store(#[from] StoreError),
    #[error("fuzz ingest blobs: {0}")]
    Blobs(#[from] BlobError),
}

/// The whole multipart ingest, `POST /clips` through the router, on a SQLite store and blob
/// directory of its own with one fleet key. Accepted uploads stay in the store (the directory grows
/// by about one seed per accepted input).
pub struct Ingest {
    router: Router,
    authorization: String,
}

impl Ingest {
    /// Creates the store (`<dir>/fuzz.db`, migrated) and blobs (`<dir>/data`) and a key.
    pub async fn open(dir: &Path) -> Result<Self, IngestSetupError> {
        let url = format!("sqlite://{}", dir.join("fuzz.db").display());
        let store = Store::connect(&url, StoreOptions::default()).await?;
        store.migrate().await?;
        let (_, token) = store
            .create_api_key(&Scope::Fleet("fuzz".into()), Some("fuzz"))
            .await?;
        let blobs = Blobs::open(dir.join("data"))?;
        let state = AppState::new(
            store,
            blobs,
            INGEST_MAX_UPLOAD_BYTES,
            DecodeLimits::default(),
        );
        Ok(Self {
            router: api::router(state),
            authorization: format!("Bearer {token}"),
        })
    }

    /// Sends `body` as a `multipart/form-data` upload and answers the status.
    pub async fn post(&self, body: Vec<u8>) -> StatusCode {
        let request = Request::post("/clips")
            .header(
                "content-type",
                format!("multipart/form-data; boundary={MULTIPART_BOUNDARY}"),
            )
            .header("authorization", &self.authorization)
            .body(Body::from(body))
            // Method, URI and headers are constants; the body is never parsed here.
            .expect("a request with constant headers");
        match self.router.clone().oneshot(request).await {
            Ok(response) => response.status(),
            Err(infallible) => match infallible {},
        }
    }

    /// `post`, panicking on a 5xx: the ingest must answer every bad upload with a 4xx that names
    /// the problem.
    pub async fn check(&self, body: Vec<u8>) -> StatusCode {
        let status = self.post(body).await;
        assert!(
            !status.is_server_error(),
            "POST /clips answered {status} to a fuzz input"
        );
        status
    }
}
