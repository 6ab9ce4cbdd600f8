//! Error metrics of grip estimates against the true logs, as the paper evaluates them
//! (METHOD.md, "Ground truth and evaluation"). Pure functions; the `eval` command loops over a
//! source and feeds them.
//!
//! - **Truth**: each log is a truncated cone ([`LogTruth::frustum`]); its true grip point is on the top
//!   surface above the centre of gravity ([`loggrip_common::graspable::Frustum::true_grip_point`]).
//!   Each estimate is compared with the true grip point *nearest to it* ([`nearest_truth`]).
//! - **Log frame** ([`LogFrame`]): `axial` along the log (small to large end), `radial`
//!   horizontal and across the log (`up × axial`, normalised), `vertical = axial × radial`
//!   (perpendicular to the axis, upwards; world up for a level log).
//! - **Position errors**: the estimate minus the truth, in that frame.
//! - **Orientation errors**: the estimated axis `d` in the log frame (sign chosen so that
//!   `d.axial >= 0`, PCA axes have no sign): roll (about radial) `= atan2(d.vertical, d.axial)`,
//!   yaw (about vertical) `= atan2(d.radial, d.axial)`. Pitch (about the axis) is not observable
//!   from an axis alone, so it is not reported (the `eval` output of issue 4 does not ask for it).
//! - **Graspable**: [`loggrip_common::graspable::judge_estimate`] with the grapple at the estimate.
//! - [`ErrorAccumulator`] sums an experiment into RMSEs, the maximum axial error and the
//!   graspable / on-the-border percentages.
//!
//! Around the metrics: [`pipeline::evaluate`] runs a source through segmentation, tracking and
//! every grip method and scores each frame's proposal; [`report`] holds the result (the `--json`
//! object and the tables); [`methods`] names the methods and segmenters; [`cli`] is
//! `loggrip-edge eval`. docs/evaluation.md has the figures.

pub mod calibration;
pub mod cli;
pub mod methods;
pub mod pipeline;
pub mod report;

use loggrip_common::graspable::{self, CrossSection, Frustum, Grapple, GraspClass, GraspVerdict};
use nalgebra::{Point3, Vector3};

use crate::frame::LogTruth;

/// A log's evaluation frame (world-frame unit vectors).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogFrame {
    pub axial: Vector3<f64>,
    pub radial: Vector3<f64>,
    pub vertical: Vector3<f64>,
}

impl LogFrame {
    /// The frame of a log with axis `axis` (any length); `None` for a zero or vertical axis.
    pub fn from_axis(axis: &Vector3<f64>) -> Option<Self> {
        let axial = axis.try_normalize(1e-12)?;
        let radial = graspable::WORLD_UP.cross(&axial).try_normalize(1e-6)?;
        Some(Self {
            axial,
            radial,
            vertical: axial.cross(&radial),
        })
    }

    /// `v` as `(axial, radial, vertical)` components.
    pub fn components(&self, v: &Vector3<f64>) -> [f64; 3] {
        [
            v.dot(&self.axial),
            v.dot(&self.radial),
            v.dot(&self.vertical),
        ]
    }
}

/// One log's truth for the evaluation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthGrip {
    /// Index in the slice given to [`true_grips`].
    pub log_index: usize,
    pub log_id: u16,
    pub grip_point_in_world: Point3<f64>,
    pub frame: LogFrame,
    pub frustum: Frustum,
}

/// The true grip points of `logs`, skipping degenerate (zero-length, vertical) logs.
pub fn true_grips(logs: &[LogTruth]) -> Vec<TruthGrip> {
    logs.iter()
        .enumerate()
        .filter_map(|(log_index, log)| {
            let frustum = log.frustum();
            Some(TruthGrip {
                log_index,
                log_id: log.id,
                grip_point_in_world: frustum.true_grip_point()?,
                frame: LogFrame::from_axis(&(log.large_end - log.small_end))?,
                frustum,
            })
        })
        .collect()
}

