//! The evaluation (`loggrip-edge eval`) as a library: a few frames of each simulated experiment
//! give finite numbers in the issue's JSON shape; the `--estimates` lines recompute the figures;
//! bad input is counted, never a panic. Run: `cargo test -p loggrip-edge --test eval_pipeline`.

use std::collections::VecDeque;

use indicatif::ProgressBar;
use loggrip_common::graspable::Grapple;
use loggrip_edge::eval::cli::{EvalArgs, evaluate_args};
use loggrip_edge::eval::pipeline::{EstimateLine, EvalConfig, EvalError, EvalHooks, evaluate};
use loggrip_edge::eval::report::{MethodReport, WithinSigma};
use loggrip_edge::eval::{ErrorAccumulator, estimate_error, methods, true_grips};
use loggrip_edge::frame::{CameraIntrinsics, Frame, Instance, LogTruth, SegmentError, Segmenter};
use loggrip_edge::grip::fused::FusedConfig;
use loggrip_edge::grip::{SelectionConfig, synthetic};
use loggrip_edge::sim::{FrameSource, SourceError, SourceOptions, open_source};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};

fn args(source: &str, frames: u64) -> EvalArgs {
    EvalArgs {
        source: source.to_owned(),
        frames: Some(frames),
        method: "all".to_owned(),
        segmenter: methods::SegmenterArgs::default(),
        min_score: 0.0,
        seed: None,
        threads: Some(2),
        json: true,
        estimates: None,
        quiet: true,
        bundles: "on".to_owned(),
        grip_threads: 0,
        hook: None,
    }
}

#[test]
fn the_hook_counts_the_logs_it_lifts_and_grips_with_one_method() {
    // The dense pile's first 160 frames: the hook grips twice or more (one grip per 8 s).
    let mut a = args("sim:dense", 160);
    a.method = "fused".to_owned();
    a.hook = Some(8.0);
    let report = evaluate_args(&a).expect("eval runs");
    let h = report.hook.expect("a hook report");
    assert_eq!(h.logs_at_start, 10);
    assert!(h.grips >= 2, "{h:?}");
    assert_eq!(h.missed, 0, "{h:?}");
    assert!(h.logs_lifted >= h.grips, "{h:?}");
    assert_eq!(h.logs_left, h.logs_at_start - h.logs_lifted, "{h:?}");
    let json = serde_json::to_value(&report).expect("json");
    assert_eq!(json["hook"]["grips"], h.grips);
    // Every grip changes the world: one method at a time, and a positive cycle.
    let mut both = args("sim:dense", 5);
    both.hook = Some(8.0);
    let e = evaluate_args(&both).expect_err("two methods");
    assert!(e.to_string().contains("one method"), "{e}");
    let mut bad = args("sim:dense", 5);
    bad.method = "paper".to_owned();
    bad.hook = Some(0.0);
    let e = evaluate_args(&bad).expect_err("zero cycle");
    assert!(e.to_string().contains("positive"), "{e}");
}

fn assert_finite_numbers(value: &serde_json::Value, path: &str) {
    match value {
        serde_json::Value::Number(n) => {
            assert!(n.as_f64().is_some_and(f64::is_finite), "{path} = {n}");
        }
        serde_json::Value::Object(map) => {
            for (k, v) in map {
                assert_finite_numbers(v, &format!("{path}.{k}"));
            }
        }
        serde_json::Value::Array(items) => {
            for (i, v) in items.iter().enumerate() {
                assert_finite_numbers(v, &format!("{path}[{i}]"));
            }
        }
        serde_json::Value::Null => panic!("{path} is null"),
        _ => {}
    }
}

fn assert_issue_shape(v: &serde_json::Value, source: &str, frames: u64) {
    assert_eq!(v["source"], source);
    assert_eq!(v["frames"], frames);
    let methods = v["methods"].as_object().expect("methods object");
    let mut names: Vec<&str> = methods.keys().map(String::as_str).collect();
    let mut known = methods::METHODS.to_vec();
    names.sort_unstable();
    known.sort_unstable();
    assert_eq!(names, known);
    for (name, m) in methods {
        assert!(m["estimates"].is_u64(), "{name}.estimates");
        for k in ["radial", "axial", "vertical"] {
            assert!(m["rmse_m"][k].is_f64(), "{name}.rmse_m.{k}");
        }
        for k in ["roll", "yaw"] {
            assert!(m["rmse_rad"][k].is_f64(), "{name}.rmse_rad.{k}");
        }
        assert!(m["graspable_pct"].is_f64() && m["on_border_pct"].is_f64());
        for stage in ["segment", "track", "grip"] {
            for k in ["median", "p95"] {
                assert!(m["stage_ms"][stage][k].is_f64(), "{name}.{stage}.{k}");
            }
        }
    }
    assert_finite_numbers(v, "report");
}

