//! The feature stage's interface: keypoints with descriptors for one grayscale frame, produced by
//! any [`FeatureExtractor`] (SIFT in Rust, or the learned ONNX extractor), plus the compact binary
//! form in which workers store them as blobs between the prepare and pair tasks.

use image::GrayImage;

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
}

/// A feature extractor owned by one compute thread (it may hold an ONNX session or scratch
/// buffers, hence `&mut self`).
pub trait FeatureExtractor: Send {
    /// Stable name recorded with results (`sift`, `learned`).
    fn name(&self) -> &'static str;
    fn extract(&mut self, image: &GrayImage) -> Result<Features, PipelineError>;
}

/// Magic and version of the blob format: bump the version on any layout change.
const BLOB_MAGIC: &[u8; 8] = b"DPFEAT01";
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
        out
    }

    /// Parses [`Features::to_bytes`] output; any size or magic mismatch is an error, never a panic.
    pub fn from_bytes(bytes: &[u8]) -> Result<Features, PipelineError> {
        let corrupt = |why: &str| PipelineError::CorruptFeatures(why.to_string());
        if bytes.len() < 24 || &bytes[..8] != BLOB_MAGIC {
            return Err(corrupt("missing DPFEAT01 header"));
        }
        let word = |i: usize| u32::from_le_bytes(bytes[8 + 4 * i..12 + 4 * i].try_into().unwrap());
        let (width, height, count, dim) = (word(0), word(1), word(2) as usize, word(3) as usize);
        let floats = count
            .checked_mul(KEYPOINT_FLOATS + dim)
            .ok_or_else(|| corrupt("counts overflow"))?;
        if bytes.len() != 24 + 4 * floats {
            return Err(corrupt(&format!(
                "{} bytes for {count} keypoints of {dim}-D descriptors",
                bytes.len()
            )));
        }
        let mut values = bytes[24..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()));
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
        })
    }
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
        }
    }

    #[test]
    fn blob_round_trip() {
        let f = sample();
        assert_eq!(Features::from_bytes(&f.to_bytes()).unwrap(), f);
    }

    #[test]
    fn truncated_blob_is_an_error() {
        let bytes = sample().to_bytes();
        for cut in [0, 7, 23, bytes.len() - 1] {
            assert!(Features::from_bytes(&bytes[..cut]).is_err(), "cut at {cut}");
        }
    }
}
