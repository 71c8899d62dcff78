//! Clip and frame files under one data directory, shared by the API and every worker. Files are
//! written to `tmp/`, fsynced, then renamed into place (and the directory fsynced), so a reader
//! sees a whole file or none. Names come from ids and from names fixed in code
//! ([`BlobKey`] accepts only `&'static str` parts), never from clients.
//!
//! Layout: `clips/{clip_id}/{name}` (uploads), `clips/{clip_id}/frames/{index:06}.{ext}`,
//! `jobs/{job_id}/{name}` and `jobs/{job_id}/features/{index:06}.bin`, `tmp/` for writes in
//! flight. A persisted upload is guarded by [`StoredBlob`], which deletes the file when dropped
//! unless the caller keeps it after its transaction committed. Orphans (temp files of crashed
//! writers, clip directories without a clip row) are found by [`Blobs::orphan_candidates`];
//! `crate::queue::sweep_orphans` checks them against the store. Depends on `domain` only.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use tokio::io::AsyncWriteExt;

use crate::domain::{ClipId, JobId};

const TMP_DIR: &str = "tmp";
const CLIPS_DIR: &str = "clips";
const JOBS_DIR: &str = "jobs";

#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    #[error("{action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
}

impl BlobError {
    /// Disk full, too many open files and the like may pass; a missing file will not appear.
    pub fn is_retryable(&self) -> bool {
        let BlobError::Io { source, .. } = self;
        !matches!(
            source.kind(),
            std::io::ErrorKind::NotFound
                | std::io::ErrorKind::PermissionDenied
                | std::io::ErrorKind::InvalidData
        )
    }
}

type Result<T> = std::result::Result<T, BlobError>;

fn io<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> BlobError + 'a {
    move |source| BlobError::Io {
        action,
        path: path.to_owned(),
        source,
    }
}

/// A file's place in the data directory, relative to its root.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct BlobKey(String);

impl BlobKey {
    /// The directory of a clip (what `clips.blob_path` stores).
    pub fn clip_dir(clip: ClipId) -> Self {
        Self(format!("{CLIPS_DIR}/{clip}"))
    }

    /// An upload part of a clip, e.g. `"video"`, `"frames.zip"`, `"ground_truth.txt"`.
    pub fn clip_file(clip: ClipId, name: &'static str) -> Self {
        Self(format!("{CLIPS_DIR}/{clip}/{name}"))
    }

    /// A decoded frame of a clip, e.g. extension `"png"`.
    pub fn frame(clip: ClipId, index: u32, ext: &'static str) -> Self {
        Self(format!("{CLIPS_DIR}/{clip}/frames/{index:06}.{ext}"))
    }

    pub fn job_dir(job: JobId) -> Self {
        Self(format!("{JOBS_DIR}/{job}"))
    }

    pub fn job_file(job: JobId, name: &'static str) -> Self {
        Self(format!("{JOBS_DIR}/{job}/{name}"))
    }

