//! The renderer: one primary ray per pixel against the ground, the logs and the trees, shaded
//! with sun + sky light, sun shadows from a shadow map, procedural bark / wood / ground
//! textures; writes RGB, true depth, the instance mask and a stereo matchability map.
//!
//! Speed comes from: rays whose camera-frame z is 1 (so the hit distance *is* the depth), a
//! screen-space bounding rectangle per object (only pixels inside it test that object), an
//! analytic ray / truncated-cone test prepared per frame and row (a few multiply-adds per
//! pixel), an orthographic sun shadow map built once per world and stored in tiles (a lookup
//! per pixel instead of shadow rays; empty tiles end at a small index), precomputed noise
//! tables, a gamma table, shading in `f32` with 32-bit integer indices, the ground's shading
//! and the tone mapping as separate passes over each row (short loop bodies, so the CPU overlaps
//! neighbouring pixels), and row bands rendered on a few named threads.

use nalgebra::{Isometry3, Point3, Vector3};

use super::geometry::{ConeFan, ConeSurface, TruncatedCone, derive_seed, mix64};
use super::parallel::run_jobs;
use super::scenario::Surface;
use super::texture::{Textures, floor_i32, hash_unit};
use super::world::{Road, World};
use crate::frame::CameraIntrinsics;

/// Rays are traced up to this depth (m); beyond is sky / haze.
const FAR_M: f64 = 400.0;
const NEAR_M: f64 = 0.05;
const BAND_ROWS: usize = 8;
const SHADOW_TEXEL_M: f64 = 0.05;
/// Shadow map depth quantum along the sun direction (m).
const SHADOW_STEP_M: f64 = 0.01;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PrimKind {
    /// Index into `World::logs`.
    Log(usize),
    Trunk,
    Crown,
}

#[derive(Clone, Debug)]
struct Prim {
    cone: TruncatedCone,
    kind: PrimKind,
    shade: ConeShade,
}

type V3 = Vector3<f32>;

/// A cone in `f32`, for shading (normals and texture coordinates).
#[derive(Clone, Copy, Debug)]
struct ConeShade {
    a: V3,
    axis: V3,
    across1: V3,
    across2: V3,
    slope: f32,
    length_m: f32,
    radius_a_m: f32,
    radius_b_m: f32,
}

impl ConeShade {
    fn new(c: &TruncatedCone) -> Self {
        Self {
            a: c.a.coords.cast(),
            axis: c.axis.cast(),
            across1: c.across1.cast(),
            across2: c.across2.cast(),
            slope: ((c.radius_b_m - c.radius_a_m) / c.length_m) as f32,
            length_m: c.length_m as f32,
            radius_a_m: c.radius_a_m as f32,
            radius_b_m: c.radius_b_m as f32,
        }
    }

    /// Outward unit normal of `surface` at `p` (see [`TruncatedCone::normal_at`]).
    #[inline]
    fn normal_at(&self, p: &V3, surface: ConeSurface) -> V3 {
        match surface {
            ConeSurface::CapA => -self.axis,
            ConeSurface::CapB => self.axis,
            ConeSurface::Side => {
                let w = p - self.a;
                let q = w - self.axis * w.dot(&self.axis);
                let n = q.norm();
                if n < 1e-12 {
                    return self.across1;
                }
                (q / n - self.axis * self.slope).normalize()
            }
        }
    }
}

/// Side of a shadow map tile (texels); a power of two, so tile and texel indices are shifts.
const SHADOW_TILE: usize = 16;
/// A stored tile holds its texels plus a one-texel apron to the right and below, so the 2x2
/// filter never reads two tiles.
const SHADOW_TILE_SPAN: usize = SHADOW_TILE + 1;
const SHADOW_EMPTY: u32 = u32::MAX;

/// An orthographic depth map seen from the sun: for each texel the highest occluder along
/// the sun direction. Stored in tiles, only those with an occluder: most of the ground casts
/// nothing, so most lookups end at the small tile index (which stays in the caches).
#[derive(Clone, Debug)]
struct ShadowMap {
    /// The lookup in `f32`: texel `x = (p . e1 - min[0]) / texel_m`, `y` likewise, and a
    /// point's own depth `p . towards_sun / SHADOW_STEP_M + own_offset` in the texels' units.
    lookup: ShadowLookup,
    /// Tiles across.
    tiles_x: usize,
    /// Per tile, the offset of its `SHADOW_TILE_SPAN`^2 texels in `texels`, or `SHADOW_EMPTY`
    /// where none of them has an occluder.
    tile_offset: Vec<u32>,
    /// Highest occluder along `towards_sun`, `1 + (s - s_base) / SHADOW_STEP_M` rounded up;
    /// `0` where nothing casts a shadow. 16 bits keep the map small enough for the caches.
    texels: Vec<u16>,
}

