//! `dashpose worker`: workers only, against a database and blob directory shared with `serve`
//! and any number of other worker processes. Stops claiming on SIGTERM/SIGINT, lets tasks in
//! flight finish for the grace period, releases the rest.

use std::process::ExitCode;

use super::serve::{open_store, runtime, shutdown_on_signal, sweep_orphans, worker_config};
use crate::config::{StoreArgs, WorkerArgs};
use crate::worker::compute::job_pipeline_factory;
use crate::worker::WorkerPool;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub store: StoreArgs,
    #[command(flatten)]
    pub worker: WorkerArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let store_settings = args.store.validate()?;
    let mut worker = args.worker.validate()?;
    worker.workers = worker.workers.max(1);
    runtime()?.block_on(async move {
        let (store, blobs) = open_store(&store_settings).await?;
        sweep_orphans(&store, &blobs, worker.orphan_min_age).await;
        let shutdown = shutdown_on_signal();
        let pool = WorkerPool::spawn(
            store,
            blobs,
            worker_config(&worker, "dashpose-worker"),
            job_pipeline_factory(),
        )?;
        tracing::info!(
            "worker running: {} compute threads on {} ({})",
            worker.workers,
            store_settings.database,
            store_settings.data_dir.display()
        );
        shutdown.cancelled().await;
        pool.shutdown().await;
        tracing::info!("stopped");
        Ok(ExitCode::SUCCESS)
    })
}
