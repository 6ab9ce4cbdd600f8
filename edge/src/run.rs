//! `loggrip-edge run`: the edge's main loop. Frames in at the source's rate, messages out over
//! Zenoh, a heartbeat every second.

use std::time::{Duration, Instant};

use anyhow::Context as _;
use loggrip_common::cli::ZenohArgs;
use loggrip_common::protocol::edge_to_operator::{
    EdgeEvent, EdgeStatus, GripMethod, Health, Mode, Stage, StageLatency,
};
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::{MachineId, SiteId, unix_now_ns};

use crate::feed::{self, Feed, Pacing};
use crate::grip::SkipCounts;
use crate::grip::paper::{PaperConfig, PaperEstimator};
use crate::link::EdgeLink;
use crate::pipeline::{FrameOutput, Pipeline, PipelineConfig, StageTimes};
use crate::segment::oracle::{DetectorErrorModel, OracleSegmenter};
use crate::sim::source::{SourceOptions, open_source};
use crate::standin::StandIn;

/// Arguments of `loggrip-edge run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Where frames come from: `sim:sparse`, `sim:dense`, `sim:unorganized`, `sim:FILE.toml`
    /// (the simulator), a recording directory (docs/recording.md), or `standin` (synthetic
    /// detections without perception, to bring up a link).
    #[arg(long, default_value = "sim:sparse", value_name = "SOURCE")]
    pub source: String,

    /// Simulator seed [default: the scenario's].
    #[arg(long)]
    pub seed: Option<u64>,

    /// Site id: the first level of every key (`loggrip/<site>/<machine>/...`).
    #[arg(long, default_value = "dev", env = "LOGGRIP_SITE")]
    pub site: SiteId,

    /// Machine id: the second level of every key.
    #[arg(long, default_value = "edge-1", env = "LOGGRIP_MACHINE")]
    pub machine: MachineId,

    /// Stop after this many frames [default: run until Ctrl-C].
    #[arg(long, value_name = "N")]
    pub frames: Option<u64>,

    /// Frame rate in Hz [default: the source's; the stand-in's is 15].
    #[arg(long, value_name = "HZ")]
    pub rate_hz: Option<f64>,

    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Where messages come from.
enum Producer {
    StandIn(StandIn, tokio::time::Interval),
    Pipeline(tokio::sync::mpsc::Receiver<Feed>),
}

/// Latency samples of one status period, per stage (ms).
#[derive(Default)]
struct Samples {
    segment: Vec<f32>,
    track: Vec<f32>,
    grip: Vec<f32>,
    publish: Vec<f32>,
}

impl Samples {
    fn drain(&mut self) -> Vec<StageLatency> {
        vec![
            latency(Stage::Segment, &mut self.segment),
            latency(Stage::Track, &mut self.track),
            latency(Stage::Grip, &mut self.grip),
            latency(Stage::Publish, &mut self.publish),
        ]
    }
}

fn open_producer(args: &RunArgs) -> anyhow::Result<(Producer, f64)> {
    if args.source == "standin" {
        let rate_hz = args.rate_hz.unwrap_or(15.0);
        check_rate(rate_hz)?;
        let tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz));
        return Ok((Producer::StandIn(StandIn::default(), tick), rate_hz));
    }
    let options = SourceOptions {
        seed: args.seed,
        frames: args.frames,
        ..SourceOptions::default()
    };
    let source = open_source(&args.source, &options)
        .with_context(|| format!("opening source {}", args.source))?;
    let rate_hz = args.rate_hz.unwrap_or_else(|| source.frame_rate_hz());
    check_rate(rate_hz)?;
    let pipeline = Pipeline::new(
        Box::new(OracleSegmenter::new(DetectorErrorModel::default())),
        Box::new(PaperEstimator::new(PaperConfig::default())),
        GripMethod::Paper,
        PipelineConfig::default(),
    );
    let pacing = Pacing {
        rate_hz: Some(rate_hz),
        max_frames: args.frames,
    };
    let feed = feed::spawn(source, pipeline, pacing).context("starting the pipeline thread")?;
    Ok((Producer::Pipeline(feed), rate_hz))
}

fn check_rate(rate_hz: f64) -> anyhow::Result<()> {
    if rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 240.0 {
        Ok(())
    } else {
        anyhow::bail!("frame rate {rate_hz} Hz is outside (0, 240]")
    }
}

