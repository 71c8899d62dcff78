//! End-to-end tests of the service over HTTP: `router(state)` driven with tower `oneshot`, and a
//! real listener on port 0 with an injected shutdown, on SQLite always and on Postgres when
//! `DASHPOSE_TEST_POSTGRES_URL` is set (one schema per test). Clips are made here: PNG frames
//! written with the `image` crate into zip/tar archives, and MP4s made from them with `ffmpeg`
//! (those tests skip with a message when ffmpeg is absent; `scripts/provision.sh` installs it).
//!
//! Most tests run the workers with a stand-in [`Compute`] ([`TableCompute`]) that reads each
//! frame's source index from a brightness block drawn into it and answers the exact relative
//! pose of a known trajectory. That tests the service — ingest, queue, prepare → pairs →
//! finalize, trajectory chaining, metrics, the served shapes — with known answers, independent
//! of the estimator's accuracy. One test runs the real `Pipeline` and asserts only that the job
//! ends with whatever the pipeline of the day does (a recorded reason when it fails).

use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{Request, StatusCode};
use image::GrayImage;
use nalgebra::{Rotation3, Vector3};
use serde_json::{json, Value};
use tower::ServiceExt;

use dashpose::api::{self, AppState};
use dashpose::blobs::Blobs;
use dashpose::domain::Scope;
use dashpose::geometry::{Intrinsics, RelativePose};
use dashpose::pipeline::{
    Features, Keypoint, Match, PairEstimate, PipelineConfig, PipelineError, StageTimings,
};
use dashpose::store::Store;
use dashpose::worker::{pipeline_factory, Compute, ComputeFactory, WorkerConfig, WorkerPool};

use crate::support::{api_token, app_state, bearer, multipart, zip_of, Part, SyntheticClip};

/// Longest a test waits for a job to reach a final state: the stand-in computes in microseconds,
/// so this only bounds a hang.
const JOB_DEADLINE: Duration = Duration::from_secs(60);
/// Fixture frame size: small, even (yuv420 video), above the pipeline's 32-pixel minimum.
const FRAME_W: u32 = 96;
const FRAME_H: u32 = 64;
/// The index block: frame k's top-left BLOCK x BLOCK pixels have brightness BASE + STEP * k.
const BLOCK: u32 = 16;
const BASE: f64 = 20.0;
const STEP: f64 = 20.0;
/// Frames of the fixture clips (index block stays below 255).
const FRAMES: u32 = 10;
/// The stand-in fails every pair that ends on this frame, with [`BLURRED_REASON`].
const BLURRED_FRAME: u32 = 7;
const BLURRED_REASON: &str = "stand-in: frame 7 is blurred";

// ---------------------------------------------------------------------------------------------
// Fixtures

/// Camera-to-world pose of source frame k: 1 m forward steps with a slow yaw, so consecutive
/// relative poses have unit translation and the chained trajectory must equal this exactly.
fn gt_w_from_k(k: u32) -> RelativePose {
    let yaw = 0.02 * k as f64;
    RelativePose::new(
        Rotation3::from_euler_angles(0.0, yaw, 0.0),
        Vector3::new(0.0, 0.0, k as f64),
    )
}

/// Exact `T_j_i` of the fixture trajectory.
fn gt_j_from_i(i: u32, j: u32) -> RelativePose {
    gt_w_from_k(j).inverse().compose(&gt_w_from_k(i))
}

fn poses_txt(frames: u32) -> String {
    (0..frames)
        .map(|k| {
            let v = gt_w_from_k(k).to_row_major_3x4();
            v.iter()
                .map(|x| format!("{x:.12e}"))
                .collect::<Vec<_>>()
                .join(" ")
                + "\n"
        })
        .collect()
}

/// Frame k: the index block over a fixed texture (so video encoders have something to code).
fn frame_image(k: u32) -> GrayImage {
    GrayImage::from_fn(FRAME_W, FRAME_H, |x, y| {
        if x < BLOCK && y < BLOCK {
            image::Luma([(BASE + STEP * k as f64) as u8])
        } else {
            image::Luma([((x * 7 + y * 13) % 64 + 96) as u8])
        }
    })
}

fn png_bytes(k: u32) -> Vec<u8> {
    let mut out = std::io::Cursor::new(Vec::new());
    frame_image(k)
        .write_to(&mut out, image::ImageFormat::Png)
        .expect("png");
    out.into_inner()
}

/// Frames named out of order on purpose: the service must sort by name.
fn frames_zip(frames: u32) -> Vec<u8> {
    let mut entries: Vec<_> = (0..frames)
        .map(|k| (format!("clip/{k:06}.png"), png_bytes(k)))
        .collect();
    entries.reverse();
    zip_of(&entries)
}

fn frames_tar(frames: u32) -> Vec<u8> {
    let mut tar = tar::Builder::new(Vec::new());
    for k in 0..frames {
        let data = png_bytes(k);
        let mut h = tar::Header::new_gnu();
        h.set_size(data.len() as u64);
        h.set_mode(0o644);
        h.set_cksum();
        tar.append_data(&mut h, format!("{k:06}.png"), data.as_slice())
            .expect("tar entry");
    }
    tar.into_inner().expect("tar")
}

fn ffmpeg_available() -> bool {
    let ok = Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("skipping: ffmpeg is not installed (scripts/provision.sh installs it)");
    }
    ok
}

/// An H.264 MP4 of the fixture frames, near-lossless so the index blocks survive.
fn frames_mp4(frames: u32, dir: &Path) -> Vec<u8> {
    let src = dir.join("png");
    std::fs::create_dir_all(&src).expect("dir");
    for k in 0..frames {
        std::fs::write(src.join(format!("{k:06}.png")), png_bytes(k)).expect("frame");
    }
    let out = dir.join("clip.mp4");
    let status = Command::new("ffmpeg")
        .args([
            "-nostdin",
            "-loglevel",
            "error",
            "-y",
            "-framerate",
            "10",
            "-i",
        ])
        .arg(src.join("%06d.png"))
        .args(["-c:v", "libx264", "-crf", "4", "-pix_fmt", "yuv420p"])
        .arg(&out)
        .status()
        .expect("run ffmpeg");
    assert!(status.success(), "ffmpeg could not encode the fixture");
    std::fs::read(out).expect("mp4")
}

fn metadata(extra: Value) -> Vec<u8> {
    let mut m = json!({"intrinsics": {"fx": 80.0, "fy": 80.0, "cx": 48.0, "cy": 32.0}});
    if let (Some(m), Some(extra)) = (m.as_object_mut(), extra.as_object()) {
        m.extend(extra.clone());
    }
    serde_json::to_vec(&m).expect("json")
}

// ---------------------------------------------------------------------------------------------
// The stand-in compute

/// Reads a frame's source index from its index block.
fn frame_index(image: &GrayImage) -> u32 {
    let mut sum = 0.0;
    for y in 2..BLOCK - 2 {
        for x in 2..BLOCK - 2 {
            sum += image.get_pixel(x, y).0[0] as f64;
        }
    }
    let mean = sum / ((BLOCK - 4) * (BLOCK - 4)) as f64;
    ((mean - BASE) / STEP).round().max(0.0) as u32
}

/// Answers the fixture trajectory's exact poses; fails pairs ending on [`BLURRED_FRAME`] and
/// panics on a frame whose index is `panic_on`.
struct TableCompute {
    panic_on: Option<u32>,
}

impl Compute for TableCompute {
    fn extract(&mut self, image: &GrayImage) -> Result<(Features, StageTimings), PipelineError> {
        let k = frame_index(image);
        assert_ne!(Some(k), self.panic_on, "stand-in panics on frame {k}");
        let mut timings = StageTimings::default();
        timings.add("features", 1.0);
        let keypoint = Keypoint {
            x: k as f32,
            y: 3.0,
            score: 1.0,
            scale: 1.0,
            angle: 0.0,
        };
        let features = Features {
            width: image.width(),
            height: image.height(),
            keypoints: vec![keypoint],
            descriptor_dim: 1,
            descriptors: vec![k as f32],
            prior_map: None,
            patches: None,
        };
        Ok((features, timings))
    }

    fn estimate_pair(
        &mut self,
        a: &Features,
        b: &Features,
        _: &Intrinsics,
        _: &Intrinsics,
    ) -> PairEstimate {
        let (i, j) = (a.keypoints[0].x as u32, b.keypoints[0].x as u32);
        let mut out = PairEstimate {
            matches: vec![Match {
                a: 0,
                b: 0,
                distance: 0.0,
                confidence: 1.0,
            }],
            inliers: vec![true],
            ..PairEstimate::default()
        };
        out.timings.add("matching", 0.5);
        if j == BLURRED_FRAME {
            out.inliers = vec![false];
            out.failure = Some(BLURRED_REASON.into());
        } else {
            out.pose = Some(gt_j_from_i(i, j));
            out.num_inliers = 1;
            out.confidence = 1.0;
        }
        out
    }
}

fn table_factory(panic_on: Option<u32>) -> ComputeFactory {
    Arc::new(move |_| Ok(Box::new(TableCompute { panic_on }) as Box<dyn Compute>))
}

// ---------------------------------------------------------------------------------------------
// The service under test

