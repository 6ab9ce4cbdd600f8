//! Wire-format tests for protocol v1: property round trips for every message, and decoding of
//! random, truncated, oversized, wrong-kind and wrong-version input.

// Strategy helpers outside #[test] fns unwrap ids built from regexes that only produce valid ids.
#![allow(clippy::unwrap_used)]
use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, DetectedLog, Detections, EdgeEvent, EdgeStatus, GraspClass, GraspConditions,
    GraspVerdict, GripCandidate, GripCandidates, GripMethod, GripUncertainty, Health, LogCloud,
    LogSummary, Mode, Stage, StageLatency, TrackCloud,
};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command, CommandReply, ControlToken, OperatingMode, OperatorHeartbeat, Outcome,
    RejectReason,
};
use loggrip_common::protocol::{
    self, BoxPx, CandidateId, Envelope, MAX_MESSAGE_BYTES, MachineId, MessageKind, OperatorId,
    PROTOCOL_VERSION, Pose, ProtocolError, RleMask, Sender, SessionEpoch, SiteId, TrackId,
    WireMessage,
};
use proptest::prelude::*;

// ---------- strategies ----------

fn id_text() -> impl Strategy<Value = String> {
    "[A-Za-z0-9_-]{1,24}"
}

fn site() -> impl Strategy<Value = SiteId> {
    id_text().prop_map(|s| SiteId::new(s).unwrap())
}

fn machine() -> impl Strategy<Value = MachineId> {
    id_text().prop_map(|s| MachineId::new(s).unwrap())
}

fn operator() -> impl Strategy<Value = OperatorId> {
    "[a-z0-9_.-]{1,12}@[a-z0-9-]{1,8}".prop_map(|s| OperatorId::new(s).unwrap())
}

fn coord() -> impl Strategy<Value = f64> {
    -1.0e4..1.0e4f64
}

fn point() -> impl Strategy<Value = [f64; 3]> {
    [coord(), coord(), coord()]
}

fn unit3() -> impl Strategy<Value = [f64; 3]> {
    (
        0.0..std::f64::consts::PI,
        -std::f64::consts::PI..std::f64::consts::PI,
    )
        .prop_map(|(theta, phi): (f64, f64)| {
            [
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            ]
        })
}

fn pose() -> impl Strategy<Value = Pose> {
    (point(), unit3(), -3.1..3.1f64).prop_map(|(t, axis, angle)| {
        let axis = nalgebra::Unit::new_normalize(nalgebra::Vector3::from(axis));
        let iso = nalgebra::Isometry3::from_parts(
            nalgebra::Translation3::from(nalgebra::Vector3::from(t)),
            nalgebra::UnitQuaternion::from_axis_angle(&axis, angle),
        );
        Pose::from_isometry(&iso)
    })
}

fn mode() -> impl Strategy<Value = Mode> {
    prop_oneof![
        Just(Mode::Manual),
        Just(Mode::SemiAuto),
        Just(Mode::Hold),
        Just(Mode::EStop)
    ]
}

fn text() -> impl Strategy<Value = String> {
    "\\PC{0,40}"
}

fn status() -> impl Strategy<Value = EdgeStatus> {
    (
        mode(),
        prop_oneof![
            Just(Health::Ok),
            Just(Health::Degraded),
            Just(Health::Fault)
        ],
        prop::collection::vec(text(), 0..4),
        0.0..100.0f32,
        prop::collection::vec(
            (
                prop_oneof![
                    Just(Stage::Capture),
                    Just(Stage::Segment),
                    Just(Stage::Track),
                    Just(Stage::Grip),
                    Just(Stage::Publish)
                ],
                0.0..500.0f32,
                0.0..500.0f32,
            ),
            0..5,
        ),
        prop::option::of(operator()),
        any::<u64>(),
        0.0..1.0e6f64,
        text(),
    )
        .prop_map(
            |(mode, health, issues, fps, stages, controller, frames_total, uptime_s, source)| {
                EdgeStatus {
                    mode,
                    health,
                    issues,
                    frame_rate_hz: fps,
                    stage_latency: stages
                        .into_iter()
                        .map(|(stage, median_ms, p95_ms)| StageLatency {
                            stage,
                            median_ms,
                            p95_ms,
                        })
                        .collect(),
                    controller,
                    frames_total,
                    uptime_s,
                    source,
                }
            },
        )
}

const W: u32 = 1280;
const H: u32 = 720;

