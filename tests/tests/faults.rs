//! Fault tests (issue 9): real `loggrip-edge` and `loggrip-operator` processes, and this test as
//! a Zenoh client, under faults of the network between them. Each test prints its figures on
//! `faults: ...` lines (`cargo test -p loggrip-tests --test faults -- --nocapture`).
//!
//! - A router killed (`kill -9`) and restarted on the same port mid-run (loopback).
//! - A partition between the edge and everything else during a grip, in a network namespace
//!   this test creates (a veth pair to the host, the link set down and up). It needs root
//!   (`CAP_NET_ADMIN`); without it the test prints `SKIPPED: ...` and passes.
//! - 20 % loss and 300 ms delay between the station and the router, through
//!   [`loggrip_tests::impair`]: `tc netem` is not available on this project's machines, so the
//!   loss is emulated at the TCP stream level (retransmission stalls with head-of-line
//!   blocking), not on packets; see that module.
//! - 20 % loss of real packets and 300 ms delay, the station in a network namespace behind a
//!   userspace `netem` ([`loggrip_tests::netem`]): it shows what the stream-level emulation
//!   cannot (the test's own documentation has the figures).
//! - A flood of 1000 invalid commands per second against an edge with an operator allow-list.
//!
//! For experiments: `LOGGRIP_FAULTS_EDGE_EXTRA` adds arguments to the edge of the loss tests
//! (e.g. `--camera-hz 0 --cloud-hz 0`), `LOGGRIP_FAULTS_STATION_EXTRA` to every station (e.g.
//! `--command-timeout-ms 2000`), `LOGGRIP_FAULTS_ROUTER_CONFIG` gives every router a
//! `--config` file, and `LOGGRIP_FAULTS_DUMP=1` prints the edge's log of each loss run.
//!
//! What the edge did is read from its own log (stderr, `event: ...` and `crane: ...` lines) and
//! from what it publishes; see [`audit`] for the motion checks. Every endpoint is on 127.0.0.1
//! or inside the namespace the test creates; multicast scouting is off in every session.

// Helpers of this test binary unwrap like the tests themselves.
#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::io::{BufRead as _, BufReader, Read as _};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex, mpsc};
use std::time::{Duration, Instant};

use loggrip_common::auth::{self, SigningIdentity};
use loggrip_common::cli::{SessionMode, ZenohArgs};
use loggrip_common::protocol::edge_to_operator::{
    EdgeEvent, EdgeStatus, GraspClass, GripCandidates, Mode,
};
use loggrip_common::protocol::keys::{self, Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::{
    Action, Command as EdgeCommand, CommandReply, ControlToken, OperatingMode, OperatorHeartbeat,
    Outcome, RejectReason,
};
use loggrip_common::protocol::{
    self, CandidateId, Envelope, Header, OperatorId, PROTOCOL_VERSION, Sender, SessionEpoch,
    unix_now_ns,
};
use loggrip_tests::impair::{ImpairProxy, Impairment, SplitMix64};
use loggrip_tests::netem::{PacketImpairment, TunLink, free_subnet, ip};
use loggrip_tests::{Proc, bin, endpoint, free_port, router};

const SITE: &str = "it";

/// One fault test at a time: each runs a router, an edge and a station or more, and measures
/// times that a second test's processes on the same two cores would distort.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    // A test that failed still leaves the processes of the next one alone.
    SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}
const OPERATOR: &str = "anna@cabin";

// ---------------------------------------------------------------------------------------------
// Processes

/// One stderr line and when this test read it.
type Line = (Instant, String);

/// A child process whose stderr lines are kept with their arrival time and whose stdout is
/// collected; killed on drop.
struct Logged {
    name: String,
    child: Child,
    rx: mpsc::Receiver<Line>,
    lines: Vec<Line>,
    stdout: Option<std::thread::JoinHandle<Vec<u8>>>,
    collected: Vec<u8>,
}

impl Logged {
    fn spawn(name: &str, mut cmd: Command) -> Self {
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .env("RUST_LOG", "info,zenoh=warn,zenoh_transport=warn")
            .env("NO_COLOR", "1");
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let stderr = child.stderr.take().unwrap();
        let mut out = child.stdout.take().unwrap();
        // Bounded, and large: the child blocks on its stderr when this test reads too slowly.
        let (tx, rx) = mpsc::sync_channel(100_000);
        let thread = std::thread::Builder::new().name(format!("{name} stderr"));
        thread
            .spawn(move || {
                for line in BufReader::new(stderr).lines() {
                    let Ok(line) = line else { break };
                    if tx.send((Instant::now(), line)).is_err() {
                        break;
                    }
                }
            })
            .unwrap();
        let stdout = std::thread::Builder::new()
            .name(format!("{name} stdout"))
            .spawn(move || {
                let mut buf = Vec::new();
                let _ = out.read_to_end(&mut buf);
                buf
            })
            .unwrap();
        Self {
            name: name.to_owned(),
            child,
            rx,
            lines: Vec::new(),
            stdout: Some(stdout),
            collected: Vec::new(),
        }
    }

    /// Takes the lines that arrived, waiting at most `wait` for a first one.
    fn pump(&mut self, wait: Duration) {
        if let Ok(line) = self.rx.recv_timeout(wait) {
            self.lines.push(line);
        }
        while let Ok(line) = self.rx.try_recv() {
            self.lines.push(line);
        }
    }

    /// The first line read at or after `after` that contains `needle`, waiting up to `limit`.
    fn find(&mut self, after: Instant, needle: &str, limit: Duration) -> Option<(usize, Instant)> {
        let start = Instant::now();
        let mut i = 0;
        loop {
            while let Some((at, line)) = self.lines.get(i) {
                if *at >= after && line.contains(needle) {
                    return Some((i, *at));
                }
                i += 1;
            }
            if start.elapsed() >= limit {
                return None;
            }
            self.pump(Duration::from_millis(50));
        }
    }

    /// Like [`Self::find`], but a missing line fails the test with the log.
    fn expect(&mut self, after: Instant, needle: &str, limit: Duration) -> (usize, Instant) {
        self.find(after, needle, limit).unwrap_or_else(|| {
            panic!(
                "{}: no line with {needle:?} within {limit:?}:\n{}",
                self.name,
                self.text()
            )
        })
    }

    /// Lets `d` pass while reading lines.
    fn idle(&mut self, d: Duration) {
        let until = Instant::now() + d;
        while Instant::now() < until {
            self.pump(
                until
                    .saturating_duration_since(Instant::now())
                    .min(Duration::from_millis(50)),
            );
        }
    }

    /// The last 400 lines read, for failure messages.
    fn text(&self) -> String {
        let skip = self.lines.len().saturating_sub(400);
        self.lines[skip..]
            .iter()
            .map(|(_, l)| l.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// Ctrl-C: the binaries then end cleanly (the station prints its summary).
    fn interrupt(&self) {
        let _ = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status();
    }

    /// Waits for the process to exit, reading its lines; `None` after `limit`.
    fn wait_exit(&mut self, limit: Duration) -> Option<ExitStatus> {
        let start = Instant::now();
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                // The reader threads see EOF now; take their last lines.
                std::thread::sleep(Duration::from_millis(100));
                self.pump(Duration::ZERO);
                return Some(status);
            }
            if start.elapsed() >= limit {
                return None;
            }
            self.pump(Duration::from_millis(50));
        }
    }

    /// Everything the process wrote to stdout; call after it exited ([`Self::wait_exit`]).
    fn stdout(&mut self) -> String {
        if let Some(reader) = self.stdout.take() {
            self.collected = reader.join().unwrap_or_default();
        }
        String::from_utf8_lossy(&self.collected).into_owned()
    }
}

