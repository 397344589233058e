//! HMC5883L register map and typed configuration (Honeywell datasheet pp. 11–19).
//!
//! `no_std`-clean: `core` only.

/// 7-bit I2C address of the HMC5883L (0x3C write / 0x3D read).
pub(crate) const ADDRESS: u8 = 0x1E;

/// 7-bit address of the QMC5883L, the chip many "GY-271 / HMC5883L" boards actually carry.
pub(crate) const QMC5883L_ADDRESS: u8 = 0x0D;
/// QMC5883L chip-id register and the value it reads.
pub(crate) const QMC5883L_CHIP_ID_REGISTER: u8 = 0x0D;
pub(crate) const QMC5883L_CHIP_ID: u8 = 0xFF;

/// The identification registers A, B, C read `"H43"`.
pub(crate) const IDENTITY: [u8; 3] = *b"H43";

/// An axis reads −4096 (0xF000) on an ADC overflow/underflow or a bias-math overflow.
pub(crate) const OVERFLOW_COUNTS: i16 = -4096;
/// Valid data range of every axis (0xF800..=0x07FF).
pub(crate) const COUNTS_MIN: i16 = -2048;
pub(crate) const COUNTS_MAX: i16 = 2047;

/// Time from a mode write (or a rate period) to the measurement being in the data registers:
/// the datasheet's "wait 6 ms".
pub(crate) const MEASUREMENT_TIME_NS: u64 = 6_000_000;

/// Register addresses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
// The whole map, as the datasheet lists it, though only some registers are addressed by name.
#[allow(dead_code)]
pub(crate) enum Register {
    ConfigA = 0x00,
    ConfigB = 0x01,
    Mode = 0x02,
    /// First of the six data registers, in wire order X MSB, X LSB, Z MSB, Z LSB, Y MSB, Y LSB.
    DataXMsb = 0x03,
    DataXLsb = 0x04,
    DataZMsb = 0x05,
    DataZLsb = 0x06,
    DataYMsb = 0x07,
    DataYLsb = 0x08,
    Status = 0x09,
    IdA = 0x0A,
    IdB = 0x0B,
    IdC = 0x0C,
}

impl Register {
    pub(crate) const fn addr(self) -> u8 {
        self as u8
    }
}

/// Number of registers (0x00..=0x0C).
pub(crate) const REGISTER_COUNT: usize = 13;

/// Status register bits.
pub(crate) mod status {
    /// Data-output registers locked: set after a partial 6-byte read or a Mode-register read,
    /// cleared when all six bytes are read, the Mode register or CRA is written.
    pub(crate) const LOCK: u8 = 1 << 1;
    /// Set when all six data registers have been written.
    pub(crate) const RDY: u8 = 1 << 0;
}

/// CRA bits 6–5 (MA): samples averaged per measurement output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum SamplesAveraged {
    One = 0b00,
    Two = 0b01,
    Four = 0b10,
    Eight = 0b11,
}

impl SamplesAveraged {
    pub(crate) const fn count(self) -> u8 {
        1 << (self as u8)
    }
    pub(crate) fn from_count(n: u8) -> Option<Self> {
        match n {
            1 => Some(Self::One),
            2 => Some(Self::Two),
            4 => Some(Self::Four),
            8 => Some(Self::Eight),
            _ => None,
        }
    }
    const fn from_bits(b: u8) -> Self {
        match b & 0b11 {
            0b00 => Self::One,
            0b01 => Self::Two,
            0b10 => Self::Four,
            _ => Self::Eight,
        }
    }
}

/// CRA bits 4–2 (DO): typical output rate in continuous-measurement mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum DataRate {
    Hz0_75 = 0b000,
    Hz1_5 = 0b001,
    Hz3 = 0b010,
    Hz7_5 = 0b011,
    /// Power-on default.
    Hz15 = 0b100,
    Hz30 = 0b101,
    Hz75 = 0b110,
}

impl DataRate {
    pub(crate) const ALL: [Self; 7] = [
        Self::Hz0_75,
        Self::Hz1_5,
        Self::Hz3,
        Self::Hz7_5,
        Self::Hz15,
        Self::Hz30,
        Self::Hz75,
    ];

    pub(crate) const fn hz(self) -> f64 {
        match self {
            Self::Hz0_75 => 0.75,
            Self::Hz1_5 => 1.5,
            Self::Hz3 => 3.0,
            Self::Hz7_5 => 7.5,
            Self::Hz15 => 15.0,
            Self::Hz30 => 30.0,
            Self::Hz75 => 75.0,
        }
    }

    /// Measurement period in ns (1/rate, rounded).
    pub(crate) const fn period_ns(self) -> u64 {
        match self {
            Self::Hz0_75 => 1_333_333_333,
            Self::Hz1_5 => 666_666_667,
            Self::Hz3 => 333_333_333,
            Self::Hz7_5 => 133_333_333,
            Self::Hz15 => 66_666_667,
            Self::Hz30 => 33_333_333,
            Self::Hz75 => 13_333_333,
        }
    }

