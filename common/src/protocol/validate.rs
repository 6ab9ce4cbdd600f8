//! Content checks run by [`super::decode`] after a payload parsed: what serde alone cannot say.

use super::edge_to_operator::{
    CameraFrame, DetectedLog, Detections, EdgeEvent, EdgeStatus, GripCandidate, GripCandidates,
    LogCloud,
};
use super::operator_to_edge::{Command, CommandReply, OperatorHeartbeat, Outcome, RejectReason};
use super::{Header, Invalid, MessageKind, WireMessage};

/// Largest image side we accept (pixels); the ZED2i's largest mode is 2208x1242.
pub const MAX_IMAGE_SIDE_PX: u32 = 8192;
/// Longest free-text field (issues, reasons, source names), bytes.
pub const MAX_TEXT_LEN: usize = 1024;
/// Most logs in one frame, candidates in one message, issues in one status.
pub const MAX_ITEMS: usize = 1024;
/// Most points of one log in a [`LogCloud`].
pub const MAX_POINTS_PER_LOG: usize = 8192;

pub(super) fn header(h: &Header) -> Result<(), Invalid> {
    h.site
        .check()
        .map_err(|e| Invalid::new("header.site", e.to_string()))?;
    h.machine
        .check()
        .map_err(|e| Invalid::new("header.machine", e.to_string()))?;
    if h.seq == 0 {
        return Err(Invalid::new("header.seq", "sequence numbers start at 1"));
    }
    Ok(())
}

fn finite(field: &str, values: &[f64]) -> Result<(), Invalid> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Invalid::new(field, "not finite"))
    }
}

fn finite32(field: &str, values: &[f32]) -> Result<(), Invalid> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Invalid::new(field, "not finite"))
    }
}

fn unit(field: &str, v: [f64; 3]) -> Result<(), Invalid> {
    finite(field, &v)?;
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if (n - 1.0).abs() > 1e-3 {
        return Err(Invalid::new(
            field,
            format!("not a unit vector (length {n:.4})"),
        ));
    }
    Ok(())
}

fn text(field: &str, s: &str) -> Result<(), Invalid> {
    if s.len() > MAX_TEXT_LEN {
        return Err(Invalid::new(
            field,
            format!("{} bytes, the limit is {MAX_TEXT_LEN}", s.len()),
        ));
    }
    Ok(())
}

fn count(field: &str, n: usize) -> Result<(), Invalid> {
    if n > MAX_ITEMS {
        return Err(Invalid::new(
            field,
            format!("{n} items, the limit is {MAX_ITEMS}"),
        ));
    }
    Ok(())
}

fn score(field: &str, s: f32) -> Result<(), Invalid> {
    if (0.0..=1.0).contains(&s) {
        Ok(())
    } else {
        Err(Invalid::new(field, format!("{s} is not in 0..=1")))
    }
}

impl WireMessage for EdgeStatus {
    const KIND: MessageKind = MessageKind::EdgeStatus;

    fn validate(&self) -> Result<(), Invalid> {
        count("issues", self.issues.len())?;
        for (i, issue) in self.issues.iter().enumerate() {
            text(&format!("issues[{i}]"), issue)?;
        }
        text("source", &self.source)?;
        finite32("frame_rate_hz", &[self.frame_rate_hz])?;
        finite("uptime_s", &[self.uptime_s])?;
        count("stage_latency", self.stage_latency.len())?;
        for (i, s) in self.stage_latency.iter().enumerate() {
            finite32(&format!("stage_latency[{i}]"), &[s.median_ms, s.p95_ms])?;
        }
        if let Some(op) = &self.controller {
            op.check()
                .map_err(|e| Invalid::new("controller", e.to_string()))?;
        }
        Ok(())
    }
}

fn detected_log(i: usize, log: &DetectedLog, width: u32, height: u32) -> Result<(), Invalid> {
    let at = |f: &str| format!("logs[{i}].{f}");
    score(&at("score"), log.score)?;
    if !log.bbox.fits(width, height) {
        return Err(Invalid::new(
            at("bbox"),
            format!("{:?} does not fit a {width}x{height} image", log.bbox),
        ));
    }
    if let Some(p) = log.mask.problem(log.bbox) {
        return Err(Invalid::new(at("mask"), p));
    }
    if let Some(s) = &log.summary {
        finite(&at("summary.centroid_world_m"), &s.centroid_world_m)?;
        unit(&at("summary.axis_world"), s.axis_world.map(f64::from))?;
        finite32(&at("summary.extent_m"), &s.extent_m)?;
    }
    Ok(())
}

