//! Multiple-object tracking of the segmented logs with SORT (Bewley et al. 2016), as the paper
//! does: a constant-velocity Kalman filter per track on the mask's bounding box
//! ([`kalman::BoxKalman`]), Hungarian assignment on IoU ([`hungarian::solve`]), an IoU
//! threshold, `min_hits` and `max_age`. No appearance model.
//!
//! One [`SortTracker::update`] per frame, with that frame's instances; the answer says, per
//! instance, which track it got and whether it is a grip *candidate*. The paper's rule is that a
//! log becomes a candidate only when it is tracked in the previous and the current frame; we read
//! "tracked" as SORT's output rule (the track was matched this frame and has `hit_streak >=
//! min_hits`, or the tracker is still in its first `min_hits` frames), so
//! [`TrackedInstance::is_candidate`] = reported now and reported in the previous frame.
//!
//! Deviation from `sort.py`'s defaults, on purpose: `max_age` is 3 frames, not 1, so a log that
//! the segmenter misses for two frames keeps its identity (the paper ran at about 5 Hz and its
//! detector missed logs often). After such a gap SORT resets the hit streak, so the track is
//! re-confirmed only after `min_hits` new matches; its id is the same throughout.

pub mod hungarian;
pub mod kalman;

use crate::frame::Instance;
use kalman::{BoxKalman, BoxPx};

/// A track's identity, unique within one tracker's life (from 1): the protocol's own type, so a
/// track id travels to the operator unchanged.
pub use loggrip_common::protocol::TrackId;

/// SORT's parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerConfig {
    /// A detection and a predicted track box match only with IoU at least this.
    pub iou_threshold: f64,
    /// Consecutive matches before a track is reported.
    pub min_hits: u32,
    /// Frames a track survives without a match.
    pub max_age_frames: u32,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            iou_threshold: 0.3,
            min_hits: 3,
            max_age_frames: 3,
        }
    }
}

/// What the tracker says about one instance of the current frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TrackedInstance {
    /// Index of the instance in the slice given to [`SortTracker::update`].
    pub instance: usize,
    pub track_id: TrackId,
    /// `true` when this instance started a new track this frame.
    pub new_track: bool,
    /// SORT would output this track this frame (matched now, `hit_streak >= min_hits` or warm-up).
    pub reported: bool,
    /// The track was matched (or created) in the previous frame too.
    pub matched_previous_frame: bool,
    /// The track was reported in the previous frame.
    pub reported_previous_frame: bool,
    /// Total matches of the track so far.
    pub hits: u32,
    /// Consecutive matches up to and including this frame.
    pub hit_streak: u32,
    /// Frames since the track was created.
    pub age_frames: u32,
}

impl TrackedInstance {
    /// The paper's rule: tracked (reported) in the previous and in the current frame.
    pub fn is_candidate(&self) -> bool {
        self.reported && self.reported_previous_frame
    }
}

/// The tracker's answer for one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrackFrame {
    /// One entry per instance, in instance order; `None` for an instance whose box is unusable.
    pub per_instance: Vec<Option<TrackedInstance>>,
    /// Instances whose bounding box could not start or update a track (empty or inverted box).
    pub unusable_boxes: usize,
    /// Tracks alive but not matched this frame (coasting on their prediction).
    pub coasting_tracks: usize,
}

impl TrackFrame {
    /// The tracked instances, in instance order.
    pub fn tracked(&self) -> impl Iterator<Item = &TrackedInstance> {
        self.per_instance.iter().flatten()
    }

    /// The instances that are grip candidates, in instance order.
    pub fn candidates(&self) -> impl Iterator<Item = &TrackedInstance> {
        self.tracked().filter(|t| t.is_candidate())
    }
}

/// A track's public state, for drawing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackState {
    pub track_id: TrackId,
    /// The filter's current box (after this frame's update or prediction).
    pub bbox: BoxPx,
    pub frames_since_update: u32,
    pub hit_streak: u32,
}

#[derive(Clone, Debug)]
struct Track {
    id: TrackId,
    kalman: BoxKalman,
    hits: u32,
    hit_streak: u32,
    age_frames: u32,
    frames_since_update: u32,
    reported_last_frame: bool,
}