/// The truth whose grip point is nearest to `point_in_world`.
pub fn nearest_truth<'a>(
    point_in_world: &Point3<f64>,
    truths: &'a [TruthGrip],
) -> Option<&'a TruthGrip> {
    truths.iter().min_by(|a, b| {
        let da = (a.grip_point_in_world - point_in_world).norm_squared();
        let db = (b.grip_point_in_world - point_in_world).norm_squared();
        da.total_cmp(&db)
    })
}

/// The errors of one estimate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EstimateError {
    pub log_index: usize,
    pub log_id: u16,
    /// Estimate minus truth, along the log (m).
    pub axial_m: f64,
    /// Horizontal, across the log (m).
    pub radial_m: f64,
    /// Perpendicular to the axis, up (m).
    pub vertical_m: f64,
    /// Euclidean distance to the true grip point (m).
    pub distance_m: f64,
    /// Rotation about the radial axis (rad).
    pub roll_rad: f64,
    /// Rotation about the vertical axis (rad).
    pub yaw_rad: f64,
    /// The true log at the grapple placed at the estimate; `None` when the estimate's axis is
    /// vertical (no grapple pose).
    pub section: Option<CrossSection>,
    pub verdict: Option<GraspVerdict>,
}

/// Errors of the estimate `(grip_point_in_world, axis_in_world)` against the nearest truth;
/// `None` when there is no truth or the estimate is not finite.
pub fn estimate_error(
    grip_point_in_world: &Point3<f64>,
    axis_in_world: &Vector3<f64>,
    truths: &[TruthGrip],
    grapple: &Grapple,
) -> Option<EstimateError> {
    let finite = grip_point_in_world.coords.iter().all(|c| c.is_finite())
        && axis_in_world.iter().all(|c| c.is_finite());
    if !finite {
        return None;
    }
    let truth = nearest_truth(grip_point_in_world, truths)?;
    let delta = grip_point_in_world - truth.grip_point_in_world;
    let [axial_m, radial_m, vertical_m] = truth.frame.components(&delta);
    let direction = axis_in_world.try_normalize(1e-12)?;
    let [mut da, mut dr, mut dv] = truth.frame.components(&direction);
    if da < 0.0 {
        (da, dr, dv) = (-da, -dr, -dv);
    }
    let judged =
        graspable::judge_estimate(grapple, grip_point_in_world, axis_in_world, &truth.frustum);
    Some(EstimateError {
        log_index: truth.log_index,
        log_id: truth.log_id,
        axial_m,
        radial_m,
        vertical_m,
        distance_m: delta.norm(),
        roll_rad: dv.atan2(da),
        yaw_rad: dr.atan2(da),
        section: judged.map(|(s, _)| s),
        verdict: judged.map(|(_, v)| v),
    })
}

/// How far a whole-log model's ends lie from the true log's, along the true axis (small to
/// large end; m): each true end against the model end nearer to it, so a model whose large end
/// is the wrong one is still scored on where its ends are.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EndErrors {
    /// The model end nearer the true small end, minus the true small end.
    pub at_small_m: f64,
    /// The model end nearer the true large end, minus the true large end.
    pub at_large_m: f64,
    /// The model's large end is the true small one.
    pub large_end_wrong: bool,
}

/// The errors of a model with ends `small_end` and `large_end` against `truth`'s; `None` when
/// an end is not finite.
pub fn end_errors(
    small_end: &Point3<f64>,
    large_end: &Point3<f64>,
    truth: &TruthGrip,
) -> Option<EndErrors> {
    let finite = |p: &Point3<f64>| p.coords.iter().all(|c| c.is_finite());
    if !(finite(small_end) && finite(large_end)) {
        return None;
    }
    let (true_small, true_large) = (&truth.frustum.small_end, &truth.frustum.large_end);
    let straight = (small_end - true_small).norm() + (large_end - true_large).norm();
    let swapped = (small_end - true_large).norm() + (large_end - true_small).norm();
    let large_end_wrong = swapped < straight;
    let (at_small, at_large) = if large_end_wrong {
        (large_end, small_end)
    } else {
        (small_end, large_end)
    };
    let along = |p: &Point3<f64>, truth_end: &Point3<f64>| (p - truth_end).dot(&truth.frame.axial);
    Some(EndErrors {
        at_small_m: along(at_small, true_small),
        at_large_m: along(at_large, true_large),
        large_end_wrong,
    })
}

