//! Turning an uploaded clip into numbered frame files: videos (MP4/MOV/MKV/AVI with H.264/H.265/
//! MJPEG) are decoded by an `ffmpeg` child process under a timeout into grayscale PNGs; zip and tar
//! archives of PNG/JPEG frames are unpacked in name order. Synchronous and free of tokio: the
//! worker calls it on a compute thread, the API calls [`inspect_archive`] to refuse a bad archive
//! before anything is stored.
//!
//! Archives are hostile input. Every entry must be a regular file (no links, no devices) whose
//! path stays inside the archive (no `..`, no absolute paths), named `.png`/`.jpg`/`.jpeg`, with
//! PNG/JPEG magic bytes, and no bigger than the limits — checked against the declared size
//! *and* while copying, since a declared size can lie. Directory entries are skipped.
//!
//! Output: `out_dir/000000.png`, `000001.png`, … (`.jpg` for JPEG frames), in order, each with
//! the index of the source frame it came from (the line of a ground-truth `poses.txt`).

use std::fs::File;
use std::io::{self, Read, Write};
use std::path::{Component, Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// Largest single frame file accepted from an archive: a 4K PNG is ~25 MB.
pub const DEFAULT_MAX_FRAME_BYTES: u64 = 64 << 20;
/// Largest total of frame bytes unpacked from one archive.
pub const DEFAULT_MAX_ARCHIVE_BYTES: u64 = 16 << 30;
/// How often the ffmpeg child is polled for exit while the timeout runs.
const FFMPEG_POLL: Duration = Duration::from_millis(20);
/// Bytes of ffmpeg's stderr kept in an error message (its last lines say what broke).
const FFMPEG_STDERR_TAIL: usize = 600;
/// Bytes read from an entry to recognise its image format.
const MAGIC_BYTES: usize = 16;
/// Environment variable that overrides the ffmpeg executable (default: `ffmpeg` on PATH).
pub const FFMPEG_ENV: &str = "DASHPOSE_FFMPEG";

/// What an uploaded clip file is, recognised from its first bytes (never from a client name).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClipFormat {
    Zip,
    Tar,
    /// Anything else is handed to ffmpeg, which recognises MP4/MOV/MKV/AVI (or fails clearly).
    Video,
}

/// Which frames to keep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    All,
    /// Frames 0, n, 2n, …
    EveryNth(u32),
    /// Resample a video to this many frames per second (videos only: archives have no clock).
    Fps(f64),
}

/// Bounds on one clip's decoded output.
#[derive(Debug, Clone)]
pub struct DecodeLimits {
    pub max_frames: usize,
    pub max_frame_bytes: u64,
    pub max_total_bytes: u64,
    pub timeout: Duration,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_frames: 5000,
            max_frame_bytes: DEFAULT_MAX_FRAME_BYTES,
            max_total_bytes: DEFAULT_MAX_ARCHIVE_BYTES,
            timeout: Duration::from_secs(600),
        }
    }
}

/// One decoded frame file.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFile {
    pub path: PathBuf,
    /// Index of the source frame (archive entry in name order, or video frame); `None` when
    /// resampling by fps makes it ill-defined.
    pub source_index: Option<usize>,
}

#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("{action} {path}: {source}")]
    Io {
        action: &'static str,
        path: String,
        source: io::Error,
    },
    #[error("the archive cannot be read: {0}")]
    Zip(#[from] zip::result::ZipError),
    #[error("archive entry `{entry}` has an unsafe path (absolute or containing `..`)")]
    UnsafePath { entry: String },
    #[error(
        "archive entry `{entry}` is a link or special file; only regular image files are allowed"
    )]
    NotAFile { entry: String },
    #[error("archive entry `{entry}` is not a PNG or JPEG image")]
    NotAnImage { entry: String },
    #[error("archive entry `{entry}` is {size} bytes; the limit per frame is {limit}")]
    EntryTooLarge {
        entry: String,
        size: u64,
        limit: u64,
    },
    #[error("the archive unpacks to more than {limit} bytes")]
    ArchiveTooLarge { limit: u64 },
    #[error("the clip has more than {limit} frames after sampling")]
    TooManyFrames { limit: usize },
    #[error("the clip contains no frames")]
    NoFrames,
    #[error("sampling by fps needs a video; use every_nth for frame archives")]
    FpsOnArchive,
    #[error("ffmpeg is not installed or not runnable ({0}); run scripts/provision.sh")]
    FfmpegMissing(io::Error),
    #[error("ffmpeg could not decode the video ({status}): {stderr}")]
    Ffmpeg { status: String, stderr: String },
    #[error("decoding took longer than {secs} s and was stopped")]
    Timeout { secs: u64 },
}

