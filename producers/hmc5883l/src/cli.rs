//! `agriloc mag ...`: calibration and device tools.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use agriloc_producer_runtime::{SimContext, VirtualClock};
use agriloc_scenario::Scenario;
use serde::Serialize;

use crate::annotate::{annotate, parse_marks};
use crate::calibration::{
    CalibrationFile, CheckReport, FitOptions, MatrixRoot, check_level_turn, fit,
};
use crate::capture::{
    SimCaptureKind, parse_remap_list, read_mag_capture, scenario_config, simulate_capture,
    write_mag_capture, write_mag_capture_to,
};
use crate::decode::AxisRemap;
use crate::driver::{Hmc5883l, SelfTestReport};
use crate::registers::{Config, DataRate, Gain};
use crate::sim::{MagWorld, SimHmc5883l, SimMotion, VirtualDelay};
use crate::{decode_capture, hw};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RootArg {
    Symmetric,
    Cholesky,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum KindArg {
    Rotations,
    LevelTurn,
}

fn parse_address(s: &str) -> Result<u8, String> {
    let t = s.trim();
    let v = match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(h) => u8::from_str_radix(h, 16),
        None => t.parse(),
    };
    v.map_err(|_| format!("{s:?} is not a 7-bit I2C address (e.g. 0x1e)"))
        .and_then(|a| {
            if a < 0x80 {
                Ok(a)
            } else {
                Err(format!("{s:?} is above 0x7f"))
            }
        })
}

/// Calibration and device tools.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Fit hard- and soft-iron calibration to a capture of free 3-D rotations.
    Calibrate {
        /// `agriloc-capture v1 hmc5883l` file of the sensor turned through all orientations.
        capture: PathBuf,
        /// Print the result as JSON.
        #[arg(long)]
        json: bool,
        /// Write the calibration file (TOML) here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Square root of the ellipsoid matrix: symmetric (no spurious rotation) or cholesky
        /// (the study's form, for comparison).
        #[arg(long, value_enum, default_value = "symmetric")]
        root: RootArg,
    },
    /// Evaluate a calibration on a level 360° turn whose lines carry the reference heading.
    Check {
        capture: PathBuf,
        /// Calibration file.
        #[arg(long)]
        cal: PathBuf,
        #[arg(long)]
        json: bool,
        /// Declination east-positive, degrees (default: the capture header's, else 0).
        #[arg(long, allow_hyphen_values = true)]
        declination_deg: Option<f64>,
        /// Mounting of the sensor during the turn: body forward,right,down as signed sensor
        /// axes, e.g. x,-y,-z (default: the capture header's `axis_remap`, else x,y,z).
        #[arg(long, allow_hyphen_values = true)]
        axis_remap: Option<String>,
        /// Exit with an error when the mean heading error after calibration exceeds this.
        #[arg(long)]
        max_err_deg: Option<f64>,
    },
    /// Put reference headings on a capture from turntable marks: MARKS holds lines
    /// `<t_ns> <heading_deg>` (CLOCK_MONOTONIC, degrees clockwise from true north) noted at the
    /// marks; each capture line between the first and last mark gets the heading interpolated
    /// between its neighbouring marks (unwrapped), lines outside get none.
    Annotate {
        capture: PathBuf,
        #[arg(long)]
        marks: PathBuf,
        /// Write the annotated capture here (default: standard output).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run the chip's bias-field self-test (on the bus, or on the simulated chip).
    SelfTest {
        /// Test the simulated chip of --scenario instead of the bus.
        #[arg(long)]
        sim: bool,
        /// I2C bus: a number or /dev/i2c-N.
        #[arg(long, default_value = "1")]
        bus: String,
        #[arg(long, default_value = "0x1e", value_parser = parse_address)]
        address: u8,
        #[arg(long, default_value = "demo")]
        scenario: String,
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long)]
        json: bool,
    },
    /// Record a capture from the simulated chip through the real driver (reproducible).
    SimulateCapture {
        #[arg(long, value_enum)]
        kind: KindArg,
        /// Built-in scenario name or TOML file: its magnetic field and distortion.
        #[arg(long, default_value = "demo")]
        scenario: String,
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long)]
        out: PathBuf,
        /// rotations: length of the capture (s).
        #[arg(long, default_value_t = 60.0)]
        duration_s: f64,
        /// level-turn: revolutions and rate (deg/s).
        #[arg(long, default_value_t = 1.0)]
        turns: f64,
        #[arg(long, default_value_t = 10.0, allow_hyphen_values = true)]
        turn_rate_dps: f64,
        /// level-turn: a constant tilt, to see what it does to the heading.
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        pitch_deg: f64,
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        roll_deg: f64,
        /// Output rate and gain (default: the scenario's).
        #[arg(long)]
        rate_hz: Option<f64>,
        #[arg(long)]
        gain_lsb_per_gauss: Option<u32>,
    },
}

