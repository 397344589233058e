//! # agriloc-fusion-node — the fusion process

pub mod convert;

/// Arguments of the fusion role.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct FusionArgs {
    /// Service-name prefix (default: $AGRILOC_NS, else "agriloc").
    #[arg(long)]
    pub ns: Option<String>,
    /// Exit after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
}

pub fn run(_args: &FusionArgs) -> Result<(), String> {
    Err("fusion: not implemented yet".into())
}