/// One test's service: database, blob directory, router state and (optionally) workers.
struct Svc {
    state: AppState,
    store: Store,
    blobs: Blobs,
    pool: Option<WorkerPool>,
    /// A back-office key's token; [`Svc::call`] sends it unless the request has its own.
    token: String,
    _dir: tempfile::TempDir,
}

#[derive(Clone, Copy, Debug)]
enum Backend {
    Sqlite,
    Postgres,
}

async fn database_url(backend: Backend, dir: &Path) -> Option<String> {
    match backend {
        Backend::Sqlite => Some(format!("sqlite://{}", dir.join("dashpose.db").display())),
        Backend::Postgres => crate::support::postgres_schema_url("api").await,
    }
}

fn worker_config(threads: usize) -> WorkerConfig {
    WorkerConfig {
        threads,
        poll: Duration::from_millis(50),
        shutdown_grace: Duration::from_secs(5),
        name: "test".into(),
        ..WorkerConfig::default()
    }
}

impl Svc {
    /// `None` when the backend is not available (Postgres without the env var).
    async fn start(backend: Backend, workers: Option<ComputeFactory>) -> Option<Svc> {
        let dir = tempfile::tempdir().expect("temp dir");
        let url = database_url(backend, dir.path()).await?;
        let (store, blobs, state) = app_state(&url, dir.path()).await;
        let token = api_token(&store, &Scope::BackOffice).await;
        let mut svc = Svc {
            state,
            store,
            blobs,
            pool: None,
            token,
            _dir: dir,
        };
        if let Some(factory) = workers {
            svc.start_workers(factory, 2);
        }
        Some(svc)
    }

    fn start_workers(&mut self, factory: ComputeFactory, threads: usize) {
        let pool = WorkerPool::spawn(
            self.store.clone(),
            self.blobs.clone(),
            worker_config(threads),
            factory,
        )
        .expect("workers");
        self.pool = Some(pool);
    }

    async fn stop(self) {
        if let Some(pool) = self.pool {
            pool.shutdown().await;
        }
    }

