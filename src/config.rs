//! Service configuration: the flags and environment of `serve`, `worker` and `migrate`, parsed by
//! clap and validated once into settings structs that the rest of the service takes as given.
//! Depends on nothing above it (no store, no pipeline): the database is chosen later, from the
//! URL scheme this module has checked. Secrets (the database password) never reach a log line:
//! [`DatabaseUrl`]'s `Debug` and `Display` redact them.

use std::fmt;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// Default HTTP listen address: loopback only, so a bare `serve` is never exposed by accident.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:8080";
/// File name of the embedded SQLite database inside `--data-dir`.
pub const SQLITE_FILE: &str = "dashpose.db";
/// Largest accepted upload (all parts together), in mebibytes.
pub const DEFAULT_MAX_UPLOAD_MIB: u64 = 2048;
/// Lease length of a claimed task; heartbeats renew it at a third of this.
pub const DEFAULT_LEASE_SECS: u64 = 60;
/// Most seconds ffmpeg may spend decoding one clip before the prepare task fails.
pub const DEFAULT_DECODE_TIMEOUT_SECS: u64 = 600;
/// Most frames decoded from one clip (after sampling); more is a failed job, not a full disk.
pub const DEFAULT_MAX_FRAMES: usize = 5000;
/// How long a shutting-down worker lets in-flight tasks finish before releasing their leases.
pub const DEFAULT_SHUTDOWN_GRACE_SECS: u64 = 30;
/// Widest and tallest frame accepted (8K UHD); larger frames fail the job before decoding.
pub const DEFAULT_MAX_FRAME_WIDTH: u32 = 7680;
pub const DEFAULT_MAX_FRAME_HEIGHT: u32 = 4320;
/// Longest video accepted, seconds (as ffprobe reports it).
pub const DEFAULT_MAX_CLIP_SECS: u64 = 3600;
/// Address-space limit of each ffmpeg/ffprobe child, MiB (its threads' stacks count too).
pub const DEFAULT_DECODE_MEMORY_MIB: u64 = 4096;
/// Temp files and unreferenced clip directories older than this are deleted at start, seconds
/// (older than any upload in flight on another API process sharing the blob directory).
pub const DEFAULT_ORPHAN_MIN_AGE_SECS: u64 = 3600;
/// Longest time to answer a request other than an upload, seconds.
pub const DEFAULT_REQUEST_TIMEOUT_SECS: u64 = 30;
/// Longest time to receive and store one upload, seconds.
pub const DEFAULT_UPLOAD_TIMEOUT_SECS: u64 = 3600;
/// Uploads one API key may have in flight at once.
pub const DEFAULT_MAX_UPLOADS_PER_KEY: usize = 4;

/// Errors found while validating flags; each names the flag.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("--listen `{value}` is not an address like 127.0.0.1:8080")]
    Listen { value: String },
    #[error("--database-url must start with sqlite:// or postgres:// (got scheme `{scheme}`)")]
    DatabaseScheme { scheme: String },
    #[error("--{flag} must be at least {min} (got {value})")]
    TooSmall {
        flag: &'static str,
        min: u64,
        value: u64,
    },
}

/// Where the state lives: shared by every service command.
#[derive(Debug, Clone, clap::Args)]
pub struct StoreArgs {
    /// Directory for blobs (clips, frames, features) and, by default, the SQLite database.
    #[arg(long, env = "DASHPOSE_DATA_DIR", default_value = "data")]
    pub data_dir: PathBuf,
    /// `sqlite://PATH` or `postgres://USER:PASS@HOST/DB`; default: SQLite inside --data-dir.
    #[arg(long, env = "DASHPOSE_DATABASE_URL")]
    pub database_url: Option<String>,
}

/// Worker tuning: shared by `serve` (in-process workers) and `worker`.
#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    /// Compute threads, each claiming and running one task at a time (0: API only, for `serve`).
    #[arg(long, env = "DASHPOSE_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Seconds a claimed task stays leased without a heartbeat.
    #[arg(long, env = "DASHPOSE_LEASE_SECS", default_value_t = DEFAULT_LEASE_SECS)]
    pub lease_secs: u64,
    /// Seconds ffmpeg may take to decode one clip.
    #[arg(long, default_value_t = DEFAULT_DECODE_TIMEOUT_SECS)]
    pub decode_timeout_secs: u64,
    /// Most frames taken from one clip after sampling.
    #[arg(long, default_value_t = DEFAULT_MAX_FRAMES)]
    pub max_frames: usize,
    /// Seconds in-flight tasks may run on after SIGTERM/SIGINT before their leases are released.
    #[arg(long, default_value_t = DEFAULT_SHUTDOWN_GRACE_SECS)]
    pub shutdown_grace_secs: u64,
    /// Widest frame accepted, pixels.
    #[arg(long, default_value_t = DEFAULT_MAX_FRAME_WIDTH)]
    pub max_frame_width: u32,
    /// Tallest frame accepted, pixels.
    #[arg(long, default_value_t = DEFAULT_MAX_FRAME_HEIGHT)]
    pub max_frame_height: u32,
    /// Longest video accepted, seconds.
    #[arg(long, default_value_t = DEFAULT_MAX_CLIP_SECS)]
    pub max_clip_secs: u64,
    /// Address-space limit of each ffmpeg child, MiB.
    #[arg(long, default_value_t = DEFAULT_DECODE_MEMORY_MIB)]
    pub decode_memory_mib: u64,
    /// At start, delete temp files and unreferenced clip directories older than this, seconds.
    #[arg(long, default_value_t = DEFAULT_ORPHAN_MIN_AGE_SECS)]
    pub orphan_min_age_secs: u64,
}

