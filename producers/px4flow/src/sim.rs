//! A simulated PX4Flow that **is an `embedded_hal::i2c::I2c` device**: it answers the driver's
//! transfers with the bytes the real firmware would send, so the simulated pipeline runs the
//! production driver, plausibility checks and decoder.
//!
//! What it models (after `PX4/PX4-Flow` `main.c` / `i2c.c` at the commit sensors.md cites):
//! * flow frames at `frame_rate_hz` on a fixed grid anchored at scenario time 0; per frame the
//!   true ground velocity of the sensor point (`v − ω·r_y`, `ω·r_x`, via
//!   [`TruthState::point_velocity_body`]) over the sonar height becomes a pixel displacement
//!   `θ·f_px`, with Gaussian pixel noise, the true scale error and the ±8.5 px search window;
//! * per-frame quality from light and rotation blur; `dropout` windows give quality 0,
//!   `bad_light` and `shade` windows low quality, more noise and some failed frames; `frozen`
//!   windows zero pixel flow at normal quality (a stuck image: zero motion while driving);
//! * bumpy ground (`ground`): roll and pitch rates in flow and gyro alike, the sonar's slant
//!   range;
//! * the gyro (true yaw rate + bias + noise) sampled once per frame;
//! * the sonar at its own rate, with noise, and its age;
//! * the firmware's accumulator exactly (i2c.c `update_TX_buffer`): `float` sums in mrad; only
//!   frames with quality > 0 add flow (`+pixel_flow_y/f` about x, `−pixel_flow_x/f` about y),
//!   gyro (`rate × Δt`), their Δt (µs) and their quality; the integral frame carries the sums
//!   × 10 converted to int16 **toward zero** (C's float → int), the mean quality, the frame
//!   count — so every read loses its sub-1e-4 rad remainder;
//! * the I2C slave: a written byte sets the transmit index (0x00 → `i2c_frame` then the integral
//!   frame, 0x16 → integral frame), a read streams from it, and once the index passes byte 26 of
//!   the integral frame the accumulators reset **at the next flow frame** (a 25-byte read does
//!   not reset them; two reads within one frame period return the same window twice);
//! * optional bus faults: address NACKs and silent bit flips (the Pi's clock-stretching bug).
//!
//! It takes "now" from a [`Clock`]: the real clock in the producer, a `VirtualClock` offline.

use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, NoAcknowledgeSource, Operation};

use agriloc_producer_runtime::SimContext;
use agriloc_scenario::{FlowModel, FlowWindowKind, Rng, rng::streams};
use shm_types::clock::Clock;

use crate::frame::{Frame, IntegralFrame, SEARCH_WINDOW_PX};
use crate::registers::{FRAME_SIZE, INTEGRAL_FRAME_SIZE, INTEGRAL_RESET_INDEX};
use crate::velocity::Mounting;

/// Noise stream of the simulated bus faults, apart from the sensor's own noise so that turning
/// faults on does not change the measurement noise.
const BUS_FAULT_STREAM: u64 = streams::FLOW ^ 0x4255_535f_4641_554c;

/// Sonar range the firmware accepts (m).
pub(crate) const SONAR_MIN_M: f64 = 0.12;
pub(crate) const SONAR_MAX_M: f64 = 3.5;

/// The firmware's default gyro range is ±250 °/s (settings.c `GYRO_SENS_DPS` 250, index 0);
/// `i2c_frame` carries the rates times `getGyroScalingFactor()`, declared `int` in gyro.c
/// and so 8 (8.75 mdps/digit truncated): one unit is 1/8 rad/s.
const GYRO_RANGE_INDEX: u8 = 0;
const GYRO_SCALING_FACTOR: i32 = 8;

/// After a pause this long (s of device time without a transaction) the device is considered
/// power-cycled instead of simulating every frame in between.
const MAX_CATCH_UP_S: f64 = 60.0;

/// What the simulated device did (for tests and the health report).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct SimStats {
    pub transactions: u64,
    pub flow_frames: u64,
    pub injected_nacks: u64,
    pub injected_bit_flips: u64,
    pub accumulator_resets: u64,
    pub power_cycles: u64,
}

/// The firmware's accumulator (`update_TX_buffer`'s statics): `float`s in mrad, as on the
/// STM32 (single precision matters: at 1e-4 rad per count, f32 keeps ~7 digits of mrad).
#[derive(Debug, Clone, Copy, Default)]
struct Accumulator {
    flow_x_mrad: f32,
    flow_y_mrad: f32,
    gyro_mrad: [f32; 3],
    timespan_us: u32,
    frames: u16,
    quality_sum: u16,
    // for i2c_frame's averaged firmware velocity
    vel_sum_mps: [f64; 2],
    vel_frames: u16,
}

/// The scalar model parameters used per frame (copied out of [`FlowModel`] so the per-frame
/// path borrows nothing and allocates nothing).
#[derive(Debug, Clone, Copy)]
struct Params {
    position_m: [f64; 2],
    height_m: f64,
    focal_length_px: f64,
    flow_noise_px: f64,
    scale_true: f64,
    gyro_noise_rps: f64,
    gyro_bias_rps: [f64; 3],
    sonar_noise_m: f64,
    quality_nominal: f64,
    quality_loss_per_rps: f64,
    quality_jitter: f64,
    bad_light_quality: f64,
    bad_light_noise_factor: f64,
    bad_light_invalid_fraction: f64,
    shade_quality: f64,
    shade_noise_factor: f64,
    shade_invalid_fraction: f64,
    gyro_temperature_centi_c: i16,
    nack_probability: f64,
    corrupt_probability: f64,
}

