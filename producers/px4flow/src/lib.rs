//! # agriloc-px4flow — PX4Flow optical-flow camera on I2C

use agriloc_producer_runtime::ProducerArgs;

/// The `agriloc producer flow` role.
pub fn run(_args: &ProducerArgs) -> Result<(), String> {
    Err("the flow producer is not implemented yet".into())
}
