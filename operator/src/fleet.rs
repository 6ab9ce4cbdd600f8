//! Fleet state: what the operator knows of every machine, built only from what arrives.
//!
//! [`Fleet::apply`] takes one sample (key + payload) and the operator's monotonic clock, and
//! updates the machine it belongs to. It refuses, and counts, what it cannot trust: payloads that
//! do not decode, messages older than the newest one of the same sender (by sequence number),
//! messages of an edge session that has been superseded. When a machine restarts (a new session
//! epoch), its candidates are dropped: they belonged to the old session and can no longer be
//! approved.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, Detections, EdgeEvent, EdgeStatus, GripCandidates, LogCloud,
};
use loggrip_common::protocol::keys::{self, Channel, MachineKeys};
use loggrip_common::protocol::{
    self, Envelope, Header, ProtocolError, SessionEpoch, TrackId, WireMessage,
};

/// How many recent events each machine keeps.
pub const EVENTS_KEPT: usize = 256;

/// How many recent detections each machine keeps, so that a camera frame (sent a few times a
/// second, later than its detections) can be shown with the masks of its own frame.
pub const DETECTIONS_KEPT: usize = 32;

/// A machine is reported stale when its last heartbeat is older than this.
pub const STALE_AFTER: Duration = Duration::from_secs(3);

/// What the operator knows of one machine.
#[derive(Clone, Debug, Default)]
pub struct MachineState {
    /// The liveliness token is present.
    pub online: bool,
    /// The edge session the latest message came from.
    pub epoch: Option<SessionEpoch>,
    /// Newest sequence number seen per channel in `epoch`.
    last_seq: BTreeMap<&'static str, u64>,
    pub status: Option<(EdgeStatus, Instant)>,
    pub detections: Option<(Envelope<Detections>, Instant)>,
    /// The latest detections, most recent last; at most [`DETECTIONS_KEPT`].
    pub recent_detections: std::collections::VecDeque<Envelope<Detections>>,
    pub candidates: Option<(Envelope<GripCandidates>, Instant)>,
    /// The latest downsampled camera frame (absent until the edge publishes one).
    pub camera: Option<(Envelope<CameraFrame>, Instant)>,
    /// The latest log point cloud (absent until the edge publishes one).
    pub cloud: Option<(Envelope<LogCloud>, Instant)>,
    /// Most recent last; at most [`EVENTS_KEPT`].
    pub events: std::collections::VecDeque<(EdgeEvent, Instant)>,
    /// Epoch changes seen (edge restarts).
    pub restarts: u64,
    /// The controlling operator's choices as the edge last announced them
    /// (`EdgeEvent::ChoicesChanged`).
    pub choices: Choices,
}

/// The log the edge proposes first and the logs it no longer proposes.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Choices {
    pub selected_track: Option<TrackId>,
    pub rejected_tracks: Vec<TrackId>,
}

impl MachineState {
    /// The detections of frame `frame_id`, if still kept.
    pub fn detections_of(&self, frame_id: u64) -> Option<&Envelope<Detections>> {
        self.recent_detections
            .iter()
            .rev()
            .find(|d| d.body.frame_id == frame_id)
    }

    /// Whether the heartbeat is older than [`STALE_AFTER`] (or never came).
    pub fn is_stale(&self, now: Instant) -> bool {
        self.status
            .as_ref()
            .is_none_or(|(_, at)| now.saturating_duration_since(*at) > STALE_AFTER)
    }
}

/// What [`Fleet::apply`] did with a sample.
#[derive(Clone, Debug, PartialEq)]
pub enum Applied {
    Status,
    Detections,
    Candidates,
    Event(EdgeEvent),
    Camera,
    Cloud,
    Liveliness {
        online: bool,
    },
    /// A channel the fleet state does not track (commands, heartbeats of operators).
    Ignored,
}

/// Why a sample was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Refused {
    #[error("{key}: not a loggrip key")]
    ForeignKey { key: String },
    #[error("{key}: {error}")]
    Undecodable { key: String, error: ProtocolError },
    #[error("{key}: envelope names {site}/{machine}, the key another machine")]
    Misrouted {
        key: String,
        site: String,
        machine: String,
    },
    #[error("{key}: sequence {seq} is not newer than {newest} (duplicate or reordered)")]
    Stale { key: String, seq: u64, newest: u64 },
}

/// Counters of refused samples, by reason.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct RefusedCounts {
    pub foreign_key: u64,
    pub undecodable: u64,
    pub misrouted: u64,
    pub stale: u64,
}

