//! Per-machine counters of what the station received and sent, and their Prometheus text
//! rendering (`GET /metrics`; the names are listed in docs/operator.md).
//!
//! Counters only grow; gauges are the latest value. Every family has its `# HELP` and `# TYPE`
//! lines, every sample carries `site` and `machine` labels.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::{Duration, Instant};

use loggrip_common::protocol::edge_to_operator::{EdgeEvent, Mode};

/// Upper bounds (seconds) of the candidate latency histogram's buckets; `+Inf` is implied.
pub const LATENCY_BUCKETS_S: [f64; 11] = [
    0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0,
];

/// Bandwidth is measured over windows of at least this length.
pub const BANDWIDTH_WINDOW: Duration = Duration::from_secs(2);

/// A cumulative histogram with fixed buckets.
#[derive(Clone, Debug, Default)]
pub struct Histogram {
    /// Count of observations at or below each of [`LATENCY_BUCKETS_S`].
    buckets: [u64; LATENCY_BUCKETS_S.len()],
    count: u64,
    sum: f64,
}

impl Histogram {
    pub fn observe(&mut self, value: f64) {
        if !value.is_finite() {
            return;
        }
        for (bound, n) in LATENCY_BUCKETS_S.iter().zip(&mut self.buckets) {
            if value <= *bound {
                *n += 1;
            }
        }
        self.count += 1;
        self.sum += value;
    }

    pub fn count(&self) -> u64 {
        self.count
    }
}

/// Received bytes in the current window, and the rate of the last complete one.
#[derive(Clone, Debug)]
struct Bandwidth {
    window_start: Instant,
    window_bytes: u64,
    last_bits_per_s: f64,
}

/// What the station counts for one machine.
#[derive(Clone, Debug)]
pub struct MachineMetrics {
    /// Messages and bytes received, by key suffix (`detections`, `camera/jpeg`, ...).
    pub received: BTreeMap<&'static str, (u64, u64)>,
    /// Capture (edge clock) to arrival (station clock) of candidate messages.
    pub candidate_latency_s: Histogram,
    /// Candidates in the latest candidate message.
    pub candidates_current: u64,
    /// Candidate messages that named a proposal.
    pub proposals: u64,
    /// Commands sent by this station, by action name.
    pub commands_sent: BTreeMap<&'static str, u64>,
    /// Replies to this station's commands: accepted ones.
    pub commands_accepted: u64,
    /// Replies to this station's commands: rejected ones, by reason.
    pub commands_rejected: BTreeMap<&'static str, u64>,
    /// This station's commands that got no usable reply.
    pub commands_unanswered: u64,
    /// `CommandRejected` events of the edge (every operator's commands), by reason.
    pub edge_rejections: BTreeMap<&'static str, u64>,
    /// `CommandAccepted` events of the edge (every operator's commands).
    pub edge_accepted: u64,
    pub grips_started: u64,
    pub grips_done: u64,
    pub grips_failed: u64,
    /// Logs lifted by finished grips.
    pub logs_loaded: u64,
    bandwidth: Bandwidth,
}

impl MachineMetrics {
    pub fn new(now: Instant) -> Self {
        Self {
            received: BTreeMap::new(),
            candidate_latency_s: Histogram::default(),
            candidates_current: 0,
            proposals: 0,
            commands_sent: BTreeMap::new(),
            commands_accepted: 0,
            commands_rejected: BTreeMap::new(),
            commands_unanswered: 0,
            edge_rejections: BTreeMap::new(),
            edge_accepted: 0,
            grips_started: 0,
            grips_done: 0,
            grips_failed: 0,
            logs_loaded: 0,
            bandwidth: Bandwidth {
                window_start: now,
                window_bytes: 0,
                last_bits_per_s: 0.0,
            },
        }
    }

    /// Counts one received sample of `bytes` on the key suffix `channel`.
    pub fn on_sample(&mut self, channel: &'static str, bytes: usize, now: Instant) {
        let entry = self.received.entry(channel).or_default();
        entry.0 += 1;
        entry.1 += bytes as u64;
        self.roll_bandwidth(now);
        self.bandwidth.window_bytes += bytes as u64;
    }