    /// The rate whose nominal value is `hz` (exactly one of the seven).
    pub(crate) fn from_hz(hz: f64) -> Option<Self> {
        Self::ALL.into_iter().find(|r| (r.hz() - hz).abs() < 1e-9)
    }

    /// DO = 111 is reserved; it decodes as `None`.
    const fn from_bits(b: u8) -> Option<Self> {
        match b & 0b111 {
            0b000 => Some(Self::Hz0_75),
            0b001 => Some(Self::Hz1_5),
            0b010 => Some(Self::Hz3),
            0b011 => Some(Self::Hz7_5),
            0b100 => Some(Self::Hz15),
            0b101 => Some(Self::Hz30),
            0b110 => Some(Self::Hz75),
            _ => None,
        }
    }
}

/// CRA bits 1–0 (MS): measurement configuration (bias for the self-test).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub(crate) enum MeasurementBias {
    Normal = 0b00,
    /// The offset straps add ≈ +1.1 Ga; the output is (with bias) − (without).
    Positive = 0b01,
    Negative = 0b10,
}

/// CRB bits 7–5 (GN): gain.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
#[repr(u8)]
pub enum Gain {
    /// ±0.88 Ga, 1370 LSB/Ga
    Ga0_88 = 0,
    /// ±1.3 Ga, 1090 LSB/Ga (power-on default)
    Ga1_3 = 1,
    /// ±1.9 Ga, 820 LSB/Ga
    Ga1_9 = 2,
    /// ±2.5 Ga, 660 LSB/Ga
    Ga2_5 = 3,
    /// ±4.0 Ga, 440 LSB/Ga
    Ga4_0 = 4,
    /// ±4.7 Ga, 390 LSB/Ga (the self-test gain)
    Ga4_7 = 5,
    /// ±5.6 Ga, 330 LSB/Ga
    Ga5_6 = 6,
    /// ±8.1 Ga, 230 LSB/Ga
    Ga8_1 = 7,
}

impl Gain {
    pub(crate) const ALL: [Self; 8] = [
        Self::Ga0_88,
        Self::Ga1_3,
        Self::Ga1_9,
        Self::Ga2_5,
        Self::Ga4_0,
        Self::Ga4_7,
        Self::Ga5_6,
        Self::Ga8_1,
    ];

    pub(crate) const fn lsb_per_gauss(self) -> u32 {
        match self {
            Self::Ga0_88 => 1370,
            Self::Ga1_3 => 1090,
            Self::Ga1_9 => 820,
            Self::Ga2_5 => 660,
            Self::Ga4_0 => 440,
            Self::Ga4_7 => 390,
            Self::Ga5_6 => 330,
            Self::Ga8_1 => 230,
        }
    }

    pub(crate) fn from_lsb_per_gauss(lsb: u32) -> Option<Self> {
        Self::ALL.into_iter().find(|g| g.lsb_per_gauss() == lsb)
    }

    /// The next lower sensitivity (larger range), if any.
    pub(crate) fn next_lower(self) -> Option<Self> {
        Self::ALL.get(self as usize + 1).copied()
    }

    pub(crate) const fn crb(self) -> u8 {
        (self as u8) << 5
    }

    pub(crate) const fn from_crb(crb: u8) -> Self {
        match crb >> 5 {
            0 => Self::Ga0_88,
            1 => Self::Ga1_3,
            2 => Self::Ga1_9,
            3 => Self::Ga2_5,
            4 => Self::Ga4_0,
            5 => Self::Ga4_7,
            6 => Self::Ga5_6,
            _ => Self::Ga8_1,
        }
    }
}

/// Mode register bits 1–0 (MD). Bit 7 (HS) selects 3.4 MHz I2C and is never set here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
// Every MD encoding the datasheet defines, though only continuous mode is set.
#[allow(dead_code)]
pub(crate) enum OperatingMode {
    Continuous = 0b00,
    /// Power-on default: one measurement, then idle.
    Single = 0b01,
    Idle = 0b10,
}

impl OperatingMode {}

/// Configuration register A.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ConfigA {
    pub averaging: SamplesAveraged,
    pub rate: DataRate,
    pub bias: MeasurementBias,
}

impl ConfigA {
    /// Power-on value 0x10: 1 sample, 15 Hz, normal.
    pub(crate) const POWER_ON: u8 = 0x10;

    pub(crate) const fn bits(self) -> u8 {
        ((self.averaging as u8) << 5) | ((self.rate as u8) << 2) | self.bias as u8
    }

