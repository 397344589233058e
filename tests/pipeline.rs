//! The whole pipeline as separate OS processes over iceoryx2: what flows, at what rate, how
//! well it follows the ground truth, and what happens when a producer dies or is swapped.

mod common;

use std::time::Duration;

use common::{Running, TempDir, heavy, last_json, unique_ns, wait_for};
use shm_types::service::{GNSS, POSE, health};
use shm_types::{Backend, FusionStatus, Ipc, Namespace, Role};

const DEMO_S: f64 = 20.0;

#[test]
fn demo_runs_every_service_at_its_rate_and_follows_the_truth() {
    let _g = heavy();
    let dir = TempDir::new("demo");
    let ns = unique_ns("demo");
    let log = dir.path("run.mcap");
    let r = Running::spawn(&[
        "demo",
        "--duration",
        &DEMO_S.to_string(),
        "--json",
        "--quiet",
        "--ns",
        &ns,
        "--log",
        log.to_str().unwrap(),
    ]);
    let (st, out, err) = r.finish(Duration::from_secs(180));
    assert!(st.success(), "demo failed: {st}\n{err}");
    let j = last_json(&out);

    // Every service carries data at its rate (±5 %; GNSS ±1 epoch), with no sequence gaps.
    for (svc, rate_hz) in [
        ("sensor/flow", 250.0),
        ("sensor/gnss", 5.0),
        ("sensor/mag", 75.0),
        ("sim/truth", 250.0),
    ] {
        let n = j["services"][svc]["samples"]
            .as_f64()
            .unwrap_or_else(|| panic!("no {svc} in {j}"));
        let expected = rate_hz * DEMO_S;
        let tol = (expected * 0.05).max(2.0);
        assert!(
            (n - expected).abs() <= tol,
            "{svc}: {n} samples, expected {expected} ± {tol}"
        );
        assert_eq!(
            j["services"][svc]["gaps"].as_u64(),
            Some(0),
            "{svc} has sequence gaps: {j}"
        );
    }
    // Fusion steps on every flow sample (plus 4 ms timer steps while no flow arrives, before the
    // producers start): one pose per step.
    let steps = j["processes"]["fusion"]["counters"]["steps"]
        .as_f64()
        .unwrap();
    let timer_steps = j["processes"]["fusion"]["counters"]["timer_steps"]
        .as_f64()
        .unwrap();
    let poses = j["services"]["fusion/pose"]["samples"].as_f64().unwrap();
    let flows = j["services"]["sensor/flow"]["samples"].as_f64().unwrap();
    assert_eq!(poses, steps, "one pose per step");
    assert!(
        (steps - timer_steps - flows).abs() <= 2.0,
        "flow-triggered steps {} vs {flows} flow samples",
        steps - timer_steps
    );
    assert_eq!(j["services"]["fusion/pose"]["gaps"].as_u64(), Some(0));
    assert_eq!(
        j["processes"]["fusion"]["counters"]["steps_that_allocated"].as_f64(),
        Some(0.0),
        "the fusion loop allocated"
    );

    // The wheel reports each magnet edge (~5/s at 0.8 m/s) plus heartbeats while slow.
    let odom = j["services"]["sensor/odom"]["samples"].as_f64().unwrap();
    assert!(odom >= 3.0 * DEMO_S, "odometer: {odom} samples");

    // The first 20 s of the demo scenario are RTK fixed: centimetres.
    let rms = j["rms_error_m"].as_f64().expect("rms_error_m");
    let fin = j["final_error_m"].as_f64().expect("final_error_m");
    assert!(rms.is_finite() && rms < 0.05, "RMS error {rms} m");
    assert!(fin.is_finite() && fin < 0.10, "final error {fin} m");

    // Latency percentiles for the hops.
    let e2e = &j["latency_us"]["end_to_end"];
    let p50 = e2e["p50"]
        .as_f64()
        .unwrap_or_else(|| panic!("no end_to_end latency in {j}"));
    assert!(p50 > 0.0 && p50 < 20_000.0, "end-to-end p50 {p50} µs");
    assert!(
        std::fs::metadata(&log)
            .map(|m| m.len() > 100_000)
            .unwrap_or(false),
        "no MCAP log"
    );

    // Determinism, live vs replayed: the core run again on the logged inputs (with the fusion
    // configuration the log records) reproduces every published pose bit for bit.
    let r = Running::spawn(&["replay", log.to_str().unwrap(), "--check", "--json"]);
    let (st, out, err) = r.finish(Duration::from_secs(60));
    assert!(st.success(), "replay check failed:\n{out}\n{err}");
    let rep = last_json(&out);
    assert_eq!(rep["identical"], rep["poses"], "{rep}");
    assert!(
        rep["poses"].as_u64().unwrap() as f64 >= 250.0 * DEMO_S * 0.95,
        "{rep}"
    );
    assert_eq!(rep["fusion_config"], "the log's agriloc.run metadata");
}

/// Subscribes to the pose in `ns` and returns the GNSS source state of the newest pose.
fn gnss_state(sub: &shm_types::Subscriber<shm_types::FusedPose>) -> Option<(u8, u64)> {
    let mut last = None;
    while let Ok(Some(p)) = sub.receive() {
        last = Some((p.status.source_state[0], p.header.seq));
    }
    last
}

