//! Load (issue 9): one operator station and 50 simulated machines at 15 Hz (`loggrip-loadgen`,
//! replaying what a real edge published on `sim:sparse`), all through a site router on
//! loopback. The station must receive every candidate message of every machine (its own
//! `/metrics`: `loggrip_received_messages_total{key="candidates"}` against what the generator
//! sent); its CPU and memory are sampled from `/proc` every second and reported.
//!
//! `LOGGRIP_LOAD_S` sets the length (default 25 s); docs/load.md has the 10-minute run, the
//! method and the figures. Other knobs: `LOGGRIP_LOAD_MACHINES` (50), `LOGGRIP_LOAD_HZ` (15),
//! `LOGGRIP_LOAD_VIEWS=1` (camera frames and clouds at 2 Hz too), `LOGGRIP_LOAD_RECORD=1`
//! (the station writes Rerun recordings of every machine; it does not by default),
//! `LOGGRIP_LOAD_ROUTER=zenoh-default` (a router with zenoh's default queue: it drops),
//! `LOGGRIP_LOAD_MAX_RSS_MIB` (the station's memory bound, 256).

// Helpers of this test binary unwrap like the tests themselves.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::io::{Read as _, Write as _};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use loggrip_tests::{bin, endpoint, free_port};

const LOADGEN: &str = env!("CARGO_BIN_EXE_loggrip-loadgen");

/// With `LOGGRIP_LOAD_ROUTER=zenoh-default`: a router with zenoh's own transmission queue (2
/// batches per priority; a droppable message dropped when none is free within 1 ms), as
/// before `loggrip-operator router` set its site-router queue (16 batches for the candidates'
/// priority, 10 ms of wait; `operator/src/router.rs`, `SITE_ROUTER_QUEUE`). One router link to
/// the station carries the candidates of all machines, express (one batch each) and droppable:
/// with zenoh's defaults a busy 2-core machine dropped 0.2-0.4 % of them (docs/load.md).
const ZENOH_DEFAULT_ROUTER_CONFIG: &str = r#"{
  mode: "router",
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
}
"#;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn env_flag(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| v == "1")
}

/// A child process, killed when dropped.
struct Child {
    name: &'static str,
    child: std::process::Child,
}

impl Child {
    /// Starts `cmd` with stdout and stderr into files of `dir` named after `name`.
    fn spawn(name: &'static str, mut cmd: Command, dir: &Path) -> Self {
        let file = |ext: &str| std::fs::File::create(dir.join(format!("{name}.{ext}"))).unwrap();
        cmd.stdin(Stdio::null())
            .stdout(file("stdout"))
            .stderr(file("stderr"))
            .env("RUST_LOG", "info,zenoh=warn,zenoh_transport=warn");
        let child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        Self { name, child }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().unwrap()
    }

