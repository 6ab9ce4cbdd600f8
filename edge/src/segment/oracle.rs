//! The oracle segmenter: reads the true instance mask that comes with a frame (simulator or a
//! recording with `mask.txt`) and corrupts it with a detector error model, so the rest of the
//! pipeline can be evaluated without a trained model, on the same corrupted depth and poses
//! the trained model would see.
//!
//! The error model (all per frame, seeded by (seed, frame index), with state across frames):
//! - **Missed logs**: a base miss rate, higher for small and border-cut logs; a missed log
//!   tends to stay missed for a few frames (detectors fail on a view, not on a coin flip).
//! - **Merged logs**: touching logs (the dense pile) are now and then returned as one instance.
//! - **Mask boundary noise**: each mask is dilated or eroded by a random bias and its boundary
//!   wobbles (a box-filtered mask thresholded with coherent noise).
//! - **False positives**: log-shaped strips on the ground, preferring road-like (grey, bright)
//!   pixels, at a rate per second of capture time. Most score low (below the 0.4 the paper
//!   suggests as a threshold), a tenth are confident ghosts that pass it. Each is anchored in the world (unprojected with the frame's
//!   depth and pose) and lives for several frames, so a tracker can confirm it, as the paper's
//!   road misdetections were.
//! - **Partial logs at the image border** come as they are in the truth mask (cut), and are
//!   missed more often.

use std::collections::BTreeMap;

use nalgebra::{Point3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::frame::{Frame, Instance, SegmentError, Segmenter};
use crate::sim::geometry::derive_seed;
use crate::sim::texture::NoiseTable;

/// Parameters of the detector error model. The defaults aim at the paper's field numbers
/// (recall50 between 15 % and 33 %, road misdetections), not at a kind detector.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorErrorModel {
    /// Probability that a well visible log is missed in a frame.
    pub miss_probability: f64,
    /// Logs with fewer visible pixels than this are missed more (linearly up to +0.5).
    pub small_log_px: u32,
    /// Extra miss probability for a log cut by the image border.
    pub border_miss_probability: f64,
    /// Probability that a log missed in the previous frame is missed again.
    pub miss_persistence: f64,
    /// Probability that two touching logs come back as one instance.
    pub merge_probability: f64,
    /// Per-instance boundary bias range (px): negative erodes, positive dilates.
    pub boundary_bias_px: [f64; 2],
    /// Amplitude of the boundary wobble (px).
    pub boundary_noise_px: f64,
    /// Instances smaller than this are dropped.
    pub min_pixels: u32,
    /// Mean number of new false positives per second of capture time (Poisson; per second,
    /// not per frame, so a faster camera does not see more ghosts).
    pub false_positives_per_s: f64,
    /// Mean lifetime of a false positive (s, exponential).
    pub false_positive_lifetime_s: f64,
    /// Probability that a new false positive goes on the most road-like candidate pixel.
    pub road_preference: f64,
    /// Score ranges (uniform) of true detections and of ordinary false positives.
    pub true_score: [f32; 2],
    pub false_positive_score: [f32; 2],
    /// Share of false positives the detector is confident about, and their score range: the
    /// ghosts a score threshold does not remove.
    pub confident_false_positive_probability: f64,
    pub confident_false_positive_score: [f32; 2],
    pub seed: u64,
}

impl Default for DetectorErrorModel {
    fn default() -> Self {
        Self {
            miss_probability: 0.2,
            small_log_px: 2500,
            border_miss_probability: 0.15,
            miss_persistence: 0.6,
            merge_probability: 0.1,
            boundary_bias_px: [-2.0, 3.0],
            boundary_noise_px: 2.0,
            min_pixels: 80,
            false_positives_per_s: 0.4,
            false_positive_lifetime_s: 1.5,
            road_preference: 0.8,
            true_score: [0.45, 0.98],
            false_positive_score: [0.05, 0.36],
            confident_false_positive_probability: 0.1,
            confident_false_positive_score: [0.4, 0.6],
            seed: 0,
        }
    }
}

