//! A recording made from protocol messages, read back by an independent reader: the `rerun`
//! CLI of the `rerun-sdk` wheel at our rerun version (`pip install rerun-sdk==0.36.3`). Without
//! the CLI the file is still checked to exist and grow; the reader part says SKIPPED loudly.
#![allow(clippy::unwrap_used)]

use std::process::Command;
use std::time::{Duration, Instant};

use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, DetectedLog, Detections, EdgeEvent, GraspClass, GraspConditions, GraspVerdict,
    GripCandidate, GripCandidates, GripMethod, LogCloud, Mode, TrackCloud,
};
use loggrip_common::protocol::keys::{Channel, MachineKeys};
use loggrip_common::protocol::{
    BoxPx, CandidateId, OperatorId, Pose, RleMask, Sender, SessionEpoch, TrackId, WireMessage,
};
use loggrip_record::{RecordConfig, Recorder, recordings_in};

const W: u32 = 1280;
const H: u32 = 720;

fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let rgb: Vec<u8> = (0..w * h).flat_map(|i| [(i % 251) as u8, 90, 40]).collect();
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 70)
        .encode(&rgb, w, h, image::ExtendedColorType::Rgb8)
        .unwrap();
    out
}

struct Feed {
    keys: MachineKeys,
    sender: Sender,
}

impl Feed {
    fn put<M: WireMessage>(&mut self, rec: &mut Recorder, channel: Channel, body: M, now: Instant) {
        let bytes = self.sender.encode(body, 0).unwrap();
        rec.sample(&self.keys.key(channel), &bytes, now).unwrap();
    }
}

fn frame(rec: &mut Recorder, feed: &mut Feed, frame_id: u64, now: Instant) {
    let t_ns = 1_800_000_000_000_000_000 + frame_id as i64 * 74_000_000;
    let bbox = BoxPx {
        u_min: 400,
        v_min: 300,
        u_max: 799,
        v_max: 339,
    };
    let pixels: Vec<u32> = (300..340)
        .flat_map(|v| (400..800).map(move |u| v * W + u))
        .collect();
    feed.put(
        rec,
        Channel::Detections,
        Detections {
            frame_id,
            capture_time_ns: t_ns,
            world_from_camera: Pose {
                translation_m: [frame_id as f64 * 0.1, 0.0, 2.0],
                rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            },
            image_width: W,
            image_height: H,
            logs: vec![DetectedLog {
                track_id: TrackId(3),
                score: 0.9,
                bbox,
                mask: RleMask::from_sorted_pixels(bbox, W, &pixels),
                summary: None,
            }],
        },
        now,
    );
    feed.put(
        rec,
        Channel::Candidates,
        GripCandidates {
            frame_id,
            capture_time_ns: t_ns,
            candidates: vec![GripCandidate {
                id: CandidateId(frame_id + 1),
                track_ids: vec![TrackId(3)],
                method: GripMethod::Paper,
                grip_surface_world_m: [4.0, 1.0, 0.3],
                grip_axis_world_m: None,
                axis_world: [0.0, 1.0, 0.0],
                range_m: 4.2,
                grasp: GraspVerdict {
                    verdict: GraspClass::Graspable,
                    conditions: GraspConditions::default(),
                    probability: None,
                },
                uncertainty: None,
                ttl_ms: 2000,
            }],
            proposed: Some(CandidateId(frame_id + 1)),
        },
        now,
    );
    feed.put(
        rec,
        Channel::CameraJpeg,
        CameraFrame {
            frame_id,
            capture_time_ns: t_ns,
            source_width: W,
            source_height: H,
            source_intrinsics_px: [700.0, 700.0, 640.0, 360.0],
            width: 320,
            height: 180,
            jpeg: jpeg(320, 180),
        },
        now,
    );
    feed.put(
        rec,
        Channel::Cloud,
        LogCloud {
            frame_id,
            capture_time_ns: t_ns,
            origin_world_m: [0.0, 0.0, 2.0],
            step_m: 0.01,
            logs: vec![TrackCloud {
                track_id: TrackId(3),
                points: (0..100).map(|i| [400, i * 4 - 200, -170]).collect(),
            }],
        },
        now,
    );
}