impl ShadowMap {
    fn build(prims: &[Prim], towards_sun: Vector3<f64>) -> Self {
        let s = towards_sun.normalize();
        let helper = if s.z.abs() < 0.95 {
            Vector3::z()
        } else {
            Vector3::x()
        };
        let e1 = s.cross(&helper).normalize();
        let e2 = s.cross(&e1);
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        let mut s_max = f64::NEG_INFINITY;
        let mut s_min = f64::INFINITY;
        let boxes: Vec<[Point3<f64>; 8]> = prims.iter().map(|p| p.cone.box_corners()).collect();
        for corners in &boxes {
            for c in corners {
                let (a, b) = (c.coords.dot(&e1), c.coords.dot(&e2));
                lo = [lo[0].min(a), lo[1].min(b)];
                hi = [hi[0].max(a), hi[1].max(b)];
                s_max = s_max.max(c.coords.dot(&s));
                s_min = s_min.min(c.coords.dot(&s));
            }
        }
        if prims.is_empty() {
            return Self {
                lookup: ShadowLookup::new([&e1, &e2, &s], [0.0, 0.0], 1.0, [0, 0], 0.0),
                tiles_x: 0,
                tile_offset: Vec::new(),
                texels: Vec::new(),
            };
        }
        let mut texel_m = SHADOW_TEXEL_M;
        while ((hi[0] - lo[0]) / texel_m).max((hi[1] - lo[1]) / texel_m) > 4096.0 {
            texel_m *= 1.5;
        }
        let w = ((hi[0] - lo[0]) / texel_m).ceil() as usize + 1;
        let h = ((hi[1] - lo[1]) / texel_m).ceil() as usize + 1;
        let s_base = s_min - 1.0;
        let mut occluder = vec![0u16; w * h];
        let top = s_max + 1.0;
        let dir = -s;
        for (prim, corners) in prims.iter().zip(&boxes) {
            let (mut plo, mut phi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
            for c in corners {
                let (a, b) = (c.coords.dot(&e1), c.coords.dot(&e2));
                plo = [plo[0].min(a), plo[1].min(b)];
                phi = [phi[0].max(a), phi[1].max(b)];
            }
            let x0 = ((plo[0] - lo[0]) / texel_m).floor().max(0.0) as usize;
            let x1 = (((phi[0] - lo[0]) / texel_m).ceil() as usize).min(w - 1);
            let y0 = ((plo[1] - lo[1]) / texel_m).floor().max(0.0) as usize;
            let y1 = (((phi[1] - lo[1]) / texel_m).ceil() as usize).min(h - 1);
            for y in y0..=y1 {
                let b = lo[1] + y as f64 * texel_m;
                for x in x0..=x1 {
                    let a = lo[0] + x as f64 * texel_m;
                    let origin = Point3::from(e1 * a + e2 * b + s * top);
                    if let Some((t, _)) = prim.cone.intersect(&origin, &dir, 0.0, f64::INFINITY) {
                        let q = (((top - t) - s_base) / SHADOW_STEP_M).ceil() + 1.0;
                        let o = &mut occluder[y * w + x];
                        *o = (*o).max(q.clamp(1.0, 65535.0) as u16);
                    }
                }
            }
        }
        let (tiles_x, tile_offset, texels) = Self::tile(&occluder, w, h);
        Self {
            lookup: ShadowLookup::new([&e1, &e2, &s], lo, texel_m, [w, h], s_base),
            tiles_x,
            tile_offset,
            texels,
        }
    }

    /// Splits a dense `w * h` map into tiles with aprons, keeping only those with an occluder.
    fn tile(occluder: &[u16], w: usize, h: usize) -> (usize, Vec<u32>, Vec<u16>) {
        // Lookups read texels (ix, iy) .. (ix + 1, iy + 1) with ix < w - 1, iy < h - 1.
        let tiles_x = (w.saturating_sub(1)).div_ceil(SHADOW_TILE);
        let tiles_y = (h.saturating_sub(1)).div_ceil(SHADOW_TILE);
        let mut tile_offset = vec![SHADOW_EMPTY; tiles_x * tiles_y];
        let mut texels = Vec::new();
        let mut tile = [0u16; SHADOW_TILE_SPAN * SHADOW_TILE_SPAN];
        for ty in 0..tiles_y {
            for tx in 0..tiles_x {
                tile.fill(0);
                let mut any = false;
                for ly in 0..SHADOW_TILE_SPAN {
                    let y = ty * SHADOW_TILE + ly;
                    if y >= h {
                        break;
                    }
                    for lx in 0..SHADOW_TILE_SPAN {
                        let x = tx * SHADOW_TILE + lx;
                        if x >= w {
                            break;
                        }
                        let o = occluder[y * w + x];
                        tile[ly * SHADOW_TILE_SPAN + lx] = o;
                        any |= o != 0;
                    }
                }
                if any {
                    tile_offset[ty * tiles_x + tx] = texels.len() as u32;
                    texels.extend_from_slice(&tile);
                }
            }
        }
        (tiles_x, tile_offset, texels)
    }

    /// Fraction (0..=1) of sun light reaching `p`.
    #[inline]
    fn light(&self, p: &V3) -> f32 {
        let l = &self.lookup;
        let x = (p.dot(&l.e1) - l.min[0]) * l.inv_texel;
        let y = (p.dot(&l.e2) - l.min[1]) * l.inv_texel;
        // Written so that NaN is outside too.
        if !(x >= 0.0 && y >= 0.0 && x < l.x_max && y < l.y_max) {
            return 1.0;
        }
        // 2x2 percentage-closer filtering (soft, unjagged edges) inside one tile.
        let (fx, fy) = (floor_i32(x), floor_i32(y));
        let (ix, iy) = (fx as usize, fy as usize);
        let offset = self.tile_offset[(iy / SHADOW_TILE) * self.tiles_x + ix / SHADOW_TILE];
        if offset == SHADOW_EMPTY {
            // No occluder in any of the four texels: fully lit, as the filter would say.
            return 1.0;
        }
        let (tx, ty) = (x - fx as f32, y - fy as f32);
        // At least 0, so that an empty texel (0) never shadows: a point further from the sun
        // than every occluder is lit.
        let own = (p.dot(&l.towards_sun) * (1.0 / SHADOW_STEP_M as f32) + l.own_offset).max(0.0);
        let i = offset as usize + (iy % SHADOW_TILE) * SHADOW_TILE_SPAN + ix % SHADOW_TILE;
        let lit = |j: usize| {
            if f32::from(self.texels[j]) > own {
                0.0f32
            } else {
                1.0
            }
        };
        let span = SHADOW_TILE_SPAN;
        let (a, b, c, d) = (lit(i), lit(i + 1), lit(i + span), lit(i + span + 1));
        let top = a + (b - a) * tx;
        let bottom = c + (d - c) * tx;
        top + (bottom - top) * ty
    }
}

#[derive(Clone, Debug)]
struct ShadowLookup {
    e1: V3,
    e2: V3,
    towards_sun: V3,
    min: [f32; 2],
    inv_texel: f32,
    /// Lookups need `x < x_max`, `y < y_max` (the 2x2 filter reads one texel further).
    x_max: f32,
    y_max: f32,
    own_offset: f32,
}

impl ShadowLookup {
    /// `basis`: `e1`, `e2`, `towards_sun`; `size`: texels across and down.
    fn new(
        basis: [&Vector3<f64>; 3],
        min: [f64; 2],
        texel_m: f64,
        size: [usize; 2],
        s_base: f64,
    ) -> Self {
        Self {
            e1: basis[0].cast(),
            e2: basis[1].cast(),
            towards_sun: basis[2].cast(),
            min: [min[0] as f32, min[1] as f32],
            inv_texel: (1.0 / texel_m) as f32,
            x_max: size[0] as f32 - 1.0,
            y_max: size[1] as f32 - 1.0,
            own_offset: ((0.04 - s_base) / SHADOW_STEP_M + 1.0) as f32,
        }
    }
}

/// The renderable form of a world (objects + shadow map); rebuild when `World::version` moves.
#[derive(Clone, Debug)]
pub struct Scene {
    prims: Vec<Prim>,
    shadow: ShadowMap,
    /// The world version this scene was built from.
    pub version: u64,
}

impl Scene {
    pub fn new(world: &World) -> Self {
        let mut prims = Vec::with_capacity(world.logs.len() + 2 * world.trees.len());
        for (i, log) in world.logs.iter().enumerate() {
            prims.push(Prim {
                cone: log.cone,
                kind: PrimKind::Log(i),
                shade: ConeShade::new(&log.cone),
            });
        }
        for tree in &world.trees {
            prims.push(Prim {
                cone: tree.trunk,
                kind: PrimKind::Trunk,
                shade: ConeShade::new(&tree.trunk),
            });
            prims.push(Prim {
                cone: tree.crown,
                kind: PrimKind::Crown,
                shade: ConeShade::new(&tree.crown),
            });
        }
        let shadow = ShadowMap::build(&prims, world.sun.towards_sun);
        Self {
            prims,
            shadow,
            version: world.version,
        }
    }
}

/// The renderer's outputs for one frame (buffers reused between frames).
#[derive(Clone, Debug, Default)]
pub struct RenderBuffers {
    /// 8-bit sRGB, `w * h * 3`.
    pub rgb: Vec<u8>,
    /// True depth along the optical axis (m), `0` = sky.
    pub depth_true_m: Vec<f32>,
    /// Log id per pixel, `0` = not a log.
    pub mask: Vec<u16>,
    /// How well stereo matching works here: texture contrast times light, 0..=255.
    pub matchability: Vec<u8>,
}

impl RenderBuffers {
    /// Sizes the buffers for `n` pixels. A buffer a frame took away (see
    /// `SimSource::render_frame`) comes back as a fresh zeroed allocation (`calloc`, which
    /// skips the zeroing for fresh pages); every pixel is written by the render anyway.
    fn resize(&mut self, n: usize) {
        fn fit<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
            if v.is_empty() {
                *v = vec![T::default(); n];
            } else {
                v.resize(n, T::default());
            }
        }
        fit(&mut self.rgb, n * 3);
        fit(&mut self.depth_true_m, n);
        fit(&mut self.mask, n);
        fit(&mut self.matchability, n);
    }
}

