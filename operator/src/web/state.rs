//! The station's shared state: the fleet, the counters, the command log, and the command path.
//!
//! One [`WebState`] (cheap to clone: an `Arc`) is shared by the station's receive loop, which
//! feeds it every sample, and the HTTP handlers, which read it and send commands through it.
//! The data sits behind one `std::sync::Mutex`, held only for short, non-async sections; a
//! `tokio::sync::watch` version number tells the live-update streams that something changed.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Instant;

use loggrip_common::protocol::keys::{self, Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::{Action, Outcome};
use loggrip_common::protocol::unix_now_ns;

use super::metrics::MachineMetrics;
use crate::commander::{CommandError, CommandSink, Sent};
use crate::fleet::{Applied, Fleet, Refused};

/// How many recent commands the log keeps (all machines together).
pub const COMMANDS_KEPT: usize = 512;

/// Who sent a command.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Origin {
    /// The station itself: taking control, its policy's approvals, releasing at exit.
    Station,
    /// A client of the HTTP API (the web page).
    Http,
}

/// What became of a command.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum CommandResult {
    Accepted {
        mode: String,
    },
    Rejected {
        reason: &'static str,
        detail: String,
    },
    NoReply {
        detail: String,
    },
    Failed {
        detail: String,
    },
}

/// One line of the command log.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct CommandRecord {
    /// Station wall clock when the result came (Unix ms).
    pub at_unix_ms: i64,
    /// `site/machine`.
    pub machine: String,
    pub origin: Origin,
    /// The action's name (`Approve`, ...).
    pub action: &'static str,
    /// The action with its argument, as people read it (`Approve candidate 12`).
    pub text: String,
    /// The command's sequence number, when it was sent.
    pub seq: Option<u64>,
    #[serde(flatten)]
    pub result: CommandResult,
}

/// Everything behind the lock.
#[derive(Debug)]
pub struct Shared {
    pub fleet: Fleet,
    pub metrics: BTreeMap<(String, String), MachineMetrics>,
    /// Most recent last; at most [`COMMANDS_KEPT`].
    pub commands: VecDeque<CommandRecord>,
    /// Machines this station (its loop or a page) sent `Hold` to, with no `Resume` or
    /// `ResetEStop` sent since: a hold an operator asked for, which nothing here undoes on its own.
    pub holds_sent: std::collections::BTreeSet<String>,
}

impl Shared {
    /// The counters of `machine`, created on first use.
    pub fn metrics_mut(&mut self, machine: &MachineKeys, now: Instant) -> &mut MachineMetrics {
        self.metrics
            .entry((machine.site.to_string(), machine.machine.to_string()))
            .or_insert_with(|| MachineMetrics::new(now))
    }

    pub fn metrics(&self, machine: &MachineKeys) -> Option<&MachineMetrics> {
        self.metrics
            .get(&(machine.site.to_string(), machine.machine.to_string()))
    }
}

struct Inner {
    shared: Mutex<Shared>,
    version: tokio::sync::watch::Sender<u64>,
    sink: Arc<dyn CommandSink>,
    operator: String,
    started: Instant,
}

/// The station's state, shared by its receive loop and the HTTP app.
#[derive(Clone)]
pub struct WebState {
    inner: Arc<Inner>,
}

/// `site/machine`.
pub fn machine_id(machine: &MachineKeys) -> String {
    format!("{}/{}", machine.site, machine.machine)
}

/// The action with its argument, for the command log.
pub fn describe_action(action: &Action) -> String {
    match action {
        Action::SetMode { mode } => format!("SetMode {mode:?}"),
        Action::Approve { candidate, .. } => format!("Approve candidate {candidate}"),
        Action::Reject { candidate } => format!("Reject candidate {candidate}"),
        Action::Select { track } => format!("Select log {track}"),
        other => other.name().to_owned(),
    }
}

impl WebState {
    /// `operator` is this station's operator id, shown on the page.
    pub fn new(sink: Arc<dyn CommandSink>, operator: impl Into<String>) -> Self {
        let (version, _) = tokio::sync::watch::channel(0);
        Self {
            inner: Arc::new(Inner {
                shared: Mutex::new(Shared {
                    fleet: Fleet::new(),
                    metrics: BTreeMap::new(),
                    commands: VecDeque::new(),
                    holds_sent: std::collections::BTreeSet::new(),
                }),
                version,
                sink,
                operator: operator.into(),
                started: Instant::now(),
            }),
        }
    }

    pub fn operator(&self) -> &str {
        &self.inner.operator
    }

    pub fn started(&self) -> Instant {
        self.inner.started
    }

