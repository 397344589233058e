//! A supervisor SIGKILLed mid-run and started again on the same log resumes the run (issue 9):
//! it says so in one line naming its dead predecessor, the simulated world continues at the
//! current scenario time (ground truth does not jump back to the start), the new fusion
//! warm-starts from the newest state in the log (a valid `MODE_WARM_START` pose within 2.5 s of
//! the restart), the summary names the resume, `replay --check` reproduces every fusion
//! generation of the run bit for bit, and a run that ended in order is not resumed.

mod common;

use std::time::Duration;

use common::{Running, TempDir, heavy, last_json, unique_ns, wait_for};
use shm_types::clock::monotonic_ns;
use shm_types::service::{POSE, TRUTH};
use shm_types::{FusionStatus, Ipc, Namespace, Role};

/// Processes (other than this one) whose command line names the namespace `ns`.
fn pipeline_pids(ns: &str) -> Vec<u32> {
    let own = std::process::id();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| *pid != own)
        .filter(|pid| {
            std::fs::read(format!("/proc/{pid}/cmdline")).is_ok_and(|c| {
                c.split(|b| *b == 0)
                    .collect::<Vec<_>>()
                    .windows(2)
                    .any(|w| w[0] == b"--ns" && w[1] == ns.as_bytes())
            })
        })
        .collect()
}

