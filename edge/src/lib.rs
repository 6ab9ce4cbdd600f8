//! loggrip-edge: the perception pipeline that runs on the machine.
//!
//! Stages, each a plain struct or function testable without a network:
//! sources ([`sim`], [`recording`]) -> segmentation ([`segment`]) -> point cloud ([`cloud`]) ->
//! tracking ([`track`]) -> grip estimation ([`grip`]). [`frame`] holds the types they share.
//! Commands go through the [`control`] authority, whose directives drive the [`crane`].
//! The networked shell around them is thin: [`link`] publishes finished messages over Zenoh,
//! [`run`] is the main loop.

pub mod audit;
pub mod cloud;
pub mod control;
pub mod crane;
pub mod eval;
pub mod feed;
pub mod frame;
pub mod grip;
pub mod link;
pub mod outbox;
pub mod pipeline;
pub mod recording;
pub mod ros2;
pub mod run;
pub mod segment;
pub mod sim;
pub mod standin;
pub mod track;
pub mod view;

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