/// Exposed linear radiance -> filmic roll-off `y / (1 + y)`, `y = x (1 + x/4)` -> 8-bit sRGB,
/// through a two-segment table (fine steps below 1 where the darks are).
struct Gamma {
    low: Vec<u8>,
    high: Vec<u8>,
}

const GAMMA_LOW: usize = 4096;
const GAMMA_HIGH: usize = 1024;
const GAMMA_HIGH_MAX: f32 = 16.0;

impl Gamma {
    fn new() -> Self {
        let curve = |x: f64| {
            let y = x * (1.0 + 0.25 * x);
            let t = y / (1.0 + y);
            let s = if t <= 0.003_130_8 {
                12.92 * t
            } else {
                1.055 * t.powf(1.0 / 2.4) - 0.055
            };
            (s * 255.0).round().clamp(0.0, 255.0) as u8
        };
        let low = (0..GAMMA_LOW)
            .map(|i| curve(i as f64 / GAMMA_LOW as f64))
            .collect();
        let high = (0..GAMMA_HIGH)
            .map(|i| curve(1.0 + i as f64 / GAMMA_HIGH as f64 * f64::from(GAMMA_HIGH_MAX - 1.0)))
            .collect();
        Self { low, high }
    }

    #[inline]
    fn encode(&self, x: f32) -> u8 {
        // Both indices are >= 0 (floor_i32 of a non-negative number).
        if x < 1.0 {
            self.low[floor_i32(x.max(0.0) * GAMMA_LOW as f32) as usize]
        } else {
            let j = floor_i32((x - 1.0) * (GAMMA_HIGH as f32 / (GAMMA_HIGH_MAX - 1.0)));
            self.high[j.min(GAMMA_HIGH as i32 - 1) as usize]
        }
    }
}

