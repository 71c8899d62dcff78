//! Pair lists with ground truth. Two formats are read into one [`PairRecord`]:
//! - the shared `pairs_gap5-13.txt`: `name0 name1 gap` + 12 numbers of `T_1_0` (row-major 3x4,
//!   x1 = R x0 + t) + optional GT rotation angle (deg) and translation length (m);
//! - SuperGlue's pairs-with-GT: `name0 name1 rot0 rot1` + 9 numbers K0 + 9 numbers K1 + 16 numbers
//!   `T_0to1` (row-major 4x4). Its EXIF rotations must be 0 here (rotated frames are not supported).

use std::path::Path;

use super::poses::checked_pose;
use super::{content_lines, parse_numbers, read_text, DatasetError};
use crate::geometry::{Intrinsics, RelativePose};

/// Default pair file name inside a sequence folder.
pub const DEFAULT_PAIRS_FILE: &str = "pairs_gap5-13.txt";

/// One evaluation pair: frame names (relative to `images/`), ground truth `T_b_a`, and the
/// per-pair intrinsics when the file carries them (SuperGlue format).
#[derive(Debug, Clone, PartialEq)]
pub struct PairRecord {
    pub name_a: String,
    pub name_b: String,
    pub gap: Option<u32>,
    pub b_from_a: RelativePose,
    pub intrinsics: Option<(Intrinsics, Intrinsics)>,
}

/// Reads either format, told apart by field count (15/17 shared, 38 SuperGlue).
pub fn read_pairs(path: &Path) -> Result<Vec<PairRecord>, DatasetError> {
    let text = read_text(path)?;
    let file = path.display().to_string();
    let superglue = content_lines(&text)
        .next()
        .is_some_and(|(_, l)| l.split_whitespace().count() == SUPERGLUE_FIELDS);
    if superglue {
        parse_superglue_pairs(&text, &file)
    } else {
        parse_pairs(&text, &file)
    }
}

const SUPERGLUE_FIELDS: usize = 4 + 9 + 9 + 16;

/// The shared `pairs_gap5-13.txt` format.
pub fn parse_pairs(text: &str, file: &str) -> Result<Vec<PairRecord>, DatasetError> {
    let mut out = Vec::new();
    for (line_no, line) in content_lines(text) {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 15 && fields.len() != 17 {
            return Err(DatasetError::Malformed {
                file: file.to_string(),
                line: line_no,
                message: format!(
                    "{} fields, expected `name0 name1 gap` + 12 numbers of T_1_0 (+ rot_deg trans_m)",
                    fields.len()
                ),
            });
        }
        let gap = fields[2]
            .parse::<u32>()
            .map_err(|_| DatasetError::Malformed {
                file: file.to_string(),
                line: line_no,
                message: format!("gap is `{}`, expected a non-negative integer", fields[2]),
            })?;
        let v: [f64; 12] = parse_numbers(file, line_no, &fields[3..15], "T_1_0")?
            .try_into()
            .expect("12 fields checked above");
        out.push(PairRecord {
            name_a: fields[0].to_string(),
            name_b: fields[1].to_string(),
            gap: Some(gap),
            b_from_a: checked_pose(&v, file, line_no)?,
            intrinsics: None,
        });
    }
    non_empty(out, file)
}

/// SuperGlue's pairs-with-ground-truth format.
pub fn parse_superglue_pairs(text: &str, file: &str) -> Result<Vec<PairRecord>, DatasetError> {
    let mut out = Vec::new();
    for (line_no, line) in content_lines(text) {
        let fields: Vec<&str> = line.split_whitespace().collect();
        let malformed = |message: String| DatasetError::Malformed {
            file: file.to_string(),
            line: line_no,
            message,
        };
        if fields.len() != SUPERGLUE_FIELDS {
            return Err(malformed(format!(
                "{} fields, expected 38: name0 name1 rot0 rot1 K0(9) K1(9) T_0to1(16)",
                fields.len()
            )));
        }
        let v = parse_numbers(file, line_no, &fields[2..], "SuperGlue pair")?;
        if v[0] != 0.0 || v[1] != 0.0 {
            return Err(malformed(
                "EXIF rotations rot0/rot1 must be 0 (rotated frames unsupported)".into(),
            ));
        }
        let k = |o: usize| -> Result<Intrinsics, DatasetError> {
            let m = &v[o..o + 9];
            let zeros_ok = m[1] == 0.0 && m[3] == 0.0 && m[6] == 0.0 && m[7] == 0.0 && m[8] == 1.0;
            let k = Intrinsics::new(m[0], m[4], m[2], m[5]);
            if !zeros_ok || !k.is_valid() {
                return Err(malformed(
                    "K must be a pinhole matrix [fx 0 cx; 0 fy cy; 0 0 1]".into(),
                ));
            }
            Ok(k)
        };
        let (k0, k1) = (k(2)?, k(11)?);
        let t = &v[20..36];
        if t[12..16] != [0.0, 0.0, 0.0, 1.0] {
            return Err(malformed("T_0to1 must end with the row 0 0 0 1".into()));
        }
        let rt: [f64; 12] = t[..12].try_into().expect("slice of 12");
        out.push(PairRecord {
            name_a: fields[0].to_string(),
            name_b: fields[1].to_string(),
            gap: None,
            b_from_a: checked_pose(&rt, file, line_no)?,
            intrinsics: Some((k0, k1)),
        });
    }
    non_empty(out, file)
}

