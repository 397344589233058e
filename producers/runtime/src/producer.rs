//! The producer loop every sensor process runs, and its command-line arguments.

use std::path::PathBuf;

use shm_types::alloc::allocations;
use shm_types::clock::{monotonic_ns, sleep_until_ns, stop_requested};
use shm_types::health::HEALTH_PERIOD_NS;
use shm_types::latency::LatencyHistogram;
use shm_types::service::ServiceSpec;
use shm_types::{Backend, Health, HealthReporter, Ipc, Message, Namespace, Role};

use agriloc_scenario::{ConfigError, Scenario, config};

use crate::settings;
use crate::sim::SimContext;
use crate::source::SensorSource;

/// Arguments shared by every producer role (`agriloc producer <sensor> ...`).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ProducerArgs {
    /// Service-name prefix (default: $AGRILOC_NS, else "agriloc").
    #[arg(long)]
    pub ns: Option<String>,
    /// Scenario for the sim backend: a built-in name (demo, field, stress, thesis-straight) or
    /// a TOML file.
    #[arg(long, default_value = "demo")]
    pub scenario: String,
    /// Seed of the simulated noise (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// CLOCK_MONOTONIC ns of scenario time 0 (the launcher passes the same value to every
    /// process; default: now + 0.5 s).
    #[arg(long)]
    pub t0_ns: Option<u64>,
    /// Exit after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Settings as key=value, e.g. `backend=hw device=/dev/ttyACM0 baud=115200`.
    #[arg(value_name = "KEY=VALUE")]
    pub settings: Vec<String>,
    /// Read settings from this file's [sensors.<sensor>] table first (key=value pairs override).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Record what the device (or its simulation) sends to FILE: the `capture` setting, which
    /// this overrides. gnss: every serial read; flow, mag, odom: the agriloc-capture v1 text
    /// format. Playable with `backend=replay file=FILE`.
    #[arg(long, value_name = "FILE")]
    pub capture: Option<PathBuf>,
}

impl ProducerArgs {
    pub fn namespace(&self) -> Result<Namespace, String> {
        Namespace::resolve(self.ns.as_deref())
    }

    /// The settings table: the `[sensors.<sensor>]` table of `--config` (if given), overridden
    /// by the `key=value` pairs. Also returns the origin for errors and the file's text.
    pub fn settings_table(
        &self,
        sensor: &str,
    ) -> Result<(toml::Table, String, Option<String>), ConfigError> {
        let section = format!("sensors.{sensor}");
        let mut origin = settings::COMMAND_LINE.to_owned();
        let mut table = toml::Table::new();
        let mut file_text = None;
        if let Some(path) = &self.config {
            let file = path.display().to_string();
            let text = config::read_config_file(path)?;
            let doc: toml::Table = agriloc_scenario::parse_toml(&file, &text)?;
            if let Some(t) = config::section(&doc, &section) {
                table = t.clone();
                resolve_paths(&mut table, path);
                origin = file;
                file_text = Some(text);
            }
        }
        let overrides = settings::parse_pairs(&self.settings)?;
        agriloc_scenario::config::merge(&mut table, overrides.clone());
        if let Some(path) = &self.capture {
            table.insert(
                "capture".into(),
                toml::Value::String(path.display().to_string()),
            );
        }
        check_capture(sensor, &table).map_err(|e| {
            if self.capture.is_some() {
                ConfigError {
                    file: origin.clone(),
                    field: Some("--capture".into()),
                    ..e
                }
            } else {
                let text = file_text.as_deref();
                config::locate_in_section(&origin, text, &section, &overrides, "capture", e.message)
            }
        })?;
        Ok((table, origin, file_text))
    }

    /// Deserializes this sensor's settings; an error from a pipeline file names its line there
    /// (one from a `key=value` override names the command line).
    pub fn settings<T: serde::de::DeserializeOwned>(&self, sensor: &str) -> Result<T, ConfigError> {
        let (table, origin, text) = self.settings_table(sensor)?;
        let overrides = settings::parse_pairs(&self.settings)?;
        settings::from_table(table, &origin).map_err(|e| match &e.field {
            Some(field) => config::locate_in_section(
                &origin,
                text.as_deref(),
                &format!("sensors.{sensor}"),
                &overrides,
                field,
                e.message,
            ),
            None => e,
        })
    }

