//! `loggrip-edge run`: the edge's main loop and its Zenoh shell.
//!
//! Frames come from the pipeline thread ([`crate::feed`]); commands come in on the machine's
//! command queryable and heartbeats on its heartbeat key; every one of them goes through the
//! command [`Authority`], whose replies, events and crane directives this loop carries out.
//! The loop owns no safety logic of its own: it only moves bytes between Zenoh, the authority
//! and the crane.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use loggrip_common::cli::ZenohArgs;
use loggrip_common::protocol::edge_to_operator::{
    EdgeEvent, EdgeStatus, GripMethod, Health, Stage, StageLatency,
};
use loggrip_common::protocol::keys::{Channel, MachineKeys};
use loggrip_common::protocol::{MachineId, SiteId, unix_now_ns};

use crate::audit::EdgeAudit;
use crate::control::{
    Authority, AuthorityConfig, Choices, CraneDirective, EdgeIdentity, Effects, GripResult,
};
use crate::crane::SimCrane;
use crate::eval::methods;
use crate::feed::{self, Feed, FeedHandle, Pacing};
use crate::grip::SkipCounts;
use crate::link::EdgeLink;
use crate::pipeline::{FrameOutput, Pipeline, PipelineConfig, StageTimes};
use crate::sim::source::{SourceOptions, open_source};
use crate::standin::StandIn;
use crate::view::{ViewConfig, ViewProducts, Views};

/// Arguments of `loggrip-edge run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Where frames come from: `sim:sparse`, `sim:dense`, `sim:unorganized`, `sim:FILE.toml`
    /// (the simulator), a recording directory (docs/recording.md), or `standin` (synthetic
    /// detections without perception, to bring up a link).
    #[arg(long, default_value = "sim:sparse", value_name = "SOURCE")]
    pub source: String,

    /// Simulator seed [default: the scenario's]; also seeds the oracle's detector error model.
    #[arg(long)]
    pub seed: Option<u64>,

    #[command(flatten)]
    pub segmenter: methods::SegmenterArgs,

    /// Grip method: `paper` (the published method) or `fused` (ground rejection, a whole-log
    /// model fused over time, uncertainty and grasp probability; docs/evaluation.md).
    #[arg(long, default_value = "paper", value_name = "NAME")]
    pub method: String,

    /// Bundle grips of the fused method: `on` proposes a grip around the proposed log and its
    /// adjacent, parallel neighbours when the grapple holds them all; `off`, single logs only.
    #[arg(long, default_value = "on", value_name = "ON_OFF", value_parser = ["on", "off"])]
    pub bundles: String,

    /// Threads the fused method spreads a frame's logs over (0: the machine's cores). The
    /// estimates are the same on any number; one leaves the other cores to the rest of the
    /// machine at the cost of the grip stage's latency.
    #[arg(long, default_value_t = 0, value_name = "N")]
    pub grip_threads: usize,

    /// Lowest detection score a candidate needs to be proposed. 0.4 is the low end of the
    /// threshold the paper found would have removed its road misdetections; 0 proposes from
    /// every detection, as the paper's method did.
    #[arg(long, default_value_t = 0.4, value_name = "SCORE")]
    pub min_score: f32,

    /// Camera frames (downsampled JPEG) per second for viewers, on `camera/jpeg`; 0 = none.
    #[arg(long, default_value_t = 2.0, value_name = "HZ")]
    pub camera_hz: f64,

    /// Width of those JPEGs (pixels; the height keeps the aspect ratio).
    #[arg(long, default_value_t = 640, value_name = "PX")]
    pub camera_width: u32,

    /// Log point clouds per second for viewers, on `cloud`; 0 = none.
    #[arg(long, default_value_t = 2.0, value_name = "HZ")]
    pub cloud_hz: f64,

    /// Simulator only: end the run once every log of the scenario has been loaded; exit with an
    /// error when the frames run out (or Ctrl-C) first.
    #[arg(long)]
    pub until_cleared: bool,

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

    /// How long one grip takes (the crane's swing, in source time).
    #[arg(long, default_value_t = 2.0, value_name = "SECONDS")]
    pub grip_s: f64,

    /// The operator watchdog: while a grip is pending or running, hold when the controlling
    /// operator's heartbeats stop for this long.
    #[arg(long, default_value_t = 500, value_name = "MS")]
    pub watchdog_ms: u64,

    /// Also publish the grip candidates as ROS 2 messages on `rmw_zenoh` keys, for a ROS 2 crane
    /// controller: `/loggrip/<machine>/candidates` (`geometry_msgs/PoseArray`, the proposed
    /// first) and `/loggrip/<machine>/grip` (`geometry_msgs/PoseStamped`), frame `map`
    /// (docs/ros2.md).
    #[arg(long)]
    pub ros2_out: bool,

    /// The ROS domain id of `--ros2-out`.
    #[arg(long, value_name = "ID", env = "ROS_DOMAIN_ID", default_value_t = 0)]
    pub ros2_domain: u32,

    /// The operators who may command this machine: an allow-list file, one `<operator id>
    /// <ed25519 public key, hex>` per line (`loggrip-operator keygen` prints the line). Every
    /// command and heartbeat must then be signed by a listed key and name its operator; others
    /// are refused as `NotAuthorized` before any other check. The file must not be writable by
    /// group or others. Without it the edge accepts unsigned commands (development only: it
    /// warns at start-up). docs/security.md.
    #[arg(long, value_name = "FILE", env = "LOGGRIP_OPERATOR_KEYS")]
    pub operator_keys: Option<PathBuf>,

    /// Keep an audit log here: every command and its reply, every mode and control change,
    /// grip and crane directive, hash-chained and synced before the edge acts
    /// (`loggrip-operator audit verify FILE` checks it). An existing log is verified and
    /// continued; a tampered one is refused. Created with mode 0600. docs/security.md.
    #[arg(long, value_name = "FILE", env = "LOGGRIP_EDGE_AUDIT")]
    pub audit: Option<PathBuf>,

    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Where messages come from.
