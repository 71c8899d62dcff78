//! `dashpose harvest --sequence DIR --out PREFIX [--features sift] [--matcher mnn|learned]
//! [--max-keypoints N] [--guided] [--every K] [--limit N] [--seed S]`: the hypothesis scorer's
//! training data (`--matcher learned`: the matches `--mode full` estimates from, with the
//! prior's epipolar encoding). Per pair of the sequence's pair
//! file it runs the pipeline's matching and motion prior, generates the paper's top-100 batch
//! (`pipeline::scorer::harvest_batch`, the same rows the scorer sees at inference) and writes
//!
//! - `PREFIX.f32`: little-endian f32 rows, one per hypothesis: the scorer features
//!   (`width` floats), then the hypothesis `T_b_a` (R row-major, unit t: 12 floats), then its
//!   inlier count;
//! - `PREFIX.json`: the layout, and per pair its names, ground truth, prior and row range.
//!
//! Labels are computed in Python (`training/scorer/data.py`) from the poses and the ground truth.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;

use crate::dataset;
use crate::pipeline::refine::matched_points;
use crate::pipeline::scorer::{self, BatchPick, ScoredInputs};
use crate::pipeline::{image_io, FeatureKind, MatcherKind, Mode, Pipeline, PipelineConfig};

/// Floats appended to each feature row: R (9), t (3), inlier count (1).
const POSE_FLOATS: usize = 13;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Sequence folder with images/, calib.txt and a pairs file.
    #[arg(long)]
    sequence: PathBuf,
    /// Pairs file (default: SEQ/pairs_gap5-13.txt).
    #[arg(long)]
    pairs: Option<PathBuf>,
    /// Output prefix: writes PREFIX.f32 and PREFIX.json.
    #[arg(long)]
    out: PathBuf,
    /// Feature stage: sift or learned.
    #[arg(long, default_value = "sift")]
    features: String,
    /// Matcher: mnn (mutual nearest neighbours + ratio) or learned (with the prior's epipolar
    /// encoding, as `--mode full`).
    #[arg(long, default_value = "mnn")]
    matcher: String,
    /// Keypoint budget per frame (default: the matcher's, as `eval`).
    #[arg(long)]
    max_keypoints: Option<usize>,
    /// Re-match inside the prior's epipolar band (as the service does; mnn only).
    #[arg(long)]
    guided: bool,
    /// Keep every K-th pair of the file.
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// Stop after N kept pairs (0 = all).
    #[arg(long, default_value_t = 0)]
    limit: usize,
    /// RANSAC seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let seq = &args.sequence;
    let pairs_path = args
        .pairs
        .clone()
        .unwrap_or_else(|| seq.join(dataset::DEFAULT_PAIRS_FILE));
    let mut pairs: Vec<_> = dataset::read_pairs(&pairs_path)?
        .into_iter()
        .step_by(args.every.max(1))
        .collect();
    if args.limit > 0 {
        pairs.truncate(args.limit);
    }
    let calib = dataset::read_calib(&seq.join("calib.txt"))?.intrinsics;
    // The pipeline supplies matches and the prior; its own RANSAC is cut to one sample because
    // `harvest_batch` generates the batch.
    let matcher = args.matcher.parse::<MatcherKind>()?;
    let mut config = PipelineConfig {
        // epi-ransac: the learned matcher sees the prior's epipolar lines, as in full.
        mode: match matcher {
            MatcherKind::Mnn => Mode::Ransac,
            MatcherKind::Learned => Mode::EpiRansac,
        },
        matcher,
        max_keypoints: args.max_keypoints.unwrap_or(matcher.default_keypoints()),
        prior: true,
        ..PipelineConfig::with_features(args.features.parse::<FeatureKind>()?)
    };
    config.matching.guided = args.guided;
    config.ransac.max_iterations = 1;
    config.ransac.min_iterations = 1;
    config.ransac.local_optimization = false;
    let mut pipeline = Pipeline::new(config)?;

    let f32_path = args.out.with_extension("f32");
    let mut rows_out = std::io::BufWriter::new(
        std::fs::File::create(&f32_path).with_context(|| format!("create {f32_path:?}"))?,
    );
    let mut cache = std::collections::HashMap::new();
    let mut records = Vec::with_capacity(pairs.len());
    let (mut row, mut width) = (0usize, None::<usize>);
    for (n, pair) in pairs.iter().enumerate() {
        for name in [&pair.name_a, &pair.name_b] {
            if !cache.contains_key(name) {
                let image = image_io::load_gray(&seq.join("images").join(name))?;
                cache.insert(name.clone(), pipeline.extract(&image)?.0);
            }
        }
        let (fa, fb) = (&cache[&pair.name_a], &cache[&pair.name_b]);
        let (k_a, k_b) = pair.intrinsics.unwrap_or((calib, calib));
        let estimate = pipeline.estimate_pair(fa, fb, &k_a, &k_b);
        let Some(prior) = estimate.prior else {
            tracing::warn!(pair = n, "no motion prior; pair skipped");
            continue;
        };
        let refine = pipeline.config().matching.refine;
        let (points_a, points_b) = matched_points(fa, fb, &estimate.matches, refine);
        let inputs = ScoredInputs {
            a: fa,
            b: fb,
            matches: &estimate.matches,
            prior: &prior,
            pick: BatchPick::Learned,
            seed: args.seed,
        };
        let batch = match scorer::harvest_batch(&points_a, &points_b, &k_a, &k_b, &inputs) {
            Ok(batch) => batch,
            Err(err) => {
                tracing::warn!(pair = n, %err, "no hypotheses; pair skipped");
                continue;
            }
        };
        if *width.get_or_insert(batch.width) != batch.width {
            anyhow::bail!("feature width changed from {width:?} to {}", batch.width);
        }
        for (features, h) in batch.rows.chunks_exact(batch.width).zip(&batch.hypotheses) {
            let r = h.model.pose.rotation.matrix();
            let t = h.model.pose.translation;
            let mut tail = [0f32; POSE_FLOATS];
            for i in 0..3 {
                for j in 0..3 {
                    tail[3 * i + j] = r[(i, j)] as f32;
                }
                tail[9 + i] = t[i] as f32;
            }
            tail[12] = h.num_inliers as f32;
            for v in features.iter().chain(&tail) {
                rows_out.write_all(&v.to_le_bytes())?;
            }
        }
        records.push(serde_json::json!({
            "name_a": pair.name_a,
            "name_b": pair.name_b,
            "gt": pair.b_from_a.to_row_major_3x4(),
            "prior": prior.to_row_major_3x4(),
            "matches": estimate.matches.len(),
            "row": row,
            "count": batch.hypotheses.len(),
        }));
        row += batch.hypotheses.len();
        if (n + 1) % 50 == 0 {
            tracing::info!(pairs = n + 1, total = pairs.len(), "harvested");
        }
    }
    rows_out.flush()?;
    let meta = serde_json::json!({
        "sequence": seq,
        "features": args.features,
        "matcher": args.matcher,
        "guided": args.guided,
        "feature_width": width,
        "cdf_bins": scorer::CDF_BINS,
        "seeds": scorer::SEEDS,
        "prior_pose_features": scorer::PRIOR_POSE_FEATURES,
        "pose_floats": POSE_FLOATS,
        "hypotheses": scorer::HYPOTHESES,
        "top": scorer::TOP_HYPOTHESES,
        "rows": row,
        "pairs": records,
    });
    let json_path = args.out.with_extension("json");
    std::fs::write(&json_path, serde_json::to_vec(&meta)?)
        .with_context(|| format!("write {json_path:?}"))?;
    println!(
        "{} pairs, {row} hypotheses -> {}",
        records.len(),
        f32_path.display()
    );
    Ok(ExitCode::SUCCESS)
}