fn detected_log() -> impl Strategy<Value = DetectedLog> {
    (0..W - 1, 0..H - 1, 1..200u32, 1..120u32)
        .prop_flat_map(|(u, v, w, h)| {
            let bbox = BoxPx {
                u_min: u,
                v_min: v,
                u_max: (u + w).min(W - 1),
                v_max: (v + h).min(H - 1),
            };
            let area = bbox.area_px() as usize;
            (
                Just(bbox),
                prop::collection::vec(any::<bool>(), area..=area),
                any::<u64>(),
                0.0..=1.0f32,
                prop::option::of((
                    point(),
                    unit3(),
                    [0.0..6.0f32, 0.0..1.0f32, 0.0..1.0f32],
                    any::<u32>(),
                )),
            )
        })
        .prop_map(|(bbox, bits, track, score, summary)| {
            let pixels: Vec<u32> = bits
                .iter()
                .enumerate()
                .filter(|(_, b)| **b)
                .map(|(i, _)| {
                    let (lu, lv) = (i as u32 % bbox.width(), i as u32 / bbox.width());
                    (bbox.v_min + lv) * W + bbox.u_min + lu
                })
                .collect();
            DetectedLog {
                track_id: TrackId(track),
                score,
                bbox,
                mask: RleMask::from_sorted_pixels(bbox, W, &pixels),
                summary: summary.map(|(c, a, e, n)| LogSummary {
                    centroid_world_m: c,
                    axis_world: a.map(|x| x as f32),
                    extent_m: e,
                    point_count: n,
                }),
            }
        })
}

fn detections() -> impl Strategy<Value = Detections> {
    (
        any::<u64>(),
        any::<i64>(),
        pose(),
        prop::collection::vec(detected_log(), 0..6),
    )
        .prop_map(
            |(frame_id, capture_time_ns, world_from_camera, logs)| Detections {
                frame_id,
                capture_time_ns,
                world_from_camera,
                image_width: W,
                image_height: H,
                logs,
            },
        )
}

fn candidate(id: u64) -> impl Strategy<Value = GripCandidate> {
    (
        prop::collection::vec(any::<u64>().prop_map(TrackId), 1..4),
        prop_oneof![Just(GripMethod::Paper), Just(GripMethod::Fused)],
        point(),
        prop::option::of(point()),
        unit3(),
        0.0..20.0f32,
        (
            prop_oneof![
                Just(GraspClass::Graspable),
                Just(GraspClass::OnTheBorder),
                Just(GraspClass::Outside)
            ],
            prop::array::uniform7(any::<bool>()),
            prop::option::of(0.0..=1.0f32),
        ),
        prop::option::of([0.0..2.0f32, 0.0..2.0f32, 0.0..2.0f32]),
        any::<u32>(),
    )
        .prop_map(
            move |(track_ids, method, surface, axis_pt, axis, range_m, g, unc, ttl_ms)| {
                let [
                    a_left_arm,
                    b_right_arm,
                    c_opening,
                    d_height,
                    e_sweep,
                    f_roll,
                    g_yaw,
                ] = g.1;
                GripCandidate {
                    id: CandidateId(id),
                    track_ids,
                    method,
                    grip_surface_world_m: surface,
                    grip_axis_world_m: axis_pt,
                    axis_world: axis,
                    range_m,
                    grasp: GraspVerdict {
                        verdict: g.0,
                        conditions: GraspConditions {
                            a_left_arm,
                            b_right_arm,
                            c_opening,
                            d_height,
                            e_sweep,
                            f_roll,
                            g_yaw,
                        },
                        probability: g.2,
                    },
                    uncertainty: unc.map(|[r, a, v]| GripUncertainty {
                        radial_m: r,
                        axial_m: a,
                        vertical_m: v,
                    }),
                    ttl_ms,
                }
            },
        )
}

fn candidates() -> impl Strategy<Value = GripCandidates> {
    (0usize..5)
        .prop_flat_map(|n| {
            (
                (0..n as u64).map(candidate).collect::<Vec<_>>(),
                any::<u64>(),
                any::<i64>(),
                any::<prop::sample::Index>(),
                any::<bool>(),
            )
        })
        .prop_map(|(candidates, frame_id, capture_time_ns, pick, propose)| {
            let proposed = (propose && !candidates.is_empty())
                .then(|| candidates[pick.index(candidates.len())].id);
            GripCandidates {
                frame_id,
                capture_time_ns,
                candidates,
                proposed,
            }
        })
}