    /// The simulation context (scenario, seed, t0) for sim backends.
    pub fn sim_context(&self) -> Result<SimContext, ConfigError> {
        let scenario = Scenario::load(&self.scenario)?;
        let t0 = self.t0_ns.unwrap_or_else(|| monotonic_ns() + 500_000_000);
        Ok(SimContext::new(scenario, self.seed, t0))
    }

    /// Absolute stop time from `--duration` (a duration too long for the clock means never).
    pub fn stop_at_ns(&self) -> Option<u64> {
        self.duration
            .filter(|d| d.is_finite() && *d > 0.0)
            .map(|d| monotonic_ns().saturating_add((d * 1e9) as u64))
    }
}

/// The backends each sensor can capture from (`capture` setting / `--capture`). A replay
/// source of gnss and mag reads a file already (copy it instead); a capture setting there
/// would be ignored, so it is refused.
pub const CAPTURE_BACKENDS: [(&str, &[&str]); 4] = [
    ("gnss", &["hw", "sim"]),
    ("flow", &["hw", "sim", "replay"]),
    ("mag", &["hw", "sim"]),
    ("odom", &["hw", "sim", "replay"]),
];

/// Refuses a `capture` setting for a sensor and backend that cannot capture.
pub fn check_capture(sensor: &str, table: &toml::Table) -> Result<(), ConfigError> {
    if !table.contains_key("capture") {
        return Ok(());
    }
    let backend = match table.get("backend") {
        Some(toml::Value::String(b)) => b.as_str(),
        _ => "sim",
    };
    let refuse = |message: String| ConfigError {
        file: settings::COMMAND_LINE.into(),
        line: None,
        column: None,
        field: Some("capture".into()),
        message,
    };
    match CAPTURE_BACKENDS.iter().find(|(s, _)| *s == sensor) {
        Some((_, ok)) if ok.contains(&backend) => Ok(()),
        Some((_, ok)) => Err(refuse(format!(
            "{sensor} backend={backend} cannot capture (it plays a file: copy that file); \
             capture works with backend={}",
            ok.join(" | ")
        ))),
        None => Err(refuse(format!(
            "the {sensor} producer has no device bytes to capture (capture is for gnss, flow, \
             mag and odom)"
        ))),
    }
}

/// Keys whose values are files: in a pipeline file they are relative to that file's directory
/// (as `log` and `scenario` are), not to wherever the process was started.
pub const PATH_KEYS: [&str; 3] = ["file", "capture", "calibration"];

fn resolve_paths(table: &mut toml::Table, pipeline: &std::path::Path) {
    let Some(dir) = pipeline.parent().filter(|d| !d.as_os_str().is_empty()) else {
        return;
    };
    for key in PATH_KEYS {
        if let Some(toml::Value::String(v)) = table.get_mut(key)
            && std::path::Path::new(v.as_str()).is_relative()
        {
            *v = dir.join(v.as_str()).display().to_string();
        }
    }
}

/// What a producer did before it stopped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunSummary {
    pub published: u64,
    pub poll_errors: u64,
    pub publish_errors: u64,
    /// Polls that started more than 2 ms after they were due (scheduling hiccups).
    pub late_polls: u64,
    pub polls: u64,
    /// Heap allocations in the polls (the producer's own work), and inside iceoryx2's publish.
    pub loop_allocations: u64,
    pub ipc_allocations: u64,
}

