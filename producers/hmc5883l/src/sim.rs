//! The simulated HMC5883L: a device model that implements `embedded_hal::i2c::I2c`, so the real
//! driver and decoder run unchanged on top of it.
//!
//! What it models, byte for byte:
//! * the 13 registers, the auto-incrementing pointer (which wraps from 0x08 back to 0x03), the
//!   "H43" identification, reads of unknown registers returning 0 and writes to read-only ones
//!   being ignored;
//! * configuration writes: averaging (noise / √n), output rate (continuous-mode period), gain
//!   (counts per gauss, effective from the *second* measurement after the change), bias
//!   (self-test), operating mode (continuous, single, idle);
//! * the data registers X, Z, Y big-endian; −4096 on any axis beyond −2048..2047; the LOCK
//!   rule (a partial read holds the data until all six bytes were read);
//! * optional NACKs (scenario `mag.nack_probability`, or scripted), a brown-out reset, and a
//!   QMC5883L variant that answers at 0x0D instead;
//! * the field: `m = A · R(t)ᵀ · (earth field + nearby metal) + c + noise` in sensor axes, with
//!   the earth field from intensity / inclination / declination, A the soft iron and c the
//!   hard iron of the scenario, R(t) the body attitude, the mounting remap between body and
//!   sensor axes.
//!
//! Time comes from a [`Clock`]: the real CLOCK_MONOTONIC in the producer, a `VirtualClock`
//! offline. Measurements complete on the device's own grid (6 ms after the mode write, then
//! every period); noise is seeded per measurement index, so a run is a pure function of the
//! scenario, the seed and the times of the bus transactions.

use core::f64::consts::PI;

use agriloc_producer_runtime::{SimContext, VirtualClock};
use agriloc_scenario::rng::streams;
use agriloc_scenario::{MagModel, Rng};
use embedded_hal::delay::DelayNs;
use embedded_hal::i2c::{ErrorKind, ErrorType, I2c, NoAcknowledgeSource, Operation};
use shm_types::clock::Clock;

use crate::decode::{AxisRemap, Counts, encode_counts};
#[cfg(test)]
use crate::registers::QMC5883L_ADDRESS;
use crate::registers::{
    ADDRESS, COUNTS_MAX, COUNTS_MIN, ConfigA, DataRate, Gain, IDENTITY, MEASUREMENT_TIME_NS,
    MeasurementBias, OVERFLOW_COUNTS, QMC5883L_CHIP_ID, QMC5883L_CHIP_ID_REGISTER, REGISTER_COUNT,
    Register, SELF_TEST_BIAS_GAUSS, status,
};

type Mat3 = [[f64; 3]; 3];

fn mat_vec(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    m.map(|r| r[0] * v[0] + r[1] * v[1] + r[2] * v[2])
}

fn mat_t_vec(m: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [
        m[0][0] * v[0] + m[1][0] * v[1] + m[2][0] * v[2],
        m[0][1] * v[0] + m[1][1] * v[1] + m[2][1] * v[2],
        m[0][2] * v[0] + m[1][2] * v[1] + m[2][2] * v[2],
    ]
}

/// Body (FRD) → NED rotation from yaw ψ (clockwise from north), pitch θ, roll φ (Z-Y-X).
pub(crate) fn body_to_ned(yaw_rad: f64, pitch_rad: f64, roll_rad: f64) -> Mat3 {
    let (sy, cy) = yaw_rad.sin_cos();
    let (sp, cp) = pitch_rad.sin_cos();
    let (sr, cr) = roll_rad.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// Earth field in NED (gauss) from intensity, inclination (down +) and declination (east +).
pub(crate) fn earth_field_ned(model: &MagModel) -> [f64; 3] {
    let i = model.inclination_deg.to_radians();
    let d = model.declination_deg.to_radians();
    let f = model.field_gauss;
    [f * i.cos() * d.cos(), f * i.cos() * d.sin(), f * i.sin()]
}

/// How the simulated sensor moves.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum SimMotion {
    /// Mounted on the scenario's robot: heading from the trajectory, roll and pitch from the
    /// ground's bumps (`ground`), near the metal objects of `mag.disturbance`.
    Scenario,
    /// Turned freely by hand on the bench, away from metal (a calibration capture): yaw, pitch
    /// and roll each sweep full circles at incommensurate rates, so that the field direction
    /// visits the whole sphere of sensor directions.
    FreeRotations {
        start_ns: u64,
        rates_rps: [f64; 3],
        phases_rad: [f64; 3],
    },
    /// On a turntable away from metal, turning at a constant rate about the vertical, with a
    /// fixed pitch and roll (0 = level): the check capture with a reference heading.
    LevelTurn {
        start_ns: u64,
        start_heading_deg: f64,
        rate_dps: f64,
        pitch_deg: f64,
        roll_deg: f64,
    },
}

