//! The bodies of the three task kinds, synchronous, run on a compute thread: `prepare` (read the
//! clip's telemetry and side file, plan distance sampling from its GPS, decode the clip, store the
//! aligned telemetry, features per frame as blobs with the job's feature stage, plan the pair
//! batches, each naming the job's pipeline), `pairs` (estimate a batch of pairs from stored
//! features with the pipeline its batch names, so features and matching always agree) and
//! `finalize` (chain the trajectory, metrics against ground truth, job timings). Each returns the
//! [`Completion`] the worker commits atomically with the task; nothing here talks to the
//! database, so a task killed at any instant leaves only files that its next attempt overwrites.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use super::compute::Computes;
use super::TaskError;
use crate::blobs::{BlobKey, Blobs};
use crate::domain::spec::{
    ClipSource, ClipSpec, MatchRecord, MetricsRecord, PairBatch, PairMetric, PairRecord,
    PlannedPair, PoseRecord, SamplingSpec, TrajectoryPoint, CLIP_FILE, GROUND_TRUTH_FILE,
    TELEMETRY_SIDE_FILE,
};
use crate::domain::{Clip, JobId, NewTask, PairResult, Task, TaskKind};
use crate::geometry::{pose_auc, RelativePose};
use crate::pipeline::decode::{decode_clip, DecodeLimits, FrameFile, Sampling};
use crate::pipeline::image_io::load_gray;
use crate::pipeline::{Features, PairEstimate, StageTimings};
use crate::store::Completion;
use crate::telemetry;
use crate::telemetry::prior as telemetry_prior;

/// Pairs per `pairs` task: small enough that a lost lease costs seconds, large enough that queue
/// round trips are noise next to the matching.
pub const PAIRS_PER_TASK: usize = 16;
/// AUC thresholds of the evaluation protocol, degrees.
pub const AUC_THRESHOLDS_DEG: [f64; 3] = [5.0, 10.0, 20.0];
/// Name of the scratch directory for decoded frames inside a job's blob directory.
const DECODE_SCRATCH: &str = "decode-scratch";

/// Flags a running task polls between frames and pairs: the lease was lost, or the worker is
/// shutting down and the grace period is over.
pub struct StopFlags<'a> {
    pub lease_lost: &'a AtomicBool,
    pub shutdown: &'a AtomicBool,
}

impl StopFlags<'_> {
    fn check(&self) -> Result<(), TaskError> {
        if self.lease_lost.load(Ordering::SeqCst) || self.shutdown.load(Ordering::SeqCst) {
            Err(TaskError::Interrupted)
        } else {
            Ok(())
        }
    }
}

fn timings_json(t: &StageTimings) -> serde_json::Value {
    serde_json::Value::Object(
        t.stages
            .iter()
            .map(|(stage, ms)| (stage.clone(), serde_json::json!(ms)))
            .collect(),
    )
}

/// The spec the API stored with the clip.
pub fn clip_spec(clip: &Clip) -> Result<ClipSpec, TaskError> {
    serde_json::from_value(clip.metadata.clone())
        .map_err(|e| TaskError::BadPayload(format!("clip {} spec: {e}", clip.id)))
}

/// The decoder's sampling for a clip spec. Distance sampling decodes every frame and keeps
/// those its plan lists ([`decode_sampled`] does both, as prepare did).
pub fn sampling_of(spec: &ClipSpec) -> Sampling {
    match spec.sampling {
        SamplingSpec::All | SamplingSpec::EveryM(_) => Sampling::All,
        SamplingSpec::EveryNth(n) => Sampling::EveryNth(n),
        SamplingSpec::Fps(f) => Sampling::Fps(f),
    }
}

/// Decodes a prepared job's sampled frames exactly as prepare did (the dashboard's frames):
/// under distance sampling the frames its stored plan kept, else [`sampling_of`].
pub fn decode_sampled(
    blobs: &Blobs,
    job: JobId,
    clip_path: &Path,
    spec: &ClipSpec,
    scratch: &Path,
    limits: &DecodeLimits,
) -> Result<Vec<FrameFile>, crate::pipeline::decode::DecodeError> {
    let frames = decode_clip(clip_path, sampling_of(spec), scratch, limits)?;
    Ok(match spec.sampling {
        SamplingSpec::EveryM(_) => keep_source_frames(frames, &kept_source_frames(blobs, job)),
        _ => frames,
    })
}