fn image_side(field: &str, side: u32) -> Result<(), Invalid> {
    if side == 0 || side > MAX_IMAGE_SIDE_PX {
        return Err(Invalid::new(
            field,
            format!("{side} px is outside 1..={MAX_IMAGE_SIDE_PX}"),
        ));
    }
    Ok(())
}

impl WireMessage for CameraFrame {
    const KIND: MessageKind = MessageKind::CameraFrame;

    fn validate(&self) -> Result<(), Invalid> {
        image_side("source_width", self.source_width)?;
        image_side("source_height", self.source_height)?;
        image_side("width", self.width)?;
        image_side("height", self.height)?;
        finite32("source_intrinsics_px", &self.source_intrinsics_px)?;
        if self.source_intrinsics_px[0] <= 0.0 || self.source_intrinsics_px[1] <= 0.0 {
            return Err(Invalid::new(
                "source_intrinsics_px",
                "focal lengths must be positive",
            ));
        }
        // A JPEG starts with SOI (FF D8) and ends with EOI (FF D9); the rest is the viewer's.
        if !(self.jpeg.len() >= 4
            && self.jpeg.starts_with(&[0xFF, 0xD8])
            && self.jpeg.ends_with(&[0xFF, 0xD9]))
        {
            return Err(Invalid::new("jpeg", "not a JPEG (no start or end marker)"));
        }
        Ok(())
    }
}

impl WireMessage for LogCloud {
    const KIND: MessageKind = MessageKind::LogCloud;

    fn validate(&self) -> Result<(), Invalid> {
        finite("origin_world_m", &self.origin_world_m)?;
        if !(self.step_m.is_finite() && self.step_m > 0.0 && self.step_m <= 1.0) {
            return Err(Invalid::new(
                "step_m",
                format!("{} m is outside (0, 1]", self.step_m),
            ));
        }
        count("logs", self.logs.len())?;
        for (i, log) in self.logs.iter().enumerate() {
            if log.points.len() > MAX_POINTS_PER_LOG {
                return Err(Invalid::new(
                    format!("logs[{i}].points"),
                    format!(
                        "{} points, the limit is {MAX_POINTS_PER_LOG}",
                        log.points.len()
                    ),
                ));
            }
        }
        Ok(())
    }
}

impl WireMessage for Detections {
    const KIND: MessageKind = MessageKind::Detections;

    fn validate(&self) -> Result<(), Invalid> {
        if let Some(p) = self.world_from_camera.problem() {
            return Err(Invalid::new("world_from_camera", p));
        }
        for (field, side) in [
            ("image_width", self.image_width),
            ("image_height", self.image_height),
        ] {
            if side == 0 || side > MAX_IMAGE_SIDE_PX {
                return Err(Invalid::new(
                    field,
                    format!("{side} px is outside 1..={MAX_IMAGE_SIDE_PX}"),
                ));
            }
        }
        count("logs", self.logs.len())?;
        for (i, log) in self.logs.iter().enumerate() {
            detected_log(i, log, self.image_width, self.image_height)?;
        }
        Ok(())
    }
}

fn candidate(i: usize, c: &GripCandidate) -> Result<(), Invalid> {
    let at = |f: &str| format!("candidates[{i}].{f}");
    if c.track_ids.is_empty() {
        return Err(Invalid::new(
            at("track_ids"),
            "a candidate grips at least one log",
        ));
    }
    count(&at("track_ids"), c.track_ids.len())?;
    finite(&at("grip_surface_world_m"), &c.grip_surface_world_m)?;
    if let Some(p) = &c.grip_axis_world_m {
        finite(&at("grip_axis_world_m"), p)?;
    }
    unit(&at("axis_world"), c.axis_world)?;
    if !(c.range_m.is_finite() && c.range_m >= 0.0) {
        return Err(Invalid::new(at("range_m"), "not a finite distance"));
    }
    if let Some(p) = c.grasp.probability {
        score(&at("grasp.probability"), p)?;
    }
    if let Some(u) = &c.uncertainty {
        let v = [u.radial_m, u.axial_m, u.vertical_m];
        if !v.iter().all(|x| x.is_finite() && *x >= 0.0) {
            return Err(Invalid::new(
                at("uncertainty"),
                "not finite and non-negative",
            ));
        }
    }
    Ok(())
}

