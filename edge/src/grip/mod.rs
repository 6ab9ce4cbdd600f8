//! Grip estimation: from the tracked instance masks and the frame's point cloud to a grip point
//! and a log axis per candidate, and the one proposal the machine should act on.
//!
//! # Shape of a frame's work
//!
//! ```text
//! frame -> Segmenter -> instances -> SortTracker -> TrackFrame
//!       \-> GripInput::new(frame, instances, tracks)   (builds the DepthCloud view once)
//!              -> estimator.estimate(&input)          (any number of GripEstimators)
//!              -> GripOutput { estimates, proposed, skips }
//! ```
//!
//! - [`GripEstimator`] is the plug: the paper's method ([`paper::PaperEstimator`]) and the
//!   `fused` method ([`fused::FusedEstimator`]: ground rejection, a whole-log cone model fused
//!   over time, uncertainty), side by side on the same [`GripInput`]. `estimate` takes
//!   `&mut self` so an estimator may keep state across frames.
//! - [`GripEstimate`] is what every method reports per instance: the grip point on the surface,
//!   the grip point on the axis when the method knows it (the paper does not), the unit axis, the
//!   range from the camera, the point count, the centroid and the extent.
//! - Selection is shared ([`select_proposal`]): among the estimates of grip *candidates* (tracked
//!   in the previous and the current frame), keep those within the working range (2.7 m to 6.0 m
//!   from the camera by default, [`SelectionConfig`]) and propose the one closest to the camera;
//!   nothing when none qualifies.
//! - Bad input (a frame without valid depth, a NaN pose, an empty or one-pixel mask, ...) is
//!   skipped with a counted [`SkipReason`] in [`SkipCounts`], never a panic.
//! - [`synthetic`] renders ideal log scenes (cylinders on a ground plane) for tests and the
//!   benchmark.

pub mod bundle;
pub mod cone_fit;
pub mod fused;
pub mod ground;
pub mod paper;
pub mod synthetic;

use nalgebra::{Isometry3, Point3, Unit, Vector3};

use crate::cloud::DepthCloud;
use crate::frame::{Frame, Instance};
use crate::track::{TrackId, TrackedInstance};

/// Why a frame or an instance gave no estimate (or no proposal).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum SkipReason {
    /// Frame: the camera pose has non-finite values.
    BadPose,
    /// Frame: the depth image does not match the intrinsics, or the intrinsics are unusable.
    BadDepthImage,
    /// Frame: there were instances, but not one valid depth value under any of them.
    NoValidDepth,
    /// Instance: the tracker gave it no track.
    NotTracked,
    /// Instance: tracked now but not in the previous frame (the paper drops these as
    /// misdetections).
    NotTrackedInPreviousFrame,
    /// Instance: the mask has no pixels.
    EmptyMask,
    /// Instance: the mask names pixels outside the image.
    MaskOutsideImage,
    /// Instance: no pixel under the mask has depth.
    NoDepthUnderMask,
    /// Instance: fewer valid 3D points than the estimator needs (e.g. a one-pixel mask).
    TooFewPoints,
    /// Instance: the points have no dominant direction (all equal, or the eigen solve failed).
    DegenerateShape,
    /// Selection: the estimate lies outside the working range.
    OutOfRange,
    /// Selection: the segmenter's score is below the proposal threshold
    /// ([`SelectionConfig::min_score`]).
    LowScore,
    /// Instance: its points lie on the ground (a road or ground patch segmented as a log).
    GroundLike,
    /// Selection: the method's grasp probability is below its threshold.
    Uncertain,
    /// Instance: most of its mask lies inside a better-scored instance's mask (a fragment or a
    /// second detection of the same log).
    DuplicateMask,
    /// Instance: its model is longer than any log of the assortment (two logs lying end to end,
    /// or a log and what lies beyond it, in one mask).
    TooLong,
}

