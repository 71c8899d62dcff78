//! `dashpose relpose`: robust relative pose from a correspondence file.
//!
//! Contract (other tools and checks drive it): `--matches FILE` holds one correspondence per line,
//! `x0 y0 x1 y1` in pixels (blank lines and lines starting with `#` are skipped); `--json` prints
//! `{"R":[9 row-major],"t":[3],"inliers":n,"iterations":k,"ms":f}` with `x_b = R x_a + t` and unit
//! `t`; `ms` times the estimation only (not parsing or printing). Bad input exits with code 2 and
//! one `error: ...` line on stderr.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context};
use nalgebra::Point2;

use super::parse::parse_intrinsics;
use crate::geometry::{
    estimate_relative_pose, MinimalSample, RansacOptions, DEFAULT_MAX_ITERATIONS,
    DEFAULT_THRESHOLD_PX,
};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Correspondence file: one `x0 y0 x1 y1` (pixels) per line.
    #[arg(long)]
    matches: PathBuf,
    /// Intrinsics of view a (and of b unless --intrinsics-b): `fx,fy,cx,cy` in pixels.
    #[arg(long, allow_hyphen_values = true)]
    intrinsics: String,
    /// Intrinsics of view b: `fx,fy,cx,cy`.
    #[arg(long, allow_hyphen_values = true)]
    intrinsics_b: Option<String>,
    /// Inlier threshold on the Sampson distance (not squared), pixels.
    #[arg(long, default_value_t = DEFAULT_THRESHOLD_PX)]
    threshold: f64,
    /// Maximum number of RANSAC samples.
    #[arg(long, default_value_t = DEFAULT_MAX_ITERATIONS)]
    max_iters: usize,
    /// Minimum number of RANSAC samples before adaptive stopping.
    #[arg(long)]
    min_iters: Option<usize>,
    /// RANSAC success probability for adaptive stopping.
    #[arg(long)]
    confidence: Option<f64>,
    /// Seed of the sampler.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Minimal sample: 5 (five-point) or 6 (five-point + a sixth to choose, as in the paper).
    #[arg(long, default_value_t = 5)]
    sample: u8,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(args: Args) -> anyhow::Result<ExitCode> {
    let k_a =
        parse_intrinsics(&args.intrinsics).map_err(|e| anyhow::anyhow!("--intrinsics: {e}"))?;
    let k_b = match &args.intrinsics_b {
        Some(s) => parse_intrinsics(s).map_err(|e| anyhow::anyhow!("--intrinsics-b: {e}"))?,
        None => k_a,
    };
    let (points_a, points_b) = read_matches(&args.matches)?;
    let defaults = RansacOptions::default();
    let options = RansacOptions {
        threshold_px: args.threshold,
        max_iterations: args.max_iters,
        min_iterations: args.min_iters.unwrap_or(defaults.min_iterations),
        confidence: args.confidence.unwrap_or(defaults.confidence),
        seed: args.seed,
        sample: match args.sample {
            5 => MinimalSample::FivePoint,
            6 => MinimalSample::SixPoint,
            other => bail!("--sample must be 5 or 6, got {other}"),
        },
        ..defaults
    };
    let start = Instant::now();
    let report = estimate_relative_pose(&points_a, &points_b, &k_a, &k_b, &options)
        .with_context(|| format!("{}", args.matches.display()))?;
    let ms = start.elapsed().as_secs_f64() * 1e3;
    let r = report.pose.rotation.matrix();
    let t = report.pose.translation;
    let rotation: Vec<f64> = (0..9).map(|i| r[(i / 3, i % 3)]).collect();
    if args.json {
        let out = serde_json::json!({
            "R": rotation,
            "t": [t.x, t.y, t.z],
            "inliers": report.num_inliers,
            "iterations": report.iterations,
            "ms": ms,
        });
        println!("{out}");
    } else {
        println!("R = {rotation:?}");
        println!("t = [{}, {}, {}]", t.x, t.y, t.z);
        println!(
            "inliers {} / {}, iterations {}, {ms:.3} ms{}",
            report.num_inliers,
            points_a.len(),
            report.iterations,
            if report.low_parallax {
                " (low parallax: translation unreliable)"
            } else {
                ""
            }
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Pixel points of view a and view b, index-aligned.
type PointLists = (Vec<Point2<f64>>, Vec<Point2<f64>>);

/// Reads `x0 y0 x1 y1` lines; errors name the file, the line and what was expected.
fn read_matches(path: &Path) -> anyhow::Result<PointLists> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read matches file {}", path.display()))?;
    parse_matches(&text).with_context(|| format!("{}", path.display()))
}

fn parse_matches(text: &str) -> anyhow::Result<PointLists> {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() != 4 {
            bail!(
                "line {}: expected 4 numbers `x0 y0 x1 y1`, found {} fields",
                i + 1,
                fields.len()
            );
        }
        let mut v = [0.0f64; 4];
        for (k, (slot, text)) in v.iter_mut().zip(&fields).enumerate() {
            *slot = match text.parse::<f64>() {
                Ok(x) if x.is_finite() => x,
                _ => bail!(
                    "line {}: field {} `{text}` is not a finite number",
                    i + 1,
                    k + 1
                ),
            };
        }
        a.push(Point2::new(v[0], v[1]));
        b.push(Point2::new(v[2], v[3]));
    }
    Ok((a, b))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Intrinsics;

    #[test]
    fn parses_lines_and_skips_comments() {
        let (a, b) = parse_matches("# x0 y0 x1 y1\n1 2 3 4\n\n5.5 6 7 8e1\n").expect("valid");
        assert_eq!(a, vec![Point2::new(1.0, 2.0), Point2::new(5.5, 6.0)]);
        assert_eq!(b, vec![Point2::new(3.0, 4.0), Point2::new(7.0, 80.0)]);
    }

    #[test]
    fn malformed_lines_name_line_and_expectation() {
        let err = parse_matches("1 2 3 4\n1 2 3\n").unwrap_err().to_string();
        assert_eq!(
            err,
            "line 2: expected 4 numbers `x0 y0 x1 y1`, found 3 fields"
        );
        let err = parse_matches("1 2 x 4\n").unwrap_err().to_string();
        assert_eq!(err, "line 1: field 3 `x` is not a finite number");
        let err = parse_matches("1 2 NaN 4\n").unwrap_err().to_string();
        assert!(err.contains("line 1: field 3 `NaN`"), "{err}");
    }

    #[test]
    fn intrinsics_are_validated() {
        assert_eq!(
            parse_intrinsics("700, 701,600,180").expect("valid"),
            Intrinsics::new(700.0, 701.0, 600.0, 180.0)
        );
        assert!(parse_intrinsics("700,600,180").is_err());
        assert!(parse_intrinsics("0,700,600,180").is_err());
        assert!(parse_intrinsics("a,700,600,180").is_err());
    }
}
