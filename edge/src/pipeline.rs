//! One frame through the whole pipeline, into protocol messages: segment -> track -> estimate
//! -> judge against the grapple -> `Detections` + `GripCandidates`.
//!
//! No network here: `run` publishes what [`Pipeline::process`] returns, and tests call it on
//! simulator frames directly.

use std::time::Instant;

use loggrip_common::graspable::{self, Frustum, Grapple, GraspClass, GraspConditions};
use loggrip_common::protocol::edge_to_operator::{
    DetectedLog, Detections, GraspVerdict, GripCandidate, GripCandidates, GripMethod, LogSummary,
};
use loggrip_common::protocol::{BoxPx, CandidateId, Pose, RleMask};
use nalgebra::Vector3;

use crate::frame::{Frame, Instance, SegmentError, Segmenter};
use crate::grip::{GripEstimate, GripEstimator, SkipCounts, estimate_frame};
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
}

impl Default for PipelineConfig {
    fn default() -> Self {
        Self {
            tracker: TrackerConfig::default(),
            grapple: Grapple::default(),
            candidate_ttl_ms: 2000,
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
        }
    }

    /// Also builds the view products (camera JPEG, log point cloud) at their rates.
    #[must_use]
    pub fn with_views(mut self, views: Views) -> Self {
        self.views = Some(views);
        self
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
        let grips = estimate_frame(
            self.estimator.as_mut(),
            frame,
            &instances,
            &tracks.per_instance,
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
                uncertainty: None,
                ttl_ms: self.config.candidate_ttl_ms,
            });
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

/// The edge's own verdict: would the grapple, placed at the estimate, close around the log *as
/// the edge estimated it* (a cylinder along the estimated axis through the points' centroid,
/// with the radius their middle extent suggests). The evaluation judges against the true log
/// instead; this is what the operator sees before a grip.
fn self_verdict(grapple: &Grapple, estimate: &GripEstimate) -> GraspVerdict {
    let axis: Vector3<f64> = estimate.axis_in_world.into_inner();
    let half_length_m = (estimate.extent_m[0] / 2.0).max(0.05);
    let radius_m = (estimate.extent_m[1] / 2.0).clamp(0.03, 0.5);
    let log = Frustum {
        small_end: estimate.centroid_in_world - axis * half_length_m,
        large_end: estimate.centroid_in_world + axis * half_length_m,
        small_radius_m: radius_m,
        large_radius_m: radius_m,
    };
    match graspable::judge_estimate(grapple, &estimate.grip_point_in_world, &axis, &log) {
        Some((_, verdict)) => GraspVerdict {
            verdict: verdict.class,
            conditions: verdict.centre,
            probability: None,
        },
        None => GraspVerdict {
            verdict: GraspClass::Outside,
            conditions: GraspConditions::default(),
            probability: None,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grip::paper::{PaperConfig, PaperEstimator};
    use crate::segment::oracle::{DetectorErrorModel, OracleSegmenter};
    use crate::sim::source::{SourceOptions, open_source};
    use loggrip_common::protocol::{MachineId, Sender, SessionEpoch, SiteId, decode};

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
}