impl Params {
    fn of(m: &FlowModel) -> Self {
        Self {
            position_m: m.position_m,
            height_m: m.height_m,
            focal_length_px: m.focal_length_px,
            flow_noise_px: m.flow_noise_px,
            scale_true: m.scale_true,
            gyro_noise_rps: m.gyro_noise_rps,
            gyro_bias_rps: m.gyro_bias_rps,
            sonar_noise_m: m.sonar_noise_m,
            quality_nominal: m.quality_nominal as f64,
            quality_loss_per_rps: m.quality_loss_per_rps,
            quality_jitter: m.quality_jitter,
            bad_light_quality: m.bad_light_quality as f64,
            bad_light_noise_factor: m.bad_light_noise_factor,
            bad_light_invalid_fraction: m.bad_light_invalid_fraction,
            shade_quality: m.shade_quality as f64,
            shade_noise_factor: m.shade_noise_factor,
            shade_invalid_fraction: m.shade_invalid_fraction,
            gyro_temperature_centi_c: centi(m.gyro_temperature_c),
            nack_probability: m.i2c_nack_probability,
            corrupt_probability: m.i2c_corrupt_probability,
        }
    }
}

/// The simulated device.
pub struct SimPx4Flow<C: Clock> {
    clock: C,
    ctx: SimContext,
    model: FlowModel,
    p: Params,
    address: u8,
    mounting: Mounting,
    rng: Rng,
    fault_rng: Rng,
    frame_period_ns: f64,
    sonar_period_ns: f64,
    /// Index of the next flow frame on the grid `t0 + k·period` (None: not powered yet).
    next_frame: Option<i64>,
    next_sonar: i64,
    boot_ns: u64,
    last_frame_ns: u64,
    lasttime_us: u64,
    sonar_m: Option<f64>,
    sonar_time_ns: u64,
    acc: Accumulator,
    stop_accumulation: bool,
    frame_count_total: u16,
    last_frame: Frame,
    published_frame: [u8; FRAME_SIZE],
    published_integral: [u8; INTEGRAL_FRAME_SIZE],
    tx_index1: usize,
    tx_index2: usize,
    stats: SimStats,
}

