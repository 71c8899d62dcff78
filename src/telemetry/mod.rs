//! Camera telemetry: GPS and IMU samples read from the clip itself (GoPro GPMF in a `gpmd`
//! track, Google CAMM in a `camm` track) or from side files (GPX, NMEA), aligned to frames,
//! turned into distance-based sampling with stationary flags, a motion prior per frame pair
//! (`prior.rs`) and a GeoJSON track. Synchronous and IO-light (one file read); depends on
//! `geometry` only, so the worker and the API both use it.
//!
//! ```text
//! clip.mp4 ─ mp4.rs (moov → tracks → samples) ─┬─ gpmf.rs (gpmd) ─┐
//!                                              └─ camm (below) ───┼─► Telemetry {gps, accel, gyro}
//! track.gpx / log.nmea ─ sidecar.rs ─────────────────────────────┘        │
//!      frame times ─► align_to_frames ─► FrameTelemetry per frame (GPS fix, gyro ΔR, distance)
//!                        ├─► plan_distance_sampling (every_m) + stationary stretches
//!                        ├─► prior.rs: gyro ΔR + GPS distance → coarse (R, t), metric scale
//!                        └─► geojson_track
//! ```
//!
//! Never fatal: [`read_clip_telemetry`] answers a [`TelemetryReport`] whose `telemetry` is `None`
//! and whose `warnings` say why when a file has none, an unknown kind, or a broken one; a side
//! file is merged by [`load_clip_telemetry`] under the same rule.
//!
//! Axes: IMU values leave this module in the camera frame (x right, y down, z forward), mapped
//! by [`ImuToCamera::for_telemetry`]: GPMF from its `ORIN` axis order (or the HERO5–7 default),
//! CAMM as written (its spec's camera axes; not checked against a real file here).

pub mod gpmf;
pub mod mp4;
pub mod prior;
pub mod sidecar;

use std::path::Path;

use nalgebra::{UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Below this GPS speed a frame is stationary, m/s (walking pace is ~1.4 m/s; GPS speed noise of
/// a parked receiver is ~0.1–0.3 m/s).
pub const STATIONARY_SPEED_MPS: f64 = 0.5;
/// Shortest stationary stretch reported, seconds (a rolling stop at a junction is not one).
pub const MIN_STATIONARY_S: f64 = 2.0;
/// Mean Earth radius, metres (spherical model: metre-level error over a clip's extent).
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;
/// GPS fixes worse than this (GPMF fix < 2, i.e. none) are not used for distance or scale.
pub const MIN_FIX: u8 = 2;
/// Under distance sampling, where GPS has a gap (tunnel, no fix) one frame is kept per this
/// many seconds of video instead, so the gap is never a hole in the trajectory.
pub const DISTANCE_FALLBACK_S: f64 = 1.0;
/// Seconds between 1904-01-01 (MP4 `mvhd` epoch) and 1970-01-01.
const MP4_EPOCH_TO_UNIX_S: f64 = 2_082_844_800.0;

#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    #[error("reading telemetry: {0}")]
    Io(#[from] std::io::Error),
    #[error("not an MP4/MOV file")]
    NotMp4,
    #[error("broken telemetry: {what}")]
    Malformed { what: String },
}

/// serde_json writes NaN as `null`; read it back as NaN.
fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// Where samples came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TelemetrySource {
    Gpmf,
    Camm,
    Gpx,
    Nmea,
}

/// One GPS fix. `t` is seconds from the clip's start.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GpsSample {
    pub t: f64,
    pub lat: f64,
    pub lon: f64,
    /// Metres (WGS84 ellipsoid for GPMF); NaN when unknown (`null` in JSON).
    #[serde(deserialize_with = "f64_or_nan")]
    pub alt: f64,
    /// Ground speed, m/s; NaN when unknown (`null` in JSON).
    #[serde(deserialize_with = "f64_or_nan")]
    pub speed: f64,
    /// 0 none, 2 = 2D, 3 = 3D (GPMF GPSF); `None` when the source does not say.
    pub fix: Option<u8>,
    /// Dilution of precision.
    pub dop: Option<f64>,
}

/// One IMU sample in the sensor's axes: accelerometer m/s², gyroscope rad/s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuSample {
    pub t: f64,
    pub xyz: [f64; 3],
}

/// Everything read from one clip or side file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    pub source: TelemetrySource,
    pub gps: Vec<GpsSample>,
    pub accel: Vec<ImuSample>,
    pub gyro: Vec<ImuSample>,
    /// GPMF `ORIN`: the camera-body axis of each IMU channel, lower case negated (`XzY` on the
    /// MAX: channel 0 = X, channel 1 = −Z, channel 2 = Y). `accel`/`gyro` stay in these sensor
    /// channels; [`ImuToCamera::for_telemetry`] maps them.
    pub imu_axes: Option<String>,
    /// GPMF `GRAV`: the camera's own fused gravity direction (unit vectors, as the camera writes
    /// them; on the MAX in image axes x right, y down, z forward, which ACCL confirms).
    #[serde(default)]
    pub gravity: Vec<ImuSample>,
    /// Unix time (UTC seconds) of `t = 0`, when the source has absolute times (GPX, NMEA with
    /// dates); aligns a side file to a clip.
    #[serde(default)]
    pub start_unix_s: Option<f64>,
    /// Streams present but not read (MAGN, GRAV, CORI, …).
    pub ignored_streams: Vec<String>,
    /// What was broken and skipped.
    pub warnings: Vec<String>,
}

