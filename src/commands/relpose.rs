//! `dashpose relpose`: not built yet; the command exists so the CLI shape is fixed.

use std::process::ExitCode;

#[derive(Debug, clap::Args)]
pub struct Args {}

pub fn run(_args: Args) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`dashpose relpose` is not available yet")
}
