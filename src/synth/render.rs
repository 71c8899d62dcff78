//! The CPU ray caster: one frame → intensity, z-depth and dynamic mask.
//!
//! ```text
//! scene grid ─► primitives within VIEW_RANGE_M ─► screen bounding boxes (under the first, middle
//!   and last row pose) ─► bands of BAND_ROWS rows (rayon) ─► tiles of TILE_COLS columns: the
//!   primitives overlapping the tile ─► per sample: nearest hit, texture prefiltered by footprint
//! ```
//! Anti-aliasing is a quincunx: every pixel centre is traced plus the pixel corners (shared with
//! the neighbours), weighted 1/2 and 4 × 1/8, so about two rays per pixel. Depth and the dynamic
//! mask come from the centre ray alone, so the depth of pixel (x, y) is exactly the depth of the
//! surface seen through (x, y) (pixel centres at integer coordinates, as in `Intrinsics`).
//! Rolling shutter: each row may have its own camera pose (interpolated between the first and the
//! last row); culling uses the union of boxes under three row poses, with a margin.
//!
//! Every sample is a pure function of the scene and the pose, and bands are joined in order, so
//! the result does not depend on thread count or scheduling.

use nalgebra::Vector3;
use rayon::prelude::*;

use super::scene::{Prim, Scene};
use super::shading::{shade, sky};
use super::shapes::{SurfaceHit, NEAR_M};
use super::trajectory::pose_at;
use crate::geometry::{Intrinsics, RelativePose};

type V3 = Vector3<f64>;

/// Primitives farther than this from the camera are not drawn (m).
pub const VIEW_RANGE_M: f64 = 160.0;
/// Rows per parallel band.
const BAND_ROWS: usize = 8;
/// Columns per culling tile.
const TILE_COLS: usize = 16;
/// Screen boxes grow by this many pixels (sample offsets ±0.5 px and rolling-shutter slack).
const BOX_MARGIN_PX: f64 = 2.0;
/// Grazing-angle floor for the footprint's cosine term.
const MIN_COS: f64 = 0.05;

/// Image size and pinhole intrinsics.
#[derive(Debug, Clone, Copy)]
pub struct View {
    pub k: Intrinsics,
    pub width: usize,
    pub height: usize,
}

/// One rendered frame before degradation.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Linear intensity, row-major, nominally in [0, 1].
    pub intensity: Vec<f32>,
    /// Z-depth of the centre ray (m), 0 where the ray meets the sky.
    pub depth: Vec<f32>,
    /// True where the centre ray meets an independently moving vehicle.
    pub dynamic: Vec<bool>,
}

/// Camera poses `T_w_c` of the first and last image row (equal for a global shutter).
#[derive(Debug, Clone, Copy)]
pub struct RowPoses {
    pub first: RelativePose,
    pub last: RelativePose,
}

impl RowPoses {
    pub fn global(p: RelativePose) -> RowPoses {
        RowPoses { first: p, last: p }
    }

    /// Pose for image row coordinate `y` (may be fractional).
    pub fn at(&self, y: f64, height: usize) -> RelativePose {
        if self.first == self.last || height < 2 {
            return self.first;
        }
        pose_at(&[self.first, self.last], y / (height - 1) as f64)
    }
}

#[derive(Debug, Clone, Copy)]
struct ScreenBox {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    /// Smallest z-depth any point of the primitive can have in any row's camera.
    z_min: f64,
}

