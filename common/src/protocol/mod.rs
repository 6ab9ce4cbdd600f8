//! Protocol v1: every message that crosses Zenoh, and the one codec for all of them.
//!
//! # Wire format
//! Each Zenoh payload is one [`Envelope`], encoded by [`encode`] and decoded by [`decode`]:
//!
//! ```text
//! version: u16 (varint) | kind: u8 | site | machine | epoch: u64 | seq: u64 | sent_at_ns: i64 | body
//! ```
//!
//! all in [postcard](https://docs.rs/postcard) (varints, length-prefixed strings and sequences).
//! The version comes first so a receiver can refuse a message of another protocol version with
//! [`ProtocolError::WrongVersion`] before it tries to understand the rest; the kind comes second
//! so a payload on the wrong key is refused with [`ProtocolError::WrongKind`].
//!
//! # Guarantees of [`decode`]
//! Any byte string yields a message or a typed [`ProtocolError`]; never a panic. Input longer than
//! [`MAX_MESSAGE_BYTES`] is refused before parsing, and no allocation exceeds the input's size
//! (sequence lengths are claims, checked against the bytes that follow). A decoded message has
//! also passed [`WireMessage::validate`]: ids are well formed, floats finite, masks consistent.
//!
//! # Who sends what
//! [`edge_to_operator`] holds what a machine publishes, [`operator_to_edge`] what an operator
//! sends back. [`keys`] says on which key expression each travels and with which Zenoh QoS.

pub mod edge_to_operator;
pub mod keys;
pub mod operator_to_edge;
mod rle;
mod types;
mod validate;

use serde::{Deserialize, Serialize, de::DeserializeOwned};

pub use rle::RleMask;
pub use types::{
    BoxPx, CandidateId, IdError, MAX_ID_LEN, MachineId, OperatorId, Pose, SessionEpoch, SiteId,
    TrackId,
};
pub use validate::{MAX_IMAGE_SIDE_PX, MAX_ITEMS, MAX_POINTS_PER_LOG, MAX_TEXT_LEN};

/// The protocol version this build speaks.
pub const PROTOCOL_VERSION: u16 = 1;

/// Largest payload [`decode`] accepts (bytes). The largest messages are camera frames (a
/// downsampled JPEG, tens of kB) and detections of a dense pile (a few tens of kB).
pub const MAX_MESSAGE_BYTES: usize = 4 * 1024 * 1024;

/// Which message an envelope carries. The discriminant is the second field on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageKind {
    EdgeStatus = 1,
    Detections = 2,
    GripCandidates = 3,
    EdgeEvent = 4,
    Command = 5,
    CommandReply = 6,
    OperatorHeartbeat = 7,
    CameraFrame = 8,
    LogCloud = 9,
}

impl MessageKind {
    pub const ALL: [Self; 9] = [
        Self::EdgeStatus,
        Self::Detections,
        Self::GripCandidates,
        Self::EdgeEvent,
        Self::Command,
        Self::CommandReply,
        Self::OperatorHeartbeat,
        Self::CameraFrame,
        Self::LogCloud,
    ];

    /// The kind whose wire byte is `byte`.
    pub fn from_byte(byte: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|k| *k as u8 == byte)
    }
}

impl std::fmt::Display for MessageKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        std::fmt::Debug::fmt(self, f)
    }
}

/// A message body that can travel in an [`Envelope`].
pub trait WireMessage: Serialize + DeserializeOwned {
    const KIND: MessageKind;

    /// Checks what serde cannot: ids, finiteness, consistency. `Err` names the field.
    fn validate(&self) -> Result<(), Invalid>;
}

/// A field of a decoded message that is out of bounds; see [`ProtocolError::Invalid`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Invalid {
    /// Path of the field, e.g. `logs[3].mask`.
    pub field: String,
    pub reason: String,
}

impl Invalid {
    pub(crate) fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Everything that can go wrong while encoding or decoding a message.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    #[error("empty payload")]
    Empty,
    #[error("payload of {len} bytes exceeds the limit of {max} bytes")]
    Oversized { len: usize, max: usize },
    #[error("protocol version {found}, this build speaks version {expected}")]
    WrongVersion { found: u16, expected: u16 },
    #[error("payload header is unreadable: {detail}")]
    BadHeader { detail: String },
    #[error("expected a {expected} message, found kind byte {found}")]
    WrongKind { expected: MessageKind, found: u8 },
    #[error("{kind} message does not decode: {detail}")]
    Malformed { kind: MessageKind, detail: String },
    #[error("{kind} message has {len} trailing bytes")]
    TrailingBytes { kind: MessageKind, len: usize },
    #[error("{kind} message: field `{field}`: {reason}")]
    Invalid {
        kind: MessageKind,
        field: String,
        reason: String,
    },
    #[error("{kind} message cannot be encoded: {detail}")]
    Encode { kind: MessageKind, detail: String },
}

/// Who sent a message, when, and in which order: the first fields of every payload.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// The site of the machine the message is from (edge) or for (command).
    pub site: SiteId,
    /// The machine the message is from (edge) or for (command).
    pub machine: MachineId,
    /// The sender's session epoch: random per process start.
    pub epoch: SessionEpoch,
    /// Per-sender sequence number, from 1, +1 per message the sender sends in this epoch.
    pub seq: u64,
    /// The sender's wall clock at sending (Unix ns). Informational: never used for safety.
    pub sent_at_ns: i64,
}