    /// Stored features of one frame for one job (features depend on the job's pipeline mode).
    pub fn features(job: JobId, frame: u32) -> Self {
        Self(format!("{JOBS_DIR}/{job}/features/{frame:06}.bin"))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl std::fmt::Display for BlobKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The data directory.
#[derive(Debug, Clone)]
pub struct Blobs {
    root: PathBuf,
}

impl Blobs {
    /// Opens (creating when missing) the data directory at `root`.
    pub fn open(root: impl Into<PathBuf>) -> Result<Self> {
        let root = root.into();
        for dir in [TMP_DIR, CLIPS_DIR, JOBS_DIR] {
            let path = root.join(dir);
            std::fs::create_dir_all(&path).map_err(io("create directory", &path))?;
        }
        Ok(Self { root })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Absolute path of a key.
    pub fn path(&self, key: &BlobKey) -> PathBuf {
        self.root.join(&key.0)
    }

    fn temp_path(&self) -> PathBuf {
        self.root
            .join(TMP_DIR)
            .join(format!("{}.part", uuid::Uuid::now_v7()))
    }

    /// A new temp file to stream an upload into. Dropped without `persist`, it is deleted.
    pub async fn create_temp(&self) -> Result<TempBlob> {
        let path = self.temp_path();
        let file = tokio::fs::File::create_new(&path)
            .await
            .map_err(io("create", &path))?;
        Ok(TempBlob {
            root: self.root.clone(),
            path,
            file: Some(file),
            len: 0,
        })
    }

    /// A temp blob holding the bytes of `src` (a finished resumable upload), without copying
    /// them: a hard link into `tmp/` (a copy when the file system refuses links). `src` stays
    /// where it is; dropping the temp blob removes only the link.
    pub async fn temp_from_file(&self, src: &Path) -> Result<TempBlob> {
        let path = self.temp_path();
        let (from, to) = (src.to_owned(), path.clone());
        let len = tokio::task::spawn_blocking(move || {
            if std::fs::hard_link(&from, &to).is_err() {
                std::fs::copy(&from, &to)?;
            }
            // A fresh mtime: the orphan sweep judges temp files by age.
            let file = std::fs::File::options().append(true).open(&to)?;
            file.set_modified(SystemTime::now())?;
            Ok::<u64, std::io::Error>(file.metadata()?.len())
        })
        .await
        .map_err(|e| BlobError::Io {
            action: "link",
            path: path.clone(),
            source: std::io::Error::other(e),
        })?
        .map_err(io("link", &path))?;
        Ok(TempBlob {
            root: self.root.clone(),
            path,
            file: None,
            len,
        })
    }

    /// Writes `bytes` to `key` atomically (temp file → fsync → rename), from synchronous code
    /// (compute threads storing frames and features).
    pub fn put_sync(&self, key: &BlobKey, bytes: &[u8]) -> Result<()> {
        let temp = self.temp_path();
        let result = (|| {
            let mut file = std::fs::File::create_new(&temp).map_err(io("create", &temp))?;
            file.write_all(bytes).map_err(io("write", &temp))?;
            file.sync_all().map_err(io("fsync", &temp))?;
            crate::failpoint::point("blob:temp_written");
            rename_into_place(&temp, &self.path(key))
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&temp);
        }
        result
    }

    pub fn read_sync(&self, key: &BlobKey) -> Result<Vec<u8>> {
        let path = self.path(key);
        std::fs::read(&path).map_err(io("read", &path))
    }

    pub fn exists(&self, key: &BlobKey) -> bool {
        self.path(key).exists()
    }

    /// Removes a file or a whole directory (clip or job); missing is fine.
    pub async fn remove(&self, key: &BlobKey) -> Result<()> {
        let path = self.path(key);
        let result = match tokio::fs::metadata(&path).await {
            Ok(meta) if meta.is_dir() => tokio::fs::remove_dir_all(&path).await,
            Ok(_) => tokio::fs::remove_file(&path).await,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e),
        };
        result.map_err(io("remove", &path))
    }

    /// Temp files and clip directories last modified more than `min_age` ago. Temp files that
    /// old belong to crashed writers; clip directories are orphans only if no clip row names
    /// them (the caller asks the store). `min_age` must exceed the longest upload so a write in
    /// flight is never taken for an orphan.
    pub fn orphan_candidates(&self, min_age: Duration) -> Result<OrphanCandidates> {
        let cutoff = SystemTime::now()
            .checked_sub(min_age)
            .unwrap_or(SystemTime::UNIX_EPOCH);
        let mut candidates = OrphanCandidates::default();
        for (dir, is_tmp) in [(TMP_DIR, true), (CLIPS_DIR, false)] {
            let path = self.root.join(dir);
            for entry in std::fs::read_dir(&path).map_err(io("list", &path))? {
                let entry = entry.map_err(io("list", &path))?;
                let modified = entry
                    .metadata()
                    .and_then(|m| m.modified())
                    .map_err(io("stat", &path))?;
                if modified > cutoff {
                    continue;
                }
                if is_tmp {
                    candidates.temp_files.push(entry.path());
                } else if let Some(id) = entry.file_name().to_str().and_then(|s| s.parse().ok()) {
                    candidates.clip_dirs.push(id);
                }
            }
        }
        Ok(candidates)
    }

    /// Deletes a stale temp file found by [`Blobs::orphan_candidates`].
    pub fn remove_temp_file(&self, path: &Path) -> Result<()> {
        if path.parent() != Some(self.root.join(TMP_DIR).as_path()) {
            return Ok(()); // only ever delete inside tmp/
        }
        match std::fs::remove_file(path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(io("remove", path)(e)),
            _ => Ok(()),
        }
    }
}

/// What [`Blobs::orphan_candidates`] found.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct OrphanCandidates {
    pub temp_files: Vec<PathBuf>,
    pub clip_dirs: Vec<ClipId>,
}

fn fsync_dir(dir: &Path) -> Result<()> {
    std::fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("fsync directory", dir))
}

/// Renames a fully written, fsynced temp file to `dest`, creating its directory, and fsyncs the
/// directory so the rename survives a crash.
fn rename_into_place(temp: &Path, dest: &Path) -> Result<()> {
    let parent = dest.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io("create directory", parent))?;
    std::fs::rename(temp, dest).map_err(io("rename into", dest))?;
    fsync_dir(parent)
}

/// An upload being streamed to disk.
#[derive(Debug)]
pub struct TempBlob {
    root: PathBuf,
    path: PathBuf,
    file: Option<tokio::fs::File>,
    len: u64,
}