/// The source frames distance sampling kept for a job (empty for other policies).
pub fn kept_source_frames(blobs: &Blobs, job: JobId) -> Vec<u32> {
    blobs
        .read_sync(&BlobKey::job_file(job, telemetry::TELEMETRY_FILE))
        .ok()
        .and_then(|bytes| serde_json::from_slice::<telemetry::ClipTelemetry>(&bytes).ok())
        .and_then(|t| t.distance_sampling)
        .map(|d| d.kept_source_frames)
        .unwrap_or_default()
}

/// The decoded frames whose source index is in `kept` (increasing); the others are deleted.
fn keep_source_frames(frames: Vec<FrameFile>, kept: &[u32]) -> Vec<FrameFile> {
    let mut next = kept.iter().peekable();
    frames
        .into_iter()
        .enumerate()
        .filter_map(|(k, f)| {
            if next.peek().is_some_and(|&&want| want as usize == k) {
                next.next();
                Some(FrameFile {
                    source_index: Some(k),
                    ..f
                })
            } else {
                let _ = std::fs::remove_file(&f.path);
                None
            }
        })
        .collect()
}

fn ground_truth(blobs: &Blobs, clip: &Clip) -> Result<Vec<RelativePose>, TaskError> {
    let bytes = blobs.read_sync(&BlobKey::clip_file(clip.id, GROUND_TRUTH_FILE))?;
    let text = String::from_utf8_lossy(&bytes);
    crate::dataset::parse_poses(&text, GROUND_TRUTH_FILE)
        .map_err(|e| TaskError::GroundTruth(e.to_string()))
}

/// Decodes the clip, extracts and stores features of every frame, and plans the pair batches.
pub fn prepare(
    computes: &mut Computes,
    blobs: &Blobs,
    job: JobId,
    clip: &Clip,
    limits: &DecodeLimits,
    stop: &StopFlags<'_>,
) -> Result<Completion, TaskError> {
    let spec = clip_spec(clip)?;
    let mut timings = StageTimings::default();
    let scratch = blobs.path(&BlobKey::job_dir(job)).join(DECODE_SCRATCH);
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch)
        .map_err(|e| TaskError::Io(format!("{}: {e}", scratch.display())))?;
    let result = prepare_in(
        computes,
        blobs,
        job,
        clip,
        &spec,
        limits,
        stop,
        &scratch,
        &mut timings,
    );
    let _ = std::fs::remove_dir_all(&scratch);
    let (frame_count, pairs, intrinsics) = result?;
    let follow_ups = pairs
        .chunks(PAIRS_PER_TASK)
        .map(|chunk| {
            let batch = PairBatch {
                intrinsics,
                pairs: chunk.to_vec(),
                pipeline: spec.pipeline(),
            };
            Ok(NewTask {
                kind: TaskKind::Pairs,
                payload: serde_json::to_value(&batch)
                    .map_err(|e| TaskError::BadPayload(e.to_string()))?,
            })
        })
        .collect::<Result<Vec<_>, TaskError>>()?;
    Ok(Completion {
        follow_ups,
        progress_total: Some(pairs.len() as u64),
        frame_count: Some(frame_count),
        task_timings: Some(timings_json(&timings)),
        ..Completion::default()
    })
}

