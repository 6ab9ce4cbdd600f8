//! Matching colour, depth and pose messages by stamp into frames.
//!
//! Colour and depth of one capture carry the same stamp (the ZED wrapper stamps the registered
//! depth with its image's stamp); a small tolerance allows for other drivers. The pose may run
//! at its own rate: a frame takes the pose nearest to its stamp, within `max_pose_gap_ns`, once
//! a pose at or after the stamp has arrived (or the gap has passed) so a later, nearer pose is
//! not missed. Each stream's stamps must increase; a message older than its stream's newest is
//! refused and counted. Everything that cannot be matched is dropped and counted by reason.
//! Queues are bounded: memory stays flat whatever arrives.

use std::collections::VecDeque;

/// Tolerances and bounds of the matching.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SyncConfig {
    /// Colour and depth stamps may differ by at most this.
    pub max_depth_gap_ns: i64,
    /// The pose used for a frame is at most this far from the frame's stamp.
    pub max_pose_gap_ns: i64,
    /// At most this many messages waiting per stream.
    pub queue: usize,
}

impl Default for SyncConfig {
    fn default() -> Self {
        Self {
            max_depth_gap_ns: 5_000_000,
            max_pose_gap_ns: 50_000_000,
            queue: 8,
        }
    }
}

/// Counts of what did not become a frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct SyncStats {
    pub frames: u64,
    /// Colour images that found no depth image within the tolerance.
    pub dropped_no_depth: u64,
    /// Depth images that no colour image used.
    pub dropped_unused_depth: u64,
    /// Colour + depth pairs without a pose within the tolerance.
    pub dropped_no_pose: u64,
    /// Messages older than their stream's newest (out of order), refused.
    pub out_of_order: u64,
    /// Messages pushed out of a full queue.
    pub overflow: u64,
}

/// Which stream a message belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    Colour,
    Depth,
    Pose,
}

/// Matches three stamped streams of `C`, `D` and `P` into frames `(stamp, C, D, P)`.
#[derive(Debug)]
pub struct Synchroniser<C, D, P> {
    config: SyncConfig,
    colour: VecDeque<(i64, C)>,
    depth: VecDeque<(i64, D)>,
    pose: VecDeque<(i64, P)>,
    newest: [Option<i64>; 3],
    stats: SyncStats,
}

impl<C, D, P: Clone> Synchroniser<C, D, P> {
    pub fn new(config: SyncConfig) -> Self {
        Self {
            config: SyncConfig {
                queue: config.queue.max(1),
                ..config
            },
            colour: VecDeque::new(),
            depth: VecDeque::new(),
            pose: VecDeque::new(),
            newest: [None; 3],
            stats: SyncStats::default(),
        }
    }

    pub fn stats(&self) -> SyncStats {
        self.stats
    }

    /// Refuses a stamp older than the stream's newest; `true` = accepted.
    fn accept(&mut self, stream: Stream, stamp_ns: i64) -> bool {
        let newest = &mut self.newest[stream as usize];
        if newest.is_some_and(|n| stamp_ns <= n) {
            self.stats.out_of_order += 1;
            return false;
        }
        *newest = Some(stamp_ns);
        true
    }

    /// Adds a message; `false` when it was refused as out of order.
    pub fn push_colour(&mut self, stamp_ns: i64, c: C) -> bool {
        self.accept(Stream::Colour, stamp_ns)
            && push_bounded(
                &mut self.colour,
                self.config.queue,
                &mut self.stats,
                (stamp_ns, c),
            )
    }

    pub fn push_depth(&mut self, stamp_ns: i64, d: D) -> bool {
        self.accept(Stream::Depth, stamp_ns)
            && push_bounded(
                &mut self.depth,
                self.config.queue,
                &mut self.stats,
                (stamp_ns, d),
            )
    }

    pub fn push_pose(&mut self, stamp_ns: i64, p: P) -> bool {
        self.accept(Stream::Pose, stamp_ns)
            && push_bounded(
                &mut self.pose,
                self.config.queue,
                &mut self.stats,
                (stamp_ns, p),
            )
    }

