//! A stand-in source of protocol traffic, for bringing up the link before a camera or the
//! simulator is attached: a few log-shaped detections drift across a 1280x720 image as if the
//! machine drove past them, each with a mask, a 3D summary and a grip candidate.
//!
//! It exercises every edge-to-operator message with realistic sizes and rates. It is *not*
//! perception: nothing here is measured from images. `--source standin` says so in every
//! status message.

use loggrip_common::protocol::edge_to_operator::{
    DetectedLog, Detections, GraspClass, GraspConditions, GraspVerdict, GripCandidate,
    GripCandidates, GripMethod, LogSummary,
};
use loggrip_common::protocol::{BoxPx, CandidateId, Pose, RleMask, TrackId};

const WIDTH: u32 = 1280;
const HEIGHT: u32 = 720;
const LOGS: u64 = 4;

/// Generates one frame's messages at a time.
#[derive(Debug, Default)]
pub struct StandIn {
    next_candidate: u64,
}

impl StandIn {
    /// Messages for frame `frame_id` (15 Hz frame clock).
    pub fn frame(&mut self, frame_id: u64, capture_time_ns: i64) -> (Detections, GripCandidates) {
        let t_s = frame_id as f64 / 15.0;
        let mut logs = Vec::new();
        let mut candidates = Vec::new();
        for k in 0..LOGS {
            // Each log crosses the image in 20 s, the next one 5 s behind.
            let phase = (t_s / 20.0 + k as f64 * 0.25).fract();
            let cx = (phase * f64::from(WIDTH + 400)) - 200.0;
            let cy = 380.0 + 60.0 * (k as f64);
            let half_w = 170.0;
            let half_h = 28.0 + 4.0 * k as f64;
            let u_min = (cx - half_w).max(0.0);
            let u_max = (cx + half_w).min(f64::from(WIDTH - 1));
            if u_max <= u_min + 2.0 {
                continue;
            }
            let bbox = BoxPx {
                u_min: u_min as u32,
                v_min: (cy - half_h) as u32,
                u_max: u_max as u32,
                v_max: (cy + half_h).min(f64::from(HEIGHT - 1)) as u32,
            };
            let mut pixels = Vec::new();
            for v in bbox.v_min..=bbox.v_max {
                for u in bbox.u_min..=bbox.u_max {
                    let x = (f64::from(u) - cx) / half_w;
                    let y = (f64::from(v) - cy) / half_h;
                    if x * x * x * x + y * y <= 1.0 {
                        pixels.push(v * WIDTH + u);
                    }
                }
            }
            let track_id = TrackId(k + 1);
            let range_m = 3.0 + k as f64 * 0.8;
            let centroid = [range_m, (cx - 640.0) / 200.0, 0.15];
            logs.push(DetectedLog {
                track_id,
                score: 0.92 - 0.05 * k as f32,
                bbox,
                mask: RleMask::from_sorted_pixels(bbox, WIDTH, &pixels),
                summary: Some(LogSummary {
                    centroid_world_m: centroid,
                    axis_world: [0.0, 1.0, 0.0],
                    extent_m: [4.0, 0.3, 0.3],
                    point_count: pixels.len() as u32,
                }),
            });
            self.next_candidate += 1;
            candidates.push(GripCandidate {
                id: CandidateId(self.next_candidate),
                track_ids: vec![track_id],
                method: GripMethod::Paper,
                grip_surface_world_m: [centroid[0], centroid[1], 0.3],
                grip_axis_world_m: None,
                axis_world: [0.0, 1.0, 0.0],
                range_m: range_m as f32,
                grasp: GraspVerdict {
                    verdict: GraspClass::Graspable,
                    conditions: GraspConditions::ALL,
                    probability: None,
                },
                uncertainty: None,
                ttl_ms: 2000,
            });
        }
        let proposed = candidates
            .iter()
            .min_by(|a, b| a.range_m.total_cmp(&b.range_m))
            .map(|c| c.id);
        (
            Detections {
                frame_id,
                capture_time_ns,
                world_from_camera: Pose::IDENTITY,
                image_width: WIDTH,
                image_height: HEIGHT,
                logs,
            },
            GripCandidates {
                frame_id,
                capture_time_ns,
                candidates,
                proposed,
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use loggrip_common::protocol::{MachineId, Sender, SessionEpoch, SiteId, decode, encode};

    #[test]
    fn stand_in_messages_are_valid_protocol() {
        let mut s = StandIn::default();
        let mut sender = Sender::new(
            SiteId::new("dev").unwrap(),
            MachineId::new("m").unwrap(),
            SessionEpoch(1),
        );
        for frame in (0..600).step_by(37) {
            let (det, cand) = s.frame(frame, 0);
            assert!(!det.logs.is_empty());
            let bytes = encode(&sender.seal(det.clone(), 0)).unwrap();
            assert_eq!(decode::<Detections>(&bytes).unwrap().body, det);
            let bytes = encode(&sender.seal(cand.clone(), 0)).unwrap();
            assert_eq!(decode::<GripCandidates>(&bytes).unwrap().body, cand);
        }
    }
}