#[allow(clippy::too_many_arguments)]
fn prepare_in(
    computes: &mut Computes,
    blobs: &Blobs,
    job: JobId,
    clip: &Clip,
    spec: &ClipSpec,
    limits: &DecodeLimits,
    stop: &StopFlags<'_>,
    scratch: &Path,
    timings: &mut StageTimings,
) -> Result<(u32, Vec<PlannedPair>, crate::geometry::Intrinsics), TaskError> {
    let clip_path = blobs.path(&BlobKey::clip_file(clip.id, CLIP_FILE));
    let loaded = (spec.source == ClipSource::Video).then(|| {
        timings.time("telemetry", || {
            load_telemetry(blobs, clip, spec.telemetry_offset_s, &clip_path)
        })
    });
    // Distance sampling is planned from the GPS before decoding, so a clip without GPS fails
    // before the expensive part, with the reason.
    let mut plan = match (spec.sampling, &loaded) {
        (SamplingSpec::EveryM(every_m), Some(loaded)) => {
            let source_times = telemetry::video_frame_times(&clip_path).unwrap_or_default();
            let why = loaded.warnings.join("; ");
            let why = if why.is_empty() { "no GPS fixes" } else { &why };
            Some(
                telemetry::plan_distance_sampling(
                    loaded.telemetry.as_ref(),
                    &source_times,
                    every_m,
                    why,
                )
                .map_err(|e| TaskError::Sampling(e.to_string()))?,
            )
        }
        (SamplingSpec::EveryM(_), None) => {
            return Err(TaskError::Sampling(
                "sampling.every_m is for videos (frame archives have no GPS)".into(),
            ))
        }
        _ => None,
    };
    let mut frames = timings.time("decode", || {
        decode_clip(&clip_path, sampling_of(spec), scratch, limits)
    })?;
    if let Some(plan) = &mut plan {
        // The sample table and the decoder can disagree by a frame at the end.
        let decoded = frames.len();
        plan.kept_source_frames.retain(|&k| (k as usize) < decoded);
        frames = keep_source_frames(frames, &plan.kept_source_frames);
        tracing::info!(%job, kept = frames.len(), of = decoded, skipped = ?plan.skipped,
            "distance sampling");
    }
    let frame_count = frames.len() as u32;
    if let Some(loaded) = &loaded {
        let stored = timings.time("telemetry", || {
            store_telemetry(blobs, job, spec, &clip_path, loaded, &frames, plan)
        });
        stored?;
    }
    // Plan and check the ground truth before the expensive part, so a bad request fails fast.
    let planned: Vec<PlannedPair> = spec
        .pairs
        .pairs(frame_count)?
        .into_iter()
        .enumerate()
        .map(|(index, [i, j])| PlannedPair {
            index: index as u32,
            i,
            j,
        })
        .collect();
    if spec.ground_truth {
        let poses = ground_truth(blobs, clip)?;
        let needed = frames
            .iter()
            .filter_map(|f| f.source_index)
            .max()
            .map_or(0, |m| m + 1);
        if poses.len() < needed {
            return Err(TaskError::GroundTruth(format!(
                "ground_truth has {} poses; the clip's frames need {needed}",
                poses.len()
            )));
        }
    }
    let compute = computes.get(spec.pipeline())?;
    let mut size = None;
    for (k, frame) in frames.iter().enumerate() {
        stop.check()?;
        let image = timings
            .time("load", || load_gray(&frame.path))
            .map_err(|source| TaskError::Frame { frame: k, source })?;
        let dims = image.dimensions();
        match size {
            None => size = Some(dims),
            Some(first) if first != dims => {
                return Err(TaskError::FrameSize {
                    frame: k,
                    size: dims,
                    first,
                });
            }
            _ => {}
        }
        let (features, t) = compute
            .extract(&image)
            .map_err(|source| TaskError::Frame { frame: k, source })?;
        timings.merge(&t);
        blobs.put_sync(&BlobKey::features(job, k as u32), &features.to_bytes())?;
        crate::failpoint::point("prepare:frame");
    }
    let (w, h) = size.unwrap_or((0, 0));
    let intrinsics = spec.camera.intrinsics(w, h);
    if !intrinsics.is_valid() {
        return Err(TaskError::BadPayload(format!(
            "intrinsics {intrinsics:?} are not valid"
        )));
    }
    Ok((frame_count, planned, intrinsics))
}

/// The clip's camera telemetry (GPMF/CAMM) and its GPX/NMEA side file, if one was uploaded.
/// Never fails: what is missing or broken becomes a warning.
fn load_telemetry(
    blobs: &Blobs,
    clip: &Clip,
    offset_s: Option<f64>,
    clip_path: &Path,
) -> telemetry::LoadedTelemetry {
    let side_path = blobs.path(&BlobKey::clip_file(clip.id, TELEMETRY_SIDE_FILE));
    let (side, unreadable) = match std::fs::read(&side_path) {
        Ok(bytes) => (Some(bytes), None),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => (None, None),
        Err(e) => (
            None,
            Some(format!("telemetry side file unreadable: {e}; ignored")),
        ),
    };
    let mut loaded = telemetry::load_clip_telemetry(clip_path, side.as_deref(), offset_s);
    loaded.warnings.extend(unreadable);
    loaded
}

