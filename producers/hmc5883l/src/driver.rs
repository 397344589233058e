//! The HMC5883L driver, generic over `embedded_hal::i2c::I2c` (1.0). `no_std`-clean.
//!
//! Every bus access is one I2C transaction; a data read is a single `write_read` (pointer 0x03,
//! then six bytes with a repeated start), so the device never sees a partial read and never
//! locks its data registers. A failed transaction of any kind is retried up to `max_retries`
//! times and counted by kind in [`BusStats`]: linux-embedded-hal 0.5 maps the Raspberry Pi
//! controller's NACK (EREMOTEIO) and timeout (ETIMEDOUT) to `ErrorKind::Other`, so retrying
//! only `NoAcknowledge` would retry nothing on a real Pi bus.

use core::fmt;

use embedded_hal::delay::DelayNs;
use embedded_hal::i2c::{Error as _, ErrorKind, I2c};

use crate::decode::{Counts, DecodeError, decode_counts};
use crate::registers::{
    ADDRESS, Config, ConfigA, DataRate, Gain, IDENTITY, MEASUREMENT_TIME_NS, MeasurementBias,
    OperatingMode, QMC5883L_ADDRESS, QMC5883L_CHIP_ID, QMC5883L_CHIP_ID_REGISTER, Register,
    SamplesAveraged, self_test_limits,
};

/// Bus traffic counters (they go to the health report).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct BusStats {
    /// Transactions attempted, retries included.
    pub transactions: u64,
    /// Attempts repeated after a failed one.
    pub retries: u64,
    /// Operations that still failed after the retries.
    pub failures: u64,
    /// Failed attempts reported as `NoAcknowledge` (address or data).
    pub errors_nack: u64,
    /// Failed attempts of every other kind (on Linux this includes a Pi's NACK, EREMOTEIO, and
    /// timeouts, ETIMEDOUT, which linux-embedded-hal reports as `Other`).
    pub errors_other: u64,
}

impl BusStats {
    fn count(&mut self, kind: ErrorKind) {
        match kind {
            ErrorKind::NoAcknowledge(_) => self.errors_nack += 1,
            _ => self.errors_other += 1,
        }
    }
}

/// Driver errors, wrapping the bus's own error type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Error<E> {
    /// The bus failed (after the bounded retries).
    I2c(E),
    /// The identification read failed on every attempt (NACK, timeout or another bus error)
    /// and no QMC5883L answers either.
    NotResponding { address: u8, error: E },
    /// A device answered, but its identification registers are not "H43".
    WrongDevice { address: u8, id: [u8; 3] },
    /// Nothing at the HMC5883L's address, but a QMC5883L answered at 0x0D.
    Qmc5883l,
    /// The data registers held bytes no HMC5883L produces.
    Data(DecodeError),
}

impl<E: fmt::Debug> fmt::Display for Error<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::I2c(e) => write!(f, "I2C error talking to the HMC5883L: {e:?}"),
            Self::NotResponding { address, error } => write!(
                f,
                "no HMC5883L answers at I2C address {address:#04x} (NACK or timeout; last error {error:?}): check wiring, power and the bus number"
            ),
            Self::WrongDevice { address, id } => write!(
                f,
                "the device at {address:#04x} is not an HMC5883L: identification registers read {id:02x?} ({:?}), expected \"H43\"",
                core::str::from_utf8(id).unwrap_or("?")
            ),
            Self::Qmc5883l => f.write_str(
                "this board carries a QMC5883L (it answers at 0x0d with chip id 0xff), not an HMC5883L: \
                 many \"GY-271 / HMC5883L\" boards do; the QMC5883L has a different register map and is not supported by this driver",
            ),
            Self::Data(e) => write!(f, "invalid data from the HMC5883L: {e}"),
        }
    }
}

impl<E> From<DecodeError> for Error<E> {
    fn from(e: DecodeError) -> Self {
        Self::Data(e)
    }
}

