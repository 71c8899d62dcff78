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
//! Videos are hostile too: `ffprobe` first checks the stream's resolution and duration against
//! the limits, then `ffmpeg` decodes; both run as child processes with an address-space limit
//! (`setrlimit(RLIMIT_AS)` between fork and exec) and are killed when the decode deadline passes,
//! so a decoder bomb costs one failed job, never the worker.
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
/// Environment variable that overrides the ffprobe executable (default: `ffprobe` on PATH).
pub const FFPROBE_ENV: &str = "DASHPOSE_FFPROBE";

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

/// Bounds on one clip's decoded output and on the decoder processes.
#[derive(Debug, Clone)]
pub struct DecodeLimits {
    pub max_frames: usize,
    pub max_frame_bytes: u64,
    pub max_total_bytes: u64,
    /// Wall clock for probing and decoding one clip; the child is killed after it.
    pub timeout: Duration,
    /// Largest frame, pixels (checked from the video stream or each frame file's header).
    pub max_width: u32,
    pub max_height: u32,
    /// Longest video, as ffprobe reports it.
    pub max_duration: Duration,
    /// Address-space limit of each decoder child process, bytes.
    pub max_memory_bytes: u64,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        use crate::config as c;
        Self {
            max_frames: c::DEFAULT_MAX_FRAMES,
            max_frame_bytes: DEFAULT_MAX_FRAME_BYTES,
            max_total_bytes: DEFAULT_MAX_ARCHIVE_BYTES,
            timeout: Duration::from_secs(c::DEFAULT_DECODE_TIMEOUT_SECS),
            max_width: c::DEFAULT_MAX_FRAME_WIDTH,
            max_height: c::DEFAULT_MAX_FRAME_HEIGHT,
            max_duration: Duration::from_secs(c::DEFAULT_MAX_CLIP_SECS),
            max_memory_bytes: c::DEFAULT_DECODE_MEMORY_MIB << 20,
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
    #[error("frame {frame} is {width}x{height} pixels; the limit is {max_width}x{max_height}")]
    FrameTooLarge {
        frame: usize,
        width: u32,
        height: u32,
        max_width: u32,
        max_height: u32,
    },
    #[error("the video is {secs:.1} s long; the limit is {limit} s")]
    TooLong { secs: f64, limit: u64 },
    #[error("the decoder ran out of its {limit_mib} MiB memory limit ({status}): {stderr}")]
    OutOfMemory {
        limit_mib: u64,
        status: String,
        stderr: String,
    },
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
                check_frame_dimensions(&out, k, limits)?;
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
                    check_frame_dimensions(&out, frames.len(), limits)?;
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

/// Checks a frame file's size from its header (no pixels decoded).
pub fn check_frame_dimensions(
    path: &Path,
    frame: usize,
    limits: &DecodeLimits,
) -> Result<(), DecodeError> {
    let reader = image::ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(io_err("open", path))?;
    let (width, height) = reader
        .into_dimensions()
        .map_err(|_| DecodeError::NotAnImage {
            entry: format!("frame {frame}"),
        })?;
    if width > limits.max_width || height > limits.max_height {
        return Err(DecodeError::FrameTooLarge {
            frame,
            width,
            height,
            max_width: limits.max_width,
            max_height: limits.max_height,
        });
    }
    Ok(())
}

/// What a decoder child left behind.
struct ChildOutput {
    status: std::process::ExitStatus,
    stdout: Vec<u8>,
    /// The last [`FFMPEG_STDERR_TAIL`] bytes of its stderr.
    stderr: String,
}

/// Runs a decoder child under the memory limit until it exits or `deadline` passes (then it is
/// killed: [`DecodeError::Timeout`]). stdout and stderr go to files in `scratch`, removed after.
fn run_limited(
    mut cmd: Command,
    name: &str,
    scratch: &Path,
    limits: &DecodeLimits,
    deadline: Instant,
) -> Result<ChildOutput, DecodeError> {
    use std::os::unix::process::CommandExt;
    let out_path = scratch.join(format!("{name}-stdout.log"));
    let err_path = scratch.join(format!("{name}-stderr.log"));
    let out = File::create(&out_path).map_err(io_err("create", &out_path))?;
    let err = File::create(&err_path).map_err(io_err("create", &err_path))?;
    cmd.stdin(Stdio::null()).stdout(out).stderr(err);
    let bytes = libc::rlim_t::try_from(limits.max_memory_bytes).unwrap_or(libc::RLIM_INFINITY);
    // SAFETY: the closure runs in the forked child between fork and exec, where only
    // async-signal-safe calls are allowed. It calls setrlimit(2) (async-signal-safe), reads a
    // plain integer it owns, allocates nothing and takes no lock; `last_os_error` only reads errno.
    unsafe {
        cmd.pre_exec(move || {
            let limit = libc::rlimit {
                rlim_cur: bytes,
                rlim_max: bytes,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &limit) != 0 {
                return Err(io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().map_err(DecodeError::FfmpegMissing)?;
    let status = loop {
        match child.try_wait().map_err(io_err("wait for", &err_path))? {
            Some(status) => break status,
            None if Instant::now() >= deadline => {
                let _ = child.kill();
                let _ = child.wait();
                let _ = std::fs::remove_file(&out_path);
                let _ = std::fs::remove_file(&err_path);
                return Err(DecodeError::Timeout {
                    secs: limits.timeout.as_secs(),
                });
            }
            None => std::thread::sleep(FFMPEG_POLL),
        }
    };
    let stdout = std::fs::read(&out_path).unwrap_or_default();
    let stderr = std::fs::read(&err_path).unwrap_or_default();
    let _ = std::fs::remove_file(&out_path);
    let _ = std::fs::remove_file(&err_path);
    let stderr =
        String::from_utf8_lossy(&stderr[stderr.len().saturating_sub(FFMPEG_STDERR_TAIL)..])
            .trim()
            .to_string();
    Ok(ChildOutput {
        status,
        stdout,
        stderr,
    })
}

/// A failed decoder run: out of memory when the loader or an allocation said so or a signal
/// ended it (what hitting `RLIMIT_AS` looks like), otherwise the decoder's own reason.
fn decoder_failed(output: ChildOutput, limits: &DecodeLimits) -> DecodeError {
    use std::os::unix::process::ExitStatusExt;
    let text = output.stderr.to_ascii_lowercase();
    let memory = text.contains("alloc")
        || text.contains("failed to map")
        || text.contains("out of memory")
        || output.status.signal().is_some();
    if memory {
        DecodeError::OutOfMemory {
            limit_mib: limits.max_memory_bytes >> 20,
            status: output.status.to_string(),
            stderr: output.stderr,
        }
    } else {
        DecodeError::Ffmpeg {
            status: output.status.to_string(),
            stderr: output.stderr,
        }
    }
}

/// The ffprobe executable: `$DASHPOSE_FFPROBE`, else `ffprobe` on PATH.
pub fn ffprobe_program() -> PathBuf {
    std::env::var_os(FFPROBE_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| "ffprobe".into())
}

/// Checks the first video stream's resolution and the duration before anything is decoded.
fn probe_video(
    path: &Path,
    scratch: &Path,
    limits: &DecodeLimits,
    deadline: Instant,
) -> Result<(), DecodeError> {
    let mut cmd = Command::new(ffprobe_program());
    cmd.args(["-v", "error", "-select_streams", "v:0"])
        .args(["-show_entries", "stream=width,height:format=duration"])
        .args(["-of", "json"])
        .arg(path);
    let output = run_limited(cmd, "ffprobe", scratch, limits, deadline)?;
    if !output.status.success() {
        return Err(decoder_failed(output, limits));
    }
    let probe: serde_json::Value =
        serde_json::from_slice(&output.stdout).map_err(|e| DecodeError::Ffmpeg {
            status: "ffprobe output unreadable".into(),
            stderr: e.to_string(),
        })?;
    let stream = &probe["streams"][0];
    let (Some(width), Some(height)) = (stream["width"].as_u64(), stream["height"].as_u64()) else {
        return Err(DecodeError::Ffmpeg {
            status: "no frames decoded".into(),
            stderr: "no video stream".into(),
        });
    };
    let (width, height) = (
        u32::try_from(width).unwrap_or(u32::MAX),
        u32::try_from(height).unwrap_or(u32::MAX),
    );
    if width > limits.max_width || height > limits.max_height {
        return Err(DecodeError::FrameTooLarge {
            frame: 0,
            width,
            height,
            max_width: limits.max_width,
            max_height: limits.max_height,
        });
    }
    // Streams without a container duration (raw MJPEG) are bounded by max_frames instead.
    let duration = probe["format"]["duration"]
        .as_str()
        .and_then(|d| d.parse::<f64>().ok());
    if let Some(secs) = duration.filter(|d| *d > limits.max_duration.as_secs_f64()) {
        return Err(DecodeError::TooLong {
            secs,
            limit: limits.max_duration.as_secs(),
        });
    }
    Ok(())
}

/// The ffmpeg executable: `$DASHPOSE_FFMPEG`, else `ffmpeg` on PATH.
pub fn ffmpeg_program() -> PathBuf {
    std::env::var_os(FFMPEG_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| "ffmpeg".into())
}

/// Decodes the first video stream of `path` into grayscale PNGs in `out_dir` (which must exist),
/// after [`probe_video`] checked its size and duration; both children are killed when
/// `limits.timeout` passes. More frames than `limits.max_frames` is an error, never a silent cut.
pub fn decode_video(
    path: &Path,
    sampling: Sampling,
    out_dir: &Path,
    limits: &DecodeLimits,
) -> Result<Vec<FrameFile>, DecodeError> {
    let deadline = Instant::now() + limits.timeout;
    probe_video(path, out_dir, limits, deadline)?;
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
    let output = run_limited(cmd, "ffmpeg", out_dir, limits, deadline)?;
    let tail = output.stderr.clone();
    if !output.status.success() {
        return Err(decoder_failed(output, limits));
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

    fn ffmpeg_missing() -> bool {
        let missing = Command::new(ffmpeg_program())
            .arg("-version")
            .output()
            .is_err();
        if missing {
            eprintln!("skipping: ffmpeg not installed (scripts/provision.sh installs it)");
        }
        missing
    }

    /// A 64x48 test-pattern MP4 of `secs` seconds at 5 fps, made by ffmpeg itself.
    fn test_video(dir: &Path, secs: u32) -> PathBuf {
        let path = dir.join("clip.mp4");
        let status = Command::new(ffmpeg_program())
            .args(["-loglevel", "error", "-f", "lavfi", "-i"])
            .arg(format!("testsrc=duration={secs}:size=64x48:rate=5"))
            .args(["-pix_fmt", "yuv420p", "-y"])
            .arg(&path)
            .status()
            .expect("ffmpeg");
        assert!(status.success());
        path
    }

    #[test]
    fn decoder_children_are_killed_at_the_deadline() {
        let dir = tempfile::tempdir().unwrap();
        let limits = DecodeLimits {
            timeout: Duration::from_millis(200),
            ..DecodeLimits::default()
        };
        let mut sleeper = Command::new("sleep");
        sleeper.arg("30");
        let started = Instant::now();
        let deadline = started + limits.timeout;
        let err = run_limited(sleeper, "sleep", dir.path(), &limits, deadline)
            .err()
            .expect("killed");
        assert!(matches!(err, DecodeError::Timeout { .. }), "{err}");
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "killed promptly"
        );
    }

    #[test]
    fn decoder_children_run_under_the_address_space_limit() {
        if ffmpeg_missing() {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let video = test_video(dir.path(), 1);
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        // 16 MiB cannot even map ffmpeg's shared libraries: the limit is what stops it.
        let tiny = DecodeLimits {
            max_memory_bytes: 16 << 20,
            ..DecodeLimits::default()
        };
        let err = decode_video(&video, Sampling::All, &out, &tiny).unwrap_err();
        assert!(
            matches!(err, DecodeError::OutOfMemory { limit_mib: 16, .. }),
            "{err}"
        );
        assert!(!err.is_retryable());
        let frames = decode_video(&video, Sampling::All, &out, &DecodeLimits::default()).unwrap();
        assert_eq!(
            frames.len(),
            5,
            "the same clip decodes under the default limit"
        );
    }

    #[test]
    fn videos_over_the_duration_or_resolution_limit_are_refused_before_decoding() {
        if ffmpeg_missing() {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let video = test_video(dir.path(), 2);
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        let short = DecodeLimits {
            max_duration: Duration::from_secs(1),
            ..DecodeLimits::default()
        };
        let err = decode_video(&video, Sampling::All, &out, &short).unwrap_err();
        assert!(
            matches!(err, DecodeError::TooLong { limit: 1, secs } if (secs - 2.0).abs() < 0.3),
            "{err}"
        );
        let narrow = DecodeLimits {
            max_width: 32,
            ..DecodeLimits::default()
        };
        let err = decode_video(&video, Sampling::All, &out, &narrow).unwrap_err();
        assert_eq!(
            err.to_string(),
            "frame 0 is 64x48 pixels; the limit is 32x4320"
        );
        let pngs = std::fs::read_dir(&out).unwrap().count();
        assert_eq!(pngs, 0, "nothing was decoded");
    }

    #[test]
    fn archive_frames_over_the_resolution_limit_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let zip = dir.path().join("clip.zip");
        write_zip(
            &zip,
            &[("000.png", png_bytes(0)), ("001.png", png_bytes(1))],
        );
        let out = dir.path().join("out");
        std::fs::create_dir(&out).unwrap();
        let low = DecodeLimits {
            max_height: 30,
            ..DecodeLimits::default()
        };
        let err = extract_archive(&zip, ClipFormat::Zip, Sampling::All, &out, &low).unwrap_err();
        assert_eq!(
            err.to_string(),
            "frame 0 is 40x36 pixels; the limit is 7680x30"
        );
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