    /// Sends `request` with the back-office key unless it carries `Authorization` already (an
    /// empty one is removed: the way to send no key at all).
    async fn call(&self, mut request: Request<Body>) -> (StatusCode, axum::http::HeaderMap, Value) {
        let headers = request.headers_mut();
        match headers.get("authorization").map(|v| v.is_empty()) {
            None => {
                let value = bearer(&self.token).parse().expect("header");
                headers.insert("authorization", value);
            }
            Some(true) => {
                headers.remove("authorization");
            }
            Some(false) => {}
        }
        let response = api::router(self.state.clone())
            .oneshot(request)
            .await
            .expect("router");
        let (parts, body) = response.into_parts();
        let bytes = axum::body::to_bytes(body, 64 << 20).await.expect("body");
        let value = serde_json::from_slice(&bytes)
            .unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&bytes).into()));
        (parts.status, parts.headers, value)
    }

    async fn get(&self, path: &str) -> (StatusCode, Value) {
        let (status, _, body) = self
            .call(Request::get(path).body(Body::empty()).expect("request"))
            .await;
        (status, body)
    }

    async fn post(&self, path: &str) -> (StatusCode, Value) {
        let (status, _, body) = self
            .call(Request::post(path).body(Body::empty()).expect("request"))
            .await;
        (status, body)
    }

    async fn upload(
        &self,
        parts: &[Part<'_>],
        key: Option<&str>,
    ) -> (StatusCode, axum::http::HeaderMap, Value) {
        let (content_type, body) = multipart(parts);
        let mut request = Request::post("/clips").header("content-type", content_type);
        if let Some(key) = key {
            request = request.header("idempotency-key", key);
        }
        self.call(request.body(Body::from(body)).expect("request"))
            .await
    }

    /// Uploads a synthetic clip with its ground truth and `meta`; the `202` body.
    async fn upload_synthetic(&self, clip: &SyntheticClip, meta: &Value) -> Value {
        let parts = [
            ("metadata", None, serde_json::to_vec(meta).expect("json")),
            ("frames", None, clip.zip.clone()),
            ("ground_truth", None, clip.poses_txt.clone().into_bytes()),
        ];
        let (status, _, body) = self.upload(&parts, None).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{body}");
        body
    }

    /// Polls `GET /jobs/{id}` until the job is final.
    async fn wait_final(&self, job: &str) -> Value {
        let start = Instant::now();
        loop {
            let (status, body) = self.get(&format!("/jobs/{job}")).await;
            assert_eq!(status, StatusCode::OK, "{body}");
            if ["succeeded", "failed", "canceled"].contains(&body["status"].as_str().unwrap_or(""))
            {
                return body;
            }
            assert!(
                start.elapsed() < JOB_DEADLINE,
                "job {job} not final after {JOB_DEADLINE:?}: {body}"
            );
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
    }

    fn clip_dirs(&self) -> usize {
        std::fs::read_dir(self.blobs.root().join("clips"))
            .map(|d| d.count())
            .unwrap_or(0)
    }
}

/// Instantiates `$test(backend)` for SQLite and Postgres.
macro_rules! both {
    ($($test:ident),+ $(,)?) => {
        $(mod $test {
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn sqlite() {
                super::$test(super::Backend::Sqlite).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn postgres() {
                super::$test(super::Backend::Postgres).await;
            }
        })+
    };
}

both!(
    zip_upload_runs_prepare_pairs_finalize_and_serves_poses_trajectory_metrics,
    bad_uploads_are_4xx_naming_the_field_and_store_nothing,
    corrupt_videos_fail_their_job_with_the_reason_and_the_worker_serves_on,
    idempotency_key_answers_the_first_clip_and_job,
    cancel_then_retry_resumes_the_job,
    a_panicking_task_fails_its_job_and_the_thread_serves_on,
    real_pipeline_job_succeeds_with_every_pair_served,
    a_fleet_cannot_see_list_cancel_or_fetch_another_fleets_jobs,
    missing_unknown_and_revoked_keys_are_401_and_store_nothing,
    idempotency_key_reused_with_different_content_is_422,
    upload_size_and_frame_count_limits_name_the_limit,
    uploads_in_flight_per_key_are_capped_with_429,
    a_stalled_upload_times_out_with_408_and_leaves_no_file,
);

fn approx(a: &Value, b: f64, tol: f64) -> bool {
    a.as_f64().is_some_and(|a| (a - b).abs() <= tol)
}

// ---------------------------------------------------------------------------------------------
// Tests

async fn zip_upload_runs_prepare_pairs_finalize_and_serves_poses_trajectory_metrics(
    backend: Backend,
) {
    let Some(svc) = Svc::start(backend, Some(table_factory(None))).await else {
        return;
    };
    let meta = metadata(
        json!({"pairs": {"min_gap": 1, "max_gap": 2}, "vehicle_id": "car-7",
                               "captured_at": "2026-12-13T10:00:00Z"}),
    );
    let (status, headers, body) = svc
        .upload(
            &[
                ("metadata", None, meta),
                ("frames", Some("clip.zip"), frames_zip(FRAMES)),
                (
                    "ground_truth",
                    Some("poses.txt"),
                    poses_txt(FRAMES).into_bytes(),
                ),
            ],
            None,
        )
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{body}");
    let job = body["job_id"].as_str().expect("job id").to_string();
    assert_eq!(headers["location"], format!("/jobs/{job}").as_str());
    let final_job = svc.wait_final(&job).await;
    assert_eq!(final_job["status"], "succeeded", "{final_job}");
    // Gaps 1..=2 over 10 frames: 9 + 8 pairs.
    let planned = 17;
    assert_eq!(
        final_job["progress"],
        json!({"done": planned, "total": planned})
    );
    for stage in ["decode", "features", "matching"] {
        assert!(
            final_job["timings"][stage].as_f64().is_some(),
            "timings lack {stage}: {final_job}"
        );
    }

    let (status, poses) = svc.get(&format!("/jobs/{job}/poses")).await;
    assert_eq!(status, StatusCode::OK);
    let pairs = poses["pairs"].as_array().expect("pairs");
    assert_eq!(pairs.len(), planned as usize);
    for pair in pairs {
        let [i, j] = [0, 1].map(|k| pair["frames"][k].as_u64().expect("frame") as u32);
        if j == BLURRED_FRAME {
            assert_eq!(pair["status"], "failed");
            assert_eq!(pair["failure"], BLURRED_REASON);
            assert!(pair["pose"].is_null());
            continue;
        }
        assert_eq!(pair["status"], "ok", "{pair}");
        assert!(pair["prior"].is_null(), "no regressor yet");
        let truth = gt_j_from_i(i, j).with_unit_translation();
        let q = truth.quaternion_wxyz();
        let t = truth.translation;
        let pose = &pair["pose"];
        // Served values went through f64 JSON: equal to rounding.
        for (k, v) in q.iter().enumerate() {
            assert!(approx(&pose["rotation_wxyz"][k], *v, 1e-9), "{pair}");
        }
        for (k, v) in [t.x, t.y, t.z].iter().enumerate() {
            assert!(approx(&pose["translation"][k], *v, 1e-9), "{pair}");
        }
        let r = truth.rotation.matrix();
        for row in 0..3 {
            for col in 0..3 {
                assert!(
                    approx(&pose["rotation_matrix"][row][col], r[(row, col)], 1e-9),
                    "{pair}"
                );
            }
        }
    }
    // The chain reaches every frame but the blurred one; through unit consecutive steps it equals
    // the ground truth up to frame 6 (frame 8 is reached over a 2-frame gap, scaled to 1).
    let trajectory = poses["trajectory"].as_array().expect("trajectory");
    let frames: BTreeSet<u64> = trajectory
        .iter()
        .map(|p| p["frame"].as_u64().expect("frame"))
        .collect();
    let expected: BTreeSet<u64> = (0..FRAMES as u64)
        .filter(|k| *k != BLURRED_FRAME as u64)
        .collect();
    assert_eq!(frames, expected);
    for point in trajectory
        .iter()
        .filter(|p| p["frame"].as_u64() < Some(BLURRED_FRAME as u64))
    {
        let k = point["frame"].as_u64().expect("frame") as u32;
        let gt = gt_w_from_k(k).translation;
        for (c, v) in [gt.x, gt.y, gt.z].iter().enumerate() {
            // k chained compositions in f64.
            assert!(
                approx(&point["position"][c], *v, 1e-9),
                "frame {k}: {point}"
            );
        }
    }

    let (status, matches) = svc.get(&format!("/jobs/{job}/matches?pair=0")).await;
    assert_eq!(status, StatusCode::OK, "{matches}");
    assert_eq!(matches["frames"], json!([0, 1]));
    assert_eq!(matches["matches"], json!([[0, 0]]));
    assert_eq!(matches["inliers"], json!([true]));
    assert_eq!(matches["keypoints_i"][0][0], 0.0);
    let (status, _) = svc
        .get(&format!("/jobs/{job}/matches?pair={planned}"))
        .await;
    assert_eq!(status, StatusCode::NOT_FOUND);

    // Two pairs end on the blurred frame and count as infinite error; the others are exact, so
    // every AUC is the share of exact pairs.
    let (status, metrics) = svc.get(&format!("/jobs/{job}/metrics")).await;
    assert_eq!(status, StatusCode::OK, "{metrics}");
    assert_eq!(metrics["pairs"], planned);
    assert_eq!(metrics["failures"], 2);
    let share = (planned - 2) as f64 / planned as f64;
    for auc in ["auc5", "auc10", "auc20"] {
        // Errors of exact poses are ~1e-6 degrees (acos near 1); the AUC moves by error/threshold.
        assert!(approx(&metrics[auc], share, 1e-5), "{auc}: {metrics}");
    }
    assert_eq!(
        metrics["per_pair"].as_array().map(Vec::len),
        Some(planned as usize)
    );

    let clip = final_job["clip_id"].as_str().expect("clip id");
    let (status, clip_view) = svc.get(&format!("/clips/{clip}")).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(clip_view["frame_count"], FRAMES);
    assert_eq!(clip_view["vehicle_id"], "car-7");
    assert_eq!(clip_view["captured_at"], "2026-12-13T10:00:00.000Z");
    assert_eq!(clip_view["job_ids"], json!([job]));

    // A second (tar) clip, then the listing: filters and a cursor walk over both.
    let (status, _, second) = svc
        .upload(
            &[
                ("metadata", None, metadata(json!({}))),
                ("frames", None, frames_tar(4)),
            ],
            None,
        )
        .await;
    assert_eq!(status, StatusCode::ACCEPTED, "{second}");
    let second_job = second["job_id"].as_str().expect("job").to_string();
    assert_eq!(svc.wait_final(&second_job).await["status"], "succeeded");
    let (_, page) = svc.get("/jobs?vehicle_id=car-7").await;
    assert_eq!(page["jobs"].as_array().map(Vec::len), Some(1));
    let (_, first_page) = svc.get("/jobs?status=succeeded&limit=1").await;
    assert_eq!(
        first_page["jobs"][0]["id"],
        second_job.as_str(),
        "newest first"
    );
    let cursor = first_page["next_cursor"].as_str().expect("cursor");
    let (_, next) = svc
        .get(&format!("/jobs?status=succeeded&limit=1&cursor={cursor}"))
        .await;
    assert_eq!(next["jobs"][0]["id"], job.as_str());
    let (status, bad) = svc.get("/jobs?status=paused").await;
    assert_eq!(
        (status, bad["code"].as_str()),
        (StatusCode::BAD_REQUEST, Some("invalid_field"))
    );
    let (status, no_metrics) = svc.get(&format!("/jobs/{second_job}/metrics")).await;
    assert_eq!(
        status,
        StatusCode::NOT_FOUND,
        "no ground truth: {no_metrics}"
    );

    let (status, text) = svc.get("/metrics").await;
    assert_eq!(status, StatusCode::OK);
    let text = text.as_str().unwrap_or_default();
    assert!(
        text.contains("dashpose_jobs{status=\"succeeded\"} 2"),
        "{text}"
    );
    assert!(text.contains("route=\"/jobs/{id}/poses\""), "{text}");
    svc.stop().await;
}

async fn bad_uploads_are_4xx_naming_the_field_and_store_nothing(backend: Backend) {
    let Some(svc) = Svc::start(backend, None).await else {
        return;
    };
    let zip = frames_zip(3);
    let png = png_bytes(0);
    // A zip whose one entry declares ~4 GiB uncompressed: patch the size fields of the local
    // header (offset 22) and the central directory entry (offset 24).
    let mut huge = zip_of(&[("000000.png".to_string(), png.clone())]);
    let central = huge
        .windows(4)
        .position(|w| w == b"PK\x01\x02")
        .expect("central directory");
    huge[22..26].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    huge[central + 24..central + 28].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    let cases: Vec<(&str, Vec<Part<'_>>, StatusCode, &str)> = vec![
        (
            "no metadata",
            vec![("frames", None, zip.clone())],
            StatusCode::BAD_REQUEST,
            "metadata: required",
        ),
        (
            "no clip",
            vec![("metadata", None, metadata(json!({})))],
            StatusCode::BAD_REQUEST,
            "video or frames: required",
        ),
        (
            "missing intrinsics",
            vec![
                ("metadata", None, br#"{"vehicle_id":"v"}"#.to_vec()),
                ("frames", None, zip.clone()),
            ],
            StatusCode::BAD_REQUEST,
            "metadata.intrinsics: required",
        ),
        (
            "negative focal length",
            vec![
                (
                    "metadata",
                    None,
                    br#"{"intrinsics":{"fx":-80,"fy":80,"cx":48,"cy":32}}"#.to_vec(),
                ),
                ("frames", None, zip.clone()),
            ],
            StatusCode::BAD_REQUEST,
            "metadata.intrinsics.fx: must be a positive",
        ),
        (
            "pairs outside the frames",
            vec![
                (
                    "metadata",
                    None,
                    metadata(json!({"pairs": [[0, 1], [1, 5]]})),
                ),
                ("frames", None, zip.clone()),
            ],
            StatusCode::BAD_REQUEST,
            "metadata.pairs: pairs[1] = [1, 5] is outside",
        ),
        (
            "zip with ../",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("frames", None, zip_of(&[("../x.png".into(), png.clone())])),
            ],
            StatusCode::BAD_REQUEST,
            "frames: archive entry `../x.png` has an unsafe path",
        ),
        (
            "huge declared size",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("frames", None, huge),
            ],
            StatusCode::BAD_REQUEST,
            "frames: archive entry `000000.png` is 4294967280 bytes",
        ),
        (
            "non-image entry",
            vec![
                ("metadata", None, metadata(json!({}))),
                (
                    "frames",
                    None,
                    zip_of(&[
                        ("000000.png".into(), png.clone()),
                        ("notes.txt".into(), b"hi".to_vec()),
                    ]),
                ),
            ],
            StatusCode::BAD_REQUEST,
            "frames: archive entry `notes.txt` is not a PNG or JPEG",
        ),
        (
            "fps on frames",
            vec![
                ("metadata", None, metadata(json!({"sampling": {"fps": 5}}))),
                ("frames", None, zip.clone()),
            ],
            StatusCode::BAD_REQUEST,
            "metadata.sampling.fps",
        ),
        (
            "frames that are not an archive",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("frames", None, png.clone()),
            ],
            StatusCode::BAD_REQUEST,
            "frames: is neither a zip nor a tar",
        ),
        (
            "short ground truth",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("frames", None, zip.clone()),
                ("ground_truth", None, poses_txt(2).into_bytes()),
            ],
            StatusCode::BAD_REQUEST,
            "ground_truth: has 2 poses",
        ),
        (
            "malformed ground truth",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("frames", None, zip.clone()),
                ("ground_truth", None, b"1 2 3\n".to_vec()),
            ],
            StatusCode::BAD_REQUEST,
            "ground_truth:1: 3 fields",
        ),
        (
            "unknown part",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("frames", None, zip.clone()),
                ("extra", None, vec![1]),
            ],
            StatusCode::BAD_REQUEST,
            "part `extra`",
        ),
        (
            "video and frames",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("frames", None, zip.clone()),
                ("video", None, vec![1, 2]),
            ],
            StatusCode::BAD_REQUEST,
            "video: only one of video and frames",
        ),
        (
            "empty video",
            vec![
                ("metadata", None, metadata(json!({}))),
                ("video", None, Vec::new()),
            ],
            StatusCode::BAD_REQUEST,
            "video: is empty",
        ),
    ];
    for (what, parts, status, message) in cases {
        let (got, _, body) = svc.upload(&parts, None).await;
        assert_eq!(got, status, "{what}: {body}");
        assert!(body["code"].is_string(), "{what}: {body}");
        let text = body["message"].as_str().unwrap_or_default();
        assert!(
            text.starts_with(message),
            "{what}: `{text}` should start with `{message}`"
        );
    }
    // Not multipart at all.
    let (status, _, body) = svc
        .call(
            Request::post("/clips")
                .header("content-type", "application/json")
                .body(Body::from("{}"))
                .expect("req"),
        )
        .await;
    assert_eq!(
        (status, body["code"].as_str()),
        (
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            Some("unsupported_media_type")
        )
    );
    // Unknown ids and paths answer the same JSON error shape.
    let (status, body) = svc.get("/jobs/not-a-uuid").await;
    assert_eq!(
        (status, body["code"].as_str()),
        (StatusCode::BAD_REQUEST, Some("invalid_field"))
    );
    let (status, body) = svc.get(&format!("/jobs/{}", uuid::Uuid::now_v7())).await;
    assert_eq!(
        (status, body["code"].as_str()),
        (StatusCode::NOT_FOUND, Some("not_found"))
    );
    let (status, body) = svc.get("/nope").await;
    assert_eq!(
        (status, body["code"].as_str()),
        (StatusCode::NOT_FOUND, Some("not_found"))
    );
    // Nothing was stored: no clip directory, no job, no temp file.
    assert_eq!(svc.clip_dirs(), 0);
    let (_, page) = svc.get("/jobs").await;
    assert_eq!(page["jobs"], json!([]));
    let temps = std::fs::read_dir(svc.blobs.root().join("tmp"))
        .map(|d| d.count())
        .unwrap_or(0);
    assert_eq!(temps, 0, "no temp files left behind");
    svc.stop().await;
}