/// `dashpose serve` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// HTTP listen address.
    #[arg(long, env = "DASHPOSE_LISTEN", default_value = DEFAULT_LISTEN)]
    pub listen: String,
    /// Largest accepted upload, MiB.
    #[arg(long, default_value_t = DEFAULT_MAX_UPLOAD_MIB)]
    pub max_upload_mib: u64,
    /// Seconds to answer any request but an upload (then 408).
    #[arg(long, default_value_t = DEFAULT_REQUEST_TIMEOUT_SECS)]
    pub request_timeout_secs: u64,
    /// Seconds to receive and store one upload (then 408).
    #[arg(long, default_value_t = DEFAULT_UPLOAD_TIMEOUT_SECS)]
    pub upload_timeout_secs: u64,
    /// Uploads one API key may stream at the same time (then 429).
    #[arg(long, default_value_t = DEFAULT_MAX_UPLOADS_PER_KEY)]
    pub max_uploads_per_key: usize,
    #[command(flatten)]
    pub store: StoreArgs,
    #[command(flatten)]
    pub worker: WorkerArgs,
}

/// A database URL whose password is never printed.
#[derive(Clone, PartialEq, Eq)]
pub struct DatabaseUrl(String);

/// The two engines; chosen once, from the URL scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DatabaseKind {
    Sqlite,
    Postgres,
}

impl DatabaseUrl {
    /// Checks the scheme; anything but SQLite or Postgres is refused here, not at connect time.
    pub fn parse(url: &str) -> Result<Self, ConfigError> {
        let scheme = url.split_once("://").map(|(s, _)| s).unwrap_or("");
        match scheme {
            "sqlite" | "postgres" | "postgresql" => Ok(Self(url.to_string())),
            _ => Err(ConfigError::DatabaseScheme {
                scheme: scheme.to_string(),
            }),
        }
    }

    /// The embedded default: a SQLite file inside the data directory (created when missing).
    pub fn sqlite_in(data_dir: &std::path::Path) -> Self {
        Self(format!(
            "sqlite://{}?mode=rwc",
            data_dir.join(SQLITE_FILE).display()
        ))
    }

    pub fn kind(&self) -> DatabaseKind {
        if self.0.starts_with("sqlite:") {
            DatabaseKind::Sqlite
        } else {
            DatabaseKind::Postgres
        }
    }

    /// The full URL, password included: for the connect call only.
    pub fn expose(&self) -> &str {
        &self.0
    }

    fn redacted(&self) -> String {
        // scheme://user:password@host → scheme://user:***@host
        let Some((scheme, rest)) = self.0.split_once("://") else {
            return self.0.clone();
        };
        let Some((userinfo, host)) = rest.split_once('@') else {
            return self.0.clone();
        };
        match userinfo.split_once(':') {
            Some((user, _)) => format!("{scheme}://{user}:***@{host}"),
            None => self.0.clone(),
        }
    }
}

impl fmt::Debug for DatabaseUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "DatabaseUrl({})", self.redacted())
    }
}

impl fmt::Display for DatabaseUrl {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.redacted())
    }
}

/// Validated store location.
#[derive(Debug, Clone)]
pub struct StoreSettings {
    pub data_dir: PathBuf,
    pub database: DatabaseUrl,
}

/// Validated worker tuning.
#[derive(Debug, Clone)]
pub struct WorkerSettings {
    pub workers: usize,
    pub lease: Duration,
    pub decode_timeout: Duration,
    pub max_frames: usize,
    pub shutdown_grace: Duration,
    pub max_frame_width: u32,
    pub max_frame_height: u32,
    pub max_clip: Duration,
    pub decode_memory_bytes: u64,
    pub orphan_min_age: Duration,
}

