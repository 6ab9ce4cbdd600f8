//! The organized point cloud of a depth frame: one 3D point per pixel, or none where the pixel has
//! no depth.
//!
//! Design: the cloud is a *view* ([`DepthCloud`]) over the frame's depth image and intrinsics, not
//! a copy. Grip estimation only needs the points under a few masks (a few percent of a 1280x720
//! frame), so unprojecting every pixel up front would cost more than the estimation itself.
//! [`DepthCloud::new`] precomputes the per-column and per-row ray slopes, `(u - cx) / fx` and
//! `(v - cy) / fy`, so a point costs two multiplications. [`DepthCloud::to_points_in_camera`]
//! materialises the whole organized cloud when a consumer (a viewer, a test) wants it.
//!
//! Validity: depth is metres along the optical axis (see [`crate::frame`]); `0.0`, negative and
//! non-finite values mean "no depth" and such pixels are skipped, never turned into points.
//! Points are in the camera's optical frame (x right, y down, z forward); `world_from_camera`
//! (the frame's pose) takes them to the world.

use nalgebra::{Isometry3, Point3};

use crate::frame::{CameraIntrinsics, Frame};

/// Why a depth image and intrinsics cannot form a cloud.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CloudError {
    #[error("depth image has {found} values, intrinsics {width}x{height} need {expected}")]
    DepthSizeMismatch {
        found: usize,
        expected: usize,
        width: u32,
        height: u32,
    },
    #[error("intrinsics are unusable: fx {fx}, fy {fy}, cx {cx}, cy {cy}")]
    BadIntrinsics { fx: f64, fy: f64, cx: f64, cy: f64 },
}

/// `true` for a usable depth value (finite and positive).
#[inline]
pub fn is_valid_depth(depth_m: f32) -> bool {
    depth_m.is_finite() && depth_m > 0.0
}

/// An organized point cloud: a view over a depth image and its intrinsics.
#[derive(Clone, Debug)]
pub struct DepthCloud<'a> {
    depth_m: &'a [f32],
    width: u32,
    height: u32,
    /// `(u - cx) / fx` for every column `u` (pixel centres at integer coordinates).
    x_slope_by_column: Vec<f64>,
    /// `(v - cy) / fy` for every row `v`.
    y_slope_by_row: Vec<f64>,
}

impl<'a> DepthCloud<'a> {
    /// A cloud over `depth_m` (row-major, `width * height` values).
    pub fn new(depth_m: &'a [f32], intrinsics: &CameraIntrinsics) -> Result<Self, CloudError> {
        let expected = intrinsics.pixel_count();
        if depth_m.len() != expected {
            return Err(CloudError::DepthSizeMismatch {
                found: depth_m.len(),
                expected,
                width: intrinsics.width,
                height: intrinsics.height,
            });
        }
        let CameraIntrinsics { fx, fy, cx, cy, .. } = *intrinsics;
        let usable = fx.is_finite()
            && fy.is_finite()
            && cx.is_finite()
            && cy.is_finite()
            && fx.abs() > 1e-9
            && fy.abs() > 1e-9;
        if !usable {
            return Err(CloudError::BadIntrinsics { fx, fy, cx, cy });
        }
        Ok(Self {
            depth_m,
            width: intrinsics.width,
            height: intrinsics.height,
            x_slope_by_column: (0..intrinsics.width)
                .map(|u| (f64::from(u) - cx) / fx)
                .collect(),
            y_slope_by_row: (0..intrinsics.height)
                .map(|v| (f64::from(v) - cy) / fy)
                .collect(),
        })
    }