    /// `None` for the reserved rate 111 or bias 11, or bit 7 set.
    pub(crate) fn from_bits(b: u8) -> Option<Self> {
        let bias = match b & 0b11 {
            0b00 => MeasurementBias::Normal,
            0b01 => MeasurementBias::Positive,
            0b10 => MeasurementBias::Negative,
            _ => return None,
        };
        if b & 0x80 != 0 {
            return None;
        }
        Some(Self {
            averaging: SamplesAveraged::from_bits(b >> 5),
            rate: DataRate::from_bits(b >> 2)?,
            bias,
        })
    }
}

/// The measurement configuration the driver writes: CRA, CRB, and continuous mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Config {
    pub averaging: SamplesAveraged,
    pub rate: DataRate,
    pub gain: Gain,
}

impl Default for Config {
    /// 8-sample average, 75 Hz, ±1.3 Ga (1090 LSB/Ga), as ArduPilot's HMC5883L driver.
    fn default() -> Self {
        Self {
            averaging: SamplesAveraged::Eight,
            rate: DataRate::Hz75,
            gain: Gain::Ga1_3,
        }
    }
}

impl Config {
    pub(crate) const fn cra(&self) -> u8 {
        ConfigA {
            averaging: self.averaging,
            rate: self.rate,
            bias: MeasurementBias::Normal,
        }
        .bits()
    }
    pub(crate) const fn crb(&self) -> u8 {
        self.gain.crb()
    }
}

/// Self-test bias field (gauss) the offset straps produce, per the datasheet: X and Y 1.16,
/// Z 1.08 (≈ +452 / +421 counts at gain 5).
pub(crate) const SELF_TEST_BIAS_GAUSS: [f64; 3] = [1.16, 1.16, 1.08];
/// Acceptance limits at gain 5 (390 LSB/Ga), counts; at other gains scale by gain/390.
pub(crate) const SELF_TEST_LIMITS_GAIN5: (i16, i16) = (243, 575);

/// Self-test limits (counts) at `gain`: the gain-5 limits scaled by gain / 390.
pub(crate) fn self_test_limits(gain: Gain) -> (i16, i16) {
    let g = gain.lsb_per_gauss() as f64 / 390.0;
    let (lo, hi) = SELF_TEST_LIMITS_GAIN5;
    (
        libm::round(lo as f64 * g) as i16,
        libm::round(hi as f64 * g) as i16,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn register_bits_match_the_datasheet() {
        // The datasheet's init example: CRA 0x70 = 8-average, 15 Hz, normal.
        let a = ConfigA {
            averaging: SamplesAveraged::Eight,
            rate: DataRate::Hz15,
            bias: MeasurementBias::Normal,
        };
        assert_eq!(a.bits(), 0x70);
        // Self-test: 0x71 positive bias; 0x72 negative.
        assert_eq!(
            ConfigA {
                bias: MeasurementBias::Positive,
                ..a
            }
            .bits(),
            0x71
        );
        assert_eq!(
            ConfigA {
                bias: MeasurementBias::Negative,
                ..a
            }
            .bits(),
            0x72
        );
        assert_eq!(ConfigA::from_bits(0x70), Some(a));
        assert_eq!(
            ConfigA::from_bits(ConfigA::POWER_ON).unwrap().rate,
            DataRate::Hz15
        );
        assert_eq!(ConfigA::from_bits(0x1C), None, "DO = 111 is reserved");
        assert_eq!(ConfigA::from_bits(0x73), None, "MS = 11 is reserved");
        // 8-average, 75 Hz: 0x78 (ArduPilot's setting).
        assert_eq!(Config::default().cra(), 0x78);
        // CRB 0x20 = 1090 LSB/Ga, 0xA0 = gain 5 = 390 LSB/Ga.
        assert_eq!(Gain::Ga1_3.crb(), 0x20);
        assert_eq!(Gain::Ga4_7.crb(), 0xA0);
        assert_eq!(Gain::from_crb(0xA0).lsb_per_gauss(), 390);
        assert_eq!(Gain::from_lsb_per_gauss(230), Some(Gain::Ga8_1));
        assert_eq!(Gain::from_lsb_per_gauss(1000), None);
        assert_eq!(Gain::Ga8_1.next_lower(), None);
        assert_eq!(DataRate::from_hz(75.0), Some(DataRate::Hz75));
        assert_eq!(DataRate::from_hz(100.0), None);
        assert_eq!(SamplesAveraged::from_count(8).map(|a| a.count()), Some(8));
    }

    #[test]
    fn self_test_limits_scale_with_gain() {
        assert_eq!(self_test_limits(Gain::Ga4_7), (243, 575));
        // The datasheet's example for gain 6: 243·330/390 = 206, 575·330/390 = 487.
        assert_eq!(self_test_limits(Gain::Ga5_6), (206, 487));
        // Expected counts at gain 5 are inside: 1.16·390 = 452, 1.08·390 = 421.
        let (lo, hi) = self_test_limits(Gain::Ga4_7);
        for g in SELF_TEST_BIAS_GAUSS {
            let c = libm::round(g * 390.0) as i16;
            assert!((lo..=hi).contains(&c));
        }
    }
}
