//! `dashpose eval --sequence DIR [--pairs FILE] [--mode MODE] [--features KIND] [--limit N]
//! [--ratio R] [--batch-pick learned|msac|inliers] [--json]`:
//! the paper's AUC@5/10/20 table for one pipeline mode on a sequence with ground truth.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use crate::eval::{evaluate, format_table, EvalOptions};
use crate::pipeline::scorer::BatchPick;
use crate::pipeline::{FeatureKind, MatcherKind, Mode, PipelineConfig};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Sequence folder with images/, calib.txt and a pairs file.
    #[arg(long)]
    sequence: PathBuf,
    /// Pairs file (default: SEQ/pairs_gap5-13.txt); the shared or SuperGlue format.
    #[arg(long)]
    pairs: Option<PathBuf>,
    /// Pipeline mode (paper Table III): regressor, ransac, epi-ransac, prior-scorer, full.
    #[arg(long, default_value = "ransac")]
    mode: String,
    /// Feature stage: sift or learned.
    #[arg(long, default_value = "sift")]
    features: String,
    /// Evaluate only the first N pairs (0 = all).
    #[arg(long, default_value_t = 0)]
    limit: usize,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Also compute the motion prior in modes that do not use it (its ms then count in the total).
    #[arg(long)]
    with_prior: bool,
    /// Re-match inside the motion prior's epipolar band (implies the prior).
    #[arg(long)]
    guided: bool,
    /// Answer a pair the estimator fails on with its motion prior, counted as `prior_fallbacks`
    /// (implies the prior; off: a failure counts as an infinite error, as in the paper).
    #[arg(long)]
    prior_fallback: bool,
    /// Matcher: learned (attention + Sinkhorn; epipolar encoding in epi-ransac) or mnn (mutual
    /// nearest neighbours + ratio test).
    #[arg(long, default_value = "learned")]
    matcher: String,
    /// Keypoint budget per frame (default: 1024 for the learned matcher, which was trained and
    /// sized for it; 4000 for mnn).
    #[arg(long)]
    max_keypoints: Option<usize>,
    /// Lowe's ratio of the mutual-NN matcher (accept when d1 < ratio · d2; 1 turns the test off);
    /// default: the feature stage's (0.8 SIFT, 0.9 learned; `FeatureKind::default_ratio`).
    #[arg(long)]
    ratio: Option<f32>,
    /// Keep the detected keypoint positions: no NCC re-localisation of the matches in frame B
    /// (`pipeline/refine.rs`; it runs only with learned features, which carry patches).
    #[arg(long)]
    no_refine: bool,
    /// Pyramid levels of the learned extractor, comma-separated scales of the frame in (0, 1]
    /// (default 1,0.7,0.5: `pipeline::learned::PYRAMID_SCALES`; `1` runs the frame alone).
    #[arg(long, value_delimiter = ',')]
    pyramid: Option<Vec<f32>>,
    /// RANSAC inlier threshold, pixels (Sampson); default 1 px, as the peer's (for learned
    /// features 1.5, 2 and 3 px were measured worse on held-out synthetic renders).
    #[arg(long)]
    ransac_threshold: Option<f64>,
    /// How prior-scorer picks from its top-100 batch: learned (the scorer), msac or inliers
    /// (the same batch scored classically, to isolate the network's gain).
    #[arg(long, default_value = "learned")]
    batch_pick: String,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let matcher = args.matcher.parse::<MatcherKind>()?;
    let mut config = PipelineConfig {
        mode: args.mode.parse::<Mode>()?,
        matcher,
        prior: args.with_prior || args.guided || args.prior_fallback,
        prior_fallback: args.prior_fallback,
        max_keypoints: args.max_keypoints.unwrap_or(matcher.default_keypoints()),
        ..PipelineConfig::with_features(args.features.parse::<FeatureKind>()?)
    };
    config.matching.guided = args.guided;
    if let Some(ratio) = args.ratio {
        if !(ratio > 0.0 && ratio <= 1.0) {
            anyhow::bail!("--ratio must be in (0, 1], got {ratio}");
        }
        config.matching.ratio = ratio;
    }
    config.matching.refine = !args.no_refine;
    if let Some(scales) = args.pyramid {
        if let Some(bad) = crate::pipeline::learned::invalid_pyramid_scale(&scales) {
            anyhow::bail!("--pyramid scales must be in (0, 1], got {bad}");
        }
        config.pyramid = scales;
    }
    config.batch_pick = BatchPick::parse(&args.batch_pick).with_context(|| {
        format!(
            "unknown --batch-pick `{}` (expected one of: {})",
            args.batch_pick,
            BatchPick::NAMES
        )
    })?;
    config.ransac.seed = args.seed;
    if let Some(px) = args.ransac_threshold {
        if !(px.is_finite() && px > 0.0) {
            anyhow::bail!("--ransac-threshold must be a positive number of pixels, got {px}");
        }
        config.ransac.threshold_px = px;
    }
    let options = EvalOptions {
        sequence: args.sequence,
        pairs_file: args.pairs,
        limit: args.limit,
    };
    let bar = indicatif::ProgressBar::new(0).with_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} pairs {eta}")
            .context("progress template")?,
    );
    bar.set_prefix("eval");
    let report = evaluate(&options, config, |done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print!("{}", format_table(&report));
    }
    Ok(ExitCode::SUCCESS)
}