enum Producer {
    /// Synthetic detections; it has no crane, so every grip it is ordered fails at once.
    StandIn {
        standin: StandIn,
        tick: tokio::time::Interval,
        crane_reports: Vec<Feed>,
    },
    Pipeline(FeedHandle),
}

impl Producer {
    /// Hands a crane directive to whatever drives the crane.
    fn steer(&mut self, directive: CraneDirective) {
        match self {
            Self::StandIn { crane_reports, .. } => {
                if let CraneDirective::Grip(order) = directive {
                    crane_reports.push(Feed::GripFinished {
                        order,
                        result: GripResult::Failed {
                            reason: "the stand-in source has no crane".into(),
                        },
                    });
                }
            }
            Self::Pipeline(handle) => {
                // The channel holds 8 directives and the authority issues at most one grip at a
                // time, so it is never full; if the thread is gone, the grip is reported failed
                // when the feed ends.
                if let Err(e) = handle.crane.try_send(directive) {
                    tracing::error!("crane directive not delivered: {e}");
                }
            }
        }
    }

    /// Hands the operator's choices to the proposal (the stand-in proposes on its own).
    fn choose(&mut self, choices: Choices) {
        if let Self::Pipeline(handle) = self {
            // Fails only when the pipeline thread is gone, and then nothing is proposed.
            let _ = handle.choices.send(choices);
        }
    }