impl Telemetry {
    pub fn new(source: TelemetrySource) -> Self {
        Self {
            source,
            gps: Vec::new(),
            accel: Vec::new(),
            gyro: Vec::new(),
            imu_axes: None,
            gravity: Vec::new(),
            start_unix_s: None,
            ignored_streams: Vec::new(),
            warnings: Vec::new(),
        }
    }

    /// Speeds a source did not give, from consecutive positions.
    pub fn fill_missing_speeds(&mut self) {
        for k in 0..self.gps.len() {
            if self.gps[k].speed.is_finite() {
                continue;
            }
            let (a, b) = match k {
                0 if self.gps.len() > 1 => (0, 1),
                0 => continue,
                _ => (k - 1, k),
            };
            let dt = self.gps[b].t - self.gps[a].t;
            if dt > 0.0 {
                self.gps[k].speed = haversine_m(&self.gps[a], &self.gps[b]) / dt;
            }
        }
    }

    /// The same samples `offset_s` later (a side file that started before the clip: negative).
    pub fn shifted(mut self, offset_s: f64) -> Self {
        self.gps.iter_mut().for_each(|g| g.t += offset_s);
        self.accel.iter_mut().for_each(|s| s.t += offset_s);
        self.gyro.iter_mut().for_each(|s| s.t += offset_s);
        self.gravity.iter_mut().for_each(|s| s.t += offset_s);
        self.start_unix_s = self.start_unix_s.map(|t| t - offset_s);
        self
    }

    pub fn is_empty(&self) -> bool {
        self.gps.is_empty() && self.accel.is_empty() && self.gyro.is_empty()
    }
}

/// The outcome of looking for telemetry: samples when usable, and what was wrong otherwise.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TelemetryReport {
    pub telemetry: Option<Telemetry>,
    pub warnings: Vec<String>,
}

/// Great-circle distance between two fixes, metres.
pub fn haversine_m(a: &GpsSample, b: &GpsSample) -> f64 {
    let (la, lb) = (a.lat.to_radians(), b.lat.to_radians());
    let dlat = lb - la;
    let dlon = (b.lon - a.lon).to_radians();
    let h = (dlat / 2.0).sin().powi(2) + la.cos() * lb.cos() * (dlon / 2.0).sin().powi(2);
    2.0 * EARTH_RADIUS_M * h.sqrt().min(1.0).asin()
}

/// Reads the telemetry tracks of an MP4/MOV clip (GPMF, CAMM). Never fails: no telemetry, an
/// unknown kind or a broken file is a report without samples and with the reason.
pub fn read_clip_telemetry(path: &Path) -> TelemetryReport {
    match read_mp4(path) {
        Ok(Some(t)) if !t.is_empty() => TelemetryReport {
            warnings: t.warnings.clone(),
            telemetry: Some(t),
        },
        Ok(Some(t)) => TelemetryReport {
            telemetry: None,
            warnings: [
                t.warnings,
                vec!["telemetry track without GPS or IMU samples".into()],
            ]
            .concat(),
        },
        Ok(None) => TelemetryReport {
            telemetry: None,
            warnings: vec!["no telemetry track (gpmd or camm)".into()],
        },
        Err(e) => TelemetryReport {
            telemetry: None,
            warnings: vec![e.to_string()],
        },
    }
}

/// The first GPMF or CAMM track of the file, parsed; `None` when there is neither. Payloads
/// that fail to parse are skipped with a warning.
pub fn read_mp4(path: &Path) -> Result<Option<Telemetry>, TelemetryError> {
    let mut file = std::io::BufReader::new(std::fs::File::open(path)?);
    let moov = mp4::read_moov(&mut file)?;
    let tracks = mp4::tracks(&moov)?;
    let Some(track) = tracks
        .iter()
        .find(|t| matches!(&t.format, b"gpmd" | b"camm"))
    else {
        return Ok(None);
    };
    let source = if &track.format == b"gpmd" {
        TelemetrySource::Gpmf
    } else {
        TelemetrySource::Camm
    };
    let mut out = Telemetry::new(source);
    let mut buffer = Vec::new();
    for (k, sample) in track.samples.iter().enumerate() {
        let parsed = mp4::read_sample(&mut file, sample, &mut buffer).and_then(|()| match source {
            TelemetrySource::Gpmf => {
                gpmf::parse_payload(&buffer, sample.start_s, sample.duration_s, &mut out)
            }
            _ => camm_sample(&buffer, sample.start_s, &mut out),
        });
        if let Err(e) = parsed {
            out.warnings.push(format!(
                "{} sample {k}: {e}; skipped",
                mp4::fourcc_str(&track.format)
            ));
        }
    }
    out.fill_missing_speeds();
    Ok(Some(out))
}

