//! The station's web teleop page and HTTP API (docs/operator.md).
//!
//! [`app`] builds the whole HTTP app over a [`WebState`], so tests drive it with
//! `tower::ServiceExt::oneshot` and no network. Routes:
//!
//! - `GET /`, `/app.js`, `/style.css`: the page, embedded in the binary (no CDN: it works
//!   offline);
//! - `GET /api/fleet`, `GET /api/machines/{site}/{machine}`: JSON views;
//! - `GET /api/machines/{site}/{machine}/camera.jpg`: the latest camera frame;
//! - `POST /api/machines/{site}/{machine}/commands`: one command, answered with the edge's reply;
//! - `GET /api/events[?machine=site/machine]`: server-sent events, one `update` per change
//!   (at most 10 a second);
//! - `GET /metrics` (Prometheus text), `GET /healthz`.
//!
//! A machine's id in URLs is `site/machine`: both are `[A-Za-z0-9_-]`, so the pair needs no
//! escaping and reads like the key expressions.

pub mod metrics;
pub mod state;
pub mod view;

use std::convert::Infallible;
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::operator_to_edge::{Action, CommandReply, OperatingMode, Outcome};
use loggrip_common::protocol::{CandidateId, MachineId, SiteId, TrackId};
use serde::{Deserialize, Serialize};

pub use state::{Origin, WebState};

use crate::commander::CommandError;

const INDEX_HTML: &str = include_str!("assets/index.html");
const APP_JS: &str = include_str!("assets/app.js");
const STYLE_CSS: &str = include_str!("assets/style.css");

/// Live updates are sent at most this often per client.
pub const UPDATE_MIN_GAP: Duration = Duration::from_millis(100);

/// The HTTP app of the station.
pub fn app(state: WebState) -> Router {
    Router::new()
        .route("/", get(index))
        .route("/app.js", get(app_js))
        .route("/style.css", get(style_css))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics_page))
        .route("/api/fleet", get(fleet))
        .route("/api/events", get(events))
        .route("/api/machines/{site}/{machine}", get(machine))
        .route("/api/machines/{site}/{machine}/camera.jpg", get(camera))
        .route("/api/machines/{site}/{machine}/commands", post(command))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
}

/// Every error of the API: a status code and a JSON body `{"error": KIND, "detail": TEXT}`
/// (plus the edge's `reply` when it rejected a command).
#[derive(Debug)]
pub struct AppError {
    pub status: StatusCode,
    /// Short, stable, for programs: `bad_request`, `unknown_machine`, `rejected`, ...
    pub kind: &'static str,
    /// For people: what and where.
    pub detail: String,
    /// The reject reason's name, for `rejected`.
    pub reason: Option<&'static str>,
    /// Boxed: it is rare, and keeps `Result<_, AppError>` small.
    pub reply: Option<Box<CommandReply>>,
}

#[derive(Serialize)]
struct ErrorBody<'a> {
    error: &'static str,
    detail: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    reason: Option<&'static str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    reply: Option<&'a CommandReply>,
}

impl AppError {
    fn new(status: StatusCode, kind: &'static str, detail: impl Into<String>) -> Self {
        Self {
            status,
            kind,
            detail: detail.into(),
            reason: None,
            reply: None,
        }
    }

    fn bad_request(detail: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", detail)
    }

    fn unknown_machine(id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "unknown_machine",
            format!("the station has heard nothing of machine {id}"),
        )
    }
}

impl IntoResponse for AppError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: self.kind,
            detail: &self.detail,
            reason: self.reason,
            reply: self.reply.as_deref(),
        };
        (self.status, axum::Json(body)).into_response()
    }
}

/// The JSON body of `POST /api/machines/{site}/{machine}/commands`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(tag = "action", rename_all = "snake_case", deny_unknown_fields)]
pub enum CommandRequest {
    RequestControl,
    ReleaseControl,
    SetMode {
        mode: ModeRequest,
    },
    /// The station fills in the edge session from the machine's latest messages.
    Approve {
        candidate: u64,
    },
    Reject {
        candidate: u64,
    },
    Select {
        track: u64,
    },
    Hold,
    Resume,
    Estop,
    ResetEstop,
}

