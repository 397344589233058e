//! # agriloc-gnss — u-blox NEO-M8P RTK receiver (UBX over a serial port)

pub mod framer;
pub mod decoder;
pub mod epoch;
pub mod geodesy;
pub mod nav;
pub mod sim;

use agriloc_producer_runtime::ProducerArgs;

/// The `agriloc producer gnss` role.
pub fn run(_args: &ProducerArgs) -> Result<(), String> {
    Err("the gnss producer is not implemented yet".into())
}

/// `agriloc gnss ...` tools.
pub mod cli {
    /// Offline and receiver-configuration tools.
    #[derive(Debug, clap::Subcommand)]
    pub enum Command {
        /// Decode a UBX file offline.
        Decode { file: std::path::PathBuf },
    }

    pub fn run(_cmd: Command) -> Result<(), String> {
        Err("agriloc gnss is not implemented yet".into())
    }
}
