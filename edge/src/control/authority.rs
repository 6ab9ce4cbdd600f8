//! The edge's command authority: the safety state machine and every command check.

use std::collections::BTreeSet;
use std::time::Instant;

use loggrip_common::auth::{self, AuthError};
use loggrip_common::protocol::edge_to_operator::{EdgeEvent, GripCandidates, Mode};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command, CommandReply, ControlToken, OperatingMode, OperatorHeartbeat, Outcome,
    RejectReason,
};
use loggrip_common::protocol::{
    CandidateId, Envelope, Header, MAX_ITEMS, OperatorId, PROTOCOL_VERSION, ProtocolError,
    SessionEpoch, TrackId, decode,
};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::candidates::{CandidateTable, Unusable};
use super::config::{AuthorityConfig, EdgeIdentity};
use super::crane::{CraneDirective, CraneOrder, CraneState, GripResult, StopReason};
use super::replay::{ReplayGuard, SeqCheck, SessionKey};

/// Longest `detail` of a `Malformed` reason we send (bytes); the protocol allows 1 KiB.
const MAX_DETAIL_LEN: usize = 256;

/// What an entry point wants the shell to do besides replying: events to publish on the
/// machine's event key, directives for the crane, both in order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Effects {
    pub events: Vec<EdgeEvent>,
    pub crane: Vec<CraneDirective>,
}

impl Effects {
    /// The grip ordered, if any (at most one per call).
    pub fn order(&self) -> Option<&CraneOrder> {
        self.crane.iter().find_map(|d| match d {
            CraneDirective::Grip(o) => Some(o),
            CraneDirective::Stop { .. } => None,
        })
    }

    fn event(&mut self, e: EdgeEvent) {
        self.events.push(e);
    }
}

/// The answer to one command query, and what else follows from it.
#[derive(Clone, Debug, PartialEq)]
pub struct CommandResponse {
    /// Send this back on the query, whatever happened.
    pub reply: CommandReply,
    pub effects: Effects,
}

/// The answer to one heartbeat (heartbeats get no reply on the wire).
#[derive(Clone, Debug, PartialEq)]
pub struct HeartbeatResponse {
    /// `Ok` when it counted as a sign of life of the controlling operator.
    pub verdict: Result<(), HeartbeatRefused>,
    pub effects: Effects,
}

/// Why a heartbeat did not count (log it at debug level: observers' stations may send some).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum HeartbeatRefused {
    #[error("heartbeat not authorized: {0}")]
    NotAuthorized(AuthError),
    #[error("heartbeat does not decode: {0}")]
    Decode(#[from] ProtocolError),
    #[error("heartbeat addressed to {site}/{machine}")]
    WrongMachine { site: String, machine: String },
    #[error("heartbeat from {operator}, who does not hold control")]
    NotController { operator: OperatorId },
    #[error("heartbeat from another session of the controlling operator {operator}")]
    OtherSession { operator: OperatorId },
    #[error("heartbeat without the current control token")]
    WrongToken,
    #[error("heartbeat {seq} is not newer than {newest_seq}")]
    Old { seq: u64, newest_seq: u64 },
}

/// A report from the crane that does not match what the authority ordered.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum GripError {
    #[error("no grip of candidate {candidate} was ordered")]
    NotOrdered { candidate: CandidateId },
}

/// The operator session that holds control.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Controller {
    pub operator: OperatorId,
    /// The operator epoch that requested control: control belongs to that session only.
    pub operator_epoch: SessionEpoch,
    pub token: ControlToken,
    /// Its latest sign of life: the grant, an accepted heartbeat, a command that passed the
    /// control check.
    pub last_life: Instant,
    /// Highest heartbeat sequence number accepted (0: none yet).
    pub newest_heartbeat_seq: u64,
}

impl Controller {
    fn session(&self) -> SessionKey {
        (self.operator.clone(), self.operator_epoch)
    }
}

/// The edge's command authority. Pure and deterministic: no network, no clock (every entry
/// point takes the edge's monotonic `now`), no global RNG (token nonces come from a seed).
#[derive(Clone, Debug)]
pub struct Authority {
    identity: EdgeIdentity,
    config: AuthorityConfig,
    rng: ChaCha8Rng,
    mode: Mode,
    /// The mode `Resume` returns to (the mode before `Hold`).
    resume_to: Mode,
    controller: Option<Controller>,
    replay: ReplayGuard,
    candidates: CandidateTable,
    crane: CraneState,
    choices: Choices,
}

