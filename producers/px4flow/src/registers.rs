//! PX4Flow I2C register map (firmware `PX4/PX4-Flow` `i2c.c`, `i2c_frame.h`).
//!
//! The firmware is an I2C *slave* with two transmit buffers laid end to end: the 22-byte
//! `i2c_frame` at register 0x00 and the 28-byte `i2c_integral_frame` at register 0x16 (22). The
//! host writes one byte, the start index; a following read streams bytes from there on, running
//! from the end of the first frame into the second.

/// 7-bit base address. The offset (0..7) comes from the inverted pins PC13–15, so a board with
/// open pins answers at 0x42.
pub(crate) const ADDRESS_BASE: u8 = 0x42;
/// Highest address (offset 7).
pub(crate) const ADDRESS_MAX: u8 = 0x49;

/// Start index of `i2c_frame` (the firmware's latest-frame summary).
pub(crate) const REG_FRAME: u8 = 0x00;
/// Start index of `i2c_integral_frame` (accumulated since the last complete readout).
pub(crate) const REG_INTEGRAL_FRAME: u8 = 0x16;

/// `sizeof(i2c_frame)`: 22 bytes, no padding.
pub(crate) const FRAME_SIZE: usize = 22;
/// `sizeof(i2c_integral_frame)`: 25 data bytes + 3 bytes of struct padding = 28. PX4 reads 28.
pub(crate) const INTEGRAL_FRAME_SIZE: usize = 28;
/// Bytes of the integral frame that carry data.
#[cfg(test)]
pub(crate) const INTEGRAL_FRAME_DATA_SIZE: usize = 25;
/// A read from register 0x00 through the end of the integral frame.
pub(crate) const COMBINED_SIZE: usize = FRAME_SIZE + INTEGRAL_FRAME_SIZE;

/// The firmware resets its accumulators (at its next flow frame) once its integral-frame
/// transmit index reaches this value, i.e. once the host has clocked out byte 26. A shorter read
/// (the Arduino library reads 25 bytes) leaves them running: the window keeps growing.
pub(crate) const INTEGRAL_RESET_INDEX: usize = INTEGRAL_FRAME_SIZE - 1;

/// Is `address` one of the eight addresses a PX4Flow can answer at?
pub(crate) const fn is_valid_address(address: u8) -> bool {
    address >= ADDRESS_BASE && address <= ADDRESS_MAX
}