    fn roll_bandwidth(&mut self, now: Instant) {
        let b = &mut self.bandwidth;
        let elapsed = now.saturating_duration_since(b.window_start);
        if elapsed >= BANDWIDTH_WINDOW {
            b.last_bits_per_s = b.window_bytes as f64 * 8.0 / elapsed.as_secs_f64();
            b.window_start = now;
            b.window_bytes = 0;
        }
    }

    /// Received bits per second over the last complete window; 0 once nothing arrived for two
    /// windows.
    pub fn bandwidth_bits_per_s(&self, now: Instant) -> f64 {
        let b = &self.bandwidth;
        let elapsed = now.saturating_duration_since(b.window_start);
        if elapsed >= 2 * BANDWIDTH_WINDOW {
            b.window_bytes as f64 * 8.0 / elapsed.as_secs_f64()
        } else {
            b.last_bits_per_s
        }
    }

    /// Counts what an edge event says.
    pub fn on_event(&mut self, event: &EdgeEvent) {
        match event {
            EdgeEvent::GripStarted { .. } => self.grips_started += 1,
            EdgeEvent::GripDone { logs_lifted, .. } => {
                self.grips_done += 1;
                self.logs_loaded += u64::from(*logs_lifted);
            }
            EdgeEvent::GripFailed { .. } => self.grips_failed += 1,
            EdgeEvent::CommandRejected { reason, .. } => {
                *self.edge_rejections.entry(reason.name()).or_default() += 1;
            }
            EdgeEvent::CommandAccepted { .. } => self.edge_accepted += 1,
            EdgeEvent::LogLoaded { .. }
            | EdgeEvent::ModeChanged { .. }
            | EdgeEvent::ControlChanged { .. }
            | EdgeEvent::ChoicesChanged { .. } => {}
        }
    }

    pub fn approvals_sent(&self) -> u64 {
        self.commands_sent.get("Approve").copied().unwrap_or(0)
    }

    pub fn commands_rejected_total(&self) -> u64 {
        self.commands_rejected.values().sum()
    }
}

/// One machine as `/metrics` sees it: its labels, what the fleet state says, its counters.
pub struct MachineSample<'a> {
    pub site: &'a str,
    pub machine: &'a str,
    pub online: bool,
    pub mode: Option<Mode>,
    /// The edge's own frame rate from its last status.
    pub frame_rate_hz: Option<f32>,
    pub restarts: u64,
    pub metrics: &'a MachineMetrics,
}

