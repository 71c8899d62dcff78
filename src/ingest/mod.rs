//! Resumable uploads, the byte half: the chunk store under `{data}/uploads/` and the expiry of
//! abandoned sessions. The protocol (HTTP) lives in `crate::api::uploads`, the session rows in
//! `crate::store` (`upload_sessions`); this module owns only files. Depends on `store`, `domain`
//! and `blobs`.
//!
//! Invariants:
//! - a session's bytes are one file, `uploads/{upload_id}.bin`; its name comes from the id; an
//!   optional side file declared at creation (GPX/NMEA) is `uploads/{upload_id}.side`, written
//!   before the session row exists and removed with the bytes;
//! - bytes before the session's acknowledged offset are fsynced before the store acknowledges
//!   them ([`ChunkWriter::finish`] → `Store::ack_upload`), so an acknowledged byte survives a
//!   crash; bytes after it (a writer that died mid-chunk) are cut off by the next writer
//!   ([`ChunkStore::begin_chunk`] truncates to the offset it resumes from);
//! - a file shorter than its acknowledged offset means bytes were lost underneath us: that is
//!   reported ([`IngestError::Lost`]), never papered over with zeros.

use std::path::{Path, PathBuf};
use std::time::Duration;

use sha2::{Digest, Sha256};
use tokio::io::{AsyncSeekExt, AsyncWriteExt};

use crate::blobs::Blobs;
use crate::domain::UploadId;
use crate::store::{Store, StoreError};

/// Directory of upload sessions' bytes inside the data directory.
pub const UPLOADS_DIR: &str = "uploads";
/// An open session with no acknowledged chunk for this long expires and its bytes are removed.
pub const UPLOAD_TTL: Duration = Duration::from_secs(24 * 3600);
/// Largest chunk one `PUT` may carry, bytes (a client cuts a clip into chunks of at most this).
pub const MAX_CHUNK_BYTES: u64 = 64 << 20;
/// How often `dashpose serve` looks for expired sessions and sends due webhook deliveries.
pub const HOUSEKEEPING_EVERY: Duration = Duration::from_secs(5);
/// Read buffer of the commit-time hash, bytes.
const HASH_BUFFER: usize = 1 << 20;

#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("{action} upload bytes {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "upload {id}: {on_disk} bytes on disk but {acknowledged} were acknowledged; \
         the bytes were lost, start a new upload"
    )]
    Lost {
        id: UploadId,
        on_disk: u64,
        acknowledged: u64,
    },
    #[error(transparent)]
    Store(#[from] StoreError),
}

fn io<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> IngestError + 'a {
    move |source| IngestError::Io {
        action,
        path: path.to_owned(),
        source,
    }
}

/// The files of upload sessions.
#[derive(Debug, Clone)]
pub struct ChunkStore {
    root: PathBuf,
}

impl ChunkStore {
    /// The chunk store of a data directory (the directory is created on first write).
    pub fn of(blobs: &Blobs) -> Self {
        Self {
            root: blobs.root().join(UPLOADS_DIR),
        }
    }

    /// Where a session's bytes are.
    pub fn path(&self, id: UploadId) -> PathBuf {
        self.root.join(format!("{id}.bin"))
    }

    /// Where a session's side file (GPX/NMEA declared at creation) is.
    pub fn side_path(&self, id: UploadId) -> PathBuf {
        self.root.join(format!("{id}.side"))
    }

    /// Writes a session's side file (fsynced: the session row that names it comes after).
    pub async fn put_side_file(&self, id: UploadId, bytes: &[u8]) -> Result<(), IngestError> {
        tokio::fs::create_dir_all(&self.root)
            .await
            .map_err(io("create directory", &self.root))?;
        let path = self.side_path(id);
        let mut file = tokio::fs::File::create(&path)
            .await
            .map_err(io("create", &path))?;
        file.write_all(bytes).await.map_err(io("write", &path))?;
        file.sync_all().await.map_err(io("fsync", &path))?;
        Ok(())
    }

