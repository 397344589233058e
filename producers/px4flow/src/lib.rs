//! # agriloc-px4flow — PX4Flow optical-flow camera on I2C
//!
//! Side by side, as for every sensor:
//! * `registers` — addresses and frame sizes of the firmware's I2C slave;
//! * [`frame`] — byte-exact decoders (and encoders) of `i2c_frame` and `i2c_integral_frame`,
//!   with plausibility checks; pure, `core` only;
//! * [`driver`] — `Px4Flow<I2C: embedded_hal::i2c::I2c>`: index write + one 28-byte read,
//!   bounded retries, counted bus errors;
//! * [`velocity`] — integral frame → body-frame (FLU) flow, gyro, metric velocity, yaw rate,
//!   flags (stale, quality 0, sonar invalid, integration window);
//! * [`sim`] — a simulated PX4Flow that implements `I2c` and models the firmware;
//! * `hw` — the production bus (`/dev/i2c-N` via linux-embedded-hal);
//! * `source` — the producer's `SensorSource` for hw, sim and replay, with capture;
//! * [`run`] — the `agriloc producer flow` role.
//!
//! Settings (`key=value`, or `[sensors.flow]` in a pipeline file), see [`FlowSettings`].

#![deny(unreachable_pub)]

pub mod driver;
pub mod frame;
pub(crate) mod hw;
pub(crate) mod registers;
pub mod sim;
pub(crate) mod source;
pub mod velocity;

use std::path::PathBuf;

use serde::Deserialize;

use agriloc_producer_runtime::capture::{CaptureHeader, CaptureSensor, CaptureWriter, KEY_T0};
use agriloc_producer_runtime::producer::publish;
use agriloc_producer_runtime::{ProducerArgs, SimContext};
use shm_types::clock::{Clock, MonotonicClock, monotonic_ns};
use shm_types::{Backend, Role};

use crate::driver::{Config, Px4Flow};
use crate::frame::FrameCheck;
use crate::hw::I2cdev;
use crate::registers::{ADDRESS_BASE, is_valid_address};
use crate::sim::SimPx4Flow;
use crate::source::{FlowSource, I2cInput, Pacer, ReplayInput};
use crate::velocity::{DecoderConfig, FlowDecoder, Mounting};

/// Which backend feeds the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// The PX4Flow on an I2C bus.
    Hw,
    /// The simulated PX4Flow, driven by the scenario.
    #[default]
    Sim,
    /// A capture file.
    Replay,
}

/// Settings of the flow producer (`agriloc producer flow key=value ...`).
///
/// Settings left out take, for `sim`, the scenario's values; for `replay`, the capture header's;
/// for `hw`, the PX4 defaults.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowSettings {
    #[serde(default)]
    pub backend: BackendKind,
    /// I2C bus: `1`, `i2c-1` or `/dev/i2c-1`.
    #[serde(default = "default_bus", deserialize_with = "bus_name")]
    pub bus: String,
    /// 7-bit address, 0x42..=0x49 (0x42 + the board's address-select offset).
    #[serde(default = "default_address")]
    pub address: u8,
    /// Read rate of the integral frame (Hz); default 25 (sim: `flow.read_rate_hz`).
    pub rate_hz: Option<f64>,
    /// The firmware's flow-frame rate (Hz), for the integration-window check; default 400.
    pub frame_rate_hz: Option<f64>,
    /// Focal length the firmware is configured with (px = mm / 0.024); default 666.7 (16 mm).
    /// Only bounds the plausibility check: the firmware already converted pixels to radians.
    pub focal_length_px: Option<f64>,
    /// Yaw of the board in the body frame (PX4 `SENS_FLOW_ROT`); default 270 (board Y forward).
    pub yaw_mount_deg: Option<f64>,
    /// Sonar range accepted as valid (m); default the firmware's 0.12..3.5.
    pub sonar_min_m: Option<f64>,
    pub sonar_max_m: Option<f64>,
    /// An older sonar reading is flagged invalid (ms); default 500.
    pub sonar_max_age_ms: Option<u32>,
    /// Extra attempts after a failed bus read.
    #[serde(default = "default_retries")]
    pub retries: u8,
    /// Write every frame read to this `agriloc-capture v1` file.
    pub capture: Option<PathBuf>,
    /// Capture to play (`backend=replay`).
    pub file: Option<PathBuf>,
    /// Replay: shift recorded times onto the live clock (keeping their spacing).
    #[serde(default = "default_true")]
    pub restamp: bool,
}

