//! Precomputed procedural textures: a tileable fractal value-noise table sampled bilinearly.
//!
//! Computing noise per pixel per frame would blow the 50 ms frame budget; a 512x512 table built
//! once (a few ms) and sampled with one bilinear fetch costs a few nanoseconds per lookup.

use super::geometry::mix64;

/// Side of the square noise table (power of two, so wrapping is a mask).
const SIZE: usize = 512;
const MASK: usize = SIZE - 1;

/// A tileable fractal noise table with values roughly in `0..=1` (mean 0.5).
#[derive(Clone, Debug)]
pub struct NoiseTable {
    values: Vec<f32>,
}

impl NoiseTable {
    /// Builds the table from `seed`: `octaves` octaves of value noise, the coarsest with a
    /// period of `base_period` texels.
    pub fn new(seed: u64, base_period: usize, octaves: u32) -> Self {
        let mut values = vec![0.0f32; SIZE * SIZE];
        let mut amplitude = 1.0f32;
        let mut total = 0.0f32;
        let mut period = base_period.clamp(2, SIZE);
        for octave in 0..octaves {
            let cells = SIZE / period;
            let lattice: Vec<f32> = (0..cells * cells)
                .map(|i| {
                    let h = mix64(seed ^ (u64::from(octave) << 40) ^ i as u64);
                    (h >> 40) as f32 / (1u64 << 24) as f32
                })
                .collect();
            for y in 0..SIZE {
                let fy = y as f32 / period as f32;
                let y0 = fy.floor() as usize % cells;
                let y1 = (y0 + 1) % cells;
                let ty = smooth(fy - fy.floor());
                for x in 0..SIZE {
                    let fx = x as f32 / period as f32;
                    let x0 = fx.floor() as usize % cells;
                    let x1 = (x0 + 1) % cells;
                    let tx = smooth(fx - fx.floor());
                    let a = lattice[y0 * cells + x0];
                    let b = lattice[y0 * cells + x1];
                    let c = lattice[y1 * cells + x0];
                    let d = lattice[y1 * cells + x1];
                    let v = (a + (b - a) * tx) + ((c + (d - c) * tx) - (a + (b - a) * tx)) * ty;
                    values[y * SIZE + x] += v * amplitude;
                }
            }
            total += amplitude;
            amplitude *= 0.5;
            period = (period / 2).max(1);
            if period < 2 {
                break;
            }
        }
        // Normalise to 0..=1 and stretch the contrast a little (sums of octaves bunch at 0.5).
        let (mut lo, mut hi) = (f32::MAX, f32::MIN);
        for v in &mut values {
            *v /= total;
            lo = lo.min(*v);
            hi = hi.max(*v);
        }
        let span = (hi - lo).max(1e-6);
        for v in &mut values {
            *v = (*v - lo) / span;
        }
        Self { values }
    }

    /// Bilinear sample at texel coordinates `(x, y)` (wraps around).
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> f32 {
        let (fx, fy) = (fast_floor(x), fast_floor(y));
        let (tx, ty) = ((x - fx as f64) as f32, (y - fy as f64) as f32);
        let (ix, iy) = (fx as usize & MASK, fy as usize & MASK);
        let (ix1, iy1) = ((ix + 1) & MASK, (iy + 1) & MASK);
        let a = self.values[iy * SIZE + ix];
        let b = self.values[iy * SIZE + ix1];
        let c = self.values[iy1 * SIZE + ix];
        let d = self.values[iy1 * SIZE + ix1];
        let top = a + (b - a) * tx;
        let bottom = c + (d - c) * tx;
        top + (bottom - top) * ty
    }

    /// Nearest-texel sample (cheaper, for high-frequency grain).
    #[inline]
    pub fn sample_nearest(&self, x: f64, y: f64) -> f32 {
        let (ix, iy) = (fast_floor(x) as usize & MASK, fast_floor(y) as usize & MASK);
        self.values[iy * SIZE + ix]
    }
}

impl NoiseTable {
    /// [`NoiseTable::sample`] in `f32` with 32-bit integer arithmetic, for the renderer's
    /// per-pixel path (float <-> 64-bit integer conversions are slow on baseline x86-64).
    /// `|x|` and `|y|` must stay below `2^23` (texels).
    #[inline]
    pub fn sample_f32(&self, x: f32, y: f32) -> f32 {
        let (fx, fy) = (floor_i32(x), floor_i32(y));
        let (tx, ty) = (x - fx as f32, y - fy as f32);
        let (ix, iy) = ((fx & MASK_I32) as usize, (fy & MASK_I32) as usize);
        let (ix1, iy1) = ((ix + 1) & MASK, (iy + 1) & MASK);
        let (row0, row1) = (iy * SIZE, iy1 * SIZE);
        let a = self.values[row0 + ix];
        let b = self.values[row0 + ix1];
        let c = self.values[row1 + ix];
        let d = self.values[row1 + ix1];
        let top = a + (b - a) * tx;
        let bottom = c + (d - c) * tx;
        top + (bottom - top) * ty
    }