    /// The cloud of a frame's depth image.
    pub fn from_frame(frame: &'a Frame) -> Result<Self, CloudError> {
        Self::new(&frame.depth_m, &frame.intrinsics)
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// Number of pixels (valid or not).
    pub fn len(&self) -> usize {
        self.depth_m.len()
    }

    pub fn is_empty(&self) -> bool {
        self.depth_m.is_empty()
    }

    /// Number of pixels with valid depth (scans the whole image).
    pub fn valid_count(&self) -> usize {
        self.depth_m.iter().filter(|&&d| is_valid_depth(d)).count()
    }

    /// The point of pixel index `pixel` (`v * width + u`), camera frame; `None` without depth or
    /// outside the image.
    #[inline]
    pub fn point_in_camera(&self, pixel: u32) -> Option<Point3<f64>> {
        let depth_m = *self.depth_m.get(pixel as usize)?;
        if !is_valid_depth(depth_m) {
            return None;
        }
        let (u, v) = (pixel % self.width, pixel / self.width);
        let z_m = f64::from(depth_m);
        Some(Point3::new(
            self.x_slope_by_column[u as usize] * z_m,
            self.y_slope_by_row[v as usize] * z_m,
            z_m,
        ))
    }

    /// The depth of pixel index `pixel` (m); `None` without depth or outside the image.
    #[inline]
    pub fn depth_at(&self, pixel: u32) -> Option<f64> {
        let depth_m = *self.depth_m.get(pixel as usize)?;
        is_valid_depth(depth_m).then_some(f64::from(depth_m))
    }

    /// The point of pixel `(u, v)`, camera frame; `None` without depth or outside the image.
    pub fn point_at(&self, u: u32, v: u32) -> Option<Point3<f64>> {
        (u < self.width && v < self.height)
            .then(|| self.point_in_camera(v * self.width + u))
            .flatten()
    }

    /// Appends the camera-frame points under `mask_pixels` (pixel indices) to `points_in_camera`
    /// (cleared first, so a caller can reuse its buffer) and says how many pixels were skipped.
    pub fn collect_under_mask(
        &self,
        mask_pixels: &[u32],
        points_in_camera: &mut Vec<Point3<f64>>,
    ) -> MaskSkips {
        points_in_camera.clear();
        points_in_camera.reserve(mask_pixels.len());
        let mut skips = MaskSkips::default();
        // Masks are sorted by pixel index, so the row changes rarely: divide only when it does.
        let (mut row_start, mut row_end, mut y_slope) = (0_u32, 0_u32, 0.0_f64);
        for &pixel in mask_pixels {
            let Some(&depth_m) = self.depth_m.get(pixel as usize) else {
                skips.outside_image += 1;
                continue;
            };
            if !is_valid_depth(depth_m) {
                skips.no_depth += 1;
                continue;
            }
            if pixel < row_start || pixel >= row_end {
                let v = pixel / self.width;
                row_start = v * self.width;
                row_end = row_start + self.width;
                y_slope = self.y_slope_by_row[v as usize];
            }
            let z_m = f64::from(depth_m);
            let x_slope = self.x_slope_by_column[(pixel - row_start) as usize];
            points_in_camera.push(Point3::new(x_slope * z_m, y_slope * z_m, z_m));
        }
        skips
    }

    /// The camera-frame points under `mask_pixels`, in mask order (unsorted by depth).
    pub fn points_under_mask(&self, mask_pixels: &[u32]) -> Vec<Point3<f64>> {
        let mut points = Vec::new();
        self.collect_under_mask(mask_pixels, &mut points);
        points
    }

    /// The world-frame points under `mask_pixels`.
    pub fn points_under_mask_in_world(
        &self,
        mask_pixels: &[u32],
        world_from_camera: &Isometry3<f64>,
    ) -> Vec<Point3<f64>> {
        self.points_under_mask(mask_pixels)
            .into_iter()
            .map(|p| world_from_camera * p)
            .collect()
    }

    /// The whole organized cloud, camera frame: entry `v * width + u`, `None` where there is no
    /// depth.
    pub fn to_points_in_camera(&self) -> Vec<Option<Point3<f64>>> {
        (0..self.depth_m.len() as u32)
            .map(|pixel| self.point_in_camera(pixel))
            .collect()
    }

    /// The whole organized cloud, world frame.
    pub fn to_points_in_world(
        &self,
        world_from_camera: &Isometry3<f64>,
    ) -> Vec<Option<Point3<f64>>> {
        (0..self.depth_m.len() as u32)
            .map(|pixel| self.point_in_camera(pixel).map(|p| world_from_camera * p))
            .collect()
    }
}

/// Mask pixels that gave no point.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MaskSkips {
    /// Pixels whose depth was 0, negative or non-finite.
    pub no_depth: usize,
    /// Pixel indices beyond the image (a malformed mask).
    pub outside_image: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn intrinsics() -> CameraIntrinsics {
        CameraIntrinsics {
            width: 4,
            height: 3,
            fx: 2.0,
            fy: 4.0,
            cx: 1.5,
            cy: 1.0,
        }
    }