fn default_bus() -> String {
    "/dev/i2c-1".into()
}
fn default_address() -> u8 {
    ADDRESS_BASE
}
fn default_retries() -> u8 {
    2
}
fn default_true() -> bool {
    true
}

fn bus_name<'de, D: serde::Deserializer<'de>>(d: D) -> Result<String, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Bus {
        Number(u32),
        Name(String),
    }
    Ok(match Bus::deserialize(d)? {
        Bus::Number(n) => n.to_string(),
        Bus::Name(s) => s,
    })
}

impl Default for FlowSettings {
    fn default() -> Self {
        Self {
            backend: BackendKind::default(),
            bus: default_bus(),
            address: default_address(),
            rate_hz: None,
            frame_rate_hz: None,
            focal_length_px: None,
            yaw_mount_deg: None,
            sonar_min_m: None,
            sonar_max_m: None,
            sonar_max_age_ms: None,
            retries: default_retries(),
            capture: None,
            file: None,
            restamp: true,
        }
    }
}

/// PX4 / firmware defaults for real hardware. The integral frame is read at 25 Hz, not at
/// 250: the firmware truncates each read's gyro integral to 1e-4 rad and drops the rest, so
/// 250 Hz reads see every yaw rate below 1.4°/s as zero (slow turns, the gyro bias) — the
/// filter then holds a confident wrong heading. At 25 Hz one count is 0.14°/s and the
/// noise spreads the fractions (README, "Heading observability").
pub(crate) const DEFAULT_RATE_HZ: f64 = 25.0;
pub(crate) const DEFAULT_FRAME_RATE_HZ: f64 = 400.0;
pub(crate) const DEFAULT_FOCAL_LENGTH_PX: f64 = 666.7;
pub(crate) const DEFAULT_SONAR_MAX_AGE_MS: u32 = 500;

/// The values that interpret the bytes, after filling in defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resolved {
    pub rate_hz: f64,
    pub frame_rate_hz: f64,
    pub focal_length_px: f64,
    pub yaw_mount_deg: f64,
    pub sonar_min_m: f64,
    pub sonar_max_m: f64,
    pub sonar_max_age_ms: u32,
}

