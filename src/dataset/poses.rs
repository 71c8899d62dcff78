//! KITTI `poses.txt` (one row-major 3x4 camera-to-world `[R|t]` per line, `T_w_k`), `times.txt`,
//! and the relative pose of a pair derived from them: `T_b_a = inv(T_w_b) · T_w_a`.

use std::path::Path;

use super::{content_lines, parse_numbers, read_text, DatasetError};
use crate::geometry::RelativePose;

/// How far from orthonormal a pose file's rotation may be (files carry ~7 significant digits).
const ROTATION_ORTHONORMALITY_TOL: f64 = 1e-3;

/// Camera-to-world poses `T_w_k`, one per frame, from a KITTI `poses.txt`.
pub fn read_poses(path: &Path) -> Result<Vec<RelativePose>, DatasetError> {
    parse_poses(&read_text(path)?, &path.display().to_string())
}

///
/// Line k is frame k, so a blank line before the last pose would shift every later frame: it is an
/// error, not skipped (trailing blank lines are fine).
pub fn parse_poses(text: &str, file: &str) -> Result<Vec<RelativePose>, DatasetError> {
    let mut poses = Vec::new();
    for (i, line) in text.trim_end().lines().enumerate() {
        let (line_no, line) = (i + 1, line.trim());
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 12 {
            return Err(DatasetError::Malformed {
                file: file.to_string(),
                line: line_no,
                message: format!(
                    "{} fields, expected 12 (row-major 3x4 [R|t], camera-to-world)",
                    fields.len()
                ),
            });
        }
        let v: [f64; 12] = parse_numbers(file, line_no, &fields, "pose")?
            .try_into()
            .expect("12 fields checked above");
        poses.push(checked_pose(&v, file, line_no)?);
    }
    if poses.is_empty() {
        return Err(DatasetError::Invalid {
            file: file.to_string(),
            message: "no poses; expected one line of 12 numbers per frame".into(),
        });
    }
    Ok(poses)
}

/// Builds a pose from 12 numbers, rejecting a rotation block that is not a rotation.
pub(crate) fn checked_pose(
    v: &[f64; 12],
    file: &str,
    line: usize,
) -> Result<RelativePose, DatasetError> {
    let m = nalgebra::Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let off = (m.transpose() * m - nalgebra::Matrix3::identity()).norm();
    if off > ROTATION_ORTHONORMALITY_TOL || m.determinant() < 0.0 {
        return Err(DatasetError::Malformed {
            file: file.to_string(),
            line,
            message: format!("the 3x3 block is not a rotation (|RᵀR - I| = {off:.2e})"),
        });
    }
    Ok(RelativePose::from_row_major_3x4(v))
}

/// KITTI `poses.txt` text for camera-to-world poses.
pub fn format_poses(poses: &[RelativePose]) -> String {
    let mut out = String::with_capacity(poses.len() * 160);
    for p in poses {
        let line: Vec<String> = p
            .to_row_major_3x4()
            .iter()
            .map(|v| format!("{v:.9e}"))
            .collect();
        out.push_str(&line.join(" "));
        out.push('\n');
    }
    out
}

/// `times.txt`: one finite timestamp per line.
pub fn parse_times(text: &str, file: &str) -> Result<Vec<f64>, DatasetError> {
    content_lines(text)
        .map(|(line_no, line)| {
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.len() != 1 {
                return Err(DatasetError::Malformed {
                    file: file.to_string(),
                    line: line_no,
                    message: format!("{} fields, expected one timestamp", fields.len()),
                });
            }
            Ok(parse_numbers(file, line_no, &fields, "time")?[0])
        })
        .collect()
}

/// `T_b_a = inv(T_w_b) · T_w_a` from camera-to-world poses of frames a and b.
pub fn relative_pose_b_from_a(
    world_from_a: &RelativePose,
    world_from_b: &RelativePose,
) -> RelativePose {
    world_from_b.inverse().compose(world_from_a)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    const KITTI_LINES: &str = "1.000000e+00 1.197625e-11 1.704638e-10 0.000000e+00 1.197625e-11 1.000000e+00 3.562503e-10 -1.110223e-16 1.704638e-10 3.562503e-10 1.000000e+00 2.220446e-16
9.999995e-01 7.196824e-04 -6.870876e-04 -1.401751e-02 -7.197717e-04 9.999997e-01 -1.295633e-04 -2.820321e-02 6.869946e-04 1.300585e-04 9.999998e-01 1.198998e+00
";

    #[test]
    fn parses_kitti_lines_and_round_trips() {
        let poses = parse_poses(KITTI_LINES, "poses.txt").unwrap();
        assert_eq!(poses.len(), 2);
        assert!((poses[1].translation.z - 1.198998).abs() < 1e-12);
        let again = parse_poses(&format_poses(&poses), "x").unwrap();
        for (p, q) in poses.iter().zip(&again) {
            assert!((p.translation - q.translation).norm() < 1e-9);
            assert!(p.error_against(q).rotation_deg < 1e-5);
        }
    }

    #[test]
    fn relative_pose_maps_a_into_b() {
        // Camera b is 1 m ahead (z) of a, both looking along world z: x_b = x_a - (0,0,1).
        let a = RelativePose::identity();
        let b = RelativePose::new(Rotation3::identity(), Vector3::new(0.0, 0.0, 1.0));
        let t_b_a = relative_pose_b_from_a(&a, &b);
        assert!((t_b_a.translation - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
    }

    #[test]
    fn malformed_lines_are_named() {
        let e = parse_poses("1 0 0 0 0 1 0 0 0 0 1\n", "p.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.txt:1") && e.contains("expected 12"), "{e}");
        let e = parse_poses("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0", "p.txt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.txt:2") && e.contains("not a rotation"), "{e}");
        let e = parse_poses("1 0 0 0 0 1 0 0 0 0 1 nan", "p")
            .unwrap_err()
            .to_string();
        assert!(e.contains("field 12"), "{e}");
        assert!(parse_poses("", "p").is_err());
        let e =
            parse_poses("1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 0 0 0 1 0\n", "p").unwrap_err();
        assert!(
            e.to_string().contains("p:2") && e.to_string().contains("0 fields"),
            "{e}"
        );
        assert_eq!(
            parse_poses("1 0 0 0 0 1 0 0 0 0 1 0\n\n\n", "p")
                .unwrap()
                .len(),
            1
        );
        assert!(parse_times("0.1\n0.2 3\n", "t")
            .unwrap_err()
            .to_string()
            .contains("t:2"));
    }
}