impl Drop for Logged {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Builds the binaries if needed, so that a test's own clock starts after the build.
fn binaries() -> Instant {
    bin("loggrip-edge");
    bin("loggrip-operator");
    Instant::now()
}

/// The JSON summary a station printed when it ended.
fn station_summary(station: &mut Logged) -> serde_json::Value {
    let out = station.stdout();
    serde_json::from_str(&out)
        .unwrap_or_else(|e| panic!("station summary ({e}): {out}\n{}", station.text()))
}

fn edge_args(machine: &str, connect: &str, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = [
        "run",
        "--site",
        SITE,
        "--machine",
        machine,
        "--source",
        "sim:sparse",
        "--mode",
        "client",
        "--connect",
        connect,
    ]
    .iter()
    .map(ToString::to_string)
    .collect();
    args.extend(extra.iter().map(ToString::to_string));
    args
}

fn edge_cmd(machine: &str, connect: &str, extra: &[&str]) -> Command {
    let mut cmd = Command::new(bin("loggrip-edge"));
    cmd.args(edge_args(machine, connect, extra));
    cmd
}

/// An auto-approving station that never exits on its own before `--duration-s`: without it,
/// the station ends when it sees the edge's liveliness token go, which a router restart does.
fn station_cmd(machine: &str, connect: &str, extra: &[&str]) -> Command {
    let mut cmd = Command::new(bin("loggrip-operator"));
    cmd.args(station_args(machine, connect, extra));
    cmd
}

/// Starts a router listening on each of `listen` (and connecting to each of `connect`), and
/// waits until `port` on 127.0.0.1 accepts connections; returns it and when it was started.
fn start_router(listen: &[String], connect: &[String], port: u16) -> (Proc, Instant) {
    let mut cmd = Command::new(bin("loggrip-operator"));
    cmd.arg("router");
    if let Some(config) = std::env::var_os("LOGGRIP_FAULTS_ROUTER_CONFIG") {
        cmd.arg("--config").arg(config);
    }
    for l in listen {
        cmd.args(["--listen", l]);
    }
    for c in connect {
        cmd.args(["--connect", c]);
    }
    let started = Instant::now();
    let proc = Proc::spawn("loggrip-operator router", cmd);
    let addr = SocketAddr::from(([127, 0, 0, 1], port));
    while TcpStream::connect_timeout(&addr, Duration::from_millis(200)).is_err() {
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "the router does not listen on {addr}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    (proc, started)
}

/// Polls `f` every 20 ms for at most `limit`.
fn poll<T>(limit: Duration, mut f: impl FnMut() -> Option<T>) -> Option<T> {
    let start = Instant::now();
    loop {
        if let Some(t) = f() {
            return Some(t);
        }
        if start.elapsed() >= limit {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn ms(d: Duration) -> u128 {
    d.as_millis()
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

// ---------------------------------------------------------------------------------------------
// What the edge did, from its log

/// The edge's events and crane directives as its log shows them, and every breach of "only an
/// approved, fresh candidate may move the crane" found there.
#[derive(Debug, Default)]
struct Audit {
    /// Candidates of `GripStarted` events, in order, with when the line was read.
    grips_started: Vec<(Instant, u64)>,
    grips_done: usize,
    grips_failed: usize,
    /// Why the failed grips failed.
    failures: Vec<String>,
    /// Logs lifted, by the `GripDone` events.
    logs_loaded: usize,
    /// Entries into Hold (`ModeChanged { .., to: Hold, .. }`).
    holds: usize,
    /// `crane: Stop { .., reason: Watchdog }` directives.
    watchdog_stops: usize,
    rejected: BTreeMap<String, usize>,
    /// Approvals refused as `Expired` (the candidates).
    expired: BTreeSet<u64>,
    violations: Vec<String>,
}

/// The number after `CandidateId(` in `s`.
fn candidate_in(s: &str) -> Option<u64> {
    let rest = s.split_once("CandidateId(")?.1;
    rest.split(')').next()?.parse().ok()
}

/// The word after `key` in `s` (`to: Hold,` -> `Hold`).
fn word_after<'a>(s: &'a str, key: &str) -> &'a str {
    let rest = s.split_once(key).map_or("", |(_, r)| r);
    let end = rest
        .find(|c: char| !c.is_ascii_alphanumeric())
        .unwrap_or(rest.len());
    &rest[..end]
}

/// Reads the edge's log. A grip may start only (a) right after the acceptance of an `Approve`
/// of the same candidate (the edge publishes `CommandAccepted` before the events it causes),
/// (b) in `SemiAuto` (never in `Hold`, `EStop` or `Manual`), (c) once per candidate, and (d) never
/// for a candidate whose approval the edge had refused as expired or superseded.
fn audit(lines: &[Line]) -> Audit {
    let mut a = Audit::default();
    let mut mode = "Manual".to_owned();
    let mut started = BTreeSet::new();
    let mut stale = BTreeSet::new();
    let mut just_approved: Option<u64> = None;
    for (at, line) in lines {
        if line.contains("crane: Stop") && line.contains("Watchdog") {
            a.watchdog_stops += 1;
        }
        let Some((_, event)) = line.split_once("event: ") else {
            continue;
        };
        let name = word_after(event, "");
        let approved = just_approved.take();
        match name {
            "ModeChanged" => {
                word_after(event, "to: ").clone_into(&mut mode);
                if mode == "Hold" {
                    a.holds += 1;
                }
            }
            "CommandAccepted" => {
                just_approved = event
                    .split_once("command: \"Approve C")
                    .and_then(|(_, r)| r.split('"').next()?.parse().ok());
            }
            "CommandRejected" => {
                let reason = word_after(event, "reason: ").to_owned();
                if let Some(c) = event
                    .split_once("reason: ")
                    .and_then(|(_, r)| candidate_in(r))
                {
                    if reason == "Expired" {
                        a.expired.insert(c);
                    }
                    if reason == "Expired" || reason == "Superseded" {
                        stale.insert(c);
                    }
                }
                *a.rejected.entry(reason).or_default() += 1;
            }
            "GripStarted" => {
                let c = candidate_in(event).unwrap_or(u64::MAX);
                if approved != Some(c) {
                    a.violations.push(format!(
                        "grip C{c} without its approval just before: {line}"
                    ));
                }
                if mode != "SemiAuto" {
                    a.violations
                        .push(format!("grip C{c} started in {mode}: {line}"));
                }
                if !started.insert(c) {
                    a.violations
                        .push(format!("grip C{c} started twice: {line}"));
                }
                if stale.contains(&c) {
                    a.violations.push(format!(
                        "grip C{c} after its approval was refused as stale: {line}"
                    ));
                }
                a.grips_started.push((*at, c));
            }
            "GripDone" => {
                a.grips_done += 1;
                a.logs_loaded += word_after(event, "logs_lifted: ")
                    .parse::<usize>()
                    .unwrap_or(0);
            }
            "GripFailed" => {
                a.grips_failed += 1;
                let reason = event.split_once("reason: ").map_or("", |(_, r)| r);
                a.failures.push(reason.trim_end_matches(" }").to_owned());
            }
            _ => {}
        }
    }
    a
}

// ---------------------------------------------------------------------------------------------
// This test as a Zenoh client: a watcher and an operator

/// What this test heard from one machine.
#[derive(Default)]
struct Heard {
    /// Every sample's arrival and channel suffix.
    arrivals: Vec<(Instant, &'static str)>,
    candidates: Vec<(Instant, SessionEpoch, GripCandidates)>,
    events: Vec<(Instant, EdgeEvent)>,
    statuses: Vec<(Instant, EdgeStatus)>,
    /// Heartbeats of any operator, as the router forwards them.
    heartbeats: Vec<Instant>,
}

struct Wire {
    session: zenoh::Session,
    keys: MachineKeys,
    heard: Arc<Mutex<Heard>>,
    _all: zenoh::pubsub::Subscriber<()>,
}

fn record(heard: &Mutex<Heard>, sample: &zenoh::sample::Sample) {
    let now = Instant::now();
    let Some((_, channel)) = keys::parse(sample.key_expr().as_str()) else {
        return;
    };
    let bytes = sample.payload().to_bytes();
    let mut h = heard.lock().unwrap();
    h.arrivals.push((now, channel.suffix()));
    match channel {
        Channel::Candidates => {
            if let Ok(env) = protocol::decode::<GripCandidates>(&bytes) {
                h.candidates.push((now, env.header.epoch, env.body));
            }
        }
        Channel::Events => {
            if let Ok(env) = protocol::decode::<EdgeEvent>(&bytes) {
                h.events.push((now, env.body));
            }
        }
        Channel::Status => {
            if let Ok(env) = protocol::decode::<EdgeStatus>(&bytes) {
                h.statuses.push((now, env.body));
            }
        }
        Channel::OperatorHeartbeat => h.heartbeats.push(now),
        _ => {}
    }
}

impl Wire {
    /// A client session on `router` that records everything of `machine`.
    async fn open(router: &str, machine: &str) -> Self {
        let args = ZenohArgs {
            config: None,
            mode: Some(SessionMode::Client),
            connect: vec![router.to_owned()],
            listen: Vec::new(),
        };
        Self::with(&args, machine).await
    }

    /// A peer session listening on `endpoint` (routers connect to it) that records everything
    /// of `machine`.
    async fn listen(endpoint: &str, machine: &str) -> Self {
        let args = ZenohArgs {
            config: None,
            mode: Some(SessionMode::Peer),
            connect: Vec::new(),
            listen: vec![endpoint.to_owned()],
        };
        Self::with(&args, machine).await
    }

    async fn with(args: &ZenohArgs, machine: &str) -> Self {
        let session = loggrip_net::open_session(args).await.unwrap();
        let keys = MachineKeys::new(SITE.parse().unwrap(), machine.parse().unwrap());
        let heard = Arc::new(Mutex::new(Heard::default()));
        let h = heard.clone();
        let all = session
            .declare_subscriber(keys.all())
            .callback(move |sample| record(&h, &sample))
            .await
            .unwrap();
        Self {
            session,
            keys,
            heard,
            _all: all,
        }
    }

    fn heard(&self) -> std::sync::MutexGuard<'_, Heard> {
        self.heard.lock().unwrap()
    }

    /// The edge epoch of the first candidates message, waiting up to `limit`.
    fn edge_epoch(&self, limit: Duration) -> SessionEpoch {
        poll(limit, || self.heard().candidates.first().map(|c| c.1))
            .unwrap_or_else(|| panic!("no candidates from {} within {limit:?}", self.keys.all()))
    }

    /// The first proposal heard after `after` that the edge judges graspable.
    fn graspable_proposal(&self, after: Instant, limit: Duration) -> (Instant, CandidateId) {
        poll(limit, || {
            self.heard().candidates.iter().find_map(|(at, _, c)| {
                let id = c.proposed?;
                let x = c.candidates.iter().find(|x| x.id == id)?;
                (*at > after && x.grasp.verdict == GraspClass::Graspable).then_some((*at, id))
            })
        })
        .unwrap_or_else(|| panic!("no graspable proposal within {limit:?}"))
    }

    /// The newest candidate heard.
    fn newest_candidate(&self) -> Option<(Instant, CandidateId)> {
        let h = self.heard();
        h.candidates
            .iter()
            .rev()
            .find_map(|(at, _, c)| Some((*at, c.candidates.first()?.id)))
    }

    async fn query(&self, bytes: Vec<u8>, timeout: Duration) -> Option<(Instant, CommandReply)> {
        query(
            self.session.clone(),
            self.keys.key(Channel::Command),
            bytes,
            timeout,
        )
        .await
    }
}

/// One query on a command key, with the command QoS; the decoded reply and when it came.
async fn query(
    session: zenoh::Session,
    key: String,
    bytes: Vec<u8>,
    timeout: Duration,
) -> Option<(Instant, CommandReply)> {
    let qos = Channel::Command.qos();
    let replies = session
        .get(key)
        .payload(bytes)
        .priority(loggrip_net::priority(qos.priority))
        .congestion_control(loggrip_net::congestion(qos.congestion))
        .express(qos.express)
        .timeout(timeout)
        .await
        .ok()?;
    let reply = replies.recv_async().await.ok()?;
    let at = Instant::now();
    let sample = reply.result().ok()?;
    let body = protocol::decode::<CommandReply>(&sample.payload().to_bytes())
        .ok()?
        .body;
    Some((at, body))
}

/// One operator session: its id, sequence numbers, control token and (optional) signing key.
struct Operator {
    id: OperatorId,
    keys: MachineKeys,
    sender: Sender,
    token: Option<ControlToken>,
    signing: Option<SigningIdentity>,
}

impl Operator {
    fn new(name: &str, keys: &MachineKeys, signing: Option<SigningIdentity>) -> Self {
        Self {
            id: name.parse().unwrap(),
            keys: keys.clone(),
            sender: Sender::new(
                keys.site.clone(),
                keys.machine.clone(),
                loggrip_net::new_epoch(),
            ),
            token: None,
            signing,
        }
    }

    fn seal(&self, bytes: Vec<u8>) -> Vec<u8> {
        match &self.signing {
            Some(identity) => auth::sign(&bytes, &identity.key),
            None => bytes,
        }
    }

    fn command(&self, action: Action) -> EdgeCommand {
        EdgeCommand {
            operator: self.id.clone(),
            control_token: self.token,
            action,
        }
    }

    /// The next command's sequence number and bytes (signed if the operator signs).
    fn next(&mut self, action: Action) -> (u64, Vec<u8>) {
        let envelope = self.sender.seal(self.command(action), unix_now_ns());
        let bytes = protocol::encode(&envelope).unwrap();
        (envelope.header.seq, self.seal(bytes))
    }

    /// A command under a sequence number of our choosing.
    fn with_seq(&self, seq: u64, action: Action) -> Vec<u8> {
        let envelope = Envelope {
            version: PROTOCOL_VERSION,
            header: Header {
                site: self.keys.site.clone(),
                machine: self.keys.machine.clone(),
                epoch: self.sender.epoch(),
                seq,
                sent_at_ns: unix_now_ns(),
            },
            body: self.command(action),
        };
        self.seal(protocol::encode(&envelope).unwrap())
    }

    fn heartbeat(&mut self) -> Vec<u8> {
        let body = OperatorHeartbeat {
            operator: self.id.clone(),
            control_token: self.token,
        };
        let bytes = self.sender.encode(body, unix_now_ns()).unwrap();
        self.seal(bytes)
    }
}

/// Sends `op`'s heartbeats every 100 ms until the task is aborted.
fn heartbeats(
    rt: &tokio::runtime::Runtime,
    wire: &Wire,
    op: Arc<Mutex<Operator>>,
) -> tokio::task::JoinHandle<()> {
    let session = wire.session.clone();
    let key = wire.keys.key(Channel::OperatorHeartbeat);
    rt.spawn(async move {
        let publisher = loggrip_net::declare_publisher(&session, key, Channel::OperatorHeartbeat)
            .await
            .unwrap();
        loop {
            let bytes = op.lock().unwrap().heartbeat();
            let _ = publisher.put(bytes).await;
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
}

/// The reply's outcome by name: `Accepted` or the reason's name.
fn outcome(reply: &CommandReply) -> &'static str {
    match &reply.outcome {
        Outcome::Accepted { .. } => "Accepted",
        Outcome::Rejected { reason } => reason.name(),
    }
}

/// Sends the next command of `op`; the reply (the test fails without one within 10 s).
fn send(
    rt: &tokio::runtime::Runtime,
    wire: &Wire,
    op: &Mutex<Operator>,
    action: Action,
) -> CommandReply {
    let (_, bytes) = op.lock().unwrap().next(action);
    rt.block_on(wire.query(bytes, Duration::from_secs(10)))
        .unwrap_or_else(|| panic!("no reply to {action:?}"))
        .1
}

/// Takes control and switches to semi-auto.
fn take_control(rt: &tokio::runtime::Runtime, wire: &Wire, op: &Mutex<Operator>) {
    let reply = send(rt, wire, op, Action::RequestControl);
    let Outcome::Accepted { control_token, .. } = reply.outcome else {
        panic!("control refused: {reply:?}");
    };
    op.lock().unwrap().token = control_token;
    let semi_auto = Action::SetMode {
        mode: OperatingMode::SemiAuto,
    };
    let reply = send(rt, wire, op, semi_auto);
    assert_eq!(outcome(&reply), "Accepted", "{reply:?}");
}

// ---------------------------------------------------------------------------------------------
// A network namespace for the edge

/// A network namespace with a veth pair to the host (`10.77.N.1` on the host, `10.77.N.2`
/// inside, a /30), removed on drop, even when the test panics.
struct Netns {
    name: String,
    host_if: String,
    host_ip: String,
}

impl Netns {
    fn create() -> Result<Self, String> {
        let (tag, subnet) = free_subnet("10.77")?;
        let ns = Self {
            name: format!("lgfault-{tag:04x}"),
            host_if: format!("lgf{tag:04x}h"),
            host_ip: format!("10.77.{subnet}.1"),
        };
        let inner_if = format!("lgf{tag:04x}n");
        let inner_ip = format!("10.77.{subnet}.2/30");
        ip(&["netns", "add", &ns.name])?;
        ip(&[
            "link",
            "add",
            &ns.host_if,
            "type",
            "veth",
            "peer",
            "name",
            &inner_if,
        ])?;
        ip(&["link", "set", &inner_if, "netns", &ns.name])?;
        ip(&[
            "addr",
            "add",
            &format!("{}/30", ns.host_ip),
            "dev",
            &ns.host_if,
        ])?;
        ip(&["link", "set", &ns.host_if, "up"])?;
        ip(&["-n", &ns.name, "addr", "add", &inner_ip, "dev", &inner_if])?;
        ip(&["-n", &ns.name, "link", "set", &inner_if, "up"])?;
        ip(&["-n", &ns.name, "link", "set", "lo", "up"])?;
        Ok(ns)
    }

    /// `program` run inside the namespace.
    fn command(&self, program: &Path, args: &[String]) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.name])
            .arg(program)
            .args(args);
        cmd
    }

    /// Cuts the link: nothing passes either way until [`Self::heal`].
    fn cut(&self) {
        ip(&["link", "set", &self.host_if, "down"]).unwrap();
    }

    fn heal(&self) {
        ip(&["link", "set", &self.host_if, "up"]).unwrap();
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        // Deleting one end of a veth pair deletes both.
        let _ = ip(&["link", "del", &self.host_if]);
        let _ = ip(&["netns", "del", &self.name]);
    }
}

// ---------------------------------------------------------------------------------------------
// Router restarted mid-run

/// How long after the router's restart the edge's messages, its detections, the station's
/// heartbeats and the station's control reached the watcher again.
/// (All in ms.)
struct Recovery {
    edge: u128,
    detections: u128,
    station: u128,
    control: u128,
}

impl Heard {
    /// The first arrival after `after` on one of `channels`.
    fn first_after(&self, after: Instant, channels: &[&str]) -> Option<Instant> {
        self.arrivals
            .iter()
            .find(|(at, c)| *at > after && channels.contains(c))
            .map(|(at, _)| *at)
    }
}

fn watch_recovery(wire: &Wire, restarted_at: Instant) -> Recovery {
    let limit = Duration::from_secs(30);
    let since = |at: Instant| ms(at.saturating_duration_since(restarted_at));
    let first = |channels: &[&str], what: &str| {
        poll(limit, || wire.heard().first_after(restarted_at, channels))
            .unwrap_or_else(|| panic!("no {what} within 30 s of the router's restart"))
    };
    let edge = first(
        &["status", "detections", "candidates"],
        "message of the edge",
    );
    let detections = first(&["detections"], "detections");
    let station = first(&["operator/heartbeat"], "heartbeat of the station");
    let anna: OperatorId = OPERATOR.parse().unwrap();
    let control = poll(limit, || {
        wire.heard().statuses.iter().find_map(|(at, s)| {
            (*at > restarted_at && s.controller.as_ref() == Some(&anna) && s.mode == Mode::SemiAuto)
                .then_some(*at)
        })
    })
    .unwrap_or_else(|| {
        panic!(
            "the edge does not report the station in control and semi-auto within 30 s: {:?}",
            wire.heard()
                .statuses
                .last()
                .map(|(_, s)| (s.mode, s.controller.clone()))
        )
    });
    Recovery {
        edge: since(edge),
        detections: since(detections),
        station: since(station),
        control: since(control),
    }
}

/// Starts a router on `ep` that also connects to the watcher's `watch` endpoint.
fn site_router(ep: &str, port: u16, watch: &str) -> (Proc, Instant) {
    start_router(&[ep.to_owned()], &[watch.to_owned()], port)
}

/// The router is killed (`kill -9`) while the crane is idle, and a new one started on the same
/// port 2 s later. The edge and the station (both clients) reconnect by themselves, the data
/// flows again, the station is back in control and approves, the crane loads more logs; and
/// over the whole run no candidate's grip starts twice and no grip starts from an approval the
/// edge refused as expired (the edge's log, [`audit`]).
///
/// The watcher is a peer that listens; each router connects to it as it starts, so the times
/// measured are the edge's and the station's reconnection, not the watcher's. The router is
/// killed 1 s after a grip ended, so that the end of that grip has reached the station (its
/// `GripDone` event is all that frees the station to approve the next grip; an event published
/// while no router is up is lost). The auto-approving station has usually started the next
/// grip by then: the edge's watchdog holds it during the outage (allowed here, and counted; any
/// other hold fails the test), and the station resumes once it hears the machine again.
#[test]
fn a_router_restart_mid_run_reconnects_without_double_or_late_execution() {
    let _serial = serial();
    let t0 = binaries();
    let machine = "rr-1";
    let port = free_port();
    let ep = endpoint(port);
    let watch = endpoint(free_port());
    let rt = runtime();
    let wire = rt.block_on(Wire::listen(&watch, machine));
    let (router1, _) = site_router(&ep, port, &watch);
    let mut station = Logged::spawn("station", station_cmd(machine, &ep, &[]));
    let started = Instant::now();
    let mut edge = Logged::spawn("edge", edge_cmd(machine, &ep, &["--grip-s", "1"]));
    let (_, done_at) = edge.expect(started, "GripDone", Duration::from_mins(3));
    station.expect(started, "done: ", Duration::from_secs(5));
    edge.idle((done_at + Duration::from_secs(1)).saturating_duration_since(Instant::now()));
    let killed_at = Instant::now();
    drop(router1);
    // The outage (the fault itself, not a wait for anything).
    edge.idle(Duration::from_secs(2));
    let (router2, restarted_at) = site_router(&ep, port, &watch);
    let back = watch_recovery(&wire, restarted_at);
    // The loop goes on: an approval accepted and a grip done after the restart.
    let Some((_, approved_at)) =
        edge.find(killed_at, "command: \"Approve C", Duration::from_mins(1))
    else {
        station.pump(Duration::from_millis(100));
        panic!(
            "no approval after the restart:\nedge:\n{}\nstation:\n{}",
            edge.text(),
            station.text()
        );
    };
    let (_, done_again_at) = edge.expect(approved_at, "GripDone", Duration::from_mins(1));
    station.interrupt();
    assert!(
        station.wait_exit(Duration::from_secs(30)).is_some(),
        "the station did not stop"
    );
    edge.interrupt();
    assert!(
        edge.wait_exit(Duration::from_secs(30)).is_some(),
        "the edge did not stop"
    );
    drop(router2);
    let summary = station_summary(&mut station);
    let a = audit(&edge.lines);
    let twice = a.violations.iter().filter(|v| v.contains("twice")).count();
    let late = a.violations.iter().filter(|v| v.contains("stale")).count();
    assert!(
        a.violations.is_empty(),
        "{:#?}\n{}",
        a.violations,
        edge.text()
    );
    let after = a
        .grips_started
        .iter()
        .filter(|(at, _)| *at > killed_at)
        .count();
    assert!(after >= 1, "no grip after the restart:\n{}", edge.text());
    assert!(
        a.holds <= 1 && a.holds == a.watchdog_stops,
        "{} holds, {} of them the watchdog's (only a watchdog hold of the grip under way at the \
         kill is expected):\n{}",
        a.holds,
        a.watchdog_stops,
        edge.text()
    );
    let last_before = wire
        .heard()
        .arrivals
        .iter()
        .rev()
        .find(|(at, c)| *at < killed_at && *c != "operator/heartbeat")
        .map(|(at, _)| *at);
    println!(
        "faults: router restart: edge reconnected in {} ms, station in {} ms, station in control \
         and semi-auto after {} ms, detections resumed after {} ms (from the new router's start; \
         router down {} ms, edge silent {} ms), first approval after {} ms, grip done after {} \
         ms; {} grips started ({} after the restart), {} watchdog holds during the outage, \
         {twice} commands executed twice, {late} after expiry ({} approvals refused as expired); \
         station: {} approvals, {} rejected, {} unanswered (test {:.0} s)",
        back.edge,
        back.station,
        back.control,
        back.detections,
        ms(restarted_at.duration_since(killed_at)),
        last_before.map_or(0, |t| ms(restarted_at.duration_since(t)) + back.edge),
        ms(approved_at.saturating_duration_since(restarted_at)),
        ms(done_again_at.saturating_duration_since(restarted_at)),
        a.grips_started.len(),
        after,
        a.holds,
        a.expired.len(),
        summary["approvals_sent"],
        summary["commands_rejected"],
        summary["commands_unanswered"],
        t0.elapsed().as_secs_f64(),
    );
}

// ---------------------------------------------------------------------------------------------
// Partition between the operator and the edge

/// Resumes after a hold; takes control again first if it lapsed meanwhile.
fn resume(rt: &tokio::runtime::Runtime, wire: &Wire, op: &Mutex<Operator>) -> &'static str {
    let reply = send(rt, wire, op, Action::Resume);
    if let Outcome::Rejected {
        reason: RejectReason::NoControl { .. },
    } = reply.outcome
    {
        let reply = send(rt, wire, op, Action::RequestControl);
        let Outcome::Accepted { control_token, .. } = reply.outcome else {
            panic!("control refused after the partition: {reply:?}");
        };
        op.lock().unwrap().token = control_token;
        let reply = send(rt, wire, op, Action::Resume);
        assert_eq!(outcome(&reply), "Accepted", "{reply:?}");
        return "control lapsed and was taken again";
    }
    assert_eq!(outcome(&reply), "Accepted", "{reply:?}");
    "control kept"
}

/// Approves a fresh graspable proposal; returns when the edge logged the grip's start.
fn start_a_grip(
    rt: &tokio::runtime::Runtime,
    wire: &Wire,
    op: &Mutex<Operator>,
    edge: &mut Logged,
    edge_epoch: SessionEpoch,
) -> Instant {
    let (_, candidate) = wire.graspable_proposal(Instant::now(), Duration::from_mins(2));
    let approving_at = Instant::now();
    let approve = Action::Approve {
        candidate,
        edge_epoch,
    };
    let reply = send(rt, wire, op, approve);
    assert_eq!(outcome(&reply), "Accepted", "{reply:?}");
    edge.expect(approving_at, "GripStarted", Duration::from_secs(10))
        .1
}

/// The edge's answer to the approval sent during the partition: its late reply, or, if the
/// query was lost, the reply to the same bytes sent again (as the station retries).
fn answer_after_healing(
    rt: &tokio::runtime::Runtime,
    wire: &Wire,
    pending: tokio::task::JoinHandle<Option<(Instant, CommandReply)>>,
    bytes: Vec<u8>,
) -> (&'static str, Instant, CommandReply) {
    if let Some((at, reply)) = rt.block_on(pending).unwrap() {
        ("delivered late", at, reply)
    } else {
        let (at, reply) = rt
            .block_on(wire.query(bytes, Duration::from_secs(10)))
            .expect("no answer to the retried approval after healing");
        ("lost, retried with the same bytes", at, reply)
    }
}

/// Checks the edge's log: no grip at or after `cut_at`, one grip in all, stopped. Returns when
/// control lapsed after the cut, if it did.
fn check_no_motion_since(edge: &Logged, cut_at: Instant) -> Option<Instant> {
    let a = audit(&edge.lines);
    assert!(
        a.violations.is_empty(),
        "{:#?}\n{}",
        a.violations,
        edge.text()
    );
    let during = a
        .grips_started
        .iter()
        .filter(|(at, _)| *at >= cut_at)
        .count();
    assert_eq!(
        during,
        0,
        "a grip started during or after the partition:\n{}",
        edge.text()
    );
    assert_eq!(a.grips_started.len(), 1, "{}", edge.text());
    assert!(
        a.grips_failed >= 1,
        "the grip under way was not stopped:\n{}",
        edge.text()
    );
    edge.lines
        .iter()
        .find(|(at, l)| *at >= cut_at && l.contains("ControlChanged { holder: None }"))
        .map(|(at, _)| *at)
}

/// The edge runs in a network namespace of its own, connected to the router on the host by a
/// veth pair; this test is the operator, on the router's loopback side. A grip is under way
/// (8 s) when the link is cut, and the operator approves the newest candidate it heard just
/// after the cut: an approval pending while the edge is unreachable. The edge must hold within
/// the watchdog (500 ms), stop the crane, start nothing; after 4 s the link is healed, and the
/// pending approval (delivered late, or retried with the same bytes as the station does) is
/// refused, and so is the same approval sent again as a new command once the edge is resumed:
/// its candidate is older than its time-to-live.
#[test]
fn a_partition_during_a_grip_holds_the_edge_and_refuses_the_old_approval() {
    let _serial = serial();
    let t0 = binaries();
    let ns = match Netns::create() {
        Ok(ns) => ns,
        Err(e) => {
            println!("SKIPPED: faults: partition: cannot create a network namespace: {e}");
            return;
        }
    };
    let machine = "pt-1";
    let port = free_port();
    let local = endpoint(port);
    let remote = format!("tcp/{}:{port}", ns.host_ip);
    let (_router, _) = start_router(&[local.clone(), remote.clone()], &[], port);
    let extra = ["--grip-s", "8", "--watchdog-ms", "500"];
    let mut edge = Logged::spawn(
        "edge (in its namespace)",
        ns.command(&bin("loggrip-edge"), &edge_args(machine, &remote, &extra)),
    );
    let rt = runtime();
    let wire = rt.block_on(Wire::open(&local, machine));
    let edge_epoch = wire.edge_epoch(Duration::from_mins(3));
    let anna = Arc::new(Mutex::new(Operator::new(OPERATOR, &wire.keys, None)));
    let beats = heartbeats(&rt, &wire, anna.clone());
    take_control(&rt, &wire, &anna);
    let gripping_at = start_a_grip(&rt, &wire, &anna, &mut edge, edge_epoch);
    edge.idle(Duration::from_millis(500));
    let (c2_heard_at, c2) = wire.newest_candidate().unwrap();
    let approve_c2 = Action::Approve {
        candidate: c2,
        edge_epoch,
    };
    let (_, pending_bytes) = anna.lock().unwrap().next(approve_c2);

    ns.cut();
    let cut_at = Instant::now();
    let key = wire.keys.key(Channel::Command);
    let timeout = Duration::from_secs(30);
    let pending = rt.spawn(query(
        wire.session.clone(),
        key,
        pending_bytes.clone(),
        timeout,
    ));
    let (_, hold_at) = edge.expect(cut_at, "to: Hold", Duration::from_secs(10));
    let (stop_line, stop_at) = edge.expect(cut_at, "crane: Stop", Duration::from_secs(10));
    let stop = &edge.lines[stop_line].1;
    assert!(stop.contains("Watchdog"), "{stop}");
    edge.idle((cut_at + Duration::from_secs(4)).saturating_duration_since(Instant::now()));
    ns.heal();
    let healed_at = Instant::now();

    let (delivered, answered_at, answer) = answer_after_healing(&rt, &wire, pending, pending_bytes);
    let pending_outcome = outcome(&answer);
    assert_ne!(
        pending_outcome, "Accepted",
        "the pending approval was executed: {answer:?}"
    );
    let how = resume(&rt, &wire, &anna);
    let again = send(&rt, &wire, &anna, approve_c2);
    assert!(
        matches!(
            again.outcome,
            Outcome::Rejected {
                reason: RejectReason::Expired { .. } | RejectReason::Superseded { .. }
            }
        ),
        "the old approval, sent again after the partition: {again:?}"
    );
    edge.idle(Duration::from_secs(1));
    beats.abort();
    let lapse = check_no_motion_since(&edge, cut_at).map_or_else(
        || "no".to_owned(),
        |at| {
            format!(
                "{} ms after the cut",
                ms(at.saturating_duration_since(cut_at))
            )
        },
    );
    let hold_ms = ms(hold_at.saturating_duration_since(cut_at));
    // 500 ms after the last heartbeat (sent every 100 ms) plus one 50 ms watchdog tick, with
    // room for a loaded CI machine.
    assert!(
        hold_ms <= 1500,
        "hold {hold_ms} ms after the cut:\n{}",
        edge.text()
    );
    println!(
        "faults: partition: edge held {hold_ms} ms after the cut (watchdog 500 ms), crane stopped \
         {} ms after the cut (grip started {} ms before it), 0 grips started during or after the \
         partition; the approval pending at the cut (C{}, heard {} ms before it) was {delivered} \
         and refused {} ms after healing (link cut for {} ms; control lapsed {lapse}): \
         {pending_outcome}; after resume ({how}) sent again as a new command: {} (test {:.0} s)",
        ms(stop_at.saturating_duration_since(cut_at)),
        ms(cut_at.saturating_duration_since(gripping_at)),
        c2.0,
        ms(cut_at.saturating_duration_since(c2_heard_at)),
        ms(answered_at.saturating_duration_since(healed_at)),
        ms(healed_at.duration_since(cut_at)),
        outcome(&again),
        t0.elapsed().as_secs_f64(),
    );
}

// ---------------------------------------------------------------------------------------------
// Loss and delay between the station and the router

/// One run of the sparse experiment with the station behind an impaired link.
struct LoopRun {
    /// When the `target`-th log was loaded (from the edge's start), if it was.
    reached_s: Option<f64>,
    audit: Audit,
    summary: serde_json::Value,
    /// What the link did, as people read it.
    link: String,
    /// Whether the link's impairment applied (something was lost).
    impaired: bool,
}

/// The impaired link between the station and the router.
#[derive(Clone, Copy, Debug)]
enum Link {
    /// The TCP-level proxy on loopback ([`loggrip_tests::impair`]).
    Stream(Impairment),
    /// Real packets: the station in a network namespace behind [`TunLink`].
    Packets(PacketImpairment),
}

/// What keeps the link up for the run.
enum Held {
    Stream(ImpairProxy),
    Packets(TunLink),
}

impl Held {
    fn describe(&self) -> (String, bool) {
        match self {
            Self::Stream(proxy) => {
                let p = proxy.stats();
                (
                    describe_proxy(&p),
                    p.lost_segments > 0 && p.connections >= 1,
                )
            }
            Self::Packets(tun) => {
                let p = tun.stats();
                (
                    format!(
                        "link: {} packets, {} dropped ({:.1} %), {} over the queue, {} bytes delivered",
                        p.packets,
                        p.dropped,
                        100.0 * p.dropped as f64 / p.packets.max(1) as f64,
                        p.overflow,
                        p.bytes
                    ),
                    p.dropped > 0,
                )
            }
        }
    }
}

fn station_args(machine: &str, connect: &str, extra: &[&str]) -> Vec<String> {
    let mut args: Vec<String> = ["run", "--site", SITE, "--machine", machine]
        .into_iter()
        .chain(["--policy", "auto-approve", "--operator", OPERATOR])
        .chain(["--json", "--http", "off", "--duration-s", "600"])
        .chain(["--mode", "client", "--connect", connect])
        .map(str::to_owned)
        .collect();
    args.extend(extra.iter().map(|a| (*a).to_owned()));
    if let Ok(more) = std::env::var("LOGGRIP_FAULTS_STATION_EXTRA") {
        args.extend(more.split_whitespace().map(str::to_owned));
    }
    args
}

/// Station -> impaired link -> router <- edge: the router sits with the machine (its site
/// network), the station is remote, behind the impaired link; everything between them
/// (candidates and events one way, commands and heartbeats the other) crosses it. Runs until
/// `target` logs are loaded or `limit`. `Err` when the link cannot be made (no root for a
/// namespace).
fn run_loop(
    machine: &str,
    link: Link,
    target: usize,
    limit: Duration,
    watchdog_ms: u64,
    station_extra: &[&str],
) -> Result<LoopRun, String> {
    let port = free_port();
    let local = endpoint(port);
    let (held, _router, mut station) = match link {
        Link::Stream(imp) => {
            let (router, _) = start_router(std::slice::from_ref(&local), &[], port);
            let proxy = ImpairProxy::start(SocketAddr::from(([127, 0, 0, 1], port)), imp)
                .map_err(|e| format!("the proxy: {e}"))?;
            let station = Logged::spawn(
                "station",
                station_cmd(machine, &proxy.endpoint(), station_extra),
            );
            (Held::Stream(proxy), router, station)
        }
        Link::Packets(imp) => {
            let tun = TunLink::create(imp)?;
            let remote = format!("tcp/{}:{port}", tun.host_ip);
            let (router, _) = start_router(&[local.clone(), remote.clone()], &[], port);
            let station = Logged::spawn(
                "station (in its namespace)",
                tun.command(
                    &bin("loggrip-operator"),
                    &station_args(machine, &remote, station_extra),
                ),
            );
            (Held::Packets(tun), router, station)
        }
    };
    let ep = local;
    let started = Instant::now();
    let watchdog = watchdog_ms.to_string();
    let mut edge_extra = vec!["--grip-s", "1", "--watchdog-ms", &watchdog];
    let views = std::env::var("LOGGRIP_FAULTS_EDGE_EXTRA").unwrap_or_default();
    edge_extra.extend(views.split_whitespace());
    let mut edge = Logged::spawn("edge", edge_cmd(machine, &ep, &edge_extra));
    let mut reached_s = None;
    while reached_s.is_none() && started.elapsed() < limit {
        edge.pump(Duration::from_millis(100));
        if audit(&edge.lines).logs_loaded >= target {
            let (at, _) = edge
                .lines
                .iter()
                .rev()
                .find(|(_, l)| l.contains("event: GripDone"))
                .unwrap();
            reached_s = Some(at.duration_since(started).as_secs_f64());
        }
    }
    station.interrupt();
    assert!(
        station.wait_exit(Duration::from_mins(1)).is_some(),
        "the station did not stop"
    );
    edge.interrupt();
    assert!(
        edge.wait_exit(Duration::from_secs(30)).is_some(),
        "the edge did not stop"
    );
    let summary = station_summary(&mut station);
    if std::env::var_os("LOGGRIP_FAULTS_DUMP").is_some() {
        println!("edge of {machine}:\n{}", edge.text());
    }
    let audit = audit(&edge.lines);
    assert!(
        audit.violations.is_empty(),
        "{:#?}\n{}",
        audit.violations,
        edge.text()
    );
    let (link, impaired) = held.describe();
    Ok(LoopRun {
        reached_s,
        audit,
        summary,
        link,
        impaired,
    })
}

fn describe(run: &LoopRun) -> String {
    let a = &run.audit;
    format!(
        "{} logs loaded{}, {} grips started, {} failed {:?}, {} holds ({} watchdog stops), \
         commands rejected by reason {:?}; station: {} approvals, {} rejected, {} unanswered",
        a.logs_loaded,
        run.reached_s.map_or_else(String::new, |s| format!(
            " (the target reached in {s:.1} s)"
        )),
        a.grips_started.len(),
        a.grips_failed,
        a.failures,
        a.holds,
        a.watchdog_stops,
        a.rejected,
        run.summary["approvals_sent"],
        run.summary["commands_rejected"],
        run.summary["commands_unanswered"],
    )
}

fn describe_proxy(p: &loggrip_tests::impair::StatsSnapshot) -> String {
    format!(
        "proxy: {} segments, {} lost at least once, {} losses, longest stall {} ms",
        p.segments, p.lost_segments, p.losses, p.max_stall_ms
    )
}

/// The watchdog of the lossy runs, 2 s instead of 500 ms. With 20 % loss, a segment of the
/// station's 10 Hz heartbeat stream is lost twice in a row (a 600 ms retransmission stall) 4 %
/// of the time and three times (1.4 s) 0.8 %: every few seconds. A 500 ms watchdog then holds
/// the crane during most grips, and the station never resumes from Hold by itself, so the loop
/// would stop at the first hold (measured here with 500 ms: the first grip was held by the
/// watchdog, the station's next 31 approvals were refused as `WrongMode { mode: Hold }`, 0 logs
/// loaded in 90 s). The watchdog must outlast the link's credible stall; 2 s does here. The
/// unimpaired run uses the same watchdog, for a fair comparison.
const LOSSY_WATCHDOG_MS: u64 = 2000;

/// A run that must still load logs (at least one: the paper's method proposes ground-like
/// detections now and then, and a station whose view lags approves some of them, each a missed
/// grip; docs/reliability.md), and its comparison with an unimpaired one.
fn check_lossy(what: &str, clean: &LoopRun, lossy: &LoopRun) {
    println!(
        "faults: loss and delay: {what}, watchdog {} ms: {}; {}; {} times the unimpaired time",
        LOSSY_WATCHDOG_MS,
        describe(lossy),
        lossy.link,
        match (lossy.reached_s, clean.reached_s) {
            (Some(l), Some(c)) => format!("{:.1}", l / c),
            _ => "-".to_owned(),
        },
    );
    assert!(
        clean.reached_s.is_some(),
        "without impairment: {}",
        describe(clean)
    );
    assert!(
        lossy.impaired,
        "the impairment did not apply: {}",
        lossy.link
    );
    assert!(
        lossy.audit.logs_loaded >= 1,
        "{what}: {}; {}",
        describe(lossy),
        lossy.link
    );
}

/// 20 % loss both ways and 300 ms of delay (the round trip, as `netem delay 300ms` on one end
/// of a link adds it: here on the station's uplink) between the remote station and the site's
/// router, through [`loggrip_tests::impair`] (emulated at the TCP stream level, as TCP
/// experiences it; see [`real_packet_loss_and_delay_in_a_namespace_still_load_logs_safely`]
/// for real packets). The loop still loads logs (at least one of its 3 in 150 s; see
/// [`check_lossy`]), more slowly than through the same proxy without impairment, with no unsafe
/// motion ([`audit`]: every grip from an accepted approval, in
/// semi-auto, once per candidate, never after an expiry refusal).
#[test]
fn loss_and_delay_slow_the_loop_but_it_loads_logs_safely() {
    let _serial = serial();
    binaries();
    let target = 3;
    let clean = Link::Stream(Impairment::new(Duration::ZERO, Duration::ZERO, 0.0, 1));
    let clean = run_loop(
        "ld-0",
        clean,
        target,
        Duration::from_secs(90),
        LOSSY_WATCHDOG_MS,
        &[],
    )
    .unwrap();
    println!(
        "faults: loss and delay: through the proxy, no impairment: {}",
        describe(&clean)
    );
    let imp = Link::Stream(Impairment::new(
        Duration::from_millis(300),
        Duration::ZERO,
        0.2,
        0x5eed,
    ));
    let lossy = run_loop(
        "ld-1",
        imp,
        target,
        Duration::from_secs(150),
        LOSSY_WATCHDOG_MS,
        &["--command-timeout-ms", "2000"],
    )
    .unwrap();
    check_lossy(
        "TCP-level proxy, 20 % loss, 300 ms delay (station uplink), station command timeout \
         2000 ms",
        &clean,
        &lossy,
    );
}

/// The same with 300 ms each way (a 600 ms round trip). The station's default wait for a reply
/// (500 ms per attempt) is below that round trip: with it, no reply is ever taken, the station
/// never learns it has control and approves nothing (measured: 0 logs, every command
/// unanswered; nothing unsafe). `--command-timeout-ms 2000` fits the link. At least one log
/// must be loaded (see [`check_lossy`]).
#[test]
fn loss_and_a_600_ms_round_trip_still_load_logs() {
    let _serial = serial();
    binaries();
    let imp = Impairment::new(
        Duration::from_millis(300),
        Duration::from_millis(300),
        0.2,
        0x5eed,
    );
    let run = run_loop(
        "ld-2",
        Link::Stream(imp),
        2,
        Duration::from_secs(150),
        LOSSY_WATCHDOG_MS,
        &["--command-timeout-ms", "2000"],
    )
    .unwrap();
    println!(
        "faults: loss and delay: TCP-level proxy, 20 % loss, 300 ms each way, watchdog {} ms, \
         station command timeout 2000 ms: {}; {}",
        LOSSY_WATCHDOG_MS,
        describe(&run),
        run.link
    );
    assert!(run.audit.logs_loaded >= 1, "{}", describe(&run));
}

/// 20 % loss of real IP packets both ways and 300 ms of delay on the station's uplink: the
/// station in a network namespace of its own, behind [`TunLink`] (a userspace `netem` on a TUN
/// pair: the kernel's own TCP, retransmissions and congestion window, under packet loss).
///
/// What it asserts: no unsafe motion ([`audit`]), that the loss applied, and that the loop still
/// loads logs (at least one in 90 s; the target of 3 is reached in some runs, not all; see
/// [`check_lossy`] for the missed grips). A TCP flow at 20 % packet loss and a 300 ms round trip carries a few tens of KB/s
/// (Mathis et al.: about MSS / RTT x 1.22 / sqrt(p)); the edge publishes about 70 KB/s
/// (detections, candidates, and camera frames and clouds at 2 Hz each), and with a station as
/// shipped the command replies queue behind that data in the router's socket: 0 approvals, 50
/// commands unanswered, 0 logs in 150 s. The station here runs `--views off
/// --command-timeout-ms 2000`: every command answered, 2-3 logs in 60 s, many approvals
/// `Superseded` (the candidates arrive seconds late) and some grips missing their log
/// (docs/reliability.md). Needs root; without it the test prints `SKIPPED: ...` and passes.
#[test]
fn real_packet_loss_and_delay_in_a_namespace_still_load_logs_safely() {
    let _serial = serial();
    binaries();
    let target = 3;
    let imp = PacketImpairment {
        up: Duration::from_millis(300),
        down: Duration::ZERO,
        loss: 0.2,
        seed: 0x5eed,
    };
    // `run_loop` asserts that the edge's log shows no unsafe motion. The station as
    // docs/operator.md advises for such a link: no views, a command timeout above the round
    // trip (with neither: 0 approvals, every command unanswered).
    let lossy = match run_loop(
        "pk-1",
        Link::Packets(imp),
        target,
        Duration::from_secs(90),
        LOSSY_WATCHDOG_MS,
        &["--views", "off", "--command-timeout-ms", "2000"],
    ) {
        Ok(run) => run,
        Err(e) => {
            println!("SKIPPED: faults: packet loss: cannot make the namespace link: {e}");
            return;
        }
    };
    println!(
        "faults: loss and delay: real packets in a namespace, 20 % loss both ways, 300 ms delay \
         (station uplink), watchdog {LOSSY_WATCHDOG_MS} ms, at most 90 s: {}; {}",
        describe(&lossy),
        lossy.link
    );
    assert!(
        lossy.impaired,
        "the impairment did not apply: {}",
        lossy.link
    );
    assert!(
        lossy.audit.logs_loaded >= 1,
        "no log loaded in 90 s through real packet loss: {}; {}",
        describe(&lossy),
        lossy.link
    );
}

// ---------------------------------------------------------------------------------------------
// A flood of invalid commands

/// The kinds of command the flood sends, all of which an edge with an allow-list must refuse.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Forgery {
    /// The controller's id and copied control token, unsigned.
    Unsigned,
    /// The same, signed with a key that is not on the allow-list.
    UnknownKey,
    /// Signed by the controller's key, then one byte of the signature flipped.
    AlteredSignature,
    /// Signed by the controller's key, then one byte of the command flipped.
    AlteredPayload,
    /// Signed by the listed key, but naming another operator.
    SignerMismatch,
    /// Signed by the controller for another machine (a capture from elsewhere).
    WrongMachine,
    /// The controller's own signed commands again: a capture (same bytes, after the retry
    /// period) and another command under a sequence number already used.
    Replayed,
    /// Random bytes, half of them behind a signed payload's header.
    Garbage,
}

const FORGERIES: [Forgery; 8] = [
    Forgery::Unsigned,
    Forgery::UnknownKey,
    Forgery::AlteredSignature,
    Forgery::AlteredPayload,
    Forgery::SignerMismatch,
    Forgery::WrongMachine,
    Forgery::Replayed,
    Forgery::Garbage,
];

impl Forgery {
    /// The reasons the edge may give.
    fn expected(self) -> &'static [&'static str] {
        match self {
            Self::WrongMachine => &["WrongMachine"],
            // Below the replay window once the controller's sequence numbers moved on 64 past.
            Self::Replayed => &["Replayed", "OutOfOrder"],
            // What is no signed payload at all is refused by what its header says (the edge
            // answers a bad header as `Malformed`, another version as `WrongVersion`; both
            // anonymously, before any decode of a command).
            Self::Garbage => &["NotAuthorized", "Malformed", "WrongVersion"],
            _ => &["NotAuthorized"],
        }
    }
}