#[test]
fn each_experiment_gives_finite_numbers_in_the_issues_shape() {
    let mut total_estimates = 0;
    for source in ["sim:sparse", "sim:dense", "sim:unorganized"] {
        let frames = 6;
        let report = evaluate_args(&args(source, frames)).expect("eval runs");
        let v = serde_json::to_value(&report).expect("json");
        assert_issue_shape(&v, source, frames);
        let paper = &report.methods["paper"];
        assert!(
            paper.stage_ms.segment.median > 0.0,
            "{source}: segment time"
        );
        assert!(paper.stage_ms.grip.p95 >= paper.stage_ms.grip.median);
        assert!(paper.accuracy.estimates <= frames);
        assert!(paper.all_candidates.estimates >= paper.accuracy.estimates);
        total_estimates += paper.accuracy.estimates;
        assert!(report.to_table().contains("RMSE radial (m)"));
    }
    assert!(total_estimates > 0, "no proposal in 3 x 6 frames");
}

#[test]
fn estimate_lines_recompute_the_figures() {
    let path = std::env::temp_dir().join(format!("loggrip-eval-{}.jsonl", std::process::id()));
    // 60 frames: since 6d1181f the first 24 (a world of their own: `--frames` sets the drive)
    // give the fused method no proposal; 60 give it 7.
    let mut a = args("sim:dense", 60);
    a.estimates = Some(path.clone());
    let report = evaluate_args(&a).expect("eval runs");
    let text = std::fs::read_to_string(&path).expect("estimates file");
    std::fs::remove_file(&path).ok();

    let lines: Vec<EstimateLine> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect();
    // The raw keys are the issue's.
    let first: serde_json::Value =
        serde_json::from_str(text.lines().next().expect("some estimates")).expect("json");
    for key in [
        "t",
        "frame",
        "method",
        "track",
        "grip_surface",
        "grip_axis",
        "axis",
    ] {
        assert!(first.get(key).is_some(), "missing {key}");
    }
    // Recompute each method's proposal RMSEs from the lines and the world's logs.
    let source = open_source("sim:dense", &SourceOptions::default()).expect("source");
    let truths = true_grips(&source.logs_truth().expect("truth"));
    for (name, report) in &report.methods {
        let proposed: Vec<&EstimateLine> = lines
            .iter()
            .filter(|l| l.proposed && l.method == *name)
            .collect();
        assert_eq!(proposed.len() as u64, report.frames_with_proposal, "{name}");
        assert!(!proposed.is_empty(), "{name}: no proposals");
        let mut frames: Vec<u64> = proposed.iter().map(|l| l.frame).collect();
        frames.dedup();
        assert_eq!(
            frames.len(),
            proposed.len(),
            "{name}: at most one proposal per frame"
        );
        let mut acc = ErrorAccumulator::default();
        for l in &proposed {
            if name == "paper" {
                assert!(l.grip_axis.is_none(), "the paper method has no axis point");
                assert!(l.sigma.is_none());
            } else {
                assert!(l.grip_axis.is_some() && l.sigma.is_some() && l.ends_seen.is_some());
            }
            let axis = Vector3::from(l.axis);
            assert!((axis.norm() - 1.0).abs() < 1e-9);
            let e = estimate_error(
                &Point3::from(l.grip_surface),
                &axis,
                &truths,
                &Grapple::default(),
            )
            .expect("scored");
            // The line's own error is the same.
            let [axial, radial, vertical] = l.error.expect("a scored line has its error");
            assert!((axial - e.axial_m).abs() < 1e-9 && (radial - e.radial_m).abs() < 1e-9);
            assert!((vertical - e.vertical_m).abs() < 1e-9);
            // So are the true log it was scored against and the axis's error.
            assert_eq!(l.true_log, Some(e.log_id), "{name}: frame {}", l.frame);
            let [roll, yaw] = l.axis_error_rad.expect("a scored line has its axis error");
            assert!((roll - e.roll_rad).abs() < 1e-9 && (yaw - e.yaw_rad).abs() < 1e-9);
            acc.add(&e);
        }
        let s = acc.summary();
        let a = &report.accuracy;
        assert_eq!(s.estimates, a.estimates, "{name}");
        assert!((s.rmse_axial_m - a.rmse_m.axial).abs() < 1e-9);
        assert!((s.rmse_radial_m - a.rmse_m.radial).abs() < 1e-9);
        assert!((s.rmse_yaw_rad - a.rmse_rad.yaw).abs() < 1e-9);
        assert!((s.graspable_pct - a.graspable_pct).abs() < 1e-9);

        check_machine_frame_figures(name, report, &proposed);
        if name == "fused" {
            check_proposable_figures(report, &lines);
        } else {
            assert!(report.proposable_within_one_sigma.is_none());
        }
    }
}

