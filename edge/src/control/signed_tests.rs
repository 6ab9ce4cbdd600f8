//! Signed commands at the authority: with an allow-list, only a payload signed by a listed
//! operator's key, naming that operator, reaches the command checks; forged, altered,
//! replayed and cross-machine commands are refused with typed reasons and never move the crane.

use std::time::{Duration, Instant};

use loggrip_common::auth::{self, AuthError, OperatorKeys, SigningIdentity};
use loggrip_common::protocol::edge_to_operator::Mode;
use loggrip_common::protocol::operator_to_edge::{
    Action, CommandReply, OperatingMode, Outcome, RejectReason,
};
use loggrip_common::protocol::{CandidateId, MachineId, OperatorId};

use super::tests::{EDGE_EPOCH, Station, Y, candidate, identity, message};
use super::*;

fn signer(name: &str, seed: u8) -> SigningIdentity {
    SigningIdentity::from_seed(OperatorId::new(name).expect("id"), [seed; 32])
}

/// An authority whose allow-list holds anna (seed 1) and bert (seed 2).
fn guarded(identity: EdgeIdentity) -> Authority {
    let keys = OperatorKeys::new([
        (signer("anna", 1).operator, signer("anna", 1).public_key()),
        (signer("bert", 2).operator, signer("bert", 2).public_key()),
    ])
    .expect("two operators");
    Authority::new(
        identity,
        AuthorityConfig {
            operator_keys: Some(keys),
            ..AuthorityConfig::default()
        },
        42,
    )
}

fn approve(id: u64) -> Action {
    Action::Approve {
        candidate: CandidateId(id),
        edge_epoch: EDGE_EPOCH,
    }
}

#[track_caller]
fn refused(reply: &CommandReply) -> String {
    match &reply.outcome {
        Outcome::Rejected {
            reason: RejectReason::NotAuthorized { detail },
        } => {
            // An unauthenticated payload names nobody: nothing in it can be trusted.
            assert_eq!(reply.operator, None);
            detail.clone()
        }
        other => panic!("expected NotAuthorized, got {other:?}"),
    }
}

/// anna (signing) in control, `SemiAuto`, candidate 1 published: one approval from a grip.
fn ready(now: Instant) -> (Authority, Station, SigningIdentity) {
    let mut auth = guarded(identity());
    let mut anna = Station::new("anna", 1);
    let key = signer("anna", 1);
    let r = auth.handle_command_bytes(
        &auth::sign(&anna.command(Action::RequestControl), &key.key),
        now,
    );
    let Outcome::Accepted {
        control_token: Some(token),
        ..
    } = r.reply.outcome
    else {
        panic!("signed RequestControl refused: {r:?}")
    };
    anna.token = Some(token);
    let r = auth.handle_command_bytes(
        &auth::sign(
            &anna.command(Action::SetMode {
                mode: OperatingMode::SemiAuto,
            }),
            &key.key,
        ),
        now,
    );
    assert!(matches!(r.reply.outcome, Outcome::Accepted { .. }), "{r:?}");
    auth.update_candidates(&message(vec![candidate(1, &[1], 0.0, Y)]), now);
    (auth, anna, key)
}

#[test]
fn a_listed_operator_signing_as_itself_commands_the_crane() {
    let now = Instant::now();
    let (mut auth, mut anna, key) = ready(now);
    assert_eq!(auth.mode(), Mode::SemiAuto);
    let r = auth.handle_command_bytes(&auth::sign(&anna.command(approve(1)), &key.key), now);
    assert!(r.effects.order().is_some(), "{r:?}");
}

#[test]
fn unsigned_commands_are_refused_before_anything_else() {
    let now = Instant::now();
    let (mut auth, mut anna, _) = ready(now);
    // Well formed, correctly addressed, with anna's real token: but not signed.
    let r = auth.handle_command_bytes(&anna.command(approve(1)), now);
    assert!(refused(&r.reply).contains("not signed"));
    assert_eq!(r.effects, Effects::default());
    // Even EStop, which anyone may send: "anyone" means anyone on the allow-list.
    let r = auth.handle_command_bytes(&anna.command(Action::EStop), now);
    refused(&r.reply);
    assert_eq!(auth.mode(), Mode::SemiAuto);
}

#[test]
fn forged_commands_are_refused_with_the_reason() {
    let now = Instant::now();
    let (mut auth, mut anna, _) = ready(now);
    // Mallory's key is on no list; she names anna and copies anna's token.
    let mallory = signer("mallory", 9);
    let r = auth.handle_command_bytes(&auth::sign(&anna.command(approve(1)), &mallory.key), now);
    let detail = refused(&r.reply);
    assert!(detail.contains("not on this edge's allow-list"), "{detail}");
    assert!(r.effects.order().is_none());
    // bert is listed, but signs as anna: a key speaks for one operator only.
    let r = auth.handle_command_bytes(
        &auth::sign(&anna.command(approve(1)), &signer("bert", 2).key),
        now,
    );
    let detail = refused(&r.reply);
    assert!(detail.contains("names operator anna"), "{detail}");
    assert!(r.effects.order().is_none());
    assert!(auth.crane_state().is_idle());
}

