//! Byte-exact decoders (and encoders, for the simulator) of the PX4Flow's two I2C frames.
//!
//! Pure and `core`-only: no I/O, no allocation, no `std`. Layouts per `i2c_frame.h`
//! (little-endian, as the STM32 stores them):
//!
//! `i2c_frame` (register 0x00, 22 bytes, no padding)
//!
//! | off | type | field |
//! |---|---|---|
//! | 0 | u16 | frame_count |
//! | 2, 4 | i16 | pixel_flow_x_sum, pixel_flow_y_sum (latest frame, decipixels) |
//! | 6, 8 | i16 | flow_comp_m_x, flow_comp_m_y (mm/s) |
//! | 10 | i16 | qual |
//! | 12, 14, 16 | i16 | gyro_x/y/z_rate (firmware scaling, not rad/s) |
//! | 18 | u8 | gyro_range (index 0/1/2) |
//! | 19 | u8 | sonar_timestamp (ms, saturates at 255) |
//! | 20 | i16 | ground_distance (mm, negative = unknown) |
//!
//! `i2c_integral_frame` (register 0x16, 25 data bytes, sizeof 28)
//!
//! | off | type | field |
//! |---|---|---|
//! | 0 | u16 | frame_count_since_last_readout |
//! | 2, 4 | i16 | pixel_flow_x_integral, pixel_flow_y_integral (rad × 1e4) |
//! | 6, 8, 10 | i16 | gyro_x/y/z_rate_integral (rad × 1e4) |
//! | 12 | u32 | integration_timespan (µs) |
//! | 16 | u32 | sonar_timestamp (µs since the last sonar update) |
//! | 20 | u16 | ground_distance (mm) |
//! | 22 | i16 | gyro_temperature (centi-°C) |
//! | 24 | u8 | qual |
//! | 25..28 | — | padding |

#[cfg(test)]
use crate::registers::INTEGRAL_FRAME_DATA_SIZE;
use crate::registers::{FRAME_SIZE, INTEGRAL_FRAME_SIZE};

fn u16_at(b: &[u8], off: usize) -> u16 {
    u16::from_le_bytes([b[off], b[off + 1]])
}
fn i16_at(b: &[u8], off: usize) -> i16 {
    i16::from_le_bytes([b[off], b[off + 1]])
}
fn u32_at(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes([b[off], b[off + 1], b[off + 2], b[off + 3]])
}
fn put(b: &mut [u8], off: usize, v: &[u8]) {
    b[off..off + v.len()].copy_from_slice(v);
}

/// A buffer too short for the frame it should hold.
#[cfg(test)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct TooShort {
    pub len: usize,
    pub need: usize,
}

#[cfg(test)]
impl core::fmt::Display for TooShort {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{} bytes, need at least {}", self.len, self.need)
    }
}

/// `i2c_integral_frame`: everything the firmware accumulated since the last complete readout.
///
/// Axis convention of the firmware: the flow integrals are *swapped and signed* so that they
/// line up with the gyro axes (`x = +pixel_flow_y / f`, `y = −pixel_flow_x / f`; gyro
/// `x = y_sensor`, `y = −x_sensor`): a pure rotation of the board gives flow ≈ gyro, and
/// flow − gyro is the translational part (PX4 convention; the EKF negates both).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct IntegralFrame {
    /// Frames with quality > 0 accumulated since the last readout (0: nothing new).
    pub frame_count_since_last_readout: u16,
    /// Flow integral about the board's x axis (rad × 1e4).
    pub pixel_flow_x_integral: i16,
    /// Flow integral about the board's y axis (rad × 1e4).
    pub pixel_flow_y_integral: i16,
    /// Gyro integrals about the board's x, y, z axes (rad × 1e4), over the same valid frames.
    pub gyro_x_rate_integral: i16,
    pub gyro_y_rate_integral: i16,
    pub gyro_z_rate_integral: i16,
    /// Sum of the frame intervals of the accumulated frames (µs).
    pub integration_timespan_us: u32,
    /// Time since the last sonar update (µs).
    pub sonar_timestamp_us: u32,
    /// Sonar ground distance (mm); 0 when the sonar has no valid reading.
    pub ground_distance_mm: u16,
    /// Gyro die temperature (centi-°C).
    pub gyro_temperature_centi_c: i16,
    /// Mean quality of the accumulated frames, 0 (bad) .. 255.
    pub quality: u8,
}