impl TempBlob {
    pub async fn write(&mut self, chunk: &[u8]) -> Result<()> {
        if let Some(file) = self.file.as_mut() {
            file.write_all(chunk)
                .await
                .map_err(io("write", &self.path))?;
            self.len += chunk.len() as u64;
        }
        Ok(())
    }

    /// Bytes written so far (for upload size limits).
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Where the bytes are, for validation before persisting (read it only after `flush`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    pub async fn flush(&mut self) -> Result<()> {
        if let Some(file) = self.file.as_mut() {
            file.flush().await.map_err(io("flush", &self.path))?;
        }
        Ok(())
    }

    /// fsyncs the file and renames it to `key`. The returned guard deletes it again when
    /// dropped, unless [`StoredBlob::keep`] is called once the clip row is committed.
    pub async fn persist(mut self, key: &BlobKey) -> Result<StoredBlob> {
        let dest = self.root.join(&key.0);
        if let Some(mut file) = self.file.take() {
            file.flush().await.map_err(io("flush", &self.path))?;
            file.sync_all().await.map_err(io("fsync", &self.path))?;
        }
        let (temp, target) = (self.path.clone(), dest.clone());
        tokio::task::spawn_blocking(move || rename_into_place(&temp, &target))
            .await
            .map_err(|e| BlobError::Io {
                action: "rename into",
                path: dest.clone(),
                source: std::io::Error::other(e),
            })??;
        // Renamed: nothing left for Drop to delete at the temp path.
        self.path = PathBuf::new();
        Ok(StoredBlob {
            path: Some(dest),
            key: key.clone(),
        })
    }
}

impl Drop for TempBlob {
    fn drop(&mut self) {
        if !self.path.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// A persisted file that is deleted on drop until kept: the "delete on failed transaction" half
/// of storing an upload.
#[derive(Debug)]
#[must_use = "dropping a StoredBlob deletes the file; call keep() after the transaction commits"]
pub struct StoredBlob {
    path: Option<PathBuf>,
    key: BlobKey,
}

impl StoredBlob {
    pub fn key(&self) -> &BlobKey {
        &self.key
    }

    /// The transaction that references the file committed: keep it.
    pub fn keep(mut self) -> BlobKey {
        self.path = None;
        self.key.clone()
    }
}

impl Drop for StoredBlob {
    fn drop(&mut self) {
        if let Some(path) = self.path.take() {
            let _ = std::fs::remove_file(&path);
            // The clip directory goes too when this was its only file (fails when not empty).
            if let Some(parent) = path.parent() {
                let _ = std::fs::remove_dir(parent);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn persisted_blob_is_deleted_unless_kept() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = Blobs::open(dir.path()).unwrap();
        let clip = ClipId::new();

        let mut temp = blobs.create_temp().await.unwrap();
        temp.write(b"frame bytes").await.unwrap();
        let key = BlobKey::clip_file(clip, "video");
        let stored = temp.persist(&key).await.unwrap();
        assert_eq!(std::fs::read(blobs.path(&key)).unwrap(), b"frame bytes");
        drop(stored); // the transaction failed
        assert!(!blobs.exists(&key));
        assert!(
            !blobs.exists(&BlobKey::clip_dir(clip)),
            "the empty clip dir goes too"
        );

        let mut temp = blobs.create_temp().await.unwrap();
        temp.write(b"kept").await.unwrap();
        temp.persist(&key).await.unwrap().keep();
        assert_eq!(blobs.read_sync(&key).unwrap(), b"kept");
        let tmp_entries = std::fs::read_dir(dir.path().join(TMP_DIR)).unwrap().count();
        assert_eq!(tmp_entries, 0, "no temp file left behind");
    }

    #[tokio::test]
    async fn dropped_upload_leaves_no_temp_file_and_orphans_are_listed_by_age() {
        let dir = tempfile::tempdir().unwrap();
        let blobs = Blobs::open(dir.path()).unwrap();
        let mut temp = blobs.create_temp().await.unwrap();
        temp.write(b"half an upload").await.unwrap();
        let temp_path = temp.path().to_owned();
        drop(temp);
        assert!(!temp_path.exists());

        let clip = ClipId::new();
        blobs
            .put_sync(&BlobKey::frame(clip, 3, "png"), b"png")
            .unwrap();
        assert_eq!(
            blobs.read_sync(&BlobKey::frame(clip, 3, "png")).unwrap(),
            b"png"
        );
        let fresh = blobs.orphan_candidates(Duration::from_secs(3600)).unwrap();
        assert!(
            fresh.clip_dirs.is_empty(),
            "young directories are never candidates"
        );
        let all = blobs.orphan_candidates(Duration::ZERO).unwrap();
        assert_eq!(all.clip_dirs, vec![clip]);
        blobs.remove(&BlobKey::clip_dir(clip)).await.unwrap();
        assert!(!blobs.exists(&BlobKey::clip_dir(clip)));
    }
}
