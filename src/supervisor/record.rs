//! A field day in one command: `agriloc up FILE --record DIR` records every producer's capture
//! and the MCAP log into DIR with a manifest; `agriloc up --replay DIR` (or a pipeline file
//! with `[pipeline] replay = "DIR"`) plays all of it back, aligned through the shared t0.
//!
//! ```toml
//! # DIR/manifest.toml
//! [recording]
//! format = 1
//! agriloc_version = "0.1.0"
//! iceoryx2_version = "0.10.0"
//! started_unix_s = 1766048000
//! namespace = "robot"
//! pipeline_file = "/home/robot/robot.toml"
//! scenario = "demo"
//! t0_ns = 123456789000          # the pipeline's t0 (CLOCK_MONOTONIC), also in every capture
//! log = "run.mcap"
//! fusion_config = "run.fusion.toml"
//!
//! [sensors.gnss]
//! backend = "hw"                # what was recorded
//! file = "gnss.cap"
//!
//! [sensors.mag]
//! backend = "sim"
//! file = "mag.cap"
//! calibration = "run.mag-cal.toml"
//!
//! [end]                         # appended when the recording stops
//! t_end_ns = 123464789000
//! duration_s = 8.0
//! ```
//!
//! Nothing recorded is ever overwritten: a DIR that holds a manifest, or any file the recording
//! would write (or a segment of one), is refused before anything starts; the manifest is created
//! (never replaced) once t0 is known and only appended to at the end. A producer the supervisor
//! restarts finds its capture there and writes the next segment (`flow.1.cap`, …; the log:
//! `run.1.mcap`): the manifest names the first, and the replay reads every segment of it.

use std::io::Write;
use std::path::{Path, PathBuf};

use shm_types::{Namespace, Source};

use super::pipeline::{PipelineSpec, Restart, SensorSpec};

pub const MANIFEST: &str = "manifest.toml";
const LOG: &str = "run.mcap";
const FORMAT: i64 = 1;

/// The capture file of `sensor` inside a recording.
fn capture_name(sensor: Source) -> String {
    format!("{}.cap", sensor.name())
}

/// A recording being made.
#[derive(Debug)]
pub struct Recording {
    dir: PathBuf,
    t0_ns: Option<u64>,
}

impl Recording {
    /// Points the pipeline's log and every producer's capture into `dir`; refuses a directory
    /// that already holds a recording (or any file this one would write).
    pub fn begin(dir: &Path, spec: &mut PipelineSpec) -> Result<Self, String> {
        let d = dir.display();
        if dir.join(MANIFEST).exists() {
            return Err(format!(
                "--record {d}: the directory already holds a recording ({MANIFEST}); nothing recorded is ever overwritten: choose a new directory"
            ));
        }
        let mut files = vec![LOG.to_owned()];
        files.extend(spec.sensors.iter().map(|s| capture_name(s.sensor)));
        // Any segment counts: a replay reads every segment of a capture or log as one.
        for f in &files {
            if let Some((_, p)) = shm_types::segment::existing_segments(&dir.join(f)).first() {
                let f = p.file_name().unwrap_or_default().to_string_lossy();
                return Err(format!(
                    "--record {d}: {f} already exists (the directory already holds a recording); nothing recorded is ever overwritten: choose a new directory"
                ));
            }
        }
        for s in &spec.sensors {
            let ok = agriloc_producer_runtime::producer::CAPTURE_BACKENDS
                .iter()
                .find(|(n, _)| *n == s.sensor.name())
                .is_some_and(|(_, b)| b.contains(&s.backend.as_str()));
            if !ok {
                return Err(format!(
                    "--record: {} backend={} cannot capture (it plays a file already: copy that file into the recording instead)",
                    s.sensor.name(),
                    s.backend
                ));
            }
        }
        std::fs::create_dir_all(dir).map_err(|e| format!("--record {d}: cannot create: {e}"))?;
        let dir = dir
            .canonicalize()
            .map_err(|e| format!("--record {d}: {e}"))?;
        spec.log = Some(dir.join(LOG));
        for s in &mut spec.sensors {
            s.settings.push(format!(
                "capture={}",
                dir.join(capture_name(s.sensor)).display()
            ));
        }
        Ok(Self { dir, t0_ns: None })
    }

