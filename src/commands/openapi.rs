//! `dashpose openapi`: prints the OpenAPI 3.1 document (what `/openapi.json` serves and
//! `openapi/openapi.json` commits), or writes it to a file.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Write to this file instead of stdout.
    #[arg(long)]
    pub output: Option<PathBuf>,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let doc = crate::api::openapi_json();
    match args.output {
        Some(path) => std::fs::write(&path, doc)
            .with_context(|| format!("cannot write {}", path.display()))?,
        None => print!("{doc}"),
    }
    Ok(ExitCode::SUCCESS)
}
