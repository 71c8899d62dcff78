//! The subcommands of the `dashpose` binary. Each file holds one command's clap arguments and its
//! `run` function; this module only dispatches. Commands are the top layer: they may use every
//! other module, and nothing imports them. `anyhow` is used here and nowhere below.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod estimate;
mod eval;
mod features;
mod harvest;
mod keys;
mod migrate;
mod openapi;
mod parse;
mod relpose;
mod serve;
mod synth;
mod worker;

/// Exit status for a command that refused its input (bad flag value, malformed file).
pub const EXIT_BAD_INPUT: u8 = 2;

#[derive(Debug, Parser)]
#[command(
    name = "dashpose",
    version,
    about = "Dashcam clips in, accurate camera poses out"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Relative pose from a correspondence file (one `x0 y0 x1 y1` per line).
    Relpose(relpose::Args),
    /// Evaluate a pipeline mode on a sequence with ground truth (AUC@5/10/20).
    Eval(eval::Args),
    /// Write the hypothesis scorer's training rows for a sequence (training/scorer).
    Harvest(harvest::Args),
    /// Estimate the relative pose of one pair of images.
    Estimate(estimate::Args),
    /// Extract every frame of a folder with the pipeline's feature stage (training input).
    Features(features::Args),
    /// Render a synthetic dashcam sequence with exact ground truth.
    Synth(synth::Args),
    /// Run the API with in-process workers (SQLite + local blobs by default).
    Serve(serve::Args),
    /// Run workers only, against a shared database and blob directory.
    Worker(worker::Args),
    /// Apply database migrations and exit.
    Migrate(migrate::Args),
    /// Create, list and revoke API keys (fleet or back office).
    Keys(keys::Args),
    /// Print the OpenAPI document.
    Openapi(openapi::Args),
}

/// Runs one parsed command line. `Ok` carries the process exit code.
pub fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Relpose(args) => relpose::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Harvest(args) => harvest::run(args),
        Command::Estimate(args) => estimate::run(args),
        Command::Features(args) => features::run(args),
        Command::Synth(args) => synth::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Worker(args) => worker::run(args),
        Command::Migrate(args) => migrate::run(args),
        Command::Keys(args) => keys::run(args),
        Command::Openapi(args) => openapi::run(args),
    }
}

/// Logs go to stderr (stdout carries `--json` output); `RUST_LOG` filters, default `info`.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}
