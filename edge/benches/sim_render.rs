//! Render time per simulated frame (RGB + true depth + instance mask + stereo depth model).
//!
//! Run: `cargo bench -p loggrip-edge --bench sim_render` (release profile). Options after `--`:
//! `--frames N` (default 40 per scenario), `--threads T` (default: all cores, at most 8),
//! `--scenario NAME` (default: all three), `--hd2k`. Besides the wall-clock times it prints the
//! process CPU time per timed frame (all threads), which a loaded machine inflates much less.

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
        let cpu0 = process_cpu_ms();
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
        let cpu_ms = process_cpu_ms()
            .zip(cpu0)
            .map(|(b, a)| (b - a) / frames as f64);
        times_ms.sort_by(f64::total_cmp);
        let pick = |q: f64| times_ms[((times_ms.len() - 1) as f64 * q).round() as usize];
        println!(
            "{name:>12}: median {:6.1} ms  p95 {:6.1} ms  min {:6.1} ms per frame  (world setup {setup_ms:.0} ms){}",
            pick(0.5),
            pick(0.95),
            pick(0.0),
            cpu_ms.map_or_else(String::new, |c| format!("  cpu {c:.1} ms per frame"))
        );
    }
}

/// CPU time of the whole process (all threads, user + system) in ms, from `/proc/self/stat`
/// (Linux; 100 ticks per second). On a shared machine the wall-clock figures grow with the
/// other load; the CPU time per frame mostly does not.
fn process_cpu_ms() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces) start at state (field 3).
    let rest = stat.get(stat.rfind(')')? + 2..)?;
    let mut fields = rest.split_whitespace();
    let utime: f64 = fields.nth(11)?.parse().ok()?;
    let stime: f64 = fields.next()?.parse().ok()?;
    Some((utime + stime) * 10.0)
}
