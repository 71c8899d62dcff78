//! `dashpose synth`: deterministic synthetic dashcam sequences with exact ground truth.
//!
//! ```text
//! trajectory (KITTI poses.txt | built-in drive) ─► mount offsets, re-based so world = camera 0
//!   ─► Track (street centre line under the path) ─► Scene (road ribbon, kerbs, buildings,
//!      fences, poles, trees, signs, parked and moving cars; seeded)
//!   ─► per frame: render (ray casting, quincunx AA, optional rolling shutter)
//!      ─► degrade (motion blur, exposure, vignetting, dirt/glare, noise, JPEG)
//!      ─► images/ depth/ dynamic/ + poses.txt calib.txt times.txt pairs_gap5-13.txt meta.json
//! ```
//! Everything is a pure function of [`SynthConfig`]: same config and seed, byte-identical
//! folder, whatever the thread count. Depends on `crate::geometry` only (and image/rayon/rand).
//!
//! Ground-truth conventions are those of `../shared/data`: `poses.txt` is camera-to-world with
//! world = camera of frame 0 (x right, y down, z forward, metres); `depth/` holds the z-depth of
//! the centre ray of each pixel in millimetres (0 = sky or farther than 65.535 m); with a rolling
//! shutter, row `r` is seen from the pose at time `t_k + (r / (H-1) - 0.5) * readout`, so the
//! recorded pose is that of the middle row and depth is relative to each row's own camera.

pub mod degrade;
pub mod output;
pub mod render;
pub mod scene;
pub mod shading;
pub mod shapes;
pub mod texture;
pub mod trajectory;

use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::{Rotation3, Vector3};

pub use degrade::{Degradations, FrameDegradation};
pub use render::View;
pub use scene::SceneOptions;

use crate::geometry::{Intrinsics, RelativePose};
use degrade::Lens;
use render::RowPoses;
use scene::{Material, Prim, Scene};
use shapes::Shape;
use trajectory::{pose_at, Track};

/// Errors of the generator, each naming what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    #[error("trajectory: {0}")]
    Trajectory(#[from] crate::dataset::DatasetError),
    #[error("trajectory {path} has {available} poses: start frame {start} and every {every_nth}th frame leave none")]
    TrajectoryEmpty {
        path: PathBuf,
        available: usize,
        start: usize,
        every_nth: usize,
    },
    #[error("invalid {name}: {reason}")]
    Invalid { name: &'static str, reason: String },
    #[error("cannot read texture folder {dir}: {source}")]
    TextureDir {
        dir: PathBuf,
        source: std::io::Error,
    },
    #[error("texture folder {dir} has no readable .png/.jpg images")]
    NoTextures { dir: PathBuf },
    #[error("cannot decode texture image {path}: {source}")]
    TextureImage {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot encode {what}: {source}")]
    Encode {
        what: &'static str,
        source: image::ImageError,
    },
    #[error("video encoding failed: {detail}")]
    Ffmpeg { detail: String },
}

/// Intrinsics and resolution presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// KITTI odometry gray camera: 1241x376, fx = fy = 718.856.
    Kitti,
    /// comma2k19 road camera: 1164x874, fx = fy = 910, centred.
    Comma,
    /// Typical wide dashcam: 1920x1080, 120° horizontal field of view.
    Dashcam1080,
}

impl Preset {
    /// Resolution, intrinsics and camera height above the road (m).
    pub fn camera(self) -> (usize, usize, Intrinsics, f64) {
        match self {
            Preset::Kitti => (
                1241,
                376,
                Intrinsics::new(718.856, 718.856, 607.1928, 185.2157),
                1.65,
            ),
            Preset::Comma => (1164, 874, Intrinsics::new(910.0, 910.0, 582.0, 437.0), 1.22),
            Preset::Dashcam1080 => (1920, 1080, Intrinsics::from_hfov(120.0, 1920, 1080), 1.35),
        }
    }
}

/// A flat white disc on a black backing placed in the scene (world = camera 0 frame, normal towards
/// the viewer): a point landmark for tests.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Marker {
    pub centre: [f64; 3],
    pub normal: [f64; 3],
    pub radius_m: f64,
}

