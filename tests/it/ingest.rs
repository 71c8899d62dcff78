//! Fleet ingestion over HTTP: resumable uploads (cut at random offsets and resumed, corrupted
//! chunks and clips refused, abandoned sessions expired with their bytes) and device camera
//! profiles, driven through `router(state)` on SQLite always and on Postgres when
//! `DASHPOSE_TEST_POSTGRES_URL` is set. Clips are frame zips made here, so the byte-identity
//! checks compare against known bytes.

use std::sync::Arc;
use std::time::Duration;

use nalgebra::Rotation3;

use axum::body::{Body, Bytes};
use axum::http::{Request, StatusCode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use tower::ServiceExt;

use dashpose::api::{self, AppState};
use dashpose::blobs::{BlobKey, Blobs};
use dashpose::domain::spec::{CameraSpec, ClipSpec, CLIP_FILE};
use dashpose::domain::{ClipId, Scope, UploadId};
use dashpose::ingest::ChunkStore;
use dashpose::store::{ManualClock, Store, StoreOptions};

use crate::support::{api_token, bearer, multipart, zip_of};

/// A migrated store (with `clock`), blobs and API state; one per backend.
async fn setup(
    url: &str,
    dir: &std::path::Path,
    clock: Arc<ManualClock>,
) -> (Store, Blobs, AppState) {
    let store = Store::connect(
        url,
        StoreOptions {
            clock,
            ..StoreOptions::default()
        },
    )
    .await
    .expect("connect");
    store.migrate().await.expect("migrate");
    let blobs = Blobs::open(dir.join("data")).expect("blobs");
    let state = AppState::new(
        store.clone(),
        blobs.clone(),
        64 << 20,
        dashpose::pipeline::decode::DecodeLimits::default(),
    );
    (store, blobs, state)
}

/// The databases to run on: SQLite in `dir`, and Postgres when configured.
async fn urls(dir: &std::path::Path, prefix: &str) -> Vec<String> {
    let mut urls = vec![format!("sqlite://{}", dir.join("ingest.db").display())];
    if let Some(pg) = crate::support::postgres_schema_url(prefix).await {
        urls.push(pg);
    }
    urls
}

fn clock() -> Arc<ManualClock> {
    Arc::new(ManualClock::new(dashpose::domain::UnixMillis::now()))
}

/// A valid frames zip of `frames` PNGs with noisy content (so it does not compress to nothing).
fn clip_zip(frames: u32, seed: u64) -> Vec<u8> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let entries: Vec<(String, Vec<u8>)> = (0..frames)
        .map(|k| {
            let img = image::GrayImage::from_fn(96, 64, |_, _| image::Luma([rng.gen::<u8>()]));
            let mut out = std::io::Cursor::new(Vec::new());
            img.write_to(&mut out, image::ImageFormat::Png)
                .expect("png");
            (format!("{k:06}.png"), out.into_inner())
        })
        .collect();
    zip_of(&entries)
}

fn sha_hex(bytes: &[u8]) -> String {
    dashpose::domain::tenancy::hex(&Sha256::digest(bytes))
}

struct Client {
    state: AppState,
    token: String,
}

impl Client {
    async fn send(
        &self,
        request: axum::http::request::Builder,
        body: Body,
    ) -> (StatusCode, axum::http::HeaderMap, Value) {
        let request = request
            .header("authorization", bearer(&self.token))
            .body(body)
            .expect("request");
        let response = api::router(self.state.clone())
            .oneshot(request)
            .await
            .expect("router");
        let status = response.status();
        let headers = response.headers().clone();
        let bytes = axum::body::to_bytes(response.into_body(), usize::MAX)
            .await
            .expect("body");
        let value = serde_json::from_slice(&bytes).unwrap_or(Value::Null);
        (status, headers, value)
    }

    /// `GET uri`, the raw body (pictures).
    async fn get_bytes(&self, uri: &str) -> (StatusCode, Vec<u8>) {
        let request = Request::builder()
            .uri(uri)
            .header("authorization", bearer(&self.token))
            .body(Body::empty())
            .expect("request");
        let response = api::router(self.state.clone())
            .oneshot(request)
            .await
            .expect("router");
        let status = response.status();
        let bytes = axum::body::to_bytes(response.into_body(), usize::MAX)
            .await
            .expect("body");
        (status, bytes.to_vec())
    }

    async fn json(&self, method: &str, uri: &str, body: Value) -> (StatusCode, Value) {
        let (status, _, value) = self
            .send(
                Request::builder()
                    .method(method)
                    .uri(uri)
                    .header("content-type", "application/json"),
                Body::from(body.to_string()),
            )
            .await;
        (status, value)
    }

    async fn create(&self, bytes: &[u8], metadata: Value) -> (StatusCode, Value) {
        self.json(
            "POST",
            "/uploads",
            json!({"size": bytes.len(), "sha256": sha_hex(bytes), "part": "frames",
                   "metadata": metadata}),
        )
        .await
    }

    /// PUT of `chunk` at `offset`; with `cut`, the body fails after the chunk (a dropped link).
    async fn put(
        &self,
        id: &str,
        offset: usize,
        chunk: &[u8],
        cut: bool,
        checksum: Option<String>,
    ) -> (StatusCode, Value) {
        let mut request = Request::builder()
            .method("PUT")
            .uri(format!("/uploads/{id}"))
            .header("upload-offset", offset.to_string())
            .header("content-type", "application/offset+octet-stream");
        if let Some(sum) = checksum {
            request = request.header("upload-chunk-sha256", sum);
        }
        let mut parts: Vec<Result<Bytes, std::io::Error>> = chunk
            .chunks(4096)
            .map(|c| Ok(Bytes::copy_from_slice(c)))
            .collect();
        if cut {
            parts.push(Err(std::io::Error::other("link dropped")));
        }
        let body = Body::from_stream(futures::stream::iter(parts));
        let (status, _, value) = self.send(request, body).await;
        (status, value)
    }

    /// The acknowledged offset, read by HEAD (headers only) and checked against GET.
    async fn offset(&self, id: &str) -> u64 {
        let (status, headers, _) = self
            .send(
                Request::builder()
                    .method("HEAD")
                    .uri(format!("/uploads/{id}")),
                Body::empty(),
            )
            .await;
        assert_eq!(status, StatusCode::OK);
        let head: u64 = headers["upload-offset"]
            .to_str()
            .expect("ascii")
            .parse()
            .expect("integer");
        let (_, view) = self
            .json("GET", &format!("/uploads/{id}"), Value::Null)
            .await;
        assert_eq!(view["offset"], json!(head), "HEAD and GET agree");
        head
    }

