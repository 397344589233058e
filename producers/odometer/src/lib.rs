//! # agriloc-odometer — Hall-effect wheel odometer on a GPIO line

use agriloc_producer_runtime::ProducerArgs;

/// The `agriloc producer odom` role.
pub fn run(_args: &ProducerArgs) -> Result<(), String> {
    Err("the odometer producer is not implemented yet".into())
}
