//! The edge's command checks, over the wire: a real `loggrip-edge` process behind a router on
//! 127.0.0.1, and this test as the operator(s), sending hand-made commands (some well formed,
//! some forged, replayed or broken) on the machine's command queryable and reading the replies.
//!
//! The same checks are unit- and property-tested in-process (`edge/src/control`); these tests
//! show that they hold through the binary, Zenoh and the protocol codec.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use loggrip_common::cli::{SessionMode, ZenohArgs};
use loggrip_common::protocol::edge_to_operator::{EdgeEvent, GraspClass, GripCandidates, Mode};
use loggrip_common::protocol::keys::{Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command, CommandReply, ControlToken, OperatingMode, OperatorHeartbeat, Outcome,
    RejectReason,
};
use loggrip_common::protocol::{
    self, CandidateId, Envelope, Header, OperatorId, PROTOCOL_VERSION, Sender, SessionEpoch,
    TrackId, unix_now_ns,
};
use loggrip_tests::{Proc, bin, router};

const SITE: &str = "it";

fn edge(machine: &str, router: &str, extra: &[&str]) -> Proc {
    let mut cmd = std::process::Command::new(bin("loggrip-edge"));
    cmd.args(["run", "--site", SITE, "--machine", machine])
        .args(["--mode", "client", "--connect", router])
        .args(extra)
        .env("RUST_LOG", "info,zenoh=warn")
        .env("NO_COLOR", "1");
    Proc::spawn("loggrip-edge run", cmd)
}

/// What the test has heard from one machine.
#[derive(Default)]
struct Heard {
    /// Candidate messages with their arrival time and the edge epoch of their envelope.
    candidates: Vec<(Instant, SessionEpoch, GripCandidates)>,
    events: Vec<EdgeEvent>,
}

/// This test's Zenoh client and what it hears from one machine.
struct Wire {
    session: zenoh::Session,
    keys: MachineKeys,
    heard: Arc<Mutex<Heard>>,
}

impl Wire {
    async fn open(router: &str, machine: &str) -> Self {
        let args = ZenohArgs {
            config: None,
            mode: Some(SessionMode::Client),
            connect: vec![router.to_owned()],
            listen: Vec::new(),
        };
        let session = loggrip_net::open_session(&args).await.unwrap();
        let keys = MachineKeys::new(SITE.parse().unwrap(), machine.parse().unwrap());
        let heard = Arc::new(Mutex::new(Heard::default()));
        let candidates = session
            .declare_subscriber(keys.key(Channel::Candidates))
            .await
            .unwrap();
        let events = session
            .declare_subscriber(keys.key(Channel::Events))
            .await
            .unwrap();
        let h = heard.clone();
        tokio::spawn(async move {
            while let Ok(sample) = candidates.recv_async().await {
                let bytes = sample.payload().to_bytes();
                let env = protocol::decode::<GripCandidates>(&bytes).unwrap();
                h.lock()
                    .unwrap()
                    .candidates
                    .push((Instant::now(), env.header.epoch, env.body));
            }
        });
        let h = heard.clone();
        tokio::spawn(async move {
            while let Ok(sample) = events.recv_async().await {
                let bytes = sample.payload().to_bytes();
                let env = protocol::decode::<EdgeEvent>(&bytes).unwrap();
                h.lock().unwrap().events.push(env.body);
            }
        });
        Self {
            session,
            keys,
            heard,
        }
    }

