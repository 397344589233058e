//! Issue 11, "done when": in a real multi-process run, a frozen PX4Flow capture (every frame
//! reads zero motion) is swapped in while the robot drives. Fusion must isolate the flow and
//! keep wheel and GNSS, and no pose may be *misleading*: flagged valid while its true error,
//! against the simulator's ground truth service, lies outside its own 99.9 % ellipse or beyond
//! its protection level (`hpl_m`).

mod common;

use std::collections::VecDeque;
use std::fmt::Write as _;
use std::time::Duration;

use agriloc_px4flow::frame::IntegralFrame;
use common::{Running, TempDir, heavy, unique_ns, wait_for};
use shm_types::service::{FLOW, POSE, TRUTH, health};
use shm_types::{Backend, FusedPose, FusionStatus, GroundTruth, Ipc, Namespace, Role};

/// χ²(2) at 99.9 %.
const CHI2_2_999: f64 = 13.816;

/// A PX4Flow capture (the `agriloc-capture v1` format, as `capture=` writes it) of a sensor
/// that reads zero motion: 250 Hz reads of 400 Hz frames (windows alternating 2.5 / 5 ms),
/// good quality, a valid sonar at 0.3 m, and flow and gyro integrals of exactly zero.
fn frozen_capture(seconds: f64) -> String {
    let mut s = String::from(
        "# agriloc-capture v1 px4flow address=0x42 backend=hw focal_length_px=666.7 \
         frame_rate_hz=400 rate_hz=250 register=0x16 sonar_max_age_ms=100 sonar_max_m=5 \
         sonar_min_m=0.2 yaw_mount_deg=270\n",
    );
    let t0 = 1_000_000_000u64;
    for k in 0..(seconds * 250.0) as u64 {
        let frames: u16 = if k % 2 == 0 { 1 } else { 2 };
        let f = IntegralFrame {
            frame_count_since_last_readout: frames,
            integration_timespan_us: u32::from(frames) * 2500,
            sonar_timestamp_us: 20_000,
            ground_distance_mm: 300,
            gyro_temperature_centi_c: 2500,
            quality: 180,
            ..IntegralFrame::default()
        };
        let _ = write!(s, "{} ", t0 + k * 4_000_000);
        for b in f.to_bytes() {
            let _ = write!(s, "{b:02x}");
        }
        s.push('\n');
    }
    s
}

/// The truth at `t_ns`, interpolated between the two samples around it.
fn truth_at(truth: &VecDeque<GroundTruth>, t_ns: u64) -> Option<(f64, f64)> {
    let i = truth.iter().position(|g| g.header.t_meas_ns >= t_ns)?;
    if i == 0 {
        return None;
    }
    let (a, b) = (&truth[i - 1], &truth[i]);
    let span = (b.header.t_meas_ns - a.header.t_meas_ns) as f64;
    if span <= 0.0 || span > 20e6 {
        return None;
    }
    let w = (t_ns - a.header.t_meas_ns) as f64 / span;
    Some((a.x_m + w * (b.x_m - a.x_m), a.y_m + w * (b.y_m - a.y_m)))
}

