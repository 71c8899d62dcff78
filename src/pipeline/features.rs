//! The feature stage's interface: keypoints with descriptors for one grayscale frame, produced by
//! any [`FeatureExtractor`] (SIFT in Rust, or the learned ONNX extractor), the frame's dense map
//! for the motion prior when the pipeline computes one, plus the compact binary form in which
//! workers store them as blobs between the prepare and pair tasks.

use image::GrayImage;

use super::learned::DenseMap;
use super::refine::KeypointPatches;
use super::PipelineError;

/// One keypoint in pixel coordinates of the frame it was detected in.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Keypoint {
    pub x: f32,
    pub y: f32,
    /// Detector response (higher is stronger); comparable only within one extractor.
    pub score: f32,
    /// Detection scale in pixels (SIFT sigma); 0 when the extractor has none.
    pub scale: f32,
    /// Orientation in radians; 0 when the extractor has none.
    pub angle: f32,
}

/// Keypoints of one frame and their descriptors, stored row-major (`descriptor_dim` floats each).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Features {
    pub width: u32,
    pub height: u32,
    pub keypoints: Vec<Keypoint>,
    pub descriptor_dim: usize,
    pub descriptors: Vec<f32>,
    /// Dense descriptor map at the regressor's input size (`prior::MotionPrior::map`).
    pub prior_map: Option<PriorMap>,
    /// One pixel patch per keypoint for match refinement (`refine.rs`); the learned extractor
    /// cuts them, SIFT (already sub-pixel accurate at 1 px) does not.
    pub patches: Option<KeypointPatches>,
}

/// An owned dense descriptor map, channel-major (`data[(c * rows + y) * cols + x]`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PriorMap {
    pub dim: usize,
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

impl PriorMap {
    pub fn view(&self) -> DenseMap<'_> {
        DenseMap {
            dim: self.dim,
            rows: self.rows,
            cols: self.cols,
            data: &self.data,
        }
    }
}

/// A feature extractor owned by one compute thread (it may hold an ONNX session or scratch
/// buffers, hence `&mut self`).
pub trait FeatureExtractor: Send {
    /// Stable name recorded with results (`sift`, `learned`).
    fn name(&self) -> &'static str;
    fn extract(&mut self, image: &GrayImage) -> Result<Features, PipelineError>;
}

/// Magic and version of the blob format: bump the version on any layout change. Version 2 adds
/// the optional prior map after the descriptors, version 3 the optional keypoint patches after
/// the map; version 1 (no map) and 2 (no patches) blobs still read.
const BLOB_MAGIC: &[u8; 8] = b"DPFEAT03";
const BLOB_MAGIC_V2: &[u8; 8] = b"DPFEAT02";
const BLOB_MAGIC_V1: &[u8; 8] = b"DPFEAT01";
const KEYPOINT_FLOATS: usize = 5;

impl Features {
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Descriptor of keypoint `i`.
    pub fn descriptor(&self, i: usize) -> &[f32] {
        &self.descriptors[i * self.descriptor_dim..(i + 1) * self.descriptor_dim]
    }

