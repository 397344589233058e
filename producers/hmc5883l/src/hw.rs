//! The production bus: linux-embedded-hal 0.5 `I2cdev` on `/dev/i2c-N`.

use std::path::{Path, PathBuf};

use linux_embedded_hal::I2cdev;

/// `1` → `/dev/i2c-1`; a path is taken as is.
pub fn bus_path(bus: &str) -> PathBuf {
    let b = bus.trim();
    if !b.is_empty() && b.chars().all(|c| c.is_ascii_digit()) {
        PathBuf::from(format!("/dev/i2c-{b}"))
    } else {
        PathBuf::from(b)
    }
}

/// Opens the I2C bus, with a one-line error that says what to check.
pub fn open_bus(bus: &str) -> Result<I2cdev, String> {
    let path = bus_path(bus);
    if !Path::new(&path).exists() {
        return Err(format!(
            "I2C bus {} does not exist: no I2C adapter here (on a Raspberry Pi enable it with \
             `dtparam=i2c_arm=on` or raspi-config; `ls /dev/i2c-*` lists the buses; \
             `backend=sim` runs the simulated chip)",
            path.display()
        ));
    }
    I2cdev::new(&path).map_err(|e| format!("cannot open I2C bus {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bus_numbers_become_device_paths_and_absence_is_one_clear_line() {
        assert_eq!(bus_path("1"), PathBuf::from("/dev/i2c-1"));
        assert_eq!(bus_path("/dev/i2c-7"), PathBuf::from("/dev/i2c-7"));
        let e = open_bus("/nonexistent/i2c-9").err().unwrap();
        assert!(e.contains("does not exist"), "{e}");
        assert!(!e.contains('\n'));
    }
}