/// One CAMM sample (little-endian): u16 reserved, u16 type, then the type's fields. Types read:
/// 2 gyro (3 f32 rad/s), 3 accelerometer (3 f32 m/s²), 5 minimal GPS (3 f64 lat, lon, alt),
/// 6 full GPS (f64 time, i32 fix, f64 lat, f64 lon, f32 alt, f32 h and v accuracy, f32 ENU
/// velocity, f32 speed accuracy). Others (angle axis, exposure, position, magnetometer) are
/// skipped silently: they are valid CAMM, just not used.
pub fn camm_sample(bytes: &[u8], t: f64, out: &mut Telemetry) -> Result<(), TelemetryError> {
    let short = || TelemetryError::Malformed {
        what: format!("camm sample of {} bytes", bytes.len()),
    };
    let f32_at = |at: usize| -> Result<f64, TelemetryError> {
        let b = bytes.get(at..at + 4).ok_or_else(short)?;
        Ok(f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
    };
    let f64_at = |at: usize| -> Result<f64, TelemetryError> {
        let b = bytes.get(at..at + 8).ok_or_else(short)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(f64::from_le_bytes(a))
    };
    let kind = bytes
        .get(2..4)
        .map(|b| u16::from_le_bytes([b[0], b[1]]))
        .ok_or_else(short)?;
    match kind {
        2 | 3 => {
            let s = ImuSample {
                t,
                xyz: [f32_at(4)?, f32_at(8)?, f32_at(12)?],
            };
            if kind == 2 {
                out.gyro.push(s)
            } else {
                out.accel.push(s)
            }
        }
        5 => out.gps.push(GpsSample {
            t,
            lat: f64_at(4)?,
            lon: f64_at(12)?,
            alt: f64_at(20)?,
            speed: f64::NAN,
            fix: None,
            dop: None,
        }),
        6 => {
            let fix_b = bytes.get(12..16).ok_or_else(short)?;
            let fix = i32::from_le_bytes([fix_b[0], fix_b[1], fix_b[2], fix_b[3]]);
            let (ve, vn) = (f32_at(44)?, f32_at(48)?);
            out.gps.push(GpsSample {
                t,
                lat: f64_at(16)?,
                lon: f64_at(24)?,
                alt: f32_at(32)?,
                speed: ve.hypot(vn),
                fix: Some(u8::try_from(fix.clamp(0, 3)).unwrap_or(0)),
                dop: None,
            });
        }
        0 | 1 | 4 | 7 => {}
        other => {
            return Err(TelemetryError::Malformed {
                what: format!("camm sample type {other} is not in the CAMM spec"),
            })
        }
    }
    Ok(())
}

/// Telemetry of one frame, aligned to its timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameTelemetry {
    pub frame: u32,
    /// Seconds from the clip's start; NaN (`null`) when the frame's time is unknown.
    #[serde(deserialize_with = "f64_or_nan")]
    pub t: f64,
    /// GPS interpolated linearly to `t` (nearest fix's fix quality and DOP); `None` outside
    /// the GPS record or when the bracketing fixes are more than [`MAX_GPS_GAP_S`] apart.
    pub gps: Option<GpsSample>,
    /// Mean gyroscope reading since the previous frame, rad/s, camera axes (x right, y down,
    /// z forward).
    pub gyro: Option<[f64; 3]>,
    /// Mean accelerometer reading (specific force: `-g` at rest, so about (0, −9.8, 0) for a
    /// level camera) since the previous frame, m/s², camera axes.
    pub accel: Option<[f64; 3]>,
    /// `R_k_{k-1}` integrated from the gyro (camera axes), quaternion w, x, y, z.
    pub rotation_from_prev_wxyz: Option<[f64; 4]>,
    /// Distance travelled since the previous frame (GPS), metres.
    pub distance_from_prev_m: Option<f64>,
    /// GPS speed below [`STATIONARY_SPEED_MPS`] within a stretch of at least
    /// [`MIN_STATIONARY_S`].
    pub stationary: bool,
    /// The video frame this sampled frame is (absent in records from before distance sampling
    /// and under fps resampling).
    #[serde(default)]
    pub source_frame: Option<u32>,
}

/// Widest gap between GPS fixes that is interpolated across, seconds.
pub const MAX_GPS_GAP_S: f64 = 2.0;

/// How IMU axes map to camera axes (x right, y down, z forward): `camera = matrix · sensor`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuToCamera(pub nalgebra::Matrix3<f64>);

impl Default for ImuToCamera {
    fn default() -> Self {
        Self(nalgebra::Matrix3::identity())
    }
}

/// IMU channel order of GoPro cameras that write no `ORIN` (HERO5–7): the HERO5's ACCL stream
/// names its channels "up/down, right/left, forward/back" (Z, X, Y; gopro/gpmf-parser documents
/// the same order).
pub const GOPRO_DEFAULT_ORIN: &str = "ZXY";

/// GoPro camera-body axes (the letters of `ORIN`) in the camera frame (x right, y down,
/// z forward): X = −x (left), Y = −z (out of the back), Z = −y (up); row k = the camera axis k
/// as body coordinates, so `camera = GOPRO_BODY_TO_CAMERA · body`. Measured on the shared MAX
/// clip, not taken from a document: its ORIN-mapped accelerometer agrees with the camera's own
/// GRAV vector, and over its last 0.5 s the gyro's yaw and pitch have the signs and sizes of the
/// image motion (content pans left by ~10 px/frame while the gyro turns right ~1.6°/frame);
/// see README "Fleet ingestion".
const GOPRO_BODY_TO_CAMERA: [[f64; 3]; 3] = [[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]];

impl ImuToCamera {
    /// From a GPMF `ORIN` string: character k names the camera-body axis (X, Y, Z; lower case
    /// negated) of IMU channel k. `None` when it is not a signed permutation of XYZ.
    pub fn from_gpmf_orin(orin: &str) -> Option<Self> {
        let letters: Vec<char> = orin.chars().collect();
        if letters.len() != 3 {
            return None;
        }
        let mut body_from_sensor = nalgebra::Matrix3::zeros();
        let mut seen = [false; 3];
        for (channel, c) in letters.iter().enumerate() {
            let axis = match c.to_ascii_uppercase() {
                'X' => 0,
                'Y' => 1,
                'Z' => 2,
                _ => return None,
            };
            if std::mem::replace(&mut seen[axis], true) {
                return None;
            }
            body_from_sensor[(axis, channel)] = if c.is_ascii_uppercase() { 1.0 } else { -1.0 };
        }
        let camera_from_body = nalgebra::Matrix3::from_fn(|r, c| GOPRO_BODY_TO_CAMERA[r][c]);
        Some(Self(camera_from_body * body_from_sensor))
    }

