//! The station's HTTP app, called with `tower::ServiceExt::oneshot`: no network, no Zenoh. The
//! machine's messages are encoded as an edge would and fed to the shared state; commands go to a
//! fake command path that answers as the test says.

#![allow(clippy::unwrap_used)]

use std::collections::BTreeSet;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, DetectedLog, Detections, EdgeEvent, EdgeStatus, GraspClass, GraspConditions,
    GraspVerdict, GripCandidate, GripCandidates, GripMethod, Health, Mode,
};
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::operator_to_edge::{
    Action, CommandReply, ControlToken, Outcome, RejectReason,
};
use loggrip_common::protocol::{
    BoxPx, CandidateId, MachineId, OperatorId, Pose, RleMask, Sender, SessionEpoch, SiteId, TrackId,
};
use loggrip_operator::commander::{CommandError, CommandSink, SendFuture, Sent};
use loggrip_operator::web::{self, WebState};
use tower::ServiceExt as _;

const EDGE_EPOCH: u64 = 0xDEAD_BEEF_0000_0001;

/// How the fake edge answers an action: an outcome, or `Err(())` for no reply at all.
type Answer = Box<dyn Fn(&Action) -> Result<Outcome, ()> + Send + Sync>;

/// A command path that records what it is asked and answers with `answer`.
struct FakeSink {
    sent: Mutex<Vec<(MachineKeys, Action)>>,
    answer: Answer,
}

impl CommandSink for FakeSink {
    fn send(&self, machine: &MachineKeys, action: Action) -> SendFuture {
        let seq = {
            let mut sent = self.sent.lock().unwrap();
            sent.push((machine.clone(), action));
            sent.len() as u64
        };
        let answer = (self.answer)(&action);
        let machine = format!("{}/{}", machine.site, machine.machine);
        Box::pin(async move {
            match answer {
                Ok(outcome) => Ok(Sent {
                    seq,
                    reply: CommandReply {
                        operator: Some(OperatorId::new("anna@cabin").unwrap()),
                        command_epoch: SessionEpoch(7),
                        command_seq: seq,
                        outcome,
                    },
                }),
                Err(()) => Err(CommandError::NoReply {
                    machine,
                    action: action.name(),
                    seq,
                    attempts: 4,
                    timeout: Duration::from_millis(500),
                }),
            }
        })
    }

    fn holds_control(&self, _machine: &MachineKeys) -> bool {
        true
    }
}

fn accepted() -> Outcome {
    Outcome::Accepted {
        mode: Mode::SemiAuto,
        control_token: Some(ControlToken {
            edge_epoch: SessionEpoch(EDGE_EPOCH),
            nonce: 1,
        }),
    }
}

fn status() -> EdgeStatus {
    EdgeStatus {
        mode: Mode::SemiAuto,
        health: Health::Ok,
        issues: vec![],
        frame_rate_hz: 14.5,
        stage_latency: vec![],
        controller: Some(OperatorId::new("anna@cabin").unwrap()),
        frames_total: 100,
        uptime_s: 7.0,
        source: "sim:sparse".into(),
    }
}

fn detections() -> Detections {
    let bbox = BoxPx {
        u_min: 10,
        v_min: 20,
        u_max: 19,
        v_max: 29,
    };
    Detections {
        frame_id: 5,
        capture_time_ns: loggrip_common::protocol::unix_now_ns(),
        world_from_camera: Pose::IDENTITY,
        image_width: 1280,
        image_height: 720,
        logs: vec![DetectedLog {
            track_id: TrackId(3),
            score: 0.9,
            bbox,
            mask: RleMask {
                runs: vec![5, 90, 5],
            },
            summary: None,
        }],
    }
}

