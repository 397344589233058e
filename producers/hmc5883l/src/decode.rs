//! The decoder: the six data-register bytes → counts → gauss → body frame → calibrated field and
//! heading. Pure and `no_std`-clean (`core` and `libm` only); the hardware, simulator and replay
//! backends all run exactly this code.
//!
//! Conventions (see the crate docs):
//! * sensor axes are the chip's X, Y, Z; the wire order is X, Z, Y, big-endian i16;
//! * the body frame is FRD (x forward, y right, z down); [`AxisRemap`] maps sensor → body;
//! * heading is clockwise from magnetic north, `atan2(−w_y, w_x)` for a level sensor, in
//!   [0, 2π); the true heading adds the declination (east positive).

#[cfg(test)]
use core::f64::consts::PI;
use core::f64::consts::TAU;
use core::fmt;

use crate::registers::{COUNTS_MAX, COUNTS_MIN, OVERFLOW_COUNTS};

/// Raw counts in sensor axes (the wire order X, Z, Y already undone).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counts {
    pub x: i16,
    pub y: i16,
    pub z: i16,
}

impl Counts {
    pub(crate) const fn as_array(&self) -> [i16; 3] {
        [self.x, self.y, self.z]
    }
    /// An axis reads −4096: ADC overflow/underflow or bias-math overflow.
    pub(crate) const fn overflow(&self) -> bool {
        self.x == OVERFLOW_COUNTS || self.y == OVERFLOW_COUNTS || self.z == OVERFLOW_COUNTS
    }
}

/// Bytes that no HMC5883L can produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    /// An axis outside −2048..=2047 that is not the overflow marker −4096 (bus corruption).
    OutOfRange { axis: char, counts: i16 },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::OutOfRange { axis, counts } => write!(
                f,
                "{axis} axis reads {counts}, outside the HMC5883L's -2048..2047 and not the overflow marker -4096"
            ),
        }
    }
}

/// Data registers 0x03..=0x08 (X MSB, X LSB, Z MSB, Z LSB, Y MSB, Y LSB) → counts.
pub(crate) fn decode_counts(bytes: &[u8; 6]) -> Result<Counts, DecodeError> {
    let x = i16::from_be_bytes([bytes[0], bytes[1]]);
    let z = i16::from_be_bytes([bytes[2], bytes[3]]);
    let y = i16::from_be_bytes([bytes[4], bytes[5]]);
    for (axis, v) in [('X', x), ('Y', y), ('Z', z)] {
        if v != OVERFLOW_COUNTS && !(COUNTS_MIN..=COUNTS_MAX).contains(&v) {
            return Err(DecodeError::OutOfRange { axis, counts: v });
        }
    }
    Ok(Counts { x, y, z })
}

/// Counts → the six data-register bytes, in wire order (what the device puts on the bus).
pub(crate) fn encode_counts(c: Counts) -> [u8; 6] {
    let [x0, x1] = c.x.to_be_bytes();
    let [z0, z1] = c.z.to_be_bytes();
    let [y0, y1] = c.y.to_be_bytes();
    [x0, x1, z0, z1, y0, y1]
}

/// Counts → gauss in sensor axes.
pub(crate) fn counts_to_gauss(c: Counts, gain_lsb_per_gauss: u32) -> [f64; 3] {
    let g = gain_lsb_per_gauss.max(1) as f64;
    [c.x as f64 / g, c.y as f64 / g, c.z as f64 / g]
}

/// One body axis taken from a sensor axis with a sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SignedAxis {
    /// Sensor axis index: 0 = X, 1 = Y, 2 = Z.
    pub axis: u8,
    pub negate: bool,
}

/// Mounting: `body[i] = ±sensor[axis_i]`, a proper rotation by multiples of 90°.
///
/// Written as three strings, one per body axis (forward, right, down), each `x`, `y`, `z` with
/// an optional sign. The chip's own axes are X, Y in the package plane and Z out of its top
/// face, right-handed, so with the package top up and X forward, Y points left and Z up
/// (Adafruit's HMC5883 example: "hold the module so that Z is pointing up", heading =
/// atan2(y, x)). Hence `["x", "-y", "-z"]` is a board mounted component side up with the
/// chip's X forward, and the identity `["x", "y", "z"]` the same board component side down.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AxisRemap {
    pub body: [SignedAxis; 3],
}