/// Every machine the operator has heard of, by site and machine id.
#[derive(Debug, Default)]
pub struct Fleet {
    machines: BTreeMap<(String, String), MachineState>,
    pub refused: RefusedCounts,
}

impl Fleet {
    pub fn new() -> Self {
        Self::default()
    }

    /// Machines, sorted by site then machine id.
    pub fn machines(&self) -> impl Iterator<Item = (MachineKeys, &MachineState)> {
        self.machines.iter().filter_map(|((s, m), state)| {
            Some((MachineKeys::new(s.parse().ok()?, m.parse().ok()?), state))
        })
    }

    pub fn machine(&self, keys: &MachineKeys) -> Option<&MachineState> {
        self.machines
            .get(&(keys.site.to_string(), keys.machine.to_string()))
    }

    /// Applies one liveliness change.
    pub fn apply_liveliness(&mut self, key: &str, online: bool) -> Result<Applied, Refused> {
        let (machine, _) = keys::parse(key).ok_or_else(|| {
            self.refused.foreign_key += 1;
            Refused::ForeignKey { key: key.into() }
        })?;
        self.entry(&machine).online = online;
        Ok(Applied::Liveliness { online })
    }

    /// Applies one sample.
    pub fn apply(&mut self, key: &str, payload: &[u8], now: Instant) -> Result<Applied, Refused> {
        let Some((machine, channel)) = keys::parse(key) else {
            self.refused.foreign_key += 1;
            return Err(Refused::ForeignKey { key: key.into() });
        };
        match channel {
            Channel::Status => {
                let env = self.decode::<EdgeStatus>(key, &machine, channel, payload)?;
                self.entry(&machine).status = Some((env.body, now));
                Ok(Applied::Status)
            }
            Channel::Detections => {
                let env = self.decode::<Detections>(key, &machine, channel, payload)?;
                let state = self.entry(&machine);
                if state.recent_detections.len() == DETECTIONS_KEPT {
                    state.recent_detections.pop_front();
                }
                state.recent_detections.push_back(env.clone());
                state.detections = Some((env, now));
                Ok(Applied::Detections)
            }
            Channel::Candidates => {
                let env = self.decode::<GripCandidates>(key, &machine, channel, payload)?;
                self.entry(&machine).candidates = Some((env, now));
                Ok(Applied::Candidates)
            }
            Channel::Events => {
                let env = self.decode::<EdgeEvent>(key, &machine, channel, payload)?;
                let state = self.entry(&machine);
                if state.events.len() == EVENTS_KEPT {
                    state.events.pop_front();
                }
                state.events.push_back((env.body.clone(), now));
                if let EdgeEvent::ChoicesChanged {
                    selected_track,
                    rejected_tracks,
                } = &env.body
                {
                    state.choices = Choices {
                        selected_track: *selected_track,
                        rejected_tracks: rejected_tracks.clone(),
                    };
                }
                Ok(Applied::Event(env.body))
            }
            Channel::CameraJpeg => {
                let env = self.decode::<CameraFrame>(key, &machine, channel, payload)?;
                self.entry(&machine).camera = Some((env, now));
                Ok(Applied::Camera)
            }
            Channel::Cloud => {
                let env = self.decode::<LogCloud>(key, &machine, channel, payload)?;
                self.entry(&machine).cloud = Some((env, now));
                Ok(Applied::Cloud)
            }
            Channel::Command | Channel::Alive | Channel::OperatorHeartbeat => Ok(Applied::Ignored),
        }
    }

    fn entry(&mut self, machine: &MachineKeys) -> &mut MachineState {
        self.machines
            .entry((machine.site.to_string(), machine.machine.to_string()))
            .or_default()
    }

