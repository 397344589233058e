//! # agriloc-consumers — the reading side of the pipeline

/// Common arguments of the consumer roles.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConsumerArgs {
    /// Service-name prefix (default: $AGRILOC_NS, else "agriloc").
    #[arg(long)]
    pub ns: Option<String>,
    /// Scenario whose crop rows guidance follows (a built-in name or a TOML file).
    #[arg(long, default_value = "demo")]
    pub scenario: String,
    /// Exit after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
}

pub mod guidance {
    pub fn run(_args: &super::ConsumerArgs) -> Result<(), String> {
        Err("guidance is not implemented yet".into())
    }
}

pub mod logger {
    #[derive(Debug, Clone, clap::Args)]
    pub struct LoggerArgs {
        #[command(flatten)]
        pub common: super::ConsumerArgs,
        /// MCAP file to write.
        #[arg(long, default_value = "agriloc.mcap")]
        pub out: std::path::PathBuf,
    }
    pub fn run(_args: &LoggerArgs) -> Result<(), String> {
        Err("the logger is not implemented yet".into())
    }
}

pub mod status {
    pub fn run(_args: &super::ConsumerArgs) -> Result<(), String> {
        Err("the status view is not implemented yet".into())
    }
}