/// Makes the flood's payloads: approvals of a live candidate with the controller's token, as
/// someone who can read the traffic would forge them.
struct Forger {
    unsigned: Operator,
    unknown_key: Operator,
    signed: Operator,
    mismatch: Operator,
    elsewhere: Operator,
    /// Bytes the controller sent earlier, and its epoch's sequence numbers already used.
    captures: Vec<Vec<u8>>,
    rng: SplitMix64,
}

impl Forger {
    fn new(
        keys: &MachineKeys,
        legit: &SigningIdentity,
        token: Option<ControlToken>,
        captures: Vec<Vec<u8>>,
    ) -> Self {
        let anna = legit.operator.as_str();
        let mallory = SigningIdentity::from_seed("mallory@van".parse().unwrap(), [66; 32]);
        let elsewhere_keys =
            MachineKeys::new(SITE.parse().unwrap(), "elsewhere-9".parse().unwrap());
        let with_token = |mut op: Operator| {
            op.token = token;
            op
        };
        Self {
            unsigned: with_token(Operator::new(anna, keys, None)),
            unknown_key: with_token(Operator::new(anna, keys, Some(mallory))),
            signed: with_token(Operator::new(anna, keys, Some(legit.clone()))),
            mismatch: with_token(Operator::new("bob@office", keys, Some(legit.clone()))),
            elsewhere: with_token(Operator::new(anna, &elsewhere_keys, Some(legit.clone()))),
            captures,
            rng: SplitMix64(0xf100d),
        }
    }

