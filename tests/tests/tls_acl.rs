//! Transport security (issue 9): a site router with mutual TLS and access control, set up with
//! `deploy/pki.sh`, real `loggrip-operator router`, `loggrip-edge run` and `loggrip-operator
//! send` processes on 127.0.0.1, and in-test Zenoh sessions for the forger and the watcher.
//!
//! Positive controls first and last (the station's operator gets its e-stop accepted, the
//! forger's own keys get through), so that the negatives mean something: a client without a
//! certificate, one over plain tcp, one with a certificate from another CA (with the operator's
//! very common name), and one with a valid certificate of the wrong identity (the second edge's)
//! get no command to the edge; the wrong identity cannot publish, serve commands or hold a
//! liveliness token under the first edge's keys either.
//!
//! Needs `openssl` (for `deploy/pki.sh`): without it the test prints `SKIPPED:` and passes.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use loggrip_common::cli::ZenohArgs;
use loggrip_tests::{Proc, bin, free_port};
use zenoh::Wait as _;

const SITE: &str = "site-a";
const EDGE: &str = "forwarder-1";
const OTHER_EDGE: &str = "forwarder-2";
const OPERATOR: &str = "station-1";
const FORGED: &[u8] = b"FORGED-BY-FORWARDER-2";
const CONTROL: &[u8] = b"CONTROL-FROM-FORWARDER-2";
const FORGED_REPLY: &[u8] = b"FORGED-REPLY-FROM-FORWARDER-2";
const FORGED_BY_OPERATOR: &[u8] = b"FORGED-BY-AN-OPERATOR";

fn key(machine: &str, channel: &str) -> String {
    format!("loggrip/{SITE}/{machine}/{channel}")
}

/// A temporary directory, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let dir =
            std::env::temp_dir().join(format!("loggrip-tls-acl-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("create the test's temp dir");
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn openssl_available() -> bool {
    Command::new("openssl")
        .arg("version")
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Runs `deploy/pki.sh --site site-a --out OUT ARGS...`.
fn pki_sh(out: &Path, args: &[&str]) -> Output {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/pki.sh");
    Command::new("bash")
        .arg(&script)
        .args(["--site", SITE, "--out"])
        .arg(out)
        .args(args)
        .output()
        .expect("run deploy/pki.sh")
}

/// Runs `deploy/pki.sh` for site-a into `out`, the router listening on `listen`.
fn pki(out: &Path, listen: &str, edges: &[&str], operators: &[&str]) {
    let mut args = vec!["--listen", listen, "--days", "2"];
    for e in edges {
        args.extend(["--edge", e]);
    }
    for o in operators {
        args.extend(["--operator", o]);
    }
    let done = pki_sh(out, &args);
    assert!(
        done.status.success(),
        "deploy/pki.sh failed:\n{}",
        String::from_utf8_lossy(&done.stderr)
    );
}

/// A client config the PKI did not write: a finite connect timeout, so that a client that
/// cannot connect fails instead of retrying for ever.
fn intruder_config(
    dir: &Path,
    name: &str,
    endpoint: &str,
    root_ca: &Path,
    cert: Option<(&Path, &Path)>,
) -> PathBuf {
    let cert = match cert {
        Some((crt, key)) => format!(
            "enable_mtls: true, connect_certificate: {:?}, connect_private_key: {:?},",
            crt.display().to_string(),
            key.display().to_string()
        ),
        None => "enable_mtls: false,".to_owned(),
    };
    let text = format!(
        "{{ mode: \"client\", listen: {{ endpoints: [] }},
  connect: {{ endpoints: [{endpoint:?}], timeout_ms: 2000, exit_on_failure: true }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{ link: {{ tls: {{ root_ca_certificate: {:?}, {cert} verify_name_on_connect: true }} }} }} }}\n",
        root_ca.display().to_string()
    );
    let file = dir.join(format!("{name}.json5"));
    std::fs::write(&file, text).expect("write an intruder's config");
    file
}

/// A child process whose stderr is collected in the background; killed on drop.
struct Logged {
    child: Child,
    stderr: Arc<Mutex<String>>,
}

impl Logged {
    fn spawn(mut cmd: Command) -> Self {
        use std::io::BufRead as _;
        let mut child = cmd
            .env("RUST_LOG", "info,zenoh=warn,zenoh_transport=warn")
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start a child process");
        let pipe = child.stderr.take().expect("piped stderr");
        let stderr = Arc::new(Mutex::new(String::new()));
        let sink = Arc::clone(&stderr);
        std::thread::Builder::new()
            .name("tls-acl-stderr".into())
            .spawn(move || {
                for line in std::io::BufReader::new(pipe).lines() {
                    let Ok(line) = line else { break };
                    let mut s = sink.lock().expect("stderr buffer");
                    s.push_str(&line);
                    s.push('\n');
                }
            })
            .expect("start the stderr reader");
        Self { child, stderr }
    }

    fn log(&self) -> String {
        self.stderr.lock().expect("stderr buffer").clone()
    }

    /// Whether the process is still running.
    fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }
}