/// The controlling operator's choices that steer the proposal (`Select`, `Reject`).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Choices {
    /// Proposed first whenever the frame has a candidate on it.
    pub selected_track: Option<TrackId>,
    /// Never proposed (an operator can still approve their candidates by id).
    pub rejected_tracks: BTreeSet<TrackId>,
}

impl Choices {
    pub fn is_empty(&self) -> bool {
        self.selected_track.is_none() && self.rejected_tracks.is_empty()
    }

    fn event(&self) -> EdgeEvent {
        EdgeEvent::ChoicesChanged {
            selected_track: self.selected_track,
            rejected_tracks: self.rejected_tracks.iter().copied().collect(),
        }
    }
}

type Verdict = Result<Option<ControlToken>, RejectReason>;

/// Why a payload never reached the command checks.
enum Refusal {
    Auth(AuthError),
    Decode(ProtocolError),
}

/// A signed payload of another version, or one too short to hold a key and a signature, is
/// refused like any payload that does not decode; a key or signature that fails is
/// `NotAuthorized`.
fn reject_auth(e: &AuthError) -> RejectReason {
    match e {
        AuthError::Header(e) => reject_decode(e),
        AuthError::WrongVersion { found, expected } => RejectReason::WrongVersion {
            found: *found,
            expected: *expected,
        },
        AuthError::Truncated { .. } => RejectReason::Malformed {
            detail: truncate(&e.to_string(), MAX_DETAIL_LEN),
        },
        AuthError::Unsigned
        | AuthError::BadKey
        | AuthError::BadSignature { .. }
        | AuthError::UnknownKey { .. }
        | AuthError::SignerMismatch { .. } => RejectReason::NotAuthorized {
            detail: truncate(&e.to_string(), MAX_DETAIL_LEN),
        },
    }
}

impl Authority {
    /// A fresh authority in `Manual`, nobody in control. `nonce_seed` seeds the RNG of control
    /// token nonces: the edge passes a random number, tests a constant.
    pub fn new(identity: EdgeIdentity, config: AuthorityConfig, nonce_seed: u64) -> Self {
        let replay = ReplayGuard::new(config.max_operator_sessions);
        Self {
            identity,
            config,
            rng: ChaCha8Rng::seed_from_u64(nonce_seed),
            mode: Mode::Manual,
            resume_to: Mode::Manual,
            controller: None,
            replay,
            candidates: CandidateTable::default(),
            crane: CraneState::Idle,
            choices: Choices::default(),
        }
    }

    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The operator holding control.
    pub fn controller(&self) -> Option<&OperatorId> {
        self.controller.as_ref().map(|c| &c.operator)
    }

    pub fn controller_session(&self) -> Option<&Controller> {
        self.controller.as_ref()
    }

    pub fn control_token(&self) -> Option<ControlToken> {
        self.controller.as_ref().map(|c| c.token)
    }

    pub fn epoch(&self) -> SessionEpoch {
        self.identity.epoch
    }

    pub fn identity(&self) -> &EdgeIdentity {
        &self.identity
    }

    pub fn config(&self) -> &AuthorityConfig {
        &self.config
    }

    pub fn crane_state(&self) -> &CraneState {
        &self.crane
    }

    pub fn candidates(&self) -> &CandidateTable {
        &self.candidates
    }

    /// The controlling operator's `Select` and `Reject` choices, which the pipeline's proposal
    /// follows.
    pub fn choices(&self) -> &Choices {
        &self.choices
    }

    /// Forgets the choices (control changed hands: they were the previous holder's).
    fn clear_choices(&mut self, effects: &mut Effects) {
        if !self.choices.is_empty() {
            self.choices = Choices::default();
            effects.event(self.choices.event());
        }
    }

    /// When the watchdog fires if no sign of life arrives (only while a grip is active).
    pub fn watchdog_deadline(&self) -> Option<Instant> {
        self.crane.active()?;
        Some(self.controller.as_ref()?.last_life + self.config.watchdog)
    }

    /// Interlock for a crane controller: the grip the crane may be moving for at `now`, or
    /// `None` when it must not move. Pure: it does not fire the watchdog (`tick` does), but it
    /// already answers `None` once the watchdog deadline has passed.
    pub fn motion_permitted(&self, now: Instant) -> Option<&CraneOrder> {
        let order = self.crane.active()?;
        if self.mode != Mode::SemiAuto {
            return None;
        }
        let deadline = self.watchdog_deadline()?;
        (now < deadline).then_some(order)
    }