impl SimMotion {
    /// Free rotations with rates and phases drawn from the seed (stream `MAG_CALIBRATION`):
    /// about 0.3–0.8 rad/s per angle, a slow hand motion.
    pub(crate) fn free_rotations(seed: u64, start_ns: u64) -> Self {
        let mut rng = Rng::stream(seed, streams::MAG_CALIBRATION);
        let base = [0.31, 0.53, 0.71];
        let rates_rps = base.map(|r| r * rng.range(0.85, 1.15));
        let phases_rad = [0; 3].map(|_| rng.range(0.0, 2.0 * PI));
        Self::FreeRotations {
            start_ns,
            rates_rps,
            phases_rad,
        }
    }
}

/// The magnetic world one simulated sensor sees.
#[derive(Debug, Clone)]
pub(crate) struct MagWorld {
    ctx: SimContext,
    motion: SimMotion,
    remap: AxisRemap,
    earth_ned: [f64; 3],
}

impl MagWorld {
    pub(crate) fn new(ctx: SimContext, motion: SimMotion, remap: AxisRemap) -> Self {
        let earth_ned = earth_field_ned(&ctx.scenario.mag);
        Self {
            ctx,
            motion,
            remap,
            earth_ned,
        }
    }

    pub(crate) fn model(&self) -> &MagModel {
        &self.ctx.scenario.mag
    }

    /// Body → NED attitude at `t_ns`, and the ENU position where metal objects matter.
    pub(crate) fn attitude(&self, t_ns: u64) -> (Mat3, Option<[f64; 2]>) {
        let since = |start: u64| (t_ns as i128 - start as i128) as f64 * 1e-9;
        match &self.motion {
            SimMotion::Scenario => {
                let s = self.ctx.truth_at_ns(t_ns);
                let yaw = PI / 2.0 - s.heading_rad;
                // Bumpy ground tilts the body (and the field in it): the level-assumed
                // heading then errs by ≈ tilt·tan(inclination).
                let ([roll, pitch], _) = self.ctx.tilt_at_ns(t_ns);
                (body_to_ned(yaw, pitch, roll), Some([s.x_m, s.y_m]))
            }
            SimMotion::FreeRotations {
                start_ns,
                rates_rps,
                phases_rad,
            } => {
                let t = since(*start_ns);
                let a = [0, 1, 2].map(|k| phases_rad[k] + rates_rps[k] * t);
                (body_to_ned(a[0], a[1], a[2]), None)
            }
            SimMotion::LevelTurn {
                start_ns,
                start_heading_deg,
                rate_dps,
                pitch_deg,
                roll_deg,
            } => {
                let yaw = (start_heading_deg + rate_dps * since(*start_ns)).to_radians();
                (
                    body_to_ned(yaw, pitch_deg.to_radians(), roll_deg.to_radians()),
                    None,
                )
            }
        }
    }

    /// Heading of the body x axis, clockwise from true north, in [0, 360) degrees: the
    /// reference a turntable or RTK would give.
    pub(crate) fn true_heading_deg(&self, t_ns: u64) -> f64 {
        let (r, _) = self.attitude(t_ns);
        // Body x in NED is the first column of R.
        let h = r[1][0].atan2(r[0][0]).to_degrees();
        h.rem_euclid(360.0)
    }

    /// Field of the environment at the sensor in NED (earth + nearby metal), gauss.
    pub(crate) fn field_ned(&self, position_enu: Option<[f64; 2]>) -> [f64; 3] {
        let mut b = self.earth_ned;
        if let Some(p) = position_enu {
            for d in &self.model().disturbances {
                let dist = ((p[0] - d.center_m[0]).powi(2) + (p[1] - d.center_m[1]).powi(2)).sqrt();
                if d.radius_m > 0.0 && dist < d.radius_m {
                    let k = 1.0 - dist / d.radius_m;
                    // ENU (e, n, u) → NED (n, e, −u).
                    b[0] += k * d.field_gauss[1];
                    b[1] += k * d.field_gauss[0];
                    b[2] -= k * d.field_gauss[2];
                }
            }
        }
        b
    }

