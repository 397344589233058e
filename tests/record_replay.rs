//! One replay clock for every sensor, and a field day recorded and replayed in one command.
//!
//! * A multi-sensor recording (every producer's capture, taken in one pipeline run) replayed
//!   with every replay backend at its defaults keeps the recorded inter-sensor timing: each
//!   sensor's samples come back shifted by one and the same amount (≤ 1 ms apart), with the
//!   recorded spacing.
//! * `agriloc up FILE --record DIR` then `agriloc up --replay DIR`: the replayed run's inputs,
//!   taken back onto the recording's clock, give the recorded run's poses bit for bit when the
//!   fusion core runs on them offline with the recorded run's schedule.

mod common;

use std::path::Path;
use std::time::Duration;

use agriloc_consumers::logfile::{LogReader, LogRecord, header_of, read_log};
use common::{Running, TempDir, heavy, last_json, unique_ns, wait_for};
use shm_types::{GnssFix, MagSample, SampleHeader, WheelOdom};

const RECORD_S: &str = "8";

/// Per sensor: (service, the sample's t_meas and the bytes that identify it).
fn stream(log: &LogReader, service: &str) -> Vec<(u64, Vec<u8>)> {
    log.records_of(service)
        .map(|r| {
            let h = header_of(&r.bytes).expect("a sample header");
            (h.t_meas_ns, identity(r))
        })
        .collect()
}

/// What identifies a sample across runs: its payload, minus what depends on the replaying
/// process's own settings (a replayed magnetometer without the calibration, the GNSS origin).
fn identity(r: &LogRecord) -> Vec<u8> {
    if let Some(m) = r.decode::<MagSample>() {
        return m.raw_counts.iter().flat_map(|c| c.to_le_bytes()).collect();
    }
    if let Some(g) = r.decode::<GnssFix>() {
        return g.itow_ms.to_le_bytes().to_vec();
    }
    if let Some(o) = r.decode::<WheelOdom>() {
        let mut k = o.edges_total.to_le_bytes().to_vec();
        k.push(o.event);
        return k;
    }
    r.bytes[size_of::<SampleHeader>()..].to_vec()
}

/// Offsets of the replayed run's samples against the recorded ones, per sensor: checks that
/// they are the same samples in the same order with the recorded spacing, returns the shift
/// (replayed − recorded t_meas) of each.
fn shifts(recorded: &LogReader, replayed: &LogReader) -> Vec<(&'static str, i128)> {
    let mut out = Vec::new();
    for (name, svc) in [
        ("flow", "sensor/flow"),
        ("gnss", "sensor/gnss"),
        ("mag", "sensor/mag"),
        ("odom", "sensor/odom"),
    ] {
        let a = stream(recorded, svc);
        let b = stream(replayed, svc);
        assert!(
            a.len() > 10 && b.len() as f64 >= 0.9 * a.len() as f64,
            "{name}: {} recorded, {} replayed samples",
            a.len(),
            b.len()
        );
        let n = a.len().min(b.len());
        for i in 0..n {
            assert_eq!(
                a[i].1, b[i].1,
                "{name}: sample {i} differs (recorded t {} / replayed t {})",
                a[i].0, b[i].0
            );
        }
        let shift = b[0].0 as i128 - a[0].0 as i128;
        // The recorded t_meas spacing, exactly.
        let spread: Vec<i128> = (0..n)
            .map(|i| b[i].0 as i128 - a[i].0 as i128 - shift)
            .filter(|d| *d != 0)
            .collect();
        assert!(
            spread.is_empty(),
            "{name}: {} of {n} samples off the recorded spacing, e.g. {:?} ns",
            spread.len(),
            &spread[..spread.len().min(5)]
        );
        out.push((name, shift));
    }
    let flow = out[0].1;
    let report: Vec<String> = out
        .iter()
        .map(|(n, s)| format!("{n} {:+.3} ms", (*s - flow) as f64 * 1e-6))
        .collect();
    eprintln!(
        "replayed − recorded t_meas, relative to flow: {}",
        report.join(", ")
    );
    out
}

fn assert_aligned(shifts: &[(&str, i128)]) {
    let flow = shifts[0].1;
    for (name, s) in shifts {
        assert!(
            (s - flow).abs() <= 1_000_000,
            "{name} is {:+.3} ms off flow",
            (s - flow) as f64 * 1e-6
        );
    }
}