#[test]
fn a_supervisor_killed_mid_run_is_resumed_by_its_successor_warm_and_replayable() {
    let _g = heavy();
    let dir = TempDir::new("supervisor-resume");
    let ns = unique_ns("sup-resume");
    let log = dir.path("run.mcap");
    let log_s = log.to_str().unwrap().to_owned();
    let args = [
        "demo",
        "--duration",
        "30",
        "--quiet",
        "--json",
        "--ns",
        &ns,
        "--log",
        &log_s,
    ];
    let mut first = Running::spawn(&args);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let pose_sub = ipc.subscriber(&POSE, 1024).unwrap();
    let truth_sub = ipc.subscriber(&TRUTH, 1024).unwrap();
    let valid = |f: u32| f & FusionStatus::MODE_OUTPUT_VALID != 0;
    // Kill after 8 s of ground truth with valid poses: the robot is well on its way.
    let mut truth_n = 0u64;
    let mut last_truth = None;
    let mut old_fusion = 0u32;
    wait_for(
        Duration::from_secs(120),
        "8 s of truth and valid poses",
        || {
            while let Ok(Some(t)) = truth_sub.receive() {
                truth_n += 1;
                last_truth = Some(*t);
            }
            while let Ok(Some(p)) = pose_sub.receive() {
                if valid(p.status.flags) {
                    old_fusion = p.header.producer_pid;
                }
            }
            (truth_n > 2_000 && old_fusion != 0).then_some(())
        },
    );
    first.signal(libc::SIGKILL);
    first
        .wait_timeout(Duration::from_secs(10))
        .expect("the SIGKILLed supervisor is reaped");
    // Its children get SIGTERM (PR_SET_PDEATHSIG) and stop: wait until they did.
    wait_for(
        Duration::from_secs(20),
        "the old pipeline's processes to stop",
        || pipeline_pids(&ns).is_empty().then_some(()),
    );
    while let Ok(Some(t)) = truth_sub.receive() {
        last_truth = Some(*t);
    }
    let before = last_truth.expect("truth before the kill");

    let restart_ns = monotonic_ns();
    let second = Running::spawn(&args);
    // The first valid pose of the new fusion: warm-started, soon after the restart.
    let (pose, new_fusion) = wait_for(
        Duration::from_secs(60),
        "a valid pose of the new fusion",
        || {
            while let Ok(Some(p)) = pose_sub.receive() {
                if p.header.producer_pid != old_fusion && valid(p.status.flags) {
                    return Some((*p, p.header.producer_pid));
                }
            }
            None
        },
    );
    let after_s = pose.header.t_pub_ns.saturating_sub(restart_ns) as f64 * 1e-9;
    eprintln!(
        "first valid pose of the resumed run {after_s:.3} s after the restart: σ {:.3} m, flags {:#x}",
        pose.sigma_xy_m(),
        pose.status.flags
    );
    assert_ne!(
        pose.status.flags & FusionStatus::MODE_WARM_START,
        0,
        "the new fusion warm-started: flags {:#x}",
        pose.status.flags
    );
    assert!(
        after_s <= 2.5,
        "first valid pose {after_s:.3} s after the restart"
    );
    // The world went on: the new truth continues the old one's path (no jump back to the start).
    let resumed = wait_for(Duration::from_secs(30), "truth of the resumed run", || {
        truth_sub.receive().ok().flatten().map(|t| *t)
    });
    let dt_s = (resumed.header.t_meas_ns - before.header.t_meas_ns) as f64 * 1e-9;
    let jump_m = (resumed.x_m - before.x_m).hypot(resumed.y_m - before.y_m);
    eprintln!(
        "truth across the restart: {:.2} m → {:.2} m of path, moved {jump_m:.2} m in {dt_s:.2} s",
        before.distance_m, resumed.distance_m
    );
    assert!(
        dt_s > 0.0 && resumed.distance_m >= before.distance_m,
        "scenario time went back"
    );
    assert!(
        jump_m <= 2.0 * dt_s + 0.1,
        "truth jumped {jump_m:.2} m in {dt_s:.2} s"
    );

    let (st, out, err) = second.finish(Duration::from_secs(120));
    assert!(st.success(), "resumed demo failed: {st}\n{err}");
    let line = err
        .lines()
        .find(|l| l.starts_with("[supervisor] resuming run of"))
        .unwrap_or_else(|| panic!("no resume line:\n{err}"));
    assert!(
        line.contains(&format!("previous supervisor (pid {}) gone", first.pid()))
            && line.contains("(warm start)"),
        "{line}"
    );
    let j = last_json(&out);
    assert_eq!(
        j["resumed"]["previous_supervisor_pid"].as_u64(),
        Some(u64::from(first.pid())),
        "{}",
        j["resumed"]
    );
    assert_eq!(
        j["resumed"]["fusion_state_from_pid"].as_u64(),
        Some(u64::from(old_fusion))
    );
    assert!(
        j["events"]
            .as_array()
            .unwrap()
            .iter()
            .any(|e| e.as_str().is_some_and(|e| e.starts_with("resuming run"))),
        "{}",
        j["events"]
    );

    // One run over both supervisors' segments; every fusion generation replays bit for bit.
    let r = Running::spawn(&["replay", &log_s, "--check", "--json"]);
    let (st, out, err) = r.finish(Duration::from_secs(120));
    let j = last_json(&out);
    eprintln!("replay --check: {}", j["verdict"]);
    assert!(st.success(), "replay --check failed:\n{out}\n{err}");
    let gens = j["generations"].as_array().unwrap();
    assert!(gens.len() >= 2, "{j}");
    let warm = gens
        .iter()
        .find(|g| g["pid"].as_u64() == Some(u64::from(new_fusion)))
        .unwrap_or_else(|| panic!("the new fusion's generation in the replay: {j}"));
    assert_eq!(
        warm["warm_from_pid"].as_u64(),
        Some(u64::from(old_fusion)),
        "{j}"
    );
    for g in gens {
        assert_eq!(g["identical"], g["poses"], "{g}");
    }

    // That run ended in order (its --duration): a supervisor started on the log now starts a
    // new run, in a new segment, and says why.
    let third = Running::spawn(&[
        "demo",
        "--duration",
        "1",
        "--quiet",
        "--ns",
        &ns,
        "--log",
        &log_s,
    ]);
    let (st, _, err) = third.finish(Duration::from_secs(120));
    assert!(st.success(), "{err}");
    assert!(
        err.contains("not resumed (it ended in order)") && !err.contains("resuming run"),
        "{err}"
    );
}