impl DetectorErrorModel {
    /// A perfect detector (for tests and upper bounds): no misses, merges, noise or ghosts.
    pub fn perfect() -> Self {
        Self {
            miss_probability: 0.0,
            small_log_px: 0,
            border_miss_probability: 0.0,
            miss_persistence: 0.0,
            merge_probability: 0.0,
            boundary_bias_px: [0.0, 0.0],
            boundary_noise_px: 0.0,
            min_pixels: 1,
            false_positives_per_s: 0.0,
            false_positive_lifetime_s: 0.0,
            road_preference: 0.0,
            true_score: [1.0, 1.0],
            false_positive_score: [0.0, 0.0],
            confident_false_positive_probability: 0.0,
            confident_false_positive_score: [0.0, 0.0],
            seed: 0,
        }
    }
}

/// A false positive anchored in the world: a strip on the ground.
#[derive(Clone, Debug)]
struct Ghost {
    a_world: Point3<f64>,
    b_world: Point3<f64>,
    half_width_m: f64,
    score: f32,
    /// Capture time (s) after which it is gone.
    until_s: f64,
}

/// Truth mask + detector error model.
pub struct OracleSegmenter {
    model: DetectorErrorModel,
    wobble: NoiseTable,
    missed_last: BTreeMap<u16, bool>,
    ghosts: Vec<Ghost>,
    /// Capture time of the previous frame (the ghost rate is per second).
    last_stamp_s: Option<f64>,
}

impl OracleSegmenter {
    pub fn new(model: DetectorErrorModel) -> Self {
        let wobble = NoiseTable::new(model.seed ^ 0x0AC1E, 16, 3);
        Self {
            model,
            wobble,
            missed_last: BTreeMap::new(),
            ghosts: Vec::new(),
            last_stamp_s: None,
        }
    }

    pub fn model(&self) -> &DetectorErrorModel {
        &self.model
    }

    /// Forgets the state carried between frames (misses, false positives).
    pub fn reset(&mut self) {
        self.missed_last.clear();
        self.ghosts.clear();
        self.last_stamp_s = None;
    }
}

#[derive(Clone, Copy, Debug)]
struct Stats {
    pixels: u32,
    bbox: [u32; 4],
    on_border: bool,
}

impl Segmenter for OracleSegmenter {
    fn name(&self) -> &'static str {
        "oracle"
    }

    /// The deepest erosion the error model asks for: its most negative boundary bias and the
    /// wobble's amplitude (4 pixels by default; 0 for the perfect masks). A bound: the 7 x 7
    /// box filter behind the erosion takes off at most 3.
    fn mask_shortfall_px(&self) -> u32 {
        let m = &self.model;
        let erosion_px = (-m.boundary_bias_px[0]).max(0.0) + m.boundary_noise_px.max(0.0);
        erosion_px.ceil().min(f64::from(u16::MAX)) as u32
    }

    fn segment(&mut self, frame: &Frame) -> Result<Vec<Instance>, SegmentError> {
        let k = frame.intrinsics;
        let (w, h) = (k.width, k.height);
        let n = k.pixel_count();
        let mask = frame
            .truth
            .as_ref()
            .and_then(|t| t.instance_mask.as_ref())
            .ok_or_else(|| SegmentError::MissingInput {
                segmenter: "oracle".to_owned(),
                frame: frame.index,
                what: "a true instance mask (simulator, or a recording with mask.txt)",
            })?;
        if mask.len() != n || frame.rgb.len() != n * 3 || frame.depth_m.len() != n {
            let found = (mask.len() / (w.max(1) as usize)) as u32;
            return Err(SegmentError::WrongSize {
                frame: frame.index,
                found_w: w,
                found_h: found,
                expected_w: w,
                expected_h: h,
            });
        }
        let mut rng =
            ChaCha8Rng::seed_from_u64(derive_seed(self.model.seed, &[0x05E6, frame.index]));
        let stats = log_stats(mask, w, h);
        let kept = self.decide_misses(&stats, &mut rng);
        let groups = self.merge_groups(mask, n, w, &kept, &mut rng);
        let m = &self.model;
        let mut out = Vec::new();
        for members in groups.values() {
            let mut bbox = [u32::MAX, u32::MAX, 0, 0];
            let mut pixels_total = 0;
            for id in members {
                let s = stats[id];
                bbox = [
                    bbox[0].min(s.bbox[0]),
                    bbox[1].min(s.bbox[1]),
                    bbox[2].max(s.bbox[2]),
                    bbox[3].max(s.bbox[3]),
                ];
                pixels_total += s.pixels;
            }
            let bias = if m.boundary_bias_px[1] > m.boundary_bias_px[0] {
                rng.random_range(m.boundary_bias_px[0]..m.boundary_bias_px[1])
            } else {
                m.boundary_bias_px[0]
            };
            let offset = [rng.random_range(0.0..512.0), rng.random_range(0.0..512.0)];
            let boundary = Boundary {
                bias_px: bias,
                noise_px: m.boundary_noise_px,
                wobble: &self.wobble,
                offset,
            };
            let pixels = noisy_mask(mask, w, h, members, bbox, &boundary);
            if pixels.len() < m.min_pixels as usize {
                continue;
            }
            let size_factor =
                (f64::from(pixels_total) / f64::from(m.small_log_px.max(1))).min(1.0) as f32;
            let base = uniform_f32(&mut rng, m.true_score);
            let score = (base * (0.6 + 0.4 * size_factor)).clamp(0.0, 1.0);
            if let Some(inst) = Instance::from_pixels(score, pixels, w) {
                out.push(inst);
            }
        }
        // False positives: age, spawn, render.
        self.ghosts.retain(|g| g.until_s >= frame.stamp_s);
        self.spawn_ghosts(frame, mask, &mut rng);
        let min_pixels = self.model.min_pixels as usize;
        for g in &self.ghosts {
            let pixels = ghost_pixels(g, frame, mask);
            if pixels.len() >= min_pixels {
                let jitter = rng.random_range(-0.03f32..0.03);
                if let Some(inst) =
                    Instance::from_pixels((g.score + jitter).clamp(0.01, 1.0), pixels, w)
                {
                    out.push(inst);
                }
            }
        }
        Ok(out)
    }
}