    #[test]
    fn points_match_unproject_and_skip_missing_depth() {
        let k = intrinsics();
        let mut depth = vec![2.0_f32; 12];
        depth[1] = 0.0;
        depth[2] = f32::NAN;
        depth[3] = -1.0;
        depth[4] = f32::INFINITY;
        let cloud = DepthCloud::new(&depth, &k).expect("cloud");
        assert_eq!(cloud.valid_count(), 8);
        for pixel in 0..12_u32 {
            let (u, v) = (pixel % 4, pixel / 4);
            let got = cloud.point_in_camera(pixel);
            if (1..=4).contains(&pixel) {
                assert!(got.is_none());
            } else {
                let want = k.unproject(f64::from(u), f64::from(v), 2.0);
                assert!((got.expect("valid") - want).norm() < 1e-12);
                assert_eq!(cloud.point_at(u, v), got);
            }
        }
        assert!(cloud.point_at(4, 0).is_none());
        assert!(cloud.point_in_camera(12).is_none());
        let organized = cloud.to_points_in_camera();
        assert_eq!(organized.len(), 12);
        assert_eq!(organized.iter().flatten().count(), 8);
    }

    #[test]
    fn mask_points_count_their_skips() {
        let mut depth = vec![3.0_f32; 12];
        depth[5] = 0.0;
        let cloud = DepthCloud::new(&depth, &intrinsics()).expect("cloud");
        let mut points = vec![Point3::origin(); 7];
        let skips = cloud.collect_under_mask(&[0, 5, 6, 99], &mut points);
        assert_eq!(points.len(), 2);
        assert_eq!(
            skips,
            MaskSkips {
                no_depth: 1,
                outside_image: 1
            }
        );
        let world_from_camera = Isometry3::from_parts(
            Translation3::new(1.0, 2.0, 3.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.3),
        );
        let in_world = cloud.points_under_mask_in_world(&[0, 6], &world_from_camera);
        assert!((in_world[1] - world_from_camera * points[1]).norm() < 1e-12);
        let organized = cloud.to_points_in_world(&world_from_camera);
        assert_eq!(organized[6], Some(in_world[1]));
    }

    #[test]
    fn unsorted_masks_give_the_same_points() {
        let depth: Vec<f32> = (0..12).map(|i| 1.0 + i as f32 * 0.5).collect();
        let cloud = DepthCloud::new(&depth, &intrinsics()).expect("cloud");
        let mask = [11, 0, 5, 4, 3, 8, 7];
        let points = cloud.points_under_mask(&mask);
        for (p, &pixel) in points.iter().zip(&mask) {
            assert_eq!(Some(*p), cloud.point_in_camera(pixel));
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let depth = vec![1.0_f32; 11];
        assert!(matches!(
            DepthCloud::new(&depth, &intrinsics()),
            Err(CloudError::DepthSizeMismatch { found: 11, .. })
        ));
        let mut k = intrinsics();
        k.fx = f64::NAN;
        assert!(matches!(
            DepthCloud::new(&[1.0; 12], &k),
            Err(CloudError::BadIntrinsics { .. })
        ));
    }
}
