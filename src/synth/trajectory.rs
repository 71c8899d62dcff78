//! Camera paths and the street track laid along them.
//!
//! A path is a list of camera-to-world poses `T_w_c` (KITTI `poses.txt`, or the built-in gently
//! curving drive). The [`Track`] is the street's centre line derived from the path: arc-length
//! stations every [`STATION_STEP_M`] with a ground point, a travel tangent, a lateral (right) axis
//! and an up axis, extended straight beyond both ends so the first and last frames look down a
//! street. The track follows the direction of *travel* (not the camera axis), so a pitched dashcam
//! still sees a road under the car. Depends on nalgebra and `crate::geometry` only.

use nalgebra::{Rotation3, Vector3};

use crate::geometry::RelativePose;

/// Spacing of track stations along the arc length (m); the road surface is piecewise planar between.
pub const STATION_STEP_M: f64 = 2.0;
/// Straight extension of the track behind the first camera (m).
const EXTEND_BACK_M: f64 = 40.0;
/// Straight extension ahead of the last camera (m): more than the view range.
const EXTEND_FRONT_M: f64 = 170.0;
/// Half-width of the moving-average window that smooths the ground track (stations).
const SMOOTH_HALF_STATIONS: usize = 3;
/// Camera moves shorter than this (m) between frames count as standing still for the arc length.
const STANDSTILL_M: f64 = 1e-3;
/// Built-in path: mean forward step per frame (m), KITTI-like at 10 Hz.
pub const BUILTIN_STEP_M: f64 = 1.2;

/// One station of the track: the street's frame at arc length `s`.
#[derive(Debug, Clone, Copy)]
pub struct Station {
    pub s: f64,
    /// Road surface point under the path (world, m).
    pub ground: Vector3<f64>,
    /// Unit direction of travel.
    pub tangent: Vector3<f64>,
    /// Unit right axis (perpendicular to the tangent, along the road surface).
    pub lateral: Vector3<f64>,
    /// Unit up axis, `lateral × tangent`.
    pub up: Vector3<f64>,
}

impl Station {
    /// World point at lateral offset `d` (m, right positive) and height `h` (m, up positive).
    pub fn point(&self, d: f64, h: f64) -> Vector3<f64> {
        self.ground + self.lateral * d + self.up * h
    }
}

/// The street centre line along a camera path.
#[derive(Debug, Clone)]
pub struct Track {
    pub stations: Vec<Station>,
    /// Arc length of each path frame (m), same index as the poses it was built from.
    pub frame_s: Vec<f64>,
    /// Signed curvature per station (1/m, positive = turning right).
    pub curvature: Vec<f64>,
}

