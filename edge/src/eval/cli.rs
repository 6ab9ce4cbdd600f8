//! `loggrip-edge eval` (being written).

/// Evaluate grip estimation methods against the truth of a simulated or recorded source.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {}

/// Runs `eval`.
pub fn run(_args: &EvalArgs) -> anyhow::Result<()> {
    anyhow::bail!("the evaluation command is not built yet")
}