    /// Waits for a candidates message that `pick` accepts; returns its edge epoch and the pick.
    async fn wait_for<T>(
        &self,
        limit: Duration,
        mut pick: impl FnMut(&Instant, SessionEpoch, &GripCandidates) -> Option<T>,
    ) -> (SessionEpoch, T) {
        let start = Instant::now();
        let mut looked = 0;
        while start.elapsed() < limit {
            {
                let heard = self.heard.lock().unwrap();
                for (at, epoch, c) in &heard.candidates[looked..] {
                    if let Some(t) = pick(at, *epoch, c) {
                        return (*epoch, t);
                    }
                }
                looked = heard.candidates.len();
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!(
            "nothing wanted among {looked} candidate messages from {} within {limit:?}",
            self.keys.all()
        );
    }

    /// One query with `bytes` on the command key; the decoded reply.
    async fn query(&self, bytes: Vec<u8>) -> CommandReply {
        let replies = self
            .session
            .get(self.keys.key(Channel::Command))
            .payload(bytes)
            .timeout(Duration::from_secs(5))
            .await
            .unwrap();
        let reply = replies
            .recv_async()
            .await
            .expect("the edge answers every query");
        let sample = reply.result().expect("an Ok reply");
        protocol::decode::<CommandReply>(&sample.payload().to_bytes())
            .unwrap()
            .body
    }

    fn grips_started(&self, candidate: CandidateId) -> usize {
        self.heard
            .lock()
            .unwrap()
            .events
            .iter()
            .filter(|e| matches!(e, EdgeEvent::GripStarted { candidate: c, .. } if *c == candidate))
            .count()
    }
}

/// One operator session: its id, its sequence numbers, the token it was granted.
struct Operator {
    id: OperatorId,
    /// The machine it addresses.
    keys: MachineKeys,
    sender: Sender,
    token: Option<ControlToken>,
}

impl Operator {
    fn new(name: &str, keys: &MachineKeys) -> Self {
        Self {
            id: name.parse().unwrap(),
            keys: keys.clone(),
            sender: Sender::new(
                keys.site.clone(),
                keys.machine.clone(),
                loggrip_net::new_epoch(),
            ),
            token: None,
        }
    }

    fn command(&self, action: Action) -> Command {
        Command {
            operator: self.id.clone(),
            control_token: self.token,
            action,
        }
    }

    /// The next command's bytes and sequence number.
    fn next(&mut self, action: Action) -> (u64, Vec<u8>) {
        let envelope = self.sender.seal(self.command(action), unix_now_ns());
        (envelope.header.seq, protocol::encode(&envelope).unwrap())
    }

    /// A command under a sequence number of our choosing, as a replayer or a forger would send.
    fn with_seq(&self, seq: u64, action: Action) -> Vec<u8> {
        let envelope = Envelope {
            version: PROTOCOL_VERSION,
            header: Header {
                site: self.keys.site.clone(),
                machine: self.keys.machine.clone(),
                epoch: self.sender.epoch(),
                seq,
                sent_at_ns: unix_now_ns(),
            },
            body: self.command(action),
        };
        protocol::encode(&envelope).unwrap()
    }

    fn heartbeat(&mut self) -> Vec<u8> {
        let body = OperatorHeartbeat {
            operator: self.id.clone(),
            control_token: self.token,
        };
        self.sender.encode(body, unix_now_ns()).unwrap()
    }
}

/// Sends `op`'s heartbeats for `keys` every 100 ms until the returned task is aborted.
fn heartbeats(
    session: &zenoh::Session,
    keys: &MachineKeys,
    op: Arc<Mutex<Operator>>,
) -> tokio::task::JoinHandle<()> {
    let session = session.clone();
    let key = keys.key(Channel::OperatorHeartbeat);
    tokio::spawn(async move {
        loop {
            let bytes = op.lock().unwrap().heartbeat();
            let _ = session.put(key.clone(), bytes).await;
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
}

fn rejected(reply: &CommandReply) -> &RejectReason {
    match &reply.outcome {
        Outcome::Rejected { reason } => reason,
        Outcome::Accepted { .. } => panic!("accepted, expected a rejection: {reply:?}"),
    }
}

/// Asserts that `reply` rejects with exactly `expected`, and notes the reason as seen.
fn check(seen: &mut BTreeSet<&'static str>, reply: &CommandReply, expected: &RejectReason) {
    let reason = rejected(reply);
    assert_eq!(reason, expected, "{reply:?}");
    seen.insert(reason.name());
}

fn accepted_token(reply: &CommandReply) -> Option<ControlToken> {
    match &reply.outcome {
        Outcome::Accepted { control_token, .. } => *control_token,
        Outcome::Rejected { reason } => panic!("rejected: {reason:?}"),
    }
}

/// Sends the next command of `op` and returns the reply.
async fn send(wire: &Wire, op: &Arc<Mutex<Operator>>, action: Action) -> CommandReply {
    let (_, bytes) = op.lock().unwrap().next(action);
    wire.query(bytes).await
}

/// Takes control of the machine and switches it to semi-auto.
async fn take_control(wire: &Wire, op: &Arc<Mutex<Operator>>) {
    let reply = send(wire, op, Action::RequestControl).await;
    let token = accepted_token(&reply);
    assert!(token.is_some(), "no token granted: {reply:?}");
    op.lock().unwrap().token = token;
    let reply = send(
        wire,
        op,
        Action::SetMode {
            mode: OperatingMode::SemiAuto,
        },
    )
    .await;
    accepted_token(&reply);
}

/// Every rejection reason the edge can give today, provoked through the real binary and
/// asserted with its details. `NotAuthorized` (an allow-list and signatures) comes with
/// issue 9; `Busy` and the replay of a capture are in the next test (they need a crane).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
// One scripted conversation with the edge reads best in one place.
#[allow(clippy::too_many_lines)]
async fn every_rejection_reason_is_given_over_the_wire() {
    let (_router, ep) = router();
    let _edge = edge("gate-1", &ep, &["--source", "standin"]);
    // A second stand-in edge with one frame every 2.5 s, so that a candidate outlives its 2 s
    // time-to-live before a newer one arrives.
    let _slow = edge("slow-1", &ep, &["--source", "standin", "--rate-hz", "0.4"]);
    let wire = Wire::open(&ep, "gate-1").await;
    let (edge_epoch, _) = wire
        .wait_for(Duration::from_mins(1), |_, _, c| Some(c.frame_id))
        .await;
    let mut seen = BTreeSet::new();

    // Bytes that are no command at all.
    let reply = wire.query(b"\x01\x06not a command".to_vec()).await;
    assert!(
        matches!(rejected(&reply), RejectReason::Malformed { .. }),
        "{reply:?}"
    );
    assert_eq!(reply.operator, None, "a malformed command names nobody");
    seen.insert("Malformed");

    let anna = Arc::new(Mutex::new(Operator::new("anna@cabin", &wire.keys)));
    let _anna_alive = heartbeats(&wire.session, &wire.keys, anna.clone());

    // Another protocol version (the first byte is the version, a varint).
    let (_, mut bytes) = anna.lock().unwrap().next(Action::RequestControl);
    bytes[0] = 2;
    check(
        &mut seen,
        &wire.query(bytes).await,
        &RejectReason::WrongVersion {
            found: 2,
            expected: PROTOCOL_VERSION,
        },
    );

    // A command addressed to another machine, delivered to this one.
    let elsewhere = MachineKeys::new(SITE.parse().unwrap(), "elsewhere".parse().unwrap());
    let (_, bytes) = Operator::new("anna@cabin", &elsewhere).next(Action::RequestControl);
    check(
        &mut seen,
        &wire.query(bytes).await,
        &RejectReason::WrongMachine {
            site: SITE.to_owned(),
            machine: "elsewhere".to_owned(),
        },
    );

    // An approval from an operator without control.
    let approve_any = Action::Approve {
        candidate: CandidateId(1),
        edge_epoch,
    };
    check(
        &mut seen,
        &send(&wire, &anna, approve_any).await,
        &RejectReason::NoControl { holder: None },
    );

    // Anna takes control; Bob cannot; Anna may not approve in manual mode.
    let reply = send(&wire, &anna, Action::RequestControl).await;
    anna.lock().unwrap().token = accepted_token(&reply);
    let bob = Arc::new(Mutex::new(Operator::new("bob@office", &wire.keys)));
    check(
        &mut seen,
        &send(&wire, &bob, Action::RequestControl).await,
        &RejectReason::ControlHeld {
            holder: "anna@cabin".parse().unwrap(),
        },
    );
    check(
        &mut seen,
        &send(&wire, &anna, approve_any).await,
        &RejectReason::WrongMode { mode: Mode::Manual },
    );
    let semi_auto = Action::SetMode {
        mode: OperatingMode::SemiAuto,
    };
    let (semi_auto_seq, bytes) = anna.lock().unwrap().next(semi_auto);
    accepted_token(&wire.query(bytes).await);

    // An approval naming an edge session that is not this one.
    let stale = SessionEpoch(edge_epoch.0 ^ 1);
    check(
        &mut seen,
        &send(
            &wire,
            &anna,
            Action::Approve {
                candidate: CandidateId(1),
                edge_epoch: stale,
            },
        )
        .await,
        &RejectReason::StaleEpoch {
            expected: edge_epoch,
            found: stale,
        },
    );

    // A candidate that never was, and a track that never was.
    let nothing = CandidateId(u64::MAX / 2);
    check(
        &mut seen,
        &send(
            &wire,
            &anna,
            Action::Approve {
                candidate: nothing,
                edge_epoch,
            },
        )
        .await,
        &RejectReason::UnknownCandidate { candidate: nothing },
    );
    let no_track = TrackId(999_999);
    check(
        &mut seen,
        &send(&wire, &anna, Action::Select { track: no_track }).await,
        &RejectReason::UnknownTrack { track: no_track },
    );

    // A candidate whose log has moved on (the stand-in's logs drift 0.4 m/s; the tolerance is
    // 0.15 m): approve one heard a second ago.
    let start = Instant::now();
    let (_, old) = wire
        .wait_for(Duration::from_secs(10), |at, _, c| {
            (*at > start)
                .then(|| c.candidates.first().map(|x| (x.id, x.track_ids.clone())))
                .flatten()
        })
        .await;
    tokio::time::sleep(Duration::from_secs(1)).await;
    let reply = send(
        &wire,
        &anna,
        Action::Approve {
            candidate: old.0,
            edge_epoch,
        },
    )
    .await;
    assert!(
        matches!(rejected(&reply), RejectReason::Superseded { candidate, by: Some(_) } if *candidate == old.0),
        "{reply:?}"
    );
    seen.insert("Superseded");

    // Another command under a sequence number already used (SetMode's): a replay or forgery.
    let bytes = anna.lock().unwrap().with_seq(semi_auto_seq, Action::Resume);
    check(
        &mut seen,
        &wire.query(bytes).await,
        &RejectReason::Replayed { seq: semi_auto_seq },
    );

    // A sequence number far below the newest of the session.
    let carol = Operator::new("carol@office", &wire.keys);
    let reply = wire.query(carol.with_seq(1000, Action::Hold)).await;
    check(
        &mut seen,
        &reply,
        &RejectReason::NoControl {
            holder: Some("anna@cabin".parse().unwrap()),
        },
    );
    check(
        &mut seen,
        &wire.query(carol.with_seq(900, Action::Hold)).await,
        &RejectReason::OutOfOrder {
            seq: 900,
            newest_seq: 1000,
        },
    );

    // A candidate older than its time-to-live, on the slow edge.
    let slow = Wire::open(&ep, "slow-1").await;
    let (slow_epoch, _) = slow
        .wait_for(Duration::from_mins(1), |_, _, c| Some(c.frame_id))
        .await;
    let dora = Arc::new(Mutex::new(Operator::new("dora@cabin", &slow.keys)));
    let _dora_alive = heartbeats(&slow.session, &slow.keys, dora.clone());
    take_control(&slow, &dora).await;
    let start = Instant::now();
    let (_, (heard_at, fresh)) = slow
        .wait_for(Duration::from_secs(10), |at, _, c| {
            (*at > start)
                .then(|| c.candidates.first().map(|x| (*at, x.id)))
                .flatten()
        })
        .await;
    tokio::time::sleep(
        (heard_at + Duration::from_millis(2200)).saturating_duration_since(Instant::now()),
    )
    .await;
    let reply = send(
        &slow,
        &dora,
        Action::Approve {
            candidate: fresh,
            edge_epoch: slow_epoch,
        },
    )
    .await;
    assert!(
        matches!(rejected(&reply), RejectReason::Expired { candidate, age_ms, ttl_ms: 2000 } if *candidate == fresh && *age_ms > 2000),
        "{reply:?}"
    );
    seen.insert("Expired");

    // Every reason the protocol has, but Busy (the next test: it needs a crane) and
    // NotAuthorized (issue 9: allow-list and signatures): a new reason fails here until a test
    // provokes it.
    let expected: BTreeSet<&str> = RejectReason::NAMES
        .into_iter()
        .filter(|n| !["Busy", "NotAuthorized"].contains(n))
        .collect();
    assert_eq!(seen, expected);
    println!("rejection reasons given over the wire: {seen:?}");
}

/// A captured approval sent again: within the retry period it is answered as the first time and
/// not executed again; after it, refused as `Replayed`; to a restarted edge, refused as
/// `StaleEpoch`. Also `Busy`: a second approval while the crane grips. The crane moves once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::too_many_lines)]
async fn a_replayed_capture_never_moves_the_crane() {
    let (_router, ep) = router();
    // A long grip (source time), so that it is still running for the whole test.
    let sim = ["--source", "sim:sparse", "--grip-s", "60"];
    let edge_proc = edge("replay-1", &ep, &sim);
    let wire = Wire::open(&ep, "replay-1").await;
    let (edge_epoch, _) = wire
        .wait_for(Duration::from_mins(3), |_, _, c| Some(c.frame_id))
        .await;
    let anna = Arc::new(Mutex::new(Operator::new("anna@cabin", &wire.keys)));
    let alive = heartbeats(&wire.session, &wire.keys, anna.clone());
    take_control(&wire, &anna).await;

    // The first proposal the edge itself judges graspable, approved at once: the capture.
    let start = Instant::now();
    let fresh_proposal = |at: &Instant, _: SessionEpoch, c: &GripCandidates| {
        let id = c.proposed?;
        let candidate = c.candidates.iter().find(|x| x.id == id)?;
        (*at > start && candidate.grasp.verdict == GraspClass::Graspable).then_some(id)
    };
    let (_, first) = wire.wait_for(Duration::from_mins(2), fresh_proposal).await;
    let approve = Action::Approve {
        candidate: first,
        edge_epoch,
    };
    let (seq, capture) = anna.lock().unwrap().next(approve);
    let first_reply = wire.query(capture.clone()).await;
    assert!(
        matches!(first_reply.outcome, Outcome::Accepted { .. }),
        "{first_reply:?}"
    );

    // While it grips, another approval is refused: the crane is busy.
    let start = Instant::now();
    let (_, second) = wire
        .wait_for(Duration::from_mins(1), |at, _, c| {
            (*at > start).then_some(c.candidates.first()?.id)
        })
        .await;
    let reply = send(
        &wire,
        &anna,
        Action::Approve {
            candidate: second,
            edge_epoch,
        },
    )
    .await;
    assert_eq!(rejected(&reply), &RejectReason::Busy, "{reply:?}");

    // The capture again, within the retry period: the same answer, nothing done.
    let retry = wire.query(capture.clone()).await;
    assert_eq!(retry, first_reply);
    // The capture again after the retry period (5 s): a replay.
    tokio::time::sleep(Duration::from_millis(5500)).await;
    let replay = wire.query(capture.clone()).await;
    assert_eq!(
        rejected(&replay),
        &RejectReason::Replayed { seq },
        "{replay:?}"
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert_eq!(
        wire.grips_started(first),
        1,
        "the approved grip started exactly once"
    );

    // The edge restarts (a new session epoch); the capture names the old one.
    alive.abort();
    drop(edge_proc);
    let _edge_again = edge("replay-1", &ep, &sim);
    let (new_epoch, _) = wire
        .wait_for(Duration::from_mins(3), |_, epoch, c| {
            (epoch != edge_epoch).then_some(c.frame_id)
        })
        .await;
    let reply = wire.query(capture).await;
    assert!(
        matches!(rejected(&reply), RejectReason::StaleEpoch { expected, .. } if *expected == new_epoch),
        "{reply:?}"
    );
    let started = wire
        .heard
        .lock()
        .unwrap()
        .events
        .iter()
        .filter(|e| matches!(e, EdgeEvent::GripStarted { .. }))
        .count();
    assert_eq!(started, 1, "one approval, one grip, whatever was replayed");
}