fn candidates() -> GripCandidates {
    let all = GraspConditions::ALL;
    GripCandidates {
        frame_id: 5,
        capture_time_ns: loggrip_common::protocol::unix_now_ns(),
        candidates: vec![GripCandidate {
            id: CandidateId(12),
            track_ids: vec![TrackId(3)],
            method: GripMethod::Paper,
            grip_surface_world_m: [1.0, 2.0, 0.3],
            grip_axis_world_m: None,
            axis_world: [1.0, 0.0, 0.0],
            range_m: 4.2,
            grasp: GraspVerdict {
                verdict: GraspClass::Graspable,
                conditions: all,
                probability: None,
            },
            uncertainty: None,
            ttl_ms: 1500,
        }],
        proposed: Some(CandidateId(12)),
    }
}

/// A minimal JPEG as far as the protocol checks (start and end markers).
const JPEG: &[u8] = &[0xFF, 0xD8, 0xFF, 0xE0, 1, 2, 3, 0xFF, 0xD9];

struct Fixture {
    web: WebState,
    sink: Arc<FakeSink>,
    edge: Sender,
}

impl Fixture {
    fn new(answer: impl Fn(&Action) -> Result<Outcome, ()> + Send + Sync + 'static) -> Self {
        let sink = Arc::new(FakeSink {
            sent: Mutex::new(Vec::new()),
            answer: Box::new(answer),
        });
        let web = WebState::new(sink.clone(), "anna@cabin");
        let edge = Sender::new(
            SiteId::new("it").unwrap(),
            MachineId::new("m1").unwrap(),
            SessionEpoch(EDGE_EPOCH),
        );
        Self { web, sink, edge }
    }

    /// The machine `it/m1` online with a status, detections and candidates.
    fn with_machine(self) -> Self {
        let now = Instant::now();
        self.web.liveliness("loggrip/it/m1/alive", true).unwrap();
        let mut edge = self.edge.clone();
        let s = edge.encode(status(), 0).unwrap();
        self.web.ingest("loggrip/it/m1/status", &s, now).unwrap();
        let d = edge.encode(detections(), 0).unwrap();
        self.web
            .ingest("loggrip/it/m1/detections", &d, now)
            .unwrap();
        let c = edge.encode(candidates(), 0).unwrap();
        self.web
            .ingest("loggrip/it/m1/candidates", &c, now)
            .unwrap();
        Self { edge, ..self }
    }

    fn ingest<M: loggrip_common::protocol::WireMessage>(&mut self, channel: &str, body: M) {
        let bytes = self.edge.encode(body, 0).unwrap();
        self.web
            .ingest(&format!("loggrip/it/m1/{channel}"), &bytes, Instant::now())
            .unwrap();
    }

    async fn call(&self, req: Request<Body>) -> (StatusCode, String, Vec<u8>) {
        let res = web::app(self.web.clone()).oneshot(req).await.unwrap();
        let status = res.status();
        let ctype = res
            .headers()
            .get(header::CONTENT_TYPE)
            .map(|v| v.to_str().unwrap().to_owned())
            .unwrap_or_default();
        let body = axum::body::to_bytes(res.into_body(), 16 << 20)
            .await
            .unwrap()
            .to_vec();
        (status, ctype, body)
    }

    async fn get(&self, uri: &str) -> (StatusCode, String, Vec<u8>) {
        self.call(Request::get(uri).body(Body::empty()).unwrap())
            .await
    }

    async fn get_json(&self, uri: &str) -> (StatusCode, serde_json::Value) {
        let (status, ctype, body) = self.get(uri).await;
        assert!(ctype.starts_with("application/json"), "{uri}: {ctype}");
        (status, serde_json::from_slice(&body).unwrap())
    }

    async fn post(&self, uri: &str, body: &str) -> (StatusCode, serde_json::Value) {
        let req = Request::post(uri)
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(body.to_owned()))
            .unwrap();
        let (status, ctype, body) = self.call(req).await;
        assert!(ctype.starts_with("application/json"), "{uri}: {ctype}");
        (status, serde_json::from_slice(&body).unwrap())
    }

    fn sent(&self) -> Vec<(MachineKeys, Action)> {
        self.sink.sent.lock().unwrap().clone()
    }
}

const COMMANDS: &str = "/api/machines/it/m1/commands";

