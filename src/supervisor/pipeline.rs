//! What to run: the built-in demo, or a pipeline file (`agriloc up pipeline.toml`).
//!
//! ```toml
//! [pipeline]
//! scenario = "demo"          # world for sim backends and the crop rows guidance follows
//! seed = 1
//! duration_s = 60            # omit to run until Ctrl-C (at most 1e8 s)
//! log = "runs/bench.mcap"    # omit for no log
//! watchdog_s = 1.0           # a child this late with its health or stream is hung
//! hang_grace_s = 2.0         # ...and is killed and restarted if still hung this much later
//! loop_replays = false       # restart a replay that reached the end of its file
//!
//! [sensors.gnss]             # one table per sensor that runs; omit a table to leave it out
//! backend = "hw"
//! device = "/dev/ttyACM0"
//!
//! [sensors.flow]
//! backend = "sim"
//!
//! [fusion]                   # fusion-core settings (see the README)
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use agriloc_scenario::config::{find_key_line, invalid};
use agriloc_scenario::{ConfigError, Scenario};
use shm_types::{Namespace, Source};

/// One sensor producer to run.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorSpec {
    pub sensor: Source,
    /// `hw`, `sim` or `replay`.
    pub backend: String,
    /// `key=value` settings given on the command line (they override the pipeline file's table).
    pub settings: Vec<String>,
}

/// Restart policy for children that exit on their own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    OnFailure,
    Never,
}

/// Longest `duration_s` / `--duration` accepted (about 3 years): the end time
/// (CLOCK_MONOTONIC ns, u64) can then never overflow.
pub const MAX_DURATION_S: f64 = 1e8;
pub const DEFAULT_WATCHDOG_S: f64 = 1.0;
pub const DEFAULT_HANG_GRACE_S: f64 = 2.0;
/// Bounds of the watchdog settings (s).
pub const WATCHDOG_RANGE_S: (f64, f64) = (0.05, 3600.0);
pub const HANG_GRACE_RANGE_S: (f64, f64) = (0.0, 3600.0);

/// A duration in seconds: finite, > 0, at most [`MAX_DURATION_S`].
pub fn check_duration_s(d: f64) -> Result<(), String> {
    if d.is_finite() && d > 0.0 && d <= MAX_DURATION_S {
        Ok(())
    } else {
        Err(format!(
            "must be a finite number of seconds > 0 and <= {MAX_DURATION_S:e} (omit it to run until Ctrl-C)"
        ))
    }
}

/// The supervisor's watchdog: see [`DEFAULT_WATCHDOG_S`], [`DEFAULT_HANG_GRACE_S`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Watchdog {
    /// Lateness (s) of a health report beyond its 0.5 s period, or silence of a stream beyond
    /// three of its periods, after which a child is hung.
    pub timeout_s: f64,
    /// Time (s) a hung child gets to recover before it is killed and restarted.
    pub grace_s: f64,
}

impl Default for Watchdog {
    fn default() -> Self {
        Self {
            timeout_s: DEFAULT_WATCHDOG_S,
            grace_s: DEFAULT_HANG_GRACE_S,
        }
    }
}

impl Watchdog {
    /// Range checks; the error names the key (`watchdog_s`, `hang_grace_s`).
    pub fn check(&self) -> Result<(), (&'static str, String)> {
        let within = |v: f64, (lo, hi): (f64, f64)| v.is_finite() && v >= lo && v <= hi;
        if !within(self.timeout_s, WATCHDOG_RANGE_S) {
            return Err((
                "watchdog_s",
                format!(
                    "{} is not a number of seconds in {}..={}",
                    self.timeout_s, WATCHDOG_RANGE_S.0, WATCHDOG_RANGE_S.1
                ),
            ));
        }
        if !within(self.grace_s, HANG_GRACE_RANGE_S) {
            return Err((
                "hang_grace_s",
                format!(
                    "{} is not a number of seconds in {}..={}",
                    self.grace_s, HANG_GRACE_RANGE_S.0, HANG_GRACE_RANGE_S.1
                ),
            ));
        }
        Ok(())
    }
}

/// A whole pipeline.
#[derive(Debug, Clone)]
pub struct PipelineSpec {
    pub ns: Namespace,
    pub scenario: String,
    pub seed: Option<u64>,
    pub duration_s: Option<f64>,
    pub log: Option<PathBuf>,
    pub status: bool,
    pub guidance: bool,
    pub restart: Restart,
    pub sensors: Vec<SensorSpec>,
    /// The pipeline file, passed to fusion and producers (`--config`) so each reads its table.
    pub config_file: Option<PathBuf>,
    pub watchdog: Watchdog,
    /// Restart a replay producer that played its file to the end (else it stays finished).
    pub loop_replays: bool,
    /// `[pipeline] replay = "DIR"`: a recording whose sensors run as replays unless a
    /// `[sensors.<x>]` table runs them otherwise.
    pub replay: Option<PathBuf>,
}