async fn corrupt_videos_fail_their_job_with_the_reason_and_the_worker_serves_on(backend: Backend) {
    if !ffmpeg_available() {
        return;
    }
    let Some(svc) = Svc::start(backend, Some(table_factory(None))).await else {
        return;
    };
    let dir = tempfile::tempdir().expect("dir");
    let mp4 = frames_mp4(FRAMES, dir.path());
    // MP4 keeps its index (moov) at the end: cut in half, it cannot be decoded at all.
    let truncated = mp4[..mp4.len() / 2].to_vec();
    let garbage = vec![0x5au8; 8192];
    let mut jobs = Vec::new();
    for (what, video) in [
        ("truncated", truncated),
        ("garbage", garbage),
        ("good", mp4),
    ] {
        let (status, _, body) = svc
            .upload(
                &[
                    ("metadata", None, metadata(json!({}))),
                    ("video", Some("c.mp4"), video),
                ],
                None,
            )
            .await;
        assert_eq!(status, StatusCode::ACCEPTED, "{what}: {body}");
        jobs.push((what, body["job_id"].as_str().expect("job").to_string()));
    }
    for (what, job) in &jobs {
        let view = svc.wait_final(job).await;
        if *what == "good" {
            assert_eq!(view["status"], "succeeded", "{view}");
            assert_eq!(view["progress"]["total"], FRAMES - 1);
            // The video's frames kept their order and index blocks through H.264: every pair but
            // the one into the blurred frame has a pose, and the chain stops before that frame.
            let (_, poses) = svc.get(&format!("/jobs/{job}/poses")).await;
            let ok = poses["pairs"]
                .as_array()
                .map(|p| p.iter().filter(|p| p["status"] == "ok").count());
            assert_eq!(ok, Some((FRAMES - 2) as usize), "{poses}");
            assert_eq!(
                poses["trajectory"].as_array().map(Vec::len),
                Some(BLURRED_FRAME as usize)
            );
        } else {
            assert_eq!(view["status"], "failed", "{what}: {view}");
            let error = view["error"].as_str().unwrap_or_default();
            assert!(
                error.contains("ffmpeg could not decode the video"),
                "{what}: {error}"
            );
            assert_eq!(view["stage"], "prepare");
        }
    }
    svc.stop().await;
}

async fn idempotency_key_answers_the_first_clip_and_job(backend: Backend) {
    let Some(svc) = Svc::start(backend, None).await else {
        return;
    };
    let parts = [
        ("metadata", None, metadata(json!({}))),
        ("frames", None, frames_zip(3)),
    ];
    let (s1, _, first) = svc.upload(&parts, Some("upload-42")).await;
    let (s2, h2, again) = svc.upload(&parts, Some("upload-42")).await;
    assert_eq!((s1, s2), (StatusCode::ACCEPTED, StatusCode::ACCEPTED));
    assert_eq!(
        first, again,
        "a retried upload answers the first clip and job"
    );
    assert_eq!(
        h2["location"],
        format!("/jobs/{}", first["job_id"].as_str().expect("job")).as_str()
    );
    assert_eq!(svc.clip_dirs(), 1, "the retry stored no second copy");
    let (_, _, other) = svc.upload(&parts, Some("upload-43")).await;
    assert_ne!(other["clip_id"], first["clip_id"]);
    let (_, page) = svc.get("/jobs").await;
    assert_eq!(page["jobs"].as_array().map(Vec::len), Some(2));
    let (status, _, body) = svc
        .call(
            Request::post("/clips")
                .header("idempotency-key", "")
                .body(Body::empty())
                .expect("req"),
        )
        .await;
    assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
    svc.stop().await;
}

async fn cancel_then_retry_resumes_the_job(backend: Backend) {
    let Some(mut svc) = Svc::start(backend, None).await else {
        return;
    };
    let (_, _, body) = svc
        .upload(
            &[
                ("metadata", None, metadata(json!({}))),
                ("frames", None, frames_zip(4)),
            ],
            None,
        )
        .await;
    let job = body["job_id"].as_str().expect("job").to_string();
    let (status, view) = svc.get(&format!("/jobs/{job}")).await;
    assert_eq!(
        (status, view["status"].as_str()),
        (StatusCode::OK, Some("queued"))
    );
    let (status, view) = svc.post(&format!("/jobs/{job}/cancel")).await;
    assert_eq!(
        (status, view["status"].as_str()),
        (StatusCode::OK, Some("canceled")),
        "{view}"
    );
    let (status, body) = svc.get(&format!("/jobs/{job}/metrics")).await;
    assert_eq!(status, StatusCode::NOT_FOUND, "{body}");
    let (status, view) = svc.post(&format!("/jobs/{job}/retry")).await;
    assert_eq!(
        (status, view["status"].as_str()),
        (StatusCode::ACCEPTED, Some("queued")),
        "{view}"
    );
    let (status, body) = svc.post(&format!("/jobs/{job}/retry")).await;
    assert_eq!(
        (status, body["code"].as_str()),
        (StatusCode::CONFLICT, Some("conflict")),
        "retry of a queued job"
    );
    svc.start_workers(table_factory(None), 1);
    assert_eq!(svc.wait_final(&job).await["status"], "succeeded");
    let (status, body) = svc.post(&format!("/jobs/{job}/cancel")).await;
    assert_eq!(
        status,
        StatusCode::CONFLICT,
        "cancel of a finished job: {body}"
    );
    svc.stop().await;
}

async fn a_panicking_task_fails_its_job_and_the_thread_serves_on(backend: Backend) {
    // One compute thread, so the job after the panic runs on the thread that panicked.
    let Some(mut svc) = Svc::start(backend, None).await else {
        return;
    };
    svc.start_workers(table_factory(Some(2)), 1);
    let (_, _, bad) = svc
        .upload(
            &[
                ("metadata", None, metadata(json!({}))),
                ("frames", None, frames_zip(4)),
            ],
            None,
        )
        .await;
    let bad = svc.wait_final(bad["job_id"].as_str().expect("job")).await;
    assert_eq!(bad["status"], "failed");
    let error = bad["error"].as_str().unwrap_or_default();
    assert!(
        error.contains("panicked") && error.contains("stand-in panics on frame 2"),
        "{error}"
    );
    // Frames 0 and 1 only: no panic.
    let (_, _, good) = svc
        .upload(
            &[
                ("metadata", None, metadata(json!({}))),
                ("frames", None, frames_zip(2)),
            ],
            None,
        )
        .await;
    assert_eq!(
        svc.wait_final(good["job_id"].as_str().expect("job")).await["status"],
        "succeeded"
    );
    svc.stop().await;
}

