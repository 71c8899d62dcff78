//! `dashpose eval`: score a pipeline mode on a sequence with ground truth, exactly as the paper's
//! protocol (see `geometry::auc`): per pair the error is max(rotation, translation-direction
//! angle), failures count as infinite, AUC@5/10/20 by SuperGlue's trapezoid.
//!
//! ```text
//! SEQ/{calib.txt, pairs file} ─► frames named by the pairs ─► Pipeline::extract (once per frame)
//!                            ─► Pipeline::estimate_pair per pair ─► errors ─► AUC + stage medians
//! ```
//! Uses `pipeline`, `geometry` and `dataset`; knows nothing of the service.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use crate::dataset::{self, DatasetError, PairRecord};
use image::GrayImage;
use nalgebra::Point2;

use crate::geometry::{
    fundamental_from_essential, pose_auc, sampson_distance, Intrinsics, RelativePose,
};
use crate::pipeline::{
    image_io, Features, Match, Pipeline, PipelineConfig, PipelineError, StageTimings,
};

/// The protocol's AUC thresholds, degrees.
pub const AUC_THRESHOLDS_DEG: [f64; 3] = [5.0, 10.0, 20.0];
/// A match is "correct" when its Sampson distance under the ground-truth pose is below this,
/// pixels (SuperGlue's epipolar precision uses 1e-4 in normalised coordinates, ≈ 0.07 px at
/// KITTI's focal length, too strict for SIFT's localisation; 3 px is the training labels' radius).
pub const MATCH_PRECISION_PX: f64 = 3.0;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error("{0} is not a sequence folder: {1}")]
    NotASequence(PathBuf, String),
    #[error("pair {line} names frame {name}, which is not in {dir}")]
    MissingFrame {
        line: usize,
        name: String,
        dir: PathBuf,
    },
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub sequence: PathBuf,
    /// Pair file; default `SEQ/pairs_gap5-13.txt`.
    pub pairs_file: Option<PathBuf>,
    /// Evaluate only the first N pairs (0 = all).
    pub limit: usize,
}

/// One evaluated pair.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PairOutcome {
    pub name_a: String,
    pub name_b: String,
    /// max(rotation, translation) error in degrees; `null` in JSON (infinite) for a failure.
    pub err_deg: Option<f64>,
    pub rot_err_deg: Option<f64>,
    pub trans_err_deg: Option<f64>,
    /// The motion prior's errors, when the pipeline computed one.
    pub prior_err_deg: Option<f64>,
    pub prior_rot_err_deg: Option<f64>,
    pub prior_trans_err_deg: Option<f64>,
    pub matches: usize,
    pub inliers: usize,
    /// Share of the matches within [`MATCH_PRECISION_PX`] of the ground-truth epipolar geometry.
    pub match_precision: Option<f64>,
    /// Share of the matches whose keypoint in A lies on an independently moving vehicle (only
    /// for sequences with `dynamic/` masks, as `dashpose synth` writes).
    pub moving_share: Option<f64>,
    /// The pair's confidence (scorer's predicted label in prior-scorer mode, else inlier ratio).
    pub confidence: f64,
    pub failure: Option<String>,
    /// The pose is the motion prior because the estimator failed for this reason
    /// (`--prior-fallback`).
    pub prior_fallback: Option<String>,
    /// Milliseconds per stage for this pair; `features` counts both frames' extraction.
    pub ms: HashMap<String, f64>,
}

/// AUCs and median errors of one set of per-pair errors (failures are `None`, infinite).
#[derive(Debug, Clone, serde::Serialize)]
pub struct ErrorSummary {
    pub auc5: f64,
    pub auc10: f64,
    pub auc20: f64,
    pub failures: usize,
    pub median_err_deg: Option<f64>,
    pub median_rot_err_deg: Option<f64>,
    pub median_trans_err_deg: Option<f64>,
}

impl ErrorSummary {
    /// From (max, rotation, translation) errors per pair.
    pub fn new(errors: &[Option<(f64, f64, f64)>]) -> ErrorSummary {
        let max: Vec<f64> = errors
            .iter()
            .map(|e| e.map_or(f64::INFINITY, |e| e.0))
            .collect();
        let auc = pose_auc(&max, &AUC_THRESHOLDS_DEG);
        let of = |f: fn(&(f64, f64, f64)) -> f64| {
            median(&errors.iter().flatten().map(f).collect::<Vec<_>>())
        };
        ErrorSummary {
            auc5: auc[0],
            auc10: auc[1],
            auc20: auc[2],
            failures: errors.iter().filter(|e| e.is_none()).count(),
            median_err_deg: median(&max).filter(|m| m.is_finite()),
            median_rot_err_deg: of(|e| e.1),
            median_trans_err_deg: of(|e| e.2),
        }
    }
}

