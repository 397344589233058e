//! Integral frame → body-frame flow, gyro, metric velocity and yaw rate ([`FlowSample`]).
//!
//! Frames and signs:
//! * the integral frame is in the **board frame**: right-handed, z pointing down along the
//!   camera axis, x/y as the firmware aligned flow and gyro (see [`IntegralFrame`]). Its sign
//!   convention is the gyro's: a rotation of the board by +θ about an axis gives flow ≈ gyro ≈
//!   +θ, so flow − gyro is the part due to translation;
//! * the mounting is a yaw rotation from the board frame into the body frame FRD, exactly PX4's
//!   `rotate_3f(SENS_FLOW_ROT, …)`: `x_b = cos ψ·x − sin ψ·y`, `y_b = sin ψ·x + cos ψ·y`. PX4
//!   recommends mounting the board with its Y axis forward, `SENS_FLOW_ROT` = 6 = yaw 270°
//!   (`x_b = y`, `y_b = −x`), which is this crate's default on real hardware;
//! * FRD → FLU (what [`FlowSample`] carries) negates y and z;
//! * translation: the ground seen by a downward camera moving forward rotates about −y (FLU) in
//!   the board's sign convention, so in FLU
//!   `v_fwd = −(flow_y − gyro_y)·h/T`, `v_left = +(flow_x − gyro_x)·h/T`,
//!   which is PX4's `vel_body = (−range·comp_y/dt, range·comp_x/dt)` (FRD) applied to the
//!   EKF-convention `comp = −(flow − gyro)`. (The "[mem]" formula in sensors.md §2.4,
//!   `v_y ≈ +(flowX − gyroX)·h/T`, has the EKF's signs applied to the raw sensor values and is
//!   the opposite sign; PX4's `VehicleOpticalFlow.cpp` negates flow and gyro first.)
//! * yaw rate (counter-clockwise positive) = −gyro_z(FRD)/T.

use shm_types::{FlowSample, Message};

use crate::frame::IntegralFrame;

/// Yaw rotation from the PX4Flow board frame into the body frame FRD.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mounting {
    pub yaw_deg: f64,
    cos: f64,
    sin: f64,
}

impl Mounting {
    /// PX4's recommended mounting: board Y axis forward (`SENS_FLOW_ROT` = yaw 270°).
    pub(crate) const PX4_DEFAULT_YAW_DEG: f64 = 270.0;

    pub fn new(yaw_deg: f64) -> Self {
        // Multiples of 90° are exact, so a 270° mount maps axes without rounding noise.
        let quarter = yaw_deg / 90.0;
        let (sin, cos) = if (quarter - libm::round(quarter)).abs() < 1e-12 {
            match (libm::round(quarter) as i64).rem_euclid(4) {
                0 => (0.0, 1.0),
                1 => (1.0, 0.0),
                2 => (0.0, -1.0),
                _ => (-1.0, 0.0),
            }
        } else {
            let r = yaw_deg.to_radians();
            (libm::sin(r), libm::cos(r))
        };
        Self { yaw_deg, cos, sin }
    }

    /// Board-frame (x, y) → body FRD.
    pub(crate) fn board_to_frd(&self, v: [f64; 2]) -> [f64; 2] {
        [
            self.cos * v[0] - self.sin * v[1],
            self.sin * v[0] + self.cos * v[1],
        ]
    }

    /// Body FRD (x, y) → board frame (the inverse rotation; used by the simulator).
    pub(crate) fn frd_to_board(&self, v: [f64; 2]) -> [f64; 2] {
        [
            self.cos * v[0] + self.sin * v[1],
            -self.sin * v[0] + self.cos * v[1],
        ]
    }
}

/// How frames are interpreted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecoderConfig {
    pub mounting: Mounting,
    /// Host read period (µs): the expected integration window.
    pub read_period_us: f64,
    /// Firmware flow-frame period (µs): the window is always a whole number of frames.
    pub frame_period_us: f64,
    /// Sonar range the firmware accepts (m).
    pub sonar_min_m: f64,
    pub sonar_max_m: f64,
    /// A sonar reading older than this is not used (µs).
    pub sonar_max_age_us: u32,
}

impl DecoderConfig {
    /// Window limits (µs) outside which `FLAG_BAD_INTERVAL` is set: a read collects between
    /// `min(T_read, T_frame)` and `T_read + T_frame` of whole frames in normal operation
    /// (250 Hz reads of 400 Hz frames alternate 2.5 / 5 ms), widened by ECL's 0.7 / 1.3.
    pub(crate) fn window_limits_us(&self) -> (f64, f64) {
        let lo = self.read_period_us.min(self.frame_period_us);
        let hi = self.read_period_us + self.frame_period_us;
        (0.7 * lo, 1.3 * hi)
    }
}