impl DecodeError {
    /// Only IO trouble on our side may go away on retry; a bad clip stays bad.
    pub fn is_retryable(&self) -> bool {
        matches!(self, DecodeError::Io { .. } | DecodeError::FfmpegMissing(_))
    }
}

fn io_err<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(io::Error) -> DecodeError + 'a {
    move |source| DecodeError::Io {
        action,
        path: path.display().to_string(),
        source,
    }
}

/// Recognises zip (`PK\x03\x04`, or the empty-archive `PK\x05\x06`) and POSIX tar (`ustar` at
/// byte 257); everything else is treated as video.
pub fn sniff_format(path: &Path) -> Result<ClipFormat, DecodeError> {
    let mut head = [0u8; 265];
    let mut file = File::open(path).map_err(io_err("open", path))?;
    let mut n = 0;
    while n < head.len() {
        match file.read(&mut head[n..]).map_err(io_err("read", path))? {
            0 => break,
            k => n += k,
        }
    }
    let head = &head[..n];
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        Ok(ClipFormat::Zip)
    } else if head.len() >= 262 && &head[257..262] == b"ustar" {
        Ok(ClipFormat::Tar)
    } else {
        Ok(ClipFormat::Video)
    }
}

/// Kinds of archive entries, as far as the checks care.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EntryKind {
    File,
    Dir,
    Other,
}

/// Image extension of an accepted entry, kept for the output file name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ImageExt {
    Png,
    Jpeg,
}

impl ImageExt {
    fn as_str(self) -> &'static str {
        match self {
            ImageExt::Png => "png",
            ImageExt::Jpeg => "jpg",
        }
    }
}