/// The report `dashpose eval --json` prints.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalReport {
    pub mode: String,
    pub features: String,
    pub matcher: String,
    pub sequence: String,
    pub auc5: f64,
    pub auc10: f64,
    pub auc20: f64,
    pub pairs: usize,
    pub failures: usize,
    /// Pairs answered by the motion prior after the estimator failed (`--prior-fallback`).
    pub prior_fallbacks: usize,
    /// Median of the pair errors, failures counted as infinite (`null` if more than half failed).
    pub median_err_deg: Option<f64>,
    /// Medians of the rotation and translation-direction errors of the pairs with a pose.
    pub median_rot_err_deg: Option<f64>,
    pub median_trans_err_deg: Option<f64>,
    /// The same measures for the motion prior of every pair, when the pipeline computed one
    /// (`--mode regressor`, or `--with-prior`).
    pub prior: Option<ErrorSummary>,
    /// Matches of all pairs within [`MATCH_PRECISION_PX`] of the GT epipolar geometry, over all
    /// matches (`null` without matches).
    pub match_precision: Option<f64>,
    /// Matches on moving vehicles over all matches (`null` without `dynamic/` masks).
    pub moving_match_share: Option<f64>,
    /// Mean matches per pair.
    pub matches_per_pair: f64,
    /// Median milliseconds per pair of each stage, plus `total`.
    pub ms_per_pair: HashMap<String, f64>,
    pub per_pair: Vec<PairOutcome>,
}

/// Runs the evaluation; `progress` is called after each pair with (done, total).
pub fn evaluate(
    options: &EvalOptions,
    config: PipelineConfig,
    mut progress: impl FnMut(usize, usize),
) -> Result<EvalReport, EvalError> {
    let seq = &options.sequence;
    if !seq.join("images").is_dir() {
        return Err(EvalError::NotASequence(
            seq.clone(),
            "no images/ folder".into(),
        ));
    }
    let pairs_path = options
        .pairs_file
        .clone()
        .unwrap_or_else(|| seq.join(dataset::DEFAULT_PAIRS_FILE));
    let mut pairs = dataset::read_pairs(&pairs_path)?;
    if options.limit > 0 {
        pairs.truncate(options.limit);
    }
    // calib.txt is required unless every pair carries its own intrinsics (SuperGlue format).
    let calib = if pairs.iter().all(|p| p.intrinsics.is_some()) {
        None
    } else {
        Some(dataset::read_calib(&seq.join("calib.txt"))?.intrinsics)
    };
    check_frames_exist(seq, &pairs)?;

    let (mode, features, matcher) = (
        config.mode.to_string(),
        config.features.to_string(),
        config.matcher.to_string(),
    );
    let mut pipeline = Pipeline::new(config)?;
    let mut masks: HashMap<String, Option<GrayImage>> = HashMap::new();
    let mut cache: HashMap<String, (Features, StageTimings)> = HashMap::new();
    let mut per_pair = Vec::with_capacity(pairs.len());
    for (i, pair) in pairs.iter().enumerate() {
        for name in [&pair.name_a, &pair.name_b] {
            if !cache.contains_key(name) {
                let image = image_io::load_gray(&seq.join("images").join(name))?;
                cache.insert(name.clone(), pipeline.extract(&image)?);
            }
        }
        let (k_a, k_b) = pair_intrinsics(pair, calib);
        let (fa, ta) = &cache[&pair.name_a];
        let (fb, tb) = &cache[&pair.name_b];
        let estimate = pipeline.estimate_pair(fa, fb, &k_a, &k_b);
        let mut timings = ta.clone();
        timings.merge(tb);
        timings.merge(&estimate.timings);
        let error = estimate.pose.map(|p| p.error_against(&pair.b_from_a));
        let prior_error = estimate.prior.map(|p| p.error_against(&pair.b_from_a));
        let mut ms: HashMap<String, f64> = timings.stages.iter().cloned().collect();
        ms.insert("total".into(), timings.total_ms());
        let gt = (&pair.b_from_a, &k_a, &k_b);
        let mask = masks
            .entry(pair.name_a.clone())
            .or_insert_with(|| moving_mask(seq, &pair.name_a));
        per_pair.push(PairOutcome {
            name_a: pair.name_a.clone(),
            name_b: pair.name_b.clone(),
            err_deg: error.map(|e| e.max_deg()),
            rot_err_deg: error.map(|e| e.rotation_deg),
            trans_err_deg: error.map(|e| e.translation_deg),
            prior_err_deg: prior_error.map(|e| e.max_deg()),
            prior_rot_err_deg: prior_error.map(|e| e.rotation_deg),
            prior_trans_err_deg: prior_error.map(|e| e.translation_deg),
            matches: estimate.matches.len(),
            inliers: estimate.num_inliers,
            match_precision: match_precision(&estimate.matches, fa, fb, gt),
            moving_share: mask
                .as_ref()
                .and_then(|m| moving_share(&estimate.matches, fa, m)),
            confidence: estimate.confidence,
            failure: estimate.failure.clone(),
            prior_fallback: estimate.prior_fallback.clone(),
            ms,
        });
        progress(i + 1, pairs.len());
    }
    Ok(summarize(mode, features, matcher, seq, per_pair))
}