impl Default for AxisRemap {
    fn default() -> Self {
        Self::IDENTITY
    }
}

/// A remap that is not a right-handed signed permutation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum RemapError {
    BadAxis { index: usize },
    Repeated,
    LeftHanded,
}

impl fmt::Display for RemapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadAxis { index } => write!(
                f,
                "axis_remap[{index}] must be one of x, y, z, -x, -y, -z"
            ),
            Self::Repeated => f.write_str("axis_remap must use each of x, y, z exactly once"),
            Self::LeftHanded => f.write_str(
                "axis_remap is left-handed (a mirror image, which no mounting can produce): flip one sign",
            ),
        }
    }
}

impl AxisRemap {
    pub const IDENTITY: Self = Self {
        body: [
            SignedAxis {
                axis: 0,
                negate: false,
            },
            SignedAxis {
                axis: 1,
                negate: false,
            },
            SignedAxis {
                axis: 2,
                negate: false,
            },
        ],
    };

    /// Parses `["x", "-y", "-z"]`-style strings.
    pub(crate) fn parse(spec: [&str; 3]) -> Result<Self, RemapError> {
        let mut body = Self::IDENTITY.body;
        for (i, s) in spec.iter().enumerate() {
            let s = s.trim();
            let (negate, name) = match s.strip_prefix('-') {
                Some(rest) => (true, rest),
                None => (false, s.strip_prefix('+').unwrap_or(s)),
            };
            let axis = match name {
                "x" | "X" => 0,
                "y" | "Y" => 1,
                "z" | "Z" => 2,
                _ => return Err(RemapError::BadAxis { index: i }),
            };
            body[i] = SignedAxis { axis, negate };
        }
        let r = Self { body };
        let used = body.iter().fold(0u8, |m, a| m | (1 << a.axis));
        if used != 0b111 {
            return Err(RemapError::Repeated);
        }
        if r.determinant() < 0 {
            return Err(RemapError::LeftHanded);
        }
        Ok(r)
    }

    /// The three strings [`AxisRemap::parse`] reads back.
    pub(crate) fn names(&self) -> [&'static str; 3] {
        const N: [[&str; 3]; 2] = [["x", "y", "z"], ["-x", "-y", "-z"]];
        self.body
            .map(|a| N[a.negate as usize][(a.axis as usize).min(2)])
    }

    /// The 3×3 matrix P with body = P · sensor.
    pub(crate) fn matrix(&self) -> [[f64; 3]; 3] {
        let mut m = [[0.0; 3]; 3];
        for (i, a) in self.body.iter().enumerate() {
            m[i][a.axis as usize] = if a.negate { -1.0 } else { 1.0 };
        }
        m
    }

    fn determinant(&self) -> i32 {
        let m = self.matrix();
        let d = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        d as i32
    }

    /// Sensor vector → body vector.
    pub(crate) fn to_body(self, v: [f64; 3]) -> [f64; 3] {
        self.body.map(|a| {
            let x = v[a.axis as usize];
            if a.negate { -x } else { x }
        })
    }

    /// Body vector → sensor vector (the inverse, Pᵀ).
    pub(crate) fn to_sensor(self, b: [f64; 3]) -> [f64; 3] {
        let mut s = [0.0; 3];
        for (i, a) in self.body.iter().enumerate() {
            s[a.axis as usize] = if a.negate { -b[i] } else { b[i] };
        }
        s
    }
}

/// A hard- and soft-iron correction in sensor axes: `w = W (m − c)`, |w| ≈ 1 when undisturbed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationParams {
    /// Hard-iron centre c (gauss, sensor axes).
    pub centre_gauss: [f64; 3],
    /// W (row-major, 1/gauss): symmetric when fitted with the symmetric root.
    pub matrix: [[f64; 3]; 3],
}

impl CalibrationParams {
    pub(crate) fn apply(&self, m: [f64; 3]) -> [f64; 3] {
        let d = [
            m[0] - self.centre_gauss[0],
            m[1] - self.centre_gauss[1],
            m[2] - self.centre_gauss[2],
        ];
        self.matrix
            .map(|row| row[0] * d[0] + row[1] * d[1] + row[2] * d[2])
    }

