//! `loggrip-edge sim ...` subcommands.
//!
//! ```text
//! loggrip-edge sim export --scenario sparse --frames 20 --out /tmp/s [--seed 7]
//! loggrip-edge sim render --scenario dense --frame 200 --out docs/img --width 640
//! ```

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use image::{ImageBuffer, Rgb, imageops};

use super::scenario::{Resolution, Scenario};
use super::source::{FrameSource, SimSource, SourceOptions};
use crate::recording::RecordingWriter;

/// Simulator tools: export recordings, render pictures.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    #[command(subcommand)]
    pub command: SimCommand,
}

/// A `sim` subcommand.
#[derive(Debug, clap::Subcommand)]
pub enum SimCommand {
    /// Writes a scenario as a recording (format v1, docs/recording.md).
    Export(ExportArgs),
    /// Writes PNG pictures (RGB, depth, mask) of one frame.
    Render(RenderArgs),
}

/// The scenario choice every subcommand shares.
#[derive(Debug, Clone, clap::Args)]
pub struct ScenarioArgs {
    /// `sparse`, `dense`, `unorganized`, or a scenario file (.toml / .json).
    #[arg(long, default_value = "sparse")]
    pub scenario: String,
    /// Seed of every random choice (default: the scenario's own).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Camera resolution (default: the scenario's; `hd720` = 1280x720, `hd2k` = 2208x1242).
    #[arg(long, value_parser = parse_resolution)]
    pub resolution: Option<Resolution>,
    /// Render threads (default: the machine's cores, at most 8); results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
}

/// `sim export`.
#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Output directory (created; existing files are overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// Export only the first N frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Leave out the truth files (`logs.json`, `mask.txt`, `truth_poses.txt`).
    #[arg(long)]
    pub no_truth: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// `sim render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Frame index to render.
    #[arg(long, default_value_t = 0)]
    pub frame: u64,
    /// Output directory; files are `sim-<scenario>-{rgb,depth,mask}.png`.
    #[arg(long)]
    pub out: PathBuf,
    /// Downscale the pictures to this width (0 = full size).
    #[arg(long, default_value_t = 640)]
    pub width: u32,
}

fn parse_resolution(s: &str) -> Result<Resolution, String> {
    match s {
        "hd720" | "1280x720" => Ok(Resolution::Hd720),
        "hd2k" | "2k" | "2208x1242" => Ok(Resolution::Hd2k),
        _ => Err(format!("`{s}`: expected hd720 or hd2k")),
    }
}

/// Runs a `sim` subcommand.
pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    match &args.command {
        SimCommand::Export(a) => export(a).map(|_| ()),
        SimCommand::Render(a) => render(a),
    }
}

fn open(args: &ScenarioArgs, frames: Option<u64>) -> anyhow::Result<SimSource> {
    let scenario = Scenario::load(&args.scenario)
        .with_context(|| format!("loading scenario `{}`", args.scenario))?;
    let options = SourceOptions {
        seed: args.seed,
        frames,
        resolution: args.resolution,
        threads: args.threads,
    };
    Ok(SimSource::new(scenario, &options))
}