/// Screen box and nearest corner depth of a primitive under a pose, `None` when it is entirely
/// behind the near plane or off screen. A primitive crossing the near plane is clipped: its box
/// spans the corners in front and the near-plane crossings of every corner pair, which bound
/// the clipped convex hull.
fn screen_box(p: &Prim, w_from_c: &RelativePose, k: &Intrinsics, view: &View) -> Option<ScreenBox> {
    let c_from_w = w_from_c.inverse();
    let (corners, n) = p.shape.corners();
    let mut cam = [V3::zeros(); 8];
    for (c, q) in cam.iter_mut().zip(&corners[..n]) {
        *c = c_from_w.rotation * q + c_from_w.translation;
    }
    let cam = &cam[..n];
    let mut b = ScreenBox {
        x0: f64::INFINITY,
        x1: f64::NEG_INFINITY,
        y0: f64::INFINITY,
        y1: f64::NEG_INFINITY,
        z_min: f64::INFINITY,
    };
    let add = |x: &V3, b: &mut ScreenBox| {
        let px = k.pixel_from_camera(x);
        b.x0 = b.x0.min(px.x);
        b.x1 = b.x1.max(px.x);
        b.y0 = b.y0.min(px.y);
        b.y1 = b.y1.max(px.y);
        b.z_min = b.z_min.min(x.z);
    };
    let mut behind = 0;
    for x in cam {
        if x.z < NEAR_M {
            behind += 1;
        } else {
            add(x, &mut b);
        }
    }
    if behind == n {
        return None;
    }
    if behind > 0 {
        for (i, a) in cam.iter().enumerate() {
            for c in &cam[i + 1..] {
                if (a.z < NEAR_M) != (c.z < NEAR_M) {
                    let f = (NEAR_M - a.z) / (c.z - a.z);
                    let mut x = a + (c - a) * f;
                    x.z = NEAR_M;
                    add(&x, &mut b);
                }
            }
        }
    }
    let (w, h) = (view.width as f64, view.height as f64);
    if b.x1 < -BOX_MARGIN_PX
        || b.y1 < -BOX_MARGIN_PX
        || b.x0 > w + BOX_MARGIN_PX
        || b.y0 > h + BOX_MARGIN_PX
    {
        return None;
    }
    Some(b)
}

/// Nearest hit among `list` (sorted by nearest possible depth) along `o + t d`; stops at the
/// first primitive that cannot be nearer than the hit already found.
#[inline]
fn trace(prims: &[Prim], list: &[(u32, f64)], o: &V3, d: &V3) -> Option<(usize, SurfaceHit)> {
    let mut best: Option<(usize, SurfaceHit)> = None;
    let mut t_max = f64::INFINITY;
    for &(i, z_min) in list {
        if z_min >= t_max {
            break;
        }
        if let Some(h) = prims[i as usize].shape.intersect(o, d, t_max) {
            t_max = h.t;
            best = Some((i as usize, h));
        }
    }
    best
}

/// Precomputed per-row camera: origin, rotation columns for the ray direction.
#[derive(Debug, Clone, Copy)]
struct RowCam {
    origin: V3,
    rot: nalgebra::Matrix3<f64>,
}

struct Sampler<'a> {
    prims: &'a [Prim],
    scene: &'a Scene,
    k: Intrinsics,
    inv_f: f64,
}

/// Primitive id of a sky sample.
const SKY: u32 = u32::MAX;

impl Sampler<'_> {
    #[inline]
    fn ray(&self, cam: &RowCam, x: f64, y: f64) -> (V3, f64) {
        let dc = V3::new(
            (x - self.k.cx) / self.k.fx,
            (y - self.k.cy) / self.k.fy,
            1.0,
        );
        (cam.rot * dc, dc.norm())
    }

    /// Primitive seen through pixel coordinate (x, y), [`SKY`] for none.
    #[inline]
    fn id(&self, cam: &RowCam, list: &[(u32, f64)], x: f64, y: f64) -> u32 {
        let (d, _) = self.ray(cam, x, y);
        trace(self.prims, list, &cam.origin, &d).map_or(SKY, |(i, _)| i as u32)
    }

    /// Intensity, z-depth (0 = sky), dynamic flag and primitive id of the ray through pixel
    /// coordinate (x, y).
    #[inline]
    fn sample(&self, cam: &RowCam, list: &[(u32, f64)], x: f64, y: f64) -> (f64, f64, bool, u32) {
        let (d, len) = self.ray(cam, x, y);
        match trace(self.prims, list, &cam.origin, &d) {
            Some((i, hit)) => {
                let p = &self.prims[i];
                let range = hit.t * len;
                let cos = (hit.normal.dot(&d) / len).abs().max(MIN_COS);
                let fp = range * self.inv_f / cos.sqrt();
                let v = shade(&p.material, &hit, &d, range, fp, self.scene);
                (v, hit.t, p.dynamic, i as u32)
            }
            None => (sky(&(d / len), self.inv_f, self.scene), 0.0, false, SKY),
        }
    }
}