    /// Noise-free measured field in sensor axes (gauss): `A · (sensor ← body) · Rᵀ · b + c`.
    pub(crate) fn field_sensor_gauss(&self, t_ns: u64) -> [f64; 3] {
        let (r, pos) = self.attitude(t_ns);
        let b_body = mat_t_vec(&r, self.field_ned(pos));
        let b_sensor = self.remap.to_sensor(b_body);
        let m = mat_vec(&self.model().soft_iron, b_sensor);
        let c = self.model().hard_iron_gauss;
        [m[0] + c[0], m[1] + c[1], m[2] + c[2]]
    }
}

/// Which chip the simulated board carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SimChip {
    Hmc5883l,
    /// The common substitute: answers at 0x0D with chip id 0xFF, nothing at 0x1E.
    Qmc5883l,
}

/// Device-side counters (what a logic analyser would show).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct SimStats {
    pub transactions: u64,
    pub nacks: u64,
    pub measurements: u64,
    /// Measurements not placed because the data registers were locked.
    pub dropped_locked: u64,
}

/// The simulated HMC5883L on its I2C bus.
pub(crate) struct SimHmc5883l<C: Clock> {
    clock: C,
    world: MagWorld,
    chip: SimChip,
    address: u8,
    seed: u64,
    regs: [u8; REGISTER_COUNT],
    pointer: u8,
    /// Data bytes read since the last complete 6-byte read (bit i = register 3 + i).
    data_mask: u8,
    locked: bool,
    ready: bool,
    /// Gain measurements are taken with, and a change waiting for the next-but-one measurement.
    gain_in_use: Gain,
    pending_gain: Option<(Gain, u8)>,
    next_meas_ns: Option<u64>,
    meas_index: u64,
    nack_rng: Rng,
    fail_next: u32,
    stats: SimStats,
}

/// Power-up to first data in the default single-measurement mode (datasheet: ≈ 56 ms).
const POWER_UP_NS: u64 = 56_000_000;
const MODE_POWER_ON: u8 = 0x01;
const MODE_IDLE: u8 = 0x03;

impl<C: Clock> SimHmc5883l<C> {
    /// A freshly powered HMC5883L (power-on registers, one single measurement under way).
    pub(crate) fn new(clock: C, world: MagWorld, seed: u64) -> Self {
        let mut d = Self {
            clock,
            world,
            chip: SimChip::Hmc5883l,
            address: ADDRESS,
            seed,
            regs: [0; REGISTER_COUNT],
            pointer: 0,
            data_mask: 0,
            locked: false,
            ready: false,
            gain_in_use: Gain::Ga1_3,
            pending_gain: None,
            next_meas_ns: None,
            meas_index: 0,
            nack_rng: Rng::stream(seed ^ 0x4E41_434B, streams::MAG),
            fail_next: 0,
            stats: SimStats::default(),
        };
        d.power_cycle();
        d
    }

    /// The same board carrying a QMC5883L instead.
    #[cfg(test)]
    pub(crate) fn qmc5883l(clock: C, world: MagWorld, seed: u64) -> Self {
        let mut d = Self::new(clock, world, seed);
        d.chip = SimChip::Qmc5883l;
        d.address = QMC5883L_ADDRESS;
        d
    }

    pub(crate) fn world(&self) -> &MagWorld {
        &self.world
    }
    #[cfg(test)]
    pub(crate) fn stats(&self) -> SimStats {
        self.stats
    }

    /// The next `n` transactions are not acknowledged.
    #[cfg(test)]
    pub(crate) fn fail_next(&mut self, n: u32) {
        self.fail_next = n;
    }

    /// A brown-out: registers return to their power-on values (CRA 0x10, CRB 0x20, single mode).
    pub(crate) fn power_cycle(&mut self) {
        self.regs = [0; REGISTER_COUNT];
        self.regs[Register::ConfigA as usize] = ConfigA::POWER_ON;
        self.regs[Register::ConfigB as usize] = Gain::Ga1_3.crb();
        self.regs[Register::Mode as usize] = MODE_POWER_ON;
        self.regs[Register::IdA as usize..=Register::IdC as usize].copy_from_slice(&IDENTITY);
        self.pointer = 0;
        self.data_mask = 0;
        self.locked = false;
        self.ready = false;
        self.gain_in_use = Gain::Ga1_3;
        self.pending_gain = None;
        self.next_meas_ns = Some(self.clock.now_ns() + POWER_UP_NS);
    }

