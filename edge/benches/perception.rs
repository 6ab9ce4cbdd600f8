//! Perception benchmark: the paper's and the fused grip estimation and SORT tracking for one
//! 1280x720 frame with 16 logs.
//!
//! Run: `cargo bench -p loggrip-edge --bench perception`
//!
//! Targets (issue 4): grip estimation median <= 3 ms per frame on the 2-core development machine
//! (the paper: 35 ms on an i9-10900K), tracking <= 0.5 ms per frame; the fused method (issue 8)
//! at most 5 ms more than the paper's, judged on the two timed in turn frame by frame
//! (`fused minus paper, paired`), the fused method on its default threads (the machine's
//! cores; the line `1 thread minus paper` gives the CPU time it adds). The scene is
//! `grip::synthetic::sixteen_logs()`: exact depth from a ray-cast, every log a grip candidate, so
//! every mask is processed. Last, the fused method's cone fit alone on 1000 noisy points of a log
//! and of a flat patch that is no log (no target: they tell a change to the fit from the rest).
//! Plain `std::time::Instant` timing (no criterion: not a dependency).

use std::hint::black_box;
use std::time::{Duration, Instant};

use loggrip_edge::grip::cone_fit::{ConeFitConfig, FitPoint, fit_cone};
use loggrip_edge::grip::fused::{FusedConfig, FusedEstimator};
use loggrip_edge::grip::paper::PaperEstimator;
use loggrip_edge::grip::{self, synthetic};
use loggrip_edge::track::kalman::BoxPx;
use loggrip_edge::track::{SortTracker, TrackId, TrackedInstance};
use nalgebra::{Point3, Vector3};
use rand::{RngExt as _, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Milliseconds.
struct SummaryMs {
    min: f64,
    median: f64,
    p95: f64,
}

fn summarise(samples: &[Duration]) -> SummaryMs {
    summarise_ms(samples.iter().map(|d| d.as_secs_f64() * 1e3).collect())
}

/// Also for differences of two times, which may be negative.
fn summarise_ms(mut ms: Vec<f64>) -> SummaryMs {
    ms.sort_by(f64::total_cmp);
    let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
    SummaryMs {
        min: ms[0],
        median: at(0.5),
        p95: at(0.95),
    }
}

/// One line of figures; `target_ms`: the goal for the median, if there is one.
fn report(name: &str, runs: usize, s: &SummaryMs, target_ms: Option<f64>) {
    let verdict = match target_ms {
        Some(t) if s.median <= t => format!("(target median <= {t:.2} ms: ok)"),
        Some(t) => format!("(target median <= {t:.2} ms: OVER TARGET)"),
        None => "(no target)".to_owned(),
    };
    println!(
        "{name:<28} runs {runs:>5}  min {:>7.3} ms  median {:>7.3} ms  p95 {:>7.3} ms  {verdict}",
        s.min, s.median, s.p95
    );
}

fn main() {
    let cores = std::thread::available_parallelism().map_or(0, std::num::NonZero::get);
    println!(
        "machine: nproc = {cores}; single-threaded, except the fused method on {cores} threads \
         (its default) and again on one"
    );

    let scene = synthetic::sixteen_logs();
    let rendered = synthetic::render(&scene, 0);
    let pixels: usize = rendered.instances.iter().map(|i| i.pixels.len()).sum();
    println!(
        "scene: {}x{} depth, {} logs, {} visible instances, {} mask pixels",
        scene.intrinsics.width,
        scene.intrinsics.height,
        scene.logs.len(),
        rendered.instances.len(),
        pixels
    );

    // Grip estimation: every instance a candidate (tracked in the previous and this frame).
    let tracks = candidate_tracks(rendered.instances.len());
    let mut paper = PaperEstimator::default();
    let mut run_grip = || {
        grip::estimate_frame(
            &mut paper,
            black_box(&rendered.frame),
            black_box(&rendered.instances),
            black_box(&tracks),
        )
    };
    let check = run_grip();
    println!(
        "grip: {} estimates, proposal at {:.2} m, {} skips",
        check.estimates.len(),
        check.proposal().map_or(f64::NAN, |e| e.range_m),
        check.skips.total()
    );
    for _ in 0..20 {
        black_box(run_grip());
    }
    let runs = 300;
    let samples: Vec<Duration> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            black_box(run_grip());
            start.elapsed()
        })
        .collect();
    let paper_summary = summarise(&samples);
    report("grip estimation (paper)", runs, &paper_summary, Some(3.0));

    bench_fused(&rendered, &tracks);
    bench_cone_fit();

    // Tracking: the 16 boxes drifting and jittering over a long sequence, one update per frame.
    let base: Vec<BoxPx> = rendered
        .instances
        .iter()
        .map(|i| BoxPx::from_inclusive_bbox(i.bbox_px))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let frames: u32 = 2000;
    let sequence: Vec<Vec<BoxPx>> = (0..frames)
        .map(|f| {
            let drift = 0.5 * f64::from(f % 400);
            base.iter()
                .map(|b| {
                    let (jx, jy): (f64, f64) =
                        (rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0));
                    BoxPx {
                        x1: b.x1 + drift + jx,
                        y1: b.y1 + jy,
                        x2: b.x2 + drift + jx,
                        y2: b.y2 + jy,
                    }
                })
                .collect()
        })
        .collect();
    let mut tracker = SortTracker::default();
    let mut samples = Vec::with_capacity(frames as usize);
    let mut candidates = 0;
    for boxes in &sequence {
        let start = Instant::now();
        let out = tracker.update_boxes(black_box(boxes));
        samples.push(start.elapsed());
        candidates += out.candidates().count();
    }
    println!(
        "tracking: {} tracks alive at the end, {:.1} candidates per frame",
        tracker.tracks().count(),
        candidates as f64 / f64::from(frames)
    );
    report(
        "tracking (SORT, 16 boxes)",
        frames as usize,
        &summarise(&samples),
        Some(0.5),
    );
}

