//! The stereo depth model: turns the renderer's true depth into what a ZED2i-like stereo camera
//! would measure.
//!
//! In order, per pixel of the left (reference) image:
//! 1. **Occlusion shadows**: background pixels the right camera cannot see because a nearer
//!    object to their right hides them (a band as wide as the disparity difference, left of
//!    every near object), and the left image strip the right camera does not see at all.
//! 2. **Flying pixels** at depth discontinuities: depth interpolated between the two sides.
//! 3. **Noise** in disparity, `d = f b / z`, `d' = d + sigma_d * n`, so the depth error is
//!    `sigma_z ~= z^2 sigma_d / (f b)` to first order; part of the variance is shared by
//!    `block_px`-sized blocks (the matching window), the rest is per pixel.
//! 4. **Range limits** and **holes** where the image has too little texture to match (sky,
//!    smooth cut faces in shadow, dark shadows), in blobs, plus rare random dropouts.

use std::convert::Infallible;

use rand::{RngExt, SeedableRng, TryRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::geometry::{derive_seed, mix64};
use super::parallel::run_jobs;
use super::texture::Textures;
use crate::frame::CameraIntrinsics;

/// Parameters of the stereo depth model. Defaults and their sources are in the field docs and
/// in `docs/simulator.md`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StereoParams {
    /// Stereo baseline (m). `ZED2i` datasheet: 120 mm.
    pub baseline_m: f64,
    /// Disparity error, 1 sigma (px). 0.2 px at HD720 (f = 530 px) reproduces the `ZED2i`
    /// datasheet accuracy (< 1 % up to 3 m, < 5 % up to 15 m): 3 m -> 2.8 cm, 15 m -> 71 cm.
    pub disparity_sigma_px: f64,
    /// Fraction of the disparity noise variance that is shared by a whole block (0..=1).
    pub correlated_fraction: f64,
    /// Block size of the correlated noise (px), about a matching window.
    pub block_px: u32,
    /// Depth range (m). `ZED2i` datasheet: 0.3 m to 20 m.
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Mark pixels hidden from the right camera as holes.
    pub occlusion_holes: bool,
    /// Matchability (0..=1, from the renderer: texture contrast times light) below which holes
    /// appear; holes come in blobs, the threshold varies by a factor 0.5..1.5 over the image.
    pub low_texture_threshold: f64,
    /// Size of the hole blobs (px at 1280 wide).
    pub hole_blob_px: f64,
    /// Beyond this fraction of `max_range_m`, holes grow more likely towards the range limit.
    pub far_holes_from_fraction: f64,
    /// Probability that a pixel at a depth discontinuity gets an interpolated depth.
    pub flying_pixel_probability: f64,
    /// A relative depth jump above this between 4-neighbours is a discontinuity.
    pub discontinuity_rel: f64,
    /// Probability of a random isolated dropout.
    pub dropout_probability: f64,
}

impl Default for StereoParams {
    fn default() -> Self {
        Self {
            baseline_m: 0.12,
            disparity_sigma_px: 0.2,
            correlated_fraction: 0.5,
            block_px: 8,
            min_range_m: 0.3,
            max_range_m: 20.0,
            occlusion_holes: true,
            low_texture_threshold: 0.22,
            hole_blob_px: 40.0,
            far_holes_from_fraction: 0.6,
            flying_pixel_probability: 0.6,
            discontinuity_rel: 0.06,
            dropout_probability: 0.01,
        }
    }
}

impl StereoParams {
    /// Checks the ranges the model relies on.
    pub fn validate(&self) -> Result<(), String> {
        let ok = self.baseline_m > 0.0
            && self.disparity_sigma_px >= 0.0
            && (0.0..=1.0).contains(&self.correlated_fraction)
            && self.block_px >= 1
            && self.min_range_m >= 0.0
            && self.max_range_m > self.min_range_m
            && (0.0..=1.0).contains(&self.flying_pixel_probability)
            && (0.0..=1.0).contains(&self.dropout_probability)
            && self.discontinuity_rel > 0.0
            && self.hole_blob_px > 0.0;
        if ok {
            Ok(())
        } else {
            Err("stereo parameters out of range (see docs/simulator.md)".to_owned())
        }
    }

    /// The model's depth noise, 1 sigma (m), at depth `z_m` for focal length `f_px`.
    pub fn depth_sigma_m(&self, z_m: f64, f_px: f64) -> f64 {
        z_m * z_m * self.disparity_sigma_px / (f_px * self.baseline_m)
    }
}

