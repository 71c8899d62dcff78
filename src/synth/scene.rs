//! The street: static geometry laid along the [`Track`] and the vehicles that move on their own.
//!
//! Layout in street coordinates (arc length `s`, lateral `d` right positive, height `h` up):
//! the camera drives in the right lane (`d = 0` is its centre), one oncoming lane to the left,
//! optional parking strips, kerbs, sidewalks, then a verge out to [`GROUND_HALF_WIDTH_M`]. The
//! road surface is a triangle ribbon between stations, so it follows the trajectory's climbs and
//! turns exactly. Buildings, fences, poles, lamps, trees, signs and parked cars are placed per
//! side from one seeded RNG. An object is dropped when any other part of the path runs closer to
//! it than its own offset (tight turns, loops, crossings) or when it overlaps an object already
//! placed, so a turning or revisiting path still stays on a street.
//!
//! Static primitives go into a 2-D hash grid over world (x, z) for per-frame culling; moving
//! vehicles are instantiated per frame time. Depends on `shapes`, `trajectory`, `texture`.

use std::collections::HashMap;

use nalgebra::{Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::shapes::Shape;
use super::texture::Photo;
use super::trajectory::{Station, Track, STATION_STEP_M};

type V3 = Vector3<f64>;

/// Ground ribbon half-width (m) away from turns.
pub const GROUND_HALF_WIDTH_M: f64 = 70.0;
/// On the inside of a turn the ribbon stops at this fraction of the turn radius (no folding).
const INNER_RADIUS_FRACTION: f64 = 0.85;
/// Stations either side over which the inner-turn limit is taken (the fold spans a window).
const INNER_LIMIT_WINDOW: usize = 12;
/// Cell size of the spatial grids (m).
const GRID_CELL_M: f64 = 16.0;
/// An object survives if no other path part is closer than its own offset minus this (m).
const CLEARANCE_SLACK_M: f64 = 0.8;
/// Footprints are shrunk by this much (m) before the overlap test (touching is fine).
const OVERLAP_SHRINK_M: f64 = 0.15;
/// Probability that a parking slot holds a car.
const PARKED_CAR_PROB: f64 = 0.4;
/// Kerb height (m).
const KERB_H_M: f64 = 0.14;

/// Surface materials; parameters are per object so buildings differ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    /// Asphalt with lane paint; surface coords (s, d).
    Road,
    /// Paving slabs; (s, d).
    Sidewalk,
    /// Kerb stone face; (s, h).
    Kerb,
    /// Grass and dirt; (s, d).
    Verge,
    Facade(Facade),
    Fence {
        seed: u32,
        hedge: bool,
    },
    Metal {
        base: f32,
    },
    Bark,
    Foliage {
        seed: u32,
    },
    Sign {
        seed: u32,
    },
    CarBody {
        base: f32,
        seed: u32,
    },
    CarCabin {
        base: f32,
    },
    /// Test landmark: uniform white, unlit, no haze.
    Marker,
    /// Uniform black, unlit backing behind a test landmark (so its image is its coverage).
    MarkerBacking,
}

/// Facade parameters: wall albedo, brick or plaster, window grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Facade {
    pub seed: u32,
    pub base: f32,
    pub brick: bool,
    pub floor_h: f32,
    pub bay_w: f32,
    pub window_w: f32,
    pub window_h: f32,
    /// Index into the photo textures + 1 (0 = procedural only).
    pub photo: u16,
}

/// A primitive with its material. `dynamic` marks independently moving vehicles.
#[derive(Debug, Clone, Copy)]
pub struct Prim {
    pub shape: Shape,
    pub material: Material,
    pub dynamic: bool,
}

/// Cross-section of the road, per scene (m).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct RoadLayout {
    pub lane_w: f64,
    /// Lateral position of the dashed centre line.
    pub centre_line: f64,
    /// Lane boundary lines (solid) left and right.
    pub lane_left: f64,
    pub lane_right: f64,
    /// Kerb positions.
    pub road_left: f64,
    pub road_right: f64,
    pub sidewalk_w: f64,
}

/// How a moving vehicle moves along the track.
#[derive(Debug, Clone, Copy)]
enum Motion {
    /// Constant speed (m/s, negative = towards the camera) from `s0` at time 0.
    Free { s0: f64, speed: f64 },
    /// Ahead of the camera at a gap oscillating around `gap0` (m).
    Leading {
        gap0: f64,
        amp: f64,
        omega: f64,
        phase: f64,
    },
}