    /// The mapping for a parsed source: GPMF by its `ORIN` (or [`GOPRO_DEFAULT_ORIN`]), other
    /// sources as written. Also says which order was applied and why, for the report.
    pub fn for_telemetry(t: &Telemetry) -> (Self, Option<String>) {
        if t.source != TelemetrySource::Gpmf || (t.accel.is_empty() && t.gyro.is_empty()) {
            return (Self::default(), None);
        }
        let orin = t.imu_axes.as_deref().unwrap_or(GOPRO_DEFAULT_ORIN);
        match Self::from_gpmf_orin(orin) {
            Some(m) => (m, Some(orin.to_owned())),
            None => (
                Self::from_gpmf_orin(GOPRO_DEFAULT_ORIN).unwrap_or_default(),
                Some(GOPRO_DEFAULT_ORIN.to_owned()),
            ),
        }
    }

    fn apply(&self, v: [f64; 3]) -> [f64; 3] {
        let c = self.0 * Vector3::from(v);
        [c.x, c.y, c.z]
    }
}

fn gps_at(gps: &[GpsSample], t: f64) -> Option<GpsSample> {
    let k = gps.partition_point(|g| g.t <= t);
    let (a, b) = (gps.get(k.checked_sub(1)?)?, gps.get(k).or(gps.get(k - 1))?);
    if (b.t - a.t) > MAX_GPS_GAP_S || t - a.t > MAX_GPS_GAP_S {
        return None;
    }
    let w = if b.t > a.t {
        ((t - a.t) / (b.t - a.t)).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let lerp = |x: f64, y: f64| x + (y - x) * w;
    Some(GpsSample {
        t,
        lat: lerp(a.lat, b.lat),
        lon: lerp(a.lon, b.lon),
        alt: lerp(a.alt, b.alt),
        speed: lerp(a.speed, b.speed),
        fix: if w < 0.5 { a.fix } else { b.fix },
        dop: if w < 0.5 { a.dop } else { b.dop },
    })
}

/// Integrates angular velocity over `[t0, t1)` into the point map `R_1_0` (points of the camera
/// at `t0` into the camera at `t1`). Samples are held piecewise constant (zero-order hold)
/// between their timestamps; `None` when the gyro record does not cover the interval.
pub fn integrate_gyro(
    gyro: &[ImuSample],
    t0: f64,
    t1: f64,
    axes: &ImuToCamera,
) -> Option<UnitQuaternion<f64>> {
    if !(t0.is_finite() && t1.is_finite())
        || gyro.is_empty()
        || t1 <= t0
        || gyro[0].t > t0 + 0.05
        || gyro[gyro.len() - 1].t < t1 - 0.05
    {
        return None;
    }
    let start = gyro.partition_point(|s| s.t <= t0).saturating_sub(1);
    // Orientation of camera(t) in camera(t0): q(t0) = I, dq/dt = q ⊗ ω.
    let mut q = UnitQuaternion::identity();
    let mut t = t0;
    let mut k = start;
    while t < t1 && k < gyro.len() {
        let next = gyro.get(k + 1).map_or(t1, |s| s.t.min(t1));
        let dt = next - t;
        if dt > 0.0 {
            let w = axes.0 * Vector3::from(gyro[k].xyz);
            q *= UnitQuaternion::from_scaled_axis(w * dt);
            t = next;
        }
        k += 1;
    }
    // q is R_0_1 as a point map (camera-1 points into camera 0); the pair pose wants R_1_0.
    Some(q.inverse())
}

/// Aligns telemetry to frames at `frame_times` (seconds from the clip's start, increasing).
pub fn align_to_frames(
    t: &Telemetry,
    frame_times: &[f64],
    axes: &ImuToCamera,
) -> Vec<FrameTelemetry> {
    let mean = |samples: &[ImuSample], a: f64, b: f64| -> Option<[f64; 3]> {
        let lo = samples.partition_point(|s| s.t < a);
        let hi = samples.partition_point(|s| s.t < b);
        let window = samples.get(lo..hi).filter(|w| !w.is_empty())?;
        let n = window.len() as f64;
        let sum = window.iter().fold([0.0; 3], |acc, s| {
            [acc[0] + s.xyz[0], acc[1] + s.xyz[1], acc[2] + s.xyz[2]]
        });
        Some([sum[0] / n, sum[1] / n, sum[2] / n])
    };
    let mut out: Vec<FrameTelemetry> = Vec::with_capacity(frame_times.len());
    for (k, &time) in frame_times.iter().enumerate() {
        let prev = k.checked_sub(1).map(|p| frame_times[p]);
        let gps = gps_at(&t.gps, time).filter(|g| g.fix.is_none_or(|f| f >= MIN_FIX));
        let distance = match (prev.and_then(|_| out[k - 1].gps), gps) {
            (Some(a), Some(b)) => Some(haversine_m(&a, &b)),
            _ => None,
        };
        let window = prev.unwrap_or(time - 1.0 / 30.0);
        out.push(FrameTelemetry {
            frame: k as u32,
            t: time,
            gps,
            gyro: mean(&t.gyro, window, time).map(|v| axes.apply(v)),
            accel: mean(&t.accel, window, time).map(|v| axes.apply(v)),
            rotation_from_prev_wxyz: prev
                .and_then(|p| integrate_gyro(&t.gyro, p, time, axes))
                .map(|q| [q.w, q.i, q.j, q.k]),
            distance_from_prev_m: distance,
            stationary: false,
            source_frame: None,
        });
    }
    flag_stationary(&mut out);
    out
}

/// Marks stretches of at least [`MIN_STATIONARY_S`] below [`STATIONARY_SPEED_MPS`].
fn flag_stationary(frames: &mut [FrameTelemetry]) {
    let slow = |f: &FrameTelemetry| {
        f.gps
            .is_some_and(|g| g.speed.is_finite() && g.speed < STATIONARY_SPEED_MPS)
    };
    let mut k = 0;
    while k < frames.len() {
        if !slow(&frames[k]) {
            k += 1;
            continue;
        }
        let start = k;
        while k < frames.len() && slow(&frames[k]) {
            k += 1;
        }
        if frames[k - 1].t - frames[start].t >= MIN_STATIONARY_S {
            frames[start..k]
                .iter_mut()
                .for_each(|f| f.stationary = true);
        }
    }
}

/// Frames to keep when sampling every `spacing_m` metres of GPS distance: the first frame, then
/// each frame at which the distance since the last kept frame reaches the spacing. Stationary
/// frames are never kept (they add no distance) but stay flagged in the aligned telemetry.
/// Frames without GPS distance fall back to time: one kept every `fallback_every` frames.
pub fn sample_by_distance(
    frames: &[FrameTelemetry],
    spacing_m: f64,
    fallback_every: u32,
) -> Vec<u32> {
    let mut kept = Vec::new();
    let mut since = 0.0;
    let mut frames_since = 0u32;
    for f in frames {
        frames_since += 1;
        if kept.is_empty() {
            kept.push(f.frame);
            frames_since = 0;
            continue;
        }
        if f.stationary {
            continue;
        }
        match f.distance_from_prev_m {
            Some(d) => {
                since += d;
                if since >= spacing_m {
                    kept.push(f.frame);
                    since = 0.0;
                    frames_since = 0;
                }
            }
            None if frames_since >= fallback_every.max(1) => {
                kept.push(f.frame);
                since = 0.0;
                frames_since = 0;
            }
            None => {}
        }
    }
    kept
}

/// Stationary stretches as `[first, last]` frame ranges.
pub fn stationary_stretches(frames: &[FrameTelemetry]) -> Vec<[u32; 2]> {
    let mut out: Vec<[u32; 2]> = Vec::new();
    for f in frames.iter().filter(|f| f.stationary) {
        match out.last_mut() {
            Some(last) if last[1] + 1 == f.frame => last[1] = f.frame,
            _ => out.push([f.frame, f.frame]),
        }
    }
    out
}

/// East/north metres of `g` from `origin` (equirectangular: sub-metre over a few km).
pub fn east_north_m(origin: &GpsSample, g: &GpsSample) -> [f64; 2] {
    let lat0 = origin.lat.to_radians();
    [
        (g.lon - origin.lon).to_radians() * lat0.cos() * EARTH_RADIUS_M,
        (g.lat - origin.lat).to_radians() * EARTH_RADIUS_M,
    ]
}

/// Inverse of [`east_north_m`].
pub fn lon_lat_from_east_north(origin: &GpsSample, en: [f64; 2]) -> [f64; 2] {
    let lat0 = origin.lat.to_radians();
    [
        origin.lon + (en[0] / (EARTH_RADIUS_M * lat0.cos())).to_degrees(),
        origin.lat + (en[1] / EARTH_RADIUS_M).to_degrees(),
    ]
}

/// Blob name of a job's aligned telemetry (`jobs/{job}/telemetry.json`).
pub const TELEMETRY_FILE: &str = "telemetry.json";

/// What the prepare task stores for a job: sample counts, what was wrong, and the telemetry of
/// every sampled frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipTelemetry {
    pub source: Option<TelemetrySource>,
    /// Where the GPS came from when not from `source` (a GPX/NMEA side file).
    #[serde(default)]
    pub gps_source: Option<TelemetrySource>,
    pub gps_samples: usize,
    pub accel_samples: usize,
    pub gyro_samples: usize,
    /// The GPMF axis order applied to ACCL/GYRO (`ORIN`, or the default for cameras without).
    #[serde(default)]
    pub imu_axes: Option<String>,
    pub warnings: Vec<String>,
    pub ignored_streams: Vec<String>,
    pub frames: Vec<FrameTelemetry>,
    /// `[first, last]` sampled frames of each stationary stretch.
    pub stationary: Vec<[u32; 2]>,
    /// Under `sampling.every_m`: which video frames were kept and which were skipped as
    /// stationary.
    #[serde(default)]
    pub distance_sampling: Option<DistanceSampling>,
}

