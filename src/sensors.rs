//! Validation of each sensor's settings with that sensor's own settings type, so a pipeline
//! file or a swap request with a bad key fails before any process is touched.

use agriloc_scenario::ConfigError;
use shm_types::Source;

/// Checks a `[sensors.<name>]` table (or swap settings) against the sensor's settings type.
/// The error's `field` is the key at fault, relative to the table.
pub fn validate_settings(sensor: Source, table: toml::Table) -> Result<(), ConfigError> {
    let err = |field: &str, message: String| ConfigError {
        file: agriloc_producer_runtime::settings::COMMAND_LINE.into(),
        line: None,
        column: None,
        field: Some(field.into()),
        message,
    };
    match table.get("backend") {
        Some(toml::Value::String(b)) if matches!(b.as_str(), "hw" | "sim" | "replay") => {}
        Some(v) => {
            return Err(err(
                "backend",
                format!("{v} is not a backend: expected \"hw\", \"sim\" or \"replay\""),
            ));
        }
        None => return Err(err("backend", "missing".into())),
    }
    let name = match sensor {
        Source::Gnss => "gnss",
        Source::Mag => "mag",
        Source::Flow => "flow",
        Source::Odom => "odom",
        _ => "truth",
    };
    agriloc_producer_runtime::producer::check_capture(name, &table)?;
    let origin = agriloc_producer_runtime::settings::COMMAND_LINE;
    use agriloc_producer_runtime::settings::from_table;
    match sensor {
        Source::Gnss => from_table::<agriloc_gnss::GnssSettings>(table, origin).map(|_| ()),
        Source::Mag => from_table::<agriloc_hmc5883l::MagSettings>(table, origin).map(|_| ()),
        Source::Flow => from_table::<agriloc_px4flow::FlowSettings>(table, origin).map(|_| ()),
        Source::Odom => from_table::<agriloc_odometer::OdomSettings>(table, origin).map(|_| ()),
        _ => Ok(()),
    }
}
