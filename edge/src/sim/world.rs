//! The synthetic world: ground (flat or a gentle heightfield), a gravel road, logs as truncated
//! cones, standing trees (trunk + crown), the sun; built from a scenario and a seed.

use nalgebra::{Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::geometry::{TruncatedCone, derive_seed, mix64};
use super::scenario::{LogLayout, LogSizes, Scenario, Surface};
use super::texture::floor_i32;
use super::trajectory::{RoutePath, segment_distance};
use crate::frame::LogTruth;

/// The ground height field: bilinear over a lattice; flat when the amplitude is zero.
#[derive(Clone, Debug)]
pub struct Ground {
    amplitude_m: f64,
    inv_cell: f64,
    /// Lattice origin (world x, y) and size.
    origin: [f64; 2],
    nx: usize,
    ny: usize,
    heights_m: Vec<f64>,
    /// The same lattice in `f32` for the renderer's per-pixel path.
    fast: FastLattice,
}

/// The heightfield lattice in `f32`, indexed with 32-bit integers (float <-> 64-bit integer
/// conversions are slow on baseline x86-64), each cell as its bilinear coefficients.
#[derive(Clone, Debug, Default)]
struct FastLattice {
    origin: [f32; 2],
    inv_cell: f32,
    /// Largest lattice coordinate a lookup may use (just below the last cell's far edge).
    g_max: [f32; 2],
    nx: usize,
    /// Per cell (indexed like its first corner), `h = c0 + c1 tx + (c2 + c3 tx) ty`.
    cells: Vec<[f32; 4]>,
}

impl FastLattice {
    fn new(origin: [f64; 2], inv_cell: f64, nx: usize, ny: usize, heights_m: &[f64]) -> Self {
        let mut cells = vec![[0.0f32; 4]; nx * ny];
        for y in 0..ny.saturating_sub(1) {
            for x in 0..nx.saturating_sub(1) {
                let i = y * nx + x;
                let (a, b, c, d) = (
                    heights_m[i],
                    heights_m[i + 1],
                    heights_m[i + nx],
                    heights_m[i + nx + 1],
                );
                cells[i] = [
                    a as f32,
                    (b - a) as f32,
                    (c - a) as f32,
                    (a - b - c + d) as f32,
                ];
            }
        }
        Self {
            origin: [origin[0] as f32, origin[1] as f32],
            inv_cell: inv_cell as f32,
            g_max: [(nx - 1) as f32 - 1e-3, (ny - 1) as f32 - 1e-3],
            nx,
            cells,
        }
    }

    /// Lattice coordinates `(gx, gy)` of world `(x, y)`, clamped into the lattice (NaN gives
    /// 0), and their floors `(ix, iy)`, both in `0..=g_max`.
    #[inline]
    fn coordinates(&self, x: f32, y: f32) -> (f32, f32, i32, i32) {
        let gx = ((x - self.origin[0]) * self.inv_cell)
            .max(0.0)
            .min(self.g_max[0]);
        let gy = ((y - self.origin[1]) * self.inv_cell)
            .max(0.0)
            .min(self.g_max[1]);
        (gx, gy, floor_i32(gx), floor_i32(gy))
    }

    /// `(the cell's coefficients, tx, ty)` at world `(x, y)`.
    #[inline]
    fn cell(&self, x: f32, y: f32) -> (&[f32; 4], f32, f32) {
        // Both floors in 0..=g_max, so the cell is in the lattice.
        let (gx, gy, ix, iy) = self.coordinates(x, y);
        (
            &self.cells[iy as usize * self.nx + ix as usize],
            gx - ix as f32,
            gy - iy as f32,
        )
    }
}

impl Ground {
    /// Flat ground at z = 0.
    pub fn flat() -> Self {
        Self {
            amplitude_m: 0.0,
            inv_cell: 1.0,
            origin: [0.0, 0.0],
            nx: 0,
            ny: 0,
            heights_m: Vec::new(),
            fast: FastLattice::default(),
        }
    }

    /// A gentle random heightfield of `amplitude_m` over +-`half_extent_m`.
    pub fn heightfield(amplitude_m: f64, cell_m: f64, half_extent_m: f64, seed: u64) -> Self {
        if amplitude_m <= 0.0 {
            return Self::flat();
        }
        let n = (2.0 * half_extent_m / cell_m).ceil() as usize + 2;
        let raw: Vec<f64> = (0..n * n)
            .map(|i| (mix64(seed ^ (i as u64)) >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0)
            .collect();
        // One smoothing pass keeps the slopes gentle.
        let mut heights_m = vec![0.0; n * n];
        for y in 0..n {
            for x in 0..n {
                let mut acc = 0.0;
                let mut wsum = 0.0;
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if xx >= 0 && yy >= 0 && (xx as usize) < n && (yy as usize) < n {
                            let w = if dx == 0 && dy == 0 { 2.0 } else { 1.0 };
                            acc += w * raw[yy as usize * n + xx as usize];
                            wsum += w;
                        }
                    }
                }
                heights_m[y * n + x] = amplitude_m * 1.8 * acc / wsum;
            }
        }
        let fast = FastLattice::new(
            [-half_extent_m, -half_extent_m],
            1.0 / cell_m,
            n,
            n,
            &heights_m,
        );
        Self {
            amplitude_m,
            inv_cell: 1.0 / cell_m,
            origin: [-half_extent_m, -half_extent_m],
            nx: n,
            ny: n,
            heights_m,
            fast,
        }
    }

    pub fn is_flat(&self) -> bool {
        self.heights_m.is_empty()
    }

    pub fn amplitude_m(&self) -> f64 {
        self.amplitude_m
    }

    #[inline]
    fn cell(&self, x: f64, y: f64) -> (usize, usize, f64, f64) {
        let gx = ((x - self.origin[0]) * self.inv_cell).clamp(0.0, (self.nx - 1) as f64 - 1e-9);
        let gy = ((y - self.origin[1]) * self.inv_cell).clamp(0.0, (self.ny - 1) as f64 - 1e-9);
        let (ix, iy) = (gx as usize, gy as usize);
        (ix, iy, gx - ix as f64, gy - iy as f64)
    }

    /// Ground height at world `(x, y)` (m).
    #[inline]
    pub fn height_m(&self, x: f64, y: f64) -> f64 {
        if self.is_flat() {
            return 0.0;
        }
        let (ix, iy, tx, ty) = self.cell(x, y);
        let i = iy * self.nx + ix;
        let (a, b, c, d) = (
            self.heights_m[i],
            self.heights_m[i + 1],
            self.heights_m[i + self.nx],
            self.heights_m[i + self.nx + 1],
        );
        let top = a + (b - a) * tx;
        top + (c + (d - c) * tx - top) * ty
    }

    /// Height gradient `(dz/dx, dz/dy)` at world `(x, y)`.
    #[inline]
    pub fn gradient(&self, x: f64, y: f64) -> (f64, f64) {
        if self.is_flat() {
            return (0.0, 0.0);
        }
        let (ix, iy, tx, ty) = self.cell(x, y);
        let i = iy * self.nx + ix;
        let (a, b, c, d) = (
            self.heights_m[i],
            self.heights_m[i + 1],
            self.heights_m[i + self.nx],
            self.heights_m[i + self.nx + 1],
        );
        let dx = ((b - a) * (1.0 - ty) + (d - c) * ty) * self.inv_cell;
        let dy = ((c - a) * (1.0 - tx) + (d - b) * tx) * self.inv_cell;
        (dx, dy)
    }

    /// Upward unit normal at world `(x, y)`.
    #[inline]
    pub fn normal(&self, x: f64, y: f64) -> Vector3<f64> {
        if self.is_flat() {
            return Vector3::z();
        }
        let (gx, gy) = self.gradient(x, y);
        Vector3::new(-gx, -gy, 1.0).normalize()
    }

    /// First intersection `t > 0` of the ray with the ground, `None` for rays that never come
    /// down to it within `t_max`.
    #[inline]
    pub fn intersect(&self, origin: &Point3<f64>, dir: &Vector3<f64>, t_max: f64) -> Option<f64> {
        if self.is_flat() {
            if dir.z >= -1e-9 {
                return None;
            }
            let t = -origin.z / dir.z;
            return (t > 0.0 && t < t_max).then_some(t);
        }
        // Fixed-point iteration from the mean plane; converges for gentle slopes.
        if dir.z >= -1e-6 {
            return None;
        }
        let mut t = -origin.z / dir.z;
        for _ in 0..3 {
            let p = origin + dir * t;
            t = (self.height_m(p.x, p.y) - origin.z) / dir.z;
        }
        (t > 0.0 && t < t_max).then_some(t)
    }

    /// [`Ground::intersect`] for a row of rays `d0 + du * u`, `u = 0..t.len()`: writes the
    /// hit distance, or `f64::NAN` where the ray misses. On a heightfield the fixed-point
    /// steps run in `f32`, each step one pass over the row, so the rays' dependency chains
    /// (lookup, divide, lookup, ...) overlap instead of running one after the other.
    pub fn intersect_row(
        &self,
        origin: &Point3<f64>,
        d0: &Vector3<f64>,
        du: &Vector3<f64>,
        t_max: f64,
        t: &mut [f64],
    ) {
        if self.is_flat() {
            for (u, t) in t.iter_mut().enumerate() {
                let dz = d0.z + du.z * f64::from(u as u32);
                *t = if dz >= -1e-9 {
                    f64::NAN
                } else {
                    -origin.z / dz
                };
            }
        } else {
            // In chunks, so the steps' state stays in a few cache lines.
            const CHUNK: usize = 64;
            let f = &self.fast;
            let (ox, oy, oz) = (origin.x as f32, origin.y as f32, origin.z as f32);
            let (d0, du) = (d0.cast::<f32>(), du.cast::<f32>());
            for (c, out) in t.chunks_mut(CHUNK).enumerate() {
                let n = out.len();
                let (mut tf, mut dx, mut dy, mut dz) = (
                    [0.0f32; CHUNK],
                    [0.0f32; CHUNK],
                    [0.0f32; CHUNK],
                    [0.0f32; CHUNK],
                );
                for j in 0..n {
                    let uf = ((c * CHUNK + j) as u32) as f32;
                    (dx[j], dy[j], dz[j]) = (d0.x + du.x * uf, d0.y + du.y * uf, d0.z + du.z * uf);
                    tf[j] = if dz[j] >= -1e-6 {
                        f32::NAN
                    } else {
                        -oz / dz[j]
                    };
                }
                if tf[..n].iter().all(|t| t.is_nan()) {
                    // Sky only (rays that never come down): nothing to step.
                    out.fill(f64::NAN);
                    continue;
                }
                let (mut tx, mut ty, mut cell) = ([0.0f32; CHUNK], [0.0f32; CHUNK], [0u32; CHUNK]);
                let mut coef = [[0.0f32; CHUNK]; 4];
                for _ in 0..3 {
                    // Each step in three passes: lattice coordinates (no branches, so the
                    // compiler runs it 4 pixels at a time), the cell lookups (the only scalar
                    // part), the bilinear height and the next `t` (4 at a time again). The
                    // arithmetic is the bilinear `c0 + c1 tx + (c2 + c3 tx) ty` of the cell, as it
                    // was per pixel, operation for operation (the same bits).
                    for j in 0..n {
                        let (gx, gy, ix, iy) =
                            f.coordinates(ox + dx[j] * tf[j], oy + dy[j] * tf[j]);
                        (tx[j], ty[j]) = (gx - ix as f32, gy - iy as f32);
                        cell[j] = (iy as u32) * (f.nx as u32) + ix as u32;
                    }
                    for j in 0..n {
                        let c = f.cells[cell[j] as usize];
                        for (k, &ck) in c.iter().enumerate() {
                            coef[k][j] = ck;
                        }
                    }
                    for j in 0..n {
                        let h = coef[0][j]
                            + coef[1][j] * tx[j]
                            + (coef[2][j] + coef[3][j] * tx[j]) * ty[j];
                        // A ray that never comes down (NaN) stays NaN.
                        let next = (h - oz) / dz[j];
                        tf[j] = if tf[j].is_nan() { tf[j] } else { next };
                    }
                }
                for (o, &tf) in out.iter_mut().zip(&tf) {
                    *o = f64::from(tf);
                }
            }
        }
        for t in t.iter_mut() {
            if !(*t > 0.0 && *t < t_max) {
                *t = f64::NAN;
            }
        }
    }

    /// [`Ground::normal`] in `f32`, for the renderer's per-pixel path.
    #[inline]
    pub fn normal_f32(&self, x: f32, y: f32) -> Vector3<f32> {
        if self.is_flat() {
            return Vector3::z();
        }
        let f = &self.fast;
        let (c, tx, ty) = f.cell(x, y);
        let gx = (c[1] + c[3] * ty) * f.inv_cell;
        let gy = (c[2] + c[3] * tx) * f.inv_cell;
        let inv = 1.0 / (gx * gx + gy * gy + 1.0).sqrt();
        Vector3::new(-gx * inv, -gy * inv, inv)
    }
}

