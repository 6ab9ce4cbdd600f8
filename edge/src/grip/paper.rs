//! The paper's grip estimator, exactly as published (METHOD.md, "the paper method").
//!
//! For every candidate instance (tracked in the previous and the current frame):
//! 1. the 3D points under its mask (camera frame, pixels without depth skipped);
//! 2. their centroid `g` (biased towards the visible side and inside the log);
//! 3. the grip point `gs` = the measured point nearest to `g` (so it lies on the log surface);
//! 4. the orientation = the eigenvector of the largest eigenvalue of the points' covariance (PCA,
//!    nalgebra's `SymmetricEigen`).
//!
//! Then the shared selection ([`super::select_proposal`]): within 2.7 m to 6.0 m of the camera,
//! the candidate closest to the camera is proposed; nothing when none qualifies. Scores are not
//! used (the paper used every detection whatever its score).
//!
//! The paper method does not know the axis point under the grip (`axis_point_in_world` is
//! `None`); it reports the centroid, as every estimate does.
//!
//! Cost: two passes over each mask's points (moments, then nearest point and extents), in f64
//! with the moments taken about the first point so that the covariance does not lose precision.

use nalgebra::{Matrix3, Point3, SymmetricEigen, Unit, Vector3};

use super::{GripEstimate, GripEstimator, GripInput, GripOutput, SelectionConfig, SkipReason};
use crate::cloud::DepthCloud;
use crate::track::TrackedInstance;

/// The paper method's parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PaperConfig {
    /// Working range and proposal rule.
    pub selection: SelectionConfig,
    /// Fewest valid 3D points for an estimate (a one-pixel mask is bad input). Not in the paper,
    /// which does not say; 10 points is far below any real log mask.
    pub min_points: usize,
    /// Also estimate instances that are not candidates (for display and diagnosis); they are
    /// never proposed. The paper does not (`false`).
    pub estimate_non_candidates: bool,
}

impl Default for PaperConfig {
    fn default() -> Self {
        Self {
            selection: SelectionConfig::default(),
            min_points: 10,
            estimate_non_candidates: false,
        }
    }
}

/// The shape of one instance's points, camera frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskGeometry {
    pub point_count: usize,
    pub centroid_in_camera: Point3<f64>,
    /// The measured point nearest to the centroid.
    pub nearest_point_in_camera: Point3<f64>,
    /// Major principal axis, unit, sign chosen to point towards image right (`x >= 0`; for an
    /// axis along the optical axis, away from the camera).
    pub major_axis_in_camera: Unit<Vector3<f64>>,
    /// Covariance eigenvalues, descending (m²).
    pub eigenvalues_m2: [f64; 3],
    /// Extent (max - min) along the major, middle and minor principal axes (m).
    pub extent_m: [f64; 3],
}

/// Centroid, PCA and nearest-to-centroid point of the points under `mask_pixels`.
/// `points` is a scratch buffer (reused across calls).
pub fn mask_geometry(
    cloud: &DepthCloud<'_>,
    mask_pixels: &[u32],
    min_points: usize,
    points: &mut Vec<Point3<f64>>,
) -> Result<MaskGeometry, SkipReason> {
    if mask_pixels.is_empty() {
        return Err(SkipReason::EmptyMask);
    }
    let skips = cloud.collect_under_mask(mask_pixels, points);
    if skips.outside_image > 0 {
        return Err(SkipReason::MaskOutsideImage);
    }
    if points.is_empty() {
        return Err(SkipReason::NoDepthUnderMask);
    }
    if points.len() < min_points.max(1) {
        return Err(SkipReason::TooFewPoints);
    }
    geometry_of_points(points)
}

