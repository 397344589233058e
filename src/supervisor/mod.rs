//! The launcher / supervisor: `agriloc demo`, `agriloc up`, `agriloc swap`, `agriloc clean`.
//!
//! It spawns every role as a separate OS process (its own executable with a role subcommand),
//! waits for each to report health before going on, restarts children that die (with a
//! backoff), swaps a producer on request while the rest keeps running, stops everything in order
//! on Ctrl-C or after `--duration` (producers first, the logger last so it records every final
//! report), reaps every child, and prints a summary. It owns no data path: it only reads health
//! reports and answers the control service.

pub mod child;
pub mod pipeline;
pub mod record;
pub(crate) mod resume;
pub mod watch;

use std::path::PathBuf;
use std::time::Duration;

use agriloc_consumers::board::{HealthBoard, summary_json, summary_text};
use shm_types::clock::{monotonic_ns, stop_requested};
use shm_types::{ControlRequest, ControlResponse, Ipc, Namespace, Role, Source, copy_str, str_of};

use child::{Child, Output, describe};
use pipeline::{PipelineSpec, Restart, SensorSpec, Watchdog};
use watch::{Event, EventKind, StreamWatch};

/// `agriloc demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Stop after this many seconds of scenario time (default: run until Ctrl-C).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Print the summary as one JSON object on the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Scenario: a built-in name (demo, field, stress, thesis-straight) or a TOML file.
    #[arg(long, default_value = "demo")]
    pub scenario: String,
    /// Seed of the simulated noise (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Service-name prefix (default: $AGRILOC_NS, else "agriloc").
    #[arg(long)]
    pub ns: Option<String>,
    /// MCAP log file (default: runs/<namespace>-<time>.mcap).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Do not write an MCAP log.
    #[arg(long)]
    pub no_log: bool,
    /// No live status view.
    #[arg(long)]
    pub quiet: bool,
    /// Watchdog: a child whose health report (every 0.5 s) or stream is this many seconds late
    /// is reported as hung.
    #[arg(long, default_value_t = pipeline::DEFAULT_WATCHDOG_S)]
    pub watchdog_s: f64,
    /// Watchdog: a hung child that has not recovered after this many more seconds is killed and
    /// restarted.
    #[arg(long, default_value_t = pipeline::DEFAULT_HANG_GRACE_S)]
    pub hang_grace_s: f64,
    /// Start a new run even if the log ends with an interrupted run of this pipeline (which is
    /// otherwise resumed: see README, "Fault tolerance").
    #[arg(long)]
    pub new_run: bool,
}

/// `agriloc up CONFIG`.
#[derive(Debug, Clone, clap::Args)]
pub struct UpArgs {
    /// Pipeline file (see config/pipelines/); optional with --replay.
    #[arg(required_unless_present = "replay")]
    pub config: Option<PathBuf>,
    /// Record the run into DIR (new): every producer's capture, the MCAP log and a manifest.
    #[arg(long, value_name = "DIR", conflicts_with = "replay")]
    pub record: Option<PathBuf>,
    /// Play back a recording made with --record: every recorded sensor the pipeline file does
    /// not run itself, aligned through the shared t0.
    #[arg(long, value_name = "DIR")]
    pub replay: Option<PathBuf>,
    /// MCAP log of this run (overrides the file's `log`; a replay's default: runs/<ns>-<time>.mcap).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Stop after this many seconds (overrides the file's duration_s).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Print the summary as one JSON object on the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Service-name prefix (overrides the file's namespace).
    #[arg(long)]
    pub ns: Option<String>,
    /// No live status view.
    #[arg(long)]
    pub quiet: bool,
    /// Start a new run even if the log ends with an interrupted run of this pipeline (which is
    /// otherwise resumed: see README, "Fault tolerance").
    #[arg(long)]
    pub new_run: bool,
}

/// `agriloc swap SENSOR BACKEND [KEY=VALUE...]`.
#[derive(Debug, Clone, clap::Args)]
pub struct SwapArgs {
    /// gnss, flow, mag or odom.
    pub sensor: String,
    /// hw, sim or replay.
    pub backend: String,
    /// Settings of the new backend, e.g. `file=run.ubx speed=real`.
    #[arg(value_name = "KEY=VALUE")]
    pub settings: Vec<String>,
    /// Namespace of the running pipeline.
    #[arg(long)]
    pub ns: Option<String>,
}

/// `agriloc clean`.
#[derive(Debug, Clone, clap::Args)]
pub struct CleanArgs {
    /// Namespace whose node is used for the clean-up (dead nodes of every namespace go).
    #[arg(long)]
    pub ns: Option<String>,
}

const STARTUP_TIMEOUT: Duration = Duration::from_secs(30);
const STOP_GRACE: Duration = Duration::from_secs(5);
/// Backoff before the first restart of a child that died; it doubles for each further failure
/// within [`QUICK_FAILURE_NS`] of the previous start, up to [`MAX_RESTART_BACKOFF_NS`].
const RESTART_BACKOFF_NS: u64 = 250_000_000;
const MAX_RESTART_BACKOFF_NS: u64 = 8_000_000_000;
const QUICK_FAILURE_NS: u64 = 10_000_000_000;
/// Scenario time 0 is this far after the producers are spawned, so that every sim backend
/// starts on the same grid.
const T0_MARGIN_NS: u64 = 1_000_000_000;

/// `--duration` must be a finite, positive number of seconds up to
/// [`pipeline::MAX_DURATION_S`]: NaN or a negative value would start the pipeline and stop it at
/// once with a success status, and a huge one would wrap the end time.
fn check_duration(duration_s: Option<f64>) -> Result<(), String> {
    match duration_s {
        Some(d) => pipeline::check_duration_s(d).map_err(|m| format!("--duration {d}: {m}")),
        None => Ok(()),
    }
}

pub fn demo(args: &DemoArgs) -> Result<(), String> {
    check_duration(args.duration)?;
    let watchdog = Watchdog {
        timeout_s: args.watchdog_s,
        grace_s: args.hang_grace_s,
    };
    watchdog
        .check()
        .map_err(|(key, m)| format!("--{}: {m}", key.replace('_', "-")))?;
    let ns = Namespace::resolve(args.ns.as_deref())?;
    let log = if args.no_log {
        None
    } else {
        Some(args.log.clone().unwrap_or_else(|| default_log(&ns)))
    };
    let mut spec = PipelineSpec::demo(ns, &args.scenario, args.seed, args.duration, log);
    spec.watchdog = watchdog;
    // Fail fast on a bad scenario, before any process starts; leave out the sensors it disables
    // (thesis-straight has no wheel odometer, as in the study).
    let scenario = agriloc_scenario::Scenario::load(&spec.scenario).map_err(|e| e.to_string())?;
    spec.sensors.retain(|s| match s.sensor {
        Source::Gnss => scenario.gnss.enabled,
        Source::Flow => scenario.flow.enabled,
        Source::Mag => scenario.mag.enabled,
        Source::Odom => scenario.odom.enabled,
        _ => true,
    });
    let mut sup = Supervisor::new(spec, args.json, args.quiet)?;
    sup.new_run = args.new_run;
    sup.run()
}