/// Renders one frame. `extra` are primitives added for this frame only (moving vehicles at the
/// frame time, test landmarks).
pub fn render(
    scene: &Scene,
    view: &View,
    poses: &RowPoses,
    extra: &[Prim],
    supersample: bool,
) -> Frame {
    let (w, h) = (view.width, view.height);
    let mid = poses.at(0.5 * (h as f64 - 1.0), h);
    let mut near = Vec::new();
    scene.static_near(&mid.translation, VIEW_RANGE_M, &mut near);
    let mut prims: Vec<Prim> = near.iter().map(|&i| scene.prims[i as usize]).collect();
    prims.extend_from_slice(extra);

    let probe = [poses.first, mid, poses.last];
    // Rows between the probed poses may see a primitive a little nearer than the probes do:
    // bound that by the camera's travel plus the rotation's sweep over the view range.
    let z_slack = if poses.first == poses.last {
        0.0
    } else {
        let delta = poses.first.inverse().compose(&poses.last);
        delta.translation.norm() + VIEW_RANGE_M * delta.rotation.angle() + 0.1
    };
    let boxes: Vec<(u32, ScreenBox)> = prims
        .iter()
        .enumerate()
        .filter_map(|(i, p)| {
            if (p.shape.anchor() - mid.translation).norm() - p.shape.extent() > VIEW_RANGE_M {
                return None;
            }
            let mut acc: Option<ScreenBox> = None;
            for pose in &probe {
                if let Some(b) = screen_box(p, pose, &view.k, view) {
                    acc = Some(match acc {
                        None => b,
                        Some(a) => ScreenBox {
                            x0: a.x0.min(b.x0),
                            x1: a.x1.max(b.x1),
                            y0: a.y0.min(b.y0),
                            y1: a.y1.max(b.y1),
                            z_min: a.z_min.min(b.z_min),
                        },
                    });
                }
            }
            acc.map(|b| {
                let m = BOX_MARGIN_PX;
                (
                    i as u32,
                    ScreenBox {
                        x0: b.x0 - m,
                        x1: b.x1 + m,
                        y0: b.y0 - m,
                        y1: b.y1 + m,
                        z_min: b.z_min - z_slack,
                    },
                )
            })
        })
        .collect();

    let sampler = Sampler {
        prims: &prims,
        scene,
        k: view.k,
        inv_f: 2.0 / (view.k.fx + view.k.fy),
    };
    let row_cam = |y: f64| {
        let p = poses.at(y, h);
        RowCam {
            origin: p.translation,
            rot: *p.rotation.matrix(),
        }
    };
    let bands: Vec<(usize, usize)> = (0..h)
        .step_by(BAND_ROWS)
        .map(|r0| (r0, (r0 + BAND_ROWS).min(h)))
        .collect();
    let parts: Vec<Frame> = bands
        .par_iter()
        .map(|&(r0, r1)| {
            let rows = r1 - r0;
            let (y_lo, y_hi) = (r0 as f64 - 0.5, r1 as f64 - 0.5);
            let mut band: Vec<(u32, ScreenBox)> = boxes
                .iter()
                .filter(|(_, b)| b.y1 >= y_lo && b.y0 <= y_hi)
                .copied()
                .collect();
            // Front to back (index breaks ties, so the order is total and deterministic); tile
            // lists keep this order and `trace` stops early.
            band.sort_by(|a, b| a.1.z_min.total_cmp(&b.1.z_min).then(a.0.cmp(&b.0)));
            let centre_cams: Vec<RowCam> = (r0..r1).map(|y| row_cam(y as f64)).collect();
            let corner_cams: Vec<RowCam> = (0..=rows)
                .map(|j| row_cam(r0 as f64 + j as f64 - 0.5))
                .collect();
            let mut out = Frame {
                intensity: vec![0.0; rows * w],
                depth: vec![0.0; rows * w],
                dynamic: vec![false; rows * w],
            };
            let mut list: Vec<(u32, f64)> = Vec::with_capacity(band.len());
            let mut corners: Vec<u32> = vec![SKY; (TILE_COLS + 1) * (rows + 1)];
            for c0 in (0..w).step_by(TILE_COLS) {
                let c1 = (c0 + TILE_COLS).min(w);
                let (x_lo, x_hi) = (c0 as f64 - 0.5, c1 as f64 - 0.5);
                list.clear();
                list.extend(
                    band.iter()
                        .filter(|(_, b)| b.x1 >= x_lo && b.x0 <= x_hi)
                        .map(|(i, b)| (*i, b.z_min)),
                );
                let cols = c1 - c0;
                // Corners are traced for their primitive only; a corner on the centre's
                // primitive takes the centre's (footprint-prefiltered) value, the others —
                // geometry edges — are shaded on their own.
                if supersample {
                    for j in 0..=rows {
                        let y = r0 as f64 + j as f64 - 0.5;
                        for i in 0..=cols {
                            let x = c0 as f64 + i as f64 - 0.5;
                            corners[j * (cols + 1) + i] = sampler.id(&corner_cams[j], &list, x, y);
                        }
                    }
                }
                for j in 0..rows {
                    for i in 0..cols {
                        let (x, y) = ((c0 + i) as f64, (r0 + j) as f64);
                        let (v, z, dynamic, id) = sampler.sample(&centre_cams[j], &list, x, y);
                        let v = if supersample {
                            let mut s = 0.0;
                            for (dj, di) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                                let c = corners[(j + dj) * (cols + 1) + i + di];
                                s += if c == id {
                                    v
                                } else {
                                    let (cx, cy) = (x + di as f64 - 0.5, y + dj as f64 - 0.5);
                                    sampler.sample(&corner_cams[j + dj], &list, cx, cy).0
                                };
                            }
                            0.5 * v + 0.125 * s
                        } else {
                            v
                        };
                        let o = j * w + c0 + i;
                        out.intensity[o] = v as f32;
                        out.depth[o] = z as f32;
                        out.dynamic[o] = dynamic;
                    }
                }
            }
            out
        })
        .collect();
    let mut frame = Frame {
        intensity: Vec::with_capacity(w * h),
        depth: Vec::with_capacity(w * h),
        dynamic: Vec::with_capacity(w * h),
    };
    for p in parts {
        frame.intensity.extend_from_slice(&p.intensity);
        frame.depth.extend_from_slice(&p.depth);
        frame.dynamic.extend_from_slice(&p.dynamic);
    }
    frame
}

/// Exact z-depth (m) of the surface through pixel coordinate (x, y) of a frame, `None` for sky;
/// the same ray the renderer's centre sample casts (used by the tests as a probe).
pub fn probe_depth(
    scene: &Scene,
    view: &View,
    pose: &RelativePose,
    extra: &[Prim],
    x: f64,
    y: f64,
) -> Option<f64> {
    let mut near = Vec::new();
    scene.static_near(&pose.translation, VIEW_RANGE_M, &mut near);
    let mut prims: Vec<Prim> = near.iter().map(|&i| scene.prims[i as usize]).collect();
    prims.extend_from_slice(extra);
    let all: Vec<(u32, f64)> = (0..prims.len() as u32)
        .map(|i| (i, f64::NEG_INFINITY))
        .collect();
    let dc = V3::new(
        (x - view.k.cx) / view.k.fx,
        (y - view.k.cy) / view.k.fy,
        1.0,
    );
    trace(&prims, &all, &pose.translation, &(pose.rotation * dc)).map(|(_, h)| h.t)
}
