//! # agriloc-hmc5883l — HMC5883L magnetometer on I2C, and its calibration

use agriloc_producer_runtime::ProducerArgs;

/// The `agriloc producer mag` role.
pub fn run(_args: &ProducerArgs) -> Result<(), String> {
    Err("the mag producer is not implemented yet".into())
}

/// `agriloc mag ...` tools.
pub mod cli {
    /// Calibration and device tools.
    #[derive(Debug, clap::Subcommand)]
    pub enum Command {
        /// Fit hard- and soft-iron calibration to a capture of free 3-D rotations.
        Calibrate { capture: std::path::PathBuf },
    }

    pub fn run(_cmd: Command) -> Result<(), String> {
        Err("agriloc mag is not implemented yet".into())
    }
}