impl IntegralFrame {
    /// Decodes the 28 bytes read from register 0x16 (the padding is ignored).
    pub fn from_bytes(b: &[u8; INTEGRAL_FRAME_SIZE]) -> Self {
        Self {
            frame_count_since_last_readout: u16_at(b, 0),
            pixel_flow_x_integral: i16_at(b, 2),
            pixel_flow_y_integral: i16_at(b, 4),
            gyro_x_rate_integral: i16_at(b, 6),
            gyro_y_rate_integral: i16_at(b, 8),
            gyro_z_rate_integral: i16_at(b, 10),
            integration_timespan_us: u32_at(b, 12),
            sonar_timestamp_us: u32_at(b, 16),
            ground_distance_mm: u16_at(b, 20),
            gyro_temperature_centi_c: i16_at(b, 22),
            quality: b[24],
        }
    }

    /// Decodes from a slice holding at least the 25 data bytes.
    #[cfg(test)]
    pub(crate) fn parse(b: &[u8]) -> Result<Self, TooShort> {
        if b.len() < INTEGRAL_FRAME_DATA_SIZE {
            return Err(TooShort {
                len: b.len(),
                need: INTEGRAL_FRAME_DATA_SIZE,
            });
        }
        let mut full = [0u8; INTEGRAL_FRAME_SIZE];
        let n = b.len().min(INTEGRAL_FRAME_SIZE);
        full[..n].copy_from_slice(&b[..n]);
        Ok(Self::from_bytes(&full))
    }

    /// The 28 bytes the firmware sends (padding zero).
    pub fn to_bytes(&self) -> [u8; INTEGRAL_FRAME_SIZE] {
        let mut b = [0u8; INTEGRAL_FRAME_SIZE];
        put(
            &mut b,
            0,
            &self.frame_count_since_last_readout.to_le_bytes(),
        );
        put(&mut b, 2, &self.pixel_flow_x_integral.to_le_bytes());
        put(&mut b, 4, &self.pixel_flow_y_integral.to_le_bytes());
        put(&mut b, 6, &self.gyro_x_rate_integral.to_le_bytes());
        put(&mut b, 8, &self.gyro_y_rate_integral.to_le_bytes());
        put(&mut b, 10, &self.gyro_z_rate_integral.to_le_bytes());
        put(&mut b, 12, &self.integration_timespan_us.to_le_bytes());
        put(&mut b, 16, &self.sonar_timestamp_us.to_le_bytes());
        put(&mut b, 20, &self.ground_distance_mm.to_le_bytes());
        put(&mut b, 22, &self.gyro_temperature_centi_c.to_le_bytes());
        b[24] = self.quality;
        b
    }

    /// Nothing was accumulated since the last readout.
    pub(crate) fn is_stale(&self) -> bool {
        self.frame_count_since_last_readout == 0
    }
}

/// `i2c_frame`: the firmware's latest-frame summary (register 0x00).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Frame {
    /// +1 per firmware flow update since boot.
    pub frame_count: u16,
    /// Flow of the *latest* frame × 10 (decipixels), despite the name.
    pub pixel_flow_x_sum: i16,
    pub pixel_flow_y_sum: i16,
    /// Firmware velocity (mm/s), 0 without a valid sonar reading.
    pub flow_comp_m_x: i16,
    pub flow_comp_m_y: i16,
    pub qual: i16,
    /// `rate × scaling_factor[range]` (8.75 / 17.5 / 70): non-standard units.
    pub gyro_x_rate: i16,
    pub gyro_y_rate: i16,
    pub gyro_z_rate: i16,
    /// Index 0/1/2 = ±250 / 500 / 2000 °/s.
    pub gyro_range: u8,
    /// ms since the last sonar update, saturating at 255.
    pub sonar_timestamp_ms: u8,
    /// mm; negative = unknown.
    pub ground_distance_mm: i16,
}

