//! # agriloc-hmc5883l — HMC5883L magnetometer on I2C, and its calibration
//!
//! Side by side, one concern per file:
//! * `registers`: register map, bit fields, typed configuration (averaging, rate, gain, bias,
//!   mode) — `no_std`-clean;
//! * `driver`: `Hmc5883l<I2C: embedded_hal::i2c::I2c>`: identity check ("H43", QMC5883L
//!   recognised), configuration, continuous mode, one-transaction 6-byte reads, bounded NACK
//!   retries, the bias self-test — `no_std`-clean;
//! * [`decode`]: bytes → counts → gauss → body frame → calibrated field → heading, pure and
//!   `no_std`-clean; every backend runs it;
//! * `sim`: the simulated chip, an `I2c` implementation producing the bytes the real chip
//!   would, from the scenario's ground truth and its hard/soft-iron distortion;
//! * `hw`: the production bus (`/dev/i2c-N` via linux-embedded-hal);
//! * [`capture`]: `agriloc-capture v1` files and simulated captures through the real driver;
//! * [`calibration`]: ellipsoid fit (Li & Griffiths, symmetric root), fit quality, calibration
//!   file, level-turn heading check;
//! * `source`: the `SensorSource`s (I2C bus or simulated chip, replay);
//! * [`cli`]: `agriloc mag calibrate | check | self-test | simulate-capture`.
//!
//! ## Conventions
//! Sensor axes are the chip's X, Y, Z (wire order X, Z, Y). The body frame is FRD: x forward,
//! y right, z down; `axis_remap` maps the chip onto it (`["x","-y","-z"]` for a board mounted
//! component side up with the chip's X forward: the chip's Y points left and Z up then). Heading is clockwise from magnetic
//! north, `atan2(−w_y, w_x)` for a level sensor, in [0, 2π); true heading = magnetic heading +
//! declination (east positive). The fusion's ENU yaw is π/2 − true heading.
//!
//! ## Tilt (no accelerometer yet)
//! The level formula takes the sensor's z as vertical. A pitch θ mixes the large vertical
//! component F·sin I into the horizontal plane: the heading error is atan(tan I · sin θ · sin ψ)
//! ≈ θ·tan I·sin ψ (nose-up θ, FRD; a roll φ gives ≈ −φ·tan I·cos ψ). At I = 64° (tan I =
//! 2.05) every degree of tilt costs up to 2° of heading: 1° → 2.05°, 2° → 4.1°, 5° → 10.1°,
//! 10° → 19.6° at worst (east/west for pitch), 0.64× that averaged over a turn.
//! `decode::heading_tilt_compensated_rad` (unit-tested, not yet used) removes it once roll and pitch are known.
//!
//! ## Calibration on the simulator
//! [`calibrate_sim`] is what the launcher calls at demo start: it captures free rotations from
//! the same simulated chip the sim producer runs, fits, and writes the calibration file that
//! the producer then loads with `calibration=FILE`.

#![deny(unreachable_pub)]

pub(crate) mod annotate;
pub mod calibration;
pub mod capture;
pub mod cli;
pub mod decode;
pub(crate) mod driver;
pub(crate) mod hw;
pub(crate) mod registers;
pub(crate) mod sim;
pub(crate) mod source;

use std::path::{Path, PathBuf};

use agriloc_producer_runtime::capture::{CaptureError, CaptureWriter, KEY_T0};
use agriloc_producer_runtime::replay_clock::live_t0_ns;
use agriloc_producer_runtime::{ProducerArgs, ReplayClock, SensorSource, SimContext, VirtualClock};
use agriloc_scenario::MagModel;
use serde::{Deserialize, Serialize};
use shm_types::clock::{Clock, MonotonicClock, monotonic_ns};
use shm_types::{Backend, MagSample, Role};

use crate::calibration::{
    CalibrationFile, CheckPoint, CheckReport, FitOptions, check_level_turn, fit,
};
use crate::capture::{SimCaptureKind, read_mag_capture, scenario_config, simulate_capture};
use crate::decode::{AxisRemap, CalibrationParams, MagDecoder, counts_to_gauss, decode_counts};
use crate::driver::Hmc5883l;
use crate::registers::{Config, DataRate, Gain, SamplesAveraged};
use crate::sim::{MagWorld, SimHmc5883l, SimMotion};
use crate::source::{I2cMagSource, ReplayMagSource, VirtualSimSource};

/// The `[sensors.<key>]` table and the role name of this producer.
pub(crate) const SETTINGS_KEY: &str = "mag";