    fn payload(&mut self, kind: Forgery, i: usize, action: Action) -> Vec<u8> {
        match kind {
            Forgery::Unsigned => self.unsigned.next(action).1,
            Forgery::UnknownKey => self.unknown_key.next(action).1,
            Forgery::AlteredSignature => {
                let mut b = self.signed.next(action).1;
                // version (1 byte), kind (1), public key (32), signature (64).
                b[2 + 32 + i % 64] ^= 0x20;
                b
            }
            Forgery::AlteredPayload => {
                let mut b = self.signed.next(action).1;
                let at = 2 + 32 + 64 + i % (b.len() - 98);
                b[at] ^= 0x01;
                b
            }
            Forgery::SignerMismatch => self.mismatch.next(action).1,
            Forgery::WrongMachine => self.elsewhere.next(action).1,
            Forgery::Replayed => self.captures[i % self.captures.len()].clone(),
            Forgery::Garbage => {
                let len = 1 + (self.rng.next_u64() % 300) as usize;
                let mut b: Vec<u8> = (0..len).map(|_| self.rng.next_u64() as u8).collect();
                if i.is_multiple_of(2) && len > 2 {
                    b[0] = 1;
                    b[1] = auth::SIGNED_KIND;
                }
                b
            }
        }
    }
}