/// Result of the bias-field self-test.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct SelfTestReport {
    /// Gain of the accepted (or last) attempt.
    pub gain: Gain,
    /// Acceptance limits (counts) at that gain; the negative test must lie in −hi..=−lo.
    pub limits: (i16, i16),
    pub positive: Counts,
    pub negative: Counts,
    pub positive_ok: bool,
    pub negative_ok: bool,
    /// Gain settings tried (the datasheet raises the gain step while an axis fails).
    pub attempts: u8,
}

impl SelfTestReport {
    pub(crate) fn passed(&self) -> bool {
        self.positive_ok && self.negative_ok
    }
}

/// Default bound on retries after a failed transaction.
pub(crate) const DEFAULT_MAX_RETRIES: u8 = 3;

pub(crate) struct Hmc5883l<I2C> {
    i2c: I2C,
    address: u8,
    config: Config,
    max_retries: u8,
    stats: BusStats,
}

impl<I2C: I2c> Hmc5883l<I2C> {
    /// A driver for the chip at [`ADDRESS`]; nothing is sent until [`Hmc5883l::init`].
    pub(crate) fn new(i2c: I2C) -> Self {
        Self::with_address(i2c, ADDRESS)
    }

    pub(crate) fn with_address(i2c: I2C, address: u8) -> Self {
        Self {
            i2c,
            address,
            config: Config::default(),
            max_retries: DEFAULT_MAX_RETRIES,
            stats: BusStats::default(),
        }
    }

    pub(crate) fn set_max_retries(&mut self, n: u8) {
        self.max_retries = n;
    }

    pub(crate) fn address(&self) -> u8 {
        self.address
    }
    pub(crate) fn config(&self) -> Config {
        self.config
    }
    pub(crate) fn stats(&self) -> BusStats {
        self.stats
    }
    /// The bus (tests use it to reach a simulated device).
    pub(crate) fn bus_mut(&mut self) -> &mut I2C {
        &mut self.i2c
    }

    /// Runs `op` once, then again after any error, at most `max_retries` more times. Every kind
    /// is retried: the kind a Linux bus reports does not tell a glitch from an absent device.
    fn retry<T>(
        &mut self,
        mut op: impl FnMut(&mut I2C, u8) -> Result<T, I2C::Error>,
    ) -> Result<T, I2C::Error> {
        let mut attempt = 0;
        loop {
            self.stats.transactions += 1;
            match op(&mut self.i2c, self.address) {
                Ok(v) => return Ok(v),
                Err(e) if attempt < self.max_retries => {
                    self.stats.count(e.kind());
                    attempt += 1;
                    self.stats.retries += 1;
                }
                Err(e) => {
                    self.stats.count(e.kind());
                    self.stats.failures += 1;
                    return Err(e);
                }
            }
        }
    }

    fn write_register(&mut self, reg: Register, value: u8) -> Result<(), Error<I2C::Error>> {
        self.retry(|i2c, a| i2c.write(a, &[reg.addr(), value]))
            .map_err(Error::I2c)
    }

    /// Checks the identification registers for "H43". If the read fails (whatever the error
    /// kind: a Pi reports a NACK as `Other`), looks for a QMC5883L at 0x0D so that the error can
    /// say what the board really carries.
    pub(crate) fn identify(&mut self) -> Result<(), Error<I2C::Error>> {
        let mut id = [0u8; 3];
        match self.retry(|i2c, a| i2c.write_read(a, &[Register::IdA.addr()], &mut id)) {
            Ok(()) if id == IDENTITY => Ok(()),
            Ok(()) => Err(Error::WrongDevice {
                address: self.address,
                id,
            }),
            Err(e) => {
                let mut chip = [0u8; 1];
                self.stats.transactions += 1;
                let qmc = self.address != QMC5883L_ADDRESS
                    && self
                        .i2c
                        .write_read(QMC5883L_ADDRESS, &[QMC5883L_CHIP_ID_REGISTER], &mut chip)
                        .is_ok()
                    && chip[0] == QMC5883L_CHIP_ID;
                if qmc {
                    Err(Error::Qmc5883l)
                } else {
                    Err(Error::NotResponding {
                        address: self.address,
                        error: e,
                    })
                }
            }
        }
    }

