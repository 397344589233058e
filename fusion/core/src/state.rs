//! The state vector and the small deterministic math the filter needs.
//!
//! `x = [px, py, ψ, v, ω, b_g, k_f, k_w, b_ψ]` (fusion.md §2.1):
//!
//! | index | state | unit | why it is a state |
//! |---|---|---|---|
//! | 0, 1 | px, py | m | ENU position of the reference point |
//! | 2 | ψ | rad | heading CCW from east |
//! | 3 | v | m/s | forward speed: a state, not an input, so a slipping wheel can be gated against it |
//! | 4 | ω | rad/s | yaw rate: a state, so flow (ω × r), gyro and GNSS all inform it |
//! | 5 | b_g | rad/s | PX4Flow gyro-z bias: 0.004 rad/s unestimated is 7° after 30 s |
//! | 6 | k_f | – | flow scale (focal length, sonar height): 0.5 % is 5 cm per 10 m |
//! | 7 | k_w | – | wheel scale (effective radius on this soil) |
//! | 8 | b_ψ | rad | magnetometer heading bias (declination error, residual calibration) |

use nalgebra::{SMatrix, SVector};

pub const N: usize = 9;
pub const PX: usize = 0;
pub const PY: usize = 1;
pub const PSI: usize = 2;
pub const V: usize = 3;
pub const W: usize = 4;
pub const BG: usize = 5;
pub const KF: usize = 6;
pub const KW: usize = 7;
pub const BPSI: usize = 8;

pub type Vec9 = SVector<f64, N>;
pub type Mat9 = SMatrix<f64, N, N>;

/// Wraps an angle to (−π, π] (libm `fmod`: bit-identical everywhere).
pub fn wrap_pi(a: f64) -> f64 {
    use core::f64::consts::PI;
    if a > -PI && a <= PI {
        return a;
    }
    let mut x = libm::fmod(a + PI, 2.0 * PI);
    if x <= 0.0 {
        x += 2.0 * PI;
    }
    x - PI
}

/// (sin, cos) through libm.
#[inline]
pub fn sin_cos(a: f64) -> (f64, f64) {
    (libm::sin(a), libm::cos(a))
}

/// Rotates the unit vector (c, s) by a small angle `d` (|d| ≲ 0.05 rad) with a Taylor series:
/// only + and ×, so it is exact to rounding and identical on every platform, and much cheaper
/// than sin/cos in the output predictor's loop.
#[inline]
pub fn rotate_small(c: f64, s: f64, d: f64) -> (f64, f64) {
    let d2 = d * d;
    let cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0 - d2 * (1.0 / 720.0)));
    let sd = d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0 - d2 * (1.0 / 5040.0))));
    (c * cd - s * sd, s * cd + c * sd)
}

/// Nanoseconds → seconds.
#[inline]
pub fn ns_to_s(ns: i64) -> f64 {
    ns as f64 * 1e-9
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f64::consts::PI;

    #[test]
    fn wrap_is_half_open() {
        assert_eq!(wrap_pi(0.5), 0.5);
        assert!((wrap_pi(-PI) - PI).abs() < 1e-15);
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(2.0 * PI + 0.25) - 0.25).abs() < 1e-12);
        assert!((wrap_pi(-2.0 * PI - 0.25) + 0.25).abs() < 1e-12);
    }

    #[test]
    fn small_rotation_matches_sin_cos() {
        for &a in &[0.0, 0.7, -2.9, 3.1] {
            for &d in &[0.0, 1e-4, -0.004, 0.02, -0.05] {
                let (c, s) = rotate_small(libm::cos(a), libm::sin(a), d);
                assert!((c - libm::cos(a + d)).abs() < 1e-15, "{a} {d}");
                assert!((s - libm::sin(a + d)).abs() < 1e-15, "{a} {d}");
            }
        }
    }
}