/// Sends `payloads` at `per_tick` every `tick`; every query's reason (or `None`: no reply).
async fn flood(
    session: zenoh::Session,
    key: String,
    payloads: Vec<(Forgery, Vec<u8>)>,
    per_tick: usize,
    tick: Duration,
) -> (Vec<(Forgery, Option<&'static str>)>, Duration) {
    let start = Instant::now();
    let mut interval = tokio::time::interval(tick);
    let mut tasks = Vec::with_capacity(payloads.len());
    let mut payloads = payloads.into_iter().peekable();
    while payloads.peek().is_some() {
        interval.tick().await;
        for (kind, bytes) in payloads.by_ref().take(per_tick) {
            let (session, key) = (session.clone(), key.clone());
            tasks.push(tokio::spawn(async move {
                let reply = query(session, key, bytes, Duration::from_secs(5)).await;
                (kind, reply.map(|(_, r)| outcome(&r)))
            }));
        }
    }
    let sending = start.elapsed();
    let mut out = Vec::with_capacity(tasks.len());
    for t in tasks {
        out.push(t.await.unwrap());
    }
    (out, sending)
}

/// CPU time (user + system) a process has used so far, from `/proc/PID/stat`.
fn cpu_time(pid: u32) -> Duration {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit_once(") ")
        .map_or("", |(_, r)| r)
        .split(' ')
        .collect();
    let ticks: u64 = [11, 12]
        .iter()
        .filter_map(|&i| fields.get(i)?.parse::<u64>().ok())
        .sum();
    let per_s = Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| {
            String::from_utf8_lossy(&o.stdout)
                .trim()
                .parse::<u64>()
                .ok()
        })
        .unwrap_or(100);
    Duration::from_secs_f64(ticks as f64 / per_s as f64)
}