pub fn run(cmd: Command) -> Result<(), String> {
    match cmd {
        Command::Calibrate {
            capture,
            json,
            out,
            root,
        } => {
            let text = calibrate(&capture, out.as_deref(), root, json)?;
            print!("{text}");
            Ok(())
        }
        Command::Check {
            capture,
            cal,
            json,
            declination_deg,
            axis_remap,
            max_err_deg,
        } => {
            let report = check(&capture, &cal, declination_deg, axis_remap.as_deref())?;
            if json {
                println!("{}", to_json(&report)?);
            } else {
                print!("{}", check_text(&capture, &cal, &report));
            }
            match max_err_deg {
                Some(m) if report.heading_err_after_deg > m => Err(format!(
                    "mean heading error after calibration {:.2}° exceeds {m}°",
                    report.heading_err_after_deg
                )),
                _ => Ok(()),
            }
        }
        Command::SelfTest {
            sim,
            bus,
            address,
            scenario,
            seed,
            json,
        } => {
            let (report, what) = if sim {
                (
                    self_test_sim(&scenario, seed)?,
                    format!("simulated chip ({scenario})"),
                )
            } else {
                (
                    self_test_hw(&bus, address)?,
                    format!("{} at {address:#04x}", hw::bus_path(&bus).display()),
                )
            };
            if json {
                println!("{}", to_json(&SelfTestJson::from(&report))?);
            } else {
                print!("{}", self_test_text(&what, &report));
            }
            if report.passed() {
                Ok(())
            } else {
                Err("self-test FAILED: at least one axis is outside the limits".into())
            }
        }
        Command::Annotate {
            capture,
            marks,
            out,
        } => {
            let summary = annotate_file(&capture, &marks, out.as_deref())?;
            // The summary goes to stderr so that the capture can go to stdout.
            eprintln!("{summary}");
            Ok(())
        }
        Command::SimulateCapture {
            kind,
            scenario,
            seed,
            out,
            duration_s,
            turns,
            turn_rate_dps,
            pitch_deg,
            roll_deg,
            rate_hz,
            gain_lsb_per_gauss,
        } => {
            let kind = match kind {
                KindArg::Rotations => SimCaptureKind::Rotations { duration_s },
                KindArg::LevelTurn => SimCaptureKind::LevelTurn {
                    turns,
                    rate_dps: turn_rate_dps,
                    pitch_deg,
                    roll_deg,
                },
            };
            let (n, written) =
                simulate_capture_file(&scenario, seed, kind, rate_hz, gain_lsb_per_gauss, &out)?;
            println!(
                "wrote {} reads ({} {:.1} s) to {}",
                n,
                kind.name(),
                kind.duration_s(),
                written.display()
            );
            Ok(())
        }
    }
}

fn to_json<T: Serialize>(v: &T) -> Result<String, String> {
    serde_json::to_string_pretty(v).map_err(|e| format!("JSON: {e}"))
}

/// Scenario context of the offline tools: fixed t0 so that captures are reproducible.
pub(crate) fn tool_context(scenario: &str, seed: Option<u64>) -> Result<SimContext, String> {
    let sc = Scenario::load(scenario).map_err(|e| e.to_string())?;
    Ok(SimContext::new(sc, seed, 1_000_000_000))
}

