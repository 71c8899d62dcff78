//! `calib.txt`: one line `fx fy cx cy width height` (pinhole, pixels, rectified images).

use std::path::Path;

use super::{content_lines, parse_numbers, read_text, DatasetError};
use crate::geometry::Intrinsics;

/// Intrinsics plus the image size they belong to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub intrinsics: Intrinsics,
    pub width: u32,
    pub height: u32,
}

pub fn read_calib(path: &Path) -> Result<Calibration, DatasetError> {
    parse_calib(&read_text(path)?, &path.display().to_string())
}

pub fn parse_calib(text: &str, file: &str) -> Result<Calibration, DatasetError> {
    let (line_no, line) = content_lines(text)
        .next()
        .ok_or_else(|| DatasetError::Invalid {
            file: file.to_string(),
            message: "empty; expected one line `fx fy cx cy width height`".into(),
        })?;
    let fields: Vec<&str> = line.split_whitespace().collect();
    if fields.len() != 6 {
        return Err(DatasetError::Malformed {
            file: file.to_string(),
            line: line_no,
            message: format!(
                "{} fields, expected 6: `fx fy cx cy width height`",
                fields.len()
            ),
        });
    }
    let v = parse_numbers(file, line_no, &fields, "calib")?;
    let intrinsics = Intrinsics::new(v[0], v[1], v[2], v[3]);
    let bad_size = |x: f64| x < 1.0 || x.fract() != 0.0 || x > 65535.0;
    if !intrinsics.is_valid() || bad_size(v[4]) || bad_size(v[5]) {
        return Err(DatasetError::Malformed {
            file: file.to_string(),
            line: line_no,
            message: "focal lengths must be positive and width/height positive integers".into(),
        });
    }
    Ok(Calibration {
        intrinsics,
        width: v[4] as u32,
        height: v[5] as u32,
    })
}

pub fn format_calib(c: &Calibration) -> String {
    let k = &c.intrinsics;
    format!(
        "{} {} {} {} {} {}\n",
        k.fx, k.fy, k.cx, k.cy, c.width, c.height
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_kitti_line() {
        let c = parse_calib(
            "707.0912 707.0912 601.8873 183.1104 1226 370\n",
            "calib.txt",
        )
        .unwrap();
        assert_eq!((c.width, c.height), (1226, 370));
        assert_eq!(c.intrinsics.cx, 601.8873);
        assert_eq!(parse_calib(&format_calib(&c), "x").unwrap(), c);
    }

    #[test]
    fn errors_name_the_problem() {
        let e = parse_calib("707 707 600 180 1226\n", "calib.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("calib.txt:1") && e.contains("expected 6"), "{e}");
        let e = parse_calib("-7 707 600 180 1226 370", "c")
            .unwrap_err()
            .to_string();
        assert!(e.contains("positive"), "{e}");
        let e = parse_calib("7 x 600 180 1226 370", "c")
            .unwrap_err()
            .to_string();
        assert!(e.contains("field 2 is `x`"), "{e}");
        assert!(parse_calib("\n\n", "c").is_err());
    }
}