    /// Writes CRA (averaging, rate, normal bias) and CRB (gain).
    pub(crate) fn configure(&mut self, config: Config) -> Result<(), Error<I2C::Error>> {
        self.write_register(Register::ConfigA, config.cra())?;
        self.write_register(Register::ConfigB, config.crb())?;
        self.config = config;
        Ok(())
    }

    pub(crate) fn set_mode(&mut self, mode: OperatingMode) -> Result<(), Error<I2C::Error>> {
        self.write_register(Register::Mode, mode as u8)
    }

    /// Identity check, configuration, continuous-measurement mode: the datasheet's power-on
    /// sequence. Data are valid [`Hmc5883l::settle_ns`] after this returns.
    pub(crate) fn init(&mut self, config: Config) -> Result<(), Error<I2C::Error>> {
        self.identify()?;
        self.configure(config)?;
        self.set_mode(OperatingMode::Continuous)
    }

    /// Time after a configuration write until a reading surely uses the new gain: the first
    /// measurement after a gain change still uses the old one (datasheet p. 13), so wait for the
    /// second: measurement time + two periods.
    pub(crate) fn settle_ns(&self) -> u64 {
        MEASUREMENT_TIME_NS + 2 * self.config.rate.period_ns()
    }

    /// The six data registers in wire order (X, Z, Y big-endian), in one transaction.
    pub(crate) fn read_data_registers(&mut self) -> Result<[u8; 6], Error<I2C::Error>> {
        let mut buf = [0u8; 6];
        self.retry(|i2c, a| i2c.write_read(a, &[Register::DataXMsb.addr()], &mut buf))
            .map_err(Error::I2c)?;
        Ok(buf)
    }

    /// One reading as counts; overflow (−4096) is reported by [`Counts::overflow`], not as an
    /// error.
    pub(crate) fn read_counts(&mut self) -> Result<Counts, Error<I2C::Error>> {
        let b = self.read_data_registers()?;
        Ok(decode_counts(&b)?)
    }

    /// CRA and CRB as the device holds them. (The Mode register is not read: reading it would
    /// lock the data registers.)
    pub(crate) fn read_config_registers(&mut self) -> Result<[u8; 2], Error<I2C::Error>> {
        let mut b = [0u8; 2];
        self.retry(|i2c, a| i2c.write_read(a, &[Register::ConfigA.addr()], &mut b))
            .map_err(Error::I2c)?;
        Ok(b)
    }

    /// True if CRA and CRB still hold the configuration (false after a brown-out reset, which
    /// brings back the power-on 0x10 / 0x20 and single-measurement mode).
    pub(crate) fn config_intact(&mut self) -> Result<bool, Error<I2C::Error>> {
        let [a, b] = self.read_config_registers()?;
        Ok(a == self.config.cra() && b == self.config.crb())
    }

    /// Writes the configuration and continuous mode again.
    pub(crate) fn restore(&mut self) -> Result<(), Error<I2C::Error>> {
        let c = self.config;
        self.configure(c)?;
        self.set_mode(OperatingMode::Continuous)
    }

    /// The datasheet's self-test (p. 19): with positive, then negative bias, 8-sample average,
    /// 15 Hz, gain 5, continuous mode; the first data set after the gain change is discarded;
    /// each axis must read within 243..=575 counts (negated for negative bias); while an axis
    /// fails, the gain is lowered one step (limits scaled by gain/390) down to gain 7. The
    /// configuration is restored afterwards, also when the bus fails midway.
    pub(crate) fn self_test<D: DelayNs>(
        &mut self,
        delay: &mut D,
    ) -> Result<SelfTestReport, Error<I2C::Error>> {
        let result = self.run_self_test(delay);
        let restored = self.restore();
        let report = result?;
        restored?;
        Ok(report)
    }

