//! `loggrip-operator run`: a teleoperation station. It keeps the fleet state, takes control of
//! one machine, keeps the edge's watchdog fed with heartbeats, and approves grips as its policy
//! says; at the end it prints a summary.
//!
//! Policies: `manual` observes and holds control but approves nothing on its own: a person
//! approves on the web page; `auto-approve` approves each proposed candidate that the edge
//! judges graspable, one grip at a time.
//!
//! The station keeps the state of every machine it hears (not only its own) in one
//! [`WebState`], which its web page and HTTP API (`--http`, docs/operator.md) read and send
//! commands through; the page may take control of any machine, and the station keeps the
//! watchdog of every machine it controls fed.
//!
//! Commands run as their own tasks so that heartbeats never wait behind a command's reply.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use loggrip_common::cli::ZenohArgs;
use loggrip_common::protocol::edge_to_operator::{EdgeEvent, GraspClass, Mode};
use loggrip_common::protocol::keys::{self, Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::{Action, OperatingMode, Outcome, RejectReason};
use loggrip_common::protocol::{CandidateId, MachineId, OperatorId, SiteId, unix_now_ns};

use crate::commander::{CommandError, CommandSink as _, Commander, Sent, ZenohSink};
use crate::fleet::Applied;
use crate::web::metrics::MachineMetrics;
use crate::web::{Origin, WebState};

/// The web page's address when `--http` is not given.
pub const DEFAULT_HTTP: &str = "127.0.0.1:8080";

/// Where the web page and HTTP API listen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HttpAddr {
    /// `--http off`: no web server.
    Off,
    /// `--http ADDR`, e.g. `127.0.0.1:8080` (`127.0.0.1:0`: any free port).
    At(SocketAddr),
}

impl std::str::FromStr for HttpAddr {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s.eq_ignore_ascii_case("off") {
            return Ok(Self::Off);
        }
        s.parse().map(Self::At).map_err(|e| {
            format!("{s:?} is neither `off` nor an address such as 127.0.0.1:8080 ({e})")
        })
    }
}

/// What the station approves by itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// Approve nothing without a person.
    Manual,
    /// Approve every proposed candidate the edge judges graspable, one grip at a time.
    AutoApprove,
}

/// Whether the station receives camera frames and point clouds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Views {
    On,
    Off,
}

/// The next sample of any of `subscribers` (at least one); `None` once one has closed.
async fn next_sample(
    subscribers: &[zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >],
) -> Option<zenoh::sample::Sample> {
    let waits = subscribers.iter().map(|s| Box::pin(s.recv_async()));
    futures_util::future::select_all(waits).await.0.ok()
}

/// Arguments of `loggrip-operator run`.
#[derive(Debug, clap::Args)]
pub struct StationArgs {
    /// This operator's id, e.g. `anna@cabin-2`.
    #[arg(long, default_value = "operator@station", env = "LOGGRIP_OPERATOR")]
    pub operator: OperatorId,

    /// The site of the machine to control.
    #[arg(long, default_value = "dev", env = "LOGGRIP_SITE")]
    pub site: SiteId,

    /// The machine to take control of.
    #[arg(long, default_value = "edge-1", env = "LOGGRIP_MACHINE")]
    pub machine: MachineId,

    #[arg(long, value_enum, default_value = "manual")]
    pub policy: Policy,

    /// Exit after this many seconds [default: when the machine goes offline, or Ctrl-C].
    #[arg(long, value_name = "SECONDS")]
    pub duration_s: Option<f64>,

    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,

    /// Sign every command and heartbeat with this operator key file (`loggrip-operator
    /// keygen`; mode 0600, its operator must be `--operator`). Edges with an allow-list refuse
    /// anything unsigned (docs/security.md).
    #[arg(long, value_name = "FILE", env = "LOGGRIP_SIGNING_KEY")]
    pub signing_key: Option<std::path::PathBuf>,

    /// Keep an audit log here: every command sent, every reply (or its absence), every mode,
    /// control and grip event the machines report; hash-chained, synced before a command
    /// leaves (`loggrip-operator audit verify FILE`). An existing log is verified and
    /// continued; a tampered one is refused.
    #[arg(long, value_name = "FILE", env = "LOGGRIP_STATION_AUDIT")]
    pub audit: Option<std::path::PathBuf>,

    /// Heartbeat period (ms); the edge holds when it hears none for its watchdog period.
    #[arg(long, default_value_t = 100, value_name = "MS")]
    pub heartbeat_ms: u64,