/// Where the bytes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    Hw,
    #[default]
    Sim,
    Replay,
}

/// An I2C bus: a number (`1` → `/dev/i2c-1`) or a device path.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(untagged)]
pub enum BusSpec {
    Number(u32),
    Path(String),
}

impl Default for BusSpec {
    fn default() -> Self {
        Self::Path("/dev/i2c-1".into())
    }
}

impl BusSpec {
    pub(crate) fn path(&self) -> PathBuf {
        match self {
            Self::Number(n) => hw::bus_path(&n.to_string()),
            Self::Path(p) => hw::bus_path(p),
        }
    }
}

/// The magnetometer producer's settings (`agriloc producer mag key=value ...` or a pipeline
/// file's `[sensors.mag]`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct MagSettings {
    /// `hw` (the I2C bus), `sim` (the simulated chip; default), `replay` (a capture file).
    pub backend: BackendKind,
    /// hw: the I2C bus, `1` or `"/dev/i2c-1"`.
    pub bus: BusSpec,
    /// 7-bit address (the HMC5883L is always 0x1E).
    pub address: u8,
    /// Continuous-mode output rate: 0.75, 1.5, 3, 7.5, 15, 30 or 75 Hz
    /// (default: the scenario's for sim, 75 for hw).
    pub rate_hz: Option<f64>,
    /// 1370, 1090, 820, 660, 440, 390, 330 or 230 (default: the scenario's for sim, 1090).
    pub gain_lsb_per_gauss: Option<u32>,
    /// Samples averaged per output: 1, 2, 4, 8.
    pub averaging: u8,
    /// Mounting: body forward, right, down as signed sensor axes, e.g. `["x", "-y", "-z"]`.
    pub axis_remap: [String; 3],
    /// East-positive declination, degrees (default: the scenario's for sim, else 0). Written
    /// to captures and status; `MagSample` carries the magnetic heading.
    pub declination_deg: Option<f64>,
    /// Calibration file (`agriloc mag calibrate ... --out FILE`). Without one, samples are
    /// published without `FLAG_CALIBRATED`.
    pub calibration: Option<PathBuf>,
    /// hw / sim: write every 6-byte read to this `agriloc-capture v1` file.
    pub capture: Option<PathBuf>,
    /// replay: the capture file to play.
    pub file: Option<PathBuf>,
    /// replay: shift the recorded times onto the live clock, keeping their spacing (default);
    /// `false` keeps the recorded times (offline analysis, comparing against a recorded run).
    pub restamp: bool,
    /// Retries after a NACK, per transaction.
    pub retries: u8,
    /// Uncalibrated output is divided by this (default: the scenario's field for sim, 0.48).
    pub nominal_field_gauss: Option<f64>,
    /// Re-read CRA/CRB (and restore them after a brown-out) every this many seconds; 0 = never.
    pub config_check_s: f64,
}

impl Default for MagSettings {
    fn default() -> Self {
        Self {
            backend: BackendKind::Sim,
            bus: BusSpec::default(),
            address: registers::ADDRESS,
            rate_hz: None,
            gain_lsb_per_gauss: None,
            averaging: 8,
            axis_remap: ["x".into(), "y".into(), "z".into()],
            declination_deg: None,
            calibration: None,
            capture: None,
            file: None,
            restamp: true,
            retries: driver::DEFAULT_MAX_RETRIES,
            nominal_field_gauss: None,
            config_check_s: 1.0,
        }
    }
}

/// Settings checked and turned into typed values.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedSettings {
    pub config: Config,
    pub remap: AxisRemap,
    pub calibration: Option<CalibrationParams>,
    pub declination_deg: f64,
    pub nominal_field_gauss: f64,
}

impl ResolvedSettings {
    pub(crate) fn decoder(&self, gain_lsb_per_gauss: u32) -> MagDecoder {
        let mut d =
            MagDecoder::new(gain_lsb_per_gauss, self.remap).with_calibration(self.calibration);
        d.nominal_field_gauss = self.nominal_field_gauss;
        d
    }
}