#[test]
fn a_machine_session_becomes_one_rrd_with_every_view() {
    let dir = tempfile::tempdir().unwrap();
    let mut rec = Recorder::new(RecordConfig {
        dir: Some(dir.path().to_path_buf()),
        connect: None,
    })
    .unwrap();
    let keys = MachineKeys::new("it".parse().unwrap(), "rec-1".parse().unwrap());
    let mut feed = Feed {
        keys: keys.clone(),
        sender: Sender::new(keys.site.clone(), keys.machine.clone(), SessionEpoch(77)),
    };
    let t0 = Instant::now();
    for i in 0..10 {
        frame(&mut rec, &mut feed, i, t0 + Duration::from_millis(i * 74));
    }
    let anna: OperatorId = "anna@cabin".parse().unwrap();
    feed.put(
        &mut rec,
        Channel::Events,
        EdgeEvent::CommandAccepted {
            operator: anna.clone(),
            command: "Approve C5".into(),
            mode: Mode::SemiAuto,
        },
        t0 + Duration::from_secs(2),
    );
    feed.put(
        &mut rec,
        Channel::Events,
        EdgeEvent::GripDone {
            candidate: CandidateId(5),
            logs_lifted: 1,
        },
        t0 + Duration::from_secs(2),
    );
    // The operator rejects the log: its candidates are drawn as rejected from then on.
    feed.put(
        &mut rec,
        Channel::Events,
        EdgeEvent::ChoicesChanged {
            selected_track: None,
            rejected_tracks: vec![TrackId(3)],
        },
        t0 + Duration::from_secs(2),
    );
    frame(&mut rec, &mut feed, 10, t0 + Duration::from_millis(2100));
    // Garbage is refused with the key named, and records nothing.
    let err = rec
        .sample(&keys.key(Channel::Detections), b"\x01\x02garbage", t0)
        .unwrap_err();
    assert!(err.to_string().contains("rec-1/detections"), "{err}");
    // The flush every second has written data already, before the recording is closed.
    let files = recordings_in(dir.path()).unwrap();
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().unwrap().to_string_lossy().into_owned();
    assert!(name.starts_with("it_rec-1_"), "{name}");
    assert!(std::fs::metadata(&files[0]).unwrap().len() > 1000);

    // A new edge epoch is a new recording.
    let mut feed2 = Feed {
        keys: keys.clone(),
        sender: Sender::new(keys.site.clone(), keys.machine.clone(), SessionEpoch(78)),
    };
    frame(&mut rec, &mut feed2, 0, t0 + Duration::from_secs(3));
    rec.close();
    let files = recordings_in(dir.path()).unwrap();
    assert_eq!(files.len(), 2, "{files:?}");

    if read_back_with_the_rerun_cli(&files[0]) {
        check_a_cut_recording(&files[0], dir.path());
    }
}

/// `rerun rrd verify` accepts the file and `rerun rrd print` finds every view's entity and the
/// rejected label; `false` (SKIPPED) without the rerun CLI.
fn read_back_with_the_rerun_cli(file: &std::path::Path) -> bool {
    let Ok(out) = Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(file)
        .output()
    else {
        println!("SKIPPED: the rerun CLI is not installed (pip install rerun-sdk==0.36.3)");
        return false;
    };
    assert!(
        out.status.success(),
        "rerun rrd verify refused the recording:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let out = Command::new("rerun")
        .args(["rrd", "print", "--verbose"])
        .arg(file)
        .output()
        .unwrap();
    let printed =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    for entity in [
        "/world/camera/image",
        "/world/camera/image/segmentation",
        "/world/camera/image/boxes",
        "/world/logs",
        "/world/candidates",
        "/world/grapple",
        "/log",
        "/metrics/latency_ms",
    ] {
        assert!(
            printed.contains(entity),
            "{entity} missing from the recording:\n{}",
            &printed[..printed.len().min(4000)]
        );
    }
    // The labels themselves: the data, printed at the most verbose level.
    let out = Command::new("rerun")
        .args(["rrd", "print", "-vvv"])
        .arg(file)
        .output()
        .unwrap();
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(
        printed.contains("(rejected)"),
        "no candidate labelled rejected:\n{}",
        &printed[..printed.len().min(4000)]
    );
    println!("rerun rrd verify: ok; entities present");

    true
}

/// What a reader makes of a recording cut short (an operator killed mid-write).
fn check_a_cut_recording(full: &std::path::Path, dir: &std::path::Path) {
    // `verify` refuses it (no footer), `print` still reads every complete chunk before the cut.
    let bytes = std::fs::read(full).unwrap();
    let cut = dir.join("cut.rrd");
    std::fs::write(&cut, &bytes[..bytes.len() * 6 / 10]).unwrap();
    let verify = Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(&cut)
        .output()
        .unwrap();
    assert!(!verify.status.success());
    let why = String::from_utf8_lossy(&verify.stderr).into_owned()
        + &String::from_utf8_lossy(&verify.stdout);
    assert!(why.contains("footer"), "{why}");
    let out = Command::new("rerun")
        .args(["rrd", "print"])
        .arg(&cut)
        .output()
        .unwrap();
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(
        printed.contains("/world/camera/image") && printed.contains("/world/logs"),
        "{printed}"
    );
    println!("a recording cut at 60 %: verify refuses it (no footer), print reads its chunks");
}