    async fn commit(&self, id: &str) -> (StatusCode, Value) {
        self.json("POST", &format!("/uploads/{id}/commit"), Value::Null)
            .await
    }
}

async fn fleet_client(store: &Store, state: &AppState, fleet: &str) -> Client {
    Client {
        state: state.clone(),
        token: api_token(store, &Scope::Fleet(fleet.into())).await,
    }
}

fn stored_clip(blobs: &Blobs, clip_id: &Value) -> Vec<u8> {
    let id: ClipId = clip_id.as_str().expect("clip id").parse().expect("uuid");
    std::fs::read(blobs.path(&BlobKey::clip_file(id, CLIP_FILE))).expect("stored clip")
}

/// `POST /clips` of a frames zip with `metadata`.
async fn post_clip(client: &Client, zip: &[u8], metadata: Value) -> (StatusCode, Value) {
    let (content_type, body) = multipart(&[
        ("frames", Some("f.zip"), zip.to_vec()),
        ("metadata", None, metadata.to_string().into_bytes()),
    ]);
    let request = Request::builder()
        .method("POST")
        .uri("/clips")
        .header("content-type", content_type);
    let (status, _, value) = client.send(request, Body::from(body)).await;
    (status, value)
}

const METADATA: &str = r#"{"intrinsics": {"hfov_deg": 80}, "pairs": {"min_gap": 1, "max_gap": 2}}"#;

#[tokio::test]
async fn upload_cut_at_random_offsets_and_resumed_is_byte_identical() {
    let dir = tempfile::tempdir().expect("tempdir");
    for url in urls(dir.path(), "ingest_resume").await {
        let (store, blobs, state) = setup(&url, dir.path(), clock()).await;
        let client = fleet_client(&store, &state, "fleet-a").await;
        let metadata: Value = serde_json::from_str(METADATA).expect("json");
        // Several clips and seeds: cuts land at arbitrary bytes (inside PNGs, zip headers, …).
        for seed in 0..3u64 {
            let clip = clip_zip(6, seed);
            let (status, created) = client.create(&clip, metadata.clone()).await;
            assert_eq!(status, StatusCode::CREATED, "{created}");
            let id = created["id"].as_str().expect("id").to_owned();
            assert_eq!(created["offset"], 0);

            let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
            let mut cuts = 0;
            loop {
                let offset = client.offset(&id).await as usize;
                if offset == clip.len() {
                    break;
                }
                // Send the rest, but the link drops after a random number of bytes (or not).
                let rest = clip.len() - offset;
                let cut_after = rng.gen_range(1..=rest);
                let cut = cut_after < rest || rng.gen_bool(0.2);
                let (status, body) = client
                    .put(&id, offset, &clip[offset..offset + cut_after], cut, None)
                    .await;
                if cut {
                    cuts += 1;
                    assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
                    assert!(
                        body["message"].as_str().unwrap_or("").contains("cut off"),
                        "{body}"
                    );
                } else {
                    assert_eq!(status, StatusCode::OK, "{body}");
                }
                // What arrived before the cut is acknowledged exactly.
                assert_eq!(client.offset(&id).await as usize, offset + cut_after);
                // A chunk at a stale offset is refused and changes nothing.
                if offset > 0 && offset + cut_after < clip.len() {
                    let (status, body) =
                        client.put(&id, offset, &clip[offset..], false, None).await;
                    assert_eq!(status, StatusCode::CONFLICT, "{body}");
                    assert!(body["message"]
                        .as_str()
                        .unwrap_or("")
                        .contains("resume from"));
                }
            }
            assert!(cuts >= 1, "seed {seed}: the test must cut at least once");
            let (status, done) = client.commit(&id).await;
            assert_eq!(status, StatusCode::ACCEPTED, "{done}");
            assert_eq!(
                stored_clip(&blobs, &done["clip_id"]),
                clip,
                "byte-identical clip"
            );
            let upload: UploadId = id.parse().expect("uuid");
            assert!(
                !ChunkStore::of(&blobs).path(upload).exists(),
                "committed bytes leave uploads/"
            );
            // A repeated commit (the 202 was lost) answers the same clip and job.
            let (status, again) = client.commit(&id).await;
            assert_eq!(status, StatusCode::ACCEPTED, "{again}");
            assert_eq!(again, done);
            let (_, view) = client
                .json("GET", &format!("/uploads/{id}"), Value::Null)
                .await;
            assert_eq!(view["state"], "committed");
            assert_eq!(view["job_id"], done["job_id"]);
        }
        // Another fleet cannot see, write or commit the session.
        let clip = clip_zip(3, 9);
        let (_, created) = client.create(&clip, metadata.clone()).await;
        let id = created["id"].as_str().expect("id").to_owned();
        let other = fleet_client(&store, &state, "fleet-b").await;
        assert_eq!(
            other.put(&id, 0, &clip, false, None).await.0,
            StatusCode::NOT_FOUND
        );
        assert_eq!(other.commit(&id).await.0, StatusCode::NOT_FOUND);
        // Committing before every byte arrived says where to resume.
        let (status, body) = client.commit(&id).await;
        assert_eq!(status, StatusCode::CONFLICT, "{body}");
        assert!(
            body["message"]
                .as_str()
                .unwrap_or("")
                .contains("Upload-Offset 0"),
            "{body}"
        );
        store.close().await;
    }
}

