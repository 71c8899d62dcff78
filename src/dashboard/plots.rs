//! The job page's SVG plots, as strings the templates embed: the top-down trajectory (x right,
//! z forward up, equal axis scales; one `circle.frame` per trajectory point, coloured by the
//! confidence of the pair that reached its frame), the cumulative pair-error curve whose area up
//! to 5/10/20° is the AUC, and the pair-error histogram. Every number in the output is formatted
//! here; no text from a client is ever written into an SVG.

use std::fmt::Write as _;

use crate::api::views::{PairPoseView, TrajectoryPointView};

/// Plot sizes, SVG user units (= CSS pixels at 100 %).
const TRAJ_W: f64 = 640.0;
const TRAJ_H: f64 = 420.0;
const CURVE_W: f64 = 420.0;
const CURVE_H: f64 = 210.0;
const MARGIN: f64 = 36.0;
/// Radius of a frame's dot, user units.
const DOT_R: f64 = 4.0;
/// Largest error the curve and the histogram show, degrees (AUC@20 is the widest AUC).
pub const MAX_ERROR_DEG: f64 = 20.0;
/// Histogram bin width, degrees.
const BIN_DEG: f64 = 1.0;
/// The AUC thresholds marked on the curve, degrees.
const AUC_THRESHOLDS_DEG: [f64; 3] = [5.0, 10.0, 20.0];
/// Colour of frame 0, which no pair reaches: it is the origin.
const ORIGIN_COLOUR: &str = "#555";

/// Red (0) through yellow to green (1); NaN or out-of-range values are clamped.
pub fn confidence_colour(confidence: f64) -> String {
    let c = if confidence.is_nan() {
        0.0
    } else {
        confidence.clamp(0.0, 1.0)
    };
    format!("hsl({:.0},75%,42%)", 120.0 * c)
}

/// The successful pair the trajectory chain used to reach `frame`: among pairs ending on it, the
/// one whose other frame is the latest reached one (the rule of `worker::tasks::chain_trajectory`).
fn reaching_pair<'a>(
    frame: u32,
    pairs: &'a [PairPoseView],
    reached: &std::collections::BTreeSet<u32>,
) -> Option<&'a PairPoseView> {
    pairs
        .iter()
        .filter(|p| p.pose.is_some())
        .filter_map(|p| {
            let [i, j] = p.frames;
            let (from, to) = (i.min(j), i.max(j));
            (to == frame && reached.contains(&from)).then_some((from, p))
        })
        .max_by_key(|(from, _)| *from)
        .map(|(_, p)| p)
}