/// The lines' machine-frame errors give the report's machine-frame RMSE and, with the sigmas,
/// its calibration figures.
fn check_machine_frame_figures(name: &str, report: &MethodReport, proposed: &[&EstimateLine]) {
    let machine: Vec<[f64; 3]> = proposed
        .iter()
        .map(|l| l.machine_error.expect("the simulator knows the true pose"))
        .collect();
    let rms = |axis: usize| {
        (machine.iter().map(|e| e[axis] * e[axis]).sum::<f64>() / machine.len() as f64).sqrt()
    };
    assert!(
        (rms(0) - report.machine_frame.rmse_m.axial).abs() < 1e-9,
        "{name}"
    );
    assert!(
        (rms(1) - report.machine_frame.rmse_m.radial).abs() < 1e-9,
        "{name}"
    );
    match &report.within_one_sigma {
        None => assert_eq!(name, "paper", "only the paper method reports no sigma"),
        Some(c) => check_calibration(name, c, proposed),
    }
}

/// The lines' machine-frame errors and sigmas give `c`.
fn check_calibration(name: &str, c: &WithinSigma, lines: &[&EstimateLine]) {
    assert_eq!(c.estimates as usize, lines.len(), "{name}");
    // Sigma order: radial, axial, vertical; error order: axial, radial, vertical.
    let pairs = |axis: usize| {
        let error_axis = [1, 0, 2][axis];
        lines.iter().map(move |l| {
            let e = l.machine_error.expect("the simulator knows the true pose");
            (e[error_axis], l.sigma.expect("sigma")[axis])
        })
    };
    let n = lines.len() as f64;
    for axis in 0..3 {
        let within = pairs(axis).filter(|(e, s)| e.abs() <= *s).count() as f64;
        let within_two = pairs(axis).filter(|(e, s)| e.abs() <= 2.0 * s).count() as f64;
        let z_rms = (pairs(axis).map(|(e, s)| (e / s).powi(2)).sum::<f64>() / n).sqrt();
        let pct = [c.radial_pct, c.axial_pct, c.vertical_pct][axis];
        assert!(
            (100.0 * within / n - pct).abs() < 1e-9,
            "{name} axis {axis}"
        );
        assert!((100.0 * within_two / n - c.within_two_pct[axis]).abs() < 1e-9);
        assert!((z_rms - c.z_rms[axis]).abs() < 1e-9, "{name} axis {axis}");
        assert!(c.within_two_pct[axis] >= pct && c.z_rms[axis] > 0.0);
        // The per-log counts hold every estimate once, and the bootstrap over those logs
        // brackets the shares.
        let within_by_log: u64 = c.per_log.iter().map(|l| l.within_one[axis]).sum();
        assert_eq!(within_by_log, within as u64, "{name} axis {axis}");
        for (share, [lo, hi]) in [
            (pct, c.interval_95_pct[axis]),
            (
                c.log_weighted_pct[axis],
                c.log_weighted_interval_95_pct[axis],
            ),
        ] {
            assert!(
                (0.0..=100.0).contains(&lo) && lo <= share + 1e-9 && share <= hi + 1e-9,
                "{name} axis {axis}: {share} outside [{lo}, {hi}]"
            );
        }
    }
    assert_eq!(c.per_log.len() as u64, c.logs, "{name}");
    assert_eq!(
        c.per_log.iter().map(|l| l.estimates).sum::<u64>(),
        c.estimates,
        "{name}"
    );
}