/// Per-log pixel count, box and border contact (`BTreeMap`: deterministic order).
fn log_stats(mask: &[u16], w: u32, h: u32) -> BTreeMap<u16, Stats> {
    let mut stats: BTreeMap<u16, Stats> = BTreeMap::new();
    for (i, &id) in mask.iter().enumerate() {
        if id == 0 {
            continue;
        }
        let (u, v) = ((i % w as usize) as u32, (i / w as usize) as u32);
        let s = stats.entry(id).or_insert(Stats {
            pixels: 0,
            bbox: [u, v, u, v],
            on_border: false,
        });
        s.pixels += 1;
        s.bbox = [
            s.bbox[0].min(u),
            s.bbox[1].min(v),
            s.bbox[2].max(u),
            s.bbox[3].max(v),
        ];
        s.on_border |= u == 0 || v == 0 || u + 1 == w || v + 1 == h;
    }
    stats
}

impl OracleSegmenter {
    /// The ids that are detected this frame.
    fn decide_misses(&mut self, stats: &BTreeMap<u16, Stats>, rng: &mut ChaCha8Rng) -> Vec<u16> {
        let m = &self.model;
        let mut kept = Vec::new();
        let mut missed_now = BTreeMap::new();
        for (&id, s) in stats {
            let small = if m.small_log_px > 0 {
                0.5 * (1.0 - f64::from(s.pixels) / f64::from(m.small_log_px)).max(0.0)
            } else {
                0.0
            };
            let mut p = m.miss_probability + small;
            if s.on_border {
                p += m.border_miss_probability;
            }
            if self.missed_last.get(&id).copied().unwrap_or(false) {
                p = p.max(m.miss_persistence);
            }
            let missed = rng.random::<f64>() < p.min(1.0);
            missed_now.insert(id, missed);
            if !missed {
                kept.push(id);
            }
        }
        self.missed_last = missed_now;
        kept
    }