    fn cra(&self) -> ConfigA {
        ConfigA::from_bits(self.regs[Register::ConfigA as usize]).unwrap_or(ConfigA {
            averaging: crate::registers::SamplesAveraged::One,
            rate: DataRate::Hz15,
            bias: MeasurementBias::Normal,
        })
    }

    fn continuous(&self) -> bool {
        self.regs[Register::Mode as usize] & 0b11 == 0b00
    }

    /// Runs the measurement grid up to `now`.
    fn advance(&mut self, now: u64) {
        while let Some(t) = self.next_meas_ns {
            if t > now {
                break;
            }
            let period = self.cra().rate.period_ns();
            let mut t = t;
            if self.continuous() {
                // Far behind (nobody polled for a while): only the newest measurement can be
                // in the registers; account for the skipped ones and jump.
                let behind = (now - t) / period;
                if behind > 2 {
                    let skip = behind - 1;
                    for _ in 0..skip.min(2) {
                        self.step_gain();
                    }
                    if self.locked {
                        self.stats.dropped_locked += skip;
                    }
                    self.meas_index += skip;
                    self.stats.measurements += skip;
                    t += skip * period;
                }
            }
            self.step_gain();
            self.measure(t);
            self.next_meas_ns = if self.continuous() {
                Some(t + period)
            } else {
                self.regs[Register::Mode as usize] = MODE_IDLE;
                None
            };
        }
    }

    fn step_gain(&mut self) {
        if let Some((g, skip)) = self.pending_gain {
            if skip > 0 {
                self.pending_gain = Some((g, skip - 1));
            } else {
                self.gain_in_use = g;
                self.pending_gain = None;
            }
        }
    }

    /// One measurement completing at `t_ns`.
    fn measure(&mut self, t_ns: u64) {
        let index = self.meas_index;
        self.meas_index += 1;
        self.stats.measurements += 1;
        if self.locked {
            self.stats.dropped_locked += 1;
            return;
        }
        let counts = self.counts_at(t_ns, index);
        let bytes = encode_counts(counts);
        self.regs[Register::DataXMsb as usize..=Register::DataYLsb as usize]
            .copy_from_slice(&bytes);
        self.ready = true;
    }

    fn counts_at(&self, t_ns: u64, index: u64) -> Counts {
        let model = self.world.model();
        let cra = self.cra();
        let gain = self.gain_in_use.lsb_per_gauss() as f64;
        let mut rng = Rng::stream(
            self.seed
                .wrapping_add(index.wrapping_mul(0x9E37_79B9_7F4A_7C15)),
            streams::MAG,
        );
        let sigma = model.noise_gauss / (cra.averaging.count() as f64).sqrt();
        let ext = self.world.field_sensor_gauss(t_ns);
        let in_range = |v: f64| (COUNTS_MIN as f64..=COUNTS_MAX as f64).contains(&v.round());
        let sign = match cra.bias {
            MeasurementBias::Normal => 0.0,
            MeasurementBias::Positive => 1.0,
            MeasurementBias::Negative => -1.0,
        };
        let axis = |k: usize, rng: &mut Rng| -> i16 {
            if sign == 0.0 {
                let v = (ext[k] + rng.normal(sigma)) * gain;
                if in_range(v) {
                    v.round() as i16
                } else {
                    OVERFLOW_COUNTS
                }
            } else {
                // Two acquisitions, without and with the strap field; the output is their
                // difference, −4096 if either saturated.
                let bias = sign * SELF_TEST_BIAS_GAUSS[k] * model.bias_field_scale;
                let first = ext[k] * gain;
                let second = (ext[k] + bias) * gain;
                if !in_range(first) || !in_range(second) {
                    return OVERFLOW_COUNTS;
                }
                let v = (bias + rng.normal(sigma * core::f64::consts::SQRT_2)) * gain;
                if in_range(v) {
                    v.round() as i16
                } else {
                    OVERFLOW_COUNTS
                }
            }
        };
        let x = axis(0, &mut rng);
        let y = axis(1, &mut rng);
        let z = axis(2, &mut rng);
        Counts { x, y, z }
    }

    fn read_register(&mut self, reg: u8) -> u8 {
        if self.chip == SimChip::Qmc5883l {
            return if reg == QMC5883L_CHIP_ID_REGISTER {
                QMC5883L_CHIP_ID
            } else {
                0
            };
        }
        match reg {
            0x00..=0x02 => {
                if reg == Register::Mode as u8 {
                    // Reading the Mode register locks the data registers (datasheet p. 16).
                    self.locked = true;
                }
                self.regs[reg as usize]
            }
            0x03..=0x08 => {
                self.data_mask |= 1 << (reg - 0x03);
                self.regs[reg as usize]
            }
            0x09 => {
                (if self.locked { status::LOCK } else { 0 })
                    | (if self.ready { status::RDY } else { 0 })
            }
            0x0A..=0x0C => self.regs[reg as usize],
            _ => 0,
        }
    }