/// Runs `source` until SIGINT/SIGTERM, `stop_at_ns`, the end of a replay, or a fatal error:
/// paces it, publishes every sample it emits, and reports health at 2 Hz (the last report marked
/// final). Returns a one-line error on failure.
pub fn run_producer<S: SensorSource>(
    ipc: &Ipc,
    spec: &ServiceSpec<S::Sample>,
    backend: Backend,
    source: &mut S,
    stop_at_ns: Option<u64>,
) -> Result<RunSummary, String> {
    let mut publisher = ipc.publisher(spec, backend).map_err(|e| e.to_string())?;
    let mut rep = Reporting {
        health: HealthReporter::new(ipc, backend).map_err(|e| e.to_string())?,
        meas_to_pub: LatencyHistogram::new("meas_to_pub"),
        errors: PollErrors::default(),
        last_ns: 0,
    };
    let mut sum = RunSummary::default();
    source.resume_at(monotonic_ns());
    let result = loop {
        if stop_requested() {
            break Ok(());
        }
        if source.finished() {
            // A subscriber reads a sample from the publisher's shared-memory segment, which goes
            // away with the publisher: stay a moment so subscribers can connect and drain
            // what a fast replay just published.
            sleep_until_ns(monotonic_ns() + REPLAY_LINGER_NS);
            break Ok(());
        }
        if let Some(due) = source.next_due_ns() {
            if stop_at_ns.is_some_and(|s| due > s) {
                break Ok(());
            }
            // Sleep at most one health period at a time: a source due far ahead (a capture
            // whose time jumps forward) keeps reporting, and says why it is silent.
            let now = monotonic_ns();
            if due > now.saturating_add(HEALTH_PERIOD_NS) {
                if !sleep_until_ns(now + HEALTH_PERIOD_NS) {
                    break Ok(());
                }
                let now = monotonic_ns();
                if due > now.saturating_add(FAR_AHEAD_NS) {
                    rep.errors.record(
                        now,
                        format!(
                            "next sample due in {:.3e} s: the source's time jumped ahead",
                            (due - now) as f64 * 1e-9
                        ),
                    );
                }
                rep.report_if_due(source, &sum, now);
                continue;
            }
            if !sleep_until_ns(due) {
                break Ok(());
            }
            if monotonic_ns() > due.saturating_add(2_000_000) {
                sum.late_polls += 1;
            }
        } else if stop_at_ns.is_some_and(|s| monotonic_ns() > s) {
            break Ok(());
        }
        let now = monotonic_ns();
        // Heap allocations of the poll (driver, decoder, sim model) apart from iceoryx2's own
        // in `publish` (one `Rc` per loan, eclipse-iceoryx/iceoryx2#101); the target is zero.
        let allocs_before = allocations();
        let mut ipc_allocs = 0;
        let polled = source.poll(now, &mut |sample: S::Sample| {
            let a = allocations();
            let sent = publisher.publish(&sample);
            ipc_allocs += allocations() - a;
            match sent {
                Ok(sent) => {
                    rep.meas_to_pub
                        .record_between(sample.header().t_meas_ns, sent.t_pub_ns);
                    sum.published += 1;
                }
                Err(_) => sum.publish_errors += 1,
            }
        });
        sum.polls += 1;
        sum.ipc_allocations += ipc_allocs;
        sum.loop_allocations += (allocations() - allocs_before).saturating_sub(ipc_allocs);
        if let Err(e) = polled {
            sum.poll_errors += 1;
            if e.fatal {
                break Err(e.message);
            }
            rep.errors.record(now, e.message);
        }
        rep.report_if_due(source, &sum, now);
    };
    rep.fill(source, &sum, monotonic_ns());
    if let Err(e) = &result {
        rep.health.set_message(e);
    }
    rep.health.publish_final();
    result.map(|()| sum)
}

/// A source due further ahead than this is reported as stalled (DEGRADED, with the wait).
const FAR_AHEAD_NS: u64 = 10_000_000_000;

/// How long a finished replay keeps its publisher alive before exiting.
const REPLAY_LINGER_NS: u64 = 500_000_000;

/// Time without a poll error after which a producer reports RUNNING again.
const RECOVERY_NS: u64 = 5_000_000_000;

/// The poll errors' part of health: DEGRADED with the last error as the message while errors
/// keep coming; RUNNING again [`RECOVERY_NS`] after the last one, and the message given back to
/// the source's status line (else a long-past error would stand beside RUNNING for the rest of
/// the run).
#[derive(Debug, Default)]
struct PollErrors {
    last_message: String,
    last_ns: Option<u64>,
    /// The last error is the health message.
    shown: bool,
}

impl PollErrors {
    fn record(&mut self, now_ns: u64, message: String) {
        self.last_ns = Some(now_ns);
        if !self.shown || message != self.last_message {
            self.last_message = message;
            self.shown = false;
        }
    }