async fn real_pipeline_job_succeeds_with_every_pair_served(backend: Backend) {
    let Some(svc) = Svc::start(backend, Some(pipeline_factory(PipelineConfig::service()))).await
    else {
        return;
    };
    let (_, _, body) = svc
        .upload(
            &[
                ("metadata", None, metadata(json!({}))),
                ("frames", None, frames_zip(3)),
            ],
            None,
        )
        .await;
    let job = body["job_id"].as_str().expect("job").to_string();
    let view = svc.wait_final(&job).await;
    let (_, poses) = svc.get(&format!("/jobs/{job}/poses")).await;
    // SIFT has landed: the job succeeds and every planned pair is served, each with an
    // estimated pose, or its prior with the reason the estimator gave up (these tiny frames may
    // be too plain for some pairs), or, without a prior, the failure.
    assert_eq!(view["status"], "succeeded", "{view}");
    let pairs = poses["pairs"].as_array().expect("pairs");
    assert_eq!(pairs.len(), 2);
    for pair in pairs {
        let same_rotation = |a: &Value, b: &Value| {
            let q = |v: &Value| -> Vec<f64> {
                v["rotation_wxyz"].as_array().map_or(Vec::new(), |q| {
                    q.iter().filter_map(|x| x.as_f64()).collect()
                })
            };
            let (qa, qb) = (q(a), q(b));
            qa.len() == 4 && qa.iter().zip(&qb).all(|(x, y)| (x - y).abs() < 1e-9)
        };
        let answered_by_prior = pair["status"] == "prior"
            && pair["prior_fallback"].is_string()
            && same_rotation(&pair["pose"], &pair["prior"])
            && pair["low_confidence"] == true;
        assert!(
            pair["status"] == "ok" || answered_by_prior || pair["failure"].is_string(),
            "{pair}"
        );
        // The service always runs the motion prior: every pair carries one, a unit quaternion.
        let q = pair["prior"]["rotation_wxyz"].as_array().expect("prior");
        let norm: f64 = q.iter().map(|v| v.as_f64().unwrap().powi(2)).sum();
        assert!((norm - 1.0).abs() < 1e-6, "{pair}");
    }
    svc.stop().await;
}

// ---------------------------------------------------------------------------------------------
// A real listener

/// Minimal HTTP/1.1 client over a TCP stream (`Connection: close`, chunked bodies decoded).
fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, String)],
    body: &[u8],
) -> (u16, String) {
    let mut stream = std::net::TcpStream::connect(addr).expect("connect");
    stream
        .set_read_timeout(Some(JOB_DEADLINE))
        .expect("timeout");
    let mut request = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        request.push_str(&format!("{k}: {v}\r\n"));
    }
    request.push_str("\r\n");
    stream.write_all(request.as_bytes()).expect("write");
    stream.write_all(body).expect("write body");
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw).expect("read");
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("header end");
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .expect("status");
    let mut rest = &raw[split + 4..];
    let body = if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        let mut out = Vec::new();
        loop {
            let line_end = rest
                .windows(2)
                .position(|w| w == b"\r\n")
                .expect("chunk size");
            let size = usize::from_str_radix(String::from_utf8_lossy(&rest[..line_end]).trim(), 16)
                .expect("hex");
            if size == 0 {
                break;
            }
            out.extend_from_slice(&rest[line_end + 2..line_end + 2 + size]);
            rest = &rest[line_end + 4 + size..];
        }
        out
    } else {
        rest.to_vec()
    };
    (status, String::from_utf8_lossy(&body).into_owned())
}

/// `token` "" sends no key.
fn http_json(addr: SocketAddr, method: &str, path: &str, token: &str) -> (u16, Value) {
    let auth: Vec<(&str, String)> = if token.is_empty() {
        Vec::new()
    } else {
        vec![("Authorization", bearer(token))]
    };
    let (status, body) = http(addr, method, path, &auth, b"");
    (
        status,
        serde_json::from_str(&body).unwrap_or(Value::String(body)),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_listener_serves_an_upload_events_docs_and_shuts_down_on_request() {
    let svc = Svc::start(Backend::Sqlite, Some(table_factory(None)))
        .await
        .expect("sqlite");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(api::serve(listener, svc.state.clone(), async {
        let _ = stopped.await;
    }));
    let token = svc.token.clone();
    let result = tokio::task::spawn_blocking(move || {
        let (content_type, body) = multipart(&[
            (
                "metadata",
                None,
                metadata(json!({"sampling": {"every_nth": 2}})),
            ),
            ("frames", None, frames_zip(FRAMES)),
        ]);
        let (status, created) = http(
            addr,
            "POST",
            "/clips",
            &[
                ("Content-Type", content_type),
                ("Authorization", bearer(&token)),
            ],
            &body,
        );
        assert_eq!(status, 202, "{created}");
        let created: Value = serde_json::from_str(&created).expect("json");
        let job = created["job_id"].as_str().expect("job").to_string();
        // The event stream ends after the job is final: read it whole.
        let auth = [("Authorization", bearer(&token))];
        let (status, events) = http(addr, "GET", &format!("/jobs/{job}/events"), &auth, b"");
        assert_eq!(status, 200);
        assert!(events.contains("event: progress"), "{events}");
        assert!(
            events.trim_end().ends_with("data: {}") && events.contains("event: end"),
            "{events}"
        );
        assert!(events.contains("\"status\":\"succeeded\""), "{events}");
        // every_nth = 2 over 10 frames: 5 frames, 4 consecutive pairs.
        let (_, view) = http_json(addr, "GET", &format!("/jobs/{job}"), &token);
        assert_eq!(view["progress"], json!({"done": 4, "total": 4}), "{view}");
        let (_, poses) = http_json(addr, "GET", &format!("/jobs/{job}/poses"), &token);
        assert_eq!(poses["pairs"][1]["frames"], json!([1, 2]));
        assert_eq!(
            poses["pairs"][1]["status"], "ok",
            "sampled frame 2 = source 4: {poses}"
        );
        let (status, doc) = http_json(addr, "GET", "/openapi.json", "");
        assert_eq!(status, 200);
        assert_eq!(doc["openapi"], "3.1.0");
        let (status, docs) = http(addr, "GET", "/docs", &[], b"");
        assert!(
            status == 200 && docs.contains("/openapi.json") && !docs.contains("https://"),
            "docs must work offline"
        );
        let (status, ready) = http_json(addr, "GET", "/readyz", "");
        assert_eq!((status, ready["status"].as_str()), (200, Some("ready")));
        let (status, _) = http_json(addr, "DELETE", "/jobs", &token);
        assert_eq!(status, 405);
    })
    .await;
    let _ = stop.send(());
    let served = tokio::time::timeout(Duration::from_secs(10), server).await;
    svc.stop().await;
    if let Err(panic) = result {
        std::panic::resume_unwind(panic.into_panic());
    }
    assert!(
        matches!(served, Ok(Ok(Ok(())))),
        "the server stops when asked: {served:?}"
    );
}

// ---------------------------------------------------------------------------------------------
// The binary

/// `dashpose serve` on port 0 answers, then exits 0 on SIGTERM.
#[test]
fn serve_binary_exits_cleanly_on_sigterm() {
    let dir = tempfile::tempdir().expect("dir");
    let mut child = Command::new(env!("CARGO_BIN_EXE_dashpose"))
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--workers",
            "1",
            "--data-dir",
        ])
        .arg(dir.path())
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn dashpose serve");
    let addr = crate::support::listen_addr(&mut child);
    let (status, health) = http_json(addr, "GET", "/healthz", "");
    assert_eq!((status, health["status"].as_str()), (200, Some("ok")));
    let killed = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .expect("kill");
    assert!(killed.success());
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait") {
            break status;
        }
        assert!(
            Instant::now() < deadline,
            "serve did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "exit status {status}");
}

// ---------------------------------------------------------------------------------------------
// The committed OpenAPI document

fn committed_openapi_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json")
}

/// Fails when the handlers' annotations and `openapi/openapi.json` disagree.
#[test]
fn committed_openapi_document_matches_the_handlers() {
    let generated = api::openapi_json();
    let committed = std::fs::read_to_string(committed_openapi_path()).unwrap_or_default();
    assert!(
        generated == committed,
        "openapi/openapi.json is stale; regenerate it with `cargo run -- openapi --output openapi/openapi.json`"
    );
    let doc: Value = serde_json::from_str(&generated).expect("json");
    for path in [
        "/clips",
        "/jobs/{id}/poses",
        "/jobs/{id}/matches",
        "/jobs/{id}/metrics",
        "/jobs/{id}/events",
    ] {
        assert!(doc["paths"][path].is_object(), "{path} is documented");
    }
}

// ---------------------------------------------------------------------------------------------
// Real pipeline on a synthetic clip

