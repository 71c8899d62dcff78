//! GoPro GPMF (the `gpmd` track): KLV payloads, one per track sample (about a second each).
//! Each KLV is a 4-byte key, a 1-byte type, a 1-byte structure size and a 2-byte repeat count,
//! big-endian, data padded to 4 bytes; type 0 nests (`DEVC` → `STRM` → entries). A stream's
//! `SCAL` divides its values (one divisor, or one per element), `TYPE` describes complex (`?`)
//! structures (GPS9). Read here: GPS5 and GPS9 (with GPSF fix and GPSP precision), ACCL, GYRO
//! (in sensor channels, with the stream's `ORIN` axis order recorded: `ImuToCamera` maps them),
//! GRAV (the camera's fused gravity direction, kept to check that mapping); other streams (MAGN,
//! CORI, …) are listed as ignored. Samples of a stream are spread
//! uniformly over their payload's time span (what gopro/gpmf-parser does too). Format reference:
//! the gopro/gpmf-parser README.

use super::mp4::{fourcc_str, Be};
use super::{GpsSample, ImuSample, Telemetry, TelemetryError};

/// Deepest nesting followed (GoPro uses 2: DEVC → STRM).
const MAX_DEPTH: usize = 4;

/// One KLV entry.
#[derive(Debug, Clone, Copy)]
struct Klv<'a> {
    key: [u8; 4],
    kind: u8,
    size: usize,
    repeat: usize,
    data: &'a [u8],
}

fn klvs(bytes: &[u8]) -> Result<Vec<Klv<'_>>, TelemetryError> {
    let mut out = Vec::new();
    let mut c = Be::new(bytes);
    while c.remaining() >= 8 {
        let key = c.fourcc("GPMF key")?;
        if key == [0; 4] {
            break; // padding at the end of a payload
        }
        let kind = c.u8("GPMF type")?;
        let size = usize::from(c.u8("GPMF size")?);
        let repeat = usize::from(c.u16("GPMF repeat")?);
        let len = size * repeat;
        let data = c.take(len, &format!("GPMF {} data", fourcc_str(&key)))?;
        let pad = (4 - len % 4) % 4;
        c.take(pad.min(c.remaining()), "GPMF padding")?;
        out.push(Klv {
            key,
            kind,
            size,
            repeat,
            data,
        });
    }
    Ok(out)
}

fn element_size(kind: u8) -> Option<usize> {
    match kind {
        b'b' | b'B' | b'c' => Some(1),
        b's' | b'S' => Some(2),
        b'l' | b'L' | b'f' | b'F' | b'q' => Some(4),
        b'd' | b'j' | b'J' | b'Q' => Some(8),
        _ => None,
    }
}

fn element(kind: u8, b: &[u8]) -> f64 {
    let be4 = || [b[0], b[1], b[2], b[3]];
    let be8 = || {
        let mut a = [0u8; 8];
        a.copy_from_slice(&b[..8]);
        a
    };
    match kind {
        b'b' => f64::from(b[0] as i8),
        b'B' | b'c' => f64::from(b[0]),
        b's' => f64::from(i16::from_be_bytes([b[0], b[1]])),
        b'S' => f64::from(u16::from_be_bytes([b[0], b[1]])),
        b'l' => f64::from(i32::from_be_bytes(be4())),
        b'L' | b'F' => f64::from(u32::from_be_bytes(be4())),
        b'f' => f64::from(f32::from_be_bytes(be4())),
        b'q' => f64::from(i32::from_be_bytes(be4())) / 65536.0,
        b'd' => f64::from_be_bytes(be8()),
        b'j' => i64::from_be_bytes(be8()) as f64,
        b'J' => u64::from_be_bytes(be8()) as f64,
        b'Q' => i64::from_be_bytes(be8()) as f64 / 4_294_967_296.0,
        _ => f64::NAN,
    }
}

/// The numbers of an entry, sample by sample: `repeat` rows of equal length. `types` is the
/// stream's `TYPE` for complex entries.
fn rows(klv: &Klv<'_>, types: &[u8]) -> Result<Vec<Vec<f64>>, TelemetryError> {
    let layout: Vec<u8> = if klv.kind == b'?' {
        types.to_vec()
    } else {
        let e = element_size(klv.kind).ok_or_else(|| TelemetryError::Malformed {
            what: format!(
                "{}: unknown type `{}`",
                fourcc_str(&klv.key),
                klv.kind as char
            ),
        })?;
        vec![klv.kind; klv.size / e]
    };
    let row_bytes: usize = layout.iter().map(|&k| element_size(k).unwrap_or(0)).sum();
    if layout.is_empty()
        || row_bytes != klv.size
        || layout.iter().any(|&k| element_size(k).is_none())
    {
        return Err(TelemetryError::Malformed {
            what: format!(
                "{}: structure of {} bytes does not match its types `{}`",
                fourcc_str(&klv.key),
                klv.size,
                String::from_utf8_lossy(&layout)
            ),
        });
    }
    Ok(klv
        .data
        .chunks_exact(klv.size)
        .map(|row| {
            let mut at = 0;
            layout
                .iter()
                .map(|&k| {
                    let e = element_size(k).unwrap_or(1);
                    let v = element(k, &row[at..at + e]);
                    at += e;
                    v
                })
                .collect()
        })
        .collect())
}

