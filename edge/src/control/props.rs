//! Property tests: random command sequences from three operator stations (valid and invalid
//! tokens, epochs, sequence numbers with replays and reorders, corrupted payloads), candidates
//! appearing, moving and expiring, heartbeats stopping, the crane reporting, time advancing,
//! checked against invariants and a small reference model of candidate freshness:
//!
//! - (a) a `CraneOrder` only ever comes from a decodable `Approve` naming the edge's epoch, in
//!   `SemiAuto`, from the controlling session with its current token, under a sequence number
//!   never sent before, for a candidate the reference model deems live (published, within its
//!   ttl on the edge clock, not superseded, not used), while the crane is idle;
//! - (b) never two orders for one command, never two orders in one call;
//! - (c) an `EStop` from anyone is accepted and latches `EStop`, with no orders, until a fresh
//!   `ResetEStop` is accepted, and only the controlling session gets one accepted;
//! - (d) a retried command (same bytes, sequence number within the window) gets the identical
//!   reply and no effects;
//! - (e) arbitrary and corrupted bytes never panic and never order a grip unless they decode to a
//!   command that passes (a);
//! - watchdog: a grip is only active while the controlling session showed a sign of life within
//!   the watchdog period.

// The order carries the candidate's numbers verbatim: exact float equality is the point.
#![allow(clippy::float_cmp)]

use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use loggrip_common::protocol::edge_to_operator::{EdgeEvent, GripCandidate, Mode};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command, CommandReply, ControlToken, OperatingMode, Outcome, RejectReason,
};
use loggrip_common::protocol::{CandidateId, SessionEpoch, TrackId, decode};
use proptest::prelude::*;
use proptest::test_runner::{Config, FileFailurePersistence, TestRunner};

use super::replay::SessionKey;
use super::tests::{EDGE_EPOCH, Station, candidate, identity, message};
use super::*;

#[derive(Clone, Debug)]
enum TokenGen {
    Own,
    Absent,
    /// The edge's real current token, whoever sends it.
    Current,
    Forged(u64),
    OldEpoch,
}

#[derive(Clone, Debug)]
enum SeqGen {
    Next,
    Skip(u64),
    /// Resend the k-th latest command of this station byte for byte.
    ReplaySame(usize),
    /// A new command under the sequence number of the k-th latest one.
    ReuseSeq(usize),
    /// A sequence number this far below the current one.
    Old(u64),
}

#[derive(Clone, Debug)]
enum CandSel {
    Recent(usize),
    Unknown(u64),
}

#[derive(Clone, Debug)]
enum ActGen {
    RequestControl,
    ReleaseControl,
    SetMode(bool),
    Approve(CandSel, bool),
    Select(u64),
    Reject(CandSel),
    Hold,
    Resume,
    EStop,
    ResetEStop,
}

#[derive(Clone, Debug)]
struct PubGen {
    track: u64,
    bundle: bool,
    jitter: usize,
    angle: usize,
    ttl: usize,
    /// Republish the k-th most recent id instead of a new one.
    reuse: Option<usize>,
}

#[derive(Clone, Debug)]
enum Step {
    Cmd {
        op: usize,
        act: ActGen,
        token: TokenGen,
        seq: SeqGen,
    },
    Heartbeat {
        op: usize,
        replay: bool,
    },
    Publish(Vec<PubGen>),
    Advance(u64),
    Tick,
    CraneStarted,
    CraneFinished(bool),
    Restart(usize),
    Garbage(Vec<u8>),
    Mutate {
        k: usize,
        at: usize,
        byte: u8,
        truncate: bool,
    },
}

const JITTER_M: [f64; 4] = [0.0, 0.05, 0.3, 1.0];
const ANGLE_DEG: [f64; 3] = [0.0, 4.0, 25.0];
const TTL_MS: [u32; 3] = [300, 2000, 5000];

fn cand_sel() -> impl Strategy<Value = CandSel> {
    prop_oneof![
        8 => (0usize..6).prop_map(CandSel::Recent),
        1 => (0u64..200).prop_map(CandSel::Unknown),
    ]
}

