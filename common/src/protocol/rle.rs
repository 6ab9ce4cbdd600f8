//! Run-length encoded instance masks.
//!
//! A mask travels relative to its bounding box: the box's pixels in row-major order (left to
//! right, top to bottom), as alternating runs of "outside" and "inside", starting with an
//! "outside" run that may be 0. The runs sum to the box's area. A log mask of 300x80 pixels
//! typically needs 2 runs per row, about 0.6 kB as postcard varints, against 24 kB as a bitmap.

use serde::{Deserialize, Serialize};

use super::types::BoxPx;

/// An instance mask inside its bounding box; see the module docs for the layout.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct RleMask {
    pub runs: Vec<u32>,
}

impl RleMask {
    /// Encodes the pixels `pixels` (image indices `v * image_width + u`, sorted ascending, all
    /// inside `bbox`) as runs over `bbox`. Pixels outside the box are ignored.
    pub fn from_sorted_pixels(bbox: BoxPx, image_width: u32, pixels: &[u32]) -> Self {
        let box_w = u64::from(bbox.width());
        let mut runs = Vec::new();
        // Position (in box-local row-major order) just past the last run emitted.
        let mut cursor: u64 = 0;
        let mut inside_end: Option<u64> = None; // end of the inside run being grown
        let mut inside_start: u64 = 0;
        for &p in pixels {
            let (u, v) = (p % image_width.max(1), p / image_width.max(1));
            if u < bbox.u_min || u > bbox.u_max || v < bbox.v_min || v > bbox.v_max {
                continue;
            }
            let local = u64::from(v - bbox.v_min) * box_w + u64::from(u - bbox.u_min);
            match inside_end {
                Some(end) if local == end => inside_end = Some(end + 1),
                Some(end) if local < end => {} // duplicate or unsorted: already covered
                _ => {
                    if let Some(end) = inside_end {
                        runs.push(clamp_run(inside_start - cursor));
                        runs.push(clamp_run(end - inside_start));
                        cursor = end;
                    }
                    inside_start = local;
                    inside_end = Some(local + 1);
                }
            }
        }
        if let Some(end) = inside_end {
            runs.push(clamp_run(inside_start - cursor));
            runs.push(clamp_run(end - inside_start));
            cursor = end;
        }
        let tail = bbox.area_px().saturating_sub(cursor);
        if tail > 0 {
            runs.push(clamp_run(tail));
        }
        Self { runs }
    }

    /// Number of "inside" pixels.
    pub fn covered_px(&self) -> u64 {
        self.runs
            .iter()
            .skip(1)
            .step_by(2)
            .map(|&r| u64::from(r))
            .sum()
    }

    /// Sum of all runs: equals the box area in a valid mask.
    pub fn total_px(&self) -> u64 {
        self.runs.iter().map(|&r| u64::from(r)).sum()
    }

    /// The covered pixels as image indices, ascending. Call only on a mask that passed
    /// validation against `bbox` (decode does this), else the result is cut at the box's end.
    pub fn to_sorted_pixels(&self, bbox: BoxPx, image_width: u32) -> Vec<u32> {
        let box_w = u64::from(bbox.width());
        let area = bbox.area_px();
        let mut out = Vec::with_capacity(usize::try_from(self.covered_px().min(area)).unwrap_or(0));
        let mut pos: u64 = 0;
        for (i, &run) in self.runs.iter().enumerate() {
            let end = (pos + u64::from(run)).min(area);
            if i % 2 == 1 {
                for local in pos..end {
                    let u = u64::from(bbox.u_min) + local % box_w;
                    let v = u64::from(bbox.v_min) + local / box_w;
                    if let Ok(idx) = u32::try_from(v * u64::from(image_width) + u) {
                        out.push(idx);
                    }
                }
            }
            pos = end;
        }
        out
    }

    /// `None` when the runs cover `bbox` exactly and only the first run is 0; else the problem.
    pub fn problem(&self, bbox: BoxPx) -> Option<String> {
        if let Some(i) = self.runs.iter().skip(1).position(|&r| r == 0) {
            return Some(format!(
                "run {} is empty (only the first run may be 0)",
                i + 1
            ));
        }
        let total = self.total_px();
        let area = bbox.area_px();
        (total != area).then(|| format!("runs cover {total} pixels, the box has {area}"))
    }
}

fn clamp_run(n: u64) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOX: BoxPx = BoxPx {
        u_min: 2,
        v_min: 1,
        u_max: 5,
        v_max: 3,
    };

    #[test]
    fn round_trip_small_mask() {
        // 10-pixel-wide image; box 4x3 at (2,1).
        let pixels = vec![12, 13, 24, 25, 33, 35];
        let rle = RleMask::from_sorted_pixels(BOX, 10, &pixels);
        assert_eq!(rle.runs, vec![0, 2, 4, 2, 1, 1, 1, 1]);
        assert_eq!(rle.problem(BOX), None);
        assert_eq!(rle.covered_px(), 6);
        assert_eq!(rle.to_sorted_pixels(BOX, 10), pixels);
    }

    #[test]
    fn empty_and_full_masks() {
        let empty = RleMask::from_sorted_pixels(BOX, 10, &[]);
        assert_eq!(empty.runs, vec![12]);
        assert_eq!(empty.problem(BOX), None);
        let all: Vec<u32> = (1..=3)
            .flat_map(|v| (2..=5).map(move |u| v * 10 + u))
            .collect();
        let full = RleMask::from_sorted_pixels(BOX, 10, &all);
        assert_eq!(full.runs, vec![0, 12]);
        assert_eq!(full.to_sorted_pixels(BOX, 10), all);
    }

    #[test]
    fn problems_are_named() {
        assert!(
            RleMask { runs: vec![5] }
                .problem(BOX)
                .is_some_and(|p| p.contains("12"))
        );
        assert!(
            RleMask {
                runs: vec![6, 0, 6]
            }
            .problem(BOX)
            .is_some_and(|p| p.contains("run 1"))
        );
        // A hostile mask never produces pixels outside its box.
        let hostile = RleMask {
            runs: vec![0, u32::MAX, u32::MAX],
        };
        assert_eq!(hostile.to_sorted_pixels(BOX, 10).len(), 12);
    }
}