fn reject_reason() -> impl Strategy<Value = RejectReason> {
    let epoch = any::<u64>().prop_map(SessionEpoch);
    let cand = any::<u64>().prop_map(CandidateId);
    prop_oneof![
        text().prop_map(|detail| RejectReason::Malformed { detail }),
        (any::<u16>(), any::<u16>())
            .prop_map(|(found, expected)| RejectReason::WrongVersion { found, expected }),
        (id_text(), id_text())
            .prop_map(|(site, machine)| RejectReason::WrongMachine { site, machine }),
        (epoch.clone(), epoch)
            .prop_map(|(expected, found)| RejectReason::StaleEpoch { expected, found }),
        any::<u64>().prop_map(|seq| RejectReason::Replayed { seq }),
        (any::<u64>(), any::<u64>())
            .prop_map(|(seq, newest_seq)| RejectReason::OutOfOrder { seq, newest_seq }),
        prop::option::of(operator()).prop_map(|holder| RejectReason::NoControl { holder }),
        operator().prop_map(|holder| RejectReason::ControlHeld { holder }),
        mode().prop_map(|mode| RejectReason::WrongMode { mode }),
        cand.clone()
            .prop_map(|candidate| RejectReason::UnknownCandidate { candidate }),
        (cand.clone(), prop::option::of(cand.clone()))
            .prop_map(|(candidate, by)| RejectReason::Superseded { candidate, by }),
        (cand, any::<u64>(), any::<u32>()).prop_map(|(candidate, age_ms, ttl_ms)| {
            RejectReason::Expired {
                candidate,
                age_ms,
                ttl_ms,
            }
        }),
        any::<u64>().prop_map(|t| RejectReason::UnknownTrack { track: TrackId(t) }),
        Just(RejectReason::Busy),
        text().prop_map(|detail| RejectReason::NotAuthorized { detail }),
    ]
}

fn event() -> impl Strategy<Value = EdgeEvent> {
    let cand = any::<u64>().prop_map(CandidateId);
    prop_oneof![
        (
            cand.clone(),
            prop::collection::vec(any::<u64>().prop_map(TrackId), 1..3),
            operator()
        )
            .prop_map(|(candidate, track_ids, by)| EdgeEvent::GripStarted {
                candidate,
                track_ids,
                by
            }),
        (cand.clone(), any::<u32>()).prop_map(|(candidate, logs_lifted)| EdgeEvent::GripDone {
            candidate,
            logs_lifted
        }),
        (cand, text()).prop_map(|(candidate, reason)| EdgeEvent::GripFailed { candidate, reason }),
        any::<u64>().prop_map(|t| EdgeEvent::LogLoaded {
            track_id: TrackId(t)
        }),
        (operator(), text(), reject_reason()).prop_map(|(operator, command, reason)| {
            EdgeEvent::CommandRejected {
                operator,
                command,
                reason,
            }
        }),
        (mode(), mode(), prop::option::of(operator()))
            .prop_map(|(from, to, by)| EdgeEvent::ModeChanged { from, to, by }),
        prop::option::of(operator()).prop_map(|holder| EdgeEvent::ControlChanged { holder }),
        (operator(), text(), mode()).prop_map(|(operator, command, mode)| {
            EdgeEvent::CommandAccepted {
                operator,
                command,
                mode,
            }
        }),
        (
            prop::option::of(any::<u64>()),
            prop::collection::vec(any::<u64>(), 0..8)
        )
            .prop_map(|(selected, rejected)| EdgeEvent::ChoicesChanged {
                selected_track: selected.map(TrackId),
                rejected_tracks: rejected.into_iter().map(TrackId).collect(),
            }),
    ]
}

fn camera_frame() -> impl Strategy<Value = CameraFrame> {
    (
        any::<u64>(),
        any::<i64>(),
        (1u32..4000, 1u32..4000, 1u32..2000, 1u32..2000),
        prop::collection::vec(any::<u8>(), 0..512),
    )
        .prop_map(|(frame_id, capture_time_ns, (sw, sh, w, h), middle)| {
            let mut jpeg = vec![0xFF, 0xD8];
            jpeg.extend(middle);
            jpeg.extend([0xFF, 0xD9]);
            CameraFrame {
                frame_id,
                capture_time_ns,
                source_width: sw,
                source_height: sh,
                source_intrinsics_px: [700.0, 700.0, 640.0, 360.0],
                width: w,
                height: h,
                jpeg,
            }
        })
}