/// Runs the edge until the frames are done or Ctrl-C.
pub async fn run(args: RunArgs) -> anyhow::Result<()> {
    let (mut producer, rate_hz) = open_producer(&args)?;
    let session = loggrip_net::open_session(&args.zenoh).await?;
    let keys = MachineKeys::new(args.site.clone(), args.machine.clone());
    let epoch = loggrip_net::new_epoch();
    let mut link = EdgeLink::declare(&session, keys, epoch)
        .await
        .context("declaring the edge's keys")?;
    tracing::info!(
        keys = %link.keys().all(),
        epoch = %link.epoch(),
        zid = %session.zid(),
        "edge up; source {} at {rate_hz:.1} Hz",
        args.source
    );
    link.event(EdgeEvent::ModeChanged {
        from: Mode::Manual,
        to: Mode::Manual,
        by: None,
    })
    .await?;

    let started = Instant::now();
    let mut status_tick = tokio::time::interval(Duration::from_secs(1));
    let mut frames: u64 = 0;
    let mut skipped: u64 = 0;
    let mut last_skip: Option<String> = None;
    let mut frames_at_last_status: u64 = 0;
    let mut last_status = Instant::now();
    let mut samples = Samples::default();
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    loop {
        tokio::select! {
            _ = &mut ctrl_c => {
                tracing::info!("Ctrl-C: stopping");
                break;
            }
            _ = status_tick.tick() => {
                // The first status goes out at start-up, before a rate can be measured.
                let period_s = last_status.elapsed().as_secs_f64();
                let fps = if period_s >= 0.5 {
                    (frames - frames_at_last_status) as f64 / period_s
                } else {
                    0.0
                };
                frames_at_last_status = frames;
                last_status = Instant::now();
                let mut issues = Vec::new();
                if matches!(producer, Producer::StandIn(..)) {
                    issues.push("stand-in source: detections are synthetic".to_owned());
                }
                if let Some(reason) = last_skip.take() {
                    issues.push(format!("{skipped} frames skipped so far; last: {reason}"));
                }
                let status = EdgeStatus {
                    mode: Mode::Manual,
                    health: if issues.is_empty() { Health::Ok } else { Health::Degraded },
                    issues,
                    frame_rate_hz: fps as f32,
                    stage_latency: samples.drain(),
                    controller: None,
                    frames_total: frames,
                    uptime_s: started.elapsed().as_secs_f64(),
                    source: args.source.clone(),
                };
                link.status(status).await?;
            }
            next = next_frame(&mut producer, frames, args.frames) => {
                let Some(feed) = next else { break };
                match feed {
                    Feed::Frame(out) => {
                        let t0 = Instant::now();
                        samples.segment.push(out.times.segment_ms as f32);
                        samples.track.push(out.times.track_ms as f32);
                        samples.grip.push(out.times.grip_ms as f32);
                        link.detections(out.detections).await?;
                        link.candidates(out.candidates).await?;
                        samples.publish.push(t0.elapsed().as_secs_f32() * 1e3);
                        frames += 1;
                    }
                    Feed::Skipped { frame, reason } => {
                        tracing::warn!(?frame, "frame skipped: {reason}");
                        skipped += 1;
                        last_skip = Some(reason);
                    }
                    Feed::End => break,
                }
            }
        }
    }
    tracing::info!(frames, skipped, bytes_sent = link.bytes_sent, "edge done");
    drop(link);
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("closing the zenoh session")?;
    Ok(())
}

/// The next frame's messages; `None` when the producer is done.
async fn next_frame(producer: &mut Producer, frames: u64, max_frames: Option<u64>) -> Option<Feed> {
    match producer {
        Producer::StandIn(standin, tick) => {
            if max_frames.is_some_and(|n| frames >= n) {
                return None;
            }
            tick.tick().await;
            let (detections, candidates) = standin.frame(frames, unix_now_ns());
            Some(Feed::Frame(Box::new(FrameOutput {
                detections,
                candidates,
                proposal: None,
                times: StageTimes::default(),
                skips: SkipCounts::default(),
            })))
        }
        Producer::Pipeline(rx) => rx.recv().await,
    }
}

/// Median and 95th percentile of `samples_ms`, which it empties.
fn latency(stage: Stage, samples_ms: &mut Vec<f32>) -> StageLatency {
    samples_ms.sort_by(f32::total_cmp);
    let pick = |q: f64| {
        if samples_ms.is_empty() {
            0.0
        } else {
            samples_ms[((samples_ms.len() - 1) as f64 * q).round() as usize]
        }
    };
    let out = StageLatency {
        stage,
        median_ms: pick(0.5),
        p95_ms: pick(0.95),
    };
    samples_ms.clear();
    out
}
