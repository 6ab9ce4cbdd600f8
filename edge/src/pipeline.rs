//! One frame through the whole pipeline, into protocol messages: segment -> track -> estimate
//! -> judge against the grapple -> `Detections` + `GripCandidates`.
//!
//! No network here: `run` publishes what [`Pipeline::process`] returns, and tests call it on
//! simulator frames directly.

use std::time::Instant;

use loggrip_common::graspable::{self, Frustum, Grapple, GraspClass, GraspConditions};
use loggrip_common::protocol::edge_to_operator::{
    DetectedLog, Detections, GraspVerdict, GripCandidate, GripCandidates, GripMethod,
    GripUncertainty, LogSummary,
};
use loggrip_common::protocol::{BoxPx, CandidateId, Pose, RleMask};
use nalgebra::Vector3;

use crate::control::Choices;
use crate::frame::{Frame, Instance, SegmentError, Segmenter};
use crate::grip::bundle::BundleEstimate;
use crate::grip::{
    GripEstimate, GripEstimator, GripOutput, SelectionConfig, SkipCounts, estimate_frame,
    select_proposal,
};
use crate::track::{SortTracker, TrackFrame, TrackerConfig};
use crate::view::{ViewProducts, Views};

/// Time spent in each stage of one frame (ms).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    pub segment_ms: f64,
    pub track_ms: f64,
    pub grip_ms: f64,
}

/// Everything one frame produced.
#[derive(Clone, Debug)]
pub struct FrameOutput {
    pub detections: Detections,
    pub candidates: GripCandidates,
    /// The proposed estimate in full (for the crane and for evaluation).
    pub proposal: Option<GripEstimate>,
    pub times: StageTimes,
    pub skips: SkipCounts,
    /// The camera frame and point cloud for viewers, when due ([`Pipeline::with_views`]).
    pub views: ViewProducts,
    /// Why the view products of this frame are missing, if they failed.
    pub view_error: Option<String>,
}

/// Pipeline settings.
#[derive(Clone, Copy, Debug)]
pub struct PipelineConfig {
    pub tracker: TrackerConfig,
    pub grapple: Grapple,
    /// How long a candidate stays approvable after it is sent (edge clock).
    pub candidate_ttl_ms: u32,
    /// The proposal rule, used again when the operator's choices override the estimator's
    /// proposal (the same rule the estimator was built with).
    pub selection: SelectionConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            tracker: TrackerConfig::default(),
            grapple: Grapple::default(),
            candidate_ttl_ms: 2000,
            selection: SelectionConfig::default(),
        }
    }
}

/// Segmenter, tracker and one grip estimator, with the candidate numbering of one edge session.
pub struct Pipeline {
    segmenter: Box<dyn Segmenter + Send>,
    tracker: SortTracker,
    estimator: Box<dyn GripEstimator + Send>,
    method: GripMethod,
    config: PipelineConfig,
    last_candidate: u64,
    views: Option<Views>,
    choices: Choices,
}

impl Pipeline {
    pub fn new(
        segmenter: Box<dyn Segmenter + Send>,
        estimator: Box<dyn GripEstimator + Send>,
        method: GripMethod,
        config: PipelineConfig,
    ) -> Self {
        Self {
            segmenter,
            tracker: SortTracker::new(config.tracker),
            estimator,
            method,
            config,
            last_candidate: 0,
            views: None,
            choices: Choices::default(),
        }
    }

    /// The controlling operator's choices from now on: a candidate on the selected log is
    /// proposed whenever there is one, and no candidate on a rejected log is proposed.
    pub fn set_choices(&mut self, choices: Choices) {
        self.choices = choices;
    }

    /// The logs of `tracks` were lifted: the estimator forgets them (a remembered model of a
    /// lifted log must not become a bundle partner).
    pub fn forget(&mut self, tracks: &[crate::track::TrackId]) {
        self.estimator.forget(tracks);
    }

    /// Also builds the view products (camera JPEG, log point cloud) at their rates.
    #[must_use]
    pub fn with_views(mut self, views: Views) -> Self {
        self.views = Some(views);
        self
    }

