//! `loggrip-operator`: the remote station. See `loggrip-operator --help`.

use std::process::ExitCode;

use clap::Parser as _;

/// loggrip operator: watches machines over Zenoh, shows their logs and grip candidates, and
/// sends the operator's decisions back.
#[derive(Debug, clap::Parser)]
#[command(name = "loggrip-operator", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Print one line per message from every machine of a site (or of all sites).
    Watch(loggrip_operator::watch::WatchArgs),
    /// Run a teleoperation station: take control of a machine and approve its grips.
    Run(loggrip_operator::station::StationArgs),
    /// Send one command to a machine and print its reply (e.g. `send estop`: any operator may
    /// stop any machine at any time).
    Send(loggrip_operator::send::SendArgs),
    /// Run a Zenoh router for edges and operators that connect as clients.
    Router(loggrip_operator::router::RouterArgs),
    /// Make an operator's ed25519 signing key (secret, mode 0600) and print the line for the
    /// edges' allow-lists (`loggrip-edge run --operator-keys FILE`).
    Keygen(loggrip_operator::keys::KeygenArgs),
    /// Audit logs: `audit verify FILE` checks an edge's or a station's hash-chained log.
    Audit(loggrip_operator::audit::AuditArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    loggrip_operator::init_logging();
    match run(cli) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("loggrip-operator: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("loggrip-operator")
        .build()?;
    match cli.command {
        Command::Watch(args) => runtime.block_on(loggrip_operator::watch::watch(args))?,
        Command::Run(args) => {
            let json = args.json;
            let summary = runtime.block_on(loggrip_operator::station::run(args))?;
            if json {
                println!("{}", serde_json::to_string(&summary)?);
            } else {
                println!("{}", loggrip_operator::station::describe(&summary));
            }
        }
        Command::Send(args) => {
            let reply = runtime.block_on(loggrip_operator::send::send(&args))?;
            if args.json {
                println!("{}", serde_json::to_string(&reply)?);
            } else {
                println!("{}", loggrip_operator::send::describe(&reply));
            }
        }
        Command::Router(args) => runtime.block_on(loggrip_operator::router::route(args))?,
        Command::Keygen(args) => {
            let line = loggrip_operator::keys::keygen(&args)?;
            eprintln!(
                "wrote {} (secret, mode 0600); add this line to each edge's allow-list:",
                args.out.display()
            );
            println!("{line}");
        }
        Command::Audit(args) => match &args.command {
            loggrip_operator::audit::AuditCommand::Verify(verify) => {
                let (report, ok) = loggrip_operator::audit::verify(verify)?;
                println!("{report}");
                if !ok {
                    return Ok(ExitCode::FAILURE);
                }
            }
        },
    }
    Ok(ExitCode::SUCCESS)
}
