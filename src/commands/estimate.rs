//! `dashpose estimate --image-a A --image-b B --intrinsics fx,fy,cx,cy [--intrinsics-b ...]`:
//! the relative pose `T_b_a` of one pair of frames, printed as JSON.

use std::path::PathBuf;
use std::process::ExitCode;

use super::parse::parse_intrinsics;
use crate::geometry::Intrinsics;
use crate::pipeline::{image_io, FeatureKind, Pipeline, PipelineConfig};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[arg(long)]
    image_a: PathBuf,
    #[arg(long)]
    image_b: PathBuf,
    /// `fx,fy,cx,cy` in pixels of image A (and B unless --intrinsics-b is given).
    #[arg(long, value_parser = parse_intrinsics)]
    intrinsics: Intrinsics,
    #[arg(long, value_parser = parse_intrinsics)]
    intrinsics_b: Option<Intrinsics>,
    /// Feature stage: sift or learned.
    #[arg(long, default_value = "sift")]
    features: String,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let config = PipelineConfig::with_features(args.features.parse::<FeatureKind>()?);
    let mut pipeline = Pipeline::new(config)?;
    let (fa, ta) = pipeline.extract(&image_io::load_gray(&args.image_a)?)?;
    let (fb, tb) = pipeline.extract(&image_io::load_gray(&args.image_b)?)?;
    let k_b = args.intrinsics_b.unwrap_or(args.intrinsics);
    let mut estimate = pipeline.estimate_pair(&fa, &fb, &args.intrinsics, &k_b);
    estimate.timings.merge(&ta);
    estimate.timings.merge(&tb);
    let pose = estimate.pose.map(|p| {
        serde_json::json!({
            "R": p.rotation.matrix().transpose().as_slice().to_vec(),
            "t": p.translation.as_slice().to_vec(),
            "q_wxyz": p.quaternion_wxyz(),
        })
    });
    let out = serde_json::json!({
        "pose": pose,
        "matches": estimate.matches.len(),
        "inliers": estimate.num_inliers,
        "confidence": estimate.confidence,
        "failure": estimate.failure,
        "ms": estimate.timings.stages.iter().cloned().collect::<std::collections::HashMap<_, _>>(),
    });
    println!("{out}");
    Ok(if estimate.pose.is_some() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
