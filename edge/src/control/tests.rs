//! Unit tests: every transition of the state machine and every `RejectReason` the edge gives.

// The order carries the candidate's numbers verbatim: exact float equality is the point.
#![allow(clippy::float_cmp)]

use std::time::{Duration, Instant};

use loggrip_common::protocol::edge_to_operator::{
    EdgeEvent, GraspClass, GraspConditions, GraspVerdict, GripCandidate, GripCandidates,
    GripMethod, Mode,
};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command, CommandReply, ControlToken, OperatingMode, OperatorHeartbeat, Outcome,
    RejectReason,
};
use loggrip_common::protocol::{
    CandidateId, Envelope, Header, MachineId, OperatorId, PROTOCOL_VERSION, SessionEpoch, SiteId,
    TrackId, encode,
};

use super::*;
use crate::crane::{Crane, CraneReport};
use crate::sim::source::FrameSource;

pub(super) const EDGE_EPOCH: SessionEpoch = SessionEpoch(0xED6E);

pub(super) fn identity() -> EdgeIdentity {
    EdgeIdentity {
        site: SiteId::new("site").unwrap(),
        machine: MachineId::new("m1").unwrap(),
        epoch: EDGE_EPOCH,
    }
}

/// One operator station: its id, epoch, sequence counter and the token it believes it holds.
#[derive(Clone, Debug)]
pub(super) struct Station {
    pub id: OperatorId,
    pub epoch: SessionEpoch,
    pub seq: u64,
    pub token: Option<ControlToken>,
    pub site: SiteId,
    pub machine: MachineId,
}

impl Station {
    pub fn new(name: &str, epoch: u64) -> Self {
        let id = identity();
        Self {
            id: OperatorId::new(name).unwrap(),
            epoch: SessionEpoch(epoch),
            seq: 0,
            token: None,
            site: id.site,
            machine: id.machine,
        }
    }

    fn header(&mut self) -> Header {
        self.seq += 1;
        Header {
            site: self.site.clone(),
            machine: self.machine.clone(),
            epoch: self.epoch,
            seq: self.seq,
            sent_at_ns: 0,
        }
    }

    pub fn command_with(&mut self, token: Option<ControlToken>, action: Action) -> Vec<u8> {
        self.seq += 1;
        self.command_at(self.seq, token, action)
    }

    /// A command under an explicit sequence number; the counter does not move.
    pub fn command_at(&self, seq: u64, token: Option<ControlToken>, action: Action) -> Vec<u8> {
        let header = Header {
            site: self.site.clone(),
            machine: self.machine.clone(),
            epoch: self.epoch,
            seq,
            sent_at_ns: 0,
        };
        encode(&Envelope {
            version: PROTOCOL_VERSION,
            header,
            body: Command {
                operator: self.id.clone(),
                control_token: token,
                action,
            },
        })
        .unwrap()
    }

    pub fn command(&mut self, action: Action) -> Vec<u8> {
        self.command_with(self.token, action)
    }

    pub fn heartbeat(&mut self) -> Vec<u8> {
        let header = self.header();
        encode(&Envelope {
            version: PROTOCOL_VERSION,
            header,
            body: OperatorHeartbeat {
                operator: self.id.clone(),
                control_token: self.token,
            },
        })
        .unwrap()
    }
}

pub(super) fn candidate(id: u64, tracks: &[u64], x_m: f64, axis: [f64; 3]) -> GripCandidate {
    GripCandidate {
        id: CandidateId(id),
        track_ids: tracks.iter().map(|t| TrackId(*t)).collect(),
        method: GripMethod::Paper,
        grip_surface_world_m: [x_m, 1.0, 0.3],
        grip_axis_world_m: None,
        axis_world: axis,
        range_m: 3.0,
        grasp: GraspVerdict {
            verdict: GraspClass::Graspable,
            conditions: GraspConditions::default(),
            probability: None,
        },
        uncertainty: None,
        ttl_ms: 2000,
    }
}

pub(super) const Y: [f64; 3] = [0.0, 1.0, 0.0];

pub(super) fn message(candidates: Vec<GripCandidate>) -> GripCandidates {
    GripCandidates {
        frame_id: 1,
        capture_time_ns: 0,
        proposed: candidates.first().map(|c| c.id),
        candidates,
    }
}

/// An authority with a clock.
struct Rig {
    auth: Authority,
    now: Instant,
}

impl Rig {
    fn new() -> Self {
        Self::with(AuthorityConfig::default())
    }

    fn with(config: AuthorityConfig) -> Self {
        Self {
            auth: Authority::new(identity(), config, 42),
            now: Instant::now(),
        }
    }

    fn advance_ms(&mut self, ms: u64) {
        self.now += Duration::from_millis(ms);
    }

    fn send(&mut self, bytes: &[u8]) -> CommandResponse {
        self.auth.handle_command_bytes(bytes, self.now)
    }