    /// Writes the manifest once the pipeline's t0 is fixed (before any producer starts).
    pub fn started(&mut self, t0_ns: u64, spec: &PipelineSpec) -> Result<(), String> {
        let mut rec = toml::Table::new();
        rec.insert("format".into(), FORMAT.into());
        rec.insert(
            "agriloc_version".into(),
            env!("CARGO_PKG_VERSION").to_owned().into(),
        );
        rec.insert("iceoryx2_version".into(), "0.10.0".to_owned().into());
        let unix_s = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        rec.insert("started_unix_s".into(), (unix_s as i64).into());
        rec.insert("namespace".into(), spec.ns.as_str().to_owned().into());
        if let Some(f) = &spec.config_file {
            let f = f.canonicalize().unwrap_or_else(|_| f.clone());
            rec.insert("pipeline_file".into(), f.display().to_string().into());
        }
        rec.insert("scenario".into(), spec.scenario.clone().into());
        if let Some(seed) = spec.seed {
            rec.insert("seed".into(), (seed as i64).into());
        }
        rec.insert("t0_ns".into(), (t0_ns as i64).into());
        rec.insert("log".into(), LOG.to_owned().into());
        let fusion = Path::new(LOG).with_extension("fusion.toml");
        if self.dir.join(&fusion).exists() {
            rec.insert("fusion_config".into(), fusion.display().to_string().into());
        }
        let mut sensors = toml::Table::new();
        for s in &spec.sensors {
            let mut t = toml::Table::new();
            t.insert("backend".into(), s.backend.clone().into());
            t.insert("file".into(), capture_name(s.sensor).into());
            if s.sensor == Source::Mag
                && let Some(cal) = self.calibration(s, spec)?
            {
                t.insert("calibration".into(), cal.into());
            }
            sensors.insert(s.sensor.name().into(), t.into());
        }
        let mut doc = toml::Table::new();
        doc.insert("recording".into(), rec.into());
        doc.insert("sensors".into(), sensors.into());
        let text = format!(
            "# An agriloc recording: play it back with `agriloc up --replay {}`.\n{}",
            self.dir.display(),
            toml::to_string(&doc).map_err(|e| format!("manifest: {e}"))?
        );
        let path = self.dir.join(MANIFEST);
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| format!("cannot create {}: {e}", path.display()))?;
        f.write_all(text.as_bytes())
            .map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        self.t0_ns = Some(t0_ns);
        eprintln!("[supervisor] recording into {}", self.dir.display());
        Ok(())
    }

    /// The magnetometer's calibration, kept inside the recording: the one the supervisor fitted
    /// (already there), or a copy of the pipeline's.
    fn calibration(&self, mag: &SensorSpec, spec: &PipelineSpec) -> Result<Option<String>, String> {
        let from_settings = mag
            .settings
            .iter()
            .rev()
            .find_map(|kv| kv.strip_prefix("calibration="))
            .map(PathBuf::from);
        let from_file = spec.config_file.as_ref().and_then(|f| {
            let doc: toml::Table = std::fs::read_to_string(f).ok()?.parse().ok()?;
            let c = doc
                .get("sensors")?
                .get("mag")?
                .get("calibration")?
                .as_str()?;
            Some(f.parent().unwrap_or(Path::new("")).join(c))
        });
        let Some(cal) = from_settings.or(from_file) else {
            return Ok(None);
        };
        if let Ok(rel) = cal
            .canonicalize()
            .unwrap_or_else(|_| cal.clone())
            .strip_prefix(&self.dir)
        {
            return Ok(Some(rel.display().to_string()));
        }
        let name = "mag-calibration.toml";
        let to = self.dir.join(name);
        std::fs::copy(&cal, &to).map_err(|e| {
            format!(
                "--record: cannot copy the magnetometer calibration {} into the recording: {e}",
                cal.display()
            )
        })?;
        Ok(Some(name.to_owned()))
    }

    /// Appends the end of the recording to the manifest.
    pub fn finish(&self, t_end_ns: u64) {
        let Some(t0) = self.t0_ns else { return };
        let path = self.dir.join(MANIFEST);
        let text = format!(
            "\n[end]\nt_end_ns = {t_end_ns}\nduration_s = {:?}\n",
            t_end_ns.saturating_sub(t0) as f64 * 1e-9
        );
        let r = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .and_then(|mut f| f.write_all(text.as_bytes()));
        if let Err(e) = r {
            eprintln!(
                "[supervisor] cannot append the end to {}: {e}",
                path.display()
            );
        }
    }
}

