//! `loggrip-edge`: the program that runs on the machine. See `loggrip-edge --help`.

use std::process::ExitCode;

use clap::Parser as _;

/// loggrip edge: segments logs in the stereo camera's view, estimates where to grip them, and
/// publishes logs and grip candidates to operators over Zenoh.
#[derive(Debug, clap::Parser)]
#[command(name = "loggrip-edge", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// Run the edge: frames in, segmented logs and grip candidates out over Zenoh.
    Run(loggrip_edge::run::RunArgs),
    /// Simulator tools: export recordings of the simulated field experiments.
    Sim(loggrip_edge::sim::cli::SimArgs),
    /// Evaluate grip estimation against the truth of a simulated or recorded source, and print
    /// the paper's tables.
    Eval(loggrip_edge::eval::cli::EvalArgs),
    /// Pool the uncertainty calibration of several `eval --json` reports (each log of each
    /// report one draw) and print the shares within one sigma with their 95 % intervals.
    Calibration(loggrip_edge::eval::calibration::CalibrationArgs),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    loggrip_edge::init_logging();
    match run(cli) {
        Ok(code) => code,
        Err(err) => {
            eprintln!("loggrip-edge: error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Run(args) => {
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .thread_name("loggrip-edge")
                .build()?;
            runtime.block_on(loggrip_edge::run::run(args))?;
        }
        Command::Sim(args) => loggrip_edge::sim::cli::run(&args)?,
        Command::Eval(args) => loggrip_edge::eval::cli::run(&args)?,
        Command::Calibration(args) => loggrip_edge::eval::calibration::run(&args)?,
    }
    Ok(ExitCode::SUCCESS)
}
