//! `loggrip-loadgen`: many simulated machines in one process, to load an operator station
//! (docs/load.md).
//!
//! It replays what a real edge published: the messages of one `loggrip-edge run` (the
//! simulator's or a recording's frames through the edge's pipeline) are captured once, then
//! every simulated machine publishes them again at `--rate-hz`, each with its own sender (site,
//! machine, session epoch, sequence numbers), its own liveliness token and fresh frame and
//! candidate ids, increasing per machine. One zenoh session carries all machines; bodies are
//! decoded once, and each tick only clones a body, restamps it and encodes it (a few µs).
//!
//! `loggrip-loadgen capture --out FILE` writes the captured messages; `loggrip-loadgen run
//! --messages FILE` replays them (without `--messages`, `run` captures first). At the end `run`
//! prints what it sent per machine (`--json`: one JSON object).

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context as _, bail};
use clap::{Args, Parser, Subcommand};
use loggrip_common::cli::{SessionMode, ZenohArgs};
use loggrip_common::protocol::edge_to_operator::{
    CameraFrame, Detections, EdgeStatus, GripCandidates, LogCloud,
};
use loggrip_common::protocol::keys::{Channel, MachineKeys};
use loggrip_common::protocol::{
    self, CandidateId, MachineId, MessageKind, Sender, SessionEpoch, SiteId, WireMessage,
    unix_now_ns,
};
use tokio::time::{Instant, MissedTickBehavior};
use zenoh::pubsub::Publisher;

/// First bytes of a message file; then per message a little-endian `u32` length and the
/// encoded envelope as the edge published it.
const MAGIC: &[u8] = b"loggrip-loadgen-messages/1\n";

#[derive(Debug, Parser)]
#[command(
    name = "loggrip-loadgen",
    version,
    about = "Many simulated machines in one process: replays an edge's recorded messages to load an operator station"
)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Publish the messages of `--machines` machines at `--rate-hz` for `--duration-s`.
    Run(RunArgs),
    /// Run the edge once on the source and write what it published to `--out`.
    Capture(CaptureArgs),
}

/// Where the replayed messages come from.
#[derive(Debug, Args)]
struct SourceArgs {
    /// A message file written by `loggrip-loadgen capture`.
    #[arg(long, value_name = "FILE", conflicts_with_all = ["recording", "scenario"])]
    messages: Option<PathBuf>,

    /// Capture from the edge run on this recording (`loggrip-edge sim export`,
    /// docs/recording.md).
    #[arg(long, value_name = "DIR", conflicts_with = "scenario")]
    recording: Option<PathBuf>,

    /// Capture from the edge run on this simulated scenario (`sim:NAME`).
    #[arg(long, value_name = "NAME", default_value = "sparse")]
    scenario: String,

    /// Frames the edge processes for the capture (they are replayed in a loop).
    #[arg(long, value_name = "N", default_value_t = 60)]
    capture_frames: u64,

    /// The `loggrip-edge` binary [default: beside this one, else on PATH].
    #[arg(long, value_name = "FILE")]
    edge: Option<PathBuf>,
}

#[derive(Debug, Args)]
struct CaptureArgs {
    #[command(flatten)]
    source: SourceArgs,

    /// The message file to write.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

#[derive(Debug, Args)]
struct RunArgs {
    #[command(flatten)]
    source: SourceArgs,

    /// Simulated machines.
    #[arg(long, default_value_t = 50)]
    machines: usize,

    /// Frames per second per machine (one `Detections` and one `GripCandidates` each).
    #[arg(long, value_name = "HZ", default_value_t = 15.0)]
    rate_hz: f64,

    /// `EdgeStatus` messages per second per machine.
    #[arg(long, value_name = "HZ", default_value_t = 1.0)]
    status_hz: f64,

    /// Camera frames (the captured JPEGs) per second per machine; 0 = none (needs a capture
    /// with camera frames: `loggrip-edge run --camera-hz`, which the capture asks for).
    #[arg(long, value_name = "HZ", default_value_t = 0.0)]
    camera_hz: f64,