impl MagSettings {
    /// Validates the settings; `model` gives the sim defaults. Errors name the key.
    pub fn resolve(&self, model: Option<&MagModel>) -> Result<ResolvedSettings, String> {
        if self.address > 0x7F {
            return Err(format!(
                "address = {:#04x}: a 7-bit I2C address is at most 0x7f (the HMC5883L is 0x1e)",
                self.address
            ));
        }
        let rate_hz = self.rate_hz.or(model.map(|m| m.rate_hz)).unwrap_or(75.0);
        let rate = DataRate::from_hz(rate_hz).ok_or_else(|| {
            format!(
                "rate_hz = {rate_hz}: the HMC5883L's continuous rates are 0.75, 1.5, 3, 7.5, 15, 30, 75 Hz"
            )
        })?;
        let gain_v = self
            .gain_lsb_per_gauss
            .or(model.map(|m| m.gain_lsb_per_gauss))
            .unwrap_or(1090);
        let gain = Gain::from_lsb_per_gauss(gain_v).ok_or_else(|| {
            format!(
                "gain_lsb_per_gauss = {gain_v}: must be one of 1370, 1090, 820, 660, 440, 390, 330, 230"
            )
        })?;
        let averaging = SamplesAveraged::from_count(self.averaging)
            .ok_or_else(|| format!("averaging = {}: must be 1, 2, 4 or 8", self.averaging))?;
        let remap = AxisRemap::parse([
            self.axis_remap[0].as_str(),
            self.axis_remap[1].as_str(),
            self.axis_remap[2].as_str(),
        ])
        .map_err(|e| format!("axis_remap = {:?}: {e}", self.axis_remap))?;
        let declination_deg = self
            .declination_deg
            .or(model.map(|m| m.declination_deg))
            .unwrap_or(0.0);
        if !(declination_deg.is_finite() && declination_deg.abs() <= 180.0) {
            return Err(format!(
                "declination_deg = {declination_deg}: must be within ±180"
            ));
        }
        let nominal_field_gauss = self
            .nominal_field_gauss
            .or(model.map(|m| m.field_gauss))
            .unwrap_or(0.48);
        if !(nominal_field_gauss.is_finite() && nominal_field_gauss > 0.0) {
            return Err(format!(
                "nominal_field_gauss = {nominal_field_gauss}: must be > 0"
            ));
        }
        if !(self.config_check_s.is_finite() && self.config_check_s >= 0.0) {
            return Err(format!(
                "config_check_s = {}: must be >= 0",
                self.config_check_s
            ));
        }
        let calibration = match &self.calibration {
            Some(p) => Some(CalibrationFile::load(p)?.params()),
            None => None,
        };
        Ok(ResolvedSettings {
            config: Config {
                averaging,
                rate,
                gain,
            },
            remap,
            calibration,
            declination_deg,
            nominal_field_gauss,
        })
    }

    fn config_check_reads(&self, rate: DataRate) -> u32 {
        (self.config_check_s * rate.hz())
            .round()
            .clamp(0.0, u32::MAX as f64) as u32
    }
}

/// The first point of the grid `t0 + k·period` at or after `ready_ns`.
fn grid_after(t0_ns: u64, period_ns: u64, ready_ns: u64) -> u64 {
    if ready_ns <= t0_ns {
        return t0_ns;
    }
    let k = (ready_ns - t0_ns).div_ceil(period_ns.max(1));
    t0_ns + k * period_ns
}

fn open_capture(
    path: &Path,
    config: &Config,
    address: u8,
    backend: &str,
    declination_deg: f64,
    remap: &AxisRemap,
    t0_ns: u64,
) -> Result<CaptureWriter, String> {
    let h = capture::header(config, address, backend)
        .with(KEY_T0, t0_ns)
        .with("declination_deg", declination_deg)
        .with("axis_remap", capture::remap_list(remap));
    CaptureWriter::create(path, &h).map_err(|e| format!("capture: {e}"))
}

fn publish<S: SensorSource<Sample = MagSample>>(
    args: &ProducerArgs,
    backend: Backend,
    source: &mut S,
) -> Result<(), String> {
    agriloc_producer_runtime::producer::publish(
        args,
        Role::Mag,
        &shm_types::service::MAG,
        backend,
        source,
    )
}

/// The `agriloc producer mag` role.
pub fn run(args: &ProducerArgs) -> Result<(), String> {
    let settings: MagSettings = args.settings(SETTINGS_KEY).map_err(|e| e.to_string())?;
    match settings.backend {
        BackendKind::Hw => run_hw(args, &settings),
        BackendKind::Sim => run_sim(args, &settings),
        BackendKind::Replay => run_replay(args, &settings),
    }
}