impl<C: Clock> SimPx4Flow<C> {
    /// A PX4Flow answering at `address`, simulating `ctx.scenario.flow`.
    pub fn new(ctx: &SimContext, clock: C, address: u8) -> Result<Self, String> {
        let m = &ctx.scenario.flow;
        if !m.enabled {
            return Err(format!(
                "scenario '{}' has no optical-flow sensor (flow.enabled = false)",
                ctx.scenario.name
            ));
        }
        for (name, p) in [
            ("flow.i2c_nack_probability", m.i2c_nack_probability),
            ("flow.i2c_corrupt_probability", m.i2c_corrupt_probability),
            (
                "flow.bad_light_invalid_fraction",
                m.bad_light_invalid_fraction,
            ),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{name} = {p} must be within 0..1"));
            }
        }
        let non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if !(non_negative(m.quality_jitter) && non_negative(m.bad_light_noise_factor)) {
            return Err("flow.quality_jitter and flow.bad_light_noise_factor must be >= 0".into());
        }
        if !(m.frame_rate_hz > 0.0 && m.frame_rate_hz <= 1000.0) {
            return Err(format!(
                "flow.frame_rate_hz = {} must be within (0, 1000] Hz",
                m.frame_rate_hz
            ));
        }
        Ok(Self {
            clock,
            ctx: ctx.clone(),
            model: m.clone(),
            p: Params::of(m),
            address,
            mounting: Mounting::new(m.yaw_mount_deg),
            rng: Rng::stream(ctx.seed, streams::FLOW),
            fault_rng: Rng::stream(ctx.seed, BUS_FAULT_STREAM),
            frame_period_ns: 1e9 / m.frame_rate_hz,
            sonar_period_ns: 1e9 / m.sonar_rate_hz,
            next_frame: None,
            next_sonar: 0,
            boot_ns: 0,
            last_frame_ns: 0,
            lasttime_us: 0,
            sonar_m: None,
            sonar_time_ns: 0,
            acc: Accumulator::default(),
            stop_accumulation: false,
            frame_count_total: 0,
            last_frame: Frame::default(),
            published_frame: [0; FRAME_SIZE],
            published_integral: IntegralFrame {
                gyro_temperature_centi_c: centi(m.gyro_temperature_c),
                ..IntegralFrame::default()
            }
            .to_bytes(),
            tx_index1: 0,
            tx_index2: 0,
            stats: SimStats::default(),
        })
    }

    #[cfg(test)]
    pub(crate) fn stats(&self) -> &SimStats {
        &self.stats
    }

    fn grid_ns(&self, period_ns: f64, k: i64) -> u64 {
        (self.ctx.t0_ns as f64 + k as f64 * period_ns)
            .round()
            .max(0.0) as u64
    }

    /// First grid index strictly after `t_ns`.
    fn grid_after(&self, period_ns: f64, t_ns: u64) -> i64 {
        let k = libm::floor((t_ns as f64 - self.ctx.t0_ns as f64) / period_ns) as i64;
        let mut k = k;
        while self.grid_ns(period_ns, k) <= t_ns {
            k += 1;
        }
        while k > i64::MIN + 1 && self.grid_ns(period_ns, k - 1) > t_ns {
            k -= 1;
        }
        k
    }

    /// Powers the device on at `t_ns`: empty accumulators, boot timer at 0.
    fn power_on(&mut self, t_ns: u64) {
        self.boot_ns = t_ns;
        self.last_frame_ns = t_ns;
        self.lasttime_us = 0;
        self.acc = Accumulator::default();
        self.stop_accumulation = false;
        self.sonar_m = None;
        self.sonar_time_ns = t_ns;
        self.next_frame = Some(self.grid_after(self.frame_period_ns, t_ns));
        self.next_sonar = self.grid_after(self.sonar_period_ns, t_ns);
    }

    /// Runs the firmware up to `now_ns`: every flow frame and sonar reading due by then.
    fn advance_to(&mut self, now_ns: u64) {
        let Some(mut k) = self.next_frame else {
            self.power_on(now_ns);
            return;
        };
        if (now_ns as f64 - self.last_frame_ns as f64) > MAX_CATCH_UP_S * 1e9 {
            self.stats.power_cycles += 1;
            self.power_on(now_ns);
            return;
        }
        loop {
            let t = self.grid_ns(self.frame_period_ns, k);
            if t > now_ns {
                break;
            }
            self.flow_frame(t);
            k += 1;
        }
        self.next_frame = Some(k);
    }

    fn update_sonar(&mut self, t_ns: u64) {
        loop {
            let ts = self.grid_ns(self.sonar_period_ns, self.next_sonar);
            if ts > t_ns {
                break;
            }
            // The sonar looks along the body's down axis: on a tilted body, the slant range.
            let ([roll, pitch], _) = self.ctx.tilt_at_ns(ts);
            let slant = self.p.height_m / (libm::cos(roll) * libm::cos(pitch));
            let h = slant + self.rng.normal(self.p.sonar_noise_m);
            self.sonar_m = Some(h);
            self.sonar_time_ns = ts;
            self.next_sonar += 1;
        }
    }

    /// One flow frame at `t_ns` (covering the image interval since the previous frame).
    fn flow_frame(&mut self, t_ns: u64) {
        self.stats.flow_frames += 1;
        let m = self.p;
        let dt_s = (t_ns.saturating_sub(self.last_frame_ns)) as f64 * 1e-9;
        let t_mid = t_ns.saturating_sub((t_ns.saturating_sub(self.last_frame_ns)) / 2);
        let truth = self.ctx.truth_at_ns(t_mid);
        let window = self.model.window_at(self.ctx.scenario_time_s(t_mid));
        let f_px = m.focal_length_px;
        // Bumpy ground: the body rolls and pitches. Its rates add to flow and gyro alike (the
        // decoder's flow − gyro removes them); the sonar reads the slant range h / cos, and
        // the ground under the tilted camera moves across it at v·cos² / h.
        let ([roll, pitch], [roll_rate, pitch_rate]) = self.ctx.tilt_at_ns(t_mid);
        let tilt_cos = libm::cos(roll) * libm::cos(pitch);
        let h = m.height_m / tilt_cos;
        // FRD roll/pitch rates → FLU rates about x (forward) and y (left).
        let body_rate_flu = [roll_rate, -pitch_rate];

        // Translational line-of-sight rate in the board's convention (FLU components):
        // about x: +v_left/h, about y: −v_fwd/h; scaled by the true scale error.
        let v = truth.point_velocity_body(m.position_m);
        let k = m.scale_true * tilt_cos;
        let los_flu = [
            k * v[1] / h + body_rate_flu[0],
            -k * v[0] / h + body_rate_flu[1],
        ];
        let los_board = self.mounting.frd_to_board([los_flu[0], -los_flu[1]]);
        // Firmware: flow_x += pixel_flow_y / f, flow_y += −pixel_flow_x / f.
        let noise_px = match window {
            Some(FlowWindowKind::BadLight) => m.flow_noise_px * m.bad_light_noise_factor,
            Some(FlowWindowKind::Shade) => m.flow_noise_px * m.shade_noise_factor,
            _ => m.flow_noise_px,
        };
        let mut pixel_flow_y = los_board[0] * dt_s * f_px + self.rng.normal(noise_px);
        let mut pixel_flow_x = -los_board[1] * dt_s * f_px + self.rng.normal(noise_px);
        if window == Some(FlowWindowKind::Frozen) {
            // Two identical images: the best match is exactly no displacement.
            (pixel_flow_x, pixel_flow_y) = (0.0, 0.0);
        }

        // Gyro: body rates (FLU) + bias + noise → FRD → board.
        let gyro_flu = [
            body_rate_flu[0] + m.gyro_bias_rps[0] + self.rng.normal(m.gyro_noise_rps),
            body_rate_flu[1] + m.gyro_bias_rps[1] + self.rng.normal(m.gyro_noise_rps),
            truth.yaw_rate_rps + m.gyro_bias_rps[2] + self.rng.normal(m.gyro_noise_rps),
        ];
        let gyro_xy = self.mounting.frd_to_board([gyro_flu[0], -gyro_flu[1]]);
        let gyro_board = [gyro_xy[0], gyro_xy[1], -gyro_flu[2]];

        let jitter = self.rng.normal(m.quality_jitter);
        let draw = self.rng.uniform();
        let nominal = (m.quality_nominal - m.quality_loss_per_rps * truth.yaw_rate_rps.abs()
            + jitter)
            .clamp(1.0, 255.0);
        let mut quality = match window {
            Some(FlowWindowKind::Dropout) => 0.0,
            Some(FlowWindowKind::BadLight) if draw < m.bad_light_invalid_fraction => 0.0,
            Some(FlowWindowKind::BadLight) => (m.bad_light_quality + jitter).clamp(1.0, 255.0),
            Some(FlowWindowKind::Shade) if draw < m.shade_invalid_fraction => 0.0,
            Some(FlowWindowKind::Shade) => (m.shade_quality + jitter).clamp(1.0, 255.0),
            Some(FlowWindowKind::Frozen) | None => nominal,
        };
        if pixel_flow_x.abs() > SEARCH_WINDOW_PX || pixel_flow_y.abs() > SEARCH_WINDOW_PX {
            // The block matcher cannot find displacements beyond its search window.
            quality = 0.0;
        }
        let quality = quality.round() as u8;

        self.update_sonar(t_ns);
        let sonar_valid = self
            .sonar_m
            .filter(|h| (SONAR_MIN_M..=SONAR_MAX_M).contains(h));

        // --- the firmware's update_TX_buffer ---
        if self.stop_accumulation {
            self.acc = Accumulator::default();
            self.stop_accumulation = false;
            self.stats.accumulator_resets += 1;
        }
        let now_us = (t_ns - self.boot_ns) / 1000;
        let deltatime_us = now_us.saturating_sub(self.lasttime_us);
        if quality > 0 {
            let a = &mut self.acc;
            let deltatime = deltatime_us as u32;
            a.timespan_us = a.timespan_us.wrapping_add(deltatime);
            // i2c.c: accumulated_flow_x += pixel_flow_y * 1000.0f / focal_length_px * 1.0f;
            // accumulated_gyro_x += gyro_x_rate * deltatime * 0.001f;  (all float)
            let f32_px = focal_length_px_f32(f_px);
            a.flow_x_mrad += (pixel_flow_y as f32) * 1000.0f32 / f32_px * 1.0f32;
            a.flow_y_mrad += -((pixel_flow_x as f32) * 1000.0f32 / f32_px);
            for (acc, rate) in a.gyro_mrad.iter_mut().zip(gyro_board) {
                *acc += (rate as f32) * (deltatime as f32) * 0.001f32;
            }
            a.frames = a.frames.wrapping_add(1);
            a.quality_sum = a.quality_sum.wrapping_add(quality as u16);
            if let Some(hs) = sonar_valid.filter(|_| dt_s > 0.0) {
                a.vel_sum_mps[0] += -(pixel_flow_x / f_px / dt_s) * hs;
                a.vel_sum_mps[1] += -(pixel_flow_y / f_px / dt_s) * hs;
                a.vel_frames += 1;
            }
        }
        self.lasttime_us = now_us;
        self.last_frame_ns = t_ns;
        self.frame_count_total = self.frame_count_total.wrapping_add(1);

        let sonar_age_us = (t_ns.saturating_sub(self.sonar_time_ns) / 1000) as u32;
        let a = &self.acc;
        let integral = IntegralFrame {
            frame_count_since_last_readout: a.frames,
            // i2c.c: f_integral.x = accumulated_x * 10.0f; — float → int16, toward zero.
            pixel_flow_x_integral: to_i16(a.flow_x_mrad * 10.0f32),
            pixel_flow_y_integral: to_i16(a.flow_y_mrad * 10.0f32),
            gyro_x_rate_integral: to_i16(a.gyro_mrad[0] * 10.0f32),
            gyro_y_rate_integral: to_i16(a.gyro_mrad[1] * 10.0f32),
            gyro_z_rate_integral: to_i16(a.gyro_mrad[2] * 10.0f32),
            integration_timespan_us: a.timespan_us,
            sonar_timestamp_us: sonar_age_us,
            ground_distance_mm: sonar_valid.map_or(0, |h| to_u16(h as f32 * 1000.0f32)),
            gyro_temperature_centi_c: m.gyro_temperature_centi_c,
            // The firmware's u16 mean, truncated to the u8 field.
            quality: a.quality_sum.checked_div(a.frames).unwrap_or(0) as u8,
        };
        let vel = |i: usize| {
            if a.vel_frames > 0 {
                to_i16((a.vel_sum_mps[i] / a.vel_frames as f64) as f32 * 1000.0f32)
            } else {
                0
            }
        };
        // i2c.c fills i2c_frame with the same float → int16 conversions (toward zero); the
        // gyro rates times `getGyroScalingFactor()`, which returns an int: 8.75 → 8.
        let scale = GYRO_SCALING_FACTOR as f32;
        self.last_frame = Frame {
            frame_count: self.frame_count_total,
            pixel_flow_x_sum: to_i16(pixel_flow_x as f32 * 10.0f32),
            pixel_flow_y_sum: to_i16(pixel_flow_y as f32 * 10.0f32),
            flow_comp_m_x: vel(0),
            flow_comp_m_y: vel(1),
            qual: quality as i16,
            gyro_x_rate: to_i16(gyro_board[0] as f32 * scale),
            gyro_y_rate: to_i16(gyro_board[1] as f32 * scale),
            gyro_z_rate: to_i16(gyro_board[2] as f32 * scale),
            gyro_range: GYRO_RANGE_INDEX,
            sonar_timestamp_ms: (sonar_age_us / 1000).min(255) as u8,
            ground_distance_mm: sonar_valid.map_or(-1, |h| to_i16(h as f32 * 1000.0f32)),
        };
        // Transfers are atomic here, so the buffer swap always happens.
        self.published_frame = self.last_frame.to_bytes();
        self.published_integral = integral.to_bytes();
    }

    /// The firmware's "byte received": a new transmit index.
    fn set_index(&mut self, r: u8) {
        self.tx_index1 = r as usize;
        self.tx_index2 = (r as usize).saturating_sub(FRAME_SIZE);
    }

    /// The firmware's "byte transmitting", once per byte clocked out.
    fn next_byte(&mut self) -> u8 {
        let b = if self.tx_index1 < FRAME_SIZE {
            let b = self.published_frame[self.tx_index1];
            self.tx_index1 += 1;
            b
        } else {
            // Past the end the firmware reads beyond its buffer; we send 0.
            let b = self
                .published_integral
                .get(self.tx_index2)
                .copied()
                .unwrap_or(0);
            if self.tx_index2 < INTEGRAL_FRAME_SIZE {
                self.tx_index2 += 1;
            }
            b
        };
        if self.tx_index2 >= INTEGRAL_RESET_INDEX {
            self.stop_accumulation = true;
        }
        b
    }
}

