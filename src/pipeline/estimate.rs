//! Pair estimation for the modes that exist: match the two frames' features — with the learned
//! matcher (epipolar encoding of the prior in epi-ransac), or by mutual nearest neighbours and,
//! with `matching.guided` and a motion prior, a re-match inside the prior's epipolar band — then robustly
//! estimate `T_b_a` with the geometry core's RANSAC. The result carries everything the service
//! stores and serves for a pair (pose, matches, inlier flags, timings) and, when no pose could be
//! found, the reason.

use super::features::Features;
use super::matcher::LearnedMatcher;
use super::matching::{adaptive_band_px, match_guided, match_mutual_nearest, Match};
use super::refine::matched_points;
use super::scorer::{self, ScoredInputs, ScorerSlot};
use super::timings::StageTimings;
use super::PipelineConfig;
use crate::geometry::{
    estimate_relative_pose, fundamental_from_essential, Intrinsics, RelativePose,
};

/// Fewest inliers for a pose to be reported at all; below this the pose is noise. Five fit any
/// minimal sample exactly, so a few more are needed to mean anything.
pub const MIN_INLIERS: usize = 15;

/// The outcome of one pair.
#[derive(Debug, Clone, Default)]
pub struct PairEstimate {
    /// `T_b_a` with unit translation; `None` when the pair failed (see `failure`).
    pub pose: Option<RelativePose>,
    /// The motion prior, once a regressor exists.
    pub prior: Option<RelativePose>,
    pub matches: Vec<Match>,
    /// Per match, the position in B the estimator used: the keypoint as detected, or where
    /// `refine.rs` moved it (learned features).
    pub points_b: Vec<[f32; 2]>,
    /// One flag per match: inlier of the returned pose.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// In [0, 1]: the scorer's predicted label of its pick when it ran, else the inlier ratio.
    pub confidence: f64,
    pub failure: Option<String>,
    /// Why the pose is the motion prior rather than an estimate (`PipelineConfig::prior_fallback`
    /// on and the estimator failed for this reason); `None` for an estimated pose.
    pub prior_fallback: Option<String>,
    pub timings: StageTimings,
}

impl PairEstimate {
    /// Answers a failed pair with its motion prior, when it has one: the pose becomes the prior,
    /// the failure becomes [`PairEstimate::prior_fallback`], confidence 0 (so the service flags
    /// it low-confidence) and no match is an inlier.
    pub fn fall_back_to_prior(&mut self) {
        if let (None, Some(prior), true) = (self.pose, self.prior, self.failure.is_some()) {
            self.pose = Some(prior);
            self.prior_fallback = self.failure.take();
            self.confidence = 0.0;
            self.num_inliers = 0;
            self.inliers.fill(false);
        }
    }
}

/// The learned stages a pair may run, owned by the [`super::Pipeline`] and lent per pair.
#[derive(Default)]
pub struct LearnedStages<'a> {
    /// The learned matcher when the config asks for it (it sees the prior's epipolar lines in
    /// epi-ransac and full); `None` = mutual nearest neighbours.
    pub matcher: Option<&'a mut LearnedMatcher>,
    /// The prior-aware scorer path (prior-scorer and full): with a prior, the pose comes from
    /// the paper's top-100 hypotheses picked by `config.batch_pick` and the pair's confidence is
    /// the scorer's; `None` (or no prior) = plain RANSAC.
    pub scorer: Option<ScorerSlot<'a>>,
}