fn run_hw(args: &ProducerArgs, settings: &MagSettings) -> Result<(), String> {
    let r = settings.resolve(None)?;
    let bus = hw::open_bus(&settings.bus.path().to_string_lossy())?;
    let mut driver = Hmc5883l::with_address(bus, settings.address);
    driver.set_max_retries(settings.retries);
    driver.init(r.config).map_err(|e| e.to_string())?;
    let first = monotonic_ns() + driver.settle_ns();
    let mut src = I2cMagSource::new(driver, r.decoder(r.config.gain.lsb_per_gauss()), first)
        .with_config_check_every(settings.config_check_reads(r.config.rate));
    if let Some(p) = &settings.capture {
        src = src.with_capture(open_capture(
            p,
            &r.config,
            settings.address,
            "hw",
            r.declination_deg,
            &r.remap,
            args.t0_ns.unwrap_or_else(monotonic_ns),
        )?);
    }
    publish(args, Backend::Hw, &mut src)
}

fn run_sim(args: &ProducerArgs, settings: &MagSettings) -> Result<(), String> {
    let ctx = args.sim_context().map_err(|e| e.to_string())?;
    if !ctx.scenario.mag.enabled {
        return Err(format!(
            "scenario {} disables the magnetometer (mag.enabled = false)",
            ctx.scenario.name
        ));
    }
    let r = settings.resolve(Some(&ctx.scenario.mag))?;
    let world = MagWorld::new(ctx.clone(), SimMotion::Scenario, r.remap);
    let mut src = sim_chip_source(
        &ctx,
        settings,
        &r,
        MonotonicClock,
        world.clone(),
        monotonic_ns,
    )?;
    if let Some(p) = &settings.capture {
        src = src
            .with_capture(open_capture(
                p,
                &r.config,
                settings.address,
                "sim",
                r.declination_deg,
                &r.remap,
                ctx.t0_ns,
            )?)
            .with_reference(world);
    }
    publish(args, Backend::Sim, &mut src)
}

fn run_replay(args: &ProducerArgs, settings: &MagSettings) -> Result<(), String> {
    let mut src = replay_source(settings, args.t0_ns)?;
    publish(args, Backend::Replay, &mut src)
}

/// The replay backend's source (the gain comes from the capture), on the shared replay clock:
/// with `restamp` (default) the recording's t0 plays at `pipeline_t0_ns` (standalone: shortly
/// after the parse), keeping the recorded spacing; without, every read plays at its recorded
/// time.
pub(crate) fn replay_source(
    settings: &MagSettings,
    pipeline_t0_ns: Option<u64>,
) -> Result<ReplayMagSource, String> {
    let file = settings
        .file
        .as_ref()
        .ok_or("backend=replay needs file=CAPTURE (an agriloc-capture v1 hmc5883l file)")?;
    let r = settings.resolve(None)?;
    let cap = read_mag_capture(file)?;
    if cap.records.is_empty() {
        return Err(CaptureError::Empty {
            file: file.display().to_string(),
        }
        .into());
    }
    let decoder = r.decoder(cap.gain_lsb_per_gauss);
    let (t0_rec, in_header) = cap.header.recorded_t0(Some(cap.records[0].t_ns))?;
    let clock = ReplayClock::new(
        t0_rec,
        in_header,
        live_t0_ns(pipeline_t0_ns),
        settings.restamp,
    );
    Ok(ReplayMagSource::new(
        cap,
        decoder,
        clock,
        &file.display().to_string(),
    ))
}

/// The sim backend for offline use (accuracy benchmark): the simulated chip on a virtual clock
/// that follows the poll times, through the real driver and decoder. Deterministic in
/// (scenario, seed, t0, settings, poll times). Poll it at `next_due_ns()`.
pub fn sim_source(
    ctx: &SimContext,
    settings: &MagSettings,
) -> Result<impl SensorSource<Sample = MagSample> + use<>, String> {
    let r = settings.resolve(Some(&ctx.scenario.mag))?;
    // Power the chip up a second before scenario time 0, so it is settled by then.
    let boot = ctx.t0_ns.saturating_sub(1_000_000_000);
    let clock = VirtualClock::new(boot);
    let world = MagWorld::new(ctx.clone(), SimMotion::Scenario, r.remap);
    let src = sim_chip_source(ctx, settings, &r, clock.clone(), world, || boot)?;
    Ok(VirtualSimSource::new(clock, src))
}

