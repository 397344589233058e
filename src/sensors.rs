//! Validation of each sensor's settings with that sensor's own settings type, so a pipeline
//! file or a swap request with a bad key fails before any process is touched.

use std::path::{Path, PathBuf};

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
    // Types first, then the ranges each sensor's own resolution checks (negative rates, bad
    // addresses...), so a bad value is refused before any process starts, not by the producer
    // after fusion and the logger are up.
    let range = match sensor {
        Source::Gnss => {
            let g = from_table::<agriloc_gnss::GnssSettings>(table, origin)?;
            gnss_ranges(&g)
        }
        Source::Mag => {
            let mut m = from_table::<agriloc_hmc5883l::MagSettings>(table, origin)?;
            // Ranges only: the calibration file is read by the producer (and checked by
            // `check_devices` where it must exist).
            m.calibration = None;
            m.resolve(None).map(|_| ())
        }
        Source::Flow => {
            let f = from_table::<agriloc_px4flow::FlowSettings>(table, origin)?;
            f.resolve(agriloc_px4flow::FlowSettings::hw_defaults())
                .map(|_| ())
        }
        Source::Odom => {
            let o = from_table::<agriloc_odometer::OdomSettings>(table, origin)?;
            odom_ranges(&o)
        }
        _ => Ok(()),
    };
    // The messages start with the key: `rate_hz = -5 must be within (0, 1000]`.
    range.map_err(|m| {
        let key = m
            .split([' ', '='])
            .next()
            .filter(|k| !k.is_empty() && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or("")
            .to_owned();
        err(&key, m)
    })
}

fn gnss_ranges(g: &agriloc_gnss::GnssSettings) -> Result<(), String> {
    use agriloc_scenario::config::check_range;
    check_range(g.receiver_latency_ms, 0.0, 1000.0)
        .map_err(|m| format!("receiver_latency_ms = {m}"))?;
    check_range(g.epoch_timeout_ms, 1.0, 10_000.0)
        .map_err(|m| format!("epoch_timeout_ms = {m}"))?;
    if !(1..=60_000).contains(&g.read_timeout_ms) {
        return Err(format!(
            "read_timeout_ms = {} is outside 1..=60000",
            g.read_timeout_ms
        ));
    }
    if g.baud == 0 {
        return Err("baud = 0: must be a baud rate (e.g. 115200)".into());
    }
    Ok(())
}

fn odom_ranges(o: &agriloc_odometer::OdomSettings) -> Result<(), String> {
    if o.magnets_per_turn == Some(0) {
        return Err("magnets_per_turn = 0: must be at least 1".into());
    }
    if let Some(c) = o.wheel_circumference_m {
        agriloc_scenario::config::check_range(c, 1e-3, 100.0)
            .map_err(|m| format!("wheel_circumference_m = {m}"))?;
    }
    if !(1..=65_536).contains(&o.event_buffer_size) {
        return Err(format!(
            "event_buffer_size = {} is outside 1..=65536",
            o.event_buffer_size
        ));
    }
    Ok(())
}

/// The device or file a sensor's settings name, which must exist before the pipeline starts:
/// (key, path). `None` when the backend needs none (sim) or names none (the producer's own
/// default then applies).
pub fn required_path(sensor: Source, table: &toml::Table) -> Option<(&'static str, PathBuf)> {
    let backend = table
        .get("backend")
        .and_then(|b| b.as_str())
        .unwrap_or("sim");
    let str_of = |k: &str| table.get(k).and_then(|v| v.as_str()).map(str::to_owned);
    match (sensor, backend) {
        (_, "replay") => str_of("file").map(|f| ("file", PathBuf::from(f))),
        (Source::Gnss, "hw") => str_of("device").map(|d| ("device", PathBuf::from(d))),
        (Source::Flow | Source::Mag, "hw") => match table.get("bus") {
            Some(toml::Value::Integer(n)) => Some((
                "bus",
                agriloc_producer_runtime::i2c::bus_path(&n.to_string()),
            )),
            Some(toml::Value::String(b)) => {
                Some(("bus", agriloc_producer_runtime::i2c::bus_path(b)))
            }
            _ => None,
        },
        (Source::Odom, "hw") => str_of("chip").map(|c| {
            let p = if c.starts_with('/') {
                PathBuf::from(c)
            } else {
                Path::new("/dev").join(c)
            };
            ("chip", p)
        }),
        _ => None,
    }
}

/// Refuses a missing device or file named by the settings (before anything starts).
pub fn check_devices(sensor: Source, table: &toml::Table) -> Result<(), ConfigError> {
    let Some((key, path)) = required_path(sensor, table) else {
        return Ok(());
    };
    if path.exists() {
        return Ok(());
    }
    Err(ConfigError {
        file: agriloc_producer_runtime::settings::COMMAND_LINE.into(),
        line: None,
        column: None,
        field: Some(key.into()),
        message: format!("{}: no such device or file", path.display()),
    })
}