/// The `dynamic/` mask of frame `name` (same stem, `.png`), when the sequence has one.
fn moving_mask(seq: &Path, name: &str) -> Option<GrayImage> {
    let stem = Path::new(name).file_stem()?;
    let path = seq.join("dynamic").join(stem).with_extension("png");
    image::open(path).ok().map(|i| i.to_luma8())
}

fn match_precision(
    matches: &[Match],
    a: &Features,
    b: &Features,
    (b_from_a, k_a, k_b): (&RelativePose, &Intrinsics, &Intrinsics),
) -> Option<f64> {
    let f = fundamental_from_essential(&b_from_a.essential(), k_a, k_b);
    let correct = matches
        .iter()
        .filter(|m| {
            let (pa, pb) = (&a.keypoints[m.a as usize], &b.keypoints[m.b as usize]);
            let (pa, pb) = (
                Point2::new(pa.x as f64, pa.y as f64),
                Point2::new(pb.x as f64, pb.y as f64),
            );
            sampson_distance(&f, &pa, &pb) < MATCH_PRECISION_PX
        })
        .count();
    share(correct, matches.len())
}

fn moving_share(matches: &[Match], a: &Features, mask: &GrayImage) -> Option<f64> {
    let moving = matches
        .iter()
        .filter(|m| {
            let k = &a.keypoints[m.a as usize];
            let (x, y) = (k.x.round() as u32, k.y.round() as u32);
            x < mask.width() && y < mask.height() && mask.get_pixel(x, y)[0] > 0
        })
        .count();
    share(moving, matches.len())
}

fn share(part: usize, whole: usize) -> Option<f64> {
    (whole > 0).then(|| part as f64 / whole as f64)
}

fn pair_intrinsics(pair: &PairRecord, calib: Option<Intrinsics>) -> (Intrinsics, Intrinsics) {
    match (pair.intrinsics, calib) {
        (Some(k), _) => k,
        (None, Some(k)) => (k, k),
        (None, None) => unreachable!("calib.txt is read whenever a pair lacks intrinsics"),
    }
}

fn check_frames_exist(seq: &Path, pairs: &[PairRecord]) -> Result<(), EvalError> {
    let dir = seq.join("images");
    for (i, p) in pairs.iter().enumerate() {
        for name in [&p.name_a, &p.name_b] {
            // Names come from a file: refuse anything that could leave images/.
            let safe = !name.contains("..") && !Path::new(name).is_absolute();
            if !safe || !dir.join(name).is_file() {
                return Err(EvalError::MissingFrame {
                    line: i + 1,
                    name: name.clone(),
                    dir,
                });
            }
        }
    }
    Ok(())
}

/// AUCs, failures, medians from per-pair outcomes.
pub fn summarize(
    mode: String,
    features: String,
    matcher: String,
    seq: &Path,
    per_pair: Vec<PairOutcome>,
) -> EvalReport {
    let triple = |e: Option<f64>, r: Option<f64>, t: Option<f64>| Some((e?, r?, t?));
    let pose = ErrorSummary::new(
        &per_pair
            .iter()
            .map(|p| triple(p.err_deg, p.rot_err_deg, p.trans_err_deg))
            .collect::<Vec<_>>(),
    );
    let prior_errors: Vec<_> = per_pair
        .iter()
        .map(|p| triple(p.prior_err_deg, p.prior_rot_err_deg, p.prior_trans_err_deg))
        .collect();
    let prior = prior_errors
        .iter()
        .any(|e| e.is_some())
        .then(|| ErrorSummary::new(&prior_errors));
    let mut stage_names: Vec<&String> = per_pair.iter().flat_map(|p| p.ms.keys()).collect();
    stage_names.sort();
    stage_names.dedup();
    let ms_per_pair = stage_names
        .into_iter()
        .map(|s| {
            let values: Vec<f64> = per_pair
                .iter()
                .map(|p| p.ms.get(s).copied().unwrap_or(0.0))
                .collect();
            (s.clone(), median(&values).unwrap_or(0.0))
        })
        .collect();
    // Pooled over all matches: a pair's share weighs by its match count.
    let pooled = |share: fn(&PairOutcome) -> Option<f64>| {
        let (part, whole) = per_pair
            .iter()
            .fold((0.0, 0usize), |(p, w), o| match share(o) {
                Some(s) => (p + s * o.matches as f64, w + o.matches),
                None => (p, w),
            });
        (whole > 0).then(|| part / whole as f64)
    };
    let matches_per_pair =
        per_pair.iter().map(|p| p.matches as f64).sum::<f64>() / per_pair.len().max(1) as f64;
    EvalReport {
        mode,
        features,
        matcher,
        match_precision: pooled(|p| p.match_precision),
        moving_match_share: pooled(|p| p.moving_share),
        matches_per_pair,
        sequence: seq.display().to_string(),
        auc5: pose.auc5,
        auc10: pose.auc10,
        auc20: pose.auc20,
        pairs: per_pair.len(),
        failures: pose.failures,
        prior_fallbacks: per_pair
            .iter()
            .filter(|p| p.prior_fallback.is_some())
            .count(),
        median_err_deg: pose.median_err_deg,
        median_rot_err_deg: pose.median_rot_err_deg,
        median_trans_err_deg: pose.median_trans_err_deg,
        prior,
        ms_per_pair,
        per_pair,
    }
}