fn act_gen() -> impl Strategy<Value = ActGen> {
    prop_oneof![
        4 => Just(ActGen::RequestControl),
        1 => Just(ActGen::ReleaseControl),
        6 => prop::bool::weighted(0.85).prop_map(ActGen::SetMode),
        12 => (cand_sel(), prop::bool::weighted(0.9)).prop_map(|(c, e)| ActGen::Approve(c, e)),
        1 => (0u64..8).prop_map(ActGen::Select),
        1 => cand_sel().prop_map(ActGen::Reject),
        1 => Just(ActGen::Hold),
        3 => Just(ActGen::Resume),
        1 => Just(ActGen::EStop),
        3 => Just(ActGen::ResetEStop),
    ]
}

fn token_gen() -> impl Strategy<Value = TokenGen> {
    prop_oneof![
        12 => Just(TokenGen::Own),
        1 => Just(TokenGen::Absent),
        1 => Just(TokenGen::Current),
        1 => any::<u64>().prop_map(TokenGen::Forged),
        1 => Just(TokenGen::OldEpoch),
    ]
}

fn seq_gen() -> impl Strategy<Value = SeqGen> {
    prop_oneof![
        14 => Just(SeqGen::Next),
        1 => (2u64..100).prop_map(SeqGen::Skip),
        3 => (0usize..8).prop_map(SeqGen::ReplaySame),
        1 => (0usize..8).prop_map(SeqGen::ReuseSeq),
        1 => (1u64..200).prop_map(SeqGen::Old),
    ]
}

fn pub_gen() -> impl Strategy<Value = PubGen> {
    (
        0u64..4,
        prop::bool::weighted(0.15),
        0usize..JITTER_M.len(),
        0usize..ANGLE_DEG.len(),
        0usize..TTL_MS.len(),
        prop::option::weighted(0.3, 0usize..4),
    )
        .prop_map(|(track, bundle, jitter, angle, ttl, reuse)| PubGen {
            track,
            bundle,
            jitter,
            angle,
            ttl,
            reuse,
        })
}

fn step() -> impl Strategy<Value = Step> {
    prop_oneof![
        36 => (prop_oneof![8 => Just(0usize), 1 => Just(1), 1 => Just(2)], act_gen(), token_gen(), seq_gen())
            .prop_map(|(op, act, token, seq)| Step::Cmd { op, act, token, seq }),
        24 => (0usize..3, prop::bool::weighted(0.1))
            .prop_map(|(op, replay)| Step::Heartbeat { op: if op == 2 { 0 } else { op }, replay }),
        12 => prop::collection::vec(pub_gen(), 0..4).prop_map(Step::Publish),
        24 => prop_oneof![
            12 => 0u64..120,
            3 => 120u64..700,
            1 => 1000u64..7000,
        ].prop_map(Step::Advance),
        6 => Just(Step::Tick),
        6 => Just(Step::CraneStarted),
        9 => prop::bool::ANY.prop_map(Step::CraneFinished),
        1 => (0usize..3).prop_map(Step::Restart),
        3 => prop::collection::vec(any::<u8>(), 0..64).prop_map(Step::Garbage),
        6 => (0usize..8, any::<usize>(), any::<u8>(), prop::bool::weighted(0.2))
            .prop_map(|(k, at, byte, truncate)| Step::Mutate { k, at, byte, truncate }),
    ]
}

/// The reference model's view of one published candidate.
struct RefCandidate {
    first: GripCandidate,
    tracks: Vec<TrackId>,
    first_step: usize,
    last_published: Instant,
    ttl_ms: u32,
}

#[derive(Default, Debug, Clone)]
pub(super) struct Stats {
    pub orders: usize,
    pub accepted: usize,
    pub reasons: HashMap<&'static str, usize>,
    pub retries: usize,
    pub stale_copies: usize,
    pub estops: usize,
    pub watchdog_stops: usize,
    pub steps: usize,
}

