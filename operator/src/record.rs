//! Rerun recordings of everything the operator hears: the Zenoh side of
//! [`loggrip_record::Recorder`]. One task subscribes to every loggrip key and to the machines'
//! liveliness, and feeds the recorder; it writes one `.rrd` per machine session under
//! `--recordings DIR` and can stream to a running viewer (`--rerun connect=URL`).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use loggrip_common::protocol::keys::{self, Channel};
use loggrip_record::{RecordConfig, Recorder, rerun};

/// Recording options (`loggrip-operator run` and `watch`).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct RecordArgs {
    /// Write one Rerun recording (`.rrd`) per machine session into this directory (created if
    /// missing). Files are named `SITE_MACHINE_STARTTIME_EPOCH.rrd` and flushed every second.
    #[arg(long, value_name = "DIR")]
    pub recordings: Option<PathBuf>,

    /// Also show the recordings live in Rerun. `connect=URL` streams to a running viewer, e.g.
    /// `connect=rerun+http://127.0.0.1:9876/proxy` (start one with `rerun`). `serve` hosts the
    /// Rerun web viewer from this process on 127.0.0.1 (gRPC port 9876, web port 9090; or
    /// `serve=GRPC_PORT,WEB_PORT`, 0 = any free port) and logs the address to open.
    #[arg(long, value_name = "connect=URL|serve[=GRPC,WEB]", value_parser = parse_rerun)]
    pub rerun: Option<Live>,
}

/// Where the live view goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Live {
    /// A running viewer's proxy URL.
    Connect(String),
    /// A gRPC server and web viewer of our own, on loopback.
    Serve { grpc_port: u16, web_port: u16 },
}

/// Rerun's own default ports for `rerun --serve-web`.
const DEFAULT_GRPC_PORT: u16 = 9876;
const DEFAULT_WEB_PORT: u16 = 9090;

fn parse_rerun(s: &str) -> Result<Live, String> {
    if s == "serve" {
        return Ok(Live::Serve {
            grpc_port: DEFAULT_GRPC_PORT,
            web_port: DEFAULT_WEB_PORT,
        });
    }
    match s.split_once('=') {
        Some(("connect", url))
            if url.starts_with("rerun+http://") || url.starts_with("rerun+https://") =>
        {
            Ok(Live::Connect(url.to_owned()))
        }
        Some(("connect", url)) => Err(format!(
            "`{url}` is not a Rerun viewer URL (expected rerun+http://HOST:PORT/proxy)"
        )),
        Some(("serve", ports)) => {
            let parsed = ports
                .split_once(',')
                .and_then(|(g, w)| Some((g.trim().parse().ok()?, w.trim().parse().ok()?)));
            match parsed {
                Some((grpc_port, web_port)) => Ok(Live::Serve {
                    grpc_port,
                    web_port,
                }),
                None => Err(format!(
                    "`serve={ports}`: expected serve=GRPC_PORT,WEB_PORT (0 = any free port)"
                )),
            }
        }
        _ => Err(format!(
            "`{s}`: expected connect=URL, serve or serve=GRPC_PORT,WEB_PORT"
        )),
    }
}

impl RecordArgs {
    /// The recorder's configuration; `served` is the proxy URL of our own gRPC server when
    /// `--rerun serve` started one.
    pub fn config(&self, served: Option<String>) -> RecordConfig {
        RecordConfig {
            dir: self.recordings.clone(),
            connect: match &self.rerun {
                Some(Live::Connect(url)) => Some(url.clone()),
                Some(Live::Serve { .. }) => served,
                None => None,
            },
        }
    }
}

/// The Rerun web viewer and gRPC server `--rerun serve` hosts; both stop when it is dropped.
pub struct Served {
    /// `rerun+http://127.0.0.1:PORT/proxy`: what recordings stream to.
    pub proxy_url: String,
    /// The web viewer's page, already pointed at `proxy_url`.
    pub viewer_url: String,
    /// The web viewer's HTTP server (`rerun`'s type is not nameable; it stops when dropped).
    _web: Box<dyn std::any::Any + Send>,
    grpc_stop: rerun::external::re_grpc_server::shutdown::Signal,
}