    /// How long to wait for the edge's reply to one attempt of a command (ms). It must exceed
    /// the link's round trip: on a satellite or a congested cellular link, raise it.
    #[arg(long, default_value_t = 500, value_name = "MS")]
    pub command_timeout_ms: u64,

    /// Attempts per command before it is reported unanswered (every attempt sends the same
    /// signed bytes; the edge answers a repeat from its reply cache and never acts twice).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=20), value_name = "N")]
    pub command_attempts: u32,

    /// Where the web page and HTTP API listen (docs/operator.md), or `off`
    /// [default: 127.0.0.1:8080; when that port is taken, a free port of 127.0.0.1, logged].
    /// An address given here that cannot be bound is an error.
    #[arg(long, value_name = "ADDR|off")]
    pub http: Option<HttpAddr>,

    /// `off`: do not receive the machines' camera frames and point clouds (most of an edge's
    /// data: about 50 of its 70 KB/s by default). For a station on a slow or lossy link,
    /// where that data would queue ahead of the command replies; the page then shows no
    /// camera. `--recordings` still receives everything.
    #[arg(long, value_enum, default_value = "on")]
    pub views: Views,

    #[command(flatten)]
    pub record: crate::record::RecordArgs,

    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// What happened, for the summary.
#[derive(Debug, Default, serde::Serialize)]
pub struct Summary {
    pub machine: String,
    pub logs_loaded: u64,
    pub grips_failed: u64,
    pub approvals_sent: u64,
    pub commands_rejected: u64,
    pub commands_unanswered: u64,
    /// Capture (edge clock) to arrival (station clock) of candidates, ms: the two clocks are the
    /// same on one machine; across machines the figure includes their offset.
    pub candidate_latency_ms: Latency,
    pub samples_refused: u64,
}

/// How long an approved grip may go without its end heard before the station asks again.
const IN_FLIGHT_RECHECK: Duration = Duration::from_secs(15);

/// How long the station keeps listening after its machine went offline.
const OFFLINE_GRACE: Duration = Duration::from_millis(500);

/// Median and 99th percentile.
#[derive(Debug, Default, serde::Serialize)]
pub struct Latency {
    pub samples: usize,
    pub median: f64,
    pub p99: f64,
}

impl Latency {
    fn of(mut v: Vec<f64>) -> Self {
        v.sort_by(f64::total_cmp);
        let pick = |q: f64| {
            if v.is_empty() {
                0.0
            } else {
                v[((v.len() - 1) as f64 * q).round() as usize]
            }
        };
        Self {
            samples: v.len(),
            median: pick(0.5),
            p99: pick(0.99),
        }
    }
}

/// Where the station is in taking control of its machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stage {
    /// Waiting to see the machine.
    Waiting,
    /// `RequestControl` or `SetMode` in flight.
    Asking,
    /// In control, in semi-auto.
    Driving,
}

/// Binds the web server's listener as `--http` says; `None` for `off`.
pub async fn bind_http(http: Option<HttpAddr>) -> anyhow::Result<Option<tokio::net::TcpListener>> {
    match http {
        Some(HttpAddr::Off) => Ok(None),
        Some(HttpAddr::At(addr)) => tokio::net::TcpListener::bind(addr)
            .await
            .map(Some)
            .with_context(|| {
                format!("cannot listen for HTTP on {addr} (--http ADDR to choose another, --http off for none)")
            }),
        None => match tokio::net::TcpListener::bind(DEFAULT_HTTP).await {
            Ok(listener) => Ok(Some(listener)),
            Err(e) => {
                // Several stations on one machine (tests, a fleet desk): only the first gets the
                // default port; the others say where they are.
                tracing::warn!("cannot listen for HTTP on {DEFAULT_HTTP} ({e}): using a free port of 127.0.0.1");
                tokio::net::TcpListener::bind("127.0.0.1:0")
                    .await
                    .map(Some)
                    .context("cannot listen for HTTP on 127.0.0.1:0 (--http off for none)")
            }
        },
    }
}

/// Serves the web page and API on `listener` until the task is aborted.
fn serve_http(
    listener: tokio::net::TcpListener,
    web: WebState,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let addr = listener
        .local_addr()
        .context("address of the HTTP listener")?;
    tracing::info!("web page at http://{addr}/ (API: docs/operator.md)");
    Ok(tokio::spawn(async move {
        if let Err(e) = axum::serve(listener, crate::web::app(web)).await {
            tracing::error!("the web server on {addr} stopped: {e}");
        }
    }))
}

/// Heartbeat publishers, one per machine this station controls, declared on first use.
struct Heartbeats {
    publishers: BTreeMap<String, zenoh::pubsub::Publisher<'static>>,
}

