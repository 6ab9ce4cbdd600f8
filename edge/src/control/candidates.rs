//! The live candidate table: what the edge proposed, when (its monotonic clock), and whether a
//! later estimate of the same log(s) superseded it.
//!
//! Rules (docs/safety.md, "Candidates"):
//! - A candidate's deadline is its latest publication plus its `ttl_ms` (clamped to
//!   [`AuthorityConfig::max_ttl_ms`]); the sender's clock is never consulted.
//! - Its grip point and axis are fixed when it is first published. A later message that holds
//!   candidates for exactly the same set of tracks, none of them within tolerance (distance and
//!   axis angle) of it, supersedes it, `by` the nearest of them. A republication of the same id
//!   within tolerance refreshes the deadline; one beyond tolerance counts as a re-estimate.
//! - An approved candidate is used up, and so is every candidate that shares a log with a grip
//!   when that grip ends: both answer `Superseded { by: None }` afterwards.
//! - Superseded and used candidates never come back.

use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use loggrip_common::protocol::edge_to_operator::{GripCandidate, GripCandidates};
use loggrip_common::protocol::{CandidateId, TrackId};

use super::config::AuthorityConfig;

/// Where a candidate stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CandidateStatus {
    Live,
    Superseded {
        by: Option<CandidateId>,
    },
    /// Approved once, or its log was gripped: never approvable again.
    Used,
}

/// One candidate as the edge proposed it.
#[derive(Clone, Debug, PartialEq)]
pub struct CandidateRecord {
    /// As first published: the grip an approval refers to.
    pub candidate: GripCandidate,
    /// Sorted, deduplicated `candidate.track_ids`.
    pub tracks: Vec<TrackId>,
    pub first_published: Instant,
    pub last_published: Instant,
    pub ttl: Duration,
    pub status: CandidateStatus,
}

/// Why a candidate cannot be approved now.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Unusable {
    Unknown,
    Superseded { by: Option<CandidateId> },
    Expired { age_ms: u64, ttl_ms: u32 },
}

/// Every candidate the edge published in this session that is still worth remembering.
#[derive(Clone, Debug, Default)]
pub struct CandidateTable {
    records: HashMap<CandidateId, CandidateRecord>,
    /// Tracks of the latest candidates message.
    latest_tracks: HashSet<TrackId>,
}

fn sorted_tracks(c: &GripCandidate) -> Vec<TrackId> {
    let mut t = c.track_ids.clone();
    t.sort_unstable();
    t.dedup();
    t
}