    /// Groups of kept ids that come back as one instance (touching logs merged at random).
    fn merge_groups(
        &self,
        mask: &[u16],
        n: usize,
        w: u32,
        kept: &[u16],
        rng: &mut ChaCha8Rng,
    ) -> BTreeMap<u16, Vec<u16>> {
        let mut parent: BTreeMap<u16, u16> = kept.iter().map(|&id| (id, id)).collect();
        if self.model.merge_probability > 0.0 && kept.len() > 1 {
            let mut contact: BTreeMap<(u16, u16), u32> = BTreeMap::new();
            let wu = w as usize;
            for (i, &a) in mask.iter().enumerate() {
                if a == 0 || !parent.contains_key(&a) {
                    continue;
                }
                let right = (i % wu + 1 < wu).then(|| mask[i + 1]);
                let down = (i + wu < n).then(|| mask[i + wu]);
                for b in [right, down].into_iter().flatten() {
                    if b != 0 && b != a && parent.contains_key(&b) {
                        *contact.entry((a.min(b), a.max(b))).or_insert(0) += 1;
                    }
                }
            }
            for ((a, b), touching_px) in contact {
                if touching_px >= 15 && rng.random::<f64>() < self.model.merge_probability {
                    let (ra, rb) = (find(&parent, a), find(&parent, b));
                    if ra != rb {
                        parent.insert(ra.max(rb), ra.min(rb));
                    }
                }
            }
        }
        let mut groups: BTreeMap<u16, Vec<u16>> = BTreeMap::new();
        for &id in kept {
            groups.entry(find(&parent, id)).or_default().push(id);
        }
        groups
    }
}

fn find(parent: &BTreeMap<u16, u16>, mut id: u16) -> u16 {
    while let Some(&p) = parent.get(&id) {
        if p == id {
            break;
        }
        id = p;
    }
    id
}

fn uniform_f32(rng: &mut ChaCha8Rng, range: [f32; 2]) -> f32 {
    if range[1] > range[0] {
        rng.random_range(range[0]..range[1])
    } else {
        range[0]
    }
}

/// How a mask's boundary is disturbed.
struct Boundary<'a> {
    bias_px: f64,
    noise_px: f64,
    wobble: &'a NoiseTable,
    offset: [f64; 2],
}

/// The union of `members` in `mask`, box-filtered (7x7) and thresholded at a level shifted by
/// the bias and by coherent noise: a dilated/eroded, wobbly mask.
fn noisy_mask(
    mask: &[u16],
    w: u32,
    h: u32,
    members: &[u16],
    bbox: [u32; 4],
    b: &Boundary<'_>,
) -> Vec<u32> {
    const R: i64 = 3;
    if b.bias_px.abs() < 1e-12 && b.noise_px.abs() < 1e-12 {
        // No boundary error: the exact union.
        let mut out = Vec::new();
        for v in bbox[1]..=bbox[3] {
            for u in bbox[0]..=bbox[2] {
                let i = v * w + u;
                if members.contains(&mask[i as usize]) {
                    out.push(i);
                }
            }
        }
        return out;
    }
    let side = (2 * R + 1) as f64;
    let margin = R + b.bias_px.max(0.0).ceil() as i64 + b.noise_px.ceil() as i64 + 1;
    let (wi, hi) = (i64::from(w), i64::from(h));
    let u0 = (i64::from(bbox[0]) - margin).max(0);
    let v0 = (i64::from(bbox[1]) - margin).max(0);
    let u1 = (i64::from(bbox[2]) + margin).min(wi - 1);
    let v1 = (i64::from(bbox[3]) + margin).min(hi - 1);
    let (bw, bh) = ((u1 - u0 + 1) as usize, (v1 - v0 + 1) as usize);
    // Summed-area table of membership over the box (+1 border row/column of zeros).
    let mut sat = vec![0u32; (bw + 1) * (bh + 1)];
    for y in 0..bh {
        let mut row = 0u32;
        for x in 0..bw {
            let i = (v0 as usize + y) * w as usize + u0 as usize + x;
            row += u32::from(members.contains(&mask[i]));
            sat[(y + 1) * (bw + 1) + x + 1] = sat[y * (bw + 1) + x + 1] + row;
        }
    }
    let count = |x0: i64, y0: i64, x1: i64, y1: i64| -> u32 {
        // Inclusive box in local coordinates, clamped.
        let (x0, y0) = (x0.max(0) as usize, y0.max(0) as usize);
        let (x1, y1) = (
            (x1.min(bw as i64 - 1)) as usize,
            (y1.min(bh as i64 - 1)) as usize,
        );
        let s = |x: usize, y: usize| sat[y * (bw + 1) + x];
        s(x1 + 1, y1 + 1) + s(x0, y0) - s(x0, y1 + 1) - s(x1 + 1, y0)
    };
    let mut out = Vec::new();
    for y in 0..bh as i64 {
        for x in 0..bw as i64 {
            let c = count(x - R, y - R, x + R, y + R);
            if c == 0 {
                continue;
            }
            let f = f64::from(c) / (side * side);
            let (u, v) = (u0 + x, v0 + y);
            let noise = f64::from(
                b.wobble
                    .sample(u as f64 / 6.0 + b.offset[0], v as f64 / 6.0 + b.offset[1]),
            ) - 0.5;
            let tau = (0.5 - (b.bias_px + 2.0 * noise * b.noise_px) / side).clamp(0.02, 0.98);
            if f > tau {
                out.push((v * wi + u) as u32);
            }
        }
    }
    out
}

