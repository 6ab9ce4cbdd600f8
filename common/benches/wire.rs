//! Prints the encoded size of a typical message of every kind, as a Markdown table (the one in
//! docs/protocol.md), and the time to encode and decode each.
//!
//! Run: `cargo bench -p loggrip-common --bench wire`

use std::time::Instant;

use loggrip_common::protocol::edge_to_operator::{
    DetectedLog, Detections, EdgeEvent, EdgeStatus, GraspClass, GraspConditions, GraspVerdict,
    GripCandidate, GripCandidates, GripMethod, GripUncertainty, Health, LogSummary, Mode, Stage,
    StageLatency,
};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command, CommandReply, ControlToken, OperatorHeartbeat, Outcome,
};
use loggrip_common::protocol::{
    BoxPx, CandidateId, MachineId, OperatorId, Pose, RleMask, Sender, SessionEpoch, SiteId,
    TrackId, WireMessage, decode, encode,
};

const W: u32 = 1280;

/// A log seen side-on: a 340x60 px rounded box, like a 4 m log at 4 m range.
fn log(k: u32) -> DetectedLog {
    let (cx, cy, hw, hh) = (
        200.0 + 90.0 * f64::from(k % 10),
        300.0 + 30.0 * f64::from(k % 12),
        170.0,
        30.0,
    );
    let bbox = BoxPx {
        u_min: (cx - hw) as u32,
        v_min: (cy - hh) as u32,
        u_max: (cx + hw) as u32,
        v_max: (cy + hh) as u32,
    };
    let mut pixels = Vec::new();
    for v in bbox.v_min..=bbox.v_max {
        for u in bbox.u_min..=bbox.u_max {
            let x = (f64::from(u) - cx) / hw;
            let y = (f64::from(v) - cy) / hh;
            // A ragged boundary, as a real segmenter's.
            let wobble = 0.04 * (f64::from(u) * 0.7).sin();
            if x.powi(4) + y * y <= 1.0 + wobble {
                pixels.push(v * W + u);
            }
        }
    }
    DetectedLog {
        track_id: TrackId(u64::from(k) + 100),
        score: 0.87,
        bbox,
        mask: RleMask::from_sorted_pixels(bbox, W, &pixels),
        summary: Some(LogSummary {
            centroid_world_m: [12.3, -4.5, 0.21],
            axis_world: [0.6, 0.8, 0.0],
            extent_m: [3.7, 0.31, 0.25],
            point_count: 9000,
        }),
    }
}

fn candidate(k: u64) -> GripCandidate {
    GripCandidate {
        id: CandidateId(5000 + k),
        track_ids: vec![TrackId(100 + k)],
        method: GripMethod::Fused,
        grip_surface_world_m: [12.3, -4.5, 0.36],
        grip_axis_world_m: Some([12.3, -4.5, 0.2]),
        axis_world: [0.6, 0.8, 0.0],
        range_m: 4.2,
        grasp: GraspVerdict {
            verdict: GraspClass::Graspable,
            conditions: GraspConditions::ALL,
            probability: Some(0.93),
        },
        uncertainty: Some(GripUncertainty {
            radial_m: 0.03,
            axial_m: 0.12,
            vertical_m: 0.02,
        }),
        ttl_ms: 2000,
    }
}

fn row<M: WireMessage>(sender: &mut Sender, name: &str, rate: &str, body: M) {
    let env = sender.seal(body, 1_765_000_000_000_000_000);
    let bytes = encode(&env).expect("encodes");
    let n = 2000;
    let t0 = Instant::now();
    for _ in 0..n {
        std::hint::black_box(encode(&env).expect("encodes"));
    }
    let enc_us = t0.elapsed().as_secs_f64() * 1e6 / f64::from(n);
    let t0 = Instant::now();
    for _ in 0..n {
        std::hint::black_box(decode::<M>(&bytes).expect("decodes"));
    }
    let dec_us = t0.elapsed().as_secs_f64() * 1e6 / f64::from(n);
    println!(
        "| {name} | {rate} | {} | {enc_us:.1} | {dec_us:.1} |",
        bytes.len()
    );
}

// A flat list of one example per message kind reads best as one function.
#[allow(clippy::too_many_lines)]
fn main() {
    let mut s = Sender::new(
        SiteId::new("landing-7").expect("id"),
        MachineId::new("fwd-02").expect("id"),
        SessionEpoch(0x1234_5678_9abc_def0),
    );
    let anna = OperatorId::new("anna@cabin-2").expect("id");
    println!("| message | rate | bytes | encode (µs) | decode (µs) |");
    println!("|---|---|---|---|---|");
    row(
        &mut s,
        "EdgeStatus",
        "1 Hz",
        EdgeStatus {
            mode: Mode::SemiAuto,
            health: Health::Ok,
            issues: vec![],
            frame_rate_hz: 14.8,
            stage_latency: [
                Stage::Capture,
                Stage::Segment,
                Stage::Track,
                Stage::Grip,
                Stage::Publish,
            ]
            .into_iter()
            .map(|stage| StageLatency {
                stage,
                median_ms: 12.5,
                p95_ms: 20.1,
            })
            .collect(),
            controller: Some(anna.clone()),
            frames_total: 123_456,
            uptime_s: 8230.5,
            source: "sim:unorganized".into(),
        },
    );
    for n in [1u32, 5, 16] {
        row(
            &mut s,
            &format!("Detections, {n} logs"),
            "per frame",
            Detections {
                frame_id: 1234,
                capture_time_ns: 1_765_000_000_000_000_000,
                world_from_camera: Pose::IDENTITY,
                image_width: W,
                image_height: 720,
                logs: (0..n).map(log).collect(),
            },
        );
    }
    row(
        &mut s,
        "GripCandidates, 5",
        "per frame",
        GripCandidates {
            frame_id: 1234,
            capture_time_ns: 1_765_000_000_000_000_000,
            candidates: (0..5).map(candidate).collect(),
            proposed: Some(CandidateId(5000)),
        },
    );
    row(
        &mut s,
        "EdgeEvent (GripStarted)",
        "on event",
        EdgeEvent::GripStarted {
            candidate: CandidateId(5000),
            track_ids: vec![TrackId(100)],
            by: anna.clone(),
        },
    );
    let token = ControlToken {
        edge_epoch: SessionEpoch(0x1234_5678_9abc_def0),
        nonce: 0xdead_beef_cafe_f00d,
    };
    row(
        &mut s,
        "Command (Approve)",
        "on demand",
        Command {
            operator: anna.clone(),
            control_token: Some(token),
            action: Action::Approve {
                candidate: CandidateId(5000),
                edge_epoch: SessionEpoch(0x1234_5678_9abc_def0),
            },
        },
    );
    row(
        &mut s,
        "OperatorHeartbeat",
        "10 Hz",
        OperatorHeartbeat {
            operator: anna.clone(),
            control_token: Some(token),
        },
    );
    row(
        &mut s,
        "CommandReply (Accepted)",
        "per command",
        CommandReply {
            operator: Some(anna),
            command_epoch: SessionEpoch(42),
            command_seq: 17,
            outcome: Outcome::Accepted {
                mode: Mode::SemiAuto,
                control_token: None,
            },
        },
    );
}