/// The fused method on the frame of the paper's benchmark (issue 8: at most 5 ms more than the
/// paper's). The frame is fed again and again with a rising index, so every log's voxel map
/// fills up and every log is fitted each frame: the steady state of a drive-by, 16 candidates at
/// once. The two methods are timed in turn, paper then fused, frame by frame, and the goal is
/// judged on the median of those paired differences: a shared VM's speed drifts by half
/// between runs, and pairing keeps that drift out of the difference.
fn bench_fused(rendered: &synthetic::Rendered, tracks: &[Option<TrackedInstance>]) {
    // The default spreads a frame's logs over the machine's cores; one thread shows the CPU
    // time the method costs.
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    let mut spread = FusedEstimator::new(FusedConfig::default());
    let mut single = FusedEstimator::new(FusedConfig {
        threads: 1,
        ..FusedConfig::default()
    });
    let mut paper = PaperEstimator::default();
    let mut frame = rendered.frame.clone();
    let mut run = |fused: &mut FusedEstimator, index: u64| {
        frame.index = index;
        grip::estimate_frame(
            fused,
            black_box(&frame),
            black_box(&rendered.instances),
            black_box(tracks),
        )
    };
    for index in 0..30 {
        black_box(run(&mut spread, index));
        black_box(run(&mut single, index));
    }
    let check = run(&mut spread, 30);
    let check_single = run(&mut single, 30);
    println!(
        "fused: {} estimates, proposal at {:.2} m, {} skips (one thread: {})",
        check.estimates.len(),
        check.proposal().map_or(f64::NAN, |e| e.range_m),
        check.skips.total(),
        if check.estimates == check_single.estimates {
            "the same estimates"
        } else {
            "OTHER ESTIMATES"
        }
    );
    let runs = 200;
    let mut paper_samples = Vec::with_capacity(runs);
    let mut spread_samples = Vec::with_capacity(runs);
    let mut single_samples = Vec::with_capacity(runs);
    let mut spread_extra_ms: Vec<f64> = Vec::with_capacity(runs);
    let mut single_extra_ms: Vec<f64> = Vec::with_capacity(runs);
    for i in 0..runs {
        let start = Instant::now();
        black_box(grip::estimate_frame(
            &mut paper,
            black_box(&rendered.frame),
            black_box(&rendered.instances),
            black_box(tracks),
        ));
        let paper_time = start.elapsed();
        let start = Instant::now();
        black_box(run(&mut spread, 31 + i as u64));
        let spread_time = start.elapsed();
        let start = Instant::now();
        black_box(run(&mut single, 31 + i as u64));
        let single_time = start.elapsed();
        let extra = |t: Duration| (t.as_secs_f64() - paper_time.as_secs_f64()) * 1e3;
        spread_extra_ms.push(extra(spread_time));
        single_extra_ms.push(extra(single_time));
        paper_samples.push(paper_time);
        spread_samples.push(spread_time);
        single_samples.push(single_time);
    }
    let paper_summary = summarise(&paper_samples);
    report("paired: paper", runs, &paper_summary, Some(3.0));
    report(
        &format!("paired: fused, {cores} threads"),
        runs,
        &summarise(&spread_samples),
        Some(paper_summary.median + 5.0),
    );
    report(
        "fused minus paper, paired",
        runs,
        &summarise_ms(spread_extra_ms),
        Some(5.0),
    );
    // One thread: the CPU time the method adds.
    report(
        "paired: fused, 1 thread",
        runs,
        &summarise(&single_samples),
        None,
    );
    report(
        "1 thread minus paper, paired",
        runs,
        &summarise_ms(single_extra_ms),
        None,
    );
}