impl ClipTelemetry {
    /// Whether any frame has a gyro increment or a GPS fix (else the record is only a report).
    pub fn is_usable(&self) -> bool {
        self.frames
            .iter()
            .any(|f| f.gps.is_some() || f.rotation_from_prev_wxyz.is_some())
    }
}

/// Frames skipped by distance sampling, in video frames, and why (`stationary`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SkippedFrames {
    pub first_source_frame: u32,
    pub last_source_frame: u32,
    pub reason: String,
}

/// The outcome of `sampling.every_m` on one clip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DistanceSampling {
    pub every_m: f64,
    /// Frames of the video.
    pub source_frames: u32,
    /// Video frame of each sampled frame (sampled frame k = `kept_source_frames[k]`).
    pub kept_source_frames: Vec<u32>,
    /// Stationary stretches (never kept, except a clip's first frame).
    pub skipped: Vec<SkippedFrames>,
    /// Frames kept by the [`DISTANCE_FALLBACK_S`] rule inside GPS gaps.
    pub kept_without_gps: u32,
}

/// Why distance sampling cannot run on a clip.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SamplingError {
    #[error(
        "sampling.every_m measures distance with GPS, and the clip has none usable ({why}); \
         upload a GPX/NMEA `telemetry` part with the clip, or sample by every_nth or fps"
    )]
    NoGps { why: String },
    #[error("sampling.every_m: the video's frame times cannot be read from its sample table")]
    NoFrameTimes,
}