#[tokio::test]
async fn the_fleet_lists_every_machine_heard_with_its_state() {
    let f = Fixture::new(|_| Ok(accepted())).with_machine();
    f.web.liveliness("loggrip/it/m2/alive", true).unwrap();
    f.web.liveliness("loggrip/it/m2/alive", false).unwrap();
    let (status, fleet) = f.get_json("/api/fleet").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(fleet["operator"], "anna@cabin");
    let machines = fleet["machines"].as_array().unwrap();
    assert_eq!(machines.len(), 2, "{fleet}");
    let m1 = &machines[0];
    assert_eq!(m1["id"], "it/m1");
    assert_eq!(m1["online"], true);
    assert_eq!(m1["stale"], false);
    assert_eq!(m1["mode"], "SemiAuto");
    assert_eq!(m1["controller"], "anna@cabin");
    assert_eq!(m1["you_control"], true);
    assert_eq!(
        m1["epoch"],
        EDGE_EPOCH.to_string(),
        "epochs travel as strings"
    );
    let m2 = &machines[1];
    assert_eq!(
        (m2["id"].as_str(), m2["online"].as_bool()),
        (Some("it/m2"), Some(false))
    );
    assert_eq!(m2["mode"], serde_json::Value::Null, "no status from m2");
}

#[tokio::test]
async fn the_machine_view_carries_masks_candidates_and_the_camera_frame() {
    let mut f = Fixture::new(|_| Ok(accepted())).with_machine();
    let (status, m) = f.get_json("/api/machines/it/m1").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(m["detections"]["image_width"], 1280);
    let log = &m["detections"]["logs"][0];
    assert_eq!(log["track_id"], 3);
    assert_eq!(log["mask"]["runs"], serde_json::json!([5, 90, 5]));
    assert_eq!(log["bbox"]["u_min"], 10);
    assert_eq!(m["candidates"]["proposed"], 12);
    assert_eq!(
        m["candidates"]["candidates"][0]["grasp"]["verdict"],
        "Graspable"
    );
    assert_eq!(
        m["camera"],
        serde_json::Value::Null,
        "no camera frame yet: the page draws the masks on a blank canvas"
    );
    let (status, _, body) = f.get("/api/machines/it/m1/camera.jpg").await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let err: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(err["error"], "no_camera_frame");

    f.ingest(
        "camera/jpeg",
        CameraFrame {
            frame_id: 5,
            capture_time_ns: 1,
            source_width: 1280,
            source_height: 720,
            source_intrinsics_px: [1000.0, 1000.0, 640.0, 360.0],
            width: 640,
            height: 360,
            jpeg: JPEG.to_vec(),
        },
    );
    let (_, m) = f.get_json("/api/machines/it/m1").await;
    assert_eq!(m["camera"]["width"], 640);
    assert_eq!(m["camera"]["source_width"], 1280);
    assert_eq!(m["camera"]["jpeg_bytes"], JPEG.len());
    let (status, ctype, body) = f.get("/api/machines/it/m1/camera.jpg").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(ctype, "image/jpeg");
    assert_eq!(body, JPEG);
}

