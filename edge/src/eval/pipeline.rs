//! The evaluation loop: every frame of a source through segmentation, SORT and every grip
//! method, each method's proposal (and, labelled apart, every candidate estimate) scored against
//! the true logs, the stage times measured.
//!
//! Fairness between methods: one loop, so every method sees the same frames, the same
//! segmenter output and the same tracker answer; only the grip stage differs. The segment and
//! track times are therefore the same in every method's report.
//!
//! What counts as "an estimate" is the paper's: the one proposal per frame (the candidate in the
//! working range closest to the camera). The all-candidate figures are reported apart
//! ([`MethodReport::all_candidates`]) and are not comparable with the paper's tables.
//!
//! Bad input is counted, never fatal: a frame the source cannot read, a frame the segmenter
//! rejects, and everything the grip stage skips ([`crate::grip::SkipReason`]) land in `skips`.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::Instant;

use indicatif::ProgressBar;
use loggrip_common::graspable::{Grapple, GraspClass};
use nalgebra::Point3;

use super::calibration::LogShare;
use super::report::{
    AccuracyReport, BundleReport, EvalReport, HookReport, MethodReport, StageMs, StageTimes,
    WithinSigma, percentile_stat,
};
use super::{ErrorAccumulator, EstimateError, TruthGrip, end_errors, estimate_error, true_grips};
use crate::frame::{Frame, Instance, LogTruth, Segmenter};
use crate::grip::{GripEstimate, GripEstimator, SkipCounts, estimate_frame};
use crate::sim::FrameSource;
use crate::sim::crane::{self, GripOutcome, GripTarget};
use crate::track::{SortTracker, TrackId, TrackedInstance, TrackerConfig};

/// Why an evaluation could not run (bad input *frames* are counted instead, see the module docs).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(
        "source `{source_label}` has no ground truth (a recording needs logs.json): nothing to \
         evaluate against"
    )]
    NoTruth { source_label: String },
    #[error("no grip method to evaluate")]
    NoMethods,
    #[error("unknown method `{name}`: expected one of {known}, or `all`")]
    UnknownMethod { name: String, known: String },
    #[error("--min-score {min_score} is outside 0..=1")]
    BadMinScore { min_score: f32 },
    #[error("unknown segmenter `{name}`: expected one of {known}")]
    UnknownSegmenter { name: String, known: String },
    #[error("the {segmenter} segmenter failed on every frame ({frames}); first error: {first}")]
    SegmenterFailed {
        segmenter: String,
        frames: u64,
        first: String,
    },
    #[error("writing the estimates: {0}")]
    WriteEstimates(#[source] std::io::Error),
    #[error(transparent)]
    Onnx(#[from] crate::segment::onnx::OnnxError),
    #[error(
        "--hook grips with one method at a time (the world changes with each grip); got {methods}"
    )]
    HookNeedsOneMethod { methods: usize },
    #[error("--hook needs a source with a crane (the simulator); `{source_label}` has none")]
    NoCrane { source_label: String },
    #[error("--hook {cycle_s}: the grip cycle must be a positive number of seconds")]
    BadHookCycle { cycle_s: f64 },
}

/// Settings of the evaluation that are not the source, segmenter or methods.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EvalConfig {
    /// The grapple for the graspable / on-the-border judgement.
    pub grapple: Grapple,
    pub tracker: TrackerConfig,
    /// `Some(cycle_s)`: the crane hook grips the method's proposals ([`HookReport`]), one grip
    /// per `cycle_s` seconds of capture time.
    pub hook_cycle_s: Option<f64>,
}

