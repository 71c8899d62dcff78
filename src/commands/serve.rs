//! `dashpose serve`: the API with in-process workers on the embedded default (SQLite + a blob
//! directory under `--data-dir`) or on Postgres. Also holds what the service commands share:
//! the runtime, opening the store, and the SIGTERM/SIGINT shutdown token.

use std::process::ExitCode;

use anyhow::Context;
use tokio_util::sync::CancellationToken;

use crate::api::limits::ApiLimits;
use crate::api::{self, AppState};
use crate::blobs::Blobs;
use crate::config::{ServeArgs, StoreSettings, WorkerSettings};
use crate::pipeline::decode::DecodeLimits;
use crate::queue::QueueConfig;
use crate::store::{Store, StoreOptions};
use crate::worker::compute::job_pipeline_factory;
use crate::worker::{WorkerConfig, WorkerPool};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub serve: ServeArgs,
}

/// A multi-threaded runtime for the async side; compute runs on the workers' own threads.
pub(super) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("dashpose-async")
        .build()
        .context("cannot start the async runtime")
}

/// Opens the blob directory and the database, and applies migrations.
pub(super) async fn open_store(settings: &StoreSettings) -> anyhow::Result<(Store, Blobs)> {
    let blobs = Blobs::open(&settings.data_dir).with_context(|| {
        format!(
            "cannot open the data directory {}",
            settings.data_dir.display()
        )
    })?;
    let store = Store::connect(settings.database.expose(), StoreOptions::default())
        .await
        .with_context(|| format!("cannot open the database {}", settings.database))?;
    store
        .migrate()
        .await
        .context("cannot migrate the database")?;
    Ok((store, blobs))
}

/// A token cancelled on the first SIGTERM or SIGINT.
pub(super) fn shutdown_on_signal() -> CancellationToken {
    let token = CancellationToken::new();
    let cancel = token.clone();
    tokio::spawn(async move {
        let mut term = match tokio::signal::unix::signal(
            tokio::signal::unix::SignalKind::terminate(),
        ) {
            Ok(s) => s,
            Err(error) => {
                tracing::error!(%error, "cannot listen for SIGTERM; only SIGINT stops the service");
                let _ = tokio::signal::ctrl_c().await;
                cancel.cancel();
                return;
            }
        };
        tokio::select! {
            _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
            _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: shutting down"),
        }
        cancel.cancel();
    });
    token
}

/// The decode limits a worker applies (and the API checks archives against).
pub(super) fn decode_limits(worker: &WorkerSettings) -> DecodeLimits {
    DecodeLimits {
        max_frames: worker.max_frames,
        timeout: worker.decode_timeout,
        max_width: worker.max_frame_width,
        max_height: worker.max_frame_height,
        max_duration: worker.max_clip,
        max_memory_bytes: worker.decode_memory_bytes,
        ..DecodeLimits::default()
    }
}

/// Deletes what crashed writers left in the blob directory (temp files, clip directories no clip
/// row names) older than `min_age`. A failure is logged, never fatal: it is housekeeping.
pub(super) async fn sweep_orphans(store: &Store, blobs: &Blobs, min_age: std::time::Duration) {
    match crate::queue::sweep_orphans(store, blobs, min_age).await {
        Ok(report) if report.temp_files + report.clip_dirs > 0 => tracing::info!(
            temp_files = report.temp_files,
            clip_dirs = report.clip_dirs,
            "deleted orphaned blobs"
        ),
        Ok(_) => {}
        Err(error) => tracing::warn!(%error, "orphan sweep failed"),
    }
}

/// Every [`crate::ingest::HOUSEKEEPING_EVERY`]: expires abandoned resumable uploads (removing
/// their bytes) and sends due webhook deliveries. Failures are logged, never fatal.
async fn ingest_housekeeping(store: Store, blobs: Blobs) {
    let chunks = crate::ingest::ChunkStore::of(&blobs);
    let mut tick = tokio::time::interval(crate::ingest::HOUSEKEEPING_EVERY);
    loop {
        tick.tick().await;
        match crate::ingest::expire_uploads(&store, &chunks).await {
            Ok(0) => {}
            Ok(n) => tracing::info!(expired = n, "expired abandoned uploads"),
            Err(error) => tracing::warn!(%error, "upload expiry failed"),
        }
        if let Err(error) = crate::webhooks::deliver_due(&store).await {
            tracing::warn!(%error, "webhook deliveries failed");
        }
    }
}

/// Worker settings → pool config.
pub(super) fn worker_config(worker: &WorkerSettings, name: &str) -> WorkerConfig {
    WorkerConfig {
        threads: worker.workers,
        queue: QueueConfig {
            lease: worker.lease,
            ..QueueConfig::default()
        },
        decode: decode_limits(worker),
        shutdown_grace: worker.shutdown_grace,
        name: name.to_string(),
        ..WorkerConfig::default()
    }
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let settings = args.serve.validate()?;
    runtime()?.block_on(async move {
        let (store, blobs) = open_store(&settings.store).await?;
        sweep_orphans(&store, &blobs, settings.worker.orphan_min_age).await;
        let listener = tokio::net::TcpListener::bind(settings.listen)
            .await
            .with_context(|| format!("cannot listen on {}", settings.listen))?;
        tracing::info!(
            "listening on http://{} (database {}, data {}, {} workers; docs at /docs)",
            listener.local_addr()?,
            settings.store.database,
            settings.store.data_dir.display(),
            settings.worker.workers
        );
        let shutdown = shutdown_on_signal();
        let pool = WorkerPool::spawn(
            store.clone(),
            blobs.clone(),
            worker_config(&settings.worker, "dashpose-serve"),
            job_pipeline_factory(),
        )?;
        let housekeeping = tokio::spawn(ingest_housekeeping(store.clone(), blobs.clone()));
        let state = AppState::new(
            store,
            blobs,
            settings.max_upload_bytes,
            decode_limits(&settings.worker),
        )
        .with_limits(ApiLimits {
            request_timeout: settings.request_timeout,
            upload_timeout: settings.upload_timeout,
            max_uploads_per_key: settings.max_uploads_per_key,
        });
        api::serve(listener, state, shutdown.clone().cancelled_owned()).await?;
        // The API has stopped taking requests; let the workers wind down their leases.
        pool.shutdown().await;
        housekeeping.abort();
        tracing::info!("stopped");
        Ok(ExitCode::SUCCESS)
    })
}
