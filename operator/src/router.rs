//! `loggrip-operator router`: a Zenoh router in-process, for sites whose edges and operators
//! connect as clients (deploy/zenoh/router.json5). Routes until Ctrl-C.

use anyhow::Context as _;
use loggrip_common::cli::{SessionMode, ZenohArgs};

/// Arguments of `loggrip-operator router`.
#[derive(Debug, clap::Args)]
pub struct RouterArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// The queue of a site router without `--config` (as in `deploy/zenoh/router.json5`): every
/// machine's candidates leave the router on each operator's one link, and zenoh's default (2
/// batches per priority; a droppable message dropped when none is free within 1 ms) lost
/// candidates with 50 machines at 15 Hz (docs/load.md). 16 batches for their priority, and up
/// to 10 ms of wait before a droppable message is dropped.
pub const SITE_ROUTER_QUEUE: [(&str, &str); 2] = [
    ("transport/link/tx/queue/size/interactive_high", "16"),
    (
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        "10000",
    ),
];

/// Runs the router until Ctrl-C.
pub async fn route(args: RouterArgs) -> anyhow::Result<()> {
    let mut zenoh = args.zenoh;
    if zenoh.mode.is_none() {
        zenoh.mode = Some(SessionMode::Router);
    }
    let mut config = loggrip_net::zenoh_config(&zenoh)?;
    if zenoh.config.is_none() {
        for (key, value) in SITE_ROUTER_QUEUE {
            config
                .insert_json5(key, value)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("zenoh config: {key} = {value}"))?;
        }
    }
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("cannot open the zenoh session")?;
    tracing::info!(zid = %session.zid(), "routing; Ctrl-C to stop");
    tokio::signal::ctrl_c()
        .await
        .context("waiting for Ctrl-C")?;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("closing the zenoh session")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_site_router_queue_is_a_valid_zenoh_setting() {
        let mut config = zenoh::Config::default();
        for (key, value) in SITE_ROUTER_QUEUE {
            config.insert_json5(key, value).unwrap();
            assert_eq!(config.get_json(key).unwrap(), value, "{key}");
        }
    }

    #[test]
    fn the_shipped_router_config_has_the_same_queue() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/zenoh/router.json5");
        let config = zenoh::Config::from_file(path).unwrap();
        for (key, value) in SITE_ROUTER_QUEUE {
            assert_eq!(config.get_json(key).unwrap(), value, "{key}");
        }
    }
}