#[derive(Debug, Clone, Copy)]
struct Mover {
    motion: Motion,
    lateral: f64,
    length: f64,
    width: f64,
    base: f32,
    seed: u32,
}

/// Static street plus moving vehicles.
#[derive(Debug)]
pub struct Scene {
    pub track: Track,
    pub layout: RoadLayout,
    pub prims: Vec<Prim>,
    grid: HashMap<(i32, i32), Vec<u32>>,
    movers: Vec<Mover>,
    /// Unit direction towards the sun (world).
    pub sun: V3,
    /// World up at the start (sky gradient, clouds).
    pub up: V3,
    pub forward: V3,
    pub photos: Vec<Photo>,
    pub seed: u32,
}

/// Knobs of scene generation.
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct SceneOptions {
    /// Camera height above the road (m).
    pub camera_height_m: f64,
    /// Independently moving vehicles per 100 m of track.
    pub movers_per_100m: f64,
    /// Probability that a vehicle drives ahead of the camera in its lane.
    pub leading_vehicle_prob: f64,
    /// Mean building density in [0, 1] (fraction of frontage built up).
    pub building_density: f64,
}

fn cell_of(p: &V3) -> (i32, i32) {
    (
        (p.x / GRID_CELL_M).floor() as i32,
        (p.z / GRID_CELL_M).floor() as i32,
    )
}

/// Oriented rectangle in the world (x, z) plane.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    centre: Vector2<f64>,
    axis: Vector2<f64>,
    half: Vector2<f64>,
}

impl Footprint {
    fn overlaps(&self, o: &Footprint) -> bool {
        let perp = |a: Vector2<f64>| Vector2::new(-a.y, a.x);
        let axes = [self.axis, perp(self.axis), o.axis, perp(o.axis)];
        let delta = o.centre - self.centre;
        let radius = |f: &Footprint, a: &Vector2<f64>| {
            f.half.x * f.axis.dot(a).abs() + f.half.y * perp(f.axis).dot(a).abs()
        };
        axes.iter()
            .all(|a| delta.dot(a).abs() <= radius(self, a) + radius(o, a))
    }
}

struct Builder<'a> {
    track: &'a Track,
    layout: RoadLayout,
    rng: ChaCha8Rng,
    prims: Vec<Prim>,
    station_grid: HashMap<(i32, i32), Vec<usize>>,
    placed: HashMap<(i32, i32), Vec<Footprint>>,
    photos: usize,
}

