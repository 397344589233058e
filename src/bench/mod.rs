//! `agriloc bench ...`

/// Benchmarks.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Localization accuracy on simulated scenarios, beside the study's linear filters.
    Accuracy {},
}

pub fn run(_cmd: Command) -> Result<(), String> {
    Err("bench: not implemented yet".into())
}
