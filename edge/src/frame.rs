//! The data every pipeline stage shares: a camera frame, its intrinsics, its pose, and the
//! instance masks a segmenter finds in it.
//!
//! Conventions (used everywhere in the edge):
//! - Images are row-major, origin top-left, pixel `(u, v)` at index `v * width + u`.
//! - The camera frame is the optical frame: x right, y down, z forward (metres).
//! - The world frame is z up (metres). `world_from_camera * point_in_camera = point_in_world`.
//! - Depth is metres along the optical axis (z), not along the ray; `0.0` or non-finite = no depth.

use nalgebra::{Isometry3, Point3};

/// Pinhole intrinsics of a rectified camera (pixels).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraIntrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl CameraIntrinsics {
    /// Number of pixels in one image.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Back-projects pixel centre `(u, v)` at depth `z_m` into the camera frame.
    pub fn unproject(&self, u: f64, v: f64, z_m: f64) -> Point3<f64> {
        Point3::new(
            (u - self.cx) * z_m / self.fx,
            (v - self.cy) * z_m / self.fy,
            z_m,
        )
    }

    /// Projects a camera-frame point to pixel coordinates; `None` behind the camera.
    pub fn project(&self, point_in_camera: &Point3<f64>) -> Option<(f64, f64)> {
        (point_in_camera.z > 1e-9).then(|| {
            (
                self.fx * point_in_camera.x / point_in_camera.z + self.cx,
                self.fy * point_in_camera.y / point_in_camera.z + self.cy,
            )
        })
    }
}

/// One stereo-camera frame as the pipeline receives it.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Frame number within its source, from 0.
    pub index: u64,
    /// Capture time in seconds since the source's start (recordings: their own timestamps).
    pub stamp_s: f64,
    pub intrinsics: CameraIntrinsics,
    /// RGB, 8 bits per channel, `width * height * 3` bytes.
    pub rgb: Vec<u8>,
    /// Metric depth along the optical axis, `width * height` values; `0.0` or NaN = no depth.
    pub depth_m: Vec<f32>,
    /// The camera pose the pipeline uses (in the simulator: the drifting SLAM-like pose).
    pub world_from_camera: Isometry3<f64>,
    /// What really was there, when the source knows (simulator, recordings with truth files).
    pub truth: Option<FrameTruth>,
}

/// Ground truth that comes with a frame from the simulator or a recording with truth files.
#[derive(Clone, Debug)]
pub struct FrameTruth {
    /// Instance ids per pixel, `width * height` values: 0 = background, k = log id k.
    pub instance_mask: Option<Vec<u16>>,
    /// The true camera pose (without SLAM drift), when known.
    pub world_from_camera: Option<Isometry3<f64>>,
}

/// A log as it truly lies in the world: a truncated cone between two axis end centres.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LogTruth {
    pub id: u16,
    /// Centre of the small end face, world frame (m).
    pub small_end: Point3<f64>,
    /// Centre of the large end face, world frame (m).
    pub large_end: Point3<f64>,
    pub small_diameter_m: f64,
    pub large_diameter_m: f64,
}

impl LogTruth {
    /// The log as `loggrip_common::graspable` describes it (radii from the diameters).
    pub fn frustum(&self) -> loggrip_common::graspable::Frustum {
        loggrip_common::graspable::Frustum {
            small_end: self.small_end,
            large_end: self.large_end,
            small_radius_m: self.small_diameter_m / 2.0,
            large_radius_m: self.large_diameter_m / 2.0,
        }
    }
}

/// One object instance found by a segmenter.
#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    /// Confidence in 0..=1.
    pub score: f32,
    /// Pixel indices (`v * width + u`) covered by the mask, sorted ascending, no duplicates.
    pub pixels: Vec<u32>,
    /// Bounding box of `pixels`: `[u_min, v_min, u_max, v_max]`, inclusive.
    pub bbox_px: [u32; 4],
}

impl Instance {
    /// Builds an instance from its mask pixels (any order); `None` for an empty mask.
    pub fn from_pixels(score: f32, mut pixels: Vec<u32>, width: u32) -> Option<Self> {
        if pixels.is_empty() || width == 0 {
            return None;
        }
        pixels.sort_unstable();
        pixels.dedup();
        let mut bbox_px = [u32::MAX, u32::MAX, 0, 0];
        for &p in &pixels {
            let (u, v) = (p % width, p / width);
            bbox_px[0] = bbox_px[0].min(u);
            bbox_px[1] = bbox_px[1].min(v);
            bbox_px[2] = bbox_px[2].max(u);
            bbox_px[3] = bbox_px[3].max(v);
        }
        Some(Self {
            score,
            pixels,
            bbox_px,
        })
    }
}

/// Turns a frame into instance masks. The oracle (simulator truth + detector error model) and
/// the ONNX model both implement it, so every later stage is the same for both.
pub trait Segmenter {
    /// Short name for reports (`oracle`, `onnx`).
    fn name(&self) -> &str;
    /// Finds the log instances in `frame`, in no particular order (unsorted).
    fn segment(&mut self, frame: &Frame) -> Result<Vec<Instance>, SegmentError>;
    /// How far (pixels) this segmenter's masks may stop short of a log's silhouette. The fused
    /// method grows each mask that far onto its log's modelled surface
    /// (`FusedConfig::mask_grow_px`): no farther, for every pixel past the mask's edge that the
    /// growth takes from a mask that was whole is another log's, or the ground's.
    fn mask_shortfall_px(&self) -> u32;
}

/// Why a segmenter could not process a frame.
#[derive(Debug, thiserror::Error)]
pub enum SegmentError {
    #[error("frame {frame}: the {segmenter} segmenter needs {what}, which this frame lacks")]
    MissingInput {
        segmenter: String,
        frame: u64,
        what: &'static str,
    },
    #[error("frame {frame}: image is {found_w}x{found_h}, expected {expected_w}x{expected_h}")]
    WrongSize {
        frame: u64,
        found_w: u32,
        found_h: u32,
        expected_w: u32,
        expected_h: u32,
    },
    #[error("frame {frame}: {detail}")]
    Backend { frame: u64, detail: String },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_inverts_unproject() {
        let k = CameraIntrinsics {
            width: 1280,
            height: 720,
            fx: 700.0,
            fy: 700.0,
            cx: 640.0,
            cy: 360.0,
        };
        let p = k.unproject(100.5, 600.25, 4.2);
        let (u, v) = k.project(&p).expect("in front");
        assert!((u - 100.5).abs() < 1e-9 && (v - 600.25).abs() < 1e-9);
        assert!(k.project(&Point3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn instance_bbox_covers_its_pixels() {
        let inst = Instance::from_pixels(0.9, vec![25, 3, 12, 12], 10).expect("non-empty");
        assert_eq!(inst.pixels, vec![3, 12, 25]);
        assert_eq!(inst.bbox_px, [2, 0, 5, 2]);
        assert!(Instance::from_pixels(0.9, vec![], 10).is_none());
    }
}
