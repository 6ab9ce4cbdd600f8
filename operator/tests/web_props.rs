//! Property tests of the HTTP API's inputs: any body, any path segment, any query string. The
//! app must answer every request with a status and, for errors, a JSON `{error, detail}`; never
//! a 500 or a panic; and a command reaches the command path only when the body is a valid
//! command for a known machine (then the answer is 2xx). The app is called in-process
//! (`tower::ServiceExt::oneshot`), no network.
#![allow(clippy::unwrap_used)]

use std::fmt::Write as _;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use loggrip_common::protocol::edge_to_operator::{EdgeStatus, Health, Mode};
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::operator_to_edge::{Action, CommandReply, Outcome};
use loggrip_common::protocol::{MachineId, OperatorId, Sender, SessionEpoch, SiteId};
use loggrip_operator::commander::{CommandSink, SendFuture, Sent};
use loggrip_operator::web::{self, WebState};
use proptest::prelude::*;
use tower::ServiceExt as _;

/// Accepts everything, and counts what it was asked.
#[derive(Default)]
struct Counting {
    sent: Mutex<Vec<Action>>,
}

impl CommandSink for Counting {
    fn send(&self, _machine: &MachineKeys, action: Action) -> SendFuture {
        let seq = {
            let mut sent = self.sent.lock().unwrap();
            sent.push(action);
            sent.len() as u64
        };
        Box::pin(async move {
            Ok(Sent {
                seq,
                reply: CommandReply {
                    operator: Some(OperatorId::new("anna").unwrap()),
                    command_epoch: SessionEpoch(1),
                    command_seq: seq,
                    outcome: Outcome::Accepted {
                        mode: Mode::SemiAuto,
                        control_token: None,
                    },
                },
            })
        })
    }

    fn holds_control(&self, _machine: &MachineKeys) -> bool {
        true
    }
}

/// A station that has heard `it/m1`'s status.
fn station() -> (WebState, Arc<Counting>) {
    let sink = Arc::new(Counting::default());
    let web = WebState::new(sink.clone(), "anna");
    web.liveliness("loggrip/it/m1/alive", true).unwrap();
    let mut edge = Sender::new(
        SiteId::new("it").unwrap(),
        MachineId::new("m1").unwrap(),
        SessionEpoch(9),
    );
    let status = EdgeStatus {
        mode: Mode::SemiAuto,
        health: Health::Ok,
        issues: vec![],
        frame_rate_hz: 15.0,
        stage_latency: vec![],
        controller: None,
        frames_total: 1,
        uptime_s: 1.0,
        source: "sim:sparse".into(),
    };
    let bytes = edge.encode(status, 0).unwrap();
    web.ingest("loggrip/it/m1/status", &bytes, Instant::now())
        .unwrap();
    (web, sink)
}

fn call(web: &WebState, req: Request<Body>) -> (StatusCode, Vec<u8>) {
    let runtime = tokio::runtime::Builder::new_current_thread()
        .build()
        .unwrap();
    runtime.block_on(async {
        let res = web::app(web.clone()).oneshot(req).await.unwrap();
        let status = res.status();
        let body = axum::body::to_bytes(res.into_body(), 16 << 20)
            .await
            .unwrap()
            .to_vec();
        (status, body)
    })
}

/// Every error is JSON naming what went wrong.
fn check_error(status: StatusCode, body: &[u8]) -> Result<(), TestCaseError> {
    prop_assert!(
        !status.is_server_error(),
        "server error {status}: {}",
        String::from_utf8_lossy(body)
    );
    if !status.is_success() {
        let v: serde_json::Value = serde_json::from_slice(body)
            .map_err(|e| TestCaseError::fail(format!("{status}: error body not JSON: {e}")))?;
        prop_assert!(v["error"].is_string() && v["detail"].is_string(), "{v}");
    }
    Ok(())
}

