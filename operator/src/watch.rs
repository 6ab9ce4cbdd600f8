//! `loggrip-operator watch`: subscribe to a site (or all sites) and print one line per message.
//!
//! [`describe`] turns a key and payload into a line without any network, so what the operator
//! makes of every kind of message (and of garbage) is testable on its own.

use std::time::Duration;

use anyhow::Context as _;
use loggrip_common::cli::ZenohArgs;
use loggrip_common::protocol::edge_to_operator::{
    Detections, EdgeEvent, EdgeStatus, GripCandidates,
};
use loggrip_common::protocol::keys::{self, Channel, MachineKeys};
use loggrip_common::protocol::operator_to_edge::OperatorHeartbeat;
use loggrip_common::protocol::{self, ProtocolError, SiteId};

/// Arguments of `loggrip-operator watch`.
#[derive(Debug, clap::Args)]
pub struct WatchArgs {
    /// Only this site [default: every site].
    #[arg(long)]
    pub site: Option<SiteId>,

    /// Exit after this many messages (liveliness changes included).
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,

    /// Exit after this many seconds.
    #[arg(long, value_name = "SECONDS")]
    pub duration_s: Option<f64>,

    /// Print JSON lines instead of text.
    #[arg(long)]
    pub json: bool,

    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// What one received payload was.
#[derive(Debug, serde::Serialize)]
pub struct Seen {
    pub site: String,
    pub machine: String,
    pub channel: &'static str,
    /// Envelope sequence number, when the payload decoded.
    pub seq: Option<u64>,
    pub bytes: usize,
    /// Human-readable summary, or the decode error.
    pub summary: String,
    pub ok: bool,
}

fn summary_of(channel: Channel, payload: &[u8]) -> Result<(u64, String), ProtocolError> {
    Ok(match channel {
        Channel::Status => {
            let m = protocol::decode::<EdgeStatus>(payload)?;
            let b = &m.body;
            (
                m.header.seq,
                format!(
                    "mode {:?}, health {:?}, {:.1} fps, {} frames, control {}{}",
                    b.mode,
                    b.health,
                    b.frame_rate_hz,
                    b.frames_total,
                    b.controller.as_ref().map_or("none", |c| c.as_str()),
                    b.issues
                        .first()
                        .map(|i| format!(" ({i})"))
                        .unwrap_or_default()
                ),
            )
        }
        Channel::Detections => {
            let m = protocol::decode::<Detections>(payload)?;
            let with_3d = m.body.logs.iter().filter(|l| l.summary.is_some()).count();
            (
                m.header.seq,
                format!(
                    "frame {}: {} logs ({with_3d} with 3D)",
                    m.body.frame_id,
                    m.body.logs.len()
                ),
            )
        }
        Channel::Candidates => {
            let m = protocol::decode::<GripCandidates>(payload)?;
            let proposed = m
                .body
                .proposed
                .and_then(|id| m.body.candidates.iter().find(|c| c.id == id))
                .map_or_else(
                    || "none proposed".to_owned(),
                    |c| {
                        format!(
                            "proposed {} on {:?} at {:.2} m",
                            c.id, c.track_ids, c.range_m
                        )
                    },
                );
            (
                m.header.seq,
                format!(
                    "frame {}: {} candidates, {proposed}",
                    m.body.frame_id,
                    m.body.candidates.len()
                ),
            )
        }
        Channel::Events => {
            let m = protocol::decode::<EdgeEvent>(payload)?;
            (m.header.seq, format!("{:?}", m.body))
        }
        Channel::OperatorHeartbeat => {
            let m = protocol::decode::<OperatorHeartbeat>(payload)?;
            (m.header.seq, format!("heartbeat from {}", m.body.operator))
        }
        Channel::Command | Channel::Alive | Channel::CameraJpeg | Channel::Cloud => {
            (0, format!("{} bytes", payload.len()))
        }
    })
}

/// Describes one sample; `None` for a key that is not a loggrip key.
pub fn describe(key: &str, payload: &[u8]) -> Option<Seen> {
    let (machine, channel) = keys::parse(key)?;
    let (seq, summary, ok) = match summary_of(channel, payload) {
        Ok((seq, s)) => (Some(seq).filter(|s| *s > 0), s, true),
        Err(e) => (None, format!("refused: {e}"), false),
    };
    Some(Seen {
        site: machine.site.to_string(),
        machine: machine.machine.to_string(),
        channel: channel.suffix(),
        seq,
        bytes: payload.len(),
        summary,
        ok,
    })
}

fn print(seen: &Seen, json: bool) {
    if json {
        if let Ok(line) = serde_json::to_string(seen) {
            println!("{line}");
        }
    } else {
        println!(
            "{}/{} {:<10} {}",
            seen.site, seen.machine, seen.channel, seen.summary
        );
    }
}

/// Runs `watch` until `--count`, `--duration-s` or Ctrl-C.
pub async fn watch(args: WatchArgs) -> anyhow::Result<()> {
    let session = loggrip_net::open_session(&args.zenoh).await?;
    let site = args.site.as_ref();
    let all = match site {
        Some(s) => format!("{}/{s}/**", keys::ROOT),
        None => format!("{}/**", keys::ROOT),
    };
    let data = session
        .declare_subscriber(all.clone())
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("subscribing to {all}"))?;
    let alive_key = keys::fleet(site, Channel::Alive);
    let alive = session
        .liveliness()
        .declare_subscriber(alive_key.clone())
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("subscribing to liveliness {alive_key}"))?;
    tracing::info!(zid = %session.zid(), "watching {all}");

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
    let mut seen: u64 = 0;
    while args.count.is_none_or(|n| seen < n) {
        tokio::select! {
            _ = &mut ctrl_c => break,
            () = &mut sleep => break,
            sample = data.recv_async() => {
                let Ok(sample) = sample else { break };
                let payload = sample.payload().to_bytes();
                if let Some(s) = describe(sample.key_expr().as_str(), &payload) {
                    print(&s, args.json);
                    seen += 1;
                }
            }
            token = alive.recv_async() => {
                let Ok(token) = token else { break };
                if let Some((machine, _)) = keys::parse(token.key_expr().as_str()) {
                    print(&liveliness_line(&machine, token.kind() == zenoh::sample::SampleKind::Put), args.json);
                    seen += 1;
                }
            }
        }
    }
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("closing the zenoh session")?;
    Ok(())
}