fn up(args: &[&str], timeout_s: u64) -> serde_json::Value {
    let r = Running::spawn(args);
    let (st, out, err) = r.finish(Duration::from_secs(timeout_s));
    assert!(st.success(), "agriloc {args:?} failed: {st}\n{err}");
    last_json(&out)
}

/// `agriloc up --replay REC --log LOG --json --quiet` in a namespace of its own: the run summary.
fn replay_recording(rec: &Path, log: &Path, ns: &str) -> serde_json::Value {
    up(
        &[
            "up",
            "--replay",
            rec.to_str().unwrap(),
            "--log",
            log.to_str().unwrap(),
            "--json",
            "--quiet",
            "--ns",
            &unique_ns(ns),
        ],
        180,
    )
}

#[test]
fn a_multi_sensor_recording_replays_with_its_recorded_inter_sensor_timing() {
    let _g = heavy();
    let dir = TempDir::new("replayclock");
    let d = dir.0.display();
    let sensors = ["gnss", "flow", "mag", "odom"];
    let mut rec = format!(
        "[pipeline]\nscenario = \"demo\"\nseed = 4\nlog = \"{d}/rec.mcap\"\nguidance = false\n"
    );
    let mut play =
        format!("[pipeline]\nscenario = \"demo\"\nlog = \"{d}/play.mcap\"\nguidance = false\n");
    for s in sensors {
        rec.push_str(&format!(
            "[sensors.{s}]\nbackend = \"sim\"\ncapture = \"{d}/{s}.cap\"\n"
        ));
        // Every replay backend at its defaults.
        play.push_str(&format!(
            "[sensors.{s}]\nbackend = \"replay\"\nfile = \"{d}/{s}.cap\"\n"
        ));
    }
    std::fs::write(dir.path("rec.toml"), rec).unwrap();
    std::fs::write(dir.path("play.toml"), play).unwrap();
    let rec_toml = dir.path("rec.toml");
    let play_toml = dir.path("play.toml");
    up(
        &[
            "up",
            rec_toml.to_str().unwrap(),
            "--duration",
            RECORD_S,
            "--json",
            "--quiet",
            "--ns",
            &unique_ns("clockrec"),
        ],
        180,
    );
    let j = up(
        &[
            "up",
            play_toml.to_str().unwrap(),
            "--duration",
            "10",
            "--json",
            "--quiet",
            "--ns",
            &unique_ns("clockplay"),
        ],
        180,
    );
    let a = read_log(dir.path("rec.mcap")).unwrap();
    let b = read_log(dir.path("play.mcap")).unwrap();
    let s = shifts(&a, &b);
    assert_aligned(&s);
    // Health shows the alignment each replay measured.
    for name in sensors {
        let c = &j["processes"][name]["counters"];
        let late = c["replay_late_max_us"].as_i64();
        assert!(late.is_some(), "{name}: no replay_late_max_us in {c}");
        assert_eq!(
            c["replay_shift_ns"].as_i64(),
            j["processes"]["flow"]["counters"]["replay_shift_ns"].as_i64(),
            "{name}: shift differs from flow's: {c}"
        );
    }
}

/// The recorded run's inputs as the replayed run saw them, moved back by `shift` onto the
/// recording's clock, in a log that holds the recorded run's poses and configuration.
fn inputs_of_replayed_run(recorded: &LogReader, replayed: &LogReader, shift: i128, out: &Path) {
    use agriloc_consumers::logfile::{LogCompression, LogWriter, logged_services};
    let services = logged_services();
    let run = recorded
        .metadata(agriloc_consumers::logfile::METADATA_RUN)
        .cloned()
        .unwrap_or_default();
    let f = std::fs::File::create(out).unwrap();
    let mut w = LogWriter::new(
        std::io::BufWriter::new(f),
        LogCompression::None,
        "roundtrip",
        &services,
        &run,
    )
    .unwrap();
    let index = |svc: &str| services.iter().position(|s| s.path == svc).unwrap();
    // Poses from the recorded run, inputs from the replayed one.
    let pose = index("fusion/pose");
    for r in recorded.records_of("fusion/pose") {
        w.write(
            pose,
            r.log_time_ns,
            r.publish_time_ns,
            r.sequence as u64,
            &r.bytes,
        )
        .unwrap();
    }
    for svc in ["sensor/gnss", "sensor/flow", "sensor/mag", "sensor/odom"] {
        let i = index(svc);
        for r in replayed.records_of(svc) {
            let mut bytes = r.bytes.clone();
            let h = header_of(&bytes).unwrap();
            let t = (h.t_meas_ns as i128 - shift) as u64;
            bytes[8..16].copy_from_slice(&t.to_le_bytes());
            w.write(
                i,
                r.log_time_ns,
                r.publish_time_ns,
                r.sequence as u64,
                &bytes,
            )
            .unwrap();
        }
    }
    w.finish(Default::default()).unwrap();
}

