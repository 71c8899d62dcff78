//! `dashpose synth`: geometry consistency of images, depth and poses; determinism; every knob
//! changes the output; the written folder parses. Small resolutions keep these fast.

use std::path::Path;

use dashpose::dataset::read_poses;
use dashpose::geometry::{Intrinsics, RelativePose};
use dashpose::synth::{Marker, Preset, Sequence, SynthConfig};
use nalgebra::{Point2, Vector3};

fn small(seed: u64, w: usize, h: usize) -> SynthConfig {
    let mut c = SynthConfig::new(Preset::Kitti, seed).with_size(w, h);
    c.frames = Some(4);
    c
}

fn write(cfg: SynthConfig, dir: &Path) -> Sequence {
    let seq = Sequence::new(cfg).expect("valid config");
    seq.write(dir, None, &|_| {}).expect("written");
    seq
}

fn read_gray8(path: &Path) -> (Vec<u8>, usize, usize) {
    let img = image::open(path).expect("image decodes").to_luma8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w as usize, h as usize)
}

fn read_depth_m(path: &Path) -> Vec<f64> {
    let img = image::open(path).expect("depth decodes");
    let img = img.as_luma16().expect("depth is 16-bit gray").clone();
    img.into_raw()
        .into_iter()
        .map(|v| v as f64 / 1000.0)
        .collect()
}

/// Intensity-weighted centroid of the pixels within `radius` of `centre`; `None` when the disc
/// leaves the image or holds no light.
fn centroid(
    img: &[u8],
    w: usize,
    h: usize,
    centre: &Point2<f64>,
    radius: f64,
) -> Option<Point2<f64>> {
    let (x0, x1) = ((centre.x - radius).floor(), (centre.x + radius).ceil());
    let (y0, y1) = ((centre.y - radius).floor(), (centre.y + radius).ceil());
    if x0 < 0.0 || y0 < 0.0 || x1 >= w as f64 || y1 >= h as f64 {
        return None;
    }
    let (mut sx, mut sy, mut s) = (0.0, 0.0, 0.0);
    for y in y0 as usize..=y1 as usize {
        for x in x0 as usize..=x1 as usize {
            if (Point2::new(x as f64, y as f64) - centre).norm() > radius {
                continue;
            }
            let v = img[y * w + x] as f64;
            sx += v * x as f64;
            sy += v * y as f64;
            s += v;
        }
    }
    (s > 0.0).then(|| Point2::new(sx / s, sy / s))
}

/// Z-depth at a sub-pixel position: bilinear in 1/z, exact on a plane (1/z is affine in pixels).
fn depth_at(depth: &[f64], w: usize, p: &Point2<f64>) -> Option<f64> {
    let (x0, y0) = (p.x.floor() as usize, p.y.floor() as usize);
    let (ax, ay) = (p.x - x0 as f64, p.y - y0 as f64);
    let mut inv = 0.0;
    for (dx, dy, wt) in [
        (0, 0, (1.0 - ax) * (1.0 - ay)),
        (1, 0, ax * (1.0 - ay)),
        (0, 1, (1.0 - ax) * ay),
        (1, 1, ax * ay),
    ] {
        let z = depth[(y0 + dy) * w + x0 + dx];
        if z <= 0.0 {
            return None;
        }
        inv += wt / z;
    }
    Some(1.0 / inv)
}

