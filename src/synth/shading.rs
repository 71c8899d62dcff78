//! Surface albedo per material, lighting and the sky. Every pattern is written in metres on the
//! surface and prefiltered by the pixel footprint (see `texture`), and is built to carry the
//! corner-like structure real streets have (brick bonds, window frames, paving joints, lane
//! dashes, wheels, sign text) so keypoint detectors find and re-find it.

use nalgebra::Vector3;

use super::scene::{Facade, Material, RoadLayout, Scene};
use super::shapes::SurfaceHit;
use super::texture::{fbm, filtered_band, filtered_step, hash01, periodic_lines, value_noise};

/// Light not from the sun (sky, bounce), as a fraction of full illumination.
const AMBIENT: f64 = 0.55;
/// Direct sun contribution at normal incidence.
const SUN: f64 = 0.5;
/// Atmospheric haze: intensity moves towards the horizon sky by `1 - exp(-range / HAZE_M)`.
const HAZE_M: f64 = 450.0;
/// Horizon sky intensity (haze target).
const HORIZON_SKY: f64 = 0.86;
/// Lane paint width (m) and albedo.
const PAINT_W_M: f64 = 0.13;
const PAINT: f64 = 0.85;
/// Dashed centre line: dash and period (m).
const DASH_M: f64 = 3.0;
const DASH_PERIOD_M: f64 = 9.0;

fn road(s: f64, d: f64, fp: f64, l: &RoadLayout, seed: u32) -> f64 {
    let mut a = 0.3 + 0.16 * fbm(s, d, 6.0, 8, fp, seed) + 0.08 * fbm(s, d, 0.08, 2, fp, seed ^ 77);
    // Patches of newer asphalt.
    let patch = value_noise(s / 9.0, d / 4.0, seed ^ 5);
    a -= 0.05 * filtered_step(0.72, patch, fp / 4.0);
    let mut paint = filtered_band(
        l.centre_line - 0.5 * PAINT_W_M,
        l.centre_line + 0.5 * PAINT_W_M,
        d,
        fp,
    ) * filtered_band(0.0, DASH_M, s.rem_euclid(DASH_PERIOD_M), fp);
    for edge in [l.lane_left, l.lane_right] {
        paint += filtered_band(edge - 0.5 * PAINT_W_M, edge + 0.5 * PAINT_W_M, d, fp);
    }
    // Parking bay ticks across the strips outside the lane boundaries.
    let strip = filtered_band(l.road_left + 0.2, l.lane_left, d, fp)
        + filtered_band(l.lane_right, l.road_right - 0.2, d, fp);
    paint += strip * periodic_lines(s, 6.0, PAINT_W_M, fp);
    if paint <= 0.0 {
        return a;
    }
    let wear = 0.85 + 0.3 * fbm(s, d, 1.5, 3, fp, seed ^ 11);
    a + (PAINT * wear - a) * paint.clamp(0.0, 1.0)
}

fn sidewalk(s: f64, d: f64, fp: f64, seed: u32) -> f64 {
    const SLAB_M: f64 = 0.6;
    let (is, id) = ((s / SLAB_M).floor() as i32, (d / SLAB_M).floor() as i32);
    let slab = 0.5 + 0.14 * (hash01(is, id, seed) - 0.5);
    let joints = periodic_lines(s, SLAB_M, 0.025, fp).max(periodic_lines(d, SLAB_M, 0.025, fp));
    let a = slab + 0.1 * fbm(s, d, 0.5, 5, fp, seed ^ 3);
    a + (0.25 - a) * joints
}