impl WorkerSettings {
    /// Heartbeats renew the lease three times per lease length, so one late beat never loses it.
    pub fn heartbeat(&self) -> Duration {
        self.lease / 3
    }
}

/// Validated `serve` settings.
#[derive(Debug, Clone)]
pub struct ServeSettings {
    pub listen: SocketAddr,
    pub max_upload_bytes: u64,
    pub request_timeout: Duration,
    pub upload_timeout: Duration,
    pub max_uploads_per_key: usize,
    pub store: StoreSettings,
    pub worker: WorkerSettings,
}

impl StoreArgs {
    pub fn validate(&self) -> Result<StoreSettings, ConfigError> {
        let database = match &self.database_url {
            Some(url) => DatabaseUrl::parse(url)?,
            None => DatabaseUrl::sqlite_in(&self.data_dir),
        };
        Ok(StoreSettings {
            data_dir: self.data_dir.clone(),
            database,
        })
    }
}

impl WorkerArgs {
    pub fn validate(&self) -> Result<WorkerSettings, ConfigError> {
        // Below 3 s the heartbeat period (lease / 3) rounds to nothing useful.
        const MIN_LEASE_SECS: u64 = 3;
        if self.lease_secs < MIN_LEASE_SECS {
            return Err(ConfigError::TooSmall {
                flag: "lease-secs",
                min: MIN_LEASE_SECS,
                value: self.lease_secs,
            });
        }
        for (flag, value) in [
            ("decode-timeout-secs", self.decode_timeout_secs),
            ("max-frames", self.max_frames as u64),
            ("max-frame-width", u64::from(self.max_frame_width)),
            ("max-frame-height", u64::from(self.max_frame_height)),
            ("max-clip-secs", self.max_clip_secs),
            ("decode-memory-mib", self.decode_memory_mib),
        ] {
            if value == 0 {
                return Err(ConfigError::TooSmall {
                    flag,
                    min: 1,
                    value,
                });
            }
        }
        Ok(WorkerSettings {
            workers: self.workers,
            lease: Duration::from_secs(self.lease_secs),
            decode_timeout: Duration::from_secs(self.decode_timeout_secs),
            max_frames: self.max_frames,
            shutdown_grace: Duration::from_secs(self.shutdown_grace_secs),
            max_frame_width: self.max_frame_width,
            max_frame_height: self.max_frame_height,
            max_clip: Duration::from_secs(self.max_clip_secs),
            decode_memory_bytes: self.decode_memory_mib.saturating_mul(1 << 20),
            orphan_min_age: Duration::from_secs(self.orphan_min_age_secs),
        })
    }
}

impl ServeArgs {
    pub fn validate(&self) -> Result<ServeSettings, ConfigError> {
        let listen = self.listen.parse().map_err(|_| ConfigError::Listen {
            value: self.listen.clone(),
        })?;
        for (flag, value) in [
            ("max-upload-mib", self.max_upload_mib),
            ("request-timeout-secs", self.request_timeout_secs),
            ("upload-timeout-secs", self.upload_timeout_secs),
            ("max-uploads-per-key", self.max_uploads_per_key as u64),
        ] {
            if value == 0 {
                return Err(ConfigError::TooSmall {
                    flag,
                    min: 1,
                    value,
                });
            }
        }
        Ok(ServeSettings {
            listen,
            max_upload_bytes: self.max_upload_mib.saturating_mul(1 << 20),
            request_timeout: Duration::from_secs(self.request_timeout_secs),
            upload_timeout: Duration::from_secs(self.upload_timeout_secs),
            max_uploads_per_key: self.max_uploads_per_key,
            store: self.store.validate()?,
            worker: self.worker.validate()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn database_password_is_redacted_in_debug_and_display() {
        let url = DatabaseUrl::parse("postgres://fleet:s3cret@db:5432/dashpose").unwrap();
        for shown in [format!("{url:?}"), url.to_string()] {
            assert!(!shown.contains("s3cret"), "{shown}");
            assert!(shown.contains("fleet:***@db:5432"), "{shown}");
        }
        assert_eq!(url.kind(), DatabaseKind::Postgres);
    }

    #[test]
    fn unknown_database_scheme_is_refused_naming_the_flag() {
        let err = DatabaseUrl::parse("mysql://x@y/z").unwrap_err().to_string();
        assert!(
            err.contains("--database-url") && err.contains("mysql"),
            "{err}"
        );
    }

    #[test]
    fn default_database_is_sqlite_inside_the_data_dir() {
        let args = StoreArgs {
            data_dir: "/tmp/dp".into(),
            database_url: None,
        };
        let s = args.validate().unwrap();
        assert_eq!(s.database.kind(), DatabaseKind::Sqlite);
        assert!(s
            .database
            .expose()
            .starts_with("sqlite:///tmp/dp/dashpose.db"));
    }
}