/// The geometry test: white disc landmarks on black backings float ahead of the camera. Each is
/// found in frame A's *image* (centroid), lifted with A's *depth PNG*, moved with the *GT poses
/// read back from poses.txt*, projected into frame B, and compared with where B's image shows it.
/// Tolerance 0.5 px (the bar); error sources left are the perspective shift of a disc's
/// centroid (< 0.05 px at these sizes), 1 mm depth quantisation and 7-digit pose files.
#[test]
fn landmarks_reproject_with_depth_and_gt_pose_to_where_they_are_rendered() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = small(11, 480, 146);
    cfg.frames = Some(9);
    cfg.scene.movers_per_100m = 0.0;
    const RADIUS_M: f64 = 0.2;
    for (i, x) in [-1.8, 0.0, 1.8].iter().enumerate() {
        for (j, y) in [-0.4, -1.4].iter().enumerate() {
            let z = if (i + j) % 2 == 0 { 22.0 } else { 27.0 };
            cfg.markers.push(Marker {
                centre: [*x, *y, z],
                normal: [0.0, 0.0, -1.0],
                radius_m: RADIUS_M,
            });
        }
    }
    let markers = cfg.markers.clone();
    let k = cfg.intrinsics;
    let seq = write(cfg, dir.path());
    let poses = read_poses(&dir.path().join("poses.txt")).expect("poses parse");
    let (a, b) = (0usize, 8usize);
    let (img_a, w, h) = read_gray8(&dir.path().join(format!("images/{a:06}.png")));
    let (img_b, _, _) = read_gray8(&dir.path().join(format!("images/{b:06}.png")));
    let depth_a = read_depth_m(&dir.path().join(format!("depth/{a:06}.png")));
    let b_from_a = poses[b].inverse().compose(&poses[a]);
    // The white disc has radius R f / z px, its black backing 3 R f / z: a window of 2.2 R f / z
    // holds the whole disc (with room for a prediction error) and nothing but backing besides.
    let window =
        |img: &[u8], p: &Point2<f64>, z: f64| centroid(img, w, h, p, 2.2 * RADIUS_M * k.fx / z);
    let (mut checked, mut worst) = (0, 0.0f64);
    for m in &markers {
        let x_world = Vector3::from(m.centre);
        let x_a =
            seq.poses()[a].inverse().rotation * x_world + seq.poses()[a].inverse().translation;
        let Some(c_a) = window(&img_a, &k.pixel_from_camera(&x_a), x_a.z) else {
            continue;
        };
        let z_a = depth_at(&depth_a, w, &c_a).expect("landmark has depth");
        let x_b = b_from_a.rotation * (k.normalized_from_pixel(&c_a) * z_a) + b_from_a.translation;
        let p_b = k.pixel_from_camera(&x_b);
        let Some(c_b) = window(&img_b, &p_b, x_b.z) else {
            continue;
        };
        let err = (c_b - p_b).norm();
        assert!(
            err < 0.5,
            "landmark {m:?}: reprojected {p_b:?}, rendered {c_b:?}, {err:.3} px"
        );
        checked += 1;
        worst = worst.max(err);
    }
    println!("{checked} landmarks, worst reprojection error {worst:.3} px");
    assert!(
        checked >= 5,
        "only {checked} landmarks visible in both frames"
    );
}

/// Static surfaces everywhere: random pixels of frame A lifted with A's depth PNG and moved with
/// the GT pose must meet, in frame B, the surface the renderer's own ray through that sub-pixel
/// position finds — at the predicted depth (1 mm quantisation + 1e-3 relative) — unless occluded.
#[test]
fn static_depth_is_consistent_across_frames() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = small(5, 320, 97);
    cfg.frames = Some(7);
    cfg.scene.movers_per_100m = 0.0;
    let k: Intrinsics = cfg.intrinsics;
    let seq = write(cfg, dir.path());
    let depth_a = read_depth_m(&dir.path().join("depth/000000.png"));
    let b_from_a: RelativePose = seq.poses()[6].inverse().compose(&seq.poses()[0]);
    let (w, h) = (seq.view().width, seq.view().height);
    let (mut tried, mut agree) = (0, 0);
    for i in 0..600usize {
        let (x, y) = ((i * 7919) % w, (i * 104_729) % h);
        let z = depth_a[y * w + x];
        if z <= 0.0 {
            continue;
        }
        let xb = b_from_a.rotation
            * (k.normalized_from_pixel(&Point2::new(x as f64, y as f64)) * z)
            + b_from_a.translation;
        let p = k.pixel_from_camera(&xb);
        if xb.z <= 0.5 || p.x < 0.0 || p.y < 0.0 || p.x > (w - 1) as f64 || p.y > (h - 1) as f64 {
            continue;
        }
        tried += 1;
        if let Some(zb) = seq.probe_depth(6, p.x, p.y) {
            if (zb - xb.z).abs() < 2e-3 + 1e-3 * xb.z {
                agree += 1;
            }
        }
    }
    assert!(tried > 150, "{tried} pixels tried");
    println!("{agree}/{tried} static pixels land on their surface in frame 6");
    // Forward motion occludes little: the rest are points hidden behind nearer objects in B.
    assert!(
        agree as f64 > 0.85 * tried as f64,
        "{agree}/{tried} consistent"
    );
}