    /// The bundle candidates of `grips`, appended to `candidates`; returns the id of the
    /// proposed one: the estimator's bundle around the proposed log, unless the operator chose a
    /// log or rejected a member.
    fn push_bundles(
        &mut self,
        grips: &GripOutput,
        candidates: &mut Vec<GripCandidate>,
    ) -> Option<CandidateId> {
        let proposed_bundle = grips.proposed_bundle.filter(|&b| {
            let bundle = &grips.bundles[b];
            self.choices.selected_track.is_none()
                && grips
                    .proposal()
                    .and_then(|p| p.track_id)
                    .is_some_and(|t| bundle.track_ids.contains(&t))
                && !bundle
                    .track_ids
                    .iter()
                    .any(|t| self.choices.rejected_tracks.contains(t))
        });
        let mut proposed = None;
        for (index, bundle) in grips.bundles.iter().enumerate() {
            self.last_candidate += 1;
            let id = CandidateId(self.last_candidate);
            if proposed_bundle == Some(index) {
                proposed = Some(id);
            }
            candidates.push(bundle_candidate(
                id,
                bundle,
                self.method,
                self.config.candidate_ttl_ms,
            ));
        }
        proposed
    }

    /// Runs one frame; `capture_time_ns` is stamped on both messages.
    pub fn process(
        &mut self,
        frame: &Frame,
        capture_time_ns: i64,
    ) -> Result<FrameOutput, SegmentError> {
        let t0 = Instant::now();
        let instances = self.segmenter.segment(frame)?;
        let t1 = Instant::now();
        let tracks = self.tracker.update(&instances);
        let t2 = Instant::now();
        let mut grips = estimate_frame(
            self.estimator.as_mut(),
            frame,
            &instances,
            &tracks.per_instance,
        );
        let estimator = &self.estimator;
        grips.proposed = steer(
            &grips.estimates,
            grips.proposed,
            &self.choices,
            &self.config.selection,
            &|e: &GripEstimate| estimator.proposable(e),
        );
        let t3 = Instant::now();
        let ms = |a: Instant, b: Instant| b.duration_since(a).as_secs_f64() * 1e3;
        let (views, view_error) = match self.views.as_mut() {
            None => (ViewProducts::default(), None),
            Some(v) => match v.frame(frame, capture_time_ns, &instances, &tracks) {
                Ok(products) => (products, None),
                Err(e) => (ViewProducts::default(), Some(e.to_string())),
            },
        };

        let detections = detections(
            frame,
            capture_time_ns,
            &instances,
            &tracks,
            &grips.estimates,
        );
        let mut candidates = Vec::new();
        let mut proposed = None;
        for (index, estimate) in grips.estimates.iter().enumerate() {
            if !estimate.candidate {
                continue;
            }
            let Some(track_id) = estimate.track_id else {
                continue;
            };
            self.last_candidate += 1;
            let id = CandidateId(self.last_candidate);
            if grips.proposed == Some(index) {
                proposed = Some(id);
            }
            candidates.push(GripCandidate {
                id,
                track_ids: vec![track_id],
                method: self.method,
                grip_surface_world_m: estimate.grip_point_in_world.coords.into(),
                grip_axis_world_m: estimate.axis_point_in_world.map(|p| p.coords.into()),
                axis_world: estimate.axis_in_world.into_inner().into(),
                range_m: estimate.range_m as f32,
                grasp: self_verdict(&self.config.grapple, estimate),
                uncertainty: estimate
                    .sigma_m
                    .map(|[radial, axial, vertical]| GripUncertainty {
                        radial_m: radial as f32,
                        axial_m: axial as f32,
                        vertical_m: vertical as f32,
                    }),
                ttl_ms: self.config.candidate_ttl_ms,
            });
        }
        if let Some(id) = self.push_bundles(&grips, &mut candidates) {
            proposed = Some(id);
        }
        Ok(FrameOutput {
            detections,
            candidates: GripCandidates {
                frame_id: frame.index,
                capture_time_ns,
                candidates,
                proposed,
            },
            proposal: grips.proposal().cloned(),
            times: StageTimes {
                segment_ms: ms(t0, t1),
                track_ms: ms(t1, t2),
                grip_ms: ms(t2, t3),
            },
            skips: grips.skips,
            views,
            view_error,
        })
    }
}

/// The proposal after the operator's choices: the selected log's candidate when the frame has
/// one; otherwise the estimator's proposal unless it is on a rejected log, in which case the
/// proposal rule runs again without the rejected logs, among the estimates the estimator would
/// propose at all (`proposable`: the fused method's certainty thresholds).
fn steer(
    estimates: &[GripEstimate],
    proposed: Option<usize>,
    choices: &Choices,
    selection: &SelectionConfig,
    proposable: &dyn Fn(&GripEstimate) -> bool,
) -> Option<usize> {
    if let Some(selected) = choices.selected_track
        && let Some(index) = estimates
            .iter()
            .position(|e| e.candidate && e.track_id == Some(selected))
    {
        return Some(index);
    }
    let rejected = |e: &GripEstimate| {
        e.track_id
            .is_some_and(|t| choices.rejected_tracks.contains(&t))
    };
    match proposed.and_then(|i| estimates.get(i)) {
        Some(e) if rejected(e) => {
            let others: Vec<GripEstimate> = estimates
                .iter()
                .map(|e| GripEstimate {
                    candidate: e.candidate && !rejected(e) && proposable(e),
                    ..e.clone()
                })
                .collect();
            // The skips were counted by the estimator's own pass.
            select_proposal(&others, selection, &mut SkipCounts::default())
        }
        _ => proposed,
    }
}

