//! `dashpose synth`: renders a synthetic dashcam sequence with exact ground truth into a folder
//! that `dashpose eval` reads unchanged. Flags map one-to-one onto [`SynthConfig`].

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use crate::synth::{Degradations, Preset, Sequence, SynthConfig};

#[derive(Debug, clap::Args)]
#[command(after_help = "\
Output (one folder, the layout of ../shared/data/kitti_odom_06_f000-050):
  images/NNNNNN.png|jpg   8-bit gray frames (.jpg when JPEG compression is on)
  depth/NNNNNN.png        16-bit z-depth in millimetres, 0 = sky or beyond 65.535 m
  dynamic/NNNNNN.png      255 where an independently moving vehicle is seen
  poses.txt calib.txt times.txt pairs_gap5-13.txt meta.json (seed, every knob, per-frame degradations)

Degradation levels: --degrade L (0..1) sets blur 0.35L, noise 0.025L, JPEG quality 95-60L (off at 0),
exposure 0.8L stops, vignetting 0.45L, dirt L; each --blur/--noise/... flag given overrides its part.
Rolling shutter is never set by --degrade (it changes the geometry); ask for it with --rolling-shutter.
The same flags and seed always give byte-identical output.")]
pub struct Args {
    /// Boxed: the flags are many and `Command` keeps its variants small.
    #[command(flatten)]
    pub flags: Box<Flags>,
}

#[derive(Debug, clap::Args)]
pub struct Flags {
    /// Output folder (created; existing files of the same names are overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of frames (default: the whole trajectory, or 50 for the built-in drive).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Seed of the scene, the built-in drive's curves, noise and dirt.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// KITTI poses.txt (12 numbers per line, camera-to-world) to drive along; default: a built-in
    /// gently curving drive at ~1.2 m/frame.
    #[arg(long)]
    pub trajectory: Option<PathBuf>,
    /// First trajectory frame used.
    #[arg(long, default_value_t = 0)]
    pub start_frame: usize,
    /// Use every n-th trajectory frame.
    #[arg(long, default_value_t = 1)]
    pub every_nth: usize,
    /// Trajectory frame rate (Hz) for times.txt and vehicle motion.
    #[arg(long, default_value_t = 10.0)]
    pub fps: f64,
    /// Camera preset: resolution, intrinsics and mounting height.
    #[arg(long, value_enum, default_value_t = Preset::Kitti)]
    pub preset: Preset,
    /// Resolution WxH; the preset's intrinsics are scaled to it.
    #[arg(long, value_parser = parse_size)]
    pub size: Option<(usize, usize)>,
    /// calib.txt (`fx fy cx cy width height`) replacing the preset's intrinsics and size.
    #[arg(long, conflicts_with = "size")]
    pub calib: Option<PathBuf>,
    /// Camera height above the road (m); default from the preset.
    #[arg(long)]
    pub camera_height: Option<f64>,
    /// Dashcam mount pitch relative to the car (deg, positive looks down).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub mount_pitch: f64,
    /// Dashcam mount yaw relative to the car (deg, positive looks right).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub mount_yaw: f64,
    /// Overall degradation level 0..1 (see below).
    #[arg(long, default_value_t = 0.0)]
    pub degrade: f64,
    /// Motion blur: exposure time as a fraction of the frame interval (0..1).
    #[arg(long)]
    pub blur: Option<f64>,
    /// Rolling-shutter readout time as a fraction of the frame interval (0..1).
    #[arg(long, default_value_t = 0.0)]
    pub rolling_shutter: f64,
    /// Sensor noise sigma at mid-gray, in full-scale units (0..0.5).
    #[arg(long)]
    pub noise: Option<f64>,
    /// JPEG quality 1..100 (0 = lossless PNG).
    #[arg(long)]
    pub jpeg_quality: Option<u8>,
    /// Auto-exposure drift amplitude in stops (0..3).
    #[arg(long)]
    pub exposure: Option<f64>,
    /// Vignetting strength (0..1).
    #[arg(long)]
    pub vignetting: Option<f64>,
    /// Lens dirt and glare strength (0..1).
    #[arg(long)]
    pub dirt: Option<f64>,
    /// Independently moving vehicles per 100 m of road.
    #[arg(long, default_value_t = 1.5)]
    pub movers: f64,
    /// Probability of a vehicle driving ahead in the camera's lane.
    #[arg(long, default_value_t = 0.5)]
    pub leading_vehicle: f64,
    /// Fraction of the frontage built up (0..1).
    #[arg(long, default_value_t = 0.72)]
    pub buildings: f64,
    /// One ray per pixel instead of quincunx anti-aliasing (faster, more aliasing).
    #[arg(long)]
    pub no_antialias: bool,
    /// Folder of photographs (.png/.jpg) sampled for facade, billboard and sign textures.
    #[arg(long)]
    pub texture_dir: Option<PathBuf>,
    /// Also encode images/ into an H.264 video with ffmpeg.
    #[arg(long)]
    pub video: Option<PathBuf>,
}

fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("`{s}` is not WxH"))?;
    let w = w.trim().parse().map_err(|e| format!("width `{w}`: {e}"))?;
    let h = h.trim().parse().map_err(|e| format!("height `{h}`: {e}"))?;
    Ok((w, h))
}

/// Builds the generator config from the flags.
pub fn config_from_args(a: &Flags) -> anyhow::Result<SynthConfig> {
    anyhow::ensure!(
        (0.0..=1.0).contains(&a.degrade),
        "--degrade {} is outside 0..1",
        a.degrade
    );
    let mut c = SynthConfig::new(a.preset, a.seed);
    if let Some((w, h)) = a.size {
        c = c.with_size(w, h);
    }
    if let Some(path) = &a.calib {
        let calib = crate::dataset::read_calib(path)?;
        c.intrinsics = calib.intrinsics;
        c.width = calib.width as usize;
        c.height = calib.height as usize;
    }
    c.frames = a.frames;
    c.trajectory = a.trajectory.clone();
    c.start_frame = a.start_frame;
    c.every_nth = a.every_nth;
    c.fps = a.fps;
    if let Some(h) = a.camera_height {
        c.camera_height_m = h;
    }
    c.mount_pitch_deg = a.mount_pitch;
    c.mount_yaw_deg = a.mount_yaw;
    let mut d = Degradations::from_level(a.degrade);
    d.rolling_shutter = a.rolling_shutter;
    if let Some(v) = a.blur {
        d.blur = v;
    }
    if let Some(v) = a.noise {
        d.noise = v;
    }
    if let Some(v) = a.jpeg_quality {
        d.jpeg_quality = v;
    }
    if let Some(v) = a.exposure {
        d.exposure_stops = v;
    }
    if let Some(v) = a.vignetting {
        d.vignetting = v;
    }
    if let Some(v) = a.dirt {
        d.dirt = v;
    }
    c.degrade = d;
    c.scene.movers_per_100m = a.movers;
    c.scene.leading_vehicle_prob = a.leading_vehicle;
    c.scene.building_density = a.buildings;
    c.supersample = !a.no_antialias;
    c.texture_dir = a.texture_dir.clone();
    Ok(c)
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let args = *args.flags;
    let config = config_from_args(&args)?;
    let (w, h) = (config.width, config.height);
    let seq = Sequence::new(config).context("preparing the synthetic sequence")?;
    let bar = indicatif::ProgressBar::new(seq.len() as u64);
    let summary = seq
        .write(&args.out, args.video.as_deref(), &|_| bar.inc(1))
        .with_context(|| format!("writing {}", args.out.display()))?;
    bar.finish_and_clear();
    // The timing line is the project's speed measurement (README); it goes to stderr so the
    // output folder stays byte-identical across runs.
    eprintln!(
        "synth: {} frames {w}x{h} in {:.2} s: {:.1} frames/s end to end, {:.1} frames/s rendering ({} threads)",
        summary.frames,
        summary.seconds,
        summary.frames as f64 / summary.seconds,
        summary.frames as f64 / summary.render_seconds.max(1e-9),
        rayon::current_num_threads()
    );
    Ok(ExitCode::SUCCESS)
}