/// Distance of a landmark's black backing behind the white disc (m), along the disc normal
/// (the normal points towards the viewer).
const MARKER_BACKING_OFFSET_M: f64 = 0.01;

/// Every knob of a sequence; recorded whole in `meta.json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SynthConfig {
    pub seed: u64,
    /// Number of frames; `None` = the whole trajectory (built-in: [`DEFAULT_FRAMES`]).
    pub frames: Option<usize>,
    /// KITTI `poses.txt` driving the camera; `None` = built-in gently curving drive.
    pub trajectory: Option<PathBuf>,
    pub start_frame: usize,
    pub every_nth: usize,
    pub preset: Preset,
    pub width: usize,
    pub height: usize,
    pub intrinsics: Intrinsics,
    pub camera_height_m: f64,
    /// Dashcam mount offsets relative to the car (deg): pitch positive down, yaw positive right.
    pub mount_pitch_deg: f64,
    pub mount_yaw_deg: f64,
    /// Frame rate of the trajectory (Hz); times are `k * every_nth / fps`.
    pub fps: f64,
    pub scene: SceneOptions,
    pub degrade: Degradations,
    /// Quincunx anti-aliasing (about two rays per pixel); off = one ray per pixel.
    pub supersample: bool,
    pub texture_dir: Option<PathBuf>,
    pub markers: Vec<Marker>,
}

/// Frames of a built-in sequence when `frames` is not given.
pub const DEFAULT_FRAMES: usize = 50;

impl SynthConfig {
    /// Defaults for a preset: built-in drive, no degradation.
    pub fn new(preset: Preset, seed: u64) -> SynthConfig {
        let (width, height, intrinsics, camera_height_m) = preset.camera();
        SynthConfig {
            seed,
            frames: None,
            trajectory: None,
            start_frame: 0,
            every_nth: 1,
            preset,
            width,
            height,
            intrinsics,
            camera_height_m,
            mount_pitch_deg: 0.0,
            mount_yaw_deg: 0.0,
            fps: 10.0,
            scene: SceneOptions {
                camera_height_m,
                movers_per_100m: 1.5,
                leading_vehicle_prob: 0.5,
                building_density: 0.72,
            },
            degrade: Degradations::NONE,
            supersample: true,
            texture_dir: None,
            markers: Vec::new(),
        }
    }

    /// Changes the resolution, scaling the intrinsics with it.
    pub fn with_size(mut self, width: usize, height: usize) -> SynthConfig {
        let (sx, sy) = (
            width as f64 / self.width as f64,
            height as f64 / self.height as f64,
        );
        let k = self.intrinsics;
        self.intrinsics = Intrinsics::new(k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy);
        self.width = width;
        self.height = height;
        self
    }

    fn validate(&self) -> Result<(), SynthError> {
        let bad = |name, reason: String| Err(SynthError::Invalid { name, reason });
        if self.width < 8 || self.height < 8 || self.width > 8192 || self.height > 8192 {
            return bad(
                "image size",
                format!("{}x{} (each side 8..8192)", self.width, self.height),
            );
        }
        if !self.intrinsics.is_valid() {
            return bad("intrinsics", format!("{:?}", self.intrinsics));
        }
        if self.every_nth == 0 {
            return bad("every-nth", "must be at least 1".into());
        }
        if self.frames == Some(0) {
            return bad("frames", "must be at least 1".into());
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return bad("fps", format!("{} (must be > 0)", self.fps));
        }
        if !(0.3..=5.0).contains(&self.camera_height_m) {
            return bad(
                "camera height",
                format!("{} m (0.3..5)", self.camera_height_m),
            );
        }
        for (name, v) in [
            ("mount pitch", self.mount_pitch_deg),
            ("mount yaw", self.mount_yaw_deg),
        ] {
            if !(-45.0..=45.0).contains(&v) {
                return bad(name, format!("{v} deg (-45..45)"));
            }
        }
        let d = &self.degrade;
        for (name, v) in [
            ("blur", d.blur),
            ("rolling shutter", d.rolling_shutter),
            ("vignetting", d.vignetting),
            ("dirt", d.dirt),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(name, format!("{v} (0..1)"));
            }
        }
        if !(0.0..=0.5).contains(&d.noise) {
            return bad("noise", format!("{} (0..0.5)", d.noise));
        }
        if !(0.0..=3.0).contains(&d.exposure_stops) {
            return bad("exposure", format!("{} stops (0..3)", d.exposure_stops));
        }
        if d.jpeg_quality > 100 {
            return bad(
                "jpeg quality",
                format!("{} (0 = PNG, 1..100)", d.jpeg_quality),
            );
        }
        let s = &self.scene;
        if !(0.0..=20.0).contains(&s.movers_per_100m) {
            return bad("movers", format!("{} per 100 m (0..20)", s.movers_per_100m));
        }
        if !(0.0..=1.0).contains(&s.building_density)
            || !(0.0..=1.0).contains(&s.leading_vehicle_prob)
        {
            return bad(
                "scene density",
                "building density and leading-vehicle probability are in 0..1".into(),
            );
        }
        Ok(())
    }
}

