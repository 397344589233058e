//! HMC5883L captures in the shared `agriloc-capture v1` format, and simulated captures taken
//! through the real driver.
//!
//! ```text
//! # agriloc-capture v1 hmc5883l address=0x1e averaging=8 backend=hw gain_lsb_per_gauss=1090 rate_hz=75
//! 1234567890123 00f0ff9c0102            <t_ns> <6 data bytes X, Z, Y big-endian>
//! 1234567903456 00f1ff9b0103 40.25      ... [reference heading, degrees clockwise from true north]
//! ```
//!
//! Header keys: `gain_lsb_per_gauss` (required to interpret the bytes), `rate_hz`,
//! `averaging`, `address`, `backend`, `declination_deg`, `axis_remap` (the mounting during the
//! capture, e.g. `x,-y,-z`; `mag check` uses it); simulated captures add `kind`
//! (`rotations` | `level-turn`), `scenario`, `seed`.

use std::path::{Path, PathBuf};

use agriloc_producer_runtime::capture::{
    CaptureError, CaptureEvent, CaptureHeader, CaptureSensor, CaptureWriter, KEY_T0, read_capture,
};
use agriloc_producer_runtime::{SimContext, VirtualClock};

use crate::decode::AxisRemap;
use crate::driver::Hmc5883l;
use crate::registers::{Config, DataRate, Gain, SamplesAveraged};
use crate::sim::{MagWorld, SimHmc5883l, SimMotion};

/// One 6-byte read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagRecord {
    pub t_ns: u64,
    pub bytes: [u8; 6],
    pub reference_deg: Option<f64>,
}

/// A whole HMC5883L capture.
#[derive(Debug, Clone, PartialEq)]
pub struct MagCapture {
    pub header: CaptureHeader,
    pub gain_lsb_per_gauss: u32,
    pub records: Vec<MagRecord>,
    /// Lines that were not 6-byte reads (skipped and counted).
    pub bad_records: usize,
    /// A last line cut off by power loss (skipped and counted).
    pub truncated_lines: u64,
}

impl MagCapture {
    pub(crate) fn declination_deg(&self) -> Option<f64> {
        self.header.get::<f64>("declination_deg").ok().flatten()
    }

    /// The mounting the header records (`axis_remap=x,-y,-z`), if any.
    pub(crate) fn axis_remap(&self) -> Result<Option<AxisRemap>, String> {
        match self.header.get::<String>("axis_remap") {
            Ok(Some(s)) => parse_remap_list(&s)
                .map(Some)
                .map_err(|e| format!("header axis_remap={s}: {e}")),
            Ok(None) => Ok(None),
            Err(e) => Err(e.to_string()),
        }
    }
}

/// `x,-y,-z` → the remap (the form used in capture headers and on the command line).
pub(crate) fn parse_remap_list(s: &str) -> Result<AxisRemap, String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    match parts.as_slice() {
        [a, b, c] => AxisRemap::parse([a, b, c]).map_err(|e| e.to_string()),
        _ => Err(format!(
            "{s:?}: three comma-separated signed axes expected, e.g. x,-y,-z"
        )),
    }
}

/// The header value for a remap: `x,-y,-z`.
pub(crate) fn remap_list(remap: &AxisRemap) -> String {
    remap.names().join(",")
}

/// The header for a capture with this configuration.
pub(crate) fn header(config: &Config, address: u8, backend: &str) -> CaptureHeader {
    CaptureHeader::new(CaptureSensor::Hmc5883l)
        .with("gain_lsb_per_gauss", config.gain.lsb_per_gauss())
        .with("rate_hz", config.rate.hz())
        .with("averaging", config.averaging.count())
        .with("address", format!("{address:#04x}"))
        .with("backend", backend)
}

/// Reads and checks an HMC5883L capture.
pub(crate) fn read_mag_capture(path: &Path) -> Result<MagCapture, CaptureError> {
    let cap = read_capture(path)?;
    let header = cap.header;
    header.expect_sensor(CaptureSensor::Hmc5883l)?;
    let gain: u32 = header.require("gain_lsb_per_gauss", "to interpret the bytes")?;
    if Gain::from_lsb_per_gauss(gain).is_none() {
        return Err(CaptureError::Invalid {
            file: header.file.clone(),
            key: "gain_lsb_per_gauss".into(),
            message: format!("{gain} is not an HMC5883L gain (1370 1090 820 660 440 390 330 230)"),
        });
    }
    let mut records = Vec::with_capacity(cap.records.len());
    let mut bad = 0;
    for r in cap.records {
        match r.event {
            CaptureEvent::Bytes(b) if b.len() == 6 => {
                let mut bytes = [0u8; 6];
                bytes.copy_from_slice(&b);
                records.push(MagRecord {
                    t_ns: r.t_ns,
                    bytes,
                    reference_deg: r.reference,
                });
            }
            _ => bad += 1,
        }
    }
    Ok(MagCapture {
        header,
        gain_lsb_per_gauss: gain,
        records,
        bad_records: bad,
        truncated_lines: cap.truncated_lines,
    })
}

