//! Ray-traceable primitives and their exact intersections.
//!
//! Rays are `origin + t * dir` with `dir` in world coordinates scaled so its camera-z component is
//! 1: the hit parameter `t` *is* the pixel's z-depth, which is what `depth/` stores. Each hit also
//! returns surface coordinates in metres (`u`, `v`) for texturing, the face it struck and the unit
//! normal. Shapes: triangles (road ribbon), oriented cuboids (buildings, poles, cars, signs),
//! spheres (tree crowns) and discs (point landmarks of the tests).

use nalgebra::Vector3;

type V3 = Vector3<f64>;

/// Hits closer than this (in units of `t`, i.e. metres of depth) are ignored: the near plane.
pub const NEAR_M: f64 = 0.05;

#[derive(Debug, Clone, Copy)]
pub enum Shape {
    /// Vertex `p0`, edges `e1 = p1 - p0`, `e2 = p2 - p0`; per-vertex surface coordinates.
    Triangle {
        p0: V3,
        e1: V3,
        e2: V3,
        normal: V3,
        uv: [[f64; 2]; 3],
    },
    /// Box with unit axes `axes` (columns: along, up, across) and half extents `half`.
    Cuboid {
        centre: V3,
        axes: [V3; 3],
        half: V3,
    },
    Sphere {
        centre: V3,
        radius: f64,
    },
    /// Flat disc facing `normal`.
    Disc {
        centre: V3,
        normal: V3,
        radius: f64,
    },
}

/// Where a ray met a surface.
#[derive(Debug, Clone, Copy)]
pub struct SurfaceHit {
    pub t: f64,
    pub normal: V3,
    pub u: f64,
    pub v: f64,
    /// Cuboids: `2 * axis + (normal along +axis)`; other shapes 0.
    pub face: u8,
}

impl Shape {
    /// Triangle from three vertices with their surface coordinates.
    pub fn triangle(p: [V3; 3], uv: [[f64; 2]; 3]) -> Option<Shape> {
        let e1 = p[1] - p[0];
        let e2 = p[2] - p[0];
        let normal = e1.cross(&e2).try_normalize(1e-12)?;
        Some(Shape::Triangle {
            p0: p[0],
            e1,
            e2,
            normal,
            uv,
        })
    }

    /// Corners of a bounding volume (used for screen-space culling).
    pub fn corners(&self) -> ([V3; 8], usize) {
        let mut c = [V3::zeros(); 8];
        match *self {
            Shape::Triangle { p0, e1, e2, .. } => {
                c[0] = p0;
                c[1] = p0 + e1;
                c[2] = p0 + e2;
                (c, 3)
            }
            Shape::Cuboid { centre, axes, half } => {
                for (i, corner) in c.iter_mut().enumerate() {
                    let sx = if i & 1 == 0 { -1.0 } else { 1.0 };
                    let sy = if i & 2 == 0 { -1.0 } else { 1.0 };
                    let sz = if i & 4 == 0 { -1.0 } else { 1.0 };
                    *corner = centre
                        + axes[0] * (sx * half.x)
                        + axes[1] * (sy * half.y)
                        + axes[2] * (sz * half.z);
                }
                (c, 8)
            }
            Shape::Sphere { centre, radius } | Shape::Disc { centre, radius, .. } => {
                for (i, corner) in c.iter_mut().enumerate() {
                    let o = V3::new(
                        if i & 1 == 0 { -radius } else { radius },
                        if i & 2 == 0 { -radius } else { radius },
                        if i & 4 == 0 { -radius } else { radius },
                    );
                    *corner = centre + o;
                }
                (c, 8)
            }
        }
    }

    /// A point inside or on the shape (for spatial indexing).
    pub fn anchor(&self) -> V3 {
        match *self {
            Shape::Triangle { p0, e1, e2, .. } => p0 + (e1 + e2) / 3.0,
            Shape::Cuboid { centre, .. }
            | Shape::Sphere { centre, .. }
            | Shape::Disc { centre, .. } => centre,
        }
    }

    /// Radius of a sphere around [`Shape::anchor`] enclosing the shape.
    pub fn extent(&self) -> f64 {
        match *self {
            Shape::Triangle { e1, e2, .. } => {
                let a = (e1 + e2) / 3.0;
                a.norm().max((e1 - a).norm()).max((e2 - a).norm())
            }
            Shape::Cuboid { half, .. } => half.norm(),
            Shape::Sphere { radius, .. } | Shape::Disc { radius, .. } => radius,
        }
    }

