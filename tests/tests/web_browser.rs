//! The station's web page in a real browser: headless Chromium opens the page of a station
//! (`--policy manual`, so only a person approves) against an edge on the simulator, clicks
//! Approve on the first graspable proposal, and the log gets loaded.
//!
//! The page's test hook `?autotest=approve-first` clicks the same Approve button a person
//! would (docs/operator.md). Without Chromium (`chromium` on PATH, or `LOGGRIP_CHROMIUM`) the
//! test prints `SKIPPED: chromium not found` and passes; `.ci/run` installs it.
//! `LOGGRIP_WEB_SCREENSHOT=FILE.png` keeps the screenshot taken during the run (that is how
//! docs/img/operator-web.png was made).

#![allow(clippy::unwrap_used)]

use std::io::{Read as _, Write as _};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use loggrip_tests::{Proc, bin, endpoint, free_port};

/// The Chromium binary: `LOGGRIP_CHROMIUM`, else `chromium` or `chromium-browser` on PATH.
fn chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("LOGGRIP_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|dir| ["chromium", "chromium-browser"].map(|n| dir.join(n)))
        .find(|p| p.is_file())
}

/// Flags for headless Chromium on a machine without network, GPU or sandbox support: no
/// background connections, a fresh profile.
fn chromium_command(chromium: &Path, profile: &Path) -> Command {
    let mut cmd = Command::new(chromium);
    cmd.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--window-size=1280,900",
    ])
    .arg(format!("--user-data-dir={}", profile.display()))
    .stdin(Stdio::null())
    .stdout(Stdio::null())
    .stderr(Stdio::null());
    cmd
}