#[test]
fn a_field_day_records_and_replays_in_one_command_to_identical_poses() {
    let _g = heavy();
    let dir = TempDir::new("fieldday");
    let rec = dir.path("day1");
    let pipe = concat!(env!("CARGO_MANIFEST_DIR"), "/config/pipelines/sim.toml");
    up(
        &[
            "up",
            pipe,
            "--record",
            rec.to_str().unwrap(),
            "--duration",
            RECORD_S,
            "--json",
            "--quiet",
            "--ns",
            &unique_ns("dayrec"),
        ],
        180,
    );
    let manifest = std::fs::read_to_string(rec.join("manifest.toml")).unwrap();
    for s in ["gnss", "flow", "mag", "odom"] {
        assert!(
            manifest.contains(&format!("[sensors.{s}]")),
            "{s} missing from the manifest:\n{manifest}"
        );
    }
    // Nothing recorded is ever overwritten: a second recording into the same directory is
    // refused before anything starts.
    let before = std::fs::metadata(rec.join("run.mcap")).unwrap().len();
    let r = Running::spawn(&[
        "up",
        pipe,
        "--record",
        rec.to_str().unwrap(),
        "--duration",
        "2",
        "--quiet",
        "--ns",
        &unique_ns("dayrec2"),
    ]);
    let (st, _, err) = r.finish(Duration::from_secs(60));
    assert!(
        !st.success(),
        "recorded into a directory holding a recording"
    );
    assert!(err.contains("already holds a recording"), "{err}");
    assert_eq!(
        std::fs::metadata(rec.join("run.mcap")).unwrap().len(),
        before
    );

    // The replay: one command, every sensor from the recording.
    let play_log = dir.path("play.mcap");
    let j = replay_recording(&rec, &play_log, "dayplay");
    for s in ["gnss", "flow", "mag", "odom"] {
        assert_eq!(j["processes"][s]["backend"], "replay", "{s}: {j}");
    }
    let a = read_log(rec.join("run.mcap")).unwrap();
    let b = read_log(&play_log).unwrap();
    let s = shifts(&a, &b);
    assert_aligned(&s);

    // Offline: the replayed run's inputs, back on the recording's clock, with the recorded
    // run's poses (their schedule: watermarks and triggers) and configuration.
    let merged = dir.path("merged.mcap");
    inputs_of_replayed_run(&a, &b, s[0].1, &merged);
    let r = Running::spawn(&["replay", merged.to_str().unwrap(), "--json"]);
    let (st, out, err) = r.finish(Duration::from_secs(120));
    assert!(st.success(), "{err}");
    let rep = last_json(&out);
    let poses = rep["poses"].as_u64().unwrap();
    assert!(poses > 1500, "{rep}");
    // The replayed run stops with its files: the recorded run's last poses may have used
    // inputs after the end of the captures (odometer heartbeats, the last epoch).
    let identical = rep["identical"].as_u64().unwrap();
    let first_diff = rep["first_difference"]["pose"].as_u64().unwrap_or(poses);
    assert!(
        first_diff as f64 >= 0.97 * poses as f64 && identical as f64 >= 0.97 * poses as f64,
        "{rep}"
    );
    // And the replayed run itself is deterministic.
    let r = Running::spawn(&["replay", play_log.to_str().unwrap(), "--check", "--json"]);
    let (st, out, err) = r.finish(Duration::from_secs(120));
    assert!(st.success(), "{out}\n{err}");
}