/// One message with its header, as it travels.
#[derive(Clone, Debug, PartialEq)]
pub struct Envelope<M> {
    pub version: u16,
    pub header: Header,
    pub body: M,
}

/// Borrowing twin of the wire layout after the kind byte.
#[derive(Serialize)]
struct WireRef<'a, M> {
    header: &'a Header,
    body: &'a M,
}

#[derive(Deserialize)]
struct WireOwned<M> {
    header: Header,
    body: M,
}

/// Encodes a message. The envelope's `version` is written as it is, so tests can produce
/// messages of other versions; [`Sender::seal`] always uses [`PROTOCOL_VERSION`].
pub fn encode<M: WireMessage>(envelope: &Envelope<M>) -> Result<Vec<u8>, ProtocolError> {
    let err = |e: postcard::Error| ProtocolError::Encode {
        kind: M::KIND,
        detail: e.to_string(),
    };
    let mut out = postcard::to_stdvec(&envelope.version).map_err(err)?;
    out.push(M::KIND as u8);
    let rest = WireRef {
        header: &envelope.header,
        body: &envelope.body,
    };
    postcard::to_io(&rest, &mut out).map_err(err)?;
    if out.len() > MAX_MESSAGE_BYTES {
        return Err(ProtocolError::Encode {
            kind: M::KIND,
            detail: format!(
                "{} bytes exceed the limit of {MAX_MESSAGE_BYTES}",
                out.len()
            ),
        });
    }
    Ok(out)
}

/// Reads the version and kind of a payload without decoding the rest.
pub fn peek_kind(bytes: &[u8]) -> Result<(u16, u8), ProtocolError> {
    if bytes.is_empty() {
        return Err(ProtocolError::Empty);
    }
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(ProtocolError::Oversized {
            len: bytes.len(),
            max: MAX_MESSAGE_BYTES,
        });
    }
    let (version, rest) =
        postcard::take_from_bytes::<u16>(bytes).map_err(|e| ProtocolError::BadHeader {
            detail: format!("version: {e}"),
        })?;
    let kind = *rest.first().ok_or_else(|| ProtocolError::BadHeader {
        detail: "ends before the kind byte".into(),
    })?;
    Ok((version, kind))
}

/// Decodes a message of kind `M`, checking version, kind, layout and content.
pub fn decode<M: WireMessage>(bytes: &[u8]) -> Result<Envelope<M>, ProtocolError> {
    let (version, kind) = peek_kind(bytes)?;
    if version != PROTOCOL_VERSION {
        return Err(ProtocolError::WrongVersion {
            found: version,
            expected: PROTOCOL_VERSION,
        });
    }
    if kind != M::KIND as u8 {
        return Err(ProtocolError::WrongKind {
            expected: M::KIND,
            found: kind,
        });
    }
    // The version is a varint: 1 byte for every version below 128.
    let header_len = postcard::to_stdvec(&version).map_or(1, |v| v.len()) + 1;
    let body_bytes = bytes.get(header_len..).unwrap_or_default();
    let (wire, rest) = postcard::take_from_bytes::<WireOwned<M>>(body_bytes).map_err(|e| {
        ProtocolError::Malformed {
            kind: M::KIND,
            detail: e.to_string(),
        }
    })?;
    if !rest.is_empty() {
        return Err(ProtocolError::TrailingBytes {
            kind: M::KIND,
            len: rest.len(),
        });
    }
    let invalid = |inv: Invalid| ProtocolError::Invalid {
        kind: M::KIND,
        field: inv.field,
        reason: inv.reason,
    };
    validate::header(&wire.header).map_err(invalid)?;
    wire.body.validate().map_err(invalid)?;
    Ok(Envelope {
        version,
        header: wire.header,
        body: wire.body,
    })
}

/// Stamps outgoing messages with one sender's identity, epoch and sequence numbers.
#[derive(Clone, Debug)]
pub struct Sender {
    site: SiteId,
    machine: MachineId,
    epoch: SessionEpoch,
    last_seq: u64,
}

impl Sender {
    /// A sender for messages from (edge) or to (operator) `site`/`machine`, in session `epoch`.
    pub fn new(site: SiteId, machine: MachineId, epoch: SessionEpoch) -> Self {
        Self {
            site,
            machine,
            epoch,
            last_seq: 0,
        }
    }

    pub fn epoch(&self) -> SessionEpoch {
        self.epoch
    }

    /// Wraps `body` in the next envelope of this sender.
    pub fn seal<M>(&mut self, body: M, sent_at_ns: i64) -> Envelope<M> {
        self.last_seq += 1;
        Envelope {
            version: PROTOCOL_VERSION,
            header: Header {
                site: self.site.clone(),
                machine: self.machine.clone(),
                epoch: self.epoch,
                seq: self.last_seq,
                sent_at_ns,
            },
            body,
        }
    }

    /// Seals and encodes in one step.
    pub fn encode<M: WireMessage>(
        &mut self,
        body: M,
        sent_at_ns: i64,
    ) -> Result<Vec<u8>, ProtocolError> {
        encode(&self.seal(body, sent_at_ns))
    }
}

/// The current wall-clock time as Unix nanoseconds (0 if the clock is before 1970).
pub fn unix_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .ok()
        .and_then(|d| i64::try_from(d.as_nanos()).ok())
        .unwrap_or(0)
}