#[test]
fn a_killed_producer_does_not_stop_fusion_and_its_restart_is_picked_up() {
    let _g = heavy();
    let ns = unique_ns("kill");
    let _sup = Running::spawn(&["demo", "--quiet", "--no-log", "--ns", &ns]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let poses = ipc.subscriber(&POSE, 64).unwrap();
    let gnss_health = ipc.subscriber(&health(Role::Gnss), 8).unwrap();

    wait_for(Duration::from_secs(60), "GNSS fused", || {
        gnss_state(&poses).filter(|(s, _)| *s == FusionStatus::SOURCE_OK)
    });
    let pid = wait_for(Duration::from_secs(10), "a GNSS health report", || {
        let mut pid = None;
        while let Ok(Some(h)) = gnss_health.receive() {
            pid = Some(h.pid);
        }
        pid
    });
    // SAFETY: kill(2) on the GNSS producer the supervisor started.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);

    // Fusion keeps publishing and marks GNSS lost …
    let (_, seq_lost) = wait_for(Duration::from_secs(30), "GNSS marked lost", || {
        gnss_state(&poses).filter(|(s, _)| *s == FusionStatus::SOURCE_LOST)
    });
    // … and picks the restarted producer up again.
    let (_, seq_back) = wait_for(Duration::from_secs(60), "GNSS fused again", || {
        gnss_state(&poses).filter(|(s, _)| *s == FusionStatus::SOURCE_OK)
    });
    assert!(
        seq_back > seq_lost + 100,
        "fusion kept publishing: pose seq {seq_lost} → {seq_back}"
    );
    let new_pid = wait_for(
        Duration::from_secs(10),
        "the restarted producer's health",
        || {
            let mut p = None;
            while let Ok(Some(h)) = gnss_health.receive() {
                p = Some(h.pid);
            }
            p.filter(|&p| p != pid)
        },
    );
    assert_ne!(new_pid, pid);
}

#[test]
fn swap_replaces_one_producer_while_fusion_keeps_running() {
    let _g = heavy();
    let ns = unique_ns("swap");
    let _sup = Running::spawn(&["demo", "--quiet", "--no-log", "--ns", &ns]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let poses = ipc.subscriber(&POSE, 64).unwrap();
    let fixes = ipc.subscriber(&GNSS, 32).unwrap();
    wait_for(Duration::from_secs(60), "GNSS fused", || {
        gnss_state(&poses).filter(|(s, _)| *s == FusionStatus::SOURCE_OK)
    });
    let (_, seq_before) = gnss_state(&poses).unwrap_or((0, 0));

    let log = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/ubx/gpsd/ublox-neo-m8p.log"
    );
    let r = Running::spawn(&[
        "swap",
        "gnss",
        "replay",
        &format!("file={log}"),
        "speed=real",
        "--ns",
        &ns,
    ]);
    let (st, out, err) = r.finish(Duration::from_secs(60));
    assert!(st.success(), "swap failed: {err}");
    assert!(out.contains("gnss now runs backend replay"), "{out}");

    // Fixes now come from the replay, and fusion never stopped.
    wait_for(Duration::from_secs(20), "a replayed fix", || {
        let mut got = None;
        while let Ok(Some(f)) = fixes.receive() {
            if f.header.backend() == Backend::Replay {
                got = Some(f.itow_ms);
            }
        }
        got
    });
    let (_, seq_after) = wait_for(Duration::from_secs(10), "poses after the swap", || {
        gnss_state(&poses)
    });
    assert!(
        seq_after > seq_before,
        "pose seq {seq_before} → {seq_after}"
    );

    // A bad swap is refused before the running producer is touched.
    let r = Running::spawn(&["swap", "gnss", "replay", "no_such_key=1", "--ns", &ns]);
    let (st, _, err) = r.finish(Duration::from_secs(30));
    assert!(!st.success());
    assert!(err.contains("no_such_key"), "{err}");
}

#[test]
fn a_bad_pipeline_file_stops_start_up_with_the_line_at_fault() {
    let dir = TempDir::new("badpipe");
    let p = dir.path("bad.toml");
    std::fs::write(
        &p,
        "[pipeline]\nseed = 1\n\n[sensors.gnss]\nbackend = \"sim\"\nbaudrate = 9600\n",
    )
    .unwrap();
    let r = Running::spawn(&["up", p.to_str().unwrap(), "--ns", &unique_ns("badpipe")]);
    let (st, _, err) = r.finish(Duration::from_secs(30));
    assert!(!st.success());
    let expected = format!("{}:6: sensors.gnss.baudrate", p.display());
    assert!(err.contains(&expected), "expected {expected:?} in:\n{err}");
    assert_eq!(err.trim().lines().count(), 1, "one line, no panic:\n{err}");
}

#[test]
fn a_second_supervisor_in_the_same_namespace_is_refused() {
    let _g = heavy();
    let ns = unique_ns("twice");
    let _first = Running::spawn(&["demo", "--quiet", "--no-log", "--ns", &ns]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let poses = ipc.subscriber(&POSE, 8).unwrap();
    wait_for(
        Duration::from_secs(60),
        "the first pipeline's poses",
        || gnss_state(&poses),
    );
    let r = Running::spawn(&[
        "demo",
        "--quiet",
        "--no-log",
        "--ns",
        &ns,
        "--duration",
        "5",
    ]);
    let (st, _, err) = r.finish(Duration::from_secs(60));
    assert!(!st.success());
    assert!(
        err.contains("another agriloc supervisor is running"),
        "{err}"
    );
}
