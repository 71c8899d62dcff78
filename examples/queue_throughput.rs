//! Queue overhead, measured: how many tasks per second the store can lease and complete (each
//! completion storing one pair result) with 1 and 4 concurrent worker handles, on SQLite (a
//! temp file) and on Postgres when `DASHPOSE_TEST_POSTGRES_URL` is set. No compute runs, so this
//! is the ceiling the queue puts on pairs/s, not the service's speed.
//!
//! `cargo run --example queue_throughput` (after `source scripts/postgres.sh` for Postgres).

use std::time::{Duration, Instant};

use serde_json::json;

use dashpose::domain::{ClipId, JobId, NewTask, PairResult, TaskKind};
use dashpose::queue::{Queue, QueueConfig};
use dashpose::store::{Completion, NewClip, Store, StoreOptions};

/// Pair tasks per measured job (one pair each).
const TASKS: u32 = 400;
const WORKER_COUNTS: [usize; 2] = [1, 4];
const POOL_PER_WORKER: u32 = 2;

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let mut urls = vec![("sqlite", None::<String>)];
    match std::env::var("DASHPOSE_TEST_POSTGRES_URL") {
        Ok(base) => urls.push(("postgres", Some(base))),
        Err(_) => eprintln!("Postgres skipped: DASHPOSE_TEST_POSTGRES_URL is not set"),
    }
    println!("backend   workers  tasks  seconds  tasks/s");
    for (name, base) in urls {
        for workers in WORKER_COUNTS {
            let url = match &base {
                None => format!("sqlite://{}/q{workers}.sqlite", dir.path().display()),
                Some(base) => fresh_schema(base).await?,
            };
            let elapsed = run(&url, workers).await?;
            let rate = f64::from(TASKS) / elapsed.as_secs_f64();
            println!(
                "{name:<9} {workers:>7} {TASKS:>6} {:>8.2} {rate:>8.0}",
                elapsed.as_secs_f64()
            );
        }
    }
    Ok(())
}

async fn fresh_schema(base: &str) -> anyhow::Result<String> {
    let schema = format!("bench_{}", uuid::Uuid::new_v4().simple());
    let admin = sqlx::PgPool::connect(base).await?;
    sqlx::query(&format!("CREATE SCHEMA {schema}"))
        .execute(&admin)
        .await?;
    admin.close().await;
    let sep = if base.contains('?') { '&' } else { '?' };
    Ok(format!("{base}{sep}options[search_path]={schema}"))
}

async fn connect(url: &str) -> anyhow::Result<Store> {
    let options = StoreOptions {
        max_connections: POOL_PER_WORKER,
        ..StoreOptions::default()
    };
    Ok(Store::connect(url, options).await?)
}

/// Seconds from the first pair claim to the job's success.
async fn run(url: &str, workers: usize) -> anyhow::Result<Duration> {
    let store = connect(url).await?;
    store.migrate().await?;
    let id = ClipId::new();
    let clip = NewClip {
        id,
        fleet: None,
        vehicle_id: None,
        captured_at: None,
        metadata: json!({}),
        blob_path: format!("clips/{id}"),
        frame_count: None,
        idempotency_key: None,
        request_sha256: None,
    };
    let job = store.create_clip_job(&clip, json!({}), 3).await?.job.id;
    let queue = Queue::new(store.clone(), "planner", QueueConfig::default());
    let prepare = queue
        .claim()
        .await?
        .ok_or_else(|| anyhow::anyhow!("no prepare task"))?;
    let follow_ups = (0..TASKS)
        .map(|p| NewTask {
            kind: TaskKind::Pairs,
            payload: json!({ "pair": p }),
        })
        .collect();
    let planned = Completion {
        follow_ups,
        progress_total: Some(u64::from(TASKS)),
        ..Completion::default()
    };
    queue.complete(&prepare.lease, &planned).await?;

    let started = Instant::now();
    let mut handles = Vec::new();
    for w in 0..workers {
        let store = connect(url).await?;
        handles.push(tokio::spawn(work(store, format!("bench{w}"), job)));
    }
    for handle in handles {
        handle.await??;
    }
    Ok(started.elapsed())
}

async fn work(store: Store, name: String, job: JobId) -> anyhow::Result<()> {
    let queue = Queue::new(store, name, QueueConfig::default());
    while let Some(claimed) = queue.claim().await? {
        let pair_results = match claimed.task.kind {
            TaskKind::Pairs => {
                let index = claimed.task.payload["pair"].as_u64().unwrap_or(0) as u32;
                vec![PairResult {
                    job_id: job,
                    pair_index: index,
                    frame_i: index,
                    frame_j: index + 5,
                    result: json!({"q_wxyz": [1.0, 0.0, 0.0, 0.0], "t": [0.0, 0.0, 1.0]}),
                    matches: None,
                }]
            }
            _ => Vec::new(),
        };
        let completion = Completion {
            pair_results,
            ..Completion::default()
        };
        queue.complete(&claimed.lease, &completion).await?;
    }
    Ok(())
}