/// Aligns the clip's telemetry to the sampled frames and stores it as the job's
/// `telemetry.json` (with the distance-sampling plan, when there is one). Missing or broken
/// telemetry is logged and stored as a report (never a task failure); only the blob write can
/// fail.
fn store_telemetry(
    blobs: &Blobs,
    job: JobId,
    spec: &ClipSpec,
    clip_path: &Path,
    loaded: &telemetry::LoadedTelemetry,
    frames: &[FrameFile],
    plan: Option<telemetry::DistanceSampling>,
) -> Result<(), TaskError> {
    let source_times = telemetry::video_frame_times(clip_path).unwrap_or_default();
    let frame_times: Vec<f64> = frames
        .iter()
        .enumerate()
        .map(|(k, f)| match (spec.sampling, f.source_index) {
            (SamplingSpec::Fps(fps), _) => k as f64 / fps,
            (_, Some(i)) => source_times.get(i).copied().unwrap_or(f64::NAN),
            (_, None) => f64::NAN,
        })
        .collect();
    let source_frames: Vec<Option<u32>> = frames
        .iter()
        .map(|f| match spec.sampling {
            SamplingSpec::Fps(_) => None,
            _ => f.source_index.map(|i| i as u32),
        })
        .collect();
    let mut record = telemetry::clip_telemetry(loaded, &frame_times, &source_frames);
    record.distance_sampling = plan;
    if !record.warnings.is_empty() {
        tracing::info!(%job, warnings = ?record.warnings, "clip telemetry: reported and ignored");
    }
    let bytes = serde_json::to_vec(&record).map_err(|e| TaskError::BadPayload(e.to_string()))?;
    blobs.put_sync(&BlobKey::job_file(job, telemetry::TELEMETRY_FILE), &bytes)?;
    Ok(())
}

/// The job's stored telemetry, when prepare found a usable one.
pub fn stored_telemetry(blobs: &Blobs, job: JobId) -> Option<telemetry::ClipTelemetry> {
    let bytes = blobs
        .read_sync(&BlobKey::job_file(job, telemetry::TELEMETRY_FILE))
        .ok()?;
    telemetry::ClipTelemetry::from_json(&bytes)
}

/// Keypoints taking part in a match, each listed once, and matches indexing into those lists.
/// Frame j's positions are where the estimator used them (`PairEstimate::points_b`: refined for
/// learned features), so the served matches are the ones the pose was fitted to.
fn match_record(a: &Features, b: &Features, estimate: &PairEstimate) -> MatchRecord {
    let mut record = MatchRecord {
        keypoints_i: Vec::new(),
        keypoints_j: Vec::new(),
        matches: Vec::with_capacity(estimate.matches.len()),
        inliers: estimate.inliers.clone(),
    };
    let (mut index_i, mut index_j) = (HashMap::new(), HashMap::new());
    let detected = |f: &Features, k: u32| {
        f.keypoints
            .get(k as usize)
            .map_or([f32::NAN; 2], |kp| [kp.x, kp.y])
    };
    let slot = |map: &mut HashMap<u32, u32>, list: &mut Vec<[f32; 2]>, k: u32, at: [f32; 2]| {
        *map.entry(k).or_insert_with(|| {
            list.push(at);
            (list.len() - 1) as u32
        })
    };
    for (n, m) in estimate.matches.iter().enumerate() {
        let at_b = estimate
            .points_b
            .get(n)
            .copied()
            .unwrap_or(detected(b, m.b));
        let ia = slot(&mut index_i, &mut record.keypoints_i, m.a, detected(a, m.a));
        let ib = slot(&mut index_j, &mut record.keypoints_j, m.b, at_b);
        record.matches.push([ia, ib]);
    }
    record
}