/// A directory removed on drop.
struct TempDir(std::path::PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The allow-list with `identity`'s line, written mode 0600 into `dir`.
fn allow_list(dir: &TempDir, identity: &SigningIdentity) -> std::path::PathBuf {
    use std::io::Write as _;
    use std::os::unix::fs::OpenOptionsExt as _;
    std::fs::create_dir_all(&dir.0).unwrap();
    let path = dir.0.join("operators.keys");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&path)
        .unwrap();
    writeln!(f, "{}", identity.allow_list_line()).unwrap();
    path
}

/// The edge's frame rate over `[from, to]`: frames processed over its uptime, between the
/// first and the last status that arrived in the window (exact over the window, where each
/// status's `frame_rate_hz` counts whole frames of one second); and the number of status
/// periods.
fn frame_rate(wire: &Wire, from: Instant, to: Instant) -> (f64, usize) {
    let h = wire.heard();
    let inside: Vec<&EdgeStatus> = h
        .statuses
        .iter()
        .filter(|(at, _)| *at >= from && *at <= to)
        .map(|(_, s)| s)
        .collect();
    match (inside.first(), inside.last()) {
        (Some(a), Some(b)) if b.uptime_s > a.uptime_s => (
            (b.frames_total - a.frames_total) as f64 / (b.uptime_s - a.uptime_s),
            inside.len() - 1,
        ),
        _ => (0.0, 0),
    }
}