/// One rendered, degraded frame.
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    /// 8-bit gray pixels before JPEG compression.
    pub image: Vec<u8>,
    /// Z-depth (m), 0 = sky.
    pub depth_m: Vec<f32>,
    pub dynamic: Vec<bool>,
    pub degradation: FrameDegradation,
}

/// What a written sequence took.
#[derive(Debug, Clone, Copy)]
pub struct Summary {
    pub frames: usize,
    pub seconds: f64,
    pub render_seconds: f64,
}

/// A prepared sequence: scene, camera poses and times; frames render on demand.
#[derive(Debug)]
pub struct Sequence {
    pub config: SynthConfig,
    scene: Scene,
    view: View,
    w_from_cam: Vec<RelativePose>,
    times: Vec<f64>,
    lens: Lens,
    markers: Vec<Prim>,
}

#[derive(serde::Serialize)]
struct FrameMeta {
    index: usize,
    name: String,
    time_s: f64,
    dynamic_pixels: usize,
    #[serde(flatten)]
    degradation: FrameDegradation,
}

#[derive(serde::Serialize)]
struct Meta<'a> {
    generator: &'static str,
    version: &'static str,
    config: &'a SynthConfig,
    road: scene::RoadLayout,
    moving_vehicles: usize,
    static_primitives: usize,
    depth_units: &'static str,
    frames: Vec<FrameMeta>,
}

impl Sequence {
    pub fn new(config: SynthConfig) -> Result<Sequence, SynthError> {
        config.validate()?;
        let cars: Vec<RelativePose> = match &config.trajectory {
            Some(path) => {
                let all = crate::dataset::read_poses(path)?;
                let picked: Vec<RelativePose> = all
                    .iter()
                    .skip(config.start_frame)
                    .step_by(config.every_nth)
                    .take(config.frames.unwrap_or(usize::MAX))
                    .copied()
                    .collect();
                if picked.is_empty() {
                    return Err(SynthError::TrajectoryEmpty {
                        path: path.clone(),
                        available: all.len(),
                        start: config.start_frame,
                        every_nth: config.every_nth,
                    });
                }
                picked
            }
            None => {
                let n = config.frames.unwrap_or(DEFAULT_FRAMES);
                let phase = (config.seed % 6283) as f64 * 1e-3;
                let path =
                    trajectory::builtin_path((n + config.start_frame) * config.every_nth, phase);
                path.into_iter()
                    .skip(config.start_frame)
                    .step_by(config.every_nth)
                    .take(n)
                    .collect()
            }
        };
        // Mount: camera = car * R_y(yaw) * R_x(-pitch) (x right, y down: +pitch looks down).
        let mount = RelativePose::new(
            Rotation3::from_axis_angle(&Vector3::y_axis(), config.mount_yaw_deg.to_radians())
                * Rotation3::from_axis_angle(
                    &Vector3::x_axis(),
                    -config.mount_pitch_deg.to_radians(),
                ),
            Vector3::zeros(),
        );
        let world_from_file = cars[0].compose(&mount).inverse();
        let cars: Vec<RelativePose> = cars.iter().map(|c| world_from_file.compose(c)).collect();
        let w_from_cam: Vec<RelativePose> = cars.iter().map(|c| c.compose(&mount)).collect();
        let track = Track::new(&cars, config.camera_height_m);
        let photos = match &config.texture_dir {
            Some(dir) => texture::load_photos(dir)?,
            None => Vec::new(),
        };
        let mut scene_opts = config.scene;
        scene_opts.camera_height_m = config.camera_height_m;
        let scene = Scene::generate(track, config.seed, &scene_opts, photos);
        let view = View {
            k: config.intrinsics,
            width: config.width,
            height: config.height,
        };
        let times = (0..w_from_cam.len())
            .map(|k| (k * config.every_nth) as f64 / config.fps)
            .collect();
        let lens = Lens::new(&view, config.degrade.dirt, config.seed);
        // Each landmark: a white disc on a black disc of thrice its radius 1 cm behind it.
        let markers = config
            .markers
            .iter()
            .flat_map(|m| {
                let n = Vector3::from(m.normal).normalize();
                let c = Vector3::from(m.centre);
                [
                    Prim {
                        shape: Shape::Disc {
                            centre: c,
                            normal: n,
                            radius: m.radius_m,
                        },
                        material: Material::Marker,
                        dynamic: false,
                    },
                    Prim {
                        shape: Shape::Disc {
                            centre: c - n * MARKER_BACKING_OFFSET_M,
                            normal: n,
                            radius: 3.0 * m.radius_m,
                        },
                        material: Material::MarkerBacking,
                        dynamic: false,
                    },
                ]
            })
            .collect();
        Ok(Sequence {
            config,
            scene,
            view,
            w_from_cam,
            times,
            lens,
            markers,
        })
    }