/// [`mask_geometry`] on points already collected (at least one).
pub fn geometry_of_points(points: &[Point3<f64>]) -> Result<MaskGeometry, SkipReason> {
    let Some(origin) = points.first().copied() else {
        return Err(SkipReason::NoDepthUnderMask);
    };
    // Pass 1: first and second moments about the first point.
    let (mut sx, mut sy, mut sz) = (0.0, 0.0, 0.0);
    let (mut sxx, mut sxy, mut sxz, mut syy, mut syz, mut szz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for p in points {
        let (x, y, z) = (p.x - origin.x, p.y - origin.y, p.z - origin.z);
        sx += x;
        sy += y;
        sz += z;
        sxx += x * x;
        sxy += x * y;
        sxz += x * z;
        syy += y * y;
        syz += y * z;
        szz += z * z;
    }
    let n = points.len() as f64;
    let mean = Vector3::new(sx / n, sy / n, sz / n);
    let centroid = origin + mean;
    let covariance = Matrix3::new(
        sxx / n - mean.x * mean.x,
        sxy / n - mean.x * mean.y,
        sxz / n - mean.x * mean.z,
        sxy / n - mean.x * mean.y,
        syy / n - mean.y * mean.y,
        syz / n - mean.y * mean.z,
        sxz / n - mean.x * mean.z,
        syz / n - mean.y * mean.z,
        szz / n - mean.z * mean.z,
    );
    if !covariance.iter().all(|c| c.is_finite()) {
        return Err(SkipReason::DegenerateShape);
    }
    let eigen =
        SymmetricEigen::try_new(covariance, 1e-12, 100).ok_or(SkipReason::DegenerateShape)?;
    let mut order = [0_usize, 1, 2];
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let eigenvalues_m2 = order.map(|i| eigen.eigenvalues[i]);
    // No dominant direction: a single point, or all points equal.
    if !(eigenvalues_m2[0].is_finite() && eigenvalues_m2[0] > 1e-12) {
        return Err(SkipReason::DegenerateShape);
    }
    let axes = order.map(|i| eigen.eigenvectors.column(i).into_owned());
    let mut major = axes[0];
    if major.x < 0.0 || (major.x == 0.0 && major.z < 0.0) {
        major = -major;
    }
    let major_axis_in_camera = Unit::try_new(major, 1e-9).ok_or(SkipReason::DegenerateShape)?;

    // Pass 2: the point nearest to the centroid, and the extents along the principal axes.
    let mut nearest = origin;
    let mut nearest_d2 = f64::INFINITY;
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        let d = p - centroid;
        let d2 = d.norm_squared();
        if d2 < nearest_d2 {
            nearest_d2 = d2;
            nearest = *p;
        }
        for k in 0..3 {
            let s = d.dot(&axes[k]);
            lo[k] = lo[k].min(s);
            hi[k] = hi[k].max(s);
        }
    }
    let extent_m = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    let finite = centroid.coords.iter().all(|c| c.is_finite())
        && nearest.coords.iter().all(|c| c.is_finite());
    if !finite {
        return Err(SkipReason::DegenerateShape);
    }
    Ok(MaskGeometry {
        point_count: points.len(),
        centroid_in_camera: centroid,
        nearest_point_in_camera: nearest,
        major_axis_in_camera,
        eigenvalues_m2,
        extent_m,
    })
}

/// The paper method.
#[derive(Clone, Debug, Default)]
pub struct PaperEstimator {
    config: PaperConfig,
    points: Vec<Point3<f64>>,
}

impl PaperEstimator {
    pub fn new(config: PaperConfig) -> Self {
        Self {
            config,
            points: Vec::new(),
        }
    }

    pub fn config(&self) -> &PaperConfig {
        &self.config
    }
}

