//! Just enough ISO-BMFF (MP4/MOV) to find timed metadata tracks and read their samples: box
//! headers, `moov/mvhd` (creation time),
//! `moov/trak/mdia/{mdhd,hdlr,minf/stbl/{stsd,stts,stsc,stsz,stco,co64}}`. The `moov`
//! box is read whole (bounded by [`MAX_MOOV_BYTES`]); samples are read one by one with seeks, so
//! a multi-gigabyte clip is never held in memory.

use std::io::{Read, Seek, SeekFrom};

use super::TelemetryError;

/// Largest `moov` box read into memory (an hour of 60 fps video has a `moov` of a few MiB).
pub const MAX_MOOV_BYTES: u64 = 64 << 20;
/// Largest single metadata sample (a GPMF payload is ~10 KiB per second).
pub const MAX_SAMPLE_BYTES: u32 = 16 << 20;
/// Most samples one track may declare (a day of 1 Hz payloads, with margin).
pub const MAX_SAMPLES: usize = 1 << 20;

fn malformed(what: impl Into<String>) -> TelemetryError {
    TelemetryError::Malformed { what: what.into() }
}

/// A big-endian cursor over a byte slice; every read is bounds-checked.
#[derive(Debug, Clone, Copy)]
pub struct Be<'a> {
    pub bytes: &'a [u8],
    pub pos: usize,
}

impl<'a> Be<'a> {
    pub fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, pos: 0 }
    }

    pub fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], TelemetryError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| malformed(format!("{what}: truncated at byte {}", self.pos)))?;
        let out = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    pub fn u8(&mut self, what: &str) -> Result<u8, TelemetryError> {
        Ok(self.take(1, what)?[0])
    }

    pub fn u16(&mut self, what: &str) -> Result<u16, TelemetryError> {
        let b = self.take(2, what)?;
        Ok(u16::from_be_bytes([b[0], b[1]]))
    }

    pub fn u32(&mut self, what: &str) -> Result<u32, TelemetryError> {
        let b = self.take(4, what)?;
        Ok(u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }

    pub fn u64(&mut self, what: &str) -> Result<u64, TelemetryError> {
        let b = self.take(8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_be_bytes(a))
    }

    pub fn fourcc(&mut self, what: &str) -> Result<[u8; 4], TelemetryError> {
        let b = self.take(4, what)?;
        Ok([b[0], b[1], b[2], b[3]])
    }

    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }
}

/// A box: its type and its body.
pub type Mp4Box<'a> = ([u8; 4], &'a [u8]);

/// The boxes directly inside `bytes`.
pub fn children(bytes: &[u8]) -> Result<Vec<Mp4Box<'_>>, TelemetryError> {
    let mut out = Vec::new();
    let mut c = Be::new(bytes);
    while c.remaining() >= 8 {
        let start = c.pos;
        let size = u64::from(c.u32("box size")?);
        let kind = c.fourcc("box type")?;
        let size = match size {
            1 => c.u64("box large size")?,
            0 => (bytes.len() - start) as u64,
            s => s,
        };
        let header = (c.pos - start) as u64;
        if size < header {
            return Err(malformed(format!(
                "box {} of size {size}",
                fourcc_str(&kind)
            )));
        }
        let body = c.take((size - header) as usize, "box body")?;
        out.push((kind, body));
    }
    Ok(out)
}

pub fn fourcc_str(k: &[u8; 4]) -> String {
    k.iter()
        .map(|&b| if b.is_ascii_graphic() { b as char } else { '?' })
        .collect()
}

fn child<'a>(bytes: &'a [u8], kind: &[u8; 4]) -> Result<Option<&'a [u8]>, TelemetryError> {
    Ok(children(bytes)?
        .into_iter()
        .find(|(k, _)| k == kind)
        .map(|(_, b)| b))
}

/// A timed track's samples: where each is in the file and when it plays.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Handler type (`meta`, `vide`, `soun`, `camm`, …).
    pub handler: [u8; 4],
    /// Sample entry format (`gpmd`, `camm`, `avc1`, …).
    pub format: [u8; 4],
    pub timescale: u32,
    pub samples: Vec<Sample>,
}

/// One sample of a track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    pub offset: u64,
    pub size: u32,
    /// Start and duration, seconds from the track's start.
    pub start_s: f64,
    pub duration_s: f64,
}