impl OracleSegmenter {
    fn spawn_ghosts(&mut self, frame: &Frame, mask: &[u16], rng: &mut ChaCha8Rng) {
        let m = &self.model;
        // The time this frame stands for: since the previous frame, 1/15 s for the first one,
        // at most 1 s (a gap in a recording does not rain ghosts).
        let dt_s = self
            .last_stamp_s
            .map_or(1.0 / 15.0, |last| frame.stamp_s - last)
            .clamp(0.0, 1.0);
        self.last_stamp_s = Some(frame.stamp_s);
        let mean = m.false_positives_per_s * dt_s;
        if mean.is_nan() || mean <= 0.0 {
            return;
        }
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        // Poisson draw by inversion (small means).
        let mut count = 0;
        let mut p = (-mean).exp();
        let mut cdf = p;
        let r: f64 = rng.random();
        while r > cdf && count < 8 {
            count += 1;
            p *= mean / f64::from(count);
            cdf += p;
        }
        for _ in 0..count {
            // Candidate background pixels with depth in the lower two thirds of the image.
            let mut best: Option<(usize, f32)> = None;
            let mut first: Option<usize> = None;
            for _ in 0..24 {
                let u = rng.random_range(0..w);
                let v = rng.random_range(h / 3..h);
                let i = v * w + u;
                let z = frame.depth_m[i];
                if mask[i] != 0 || !(z.is_finite() && z > 0.5) {
                    continue;
                }
                let c = &frame.rgb[i * 3..i * 3 + 3];
                let mx = c.iter().max().copied().unwrap_or(0);
                let mn = c.iter().min().copied().unwrap_or(0);
                let sat = f32::from(mx - mn) / f32::from(mx.max(1));
                let roadness = (1.0 - 3.0 * sat).max(0.0) * f32::from(mx) / 255.0;
                first.get_or_insert(i);
                if best.is_none_or(|(_, b)| roadness > b) {
                    best = Some((i, roadness));
                }
            }
            let pick = if rng.random::<f64>() < m.road_preference {
                best.map(|b| b.0)
            } else {
                first
            };
            let Some(i) = pick else { continue };
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let z = f64::from(frame.depth_m[i]);
            let centre = frame.world_from_camera * k.unproject(u, v, z);
            let yaw = rng.random_range(0.0..std::f64::consts::TAU);
            let half_len = rng.random_range(0.7..2.0);
            let dir = Vector3::new(yaw.cos(), yaw.sin(), 0.0) * half_len;
            let mean_life_s = m.false_positive_lifetime_s.max(0.0);
            let life_s =
                (-(1.0 - rng.random::<f64>()).ln() * mean_life_s).clamp(0.0, 10.0 * mean_life_s);
            let half_width_m = rng.random_range(0.08..0.2);
            let score = if rng.random::<f64>() < m.confident_false_positive_probability {
                uniform_f32(rng, m.confident_false_positive_score)
            } else {
                uniform_f32(rng, m.false_positive_score)
            };
            self.ghosts.push(Ghost {
                a_world: centre - dir,
                b_world: centre + dir,
                half_width_m,
                score,
                until_s: frame.stamp_s + life_s,
            });
        }
    }
}

