//! Resuming a run after its supervisor died (issue 9): a supervisor started on a log whose
//! newest run did not end resumes that run instead of starting a new one.
//!
//! The log is the durable record. Its segments' `agriloc.run` metadata says whose run it is
//! (namespace, boot, scenario, seed, fusion configuration, run id, the supervisor that started
//! the logger); the supervisor's own health reports, logged like every other service, carry the
//! run's time base (`t0_ns`) and say when an orderly stop began (`stopping`); `fusion/state`
//! holds fusion's delayed-horizon state at 20 Hz. Only the last chunks of the newest segments
//! are read (one chunk per second of the run), so a long run resumes as fast as a short one.
//!
//! The rule: resume when the newest segment is of this namespace, this boot (CLOCK_MONOTONIC
//! times compare only within one boot), the same scenario, seed and fusion configuration, its
//! supervisor's last report is not an orderly stop (Ctrl-C, `--duration` reached, a start-up
//! error), and its newest record is at most [`MAX_RESUME_GAP_NS`] old. Anything else, or
//! `--new-run`, is a new run (new segments, as always: no file is rewritten).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use agriloc_consumers::logfile::{LogRecord, existing_segments, run_metadata_of, tail_records};
use shm_types::service::{FUSION_STATE, health};
use shm_types::{FusionState, Health, Role};

/// A run whose newest record is older than this is over, not interrupted: the fusion core
/// itself re-initialises after 60 s without input, and a simulated scenario would jump ahead
/// by the whole pause.
pub(crate) const MAX_RESUME_GAP_NS: u64 = 60_000_000_000;
/// Chunks read from the end of each segment: ≥ 3 s of the run at one chunk per flush (1 s),
/// several of the supervisor's 2 Hz reports and ~60 fusion states.
const TAIL_CHUNKS: usize = 4;
/// Segments of the run looked at, newest first (a logger restarted just before the supervisor
/// died leaves a young segment that may not hold a supervisor report yet).
const MAX_SEGMENTS_READ: usize = 3;

/// The supervisor's health counter holding the run's time base (scenario time 0, ns).
pub(crate) const COUNTER_T0: &str = "t0_ns";
/// The supervisor's health counter set once its orderly stop began.
pub(crate) const COUNTER_STOPPING: &str = "stopping";

/// Metadata keys the supervisor adds to each segment (`agriloc logger --meta`).
pub(crate) const META_BOOT_ID: &str = "boot_id";
pub(crate) const META_SEED: &str = "seed";
pub(crate) const META_FUSION_CONFIG: &str = "fusion_config";

/// What this supervisor's run is: it resumes only a run of the same identity.
#[derive(Debug, Clone)]
pub(crate) struct RunIdentity<'a> {
    pub(crate) namespace: &'a str,
    pub(crate) scenario: &'a str,
    pub(crate) seed: Option<u64>,
    pub(crate) fusion_config: &'a str,
    /// This boot's id (`None` if the kernel does not say).
    pub(crate) boot_id: Option<&'a str>,
}

/// The seed as recorded in the run metadata.
pub(crate) fn seed_text(seed: Option<u64>) -> String {
    seed.map_or_else(|| "scenario".to_owned(), |s| s.to_string())
}

/// This boot's id: CLOCK_MONOTONIC times of two processes compare only within one boot.
pub(crate) fn boot_id() -> Option<String> {
    std::fs::read_to_string("/proc/sys/kernel/random/boot_id")
        .ok()
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
}

/// A run to resume, as its log tells it.
#[derive(Debug, Clone)]
pub(crate) struct Resumable {
    /// The newest segment.
    pub(crate) segment: PathBuf,
    pub(crate) run_id: String,
    /// The supervisor that ran it (its newest report's pid).
    pub(crate) previous_pid: u32,
    /// The run's time base: scenario time 0 (CLOCK_MONOTONIC ns).
    pub(crate) t0_ns: u64,
    /// The newest record's receive time (CLOCK_MONOTONIC ns).
    pub(crate) newest_record_ns: u64,
    /// Fusion's newest published state, its origin set to the fusion that published it (what
    /// the state keeper would have republished).
    pub(crate) state: Option<FusionState>,
}