    // ----- entry points -------------------------------------------------------------------

    /// Handles one command payload as it came off the network, at `now`.
    /// The first check is the signature (against the allow-list, if the edge has one: see
    /// [`AuthorityConfig::operator_keys`]); a payload that fails it is answered
    /// `NotAuthorized` and not even decoded further.
    pub fn handle_command_bytes(&mut self, bytes: &[u8], now: Instant) -> CommandResponse {
        let mut effects = self.run_timers(now);
        let reply = match self.authenticate::<Command>(bytes, |c| &c.operator) {
            Ok(envelope) => self.command(&envelope, now, &mut effects),
            Err(Refusal::Auth(e)) => anonymous_reply(reject_auth(&e)),
            Err(Refusal::Decode(e)) => anonymous_reply(reject_decode(&e)),
        };
        CommandResponse { reply, effects }
    }

    /// Signature first, then the decode, then: the decoded message must name the signer.
    fn authenticate<M: loggrip_common::protocol::WireMessage>(
        &self,
        bytes: &[u8],
        operator: impl Fn(&M) -> &OperatorId,
    ) -> Result<Envelope<M>, Refusal> {
        let authenticated =
            auth::authenticate(self.config.operator_keys.as_ref(), bytes).map_err(Refusal::Auth)?;
        let envelope = decode::<M>(authenticated.payload).map_err(Refusal::Decode)?;
        auth::check_signer(authenticated.signer.as_ref(), operator(&envelope.body))
            .map_err(Refusal::Auth)?;
        Ok(envelope)
    }

    /// Handles one decoded command (the simulator and tests; the network path is
    /// [`Self::handle_command_bytes`], which also validates the content).
    pub fn handle_command(
        &mut self,
        envelope: &Envelope<Command>,
        now: Instant,
    ) -> CommandResponse {
        let mut effects = self.run_timers(now);
        let reply = self.command(envelope, now, &mut effects);
        CommandResponse { reply, effects }
    }

    /// Handles one heartbeat payload as it came off the network, at `now`.
    /// Heartbeats are authenticated like commands: a forged heartbeat would keep the
    /// watchdog from stopping a grip nobody supervises.
    pub fn handle_heartbeat_bytes(&mut self, bytes: &[u8], now: Instant) -> HeartbeatResponse {
        match self.authenticate::<OperatorHeartbeat>(bytes, |h| &h.operator) {
            Ok(envelope) => self.handle_heartbeat(&envelope, now),
            Err(refusal) => HeartbeatResponse {
                verdict: Err(match refusal {
                    Refusal::Auth(e) => HeartbeatRefused::NotAuthorized(e),
                    Refusal::Decode(e) => HeartbeatRefused::Decode(e),
                }),
                effects: self.run_timers(now),
            },
        }
    }

    /// Handles one decoded heartbeat. A heartbeat arriving after the watchdog deadline does
    /// not undo the hold: the timers run first.
    pub fn handle_heartbeat(
        &mut self,
        envelope: &Envelope<OperatorHeartbeat>,
        now: Instant,
    ) -> HeartbeatResponse {
        let effects = self.run_timers(now);
        let verdict = self.heartbeat(envelope, now);
        HeartbeatResponse { verdict, effects }
    }

    /// Takes in the candidates the edge publishes, at `now` = the moment it publishes them.
    pub fn update_candidates(&mut self, msg: &GripCandidates, now: Instant) -> Effects {
        let effects = self.run_timers(now);
        self.candidates.update(msg, now, &self.config);
        effects
    }

    /// Runs the timers: the watchdog (hold when the controlling operator's signs of life stop
    /// while a grip is active) and the control timeout. Call it often (every 50 ms or so);
    /// every other entry point runs it first too.
    pub fn tick(&mut self, now: Instant) -> Effects {
        let effects = self.run_timers(now);
        self.candidates.prune(now, &self.config);
        effects
    }

