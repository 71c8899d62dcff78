//! The `metadata` part of `POST /clips`: its JSON shape (documented in the OpenAPI schema) and its
//! validation into a [`ClipSpec`]. Every rejection names the field (`metadata.intrinsics.fx`) and
//! what is allowed, so a fleet client can fix its request without reading the server log.

use serde::Deserialize;
use utoipa::ToSchema;

use super::error::ApiError;
use super::time::millis_from_rfc3339;
use crate::domain::spec::{
    CameraSpec, ClipSource, ClipSpec, Estimator, FeatureStage, PairPlan, PipelineChoice,
    SamplingSpec,
};
use crate::domain::UnixMillis;
use crate::geometry::Intrinsics;

/// Largest frame gap of a pair policy: beyond this frames share nothing.
pub const MAX_GAP: u32 = 1000;
/// Most explicit pairs one clip may list.
pub const MAX_EXPLICIT_PAIRS: usize = 100_000;
/// Longest accepted vehicle id.
pub const MAX_VEHICLE_ID_LEN: usize = 128;
/// Highest resampling rate, frames per second.
pub const MAX_FPS: f64 = 240.0;
/// Widest distance step, metres (beyond it consecutive dashcam frames share nothing).
pub const MAX_EVERY_M: f64 = 1000.0;
/// Largest `telemetry_offset_s` either way, seconds (a day: side logs are per trip).
pub const MAX_TELEMETRY_OFFSET_S: f64 = 86_400.0;

/// Camera intrinsics in pixels: either `fx, fy, cx, cy`, or `hfov_deg` alone (focal length from
/// the frame width, principal point at the frame centre).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct IntrinsicsInput {
    pub fx: Option<f64>,
    pub fy: Option<f64>,
    pub cx: Option<f64>,
    pub cy: Option<f64>,
    /// Horizontal field of view, degrees, in (0, 180).
    pub hfov_deg: Option<f64>,
}

/// Frame sampling: `fps` (videos only), `every_nth`, or `every_m` (videos with GPS only: a
/// frame every so many metres travelled, stationary stretches skipped and listed in
/// `/jobs/{id}/telemetry`); omitted, every frame is used.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SamplingInput {
    pub fps: Option<f64>,
    pub every_nth: Option<u32>,
    /// Metres of GPS distance between kept frames, in (0, 1000].
    pub every_m: Option<f64>,
}

/// Pairs by frame gaps: every `stride`-th frame `i` is paired with `i + g` for `g` in
/// `min_gap..=max_gap` (indices of sampled frames).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PairPolicyInput {
    pub min_gap: Option<u32>,
    pub max_gap: Option<u32>,
    pub stride: Option<u32>,
}

/// A pair policy object, or an explicit list `[[i, j], …]` of sampled-frame indices.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(untagged)]
pub enum PairsInput {
    Policy(PairPolicyInput),
    Explicit(Vec<[u32; 2]>),
}

/// The `metadata` part of a clip upload (JSON).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ClipMetadata {
    /// Required unless `device_id` names a device with a camera profile
    /// (`PUT /devices/{id}/camera`); given, it wins over the profile.
    pub intrinsics: Option<IntrinsicsInput>,
    pub sampling: Option<SamplingInput>,
    /// Default: consecutive frames (`{min_gap: 1, max_gap: 1, stride: 1}`).
    pub pairs: Option<PairsInput>,
    pub vehicle_id: Option<String>,
    /// The recording unit (dashcam); its camera profile supplies the intrinsics when the
    /// upload gives none.
    pub device_id: Option<String>,
    /// RFC 3339, e.g. `2026-12-13T10:00:00Z`.
    pub captured_at: Option<String>,
    /// Feature stage of the job: `sift` or `learned`. Omitted: `sift`.
    #[schema(example = "sift")]
    pub features: Option<String>,
    /// Matcher and estimator of the job: `guided` (mutual nearest neighbours + ratio test on 4000
    /// keypoints, re-matched in the motion prior's epipolar band, LO-RANSAC) or `full` (the
    /// paper's: learned matcher with the prior's epipolar encoding + learned hypothesis scorer, on
    /// 1024 keypoints; needs `features: sift`). Omitted: `full`, or `guided` with
    /// `features: learned`.
    #[schema(example = "guided")]
    pub estimator: Option<String>,
    /// Clip time, seconds, of the first fix of the `telemetry` side file (negative: the log
    /// started before the video). Omitted: from the video's creation time when that overlaps
    /// the log, else 0.
    pub telemetry_offset_s: Option<f64>,
}