struct Harness {
    auth: Authority,
    now: Instant,
    step: usize,
    stations: Vec<Station>,
    next_epoch: u64,
    /// Per station, the bytes of the commands it sent, latest last.
    history: Vec<Vec<Vec<u8>>>,
    last_heartbeat: Vec<Option<Vec<u8>>>,
    /// Every decodable command the edge was given, by (operator, epoch, seq).
    /// Every (session, seq) answered: the command, the reply and when.
    seen: HashMap<(SessionKey, u64), (Command, CommandReply, Instant)>,
    /// Highest sequence number per session the edge recorded (its reply was not a refusal
    /// by the replay window).
    newest_recorded: HashMap<SessionKey, u64>,
    ordered: HashSet<(SessionKey, u64)>,
    published: HashMap<CandidateId, RefCandidate>,
    messages: Vec<(usize, Vec<GripCandidate>)>,
    finished: Vec<(usize, Vec<TrackId>)>,
    approved: HashSet<CandidateId>,
    recent_ids: Vec<CandidateId>,
    next_id: u64,
    latched: bool,
    /// Last sign of life per session: an accepted heartbeat or a command with the then
    /// current token.
    life: HashMap<SessionKey, Instant>,
    stats: Stats,
}

impl Harness {
    fn new() -> Self {
        Self {
            auth: Authority::new(identity(), AuthorityConfig::default(), 7),
            now: Instant::now(),
            step: 0,
            stations: vec![
                Station::new("anna", 101),
                Station::new("bert", 102),
                Station::new("carl.c@cabin-3", 103),
            ],
            next_epoch: 200,
            history: vec![Vec::new(); 3],
            last_heartbeat: vec![None; 3],
            seen: HashMap::new(),
            newest_recorded: HashMap::new(),
            ordered: HashSet::new(),
            published: HashMap::new(),
            messages: Vec::new(),
            finished: Vec::new(),
            approved: HashSet::new(),
            recent_ids: Vec::new(),
            next_id: 1,
            latched: false,
            life: HashMap::new(),
            stats: Stats::default(),
        }
    }

    fn recent(&self, k: usize) -> Option<CandidateId> {
        self.recent_ids.iter().rev().nth(k).copied()
    }

    fn resolve_candidate(&self, sel: &CandSel) -> CandidateId {
        match sel {
            CandSel::Recent(k) => self.recent(*k).unwrap_or(CandidateId(999_999)),
            CandSel::Unknown(id) => CandidateId(1_000_000 + id),
        }
    }

    fn action(&self, act: &ActGen) -> Action {
        match act {
            ActGen::RequestControl => Action::RequestControl,
            ActGen::ReleaseControl => Action::ReleaseControl,
            ActGen::SetMode(semi) => Action::SetMode {
                mode: if *semi {
                    OperatingMode::SemiAuto
                } else {
                    OperatingMode::Manual
                },
            },
            ActGen::Approve(sel, right_epoch) => Action::Approve {
                candidate: self.resolve_candidate(sel),
                edge_epoch: if *right_epoch {
                    EDGE_EPOCH
                } else {
                    SessionEpoch(EDGE_EPOCH.0 + 1)
                },
            },
            ActGen::Select(t) => Action::Select { track: TrackId(*t) },
            ActGen::Reject(sel) => Action::Reject {
                candidate: self.resolve_candidate(sel),
            },
            ActGen::Hold => Action::Hold,
            ActGen::Resume => Action::Resume,
            ActGen::EStop => Action::EStop,
            ActGen::ResetEStop => Action::ResetEStop,
        }
    }

    fn token(&self, op: usize, choice: &TokenGen) -> Option<ControlToken> {
        match choice {
            TokenGen::Own => self.stations[op].token,
            TokenGen::Absent => None,
            TokenGen::Current => self.auth.control_token(),
            TokenGen::Forged(nonce) => Some(ControlToken {
                edge_epoch: EDGE_EPOCH,
                nonce: *nonce,
            }),
            TokenGen::OldEpoch => Some(ControlToken {
                edge_epoch: SessionEpoch(1),
                nonce: 1,
            }),
        }
    }