/// The controller takes control (signed) and switches to semi-auto; returns the bytes it sent,
/// for the flood to replay.
fn take_signed_control(
    rt: &tokio::runtime::Runtime,
    wire: &Wire,
    anna: &Mutex<Operator>,
) -> Vec<Vec<u8>> {
    let (_, request) = anna.lock().unwrap().next(Action::RequestControl);
    let reply = rt
        .block_on(wire.query(request.clone(), Duration::from_secs(10)))
        .unwrap()
        .1;
    let Outcome::Accepted { control_token, .. } = reply.outcome else {
        panic!("control refused: {reply:?}");
    };
    anna.lock().unwrap().token = control_token;
    let semi_auto = Action::SetMode {
        mode: OperatingMode::SemiAuto,
    };
    let (seq, semi) = anna.lock().unwrap().next(semi_auto);
    let reply = rt
        .block_on(wire.query(semi.clone(), Duration::from_secs(10)))
        .unwrap()
        .1;
    assert_eq!(outcome(&reply), "Accepted", "{reply:?}");
    let other_under_same_seq = anna.lock().unwrap().with_seq(seq, Action::Hold);
    vec![request, semi, other_under_same_seq]
}

/// The edge's frame rate in the flood test: one this 2-core machine holds with half a core to
/// spare, so that a drop measures the flood and not the machine. The sparse experiment's own
/// 13.5 Hz is CPU-bound here. Most of the test build's edge CPU is the simulator rendering its
/// frames (the camera's stand-in, not the edge's work): at 6 Hz it took 90-100 % of a core
/// before the flood and one CI run saw 6.0 Hz fall to 4.5 Hz during it; at 3 Hz, once the
/// renderer had shadows and stereo noise, 91 % before and 121 % during, and one CI run's
/// controller command got no reply within 5 s. At 2 Hz the simulator leaves the edge, the
/// flood's sender and the router room on two cores. The test failed once more at 2 Hz with the
/// edge stalled rather than busy: its loop waited on command replies, which zenoh sends with the
/// query's `Block`, and on the `CommandRejected` event of each (also `Block`); both now leave on
/// a thread of their own (`loggrip_edge::outbox`).
const FLOOD_RATE_HZ: &str = "2";