    /// The next item; `None` when the producer is done.
    async fn next(&mut self, frames: u64, max_frames: Option<u64>) -> Option<Feed> {
        match self {
            Self::StandIn {
                standin,
                tick,
                crane_reports,
            } => {
                if let Some(report) = crane_reports.pop() {
                    return Some(report);
                }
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
                    views: ViewProducts::default(),
                    view_error: None,
                })))
            }
            Self::Pipeline(handle) => handle.feed.recv().await,
        }
    }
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
        return Ok((
            Producer::StandIn {
                standin: StandIn::default(),
                tick,
                crane_reports: Vec::new(),
            },
            rate_hz,
        ));
    }
    if !(args.grip_s.is_finite() && (0.0..=120.0).contains(&args.grip_s)) {
        anyhow::bail!("--grip-s {} is outside 0..=120", args.grip_s);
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
    let segmenter = methods::build_segmenter(&args.segmenter, args.seed.unwrap_or(0))?;
    let method = match args.method.as_str() {
        "paper" => GripMethod::Paper,
        "fused" => GripMethod::Fused,
        other => anyhow::bail!("unknown method `{other}`: expected `paper` or `fused`"),
    };
    let selection = methods::selection(args.min_score)?;
    let estimator = methods::build_method_with(
        &args.method,
        selection,
        args.bundles == "on",
        args.grip_threads,
        segmenter.mask_shortfall_px(),
    )?;
    for (flag, hz) in [
        ("--camera-hz", args.camera_hz),
        ("--cloud-hz", args.cloud_hz),
    ] {
        if !(hz.is_finite() && (0.0..=30.0).contains(&hz)) {
            anyhow::bail!("{flag} {hz} is outside 0..=30");
        }
    }
    if !(16..=4096).contains(&args.camera_width) {
        anyhow::bail!("--camera-width {} is outside 16..=4096", args.camera_width);
    }
    let views = Views::new(ViewConfig {
        camera_hz: args.camera_hz,
        camera_width_px: args.camera_width,
        cloud_hz: args.cloud_hz,
        ..ViewConfig::default()
    });
    let config = PipelineConfig {
        selection,
        ..PipelineConfig::default()
    };
    let pipeline = Pipeline::new(segmenter, estimator, method, config).with_views(views);
    let pacing = Pacing {
        rate_hz: Some(rate_hz),
        max_frames: args.frames,
        until_cleared: args.until_cleared,
    };
    // The grip's duration is in source time: frames at the source's own rate.
    let crane = SimCrane::new(Duration::from_secs_f64(args.grip_s), source.frame_rate_hz());
    let handle = feed::spawn(source, pipeline, Box::new(crane), pacing)
        .context("starting the pipeline thread")?;
    Ok((Producer::Pipeline(handle), rate_hz))
}

fn check_rate(rate_hz: f64) -> anyhow::Result<()> {
    if rate_hz.is_finite() && rate_hz > 0.0 && rate_hz <= 240.0 {
        Ok(())
    } else {
        anyhow::bail!("frame rate {rate_hz} Hz is outside (0, 240]")
    }
}

/// Publishes the authority's events and hands its crane directives on.
async fn carry_out(
    link: &mut EdgeLink,
    producer: &mut Producer,
    audit: &mut EdgeAudit,
    effects: Effects,
) -> anyhow::Result<()> {
    // Recorded (and synced) before anything is published or the crane is told.
    for event in &effects.events {
        audit.event(event);
    }
    for directive in &effects.crane {
        audit.directive(directive);
    }
    // The feed and the crane are told before the events are queued: an essential event waits
    // when the outbox is full (crate::outbox), and a hold must not wait behind it.
    for event in &effects.events {
        if let EdgeEvent::ChoicesChanged {
            selected_track,
            rejected_tracks,
        } = event
        {
            producer.choose(Choices {
                selected_track: *selected_track,
                rejected_tracks: rejected_tracks.iter().copied().collect(),
            });
        }
    }
    for directive in effects.crane {
        tracing::info!("crane: {directive:?}");
        producer.steer(directive);
    }
    for event in effects.events {
        tracing::info!("event: {event:?}");
        link.event(event).await?;
    }
    Ok(())
}

/// Reads `--operator-keys`; without it, says loudly that commands are not authenticated.
fn operator_allow_list(
    path: Option<&std::path::Path>,
) -> anyhow::Result<Option<loggrip_common::auth::OperatorKeys>> {
    let Some(path) = path else {
        tracing::warn!(
            "no --operator-keys: unsigned commands are accepted (development only; \
             docs/security.md)"
        );
        return Ok(None);
    };
    let keys = loggrip_common::auth::load_operator_keys(path)
        .context("reading the operator allow-list (--operator-keys)")?;
    if keys.is_empty() {
        anyhow::bail!(
            "{}: the operator allow-list is empty: nobody could command this machine",
            path.display()
        );
    }
    tracing::info!(
        operators = %keys.operators().map(ToString::to_string).collect::<Vec<_>>().join(", "),
        "commands must be signed by one of {} operator keys",
        keys.len()
    );
    Ok(Some(keys))
}