impl GripEstimator for PaperEstimator {
    fn name(&self) -> &'static str {
        "paper"
    }

    fn estimate(&mut self, input: &GripInput<'_>) -> GripOutput {
        let mut out = GripOutput::default();
        let world_from_camera = &input.frame.world_from_camera;
        let (mut tried, mut without_depth) = (0_usize, 0_usize);
        for (index, instance) in input.instances.iter().enumerate() {
            let track = input.track_of(index);
            let candidate = track.is_some_and(TrackedInstance::is_candidate);
            if !candidate {
                let reason = if track.is_none() {
                    SkipReason::NotTracked
                } else {
                    SkipReason::NotTrackedInPreviousFrame
                };
                out.skips.add(reason);
                if !self.config.estimate_non_candidates {
                    continue;
                }
            }
            tried += 1;
            let geometry = match mask_geometry(
                &input.cloud,
                &instance.pixels,
                self.config.min_points,
                &mut self.points,
            ) {
                Ok(geometry) => geometry,
                Err(reason) => {
                    if reason == SkipReason::NoDepthUnderMask {
                        without_depth += 1;
                    }
                    out.skips.add(reason);
                    continue;
                }
            };
            let grip = geometry.nearest_point_in_camera;
            out.estimates.push(GripEstimate {
                instance: index,
                track_id: track.map(|t| t.track_id),
                candidate,
                score: instance.score,
                grip_point_in_camera: grip,
                grip_point_in_world: world_from_camera * grip,
                axis_point_in_world: None,
                axis_in_camera: geometry.major_axis_in_camera,
                axis_in_world: world_from_camera.rotation * geometry.major_axis_in_camera,
                range_m: grip.coords.norm(),
                point_count: geometry.point_count,
                centroid_in_camera: geometry.centroid_in_camera,
                centroid_in_world: world_from_camera * geometry.centroid_in_camera,
                extent_m: geometry.extent_m,
                log_model: None,
                sigma_m: None,
                axial_gate_m: None,
                grasp_probability: None,
            });
        }
        if tried > 0 && without_depth == tried {
            out.skips.add(SkipReason::NoValidDepth);
        }
        out.proposed =
            super::select_proposal(&out.estimates, &self.config.selection, &mut out.skips);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{Instance, LogTruth};
    use crate::grip::estimate_frame;
    use crate::grip::synthetic::{self, Scene};
    use crate::track::TrackId;
    use nalgebra::{Point3, Quaternion, UnitQuaternion};

    // Returns an Option because it stands where the tracker's `per_instance` entries go.
    #[allow(clippy::unnecessary_wraps)]
    fn candidate(instance: usize) -> Option<TrackedInstance> {
        Some(TrackedInstance {
            instance,
            track_id: TrackId(instance as u64 + 1),
            new_track: false,
            reported: true,
            matched_previous_frame: true,
            reported_previous_frame: true,
            hits: 5,
            hit_streak: 5,
            age_frames: 5,
        })
    }

    fn one_log_scene(log: LogTruth, camera: Point3<f64>, heading: f64, tilt: f64) -> Scene {
        Scene {
            intrinsics: synthetic::zed_720p(),
            world_from_camera: synthetic::camera_pose(camera, heading, tilt),
            logs: vec![log],
            ground: true,
        }
    }

    /// A 4 m cylinder of radius 0.15 m lying across the view 4 m ahead, camera 2 m up, facing
    /// the log's middle: the grip point is the surface point on the perpendicular from the axis
    /// towards the camera, and the PCA axis is the log axis.
    #[test]
    fn cylinder_axis_and_nearest_surface_point() {
        let log =
            synthetic::log_on_ground(1, (4.0, 0.0), std::f64::consts::FRAC_PI_2, 4.0, 0.3, 0.3);
        let scene = one_log_scene(log, Point3::new(0.0, 0.0, 2.0), 0.0, 0.4);
        let rendered = synthetic::render(&scene, 0);
        assert_eq!(rendered.instances.len(), 1);
        let tracks = [candidate(0)];
        let mut paper = PaperEstimator::default();
        let out = estimate_frame(&mut paper, &rendered.frame, &rendered.instances, &tracks);
        let estimate = out.proposal().expect("a proposal");
        assert_eq!(out.skips.total(), 0);

        let axis_true = (log.large_end - log.small_end).normalize();
        let cos = estimate.axis_in_world.dot(&axis_true).abs();
        assert!(
            cos > (0.5_f64).to_radians().cos(),
            "axis off by {} deg",
            cos.acos().to_degrees()
        );

        let centre = Point3::new(4.0, 0.0, 0.15);
        let camera = Point3::new(0.0, 0.0, 2.0);
        let towards_camera = {
            let d = camera - centre;
            (d - axis_true * d.dot(&axis_true)).normalize()
        };
        let expected = centre + towards_camera * 0.15;
        let gs = estimate.grip_point_in_world;
        assert!(
            (gs - expected).norm() < 0.01,
            "gs {gs:?} expected {expected:?}"
        );
        // On the surface: 0.15 m from the axis.
        let rel = gs - centre;
        let radial = (rel - axis_true * rel.dot(&axis_true)).norm();
        assert!((radial - 0.15).abs() < 2e-3, "radial {radial}");
        // The centroid is inside the log, between the axis and the grip point.
        let c = estimate.centroid_in_world - centre;
        let c_radial = (c - axis_true * c.dot(&axis_true)).norm();
        assert!(
            c_radial < 0.15 && c_radial > 0.05,
            "centroid radial {c_radial}"
        );
        assert!((estimate.range_m - (gs - camera).norm()).abs() < 1e-9);
        assert!(estimate.axis_point_in_world.is_none());
        assert!(estimate.extent_m[0] > 3.0 && estimate.extent_m[0] < 4.01);
    }

    #[test]
    fn oblique_cylinder_axis() {
        // Yawed 35 degrees, seen from the side and a little from its end.
        let log = synthetic::log_on_ground(1, (4.5, 0.5), 0.6, 4.0, 0.24, 0.24);
        let scene = one_log_scene(log, Point3::new(0.0, 0.0, 2.2), 0.1, 0.35);
        let rendered = synthetic::render(&scene, 0);
        let mut paper = PaperEstimator::default();
        let out = estimate_frame(
            &mut paper,
            &rendered.frame,
            &rendered.instances,
            &[candidate(0)],
        );
        let estimate = out.estimates.first().expect("estimate");
        let axis_true = (log.large_end - log.small_end).normalize();
        let angle = estimate.axis_in_world.dot(&axis_true).abs().acos();
        assert!(angle < 1.0_f64.to_radians(), "{} deg", angle.to_degrees());
    }

    #[test]
    fn closest_candidate_in_range_is_proposed() {
        let rendered = synthetic::render(&synthetic::sixteen_logs(), 0);
        let tracks: Vec<_> = (0..rendered.instances.len()).map(candidate).collect();
        let mut paper = PaperEstimator::default();
        let out = estimate_frame(&mut paper, &rendered.frame, &rendered.instances, &tracks);
        assert!(
            out.estimates.len() >= 12,
            "{} estimates",
            out.estimates.len()
        );
        let proposal = out.proposal().expect("proposal");
        let config = SelectionConfig::default();
        for e in &out.estimates {
            if config.in_range(e.range_m) {
                assert!(e.range_m >= proposal.range_m);
            }
        }
        // With a range no estimate reaches: nothing.
        let mut far = PaperEstimator::new(PaperConfig {
            selection: SelectionConfig {
                min_range_m: 50.0,
                max_range_m: 60.0,
                ..SelectionConfig::default()
            },
            ..PaperConfig::default()
        });
        let out = estimate_frame(&mut far, &rendered.frame, &rendered.instances, &tracks);
        assert!(out.proposed.is_none());
        assert_eq!(
            out.skips.get(SkipReason::OutOfRange),
            out.estimates.len() as u64
        );
    }

    fn small_frame() -> synthetic::Rendered {
        let log =
            synthetic::log_on_ground(1, (4.0, 0.0), std::f64::consts::FRAC_PI_2, 4.0, 0.3, 0.3);
        let mut scene = one_log_scene(log, Point3::new(0.0, 0.0, 2.0), 0.0, 0.4);
        scene.intrinsics = crate::frame::CameraIntrinsics {
            width: 160,
            height: 90,
            fx: 87.5,
            fy: 87.5,
            cx: 79.5,
            cy: 44.5,
        };
        synthetic::render(&scene, 0)
    }

    #[test]
    fn bad_frames_are_skipped_and_counted() {
        let rendered = small_frame();
        let good = rendered.instances[0].clone();
        let mut paper = PaperEstimator::default();

        // No valid depth anywhere.
        let mut frame = rendered.frame.clone();
        frame.depth_m.fill(0.0);
        let out = estimate_frame(
            &mut paper,
            &frame,
            std::slice::from_ref(&good),
            &[candidate(0)],
        );
        assert!(out.estimates.is_empty() && out.proposed.is_none());
        assert_eq!(out.skips.get(SkipReason::NoValidDepth), 1);
        assert_eq!(out.skips.get(SkipReason::NoDepthUnderMask), 1);
        // NaN depth too.
        frame.depth_m.fill(f32::NAN);
        let out = estimate_frame(
            &mut paper,
            &frame,
            std::slice::from_ref(&good),
            &[candidate(0)],
        );
        assert_eq!(out.skips.get(SkipReason::NoValidDepth), 1);

        // NaN pose.
        let mut frame = rendered.frame.clone();
        frame.world_from_camera.rotation =
            UnitQuaternion::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0));
        let out = estimate_frame(
            &mut paper,
            &frame,
            std::slice::from_ref(&good),
            &[candidate(0)],
        );
        assert_eq!(out.skips.get(SkipReason::BadPose), 1);
        let mut frame = rendered.frame.clone();
        frame.world_from_camera.translation.vector.x = f64::NAN;
        let out = estimate_frame(
            &mut paper,
            &frame,
            std::slice::from_ref(&good),
            &[candidate(0)],
        );
        assert_eq!(out.skips.get(SkipReason::BadPose), 1);

        // Depth image of the wrong size.
        let mut frame = rendered.frame.clone();
        frame.depth_m.pop();
        let out = estimate_frame(
            &mut paper,
            &frame,
            std::slice::from_ref(&good),
            &[candidate(0)],
        );
        assert_eq!(out.skips.get(SkipReason::BadDepthImage), 1);
    }

    #[test]
    fn bad_masks_and_tracks_are_skipped_and_counted() {
        let rendered = small_frame();
        let good = rendered.instances[0].clone();
        let width = rendered.frame.intrinsics.width;
        let mut paper = PaperEstimator::default();
        // Empty mask, one-pixel mask, a mask outside the image, untracked and new instances.
        let empty = Instance {
            score: 0.9,
            pixels: vec![],
            bbox_px: [0, 0, 0, 0],
        };
        let one_pixel = Instance::from_pixels(0.9, vec![good.pixels[good.pixels.len() / 2]], width)
            .expect("px");
        let outside = Instance {
            score: 0.9,
            pixels: vec![u32::MAX],
            bbox_px: [0, 0, 0, 0],
        };
        let instances = [
            empty,
            one_pixel.clone(),
            outside,
            good.clone(),
            good.clone(),
            good,
        ];
        let mut new_track = candidate(4).expect("t");
        new_track.reported_previous_frame = false;
        let tracks = [
            candidate(0),
            candidate(1),
            candidate(2),
            None,
            Some(new_track),
            candidate(5),
        ];
        let out = estimate_frame(&mut paper, &rendered.frame, &instances, &tracks);
        assert_eq!(out.skips.get(SkipReason::EmptyMask), 1);
        assert_eq!(out.skips.get(SkipReason::TooFewPoints), 1);
        assert_eq!(out.skips.get(SkipReason::MaskOutsideImage), 1);
        assert_eq!(out.skips.get(SkipReason::NotTracked), 1);
        assert_eq!(out.skips.get(SkipReason::NotTrackedInPreviousFrame), 1);
        assert_eq!(out.skips.get(SkipReason::NoValidDepth), 0);
        assert_eq!(out.estimates.len(), 1);
        assert_eq!(out.proposal().expect("proposal").instance, 5);

        // A single point cannot give an axis, even when the caller allows one-point masks.
        let mut lax = PaperEstimator::new(PaperConfig {
            min_points: 1,
            ..PaperConfig::default()
        });
        let out = estimate_frame(&mut lax, &rendered.frame, &[one_pixel], &[candidate(0)]);
        assert_eq!(out.skips.get(SkipReason::DegenerateShape), 1);

        // Non-candidates can be estimated for display, but are never proposed.
        let mut display = PaperEstimator::new(PaperConfig {
            estimate_non_candidates: true,
            ..PaperConfig::default()
        });
        let out = estimate_frame(
            &mut display,
            &rendered.frame,
            &instances[3..5],
            &tracks[3..5],
        );
        assert_eq!(out.estimates.len(), 2);
        assert!(out.estimates.iter().all(|e| !e.candidate));
        assert!(out.proposed.is_none());
    }
}