impl SkipReason {
    /// Every reason, in declaration order.
    pub const ALL: [Self; 16] = [
        Self::BadPose,
        Self::BadDepthImage,
        Self::NoValidDepth,
        Self::NotTracked,
        Self::NotTrackedInPreviousFrame,
        Self::EmptyMask,
        Self::MaskOutsideImage,
        Self::NoDepthUnderMask,
        Self::TooFewPoints,
        Self::DegenerateShape,
        Self::OutOfRange,
        Self::LowScore,
        Self::GroundLike,
        Self::Uncertain,
        Self::DuplicateMask,
        Self::TooLong,
    ];

    /// Stable snake-case name for reports.
    pub fn name(self) -> &'static str {
        match self {
            Self::BadPose => "bad_pose",
            Self::BadDepthImage => "bad_depth_image",
            Self::NoValidDepth => "no_valid_depth",
            Self::NotTracked => "not_tracked",
            Self::NotTrackedInPreviousFrame => "not_tracked_in_previous_frame",
            Self::EmptyMask => "empty_mask",
            Self::MaskOutsideImage => "mask_outside_image",
            Self::NoDepthUnderMask => "no_depth_under_mask",
            Self::TooFewPoints => "too_few_points",
            Self::DegenerateShape => "degenerate_shape",
            Self::OutOfRange => "out_of_range",
            Self::LowScore => "low_score",
            Self::GroundLike => "ground_like",
            Self::Uncertain => "uncertain",
            Self::DuplicateMask => "duplicate_mask",
            Self::TooLong => "too_long",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

impl std::fmt::Display for SkipReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How often each [`SkipReason`] occurred (per frame in a [`GripOutput`]; add them up with
/// [`SkipCounts::merge`] over a run).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SkipCounts {
    counts: [u64; SkipReason::ALL.len()],
}

impl SkipCounts {
    pub fn add(&mut self, reason: SkipReason) {
        self.counts[reason.index()] += 1;
    }

    pub fn get(&self, reason: SkipReason) -> u64 {
        self.counts[reason.index()]
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    pub fn merge(&mut self, other: &Self) {
        for (mine, theirs) in self.counts.iter_mut().zip(other.counts) {
            *mine += theirs;
        }
    }

    /// The non-zero counts, in [`SkipReason::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (SkipReason, u64)> + '_ {
        SkipReason::ALL
            .into_iter()
            .map(|reason| (reason, self.get(reason)))
            .filter(|(_, n)| *n > 0)
    }
}

/// Everything an estimator may use for one frame.
#[derive(Clone, Debug)]
pub struct GripInput<'a> {
    pub frame: &'a Frame,
    /// The segmenter's instances, in its order.
    pub instances: &'a [Instance],
    /// The tracker's answer per instance ([`crate::track::TrackFrame::per_instance`]); an
    /// instance without an entry counts as untracked.
    pub tracks: &'a [Option<TrackedInstance>],
    /// The frame's organized point cloud.
    pub cloud: DepthCloud<'a>,
}

impl<'a> GripInput<'a> {
    /// Checks the frame-level inputs (pose, depth image) and builds the cloud view.
    pub fn new(
        frame: &'a Frame,
        instances: &'a [Instance],
        tracks: &'a [Option<TrackedInstance>],
    ) -> Result<Self, SkipReason> {
        if !is_finite_pose(&frame.world_from_camera) {
            return Err(SkipReason::BadPose);
        }
        let cloud = DepthCloud::from_frame(frame).map_err(|_| SkipReason::BadDepthImage)?;
        Ok(Self {
            frame,
            instances,
            tracks,
            cloud,
        })
    }