    /// The crane confirms it started the ordered grip.
    pub fn grip_started(
        &mut self,
        candidate: CandidateId,
        now: Instant,
    ) -> Result<Effects, GripError> {
        match &self.crane {
            CraneState::Pending { order } if order.candidate == candidate => {
                self.crane = CraneState::Running {
                    order: order.clone(),
                };
            }
            CraneState::Running { order } | CraneState::Stopping { order, .. }
                if order.candidate == candidate => {}
            _ => return Err(GripError::NotOrdered { candidate }),
        }
        Ok(self.run_timers(now))
    }

    /// The crane reports the grip over (done, failed, or stopped). Every candidate on the
    /// gripped logs is used up.
    pub fn grip_finished(
        &mut self,
        candidate: CandidateId,
        result: GripResult,
        now: Instant,
    ) -> Result<Effects, GripError> {
        let (order, stopped) = match &self.crane {
            CraneState::Pending { order } | CraneState::Running { order }
                if order.candidate == candidate =>
            {
                (order.clone(), None)
            }
            CraneState::Stopping { order, reason } if order.candidate == candidate => {
                (order.clone(), Some(*reason))
            }
            _ => return Err(GripError::NotOrdered { candidate }),
        };
        self.crane = CraneState::Idle;
        self.candidates.mark_tracks_used(&order.track_ids);
        let mut effects = Effects::default();
        effects.event(match result {
            GripResult::Done { logs_lifted } => EdgeEvent::GripDone {
                candidate,
                logs_lifted,
            },
            GripResult::Failed { reason } => EdgeEvent::GripFailed {
                candidate,
                reason: truncate(
                    &match stopped {
                        Some(s) => format!("stopped ({s}): {reason}"),
                        None => reason,
                    },
                    MAX_DETAIL_LEN,
                ),
            },
        });
        let timers = self.run_timers(now);
        effects.events.extend(timers.events);
        effects.crane.extend(timers.crane);
        Ok(effects)
    }

    // ----- timers ---------------------------------------------------------------------------

    fn run_timers(&mut self, now: Instant) -> Effects {
        let mut effects = Effects::default();
        if self.crane.active().is_some() {
            let alive = self
                .controller
                .as_ref()
                .is_some_and(|c| now.saturating_duration_since(c.last_life) < self.config.watchdog);
            if !alive {
                self.enter_hold(None, &mut effects);
                self.stop_crane(StopReason::Watchdog, &mut effects);
            }
        }
        if let (Some(c), Some(timeout)) = (&self.controller, self.config.control_timeout)
            && now.saturating_duration_since(c.last_life) >= timeout
        {
            self.controller = None;
            effects.event(EdgeEvent::ControlChanged { holder: None });
            self.clear_choices(&mut effects);
            if self.crane.active().is_some() {
                self.enter_hold(None, &mut effects);
                self.stop_crane(StopReason::ControlLapsed, &mut effects);
            }
        }
        effects
    }

    // ----- commands -------------------------------------------------------------------------

    fn command(
        &mut self,
        env: &Envelope<Command>,
        now: Instant,
        effects: &mut Effects,
    ) -> CommandReply {
        let cmd = &env.body;
        let header = &env.header;
        let reply = |outcome| CommandReply {
            operator: Some(cmd.operator.clone()),
            command_epoch: header.epoch,
            command_seq: header.seq,
            outcome,
        };
        let reject = |reason: RejectReason, effects: &mut Effects| {
            effects.event(EdgeEvent::CommandRejected {
                operator: cmd.operator.clone(),
                command: cmd.action.name().to_string(),
                reason: reason.clone(),
            });
            reply(Outcome::Rejected { reason })
        };
        if env.version != PROTOCOL_VERSION {
            return reject(
                RejectReason::WrongVersion {
                    found: env.version,
                    expected: PROTOCOL_VERSION,
                },
                effects,
            );
        }
        if let Some(reason) = self.wrong_machine(header) {
            return reject(reason, effects);
        }
        let key: SessionKey = (cmd.operator.clone(), header.epoch);
        let refusal = match self.replay.check(&key, header.seq) {
            SeqCheck::Fresh => None,
            // A retry (the reply was lost): the same answer, nothing executed again.
            SeqCheck::Replayed(Some(previous))
                if previous.command == *cmd
                    && now.saturating_duration_since(previous.at) <= self.config.retry_window =>
            {
                return previous.reply;
            }
            SeqCheck::Replayed(_) => Some(RejectReason::Replayed { seq: header.seq }),
            SeqCheck::OutOfOrder { newest_seq } => Some(RejectReason::OutOfOrder {
                seq: header.seq,
                newest_seq,
            }),
        };
        if let Some(reason) = refusal {
            if cmd.action != Action::EStop {
                return reject(reason, effects);
            }
            // Fail-safe: an EStop stops even when it arrives late or under a reused sequence
            // number (it cannot be recorded; only an identical retry is answered from the
            // cache).
            let first = effects.events.len();
            self.estop(&cmd.operator, effects);
            effects.events.insert(
                first,
                EdgeEvent::CommandAccepted {
                    operator: cmd.operator.clone(),
                    command: describe(&cmd.action),
                    mode: self.mode,
                },
            );
            return reply(Outcome::Accepted {
                mode: self.mode,
                control_token: None,
            });
        }
        let first = effects.events.len();
        let verdict = self.execute(cmd, header.epoch, now, effects);
        let answer = match verdict {
            Ok(control_token) => {
                effects.events.insert(
                    first,
                    EdgeEvent::CommandAccepted {
                        operator: cmd.operator.clone(),
                        command: describe(&cmd.action),
                        mode: self.mode,
                    },
                );
                reply(Outcome::Accepted {
                    mode: self.mode,
                    control_token,
                })
            }
            Err(reason) => reject(reason, effects),
        };
        let pinned = self.controller.as_ref().map(Controller::session);
        self.replay.record(
            &key,
            header.seq,
            cmd.clone(),
            answer.clone(),
            now,
            pinned.as_ref(),
        );
        answer
    }