/// Applies the stereo model to a true depth image (`0` = nothing there).
///
/// `matchability` is 0..=255 per pixel (texture contrast times light, from the renderer).
/// The result depends only on the inputs and `frame_seed`, never on `threads`.
// One pass over the pixels with the steps in order; splitting it would cost a pass per step.
#[allow(clippy::too_many_arguments, clippy::too_many_lines)]
pub fn measure_depth(
    params: &StereoParams,
    intrinsics: &CameraIntrinsics,
    depth_true_m: &[f32],
    matchability: &[u8],
    textures: &Textures,
    frame_seed: u64,
    threads: usize,
    out_m: &mut [f32],
) {
    let w = intrinsics.width as usize;
    let h = intrinsics.height as usize;
    if w == 0 || h == 0 || depth_true_m.len() < w * h || matchability.len() < w * h {
        out_m.fill(0.0);
        return;
    }
    let fb = (intrinsics.fx * params.baseline_m) as f32;
    let block = params.block_px.max(1) as usize;
    let (bw, bh) = (w.div_ceil(block), h.div_ceil(block));
    let mut block_rng = ChaCha8Rng::seed_from_u64(derive_seed(frame_seed, &[0xB10C]));
    let block_noise: Vec<f32> = (0..bw * bh)
        .map(|_| block_rng.sample::<f32, _>(StandardNormal))
        .collect();
    let sigma = params.disparity_sigma_px as f32;
    let s_white = sigma * (1.0 - params.correlated_fraction as f32).sqrt();
    let s_block = sigma * (params.correlated_fraction as f32).sqrt();
    // The per-pixel path runs in f32 (the depth is f32 anyway).
    let p_fly = params.flying_pixel_probability as f32;
    let p_drop = params.dropout_probability as f32;
    let rel = params.discontinuity_rel as f32;
    let (min_range, max_range) = (params.min_range_m as f32, params.max_range_m as f32);
    let low = params.low_texture_threshold as f32;
    let far_start = (params.far_holes_from_fraction * params.max_range_m) as f32;
    let inv_far_span = 1.0 / (max_range - far_start).max(1e-6);
    // The hole blobs wander slowly across frames.
    let blob_scale = (1280.0 / (w as f64 * params.hole_blob_px) * 24.0) as f32;
    let blob_off = ((frame_seed % 4096) as f64 * 0.37) as f32;
    let band_rows = 16;
    // Column -> block column, so the pixel loop has no integer division.
    let block_col: Vec<usize> = (0..w).map(|u| u / block).collect();
    let jobs: Vec<(usize, &mut [f32])> = out_m.chunks_mut(band_rows * w).enumerate().collect();
    let pixel_key = derive_seed(frame_seed, &[0x57E0]);
    run_jobs(jobs, threads, |(band, rows)| {
        let mut occluded = vec![false; w];
        let mut disparity = vec![0.0f32; w];
        let mut draws = vec![(0u64, 0.0f32); w];
        for (r, row_out) in rows.chunks_mut(w).enumerate() {
            let v = band * band_rows + r;
            let row = &depth_true_m[v * w..(v + 1) * w];
            let up = (v > 0).then(|| &depth_true_m[(v - 1) * w..v * w]);
            let down = (v + 1 < h).then(|| &depth_true_m[(v + 1) * w..(v + 2) * w]);
            let row_m = &matchability[v * w..(v + 1) * w];
            let block_row = &block_noise[(v / block) * bw..(v / block + 1) * bw];
            let vf = (v as u32) as f32;
            // 1. Occlusion: scan right to left, keeping the leftmost right-image column that
            // any pixel to the right lands on.
            let mut min_right = f32::INFINITY;
            for u in (0..w).rev() {
                let z = row[u];
                let d = if z > 0.0 { fb / z } else { 0.0 };
                disparity[u] = d;
                let u_right = (u as u32) as f32 - d;
                occluded[u] =
                    params.occlusion_holes && (u_right < 0.0 || u_right > min_right + 0.5);
                min_right = min_right.min(u_right);
            }
            // Every pixel's random numbers come from its own counter-based stream, so noise
            // does not shift when a hole appears elsewhere, and a pixel's draws do not depend
            // on the order pixels are visited in. They are drawn in a pass of their own, whose
            // short loop body lets the CPU overlap neighbouring pixels' hash chains.
            for u in 0..w {
                if row[u] > 0.0 && !occluded[u] {
                    let mut rng = PixelRng::new(pixel_key, (v * w + u) as u64);
                    let bits = rng.next();
                    draws[u] = (bits, StandardNormal.sample(&mut rng));
                }
            }
            for u in 0..w {
                let mut z = row[u];
                if z <= 0.0 || occluded[u] {
                    row_out[u] = 0.0;
                    continue;
                }
                let (bits, n_white): (u64, f32) = draws[u];
                let r_fly = unit_f32(bits as u32);
                let r_drop = unit_f32((bits >> 32) as u32);
                // 2. Flying pixels.
                let mut moved = false;
                if r_fly < p_fly {
                    let mut other = 0.0f32;
                    let mut best_jump = 0.0;
                    let neighbours = [
                        if u > 0 { row[u - 1] } else { 0.0 },
                        if u + 1 < w { row[u + 1] } else { 0.0 },
                        up.map_or(0.0, |r| r[u]),
                        down.map_or(0.0, |r| r[u]),
                    ];
                    for zn in neighbours {
                        // |zn - z| > rel * min(z, zn), without a division.
                        let jump = (zn - z).abs();
                        if zn > 0.0 && jump > rel * z.min(zn) && jump > best_jump {
                            best_jump = jump;
                            other = zn;
                        }
                    }
                    if other > 0.0 {
                        // Mix fraction from the same draw, rescaled to 0.15..0.85.
                        let t = 0.15 + 0.7 * (r_fly / p_fly);
                        z += (other - z) * t;
                        moved = true;
                    }
                }
                // 3. Disparity noise.
                let dn = s_white * n_white + s_block * block_row[block_col[u]];
                let d = if moved { fb / z } else { disparity[u] } + dn;
                if d <= 1e-6 {
                    row_out[u] = 0.0;
                    continue;
                }
                let zm = fb / d;
                // 4. Range limits, low-texture holes, far holes, dropouts.
                if zm < min_range || zm > max_range || r_drop < p_drop {
                    row_out[u] = 0.0;
                    continue;
                }
                let m = f32::from(row_m[u]) * (1.0 / 255.0);
                // The blob noise is only needed where a hole is possible.
                let maybe_low = m < low * 1.5;
                let maybe_far = zm > far_start;
                let hole = (maybe_low || maybe_far) && {
                    let blob = textures
                        .patches
                        .sample_f32((u as u32) as f32 * blob_scale + blob_off, vf * blob_scale);
                    (maybe_low && m < low * (0.5 + blob))
                        || (maybe_far && (zm - far_start) * inv_far_span > 1.0 - blob)
                };
                row_out[u] = if hole { 0.0 } else { zm };
            }
        }
    });
}