impl Builder<'_> {
    /// Distance from `p` to the nearest station ground point, searched out to `radius`.
    fn nearest_station_dist(&self, p: &V3, radius: f64) -> f64 {
        let (cx, cz) = cell_of(p);
        let r = (radius / GRID_CELL_M).ceil() as i32 + 1;
        let mut best = f64::INFINITY;
        for ix in cx - r..=cx + r {
            for iz in cz - r..=cz + r {
                if let Some(list) = self.station_grid.get(&(ix, iz)) {
                    for &i in list {
                        let g = self.track.stations[i].ground;
                        let dx = g.x - p.x;
                        let dz = g.z - p.z;
                        best = best.min((dx * dx + dz * dz).sqrt());
                    }
                }
            }
        }
        best
    }

    /// Places a cuboid in street coordinates: centre at arc length `s`, lateral `d`, bottom at
    /// height `h0`; `len` along the street, `depth` across, `height` up. Returns false (placing
    /// nothing) when it would stand on another part of the road or overlap a placed object.
    #[allow(clippy::too_many_arguments)]
    fn cuboid(
        &mut self,
        s: f64,
        d: f64,
        h0: f64,
        len: f64,
        depth: f64,
        height: f64,
        material: Material,
        check: bool,
    ) -> bool {
        let st = self.track.station_at(s);
        let centre = st.point(d, h0 + 0.5 * height);
        let shape = Shape::Cuboid {
            centre,
            axes: [st.tangent, st.up, st.lateral],
            half: V3::new(0.5 * len, 0.5 * height, 0.5 * depth),
        };
        if check && !self.admit(&st, s, d, len, depth) {
            return false;
        }
        self.prims.push(Prim {
            shape,
            material,
            dynamic: false,
        });
        true
    }

    /// Clearance and overlap test for a footprint; records it when admitted.
    fn admit(&mut self, st: &Station, _s: f64, d: f64, len: f64, depth: f64) -> bool {
        let own = (d.abs() - 0.5 * depth).max(0.0);
        for (a, b) in [
            (-1.0, -1.0),
            (1.0, -1.0),
            (-1.0, 1.0),
            (1.0, 1.0),
            (0.0, 0.0),
        ] {
            let p = st.point(d + b * 0.5 * depth, 0.0) + st.tangent * (a * 0.5 * len);
            if self.nearest_station_dist(&p, own + 2.0) < own - CLEARANCE_SLACK_M {
                return false;
            }
        }
        let c = st.point(d, 0.0);
        let t2 = Vector2::new(st.tangent.x, st.tangent.z);
        let axis = t2.try_normalize(1e-9).unwrap_or(Vector2::new(0.0, 1.0));
        let fp = Footprint {
            centre: Vector2::new(c.x, c.z),
            axis,
            half: Vector2::new(
                (0.5 * len - OVERLAP_SHRINK_M).max(0.01),
                (0.5 * depth - OVERLAP_SHRINK_M).max(0.01),
            ),
        };
        let r = fp.half.norm();
        let lo = cell_of(&V3::new(fp.centre.x - r, 0.0, fp.centre.y - r));
        let hi = cell_of(&V3::new(fp.centre.x + r, 0.0, fp.centre.y + r));
        for ix in lo.0..=hi.0 {
            for iz in lo.1..=hi.1 {
                if let Some(list) = self.placed.get(&(ix, iz)) {
                    if list.iter().any(|o| o.overlaps(&fp)) {
                        return false;
                    }
                }
            }
        }
        for ix in lo.0..=hi.0 {
            for iz in lo.1..=hi.1 {
                self.placed.entry((ix, iz)).or_default().push(fp);
            }
        }
        true
    }

    fn ground_ribbon(&mut self) {
        let l = self.layout;
        let n = self.track.stations.len();
        // Inner-turn limits per station and side, then the window minimum.
        let raw: Vec<(f64, f64)> = self
            .track
            .curvature
            .iter()
            .map(|&k| {
                let inner = if k.abs() > 1e-6 {
                    INNER_RADIUS_FRACTION / k.abs()
                } else {
                    GROUND_HALF_WIDTH_M
                };
                let inner = inner.min(GROUND_HALF_WIDTH_M);
                if k > 0.0 {
                    (GROUND_HALF_WIDTH_M, inner)
                } else {
                    (inner, GROUND_HALF_WIDTH_M)
                }
            })
            .collect();
        let min_left = -l.road_left + l.sidewalk_w + 1.0;
        let min_right = l.road_right + l.sidewalk_w + 1.0;
        let limits: Vec<(f64, f64)> = (0..n)
            .map(|i| {
                let lo = i.saturating_sub(INNER_LIMIT_WINDOW);
                let hi = (i + INNER_LIMIT_WINDOW).min(n - 1);
                let (a, b) = raw[lo..=hi]
                    .iter()
                    .fold((f64::INFINITY, f64::INFINITY), |acc, r| {
                        (acc.0.min(r.0), acc.1.min(r.1))
                    });
                (a.max(min_left), b.max(min_right))
            })
            .collect();
        let sw = l.sidewalk_w;
        // Profile points (d, h) and the material of the segment that starts there; `None` for d
        // marks the ribbon edge taken from the per-station limit.
        let profile = |lim: (f64, f64)| -> [(f64, f64, Material); 8] {
            [
                (-lim.0, KERB_H_M, Material::Verge),
                (l.road_left - sw, KERB_H_M, Material::Sidewalk),
                (l.road_left, KERB_H_M, Material::Kerb),
                (l.road_left, 0.0, Material::Road),
                (l.road_right, 0.0, Material::Kerb),
                (l.road_right, KERB_H_M, Material::Sidewalk),
                (l.road_right + sw, KERB_H_M, Material::Verge),
                (lim.1, KERB_H_M, Material::Verge),
            ]
        };
        for i in 0..n - 1 {
            let (a, b) = (self.track.stations[i], self.track.stations[i + 1]);
            let pa = profile(limits[i]);
            let pb = profile(limits[i + 1]);
            for j in 0..pa.len() - 1 {
                let m = pa[j].2;
                let vert = |st: &Station, p: &(f64, f64, Material)| st.point(p.0, p.1);
                // Kerb faces are textured by (s, h), everything else by (s, d).
                let uv = |st: &Station, p: &(f64, f64, Material)| {
                    if m == Material::Kerb {
                        [st.s, p.1]
                    } else {
                        [st.s, p.0]
                    }
                };
                let (a0, a1) = (vert(&a, &pa[j]), vert(&a, &pa[j + 1]));
                let (b0, b1) = (vert(&b, &pb[j]), vert(&b, &pb[j + 1]));
                let (ua0, ua1) = (uv(&a, &pa[j]), uv(&a, &pa[j + 1]));
                let (ub0, ub1) = (uv(&b, &pb[j]), uv(&b, &pb[j + 1]));
                for (p, q) in [
                    ([a0, a1, b0], [ua0, ua1, ub0]),
                    ([a1, b1, b0], [ua1, ub1, ub0]),
                ] {
                    if let Some(shape) = Shape::triangle(p, q) {
                        self.prims.push(Prim {
                            shape,
                            material: m,
                            dynamic: false,
                        });
                    }
                }
            }
        }
    }

    fn facade(&mut self) -> Facade {
        let photo = if self.photos > 0 && self.rng.gen_bool(0.5) {
            (self.rng.gen_range(0..self.photos) + 1) as u16
        } else {
            0
        };
        let bay_w: f32 = self.rng.gen_range(2.2..3.8);
        Facade {
            seed: self.rng.gen(),
            base: self.rng.gen_range(0.35..0.85),
            brick: self.rng.gen_bool(0.45),
            floor_h: self.rng.gen_range(2.8..3.6),
            bay_w,
            window_w: bay_w * self.rng.gen_range(0.35..0.65),
            window_h: self.rng.gen_range(1.1..1.8),
            photo,
        }
    }

    /// Buildings, fences and far buildings along one side (`side` = -1 left, +1 right).
    fn frontage(&mut self, side: f64, s_lo: f64, s_hi: f64, density: f64) {
        let l = self.layout;
        let edge = if side > 0.0 {
            l.road_right
        } else {
            -l.road_left
        };
        let back = edge + l.sidewalk_w;
        let mut s = s_lo;
        while s < s_hi {
            if self.rng.gen_bool(density.clamp(0.0, 1.0)) {
                let len = self.rng.gen_range(8.0..28.0);
                let far = self.rng.gen_bool(0.18);
                let setback = if far {
                    self.rng.gen_range(15.0..45.0)
                } else {
                    self.rng.gen_range(0.4..8.0)
                };
                let depth = self.rng.gen_range(8.0..18.0);
                let height = if self.rng.gen_bool(0.3) {
                    self.rng.gen_range(12.0..24.0)
                } else {
                    self.rng.gen_range(4.5..12.0)
                };
                let f = self.facade();
                let d = side * (back + setback + 0.5 * depth);
                self.cuboid(
                    s + 0.5 * len,
                    d,
                    -0.5,
                    len,
                    depth,
                    height + 0.5,
                    Material::Facade(f),
                    true,
                );
                s += len + self.rng.gen_range(0.0..7.0);
            } else {
                let len: f64 = self.rng.gen_range(12.0..35.0);
                let hedge = self.rng.gen_bool(0.35);
                let seed = self.rng.gen();
                let height = if hedge {
                    self.rng.gen_range(1.0..1.8)
                } else {
                    self.rng.gen_range(1.0..2.2)
                };
                let thick = if hedge { 0.8 } else { 0.06 };
                // Fence in short pieces so it follows curves.
                let pieces = (len / 4.0).ceil() as usize;
                let piece = len / pieces as f64;
                for k in 0..pieces {
                    let sc = s + (k as f64 + 0.5) * piece;
                    let d = side * (back + 0.3 + 0.5 * thick);
                    self.cuboid(
                        sc,
                        d,
                        KERB_H_M - 0.05,
                        piece,
                        thick,
                        height,
                        Material::Fence { seed, hedge },
                        true,
                    );
                }
                if self.rng.gen_bool(0.6) {
                    let f = self.facade();
                    let depth = self.rng.gen_range(10.0..20.0);
                    let d = side * (back + self.rng.gen_range(25.0..50.0) + 0.5 * depth);
                    let h = self.rng.gen_range(6.0..20.0);
                    self.cuboid(
                        s + 0.5 * len,
                        d,
                        -0.5,
                        len * 0.9,
                        depth,
                        h,
                        Material::Facade(f),
                        true,
                    );
                }
                s += len;
            }
        }
    }

    /// Poles with lamp arms, trees, signs and parked cars along one side.
    fn street_furniture(&mut self, side: f64, s_lo: f64, s_hi: f64, parking: bool) {
        let l = self.layout;
        let edge = if side > 0.0 {
            l.road_right
        } else {
            -l.road_left
        };
        let mut s = s_lo + self.rng.gen_range(0.0..20.0);
        while s < s_hi {
            let h = self.rng.gen_range(6.0..8.5);
            let d = side * (edge + 0.45);
            let metal = Material::Metal {
                base: self.rng.gen_range(0.3..0.6),
            };
            if self.cuboid(s, d, KERB_H_M, 0.16, 0.16, h, metal, true) {
                // Lamp arm reaching over the road, and the lamp head.
                self.cuboid(
                    s,
                    d - side * 0.9,
                    KERB_H_M + h - 0.12,
                    0.1,
                    1.8,
                    0.1,
                    metal,
                    false,
                );
                let lamp = Material::Metal { base: 0.85 };
                self.cuboid(
                    s,
                    d - side * 1.7,
                    KERB_H_M + h - 0.3,
                    0.6,
                    0.35,
                    0.2,
                    lamp,
                    false,
                );
            }
            s += self.rng.gen_range(22.0..40.0);
        }
        let mut s = s_lo + self.rng.gen_range(0.0..10.0);
        while s < s_hi {
            if self.rng.gen_bool(0.55) {
                let d = side * (edge + l.sidewalk_w + self.rng.gen_range(0.8..3.0));
                let trunk_h = self.rng.gen_range(2.0..3.5);
                if self.cuboid(s, d, 0.0, 0.35, 0.35, trunk_h + 0.5, Material::Bark, true) {
                    // Crown: two or three overlapping blobs, so the outline is irregular.
                    let r = self.rng.gen_range(1.2..2.2);
                    let st = self.track.station_at(s);
                    let seed = self.rng.gen();
                    for _ in 0..self.rng.gen_range(2..=3) {
                        let rr = r * self.rng.gen_range(0.6..1.0);
                        let centre = st.point(
                            d + self.rng.gen_range(-0.6..0.6) * r,
                            KERB_H_M + trunk_h + r * self.rng.gen_range(0.5..1.2),
                        ) + st.tangent * (self.rng.gen_range(-0.6..0.6) * r);
                        self.prims.push(Prim {
                            shape: Shape::Sphere { centre, radius: rr },
                            material: Material::Foliage { seed },
                            dynamic: false,
                        });
                    }
                }
            }
            s += self.rng.gen_range(6.0..18.0);
        }
        let mut s = s_lo + self.rng.gen_range(10.0..60.0);
        while s < s_hi {
            let d = side * (edge + 0.8);
            let w = self.rng.gen_range(0.8..2.8);
            let hh = self.rng.gen_range(0.6..1.6);
            let bottom = self.rng.gen_range(2.0..3.0);
            let metal = Material::Metal { base: 0.45 };
            if self.cuboid(s, d, KERB_H_M, 0.1, 0.1, bottom + hh, metal, true) {
                // The plate faces oncoming traffic: it is thin along the street.
                let seed = self.rng.gen();
                self.cuboid(
                    s - 0.1,
                    d,
                    KERB_H_M + bottom,
                    0.06,
                    w,
                    hh,
                    Material::Sign { seed },
                    false,
                );
            }
            s += self.rng.gen_range(50.0..130.0);
        }
        if parking {
            let mut s = s_lo + self.rng.gen_range(0.0..8.0);
            while s < s_hi {
                let len = self.rng.gen_range(3.9..4.9);
                if self.rng.gen_bool(PARKED_CAR_PROB) {
                    let width = self.rng.gen_range(1.7..1.95);
                    let d = side * (edge - 1.15);
                    let base = self.rng.gen_range(0.1..0.9);
                    let seed = self.rng.gen();
                    if self.cuboid(
                        s + 0.5 * len,
                        d,
                        0.15,
                        len,
                        width,
                        0.85,
                        Material::CarBody { base, seed },
                        true,
                    ) {
                        let cabin = Material::CarCabin { base };
                        self.cuboid(
                            s + 0.45 * len,
                            d,
                            1.0,
                            0.55 * len,
                            0.9 * width,
                            0.55,
                            cabin,
                            false,
                        );
                    }
                }
                s += len + self.rng.gen_range(0.8..4.0);
            }
        }
    }
}

