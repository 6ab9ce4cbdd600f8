//! Helpers for the cross-process tests: find (and if needed build) the real binaries, pick free
//! loopback ports, run processes with a deadline, and kill them on drop.
//!
//! Every process these tests start talks to 127.0.0.1 only, with multicast scouting off (the
//! binaries force it off; see `loggrip_common::cli`).

pub mod impair;
pub mod netem;

use std::path::PathBuf;
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// Path of a workspace binary (`loggrip-edge`, `loggrip-operator`), built on first use with the
/// same profile as the running test.
pub fn bin(name: &str) -> PathBuf {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let profile_dir = profile_dir();
    let built = BUILT.get_or_init(|| {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
            .args([
                "build",
                "--quiet",
                "-p",
                "loggrip-edge",
                "-p",
                "loggrip-operator",
                "--bins",
            ]);
        if profile_dir.ends_with("release") {
            cmd.arg("--release");
        }
        match cmd.status() {
            Ok(s) if s.success() => Ok(()),
            Ok(s) => Err(format!("cargo build of the binaries failed: {s}")),
            Err(e) => Err(format!("cannot run cargo to build the binaries: {e}")),
        }
    });
    if let Err(e) = built {
        panic!("{e}");
    }
    let path = profile_dir.join(name);
    assert!(
        path.exists(),
        "{} does not exist after building",
        path.display()
    );
    path
}

/// `target/<profile>`: the test binary lives in `target/<profile>/deps/`.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("path of the test binary");
    exe.parent()
        .and_then(|deps| deps.parent())
        .expect("test binary inside target/<profile>/deps")
        .to_path_buf()
}

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().expect("local addr").port()
}

/// `tcp/127.0.0.1:PORT`.
pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// Starts `loggrip-operator router` listening on a free loopback port; returns it (killed on
/// drop) and its endpoint, after giving it a moment to listen.
pub fn router() -> (Proc, String) {
    let ep = endpoint(free_port());
    let mut cmd = Command::new(bin("loggrip-operator"));
    cmd.args(["router", "--listen", &ep]);
    let proc = Proc::spawn("loggrip-operator router", cmd);
    std::thread::sleep(Duration::from_millis(800));
    (proc, ep)
}

/// A child process that is killed when dropped. Its stdout and stderr are read as it writes
/// them: a child whose pipe filled (64 KiB on Linux) while nobody read it would stop at its next
/// log line, a router among them, and hold every process behind it.
pub struct Proc {
    name: String,
    child: Option<Child>,
    readers: Option<[std::thread::JoinHandle<Vec<u8>>; 2]>,
}

impl Proc {
    /// Starts `cmd` with stdout and stderr captured.
    pub fn spawn(name: &str, mut cmd: Command) -> Self {
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .env("RUST_LOG", "info,zenoh=warn,zenoh_transport=warn");
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr = child.stderr.take().expect("piped stderr");
        let readers = [
            read_all(name, "stdout", stdout),
            read_all(name, "stderr", stderr),
        ];
        Self {
            name: name.to_owned(),
            child: Some(child),
            readers: Some(readers),
        }
    }

    /// Waits for the process to exit, at most `limit`; kills it if it takes longer.
    pub fn wait_with_deadline(mut self, limit: Duration) -> Output {
        let mut child = self.child.take().expect("child present");
        let start = Instant::now();
        loop {
            match child.try_wait() {
                Ok(Some(_)) => break,
                Ok(None) if start.elapsed() < limit => {
                    std::thread::sleep(Duration::from_millis(50));
                }
                _ => {
                    let _ = child.kill();
                    break;
                }
            }
        }
        let status = child.wait().expect("collect the exit status");
        let [stdout, stderr] = self
            .readers
            .take()
            .expect("readers present")
            .map(|r| r.join().unwrap_or_default());
        let out = Output {
            status,
            stdout,
            stderr,
        };
        assert!(
            start.elapsed() < limit,
            "{} ran past its {limit:?} deadline\nstdout:\n{}\nstderr:\n{}",
            self.name,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        out
    }
}

/// A thread that reads `pipe` of the child `name` to its end.
fn read_all(
    name: &str,
    which: &str,
    mut pipe: impl std::io::Read + Send + 'static,
) -> std::thread::JoinHandle<Vec<u8>> {
    std::thread::Builder::new()
        .name(format!("{name} {which}"))
        .spawn(move || {
            let mut buf = Vec::new();
            let _ = pipe.read_to_end(&mut buf);
            buf
        })
        .expect("spawn a pipe reader")
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(child) = self.child.as_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}
