//! The crash suite: real `dashpose worker` and `dashpose serve` processes (the binary under test)
//! killed at 20+ deterministic points across prepare, pairs and finalize — each process is told
//! where to die with `DASHPOSE_CRASH_AT=NAME:N` (`src/failpoint.rs`), which aborts it with no
//! cleanup at all, exactly what `kill -9` leaves — plus `kill -9` of the server in the middle of
//! an upload. After restarts every job must have succeeded with each pair result stored exactly
//! once, and no blob may be orphaned (temp files, clip directories without a clip row, decode
//! scratch). On SQLite always and on Postgres when `DASHPOSE_TEST_POSTGRES_URL` is set.
//!
//! Kept small for CI: 16 clips of 10 noise frames at 64x48 (SIFT + RANSAC on them is milliseconds),
//! leases of 3 s so a dead worker's task comes back quickly.

use std::collections::BTreeSet;
use std::io::Write;
use std::os::unix::process::ExitStatusExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use serde_json::json;

use dashpose::api::metadata::validate_metadata;
use dashpose::blobs::{BlobKey, Blobs};
use dashpose::domain::spec::{ClipSource, CLIP_FILE};
use dashpose::domain::{ClipId, JobId, JobStatus, Scope, TaskKind, TaskState};
use dashpose::store::{JobFilter, NewClip, Store, StoreOptions};

use crate::support::{api_token, bearer, listen_addr, postgres_schema_url};

const CLIPS: usize = 16;
const FRAMES: u32 = 10;
/// Pair gaps 1..=3 over 10 frames: 9 + 8 + 7 pairs, two pair tasks of at most 16.
const PAIRS_PER_CLIP: usize = 24;
const FRAME_W: u32 = 64;
const FRAME_H: u32 = 48;
/// Crashes spend attempts; these jobs get plenty so that only a real bug can fail one.
const MAX_ATTEMPTS: u32 = 100;
const LEASE_SECS: &str = "3";
/// Longest a crash worker may take to reach its point before it is killed anyway.
const POINT_DEADLINE: Duration = Duration::from_secs(30);
/// Longest the clean workers may take to finish everything after the crashes.
const FINISH_DEADLINE: Duration = Duration::from_secs(180);
/// How many of the points must actually have been reached (each aborted its process).
const MIN_POINTS_REACHED: usize = 20;

/// Where each crash worker dies, in the order they run: through prepare, pairs and finalize,
/// and in the middle of writing a blob.
const CRASH_POINTS: &[&str] = &[
    "prepare:claimed:1",
    "prepare:frame:1",
    "prepare:frame:2",
    "prepare:frame:5",
    "prepare:frame:9",
    "blob:temp_written:1",
    "blob:temp_written:3",
    "prepare:computed:1",
    "prepare:committed:1",
    "prepare:claimed:2",
    "pairs:claimed:1",
    "pairs:pair:1",
    "pairs:pair:2",
    "pairs:pair:8",
    "pairs:pair:15",
    "pairs:computed:1",
    "pairs:committed:1",
    "pairs:claimed:2",
    "pairs:committed:2",
    "finalize:claimed:1",
    "finalize:computed:1",
    "finalize:committed:1",
    "finalize:claimed:2",
    "finalize:computed:2",
    "finalize:committed:2",
    "pairs:pair:3",
];

fn metadata() -> Vec<u8> {
    serde_json::to_vec(&json!({
        "intrinsics": {"hfov_deg": 60.0},
        "pairs": {"min_gap": 1, "max_gap": 3},
    }))
    .expect("json")
}

/// A zip of seeded noise frames (textured enough for SIFT to find keypoints).
fn noise_zip(seed: u64) -> Vec<u8> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    for k in 0..FRAMES {
        let img = image::GrayImage::from_fn(FRAME_W, FRAME_H, |_, _| image::Luma([rng.gen()]));
        let mut png = std::io::Cursor::new(Vec::new());
        img.write_to(&mut png, image::ImageFormat::Png)
            .expect("png");
        zip.start_file(
            format!("{k:06}.png"),
            zip::write::SimpleFileOptions::default(),
        )
        .expect("entry");
        zip.write_all(&png.into_inner()).expect("write");
    }
    zip.finish().expect("zip").into_inner()
}