/// A validated metadata part.
#[derive(Debug, Clone)]
pub struct ValidMetadata {
    pub spec: ClipSpec,
    pub vehicle_id: Option<String>,
    pub captured_at: Option<UnixMillis>,
}

fn positive(field: &str, v: Option<f64>) -> Result<f64, ApiError> {
    match v {
        None => Err(ApiError::missing(field, "a positive number of pixels")),
        Some(v) if v.is_finite() && v > 0.0 => Ok(v),
        Some(v) => Err(ApiError::invalid(
            field,
            format!("must be a positive number of pixels (got {v})"),
        )),
    }
}

fn finite(field: &str, v: Option<f64>) -> Result<f64, ApiError> {
    match v {
        None => Err(ApiError::missing(field, "a number of pixels")),
        Some(v) if v.is_finite() => Ok(v),
        Some(v) => Err(ApiError::invalid(
            field,
            format!("must be finite (got {v})"),
        )),
    }
}

/// Where the intrinsics of an upload may come from besides the metadata itself.
#[derive(Debug, Clone, Copy)]
pub enum CameraFallback<'a> {
    /// No device named.
    None,
    /// A device was named; its profile, if it has one.
    Device(&'a str, Option<CameraSpec>),
}

fn camera_from_upload(
    k: Option<IntrinsicsInput>,
    fallback: CameraFallback<'_>,
) -> Result<CameraSpec, ApiError> {
    let field = "metadata.intrinsics";
    match (k, fallback) {
        (Some(k), _) => camera_from_input(k, field),
        (None, CameraFallback::Device(_, Some(profile))) => Ok(profile),
        (None, CameraFallback::Device(device, None)) => Err(ApiError::missing(
            field,
            format!(
                "device `{device}` has no camera profile (set one with PUT /devices/{device}/camera), \
                 so give {{fx, fy, cx, cy}} or {{hfov_deg}}"
            ),
        )),
        (None, CameraFallback::None) => Err(ApiError::missing(
            field,
            "give {fx, fy, cx, cy} or {hfov_deg}, or a metadata.device_id whose camera profile \
             is set (PUT /devices/{id}/camera)",
        )),
    }
}

/// Validates intrinsics given as `field` (`metadata.intrinsics`, `camera`).
pub fn camera_from_input(k: IntrinsicsInput, field: &str) -> Result<CameraSpec, ApiError> {
    let any_pinhole = k.fx.is_some() || k.fy.is_some() || k.cx.is_some() || k.cy.is_some();
    match (k.hfov_deg, any_pinhole) {
        (Some(_), true) => Err(ApiError::invalid(
            field,
            "give either {fx, fy, cx, cy} or {hfov_deg}, not both",
        )),
        (Some(h), false) if h.is_finite() && h > 0.0 && h < 180.0 => Ok(CameraSpec::HfovDeg(h)),
        (Some(h), false) => Err(ApiError::invalid(
            &format!("{field}.hfov_deg"),
            format!("must be in (0, 180) degrees (got {h})"),
        )),
        (None, _) => {
            let fx = positive(&format!("{field}.fx"), k.fx)?;
            let fy = positive(&format!("{field}.fy"), k.fy)?;
            let cx = finite(&format!("{field}.cx"), k.cx)?;
            let cy = finite(&format!("{field}.cy"), k.cy)?;
            Ok(CameraSpec::Pinhole(Intrinsics::new(fx, fy, cx, cy)))
        }
    }
}

fn sampling_from_input(s: Option<SamplingInput>) -> Result<SamplingSpec, ApiError> {
    let Some(s) = s else {
        return Ok(SamplingSpec::All);
    };
    if let Some(m) = s.every_m {
        if s.fps.is_some() || s.every_nth.is_some() {
            return Err(ApiError::invalid(
                "metadata.sampling",
                "give one of fps, every_nth and every_m",
            ));
        }
        if !(m.is_finite() && m > 0.0 && m <= MAX_EVERY_M) {
            return Err(ApiError::invalid(
                "metadata.sampling.every_m",
                format!("must be a distance in (0, {MAX_EVERY_M}] metres (got {m})"),
            ));
        }
        return Ok(SamplingSpec::EveryM(m));
    }
    match (s.fps, s.every_nth) {
        (Some(_), Some(_)) => Err(ApiError::invalid(
            "metadata.sampling",
            "give either fps or every_nth, not both",
        )),
        (Some(f), None) if f.is_finite() && f > 0.0 && f <= MAX_FPS => Ok(SamplingSpec::Fps(f)),
        (Some(f), None) => Err(ApiError::invalid(
            "metadata.sampling.fps",
            format!("must be in (0, {MAX_FPS}] (got {f})"),
        )),
        (None, Some(0)) => Err(ApiError::invalid(
            "metadata.sampling.every_nth",
            "must be at least 1",
        )),
        (None, Some(1)) | (None, None) => Ok(SamplingSpec::All),
        (None, Some(n)) => Ok(SamplingSpec::EveryNth(n)),
    }
}