/// The pixels of a false positive strip as seen in `frame` (not on true logs).
fn ghost_pixels(g: &Ghost, frame: &Frame, mask: &[u16]) -> Vec<u32> {
    let k = frame.intrinsics;
    let camera_from_world = frame.world_from_camera.inverse();
    let (pa, pb) = (camera_from_world * g.a_world, camera_from_world * g.b_world);
    if pa.z < 0.3 || pb.z < 0.3 {
        return Vec::new();
    }
    let (Some(a), Some(b)) = (k.project(&pa), k.project(&pb)) else {
        return Vec::new();
    };
    let (ra, rb) = (k.fx * g.half_width_m / pa.z, k.fx * g.half_width_m / pb.z);
    let rmax = ra.max(rb);
    let (w, h) = (f64::from(k.width), f64::from(k.height));
    let u0 = (a.0.min(b.0) - rmax).floor().max(0.0);
    let u1 = (a.0.max(b.0) + rmax).ceil().min(w - 1.0);
    let v0 = (a.1.min(b.1) - rmax).floor().max(0.0);
    let v1 = (a.1.max(b.1) + rmax).ceil().min(h - 1.0);
    if u0 > u1 || v0 > v1 {
        return Vec::new();
    }
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = (dx * dx + dy * dy).max(1e-9);
    let mut out = Vec::new();
    for v in v0 as u32..=v1 as u32 {
        for u in u0 as u32..=u1 as u32 {
            let (px, py) = (f64::from(u) - a.0, f64::from(v) - a.1);
            let t = ((px * dx + py * dy) / len2).clamp(0.0, 1.0);
            let (ex, ey) = (px - t * dx, py - t * dy);
            let r = ra + (rb - ra) * t;
            let i = v * k.width + u;
            if ex * ex + ey * ey <= r * r && mask[i as usize] == 0 {
                out.push(i);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{CameraIntrinsics, FrameTruth};
    use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion};

    /// A camera 2 m above flat ground looking down 0.5 rad, with two touching log masks.
    fn frame(index: u64) -> Frame {
        let k = CameraIntrinsics {
            width: 320,
            height: 180,
            fx: 132.5,
            fy: 132.5,
            cx: 160.0,
            cy: 90.0,
        };
        let (w, h) = (320usize, 180usize);
        let mut mask = vec![0u16; w * h];
        for v in 100..115 {
            for u in 40..280 {
                mask[v * w + u] = 1;
            }
        }
        for v in 115..130 {
            for u in 40..280 {
                mask[v * w + u] = 2;
            }
        }
        let tilt: f64 = 0.5;
        let r = Matrix3::new(
            1.0,
            0.0,
            0.0,
            0.0,
            -tilt.sin(),
            tilt.cos(),
            0.0,
            -tilt.cos(),
            -tilt.sin(),
        );
        let pose = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 2.0),
            UnitQuaternion::from_matrix(&r),
        );
        Frame {
            index,
            stamp_s: index as f64 / 15.0,
            intrinsics: k,
            rgb: vec![128; w * h * 3],
            depth_m: vec![4.0; w * h],
            world_from_camera: pose,
            truth: Some(FrameTruth {
                instance_mask: Some(mask),
                world_from_camera: None,
            }),
        }
    }

    #[test]
    fn perfect_model_returns_the_truth() {
        let mut s = OracleSegmenter::new(DetectorErrorModel::perfect());
        let out = s.segment(&frame(0)).unwrap();
        assert_eq!(out.len(), 2);
        let mut sizes: Vec<usize> = out.iter().map(|i| i.pixels.len()).collect();
        sizes.sort_unstable();
        assert_eq!(sizes, vec![240 * 15, 240 * 15]);
        assert!(out.iter().all(|i| (i.score - 1.0).abs() < 1e-6));
        assert_eq!(s.name(), "oracle");
    }

    #[test]
    fn the_masks_fall_short_of_a_log_by_at_most_the_declared_shortfall() {
        // Boundary errors only (the default's bias range and wobble), so each instance is one
        // of the two 240 x 15 logs of `frame`.
        let model = DetectorErrorModel {
            boundary_bias_px: DetectorErrorModel::default().boundary_bias_px,
            boundary_noise_px: DetectorErrorModel::default().boundary_noise_px,
            ..DetectorErrorModel::perfect()
        };
        let mut s = OracleSegmenter::new(model);
        let shortfall = s.mask_shortfall_px();
        assert_eq!(shortfall, 4);
        assert_eq!(
            OracleSegmenter::new(DetectorErrorModel::perfect()).mask_shortfall_px(),
            0
        );
        let w = 320;
        // Pixels from the edge of log 1 (u 40..280, v 100..115) or log 2 (v 115..130).
        let depth_in = |p: u32| {
            let (u, v) = (p % w, p / w);
            let (top, bottom) = if v < 115 { (100, 114) } else { (115, 129) };
            (u - 40).min(279 - u).min(v - top).min(bottom - v)
        };
        let (mut missed_near_edge, mut deepest_miss) = (0, 0);
        for index in 0..30 {
            let out = s.segment(&frame(index)).unwrap();
            assert_eq!(out.len(), 2, "frame {index}");
            for instance in &out {
                let in_mask: std::collections::HashSet<u32> =
                    instance.pixels.iter().copied().collect();
                let upper = instance.pixels.iter().filter(|&&p| p / w < 115).count();
                let rows = if 2 * upper > instance.pixels.len() {
                    100..115
                } else {
                    115..130
                };
                for v in rows {
                    for u in 40..280 {
                        let p = v * w + u;
                        if in_mask.contains(&p) {
                            continue;
                        }
                        assert!(
                            depth_in(p) < shortfall,
                            "frame {index}: pixel ({u}, {v}) {} px inside the log is off its mask",
                            depth_in(p)
                        );
                        missed_near_edge += 1;
                        deepest_miss = deepest_miss.max(depth_in(p));
                    }
                }
            }
        }
        // The masks do fall short (the growth has something to take back), and the bound is
        // near what they lose: 3 pixels deep (depths 0-2) against the declared 4.
        assert!(missed_near_edge > 1000, "{missed_near_edge}");
        assert!(
            deepest_miss + 2 >= shortfall,
            "deepest miss {deepest_miss} px in"
        );
    }

    #[test]
    fn frame_without_truth_is_an_error() {
        let mut f = frame(0);
        f.truth = None;
        let mut s = OracleSegmenter::new(DetectorErrorModel::default());
        assert!(matches!(
            s.segment(&f),
            Err(SegmentError::MissingInput { .. })
        ));
        let mut f = frame(0);
        f.depth_m.pop();
        assert!(matches!(s.segment(&f), Err(SegmentError::WrongSize { .. })));
    }

    #[test]
    fn default_model_misses_merges_and_hallucinates() {
        let model = DetectorErrorModel {
            // One new ghost per frame at 15 Hz, living about 15 frames.
            false_positives_per_s: 15.0,
            false_positive_lifetime_s: 1.0,
            merge_probability: 0.3,
            ..DetectorErrorModel::default()
        };
        let mut s = OracleSegmenter::new(model.clone());
        let (mut found, mut ghosts, mut merged) = (0, 0, 0);
        let mut ghost_scores = Vec::new();
        let mut sizes = Vec::new();
        for i in 0..200 {
            for inst in s.segment(&frame(i)).unwrap() {
                let on_log = inst
                    .pixels
                    .iter()
                    .filter(|&&p| (100..130).contains(&(p / 320)) && (40..280).contains(&(p % 320)))
                    .count();
                if on_log * 2 > inst.pixels.len() {
                    found += 1;
                    if inst.pixels.len() > 240 * 22 {
                        merged += 1;
                    } else {
                        sizes.push(inst.pixels.len());
                    }
                } else {
                    ghosts += 1;
                    ghost_scores.push(inst.score);
                }
            }
        }
        // Two logs in 200 frames: some missed, some merged, boundary noise changes sizes.
        assert!(found < 380 && found > 150, "found {found}");
        assert!(merged > 5, "merged {merged}");
        assert!(sizes.iter().any(|&s| s != 3600));
        assert!(ghosts > 50, "ghosts {ghosts}");
        // Most ghosts score low, a few (the confident ones) pass a 0.4 threshold.
        let confident = ghost_scores.iter().filter(|&&s| s >= 0.4).count();
        assert!(
            confident > 0 && confident * 4 < ghosts,
            "{confident} of {ghosts} ghosts score 0.4 or more"
        );
        assert!(ghost_scores.iter().all(|&s| s < 0.65));
        // Deterministic: the same model and frames give the same output.
        let mut a = OracleSegmenter::new(model.clone());
        let mut b = OracleSegmenter::new(model);
        for i in 0..20 {
            assert_eq!(a.segment(&frame(i)).unwrap(), b.segment(&frame(i)).unwrap());
        }
    }
}