    /// [`NoiseTable::sample_nearest`] in `f32` (same limits as [`NoiseTable::sample_f32`]).
    #[inline]
    pub fn sample_nearest_f32(&self, x: f32, y: f32) -> f32 {
        let (ix, iy) = (
            (floor_i32(x) & MASK_I32) as usize,
            (floor_i32(y) & MASK_I32) as usize,
        );
        self.values[iy * SIZE + ix]
    }
}

const MASK_I32: i32 = MASK as i32;

/// `floor(x)` as an `i32` for `|x| < 2^22`, in three instructions: adding `1.5 * 2^23` leaves
/// `x - 0.5` rounded to the nearest integer in the low mantissa bits (no libm call, no
/// saturation checks). At an exact integer `k` it may return `k - 1` (round half to even); an
/// interpolation then uses weight 1 on the far corner, which is the same value.
#[inline]
pub fn floor_i32(x: f32) -> i32 {
    const MAGIC: f32 = 12_582_912.0;
    ((x - 0.5) + MAGIC).to_bits() as i32 - MAGIC.to_bits() as i32
}

/// `floor` as an integer without a libm call (the baseline x86-64 target has no `roundsd`).
#[inline]
pub fn fast_floor(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x { i - 1 } else { i }
}

#[inline]
fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// The texture set every renderer shares (built once per simulator).
#[derive(Clone, Debug)]
pub struct Textures {
    /// Large soft patches (ground colour variation, crowns, hole blobs).
    pub patches: NoiseTable,
    /// Fine grain (gravel, needles, bark detail).
    pub grain: NoiseTable,
}

impl Textures {
    pub fn new(seed: u64) -> Self {
        Self {
            patches: NoiseTable::new(seed ^ 0x5041_5443, 128, 5),
            grain: NoiseTable::new(seed ^ 0x4752_4149, 8, 3),
        }
    }
}

/// A uniform value in `0..1` from a 64-bit hash.
#[inline]
pub fn hash_unit(h: u64) -> f32 {
    (h >> 40) as f32 / (1u64 << 24) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_deterministic_normalised_and_tileable() {
        let a = NoiseTable::new(3, 64, 4);
        let b = NoiseTable::new(3, 64, 4);
        assert_eq!(a.values, b.values);
        let (lo, hi) = a
            .values
            .iter()
            .fold((f32::MAX, f32::MIN), |(l, h), &v| (l.min(v), h.max(v)));
        assert!(lo >= 0.0 && hi <= 1.0 && hi - lo > 0.99);
        assert!((a.sample(10.25, 3.5) - a.sample(10.25 + 512.0, 3.5 - 512.0)).abs() < 1e-6);
        assert!((a.sample(-0.5, -0.5) - a.sample(511.5, 511.5)).abs() < 1e-6);
    }

    #[test]
    fn f32_sampling_matches_f64_sampling() {
        let a = NoiseTable::new(5, 64, 4);
        for &(x, y) in &[
            (0.3f32, 0.6f32),
            (10.25, 3.5),
            (-0.5, -0.5),
            (-1234.75, 517.125),
            (20_000.3, -9_000.7),
            (511.999, 0.001),
        ] {
            let (xd, yd) = (f64::from(x), f64::from(y));
            assert!(
                (a.sample_f32(x, y) - a.sample(xd, yd)).abs() < 1e-4,
                "{x} {y}"
            );
            assert_eq!(
                a.sample_nearest_f32(x, y).to_bits(),
                a.sample_nearest(xd, yd).to_bits(),
                "{x} {y}"
            );
        }
        for x in [
            -2.5f32,
            -1.75,
            -0.25,
            0.001,
            0.75,
            3.5,
            1e5 + 0.25,
            -4e6 + 0.5,
        ] {
            assert_eq!(floor_i32(x), x.floor() as i32, "{x}");
        }
        // Exact integers may land on either side.
        for x in [-2.0f32, 0.0, 3.0] {
            let f = floor_i32(x);
            assert!(f == x as i32 || f == x as i32 - 1, "{x}: {f}");
        }
    }
}