/// The `Detections` message of one frame: every reported track with its mask and, when it was
/// estimated, its 3D summary.
fn detections(
    frame: &Frame,
    capture_time_ns: i64,
    instances: &[Instance],
    tracks: &TrackFrame,
    estimates: &[GripEstimate],
) -> Detections {
    let width = frame.intrinsics.width;
    let logs = tracks
        .per_instance
        .iter()
        .flatten()
        .filter(|t| t.reported)
        .filter_map(|t| {
            let instance = instances.get(t.instance)?;
            let [u_min, v_min, u_max, v_max] = instance.bbox_px;
            let bbox = BoxPx {
                u_min,
                v_min,
                u_max,
                v_max,
            };
            let summary = estimates
                .iter()
                .find(|e| e.instance == t.instance)
                .map(|e| LogSummary {
                    centroid_world_m: e.centroid_in_world.coords.into(),
                    axis_world: e.axis_in_world.into_inner().cast::<f32>().into(),
                    extent_m: e.extent_m.map(|x| x as f32),
                    point_count: e.point_count as u32,
                });
            Some(DetectedLog {
                track_id: t.track_id,
                score: instance.score.clamp(0.0, 1.0),
                bbox,
                mask: RleMask::from_sorted_pixels(bbox, width, &instance.pixels),
                summary,
            })
        })
        .collect();
    Detections {
        frame_id: frame.index,
        capture_time_ns,
        world_from_camera: Pose::from_isometry(&frame.world_from_camera),
        image_width: width,
        image_height: frame.intrinsics.height,
        logs,
    }
}

/// The candidate of a bundle grip: every member's track, the grapple at the bundle's top above
/// its combined centre of gravity, the largest member sigma per axis.
fn bundle_candidate(
    id: CandidateId,
    bundle: &BundleEstimate,
    method: GripMethod,
    ttl_ms: u32,
) -> GripCandidate {
    let sigma = bundle.sigma_m;
    GripCandidate {
        id,
        track_ids: bundle.track_ids.clone(),
        method,
        grip_surface_world_m: bundle.grip_point_in_world.coords.into(),
        grip_axis_world_m: Some(bundle.centre_of_gravity_in_world.coords.into()),
        axis_world: bundle.axis_in_world.into_inner().into(),
        range_m: bundle.range_m as f32,
        // Every member's centre is in P_in at the nominal placement (else no bundle).
        grasp: GraspVerdict {
            verdict: GraspClass::Graspable,
            conditions: GraspConditions::ALL,
            probability: Some(bundle.grasp_probability as f32),
        },
        uncertainty: Some(GripUncertainty {
            radial_m: sigma[0] as f32,
            axial_m: sigma[1] as f32,
            vertical_m: sigma[2] as f32,
        }),
        ttl_ms,
    }
}

