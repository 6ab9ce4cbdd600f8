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

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::geometry::derive_seed;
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
    let fb = intrinsics.fx * params.baseline_m;
    let block = params.block_px.max(1) as usize;
    let (bw, bh) = (w.div_ceil(block), h.div_ceil(block));
    let mut block_rng = ChaCha8Rng::seed_from_u64(derive_seed(frame_seed, &[0xB10C]));
    let block_noise: Vec<f32> = (0..bw * bh)
        .map(|_| block_rng.sample::<f32, _>(StandardNormal))
        .collect();
    let sigma = params.disparity_sigma_px as f32;
    let s_white = sigma * (1.0 - params.correlated_fraction as f32).sqrt();
    let s_block = sigma * (params.correlated_fraction as f32).sqrt();
    // The hole blobs wander slowly across frames.
    let blob_scale = 1280.0 / (w as f64 * params.hole_blob_px) * 24.0;
    let blob_off = (frame_seed % 4096) as f64 * 0.37;
    let band_rows = 16;
    let jobs: Vec<(usize, &mut [f32])> = out_m.chunks_mut(band_rows * w).enumerate().collect();
    run_jobs(jobs, threads, |(band, rows)| {
        let mut rng = ChaCha8Rng::seed_from_u64(derive_seed(frame_seed, &[0x57E0, band as u64]));
        let mut occluded = vec![false; w];
        let mut disparity = vec![0.0f64; w];
        for (r, row_out) in rows.chunks_mut(w).enumerate() {
            let v = band * band_rows + r;
            let row = &depth_true_m[v * w..(v + 1) * w];
            // 1. Occlusion: scan right to left, keeping the leftmost right-image column that
            // any pixel to the right lands on.
            let mut min_right = f64::INFINITY;
            for u in (0..w).rev() {
                let z = f64::from(row[u]);
                let d = if z > 0.0 { fb / z } else { 0.0 };
                disparity[u] = d;
                let u_right = u as f64 - d;
                occluded[u] =
                    params.occlusion_holes && (u_right < 0.0 || u_right > min_right + 0.5);
                min_right = min_right.min(u_right);
            }
            for u in 0..w {
                let i = v * w + u;
                let mut z = f64::from(depth_true_m[i]);
                // Draw every random number for every pixel, so noise does not shift when a
                // hole appears elsewhere.
                let n_white: f32 = rng.sample(StandardNormal);
                let bits: u64 = rng.random();
                let r_fly = (bits & 0xFFFF_FFFF) as f64 / 4_294_967_296.0;
                let r_drop = (bits >> 32) as f64 / 4_294_967_296.0;
                if z <= 0.0 || occluded[u] {
                    row_out[u] = 0.0;
                    continue;
                }
                // 2. Flying pixels.
                if r_fly < params.flying_pixel_probability {
                    let mut other = 0.0f64;
                    let mut best_jump = 0.0;
                    let neighbours = [
                        (u > 0).then(|| i - 1),
                        (u + 1 < w).then(|| i + 1),
                        (v > 0).then(|| i - w),
                        (v + 1 < h).then(|| i + w),
                    ];
                    for j in neighbours.into_iter().flatten() {
                        let zn = f64::from(depth_true_m[j]);
                        // |zn - z| > rel * min(z, zn), without a division.
                        let jump = (zn - z).abs();
                        if zn > 0.0
                            && jump > params.discontinuity_rel * z.min(zn)
                            && jump > best_jump
                        {
                            best_jump = jump;
                            other = zn;
                        }
                    }
                    if other > 0.0 {
                        // Mix fraction from the same draw, rescaled to 0.15..0.85.
                        let t = 0.15 + 0.7 * (r_fly / params.flying_pixel_probability);
                        z += (other - z) * t;
                    }
                }
                // 3. Disparity noise.
                let bi = (v / block) * bw + u / block;
                let dn = s_white * n_white + s_block * block_noise[bi];
                let d = if other_moved(z, f64::from(depth_true_m[i])) {
                    fb / z
                } else {
                    disparity[u]
                } + f64::from(dn);
                if d <= 1e-6 {
                    row_out[u] = 0.0;
                    continue;
                }
                let zm = fb / d;
                // 4. Range limits, low-texture holes, far holes, dropouts.
                let out_of_range = zm < params.min_range_m || zm > params.max_range_m;
                if out_of_range || r_drop < params.dropout_probability {
                    row_out[u] = 0.0;
                    continue;
                }
                let m = f64::from(matchability[i]) / 255.0;
                let far_start = params.far_holes_from_fraction * params.max_range_m;
                // The blob noise is only needed where a hole is possible.
                let maybe_low = m < params.low_texture_threshold * 1.5;
                let maybe_far = zm > far_start;
                let hole = (maybe_low || maybe_far) && {
                    let blob = f64::from(
                        textures
                            .patches
                            .sample(u as f64 * blob_scale + blob_off, v as f64 * blob_scale),
                    );
                    (maybe_low && m < params.low_texture_threshold * (0.5 + blob))
                        || (maybe_far
                            && (zm - far_start) / (params.max_range_m - far_start).max(1e-6)
                                > 1.0 - blob)
                };
                row_out[u] = if hole { 0.0 } else { zm as f32 };
            }
        }
    });
}

/// Whether the flying-pixel step changed the depth (then its disparity must be recomputed).
#[inline]
fn other_moved(z: f64, original: f64) -> bool {
    z.to_bits() != original.to_bits()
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
