//! Key expressions: `loggrip/<site>/<machine>/<channel>`, one channel per message kind.
//!
//! Every key the system uses is built here, and only here. [`Channel::qos`] says how each
//! channel is published (as plain data: the binaries map it onto Zenoh's types), so
//! docs/protocol.md, the edge and the operator cannot disagree.

use super::types::{MachineId, SiteId};

/// First chunk of every loggrip key.
pub const ROOT: &str = "loggrip";

/// One stream of messages of one machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Channel {
    /// `EdgeStatus` heartbeat, published at 1 Hz.
    Status,
    /// `Detections`, one per processed frame.
    Detections,
    /// `GripCandidates`, one per processed frame.
    Candidates,
    /// `EdgeEvent`s, as they happen.
    Events,
    /// The edge's queryable: a query carries a `Command`, the reply a `CommandReply`.
    Command,
    /// The edge's liveliness token: present while the edge runs.
    Alive,
    /// `OperatorHeartbeat`s from the controlling operator to the edge (its watchdog).
    OperatorHeartbeat,
    /// Downsampled JPEG camera frames (raw JPEG bytes, not an envelope).
    CameraJpeg,
    /// Quantised point cloud of the logs.
    Cloud,
}

impl Channel {
    pub const ALL: [Self; 9] = [
        Self::Status,
        Self::Detections,
        Self::Candidates,
        Self::Events,
        Self::Command,
        Self::Alive,
        Self::OperatorHeartbeat,
        Self::CameraJpeg,
        Self::Cloud,
    ];

    /// The last chunk(s) of the channel's key.
    pub fn suffix(self) -> &'static str {
        match self {
            Self::Status => "status",
            Self::Detections => "detections",
            Self::Candidates => "candidates",
            Self::Events => "events",
            Self::Command => "command",
            Self::Alive => "alive",
            Self::OperatorHeartbeat => "operator/heartbeat",
            Self::CameraJpeg => "camera/jpeg",
            Self::Cloud => "cloud",
        }
    }

    /// How messages on this channel are sent.
    pub fn qos(self) -> Qos {
        use Congestion::{Block, Drop};
        use Priority::{Background, Data, DataLow, InteractiveHigh, InteractiveLow, RealTime};
        let (priority, congestion, express) = match self {
            // Commands and their replies must get through, first, and now.
            Self::Command => (RealTime, Block, true),
            // The watchdog's input: late is as bad as lost, so never queue behind others.
            Self::OperatorHeartbeat => (RealTime, Drop, true),
            // Events are the audit trail: never dropped.
            Self::Events => (InteractiveHigh, Block, true),
            // A candidate is only worth anything while it is fresh.
            Self::Candidates => (InteractiveHigh, Drop, true),
            Self::Status => (InteractiveLow, Drop, false),
            // The next frame supersedes a dropped one.
            Self::Detections => (Data, Drop, false),
            Self::CameraJpeg | Self::Cloud => (DataLow, Drop, false),
            Self::Alive => (Background, Drop, false),
        };
        Qos {
            priority,
            congestion,
            express,
        }
    }
}

/// Zenoh priority classes, highest first (the names of `zenoh::qos::Priority`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Priority {
    RealTime,
    InteractiveHigh,
    InteractiveLow,
    DataHigh,
    Data,
    DataLow,
    Background,
}

/// What a publisher does when the link is congested.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Congestion {
    /// Drop the message: the next one supersedes it.
    Drop,
    /// Wait for room: the message must arrive.
    Block,
}

/// How a channel is published.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Qos {
    pub priority: Priority,
    pub congestion: Congestion,
    /// Sent at once, not batched with others.
    pub express: bool,
}

/// The keys of one machine.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MachineKeys {
    pub site: SiteId,
    pub machine: MachineId,
}

impl MachineKeys {
    pub fn new(site: SiteId, machine: MachineId) -> Self {
        Self { site, machine }
    }

    /// `loggrip/<site>/<machine>/<channel>`.
    pub fn key(&self, channel: Channel) -> String {
        format!("{ROOT}/{}/{}/{}", self.site, self.machine, channel.suffix())
    }

    /// `loggrip/<site>/<machine>/**`: everything of this machine.
    pub fn all(&self) -> String {
        format!("{ROOT}/{}/{}/**", self.site, self.machine)
    }
}

/// `channel` of every machine: `loggrip/<site or *>/*/<channel>`.
pub fn fleet(site: Option<&SiteId>, channel: Channel) -> String {
    let site = site.map_or("*", SiteId::as_str);
    format!("{ROOT}/{site}/*/{}", channel.suffix())
}

/// Splits a concrete key back into machine and channel; `None` for a key that is not ours.
pub fn parse(key: &str) -> Option<(MachineKeys, Channel)> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let mut parts = rest.splitn(3, '/');
    let site = SiteId::new(parts.next()?).ok()?;
    let machine = MachineId::new(parts.next()?).ok()?;
    let suffix = parts.next()?;
    let channel = Channel::ALL.into_iter().find(|c| c.suffix() == suffix)?;
    Some((MachineKeys::new(site, machine), channel))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> MachineKeys {
        MachineKeys::new(
            SiteId::new("landing-7").unwrap(),
            MachineId::new("fwd_02").unwrap(),
        )
    }

    #[test]
    fn every_channel_round_trips_through_parse() {
        for channel in Channel::ALL {
            let key = keys().key(channel);
            assert_eq!(parse(&key), Some((keys(), channel)), "{key}");
        }
        assert_eq!(
            keys().key(Channel::CameraJpeg),
            "loggrip/landing-7/fwd_02/camera/jpeg"
        );
    }

    #[test]
    fn foreign_and_malformed_keys_are_not_ours() {
        for key in [
            "",
            "loggrip",
            "loggrip/a/b",
            "loggrip/a/b/unknown",
            "other/a/b/status",
            "loggrip/a b/c/status",
            "loggrip/*/c/status",
            "loggripx/a/b/status",
        ] {
            assert_eq!(parse(key), None, "{key}");
        }
    }

    #[test]
    fn fleet_keys_use_wildcards() {
        assert_eq!(fleet(None, Channel::Status), "loggrip/*/*/status");
        let site = SiteId::new("s1").unwrap();
        assert_eq!(fleet(Some(&site), Channel::Alive), "loggrip/s1/*/alive");
    }

    #[test]
    fn commands_outrank_bulk_data() {
        assert_eq!(Channel::Command.qos().priority, Priority::RealTime);
        assert_eq!(Channel::Events.qos().congestion, Congestion::Block);
        assert_eq!(Channel::CameraJpeg.qos().congestion, Congestion::Drop);
    }
}
