//! PX4Flow driver, generic over `embedded_hal::i2c::I2c` (1.0).
//!
//! One read of the integral frame is two bus transfers: a 1-byte write of the start index
//! (0x16), STOP, then one 28-byte read. Why two transfers and not a `write_read` with a repeated
//! start:
//! * it is what PX4's own host driver does (`transfer(&cmd, 1, nullptr, 0)` in `measure()`, then
//!   `transfer(nullptr, 0, val, 28)` in `collect()`), the access pattern the firmware's
//!   interrupt-driven slave is known to serve;
//! * it does not depend on repeated starts, which the Raspberry Pi's BCM283x controller does not
//!   do natively (the Linux driver emulates them; the old `i2c-bcm2708` needed its `combined`
//!   parameter for them) and which add one more place for its clock-stretching bug to strike;
//! * a failed read is retried from the index write, so a retry never depends on where an
//!   interrupted transfer left the firmware's transmit index;
//! * the 28 bytes must be **one** read: the firmware resets its accumulators once its transmit
//!   index reaches byte 27, so a split read would lose or duplicate a window.
//!
//! The index is written before every read: the firmware keeps its transmit index across
//! transfers, so a bare read would continue where the last one stopped (past the frame).
//!
//! A failed attempt (NACK, arbitration loss, timeout, any bus error) is retried up to
//! `Config::max_retries` times, each attempt rewriting the index; every failure is counted by
//! kind in [`BusStats`]. Nothing here panics on bus input.

use embedded_hal::i2c::{Error as _, ErrorKind, I2c, NoAcknowledgeSource};

use crate::frame::{Frame, IntegralFrame};
use crate::registers::{
    ADDRESS_BASE, COMBINED_SIZE, FRAME_SIZE, INTEGRAL_FRAME_SIZE, REG_FRAME, REG_INTEGRAL_FRAME,
    is_valid_address,
};

/// Driver configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Config {
    /// 7-bit address, 0x42..=0x49.
    pub address: u8,
    /// Extra attempts after a failed one (so `max_retries + 1` attempts in all).
    pub max_retries: u8,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            address: ADDRESS_BASE,
            max_retries: 2,
        }
    }
}

impl Config {
    /// The address for the board's address-select offset (0..=7).
    #[cfg(test)]
    pub(crate) fn with_address_offset(mut self, offset: u8) -> Self {
        self.address = ADDRESS_BASE.saturating_add(offset);
        self
    }
    #[cfg(test)]
    pub(crate) fn with_max_retries(mut self, n: u8) -> Self {
        self.max_retries = n;
        self
    }
}

/// Driver errors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error<E> {
    /// Every attempt failed; `error` is the last bus error.
    I2c { error: E, attempts: u8 },
    /// Not one of the PX4Flow's addresses 0x42..=0x49.
    InvalidAddress(u8),
}

impl<E: embedded_hal::i2c::Error> core::fmt::Display for Error<E> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::I2c { error, attempts } => write!(
                f,
                "I2C error on all {attempts} attempt(s), last: {} ({error:?})",
                error.kind()
            ),
            Self::InvalidAddress(a) => {
                write!(f, "address {a:#04x} is not a PX4Flow address (0x42..=0x49)")
            }
        }
    }
}

impl<E: embedded_hal::i2c::Error> Error<E> {
    /// Nothing answered: a NACK, or `Other`, which is how linux-embedded-hal 0.5 reports a
    /// Raspberry Pi's NACK (EREMOTEIO) and a timeout (ETIMEDOUT). The device is absent,
    /// unpowered or at another address (or holds SCL low).
    pub(crate) fn is_no_answer(&self) -> bool {
        matches!(self, Self::I2c { error, .. }
            if matches!(error.kind(), ErrorKind::NoAcknowledge(_) | ErrorKind::Other))
    }
}