/// One estimate as a line of the `--estimates` file (world frame, metres).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EstimateLine {
    /// Capture time of the frame (s since the source's start).
    pub t: f64,
    pub frame: u64,
    pub method: String,
    /// SORT track id, `null` for an untracked instance.
    pub track: Option<u64>,
    /// The frame's proposal (the one the paper's tables count).
    pub proposed: bool,
    /// A candidate the method would propose if it were the nearest in range
    /// ([`GripEstimator::proposable`]): the ones the `proposable_within_one_sigma` figures
    /// count, when scored.
    #[serde(default)]
    pub proposable: bool,
    /// Grip point on the measured log surface.
    pub grip_surface: [f64; 3],
    /// Grip point on the log axis, `null` when the method does not estimate it (the paper's).
    pub grip_axis: Option<[f64; 3]>,
    /// Unit log axis.
    pub axis: [f64; 3],
    /// Distance of the surface grip point from the camera (m).
    #[serde(default)]
    pub range_m: f64,
    /// One-sigma uncertainty (radial, axial, vertical; m), when the method reports it: the
    /// half-width of the central 68 % of the error (`GripEstimate::sigma_m`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<[f64; 3]>,
    /// What the proposal's limit along the axis bounds besides the axial sigma (m), when the
    /// method has it (`GripEstimate::axial_gate_m`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axial_gate_m: Option<f64>,
    /// Probability of a successful grip, when the method reports it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grasp_probability: Option<f64>,
    /// Whether the small and the large end were seen, when the method models the whole log.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ends_seen: Option<[bool; 2]>,
    /// Error against the nearest true grip point (axial, radial, vertical; m, world frame),
    /// for the scored estimates (candidates and proposals).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<[f64; 3]>,
    /// The simulator's id of the true log `error` is measured against (the nearest one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub true_log: Option<u16>,
    /// The estimated axis's error against that log's (roll about radial, yaw about vertical;
    /// rad).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis_error_rad: Option<[f64; 2]>,
    /// The same error in the machine frame: the estimate taken back into the camera through
    /// the frame's SLAM pose and out through the true pose (SLAM drift removed), when the
    /// source knows the true pose.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub machine_error: Option<[f64; 3]>,
    /// Where the whole-log model's ends lie, in the machine frame, against the ends of the
    /// true log `machine_error` is measured against: along its axis, at its small and its large
    /// end, each against the model end nearer to it (m; see [`super::end_errors`]), when the
    /// method models the whole log.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub machine_end_error_m: Option<[f64; 2]>,
    /// The whole-log model takes the true small end for the large one (same condition).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub large_end_wrong: Option<bool>,
}

impl EstimateLine {
    fn new(
        frame: &Frame,
        method: &str,
        e: &GripEstimate,
        proposed: bool,
        proposable: bool,
    ) -> Self {
        let p = e.grip_point_in_world;
        let a = e.axis_in_world;
        Self {
            t: frame.stamp_s,
            frame: frame.index,
            method: method.to_owned(),
            track: e.track_id.map(|t| t.0),
            proposed,
            proposable,
            grip_surface: [p.x, p.y, p.z],
            grip_axis: e.axis_point_in_world.map(|q| [q.x, q.y, q.z]),
            axis: [a.x, a.y, a.z],
            range_m: e.range_m,
            sigma: e.sigma_m,
            axial_gate_m: e.axial_gate_m,
            grasp_probability: e.grasp_probability,
            ends_seen: e.log_model.map(|m| m.ends_seen),
            error: None,
            true_log: None,
            axis_error_rad: None,
            machine_error: None,
            machine_end_error_m: None,
            large_end_wrong: None,
        }
    }

    /// The line with its estimate's errors: `error` (world frame), `machine_error` and the
    /// whole-log model's ends taken into the machine frame, `model_in_machine` ([small, large]),
    /// scored against the true log of `machine_error`.
    fn with_errors(
        mut self,
        error: Option<&EstimateError>,
        machine_error: Option<&EstimateError>,
        model_in_machine: Option<[Point3<f64>; 2]>,
        truths: &[TruthGrip],
    ) -> Self {
        self.error = error.map(|x| [x.axial_m, x.radial_m, x.vertical_m]);
        self.true_log = error.map(|x| x.log_id);
        self.axis_error_rad = error.map(|x| [x.roll_rad, x.yaw_rad]);
        self.machine_error = machine_error.map(|x| [x.axial_m, x.radial_m, x.vertical_m]);
        let truth = machine_error.and_then(|m| truths.iter().find(|t| t.log_id == m.log_id));
        let ends = model_in_machine
            .zip(truth)
            .and_then(|([small, large], truth)| end_errors(&small, &large, truth));
        self.machine_end_error_m = ends.map(|x| [x.at_small_m, x.at_large_m]);
        self.large_end_wrong = ends.map(|x| x.large_end_wrong);
        self
    }
}

/// Where the loop reports as it goes.
pub struct EvalHooks<'a> {
    /// Advanced by one per frame read (use [`ProgressBar::hidden`] for none).
    pub progress: &'a ProgressBar,
    /// Receives every estimate of every method as one JSON line.
    pub estimates: Option<&'a mut dyn Write>,
}