    /// The shared data. Hold the guard briefly and never across an `.await`.
    pub fn lock(&self) -> MutexGuard<'_, Shared> {
        // Every update below leaves the data consistent, so a panic elsewhere does not spoil it.
        self.inner
            .shared
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
    }

    /// Tells the live-update streams that something changed.
    pub fn touch(&self) {
        self.inner.version.send_modify(|v| *v = v.wrapping_add(1));
    }

    /// A receiver that wakes on every [`Self::touch`].
    pub fn subscribe(&self) -> tokio::sync::watch::Receiver<u64> {
        self.inner.version.subscribe()
    }

    pub fn holds_control(&self, machine: &MachineKeys) -> bool {
        self.inner.sink.holds_control(machine)
    }

    /// Applies one sample to the fleet state and counts it.
    pub fn ingest(&self, key: &str, payload: &[u8], now: Instant) -> Result<Applied, Refused> {
        let result = {
            let mut shared = self.lock();
            let result = shared.fleet.apply(key, payload, now);
            if let Some((machine, channel)) = keys::parse(key) {
                if !counted(channel) {
                    return result;
                }
                // (capture time, number of candidates, whether one is proposed)
                let candidates = match (&result, shared.fleet.machine(&machine)) {
                    (Ok(Applied::Candidates), Some(state)) => {
                        state.candidates.as_ref().map(|(env, _)| {
                            let b = &env.body;
                            (b.capture_time_ns, b.candidates.len(), b.proposed.is_some())
                        })
                    }
                    _ => None,
                };
                let metrics = shared.metrics_mut(&machine, now);
                metrics.on_sample(channel.suffix(), payload.len(), now);
                match &result {
                    Ok(Applied::Event(event)) => metrics.on_event(event),
                    Ok(Applied::Candidates) => {
                        if let Some((capture_ns, count, proposed)) = candidates {
                            let age_s = (unix_now_ns() - capture_ns) as f64 / 1e9;
                            metrics.candidate_latency_s.observe(age_s);
                            metrics.candidates_current = count as u64;
                            metrics.proposals += u64::from(proposed);
                        }
                    }
                    _ => {}
                }
            }
            result
        };
        if result.is_ok() {
            self.touch();
        }
        result
    }

    /// Whether this station sent `machine` a `Hold` it has not resumed from since.
    pub fn hold_sent(&self, machine: &MachineKeys) -> bool {
        self.lock().holds_sent.contains(&machine_id(machine))
    }

    /// Applies one liveliness change.
    pub fn liveliness(&self, key: &str, online: bool) -> Result<Applied, Refused> {
        let result = self.lock().fleet.apply_liveliness(key, online);
        self.touch();
        result
    }

    /// Sends `action` to `machine` through the command path, counts it, logs its result.
    pub async fn command(
        &self,
        machine: &MachineKeys,
        action: Action,
        origin: Origin,
    ) -> Result<Sent, CommandError> {
        {
            let mut shared = self.lock();
            *shared
                .metrics_mut(machine, Instant::now())
                .commands_sent
                .entry(action.name())
                .or_default() += 1;
            // Before it leaves: a Hold without a reply may still have been carried out.
            match action {
                Action::Hold => {
                    shared.holds_sent.insert(machine_id(machine));
                }
                Action::Resume | Action::ResetEStop => {
                    shared.holds_sent.remove(&machine_id(machine));
                }
                _ => {}
            }
        }
        let result = self.inner.sink.send(machine, action).await;
        let record = {
            let mut shared = self.lock();
            let metrics = shared.metrics_mut(machine, Instant::now());
            let (seq, outcome) = match &result {
                Ok(sent) => (
                    Some(sent.seq),
                    match &sent.reply.outcome {
                        Outcome::Accepted { mode, .. } => {
                            metrics.commands_accepted += 1;
                            CommandResult::Accepted {
                                mode: format!("{mode:?}"),
                            }
                        }
                        Outcome::Rejected { reason } => {
                            let name = reason.name();
                            *metrics.commands_rejected.entry(name).or_default() += 1;
                            CommandResult::Rejected {
                                reason: name,
                                detail: reason.to_string(),
                            }
                        }
                    },
                ),
                Err(e) => {
                    metrics.commands_unanswered += 1;
                    let detail = e.to_string();
                    let outcome = if matches!(e, CommandError::NoReply { .. }) {
                        CommandResult::NoReply { detail }
                    } else {
                        CommandResult::Failed { detail }
                    };
                    (None, outcome)
                }
            };
            let record = CommandRecord {
                at_unix_ms: unix_now_ns() / 1_000_000,
                machine: machine_id(machine),
                origin,
                action: action.name(),
                text: describe_action(&action),
                seq,
                result: outcome,
            };
            if shared.commands.len() == COMMANDS_KEPT {
                shared.commands.pop_front();
            }
            shared.commands.push_back(record.clone());
            record
        };
        tracing::info!(
            "{} {} ({:?}): {:?}",
            record.machine,
            record.text,
            origin,
            record.result
        );
        self.touch();
        result
    }
}

/// Whether the counters count samples of `channel`: everything the edge publishes, not the
/// operators' own heartbeats (this station hears its own) nor commands.
pub fn counted(channel: Channel) -> bool {
    !matches!(channel, Channel::Command | Channel::OperatorHeartbeat)
}