fn pairs_from_input(p: Option<PairsInput>) -> Result<PairPlan, ApiError> {
    match p {
        None => Ok(PairPlan::CONSECUTIVE),
        Some(PairsInput::Policy(p)) => {
            let min_gap = p.min_gap.unwrap_or(1);
            let max_gap = p.max_gap.unwrap_or(min_gap);
            let stride = p.stride.unwrap_or(1);
            if min_gap == 0 {
                return Err(ApiError::invalid(
                    "metadata.pairs.min_gap",
                    "must be at least 1",
                ));
            }
            if max_gap < min_gap || max_gap > MAX_GAP {
                return Err(ApiError::invalid(
                    "metadata.pairs.max_gap",
                    format!("must be in min_gap..={MAX_GAP} (got {max_gap}, min_gap {min_gap})"),
                ));
            }
            if stride == 0 {
                return Err(ApiError::invalid(
                    "metadata.pairs.stride",
                    "must be at least 1",
                ));
            }
            Ok(PairPlan::Gaps {
                min_gap,
                max_gap,
                stride,
            })
        }
        Some(PairsInput::Explicit(pairs)) => {
            if pairs.is_empty() || pairs.len() > MAX_EXPLICIT_PAIRS {
                return Err(ApiError::invalid(
                    "metadata.pairs",
                    format!(
                        "must list 1..={MAX_EXPLICIT_PAIRS} pairs (got {})",
                        pairs.len()
                    ),
                ));
            }
            if let Some((k, p)) = pairs.iter().enumerate().find(|(_, p)| p[0] == p[1]) {
                return Err(ApiError::invalid(
                    &format!("metadata.pairs[{k}]"),
                    format!("pairs a frame with itself ({p:?})"),
                ));
            }
            Ok(PairPlan::Explicit(pairs))
        }
    }
}

/// The job's pipeline; omitted fields take [`PipelineChoice::SERVICE_DEFAULT`]'s, except that
/// learned features without an estimator get `guided`.
fn pipeline_from_input(
    features: Option<String>,
    estimator: Option<String>,
) -> Result<PipelineChoice, ApiError> {
    let default = PipelineChoice::SERVICE_DEFAULT;
    let features = match features {
        None => default.features,
        Some(f) => f
            .parse::<FeatureStage>()
            .map_err(|e| ApiError::invalid("metadata.features", e))?,
    };
    let estimator = match estimator {
        // `full` needs SIFT descriptors (below), so learned features default to `guided`.
        None if features == FeatureStage::Learned => Estimator::Guided,
        None => default.estimator,
        Some(e) => e
            .parse::<Estimator>()
            .map_err(|e| ApiError::invalid("metadata.estimator", e))?,
    };
    if (features, estimator) == (FeatureStage::Learned, Estimator::Full) {
        return Err(ApiError::invalid(
            "metadata.estimator",
            "`full` needs features `sift`: the learned matcher's weights were trained on SIFT \
             descriptors (use estimator `guided` with features `learned`)",
        ));
    }
    Ok(PipelineChoice {
        features,
        estimator,
    })
}

/// Parses and validates the metadata JSON for a clip uploaded as `source`, intrinsics required.
pub fn validate_metadata(bytes: &[u8], source: ClipSource) -> Result<ValidMetadata, ApiError> {
    validate_metadata_with(bytes, source, CameraFallback::None)
}

/// The `device_id` the metadata names, validated (`None` when absent or not JSON: the full
/// validation reports that).
pub fn device_of_metadata(bytes: &[u8]) -> Result<Option<String>, ApiError> {
    #[derive(Deserialize)]
    struct DeviceOnly {
        device_id: Option<serde_json::Value>,
    }
    let Ok(DeviceOnly { device_id }) = serde_json::from_slice::<DeviceOnly>(bytes) else {
        return Ok(None);
    };
    match device_id {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(serde_json::Value::String(d)) => valid_device_id("metadata.device_id", &d).map(Some),
        Some(_) => Err(ApiError::invalid("metadata.device_id", "must be a string")),
    }
}