    fn wrong_machine(&self, header: &Header) -> Option<RejectReason> {
        (header.site != self.identity.site || header.machine != self.identity.machine).then(|| {
            RejectReason::WrongMachine {
                site: header.site.to_string(),
                machine: header.machine.to_string(),
            }
        })
    }

    fn execute(
        &mut self,
        cmd: &Command,
        operator_epoch: SessionEpoch,
        now: Instant,
        effects: &mut Effects,
    ) -> Verdict {
        match cmd.action {
            Action::EStop => {
                self.estop(&cmd.operator, effects);
                return Ok(None);
            }
            Action::RequestControl => {
                return self.request_control(&cmd.operator, operator_epoch, now, effects);
            }
            _ => {}
        }
        self.check_control(cmd, operator_epoch)?;
        if let Some(c) = &mut self.controller {
            c.last_life = now;
        }
        let by = Some(cmd.operator.clone());
        match cmd.action {
            Action::EStop | Action::RequestControl => Ok(None),
            Action::ReleaseControl => {
                self.controller = None;
                effects.event(EdgeEvent::ControlChanged { holder: None });
                self.clear_choices(effects);
                if self.crane.active().is_some() {
                    self.enter_hold(by, effects);
                    self.stop_crane(StopReason::ControlReleased, effects);
                }
                Ok(None)
            }
            Action::SetMode { mode } => {
                if !matches!(self.mode, Mode::Manual | Mode::SemiAuto) {
                    return Err(RejectReason::WrongMode { mode: self.mode });
                }
                if !self.crane.is_idle() {
                    return Err(RejectReason::Busy);
                }
                let to = match mode {
                    OperatingMode::Manual => Mode::Manual,
                    OperatingMode::SemiAuto => Mode::SemiAuto,
                };
                self.set_mode(to, by, effects);
                Ok(None)
            }
            Action::Approve {
                candidate,
                edge_epoch,
            } => self.approve(candidate, edge_epoch, &cmd.operator, now, effects),
            Action::Select { track } => {
                if !self.candidates.has_track(track) {
                    return Err(RejectReason::UnknownTrack { track });
                }
                self.choices.selected_track = Some(track);
                self.choices.rejected_tracks.remove(&track);
                effects.event(self.choices.event());
                Ok(None)
            }
            Action::Reject { candidate } => {
                // Its logs are what is rejected (a new frame gives the same log a new
                // candidate id).
                let Some(tracks) = self.candidates.get(candidate).map(|r| r.tracks.clone()) else {
                    return Err(RejectReason::UnknownCandidate { candidate });
                };
                for track in tracks {
                    if self.choices.selected_track == Some(track) {
                        self.choices.selected_track = None;
                    }
                    self.choices.rejected_tracks.insert(track);
                }
                // Track ids only grow: the smallest are the logs seen longest ago.
                while self.choices.rejected_tracks.len() > MAX_ITEMS {
                    self.choices.rejected_tracks.pop_first();
                }
                effects.event(self.choices.event());
                Ok(None)
            }
            Action::Hold => match self.mode {
                Mode::Manual | Mode::SemiAuto => {
                    self.enter_hold(by, effects);
                    self.stop_crane(StopReason::Hold, effects);
                    Ok(None)
                }
                Mode::Hold => Ok(None),
                Mode::EStop => Err(RejectReason::WrongMode { mode: self.mode }),
            },
            Action::Resume => {
                if self.mode != Mode::Hold {
                    return Err(RejectReason::WrongMode { mode: self.mode });
                }
                self.set_mode(self.resume_to, by, effects);
                Ok(None)
            }
            Action::ResetEStop => {
                if self.mode != Mode::EStop {
                    return Err(RejectReason::WrongMode { mode: self.mode });
                }
                self.set_mode(Mode::Manual, by, effects);
                Ok(None)
            }
        }
    }