#[tokio::test]
async fn corrupted_chunk_is_rejected_and_a_corrupted_clip_fails_its_commit() {
    let dir = tempfile::tempdir().expect("tempdir");
    for url in urls(dir.path(), "ingest_corrupt").await {
        let (store, blobs, state) = setup(&url, dir.path(), clock()).await;
        let client = fleet_client(&store, &state, "fleet-a").await;
        let metadata: Value = serde_json::from_str(METADATA).expect("json");
        let clip = clip_zip(4, 7);
        let (_, created) = client.create(&clip, metadata.clone()).await;
        let id = created["id"].as_str().expect("id").to_owned();
        let half = clip.len() / 2;

        // A checksummed chunk with one flipped bit in transit: refused whole.
        let mut corrupted = clip[..half].to_vec();
        corrupted[half / 3] ^= 0x10;
        let (status, body) = client
            .put(&id, 0, &corrupted, false, Some(sha_hex(&clip[..half])))
            .await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
        assert_eq!(body["code"], "checksum_mismatch");
        assert_eq!(
            client.offset(&id).await,
            0,
            "nothing of a bad chunk is acknowledged"
        );
        // The same chunk sent intact is acknowledged; so is a cut checksummed chunk not at all.
        let (status, _) = client
            .put(&id, 0, &clip[..half], false, Some(sha_hex(&clip[..half])))
            .await;
        assert_eq!(status, StatusCode::OK);
        let (status, _) = client
            .put(
                &id,
                half,
                &clip[half..half + 10],
                true,
                Some(sha_hex(&clip[half..])),
            )
            .await;
        assert_eq!(status, StatusCode::BAD_REQUEST);
        assert_eq!(client.offset(&id).await as usize, half);
        let (status, _) = client.put(&id, half, &clip[half..], false, None).await;
        assert_eq!(status, StatusCode::OK);
        let (status, done) = client.commit(&id).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{done}");
        assert_eq!(stored_clip(&blobs, &done["clip_id"]), clip);

        // Unchecksummed chunks carrying a corrupted byte: the commit's SHA-256 check refuses the
        // clip, fails the session and removes its bytes.
        let (_, created) = client.create(&clip, metadata.clone()).await;
        let id = created["id"].as_str().expect("id").to_owned();
        let mut bad = clip.clone();
        bad[clip.len() - 5] ^= 0xff;
        assert_eq!(
            client.put(&id, 0, &bad, false, None).await.0,
            StatusCode::OK
        );
        let (status, body) = client.commit(&id).await;
        assert_eq!(status, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
        assert_eq!(body["code"], "checksum_mismatch");
        let (_, view) = client
            .json("GET", &format!("/uploads/{id}"), Value::Null)
            .await;
        assert_eq!(view["state"], "failed");
        assert!(view["clip_id"].is_null());
        let upload: UploadId = id.parse().expect("uuid");
        assert!(
            !ChunkStore::of(&blobs).path(upload).exists(),
            "failed bytes removed"
        );
        assert_eq!(client.commit(&id).await.0, StatusCode::CONFLICT);
        store.close().await;
    }
}

#[tokio::test]
async fn abandoned_upload_expires_and_its_bytes_are_removed() {
    let dir = tempfile::tempdir().expect("tempdir");
    for url in urls(dir.path(), "ingest_expiry").await {
        let clock = clock();
        let (store, blobs, state) = setup(&url, dir.path(), clock.clone()).await;
        let client = fleet_client(&store, &state, "fleet-a").await;
        let metadata: Value = serde_json::from_str(METADATA).expect("json");
        let clip = clip_zip(3, 3);
        let (_, created) = client.create(&clip, metadata.clone()).await;
        let id = created["id"].as_str().expect("id").to_owned();
        let upload: UploadId = id.parse().expect("uuid");
        assert_eq!(
            client.put(&id, 0, &clip[..100], false, None).await.0,
            StatusCode::OK
        );
        let chunks = ChunkStore::of(&blobs);
        assert!(chunks.path(upload).exists());

        // Activity keeps a session alive: just before the TTL nothing expires.
        clock.advance(dashpose::ingest::UPLOAD_TTL - Duration::from_secs(60));
        assert_eq!(
            dashpose::ingest::expire_uploads(&store, &chunks)
                .await
                .expect("expire"),
            0
        );
        clock.advance(Duration::from_secs(120));
        assert_eq!(
            dashpose::ingest::expire_uploads(&store, &chunks)
                .await
                .expect("expire"),
            1
        );
        assert!(!chunks.path(upload).exists(), "expired bytes removed");
        let (_, view) = client
            .json("GET", &format!("/uploads/{id}"), Value::Null)
            .await;
        assert_eq!(view["state"], "expired");
        let (status, body) = client.put(&id, 100, &clip[100..], false, None).await;
        assert_eq!(status, StatusCode::GONE, "{body}");
        assert_eq!(client.commit(&id).await.0, StatusCode::GONE);
        store.close().await;
    }
}

/// The clip spec the store holds for a `POST /clips` response.
async fn stored_spec(store: &Store, created: &Value) -> ClipSpec {
    let clip_id: ClipId = created["clip_id"]
        .as_str()
        .expect("id")
        .parse()
        .expect("uuid");
    let clip = store
        .get_clip(&Scope::BackOffice, clip_id)
        .await
        .expect("read")
        .expect("clip");
    serde_json::from_value(clip.metadata).expect("spec")
}

#[tokio::test]
async fn device_camera_profile_supplies_intrinsics_and_missing_ones_are_a_clear_error() {
    let dir = tempfile::tempdir().expect("tempdir");
    for url in urls(dir.path(), "ingest_devices").await {
        let (store, _blobs, state) = setup(&url, dir.path(), clock()).await;
        let client = fleet_client(&store, &state, "fleet-a").await;
        let (status, profile) = client
            .json(
                "PUT",
                "/devices/cam-7/camera",
                json!({"fx": 700.0, "fy": 710.0, "cx": 48.0, "cy": 32.0}),
            )
            .await;
        assert_eq!(status, StatusCode::OK, "{profile}");
        assert_eq!(profile["fx"], 700.0);
        let (status, body) = client
            .json(
                "PUT",
                "/devices/cam-7/camera",
                json!({"fx": -1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0}),
            )
            .await;
        assert_eq!(status, StatusCode::BAD_REQUEST);
        assert!(
            body["message"]
                .as_str()
                .unwrap_or("")
                .starts_with("camera.fx"),
            "{body}"
        );
        let (status, _) = client
            .json("PUT", "/devices/cam%207/camera", json!({"hfov_deg": 90}))
            .await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "ids are path-safe");

        let zip = clip_zip(3, 1);
        // The device's profile is used when the upload names the device and gives no intrinsics.
        let (status, created) = post_clip(&client, &zip, json!({"device_id": "cam-7"})).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{created}");
        let spec = stored_spec(&store, &created).await;
        assert_eq!(
            spec.camera,
            CameraSpec::Pinhole(dashpose::geometry::Intrinsics::new(
                700.0, 710.0, 48.0, 32.0
            ))
        );
        // Explicit intrinsics win over the profile.
        let (status, created) = post_clip(
            &client,
            &zip,
            json!({"device_id": "cam-7", "intrinsics": {"hfov_deg": 75}}),
        )
        .await;
        assert_eq!(status, StatusCode::ACCEPTED);
        let spec = stored_spec(&store, &created).await;
        assert_eq!(spec.camera, CameraSpec::HfovDeg(75.0));

        // Neither intrinsics nor a profile: the error names what to send.
        let (status, body) = post_clip(&client, &zip, json!({"device_id": "cam-8"})).await;
        assert_eq!(status, StatusCode::BAD_REQUEST);
        let message = body["message"].as_str().unwrap_or("");
        assert!(
            message.contains("device `cam-8` has no camera profile"),
            "{message}"
        );
        assert!(message.contains("PUT /devices/cam-8/camera"), "{message}");
        let (status, body) = post_clip(&client, &zip, json!({})).await;
        assert_eq!(status, StatusCode::BAD_REQUEST);
        assert_eq!(body["code"], "missing_field");
        let message = body["message"].as_str().unwrap_or("");
        assert!(
            message.contains("hfov_deg") && message.contains("device_id"),
            "{message}"
        );
        // The same goes for a resumable upload, refused at creation.
        let (status, body) = client.create(&zip, json!({"device_id": "cam-8"})).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");

        // Profiles are per fleet.
        let other = fleet_client(&store, &state, "fleet-b").await;
        assert_eq!(
            other
                .json("GET", "/devices/cam-7/camera", Value::Null)
                .await
                .0,
            StatusCode::NOT_FOUND
        );
        let (status, _) = post_clip(&other, &zip, json!({"device_id": "cam-7"})).await;
        assert_eq!(
            status,
            StatusCode::BAD_REQUEST,
            "another fleet's profile is never used"
        );
        let (status, mine) = client
            .json("GET", "/devices/cam-7/camera", Value::Null)
            .await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(mine["fy"], 710.0);
        store.close().await;
    }
}

