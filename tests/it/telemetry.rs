//! Camera telemetry: GPMF of the shared GoPro files (sample counts, a plausible track), its
//! axis order checked against physics (gravity, the camera's own GRAV vector, image motion),
//! broken and absent telemetry reported and ignored, GPX and NMEA side files and their time
//! alignment, alignment to frames with distance sampling and stationary flags, and the telemetry
//! motion prior against the learned regressor's on synthetic drives with a simulated gyro (bias
//! and noise, seeded).
//!
//! Tests on `../shared/data` skip with a printed message when it is absent.

use std::path::{Path, PathBuf};

use nalgebra::{Rotation3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr_free::gaussian;

use dashpose::api::time::rfc3339_from_millis;
use dashpose::domain::UnixMillis;
use dashpose::geometry::{pose_auc, RelativePose};
use dashpose::pipeline::{Pipeline, PipelineConfig};
use dashpose::telemetry::prior::{combine, gyro_rotation, pair_prior};
use dashpose::telemetry::sidecar::{parse_gpx, parse_nmea};
use dashpose::telemetry::{
    align_to_frames, haversine_m, load_clip_telemetry, plan_distance_sampling, read_clip_telemetry,
    sample_by_distance, stationary_stretches, video_creation_unix_s, video_frame_times, GpsSample,
    ImuSample, ImuToCamera, SamplingError, Telemetry, TelemetrySource,
};

use crate::cli::{dashpose, shared_data};

/// Standard normal samples from a seeded RNG (Box–Muller), without another dependency.
mod rand_distr_free {
    use rand::Rng;
    pub fn gaussian(rng: &mut impl Rng) -> f64 {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.gen();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

fn gopro(name: &str) -> Option<PathBuf> {
    let path = shared_data()?.join("gopro_gpmf_videos").join(name);
    if !path.exists() {
        eprintln!("skipping: {} is absent", path.display());
        return None;
    }
    Some(path)
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// The GoPro MAX clip: 10.5 s of walking, GPS5 at ~18 Hz, ACCL and GYRO at ~200 Hz
/// (gopro/gpmf-parser's documented rates for this camera), near the `location` the file's
/// metadata states (+33.1268 -117.3273).
#[test]
fn gopro_max_gpmf_has_gps_and_imu_with_plausible_counts_and_track() {
    let Some(path) = gopro("max-heromode.mp4") else {
        return;
    };
    let report = read_clip_telemetry(&path);
    let t = report.telemetry.expect("telemetry");
    assert_eq!(t.source, TelemetrySource::Gpmf);
    println!(
        "max-heromode.mp4: gps {} accel {} gyro {} (ignored streams {:?}, imu axes {:?}, warnings {:?})",
        t.gps.len(),
        t.accel.len(),
        t.gyro.len(),
        t.ignored_streams,
        t.imu_axes,
        report.warnings
    );
    let span = t.gps.last().unwrap().t - t.gps[0].t;
    // Rates: counts over the clip's 10.5 s within a tenth of the nominal rate.
    let rate = |n: usize| n as f64 / 10.5;
    assert!(
        (16.0..=20.0).contains(&rate(t.gps.len())),
        "gps {}",
        t.gps.len()
    );
    assert!(
        (180.0..=220.0).contains(&rate(t.accel.len())),
        "accel {}",
        t.accel.len()
    );
    assert!(
        (180.0..=220.0).contains(&rate(t.gyro.len())),
        "gyro {}",
        t.gyro.len()
    );
    assert!(span > 9.0, "gps spans {span} s");
    for g in &t.gps {
        assert!(
            (g.lat - 33.1268).abs() < 0.01 && (g.lon + 117.3273).abs() < 0.01,
            "{g:?}"
        );
        assert!(g.speed >= 0.0 && g.speed < 5.0, "walking speed: {g:?}");
    }
    let fixed = t
        .gps
        .iter()
        .filter(|g| g.fix.is_some_and(|f| f >= 2))
        .count();
    println!("gps with a 2D/3D fix: {fixed}");
    let track: f64 = t.gps.windows(2).map(|w| haversine_m(&w[0], &w[1])).sum();
    println!("track length {track:.1} m over {span:.1} s");
    assert!((2.0..60.0).contains(&track), "walking 10 s: {track} m");
    // Gravity: the accelerometer's mean magnitude is ~9.81 m/s² when the camera is handheld.
    let g_mean = t.accel.iter().map(|s| norm(s.xyz)).sum::<f64>() / t.accel.len() as f64;
    assert!((8.8..10.8).contains(&g_mean), "mean |accel| {g_mean}");
    assert!(t.gyro.iter().all(|s| norm(s.xyz) < 20.0), "gyro in rad/s");
    assert!(t
        .ignored_streams
        .iter()
        .any(|s| s == "MAGN" || s == "CORI" || s == "GRAV"));
    assert!(t.gps.windows(2).all(|w| w[1].t >= w[0].t), "time increases");

    // Aligned to the clip's 315 frames at 29.97 fps: every frame inside the GPS record has a
    // fix and a gyro increment.
    let times: Vec<f64> = (0..315).map(|k| k as f64 / 29.97).collect();
    let frames = align_to_frames(&t, &times, &ImuToCamera::default());
    let with_gps = frames.iter().filter(|f| f.gps.is_some()).count();
    let with_gyro = frames
        .iter()
        .filter(|f| f.rotation_from_prev_wxyz.is_some())
        .count();
    println!("frames with gps {with_gps}, with a gyro increment {with_gyro} of 315");
    assert!(with_gps > 280 && with_gyro > 300, "{with_gps} {with_gyro}");
    let kept = sample_by_distance(&frames, 1.0, 30);
    println!(
        "kept every 1 m: {} frames; stationary {:?}",
        kept.len(),
        stationary_stretches(&frames)
    );
    assert!(kept.windows(2).all(|w| w[1] > w[0]));
    assert!(kept.len() >= 2 && kept.len() < 100, "{}", kept.len());
}

#[test]
fn karma_has_imu_but_no_gps_and_files_without_telemetry_are_reported() {
    if let Some(path) = gopro("karma.mp4") {
        let t = read_clip_telemetry(&path).telemetry.expect("telemetry");
        println!(
            "karma.mp4: gps {} accel {} gyro {}",
            t.gps.len(),
            t.accel.len(),
            t.gyro.len()
        );
        assert!(t.gps.is_empty());
        assert!(t.accel.len() > 1000 && t.gyro.len() > 1000);
    }
    let dir = tempfile::tempdir().expect("tempdir");
    // Not an MP4 at all.
    let junk = dir.path().join("junk.mp4");
    std::fs::write(&junk, b"\x89PNG\r\n\x1a\n not a video").expect("write");
    let r = read_clip_telemetry(&junk);
    assert!(r.telemetry.is_none());
    assert!(r.warnings[0].contains("not an MP4"), "{:?}", r.warnings);
    // A missing file is a warning too.
    let r = read_clip_telemetry(&dir.path().join("absent.mp4"));
    assert!(r.telemetry.is_none() && !r.warnings.is_empty());
    // The shared GoPro file cut short (an interrupted copy): reported, never a panic.
    if let Some(path) = gopro("max-heromode.mp4") {
        let bytes = std::fs::read(&path).expect("read");
        for cut in [100_000usize, 1_000_000, bytes.len() - 20_000] {
            let short = dir.path().join(format!("cut{cut}.mp4"));
            std::fs::write(&short, &bytes[..cut]).expect("write");
            let r = read_clip_telemetry(&short);
            println!(
                "cut at {cut}: telemetry {} warnings {:?}",
                r.telemetry.is_some(),
                r.warnings
            );
            assert!(r.telemetry.is_some() || !r.warnings.is_empty());
        }
        // A GPMF payload with garbage inside: the broken samples are skipped with warnings and
        // the others still parse.
        let mut broken = bytes.clone();
        let gpmd_sample = find(&broken, b"DEVC").expect("a DEVC in the file");
        broken[gpmd_sample + 6..gpmd_sample + 8].copy_from_slice(&[0xff, 0xff]);
        let path = dir.path().join("broken.mp4");
        std::fs::write(&path, &broken).expect("write");
        let r = read_clip_telemetry(&path);
        let t = r.telemetry.expect("the other payloads");
        println!(
            "broken payload: warnings {:?}, gps {}",
            t.warnings,
            t.gps.len()
        );
        assert!(!t.warnings.is_empty() && !t.gps.is_empty());
    }
}

fn find(haystack: &[u8], needle: &[u8]) -> Option<usize> {
    haystack.windows(needle.len()).position(|w| w == needle)
}

#[test]
fn gpx_and_nmea_side_files_parse_and_bad_lines_are_reported() {
    let gpx = r#"<?xml version="1.0"?><gpx><trk><trkseg>
      <trkpt lat="48.1000" lon="11.5000"><ele>520.0</ele><time>2026-12-13T10:00:00Z</time></trkpt>
      <trkpt lat="48.1001" lon="11.5000"><ele>520.5</ele><time>2026-12-13T10:00:01Z</time></trkpt>
      <trkpt lat="48.1002" lon="11.5000"><time>2026-12-13T10:00:02.5Z</time><speed>7.4</speed></trkpt>
      <trkpt lon="11.5"><time>2026-12-13T10:00:03Z</time></trkpt>
    </trkseg></trk></gpx>"#;
    let t = parse_gpx(gpx).expect("gpx");
    assert_eq!(t.gps.len(), 3);
    assert_eq!(t.warnings.len(), 1, "{:?}", t.warnings);
    assert_eq!(t.gps[2].t, 2.5);
    // 0.0001° of latitude is 11.1 m; the speed from positions over 1 s says the same.
    assert!((t.gps[0].speed - 11.12).abs() < 0.05, "{}", t.gps[0].speed);
    assert_eq!(t.gps[2].speed, 7.4);

    let nmea = "\
$GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*4C
$GPRMC,120000.00,A,4807.038,N,01131.000,E,010.0,084.4,131226,,,A*5C
$GPRMC,120001.00,A,4807.038,N,01131.008,E,010.0,084.4,131226,,,A*55
$GPRMC,120002.00,A,4807.038,N,01131.016,E,010.0,084.4,131226,,,A*FF
$GPRMC,120003.00,V,4807.038,N,01131.024,E,000.0,084.4,131226,,,N*4A
";
    let t = parse_nmea(&fix_checksums(nmea, 3)).expect("nmea");
    assert_eq!(
        t.gps.len(),
        2,
        "the bad checksum and the void fix are skipped"
    );
    assert_eq!(t.warnings.len(), 1, "{:?}", t.warnings);
    assert!(t.warnings[0].contains("checksum"));
    assert!((t.gps[0].lat - (48.0 + 7.038 / 60.0)).abs() < 1e-9);
    assert!((t.gps[0].speed - 5.144).abs() < 0.01, "10 knots");
    assert_eq!(t.gps[0].fix, Some(3));
    assert_eq!(t.gps[0].dop, Some(0.9));
    assert!((t.gps[0].alt - 545.4).abs() < 1e-9);
    assert_eq!(t.gps[1].t, 1.0);
    assert!(parse_nmea("garbage\n").is_err());
}

/// Rewrites each sentence's checksum to the right one, except line `bad` (0-based).
fn fix_checksums(text: &str, bad: usize) -> String {
    text.lines()
        .enumerate()
        .map(|(n, line)| {
            let body = &line[1..line.find('*').expect("*")];
            let sum = body.bytes().fold(0u8, |a, b| a ^ b);
            let sum = if n == bad { sum ^ 0x5a } else { sum };
            format!("${body}*{sum:02X}\n")
        })
        .collect()
}

#[test]
fn stationary_stretches_are_flagged_and_skipped_by_distance_sampling() {
    // 10 m/s for 3 s, stopped for 4 s, 10 m/s for 3 s; 10 Hz GPS and frames.
    let mut t = Telemetry::new(TelemetrySource::Gpx);
    let mut north = 0.0;
    for k in 0..100 {
        let time = k as f64 * 0.1;
        let speed = if (3.0..7.0).contains(&time) {
            0.0
        } else {
            10.0
        };
        t.gps.push(GpsSample {
            t: time,
            lat: 48.0 + north / 111_195.0,
            lon: 11.0,
            alt: 500.0,
            speed,
            fix: Some(3),
            dop: None,
        });
        north += speed * 0.1;
    }
    let times: Vec<f64> = (0..100).map(|k| k as f64 * 0.1).collect();
    let frames = align_to_frames(&t, &times, &ImuToCamera::default());
    let stretches = stationary_stretches(&frames);
    assert_eq!(stretches.len(), 1, "{stretches:?}");
    let [a, b] = stretches[0];
    assert!(
        (29..=31).contains(&a) && (68..=70).contains(&b),
        "{stretches:?}"
    );
    let kept = sample_by_distance(&frames, 5.0, 10);
    assert!(
        kept.iter().all(|&k| !frames[k as usize].stationary),
        "{kept:?}"
    );
    // 60 m of driving at one frame per 5 m: about 12 frames.
    assert!((10..=14).contains(&kept.len()), "{kept:?}");
}

// ---------------------------------------------------------------------------------------------
// GPMF axis order (ORIN) against physics.

fn angle_deg(a: Vector3<f64>, b: Vector3<f64>) -> f64 {
    a.angle(&b).to_degrees()
}

/// Mean direction of gravity (minus the mean specific force) in camera axes under `axes`.
fn gravity_in_camera(t: &Telemetry, axes: &ImuToCamera) -> Vector3<f64> {
    let sum: Vector3<f64> = t.accel.iter().map(|s| axes.0 * Vector3::from(s.xyz)).sum();
    -sum.normalize()
}

/// Shift `s` (pixels) minimising the mean absolute difference between `b[x + s]` and `a[x]`:
/// how far the content moved from profile `a` to profile `b`.
fn profile_shift(a: &[f64], b: &[f64], max: i64) -> i64 {
    let n = a.len() as i64;
    (-max..=max)
        .map(|s| {
            let (lo, hi) = ((-s).max(0), (n - s).min(n));
            let d: f64 = (lo..hi)
                .map(|x| (b[(x + s) as usize] - a[x as usize]).abs())
                .sum::<f64>()
                / (hi - lo) as f64;
            (d, s)
        })
        .min_by(|x, y| x.0.total_cmp(&y.0))
        .map_or(0, |(_, s)| s)
}

fn column_and_row_means(image: &image::GrayImage) -> (Vec<f64>, Vec<f64>) {
    let (w, h) = image.dimensions();
    let mut cols = vec![0.0; w as usize];
    let mut rows = vec![0.0; h as usize];
    for (x, y, p) in image.enumerate_pixels() {
        cols[x as usize] += f64::from(p[0]) / f64::from(h);
        rows[y as usize] += f64::from(p[0]) / f64::from(w);
    }
    (cols, rows)
}

/// The MAX writes `ORIN = XzY`. Mapped by it, three physical facts of the clip hold; unmapped
/// (the sensor channels taken as camera axes: the same y, x and z negated) the last two fail:
/// 1. gravity (−ACCL) points down the image (+y): the camera is hand-held upright, pitched
///    toward the sidewalk; tolerance 15° for that pitch;
/// 2. it agrees with the camera's own fused gravity vector (GRAV, 30 Hz) within 3° (two
///    estimates of one direction from the same accelerometer, one filtered);
/// 3. over frames 298→314 (the walker turns right at the end) the gyro's yaw and pitch have the
///    signs of the image motion — content pans left for a right turn (+y rotation), moves up for
///    a downward pitch (−x rotation) — and the focal lengths they imply (image shift / tan angle)
///    are those of a ~90–120° lens on 848 px (250–700 px).
#[test]
fn gopro_max_orin_axis_order_agrees_with_gravity_the_cameras_grav_and_image_motion() {
    let Some(path) = gopro("max-heromode.mp4") else {
        return;
    };
    let t = read_clip_telemetry(&path).telemetry.expect("telemetry");
    assert_eq!(t.imu_axes.as_deref(), Some("XzY"), "the MAX's ORIN");
    let (axes, applied) = ImuToCamera::for_telemetry(&t);
    assert_eq!(applied.as_deref(), Some("XzY"));
    let down = gravity_in_camera(&t, &axes);
    let unmapped = gravity_in_camera(&t, &ImuToCamera::default());
    let grav: Vector3<f64> = t.gravity.iter().map(|s| Vector3::from(s.xyz)).sum();
    let grav = grav.normalize();
    println!(
        "ORIN {:?}: gravity in camera axes {:.3?} ({:.1}° from +y), GRAV ({} samples) {:.3?}, \
         ACCL vs GRAV {:.2}° (unmapped {:.2}°)",
        t.imu_axes,
        down.as_slice(),
        angle_deg(down, Vector3::y()),
        t.gravity.len(),
        grav.as_slice(),
        angle_deg(down, grav),
        angle_deg(unmapped, grav)
    );
    assert!(angle_deg(down, Vector3::y()) < 15.0);
    assert!(angle_deg(down, grav) < 3.0);
    assert!(t.gravity.len() > 250, "GRAV at ~30 Hz over 10.5 s");
    assert!(
        angle_deg(unmapped, grav) > 10.0,
        "unmapped, the forward tilt flips"
    );

    // Image motion over the final turn against the gyro, frames at their sample-table times.
    let dir = tempfile::tempdir().expect("tempdir");
    let decoded = dashpose::pipeline::decode::decode_video(
        &path,
        dashpose::pipeline::decode::Sampling::All,
        dir.path(),
        &dashpose::pipeline::decode::DecodeLimits::default(),
    )
    .expect("decode");
    let (first, last) = (298u32, 314u32);
    let (mut dx, mut dy) = (0i64, 0i64);
    let mut prev: Option<(Vec<f64>, Vec<f64>)> = None;
    for k in first..=last {
        let image = image::open(&decoded[k as usize].path)
            .expect("frame")
            .to_luma8();
        let profiles = column_and_row_means(&image);
        if let Some((cols, rows)) = &prev {
            dx += profile_shift(cols, &profiles.0, 40);
            dy += profile_shift(rows, &profiles.1, 30);
        }
        prev = Some(profiles);
    }
    let times = video_frame_times(&path).expect("frame times");
    let yaw_pitch = |axes: &ImuToCamera| {
        let frames = align_to_frames(&t, &times, axes);
        let r_j_i = gyro_rotation(&frames, first, last).expect("gyro covers the turn");
        // The camera's own rotation (orientation of j in i) is the inverse point map.
        let w = r_j_i.inverse().scaled_axis();
        (w.y.to_degrees(), w.x.to_degrees())
    };
    let (yaw, pitch) = yaw_pitch(&axes);
    let (_, unmapped_pitch) = yaw_pitch(&ImuToCamera::default());
    let f_yaw = dx.abs() as f64 / yaw.to_radians().tan().abs();
    let f_pitch = dy.abs() as f64 / pitch.to_radians().tan().abs();
    println!(
        "frames {first}→{last}: image shift ({dx}, {dy}) px; gyro yaw {yaw:.1}°, pitch {pitch:.1}° \
         (unmapped pitch {unmapped_pitch:.1}°); focal from yaw {f_yaw:.0} px, from pitch {f_pitch:.0} px"
    );
    assert!(yaw > 10.0 && dx < -50, "a right turn pans the content left");
    assert!(
        pitch < -3.0 && dy < -20,
        "pitching down moves the content up"
    );
    assert!(
        unmapped_pitch > 0.0,
        "unmapped, the pitch has the wrong sign"
    );
    assert!((250.0..700.0).contains(&f_yaw) && (250.0..700.0).contains(&f_pitch));
}

/// The HERO5 (karma.mp4) writes no ORIN: the default order (Z, X, Y, which its ACCL stream name
/// "up/down, right/left, forward/back" states) puts gravity down the image on the drone's
/// gimbal-levelled camera (tolerance 10°: the gimbal holds it level, a drone banks a little).
#[test]
fn karma_without_orin_uses_the_default_axis_order_and_gravity_points_down_the_image() {
    let Some(path) = gopro("karma.mp4") else {
        return;
    };
    let t = read_clip_telemetry(&path).telemetry.expect("telemetry");
    assert_eq!(t.imu_axes, None);
    let (axes, applied) = ImuToCamera::for_telemetry(&t);
    assert_eq!(applied.as_deref(), Some("ZXY"));
    let down = gravity_in_camera(&t, &axes);
    println!(
        "karma.mp4: default order {applied:?}, gravity {:.3?}, {:.1}° from +y",
        down.as_slice(),
        angle_deg(down, Vector3::y())
    );
    assert!(angle_deg(down, Vector3::y()) < 10.0);
}

// ---------------------------------------------------------------------------------------------
// Distance sampling and side-file alignment.

/// A GPX log at 10 Hz starting at Unix time `start`: `speed(t)` m/s due north.
pub fn gpx_log(start: f64, seconds: f64, speed: impl Fn(f64) -> f64) -> String {
    let mut out = String::from(r#"<?xml version="1.0"?><gpx><trk><trkseg>"#);
    let mut north = 0.0;
    let mut k = 0;
    while (k as f64) * 0.1 <= seconds {
        let t = k as f64 * 0.1;
        let unix = start + t;
        let time = rfc3339_from_millis(UnixMillis((unix * 1000.0).round() as i64));
        out.push_str(&format!(
            r#"<trkpt lat="{:.8}" lon="-117.3273"><ele>10</ele><time>{time}</time></trkpt>"#,
            33.1268 + north / 111_195.0,
        ));
        north += speed(t) * 0.1;
        k += 1;
    }
    out.push_str("</trkseg></trk></gpx>");
    out
}

/// `every_m` on the MAX's own GPS (walking ~1.3 m/s, no stop), and on a side file with a 4 s
/// stop aligned by the video's creation time: stationary frames are skipped and listed, never
/// kept; a clip without GPS is a clear error.
#[test]
fn distance_sampling_keeps_a_frame_per_step_and_lists_stationary_stretches() {
    let Some(path) = gopro("max-heromode.mp4") else {
        return;
    };
    let times = video_frame_times(&path).expect("frame times");
    let own = load_clip_telemetry(&path, None, None);
    for every_m in [1.0, 5.0] {
        let plan = plan_distance_sampling(own.telemetry.as_ref(), &times, every_m, "")
            .expect("the MAX has GPS");
        println!(
            "max-heromode.mp4 every_m {every_m}: kept {} of {} frames ({:?}), {} without GPS, skipped {:?}",
            plan.kept_source_frames.len(),
            plan.source_frames,
            plan.kept_source_frames,
            plan.kept_without_gps,
            plan.skipped
        );
        // 13.6 m walked (measured above): about 13.6 / every_m steps plus the first frame.
        let expected = 13.6 / every_m + 1.0;
        let kept = plan.kept_source_frames.len() as f64;
        assert!(
            (kept - expected).abs() <= expected * 0.3 + 1.0,
            "{kept} vs {expected}"
        );
        assert!(plan.skipped.is_empty(), "walking all along");
    }

    // The side file starts 1 s before the video's creation time (clip time −1 s); stopped from
    // clip time 3 s to 7 s.
    let created = video_creation_unix_s(&path).expect("mvhd creation time");
    let gpx = gpx_log(created - 1.0, 12.0, |t| {
        if (4.0..8.0).contains(&t) {
            0.0
        } else {
            2.0
        }
    });
    let loaded = load_clip_telemetry(&path, Some(gpx.as_bytes()), None);
    assert_eq!(loaded.gps_source, Some(TelemetrySource::Gpx));
    let t = loaded.telemetry.as_ref().expect("telemetry");
    assert!(
        (t.gps[0].t + 1.0).abs() < 1e-6,
        "aligned by creation time: first fix at clip time −1 s ({})",
        t.gps[0].t
    );
    assert!(!t.accel.is_empty(), "the clip's IMU stays");
    let plan = plan_distance_sampling(Some(t), &times, 1.0, "").expect("side-file GPS");
    println!(
        "side file with a stop, every_m 1: kept {} ({:?}), skipped {:?}",
        plan.kept_source_frames.len(),
        plan.kept_source_frames,
        plan.skipped
    );
    assert_eq!(plan.skipped.len(), 1, "{:?}", plan.skipped);
    let stop = &plan.skipped[0];
    assert_eq!(stop.reason, "stationary");
    // Clip times 3–7 s at 29.97 fps: frames ~90–210 (±6 frames for the interpolated speed).
    assert!((84..=96).contains(&stop.first_source_frame), "{stop:?}");
    assert!((204..=216).contains(&stop.last_source_frame), "{stop:?}");
    assert!(plan
        .kept_source_frames
        .iter()
        .all(|&k| k < stop.first_source_frame || k > stop.last_source_frame));
    // 2 m/s for 3 s + 3.5 s: ~13 m at one frame a metre, plus the first.
    assert!((11..=16).contains(&plan.kept_source_frames.len()));

    // Explicit offsets win; a log far from the creation time falls back to its first fix = 0.
    let shifted = load_clip_telemetry(&path, Some(gpx.as_bytes()), Some(2.5));
    assert!((shifted.telemetry.expect("t").gps[0].t - 2.5).abs() < 1e-6);
    let far = gpx_log(created + 8.0 * 3600.0, 12.0, |_| 2.0);
    let far = load_clip_telemetry(&path, Some(far.as_bytes()), None);
    assert!(far.telemetry.expect("t").gps[0].t.abs() < 1e-9);
    assert!(
        far.warnings
            .iter()
            .any(|w| w.contains("telemetry_offset_s")),
        "{:?}",
        far.warnings
    );
    // A broken side file is a warning; the clip's own GPS stays.
    let broken = load_clip_telemetry(&path, Some(b"not a track"), None);
    assert_eq!(broken.gps_source, None);
    assert_eq!(broken.telemetry.expect("own").gps.len(), 191);
    assert!(broken.warnings.iter().any(|w| w.contains("side file")));

    // No GPS at all: an error that says what to do.
    if let Some(karma) = gopro("karma.mp4") {
        let k = load_clip_telemetry(&karma, None, None);
        let err = plan_distance_sampling(
            k.telemetry.as_ref(),
            &video_frame_times(&karma).expect("times"),
            5.0,
            "no GPS stream",
        )
        .unwrap_err();
        assert!(matches!(err, SamplingError::NoGps { .. }));
        assert!(err.to_string().contains("telemetry"), "{err}");
    }
}

// ---------------------------------------------------------------------------------------------
// The telemetry prior against the regressor's on synthetic drives.

/// Gyro rate, Hz (GoPro ~200 Hz, phones 100–400 Hz).
const GYRO_HZ: f64 = 200.0;
/// Simulated gyro: white noise per sample and a constant bias per axis, rad/s. Consumer MEMS
/// after factory calibration: noise ~0.005 rad/s at 200 Hz, bias up to ~0.3°/s (0.005 rad/s).
const GYRO_NOISE: f64 = 0.005;
const GYRO_BIAS: f64 = 0.005;

/// Gyro samples consistent with camera-to-world poses `w_from_k` at `times`: between frames the
/// body rate is constant (the log of the relative rotation over the interval), in camera axes.
fn simulate_gyro(w_from_k: &[RelativePose], times: &[f64], seed: u64) -> Vec<ImuSample> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let bias = Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng)) * GYRO_BIAS;
    let mut out = Vec::new();
    let mut t = times[0];
    for k in 0..w_from_k.len() - 1 {
        let dt = times[k + 1] - times[k];
        // Orientation of camera k+1 in camera k: R_k_{k+1} = R_w_k^T R_w_{k+1}.
        let step: Rotation3<f64> = w_from_k[k].rotation.inverse() * w_from_k[k + 1].rotation;
        let omega = step.scaled_axis() / dt;
        while t < times[k + 1] {
            let noise = Vector3::new(gaussian(&mut rng), gaussian(&mut rng), gaussian(&mut rng));
            let w = omega + bias + noise * GYRO_NOISE;
            out.push(ImuSample {
                t,
                xyz: [w.x, w.y, w.z],
            });
            t += 1.0 / GYRO_HZ;
        }
    }
    out.push(ImuSample {
        t,
        xyz: out.last().map_or([0.0; 3], |s| s.xyz),
    });
    out
}

struct Drive {
    dir: tempfile::TempDir,
    poses: Vec<RelativePose>,
    times: Vec<f64>,
}

/// A synthetic drive made by `dashpose synth` (a seed the regressor was not trained on).
fn synth_drive(seed: u64, frames: usize) -> Drive {
    let dir = tempfile::tempdir().expect("tempdir");
    let seq = dir.path().join("seq");
    let o = dashpose(&[
        "synth",
        "--out",
        seq.to_str().unwrap(),
        "--frames",
        &frames.to_string(),
        "--size",
        "640x194",
        "--seed",
        &seed.to_string(),
    ]);
    assert!(
        o.status.success(),
        "synth: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let poses = dashpose::dataset::read_poses(&seq.join("poses.txt")).expect("poses");
    let times = dashpose::dataset::parse_times(
        &std::fs::read_to_string(seq.join("times.txt")).expect("times"),
        "times.txt",
    )
    .expect("times");
    Drive { dir, poses, times }
}

impl Drive {
    fn seq(&self) -> PathBuf {
        self.dir.path().join("seq")
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn frame_index(name: &str) -> u32 {
    Path::new(name)
        .file_stem()
        .and_then(|s| s.to_str())
        .and_then(|s| s.parse().ok())
        .expect("frame name NNNNNN.png")
}

/// Per pair (gap 5..13): errors of the telemetry prior, the regressor prior and their
/// combination against ground truth. Needs the regressor's ONNX Runtime; the drive is one the
/// regressor never saw.
#[test]
fn gyro_prior_beats_the_regressor_rotation_on_a_synthetic_drive_with_simulated_imu() {
    let drive = synth_drive(21, 40);
    let gyro = simulate_gyro(&drive.poses, &drive.times, 5);
    let mut telemetry = Telemetry::new(TelemetrySource::Camm);
    telemetry.gyro = gyro;
    let frames = align_to_frames(&telemetry, &drive.times, &ImuToCamera::default());
    let pairs =
        dashpose::dataset::read_pairs(&drive.seq().join("pairs_gap5-13.txt")).expect("pairs");
    let config = PipelineConfig {
        mode: dashpose::pipeline::Mode::Regressor,
        ..PipelineConfig::service()
    };
    let mut pipeline = match Pipeline::new(config) {
        Ok(p) => p,
        Err(e) => panic!("the regressor needs ONNX Runtime (third_party/): {e}"),
    };
    let calib = dashpose::dataset::read_calib(&drive.seq().join("calib.txt")).expect("calib");
    let k = calib.intrinsics;
    let mut features = std::collections::HashMap::new();
    let (mut tel_r, mut tel_t, mut reg_r, mut reg_t, mut comb) =
        (vec![], vec![], vec![], vec![], vec![]);
    for pair in &pairs {
        for name in [&pair.name_a, &pair.name_b] {
            if !features.contains_key(name) {
                let image = image::open(drive.seq().join("images").join(name))
                    .expect("frame")
                    .to_luma8();
                features.insert(name.clone(), pipeline.extract(&image).expect("features").0);
            }
        }
        let (i, j) = (frame_index(&pair.name_a), frame_index(&pair.name_b));
        let tel = pair_prior(&frames, i, j).expect("gyro covers the pair");
        let e = tel.pose.error_against(&pair.b_from_a);
        tel_r.push(e.rotation_deg);
        tel_t.push(e.translation_deg);
        let reg = pipeline
            .estimate_pair(&features[&pair.name_a], &features[&pair.name_b], &k, &k)
            .prior
            .expect("regressor prior");
        let e = reg.error_against(&pair.b_from_a);
        reg_r.push(e.rotation_deg);
        reg_t.push(e.translation_deg);
        let (c, _) = combine(Some(&tel.pose), Some(&reg));
        comb.push(c.expect("combined").error_against(&pair.b_from_a).max_deg());
    }
    let tel_max: Vec<f64> = tel_r.iter().zip(&tel_t).map(|(r, t)| r.max(*t)).collect();
    let reg_max: Vec<f64> = reg_r.iter().zip(&reg_t).map(|(r, t)| r.max(*t)).collect();
    let auc = |e: &[f64]| pose_auc(e, &[5.0, 10.0, 20.0]);
    println!("{} pairs (synth seed 21, gyro {GYRO_HZ} Hz, noise {GYRO_NOISE} rad/s, bias {GYRO_BIAS} rad/s)", pairs.len());
    println!("prior       median R err  median t err  AUC@5/10/20 (prior as the answer)");
    for (name, r, t, m) in [
        ("telemetry", &tel_r, &tel_t, &tel_max),
        ("regressor", &reg_r, &reg_t, &reg_max),
    ] {
        let a = auc(m);
        println!(
            "{name:<11} {:>10.3}° {:>12.3}°  {:.3}/{:.3}/{:.3}",
            median(r.clone()),
            median(t.clone()),
            a[0],
            a[1],
            a[2]
        );
    }
    let a = auc(&comb);
    println!(
        "combined    (gyro R + regressor t)        {:.3}/{:.3}/{:.3}",
        a[0], a[1], a[2]
    );
    // The simulated bias (|b| ~ 0.005·√3 rad/s) over the longest gap (1.3 s) turns the camera by
    // ~0.6°; noise averages out. So the gyro's rotation must be within 1° at the median, and
    // better than the regressor's (whose floor is about 1°, models/regressor.md).
    let (tr, rr) = (median(tel_r), median(reg_r));
    assert!(tr < 1.0, "gyro rotation median {tr}°");
    assert!(tr < rr, "gyro {tr}° vs regressor {rr}°");
}

/// The measurement of the README's "Fleet ingestion" table: AUC of the full service pipeline on
/// synthetic drives with the regressor prior alone, the telemetry prior alone and both combined.
/// Slow (three pipeline runs per pair); run with
/// `cargo test --test it telemetry_prior_auc -- --ignored --nocapture`.
#[test]
#[ignore]
fn telemetry_prior_auc_of_the_full_pipeline_on_synthetic_drives() {
    let mut rows: Vec<(&str, Vec<f64>)> = vec![
        ("regressor", vec![]),
        ("telemetry", vec![]),
        ("combined", vec![]),
        ("none", vec![]),
    ];
    for seed in [21u64, 22] {
        let drive = synth_drive(seed, 40);
        let mut telemetry = Telemetry::new(TelemetrySource::Camm);
        telemetry.gyro = simulate_gyro(&drive.poses, &drive.times, seed + 100);
        let frames = align_to_frames(&telemetry, &drive.times, &ImuToCamera::default());
        let pairs =
            dashpose::dataset::read_pairs(&drive.seq().join("pairs_gap5-13.txt")).expect("pairs");
        // SIFT + guided re-matching: the estimator whose matching the prior guides directly.
        let guided = dashpose::domain::spec::PipelineChoice {
            features: dashpose::domain::spec::FeatureStage::Sift,
            estimator: dashpose::domain::spec::Estimator::Guided,
        };
        let mut pipeline = Pipeline::new(PipelineConfig::for_job(guided)).expect("guided pipeline");
        let k = dashpose::dataset::read_calib(&drive.seq().join("calib.txt"))
            .expect("calib")
            .intrinsics;
        let mut features = std::collections::HashMap::new();
        for pair in &pairs {
            for name in [&pair.name_a, &pair.name_b] {
                if !features.contains_key(name) {
                    let image = image::open(drive.seq().join("images").join(name))
                        .expect("frame")
                        .to_luma8();
                    features.insert(name.clone(), pipeline.extract(&image).expect("features").0);
                }
            }
            let (i, j) = (frame_index(&pair.name_a), frame_index(&pair.name_b));
            let tel = pair_prior(&frames, i, j).map(|p| p.pose);
            let (a, b) = (&features[&pair.name_a], &features[&pair.name_b]);
            let error = |e: dashpose::pipeline::PairEstimate| {
                e.pose
                    .map_or(f64::INFINITY, |p| p.error_against(&pair.b_from_a).max_deg())
            };
            rows[0].1.push(error(pipeline.estimate_pair(a, b, &k, &k)));
            rows[1]
                .1
                .push(error(pipeline.estimate_pair_with(a, b, &k, &k, |_| tel)));
            rows[2]
                .1
                .push(error(pipeline.estimate_pair_with(a, b, &k, &k, |r| {
                    combine(tel.as_ref(), r.as_ref()).0
                })));
            rows[3]
                .1
                .push(error(pipeline.estimate_pair_with(a, b, &k, &k, |_| None)));
        }
    }
    println!("full service pipeline (SIFT + guided matching in the prior's band + RANSAC), synth seeds 21, 22, 40 frames, gaps 5-13");
    println!("prior      pairs  AUC@5  AUC@10  AUC@20");
    for (name, errors) in &rows {
        let a = pose_auc(errors, &[5.0, 10.0, 20.0]);
        println!(
            "{name:<10} {:>5}  {:.3}  {:.3}   {:.3}",
            errors.len(),
            a[0],
            a[1],
            a[2]
        );
    }
}
