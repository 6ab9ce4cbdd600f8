//! `loggrip-operator send`: one command to one machine, and its reply. Meant for what a person
//! does by hand: above all `estop`, which any operator may send at any time, and for checking
//! what the edge says to a command.
//!
//! Each invocation is its own operator session (a new epoch), so it holds no control afterwards:
//! commands that need control are answered `NoControl`, which is the point of asking.

use std::time::Duration;

use loggrip_common::cli::ZenohArgs;
use loggrip_common::protocol::keys::MachineKeys;
use loggrip_common::protocol::operator_to_edge::{Action, CommandReply, Outcome};
use loggrip_common::protocol::{MachineId, OperatorId, SiteId, unix_now_ns};

use crate::commander;

/// The commands `send` knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SendAction {
    Estop,
    RequestControl,
    ReleaseControl,
    Hold,
    Resume,
    ResetEstop,
}

impl SendAction {
    fn action(self) -> Action {
        match self {
            Self::Estop => Action::EStop,
            Self::RequestControl => Action::RequestControl,
            Self::ReleaseControl => Action::ReleaseControl,
            Self::Hold => Action::Hold,
            Self::Resume => Action::Resume,
            Self::ResetEstop => Action::ResetEStop,
        }
    }
}

/// Arguments of `loggrip-operator send`.
#[derive(Debug, clap::Args)]
pub struct SendArgs {
    /// The command.
    #[arg(value_enum)]
    pub action: SendAction,

    /// This operator's id.
    #[arg(long, default_value = "operator@station", env = "LOGGRIP_OPERATOR")]
    pub operator: OperatorId,

    #[arg(long, default_value = "dev", env = "LOGGRIP_SITE")]
    pub site: SiteId,

    #[arg(long, default_value = "edge-1", env = "LOGGRIP_MACHINE")]
    pub machine: MachineId,

    /// Wait this long for the reply, per attempt (ms); 3 attempts with the same bytes.
    #[arg(long, default_value_t = 1000, value_name = "MS")]
    pub timeout_ms: u64,

    /// Print the reply as JSON.
    #[arg(long)]
    pub json: bool,

    /// Sign the command with this operator key file (`loggrip-operator keygen`; mode 0600).
    /// An edge with an allow-list refuses unsigned commands, even `estop`.
    #[arg(long, value_name = "FILE", env = "LOGGRIP_SIGNING_KEY")]
    pub signing_key: Option<std::path::PathBuf>,

    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// Sends the command; `Ok(reply)` whatever the edge decided, `Err` when no reply came.
pub async fn send(args: &SendArgs) -> anyhow::Result<CommandReply> {
    let mut commander = crate::keys::commander(
        &args.operator,
        args.signing_key.as_deref(),
        loggrip_net::new_epoch(),
    )?;
    let session = loggrip_net::open_session(&args.zenoh).await?;
    let machine = MachineKeys::new(args.site.clone(), args.machine.clone());
    let prepared = commander.prepare(&machine, args.action.action(), unix_now_ns())?;
    let result = commander::send(
        &session,
        commander.epoch(),
        &prepared,
        Duration::from_millis(args.timeout_ms),
        3,
    )
    .await;
    let _ = session.close().await;
    Ok(result?)
}

/// The reply as people read it.
pub fn describe(reply: &CommandReply) -> String {
    match &reply.outcome {
        Outcome::Accepted { mode, .. } => format!("accepted; the machine is in {mode:?}"),
        Outcome::Rejected { reason } => format!("rejected: {reason}"),
    }
}
