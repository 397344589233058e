//! Fusion warm start with real processes: `agriloc demo` (whose supervisor keeps fusion's
//! state while fusion is down and restarts failed children) on a scenario whose RTK fix is lost
//! at 9 s, fusion killed with SIGKILL inside that outage, the restarted fusion resumes from the
//! kept state and catches up on the streams' history — its first pose valid, marked
//! `MODE_WARM_START`, at most 2.5 s after the last one of its predecessor, every warm pose
//! inside its own 99.9 % ellipse around ground truth — and `replay --check` reproduces both
//! fusion generations bit for bit, each from its own start.

mod common;

use std::time::Duration;

use agriloc_consumers::logfile::read_run;
use common::{Running, TempDir, heavy, unique_ns, wait_for};
use shm_types::service::{FUSION_STATE, POSE, TRUTH, health};
use shm_types::{FusedPose, FusionState, FusionStatus, GroundTruth, Ipc, Namespace, Role};

/// The newest fusion health report's (pid, warm_start, generation, steps).
fn fusion_health(sub: &shm_types::Subscriber<shm_types::Health>) -> Option<(u32, i64, i64, i64)> {
    let mut v = None;
    while let Ok(Some(h)) = sub.receive() {
        v = Some((
            h.pid,
            h.counter("warm_start").unwrap_or(-1),
            h.counter("generation").unwrap_or(-1),
            h.counter("steps").unwrap_or(0),
        ));
    }
    v
}

/// Ground truth interpolated at `t_ns`.
fn truth_at(truth: &[GroundTruth], t_ns: u64) -> Option<(f64, f64)> {
    let i = truth.partition_point(|g| g.header.t_meas_ns < t_ns);
    let (a, b) = (truth.get(i.checked_sub(1)?)?, truth.get(i)?);
    let f = (t_ns - a.header.t_meas_ns) as f64
        / (b.header.t_meas_ns - a.header.t_meas_ns).max(1) as f64;
    Some((a.x_m + f * (b.x_m - a.x_m), a.y_m + f * (b.y_m - a.y_m)))
}