    fn act(&mut self, station: &mut Station, action: Action) -> CommandResponse {
        let bytes = station.command(action);
        self.send(&bytes)
    }

    /// `station` takes control and keeps the token.
    fn take_control(&mut self, station: &mut Station) {
        let r = self.act(station, Action::RequestControl);
        match r.reply.outcome {
            Outcome::Accepted {
                control_token: Some(t),
                ..
            } => station.token = Some(t),
            other => panic!("control refused: {other:?}"),
        }
    }

    fn publish(&mut self, candidates: Vec<GripCandidate>) {
        let fx = self.auth.update_candidates(&message(candidates), self.now);
        assert_eq!(fx, Effects::default());
    }

    /// `station` in control, `SemiAuto`, candidate 1 on track 1 published.
    fn ready() -> (Self, Station) {
        let mut rig = Self::new();
        let mut anna = Station::new("anna", 1);
        rig.take_control(&mut anna);
        accepted(&rig.act(
            &mut anna,
            Action::SetMode {
                mode: OperatingMode::SemiAuto,
            },
        ));
        rig.publish(vec![candidate(1, &[1], 0.0, Y)]);
        (rig, anna)
    }
}

fn approve(id: u64) -> Action {
    Action::Approve {
        candidate: CandidateId(id),
        edge_epoch: EDGE_EPOCH,
    }
}

#[track_caller]
fn accepted(r: &CommandResponse) -> Mode {
    match &r.reply.outcome {
        Outcome::Accepted { mode, .. } => *mode,
        Outcome::Rejected { reason } => panic!("rejected: {reason}"),
    }
}

#[track_caller]
fn rejected(r: &CommandResponse) -> RejectReason {
    match &r.reply.outcome {
        Outcome::Rejected { reason } => {
            assert!(
                r.effects.order().is_none(),
                "a rejected command ordered a grip"
            );
            reason.clone()
        }
        Outcome::Accepted { .. } => panic!("accepted: {r:?}"),
    }
}

#[test]
fn starts_in_manual_without_controller() {
    let rig = Rig::new();
    assert_eq!(rig.auth.mode(), Mode::Manual);
    assert_eq!(rig.auth.controller(), None);
    assert!(rig.auth.crane_state().is_idle());
}

#[test]
fn control_is_granted_once_bound_to_the_edge_epoch() {
    let mut rig = Rig::new();
    let mut anna = Station::new("anna", 1);
    let mut bert = Station::new("bert", 2);
    let r = rig.act(&mut anna, Action::RequestControl);
    let Outcome::Accepted {
        mode: Mode::Manual,
        control_token: Some(token),
    } = r.reply.outcome
    else {
        panic!("{r:?}")
    };
    assert_eq!(token.edge_epoch, EDGE_EPOCH);
    assert_eq!(
        r.effects.events,
        vec![
            EdgeEvent::CommandAccepted {
                operator: anna.id.clone(),
                command: "RequestControl".into(),
                mode: Mode::Manual,
            },
            EdgeEvent::ControlChanged {
                holder: Some(anna.id.clone())
            }
        ]
    );
    assert_eq!(
        r.reply,
        CommandReply {
            operator: Some(anna.id.clone()),
            command_epoch: anna.epoch,
            command_seq: 1,
            outcome: r.reply.outcome.clone(),
        }
    );
    assert_eq!(
        rejected(&rig.act(&mut bert, Action::RequestControl)),
        RejectReason::ControlHeld {
            holder: anna.id.clone()
        }
    );
    // Asking again from the same session returns the same token.
    let again = rig.act(&mut anna, Action::RequestControl);
    assert!(matches!(
        again.reply.outcome,
        Outcome::Accepted { control_token: Some(t), .. } if t == token
    ));
    // Another session (restarted station) of the same operator does not get it.
    let mut anna2 = Station::new("anna", 99);
    assert_eq!(
        rejected(&rig.act(&mut anna2, Action::RequestControl)),
        RejectReason::ControlHeld {
            holder: anna.id.clone()
        }
    );
}

#[test]
fn observers_get_no_control_and_stolen_tokens_do_not_help() {
    let (mut rig, anna) = Rig::ready();
    let mut bert = Station::new("bert", 2);
    assert_eq!(
        rejected(&rig.act(&mut bert, approve(1))),
        RejectReason::NoControl {
            holder: Some(anna.id.clone())
        }
    );
    // Bert copies Anna's token: still not his control.
    bert.token = anna.token;
    assert_eq!(
        rejected(&rig.act(&mut bert, Action::Hold)),
        RejectReason::NoControl {
            holder: Some(anna.id.clone())
        }
    );
    // Anna's id and token from another operator epoch: not the controlling session.
    let mut anna2 = Station::new("anna", 77);
    anna2.token = anna.token;
    assert_eq!(
        rejected(&rig.act(&mut anna2, approve(1))),
        RejectReason::NoControl {
            holder: Some(anna.id.clone())
        }
    );
    // A token with a wrong nonce.
    let mut anna_forged = anna.clone();
    anna_forged.seq = 100;
    anna_forged.token = anna.token.map(|t| ControlToken {
        nonce: t.nonce ^ 1,
        ..t
    });
    assert_eq!(
        rejected(&rig.act(&mut anna_forged, approve(1))),
        RejectReason::NoControl {
            holder: Some(anna.id.clone())
        }
    );
    assert_eq!(rig.auth.mode(), Mode::SemiAuto);
    assert!(rig.auth.crane_state().is_idle());
}