    /// Little-endian binary form: magic, width, height, count, dim, keypoints, descriptors.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(
            32 + 4 * (self.keypoints.len() * KEYPOINT_FLOATS + self.descriptors.len()),
        );
        out.extend_from_slice(BLOB_MAGIC);
        for v in [
            self.width,
            self.height,
            self.keypoints.len() as u32,
            self.descriptor_dim as u32,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for k in &self.keypoints {
            for v in [k.x, k.y, k.score, k.scale, k.angle] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        for v in &self.descriptors {
            out.extend_from_slice(&v.to_le_bytes());
        }
        // The map as f16: half the bytes of f32 (245 KB instead of 983 KB per frame at 1920 cells
        // of 128-D); unit vectors lose < 1e-3 per component.
        match &self.prior_map {
            None => out.extend_from_slice(&0u32.to_le_bytes()),
            Some(m) => {
                out.extend_from_slice(&1u32.to_le_bytes());
                for v in [m.dim, m.rows, m.cols] {
                    out.extend_from_slice(&(v as u32).to_le_bytes());
                }
                for v in &m.data {
                    out.extend_from_slice(&half::f16::from_f32(*v).to_le_bytes());
                }
            }
        }
        match &self.patches {
            None => out.extend_from_slice(&0u32.to_le_bytes()),
            Some(p) => {
                out.extend_from_slice(&1u32.to_le_bytes());
                out.extend_from_slice(&(p.side as u32).to_le_bytes());
                out.extend_from_slice(&p.data);
            }
        }
        out
    }

    /// Parses [`Features::to_bytes`] output; any size or magic mismatch is an error, never a panic.
    pub fn from_bytes(bytes: &[u8]) -> Result<Features, PipelineError> {
        let corrupt = |why: &str| PipelineError::CorruptFeatures(why.to_string());
        let version = match bytes.get(..8) {
            Some(m) if m == BLOB_MAGIC => 3,
            Some(m) if m == BLOB_MAGIC_V2 => 2,
            Some(m) if m == BLOB_MAGIC_V1 => 1,
            _ => return Err(corrupt("missing DPFEAT03 (or DPFEAT02, DPFEAT01) header")),
        };
        let mut header = &bytes[8..];
        let width = take_u32(&mut header, "header")? as u32;
        let height = take_u32(&mut header, "header")? as u32;
        let count = take_u32(&mut header, "header")?;
        let dim = take_u32(&mut header, "header")?;
        let floats = count
            .checked_mul(KEYPOINT_FLOATS + dim)
            .ok_or_else(|| corrupt("counts overflow"))?;
        let features_end = floats
            .checked_mul(4)
            .and_then(|n| n.checked_add(24))
            .filter(|&end| end <= bytes.len())
            .ok_or_else(|| {
                corrupt(&format!(
                    "{} bytes for {count} keypoints of {dim}-D descriptors",
                    bytes.len()
                ))
            })?;
        // Optional sections after the descriptors, each behind a u32 flag: the map (v2+), then
        // the patches (v3).
        let mut rest = &bytes[features_end..];
        let prior_map = match version >= 2 && read_flag(&mut rest)? {
            true => Some(read_prior_map(&mut rest)?),
            false => None,
        };
        let patches = match version >= 3 && read_flag(&mut rest)? {
            true => Some(read_patches(&mut rest, count)?),
            false => None,
        };
        if !rest.is_empty() {
            return Err(corrupt(&format!("{} trailing bytes", rest.len())));
        }
        let mut values = bytes[24..features_end]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
        let keypoints = (0..count)
            .map(|_| {
                let mut k = [0f32; KEYPOINT_FLOATS];
                k.iter_mut().for_each(|v| *v = values.next().unwrap_or(0.0));
                Keypoint {
                    x: k[0],
                    y: k[1],
                    score: k[2],
                    scale: k[3],
                    angle: k[4],
                }
            })
            .collect();
        let descriptors = values.collect();
        Ok(Features {
            width,
            height,
            keypoints,
            descriptor_dim: dim,
            descriptors,
            prior_map,
            patches,
        })
    }
}

/// The next `n` bytes of `rest`, which moves past them; an error names `what` needed them.
fn take<'a>(rest: &mut &'a [u8], n: usize, what: &str) -> Result<&'a [u8], PipelineError> {
    let available = rest.len();
    let (head, tail) = rest.split_at_checked(n).ok_or_else(|| {
        PipelineError::CorruptFeatures(format!("{what} needs {n} bytes, found {available}"))
    })?;
    *rest = tail;
    Ok(head)
}

/// The next little-endian u32 of `rest`, as a size.
fn take_u32(rest: &mut &[u8], what: &str) -> Result<usize, PipelineError> {
    let b = take(rest, 4, what)?;
    Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
}

/// A section's u32 presence flag (0 or 1); `rest` moves past it.
fn read_flag(rest: &mut &[u8]) -> Result<bool, PipelineError> {
    match take_u32(rest, "section flag")? {
        0 => Ok(false),
        1 => Ok(true),
        v => Err(PipelineError::CorruptFeatures(format!(
            "section flag {v} (expected 0 or 1)"
        ))),
    }
}