/// Turns integral frames into [`FlowSample`]s. Pure: the same frame and read time always give
/// the same sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowDecoder {
    config: DecoderConfig,
}

impl FlowDecoder {
    pub fn new(config: DecoderConfig) -> Self {
        Self { config }
    }

    #[cfg(test)]
    pub(crate) fn config(&self) -> &DecoderConfig {
        &self.config
    }

    /// Decodes a (plausibility-checked) frame read at host time `t_read_ns`. The measurement time
    /// is the middle of the integration window, `t_read − T/2`.
    pub fn decode(&self, f: &IntegralFrame, t_read_ns: u64) -> FlowSample {
        let c = &self.config;
        let mut s = FlowSample::zeroed();
        let t_us = f.integration_timespan_us;
        s.header.t_meas_ns = t_read_ns.saturating_sub(t_us as u64 * 500);
        s.integration_us = t_us;
        s.sonar_age_us = f.sonar_timestamp_us;
        s.frame_count = f.frame_count_since_last_readout;
        s.quality = f.quality;

        let mut flags = 0u8;
        if f.is_stale() {
            flags |= FlowSample::FLAG_STALE;
        }
        if f.quality == 0 {
            flags |= FlowSample::FLAG_QUALITY_ZERO;
        }
        let h = f.ground_distance_mm as f64 * 1e-3;
        let sonar_ok = f.ground_distance_mm != 0
            && h >= c.sonar_min_m
            && h <= c.sonar_max_m
            && f.sonar_timestamp_us <= c.sonar_max_age_us;
        if !sonar_ok {
            flags |= FlowSample::FLAG_SONAR_INVALID;
        }
        let (lo, hi) = c.window_limits_us();
        if !f.is_stale() && ((t_us as f64) < lo || (t_us as f64) > hi) {
            flags |= FlowSample::FLAG_BAD_INTERVAL;
        }
        s.flags = flags;

        let flow_frd = c.mounting.board_to_frd([
            f.pixel_flow_x_integral as f64 * 1e-4,
            f.pixel_flow_y_integral as f64 * 1e-4,
        ]);
        let gyro_frd = c.mounting.board_to_frd([
            f.gyro_x_rate_integral as f64 * 1e-4,
            f.gyro_y_rate_integral as f64 * 1e-4,
        ]);
        let gyro_z_frd = f.gyro_z_rate_integral as f64 * 1e-4;
        s.flow_integral_rad = [flow_frd[0], -flow_frd[1]];
        s.gyro_integral_rad = [gyro_frd[0], -gyro_frd[1], -gyro_z_frd];
        s.ground_distance_m = h;
        s.gyro_temperature_c = f.gyro_temperature_centi_c as f64 * 0.01;

        if t_us > 0 {
            let t_s = t_us as f64 * 1e-6;
            s.yaw_rate_rps = s.gyro_integral_rad[2] / t_s;
            if sonar_ok {
                let comp_x = s.flow_integral_rad[0] - s.gyro_integral_rad[0];
                let comp_y = s.flow_integral_rad[1] - s.gyro_integral_rad[1];
                s.velocity_body_mps = [-comp_y * h / t_s, comp_x * h / t_s];
            }
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(yaw: f64) -> DecoderConfig {
        DecoderConfig {
            mounting: Mounting::new(yaw),
            read_period_us: 4000.0,
            frame_period_us: 2500.0,
            sonar_min_m: 0.12,
            sonar_max_m: 3.5,
            sonar_max_age_us: 500_000,
        }
    }

    fn frame() -> IntegralFrame {
        IntegralFrame {
            frame_count_since_last_readout: 2,
            pixel_flow_x_integral: 0,
            pixel_flow_y_integral: 0,
            gyro_x_rate_integral: 0,
            gyro_y_rate_integral: 0,
            gyro_z_rate_integral: 0,
            integration_timespan_us: 5000,
            sonar_timestamp_us: 20_000,
            ground_distance_mm: 300,
            gyro_temperature_centi_c: 3000,
            quality: 150,
        }
    }

    #[test]
    fn mounting_matches_px4_rotate_3f() {
        let m = Mounting::new(270.0);
        assert_eq!(m.board_to_frd([1.0, 2.0]), [2.0, -1.0]); // x = y, y = −x
        assert_eq!(m.frd_to_board(m.board_to_frd([1.0, 2.0])), [1.0, 2.0]);
        assert_eq!(Mounting::new(90.0).board_to_frd([1.0, 2.0]), [-2.0, 1.0]);
        assert_eq!(Mounting::new(-90.0).board_to_frd([1.0, 2.0]), [2.0, -1.0]);
        let m = Mounting::new(30.0);
        let b = m.frd_to_board(m.board_to_frd([0.3, -0.7]));
        assert!((b[0] - 0.3).abs() < 1e-15 && (b[1] + 0.7).abs() < 1e-15);
    }

    #[test]
    fn forward_motion_with_the_px4_mount() {
        // Board Y forward (270°), so board x points left (body y_FRD = −x_board). Driving
        // forward at 0.6 m/s over h = 0.3 m for 5 ms turns the scene about the lateral axis by
        // v·T/h = 0.01 rad: +0.01 about y_FRD, i.e. −0.01 about board x → −100 e-4.
        let mut f = frame();
        f.pixel_flow_x_integral = -100;
        let s = FlowDecoder::new(config(270.0)).decode(&f, 1_000_000_000);
        assert!((s.velocity_body_mps[0] - 0.6).abs() < 1e-12, "{s:?}");
        assert!(s.velocity_body_mps[1].abs() < 1e-12);
        // In FLU the flow is about −y.
        assert!((s.flow_integral_rad[1] + 0.01).abs() < 1e-15);
        assert_eq!(s.header.t_meas_ns, 1_000_000_000 - 2_500_000);
        assert_eq!(s.flags, 0);
        assert_eq!(s.frame_count, 2);
        assert!((s.gyro_temperature_c - 30.0).abs() < 1e-12);
    }

    #[test]
    fn sideways_motion_and_gyro_compensation() {
        // Unrotated board (FRD = board): moving left at 0.3 m/s → flow x = +v·T/h = 50 e-4;
        // a roll rate adds equally to flow and gyro and cancels.
        let mut f = frame();
        f.pixel_flow_x_integral = 50 + 20;
        f.gyro_x_rate_integral = 20;
        let s = FlowDecoder::new(config(0.0)).decode(&f, 10_000_000);
        assert!((s.velocity_body_mps[1] - 0.3).abs() < 1e-12, "{s:?}");
        assert!(s.velocity_body_mps[0].abs() < 1e-12);
    }

    #[test]
    fn yaw_rate_is_counter_clockwise_positive() {
        // The board's z points down: a left (CCW) turn is a negative board z rotation.
        let mut f = frame();
        f.gyro_z_rate_integral = -25; // −2.5 mrad in 5 ms
        let s = FlowDecoder::new(config(270.0)).decode(&f, 10_000_000);
        assert!((s.yaw_rate_rps - 0.5).abs() < 1e-12);
        assert!((s.gyro_integral_rad[2] - 0.0025).abs() < 1e-15);
    }

    #[test]
    fn flags_stale_quality_sonar_and_window() {
        let d = FlowDecoder::new(config(270.0));
        let stale = IntegralFrame {
            frame_count_since_last_readout: 0,
            integration_timespan_us: 0,
            quality: 0,
            ..frame()
        };
        let s = d.decode(&stale, 5_000);
        assert!(s.has(FlowSample::FLAG_STALE) && s.has(FlowSample::FLAG_QUALITY_ZERO));
        assert!(
            !s.has(FlowSample::FLAG_BAD_INTERVAL),
            "a stale frame has no window to judge"
        );
        assert_eq!((s.velocity_body_mps, s.yaw_rate_rps), ([0.0; 2], 0.0));
        assert_eq!(s.header.t_meas_ns, 5_000);

        for (mm, age, invalid) in [
            (0, 0, true),
            (100, 0, true),
            (3600, 0, true),
            (300, 600_000, true),
            (120, 500_000, false),
        ] {
            let mut f = frame();
            f.pixel_flow_y_integral = 100;
            f.ground_distance_mm = mm;
            f.sonar_timestamp_us = age;
            let s = d.decode(&f, 10_000_000);
            assert_eq!(
                s.has(FlowSample::FLAG_SONAR_INVALID),
                invalid,
                "{mm} mm {age} µs"
            );
            if invalid {
                assert_eq!(s.velocity_body_mps, [0.0; 2], "no height, no velocity");
            }
        }

        // Limits for 4 ms reads of 2.5 ms frames: [0.7 × 2.5, 1.3 × 6.5] ms.
        assert_eq!(d.config().window_limits_us(), (1750.0, 8450.0));
        for (t, bad) in [(2500, false), (5000, false), (1700, true), (9000, true)] {
            let f = IntegralFrame {
                integration_timespan_us: t,
                ..frame()
            };
            assert_eq!(
                d.decode(&f, 10_000_000).has(FlowSample::FLAG_BAD_INTERVAL),
                bad,
                "{t}"
            );
        }
    }
}