impl Drop for Served {
    fn drop(&mut self) {
        self.grpc_stop.stop();
    }
}

/// A port on 127.0.0.1: `port` itself if it is free, any free one for 0.
fn loopback_port(port: u16, what: &str) -> anyhow::Result<u16> {
    let listener = std::net::TcpListener::bind(("127.0.0.1", port))
        .with_context(|| format!("{what} port {port} on 127.0.0.1 is not free"))?;
    Ok(listener.local_addr()?.port())
}

/// Starts a Rerun gRPC server (it keeps the recent data for viewers that connect late) and the
/// web viewer, both on loopback only: neither has any access control.
pub fn serve(grpc_port: u16, web_port: u16) -> anyhow::Result<Served> {
    use rerun::external::re_grpc_server;
    let grpc_port = loopback_port(grpc_port, "the Rerun gRPC")?;
    let web_port = loopback_port(web_port, "the Rerun web viewer")?;
    let addr = std::net::SocketAddr::from(([127, 0, 0, 1], grpc_port));
    let (grpc_stop, shutdown) = re_grpc_server::shutdown::shutdown();
    let options = rerun::ServerOptions {
        memory_limit: rerun::MemoryLimit::from_bytes(512 * 1024 * 1024),
        ..rerun::ServerOptions::default()
    };
    tokio::spawn(async move {
        if let Err(e) = re_grpc_server::serve(addr, options, shutdown).await {
            tracing::error!("the Rerun gRPC server on {addr} stopped: {e:#}");
        }
    });
    let proxy_url = format!("rerun+http://127.0.0.1:{grpc_port}/proxy");
    let web = rerun::web_viewer::WebViewerConfig {
        bind_ip: "127.0.0.1".to_owned(),
        web_port: web_port.into(),
        connect_to: vec![proxy_url.clone()],
        open_browser: false,
        ..rerun::web_viewer::WebViewerConfig::default()
    }
    .host_web_viewer()
    .with_context(|| format!("starting the Rerun web viewer on 127.0.0.1:{web_port}"))?;
    let viewer_url = format!(
        "http://127.0.0.1:{web_port}/?url={}",
        proxy_url
            .replace('%', "%25")
            .replace(':', "%3A")
            .replace('/', "%2F")
            .replace('+', "%2B")
    );
    tracing::info!("Rerun web viewer: open {viewer_url}");
    Ok(Served {
        proxy_url,
        viewer_url,
        _web: Box::new(web),
        grpc_stop,
    })
}

/// The running recorder task.
pub struct RecorderTask {
    stop: tokio::sync::oneshot::Sender<()>,
    done: tokio::task::JoinHandle<Vec<PathBuf>>,
    /// The web viewer and gRPC server of `--rerun serve`, kept until the task finishes.
    pub served: Option<Served>,
}

impl RecorderTask {
    /// Stops recording, flushes and closes every file; returns the files written.
    pub async fn finish(self) -> Vec<PathBuf> {
        let _ = self.stop.send(());
        self.done.await.unwrap_or_default()
    }
}