struct World {
    url: String,
    data: std::path::PathBuf,
    store: Store,
    blobs: Blobs,
    _dir: tempfile::TempDir,
}

async fn world(postgres: bool) -> Option<World> {
    let dir = tempfile::tempdir().expect("dir");
    let url = if postgres {
        postgres_schema_url("crash").await?
    } else {
        format!(
            "sqlite://{}?mode=rwc",
            dir.path().join("dashpose.db").display()
        )
    };
    let store = Store::connect(&url, StoreOptions::default())
        .await
        .expect("connect");
    store.migrate().await.expect("migrate");
    let data = dir.path().join("data");
    let blobs = Blobs::open(&data).expect("blobs");
    Some(World {
        url,
        data,
        store,
        blobs,
        _dir: dir,
    })
}

/// Stores one clip and its job the way the API does (files first, then one transaction).
async fn create_clip(world: &World, seed: u64) -> JobId {
    let valid = validate_metadata(&metadata(), ClipSource::Zip).expect("metadata");
    let id = ClipId::new();
    world
        .blobs
        .put_sync(&BlobKey::clip_file(id, CLIP_FILE), &noise_zip(seed))
        .expect("clip file");
    let clip = NewClip {
        id,
        fleet: Some("fleet-crash".into()),
        vehicle_id: None,
        captured_at: None,
        metadata: serde_json::to_value(&valid.spec).expect("spec"),
        blob_path: BlobKey::clip_dir(id).to_string(),
        frame_count: Some(FRAMES),
        idempotency_key: None,
        request_sha256: None,
    };
    let created = world
        .store
        .create_clip_job(&clip, json!({}), MAX_ATTEMPTS)
        .await
        .expect("create");
    created.job.id
}

fn dashpose(world: &World, command: &str, crash_at: Option<&str>) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_dashpose"));
    cmd.arg(command)
        .arg("--data-dir")
        .arg(&world.data)
        .args(["--database-url", &world.url])
        .args(["--lease-secs", LEASE_SECS, "--orphan-min-age-secs", "0"])
        .env("RUST_LOG", "warn")
        .env("NO_COLOR", "1")
        .env_remove(dashpose::failpoint::CRASH_ENV)
        .stdin(Stdio::null())
        .stdout(Stdio::null());
    if let Some(point) = crash_at {
        cmd.env(dashpose::failpoint::CRASH_ENV, point);
    }
    cmd
}

async fn all_final(store: &Store) -> bool {
    let jobs = store
        .list_jobs(&Scope::BackOffice, &JobFilter::default())
        .await
        .expect("jobs");
    jobs.iter().all(|j| j.status.is_final())
}

fn kill9(child: &mut Child) {
    let _ = child.kill();
    let _ = child.wait();
}