#[test]
fn no_altered_byte_of_a_signed_approval_moves_the_crane() {
    let now = Instant::now();
    let (auth, mut anna, key) = ready(now);
    let signed = auth::sign(&anna.command(approve(1)), &key.key);
    for i in 0..signed.len() {
        for bit in [0, 3, 7] {
            let mut bytes = signed.clone();
            bytes[i] ^= 1 << bit;
            let mut copy = auth.clone();
            let r = copy.handle_command_bytes(&bytes, now);
            assert!(
                r.effects.order().is_none(),
                "byte {i} bit {bit} altered and still executed"
            );
            assert!(
                matches!(r.reply.outcome, Outcome::Rejected { .. }),
                "byte {i} bit {bit}: {r:?}"
            );
        }
    }
    // The original, untouched, is executed: the loop above refused alterations, not everything.
    let mut copy = auth.clone();
    assert!(
        copy.handle_command_bytes(&signed, now)
            .effects
            .order()
            .is_some()
    );
}

#[test]
fn a_replayed_signed_approval_is_refused() {
    let t0 = Instant::now();
    let (mut auth, mut anna, key) = ready(t0);
    let signed = auth::sign(&anna.command(approve(1)), &key.key);
    assert!(
        auth.handle_command_bytes(&signed, t0)
            .effects
            .order()
            .is_some()
    );
    auth.grip_started(CandidateId(1), t0).expect("started");
    // Within the retry window the stored reply comes back, nothing is executed again.
    let retry = auth.handle_command_bytes(&signed, t0 + Duration::from_secs(1));
    assert!(retry.effects.order().is_none());
    // Later the same bytes are a replay.
    let later = t0 + Duration::from_secs(6);
    let replay = auth.handle_command_bytes(&signed, later);
    assert_eq!(
        replay.reply.outcome,
        Outcome::Rejected {
            reason: RejectReason::Replayed { seq: anna.seq }
        }
    );
    // After an edge restart (new epoch) the capture names a session that is over.
    let mut restarted = guarded(EdgeIdentity {
        epoch: loggrip_common::protocol::SessionEpoch(EDGE_EPOCH.0 + 1),
        ..identity()
    });
    let r = restarted.handle_command_bytes(&signed, later);
    assert!(
        matches!(r.reply.outcome, Outcome::Rejected { .. }) && r.effects.order().is_none(),
        "{r:?}"
    );
}

#[test]
fn a_command_signed_for_machine_a_is_refused_by_machine_b() {
    let now = Instant::now();
    let mut b = guarded(EdgeIdentity {
        machine: MachineId::new("m2").expect("id"),
        ..identity()
    });
    let mut anna = Station::new("anna", 1);
    // Signed for m1 (the station's machine), delivered to m2.
    let r = b.handle_command_bytes(
        &auth::sign(
            &anna.command(Action::RequestControl),
            &signer("anna", 1).key,
        ),
        now,
    );
    assert_eq!(
        r.reply.outcome,
        Outcome::Rejected {
            reason: RejectReason::WrongMachine {
                site: "site".into(),
                machine: "m1".into()
            }
        }
    );
    assert_eq!(b.controller(), None);
}

#[test]
fn forged_heartbeats_do_not_feed_the_watchdog() {
    let t0 = Instant::now();
    let (mut auth, mut anna, key) = ready(t0);
    let r = auth.handle_command_bytes(&auth::sign(&anna.command(approve(1)), &key.key), t0);
    assert!(r.effects.order().is_some());
    auth.grip_started(CandidateId(1), t0).expect("started");
    // anna's station died; an attacker replays her token in unsigned heartbeats every 100 ms.
    let mut t = t0;
    let mut held_at = None;
    for _ in 0..10 {
        t += Duration::from_millis(100);
        let r = auth.handle_heartbeat_bytes(&anna.heartbeat(), t);
        assert!(
            matches!(
                r.verdict,
                Err(HeartbeatRefused::NotAuthorized(AuthError::Unsigned))
            ),
            "{:?}",
            r.verdict
        );
        if held_at.is_none() && auth.mode() == Mode::Hold {
            held_at = Some(t);
        }
    }
    let held_at = held_at.expect("the watchdog held the crane");
    assert!(held_at.duration_since(t0) <= Duration::from_millis(600));
    assert!(auth.motion_permitted(t).is_none());
    // Her real, signed heartbeats are accepted (so the refusals above were about the signature).
    let (mut auth, mut anna, key) = ready(t0);
    let r = auth.handle_heartbeat_bytes(&auth::sign(&anna.heartbeat(), &key.key), t0);
    assert_eq!(r.verdict, Ok(()));
}