    fn run(&mut self, step: &Step) -> Result<(), TestCaseError> {
        self.step += 1;
        self.stats.steps += 1;
        match step {
            Step::Cmd {
                op,
                act,
                token,
                seq,
            } => self.cmd(*op, act, token, seq),
            Step::Heartbeat { op, replay } => {
                let bytes = if let (true, Some(b)) = (replay, &self.last_heartbeat[*op]) {
                    b.clone()
                } else {
                    let b = self.stations[*op].heartbeat();
                    self.last_heartbeat[*op] = Some(b.clone());
                    b
                };
                let r = self.auth.handle_heartbeat_bytes(&bytes, self.now);
                if r.verdict.is_ok() {
                    let s = &self.stations[*op];
                    self.life.insert((s.id.clone(), s.epoch), self.now);
                }
                self.effects(&r.effects)?;
                self.check_watchdog()
            }
            Step::Publish(gens) => {
                self.publish(gens);
                self.check_watchdog()
            }
            Step::Advance(ms) => {
                self.now += Duration::from_millis(*ms);
                Ok(())
            }
            Step::Tick => {
                let fx = self.auth.tick(self.now);
                self.effects(&fx)?;
                self.check_watchdog()
            }
            Step::CraneStarted => {
                if let Some(order) = self.auth.crane_state().order().cloned() {
                    let fx = self.auth.grip_started(order.candidate, self.now);
                    prop_assert!(fx.is_ok());
                } else {
                    prop_assert!(self.auth.grip_started(CandidateId(1), self.now).is_err());
                }
                self.check_watchdog()
            }
            Step::CraneFinished(lifted) => self.crane_finished(*lifted),
            Step::Restart(op) => {
                self.next_epoch += 1;
                let s = &mut self.stations[*op];
                s.epoch = SessionEpoch(self.next_epoch);
                s.seq = 0;
                s.token = None;
                self.history[*op].clear();
                self.last_heartbeat[*op] = None;
                Ok(())
            }
            Step::Garbage(bytes) => self.deliver(None, bytes),
            Step::Mutate {
                k,
                at,
                byte,
                truncate,
            } => {
                let Some(mut bytes) = self.history[0].iter().rev().nth(*k).cloned() else {
                    return Ok(());
                };
                if bytes.is_empty() {
                    return Ok(());
                }
                let i = at % bytes.len();
                if *truncate {
                    bytes.truncate(i);
                } else {
                    bytes[i] ^= byte | 1;
                }
                self.deliver(None, &bytes)
            }
        }
    }

    fn crane_finished(&mut self, lifted: bool) -> Result<(), TestCaseError> {
        if let Some(order) = self.auth.crane_state().order().cloned() {
            let result = if lifted {
                GripResult::Done { logs_lifted: 1 }
            } else {
                GripResult::Failed {
                    reason: "missed".into(),
                }
            };
            let fx = self.auth.grip_finished(order.candidate, result, self.now);
            prop_assert!(fx.is_ok());
            self.finished.push((self.step, order.track_ids.clone()));
            prop_assert!(self.auth.crane_state().is_idle());
        } else {
            let fx = self.auth.grip_finished(
                CandidateId(1),
                GripResult::Done { logs_lifted: 1 },
                self.now,
            );
            prop_assert!(fx.is_err());
        }
        self.check_watchdog()
    }

    fn cmd(
        &mut self,
        op: usize,
        act: &ActGen,
        token: &TokenGen,
        seq: &SeqGen,
    ) -> Result<(), TestCaseError> {
        let action = self.action(act);
        let token = self.token(op, token);
        let bytes = match seq {
            SeqGen::Next => self.stations[op].command_with(token, action),
            SeqGen::Skip(n) => {
                self.stations[op].seq += n - 1;
                self.stations[op].command_with(token, action)
            }
            SeqGen::ReplaySame(k) => match self.history[op].iter().rev().nth(*k) {
                Some(b) => b.clone(),
                None => return Ok(()),
            },
            SeqGen::ReuseSeq(k) => {
                let Some(old) = self.history[op].iter().rev().nth(*k) else {
                    return Ok(());
                };
                let Ok(env) = decode::<Command>(old) else {
                    return Ok(());
                };
                self.stations[op].command_at(env.header.seq, token, action)
            }
            SeqGen::Old(back) => {
                let s = self.stations[op].seq.saturating_sub(*back).max(1);
                self.stations[op].command_at(s, token, action)
            }
        };
        if !matches!(seq, SeqGen::ReplaySame(_)) {
            self.history[op].push(bytes.clone());
        }
        self.deliver(Some(op), &bytes)
    }