/// Plans `sampling.every_m` over the video frames at `source_times`: the first frame, then a
/// frame each time the GPS distance since the last kept one reaches `every_m`; stationary
/// stretches are skipped and listed; inside GPS gaps one frame per [`DISTANCE_FALLBACK_S`].
pub fn plan_distance_sampling(
    telemetry: Option<&Telemetry>,
    source_times: &[f64],
    every_m: f64,
    no_gps_why: &str,
) -> Result<DistanceSampling, SamplingError> {
    if source_times.is_empty() {
        return Err(SamplingError::NoFrameTimes);
    }
    let t = telemetry
        .filter(|t| !t.gps.is_empty())
        .ok_or_else(|| SamplingError::NoGps {
            why: no_gps_why.to_owned(),
        })?;
    let (axes, _) = ImuToCamera::for_telemetry(t);
    let frames = align_to_frames(t, source_times, &axes);
    if frames.iter().all(|f| f.gps.is_none()) {
        return Err(SamplingError::NoGps {
            why: "no GPS fix falls inside the video's time span".into(),
        });
    }
    let span = source_times[source_times.len() - 1] - source_times[0];
    let rate = if span > 0.0 {
        (source_times.len() - 1) as f64 / span
    } else {
        1.0
    };
    let fallback_every = (rate * DISTANCE_FALLBACK_S).round().max(1.0) as u32;
    let kept = sample_by_distance(&frames, every_m, fallback_every);
    let kept_without_gps = kept
        .iter()
        .skip(1)
        .filter(|&&k| frames[k as usize].distance_from_prev_m.is_none())
        .count() as u32;
    let skipped = stationary_stretches(&frames)
        .into_iter()
        .map(|[a, b]| SkippedFrames {
            first_source_frame: a,
            last_source_frame: b,
            reason: "stationary".into(),
        })
        .collect();
    Ok(DistanceSampling {
        every_m,
        source_frames: source_times.len() as u32,
        kept_source_frames: kept,
        skipped,
        kept_without_gps,
    })
}

/// Presentation times of the video track's frames, seconds (constant-rate clips: the k-th
/// sample's start); `None` without a readable video track.
pub fn video_frame_times(path: &Path) -> Option<Vec<f64>> {
    let mut file = std::io::BufReader::new(std::fs::File::open(path).ok()?);
    let moov = mp4::read_moov(&mut file).ok()?;
    let tracks = mp4::tracks(&moov).ok()?;
    let video = tracks.iter().find(|t| &t.handler == b"vide")?;
    Some(video.samples.iter().map(|s| s.start_s).collect())
}

/// The container's creation time (`mvhd`), Unix seconds; `None` when absent or zero. Cameras
/// often write local time here, so it aligns a side file only when the result overlaps.
pub fn video_creation_unix_s(path: &Path) -> Option<f64> {
    let mut file = std::io::BufReader::new(std::fs::File::open(path).ok()?);
    let moov = mp4::read_moov(&mut file).ok()?;
    mp4::creation_time(&moov)
        .filter(|&t| t > 0)
        .map(|t| t as f64 - MP4_EPOCH_TO_UNIX_S)
}

/// A clip's telemetry from all its sources, before alignment to frames.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadedTelemetry {
    pub telemetry: Option<Telemetry>,
    /// Set when the GPS came from a side file.
    pub gps_source: Option<TelemetrySource>,
    pub warnings: Vec<String>,
}

/// Reads the clip's own telemetry (GPMF/CAMM) and, when given, a GPX/NMEA side file
/// (`side_file`, the uploaded bytes). The side file's GPS replaces the clip's (it was sent on
/// purpose); the clip's IMU stays. Its time axis: fix 0 at clip time `offset_s` when given, else
/// `side start − mvhd creation time` when that puts the log over the video, else 0 (both assumed
/// started together; a warning says so). A broken or unknown side file is a warning.
pub fn load_clip_telemetry(
    clip: &Path,
    side_file: Option<&[u8]>,
    offset_s: Option<f64>,
) -> LoadedTelemetry {
    let report = read_clip_telemetry(clip);
    let mut warnings = report.warnings;
    let mut telemetry = report.telemetry;
    let mut gps_source = None;
    if let Some(bytes) = side_file {
        match sidecar::parse_side_file(bytes) {
            Err(e) => warnings.push(format!("telemetry side file: {e}; ignored")),
            Ok(side) => {
                warnings.extend(
                    side.warnings
                        .iter()
                        .map(|w| format!("telemetry side file: {w}")),
                );
                let duration = video_frame_times(clip)
                    .and_then(|t| t.last().copied())
                    .unwrap_or(0.0);
                let (offset, why) =
                    side_offset(&side, offset_s, video_creation_unix_s(clip), duration);
                if let Some(why) = why {
                    warnings.push(why);
                }
                let source = side.source;
                let side = side.shifted(offset);
                match &mut telemetry {
                    Some(t) => {
                        if !t.gps.is_empty() {
                            warnings.push(format!(
                                "the clip's own {} GPS fixes were replaced by the side file's {}",
                                t.gps.len(),
                                side.gps.len()
                            ));
                        }
                        t.gps = side.gps;
                    }
                    None => telemetry = Some(side),
                }
                gps_source = Some(source);
            }
        }
    }
    LoadedTelemetry {
        telemetry,
        gps_source,
        warnings,
    }
}

