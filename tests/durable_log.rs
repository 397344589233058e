//! Durable logging with real processes: a second logger on a live log is refused before it
//! touches the file (issue 9's repro) and the first's log stays complete, a logger killed with
//! SIGKILL leaves every flushed record readable, its restart writes the next segment of the same
//! run with every sample published across the gap (from the services' history, none twice), and
//! `replay`/`log` read the segments as one run.

mod common;

use std::time::Duration;

use agriloc_consumers::logfile::{
    LogReader, existing_segments, is_finished, read_log, read_log_recover, read_run,
};
use common::{Running, TempDir, heavy, unique_ns, wait_for};
use shm_types::service::{TRUTH, health};
use shm_types::{Ipc, Namespace, Role, Subscriber};

/// The newest `name` counter of the logger's health reports (drains the subscriber).
fn logger_counter(sub: &Subscriber<shm_types::Health>, name: &str) -> Option<i64> {
    let mut v = None;
    while let Ok(Some(h)) = sub.receive() {
        v = h.counter(name).or(v);
    }
    v
}

fn file_len(p: &std::path::Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

#[test]
fn a_second_logger_on_a_live_log_is_refused_before_touching_it_and_the_run_replays() {
    let _g = heavy();
    let dir = TempDir::new("second-logger");
    let ns = unique_ns("second-logger");
    let log = dir.path("x.mcap");
    let log_s = log.to_str().unwrap().to_owned();
    let demo = Running::spawn(&[
        "demo",
        "--duration",
        "10",
        "--quiet",
        "--ns",
        &ns,
        "--log",
        &log_s,
    ]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let logger_health = ipc.subscriber(&health(Role::Logger), 16).unwrap();
    // The live logger has flushed poses to the file.
    wait_for(
        Duration::from_secs(90),
        "the live logger's first flushes",
        || logger_counter(&logger_health, "records_flushed").filter(|n| *n > 1000),
    );
    let before = file_len(&log);
    assert!(before > 0);

    let second = Running::spawn(&["logger", "--ns", &ns, "--out", &log_s, "--duration", "2"]);
    let (st, _, err) = second.finish(Duration::from_secs(60));
    assert!(!st.success(), "the second logger was not refused:\n{err}");
    assert!(err.contains("live publisher"), "{err}");
    assert!(
        file_len(&log) >= before,
        "the live log shrank from {before} to {} bytes",
        file_len(&log)
    );
    assert_eq!(
        existing_segments(&log).len(),
        1,
        "a refused logger created a segment: {:?}",
        existing_segments(&log)
    );

    let (st, _, err) = demo.finish(Duration::from_secs(120));
    assert!(st.success(), "demo failed: {st}\n{err}");
    let full = read_log(&log).unwrap();
    assert!(full.records.len() > 5000, "{}", full.records.len());
    // The refused logger took nothing from the live one: no sample is missing from any stream.
    for s in full.service_info() {
        assert_eq!(
            s.gaps, 0,
            "{} has sequence gaps in the log: {s:?}",
            s.service
        );
    }
    let r = Running::spawn(&["replay", &log_s, "--check"]);
    let (st, out, err) = r.finish(Duration::from_secs(120));
    assert!(st.success(), "replay --check failed:\n{out}\n{err}");
    assert!(out.contains("bit-identical"), "{out}");
}

#[test]
fn a_killed_logger_leaves_every_flushed_record_and_its_restart_continues_the_run() {
    let _g = heavy();
    let dir = TempDir::new("killed-logger");
    let ns = unique_ns("killed-logger");
    let log = dir.path("run.mcap");
    let log_s = log.to_str().unwrap().to_owned();
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let logger_health = ipc.subscriber(&health(Role::Logger), 16).unwrap();

    let first = Running::spawn(&["logger", "--ns", &ns, "--out", &log_s]);
    wait_for(Duration::from_secs(30), "the logger's first report", || {
        logger_counter(&logger_health, "records_written")
    });
    let _truth = Running::spawn(&["producer", "truth", "--ns", &ns, "--duration", "120"]);
    // Past three flushes of ground truth (250 Hz), then SIGKILL: no summary, no footer.
    let flushed = wait_for(Duration::from_secs(60), "three flushes", || {
        logger_counter(&logger_health, "records_flushed").filter(|n| *n >= 600)
    });
    first.signal(libc::SIGKILL);
    let mut first = first;
    assert!(first.wait_timeout(Duration::from_secs(10)).is_some());

    assert!(!is_finished(&log).unwrap());
    assert!(
        read_log(&log).is_err(),
        "a killed logger's file has no footer"
    );
    let (part, why) = read_log_recover(&log).unwrap();
    assert!(why.is_some() || !part.records.is_empty());
    assert!(
        part.records.len() as i64 >= flushed,
        "{} records readable, {flushed} were flushed before the kill",
        part.records.len()
    );

    // The restarted logger writes the next segment and continues the same run.
    let second = Running::spawn(&["logger", "--ns", &ns, "--out", &log_s]);
    let seg1 = dir.path("run.1.mcap");
    wait_for(
        Duration::from_secs(60),
        "the second segment's records",
        || logger_counter(&logger_health, "records_written").filter(|n| *n >= 500),
    );
    assert!(seg1.exists());
    second.signal(libc::SIGTERM);
    let (st, _, err) = second.finish(Duration::from_secs(30));
    assert!(st.success(), "{err}");
    assert!(is_finished(&seg1).unwrap());

    let run = read_run(&log).unwrap();
    assert_eq!(run.segments.len(), 2, "{}", run.describe());
    assert_eq!(run.segments[0].run_id, run.segments[1].run_id);
    assert!(!run.segments[0].finished && run.segments[1].finished);
    // Read from the second segment, the run is the same.
    assert_eq!(
        read_run(&seg1).unwrap().log.records.len(),
        run.log.records.len()
    );
    // Ground truth across both: every sample, once, in order. The restarted logger took the
    // service's history (4 s): what its predecessor had not flushed and what was published
    // while no logger ran; it skipped what segment 0 holds already.
    let seqs: Vec<u64> = run
        .log
        .samples(&TRUTH)
        .unwrap()
        .iter()
        .map(|t| t.header.seq)
        .collect();
    assert!(
        seqs.windows(2).all(|w| w[1] > w[0]),
        "duplicates or reordering"
    );
    let holes: Vec<(u64, u64)> = seqs
        .windows(2)
        .filter(|w| w[1] != w[0] + 1)
        .map(|w| (w[0], w[1]))
        .collect();
    assert!(
        holes.is_empty(),
        "ground truth missing across the restart: {holes:?}"
    );
    let seg0_truth = part.samples(&TRUTH).unwrap().len();
    assert!(seqs.len() > seg0_truth + 400);
    assert_eq!(run.segments[1].duplicates, 0, "{}", run.describe());
    let summary = read_log(&seg1).unwrap();
    let summary = summary.metadata("agriloc.logger.summary").unwrap();
    assert_eq!(
        summary["sim/truth.missed_across_restart"], "0",
        "{summary:?}"
    );
    let skipped: u64 = summary["sim/truth.history_duplicates"].parse().unwrap();
    assert!(
        skipped > 0,
        "the history repeated nothing of segment 0? {summary:?}"
    );

    // `agriloc log recover` writes a finished copy holding every readable record of segment 0.
    let rec = dir.path("recovered.mcap");
    let r = Running::spawn(&["log", "recover", &log_s, "--out", rec.to_str().unwrap()]);
    let (st, out, err) = r.finish(Duration::from_secs(60));
    assert!(st.success(), "{out}{err}");
    let fixed: LogReader = read_log(&rec).unwrap();
    assert_eq!(fixed.records, part.records);
    assert!(fixed.metadata("agriloc.recovered").is_some());
    let r = Running::spawn(&["log", "info", &log_s]);
    let (st, out, err) = r.finish(Duration::from_secs(60));
    assert!(st.success(), "{err}");
    assert!(out.contains("2 segment(s)"), "{out}");
    assert!(out.contains("unfinished (logger killed)"), "{out}");
}