fn facade(f: &Facade, hit: &SurfaceHit, fp: f64, scene: &Scene) -> f64 {
    // Roofs and undersides.
    if hit.face / 2 == 1 {
        return 0.22 + 0.08 * fbm(hit.u, hit.v, 2.0, 4, fp, f.seed);
    }
    let (u, v) = (hit.u, hit.v - 0.5);
    let base = f.base as f64;
    let mut wall = if f.photo > 0 {
        let p = &scene.photos[(f.photo - 1) as usize];
        0.5 * base + 0.6 * p.sample(u + (f.seed % 97) as f64, v, fp)
    } else {
        base + 0.12 * fbm(u, v, 3.0, 6, fp, f.seed)
    };
    if f.brick {
        const BRICK_H: f64 = 0.075;
        const BRICK_W: f64 = 0.24;
        let row = (v / BRICK_H).floor();
        let shift = if (row as i64) % 2 == 0 {
            0.0
        } else {
            0.5 * BRICK_W
        };
        let brick = hash01(((u + shift) / BRICK_W).floor() as i32, row as i32, f.seed);
        wall += 0.08 * (brick - 0.5) * (1.0 - fp / BRICK_W).clamp(0.0, 1.0);
        let mortar = periodic_lines(v, BRICK_H, 0.012, fp).max(periodic_lines(
            u + shift,
            BRICK_W,
            0.012,
            fp,
        ));
        wall += (0.8 - wall) * 0.6 * mortar;
    }
    let floor_h = f.floor_h as f64;
    let bay = f.bay_w as f64;
    let floor = (v / floor_h).floor();
    let fy = v - floor * floor_h;
    let bx = u.rem_euclid(bay);
    let bay_id = (u / bay).floor() as i32;
    let (x0, x1, y0, y1) = if floor < 1.0 {
        // Ground floor: shop windows or doors.
        if hash01(bay_id, 0, f.seed ^ 9) < 0.7 {
            (0.15 * bay, 0.85 * bay, 0.5, 2.6)
        } else {
            (0.35 * bay, 0.65 * bay, 0.0, 2.2)
        }
    } else {
        let w = f.window_w as f64;
        let h = f.window_h as f64;
        (0.5 * (bay - w), 0.5 * (bay + w), 0.9, 0.9 + h)
    };
    const FRAME_M: f64 = 0.07;
    let outer = filtered_band(x0 - FRAME_M, x1 + FRAME_M, bx, fp)
        * filtered_band(y0 - FRAME_M, y1 + FRAME_M, fy, fp);
    let inner = filtered_band(x0, x1, bx, fp) * filtered_band(y0, y1, fy, fp);
    // Glass: dark with a reflection gradient, per-window variation; a mullion in the middle.
    let glass = 0.1
        + 0.25 * hash01(bay_id, floor as i32, f.seed ^ 1)
        + 0.1 * (value_noise(u * 0.4, v * 0.4, f.seed ^ 2) - 0.5);
    let mullion = filtered_band(0.5 * (x0 + x1) - 0.03, 0.5 * (x0 + x1) + 0.03, bx, fp);
    let frame = 0.9 - 0.5 * base;
    let mut a = wall + (frame - wall) * outer;
    a += (glass - a) * inner;
    a += (frame - a) * inner * mullion;
    // Weathering streaks and the plinth.
    a += 0.06 * fbm(u * 4.0, v * 0.3, 1.0, 3, fp, f.seed ^ 4);
    a * (1.0 - 0.25 * filtered_step(0.4, -v, fp))
}

fn car_body(base: f64, seed: u32, hit: &SurfaceHit, fp: f64) -> f64 {
    let (u, v) = (hit.u, hit.v);
    let a = base + 0.03 * fbm(u, v, 0.5, 3, fp, seed);
    match hit.face / 2 {
        // Sides (u along the car from its rear): wheels with hubs, door seams.
        2 => {
            let disc = |cx: f64, r: f64| {
                let dist = ((u - cx).powi(2) + (v - 0.2).powi(2)).sqrt();
                1.0 - filtered_step(r, dist, fp)
            };
            let mut a = a + (0.06 - a) * disc(0.8, 0.33).max(disc(3.2, 0.33));
            a += (0.5 - a) * disc(0.8, 0.12).max(disc(3.2, 0.12));
            a + (0.1 - a) * 0.8 * periodic_lines(u, 1.1, 0.02, fp) * filtered_band(0.35, 0.8, v, fp)
        }
        // Front and back (u across the car): lights and the number plate.
        0 => {
            let lights = filtered_band(0.45, 0.62, v, fp)
                * (filtered_band(0.05, 0.35, u, fp) + filtered_band(1.4, 1.7, u, fp));
            let a = a + (0.9 - a) * lights;
            let plate = filtered_band(0.7, 1.1, u, fp) * filtered_band(0.25, 0.38, v, fp);
            a + (0.85 - a) * plate
        }
        _ => a,
    }
}