#[test]
fn no_control_without_anyone_holding_it() {
    let mut rig = Rig::new();
    let mut anna = Station::new("anna", 1);
    assert_eq!(
        rejected(&rig.act(
            &mut anna,
            Action::SetMode {
                mode: OperatingMode::SemiAuto
            }
        )),
        RejectReason::NoControl { holder: None }
    );
}

#[test]
fn approve_in_semiauto_orders_exactly_that_grip() {
    let (mut rig, mut anna) = Rig::ready();
    let r = rig.act(&mut anna, approve(1));
    assert_eq!(accepted(&r), Mode::SemiAuto);
    let order = r.effects.order().expect("an order").clone();
    assert_eq!(order.candidate, CandidateId(1));
    assert_eq!(order.track_ids, vec![TrackId(1)]);
    assert_eq!(order.grip_surface_world_m, [0.0, 1.0, 0.3]);
    assert_eq!(order.approved_by, anna.id);
    assert_eq!(
        r.effects.events,
        vec![
            EdgeEvent::CommandAccepted {
                operator: anna.id.clone(),
                command: "Approve C1".into(),
                mode: Mode::SemiAuto,
            },
            EdgeEvent::GripStarted {
                candidate: CandidateId(1),
                track_ids: vec![TrackId(1)],
                by: anna.id.clone(),
            }
        ]
    );
    assert_eq!(
        rig.auth.crane_state(),
        &CraneState::Pending {
            order: order.clone()
        }
    );
    assert_eq!(rig.auth.motion_permitted(rig.now), Some(&order));
    rig.auth.grip_started(CandidateId(1), rig.now).unwrap();
    assert!(matches!(rig.auth.crane_state(), CraneState::Running { .. }));
    let fx = rig
        .auth
        .grip_finished(CandidateId(1), GripResult::Done { logs_lifted: 1 }, rig.now)
        .unwrap();
    assert_eq!(
        fx.events,
        vec![EdgeEvent::GripDone {
            candidate: CandidateId(1),
            logs_lifted: 1
        }]
    );
    assert!(rig.auth.crane_state().is_idle());
    // Used up: approving it again is refused.
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(1))),
        RejectReason::Superseded {
            candidate: CandidateId(1),
            by: None
        }
    );
}

#[test]
fn approve_is_wrong_mode_outside_semiauto() {
    let mut rig = Rig::new();
    let mut anna = Station::new("anna", 1);
    rig.take_control(&mut anna);
    rig.publish(vec![candidate(1, &[1], 0.0, Y)]);
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(1))),
        RejectReason::WrongMode { mode: Mode::Manual }
    );
    accepted(&rig.act(&mut anna, Action::Hold));
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(1))),
        RejectReason::WrongMode { mode: Mode::Hold }
    );
}

#[test]
fn malformed_and_wrong_version_payloads() {
    let mut rig = Rig::new();
    for bytes in [&b""[..], &[1, 5, 0xff, 0xff][..], &[1][..], &[1, 3, 0][..]] {
        let r = rig.send(bytes);
        assert!(
            matches!(rejected(&r), RejectReason::Malformed { .. }),
            "{bytes:?}"
        );
        assert_eq!(r.reply.operator, None);
        assert!(r.effects.events.is_empty());
    }
    let mut anna = Station::new("anna", 1);
    let mut bytes = anna.command(Action::EStop);
    bytes[0] = 2; // version 2 (varint, one byte)
    assert_eq!(
        rejected(&rig.send(&bytes)),
        RejectReason::WrongVersion {
            found: 2,
            expected: PROTOCOL_VERSION
        }
    );
    assert_eq!(rig.auth.mode(), Mode::Manual);
}

#[test]
fn wrong_machine_is_refused_before_anything_else() {
    let mut rig = Rig::new();
    let mut anna = Station::new("anna", 1);
    anna.machine = MachineId::new("m2").unwrap();
    let r = rig.act(&mut anna, Action::EStop);
    assert_eq!(
        rejected(&r),
        RejectReason::WrongMachine {
            site: "site".into(),
            machine: "m2".into()
        }
    );
    assert_eq!(rig.auth.mode(), Mode::Manual);
    // The replay window was not touched: the same seq, correctly addressed, is fresh.
    anna.machine = identity().machine;
    anna.seq = 0;
    accepted(&rig.act(&mut anna, Action::EStop));
}