pub fn up(args: &UpArgs) -> Result<(), String> {
    check_duration(args.duration)?;
    let mut spec = match &args.config {
        Some(c) => pipeline::load(c, args.ns.as_deref()).map_err(|e| e.to_string())?,
        None => {
            let dir = args
                .replay
                .as_deref()
                .ok_or("agriloc up needs FILE or --replay DIR")?;
            let m = record::load_manifest(dir)?;
            let ns = Namespace::resolve(args.ns.as_deref())?;
            let log = Some(args.log.clone().unwrap_or_else(|| default_log(&ns)));
            record::replay_spec(&m, ns, log)
        }
    };
    if let Some(dir) = args.replay.clone().or(spec.replay.clone())
        && args.config.is_some()
    {
        record::add_replays(&mut spec, &record::load_manifest(&dir)?);
    }
    if let Some(log) = &args.log {
        spec.log = Some(log.clone());
    }
    if args.duration.is_some() {
        spec.duration_s = args.duration;
    }
    // Devices and files last, still before any process starts.
    pipeline::check_devices(&spec).map_err(|e| e.to_string())?;
    let recording = match &args.record {
        Some(dir) => Some(record::Recording::begin(dir, &mut spec)?),
        None => None,
    };
    let mut sup = Supervisor::new(spec, args.json, args.quiet)?;
    sup.recording = recording;
    sup.new_run = args.new_run;
    sup.run()
}

pub fn swap(args: &SwapArgs) -> Result<(), String> {
    let sensor = Source::parse_sensor(&args.sensor).ok_or_else(|| {
        format!(
            "unknown sensor {:?}: expected gnss, flow, mag or odom",
            args.sensor
        )
    })?;
    if !matches!(args.backend.as_str(), "hw" | "sim" | "replay") {
        return Err(format!(
            "unknown backend {:?}: expected hw, sim or replay",
            args.backend
        ));
    }
    let mut settings = vec![format!("backend={}", args.backend)];
    settings.extend(args.settings.iter().cloned());
    // Validate here too, so a typo is reported before the running producer is touched.
    let table =
        agriloc_producer_runtime::settings::parse_pairs(&settings).map_err(|e| e.to_string())?;
    crate::sensors::check_devices(sensor, &table).map_err(|e| e.to_string())?;
    crate::sensors::validate_settings(sensor, table).map_err(|e| e.to_string())?;
    let ns = Namespace::resolve(args.ns.as_deref())?;
    let ipc = Ipc::open(&ns, Role::Supervisor).map_err(|e| e.to_string())?;
    let client = ipc.control_client().map_err(|e| e.to_string())?;
    let mut req = ControlRequest {
        op: ControlRequest::OP_SWAP,
        sensor: sensor as u32,
        args: [0; 1024],
    };
    let joined = settings.join("\n");
    if joined.len() >= req.args.len() {
        return Err("settings too long for one control request (1023 bytes)".into());
    }
    copy_str(&mut req.args, &joined);
    let resp = client
        .request(&req, Duration::from_secs(40))
        .map_err(|e| e.to_string())?;
    let msg = str_of(&resp.message).to_owned();
    if resp.ok == 1 {
        println!("{msg}");
        Ok(())
    } else {
        Err(msg)
    }
}

pub fn clean(args: &CleanArgs) -> Result<(), String> {
    let ns = Namespace::resolve(args.ns.as_deref())?;
    let ipc = Ipc::open(&ns, Role::Supervisor).map_err(|e| e.to_string())?;
    let r = ipc.clean_all_dead_nodes().map_err(|e| e.to_string())?;
    println!(
        "removed the resources of {} dead node(s); {} live node(s) left alone; {} node(s) could not be removed{}",
        r.removed,
        r.alive,
        r.left.len(),
        if r.left.is_empty() { "" } else { ":" }
    );
    for n in &r.left {
        println!(
            "  node {} ({}, pid {}): {}",
            n.id,
            n.name.as_deref().unwrap_or("name unreadable"),
            n.pid.map_or_else(|| "?".to_owned(), |p| p.to_string()),
            n.reason
        );
    }
    Ok(())
}

fn default_log(ns: &Namespace) -> PathBuf {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    PathBuf::from(format!("runs/{}-{secs}.mcap", ns.as_str()))
}

struct Managed {
    role: Role,
    child: Child,
    /// What to spawn again on a restart.
    args: Vec<String>,
    output: Output,
    restarts: u32,
    /// When to restart after an unexpected exit.
    restart_at_ns: Option<u64>,
    last_exit: Option<String>,
    /// When the current process was spawned.
    started_ns: u64,
    /// Failures in a row, each within [`QUICK_FAILURE_NS`] of its start (sets the backoff).
    quick_failures: u32,
    /// Since when and why the watchdog considers it hung.
    hung: Option<(u64, String)>,
    /// The watchdog killed it (its exit is not a crash of its own).
    killed_by_watchdog: bool,
    /// A replay that played its file to the end (exit 0) and was not restarted.
    finished: bool,
}

impl Managed {
    fn new(role: Role, child: Child, args: Vec<String>, output: Output) -> Self {
        Self {
            role,
            child,
            args,
            output,
            restarts: 0,
            restart_at_ns: None,
            last_exit: None,
            started_ns: monotonic_ns(),
            quick_failures: 0,
            hung: None,
            killed_by_watchdog: false,
            finished: false,
        }
    }
}

struct Supervisor {
    spec: PipelineSpec,
    json: bool,
    quiet: bool,
    exe: PathBuf,
    /// Owns the node every port above lives on.
    _ipc: Ipc,
    watch: HealthBoard,
    server: Option<shm_types::ControlServer>,
    health: shm_types::HealthReporter,
    swaps: u64,
    children: Vec<Managed>,
    t0_ns: u64,
    events: Vec<Event>,
    /// Every data stream, read for the watchdog and the summary's time gaps.
    streams: StreamWatch,
    /// Children the watchdog found hung (role, pid, what), for the summary.
    hangs: Vec<serde_json::Value>,
    /// The effective `[fusion]` table (pipeline file + simulated site), as given to fusion and
    /// recorded in the log.
    fusion_config_file: PathBuf,
    fusion_config_text: String,
    /// The files this supervisor wrote for its run (fusion configuration, magnetometer
    /// calibration): see [`Supervisor::new_run_file`].
    run_files: Vec<PathBuf>,
    /// `up --record DIR`: told t0 and the end.
    recording: Option<record::Recording>,
    /// `--new-run`: never resume the log's interrupted run.
    new_run: bool,
    /// The interrupted run this supervisor resumes (its time base, fusion's state).
    resumed: Option<resume::Resumable>,
}