/// Evaluation-level skip reasons, beside the grip stage's [`crate::grip::SkipReason`]s.
pub mod skip {
    /// The source could not read a frame.
    pub const SOURCE_ERROR: &str = "source_error";
    /// The segmenter rejected a frame.
    pub const SEGMENT_ERROR: &str = "segment_error";
    /// A proposal that could not be scored (no true log, or a non-finite estimate).
    pub const UNSCORED_PROPOSAL: &str = "unscored_proposal";
}

/// Errors against reported sigmas, per axis (radial, axial, vertical).
#[derive(Clone, Debug, Default)]
struct SigmaCheck {
    estimates: u64,
    within_two: [u64; 3],
    /// Sums of (error / sigma)^2.
    z_squared: [f64; 3],
    /// Per true log: its estimates and how many fell within one sigma, per axis (the shares
    /// within one sigma come from these).
    per_log: BTreeMap<u16, LogShare>,
}

impl SigmaCheck {
    fn add(&mut self, error: &EstimateError, sigma_m: [f64; 3]) {
        self.estimates += 1;
        let errors = [error.radial_m, error.axial_m, error.vertical_m];
        let log = self.per_log.entry(error.log_id).or_insert(LogShare {
            log: error.log_id,
            ..LogShare::default()
        });
        log.estimates += 1;
        for (axis, (err, s)) in errors.into_iter().zip(sigma_m).enumerate() {
            log.within_one[axis] += u64::from(err.abs() <= s);
            self.within_two[axis] += u64::from(err.abs() <= 2.0 * s);
            if s > 0.0 {
                self.z_squared[axis] += (err / s).powi(2);
            }
        }
    }

    fn report(&self) -> Option<WithinSigma> {
        (self.estimates > 0).then(|| {
            let n = self.estimates as f64;
            WithinSigma::from_logs(
                self.per_log.values().copied().collect(),
                self.within_two.map(|k| 100.0 * k as f64 / n),
                self.z_squared.map(|sum| (sum / n).sqrt()),
            )
        })
    }
}

struct MethodState {
    estimator: Box<dyn GripEstimator + Send>,
    proposals: ErrorAccumulator,
    /// The proposals in the machine's frame (SLAM drift removed, see [`MethodReport::machine_frame`]).
    proposals_machine: ErrorAccumulator,
    /// The proposals' errors (machine frame) against their reported sigmas.
    sigma_proposals: SigmaCheck,
    /// The same for every candidate sure enough to be proposed, in every frame.
    sigma_proposable: SigmaCheck,
    candidates: ErrorAccumulator,
    grip_ms: Vec<f64>,
    skips: SkipCounts,
    frames_with_proposal: u64,
    unscored: u64,
    /// Bundles: whether the method produced any, proposed ones, their logs, and how many held
    /// every member (world frame, machine frame).
    any_bundles: bool,
    bundles_proposed: u64,
    bundle_logs: u64,
    bundles_held: [u64; 2],
}

impl MethodState {
    fn new(estimator: Box<dyn GripEstimator + Send>) -> Self {
        Self {
            estimator,
            proposals: ErrorAccumulator::default(),
            proposals_machine: ErrorAccumulator::default(),
            sigma_proposals: SigmaCheck::default(),
            sigma_proposable: SigmaCheck::default(),
            candidates: ErrorAccumulator::default(),
            grip_ms: Vec::new(),
            skips: SkipCounts::default(),
            frames_with_proposal: 0,
            unscored: 0,
            any_bundles: false,
            bundles_proposed: 0,
            bundle_logs: 0,
            bundles_held: [0; 2],
        }
    }

