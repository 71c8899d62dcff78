//! Readers and writers for the sequence folder formats of `../shared/data` (see its README):
//!
//! ```text
//! SEQ/images/NNNNNN.png   frames
//! SEQ/calib.txt           `fx fy cx cy width height`
//! SEQ/poses.txt           KITTI: 12 numbers per frame, row-major 3x4 camera-to-world [R|t]
//! SEQ/times.txt           one timestamp (s) per frame
//! SEQ/pairs_gap5-13.txt   `name0 name1 gap` + 12 numbers of T_1_0 (+ rot deg, trans m)
//! ```
//! plus SuperGlue's pairs-with-ground-truth format. Every reader reports malformed input with the
//! file, the 1-based line number and what was expected; writers emit what the readers accept.

mod calib;
mod pairs;
mod poses;

use std::path::{Path, PathBuf};

pub use calib::{format_calib, parse_calib, read_calib, Calibration};
pub use pairs::{
    format_pair_line, parse_pairs, parse_superglue_pairs, read_pairs, PairRecord,
    DEFAULT_PAIRS_FILE,
};
pub use poses::{format_poses, parse_poses, parse_times, read_poses, relative_pose_b_from_a};

/// A malformed or unreadable dataset file.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}:{line}: {message}")]
    Malformed {
        file: String,
        line: usize,
        message: String,
    },
    #[error("{file}: {message}")]
    Invalid { file: String, message: String },
}

pub(crate) fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Parses `expected` whitespace-separated finite numbers of one line, naming the line on error.
pub(crate) fn parse_numbers(
    file: &str,
    line_no: usize,
    fields: &[&str],
    what: &str,
) -> Result<Vec<f64>, DatasetError> {
    fields
        .iter()
        .enumerate()
        .map(|(i, f)| match f.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(DatasetError::Malformed {
                file: file.to_string(),
                line: line_no,
                message: format!("{what}: field {} is `{f}`, expected a finite number", i + 1),
            }),
        })
        .collect()
}

/// Non-empty, non-comment lines with their 1-based line numbers.
pub(crate) fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// The shared real data (`$DASHPOSE_DATA`, else `../shared/data` beside the crate), if present.
pub fn shared_data_dir() -> Option<PathBuf> {
    let dir = match std::env::var_os("DASHPOSE_DATA") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"),
    };
    dir.is_dir().then_some(dir)
}
