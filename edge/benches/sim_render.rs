//! Render time per simulated frame (RGB + true depth + instance mask + stereo depth model).
//!
//! Run: `cargo bench -p loggrip-edge --bench sim_render` (release profile). Options after `--`:
//! `--frames N` (default 40 per scenario), `--threads T` (default: all cores, at most 8),
//! `--scenario NAME` (default: all three), `--hd2k`.

use std::time::Instant;

use loggrip_edge::sim::{Resolution, Scenario, SimSource, SourceOptions};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let frames: usize = value("--frames")
        .and_then(|v| v.parse().ok())
        .unwrap_or(40usize)
        .max(1);
    let threads: Option<usize> = value("--threads").and_then(|v| v.parse().ok());
    let resolution = if args.iter().any(|a| a == "--hd2k") {
        Resolution::Hd2k
    } else {
        Resolution::Hd720
    };
    let scenarios: Vec<String> = value("--scenario").map_or_else(
        || {
            ["sparse", "dense", "unorganized"]
                .iter()
                .map(|s| (*s).to_owned())
                .collect()
        },
        |s| vec![s],
    );
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    println!(
        "sim_render: {frames} frames per scenario, {} threads, {cores} cores (nproc), {:?}",
        threads.map_or_else(|| "default".to_owned(), |t| t.to_string()),
        resolution
    );
    for name in scenarios {
        let Some(scenario) = Scenario::built_in(&name) else {
            eprintln!("unknown scenario {name}");
            continue;
        };
        let options = SourceOptions {
            seed: None,
            frames: None,
            resolution: Some(resolution),
            threads,
        };
        let t0 = Instant::now();
        let mut sim = SimSource::new(scenario, &options);
        let setup_ms = t0.elapsed().as_secs_f64() * 1e3;
        let total = sim.frame_count();
        // Spread the timed frames over the whole drive; one warm-up frame.
        let _ = sim.render_frame(0);
        let mut times_ms: Vec<f64> = (0..frames)
            .map(|i| {
                let index = (i as u64 * total) / frames.max(1) as u64;
                let t = Instant::now();
                let f = sim.render_frame(index);
                let ms = t.elapsed().as_secs_f64() * 1e3;
                std::hint::black_box(f);
                ms
            })
            .collect();
        times_ms.sort_by(f64::total_cmp);
        let pick = |q: f64| times_ms[((times_ms.len() - 1) as f64 * q).round() as usize];
        println!(
            "{name:>12}: median {:6.1} ms  p95 {:6.1} ms  min {:6.1} ms per frame  (world setup {setup_ms:.0} ms)",
            pick(0.5),
            pick(0.95),
            pick(0.0)
        );
    }
}