    /// Nearest intersection with `t` in `(NEAR_M, t_max)`.
    #[inline]
    pub fn intersect(&self, o: &V3, d: &V3, t_max: f64) -> Option<SurfaceHit> {
        match *self {
            Shape::Triangle {
                p0,
                e1,
                e2,
                normal,
                uv,
            } => {
                // Möller–Trumbore.
                let pv = d.cross(&e2);
                let det = e1.dot(&pv);
                if det.abs() < 1e-14 {
                    return None;
                }
                let inv = 1.0 / det;
                let tv = o - p0;
                let b1 = tv.dot(&pv) * inv;
                if !(0.0..=1.0).contains(&b1) {
                    return None;
                }
                let qv = tv.cross(&e1);
                let b2 = d.dot(&qv) * inv;
                if b2 < 0.0 || b1 + b2 > 1.0 {
                    return None;
                }
                let t = e2.dot(&qv) * inv;
                if t <= NEAR_M || t >= t_max {
                    return None;
                }
                let b0 = 1.0 - b1 - b2;
                Some(SurfaceHit {
                    t,
                    normal,
                    u: b0 * uv[0][0] + b1 * uv[1][0] + b2 * uv[2][0],
                    v: b0 * uv[0][1] + b1 * uv[1][1] + b2 * uv[2][1],
                    face: 0,
                })
            }
            Shape::Cuboid { centre, axes, half } => {
                let rel = o - centre;
                let lo = [rel.dot(&axes[0]), rel.dot(&axes[1]), rel.dot(&axes[2])];
                let ld = [d.dot(&axes[0]), d.dot(&axes[1]), d.dot(&axes[2])];
                let h = [half.x, half.y, half.z];
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let mut axis = 0usize;
                for a in 0..3 {
                    if ld[a].abs() < 1e-15 {
                        if lo[a].abs() > h[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / ld[a];
                    let mut t0 = (-h[a] - lo[a]) * inv;
                    let mut t1 = (h[a] - lo[a]) * inv;
                    if t0 > t1 {
                        std::mem::swap(&mut t0, &mut t1);
                    }
                    if t0 > t_near {
                        t_near = t0;
                        axis = a;
                    }
                    t_far = t_far.min(t1);
                    if t_near > t_far {
                        return None;
                    }
                }
                // A ray starting inside a box sees nothing of it (the camera never sits in one).
                if t_near <= NEAR_M || t_near >= t_max {
                    return None;
                }
                let sign = if ld[axis] > 0.0 { -1.0 } else { 1.0 };
                let p = [
                    lo[0] + t_near * ld[0] + h[0],
                    lo[1] + t_near * ld[1] + h[1],
                    lo[2] + t_near * ld[2] + h[2],
                ];
                let (u, v) = match axis {
                    0 => (p[2], p[1]),
                    1 => (p[0], p[2]),
                    _ => (p[0], p[1]),
                };
                Some(SurfaceHit {
                    t: t_near,
                    normal: axes[axis] * sign,
                    u,
                    v,
                    face: (2 * axis + usize::from(sign > 0.0)) as u8,
                })
            }
            Shape::Sphere { centre, radius } => {
                let rel = o - centre;
                let a = d.norm_squared();
                let b = rel.dot(d);
                let c = rel.norm_squared() - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= NEAR_M || t >= t_max {
                    return None;
                }
                let n = (rel + d * t) / radius;
                // Longitude/latitude in metres of arc for texturing.
                Some(SurfaceHit {
                    t,
                    normal: n,
                    u: n.x.atan2(n.z) * radius,
                    v: n.y.clamp(-1.0, 1.0).asin() * radius,
                    face: 0,
                })
            }
            Shape::Disc {
                centre,
                normal,
                radius,
            } => {
                let den = d.dot(&normal);
                if den.abs() < 1e-14 {
                    return None;
                }
                let t = (centre - o).dot(&normal) / den;
                if t <= NEAR_M || t >= t_max {
                    return None;
                }
                let q = o + d * t - centre;
                if q.norm_squared() > radius * radius {
                    return None;
                }
                Some(SurfaceHit {
                    t,
                    normal,
                    u: q.x,
                    v: q.y,
                    face: 0,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cuboid_hit_depth_and_face() {
        let b = Shape::Cuboid {
            centre: V3::new(0.0, 0.0, 10.0),
            axes: [V3::x(), V3::y(), V3::z()],
            half: V3::new(1.0, 1.0, 1.0),
        };
        let h = b
            .intersect(&V3::zeros(), &V3::new(0.0, 0.0, 1.0), 1e9)
            .expect("hit");
        assert!((h.t - 9.0).abs() < 1e-12);
        assert_eq!(h.face, 4);
        assert!((h.normal - V3::new(0.0, 0.0, -1.0)).norm() < 1e-12);
        assert!(b
            .intersect(&V3::zeros(), &V3::new(0.5, 0.0, 1.0), 1e9)
            .is_none());
    }

    #[test]
    fn triangle_interpolates_surface_coordinates() {
        let t = Shape::triangle(
            [
                V3::new(-1.0, 1.0, 5.0),
                V3::new(1.0, 1.0, 5.0),
                V3::new(-1.0, 1.0, 7.0),
            ],
            [[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]],
        )
        .expect("non-degenerate");
        let h = t
            .intersect(&V3::zeros(), &V3::new(-0.1, 0.2, 1.0), 1e9)
            .expect("hit");
        assert!((h.t - 5.0).abs() < 1e-12);
        assert!((h.u - 0.5).abs() < 1e-12 && h.v.abs() < 1e-12);
    }

    #[test]
    fn sphere_and_disc_depths() {
        let s = Shape::Sphere {
            centre: V3::new(0.0, 0.0, 10.0),
            radius: 2.0,
        };
        let h = s.intersect(&V3::zeros(), &V3::z(), 1e9).expect("hit");
        assert!((h.t - 8.0).abs() < 1e-12);
        let d = Shape::Disc {
            centre: V3::new(0.0, 0.0, 4.0),
            normal: -V3::z(),
            radius: 0.5,
        };
        assert!((d.intersect(&V3::zeros(), &V3::z(), 1e9).expect("hit").t - 4.0).abs() < 1e-12);
        assert!(d
            .intersect(&V3::zeros(), &V3::new(0.2, 0.0, 1.0), 1e9)
            .is_none());
    }
}