    /// A session's side file, `None` when it has none.
    pub async fn read_side_file(&self, id: UploadId) -> Result<Option<Vec<u8>>, IngestError> {
        let path = self.side_path(id);
        match tokio::fs::read(&path).await {
            Ok(bytes) => Ok(Some(bytes)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(io("read", &path)(e)),
        }
    }

    /// Opens the session's file to append a chunk at `offset` (the acknowledged offset): anything
    /// after it, left by a writer that died mid-chunk, is cut off first.
    pub async fn begin_chunk(&self, id: UploadId, offset: u64) -> Result<ChunkWriter, IngestError> {
        tokio::fs::create_dir_all(&self.root)
            .await
            .map_err(io("create directory", &self.root))?;
        let path = self.path(id);
        let mut file = tokio::fs::File::options()
            .create(true)
            .write(true)
            .truncate(false)
            .open(&path)
            .await
            .map_err(io("open", &path))?;
        let on_disk = file.metadata().await.map_err(io("stat", &path))?.len();
        if on_disk < offset {
            return Err(IngestError::Lost {
                id,
                on_disk,
                acknowledged: offset,
            });
        }
        file.set_len(offset).await.map_err(io("truncate", &path))?;
        file.seek(std::io::SeekFrom::Start(offset))
            .await
            .map_err(io("seek", &path))?;
        Ok(ChunkWriter {
            file,
            path,
            end: offset,
        })
    }

    /// SHA-256 and length of a session's bytes (synchronous: call from a blocking thread).
    pub fn digest_sync(&self, id: UploadId) -> Result<([u8; 32], u64), IngestError> {
        use std::io::Read;
        let path = self.path(id);
        let mut file = std::fs::File::open(&path).map_err(io("open", &path))?;
        let mut sha = Sha256::new();
        let mut buffer = vec![0u8; HASH_BUFFER];
        let mut len = 0u64;
        loop {
            let n = file.read(&mut buffer).map_err(io("read", &path))?;
            if n == 0 {
                break;
            }
            sha.update(&buffer[..n]);
            len += n as u64;
        }
        Ok((sha.finalize().into(), len))
    }

    /// Deletes a session's bytes and side file; missing is fine.
    pub async fn remove(&self, id: UploadId) -> Result<(), IngestError> {
        for path in [self.path(id), self.side_path(id)] {
            match tokio::fs::remove_file(&path).await {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(io("remove", &path)(e))
                }
                _ => {}
            }
        }
        Ok(())
    }
}

/// A chunk being appended. Dropped without [`ChunkWriter::finish`], its bytes stay on disk
/// unacknowledged and the next writer cuts them off.
#[derive(Debug)]
pub struct ChunkWriter {
    file: tokio::fs::File,
    path: PathBuf,
    end: u64,
}

impl ChunkWriter {
    pub async fn write(&mut self, bytes: &[u8]) -> Result<(), IngestError> {
        self.file
            .write_all(bytes)
            .await
            .map_err(io("write", &self.path))?;
        self.end += bytes.len() as u64;
        Ok(())
    }

    /// The offset after the last byte written.
    pub fn end(&self) -> u64 {
        self.end
    }

    /// fsyncs what was written and returns the new end offset: only now may it be acknowledged.
    pub async fn finish(mut self) -> Result<u64, IngestError> {
        self.file.flush().await.map_err(io("flush", &self.path))?;
        self.file
            .sync_all()
            .await
            .map_err(io("fsync", &self.path))?;
        Ok(self.end)
    }
}

/// Expires abandoned sessions (no acknowledged chunk for [`UPLOAD_TTL`]) and deletes their bytes.
/// Returns how many expired.
pub async fn expire_uploads(store: &Store, chunks: &ChunkStore) -> Result<usize, IngestError> {
    let expired = store.expire_uploads().await?;
    for id in &expired {
        chunks.remove(*id).await?;
    }
    Ok(expired.len())
}