#[tokio::test]
async fn an_approval_round_trips_and_names_the_edge_session() {
    let f = Fixture::new(|_| Ok(accepted())).with_machine();
    let (status, reply) = f
        .post(COMMANDS, r#"{"action":"approve","candidate":12}"#)
        .await;
    assert_eq!(status, StatusCode::OK, "{reply}");
    assert_eq!(reply["outcome"], "accepted");
    assert_eq!(reply["action"], "Approve");
    assert_eq!(reply["mode"], "SemiAuto");
    assert_eq!(reply["seq"], 1);
    assert_eq!(reply["reply"]["command_seq"], 1);
    let sent = f.sent();
    assert_eq!(sent.len(), 1);
    assert_eq!(sent[0].0.machine.as_str(), "m1");
    assert_eq!(
        sent[0].1,
        Action::Approve {
            candidate: CandidateId(12),
            edge_epoch: SessionEpoch(EDGE_EPOCH)
        }
    );
    // The command is in the machine's log, with who sent it.
    let (_, m) = f.get_json("/api/machines/it/m1").await;
    let log = m["commands"].as_array().unwrap();
    assert_eq!(log.len(), 1);
    assert_eq!(log[0]["origin"], "http");
    assert_eq!(log[0]["outcome"], "accepted");
    assert_eq!(log[0]["text"], "Approve candidate C12");
    assert_eq!(m["approvals_sent"], 1);
}

#[tokio::test]
async fn every_action_of_the_page_maps_to_its_command() {
    let f = Fixture::new(|_| Ok(accepted())).with_machine();
    let cases = [
        (r#"{"action":"request_control"}"#, Action::RequestControl),
        (r#"{"action":"release_control"}"#, Action::ReleaseControl),
        (
            r#"{"action":"set_mode","mode":"semi_auto"}"#,
            Action::SetMode {
                mode: loggrip_common::protocol::operator_to_edge::OperatingMode::SemiAuto,
            },
        ),
        (
            r#"{"action":"select","track":3}"#,
            Action::Select { track: TrackId(3) },
        ),
        (
            r#"{"action":"reject","candidate":12}"#,
            Action::Reject {
                candidate: CandidateId(12),
            },
        ),
        (r#"{"action":"hold"}"#, Action::Hold),
        (r#"{"action":"resume"}"#, Action::Resume),
        (r#"{"action":"estop"}"#, Action::EStop),
        (r#"{"action":"reset_estop"}"#, Action::ResetEStop),
    ];
    for (body, _) in &cases {
        let (status, reply) = f.post(COMMANDS, body).await;
        assert_eq!(status, StatusCode::OK, "{body}: {reply}");
    }
    let sent: Vec<Action> = f.sent().into_iter().map(|(_, a)| a).collect();
    let want: Vec<Action> = cases.iter().map(|(_, a)| *a).collect();
    assert_eq!(sent, want);
}

#[tokio::test]
async fn malformed_bodies_and_ids_are_400_and_say_what_is_wrong() {
    let f = Fixture::new(|_| Ok(accepted())).with_machine();
    for (uri, body, needle) in [
        (COMMANDS, "", "empty body"),
        (COMMANDS, "{", "EOF"),
        (COMMANDS, r#"{"action":"fly"}"#, "unknown variant `fly`"),
        (
            COMMANDS,
            r#"{"action":"approve"}"#,
            "missing field `candidate`",
        ),
        (
            COMMANDS,
            r#"{"action":"approve","candidate":-1}"#,
            "invalid value",
        ),
        (
            COMMANDS,
            r#"{"action":"hold","extra":1}"#,
            "unknown field `extra`",
        ),
        (
            COMMANDS,
            r#"{"action":"set_mode","mode":"turbo"}"#,
            "unknown variant `turbo`",
        ),
        (
            "/api/machines/it/m%21/commands",
            r#"{"action":"hold"}"#,
            "path segment machine",
        ),
    ] {
        let (status, err) = f.post(uri, body).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{body}: {err}");
        assert_eq!(err["error"], "bad_request");
        let detail = err["detail"].as_str().unwrap();
        assert!(detail.contains(needle), "{body}: {detail}");
    }
    assert!(f.sent().is_empty(), "nothing malformed was sent");
}

#[tokio::test]
async fn unknown_machines_and_routes_are_404() {
    let f = Fixture::new(|_| Ok(accepted())).with_machine();
    let (status, err) = f
        .post("/api/machines/it/nope/commands", r#"{"action":"hold"}"#)
        .await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(err["error"], "unknown_machine");
    assert!(err["detail"].as_str().unwrap().contains("it/nope"), "{err}");
    let (status, err) = f.get_json("/api/machines/other/m1").await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(err["error"], "unknown_machine");
    let (status, err) = f.get_json("/api/nothing-here").await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(err["error"], "not_found");
    assert!(f.sent().is_empty());
}

#[tokio::test]
async fn a_rejection_is_409_with_the_edges_reason() {
    let f = Fixture::new(|action| {
        Ok(match action {
            Action::Approve { candidate, .. } => Outcome::Rejected {
                reason: RejectReason::Superseded {
                    candidate: *candidate,
                    by: Some(CandidateId(13)),
                },
            },
            _ => accepted(),
        })
    })
    .with_machine();
    let (status, err) = f
        .post(COMMANDS, r#"{"action":"approve","candidate":12}"#)
        .await;
    assert_eq!(status, StatusCode::CONFLICT, "{err}");
    assert_eq!(err["error"], "rejected");
    assert_eq!(err["reason"], "Superseded");
    assert!(
        err["detail"]
            .as_str()
            .unwrap()
            .contains("candidate C12 was superseded by C13"),
        "{err}"
    );
    assert_eq!(
        err["reply"]["outcome"]["Rejected"]["reason"]["Superseded"]["by"],
        13
    );
    let (_, _, metrics) = f.get("/metrics").await;
    let text = String::from_utf8(metrics).unwrap();
    assert!(
        text.contains(
            "loggrip_commands_rejected_total{site=\"it\",machine=\"m1\",reason=\"Superseded\"} 1"
        ),
        "{text}"
    );
}

#[tokio::test]
async fn no_reply_is_504() {
    let f = Fixture::new(|_| Err(())).with_machine();
    let (status, err) = f.post(COMMANDS, r#"{"action":"estop"}"#).await;
    assert_eq!(status, StatusCode::GATEWAY_TIMEOUT, "{err}");
    assert_eq!(err["error"], "no_reply");
    assert!(
        err["detail"]
            .as_str()
            .unwrap()
            .contains("no reply to EStop")
    );
    let (_, m) = f.get_json("/api/machines/it/m1").await;
    assert_eq!(m["commands"][0]["outcome"], "no_reply");
}

#[tokio::test]
async fn an_approval_before_any_message_is_409_without_sending() {
    let f = Fixture::new(|_| Ok(accepted()));
    f.web.liveliness("loggrip/it/m1/alive", true).unwrap();
    let (status, err) = f
        .post(COMMANDS, r#"{"action":"approve","candidate":1}"#)
        .await;
    assert_eq!(status, StatusCode::CONFLICT, "{err}");
    assert_eq!(err["error"], "no_session");
    assert!(f.sent().is_empty());
}

/// Checks the Prometheus text format: every sample line is `name{labels} value` or
/// `name value` with a float value, every family has HELP and TYPE lines before its samples,
/// and label values are quoted. Returns the samples as (name, labels, value).
fn parse_prometheus(text: &str) -> Vec<(String, String, f64)> {
    let mut helped = BTreeSet::new();
    let mut typed = std::collections::BTreeMap::new();
    let mut samples = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let n = n + 1;
        if line.is_empty() {
            continue;
        }
        if let Some(rest) = line.strip_prefix("# HELP ") {
            let (name, help) = rest.split_once(' ').unwrap();
            assert!(!help.is_empty(), "line {n}: empty help");
            helped.insert(name.to_owned());
            continue;
        }
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').unwrap();
            assert!(
                ["counter", "gauge", "histogram", "summary", "untyped"].contains(&kind),
                "line {n}: type {kind}"
            );
            assert!(
                helped.contains(name),
                "line {n}: TYPE before HELP for {name}"
            );
            typed.insert(name.to_owned(), kind.to_owned());
            continue;
        }
        assert!(!line.starts_with('#'), "line {n}: unknown comment {line:?}");
        let (series, value) = line.rsplit_once(' ').unwrap();
        let value: f64 = match value {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v
                .parse()
                .unwrap_or_else(|e| panic!("line {n}: value {v:?}: {e}")),
        };
        let (name, labels) = match series.split_once('{') {
            Some((name, rest)) => {
                let labels = rest
                    .strip_suffix('}')
                    .unwrap_or_else(|| panic!("line {n}: unclosed labels"));
                for pair in labels.split(',') {
                    let (k, v) = pair
                        .split_once('=')
                        .unwrap_or_else(|| panic!("line {n}: label {pair:?}"));
                    assert!(
                        !k.is_empty() && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'),
                        "line {n}: label name {k:?}"
                    );
                    assert!(
                        v.len() >= 2 && v.starts_with('"') && v.ends_with('"'),
                        "line {n}: label value {v:?}"
                    );
                }
                (name, labels)
            }
            None => (series, ""),
        };
        assert!(
            !name.is_empty()
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':'),
            "line {n}: metric name {name:?}"
        );
        let family = ["_bucket", "_sum", "_count"]
            .iter()
            .find_map(|s| {
                name.strip_suffix(s)
                    .filter(|f| typed.get(*f).is_some_and(|k| k == "histogram"))
            })
            .unwrap_or(name);
        assert!(
            typed.contains_key(family),
            "line {n}: sample of {name} without a TYPE line"
        );
        samples.push((name.to_owned(), labels.to_owned(), value));
    }
    samples
}

#[tokio::test]
async fn metrics_are_prometheus_text_with_the_documented_names() {
    let mut f = Fixture::new(|_| Ok(accepted())).with_machine();
    f.ingest(
        "events",
        EdgeEvent::GripDone {
            candidate: CandidateId(12),
            logs_lifted: 2,
        },
    );
    f.ingest(
        "events",
        EdgeEvent::CommandRejected {
            operator: OperatorId::new("bob@office").unwrap(),
            command: "Hold".into(),
            reason: RejectReason::NoControl { holder: None },
        },
    );
    let (status, _) = f
        .post(COMMANDS, r#"{"action":"approve","candidate":12}"#)
        .await;
    assert_eq!(status, StatusCode::OK);
    let (status, ctype, body) = f.get("/metrics").await;
    assert_eq!(status, StatusCode::OK);
    assert!(ctype.starts_with("text/plain; version=0.0.4"), "{ctype}");
    let text = String::from_utf8(body).unwrap();
    let samples = parse_prometheus(&text);
    let value = |name: &str, labels: &str| {
        samples
            .iter()
            .find(|(n, l, _)| n == name && l == labels)
            .map_or_else(
                || panic!("no {name}{{{labels}}} in\n{text}"),
                |(_, _, v)| *v,
            )
    };
    let m1 = r#"site="it",machine="m1""#;
    assert!((value("loggrip_logs_loaded_total", m1) - 2.0).abs() < 1e-9);
    assert!((value("loggrip_approvals_sent_total", m1) - 1.0).abs() < 1e-9);
    assert!((value("loggrip_machine_online", m1) - 1.0).abs() < 1e-9);
    assert!((value("loggrip_frame_rate_hz", m1) - 14.5).abs() < 1e-6);
    assert!((value("loggrip_candidates", m1) - 1.0).abs() < 1e-9);
    assert!(
        (value(
            "loggrip_edge_rejections_total",
            &format!(r#"{m1},reason="NoControl""#)
        ) - 1.0)
            .abs()
            < 1e-9
    );
    assert!(
        (value("loggrip_machine_mode", &format!(r#"{m1},mode="SemiAuto""#)) - 1.0).abs() < 1e-9
    );
    assert!(
        (value("loggrip_candidate_latency_seconds_count", m1) - 1.0).abs() < 1e-9,
        "one candidate message"
    );
    assert!(
        (value(
            "loggrip_candidate_latency_seconds_bucket",
            &format!(r#"{m1},le="+Inf""#)
        ) - 1.0)
            .abs()
            < 1e-9
    );
    let detections = value(
        "loggrip_received_bytes_total",
        &format!(r#"{m1},key="detections""#),
    );
    assert!(detections > 100.0, "{detections}");
    value("loggrip_bandwidth_bits_per_second", m1);
    // The operator's own heartbeats are not the machine's traffic.
    assert!(!text.contains("key=\"operator/heartbeat\""), "{text}");
}

#[tokio::test]
async fn healthz_and_the_page_are_served() {
    let f = Fixture::new(|_| Ok(accepted())).with_machine();
    let (status, health) = f.get_json("/healthz").await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(health["status"], "ok");
    assert_eq!(health["machines"], 1);
    assert_eq!(health["online"], 1);
    for (uri, ctype, needle) in [
        ("/", "text/html", "<canvas id=\"camera\""),
        ("/app.js", "text/javascript", "EventSource"),
        ("/style.css", "text/css", "estop"),
    ] {
        let (status, got, body) = f.get(uri).await;
        assert_eq!(status, StatusCode::OK, "{uri}");
        assert!(got.starts_with(ctype), "{uri}: {got}");
        let text = String::from_utf8(body).unwrap();
        assert!(text.contains(needle), "{uri}");
        assert!(
            !text.contains("http://") && !text.contains("https://"),
            "{uri} refers to another server: it must work offline"
        );
    }
}

#[tokio::test]
async fn the_page_carries_the_current_state_and_no_text_can_break_out_of_it() {
    let mut f = Fixture::new(|_| Ok(accepted())).with_machine();
    f.ingest(
        "status",
        EdgeStatus {
            issues: vec!["camera </script><script>alert(1)</script>".into()],
            health: Health::Degraded,
            ..status()
        },
    );
    let (status, _, body) = f.get("/?machine=it/m1").await;
    assert_eq!(status, StatusCode::OK);
    let html = String::from_utf8(body).unwrap();
    let start = html
        .find("<script id=\"initial-state\" type=\"application/json\">")
        .unwrap();
    let json_start = html[start..].find('>').unwrap() + start + 1;
    let json_end = html[json_start..].find("</script>").unwrap() + json_start;
    let state: serde_json::Value = serde_json::from_str(&html[json_start..json_end]).unwrap();
    assert_eq!(state["machine"]["id"], "it/m1");
    assert_eq!(state["machine"]["candidates"]["proposed"], 12);
    assert_eq!(
        state["machine"]["issues"][0], "camera </script><script>alert(1)</script>",
        "the text survives, escaped"
    );
    assert!(!html.contains("<script>alert"), "{html}");
    // Without a machine, or with a bad one, the page still comes, with the fleet.
    let (status, _, body) = f.get("/?machine=bad").await;
    assert_eq!(status, StatusCode::OK);
    assert!(String::from_utf8(body).unwrap().contains("\"machines\":[{"));
}

#[tokio::test]
async fn live_updates_start_with_the_current_state() {
    use futures_util::StreamExt as _;
    let f = Fixture::new(|_| Ok(accepted())).with_machine();
    let res = web::app(f.web.clone())
        .oneshot(
            Request::get("/api/events?machine=it/m1")
                .body(Body::empty())
                .unwrap(),
        )
        .await
        .unwrap();
    assert_eq!(res.status(), StatusCode::OK);
    assert_eq!(
        res.headers()[header::CONTENT_TYPE].to_str().unwrap(),
        "text/event-stream"
    );
    let mut stream = res.into_body().into_data_stream();
    let first = tokio::time::timeout(Duration::from_secs(5), stream.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let text = String::from_utf8(first.to_vec()).unwrap();
    assert!(text.starts_with("event: update\ndata: "), "{text}");
    let json: serde_json::Value =
        serde_json::from_str(text["event: update\ndata: ".len()..].trim()).unwrap();
    assert_eq!(json["fleet"]["machines"][0]["id"], "it/m1");
    assert_eq!(json["machine"]["candidates"]["proposed"], 12);
    // A change wakes the stream: a new status arrives, the next update shows it.
    let mut f = f;
    f.ingest(
        "status",
        EdgeStatus {
            mode: Mode::Hold,
            ..status()
        },
    );
    let next = tokio::time::timeout(Duration::from_secs(5), stream.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let text = String::from_utf8(next.to_vec()).unwrap();
    assert!(text.contains("\"mode\":\"Hold\""), "{text}");

    let (status, err) = f.get_json("/api/events?machine=nosuch").await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(err["detail"].as_str().unwrap().contains("site/machine"));
}