/// A short synthetic drive (KITTI camera at a third of its resolution, no degradation) through
/// the real pipeline (SIFT + RANSAC) in the service: the served per-pair errors and AUC equal
/// those of the same pipeline run directly on the same frames and pairs (both are seeded, and
/// PNG is lossless, so the two runs see identical inputs).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn synthetic_clip_served_auc_equals_the_pipeline_run_directly() {
    use dashpose::pipeline::Pipeline;
    const SYNTH_FRAMES: usize = 6;
    let clip = SyntheticClip::new(SYNTH_FRAMES, 11);
    let (frames, k) = (&clip.frames, clip.intrinsics);
    let meta = json!({"intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
                      "pairs": {"min_gap": 1, "max_gap": 2}});

    let svc = Svc::start(
        Backend::Sqlite,
        Some(pipeline_factory(PipelineConfig::default())),
    )
    .await
    .expect("sqlite");
    let body = svc.upload_synthetic(&clip, &meta).await;
    let job = body["job_id"].as_str().expect("job").to_string();
    let view = svc.wait_final(&job).await;
    assert_eq!(view["status"], "succeeded", "{view}");
    let (status, metrics) = svc.get(&format!("/jobs/{job}/metrics")).await;
    assert_eq!(status, StatusCode::OK, "{metrics}");

    // The same pipeline, directly.
    let mut pipeline = Pipeline::new(PipelineConfig::default()).expect("pipeline");
    let features: Vec<_> = frames
        .iter()
        .map(|f| pipeline.extract(f).expect("features").0)
        .collect();
    let gt = &clip.poses;
    let pairs: Vec<(usize, usize)> = (0..SYNTH_FRAMES)
        .flat_map(|i| (1..=2).map(move |g| (i, i + g)))
        .filter(|&(_, j)| j < SYNTH_FRAMES)
        .collect();
    let mut errors = Vec::new();
    for (n, &(i, j)) in pairs.iter().enumerate() {
        let estimate = pipeline.estimate_pair(&features[i], &features[j], &k, &k);
        let truth = gt[j].inverse().compose(&gt[i]);
        let error = estimate.pose.map(|p| p.error_against(&truth).max_deg());
        errors.push(error.unwrap_or(f64::INFINITY));
        let served = &metrics["per_pair"][n];
        assert_eq!(served["frames"], json!([i, j]));
        match error {
            // Served poses went through a quaternion and JSON: equal to ~1e-9 degrees.
            Some(e) => assert!(
                approx(&served["error_deg"], e, 1e-6),
                "pair {i}-{j}: direct {e}, served {served}"
            ),
            None => assert!(
                served["error_deg"].is_null(),
                "pair {i}-{j} failed directly: {served}"
            ),
        }
    }
    let auc = dashpose::geometry::pose_auc(&errors, &[5.0, 10.0, 20.0]);
    for (name, value) in ["auc5", "auc10", "auc20"].iter().zip(auc) {
        assert!(
            approx(&metrics[*name], value, 1e-6),
            "{name}: direct {value}, served {metrics}"
        );
    }
    eprintln!("synthetic clip, SIFT + RANSAC via the service: {metrics}");
    svc.stop().await;
}

// ---------------------------------------------------------------------------------------------
// Hardening: tenancy, keys, idempotency, limits

impl Svc {
    /// `request` sent with `token` ("" sends no key at all).
    async fn call_as(
        &self,
        token: &str,
        request: axum::http::request::Builder,
        body: Body,
    ) -> (StatusCode, Value) {
        let value = if token.is_empty() {
            String::new()
        } else {
            bearer(token)
        };
        let request = request
            .header("authorization", value)
            .body(body)
            .expect("request");
        let (status, _, body) = self.call(request).await;
        (status, body)
    }

    async fn get_as(&self, token: &str, path: &str) -> (StatusCode, Value) {
        self.call_as(token, Request::get(path), Body::empty()).await
    }

    async fn upload_as(
        &self,
        token: &str,
        parts: &[Part<'_>],
        key: Option<&str>,
    ) -> (StatusCode, Value) {
        let (content_type, body) = multipart(parts);
        let mut request = Request::post("/clips").header("content-type", content_type);
        if let Some(key) = key {
            request = request.header("idempotency-key", key);
        }
        self.call_as(token, request, Body::from(body)).await
    }
}

fn zip_parts(frames: u32) -> Vec<Part<'static>> {
    vec![
        ("metadata", None, metadata(json!({}))),
        ("frames", None, frames_zip(frames)),
    ]
}

/// Guards: the `Caller` scope on every read and control route (fails if any handler reads or
/// changes a job without the caller's fleet in the statement).
async fn a_fleet_cannot_see_list_cancel_or_fetch_another_fleets_jobs(backend: Backend) {
    let Some(mut svc) = Svc::start(backend, None).await else {
        return;
    };
    let a = api_token(&svc.store, &Scope::Fleet("fleet-a".into())).await;
    let b = api_token(&svc.store, &Scope::Fleet("fleet-b".into())).await;
    let (s1, first) = svc
        .upload_as(&a, &zip_parts(FRAMES), Some("same-key"))
        .await;
    let (s2, second) = svc.upload_as(&a, &zip_parts(3), None).await;
    assert_eq!(
        (s1, s2),
        (StatusCode::ACCEPTED, StatusCode::ACCEPTED),
        "{first} {second}"
    );
    let (job, clip) = (
        first["job_id"].as_str().expect("job").to_string(),
        first["clip_id"].as_str().expect("clip").to_string(),
    );
    let other = second["job_id"].as_str().expect("job").to_string();
    // B cannot cancel A's queued job; A can cancel its own.
    let (status, body) = svc
        .call_as(
            &b,
            Request::post(format!("/jobs/{other}/cancel")),
            Body::empty(),
        )
        .await;
    assert_eq!(
        (status, body["code"].as_str()),
        (StatusCode::NOT_FOUND, Some("not_found")),
        "{body}"
    );
    let (_, view) = svc.get_as(&a, &format!("/jobs/{other}")).await;
    assert_eq!(view["status"], "queued", "B's cancel changed nothing");
    let (status, view) = svc
        .call_as(
            &a,
            Request::post(format!("/jobs/{other}/cancel")),
            Body::empty(),
        )
        .await;
    assert_eq!(
        (status, view["status"].as_str()),
        (StatusCode::OK, Some("canceled"))
    );
    let (status, _) = svc
        .call_as(
            &b,
            Request::post(format!("/jobs/{other}/retry")),
            Body::empty(),
        )
        .await;
    assert_eq!(status, StatusCode::NOT_FOUND);

    svc.start_workers(table_factory(None), 2);
    assert_eq!(svc.wait_final(&job).await["status"], "succeeded");
    let private = [
        format!("/jobs/{job}"),
        format!("/jobs/{job}/poses"),
        format!("/jobs/{job}/matches?pair=0"),
        format!("/jobs/{job}/metrics"),
        format!("/jobs/{job}/events"),
        format!("/clips/{clip}"),
    ];
    for path in &private {
        let (status, body) = svc.get_as(&b, path).await;
        assert_eq!(
            (status, body["code"].as_str()),
            (StatusCode::NOT_FOUND, Some("not_found")),
            "fleet B reads {path}: {body}"
        );
        // Exactly what an id that does not exist answers: nothing tells B the job exists.
        let unknown = path
            .replace(&job, &uuid::Uuid::now_v7().to_string())
            .replace(&clip, &uuid::Uuid::now_v7().to_string());
        let (status, _) = svc.get_as(&b, &unknown).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{unknown}");
    }
    for path in &private[..3] {
        let (status, body) = svc.get_as(&a, path).await;
        assert_eq!(status, StatusCode::OK, "fleet A reads {path}: {body}");
    }
    // A's reads filled the poses cache; B is still refused (the scope check comes first).
    let (status, _) = svc.get_as(&b, &private[1]).await;
    assert_eq!(status, StatusCode::NOT_FOUND, "cached poses stay scoped");
    let (_, again) = svc.get_as(&a, &private[1]).await;
    let (_, first_read) = svc.get_as(&svc.token, &private[1]).await;
    assert_eq!(again, first_read, "cached and fresh answers agree");
    let (_, page) = svc.get_as(&b, "/jobs").await;
    assert_eq!(page["jobs"], json!([]), "B lists nothing of A's");
    let (_, page) = svc.get_as(&a, "/jobs").await;
    assert_eq!(page["jobs"].as_array().map(Vec::len), Some(2));
    let (_, page) = svc.get_as(&svc.token, "/jobs").await;
    assert_eq!(
        page["jobs"].as_array().map(Vec::len),
        Some(2),
        "the back office sees all"
    );
    // Idempotency keys are per fleet: B's upload with A's key is B's own new clip.
    let (status, theirs) = svc
        .upload_as(&b, &zip_parts(FRAMES), Some("same-key"))
        .await;
    assert_eq!(status, StatusCode::ACCEPTED);
    assert_ne!(theirs["clip_id"], first["clip_id"]);
    svc.stop().await;
}