/// The modes `set_mode` takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModeRequest {
    Manual,
    SemiAuto,
}

/// `200 OK` of a command the edge accepted.
#[derive(Serialize)]
struct Accepted<'a> {
    machine: String,
    action: &'static str,
    seq: u64,
    outcome: &'static str,
    mode: String,
    reply: &'a CommandReply,
}

fn machine_keys(site: &str, machine: &str) -> Result<MachineKeys, AppError> {
    let site = SiteId::new(site)
        .map_err(|e| AppError::bad_request(format!("path segment site {site:?}: {e}")))?;
    let machine = MachineId::new(machine)
        .map_err(|e| AppError::bad_request(format!("path segment machine {machine:?}: {e}")))?;
    Ok(MachineKeys::new(site, machine))
}

/// Where the page's first state goes: the page draws it at once, before live updates begin
/// (and a screenshot taken at the load event shows a real view).
const INITIAL_STATE_SLOT: &str =
    "<script id=\"initial-state\" type=\"application/json\">null</script>";

async fn index(State(web): State<WebState>, Query(query): Query<EventsQuery>) -> Response {
    // A bad `machine` parameter is the page's to report; the page itself is still served.
    let machine = machine_param(query.machine.as_deref()).ok().flatten();
    // `<` escaped, so that no text in the state can end the script element.
    let state = update_json(&web, machine.as_ref())
        .to_string()
        .replace('<', "\\u003c");
    let html = INDEX_HTML.replacen(
        INITIAL_STATE_SLOT,
        &format!("<script id=\"initial-state\" type=\"application/json\">{state}</script>"),
        1,
    );
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-store"),
        ],
        html,
    )
        .into_response()
}

async fn app_js() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        APP_JS,
    )
}

async fn style_css() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/css; charset=utf-8")],
        STYLE_CSS,
    )
}

async fn not_found() -> AppError {
    AppError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        "no such page or API route",
    )
}

/// A known route with the wrong method (e.g. `GET .../commands`): JSON like every other error.
async fn method_not_allowed(method: axum::http::Method) -> AppError {
    AppError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method_not_allowed",
        format!("{method} is not allowed here: the commands route takes POST, the others GET"),
    )
}

async fn healthz(State(web): State<WebState>) -> impl IntoResponse {
    let shared = web.lock();
    let machines = shared.fleet.machines().count();
    let online = shared.fleet.machines().filter(|(_, m)| m.online).count();
    axum::Json(serde_json::json!({
        "status": "ok",
        "operator": web.operator(),
        "uptime_s": web.started().elapsed().as_secs_f64(),
        "machines": machines,
        "online": online,
    }))
}

async fn metrics_page(State(web): State<WebState>) -> impl IntoResponse {
    let now = Instant::now();
    let text = {
        let shared = web.lock();
        let empty = metrics::MachineMetrics::new(now);
        let machines: Vec<(String, String, &crate::fleet::MachineState)> = shared
            .fleet
            .machines()
            .map(|(k, s)| (k.site.to_string(), k.machine.to_string(), s))
            .collect();
        let samples: Vec<metrics::MachineSample<'_>> = machines
            .iter()
            .map(|(site, machine, s)| metrics::MachineSample {
                site,
                machine,
                online: s.online,
                mode: s.status.as_ref().map(|(st, _)| st.mode),
                frame_rate_hz: s.status.as_ref().map(|(st, _)| st.frame_rate_hz),
                restarts: s.restarts,
                metrics: shared
                    .metrics
                    .get(&(site.clone(), machine.clone()))
                    .unwrap_or(&empty),
            })
            .collect();
        let r = &shared.fleet.refused;
        let station = metrics::StationSample {
            uptime_s: now.saturating_duration_since(web.started()).as_secs_f64(),
            refused: [
                ("foreign_key", r.foreign_key),
                ("undecodable", r.undecodable),
                ("misrouted", r.misrouted),
                ("stale", r.stale),
            ],
        };
        metrics::render(&station, &samples, now)
    };
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
}