#[test]
fn stale_epoch_for_old_tokens_and_old_approvals() {
    let (mut rig, mut anna) = Rig::ready();
    let old = ControlToken {
        edge_epoch: SessionEpoch(1),
        nonce: 5,
    };
    let bytes = anna.command_with(Some(old), Action::Hold);
    assert_eq!(
        rejected(&rig.send(&bytes)),
        RejectReason::StaleEpoch {
            expected: EDGE_EPOCH,
            found: SessionEpoch(1)
        }
    );
    assert_eq!(
        rejected(&rig.act(
            &mut anna,
            Action::Approve {
                candidate: CandidateId(1),
                edge_epoch: SessionEpoch(3)
            }
        )),
        RejectReason::StaleEpoch {
            expected: EDGE_EPOCH,
            found: SessionEpoch(3)
        }
    );
}

#[test]
fn a_retry_gets_the_identical_reply_and_is_not_executed_twice() {
    let (mut rig, mut anna) = Rig::ready();
    let bytes = anna.command(approve(1));
    let first = rig.send(&bytes);
    assert!(first.effects.order().is_some());
    rig.auth
        .grip_finished(CandidateId(1), GripResult::Done { logs_lifted: 1 }, rig.now)
        .unwrap();
    rig.publish(vec![candidate(2, &[2], 3.0, Y)]);
    let again = rig.send(&bytes);
    assert_eq!(again.reply, first.reply);
    assert_eq!(again.effects, Effects::default());
    assert!(rig.auth.crane_state().is_idle());

    // A rejected command stays rejected on retry, even once it would pass.
    let bytes = anna.command(approve(3));
    let first = rig.send(&bytes);
    assert_eq!(
        rejected(&first),
        RejectReason::UnknownCandidate {
            candidate: CandidateId(3)
        }
    );
    rig.publish(vec![candidate(3, &[3], 6.0, Y)]);
    let again = rig.send(&bytes);
    assert_eq!(again.reply, first.reply);
    assert!(again.effects.events.is_empty());
}

#[test]
fn a_captured_command_sent_again_after_the_retry_period_is_refused() {
    let (mut rig, mut anna) = Rig::ready();
    let bytes = anna.command(approve(1));
    assert!(rig.send(&bytes).effects.order().is_some());
    rig.auth
        .grip_finished(CandidateId(1), GripResult::Done { logs_lifted: 1 }, rig.now)
        .unwrap();
    // Within the retry period the copy is a retry: the stored reply, nothing done.
    rig.advance_ms(4_900);
    let retry = rig.send(&bytes);
    assert!(matches!(retry.reply.outcome, Outcome::Accepted { .. }));
    assert!(retry.effects.order().is_none());
    // After it, the same bytes are a replay from a capture.
    rig.advance_ms(200);
    let replay = rig.send(&bytes);
    assert_eq!(rejected(&replay), RejectReason::Replayed { seq: anna.seq });
    assert!(replay.effects.order().is_none());
}

#[test]
fn another_command_under_a_used_sequence_number_is_replayed() {
    let (mut rig, mut anna) = Rig::ready();
    accepted(&rig.act(&mut anna, Action::Select { track: TrackId(1) }));
    anna.seq -= 1;
    let r = rig.act(&mut anna, approve(1));
    assert_eq!(rejected(&r), RejectReason::Replayed { seq: anna.seq });
    assert!(matches!(
        r.effects.events.as_slice(),
        [EdgeEvent::CommandRejected { command, .. }] if command == "Approve"
    ));
    assert!(rig.auth.crane_state().is_idle());
}

#[test]
fn sequence_numbers_below_the_window_are_out_of_order() {
    let (mut rig, mut anna) = Rig::ready();
    anna.seq = 1000;
    accepted(&rig.act(&mut anna, Action::Select { track: TrackId(1) }));
    anna.seq = 1001 - REPLAY_WINDOW - 1;
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(1))),
        RejectReason::OutOfOrder {
            seq: 1001 - REPLAY_WINDOW,
            newest_seq: 1001
        }
    );
    // Inside the window and unseen: fine (reordered by the network).
    anna.seq = 990;
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
}

#[test]
fn a_late_or_reused_estop_still_stops() {
    let (mut rig, mut anna) = Rig::ready();
    anna.seq = 500;
    accepted(&rig.act(&mut anna, Action::Select { track: TrackId(1) }));
    anna.seq = 3;
    assert_eq!(accepted(&rig.act(&mut anna, Action::EStop)), Mode::EStop);
    anna.seq = 600;
    accepted(&rig.act(&mut anna, Action::ResetEStop));
    anna.seq -= 1;
    assert_eq!(accepted(&rig.act(&mut anna, Action::EStop)), Mode::EStop);
}