/// Top-down view of the trajectory: x to the right, z (forward) up, equal scales.
pub fn trajectory_svg(points: &[TrajectoryPointView], pairs: &[PairPoseView]) -> String {
    let mut out = String::new();
    let _ = write!(
        out,
        r#"<svg id="trajectory" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {TRAJ_W} {TRAJ_H}" width="{TRAJ_W}" height="{TRAJ_H}" role="img" aria-label="top-down trajectory, x right, z forward up">"#
    );
    let _ = write!(
        out,
        r##"<rect x="0" y="0" width="{TRAJ_W}" height="{TRAJ_H}" fill="#fafafa" stroke="#ccc"/>"##
    );
    if points.is_empty() {
        let _ = write!(
            out,
            r#"<text x="{}" y="{}" text-anchor="middle">no trajectory yet</text></svg>"#,
            TRAJ_W / 2.0,
            TRAJ_H / 2.0
        );
        return out;
    }
    let xs = points.iter().map(|p| p.position[0]);
    let zs = points.iter().map(|p| p.position[2]);
    let (x0, x1) = min_max(xs);
    let (z0, z1) = min_max(zs);
    // Equal scales; a degenerate extent (one point, a straight line) gets a unit span.
    let span_x = (x1 - x0).max(1e-9);
    let span_z = (z1 - z0).max(1e-9);
    let scale = ((TRAJ_W - 2.0 * MARGIN) / span_x).min((TRAJ_H - 2.0 * MARGIN) / span_z);
    let (cx, cz) = ((x0 + x1) / 2.0, (z0 + z1) / 2.0);
    let to_svg = |x: f64, z: f64| {
        (
            TRAJ_W / 2.0 + (x - cx) * scale,
            TRAJ_H / 2.0 - (z - cz) * scale,
        )
    };
    let by_frame: std::collections::BTreeMap<u32, &TrajectoryPointView> =
        points.iter().map(|p| (p.frame, p)).collect();
    let reached: std::collections::BTreeSet<u32> = by_frame.keys().copied().collect();
    // Segments first (under the dots): from the frame each point was reached from.
    let mut dots = String::new();
    for p in points {
        let (px, py) = to_svg(p.position[0], p.position[2]);
        let pair = reaching_pair(p.frame, pairs, &reached);
        let (colour, title) = match pair {
            Some(pair) => {
                let from = pair.frames[0].min(pair.frames[1]);
                if let Some(q) = by_frame.get(&from) {
                    let (qx, qy) = to_svg(q.position[0], q.position[2]);
                    let _ = write!(
                        out,
                        r#"<line x1="{qx:.1}" y1="{qy:.1}" x2="{px:.1}" y2="{py:.1}" stroke="{}" stroke-width="2"/>"#,
                        confidence_colour(pair.confidence)
                    );
                }
                (
                    confidence_colour(pair.confidence),
                    format!(
                        "frame {} · pair {} ({}→{}) · confidence {:.2} · {}/{} inliers",
                        p.frame,
                        pair.index,
                        pair.frames[0],
                        pair.frames[1],
                        pair.confidence,
                        pair.num_inliers,
                        pair.num_matches
                    ),
                )
            }
            None => (
                ORIGIN_COLOUR.to_string(),
                format!("frame {} · origin", p.frame),
            ),
        };
        let confidence = pair.map_or(String::new(), |p| format!("{:.3}", p.confidence));
        let _ = write!(
            dots,
            r#"<circle class="frame" data-frame="{}" data-confidence="{confidence}" cx="{px:.1}" cy="{py:.1}" r="{DOT_R}" fill="{colour}"><title>{title}</title></circle>"#,
            p.frame
        );
    }
    out.push_str(&dots);
    // Scale bar: one chained step (unit length), the only length the trajectory has.
    let bar = scale.min(TRAJ_W / 3.0);
    let _ = write!(
        out,
        r##"<line x1="{MARGIN}" y1="{y:.1}" x2="{x2:.1}" y2="{y:.1}" stroke="#333" stroke-width="2"/><text x="{MARGIN}" y="{ty:.1}" font-size="11">{label}</text>"##,
        y = TRAJ_H - 12.0,
        x2 = MARGIN + bar,
        ty = TRAJ_H - 18.0,
        label = if bar < scale {
            format!("{:.2} step", bar / scale)
        } else {
            "1 step".to_string()
        },
    );
    out.push_str("</svg>");
    out
}

fn min_max(values: impl Iterator<Item = f64>) -> (f64, f64) {
    values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    })
}

/// Axes of a curve/histogram plot: frame, x ticks every 5°, y ticks at 0, 0.5, 1 of `y_max`.
fn axes(out: &mut String, id: &str, label: &str, y_max: f64, y_label: &str) {
    let _ = write!(
        out,
        r#"<svg id="{id}" xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {CURVE_W} {CURVE_H}" width="{CURVE_W}" height="{CURVE_H}" role="img" aria-label="{label}">"#
    );
    let (left, bottom) = (MARGIN, CURVE_H - MARGIN);
    let (right, top) = (CURVE_W - 12.0, 12.0);
    let _ = write!(
        out,
        r##"<path d="M{left},{top} V{bottom} H{right}" fill="none" stroke="#333"/>"##
    );
    for t in [0.0, 5.0, 10.0, 15.0, 20.0] {
        let x = left + t / MAX_ERROR_DEG * (right - left);
        let _ = write!(
            out,
            r##"<line x1="{x:.1}" y1="{bottom}" x2="{x:.1}" y2="{:.1}" stroke="#333"/><text x="{x:.1}" y="{:.1}" font-size="11" text-anchor="middle">{t}°</text>"##,
            bottom + 4.0,
            bottom + 16.0
        );
    }
    for f in [0.0, 0.5, 1.0] {
        let y = bottom - f * (bottom - top);
        let _ = write!(
            out,
            r##"<line x1="{:.1}" y1="{y:.1}" x2="{left}" y2="{y:.1}" stroke="#333"/><text x="{:.1}" y="{:.1}" font-size="11" text-anchor="end">{}</text>"##,
            left - 4.0,
            left - 6.0,
            y + 4.0,
            format_tick(f * y_max)
        );
    }
    let _ = write!(
        out,
        r#"<text x="{:.1}" y="{:.1}" font-size="11" text-anchor="middle">pair error (max of rotation, translation)</text><text x="12" y="{:.1}" font-size="11" transform="rotate(-90 12 {:.1})" text-anchor="middle">{y_label}</text>"#,
        (left + right) / 2.0,
        CURVE_H - 4.0,
        (top + bottom) / 2.0,
        (top + bottom) / 2.0
    );
}