fn folder_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("readable") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p
                    .strip_prefix(dir)
                    .expect("inside")
                    .to_string_lossy()
                    .to_string();
                out.push((rel, std::fs::read(&p).expect("readable")));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn same_seed_gives_byte_identical_folders_on_any_thread_count() {
    let cfg = || {
        let mut c = small(3, 200, 64);
        c.degrade = dashpose::synth::Degradations::from_level(1.0);
        c.degrade.rolling_shutter = 0.5;
        c
    };
    let (d1, d2) = (
        tempfile::tempdir().expect("tempdir"),
        tempfile::tempdir().expect("tempdir"),
    );
    write(cfg(), d1.path());
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    pool.install(|| write(cfg(), d2.path()));
    let (a, b) = (folder_bytes(d1.path()), folder_bytes(d2.path()));
    assert_eq!(a.len(), b.len());
    for ((na, ba), (nb, bb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        assert!(ba == bb, "{na} differs between runs");
    }
}

/// Frame 1's image and depth, the knobs' common output.
fn frame_signature(cfg: &SynthConfig) -> (Vec<u8>, Vec<f32>) {
    let seq = Sequence::new(cfg.clone()).expect("valid config");
    let f = seq.render(1);
    (f.image, f.depth_m)
}

#[test]
fn every_knob_changes_the_output() {
    let dir = tempfile::tempdir().expect("tempdir");
    let base = small(1, 160, 60);
    let sig = frame_signature(&base);
    // A straight trajectory file.
    let traj = dir.path().join("poses.txt");
    let lines: String = (0..10)
        .map(|i| format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", i as f64 * 1.5))
        .collect();
    std::fs::write(&traj, lines).expect("write trajectory");
    // A texture folder with one generated photo-like image.
    let tex = dir.path().join("tex");
    std::fs::create_dir(&tex).expect("mkdir");
    let photo = image::GrayImage::from_fn(64, 64, |x, y| {
        image::Luma([((x * 37 + y * 91) % 251) as u8])
    });
    photo.save(tex.join("a.png")).expect("save texture");

    type Knob = (&'static str, Box<dyn Fn(&mut SynthConfig)>);
    let knobs: Vec<Knob> = vec![
        ("seed", Box::new(|c| c.seed = 2)),
        (
            "trajectory",
            Box::new(move |c| c.trajectory = Some(traj.clone())),
        ),
        ("start frame", Box::new(|c| c.start_frame = 3)),
        ("every nth", Box::new(|c| c.every_nth = 2)),
        (
            "preset",
            Box::new(|c| {
                *c = SynthConfig {
                    frames: c.frames,
                    ..SynthConfig::new(Preset::Comma, 1).with_size(160, 60)
                }
            }),
        ),
        ("size", Box::new(|c| *c = c.clone().with_size(150, 60))),
        ("camera height", Box::new(|c| c.camera_height_m = 1.3)),
        ("mount pitch", Box::new(|c| c.mount_pitch_deg = 3.0)),
        ("mount yaw", Box::new(|c| c.mount_yaw_deg = -2.0)),
        (
            "fps",
            Box::new(|c| {
                c.fps = 25.0;
                c.scene.leading_vehicle_prob = 1.0;
            }),
        ),
        ("blur", Box::new(|c| c.degrade.blur = 0.5)),
        (
            "rolling shutter",
            Box::new(|c| c.degrade.rolling_shutter = 0.5),
        ),
        ("noise", Box::new(|c| c.degrade.noise = 0.02)),
        ("exposure", Box::new(|c| c.degrade.exposure_stops = 0.5)),
        ("vignetting", Box::new(|c| c.degrade.vignetting = 0.4)),
        ("dirt", Box::new(|c| c.degrade.dirt = 0.8)),
        ("movers", Box::new(|c| c.scene.movers_per_100m = 8.0)),
        (
            "leading vehicle",
            Box::new(|c| c.scene.leading_vehicle_prob = 1.0),
        ),
        ("buildings", Box::new(|c| c.scene.building_density = 0.2)),
        ("supersample", Box::new(|c| c.supersample = false)),
        (
            "texture dir",
            Box::new(move |c| c.texture_dir = Some(tex.clone())),
        ),
    ];
    for (name, f) in &knobs {
        let mut c = base.clone();
        f(&mut c);
        if *name == "fps" {
            // The frame rate moves the vehicles: compare against the same scene at the base rate.
            let mut slow = c.clone();
            slow.fps = base.fps;
            assert_ne!(
                frame_signature(&c),
                frame_signature(&slow),
                "knob {name} changed nothing"
            );
            continue;
        }
        assert_ne!(frame_signature(&c), sig, "knob {name} changed nothing");
    }
    // JPEG acts when writing: the image files change, and their names end in .jpg.
    let (d1, d2) = (dir.path().join("png"), dir.path().join("jpg"));
    write(base.clone(), &d1);
    let mut j = base.clone();
    j.degrade.jpeg_quality = 60;
    write(j, &d2);
    let png = std::fs::read(d1.join("images/000001.png")).expect("png written");
    let jpg = std::fs::read(d2.join("images/000001.jpg")).expect("jpg written");
    assert_ne!(png, jpg);
    let (a, _, _) = read_gray8(&d1.join("images/000001.png"));
    let (b, _, _) = read_gray8(&d2.join("images/000001.jpg"));
    assert_ne!(a, b, "JPEG left the pixels unchanged");
    // Frames sets the count.
    let mut f = base.clone();
    f.frames = Some(2);
    assert_eq!(Sequence::new(f).expect("valid").len(), 2);
}

#[test]
fn written_folder_parses_like_the_shared_kitti_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = small(9, 120, 40);
    cfg.frames = Some(16);
    cfg.scene.movers_per_100m = 6.0;
    cfg.scene.leading_vehicle_prob = 1.0;
    let seq = write(cfg, dir.path());
    let n = 16;
    let poses = read_poses(&dir.path().join("poses.txt")).expect("poses parse");
    assert_eq!(poses.len(), n);
    assert!(
        poses[0].translation.norm() < 1e-12 && poses[0].rotation.angle() < 1e-9,
        "world = camera 0"
    );
    let calib: Vec<f64> = std::fs::read_to_string(dir.path().join("calib.txt"))
        .expect("calib")
        .split_whitespace()
        .map(|t| t.parse().expect("number"))
        .collect();
    let k = seq.view().k;
    assert_eq!(calib, vec![k.fx, k.fy, k.cx, k.cy, 120.0, 40.0]);
    let times = std::fs::read_to_string(dir.path().join("times.txt")).expect("times");
    assert_eq!(times.lines().count(), n);
    let pairs = std::fs::read_to_string(dir.path().join("pairs_gap5-13.txt")).expect("pairs");
    let rows: Vec<&str> = pairs.lines().collect();
    let expected: usize = (5..=13).map(|g| n - g).sum();
    assert_eq!(rows.len(), expected);
    for row in rows {
        let t: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(t.len(), 17, "{row}");
        let (i, j): (usize, usize) = (
            t[0][..6].parse().expect("index"),
            t[1][..6].parse().expect("index"),
        );
        assert_eq!(t[2].parse::<usize>().expect("gap"), j - i);
        let v: Vec<f64> = t[3..15]
            .iter()
            .map(|s| s.parse().expect("number"))
            .collect();
        let arr: [f64; 12] = v.try_into().expect("12 numbers");
        let t10 = RelativePose::from_row_major_3x4(&arr);
        let gt = poses[j].inverse().compose(&poses[i]);
        assert!(t10.error_against(&gt).rotation_deg < 1e-3);
        assert!((t10.translation - gt.translation).norm() < 1e-4);
        let angle: f64 = t[15].parse().expect("angle");
        let len: f64 = t[16].parse().expect("length");
        assert!(
            (angle - gt.rotation.angle().to_degrees()).abs() < 1e-3
                && (len - gt.translation.norm()).abs() < 1e-3
        );
    }
    for k in 0..n {
        let (_, w, h) = read_gray8(&dir.path().join(format!("images/{k:06}.png")));
        assert_eq!((w, h), (120, 40));
        assert_eq!(
            read_depth_m(&dir.path().join(format!("depth/{k:06}.png"))).len(),
            120 * 40
        );
        let (mask, _, _) = read_gray8(&dir.path().join(format!("dynamic/{k:06}.png")));
        assert!(mask.iter().all(|&v| v == 0 || v == 255));
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("meta.json")).expect("meta"))
            .expect("json");
    assert_eq!(meta["config"]["seed"], 9);
    assert_eq!(meta["frames"].as_array().expect("frames").len(), n);
    assert!(meta["frames"][0]["exposure_gain"].is_number());
    // A leading vehicle is always in view: moving pixels are masked.
    let moving: u64 = meta["frames"]
        .as_array()
        .expect("frames")
        .iter()
        .map(|f| f["dynamic_pixels"].as_u64().expect("count"))
        .sum();
    assert!(moving > 0, "no dynamic pixels");
}

#[test]
fn video_needs_ffmpeg_or_says_so() {
    let dir = tempfile::tempdir().expect("tempdir");
    let mut cfg = small(2, 64, 32);
    cfg.frames = Some(3);
    let seq = Sequence::new(cfg).expect("valid");
    let video = dir.path().join("out.mp4");
    let res = seq.write(dir.path(), Some(&video), &|_| {});
    let have_ffmpeg = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok();
    if have_ffmpeg {
        res.expect("video written");
        assert!(std::fs::metadata(&video).expect("video exists").len() > 0);
    } else {
        let msg = res.expect_err("no ffmpeg").to_string();
        assert!(msg.contains("ffmpeg"), "{msg}");
    }
}

#[test]
fn bad_settings_are_refused_with_their_name() {
    let mut c = small(0, 64, 32);
    c.degrade.blur = 2.0;
    let msg = Sequence::new(c).expect_err("refused").to_string();
    assert!(msg.contains("blur"), "{msg}");
    let mut c = small(0, 64, 32);
    c.trajectory = Some("/nonexistent/poses.txt".into());
    let msg = Sequence::new(c).expect_err("refused").to_string();
    assert!(msg.contains("/nonexistent/poses.txt"), "{msg}");
}