/// Squared Mahalanobis distance of the position error in the pose's own xy covariance.
fn nees_xy(p: &FusedPose, t: (f64, f64)) -> f64 {
    let (ex, ey) = (p.x_m - t.0, p.y_m - t.1);
    let (a, b, d) = (p.cov[0], p.cov[1], p.cov[6]);
    let det = a * d - b * b;
    (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / det
}

// The restarted fusion once reported (warm 1, generation -1): its health report's 64 counter
// slots were full (the late-input counters of the catch-up came first), so `generation` was
// dropped. Fusion now sets who it is before anything else; `counters_dropped` must not hide it.
#[test]
fn a_fusion_killed_in_an_rtk_outage_resumes_valid_at_once_and_both_generations_replay_bit_for_bit()
{
    let _g = heavy();
    let dir = TempDir::new("warm-start");
    let ns = unique_ns("warm-start");
    let log = dir.path("run.mcap");
    let log_s = log.to_str().unwrap().to_owned();
    let scenario = dir.path("outage.toml");
    std::fs::write(
        &scenario,
        // Flow read at the 25 Hz default: a restarted fusion's first flow trigger has a
        // mid-window time that can lie before its predecessor's last timer pose; pose time
        // must still go forward across generations (asserted below).
        "name = \"warm-outage\"\n[gnss]\nwindow = [{ from_s = 9.0, to_s = 300.0, state = \"none\" }]\n",
    )
    .unwrap();
    let demo = Running::spawn(&[
        "demo",
        "--duration",
        "30",
        "--quiet",
        "--ns",
        &ns,
        "--log",
        &log_s,
        "--scenario",
        scenario.to_str().unwrap(),
    ]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let fusion = ipc.subscriber(&health(Role::Fusion), 16).unwrap();
    let pose_sub = ipc.subscriber(&POSE, 256).unwrap();
    // Kill once the filter has been 2 s (pose time) without a fix, its output still valid.
    let mut outage_since = None;
    wait_for(
        Duration::from_secs(120),
        "2 s of valid poses in the RTK outage",
        || {
            while let Ok(Some(p)) = pose_sub.receive() {
                let valid = p.status.flags & FusionStatus::MODE_OUTPUT_VALID != 0;
                if p.status.rtk_state != 0 || !valid || p.t_last_abs_fix_ns == 0 {
                    outage_since = None;
                    continue;
                }
                let t0 = *outage_since.get_or_insert(p.header.t_meas_ns);
                if p.header.t_meas_ns - t0 > 2_000_000_000 {
                    return Some(());
                }
            }
            None
        },
    );
    let (pid, warm, generation, _) = wait_for(Duration::from_secs(10), "fusion health", || {
        fusion_health(&fusion)
    });
    assert_eq!((warm, generation), (0, 0), "the first fusion starts cold");
    // SAFETY: kill(2) on the fusion process the supervisor started.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0);
    let (pid2, warm, generation, _) =
        wait_for(Duration::from_secs(60), "the restarted fusion", || {
            fusion_health(&fusion).filter(|h| h.0 != pid && h.3 > 0)
        });
    assert_eq!((warm, generation), (1, 1), "the restarted fusion resumed");
    let (st, _, err) = demo.finish(Duration::from_secs(120));
    assert!(st.success(), "demo failed: {st}\n{err}");

    let run = read_run(&log).unwrap();
    let poses = run.log.samples(&POSE).unwrap();
    let truth = run.log.samples(&TRUTH).unwrap();
    let valid = |p: &FusedPose| p.status.flags & FusionStatus::MODE_OUTPUT_VALID != 0;
    let warm_flag = |p: &FusedPose| p.status.flags & FusionStatus::MODE_WARM_START != 0;
    let gen0_last = poses
        .iter()
        .filter(|p| p.header.producer_pid == pid)
        .max_by_key(|p| p.header.t_meas_ns)
        .expect("poses of the first fusion");
    let gen1: Vec<&FusedPose> = poses
        .iter()
        .filter(|p| p.header.producer_pid == pid2)
        .collect();
    assert!(gen1.len() > 500, "{} poses after the restart", gen1.len());
    // The first pose after the warm start: valid at once, marked, still in the outage.
    let first = gen1[0];
    let outage_s = (first.header.t_meas_ns - gen0_last.header.t_meas_ns) as f64 * 1e-9;
    eprintln!(
        "pose outage after the fusion kill: {outage_s:.3} s; first warm pose σ {:.3} m, hpl {:.2} m, flags {:#x}",
        first.sigma_xy_m(),
        first.hpl_m,
        first.status.flags
    );
    assert!(
        valid(first) && warm_flag(first),
        "first pose after the warm start: flags {:#x}, σ {:.3} m",
        first.status.flags,
        first.sigma_xy_m()
    );
    assert_eq!(first.status.rtk_state, 0, "killed inside the RTK outage");
    assert!(
        outage_s > 0.0 && outage_s <= 2.5,
        "pose outage {outage_s:.3} s after a fusion kill (pose time must go forward across generations)"
    );
    assert!(
        gen1.windows(2)
            .all(|w| w[1].header.t_meas_ns > w[0].header.t_meas_ns),
        "pose times of the warm-started generation go forward"
    );
    // Every warm-flagged valid pose holds the truth inside its own 99.9 % ellipse (χ²₂ 13.8).
    let mut checked = 0;
    let mut worst = 0.0f64;
    for p in gen1.iter().filter(|p| warm_flag(p) && valid(p)) {
        let Some(t) = truth_at(&truth, p.header.t_meas_ns) else {
            continue;
        };
        let d2 = nees_xy(p, t);
        worst = worst.max(d2);
        assert!(
            d2 <= 13.8,
            "misleading warm pose at {}: NEES {d2:.1}",
            p.header.t_meas_ns
        );
        checked += 1;
    }
    eprintln!("{checked} warm valid poses against truth, worst NEES {worst:.2}");
    assert!(checked > 500, "{checked} warm poses checked against truth");
    // The start record names the predecessor.
    let states = run.log.samples(&FUSION_STATE).unwrap();
    let start = states
        .iter()
        .find(|s| s.header.producer_pid == pid2 && s.flags & FusionState::STATE_START_RECORD != 0)
        .expect("the warm-started fusion's start record is logged");
    assert_eq!((start.origin_pid, start.generation), (pid, 1));

    let r = Running::spawn(&["replay", &log_s, "--check", "--json"]);
    let (st, out, err) = r.finish(Duration::from_secs(120));
    assert!(st.success(), "replay --check failed:\n{out}\n{err}");
    let j = common::last_json(&out);
    let gens = j["generations"].as_array().unwrap();
    assert_eq!(gens.len(), 2, "{j}");
    assert_eq!(gens[0]["warm_from_pid"], serde_json::Value::Null, "{j}");
    assert_eq!(gens[1]["warm_from_pid"].as_u64(), Some(u64::from(pid)));
    for g in gens {
        assert_eq!(g["identical"], g["poses"], "{g}");
        assert!(g["poses"].as_u64().unwrap() > 500, "{g}");
    }
    eprintln!("replay --check: {}", j["verdict"]);
}
