//! Commands out, replies in: one operator's side of the command channel.
//!
//! [`Commander`] is pure bookkeeping (no network): it stamps each command with the operator's
//! session epoch and the next sequence number for that machine, remembers the control token the
//! edge granted, and checks that a reply answers the command it claims to. A retry re-sends the
//! *same bytes* (same sequence number), so the edge answers it the same way and never executes a
//! command twice. [`send`] is the thin Zenoh part: one query, a timeout, bounded retries.
//! With a signing key ([`Commander::signing_with`]) every command and heartbeat leaves signed
//! (ed25519, `loggrip_common::auth`): an edge with an allow-list refuses anything else.
//!
//! [`CommandSink`] is the command path as the station and the web page use it: "send this
//! action to that machine, give me the edge's reply". [`ZenohSink`] is the real one (a shared
//! [`Commander`] and [`send`]); tests of the HTTP API put a fake behind the same trait, so they
//! need no Zenoh.

use std::collections::BTreeMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use loggrip_common::auth::{self, SigningIdentity};
use loggrip_common::protocol::keys::{Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command, CommandReply, ControlToken, OperatorHeartbeat, Outcome, RejectReason,
};
use loggrip_common::protocol::{self, OperatorId, ProtocolError, Sender, SessionEpoch};

/// A command ready to go, and to go again on retry.
#[derive(Clone, Debug, PartialEq)]
pub struct Prepared {
    pub machine: MachineKeys,
    pub action: Action,
    pub seq: u64,
    pub bytes: Vec<u8>,
}

#[derive(Debug)]
struct Link {
    sender: Sender,
    token: Option<ControlToken>,
}

/// Why a command got no usable reply.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    #[error("{machine}: no reply to {action} (seq {seq}) after {attempts} attempts of {timeout:?}")]
    NoReply {
        machine: String,
        action: &'static str,
        seq: u64,
        attempts: u32,
        timeout: Duration,
    },
    #[error("{machine}: reply does not decode: {error}")]
    BadReply {
        machine: String,
        error: ProtocolError,
    },
    #[error("{machine}: the command query failed: {detail}")]
    Query { machine: String, detail: String },
    #[error("cannot encode the command: {0}")]
    Encode(#[from] ProtocolError),
}

/// One operator's command bookkeeping for every machine it talks to.
#[derive(Debug)]
pub struct Commander {
    operator: OperatorId,
    epoch: SessionEpoch,
    links: BTreeMap<(String, String), Link>,
    signing: Option<SigningIdentity>,
}

/// A signing key that belongs to another operator than the one commanding.
#[derive(Debug, thiserror::Error)]
#[error("the signing key is {key_operator}'s, but this station commands as {operator}")]
pub struct KeyMismatch {
    pub key_operator: OperatorId,
    pub operator: OperatorId,
}

impl Commander {
    pub fn new(operator: OperatorId, epoch: SessionEpoch) -> Self {
        Self {
            operator,
            epoch,
            links: BTreeMap::new(),
            signing: None,
        }
    }

    /// Signs every command and heartbeat from now on with `identity`, which must be this
    /// operator's.
    pub fn signing_with(mut self, identity: SigningIdentity) -> Result<Self, KeyMismatch> {
        if identity.operator != self.operator {
            return Err(KeyMismatch {
                key_operator: identity.operator,
                operator: self.operator,
            });
        }
        self.signing = Some(identity);
        Ok(self)
    }

    /// Whether commands leave signed.
    pub fn signs(&self) -> bool {
        self.signing.is_some()
    }

    fn seal(&self, bytes: Vec<u8>) -> Vec<u8> {
        match &self.signing {
            Some(identity) => auth::sign(&bytes, &identity.key),
            None => bytes,
        }
    }

    pub fn operator(&self) -> &OperatorId {
        &self.operator
    }

    pub fn epoch(&self) -> SessionEpoch {
        self.epoch
    }

