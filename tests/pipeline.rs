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
    // Every process installs agriloc's iceoryx2 config globally: no lookup on disk, no warning.
    assert!(
        !err.contains("No config file was loaded"),
        "iceoryx2 fell back to its global config:\n{err}"
    );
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
    // A flow sample that arrives after a timer step already passed its time (the flow producer
    // was descheduled > 8 ms on this shared machine) is fused but gets no pose of its own:
    // counted as skipped. Every flow sample is one or the other.
    let skipped = j["processes"]["fusion"]["counters"]["skipped_triggers"]
        .as_f64()
        .unwrap();
    assert_eq!(poses, steps, "one pose per step");
    assert!(
        (steps - timer_steps + skipped - flows).abs() <= 2.0,
        "flow-triggered steps {} + {skipped} skipped vs {flows} flow samples",
        steps - timer_steps
    );
    assert!(
        skipped <= flows * 0.01,
        "{skipped} of {flows} flow samples got no pose of their own"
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

    // The truth evaluation saw (nearly) every pose and skipped none for being non-finite: a
    // filter that emits NaN or never flags its output valid cannot pass on RMS alone.
    let count = |k: &str| {
        j[k].as_f64()
            .unwrap_or_else(|| panic!("no {k} in the summary: {j}"))
    };
    let skipped = |k: &str| {
        j["error_skipped"][k]
            .as_f64()
            .unwrap_or_else(|| panic!("no error_skipped.{k} in the summary: {j}"))
    };
    let seen = count("error_poses_seen");
    let evaluated = count("error_samples");
    let startup = skipped("startup");
    // (status subscribes a moment after fusion starts publishing)
    assert!(
        seen >= 0.98 * poses,
        "the evaluator saw {seen} of {poses} poses"
    );
    assert_eq!(skipped("nonfinite"), 0.0, "non-finite poses: {j}");
    assert_eq!(
        j["processes"]["guidance"]["counters"]["nonfinite_poses"].as_f64(),
        Some(0.0),
        "guidance saw non-finite poses"
    );
    // Start-up (not yet valid) is the timer-driven wait for the producers plus initialisation.
    assert!(
        startup <= 0.2 * poses,
        "{startup} of {poses} poses before the output became valid"
    );
    assert!(
        evaluated >= 0.9 * (seen - startup),
        "{evaluated} poses evaluated of {seen} seen ({startup} start-up): {j}"
    );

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

/// GNSS's lost timeout (`fusion/core` `SourceTimeouts::GNSS`, the demo sets no other).
const GNSS_LOST_S: f64 = 1.0;

// The supervisor restarts a dead producer after 250 ms, so the new GNSS producer may publish
// before fusion's 1 s lost timeout: whether GNSS is ever marked lost is a race this test does
// not bet on. What it proves instead holds either way: fusion publishes every pose throughout;
// no pose calls GNSS OK once the old producer's last fix is older than the lost timeout and the
// new one has not published; and fusion takes the restarted producer's fixes (its health counts
// a new GNSS publisher generation, and a pose that only the new fixes can back says OK).
#[test]
fn a_killed_producer_does_not_stop_fusion_and_its_restart_is_picked_up() {
    let _g = heavy();
    let ns = unique_ns("kill");
    let _sup = Running::spawn(&["demo", "--quiet", "--no-log", "--ns", &ns]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let poses = ipc.subscriber(&POSE, 256).unwrap();
    let fixes = ipc.subscriber(&GNSS, 64).unwrap();
    let gnss_health = ipc.subscriber(&health(Role::Gnss), 8).unwrap();
    let fusion_health = ipc.subscriber(&health(Role::Fusion), 8).unwrap();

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
    let generation_before = wait_for(Duration::from_secs(10), "fusion's gnss_generation", || {
        health_counter(&fusion_health, "gnss_generation").map(|(_, g)| g)
    });
    // Everything from here on is kept and judged at the end (the streams are read in turns, so
    // a condition on two of them is only decidable once both have been read past it).
    let mut old_fixes: Vec<u64> = Vec::new(); // t_meas_ns of the killed producer's fixes
    let mut new_fixes: Vec<(u32, u64, u64)> = Vec::new(); // (pid, t_meas_ns, t_pub_ns)
    let mut seen: Vec<(u64, u64, u64, u8)> = Vec::new(); // poses: (seq, t_meas, t_pub, gnss)
    let drain = |old: &mut Vec<u64>, new: &mut Vec<(u32, u64, u64)>| {
        while let Ok(Some(f)) = fixes.receive() {
            let h = f.header;
            if h.producer_pid == pid {
                old.push(h.t_meas_ns);
            } else {
                new.push((h.producer_pid, h.t_meas_ns, h.t_pub_ns));
            }
        }
    };
    drain(&mut old_fixes, &mut new_fixes);
    // SAFETY: kill(2) on the GNSS producer the supervisor started.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);
    let killed_at = shm_types::clock::monotonic_ns();

    let lost_ns = (GNSS_LOST_S * 1e9) as u64;
    let mut generation_after = generation_before;
    wait_for(
        Duration::from_secs(60),
        "fusion fusing the restarted GNSS producer",
        || {
            drain(&mut old_fixes, &mut new_fixes);
            while let Ok(Some(p)) = poses.receive() {
                let h = p.header;
                seen.push((h.seq, h.t_meas_ns, h.t_pub_ns, p.status.source_state[0]));
            }
            if let Some((_, g)) = health_counter(&fusion_health, "gnss_generation") {
                generation_after = g;
            }
            // Back: fusion counts the new generation, and a pose measured after the new
            // producer's first fix and past the old one's lost timeout calls GNSS OK.
            let (&last_old, &(_, first_new, _)) = (old_fixes.last()?, new_fixes.first()?);
            let backed_only_by_new = first_new.max(last_old + lost_ns);
            (generation_after > generation_before
                && seen
                    .iter()
                    .any(|&(_, t, _, g)| t > backed_only_by_new && g == FusionStatus::SOURCE_OK))
            .then_some(())
        },
    );
    let last_old = *old_fixes.last().unwrap();
    let (new_pid, first_new_meas, first_new_pub) = new_fixes[0];
    assert!(new_fixes.iter().all(|f| f.0 == new_pid), "one new producer");
    assert_eq!(
        generation_after,
        generation_before + 1,
        "fusion saw exactly one new GNSS publisher"
    );
    let gap_s = (first_new_meas - last_old) as f64 * 1e-9;
    let lost_seen = seen
        .iter()
        .any(|&(_, _, _, g)| g == FusionStatus::SOURCE_LOST);
    eprintln!(
        "GNSS gap {gap_s:.2} s between the killed producer's last fix and the new one's first; marked lost: {lost_seen}"
    );

    // Fusion kept publishing: every pose from the kill on, at its rate.
    let gaps = seen.windows(2).filter(|w| w[1].0 != w[0].0 + 1).count();
    assert_eq!(gaps, 0, "pose sequence gaps after the GNSS kill");
    let after_kill: Vec<_> = seen.iter().filter(|p| p.2 >= killed_at).collect();
    let (a, b) = (after_kill[0], after_kill[after_kill.len() - 1]);
    let span_s = (b.2 - a.2) as f64 * 1e-9;
    let rate_hz = (b.0 - a.0) as f64 / span_s;
    assert!(
        span_s > 0.5 && rate_hz >= 200.0,
        "{} poses over {span_s:.2} s after the kill: {rate_hz:.1} Hz",
        b.0 - a.0
    );
    // Nothing lies: no pose calls GNSS OK on a fix older than the lost timeout (with 0.25 s for
    // the fusion step's own timing) while the new producer had published nothing.
    let slack = 250_000_000;
    let stale_ok: Vec<_> = seen
        .iter()
        .filter(|&&(_, t, t_pub, g)| {
            g == FusionStatus::SOURCE_OK && t > last_old + lost_ns + slack && t_pub < first_new_pub
        })
        .collect();
    assert!(
        stale_ok.is_empty(),
        "{} poses call GNSS OK {:.2}+ s after the last fix, none newer yet: first {:?}",
        stale_ok.len(),
        GNSS_LOST_S + 0.25,
        stale_ok[0]
    );
    // A gap longer than the lost timeout shows as lost.
    if gap_s > GNSS_LOST_S + 0.5 {
        assert!(lost_seen, "a {gap_s:.2} s GNSS gap never marked lost");
    }
    let health_pid = wait_for(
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
    assert_eq!(
        health_pid, new_pid,
        "the new fixes come from the restarted producer"
    );
}

/// Drains `sub` and returns the newest report's counter `name` (and the report's pid).
fn health_counter(
    sub: &shm_types::Subscriber<shm_types::Health>,
    name: &str,
) -> Option<(u32, i64)> {
    let mut last = None;
    while let Ok(Some(h)) = sub.receive() {
        if let Some(v) = h.counter(name) {
            last = Some((h.pid, v));
        }
    }
    last
}

/// Sends SIGCONT to a process this test stopped, also when the test fails while it is stopped.
struct Resume(u32);

impl Resume {
    fn now(&self) {
        // SAFETY: kill(2) on the producer this test stopped.
        assert_eq!(unsafe { libc::kill(self.0 as i32, libc::SIGCONT) }, 0);
    }
}

impl Drop for Resume {
    fn drop(&mut self) {
        // SAFETY: as above; a second SIGCONT is harmless.
        unsafe { libc::kill(self.0 as i32, libc::SIGCONT) };
    }
}

// Flow is taken away by stopping its producer (SIGSTOP) rather than killing it: the supervisor
// restarts a dead producer after 250 ms, too soon for a rate measured over more than a second.
// The watchdog is set far out so that the stopped producer is not killed as hung; the test
// resumes it (SIGCONT) once it has seen 2 s of timer-driven poses with flow lost.
#[test]
fn without_flow_the_4_ms_timer_keeps_fusion_at_250_hz_until_flow_is_back() {
    let _g = heavy();
    let ns = unique_ns("timer");
    let _sup = Running::spawn(&[
        "demo",
        "--quiet",
        "--no-log",
        "--ns",
        &ns,
        "--watchdog-s",
        "60",
    ]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let poses = ipc.subscriber(&POSE, 256).unwrap();
    let flow_health = ipc.subscriber(&health(Role::Flow), 8).unwrap();
    let fusion_health = ipc.subscriber(&health(Role::Fusion), 8).unwrap();
    const FLOW: usize = 1;
    const STOPPED_S: f64 = 2.0;
    let flow_state = |sub: &shm_types::Subscriber<shm_types::FusedPose>| {
        let mut last = None;
        while let Ok(Some(p)) = sub.receive() {
            last = Some((p.status.source_state[FLOW], p.status.flags));
        }
        last
    };
    wait_for(Duration::from_secs(60), "flow fused", || {
        flow_state(&poses).filter(|(s, f)| {
            *s == FusionStatus::SOURCE_OK && f & FusionStatus::MODE_TIMER_TICK == 0
        })
    });
    let pid = wait_for(Duration::from_secs(10), "a flow health report", || {
        let mut pid = None;
        while let Ok(Some(h)) = flow_health.receive() {
            pid = Some(h.pid);
        }
        pid
    });
    let (_, timer_before) = wait_for(Duration::from_secs(10), "fusion's timer_steps", || {
        health_counter(&fusion_health, "timer_steps")
    });
    // SAFETY: kill(2) on the flow producer the supervisor started.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGSTOP) }, 0);
    let resume = Resume(pid);

    // Timer-driven poses, flow marked lost: collect them until flow is fused again, and
    // measure their rate on the publish clock.
    let mut first: Option<(u64, u64)> = None; // (seq, t_pub_ns)
    let mut last: Option<(u64, u64)> = None;
    let mut lost_seen = false;
    let mut resumed = false;
    let mut prev_seq: Option<u64> = None;
    let mut gaps = 0u64;
    wait_for(Duration::from_secs(60), "flow fused again", || {
        while let Ok(Some(p)) = poses.receive() {
            let seq = p.header.seq;
            if prev_seq.is_some_and(|q| seq != q + 1) {
                gaps += 1;
            }
            prev_seq = Some(seq);
            let state = p.status.source_state[FLOW];
            let timer = p.status.flags & FusionStatus::MODE_TIMER_TICK != 0;
            if state == FusionStatus::SOURCE_LOST && timer {
                lost_seen = true;
                first.get_or_insert((seq, p.header.t_pub_ns));
                last = Some((seq, p.header.t_pub_ns));
            }
            if lost_seen && state == FusionStatus::SOURCE_OK && !timer {
                assert!(resumed, "flow fused again while its producer was stopped");
                return Some(());
            }
        }
        if !resumed
            && let (Some((_, t0)), Some((_, t1))) = (first, last)
            && (t1 - t0) as f64 * 1e-9 >= STOPPED_S
        {
            resume.now();
            resumed = true;
        }
        None
    });
    let ((s0, t0), (s1, t1)) = (first.unwrap(), last.unwrap());
    let span_s = (t1 - t0) as f64 * 1e-9;
    let rate_hz = (s1 - s0) as f64 / span_s;
    assert!(span_s >= STOPPED_S, "flow was lost for only {span_s:.2} s");
    assert!(
        (200.0..=300.0).contains(&rate_hz),
        "{} timer poses over {span_s:.2} s: {rate_hz:.1} Hz",
        s1 - s0
    );
    assert_eq!(gaps, 0, "pose sequence gaps while flow was lost");
    let (_, timer_after) = wait_for(Duration::from_secs(10), "fusion's timer_steps", || {
        health_counter(&fusion_health, "timer_steps").filter(|(_, v)| *v > timer_before)
    });
    assert!(
        (timer_after - timer_before) as f64 >= 0.9 * (s1 - s0) as f64,
        "timer_steps {timer_before} → {timer_after} for {} timer poses",
        s1 - s0
    );
    // Flow is back from the producer that was stopped (not a restart after a watchdog kill).
    let health_pid = wait_for(Duration::from_secs(10), "the resumed flow producer", || {
        let mut p = None;
        while let Ok(Some(h)) = flow_health.receive() {
            p = Some(h.pid);
        }
        p
    });
    assert_eq!(health_pid, pid);
}

#[test]
fn swap_replaces_one_producer_while_fusion_keeps_running() {
    let _g = heavy();
    let ns = unique_ns("swap");
    let _sup = Running::spawn(&["demo", "--quiet", "--no-log", "--ns", &ns]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let poses = ipc.subscriber(&POSE, 256).unwrap();
    let fixes = ipc.subscriber(&GNSS, 32).unwrap();
    let fusion_health = ipc.subscriber(&health(Role::Fusion), 8).unwrap();
    let sup_health = ipc.subscriber(&health(Role::Supervisor), 8).unwrap();
    wait_for(Duration::from_secs(60), "GNSS fused", || {
        gnss_state(&poses).filter(|(s, _)| *s == FusionStatus::SOURCE_OK)
    });
    let (fusion_pid, fusion_steps) = wait_for(Duration::from_secs(10), "fusion's health", || {
        health_counter(&fusion_health, "steps")
    });
    let (_, restarts) = wait_for(Duration::from_secs(10), "the supervisor's health", || {
        health_counter(&sup_health, "restarts")
    });

    // Every pose from here on: (seq, t_pub_ns) of the first and last, and sequence gaps.
    struct Track {
        first: Option<(u64, u64)>,
        last: Option<(u64, u64)>,
        gaps: u64,
    }
    let mut track = Track {
        first: None,
        last: None,
        gaps: 0,
    };
    let drain = |track: &mut Track| {
        while let Ok(Some(p)) = poses.receive() {
            let now = (p.header.seq, p.header.t_pub_ns);
            if track.last.is_some_and(|(q, _)| now.0 != q + 1) {
                track.gaps += 1;
            }
            track.first.get_or_insert(now);
            track.last = Some(now);
        }
    };

    let log = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/ubx/gpsd/ublox-neo-m8p.log"
    );
    let mut r = Running::spawn(&[
        "swap",
        "gnss",
        "replay",
        &format!("file={log}"),
        "speed=real",
        "--ns",
        &ns,
    ]);
    // Keep reading poses while the swap runs (the subscriber's queue holds 1 s).
    wait_for(Duration::from_secs(60), "the swap command", || {
        drain(&mut track);
        r.child.try_wait().ok().flatten()
    });
    let (st, out, err) = r.finish(Duration::from_secs(10));
    assert!(st.success(), "swap failed: {err}");
    assert!(out.contains("gnss now runs backend replay"), "{out}");

    // Fixes now come from the replay, and fusion never stopped.
    wait_for(Duration::from_secs(20), "a replayed fix", || {
        drain(&mut track);
        let mut got = None;
        while let Ok(Some(f)) = fixes.receive() {
            if f.header.backend() == Backend::Replay {
                got = Some(f.itow_ms);
            }
        }
        got
    });
    // A couple of seconds of poses after the swap.
    let t_swapped = track.last.map_or(0, |(_, t)| t);
    wait_for(
        Duration::from_secs(20),
        "2 s of poses after the swap",
        || {
            drain(&mut track);
            track
                .last
                .filter(|(_, t)| t.saturating_sub(t_swapped) > 2_000_000_000)
        },
    );
    let ((s0, t0), (s1, t1)) = (track.first.unwrap(), track.last.unwrap());
    let elapsed_s = (t1 - t0) as f64 * 1e-9;
    let expected = 250.0 * elapsed_s;
    assert_eq!(track.gaps, 0, "pose sequence gaps across the swap");
    assert!(
        ((s1 - s0) as f64 - expected).abs() <= 0.2 * expected,
        "pose seq {s0} → {s1} over {elapsed_s:.2} s: expected about {expected:.0} poses"
    );
    let (pid_after, steps_after) = wait_for(Duration::from_secs(10), "fusion's health", || {
        health_counter(&fusion_health, "steps").filter(|(_, s)| *s > fusion_steps)
    });
    assert_eq!(pid_after, fusion_pid, "fusion was restarted by the swap");
    assert!(steps_after > fusion_steps);
    let (_, restarts_after) = wait_for(Duration::from_secs(10), "the supervisor's health", || {
        health_counter(&sup_health, "restarts")
    });
    assert_eq!(
        restarts_after, restarts,
        "a process was restarted during the swap"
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

#[test]
fn a_duration_that_is_not_a_positive_number_is_refused_before_anything_starts() {
    let sim = concat!(env!("CARGO_MANIFEST_DIR"), "/config/pipelines/sim.toml");
    let ns = unique_ns("baddur");
    for (cmd, arg) in [
        ("demo", "--duration=nan"),
        ("demo", "--duration=-3"),
        ("demo", "--duration=0"),
        ("up", "--duration=inf"),
        ("up", "--duration=-3"),
    ] {
        let mut args = vec![cmd];
        if cmd == "up" {
            args.push(sim);
        }
        args.extend([arg, "--quiet", "--ns", &ns]);
        let r = Running::spawn(&args);
        let (st, _, err) = r.finish(Duration::from_secs(30));
        assert!(!st.success(), "{args:?} was accepted:\n{err}");
        assert!(
            err.contains("--duration") && err.contains("must be a finite number of seconds > 0"),
            "{args:?}: {err}"
        );
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: one line:\n{err}");
    }
}

#[test]
fn the_capture_flag_reaches_each_sensors_capture_setting() {
    let dir = TempDir::new("capture");
    let ns = unique_ns("capture");
    // (role, first words of the capture header, data lines at least, seconds of sim: the
    // robot starts from rest, so the wheel's first magnet edge takes a while)
    for (sensor, magic, min_lines, duration) in [
        ("flow", "# agriloc-capture v1 px4flow", 100, "1.5"),
        ("mag", "# agriloc-capture v1 hmc5883l", 30, "1.5"),
        ("gnss", "# agriloc-capture v1 gnss", 1, "1.5"),
        ("odom", "# agriloc-capture v1 odometer", 2, "5"),
    ] {
        let path = dir.path(&format!("{sensor}.cap"));
        let r = Running::spawn(&[
            "producer",
            sensor,
            "--ns",
            &ns,
            "--duration",
            duration,
            "--capture",
            path.to_str().unwrap(),
        ]);
        let (st, _, err) = r.finish(Duration::from_secs(60));
        assert!(st.success(), "{sensor} --capture failed: {err}");
        let text = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{sensor}: no capture at {}: {e}", path.display()));
        assert!(
            text.starts_with(magic),
            "{sensor}: {:?}",
            text.lines().next()
        );
        let data = text
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .count();
        assert!(data >= min_lines, "{sensor}: {data} data lines");
    }

    // A replayed flow capture can itself be captured (the replay feeds the same driver).
    let again = dir.path("flow-again.cap");
    let r = Running::spawn(&[
        "producer",
        "flow",
        "backend=replay",
        &format!("file={}", dir.path("flow.cap").display()),
        "--ns",
        &ns,
        "--duration",
        "1",
        "--capture",
        again.to_str().unwrap(),
    ]);
    let (st, _, err) = r.finish(Duration::from_secs(60));
    assert!(st.success(), "flow replay --capture failed: {err}");
    assert!(
        std::fs::read_to_string(&again)
            .is_ok_and(|t| t.starts_with("# agriloc-capture v1 px4flow")),
        "no capture of the replay"
    );

    // Backends that cannot capture refuse, in one line naming the flag or the file's line.
    let log = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../shared/data/ubx/gpsd/ublox-neo-m8p.log"
    );
    let cap = dir.path("x.cap");
    for args in [
        vec!["producer", "gnss", "backend=replay"],
        vec!["producer", "truth"],
    ] {
        let file = format!("file={log}");
        let mut a = args.clone();
        if args[1] == "gnss" {
            a.push(&file);
        }
        a.extend([
            "--ns",
            &ns,
            "--duration",
            "1",
            "--capture",
            cap.to_str().unwrap(),
        ]);
        let r = Running::spawn(&a);
        let (st, _, err) = r.finish(Duration::from_secs(30));
        assert!(!st.success(), "{a:?} was accepted");
        assert!(
            err.contains("--capture") && err.contains("capture"),
            "{a:?}: {err}"
        );
        assert_eq!(err.trim().lines().count(), 1, "{a:?}: one line:\n{err}");
        assert!(!cap.exists(), "{a:?} wrote a capture");
    }
    let p = dir.path("replay-capture.toml");
    std::fs::write(
        &p,
        format!(
            "[pipeline]\nseed = 1\n\n[sensors.gnss]\nbackend = \"replay\"\nfile = \"{log}\"\ncapture = \"y.cap\"\n"
        ),
    )
    .unwrap();
    let r = Running::spawn(&["up", p.to_str().unwrap(), "--ns", &ns]);
    let (st, _, err) = r.finish(Duration::from_secs(30));
    assert!(!st.success());
    let expected = format!(
        "{}:7: sensors.gnss.capture: gnss backend=replay cannot capture",
        p.display()
    );
    assert!(err.contains(&expected), "expected {expected:?} in:\n{err}");
}

/// Sets a path's modification time an hour back.
fn age_one_hour(p: &std::path::Path) {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(p.as_os_str().as_bytes()).unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs() as libc::time_t;
    let t = libc::timeval {
        tv_sec: now - 3600,
        tv_usec: 0,
    };
    // SAFETY: a valid C string and two timevals.
    assert_eq!(unsafe { libc::utimes(c.as_ptr(), [t, t].as_ptr()) }, 0);
}

#[test]
fn clean_works_under_a_custom_root_and_reports_what_it_cannot_remove() {
    let dir = TempDir::new("clean");
    let root = dir.path("iox2root");
    let cfg = dir.path("iceoryx2.toml");
    std::fs::write(
        &cfg,
        format!("[global]\nroot-path = \"{}/\"\n", root.display()),
    )
    .unwrap();
    let nodes = root.join("nodes");
    // A process killed while dropping its node: a directory with only its details file and no
    // monitor. iceoryx2 lists nodes by monitor, so only agriloc's scan finds it.
    let orphan = nodes.join("12345678901234567890");
    std::fs::create_dir_all(&orphan).unwrap();
    std::fs::write(orphan.join("iox2_node.details"), b"x").unwrap();
    age_one_hour(&orphan);
    // One that still holds a service tag is reported, not removed.
    let tagged = nodes.join("98765432109876543210");
    std::fs::create_dir_all(&tagged).unwrap();
    std::fs::write(tagged.join("iox2_0123abcd.service_tag"), b"").unwrap();
    age_one_hour(&tagged);

    let out = std::process::Command::new(common::exe())
        .args(["clean", "--ns", &unique_ns("clean")])
        .env("AGRILOC_IOX2_CONFIG", &cfg)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stdout}{stderr}");
    assert!(
        stdout.contains("removed the resources of 1 dead node(s)"),
        "{stdout}"
    );
    assert!(!orphan.exists(), "the orphan was not removed:\n{stdout}");
    assert!(tagged.exists());
    assert!(
        stdout.contains("node 98765432109876543210") && stdout.contains("still holds tags"),
        "{stdout}"
    );
    assert!(!stderr.contains("No config file was loaded"), "{stderr}");
}