fn non_empty(pairs: Vec<PairRecord>, file: &str) -> Result<Vec<PairRecord>, DatasetError> {
    if pairs.is_empty() {
        return Err(DatasetError::Invalid {
            file: file.to_string(),
            message: "no pairs".into(),
        });
    }
    Ok(pairs)
}

/// One line of the shared pairs format (with the GT angle and length columns).
pub fn format_pair_line(name_a: &str, name_b: &str, gap: u32, b_from_a: &RelativePose) -> String {
    let numbers: Vec<String> = b_from_a
        .to_row_major_3x4()
        .iter()
        .map(|v| format!("{v:.9e}"))
        .collect();
    format!(
        "{name_a} {name_b} {gap} {} {:.4} {:.4}\n",
        numbers.join(" "),
        b_from_a.rotation.angle().to_degrees(),
        b_from_a.translation.norm()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHARED: &str = "000000.png 000005.png 5 9.999877e-01 -3.579037e-03 3.414419e-03 4.884621e-02 3.576817e-03 9.999934e-01 6.564089e-04 1.365789e-01 -3.416746e-03 -6.441880e-04 9.999939e-01 -5.962575e+00 0.2864 5.9643\n";

    #[test]
    fn parses_the_shared_format_and_round_trips() {
        let p = parse_pairs(SHARED, "pairs.txt").unwrap();
        assert_eq!(p.len(), 1);
        assert_eq!((p[0].name_a.as_str(), p[0].gap), ("000000.png", Some(5)));
        assert!((p[0].b_from_a.translation.z + 5.962575).abs() < 1e-9);
        let line = format_pair_line("a.png", "b.png", 5, &p[0].b_from_a);
        let q = parse_pairs(&line, "x").unwrap();
        assert!(q[0].b_from_a.error_against(&p[0].b_from_a).max_deg() < 1e-5);
    }

    #[test]
    fn parses_superglue_lines() {
        let line = "a.jpg b.jpg 0 0 1000 0 640 0 1000 480 0 0 1 1100 0 640 0 1100 480 0 0 1 \
                    1 0 0 0.5 0 1 0 0 0 0 1 1 0 0 0 1\n";
        let p = parse_superglue_pairs(line, "sg.txt").unwrap();
        let (k0, k1) = p[0].intrinsics.unwrap();
        assert_eq!((k0.fx, k1.fx, k0.cy), (1000.0, 1100.0, 480.0));
        assert_eq!(
            p[0].b_from_a.translation,
            nalgebra::Vector3::new(0.5, 0.0, 1.0)
        );
    }

    #[test]
    fn malformed_pairs_are_named() {
        let e = parse_pairs("a b 5 1 2 3\n", "p.txt")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("p.txt:1") && e.contains("expected `name0 name1 gap`"),
            "{e}"
        );
        let bad_gap = SHARED.replacen(" 5 ", " -5 ", 1);
        assert!(parse_pairs(&bad_gap, "p")
            .unwrap_err()
            .to_string()
            .contains("gap"));
        let e = parse_superglue_pairs(
            "a b 90 0 1 0 0 0 1 0 0 0 1 1 0 0 0 1 0 0 0 1 1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
            "sg",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("EXIF"), "{e}");
    }

    #[test]
    fn reads_the_shared_kitti_pairs_when_present() {
        let Some(dir) = crate::dataset::shared_data_dir() else {
            eprintln!("skipping: ../shared/data not found (set DASHPOSE_DATA)");
            return;
        };
        let p = read_pairs(&dir.join("kitti_odom_06_f000-050").join(DEFAULT_PAIRS_FILE)).unwrap();
        assert_eq!(p.len(), 378);
        let sg = read_pairs(&dir.join("scannet_sample_pairs_superglue/pairs_with_gt.txt")).unwrap();
        assert_eq!(sg.len(), 15);
    }
}