/// JSON-ish command bodies: mostly near-valid, so that the interesting paths are reached.
fn command_body() -> impl Strategy<Value = String> {
    let action = prop_oneof![
        proptest::sample::select(vec![
            "approve",
            "request_control",
            "release_control",
            "set_mode",
            "select",
            "reject",
            "hold",
            "resume",
            "estop",
            "reset_estop",
        ])
        .prop_map(str::to_owned),
        "[a-z_]{0,12}",
    ];
    let value = prop_oneof![
        any::<i64>().prop_map(|n| n.to_string()),
        any::<u64>().prop_map(|n| n.to_string()),
        Just("\"manual\"".to_owned()),
        Just("\"semi_auto\"".to_owned()),
        "\"[ -~]{0,8}\"",
        Just("null".to_owned()),
        Just("1e400".to_owned()),
        Just("[]".to_owned()),
    ];
    let field = prop_oneof![
        proptest::sample::select(vec!["candidate", "track", "mode"]).prop_map(str::to_owned),
        "[a-z]{1,8}",
    ];
    prop_oneof![
        // Structured.
        (action, proptest::collection::vec((field, value), 0..3)).prop_map(|(action, fields)| {
            let mut body = format!("{{\"action\":\"{action}\"");
            for (k, v) in fields {
                let _ = write!(body, ",\"{k}\":{v}");
            }
            body.push('}');
            body
        }),
        // Anything printable, and arbitrary bytes as text.
        "[ -~]{0,64}",
        proptest::collection::vec(any::<u8>(), 0..64)
            .prop_map(|b| String::from_utf8_lossy(&b).into_owned()),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn any_command_body_gets_a_clean_answer_and_only_valid_ones_are_sent(body in command_body()) {
        let (web, sink) = station();
        let req = Request::post("/api/machines/it/m1/commands")
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(body.clone()))
            .unwrap();
        let (status, reply) = call(&web, req);
        check_error(status, &reply)?;
        let sent = sink.sent.lock().unwrap().len();
        if status == StatusCode::BAD_REQUEST {
            prop_assert_eq!(sent, 0, "a refused body was sent: {}", body);
        }
        if sent > 0 {
            prop_assert!(status.is_success(), "{} sent, answered {}", body, status);
            prop_assert_eq!(sent, 1);
        }
    }

    #[test]
    fn any_path_segment_is_refused_cleanly(
        site in "[ -~]{0,20}",
        machine in "[ -~]{0,20}",
        suffix in prop_oneof![
            proptest::sample::select(vec!["", "/camera.jpg", "/commands"]).prop_map(str::to_owned),
            "[ -~]{0,10}",
        ],
    ) {
        let (web, sink) = station();
        let uri = format!(
            "/api/machines/{}/{}{}",
            percent(&site),
            percent(&machine),
            enc_path(&suffix)
        );
        for req in [
            Request::get(&uri).body(Body::empty()).unwrap(),
            Request::post(&uri)
                .header(header::CONTENT_TYPE, "application/json")
                .body(Body::from("{\"action\":\"hold\"}"))
                .unwrap(),
        ] {
            let (status, reply) = call(&web, req);
            check_error(status, &reply)?;
        }
        // Only it/m1 exists: a command to anything else never reaches the command path.
        if !(site == "it" && machine == "m1") {
            prop_assert_eq!(sink.sent.lock().unwrap().len(), 0, "sent to {}/{}", site, machine);
        }
    }

    #[test]
    fn any_query_string_is_answered_cleanly(query in "[ -~]{0,40}") {
        let (web, _) = station();
        let q = percent(&query);
        for path in ["/api/fleet", "/api/machines/it/m1", "/metrics", "/healthz"] {
            let req = Request::get(format!("{path}?{q}")).body(Body::empty()).unwrap();
            let (status, reply) = call(&web, req);
            check_error(status, &reply)?;
        }
    }
}

/// Every byte of `s` percent-encoded.
fn percent(s: &str) -> String {
    let mut out = String::with_capacity(3 * s.len());
    for b in s.bytes() {
        let _ = write!(out, "%{b:02X}");
    }
    out
}

/// A path suffix: slashes, letters, digits and `._-` kept, everything else percent-encoded.
fn enc_path(s: &str) -> String {
    let mut out = String::with_capacity(3 * s.len());
    for b in s.bytes() {
        if b == b'/' || b.is_ascii_alphanumeric() || b"._-".contains(&b) {
            out.push(char::from(b));
        } else {
            let _ = write!(out, "%{b:02X}");
        }
    }
    out
}