    fn run_self_test<D: DelayNs>(
        &mut self,
        delay: &mut D,
    ) -> Result<SelfTestReport, Error<I2C::Error>> {
        let mut report = SelfTestReport {
            gain: Gain::Ga4_7,
            limits: self_test_limits(Gain::Ga4_7),
            positive: Counts::default(),
            negative: Counts::default(),
            positive_ok: false,
            negative_ok: false,
            attempts: 0,
        };
        let mut gain = Gain::Ga4_7;
        loop {
            report.attempts += 1;
            let (lo, hi) = self_test_limits(gain);
            let pos = self.bias_measurement(MeasurementBias::Positive, gain, delay)?;
            let neg = self.bias_measurement(MeasurementBias::Negative, gain, delay)?;
            let in_range = |c: Counts, sign: i16| {
                !c.overflow()
                    && c.as_array()
                        .iter()
                        .all(|&v| (lo..=hi).contains(&(v.saturating_mul(sign))))
            };
            report.gain = gain;
            report.limits = (lo, hi);
            report.positive = pos;
            report.negative = neg;
            report.positive_ok = in_range(pos, 1);
            report.negative_ok = in_range(neg, -1);
            match gain.next_lower() {
                Some(g) if !report.passed() => gain = g,
                _ => return Ok(report),
            }
        }
    }

    fn bias_measurement<D: DelayNs>(
        &mut self,
        bias: MeasurementBias,
        gain: Gain,
        delay: &mut D,
    ) -> Result<Counts, Error<I2C::Error>> {
        let cra = ConfigA {
            averaging: SamplesAveraged::Eight,
            rate: DataRate::Hz15,
            bias,
        };
        self.write_register(Register::ConfigA, cra.bits())?;
        self.write_register(Register::ConfigB, gain.crb())?;
        self.write_register(Register::Mode, OperatingMode::Continuous as u8)?;
        // First data set: still at the previous gain. Discard it.
        delay.delay_ms(10);
        self.read_data_registers()?;
        // Next measurement at 15 Hz: ≈ 67 ms later.
        delay.delay_ms(70);
        self.read_counts()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_hal::i2c::NoAcknowledgeSource;
    use embedded_hal_mock::eh1::delay::NoopDelay;
    use embedded_hal_mock::eh1::i2c::{Mock, Transaction as T};

    const A: u8 = ADDRESS;
    const NACK: ErrorKind = ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address);

    fn id_ok() -> T {
        T::write_read(A, vec![0x0A], vec![b'H', b'4', b'3'])
    }

    #[test]
    fn init_sends_the_exact_datasheet_sequence() {
        let config = Config {
            averaging: SamplesAveraged::Eight,
            rate: DataRate::Hz15,
            gain: Gain::Ga1_3,
        };
        let mut i2c = Mock::new(&[
            id_ok(),
            T::write(A, vec![0x00, 0x70]),
            T::write(A, vec![0x01, 0x20]),
            T::write(A, vec![0x02, 0x00]),
        ]);
        let mut d = Hmc5883l::new(&mut i2c);
        d.init(config).unwrap();
        assert_eq!(d.config(), config);
        // 6 ms + 2 × 66.7 ms at 15 Hz.
        assert_eq!(d.settle_ns(), 6_000_000 + 2 * 66_666_667);
        assert_eq!(
            d.stats(),
            BusStats {
                transactions: 4,
                ..BusStats::default()
            }
        );
        i2c.done();

        // The producer's default: 8-average, 75 Hz (0x78), gain 5 (0xA0).
        let mut i2c = Mock::new(&[
            id_ok(),
            T::write(A, vec![0x00, 0x78]),
            T::write(A, vec![0x01, 0xA0]),
            T::write(A, vec![0x02, 0x00]),
        ]);
        let mut d = Hmc5883l::new(&mut i2c);
        d.init(Config {
            gain: Gain::Ga4_7,
            ..Config::default()
        })
        .unwrap();
        i2c.done();
    }