/// The fused method's proposable candidates (scored, sure enough to propose) are the ones its
/// second calibration figure counts, and each names where its model's ends lie.
fn check_proposable_figures(report: &MethodReport, lines: &[EstimateLine]) {
    let config = FusedConfig::default();
    let fused: Vec<&EstimateLine> = lines.iter().filter(|l| l.method == "fused").collect();
    let proposable: Vec<&EstimateLine> = fused
        .iter()
        .copied()
        .filter(|l| l.proposable && l.error.is_some())
        .collect();
    // What the lines call proposable passes the method's thresholds. Some that pass them may
    // be held back (a track with too few frames or grips yet; in these 24 frames none is since
    // the contact gap counts: the unit tests of `grip::fused` hold a track back).
    // Along the axis the limit bounds the gate's figure too, which the fused method gives.
    let passing = |l: &&EstimateLine| {
        l.grasp_probability
            .is_some_and(|p| p >= config.min_grasp_probability)
            && l.sigma
                .is_some_and(|s| s.iter().zip(config.max_sigma_m).all(|(s, m)| *s <= m))
            && l.axial_gate_m
                .is_some_and(|gate| gate <= config.max_sigma_m[1])
    };
    assert!(proposable.iter().all(passing));
    assert!(fused.iter().filter(|l| l.proposed).all(|l| l.proposable));
    assert!(
        proposable.len() as u64 >= report.frames_with_proposal,
        "every proposal is proposable"
    );
    let c = report
        .proposable_within_one_sigma
        .as_ref()
        .expect("the fused method reports the proposable candidates' calibration");
    check_calibration("fused proposable", c, &proposable);
    for l in &proposable {
        let [at_small, at_large] = l.machine_end_error_m.expect("a modelled log's end errors");
        assert!(at_small.is_finite() && at_large.is_finite());
        assert!(l.large_end_wrong.is_some() && l.range_m > 0.0);
    }
}

/// Frames of the synthetic 16-log scene, some of them broken on purpose.
struct BadSource {
    intrinsics: CameraIntrinsics,
    logs: Vec<LogTruth>,
    frames: VecDeque<Result<Frame, SourceError>>,
}

/// The frame's true instances, plus an empty mask and a one-pixel mask in every frame but the
/// depthless one (4); fails on frame 8.
struct BadSegmenter {
    by_frame: Vec<Vec<Instance>>,
}

impl FrameSource for BadSource {
    fn intrinsics(&self) -> CameraIntrinsics {
        self.intrinsics
    }
    fn next_frame(&mut self) -> Option<Result<Frame, SourceError>> {
        self.frames.pop_front()
    }
    fn logs_truth(&self) -> Option<Vec<LogTruth>> {
        Some(self.logs.clone())
    }
    fn frame_rate_hz(&self) -> f64 {
        5.0
    }
    fn len_hint(&self) -> Option<u64> {
        Some(self.frames.len() as u64)
    }
}

impl Segmenter for BadSegmenter {
    fn name(&self) -> &'static str {
        "test"
    }
    fn mask_shortfall_px(&self) -> u32 {
        0
    }
    fn segment(&mut self, frame: &Frame) -> Result<Vec<Instance>, SegmentError> {
        let index = frame.index as usize;
        if index == 8 {
            return Err(SegmentError::Backend {
                frame: frame.index,
                detail: "broken on purpose".into(),
            });
        }
        let w = frame.intrinsics.width;
        let mut out = self.by_frame.get(index).cloned().unwrap_or_default();
        if index == 4 {
            // The frame without depth: only its true instances, so that the estimator can tell
            // "no valid depth under any instance" (an empty mask would count as tried).
            return Ok(out);
        }
        out.push(Instance {
            score: 0.5,
            pixels: vec![],
            bbox_px: [10, 10, 30, 20],
        });
        let one = (frame.intrinsics.height - 5) * w + w / 2;
        out.push(Instance::from_pixels(0.5, vec![one], w).expect("one pixel"));
        Ok(out)
    }
}