fn log_cloud() -> impl Strategy<Value = LogCloud> {
    (
        any::<u64>(),
        any::<i64>(),
        point(),
        0.001f32..0.5,
        prop::collection::vec(
            (
                any::<u64>(),
                prop::collection::vec(any::<[i16; 3]>(), 0..64),
            ),
            0..6,
        ),
    )
        .prop_map(
            |(frame_id, capture_time_ns, origin_world_m, step_m, logs)| LogCloud {
                frame_id,
                capture_time_ns,
                origin_world_m,
                step_m,
                logs: logs
                    .into_iter()
                    .map(|(t, points)| TrackCloud {
                        track_id: TrackId(t),
                        points,
                    })
                    .collect(),
            },
        )
}

fn token() -> impl Strategy<Value = ControlToken> {
    (any::<u64>(), any::<u64>()).prop_map(|(e, nonce)| ControlToken {
        edge_epoch: SessionEpoch(e),
        nonce,
    })
}

fn action() -> impl Strategy<Value = Action> {
    let cand = any::<u64>().prop_map(CandidateId);
    prop_oneof![
        Just(Action::RequestControl),
        Just(Action::ReleaseControl),
        prop_oneof![Just(OperatingMode::Manual), Just(OperatingMode::SemiAuto)]
            .prop_map(|mode| Action::SetMode { mode }),
        (cand.clone(), any::<u64>()).prop_map(|(candidate, e)| Action::Approve {
            candidate,
            edge_epoch: SessionEpoch(e)
        }),
        any::<u64>().prop_map(|t| Action::Select { track: TrackId(t) }),
        cand.prop_map(|candidate| Action::Reject { candidate }),
        Just(Action::Hold),
        Just(Action::Resume),
        Just(Action::EStop),
        Just(Action::ResetEStop),
    ]
}

fn command() -> impl Strategy<Value = Command> {
    (operator(), prop::option::of(token()), action()).prop_map(
        |(operator, control_token, action)| Command {
            operator,
            control_token,
            action,
        },
    )
}

fn reply() -> impl Strategy<Value = CommandReply> {
    (
        prop::option::of(operator()),
        any::<u64>(),
        any::<u64>(),
        prop_oneof![
            (mode(), prop::option::of(token())).prop_map(|(mode, control_token)| {
                Outcome::Accepted {
                    mode,
                    control_token,
                }
            }),
            reject_reason().prop_map(|reason| Outcome::Rejected { reason }),
        ],
    )
        .prop_map(|(operator, e, command_seq, outcome)| CommandReply {
            operator,
            command_epoch: SessionEpoch(e),
            command_seq,
            outcome,
        })
}

fn sender() -> impl Strategy<Value = (Sender, u64, i64)> {
    (site(), machine(), any::<u64>(), 0..1000u64, any::<i64>()).prop_map(
        |(site, machine, epoch, skip, sent_at_ns)| {
            (
                Sender::new(site, machine, SessionEpoch(epoch)),
                skip,
                sent_at_ns,
            )
        },
    )
}