/// An experiment's summary.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ErrorSummary {
    pub estimates: u64,
    pub rmse_radial_m: f64,
    pub rmse_axial_m: f64,
    pub rmse_vertical_m: f64,
    pub rmse_roll_rad: f64,
    pub rmse_yaw_rad: f64,
    pub max_abs_axial_m: f64,
    /// Share of estimates whose true log centre is in `P_in` (%).
    pub graspable_pct: f64,
    /// Share "on the border" (%).
    pub on_border_pct: f64,
}

/// Sums of squares over an experiment.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ErrorAccumulator {
    n: u64,
    sq: [f64; 5],
    max_abs_axial_m: f64,
    graspable: u64,
    on_border: u64,
}

impl ErrorAccumulator {
    pub fn add(&mut self, e: &EstimateError) {
        self.n += 1;
        let values = [e.radial_m, e.axial_m, e.vertical_m, e.roll_rad, e.yaw_rad];
        for (sum, v) in self.sq.iter_mut().zip(values) {
            *sum += v * v;
        }
        self.max_abs_axial_m = self.max_abs_axial_m.max(e.axial_m.abs());
        match e.verdict.map(|v| v.class) {
            Some(GraspClass::Graspable) => self.graspable += 1,
            Some(GraspClass::OnTheBorder) => self.on_border += 1,
            Some(GraspClass::Outside) | None => {}
        }
    }

    pub fn merge(&mut self, other: &Self) {
        self.n += other.n;
        for (a, b) in self.sq.iter_mut().zip(other.sq) {
            *a += b;
        }
        self.max_abs_axial_m = self.max_abs_axial_m.max(other.max_abs_axial_m);
        self.graspable += other.graspable;
        self.on_border += other.on_border;
    }

