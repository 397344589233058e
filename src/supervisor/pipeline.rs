//! What to run: the built-in demo, or a pipeline file (`agriloc up pipeline.toml`).
//!
//! ```toml
//! [pipeline]
//! scenario = "demo"          # world for sim backends and the crop rows guidance follows
//! seed = 1
//! duration_s = 60            # omit to run until Ctrl-C
//! log = "runs/bench.mcap"    # omit for no log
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
    if let Some(d) = p.duration_s
        && !(d.is_finite() && d > 0.0)
    {
        return Err(invalid(
            file,
            Some(text),
            "pipeline.duration_s",
            "must be > 0 (omit it to run until Ctrl-C)",
        ));
    }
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
        replay: p
            .replay
            .filter(|r| !r.is_empty())
            .map(|r| PathBuf::from(resolve_relative(path, &r))),
    })
}

/// Checks a `[fusion]` table with the core's own configuration type and its range checks.
fn validate_fusion(file: &str, text: &str, table: toml::Table) -> Result<(), ConfigError> {
    let relocate = |key: &str, message: String| {
        let path = format!("fusion.{key}");
        let mut e = invalid(file, Some(text), &path, message);
        if e.line.is_none() {
            e.line = find_key_line(text, "fusion");
        }
        e
    };
    let cfg: agriloc_fusion::FusionConfig =
        agriloc_scenario::config::from_table(table, agriloc_scenario::config::COMMAND_LINE)
            .map_err(|e| relocate(e.field.as_deref().unwrap_or(""), e.message))?;
    cfg.validate()
        .map_err(|e| relocate(e.key, e.message.to_owned()))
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
            "pipe.toml:2: pipeline.duration_s: must be > 0 (omit it to run until Ctrl-C)"
        );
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