/// What one `STRM` said about its data.
#[derive(Default)]
struct Stream<'a> {
    scale: Vec<f64>,
    types: Vec<u8>,
    fix: Option<u8>,
    dop: Option<f64>,
    data: Option<Klv<'a>>,
    orientation: Option<String>,
}

fn scaled(rows: Vec<Vec<f64>>, scale: &[f64]) -> Vec<Vec<f64>> {
    rows.into_iter()
        .map(|row| {
            row.into_iter()
                .enumerate()
                .map(|(i, v)| {
                    let s = match scale.len() {
                        0 => 1.0,
                        1 => scale[0],
                        _ => scale.get(i).copied().unwrap_or(1.0),
                    };
                    if s == 0.0 {
                        v
                    } else {
                        v / s
                    }
                })
                .collect()
        })
        .collect()
}

/// Adds the samples of one GPMF payload spanning `[start_s, start_s + duration_s)`.
pub fn parse_payload(
    bytes: &[u8],
    start_s: f64,
    duration_s: f64,
    out: &mut Telemetry,
) -> Result<(), TelemetryError> {
    walk(bytes, 0, start_s, duration_s, out)
}

fn walk(
    bytes: &[u8],
    depth: usize,
    start_s: f64,
    duration_s: f64,
    out: &mut Telemetry,
) -> Result<(), TelemetryError> {
    if depth > MAX_DEPTH {
        return Err(TelemetryError::Malformed {
            what: "GPMF nested deeper than 4".into(),
        });
    }
    for klv in klvs(bytes)? {
        match &klv.key {
            b"DEVC" if klv.kind == 0 => walk(klv.data, depth + 1, start_s, duration_s, out)?,
            b"STRM" if klv.kind == 0 => stream(klv.data, start_s, duration_s, out)?,
            _ => {}
        }
    }
    Ok(())
}

fn stream(
    bytes: &[u8],
    start_s: f64,
    duration_s: f64,
    out: &mut Telemetry,
) -> Result<(), TelemetryError> {
    let mut s = Stream::default();
    for klv in klvs(bytes)? {
        match &klv.key {
            b"SCAL" => s.scale = rows(&klv, &[])?.into_iter().flatten().collect(),
            b"TYPE" => s.types = klv.data.iter().copied().take_while(|&b| b != 0).collect(),
            b"GPSF" => {
                s.fix = rows(&klv, &[])?
                    .first()
                    .and_then(|r| r.first())
                    .map(|&v| v as u8)
            }
            b"GPSP" => {
                s.dop = rows(&klv, &[])?
                    .first()
                    .and_then(|r| r.first())
                    .map(|&v| v / 100.0)
            }
            b"ORIN" => {
                s.orientation = Some(
                    String::from_utf8_lossy(klv.data)
                        .trim_end_matches('\0')
                        .to_owned(),
                )
            }
            b"GPS5" | b"GPS9" | b"ACCL" | b"GYRO" | b"GRAV" => s.data = Some(klv),
            key if klv.repeat > 1
                && key.iter().all(u8::is_ascii_uppercase)
                && !is_metadata_key(key) =>
            {
                let name = fourcc_str(key);
                if !out.ignored_streams.contains(&name) {
                    out.ignored_streams.push(name);
                }
            }
            _ => {}
        }
    }
    let Some(data) = s.data else { return Ok(()) };
    let values = scaled(rows(&data, &s.types)?, &s.scale);
    let n = values.len().max(1) as f64;
    let time = |k: usize| start_s + duration_s * k as f64 / n;
    match &data.key {
        b"GPS5" | b"GPS9" => {
            let width = if &data.key == b"GPS5" { 5 } else { 9 };
            for (k, v) in values.iter().enumerate().filter(|(_, v)| v.len() >= width) {
                let (fix, dop) = match &data.key {
                    b"GPS9" => (Some(v[8] as u8), Some(v[7])),
                    _ => (s.fix, s.dop),
                };
                out.gps.push(GpsSample {
                    t: time(k),
                    lat: v[0],
                    lon: v[1],
                    alt: v[2],
                    speed: v[3],
                    fix,
                    dop,
                });
            }
        }
        key => {
            let target = match key {
                b"ACCL" => &mut out.accel,
                b"GRAV" => &mut out.gravity,
                _ => &mut out.gyro,
            };
            for (k, v) in values.iter().enumerate().filter(|(_, v)| v.len() >= 3) {
                target.push(ImuSample {
                    t: time(k),
                    xyz: [v[0], v[1], v[2]],
                });
            }
            if let (Some(orin), None, false) = (&s.orientation, &out.imu_axes, key == b"GRAV") {
                out.imu_axes = Some(orin.clone());
            }
        }
    }
    Ok(())
}

/// Stream description keys, which are not data streams.
fn is_metadata_key(key: &[u8; 4]) -> bool {
    matches!(
        key,
        b"STMP"
            | b"TSMP"
            | b"STNM"
            | b"SIUN"
            | b"UNIT"
            | b"TMPC"
            | b"EMPT"
            | b"TICK"
            | b"TOCK"
            | b"DVNM"
            | b"DVID"
            | b"MTRX"
            | b"ORIO"
            | b"GPSU"
            | b"GPSA"
    )
}