/// What a manifest says, with paths resolved against its directory.
#[derive(Debug, Clone, PartialEq)]
pub struct Manifest {
    pub dir: PathBuf,
    pub scenario: String,
    pub seed: Option<u64>,
    pub t0_ns: u64,
    pub fusion_config: Option<PathBuf>,
    /// sensor → (recorded backend, capture file, magnetometer calibration).
    pub sensors: Vec<(Source, String, PathBuf, Option<PathBuf>)>,
    pub duration_s: Option<f64>,
}

/// Reads `DIR/manifest.toml`; an error names the key at fault.
pub fn load_manifest(dir: &Path) -> Result<Manifest, String> {
    let path = dir.join(MANIFEST);
    let file = path.display().to_string();
    let text = std::fs::read_to_string(&path).map_err(|e| {
        format!(
            "--replay {}: no recording there ({file}: {e})",
            dir.display()
        )
    })?;
    let doc: toml::Table = agriloc_scenario::parse_toml(&file, &text).map_err(|e| e.to_string())?;
    let missing = |key: &str| format!("{file}: {key} is missing or not of the right type");
    let rec = doc
        .get("recording")
        .and_then(|r| r.as_table())
        .ok_or_else(|| missing("[recording]"))?;
    let format = rec.get("format").and_then(|v| v.as_integer());
    if format != Some(FORMAT) {
        return Err(format!(
            "{file}: recording.format = {format:?}: this agriloc reads format {FORMAT}"
        ));
    }
    let t0_ns = rec
        .get("t0_ns")
        .and_then(|v| v.as_integer())
        .ok_or_else(|| missing("recording.t0_ns"))? as u64;
    let scenario = rec
        .get("scenario")
        .and_then(|v| v.as_str())
        .unwrap_or("demo")
        .to_owned();
    let seed = rec
        .get("seed")
        .and_then(|v| v.as_integer())
        .map(|s| s as u64);
    let fusion_config = rec
        .get("fusion_config")
        .and_then(|v| v.as_str())
        .map(|f| dir.join(f));
    let mut sensors = Vec::new();
    if let Some(t) = doc.get("sensors").and_then(|s| s.as_table()) {
        for (name, s) in t {
            let sensor = Source::parse_sensor(name)
                .ok_or_else(|| format!("{file}: sensors.{name}: not a sensor"))?;
            let key = |k: &str| {
                s.get(k)
                    .and_then(|v| v.as_str())
                    .ok_or_else(|| missing(&format!("sensors.{name}.{k}")))
            };
            let cal = s
                .get("calibration")
                .and_then(|v| v.as_str())
                .map(|c| dir.join(c));
            sensors.push((
                sensor,
                key("backend")?.to_owned(),
                dir.join(key("file")?),
                cal,
            ));
        }
    }
    if sensors.is_empty() {
        return Err(format!("{file}: the recording lists no sensor"));
    }
    sensors.sort_by_key(|s| s.0);
    let duration_s = doc
        .get("end")
        .and_then(|e| e.get("duration_s"))
        .and_then(|d| d.as_float());
    Ok(Manifest {
        dir: dir.to_path_buf(),
        scenario,
        seed,
        t0_ns,
        fusion_config,
        sensors,
        duration_s,
    })
}

/// How long after t0 a replay of a finished recording runs: the recording, and a moment for the
/// last samples to reach fusion and the logger.
const REPLAY_TAIL_S: f64 = 1.0;