/// The simulated chip on `clock`, initialised through the real driver, read from the first
/// output-grid time after it has settled (from `now()`, taken once it is initialised).
fn sim_chip_source<C: Clock>(
    ctx: &SimContext,
    settings: &MagSettings,
    r: &ResolvedSettings,
    clock: C,
    world: MagWorld,
    now: impl FnOnce() -> u64,
) -> Result<I2cMagSource<SimHmc5883l<C>>, String> {
    let dev = SimHmc5883l::new(clock, world, ctx.seed);
    let mut driver = Hmc5883l::with_address(dev, settings.address);
    driver.set_max_retries(settings.retries);
    driver.init(r.config).map_err(|e| e.to_string())?;
    let first = grid_after(
        ctx.t0_ns,
        r.config.rate.period_ns(),
        now() + driver.settle_ns(),
    );
    Ok(
        I2cMagSource::new(driver, r.decoder(r.config.gain.lsb_per_gauss()), first)
            .with_config_check_every(settings.config_check_reads(r.config.rate)),
    )
}

/// A capture's reads decoded to raw fields (gauss, sensor axes).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DecodedCapture {
    pub fields_gauss: Vec<[f64; 3]>,
    /// The reference heading of each field's line, if it had one.
    pub references_deg: Vec<Option<f64>>,
    /// Reads skipped: an axis at −4096, or bytes no HMC5883L produces (and non-6-byte lines).
    pub overflow: usize,
    pub corrupt: usize,
}

impl DecodedCapture {
    /// The fields that carry a reference heading, for the level-turn check.
    pub(crate) fn check_points(&self) -> Vec<CheckPoint> {
        self.fields_gauss
            .iter()
            .zip(&self.references_deg)
            .filter_map(|(m, r)| {
                r.map(|reference_deg| CheckPoint {
                    field_sensor_gauss: *m,
                    reference_deg,
                })
            })
            .collect()
    }
}

/// Decodes a capture through the same decoder as the producer, skipping overflow and corrupt
/// reads (counted).
pub fn decode_capture(cap: &capture::MagCapture) -> DecodedCapture {
    let mut d = DecodedCapture {
        corrupt: cap.bad_records,
        ..DecodedCapture::default()
    };
    for r in &cap.records {
        match decode_counts(&r.bytes) {
            Ok(c) if c.overflow() => d.overflow += 1,
            Ok(c) => {
                d.fields_gauss
                    .push(counts_to_gauss(c, cap.gain_lsb_per_gauss));
                d.references_deg.push(r.reference_deg);
            }
            Err(_) => d.corrupt += 1,
        }
    }
    d
}

/// What [`calibrate_sim`] produced.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationReport {
    pub file: PathBuf,
    pub calibration: CalibrationFile,
    /// A simulated level 360° turn evaluated with the new calibration.
    pub check: CheckReport,
}

/// Seconds of free rotation in the simulated calibration capture.
pub(crate) const SIM_CALIBRATION_S: f64 = 60.0;

/// For the launcher, at demo start: captures 60 s of free 3-D rotations from the simulated
/// chip of `ctx` (same scenario, seed and distortion as the sim producer, through the real
/// driver), fits the calibration, writes it to `out`, and checks it on a simulated level turn.
/// Then start the sim producer with `calibration=<out>`. Deterministic in (scenario, seed).
pub fn calibrate_sim(ctx: &SimContext, out: &Path) -> Result<CalibrationReport, String> {
    let config = scenario_config(ctx)?;
    let rot = simulate_capture(
        ctx,
        SimCaptureKind::Rotations {
            duration_s: SIM_CALIBRATION_S,
        },
        config,
        AxisRemap::IDENTITY,
    )?;
    let cal = fit(&decode_capture(&rot).fields_gauss, &FitOptions::default())
        .map_err(|e| e.to_string())?;
    let source = format!(
        "simulated HMC5883L, free rotations {SIM_CALIBRATION_S} s at {} Hz, scenario {}, seed {}",
        config.rate.hz(),
        ctx.scenario.name,
        ctx.seed
    );
    let file = cal.to_file(&source, config.gain.lsb_per_gauss());
    file.write(out)?;
    let turn = simulate_capture(
        ctx,
        SimCaptureKind::LevelTurn {
            turns: 1.0,
            rate_dps: 10.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
        },
        config,
        AxisRemap::IDENTITY,
    )?;
    let points = decode_capture(&turn).check_points();
    let check = check_level_turn(
        &points,
        &file.params(),
        &AxisRemap::IDENTITY,
        ctx.scenario.mag.declination_deg,
    )?;
    Ok(CalibrationReport {
        file: out.to_path_buf(),
        calibration: file,
        check,
    })
}

#[cfg(test)]
mod tests;
