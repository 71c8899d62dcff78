//! Loading frames as 8-bit grayscale, the only pixel format the feature stages take.

use std::path::Path;

use image::GrayImage;

use super::PipelineError;

/// Smallest frame the pipeline accepts: below this no extractor finds enough structure.
pub const MIN_FRAME_SIDE: u32 = 32;

/// Reads a PNG/JPEG file and converts it to 8-bit luma.
pub fn load_gray(path: &Path) -> Result<GrayImage, PipelineError> {
    let image = image::open(path).map_err(|source| PipelineError::ImageRead {
        path: path.display().to_string(),
        source,
    })?;
    let gray = image.into_luma8();
    check_frame_size(&gray, &path.display().to_string())?;
    Ok(gray)
}

/// Rejects frames too small to process; `name` says which frame in the error.
pub fn check_frame_size(image: &GrayImage, name: &str) -> Result<(), PipelineError> {
    let (width, height) = image.dimensions();
    if width < MIN_FRAME_SIDE || height < MIN_FRAME_SIDE {
        return Err(PipelineError::ImageTooSmall {
            path: name.to_string(),
            width,
            height,
            min: MIN_FRAME_SIDE,
        });
    }
    Ok(())
}