fn car_prims(st: &Station, d: f64, m: &Mover, out: &mut Vec<Prim>) {
    let body = Shape::Cuboid {
        centre: st.point(d, 0.15 + 0.425),
        axes: [st.tangent, st.up, st.lateral],
        half: V3::new(0.5 * m.length, 0.425, 0.5 * m.width),
    };
    let cabin = Shape::Cuboid {
        centre: st.point(d, 1.0 + 0.275) - st.tangent * (0.05 * m.length),
        axes: [st.tangent, st.up, st.lateral],
        half: V3::new(0.275 * m.length, 0.275, 0.45 * m.width),
    };
    out.push(Prim {
        shape: body,
        material: Material::CarBody {
            base: m.base,
            seed: m.seed,
        },
        dynamic: true,
    });
    out.push(Prim {
        shape: cabin,
        material: Material::CarCabin { base: m.base },
        dynamic: true,
    });
}

impl Scene {
    /// Generates the street along `track` from `seed`.
    pub fn generate(track: Track, seed: u64, opts: &SceneOptions, photos: Vec<Photo>) -> Scene {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let lane_w = rng.gen_range(3.2..3.7);
        let park_l = if rng.gen_bool(0.5) { 2.3 } else { 0.4 };
        let park_r = if rng.gen_bool(0.7) { 2.3 } else { 0.4 };
        let layout = RoadLayout {
            lane_w,
            centre_line: -0.5 * lane_w,
            lane_left: -1.5 * lane_w,
            lane_right: 0.5 * lane_w,
            road_left: -1.5 * lane_w - park_l,
            road_right: 0.5 * lane_w + park_r,
            sidewalk_w: rng.gen_range(2.0..4.0),
        };
        let mut station_grid: HashMap<(i32, i32), Vec<usize>> = HashMap::new();
        for (i, st) in track.stations.iter().enumerate() {
            station_grid.entry(cell_of(&st.ground)).or_default().push(i);
        }
        let (s_lo, s_hi) = track.s_range();
        let n_photos = photos.len();
        let mut b = Builder {
            track: &track,
            layout,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_5ce7e),
            prims: Vec::new(),
            station_grid,
            placed: HashMap::new(),
            photos: n_photos,
        };
        b.ground_ribbon();
        for side in [-1.0, 1.0] {
            b.frontage(side, s_lo, s_hi, opts.building_density);
        }
        for (side, parking) in [(-1.0, park_l > 1.0), (1.0, park_r > 1.0)] {
            b.street_furniture(side, s_lo, s_hi, parking);
        }
        let prims = b.prims;
        let mut grid: HashMap<(i32, i32), Vec<u32>> = HashMap::new();
        for (i, p) in prims.iter().enumerate() {
            let (c, n) = p.shape.corners();
            let mut lo = (i32::MAX, i32::MAX);
            let mut hi = (i32::MIN, i32::MIN);
            for q in &c[..n] {
                let k = cell_of(q);
                lo = (lo.0.min(k.0), lo.1.min(k.1));
                hi = (hi.0.max(k.0), hi.1.max(k.1));
            }
            for ix in lo.0..=hi.0 {
                for iz in lo.1..=hi.1 {
                    grid.entry((ix, iz)).or_default().push(i as u32);
                }
            }
        }