/// A straight gravel road (centre line and width).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Road {
    pub from: [f64; 2],
    pub to: [f64; 2],
    pub width_m: f64,
}

impl Road {
    /// Signed distance from the road edge (negative on the road).
    #[inline]
    pub fn edge_distance_m(&self, x: f64, y: f64) -> f64 {
        let (a, b) = (self.from, self.to);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len2 = dx * dx + dy * dy;
        let t = if len2 > 0.0 {
            (((x - a[0]) * dx + (y - a[1]) * dy) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let (ex, ey) = (x - a[0] - t * dx, y - a[1] - t * dy);
        (ex * ex + ey * ey).sqrt() - self.width_m / 2.0
    }
}

/// A log in the world.
#[derive(Clone, Debug)]
pub struct SimLog {
    pub truth: LogTruth,
    /// The solid: `a` = small end, `b` = large end.
    pub cone: TruncatedCone,
    /// Linear RGB bark colour and cut-face colour.
    pub bark_rgb: [f32; 3],
    pub end_rgb: [f32; 3],
    /// Texture offset so no two logs look alike.
    pub texture_offset: f64,
}

/// A standing tree.
#[derive(Clone, Debug)]
pub struct Tree {
    pub trunk: TruncatedCone,
    /// Crown: a cone with `a` at its base (radius) and `b` at the top (radius 0).
    pub crown: TruncatedCone,
}

/// The sun: unit direction towards it, and its strength relative to sky light.
#[derive(Clone, Copy, Debug)]
pub struct Sun {
    pub towards_sun: Vector3<f64>,
    pub strength: f64,
}

/// Everything the camera can see.
#[derive(Clone, Debug)]
pub struct World {
    pub ground: Ground,
    pub surface: Surface,
    pub road: Option<Road>,
    /// Logs still in the world, sorted by id.
    pub logs: Vec<SimLog>,
    pub trees: Vec<Tree>,
    pub sun: Sun,
    /// Increases whenever the world changes (a log removed), so renderers rebuild caches.
    pub version: u64,
}

impl World {
    /// Builds the world of `scenario` with `seed`.
    pub fn build(scenario: &Scenario, route: &RoutePath, seed: u64) -> Self {
        let ground = Ground::heightfield(
            scenario.ground.amplitude_m,
            scenario.ground.cell_m,
            80.0,
            derive_seed(seed, &[0x6E0D]),
        );
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, &[0x1065]));
        let road = scenario.road.as_ref().map(|r| Road {
            from: r.from,
            to: r.to,
            width_m: r.width_m,
        });
        let logs = place_logs(scenario, route, &ground, &mut rng);
        let mut tree_rng = ChaCha8Rng::seed_from_u64(derive_seed(seed, &[0x7EE5]));
        let trees = place_trees(
            scenario,
            route,
            road.as_ref(),
            &logs,
            &ground,
            &mut tree_rng,
        );
        let (az, el) = (scenario.sun.azimuth_rad, scenario.sun.elevation_rad);
        let sun = Sun {
            towards_sun: Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
            strength: scenario.sun.strength,
        };
        Self {
            ground,
            surface: scenario.ground.surface,
            road,
            logs,
            trees,
            sun,
            version: 0,
        }
    }