impl Frame {
    pub(crate) fn from_bytes(b: &[u8; FRAME_SIZE]) -> Self {
        Self {
            frame_count: u16_at(b, 0),
            pixel_flow_x_sum: i16_at(b, 2),
            pixel_flow_y_sum: i16_at(b, 4),
            flow_comp_m_x: i16_at(b, 6),
            flow_comp_m_y: i16_at(b, 8),
            qual: i16_at(b, 10),
            gyro_x_rate: i16_at(b, 12),
            gyro_y_rate: i16_at(b, 14),
            gyro_z_rate: i16_at(b, 16),
            gyro_range: b[18],
            sonar_timestamp_ms: b[19],
            ground_distance_mm: i16_at(b, 20),
        }
    }

    #[cfg(test)]
    pub(crate) fn parse(b: &[u8]) -> Result<Self, TooShort> {
        let arr: &[u8; FRAME_SIZE] =
            b.get(..FRAME_SIZE)
                .and_then(|s| s.try_into().ok())
                .ok_or(TooShort {
                    len: b.len(),
                    need: FRAME_SIZE,
                })?;
        Ok(Self::from_bytes(arr))
    }

    pub(crate) fn to_bytes(self) -> [u8; FRAME_SIZE] {
        let mut b = [0u8; FRAME_SIZE];
        put(&mut b, 0, &self.frame_count.to_le_bytes());
        put(&mut b, 2, &self.pixel_flow_x_sum.to_le_bytes());
        put(&mut b, 4, &self.pixel_flow_y_sum.to_le_bytes());
        put(&mut b, 6, &self.flow_comp_m_x.to_le_bytes());
        put(&mut b, 8, &self.flow_comp_m_y.to_le_bytes());
        put(&mut b, 10, &self.qual.to_le_bytes());
        put(&mut b, 12, &self.gyro_x_rate.to_le_bytes());
        put(&mut b, 14, &self.gyro_y_rate.to_le_bytes());
        put(&mut b, 16, &self.gyro_z_rate.to_le_bytes());
        b[18] = self.gyro_range;
        b[19] = self.sonar_timestamp_ms;
        put(&mut b, 20, &self.ground_distance_mm.to_le_bytes());
        b
    }
}

/// Why a frame that arrived without a bus error is not believable. The Raspberry Pi's I2C
/// controller corrupts bytes silently when the slave stretches the clock, so every frame goes
/// through [`FrameCheck::check`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corruption {
    /// Every byte 0xFF: nobody drove SDA (device gone mid-read, or SDA stuck high).
    AllOnes,
    /// Frame count 0 but non-zero integrals, window or quality (the firmware zeroes them all).
    StaleWithData,
    /// Frames accumulated but quality 0 or an empty window (only quality > 0 frames count).
    FramesWithoutQualityOrTime,
    /// More than one frame per millisecond of window, or more than a second per frame.
    ImplausibleFrameRate,
    /// A flow integral beyond what the block-matching search window can produce.
    FlowBeyondSearchWindow,
    /// A gyro integral beyond the gyro's largest full-scale range.
    GyroBeyondRange,
    /// Gyro temperature outside the L3GD20's −40..85 °C.
    TemperatureOutOfRange,
}

impl Corruption {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            Self::AllOnes => "all bytes 0xff",
            Self::StaleWithData => "frame count 0 with non-zero data",
            Self::FramesWithoutQualityOrTime => "frames accumulated without quality or time",
            Self::ImplausibleFrameRate => "implausible frame count for the window",
            Self::FlowBeyondSearchWindow => "flow beyond the search window",
            Self::GyroBeyondRange => "gyro beyond full scale",
            Self::TemperatureOutOfRange => "gyro temperature out of range",
        }
    }
}

/// Plausibility limits for integral frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameCheck {
    /// Largest flow one frame can contribute (rad × 1e4): search window (8 + 0.5 px) / f_px,
    /// with a margin.
    pub max_flow_per_frame_e4: f64,
    /// Largest gyro rate (rad/s): the ±2000 °/s range, with a margin.
    pub max_gyro_rps: f64,
}

/// Block-matching search radius of the firmware (`PARAM_MAX_FLOW_PIXEL` 8 + half a pixel).
pub(crate) const SEARCH_WINDOW_PX: f64 = 8.5;