/// The edge's own verdict: would the grapple, placed at the estimate, close around the log *as
/// the edge estimated it* (a cylinder along the estimated axis through the points' centroid,
/// with the radius their middle extent suggests). The evaluation judges against the true log
/// instead; this is what the operator sees before a grip.
pub(crate) fn self_verdict(grapple: &Grapple, estimate: &GripEstimate) -> GraspVerdict {
    let axis: Vector3<f64> = estimate.axis_in_world.into_inner();
    let log = if let Some(model) = &estimate.log_model {
        // The method's own model of the whole log.
        model.frustum()
    } else {
        // The paper's: a cylinder around the visible points.
        let half_length_m = (estimate.extent_m[0] / 2.0).max(0.05);
        let radius_m = (estimate.extent_m[1] / 2.0).clamp(0.03, 0.5);
        Frustum {
            small_end: estimate.centroid_in_world - axis * half_length_m,
            large_end: estimate.centroid_in_world + axis * half_length_m,
            small_radius_m: radius_m,
            large_radius_m: radius_m,
        }
    };
    let probability = estimate.grasp_probability.map(|p| p as f32);
    match graspable::judge_estimate(grapple, &estimate.grip_point_in_world, &axis, &log) {
        Some((_, verdict)) => GraspVerdict {
            verdict: verdict.class,
            conditions: verdict.centre,
            probability,
        },
        None => GraspVerdict {
            verdict: GraspClass::Outside,
            conditions: GraspConditions::default(),
            probability,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grip::fused::{FusedConfig, FusedEstimator};
    use crate::grip::paper::{PaperConfig, PaperEstimator};
    use crate::segment::oracle::{DetectorErrorModel, OracleSegmenter};
    use crate::sim::source::{SourceOptions, open_source};
    use loggrip_common::protocol::{MachineId, Sender, SessionEpoch, SiteId, TrackId, decode};

    #[test]
    fn the_operators_choices_steer_the_proposal() {
        use crate::grip::tests::estimate;
        let selection = SelectionConfig::default();
        // Logs 0..=3 at 3, 4, 5 and 5.5 m; log 1 is no candidate; the estimator proposed log 0.
        let estimates = [
            estimate(0, 3.0, true),
            estimate(1, 4.0, false),
            estimate(2, 5.0, true),
            estimate(3, 5.5, true),
        ];
        let any = |e: &GripEstimate| e.candidate;
        let steered = |choices: &Choices| steer(&estimates, Some(0), choices, &selection, &any);
        assert_eq!(steered(&Choices::default()), Some(0));
        let choose = |selected: Option<u64>, rejected: &[u64]| Choices {
            selected_track: selected.map(TrackId),
            rejected_tracks: rejected.iter().copied().map(TrackId).collect(),
        };
        // A selected log with a candidate is proposed, even when it is not the nearest.
        assert_eq!(steered(&choose(Some(3), &[])), Some(3));
        // A selected log without a candidate changes nothing.
        assert_eq!(steered(&choose(Some(1), &[])), Some(0));
        assert_eq!(steered(&choose(Some(9), &[])), Some(0));
        // A rejected log is skipped for the next nearest candidate in range.
        assert_eq!(steered(&choose(None, &[0])), Some(2));
        assert_eq!(steered(&choose(None, &[0, 2])), Some(3));
        assert_eq!(steered(&choose(None, &[0, 2, 3])), None);
        // Rejecting other logs leaves the proposal alone.
        assert_eq!(steered(&choose(None, &[2])), Some(0));
        // No proposal stays no proposal unless a log is selected.
        assert_eq!(
            steer(&estimates, None, &choose(None, &[0]), &selection, &any),
            None
        );
        // The next one must be one the estimator would propose at all (log 2 is uncertain).
        let not_two = |e: &GripEstimate| e.candidate && e.instance != 2;
        assert_eq!(
            steer(
                &estimates,
                Some(0),
                &choose(None, &[0]),
                &selection,
                &not_two
            ),
            Some(3)
        );
    }

    #[test]
    fn a_rejected_log_is_not_proposed_and_a_selected_one_is() {
        let mut source = open_source(
            "sim:sparse",
            &SourceOptions {
                frames: Some(90),
                threads: Some(1),
                ..SourceOptions::default()
            },
        )
        .unwrap();
        let mut pipeline = Pipeline::new(
            Box::new(OracleSegmenter::new(DetectorErrorModel::perfect())),
            Box::new(PaperEstimator::new(PaperConfig::default())),
            GripMethod::Paper,
            PipelineConfig::default(),
        );
        // Per frame: whether the log has a candidate, and the proposed candidate's log.
        let mut rejected_phase = Vec::new();
        let mut selected_phase = Vec::new();
        let mut track = None;
        while let Some(frame) = source.next_frame() {
            let out = pipeline.process(&frame.unwrap(), 0).unwrap();
            let proposed = out.candidates.proposed.and_then(|id| {
                let c = out.candidates.candidates.iter().find(|c| c.id == id)?;
                Some(c.track_ids[0])
            });
            let Some(t) = track else {
                // The first log proposed is rejected from the next frame on.
                track = proposed;
                if let Some(t) = track {
                    pipeline.set_choices(Choices {
                        selected_track: None,
                        rejected_tracks: [t].into(),
                    });
                }
                continue;
            };
            let has = out
                .candidates
                .candidates
                .iter()
                .any(|c| c.track_ids.contains(&t));
            if rejected_phase.len() < 15 {
                rejected_phase.push((has, proposed));
                if rejected_phase.len() == 15 {
                    // Then selected again.
                    pipeline.set_choices(Choices {
                        selected_track: Some(t),
                        rejected_tracks: std::collections::BTreeSet::new(),
                    });
                }
            } else if selected_phase.len() < 15 {
                selected_phase.push((has, proposed));
            }
        }
        let t = track.expect("the sparse drive proposes a log");
        assert_eq!(
            selected_phase.len(),
            15,
            "enough frames after the first proposal"
        );
        assert!(
            rejected_phase.iter().any(|(has, _)| *has),
            "the rejected log keeps its candidates (it is only not proposed)"
        );
        for (_, proposed) in &rejected_phase {
            assert_ne!(*proposed, Some(t), "a rejected log was proposed");
        }
        assert!(selected_phase.iter().any(|(has, _)| *has));
        for (has, proposed) in &selected_phase {
            if *has {
                assert_eq!(
                    *proposed,
                    Some(t),
                    "the selected log's candidate is proposed"
                );
            }
        }
    }

    #[test]
    fn simulator_frames_become_valid_protocol_messages() {
        let mut source = open_source(
            "sim:sparse",
            &SourceOptions {
                frames: Some(12),
                threads: Some(1),
                ..SourceOptions::default()
            },
        )
        .unwrap();
        let mut pipeline = Pipeline::new(
            Box::new(OracleSegmenter::new(DetectorErrorModel::default())),
            Box::new(PaperEstimator::new(PaperConfig::default())),
            GripMethod::Paper,
            PipelineConfig::default(),
        );
        let mut sender = Sender::new(
            SiteId::new("t").unwrap(),
            MachineId::new("m").unwrap(),
            SessionEpoch(1),
        );
        let (mut logs_seen, mut candidates_seen) = (0, 0);
        while let Some(frame) = source.next_frame() {
            let frame = frame.unwrap();
            let out = pipeline.process(&frame, 0).unwrap();
            logs_seen += out.detections.logs.len();
            candidates_seen += out.candidates.candidates.len();
            // Everything the pipeline says passes the operator's decoder and its validation.
            let d = sender.encode(out.detections.clone(), 0).unwrap();
            assert_eq!(decode::<Detections>(&d).unwrap().body, out.detections);
            let c = sender.encode(out.candidates.clone(), 0).unwrap();
            assert_eq!(decode::<GripCandidates>(&c).unwrap().body, out.candidates);
            if let Some(p) = out.candidates.proposed {
                let proposal = out
                    .proposal
                    .as_ref()
                    .expect("a proposed id has an estimate");
                assert!(out.candidates.candidates.iter().any(|c| c.id == p));
                assert!((2.7..=6.0).contains(&proposal.range_m));
            }
        }
        assert!(
            logs_seen > 0,
            "the sparse scenario shows logs in its first frames"
        );
        assert!(
            candidates_seen > 0,
            "logs tracked for two frames become candidates"
        );
    }

    #[test]
    fn fused_candidates_carry_their_uncertainty_over_the_protocol() {
        let mut source = open_source(
            "sim:dense",
            &SourceOptions {
                frames: Some(14),
                threads: Some(1),
                ..SourceOptions::default()
            },
        )
        .unwrap();
        let mut pipeline = Pipeline::new(
            Box::new(OracleSegmenter::new(DetectorErrorModel::default())),
            Box::new(FusedEstimator::new(FusedConfig::default())),
            GripMethod::Fused,
            PipelineConfig::default(),
        );
        let mut sender = Sender::new(
            SiteId::new("t").unwrap(),
            MachineId::new("m").unwrap(),
            SessionEpoch(1),
        );
        let mut with_uncertainty = 0;
        while let Some(frame) = source.next_frame() {
            let out = pipeline.process(&frame.unwrap(), 0).unwrap();
            let c = sender.encode(out.candidates.clone(), 0).unwrap();
            // The operator's decoder (with its validation) takes them as they are.
            assert_eq!(decode::<GripCandidates>(&c).unwrap().body, out.candidates);
            for candidate in &out.candidates.candidates {
                assert_eq!(candidate.method, GripMethod::Fused);
                assert!(candidate.grip_axis_world_m.is_some());
                let u = candidate
                    .uncertainty
                    .expect("fused candidates know their sigma");
                let p = candidate.grasp.probability.expect("and their probability");
                assert!(u.radial_m > 0.0 && u.axial_m > 0.0 && u.vertical_m > 0.0);
                assert!((0.0..=1.0).contains(&p));
                with_uncertainty += 1;
            }
        }
        assert!(with_uncertainty > 0, "no fused candidates in 14 frames");
    }
}