impl Supervisor {
    fn new(spec: PipelineSpec, json: bool, quiet: bool) -> Result<Self, String> {
        let exe =
            std::env::current_exe().map_err(|e| format!("cannot find my own executable: {e}"))?;
        let ipc = Ipc::open(&spec.ns, Role::Supervisor).map_err(|e| e.to_string())?;
        let cleaned = ipc.cleanup_dead_nodes();
        if cleaned > 0 {
            eprintln!(
                "[supervisor] removed the resources of {cleaned} dead node(s) left by a crash"
            );
        }
        // The control service admits one server: it is the interlock against a second
        // supervisor in this namespace, so it is claimed before anything else.
        let server = ipc.control_server().map_err(|e| match e {
            shm_types::IpcError::PublisherExists { .. } => format!(
                "another agriloc supervisor is running in namespace '{}' (use --ns to start a second pipeline)",
                spec.ns
            ),
            e => e.to_string(),
        })?;
        let watch = HealthBoard::new(&ipc)?;
        let streams = StreamWatch::new(&ipc).map_err(|e| e.to_string())?;
        let health = shm_types::HealthReporter::new(&ipc, shm_types::Backend::Derived)
            .map_err(|e| e.to_string())?;
        Ok(Self {
            spec,
            json,
            quiet,
            exe,
            _ipc: ipc,
            watch,
            server: Some(server),
            health,
            swaps: 0,
            children: Vec::new(),
            t0_ns: 0,
            events: Vec::new(),
            streams,
            hangs: Vec::new(),
            fusion_config_file: PathBuf::new(),
            fusion_config_text: String::new(),
            run_files: Vec::new(),
            recording: None,
            new_run: false,
            resumed: None,
        })
    }

    fn common(&self) -> Vec<String> {
        vec!["--ns".into(), self.spec.ns.as_str().into()]
    }

    fn sim_args(&self) -> Vec<String> {
        let mut a = self.common();
        a.extend([
            "--scenario".into(),
            self.spec.scenario.clone(),
            "--t0-ns".into(),
            self.t0_ns.to_string(),
        ]);
        if let Some(s) = self.spec.seed {
            a.extend(["--seed".into(), s.to_string()]);
        }
        a
    }

    fn producer_args(&self, s: &SensorSpec) -> Vec<String> {
        let mut a = vec!["producer".into(), s.sensor.name().into()];
        a.extend(self.sim_args());
        if let Some(f) = &self.spec.config_file {
            a.extend(["--config".into(), f.display().to_string()]);
        }
        a.extend(s.settings.iter().cloned());
        a
    }

    fn spawn(&mut self, role: Role, args: Vec<String>, output: Output) -> Result<(), String> {
        let child = Child::spawn(&self.exe, role.name(), &args, output)
            .map_err(|e| format!("cannot start {role}: {e}"))?;
        self.children.push(Managed::new(role, child, args, output));
        Ok(())
    }

    fn event(&mut self, role: Option<Role>, kind: EventKind, text: String) {
        self.events.push(Event {
            t_ns: monotonic_ns(),
            role,
            kind,
            text,
        });
    }