impl PipelineSpec {
    /// True when any producer simulates: ground truth is then published.
    pub fn simulated(&self) -> bool {
        self.sensors.iter().any(|s| s.backend == "sim")
    }

    pub fn sensor(&self, s: Source) -> Option<&SensorSpec> {
        self.sensors.iter().find(|x| x.sensor == s)
    }

    /// The built-in demo: every sensor simulated, fusion, guidance, logger and status.
    pub fn demo(
        ns: Namespace,
        scenario: &str,
        seed: Option<u64>,
        duration_s: Option<f64>,
        log: Option<PathBuf>,
    ) -> Self {
        Self {
            ns,
            scenario: scenario.to_owned(),
            seed,
            duration_s,
            log,
            status: true,
            guidance: true,
            restart: Restart::OnFailure,
            sensors: Source::SENSORS
                .iter()
                .map(|&s| SensorSpec {
                    sensor: s,
                    backend: "sim".into(),
                    settings: vec!["backend=sim".into()],
                })
                .collect(),
            config_file: None,
            watchdog: Watchdog::default(),
            loop_replays: false,
            replay: None,
        }
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct PipelineFile {
    #[serde(default)]
    pipeline: PipelineSection,
    #[serde(default)]
    sensors: BTreeMap<String, toml::Table>,
    /// Validated by the fusion process itself (it owns those keys).
    #[serde(default)]
    #[allow(dead_code)]
    fusion: Option<toml::Table>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct PipelineSection {
    namespace: Option<String>,
    scenario: String,
    seed: Option<u64>,
    duration_s: Option<f64>,
    log: Option<String>,
    status: bool,
    guidance: bool,
    restart: Restart,
    watchdog_s: f64,
    hang_grace_s: f64,
    loop_replays: bool,
    replay: Option<String>,
}

impl Default for PipelineSection {
    fn default() -> Self {
        Self {
            namespace: None,
            scenario: "demo".into(),
            seed: None,
            duration_s: None,
            log: None,
            status: true,
            guidance: true,
            restart: Restart::OnFailure,
            watchdog_s: DEFAULT_WATCHDOG_S,
            hang_grace_s: DEFAULT_HANG_GRACE_S,
            loop_replays: false,
            replay: None,
        }
    }
}

/// Reads and validates a pipeline file; every error names the file, the line and the key.
/// `ns_override` (from `--ns`) wins over the file's namespace.
pub fn load(path: &Path, ns_override: Option<&str>) -> Result<PipelineSpec, ConfigError> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
        file: file.clone(),
        line: None,
        column: None,
        field: None,
        message: format!("cannot read pipeline file: {e}"),
    })?;
    parse(&file, &text, path, ns_override)
}