/// The checks every entry passes before a byte of it is written: `Ok(None)` skips directories.
fn check_entry(
    name: &str,
    kind: EntryKind,
    declared: u64,
    limits: &DecodeLimits,
) -> Result<Option<ImageExt>, DecodeError> {
    let path = Path::new(name);
    let safe = path
        .components()
        .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if !safe || name.contains('\\') {
        return Err(DecodeError::UnsafePath {
            entry: name.to_string(),
        });
    }
    match kind {
        EntryKind::Dir => return Ok(None),
        EntryKind::Other => {
            return Err(DecodeError::NotAFile {
                entry: name.to_string(),
            })
        }
        EntryKind::File => {}
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let ext = match ext.as_deref() {
        Some("png") => ImageExt::Png,
        Some("jpg" | "jpeg") => ImageExt::Jpeg,
        _ => {
            return Err(DecodeError::NotAnImage {
                entry: name.to_string(),
            })
        }
    };
    if declared > limits.max_frame_bytes {
        return Err(DecodeError::EntryTooLarge {
            entry: name.to_string(),
            size: declared,
            limit: limits.max_frame_bytes,
        });
    }
    Ok(Some(ext))
}

/// One accepted entry of an archive listing.
#[derive(Debug, Clone)]
struct Entry {
    name: String,
    ext: ImageExt,
    /// Zip: index in the central directory; tar: position in the stream.
    index: usize,
    declared: u64,
}

fn zip_kind(file: &zip::read::ZipFile<'_, File>) -> EntryKind {
    // S_IFMT bits of the unix mode, when the archiver recorded one: only regular files pass.
    const S_IFMT: u32 = 0o170000;
    const S_IFREG: u32 = 0o100000;
    if file.is_dir() {
        EntryKind::Dir
    } else if file.is_symlink() {
        EntryKind::Other
    } else {
        match file.unix_mode() {
            Some(mode) if mode & S_IFMT != 0 && mode & S_IFMT != S_IFREG => EntryKind::Other,
            _ => EntryKind::File,
        }
    }
}

fn list_zip(path: &Path, limits: &DecodeLimits) -> Result<Vec<Entry>, DecodeError> {
    let file = File::open(path).map_err(io_err("open", path))?;
    let mut archive = zip::ZipArchive::new(file)?;
    let mut entries = Vec::new();
    for index in 0..archive.len() {
        let file = archive.by_index_raw(index)?;
        if let Some(ext) = check_entry(file.name(), zip_kind(&file), file.size(), limits)? {
            entries.push(Entry {
                name: file.name().to_string(),
                ext,
                index,
                declared: file.size(),
            });
        }
    }
    Ok(entries)
}

fn tar_kind(kind: tar::EntryType) -> EntryKind {
    match kind {
        tar::EntryType::Regular | tar::EntryType::Continuous => EntryKind::File,
        tar::EntryType::Directory => EntryKind::Dir,
        _ => EntryKind::Other,
    }
}

/// Walks a tar archive, checking each entry and handing accepted ones to `accept`.
fn walk_tar(
    path: &Path,
    limits: &DecodeLimits,
    mut accept: impl FnMut(Entry, &mut dyn Read) -> Result<(), DecodeError>,
) -> Result<(), DecodeError> {
    let file = File::open(path).map_err(io_err("open", path))?;
    let mut archive = tar::Archive::new(file);
    let entries = archive.entries().map_err(io_err("read tar", path))?;
    for (index, entry) in entries.enumerate() {
        let mut entry = entry.map_err(io_err("read tar", path))?;
        let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
        // PAX/GNU extension headers are consumed by the tar crate; what remains is real entries.
        let kind = tar_kind(entry.header().entry_type());
        let declared = entry.size();
        if let Some(ext) = check_entry(&name, kind, declared, limits)? {
            accept(
                Entry {
                    name,
                    ext,
                    index,
                    declared,
                },
                &mut entry,
            )?;
        }
    }
    Ok(())
}

/// Checks the total of declared sizes and the frame count (before sampling) of a listing.
fn check_totals(entries: &[Entry], limits: &DecodeLimits) -> Result<(), DecodeError> {
    let total: u64 = entries
        .iter()
        .map(|e| e.declared)
        .fold(0, u64::saturating_add);
    if total > limits.max_total_bytes {
        return Err(DecodeError::ArchiveTooLarge {
            limit: limits.max_total_bytes,
        });
    }
    if entries.is_empty() {
        return Err(DecodeError::NoFrames);
    }
    Ok(())
}

/// Validates a frame archive without unpacking it and returns its number of frames (before
/// sampling). Cheap for zip (central directory only); tar is read through once.
pub fn inspect_archive(
    path: &Path,
    format: ClipFormat,
    limits: &DecodeLimits,
) -> Result<usize, DecodeError> {
    let entries = match format {
        ClipFormat::Zip => list_zip(path, limits)?,
        ClipFormat::Tar => {
            let mut entries = Vec::new();
            walk_tar(path, limits, |e, _| {
                entries.push(e);
                Ok(())
            })?;
            entries
        }
        ClipFormat::Video => return Ok(0),
    };
    check_totals(&entries, limits)?;
    Ok(entries.len())
}

/// Indices (in sorted order) kept by a sampling, or an error when it does not apply to archives.
fn sampled_positions(count: usize, sampling: Sampling) -> Result<Vec<usize>, DecodeError> {
    match sampling {
        Sampling::All => Ok((0..count).collect()),
        Sampling::EveryNth(n) => Ok((0..count).step_by(n.max(1) as usize).collect()),
        Sampling::Fps(_) => Err(DecodeError::FpsOnArchive),
    }
}

/// Copies at most `limit` bytes of `reader` into `path`, checking the image magic on the way; more
/// bytes than the limit (a lying declared size) is an error.
fn copy_frame(
    reader: &mut dyn Read,
    path: &Path,
    entry: &str,
    limit: u64,
) -> Result<u64, DecodeError> {
    let mut head = [0u8; MAGIC_BYTES];
    let mut n = 0;
    while n < MAGIC_BYTES {
        match reader
            .read(&mut head[n..])
            .map_err(io_err("read entry", path))?
        {
            0 => break,
            k => n += k,
        }
    }
    if !matches!(
        image::guess_format(&head[..n]),
        Ok(image::ImageFormat::Png | image::ImageFormat::Jpeg)
    ) {
        return Err(DecodeError::NotAnImage {
            entry: entry.to_string(),
        });
    }
    let mut out = File::create(path).map_err(io_err("create", path))?;
    out.write_all(&head[..n]).map_err(io_err("write", path))?;
    let copied = io::copy(&mut reader.take(limit + 1 - n as u64), &mut out)
        .map_err(io_err("write", path))?
        + n as u64;
    if copied > limit {
        return Err(DecodeError::EntryTooLarge {
            entry: entry.to_string(),
            size: copied,
            limit,
        });
    }
    Ok(copied)
}

fn frame_path(out_dir: &Path, k: usize, ext: ImageExt) -> PathBuf {
    out_dir.join(format!("{k:06}.{}", ext.as_str()))
}

/// Unpacks a zip or tar archive of frames into `out_dir` (which must exist), sorted by entry name,
/// keeping the sampled ones. Every entry is checked as [`inspect_archive`] does, plus its magic.
pub fn extract_archive(
    path: &Path,
    format: ClipFormat,
    sampling: Sampling,
    out_dir: &Path,
    limits: &DecodeLimits,
) -> Result<Vec<FrameFile>, DecodeError> {
    let mut total = 0u64;
    let mut add = |n: u64| {
        total += n;
        if total > limits.max_total_bytes {
            Err(DecodeError::ArchiveTooLarge {
                limit: limits.max_total_bytes,
            })
        } else {
            Ok(())
        }
    };
    match format {
        ClipFormat::Zip => {
            let mut entries = list_zip(path, limits)?;
            check_totals(&entries, limits)?;
            entries.sort_by(|a, b| a.name.cmp(&b.name));
            let keep = sampled_positions(entries.len(), sampling)?;
            check_frame_count(keep.len(), limits)?;
            let file = File::open(path).map_err(io_err("open", path))?;
            let mut archive = zip::ZipArchive::new(file)?;
            let mut frames = Vec::with_capacity(keep.len());
            for (k, &pos) in keep.iter().enumerate() {
                let entry = &entries[pos];
                let mut reader = archive.by_index(entry.index)?;
                let out = frame_path(out_dir, k, entry.ext);
                add(copy_frame(
                    &mut reader,
                    &out,
                    &entry.name,
                    limits.max_frame_bytes,
                )?)?;
                frames.push(FrameFile {
                    path: out,
                    source_index: Some(pos),
                });
            }
            Ok(frames)
        }
        ClipFormat::Tar => {
            // A tar stream cannot seek: unpack every entry under a staging name, then keep and
            // rename the sampled ones in name order.
            let mut staged = Vec::new();
            walk_tar(path, limits, |entry, reader| {
                let tmp = out_dir.join(format!("staged-{:08}", entry.index));
                add(copy_frame(
                    reader,
                    &tmp,
                    &entry.name,
                    limits.max_frame_bytes,
                )?)?;
                staged.push((entry, tmp));
                Ok(())
            })?;
            if staged.is_empty() {
                return Err(DecodeError::NoFrames);
            }
            staged.sort_by(|a, b| a.0.name.cmp(&b.0.name));
            let keep = sampled_positions(staged.len(), sampling)?;
            check_frame_count(keep.len(), limits)?;
            let mut frames = Vec::with_capacity(keep.len());
            let mut next = keep.iter().copied().peekable();
            for (pos, (entry, tmp)) in staged.iter().enumerate() {
                if next.peek() == Some(&pos) {
                    next.next();
                    let out = frame_path(out_dir, frames.len(), entry.ext);
                    std::fs::rename(tmp, &out).map_err(io_err("rename", &out))?;
                    frames.push(FrameFile {
                        path: out,
                        source_index: Some(pos),
                    });
                } else {
                    std::fs::remove_file(tmp).map_err(io_err("remove", tmp))?;
                }
            }
            Ok(frames)
        }
        ClipFormat::Video => Err(DecodeError::NotAnImage {
            entry: path.display().to_string(),
        }),
    }
}

fn check_frame_count(count: usize, limits: &DecodeLimits) -> Result<(), DecodeError> {
    if count == 0 {
        Err(DecodeError::NoFrames)
    } else if count > limits.max_frames {
        Err(DecodeError::TooManyFrames {
            limit: limits.max_frames,
        })
    } else {
        Ok(())
    }
}

/// The ffmpeg executable: `$DASHPOSE_FFMPEG`, else `ffmpeg` on PATH.
pub fn ffmpeg_program() -> PathBuf {
    std::env::var_os(FFMPEG_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| "ffmpeg".into())
}

/// Decodes the first video stream of `path` into grayscale PNGs in `out_dir` (which must exist),
/// killing ffmpeg when `limits.timeout` passes. More frames than `limits.max_frames` is an error,
/// never a silent cut.
pub fn decode_video(
    path: &Path,
    sampling: Sampling,
    out_dir: &Path,
    limits: &DecodeLimits,
) -> Result<Vec<FrameFile>, DecodeError> {
    let mut cmd = Command::new(ffmpeg_program());
    cmd.args(["-nostdin", "-hide_banner", "-loglevel", "error", "-i"])
        .arg(path)
        .args(["-map", "0:v:0", "-an", "-sn", "-dn"]);
    match sampling {
        Sampling::All => {
            cmd.args(["-fps_mode", "passthrough"]);
        }
        Sampling::EveryNth(n) => {
            cmd.args(["-vf", &format!("select=not(mod(n\\,{}))", n.max(1))]);
            cmd.args(["-fps_mode", "vfr"]);
        }
        Sampling::Fps(fps) => {
            cmd.args(["-vf", &format!("fps={fps}")]);
        }
    }
    // One frame past the limit, so that "too many" is detected rather than silently truncated.
    cmd.args([
        "-pix_fmt",
        "gray",
        "-frames:v",
        &(limits.max_frames + 1).to_string(),
    ])
    .args(["-f", "image2", "-start_number", "0"])
    .arg(out_dir.join("%06d.png"));
    let log_path = out_dir.join("ffmpeg-stderr.log");
    let log = File::create(&log_path).map_err(io_err("create", &log_path))?;
    cmd.stdin(Stdio::null()).stdout(Stdio::null()).stderr(log);
    let mut child = cmd.spawn().map_err(DecodeError::FfmpegMissing)?;
    let deadline = Instant::now() + limits.timeout;
    let status = loop {
        match child
            .try_wait()
            .map_err(io_err("wait for ffmpeg on", path))?
        {
            Some(status) => break status,
            None if Instant::now() >= deadline => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(DecodeError::Timeout {
                    secs: limits.timeout.as_secs(),
                });
            }
            None => std::thread::sleep(FFMPEG_POLL),
        }
    };
    let stderr = std::fs::read(&log_path).unwrap_or_default();
    let _ = std::fs::remove_file(&log_path);
    let tail = String::from_utf8_lossy(&stderr[stderr.len().saturating_sub(FFMPEG_STDERR_TAIL)..])
        .trim()
        .to_string();
    if !status.success() {
        return Err(DecodeError::Ffmpeg {
            status: status.to_string(),
            stderr: tail,
        });
    }
    let mut names: Vec<PathBuf> = std::fs::read_dir(out_dir)
        .map_err(io_err("list", out_dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "png"))
        .collect();
    names.sort();
    if names.is_empty() {
        return Err(DecodeError::Ffmpeg {
            status: "no frames decoded".into(),
            stderr: if tail.is_empty() {
                "no video stream".into()
            } else {
                tail
            },
        });
    }
    check_frame_count(names.len(), limits)?;
    let step = match sampling {
        Sampling::All => Some(1),
        Sampling::EveryNth(n) => Some(n.max(1) as usize),
        Sampling::Fps(_) => None,
    };
    Ok(names
        .into_iter()
        .enumerate()
        .map(|(k, path)| FrameFile {
            path,
            source_index: step.map(|s| k * s),
        })
        .collect())
}