#[test]
fn unknown_superseded_and_expired_candidates() {
    let (mut rig, mut anna) = Rig::ready();
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(9))),
        RejectReason::UnknownCandidate {
            candidate: CandidateId(9)
        }
    );
    // Re-estimated 0.1 m away: within tolerance, candidate 1 stays approvable.
    rig.advance_ms(100);
    rig.publish(vec![candidate(2, &[1], 0.1, Y)]);
    // Then 0.5 m away: both 1 and 2 are superseded by 3.
    rig.advance_ms(100);
    rig.publish(vec![candidate(3, &[1], 0.5, Y)]);
    for old in [1, 2] {
        assert_eq!(
            rejected(&rig.act(&mut anna, approve(old))),
            RejectReason::Superseded {
                candidate: CandidateId(old),
                by: Some(CandidateId(3))
            }
        );
    }
    rig.advance_ms(2001);
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(3))),
        RejectReason::Expired {
            candidate: CandidateId(3),
            age_ms: 2001,
            ttl_ms: 2000
        }
    );
}

#[test]
fn ttl_is_the_edge_clock_clamped_to_the_maximum() {
    let (mut rig, mut anna) = Rig::ready();
    let mut long = candidate(5, &[5], 9.0, Y);
    long.ttl_ms = 60_000;
    rig.publish(vec![long]);
    rig.advance_ms(2000);
    // Exactly at the ttl: still valid.
    assert!(rig.act(&mut anna, approve(5)).effects.order().is_some());
    rig.auth
        .grip_finished(CandidateId(5), GripResult::Done { logs_lifted: 1 }, rig.now)
        .unwrap();
    let mut long = candidate(6, &[6], 12.0, Y);
    long.ttl_ms = 60_000;
    rig.publish(vec![long]);
    rig.advance_ms(2001);
    assert!(matches!(
        rejected(&rig.act(&mut anna, approve(6))),
        RejectReason::Expired { ttl_ms: 2000, .. }
    ));
}

#[test]
fn supersession_rules() {
    let (mut rig, mut anna) = Rig::ready();
    // Axis turned by 20 deg: superseded.
    let turned = [20_f64.to_radians().sin(), 20_f64.to_radians().cos(), 0.0];
    rig.publish(vec![candidate(2, &[1], 0.0, turned)]);
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(1))),
        RejectReason::Superseded {
            candidate: CandidateId(1),
            by: Some(CandidateId(2))
        }
    );
    // A reversed axis is the same line: not superseded.
    let reversed = [-turned[0], -turned[1], 0.0];
    rig.publish(vec![candidate(3, &[1], 0.05, reversed)]);
    // A bundle on other tracks, or a message without track 1, does not touch candidate 2.
    rig.publish(vec![candidate(4, &[1, 2], 5.0, Y)]);
    rig.publish(vec![]);
    assert!(rig.act(&mut anna, approve(2)).effects.order().is_some());
    rig.auth
        .grip_finished(
            CandidateId(2),
            GripResult::Failed {
                reason: "missed".into(),
            },
            rig.now,
        )
        .unwrap();
    // The grip on track 1 used up every candidate on track 1, bundles included.
    for id in [3, 4] {
        assert_eq!(
            rejected(&rig.act(&mut anna, approve(id))),
            RejectReason::Superseded {
                candidate: CandidateId(id),
                by: None
            }
        );
    }
}

#[test]
fn republishing_the_same_id_refreshes_its_ttl_and_a_moved_one_is_superseded() {
    let (mut rig, mut anna) = Rig::ready();
    for _ in 0..3 {
        rig.advance_ms(1500);
        rig.publish(vec![candidate(1, &[1], 0.01, Y)]);
        let hb = anna.heartbeat();
        assert_eq!(
            rig.auth.handle_heartbeat_bytes(&hb, rig.now).verdict,
            Ok(())
        );
    }
    rig.advance_ms(1500);
    let mut moved = rig.clone_for_test();
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    moved.publish(vec![candidate(1, &[1], 1.0, Y)]);
    assert_eq!(
        rejected(&moved.act(&mut anna, approve(1))),
        RejectReason::Superseded {
            candidate: CandidateId(1),
            by: None
        }
    );
}

impl Rig {
    fn clone_for_test(&self) -> Self {
        Self {
            auth: self.auth.clone(),
            now: self.now,
        }
    }
}

#[test]
fn unknown_track_for_select() {
    let (mut rig, mut anna) = Rig::ready();
    assert_eq!(
        rejected(&rig.act(&mut anna, Action::Select { track: TrackId(8) })),
        RejectReason::UnknownTrack { track: TrackId(8) }
    );
    let r = rig.act(&mut anna, Action::Select { track: TrackId(1) });
    accepted(&r);
    assert_eq!(rig.auth.choices().selected_track, Some(TrackId(1)));
    assert!(r.effects.events.contains(&EdgeEvent::ChoicesChanged {
        selected_track: Some(TrackId(1)),
        rejected_tracks: vec![],
    }));
}