    /// Control check for every action but `RequestControl` and `EStop`.
    fn check_control(
        &self,
        cmd: &Command,
        operator_epoch: SessionEpoch,
    ) -> Result<(), RejectReason> {
        let holder = self.controller().cloned();
        let token = cmd.control_token.ok_or_else(|| RejectReason::NoControl {
            holder: holder.clone(),
        })?;
        if token.edge_epoch != self.identity.epoch {
            return Err(RejectReason::StaleEpoch {
                expected: self.identity.epoch,
                found: token.edge_epoch,
            });
        }
        match &self.controller {
            Some(c)
                if c.operator == cmd.operator
                    && c.operator_epoch == operator_epoch
                    && c.token == token =>
            {
                Ok(())
            }
            _ => Err(RejectReason::NoControl { holder }),
        }
    }

    fn request_control(
        &mut self,
        operator: &OperatorId,
        operator_epoch: SessionEpoch,
        now: Instant,
        effects: &mut Effects,
    ) -> Verdict {
        if let Some(c) = &mut self.controller {
            if c.operator == *operator && c.operator_epoch == operator_epoch {
                c.last_life = now;
                return Ok(Some(c.token));
            }
            return Err(RejectReason::ControlHeld {
                holder: c.operator.clone(),
            });
        }
        let token = ControlToken {
            edge_epoch: self.identity.epoch,
            nonce: self.rng.random::<u64>(),
        };
        self.clear_choices(effects);
        self.controller = Some(Controller {
            operator: operator.clone(),
            operator_epoch,
            token,
            last_life: now,
            newest_heartbeat_seq: 0,
        });
        effects.event(EdgeEvent::ControlChanged {
            holder: Some(operator.clone()),
        });
        Ok(Some(token))
    }

    fn approve(
        &mut self,
        candidate: CandidateId,
        edge_epoch: SessionEpoch,
        operator: &OperatorId,
        now: Instant,
        effects: &mut Effects,
    ) -> Verdict {
        if edge_epoch != self.identity.epoch {
            return Err(RejectReason::StaleEpoch {
                expected: self.identity.epoch,
                found: edge_epoch,
            });
        }
        if self.mode != Mode::SemiAuto {
            return Err(RejectReason::WrongMode { mode: self.mode });
        }
        if !self.crane.is_idle() {
            return Err(RejectReason::Busy);
        }
        let rec = self
            .candidates
            .usable(candidate, now)
            .map_err(|u| match u {
                Unusable::Unknown => RejectReason::UnknownCandidate { candidate },
                Unusable::Superseded { by } => RejectReason::Superseded { candidate, by },
                Unusable::Expired { age_ms, ttl_ms } => RejectReason::Expired {
                    candidate,
                    age_ms,
                    ttl_ms,
                },
            })?;
        let c = &rec.candidate;
        let order = CraneOrder {
            candidate,
            track_ids: c.track_ids.clone(),
            grip_surface_world_m: c.grip_surface_world_m,
            grip_axis_world_m: c.grip_axis_world_m,
            axis_world: c.axis_world,
            approved_by: operator.clone(),
        };
        self.candidates.mark_used(candidate);
        effects.event(EdgeEvent::GripStarted {
            candidate,
            track_ids: order.track_ids.clone(),
            by: operator.clone(),
        });
        effects.crane.push(CraneDirective::Grip(order.clone()));
        self.crane = CraneState::Pending { order };
        Ok(None)
    }