/// Why the log's newest run is not resumed: this supervisor starts a new run.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum NewRun {
    Unreadable(String),
    OtherNamespace(String),
    /// Another boot, or a log that does not say which boot it is from.
    OtherBoot,
    OtherScenario {
        was: String,
    },
    OtherSeed {
        was: String,
    },
    OtherFusionConfig,
    /// Its supervisor stopped it in order (Ctrl-C, `--duration`, a start-up error).
    Ended,
    /// Its supervisor's reports hold no time base (it died during start-up).
    NoTimeBase,
    /// Its newest record is this old.
    TooOld {
        age_s: f64,
    },
}

impl fmt::Display for NewRun {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NewRun::Unreadable(e) => write!(f, "its newest segment cannot be read: {e}"),
            NewRun::OtherNamespace(ns) => write!(f, "it is a run of namespace '{ns}'"),
            NewRun::OtherBoot => f.write_str("it is from another boot (or does not say which)"),
            NewRun::OtherScenario { was } => write!(f, "it ran scenario {was}"),
            NewRun::OtherSeed { was } => write!(f, "it ran seed {was}"),
            NewRun::OtherFusionConfig => f.write_str("it ran another fusion configuration"),
            NewRun::Ended => f.write_str("it ended in order"),
            NewRun::NoTimeBase => {
                f.write_str("its supervisor recorded no time base (it died while starting)")
            }
            NewRun::TooOld { age_s } => write!(
                f,
                "its newest record is {age_s:.0} s old (resumed only within {:.0} s)",
                MAX_RESUME_GAP_NS as f64 * 1e-9
            ),
        }
    }
}

/// What a log that exists holds for a starting supervisor.
#[derive(Debug, Clone)]
pub(crate) enum Previous {
    /// No segment yet: a new run.
    Nothing,
    NewRun(NewRun),
    /// Boxed: the state it carries is ~1 kB, the other variants a few words.
    Resume(Box<Resumable>),
}

/// Looks at the log `log` (its base path: `run.mcap` for `run.mcap`, `run.1.mcap`, …) for a run
/// this supervisor resumes, at CLOCK_MONOTONIC time `now_ns`.
pub(crate) fn examine(log: &Path, id: &RunIdentity<'_>, now_ns: u64) -> Previous {
    let segments = existing_segments(log);
    let Some((_, newest)) = segments.last() else {
        return Previous::Nothing;
    };
    let Some(meta) = run_metadata_of(newest) else {
        return Previous::NewRun(NewRun::Unreadable(format!(
            "{}: no agriloc.run metadata",
            newest.display()
        )));
    };
    if let Err(why) = same_identity(&meta, id) {
        return Previous::NewRun(why);
    }
    let run_id = meta.get("run_id").cloned().unwrap_or_default();
    // Newest segment first; each one's tail in file order.
    let mut tails: Vec<Vec<LogRecord>> = Vec::new();
    for (_, seg) in segments.iter().rev().take(MAX_SEGMENTS_READ) {
        let same_run = seg == newest
            || run_metadata_of(seg).and_then(|m| m.get("run_id").cloned()) == Some(run_id.clone());
        if !same_run {
            break;
        }
        match tail_records(seg, TAIL_CHUNKS) {
            Ok(t) => tails.push(t),
            Err(e) if seg == newest => return Previous::NewRun(NewRun::Unreadable(e)),
            Err(_) => break,
        }
        if found(&tails).0.is_some() && found(&tails).1.is_some() {
            break;
        }
    }
    decide(newest, run_id, &tails, now_ns)
}

/// The newest supervisor report and the newest fusion state in `tails` (newest segment first).
fn found(tails: &[Vec<LogRecord>]) -> (Option<Health>, Option<FusionState>) {
    let sup = health(Role::Supervisor).path;
    let report = tails.iter().find_map(|t| {
        t.iter()
            .rev()
            .filter(|r| &*r.service == sup)
            .find_map(|r| r.decode::<Health>())
    });
    let state = tails.iter().find_map(|t| {
        t.iter()
            .rev()
            .filter(|r| &*r.service == FUSION_STATE.path)
            .find_map(|r| r.decode::<FusionState>())
    });
    (report, state)
}