        let total = track.frame_s.last().copied().unwrap_or(0.0);
        let n_free = ((total + 150.0) / 100.0 * opts.movers_per_100m).round() as usize;
        let mut movers = Vec::new();
        for _ in 0..n_free {
            movers.push(Mover {
                motion: Motion::Free {
                    s0: rng.gen_range(10.0..total + 160.0),
                    speed: -rng.gen_range(6.0..15.0),
                },
                lateral: -lane_w,
                length: rng.gen_range(3.9..4.9),
                width: rng.gen_range(1.7..1.95),
                base: rng.gen_range(0.1..0.9),
                seed: rng.gen(),
            });
        }
        if opts.movers_per_100m > 0.0 && rng.gen_bool(opts.leading_vehicle_prob.clamp(0.0, 1.0)) {
            movers.push(Mover {
                motion: Motion::Leading {
                    gap0: rng.gen_range(18.0..35.0),
                    amp: rng.gen_range(3.0..8.0),
                    omega: std::f64::consts::TAU / rng.gen_range(6.0..14.0),
                    phase: rng.gen_range(0.0..std::f64::consts::TAU),
                },
                lateral: 0.0,
                length: rng.gen_range(3.9..4.9),
                width: rng.gen_range(1.7..1.95),
                base: rng.gen_range(0.1..0.9),
                seed: rng.gen(),
            });
        }
        let st0 = track.stations[((-s_lo) / STATION_STEP_M) as usize];
        let sun = (st0.up * 0.75 - st0.lateral * 0.45 + st0.tangent * 0.35).normalize();
        Scene {
            up: st0.up,
            forward: st0.tangent,
            track,
            layout,
            prims,
            grid,
            movers,
            sun,
            photos,
            seed: (seed as u32) ^ ((seed >> 32) as u32),
        }
    }

    /// Static primitive indices whose grid cells lie within `radius` (m) of `centre` (x, z),
    /// sorted and unique.
    pub fn static_near(&self, centre: &V3, radius: f64, out: &mut Vec<u32>) {
        out.clear();
        let (cx, cz) = cell_of(centre);
        let r = (radius / GRID_CELL_M).ceil() as i32;
        for ix in cx - r..=cx + r {
            for iz in cz - r..=cz + r {
                if let Some(list) = self.grid.get(&(ix, iz)) {
                    out.extend_from_slice(list);
                }
            }
        }
        out.sort_unstable();
        out.dedup();
    }

    /// Moving vehicles at time `t` (s) with the camera at arc length `ego_s`.
    pub fn dynamic_at(&self, t: f64, ego_s: f64, out: &mut Vec<Prim>) {
        for m in &self.movers {
            let s = match m.motion {
                Motion::Free { s0, speed } => s0 + speed * t,
                Motion::Leading {
                    gap0,
                    amp,
                    omega,
                    phase,
                } => ego_s + gap0 + amp * (omega * t + phase).sin(),
            };
            let (lo, hi) = self.track.s_range();
            if s < lo || s > hi {
                continue;
            }
            let st = self.track.station_at(s);
            car_prims(&st, m.lateral, m, out);
        }
    }

    /// Number of independently moving vehicles.
    pub fn mover_count(&self) -> usize {
        self.movers.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::trajectory::builtin_path;

    fn opts() -> SceneOptions {
        SceneOptions {
            camera_height_m: 1.65,
            movers_per_100m: 2.0,
            leading_vehicle_prob: 1.0,
            building_density: 0.7,
        }
    }

    #[test]
    fn no_object_stands_on_the_road() {
        let track = Track::new(&builtin_path(60, 0.4), 1.65);
        let scene = Scene::generate(track, 7, &opts(), Vec::new());
        let l = scene.layout;
        for p in scene
            .prims
            .iter()
            .filter(|p| matches!(p.shape, Shape::Cuboid { .. }))
        {
            let c = p.shape.anchor();
            let (_, best) = scene
                .track
                .stations
                .iter()
                .fold((0, f64::INFINITY), |acc, st| {
                    let dist = (st.ground - c).norm();
                    if dist < acc.1 {
                        (0, dist)
                    } else {
                        acc
                    }
                });
            // Parked cars stand in the parking strip, everything else beyond the kerb.
            if !matches!(
                p.material,
                Material::CarBody { .. } | Material::CarCabin { .. }
            ) {
                assert!(
                    best > l.lane_w * 0.5,
                    "{:?} at {best} m from the path",
                    p.material
                );
            }
        }
    }

    #[test]
    fn footprints_overlap_test() {
        let a = Footprint {
            centre: Vector2::new(0.0, 0.0),
            axis: Vector2::new(1.0, 0.0),
            half: Vector2::new(1.0, 1.0),
        };
        let mut b = a;
        b.centre = Vector2::new(1.5, 0.0);
        assert!(a.overlaps(&b));
        b.centre = Vector2::new(2.5, 0.0);
        assert!(!a.overlaps(&b));
    }
}