    fn estop(&mut self, operator: &OperatorId, effects: &mut Effects) {
        if self.mode != Mode::EStop {
            self.set_mode(Mode::EStop, Some(operator.clone()), effects);
        }
        self.stop_crane(StopReason::EStop, effects);
    }

    // ----- heartbeats -----------------------------------------------------------------------

    fn heartbeat(
        &mut self,
        env: &Envelope<OperatorHeartbeat>,
        now: Instant,
    ) -> Result<(), HeartbeatRefused> {
        if env.version != PROTOCOL_VERSION {
            return Err(HeartbeatRefused::Decode(ProtocolError::WrongVersion {
                found: env.version,
                expected: PROTOCOL_VERSION,
            }));
        }
        if let Some(RejectReason::WrongMachine { site, machine }) = self.wrong_machine(&env.header)
        {
            return Err(HeartbeatRefused::WrongMachine { site, machine });
        }
        let hb = &env.body;
        let Some(c) = &mut self.controller else {
            return Err(HeartbeatRefused::NotController {
                operator: hb.operator.clone(),
            });
        };
        if c.operator != hb.operator {
            return Err(HeartbeatRefused::NotController {
                operator: hb.operator.clone(),
            });
        }
        if c.operator_epoch != env.header.epoch {
            return Err(HeartbeatRefused::OtherSession {
                operator: hb.operator.clone(),
            });
        }
        if hb.control_token != Some(c.token) {
            return Err(HeartbeatRefused::WrongToken);
        }
        if env.header.seq <= c.newest_heartbeat_seq {
            return Err(HeartbeatRefused::Old {
                seq: env.header.seq,
                newest_seq: c.newest_heartbeat_seq,
            });
        }
        c.newest_heartbeat_seq = env.header.seq;
        c.last_life = now;
        Ok(())
    }

    // ----- transitions ----------------------------------------------------------------------

    fn set_mode(&mut self, to: Mode, by: Option<OperatorId>, effects: &mut Effects) {
        if self.mode != to {
            effects.event(EdgeEvent::ModeChanged {
                from: self.mode,
                to,
                by,
            });
            self.mode = to;
        }
    }

    /// `Manual` or `SemiAuto` -> `Hold`, remembering where `Resume` returns to.
    fn enter_hold(&mut self, by: Option<OperatorId>, effects: &mut Effects) {
        if matches!(self.mode, Mode::Manual | Mode::SemiAuto) {
            self.resume_to = self.mode;
            self.set_mode(Mode::Hold, by, effects);
        }
    }

    /// Asks the crane to stop the grip it is on, if any (again, if the new reason is an
    /// emergency stop).
    fn stop_crane(&mut self, reason: StopReason, effects: &mut Effects) {
        let order = match &self.crane {
            CraneState::Pending { order } | CraneState::Running { order } => order.clone(),
            CraneState::Stopping {
                order,
                reason: previous,
            } if reason == StopReason::EStop && *previous != StopReason::EStop => order.clone(),
            CraneState::Stopping { .. } | CraneState::Idle => return,
        };
        effects.crane.push(CraneDirective::Stop {
            candidate: order.candidate,
            reason,
        });
        self.crane = CraneState::Stopping { order, reason };
    }
}

fn anonymous_reply(reason: RejectReason) -> CommandReply {
    CommandReply {
        operator: None,
        command_epoch: SessionEpoch(0),
        command_seq: 0,
        outcome: Outcome::Rejected { reason },
    }
}

fn reject_decode(e: &ProtocolError) -> RejectReason {
    match e {
        ProtocolError::WrongVersion { found, expected } => RejectReason::WrongVersion {
            found: *found,
            expected: *expected,
        },
        other => RejectReason::Malformed {
            detail: truncate(&other.to_string(), MAX_DETAIL_LEN),
        },
    }
}

/// At most `max` bytes of `s`, cut at a character boundary.
fn truncate(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_string();
    }
    let mut end = max;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_string()
}

/// A command as people read it in an event: its name and argument.
fn describe(action: &Action) -> String {
    match action {
        Action::SetMode { mode } => format!("SetMode {mode:?}"),
        Action::Approve { candidate, .. } => format!("Approve {candidate}"),
        Action::Select { track } => format!("Select {track}"),
        Action::Reject { candidate } => format!("Reject {candidate}"),
        other => other.name().to_owned(),
    }
}
