//! # agriloc-fusion-node — the fusion process
//!
//! * [`config`]: the one loader of a fusion configuration (file, log metadata, overrides);
//! * [`convert`]: shared-memory samples → core measurements (the one conversion);
//! * [`runner`]: the core behind the shm types (pure; shared by the process, the benchmark and
//!   log replay);
//! * [`process`]: the 250 Hz process loop (epoll on the listeners, 4 ms fallback timer, latency
//!   histograms per hop, health).

pub mod config;
pub mod convert;
pub mod process;
pub mod runner;
pub mod warm;

/// Arguments of the fusion role.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct FusionArgs {
    /// Service-name prefix (default: $AGRILOC_NS, else "agriloc").
    #[arg(long)]
    pub ns: Option<String>,
    /// Exit after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Read the fusion settings from this file's [fusion] table first.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Fusion settings as key=value (override the file), e.g. `horizon_ms=250`.
    #[arg(value_name = "KEY=VALUE")]
    pub settings: Vec<String>,
}

/// The `agriloc fusion` role.
pub fn run(args: &FusionArgs) -> Result<(), String> {
    process::run(args)
}