    /// Sends one payload and checks every invariant about its answer.
    // One delivery with all its invariants together, in the order the module doc states them.
    #[allow(clippy::too_many_lines)]
    fn deliver(&mut self, op: Option<usize>, bytes: &[u8]) -> Result<(), TestCaseError> {
        let mode_before = self.auth.mode();
        let controller_before = self
            .auth
            .controller_session()
            .map(|c| (c.operator.clone(), c.operator_epoch));
        let token_before = self.auth.control_token();
        let crane_idle_before = self.auth.crane_state().is_idle();
        let decoded = decode::<Command>(bytes).ok();

        let r = self.auth.handle_command_bytes(bytes, self.now);
        self.effects(&r.effects)?;
        let orders: Vec<&CraneOrder> = r
            .effects
            .crane
            .iter()
            .filter_map(|d| match d {
                CraneDirective::Grip(o) => Some(o),
                CraneDirective::Stop { .. } => None,
            })
            .collect();
        // (b) at most one order per call.
        prop_assert!(orders.len() <= 1);
        match &r.reply.outcome {
            Outcome::Accepted { .. } => self.stats.accepted += 1,
            Outcome::Rejected { reason } => {
                *self.stats.reasons.entry(reason.name()).or_default() += 1;
                prop_assert!(orders.is_empty());
            }
        }

        let Some(env) = decoded else {
            // (e) undecodable bytes: refused, nothing happens. (Random bytes with the signed
            // kind byte carry a key and signature that do not verify: `NotAuthorized`.)
            prop_assert!(orders.is_empty());
            let refused = matches!(
                r.reply.outcome,
                Outcome::Rejected {
                    reason: RejectReason::Malformed { .. }
                        | RejectReason::WrongVersion { .. }
                        | RejectReason::NotAuthorized { .. }
                }
            );
            prop_assert!(refused, "undecodable bytes answered {:?}", r.reply.outcome);
            prop_assert_eq!(r.reply.operator, None);
            return self.check_watchdog();
        };
        let session: SessionKey = (env.body.operator.clone(), env.header.epoch);
        let key = (session.clone(), env.header.seq);
        let addressed = env.header.site == self.auth.identity().site
            && env.header.machine == self.auth.identity().machine;
        let previous = self.seen.get(&key).cloned();
        let retry_window = self.auth.config().retry_window;
        let is_retry = previous.as_ref().is_some_and(|(c, _, at)| {
            *c == env.body && self.now.saturating_duration_since(*at) <= retry_window
        });
        // The same bytes after the retry period: a replay from a capture.
        let stale_copy = !is_retry && previous.as_ref().is_some_and(|(c, _, _)| *c == env.body);

        // (d) a retry within the window gets the identical reply and does nothing.
        if let Some((_, first_reply, _)) = previous.as_ref().filter(|_| is_retry) {
            let newest = self.newest_recorded.get(&session).copied().unwrap_or(0);
            let first_recorded = !matches!(
                first_reply.outcome,
                Outcome::Rejected {
                    reason: RejectReason::OutOfOrder { .. }
                        | RejectReason::Replayed { .. }
                        | RejectReason::WrongMachine { .. }
                        | RejectReason::WrongVersion { .. }
                }
            );
            if addressed && first_recorded && env.header.seq + REPLAY_WINDOW > newest {
                self.stats.retries += 1;
                prop_assert_eq!(&r.reply, first_reply);
                // Nothing executed: no order, no event of the command (the timers may still
                // have fired in the same call).
                prop_assert!(orders.is_empty());
                let executed = r.effects.events.iter().any(|e| {
                    matches!(
                        e,
                        EdgeEvent::CommandRejected { .. }
                            | EdgeEvent::GripStarted { .. }
                            | EdgeEvent::ControlChanged { holder: Some(_) }
                    )
                });
                prop_assert!(!executed, "a retry had effects: {:?}", r.effects);
            }
        }

        // (a) an order only from a fresh, valid Approve of a live candidate.
        if let Some(order) = orders.first() {
            self.stats.orders += 1;
            let Action::Approve {
                candidate,
                edge_epoch,
            } = env.body.action
            else {
                return Err(TestCaseError::fail(format!(
                    "order from {:?}",
                    env.body.action
                )));
            };
            prop_assert_eq!(edge_epoch, EDGE_EPOCH);
            prop_assert_eq!(mode_before, Mode::SemiAuto);
            prop_assert_eq!(controller_before.as_ref(), Some(&session));
            prop_assert!(token_before.is_some());
            prop_assert_eq!(env.body.control_token, token_before);
            prop_assert!(crane_idle_before);
            prop_assert!(!self.latched);
            prop_assert!(
                previous.is_none(),
                "order from a sequence number seen before"
            );
            prop_assert!(addressed);
            // (b) never two orders for one command.
            prop_assert!(self.ordered.insert(key.clone()));
            prop_assert_eq!(order.candidate, candidate);
            prop_assert!(self.reference_live(candidate), "order for a dead candidate");
            let first = &self.published[&candidate].first;
            prop_assert_eq!(order.grip_surface_world_m, first.grip_surface_world_m);
            prop_assert_eq!(&order.track_ids, &first.track_ids);
            prop_assert_eq!(&order.approved_by, &env.body.operator);
            self.approved.insert(candidate);
        }

        // (c) EStop from anyone is accepted and latches.
        if addressed && env.body.action == Action::EStop {
            self.stats.estops += 1;
            prop_assert!(
                matches!(
                    r.reply.outcome,
                    Outcome::Accepted {
                        mode: Mode::EStop,
                        ..
                    }
                ),
                "EStop answered {:?}",
                r.reply.outcome
            );
            if !is_retry {
                self.latched = true;
            }
        }
        let accepted = matches!(r.reply.outcome, Outcome::Accepted { .. });
        if accepted && env.body.action == Action::ResetEStop && !is_retry {
            prop_assert_eq!(mode_before, Mode::EStop);
            prop_assert_eq!(controller_before.as_ref(), Some(&session));
            self.latched = false;
        }
        if self.latched {
            prop_assert_eq!(self.auth.mode(), Mode::EStop);
        }
        if accepted && !is_retry {
            if let Outcome::Accepted { mode, .. } = r.reply.outcome {
                prop_assert_eq!(mode, self.auth.mode());
            }
            if matches!(env.body.action, Action::Hold | Action::EStop) {
                prop_assert!(self.auth.crane_state().active().is_none());
                prop_assert!(self.auth.motion_permitted(self.now).is_none());
            }
        }
        let recorded = addressed
            && !matches!(
                r.reply.outcome,
                Outcome::Rejected {
                    reason: RejectReason::OutOfOrder { .. }
                        | RejectReason::Replayed { .. }
                        | RejectReason::WrongVersion { .. }
                }
            );

        // Bookkeeping: a sign of life, the token a station now holds, what was seen.
        if env.body.control_token.is_some()
            && env.body.control_token == token_before
            && controller_before.as_ref() == Some(&session)
            && addressed
            && previous.is_none()
        {
            self.life.insert(session.clone(), self.now);
        }
        if let (
            Some(op),
            Action::RequestControl,
            Outcome::Accepted {
                control_token: Some(t),
                ..
            },
        ) = (op, &env.body.action, &r.reply.outcome)
        {
            let s = &self.stations[op];
            if s.id == env.body.operator && s.epoch == env.header.epoch {
                self.stations[op].token = Some(*t);
            }
            if !is_retry {
                self.life.insert(session.clone(), self.now);
            }
        }
        // (f) a captured command sent again after the retry period is refused (EStop excepted:
        // it always stops).
        if stale_copy && addressed && env.body.action != Action::EStop {
            self.stats.stale_copies += 1;
            prop_assert!(
                matches!(
                    r.reply.outcome,
                    Outcome::Rejected {
                        reason: RejectReason::Replayed { .. } | RejectReason::OutOfOrder { .. }
                    }
                ),
                "a stale copy answered {:?}",
                r.reply.outcome
            );
        }
        if previous.is_none() {
            self.seen
                .insert(key, (env.body.clone(), r.reply.clone(), self.now));
        }
        if recorded {
            let e = self.newest_recorded.entry(session).or_default();
            *e = (*e).max(env.header.seq);
        }
        self.check_watchdog()
    }

