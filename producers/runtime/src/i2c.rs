//! The production I2C bus of the PX4Flow and HMC5883L producers: linux-embedded-hal 0.5
//! `I2cdev` on `/dev/i2c-N`. One place, so that both sensors accept the same bus names and
//! fail with the same one-line explanation when the bus is absent.

use std::path::{Path, PathBuf};

pub use linux_embedded_hal::I2cdev;

/// `/dev/i2c-N` for a bus given as `N`, `i2c-N` or a path (taken as is).
pub fn bus_path(bus: &str) -> PathBuf {
    let b = bus.trim();
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|c| c.is_ascii_digit());
    if digits(b) {
        PathBuf::from(format!("/dev/i2c-{b}"))
    } else if b.strip_prefix("i2c-").is_some_and(digits) {
        Path::new("/dev").join(b)
    } else {
        PathBuf::from(b)
    }
}

/// Opens an I2C bus, with a one-line error that says what to check when it is not there.
pub fn open_bus(bus: &str) -> Result<I2cdev, String> {
    let path = bus_path(bus);
    if !path.exists() {
        return Err(format!(
            "I2C bus {} does not exist: no I2C adapter or i2c-dev module here (on a Raspberry Pi \
             enable it with `dtparam=i2c_arm=on`; `ls /dev/i2c-*` lists the buses; `backend=sim` \
             runs the simulated device)",
            path.display()
        ));
    }
    I2cdev::new(&path).map_err(|e| format!("cannot open I2C bus {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bus_names_map_to_device_paths() {
        assert_eq!(bus_path("1"), PathBuf::from("/dev/i2c-1"));
        assert_eq!(bus_path(" i2c-3 "), PathBuf::from("/dev/i2c-3"));
        assert_eq!(bus_path("/dev/i2c-22"), PathBuf::from("/dev/i2c-22"));
        assert_eq!(bus_path("i2c-x"), PathBuf::from("i2c-x"));
    }

    #[test]
    fn a_missing_bus_is_a_clear_one_line_error() {
        let Err(e) = open_bus("/dev/i2c-no-such-bus") else {
            panic!("a bus that does not exist opened");
        };
        assert!(e.contains("/dev/i2c-no-such-bus does not exist"), "{e}");
        assert!(!e.contains('\n'));
    }
}