/// The frame renderer (textures + tables; cheap to share).
pub struct Renderer {
    textures: Textures,
    gamma: Gamma,
    /// Worker threads per frame (results do not depend on it).
    pub threads: usize,
}

const SUN_RGB: [f32; 3] = [1.0, 0.93, 0.80];
const SKY_LIGHT_RGB: [f32; 3] = [0.30, 0.36, 0.46];
const HAZE_RGB: [f32; 3] = [0.62, 0.68, 0.76];

/// Shading result for one pixel.
struct Shade {
    rgb: [f32; 3],
    matchability: f32,
}

impl Renderer {
    pub fn new(textures: Textures, threads: usize) -> Self {
        Self {
            textures,
            gamma: Gamma::new(),
            threads: threads.max(1),
        }
    }

    pub fn textures(&self) -> &Textures {
        &self.textures
    }

    /// Renders one frame seen from `world_from_camera`.
    pub fn render(
        &self,
        world: &World,
        scene: &Scene,
        intrinsics: &CameraIntrinsics,
        world_from_camera: &Isometry3<f64>,
        frame_seed: u64,
        out: &mut RenderBuffers,
    ) {
        let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
        out.resize(w * h);
        if w == 0 || h == 0 {
            return;
        }
        let camera_from_world = world_from_camera.inverse();
        let rects: Vec<Option<[usize; 4]>> = scene
            .prims
            .iter()
            .map(|p| screen_rect(&p.cone, &camera_from_world, intrinsics))
            .collect();
        let origin = Point3::from(world_from_camera.translation.vector);
        let fans: Vec<ConeFan> = scene.prims.iter().map(|p| p.cone.fan(&origin)).collect();
        let exposure = 1.25 * (1.0 + 0.08 * (hash_unit(mix64(frame_seed ^ 0xE7)) - 0.5));
        // Vignetting 1 - 0.18 r^2, split into row and column parts.
        let vig_u: Vec<f32> = (0..w)
            .map(|u| {
                let nu = (u as f64 - intrinsics.cx) / intrinsics.cx.max(1.0);
                (0.18 * nu * nu) as f32
            })
            .collect();
        let ctx = FrameCtx {
            world,
            scene,
            intrinsics,
            world_from_camera,
            rects: &rects,
            fans: &fans,
            vig_u: &vig_u,
            origin: origin.coords.cast(),
            towards_sun: world.sun.towards_sun.cast(),
            sun_strength: world.sun.strength as f32,
            road: world.road.as_ref().map(RoadF32::new),
            frame_seed,
            exposure,
        };
        let band = BAND_ROWS * w;
        let jobs: Vec<_> = out
            .rgb
            .chunks_mut(band * 3)
            .zip(out.depth_true_m.chunks_mut(band))
            .zip(out.mask.chunks_mut(band))
            .zip(out.matchability.chunks_mut(band))
            .enumerate()
            .map(|(i, (((rgb, depth), mask), matchability))| BandJob {
                band: i,
                rgb,
                depth,
                mask,
                matchability,
            })
            .collect();
        run_jobs(jobs, self.threads, |mut job| {
            self.render_band(&ctx, &mut job);
        });
    }