/// A device id as it may appear in a path: 1..=[`MAX_VEHICLE_ID_LEN`] of `[A-Za-z0-9._:-]`.
pub fn valid_device_id(field: &str, id: &str) -> Result<String, ApiError> {
    let ok = !id.is_empty()
        && id.len() <= MAX_VEHICLE_ID_LEN
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | ':' | '-'));
    if ok {
        Ok(id.to_owned())
    } else {
        Err(ApiError::invalid(
            field,
            format!("must be 1..={MAX_VEHICLE_ID_LEN} characters of A-Z a-z 0-9 . _ : -"),
        ))
    }
}

/// [`validate_metadata`] with a device profile to fall back on for the intrinsics.
pub fn validate_metadata_with(
    bytes: &[u8],
    source: ClipSource,
    fallback: CameraFallback<'_>,
) -> Result<ValidMetadata, ApiError> {
    let de = &mut serde_json::Deserializer::from_slice(bytes);
    let raw: ClipMetadata = serde_path_to_error::deserialize(de).map_err(|err| {
        let path = err.path().to_string();
        let field = if path == "." {
            "metadata".to_string()
        } else {
            format!("metadata.{path}")
        };
        ApiError::invalid(&field, err.into_inner())
    })?;
    let camera = camera_from_upload(raw.intrinsics, fallback)?;
    let sampling = sampling_from_input(raw.sampling)?;
    if matches!(sampling, SamplingSpec::Fps(_)) && source != ClipSource::Video {
        return Err(ApiError::invalid(
            "metadata.sampling.fps",
            "only for a video part; frame archives have no clock (use every_nth)",
        ));
    }
    if matches!(sampling, SamplingSpec::EveryM(_)) && source != ClipSource::Video {
        return Err(ApiError::invalid(
            "metadata.sampling.every_m",
            "only for a video part: frame archives have no clock to align GPS to (use every_nth)",
        ));
    }
    let telemetry_offset_s = match raw.telemetry_offset_s {
        Some(o) if !(o.is_finite() && o.abs() <= MAX_TELEMETRY_OFFSET_S) => {
            return Err(ApiError::invalid(
                "metadata.telemetry_offset_s",
                format!("must be finite seconds within ±{MAX_TELEMETRY_OFFSET_S} (got {o})"),
            ))
        }
        o => o,
    };
    let pairs = pairs_from_input(raw.pairs)?;
    let vehicle_id = match raw.vehicle_id {
        Some(v)
            if v.is_empty() || v.len() > MAX_VEHICLE_ID_LEN || v.chars().any(char::is_control) =>
        {
            return Err(ApiError::invalid(
                "metadata.vehicle_id",
                format!("must be 1..={MAX_VEHICLE_ID_LEN} printable characters"),
            ))
        }
        v => v,
    };
    let captured_at = raw
        .captured_at
        .map(|s| millis_from_rfc3339(&s))
        .transpose()
        .map_err(|why| ApiError::invalid("metadata.captured_at", why))?;
    let pipeline = pipeline_from_input(raw.features, raw.estimator)?;
    Ok(ValidMetadata {
        spec: ClipSpec {
            camera,
            sampling,
            pairs,
            source,
            ground_truth: false,
            features: pipeline.features,
            estimator: pipeline.estimator,
            telemetry_offset_s,
        },
        vehicle_id,
        captured_at,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn message(json: &str) -> String {
        validate_metadata(json.as_bytes(), ClipSource::Zip)
            .unwrap_err()
            .message
    }

    #[test]
    fn valid_metadata_becomes_a_spec() {
        let m = validate_metadata(
            br#"{"intrinsics":{"hfov_deg":90},"sampling":{"every_nth":2},
                 "pairs":{"min_gap":1,"max_gap":3},"vehicle_id":"car-7",
                 "captured_at":"2026-12-13T10:00:00Z"}"#,
            ClipSource::Video,
        )
        .unwrap();
        assert_eq!(m.spec.camera, CameraSpec::HfovDeg(90.0));
        assert_eq!(m.spec.sampling, SamplingSpec::EveryNth(2));
        assert_eq!(
            m.spec.pairs,
            PairPlan::Gaps {
                min_gap: 1,
                max_gap: 3,
                stride: 1
            }
        );
        assert_eq!(m.vehicle_id.as_deref(), Some("car-7"));
    }

    #[test]
    fn rejections_name_the_field() {
        assert!(message("{}").starts_with("metadata.intrinsics: required"));
        let neg = r#"{"intrinsics":{"fx":-700,"fy":700,"cx":600,"cy":180}}"#;
        assert!(message(neg).starts_with("metadata.intrinsics.fx: must be a positive"));
        let typo = r#"{"intrinsics":{"fx":700,"fy":700,"cx":600,"cy":180},"sampling":{"fsp":3}}"#;
        assert!(
            message(typo).starts_with("metadata.sampling"),
            "{}",
            message(typo)
        );
        let fps = r#"{"intrinsics":{"hfov_deg":90},"sampling":{"fps":5}}"#;
        assert!(message(fps).starts_with("metadata.sampling.fps"));
        let self_pair = r#"{"intrinsics":{"hfov_deg":90},"pairs":[[0,1],[3,3]]}"#;
        assert!(message(self_pair).starts_with("metadata.pairs[1]"));
        assert!(message("not json").starts_with("metadata"));
    }

    #[test]
    fn pipeline_choice_is_validated_and_defaults_to_the_service_default() {
        let spec = |json: &str| {
            validate_metadata(json.as_bytes(), ClipSource::Zip)
                .unwrap()
                .spec
                .pipeline()
        };
        assert_eq!(
            spec(r#"{"intrinsics":{"hfov_deg":90}}"#),
            PipelineChoice::SERVICE_DEFAULT
        );
        assert_eq!(
            spec(r#"{"intrinsics":{"hfov_deg":90},"estimator":"full"}"#),
            PipelineChoice {
                features: FeatureStage::Sift,
                estimator: Estimator::Full
            }
        );
        let learned_guided = PipelineChoice {
            features: FeatureStage::Learned,
            estimator: Estimator::Guided,
        };
        assert_eq!(
            spec(r#"{"intrinsics":{"hfov_deg":90},"features":"learned","estimator":"guided"}"#),
            learned_guided
        );
        assert_eq!(
            spec(r#"{"intrinsics":{"hfov_deg":90},"features":"learned"}"#),
            learned_guided
        );
        assert_eq!(
            message(r#"{"intrinsics":{"hfov_deg":90},"estimator":"x"}"#),
            "metadata.estimator: unknown `x`; expected guided or full"
        );
        assert_eq!(
            message(r#"{"intrinsics":{"hfov_deg":90},"features":"orb"}"#),
            "metadata.features: unknown `orb`; expected sift or learned"
        );
        assert!(message(r#"{"intrinsics":{"hfov_deg":90},"features":3}"#)
            .starts_with("metadata.features"));
        let learned_full =
            r#"{"intrinsics":{"hfov_deg":90},"features":"learned","estimator":"full"}"#;
        assert!(
            message(learned_full).starts_with("metadata.estimator: `full` needs features `sift`")
        );
    }

    fn video_message(json: &str) -> String {
        validate_metadata(json.as_bytes(), ClipSource::Video)
            .unwrap_err()
            .message
    }

    #[test]
    fn distance_sampling_is_validated_per_field() {
        let ok = validate_metadata(
            br#"{"intrinsics":{"hfov_deg":90},"sampling":{"every_m":5.0},"telemetry_offset_s":-2.5}"#,
            ClipSource::Video,
        )
        .unwrap();
        assert_eq!(ok.spec.sampling, SamplingSpec::EveryM(5.0));
        assert_eq!(ok.spec.telemetry_offset_s, Some(-2.5));
        for bad in ["0", "-1", "1e9"] {
            let m = video_message(&format!(
                r#"{{"intrinsics":{{"hfov_deg":90}},"sampling":{{"every_m":{bad}}}}}"#
            ));
            assert!(m.starts_with("metadata.sampling.every_m: must be"), "{m}");
        }
        let both = r#"{"intrinsics":{"hfov_deg":90},"sampling":{"every_m":5,"every_nth":2}}"#;
        assert!(video_message(both).starts_with("metadata.sampling: give one of"));
        let archive = r#"{"intrinsics":{"hfov_deg":90},"sampling":{"every_m":5}}"#;
        assert!(message(archive).starts_with("metadata.sampling.every_m: only for a video"));
        let offset = r#"{"intrinsics":{"hfov_deg":90},"telemetry_offset_s":1e12}"#;
        assert!(video_message(offset).starts_with("metadata.telemetry_offset_s"));
    }
}