    /// All parameters finite.
    pub(crate) fn is_finite(&self) -> bool {
        self.centre_gauss.iter().all(|v| v.is_finite())
            && self.matrix.iter().flatten().all(|v| v.is_finite())
    }
}

pub(crate) fn norm(v: [f64; 3]) -> f64 {
    libm::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
}

/// Wraps to [0, 2π).
pub(crate) fn wrap_2pi(a: f64) -> f64 {
    let w = a - TAU * libm::floor(a / TAU);
    if w >= TAU { 0.0 } else { w }
}

/// Wraps to (−π, π].
#[cfg(test)]
pub(crate) fn wrap_pi(a: f64) -> f64 {
    let w = wrap_2pi(a + PI) - PI;
    if w <= -PI { w + TAU } else { w }
}

/// Heading clockwise from magnetic north of a **level** sensor: atan2(−w_y, w_x) in [0, 2π).
pub(crate) fn heading_level_rad(w_body: [f64; 3]) -> f64 {
    wrap_2pi(libm::atan2(-w_body[1], w_body[0]))
}

/// Tilt-compensated heading from roll φ and pitch θ (rad, FRD; for a future accelerometer):
/// the field is rotated into the horizontal plane first (fusion.md §2.3(d)).
#[cfg(test)]
pub(crate) fn heading_tilt_compensated_rad(w: [f64; 3], roll_rad: f64, pitch_rad: f64) -> f64 {
    let (sr, cr) = (libm::sin(roll_rad), libm::cos(roll_rad));
    let (sp, cp) = (libm::sin(pitch_rad), libm::cos(pitch_rad));
    let mxh = w[0] * cp + w[1] * sr * sp + w[2] * cr * sp;
    let myh = w[1] * cr - w[2] * sr;
    wrap_2pi(libm::atan2(-myh, mxh))
}

/// True heading (clockwise from geographic north) = magnetic heading + declination (east +).
pub(crate) fn heading_true_rad(heading_mag_rad: f64, declination_rad: f64) -> f64 {
    wrap_2pi(heading_mag_rad + declination_rad)
}

/// A compass heading (clockwise from north) as the ENU yaw the fusion uses (counter-clockwise
/// from east), in (−π, π].
#[cfg(test)]
pub(crate) fn heading_enu_rad(heading_true_rad: f64) -> f64 {
    wrap_pi(core::f64::consts::FRAC_PI_2 - heading_true_rad)
}

/// Everything the decoder derives from one 6-byte read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagReading {
    pub counts: Counts,
    /// An axis overflowed: the fields and the heading are 0 and must not be used.
    pub overflow: bool,
    /// A calibration was applied to `field_calibrated`.
    pub calibrated: bool,
    pub field_sensor_gauss: [f64; 3],
    pub field_body_gauss: [f64; 3],
    /// `remap(W (m − c))` with a calibration, else `field_body_gauss / nominal field`.
    pub field_calibrated: [f64; 3],
    pub heading_mag_rad: f64,
    /// |field_calibrated|.
    pub field_norm: f64,
}

/// Bytes → [`MagReading`] with a fixed gain, mounting and (optional) calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagDecoder {
    pub gain_lsb_per_gauss: u32,
    pub remap: AxisRemap,
    pub calibration: Option<CalibrationParams>,
    /// Without a calibration, the body field is divided by this so that |w| ≈ 1 for an
    /// undistorted sensor (the "scaled raw field").
    pub nominal_field_gauss: f64,
}

impl MagDecoder {
    pub fn new(gain_lsb_per_gauss: u32, remap: AxisRemap) -> Self {
        Self {
            gain_lsb_per_gauss,
            remap,
            calibration: None,
            nominal_field_gauss: 0.48,
        }
    }

    pub(crate) fn with_calibration(mut self, cal: Option<CalibrationParams>) -> Self {
        self.calibration = cal;
        self
    }

    pub fn decode(&self, bytes: &[u8; 6]) -> Result<MagReading, DecodeError> {
        Ok(self.reading(decode_counts(bytes)?))
    }