    // One row after another, each row's passes in order; split up, the row state would have to
    // travel between functions.
    #[allow(clippy::too_many_lines)]
    fn render_band(&self, ctx: &FrameCtx<'_>, job: &mut BandJob<'_>) {
        let k = ctx.intrinsics;
        let w = k.width as usize;
        let v0 = job.band * BAND_ROWS;
        let rows = job.depth.len() / w;
        let rot = ctx.world_from_camera.rotation;
        let origin = Point3::from(ctx.world_from_camera.translation.vector);
        let du = rot * Vector3::new(1.0 / k.fx, 0.0, 0.0);
        let du_f: V3 = du.cast();
        // Objects whose rectangle meets this band.
        let band_prims: Vec<(usize, [usize; 4])> = ctx
            .rects
            .iter()
            .enumerate()
            .filter_map(|(i, r)| r.map(|r| (i, r)))
            .filter(|(_, r)| r[3] >= v0 && r[1] < v0 + rows)
            .collect();
        let mut t_best = vec![0.0f64; w];
        let mut hit = vec![HIT_SKY; w];
        let mut surface = vec![ConeSurface::Side; w];
        let mut ground: Vec<GroundPx> = Vec::with_capacity(w);
        let mut linear = vec![[0.0f32; 3]; w];
        for r in 0..rows {
            let v = v0 + r;
            let row_dir0 = rot * Vector3::new(-k.cx / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
            let nv = (v as f64 - k.cy) / k.cy.max(1.0);
            let vig_row = (1.0 - 0.18 * nv * nv) as f32;
            ctx.world
                .ground
                .intersect_row(&origin, &row_dir0, &du, FAR_M, &mut t_best);
            for (t, hit) in t_best.iter_mut().zip(hit.iter_mut()) {
                if t.is_nan() {
                    *t = FAR_M;
                    *hit = HIT_SKY;
                } else {
                    *hit = HIT_GROUND;
                }
            }
            for &(pi, rect) in &band_prims {
                if v < rect[1] || v > rect[3] {
                    continue;
                }
                let cone = ctx.fans[pi].row(&row_dir0, &du);
                for u in rect[0]..=rect[2] {
                    if let Some((t, s)) = cone.intersect(f64::from(u as u32), NEAR_M, t_best[u]) {
                        t_best[u] = t;
                        hit[u] = pi as u32;
                        surface[u] = s;
                    }
                }
            }
            let row_off = r * w;
            let d0: V3 = row_dir0.cast();
            let pixel0 = (v * w) as u64;
            // The ground's shading in passes over the row (normals, albedo, shadow), each
            // with a short loop body, so the CPU overlaps neighbouring pixels' long latency
            // chains (square roots, divisions, table loads) instead of running one pixel's
            // whole shading after another's.
            ground.clear();
            ground.extend((0..w).filter(|&u| hit[u] == HIT_GROUND).map(|u| {
                let d = d0 + du_f * (u as u32) as f32;
                GroundPx {
                    p: ctx.origin + d * (t_best[u] as f32),
                    ..GroundPx::default()
                }
            }));
            for g in &mut ground {
                g.n = ctx.world.ground.normal_f32(g.p.x, g.p.y);
            }
            for g in &mut ground {
                (g.albedo, g.texture) = self.ground_albedo(ctx, g.p.x, g.p.y);
            }
            for g in &mut ground {
                g.lit = Self::sun_visible(ctx, &g.p, &g.n);
            }
            let mut next_ground = ground.iter();
            for u in 0..w {
                let d = d0 + du_f * (u as u32) as f32;
                let i = row_off + u;
                let (shade, depth, id) = if hit[u] == HIT_SKY {
                    (self.sky(ctx, &d), 0.0, 0)
                } else {
                    let t = t_best[u] as f32;
                    let p = ctx.origin + d * t;
                    let (mut shade, id) = if hit[u] == HIT_GROUND {
                        // Every ground pixel of the row is in `ground`, in column order.
                        let g = next_ground.next().unwrap_or(&GROUND_PX_UNSEEN);
                        let (rgb, light) = Self::light_with(ctx, &g.n, g.albedo, g.lit);
                        (
                            Shade {
                                rgb,
                                matchability: g.texture * light,
                            },
                            0,
                        )
                    } else {
                        let prim = &ctx.scene.prims[hit[u] as usize];
                        self.object(ctx, prim, &p, surface[u])
                    };
                    // Aerial perspective.
                    let dist = t * d.norm();
                    let haze = dist / (dist + 220.0);
                    for (c, hz) in shade.rgb.iter_mut().zip(HAZE_RGB) {
                        *c += (hz - *c) * haze;
                    }
                    shade.matchability *= 1.0 - haze;
                    (shade, t, id)
                };
                job.depth[i] = depth;
                job.mask[i] = id;
                job.matchability[i] = (shade.matchability.clamp(0.0, 1.0) * 255.0) as u8;
                linear[u] = shade.rgb;
            }
            // Exposure, vignetting, filmic roll-off + gamma (one table), sensor noise: a pass
            // of its own (independent pixels, short body).
            let row_rgb = &mut job.rgb[row_off * 3..(row_off + w) * 3];
            for (u, (px, lin)) in row_rgb.chunks_exact_mut(3).zip(&linear).enumerate() {
                let gain = ctx.exposure * (vig_row - ctx.vig_u[u]);
                let hsh = mix64(ctx.frame_seed ^ (pixel0 + u as u64).wrapping_mul(0x9E37_79B9));
                for (c, (out, &lin)) in px.iter_mut().zip(lin).enumerate() {
                    let noise = ((hsh >> (c * 16)) & 7) as i16 - 3;
                    *out = (i16::from(self.gamma.encode(lin * gain)) + noise).clamp(0, 255) as u8;
                }
            }
        }
    }

    fn sky(&self, ctx: &FrameCtx<'_>, d: &V3) -> Shade {
        let n = d * (1.0 / d.norm());
        let e = n.z.max(0.0);
        let t = e.sqrt();
        let horizon = [0.80f32, 0.85, 0.92];
        let zenith = [0.25f32, 0.42, 0.80];
        let mut rgb = [0.0f32; 3];
        for c in 0..3 {
            rgb[c] = horizon[c] + (zenith[c] - horizon[c]) * t;
        }
        // Clouds on a plane above.
        if n.z > 0.02 {
            let s = 60.0 / (n.z + 0.1);
            let cloud = self.textures.patches.sample_f32(n.x * s, n.y * s);
            let c = ((cloud - 0.55) * 3.0).clamp(0.0, 1.0);
            for v in &mut rgb {
                *v += (0.95 - *v) * c;
            }
        }
        // Sun glow.
        let glow = n.dot(&ctx.towards_sun).max(0.0).powi(64);
        for v in &mut rgb {
            *v = (*v + glow) * 1.1;
        }
        Shade {
            rgb,
            matchability: 0.0,
        }
    }

    // Inlined always: as a call it returned its result through memory, and the reloads right
    // after the call were the hottest instructions of the frame in a profile.
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn light(ctx: &FrameCtx<'_>, p: &V3, n: &V3, albedo: [f32; 3]) -> ([f32; 3], f32) {
        Self::light_with(ctx, n, albedo, Self::sun_visible(ctx, p, n))
    }

    /// Fraction of the sun's light reaching a point `p` with normal `n` (0 facing away).
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn sun_visible(ctx: &FrameCtx<'_>, p: &V3, n: &V3) -> f32 {
        if n.dot(&ctx.towards_sun) > 0.0 {
            ctx.scene.shadow.light(&(p + n * 0.03))
        } else {
            0.0
        }
    }

    /// [`Renderer::light`] with the sun's visibility `lit` known.
    #[allow(clippy::inline_always)]
    #[inline(always)]
    fn light_with(ctx: &FrameCtx<'_>, n: &V3, albedo: [f32; 3], lit: f32) -> ([f32; 3], f32) {
        let cos = n.dot(&ctx.towards_sun).max(0.0);
        let direct = cos * lit * ctx.sun_strength;
        let sky = 0.55 + 0.45 * n.z;
        let mut rgb = [0.0f32; 3];
        for c in 0..3 {
            rgb[c] = albedo[c] * (SUN_RGB[c] * direct + SKY_LIGHT_RGB[c] * sky * 1.6);
        }
        // Stereo matching works worse in the dark (noise swamps the texture).
        let brightness = (direct + 0.6 * sky).min(1.5) / 1.5;
        (rgb, 0.35 + 0.65 * brightness)
    }

    /// The ground's albedo and texture contrast at world `(x, y)`.
    #[inline]
    fn ground_albedo(&self, ctx: &FrameCtx<'_>, x: f32, y: f32) -> ([f32; 3], f32) {
        let tex = &self.textures;
        let patch = tex.patches.sample_f32(x * 42.0, y * 42.0);
        let grain = tex.grain.sample_nearest_f32(x * 300.0, y * 300.0);
        let on_road = ctx
            .road
            .as_ref()
            .is_some_and(|r| r.edge_distance_m(x, y) + (patch - 0.5) * 0.7 < 0.0);
        let (albedo, texture) = if on_road {
            let fine = tex.grain.sample_f32(x * 90.0, y * 90.0);
            let g = 0.5 + 0.8 * grain * (fine * 0.6 + 0.4);
            let tone = 0.8 + 0.4 * patch;
            ([0.29 * g * tone, 0.275 * g * tone, 0.25 * g * tone], 0.95)
        } else {
            match ctx.world.surface {
                Surface::Soil => {
                    let g = 0.75 + 0.5 * grain;
                    let tone = 0.65 + 0.7 * patch;
                    let grass = ((patch - 0.62) * 5.0).clamp(0.0, 1.0);
                    let soil = [0.25 * tone, 0.20 * tone, 0.15 * tone];
                    let green = [0.13, 0.19, 0.07];
                    (
                        [
                            g * (soil[0] + (green[0] - soil[0]) * grass),
                            g * (soil[1] + (green[1] - soil[1]) * grass),
                            g * (soil[2] + (green[2] - soil[2]) * grass),
                        ],
                        0.55,
                    )
                }
                Surface::Forest => {
                    let g = 0.45 + 1.0 * grain;
                    let moss_patch = tex.patches.sample_f32(x * 17.0 + 200.0, y * 17.0);
                    let moss = ((moss_patch - 0.58) * 4.0).clamp(0.0, 1.0);
                    let tone = 0.7 + 0.6 * patch;
                    let litter = [0.24 * tone, 0.16 * tone, 0.095 * tone];
                    let green = [0.12, 0.19, 0.06];
                    (
                        [
                            g * (litter[0] + (green[0] - litter[0]) * moss),
                            g * (litter[1] + (green[1] - litter[1]) * moss),
                            g * (litter[2] + (green[2] - litter[2]) * moss),
                        ],
                        0.8,
                    )
                }
            }
        };
        (albedo, texture)
    }

    fn object(
        &self,
        ctx: &FrameCtx<'_>,
        prim: &Prim,
        p: &V3,
        surface: ConeSurface,
    ) -> (Shade, u16) {
        const AROUND: f32 = 512.0 / std::f32::consts::TAU;
        let tex = &self.textures;
        let cone = &prim.shade;
        let n = cone.normal_at(p, surface);
        let w = p - cone.a;
        let h = w.dot(&cone.axis);
        let (albedo, texture, id) = match prim.kind {
            PrimKind::Log(i) => {
                let log = &ctx.world.logs[i];
                let off = log.texture_offset as f32;
                match surface {
                    ConeSurface::Side => {
                        let q = w - cone.axis * h;
                        let theta = q.dot(&cone.across2).atan2(q.dot(&cone.across1));
                        let around = theta * AROUND;
                        let fibre = tex.grain.sample_f32(around, h * 40.0 + off);
                        let patch = tex.patches.sample_f32(around * 0.25 + off, h * 12.0);
                        let g = 0.4 + 0.95 * fibre;
                        let tone = 0.8 + 0.4 * patch;
                        // Bark knocked off here and there shows light wood.
                        let bare = ((patch - 0.82) * 12.0).clamp(0.0, 1.0);
                        let b = log.bark_rgb;
                        let wood = [0.50, 0.37, 0.25];
                        let mut a = [0.0f32; 3];
                        for c in 0..3 {
                            a[c] = (b[c] * g * tone)
                                + (wood[c] * (0.85 + 0.3 * fibre) - b[c] * g * tone) * bare;
                        }
                        (a, 0.85, log.truth.id)
                    }
                    ConeSurface::CapA | ConeSurface::CapB => {
                        let (centre_h, r_cap) = if surface == ConeSurface::CapA {
                            (0.0, cone.radius_a_m)
                        } else {
                            (cone.length_m, cone.radius_b_m)
                        };
                        let q = w - cone.axis * centre_h;
                        let rho = q.norm();
                        let rel = rho / r_cap.max(1e-6);
                        let wobble = tex.patches.sample_f32(
                            q.dot(&cone.across1) * 300.0 + off,
                            q.dot(&cone.across2) * 300.0,
                        );
                        let ring = 0.5
                            + 0.5 * (rho * (160.0 * std::f32::consts::TAU) + wobble * 6.0).sin();
                        let e = log.end_rgb;
                        let heart = if rel < 0.6 {
                            [1.0, 0.72, 0.62]
                        } else {
                            [1.0, 1.0, 1.0]
                        };
                        let mut a = [0.0f32; 3];
                        for c in 0..3 {
                            a[c] = e[c] * heart[c] * (0.82 + 0.18 * ring) * (0.9 + 0.2 * wobble);
                        }
                        if rel > 0.93 {
                            a = log.bark_rgb;
                        }
                        (a, 0.3, log.truth.id)
                    }
                }
            }
            PrimKind::Trunk => {
                let q = w - cone.axis * h;
                let theta = q.dot(&cone.across2).atan2(q.dot(&cone.across1));
                let around = theta * AROUND;
                let g = 0.45 + 0.9 * tex.grain.sample_f32(around, h * 30.0 + p.x * 7.0);
                ([0.21 * g, 0.165 * g, 0.13 * g], 0.8, 0)
            }
            PrimKind::Crown => {
                let g = 0.35
                    + 1.0
                        * tex
                            .grain
                            .sample_f32(p.x * 60.0 + p.z * 20.0, p.y * 60.0 + p.z * 20.0);
                let tone = 0.7 + 0.6 * tex.patches.sample_f32(p.x * 20.0, p.y * 20.0 + p.z * 9.0);
                (
                    [0.055 * g * tone, 0.10 * g * tone, 0.045 * g * tone],
                    0.5,
                    0,
                )
            }
        };
        let (rgb, light) = Self::light(ctx, p, &n, albedo);
        (
            Shade {
                rgb,
                matchability: texture * light,
            },
            id,
        )
    }
}

/// A ground pixel of the row being shaded, between the shading passes.
#[derive(Clone, Copy, Debug, Default)]
struct GroundPx {
    p: V3,
    n: V3,
    albedo: [f32; 3],
    texture: f32,
    lit: f32,
}

/// Never read in practice (every ground pixel of a row is in the row's list); black if it were.
const GROUND_PX_UNSEEN: GroundPx = GroundPx {
    p: V3::new(0.0, 0.0, 0.0),
    n: V3::new(0.0, 0.0, 1.0),
    albedo: [0.0; 3],
    texture: 0.0,
    lit: 0.0,
};

const HIT_SKY: u32 = u32::MAX;
const HIT_GROUND: u32 = u32::MAX - 1;

struct FrameCtx<'a> {
    world: &'a World,
    scene: &'a Scene,
    intrinsics: &'a CameraIntrinsics,
    world_from_camera: &'a Isometry3<f64>,
    rects: &'a [Option<[usize; 4]>],
    /// Per object, its ray test prepared for this frame's camera position.
    fans: &'a [ConeFan],
    /// The column part of the vignetting.
    vig_u: &'a [f32],
    /// Camera position, sun direction, sun strength and road in `f32` for shading.
    origin: V3,
    towards_sun: V3,
    sun_strength: f32,
    road: Option<RoadF32>,
    frame_seed: u64,
    exposure: f32,
}