    /// The track of instance `index`, if any.
    pub fn track_of(&self, index: usize) -> Option<&TrackedInstance> {
        self.tracks.get(index).and_then(Option::as_ref)
    }
}

/// `true` when every number of the pose is finite and the rotation is a unit quaternion.
pub fn is_finite_pose(pose: &Isometry3<f64>) -> bool {
    let q = pose.rotation.quaternion();
    pose.translation.vector.iter().all(|v| v.is_finite())
        && q.coords.iter().all(|v| v.is_finite())
        && (q.norm() - 1.0).abs() < 1e-6
}

/// One method's estimate for one instance.
#[derive(Clone, Debug, PartialEq)]
pub struct GripEstimate {
    /// Index of the instance in [`GripInput::instances`].
    pub instance: usize,
    pub track_id: Option<TrackId>,
    /// Tracked in the previous and the current frame (only candidates can be proposed).
    pub candidate: bool,
    /// The segmenter's score of the instance.
    pub score: f32,
    /// The grip point on the measured log surface.
    pub grip_point_in_camera: Point3<f64>,
    pub grip_point_in_world: Point3<f64>,
    /// The grip point on the log axis, when the method estimates it (the paper's does not).
    pub axis_point_in_world: Option<Point3<f64>>,
    /// Unit log axis (sign: towards image right, see the estimator).
    pub axis_in_camera: Unit<Vector3<f64>>,
    pub axis_in_world: Unit<Vector3<f64>>,
    /// Distance of the surface grip point from the camera centre (m).
    pub range_m: f64,
    /// 3D points the estimate used.
    pub point_count: usize,
    /// Centroid of those points.
    pub centroid_in_camera: Point3<f64>,
    pub centroid_in_world: Point3<f64>,
    /// Extent of the points along the major, middle and minor principal axes (max - min, m).
    pub extent_m: [f64; 3],
    /// The whole log as the method models it, when it does (the fused method).
    pub log_model: Option<fused::LogModel>,
    /// One-sigma uncertainty of the grip point along radial, axial and vertical (m), when the
    /// method knows it: the half-width of the central 68.27 % of the error, which for a normal
    /// error is its standard deviation. Along the axis the fused method's error can have two
    /// modes (the large end taken for the small one), and then this is usually less than the
    /// error's root mean square.
    pub sigma_m: Option<[f64; 3]>,
    /// What the proposal's limit along the axis (`FusedConfig::max_sigma_m`) bounds besides
    /// `sigma_m`'s (m), when the method has it: the fused method's axial sigma as it was
    /// reported before the half-width, a root mean square with the doubt about the large end
    /// in it, so that a grip off by 25 cm one time in five is not proposed. Its taper-size
    /// term counts (1 - 2p)^2 times, p that doubt, where the error's root mean square counts it
    /// once: counted once, the limit withheld two thirds of the model's dense proposals (33 to
    /// 11) for no smaller error (docs/evaluation.md, "The axial sigma holds 68 % of an error
    /// with two modes").
    pub axial_gate_m: Option<f64>,
    /// Probability that the grapple closes around the log at this estimate, when known.
    pub grasp_probability: Option<f64>,
}

/// One method's answer for one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GripOutput {
    /// The estimates, in instance order.
    pub estimates: Vec<GripEstimate>,
    /// Index into `estimates` of the proposed grip, `None` when no candidate qualified.
    pub proposed: Option<usize>,
    /// What was skipped this frame, and why.
    pub skips: SkipCounts,
    /// Grips around several adjacent logs at once (the fused method with bundles on).
    pub bundles: Vec<bundle::BundleEstimate>,
    /// Index into `bundles` of the bundle to grip instead of the proposed single log.
    pub proposed_bundle: Option<usize>,
}

impl GripOutput {
    /// The output of a frame skipped as a whole.
    pub fn skipped_frame(reason: SkipReason) -> Self {
        let mut skips = SkipCounts::default();
        skips.add(reason);
        Self {
            skips,
            ..Self::default()
        }
    }

    /// The proposed estimate, if any.
    pub fn proposal(&self) -> Option<&GripEstimate> {
        self.proposed.and_then(|i| self.estimates.get(i))
    }
}