fn parse(
    file: &str,
    text: &str,
    path: &Path,
    ns_override: Option<&str>,
) -> Result<PipelineSpec, ConfigError> {
    let doc: PipelineFile = agriloc_scenario::parse_toml(file, text)?;
    let p = doc.pipeline;
    let ns = Namespace::resolve(ns_override.or(p.namespace.as_deref()))
        .map_err(|m| invalid(file, Some(text), "pipeline.namespace", m))?;
    if let Some(d) = p.duration_s {
        check_duration_s(d).map_err(|m| invalid(file, Some(text), "pipeline.duration_s", m))?;
    }
    let watchdog = Watchdog {
        timeout_s: p.watchdog_s,
        grace_s: p.hang_grace_s,
    };
    watchdog
        .check()
        .map_err(|(key, m)| invalid(file, Some(text), &format!("pipeline.{key}"), m))?;
    // The scenario must load (sim backends and guidance need it); relative paths are relative
    // to the pipeline file.
    let scenario = resolve_relative(path, &p.scenario);
    Scenario::load(&scenario).map_err(|e| {
        if e.file == scenario && e.line.is_none() {
            invalid(file, Some(text), "pipeline.scenario", e.message)
        } else {
            e
        }
    })?;
    let mut sensors = Vec::new();
    for (name, table) in &doc.sensors {
        let field = format!("sensors.{name}");
        let Some(sensor) = Source::parse_sensor(name) else {
            return Err(located(
                file,
                text,
                &field,
                format!("unknown sensor {name:?}: expected gnss, flow, mag or odom"),
            ));
        };
        let backend = match table.get("backend") {
            Some(toml::Value::String(b)) if matches!(b.as_str(), "hw" | "sim" | "replay") => {
                b.clone()
            }
            Some(other) => {
                return Err(located(
                    file,
                    text,
                    &format!("{field}.backend"),
                    format!("{other} is not a backend: expected \"hw\", \"sim\" or \"replay\""),
                ));
            }
            None => {
                return Err(located(
                    file,
                    text,
                    &field,
                    "missing `backend = \"hw\" | \"sim\" | \"replay\"`".into(),
                ));
            }
        };
        crate::sensors::validate_settings(sensor, table.clone()).map_err(|mut e| {
            let key = e.field.clone().unwrap_or_default();
            let path = format!("{field}.{key}");
            e.file = file.to_owned();
            e.line = find_key_line(text, &path).or_else(|| find_key_line(text, &field));
            e.column = None;
            e.field = Some(path);
            e
        })?;
        sensors.push(SensorSpec {
            sensor,
            backend,
            settings: Vec::new(),
        });
    }
    sensors.sort_by_key(|s| s.sensor);
    if let Some(fusion) = &doc.fusion {
        validate_fusion(file, text, fusion.clone())?;
    }
    if sensors.is_empty() && p.replay.is_none() {
        return Err(ConfigError {
            file: file.to_owned(),
            line: None,
            column: None,
            field: Some("sensors".into()),
            message: "no sensor: add at least one [sensors.<gnss|flow|mag|odom>] table".into(),
        });
    }
    Ok(PipelineSpec {
        ns,
        scenario,
        seed: p.seed,
        duration_s: p.duration_s,
        log: p
            .log
            .filter(|l| !l.is_empty())
            .map(|l| PathBuf::from(resolve_relative(path, &l))),
        status: p.status,
        guidance: p.guidance,
        restart: p.restart,
        sensors,
        config_file: Some(path.to_path_buf()),
        watchdog,
        loop_replays: p.loop_replays,
        replay: p
            .replay
            .filter(|r| !r.is_empty())
            .map(|r| PathBuf::from(resolve_relative(path, &r))),
    })
}

/// Refuses, with file and line, a device or file a `[sensors.*]` table names that does not
/// exist: run by `agriloc up` before any process starts (not by [`load`], so a pipeline file for
/// the robot still parses on a bench machine).
pub fn check_devices(spec: &PipelineSpec) -> Result<(), ConfigError> {
    let Some(path) = &spec.config_file else {
        return Ok(());
    };
    let file = path.display().to_string();
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(()); // load() read it a moment ago; the producer will report it
    };
    let doc: toml::Table = agriloc_scenario::parse_toml(&file, &text)?;
    let Some(toml::Value::Table(sensors)) = doc.get("sensors") else {
        return Ok(());
    };
    for (name, table) in sensors {
        let (Some(sensor), toml::Value::Table(table)) = (Source::parse_sensor(name), table) else {
            continue;
        };
        let mut table = table.clone();
        // Relative files are relative to the pipeline file, as the producer reads them.
        if let Some(toml::Value::String(f)) = table.get_mut("file") {
            *f = resolve_relative(path, f);
        }
        crate::sensors::check_devices(sensor, &table).map_err(|mut e| {
            let key = format!("sensors.{name}.{}", e.field.clone().unwrap_or_default());
            e.file = file.clone();
            e.line = find_key_line(&text, &key);
            e.field = Some(key);
            e
        })?;
    }
    Ok(())
}

/// Checks a `[fusion]` table with the core's own configuration type and its range checks (the
/// fusion process's own loader, so the check and the run cannot disagree).
fn validate_fusion(file: &str, text: &str, table: toml::Table) -> Result<(), ConfigError> {
    let mut doc = toml::Table::new();
    doc.insert("fusion".into(), toml::Value::Table(table));
    let fusion_only = toml::to_string(&doc).unwrap_or_default();
    agriloc_fusion_node::config::fusion_config(file, Some(&fusion_only), toml::Table::new())
        .map(|_| ())
        .map_err(|mut e| {
            // The line in the pipeline file itself, not in the re-rendered table.
            e.line = e
                .field
                .as_deref()
                .and_then(|f| find_key_line(text, f))
                .or_else(|| find_key_line(text, "fusion"));
            e.column = None;
            e
        })
}

fn located(file: &str, text: &str, field: &str, message: String) -> ConfigError {
    invalid(file, Some(text), field, message)
}