/// Estimates one batch of pairs from the features stored by prepare.
pub fn pairs(
    computes: &mut Computes,
    blobs: &Blobs,
    job: JobId,
    batch: &PairBatch,
    stop: &StopFlags<'_>,
) -> Result<Completion, TaskError> {
    let compute = computes.get(batch.pipeline)?;
    let mut cache: BTreeMap<u32, Features> = BTreeMap::new();
    let mut timings = StageTimings::default();
    let mut results = Vec::with_capacity(batch.pairs.len());
    let telemetry = stored_telemetry(blobs, job);
    for pair in &batch.pairs {
        stop.check()?;
        for frame in [pair.i, pair.j] {
            if let std::collections::btree_map::Entry::Vacant(slot) = cache.entry(frame) {
                let bytes = blobs.read_sync(&BlobKey::features(job, frame))?;
                let features = Features::from_bytes(&bytes).map_err(|source| TaskError::Frame {
                    frame: frame as usize,
                    source,
                })?;
                slot.insert(features);
            }
        }
        let (a, b) = (&cache[&pair.i], &cache[&pair.j]);
        let frames = telemetry.as_ref().map_or(&[][..], |t| &t.frames[..]);
        let tel = telemetry_prior::pair_prior(frames, pair.i, pair.j);
        let (estimate, prior_source) = compute.estimate_pair_with_telemetry(
            a,
            b,
            &batch.intrinsics,
            &batch.intrinsics,
            tel.as_ref().map(|p| &p.pose),
        );
        timings.merge(&estimate.timings);
        let record = PairRecord {
            pose: estimate
                .pose
                .as_ref()
                .map(|p| PoseRecord::from_pose(&p.with_unit_translation())),
            prior: estimate.prior.as_ref().map(PoseRecord::from_pose),
            confidence: estimate.confidence,
            num_inliers: estimate.num_inliers as u32,
            num_matches: estimate.matches.len() as u32,
            failure: estimate.failure.clone(),
            timings: estimate.timings.stages.clone(),
            prior_source: Some(prior_source.as_str().to_owned()),
            scale_m: telemetry_prior::gps_distance(frames, pair.i, pair.j),
            pipeline: Some(batch.pipeline),
            prior_fallback: estimate.prior_fallback.clone(),
        };
        let matches = match_record(a, b, &estimate);
        let json = |v: serde_json::Result<serde_json::Value>| {
            v.map_err(|e| TaskError::BadPayload(e.to_string()))
        };
        results.push(PairResult {
            job_id: job,
            pair_index: pair.index,
            frame_i: pair.i,
            frame_j: pair.j,
            result: json(serde_json::to_value(&record))?,
            matches: Some(json(serde_json::to_value(&matches))?),
        });
        crate::failpoint::point("pairs:pair");
    }
    Ok(Completion {
        pair_results: results,
        task_timings: Some(timings_json(&timings)),
        ..Completion::default()
    })
}

/// Chains camera poses from frame 0 through successful pairs: each frame is reached from the
/// closest already-reached earlier frame. Returns world-to-camera `T_k_0` per reached frame.
pub fn chain_trajectory(
    frame_count: u32,
    pairs: &[(PlannedPair, RelativePose)],
) -> BTreeMap<u32, RelativePose> {
    let mut reached = BTreeMap::new();
    if frame_count == 0 {
        return reached;
    }
    reached.insert(0, RelativePose::identity());
    // Forward form (earlier → later frame) of each pair: T_later_earlier.
    let mut into: BTreeMap<u32, Vec<(u32, RelativePose)>> = BTreeMap::new();
    for (p, pose) in pairs {
        let (from, to, t) = if p.i < p.j {
            (p.i, p.j, *pose)
        } else {
            (p.j, p.i, pose.inverse())
        };
        into.entry(to)
            .or_default()
            .push((from, t.with_unit_translation()));
    }
    for (to, mut sources) in into {
        sources.sort_by_key(|(from, _)| std::cmp::Reverse(*from));
        if let Some((from, t_to_from)) = sources.iter().find(|(from, _)| reached.contains_key(from))
        {
            let t_from_0 = reached[from];
            reached.insert(to, t_to_from.compose(&t_from_0));
        }
    }
    reached
}

fn trajectory_points(chain: &BTreeMap<u32, RelativePose>) -> Vec<TrajectoryPoint> {
    chain
        .iter()
        .map(|(&frame, t_k_0)| {
            let t_w_k = t_k_0.inverse();
            let p = t_w_k.translation;
            TrajectoryPoint {
                frame,
                rotation_wxyz: t_w_k.quaternion_wxyz(),
                position: [p.x, p.y, p.z],
            }
        })
        .collect()
}

/// Everything finalize reads from the store, gathered by the async side.
pub struct FinalizeInput {
    pub clip: Clip,
    pub results: Vec<PairResult>,
    pub tasks: Vec<Task>,
}