    /// Decodes, checks routing and order, and follows epoch changes.
    fn decode<M: WireMessage>(
        &mut self,
        key: &str,
        machine: &MachineKeys,
        channel: Channel,
        payload: &[u8],
    ) -> Result<Envelope<M>, Refused> {
        let env = protocol::decode::<M>(payload).map_err(|error| {
            self.refused.undecodable += 1;
            Refused::Undecodable {
                key: key.into(),
                error,
            }
        })?;
        let Header {
            site, machine: m, ..
        } = &env.header;
        if *site != machine.site || *m != machine.machine {
            self.refused.misrouted += 1;
            return Err(Refused::Misrouted {
                key: key.into(),
                site: site.to_string(),
                machine: m.to_string(),
            });
        }
        let (epoch, seq) = (env.header.epoch, env.header.seq);
        let state = self.entry(machine);
        if state.epoch != Some(epoch) {
            if state.epoch.is_some() {
                state.restarts += 1;
            }
            // A new edge session: everything of the old one is void.
            state.epoch = Some(epoch);
            state.last_seq.clear();
            state.candidates = None;
            state.choices = Choices::default();
            state.camera = None;
            state.cloud = None;
            state.recent_detections.clear();
        }
        let newest = state.last_seq.get(channel.suffix()).copied().unwrap_or(0);
        if seq <= newest {
            self.refused.stale += 1;
            return Err(Refused::Stale {
                key: key.into(),
                seq,
                newest,
            });
        }
        state.last_seq.insert(channel.suffix(), seq);
        Ok(env)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use loggrip_common::protocol::edge_to_operator::{Health, Mode};
    use loggrip_common::protocol::{MachineId, Sender, SiteId};

    fn sender(epoch: u64) -> Sender {
        Sender::new(
            SiteId::new("s").unwrap(),
            MachineId::new("m").unwrap(),
            SessionEpoch(epoch),
        )
    }

    fn status() -> EdgeStatus {
        EdgeStatus {
            mode: Mode::Manual,
            health: Health::Ok,
            issues: vec![],
            frame_rate_hz: 15.0,
            stage_latency: vec![],
            controller: None,
            frames_total: 1,
            uptime_s: 1.0,
            source: "test".into(),
        }
    }

    fn candidates() -> GripCandidates {
        GripCandidates {
            frame_id: 1,
            capture_time_ns: 0,
            candidates: vec![],
            proposed: None,
        }
    }

    #[test]
    fn keeps_the_latest_and_refuses_replays() {
        let mut fleet = Fleet::new();
        let mut s = sender(1);
        let now = Instant::now();
        let first = s.encode(status(), 0).unwrap();
        let second = s.encode(status(), 0).unwrap();
        assert_eq!(
            fleet.apply("loggrip/s/m/status", &second, now),
            Ok(Applied::Status)
        );
        // The older one arrives late: refused, counted.
        assert!(matches!(
            fleet.apply("loggrip/s/m/status", &first, now),
            Err(Refused::Stale {
                seq: 1,
                newest: 2,
                ..
            })
        ));
        assert!(matches!(
            fleet.apply("loggrip/s/m/status", &second, now),
            Err(Refused::Stale { .. })
        ));
        assert_eq!(fleet.refused.stale, 2);
        let keys = MachineKeys::new("s".parse().unwrap(), "m".parse().unwrap());
        assert!(!fleet.machine(&keys).unwrap().is_stale(now));
        assert!(
            fleet
                .machine(&keys)
                .unwrap()
                .is_stale(now + Duration::from_secs(4))
        );
    }

    #[test]
    fn a_restart_voids_the_old_sessions_candidates() {
        let mut fleet = Fleet::new();
        let now = Instant::now();
        let mut old = sender(1);
        for _ in 0..5 {
            let _ = old.seal((), 0);
        }
        fleet
            .apply(
                "loggrip/s/m/candidates",
                &old.encode(candidates(), 0).unwrap(),
                now,
            )
            .unwrap();
        let keys = MachineKeys::new("s".parse().unwrap(), "m".parse().unwrap());
        assert!(fleet.machine(&keys).unwrap().candidates.is_some());
        // The edge restarted: its sequence numbers start again at 1, and that is not a replay.
        let mut new = sender(2);
        assert_eq!(
            fleet.apply("loggrip/s/m/status", &new.encode(status(), 0).unwrap(), now),
            Ok(Applied::Status)
        );
        let state = fleet.machine(&keys).unwrap();
        assert!(state.candidates.is_none());
        assert_eq!(state.restarts, 1);
        assert_eq!(state.epoch, Some(SessionEpoch(2)));
    }

    #[test]
    fn garbage_misrouted_and_foreign_samples_are_counted() {
        let mut fleet = Fleet::new();
        let now = Instant::now();
        assert!(fleet.apply("loggrip/s/m/status", b"junk", now).is_err());
        let bytes = sender(1).encode(status(), 0).unwrap();
        assert!(matches!(
            fleet.apply("loggrip/s/other/status", &bytes, now),
            Err(Refused::Misrouted { .. })
        ));
        assert!(fleet.apply("elsewhere/s/m/status", &bytes, now).is_err());
        assert_eq!(
            fleet.refused,
            RefusedCounts {
                foreign_key: 1,
                undecodable: 1,
                misrouted: 1,
                stale: 0
            }
        );
        assert_eq!(
            fleet.machines().count(),
            0,
            "nothing was learnt from bad samples"
        );
    }
}