    #[test]
    fn a_read_is_one_transaction_in_x_z_y_order() {
        let mut i2c = Mock::new(&[T::write_read(
            A,
            vec![0x03],
            vec![0x01, 0x00, 0xFE, 0x70, 0xFF, 0x9C],
        )]);
        let mut d = Hmc5883l::new(&mut i2c);
        let c = d.read_counts().unwrap();
        assert_eq!(
            c,
            Counts {
                x: 256,
                y: -100,
                z: -400
            }
        );
        assert!(!c.overflow());
        i2c.done();
    }

    #[test]
    fn overflow_is_flagged_not_an_error() {
        let mut i2c = Mock::new(&[T::write_read(
            A,
            vec![0x03],
            vec![0x01, 0x00, 0xF0, 0x00, 0xFF, 0x9C],
        )]);
        let mut d = Hmc5883l::new(&mut i2c);
        let c = d.read_counts().unwrap();
        assert_eq!(c.z, -4096);
        assert!(c.overflow());
        i2c.done();
    }

    #[test]
    fn corrupt_data_is_an_error_naming_the_axis() {
        let mut i2c = Mock::new(&[T::write_read(
            A,
            vec![0x03],
            vec![0x7F, 0xFF, 0x00, 0x00, 0x00, 0x00],
        )]);
        let mut d = Hmc5883l::new(&mut i2c);
        let e = d.read_counts().unwrap_err();
        assert!(matches!(
            e,
            Error::Data(DecodeError::OutOfRange { axis: 'X', .. })
        ));
        assert!(e.to_string().contains("X axis reads 32767"), "{e}");
        i2c.done();
    }

    #[test]
    fn nacks_are_retried_with_a_bound_and_counted() {
        let data = vec![0x00, 0x10, 0x00, 0x20, 0x00, 0x30];
        // Two NACKs, then success.
        let mut i2c = Mock::new(&[
            T::write_read(A, vec![0x03], data.clone()).with_error(NACK),
            T::write_read(A, vec![0x03], data.clone())
                .with_error(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Data)),
            T::write_read(A, vec![0x03], data.clone()),
        ]);
        let mut d = Hmc5883l::new(&mut i2c);
        let c = d.read_counts().unwrap();
        assert_eq!((c.x, c.z, c.y), (16, 32, 48));
        assert_eq!(
            d.stats(),
            BusStats {
                transactions: 3,
                retries: 2,
                failures: 0,
                errors_nack: 2,
                errors_other: 0,
            }
        );
        i2c.done();

        // Four NACKs with max_retries = 3: the fourth attempt's error is returned.
        let mut i2c = Mock::new(&[
            T::write_read(A, vec![0x03], data.clone()).with_error(NACK),
            T::write_read(A, vec![0x03], data.clone()).with_error(NACK),
            T::write_read(A, vec![0x03], data.clone()).with_error(NACK),
            T::write_read(A, vec![0x03], data.clone()).with_error(NACK),
        ]);
        let mut d = Hmc5883l::new(&mut i2c);
        assert_eq!(d.read_counts(), Err(Error::I2c(NACK)));
        assert_eq!(
            d.stats(),
            BusStats {
                transactions: 4,
                retries: 3,
                failures: 1,
                errors_nack: 4,
                errors_other: 0,
            }
        );
        i2c.done();

