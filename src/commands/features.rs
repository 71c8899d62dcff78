//! `dashpose features --images DIR --out DIR [--features sift|learned] [--max-keypoints N]`:
//! extracts every frame of a folder with the pipeline's own feature stage and writes one
//! `<stem>.feat` per frame in the blob form the workers store ([`Features::to_bytes`], no prior
//! map). Training scripts (`training/matcher/`) read these, so the matcher learns on exactly the
//! keypoints and descriptors it will see at inference.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use crate::pipeline::{image_io, FeatureKind, Mode, Pipeline, PipelineConfig};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Folder of frames (png or jpg), read in name order.
    #[arg(long)]
    images: PathBuf,
    /// Output folder (created); one `<stem>.feat` per frame, existing files are replaced.
    #[arg(long)]
    out: PathBuf,
    /// Feature stage: sift or learned.
    #[arg(long, default_value = "sift")]
    features: String,
    /// Keypoint budget per frame.
    #[arg(long, default_value_t = crate::pipeline::DEFAULT_MAX_KEYPOINTS)]
    max_keypoints: usize,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let config = PipelineConfig {
        mode: Mode::Ransac,
        max_keypoints: args.max_keypoints,
        prior: false,
        ..PipelineConfig::with_features(args.features.parse::<FeatureKind>()?)
    };
    let mut pipeline = Pipeline::new(config)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let mut frames: Vec<PathBuf> = std::fs::read_dir(&args.images)
        .with_context(|| format!("cannot list {}", args.images.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            matches!(
                p.extension().and_then(|e| e.to_str()),
                Some("png" | "jpg" | "jpeg")
            )
        })
        .collect();
    frames.sort();
    if frames.is_empty() {
        anyhow::bail!("no png or jpg frames in {}", args.images.display());
    }
    for frame in &frames {
        let image = image_io::load_gray(frame)?;
        let (features, _) = pipeline.extract(&image)?;
        let stem = frame
            .file_stem()
            .and_then(|s| s.to_str())
            .context("frame name is not UTF-8")?;
        // Write-then-rename: a reader never sees half a file.
        let path = args.out.join(format!("{stem}.feat"));
        let partial = args.out.join(format!("{stem}.feat.partial"));
        std::fs::write(&partial, features.to_bytes())
            .with_context(|| format!("cannot write {}", partial.display()))?;
        std::fs::rename(&partial, &path)
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    eprintln!("{} frames -> {}", frames.len(), args.out.display());
    Ok(ExitCode::SUCCESS)
}
