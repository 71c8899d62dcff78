//! `dashpose keys create|list|revoke`: API keys for fleets and the back office. A new key's token
//! is printed once, on stdout (nothing else goes there), and only its SHA-256 is stored; a lost
//! token cannot be recovered, only revoked and replaced.
//!
//! First start: `scripts/run.sh` runs `keys create --back-office --if-none` before `serve`, so a
//! fresh install prints one back-office token and later starts print nothing.

use std::process::ExitCode;

use anyhow::Context;

use super::serve::{open_store, runtime};
use crate::config::StoreArgs;
use crate::domain::{KeyId, Scope};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub action: Action,
}

#[derive(Debug, clap::Subcommand)]
pub enum Action {
    /// Create a key bound to one fleet or to the back office; prints its token once.
    Create {
        /// The fleet whose clips and jobs this key uploads and reads.
        #[arg(
            long,
            conflicts_with = "back_office",
            required_unless_present = "back_office"
        )]
        fleet: Option<String>,
        /// A key that sees every fleet (dashboards, operators).
        #[arg(long)]
        back_office: bool,
        /// A note for `keys list` (who holds the key).
        #[arg(long)]
        label: Option<String>,
        /// Create nothing (and print nothing) when an active key of the same scope exists.
        #[arg(long)]
        if_none: bool,
        #[command(flatten)]
        store: StoreArgs,
    },
    /// List keys: id, scope, label, created, revoked (tokens are never shown).
    List {
        #[command(flatten)]
        store: StoreArgs,
    },
    /// Revoke a key by id; requests with it get 401 from then on.
    Revoke {
        id: String,
        #[command(flatten)]
        store: StoreArgs,
    },
}

impl Action {
    fn store(&self) -> &StoreArgs {
        match self {
            Action::Create { store, .. }
            | Action::List { store }
            | Action::Revoke { store, .. } => store,
        }
    }
}

/// Longest fleet name; fleets are short identifiers chosen by the operator.
const MAX_FLEET_LEN: usize = 100;

fn fleet_scope(fleet: &str) -> anyhow::Result<Scope> {
    let valid = !fleet.is_empty()
        && fleet.len() <= MAX_FLEET_LEN
        && fleet
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    anyhow::ensure!(
        valid,
        "--fleet `{fleet}`: use 1..={MAX_FLEET_LEN} letters, digits, `-`, `_` or `.`"
    );
    Ok(Scope::Fleet(fleet.to_string()))
}

fn millis_text(t: crate::domain::UnixMillis) -> String {
    crate::api::time::rfc3339_from_millis(t)
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let settings = args.action.store().validate()?;
    runtime()?.block_on(async move {
        let (store, _) = open_store(&settings).await?;
        match args.action {
            Action::Create {
                fleet,
                back_office,
                label,
                if_none,
                ..
            } => {
                let scope = match (fleet, back_office) {
                    (Some(fleet), false) => fleet_scope(&fleet)?,
                    _ => Scope::BackOffice,
                };
                if if_none {
                    let keys = store.list_api_keys().await?;
                    if keys.iter().any(|k| k.is_active() && k.scope == scope) {
                        eprintln!("an active {scope} key exists; created none");
                        return Ok(ExitCode::SUCCESS);
                    }
                }
                let (key, token) = store.create_api_key(&scope, label.as_deref()).await?;
                println!("{token}");
                eprintln!(
                    "created key {} for {scope}; the token above is shown only once",
                    key.id
                );
            }
            Action::List { .. } => {
                println!("id\tscope\tlabel\tcreated\trevoked");
                for key in store.list_api_keys().await? {
                    println!(
                        "{}\t{}\t{}\t{}\t{}",
                        key.id,
                        key.scope,
                        key.label.as_deref().unwrap_or("-"),
                        millis_text(key.created_at),
                        key.revoked_at.map_or("-".into(), millis_text)
                    );
                }
            }
            Action::Revoke { id, .. } => {
                let id: KeyId = id.parse().context("keys revoke")?;
                let key = store.revoke_api_key(id).await?;
                eprintln!("revoked key {} ({})", key.id, key.scope);
            }
        }
        Ok(ExitCode::SUCCESS)
    })
}
