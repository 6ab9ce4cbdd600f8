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

/// Runs the router until Ctrl-C.
pub async fn route(args: RouterArgs) -> anyhow::Result<()> {
    let mut zenoh = args.zenoh;
    if zenoh.mode.is_none() {
        zenoh.mode = Some(SessionMode::Router);
    }
    let session = loggrip_net::open_session(&zenoh).await?;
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