    /// RMSEs and percentages; all zero (and `estimates == 0`) when nothing was added.
    pub fn summary(&self) -> ErrorSummary {
        if self.n == 0 {
            return ErrorSummary::default();
        }
        let n = self.n as f64;
        let rmse = |i: usize| (self.sq[i] / n).sqrt();
        ErrorSummary {
            estimates: self.n,
            rmse_radial_m: rmse(0),
            rmse_axial_m: rmse(1),
            rmse_vertical_m: rmse(2),
            rmse_roll_rad: rmse(3),
            rmse_yaw_rad: rmse(4),
            max_abs_axial_m: self.max_abs_axial_m,
            graspable_pct: 100.0 * self.graspable as f64 / n,
            on_border_pct: 100.0 * self.on_border as f64 / n,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn end_errors_pair_each_true_end_with_the_nearer_model_end() {
        let log = LogTruth {
            id: 3,
            small_end: Point3::new(0.0, 0.0, 0.15),
            large_end: Point3::new(4.0, 0.0, 0.15),
            small_diameter_m: 0.2,
            large_diameter_m: 0.3,
        };
        let truths = true_grips(&[log]);
        let truth = &truths[0];
        // 5 cm short at the small end, 3 cm long at the large end.
        let e = end_errors(
            &Point3::new(0.05, 0.02, 0.15),
            &Point3::new(4.03, 0.0, 0.15),
            truth,
        )
        .expect("finite");
        assert!((e.at_small_m - 0.05).abs() < 1e-12 && (e.at_large_m - 0.03).abs() < 1e-12);
        assert!(!e.large_end_wrong);
        // The same ends with the large one taken for the small one.
        let e = end_errors(
            &Point3::new(4.03, 0.0, 0.15),
            &Point3::new(0.05, 0.02, 0.15),
            truth,
        )
        .expect("finite");
        assert!((e.at_small_m - 0.05).abs() < 1e-12 && (e.at_large_m - 0.03).abs() < 1e-12);
        assert!(e.large_end_wrong);
        assert!(end_errors(&Point3::new(f64::NAN, 0.0, 0.0), &log.large_end, truth).is_none());
    }

    fn log(id: u16, y: f64) -> LogTruth {
        LogTruth {
            id,
            small_end: Point3::new(0.0, y, 0.15),
            large_end: Point3::new(4.0, y, 0.15),
            small_diameter_m: 0.3,
            large_diameter_m: 0.3,
        }
    }

    #[test]
    fn log_frame_of_a_level_log() {
        let f = LogFrame::from_axis(&Vector3::new(2.0, 0.0, 0.0)).expect("frame");
        assert!((f.axial - Vector3::x()).norm() < 1e-12);
        assert!((f.radial - Vector3::y()).norm() < 1e-12);
        assert!((f.vertical - Vector3::z()).norm() < 1e-12);
        assert!(LogFrame::from_axis(&Vector3::z()).is_none());
    }

    #[test]
    fn errors_in_the_log_frame() {
        let truths = true_grips(&[log(1, 0.0), log(2, 2.0)]);
        assert_eq!(truths.len(), 2);
        let truth = truths[1].grip_point_in_world;
        assert!((truth - Point3::new(2.0, 2.0, 0.3)).norm() < 1e-12);
        // 0.5 m along, 0.1 m across, 0.05 m low; axis yawed by 0.1 rad and pointing backwards.
        let estimate = truth + Vector3::new(0.5, 0.1, -0.05);
        let axis = -Vector3::new(0.1_f64.cos(), 0.1_f64.sin(), 0.0);
        let e = estimate_error(&estimate, &axis, &truths, &Grapple::default()).expect("error");
        assert_eq!(e.log_id, 2);
        assert!((e.axial_m - 0.5).abs() < 1e-12);
        assert!((e.radial_m - 0.1).abs() < 1e-12);
        assert!((e.vertical_m + 0.05).abs() < 1e-12);
        assert!((e.yaw_rad - 0.1).abs() < 1e-12 && e.roll_rad.abs() < 1e-12);
        // 0.1 m across and 0.05 m low of the top: the log centre is inside the range.
        assert_eq!(e.verdict.expect("judged").class, GraspClass::Graspable);

        let mut acc = ErrorAccumulator::default();
        acc.add(&e);
        let mut perfect = e;
        (perfect.axial_m, perfect.radial_m, perfect.vertical_m) = (0.0, 0.0, 0.0);
        (perfect.yaw_rad, perfect.verdict) = (0.0, None);
        acc.add(&perfect);
        let s = acc.summary();
        assert_eq!(s.estimates, 2);
        assert!((s.rmse_axial_m - (0.25_f64 / 2.0).sqrt()).abs() < 1e-12);
        assert!((s.max_abs_axial_m - 0.5).abs() < 1e-12);
        assert!((s.graspable_pct - 50.0).abs() < 1e-12);
        assert!(s.on_border_pct.abs() < 1e-12);
        assert_eq!(ErrorAccumulator::default().summary().estimates, 0);
    }

    #[test]
    fn bad_estimates_give_none() {
        let truths = true_grips(&[log(1, 0.0)]);
        let g = Grapple::default();
        let nan = Point3::new(f64::NAN, 0.0, 0.0);
        assert!(estimate_error(&nan, &Vector3::x(), &truths, &g).is_none());
        assert!(estimate_error(&Point3::origin(), &Vector3::zeros(), &truths, &g).is_none());
        assert!(estimate_error(&Point3::origin(), &Vector3::x(), &[], &g).is_none());
        // A vertical estimated axis has no grapple pose: errors, but no verdict.
        let e = estimate_error(&Point3::origin(), &Vector3::z(), &truths, &g).expect("error");
        assert!(e.verdict.is_none());
    }
}