/// The map section: dim, rows, cols (u32) and `dim * rows * cols` f16; `rest` moves past it.
fn read_prior_map(rest: &mut &[u8]) -> Result<PriorMap, PipelineError> {
    let dim = take_u32(rest, "prior map header")?;
    let rows = take_u32(rest, "prior map header")?;
    let cols = take_u32(rest, "prior map header")?;
    let bytes = dim
        .checked_mul(rows)
        .and_then(|n| n.checked_mul(cols))
        .and_then(|n| n.checked_mul(2))
        .ok_or_else(|| PipelineError::CorruptFeatures("prior map sizes overflow".into()))?;
    let values = take(rest, bytes, &format!("prior map of {dim}x{rows}x{cols}"))?;
    let data = values
        .chunks_exact(2)
        .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
        .collect();
    Ok(PriorMap {
        dim,
        rows,
        cols,
        data,
    })
}

/// The patch section: side (u32) and `count * side²` bytes; `rest` moves past it.
fn read_patches(rest: &mut &[u8], count: usize) -> Result<KeypointPatches, PipelineError> {
    let side = take_u32(rest, "patch header")?;
    let bytes = side
        .checked_mul(side)
        .and_then(|n| n.checked_mul(count))
        .ok_or_else(|| PipelineError::CorruptFeatures("patch sizes overflow".into()))?;
    let data = take(rest, bytes, &format!("{count} patches of {side}x{side}"))?;
    Ok(KeypointPatches {
        side,
        data: data.to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Features {
        Features {
            width: 64,
            height: 32,
            keypoints: vec![
                Keypoint {
                    x: 1.5,
                    y: 2.5,
                    score: 0.9,
                    scale: 1.6,
                    angle: 0.3,
                },
                Keypoint {
                    x: 10.0,
                    y: 20.0,
                    score: 0.1,
                    scale: 3.2,
                    angle: -1.0,
                },
            ],
            descriptor_dim: 3,
            descriptors: vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6],
            prior_map: None,
            patches: None,
        }
    }

    #[test]
    fn blob_round_trip() {
        let f = sample();
        assert_eq!(Features::from_bytes(&f.to_bytes()).unwrap(), f);
    }

    fn with_map() -> Features {
        Features {
            prior_map: Some(PriorMap {
                dim: 2,
                rows: 1,
                cols: 3,
                // Exactly representable in f16, so the round trip is exact.
                data: vec![0.5, -0.25, 1.0, 0.0, -1.0, 0.125],
            }),
            ..sample()
        }
    }

    #[test]
    fn blob_round_trip_with_prior_map() {
        let f = with_map();
        assert_eq!(Features::from_bytes(&f.to_bytes()).unwrap(), f);
    }

    fn with_patches() -> Features {
        Features {
            patches: Some(KeypointPatches {
                side: 3,
                data: (0..18).collect(),
            }),
            ..with_map()
        }
    }

    #[test]
    fn blob_round_trip_with_patches() {
        let f = with_patches();
        assert_eq!(Features::from_bytes(&f.to_bytes()).unwrap(), f);
    }

    #[test]
    fn version_1_and_2_blobs_still_read() {
        let f = sample();
        let mut bytes = f.to_bytes();
        bytes.truncate(bytes.len() - 8); // v1 had neither the map nor the patch section
        bytes[..8].copy_from_slice(BLOB_MAGIC_V1);
        assert_eq!(Features::from_bytes(&bytes).unwrap(), f);
        let f = with_map();
        let mut bytes = f.to_bytes();
        bytes.truncate(bytes.len() - 4); // v2 had no patch section
        bytes[..8].copy_from_slice(BLOB_MAGIC_V2);
        assert_eq!(Features::from_bytes(&bytes).unwrap(), f);
    }

    #[test]
    fn trailing_bytes_and_bad_section_flags_are_errors() {
        let mut bytes = with_patches().to_bytes();
        bytes.push(0);
        assert!(Features::from_bytes(&bytes).is_err());
        let mut bytes = sample().to_bytes();
        let n = bytes.len();
        bytes[n - 4] = 7; // the patch flag
        assert!(Features::from_bytes(&bytes).is_err());
    }

    #[test]
    fn truncated_blob_is_an_error() {
        for f in [sample(), with_map(), with_patches()] {
            let bytes = f.to_bytes();
            for cut in [0, 7, 23, 30, bytes.len() - 13, bytes.len() - 1] {
                assert!(Features::from_bytes(&bytes[..cut]).is_err(), "cut at {cut}");
            }
        }
    }
}