async fn fleet(State(web): State<WebState>) -> impl IntoResponse {
    let shared = web.lock();
    axum::Json(view::fleet(&web, &shared, Instant::now())).into_response()
}

async fn machine(
    State(web): State<WebState>,
    Path((site, machine)): Path<(String, String)>,
) -> Result<Response, AppError> {
    let keys = machine_keys(&site, &machine)?;
    let shared = web.lock();
    let view = view::machine(&web, &shared, &keys, Instant::now())
        .ok_or_else(|| AppError::unknown_machine(&state::machine_id(&keys)))?;
    Ok(axum::Json(view).into_response())
}

async fn camera(
    State(web): State<WebState>,
    Path((site, machine)): Path<(String, String)>,
) -> Result<Response, AppError> {
    let keys = machine_keys(&site, &machine)?;
    let id = state::machine_id(&keys);
    let shared = web.lock();
    let state = shared
        .fleet
        .machine(&keys)
        .ok_or_else(|| AppError::unknown_machine(&id))?;
    let (env, _) = state.camera.as_ref().ok_or_else(|| {
        AppError::new(
            StatusCode::NOT_FOUND,
            "no_camera_frame",
            format!("{id} has sent no camera frame (yet)"),
        )
    })?;
    let frame_id = HeaderValue::from(env.body.frame_id);
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static("image/jpeg")),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
            (header::HeaderName::from_static("x-frame-id"), frame_id),
        ],
        env.body.jpeg.clone(),
    )
        .into_response())
}

/// The argument fields each action takes (besides `action`).
fn argument_fields(action: &str) -> &'static [&'static str] {
    match action {
        "approve" | "reject" => &["candidate"],
        "select" => &["track"],
        "set_mode" => &["mode"],
        _ => &[],
    }
}

/// Parses a command body; errors name the field and position.
pub fn parse_command(body: &[u8]) -> Result<CommandRequest, AppError> {
    if body.is_empty() {
        return Err(AppError::bad_request(
            "empty body: expected JSON such as {\"action\":\"approve\",\"candidate\":12}",
        ));
    }
    let value: serde_json::Value = serde_json::from_slice(body)
        .map_err(|e| AppError::bad_request(format!("command body: {e}")))?;
    // serde ignores unknown fields next to the tag of a unit variant (`{"action":"hold",
    // "candidate":3}`); a command with an argument it does not take is refused here instead.
    if let Some(object) = value.as_object()
        && let Some(action) = object.get("action").and_then(serde_json::Value::as_str)
    {
        let allowed = argument_fields(action);
        if let Some(extra) = object
            .keys()
            .find(|k| *k != "action" && !allowed.contains(&k.as_str()))
        {
            let expected = if allowed.is_empty() {
                "none".to_owned()
            } else {
                allowed.join(", ")
            };
            return Err(AppError::bad_request(format!(
                "command body: unknown field `{extra}` for action `{action}` (its arguments: {expected})"
            )));
        }
    }
    serde_json::from_value(value).map_err(|e| AppError::bad_request(format!("command body: {e}")))
}