    fn next_pointer(p: u8) -> u8 {
        match p {
            // After the sixth data byte the pointer returns to X MSB for the next read.
            0x08 => 0x03,
            0x0C => 0x00,
            p => p.saturating_add(1),
        }
    }

    fn write_register(&mut self, reg: u8, value: u8, now: u64) {
        if self.chip == SimChip::Qmc5883l {
            return;
        }
        match reg {
            0x00 => {
                self.regs[0] = value;
                self.unlock();
            }
            0x01 => {
                self.regs[1] = value;
                let g = Gain::from_crb(value);
                // Effective from the second measurement after the change.
                self.pending_gain = Some((g, 1));
            }
            0x02 => {
                self.regs[2] = value;
                self.unlock();
                self.ready = false;
                self.next_meas_ns = match value & 0b11 {
                    0b00 | 0b01 => Some(now + MEASUREMENT_TIME_NS),
                    _ => None,
                };
            }
            // Read-only and unknown registers ignore writes.
            _ => {}
        }
    }

    fn unlock(&mut self) {
        self.locked = false;
        self.data_mask = 0;
    }
}

impl<C: Clock> ErrorType for SimHmc5883l<C> {
    type Error = ErrorKind;
}

impl<C: Clock> I2c for SimHmc5883l<C> {
    fn transaction(
        &mut self,
        address: u8,
        operations: &mut [Operation<'_>],
    ) -> Result<(), Self::Error> {
        let now = self.clock.now_ns();
        self.stats.transactions += 1;
        if address != self.address {
            return Err(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address));
        }
        let p = self.world.model().nack_probability;
        if self.fail_next > 0 || (p > 0.0 && self.nack_rng.chance(p)) {
            self.fail_next = self.fail_next.saturating_sub(1);
            self.stats.nacks += 1;
            return Err(ErrorKind::NoAcknowledge(NoAcknowledgeSource::Address));
        }
        self.advance(now);
        for op in operations.iter_mut() {
            match op {
                Operation::Write(bytes) => {
                    let Some((&reg, data)) = bytes.split_first() else {
                        continue;
                    };
                    self.pointer = reg;
                    for &b in data {
                        let r = self.pointer;
                        self.write_register(r, b, now);
                        self.pointer = Self::next_pointer(r);
                    }
                }
                Operation::Read(buf) => {
                    for b in buf.iter_mut() {
                        let r = self.pointer;
                        *b = self.read_register(r);
                        self.pointer = Self::next_pointer(r);
                    }
                }
            }
        }
        if self.data_mask == 0x3F {
            self.unlock();
        } else if self.data_mask != 0 {
            self.locked = true;
        }
        Ok(())
    }
}

/// A delay that advances a [`VirtualClock`] (the self-test on the simulated chip, offline).
#[derive(Debug, Clone)]
pub(crate) struct VirtualDelay(pub VirtualClock);