#[test]
fn reject_marks_a_known_candidate() {
    let (mut rig, mut anna) = Rig::ready();
    assert_eq!(
        rejected(&rig.act(
            &mut anna,
            Action::Reject {
                candidate: CandidateId(4)
            }
        )),
        RejectReason::UnknownCandidate {
            candidate: CandidateId(4)
        }
    );
    accepted(&rig.act(&mut anna, Action::Select { track: TrackId(1) }));
    let r = rig.act(
        &mut anna,
        Action::Reject {
            candidate: CandidateId(1),
        },
    );
    accepted(&r);
    assert!(rig.auth.choices().rejected_tracks.contains(&TrackId(1)));
    // Rejecting the candidate rejects its log, and unselects it.
    assert_eq!(
        r.effects.events.last(),
        Some(&EdgeEvent::ChoicesChanged {
            selected_track: None,
            rejected_tracks: vec![TrackId(1)],
        })
    );
    // Selecting the log again takes it off the rejected list.
    accepted(&rig.act(&mut anna, Action::Select { track: TrackId(1) }));
    assert!(rig.auth.choices().rejected_tracks.is_empty());
    // The choices were the holder's: releasing control forgets them, and says so.
    let r = rig.act(&mut anna, Action::ReleaseControl);
    accepted(&r);
    assert!(rig.auth.choices().is_empty());
    assert!(r.effects.events.contains(&EdgeEvent::ChoicesChanged {
        selected_track: None,
        rejected_tracks: vec![],
    }));
}

#[test]
fn busy_while_a_grip_is_on() {
    let (mut rig, mut anna) = Rig::ready();
    rig.publish(vec![candidate(1, &[1], 0.0, Y), candidate(2, &[2], 4.0, Y)]);
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(2))),
        RejectReason::Busy
    );
    assert_eq!(
        rejected(&rig.act(
            &mut anna,
            Action::SetMode {
                mode: OperatingMode::Manual
            }
        )),
        RejectReason::Busy
    );
}

#[test]
fn estop_from_anyone_latches_until_the_controller_resets() {
    let (mut rig, mut anna) = Rig::ready();
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    let mut bert = Station::new("bert", 2);
    let r = rig.act(&mut bert, Action::EStop);
    assert_eq!(accepted(&r), Mode::EStop);
    assert_eq!(
        r.effects.crane,
        vec![CraneDirective::Stop {
            candidate: CandidateId(1),
            reason: StopReason::EStop
        }]
    );
    assert!(r.effects.events.contains(&EdgeEvent::ModeChanged {
        from: Mode::SemiAuto,
        to: Mode::EStop,
        by: Some(bert.id.clone())
    }));
    assert_eq!(rig.auth.motion_permitted(rig.now), None);
    // Nothing but ResetEStop by the controller leaves EStop.
    for action in [
        Action::Resume,
        Action::Hold,
        Action::SetMode {
            mode: OperatingMode::SemiAuto,
        },
        approve(1),
    ] {
        assert_eq!(
            rejected(&rig.act(&mut anna, action)),
            RejectReason::WrongMode { mode: Mode::EStop }
        );
    }
    assert_eq!(
        rejected(&rig.act(&mut bert, Action::ResetEStop)),
        RejectReason::NoControl {
            holder: Some(anna.id.clone())
        }
    );
    let fx = rig
        .auth
        .grip_finished(
            CandidateId(1),
            GripResult::Failed {
                reason: "aborted".into(),
            },
            rig.now,
        )
        .unwrap();
    assert_eq!(
        fx.events,
        vec![EdgeEvent::GripFailed {
            candidate: CandidateId(1),
            reason: "stopped (emergency stop): aborted".into()
        }]
    );
    assert_eq!(
        accepted(&rig.act(&mut anna, Action::ResetEStop)),
        Mode::Manual
    );
    assert_eq!(
        rejected(&rig.act(&mut anna, Action::ResetEStop)),
        RejectReason::WrongMode { mode: Mode::Manual }
    );
}

#[test]
fn hold_stops_the_grip_and_resume_returns_to_the_mode_before() {
    let (mut rig, mut anna) = Rig::ready();
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    let r = rig.act(&mut anna, Action::Hold);
    assert_eq!(accepted(&r), Mode::Hold);
    assert_eq!(
        r.effects.crane,
        vec![CraneDirective::Stop {
            candidate: CandidateId(1),
            reason: StopReason::Hold
        }]
    );
    assert_eq!(accepted(&rig.act(&mut anna, Action::Hold)), Mode::Hold);
    assert_eq!(
        rejected(&rig.act(
            &mut anna,
            Action::SetMode {
                mode: OperatingMode::Manual
            }
        )),
        RejectReason::WrongMode { mode: Mode::Hold }
    );
    assert_eq!(
        accepted(&rig.act(&mut anna, Action::Resume)),
        Mode::SemiAuto
    );
    // The stopped grip is not restarted; the crane must report it over first.
    assert_eq!(rig.auth.motion_permitted(rig.now), None);
    rig.publish(vec![candidate(2, &[2], 4.0, Y)]);
    assert_eq!(
        rejected(&rig.act(&mut anna, approve(2))),
        RejectReason::Busy
    );
    assert_eq!(
        rejected(&rig.act(&mut anna, Action::Resume)),
        RejectReason::WrongMode {
            mode: Mode::SemiAuto
        }
    );
    // From Manual, Hold then Resume returns to Manual.
    rig.auth
        .grip_finished(CandidateId(1), GripResult::Done { logs_lifted: 0 }, rig.now)
        .unwrap();
    accepted(&rig.act(
        &mut anna,
        Action::SetMode {
            mode: OperatingMode::Manual,
        },
    ));
    accepted(&rig.act(&mut anna, Action::Hold));
    assert_eq!(accepted(&rig.act(&mut anna, Action::Resume)), Mode::Manual);
}

