//! What the HTTP API returns: JSON views of the fleet and of one machine, built from the shared
//! state under its lock.
//!
//! Messages are shown as the protocol defines them (serde's JSON of `loggrip_common` types), with
//! ages in seconds on the station's clock added. Session epochs are random 64-bit numbers, more
//! than a JavaScript number holds exactly, so views give them as decimal strings.

use std::time::Instant;

use loggrip_common::protocol::edge_to_operator::{
    DetectedLog, Detections, EdgeEvent, EdgeStatus, GripCandidate, Health, Mode,
};
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::{CandidateId, Envelope, OperatorId};
use serde::Serialize;

use super::metrics::MachineMetrics;
use super::state::{CommandRecord, Shared, WebState, machine_id};
use crate::fleet::{Choices, MachineState};

/// How many recent events and commands a machine view carries.
pub const RECENT: usize = 30;

/// One machine in the fleet list.
#[derive(Debug, Serialize)]
pub struct MachineSummary {
    /// `site/machine`: the id in `/api/machines/{site}/{machine}`.
    pub id: String,
    pub site: String,
    pub machine: String,
    /// The liveliness token is present.
    pub online: bool,
    /// No status for more than 3 s (or never).
    pub stale: bool,
    /// Seconds since the last status.
    pub last_status_age_s: Option<f64>,
    pub mode: Option<Mode>,
    pub health: Option<Health>,
    pub issues: Vec<String>,
    /// Who holds control, as the machine last said (status, or a later `ControlChanged`).
    pub controller: Option<OperatorId>,
    /// This station holds a control token for the machine.
    pub you_control: bool,
    pub frame_rate_hz: Option<f32>,
    pub frames_total: Option<u64>,
    pub source: Option<String>,
    /// The edge session (decimal string).
    pub epoch: Option<String>,
    pub restarts: u64,
    pub logs_loaded: u64,
    pub grips_failed: u64,
    pub approvals_sent: u64,
    pub commands_rejected: u64,
}

/// `GET /api/fleet`.
#[derive(Debug, Serialize)]
pub struct FleetView {
    /// This station's operator id.
    pub operator: String,
    pub uptime_s: f64,
    /// Sorted by site, then machine.
    pub machines: Vec<MachineSummary>,
}

#[derive(Debug, Serialize)]
pub struct DetectionsView<'a> {
    pub frame_id: u64,
    pub capture_time_ns: i64,
    pub age_s: f64,
    pub image_width: u32,
    pub image_height: u32,
    pub logs: &'a [DetectedLog],
}

#[derive(Debug, Serialize)]
pub struct CandidatesView<'a> {
    pub frame_id: u64,
    pub capture_time_ns: i64,
    pub age_s: f64,
    pub proposed: Option<CandidateId>,
    pub candidates: &'a [GripCandidate],
}

#[derive(Debug, Serialize)]
pub struct CameraView {
    pub frame_id: u64,
    pub capture_time_ns: i64,
    pub age_s: f64,
    pub width: u32,
    pub height: u32,
    pub source_width: u32,
    pub source_height: u32,
    pub jpeg_bytes: usize,
}

#[derive(Debug, Serialize)]
pub struct CloudView {
    pub frame_id: u64,
    pub age_s: f64,
    pub logs: usize,
    pub points: usize,
}

#[derive(Debug, Serialize)]
pub struct EventView<'a> {
    pub age_s: f64,
    /// The event as people read it.
    pub text: String,
    pub event: &'a EdgeEvent,
}

/// `GET /api/machines/{site}/{machine}`.
#[derive(Debug, Serialize)]
pub struct MachineView<'a> {
    #[serde(flatten)]
    pub summary: MachineSummary,
    pub status: Option<&'a EdgeStatus>,
    pub detections: Option<DetectionsView<'a>>,
    pub candidates: Option<CandidatesView<'a>>,
    /// The controlling operator's `Select` / `Reject` choices, as the edge announced them.
    pub choices: &'a Choices,
    pub camera: Option<CameraView>,
    /// The detections of the camera frame's own frame (if still kept): the masks that belong
    /// on that picture. `detections` are the latest, usually a few frames newer.
    pub camera_detections: Option<DetectionsView<'a>>,
    pub cloud: Option<CloudView>,
    /// Most recent last.
    pub events: Vec<EventView<'a>>,
    /// This station's commands to the machine, most recent last.
    pub commands: Vec<&'a CommandRecord>,
}

fn age_s(now: Instant, at: Instant) -> f64 {
    now.saturating_duration_since(at).as_secs_f64()
}