/// Decodes any clip: archives are unpacked, everything else goes through ffmpeg.
pub fn decode_clip(
    path: &Path,
    sampling: Sampling,
    out_dir: &Path,
    limits: &DecodeLimits,
) -> Result<Vec<FrameFile>, DecodeError> {
    match sniff_format(path)? {
        ClipFormat::Video => decode_video(path, sampling, out_dir, limits),
        format => extract_archive(path, format, sampling, out_dir, limits),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    fn png_bytes(seed: u8) -> Vec<u8> {
        let img =
            image::GrayImage::from_fn(40, 36, |x, y| image::Luma([(x as u8) ^ (y as u8) ^ seed]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    fn write_zip(path: &Path, entries: &[(&str, Vec<u8>)]) {
        let mut zip = zip::ZipWriter::new(File::create(path).unwrap());
        let opts = zip::write::SimpleFileOptions::default();
        for (name, data) in entries {
            zip.start_file(*name, opts).unwrap();
            zip.write_all(data).unwrap();
        }
        zip.finish().unwrap();
    }

    fn write_tar(path: &Path, entries: &[(&str, Vec<u8>)]) {
        let mut tar = tar::Builder::new(File::create(path).unwrap());
        for (name, data) in entries {
            let mut h = tar::Header::new_gnu();
            h.set_size(data.len() as u64);
            h.set_mode(0o644);
            h.set_cksum();
            tar.append_data(&mut h, name, data.as_slice()).unwrap();
        }
        tar.finish().unwrap();
    }

    #[test]
    fn zip_frames_come_out_sorted_by_name_and_sampled() {
        let dir = tempfile::tempdir().unwrap();
        let zip = dir.path().join("clip.zip");
        // Written out of order: the output order must follow names, not archive order.
        write_zip(
            &zip,
            &[
                ("f/002.png", png_bytes(2)),
                ("f/000.png", png_bytes(0)),
                ("f/001.png", png_bytes(1)),
            ],
        );
        assert_eq!(sniff_format(&zip).unwrap(), ClipFormat::Zip);
        assert_eq!(
            inspect_archive(&zip, ClipFormat::Zip, &DecodeLimits::default()).unwrap(),
            3
        );
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        let frames = extract_archive(
            &zip,
            ClipFormat::Zip,
            Sampling::EveryNth(2),
            &out,
            &DecodeLimits::default(),
        )
        .unwrap();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[1].source_index, Some(2));
        assert_eq!(std::fs::read(&frames[1].path).unwrap(), png_bytes(2));
    }

    #[test]
    fn tar_frames_come_out_sorted_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let tar = dir.path().join("clip.tar");
        write_tar(&tar, &[("b.png", png_bytes(1)), ("a.png", png_bytes(0))]);
        assert_eq!(sniff_format(&tar).unwrap(), ClipFormat::Tar);
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        let frames = extract_archive(
            &tar,
            ClipFormat::Tar,
            Sampling::All,
            &out,
            &DecodeLimits::default(),
        )
        .unwrap();
        assert_eq!(frames.len(), 2);
        assert_eq!(std::fs::read(&frames[0].path).unwrap(), png_bytes(0));
        assert_eq!(
            std::fs::read_dir(&out).unwrap().count(),
            2,
            "no staging files left behind"
        );
    }

    #[test]
    fn zip_with_parent_path_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let zip = dir.path().join("evil.zip");
        write_zip(&zip, &[("../escape.png", png_bytes(0))]);
        let err = inspect_archive(&zip, ClipFormat::Zip, &DecodeLimits::default()).unwrap_err();
        assert!(matches!(err, DecodeError::UnsafePath { .. }), "{err}");
    }

    #[test]
    fn non_image_entries_are_refused_by_name_and_by_magic() {
        let dir = tempfile::tempdir().unwrap();
        let zip = dir.path().join("a.zip");
        write_zip(
            &zip,
            &[("000.png", png_bytes(0)), ("notes.txt", b"hello".to_vec())],
        );
        let err = inspect_archive(&zip, ClipFormat::Zip, &DecodeLimits::default()).unwrap_err();
        assert!(
            matches!(err, DecodeError::NotAnImage { ref entry } if entry == "notes.txt"),
            "{err}"
        );
        // A `.png` name over text content passes the listing but not the unpacking.
        write_zip(&zip, &[("000.png", b"not an image at all".to_vec())]);
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        let err = extract_archive(
            &zip,
            ClipFormat::Zip,
            Sampling::All,
            &out,
            &DecodeLimits::default(),
        )
        .unwrap_err();
        assert!(matches!(err, DecodeError::NotAnImage { .. }), "{err}");
    }

    #[test]
    fn oversized_entries_are_refused_before_and_during_copy() {
        let dir = tempfile::tempdir().unwrap();
        let tar = dir.path().join("big.tar");
        write_tar(&tar, &[("000.png", png_bytes(0))]);
        let tiny = DecodeLimits {
            max_frame_bytes: 10,
            ..DecodeLimits::default()
        };
        let err = inspect_archive(&tar, ClipFormat::Tar, &tiny).unwrap_err();
        assert!(matches!(err, DecodeError::EntryTooLarge { .. }), "{err}");
        // A reader longer than its allowance is cut and refused, whatever was declared.
        let mut long = Cursor::new(png_bytes(0));
        let err = copy_frame(&mut long, &dir.path().join("x.png"), "x", 20).unwrap_err();
        assert!(matches!(err, DecodeError::EntryTooLarge { .. }), "{err}");
    }

    #[test]
    fn tar_symlink_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let tar_path = dir.path().join("link.tar");
        let mut tar = tar::Builder::new(File::create(&tar_path).unwrap());
        let mut h = tar::Header::new_gnu();
        h.set_entry_type(tar::EntryType::Symlink);
        h.set_size(0);
        tar.append_link(&mut h, "000.png", "/etc/passwd").unwrap();
        tar.finish().unwrap();
        drop(tar);
        let err =
            inspect_archive(&tar_path, ClipFormat::Tar, &DecodeLimits::default()).unwrap_err();
        assert!(matches!(err, DecodeError::NotAFile { .. }), "{err}");
    }

    #[test]
    fn fps_sampling_of_an_archive_is_an_error() {
        assert!(matches!(
            sampled_positions(3, Sampling::Fps(5.0)),
            Err(DecodeError::FpsOnArchive)
        ));
    }

    #[test]
    fn garbage_video_fails_with_ffmpeg_reason() {
        if Command::new(ffmpeg_program())
            .arg("-version")
            .output()
            .is_err()
        {
            eprintln!("skipping: ffmpeg not installed (scripts/provision.sh installs it)");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let clip = dir.path().join("clip.bin");
        std::fs::write(&clip, vec![0x42u8; 4096]).unwrap();
        let err =
            decode_clip(&clip, Sampling::All, dir.path(), &DecodeLimits::default()).unwrap_err();
        assert!(matches!(err, DecodeError::Ffmpeg { .. }), "{err}");
    }
}