#[derive(Debug, Serialize)]
struct CalibrateJson<'a> {
    capture: String,
    readings: usize,
    skipped_overflow: usize,
    skipped_corrupt: usize,
    out: Option<String>,
    calibration: &'a CalibrationFile,
}

/// `agriloc mag calibrate`: returns the text to print.
pub(crate) fn calibrate(
    capture: &Path,
    out: Option<&Path>,
    root: RootArg,
    json: bool,
) -> Result<String, String> {
    let cap = read_mag_capture(capture)?;
    let decoded = decode_capture(&cap);
    let (overflow, corrupt) = (decoded.overflow, decoded.corrupt);
    let opts = FitOptions {
        root: match root {
            RootArg::Symmetric => MatrixRoot::Symmetric,
            RootArg::Cholesky => MatrixRoot::Cholesky,
        },
        ..FitOptions::default()
    };
    let cal =
        fit(&decoded.fields_gauss, &opts).map_err(|e| format!("{}: {e}", capture.display()))?;
    let file = cal.to_file(
        &format!("capture {}", capture.display()),
        cap.gain_lsb_per_gauss,
    );
    if let Some(p) = out {
        file.write(p)?;
    }
    if json {
        return Ok(format!(
            "{}\n",
            to_json(&CalibrateJson {
                capture: capture.display().to_string(),
                readings: cap.records.len() + cap.bad_records,
                skipped_overflow: overflow,
                skipped_corrupt: corrupt,
                out: out.map(|p| p.display().to_string()),
                calibration: &file,
            })?
        ));
    }
    let s = &file.fit;
    let mut t = String::new();
    let _ = writeln!(
        t,
        "calibration of {}: {} readings ({overflow} overflow, {corrupt} corrupt skipped), {} used, {} outliers",
        capture.display(),
        cap.records.len() + cap.bad_records,
        s.used,
        s.outliers
    );
    let c = file.centre_gauss;
    let _ = writeln!(
        t,
        "  hard iron (centre)  [{:+.4} {:+.4} {:+.4}] G",
        c[0], c[1], c[2]
    );
    for (i, row) in file.matrix.iter().enumerate() {
        let _ = writeln!(
            t,
            "  {}  [{:+.4} {:+.4} {:+.4}]",
            if i == 0 {
                "matrix W (1/G, {root})"
            } else {
                "                    "
            }
            .replace(
                "{root}",
                if file.root == MatrixRoot::Symmetric {
                    "sym"
                } else {
                    "chol"
                }
            ),
            row[0],
            row[1],
            row[2]
        );
    }
    let _ = writeln!(t, "  field strength      {:.4} G", file.field_norm_gauss);
    let _ = writeln!(
        t,
        "  |w| - 1             RMS {:.2} %, max {:.2} %",
        s.residual_rms * 100.0,
        s.residual_max * 100.0
    );
    let _ = writeln!(
        t,
        "  coverage            span X {:.2} Y {:.2} Z {:.2}, {}/8 octants, thickness {:.2}, axis ratio {:.3}",
        s.coverage_span[0],
        s.coverage_span[1],
        s.coverage_span[2],
        s.octants,
        s.thickness_ratio,
        s.axis_ratio
    );
    for w in &s.warnings {
        let _ = writeln!(t, "  warning: {w}");
    }
    if let Some(p) = out {
        let _ = writeln!(t, "wrote {}", p.display());
    }
    Ok(t)
}