impl DelayNs for VirtualDelay {
    fn delay_ns(&mut self, ns: u32) {
        self.0.advance(ns as u64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::{MagDecoder, decode_counts, heading_true_rad};
    use crate::driver::{Error, Hmc5883l};
    use crate::registers::Config;
    use agriloc_scenario::Scenario;

    fn level_world(heading_deg: f64, model: MagModel) -> MagWorld {
        let sc = Scenario {
            mag: model,
            ..Scenario::default()
        };
        let ctx = SimContext::new(sc, Some(7), 0);
        MagWorld::new(
            ctx,
            SimMotion::LevelTurn {
                start_ns: 0,
                start_heading_deg: heading_deg,
                rate_dps: 0.0,
                pitch_deg: 0.0,
                roll_deg: 0.0,
            },
            AxisRemap::IDENTITY,
        )
    }

    fn clean_model() -> MagModel {
        MagModel {
            hard_iron_gauss: [0.0; 3],
            soft_iron: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            noise_gauss: 0.0,
            declination_deg: 0.0,
            ..MagModel::default()
        }
    }

    #[test]
    fn through_the_real_driver_the_heading_is_the_true_one() {
        for heading in [0.0, 37.0, 90.0, 181.0, 300.0] {
            let clock = VirtualClock::new(1_000_000_000);
            let dev = SimHmc5883l::new(clock.clone(), level_world(heading, clean_model()), 1);
            let mut d = Hmc5883l::new(dev);
            d.init(Config::default()).unwrap();
            clock.advance(d.settle_ns());
            let c = d.read_counts().unwrap();
            let r = MagDecoder::new(1090, AxisRemap::IDENTITY).reading(c);
            let err = (r.heading_mag_rad.to_degrees() - heading + 540.0).rem_euclid(360.0) - 180.0;
            // Quantisation 0.92 mG on a 0.21 G horizontal field: < 0.3°.
            assert!(err.abs() < 0.3, "heading {heading}: error {err}");
            // |m| = 0.48 G within quantisation.
            assert!((crate::decode::norm(r.field_sensor_gauss) - 0.48).abs() < 0.002);
        }
    }

    #[test]
    fn declination_and_the_reference_agree() {
        let model = MagModel {
            declination_deg: 10.0,
            ..clean_model()
        };
        let clock = VirtualClock::new(0);
        let dev = SimHmc5883l::new(clock.clone(), level_world(50.0, model), 1);
        let reference = dev.world().true_heading_deg(0);
        assert!((reference - 50.0).abs() < 1e-9);
        let mut d = Hmc5883l::new(dev);
        d.init(Config::default()).unwrap();
        clock.advance(d.settle_ns());
        let c = d.read_counts().unwrap();
        let r = MagDecoder::new(1090, AxisRemap::IDENTITY).reading(c);
        // Magnetic heading = true − declination = 40°; adding it back gives the reference.
        assert!((r.heading_mag_rad.to_degrees() - 40.0).abs() < 0.3);
        let t = heading_true_rad(r.heading_mag_rad, 10f64.to_radians()).to_degrees();
        assert!((t - reference).abs() < 0.3);
    }

    #[test]
    fn gain_takes_effect_on_the_second_measurement() {
        let clock = VirtualClock::new(0);
        let dev = SimHmc5883l::new(clock.clone(), level_world(0.0, clean_model()), 1);
        let mut d = Hmc5883l::new(dev);
        d.init(Config {
            rate: DataRate::Hz75,
            gain: Gain::Ga4_7,
            ..Config::default()
        })
        .unwrap();
        let p = DataRate::Hz75.period_ns();
        // Measurement 0 at +6 ms: still the old gain (1090); 1 at +6 ms + p: 390.
        clock.advance(MEASUREMENT_TIME_NS);
        let first = d.read_counts().unwrap();
        clock.advance(p);
        let second = d.read_counts().unwrap();
        let bx = 0.48 * 64f64.to_radians().cos();
        assert_eq!(first.x, (bx * 1090.0).round() as i16);
        assert_eq!(second.x, (bx * 390.0).round() as i16);
    }

    #[test]
    fn beyond_the_range_an_axis_reads_minus_4096() {
        // A 1.2 G hard iron on Z at gain 1370 (±0.88 Ga) saturates Z only.
        let model = MagModel {
            hard_iron_gauss: [0.0, 0.0, 1.2],
            ..clean_model()
        };
        let clock = VirtualClock::new(0);
        let dev = SimHmc5883l::new(clock.clone(), level_world(0.0, model), 1);
        let mut d = Hmc5883l::new(dev);
        d.init(Config {
            gain: Gain::Ga0_88,
            ..Config::default()
        })
        .unwrap();
        clock.advance(d.settle_ns());
        let c = d.read_counts().unwrap();
        assert_eq!(c.z, -4096);
        assert!(c.x > 0 && c.x != -4096);
        assert!(c.overflow());
    }

    #[test]
    fn self_test_reads_the_datasheet_counts() {
        let clock = VirtualClock::new(0);
        let model = MagModel::default();
        let dev = SimHmc5883l::new(clock.clone(), level_world(10.0, model), 3);
        let mut d = Hmc5883l::new(dev);
        d.init(Config::default()).unwrap();
        let r = d.self_test(&mut VirtualDelay(clock.clone())).unwrap();
        assert!(r.passed(), "{r:?}");
        // ≈ +452 on X/Y, +421 on Z at gain 5, and the negatives.
        for (v, e) in r.positive.as_array().iter().zip([452, 452, 421]) {
            assert!((v - e).abs() <= 3, "{v} vs {e}");
        }
        for (v, e) in r.negative.as_array().iter().zip([-452, -452, -421]) {
            assert!((v - e).abs() <= 3, "{v} vs {e}");
        }
        // The configuration is back: normal data at 1090 LSB/Ga.
        assert!(d.config_intact().unwrap());
        clock.advance(d.settle_ns());
        let c = d.read_counts().unwrap();
        assert!(c.as_array().iter().all(|v| v.abs() < 1300), "{c:?}");

        // A dead strap fails the test at every gain.
        let dead = MagModel {
            bias_field_scale: 0.0,
            ..MagModel::default()
        };
        let clock = VirtualClock::new(0);
        let dev = SimHmc5883l::new(clock.clone(), level_world(10.0, dead), 3);
        let mut d = Hmc5883l::new(dev);
        d.init(Config::default()).unwrap();
        let r = d.self_test(&mut VirtualDelay(clock.clone())).unwrap();
        assert!(!r.passed());
        assert_eq!(r.attempts, 3, "gains 5, 6, 7 tried");
        assert_eq!(r.gain, Gain::Ga8_1);
    }

    #[test]
    fn partial_reads_lock_the_data_until_all_six_are_read() {
        let clock = VirtualClock::new(0);
        let dev = SimHmc5883l::new(clock.clone(), level_world(0.0, clean_model()), 1);
        let mut d = Hmc5883l::new(dev);
        d.init(Config::default()).unwrap();
        clock.advance(d.settle_ns());
        let dev = d.bus_mut();
        let mut two = [0u8; 2];
        dev.write_read(ADDRESS, &[0x03], &mut two).unwrap();
        let mut st = [0u8; 1];
        dev.write_read(ADDRESS, &[0x09], &mut st).unwrap();
        assert_eq!(st[0] & status::LOCK, status::LOCK);
        let before = dev.stats().dropped_locked;
        clock.advance(DataRate::Hz75.period_ns() * 2);
        dev.write_read(ADDRESS, &[0x09], &mut st).unwrap();
        assert!(dev.stats().dropped_locked > before, "new data held back");
        let mut six = [0u8; 6];
        dev.write_read(ADDRESS, &[0x03], &mut six).unwrap();
        dev.write_read(ADDRESS, &[0x09], &mut st).unwrap();
        assert_eq!(st[0] & status::LOCK, 0);
        // Pointer wraps 0x08 → 0x03: a 12-byte read returns the same 6 bytes twice.
        let mut twelve = [0u8; 12];
        dev.write_read(ADDRESS, &[0x03], &mut twelve).unwrap();
        assert_eq!(twelve[..6], twelve[6..]);
        assert!(decode_counts(&six).is_ok());
    }

    #[test]
    fn the_qmc5883l_variant_is_recognised_by_the_driver() {
        let clock = VirtualClock::new(0);
        let dev = SimHmc5883l::qmc5883l(clock, level_world(0.0, clean_model()), 1);
        let mut d = Hmc5883l::new(dev);
        assert_eq!(d.init(Config::default()), Err(Error::Qmc5883l));
    }

    #[test]
    fn scripted_nacks_are_retried_by_the_driver() {
        let clock = VirtualClock::new(0);
        let dev = SimHmc5883l::new(clock.clone(), level_world(0.0, clean_model()), 1);
        let mut d = Hmc5883l::new(dev);
        d.init(Config::default()).unwrap();
        d.bus_mut().fail_next(2);
        clock.advance(d.settle_ns());
        d.read_counts().unwrap();
        assert_eq!(d.stats().retries, 2);
        assert_eq!(d.bus_mut().stats().nacks, 2);
    }

    #[test]
    fn same_seed_same_bytes_other_seed_other_noise() {
        let run = |seed: u64| {
            let clock = VirtualClock::new(0);
            let world = level_world(30.0, MagModel::default());
            let mut d = Hmc5883l::new(SimHmc5883l::new(clock.clone(), world, seed));
            d.init(Config::default()).unwrap();
            clock.advance(d.settle_ns());
            (0..50)
                .map(|_| {
                    clock.advance(DataRate::Hz75.period_ns());
                    d.read_data_registers().unwrap()
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn output_rate_and_averaging_are_honoured() {
        // Turning at 90°/s: every new measurement changes the bytes. Poll every 1 ms for 1.01 s.
        for (rate, expect) in [(DataRate::Hz15, 15), (DataRate::Hz75, 75)] {
            let sc = Scenario {
                mag: clean_model(),
                ..Scenario::default()
            };
            let world = MagWorld::new(
                SimContext::new(sc, Some(1), 0),
                SimMotion::LevelTurn {
                    start_ns: 0,
                    start_heading_deg: 0.0,
                    rate_dps: 90.0,
                    pitch_deg: 0.0,
                    roll_deg: 0.0,
                },
                AxisRemap::IDENTITY,
            );
            let clock = VirtualClock::new(0);
            let mut d = Hmc5883l::new(SimHmc5883l::new(clock.clone(), world, 1));
            d.init(Config {
                rate,
                ..Config::default()
            })
            .unwrap();
            clock.advance(d.settle_ns());
            let mut last = d.read_data_registers().unwrap();
            let mut changes = 0;
            for _ in 0..1010 {
                clock.advance(1_000_000);
                let b = d.read_data_registers().unwrap();
                changes += (b != last) as u32;
                last = b;
            }
            assert_eq!(changes, expect, "{rate:?}");
        }
        // Noise: σ/√n. At rest, 400 readings at 1 and at 8 samples averaged.
        let sd = |avg: crate::registers::SamplesAveraged| {
            let model = MagModel {
                noise_gauss: 0.01,
                ..clean_model()
            };
            let clock = VirtualClock::new(0);
            let mut d = Hmc5883l::new(SimHmc5883l::new(clock.clone(), level_world(0.0, model), 9));
            d.init(Config {
                averaging: avg,
                gain: Gain::Ga0_88,
                ..Config::default()
            })
            .unwrap();
            clock.advance(d.settle_ns());
            let xs: Vec<f64> = (0..400)
                .map(|_| {
                    clock.advance(DataRate::Hz75.period_ns());
                    d.read_counts().unwrap().y as f64
                })
                .collect();
            let m = xs.iter().sum::<f64>() / xs.len() as f64;
            (xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / xs.len() as f64).sqrt()
        };
        let one = sd(crate::registers::SamplesAveraged::One);
        let eight = sd(crate::registers::SamplesAveraged::Eight);
        // 0.01 G · 1370 = 13.7 counts; /√8 = 4.8.
        assert!((one - 13.7).abs() < 1.5, "{one}");
        assert!((eight - 4.84).abs() < 0.6, "{eight}");
    }

    #[test]
    fn tilt_errors_have_the_documented_size_and_sign() {
        // Through the chip and the driver: nose-up pitch at east → +atan(tan I sin θ);
        // right-wing-down roll at north → −atan(tan I sin φ). I = 64°, θ = φ = 2° → 4.09°.
        for (heading, pitch, roll, expect) in [(90.0, 2.0, 0.0, 4.09), (0.0, 0.0, 2.0, -4.09)] {
            let mut model = clean_model();
            model.gain_lsb_per_gauss = 1370;
            let sc = Scenario {
                mag: model,
                ..Scenario::default()
            };
            let world = MagWorld::new(
                SimContext::new(sc, Some(1), 0),
                SimMotion::LevelTurn {
                    start_ns: 0,
                    start_heading_deg: heading,
                    rate_dps: 0.0,
                    pitch_deg: pitch,
                    roll_deg: roll,
                },
                AxisRemap::IDENTITY,
            );
            let clock = VirtualClock::new(0);
            let mut d = Hmc5883l::new(SimHmc5883l::new(clock.clone(), world, 1));
            d.init(Config {
                gain: Gain::Ga0_88,
                ..Config::default()
            })
            .unwrap();
            clock.advance(d.settle_ns());
            let r = MagDecoder::new(1370, AxisRemap::IDENTITY).reading(d.read_counts().unwrap());
            let err = (r.heading_mag_rad.to_degrees() - heading + 540.0).rem_euclid(360.0) - 180.0;
            assert!(
                (err - expect).abs() < 0.2,
                "{heading} {pitch} {roll}: {err}"
            );
        }
    }

    #[test]
    fn disturbances_add_near_the_object_only() {
        let mut sc = Scenario::builtin("stress").unwrap();
        sc.mag.noise_gauss = 0.0;
        let d = sc.mag.disturbances[0];
        let ctx = SimContext::new(sc, Some(1), 0);
        let w = MagWorld::new(ctx, SimMotion::Scenario, AxisRemap::IDENTITY);
        let far = w.field_ned(Some([d.center_m[0] + 100.0, d.center_m[1]]));
        let at = w.field_ned(Some(d.center_m));
        assert_eq!(far, w.earth_ned);
        assert!((at[0] - far[0] - d.field_gauss[1]).abs() < 1e-12);
        assert!((at[2] - far[2] + d.field_gauss[2]).abs() < 1e-12);
    }
}