    fn link(&mut self, machine: &MachineKeys) -> &mut Link {
        let epoch = self.epoch;
        self.links
            .entry((machine.site.to_string(), machine.machine.to_string()))
            .or_insert_with(|| Link {
                sender: Sender::new(machine.site.clone(), machine.machine.clone(), epoch),
                token: None,
            })
    }

    /// The control token this operator holds on `machine`, if any.
    pub fn token(&self, machine: &MachineKeys) -> Option<ControlToken> {
        self.links
            .get(&(machine.site.to_string(), machine.machine.to_string()))
            .and_then(|l| l.token)
    }

    /// Stamps `action` for `machine`, with the control token if one is held.
    pub fn prepare(
        &mut self,
        machine: &MachineKeys,
        action: Action,
        sent_at_ns: i64,
    ) -> Result<Prepared, ProtocolError> {
        let operator = self.operator.clone();
        let link = self.link(machine);
        let envelope = link.sender.seal(
            Command {
                operator,
                control_token: link.token,
                action,
            },
            sent_at_ns,
        );
        let bytes = protocol::encode(&envelope)?;
        Ok(Prepared {
            machine: machine.clone(),
            action,
            seq: envelope.header.seq,
            bytes: self.seal(bytes),
        })
    }

    /// A heartbeat for `machine` (only worth sending while holding control).
    pub fn heartbeat(
        &mut self,
        machine: &MachineKeys,
        sent_at_ns: i64,
    ) -> Result<Vec<u8>, ProtocolError> {
        let operator = self.operator.clone();
        let link = self.link(machine);
        let body = OperatorHeartbeat {
            operator,
            control_token: link.token,
        };
        let bytes = link.sender.encode(body, sent_at_ns)?;
        Ok(self.seal(bytes))
    }

    /// Whether `reply` answers `prepared` (same operator epoch and sequence number).
    pub fn answers(&self, prepared: &Prepared, reply: &CommandReply) -> bool {
        answers(self.epoch, prepared, reply)
    }

    /// Learns from a reply: a granted token is kept; a release, or a refusal that says control
    /// is gone, forgets it.
    pub fn on_reply(&mut self, prepared: &Prepared, reply: &CommandReply) {
        let link = self.link(&prepared.machine);
        match (&prepared.action, &reply.outcome) {
            (Action::RequestControl, Outcome::Accepted { control_token, .. }) => {
                link.token = *control_token;
            }
            (Action::ReleaseControl, Outcome::Accepted { .. })
            | (
                _,
                Outcome::Rejected {
                    reason: RejectReason::NoControl { .. } | RejectReason::StaleEpoch { .. },
                },
            ) => link.token = None,
            _ => {}
        }
    }
}

/// A refusal of a payload the edge could not attribute (it did not decode, or its signature
/// did not verify): it names no operator and no sequence number, but it came back on this
/// query (Zenoh routes a query's replies to the querier only), so it is this command's answer.
fn anonymous(reply: &CommandReply) -> bool {
    reply.operator.is_none()
        && reply.command_seq == 0
        && matches!(
            reply.outcome,
            Outcome::Rejected {
                reason: RejectReason::Malformed { .. }
                    | RejectReason::WrongVersion { .. }
                    | RejectReason::NotAuthorized { .. }
            }
        )
}

fn answers(operator_epoch: SessionEpoch, prepared: &Prepared, reply: &CommandReply) -> bool {
    reply.command_epoch == operator_epoch && reply.command_seq == prepared.seq
}

