//! `loggrip-operator run`: a teleoperation station. It keeps the fleet state, takes control of
//! one machine, keeps the edge's watchdog fed with heartbeats, and approves grips as its policy
//! says; at the end it prints a summary.
//!
//! Policies: `manual` observes and holds control but approves nothing on its own (the web page
//! for a person comes with issue 6); `auto-approve` approves each proposed candidate that the
//! edge judges graspable, one grip at a time.
//!
//! Commands run as their own tasks so that heartbeats never wait behind a command's reply.

use std::time::{Duration, Instant};

use anyhow::Context as _;
use loggrip_common::cli::ZenohArgs;
use loggrip_common::protocol::edge_to_operator::{EdgeEvent, GraspClass, Mode};
use loggrip_common::protocol::keys::{self, Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::{Action, CommandReply, OperatingMode, Outcome};
use loggrip_common::protocol::{CandidateId, MachineId, OperatorId, SiteId, unix_now_ns};

use crate::commander::{self, CommandError, Commander, Prepared};
use crate::fleet::{Applied, Fleet};

/// What the station approves by itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Policy {
    /// Approve nothing without a person.
    Manual,
    /// Approve every proposed candidate the edge judges graspable, one grip at a time.
    AutoApprove,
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

    /// Heartbeat period (ms); the edge holds when it hears none for its watchdog period.
    #[arg(long, default_value_t = 100, value_name = "MS")]
    pub heartbeat_ms: u64,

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

/// Runs the station until its end condition.
#[allow(clippy::too_many_lines)] // One select loop over every input reads best in one place.
pub async fn run(args: StationArgs) -> anyhow::Result<Summary> {
    let session = loggrip_net::open_session(&args.zenoh).await?;
    let machine = MachineKeys::new(args.site.clone(), args.machine.clone());
    let mut commander = Commander::new(args.operator.clone(), loggrip_net::new_epoch());
    let mut fleet = Fleet::new();
    let data_key = format!("{}/**", keys::ROOT);
    let data = session
        .declare_subscriber(data_key.clone())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("subscribing to {data_key}"))?;
    let alive = session
        .liveliness()
        .declare_subscriber(keys::fleet(None, Channel::Alive))
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("subscribing to liveliness")?;
    let heartbeat_pub = loggrip_net::declare_publisher(
        &session,
        machine.key(Channel::OperatorHeartbeat),
        Channel::OperatorHeartbeat,
    )
    .await?;
    tracing::info!(
        "station {} for {}/{}, policy {:?}",
        args.operator,
        machine.site,
        machine.machine,
        args.policy
    );

    let (reply_tx, mut replies) =
        tokio::sync::mpsc::channel::<(Prepared, Result<CommandReply, CommandError>)>(16);
    let operator_epoch = commander.epoch();
    let send = |prepared: Prepared| {
        let session = session.clone();
        let tx = reply_tx.clone();
        let epoch = operator_epoch;
        tokio::spawn(async move {
            let result =
                commander::send(&session, epoch, &prepared, Duration::from_millis(500), 4).await;
            let _ = tx.send((prepared, result)).await;
        });
    };

    let mut summary = Summary {
        machine: format!("{}/{}", machine.site, machine.machine),
        ..Summary::default()
    };
    let mut latencies_ms = Vec::new();
    let mut stage = Stage::Waiting;
    let mut in_flight: Option<CandidateId> = None;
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
                if commander.token(&machine).is_some() {
                    let bytes = commander.heartbeat(&machine, unix_now_ns())?;
                    if let Err(e) = heartbeat_pub.put(bytes).await {
                        tracing::warn!("heartbeat not sent: {e}");
                    }
                }
            }
            token = alive.recv_async() => {
                let Ok(token) = token else { break };
                let online = token.kind() == zenoh::sample::SampleKind::Put;
                let _ = fleet.apply_liveliness(token.key_expr().as_str(), online);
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
                let Some((prepared, result)) = reply else { break };
                match result {
                    Err(e) => {
                        tracing::warn!("{e}");
                        summary.commands_unanswered += 1;
                        if matches!(prepared.action, Action::RequestControl | Action::SetMode { .. }) {
                            stage = Stage::Waiting;
                        }
                        if matches!(prepared.action, Action::Approve { .. }) {
                            in_flight = None;
                        }
                    }
                    Ok(reply) => {
                        commander.on_reply(&prepared, &reply);
                        match (&prepared.action, &reply.outcome) {
                            (Action::RequestControl, Outcome::Accepted { .. }) => {
                                let p = commander.prepare(&machine, Action::SetMode { mode: OperatingMode::SemiAuto }, unix_now_ns())?;
                                send(p);
                            }
                            (Action::SetMode { .. }, Outcome::Accepted { .. }) => {
                                tracing::info!("in control of {}, semi-auto", summary.machine);
                                stage = Stage::Driving;
                            }
                            (action, Outcome::Rejected { reason }) => {
                                tracing::warn!("{} rejected: {reason}", action.name());
                                summary.commands_rejected += 1;
                                if matches!(action, Action::Approve { .. }) {
                                    in_flight = None;
                                }
                                if commander.token(&machine).is_none() {
                                    stage = Stage::Waiting;
                                }
                            }
                            _ => {}
                        }
                    }
                }
            }
            sample = data.recv_async() => {
                let Ok(sample) = sample else { break };
                let key = sample.key_expr().as_str().to_owned();
                let now = Instant::now();
                match fleet.apply(&key, &sample.payload().to_bytes(), now) {
                    Err(e) => {
                        tracing::debug!("refused: {e}");
                        summary.samples_refused += 1;
                    }
                    Ok(applied) => {
                        if keys::parse(&key).is_none_or(|(m, _)| m != machine) {
                            continue;
                        }
                        match applied {
                            Applied::Status if stage == Stage::Waiting => {
                                stage = Stage::Asking;
                                let p = commander.prepare(&machine, Action::RequestControl, unix_now_ns())?;
                                send(p);
                            }
                            Applied::Event(EdgeEvent::GripDone { candidate, logs_lifted }) => {
                                summary.logs_loaded += u64::from(logs_lifted);
                                tracing::info!("grip {candidate} done: {logs_lifted} logs");
                                if in_flight == Some(candidate) { in_flight = None; }
                            }
                            Applied::Event(EdgeEvent::GripFailed { candidate, reason }) => {
                                summary.grips_failed += 1;
                                tracing::warn!("grip {candidate} failed: {reason}");
                                if in_flight == Some(candidate) { in_flight = None; }
                            }
                            Applied::Event(EdgeEvent::ModeChanged { to, .. }) if to != Mode::SemiAuto && stage == Stage::Driving => {
                                tracing::warn!("the machine left semi-auto ({to:?})");
                            }
                            Applied::Candidates => {
                                let Some(state) = fleet.machine(&machine) else { continue };
                                let Some((env, _)) = &state.candidates else { continue };
                                let age_ms = (unix_now_ns() - env.body.capture_time_ns) as f64 / 1e6;
                                latencies_ms.push(age_ms);
                                let edge_epoch = env.header.epoch;
                                let proposal = env.body.proposed.and_then(|id| env.body.candidates.iter().find(|c| c.id == id));
                                if args.policy == Policy::AutoApprove
                                    && stage == Stage::Driving
                                    && in_flight.is_none()
                                    && let Some(c) = proposal
                                    && c.grasp.verdict == GraspClass::Graspable
                                {
                                    in_flight = Some(c.id);
                                    summary.approvals_sent += 1;
                                    let p = commander.prepare(&machine, Action::Approve { candidate: c.id, edge_epoch }, unix_now_ns())?;
                                    send(p);
                                }
                            }
                            _ => {}
                        }
                    }
                }
            }
        }
    }
    summary.candidate_latency_ms = Latency::of(latencies_ms);
    if commander.token(&machine).is_some() {
        let p = commander.prepare(&machine, Action::ReleaseControl, unix_now_ns())?;
        if let Err(e) = commander::send(
            &session,
            commander.epoch(),
            &p,
            Duration::from_millis(300),
            1,
        )
        .await
        {
            tracing::warn!("release of control: {e}");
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