impl FlowSettings {
    /// Explicit settings first, then `fallback`.
    pub fn resolve(&self, fallback: Resolved) -> Result<Resolved, String> {
        let r = Resolved {
            rate_hz: self.rate_hz.unwrap_or(fallback.rate_hz),
            frame_rate_hz: self.frame_rate_hz.unwrap_or(fallback.frame_rate_hz),
            focal_length_px: self.focal_length_px.unwrap_or(fallback.focal_length_px),
            yaw_mount_deg: self.yaw_mount_deg.unwrap_or(fallback.yaw_mount_deg),
            sonar_min_m: self.sonar_min_m.unwrap_or(fallback.sonar_min_m),
            sonar_max_m: self.sonar_max_m.unwrap_or(fallback.sonar_max_m),
            sonar_max_age_ms: self.sonar_max_age_ms.unwrap_or(fallback.sonar_max_age_ms),
        };
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(r.rate_hz) && r.rate_hz <= 1000.0) {
            return Err(format!("rate_hz = {} must be within (0, 1000]", r.rate_hz));
        }
        if !(pos(r.frame_rate_hz) && r.frame_rate_hz <= 1000.0) {
            return Err(format!(
                "frame_rate_hz = {} must be within (0, 1000]",
                r.frame_rate_hz
            ));
        }
        if !pos(r.focal_length_px) {
            return Err(format!(
                "focal_length_px = {} must be > 0",
                r.focal_length_px
            ));
        }
        if !r.yaw_mount_deg.is_finite() {
            return Err("yaw_mount_deg must be finite".into());
        }
        if !(r.sonar_min_m.is_finite()
            && r.sonar_max_m.is_finite()
            && 0.0 <= r.sonar_min_m
            && r.sonar_min_m < r.sonar_max_m)
        {
            return Err(format!(
                "sonar_min_m = {} must be below sonar_max_m = {}",
                r.sonar_min_m, r.sonar_max_m
            ));
        }
        if !is_valid_address(self.address) {
            return Err(format!(
                "address = {:#04x} is not a PX4Flow address (0x42..=0x49)",
                self.address
            ));
        }
        Ok(r)
    }

    /// Defaults for real hardware (PX4's recommended mounting, the firmware's sonar range).
    pub fn hw_defaults() -> Resolved {
        Resolved {
            rate_hz: DEFAULT_RATE_HZ,
            frame_rate_hz: DEFAULT_FRAME_RATE_HZ,
            focal_length_px: DEFAULT_FOCAL_LENGTH_PX,
            yaw_mount_deg: Mounting::PX4_DEFAULT_YAW_DEG,
            sonar_min_m: sim::SONAR_MIN_M,
            sonar_max_m: sim::SONAR_MAX_M,
            sonar_max_age_ms: DEFAULT_SONAR_MAX_AGE_MS,
        }
    }

    fn decoder(r: &Resolved) -> (FlowDecoder, FrameCheck) {
        let decoder = FlowDecoder::new(DecoderConfig {
            mounting: Mounting::new(r.yaw_mount_deg),
            read_period_us: 1e6 / r.rate_hz,
            frame_period_us: 1e6 / r.frame_rate_hz,
            sonar_min_m: r.sonar_min_m,
            sonar_max_m: r.sonar_max_m,
            sonar_max_age_us: r.sonar_max_age_ms.saturating_mul(1000),
        });
        (decoder, FrameCheck::new(r.focal_length_px))
    }

    fn capture_header(&self, r: &Resolved, backend: BackendKind, t0_ns: u64) -> CaptureHeader {
        CaptureHeader::new(CaptureSensor::Px4flow)
            .with(KEY_T0, t0_ns)
            .with("backend", format!("{backend:?}").to_lowercase())
            .with("address", format!("{:#04x}", self.address))
            .with("register", "0x16")
            .with("rate_hz", r.rate_hz)
            .with("frame_rate_hz", r.frame_rate_hz)
            .with("focal_length_px", r.focal_length_px)
            .with("yaw_mount_deg", r.yaw_mount_deg)
            .with("sonar_min_m", r.sonar_min_m)
            .with("sonar_max_m", r.sonar_max_m)
            .with("sonar_max_age_ms", r.sonar_max_age_ms)
    }

    fn attach_capture<In: source::FrameInput>(
        &self,
        src: FlowSource<In>,
        r: &Resolved,
        backend: BackendKind,
        t0_ns: u64,
    ) -> Result<FlowSource<In>, String> {
        match &self.capture {
            None => Ok(src),
            Some(path) => {
                let w = CaptureWriter::create(path, &self.capture_header(r, backend, t0_ns))
                    .map_err(|e| format!("capture: {e}"))?;
                Ok(src.with_capture(w))
            }
        }
    }
}

/// The flow source over any I2C bus (real or simulated).
pub(crate) type BusFlowSource<I2C> = FlowSource<I2cInput<I2C>>;

/// The simulated PX4Flow read through the real driver, for the producer and offline tools
/// (the accuracy benchmark passes a `VirtualClock` and polls at the times it wants).
pub fn sim_source<C: Clock>(
    ctx: &SimContext,
    clock: C,
    settings: &FlowSettings,
) -> Result<BusFlowSource<SimPx4Flow<C>>, String> {
    let m = &ctx.scenario.flow;
    let r = settings.resolve(Resolved {
        rate_hz: m.read_rate_hz,
        frame_rate_hz: m.frame_rate_hz,
        focal_length_px: m.focal_length_px,
        yaw_mount_deg: m.yaw_mount_deg,
        ..FlowSettings::hw_defaults()
    })?;
    let device = SimPx4Flow::new(ctx, clock, settings.address)?;
    let driver = Px4Flow::new(
        device,
        Config {
            address: settings.address,
            max_retries: settings.retries,
        },
    )
    .map_err(|e| e.to_string())?;
    let period_ns = (1e9 / r.rate_hz).round() as u64;
    let describe = format!("px4flow sim {:#04x}", settings.address);
    let input = I2cInput::new(
        driver,
        Pacer::new(period_ns, Some(ctx.t0_ns)),
        describe.clone(),
    );
    let (decoder, check) = FlowSettings::decoder(&r);
    let src = FlowSource::new(input, decoder, check, Backend::Sim, describe);
    settings.attach_capture(src, &r, BackendKind::Sim, ctx.t0_ns)
}