    /// The grip stage of one frame: estimate, write the lines, score the proposal and the
    /// candidates. Returns the grip an operator approving every proposal the edge judges
    /// graspable would make, with the tracks it grips (several for a bundle).
    fn run_frame(
        &mut self,
        frame: &Frame,
        instances: &[Instance],
        tracks: &[Option<TrackedInstance>],
        truths: &[TruthGrip],
        config: &EvalConfig,
        hooks: &mut EvalHooks<'_>,
    ) -> Result<Option<(GripTarget, Vec<TrackId>)>, EvalError> {
        let started = Instant::now();
        let out = estimate_frame(self.estimator.as_mut(), frame, instances, tracks);
        self.grip_ms.push(ms_since(started));
        self.skips.merge(&out.skips);
        // Through the frame's own (drifting) pose into the camera, then out with the true pose:
        // where the estimate is relative to the machine, which is what the crane acts on.
        let true_from_slam = frame
            .truth
            .as_ref()
            .and_then(|t| t.world_from_camera)
            .map(|truth| truth * frame.world_from_camera.inverse());
        for (index, e) in out.estimates.iter().enumerate() {
            let proposed = out.proposed == Some(index);
            let scored = e.candidate || proposed;
            let error = if scored {
                estimate_error(
                    &e.grip_point_in_world,
                    &e.axis_in_world,
                    truths,
                    &config.grapple,
                )
            } else {
                None
            };
            // Needed for a proposal's score, the calibration of the proposable candidates' sigmas
            // and the estimate lines.
            let proposable = e.candidate && e.sigma_m.is_some() && self.estimator.proposable(e);
            let wanted = proposed || proposable || (scored && hooks.estimates.is_some());
            let machine_error = match &true_from_slam {
                Some(correction) if wanted => estimate_error(
                    &(correction * e.grip_point_in_world),
                    &(correction * e.axis_in_world.into_inner()),
                    truths,
                    &config.grapple,
                ),
                _ => None,
            };
            if let Some(sink) = hooks.estimates.as_mut() {
                let model_in_machine = true_from_slam
                    .as_ref()
                    .zip(e.log_model.as_ref())
                    .map(|(c, m)| [c * m.small_end, c * m.large_end]);
                let line = EstimateLine::new(frame, self.estimator.name(), e, proposed, proposable)
                    .with_errors(
                        error.as_ref(),
                        machine_error.as_ref(),
                        model_in_machine,
                        truths,
                    );
                write_line(&mut **sink, &line)?;
            }
            if !scored {
                continue;
            }
            if let Some(error) = &error {
                self.candidates.add(error);
            }
            if proposable && let (Some(machine), Some(sigma)) = (&machine_error, e.sigma_m) {
                self.sigma_proposable.add(machine, sigma);
            }
            if proposed {
                self.frames_with_proposal += 1;
                match &error {
                    Some(error) => self.proposals.add(error),
                    None => self.unscored += 1,
                }
                if let Some(machine) = &machine_error {
                    self.proposals_machine.add(machine);
                    if let Some(sigma) = e.sigma_m {
                        self.sigma_proposals.add(machine, sigma);
                    }
                }
            }
        }
        self.any_bundles |= !out.bundles.is_empty();
        let bundle = out.proposed_bundle.and_then(|b| out.bundles.get(b));
        if let Some(b) = bundle
            && let Some(target) = self.score_bundle(b, truths, true_from_slam.as_ref())
        {
            return Ok(Some((target, b.track_ids.clone())));
        }
        Ok(out.proposal().and_then(|e| {
            let graspable =
                crate::pipeline::self_verdict(&config.grapple, e).verdict == GraspClass::Graspable;
            let target =
                GripTarget::from_estimate(e.grip_point_in_world, e.axis_in_world.into_inner())?;
            graspable.then(|| (target, e.track_id.into_iter().collect()))
        }))
    }

    /// Counts a proposed bundle and whether its placement holds every member (world frame, and
    /// the machine's with `true_from_slam`); returns its grip, `None` when it has no grapple
    /// pose.
    fn score_bundle(
        &mut self,
        b: &crate::grip::bundle::BundleEstimate,
        truths: &[TruthGrip],
        true_from_slam: Option<&nalgebra::Isometry3<f64>>,
    ) -> Option<GripTarget> {
        let target =
            GripTarget::from_estimate(b.grip_point_in_world, b.axis_in_world.into_inner())?;
        self.bundles_proposed += 1;
        self.bundle_logs += b.track_ids.len() as u64;
        let held = |t: &GripTarget| {
            truths
                .iter()
                .filter(|g| crane::frustum_held(t, &g.frustum))
                .count()
        };
        self.bundles_held[0] += u64::from(held(&target) >= b.track_ids.len());
        if let Some(correction) = true_from_slam
            && let Some(machine) = GripTarget::from_estimate(
                correction * b.grip_point_in_world,
                correction * b.axis_in_world.into_inner(),
            )
        {
            self.bundles_held[1] += u64::from(held(&machine) >= b.track_ids.len());
        }
        Some(target)
    }