    /// The logs still in the world (truth), sorted by id.
    pub fn logs_truth(&self) -> Vec<LogTruth> {
        self.logs.iter().map(|l| l.truth).collect()
    }

    /// Removes log `id`; returns it if it was there.
    pub fn remove_log(&mut self, id: u16) -> Option<LogTruth> {
        let i = self.logs.iter().position(|l| l.truth.id == id)?;
        self.version += 1;
        Some(self.logs.remove(i).truth)
    }
}

fn uniform(rng: &mut ChaCha8Rng, range: [f64; 2]) -> f64 {
    if range[1] > range[0] {
        rng.random_range(range[0]..range[1])
    } else {
        range[0]
    }
}

/// Draws a log's length and end diameters (small, large).
fn draw_size(sizes: &LogSizes, rng: &mut ChaCha8Rng) -> (f64, f64, f64) {
    let length = uniform(rng, sizes.length_m);
    let large = uniform(rng, sizes.large_diameter_m);
    let taper = uniform(rng, sizes.taper_m_per_m);
    let small = (large - taper * length).max(sizes.min_small_diameter_m.min(large));
    (length, small, large)
}

/// One log on the ground: the cone's lowest line rests on the ground at both ends.
struct Placed {
    small_xy: [f64; 2],
    large_xy: [f64; 2],
    /// Extra height of the axis above resting on the ground (second layer).
    lift: Option<[f64; 2]>,
    d_small: f64,
    d_large: f64,
}