/// Starts recording on `session` when `args` asks for it; `None` when it does not.
pub async fn spawn(
    session: &zenoh::Session,
    args: &RecordArgs,
) -> anyhow::Result<Option<RecorderTask>> {
    let served = match args.rerun {
        Some(Live::Serve {
            grpc_port,
            web_port,
        }) => Some(serve(grpc_port, web_port)?),
        _ => None,
    };
    let config = args.config(served.as_ref().map(|s| s.proxy_url.clone()));
    if !config.enabled() {
        return Ok(None);
    }
    let mut recorder = Recorder::new(config).context("starting the recorder")?;
    let all = format!("{}/**", keys::ROOT);
    let data = session
        .declare_subscriber(all.clone())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("subscribing to {all} for recording"))?;
    let alive_key = keys::fleet(None, Channel::Alive);
    let alive = session
        .liveliness()
        .declare_subscriber(alive_key.clone())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("subscribing to {alive_key} for recording"))?;
    let (stop, mut stopped) = tokio::sync::oneshot::channel::<()>();
    let done = tokio::spawn(async move {
        let mut flush = tokio::time::interval(Duration::from_millis(500));
        loop {
            tokio::select! {
                _ = &mut stopped => break,
                _ = flush.tick() => recorder.flush_due(Instant::now()),
                sample = data.recv_async() => {
                    let Ok(sample) = sample else { break };
                    let key = sample.key_expr().as_str().to_owned();
                    let payload = sample.payload().to_bytes();
                    if let Err(e) = recorder.sample(&key, &payload, Instant::now()) {
                        tracing::debug!("not recorded: {e}");
                    }
                }
                token = alive.recv_async() => {
                    let Ok(token) = token else { break };
                    if token.kind() == zenoh::sample::SampleKind::Delete {
                        recorder.offline(token.key_expr().as_str());
                    }
                }
            }
        }
        recorder.close();
        recorder.files()
    });
    Ok(Some(RecorderTask { stop, done, served }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rerun_sinks_are_checked() {
        assert_eq!(
            parse_rerun("connect=rerun+http://127.0.0.1:9876/proxy").unwrap(),
            Live::Connect("rerun+http://127.0.0.1:9876/proxy".into())
        );
        assert!(
            parse_rerun("connect=http://x")
                .unwrap_err()
                .contains("not a Rerun")
        );
        assert_eq!(
            parse_rerun("serve").unwrap(),
            Live::Serve {
                grpc_port: 9876,
                web_port: 9090
            }
        );
        assert_eq!(
            parse_rerun("serve=0, 8123").unwrap(),
            Live::Serve {
                grpc_port: 0,
                web_port: 8123
            }
        );
        assert!(
            parse_rerun("serve=1")
                .unwrap_err()
                .contains("GRPC_PORT,WEB_PORT")
        );
        assert!(parse_rerun("spawn").is_err());
    }

    /// `--rerun serve` hosts the web viewer (its page and wasm come from the binary) and a
    /// gRPC proxy that a recording streams to.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn serve_hosts_the_web_viewer_and_takes_a_recording() {
        let served = serve(0, 0).unwrap();
        let web = served
            .viewer_url
            .strip_prefix("http://")
            .and_then(|u| u.split('/').next())
            .unwrap()
            .to_owned();
        assert!(
            served
                .viewer_url
                .contains("url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A")
        );
        let get = |path: &str| {
            use std::io::{Read as _, Write as _};
            let mut s = std::net::TcpStream::connect(&web).unwrap();
            write!(
                s,
                "GET {path} HTTP/1.1\r\nHost: {web}\r\nConnection: close\r\n\r\n"
            )
            .unwrap();
            let mut body = Vec::new();
            s.read_to_end(&mut body).unwrap();
            body
        };
        let index = String::from_utf8_lossy(&get("/")).into_owned();
        assert!(index.starts_with("HTTP/1.1 200"), "{index}");
        assert!(index.contains("re_viewer"), "the page loads the viewer");
        let wasm = get("/re_viewer_bg.wasm");
        assert!(wasm.starts_with(b"HTTP/1.1 200"));
        assert!(
            wasm.len() > 1_000_000,
            "the viewer's wasm is served ({} bytes)",
            wasm.len()
        );
        // A recording streams into the proxy without error.
        let stream = rerun::RecordingStreamBuilder::new("loggrip-test")
            .connect_grpc_opts(served.proxy_url.clone())
            .unwrap();
        stream.log("log", &rerun::TextLog::new("hello")).unwrap();
        tokio::task::spawn_blocking(move || stream.flush_blocking())
            .await
            .unwrap()
            .unwrap();
    }
}