    fn effects(&mut self, fx: &Effects) -> Result<(), TestCaseError> {
        for d in &fx.crane {
            if let CraneDirective::Stop {
                reason: StopReason::Watchdog,
                ..
            } = d
            {
                self.stats.watchdog_stops += 1;
            }
        }
        if self.latched {
            prop_assert!(fx.order().is_none());
        }
        Ok(())
    }

    /// After any entry point ran its timers: an active grip has a live controller.
    fn check_watchdog(&self) -> Result<(), TestCaseError> {
        if self.auth.crane_state().active().is_some() {
            prop_assert_eq!(self.auth.mode(), Mode::SemiAuto);
            let c = self.auth.controller_session();
            prop_assert!(c.is_some(), "grip active without a controller");
            let Some(c) = c else { return Ok(()) };
            let life = self.life.get(&(c.operator.clone(), c.operator_epoch));
            prop_assert!(
                life.is_some_and(
                    |t| self.now.saturating_duration_since(*t) < self.auth.config().watchdog
                ),
                "grip active without a sign of life within the watchdog"
            );
        }
        Ok(())
    }

    fn publish(&mut self, gens: &[PubGen]) {
        let mut cands = Vec::new();
        for g in gens {
            let id = match g.reuse.and_then(|k| self.recent(k)) {
                Some(id)
                    if self.published.get(&id).is_some_and(|p| {
                        self.now.saturating_duration_since(p.last_published)
                            < Duration::from_secs(2)
                    }) =>
                {
                    id
                }
                _ => {
                    self.next_id += 1;
                    CandidateId(self.next_id)
                }
            };
            if cands.iter().any(|c: &GripCandidate| c.id == id) {
                continue;
            }
            let tracks: Vec<u64> = if g.bundle {
                vec![g.track, g.track + 1]
            } else {
                vec![g.track]
            };
            let base = g.track as f64 * 3.0 + if g.bundle { 1.5 } else { 0.0 };
            let a = ANGLE_DEG[g.angle].to_radians();
            let mut c = candidate(
                id.0,
                &tracks,
                base + JITTER_M[g.jitter],
                [a.sin(), a.cos(), 0.0],
            );
            c.ttl_ms = self
                .published
                .get(&id)
                .map_or(TTL_MS[g.ttl], |p| p.first.ttl_ms);
            cands.push(c);
        }
        let fx = self
            .auth
            .update_candidates(&message(cands.clone()), self.now);
        let _ = fx;
        for c in &cands {
            if let Some(p) = self.published.get_mut(&c.id) {
                if within(&p.first, c) {
                    p.last_published = self.now;
                }
            } else {
                let mut tracks = c.track_ids.clone();
                tracks.sort_unstable();
                self.published.insert(
                    c.id,
                    RefCandidate {
                        first: c.clone(),
                        tracks,
                        first_step: self.step,
                        last_published: self.now,
                        ttl_ms: c.ttl_ms,
                    },
                );
                self.recent_ids.push(c.id);
            }
        }
        self.messages.push((self.step, cands));
    }