/// A grip estimation method.
pub trait GripEstimator {
    /// Short name for reports (`paper`, `fused`).
    fn name(&self) -> &str;
    /// Estimates the grips of `input`'s instances and proposes one. Never panics on bad input:
    /// what it cannot use it skips and counts.
    fn estimate(&mut self, input: &GripInput<'_>) -> GripOutput;
    /// Whether the method would propose candidate estimate `e` at all (its own conditions
    /// beyond the shared proposal rule); used when the operator's choices make the proposal
    /// run again. Every candidate by default.
    fn proposable(&self, e: &GripEstimate) -> bool {
        e.candidate
    }
    /// The logs of `tracks` were lifted: drop what the method remembers of them. Nothing by
    /// default (a method without memory).
    fn forget(&mut self, tracks: &[TrackId]) {
        let _ = tracks;
    }
}

/// The values at quantiles `qs` (`qs[0] <= qs[1]`, in 0..=1) of `values`, nearest rank
/// (`round((len - 1) q)`), by selection rather than a sort (reorders `values`; NaN for none).
pub(crate) fn quantiles(values: &mut [f64], qs: [f64; 2]) -> [f64; 2] {
    let n = values.len();
    if n == 0 {
        return [f64::NAN; 2];
    }
    let rank = |q: f64| (((n - 1) as f64 * q).round() as usize).min(n - 1);
    let (lo, hi) = (rank(qs[0]), rank(qs[1]));
    let (below, high, _) = values.select_nth_unstable_by(hi, f64::total_cmp);
    let high = *high;
    let low = if lo == hi {
        high
    } else {
        *below.select_nth_unstable_by(lo, f64::total_cmp).1
    };
    [low, high]
}

/// Builds the [`GripInput`] and runs `estimator` on it; a frame that fails the frame-level checks
/// comes back as [`GripOutput::skipped_frame`].
pub fn estimate_frame(
    estimator: &mut dyn GripEstimator,
    frame: &Frame,
    instances: &[Instance],
    tracks: &[Option<TrackedInstance>],
) -> GripOutput {
    match GripInput::new(frame, instances, tracks) {
        Ok(input) => estimator.estimate(&input),
        Err(reason) => GripOutput::skipped_frame(reason),
    }
}

/// The working range and the proposal rule.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelectionConfig {
    /// Nearest acceptable grip point, from the camera centre (m).
    pub min_range_m: f64,
    /// Farthest acceptable grip point (m).
    pub max_range_m: f64,
    /// Lowest segmenter score a candidate may have to be proposed. The paper uses every
    /// detection (0.0) and notes that a threshold of 0.4-0.9 would have removed the road
    /// misdetections behind its worst errors; the edge's `run` uses 0.4 by default.
    pub min_score: f32,
}

impl Default for SelectionConfig {
    /// The paper's loader: 2.7 m to 6.0 m, every detection whatever its score.
    fn default() -> Self {
        Self {
            min_range_m: 2.7,
            max_range_m: 6.0,
            min_score: 0.0,
        }
    }
}

impl SelectionConfig {
    pub fn in_range(&self, range_m: f64) -> bool {
        (self.min_range_m..=self.max_range_m).contains(&range_m)
    }
}