    /// Counts → reading (the part after the byte layout).
    pub(crate) fn reading(&self, counts: Counts) -> MagReading {
        if counts.overflow() {
            return MagReading {
                counts,
                overflow: true,
                calibrated: self.calibration.is_some(),
                field_sensor_gauss: [0.0; 3],
                field_body_gauss: [0.0; 3],
                field_calibrated: [0.0; 3],
                heading_mag_rad: 0.0,
                field_norm: 0.0,
            };
        }
        let m = counts_to_gauss(counts, self.gain_lsb_per_gauss);
        let body = self.remap.to_body(m);
        let w = match &self.calibration {
            Some(cal) => self.remap.to_body(cal.apply(m)),
            None => {
                let f = if self.nominal_field_gauss > 0.0 {
                    self.nominal_field_gauss
                } else {
                    1.0
                };
                body.map(|v| v / f)
            }
        };
        MagReading {
            counts,
            overflow: false,
            calibrated: self.calibration.is_some(),
            field_sensor_gauss: m,
            field_body_gauss: body,
            field_calibrated: w,
            heading_mag_rad: heading_level_rad(w),
            field_norm: norm(w),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_built_from_the_datasheet_decode() {
        // X = 0x0100 = 256, Z = 0xF000 = −4096 (overflow), Y = 0xFF9C = −100; wire order X Z Y.
        let c = decode_counts(&[0x01, 0x00, 0xF0, 0x00, 0xFF, 0x9C]).unwrap();
        assert_eq!(
            c,
            Counts {
                x: 256,
                y: -100,
                z: -4096
            }
        );
        assert!(c.overflow());
        // Range ends: 0x07FF = 2047, 0xF800 = −2048.
        let c = decode_counts(&[0x07, 0xFF, 0xF8, 0x00, 0x00, 0x01]).unwrap();
        assert_eq!((c.x, c.z, c.y), (2047, -2048, 1));
        assert!(!c.overflow());
        assert_eq!(encode_counts(c), [0x07, 0xFF, 0xF8, 0x00, 0x00, 0x01]);
        // 0x0800 = 2048 cannot come from the ADC.
        let e = decode_counts(&[0x08, 0x00, 0, 0, 0, 0]).unwrap_err();
        assert_eq!(
            e,
            DecodeError::OutOfRange {
                axis: 'X',
                counts: 2048
            }
        );
        let e = decode_counts(&[0, 0, 0, 0, 0xF7, 0xFF]).unwrap_err();
        assert_eq!(
            e,
            DecodeError::OutOfRange {
                axis: 'Y',
                counts: -2049
            }
        );
    }

    #[test]
    fn gauss_and_heading_follow_the_convention() {
        let d = MagDecoder::new(1090, AxisRemap::IDENTITY);
        // Field along +X (forward) → heading 0 (facing magnetic north).
        let r = d.reading(Counts {
            x: 218,
            y: 0,
            z: 436,
        });
        assert!((r.field_sensor_gauss[0] - 0.2).abs() < 1e-12);
        assert!((r.field_sensor_gauss[2] - 0.4).abs() < 1e-12);
        assert_eq!(r.heading_mag_rad, 0.0);
        // Facing east, north is on the left: the field points to −Y (left in FRD) → 90°.
        let r = d.reading(Counts {
            x: 0,
            y: -218,
            z: 436,
        });
        assert!((r.heading_mag_rad - PI / 2.0).abs() < 1e-12);
        // Facing west: field to the right (+Y) → 270°.
        let r = d.reading(Counts {
            x: 0,
            y: 218,
            z: 436,
        });
        assert!((r.heading_mag_rad - 1.5 * PI).abs() < 1e-12);
        // Facing south: field backwards → 180°.
        let r = d.reading(Counts {
            x: -218,
            y: 0,
            z: 436,
        });
        assert!((r.heading_mag_rad - PI).abs() < 1e-12);
        // The uncalibrated field is scaled by the nominal field.
        assert!((r.field_norm - norm([-0.2, 0.0, 0.4]) / 0.48).abs() < 1e-12);
        assert!(!r.calibrated);
        // Overflow: no number leaves as valid.
        let r = d.reading(Counts {
            x: -4096,
            y: 5,
            z: 5,
        });
        assert!(r.overflow);
        assert_eq!((r.heading_mag_rad, r.field_norm), (0.0, 0.0));
        // Declination east-positive: magnetic 350° + 13° = 3° true.
        let t = heading_true_rad(350f64.to_radians(), 13f64.to_radians());
        assert!((t - 3f64.to_radians()).abs() < 1e-12);
        // Compass 90° (east) = ENU yaw 0; compass 0° (north) = ENU +90°.
        assert!(heading_enu_rad(PI / 2.0).abs() < 1e-12);
        assert!((heading_enu_rad(0.0) - PI / 2.0).abs() < 1e-12);
    }

    #[test]
    fn remap_is_a_proper_rotation() {
        let r = AxisRemap::parse(["x", "-y", "-z"]).unwrap();
        assert_eq!(r.to_body([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0]);
        assert_eq!(r.to_sensor(r.to_body([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0]);
        assert_eq!(r.names(), ["x", "-y", "-z"]);
        // Sensor rotated 90° about z: sensor Y points forward, sensor X points left.
        let r = AxisRemap::parse(["+y", "-x", "z"]).unwrap();
        assert_eq!(r.to_body([1.0, 2.0, 3.0]), [2.0, -1.0, 3.0]);
        assert_eq!(
            AxisRemap::parse(["x", "y", "-z"]),
            Err(RemapError::LeftHanded)
        );
        assert_eq!(AxisRemap::parse(["x", "x", "z"]), Err(RemapError::Repeated));
        assert_eq!(
            AxisRemap::parse(["x", "w", "z"]),
            Err(RemapError::BadAxis { index: 1 })
        );
        // The heading follows the body, not the chip: the upside-down board gives the same
        // heading for the same vehicle attitude.
        let up = MagDecoder::new(1090, AxisRemap::IDENTITY);
        let down = MagDecoder::new(1090, AxisRemap::parse(["x", "-y", "-z"]).unwrap());
        let a = up.reading(Counts {
            x: 100,
            y: -150,
            z: 400,
        });
        let b = down.reading(Counts {
            x: 100,
            y: 150,
            z: -400,
        });
        assert!((a.heading_mag_rad - b.heading_mag_rad).abs() < 1e-12);
    }

    #[test]
    fn calibration_is_applied_in_sensor_axes_then_remapped() {
        let cal = CalibrationParams {
            centre_gauss: [0.1, -0.1, 0.0],
            matrix: [[2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 2.0]],
        };
        let d = MagDecoder::new(1000_u32, AxisRemap::parse(["y", "-x", "z"]).unwrap())
            .with_calibration(Some(cal));
        let r = d.reading(Counts {
            x: 600,
            y: -100,
            z: 0,
        });
        // m = (0.6, −0.1, 0); w_sensor = 2·(0.5, 0, 0) = (1, 0, 0); body = (0, −1, 0).
        assert_eq!(r.field_calibrated, [0.0, -1.0, 0.0]);
        assert!(r.calibrated);
        assert!((r.field_norm - 1.0).abs() < 1e-12);
        assert!((r.heading_mag_rad - PI / 2.0).abs() < 1e-12);
    }

    #[test]
    fn tilt_compensation_undoes_a_pitch() {
        // Level field (north-facing, I = 64°), then pitch the sensor nose-up by 5°.
        let i = 64f64.to_radians();
        let (bn, bd) = (libm::cos(i), libm::sin(i));
        let p = 5f64.to_radians();
        let psi = 40f64.to_radians();
        // Level-frame components for heading ψ: x = cosψ·bn, y = −sinψ·bn, z = bd.
        let (xl, yl, zl) = (libm::cos(psi) * bn, -libm::sin(psi) * bn, bd);
        // Body = Ry(θ)ᵀ · level.
        let w = [
            libm::cos(p) * xl - libm::sin(p) * zl,
            yl,
            libm::sin(p) * xl + libm::cos(p) * zl,
        ];
        let level = heading_level_rad(w);
        assert!((level - psi).abs() > 3f64.to_radians(), "tilt must hurt");
        let comp = heading_tilt_compensated_rad(w, 0.0, p);
        assert!((comp - psi).abs() < 1e-9, "{comp} vs {psi}");
    }

    #[test]
    fn wraps() {
        assert_eq!(wrap_2pi(-0.0), 0.0);
        assert!((wrap_2pi(-0.1) - (TAU - 0.1)).abs() < 1e-12);
        assert!(wrap_2pi(TAU) < 1e-12);
        assert!((wrap_pi(PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-PI) - PI).abs() < 1e-12);
    }
}