// One match arm per layout: splitting it would scatter the placement rules.
#[allow(clippy::too_many_lines)]
fn place_logs(
    scenario: &Scenario,
    route: &RoutePath,
    ground: &Ground,
    rng: &mut ChaCha8Rng,
) -> Vec<SimLog> {
    let sizes = &scenario.log_sizes;
    let mut placed: Vec<Placed> = Vec::new();
    let mut explicit: Vec<(Point3<f64>, Point3<f64>, f64, f64)> = Vec::new();
    match &scenario.logs {
        LogLayout::Row {
            count,
            centre,
            axis_yaw_rad,
            spacing_m,
            jitter_m,
            jitter_yaw_rad,
        } => {
            let (c, s) = (axis_yaw_rad.cos(), axis_yaw_rad.sin());
            for k in 0..*count {
                let (len, d1, d2) = draw_size(sizes, rng);
                let off = (f64::from(k) - f64::from(*count - 1) / 2.0) * spacing_m;
                let jx = rng.random_range(-1.0..=1.0) * jitter_m;
                let jy = rng.random_range(-1.0..=1.0) * jitter_m;
                let yaw = axis_yaw_rad + rng.random_range(-1.0..=1.0) * jitter_yaw_rad;
                let mid = [centre[0] - s * off + jx, centre[1] + c * off + jy];
                let (dc, ds) = (yaw.cos() * len / 2.0, yaw.sin() * len / 2.0);
                placed.push(Placed {
                    small_xy: [mid[0] + dc, mid[1] + ds],
                    large_xy: [mid[0] - dc, mid[1] - ds],
                    lift: None,
                    d_small: d1,
                    d_large: d2,
                });
            }
        }
        LogLayout::Pile {
            bottom,
            top,
            centre,
            axis_yaw_rad,
            flip_probability,
            stagger_m,
        } => {
            let (c, s) = (axis_yaw_rad.cos(), axis_yaw_rad.sin());
            let across = [-s, c];
            let mut bottom_logs: Vec<(f64, f64, f64, bool, f64)> = (0..*bottom)
                .map(|_| {
                    let (len, d1, d2) = draw_size(sizes, rng);
                    let flip = rng.random::<f64>() < *flip_probability;
                    let stagger = rng.random_range(-1.0..=1.0) * stagger_m;
                    (len, d1, d2, flip, stagger)
                })
                .collect();
            // Offsets across the pile from mid-length radii, touching.
            let mid_r: Vec<f64> = bottom_logs.iter().map(|b| (b.1 + b.2) / 4.0).collect();
            let mut offsets = Vec::with_capacity(mid_r.len());
            let mut acc = 0.0;
            for (i, r) in mid_r.iter().enumerate() {
                if i > 0 {
                    acc += mid_r[i - 1] + r + 0.002;
                }
                offsets.push(acc);
            }
            let shift = acc / 2.0;
            let mut push =
                |len: f64, d1: f64, d2: f64, flip: bool, stagger: f64, off: f64, lift| {
                    let mid = [
                        centre[0] + across[0] * off + c * stagger,
                        centre[1] + across[1] * off + s * stagger,
                    ];
                    let sign = if flip { -1.0 } else { 1.0 };
                    let (dc, ds) = (sign * c * len / 2.0, sign * s * len / 2.0);
                    placed.push(Placed {
                        small_xy: [mid[0] + dc, mid[1] + ds],
                        large_xy: [mid[0] - dc, mid[1] - ds],
                        lift,
                        d_small: d1,
                        d_large: d2,
                    });
                };
            for (b, off) in bottom_logs.iter().zip(&offsets) {
                push(b.0, b.1, b.2, b.3, b.4, off - shift, None);
            }
            // Second layer: in grooves spread across the pile, each resting on two logs.
            let grooves = bottom_logs.len().saturating_sub(1);
            let n_top = usize::from(*top).min(grooves);
            for j in 0..n_top {
                let g = if n_top == 1 {
                    grooves / 2
                } else {
                    (j * (grooves - 1)) / (n_top - 1)
                };
                let (len, d1, d2) = draw_size(sizes, rng);
                let flip = rng.random::<f64>() < *flip_probability;
                let r = (d1 + d2) / 4.0;
                let (r1, r2) = (mid_r[g], mid_r[g + 1]);
                let (y1, y2) = (offsets[g], offsets[g + 1]);
                // Circle of radius r tangent to both: centres (y1, r1) and (y2, r2).
                let (a_len, b_len) = (r1 + r, r2 + r);
                let dy = y2 - y1;
                let dz = r2 - r1;
                let dist = dy.hypot(dz);
                let along = (a_len * a_len - b_len * b_len + dist * dist) / (2.0 * dist);
                let up = (a_len * a_len - along * along).max(0.0).sqrt();
                let (ux, uz) = (dy / dist, dz / dist);
                let yc = y1 + along * ux - up * uz;
                let zc = r1 + along * uz + up * ux;
                let stagger = rng.random_range(-1.0..=1.0) * stagger_m;
                // Lift = axis height above "resting on the ground" at each end.
                let lift = [zc - d1 / 2.0, zc - d2 / 2.0];
                push(len, d1, d2, flip, stagger, yc - shift, Some(lift));
            }
            bottom_logs.clear();
        }
        LogLayout::Random {
            count,
            min,
            max,
            min_gap_m,
        } => {
            let mut segments: Vec<([f64; 2], [f64; 2], f64)> = Vec::new();
            for _ in 0..*count {
                let (len, d1, d2) = draw_size(sizes, rng);
                for _attempt in 0..2000 {
                    let mid = [
                        uniform(rng, [min[0], max[0]]),
                        uniform(rng, [min[1], max[1]]),
                    ];
                    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
                    let (dc, ds) = (yaw.cos() * len / 2.0, yaw.sin() * len / 2.0);
                    let a = [mid[0] + dc, mid[1] + ds];
                    let b = [mid[0] - dc, mid[1] - ds];
                    let r = d2 / 2.0;
                    let clear_of_logs = segments
                        .iter()
                        .all(|(p, q, rr)| segments_distance(a, b, *p, *q) > r + rr + min_gap_m);
                    let clear_of_route = route.distance_to(a) > 2.0
                        && route.distance_to(b) > 2.0
                        && route.distance_to(mid) > 2.0;
                    if clear_of_logs && clear_of_route {
                        segments.push((a, b, r));
                        placed.push(Placed {
                            small_xy: a,
                            large_xy: b,
                            lift: None,
                            d_small: d1,
                            d_large: d2,
                        });
                        break;
                    }
                }
            }
        }
        LogLayout::Explicit { logs } => {
            for l in logs {
                explicit.push((
                    Point3::from(l.small_end),
                    Point3::from(l.large_end),
                    l.small_diameter_m,
                    l.large_diameter_m,
                ));
            }
        }
    }
    for p in &placed {
        let lift = p.lift.unwrap_or([0.0, 0.0]);
        let zs = ground.height_m(p.small_xy[0], p.small_xy[1]) + p.d_small / 2.0 + lift[0];
        let zl = ground.height_m(p.large_xy[0], p.large_xy[1]) + p.d_large / 2.0 + lift[1];
        explicit.push((
            Point3::new(p.small_xy[0], p.small_xy[1], zs),
            Point3::new(p.large_xy[0], p.large_xy[1], zl),
            p.d_small,
            p.d_large,
        ));
    }
    let mut out = Vec::with_capacity(explicit.len());
    for (small_end, large_end, d1, d2) in explicit {
        let Some(cone) = TruncatedCone::new(small_end, large_end, d1 / 2.0, d2 / 2.0, true) else {
            continue;
        };
        let id = out.len() as u16 + 1;
        // Japanese cedar: reddish-brown fibrous bark; light cut faces with a reddish heart.
        let tone = rng.random_range(0.75..1.25f32);
        let red = rng.random_range(-0.03..0.03f32);
        out.push(SimLog {
            truth: LogTruth {
                id,
                small_end,
                large_end,
                small_diameter_m: d1,
                large_diameter_m: d2,
            },
            cone,
            bark_rgb: [(0.20 + red) * tone, 0.115 * tone, 0.07 * tone],
            end_rgb: [0.62 * tone.sqrt(), 0.46 * tone.sqrt(), 0.30 * tone.sqrt()],
            texture_offset: rng.random_range(0.0..512.0),
        });
    }
    out
}