    /// Waits until every listed role reported health from its current process.
    fn wait_ready(&mut self, roles: &[Role]) -> Result<(), String> {
        let deadline = monotonic_ns() + STARTUP_TIMEOUT.as_nanos() as u64;
        loop {
            self.watch.poll();
            self.streams.poll(monotonic_ns());
            let mut pending = Vec::new();
            for m in self.children.iter_mut().filter(|m| roles.contains(&m.role)) {
                if let Some(st) = m.child.poll_exit() {
                    let line = m.child.last_line();
                    return Err(format!(
                        "{} exited during start-up ({}): {line}",
                        m.role,
                        describe(st)
                    ));
                }
                if self
                    .watch
                    .get(m.role)
                    .is_none_or(|e| e.report.pid != m.child.pid())
                {
                    pending.push(m.role.name());
                }
            }
            if pending.is_empty() {
                return Ok(());
            }
            if stop_requested() {
                return Err("interrupted during start-up".into());
            }
            if monotonic_ns() > deadline {
                return Err(format!(
                    "no health report within {} s from: {}",
                    STARTUP_TIMEOUT.as_secs(),
                    pending.join(", ")
                ));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn run(mut self) -> Result<(), String> {
        let server = self.server.take().ok_or("the control server is gone")?;
        // The interrupted run this one resumes, if the log ends with one: decided before anything
        // starts (its time base goes to the producers, fusion's state to the keeper).
        self.fusion_config_text = self.fusion_config()?;
        self.resume_previous_run()?;
        // Holds fusion's state while fusion is down, so a restarted fusion resumes (warm start);
        // seeded with the interrupted run's newest state, so the new fusion resumes from it.
        let seed = self.resumed.as_ref().and_then(|r| r.state);
        let _state_keeper = agriloc_fusion_node::warm::StateKeeper::spawn(&self.spec.ns, seed)?;
        let started = self.start();
        let outcome = match started {
            Ok(()) => self.supervise(&server),
            Err(e) => Err(e),
        };
        self.shutdown();
        if let Some(r) = &self.recording {
            r.finish(monotonic_ns());
        }
        self.remove_temp_files();
        self.report(outcome.as_ref().err())?;
        outcome
    }

    /// Without a log, the run's files (fusion configuration, magnetometer calibration) live in
    /// the temporary directory: removed once every child is gone. With a log they stay beside
    /// it, as part of the record.
    fn remove_temp_files(&mut self) {
        if self.spec.log.is_some() {
            return;
        }
        for path in std::mem::take(&mut self.run_files) {
            if path.exists()
                && let Err(e) = std::fs::remove_file(&path)
            {
                eprintln!("[supervisor] cannot remove {}: {e}", path.display());
            }
        }
    }

    fn start(&mut self) -> Result<(), String> {
        let sc = self.spec.scenario.clone();
        if let Some(dir) = self
            .spec
            .log
            .as_ref()
            .and_then(|l| l.parent())
            .filter(|d| !d.as_os_str().is_empty())
        {
            std::fs::create_dir_all(dir)
                .map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
        }
        self.write_fusion_config()?;
        // Consumers first, so the logger records the pipeline from its first sample.
        if let Some(log) = self.spec.log.clone() {
            if let Some(dir) = log.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir)
                    .map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
            }
            let mut a = vec!["logger".into()];
            a.extend(self.common());
            a.extend([
                "--scenario".into(),
                sc.clone(),
                "--out".into(),
                log.display().to_string(),
            ]);
            a.extend([
                "--meta".into(),
                format!("{}={}", resume::META_FUSION_CONFIG, self.fusion_config_text),
                "--meta".into(),
                format!(
                    "{}={}",
                    resume::META_SEED,
                    resume::seed_text(self.spec.seed)
                ),
            ]);
            if let Some(b) = resume::boot_id() {
                a.extend(["--meta".into(), format!("{}={b}", resume::META_BOOT_ID)]);
            }
            // A resumed run's segments continue its run id: replay and `log` read them as one.
            if let Some(r) = &self.resumed {
                a.extend(["--run-id".into(), r.run_id.clone()]);
            }
            self.spawn(Role::Logger, a, Output::Prefixed)?;
            // Computed while the logger starts (a resumed run's gap without sensors is short).
            self.calibrate_sim_mag()?;
            // Its first health report comes after it subscribed to every service: only then
            // may anything publish, or the log would miss the first samples. A resumed run's
            // logger takes every service's history (≥ 4 s) like a restarted logger, so the rest
            // need not wait for it: the sensors' silence since the supervisor died is short.
            if self.resumed.is_none() {
                self.wait_ready(&[Role::Logger])?;
            }
        } else {
            self.calibrate_sim_mag()?;
        }
        if self.spec.status {
            // Always runs: it also evaluates the pose against ground truth for the summary.
            let mut a = vec!["status".into()];
            a.extend(self.common());
            a.extend(["--scenario".into(), sc.clone()]);
            // --quiet: it still evaluates and reports, but draws nothing.
            if self.quiet {
                a.push("--quiet".into());
            }
            self.spawn(Role::Status, a, Output::Inherit)?;
        }
        if self.spec.guidance {
            let mut a = vec!["guidance".into()];
            a.extend(self.common());
            a.extend(["--scenario".into(), sc.clone()]);
            self.spawn(Role::Guidance, a, Output::Prefixed)?;
        }
        let mut a = vec!["fusion".into()];
        a.extend(self.common());
        a.extend([
            "--config".into(),
            self.fusion_config_file.display().to_string(),
        ]);
        self.spawn(Role::Fusion, a, Output::Prefixed)?;
        // A new run's producers start once fusion is ready, so it receives their first
        // samples. A resumed run's sensors have been silent since its supervisor died: every
        // moment until they publish again is predicted blind by the warm-started fusion, which
        // asks for the streams' history and so fuses what they publish before it subscribed.
        if self.resumed.is_none() {
            let early: Vec<Role> = self.children.iter().map(|m| m.role).collect();
            self.wait_ready(&early)?;
        }
        // A resumed run keeps its time base: the simulated producers and truth resume at the
        // current scenario time, as after a producer restart.
        self.t0_ns = match &self.resumed {
            Some(r) => r.t0_ns,
            None => monotonic_ns() + T0_MARGIN_NS,
        };
        if let Some(r) = &mut self.recording {
            r.started(self.t0_ns, &self.spec)?;
        }
        if self.spec.simulated() {
            let mut a = vec!["producer".into(), "truth".into()];
            a.extend(self.sim_args());
            self.spawn(Role::Truth, a, Output::Prefixed)?;
        }
        for s in self.spec.sensors.clone() {
            let role = Role::of_sensor(s.sensor).unwrap_or(Role::Gnss);
            let a = self.producer_args(&s);
            self.spawn(role, a, Output::Prefixed)?;
        }
        let all: Vec<Role> = self.children.iter().map(|m| m.role).collect();
        self.wait_ready(&all)?;
        eprintln!(
            "[supervisor] pipeline '{}' up: {} processes, scenario {}",
            self.spec.ns,
            self.children.len(),
            self.spec.scenario
        );
        Ok(())
    }

    /// The effective fusion configuration: the pipeline file's `[fusion]` table, plus — in
    /// a simulated run — the simulated site as a real robot's configuration would state it
    /// (magnetic declination, antenna lever arm, flow-sensor position, wheel offset) wherever the
    /// file does not set them. Fusion loads it from the file [`Self::write_fusion_config`]
    /// writes; the logger records its text, so a replay of the log runs the core with exactly
    /// this configuration.
    fn fusion_config(&self) -> Result<String, String> {
        let mut fusion: toml::Table = self
            .spec
            .config_file
            .as_ref()
            .and_then(|f| std::fs::read_to_string(f).ok())
            .and_then(|t| t.parse::<toml::Table>().ok())
            .and_then(|d| d.get("fusion").and_then(|f| f.as_table()).cloned())
            .unwrap_or_default();
        if self.spec.simulated() {
            let sc =
                agriloc_scenario::Scenario::load(&self.spec.scenario).map_err(|e| e.to_string())?;
            let site = site_settings(&sc);
            let site = agriloc_scenario::config::parse_pairs(&site).map_err(|e| e.to_string())?;
            // The file wins where it states a value.
            let mut merged = site;
            agriloc_scenario::config::merge(&mut merged, fusion);
            fusion = merged;
        }
        // The delayed horizon covers the receiver's worst delay (latency + sending + closing an
        // epoch without EOE) unless the file sets it: a function of the configuration, written
        // into the recorded configuration, so a replay runs with the same horizon.
        if !fusion.contains_key("horizon_ms")
            && let Some(gnss) = self.gnss_settings()?
        {
            let h = agriloc_fusion::FusionConfig::horizon_ms_for_delay(gnss.worst_delay_ms());
            fusion.insert("horizon_ms".into(), toml::Value::Integer(i64::from(h)));
        }
        let mut doc = toml::Table::new();
        doc.insert("fusion".into(), toml::Value::Table(fusion));
        toml::to_string(&doc).map_err(|e| format!("fusion configuration: {e}"))
    }

    /// Writes [`Self::fusion_config`]'s text (computed in [`Self::run`]) for fusion to load.
    fn write_fusion_config(&mut self) -> Result<(), String> {
        let path = self.new_run_file("fusion.toml");
        write_new_file(&path, &self.fusion_config_text)?;
        self.fusion_config_file = path;
        Ok(())
    }

    /// Decides whether this supervisor resumes the run its log ends with (see [`resume`]), says
    /// so in one line and as an event, and refuses a resumed run that is already past its
    /// `--duration`.
    fn resume_previous_run(&mut self) -> Result<(), String> {
        let Some(log) = self.spec.log.clone() else {
            return Ok(());
        };
        let boot = resume::boot_id();
        let id = resume::RunIdentity {
            namespace: self.spec.ns.as_str(),
            scenario: &self.spec.scenario,
            seed: self.spec.seed,
            fusion_config: &self.fusion_config_text,
            boot_id: boot.as_deref(),
        };
        let now = monotonic_ns();
        let r = match resume::examine(&log, &id, now) {
            resume::Previous::Nothing => return Ok(()),
            resume::Previous::NewRun(why) => {
                eprintln!(
                    "[supervisor] {} holds an earlier run, not resumed ({why}): a new run in new segments",
                    log.display()
                );
                return Ok(());
            }
            resume::Previous::Resume(_) if self.new_run => {
                eprintln!(
                    "[supervisor] {} ends with an interrupted run: not resumed (--new-run), a new run in new segments",
                    log.display()
                );
                return Ok(());
            }
            resume::Previous::Resume(r) => *r,
        };
        let scenario_s = now.saturating_sub(r.t0_ns) as f64 * 1e-9;
        if let Some(d) = self.spec.duration_s
            && scenario_s >= d
        {
            return Err(format!(
                "{} ends with an interrupted run already past its end (scenario time {scenario_s:.1} s, --duration {d} s): nothing to resume (--new-run starts a new run)",
                log.display()
            ));
        }
        let state = match &r.state {
            None => "no fusion state logged: fusion starts cold".to_owned(),
            Some(s) => {
                let age_ns = now.saturating_sub(s.header.t_meas_ns);
                let verdict = match self.fusion_config_hash() {
                    Ok(hash) => {
                        let d = agriloc_fusion_node::warm::judge(s, hash, now);
                        if d.resume.is_some() {
                            "warm start".to_owned()
                        } else {
                            d.reason
                        }
                    }
                    Err(e) => format!("cold start: {e}"),
                };
                format!(
                    "fusion state of pid {} age {} ms ({verdict})",
                    s.origin_pid,
                    age_ns / 1_000_000
                )
            }
        };
        let msg = format!(
            "resuming run of {}: previous supervisor (pid {}) gone, t0 {} ns (scenario time {scenario_s:.2} s, newest record {} ms old), {state}",
            log.display(),
            r.previous_pid,
            r.t0_ns,
            now.saturating_sub(r.newest_record_ns) / 1_000_000
        );
        eprintln!("[supervisor] {msg}");
        self.event(Some(Role::Supervisor), EventKind::Resume, msg);
        self.resumed = Some(r);
        Ok(())
    }

    /// The hash fusion will compute of the configuration it loads (the warm-start rule: a state
    /// of another configuration is refused).
    fn fusion_config_hash(&self) -> Result<u64, String> {
        let cfg = agriloc_fusion_node::config::fusion_config(
            "the effective fusion configuration",
            Some(&self.fusion_config_text),
            toml::Table::new(),
        )
        .map_err(|e| e.to_string())?;
        Ok(agriloc_fusion_node::warm::config_hash(&cfg))
    }

    /// The GNSS producer's settings as it will read them (the file's `[sensors.gnss]` table,
    /// then the command line's `key=value`), if the pipeline runs one.
    fn gnss_settings(&self) -> Result<Option<agriloc_gnss::GnssSettings>, String> {
        let Some(spec) = self.spec.sensors.iter().find(|s| s.sensor == Source::Gnss) else {
            return Ok(None);
        };
        let mut table = self
            .spec
            .config_file
            .as_ref()
            .and_then(|f| std::fs::read_to_string(f).ok())
            .and_then(|t| t.parse::<toml::Table>().ok())
            .and_then(|d| d.get("sensors")?.get("gnss")?.as_table().cloned())
            .unwrap_or_default();
        let over =
            agriloc_scenario::config::parse_pairs(&spec.settings).map_err(|e| e.to_string())?;
        agriloc_scenario::config::merge(&mut table, over);
        agriloc_scenario::config::from_table(table, agriloc_scenario::config::COMMAND_LINE)
            .map(Some)
            .map_err(|e| format!("sensors.gnss: {e}"))
    }

    /// A new file of this run: next to the log, else in the temporary directory. A file that
    /// exists is never overwritten: a supervisor restarted on the same log (or a second run
    /// into it) writes the next segment (`run.fusion.1.toml`, …), as the logger does.
    fn new_run_file(&mut self, suffix: &str) -> PathBuf {
        let path = match &self.spec.log {
            Some(log) => {
                let base = log.with_extension(suffix);
                let next = shm_types::segment::existing_segments(&base)
                    .last()
                    .map_or(0, |(k, _)| k + 1);
                shm_types::segment::segment_path(&base, next)
            }
            None => std::env::temp_dir().join(format!(
                "agriloc-{}-{}-{suffix}",
                self.spec.ns,
                std::process::id()
            )),
        };
        self.run_files.push(path.clone());
        path
    }

    /// A simulated magnetometer goes through the calibration path like a real one: fit hard and
    /// soft iron to a simulated free-rotation capture of the same distorted chip, then start the
    /// producer with that calibration file (unless the pipeline names one).
    fn calibrate_sim_mag(&mut self) -> Result<(), String> {
        let Some(i) = self
            .spec
            .sensors
            .iter()
            .position(|s| s.sensor == Source::Mag && s.backend == "sim")
        else {
            return Ok(());
        };
        let named_in_file = self.spec.config_file.as_ref().is_some_and(|f| {
            std::fs::read_to_string(f)
                .ok()
                .and_then(|t| t.parse::<toml::Table>().ok())
                .and_then(|d| d.get("sensors")?.get("mag")?.get("calibration").cloned())
                .is_some()
        });
        if named_in_file
            || self.spec.sensors[i]
                .settings
                .iter()
                .any(|kv| kv.starts_with("calibration="))
        {
            return Ok(());
        }
        let scenario =
            agriloc_scenario::Scenario::load(&self.spec.scenario).map_err(|e| e.to_string())?;
        let ctx = agriloc_producer_runtime::SimContext::new(scenario, self.spec.seed, 0);
        let path = self.new_run_file("mag-cal.toml");
        let report = agriloc_hmc5883l::calibrate_sim(&ctx, &path)
            .map_err(|e| format!("magnetometer calibration: {e}"))?;
        eprintln!(
            "[supervisor] magnetometer calibrated on a simulated rotation capture: heading error {:.2}° → {:.2}° (mean, level turn); {}",
            report.check.heading_err_before_deg,
            report.check.heading_err_after_deg,
            path.display()
        );
        self.event(
            Some(Role::Mag),
            EventKind::Info,
            format!("mag calibration {}", path.display()),
        );
        self.spec.sensors[i]
            .settings
            .push(format!("calibration={}", path.display()));
        Ok(())
    }

    fn supervise(&mut self, server: &shm_types::ControlServer) -> Result<(), String> {
        // Bounded by validation (MAX_DURATION_S); saturating all the same.
        let end_ns = self
            .spec
            .duration_s
            .map(|d| self.t0_ns.saturating_add((d * 1e9) as u64));
        loop {
            if stop_requested() {
                eprintln!("[supervisor] stop requested");
                return Ok(());
            }
            let now = monotonic_ns();
            if end_ns.is_some_and(|e| now >= e) {
                return Ok(());
            }
            self.watch.poll();
            self.streams.poll(now);
            self.check_children(now);
            self.check_hangs(now);
            if self.health.is_due(now) {
                self.fill_health();
                self.health.publish_now(now);
            }
            // A swap takes seconds; the client waits for the answer.
            let _ = server.poll(|req| self.handle_request(req));
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn fill_health(&mut self) {
        let running = self
            .children
            .iter_mut()
            .map(|m| m.child.poll_exit().is_none())
            .filter(|r| *r)
            .count();
        let restarts: u32 = self.children.iter().map(|m| m.restarts).sum();
        let waiting = self
            .children
            .iter()
            .filter(|m| m.restart_at_ns.is_some())
            .count();
        self.health
            .set_counter("children", self.children.len() as i64);
        self.health.set_counter("running", running as i64);
        self.health.set_counter("restarts", restarts as i64);
        self.health.set_counter("waiting_restart", waiting as i64);
        self.health.set_counter("swaps", self.swaps as i64);
        // The run's time base, in the log with every report: a successor resumes from it.
        if self.t0_ns > 0 {
            self.health.set_counter(
                resume::COUNTER_T0,
                i64::try_from(self.t0_ns).unwrap_or(i64::MAX),
            );
        }
        if let Some(e) = self.events.last() {
            self.health.set_message(&e.text);
        }
        let hung = self.children.iter().filter(|m| m.hung.is_some()).count();
        self.health.set_counter("hung", hung as i64);
        self.health
            .set_counter("hangs_detected", self.hangs.len() as i64);
        let finished = self.children.iter().filter(|m| m.finished).count();
        self.health.set_counter("replays_finished", finished as i64);
        self.health.set_state(if waiting > 0 || hung > 0 {
            shm_types::Health::STATE_DEGRADED
        } else {
            shm_types::Health::STATE_RUNNING
        });
    }

    fn handle_request(&mut self, req: &ControlRequest) -> ControlResponse {
        let mut resp = ControlResponse {
            ok: 0,
            pid: 0,
            message: [0; 256],
        };
        let result = match req.op {
            ControlRequest::OP_SWAP => self.swap(req),
            ControlRequest::OP_PING => Ok((
                0,
                format!(
                    "supervisor of '{}' with {} processes",
                    self.spec.ns,
                    self.children.len()
                ),
            )),
            op => Err(format!("unknown control operation {op}")),
        };
        match result {
            Ok((pid, msg)) => {
                resp.ok = 1;
                resp.pid = pid;
                copy_str(&mut resp.message, &msg);
            }
            Err(msg) => copy_str(&mut resp.message, &msg),
        }
        resp
    }

    /// Replaces one producer: stop and reap the old one, start the new backend on the same
    /// service (the one-publisher interlock guarantees they never publish together), wait for
    /// its first health report. If the new one fails, the old backend is started again.
    fn swap(&mut self, req: &ControlRequest) -> Result<(u32, String), String> {
        let sensor = u8::try_from(req.sensor)
            .ok()
            .and_then(Source::from_u8)
            .filter(|s| s.sensor_index().is_some())
            .ok_or_else(|| format!("unknown sensor id {}", req.sensor))?;
        let role = Role::of_sensor(sensor).ok_or("not a sensor")?;
        let settings: Vec<String> = str_of(&req.args).lines().map(str::to_owned).collect();
        let backend = settings
            .iter()
            .find_map(|kv| kv.strip_prefix("backend="))
            .unwrap_or("sim")
            .to_owned();
        let new_spec = SensorSpec {
            sensor,
            backend: backend.clone(),
            settings,
        };
        let old_spec = self.spec.sensor(sensor).cloned();
        if let Some(i) = self.children.iter().position(|m| m.role == role) {
            let mut m = self.children.remove(i);
            let st = m.child.stop(STOP_GRACE);
            eprintln!(
                "[supervisor] swap: stopped {} (pid {}, {})",
                role,
                m.child.pid(),
                describe(st)
            );
        }
        let start = |sup: &mut Self, spec: &SensorSpec| -> Result<u32, String> {
            let args = sup.producer_args(spec);
            sup.spawn(role, args, Output::Prefixed)?;
            sup.wait_ready(&[role]).inspect_err(|_e| {
                if let Some(i) = sup.children.iter().position(|m| m.role == role) {
                    let mut m = sup.children.remove(i);
                    m.child.stop(STOP_GRACE);
                }
            })?;
            Ok(sup
                .children
                .iter()
                .find(|m| m.role == role)
                .map_or(0, |m| m.child.pid()))
        };
        match start(self, &new_spec) {
            Ok(pid) => {
                self.spec.sensors.retain(|s| s.sensor != sensor);
                self.spec.sensors.push(new_spec);
                self.spec.sensors.sort_by_key(|s| s.sensor);
                let msg = format!("{} now runs backend {backend} (pid {pid})", sensor.name());
                eprintln!("[supervisor] swap: {msg}");
                self.event(Some(role), EventKind::Swap, msg.clone());
                self.swaps += 1;
                Ok((pid, msg))
            }
            Err(e) => {
                let mut msg = format!("the new {} backend {backend} failed: {e}", sensor.name());
                if let Some(old) = old_spec {
                    match start(self, &old) {
                        Ok(pid) => {
                            msg.push_str(&format!("; restored backend {} (pid {pid})", old.backend))
                        }
                        Err(e2) => msg.push_str(&format!(
                            "; restoring backend {} failed too: {e2}",
                            old.backend
                        )),
                    }
                }
                eprintln!("[supervisor] swap: {msg}");
                Err(msg)
            }
        }
    }

    fn check_children(&mut self, now: u64) {
        let restart = self.spec.restart == Restart::OnFailure;
        let mut exited = false;
        for i in 0..self.children.len() {
            let m = &mut self.children[i];
            if let Some(at) = m.restart_at_ns {
                if now >= at {
                    match Child::spawn(&self.exe, m.role.name(), &m.args, m.output) {
                        Ok(c) => {
                            m.child = c;
                            m.restarts += 1;
                            m.restart_at_ns = None;
                            m.started_ns = now;
                            m.hung = None;
                            m.killed_by_watchdog = false;
                            let msg = format!(
                                "restarted {} (pid {}, restart #{})",
                                m.role,
                                m.child.pid(),
                                m.restarts
                            );
                            eprintln!("[supervisor] {msg}");
                            let role = m.role;
                            self.event(Some(role), EventKind::Restart, msg);
                        }
                        Err(e) => {
                            m.restart_at_ns = Some(now + MAX_RESTART_BACKOFF_NS);
                            eprintln!("[supervisor] cannot restart {}: {e}", m.role);
                        }
                    }
                }
                continue;
            }
            if m.finished {
                continue;
            }
            if let Some(st) = m.child.poll_exit() {
                exited = true;
                let mut what = format!(
                    "{} (pid {}) exited: {}; {}",
                    m.role,
                    m.child.pid(),
                    describe(st),
                    m.child.last_line()
                );
                if m.killed_by_watchdog {
                    what = format!("{} (pid {}) killed by the watchdog", m.role, m.child.pid());
                }
                m.last_exit = Some(describe(st));
                let role = m.role;
                let is_replay = self
                    .spec
                    .sensors
                    .iter()
                    .any(|s| Role::of_sensor(s.sensor) == Some(role) && s.backend == "replay");
                let failed = !st.success() || m.killed_by_watchdog;
                if restart && (failed || (is_replay && self.spec.loop_replays)) {
                    m.quick_failures = if now.saturating_sub(m.started_ns) < QUICK_FAILURE_NS {
                        m.quick_failures + 1
                    } else {
                        1
                    };
                    let backoff = RESTART_BACKOFF_NS
                        .saturating_mul(1 << m.quick_failures.saturating_sub(1).min(10))
                        .min(MAX_RESTART_BACKOFF_NS);
                    m.restart_at_ns = Some(now + backoff);
                    if !failed {
                        what = format!("{role} replay reached the end of its file; looping");
                    }
                    eprintln!(
                        "[supervisor] {what}; restarting in {:.2} s",
                        backoff as f64 * 1e-9
                    );
                } else if is_replay && st.success() {
                    // A replay that played its file to the end: not a failure, not restarted.
                    m.finished = true;
                    what = format!(
                        "{role} replay finished: end of file (exit 0), not restarted (loop_replays = true loops it)"
                    );
                    eprintln!("[supervisor] {what}");
                } else {
                    eprintln!("[supervisor] {what}");
                }
                self.event(Some(role), EventKind::Exit, what);
            }
        }
        if exited {
            // Free a dead child's shared memory here, off every data path (fusion no longer
            // does it in its loop).
            self._ipc.cleanup_dead_nodes();
        }
    }

    /// The watchdog: a running child whose health report is more than one period plus the
    /// timeout late, or whose stream (producers, truth: their samples; fusion: the pose) is
    /// silent for longer than the timeout plus three of its periods, is reported as hung; if it
    /// has not recovered after the grace time, it is killed (and restarted by
    /// [`Self::check_children`] like any failed child).
    fn check_hangs(&mut self, now: u64) {
        let timeout_ns = (self.spec.watchdog.timeout_s * 1e9) as u64;
        let grace_ns = (self.spec.watchdog.grace_s * 1e9) as u64;
        let health_limit = shm_types::health::HEALTH_PERIOD_NS + timeout_ns;
        let mut found = Vec::new();
        for (i, m) in self.children.iter().enumerate() {
            if m.restart_at_ns.is_some() || m.finished || m.killed_by_watchdog {
                continue;
            }
            let pid = m.child.pid();
            let health_at = self
                .watch
                .get(m.role)
                .filter(|e| e.report.pid == pid && !e.is_final())
                .map(|e| e.t_recv_ns);
            // Until its first report it is starting (bounded by STARTUP_TIMEOUT).
            let since = health_at.unwrap_or(m.started_ns);
            let limit = if health_at.is_some() {
                health_limit
            } else {
                STARTUP_TIMEOUT.as_nanos() as u64
            };
            let mut why = None;
            if now.saturating_sub(since) > limit {
                why = Some(format!(
                    "no health report for {:.2} s",
                    now.saturating_sub(since) as f64 * 1e-9
                ));
            } else if let Some(g) = self.streams.stream_of(m.role)
                && !g.event_driven
                && g.last_pid == pid
                && let Some(p) = g.period_ns()
                && now.saturating_sub(g.last_recv_ns) > timeout_ns + 3 * p
            {
                why = Some(format!(
                    "{} silent for {:.2} s",
                    g.name,
                    now.saturating_sub(g.last_recv_ns) as f64 * 1e-9
                ));
            }
            found.push((i, why));
        }
        for (i, why) in found {
            let m = &mut self.children[i];
            let role = m.role;
            let pid = m.child.pid();
            match (why, m.hung.clone()) {
                (Some(why), None) => {
                    m.hung = Some((now, why.clone()));
                    let msg = format!(
                        "watchdog: {role} (pid {pid}) hung: {why}; killed in {:.1} s unless it recovers",
                        grace_ns as f64 * 1e-9
                    );
                    eprintln!("[supervisor] {msg}");
                    self.hangs.push(serde_json::json!({
                        "role": role.name(),
                        "pid": pid,
                        "what": why,
                        "at_s": now.saturating_sub(self.t0_ns) as f64 * 1e-9,
                    }));
                    self.event(Some(role), EventKind::Hang, msg);
                }
                (Some(_), Some((t, why))) if now.saturating_sub(t) >= grace_ns => {
                    m.killed_by_watchdog = true;
                    m.child.signal(libc::SIGKILL);
                    let msg = format!(
                        "watchdog: {role} (pid {pid}) still hung after {:.1} s ({why}): killed",
                        now.saturating_sub(t) as f64 * 1e-9
                    );
                    eprintln!("[supervisor] {msg}");
                    self.event(Some(role), EventKind::Hang, msg);
                }
                (None, Some((t, _))) => {
                    m.hung = None;
                    let msg = format!(
                        "watchdog: {role} (pid {pid}) recovered after {:.2} s",
                        now.saturating_sub(t) as f64 * 1e-9
                    );
                    eprintln!("[supervisor] {msg}");
                    self.event(Some(role), EventKind::Recovered, msg);
                }
                _ => {}
            }
        }
    }

    /// Producers and truth first, then fusion, then guidance and status, the logger last.
    fn shutdown(&mut self) {
        // The pipeline's own life ends here: a pose outage still open now is one; the silence
        // of the orderly stop that follows is not.
        let now = monotonic_ns();
        self.streams.poll(now);
        let threshold = self.streams.outage_threshold_ns();
        self.streams.pose_outages.close(now, threshold);
        // Recorded by the logger (stopped last): this run ended in order and is not resumed.
        self.fill_health();
        self.health.set_counter(resume::COUNTER_STOPPING, 1);
        self.health.publish_now(now);
        let order: [&[Role]; 4] = [
            &[Role::Gnss, Role::Flow, Role::Mag, Role::Odom, Role::Truth],
            &[Role::Fusion],
            &[Role::Guidance, Role::Status],
            &[Role::Logger],
        ];
        for group in order {
            if group.contains(&Role::Logger) {
                // The newest report the log holds says "stopping", however long the rest took.
                self.fill_health();
                self.health.publish_now(monotonic_ns());
            }
            for m in self.children.iter_mut().filter(|m| group.contains(&m.role)) {
                m.child.signal(libc::SIGTERM);
            }
            for m in self.children.iter_mut().filter(|m| group.contains(&m.role)) {
                let st = m.child.stop(STOP_GRACE);
                m.last_exit = Some(describe(st));
            }
            self.watch.poll();
        }
        self.fill_health();
        self.health.publish_final();
        // Final reports were published just before each exit; take them all.
        let roles: Vec<Role> = self.children.iter().map(|m| m.role).collect();
        let _ = self
            .watch
            .wait_until(Duration::from_secs(2), |b| b.all_final(&roles));
    }

    fn report(&mut self, error: Option<&String>) -> Result<(), String> {
        let mut summary = summary_json(&self.watch.state);
        let children: serde_json::Map<String, serde_json::Value> = self
            .children
            .iter()
            .map(|m| {
                (
                    m.role.name().to_owned(),
                    serde_json::json!({
                        "pid": m.child.pid(),
                        "restarts": m.restarts,
                        "exit": m.last_exit,
                        "finished": m.finished,
                    }),
                )
            })
            .collect();
        if let Some(obj) = summary.as_object_mut() {
            obj.insert("namespace".into(), self.spec.ns.as_str().into());
            obj.insert("scenario".into(), self.spec.scenario.clone().into());
            let ran_s = if self.t0_ns > 0 {
                monotonic_ns().saturating_sub(self.t0_ns) as f64 * 1e-9
            } else {
                0.0
            };
            obj.insert("run_s".into(), ran_s.into());
            obj.insert(
                "log".into(),
                self.spec
                    .log
                    .as_ref()
                    .map(|l| l.display().to_string())
                    .into(),
            );
            obj.insert("children".into(), children.into());
            let events: Vec<String> = self.events.iter().map(|e| e.text.clone()).collect();
            obj.insert("events".into(), events.into());
            obj.insert("error".into(), error.cloned().into());
            obj.insert(
                "resumed".into(),
                self.resumed.as_ref().map_or(serde_json::Value::Null, |r| {
                    serde_json::json!({
                        "previous_supervisor_pid": r.previous_pid,
                        "run_id": r.run_id,
                        "t0_ns": r.t0_ns,
                        "segment": r.segment.display().to_string(),
                        "fusion_state_from_pid": r.state.map(|s| s.origin_pid),
                    })
                }),
            );
            // Time gaps beside the sequence gaps, as the supervisor saw each stream.
            if let Some(services) = obj.get_mut("services").and_then(|v| v.as_object_mut()) {
                for g in &self.streams.streams {
                    if g.seq.samples == 0 {
                        continue;
                    }
                    let entry = services
                        .entry(g.name.to_owned())
                        .or_insert_with(|| serde_json::json!({}));
                    if let Some(e) = entry.as_object_mut() {
                        let j = g.json();
                        e.insert("max_gap_ms".into(), j["max_gap_ms"].clone());
                        e.insert("time_gaps".into(), j["time_gaps"].clone());
                        e.insert("period_ms".into(), j["period_ms"].clone());
                        e.entry("samples").or_insert(j["samples"].clone());
                        e.entry("gaps").or_insert(j["seq_gaps"].clone());
                    }
                }
            }
            let threshold = self.streams.outage_threshold_ns();
            let t0 = self.t0_ns;
            let outages: Vec<serde_json::Value> = self
                .streams
                .pose_outages
                .outages
                .iter()
                .map(|o| {
                    serde_json::json!({
                        "at_s": (o.from_ns as i128 - t0 as i128) as f64 * 1e-9,
                        "ms": o.ms(),
                        "ended": o.closed,
                        "cause": watch::outage_cause(o, &self.events),
                    })
                })
                .collect();
            obj.insert(
                "pose_outages".into(),
                serde_json::json!({
                    "count": outages.len() as u64 + self.streams.pose_outages.more,
                    "longest_ms": self.streams.pose_outages.longest_ns as f64 * 1e-6,
                    "threshold_ms": threshold as f64 * 1e-6,
                    "list": outages,
                }),
            );
            obj.insert("hangs".into(), self.hangs.clone().into());
            // A run in which a child hung is not complete, even if every process (the
            // restarted one included) sent its final report.
            if !self.hangs.is_empty() {
                obj.insert("complete".into(), false.into());
                obj.insert(
                    "incomplete".into(),
                    format!("{} hang(s) detected by the watchdog", self.hangs.len()).into(),
                );
            }
        }
        let text = summary_text(&summary);
        if self.json {
            eprint!("{text}");
            println!("{summary}");
        } else {
            print!("{text}");
        }
        Ok(())
    }
}

/// The simulated site, stated as fusion settings (`section.key=value`).
pub fn site_settings(sc: &agriloc_scenario::Scenario) -> Vec<String> {
    vec![
        format!("mag.declination_deg={:?}", sc.mag.declination_deg),
        format!(
            "gnss.lever_arm_m=[{:?}, {:?}]",
            sc.gnss.lever_arm_m[0], sc.gnss.lever_arm_m[1]
        ),
        format!(
            "flow.position_m=[{:?}, {:?}]",
            sc.flow.position_m[0], sc.flow.position_m[1]
        ),
        format!("wheel.lateral_m={:?}", sc.odom.wheel_lateral_m),
    ]
}

/// Writes `text` to a file that must not exist yet (`O_CREAT | O_EXCL`): nothing a run wrote
/// is ever overwritten.
fn write_new_file(path: &std::path::Path, text: &str) -> Result<(), String> {
    use std::io::Write;
    std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .and_then(|mut f| f.write_all(text.as_bytes()))
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}