/// Clip time of a side file's first fix, and a note when it was assumed rather than known.
fn side_offset(
    side: &Telemetry,
    explicit: Option<f64>,
    clip_start_unix_s: Option<f64>,
    clip_duration_s: f64,
) -> (f64, Option<String>) {
    if let Some(o) = explicit {
        return (o, None);
    }
    let last = side.gps.last().map_or(0.0, |g| g.t);
    match (side.start_unix_s, clip_start_unix_s) {
        (Some(file), Some(clip)) => {
            let offset = file - clip;
            // The log must overlap the video: [offset, offset + last] meets [0, duration].
            if offset <= clip_duration_s && offset + last >= 0.0 {
                (offset, None)
            } else {
                (
                    0.0,
                    Some(format!(
                        "telemetry side file: its times are {offset:.0} s from the video's \
                         creation time (cameras often write local time there), so it is \
                         aligned by its first fix at clip time 0; set \
                         metadata.telemetry_offset_s to override"
                    )),
                )
            }
        }
        _ => (
            0.0,
            Some(
                "telemetry side file: no absolute times to align by, so its first fix is taken \
                 as clip time 0; set metadata.telemetry_offset_s to override"
                    .into(),
            ),
        ),
    }
}

/// Aligns loaded telemetry to frames at `frame_times` (NaN: unknown) and summarises it.
/// `source_frames[k]` is the video frame of sampled frame k, when known.
pub fn clip_telemetry(
    loaded: &LoadedTelemetry,
    frame_times: &[f64],
    source_frames: &[Option<u32>],
) -> ClipTelemetry {
    let (source, counts, ignored, imu_axes, mut frames) = match &loaded.telemetry {
        Some(t) => {
            let (axes, applied) = ImuToCamera::for_telemetry(t);
            (
                Some(t.source),
                (t.gps.len(), t.accel.len(), t.gyro.len()),
                t.ignored_streams.clone(),
                applied,
                align_to_frames(t, frame_times, &axes),
            )
        }
        None => (None, (0, 0, 0), Vec::new(), None, Vec::new()),
    };
    frames
        .iter_mut()
        .zip(source_frames)
        .for_each(|(f, s)| f.source_frame = *s);
    ClipTelemetry {
        source,
        gps_source: loaded.gps_source,
        gps_samples: counts.0,
        accel_samples: counts.1,
        gyro_samples: counts.2,
        imu_axes,
        warnings: loaded.warnings.clone(),
        ignored_streams: ignored,
        stationary: stationary_stretches(&frames),
        frames,
        distance_sampling: None,
    }
}

impl ClipTelemetry {
    /// The stored record (`telemetry.json`), when it parses and has usable samples.
    pub fn from_json(bytes: &[u8]) -> Option<Self> {
        serde_json::from_slice::<Self>(bytes)
            .ok()
            .filter(|t| t.is_usable())
    }
}

