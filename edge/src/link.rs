//! The edge's side of Zenoh: one publisher per channel, the liveliness token, and the protocol
//! sender that stamps every message. The pipeline never sees this module; `run` hands it
//! finished messages. Command replies and events leave through the [`Outbox`]'s thread, so
//! that no slow reader can hold the caller's loop.

use anyhow::Context as _;
use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, Detections, EdgeEvent, EdgeStatus, GripCandidates, LogCloud,
};
use loggrip_common::protocol::keys::{Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::CommandReply;
use loggrip_common::protocol::{Sender, SessionEpoch, WireMessage, unix_now_ns};

use crate::outbox::{EventKind, Outbox};

/// What the edge publishes on, for one machine.
pub struct EdgeLink {
    keys: MachineKeys,
    sender: Sender,
    status: zenoh::pubsub::Publisher<'static>,
    detections: zenoh::pubsub::Publisher<'static>,
    candidates: zenoh::pubsub::Publisher<'static>,
    /// Command replies and events; `None` once [`EdgeLink::finish_outbox`] took it.
    outbox: Option<Outbox>,
    camera: zenoh::pubsub::Publisher<'static>,
    cloud: zenoh::pubsub::Publisher<'static>,
    _alive: zenoh::liveliness::LivelinessToken,
    /// Bytes handed to zenoh, for the bandwidth figure in the status.
    pub bytes_sent: u64,
    /// Messages and bytes per channel (command replies under [`Channel::Command`]).
    traffic: Vec<(Channel, Traffic)>,
}

/// Messages and payload bytes handed to zenoh on one channel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Traffic {
    pub messages: u64,
    pub bytes: u64,
}

impl EdgeLink {
    /// Declares the machine's publishers and its liveliness token on `session`.
    pub async fn declare(
        session: &zenoh::Session,
        keys: MachineKeys,
        epoch: SessionEpoch,
    ) -> anyhow::Result<Self> {
        let sender = Sender::new(keys.site.clone(), keys.machine.clone(), epoch);
        let publisher =
            |channel| loggrip_net::declare_publisher(session, keys.key(channel), channel);
        let status = publisher(Channel::Status).await?;
        let detections = publisher(Channel::Detections).await?;
        let candidates = publisher(Channel::Candidates).await?;
        let events = publisher(Channel::Events).await?;
        let command_key = keys.key(Channel::Command);
        let reply_key = zenoh::key_expr::KeyExpr::try_from(command_key.clone())
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| format!("the command key {command_key}"))?;
        let outbox = Outbox::spawn(reply_key, events).context("starting the edge's outbox")?;
        let camera = publisher(Channel::CameraJpeg).await?;
        let cloud = publisher(Channel::Cloud).await?;
        let alive_key = keys.key(Channel::Alive);
        let alive = session
            .liveliness()
            .declare_token(alive_key.clone())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| format!("declaring the liveliness token {alive_key}"))?;
        Ok(Self {
            keys,
            sender,
            status,
            detections,
            candidates,
            outbox: Some(outbox),
            camera,
            cloud,
            _alive: alive,
            bytes_sent: 0,
            traffic: Vec::new(),
        })
    }

    /// Messages and bytes sent so far, per channel, in the order first used.
    pub fn traffic(&self) -> &[(Channel, Traffic)] {
        &self.traffic
    }

    fn count(&mut self, channel: Channel, bytes: usize) {
        self.bytes_sent += bytes as u64;
        let entry = if let Some(i) = self.traffic.iter().position(|(c, _)| *c == channel) {
            &mut self.traffic[i].1
        } else {
            self.traffic.push((channel, Traffic::default()));
            &mut self.traffic.last_mut().expect("just pushed").1
        };
        entry.messages += 1;
        entry.bytes += bytes as u64;
    }

    pub fn keys(&self) -> &MachineKeys {
        &self.keys
    }

    pub fn epoch(&self) -> SessionEpoch {
        self.sender.epoch()
    }

    /// Stamps `body` as this edge's next message and counts it under `channel`.
    fn seal<M: WireMessage>(&mut self, channel: Channel, body: M) -> anyhow::Result<Vec<u8>> {
        let bytes = self.sender.encode(body, unix_now_ns())?;
        self.count(channel, bytes.len());
        Ok(bytes)
    }

    async fn put<M: WireMessage>(&mut self, channel: Channel, body: M) -> anyhow::Result<()> {
        let bytes = self.seal(channel, body)?;
        let publisher = match channel {
            Channel::Status => &self.status,
            Channel::Detections => &self.detections,
            Channel::Candidates => &self.candidates,
            Channel::CameraJpeg => &self.camera,
            Channel::Cloud => &self.cloud,
            other => anyhow::bail!("the edge does not publish envelopes on {other:?}"),
        };
        publisher
            .put(bytes)
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| format!("publishing on {}", self.keys.key(channel)))
    }

    fn outbox(&mut self) -> anyhow::Result<&mut Outbox> {
        self.outbox.as_mut().context("the edge's outbox is closed")
    }

    /// Seals a command reply as the next message of this edge and queues it as the reply to
    /// `query`; never waits.
    pub fn reply(&mut self, query: zenoh::query::Query, reply: CommandReply) -> anyhow::Result<()> {
        let bytes = self.seal(Channel::Command, reply)?;
        self.outbox()?
            .reply(query, bytes)
            .context("queueing a command reply")
    }

    /// Whether the outbox has room for another command's reply and events (see
    /// [`Outbox::takes_commands`]).
    pub fn takes_commands(&self) -> bool {
        self.outbox.as_ref().is_some_and(Outbox::takes_commands)
    }

    /// Rejection events dropped so far because the outbox was full.
    pub fn dropped_rejections(&self) -> u64 {
        self.outbox.as_ref().map_or(0, Outbox::dropped_rejections)
    }

    /// Takes the outbox, to let what it holds leave before the session closes
    /// ([`Outbox::finish`], which blocks).
    pub fn finish_outbox(&mut self) -> Option<Outbox> {
        self.outbox.take()
    }

    pub async fn status(&mut self, s: EdgeStatus) -> anyhow::Result<()> {
        self.put(Channel::Status, s).await
    }

    pub async fn detections(&mut self, d: Detections) -> anyhow::Result<()> {
        self.put(Channel::Detections, d).await
    }

    pub async fn candidates(&mut self, c: GripCandidates) -> anyhow::Result<()> {
        self.put(Channel::Candidates, c).await
    }

    /// Queues an event; waits only when the outbox is full and the event is essential.
    pub async fn event(&mut self, e: EdgeEvent) -> anyhow::Result<()> {
        let kind = if matches!(e, EdgeEvent::CommandRejected { .. }) {
            EventKind::Rejection
        } else {
            EventKind::Essential
        };
        let bytes = self.seal(Channel::Events, e)?;
        self.outbox()?
            .event(bytes, kind)
            .await
            .context("queueing an event")
    }

    pub async fn camera(&mut self, c: CameraFrame) -> anyhow::Result<()> {
        self.put(Channel::CameraJpeg, c).await
    }

    pub async fn cloud(&mut self, c: LogCloud) -> anyhow::Result<()> {
        self.put(Channel::Cloud, c).await
    }
}