/// Adds a replay of every recorded sensor that `spec` does not run otherwise (a pipeline file's
/// own `[sensors.<x>]` wins: that sensor runs hw or sim instead).
pub fn add_replays(spec: &mut PipelineSpec, m: &Manifest) {
    for (sensor, _, file, cal) in &m.sensors {
        if spec.sensor(*sensor).is_some() {
            continue;
        }
        let mut settings = vec![
            "backend=replay".to_owned(),
            format!("file={}", file.display()),
        ];
        if let Some(c) = cal {
            settings.push(format!("calibration={}", c.display()));
        }
        spec.sensors.push(SensorSpec {
            sensor: *sensor,
            backend: "replay".into(),
            settings,
        });
    }
    spec.sensors.sort_by_key(|s| s.sensor);
    if spec.duration_s.is_none() {
        spec.duration_s = m.duration_s.map(|d| d + REPLAY_TAIL_S);
    }
}

/// `agriloc up --replay DIR` without a pipeline file: the recording's scenario and fusion
/// configuration, every sensor replayed.
pub fn replay_spec(m: &Manifest, ns: Namespace, log: Option<PathBuf>) -> PipelineSpec {
    let mut spec = PipelineSpec {
        ns,
        scenario: m.scenario.clone(),
        seed: m.seed,
        duration_s: None,
        log,
        status: true,
        guidance: true,
        restart: Restart::OnFailure,
        sensors: Vec::new(),
        // The recorded effective `[fusion]` table (producers find no table of theirs in it).
        config_file: m.fusion_config.clone().filter(|f| f.exists()),
        replay: Some(m.dir.clone()),
        watchdog: super::pipeline::Watchdog::default(),
        loop_replays: false,
    };
    add_replays(&mut spec, m);
    spec
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(dir: &Path) -> PipelineSpec {
        let _ = dir;
        PipelineSpec::demo(
            Namespace::new("t-record").unwrap(),
            "demo",
            Some(3),
            Some(5.0),
            None,
        )
    }

    #[test]
    fn a_recording_is_refused_where_one_exists_and_replays_what_its_manifest_lists() {
        let dir = std::env::temp_dir().join(format!("agriloc-record-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut s = spec(&dir);
        let mut r = Recording::begin(&dir, &mut s).unwrap();
        let dir = dir.canonicalize().unwrap();
        assert_eq!(s.log.as_deref(), Some(dir.join("run.mcap").as_path()));
        assert!(s.sensors.iter().all(|x| {
            x.settings
                .last()
                .unwrap()
                .ends_with(&capture_name(x.sensor))
        }));
        r.started(42_000, &s).unwrap();
        r.finish(8_000_042_000);
        let m = load_manifest(&dir).unwrap();
        assert_eq!(
            (m.t0_ns, m.seed, m.duration_s),
            (42_000, Some(3), Some(8.0))
        );
        assert_eq!(m.sensors.len(), 4);
        assert_eq!(m.sensors[1].2, dir.join("flow.cap"));
        // A second recording into it is refused, and so is one where a capture exists.
        let e = Recording::begin(&dir, &mut spec(&dir)).unwrap_err();
        assert!(e.contains("already holds a recording"), "{e}");
        std::fs::remove_file(dir.join(MANIFEST)).unwrap();
        std::fs::write(dir.join("odom.cap"), "x").unwrap();
        let e = Recording::begin(&dir, &mut spec(&dir)).unwrap_err();
        assert!(e.contains("odom.cap already exists"), "{e}");
        std::fs::remove_file(dir.join("odom.cap")).unwrap();
        std::fs::write(dir.join("flow.2.cap"), "x").unwrap();
        let e = Recording::begin(&dir, &mut spec(&dir)).unwrap_err();
        assert!(e.contains("flow.2.cap already exists"), "{e}");
        // The replay: every sensor from its capture, unless the pipeline runs it otherwise.
        let mut p = spec(&dir);
        p.sensors.retain(|x| x.sensor == Source::Gnss);
        p.duration_s = None;
        add_replays(&mut p, &m);
        let backends: Vec<&str> = p.sensors.iter().map(|x| x.backend.as_str()).collect();
        assert_eq!(backends, ["sim", "replay", "replay", "replay"]);
        assert_eq!(p.duration_s, Some(9.0));
        let e = load_manifest(Path::new("/nonexistent-agriloc")).unwrap_err();
        assert!(e.contains("no recording there"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