    fn into_report(
        mut self,
        frame_skips: &BTreeMap<String, u64>,
        segment: StageMs,
        track: StageMs,
    ) -> (String, MethodReport) {
        let mut skips = frame_skips.clone();
        for (reason, n) in self.skips.iter() {
            skips.insert(reason.name().to_owned(), n);
        }
        if self.unscored > 0 {
            skips.insert(skip::UNSCORED_PROPOSAL.to_owned(), self.unscored);
        }
        let report = MethodReport {
            frames_with_proposal: self.frames_with_proposal,
            accuracy: AccuracyReport::from(&self.proposals.summary()),
            stage_ms: StageTimes {
                segment,
                track,
                grip: percentile_stat(&mut self.grip_ms),
            },
            skips,
            all_candidates: AccuracyReport::from(&self.candidates.summary()),
            machine_frame: AccuracyReport::from(&self.proposals_machine.summary()),
            within_one_sigma: self.sigma_proposals.report(),
            proposable_within_one_sigma: self.sigma_proposable.report(),
            bundles: self.any_bundles.then(|| {
                let n = self.bundles_proposed.max(1) as f64;
                BundleReport {
                    proposed: self.bundles_proposed,
                    mean_logs: self.bundle_logs as f64 / n,
                    all_held_pct: 100.0 * self.bundles_held[0] as f64 / n,
                    all_held_machine_pct: 100.0 * self.bundles_held[1] as f64 / n,
                }
            }),
        };
        (self.estimator.name().to_owned(), report)
    }
}

/// Runs the evaluation over every frame of `source`. `source_label` names the source in the
/// report. Truth: `source.logs_truth()`, read again each frame (a world may change).
// One loop over the frames, every stage in order; the hook's steps are functions of their own.
#[allow(clippy::too_many_lines)]
pub fn evaluate(
    source_label: &str,
    source: &mut dyn FrameSource,
    segmenter: &mut dyn Segmenter,
    methods: Vec<Box<dyn GripEstimator + Send>>,
    config: &EvalConfig,
    hooks: &mut EvalHooks<'_>,
) -> Result<EvalReport, EvalError> {
    if methods.is_empty() {
        return Err(EvalError::NoMethods);
    }
    let no_truth = || EvalError::NoTruth {
        source_label: source_label.to_owned(),
    };
    let mut logs: Vec<LogTruth> = source.logs_truth().ok_or_else(no_truth)?;
    if logs.is_empty() {
        return Err(no_truth());
    }
    let mut truths = true_grips(&logs);
    let mut hook = new_hook(config, methods.len(), logs.len())?;
    let mut crane_free_at_s = f64::NEG_INFINITY;

    let mut methods: Vec<MethodState> = methods.into_iter().map(MethodState::new).collect();
    let mut tracker = SortTracker::new(config.tracker);
    let mut frame_skips: BTreeMap<String, u64> = BTreeMap::new();
    let (mut source_ms, mut segment_ms, mut track_ms) = (Vec::new(), Vec::new(), Vec::new());
    let (mut frames, mut segmented) = (0_u64, 0_u64);
    let mut first_segment_error: Option<String> = None;

    loop {
        let started = Instant::now();
        let Some(next) = source.next_frame() else {
            break;
        };
        let frame = match next {
            Ok(frame) => frame,
            Err(err) => {
                tracing::warn!("{source_label}: skipping a frame: {err}");
                *frame_skips
                    .entry(skip::SOURCE_ERROR.to_owned())
                    .or_default() += 1;
                hooks.progress.inc(1);
                continue;
            }
        };
        source_ms.push(ms_since(started));
        frames += 1;
        hooks.progress.inc(1);
        if let Some(now) = source.logs_truth()
            && now != logs
        {
            logs = now;
            truths = true_grips(&logs);
        }

        let started = Instant::now();
        let instances = match segmenter.segment(&frame) {
            Ok(instances) => instances,
            Err(err) => {
                tracing::debug!("{source_label}: frame {}: {err}", frame.index);
                first_segment_error.get_or_insert_with(|| err.to_string());
                *frame_skips
                    .entry(skip::SEGMENT_ERROR.to_owned())
                    .or_default() += 1;
                continue;
            }
        };
        segment_ms.push(ms_since(started));
        segmented += 1;

        let started = Instant::now();
        let tracks = tracker.update(&instances);
        track_ms.push(ms_since(started));

        for method in &mut methods {
            let grip = method.run_frame(
                &frame,
                &instances,
                &tracks.per_instance,
                &truths,
                config,
                hooks,
            )?;
            if let Some(h) = hook.as_mut()
                && let Some((target, tracks)) = grip
                && frame.stamp_s >= crane_free_at_s
            {
                hook_grip(h, source, source_label, method, &target, &tracks)?;
                crane_free_at_s = frame.stamp_s + h.cycle_s;
            }
        }
    }

    if frames > 0 && segmented == 0 {
        return Err(EvalError::SegmenterFailed {
            segmenter: segmenter.name().to_owned(),
            frames,
            first: first_segment_error.unwrap_or_default(),
        });
    }
    if let Some(sink) = hooks.estimates.as_mut() {
        sink.flush().map_err(EvalError::WriteEstimates)?;
    }

    let segment = percentile_stat(&mut segment_ms);
    let track = percentile_stat(&mut track_ms);
    let methods = methods
        .into_iter()
        .map(|m| m.into_report(&frame_skips, segment, track))
        .collect();
    Ok(EvalReport {
        source: source_label.to_owned(),
        segmenter: segmenter.name().to_owned(),
        frames,
        source_ms: percentile_stat(&mut source_ms),
        methods,
        hook,
    })
}