impl Heartbeats {
    async fn beat(
        &mut self,
        session: &zenoh::Session,
        commander: &Mutex<Commander>,
        machines: &[MachineKeys],
    ) -> anyhow::Result<()> {
        for machine in machines {
            let bytes = {
                let mut c = commander.lock().unwrap_or_else(PoisonError::into_inner);
                if c.token(machine).is_none() {
                    continue;
                }
                c.heartbeat(machine, unix_now_ns())?
            };
            let key = machine.key(Channel::OperatorHeartbeat);
            if !self.publishers.contains_key(&key) {
                let publisher = loggrip_net::declare_publisher(
                    session,
                    key.clone(),
                    Channel::OperatorHeartbeat,
                )
                .await?;
                self.publishers.insert(key.clone(), publisher);
            }
            if let Some(publisher) = self.publishers.get(&key)
                && let Err(e) = publisher.put(bytes).await
            {
                tracing::warn!("heartbeat to {key} not sent: {e}");
            }
        }
        Ok(())
    }
}

/// Runs the station until its end condition.
#[allow(clippy::too_many_lines)] // One select loop over every input reads best in one place.
pub async fn run(args: StationArgs) -> anyhow::Result<Summary> {
    let commander = Arc::new(Mutex::new(crate::keys::commander(
        &args.operator,
        args.signing_key.as_deref(),
        loggrip_net::new_epoch(),
    )?));
    let audit = match &args.audit {
        Some(path) => {
            let epoch = commander
                .lock()
                .unwrap_or_else(PoisonError::into_inner)
                .epoch();
            crate::audit::StationAudit::open(path, &args.operator, epoch)?
        }
        None => crate::audit::StationAudit::off(),
    };
    let http = bind_http(args.http).await?;
    let session = loggrip_net::open_session(&args.zenoh).await?;
    let recorder = crate::record::spawn(&session, &args.record).await?;
    let machine = MachineKeys::new(args.site.clone(), args.machine.clone());
    let sink = ZenohSink::new(
        session.clone(),
        commander.clone(),
        Duration::from_millis(args.command_timeout_ms.max(1)),
        args.command_attempts,
    )
    .with_audit(audit.clone());
    let web = WebState::new(Arc::new(sink.clone()), args.operator.to_string());
    let server = http.map(|l| serve_http(l, web.clone())).transpose()?;
    let data_keys = match args.views {
        Views::On => vec![format!("{}/**", keys::ROOT)],
        Views::Off => [
            Channel::Status,
            Channel::Detections,
            Channel::Candidates,
            Channel::Events,
        ]
        .into_iter()
        .map(|c| keys::fleet(None, c))
        .collect(),
    };
    let mut data = Vec::with_capacity(data_keys.len());
    for key in data_keys {
        data.push(
            session
                .declare_subscriber(key.clone())
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("subscribing to {key}"))?,
        );
    }
    let alive = session
        .liveliness()
        .declare_subscriber(keys::fleet(None, Channel::Alive))
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("subscribing to liveliness")?;
    let mut heartbeats = Heartbeats {
        publishers: BTreeMap::new(),
    };
    tracing::info!(
        "station {} for {}/{}, policy {:?}",
        args.operator,
        machine.site,
        machine.machine,
        args.policy
    );

    let (reply_tx, mut replies) =
        tokio::sync::mpsc::channel::<(Action, Result<Sent, CommandError>)>(16);
    let send = |action: Action| {
        let web = web.clone();
        let machine = machine.clone();
        let tx = reply_tx.clone();
        tokio::spawn(async move {
            let result = web.command(&machine, action, Origin::Station).await;
            let _ = tx.send((action, result)).await;
        });
    };

    let mut samples_refused = 0;
    let mut latencies_ms = Vec::new();
    let mut stage = Stage::Waiting;
    // The grip this station approved and waits the end of, and since when. Its end is the
    // edge's GripDone or GripFailed event; one lost with a link (a router restart) would stall
    // the station for good, so after IN_FLIGHT_RECHECK it approves again (the edge answers
    // `Busy` while the grip goes on: then it waits again).
    let mut in_flight: Option<(CandidateId, Instant)> = None;
    // Auto-approve resumes a machine that holds without this station having sent it `Hold`:
    // its watchdog, or control lapsing, held it during a link outage (the event that said so
    // may have been lost with the link; the status says Hold). Never after a Hold this station
    // or its page sent, never from an emergency stop (that is not Hold).
    let mut resume_in_flight = false;
    let mut seen_online = false;
    let mut heartbeat = tokio::time::interval(Duration::from_millis(args.heartbeat_ms.max(10)));
    let deadline = args
        .duration_s
        .map(|s| tokio::time::Instant::now() + Duration::from_secs_f64(s.max(0.0)));
    let sleep = async {
        match deadline {
            Some(d) => tokio::time::sleep_until(d).await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(sleep);
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    // When the machine goes offline, the station listens a little longer: the edge's last
    // events may arrive after its liveliness token is gone (they travel on other queues).
    let mut finish_at: Option<tokio::time::Instant> = None;
    loop {
        tokio::select! {
            _ = &mut ctrl_c => break,
            () = &mut sleep => break,
            () = async { tokio::time::sleep_until(finish_at.unwrap_or_else(tokio::time::Instant::now)).await }, if finish_at.is_some() => break,
            _ = heartbeat.tick() => {
                let machines: Vec<MachineKeys> = web.lock().fleet.machines().map(|(k, _)| k).collect();
                heartbeats.beat(&session, &commander, &machines).await?;
            }
            token = alive.recv_async() => {
                let Ok(token) = token else { break };
                let online = token.kind() == zenoh::sample::SampleKind::Put;
                let _ = web.liveliness(token.key_expr().as_str(), online);
                if keys::parse(token.key_expr().as_str()).is_some_and(|(m, _)| m == machine) {
                    if online {
                        seen_online = true;
                    } else if seen_online && args.duration_s.is_none() && finish_at.is_none() {
                        tracing::info!("the machine went offline: done after {OFFLINE_GRACE:?} for late messages");
                        finish_at = Some(tokio::time::Instant::now() + OFFLINE_GRACE);
                    }
                }
            }
            reply = replies.recv() => {
                let Some((action, result)) = reply else { break };
                if action == Action::Resume {
                    resume_in_flight = false;
                }
                match result {
                    Err(e) => {
                        tracing::warn!("{e}");
                        if matches!(action, Action::RequestControl | Action::SetMode { .. }) {
                            stage = Stage::Waiting;
                        }
                        if matches!(action, Action::Approve { .. }) {
                            in_flight = None;
                        }
                    }
                    Ok(sent) => {
                        match (&action, &sent.reply.outcome) {
                            (Action::RequestControl, Outcome::Accepted { .. }) => {
                                send(Action::SetMode { mode: OperatingMode::SemiAuto });
                            }
                            (Action::SetMode { .. }, Outcome::Accepted { .. }) => {
                                tracing::info!("in control of {}/{}, semi-auto", machine.site, machine.machine);
                                stage = Stage::Driving;
                            }
                            (Action::SetMode { .. }, Outcome::Rejected { reason: RejectReason::WrongMode { mode: Mode::Hold } })
                                if args.policy == Policy::AutoApprove && !web.hold_sent(&machine) =>
                            {
                                // Control came back while the machine still holds: resume it
                                // (it returns to the mode it held from).
                                tracing::info!("the machine is still held: resuming");
                                resume_in_flight = true;
                                send(Action::Resume);
                            }
                            (Action::Resume, Outcome::Accepted { .. }) => {
                                tracing::info!("resumed {}/{}", machine.site, machine.machine);
                                // A hold stops the crane: no grip is under way any more.
                                in_flight = None;
                                stage = Stage::Driving;
                            }
                            (action, Outcome::Rejected { reason }) => {
                                tracing::warn!("{} rejected: {reason}", action.name());
                                if let Action::Approve { candidate, .. } = action {
                                    in_flight = (*reason == RejectReason::Busy).then(|| (*candidate, Instant::now()));
                                }
                                if !web.holds_control(&machine) {
                                    stage = Stage::Waiting;
                                }
                            }
                            _ => {}
                        }
                    }
                }
            }
            sample = next_sample(&data) => {
                let Some(sample) = sample else { break };
                let key = sample.key_expr().as_str().to_owned();
                let now = Instant::now();
                match web.ingest(&key, &sample.payload().to_bytes(), now) {
                    Err(e) => {
                        tracing::debug!("refused: {e}");
                        samples_refused += 1;
                    }
                    Ok(applied) => {
                        if let (Applied::Event(event), Some((from, _))) = (&applied, keys::parse(&key)) {
                            audit.edge_event(&from, event);
                        }
                        if keys::parse(&key).is_none_or(|(m, _)| m != machine) {
                            continue;
                        }
                        match applied {
                            Applied::Status if stage == Stage::Waiting => {
                                stage = Stage::Asking;
                                send(Action::RequestControl);
                            }
                            Applied::Event(EdgeEvent::GripDone { candidate, logs_lifted }) => {
                                tracing::info!("grip {candidate} done: {logs_lifted} logs");
                                in_flight = None; // One grip at a time: whichever ended, none is under way.
                            }
                            Applied::Event(EdgeEvent::GripFailed { candidate, reason }) => {
                                tracing::warn!("grip {candidate} failed: {reason}");
                                in_flight = None; // One grip at a time: whichever ended, none is under way.
                            }
                            Applied::Event(EdgeEvent::ModeChanged { to, .. }) if to != Mode::SemiAuto && stage == Stage::Driving => {
                                tracing::warn!("the machine left semi-auto ({to:?})");
                            }
                            Applied::Status
                                if args.policy == Policy::AutoApprove
                                    && stage == Stage::Driving
                                    && !resume_in_flight
                                    && web.holds_control(&machine)
                                    && !web.hold_sent(&machine)
                                    && web.lock().fleet.machine(&machine).and_then(|m| m.status.as_ref()).is_some_and(|(s, _)| s.mode == Mode::Hold) =>
                            {
                                // The machine is heard again, and holds by its own doing.
                                tracing::info!("the machine holds (its watchdog, or control lapsed); resuming");
                                resume_in_flight = true;
                                send(Action::Resume);
                            }
                            Applied::Candidates => {
                                // (age ms, edge session, the proposal if graspable)
                                let seen = {
                                    let shared = web.lock();
                                    shared.fleet.machine(&machine).and_then(|state| state.candidates.as_ref()).map(|(env, _)| {
                                        let age_ms = (unix_now_ns() - env.body.capture_time_ns) as f64 / 1e6;
                                        let graspable = env.body.proposed
                                            .and_then(|id| env.body.candidates.iter().find(|c| c.id == id))
                                            .filter(|c| c.grasp.verdict == GraspClass::Graspable)
                                            .map(|c| c.id);
                                        (age_ms, env.header.epoch, graspable)
                                    })
                                };
                                let Some((age_ms, edge_epoch, graspable)) = seen else { continue };
                                latencies_ms.push(age_ms);
                                if args.policy == Policy::AutoApprove
                                    && stage == Stage::Driving
                                    && in_flight.is_none_or(|(_, since)| since.elapsed() >= IN_FLIGHT_RECHECK)
                                    && let Some(candidate) = graspable
                                {
                                    in_flight = Some((candidate, Instant::now()));
                                    send(Action::Approve { candidate, edge_epoch });
                                }
                            }
                            _ => {}
                        }
                    }
                }
            }
        }
    }
    let summary = {
        let shared = web.lock();
        let metrics = shared.metrics(&machine);
        Summary {
            machine: format!("{}/{}", machine.site, machine.machine),
            logs_loaded: metrics.map_or(0, |m| m.logs_loaded),
            grips_failed: metrics.map_or(0, |m| m.grips_failed),
            approvals_sent: metrics.map_or(0, MachineMetrics::approvals_sent),
            commands_rejected: metrics.map_or(0, MachineMetrics::commands_rejected_total),
            commands_unanswered: metrics.map_or(0, |m| m.commands_unanswered),
            candidate_latency_ms: Latency::of(latencies_ms),
            samples_refused,
        }
    };
    if let Some(server) = server {
        server.abort();
    }
    // Give back control of every machine this station holds (its own, and any the page took).
    let held: Vec<MachineKeys> = {
        let c = commander.lock().unwrap_or_else(PoisonError::into_inner);
        web.lock()
            .fleet
            .machines()
            .map(|(k, _)| k)
            .filter(|k| c.token(k).is_some())
            .collect()
    };
    let release = sink.with_timing(Duration::from_millis(300), 1);
    for m in held {
        if let Err(e) = release.send(&m, Action::ReleaseControl).await {
            tracing::warn!("release of control: {e}");
        }
    }
    audit.close();
    if let Some(recorder) = recorder {
        for file in recorder.finish().await {
            tracing::info!("recording written: {}", file.display());
        }
    }
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("closing the zenoh session")?;
    Ok(summary)
}

/// The summary as people read it.
pub fn describe(s: &Summary) -> String {
    format!(
        "{}: {} logs loaded, {} grips failed, {} approvals sent, {} commands rejected, {} unanswered, \
         {} samples refused; candidate latency median {:.1} ms, p99 {:.1} ms over {} frames",
        s.machine,
        s.logs_loaded,
        s.grips_failed,
        s.approvals_sent,
        s.commands_rejected,
        s.commands_unanswered,
        s.samples_refused,
        s.candidate_latency_ms.median,
        s.candidate_latency_ms.p99,
        s.candidate_latency_ms.samples
    )
}