/// The one-line message for a failed first read of the device at `address` on `bus`.
pub(crate) fn probe_error_message<E: embedded_hal::i2c::Error>(
    e: &Error<E>,
    address: u8,
    bus: &str,
) -> String {
    match e {
        Error::I2c { error, attempts } if e.is_no_answer() => format!(
            "no PX4Flow answers at {address:#04x} on {bus}: no answer (NACK or timeout) on all \
             {attempts} attempt(s), last error {} ({error:?}); check power, wiring and the \
             address-select pins",
            error.kind()
        ),
        _ => format!("PX4Flow at {address:#04x} on {bus}: {e}"),
    }
}

/// Bus counters, for the health report.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct BusStats {
    /// Reads that returned data.
    pub reads: u64,
    /// Attempts that failed (each one counted once, by kind below).
    pub errors: u64,
    /// Attempts made again after a failure.
    pub retries: u64,
    /// Reads given up after the last retry.
    pub failed_reads: u64,
    pub nack_address: u64,
    pub nack_data: u64,
    pub nack_unknown: u64,
    pub arbitration_loss: u64,
    pub bus_error: u64,
    pub overrun: u64,
    /// Anything else, including timeouts (Linux reports ETIMEDOUT as `Other`).
    pub other: u64,
}

impl BusStats {
    fn count(&mut self, kind: ErrorKind) {
        self.errors += 1;
        match kind {
            ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address) => self.nack_address += 1,
            ErrorKind::NoAcknowledge(NoAcknowledgeSource::Data) => self.nack_data += 1,
            ErrorKind::NoAcknowledge(_) => self.nack_unknown += 1,
            ErrorKind::ArbitrationLoss => self.arbitration_loss += 1,
            ErrorKind::Bus => self.bus_error += 1,
            ErrorKind::Overrun => self.overrun += 1,
            _ => self.other += 1,
        }
    }
}

/// A PX4Flow on an I2C bus.
#[derive(Debug)]
pub struct Px4Flow<I2C> {
    i2c: I2C,
    config: Config,
    stats: BusStats,
}

impl<I2C: I2c> Px4Flow<I2C> {
    /// Wraps the bus; no transfer happens yet.
    pub fn new(i2c: I2C, config: Config) -> Result<Self, Error<I2C::Error>> {
        if !is_valid_address(config.address) {
            return Err(Error::InvalidAddress(config.address));
        }
        Ok(Self {
            i2c,
            config,
            stats: BusStats::default(),
        })
    }

    pub(crate) fn stats(&self) -> &BusStats {
        &self.stats
    }
    /// Direct access to the bus (tests, the simulator's fault injection).
    #[cfg(test)]
    pub(crate) fn bus_mut(&mut self) -> &mut I2C {
        &mut self.i2c
    }

    /// The 28 bytes of the integral frame, as read (for capture and the decoder). Completing
    /// this read makes the firmware start a new integration window.
    pub(crate) fn read_integral_raw(
        &mut self,
    ) -> Result<[u8; INTEGRAL_FRAME_SIZE], Error<I2C::Error>> {
        self.read_from::<INTEGRAL_FRAME_SIZE>(REG_INTEGRAL_FRAME)
    }

    /// The decoded integral frame.
    pub fn read_integral_frame(&mut self) -> Result<IntegralFrame, Error<I2C::Error>> {
        self.read_integral_raw()
            .map(|b| IntegralFrame::from_bytes(&b))
    }

    /// `i2c_frame` followed by the integral frame (one 50-byte read from register 0x00), as
    /// read. Also resets the integration window.
    pub(crate) fn read_frames_raw(&mut self) -> Result<[u8; COMBINED_SIZE], Error<I2C::Error>> {
        self.read_from::<COMBINED_SIZE>(REG_FRAME)
    }

    /// Both frames, decoded.
    pub fn read_frames(&mut self) -> Result<(Frame, IntegralFrame), Error<I2C::Error>> {
        let b = self.read_frames_raw()?;
        let mut f = [0u8; FRAME_SIZE];
        let mut i = [0u8; INTEGRAL_FRAME_SIZE];
        f.copy_from_slice(&b[..FRAME_SIZE]);
        i.copy_from_slice(&b[FRAME_SIZE..]);
        Ok((Frame::from_bytes(&f), IntegralFrame::from_bytes(&i)))
    }