fn same_identity(meta: &BTreeMap<String, String>, id: &RunIdentity<'_>) -> Result<(), NewRun> {
    let get = |k: &str| meta.get(k).map(String::as_str);
    if get("namespace") != Some(id.namespace) {
        return Err(NewRun::OtherNamespace(
            get("namespace").unwrap_or("?").to_owned(),
        ));
    }
    if id.boot_id.is_none() || get(META_BOOT_ID) != id.boot_id {
        return Err(NewRun::OtherBoot);
    }
    if get("scenario") != Some(id.scenario) {
        return Err(NewRun::OtherScenario {
            was: get("scenario").unwrap_or("?").to_owned(),
        });
    }
    let seed = seed_text(id.seed);
    if get(META_SEED) != Some(seed.as_str()) {
        return Err(NewRun::OtherSeed {
            was: get(META_SEED).unwrap_or("?").to_owned(),
        });
    }
    if get(META_FUSION_CONFIG) != Some(id.fusion_config) {
        return Err(NewRun::OtherFusionConfig);
    }
    Ok(())
}

/// The decision on what the run's newest segments' tails hold (pure).
fn decide(newest: &Path, run_id: String, tails: &[Vec<LogRecord>], now_ns: u64) -> Previous {
    let (report, state) = found(tails);
    let newest_record_ns = tails
        .first()
        .and_then(|t| t.iter().map(|r| r.log_time_ns).max())
        .unwrap_or(0);
    let age_ns = now_ns.saturating_sub(newest_record_ns);
    if newest_record_ns == 0 || age_ns > MAX_RESUME_GAP_NS {
        return Previous::NewRun(NewRun::TooOld {
            age_s: age_ns as f64 * 1e-9,
        });
    }
    let Some(report) = report else {
        return Previous::NewRun(NewRun::NoTimeBase);
    };
    if report.counter(COUNTER_STOPPING).unwrap_or(0) != 0 {
        return Previous::NewRun(NewRun::Ended);
    }
    let Some(t0_ns) = report
        .counter(COUNTER_T0)
        .and_then(|t| u64::try_from(t).ok())
        .filter(|t| *t > 0)
    else {
        return Previous::NewRun(NewRun::NoTimeBase);
    };
    let state = state.map(|mut s| {
        // What the keeper does on republishing: the start record names this fusion.
        s.origin_pid = s.header.producer_pid;
        s.origin_seq = s.header.seq;
        s
    });
    Previous::Resume(Box::new(Resumable {
        segment: newest.to_path_buf(),
        run_id,
        previous_pid: report.pid,
        t0_ns,
        newest_record_ns,
        state,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::Message;
    use std::sync::Arc;

    fn rec<T: Message>(service: &str, m: &T, log_time_ns: u64) -> LogRecord {
        LogRecord {
            service: Arc::from(service),
            type_name: Arc::from(T::TYPE_NAME),
            log_time_ns,
            publish_time_ns: log_time_ns,
            sequence: 0,
            bytes: m.as_bytes().to_vec(),
        }
    }

    fn report(pid: u32, t0: i64, stopping: bool) -> Health {
        let mut h = Health::zeroed();
        h.pid = pid;
        h.header.producer_pid = pid;
        h.set_counter(COUNTER_T0, t0);
        if stopping {
            h.set_counter(COUNTER_STOPPING, 1);
        }
        h
    }

    fn state(pid: u32, seq: u64) -> FusionState {
        let mut s = FusionState::zeroed();
        s.header.producer_pid = pid;
        s.header.seq = seq;
        s.origin_pid = 1; // its own predecessor's: replaced by this fusion's pid
        s
    }

    #[test]
    fn an_interrupted_run_resumes_with_its_time_base_and_fusions_newest_state() {
        let sup = health(Role::Supervisor).path;
        let tail = vec![
            rec(FUSION_STATE.path, &state(50, 7), 9_000),
            rec(sup, &report(40, 1_000, false), 9_500),
            rec(FUSION_STATE.path, &state(50, 8), 10_000),
        ];
        let p = decide(Path::new("run.mcap"), "r".into(), &[tail], 20_000);
        let Previous::Resume(r) = p else {
            panic!("{p:?}")
        };
        assert_eq!(
            (r.previous_pid, r.t0_ns, r.newest_record_ns),
            (40, 1_000, 10_000)
        );
        let s = r.state.unwrap();
        assert_eq!(
            (s.origin_pid, s.origin_seq),
            (50, 8),
            "the newest state, its origin named"
        );
    }

    #[test]
    fn an_ended_stale_or_baseless_run_is_not_resumed() {
        let sup = health(Role::Supervisor).path;
        let ended = vec![rec(sup, &report(40, 1_000, true), 10_000)];
        assert!(matches!(
            decide(Path::new("a"), "r".into(), &[ended], 20_000),
            Previous::NewRun(NewRun::Ended)
        ));
        let live = vec![rec(sup, &report(40, 1_000, false), 10_000)];
        let late = 10_000 + MAX_RESUME_GAP_NS + 1;
        assert!(matches!(
            decide(
                Path::new("a"),
                "r".into(),
                std::slice::from_ref(&live),
                late
            ),
            Previous::NewRun(NewRun::TooOld { .. })
        ));
        let no_t0 = vec![rec(sup, &report(40, 0, false), 10_000)];
        assert!(matches!(
            decide(Path::new("a"), "r".into(), &[no_t0], 20_000),
            Previous::NewRun(NewRun::NoTimeBase)
        ));
        let no_report = vec![rec(FUSION_STATE.path, &state(50, 1), 10_000)];
        assert!(matches!(
            decide(Path::new("a"), "r".into(), &[no_report], 20_000),
            Previous::NewRun(NewRun::NoTimeBase)
        ));
        // The report may sit in an older segment of the run than the newest record.
        let older = vec![rec(sup, &report(41, 2_000, false), 9_000)];
        let young = vec![rec(FUSION_STATE.path, &state(50, 1), 10_000)];
        assert!(matches!(
            decide(Path::new("a"), "r".into(), &[young, older], 20_000),
            Previous::Resume(r) if r.previous_pid == 41 && r.t0_ns == 2_000
        ));
    }

    #[test]
    fn a_run_of_another_namespace_boot_scenario_seed_or_configuration_is_not_resumed() {
        let id = RunIdentity {
            namespace: "ns",
            scenario: "demo",
            seed: Some(3),
            fusion_config: "[fusion]\n",
            boot_id: Some("b1"),
        };
        let meta = |k: &str, v: &str| {
            let mut m: BTreeMap<String, String> = [
                ("namespace", "ns"),
                (META_BOOT_ID, "b1"),
                ("scenario", "demo"),
                (META_SEED, "3"),
                (META_FUSION_CONFIG, "[fusion]\n"),
            ]
            .into_iter()
            .map(|(a, b)| (a.to_owned(), b.to_owned()))
            .collect();
            if v.is_empty() {
                m.remove(k);
            } else {
                m.insert(k.to_owned(), v.to_owned());
            }
            m
        };
        assert_eq!(same_identity(&meta("x", "y"), &id), Ok(()));
        assert_eq!(
            same_identity(&meta("namespace", "other"), &id),
            Err(NewRun::OtherNamespace("other".into()))
        );
        assert_eq!(
            same_identity(&meta(META_BOOT_ID, "b0"), &id),
            Err(NewRun::OtherBoot)
        );
        assert_eq!(
            same_identity(&meta(META_BOOT_ID, ""), &id),
            Err(NewRun::OtherBoot)
        );
        assert!(matches!(
            same_identity(&meta("scenario", "field"), &id),
            Err(NewRun::OtherScenario { .. })
        ));
        assert!(matches!(
            same_identity(&meta(META_SEED, "scenario"), &id),
            Err(NewRun::OtherSeed { .. })
        ));
        assert_eq!(
            same_identity(
                &meta(META_FUSION_CONFIG, "[fusion]\nhorizon_ms = 300\n"),
                &id
            ),
            Err(NewRun::OtherFusionConfig)
        );
        assert_eq!(seed_text(None), "scenario");
    }

    #[test]
    fn a_log_without_segments_or_unreadable_starts_a_new_run() {
        let dir = std::env::temp_dir().join(format!("agriloc-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let id = RunIdentity {
            namespace: "ns",
            scenario: "demo",
            seed: None,
            fusion_config: "",
            boot_id: Some("b"),
        };
        let log = dir.join("run.mcap");
        assert!(matches!(examine(&log, &id, 1), Previous::Nothing));
        std::fs::write(&log, b"not mcap").unwrap();
        assert!(matches!(
            examine(&log, &id, 1),
            Previous::NewRun(NewRun::Unreadable(_))
        ));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