/// [`Road`] in `f32` with its direction normalised once.
#[derive(Clone, Copy, Debug)]
struct RoadF32 {
    from: [f32; 2],
    /// Unit direction (zero for a zero-length road) and length.
    dir: [f32; 2],
    len_m: f32,
    half_width_m: f32,
}

impl RoadF32 {
    fn new(r: &Road) -> Self {
        let (dx, dy) = (r.to[0] - r.from[0], r.to[1] - r.from[1]);
        let len = (dx * dx + dy * dy).sqrt();
        let dir = if len > 0.0 {
            [(dx / len) as f32, (dy / len) as f32]
        } else {
            [0.0, 0.0]
        };
        Self {
            from: [r.from[0] as f32, r.from[1] as f32],
            dir,
            len_m: len as f32,
            half_width_m: (r.width_m / 2.0) as f32,
        }
    }

    /// Signed distance from the road edge (negative on the road), as [`Road::edge_distance_m`].
    #[inline]
    fn edge_distance_m(&self, x: f32, y: f32) -> f32 {
        let (rx, ry) = (x - self.from[0], y - self.from[1]);
        let along = (rx * self.dir[0] + ry * self.dir[1]).clamp(0.0, self.len_m);
        let (ex, ey) = (rx - self.dir[0] * along, ry - self.dir[1] * along);
        (ex * ex + ey * ey).sqrt() - self.half_width_m
    }
}