/// Distance between two segments in the plane (0 if they cross).
fn segments_distance(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> f64 {
    let cross = |o: [f64; 2], p: [f64; 2], q: [f64; 2]| {
        (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])
    };
    let (d1, d2) = (cross(a, b, c), cross(a, b, d));
    let (d3, d4) = (cross(c, d, a), cross(c, d, b));
    if d1 * d2 < 0.0 && d3 * d4 < 0.0 {
        return 0.0;
    }
    segment_distance(a, c, d)
        .min(segment_distance(b, c, d))
        .min(segment_distance(c, a, b))
        .min(segment_distance(d, a, b))
}

fn place_trees(
    scenario: &Scenario,
    route: &RoutePath,
    road: Option<&Road>,
    logs: &[SimLog],
    ground: &Ground,
    rng: &mut ChaCha8Rng,
) -> Vec<Tree> {
    let spec = &scenario.trees;
    let mut trees: Vec<Tree> = Vec::new();
    let mut positions: Vec<[f64; 2]> = Vec::new();
    for _ in 0..spec.count {
        for _attempt in 0..200 {
            let p = [
                uniform(rng, [spec.min[0], spec.max[0]]),
                uniform(rng, [spec.min[1], spec.max[1]]),
            ];
            let clear_route = route.distance_to(p) > spec.clearance_m;
            let clear_road = road.is_none_or(|r| r.edge_distance_m(p[0], p[1]) > 1.0);
            let clear_logs = logs.iter().all(|l| {
                segment_distance(
                    p,
                    [l.truth.small_end.x, l.truth.small_end.y],
                    [l.truth.large_end.x, l.truth.large_end.y],
                ) > spec.clearance_m / 2.0
            });
            let clear_trees = positions
                .iter()
                .all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) > 1.5);
            if !(clear_route && clear_road && clear_logs && clear_trees) {
                continue;
            }
            let height = rng.random_range(14.0..22.0);
            let r_base = rng.random_range(0.12..0.30);
            let z0 = ground.height_m(p[0], p[1]);
            let crown_base = z0 + height * rng.random_range(0.40..0.6);
            let crown_r = rng.random_range(1.6..3.0);
            let trunk = TruncatedCone::new(
                Point3::new(p[0], p[1], z0 - 0.3),
                Point3::new(p[0], p[1], z0 + height * 0.9),
                r_base,
                r_base * 0.35,
                false,
            );
            let crown = TruncatedCone::new(
                Point3::new(p[0], p[1], crown_base),
                Point3::new(p[0], p[1], z0 + height),
                crown_r,
                0.0,
                true,
            );
            if let (Some(trunk), Some(crown)) = (trunk, crown) {
                trees.push(Tree { trunk, crown });
                positions.push(p);
            }
            break;
        }
    }
    trees
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario;

    fn world(s: &Scenario) -> World {
        World::build(s, &RoutePath::new(&s.route), s.seed)
    }

    #[test]
    fn scenarios_have_the_paper_log_counts_and_sizes() {
        for (s, n) in [
            (scenario::sparse(), 5),
            (scenario::dense(), 10),
            (scenario::unorganized(), 16),
        ] {
            let w = world(&s);
            assert_eq!(w.logs.len(), n, "{}", s.name);
            for l in &w.logs {
                let len = (l.truth.large_end - l.truth.small_end).norm();
                assert!((3.95..4.15).contains(&len), "{len}");
                assert!(l.truth.small_diameter_m >= 0.16 - 1e-9);
                assert!(l.truth.large_diameter_m <= 0.40 + 1e-9);
                assert!(l.truth.small_diameter_m <= l.truth.large_diameter_m);
                // Resting on (or above) the ground.
                let g = w.ground.height_m(l.truth.small_end.x, l.truth.small_end.y);
                assert!(l.truth.small_end.z >= g + l.truth.small_diameter_m / 2.0 - 1e-9);
            }
            let ids: Vec<u16> = w.logs.iter().map(|l| l.truth.id).collect();
            assert_eq!(ids, (1..=n as u16).collect::<Vec<_>>());
        }
    }

    #[test]
    fn dense_pile_touches_and_stacks() {
        let w = world(&scenario::dense());
        let bottom: Vec<&SimLog> = w.logs.iter().take(7).collect();
        for pair in bottom.windows(2) {
            let (a, b) = (pair[0], pair[1]);
            let gap =
                f64::midpoint(a.cone.a.y, a.cone.b().y) - f64::midpoint(b.cone.a.y, b.cone.b().y);
            let r = (a.truth.small_diameter_m
                + a.truth.large_diameter_m
                + b.truth.small_diameter_m
                + b.truth.large_diameter_m)
                / 4.0;
            assert!((gap.abs() - r).abs() < 0.01, "gap {gap}, radii {r}");
        }
        for top in &w.logs[7..] {
            assert!(top.truth.small_end.z > 0.3, "second layer above the first");
        }
    }

    #[test]
    fn same_seed_same_world_other_seed_other_world() {
        let s = scenario::unorganized();
        let (a, b) = (world(&s), world(&s));
        assert_eq!(a.logs_truth(), b.logs_truth());
        let c = World::build(&s, &RoutePath::new(&s.route), 99);
        assert_ne!(a.logs_truth(), c.logs_truth());
        assert!(a.trees.len() > 40);
    }

    #[test]
    fn heightfield_rays_land_on_the_surface() {
        let g = Ground::heightfield(0.2, 2.5, 40.0, 7);
        let o = Point3::new(0.3, -1.0, 2.0);
        for dir in [Vector3::new(0.0, 1.0, -0.4), Vector3::new(0.5, 0.2, -1.0)] {
            let t = g.intersect(&o, &dir, 1e3).unwrap();
            let p = o + dir * t;
            assert!((p.z - g.height_m(p.x, p.y)).abs() < 2e-3, "{p:?}");
        }
        assert!(g.intersect(&o, &Vector3::new(1.0, 0.0, 0.1), 1e3).is_none());
    }

    #[test]
    fn row_intersection_and_normals_match_the_f64_ones() {
        for g in [Ground::flat(), Ground::heightfield(0.18, 2.5, 80.0, 3)] {
            let o = Point3::new(12.3, -40.7, 2.1);
            let du = Vector3::new(0.0018, 0.0002, 0.0001);
            for row in 0..30 {
                let d0 = Vector3::new(-1.1, 0.9, 0.2 - 0.05 * f64::from(row));
                let mut t = vec![0.0; 1280];
                g.intersect_row(&o, &d0, &du, 400.0, &mut t);
                for (u, &tr) in t.iter().enumerate() {
                    let d = d0 + du * u as f64;
                    match g.intersect(&o, &d, 400.0) {
                        Some(te) => {
                            // The fixed-point steps amplify rounding on grazing rays (far
                            // away), so the tolerance grows with the distance.
                            let tol = 1e-4 * te.max(1.0) * (te / 10.0).max(1.0);
                            assert!((tr - te).abs() < tol, "{tr} vs {te}");
                            let p = o + d * te;
                            let (n, nf) =
                                (g.normal(p.x, p.y), g.normal_f32(p.x as f32, p.y as f32));
                            assert!((n - nf.cast::<f64>()).norm() < 1e-4);
                        }
                        // Rays that only just reach the ground within t_max may differ.
                        None => assert!(tr.is_nan() || tr > 390.0, "{tr}"),
                    }
                }
            }
        }
    }
}