// ---------------------------------------------------------------------------------------------
// Telemetry through the service, and webhooks.

/// A stand-in compute: one keypoint per frame, and a pair's pose is its telemetry prior when
/// the worker hands one over (so the test sees the prior travel from the clip to the pair).
struct TelemetryEcho;

impl dashpose::worker::Compute for TelemetryEcho {
    fn extract(
        &mut self,
        image: &image::GrayImage,
    ) -> Result<
        (
            dashpose::pipeline::Features,
            dashpose::pipeline::StageTimings,
        ),
        dashpose::pipeline::PipelineError,
    > {
        let features = dashpose::pipeline::Features {
            width: image.width(),
            height: image.height(),
            ..dashpose::pipeline::Features::default()
        };
        Ok((features, dashpose::pipeline::StageTimings::default()))
    }

    fn estimate_pair(
        &mut self,
        _: &dashpose::pipeline::Features,
        _: &dashpose::pipeline::Features,
        _: &dashpose::geometry::Intrinsics,
        _: &dashpose::geometry::Intrinsics,
    ) -> dashpose::pipeline::PairEstimate {
        dashpose::pipeline::PairEstimate {
            failure: Some("stand-in: no telemetry".into()),
            ..Default::default()
        }
    }

    fn estimate_pair_with_telemetry(
        &mut self,
        a: &dashpose::pipeline::Features,
        b: &dashpose::pipeline::Features,
        k_a: &dashpose::geometry::Intrinsics,
        k_b: &dashpose::geometry::Intrinsics,
        telemetry: Option<&dashpose::geometry::RelativePose>,
    ) -> (
        dashpose::pipeline::PairEstimate,
        dashpose::telemetry::prior::PriorSource,
    ) {
        match telemetry {
            Some(prior) => (
                dashpose::pipeline::PairEstimate {
                    pose: Some(*prior),
                    prior: Some(*prior),
                    confidence: 1.0,
                    ..Default::default()
                },
                dashpose::telemetry::prior::PriorSource::Telemetry,
            ),
            None => (
                self.estimate_pair(a, b, k_a, k_b),
                dashpose::telemetry::prior::PriorSource::None,
            ),
        }
    }
}

/// Accepts HTTP requests on a local port, answering `status`; returns the requests' raw bytes.
async fn receiver(status: u16) -> (String, tokio::task::JoinHandle<Vec<Vec<u8>>>) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let url = format!("http://{}/hook", listener.local_addr().expect("addr"));
    let task = tokio::spawn(async move {
        let mut got = Vec::new();
        while let Ok(Ok((mut socket, _))) =
            tokio::time::timeout(Duration::from_secs(5), listener.accept()).await
        {
            let mut request = Vec::new();
            let mut buffer = [0u8; 4096];
            // Head, then the declared body.
            loop {
                let n = socket.read(&mut buffer).await.unwrap_or(0);
                request.extend_from_slice(&buffer[..n]);
                let text = String::from_utf8_lossy(&request).to_string();
                if let Some(head_end) = text.find("\r\n\r\n") {
                    let len: usize = text
                        .lines()
                        .find_map(|l| l.strip_prefix("Content-Length: "))
                        .and_then(|v| v.trim().parse().ok())
                        .unwrap_or(0);
                    if request.len() >= head_end + 4 + len || n == 0 {
                        break;
                    }
                } else if n == 0 {
                    break;
                }
            }
            let answer = format!("HTTP/1.1 {status} X\r\nContent-Length: 0\r\n\r\n");
            let _ = socket.write_all(answer.as_bytes()).await;
            got.push(request);
            if got.len() == 1 {
                break;
            }
        }
        got
    });
    (url, task)
}

/// One worker thread with the [`TelemetryEcho`] compute.
fn echo_workers(store: &Store, blobs: &Blobs) -> dashpose::worker::WorkerPool {
    let factory: dashpose::worker::ComputeFactory =
        Arc::new(|_| Ok(Box::new(TelemetryEcho) as Box<dyn dashpose::worker::Compute>));
    dashpose::worker::WorkerPool::spawn(
        store.clone(),
        blobs.clone(),
        dashpose::worker::WorkerConfig {
            threads: 1,
            poll: Duration::from_millis(50),
            shutdown_grace: Duration::from_secs(5),
            name: "ingest-test".into(),
            ..dashpose::worker::WorkerConfig::default()
        },
        factory,
    )
    .expect("workers")
}