    /// Log point clouds per second per machine; 0 = none.
    #[arg(long, value_name = "HZ", default_value_t = 0.0)]
    cloud_hz: f64,

    /// How long to publish.
    #[arg(long, value_name = "SECONDS", default_value_t = 25.0)]
    duration_s: f64,

    /// The machines' site.
    #[arg(long, default_value = "load")]
    site: SiteId,

    /// Machine ids are this prefix and a two-digit number from 01.
    #[arg(long, default_value = "m-")]
    machine_prefix: String,

    /// Wait at most this long for a subscriber of every machine's candidates before starting.
    #[arg(long, value_name = "SECONDS", default_value_t = 15.0)]
    wait_subscribers_s: f64,

    /// Batches in this session's transmission queue of each priority (zenoh's default: 2, at
    /// most 16). Fifty real edges have fifty queues; one session for fifty machines needs a
    /// longer one not to drop what they would not drop (docs/load.md).
    #[arg(long, value_name = "N", default_value_t = 16, value_parser = clap::value_parser!(u8).range(1..=16))]
    tx_queue_batches: u8,

    /// How long a put of a droppable message (all but events) waits for a free batch in this
    /// session's queue before zenoh drops it (zenoh's default: 1 ms). A real edge's queue
    /// carries one machine's 15 Hz; this one carries all of them, so it waits longer rather
    /// than drop what an edge would have sent (docs/load.md).
    #[arg(long, value_name = "MS", default_value_t = 50)]
    wait_before_drop_ms: u64,

    /// Print the report as one JSON object.
    #[arg(long)]
    json: bool,

    #[command(flatten)]
    zenoh: ZenohArgs,
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Cmd::Capture(args) => {
            let payloads = capture(&args.source).await?;
            let replay = Replay::from_payloads(&payloads)?;
            write_messages(&args.out, &payloads)?;
            eprintln!(
                "loadgen: {} messages ({} frames, {} camera frames, {} clouds) written to {}",
                payloads.len(),
                replay.frames.len(),
                replay.cameras.len(),
                replay.clouds.len(),
                args.out.display()
            );
            Ok(())
        }
        Cmd::Run(args) => run(args).await,
    }
}