/// splitmix64 started from a hash of (key, pixel): a pixel's draws, independent of the order
/// in which pixels are visited. One or two draws per pixel.
struct PixelRng(u64);

impl PixelRng {
    #[inline]
    fn new(key: u64, pixel: u64) -> Self {
        Self(mix64(key ^ pixel.wrapping_mul(0xD6E8_FEB8_6659_FD93)))
    }

    #[inline]
    fn next(&mut self) -> u64 {
        let out = mix64(self.0);
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        out
    }
}

impl TryRng for PixelRng {
    type Error = Infallible;

    #[inline]
    fn try_next_u32(&mut self) -> Result<u32, Infallible> {
        Ok((self.next() >> 32) as u32)
    }

    #[inline]
    fn try_next_u64(&mut self) -> Result<u64, Infallible> {
        Ok(self.next())
    }

    fn try_fill_bytes(&mut self, dst: &mut [u8]) -> Result<(), Infallible> {
        for chunk in dst.chunks_mut(8) {
            let bytes = self.next().to_le_bytes();
            chunk.copy_from_slice(&bytes[..chunk.len()]);
        }
        Ok(())
    }
}

/// `x / 2^32` in `0..1`, rounded down so it stays below 1.
#[inline]
fn unit_f32(x: u32) -> f32 {
    // The top 24 bits: exact in f32.
    (x >> 8) as f32 * (1.0 / 16_777_216.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intr() -> CameraIntrinsics {
        CameraIntrinsics {
            width: 640,
            height: 360,
            fx: 530.0,
            fy: 530.0,
            cx: 320.0,
            cy: 180.0,
        }
    }

    /// Measured noise of a textured fronto-parallel plane, over several frames.
    fn measured_sigma(z: f32, params: &StereoParams) -> (f64, f64) {
        let k = intr();
        let n = k.pixel_count();
        let truth = vec![z; n];
        let matchability = vec![255u8; n];
        let tex = Textures::new(1);
        let (mut s, mut s2, mut count) = (0.0, 0.0, 0usize);
        let mut out = vec![0.0f32; n];
        for frame in 0..6 {
            measure_depth(params, &k, &truth, &matchability, &tex, frame, 2, &mut out);
            for &m in &out {
                if m > 0.0 {
                    let e = f64::from(m) - f64::from(z);
                    s += e;
                    s2 += e * e;
                    count += 1;
                }
            }
        }
        let mean = s / count as f64;
        (
            (s2 / count as f64 - mean * mean).sqrt(),
            count as f64 / (6 * n) as f64,
        )
    }

    #[test]
    fn depth_noise_at_3_and_6_m_follows_the_model() {
        let p = StereoParams::default();
        for z in [3.0f32, 6.0] {
            let model = p.depth_sigma_m(f64::from(z), 530.0);
            let (measured, valid) = measured_sigma(z, &p);
            let rel = (measured - model).abs() / model;
            println!(
                "z = {z} m: model {model:.4} m, measured {measured:.4} m ({rel:.3}), valid {valid:.3}"
            );
            assert!(rel < 0.15, "z = {z}: measured {measured}, model {model}");
            assert!(valid > 0.9);
        }
    }

    #[test]
    fn near_object_casts_an_occlusion_shadow_to_its_left() {
        let k = intr();
        let (w, h) = (k.width as usize, k.height as usize);
        let mut truth = vec![8.0f32; w * h];
        for v in 0..h {
            for u in 300..400 {
                truth[v * w + u] = 2.0;
            }
        }
        let p = StereoParams {
            disparity_sigma_px: 0.0,
            flying_pixel_probability: 0.0,
            dropout_probability: 0.0,
            ..StereoParams::default()
        };
        let mut out = vec![0.0f32; w * h];
        measure_depth(
            &p,
            &k,
            &truth,
            &vec![255; w * h],
            &Textures::new(1),
            0,
            1,
            &mut out,
        );
        // Disparities: 530*0.12/2 = 31.8 px (near), 7.95 px (far): a 23.85 px shadow.
        let row = &out[100 * w..101 * w];
        assert!(row[300..400].iter().all(|&z| (z - 2.0).abs() < 1e-4));
        assert!(
            row[278..300].iter().all(|&z| z == 0.0),
            "{:?}",
            &row[270..300]
        );
        assert!(row[250..275].iter().all(|&z| (z - 8.0).abs() < 1e-3));
        assert!(row[400..420].iter().all(|&z| (z - 8.0).abs() < 1e-3));
        // The left strip the right camera cannot see (7.95 px at 8 m).
        assert!(row[..7].iter().all(|&z| z == 0.0));
        assert!(row[9] > 0.0);
    }

    #[test]
    fn flying_pixels_lie_between_the_two_sides() {
        let k = intr();
        let (w, h) = (k.width as usize, k.height as usize);
        let mut truth = vec![5.0f32; w * h];
        for v in 0..h {
            for u in 0..320 {
                truth[v * w + u] = 3.0;
            }
        }
        let p = StereoParams {
            disparity_sigma_px: 0.0,
            flying_pixel_probability: 1.0,
            occlusion_holes: false,
            dropout_probability: 0.0,
            ..StereoParams::default()
        };
        let mut out = vec![0.0f32; w * h];
        measure_depth(
            &p,
            &k,
            &truth,
            &vec![255; w * h],
            &Textures::new(1),
            0,
            2,
            &mut out,
        );
        for v in 0..h {
            for u in [319, 320] {
                let z = out[v * w + u];
                assert!(z > 3.05 && z < 4.95, "({u},{v}): {z}");
            }
            assert!((out[v * w + 318] - 3.0).abs() < 1e-4);
            assert!((out[v * w + 321] - 5.0).abs() < 1e-4);
        }
    }

    #[test]
    fn range_limits_and_untextured_areas_give_holes() {
        let k = intr();
        let n = k.pixel_count();
        let p = StereoParams::default();
        let mut out = vec![1.0f32; n];
        // 200 m: even a 10-sigma disparity error stays beyond the 20 m limit.
        measure_depth(
            &p,
            &k,
            &vec![200.0; n],
            &vec![255; n],
            &Textures::new(1),
            0,
            2,
            &mut out,
        );
        assert!(out.iter().all(|&z| z == 0.0), "beyond max range");
        measure_depth(
            &p,
            &k,
            &vec![0.2; n],
            &vec![255; n],
            &Textures::new(1),
            0,
            2,
            &mut out,
        );
        assert!(out.iter().all(|&z| z == 0.0), "below min range");
        measure_depth(
            &p,
            &k,
            &vec![3.0; n],
            &vec![0; n],
            &Textures::new(1),
            0,
            2,
            &mut out,
        );
        assert!(out.iter().all(|&z| z == 0.0), "no texture");
    }

    #[test]
    fn result_is_independent_of_thread_count() {
        let k = intr();
        let n = k.pixel_count();
        let truth: Vec<f32> = (0..n).map(|i| 2.0 + (i % 640) as f32 / 100.0).collect();
        let m: Vec<u8> = (0..n).map(|i| (i % 256) as u8).collect();
        let tex = Textures::new(4);
        let p = StereoParams::default();
        let mut a = vec![0.0f32; n];
        let mut b = vec![0.0f32; n];
        measure_depth(&p, &k, &truth, &m, &tex, 9, 1, &mut a);
        measure_depth(&p, &k, &truth, &m, &tex, 9, 3, &mut b);
        assert_eq!(a, b);
    }
}