/// Writes a capture file: the next free segment of `path` (an existing file is never touched),
/// whose path it returns.
pub(crate) fn write_mag_capture(path: &Path, capture: &MagCapture) -> Result<PathBuf, String> {
    let w = CaptureWriter::create(path, &capture.header).map_err(|e| e.to_string())?;
    let written = w
        .segment()
        .map_or(path.to_path_buf(), |(p, _)| p.to_path_buf());
    write_records(w, capture)
        .map_err(|e| format!("cannot write capture {}: {e}", written.display()))?;
    Ok(written)
}

/// Writes a capture to a stream (standard output).
pub(crate) fn write_mag_capture_to(
    out: Box<dyn std::io::Write + Send>,
    capture: &MagCapture,
) -> Result<(), String> {
    let err = |e: std::io::Error| format!("cannot write the capture: {e}");
    let w = CaptureWriter::new(out, &capture.header).map_err(err)?;
    write_records(w, capture).map_err(err)
}

fn write_records(mut w: CaptureWriter, capture: &MagCapture) -> std::io::Result<()> {
    for r in &capture.records {
        w.bytes(r.t_ns, &r.bytes, r.reference_deg)?;
    }
    w.flush()
}

/// What a simulated capture records.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SimCaptureKind {
    /// Free 3-D rotations by hand: the calibration capture.
    Rotations { duration_s: f64 },
    /// A turntable turn at `rate_dps` for `turns` revolutions, with the reference heading on
    /// every line: the check capture.
    LevelTurn {
        turns: f64,
        rate_dps: f64,
        pitch_deg: f64,
        roll_deg: f64,
    },
}

impl SimCaptureKind {
    pub(crate) fn name(&self) -> &'static str {
        match self {
            Self::Rotations { .. } => "rotations",
            Self::LevelTurn { .. } => "level-turn",
        }
    }
    pub(crate) fn duration_s(&self) -> f64 {
        match *self {
            Self::Rotations { duration_s } => duration_s,
            Self::LevelTurn {
                turns, rate_dps, ..
            } => turns * 360.0 / rate_dps.abs().max(1e-9),
        }
    }
}

/// Captures from the simulated HMC5883L through the real driver, on a virtual clock: one read
/// per output period, as the producer does. Deterministic in (scenario, seed, settings).
pub fn simulate_capture(
    ctx: &SimContext,
    kind: SimCaptureKind,
    config: Config,
    remap: AxisRemap,
) -> Result<MagCapture, String> {
    let duration_s = kind.duration_s();
    if !(duration_s.is_finite() && duration_s > 0.0 && duration_s <= 3600.0) {
        return Err(format!(
            "a simulated capture must last between 0 and 3600 s, not {duration_s}"
        ));
    }
    let boot_ns = ctx.t0_ns;
    let clock = VirtualClock::new(boot_ns);
    // The motion starts once the chip is configured and settled.
    let settle = crate::registers::MEASUREMENT_TIME_NS + 2 * config.rate.period_ns();
    let start_ns = boot_ns + settle;
    let motion = match kind {
        SimCaptureKind::Rotations { .. } => SimMotion::free_rotations(ctx.seed, start_ns),
        SimCaptureKind::LevelTurn {
            rate_dps,
            pitch_deg,
            roll_deg,
            ..
        } => SimMotion::LevelTurn {
            start_ns,
            start_heading_deg: 0.0,
            rate_dps,
            pitch_deg,
            roll_deg,
        },
    };
    let world = MagWorld::new(ctx.clone(), motion, remap);
    let dev = SimHmc5883l::new(clock.clone(), world, ctx.seed);
    let mut driver = Hmc5883l::new(dev);
    driver.init(config).map_err(|e| e.to_string())?;
    let period = config.rate.period_ns();
    let n = (duration_s * 1e9 / period as f64).floor() as u64;
    let with_reference = matches!(kind, SimCaptureKind::LevelTurn { .. });
    let mut records = Vec::with_capacity(n as usize);
    for k in 0..n {
        let t = start_ns + k * period;
        clock.set(t);
        let bytes = driver.read_data_registers().map_err(|e| e.to_string())?;
        let reference_deg = with_reference.then(|| {
            // Rounded as a bench log would be, so that the file reads back identically.
            let r = driver.bus_mut().world().true_heading_deg(t);
            (r * 1e4).round() / 1e4
        });
        records.push(MagRecord {
            t_ns: t,
            bytes,
            reference_deg,
        });
    }
    let sc = &ctx.scenario;
    let header = header(&config, driver.address(), "sim")
        .with(KEY_T0, ctx.t0_ns)
        .with("axis_remap", remap_list(&remap))
        .with("kind", kind.name())
        .with(
            "scenario",
            sc.name.split_whitespace().collect::<Vec<_>>().join("_"),
        )
        .with("seed", ctx.seed)
        .with("declination_deg", sc.mag.declination_deg);
    Ok(MagCapture {
        header,
        gain_lsb_per_gauss: config.gain.lsb_per_gauss(),
        records,
        bad_records: 0,
        truncated_lines: 0,
    })
}