    /// Waits at most `limit` for the exit; panics (after killing it) if it takes longer.
    fn wait(&mut self, limit: Duration) -> std::process::ExitStatus {
        let start = Instant::now();
        loop {
            if let Some(status) = self.exited() {
                return status;
            }
            if start.elapsed() > limit {
                let _ = self.child.kill();
                panic!("{} ran past {limit:?}", self.name);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn read(dir: &Path, name: &str) -> String {
    std::fs::read_to_string(dir.join(name)).unwrap_or_default()
}

/// `GET path` on 127.0.0.1:port: status code and body; `None` if nothing listens yet.
fn http_get(port: u16, path: &str) -> Option<(u16, String)> {
    let mut stream = TcpStream::connect(("127.0.0.1", port)).ok()?;
    stream
        .set_read_timeout(Some(Duration::from_secs(10)))
        .ok()?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw).ok()?;
    let text = String::from_utf8(raw).ok()?;
    let (head, body) = text.split_once("\r\n\r\n")?;
    let status = head.split(' ').nth(1)?.parse().ok()?;
    let chunked = head
        .lines()
        .any(|l| l.eq_ignore_ascii_case("transfer-encoding: chunked"));
    Some((
        status,
        if chunked {
            dechunk(body)?
        } else {
            body.to_owned()
        },
    ))
}

/// The body of a chunked HTTP/1.1 response.
fn dechunk(mut body: &str) -> Option<String> {
    let mut out = String::new();
    loop {
        let (size, rest) = body.split_once("\r\n")?;
        let size = usize::from_str_radix(size.trim(), 16).ok()?;
        if size == 0 {
            return Some(out);
        }
        out.push_str(rest.get(..size)?);
        body = rest.get(size + 2..)?;
    }
}

/// The samples of one metric family: labels (as written) to value.
fn family(metrics: &str, name: &str) -> BTreeMap<String, f64> {
    metrics
        .lines()
        .filter_map(|l| {
            let rest = l.strip_prefix(name)?.strip_prefix('{')?;
            let (labels, value) = rest.rsplit_once("} ")?;
            Some((labels.to_owned(), value.trim().parse().ok()?))
        })
        .collect()
}

/// One reading of a process's `/proc`: CPU ticks (user + system), resident and peak memory.
#[derive(Clone, Copy, Debug)]
struct Reading {
    at_s: f64,
    cpu_ticks: u64,
    rss_kib: u64,
    hwm_kib: u64,
}

fn reading(pid: u32, at_s: f64) -> Option<Reading> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let fields: Vec<&str> = stat.rsplit_once(") ")?.1.split_whitespace().collect();
    let cpu_ticks = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kib = |key: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(key))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    Some(Reading {
        at_s,
        cpu_ticks,
        rss_kib: kib("VmRSS:")?,
        hwm_kib: kib("VmHWM:")?,
    })
}

fn clock_ticks_per_s() -> f64 {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok()?.trim().parse().ok())
        .unwrap_or(100.0)
}

fn mib(kib: u64) -> f64 {
    kib as f64 / 1024.0
}

/// What the readings of one process during the load say.
#[derive(Debug)]
struct Usage {
    cpu_percent: f64,
    rss_start_mib: f64,
    rss_median_mib: f64,
    rss_max_mib: f64,
    rss_end_mib: f64,
    /// Least-squares slope of the resident memory over the second half of the load.
    rss_slope_mib_per_min: f64,
}

/// `before`: the last reading before the load; `during`: the readings of the load, in order;
/// `after`: the last reading, after it.
fn usage(before: Reading, during: &[Reading], after: Reading, hz: f64) -> Usage {
    let last = during.last().copied().unwrap_or(after);
    let seconds = (last.at_s - before.at_s).max(f64::EPSILON);
    let cpu_percent = 100.0 * (last.cpu_ticks - before.cpu_ticks) as f64 / hz / seconds;
    let mut rss: Vec<u64> = during.iter().map(|r| r.rss_kib).collect();
    rss.sort_unstable();
    let median = rss.get(rss.len() / 2).copied().unwrap_or(before.rss_kib);
    let half = before.at_s + (last.at_s - before.at_s) / 2.0;
    let second: Vec<(f64, f64)> = during
        .iter()
        .filter(|r| r.at_s >= half)
        .map(|r| (r.at_s / 60.0, mib(r.rss_kib)))
        .collect();
    Usage {
        cpu_percent,
        rss_start_mib: mib(before.rss_kib),
        rss_median_mib: mib(median),
        rss_max_mib: mib(after.hwm_kib),
        rss_end_mib: mib(after.rss_kib),
        rss_slope_mib_per_min: slope(&second),
    }
}

fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    if n < 2.0 {
        return 0.0;
    }
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    if sxx > 0.0 { sxy / sxx } else { 0.0 }
}

/// How the run is set up, from the environment.
struct Setup {
    machines: usize,
    rate_hz: f64,
    seconds: f64,
    views: bool,
    record: bool,
    default_router: bool,
    max_rss_mib: f64,
}