impl FrameCheck {
    /// Limits for a firmware configured with focal length `focal_length_px`.
    pub fn new(focal_length_px: f64) -> Self {
        Self {
            max_flow_per_frame_e4: 1.1 * SEARCH_WINDOW_PX / focal_length_px * 1e4,
            max_gyro_rps: 1.1 * 2000.0 * core::f64::consts::PI / 180.0,
        }
    }

    /// `Ok` if the frame is believable.
    pub fn check(
        &self,
        raw: &[u8; INTEGRAL_FRAME_SIZE],
        f: &IntegralFrame,
    ) -> Result<(), Corruption> {
        if raw.iter().all(|&b| b == 0xff) {
            return Err(Corruption::AllOnes);
        }
        if !(-4000..=8500).contains(&f.gyro_temperature_centi_c) {
            return Err(Corruption::TemperatureOutOfRange);
        }
        let n = f.frame_count_since_last_readout;
        if n == 0 {
            let data = f.pixel_flow_x_integral != 0
                || f.pixel_flow_y_integral != 0
                || f.gyro_x_rate_integral != 0
                || f.gyro_y_rate_integral != 0
                || f.gyro_z_rate_integral != 0
                || f.integration_timespan_us != 0
                || f.quality != 0;
            return if data {
                Err(Corruption::StaleWithData)
            } else {
                Ok(())
            };
        }
        if f.quality == 0 || f.integration_timespan_us == 0 {
            return Err(Corruption::FramesWithoutQualityOrTime);
        }
        let t_us = f.integration_timespan_us as u64;
        if t_us < n as u64 * 1_000 || t_us > n as u64 * 1_000_000 {
            return Err(Corruption::ImplausibleFrameRate);
        }
        let max_flow = n as f64 * self.max_flow_per_frame_e4 + 1.0;
        if (f.pixel_flow_x_integral as f64).abs() > max_flow
            || (f.pixel_flow_y_integral as f64).abs() > max_flow
        {
            return Err(Corruption::FlowBeyondSearchWindow);
        }
        let max_gyro = self.max_gyro_rps * t_us as f64 * 1e-6 * 1e4 + 1.0;
        if (f.gyro_x_rate_integral as f64).abs() > max_gyro
            || (f.gyro_y_rate_integral as f64).abs() > max_gyro
            || (f.gyro_z_rate_integral as f64).abs() > max_gyro
        {
            return Err(Corruption::GyroBeyondRange);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An integral frame written out by hand from the `i2c_frame.h` table.
    #[rustfmt::skip]
    const INTEGRAL: [u8; 28] = [
        0x02, 0x00,             // frame_count_since_last_readout = 2
        0xc8, 0x00,             // pixel_flow_x_integral = 200
        0x9c, 0xff,             // pixel_flow_y_integral = -100
        0x05, 0x00,             // gyro_x_rate_integral = 5
        0xfd, 0xff,             // gyro_y_rate_integral = -3
        0x0a, 0x00,             // gyro_z_rate_integral = 10
        0x88, 0x13, 0x00, 0x00, // integration_timespan = 5000 µs
        0x40, 0x0d, 0x03, 0x00, // sonar_timestamp = 200000 µs
        0x2c, 0x01,             // ground_distance = 300 mm
        0x8c, 0x0c,             // gyro_temperature = 3212 centi-°C
        0xb4,                   // qual = 180
        0xaa, 0xbb, 0xcc,       // padding (ignored)
    ];

    #[test]
    fn integral_frame_decodes_byte_exact() {
        let f = IntegralFrame::from_bytes(&INTEGRAL);
        assert_eq!(
            f,
            IntegralFrame {
                frame_count_since_last_readout: 2,
                pixel_flow_x_integral: 200,
                pixel_flow_y_integral: -100,
                gyro_x_rate_integral: 5,
                gyro_y_rate_integral: -3,
                gyro_z_rate_integral: 10,
                integration_timespan_us: 5_000,
                sonar_timestamp_us: 200_000,
                ground_distance_mm: 300,
                gyro_temperature_centi_c: 3212,
                quality: 180,
            }
        );
        // Re-encoding gives the same 25 data bytes and zero padding.
        let b = f.to_bytes();
        assert_eq!(b[..25], INTEGRAL[..25]);
        assert_eq!(b[25..], [0, 0, 0]);
        // 25 bytes (the data without padding) decode the same; 24 are too few.
        assert_eq!(IntegralFrame::parse(&INTEGRAL[..25]), Ok(f));
        assert_eq!(
            IntegralFrame::parse(&INTEGRAL[..24]),
            Err(TooShort { len: 24, need: 25 })
        );
    }

    #[test]
    fn i2c_frame_decodes_byte_exact() {
        #[rustfmt::skip]
        let raw: [u8; 22] = [
            0x39, 0x30,  // frame_count = 12345
            0xf6, 0xff,  // pixel_flow_x_sum = -10
            0x14, 0x00,  // pixel_flow_y_sum = 20
            0x20, 0x03,  // flow_comp_m_x = 800 mm/s
            0x00, 0x80,  // flow_comp_m_y = -32768
            0xff, 0x00,  // qual = 255
            0x01, 0x00,  // gyro_x_rate = 1
            0x02, 0x00,  // gyro_y_rate = 2
            0xfe, 0xff,  // gyro_z_rate = -2
            0x02,        // gyro_range = 2 (2000 °/s)
            0xff,        // sonar_timestamp = 255 ms (saturated)
            0xff, 0xff,  // ground_distance = -1 (unknown)
        ];
        let f = Frame::parse(&raw).unwrap();
        assert_eq!(f.frame_count, 12345);
        assert_eq!((f.pixel_flow_x_sum, f.pixel_flow_y_sum), (-10, 20));
        assert_eq!((f.flow_comp_m_x, f.flow_comp_m_y), (800, i16::MIN));
        assert_eq!(f.qual, 255);
        assert_eq!((f.gyro_x_rate, f.gyro_y_rate, f.gyro_z_rate), (1, 2, -2));
        assert_eq!((f.gyro_range, f.sonar_timestamp_ms), (2, 255));
        assert_eq!(f.ground_distance_mm, -1);
        assert_eq!(f.to_bytes(), raw);
        assert_eq!(
            Frame::parse(&raw[..21]),
            Err(TooShort { len: 21, need: 22 })
        );
    }

    #[test]
    fn plausibility_checks_catch_corrupt_frames() {
        let check = FrameCheck::new(666.7);
        let good = IntegralFrame::from_bytes(&INTEGRAL);
        assert_eq!(check.check(&INTEGRAL, &good), Ok(()));
        assert_eq!(
            check.check(&[0xff; 28], &IntegralFrame::from_bytes(&[0xff; 28])),
            Err(Corruption::AllOnes)
        );

        let with = |m: &dyn Fn(&mut IntegralFrame)| {
            let mut f = good;
            m(&mut f);
            check.check(&f.to_bytes(), &f)
        };
        // A stale frame is all zeros (apart from sonar and temperature).
        let stale = |f: &mut IntegralFrame| {
            f.frame_count_since_last_readout = 0;
            f.pixel_flow_x_integral = 0;
            f.pixel_flow_y_integral = 0;
            f.gyro_x_rate_integral = 0;
            f.gyro_y_rate_integral = 0;
            f.gyro_z_rate_integral = 0;
            f.integration_timespan_us = 0;
            f.quality = 0;
        };
        assert_eq!(with(&stale), Ok(()));
        assert_eq!(
            with(&|f| {
                stale(f);
                f.gyro_z_rate_integral = 1;
            }),
            Err(Corruption::StaleWithData)
        );
        assert_eq!(
            with(&|f| f.quality = 0),
            Err(Corruption::FramesWithoutQualityOrTime)
        );
        assert_eq!(
            with(&|f| f.integration_timespan_us = 1_500),
            Err(Corruption::ImplausibleFrameRate)
        );
        // One frame can give at most 8.5 px / 666.7 px × 1.1 = 140e-4 rad: 200 needs two.
        assert_eq!(
            with(&|f| f.frame_count_since_last_readout = 1),
            Err(Corruption::FlowBeyondSearchWindow)
        );
        // 10000e-4 rad in 5 ms is 200 rad/s, beyond ±2000 °/s.
        assert_eq!(
            with(&|f| f.gyro_z_rate_integral = 10_000),
            Err(Corruption::GyroBeyondRange)
        );
        assert_eq!(
            with(&|f| f.gyro_temperature_centi_c = 9000),
            Err(Corruption::TemperatureOutOfRange)
        );
    }
}