/// SORT over the instances of successive frames.
#[derive(Clone, Debug)]
pub struct SortTracker {
    config: TrackerConfig,
    tracks: Vec<Track>,
    next_id: u64,
    frame_count: u64,
    // Reused buffers.
    predicted: Vec<BoxPx>,
    cost: Vec<f64>,
}

impl Default for SortTracker {
    fn default() -> Self {
        Self::new(TrackerConfig::default())
    }
}

impl SortTracker {
    pub fn new(config: TrackerConfig) -> Self {
        Self {
            config,
            tracks: Vec::new(),
            next_id: 1,
            frame_count: 0,
            predicted: Vec::new(),
            cost: Vec::new(),
        }
    }

    pub fn config(&self) -> &TrackerConfig {
        &self.config
    }

    /// Forgets every track (a new recording); ids keep counting up.
    pub fn reset(&mut self) {
        self.tracks.clear();
        self.frame_count = 0;
    }

    /// The live tracks, in creation order.
    pub fn tracks(&self) -> impl Iterator<Item = TrackState> + '_ {
        self.tracks.iter().filter_map(|t| {
            Some(TrackState {
                track_id: t.id,
                bbox: t.kalman.current()?,
                frames_since_update: t.frames_since_update,
                hit_streak: t.hit_streak,
            })
        })
    }

    /// One frame with its instances (their `bbox_px`).
    pub fn update(&mut self, instances: &[Instance]) -> TrackFrame {
        let boxes: Vec<BoxPx> = instances
            .iter()
            .map(|i| BoxPx::from_inclusive_bbox(i.bbox_px))
            .collect();
        self.update_boxes(&boxes)
    }

    /// One frame with its detection boxes.
    pub fn update_boxes(&mut self, boxes: &[BoxPx]) -> TrackFrame {
        self.frame_count += 1;
        let mut out = TrackFrame {
            per_instance: vec![None; boxes.len()],
            ..TrackFrame::default()
        };
        let matched_previous = self.predict_all();
        let usable: Vec<bool> = boxes
            .iter()
            .map(|b| b.is_finite() && b.width() > 0.0 && b.height() > 0.0)
            .collect();
        let track_of_box = self.associate(boxes, &usable);

        // Update the matched tracks, start tracks for the rest.
        let min_hits = self.config.min_hits;
        let warm_up = self.frame_count <= u64::from(min_hits);
        for (index, bbox) in boxes.iter().enumerate() {
            let updated = if usable[index] {
                self.update_or_start(*bbox, track_of_box[index], &matched_previous)
            } else {
                None
            };
            let Some((track_index, new_track, was_matched)) = updated else {
                out.unusable_boxes += 1;
                continue;
            };
            let track = &self.tracks[track_index];
            out.per_instance[index] = Some(TrackedInstance {
                instance: index,
                track_id: track.id,
                new_track,
                reported: track.hit_streak >= min_hits || warm_up,
                matched_previous_frame: was_matched,
                reported_previous_frame: track.reported_last_frame,
                hits: track.hits,
                hit_streak: track.hit_streak,
                age_frames: track.age_frames,
            });
        }

        // Remember who was reported, drop the tracks that are too old.
        for track in &mut self.tracks {
            track.reported_last_frame =
                track.frames_since_update == 0 && (track.hit_streak >= min_hits || warm_up);
        }
        let max_age = self.config.max_age_frames;
        self.tracks.retain(|t| t.frames_since_update <= max_age);
        out.coasting_tracks = self
            .tracks
            .iter()
            .filter(|t| t.frames_since_update > 0)
            .count();
        out
    }

    /// Predicts every track one frame ahead into `self.predicted` (same order as `self.tracks`)
    /// and drops those whose state degenerated (sort.py drops NaN boxes). Returns, per remaining
    /// track, whether it was matched in the previous frame.
    fn predict_all(&mut self) -> Vec<bool> {
        let mut matched_previous = Vec::with_capacity(self.tracks.len());
        self.predicted.clear();
        self.tracks.retain_mut(|track| {
            let was_matched_last_frame = track.frames_since_update == 0;
            track.age_frames += 1;
            if track.frames_since_update > 0 {
                track.hit_streak = 0;
            }
            track.frames_since_update += 1;
            if let Some(bbox) = track.kalman.predict() {
                self.predicted.push(bbox);
                matched_previous.push(was_matched_last_frame);
                true
            } else {
                false
            }
        });
        matched_previous
    }

    /// Hungarian assignment on -IoU between the boxes and the predicted tracks, pairs below the
    /// IoU threshold rejected. Returns the track index of each box.
    fn associate(&mut self, boxes: &[BoxPx], usable: &[bool]) -> Vec<Option<usize>> {
        let (rows, cols) = (boxes.len(), self.predicted.len());
        self.cost.clear();
        for (b, ok) in boxes.iter().zip(usable) {
            for p in &self.predicted {
                self.cost.push(if *ok { -b.iou(p) } else { 0.0 });
            }
        }
        let mut track_of_box = vec![None; rows];
        if rows == 0 || cols == 0 {
            return track_of_box;
        }
        // Costs are finite by construction (iou() never returns NaN), so this cannot fail; if it
        // ever did, every detection would simply start a new track.
        if let Ok(assignment) = hungarian::solve(&self.cost, rows, cols) {
            for (row, col) in assignment.pairs() {
                if usable[row] && -self.cost[row * cols + col] >= self.config.iou_threshold {
                    track_of_box[row] = Some(col);
                }
            }
        }
        track_of_box
    }

    /// Updates track `matched` with `bbox`, or starts a new track when there is none. Returns
    /// `(track index, new track, matched in the previous frame)`, `None` when the box was unusable.
    fn update_or_start(
        &mut self,
        bbox: BoxPx,
        matched: Option<usize>,
        matched_previous: &[bool],
    ) -> Option<(usize, bool, bool)> {
        if let Some(t) = matched {
            let track = &mut self.tracks[t];
            if !track.kalman.update(bbox) {
                return None;
            }
            track.frames_since_update = 0;
            track.hits += 1;
            track.hit_streak += 1;
            return Some((t, false, matched_previous[t]));
        }
        let kalman = BoxKalman::new(bbox)?;
        self.tracks.push(Track {
            id: TrackId(self.next_id),
            kalman,
            hits: 0,
            hit_streak: 0,
            age_frames: 0,
            frames_since_update: 0,
            reported_last_frame: false,
        });
        self.next_id += 1;
        Some((self.tracks.len() - 1, true, false))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(x: f64, y: f64, w: f64, h: f64) -> BoxPx {
        BoxPx {
            x1: x,
            y1: y,
            x2: x + w,
            y2: y + h,
        }
    }

    #[test]
    fn a_still_box_becomes_a_candidate_after_min_hits() {
        let mut tracker = SortTracker::default();
        let b = bx(100.0, 100.0, 200.0, 40.0);
        let mut ids = Vec::new();
        let mut candidate = Vec::new();
        for _ in 0..8 {
            let f = tracker.update_boxes(&[b]);
            let t = f.per_instance[0].expect("tracked");
            ids.push(t.track_id);
            candidate.push(t.is_candidate());
        }
        assert!(ids.iter().all(|&id| id == ids[0]));
        // Frames 1-3: warm-up (reported), so from frame 2 on tracked in the previous frame too.
        assert_eq!(
            candidate,
            vec![false, true, true, true, true, true, true, true]
        );
    }

    #[test]
    fn after_warm_up_a_new_track_needs_min_hits_plus_one_frames() {
        let mut tracker = SortTracker::default();
        for _ in 0..5 {
            tracker.update_boxes(&[bx(0.0, 0.0, 50.0, 50.0)]);
        }
        let far = bx(500.0, 300.0, 80.0, 30.0);
        let flags: Vec<(bool, bool)> = (0..6)
            .map(|_| {
                let f = tracker.update_boxes(&[bx(0.0, 0.0, 50.0, 50.0), far]);
                let t = f.per_instance[1].expect("tracked");
                (t.reported, t.is_candidate())
            })
            .collect();
        // hit_streak 0 (new), 1, 2, 3 -> reported at the 4th frame, candidate at the 5th.
        assert_eq!(
            flags,
            vec![
                (false, false),
                (false, false),
                (false, false),
                (true, false),
                (true, true),
                (true, true)
            ]
        );
    }

    /// Two logs' boxes cross (one moving right, one left, `dy_px` apart vertically), and the
    /// segmenter misses both for two frames after the crossing.
    fn crossing_with_dropout(dy_px: f64) {
        let mut tracker = SortTracker::default();
        let mut first: Option<(TrackId, TrackId)> = None;
        let mut dropped = 0;
        for frame in 0..40 {
            let t = f64::from(frame);
            let a = bx(100.0 + 15.0 * t, 200.0, 120.0, 50.0);
            let b = bx(700.0 - 15.0 * t, 200.0 + dy_px, 120.0, 50.0);
            let missing = frame == 25 || frame == 26;
            // Present the detections in alternating order: order must not matter.
            let boxes: Vec<BoxPx> = match (missing, frame % 2) {
                (true, _) => vec![],
                (false, 0) => vec![a, b],
                (false, _) => vec![b, a],
            };
            let f = tracker.update_boxes(&boxes);
            if missing {
                dropped += 1;
                assert_eq!(f.coasting_tracks, 2);
                continue;
            }
            let (ia, ib) = if frame % 2 == 0 { (0, 1) } else { (1, 0) };
            let id_a = f.per_instance[ia].expect("a").track_id;
            let id_b = f.per_instance[ib].expect("b").track_id;
            assert_ne!(id_a, id_b);
            match first {
                None => first = Some((id_a, id_b)),
                Some(ids) => assert_eq!((id_a, id_b), ids, "frame {frame}, dy {dy_px}"),
            }
            // Re-confirmed min_hits frames after the gap, candidates one frame later.
            if frame >= 27 + 3 {
                assert!(
                    f.per_instance[ia].expect("a").is_candidate(),
                    "frame {frame}"
                );
            }
        }
        assert_eq!(dropped, 2);
        assert_eq!(tracker.tracks().count(), 2);
    }

    #[test]
    fn identities_survive_a_crossing_and_a_two_frame_dropout() {
        crossing_with_dropout(25.0);
    }

    #[test]
    fn identities_survive_a_head_on_crossing_and_a_two_frame_dropout() {
        // The boxes coincide exactly at frame 20; the velocities carry the identities through.
        crossing_with_dropout(0.0);
    }

    #[test]
    fn a_track_dies_after_max_age() {
        let mut tracker = SortTracker::default();
        let b = bx(10.0, 10.0, 30.0, 30.0);
        let id = tracker.update_boxes(&[b]).per_instance[0]
            .expect("t")
            .track_id;
        for _ in 0..4 {
            tracker.update_boxes(&[]);
        }
        assert_eq!(tracker.tracks().count(), 0);
        let again = tracker.update_boxes(&[b]).per_instance[0].expect("t");
        assert_ne!(again.track_id, id);
        assert!(again.new_track);
    }

    #[test]
    fn unusable_boxes_are_counted_not_tracked() {
        let mut tracker = SortTracker::default();
        let inverted = BoxPx {
            x1: 10.0,
            y1: 10.0,
            x2: 5.0,
            y2: 20.0,
        };
        let nan = BoxPx {
            x1: f64::NAN,
            ..inverted
        };
        let f = tracker.update_boxes(&[inverted, bx(0.0, 0.0, 4.0, 4.0), nan]);
        assert_eq!(f.unusable_boxes, 2);
        assert!(f.per_instance[0].is_none() && f.per_instance[2].is_none());
        assert!(f.per_instance[1].is_some());
    }

    #[test]
    fn instances_are_tracked_by_their_mask_bbox() {
        let mut tracker = SortTracker::default();
        let one_pixel = Instance::from_pixels(0.5, vec![1005], 100).expect("mask");
        let f = tracker.update(std::slice::from_ref(&one_pixel));
        let g = tracker.update(&[one_pixel]);
        assert_eq!(
            f.per_instance[0].expect("t").track_id,
            g.per_instance[0].expect("t").track_id
        );
    }
}
