//! `loggrip-edge run`: the edge's main loop. Frames in at the source's rate, messages out over
//! Zenoh, a heartbeat every second.

use std::time::{Duration, Instant};

use anyhow::Context as _;
use loggrip_common::cli::ZenohArgs;
use loggrip_common::protocol::edge_to_operator::{
    EdgeEvent, EdgeStatus, Health, Mode, Stage, StageLatency,
};
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::{MachineId, SiteId, unix_now_ns};

use crate::link::EdgeLink;
use crate::standin::StandIn;

/// Arguments of `loggrip-edge run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Where frames come from. `standin`: synthetic detections that exercise the protocol
    /// (no perception).
    #[arg(long, default_value = "standin", value_name = "SOURCE")]
    pub source: String,

    /// Site id: the first level of every key (`loggrip/<site>/<machine>/...`).
    #[arg(long, default_value = "dev", env = "LOGGRIP_SITE")]
    pub site: SiteId,

    /// Machine id: the second level of every key.
    #[arg(long, default_value = "edge-1", env = "LOGGRIP_MACHINE")]
    pub machine: MachineId,

    /// Stop after this many frames [default: run until Ctrl-C].
    #[arg(long, value_name = "N")]
    pub frames: Option<u64>,

    /// Frame rate in Hz.
    #[arg(long, default_value_t = 15.0, value_name = "HZ")]
    pub rate_hz: f64,

    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Runs the edge until the frames are done or Ctrl-C.
pub async fn run(args: RunArgs) -> anyhow::Result<()> {
    if args.source != "standin" {
        anyhow::bail!(
            "unknown source {:?}: this build knows `standin` (the simulator and recordings come with issue 3)",
            args.source
        );
    }
    if !(args.rate_hz.is_finite() && args.rate_hz > 0.0 && args.rate_hz <= 240.0) {
        anyhow::bail!("--rate-hz {} is outside (0, 240]", args.rate_hz);
    }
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
        "edge up; source {}",
        args.source
    );
    link.event(EdgeEvent::ModeChanged {
        from: Mode::Manual,
        to: Mode::Manual,
        by: None,
    })
    .await?;

    let started = Instant::now();
    let mut standin = StandIn::default();
    let mut frame_tick = tokio::time::interval(Duration::from_secs_f64(1.0 / args.rate_hz));
    let mut status_tick = tokio::time::interval(Duration::from_secs(1));
    let mut frame_id: u64 = 0;
    let mut frames_at_last_status: u64 = 0;
    let mut last_status = Instant::now();
    let mut publish_ms: Vec<f32> = Vec::new();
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
                    (frame_id - frames_at_last_status) as f64 / period_s
                } else {
                    0.0
                };
                frames_at_last_status = frame_id;
                last_status = Instant::now();
                let status = EdgeStatus {
                    mode: Mode::Manual,
                    health: Health::Degraded,
                    issues: vec!["stand-in source: detections are synthetic".into()],
                    frame_rate_hz: fps as f32,
                    stage_latency: vec![latency(Stage::Publish, &mut publish_ms)],
                    controller: None,
                    frames_total: frame_id,
                    uptime_s: started.elapsed().as_secs_f64(),
                    source: args.source.clone(),
                };
                link.status(status).await?;
            }
            _ = frame_tick.tick() => {
                if args.frames.is_some_and(|n| frame_id >= n) {
                    break;
                }
                let t0 = Instant::now();
                let (detections, candidates) = standin.frame(frame_id, unix_now_ns());
                link.detections(detections).await?;
                link.candidates(candidates).await?;
                publish_ms.push(t0.elapsed().as_secs_f32() * 1e3);
                frame_id += 1;
            }
        }
    }
    tracing::info!(frames = frame_id, bytes_sent = link.bytes_sent, "edge done");
    drop(link);
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("closing the zenoh session")?;
    Ok(())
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