#[test]
fn watchdog_holds_when_heartbeats_stop_during_a_grip() {
    let (mut rig, mut anna) = Rig::ready();
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    for _ in 0..10 {
        rig.advance_ms(100);
        let hb = anna.heartbeat();
        let r = rig.auth.handle_heartbeat_bytes(&hb, rig.now);
        assert_eq!(r.verdict, Ok(()));
        assert_eq!(r.effects, Effects::default());
    }
    rig.advance_ms(499);
    assert_eq!(rig.auth.tick(rig.now), Effects::default());
    assert!(rig.auth.motion_permitted(rig.now).is_some());
    rig.advance_ms(1);
    // The interlock says no at the deadline, before any tick.
    assert_eq!(rig.auth.motion_permitted(rig.now), None);
    let fx = rig.auth.tick(rig.now);
    assert_eq!(
        fx.events,
        vec![EdgeEvent::ModeChanged {
            from: Mode::SemiAuto,
            to: Mode::Hold,
            by: None
        }]
    );
    assert_eq!(
        fx.crane,
        vec![CraneDirective::Stop {
            candidate: CandidateId(1),
            reason: StopReason::Watchdog
        }]
    );
    assert_eq!(rig.auth.mode(), Mode::Hold);
    // A heartbeat now does not undo it.
    let hb = anna.heartbeat();
    assert_eq!(
        rig.auth.handle_heartbeat_bytes(&hb, rig.now).verdict,
        Ok(())
    );
    assert_eq!(rig.auth.mode(), Mode::Hold);
}

#[test]
fn a_late_heartbeat_fires_the_watchdog_before_it_counts() {
    let (mut rig, mut anna) = Rig::ready();
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    rig.advance_ms(600);
    let hb = anna.heartbeat();
    let r = rig.auth.handle_heartbeat_bytes(&hb, rig.now);
    assert_eq!(r.verdict, Ok(()));
    assert_eq!(r.effects.crane.len(), 1);
    assert_eq!(rig.auth.mode(), Mode::Hold);
}

#[test]
fn watchdog_is_configurable_and_idle_needs_no_heartbeat() {
    let config = AuthorityConfig {
        watchdog: Duration::from_millis(200),
        control_timeout: None,
        ..AuthorityConfig::default()
    };
    let mut rig = Rig::with(config);
    let mut anna = Station::new("anna", 1);
    rig.take_control(&mut anna);
    accepted(&rig.act(
        &mut anna,
        Action::SetMode {
            mode: OperatingMode::SemiAuto,
        },
    ));
    rig.advance_ms(60_000);
    assert_eq!(rig.auth.tick(rig.now), Effects::default());
    assert_eq!(rig.auth.mode(), Mode::SemiAuto);
    rig.publish(vec![candidate(1, &[1], 0.0, Y)]);
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    rig.advance_ms(199);
    assert!(rig.auth.tick(rig.now).crane.is_empty());
    rig.advance_ms(1);
    assert_eq!(rig.auth.tick(rig.now).crane.len(), 1);
}

#[test]
fn heartbeats_that_do_not_count() {
    let (mut rig, mut anna) = Rig::ready();
    let mut bert = Station::new("bert", 2);
    let hb = bert.heartbeat();
    assert_eq!(
        rig.auth.handle_heartbeat_bytes(&hb, rig.now).verdict,
        Err(HeartbeatRefused::NotController {
            operator: bert.id.clone()
        })
    );
    let mut wrong = anna.clone();
    wrong.token = None;
    let hb = wrong.heartbeat();
    assert_eq!(
        rig.auth.handle_heartbeat_bytes(&hb, rig.now).verdict,
        Err(HeartbeatRefused::WrongToken)
    );
    let mut other = anna.clone();
    other.epoch = SessionEpoch(5);
    let hb = other.heartbeat();
    assert_eq!(
        rig.auth.handle_heartbeat_bytes(&hb, rig.now).verdict,
        Err(HeartbeatRefused::OtherSession {
            operator: anna.id.clone()
        })
    );
    let hb = anna.heartbeat();
    assert_eq!(
        rig.auth.handle_heartbeat_bytes(&hb, rig.now).verdict,
        Ok(())
    );
    // Replaying it does not keep the watchdog fed.
    assert!(matches!(
        rig.auth.handle_heartbeat_bytes(&hb, rig.now).verdict,
        Err(HeartbeatRefused::Old { .. })
    ));
    assert!(matches!(
        rig.auth.handle_heartbeat_bytes(b"junk", rig.now).verdict,
        Err(HeartbeatRefused::Decode(_))
    ));
}