impl Setup {
    fn from_env() -> Self {
        Self {
            machines: env_or("LOGGRIP_LOAD_MACHINES", 50),
            rate_hz: env_or("LOGGRIP_LOAD_HZ", 15.0),
            seconds: env_or("LOGGRIP_LOAD_S", 25.0),
            views: env_flag("LOGGRIP_LOAD_VIEWS"),
            record: env_flag("LOGGRIP_LOAD_RECORD"),
            default_router: std::env::var("LOGGRIP_LOAD_ROUTER")
                .is_ok_and(|v| v == "zenoh-default"),
            max_rss_mib: env_or("LOGGRIP_LOAD_MAX_RSS_MIB", 256.0),
        }
    }
}

/// A fresh directory for the run's files (messages, logs, recordings).
fn run_dir() -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    let dir = std::env::temp_dir().join(format!("loggrip-load-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Captures the messages of one edge run on `sim:sparse` (60 frames) into `dir/messages.bin`.
fn capture(dir: &Path) -> PathBuf {
    let messages = dir.join("messages.bin");
    let mut cmd = Command::new(LOADGEN);
    cmd.args(["capture", "--capture-frames", "60", "--edge"])
        .arg(bin("loggrip-edge"))
        .arg("--out")
        .arg(&messages);
    let status = Child::spawn("capture", cmd, dir).wait(Duration::from_mins(5));
    assert!(
        status.success(),
        "capture failed: {}",
        read(dir, "capture.stderr")
    );
    messages
}

/// The site router, then the station (manual policy, web API on a free port) as its client.
fn router_and_station(setup: &Setup, dir: &Path) -> (Child, Child, String, u16) {
    let ep = endpoint(free_port());
    let mut router = Command::new(bin("loggrip-operator"));
    router.arg("router");
    if setup.default_router {
        std::fs::write(dir.join("router.json5"), ZENOH_DEFAULT_ROUTER_CONFIG).unwrap();
        router.arg("--config").arg(dir.join("router.json5"));
    }
    router.args(["--listen", &ep]);
    let router = Child::spawn("router", router, dir);
    std::thread::sleep(Duration::from_millis(800));
    let http = free_port();
    let mut station = Command::new(bin("loggrip-operator"));
    station.args([
        "run",
        "--site",
        "load",
        "--machine",
        "station",
        "--policy",
        "manual",
    ]);
    station.args(["--operator", "load@test", "--json"]);
    station.args(["--http", &format!("127.0.0.1:{http}")]);
    station.args(["--mode", "client", "--connect", &ep]);
    if setup.record {
        station.arg("--recordings").arg(dir.join("recordings"));
    }
    let mut station = Child::spawn("station", station, dir);
    let start = Instant::now();
    while http_get(http, "/healthz").is_none() {
        assert!(
            station.exited().is_none(),
            "{}",
            read(dir, "station.stderr")
        );
        assert!(start.elapsed() < Duration::from_mins(1), "no web API");
        std::thread::sleep(Duration::from_millis(100));
    }
    (router, station, ep, http)
}

/// Readings of the station, the generator and the router, once a second while the generator
/// runs; returns the station's and the generator's readings during the load, and the
/// station's and router's last readings before it.
struct Watch {
    station: Vec<Reading>,
    loadgen: Vec<Reading>,
    router: Vec<Reading>,
    before: (Reading, Reading),
}

fn watch(station: u32, router: u32, loadgen: &mut Child, limit: Duration) -> Watch {
    let t0 = Instant::now();
    let now = || t0.elapsed().as_secs_f64();
    let before = (
        reading(station, now()).unwrap(),
        reading(router, now()).unwrap(),
    );
    let mut w = Watch {
        station: Vec::new(),
        loadgen: Vec::new(),
        router: Vec::new(),
        before,
    };
    let mut next = Instant::now();
    while loadgen.exited().is_none() {
        assert!(
            t0.elapsed() < limit,
            "the load generator ran past {limit:?}"
        );
        next += Duration::from_secs(1);
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        if let Some(r) = reading(loadgen.pid(), now()) {
            w.loadgen.push(r);
        }
        w.station
            .push(reading(station, now()).expect("the station died"));
        w.router
            .push(reading(router, now()).expect("the router died"));
    }
    w
}

/// Per machine: (candidate messages sent, received by the station).
fn reception(report: &serde_json::Value, metrics: &str) -> BTreeMap<String, (u64, u64)> {
    let received = family(metrics, "loggrip_received_messages_total");
    report["per_machine"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            let machine = m["machine"].as_str().unwrap().to_owned();
            let labels = format!("site=\"load\",machine=\"{machine}\",key=\"candidates\"");
            let got = received.get(&labels).copied().unwrap_or(0.0) as u64;
            (machine, (m["candidates_messages"].as_u64().unwrap(), got))
        })
        .collect()
}

fn start_loadgen(setup: &Setup, messages: &Path, ep: &str, dir: &Path) -> Child {
    let mut cmd = Command::new(LOADGEN);
    cmd.arg("run").arg("--messages").arg(messages);
    cmd.args(["--machines", &setup.machines.to_string()]);
    cmd.args(["--rate-hz", &setup.rate_hz.to_string()]);
    cmd.args(["--duration-s", &setup.seconds.to_string()]);
    cmd.args([
        "--site",
        "load",
        "--json",
        "--mode",
        "client",
        "--connect",
        ep,
    ]);
    if setup.views {
        cmd.args(["--camera-hz", "2", "--cloud-hz", "2"]);
    }
    Child::spawn("loadgen", cmd, dir)
}

/// Stops the station with Ctrl-C (SIGINT) and returns its JSON summary.
fn stop_station(station: &mut Child, dir: &Path) -> serde_json::Value {
    let _ = Command::new("kill")
        .args(["-INT", &station.pid().to_string()])
        .status();
    let status = station.wait(Duration::from_secs(30));
    assert!(status.success(), "{}", read(dir, "station.stderr"));
    serde_json::from_str(read(dir, "station.stdout").trim()).unwrap()
}

#[test]
fn one_station_takes_fifty_machines_at_fifteen_hz() {
    let setup = Setup::from_env();
    let dir = run_dir();
    let messages = capture(&dir);
    let (mut router, mut station, ep, http) = router_and_station(&setup, &dir);
    std::thread::sleep(Duration::from_secs(2));
    let mut loadgen = start_loadgen(&setup, &messages, &ep, &dir);
    let limit = Duration::from_secs_f64(setup.seconds + 120.0);
    let w = watch(station.pid(), router.pid(), &mut loadgen, limit);
    let status = loadgen.wait(Duration::from_secs(1));
    assert!(status.success(), "{}", read(&dir, "loadgen.stderr"));
    std::thread::sleep(Duration::from_millis(1500));
    let after = reading(station.pid(), w.station.last().unwrap().at_s + 1.5).unwrap();
    let (code, metrics) = http_get(http, "/metrics").unwrap();
    assert_eq!(code, 200, "{metrics}");
    let report: serde_json::Value = serde_json::from_str(read(&dir, "loadgen.stdout").trim())
        .unwrap_or_else(|e| panic!("loadgen report: {e}: {}", read(&dir, "loadgen.stderr")));
    let summary = stop_station(&mut station, &dir);
    assert!(router.exited().is_none(), "{}", read(&dir, "router.stderr"));
    check(&setup, &w, after, &report, &metrics, &summary);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Prints the figures and checks them.
fn check(
    setup: &Setup,
    w: &Watch,
    after: Reading,
    report: &serde_json::Value,
    metrics: &str,
    summary: &serde_json::Value,
) {
    let hz = clock_ticks_per_s();
    let rx = reception(report, metrics);
    let sent: u64 = rx.values().map(|v| v.0).sum();
    let received: u64 = rx.values().map(|v| v.1).sum();
    let short: Vec<String> = rx
        .iter()
        .filter(|(_, (s, r))| s != r)
        .map(|(m, (s, r))| format!("{m}: sent {s}, received {r}"))
        .collect();
    let op = usage(w.before.0, &w.station, after, hz);
    let router_end = w.router.last().copied().unwrap_or(w.before.1);
    let router = usage(w.before.1, &w.router, router_end, hz);
    let gen_cpu = report["cpu_percent_of_core"].as_f64().unwrap_or(f64::NAN);
    let totals = &report["totals"];
    println!(
        "load: {} machines x {} Hz for {} s: sent {sent} candidate messages, received {received}, dropped {}; \
         operator CPU {:.1}% of a core, RSS start/median/max/end {:.1}/{:.1}/{:.1}/{:.1} MiB, \
         RSS slope over the second half {:+.2} MiB/min; loadgen CPU {gen_cpu:.1}% of a core, \
         late ticks {}, missed ticks {}; router CPU {:.1}%, RSS max {:.1} MiB",
        setup.machines,
        setup.rate_hz,
        setup.seconds,
        sent.saturating_sub(received),
        op.cpu_percent,
        op.rss_start_mib,
        op.rss_median_mib,
        op.rss_max_mib,
        op.rss_end_mib,
        op.rss_slope_mib_per_min,
        totals["ticks_late"],
        totals["ticks_missed"],
        router.cpu_percent,
        router.rss_max_mib,
    );
    let latency = family(metrics, "loggrip_candidate_latency_seconds_bucket");
    println!(
        "load: candidate latency (loadgen stamp to station arrival): {}",
        latency_quantiles(&latency)
    );
    println!("load: station summary {summary}");
    println!("load: loadgen totals {totals}");
    let w_loadgen_rss = w.loadgen.iter().map(|r| r.hwm_kib).max().unwrap_or(0);
    println!("load: loadgen peak RSS {:.1} MiB", mib(w_loadgen_rss));
    assert!(short.is_empty(), "candidates lost:\n{}", short.join("\n"));
    let expected = setup.machines as f64 * setup.rate_hz * setup.seconds;
    assert!(
        sent as f64 >= 0.9 * expected,
        "the generator sent only {sent} of {expected} candidate messages"
    );
    for (labels, n) in family(metrics, "loggrip_samples_refused_total") {
        assert!(n == 0.0, "the station refused samples: {labels} {n}");
    }
    assert!(
        op.rss_max_mib < setup.max_rss_mib,
        "the station's peak RSS {:.1} MiB is over {} MiB",
        op.rss_max_mib,
        setup.max_rss_mib
    );
    if setup.seconds >= 300.0 {
        assert!(
            op.rss_slope_mib_per_min < 1.0,
            "the station's memory grows {:.2} MiB/min over the second half",
            op.rss_slope_mib_per_min
        );
    }
}

/// Median and p99 of the summed latency histogram (bucket upper bounds), all machines.
fn latency_quantiles(buckets: &BTreeMap<String, f64>) -> String {
    let mut by_le: BTreeMap<String, f64> = BTreeMap::new();
    for (labels, n) in buckets {
        if let Some(le) = labels
            .split("le=\"")
            .nth(1)
            .and_then(|r| r.split('"').next())
        {
            *by_le.entry(le.to_owned()).or_default() += n;
        }
    }
    let mut bounds: Vec<(f64, f64)> = by_le
        .iter()
        .map(|(le, n)| (le.parse().unwrap_or(f64::INFINITY), *n))
        .collect();
    bounds.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total = bounds.last().map_or(0.0, |b| b.1);
    let q = |p: f64| {
        bounds
            .iter()
            .find(|b| b.1 >= p * total)
            .map_or(f64::INFINITY, |b| b.0 * 1000.0)
    };
    format!(
        "median <= {} ms, p99 <= {} ms over {total} messages",
        q(0.5),
        q(0.99)
    )
}