    fn failing(&self, now_ns: u64) -> bool {
        self.last_ns
            .is_some_and(|t| now_ns.saturating_sub(t) < RECOVERY_NS)
    }
}

/// A producer's health reporting: the reporter, what its reports carry besides the source's
/// own part, and when it last sent one.
struct Reporting {
    health: HealthReporter,
    meas_to_pub: LatencyHistogram,
    errors: PollErrors,
    last_ns: u64,
}

impl Reporting {
    /// Sends a report if one is due at `now_ns` (every [`HEALTH_PERIOD_NS`]): filled first,
    /// then sent, so that each report carries the counters of its own time.
    fn report_if_due<S: SensorSource>(&mut self, source: &S, sum: &RunSummary, now_ns: u64) {
        if now_ns.saturating_sub(self.last_ns) >= HEALTH_PERIOD_NS {
            self.fill(source, sum, now_ns);
            self.health.publish_now(now_ns);
            self.last_ns = now_ns;
        }
    }

    fn fill<S: SensorSource>(&mut self, source: &S, sum: &RunSummary, now_ns: u64) {
        fill_health(
            self.health.report(),
            source,
            sum,
            &self.meas_to_pub,
            &mut self.errors,
            now_ns,
        );
    }
}

fn fill_health<S: SensorSource>(
    health: &mut Health,
    source: &S,
    sum: &RunSummary,
    meas_to_pub: &LatencyHistogram,
    errors: &mut PollErrors,
    now_ns: u64,
) {
    health.set_counter("published", sum.published as i64);
    health.set_counter("poll_errors", sum.poll_errors as i64);
    health.set_counter("publish_errors", sum.publish_errors as i64);
    health.set_counter("late_polls", sum.late_polls as i64);
    health.set_counter("polls", sum.polls as i64);
    health.set_counter("loop_allocations", sum.loop_allocations as i64);
    health.set_counter("ipc_allocations", sum.ipc_allocations as i64);
    health.set_latency(meas_to_pub.stats());
    if errors.failing(now_ns) {
        health.state = Health::STATE_DEGRADED;
        if !errors.shown {
            health.set_message(&errors.last_message);
            errors.shown = true;
        }
    } else {
        health.state = Health::STATE_RUNNING;
        if errors.shown {
            health.set_message("");
            errors.shown = false;
        }
    }
    source.report(health);
}

/// Opens the node of a producer role.
pub fn open_ipc(args: &ProducerArgs, role: Role) -> Result<Ipc, String> {
    let ns = args.namespace()?;
    Ipc::open(&ns, role).map_err(|e| e.to_string())
}

/// What every producer role does once its source is built: opens the role's node and runs
/// [`run_producer`] on `spec` until `--duration`, a signal, the end of a replay or a fatal
/// error.
pub fn publish<S: SensorSource>(
    args: &ProducerArgs,
    role: Role,
    spec: &ServiceSpec<S::Sample>,
    backend: Backend,
    source: &mut S,
) -> Result<(), String> {
    let ipc = open_ipc(args, role)?;
    run_producer(&ipc, spec, backend, source, args.stop_at_ns()).map(|_| ())
}