/// Trajectory, metrics (when ground truth came with the clip) and the job's summed timings.
pub fn finalize(blobs: &Blobs, input: &FinalizeInput) -> Result<Completion, TaskError> {
    let spec = clip_spec(&input.clip)?;
    let mut ok_pairs = Vec::new();
    let mut records = Vec::with_capacity(input.results.len());
    for row in &input.results {
        let record: PairRecord = serde_json::from_value(row.result.clone())
            .map_err(|e| TaskError::BadPayload(format!("pair {}: {e}", row.pair_index)))?;
        let planned = PlannedPair {
            index: row.pair_index,
            i: row.frame_i,
            j: row.frame_j,
        };
        if let Some(pose) = &record.pose {
            ok_pairs.push((planned, pose.to_pose()));
        }
        records.push((planned, record));
    }
    let frame_count = input.clip.frame_count.unwrap_or(0);
    let trajectory = trajectory_points(&chain_trajectory(frame_count, &ok_pairs));
    let metrics = if spec.ground_truth {
        let gt = ground_truth(blobs, &input.clip)?;
        let kept = match (spec.sampling, input.results.first()) {
            (SamplingSpec::EveryM(_), Some(row)) => kept_source_frames(blobs, row.job_id),
            _ => Vec::new(),
        };
        Some(metrics(&spec, &gt, &records, &kept)?)
    } else {
        None
    };
    let mut job_timings: BTreeMap<String, f64> = BTreeMap::new();
    for t in input.tasks.iter().filter_map(|t| t.timings.as_ref()) {
        if let Some(map) = t.as_object() {
            for (stage, ms) in map {
                *job_timings.entry(stage.clone()).or_insert(0.0) += ms.as_f64().unwrap_or(0.0);
            }
        }
    }
    let json = |v: serde_json::Result<serde_json::Value>| {
        v.map_err(|e| TaskError::BadPayload(e.to_string()))
    };
    Ok(Completion {
        trajectory: Some(json(serde_json::to_value(&trajectory))?),
        metrics: metrics
            .map(|m| json(serde_json::to_value(&m)))
            .transpose()?,
        job_timings: Some(json(serde_json::to_value(&job_timings))?),
        ..Completion::default()
    })
}

/// Per-pair errors against ground truth and their AUC; failed pairs count as infinite error.
/// `kept`: the source frames distance sampling kept (see [`SamplingSpec::source_index`]).
pub fn metrics(
    spec: &ClipSpec,
    gt_w_from_k: &[RelativePose],
    records: &[(PlannedPair, PairRecord)],
    kept: &[u32],
) -> Result<MetricsRecord, TaskError> {
    let mut per_pair = Vec::with_capacity(records.len());
    let mut errors = Vec::with_capacity(records.len());
    for (p, record) in records {
        let source = |k: u32| {
            spec.sampling
                .source_index(k as usize, kept)
                .and_then(|s| gt_w_from_k.get(s))
                .ok_or_else(|| {
                    TaskError::GroundTruth(format!("no ground-truth pose for frame {k}"))
                })
        };
        let (t_w_i, t_w_j) = (source(p.i)?, source(p.j)?);
        let gt_j_i = t_w_j.inverse().compose(t_w_i);
        let err = record
            .pose
            .as_ref()
            .map(|pose| pose.to_pose().error_against(&gt_j_i));
        errors.push(err.map_or(f64::INFINITY, |e| e.max_deg()));
        per_pair.push(PairMetric {
            index: p.index,
            frames: [p.i, p.j],
            rotation_deg: err.map(|e| e.rotation_deg),
            translation_deg: err.map(|e| e.translation_deg),
            error_deg: err.map(|e| e.max_deg()),
        });
    }
    let auc = pose_auc(&errors, &AUC_THRESHOLDS_DEG);
    Ok(MetricsRecord {
        auc5: auc[0],
        auc10: auc[1],
        auc20: auc[2],
        pairs: records.len() as u32,
        failures: records.iter().filter(|(_, r)| r.pose.is_none()).count() as u32,
        per_pair,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    fn step(yaw: f64) -> RelativePose {
        RelativePose::new(
            Rotation3::from_euler_angles(0.0, yaw, 0.0),
            Vector3::new(0.0, 0.0, -1.0),
        )
    }

    #[test]
    fn trajectory_chains_consecutive_pairs_and_skips_unreachable_frames() {
        let p = |index, i, j| PlannedPair { index, i, j };
        let pairs = vec![
            (p(0, 0, 1), step(0.1)),
            (p(1, 1, 2), step(0.1)),
            (p(2, 3, 4), step(0.0)),
        ];
        let chain = chain_trajectory(5, &pairs);
        assert_eq!(chain.keys().copied().collect::<Vec<_>>(), vec![0, 1, 2]);
        let expected = step(0.1).compose(&step(0.1));
        // Exact to rounding, but acos near 1 resolves only ~1e-6 degrees (as in geometry's tests).
        assert!(chain[&2].error_against(&expected).max_deg() < 1e-5);
    }

    #[test]
    fn trajectory_uses_reversed_pairs_through_their_inverse() {
        let pairs = vec![(
            PlannedPair {
                index: 0,
                i: 1,
                j: 0,
            },
            step(0.2).inverse(),
        )];
        let chain = chain_trajectory(2, &pairs);
        assert!(chain[&1].error_against(&step(0.2)).max_deg() < 1e-5);
    }
}