/// `agriloc mag annotate`: returns a one-line summary.
pub(crate) fn annotate_file(
    capture: &Path,
    marks: &Path,
    out: Option<&Path>,
) -> Result<String, String> {
    let cap = read_mag_capture(capture)?;
    let text = std::fs::read_to_string(marks)
        .map_err(|e| format!("--marks {}: cannot read: {e}", marks.display()))?;
    let marks_list = parse_marks(&text).map_err(|e| format!("--marks {}: {e}", marks.display()))?;
    let (annotated, s) =
        annotate(&cap, &marks_list).map_err(|e| format!("--marks {}: {e}", marks.display()))?;
    if s.annotated == 0 {
        return Err(format!(
            "--marks {}: no line of {} falls between the first and last mark (t_ns {} to {}): are both on CLOCK_MONOTONIC?",
            marks.display(),
            capture.display(),
            marks_list[0].t_ns,
            marks_list[marks_list.len() - 1].t_ns
        ));
    }
    let dest = match out {
        Some(p) => write_mag_capture(p, &annotated)?.display().to_string(),
        None => {
            write_mag_capture_to(Box::new(std::io::stdout()), &annotated)?;
            "standard output".into()
        }
    };
    let mut summary = format!(
        "{}: {} of {} lines annotated from {} marks, {} outside the marked span left without a reference; written to {dest}",
        capture.display(),
        s.annotated,
        annotated.records.len(),
        marks_list.len(),
        s.outside
    );
    if cap.bad_records > 0 {
        let _ = write!(summary, " ({} unreadable line(s) dropped)", cap.bad_records);
    }
    Ok(summary)
}

/// `agriloc mag check`.
pub(crate) fn check(
    capture: &Path,
    cal: &Path,
    declination_deg: Option<f64>,
    axis_remap: Option<&str>,
) -> Result<CheckReport, String> {
    let cap = read_mag_capture(capture)?;
    let file = CalibrationFile::load(cal)?;
    let remap = match axis_remap {
        Some(s) => parse_remap_list(s).map_err(|e| format!("--axis-remap {e}"))?,
        None => cap
            .axis_remap()
            .map_err(|e| format!("{}: {e}", capture.display()))?
            .unwrap_or(AxisRemap::IDENTITY),
    };
    let points = decode_capture(&cap).check_points();
    let decl = declination_deg.or(cap.declination_deg()).unwrap_or(0.0);
    check_level_turn(&points, &file.params(), &remap, decl)
        .map_err(|e| format!("{}: {e}", capture.display()))
}

fn check_text(capture: &Path, cal: &Path, r: &CheckReport) -> String {
    let mut t = String::new();
    let _ = writeln!(
        t,
        "level-turn check of {} with {}: {} readings over {:.0}°, declination {:+.2}°",
        capture.display(),
        cal.display(),
        r.samples,
        r.reference_span_deg,
        r.declination_deg
    );
    let _ = writeln!(
        t,
        "                     mean |err|   max |err|   removed offset"
    );
    let _ = writeln!(
        t,
        "  before (raw)       {:>8.2}°   {:>8.2}°   {:>+8.2}°",
        r.heading_err_before_deg, r.heading_err_before_max_deg, r.heading_offset_before_deg
    );
    let _ = writeln!(
        t,
        "  after calibration  {:>8.2}°   {:>8.2}°   {:>+8.2}°",
        r.heading_err_after_deg, r.heading_err_after_max_deg, r.heading_offset_after_deg
    );
    let _ = writeln!(
        t,
        "  |w|: mean {:.4}, RMS(|w|-1) {:.2} %, max {:.2} %  (raw |m| spread {:.1} %)",
        r.field_norm_mean,
        r.field_norm_residual_rms * 100.0,
        r.field_norm_residual_max * 100.0,
        r.raw_field_norm_spread * 100.0
    );
    t
}