/// Finds the `moov` box of the file and returns its body.
pub fn read_moov<R: Read + Seek>(file: &mut R) -> Result<Vec<u8>, TelemetryError> {
    let len = file.seek(SeekFrom::End(0))?;
    let mut pos = 0u64;
    while pos + 8 <= len {
        file.seek(SeekFrom::Start(pos))?;
        let mut header = [0u8; 16];
        file.read_exact(&mut header[..8])?;
        let mut size = u64::from(u32::from_be_bytes([
            header[0], header[1], header[2], header[3],
        ]));
        let kind = [header[4], header[5], header[6], header[7]];
        let mut header_len = 8;
        if size == 1 {
            file.read_exact(&mut header[8..16])?;
            let mut a = [0u8; 8];
            a.copy_from_slice(&header[8..16]);
            size = u64::from_be_bytes(a);
            header_len = 16;
        } else if size == 0 {
            size = len - pos;
        }
        if size < header_len {
            return Err(malformed(format!(
                "top-level box of size {size} at byte {pos}"
            )));
        }
        if pos == 0
            && !matches!(
                &kind,
                b"ftyp" | b"moov" | b"mdat" | b"free" | b"wide" | b"skip"
            )
        {
            return Err(TelemetryError::NotMp4);
        }
        if &kind == b"moov" {
            let body = size - header_len;
            if body > MAX_MOOV_BYTES {
                return Err(malformed(format!(
                    "moov of {body} bytes (limit {MAX_MOOV_BYTES})"
                )));
            }
            let mut out = vec![0u8; body as usize];
            file.read_exact(&mut out)?;
            return Ok(out);
        }
        pos = pos.saturating_add(size);
    }
    if pos > 0 {
        // Valid boxes but no `moov` (written last by most cameras): an unfinished file.
        return Err(malformed(
            "no moov box: the file is truncated or was never finished",
        ));
    }
    Err(TelemetryError::NotMp4)
}

/// `mvhd` creation time: seconds since 1904-01-01 (as written; many cameras use local time).
pub fn creation_time(moov: &[u8]) -> Option<u64> {
    let mvhd = child(moov, b"mvhd").ok()??;
    let mut c = Be::new(mvhd);
    let version = c.u8("mvhd version").ok()?;
    c.take(3, "mvhd flags").ok()?;
    if version == 1 {
        c.u64("mvhd creation").ok()
    } else {
        c.u32("mvhd creation").ok().map(u64::from)
    }
}

/// Every track of a `moov` body.
pub fn tracks(moov: &[u8]) -> Result<Vec<Track>, TelemetryError> {
    let mut out = Vec::new();
    for (kind, trak) in children(moov)? {
        if &kind != b"trak" {
            continue;
        }
        let Some(mdia) = child(trak, b"mdia")? else {
            continue;
        };
        let (Some(mdhd), Some(hdlr)) = (child(mdia, b"mdhd")?, child(mdia, b"hdlr")?) else {
            continue;
        };
        let timescale = {
            let mut c = Be::new(mdhd);
            let version = c.u8("mdhd version")?;
            c.take(3, "mdhd flags")?;
            c.take(if version == 1 { 16 } else { 8 }, "mdhd times")?;
            c.u32("mdhd timescale")?
        };
        if timescale == 0 {
            return Err(malformed("mdhd timescale 0"));
        }
        let handler = {
            let mut c = Be::new(hdlr);
            c.take(8, "hdlr header")?;
            c.fourcc("hdlr handler")?
        };
        let Some(stbl) = child(mdia, b"minf")?
            .map(|minf| child(minf, b"stbl"))
            .transpose()?
            .flatten()
        else {
            continue;
        };
        let format = match child(stbl, b"stsd")? {
            Some(stsd) => {
                let mut c = Be::new(stsd);
                c.take(8, "stsd header")?;
                c.u32("stsd entry size")?;
                c.fourcc("stsd format")?
            }
            None => continue,
        };
        let samples = samples_of(stbl, timescale)?;
        out.push(Track {
            handler,
            format,
            timescale,
            samples,
        });
    }
    Ok(out)
}

fn full_box<'a>(body: &'a [u8], what: &str) -> Result<Be<'a>, TelemetryError> {
    let mut c = Be::new(body);
    c.take(4, what)?;
    Ok(c)
}