/// The paper's proposal: the candidate estimate within the working range closest to the camera
/// (ties: the lower instance index). Counts each candidate out of range as
/// [`SkipReason::OutOfRange`], and each in range but scored below
/// [`SelectionConfig::min_score`] as [`SkipReason::LowScore`]. Non-candidates are ignored (their skip, if any, was counted when
/// they were estimated).
pub fn select_proposal(
    estimates: &[GripEstimate],
    config: &SelectionConfig,
    skips: &mut SkipCounts,
) -> Option<usize> {
    let mut best: Option<(usize, f64)> = None;
    for (index, estimate) in estimates.iter().enumerate() {
        if !estimate.candidate {
            continue;
        }
        if !config.in_range(estimate.range_m) {
            skips.add(SkipReason::OutOfRange);
            continue;
        }
        if estimate.score < config.min_score {
            skips.add(SkipReason::LowScore);
            continue;
        }
        if best.is_none_or(|(_, range_m)| estimate.range_m < range_m) {
            best = Some((index, estimate.range_m));
        }
    }
    best.map(|(index, _)| index)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// An estimate of log `instance` (track `instance`) straight ahead at `range_m`.
    pub(crate) fn estimate(instance: usize, range_m: f64, candidate: bool) -> GripEstimate {
        let p = Point3::new(0.0, 0.0, range_m);
        GripEstimate {
            instance,
            track_id: Some(TrackId(instance as u64)),
            candidate,
            score: 1.0,
            grip_point_in_camera: p,
            grip_point_in_world: p,
            axis_point_in_world: None,
            axis_in_camera: Vector3::x_axis(),
            axis_in_world: Vector3::x_axis(),
            range_m,
            point_count: 100,
            centroid_in_camera: p,
            centroid_in_world: p,
            extent_m: [4.0, 0.3, 0.1],
            log_model: None,
            sigma_m: None,
            axial_gate_m: None,
            grasp_probability: None,
        }
    }

    #[test]
    fn proposal_is_the_closest_candidate_in_range() {
        let config = SelectionConfig::default();
        let mut skips = SkipCounts::default();
        let estimates = [
            estimate(0, 2.0, true),  // too close
            estimate(1, 3.5, false), // closest in range, but not a candidate
            estimate(2, 4.5, true),
            estimate(3, 4.0, true), // the proposal
            estimate(4, 7.0, true), // too far
        ];
        assert_eq!(select_proposal(&estimates, &config, &mut skips), Some(3));
        assert_eq!(skips.get(SkipReason::OutOfRange), 2);
        // Boundaries are inclusive.
        let edge = [estimate(0, 2.7, true), estimate(1, 6.0, true)];
        assert_eq!(select_proposal(&edge, &config, &mut skips), Some(0));
        // Nothing qualifies: no output.
        let none = [estimate(0, 2.69, true), estimate(1, 3.0, false)];
        assert_eq!(select_proposal(&none, &config, &mut skips), None);
        assert_eq!(select_proposal(&[], &config, &mut skips), None);
    }

    #[test]
    fn a_score_threshold_passes_over_low_scored_candidates() {
        let config = SelectionConfig {
            min_score: 0.4,
            ..SelectionConfig::default()
        };
        let mut skips = SkipCounts::default();
        let mut ghost = estimate(0, 3.0, true);
        ghost.score = 0.39;
        let mut log = estimate(1, 4.0, true);
        log.score = 0.4;
        // The closer, low-scored ghost is counted and passed over; the threshold is inclusive.
        assert_eq!(
            select_proposal(&[ghost.clone(), log], &config, &mut skips),
            Some(1)
        );
        assert_eq!(skips.get(SkipReason::LowScore), 1);
        // The paper's rule (no threshold) proposes the ghost.
        assert_eq!(
            select_proposal(&[ghost], &SelectionConfig::default(), &mut skips),
            Some(0)
        );
    }

    #[test]
    fn skip_counts_add_up() {
        let mut a = SkipCounts::default();
        a.add(SkipReason::EmptyMask);
        a.add(SkipReason::EmptyMask);
        let mut b = SkipCounts::default();
        b.add(SkipReason::BadPose);
        a.merge(&b);
        assert_eq!(a.total(), 3);
        assert_eq!(
            a.iter().collect::<Vec<_>>(),
            vec![(SkipReason::BadPose, 1), (SkipReason::EmptyMask, 2)]
        );
        assert_eq!(SkipReason::ALL.len(), SkipReason::TooLong as usize + 1);
        assert_eq!(SkipReason::TooFewPoints.to_string(), "too_few_points");
    }
}