impl Track {
    /// Builds the track under camera poses `w_from_car` whose camera sits `camera_height_m` above
    /// the road. Poses must be non-empty.
    pub fn new(w_from_car: &[RelativePose], camera_height_m: f64) -> Track {
        // Arc length over camera centres, ignoring stand-still jitter.
        let centres: Vec<Vector3<f64>> = w_from_car.iter().map(|p| p.translation).collect();
        let mut frame_s = Vec::with_capacity(centres.len());
        let mut knots: Vec<(f64, Vector3<f64>, usize)> = Vec::new();
        let mut s = 0.0;
        for (i, c) in centres.iter().enumerate() {
            if let Some(&(_, last, _)) = knots.last() {
                let step = (c - last).norm();
                if step > STANDSTILL_M {
                    s += step;
                    knots.push((s, *c, i));
                }
            } else {
                knots.push((0.0, *c, i));
            }
            frame_s.push(s);
        }
        let forward_of = |i: usize| w_from_car[i].rotation * Vector3::z();
        let right_of = |i: usize| w_from_car[i].rotation * Vector3::x();
        let start_dir = if knots.len() >= 2 {
            (knots[1].1 - knots[0].1).normalize()
        } else {
            forward_of(0)
        };
        let end_dir = if knots.len() >= 2 {
            let n = knots.len();
            (knots[n - 1].1 - knots[n - 2].1).normalize()
        } else {
            forward_of(0)
        };
        let total = knots.last().map_or(0.0, |k| k.0);
        let centre_at = |s: f64| -> (Vector3<f64>, usize) {
            if s <= 0.0 {
                return (knots[0].1 + start_dir * s, knots[0].2);
            }
            if s >= total {
                let k = knots[knots.len() - 1];
                return (k.1 + end_dir * (s - total), k.2);
            }
            let j = knots
                .partition_point(|k| k.0 <= s)
                .clamp(1, knots.len() - 1);
            let (s0, c0, i0) = knots[j - 1];
            let (s1, c1, _) = knots[j];
            let a = (s - s0) / (s1 - s0);
            (c0 + (c1 - c0) * a, i0)
        };

        let n0 = (EXTEND_BACK_M / STATION_STEP_M).ceil() as i64;
        let n1 = ((total + EXTEND_FRONT_M) / STATION_STEP_M).ceil() as i64;
        let raw: Vec<(f64, Vector3<f64>, Vector3<f64>)> = (-n0..=n1)
            .map(|k| {
                let s = k as f64 * STATION_STEP_M;
                let (c, i) = centre_at(s);
                (s, c, right_of(i))
            })
            .collect();
        let smooth = |idx: usize, f: &dyn Fn(usize) -> Vector3<f64>| -> Vector3<f64> {
            let lo = idx.saturating_sub(SMOOTH_HALF_STATIONS);
            let hi = (idx + SMOOTH_HALF_STATIONS).min(raw.len() - 1);
            (lo..=hi).map(f).sum::<Vector3<f64>>() / (hi - lo + 1) as f64
        };
        let centre_s: Vec<Vector3<f64>> =
            (0..raw.len()).map(|i| smooth(i, &|j| raw[j].1)).collect();
        let right_s: Vec<Vector3<f64>> = (0..raw.len()).map(|i| smooth(i, &|j| raw[j].2)).collect();
        let stations: Vec<Station> = (0..raw.len())
            .map(|i| {
                let prev = centre_s[i.saturating_sub(1)];
                let next = centre_s[(i + 1).min(raw.len() - 1)];
                let tangent = (next - prev).try_normalize(1e-9).unwrap_or(start_dir);
                let r = right_s[i];
                let lateral = (r - tangent * r.dot(&tangent))
                    .try_normalize(1e-9)
                    .unwrap_or_else(|| tangent.cross(&Vector3::y()).normalize());
                let up = lateral.cross(&tangent);
                Station {
                    s: raw[i].0,
                    ground: centre_s[i] - up * camera_height_m,
                    tangent,
                    lateral,
                    up,
                }
            })
            .collect();
        let curvature = (0..stations.len())
            .map(|i| {
                let a = stations[i.saturating_sub(1)];
                let b = stations[(i + 1).min(stations.len() - 1)];
                let ds = (b.s - a.s).max(STATION_STEP_M);
                let turn = a.tangent.cross(&b.tangent).dot(&stations[i].up);
                // cross(T, L) = -U, so a right turn gives a negative `turn`.
                -turn.clamp(-1.0, 1.0).asin() / ds
            })
            .collect();
        Track {
            stations,
            frame_s,
            curvature,
        }
    }

    /// First and last arc length covered by stations.
    pub fn s_range(&self) -> (f64, f64) {
        (self.stations[0].s, self.stations[self.stations.len() - 1].s)
    }

    /// The street frame at arc length `s` (linear between stations, clamped to the ends).
    pub fn station_at(&self, s: f64) -> Station {
        let (s0, s1) = self.s_range();
        let x = ((s.clamp(s0, s1) - s0) / STATION_STEP_M).max(0.0);
        let i = (x.floor() as usize).min(self.stations.len() - 2);
        let a = x - i as f64;
        let p = &self.stations[i];
        let q = &self.stations[i + 1];
        let tangent = (p.tangent * (1.0 - a) + q.tangent * a).normalize();
        let l = p.lateral * (1.0 - a) + q.lateral * a;
        let lateral = (l - tangent * l.dot(&tangent)).normalize();
        Station {
            s,
            ground: p.ground * (1.0 - a) + q.ground * a,
            tangent,
            lateral,
            up: lateral.cross(&tangent),
        }
    }
}