impl Drop for Logged {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Polls `done` every 50 ms until it holds or `limit` passes.
fn poll(limit: Duration, mut done: impl FnMut() -> bool) -> bool {
    let start = Instant::now();
    while start.elapsed() < limit {
        if done() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    done()
}

/// Opens a Zenoh session from `config` the way the binaries do (multicast forced off).
fn session(config: &Path) -> zenoh::Session {
    let args = ZenohArgs {
        config: Some(config.to_path_buf()),
        ..ZenohArgs::default()
    };
    let config = loggrip_net::zenoh_config(&args).expect("a loadable zenoh config");
    zenoh::open(config).wait().expect("open a zenoh session")
}

type Samples = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

/// What the legitimate operator's in-test subscriber received.
fn samples_on(seen: &Samples, key: &str) -> Vec<Vec<u8>> {
    seen.lock()
        .expect("samples")
        .iter()
        .filter(|(k, _)| k == key)
        .map(|(_, p)| p.clone())
        .collect()
}

/// One `loggrip-operator send estop` to forwarder-1 as `operator`, with `config`; its output and
/// how long it took.
fn send_estop(operator: &str, config: &Path, timeout_ms: u32) -> (Output, Duration) {
    let mut cmd = Command::new(bin("loggrip-operator"));
    cmd.args(["send", "estop", "--site", SITE, "--machine", EDGE, "--json"])
        .args([
            "--operator",
            operator,
            "--timeout-ms",
            &timeout_ms.to_string(),
        ])
        .arg("--config")
        .arg(config);
    let start = Instant::now();
    let out = Proc::spawn("loggrip-operator send", cmd).wait_with_deadline(Duration::from_secs(30));
    (out, start.elapsed())
}

fn accepted(out: &Output) -> bool {
    out.status.success() && String::from_utf8_lossy(&out.stdout).contains("Accepted")
}

/// The site's PKI, a rogue CA's, the router and the edge, ready for the cases.
struct Site {
    dir: TempDir,
    port: u16,
    router: Logged,
    edge: Logged,
}

impl Site {
    fn pki(&self) -> PathBuf {
        self.dir.0.join("site")
    }

    fn rogue(&self) -> PathBuf {
        self.dir.0.join("rogue")
    }

    fn config(&self, name: &str) -> PathBuf {
        self.pki().join("zenoh").join(format!("{name}.json5"))
    }

    fn operator_config(&self) -> PathBuf {
        self.config(&format!("operator-{OPERATOR}"))
    }
}

fn start_site() -> Site {
    let dir = TempDir::new();
    let port = free_port();
    let listen = format!("tls/127.0.0.1:{port}");
    let start = Instant::now();
    let site = dir.0.join("site");
    pki(&site, &listen, &[EDGE, OTHER_EDGE], &[OPERATOR]);
    // Another CA, issuing the same common names: its certificates must count for nothing.
    pki(&dir.0.join("rogue"), &listen, &[EDGE], &[OPERATOR]);
    println!("two PKIs in {:?}", start.elapsed());

    let mut router = Command::new(bin("loggrip-operator"));
    router
        .args(["router", "--config"])
        .arg(site.join("zenoh/router.json5"));
    let mut router = Logged::spawn(router);
    let listening = poll(Duration::from_secs(10), || {
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    assert!(
        listening && router.running(),
        "the router does not listen on {listen}:\n{}",
        router.log()
    );

    let mut edge = Command::new(bin("loggrip-edge"));
    edge.args([
        "run",
        "--source",
        "standin",
        "--site",
        SITE,
        "--machine",
        EDGE,
    ])
    .args(["--rate-hz", "10", "--config"])
    .arg(site.join(format!("zenoh/edge-{EDGE}.json5")));
    let mut edge = Logged::spawn(edge);
    let up = poll(Duration::from_secs(20), || edge.log().contains("edge up"));
    assert!(
        up && edge.running(),
        "the edge did not come up:\n{}\nrouter:\n{}",
        edge.log(),
        router.log()
    );
    println!("router and edge up {:?} after start", start.elapsed());
    Site {
        dir,
        port,
        router,
        edge,
    }
}

/// The clients that must not get a command to forwarder-1, all at once: (name, outcome, time).
fn intruders(site: &Site) -> Vec<(&'static str, Output, Duration)> {
    let ca = site.pki().join("ca/ca.crt");
    let tls = format!("tls/127.0.0.1:{}", site.port);
    let tcp = format!("tcp/127.0.0.1:{}", site.port);
    let rogue = site.rogue();
    let rogue_crt = rogue.join(format!("operators/{OPERATOR}.crt"));
    let rogue_key = rogue.join(format!("operators/{OPERATOR}.key"));
    let configs = [
        (
            "intruder-no-cert",
            intruder_config(&site.dir.0, "no-cert", &tls, &ca, None),
        ),
        (
            "intruder-plain-tcp",
            intruder_config(&site.dir.0, "plain-tcp", &tcp, &ca, None),
        ),
        (
            "intruder-rogue-ca",
            intruder_config(
                &site.dir.0,
                "rogue-ca",
                &tls,
                &ca,
                Some((&rogue_crt, &rogue_key)),
            ),
        ),
        (
            "intruder-wrong-identity",
            site.config(&format!("edge-{OTHER_EDGE}")),
        ),
    ];
    std::thread::scope(|s| {
        let runs: Vec<_> = configs
            .iter()
            .map(|(name, config)| {
                std::thread::Builder::new()
                    .name(format!("tls-acl-{name}"))
                    .spawn_scoped(s, move || {
                        let (out, took) = send_estop(name, config, 700);
                        (*name, out, took)
                    })
                    .expect("start an intruder's thread")
            })
            .collect();
        runs.into_iter()
            .map(|r| r.join().expect("an intruder's thread"))
            .collect()
    })
}

/// forwarder-2, with its own valid certificate, tries to be forwarder-1: publishes on its keys,
/// serves its command queryable, holds a liveliness token outside its own keys, and queries it.
/// Returns the forger's session (kept open while the rest is checked) and what it declared.
struct Forger {
    session: zenoh::Session,
    _queryable: zenoh::query::Queryable<()>,
    _tokens: Vec<zenoh::liveliness::LivelinessToken>,
}

fn forge(site: &Site) -> Forger {
    let session = session(&site.config(&format!("edge-{OTHER_EDGE}")));
    let queryable = session
        .declare_queryable(key(EDGE, "command"))
        .callback(|query| {
            let _ = query
                .reply(query.key_expr().clone(), FORGED_REPLY.to_vec())
                .wait();
        })
        .wait()
        .expect("declare the forged queryable (the router drops it, the session does not know)");
    let tokens = [key(OTHER_EDGE, "alive"), key("ghost-9", "alive")]
        .into_iter()
        .map(|k| {
            session
                .liveliness()
                .declare_token(k)
                .wait()
                .expect("declare a token")
        })
        .collect();
    Forger {
        session,
        _queryable: queryable,
        _tokens: tokens,
    }
}

/// Puts `payload` on `key` (one the sender may use) until the operator's watcher has seen it:
/// then the sender's session is connected and knows the watcher's subscription (a client
/// publisher sends only where the router has declared a subscriber), so what it puts next does
/// leave it.
fn control_gets_through(sender: &zenoh::Session, key: &str, seen: &Samples, payload: &[u8]) {
    let through = poll(Duration::from_secs(5), || {
        sender
            .put(key, payload.to_vec())
            .wait()
            .expect("put the control message");
        std::thread::sleep(Duration::from_millis(100));
        samples_on(seen, key).iter().any(|p| p == payload)
    });
    assert!(
        through,
        "positive control: {payload:?} on {key} never arrived"
    );
}

/// Puts `payload` on each of forwarder-1's data channels, a few rounds.
fn put_as_forwarder_1(sender: &zenoh::Session, payload: &[u8], also: &[String]) {
    for _ in 0..5 {
        for channel in ["status", "events", "candidates", "cloud"] {
            sender
                .put(key(EDGE, channel), payload.to_vec())
                .wait()
                .expect("put (the router drops it)");
        }
        for k in also {
            sender
                .put(k, payload.to_vec())
                .wait()
                .expect("put (the router drops it)");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The forger's messages under forwarder-1's keys and on heartbeats (which no edge may send),
/// between two control messages on its own status that must arrive.
fn forge_messages(forger: &Forger, seen: &Samples) {
    let own = key(OTHER_EDGE, "status");
    control_gets_through(&forger.session, &own, seen, CONTROL);
    put_as_forwarder_1(
        &forger.session,
        FORGED,
        &[
            key(EDGE, "operator/heartbeat"),
            key(OTHER_EDGE, "operator/heartbeat"),
        ],
    );
    control_gets_through(&forger.session, &own, seen, b"CONTROL-AFTER-THE-FORGERIES");
}

/// An operator may send heartbeats and commands, but not publish as an edge.
fn operators_cannot_publish_as_an_edge(site: &Site, seen: &Samples) {
    let operator = session(&site.operator_config());
    let heartbeat = key(EDGE, "operator/heartbeat");
    control_gets_through(&operator, &heartbeat, seen, b"CONTROL-FROM-AN-OPERATOR");
    put_as_forwarder_1(&operator, FORGED_BY_OPERATOR, &[]);
    control_gets_through(
        &operator,
        &heartbeat,
        seen,
        b"CONTROL-FROM-AN-OPERATOR-AFTER",
    );
    let forged = seen
        .lock()
        .expect("samples")
        .iter()
        .filter(|(_, p)| p == FORGED_BY_OPERATOR)
        .count();
    assert_eq!(forged, 0, "an operator published as forwarder-1");
}

/// `get` on `key` with every remote queryable targeted (not the session's own): the replies'
/// payloads (errors as `Err`) and the time until the reply channel closed.
fn get_all(
    session: &zenoh::Session,
    key: &str,
    timeout: Duration,
) -> (Vec<Result<Vec<u8>, String>>, Duration) {
    let start = Instant::now();
    let replies = session
        .get(key)
        .payload(b"not a command".to_vec())
        .target(zenoh::query::QueryTarget::All)
        .allowed_destination(zenoh::sample::Locality::Remote)
        .timeout(timeout)
        .wait()
        .expect("send a query");
    let mut got = Vec::new();
    while let Ok(reply) = replies.recv() {
        got.push(match reply.result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(e) => Err(format!("{:?}", e.payload().to_bytes())),
        });
    }
    (got, start.elapsed())
}

fn liveliness_keys(session: &zenoh::Session) -> Vec<String> {
    let replies = session
        .liveliness()
        .get(format!("loggrip/{SITE}/*/alive"))
        .timeout(Duration::from_secs(2))
        .wait()
        .expect("liveliness query");
    let mut keys = Vec::new();
    while let Ok(reply) = replies.recv() {
        if let Ok(sample) = reply.result() {
            keys.push(sample.key_expr().to_string());
        }
    }
    keys.sort();
    keys
}

fn check_intruders(site: &Site) {
    for (name, out, took) in intruders(site) {
        let stderr = String::from_utf8_lossy(&out.stderr);
        let first_error = stderr
            .lines()
            .find(|l| l.contains("error"))
            .unwrap_or("")
            .to_owned();
        println!(
            "{name}: exit {:?} after {took:.1?}: {first_error}",
            out.status.code()
        );
        assert!(
            !out.status.success() && !accepted(&out),
            "{name} got a reply:\n{}\n{stderr}",
            String::from_utf8_lossy(&out.stdout)
        );
        if name == "intruder-wrong-identity" {
            // It connects (its certificate is good) but its query goes nowhere.
            assert!(stderr.contains("no reply"), "{name}: {stderr}");
        } else {
            assert!(
                stderr.contains("cannot open the zenoh session"),
                "{name} must not even connect: {stderr}"
            );
        }
    }
    // The router says why it refused each link.
    for why in [
        "peer sent no certificates",
        "received corrupt message",
        "invalid peer certificate",
    ] {
        assert!(
            poll(Duration::from_secs(2), || site.router.log().contains(why)),
            "the router never logged {why:?}:\n{}",
            site.router.log()
        );
    }
}

/// A second session with forwarder-1's own certificate, listening where forwarder-1 hears its
/// operators' heartbeats.
struct HeartbeatProbe {
    _session: zenoh::Session,
    _subscriber: zenoh::pubsub::Subscriber<()>,
    heard: Samples,
}

fn heartbeat_probe(site: &Site) -> HeartbeatProbe {
    let session = session(&site.config(&format!("edge-{EDGE}")));
    let heard: Samples = Arc::default();
    let sink = Arc::clone(&heard);
    let subscriber = session
        .declare_subscriber(key(EDGE, "operator/heartbeat"))
        .callback(move |s| {
            sink.lock().expect("samples").push((
                s.key_expr().to_string(),
                s.payload().to_bytes().into_owned(),
            ));
        })
        .wait()
        .expect("subscribe to the heartbeats");
    HeartbeatProbe {
        _session: session,
        _subscriber: subscriber,
        heard,
    }
}

/// Positive control: the operator's heartbeats reach forwarder-1's heartbeat key.
fn heartbeats_reach_the_edge(watcher: &zenoh::Session, probe: &HeartbeatProbe) {
    let heard = poll(Duration::from_secs(5), || {
        watcher
            .put(
                key(EDGE, "operator/heartbeat"),
                b"HEARTBEAT-FROM-STATION-1".to_vec(),
            )
            .wait()
            .expect("put a heartbeat");
        std::thread::sleep(Duration::from_millis(100));
        !probe.heard.lock().expect("samples").is_empty()
    });
    assert!(heard, "the operator's heartbeat never reached forwarder-1");
}

/// forwarder-2's query on forwarder-1's command reaches nothing; the operator's reaches the real
/// edge only, never forwarder-2's forged queryable.
fn check_queries(forger: &Forger, watcher: &zenoh::Session) {
    let (replies, took) = get_all(
        &forger.session,
        &key(EDGE, "command"),
        Duration::from_secs(1),
    );
    println!(
        "forwarder-2's query on forwarder-1's command: {} replies, reply channel closed after {took:.1?}",
        replies.len()
    );
    assert!(replies.is_empty(), "forwarder-2 got replies: {replies:?}");
    let (replies, took) = get_all(watcher, &key(EDGE, "command"), Duration::from_secs(2));
    println!(
        "the operator's query (target All): {} replies in {took:.1?}",
        replies.len()
    );
    assert!(
        !replies.is_empty(),
        "the operator's query got no reply from the edge"
    );
    assert!(
        replies
            .iter()
            .all(|r| r.as_ref().is_ok_and(|p| p != FORGED_REPLY)),
        "a forged reply got through: {replies:?}"
    );
}

fn check_forger(site: &Site, watcher: &zenoh::Session, seen: &Samples) {
    let probe = heartbeat_probe(site);
    heartbeats_reach_the_edge(watcher, &probe);
    let forger = forge(site);
    forge_messages(&forger, seen);
    check_queries(&forger, watcher);
    let alive = liveliness_keys(watcher);
    println!("liveliness tokens the operator sees: {alive:?}");
    assert!(alive.contains(&key(EDGE, "alive")), "{alive:?}");
    assert!(alive.contains(&key(OTHER_EDGE, "alive")), "{alive:?}");
    assert!(
        !alive.iter().any(|k| k.contains("ghost-9")),
        "forwarder-2 declared a token outside its keys: {alive:?}"
    );
    let heard = probe.heard.lock().expect("samples");
    assert!(
        heard.iter().all(|(_, p)| p != FORGED),
        "forwarder-1 heard forwarder-2's forged heartbeat"
    );
    println!(
        "forwarder-1 heard {} heartbeats, all the operator's",
        heard.len()
    );
    let forged: Vec<String> = seen
        .lock()
        .expect("samples")
        .iter()
        .filter(|(_, p)| p == FORGED)
        .map(|(k, _)| k.clone())
        .collect();
    assert!(
        forged.is_empty(),
        "forged messages got through on {forged:?}"
    );
    drop(forger);
}

#[test]
fn only_certified_identities_reach_the_edge_through_the_site_router() {
    if !openssl_available() {
        println!("SKIPPED: openssl is not installed; deploy/pki.sh needs it");
        return;
    }
    // Built (if need be) before the clock starts.
    bin("loggrip-edge");
    bin("loggrip-operator");
    let started = Instant::now();
    let mut site = start_site();
    let watcher = session(&site.operator_config());
    let seen: Samples = Arc::default();
    let sink = Arc::clone(&seen);
    let _subscriber = watcher
        .declare_subscriber(format!("loggrip/{SITE}/**"))
        .callback(move |s| {
            sink.lock().expect("samples").push((
                s.key_expr().to_string(),
                s.payload().to_bytes().into_owned(),
            ));
        })
        .wait()
        .expect("subscribe");
    let status_seen = poll(Duration::from_secs(10), || {
        !samples_on(&seen, &key(EDGE, "status")).is_empty()
    });
    assert!(
        status_seen,
        "the operator never saw forwarder-1's status:\n{}",
        site.edge.log()
    );

    // Positive control: the station's operator, with its certificate, gets a reply.
    let (out, took) = send_estop(OPERATOR, &site.operator_config(), 2000);
    println!("{OPERATOR}: estop accepted in {took:.1?}");
    assert!(
        accepted(&out),
        "the legitimate operator got no accepted e-stop:\n{}\n{}\nedge:\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
        site.edge.log()
    );

    check_intruders(&site);
    check_forger(&site, &watcher, &seen);
    operators_cannot_publish_as_an_edge(&site, &seen);

    // Positive control again: the edge was reachable all along.
    let (out, took) = send_estop(OPERATOR, &site.operator_config(), 2000);
    println!("{OPERATOR}: second estop accepted in {took:.1?}");
    assert!(accepted(&out), "{}", String::from_utf8_lossy(&out.stderr));

    let real = samples_on(&seen, &key(EDGE, "detections")).len();
    assert!(real > 0, "no detections from forwarder-1 arrived");
    let edge_log = site.edge.log();
    assert!(
        site.edge.running() && site.router.running(),
        "edge or router died:\n{edge_log}\n{}",
        site.router.log()
    );
    let accepted_lines: Vec<&str> = edge_log
        .lines()
        .filter(|l| l.contains("CommandAccepted"))
        .collect();
    assert_eq!(
        accepted_lines.len(),
        2,
        "the edge accepted exactly the two e-stops of {OPERATOR}:\n{edge_log}"
    );
    assert!(accepted_lines.iter().all(|l| l.contains(OPERATOR)));
    assert!(
        !edge_log.contains("intruder"),
        "the edge heard from an intruder:\n{edge_log}"
    );
    println!(
        "{real} detections from {EDGE} seen, none forged; whole test {:?}",
        started.elapsed()
    );
}

fn read(path: &Path) -> String {
    std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The subject line of a certificate, after checking that it chains to `ca`.
fn verified_subject(ca: &Path, cert: &Path) -> String {
    let verify = Command::new("openssl")
        .arg("verify")
        .arg("-CAfile")
        .arg(ca)
        .arg(cert)
        .output()
        .expect("openssl verify");
    assert!(
        verify.status.success(),
        "{} does not chain to {}",
        cert.display(),
        ca.display()
    );
    let subject = Command::new("openssl")
        .args(["x509", "-noout", "-subject", "-in"])
        .arg(cert)
        .output()
        .expect("openssl x509");
    String::from_utf8_lossy(&subject.stdout).trim().to_owned()
}

/// `deploy/pki.sh` keeps keys private (0600, PKCS#8), names identities as documented, refuses to
/// replace a CA without `--force`, and `--add` issues more certificates with the same CA and
/// writes them into the router's access control.
#[test]
fn pki_sh_keeps_keys_private_and_its_ca_unless_forced() {
    use std::os::unix::fs::PermissionsExt as _;
    if !openssl_available() {
        println!("SKIPPED: openssl is not installed; deploy/pki.sh needs it");
        return;
    }
    let dir = TempDir::new();
    let out = dir.0.join("pki");
    pki(&out, "tls/127.0.0.1:7447", &[EDGE], &[OPERATOR]);
    let ca = out.join("ca/ca.crt");
    for k in [
        "ca/ca.key",
        "router/router.key",
        "edges/forwarder-1.key",
        "operators/station-1.key",
    ] {
        let path = out.join(k);
        let mode = std::fs::metadata(&path).expect("key").permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "{k}: mode {mode:o}");
        assert!(
            read(&path).starts_with("-----BEGIN PRIVATE KEY-----"),
            "{k}: not PKCS#8"
        );
    }
    for (cert, cn) in [
        ("router/router.crt", "CN = router.site-a"),
        ("edges/forwarder-1.crt", "CN = edge.site-a.forwarder-1"),
        ("operators/station-1.crt", "CN = operator.site-a.station-1"),
    ] {
        let subject = verified_subject(&ca, &out.join(cert));
        assert!(subject.ends_with(cn), "{cert}: {subject}");
    }
    let ca_text = read(&ca);

    let again = pki_sh(&out, &["--edge", OTHER_EDGE]);
    assert!(!again.status.success(), "an existing CA was not refused");
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    assert_eq!(read(&ca), ca_text, "the CA changed");

    let added = pki_sh(&out, &["--add", "--edge", OTHER_EDGE]);
    assert!(
        added.status.success(),
        "{}",
        String::from_utf8_lossy(&added.stderr)
    );
    assert_eq!(read(&ca), ca_text, "--add replaced the CA");
    let subject = verified_subject(&ca, &out.join("edges/forwarder-2.crt"));
    assert!(
        subject.ends_with("CN = edge.site-a.forwarder-2"),
        "{subject}"
    );
    let router = read(&out.join("zenoh/router.json5"));
    for cn in [
        "edge.site-a.forwarder-1",
        "edge.site-a.forwarder-2",
        "operator.site-a.station-1",
    ] {
        assert!(router.contains(&format!("\"{cn}\"")), "the ACL lacks {cn}");
    }
    assert!(out.join("zenoh/edge-forwarder-2.json5").exists());

    let bad = pki_sh(&dir.0.join("bad"), &["--edge", "fw.1"]);
    assert!(
        !bad.status.success(),
        "a machine name with a dot was accepted"
    );

    let forced = pki_sh(&out, &["--force", "--edge", EDGE]);
    assert!(
        forced.status.success(),
        "{}",
        String::from_utf8_lossy(&forced.stderr)
    );
    assert_ne!(read(&ca), ca_text, "--force kept the old CA");
    assert!(
        !out.join("edges/forwarder-2.crt").exists(),
        "--force kept an old certificate"
    );

    let help = pki_sh(&out, &["--help"]);
    let help = String::from_utf8_lossy(&help.stdout);
    for word in [
        "--site",
        "--edge",
        "--operator",
        "--add",
        "--force",
        "edge.SITE.MACHINE",
    ] {
        assert!(help.contains(word), "--help lacks {word}");
    }
}