        // With max_retries = 0 a bus error is returned at once.
        let mut i2c = Mock::new(&[T::write(A, vec![0x02, 0x00]).with_error(ErrorKind::Bus)]);
        let mut d = Hmc5883l::new(&mut i2c);
        d.set_max_retries(0);
        assert_eq!(
            d.set_mode(OperatingMode::Continuous),
            Err(Error::I2c(ErrorKind::Bus))
        );
        assert_eq!((d.stats().retries, d.stats().errors_other), (0, 1));
        i2c.done();
    }

    #[test]
    fn linux_other_errors_are_retried_and_counted_as_other() {
        // On a Pi, linux-embedded-hal 0.5 reports a NACK (EREMOTEIO) and a timeout (ETIMEDOUT)
        // as `Other`; a bus error (EIO) as `Bus`. All are retried.
        let data = vec![0x00, 0x10, 0x00, 0x20, 0x00, 0x30];
        let mut i2c = Mock::new(&[
            T::write_read(A, vec![0x03], data.clone()).with_error(ErrorKind::Other),
            T::write_read(A, vec![0x03], data.clone()).with_error(ErrorKind::Bus),
            T::write_read(A, vec![0x03], data.clone()).with_error(NACK),
            T::write_read(A, vec![0x03], data.clone()),
        ]);
        let mut d = Hmc5883l::new(&mut i2c);
        let c = d.read_counts().unwrap();
        assert_eq!((c.x, c.z, c.y), (16, 32, 48));
        assert_eq!(
            d.stats(),
            BusStats {
                transactions: 4,
                retries: 3,
                failures: 0,
                errors_nack: 1,
                errors_other: 2,
            }
        );
        i2c.done();

        // A write failing with Other four times: the error after the bound.
        let mut i2c = Mock::new(&[
            T::write(A, vec![0x02, 0x00]).with_error(ErrorKind::Other),
            T::write(A, vec![0x02, 0x00]).with_error(ErrorKind::Other),
            T::write(A, vec![0x02, 0x00]).with_error(ErrorKind::Other),
            T::write(A, vec![0x02, 0x00]).with_error(ErrorKind::Other),
        ]);
        let mut d = Hmc5883l::new(&mut i2c);
        assert_eq!(
            d.set_mode(OperatingMode::Continuous),
            Err(Error::I2c(ErrorKind::Other))
        );
        assert_eq!(
            (
                d.stats().retries,
                d.stats().failures,
                d.stats().errors_other
            ),
            (3, 1, 4)
        );
        i2c.done();
    }

    #[test]
    fn a_qmc5883l_is_named_plainly_when_the_bus_reports_other() {
        // The Pi case: 0x1E's NACK arrives as `Other`; the probe at 0x0D still runs.
        let mut ex: Vec<T> = (0..4)
            .map(|_| T::write_read(A, vec![0x0A], vec![0, 0, 0]).with_error(ErrorKind::Other))
            .collect();
        ex.push(T::write_read(0x0D, vec![0x0D], vec![0xFF]));
        let mut i2c = Mock::new(&ex);
        let mut d = Hmc5883l::new(&mut i2c);
        let e = d.init(Config::default()).unwrap_err();
        assert_eq!(e, Error::Qmc5883l);
        assert!(e.to_string().contains("carries a QMC5883L"), "{e}");
        assert_eq!((d.stats().errors_other, d.stats().transactions), (4, 5));
        i2c.done();

        // Nothing at either address, both failing with `Other` (timeouts): "no answer".
        let mut ex: Vec<T> = (0..4)
            .map(|_| T::write_read(A, vec![0x0A], vec![0, 0, 0]).with_error(ErrorKind::Other))
            .collect();
        ex.push(T::write_read(0x0D, vec![0x0D], vec![0x00]).with_error(ErrorKind::Other));
        let mut i2c = Mock::new(&ex);
        let mut d = Hmc5883l::new(&mut i2c);
        let e = d.identify().unwrap_err();
        assert_eq!(
            e,
            Error::NotResponding {
                address: A,
                error: ErrorKind::Other
            }
        );
        let msg = e.to_string();
        assert!(
            msg.contains("no HMC5883L answers at I2C address 0x1e")
                && msg.contains("NACK or timeout"),
            "{msg}"
        );
        i2c.done();
    }

    #[test]
    fn identity_mismatch_is_reported_with_the_bytes() {
        let mut i2c = Mock::new(&[T::write_read(A, vec![0x0A], vec![0x00, 0x00, 0x00])]);
        let mut d = Hmc5883l::new(&mut i2c);
        let e = d.init(Config::default()).unwrap_err();
        assert_eq!(
            e,
            Error::WrongDevice {
                address: A,
                id: [0, 0, 0]
            }
        );
        assert!(e.to_string().contains("not an HMC5883L"), "{e}");
        i2c.done();
    }

    #[test]
    fn a_qmc5883l_is_named_plainly() {
        // 0x1E does not answer (4 attempts), the probe at 0x0D reads chip id 0xFF.
        let mut ex: Vec<T> = (0..4)
            .map(|_| T::write_read(A, vec![0x0A], vec![0, 0, 0]).with_error(NACK))
            .collect();
        ex.push(T::write_read(0x0D, vec![0x0D], vec![0xFF]));
        let mut i2c = Mock::new(&ex);
        let mut d = Hmc5883l::new(&mut i2c);
        let e = d.init(Config::default()).unwrap_err();
        assert_eq!(e, Error::Qmc5883l);
        assert!(e.to_string().contains("QMC5883L"), "{e}");
        i2c.done();

        // Nothing at either address: "no HMC5883L answers".
        let mut ex: Vec<T> = (0..4)
            .map(|_| T::write_read(A, vec![0x0A], vec![0, 0, 0]).with_error(NACK))
            .collect();
        ex.push(T::write_read(0x0D, vec![0x0D], vec![0x00]).with_error(NACK));
        let mut i2c = Mock::new(&ex);
        let mut d = Hmc5883l::new(&mut i2c);
        let e = d.identify().unwrap_err();
        assert!(matches!(e, Error::NotResponding { address: A, .. }));
        assert!(e.to_string().contains("no HMC5883L answers"), "{e}");
        i2c.done();
    }

    #[test]
    fn self_test_follows_the_datasheet_and_restores_the_configuration() {
        let bias = |cra: u8, first: [u8; 6], second: [u8; 6]| {
            vec![
                T::write(A, vec![0x00, cra]),
                T::write(A, vec![0x01, 0xA0]),
                T::write(A, vec![0x02, 0x00]),
                T::write_read(A, vec![0x03], first.to_vec()),
                T::write_read(A, vec![0x03], second.to_vec()),
            ]
        };
        // Discarded sets at the old gain (1090: 1.16 Ga → 1264), then 452 / 421 at gain 5.
        let old = crate::decode::encode_counts(Counts {
            x: 1264,
            y: 1264,
            z: 1177,
        });
        let pos = crate::decode::encode_counts(Counts {
            x: 452,
            y: 450,
            z: 421,
        });
        let neg = crate::decode::encode_counts(Counts {
            x: -455,
            y: -449,
            z: -420,
        });
        let mut ex = bias(0x71, old, pos);
        ex.extend(bias(0x72, old, neg));
        ex.extend([
            T::write(A, vec![0x00, 0x78]),
            T::write(A, vec![0x01, 0x20]),
            T::write(A, vec![0x02, 0x00]),
        ]);
        let mut i2c = Mock::new(&ex);
        let mut d = Hmc5883l::new(&mut i2c);
        let r = d.self_test(&mut NoopDelay::new()).unwrap();
        assert!(r.passed(), "{r:?}");
        assert_eq!((r.gain, r.limits, r.attempts), (Gain::Ga4_7, (243, 575), 1));
        assert_eq!(r.positive.z, 421);
        assert_eq!(r.negative.x, -455);
        assert_eq!(d.config(), Config::default());
        i2c.done();
    }

    #[test]
    fn config_check_reads_cra_and_crb_only() {
        let mut i2c = Mock::new(&[
            T::write_read(A, vec![0x00], vec![0x78, 0x20]),
            T::write_read(A, vec![0x00], vec![0x10, 0x20]),
        ]);
        let mut d = Hmc5883l::new(&mut i2c);
        assert!(d.config_intact().unwrap());
        assert!(
            !d.config_intact().unwrap(),
            "power-on CRA 0x10 after a brown-out"
        );
        i2c.done();
    }
}