/// Runs one crash worker until it aborts at its point (`true`), or is killed because the point
/// was not reached in time or nothing is left to do (`false`).
async fn run_to_crash(world: &World, point: &str) -> bool {
    let mut child = dashpose(world, "worker", Some(point))
        .args(["--workers", "1"])
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn worker");
    let started = Instant::now();
    let mut last_check = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("wait") {
            return status.signal() == Some(libc_sigabrt());
        }
        if started.elapsed() > POINT_DEADLINE
            || (last_check.elapsed() > Duration::from_secs(1) && {
                last_check = Instant::now();
                all_final(&world.store).await
            })
        {
            kill9(&mut child);
            return false;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// SIGABRT, what `std::process::abort` ends a process with.
fn libc_sigabrt() -> i32 {
    6
}

/// Files and directories under `dir`, relative names (empty when it does not exist).
fn names(dir: &Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default()
}

/// Every job succeeded with each pair once; every blob belongs to a row; nothing half-written.
async fn assert_consistent(world: &World, jobs: &[JobId]) {
    let bo = Scope::BackOffice;
    let mut clip_ids = BTreeSet::new();
    for &job_id in jobs {
        let job = world
            .store
            .get_job(&bo, job_id)
            .await
            .expect("get")
            .expect("job");
        assert_eq!(job.status, JobStatus::Succeeded, "{job:?}");
        clip_ids.insert(job.clip_id.to_string());
        let pairs = world.store.pair_results(&bo, job_id).await.expect("pairs");
        let indices: Vec<u32> = pairs.iter().map(|p| p.pair_index).collect();
        assert_eq!(
            indices,
            (0..PAIRS_PER_CLIP as u32).collect::<Vec<_>>(),
            "each pair of job {job_id} exactly once"
        );
        assert_eq!(
            (job.progress.done, job.progress.total),
            (PAIRS_PER_CLIP as u64, PAIRS_PER_CLIP as u64),
            "progress counts each pair once"
        );
        let tasks = world.store.list_tasks(&bo, job_id).await.expect("tasks");
        assert!(
            tasks.iter().all(|t| t.state == TaskState::Done),
            "{tasks:?}"
        );
        let count = |kind| tasks.iter().filter(|t| t.kind == kind).count();
        assert_eq!(
            (
                count(TaskKind::Prepare),
                count(TaskKind::Pairs),
                count(TaskKind::Finalize)
            ),
            (1, 2, 1),
            "no task was enqueued twice"
        );
        let job_dir = world.blobs.path(&BlobKey::job_dir(job_id));
        assert_eq!(
            names(&job_dir),
            BTreeSet::from(["features".to_string()]),
            "no decode scratch left in {}",
            job_dir.display()
        );
        assert_eq!(names(&job_dir.join("features")).len(), FRAMES as usize);
    }
    assert_eq!(
        names(&world.data.join("tmp")),
        BTreeSet::new(),
        "no temp file left"
    );
    assert_eq!(
        names(&world.data.join("clips")),
        clip_ids,
        "no clip directory without a row"
    );
    let job_dirs: BTreeSet<String> = jobs.iter().map(|j| j.to_string()).collect();
    assert_eq!(names(&world.data.join("jobs")), job_dirs);
}

async fn workers_killed_at_every_stage_still_finish_every_job_once(postgres: bool) {
    let Some(world) = world(postgres).await else {
        return;
    };
    let mut jobs = Vec::new();
    for seed in 0..CLIPS as u64 {
        jobs.push(create_clip(&world, seed).await);
    }
    let (mut reached, mut missed) = (Vec::new(), Vec::new());
    for point in CRASH_POINTS {
        if run_to_crash(&world, point).await {
            reached.push(*point);
        } else {
            missed.push(*point);
        }
    }
    assert!(
        reached.len() >= MIN_POINTS_REACHED,
        "only {} of {} crash points were reached; missed {missed:?}",
        reached.len(),
        CRASH_POINTS.len()
    );
    eprintln!(
        "crash points reached: {} of {}",
        reached.len(),
        CRASH_POINTS.len()
    );
    // Restart: one clean worker process (two compute threads) finishes what the dead left.
    let mut clean = dashpose(&world, "worker", None)
        .args(["--workers", "2"])
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn worker");
    let started = Instant::now();
    while !all_final(&world.store).await {
        if started.elapsed() > FINISH_DEADLINE {
            kill9(&mut clean);
            panic!("jobs not final {FINISH_DEADLINE:?} after the restart");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let _ = Command::new("kill")
        .args(["-TERM", &clean.id().to_string()])
        .status();
    let status = clean.wait().expect("wait");
    assert!(
        status.success(),
        "the clean worker stops on SIGTERM: {status}"
    );
    assert_consistent(&world, &jobs).await;
}

/// A multipart upload body of one noise clip and the metadata.
fn upload_body() -> (String, Vec<u8>) {
    let boundary = "dashpose-crash-boundary";
    let mut body = Vec::new();
    for (name, data) in [("metadata", metadata()), ("frames", noise_zip(99))] {
        body.extend_from_slice(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; \
                 filename=\"{name}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(&data);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// Sends the request head and the first `send` bytes of `body` (all of it when `None`) and
/// returns the open stream.
fn start_upload(
    addr: std::net::SocketAddr,
    token: &str,
    send: Option<usize>,
) -> std::net::TcpStream {
    let (content_type, body) = upload_body();
    let mut stream = std::net::TcpStream::connect(addr).expect("connect");
    let head = format!(
        "POST /clips HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: \
         {content_type}\r\nAuthorization: {}\r\nContent-Length: {}\r\n\r\n",
        bearer(token),
        body.len()
    );
    stream.write_all(head.as_bytes()).expect("head");
    let n = send.unwrap_or(body.len()).min(body.len());
    stream.write_all(&body[..n]).expect("body");
    stream.flush().expect("flush");
    stream
}

fn spawn_serve(
    world: &World,
    crash_at: Option<&str>,
    workers: &str,
) -> (Child, std::net::SocketAddr) {
    let mut child = dashpose(world, "serve", crash_at)
        .args(["--listen", "127.0.0.1:0", "--workers", workers])
        .env("RUST_LOG", "info")
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn serve");
    let addr = listen_addr(&mut child);
    (child, addr)
}

async fn wait_until(what: &str, mut done: impl FnMut() -> bool) {
    let started = Instant::now();
    while !done() {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn server_killed_mid_upload_leaves_nothing_and_serves_after_restart(postgres: bool) {
    let Some(world) = world(postgres).await else {
        return;
    };
    let token = api_token(&world.store, &Scope::Fleet("fleet-crash".into())).await;
    const ALL: JobFilter = JobFilter {
        status: None,
        vehicle_id: None,
        before: None,
        limit: 50,
    };
    let clips = || world.store.list_jobs(&Scope::BackOffice, &ALL);

    // 1. kill -9 while the body streams in: a temp file is left behind.
    let (mut server, addr) = spawn_serve(&world, None, "0");
    let (_, body) = upload_body();
    let _stream = start_upload(addr, &token, Some(body.len() / 2));
    let tmp = world.data.join("tmp");
    wait_until("the upload's temp file", || !names(&tmp).is_empty()).await;
    kill9(&mut server);

    // 2. A server that dies after the files were renamed into place, before the commit.
    let (mut server, addr) = spawn_serve(&world, Some("upload:persisted:1"), "0");
    assert!(
        names(&tmp).is_empty(),
        "the restart swept the dead upload's temp file"
    );
    let _stream = start_upload(addr, &token, None);
    let status = server.wait().expect("wait");
    assert_eq!(
        status.signal(),
        Some(libc_sigabrt()),
        "died at the crash point"
    );
    assert_eq!(
        names(&world.data.join("clips")).len(),
        1,
        "files in place, no row"
    );
    assert!(clips().await.expect("jobs").is_empty());

    // 3. A clean restart sweeps the orphaned clip directory and serves uploads end to end.
    let (mut server, addr) = spawn_serve(&world, None, "1");
    assert!(
        names(&world.data.join("clips")).is_empty(),
        "the orphaned clip dir was swept"
    );
    let response = tokio::task::spawn_blocking(move || {
        use std::io::Read;
        let mut stream = start_upload(addr, &token, None);
        let mut text = String::new();
        stream.read_to_string(&mut text).expect("response");
        text
    })
    .await
    .expect("upload");
    assert!(response.starts_with("HTTP/1.1 202"), "{response}");
    let started = Instant::now();
    let job = loop {
        let jobs = clips().await.expect("jobs");
        if let Some(job) = jobs.first().filter(|j| j.status.is_final()) {
            break job.clone();
        }
        assert!(
            started.elapsed() < FINISH_DEADLINE,
            "upload after restart never finished"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let _ = Command::new("kill")
        .args(["-TERM", &server.id().to_string()])
        .status();
    let _ = server.wait();
    assert_eq!(job.status, JobStatus::Succeeded, "{job:?}");
    assert_consistent(&world, &[job.id]).await;
}

macro_rules! both {
    ($($test:ident),+ $(,)?) => {
        $(mod $test {
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn sqlite() {
                super::$test(false).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn postgres() {
                super::$test(true).await;
            }
        })+
    };
}

both!(
    workers_killed_at_every_stage_still_finish_every_job_once,
    server_killed_mid_upload_leaves_nothing_and_serves_after_restart,
);