fn material_albedo(m: &Material, hit: &SurfaceHit, fp: f64, scene: &Scene) -> f64 {
    let seed = scene.seed;
    let (u, v) = (hit.u, hit.v);
    match m {
        Material::Road => road(u, v, fp, &scene.layout, seed),
        Material::Sidewalk => sidewalk(u, v, fp, seed ^ 31),
        Material::Kerb => {
            0.6 + 0.1 * fbm(u, v, 0.4, 4, fp, seed ^ 41) - 0.3 * periodic_lines(u, 1.0, 0.02, fp)
        }
        Material::Verge => {
            let grass = 0.3 + 0.2 * fbm(u, v, 2.5, 7, fp, seed ^ 51);
            let dirt = filtered_step(0.6, value_noise(u / 6.0, v / 6.0, seed ^ 52), fp / 6.0);
            grass + 0.12 * dirt
        }
        Material::Facade(f) => facade(f, hit, fp, scene),
        Material::Fence { seed: fs, hedge } => {
            if *hedge {
                0.2 + 0.3 * fbm(u, v, 0.6, 6, fp, *fs)
            } else {
                let slat = 1.0 - periodic_lines(u, 0.14, 0.04, fp);
                let rails = periodic_lines(v - 0.3, 1.0, 0.08, fp);
                let a = 0.25 + 0.35 * slat + 0.05 * fbm(u, v, 0.3, 3, fp, *fs);
                a + (0.7 - a) * rails
            }
        }
        Material::Metal { base } => *base as f64 + 0.06 * fbm(u, v, 0.3, 3, fp, seed ^ 61),
        Material::Bark => 0.22 + 0.12 * fbm(u * 3.0, v * 0.5, 0.5, 4, fp, seed ^ 71),
        Material::Foliage { seed: fs } => {
            let n = fbm(u, v, 0.9, 6, fp, *fs);
            0.2 + 0.55 * (n + 0.5).clamp(0.0, 1.0).powi(2)
        }
        Material::Sign { seed: ss } => {
            // White border, dark panel, blocks of "text" on a 0.12 m grid.
            let (cu, cv) = (u / 0.12, v / 0.12);
            let text = filtered_step(0.55, hash01(cu.floor() as i32, cv.floor() as i32, *ss), 0.0);
            let lines = periodic_lines(v, 0.24, 0.12, fp);
            let panel = 0.15 + 0.7 * text * lines;
            if let Some(p) = scene.photos.get((*ss as usize) % scene.photos.len().max(1)) {
                if ss % 2 == 0 {
                    return p.sample(u * 3.0, v * 3.0, fp * 3.0);
                }
            }
            panel
        }
        Material::CarBody { base, seed: cs } => car_body(*base as f64, *cs, hit, fp),
        Material::CarCabin { base } => {
            let glass = filtered_band(0.06, 0.5, v, fp);
            let b = *base as f64;
            b + (0.15 + 0.2 * value_noise(u * 0.7, v * 2.0, seed) - b) * glass
        }
        Material::Marker => 1.0,
        Material::MarkerBacking => 0.0,
    }
}

/// Lit intensity of a surface hit seen along `dir` (world, any length) at range `range` (m).
pub fn shade(
    m: &Material,
    hit: &SurfaceHit,
    dir: &Vector3<f64>,
    range: f64,
    fp: f64,
    scene: &Scene,
) -> f64 {
    match m {
        Material::Marker => return 1.0,
        Material::MarkerBacking => return 0.0,
        _ => {}
    }
    let albedo = material_albedo(m, hit, fp, scene);
    let n = if hit.normal.dot(dir) > 0.0 {
        -hit.normal
    } else {
        hit.normal
    };
    let light = AMBIENT + SUN * n.dot(&scene.sun).max(0.0);
    let lit = albedo * light;
    let haze = 1.0 - (-range / HAZE_M).exp();
    lit + (HORIZON_SKY - lit) * haze
}

/// Sky intensity along unit direction `dir`; `pixel_angle` (rad) prefilters the clouds.
pub fn sky(dir: &Vector3<f64>, pixel_angle: f64, scene: &Scene) -> f64 {
    let e = dir.dot(&scene.up);
    let base = 0.58 + (HORIZON_SKY - 0.58) * (1.0 - e.max(0.0)).powi(3);
    if e <= 0.01 {
        return base;
    }
    // Clouds on a plane one unit above the camera: direction → plane coordinates.
    let lat = scene.up.cross(&scene.forward);
    let (x, y) = (dir.dot(&lat) / e, dir.dot(&scene.forward) / e);
    let fp = pixel_angle / (e * e);
    let c = fbm(x, y, 1.2, 6, fp, scene.seed ^ 0xc10d) + 0.5;
    let cover = ((c - 0.45) * 3.0).clamp(0.0, 1.0);
    base + (0.93 - base) * cover
}
