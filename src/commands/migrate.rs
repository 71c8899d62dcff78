//! `dashpose migrate`: applies the database migrations (idempotent) and exits. `serve` and
//! `worker` migrate on start too; this is for deployments that migrate as a separate step.

use std::process::ExitCode;

use super::serve::{open_store, runtime};
use crate::config::StoreArgs;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub store: StoreArgs,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let settings = args.store.validate()?;
    runtime()?.block_on(async move {
        let (store, _) = open_store(&settings).await?;
        println!("migrated {} ({})", settings.database, store.backend_name());
        Ok(ExitCode::SUCCESS)
    })
}
