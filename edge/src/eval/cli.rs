//! `loggrip-edge eval`: the paper's tables for a simulated or recorded source.
//!
//! ```sh
//! cargo run --release -p loggrip-edge -- eval --source sim:dense --method paper --json
//! ```
//!
//! A thin shell over [`super::pipeline::evaluate`]: it opens the source, builds the segmenter and
//! methods by name ([`super::methods`]), draws a progress bar on stderr, and prints the tables (or
//! the JSON object) on stdout. See docs/evaluation.md.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::PathBuf;

use anyhow::Context as _;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::methods::{SegmenterArgs, build_method_with, build_segmenter, parse_methods, selection};
use super::pipeline::{EvalConfig, EvalHooks, evaluate};
use super::report::EvalReport;
use crate::sim::{SourceOptions, open_source};

/// Evaluate grip estimation methods against the truth of a simulated or recorded source.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// `sim:sparse`, `sim:dense`, `sim:unorganized`, `sim:FILE.toml|json`, or a recording
    /// directory with truth (logs.json; mask.txt for the oracle segmenter).
    #[arg(long, default_value = "sim:sparse")]
    pub source: String,
    /// Stop after this many frames (default: the whole source).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Grip method(s): `paper`, a comma-separated list, or `all` (same frames, same
    /// segmentation, one run).
    #[arg(long, default_value = "paper")]
    pub method: String,
    #[command(flatten)]
    pub segmenter: SegmenterArgs,
    /// Lowest detection score a candidate needs to be proposed. The paper's method uses every
    /// detection (0); `run` proposes from 0.4 up by default (the paper's suggested threshold).
    #[arg(long, default_value_t = 0.0, value_name = "SCORE")]
    pub min_score: f32,
    /// Seed of the simulated world and of the detector error model (default: the scenario's
    /// seed for the world, 0 for the detector).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Render threads (default: the machine's cores, at most 8).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// Also write every estimate of every method as one JSON line to this file.
    #[arg(long, value_name = "FILE")]
    pub estimates: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Bundle grips of the fused method (several adjacent logs at once): `on` or `off`.
    #[arg(long, default_value = "on", value_name = "ON_OFF", value_parser = ["on", "off"])]
    pub bundles: String,
    /// Threads the fused method spreads a frame's logs over (0: the machine's cores). The
    /// estimates are the same on any number; only the grip stage's time changes.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub grip_threads: usize,
    /// Let the simulator's crane hook grip what the method proposes (as an operator approving
    /// every proposal the edge judges graspable), one grip per SECONDS of capture time
    /// (default 8), and count the logs lifted. One method at a time: each grip changes the world.
    #[arg(long, value_name = "SECONDS", num_args = 0..=1, default_missing_value = "8")]
    pub hook: Option<f64>,
}

/// Runs `eval`.
pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let report = evaluate_args(args)?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    if args.json {
        serde_json::to_writer(&mut out, &report).context("writing the JSON report")?;
        writeln!(out)?;
    } else {
        write!(out, "{}", report.to_table())?;
    }
    out.flush()?;
    Ok(())
}

/// Everything `eval` does but printing: opens the source, runs the evaluation, returns the report.
pub fn evaluate_args(args: &EvalArgs) -> anyhow::Result<EvalReport> {
    let selection = selection(args.min_score)?;
    let mut segmenter = build_segmenter(&args.segmenter, args.seed.unwrap_or(0))?;
    let (bundles, grow_px) = (args.bundles == "on", segmenter.mask_shortfall_px());
    let methods = parse_methods(&args.method)?
        .into_iter()
        .map(|name| build_method_with(name, selection, bundles, args.grip_threads, grow_px))
        .collect::<Result<Vec<_>, _>>()?;
    let options = SourceOptions {
        seed: args.seed,
        frames: args.frames,
        threads: args.threads,
        ..SourceOptions::default()
    };
    let mut source = open_source(&args.source, &options)
        .with_context(|| format!("opening source `{}`", args.source))?;

    let progress = if args.quiet {
        ProgressBar::hidden()
    } else {
        let bar = source
            .len_hint()
            .map_or_else(ProgressBar::no_length, ProgressBar::new);
        bar.set_draw_target(ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix} [{elapsed_precise}] {wide_bar} {pos}/{len} frames ({per_sec}, eta {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_prefix(format!("eval {}", args.source));
        bar
    };
    let mut estimates_file = args
        .estimates
        .as_ref()
        .map(|path| {
            File::create(path)
                .map(BufWriter::new)
                .with_context(|| format!("creating {}", path.display()))
        })
        .transpose()?;
    let mut hooks = EvalHooks {
        progress: &progress,
        estimates: estimates_file.as_mut().map(|f| f as &mut dyn Write),
    };
    let mut report = evaluate(
        &args.source,
        source.as_mut(),
        segmenter.as_mut(),
        methods,
        &EvalConfig {
            hook_cycle_s: args.hook,
            ..EvalConfig::default()
        },
        &mut hooks,
    )?;
    progress.finish_and_clear();
    // The oracle reports its own name for both error models; say which one ran.
    args.segmenter.segmenter.clone_into(&mut report.segmenter);
    Ok(report)
}