/// Matches `a` against `b` and estimates the pose; never panics on degenerate input. Without a
/// learned matcher, `prior` guides nearest-neighbour matching when `config.matching.guided` is
/// set.
pub fn estimate_pair(
    config: &PipelineConfig,
    stages: LearnedStages<'_>,
    a: &Features,
    b: &Features,
    k_a: &Intrinsics,
    k_b: &Intrinsics,
    prior: Option<&RelativePose>,
) -> PairEstimate {
    let LearnedStages { matcher, scorer } = stages;
    let mut out = PairEstimate::default();
    if let Some(matcher) = matcher {
        let lines_from = prior.filter(|_| config.encodes_epipolar_lines());
        match out.timings.time("matching", || {
            matcher.match_pair(a, b, k_a, k_b, lines_from)
        }) {
            Ok(matches) => out.matches = matches,
            Err(err) => {
                out.failure = Some(format!("matcher: {err}"));
                return out;
            }
        }
    } else {
        out.matches = out
            .timings
            .time("matching", || match_mutual_nearest(a, b, &config.matching));
    }
    let guided = config.matching.guided && config.matcher == super::MatcherKind::Mnn;
    if let (true, Some(prior)) = (guided, prior) {
        out.matches = out.timings.time("guided_matching", || {
            let f = fundamental_from_essential(&prior.essential(), k_a, k_b);
            let band = adaptive_band_px(a, b, &out.matches, &f);
            match_guided(a, b, &f, band, &config.matching)
        });
    }
    out.inliers = vec![false; out.matches.len()];
    let (points_a, points_b) = out.timings.time("refine", || {
        matched_points(a, b, &out.matches, config.matching.refine)
    });
    out.points_b = points_b.iter().map(|p| [p.x as f32, p.y as f32]).collect();
    let matches = &out.matches;
    let report = out.timings.time("ransac", || match (scorer, prior) {
        (Some(ScorerSlot(session)), Some(prior)) => {
            let inputs = ScoredInputs {
                a,
                b,
                matches,
                prior,
                pick: config.batch_pick,
                seed: config.ransac.seed,
            };
            scorer::estimate_scored(session, &points_a, &points_b, k_a, k_b, &inputs)
                .map(|s| (s.report, s.confidence))
                .map_err(|e| e.to_string())
        }
        _ => estimate_relative_pose(&points_a, &points_b, k_a, k_b, &config.ransac)
            .map(|r| (r, None))
            .map_err(|e| e.to_string()),
    });
    match report {
        Ok((report, confidence)) if report.num_inliers >= MIN_INLIERS => {
            out.pose = Some(report.pose);
            out.num_inliers = report.num_inliers;
            out.confidence =
                confidence.unwrap_or(report.num_inliers as f64 / out.matches.len().max(1) as f64);
            out.inliers = report.inliers;
        }
        Ok((report, _)) => {
            out.num_inliers = report.num_inliers;
            out.failure = Some(format!(
                "only {} inliers among {} matches (need {MIN_INLIERS})",
                report.num_inliers,
                out.matches.len()
            ));
        }
        Err(err) => out.failure = Some(err),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_pair_falls_back_to_its_prior_and_an_estimated_one_does_not() {
        let prior = RelativePose::new(
            nalgebra::Rotation3::from_euler_angles(0.0, 0.02, 0.0),
            nalgebra::Vector3::new(0.0, 0.0, 1.0),
        );
        let failed = || PairEstimate {
            prior: Some(prior),
            inliers: vec![true, false],
            num_inliers: 1,
            confidence: 0.5,
            failure: Some("only 1 inliers among 2 matches (need 15)".into()),
            ..PairEstimate::default()
        };
        let mut out = failed();
        out.fall_back_to_prior();
        assert_eq!(out.pose, Some(prior));
        assert_eq!(out.failure, None);
        assert_eq!(out.prior_fallback.as_deref(), failed().failure.as_deref());
        assert_eq!((out.confidence, out.num_inliers), (0.0, 0));
        assert_eq!(out.inliers, vec![false, false]);

        // No prior: the failure stays a failure.
        let mut no_prior = PairEstimate {
            prior: None,
            ..failed()
        };
        no_prior.fall_back_to_prior();
        assert!(no_prior.pose.is_none() && no_prior.failure.is_some());

        // An estimated pose is kept.
        let estimated = RelativePose::new(
            nalgebra::Rotation3::identity(),
            nalgebra::Vector3::new(1.0, 0.0, 0.0),
        );
        let mut ok = PairEstimate {
            pose: Some(estimated),
            failure: None,
            ..failed()
        };
        ok.fall_back_to_prior();
        assert_eq!(ok.pose, Some(estimated));
        assert!(ok.prior_fallback.is_none());
    }
}