/// Writes the sample's measurement time `t_meas_ns` into a fresh sample.
pub fn stamped<T: Message>(t_meas_ns: u64) -> T {
    let mut m = T::zeroed();
    m.header_mut().t_meas_ns = t_meas_ns;
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;
    use shm_types::Message;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    #[allow(dead_code)]
    struct Gnss {
        backend: String,
        #[serde(default)]
        baud: u32,
    }

    /// Writes its status line unless the loop's error message stands (as the sources do).
    struct StatusSource;
    impl SensorSource for StatusSource {
        type Sample = shm_types::GroundTruth;
        fn next_due_ns(&self) -> Option<u64> {
            None
        }
        fn poll(
            &mut self,
            _now_ns: u64,
            _emit: &mut dyn FnMut(Self::Sample),
        ) -> Result<(), crate::SourceError> {
            Ok(())
        }
        fn report(&self, health: &mut Health) {
            if health.message().is_empty() {
                health.set_message("status: fine");
            }
        }
    }

    #[test]
    fn a_recovered_producer_gets_its_status_line_back() {
        const S: u64 = 1_000_000_000;
        let mut h = Health::zeroed();
        let (sum, lat) = (RunSummary::default(), LatencyHistogram::new("meas_to_pub"));
        let mut errors = PollErrors::default();
        fill_health(&mut h, &StatusSource, &sum, &lat, &mut errors, S);
        assert_eq!(
            (h.state, h.message()),
            (Health::STATE_RUNNING, "status: fine")
        );
        errors.record(2 * S, "bus down".into());
        fill_health(&mut h, &StatusSource, &sum, &lat, &mut errors, 2 * S);
        assert_eq!((h.state, h.message()), (Health::STATE_DEGRADED, "bus down"));
        // 5 s without an error: RUNNING, and the status line instead of the old error.
        fill_health(&mut h, &StatusSource, &sum, &lat, &mut errors, 8 * S);
        assert_eq!(
            (h.state, h.message()),
            (Health::STATE_RUNNING, "status: fine")
        );
        // The same error again is shown again.
        errors.record(9 * S, "bus down".into());
        fill_health(&mut h, &StatusSource, &sum, &lat, &mut errors, 9 * S);
        assert_eq!((h.state, h.message()), (Health::STATE_DEGRADED, "bus down"));
    }

    /// Health reports are filled before they are sent (the loop sent the previous fill, so the
    /// first report went out with no counters and every later one half a second stale).
    #[test]
    fn every_health_report_carries_its_own_counters() {
        use crate::sim::SimContext;
        use crate::truth::TruthSource;
        use agriloc_scenario::Scenario;
        let ns = shm_types::Namespace::new(&format!("t-rt-health-{}", std::process::id())).unwrap();
        let ipc = Ipc::open(&ns, Role::Status).unwrap();
        let sub = ipc
            .subscriber(&shm_types::service::health(Role::Truth), 16)
            .unwrap();
        let producer = std::thread::spawn(move || {
            let ipc = Ipc::open(&ns, Role::Truth).unwrap();
            let t0 = monotonic_ns();
            let mut src = TruthSource::new(SimContext::new(Scenario::default(), None, t0));
            run_producer(
                &ipc,
                &shm_types::service::TRUTH,
                Backend::Sim,
                &mut src,
                Some(t0 + 1_200_000_000),
            )
        });
        // Received while the producer runs: its samples live in its shared memory.
        let mut reports = Vec::new();
        let deadline = monotonic_ns() + 30_000_000_000;
        while !producer.is_finished() && monotonic_ns() < deadline {
            while let Some(h) = sub.receive().unwrap() {
                reports.push((h.state, h.counter("published")));
            }
            sleep_until_ns(monotonic_ns() + 5_000_000);
        }
        let sum = producer.join().unwrap().unwrap();
        assert!(sum.published > 250, "{sum:?}");
        assert!(reports.len() >= 2, "{reports:?}");
        for (state, published) in &reports {
            assert!(
                published.is_some(),
                "a report without counters: {reports:?}"
            );
            assert_ne!(*state, Health::STATE_STARTING, "{reports:?}");
        }
    }

    /// A source whose next sample is due 1e18 ns ahead (a capture jumping forward) keeps
    /// reporting health, DEGRADED with the wait in its message, instead of going silent.
    #[test]
    fn a_source_due_far_ahead_keeps_reporting_and_says_so() {
        use std::sync::Arc;
        use std::sync::atomic::{AtomicBool, Ordering};
        struct FarAhead(u64, Arc<AtomicBool>);
        impl SensorSource for FarAhead {
            type Sample = shm_types::GroundTruth;
            fn next_due_ns(&self) -> Option<u64> {
                Some(self.0)
            }
            fn finished(&self) -> bool {
                self.1.load(Ordering::Relaxed)
            }
            fn poll(
                &mut self,
                _now_ns: u64,
                _emit: &mut dyn FnMut(Self::Sample),
            ) -> Result<(), crate::SourceError> {
                Ok(())
            }
            fn report(&self, _health: &mut Health) {}
        }
        let ns = shm_types::Namespace::new(&format!("t-rt-far-{}", std::process::id())).unwrap();
        let ipc = Ipc::open(&ns, Role::Status).unwrap();
        let sub = ipc
            .subscriber(&shm_types::service::health(Role::Truth), 16)
            .unwrap();
        let done = Arc::new(AtomicBool::new(false));
        let finish = done.clone();
        let producer = std::thread::spawn(move || {
            let ipc = Ipc::open(&ns, Role::Truth).unwrap();
            let mut src = FarAhead(monotonic_ns() + 1_000_000_000_000_000_000, finish);
            run_producer(
                &ipc,
                &shm_types::service::TRUTH,
                Backend::Replay,
                &mut src,
                None,
            )
        });
        let mut degraded = Vec::new();
        let deadline = monotonic_ns() + 30_000_000_000;
        while degraded.is_empty() && monotonic_ns() < deadline {
            while let Some(h) = sub.receive().unwrap() {
                if h.state == Health::STATE_DEGRADED {
                    degraded.push(h.message().to_owned());
                }
            }
            sleep_until_ns(monotonic_ns() + 10_000_000);
        }
        done.store(true, Ordering::Relaxed);
        producer.join().unwrap().unwrap();
        assert!(
            degraded.iter().any(|m| m.contains("jumped ahead")),
            "{degraded:?}"
        );
    }

    #[test]
    fn a_huge_duration_never_stops_instead_of_wrapping() {
        let args = ProducerArgs {
            duration: Some(1e30),
            ..Default::default()
        };
        assert_eq!(args.stop_at_ns(), Some(u64::MAX));
        let args = ProducerArgs {
            duration: Some(f64::NAN),
            ..Default::default()
        };
        assert_eq!(args.stop_at_ns(), None);
    }

    #[test]
    fn settings_errors_point_into_the_pipeline_file() {
        let dir = std::env::temp_dir().join(format!("agriloc-settings-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("pipe.toml");
        std::fs::write(
            &p,
            "[pipeline]\nseed = 1\n\n[sensors.gnss]\nbackend = \"hw\"\nbaudrate = 9600\n",
        )
        .unwrap();
        let args = ProducerArgs {
            config: Some(p.clone()),
            ..Default::default()
        };
        let e = args.settings::<Gnss>("gnss").unwrap_err();
        assert_eq!(e.line, Some(6), "{e}");
        assert_eq!(e.field.as_deref(), Some("sensors.gnss.baudrate"));
        assert!(
            e.to_string().starts_with(&format!(
                "{}:6: sensors.gnss.baudrate: unknown field",
                p.display()
            )),
            "{e}"
        );
        // Relative file paths in a pipeline file are relative to it.
        std::fs::write(
            &p,
            "[sensors.gnss]\nbackend = \"replay\"\nfile = \"caps/x.ubx\"\n",
        )
        .unwrap();
        let args = ProducerArgs {
            config: Some(p.clone()),
            ..Default::default()
        };
        let (t, _, _) = args.settings_table("gnss").unwrap();
        assert_eq!(
            t["file"].as_str(),
            Some(dir.join("caps/x.ubx").to_str().unwrap())
        );
        std::fs::write(
            &p,
            "[pipeline]\nseed = 1\n\n[sensors.gnss]\nbackend = \"hw\"\nbaudrate = 9600\n",
        )
        .unwrap();
        // Each error names where its key came from: the file's misspelt key is the file's,
        // even with overrides beside it…
        let args = ProducerArgs {
            config: Some(p.clone()),
            settings: vec!["baud=115200".into()],
            ..Default::default()
        };
        let e = args.settings::<Gnss>("gnss").unwrap_err();
        assert_eq!(
            (e.file.as_str(), e.line),
            (p.to_str().unwrap(), Some(6)),
            "{e}"
        );
        // …and a bad override is the command line's.
        std::fs::write(&p, "[sensors.gnss]\nbackend = \"hw\"\nbaud = 9600\n").unwrap();
        let args = ProducerArgs {
            config: Some(p),
            settings: vec!["baud=\"fast\"".into()],
            ..Default::default()
        };
        let e = args.settings::<Gnss>("gnss").unwrap_err();
        assert_eq!(e.file, "<command line>", "{e}");
        assert_eq!(e.field.as_deref(), Some("sensors.gnss.baud"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