/// Sends `prepared` as a query on the machine's command key and waits for the matching reply,
/// re-sending the same bytes up to `attempts` times, `timeout` each.
pub async fn send(
    session: &zenoh::Session,
    operator_epoch: SessionEpoch,
    prepared: &Prepared,
    timeout: Duration,
    attempts: u32,
) -> Result<CommandReply, CommandError> {
    let key = prepared.machine.key(Channel::Command);
    let machine = format!("{}/{}", prepared.machine.site, prepared.machine.machine);
    let qos = Channel::Command.qos();
    for _ in 0..attempts.max(1) {
        let replies = session
            .get(key.clone())
            .payload(prepared.bytes.clone())
            .priority(loggrip_net::priority(qos.priority))
            .congestion_control(loggrip_net::congestion(qos.congestion))
            .express(qos.express)
            .timeout(timeout)
            .await
            .map_err(|e| CommandError::Query {
                machine: machine.clone(),
                detail: e.to_string(),
            })?;
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else { continue };
            let bytes = sample.payload().to_bytes();
            let decoded = protocol::decode::<CommandReply>(&bytes).map_err(|error| {
                CommandError::BadReply {
                    machine: machine.clone(),
                    error,
                }
            })?;
            if answers(operator_epoch, prepared, &decoded.body) || anonymous(&decoded.body) {
                return Ok(decoded.body);
            }
        }
    }
    Err(CommandError::NoReply {
        machine,
        action: prepared.action.name(),
        seq: prepared.seq,
        attempts: attempts.max(1),
        timeout,
    })
}

/// A command the edge answered: its sequence number and the reply.
#[derive(Clone, Debug, PartialEq)]
pub struct Sent {
    pub seq: u64,
    pub reply: CommandReply,
}

/// What [`CommandSink::send`] returns.
pub type SendFuture = Pin<Box<dyn Future<Output = Result<Sent, CommandError>> + Send>>;

/// The command path: one action to one machine, and the edge's reply.
pub trait CommandSink: Send + Sync {
    /// Sends `action` to `machine` (with this operator's control token, if it holds one) and
    /// resolves to the edge's reply, or to why none came.
    fn send(&self, machine: &MachineKeys, action: Action) -> SendFuture;

    /// Whether this operator holds a control token for `machine`.
    fn holds_control(&self, machine: &MachineKeys) -> bool;
}

/// The real command path: a [`Commander`] shared with the station (which reads its tokens for
/// heartbeats) and [`send`] over a Zenoh session.
#[derive(Clone)]
pub struct ZenohSink {
    session: zenoh::Session,
    commander: Arc<Mutex<Commander>>,
    timeout: Duration,
    attempts: u32,
    audit: crate::audit::StationAudit,
}

impl ZenohSink {
    /// Each command waits `timeout` per attempt, `attempts` times with the same bytes.
    pub fn new(
        session: zenoh::Session,
        commander: Arc<Mutex<Commander>>,
        timeout: Duration,
        attempts: u32,
    ) -> Self {
        Self {
            session,
            commander,
            timeout,
            attempts,
            audit: crate::audit::StationAudit::off(),
        }
    }

    /// Records every command sent and every reply in `audit`.
    #[must_use]
    pub fn with_audit(mut self, audit: crate::audit::StationAudit) -> Self {
        self.audit = audit;
        self
    }