fn write_messages(path: &Path, payloads: &[Vec<u8>]) -> anyhow::Result<()> {
    let mut out = MAGIC.to_vec();
    for p in payloads {
        out.extend_from_slice(&u32::try_from(p.len())?.to_le_bytes());
        out.extend_from_slice(p);
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

fn read_messages(path: &Path) -> anyhow::Result<Vec<Vec<u8>>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let Some(mut rest) = bytes.strip_prefix(MAGIC) else {
        bail!("{}: not a loggrip-loadgen message file", path.display());
    };
    let mut payloads = Vec::new();
    while !rest.is_empty() {
        let (len, tail) = rest
            .split_first_chunk::<4>()
            .with_context(|| format!("{}: truncated length", path.display()))?;
        let len = u32::from_le_bytes(*len) as usize;
        let payload = tail
            .get(..len)
            .with_context(|| format!("{}: truncated message", path.display()))?;
        payloads.push(payload.to_vec());
        rest = &tail[len..];
    }
    Ok(payloads)
}

/// The messages one edge run published, decoded: what every simulated machine replays.
struct Replay {
    /// Detections and candidates of the same frame, in frame order.
    frames: Vec<(Detections, GripCandidates)>,
    status: EdgeStatus,
    cameras: Vec<CameraFrame>,
    clouds: Vec<LogCloud>,
}

impl Replay {
    fn from_payloads(payloads: &[Vec<u8>]) -> anyhow::Result<Self> {
        fn body<M: WireMessage>(p: &[u8]) -> anyhow::Result<M> {
            Ok(protocol::decode::<M>(p)?.body)
        }
        let mut detections = std::collections::BTreeMap::new();
        let mut candidates = std::collections::BTreeMap::new();
        let (mut status, mut cameras, mut clouds) = (None, Vec::new(), Vec::new());
        for p in payloads {
            let (_, kind) = protocol::peek_kind(p)?;
            match MessageKind::from_byte(kind) {
                Some(MessageKind::Detections) => {
                    let d: Detections = body(p)?;
                    detections.insert(d.frame_id, d);
                }
                Some(MessageKind::GripCandidates) => {
                    let c: GripCandidates = body(p)?;
                    candidates.insert(c.frame_id, c);
                }
                Some(MessageKind::EdgeStatus) => status = Some(body::<EdgeStatus>(p)?),
                Some(MessageKind::CameraFrame) => cameras.push(body(p)?),
                Some(MessageKind::LogCloud) => clouds.push(body(p)?),
                _ => {}
            }
        }
        let frames: Vec<_> = detections
            .into_iter()
            .filter_map(|(id, d)| Some((d, candidates.remove(&id)?)))
            .collect();
        if frames.is_empty() {
            bail!("the capture has no frame with both detections and candidates");
        }
        let status = status.context("the capture has no EdgeStatus")?;
        Ok(Self {
            frames,
            status,
            cameras,
            clouds,
        })
    }
}

/// The `loggrip-edge` binary: `--edge`, else beside this executable, else `loggrip-edge`.
fn edge_binary(args: &SourceArgs) -> PathBuf {
    if let Some(edge) = &args.edge {
        return edge.clone();
    }
    std::env::current_exe()
        .ok()
        .and_then(|exe| Some(exe.parent()?.join("loggrip-edge")))
        .filter(|p| p.exists())
        .unwrap_or_else(|| PathBuf::from("loggrip-edge"))
}

/// The message file of `--messages`, or a fresh capture.
async fn load_or_capture(args: &SourceArgs) -> anyhow::Result<Vec<Vec<u8>>> {
    match &args.messages {
        Some(file) => read_messages(file),
        None => capture(args).await,
    }
}

/// Runs the edge on the source with a private peer session on a free loopback port (nothing
/// else hears it) and returns every status, detections, candidates, camera and cloud payload.
async fn capture(args: &SourceArgs) -> anyhow::Result<Vec<Vec<u8>>> {
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let zenoh = ZenohArgs {
        mode: Some(SessionMode::Peer),
        listen: vec![endpoint.clone()],
        ..ZenohArgs::default()
    };
    let session = loggrip_net::open_session(&zenoh).await?;
    let subscriber = session
        .declare_subscriber("loggrip/capture/source/**")
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let source = match &args.recording {
        Some(dir) => dir.display().to_string(),
        None => format!("sim:{}", args.scenario),
    };
    let edge = edge_binary(args);
    let mut child = Command::new(&edge)
        .args(["run", "--source", &source, "--site", "capture"])
        .args(["--machine", "source", "--rate-hz", "100"])
        .args(["--frames", &args.capture_frames.to_string()])
        .args([
            "--camera-hz",
            "2",
            "--cloud-hz",
            "2",
            "--connect",
            &endpoint,
        ])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {} (--edge FILE)", edge.display()))?;
    let started = std::time::Instant::now();
    let mut payloads = Vec::new();
    let mut exited_at = None;
    loop {
        match tokio::time::timeout(Duration::from_millis(100), subscriber.recv_async()).await {
            Ok(Ok(sample)) => payloads.push(sample.payload().to_bytes().into_owned()),
            Ok(Err(_)) => break,
            Err(_) => {}
        }
        if exited_at.is_none() && child.try_wait()?.is_some() {
            exited_at = Some(std::time::Instant::now());
        }
        if exited_at.is_some_and(|t| t.elapsed() > Duration::from_millis(500)) {
            break;
        }
        if started.elapsed() > Duration::from_mins(10) {
            let _ = child.kill();
            bail!("the capture from {source} took over 600 s");
        }
    }
    let status = child.wait()?;
    if !status.success() {
        let mut stderr = String::new();
        if let Some(mut e) = child.stderr.take() {
            let _ = e.read_to_string(&mut stderr);
        }
        bail!(
            "{} run --source {source} failed ({status}):\n{stderr}",
            edge.display()
        );
    }
    session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(payloads)
}

/// One simulated machine: its sender, publishers and liveliness token.
struct Machine {
    keys: MachineKeys,
    sender: Sender,
    status: Publisher<'static>,
    detections: Publisher<'static>,
    candidates: Publisher<'static>,
    camera: Option<Publisher<'static>>,
    cloud: Option<Publisher<'static>>,
    _alive: zenoh::liveliness::LivelinessToken,
}

impl Machine {
    async fn declare(
        session: &zenoh::Session,
        keys: MachineKeys,
        epoch: SessionEpoch,
        views: (bool, bool),
    ) -> anyhow::Result<Self> {
        let publisher = |c| loggrip_net::declare_publisher(session, keys.key(c), c);
        let camera = if views.0 {
            Some(publisher(Channel::CameraJpeg).await?)
        } else {
            None
        };
        let cloud = if views.1 {
            Some(publisher(Channel::Cloud).await?)
        } else {
            None
        };
        Ok(Self {
            sender: Sender::new(keys.site.clone(), keys.machine.clone(), epoch),
            status: publisher(Channel::Status).await?,
            detections: publisher(Channel::Detections).await?,
            candidates: publisher(Channel::Candidates).await?,
            camera,
            cloud,
            _alive: session
                .liveliness()
                .declare_token(keys.key(Channel::Alive))
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?,
            keys,
        })
    }
}

/// When every machine publishes what.
#[derive(Clone, Copy)]
struct Plan {
    period: Duration,
    start: Instant,
    end: Instant,
    /// Every how many frames a status (camera frame, cloud) goes out; 0 = never.
    status_every: u64,
    camera_every: u64,
    cloud_every: u64,
}

impl Plan {
    fn every(rate_hz: f64, hz: f64) -> u64 {
        if hz > 0.0 {
            ((rate_hz / hz).round() as u64).max(1)
        } else {
            0
        }
    }
}

/// What one machine sent.
#[derive(Clone, Debug, Default)]
struct Sent {
    messages: u64,
    bytes: u64,
    status: u64,
    detections: u64,
    candidates_messages: u64,
    /// Grip candidates in those messages.
    candidates: u64,
    camera: u64,
    cloud: u64,
    put_errors: u64,
    ticks: u64,
    /// Ticks skipped because the previous one ran late (never published).
    ticks_missed: u64,
    /// Ticks that started more than half a period after their time.
    ticks_late: u64,
    max_lateness_us: u64,
}

impl Sent {
    async fn put(&mut self, publisher: &Publisher<'_>, bytes: anyhow::Result<Vec<u8>>) -> bool {
        let Ok(bytes) = bytes else {
            self.put_errors += 1;
            return false;
        };
        let len = bytes.len() as u64;
        if publisher.put(bytes).await.is_err() {
            self.put_errors += 1;
            return false;
        }
        self.messages += 1;
        self.bytes += len;
        true
    }
}

fn encode<M: WireMessage>(sender: &mut Sender, body: M, now_ns: i64) -> anyhow::Result<Vec<u8>> {
    Ok(sender.encode(body, now_ns)?)
}

/// Publishes one machine's frames from `plan.start` (shifted by its share of a period) until
/// `plan.end`.
async fn drive(
    mut m: Machine,
    index: usize,
    count: usize,
    replay: Arc<Replay>,
    plan: Plan,
) -> (Machine, Sent) {
    let first = plan.start + plan.period.mul_f64(index as f64 / count as f64);
    let mut interval = tokio::time::interval_at(first, plan.period);
    interval.set_missed_tick_behavior(MissedTickBehavior::Skip);
    let mut sent = Sent::default();
    let mut next_candidate = 1;
    // Machines start at different places of the capture, so their messages differ in size.
    let phase = index * 7;
    loop {
        let at = interval.tick().await;
        if at >= plan.end {
            break;
        }
        let lateness = Instant::now().saturating_duration_since(at);
        sent.max_lateness_us = sent.max_lateness_us.max(lateness.as_micros() as u64);
        sent.ticks_late += u64::from(lateness > plan.period / 2);
        sent.ticks += 1;
        let frame = sent.ticks;
        let now_ns = unix_now_ns();
        let (det, cand) = &replay.frames[(phase + frame as usize) % replay.frames.len()];
        let mut d = det.clone();
        (d.frame_id, d.capture_time_ns) = (frame, now_ns);
        let bytes = encode(&mut m.sender, d, now_ns);
        sent.detections += u64::from(sent.put(&m.detections, bytes).await);
        let mut c = cand.clone();
        (c.frame_id, c.capture_time_ns) = (frame, now_ns);
        let proposed = c.proposed.take();
        for candidate in &mut c.candidates {
            if proposed == Some(candidate.id) {
                c.proposed = Some(CandidateId(next_candidate));
            }
            candidate.id = CandidateId(next_candidate);
            next_candidate += 1;
        }
        let n = c.candidates.len() as u64;
        let bytes = encode(&mut m.sender, c, now_ns);
        if sent.put(&m.candidates, bytes).await {
            sent.candidates_messages += 1;
            sent.candidates += n;
        }
        publish_slow_channels(&mut m, &mut sent, &replay, &plan, frame, now_ns).await;
    }
    let expected = (plan.end - first).as_secs_f64() / plan.period.as_secs_f64();
    sent.ticks_missed = (expected.ceil() as u64).saturating_sub(sent.ticks);
    (m, sent)
}

/// Status, camera frame and cloud of frame `frame`, when their rate says so.
async fn publish_slow_channels(
    m: &mut Machine,
    sent: &mut Sent,
    replay: &Replay,
    plan: &Plan,
    frame: u64,
    now_ns: i64,
) {
    let due = |every: u64| every > 0 && (frame - 1).is_multiple_of(every);
    if due(plan.status_every) {
        let mut s = replay.status.clone();
        s.frames_total = frame;
        s.uptime_s = (Instant::now() - plan.start).as_secs_f64();
        s.frame_rate_hz = (1.0 / plan.period.as_secs_f64()) as f32;
        let bytes = encode(&mut m.sender, s, now_ns);
        sent.status += u64::from(sent.put(&m.status, bytes).await);
    }
    let k = (frame / plan.camera_every.max(1)) as usize;
    if let (true, Some(p), Some(cam)) = (
        due(plan.camera_every),
        &m.camera,
        replay.cameras.get(k % replay.cameras.len().max(1)),
    ) {
        let mut cam = cam.clone();
        (cam.frame_id, cam.capture_time_ns) = (frame, now_ns);
        let bytes = encode(&mut m.sender, cam, now_ns);
        sent.camera += u64::from(sent.put(p, bytes).await);
    }
    let k = (frame / plan.cloud_every.max(1)) as usize;
    if let (true, Some(p), Some(cloud)) = (
        due(plan.cloud_every),
        &m.cloud,
        replay.clouds.get(k % replay.clouds.len().max(1)),
    ) {
        let mut cloud = cloud.clone();
        (cloud.frame_id, cloud.capture_time_ns) = (frame, now_ns);
        let bytes = encode(&mut m.sender, cloud, now_ns);
        sent.cloud += u64::from(sent.put(p, bytes).await);
    }
}

/// The session of `--connect` and the other zenoh arguments (through `loggrip_net`, so with
/// multicast scouting off), with `batches` batches per priority queue and droppable messages
/// waiting up to `wait_ms` for one.
async fn open_session(
    args: &ZenohArgs,
    batches: u8,
    wait_ms: u64,
) -> anyhow::Result<zenoh::Session> {
    let mut config = loggrip_net::zenoh_config(args)?;
    config
        .insert_json5(
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            &(wait_ms * 1000).to_string(),
        )
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for priority in [
        "real_time",
        "interactive_high",
        "interactive_low",
        "data_high",
        "data",
        "data_low",
    ] {
        config
            .insert_json5(
                &format!("transport/link/tx/queue/size/{priority}"),
                &batches.to_string(),
            )
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
}

/// Waits until every machine's candidates have a subscriber (the operator), at most `limit`.
async fn wait_for_subscribers(machines: &[Machine], limit: Duration) -> bool {
    let start = std::time::Instant::now();
    loop {
        let mut all = true;
        for m in machines {
            let matching = m
                .candidates
                .matching_status()
                .await
                .is_ok_and(|s| s.matching());
            if !matching {
                all = false;
                break;
            }
        }
        if all {
            return true;
        }
        if start.elapsed() >= limit {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// This process's CPU time (user + system), seconds, from `/proc/self/stat`.
fn own_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.rsplit_once(") ")?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    let hz = Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok()?.trim().parse::<f64>().ok())
        .unwrap_or(100.0);
    Some(ticks as f64 / hz)
}

/// This process's peak resident memory (`VmHWM`), MiB.
fn own_peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

async fn run(args: RunArgs) -> anyhow::Result<()> {
    if !(args.rate_hz > 0.0 && args.rate_hz <= 1000.0) || args.machines == 0 {
        bail!("--rate-hz must be in (0, 1000] and --machines at least 1");
    }
    let replay = Arc::new(Replay::from_payloads(
        &load_or_capture(&args.source).await?,
    )?);
    if (args.camera_hz > 0.0 && replay.cameras.is_empty())
        || (args.cloud_hz > 0.0 && replay.clouds.is_empty())
    {
        bail!("--camera-hz / --cloud-hz need camera frames / clouds in the capture");
    }
    let session =
        open_session(&args.zenoh, args.tx_queue_batches, args.wait_before_drop_ms).await?;
    let base = loggrip_net::new_epoch();
    let mut machines = Vec::with_capacity(args.machines);
    for i in 0..args.machines {
        let id = format!("{}{:02}", args.machine_prefix, i + 1);
        let keys = MachineKeys::new(args.site.clone(), MachineId::new(id)?);
        let epoch = SessionEpoch(
            base.0
                .wrapping_add(0x9E37_79B9_7F4A_7C15_u64.wrapping_mul(i as u64)),
        );
        let views = (args.camera_hz > 0.0, args.cloud_hz > 0.0);
        machines.push(Machine::declare(&session, keys, epoch, views).await?);
    }
    let matched =
        wait_for_subscribers(&machines, Duration::from_secs_f64(args.wait_subscribers_s)).await;
    if !matched {
        eprintln!("loadgen: not every machine's candidates have a subscriber; starting anyway");
    }
    let cpu_start = own_cpu_s();
    let start = Instant::now() + Duration::from_millis(50);
    let plan = Plan {
        period: Duration::from_secs_f64(1.0 / args.rate_hz),
        start,
        end: start + Duration::from_secs_f64(args.duration_s.max(0.0)),
        status_every: Plan::every(args.rate_hz, args.status_hz),
        camera_every: Plan::every(args.rate_hz, args.camera_hz),
        cloud_every: Plan::every(args.rate_hz, args.cloud_hz),
    };
    let count = machines.len();
    let tasks: Vec<_> = machines
        .into_iter()
        .enumerate()
        .map(|(i, m)| tokio::spawn(drive(m, i, count, replay.clone(), plan)))
        .collect();
    let mut results = Vec::with_capacity(count);
    for t in tasks {
        results.push(t.await?);
    }
    let elapsed = (Instant::now() - start).as_secs_f64();
    let cpu_s = own_cpu_s().zip(cpu_start).map(|(b, a)| b - a);
    // Let the last messages leave before the liveliness tokens and the session go.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let report = report(
        &args,
        &results,
        elapsed,
        cpu_s,
        replay.frames.len(),
        matched,
    );
    drop(results);
    session.close().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    if args.json {
        println!("{report}");
    } else {
        print_text(&report);
    }
    Ok(())
}

fn report(
    args: &RunArgs,
    results: &[(Machine, Sent)],
    elapsed_s: f64,
    cpu_s: Option<f64>,
    frames: usize,
    matched: bool,
) -> serde_json::Value {
    let duration_s = args.duration_s.max(f64::EPSILON);
    let per_machine: Vec<serde_json::Value> = results
        .iter()
        .map(|(m, s)| {
            serde_json::json!({
                "site": m.keys.site.to_string(),
                "machine": m.keys.machine.to_string(),
                "epoch": m.sender.epoch().0.to_string(),
                "messages": s.messages,
                "bytes": s.bytes,
                "status_messages": s.status,
                "detections_messages": s.detections,
                "candidates_messages": s.candidates_messages,
                "candidates": s.candidates,
                "camera_messages": s.camera,
                "cloud_messages": s.cloud,
                "put_errors": s.put_errors,
                "achieved_rate_hz": s.candidates_messages as f64 / duration_s,
                "ticks": s.ticks,
                "ticks_missed": s.ticks_missed,
                "ticks_late": s.ticks_late,
                "max_lateness_ms": s.max_lateness_us as f64 / 1000.0,
            })
        })
        .collect();
    let sum = |f: fn(&Sent) -> u64| results.iter().map(|(_, s)| f(s)).sum::<u64>();
    serde_json::json!({
        "machines": results.len(),
        "rate_hz": args.rate_hz,
        "duration_s": args.duration_s,
        "elapsed_s": elapsed_s,
        "replayed_frames": frames,
        "subscribers_matched": matched,
        "cpu_percent_of_core": cpu_s.map(|c| 100.0 * c / elapsed_s.max(f64::EPSILON)),
        "peak_rss_mib": own_peak_rss_mib(),
        "totals": {
            "messages": sum(|s| s.messages),
            "bytes": sum(|s| s.bytes),
            "candidates_messages": sum(|s| s.candidates_messages),
            "detections_messages": sum(|s| s.detections),
            "status_messages": sum(|s| s.status),
            "put_errors": sum(|s| s.put_errors),
            "ticks": sum(|s| s.ticks),
            "ticks_missed": sum(|s| s.ticks_missed),
            "ticks_late": sum(|s| s.ticks_late),
            "max_lateness_ms": results.iter().map(|(_, s)| s.max_lateness_us).max().unwrap_or(0) as f64 / 1000.0,
        },
        "per_machine": per_machine,
    })
}

fn print_text(report: &serde_json::Value) {
    for m in report["per_machine"].as_array().into_iter().flatten() {
        println!(
            "{}/{}: {} messages, {} bytes, {} candidate messages ({} candidates), {:.2} Hz, {} ticks missed, {} late, max lateness {:.1} ms",
            m["site"].as_str().unwrap_or("?"),
            m["machine"].as_str().unwrap_or("?"),
            m["messages"],
            m["bytes"],
            m["candidates_messages"],
            m["candidates"],
            m["achieved_rate_hz"].as_f64().unwrap_or(0.0),
            m["ticks_missed"],
            m["ticks_late"],
            m["max_lateness_ms"].as_f64().unwrap_or(0.0),
        );
    }
    let t = &report["totals"];
    println!(
        "total: {} machines x {} Hz for {} s: {} messages, {} bytes, {} candidate messages, {} ticks missed, {} late; loadgen CPU {:.1} % of a core, peak RSS {:.1} MiB",
        report["machines"],
        report["rate_hz"],
        report["duration_s"],
        t["messages"],
        t["bytes"],
        t["candidates_messages"],
        t["ticks_missed"],
        t["ticks_late"],
        report["cpu_percent_of_core"].as_f64().unwrap_or(f64::NAN),
        report["peak_rss_mib"].as_f64().unwrap_or(f64::NAN),
    );
}