fn format_tick(v: f64) -> String {
    if (v - v.round()).abs() < 1e-9 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

/// Plot area `(left, right, top, bottom)` of [`axes`].
fn plot_area() -> (f64, f64, f64, f64) {
    (MARGIN, CURVE_W - 12.0, 12.0, CURVE_H - MARGIN)
}

/// Fraction of pairs whose error is below each threshold, 0..20°; a failed pair (`None`) never
/// is. The area under this curve up to t, divided by t, is AUC@t.
pub fn recall_svg(errors: &[Option<f64>], aucs: [f64; 3]) -> String {
    let mut out = String::new();
    axes(
        &mut out,
        "recall",
        "fraction of pairs below each error",
        1.0,
        "fraction of pairs",
    );
    let (left, right, top, bottom) = plot_area();
    let n = errors.len().max(1) as f64;
    let mut sorted: Vec<f64> = errors
        .iter()
        .flatten()
        .copied()
        .filter(|e| e.is_finite())
        .collect();
    sorted.sort_by(f64::total_cmp);
    let x_of = |e: f64| left + e.min(MAX_ERROR_DEG) / MAX_ERROR_DEG * (right - left);
    let y_of = |f: f64| bottom - f * (bottom - top);
    // A step curve: flat between sorted errors, up by 1/n at each.
    let mut d = format!("M{left:.1},{bottom:.1}");
    for (k, e) in sorted
        .iter()
        .enumerate()
        .filter(|(_, e)| **e <= MAX_ERROR_DEG)
    {
        let _ = write!(d, " H{:.1} V{:.1}", x_of(*e), y_of((k + 1) as f64 / n));
    }
    let _ = write!(d, " H{right:.1}");
    let _ = write!(
        out,
        r##"<path class="curve" d="{d}" fill="none" stroke="#1565c0" stroke-width="2"/>"##
    );
    for (t, auc) in AUC_THRESHOLDS_DEG.iter().zip(aucs) {
        let x = x_of(*t);
        // Labels sit right of their line, the last one left of it, stacked so none overlap.
        let (anchor, dx) = if *t < MAX_ERROR_DEG {
            ("start", 3.0)
        } else {
            ("end", -3.0)
        };
        let _ = write!(
            out,
            r##"<line x1="{x:.1}" y1="{top}" x2="{x:.1}" y2="{bottom}" stroke="#999" stroke-dasharray="3 3"/><text x="{:.1}" y="{:.1}" font-size="11" text-anchor="{anchor}">AUC@{t} {:.1}%</text>"##,
            x + dx,
            bottom - 8.0 - 14.0 * (t / 10.0).floor(),
            100.0 * auc
        );
    }
    out.push_str("</svg>");
    out
}

/// Counts of pair errors in [`BIN_DEG`] bins up to [`MAX_ERROR_DEG`]; the last bar counts the
/// pairs beyond it and the failed ones.
pub fn histogram_svg(errors: &[Option<f64>]) -> String {
    let bins = (MAX_ERROR_DEG / BIN_DEG) as usize;
    let mut counts = vec![0usize; bins + 1];
    for e in errors {
        let bin = match e {
            Some(e) if e.is_finite() && *e < MAX_ERROR_DEG => (e.max(0.0) / BIN_DEG) as usize,
            _ => bins,
        };
        counts[bin.min(bins)] += 1;
    }
    let y_max = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let mut out = String::new();
    axes(
        &mut out,
        "histogram",
        "pair error histogram",
        y_max,
        "pairs",
    );
    let (left, right, top, bottom) = plot_area();
    let bar_w = (right - left) / bins as f64;
    for (b, &count) in counts.iter().enumerate() {
        if count == 0 {
            continue;
        }
        let h = count as f64 / y_max * (bottom - top);
        let (x, fill, title) = if b < bins {
            (
                left + b as f64 * bar_w,
                "#1565c0",
                format!(
                    "{count} pairs in [{}°, {}°)",
                    b as f64 * BIN_DEG,
                    (b + 1) as f64 * BIN_DEG
                ),
            )
        } else {
            (
                right - bar_w,
                "#c62828",
                format!("{count} pairs at or beyond {MAX_ERROR_DEG}° or failed"),
            )
        };
        let _ = write!(
            out,
            r#"<rect class="bin" x="{:.1}" y="{:.1}" width="{:.1}" height="{h:.1}" fill="{fill}"><title>{title}</title></rect>"#,
            x + 1.0,
            bottom - h,
            bar_w - 2.0
        );
    }
    out.push_str("</svg>");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::views::PoseView;
    use crate::domain::spec::PoseRecord;

    fn point(frame: u32, x: f64, z: f64) -> TrajectoryPointView {
        TrajectoryPointView {
            frame,
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            position: [x, 0.0, z],
        }
    }

    fn pair(index: u32, frames: [u32; 2], confidence: f64) -> PairPoseView {
        let pose = PoseRecord {
            rotation_wxyz: [1.0, 0.0, 0.0, 0.0],
            translation: [0.0, 0.0, 1.0],
        };
        PairPoseView {
            index,
            frames,
            status: "ok".into(),
            pipeline: None,
            pose: Some(PoseView::new(&pose)),
            prior: None,
            prior_source: None,
            scale_m: None,
            confidence,
            low_confidence: confidence < crate::domain::spec::LOW_CONFIDENCE_BELOW,
            num_inliers: 10,
            num_matches: 20,
            failure: None,
            prior_fallback: None,
        }
    }

    #[test]
    fn one_dot_per_point_coloured_by_the_pair_that_reached_it() {
        let points: Vec<_> = (0..4).map(|k| point(k, 0.1 * k as f64, k as f64)).collect();
        // Frame 2 is reached by 1→2 (latest reached source), not by 0→2.
        let pairs = vec![
            pair(0, [0, 1], 1.0),
            pair(1, [0, 2], 1.0),
            pair(2, [1, 2], 0.0),
            pair(3, [2, 3], 0.5),
        ];
        let svg = trajectory_svg(&points, &pairs);
        assert_eq!(svg.matches("<circle class=\"frame\"").count(), 4);
        assert!(svg.contains(r#"data-frame="2" data-confidence="0.000" cx="#));
        assert!(svg.contains(&format!(r#"fill="{ORIGIN_COLOUR}""#)));
        assert_eq!(confidence_colour(0.0), "hsl(0,75%,42%)");
        assert_eq!(confidence_colour(1.0), "hsl(120,75%,42%)");
        assert_eq!(confidence_colour(f64::NAN), "hsl(0,75%,42%)");
    }

    #[test]
    fn trajectory_axes_have_equal_scales_and_z_points_up() {
        // A 2 x 1 rectangle's corners: width on screen must be twice the height.
        let points = vec![point(0, 0.0, 0.0), point(1, 2.0, 0.0), point(2, 2.0, 1.0)];
        let svg = trajectory_svg(&points, &[]);
        let coords: Vec<(f64, f64)> = svg
            .split("<circle")
            .skip(1)
            .map(|c| {
                let num = |key: &str| -> f64 {
                    let rest = c.split(key).nth(1).expect("attr");
                    rest.trim_start_matches('"')
                        .split('"')
                        .next()
                        .and_then(|v| v.parse().ok())
                        .expect("number")
                };
                (num(" cx="), num(" cy="))
            })
            .collect();
        let w = coords[1].0 - coords[0].0;
        let h = coords[1].1 - coords[2].1;
        // Coordinates are printed with one decimal: 0.1-unit rounding.
        assert!((w - 2.0 * h).abs() < 0.2, "w {w}, h {h}");
        assert!(h > 0.0, "larger z is higher on screen");
    }

    #[test]
    fn histogram_puts_failures_and_large_errors_in_the_last_bar() {
        let svg = histogram_svg(&[Some(0.5), Some(0.7), Some(3.2), Some(25.0), None]);
        assert_eq!(svg.matches("<rect class=\"bin\"").count(), 3);
        assert!(svg.contains("2 pairs in [0°, 1°)"));
        assert!(svg.contains("2 pairs at or beyond 20° or failed"));
        let curve = recall_svg(&[Some(1.0), None], [0.4, 0.45, 0.475]);
        // Half the pairs (the failure never counts) below 1°: the step climbs to y(0.5).
        assert!(curve.contains("AUC@5 40.0%"), "{curve}");
    }
}