/// The PX4Flow on a real bus. Probes it with one read (which also discards the window
/// accumulated since power-on); fails with a one-line error if the bus or device is absent.
/// `t0_ns` is the pipeline's scenario time 0, recorded in a capture's header.
pub(crate) fn hw_source(
    settings: &FlowSettings,
    t0_ns: u64,
) -> Result<BusFlowSource<I2cdev>, String> {
    let r = settings.resolve(FlowSettings::hw_defaults())?;
    let path = hw::bus_path(&settings.bus).display().to_string();
    let bus = hw::open_bus(&settings.bus)?;
    let mut driver = Px4Flow::new(
        bus,
        Config {
            address: settings.address,
            max_retries: settings.retries,
        },
    )
    .map_err(|e| e.to_string())?;
    if let Err(e) = driver.read_integral_raw() {
        return Err(driver::probe_error_message(&e, settings.address, &path));
    }
    let period_ns = (1e9 / r.rate_hz).round() as u64;
    let describe = format!("px4flow hw {:#04x} {path}", settings.address);
    let input = I2cInput::new(driver, Pacer::new(period_ns, None), describe.clone());
    let (decoder, check) = FlowSettings::decoder(&r);
    let src = FlowSource::new(input, decoder, check, Backend::Hw, describe);
    settings.attach_capture(src, &r, BackendKind::Hw, t0_ns)
}

/// A capture played through the same checks and decoder, on the shared replay clock (the
/// recording's t0 at `pipeline_t0_ns`). Header values interpret the bytes unless the settings
/// give them explicitly.
pub(crate) fn replay_source(
    settings: &FlowSettings,
    pipeline_t0_ns: Option<u64>,
) -> Result<FlowSource<ReplayInput>, String> {
    let path = settings
        .file
        .as_ref()
        .ok_or("backend=replay needs file=<capture>")?;
    let (input, header) = ReplayInput::load(path, settings.restamp, pipeline_t0_ns)?;
    let live_t0 = input.clock().t0_live_ns();
    let hw = FlowSettings::hw_defaults();
    let get = |k: &str, d: f64| header.get::<f64>(k).map(|v| v.unwrap_or(d));
    let r = settings.resolve(Resolved {
        rate_hz: get("rate_hz", hw.rate_hz)?,
        frame_rate_hz: get("frame_rate_hz", hw.frame_rate_hz)?,
        focal_length_px: get("focal_length_px", hw.focal_length_px)?,
        yaw_mount_deg: get("yaw_mount_deg", hw.yaw_mount_deg)?,
        sonar_min_m: get("sonar_min_m", hw.sonar_min_m)?,
        sonar_max_m: get("sonar_max_m", hw.sonar_max_m)?,
        sonar_max_age_ms: header
            .get::<u32>("sonar_max_age_ms")?
            .unwrap_or(hw.sonar_max_age_ms),
    })?;
    let (decoder, check) = FlowSettings::decoder(&r);
    let describe = format!("px4flow replay {}", path.display());
    let src = FlowSource::new(input, decoder, check, Backend::Replay, describe);
    settings.attach_capture(src, &r, BackendKind::Replay, live_t0)
}