/// Distance between grip points (m) and angle between axes as lines (rad).
fn deviation(a: &GripCandidate, b: &GripCandidate) -> (f64, f64) {
    let d = a
        .grip_surface_world_m
        .iter()
        .zip(&b.grip_surface_world_m)
        .map(|(x, y)| (x - y) * (x - y))
        .sum::<f64>()
        .sqrt();
    let dot: f64 = a
        .axis_world
        .iter()
        .zip(&b.axis_world)
        .map(|(x, y)| x * y)
        .sum();
    let norm = |v: &[f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let denom = norm(&a.axis_world) * norm(&b.axis_world);
    let angle = if denom > 0.0 {
        (dot.abs() / denom).clamp(0.0, 1.0).acos()
    } else {
        std::f64::consts::FRAC_PI_2
    };
    (d, angle)
}

impl CandidateTable {
    /// Takes in one published candidates message at `now` (the moment it was sent).
    pub fn update(&mut self, msg: &GripCandidates, now: Instant, cfg: &AuthorityConfig) {
        let within = |a: &GripCandidate, b: &GripCandidate| {
            let (d, angle) = deviation(a, b);
            d <= cfg.supersede_distance_m && angle <= cfg.supersede_angle_rad
        };
        let mut groups: HashMap<Vec<TrackId>, Vec<&GripCandidate>> = HashMap::new();
        for c in &msg.candidates {
            groups.entry(sorted_tracks(c)).or_default().push(c);
        }
        for (id, rec) in &mut self.records {
            if rec.status != CandidateStatus::Live {
                continue;
            }
            let Some(group) = groups.get(&rec.tracks) else {
                continue;
            };
            if let Some(same) = group.iter().find(|c| c.id == *id)
                && within(&rec.candidate, same)
            {
                rec.last_published = now;
                rec.ttl = ttl_of(same, cfg);
                continue;
            }
            if group.iter().any(|c| within(&rec.candidate, c)) {
                continue;
            }
            let by = group
                .iter()
                .filter(|c| c.id != *id)
                .min_by(|a, b| {
                    deviation(&rec.candidate, a)
                        .0
                        .total_cmp(&deviation(&rec.candidate, b).0)
                })
                .map(|c| c.id);
            rec.status = CandidateStatus::Superseded { by };
        }
        for c in &msg.candidates {
            self.records.entry(c.id).or_insert_with(|| CandidateRecord {
                candidate: c.clone(),
                tracks: sorted_tracks(c),
                first_published: now,
                last_published: now,
                ttl: ttl_of(c, cfg),
                status: CandidateStatus::Live,
            });
        }
        self.latest_tracks = msg
            .candidates
            .iter()
            .flat_map(|c| c.track_ids.iter().copied())
            .collect();
        self.prune(now, cfg);
    }

    /// Forgets candidates expired for longer than the retention, then the oldest beyond the cap.
    pub fn prune(&mut self, now: Instant, cfg: &AuthorityConfig) {
        self.records.retain(|_, r| {
            now.saturating_duration_since(r.last_published) <= r.ttl + cfg.candidate_retention
        });
        if self.records.len() > cfg.max_candidates {
            let mut by_age: Vec<(Instant, CandidateId)> = self
                .records
                .iter()
                .map(|(id, r)| (r.first_published, *id))
                .collect();
            by_age.sort_unstable();
            let excess = self.records.len() - cfg.max_candidates;
            for (_, id) in by_age.into_iter().take(excess) {
                self.records.remove(&id);
            }
        }
    }

    pub fn get(&self, id: CandidateId) -> Option<&CandidateRecord> {
        self.records.get(&id)
    }

    /// The candidate if it may be approved at `now`; otherwise why not.
    pub fn usable(&self, id: CandidateId, now: Instant) -> Result<&CandidateRecord, Unusable> {
        let rec = self.records.get(&id).ok_or(Unusable::Unknown)?;
        match rec.status {
            CandidateStatus::Live => {}
            CandidateStatus::Superseded { by } => return Err(Unusable::Superseded { by }),
            CandidateStatus::Used => return Err(Unusable::Superseded { by: None }),
        }
        let age = now.saturating_duration_since(rec.last_published);
        if age > rec.ttl {
            return Err(Unusable::Expired {
                age_ms: u64::try_from(age.as_millis()).unwrap_or(u64::MAX),
                ttl_ms: u32::try_from(rec.ttl.as_millis()).unwrap_or(u32::MAX),
            });
        }
        Ok(rec)
    }

    /// Marks one candidate used (it was approved).
    pub fn mark_used(&mut self, id: CandidateId) {
        if let Some(r) = self.records.get_mut(&id) {
            r.status = CandidateStatus::Used;
        }
    }

    /// Marks every candidate that grips any of `tracks` used (a grip on them ended).
    pub fn mark_tracks_used(&mut self, tracks: &[TrackId]) {
        for r in self.records.values_mut() {
            if r.tracks.iter().any(|t| tracks.contains(t)) {
                r.status = CandidateStatus::Used;
            }
        }
    }

    /// Whether `track` was among the logs of the latest candidates message.
    pub fn has_track(&self, track: TrackId) -> bool {
        self.latest_tracks.contains(&track)
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }
}

fn ttl_of(c: &GripCandidate, cfg: &AuthorityConfig) -> Duration {
    Duration::from_millis(u64::from(c.ttl_ms.min(cfg.max_ttl_ms)))
}