    pub fn len(&self) -> usize {
        self.w_from_cam.len()
    }

    pub fn is_empty(&self) -> bool {
        self.w_from_cam.is_empty()
    }

    /// Camera-to-world poses (world = camera 0), as written to `poses.txt`.
    pub fn poses(&self) -> &[RelativePose] {
        &self.w_from_cam
    }

    pub fn view(&self) -> &View {
        &self.view
    }

    pub fn times(&self) -> &[f64] {
        &self.times
    }

    fn frame_extra(&self, k: usize) -> Vec<Prim> {
        let mut extra = self.markers.clone();
        self.scene
            .dynamic_at(self.times[k], self.scene.track.frame_s[k], &mut extra);
        extra
    }

    /// Exact z-depth through pixel coordinate (x, y) of frame `k` (global-shutter pose), `None`
    /// for sky: the renderer's own centre ray, for tests.
    pub fn probe_depth(&self, k: usize, x: f64, y: f64) -> Option<f64> {
        render::probe_depth(
            &self.scene,
            &self.view,
            &self.w_from_cam[k],
            &self.frame_extra(k),
            x,
            y,
        )
    }

    /// Renders and degrades frame `k`.
    pub fn render(&self, k: usize) -> RenderedFrame {
        let d = &self.config.degrade;
        let path = &self.w_from_cam;
        let kf = k as f64;
        let poses = if d.rolling_shutter > 0.0 {
            RowPoses {
                first: pose_at(path, kf - 0.5 * d.rolling_shutter),
                last: pose_at(path, kf + 0.5 * d.rolling_shutter),
            }
        } else {
            RowPoses::global(path[k])
        };
        let mut frame = render::render(
            &self.scene,
            &self.view,
            &poses,
            &self.frame_extra(k),
            self.config.supersample,
        );
        let (blur_mean_px, blur_max_px) = if d.blur > 0.0 && path.len() > 1 {
            let start = pose_at(path, kf - 0.5 * d.blur).inverse().compose(&path[k]);
            let end = pose_at(path, kf + 0.5 * d.blur).inverse().compose(&path[k]);
            degrade::motion_blur(&mut frame, &self.view, &start, &end)
        } else {
            (0.0, 0.0)
        };
        let gain = degrade::exposure_gain(d.exposure_stops, k, self.config.seed);
        let image =
            degrade::photometric(&frame, &self.view, d, gain, &self.lens, self.config.seed, k);
        let interval = self.config.every_nth as f64 / self.config.fps;
        RenderedFrame {
            image,
            depth_m: frame.depth,
            dynamic: frame.dynamic,
            degradation: FrameDegradation {
                blur_mean_px,
                blur_max_px,
                exposure_gain: gain,
                noise_sigma: d.noise,
                vignetting: d.vignetting,
                dirt: d.dirt,
                jpeg_quality: d.jpeg_quality,
                rolling_shutter_s: d.rolling_shutter * interval,
            },
        }
    }