/// Runs the edge until the frames are done or Ctrl-C.
// One select loop over every input reads best in one place.
#[allow(clippy::too_many_lines)]
pub async fn run(args: RunArgs) -> anyhow::Result<()> {
    let operator_keys = operator_allow_list(args.operator_keys.as_deref())?;
    let (mut producer, rate_hz) = open_producer(&args)?;
    let session = loggrip_net::open_session(&args.zenoh).await?;
    let keys = MachineKeys::new(args.site.clone(), args.machine.clone());
    let epoch = loggrip_net::new_epoch();
    let mut link = EdgeLink::declare(&session, keys.clone(), epoch)
        .await
        .context("declaring the edge's keys")?;
    let mut ros2_out = if args.ros2_out {
        Some(
            crate::ros2::out::Ros2Out::declare(&session, args.ros2_domain, args.machine.as_str())
                .await?,
        )
    } else {
        None
    };
    let command_key = keys.key(Channel::Command);
    let commands = session
        .declare_queryable(command_key.clone())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("declaring the command queryable {command_key}"))?;
    let heartbeat_key = keys.key(Channel::OperatorHeartbeat);
    let heartbeats = session
        .declare_subscriber(heartbeat_key.clone())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("subscribing to {heartbeat_key}"))?;
    let identity = EdgeIdentity {
        site: keys.site.clone(),
        machine: keys.machine.clone(),
        epoch,
    };
    let mut audit = match &args.audit {
        Some(path) => EdgeAudit::open(path, &identity)?,
        None => EdgeAudit::off(),
    };
    let mut authority = Authority::new(
        identity,
        AuthorityConfig {
            watchdog: Duration::from_millis(args.watchdog_ms),
            operator_keys,
            ..AuthorityConfig::default()
        },
        loggrip_net::new_epoch().0,
    );
    tracing::info!(
        keys = %link.keys().all(),
        epoch = %link.epoch(),
        zid = %session.zid(),
        "edge up; source {} at {rate_hz:.1} Hz",
        args.source
    );

    let started = Instant::now();
    let mut status_tick = tokio::time::interval(Duration::from_secs(1));
    // The watchdog's resolution: a tenth of its period, at most 50 ms.
    let mut watchdog_tick =
        tokio::time::interval(Duration::from_millis((args.watchdog_ms / 10).clamp(5, 50)));
    let mut frames: u64 = 0;
    let mut skipped: u64 = 0;
    let mut last_skip: Option<String> = None;
    let mut frames_at_last_status: u64 = 0;
    let mut last_status = Instant::now();
    let mut samples = Samples::default();
    let mut cleared = false;
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    loop {
        tokio::select! {
            _ = &mut ctrl_c => {
                tracing::info!("Ctrl-C: stopping");
                break;
            }
            // Replies and events leave on the outbox's thread (crate::outbox): a client that
            // reads them slowly must not hold this loop; while they wait no command is taken.
            query = commands.recv_async(), if link.takes_commands() => {
                let Ok(query) = query else { break };
                let bytes = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
                let response = authority.handle_command_bytes(&bytes, Instant::now());
                audit.command(&bytes, &response.reply);
                if let Err(e) = link.reply(query, response.reply) {
                    tracing::warn!("command reply not sent: {e:#}");
                }
                carry_out(&mut link, &mut producer, &mut audit, response.effects).await?;
            }
            sample = heartbeats.recv_async() => {
                let Ok(sample) = sample else { break };
                let response = authority.handle_heartbeat_bytes(&sample.payload().to_bytes(), Instant::now());
                if let Err(e) = &response.verdict {
                    tracing::debug!("heartbeat refused: {e}");
                }
                carry_out(&mut link, &mut producer, &mut audit, response.effects).await?;
            }
            _ = watchdog_tick.tick() => {
                // Heartbeats that arrived while this loop was busy (a long frame, a slow
                // publish) count before the watchdog judges: `select!` may pick this branch
                // ahead of them, which held the crane for an operator that was there.
                while let Ok(Some(sample)) = heartbeats.try_recv() {
                    let response = authority.handle_heartbeat_bytes(&sample.payload().to_bytes(), Instant::now());
                    if let Err(e) = &response.verdict {
                        tracing::debug!("heartbeat refused: {e}");
                    }
                    carry_out(&mut link, &mut producer, &mut audit, response.effects).await?;
                }
                let effects = authority.tick(Instant::now());
                carry_out(&mut link, &mut producer, &mut audit, effects).await?;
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
                if matches!(producer, Producer::StandIn { .. }) {
                    issues.push("stand-in source: detections are synthetic".to_owned());
                }
                if let Some(reason) = last_skip.take() {
                    issues.push(format!("{skipped} frames skipped so far; last: {reason}"));
                }
                if let Some(e) = audit.failure() {
                    issues.push(format!("audit log not written: {e}"));
                }
                let dropped = link.dropped_rejections();
                if dropped > 0 {
                    issues.push(format!(
                        "{dropped} rejection events not published so far: the link was congested"
                    ));
                }
                let status = EdgeStatus {
                    mode: authority.mode(),
                    health: if issues.is_empty() { Health::Ok } else { Health::Degraded },
                    issues,
                    frame_rate_hz: fps as f32,
                    stage_latency: samples.drain(),
                    controller: authority.controller().cloned(),
                    frames_total: frames,
                    uptime_s: started.elapsed().as_secs_f64(),
                    source: args.source.clone(),
                };
                link.status(status).await?;
            }
            next = producer.next(frames, args.frames) => {
                let Some(feed) = next else { break };
                let now = Instant::now();
                match feed {
                    Feed::Frame(out) => {
                        let t0 = Instant::now();
                        samples.segment.push(out.times.segment_ms as f32);
                        samples.track.push(out.times.track_ms as f32);
                        samples.grip.push(out.times.grip_ms as f32);
                        let effects = authority.update_candidates(&out.candidates, now);
                        link.detections(out.detections).await?;
                        if let Some(ros2) = ros2_out.as_mut() {
                            ros2.publish(&out.candidates).await?;
                        }
                        link.candidates(out.candidates).await?;
                        if let Some(camera) = out.views.camera {
                            link.camera(camera).await?;
                        }
                        if let Some(cloud) = out.views.cloud {
                            link.cloud(cloud).await?;
                        }
                        if let Some(e) = out.view_error {
                            tracing::warn!("view products: {e}");
                        }
                        samples.publish.push(t0.elapsed().as_secs_f32() * 1e3);
                        frames += 1;
                        carry_out(&mut link, &mut producer, &mut audit, effects).await?;
                    }
                    Feed::GripStarted { order } => {
                        match authority.grip_started(order.candidate, now) {
                            Ok(effects) => carry_out(&mut link, &mut producer, &mut audit, effects).await?,
                            Err(e) => tracing::warn!("crane report: {e}"),
                        }
                    }
                    Feed::GripFinished { order, result } => {
                        match authority.grip_finished(order.candidate, result, now) {
                            Ok(effects) => carry_out(&mut link, &mut producer, &mut audit, effects).await?,
                            Err(e) => tracing::warn!("crane report: {e}"),
                        }
                    }
                    Feed::Skipped { frame, reason } => {
                        tracing::warn!(?frame, "frame skipped: {reason}");
                        skipped += 1;
                        last_skip = Some(reason);
                    }
                    Feed::Cleared => {
                        tracing::info!("every log of the scenario is loaded");
                        cleared = true;
                    }
                    Feed::End => break,
                }
            }
        }
    }
    audit.close();
    tracing::info!(frames, skipped, bytes_sent = link.bytes_sent, "edge done");
    for (channel, t) in link.traffic() {
        tracing::info!(
            "sent on {}: {} messages, {} bytes, {:.0} bytes per frame",
            channel.suffix(),
            t.messages,
            t.bytes,
            t.bytes as f64 / frames.max(1) as f64
        );
    }
    // Let the last replies and events leave before the liveliness token goes with the link:
    // subscribers that stop at "offline" would otherwise miss them.
    if let Some(outbox) = link.finish_outbox() {
        let sent = tokio::task::spawn_blocking(move || outbox.finish())
            .await
            .context("the edge's outbox thread")?;
        if sent.is_none() {
            tracing::warn!(
                "replies and events still waiting for the network after {:?}: not sent",
                crate::outbox::FLUSH_TIMEOUT
            );
        }
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    drop(link);
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("closing the zenoh session")?;
    if args.until_cleared && !cleared {
        anyhow::bail!("--until-cleared: the run ended with logs still on the ground");
    }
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