fn count(c: &mut Be<'_>, what: &str) -> Result<usize, TelemetryError> {
    let n = c.u32(what)? as usize;
    if n > MAX_SAMPLES {
        return Err(malformed(format!("{what} {n} (limit {MAX_SAMPLES})")));
    }
    Ok(n)
}

/// Sample positions and times from the sample table.
fn samples_of(stbl: &[u8], timescale: u32) -> Result<Vec<Sample>, TelemetryError> {
    let need = |kind: &[u8; 4]| -> Result<&[u8], TelemetryError> {
        child(stbl, kind)?.ok_or_else(|| malformed(format!("stbl without {}", fourcc_str(kind))))
    };
    // Sizes.
    let mut c = full_box(need(b"stsz")?, "stsz")?;
    let uniform = c.u32("stsz sample size")?;
    let n = count(&mut c, "stsz sample count")?;
    let sizes: Vec<u32> = if uniform != 0 {
        vec![uniform; n]
    } else {
        (0..n)
            .map(|_| c.u32("stsz entry"))
            .collect::<Result<_, _>>()?
    };
    // Chunk offsets.
    let chunk_offsets: Vec<u64> = if let Some(stco) = child(stbl, b"stco")? {
        let mut c = full_box(stco, "stco")?;
        let n = count(&mut c, "stco count")?;
        (0..n)
            .map(|_| c.u32("stco entry").map(u64::from))
            .collect::<Result<_, _>>()?
    } else {
        let mut c = full_box(need(b"co64")?, "co64")?;
        let n = count(&mut c, "co64 count")?;
        (0..n)
            .map(|_| c.u64("co64 entry"))
            .collect::<Result<_, _>>()?
    };
    // Samples per chunk: runs of (first_chunk, samples_per_chunk).
    let mut c = full_box(need(b"stsc")?, "stsc")?;
    let runs = count(&mut c, "stsc count")?;
    let mut stsc = Vec::with_capacity(runs);
    for _ in 0..runs {
        let first = c.u32("stsc first chunk")?;
        let per = c.u32("stsc samples per chunk")?;
        c.u32("stsc description")?;
        stsc.push((first.max(1) as usize, per as usize));
    }
    let mut offsets = Vec::with_capacity(n);
    'chunks: for (chunk, &chunk_offset) in chunk_offsets.iter().enumerate() {
        let per = stsc
            .iter()
            .rev()
            .find(|(first, _)| *first <= chunk + 1)
            .map_or(0, |&(_, per)| per);
        let mut at = chunk_offset;
        for _ in 0..per {
            let Some(&size) = sizes.get(offsets.len()) else {
                break 'chunks;
            };
            offsets.push(at);
            at = at.saturating_add(u64::from(size));
        }
    }
    if offsets.len() != n {
        return Err(malformed(format!(
            "chunk table places {} of {n} samples",
            offsets.len()
        )));
    }
    // Durations: runs of (count, delta).
    let mut c = full_box(need(b"stts")?, "stts")?;
    let runs = count(&mut c, "stts count")?;
    let mut durations = Vec::with_capacity(n);
    for _ in 0..runs {
        let k = c.u32("stts sample count")? as usize;
        let delta = c.u32("stts delta")?;
        for _ in 0..k.min(n.saturating_sub(durations.len())) {
            durations.push(delta);
        }
    }
    durations.resize(n, durations.last().copied().unwrap_or(0));
    let scale = f64::from(timescale);
    let mut t = 0u64;
    Ok((0..n)
        .map(|i| {
            let s = Sample {
                offset: offsets[i],
                size: sizes[i],
                start_s: t as f64 / scale,
                duration_s: f64::from(durations[i]) / scale,
            };
            t += u64::from(durations[i]);
            s
        })
        .collect())
}

/// Reads one sample's bytes into `buffer` (reused across samples).
pub fn read_sample<R: Read + Seek>(
    file: &mut R,
    sample: &Sample,
    buffer: &mut Vec<u8>,
) -> Result<(), TelemetryError> {
    if sample.size > MAX_SAMPLE_BYTES {
        return Err(malformed(format!(
            "sample of {} bytes (limit {MAX_SAMPLE_BYTES})",
            sample.size
        )));
    }
    buffer.resize(sample.size as usize, 0);
    file.seek(SeekFrom::Start(sample.offset))?;
    file.read_exact(buffer)?;
    Ok(())
}