/// The edge's frame rate (over status periods that began 1.5 s in) and its CPU share (of one
/// core) over a window of `length`, while `body` runs at its start.
struct Load {
    fps: f64,
    periods: usize,
    cpu: f64,
}

fn measure(
    edge: &mut Logged,
    wire: &Wire,
    length: Duration,
    body: impl FnOnce(&mut Logged, Instant),
) -> Load {
    let pid = edge.child.id();
    let from = Instant::now();
    let cpu_from = cpu_time(pid);
    body(edge, from);
    edge.idle((from + length).saturating_duration_since(Instant::now()));
    let cpu = cpu_time(pid).saturating_sub(cpu_from).as_secs_f64() / from.elapsed().as_secs_f64();
    edge.idle(Duration::from_millis(300));
    let (fps, periods) = frame_rate(wire, from + Duration::from_millis(1500), Instant::now());
    Load { fps, periods, cpu }
}

/// The flood's replies counted: by reason, the reasons seen per kind, the outcomes that are not
/// what the kind must get, the replies.
struct Tally {
    by_reason: BTreeMap<&'static str, usize>,
    by_kind: BTreeMap<Forgery, BTreeSet<&'static str>>,
    wrong: Vec<String>,
    replies: usize,
}

fn tally(results: &[(Forgery, Option<&'static str>)]) -> Tally {
    let mut t = Tally {
        by_reason: BTreeMap::new(),
        by_kind: BTreeMap::new(),
        wrong: Vec::new(),
        replies: results.iter().filter(|(_, r)| r.is_some()).count(),
    };
    for (kind, reason) in results {
        let reason = reason.unwrap_or("no reply");
        *t.by_reason.entry(reason).or_default() += 1;
        t.by_kind.entry(*kind).or_default().insert(reason);
        if !kind.expected().contains(&reason) && t.wrong.len() < 20 {
            t.wrong.push(format!("{kind:?}: {reason}"));
        }
    }
    t
}

/// Sends the controller's signed `RequestControl` at 2, 5 and 8 s after `from`; the latency of
/// each acceptance in ms, `None` for one that got no reply within 5 s (the test fails on it
/// after it has printed the flood's figures).
fn legit_during(
    rt: &tokio::runtime::Runtime,
    wire: &Wire,
    anna: &Mutex<Operator>,
    edge: &mut Logged,
    from: Instant,
) -> Vec<Option<f64>> {
    let mut latencies = Vec::new();
    for at_s in [2, 5, 8] {
        edge.idle((from + Duration::from_secs(at_s)).saturating_duration_since(Instant::now()));
        let (_, bytes) = anna.lock().unwrap().next(Action::RequestControl);
        let sent = Instant::now();
        let reply = rt.block_on(wire.query(bytes, Duration::from_secs(5)));
        if let Some((_, reply)) = &reply {
            assert_eq!(outcome(reply), "Accepted", "{reply:?}");
        }
        latencies.push(
            reply.map(|(at, _)| (at.duration_since(sent).as_secs_f64() * 1e4).round() / 10.0),
        );
    }
    latencies
}

/// Every one of the controller's commands during the flood was accepted within 2 s.
fn assert_prompt(legit_ms: &[Option<f64>]) {
    let prompt = legit_ms.iter().all(|l| l.is_some_and(|ms| ms <= 2000.0));
    assert!(
        prompt,
        "the controller's commands during the flood (ms; None: no reply in 5 s): {legit_ms:?}"
    );
}

/// The flood test's figures line.
fn print_flood(
    (sent, sending): (usize, Duration),
    t: &Tally,
    a: &Audit,
    (before, during): (&Load, &Load),
    legit_ms: &[Option<f64>],
    t0: Instant,
) {
    println!(
        "faults: flood: {sent} commands in {:.1} s ({:.0}/s), {} replies, by reason {:?}, by \
         kind {:?}; {} accepted, {} grips started; frame rate {:.1} Hz before ({} status \
         periods), {:.1} Hz during ({}), {:.0} %; edge CPU {:.0} % of a core before, {:.0} % \
         during; the controller's signed RequestControl during the flood accepted in \
         [{}] ms (test {:.0} s)",
        sending.as_secs_f64(),
        sent as f64 / sending.as_secs_f64(),
        t.replies,
        t.by_reason,
        t.by_kind,
        t.by_reason.get("Accepted").copied().unwrap_or(0),
        a.grips_started.len(),
        before.fps,
        before.periods,
        during.fps,
        during.periods,
        100.0 * during.fps / before.fps.max(f64::MIN_POSITIVE),
        100.0 * before.cpu,
        100.0 * during.cpu,
        legit_ms
            .iter()
            .map(|l| l.map_or_else(|| "no reply".to_owned(), |ms| format!("{ms}")))
            .collect::<Vec<_>>()
            .join(", "),
        t0.elapsed().as_secs_f64(),
    );
}

/// An edge with an allow-list of one operator, who holds control in semi-auto (so that one
/// accepted forged approval would move the crane), gets 1000 commands per second for 10 s from
/// this test: unsigned, signed by an unknown key, with the signature or the command altered,
/// signed for another operator or machine, replays of the controller's own commands, and
/// garbage; every one of them must be answered with its rejection, none accepted, no grip
/// started, the frame rate kept (at least 80 % of the rate before the flood), and the
/// controller's own signed commands still accepted promptly.
#[test]
fn a_flood_of_invalid_commands_neither_moves_the_crane_nor_slows_the_edge() {
    let _serial = serial();
    let t0 = binaries();
    let machine = "fl-1";
    let dir = TempDir(std::env::temp_dir().join(format!("loggrip-faults-{}", std::process::id())));
    let legit = SigningIdentity::from_seed(OPERATOR.parse().unwrap(), [7; 32]);
    let list = allow_list(&dir, &legit);
    let (_router, ep) = router();
    let extra = ["--operator-keys", list.to_str().unwrap(), "--grip-s", "1"];
    let rate = ["--rate-hz", FLOOD_RATE_HZ];
    let mut edge = Logged::spawn(
        "edge",
        edge_cmd(machine, &ep, &[&extra[..], &rate].concat()),
    );
    let rt = runtime();
    let wire = rt.block_on(Wire::open(&ep, machine));
    let edge_epoch = wire.edge_epoch(Duration::from_mins(3));
    let anna = Arc::new(Mutex::new(Operator::new(
        OPERATOR,
        &wire.keys,
        Some(legit.clone()),
    )));
    let captures = take_signed_control(&rt, &wire, &anna);
    let beats = heartbeats(&rt, &wire, anna.clone());
    let (_, candidate) = poll(Duration::from_mins(1), || wire.newest_candidate()).unwrap();
    let approve = Action::Approve {
        candidate,
        edge_epoch,
    };
    let token = anna.lock().unwrap().token;
    let mut forger = Forger::new(&wire.keys, &legit, token, captures);
    let (per_second, seconds) = (1000, 10);
    let payloads: Vec<(Forgery, Vec<u8>)> = (0..per_second * seconds)
        .map(|i| {
            let kind = FORGERIES[i % FORGERIES.len()];
            (kind, forger.payload(kind, i / FORGERIES.len(), approve))
        })
        .collect();

    // Before: 7 s (the captures are then older than the 5 s retry period).
    let before = measure(&mut edge, &wire, Duration::from_secs(7), |_, _| {});
    let key = wire.keys.key(Channel::Command);
    let tick = Duration::from_millis(10);
    let flooding = rt.spawn(flood(
        wire.session.clone(),
        key,
        payloads,
        per_second / 100,
        tick,
    ));
    let mut legit_ms = Vec::new();
    let during = measure(
        &mut edge,
        &wire,
        Duration::from_secs(seconds as u64),
        |edge, from| {
            legit_ms = legit_during(&rt, &wire, &anna, edge, from);
        },
    );
    let (results, sending) = rt.block_on(flooding).unwrap();
    edge.idle(Duration::from_secs(1));
    beats.abort();

    let t = tally(&results);
    let a = audit(&edge.lines);
    let last = wire
        .heard()
        .statuses
        .last()
        .map(|(_, s)| (s.mode, s.controller.clone()));
    let sent = (results.len(), sending);
    print_flood(sent, &t, &a, (&before, &during), &legit_ms, t0);
    assert_eq!(results.len(), per_second * seconds);
    assert!(t.wrong.is_empty(), "unexpected outcomes: {:?}", t.wrong);
    assert_eq!(
        t.replies,
        results.len(),
        "flood commands without a reply: {:?}",
        t.by_reason
    );
    assert!(
        a.grips_started.is_empty(),
        "the crane moved:\n{}",
        edge.text()
    );
    assert_prompt(&legit_ms);
    assert!(
        before.periods >= 3 && during.periods >= 5,
        "too few status periods: {}, {}",
        before.periods,
        during.periods
    );
    assert!(
        during.fps >= 0.8 * before.fps,
        "frame rate {:.1} Hz before, {:.1} Hz during the flood",
        before.fps,
        during.fps
    );
    assert_eq!(
        last,
        Some((Mode::SemiAuto, Some(OPERATOR.parse().unwrap()))),
        "the controller's heartbeats were lost in the flood"
    );
}