/// Exports a recording; returns the number of frames written.
pub fn export(args: &ExportArgs) -> anyhow::Result<u64> {
    let mut sim = open(&args.scenario, args.frames)?;
    let baseline = Some(sim.scenario().stereo.baseline_m);
    let mut writer =
        RecordingWriter::create(&args.out, &sim.intrinsics(), baseline, !args.no_truth)
            .with_context(|| format!("creating recording {}", args.out.display()))?;
    if !args.no_truth {
        writer.write_logs(&sim.world().logs_truth())?;
    }
    let total = sim.frame_count();
    let bar = if args.quiet {
        indicatif::ProgressBar::hidden()
    } else {
        let bar = indicatif::ProgressBar::new(total);
        if let Ok(style) = indicatif::ProgressStyle::with_template(
            "{msg} [{bar:40}] {pos}/{len} frames ({per_sec}, eta {eta})",
        ) {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_message(format!("export {}", sim.scenario().name));
        bar
    };
    while let Some(frame) = sim.next_frame() {
        let frame = frame?;
        writer.write_frame(&frame)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let n = writer.finish()?;
    tracing::info!(frames = n, out = %args.out.display(), "recording written");
    Ok(n)
}

/// Renders the pictures of one frame.
pub fn render(args: &RenderArgs) -> anyhow::Result<()> {
    let mut sim = open(&args.scenario, None)?;
    let index = args.frame.min(sim.frame_count().saturating_sub(1));
    let f = sim
        .render_frame(index)
        .with_context(|| format!("frame {index} is beyond the scenario"))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let k = f.frame.intrinsics;
    let name = &sim.scenario().name;
    let rgb: ImageBuffer<Rgb<u8>, Vec<u8>> =
        ImageBuffer::from_raw(k.width, k.height, f.frame.rgb.clone()).context("rgb buffer size")?;
    let depth = colourise_depth(&f.frame.depth_m, k.width, k.height, 10.0)?;
    let mask = colourise_mask(
        f.frame
            .truth
            .as_ref()
            .and_then(|t| t.instance_mask.as_deref())
            .unwrap_or(&[]),
        k.width,
        k.height,
    )?;
    for (suffix, img) in [("rgb", rgb), ("depth", depth), ("mask", mask)] {
        let img = if args.width > 0 && args.width < k.width {
            let h = (u64::from(k.height) * u64::from(args.width) / u64::from(k.width)) as u32;
            let filter = if suffix == "rgb" {
                imageops::FilterType::Triangle
            } else {
                imageops::FilterType::Nearest
            };
            imageops::resize(&img, args.width, h.max(1), filter)
        } else {
            img
        };
        let path = args.out.join(format!("sim-{name}-{suffix}.png"));
        save(&path, &img)?;
    }
    Ok(())
}

fn save(path: &Path, img: &ImageBuffer<Rgb<u8>, Vec<u8>>) -> anyhow::Result<()> {
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Depth as a colour ramp (near = warm, far = cold) up to `max_m`; holes black.
pub fn colourise_depth(
    depth_m: &[f32],
    width: u32,
    height: u32,
    max_m: f32,
) -> anyhow::Result<ImageBuffer<Rgb<u8>, Vec<u8>>> {
    let mut out = Vec::with_capacity(depth_m.len() * 3);
    for &z in depth_m {
        if z.is_nan() || z <= 0.0 {
            out.extend_from_slice(&[0, 0, 0]);
            continue;
        }
        let t = (z / max_m).clamp(0.0, 1.0);
        // A simple perceptual-ish ramp: yellow -> red -> purple -> blue.
        let stops = [
            [250.0, 230.0, 80.0],
            [230.0, 90.0, 40.0],
            [150.0, 40.0, 120.0],
            [40.0, 50.0, 150.0],
            [20.0, 20.0, 60.0],
        ];
        let x = t * (stops.len() - 1) as f32;
        let i = (x as usize).min(stops.len() - 2);
        let f = x - i as f32;
        for (a, b) in stops[i].iter().zip(&stops[i + 1]) {
            out.push((a + (b - a) * f) as u8);
        }
    }
    ImageBuffer::from_raw(width, height, out).context("depth buffer size")
}

/// Instance ids as distinct colours; background dark grey.
pub fn colourise_mask(
    mask: &[u16],
    width: u32,
    height: u32,
) -> anyhow::Result<ImageBuffer<Rgb<u8>, Vec<u8>>> {
    let n = width as usize * height as usize;
    let mut out = Vec::with_capacity(n * 3);
    for i in 0..n {
        let id = mask.get(i).copied().unwrap_or(0);
        if id == 0 {
            out.extend_from_slice(&[30, 30, 30]);
        } else {
            let h = super::geometry::mix64(u64::from(id) * 7919);
            out.extend_from_slice(&[
                80 + (h & 0x7F) as u8 + 48,
                60 + ((h >> 8) & 0x9F) as u8,
                60 + ((h >> 16) & 0x9F) as u8,
            ]);
        }
    }
    ImageBuffer::from_raw(width, height, out).context("mask buffer size")
}