struct BandJob<'a> {
    band: usize,
    rgb: &'a mut [u8],
    depth: &'a mut [f32],
    mask: &'a mut [u16],
    matchability: &'a mut [u8],
}

/// The pixel rectangle `[u0, v0, u1, v1]` (inclusive) that can contain `cone`, or `None` when
/// it is behind the camera or off screen.
fn screen_rect(
    cone: &TruncatedCone,
    camera_from_world: &Isometry3<f64>,
    k: &CameraIntrinsics,
) -> Option<[usize; 4]> {
    let (w, h) = (f64::from(k.width), f64::from(k.height));
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let corners = cone.box_corners().map(|c| camera_from_world * c);
    let mut add = |p: &Point3<f64>| {
        let (u, v) = (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy);
        lo = [lo[0].min(u), lo[1].min(v)];
        hi = [hi[0].max(u), hi[1].max(v)];
    };
    let mut in_front = 0;
    for c in &corners {
        if c.z >= NEAR_M {
            in_front += 1;
            add(c);
        }
    }
    if in_front == 0 {
        return None;
    }
    if in_front < 8 {
        // Straddles the near plane: the clipped box's outline also has the points where its
        // 12 edges cross that plane.
        for i in 0..8usize {
            for bit in [1usize, 2, 4] {
                let j = i ^ bit;
                if j < i {
                    continue;
                }
                let (a, b) = (corners[i], corners[j]);
                if (a.z >= NEAR_M) != (b.z >= NEAR_M) {
                    let t = (NEAR_M - a.z) / (b.z - a.z);
                    let mut p = a + (b - a) * t;
                    p.z = NEAR_M;
                    add(&p);
                }
            }
        }
    }
    if hi[0] < 0.0 || hi[1] < 0.0 || lo[0] > w - 1.0 || lo[1] > h - 1.0 {
        return None;
    }
    let u0 = (lo[0] - 1.0).floor().max(0.0) as usize;
    let v0 = (lo[1] - 1.0).floor().max(0.0) as usize;
    let u1 = ((hi[0] + 1.0).ceil().min(w - 1.0)) as usize;
    let v1 = ((hi[1] + 1.0).ceil().min(h - 1.0)) as usize;
    Some([u0, v0, u1, v1])
}