fn round_trip<M: WireMessage + PartialEq + std::fmt::Debug + Clone>(
    (mut sender, skip, t): (Sender, u64, i64),
    body: M,
) -> Result<(), TestCaseError> {
    for _ in 0..skip {
        let _ = sender.seal((), t);
    }
    let env = sender.seal(body, t);
    let bytes = protocol::encode(&env).map_err(|e| TestCaseError::fail(e.to_string()))?;
    let back: Envelope<M> =
        protocol::decode(&bytes).map_err(|e| TestCaseError::fail(e.to_string()))?;
    prop_assert_eq!(&back, &env);
    prop_assert_eq!(back.header.seq, skip + 1);
    // Every strict prefix is refused with an error, never a panic or a wrong message.
    for cut in 0..bytes.len() {
        prop_assert!(
            protocol::decode::<M>(&bytes[..cut]).is_err(),
            "prefix {cut} decoded"
        );
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn edge_status_round_trips(s in sender(), body in status()) { round_trip(s, body)?; }

    #[test]
    fn detections_round_trip(s in sender(), body in detections()) { round_trip(s, body)?; }

    #[test]
    fn candidates_round_trip(s in sender(), body in candidates()) { round_trip(s, body)?; }

    #[test]
    fn events_round_trip(s in sender(), body in event()) { round_trip(s, body)?; }

    #[test]
    fn commands_round_trip(s in sender(), body in command()) { round_trip(s, body)?; }

    #[test]
    fn replies_round_trip(s in sender(), body in reply()) { round_trip(s, body)?; }

    /// Every reason's name is one of `RejectReason::NAMES`, which has no duplicates.
    #[test]
    fn reject_reason_names_are_listed(r in reject_reason()) {
        prop_assert!(RejectReason::NAMES.contains(&r.name()));
        let mut names = RejectReason::NAMES.to_vec();
        names.sort_unstable();
        names.dedup();
        prop_assert_eq!(names.len(), RejectReason::NAMES.len());
    }

    #[test]
    fn camera_frames_round_trip(s in sender(), body in camera_frame()) { round_trip(s, body)?; }

    #[test]
    fn log_clouds_round_trip(s in sender(), body in log_cloud()) { round_trip(s, body)?; }

    #[test]
    fn heartbeats_round_trip(s in sender(), operator in operator(), control_token in prop::option::of(token())) {
        round_trip(s, OperatorHeartbeat { operator, control_token })?;
    }

    /// Random bytes never panic, whatever kind we ask for.
    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let _ = protocol::decode::<EdgeStatus>(&bytes);
        let _ = protocol::decode::<Detections>(&bytes);
        let _ = protocol::decode::<GripCandidates>(&bytes);
        let _ = protocol::decode::<EdgeEvent>(&bytes);
        let _ = protocol::decode::<Command>(&bytes);
        let _ = protocol::decode::<CommandReply>(&bytes);
        let _ = protocol::decode::<OperatorHeartbeat>(&bytes);
        let _ = protocol::decode::<CameraFrame>(&bytes);
        let _ = protocol::decode::<LogCloud>(&bytes);
    }

    /// Flipping bytes of a valid message gives the message back or an error, never a panic.
    #[test]
    fn corrupted_messages_never_panic(
        s in sender(),
        body in detections(),
        flips in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
    ) {
        let (mut sender, _, t) = s;
        let mut bytes = sender.encode(body, t).unwrap();
        for (i, b) in flips {
            let at = i.index(bytes.len());
            bytes[at] ^= b | 1;
        }
        let _ = protocol::decode::<Detections>(&bytes);
    }
}

// ---------- fixed cases ----------

fn test_sender() -> Sender {
    Sender::new(
        SiteId::new("site-a").unwrap(),
        MachineId::new("fwd-1").unwrap(),
        SessionEpoch(0xfeed),
    )
}

fn hold() -> Command {
    Command {
        operator: OperatorId::new("anna@cabin").unwrap(),
        control_token: None,
        action: Action::Hold,
    }
}

#[test]
fn other_versions_are_refused_by_version() {
    let mut env = test_sender().seal(hold(), 1);
    for version in [0u16, 2, 200, u16::MAX] {
        env.version = version;
        let bytes = protocol::encode(&env).unwrap();
        assert_eq!(
            protocol::decode::<Command>(&bytes),
            Err(ProtocolError::WrongVersion {
                found: version,
                expected: PROTOCOL_VERSION
            })
        );
    }
    // A future version with an unknown layout still reports its version, not garbage.
    let mut future = postcard::to_stdvec(&7u16).unwrap();
    future.extend_from_slice(&[0xff; 32]);
    assert!(matches!(
        protocol::decode::<Command>(&future),
        Err(ProtocolError::WrongVersion { found: 7, .. })
    ));
}

#[test]
fn a_message_of_another_kind_is_refused_by_kind() {
    let bytes = test_sender().encode(hold(), 1).unwrap();
    assert_eq!(
        protocol::decode::<EdgeStatus>(&bytes),
        Err(ProtocolError::WrongKind {
            expected: MessageKind::EdgeStatus,
            found: MessageKind::Command as u8
        })
    );
}

#[test]
fn empty_oversized_and_trailing_input_is_refused() {
    assert_eq!(protocol::decode::<Command>(&[]), Err(ProtocolError::Empty));
    let huge = vec![1u8; MAX_MESSAGE_BYTES + 1];
    assert!(matches!(
        protocol::decode::<Command>(&huge),
        Err(ProtocolError::Oversized { .. })
    ));
    let mut bytes = test_sender().encode(hold(), 1).unwrap();
    bytes.push(0);
    assert!(matches!(
        protocol::decode::<Command>(&bytes),
        Err(ProtocolError::TrailingBytes { len: 1, .. })
    ));
}