async fn command(
    State(web): State<WebState>,
    Path((site, machine)): Path<(String, String)>,
    body: Bytes,
) -> Result<Response, AppError> {
    let keys = machine_keys(&site, &machine)?;
    let id = state::machine_id(&keys);
    let request = parse_command(&body)?;
    let action = {
        let shared = web.lock();
        let state = shared
            .fleet
            .machine(&keys)
            .ok_or_else(|| AppError::unknown_machine(&id))?;
        match request {
            CommandRequest::Approve { candidate } => {
                // The approval names the edge session the candidate was proposed in.
                let edge_epoch = state
                    .candidates
                    .as_ref()
                    .map(|(env, _)| env.header.epoch)
                    .or(state.epoch)
                    .ok_or_else(|| {
                        AppError::new(
                            StatusCode::CONFLICT,
                            "no_session",
                            format!("{id} has sent no message yet: nothing to approve"),
                        )
                    })?;
                Action::Approve {
                    candidate: CandidateId(candidate),
                    edge_epoch,
                }
            }
            CommandRequest::RequestControl => Action::RequestControl,
            CommandRequest::ReleaseControl => Action::ReleaseControl,
            CommandRequest::SetMode { mode } => Action::SetMode {
                mode: match mode {
                    ModeRequest::Manual => OperatingMode::Manual,
                    ModeRequest::SemiAuto => OperatingMode::SemiAuto,
                },
            },
            CommandRequest::Reject { candidate } => Action::Reject {
                candidate: CandidateId(candidate),
            },
            CommandRequest::Select { track } => Action::Select {
                track: TrackId(track),
            },
            CommandRequest::Hold => Action::Hold,
            CommandRequest::Resume => Action::Resume,
            CommandRequest::Estop => Action::EStop,
            CommandRequest::ResetEstop => Action::ResetEStop,
        }
    };
    match web.command(&keys, action, Origin::Http).await {
        Ok(sent) => match &sent.reply.outcome {
            Outcome::Accepted { mode, .. } => Ok(axum::Json(Accepted {
                machine: id,
                action: action.name(),
                seq: sent.seq,
                outcome: "accepted",
                mode: format!("{mode:?}"),
                reply: &sent.reply,
            })
            .into_response()),
            Outcome::Rejected { reason } => Err(AppError {
                status: StatusCode::CONFLICT,
                kind: "rejected",
                detail: format!("{id} rejected {}: {reason}", action.name()),
                reason: Some(reason.name()),
                reply: Some(Box::new(sent.reply.clone())),
            }),
        },
        Err(e @ CommandError::NoReply { .. }) => Err(AppError::new(
            StatusCode::GATEWAY_TIMEOUT,
            "no_reply",
            e.to_string(),
        )),
        Err(e) => Err(AppError::new(
            StatusCode::BAD_GATEWAY,
            "command_failed",
            e.to_string(),
        )),
    }
}

#[derive(Debug, Deserialize)]
struct EventsQuery {
    /// `site/machine` whose view each update carries.
    machine: Option<String>,
}

/// The fleet, and the chosen machine's view: what one live update carries.
fn update_json(web: &WebState, machine: Option<&MachineKeys>) -> serde_json::Value {
    let shared = web.lock();
    let now = Instant::now();
    serde_json::json!({
        "fleet": view::fleet(web, &shared, now),
        "machine": machine.and_then(|k| view::machine(web, &shared, k, now)),
    })
}

/// `machine=site/machine` of a query string.
fn machine_param(param: Option<&str>) -> Result<Option<MachineKeys>, AppError> {
    match param {
        None | Some("") => Ok(None),
        Some(id) => {
            let (site, machine) = id.split_once('/').ok_or_else(|| {
                AppError::bad_request(format!(
                    "query parameter machine={id:?}: expected site/machine"
                ))
            })?;
            machine_keys(site, machine).map(Some)
        }
    }
}

async fn events(
    State(web): State<WebState>,
    Query(query): Query<EventsQuery>,
) -> Result<Response, AppError> {
    let machine = machine_param(query.machine.as_deref())?;
    let rx = web.subscribe();
    let stream = futures_util::stream::unfold(
        (web, rx, machine, true),
        |(web, mut rx, machine, first)| async move {
            if !first {
                // Changes while we sleep are coalesced into the next update.
                tokio::time::sleep(UPDATE_MIN_GAP).await;
                rx.changed().await.ok()?;
                rx.borrow_and_update();
            }
            let data = update_json(&web, machine.as_ref()).to_string();
            let event = Event::default().event("update").data(data);
            Some((Ok::<_, Infallible>(event), (web, rx, machine, false)))
        },
    );
    Ok(Sse::new(stream)
        .keep_alive(KeepAlive::new().interval(Duration::from_secs(10)))
        .into_response())
}