    /// The same path with other timing (e.g. one short try for the release at exit).
    #[must_use]
    pub fn with_timing(&self, timeout: Duration, attempts: u32) -> Self {
        Self {
            timeout,
            attempts,
            ..self.clone()
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Commander> {
        // The bookkeeping stays consistent even if a holder panicked: every update is one
        // assignment.
        self.commander
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }
}

impl CommandSink for ZenohSink {
    fn send(&self, machine: &MachineKeys, action: Action) -> SendFuture {
        let prepared = self
            .lock()
            .prepare(machine, action, protocol::unix_now_ns());
        let this = self.clone();
        Box::pin(async move {
            let prepared = prepared?;
            let epoch = this.lock().epoch();
            this.audit.sent(&prepared);
            let result = send(&this.session, epoch, &prepared, this.timeout, this.attempts).await;
            this.audit.answered(&prepared, &result);
            let reply = result?;
            this.lock().on_reply(&prepared, &reply);
            Ok(Sent {
                seq: prepared.seq,
                reply,
            })
        })
    }

    fn holds_control(&self, machine: &MachineKeys) -> bool {
        self.lock().token(machine).is_some()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use loggrip_common::protocol::edge_to_operator::Mode;
    use loggrip_common::protocol::{CandidateId, Envelope};

    fn machine() -> MachineKeys {
        MachineKeys::new("s".parse().unwrap(), "m".parse().unwrap())
    }

    fn accepted(c: &Commander, p: &Prepared, token: Option<ControlToken>) -> CommandReply {
        CommandReply {
            operator: Some(c.operator().clone()),
            command_epoch: c.epoch(),
            command_seq: p.seq,
            outcome: Outcome::Accepted {
                mode: Mode::SemiAuto,
                control_token: token,
            },
        }
    }

    #[test]
    fn token_is_kept_used_and_dropped() {
        let mut c = Commander::new("anna@cabin".parse().unwrap(), SessionEpoch(7));
        let token = ControlToken {
            edge_epoch: SessionEpoch(99),
            nonce: 5,
        };
        let req = c.prepare(&machine(), Action::RequestControl, 0).unwrap();
        assert_eq!(req.seq, 1);
        c.on_reply(&req, &accepted(&c, &req, Some(token)));
        assert_eq!(c.token(&machine()), Some(token));

        let approve = Action::Approve {
            candidate: CandidateId(3),
            edge_epoch: SessionEpoch(99),
        };
        let p = c.prepare(&machine(), approve, 0).unwrap();
        let sent: Envelope<Command> = protocol::decode(&p.bytes).unwrap();
        assert_eq!(sent.body.control_token, Some(token));
        assert_eq!((sent.header.epoch, sent.header.seq), (SessionEpoch(7), 2));

        let rejected = CommandReply {
            outcome: Outcome::Rejected {
                reason: RejectReason::StaleEpoch {
                    expected: SessionEpoch(100),
                    found: SessionEpoch(99),
                },
            },
            ..accepted(&c, &p, None)
        };
        c.on_reply(&p, &rejected);
        assert_eq!(
            c.token(&machine()),
            None,
            "a stale session's token is forgotten"
        );
    }

    #[test]
    fn replies_to_other_commands_are_not_taken() {
        let mut c = Commander::new("anna@cabin".parse().unwrap(), SessionEpoch(7));
        let a = c.prepare(&machine(), Action::Hold, 0).unwrap();
        let b = c.prepare(&machine(), Action::Resume, 0).unwrap();
        assert!(c.answers(&a, &accepted(&c, &a, None)));
        assert!(!c.answers(&b, &accepted(&c, &a, None)));
        let mut other_epoch = accepted(&c, &a, None);
        other_epoch.command_epoch = SessionEpoch(8);
        assert!(!c.answers(&a, &other_epoch));
    }

    #[test]
    fn a_signing_commander_signs_commands_and_heartbeats_as_itself() {
        let anna: OperatorId = "anna@cabin".parse().unwrap();
        let key = SigningIdentity::from_seed(anna.clone(), [4; 32]);
        let keys = auth::OperatorKeys::new([(anna.clone(), key.public_key())]).unwrap();
        let mut c = Commander::new(anna, SessionEpoch(7))
            .signing_with(key)
            .unwrap();
        assert!(c.signs());
        let p = c.prepare(&machine(), Action::EStop, 0).unwrap();
        let opened = keys.authenticate(&p.bytes).expect("signed by a listed key");
        let sent: Envelope<Command> = protocol::decode(opened.payload).unwrap();
        assert_eq!(sent.body.action, Action::EStop);
        let hb = c.heartbeat(&machine(), 0).unwrap();
        let opened = keys.authenticate(&hb).expect("heartbeat signed");
        assert!(protocol::decode::<OperatorHeartbeat>(opened.payload).is_ok());
        // A key of someone else is refused up front.
        let bert = SigningIdentity::from_seed("bert".parse().unwrap(), [5; 32]);
        let err = Commander::new("anna@cabin".parse().unwrap(), SessionEpoch(7))
            .signing_with(bert)
            .unwrap_err();
        assert_eq!(err.key_operator.as_str(), "bert");
    }
}
