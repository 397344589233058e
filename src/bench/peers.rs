//! The peer framework chain for `agriloc bench latency --peers` (dora-rs, in `peers/dora/`,
//! outside the default workspace).

use serde_json::Value;

/// Fails with what is missing before anything runs.
pub fn check() -> Result<(), String> {
    Err(
        "--peers: the dora-rs peer chain is not available in this build (see README, \
         \"Latency\": peers/dora is not implemented yet)"
            .into(),
    )
}

pub fn run(_duration_s: f64) -> Result<Value, String> {
    check().map(|()| Value::Null)
}