/// A producer that dies while `agriloc up --record` runs is restarted by the supervisor and
/// finds its capture there: it writes the next segment (`flow.1.cap`) and never touches the
/// first, and `agriloc up --replay` plays both.
#[test]
fn a_producer_restarted_while_recording_keeps_its_first_capture_and_the_replay_plays_both() {
    use agriloc_producer_runtime::capture::{CaptureSensor, KEY_T0, parse_capture, read_capture};
    use shm_types::service::{FLOW, health};
    use shm_types::{Ipc, Namespace, Role};

    let _g = heavy();
    let dir = TempDir::new("recrestart");
    let rec = dir.path("day");
    let pipe = concat!(env!("CARGO_MANIFEST_DIR"), "/config/pipelines/sim.toml");
    let ns = unique_ns("recrestart");
    let run = Running::spawn(&[
        "up",
        pipe,
        "--record",
        rec.to_str().unwrap(),
        "--duration",
        "14",
        "--json",
        "--quiet",
        "--ns",
        &ns,
    ]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let flow_health = ipc.subscriber(&health(Role::Flow), 8).unwrap();
    let newest_pid = || {
        let mut pid = None;
        while let Ok(Some(h)) = flow_health.receive() {
            pid = Some(h.pid);
        }
        pid
    };
    let (first, second) = (rec.join("flow.cap"), rec.join("flow.1.cap"));
    let size = |p: &Path| std::fs::metadata(p).map_or(0, |m| m.len());
    // Over a second of frames (≈ 17 kB/s at 250 Hz) flushed into the first capture.
    wait_for(Duration::from_secs(60), "the flow capture", || {
        (size(&first) > 30_000).then_some(())
    });
    let pid = wait_for(Duration::from_secs(10), "flow health", newest_pid);
    // SAFETY: kill(2) on the flow producer the supervisor started.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);
    wait_for(
        Duration::from_secs(30),
        "the restarted flow producer",
        || newest_pid().filter(|&p| p != pid),
    );
    // The killed producer is reaped (the supervisor restarts only what it has reaped): what
    // its capture holds now is final.
    let kept = std::fs::read(&first).unwrap();
    wait_for(
        Duration::from_secs(30),
        "the restarted producer's capture",
        || (size(&second) > 30_000).then_some(()),
    );
    let (st, _, err) = run.finish(Duration::from_secs(120));
    assert!(st.success(), "the recording failed: {st}\n{err}");
    assert!(
        err.contains("writing segment 1 to") && err.contains("flow.1.cap"),
        "the new segment is announced:\n{err}"
    );

    assert_eq!(
        std::fs::read(&first).unwrap(),
        kept,
        "the first capture is untouched"
    );
    assert!(!rec.join("flow.2.cap").exists());
    let one = parse_capture("flow.cap", &kept).unwrap();
    let two = parse_capture("flow.1.cap", &std::fs::read(&second).unwrap()).unwrap();
    for c in [&one, &two] {
        assert_eq!(c.header.sensor, CaptureSensor::Px4flow);
    }
    assert_eq!(
        one.header.get::<u64>(KEY_T0).unwrap(),
        two.header.get::<u64>(KEY_T0).unwrap(),
        "both segments are on the recording's t0"
    );
    assert!(one.records.len() > 250 && two.records.len() > 250);
    assert!(
        one.records.last().unwrap().t_ns < two.records[0].t_ns,
        "the second segment follows the first"
    );
    let both = read_capture(&first).unwrap();
    assert_eq!(both.segments, 2);
    assert_eq!(both.records.len(), one.records.len() + two.records.len());

    // The replay plays both segments: more flow samples than the first one holds frames.
    let play_log = dir.path("play.mcap");
    let j = replay_recording(&rec, &play_log, "recrestart-play");
    assert_eq!(j["processes"]["flow"]["backend"], "replay", "{j}");
    let played = read_log(&play_log).unwrap().samples(&FLOW).unwrap().len();
    let frames = both.records.len();
    eprintln!(
        "flow: {} + {} frames recorded in two segments, {played} samples replayed",
        one.records.len(),
        two.records.len()
    );
    assert!(
        played as f64 >= 0.9 * frames as f64 && played > one.records.len() + two.records.len() / 2,
        "{played} flow samples replayed from {} + {} frames",
        one.records.len(),
        two.records.len()
    );
}

/// A measurement, not a check: the per-sensor shifts between a recorded run's log and a
/// replayed run's log (`AGRILOC_OFFSETS=recorded.mcap,replayed.mcap cargo test --release
/// --test record_replay -- --ignored --nocapture`).
#[test]
#[ignore = "needs AGRILOC_OFFSETS=recorded.mcap,replayed.mcap"]
fn offsets_between_two_logs() {
    let v = std::env::var("AGRILOC_OFFSETS").expect("AGRILOC_OFFSETS=recorded.mcap,replayed.mcap");
    let (a, b) = v.split_once(',').expect("two logs, comma-separated");
    shifts(&read_log(a).unwrap(), &read_log(b).unwrap());
}
