//! Writes seeded synthetic street problems (`dashpose::geometry::synthetic`) as correspondence
//! files for `dashpose relpose` and the PoseLib comparison (`bench/poselib_compare.py`).
//!
//! usage: write_synthetic_matches OUT_DIR NUM_PROBLEMS NUM_POINTS OUTLIER_RATIO SEED_BASE
//! writes OUT_DIR/NNNN.txt (`x0 y0 x1 y1` per line) and OUT_DIR/problems.json with, per problem,
//! the file name, intrinsics `[fx, fy, cx, cy]`, ground truth `R` (row-major) and unit `t`.

use std::io::Write;

use anyhow::{bail, Context};
use dashpose::geometry::synthetic::{street_scene, SceneOptions};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 6 {
        bail!(
            "usage: {} OUT_DIR NUM_PROBLEMS NUM_POINTS OUTLIER_RATIO SEED_BASE",
            args[0]
        );
    }
    let out = std::path::PathBuf::from(&args[1]);
    let count: u64 = args[2].parse().context("NUM_PROBLEMS")?;
    let num_points: usize = args[3].parse().context("NUM_POINTS")?;
    let outlier_ratio: f64 = args[4].parse().context("OUTLIER_RATIO")?;
    let seed_base: u64 = args[5].parse().context("SEED_BASE")?;
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let options = SceneOptions {
        num_points,
        outlier_ratio,
        ..Default::default()
    };
    let mut problems = Vec::new();
    for i in 0..count {
        let p = street_scene(seed_base + i, &options);
        let name = format!("{i:04}.txt");
        let mut f = std::io::BufWriter::new(std::fs::File::create(out.join(&name))?);
        for (a, b) in p.points_a.iter().zip(&p.points_b) {
            writeln!(f, "{:.6} {:.6} {:.6} {:.6}", a.x, a.y, b.x, b.y)?;
        }
        f.flush()?;
        let gt = p.pose_b_a.with_unit_translation();
        let r = gt.rotation.matrix();
        problems.push(serde_json::json!({
            "file": name,
            "K": [p.k.fx, p.k.fy, p.k.cx, p.k.cy],
            "R": (0..9).map(|k| r[(k / 3, k % 3)]).collect::<Vec<f64>>(),
            "t": [gt.translation.x, gt.translation.y, gt.translation.z],
            "num_inliers": p.is_inlier.iter().filter(|x| **x).count(),
        }));
    }
    std::fs::write(
        out.join("problems.json"),
        serde_json::to_string_pretty(&problems)?,
    )?;
    Ok(())
}
