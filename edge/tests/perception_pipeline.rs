//! End-to-end perception without a network: a moving camera over the synthetic 16-log scene ->
//! (exact) instances in a shuffled order, with dropped detections -> SORT -> the paper estimator
//! -> the proposal. Run: `cargo test -p loggrip-edge --test perception_pipeline`.

use loggrip_edge::frame::{CameraIntrinsics, Instance};
use loggrip_edge::grip::paper::PaperEstimator;
use loggrip_edge::grip::{self, SkipReason, synthetic};
use loggrip_edge::track::SortTracker;
use nalgebra::Point3;

#[test]
fn moving_camera_gives_stable_tracks_and_on_surface_proposals() {
    let mut scene = synthetic::sixteen_logs();
    scene.intrinsics = CameraIntrinsics {
        width: 640,
        height: 360,
        fx: 350.0,
        fy: 350.0,
        cx: 319.5,
        cy: 179.5,
    };
    let mut tracker = SortTracker::default();
    let mut paper = PaperEstimator::default();
    let mut id_of_log = std::collections::HashMap::new();
    let mut proposals = 0;
    let mut switches = Vec::new();
    let mut proposed_logs = Vec::new();
    let frames = 12_u32;
    for index in 0..frames {
        // The loader drives sideways (world +y) at 0.1 m per frame, looking ahead.
        let y = 0.1 * f64::from(index);
        scene.world_from_camera = synthetic::camera_pose(Point3::new(0.0, y, 2.0), 0.0, 0.346);
        let rendered = synthetic::render(&scene, u64::from(index));
        // The segmenter's order is arbitrary, and it misses log 3 in frames 5 and 6.
        let mut order: Vec<usize> = (0..rendered.instances.len()).collect();
        let shift = index as usize % order.len();
        order.rotate_left(shift);
        order.retain(|&i| !(rendered.instance_log[i] == 3 && (5..=6).contains(&index)));
        let instances: Vec<Instance> = order
            .iter()
            .map(|&i| rendered.instances[i].clone())
            .collect();
        let logs: Vec<usize> = order.iter().map(|&i| rendered.instance_log[i]).collect();

        let tracks = tracker.update(&instances);
        for (k, tracked) in tracks.per_instance.iter().enumerate() {
            let id = tracked.expect("every exact box is tracked").track_id;
            let previous = id_of_log.insert(logs[k], id);
            if previous.is_some_and(|p| p != id) {
                switches.push((index, logs[k]));
            }
        }
        let out = grip::estimate_frame(
            &mut paper,
            &rendered.frame,
            &instances,
            &tracks.per_instance,
        );
        assert_eq!(out.skips.get(SkipReason::BadPose), 0);
        if index == 0 {
            // Nothing was tracked in a previous frame yet: no candidates, no output.
            assert!(out.proposed.is_none());
            continue;
        }
        let Some(proposal) = out.proposal() else {
            continue;
        };
        proposals += 1;
        proposed_logs.push(logs[proposal.instance]);
        assert!((2.7..=6.0).contains(&proposal.range_m));
        // The proposed grip point lies on the surface of the log it was estimated from.
        let log = &scene.logs[logs[proposal.instance]];
        let axis = (log.large_end - log.small_end).normalize();
        let rel = proposal.grip_point_in_world - log.small_end;
        let s = rel.dot(&axis);
        let radial = (rel - axis * s).norm();
        let radius = log.small_diameter_m / 2.0
            + (log.large_diameter_m - log.small_diameter_m) / 2.0 * s
                / (log.large_end - log.small_end).norm();
        assert!(
            (radial - radius).abs() < 0.01,
            "frame {index}: {radial} vs {radius}"
        );
        // And its axis is the log's.
        assert!(proposal.axis_in_world.dot(&axis).abs() > 0.99);
    }
    eprintln!("identity switches (frame, log): {switches:?}; proposed logs: {proposed_logs:?}");
    // SORT's known weakness, kept visible here: the farthest row (logs 14, 15) is seen as boxes
    // ~10 px high whose visible height flickers with occlusion by the row in front; one update
    // gives the scale a large velocity (sort.py's P0 for velocities is 1e4), the next prediction
    // shrinks below IoU 0.3, and the track restarts. Every other log, and the log 3 that the
    // segmenter misses for two frames, keeps its identity.
    assert!(
        switches.iter().all(|&(_, log)| log >= 14),
        "unexpected identity switches: {switches:?}"
    );
    assert!(proposed_logs.iter().all(|log| *log < 14));
    assert!(proposals >= frames - 2, "{proposals} proposals");
}