/// A path relative to the pipeline file's directory (built-in scenario names stay as they are).
fn resolve_relative(pipeline: &Path, value: &str) -> String {
    if agriloc_scenario::BUILTIN.contains(&value) || Path::new(value).is_absolute() {
        return value.to_owned();
    }
    match pipeline.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join(value).display().to_string(),
        _ => value.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(text: &str) -> Result<PipelineSpec, ConfigError> {
        parse("pipe.toml", text, Path::new("pipe.toml"), Some("t-pipe"))
    }

    #[test]
    fn a_minimal_pipeline_parses() {
        let s = p("[pipeline]\nscenario = \"field\"\nseed = 3\n[sensors.flow]\nbackend = \"sim\"\n[sensors.gnss]\nbackend = \"sim\"\n").unwrap();
        assert_eq!(s.scenario, "field");
        assert_eq!(s.seed, Some(3));
        assert_eq!(
            s.sensors.iter().map(|s| s.sensor).collect::<Vec<_>>(),
            vec![Source::Gnss, Source::Flow]
        );
        assert!(s.simulated());
        assert_eq!(s.ns.as_str(), "t-pipe");
    }

    #[test]
    fn errors_name_the_line_and_key() {
        let e = p("[pipeline]\nseed = 1\n[sensors.lidar]\nbackend = \"hw\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(3), Some("sensors.lidar")),
            "{e}"
        );
        let e = p("[sensors.gnss]\nbackend = \"usb\"\n").unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(2), Some("sensors.gnss.backend")),
            "{e}"
        );
        let e = p("[sensors.gnss]\ndevice = \"/dev/x\"\n").unwrap_err();
        assert_eq!(e.line, Some(1), "{e}");
        assert!(e.message.contains("missing `backend"), "{e}");
        let e = p("[pipeline]\nduration_s = -1\n[sensors.gnss]\nbackend = \"sim\"\n").unwrap_err();
        assert_eq!(
            e.to_string(),
            "pipe.toml:2: pipeline.duration_s: must be a finite number of seconds > 0 and <= 1e8 (omit it to run until Ctrl-C)"
        );
        // 1e11 s would wrap the u64 end time.
        let e =
            p("[pipeline]\nduration_s = 1e11\n[sensors.gnss]\nbackend = \"sim\"\n").unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
        let e = p("[pipeline]\nseed = 1\nwatchdog_s = nan\n[sensors.gnss]\nbackend = \"sim\"\n")
            .unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(3), Some("pipeline.watchdog_s")),
            "{e}"
        );
        let e =
            p("[pipeline]\nhang_grace_s = -1\n[sensors.gnss]\nbackend = \"sim\"\n").unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
        let s = p("[pipeline]\nwatchdog_s = 0.5\nloop_replays = true\n[sensors.gnss]\nbackend = \"sim\"\n").unwrap();
        assert_eq!(s.watchdog.timeout_s, 0.5);
        assert!(s.loop_replays);
        let e = p("[pipeline]\nscenario = \"nowhere.toml\"\n[sensors.gnss]\nbackend = \"sim\"\n")
            .unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
        let e = p("[pipeline]\nspeed = 1\n").unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(2), Some("pipeline.speed")),
            "{e}"
        );
        let e = p("[pipeline]\n").unwrap_err();
        assert!(e.message.contains("no sensor"), "{e}");
        // Ranges of the sensors' own settings, at their line.
        let e = p("[sensors.flow]\nbackend = \"sim\"\nrate_hz = -5\n").unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref()),
            (Some(3), Some("sensors.flow.rate_hz")),
            "{e}"
        );
        let e = p("[sensors.mag]\nbackend = \"sim\"\nrate_hz = 1000\n").unwrap_err();
        assert_eq!(e.line, Some(3), "{e}");
        let e = p("[sensors.gnss]\nbackend = \"sim\"\nreceiver_latency_ms = -1\n").unwrap_err();
        assert_eq!(e.line, Some(3), "{e}");
        let e = p("[sensors.odom]\nbackend = \"sim\"\nmagnets_per_turn = 0\n").unwrap_err();
        assert_eq!(e.line, Some(3), "{e}");
        let e = p("[sensors.gnss]\nbackend = \"sim\"\n[fusion]\nhorizon_ms = nan\n").unwrap_err();
        assert_eq!(e.line, Some(4), "{e}");
        let e = p("[sensors.gnss]\nbackend = \"sim\"\n[fusion]\nhorizon_ms = 200\n[fusion.mag]\ndeclination = 3\n").unwrap_err();
        assert_eq!(e.line, Some(6), "{e}");
        assert!(e.to_string().contains("declination"), "{e}");
    }

    #[test]
    fn shipped_pipeline_files_parse() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/config/pipelines");
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                load(&path, Some("t-shipped")).unwrap_or_else(|e| panic!("{e}"));
            }
        }
    }
}