/// Station-wide figures.
pub struct StationSample {
    pub uptime_s: f64,
    pub refused: [(&'static str, u64); 4],
}

/// Escapes a label value as the text format asks (backslash, double quote, newline).
fn escape(value: &str) -> String {
    let mut out = String::with_capacity(value.len());
    for c in value.chars() {
        match c {
            '\\' => out.push_str("\\\\"),
            '"' => out.push_str("\\\""),
            '\n' => out.push_str("\\n"),
            c => out.push(c),
        }
    }
    out
}

/// Writes one metric family: HELP, TYPE, then one line per (labels, value).
fn family(
    out: &mut String,
    name: &str,
    kind: &str,
    help: &str,
    samples: impl IntoIterator<Item = (String, f64)>,
) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
    for (labels, value) in samples {
        if labels.is_empty() {
            let _ = writeln!(out, "{name} {value}");
        } else {
            let _ = writeln!(out, "{name}{{{labels}}} {value}");
        }
    }
}

fn labels(m: &MachineSample<'_>, extra: &[(&str, &str)]) -> String {
    let mut s = format!(
        "site=\"{}\",machine=\"{}\"",
        escape(m.site),
        escape(m.machine)
    );
    for (k, v) in extra {
        let _ = write!(s, ",{k}=\"{}\"", escape(v));
    }
    s
}

/// The whole `/metrics` page in Prometheus text format 0.0.4.
#[allow(clippy::too_many_lines)] // One list of families, in the order docs/operator.md gives.
pub fn render(station: &StationSample, machines: &[MachineSample<'_>], now: Instant) -> String {
    let mut out = String::new();
    family(
        &mut out,
        "loggrip_station_uptime_seconds",
        "gauge",
        "Seconds since the station started.",
        [(String::new(), station.uptime_s)],
    );
    family(
        &mut out,
        "loggrip_samples_refused_total",
        "counter",
        "Samples the station refused, by reason (foreign key, undecodable, misrouted, stale).",
        station
            .refused
            .iter()
            .map(|(r, n)| (format!("reason=\"{r}\""), *n as f64)),
    );
    let per = |f: &dyn Fn(&MachineSample<'_>) -> f64| -> Vec<(String, f64)> {
        machines.iter().map(|m| (labels(m, &[]), f(m))).collect()
    };
    family(
        &mut out,
        "loggrip_machine_online",
        "gauge",
        "1 while the machine's liveliness token is present.",
        per(&|m| f64::from(u8::from(m.online))),
    );
    let modes = [
        (Mode::Manual, "Manual"),
        (Mode::SemiAuto, "SemiAuto"),
        (Mode::Hold, "Hold"),
        (Mode::EStop, "EStop"),
    ];
    family(
        &mut out,
        "loggrip_machine_mode",
        "gauge",
        "1 for the machine's mode in its last status, 0 for the others.",
        machines.iter().filter(|m| m.mode.is_some()).flat_map(|m| {
            modes.iter().map(move |(mode, name)| {
                (
                    labels(m, &[("mode", name)]),
                    f64::from(u8::from(m.mode == Some(*mode))),
                )
            })
        }),
    );
    family(
        &mut out,
        "loggrip_machine_restarts_total",
        "counter",
        "Edge session changes seen (restarts of the edge).",
        per(&|m| m.restarts as f64),
    );
    family(
        &mut out,
        "loggrip_frame_rate_hz",
        "gauge",
        "Frames per second the edge processed, from its last status.",
        machines
            .iter()
            .filter_map(|m| Some((labels(m, &[]), f64::from(m.frame_rate_hz?)))),
    );
    family(
        &mut out,
        "loggrip_received_messages_total",
        "counter",
        "Messages received, by key suffix.",
        machines.iter().flat_map(|m| {
            m.metrics
                .received
                .iter()
                .map(move |(k, (n, _))| (labels(m, &[("key", k)]), *n as f64))
        }),
    );
    family(
        &mut out,
        "loggrip_received_bytes_total",
        "counter",
        "Payload bytes received, by key suffix.",
        machines.iter().flat_map(|m| {
            m.metrics
                .received
                .iter()
                .map(move |(k, (_, b))| (labels(m, &[("key", k)]), *b as f64))
        }),
    );
    family(
        &mut out,
        "loggrip_bandwidth_bits_per_second",
        "gauge",
        "Payload bits per second received from the machine, over the last 2 s window.",
        per(&|m| m.metrics.bandwidth_bits_per_s(now)),
    );
    let _ = writeln!(
        out,
        "# HELP loggrip_candidate_latency_seconds Capture (edge clock) to arrival (station clock) of candidate messages."
    );
    let _ = writeln!(out, "# TYPE loggrip_candidate_latency_seconds histogram");
    for m in machines {
        let h = &m.metrics.candidate_latency_s;
        for (bound, n) in LATENCY_BUCKETS_S.iter().zip(&h.buckets) {
            let le = bound.to_string();
            let _ = writeln!(
                out,
                "loggrip_candidate_latency_seconds_bucket{{{}}} {n}",
                labels(m, &[("le", &le)])
            );
        }
        let _ = writeln!(
            out,
            "loggrip_candidate_latency_seconds_bucket{{{}}} {}",
            labels(m, &[("le", "+Inf")]),
            h.count
        );
        let _ = writeln!(
            out,
            "loggrip_candidate_latency_seconds_sum{{{}}} {}",
            labels(m, &[]),
            h.sum
        );
        let _ = writeln!(
            out,
            "loggrip_candidate_latency_seconds_count{{{}}} {}",
            labels(m, &[]),
            h.count
        );
    }
    family(
        &mut out,
        "loggrip_candidates",
        "gauge",
        "Grip candidates in the machine's latest candidate message.",
        per(&|m| m.metrics.candidates_current as f64),
    );
    family(
        &mut out,
        "loggrip_proposals_total",
        "counter",
        "Candidate messages in which the edge proposed a candidate.",
        per(&|m| m.metrics.proposals as f64),
    );
    family(
        &mut out,
        "loggrip_approvals_sent_total",
        "counter",
        "Approve commands this station sent (its policy and the web page).",
        per(&|m| m.metrics.approvals_sent() as f64),
    );
    family(
        &mut out,
        "loggrip_commands_sent_total",
        "counter",
        "Commands this station sent, by action.",
        machines.iter().flat_map(|m| {
            m.metrics
                .commands_sent
                .iter()
                .map(move |(a, n)| (labels(m, &[("action", a)]), *n as f64))
        }),
    );
    family(
        &mut out,
        "loggrip_commands_accepted_total",
        "counter",
        "This station's commands the edge accepted.",
        per(&|m| m.metrics.commands_accepted as f64),
    );
    family(
        &mut out,
        "loggrip_commands_rejected_total",
        "counter",
        "This station's commands the edge rejected, by reason.",
        machines.iter().flat_map(|m| {
            m.metrics
                .commands_rejected
                .iter()
                .map(move |(r, n)| (labels(m, &[("reason", r)]), *n as f64))
        }),
    );
    family(
        &mut out,
        "loggrip_commands_unanswered_total",
        "counter",
        "This station's commands that got no usable reply.",
        per(&|m| m.metrics.commands_unanswered as f64),
    );
    family(
        &mut out,
        "loggrip_edge_rejections_total",
        "counter",
        "CommandRejected events of the edge (any operator's commands), by reason.",
        machines.iter().flat_map(|m| {
            m.metrics
                .edge_rejections
                .iter()
                .map(move |(r, n)| (labels(m, &[("reason", r)]), *n as f64))
        }),
    );
    family(
        &mut out,
        "loggrip_edge_commands_accepted_total",
        "counter",
        "CommandAccepted events of the edge (any operator's commands).",
        per(&|m| m.metrics.edge_accepted as f64),
    );
    family(
        &mut out,
        "loggrip_grips_started_total",
        "counter",
        "GripStarted events.",
        per(&|m| m.metrics.grips_started as f64),
    );
    family(
        &mut out,
        "loggrip_grips_failed_total",
        "counter",
        "GripFailed events.",
        per(&|m| m.metrics.grips_failed as f64),
    );
    family(
        &mut out,
        "loggrip_logs_loaded_total",
        "counter",
        "Logs lifted by finished grips (GripDone events).",
        per(&|m| m.metrics.logs_loaded as f64),
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let mut h = Histogram::default();
        for v in [0.0005, 0.003, 0.003, 0.5, 9.0, f64::NAN] {
            h.observe(v);
        }
        assert_eq!(h.count(), 5, "NaN is not an observation");
        assert_eq!(h.buckets[0], 1); // <= 1 ms
        assert_eq!(h.buckets[2], 3); // <= 5 ms
        assert_eq!(h.buckets[8], 4); // <= 500 ms
        assert_eq!(h.buckets[10], 4, "9 s is only in +Inf");
    }

    #[test]
    fn bandwidth_is_measured_over_whole_windows() {
        let t0 = Instant::now();
        let mut m = MachineMetrics::new(t0);
        m.on_sample("detections", 1000, t0);
        m.on_sample("detections", 1000, t0 + Duration::from_millis(500));
        assert!(
            m.bandwidth_bits_per_s(t0 + Duration::from_secs(1)).abs() < f64::EPSILON,
            "no complete window yet"
        );
        // The next sample closes the first window: 2000 bytes in 2 s.
        m.on_sample("status", 10, t0 + BANDWIDTH_WINDOW);
        let bps = m.bandwidth_bits_per_s(t0 + BANDWIDTH_WINDOW);
        assert!((bps - 8000.0).abs() < 1e-6, "{bps}");
        assert_eq!(m.received["detections"], (2, 2000));
        // Silence: the rate decays instead of staying at its last value.
        let later = m.bandwidth_bits_per_s(t0 + BANDWIDTH_WINDOW * 20);
        assert!(later < 10.0, "{later}");
    }

    #[test]
    fn label_values_are_escaped() {
        assert_eq!(escape(r#"a"b\c"#), r#"a\"b\\c"#);
        assert_eq!(escape("x\ny"), "x\\ny");
    }
}