/// A per-frame seed.
pub fn frame_seed(seed: u64, frame: u64) -> u64 {
    derive_seed(seed, &[0xF4A3, frame])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario::{self, LogLayout, LogSpec, Scenario};
    use crate::sim::trajectory::RoutePath;
    use nalgebra::{Translation3, UnitQuaternion};

    fn intr() -> CameraIntrinsics {
        CameraIntrinsics {
            width: 320,
            height: 180,
            fx: 132.5,
            fy: 132.5,
            cx: 160.0,
            cy: 90.0,
        }
    }

    /// A camera at (0, -4, 1.5) looking along +y, level.
    fn camera() -> Isometry3<f64> {
        let r = nalgebra::Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -1.0, 0.0);
        Isometry3::from_parts(
            Translation3::new(0.0, -4.0, 1.5),
            UnitQuaternion::from_matrix(&r),
        )
    }

    fn one_log_world() -> World {
        let mut s: Scenario = scenario::sparse();
        s.logs = LogLayout::Explicit {
            logs: vec![LogSpec {
                small_end: [-2.0, 0.0, 0.15],
                large_end: [2.0, 0.0, 0.2],
                small_diameter_m: 0.3,
                large_diameter_m: 0.4,
            }],
        };
        s.trees.count = 0;
        s.road = None;
        s.ground.amplitude_m = 0.0;
        World::build(&s, &RoutePath::new(&s.route), 1)
    }

    #[test]
    fn depth_and_mask_agree_with_the_geometry() {
        let world = one_log_world();
        let scene = Scene::new(&world);
        let r = Renderer::new(Textures::new(1), 2);
        let k = intr();
        let mut out = RenderBuffers::default();
        r.render(&world, &scene, &k, &camera(), 1, &mut out);
        let w = k.width as usize;
        // The optical axis (pixel (160, 90)) points at the log's centre (y = 0, z = 1.5)?
        // No: horizontal at 1.5 m passes above the log; the log lies below the centre row.
        let mut log_pixels = 0;
        for (i, &id) in out.mask.iter().enumerate() {
            if id == 1 {
                log_pixels += 1;
                let z = out.depth_true_m[i];
                assert!((3.7..4.3).contains(&z), "log depth {z}");
            }
        }
        assert!(log_pixels > 200, "{log_pixels}");
        // Ground below the log: depth from the flat-ground formula z = 1.5 / tan(angle).
        let v = 170usize;
        let u = 40usize;
        let z = f64::from(out.depth_true_m[v * w + u]);
        let expected = 1.5 * k.fy / (v as f64 - k.cy);
        assert!((z - expected).abs() < 1e-3, "{z} vs {expected}");
        // Sky above the horizon.
        assert!(out.depth_true_m[5 * w + 100] <= 0.0);
        assert_eq!(out.mask[5 * w + 100], 0);
    }

    #[test]
    fn rendering_is_deterministic_and_thread_independent() {
        let s = scenario::unorganized();
        let world = World::build(&s, &RoutePath::new(&s.route), 3);
        let scene = Scene::new(&world);
        let k = intr();
        let pose = camera();
        let mut a = RenderBuffers::default();
        let mut b = RenderBuffers::default();
        Renderer::new(Textures::new(3), 1).render(&world, &scene, &k, &pose, 5, &mut a);
        Renderer::new(Textures::new(3), 3).render(&world, &scene, &k, &pose, 5, &mut b);
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.depth_true_m, b.depth_true_m);
        assert_eq!(a.mask, b.mask);
    }

    #[test]
    fn a_log_casts_a_shadow_on_the_ground() {
        let world = one_log_world();
        let scene = Scene::new(&world);
        let sun = world.sun.towards_sun;
        // A ground point right "behind" the log's centre as seen from the sun.
        let centre = Point3::new(0.0, 0.0, 0.175);
        let t = centre.z / sun.z;
        let shadowed = centre - sun * t;
        let light = |p: Point3<f64>| scene.shadow.light(&p.coords.cast());
        assert!(light(shadowed) < 0.01);
        assert!(light(Point3::new(5.0, 5.0, 0.0)) > 0.99);
        // The log's own top is lit.
        assert!(light(Point3::new(0.0, 0.0, 0.35 + 0.03)) > 0.99);
    }
}