/// The device configuration of a simulated capture: the scenario's rate and gain, 8-sample
/// average.
pub fn scenario_config(ctx: &SimContext) -> Result<Config, String> {
    let m = &ctx.scenario.mag;
    Ok(Config {
        averaging: SamplesAveraged::Eight,
        rate: DataRate::from_hz(m.rate_hz).ok_or_else(|| {
            format!(
                "scenario mag.rate_hz = {}: the HMC5883L's continuous rates are 0.75, 1.5, 3, 7.5, 15, 30, 75 Hz",
                m.rate_hz
            )
        })?,
        gain: Gain::from_lsb_per_gauss(m.gain_lsb_per_gauss).ok_or_else(|| {
            format!(
                "scenario mag.gain_lsb_per_gauss = {} is not an HMC5883L gain",
                m.gain_lsb_per_gauss
            )
        })?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_scenario::Scenario;

    #[test]
    fn simulated_captures_are_deterministic_and_round_trip_through_the_file() {
        let ctx = SimContext::new(Scenario::default(), Some(4), 1_000_000_000);
        let cfg = scenario_config(&ctx).unwrap();
        let kind = SimCaptureKind::LevelTurn {
            turns: 0.1,
            rate_dps: 20.0,
            pitch_deg: 0.0,
            roll_deg: 0.0,
        };
        let a = simulate_capture(&ctx, kind, cfg, AxisRemap::IDENTITY).unwrap();
        let b = simulate_capture(&ctx, kind, cfg, AxisRemap::IDENTITY).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.records.len(), (1.8 * 75.0) as usize);
        assert!(a.records.iter().all(|r| r.reference_deg.is_some()));
        let dir = std::env::temp_dir().join(format!("agriloc-mag-cap-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("turn.cap");
        write_mag_capture(&path, &a).unwrap();
        let back = read_mag_capture(&path).unwrap();
        assert_eq!(back, a);
        assert_eq!(back.declination_deg(), Some(3.5));
        assert_eq!(
            back.header.keys.get("kind").map(String::as_str),
            Some("level-turn")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn bad_captures_are_refused_with_the_reason() {
        let dir = std::env::temp_dir().join(format!("agriloc-mag-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("x.cap");
        std::fs::write(
            &p,
            "# agriloc-capture v1 hmc5883l rate_hz=75\n1 000000000000\n",
        )
        .unwrap();
        let e = read_mag_capture(&p).unwrap_err().to_string();
        assert!(e.contains("lacks gain_lsb_per_gauss="), "{e}");
        std::fs::write(&p, "# agriloc-capture v1 odometer\n1 rising\n").unwrap();
        assert!(
            read_mag_capture(&p)
                .unwrap_err()
                .to_string()
                .contains("not hmc5883l")
        );
        std::fs::write(
            &p,
            "# agriloc-capture v1 hmc5883l gain_lsb_per_gauss=1090\n1 000000000000\n2 0000\n3 rising\n",
        )
        .unwrap();
        let c = read_mag_capture(&p).unwrap();
        assert_eq!((c.records.len(), c.bad_records), (1, 2));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