fn nees(p: &FusedPose, ex: f64, ey: f64) -> f64 {
    let (a, b, d) = (p.cov[0], p.cov[1], p.cov[6]);
    (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / (a * d - b * b)
}

#[derive(Default)]
struct Eval {
    poses: u64,
    evaluated: u64,
    valid: u64,
    misleading: u64,
    /// Valid but not INTEGRITY_OK, outside the ellipse or beyond the PL.
    unvouched_outside: u64,
    max_valid_error_m: f64,
    worst_misleading: Option<(f64, f64, f64)>,
    isolated_since_ns: Option<u64>,
    valid_after_isolation: u64,
}

// Issue 11: the flow is isolated ~0.4 s after the freeze; until then fusion withholds
// INTEGRITY_OK from the first sign of the flow disagreeing (`SpeedMonitor::flow_suspect`: a
// repeat while another source moves, or one comparison > 4 σ off), so the poses of that window
// may be off their ellipse but are not vouched for (`not vouched for and outside`).
#[test]
fn a_frozen_flow_swapped_in_live_is_isolated_and_no_pose_is_misleading() {
    let _g = heavy();
    let dir = TempDir::new("frozen-flow");
    let cap = dir.path("frozen.cap");
    std::fs::write(&cap, frozen_capture(120.0)).unwrap();
    let ns = unique_ns("frozen");
    let _sup = Running::spawn(&["demo", "--quiet", "--no-log", "--ns", &ns]);
    let ipc = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Status).unwrap();
    let poses = ipc.subscriber(&POSE, 256).unwrap();
    let truth_sub = ipc.subscriber(&TRUTH, 256).unwrap();
    let flows = ipc.subscriber(&FLOW, 256).unwrap();
    let fusion_health = ipc.subscriber(&health(Role::Fusion), 8).unwrap();
    // Driving at row speed, with RTK and flow fused, before the swap (the failure of the
    // issue: a flow sensor that reads zero motion while the robot drives).
    wait_for(
        Duration::from_secs(60),
        "driving with GNSS and flow fused",
        || {
            let mut ok = None;
            while let Ok(Some(p)) = poses.receive() {
                let st = p.status.source_state;
                if st[0] == FusionStatus::SOURCE_OK
                    && st[1] == FusionStatus::SOURCE_OK
                    && p.speed_mps > 0.6
                {
                    ok = Some(());
                }
            }
            ok
        },
    );

    let mut truth: VecDeque<GroundTruth> = VecDeque::new();
    let mut ev = Eval::default();
    let mut pending: VecDeque<FusedPose> = VecDeque::new();
    let mut t_first_replay_ns: Option<u64> = None;
    // Every pose is judged once truth covers its time (the truth service runs at 250 Hz).
    let mut pump = |ev: &mut Eval, t_first_replay_ns: &mut Option<u64>| {
        while let Ok(Some(g)) = truth_sub.receive() {
            truth.push_back(*g);
        }
        while truth.len() > 2000 {
            truth.pop_front();
        }
        while let Ok(Some(f)) = flows.receive() {
            if f.header.backend() == Backend::Replay && t_first_replay_ns.is_none() {
                *t_first_replay_ns = Some(f.header.t_meas_ns);
            }
        }
        while let Ok(Some(p)) = poses.receive() {
            pending.push_back(*p);
        }
        let newest_truth = truth.back().map_or(0, |g| g.header.t_meas_ns);
        while let Some(p) = pending.front().copied() {
            if p.header.t_meas_ns > newest_truth {
                break;
            }
            pending.pop_front();
            let Some(t_swap) = *t_first_replay_ns else {
                continue;
            };
            if p.header.t_meas_ns < t_swap {
                continue;
            }
            ev.poses += 1;
            let st = p.status;
            if st.source_state[1] == FusionStatus::SOURCE_ISOLATED && ev.isolated_since_ns.is_none()
            {
                ev.isolated_since_ns = Some(p.header.t_meas_ns);
            }
            let Some((tx, ty)) = truth_at(&truth, p.header.t_meas_ns) else {
                continue;
            };
            ev.evaluated += 1;
            if st.flags & FusionStatus::MODE_OUTPUT_VALID == 0 {
                continue;
            }
            ev.valid += 1;
            if ev.isolated_since_ns.is_some() {
                ev.valid_after_isolation += 1;
            }
            let (ex, ey) = (p.x_m - tx, p.y_m - ty);
            let e = ex.hypot(ey);
            ev.max_valid_error_m = ev.max_valid_error_m.max(e);
            let n = nees(&p, ex, ey);
            // Misleading (README "Integrity", `metrics::is_misleading`): vouched for
            // (INTEGRITY_OK, what guidance steers on) while outside its 99.9 % ellipse or
            // beyond its protection level. Valid poses fusion did not vouch for are counted
            // apart: they are honest about not being trustworthy.
            if n > CHI2_2_999 || e > p.hpl_m {
                if st.flags & FusionStatus::INTEGRITY_OK == 0 {
                    ev.unvouched_outside += 1;
                    continue;
                }
                ev.misleading += 1;
                let t = (p.header.t_meas_ns - t_swap) as f64 * 1e-9;
                if ev.worst_misleading.is_none_or(|(_, _, w)| n > w) {
                    ev.worst_misleading = Some((t, e, n));
                }
            }
        }
    };

    let mut r = Running::spawn(&[
        "swap",
        "flow",
        "replay",
        &format!("file={}", cap.display()),
        "--ns",
        &ns,
    ]);
    wait_for(Duration::from_secs(60), "the swap command", || {
        pump(&mut ev, &mut t_first_replay_ns);
        r.child.try_wait().ok().flatten()
    });
    let (st, out, err) = r.finish(Duration::from_secs(10));
    assert!(st.success(), "swap failed: {err}");
    assert!(out.contains("flow now runs backend replay"), "{out}");

    // 30 s of the frozen flow: it covers RTK float (scenario 20–30 s) and the start of the
    // window without any fix (40–55 s), where only the wheel is left to compare it with.
    wait_for(
        Duration::from_secs(120),
        "30 s of evaluated poses after the swap",
        || {
            pump(&mut ev, &mut t_first_replay_ns);
            (ev.evaluated >= 250 * 30).then_some(())
        },
    );
    let isolations = wait_for(Duration::from_secs(10), "fusion's health", || {
        let mut last = None;
        while let Ok(Some(h)) = fusion_health.receive() {
            if let Some(v) = h.counter("flow_isolations") {
                last = Some((
                    v,
                    h.counter("wheel_isolations"),
                    h.counter("gnss_vel_isolations"),
                ));
            }
        }
        last
    });
    let t_swap = t_first_replay_ns.expect("replayed flow samples");
    let isolated_after_s = ev
        .isolated_since_ns
        .map(|t| (t.saturating_sub(t_swap)) as f64 * 1e-9);
    println!(
        "frozen flow live: {} poses after the swap, {} evaluated, {} valid ({} after isolation), \
         isolated after {isolated_after_s:?} s, health isolations flow/wheel/gnss {isolations:?}, \
         max valid error {:.3} m, misleading {} (worst {:?}), not vouched for and outside {}",
        ev.poses,
        ev.evaluated,
        ev.valid,
        ev.valid_after_isolation,
        ev.max_valid_error_m,
        ev.misleading,
        ev.worst_misleading,
        ev.unvouched_outside
    );
    let isolated_after_s = isolated_after_s.expect("the flow was never isolated");
    assert!(
        isolated_after_s < 2.0,
        "isolated {isolated_after_s} s after the first frozen sample"
    );
    assert!(isolations.0 >= 1, "health: flow_isolations {isolations:?}");
    assert_eq!(
        (isolations.1, isolations.2),
        (Some(0), Some(0)),
        "wheel and GNSS kept"
    );
    assert_eq!(
        ev.misleading, 0,
        "misleading poses (INTEGRITY_OK, outside their 99.9 % ellipse or beyond their PL)"
    );
    // Still a usable pose on wheel + GNSS, not merely an invalid one.
    assert!(
        ev.valid_after_isolation >= 250 * 10,
        "only {} valid poses after the isolation",
        ev.valid_after_isolation
    );
}