#[test]
fn a_huge_length_claim_allocates_nothing_and_fails() {
    // version 1, kind Command, then a site string claiming u32::MAX bytes.
    let mut bytes = vec![1u8, MessageKind::Command as u8];
    bytes.extend_from_slice(&[0xff, 0xff, 0xff, 0xff, 0x0f]);
    bytes.extend_from_slice(b"short");
    assert!(matches!(
        protocol::decode::<Command>(&bytes),
        Err(ProtocolError::Malformed {
            kind: MessageKind::Command,
            ..
        })
    ));
}

#[test]
fn invalid_content_names_the_field() {
    let mut sender = test_sender();
    let log = DetectedLog {
        track_id: TrackId(1),
        score: 0.9,
        bbox: BoxPx {
            u_min: 10,
            v_min: 10,
            u_max: 19,
            v_max: 19,
        },
        mask: RleMask { runs: vec![50, 49] }, // 99 of 100 pixels
        summary: None,
    };
    let det = Detections {
        frame_id: 3,
        capture_time_ns: 0,
        world_from_camera: Pose::IDENTITY,
        image_width: W,
        image_height: H,
        logs: vec![log.clone()],
    };
    let err = protocol::decode::<Detections>(&sender.encode(det.clone(), 0).unwrap()).unwrap_err();
    assert!(
        matches!(&err, ProtocolError::Invalid { field, .. } if field == "logs[0].mask"),
        "{err}"
    );

    let mut nan_pose = det.clone();
    nan_pose.logs.clear();
    nan_pose.world_from_camera.translation_m[1] = f64::NAN;
    let err = protocol::decode::<Detections>(&sender.encode(nan_pose, 0).unwrap()).unwrap_err();
    assert!(err.to_string().contains("world_from_camera"), "{err}");

    let mut off_image = det;
    off_image.logs[0].mask = RleMask { runs: vec![0, 100] };
    off_image.logs[0].bbox.u_max = W; // one past the right edge
    off_image.logs[0].mask = RleMask {
        runs: vec![0, 10 * (W - 10 + 1)],
    };
    let err = protocol::decode::<Detections>(&sender.encode(off_image, 0).unwrap()).unwrap_err();
    assert!(err.to_string().contains("logs[0].bbox"), "{err}");

    let bad_proposal = GripCandidates {
        frame_id: 1,
        capture_time_ns: 0,
        candidates: vec![],
        proposed: Some(CandidateId(9)),
    };
    let err =
        protocol::decode::<GripCandidates>(&sender.encode(bad_proposal, 0).unwrap()).unwrap_err();
    assert!(err.to_string().contains("proposed"), "{err}");

    let not_a_jpeg = CameraFrame {
        frame_id: 1,
        capture_time_ns: 0,
        source_width: W,
        source_height: H,
        source_intrinsics_px: [700.0, 700.0, 640.0, 360.0],
        width: 64,
        height: 36,
        jpeg: b"PNG or anything".to_vec(),
    };
    let err = protocol::decode::<CameraFrame>(&sender.encode(not_a_jpeg, 0).unwrap()).unwrap_err();
    assert!(err.to_string().contains("jpeg"), "{err}");

    let zero_step = LogCloud {
        frame_id: 1,
        capture_time_ns: 0,
        origin_world_m: [0.0; 3],
        step_m: 0.0,
        logs: vec![],
    };
    let err = protocol::decode::<LogCloud>(&sender.encode(zero_step, 0).unwrap()).unwrap_err();
    assert!(err.to_string().contains("step_m"), "{err}");
}

#[test]
fn bad_ids_in_the_header_are_refused() {
    // Build a valid payload, then splice a site id with a '/' into it (it would escape its key).
    let env = test_sender().seal(hold(), 1);
    let good = protocol::encode(&env).unwrap();
    let pos = good.windows(6).position(|w| w == b"site-a").unwrap();
    let mut bad = good.clone();
    bad[pos + 4] = b'/';
    let err = protocol::decode::<Command>(&bad).unwrap_err();
    assert!(
        matches!(&err, ProtocolError::Invalid { field, .. } if field == "header.site"),
        "{err}"
    );
}

#[test]
fn sequence_numbers_start_at_one_and_increase() {
    let mut s = test_sender();
    let a = s.seal(hold(), 5);
    let b = s.seal(hold(), 6);
    assert_eq!((a.header.seq, b.header.seq), (1, 2));
    assert_eq!(a.header.epoch, SessionEpoch(0xfeed));
    assert_eq!(a.version, PROTOCOL_VERSION);
}