/// Built-in drive: gently curving and undulating, ~[`BUILTIN_STEP_M`] per frame with a slow speed
/// change and a small suspension pitch. `phase` (from the seed) shifts the curves.
pub fn builtin_path(frames: usize, phase: f64) -> Vec<RelativePose> {
    let mut out = Vec::with_capacity(frames);
    let (mut x, mut y, mut z, mut s) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let heading = |s: f64| {
        0.14 * (std::f64::consts::TAU * s / 190.0 + phase).sin()
            + 0.05 * (std::f64::consts::TAU * s / 73.0 + 2.0 * phase).sin()
    };
    let grade = |s: f64| 0.012 * (std::f64::consts::TAU * s / 150.0 + phase).sin();
    let (h0, g0) = (heading(0.0), grade(0.0));
    for k in 0..frames {
        let psi = heading(s) - h0;
        let theta = grade(s) - g0;
        let bob = 0.003 * (k as f64 * 0.9 + phase).sin();
        // Camera axes: x right, y down, z forward; yaw about y (right turn = +x), pitch about x.
        let rotation = Rotation3::from_axis_angle(&Vector3::y_axis(), psi)
            * Rotation3::from_axis_angle(&Vector3::x_axis(), theta + bob);
        out.push(RelativePose::new(rotation, Vector3::new(x, y, z)));
        let step = BUILTIN_STEP_M * (1.0 + 0.12 * (0.11 * k as f64 + phase).sin());
        let psi_mid = heading(s + 0.5 * step) - h0;
        let th_mid = grade(s + 0.5 * step) - g0;
        x += step * psi_mid.sin() * th_mid.cos();
        z += step * psi_mid.cos() * th_mid.cos();
        y -= step * th_mid.sin();
        s += step;
    }
    out
}

/// Pose at fractional frame index `f` on a path: linear in translation, geodesic in rotation,
/// extrapolated past both ends with the end segments.
pub fn pose_at(path: &[RelativePose], f: f64) -> RelativePose {
    if path.len() == 1 {
        return path[0];
    }
    let i = (f.floor().max(0.0) as usize).min(path.len() - 2);
    let a = f - i as f64;
    let p = &path[i];
    let q = &path[i + 1];
    let delta = p.rotation.inverse() * q.rotation;
    RelativePose::new(
        p.rotation * delta.powf(a),
        p.translation + (q.translation - p.translation) * a,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_path_steps_about_one_metre_forward() {
        let p = builtin_path(30, 0.3);
        for w in p.windows(2) {
            let step = w[1].translation - w[0].translation;
            assert!(
                (step.norm() - BUILTIN_STEP_M).abs() < 0.2,
                "{}",
                step.norm()
            );
            let fwd = w[0].rotation * Vector3::z();
            assert!(step.normalize().dot(&fwd) > 0.99);
        }
    }

    #[test]
    fn track_runs_under_the_camera() {
        let p = builtin_path(20, 1.0);
        let t = Track::new(&p, 1.65);
        for (k, pose) in p.iter().enumerate() {
            let st = t.station_at(t.frame_s[k]);
            let rel = pose.translation - st.ground;
            // Smoothing the centre line moves it by centimetres on this gentle path.
            assert!((rel.dot(&st.up) - 1.65).abs() < 0.05, "{}", rel.dot(&st.up));
            assert!(rel.dot(&st.lateral).abs() < 0.05);
        }
    }

    #[test]
    fn pose_at_interpolates_between_frames() {
        let p = builtin_path(5, 0.0);
        let mid = pose_at(&p, 1.5);
        let expect = (p[1].translation + p[2].translation) * 0.5;
        assert!((mid.translation - expect).norm() < 1e-12);
        assert!((pose_at(&p, 2.0).translation - p[2].translation).norm() < 1e-12);
    }
}