/// A GeoJSON `FeatureCollection` of a job: the GPS track of its frames (`gps`) and its visual
/// trajectory (`trajectory`, camera centres in the first camera's frame, x right, y down,
/// z forward) with every chained step scaled to the GPS distance between its frames and the
/// horizontal plane (x, z) rotated and shifted onto east/north by least squares (2D Procrustes,
/// no scale: the steps are metric already). `None` without any GPS fix.
pub fn geojson(
    frames: &[FrameTelemetry],
    trajectory: &[(u32, [f64; 3])],
) -> Option<serde_json::Value> {
    let origin = frames.iter().find_map(|f| f.gps)?;
    let gps_line: Vec<serde_json::Value> = frames
        .iter()
        .filter_map(|f| f.gps)
        .map(|g| serde_json::json!([g.lon, g.lat]))
        .collect();
    // Metric camera centres: each unit step scaled by the GPS distance of its frames.
    let mut metric: Vec<(u32, [f64; 2])> = Vec::with_capacity(trajectory.len());
    let mut scaled_steps = 0usize;
    for (k, &(frame, p)) in trajectory.iter().enumerate() {
        let Some(&(prev_frame, prev)) = k.checked_sub(1).and_then(|p| trajectory.get(p)) else {
            metric.push((frame, [p[0], p[2]]));
            continue;
        };
        let step = [p[0] - prev[0], p[2] - prev[2]];
        let scale = prior::gps_distance(frames, prev_frame, frame).map(|d| {
            scaled_steps += 1;
            let len =
                ((p[0] - prev[0]).powi(2) + (p[1] - prev[1]).powi(2) + (p[2] - prev[2]).powi(2))
                    .sqrt();
            if len > 0.0 {
                d / len
            } else {
                0.0
            }
        });
        let s = scale.unwrap_or(1.0);
        let last = metric[k - 1].1;
        metric.push((frame, [last[0] + s * step[0], last[1] + s * step[1]]));
    }
    // Procrustes over frames with both a metric centre and a GPS fix.
    let pairs: Vec<([f64; 2], [f64; 2])> = metric
        .iter()
        .filter_map(|&(frame, xz)| {
            let g = frames.get(frame as usize)?.gps?;
            Some((xz, east_north_m(&origin, &g)))
        })
        .collect();
    let n = pairs.len().max(1) as f64;
    let (mut ca, mut cb) = ([0.0; 2], [0.0; 2]);
    for (a, b) in &pairs {
        ca = [ca[0] + a[0] / n, ca[1] + a[1] / n];
        cb = [cb[0] + b[0] / n, cb[1] + b[1] / n];
    }
    let (mut dot, mut cross) = (0.0, 0.0);
    for (a, b) in &pairs {
        let (a, b) = ([a[0] - ca[0], a[1] - ca[1]], [b[0] - cb[0], b[1] - cb[1]]);
        dot += a[0] * b[0] + a[1] * b[1];
        cross += a[0] * b[1] - a[1] * b[0];
    }
    let theta = cross.atan2(dot);
    let (c, s) = (theta.cos(), theta.sin());
    let place = |xz: [f64; 2]| {
        let (x, z) = (xz[0] - ca[0], xz[1] - ca[1]);
        [c * x - s * z + cb[0], s * x + c * z + cb[1]]
    };
    let rms = (pairs
        .iter()
        .map(|(a, b)| {
            let p = place(*a);
            (p[0] - b[0]).powi(2) + (p[1] - b[1]).powi(2)
        })
        .sum::<f64>()
        / n)
        .sqrt();
    let trajectory_line: Vec<serde_json::Value> = metric
        .iter()
        .map(|&(_, xz)| {
            let [lon, lat] = lon_lat_from_east_north(&origin, place(xz));
            serde_json::json!([lon, lat])
        })
        .collect();
    Some(serde_json::json!({
        "type": "FeatureCollection",
        "features": [
            {"type": "Feature",
             "properties": {"name": "gps", "frames": frames.iter().filter(|f| f.gps.is_some()).count()},
             "geometry": {"type": "LineString", "coordinates": gps_line}},
            {"type": "Feature",
             "properties": {
                "name": "trajectory",
                "frames": metric.iter().map(|m| m.0).collect::<Vec<_>>(),
                "steps_scaled_by_gps": scaled_steps,
                "fit_rms_m": rms,
             },
             "geometry": {"type": "LineString", "coordinates": trajectory_line}},
        ],
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camm(kind: u16, fields: &[&[u8]]) -> Vec<u8> {
        let mut out = vec![0, 0];
        out.extend_from_slice(&kind.to_le_bytes());
        fields.iter().for_each(|f| out.extend_from_slice(f));
        out
    }

    #[test]
    fn camm_gyro_and_full_gps_samples_decode_and_unknown_types_are_errors() {
        let mut t = Telemetry::new(TelemetrySource::Camm);
        let f = |v: f32| v.to_le_bytes().to_vec();
        let d = |v: f64| v.to_le_bytes().to_vec();
        camm_sample(&camm(2, &[&f(0.1), &f(-0.2), &f(0.3)]), 1.5, &mut t).unwrap();
        assert_eq!(t.gyro.len(), 1);
        assert!((t.gyro[0].xyz[1] + 0.2).abs() < 1e-6 && t.gyro[0].t == 1.5);
        let gps = camm(
            6,
            &[
                &d(1.0e9),
                &3i32.to_le_bytes(),
                &d(48.1),
                &d(11.5),
                &f(520.0),
                &f(3.0),
                &f(5.0),
                &f(3.0),
                &f(4.0),
                &f(0.0),
                &f(0.5),
            ],
        );
        camm_sample(&gps, 2.0, &mut t).unwrap();
        let g = t.gps[0];
        assert_eq!((g.lat, g.lon, g.fix), (48.1, 11.5, Some(3)));
        assert!((g.speed - 5.0).abs() < 1e-6, "|(3, 4)| east/north");
        assert!(camm_sample(&camm(9, &[]), 0.0, &mut t).is_err());
        assert!(
            camm_sample(&camm(2, &[&f(0.1)]), 0.0, &mut t).is_err(),
            "short sample"
        );
    }

    #[test]
    fn orin_names_the_body_axis_of_each_channel_and_bad_strings_are_refused() {
        // MAX `XzY`: channel 0 = X = −x, channel 1 = −Z = +y, channel 2 = Y = −z.
        let m = ImuToCamera::from_gpmf_orin("XzY").unwrap().0;
        let expected = nalgebra::Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, -1.0));
        assert_eq!(m, expected);
        // HERO5 default `ZXY`: channel 0 = Z (up = −y).
        let m = ImuToCamera::from_gpmf_orin(GOPRO_DEFAULT_ORIN).unwrap().0;
        assert_eq!(m * Vector3::x(), -Vector3::y());
        assert!((m.determinant() - 1.0).abs() < 1e-12, "a rotation");
        for bad in ["XXY", "XY", "XYZW", "ABC", ""] {
            assert!(ImuToCamera::from_gpmf_orin(bad).is_none(), "{bad}");
        }
    }

    #[test]
    fn gyro_integration_recovers_a_constant_yaw_rate() {
        // 0.5 rad/s about the camera's y axis (yaw) for 1 s at 200 Hz.
        let gyro: Vec<ImuSample> = (0..=200)
            .map(|k| ImuSample {
                t: k as f64 / 200.0,
                xyz: [0.0, 0.5, 0.0],
            })
            .collect();
        let q = integrate_gyro(&gyro, 0.0, 1.0, &ImuToCamera::default()).unwrap();
        // Camera turned by +0.5 rad about y; points map by the inverse.
        let expected = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, -0.5, 0.0));
        assert!(q.angle_to(&expected) < 1e-9, "{q:?}");
        assert!(integrate_gyro(&gyro, 0.5, 2.0, &ImuToCamera::default()).is_none());
    }
}
