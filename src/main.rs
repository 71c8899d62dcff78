//! The `dashpose` binary: parse the command line, set up logging, dispatch a subcommand.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = dashpose::commands::Cli::parse();
    dashpose::commands::init_tracing();
    match dashpose::commands::run(cli) {
        Ok(code) => code,
        Err(err) => {
            // One line, the whole error chain: callers (scripts, checks) parse stderr.
            eprintln!("error: {err:#}");
            ExitCode::from(dashpose::commands::EXIT_BAD_INPUT)
        }
    }
}