fn bad_input() -> (BadSource, BadSegmenter) {
    let mut scene = synthetic::sixteen_logs();
    scene.intrinsics = CameraIntrinsics {
        width: 640,
        height: 360,
        fx: 350.0,
        fy: 350.0,
        cx: 319.5,
        cy: 179.5,
    };
    let mut frames = VecDeque::new();
    let mut by_frame = Vec::new();
    for index in 0..10_u64 {
        scene.world_from_camera =
            synthetic::camera_pose(Point3::new(0.0, 0.05 * index as f64, 2.0), 0.0, 0.346);
        let rendered = synthetic::render(&scene, index);
        let mut frame = rendered.frame;
        frame.index = index;
        frame.stamp_s = 0.2 * index as f64;
        by_frame.push(rendered.instances);
        match index {
            // No valid depth anywhere.
            4 => frame.depth_m.iter_mut().for_each(|d| *d = f32::NAN),
            // A NaN pose.
            5 => {
                frame.world_from_camera = Isometry3::from_parts(
                    Translation3::new(f64::NAN, 0.0, 2.0),
                    UnitQuaternion::new_unchecked(Quaternion::new(f64::NAN, 0.0, 0.0, 0.0)),
                );
            }
            _ => {}
        }
        if index == 6 {
            frames.push_back(Err(SourceError::Parse {
                path: "rgb.txt".into(),
                line: 7,
                message: "broken on purpose".into(),
            }));
        } else {
            frames.push_back(Ok(frame));
        }
    }
    let source = BadSource {
        intrinsics: scene.intrinsics,
        logs: scene.logs.clone(),
        frames,
    };
    (source, BadSegmenter { by_frame })
}

#[test]
fn bad_input_is_counted_never_a_panic() {
    let (mut source, mut segmenter) = bad_input();
    let progress = ProgressBar::hidden();
    let mut lines = Vec::new();
    let mut hooks = EvalHooks {
        progress: &progress,
        estimates: Some(&mut lines),
    };
    let report = evaluate(
        "test",
        &mut source,
        &mut segmenter,
        vec![methods::build_method("paper", SelectionConfig::default()).expect("paper")],
        &EvalConfig::default(),
        &mut hooks,
    )
    .expect("eval runs");
    assert_eq!(report.frames, 9, "the unreadable frame is not a frame");
    let paper = &report.methods["paper"];
    let skips = &paper.skips;
    let count = |k: &str| skips.get(k).copied().unwrap_or(0);
    assert_eq!(count("source_error"), 1, "{skips:?}");
    assert_eq!(count("segment_error"), 1, "{skips:?}");
    assert_eq!(count("bad_pose"), 1, "{skips:?}");
    assert_eq!(count("no_valid_depth"), 1, "{skips:?}");
    assert!(count("empty_mask") >= 3, "{skips:?}");
    assert!(count("too_few_points") >= 3, "{skips:?}");
    assert!(paper.accuracy.estimates > 0, "the good frames still count");
    assert_finite_numbers(&serde_json::to_value(&report).expect("json"), "report");
    assert!(!lines.is_empty());
}

#[test]
fn a_source_without_truth_is_an_error() {
    struct NoTruth(BadSource);
    impl FrameSource for NoTruth {
        fn intrinsics(&self) -> CameraIntrinsics {
            self.0.intrinsics()
        }
        fn next_frame(&mut self) -> Option<Result<Frame, SourceError>> {
            self.0.next_frame()
        }
        fn logs_truth(&self) -> Option<Vec<LogTruth>> {
            None
        }
        fn frame_rate_hz(&self) -> f64 {
            5.0
        }
        fn len_hint(&self) -> Option<u64> {
            None
        }
    }
    let (source, mut segmenter) = bad_input();
    let progress = ProgressBar::hidden();
    let mut hooks = EvalHooks {
        progress: &progress,
        estimates: None,
    };
    let err = evaluate(
        "DIR",
        &mut NoTruth(source),
        &mut segmenter,
        vec![methods::build_method("paper", SelectionConfig::default()).expect("paper")],
        &EvalConfig::default(),
        &mut hooks,
    )
    .expect_err("no truth");
    assert!(matches!(err, EvalError::NoTruth { .. }));
    assert!(err.to_string().contains("logs.json"), "{err}");
}