    /// Image file extension: `jpg` when JPEG compression is on.
    pub fn image_ext(&self) -> &'static str {
        if self.config.degrade.jpeg_quality > 0 {
            "jpg"
        } else {
            "png"
        }
    }

    /// Renders every frame into `out` (see the module doc for the layout). `progress` is called
    /// after each frame with its index.
    pub fn write(
        &self,
        out: &Path,
        video: Option<&Path>,
        progress: &dyn Fn(usize),
    ) -> Result<Summary, SynthError> {
        let start = Instant::now();
        let mut render_seconds = 0.0;
        let (w, h) = (self.view.width, self.view.height);
        let ext = self.image_ext();
        let names: Vec<String> = (0..self.len()).map(|k| format!("{k:06}.{ext}")).collect();
        let mut frames_meta = Vec::with_capacity(self.len());
        for (k, name) in names.iter().enumerate() {
            let t0 = Instant::now();
            let f = self.render(k);
            render_seconds += t0.elapsed().as_secs_f64();
            let q = self.config.degrade.jpeg_quality;
            let mask: Vec<u8> = f.dynamic.iter().map(|&d| if d { 255 } else { 0 }).collect();
            let depth = output::depth_mm(&f.depth_m);
            let (img, (dep, dyn_png)) = rayon::join(
                || {
                    if q > 0 {
                        output::jpeg_gray8(&f.image, w, h, q)
                    } else {
                        output::png_gray8(&f.image, w, h)
                    }
                },
                || {
                    rayon::join(
                        || output::png_gray16(&depth, w, h),
                        || output::png_gray8(&mask, w, h),
                    )
                },
            );
            output::write_file(&out.join("images").join(name), &img?)?;
            output::write_file(&out.join("depth").join(format!("{k:06}.png")), &dep?)?;
            output::write_file(&out.join("dynamic").join(format!("{k:06}.png")), &dyn_png?)?;
            frames_meta.push(FrameMeta {
                index: k,
                name: name.clone(),
                time_s: self.times[k],
                dynamic_pixels: f.dynamic.iter().filter(|&&d| d).count(),
                degradation: f.degradation,
            });
            progress(k);
        }
        output::write_file(
            &out.join("poses.txt"),
            output::poses_text(&self.w_from_cam).as_bytes(),
        )?;
        output::write_file(
            &out.join("calib.txt"),
            output::calib_text(&self.view.k, w, h).as_bytes(),
        )?;
        output::write_file(
            &out.join("times.txt"),
            output::times_text(&self.times).as_bytes(),
        )?;
        output::write_file(
            &out.join(crate::dataset::DEFAULT_PAIRS_FILE),
            output::pairs_text(&self.w_from_cam, &names).as_bytes(),
        )?;
        let meta = Meta {
            generator: "dashpose synth",
            version: env!("CARGO_PKG_VERSION"),
            config: &self.config,
            road: self.scene.layout,
            moving_vehicles: self.scene.mover_count(),
            static_primitives: self.scene.prims.len(),
            depth_units: "millimetres of z-depth, 16-bit PNG; 0 = sky or beyond 65.535 m",
            frames: frames_meta,
        };
        let json = serde_json::to_vec_pretty(&meta).map_err(|e| SynthError::Write {
            path: out.join("meta.json"),
            source: std::io::Error::other(e),
        })?;
        output::write_file(&out.join("meta.json"), &json)?;
        if let Some(v) = video {
            output::encode_video(out, ext, self.config.fps / self.config.every_nth as f64, v)?;
        }
        Ok(Summary {
            frames: self.len(),
            seconds: start.elapsed().as_secs_f64(),
            render_seconds,
        })
    }
}