    /// The next complete frame, oldest first, if one can be decided now.
    pub fn pop(&mut self) -> Option<(i64, C, D, P)> {
        loop {
            let &(t, _) = self.colour.front()?;
            // Depth images too old for this colour image are of no use to any later one.
            while self
                .depth
                .front()
                .is_some_and(|(d, _)| *d < t - self.config.max_depth_gap_ns)
            {
                self.depth.pop_front();
                self.stats.dropped_unused_depth += 1;
            }
            let depth_ok = self
                .depth
                .front()
                .is_some_and(|(d, _)| (*d - t).abs() <= self.config.max_depth_gap_ns);
            if !depth_ok {
                // A depth image after the window, or depth gone past: this image has none.
                let passed = self.newest[Stream::Depth as usize]
                    .is_some_and(|n| n > t + self.config.max_depth_gap_ns);
                if passed {
                    self.colour.pop_front();
                    self.stats.dropped_no_depth += 1;
                    continue;
                }
                return None;
            }
            // The pose: wait until one at or after t arrived, or the gap has passed.
            let newest_pose = self.newest[Stream::Pose as usize];
            if newest_pose.is_none_or(|n| n < t) {
                return None;
            }
            let best = self
                .pose
                .iter()
                .enumerate()
                .map(|(i, (p, _))| (i, (*p - t).abs()))
                .filter(|(_, gap)| *gap <= self.config.max_pose_gap_ns)
                .min_by_key(|(_, gap)| *gap);
            let (_, c) = self.colour.pop_front().expect("front exists");
            let Some((i, _)) = best else {
                self.depth.pop_front();
                self.stats.dropped_no_pose += 1;
                continue;
            };
            let (_, d) = self.depth.pop_front().expect("checked");
            // Poses before the chosen one serve no later frame.
            let p = self.pose[i].1.clone();
            self.pose.drain(..i);
            self.stats.frames += 1;
            return Some((t, c, d, p));
        }
    }
}

/// Appends to a queue of at most `cap`, pushing the oldest out (counted); always `true`.
fn push_bounded<T>(queue: &mut VecDeque<T>, cap: usize, stats: &mut SyncStats, item: T) -> bool {
    if queue.len() == cap {
        queue.pop_front();
        stats.overflow += 1;
    }
    queue.push_back(item);
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn sync() -> Synchroniser<i64, i64, i64> {
        Synchroniser::new(SyncConfig::default())
    }

    #[test]
    fn matching_stamps_make_frames_with_the_nearest_pose() {
        // Room for every message pushed before the first pop.
        let mut s = Synchroniser::new(SyncConfig {
            queue: 32,
            ..SyncConfig::default()
        });
        for k in 0..5 {
            let t = k * 66 * MS;
            s.push_colour(t, k);
            s.push_depth(t, 10 + k);
        }
        // Poses at 30 Hz, 4 ms off the images.
        for k in 0..12 {
            s.push_pose(k * 33 * MS + 4 * MS, 100 + k);
        }
        let frames: Vec<_> = std::iter::from_fn(|| s.pop()).collect();
        assert_eq!(frames.len(), 5);
        for (k, (t, c, d, p)) in frames.iter().enumerate() {
            assert_eq!(*t, k as i64 * 66 * MS);
            assert_eq!((*c, *d), (k as i64, 10 + k as i64));
            assert_eq!(*p, 100 + 2 * k as i64, "frame {k}");
        }
        assert_eq!(s.stats().frames, 5);
        assert_eq!(s.stats().dropped_no_depth, 0);
    }

    #[test]
    fn a_frame_waits_for_a_later_pose_before_choosing() {
        let mut s = sync();
        s.push_pose(0, 1);
        s.push_colour(10 * MS, 0);
        s.push_depth(10 * MS, 0);
        // Only an earlier pose so far: a nearer one may still come.
        assert!(s.pop().is_none());
        s.push_pose(12 * MS, 2);
        assert_eq!(s.pop().unwrap().3, 2);
    }

    #[test]
    fn unmatched_messages_are_dropped_and_counted() {
        let mut s = sync();
        // Colour at 0 has no depth (depth starts at 100 ms); depth at 100 ms has its colour.
        s.push_colour(0, 0);
        s.push_colour(100 * MS, 1);
        s.push_depth(100 * MS, 1);
        s.push_pose(100 * MS, 1);
        assert_eq!(s.pop().map(|f| f.1), Some(1));
        assert_eq!(s.stats().dropped_no_depth, 1);
        // A pair with no pose within 50 ms: the next pose is 200 ms later.
        s.push_colour(200 * MS, 2);
        s.push_depth(200 * MS, 2);
        s.push_pose(400 * MS, 3);
        assert!(s.pop().is_none());
        assert_eq!(s.stats().dropped_no_pose, 1);
        // Depth that no colour image used.
        s.push_depth(300 * MS, 9);
        s.push_colour(400 * MS, 4);
        s.push_depth(400 * MS, 4);
        assert_eq!(s.pop().map(|f| f.1), Some(4));
        assert_eq!(s.stats().dropped_unused_depth, 1);
    }

    #[test]
    fn out_of_order_stamps_are_refused_and_queues_stay_bounded() {
        let mut s = sync();
        assert!(s.push_colour(50 * MS, 0));
        assert!(!s.push_colour(40 * MS, 1));
        assert!(!s.push_colour(50 * MS, 2));
        assert_eq!(s.stats().out_of_order, 2);
        for k in 1..100 {
            s.push_colour(50 * MS + k, k);
        }
        assert_eq!(s.colour.len(), SyncConfig::default().queue);
        assert_eq!(s.stats().overflow, 100 - SyncConfig::default().queue as u64);
    }
}