/// The `--hook` report to fill, when the crane hook grips; checks its settings.
fn new_hook(
    config: &EvalConfig,
    methods: usize,
    logs: usize,
) -> Result<Option<HookReport>, EvalError> {
    Ok(match config.hook_cycle_s {
        None => None,
        Some(cycle_s) if !(cycle_s.is_finite() && cycle_s > 0.0) => {
            return Err(EvalError::BadHookCycle { cycle_s });
        }
        Some(_) if methods != 1 => return Err(EvalError::HookNeedsOneMethod { methods }),
        Some(cycle_s) => Some(HookReport {
            cycle_s,
            logs_at_start: logs as u64,
            logs_left: logs as u64,
            ..HookReport::default()
        }),
    })
}

/// `--hook`: the crane closes at `target`; the lifted logs are counted and forgotten.
fn hook_grip(
    h: &mut HookReport,
    source: &mut dyn FrameSource,
    source_label: &str,
    method: &mut MethodState,
    target: &GripTarget,
    tracks: &[TrackId],
) -> Result<(), EvalError> {
    let report = source
        .execute_grip(target)
        .ok_or_else(|| EvalError::NoCrane {
            source_label: source_label.to_owned(),
        })?;
    h.grips += 1;
    h.bundle_grips += u64::from(tracks.len() > 1);
    match report.outcome {
        GripOutcome::Gripped { log_ids } => {
            h.logs_lifted += log_ids.len() as u64;
            method.estimator.forget(tracks);
        }
        GripOutcome::Missed { .. } => h.missed += 1,
    }
    h.logs_left = report.logs_left as u64;
    Ok(())
}

fn ms_since(started: Instant) -> f64 {
    started.elapsed().as_secs_f64() * 1e3
}

fn write_line(sink: &mut dyn Write, line: &EstimateLine) -> Result<(), EvalError> {
    serde_json::to_writer(&mut *sink, line)
        .map_err(|e| EvalError::WriteEstimates(std::io::Error::other(e)))?;
    sink.write_all(b"\n").map_err(EvalError::WriteEstimates)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn error(log_id: u16, radial_m: f64) -> EstimateError {
        EstimateError {
            log_index: usize::from(log_id),
            log_id,
            axial_m: 0.0,
            radial_m,
            vertical_m: 0.0,
            distance_m: radial_m.abs(),
            roll_rad: 0.0,
            yaw_rad: 0.0,
            section: None,
            verdict: None,
        }
    }

    #[test]
    fn the_log_weighted_share_counts_each_log_once() {
        let mut check = SigmaCheck::default();
        // Log 1: nine estimates well within their 2 cm; log 2: one 5 cm off.
        for _ in 0..9 {
            check.add(&error(1, 0.01), [0.02; 3]);
        }
        check.add(&error(2, -0.05), [0.02; 3]);
        let report = check.report().expect("estimates");
        assert_eq!((report.estimates, report.logs), (10, 2));
        assert!((report.radial_pct - 90.0).abs() < 1e-9, "{report:?}");
        assert!(
            (report.log_weighted_pct[0] - 50.0).abs() < 1e-9,
            "{report:?}"
        );
        assert!(
            (report.log_weighted_pct[1] - 100.0).abs() < 1e-9,
            "{report:?}"
        );
    }
}