fn liveliness_line(machine: &MachineKeys, online: bool) -> Seen {
    Seen {
        site: machine.site.to_string(),
        machine: machine.machine.to_string(),
        channel: Channel::Alive.suffix(),
        seq: None,
        bytes: 0,
        summary: if online { "online" } else { "offline" }.to_owned(),
        ok: true,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use loggrip_common::protocol::edge_to_operator::{Health, Mode};
    use loggrip_common::protocol::{MachineId, Sender, SessionEpoch};

    fn sender() -> Sender {
        Sender::new(
            SiteId::new("s").unwrap(),
            MachineId::new("m").unwrap(),
            SessionEpoch(3),
        )
    }

    #[test]
    fn describes_a_status() {
        let status = EdgeStatus {
            mode: Mode::SemiAuto,
            health: Health::Ok,
            issues: vec![],
            frame_rate_hz: 14.9,
            stage_latency: vec![],
            controller: None,
            frames_total: 42,
            uptime_s: 3.0,
            source: "sim:sparse".into(),
        };
        let bytes = sender().encode(status, 0).unwrap();
        let seen = describe("loggrip/s/m/status", &bytes).unwrap();
        assert!(seen.ok);
        assert_eq!(seen.seq, Some(1));
        assert!(
            seen.summary.contains("SemiAuto") && seen.summary.contains("42 frames"),
            "{}",
            seen.summary
        );
    }

    #[test]
    fn garbage_and_misrouted_payloads_are_refused_not_fatal() {
        let seen = describe("loggrip/s/m/detections", b"\x01\x02garbage").unwrap();
        assert!(!seen.ok);
        assert!(seen.summary.starts_with("refused:"), "{}", seen.summary);
        // A status payload published on the detections key.
        let status_bytes = sender()
            .encode(EdgeEvent::ControlChanged { holder: None }, 0)
            .unwrap();
        let seen = describe("loggrip/s/m/detections", &status_bytes).unwrap();
        assert!(
            !seen.ok && seen.summary.contains("expected a Detections"),
            "{}",
            seen.summary
        );
        assert!(describe("other/s/m/status", &status_bytes).is_none());
    }
}