fn centi(c: f64) -> i16 {
    to_i16(c as f32 * 100.0f32)
}

/// C's float → int16 conversion as the firmware's compiled code does it: `vcvt.s32.f32`
/// truncates toward zero (saturating to i32), then `strh` keeps the low 16 bits (out of
/// range wraps; C leaves it undefined). The remainder of every read's integral is lost with
/// the reset that follows.
fn to_i16(x: f32) -> i16 {
    (x as i32) as i16
}

fn to_u16(x: f32) -> u16 {
    (x as u32) as u16
}

/// main.c / i2c.c: `focal_length_px = PARAM_FOCAL_LENGTH_MM / (4.0f * 6.0f) * 1000.0f`, a
/// float; the model gives it in pixels.
fn focal_length_px_f32(f_px: f64) -> f32 {
    f_px as f32
}

impl<C: Clock> ErrorType for SimPx4Flow<C> {
    type Error = ErrorKind;
}

impl<C: Clock> I2c for SimPx4Flow<C> {
    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), ErrorKind> {
        if address != self.address {
            return Err(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address));
        }
        self.stats.transactions += 1;
        let now = self.clock.now_ns();
        self.advance_to(now);
        if self.p.nack_probability > 0.0 && self.fault_rng.chance(self.p.nack_probability) {
            self.stats.injected_nacks += 1;
            return Err(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address));
        }
        for op in operations.iter_mut() {
            match op {
                Operation::Write(bytes) => {
                    for &b in bytes.iter() {
                        self.set_index(b);
                    }
                }
                Operation::Read(buf) => {
                    for slot in buf.iter_mut() {
                        *slot = self.next_byte();
                    }
                    if !buf.is_empty()
                        && self.p.corrupt_probability > 0.0
                        && self.fault_rng.chance(self.p.corrupt_probability)
                    {
                        let bit = (self.fault_rng.next_u64() % (buf.len() as u64 * 8)) as usize;
                        if let Some(b) = buf.get_mut(bit / 8) {
                            *b ^= 1 << (bit % 8);
                        }
                        self.stats.injected_bit_flips += 1;
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::driver::{Config, Px4Flow};
    use crate::frame::FrameCheck;
    use crate::velocity::{DecoderConfig, FlowDecoder};
    use agriloc_producer_runtime::VirtualClock;
    use agriloc_scenario::{FlowWindow, Scenario, SegmentKind};
    use shm_types::FlowSample;

    const T0: u64 = 10_000_000_000;

    fn ctx_with(f: impl FnOnce(&mut Scenario)) -> SimContext {
        let mut s = Scenario::default();
        s.flow.windows.clear();
        f(&mut s);
        SimContext::new(s, Some(7), T0)
    }

    fn decoder_for(ctx: &SimContext) -> FlowDecoder {
        let m = &ctx.scenario.flow;
        FlowDecoder::new(DecoderConfig {
            mounting: Mounting::new(m.yaw_mount_deg),
            read_period_us: 1e6 / m.read_rate_hz,
            frame_period_us: 1e6 / m.frame_rate_hz,
            sonar_min_m: SONAR_MIN_M,
            sonar_max_m: SONAR_MAX_M,
            sonar_max_age_us: 500_000,
        })
    }

    /// Reads the simulated device through the real driver at 250 Hz over [from_s, to_s).
    fn run(ctx: &SimContext, from_s: f64, to_s: f64) -> Vec<FlowSample> {
        run_every(ctx, from_s, to_s, 4_000_000)
    }

    /// The same, one read every `period_ns`.
    fn run_every(ctx: &SimContext, from_s: f64, to_s: f64, period_ns: u64) -> Vec<FlowSample> {
        let clock = VirtualClock::new(ctx.monotonic_ns(from_s));
        let dev = SimPx4Flow::new(ctx, clock.clone(), 0x42).unwrap();
        let mut drv = Px4Flow::new(dev, Config::default()).unwrap();
        let dec = decoder_for(ctx);
        let check = FrameCheck::new(ctx.scenario.flow.focal_length_px);
        let mut out = Vec::new();
        let mut t = ctx.monotonic_ns(from_s);
        while t < ctx.monotonic_ns(to_s) {
            clock.set(t);
            let raw = drv.read_integral_raw().unwrap();
            let f = IntegralFrame::from_bytes(&raw);
            check.check(&raw, &f).unwrap();
            out.push(dec.decode(&f, t));
            t += period_ns;
        }
        out
    }

    /// Mean and standard deviation of the velocity error against the true sensor-point velocity
    /// at each sample's measurement time, over the usable samples.
    fn velocity_error(ctx: &SimContext, samples: &[FlowSample]) -> ([f64; 2], [f64; 2], usize) {
        let r = ctx.scenario.flow.position_m;
        let mut sum = [0.0; 2];
        let mut sum2 = [0.0; 2];
        let mut n = 0;
        for s in samples.iter().filter(|s| s.flags == 0) {
            let truth = ctx.truth_at_ns(s.header.t_meas_ns).point_velocity_body(r);
            for i in 0..2 {
                let e = s.velocity_body_mps[i] - truth[i];
                sum[i] += e;
                sum2[i] += e * e;
            }
            n += 1;
        }
        let nf = n as f64;
        let mean = [sum[0] / nf, sum[1] / nf];
        let sd = [
            (sum2[0] / nf - mean[0] * mean[0]).sqrt(),
            (sum2[1] / nf - mean[1] * mean[1]).sqrt(),
        ];
        (mean, sd, n)
    }

    /// Mean of `f` over the samples without flags (sonar valid, window normal).
    fn mean_of(samples: &[FlowSample], f: impl Fn(&FlowSample) -> f64) -> f64 {
        let u: Vec<f64> = samples.iter().filter(|s| s.flags == 0).map(f).collect();
        u.iter().sum::<f64>() / u.len() as f64
    }

    #[test]
    fn straight_run_gives_the_true_velocity_within_noise() {
        for yaw in [0.0, 270.0] {
            let ctx = ctx_with(|s| s.flow.yaw_mount_deg = yaw);
            // Row 0 at cruise speed (0.8 m/s from t ≈ 4.6 s).
            let samples = run(&ctx, 6.0, 12.0);
            let (mean, sd, n) = velocity_error(&ctx, &samples);
            assert!(n > 1400, "{n} usable samples of {}", samples.len());
            // Forward, the truncation loses half a count per read (≈ 4 mm/s at 250 Hz).
            let loss = truncation_loss_mps(&samples);
            eprintln!("yaw {yaw}: bias {mean:?} predicted loss {loss}");
            assert!(
                (mean[0] + loss).abs() < 0.002 && mean[1].abs() < 0.002,
                "yaw {yaw}: bias {mean:?}, predicted loss {loss}"
            );
            // 0.15 px per frame over 1–2 frames of 2.5 ms at f = 667 px, h = 0.3 m, plus the
            // 1e-4 rad quantisation: ≈ 0.02–0.03 m/s per 4 ms sample.
            assert!(sd[0] > 0.005 && sd[0] < 0.05, "yaw {yaw}: sd {sd:?}");
            let v = mean_of(&samples, |s| s.velocity_body_mps[0]);
            assert!((v - (0.8 - loss)).abs() < 0.002, "{v}");
            // The first sonar reading comes up to 50 ms after power-on.
            assert!(samples[0].has(FlowSample::FLAG_SONAR_INVALID));
            // Straight, the gyro sees only its 0.004 rad/s bias: 1e-5 rad per 2.5 ms frame,
            // a tenth of the integral frame's 1e-4 rad step, so every read truncates it to 0.
            // (Real firmware behaviour: at 250 Hz reads rates below ~0.02 rad/s vanish.)
            for s in &samples {
                let steps = s.gyro_integral_rad[2] * 1e4;
                assert!((steps - steps.round()).abs() < 1e-9);
            }
            let w = mean_of(&samples, |s| s.yaw_rate_rps);
            assert!(w.abs() < 0.002, "{w}");
        }
    }

    /// The mean velocity lost to the truncation of the flow integrals: half a count (0.5e-4
    /// rad) per read, × h / T (toward zero; the samples carry T and h).
    fn truncation_loss_mps(samples: &[FlowSample]) -> f64 {
        mean_of(samples, |s| {
            0.5e-4 * s.ground_distance_m / (s.integration_us as f64 * 1e-6)
        })
    }

    #[test]
    fn the_integrals_are_converted_toward_zero_like_the_firmware() {
        assert_eq!(to_i16(1.99), 1);
        assert_eq!(to_i16(0.99), 0);
        assert_eq!(to_i16(-0.99), 0);
        assert_eq!(to_i16(-1.99), -1);
        // Out of range the compiled firmware keeps the low 16 bits of the int32.
        assert_eq!(to_i16(40_000.0), (40_000i32 - 65_536) as i16);
        assert_eq!(to_u16(-3.0), 0);
        assert_eq!(to_u16(299.9), 299);
    }

    #[test]
    fn a_slow_yaw_reads_zero_on_every_read_at_250_hz_and_nothing_carries_over() {
        // 0.5°/s seen by the gyro only (a straight row, noise off so only the conversion
        // shows): ≤ 2 frames × 2.5 ms × 0.0087 rad/s = 0.44 counts per read.
        let rate = 0.5f64.to_radians();
        let ctx = ctx_with(|s| {
            s.flow.gyro_bias_rps = [0.0, 0.0, rate];
            s.flow.gyro_noise_rps = 0.0;
        });
        let samples = run(&ctx, 6.0, 12.0);
        assert!(samples.len() > 1400, "{}", samples.len());
        let total_s: f64 = samples.iter().map(|s| s.integration_us as f64 * 1e-6).sum();
        // 5 s of it would be 0.044 rad = 436 counts if the remainders carried over.
        assert!(rate * total_s / 1e-4 > 400.0, "{total_s}");
        for s in &samples {
            assert_eq!(s.gyro_integral_rad[2], 0.0, "{s:?}");
        }
        // Read every 20 ms, the same rate is 1.75 counts per read: 1 count survives.
        let ctx = ctx_with(|s| {
            s.flow.gyro_bias_rps = [0.0, 0.0, rate];
            s.flow.gyro_noise_rps = 0.0;
            s.flow.read_rate_hz = 50.0;
        });
        let slow = run_every(&ctx, 6.0, 12.0, 20_000_000);
        for s in slow.iter().skip(1) {
            assert_eq!(s.integration_us, 20_000, "{s:?}");
            assert!((s.gyro_integral_rad[2] - 1e-4).abs() < 1e-12, "{s:?}");
        }
        // At 25 Hz, 3.5 counts per read: 3 survive, and the decoder takes the 40 ms windows
        // as normal (no flags once the sonar is up, ≤ 50 ms after power-on).
        let ctx = ctx_with(|s| {
            s.flow.gyro_bias_rps = [0.0, 0.0, rate];
            s.flow.gyro_noise_rps = 0.0;
            s.flow.read_rate_hz = 25.0;
        });
        let slow = run_every(&ctx, 6.0, 12.0, 40_000_000);
        for s in slow.iter().skip(3) {
            assert_eq!((s.integration_us, s.flags), (40_000, 0), "{s:?}");
            assert!((s.gyro_integral_rad[2] - 3e-4).abs() < 1e-12, "{s:?}");
        }
    }

    #[test]
    fn a_turn_shows_the_lever_arm_velocity() {
        let ctx = ctx_with(|_| {});
        // The second quarter arc of the first headland turn, at the turn speed.
        let arc = ctx
            .trajectory
            .segments()
            .iter()
            .filter(|s| s.kind == SegmentKind::Turn(0) && s.curvature != 0.0)
            .nth(1)
            .unwrap()
            .clone();
        let samples = run(&ctx, arc.t0 + 0.3, arc.t0 + arc.duration - 0.3);
        let (mean, sd, n) = velocity_error(&ctx, &samples);
        assert!(n > 200, "{n}");
        assert!(
            mean[0].abs() < 0.01 && mean[1].abs() < 0.01,
            "bias {mean:?}"
        );
        assert!(sd[1] < 0.06, "{sd:?}");
        // ω·r_x = (0.5 / 1.5) × 0.25 ≈ 0.083 m/s to the left.
        let lateral = mean_of(&samples, |s| s.velocity_body_mps[1]);
        assert!((lateral - 0.5 / 1.5 * 0.25).abs() < 0.01, "{lateral}");
        // Window-weighted yaw rate (Σ Δθ / Σ T), as a filter summing integrals would see it.
        let (dth, dt) = samples.iter().fold((0.0, 0.0), |(a, b), s| {
            (
                a + s.gyro_integral_rad[2],
                b + s.integration_us as f64 * 1e-6,
            )
        });
        // The firmware truncates every read's integral toward zero: at 250 Hz reads of
        // ~1.6 frames that loses about half a count (5e-5 rad) per 4 ms, 0.0125 rad/s.
        let loss = 0.5 / 1.5 + 0.004 - dth / dt;
        assert!(loss > 0.008 && loss < 0.017, "{loss}");
        // Rotation blur lowers the quality: 180 − 60 × 0.33 ≈ 160.
        let q = samples.iter().map(|s| s.quality as f64).sum::<f64>() / samples.len() as f64;
        assert!((q - 160.0).abs() < 5.0, "{q}");
    }

    #[test]
    fn the_true_scale_error_shows_in_the_velocity() {
        let ctx = ctx_with(|s| s.flow.scale_true = 1.05);
        let samples = run(&ctx, 6.0, 10.0);
        let v = mean_of(&samples, |s| s.velocity_body_mps[0]);
        let loss = truncation_loss_mps(&samples);
        eprintln!("scale: {v} loss {loss}");
        assert!(
            (v - (0.84 - loss)).abs() < 0.002,
            "{v}, predicted loss {loss}"
        );
    }

    #[test]
    fn dropout_and_bad_light_windows() {
        let ctx = ctx_with(|s| {
            s.flow.windows = vec![
                FlowWindow {
                    from_s: 6.0,
                    to_s: 7.0,
                    kind: FlowWindowKind::Dropout,
                },
                FlowWindow {
                    from_s: 8.0,
                    to_s: 10.0,
                    kind: FlowWindowKind::BadLight,
                },
            ];
        });
        let samples = run(&ctx, 5.0, 11.0);
        let at = |s: &FlowSample| ctx.scenario_time_s(s.header.t_meas_ns);
        let dropout: Vec<_> = samples
            .iter()
            .filter(|s| at(s) > 6.01 && at(s) < 6.99)
            .collect();
        assert!(dropout.len() > 200);
        assert!(dropout.iter().all(|s| s.has(FlowSample::FLAG_STALE)
            && s.has(FlowSample::FLAG_QUALITY_ZERO)
            && s.frame_count == 0
            && s.integration_us == 0
            && s.velocity_body_mps == [0.0; 2]));
        let good: Vec<_> = samples
            .iter()
            .filter(|s| at(s) > 5.0 && at(s) < 6.0)
            .collect();
        let dark: Vec<_> = samples
            .iter()
            .filter(|s| at(s) > 8.01 && at(s) < 9.99)
            .collect();
        let mean_q = |v: &[&FlowSample]| {
            let u: Vec<_> = v.iter().filter(|s| s.quality > 0).collect();
            u.iter().map(|s| s.quality as f64).sum::<f64>() / u.len() as f64
        };
        assert!((mean_q(&good) - 180.0).abs() < 5.0);
        assert!((mean_q(&dark) - 40.0).abs() < 5.0, "{}", mean_q(&dark));
        // A quarter of the dark frames fail: some reads get no frame at all.
        assert!(dark.iter().any(|s| s.has(FlowSample::FLAG_STALE)));
        let spread = |v: &[&FlowSample]| {
            let u: Vec<f64> = v
                .iter()
                .filter(|s| s.flags == 0)
                .map(|s| s.velocity_body_mps[1])
                .collect();
            let m = u.iter().sum::<f64>() / u.len() as f64;
            (u.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / u.len() as f64).sqrt()
        };
        assert!(
            spread(&dark) > 2.5 * spread(&good),
            "{} vs {}",
            spread(&dark),
            spread(&good)
        );
        // After the dropout the window restarts normally.
        let after: Vec<_> = samples
            .iter()
            .filter(|s| at(s) > 7.05 && at(s) < 7.5)
            .collect();
        assert!(after.iter().all(|s| !s.has(FlowSample::FLAG_BAD_INTERVAL)));
    }

    fn read_raw(dev: &mut SimPx4Flow<VirtualClock>, reg: u8, n: usize) -> Vec<u8> {
        let mut buf = vec![0u8; n];
        dev.write(0x42, &[reg]).unwrap();
        dev.read(0x42, &mut buf).unwrap();
        buf
    }

    #[test]
    fn firmware_resets_only_after_byte_26_and_at_the_next_frame() {
        let ctx = ctx_with(|_| {});
        let t = ctx.monotonic_ns(6.0);
        let clock = VirtualClock::new(t);
        let mut dev = SimPx4Flow::new(&ctx, clock.clone(), 0x42).unwrap();
        read_raw(&mut dev, 0x16, 28); // power on
        let span = |b: &[u8]| IntegralFrame::parse(b).unwrap().integration_timespan_us;
        clock.advance(10_000_000);
        read_raw(&mut dev, 0x16, 28); // a full read: the next frame starts a new window
        // Reads of 25 bytes (the Arduino library) do not reset: the window keeps growing.
        clock.advance(10_000_000);
        let a = span(&read_raw(&mut dev, 0x16, 25));
        clock.advance(10_000_000);
        let b = span(&read_raw(&mut dev, 0x16, 25));
        assert!((9_000..=10_000).contains(&a), "{a}");
        assert!((19_000..=20_000).contains(&b), "{b}");
        // A 27-byte read does.
        clock.advance(10_000_000);
        let c = span(&read_raw(&mut dev, 0x16, 27));
        assert!((29_000..=30_000).contains(&c), "{c}");
        clock.advance(10_000_000);
        let d = span(&read_raw(&mut dev, 0x16, 28));
        assert!((9_000..=10_000).contains(&d), "{d}");
        // Two reads within one frame period return the same window twice.
        clock.advance(1_000_000);
        let e1 = read_raw(&mut dev, 0x16, 28);
        clock.advance(100_000);
        let e2 = read_raw(&mut dev, 0x16, 28);
        if dev.stats().flow_frames > 0 {
            assert_eq!(e1, e2);
        }
        // Register 0x00 streams i2c_frame and then the integral frame.
        clock.advance(20_000_000);
        let both = read_raw(&mut dev, 0x00, 50);
        let f = Frame::parse(&both[..22]).unwrap();
        assert_eq!(f.gyro_range, 0, "the firmware's default ±250 °/s");
        assert!((f.ground_distance_mm - 300).abs() < 10, "{f:?}");
        // The firmware's own velocity (mm/s, board axes; board x is forward at yaw 0).
        assert!(
            (f.flow_comp_m_x - 800).abs() < 100 && f.flow_comp_m_y.abs() < 100,
            "{f:?}"
        );
        assert!(span(&both[22..]) > 0);
        // Other addresses are not acknowledged.
        assert_eq!(
            dev.write(0x43, &[0x16]),
            Err(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address))
        );
    }

    #[test]
    fn same_seed_and_poll_times_give_identical_bytes() {
        let bytes = |seed: u64| {
            let mut s = Scenario::default();
            s.flow.windows.clear();
            let ctx = SimContext::new(s, Some(seed), T0);
            let clock = VirtualClock::new(0);
            let mut dev = SimPx4Flow::new(&ctx, clock.clone(), 0x42).unwrap();
            let mut all = Vec::new();
            for k in 0..500u64 {
                clock.set(ctx.monotonic_ns(5.0) + k * 4_000_000 + (k % 3) * 170_000);
                all.extend(read_raw(&mut dev, 0x16, 28));
            }
            all
        };
        assert_eq!(bytes(3), bytes(3));
        assert_ne!(bytes(3), bytes(4));
    }

    #[test]
    fn bus_faults_are_retried_by_the_driver() {
        let ctx = ctx_with(|s| s.flow.i2c_nack_probability = 0.2);
        let clock = VirtualClock::new(ctx.monotonic_ns(5.0));
        let dev = SimPx4Flow::new(&ctx, clock.clone(), 0x42).unwrap();
        let mut drv = Px4Flow::new(dev, Config::default()).unwrap();
        let mut ok = 0;
        for _ in 0..1000 {
            clock.advance(4_000_000);
            if drv.read_integral_raw().is_ok() {
                ok += 1;
            }
        }
        let s = *drv.stats();
        let injected = drv.bus_mut().stats().injected_nacks;
        // Each of index write and read may be refused: P(read fails) = 1 − 0.8² = 0.36 per
        // attempt, 0.36³ ≈ 5 % after two retries.
        assert!((920..=980).contains(&ok), "{ok}");
        assert_eq!(s.errors, injected);
        assert_eq!(s.nack_address, injected);
        assert_eq!(s.failed_reads, 1000 - ok);
        assert!(s.retries > 300, "{s:?}");
    }
}