/// `agriloc mag simulate-capture`: returns the number of reads written and the file written
/// (the next free segment of `out`: an existing file is never touched).
pub(crate) fn simulate_capture_file(
    scenario: &str,
    seed: Option<u64>,
    kind: SimCaptureKind,
    rate_hz: Option<f64>,
    gain_lsb_per_gauss: Option<u32>,
    out: &Path,
) -> Result<(usize, std::path::PathBuf), String> {
    let ctx = tool_context(scenario, seed)?;
    let mut config = scenario_config(&ctx)?;
    if let Some(r) = rate_hz {
        config.rate = DataRate::from_hz(r).ok_or_else(|| {
            format!("--rate-hz {r}: the HMC5883L's continuous rates are 0.75, 1.5, 3, 7.5, 15, 30, 75 Hz")
        })?;
    }
    if let Some(g) = gain_lsb_per_gauss {
        config.gain = Gain::from_lsb_per_gauss(g).ok_or_else(|| {
            format!(
                "--gain-lsb-per-gauss {g}: must be one of 1370, 1090, 820, 660, 440, 390, 330, 230"
            )
        })?;
    }
    let cap = simulate_capture(&ctx, kind, config, AxisRemap::IDENTITY)?;
    let written = write_mag_capture(out, &cap)?;
    Ok((cap.records.len(), written))
}

/// The self-test on the simulated chip of a scenario (virtual clock: instant, deterministic).
pub(crate) fn self_test_sim(scenario: &str, seed: Option<u64>) -> Result<SelfTestReport, String> {
    let ctx = tool_context(scenario, seed)?;
    let clock = VirtualClock::new(ctx.t0_ns);
    let world = MagWorld::new(ctx.clone(), SimMotion::Scenario, AxisRemap::IDENTITY);
    let dev = SimHmc5883l::new(clock.clone(), world, ctx.seed);
    let mut d = Hmc5883l::new(dev);
    d.init(Config::default()).map_err(|e| e.to_string())?;
    d.self_test(&mut VirtualDelay(clock))
        .map_err(|e| e.to_string())
}

/// The self-test on the bus.
pub(crate) fn self_test_hw(bus: &str, address: u8) -> Result<SelfTestReport, String> {
    let i2c = hw::open_bus(bus)?;
    let mut d = Hmc5883l::with_address(i2c, address);
    d.init(Config::default()).map_err(|e| e.to_string())?;
    d.self_test(&mut linux_embedded_hal::Delay)
        .map_err(|e| e.to_string())
}

#[derive(Debug, Serialize)]
struct SelfTestJson {
    passed: bool,
    gain_lsb_per_gauss: u32,
    limits_counts: (i16, i16),
    positive_counts: [i16; 3],
    negative_counts: [i16; 3],
    positive_ok: bool,
    negative_ok: bool,
    attempts: u8,
}

impl From<&SelfTestReport> for SelfTestJson {
    fn from(r: &SelfTestReport) -> Self {
        Self {
            passed: r.passed(),
            gain_lsb_per_gauss: r.gain.lsb_per_gauss(),
            limits_counts: r.limits,
            positive_counts: r.positive.as_array(),
            negative_counts: r.negative.as_array(),
            positive_ok: r.positive_ok,
            negative_ok: r.negative_ok,
            attempts: r.attempts,
        }
    }
}

fn self_test_text(what: &str, r: &SelfTestReport) -> String {
    let mut t = String::new();
    let (lo, hi) = r.limits;
    let _ = writeln!(
        t,
        "HMC5883L self-test on {what}: {} (gain {} LSB/G, limits {lo}..{hi} counts, {} gain setting(s) tried)",
        if r.passed() { "PASSED" } else { "FAILED" },
        r.gain.lsb_per_gauss(),
        r.attempts
    );
    let p = r.positive.as_array();
    let n = r.negative.as_array();
    let _ = writeln!(
        t,
        "  positive bias  X {:>5}  Y {:>5}  Z {:>5}  {}",
        p[0],
        p[1],
        p[2],
        if r.positive_ok { "ok" } else { "OUT OF LIMITS" }
    );
    let _ = writeln!(
        t,
        "  negative bias  X {:>5}  Y {:>5}  Z {:>5}  {}",
        n[0],
        n[1],
        n[2],
        if r.negative_ok { "ok" } else { "OUT OF LIMITS" }
    );
    let _ = writeln!(
        t,
        "  expected ≈ ±{} (X, Y) and ±{} (Z) at gain 5",
        (1.16f64 * 390.0).round(),
        (1.08f64 * 390.0).round()
    );
    t
}