/// A browser that is stopped (TERM, then KILL) when dropped.
struct Browser(Child);

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let start = Instant::now();
        while start.elapsed() < Duration::from_secs(5) {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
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

fn get_json(port: u16, path: &str) -> serde_json::Value {
    let (status, body) = http_get(port, path).unwrap_or_else(|| panic!("no answer to GET {path}"));
    assert_eq!(status, 200, "GET {path}: {body}");
    serde_json::from_str(&body).unwrap_or_else(|e| panic!("GET {path}: {e}: {body}"))
}

/// A station (`--policy manual`, web page on `http_port`) and an edge on `sim:sparse`, both
/// for `it/web-1`, talking over `tcp/127.0.0.1:zenoh_port`; returns once the page is served.
fn station_and_edge(zenoh_port: u16, http_port: u16) -> (Proc, Proc) {
    let mut station = Command::new(bin("loggrip-operator"));
    station.args(["run", "--site", "it", "--machine", "web-1"]);
    station.args(["--policy", "manual", "--operator", "web@test", "--json"]);
    station.args(["--http", &format!("127.0.0.1:{http_port}")]);
    station.args(["--listen", &endpoint(zenoh_port)]);
    let station = Proc::spawn("loggrip-operator run", station);
    let start = Instant::now();
    while http_get(http_port, "/healthz").is_none() {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "the station's web server did not come up"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut edge = Command::new(bin("loggrip-edge"));
    edge.args([
        "run",
        "--source",
        "sim:sparse",
        "--site",
        "it",
        "--machine",
        "web-1",
    ]);
    edge.args(["--grip-s", "1", "--connect", &endpoint(zenoh_port)]);
    (station, Proc::spawn("loggrip-edge run", edge))
}

/// Polls the machine's view until a log is loaded; returns the view.
fn wait_for_a_loaded_log(http_port: u16, limit: Duration) -> serde_json::Value {
    let path = "/api/machines/it/web-1";
    let start = Instant::now();
    loop {
        // 404 until the station has heard of the machine.
        let view = match http_get(http_port, path) {
            Some((200, body)) => serde_json::from_str(&body).unwrap(),
            Some((404, _)) | None => serde_json::Value::Null,
            Some((status, body)) => panic!("GET {path}: {status} {body}"),
        };
        if view["logs_loaded"].as_u64().unwrap_or(0) >= 1 {
            return view;
        }
        assert!(
            start.elapsed() < limit,
            "no log loaded within {limit:?}; the machine's view:\n{view:#}"
        );
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// A screenshot of the page as it is now; checks that it is a PNG with something on it.
fn screenshot(chromium: &Path, scratch: &Path, http_port: u16) -> PathBuf {
    let shot = scratch.join("operator-web.png");
    let status = chromium_command(chromium, &scratch.join("profile-shot"))
        .arg("--timeout=5000")
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("http://127.0.0.1:{http_port}/?machine=it/web-1"))
        .status()
        .unwrap();
    assert!(status.success(), "chromium --screenshot failed: {status}");
    let png = std::fs::read(&shot).unwrap();
    assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"), "not a PNG");
    assert!(
        png.len() > 20_000,
        "a {} byte screenshot is blank",
        png.len()
    );
    shot
}

/// What a dashboard scrapes of the run: the fleet lists the machine, /metrics counts the load.
fn check_scrape(http_port: u16, view: &serde_json::Value) {
    let fleet = get_json(http_port, "/api/fleet");
    assert_eq!(fleet["machines"][0]["id"], "it/web-1", "{fleet}");
    let (status, metrics) = http_get(http_port, "/metrics").unwrap();
    assert_eq!(status, 200);
    let loaded = metrics
        .lines()
        .find_map(|l| l.strip_prefix("loggrip_logs_loaded_total{site=\"it\",machine=\"web-1\"} "))
        .unwrap_or_else(|| panic!("no logs_loaded sample:\n{metrics}"));
    assert!(loaded.parse::<f64>().unwrap() >= 1.0, "{loaded}");
    assert!(
        metrics.contains(
            "loggrip_received_bytes_total{site=\"it\",machine=\"web-1\",key=\"camera/jpeg\"}"
        ) || view["camera"].is_null(),
        "camera frames arrived but are not counted:\n{metrics}"
    );
}

#[test]
fn a_person_approves_on_the_web_page_and_the_log_is_loaded() {
    let Some(chromium) = chromium() else {
        let msg = "SKIPPED: chromium not found (apt-get install -y chromium, or set \
                   LOGGRIP_CHROMIUM): the web page was NOT tested in a browser";
        println!("{msg}");
        eprintln!("{msg}");
        return;
    };
    let zenoh_port = free_port();
    let http_port = free_port();
    let scratch =
        std::env::temp_dir().join(format!("loggrip-web-{}-{http_port}", std::process::id()));
    std::fs::create_dir_all(&scratch).unwrap();
    let (station, edge) = station_and_edge(zenoh_port, http_port);

    let page = format!("http://127.0.0.1:{http_port}/?machine=it/web-1&autotest=approve-first");
    let mut cmd = chromium_command(&chromium, &scratch.join("profile"));
    // A debugging port keeps headless Chromium running on its page until it is stopped.
    cmd.arg("--remote-debugging-port=0").arg(&page);
    let browser = Browser(cmd.spawn().unwrap());
    let start = Instant::now();

    // The page approves through the API; the station's manual policy approves nothing itself.
    let view = wait_for_a_loaded_log(http_port, Duration::from_mins(4));
    let commands = view["commands"].as_array().unwrap();
    let approvals: Vec<&serde_json::Value> = commands
        .iter()
        .filter(|c| c["action"] == "Approve")
        .collect();
    assert!(!approvals.is_empty(), "no approval in {commands:#?}");
    assert!(
        approvals.iter().all(|c| c["origin"] == "http"),
        "only the page approves with --policy manual: {approvals:#?}"
    );
    assert!(
        approvals.iter().any(|c| c["outcome"] == "accepted"),
        "{approvals:#?}"
    );
    println!(
        "a log loaded after the page's approval, {:.1} s after the browser started; approvals: {}",
        start.elapsed().as_secs_f64(),
        approvals.len()
    );

    // A picture worth looking at: wait (a little) for candidates in view again.
    let until = Instant::now() + Duration::from_secs(15);
    while Instant::now() < until
        && get_json(http_port, "/api/machines/it/web-1")["candidates"]["candidates"]
            .as_array()
            .is_none_or(Vec::is_empty)
    {
        std::thread::sleep(Duration::from_millis(200));
    }
    let shot = screenshot(&chromium, &scratch, http_port);
    if let Some(keep) = std::env::var_os("LOGGRIP_WEB_SCREENSHOT") {
        std::fs::copy(&shot, &keep).unwrap();
        println!("screenshot: {}", PathBuf::from(keep).display());
    }
    check_scrape(http_port, &view);

    drop(browser);
    drop(edge);
    drop(station);
    let _ = std::fs::remove_dir_all(&scratch);
}