/// Who holds control: the last `ControlChanged` event if it is newer than the last status.
fn controller(state: &MachineState) -> Option<OperatorId> {
    let from_status = state
        .status
        .as_ref()
        .map(|(s, at)| (s.controller.clone(), *at));
    let from_event = state.events.iter().rev().find_map(|(e, at)| match e {
        EdgeEvent::ControlChanged { holder } => Some((holder.clone(), *at)),
        _ => None,
    });
    match (from_status, from_event) {
        (Some((s, s_at)), Some((e, e_at))) => Some(if e_at > s_at { e } else { s }),
        (Some((s, _)), None) => Some(s),
        (None, Some((e, _))) => Some(e),
        (None, None) => None,
    }
    .flatten()
}

pub fn summary(
    web: &WebState,
    shared: &Shared,
    keys: &MachineKeys,
    state: &MachineState,
    now: Instant,
) -> MachineSummary {
    let status = state.status.as_ref();
    let metrics = shared.metrics(keys);
    MachineSummary {
        id: machine_id(keys),
        site: keys.site.to_string(),
        machine: keys.machine.to_string(),
        online: state.online,
        stale: state.is_stale(now),
        last_status_age_s: status.map(|(_, at)| age_s(now, *at)),
        mode: status.map(|(s, _)| s.mode),
        health: status.map(|(s, _)| s.health),
        issues: status.map(|(s, _)| s.issues.clone()).unwrap_or_default(),
        controller: controller(state),
        you_control: web.holds_control(keys),
        frame_rate_hz: status.map(|(s, _)| s.frame_rate_hz),
        frames_total: status.map(|(s, _)| s.frames_total),
        source: status.map(|(s, _)| s.source.clone()),
        epoch: state.epoch.map(|e| e.0.to_string()),
        restarts: state.restarts,
        logs_loaded: metrics.map_or(0, |m| m.logs_loaded),
        grips_failed: metrics.map_or(0, |m| m.grips_failed),
        approvals_sent: metrics.map_or(0, MachineMetrics::approvals_sent),
        commands_rejected: metrics.map_or(0, MachineMetrics::commands_rejected_total),
    }
}

pub fn fleet(web: &WebState, shared: &Shared, now: Instant) -> FleetView {
    FleetView {
        operator: web.operator().to_owned(),
        uptime_s: age_s(now, web.started()),
        machines: shared
            .fleet
            .machines()
            .map(|(keys, state)| summary(web, shared, &keys, state, now))
            .collect(),
    }
}

/// The view of `keys`, or `None` when the fleet has not heard of it.
pub fn machine<'a>(
    web: &WebState,
    shared: &'a Shared,
    keys: &MachineKeys,
    now: Instant,
) -> Option<MachineView<'a>> {
    let state = shared.fleet.machine(keys)?;
    let id = machine_id(keys);
    let skip = state.events.len().saturating_sub(RECENT);
    let mine: Vec<&CommandRecord> = shared.commands.iter().filter(|c| c.machine == id).collect();
    let commands = mine[mine.len().saturating_sub(RECENT)..].to_vec();
    Some(MachineView {
        summary: summary(web, shared, keys, state, now),
        status: state.status.as_ref().map(|(s, _)| s),
        detections: state
            .detections
            .as_ref()
            .map(|(env, at)| detections_view(env, age_s(now, *at))),
        camera_detections: state.camera.as_ref().and_then(|(cam, at)| {
            state
                .detections_of(cam.body.frame_id)
                .map(|env| detections_view(env, age_s(now, *at)))
        }),
        candidates: state.candidates.as_ref().map(|(env, at)| CandidatesView {
            frame_id: env.body.frame_id,
            capture_time_ns: env.body.capture_time_ns,
            age_s: age_s(now, *at),
            proposed: env.body.proposed,
            candidates: &env.body.candidates,
        }),
        choices: &state.choices,
        camera: state.camera.as_ref().map(|(env, at)| CameraView {
            frame_id: env.body.frame_id,
            capture_time_ns: env.body.capture_time_ns,
            age_s: age_s(now, *at),
            width: env.body.width,
            height: env.body.height,
            source_width: env.body.source_width,
            source_height: env.body.source_height,
            jpeg_bytes: env.body.jpeg.len(),
        }),
        cloud: state.cloud.as_ref().map(|(env, at)| CloudView {
            frame_id: env.body.frame_id,
            age_s: age_s(now, *at),
            logs: env.body.logs.len(),
            points: env.body.logs.iter().map(|l| l.points.len()).sum(),
        }),
        events: state
            .events
            .iter()
            .skip(skip)
            .map(|(event, at)| EventView {
                age_s: age_s(now, *at),
                text: event.describe(),
                event,
            })
            .collect(),
        commands,
    })
}

fn detections_view(env: &Envelope<Detections>, age_s: f64) -> DetectionsView<'_> {
    DetectionsView {
        frame_id: env.body.frame_id,
        capture_time_ns: env.body.capture_time_ns,
        age_s,
        image_width: env.body.image_width,
        image_height: env.body.image_height,
        logs: &env.body.logs,
    }
}