/// Every instance a candidate: tracked in the previous and this frame.
fn candidate_tracks(count: usize) -> Vec<Option<TrackedInstance>> {
    (0..count)
        .map(|i| {
            Some(TrackedInstance {
                instance: i,
                track_id: TrackId(i as u64 + 1),
                new_track: false,
                reported: true,
                matched_previous_frame: true,
                reported_previous_frame: true,
                hits: 10,
                hit_streak: 10,
                age_frames: 10,
            })
        })
        .collect()
}

/// The fused method's cone fit alone, from its PCA start, on 1000 points of the camera's side of
/// a 4 m log (about 140 degrees of its surface) with noise along the surface normal uniform
/// within 5 cm (2.9 cm RMS): the size and spread of a fused voxel map under the trained model's
/// masks.
fn bench_cone_fit() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let axis = Vector3::new(1.0, 0.1, 0.0).normalize();
    let toward = Vector3::new(0.0, -0.6, 0.8);
    let toward = (toward - axis * toward.dot(&axis)).normalize();
    let other = axis.cross(&toward);
    let start = Point3::new(0.0, 5.0, 0.12);
    let points: Vec<FitPoint> = (0..1000)
        .map(|_| {
            let s: f64 = rng.random_range(0.0..4.0);
            let theta: f64 = rng.random_range(-1.2..1.2);
            let noise: f64 = rng.random_range(-0.05..0.05);
            let normal = toward * theta.cos() + other * theta.sin();
            let radius = 0.12 + 0.01 * s + noise;
            FitPoint {
                point: start + axis * s + normal * radius,
                weight: f64::from(rng.random_range(1..=20_u32)),
            }
        })
        .collect();
    let towards_points = Vector3::new(0.0, 5.0, -1.0);
    let config = ConeFitConfig::default();
    let fit = fit_cone(&points, &towards_points, &config);
    println!(
        "cone fit: radius {:.3} m at the middle, axis error {:.4} rad",
        fit.as_ref().map_or(f64::NAN, |f| f.radius_m),
        fit.as_ref()
            .map_or(f64::NAN, |f| f.axis.dot(&axis).abs().min(1.0).acos())
    );
    time_cone_fit("cone fit (1000 points)", &points, &towards_points, &config);
    // A flat 2 x 0.5 m patch with the same noise (a wide face, two logs' tops): no log fits it,
    // and the fit should find that out quickly.
    let flat: Vec<FitPoint> = (0..1000)
        .map(|_| FitPoint {
            point: Point3::new(
                rng.random_range(0.0..2.0),
                5.0 + rng.random_range(0.0..0.5),
                0.4 + rng.random_range(-0.05..0.05),
            ),
            weight: f64::from(rng.random_range(1..=20_u32)),
        })
        .collect();
    let towards_flat = Vector3::new(0.0, 0.3, -1.0);
    println!(
        "cone fit, flat patch: {}",
        match fit_cone(&flat, &towards_flat, &config) {
            Ok(fit) => format!("a radius {:.3} m (expected a failure)", fit.radius_m),
            Err(err) => format!("fails ({err})"),
        }
    );
    time_cone_fit(
        "flat patch fit (1000 points)",
        &flat,
        &towards_flat,
        &config,
    );
}

fn time_cone_fit(
    name: &str,
    points: &[FitPoint],
    towards_points: &Vector3<f64>,
    config: &ConeFitConfig,
) {
    let runs = 300;
    let samples: Vec<Duration> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            let _ = black_box(fit_cone(black_box(points), towards_points, config));
            start.elapsed()
        })
        .collect();
    report(name, runs, &summarise(&samples), None);
}