/// `POST /clips` of a video with `metadata` and `extra` parts (`telemetry`, `ground_truth`); the
/// job id.
async fn post_video(
    client: &Client,
    video: Vec<u8>,
    metadata: Value,
    extra: Vec<crate::support::Part<'static>>,
) -> String {
    let mut parts = vec![
        ("video", Some("clip.mp4"), video),
        ("metadata", None, metadata.to_string().into_bytes()),
    ];
    parts.extend(extra);
    let (content_type, body) = multipart(&parts);
    let (status, _, created) = client
        .send(
            Request::builder()
                .method("POST")
                .uri("/clips")
                .header("content-type", content_type),
            Body::from(body),
        )
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{created}");
    created["job_id"].as_str().expect("job").to_owned()
}

/// The job's view once it succeeded or failed (two minutes at most).
async fn wait_for_job(client: &Client, job: &str) -> Value {
    let started = std::time::Instant::now();
    loop {
        let (_, view) = client
            .json("GET", &format!("/jobs/{job}"), Value::Null)
            .await;
        if view["status"] == "succeeded" || view["status"] == "failed" {
            return view;
        }
        assert!(started.elapsed() < Duration::from_secs(120), "{view}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

#[tokio::test]
async fn gopro_clip_gets_per_frame_telemetry_telemetry_priors_a_geojson_track_and_a_signed_webhook()
{
    let Some(data) = dashpose::dataset::shared_data_dir() else {
        eprintln!("skipping: shared data not found (set DASHPOSE_DATA)");
        return;
    };
    let clip = std::fs::read(data.join("gopro_gpmf_videos/max-heromode.mp4")).expect("gopro clip");
    if std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_err()
    {
        eprintln!("skipping: ffmpeg is not installed");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let url = format!("sqlite://{}", dir.path().join("e2e.db").display());
    let (store, blobs, state) = setup(
        &url,
        dir.path(),
        Arc::new(ManualClock::new(dashpose::domain::UnixMillis::now())),
    )
    .await;
    let client = fleet_client(&store, &state, "fleet-a").await;
    // A fleet webhook that answers 204, and one whose receiver is gone (retried later).
    let (hook_url, hook) = receiver(204).await;
    let (status, created_hook) = client
        .json(
            "POST",
            "/webhooks",
            json!({"url": hook_url, "secret": "0123456789abcdef-secret"}),
        )
        .await;
    assert_eq!(status, StatusCode::CREATED, "{created_hook}");
    let (status, dead_hook) = client
        .json(
            "POST",
            "/webhooks",
            json!({"url": "http://127.0.0.1:9/gone"}),
        )
        .await;
    assert_eq!(status, StatusCode::CREATED, "{dead_hook}");
    assert!(
        dead_hook["secret"].as_str().unwrap_or("").len() >= 16,
        "a secret is generated"
    );
    let (status, _) = client
        .json("POST", "/webhooks", json!({"url": "https://x/y"}))
        .await;
    assert_eq!(status, StatusCode::BAD_REQUEST);

    let pool = echo_workers(&store, &blobs);
    let job = post_video(
        &client,
        clip,
        json!({"intrinsics": {"hfov_deg": 118}, "sampling": {"every_nth": 10}}),
        Vec::new(),
    )
    .await;
    let view = wait_for_job(&client, &job).await;
    assert_eq!(view["status"], "succeeded", "{view}");
    pool.shutdown().await;

    // Every pair used the telemetry prior and carries its GPS distance.
    let job_id: dashpose::domain::JobId = job.parse().expect("uuid");
    let results = store
        .pair_poses(&Scope::BackOffice, job_id)
        .await
        .expect("pairs");
    assert_eq!(
        results.len(),
        31,
        "32 frames (every 10th of 315), consecutive pairs"
    );
    let with_prior = results
        .iter()
        .filter(|r| r.result["prior_source"] == "telemetry")
        .count();
    let scaled = results
        .iter()
        .filter(|r| r.result["scale_m"].as_f64().is_some())
        .count();
    println!("pairs with the telemetry prior {with_prior}/31, with a GPS scale {scaled}/31");
    assert!(with_prior >= 30 && scaled >= 28, "{with_prior} {scaled}");
    // `/poses` serves both per pair.
    let (status, poses) = client
        .json("GET", &format!("/jobs/{job}/poses"), Value::Null)
        .await;
    assert_eq!(status, StatusCode::OK);
    let served = poses["pairs"].as_array().expect("pairs");
    assert_eq!(served.len(), 31);
    for (row, view) in results.iter().zip(served) {
        assert_eq!(view["prior_source"], row.result["prior_source"], "{view}");
        assert_eq!(view["scale_m"], row.result["scale_m"], "{view}");
    }
    assert_eq!(
        served
            .iter()
            .filter(|p| p["prior_source"] == "telemetry")
            .count(),
        with_prior
    );

    // The per-frame record: GPS on the frames inside the GPS record, gyro increments.
    let (status, record) = client
        .json("GET", &format!("/jobs/{job}/telemetry"), Value::Null)
        .await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(record["source"], "gpmf");
    assert_eq!(record["gps_samples"], 191);
    let frames = record["frames"].as_array().expect("frames");
    assert_eq!(frames.len(), 32);
    assert!(frames.iter().filter(|f| f["gps"].is_object()).count() >= 30);

    // The track on the map.
    let (status, headers, geo) = client
        .send(
            Request::builder()
                .method("GET")
                .uri(format!("/jobs/{job}/trajectory.geojson")),
            Body::empty(),
        )
        .await;
    assert_eq!(status, StatusCode::OK, "{geo}");
    assert_eq!(headers["content-type"], "application/geo+json");
    assert_eq!(geo["type"], "FeatureCollection");
    let gps = geo["features"][0]["geometry"]["coordinates"]
        .as_array()
        .expect("gps line");
    let trajectory = geo["features"][1]["geometry"]["coordinates"]
        .as_array()
        .expect("trajectory");
    let rms = geo["features"][1]["properties"]["fit_rms_m"]
        .as_f64()
        .expect("rms");
    println!(
        "geojson: gps {} points, trajectory {} points, fit rms {rms:.2} m",
        gps.len(),
        trajectory.len()
    );
    assert!(gps.len() >= 28 && trajectory.len() >= 28);
    for p in trajectory {
        let (lon, lat) = (p[0].as_f64().expect("lon"), p[1].as_f64().expect("lat"));
        assert!(
            (lat - 33.1268).abs() < 0.01 && (lon + 117.3273).abs() < 0.01,
            "{p}"
        );
    }
    assert!(rms.is_finite() && rms < 50.0, "{rms}");

    // Webhooks: one signed POST to the live receiver; the dead one is retried later.
    let sent = dashpose::webhooks::deliver_due(&store)
        .await
        .expect("deliver");
    assert_eq!(sent, 2);
    let requests = hook.await.expect("receiver");
    let request = String::from_utf8(requests[0].clone()).expect("utf8");
    let (head, body) = request.split_once("\r\n\r\n").expect("http request");
    assert!(head.contains("Dashpose-Event: job.succeeded"), "{head}");
    let signature = head
        .lines()
        .find_map(|l| l.strip_prefix("Dashpose-Signature: "))
        .expect("signature header");
    let t: i64 = signature
        .split(',')
        .next()
        .and_then(|t| t.strip_prefix("t="))
        .and_then(|t| t.parse().ok())
        .expect("t=");
    assert_eq!(
        signature,
        dashpose::webhooks::signature("0123456789abcdef-secret", t, body.as_bytes()),
        "HMAC-SHA256 over t.body"
    );
    let event: Value = serde_json::from_str(body).expect("json body");
    assert_eq!(event["job_id"], json!(job));
    let hook_id = created_hook["id"].as_str().expect("id");
    let (_, log) = client
        .json(
            "GET",
            &format!("/webhooks/{hook_id}/deliveries"),
            Value::Null,
        )
        .await;
    assert_eq!(log[0]["state"], "delivered", "{log}");
    assert_eq!(log[0]["last_status"], 204);
    let dead_id = dead_hook["id"].as_str().expect("id");
    let (_, log) = client
        .json(
            "GET",
            &format!("/webhooks/{dead_id}/deliveries"),
            Value::Null,
        )
        .await;
    assert_eq!(log[0]["state"], "pending", "{log}");
    assert_eq!(log[0]["attempts"], 1);
    assert!(log[0]["last_error"].as_str().is_some(), "{log}");
    // Not due yet (back-off), and the delivered one is never sent twice.
    assert_eq!(
        dashpose::webhooks::deliver_due(&store)
            .await
            .expect("deliver"),
        0
    );
    // Another fleet sees neither webhook.
    let other = fleet_client(&store, &state, "fleet-b").await;
    let (_, list) = other.json("GET", "/webhooks", Value::Null).await;
    assert_eq!(list, json!([]));
    assert_eq!(
        other
            .json(
                "GET",
                &format!("/webhooks/{hook_id}/deliveries"),
                Value::Null
            )
            .await
            .0,
        StatusCode::NOT_FOUND
    );
    store.close().await;
}

#[tokio::test]
async fn finished_jobs_queue_one_webhook_event_each_on_both_backends() {
    let dir = tempfile::tempdir().expect("tempdir");
    for url in urls(dir.path(), "ingest_hooks").await {
        let (store, _blobs, _state) = setup(&url, dir.path(), clock()).await;
        let fleet = Scope::Fleet("fleet-a".into());
        let hook = store
            .create_webhook(&fleet, None, "http://127.0.0.1:9/x", "0123456789abcdef")
            .await
            .expect("webhook");
        let other = store
            .create_webhook(
                &Scope::Fleet("fleet-b".into()),
                None,
                "http://127.0.0.1:9/y",
                "0123456789abcdef",
            )
            .await
            .expect("webhook");
        let clip = dashpose::store::NewClip {
            id: ClipId::new(),
            fleet: Some("fleet-a".into()),
            vehicle_id: None,
            captured_at: None,
            metadata: json!({}),
            blob_path: "clips/x".into(),
            frame_count: None,
            idempotency_key: None,
            request_sha256: None,
        };
        let created = store
            .create_clip_job(&clip, json!({}), 3)
            .await
            .expect("clip");
        assert_eq!(
            store.queue_finished_job_events().await.expect("queue"),
            0,
            "job still queued"
        );
        store
            .cancel_job(&fleet, created.job.id)
            .await
            .expect("cancel");
        assert_eq!(store.queue_finished_job_events().await.expect("queue"), 1);
        assert_eq!(
            store.queue_finished_job_events().await.expect("queue"),
            0,
            "once per job"
        );
        let due = store
            .take_due_deliveries(Duration::from_secs(30), 10)
            .await
            .expect("due");
        assert_eq!(due.len(), 1);
        assert_eq!(due[0].event, "job.canceled");
        assert_eq!(due[0].webhook_id, hook.id);
        assert!(
            store
                .take_due_deliveries(Duration::from_secs(30), 10)
                .await
                .expect("due")
                .is_empty(),
            "held while sent"
        );
        assert!(store
            .list_deliveries(&Scope::Fleet("fleet-b".into()), other.id)
            .await
            .expect("log")
            .is_empty());
        store.close().await;
    }
}

/// Distance sampling and side files through the service (SQLite; the store is not what is
/// under test): a GPX side file with a 4 s stop replaces the MAX's own GPS and is aligned by
/// the video's creation time; `every_m` keeps a frame a metre and lists the stop as skipped;
/// `/poses` shows each pair's prior and metric scale; a clip without GPS fails its job with the
/// reason; a broken side file is reported and ignored.
#[tokio::test]
async fn every_m_with_a_gpx_side_file_skips_the_stop_and_a_clip_without_gps_fails_clearly() {
    let Some(data) = dashpose::dataset::shared_data_dir() else {
        eprintln!("skipping: shared data not found (set DASHPOSE_DATA)");
        return;
    };
    let gopro = data.join("gopro_gpmf_videos");
    let max = std::fs::read(gopro.join("max-heromode.mp4")).expect("gopro clip");
    let karma = std::fs::read(gopro.join("karma.mp4")).expect("karma clip");
    if std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_err()
    {
        eprintln!("skipping: ffmpeg is not installed");
        return;
    }
    let dir = tempfile::tempdir().expect("tempdir");
    let url = format!("sqlite://{}", dir.path().join("every_m.db").display());
    let (store, blobs, state) = setup(&url, dir.path(), clock()).await;
    let client = fleet_client(&store, &state, "fleet-a").await;
    let pool = echo_workers(&store, &blobs);
    let created = dashpose::telemetry::video_creation_unix_s(&gopro.join("max-heromode.mp4"))
        .expect("creation time");
    // Clip time = file time − 1 s; stopped from clip time 3 s to 7 s.
    let gpx = crate::telemetry::gpx_log(created - 1.0, 12.0, |t| {
        if (4.0..8.0).contains(&t) {
            0.0
        } else {
            2.0
        }
    });
    // Ground truth per video frame k: yawed by YAW_PER_FRAME·k, so a pair's true rotation
    // depends on which video frames its sampled frames are.
    const YAW_PER_FRAME: f64 = 0.002;
    let gt_rotation = |k: u64| Rotation3::from_euler_angles(0.0, YAW_PER_FRAME * k as f64, 0.0);
    let poses_txt: String = (0..315u64)
        .map(|k| {
            let r = gt_rotation(k);
            format!(
                "{} {} {} 0 {} {} {} 0 {} {} {} {}\n",
                r[(0, 0)],
                r[(0, 1)],
                r[(0, 2)],
                r[(1, 0)],
                r[(1, 1)],
                r[(1, 2)],
                r[(2, 0)],
                r[(2, 1)],
                r[(2, 2)],
                0.05 * k as f64
            )
        })
        .collect();
    let with_stop = post_video(
        &client,
        max.clone(),
        json!({"intrinsics": {"hfov_deg": 118}, "sampling": {"every_m": 1.0}}),
        vec![
            ("telemetry", Some("track.gpx"), gpx.into_bytes()),
            ("ground_truth", Some("poses.txt"), poses_txt.into_bytes()),
        ],
    )
    .await;
    let no_gps = post_video(
        &client,
        karma,
        json!({"intrinsics": {"hfov_deg": 118}, "sampling": {"every_m": 5.0}}),
        Vec::new(),
    )
    .await;
    let broken_side = post_video(
        &client,
        max,
        json!({"intrinsics": {"hfov_deg": 118}, "sampling": {"every_nth": 30}}),
        vec![(
            "telemetry",
            Some("track.txt"),
            b"\x00\x01 neither gpx nor nmea".to_vec(),
        )],
    )
    .await;

    let view = wait_for_job(&client, &with_stop).await;
    assert_eq!(view["status"], "succeeded", "{view}");
    let (_, record) = client
        .json("GET", &format!("/jobs/{with_stop}/telemetry"), Value::Null)
        .await;
    assert_eq!(record["gps_source"], "gpx", "{}", record["warnings"]);
    assert_eq!(record["imu_axes"], "XzY");
    let plan = &record["distance_sampling"];
    let kept: Vec<u64> = plan["kept_source_frames"]
        .as_array()
        .expect("kept")
        .iter()
        .map(|k| k.as_u64().expect("frame"))
        .collect();
    let skipped = plan["skipped"].as_array().expect("skipped");
    println!(
        "every_m 1 with a GPX stop: kept {} of {} source frames, skipped {skipped:?}",
        kept.len(),
        plan["source_frames"]
    );
    assert_eq!(skipped.len(), 1);
    assert_eq!(skipped[0]["reason"], "stationary");
    let (a, b) = (
        skipped[0]["first_source_frame"].as_u64().expect("first"),
        skipped[0]["last_source_frame"].as_u64().expect("last"),
    );
    assert!(
        (84..=96).contains(&a) && (204..=216).contains(&b),
        "{a}..{b}"
    );
    assert!(kept.iter().all(|&k| k < a || k > b), "{kept:?}");
    let frames = record["frames"].as_array().expect("frames");
    assert_eq!(frames.len(), kept.len());
    for (f, &k) in frames.iter().zip(&kept) {
        assert_eq!(f["source_frame"], json!(k));
    }
    let (_, poses) = client
        .json("GET", &format!("/jobs/{with_stop}/poses"), Value::Null)
        .await;
    let pairs = poses["pairs"].as_array().expect("pairs");
    assert_eq!(
        pairs.len(),
        kept.len() - 1,
        "consecutive pairs of kept frames"
    );
    for p in pairs {
        assert_eq!(p["prior_source"], "telemetry", "{p}");
        // Kept every 1 m at 2 m/s and 30 fps (6.7 cm a frame): each step 1.0–1.1 m.
        let scale = p["scale_m"].as_f64().expect("scale_m");
        assert!((0.99..1.15).contains(&scale), "{p}");
    }

    // Metrics compare each pair with the ground truth of its kept video frames.
    let (status, metrics) = client
        .json("GET", &format!("/jobs/{with_stop}/metrics"), Value::Null)
        .await;
    assert_eq!(status, StatusCode::OK, "{metrics}");
    let per_pair = metrics["per_pair"].as_array().expect("per_pair");
    assert_eq!(per_pair.len(), pairs.len());
    for (m, p) in per_pair.iter().zip(pairs) {
        let q = p["pose"]["rotation_wxyz"].as_array().expect("rotation");
        let q: Vec<f64> = q.iter().map(|v| v.as_f64().expect("number")).collect();
        let estimated = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[0], q[1], q[2], q[3],
        ));
        let [i, j] = [0, 1].map(|e| kept[p["frames"][e].as_u64().expect("frame") as usize]);
        // T_j_i of camera-to-world poses: R_j_i = R_w_j^T R_w_i.
        let truth = gt_rotation(j).inverse() * gt_rotation(i);
        let expected = (estimated.to_rotation_matrix().inverse() * truth)
            .angle()
            .to_degrees();
        let got = m["rotation_deg"].as_f64().expect("rotation_deg");
        // acos of a trace near 1 resolves ~1e-6°; a wrong frame map is off by ≥ 0.1°.
        assert!((got - expected).abs() < 1e-3, "{m} vs {expected}");
    }

    // The match picture of pair 1 (sampled frames 1 and 2) shows the video frames kept for
    // them, not video frames 1 and 2: its left half is video frame kept[1], pixel for pixel.
    let (status, png) = client
        .get_bytes(&format!("/jobs/{with_stop}/pairs/1/matches.png"))
        .await;
    assert_eq!(status, StatusCode::OK);
    let picture = image::load_from_memory(&png).expect("png").to_rgb8();
    let decoded_dir = tempfile::tempdir().expect("tempdir");
    let decoded = dashpose::pipeline::decode::decode_video(
        &gopro.join("max-heromode.mp4"),
        dashpose::pipeline::decode::Sampling::All,
        decoded_dir.path(),
        &dashpose::pipeline::decode::DecodeLimits::default(),
    )
    .expect("decode");
    let left_is = |frame: u64| {
        let f = image::open(&decoded[frame as usize].path)
            .expect("frame")
            .to_luma8();
        f.enumerate_pixels()
            .all(|(x, y, p)| picture.get_pixel(x, y).0[0] == p.0[0])
    };
    assert!(left_is(kept[1]), "video frame {} on the left", kept[1]);
    assert!(!left_is(1), "not video frame 1");

    let view = wait_for_job(&client, &no_gps).await;
    assert_eq!(view["status"], "failed", "{view}");
    let error = view["error"].as_str().expect("error");
    println!("karma.mp4 under every_m: {error}");
    assert!(
        error.contains("sampling.every_m measures distance with GPS")
            && error.contains("telemetry"),
        "{error}"
    );

    let view = wait_for_job(&client, &broken_side).await;
    assert_eq!(view["status"], "succeeded", "{view}");
    let (_, record) = client
        .json(
            "GET",
            &format!("/jobs/{broken_side}/telemetry"),
            Value::Null,
        )
        .await;
    assert_eq!(record["gps_source"], Value::Null);
    assert_eq!(record["gps_samples"], 191, "the clip's own GPS stays");
    let warnings = record["warnings"].to_string();
    assert!(
        warnings.contains("telemetry side file") && warnings.contains("ignored"),
        "{warnings}"
    );
    pool.shutdown().await;
    store.close().await;
}

/// The `telemetry` part and the resumable `telemetry` field: stored with the clip, refused
/// with a frame archive (400) and over the limit (413), both naming `telemetry`; a resumable
/// upload's side file waits beside its bytes and goes with them at commit.
#[tokio::test]
async fn telemetry_side_files_are_stored_with_the_clip_and_refused_when_oversize() {
    let dir = tempfile::tempdir().expect("tempdir");
    for url in urls(dir.path(), "ingest_side").await {
        let (store, blobs, state) = setup(&url, dir.path(), clock()).await;
        let client = fleet_client(&store, &state, "fleet-a").await;
        let gpx = crate::telemetry::gpx_log(1.7e9, 3.0, |_| 5.0).into_bytes();
        let send = |parts: Vec<crate::support::Part<'static>>| {
            let (content_type, body) = multipart(&parts);
            client.send(
                Request::builder()
                    .method("POST")
                    .uri("/clips")
                    .header("content-type", content_type),
                Body::from(body),
            )
        };
        let metadata = || ("metadata", None, METADATA.as_bytes().to_vec());
        let (status, _, body) = send(vec![
            ("frames", Some("f.zip"), clip_zip(3, 1)),
            metadata(),
            ("telemetry", Some("t.gpx"), gpx.clone()),
        ])
        .await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
        assert!(body["message"]
            .as_str()
            .expect("message")
            .starts_with("telemetry"));
        let oversize = vec![b'$'; dashpose::api::clips::MAX_TELEMETRY_BYTES + 1];
        let (status, _, body) = send(vec![
            (
                "video",
                Some("v.mp4"),
                b"a video, as far as the API can tell".to_vec(),
            ),
            metadata(),
            ("telemetry", Some("t.nmea"), oversize),
        ])
        .await;
        assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{body}");
        assert!(body["message"]
            .as_str()
            .expect("message")
            .starts_with("telemetry"));
        let (status, _, created) = send(vec![
            (
                "video",
                Some("v.mp4"),
                b"a video, as far as the API can tell".to_vec(),
            ),
            metadata(),
            ("telemetry", Some("t.gpx"), gpx.clone()),
        ])
        .await;
        assert_eq!(status, StatusCode::ACCEPTED, "{created}");
        let clip: ClipId = created["clip_id"]
            .as_str()
            .expect("id")
            .parse()
            .expect("uuid");
        let side = BlobKey::clip_file(clip, dashpose::domain::spec::TELEMETRY_SIDE_FILE);
        assert_eq!(std::fs::read(blobs.path(&side)).expect("side file"), gpx);

        // Resumable: the side file rides on the create request.
        let video = b"another video, resumable".to_vec();
        let metadata: Value = serde_json::from_str(METADATA).expect("json");
        let create = |telemetry: String, part: &str| {
            client.json(
                "POST",
                "/uploads",
                json!({"size": video.len(), "sha256": sha_hex(&video), "part": part,
                       "metadata": metadata, "telemetry": telemetry}),
            )
        };
        let text = String::from_utf8(gpx.clone()).expect("utf8");
        let (status, body) = create(text.clone(), "frames").await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
        assert!(body["message"]
            .as_str()
            .expect("message")
            .starts_with("telemetry"));
        let too_long = "$".repeat(dashpose::api::clips::MAX_TELEMETRY_BYTES + 1);
        let (status, body) = create(too_long, "video").await;
        assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{body}");
        assert!(body["message"]
            .as_str()
            .expect("message")
            .starts_with("telemetry"));
        // Past the create body's own limit axum rejects before the handler parses; the error
        // is still `{code, message}` naming the body.
        let huge = "$".repeat(dashpose::api::uploads::MAX_CREATE_BODY_BYTES + 1);
        let (status, body) = create(huge, "video").await;
        assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{body}");
        assert_eq!(body["code"], "payload_too_large", "{body}");
        assert!(body["message"]
            .as_str()
            .expect("message")
            .starts_with("body: larger than"));
        let (status, session) = create(text, "video").await;
        assert_eq!(status, StatusCode::CREATED, "{session}");
        let id = session["id"].as_str().expect("id").to_owned();
        let upload: UploadId = id.parse().expect("uuid");
        let chunks = ChunkStore::of(&blobs);
        assert!(chunks.side_path(upload).exists(), "kept beside the bytes");
        assert_eq!(
            client.put(&id, 0, &video, false, None).await.0,
            StatusCode::OK
        );
        let (status, created) = client.commit(&id).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{created}");
        let clip: ClipId = created["clip_id"]
            .as_str()
            .expect("id")
            .parse()
            .expect("uuid");
        let side = BlobKey::clip_file(clip, dashpose::domain::spec::TELEMETRY_SIDE_FILE);
        assert_eq!(std::fs::read(blobs.path(&side)).expect("side file"), gpx);
        assert!(
            !chunks.side_path(upload).exists(),
            "removed with the session's bytes"
        );
        store.close().await;
    }
}