#[test]
fn release_during_a_grip_holds_and_control_lapses_when_silent() {
    let (mut rig, mut anna) = Rig::ready();
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    let r = rig.act(&mut anna, Action::ReleaseControl);
    assert_eq!(accepted(&r), Mode::Hold);
    assert_eq!(
        r.effects.crane,
        vec![CraneDirective::Stop {
            candidate: CandidateId(1),
            reason: StopReason::ControlReleased
        }]
    );
    assert_eq!(rig.auth.controller(), None);
    // The old token is void.
    assert_eq!(
        rejected(&rig.act(&mut anna, Action::Resume)),
        RejectReason::NoControl { holder: None }
    );
    // Bert takes control, goes quiet, and loses it after the control timeout.
    let mut bert = Station::new("bert", 2);
    rig.take_control(&mut bert);
    rig.advance_ms(4999);
    assert!(rig.auth.tick(rig.now).events.is_empty());
    rig.advance_ms(1);
    assert_eq!(
        rig.auth.tick(rig.now).events,
        vec![EdgeEvent::ControlChanged { holder: None }]
    );
    assert_eq!(rig.auth.controller(), None);
    rig.take_control(&mut anna);
}

#[test]
fn crane_reports_for_other_grips_are_errors() {
    let (mut rig, mut anna) = Rig::ready();
    assert_eq!(
        rig.auth.grip_started(CandidateId(1), rig.now),
        Err(GripError::NotOrdered {
            candidate: CandidateId(1)
        })
    );
    assert!(rig.act(&mut anna, approve(1)).effects.order().is_some());
    assert!(
        rig.auth
            .grip_finished(CandidateId(2), GripResult::Done { logs_lifted: 1 }, rig.now)
            .is_err()
    );
    assert!(!rig.auth.crane_state().is_idle());
}

#[test]
fn decoded_entry_point_checks_the_version_too() {
    let mut rig = Rig::new();
    let anna = Station::new("anna", 1);
    let envelope = Envelope {
        version: 9,
        header: Header {
            site: anna.site.clone(),
            machine: anna.machine.clone(),
            epoch: anna.epoch,
            seq: 1,
            sent_at_ns: 0,
        },
        body: Command {
            operator: anna.id.clone(),
            control_token: None,
            action: Action::EStop,
        },
    };
    let r = rig.auth.handle_command(&envelope, rig.now);
    assert_eq!(
        rejected(&r),
        RejectReason::WrongVersion {
            found: 9,
            expected: PROTOCOL_VERSION
        }
    );
}

/// A crane stand-in to show how the trait plugs in: it grips at once.
struct RecordingCrane {
    orders: Vec<CandidateId>,
    stops: Vec<(CandidateId, StopReason)>,
}

impl Crane for RecordingCrane {
    fn obey(&mut self, directive: CraneDirective) -> Vec<CraneReport> {
        match directive {
            CraneDirective::Grip(order) => {
                self.orders.push(order.candidate);
                vec![
                    CraneReport::Started {
                        order: order.clone(),
                    },
                    CraneReport::Finished {
                        order,
                        result: GripResult::Done { logs_lifted: 1 },
                        logs_left: None,
                    },
                ]
            }
            CraneDirective::Stop { candidate, reason } => {
                self.stops.push((candidate, reason));
                Vec::new()
            }
        }
    }

    fn poll(&mut self, _world: &mut dyn FrameSource) -> Vec<CraneReport> {
        Vec::new()
    }
}

#[test]
fn a_synchronous_crane_driven_by_directives() {
    let (mut rig, mut anna) = Rig::ready();
    let mut crane = RecordingCrane {
        orders: Vec::new(),
        stops: Vec::new(),
    };
    let r = rig.act(&mut anna, approve(1));
    for d in r.effects.crane {
        for report in crane.obey(d) {
            match report {
                CraneReport::Started { order } => {
                    rig.auth.grip_started(order.candidate, rig.now).unwrap();
                }
                CraneReport::Finished { order, result, .. } => {
                    rig.auth
                        .grip_finished(order.candidate, result, rig.now)
                        .unwrap();
                }
            }
        }
    }
    assert_eq!(crane.orders, vec![CandidateId(1)]);
    assert!(crane.stops.is_empty());
    assert!(rig.auth.crane_state().is_idle());
}