/// Guards: the `Caller` extractor on every private route and the revocation check.
async fn missing_unknown_and_revoked_keys_are_401_and_store_nothing(backend: Backend) {
    let Some(svc) = Svc::start(backend, None).await else {
        return;
    };
    let (key, token) = svc
        .store
        .create_api_key(&Scope::Fleet("fleet-a".into()), None)
        .await
        .expect("key");
    let (status, created) = svc.upload_as(&token, &zip_parts(3), None).await;
    assert_eq!(status, StatusCode::ACCEPTED, "{created}");
    let job = created["job_id"].as_str().expect("job").to_string();
    svc.store.revoke_api_key(key.id).await.expect("revoke");
    let routes = [
        ("GET", format!("/jobs/{job}")),
        ("GET", format!("/jobs/{job}/poses")),
        ("GET", format!("/jobs/{job}/matches?pair=0")),
        ("GET", format!("/jobs/{job}/metrics")),
        ("GET", format!("/jobs/{job}/events")),
        ("GET", "/jobs".to_string()),
        (
            "GET",
            format!("/clips/{}", created["clip_id"].as_str().expect("clip")),
        ),
        ("POST", format!("/jobs/{job}/cancel")),
        ("POST", format!("/jobs/{job}/retry")),
        ("POST", "/clips".to_string()),
    ];
    for (token, expected) in [
        ("", "missing API key"),
        ("dpk_0000", "unknown API key"),
        (token.as_str(), "has been revoked"),
    ] {
        for (method, path) in &routes {
            let request = Request::builder().method(*method).uri(path);
            let (status, body) = svc.call_as(token, request, Body::empty()).await;
            assert_eq!(
                (status, body["code"].as_str()),
                (StatusCode::UNAUTHORIZED, Some("unauthorized")),
                "{method} {path} with `{token}`: {body}"
            );
            let message = body["message"].as_str().unwrap_or_default();
            assert!(message.contains(expected), "{method} {path}: {message}");
        }
    }
    let (status, _) = svc.upload_as("", &zip_parts(3), None).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert_eq!(svc.clip_dirs(), 1, "a refused upload stores nothing");
    let (_, view) = svc.get(&format!("/jobs/{job}")).await;
    assert_eq!(view["status"], "queued", "no 401 request changed the job");
    // Operational routes stay open.
    for path in ["/healthz", "/readyz", "/openapi.json", "/docs", "/metrics"] {
        let (status, _) = svc.get_as("", path).await;
        assert_eq!(status, StatusCode::OK, "{path}");
    }
    svc.stop().await;
}

/// Guards: the request fingerprint compared under the same idempotency key.
async fn idempotency_key_reused_with_different_content_is_422(backend: Backend) {
    let Some(svc) = Svc::start(backend, None).await else {
        return;
    };
    let (status, _, first) = svc.upload(&zip_parts(3), Some("k-7")).await;
    assert_eq!(status, StatusCode::ACCEPTED);
    let (status, _, again) = svc.upload(&zip_parts(3), Some("k-7")).await;
    assert_eq!((status, &again), (StatusCode::ACCEPTED, &first));
    let changed: [Vec<Part<'static>>; 2] = [
        zip_parts(4),
        vec![
            ("metadata", None, metadata(json!({"vehicle_id": "car-9"}))),
            ("frames", None, frames_zip(3)),
        ],
    ];
    for parts in changed {
        let (status, _, body) = svc.upload(&parts, Some("k-7")).await;
        assert_eq!(
            (status, body["code"].as_str()),
            (
                StatusCode::UNPROCESSABLE_ENTITY,
                Some("idempotency_key_reused")
            ),
            "{body}"
        );
        let message = body["message"].as_str().unwrap_or_default();
        assert!(
            message.contains("k-7") && message.contains(first["clip_id"].as_str().unwrap_or("?")),
            "{message}"
        );
    }
    assert_eq!(
        svc.clip_dirs(),
        1,
        "refused retries keep none of their files"
    );
    svc.stop().await;
}

/// Guards: the body limit on `POST /clips` and the frame-count check at ingest.
async fn upload_size_and_frame_count_limits_name_the_limit(backend: Backend) {
    let Some(mut svc) = Svc::start(backend, None).await else {
        return;
    };
    svc.state.decode_limits.max_frames = 4;
    let (status, _, body) = svc.upload(&zip_parts(5), None).await;
    assert_eq!(
        (status, body["code"].as_str()),
        (StatusCode::BAD_REQUEST, Some("invalid_field")),
        "{body}"
    );
    assert_eq!(
        body["message"],
        "frames: 5 frames after sampling; the limit is 4"
    );
    let (status, _, body) = svc.upload(&zip_parts(4), None).await;
    assert_eq!(status, StatusCode::ACCEPTED, "at the limit is fine: {body}");
    svc.state.max_upload_bytes = 300;
    let (status, _, body) = svc.upload(&zip_parts(5), None).await;
    assert_eq!(
        (status, body["code"].as_str()),
        (StatusCode::PAYLOAD_TOO_LARGE, Some("payload_too_large")),
        "{body}"
    );
    assert_eq!(svc.clip_dirs(), 1);
    svc.stop().await;
}

/// A request body whose chunks the test hands over one by one; dropping the sender ends it.
fn streamed_body() -> (
    futures::channel::mpsc::Sender<Result<Vec<u8>, std::io::Error>>,
    Body,
) {
    let (tx, rx) = futures::channel::mpsc::channel(0);
    (tx, Body::from_stream(rx))
}

/// Guards: `UploadSlots` in `create_clip`.
async fn uploads_in_flight_per_key_are_capped_with_429(backend: Backend) {
    let Some(mut svc) = Svc::start(backend, None).await else {
        return;
    };
    svc.state = svc.state.clone().with_limits(api::limits::ApiLimits {
        max_uploads_per_key: 1,
        ..api::limits::ApiLimits::default()
    });
    let (content_type, body) = multipart(&zip_parts(3));
    let (mut tx, streamed) = streamed_body();
    let request = Request::post("/clips")
        .header("content-type", content_type)
        .header("authorization", bearer(&svc.token))
        .body(streamed)
        .expect("request");
    let router = api::router(svc.state.clone());
    let slow = tokio::spawn(router.oneshot(request));
    use futures::SinkExt;
    let half = body.len() / 2;
    tx.send(Ok(body[..10].to_vec())).await.expect("chunk");
    // With a zero-buffer channel this returns once the handler has taken the first chunk, i.e.
    // after it took its upload slot.
    tx.send(Ok(body[10..half].to_vec())).await.expect("chunk");
    let (status, _, refused) = svc.upload(&zip_parts(3), None).await;
    assert_eq!(
        (status, refused["code"].as_str()),
        (StatusCode::TOO_MANY_REQUESTS, Some("too_many_requests")),
        "{refused}"
    );
    assert!(refused["message"]
        .as_str()
        .unwrap_or_default()
        .contains("1 uploads in flight"));
    let other = api_token(&svc.store, &Scope::Fleet("fleet-b".into())).await;
    let (status, body_b) = svc.upload_as(&other, &zip_parts(3), None).await;
    assert_eq!(
        status,
        StatusCode::ACCEPTED,
        "another key is not limited: {body_b}"
    );
    tx.send(Ok(body[half..].to_vec())).await.expect("chunk");
    drop(tx);
    let finished = slow.await.expect("join").expect("router");
    assert_eq!(finished.status(), StatusCode::ACCEPTED);
    let (status, _, again) = svc.upload(&zip_parts(3), None).await;
    assert_eq!(status, StatusCode::ACCEPTED, "the slot came back: {again}");
    svc.stop().await;
}

/// Guards: the upload timeout layer on `POST /clips` (and the temp-file guard behind it).
async fn a_stalled_upload_times_out_with_408_and_leaves_no_file(backend: Backend) {
    let Some(mut svc) = Svc::start(backend, None).await else {
        return;
    };
    svc.state = svc.state.clone().with_limits(api::limits::ApiLimits {
        upload_timeout: Duration::from_millis(300),
        ..api::limits::ApiLimits::default()
    });
    let (content_type, body) = multipart(&zip_parts(3));
    let (mut tx, streamed) = streamed_body();
    // Queued without waiting for the receiver (a zero-buffer send would wait for the handler).
    tx.try_send(Ok(body[..body.len() / 2].to_vec()))
        .expect("chunk");
    let request = Request::post("/clips")
        .header("content-type", content_type)
        .body(streamed)
        .expect("request");
    let started = Instant::now();
    let (status, _, answer) = svc.call(request).await;
    assert_eq!(
        (status, answer["code"].as_str()),
        (StatusCode::REQUEST_TIMEOUT, Some("request_timeout")),
        "{answer}"
    );
    assert!(started.elapsed() < Duration::from_secs(10));
    drop(tx);
    assert_eq!(svc.clip_dirs(), 0);
    let temps = std::fs::read_dir(svc.blobs.root().join("tmp"))
        .map(|d| d.count())
        .unwrap_or(0);
    assert_eq!(temps, 0, "the half-received temp file was deleted");
    svc.stop().await;
}

/// `dashpose keys`: a token printed once on stdout, found by its digest; `--if-none` creates
/// nothing when an active key of the scope exists (how `scripts/run.sh` bootstraps); `revoke`.
#[test]
fn keys_command_creates_lists_revokes_and_bootstraps_once() {
    let dir = tempfile::tempdir().expect("dir");
    let keys = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_dashpose"))
            .arg("keys")
            .args(args)
            .arg("--data-dir")
            .arg(dir.path())
            .env("NO_COLOR", "1")
            .output()
            .expect("run dashpose keys");
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).expect("utf8")
    };
    let first = keys(&["create", "--back-office", "--if-none"]);
    assert!(
        first.trim().starts_with("dpk_") && first.lines().count() == 1,
        "{first}"
    );
    assert_eq!(
        keys(&["create", "--back-office", "--if-none"]),
        "",
        "bootstrap runs once"
    );
    let fleet = keys(&["create", "--fleet", "depot-7", "--label", "depot"]);
    assert_ne!(fleet, first);
    let list = keys(&["list"]);
    assert!(
        list.contains("fleet depot-7\tdepot") && list.contains("back office"),
        "{list}"
    );
    assert!(!list.contains(first.trim()), "tokens are never listed");
    let id = list
        .lines()
        .find(|l| l.contains("depot-7"))
        .and_then(|l| l.split('\t').next())
        .expect("id")
        .to_string();
    keys(&["revoke", &id]);
    let revoked = keys(&["list"]);
    let line = revoked.lines().find(|l| l.starts_with(&id)).expect("line");
    assert!(!line.ends_with("\t-"), "revocation time listed: {line}");
    let bad = Command::new(env!("CARGO_BIN_EXE_dashpose"))
        .args(["keys", "create", "--fleet", "no spaces", "--data-dir"])
        .arg(dir.path())
        .output()
        .expect("run");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--fleet `no spaces`"));
}