impl WireMessage for GripCandidates {
    const KIND: MessageKind = MessageKind::GripCandidates;

    fn validate(&self) -> Result<(), Invalid> {
        count("candidates", self.candidates.len())?;
        for (i, c) in self.candidates.iter().enumerate() {
            candidate(i, c)?;
            if self.candidates[..i].iter().any(|o| o.id == c.id) {
                return Err(Invalid::new(format!("candidates[{i}].id"), "duplicate id"));
            }
        }
        if let Some(p) = self.proposed
            && !self.candidates.iter().any(|c| c.id == p)
        {
            return Err(Invalid::new(
                "proposed",
                format!("{p} is not among the candidates"),
            ));
        }
        Ok(())
    }
}

fn reason(field: &str, r: &RejectReason) -> Result<(), Invalid> {
    match r {
        RejectReason::Malformed { detail } | RejectReason::NotAuthorized { detail } => {
            text(field, detail)
        }
        RejectReason::WrongMachine { site, machine } => {
            text(field, site)?;
            text(field, machine)
        }
        RejectReason::NoControl { holder: Some(h) } | RejectReason::ControlHeld { holder: h } => {
            h.check().map_err(|e| Invalid::new(field, e.to_string()))
        }
        _ => Ok(()),
    }
}

impl WireMessage for EdgeEvent {
    const KIND: MessageKind = MessageKind::EdgeEvent;

    fn validate(&self) -> Result<(), Invalid> {
        let op = |field: &str, o: &super::OperatorId| {
            o.check().map_err(|e| Invalid::new(field, e.to_string()))
        };
        match self {
            Self::GripStarted { track_ids, by, .. } => {
                count("track_ids", track_ids.len())?;
                op("by", by)
            }
            Self::GripFailed { reason, .. } => text("reason", reason),
            Self::CommandRejected {
                operator,
                command,
                reason: r,
            } => {
                op("operator", operator)?;
                text("command", command)?;
                reason("reason", r)
            }
            Self::CommandAccepted {
                operator, command, ..
            } => {
                op("operator", operator)?;
                text("command", command)
            }
            Self::ChoicesChanged {
                rejected_tracks, ..
            } => count("rejected_tracks", rejected_tracks.len()),
            Self::ModeChanged { by: Some(by), .. } => op("by", by),
            Self::ControlChanged { holder: Some(h) } => op("holder", h),
            Self::GripDone { .. }
            | Self::LogLoaded { .. }
            | Self::ModeChanged { by: None, .. }
            | Self::ControlChanged { holder: None } => Ok(()),
        }
    }
}

impl WireMessage for Command {
    const KIND: MessageKind = MessageKind::Command;

    fn validate(&self) -> Result<(), Invalid> {
        self.operator
            .check()
            .map_err(|e| Invalid::new("operator", e.to_string()))
    }
}

impl WireMessage for CommandReply {
    const KIND: MessageKind = MessageKind::CommandReply;

    fn validate(&self) -> Result<(), Invalid> {
        if let Some(o) = &self.operator {
            o.check()
                .map_err(|e| Invalid::new("operator", e.to_string()))?;
        }
        match &self.outcome {
            Outcome::Accepted { .. } => Ok(()),
            Outcome::Rejected { reason: r } => reason("outcome.reason", r),
        }
    }
}

impl WireMessage for OperatorHeartbeat {
    const KIND: MessageKind = MessageKind::OperatorHeartbeat;

    fn validate(&self) -> Result<(), Invalid> {
        self.operator
            .check()
            .map_err(|e| Invalid::new("operator", e.to_string()))
    }
}
