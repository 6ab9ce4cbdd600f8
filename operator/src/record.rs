//! Rerun recordings of everything the operator hears: the Zenoh side of
//! [`loggrip_record::Recorder`]. One task subscribes to every loggrip key and to the machines'
//! liveliness, and feeds the recorder; it writes one `.rrd` per machine session under
//! `--recordings DIR` and can stream to a running viewer (`--rerun connect=URL`).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use loggrip_common::protocol::keys::{self, Channel};
use loggrip_record::{RecordConfig, Recorder};

/// Recording options (`loggrip-operator run` and `watch`).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct RecordArgs {
    /// Write one Rerun recording (`.rrd`) per machine session into this directory (created if
    /// missing). Files are named `SITE_MACHINE_STARTTIME_EPOCH.rrd` and flushed every second.
    #[arg(long, value_name = "DIR")]
    pub recordings: Option<PathBuf>,

    /// Also stream live to a Rerun viewer: `connect=URL`, e.g.
    /// `connect=rerun+http://127.0.0.1:9876/proxy` (start the viewer with `rerun`).
    #[arg(long, value_name = "connect=URL", value_parser = parse_rerun)]
    pub rerun: Option<String>,
}

fn parse_rerun(s: &str) -> Result<String, String> {
    match s.split_once('=') {
        Some(("connect", url))
            if url.starts_with("rerun+http://") || url.starts_with("rerun+https://") =>
        {
            Ok(url.to_owned())
        }
        Some(("connect", url)) => Err(format!(
            "`{url}` is not a Rerun viewer URL (expected rerun+http://HOST:PORT/proxy)"
        )),
        _ if s == "serve" => Err(
            "`--rerun serve` (a web viewer served by the operator) is not built into this binary; \
             run `rerun --serve-web` and use `--rerun connect=rerun+http://127.0.0.1:9876/proxy`"
                .to_owned(),
        ),
        _ => Err(format!("`{s}`: expected connect=URL")),
    }
}

impl RecordArgs {
    pub fn config(&self) -> RecordConfig {
        RecordConfig {
            dir: self.recordings.clone(),
            connect: self.rerun.clone(),
        }
    }
}

/// The running recorder task.
pub struct RecorderTask {
    stop: tokio::sync::oneshot::Sender<()>,
    done: tokio::task::JoinHandle<Vec<PathBuf>>,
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
    let config = args.config();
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
    Ok(Some(RecorderTask { stop, done }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rerun_sinks_are_checked() {
        assert_eq!(
            parse_rerun("connect=rerun+http://127.0.0.1:9876/proxy").unwrap(),
            "rerun+http://127.0.0.1:9876/proxy"
        );
        assert!(
            parse_rerun("connect=http://x")
                .unwrap_err()
                .contains("not a Rerun")
        );
        assert!(parse_rerun("serve").unwrap_err().contains("--serve-web"));
        assert!(parse_rerun("spawn").is_err());
    }
}