    /// The reference model: may `id` be approved now?
    fn reference_live(&self, id: CandidateId) -> bool {
        let Some(p) = self.published.get(&id) else {
            return false;
        };
        if self.approved.contains(&id) {
            return false;
        }
        let age = self.now.saturating_duration_since(p.last_published);
        if age > Duration::from_millis(u64::from(p.ttl_ms.min(2000))) {
            return false;
        }
        let used = self
            .finished
            .iter()
            .any(|(s, tracks)| *s > p.first_step && tracks.iter().any(|t| p.tracks.contains(t)));
        if used {
            return false;
        }
        let superseded = self.messages.iter().any(|(s, cands)| {
            if *s <= p.first_step {
                return false;
            }
            let group: Vec<&GripCandidate> = cands
                .iter()
                .filter(|c| {
                    let mut t = c.track_ids.clone();
                    t.sort_unstable();
                    t == p.tracks
                })
                .collect();
            !group.is_empty() && !group.iter().any(|c| within(&p.first, c))
        });
        !superseded
    }
}

fn within(a: &GripCandidate, b: &GripCandidate) -> bool {
    let d: f64 = (0..3)
        .map(|i| (a.grip_surface_world_m[i] - b.grip_surface_world_m[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    let dot: f64 = (0..3).map(|i| a.axis_world[i] * b.axis_world[i]).sum();
    d <= 0.15 && dot.abs().min(1.0).acos() <= 10_f64.to_radians()
}

fn run_sequence(steps: &[Step]) -> Result<Stats, TestCaseError> {
    let mut h = Harness::new();
    for s in steps {
        h.run(s)?;
    }
    Ok(h.stats)
}

fn ready_prefix() -> Vec<Step> {
    let cmd = |act| Step::Cmd {
        op: 0,
        act,
        token: TokenGen::Own,
        seq: SeqGen::Next,
    };
    vec![
        cmd(ActGen::RequestControl),
        cmd(ActGen::SetMode(true)),
        Step::Publish(vec![
            PubGen {
                track: 0,
                bundle: false,
                jitter: 0,
                angle: 0,
                ttl: 1,
                reuse: None,
            },
            PubGen {
                track: 1,
                bundle: false,
                jitter: 0,
                angle: 0,
                ttl: 1,
                reuse: None,
            },
        ]),
    ]
}

/// Random steps; half of them after a prefix that makes anna the controller in `SemiAuto` with
/// candidates out, so that approvals often succeed.
fn sequence() -> impl Strategy<Value = Vec<Step>> {
    (prop::bool::ANY, prop::collection::vec(step(), 1..200)).prop_map(|(ready, rest)| {
        if ready {
            ready_prefix().into_iter().chain(rest).collect()
        } else {
            rest
        }
    })
}

proptest! {
    // Failing seeds are kept next to this file (cargo runs tests from the crate root).
    #![proptest_config(ProptestConfig {
        // 512 by default; `PROPTEST_CASES` raises it (as for every other proptest).
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(512),
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(
            "src/control/proptest-regressions.txt",
        ))),
        ..ProptestConfig::default()
    })]

    #[test]
    fn random_command_sequences_keep_every_invariant(steps in sequence()) {
        run_sequence(&steps)?;
    }

    #[test]
    fn arbitrary_bytes_never_panic_nor_move_the_crane(
        payloads in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..300), 1..20)
    ) {
        let mut h = Harness::new();
        for step in ready_prefix() {
            h.run(&step)?;
        }
        for p in &payloads {
            let r = h.auth.handle_command_bytes(p, h.now);
            prop_assert!(r.effects.order().is_none());
            let hb = h.auth.handle_heartbeat_bytes(p, h.now);
            prop_assert!(hb.effects.order().is_none());
        }
    }
}