/// The `agriloc producer flow` role.
pub fn run(args: &ProducerArgs) -> Result<(), String> {
    let settings: FlowSettings = args.settings("flow").map_err(|e| e.to_string())?;
    let spec = &shm_types::service::FLOW;
    let err = |e: String| format!("px4flow: {e}");
    match settings.backend {
        BackendKind::Hw => {
            let t0 = args.t0_ns.unwrap_or_else(monotonic_ns);
            let mut src = hw_source(&settings, t0).map_err(err)?;
            publish(args, Role::Flow, spec, Backend::Hw, &mut src)
        }
        BackendKind::Sim => {
            let ctx = args.sim_context().map_err(|e| e.to_string())?;
            let mut src = sim_source(&ctx, MonotonicClock, &settings).map_err(err)?;
            publish(args, Role::Flow, spec, Backend::Sim, &mut src)
        }
        BackendKind::Replay => {
            let mut src = replay_source(&settings, args.t0_ns).map_err(err)?;
            publish(args, Role::Flow, spec, Backend::Replay, &mut src)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_producer_runtime::{SensorSource, VirtualClock, settings};
    use agriloc_scenario::Scenario;
    use shm_types::{FlowSample, Message};

    const T0: u64 = 50_000_000_000;

    fn ctx(seed: u64, f: impl FnOnce(&mut Scenario)) -> SimContext {
        let mut s = Scenario::default();
        // These tests count reads at the fastest cadence (250 Hz, the demo's).
        s.flow.read_rate_hz = 250.0;
        f(&mut s);
        SimContext::new(s, Some(seed), T0)
    }

    fn temp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("agriloc-px4flow-{}-{name}.cap", std::process::id()))
    }

    /// Polls `src` like the producer loop does, on a virtual clock, until `until_ns`; failed
    /// polls are counted, not fatal.
    fn drive_counting<S: SensorSource<Sample = FlowSample>>(
        src: &mut S,
        clock: &VirtualClock,
        until_ns: u64,
    ) -> (Vec<FlowSample>, u64) {
        let mut out = Vec::new();
        let mut errors = 0;
        while let Some(due) = src.next_due_ns() {
            if due > until_ns || src.finished() {
                break;
            }
            clock.set(due);
            if let Err(e) = src.poll(due, &mut |s| out.push(s)) {
                assert!(!e.fatal, "{e}");
                errors += 1;
            }
        }
        (out, errors)
    }

    fn drive<S: SensorSource<Sample = FlowSample>>(
        src: &mut S,
        clock: &VirtualClock,
        until_ns: u64,
    ) -> Vec<FlowSample> {
        let (out, errors) = drive_counting(src, clock, until_ns);
        assert_eq!(errors, 0);
        out
    }

    #[test]
    fn settings_parse_with_defaults_and_name_bad_keys() {
        let s: FlowSettings = settings::from_pairs(&[
            "backend=hw".into(),
            "bus=1".into(),
            "address=0x43".into(),
            "yaw_mount_deg=90".into(),
        ])
        .unwrap();
        assert_eq!(s.backend, BackendKind::Hw);
        assert_eq!((s.bus.as_str(), s.address), ("1", 0x43));
        assert_eq!(s.yaw_mount_deg, Some(90.0));
        let r = s.resolve(FlowSettings::hw_defaults()).unwrap();
        assert_eq!(
            (r.rate_hz, r.yaw_mount_deg, r.sonar_max_m),
            (25.0, 90.0, 3.5)
        );
        let d: FlowSettings = settings::from_pairs(&[]).unwrap();
        assert_eq!(d, FlowSettings::default());
        assert_eq!(
            d.resolve(FlowSettings::hw_defaults())
                .unwrap()
                .yaw_mount_deg,
            270.0
        );
        let e = settings::from_pairs::<FlowSettings>(&["adress=0x42".into()]).unwrap_err();
        assert_eq!(e.field.as_deref(), Some("adress"), "{e}");
        let bad = FlowSettings {
            address: 0x50,
            ..FlowSettings::default()
        };
        assert!(
            bad.resolve(FlowSettings::hw_defaults())
                .unwrap_err()
                .contains("0x50")
        );
    }

    #[test]
    fn hw_backend_without_a_bus_fails_with_one_line() {
        let s = FlowSettings {
            backend: BackendKind::Hw,
            bus: "/dev/i2c-77".into(),
            ..FlowSettings::default()
        };
        let Err(e) = hw_source(&s, 0) else {
            panic!("opened a bus that does not exist")
        };
        assert!(e.contains("/dev/i2c-77 does not exist"), "{e}");
        assert!(!e.contains('\n'));
    }

    #[test]
    fn sim_source_is_deterministic_and_paced_on_the_scenario_grid() {
        let run = |seed| {
            let c = ctx(seed, |_| {});
            let clock = VirtualClock::new(0);
            let mut src = sim_source(&c, clock.clone(), &FlowSettings::default()).unwrap();
            assert_eq!(src.next_due_ns(), Some(T0), "first read at scenario time 0");
            drive(&mut src, &clock, c.monotonic_ns(8.0))
        };
        let a = run(1);
        assert_eq!(a.len(), 2001, "250 Hz over 8 s");
        assert!(
            a.windows(2)
                .all(|w| w[1].header.t_meas_ns > w[0].header.t_meas_ns)
        );
        assert!(a.iter().all(|s| s.header.backend == Backend::Sim as u8));
        assert_eq!(a, run(1));
        assert_ne!(a, run(2));
    }

    #[test]
    fn capture_then_replay_gives_identical_samples() {
        let path = temp("roundtrip");
        let c = ctx(5, |s| s.flow.yaw_mount_deg = 270.0);
        let clock = VirtualClock::new(0);
        let settings = FlowSettings {
            capture: Some(path.clone()),
            ..FlowSettings::default()
        };
        let mut src = sim_source(&c, clock.clone(), &settings).unwrap();
        let live = drive(&mut src, &clock, c.monotonic_ns(7.0));
        drop(src); // flushes the capture
        let text = std::fs::read_to_string(&path).unwrap();
        let header = text.lines().next().unwrap();
        assert!(
            header.starts_with("# agriloc-capture v1 px4flow "),
            "{header}"
        );
        assert!(
            header.contains("yaw_mount_deg=270") && header.contains("address=0x42"),
            "{header}"
        );
        assert_eq!(text.lines().count(), live.len() + 1);

        // Replay with the recorded times: every sample is identical but for the backend.
        let replay = FlowSettings {
            backend: BackendKind::Replay,
            file: Some(path.clone()),
            restamp: false,
            ..FlowSettings::default()
        };
        let mut rsrc = replay_source(&replay, None).unwrap();
        let clock = VirtualClock::new(0);
        let played = drive(&mut rsrc, &clock, u64::MAX);
        assert!(rsrc.finished());
        assert_eq!(played.len(), live.len());
        for (a, b) in live.iter().zip(&played) {
            let mut b = *b;
            assert_eq!(b.header.backend, Backend::Replay as u8);
            b.header.backend = Backend::Sim as u8;
            assert_eq!(*a, b);
        }
        // Re-stamped onto a later clock: same spacing, shifted times.
        let start = 900_000_000_000;
        let mut rsrc = replay_source(
            &FlowSettings {
                restamp: true,
                ..replay
            },
            Some(start),
        )
        .unwrap();
        let mut shifted = Vec::new();
        rsrc.poll(start, &mut |s| shifted.push(s)).unwrap();
        let rest = drive(&mut rsrc, &VirtualClock::new(0), u64::MAX);
        shifted.extend(rest);
        assert_eq!(shifted.len(), live.len());
        let off = shifted[0].header.t_meas_ns as i128 - live[0].header.t_meas_ns as i128;
        assert_eq!(off, start as i128 - T0 as i128);
        for (a, b) in live.iter().zip(&shifted) {
            assert_eq!(b.header.t_meas_ns as i128 - a.header.t_meas_ns as i128, off);
            assert_eq!(a.velocity_body_mps, b.velocity_body_mps);
        }
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn corrupt_frames_are_skipped_counted_and_never_nan() {
        let c = ctx(9, |s| {
            s.flow.i2c_corrupt_probability = 0.3;
            s.flow.i2c_nack_probability = 0.05;
        });
        let clock = VirtualClock::new(0);
        let mut src = sim_source(&c, clock.clone(), &FlowSettings::default()).unwrap();
        let (samples, poll_errors) = drive_counting(&mut src, &clock, c.monotonic_ns(10.0));
        let n = *src.counters();
        let bus = *src.input().driver().stats();
        assert_eq!(n.frames + n.corrupt, bus.reads);
        assert_eq!(poll_errors, bus.failed_reads);
        assert!(n.corrupt > 100, "{n:?}");
        assert!(bus.retries > 50, "{bus:?}");
        assert!(samples.iter().all(
            |s| s.velocity_body_mps.iter().all(|v| v.is_finite()) && s.yaw_rate_rps.is_finite()
        ));
        let mut h = shm_types::Health::zeroed();
        src.report(&mut h);
        assert_eq!(h.counter("corrupt_frames"), Some(n.corrupt as i64));
        assert_eq!(h.counter("bus_retries"), Some(bus.retries as i64));
        assert!(
            h.message().contains("last corrupt frame"),
            "{}",
            h.message()
        );
    }

    #[test]
    fn replay_rejects_other_sensors_and_counts_bad_lines() {
        let path = temp("badlines");
        let good = "00".repeat(28);
        std::fs::write(
            &path,
            format!("# agriloc-capture v1 px4flow rate_hz=100\n1000 {good}\n2000 0011\n3000 rising\n4000 {good}\n"),
        )
        .unwrap();
        let s = FlowSettings {
            backend: BackendKind::Replay,
            file: Some(path.clone()),
            ..FlowSettings::default()
        };
        let src = replay_source(&s, None).unwrap();
        assert_eq!(src.input().bad_records, 2);
        assert_eq!(
            src.decoder_config().read_period_us,
            10_000.0,
            "rate from the header"
        );
        std::fs::write(&path, "# agriloc-capture v1 odometer\n1 rising\n").unwrap();
        let Err(e) = replay_source(&s, None) else {
            panic!()
        };
        assert!(e.contains("odometer capture"), "{e}");
        let _ = std::fs::remove_file(&path);
    }
}