// ---------------------------------------------------------------------------------------------
// Per-job pipeline choice (`metadata.features`, `metadata.estimator`)

both!(
    each_job_runs_the_pipeline_it_chose,
    a_job_whose_pipeline_cannot_load_fails_naming_it_and_the_worker_serves_on,
    bad_pipeline_choices_are_400_naming_the_field_and_store_nothing,
);

/// Frames of the synthetic clip the per-job choices run on, and its pair gaps.
const CHOICE_FRAMES: usize = 6;
const CHOICE_MAX_GAP: usize = 2;

fn choice_of(features: &str, estimator: &str) -> dashpose::domain::spec::PipelineChoice {
    dashpose::domain::spec::PipelineChoice {
        features: features.parse().expect("features"),
        estimator: estimator.parse().expect("estimator"),
    }
}

/// Per-pair errors (degrees; `None` = no pose) of `config` run directly on `clip`'s frames, pairs
/// `i, i + 1..=max_gap` in the service's plan order. Features go through their blob form as in
/// the service (it stores the prior's dense map as f16, which moves the prior slightly, enough to
/// change a guided re-match now and then).
fn direct_errors(config: PipelineConfig, clip: &SyntheticClip, max_gap: usize) -> Vec<Option<f64>> {
    let mut pipeline = dashpose::pipeline::Pipeline::new(config).expect("pipeline");
    let features: Vec<_> = clip
        .frames
        .iter()
        .map(|f| {
            let stored = pipeline.extract(f).expect("features").0.to_bytes();
            Features::from_bytes(&stored).expect("blob round trip")
        })
        .collect();
    let (n, k) = (clip.frames.len(), clip.intrinsics);
    (0..n)
        .flat_map(|i| (1..=max_gap).map(move |g| (i, i + g)))
        .filter(|&(_, j)| j < n)
        .map(|(i, j)| {
            let truth = clip.poses[j].inverse().compose(&clip.poses[i]);
            let estimate = pipeline.estimate_pair(&features[i], &features[j], &k, &k);
            estimate.pose.map(|p| p.error_against(&truth).max_deg())
        })
        .collect()
}

/// Served per-pair errors equal to `direct` (both seeded, PNG lossless: identical inputs; served
/// poses went through a quaternion and JSON, so equal to ~1e-9 degrees).
fn served_equals(served: &Value, direct: &[Option<f64>]) -> bool {
    let per_pair = served["per_pair"].as_array().expect("per_pair");
    per_pair.len() == direct.len()
        && per_pair.iter().zip(direct).all(|(s, d)| match d {
            Some(e) => approx(&s["error_deg"], *e, 1e-6),
            None => s["error_deg"].is_null(),
        })
}

async fn each_job_runs_the_pipeline_it_chose(backend: Backend) {
    use dashpose::worker::compute::job_pipeline_factory;
    let Some(svc) = Svc::start(backend, Some(job_pipeline_factory())).await else {
        return;
    };
    let clip = SyntheticClip::new(CHOICE_FRAMES, 11);
    let k = clip.intrinsics;
    let mut jobs = Vec::new();
    for (features, estimator) in [("sift", "full"), ("learned", "guided")] {
        let meta = json!({"intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
                          "pairs": {"min_gap": 1, "max_gap": CHOICE_MAX_GAP},
                          "features": features, "estimator": estimator});
        jobs.push((
            features,
            estimator,
            svc.upload_synthetic(&clip, &meta).await,
        ));
    }
    let direct: Vec<_> = jobs
        .iter()
        .map(|(features, estimator, _)| {
            let config = PipelineConfig::for_job(choice_of(features, estimator));
            direct_errors(config, &clip, CHOICE_MAX_GAP)
        })
        .collect();
    for (n, (features, estimator, created)) in jobs.into_iter().enumerate() {
        let job = created["job_id"].as_str().expect("job");
        let view = svc.wait_final(job).await;
        assert_eq!(
            view["status"], "succeeded",
            "{features}+{estimator}: {view}"
        );
        let (_, clip_view) = svc
            .get(&format!(
                "/clips/{}",
                created["clip_id"].as_str().expect("clip")
            ))
            .await;
        assert_eq!(clip_view["spec"]["features"], features, "{clip_view}");
        assert_eq!(clip_view["spec"]["estimator"], estimator, "{clip_view}");
        let (_, poses) = svc.get(&format!("/jobs/{job}/poses")).await;
        let pairs = poses["pairs"].as_array().expect("pairs");
        assert!(!pairs.is_empty());
        for pair in pairs {
            assert_eq!(
                pair["pipeline"],
                format!("{features}+{estimator}"),
                "{pair}"
            );
        }
        // Only the guided estimator re-matches in the prior's epipolar band.
        let rematched = view["timings"].get("guided_matching").is_some();
        assert_eq!(rematched, estimator == "guided", "{}", view["timings"]);
        let (_, metrics) = svc.get(&format!("/jobs/{job}/metrics")).await;
        let (chosen, other) = (&direct[n], &direct[1 - n]);
        assert!(
            served_equals(&metrics, chosen),
            "{features}+{estimator}: served {metrics}, direct {chosen:?}"
        );
        // The two choices differ on these frames, so the equality above is not one pipeline's
        // answer passing for both.
        assert!(
            !served_equals(&metrics, other),
            "{features}+{estimator} served what the other job's pipeline computes: {other:?}"
        );
        eprintln!(
            "{features}+{estimator} via the service: AUC@5 {} AUC@10 {} AUC@20 {}",
            metrics["auc5"], metrics["auc10"], metrics["auc20"]
        );
    }
    svc.stop().await;
}

async fn a_job_whose_pipeline_cannot_load_fails_naming_it_and_the_worker_serves_on(
    backend: Backend,
) {
    use dashpose::domain::spec::FeatureStage;
    const REASON: &str = "stand-in: the extractor model is missing";
    let factory: ComputeFactory = Arc::new(|choice| match choice.features {
        FeatureStage::Learned => Err(PipelineError::Extraction(REASON.into())),
        FeatureStage::Sift => Ok(Box::new(TableCompute { panic_on: None }) as Box<dyn Compute>),
    });
    let Some(svc) = Svc::start(backend, Some(factory)).await else {
        return;
    };
    let svc_ref = &svc;
    let upload = |features: &'static str| async move {
        let parts = [
            ("metadata", None, metadata(json!({"features": features}))),
            ("frames", None, frames_zip(FRAMES)),
        ];
        let (status, _, body) = svc_ref.upload(&parts, None).await;
        assert_eq!(status, StatusCode::ACCEPTED, "{body}");
        body["job_id"].as_str().expect("job").to_string()
    };
    let broken = upload("learned").await;
    let view = svc.wait_final(&broken).await;
    assert_eq!(view["status"], "failed", "{view}");
    let error = view["error"].as_str().unwrap_or_default();
    assert!(
        error.contains("learned+guided") && error.contains(REASON),
        "the error names the pipeline and why it could not load: {view}"
    );
    let fine = upload("sift").await;
    assert_eq!(svc.wait_final(&fine).await["status"], "succeeded");
    svc.stop().await;
}

async fn bad_pipeline_choices_are_400_naming_the_field_and_store_nothing(backend: Backend) {
    let Some(svc) = Svc::start(backend, None).await else {
        return;
    };
    let cases = [
        (
            json!({"estimator": "x"}),
            "metadata.estimator: unknown `x`; expected guided or full",
        ),
        (
            json!({"features": "orb"}),
            "metadata.features: unknown `orb`; expected sift or learned",
        ),
        (
            json!({"features": "learned", "estimator": "full"}),
            "metadata.estimator: `full` needs features `sift`",
        ),
    ];
    for (extra, expected) in &cases {
        let (status, _, body) = svc
            .upload(
                &[
                    ("metadata", None, metadata(extra.clone())),
                    ("frames", None, frames_zip(3)),
                ],
                None,
            )
            .await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
        let message = body["message"].as_str().unwrap_or_default();
        assert!(message.starts_with(expected), "{extra}: {body}");
        // The resumable upload validates its metadata with the same validator.
        let meta: Value = serde_json::from_slice(&metadata(extra.clone())).expect("json");
        let create =
            json!({"size": 10, "sha256": "0".repeat(64), "part": "frames", "metadata": meta});
        let request = Request::post("/uploads")
            .header("content-type", "application/json")
            .body(Body::from(create.to_string()))
            .expect("request");
        let (status, _, body) = svc.call(request).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{body}");
        let message = body["message"].as_str().unwrap_or_default();
        assert!(message.starts_with(expected), "/uploads {extra}: {body}");
    }
    assert_eq!(svc.clip_dirs(), 0);
    svc.stop().await;
}
