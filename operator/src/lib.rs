//! loggrip-operator: the remote station.
//!
//! Subscription -> fleet state -> views (Rerun, web, metrics) and commands out: [`watch`]
//! subscribes to a site and prints what every machine sends; [`station`] (`run`) keeps the fleet
//! state, takes control of a machine and serves the web teleop page and HTTP API ([`web`]);
//! [`record`] writes what they hear as Rerun recordings (`loggrip_record`).
//! The operator never imports the edge: all it knows of it is `loggrip_common::protocol`.

pub mod audit;
pub mod commander;
pub mod fleet;
pub mod keys;
pub mod record;
pub mod router;
pub mod send;
pub mod station;
pub mod watch;
pub mod web;

/// Logs to stderr; `RUST_LOG` overrides the default `info` (zenoh's own chatter at `warn`).
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
    });
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}