/// Runs a fixed, seeded batch of sequences and checks that they exercise what the invariants
/// are about (orders, every reachable reject reason, retries, `EStop`s, watchdog stops); prints
/// the figures.
#[test]
fn random_sequences_cover_the_interesting_paths() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::{RngAlgorithm, TestRng};

    let mut runner = TestRunner::new_with_rng(
        Config::default(),
        TestRng::from_seed(RngAlgorithm::ChaCha, &[7; 32]),
    );
    let strategy = sequence();
    let mut total = Stats::default();
    for _ in 0..300 {
        let steps = strategy.new_tree(&mut runner).unwrap().current();
        let s = run_sequence(&steps).unwrap();
        total.orders += s.orders;
        total.accepted += s.accepted;
        total.retries += s.retries;
        total.stale_copies += s.stale_copies;
        total.estops += s.estops;
        total.watchdog_stops += s.watchdog_stops;
        total.steps += s.steps;
        for (k, v) in s.reasons {
            *total.reasons.entry(k).or_default() += v;
        }
    }
    let mut reasons: Vec<_> = total.reasons.iter().collect();
    reasons.sort();
    println!(
        "300 sequences, {} steps: {} orders, {} accepted, {} retries checked, {} stale copies refused, {} EStops, {} watchdog stops; rejections {reasons:?}",
        total.steps,
        total.orders,
        total.accepted,
        total.retries,
        total.stale_copies,
        total.estops,
        total.watchdog_stops
    );
    assert!(total.orders >= 50, "{total:?}");
    assert!(total.retries >= 50, "{total:?}");
    assert!(total.stale_copies >= 5, "{total:?}");
    assert!(total.watchdog_stops >= 5, "{total:?}");
    for reason in [
        "Malformed",
        "StaleEpoch",
        "Replayed",
        "OutOfOrder",
        "NoControl",
        "ControlHeld",
        "WrongMode",
        "UnknownCandidate",
        "Superseded",
        "Expired",
        "UnknownTrack",
        "Busy",
        "WrongMachine",
    ] {
        assert!(
            total.reasons.contains_key(reason),
            "{reason} never seen: {total:?}"
        );
    }
}
