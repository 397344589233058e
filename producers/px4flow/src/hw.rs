//! The production bus: linux-embedded-hal 0.5 `I2cdev` on `/dev/i2c-N`.

use std::path::Path;

pub use linux_embedded_hal::I2cdev;

/// `/dev/i2c-N` for a bus given as `N`, `i2c-N` or a path.
pub fn bus_path(bus: &str) -> String {
    let b = bus.trim();
    if !b.is_empty() && b.chars().all(|c| c.is_ascii_digit()) {
        format!("/dev/i2c-{b}")
    } else if b.starts_with("i2c-") {
        format!("/dev/{b}")
    } else {
        b.to_owned()
    }
}

/// Opens an I2C bus, with a one-line explanation when it is not there.
pub fn open_bus(bus: &str) -> Result<I2cdev, String> {
    let path = bus_path(bus);
    if !Path::new(&path).exists() {
        return Err(format!(
            "I2C bus {path} does not exist (no I2C controller or i2c-dev module on this machine; \
             on a Raspberry Pi enable it with `dtparam=i2c_arm=on`)"
        ));
    }
    I2cdev::new(&path).map_err(|e| format!("cannot open I2C bus {path}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bus_names_map_to_device_paths() {
        assert_eq!(bus_path("1"), "/dev/i2c-1");
        assert_eq!(bus_path("i2c-3"), "/dev/i2c-3");
        assert_eq!(bus_path("/dev/i2c-22"), "/dev/i2c-22");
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