    /// Writes the start index, then reads `N` bytes in one transfer; retried as a pair.
    fn read_from<const N: usize>(&mut self, register: u8) -> Result<[u8; N], Error<I2C::Error>> {
        let address = self.config.address;
        let attempts = self.config.max_retries.saturating_add(1);
        let mut buf = [0u8; N];
        let mut attempt = 0u8;
        loop {
            attempt += 1;
            let result = self
                .i2c
                .write(address, &[register])
                .and_then(|()| self.i2c.read(address, &mut buf));
            match result {
                Ok(()) => {
                    self.stats.reads += 1;
                    return Ok(buf);
                }
                Err(e) => {
                    self.stats.count(e.kind());
                    if attempt >= attempts {
                        self.stats.failed_reads += 1;
                        return Err(Error::I2c { error: e, attempts });
                    }
                    self.stats.retries += 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_hal_mock::eh1::i2c::{Mock, Transaction as T};

    fn frame_bytes() -> Vec<u8> {
        let f = IntegralFrame {
            frame_count_since_last_readout: 2,
            pixel_flow_x_integral: 12,
            pixel_flow_y_integral: -34,
            gyro_x_rate_integral: 1,
            gyro_y_rate_integral: -1,
            gyro_z_rate_integral: 7,
            integration_timespan_us: 5000,
            sonar_timestamp_us: 12_000,
            ground_distance_mm: 301,
            gyro_temperature_centi_c: 3150,
            quality: 170,
        };
        f.to_bytes().to_vec()
    }

    #[test]
    fn integral_read_is_index_write_then_one_28_byte_read() {
        let bytes = frame_bytes();
        let mut i2c = Mock::new(&[T::write(0x42, vec![0x16]), T::read(0x42, bytes.clone())]);
        let mut dev = Px4Flow::new(i2c.clone(), Config::default()).unwrap();
        let raw = dev.read_integral_raw().unwrap();
        assert_eq!(raw.to_vec(), bytes);
        assert_eq!(IntegralFrame::from_bytes(&raw).ground_distance_mm, 301);
        assert_eq!(dev.stats().reads, 1);
        assert_eq!(dev.stats().errors, 0);
        i2c.done();
    }

    #[test]
    fn combined_read_starts_at_register_zero() {
        let mut bytes = vec![0u8; 22];
        bytes[0] = 0x39;
        bytes[1] = 0x30;
        bytes.extend(frame_bytes());
        let mut i2c = Mock::new(&[T::write(0x45, vec![0x00]), T::read(0x45, bytes)]);
        let mut dev = Px4Flow::new(i2c.clone(), Config::default().with_address_offset(3)).unwrap();
        let (f, integral) = dev.read_frames().unwrap();
        assert_eq!(f.frame_count, 12345);
        assert_eq!(integral.quality, 170);
        i2c.done();
    }

    #[test]
    fn nack_is_retried_with_a_fresh_index_write_and_counted() {
        let bytes = frame_bytes();
        let mut i2c = Mock::new(&[
            // attempt 1: address NACK on the index write
            T::write(0x42, vec![0x16])
                .with_error(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address)),
            // attempt 2: the write passes, the read fails (a timeout shows up as Other)
            T::write(0x42, vec![0x16]),
            T::read(0x42, vec![0; 28]).with_error(ErrorKind::Other),
            // attempt 3 succeeds
            T::write(0x42, vec![0x16]),
            T::read(0x42, bytes.clone()),
        ]);
        let mut dev = Px4Flow::new(i2c.clone(), Config::default()).unwrap();
        assert_eq!(dev.read_integral_raw().unwrap().to_vec(), bytes);
        let s = *dev.stats();
        assert_eq!((s.reads, s.errors, s.retries, s.failed_reads), (1, 2, 2, 0));
        assert_eq!((s.nack_address, s.other), (1, 1));
        i2c.done();
    }

    #[test]
    fn retries_are_bounded_and_the_last_error_returned() {
        let nack = ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address);
        let mut i2c = Mock::new(&[
            T::write(0x42, vec![0x16]).with_error(nack),
            T::write(0x42, vec![0x16]).with_error(ErrorKind::ArbitrationLoss),
            T::write(0x42, vec![0x16]).with_error(nack),
        ]);
        let mut dev = Px4Flow::new(i2c.clone(), Config::default()).unwrap();
        let e = dev.read_integral_raw().unwrap_err();
        assert_eq!(
            e,
            Error::I2c {
                error: nack,
                attempts: 3
            }
        );
        assert!(e.is_no_answer());
        assert!(e.to_string().contains("all 3 attempt(s)"), "{e}");
        let s = *dev.stats();
        assert_eq!((s.reads, s.errors, s.retries, s.failed_reads), (0, 3, 2, 1));
        assert_eq!((s.nack_address, s.arbitration_loss), (2, 1));
        i2c.done();
    }

    #[test]
    fn a_silent_device_is_named_for_a_nack_and_for_linux_other() {
        // linux-embedded-hal 0.5 maps a Pi's EREMOTEIO (NACK) and ETIMEDOUT to `Other`.
        for kind in [
            ErrorKind::Other,
            ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address),
            ErrorKind::NoAcknowledge(NoAcknowledgeSource::Unknown),
        ] {
            let mut i2c = Mock::new(&[
                T::write(0x43, vec![0x16]).with_error(kind),
                T::write(0x43, vec![0x16]).with_error(kind),
                T::write(0x43, vec![0x16]).with_error(kind),
            ]);
            let mut dev =
                Px4Flow::new(i2c.clone(), Config::default().with_address_offset(1)).unwrap();
            let e = dev.read_integral_raw().unwrap_err();
            assert!(e.is_no_answer(), "{kind:?}");
            let msg = probe_error_message(&e, 0x43, "/dev/i2c-1");
            assert!(
                msg.starts_with("no PX4Flow answers at 0x43 on /dev/i2c-1: no answer (NACK or timeout) on all 3 attempt(s)"),
                "{msg}"
            );
            assert_eq!(dev.stats().retries, 2);
            i2c.done();
        }
        // A bus error (EIO: a Pi's clock-stretch fault) is not "no answer".
        let mut i2c = Mock::new(&[T::write(0x42, vec![0x16]).with_error(ErrorKind::Bus)]);
        let mut dev = Px4Flow::new(i2c.clone(), Config::default().with_max_retries(0)).unwrap();
        let e = dev.read_integral_raw().unwrap_err();
        assert!(!e.is_no_answer());
        let msg = probe_error_message(&e, 0x42, "/dev/i2c-1");
        assert!(
            msg.starts_with("PX4Flow at 0x42 on /dev/i2c-1: I2C error on all 1 attempt(s)"),
            "{msg}"
        );
        i2c.done();
    }

    #[test]
    fn zero_retries_means_one_attempt() {
        let mut i2c = Mock::new(&[T::write(0x42, vec![0x16]).with_error(ErrorKind::Bus)]);
        let mut dev = Px4Flow::new(i2c.clone(), Config::default().with_max_retries(0)).unwrap();
        assert!(dev.read_integral_frame().is_err());
        assert_eq!(dev.stats().bus_error, 1);
        assert_eq!(dev.stats().retries, 0);
        i2c.done();
    }

    #[test]
    fn addresses_outside_the_px4flow_range_are_refused() {
        let mut i2c = Mock::new(&[]);
        let e = Px4Flow::new(
            i2c.clone(),
            Config {
                address: 0x1e,
                max_retries: 1,
            },
        )
        .unwrap_err();
        assert_eq!(e, Error::InvalidAddress(0x1e));
        assert!(Px4Flow::new(i2c.clone(), Config::default().with_address_offset(7)).is_ok());
        assert!(Px4Flow::new(i2c.clone(), Config::default().with_address_offset(8)).is_err());
        i2c.done();
    }
}