/// Median (mean of the two middle values for even counts); `None` for no values.
pub fn median(values: &[f64]) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// The human-readable table `dashpose eval` prints without `--json`.
pub fn format_table(r: &EvalReport) -> String {
    let mut out = format!(
        "sequence {}  mode {}  features {}  matcher {}\n\
         pairs {}  failures {}  median error {}\n\
         AUC@5   AUC@10  AUC@20\n{:.4}  {:.4}  {:.4}\n",
        r.sequence,
        r.mode,
        r.features,
        r.matcher,
        r.pairs,
        r.failures,
        r.median_err_deg
            .map_or("inf".to_string(), |m| format!("{m:.3}°")),
        r.auc5,
        r.auc10,
        r.auc20
    );
    if let Some(p) = &r.prior {
        out = format!(
            "{out}prior: AUC@5/10/20 {:.4} {:.4} {:.4}, median error {}\n",
            p.auc5,
            p.auc10,
            p.auc20,
            p.median_err_deg
                .map_or("inf".to_string(), |m| format!("{m:.3}°"))
        );
    }
    out.push_str("median ms per pair:");
    let mut stages: Vec<_> = r.ms_per_pair.iter().collect();
    stages.sort_by(|a, b| a.0.cmp(b.0));
    for (stage, ms) in stages {
        out.push_str(&format!(" {stage} {ms:.1}"));
    }
    out.push('\n');
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn outcome(err: Option<f64>, total: f64) -> PairOutcome {
        PairOutcome {
            name_a: "a".into(),
            name_b: "b".into(),
            err_deg: err,
            rot_err_deg: err,
            trans_err_deg: err,
            prior_err_deg: err.map(|e| e * 2.0),
            prior_rot_err_deg: err.map(|e| e * 2.0),
            prior_trans_err_deg: err.map(|e| e * 2.0),
            matches: 10,
            inliers: 0,
            match_precision: err.map(|e| 1.0 / e),
            moving_share: None,
            confidence: 0.0,
            failure: err.is_none().then(|| "no pose".into()),
            prior_fallback: None,
            ms: [("total".to_string(), total)].into_iter().collect(),
        }
    }

    #[test]
    fn summary_counts_failures_as_infinite() {
        let r = summarize(
            "ransac".into(),
            "sift".into(),
            "mnn".into(),
            Path::new("seq"),
            vec![
                outcome(Some(1.0), 3.0),
                outcome(Some(3.0), 5.0),
                outcome(None, 10.0),
            ],
        );
        assert_eq!((r.pairs, r.failures), (3, 1));
        assert!(
            (r.auc5 - 0.5).abs() < 1e-12,
            "same curve as geometry::auc's hand example"
        );
        assert_eq!(r.median_err_deg, Some(3.0));
        assert_eq!(
            r.median_rot_err_deg,
            Some(2.0),
            "over the pairs with a pose"
        );
        assert_eq!(r.ms_per_pair["total"], 5.0);
        // (1 + 1/3) · 10 correct of the 20 matches of the two pairs that report a precision.
        assert!((r.match_precision.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(r.moving_match_share, None, "no masks, no share");
        let prior = r.prior.expect("pairs carry prior errors");
        assert_eq!((prior.failures, prior.median_err_deg), (1, Some(6.0)));
    }

    #[test]
    fn median_of_even_and_odd() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
    }
}
