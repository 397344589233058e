//! The consumer roles as real processes (`agriloc logger`, `guidance`, `status`): this test
//! publishes poses and ground truth, reads what the processes report, stops them with SIGTERM and
//! checks the MCAP file, their final health reports and the run summary built from them.

use core::time::Duration;
use std::process::{Child, Command, ExitStatus};

use agriloc_consumers::board::{HealthBoard, summary_json};
use agriloc_consumers::logfile::{METADATA_RUN, read_log};
use shm_types::clock::monotonic_ns;
use shm_types::service::{POSE, TRUTH};
use shm_types::{Backend, FusedPose, FusionStatus, GroundTruth, Ipc, Message, Namespace, Role};

const DEADLINE: Duration = Duration::from_secs(30);

struct Proc {
    name: &'static str,
    child: Child,
}

impl Proc {
    fn spawn(name: &'static str, args: &[&str]) -> Self {
        let child = Command::new(env!("CARGO_BIN_EXE_agriloc"))
            .args(args)
            .spawn()
            .unwrap_or_else(|e| panic!("spawn agriloc {name}: {e}"));
        Self { name, child }
    }

    fn terminate(&mut self) -> ExitStatus {
        // SAFETY: plain kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let end = monotonic_ns() + DEADLINE.as_nanos() as u64;
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                return st;
            }
            assert!(
                monotonic_ns() < end,
                "{} did not exit after SIGTERM",
                self.name
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // A failed assertion must not leave a child running (or unreaped).
        if self.child.try_wait().ok().flatten().is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

#[test]
fn consumer_processes_log_guide_evaluate_and_stop_cleanly() {
    let ns_name = format!("t-consumers-{}", std::process::id());
    let ns = Namespace::new(&ns_name).unwrap();
    let out = std::env::temp_dir().join(format!("{ns_name}.mcap"));
    let out_s = out.to_str().unwrap().to_owned();

    let ipc = Ipc::open(&ns, Role::Supervisor).unwrap();
    let mut board = HealthBoard::new(&ipc).unwrap();
    let mut logger = Proc::spawn(
        "logger",
        &[
            "logger",
            "--ns",
            &ns_name,
            "--out",
            &out_s,
            "--scenario",
            "demo",
        ],
    );
    let mut guidance = Proc::spawn("guidance", &["guidance", "--ns", &ns_name]);
    let mut status = Proc::spawn("status", &["status", "--ns", &ns_name, "--quiet"]);
    let roles = [Role::Logger, Role::Guidance, Role::Status];
    assert!(
        board
            .wait_until(DEADLINE, |b| roles.iter().all(|r| b.get(*r).is_some()))
            .unwrap(),
        "the consumers did not start"
    );

    // 100 truth samples and 100 poses along row 0 of the demo field (y = 5 m, driving east),
    // each pose 2 cm left of the truth at its time.
    // Measurement times in the recent past, as in a live pipeline.
    let base = monotonic_ns() - 1_000_000_000;
    let mut truth = ipc.publisher(&TRUTH, Backend::Sim).unwrap();
    let mut pose_pub = ipc.publisher(&POSE, Backend::Derived).unwrap();
    let mut sent_poses = Vec::new();
    for k in 0..100u64 {
        let t = base + k * 4_000_000;
        let x = 10.0 + 0.004 * k as f64;
        let mut g = GroundTruth::zeroed();
        g.header.t_meas_ns = t;
        g.x_m = x;
        g.y_m = 5.0;
        g.row_index = 0;
        truth.publish(&g).unwrap();
        let mut p = FusedPose::zeroed();
        p.header.t_meas_ns = t;
        p.t_trigger_meas_ns = t;
        p.x_m = x;
        p.y_m = 5.02;
        p.status.flags = FusionStatus::MODE_OUTPUT_VALID
            | FusionStatus::INTEGRITY_OK
            | FusionStatus::INTEGRITY_RTK_TRUSTED
            | FusionStatus::CONTRIB_FLOW;
        // σ 1 cm, PL 10 cm: the 2 cm error is neither misleading nor outside the ellipse.
        p.cov[0] = 1e-4;
        p.cov[6] = 1e-4;
        p.hpl_m = 0.10;
        let sent = pose_pub.publish(&p).unwrap();
        p.header.seq = sent.seq;
        p.header.t_pub_ns = sent.t_pub_ns;
        p.header.producer_pid = std::process::id();
        p.header.backend = Backend::Derived as u8;
        p.header.source = FusedPose::SOURCE as u8;
        sent_poses.push(p);
    }
    let counter = |b: &agriloc_consumers::board::BoardState, r: Role, n: &str| {
        b.get(r).and_then(|e| e.report.counter(n))
    };
    assert!(
        board
            .wait_until(DEADLINE, |b| {
                let logged = b.get(Role::Logger).is_some_and(|e| {
                    e.report
                        .services()
                        .iter()
                        .any(|s| s.name.as_str() == "fusion/pose" && s.samples == 100)
                });
                logged
                    && counter(b, Role::Guidance, "poses") == Some(100)
                    && counter(b, Role::Status, "pose_err_samples") == Some(100)
            })
            .unwrap(),
        "not every consumer saw the 100 poses: {}",
        summary_json(&board.state)
    );

    for p in [&mut logger, &mut guidance, &mut status] {
        let st = p.terminate();
        assert!(st.success(), "{} exited with {st}", p.name);
    }
    assert!(
        board.wait_until(DEADLINE, |b| b.all_final(&roles)).unwrap(),
        "final health reports missing"
    );

    // Guidance: 2 cm left of row 0, heading aligned, not in the headland.
    assert_eq!(counter(&board, Role::Guidance, "row"), Some(0));
    assert_eq!(counter(&board, Role::Guidance, "xte_mm"), Some(20));
    assert_eq!(counter(&board, Role::Guidance, "heading_err_mdeg"), Some(0));
    assert_eq!(counter(&board, Role::Guidance, "gaps"), Some(0));
    // Status: every pose vouched for, none misleading, PL while RTK fixed 10 cm.
    assert_eq!(
        counter(&board, Role::Status, "pose_integrity_ok"),
        Some(100)
    );
    assert_eq!(counter(&board, Role::Status, "pose_misleading"), Some(0));
    assert_eq!(
        counter(&board, Role::Status, "pose_outside_ellipse_999"),
        Some(0)
    );
    assert_eq!(
        counter(&board, Role::Status, "pl_rtk_fixed_max_um"),
        Some(100_000)
    );
    // Guidance's loop does not allocate once connected (the binary installs the counting
    // allocator); connecting to the publisher did, inside iceoryx2.
    assert_eq!(counter(&board, Role::Guidance, "loop_allocations"), Some(0));
    assert!(counter(&board, Role::Guidance, "connect_allocations").is_some());

    // The summary the supervisor prints.
    let s = summary_json(&board.state);
    assert_eq!(s["services"]["fusion/pose"]["samples"], 100);
    assert_eq!(s["services"]["fusion/pose"]["gaps"], 0);
    assert_eq!(s["services"]["sim/truth"]["samples"], 100);
    assert_eq!(s["services"]["fusion/pose"]["reported_by"], "logger");
    for hop in ["pose.pub_to_guidance", "end_to_end", "logger.recv_to_write"] {
        assert!(
            s["latency_us"][hop]["count"].as_u64().unwrap_or(0) >= 100,
            "{hop}: {}",
            s["latency_us"]
        );
    }
    assert!((s["final_error_m"].as_f64().unwrap() - 0.02).abs() < 1e-6);
    assert!((s["rms_error_m"].as_f64().unwrap() - 0.02).abs() < 1e-6);
    assert_eq!(s["complete"], true);

    // The file is complete, and holds the poses byte for byte.
    let log = read_log(&out).unwrap();
    assert_eq!(log.samples(&POSE).unwrap(), sent_poses);
    assert_eq!(log.samples(&TRUTH).unwrap().len(), 100);
    let run = log.metadata(METADATA_RUN).unwrap();
    assert_eq!(run["namespace"], ns_name);
    assert_eq!(run["scenario"], "demo");
    let _ = std::fs::remove_file(&out);
}

#[test]
fn logger_keeps_logging_across_a_killed_and_restarted_producer() {
    let ns_name = format!("t-consumers-kill-{}", std::process::id());
    let ns = Namespace::new(&ns_name).unwrap();
    let out = std::env::temp_dir().join(format!("{ns_name}.mcap"));
    let out_s = out.to_str().unwrap().to_owned();
    let ipc = Ipc::open(&ns, Role::Supervisor).unwrap();
    let mut board = HealthBoard::new(&ipc).unwrap();
    let mut logger = Proc::spawn("logger", &["logger", "--ns", &ns_name, "--out", &out_s]);
    assert!(
        board
            .wait_until(DEADLINE, |b| b.get(Role::Logger).is_some())
            .unwrap()
    );

    let truth_stats = |b: &agriloc_consumers::board::BoardState| {
        b.get(Role::Logger).and_then(|e| {
            e.report
                .services()
                .iter()
                .find(|s| s.name.as_str() == "sim/truth")
                .map(|s| (s.samples, s.gaps, s.publishers_seen))
        })
    };
    let truth_args = ["producer", "truth", "--ns", &ns_name, "--duration", "60"];
    let mut truth = Proc::spawn("truth", &truth_args);
    assert!(
        board
            .wait_until(DEADLINE, |b| truth_stats(b).is_some_and(|s| s.0 >= 100))
            .unwrap()
    );
    // SIGKILL: no clean exit, no final report; reap it so its lock is released.
    truth.child.kill().unwrap();
    truth.child.wait().unwrap();
    let before = truth_stats(&board).unwrap().0;
    let mut truth2 = Proc::spawn("truth", &truth_args);
    assert!(
        board
            .wait_until(DEADLINE, |b| truth_stats(b)
                .is_some_and(|s| s.2 == 2 && s.0 >= before + 100))
            .unwrap(),
        "the restarted producer was not picked up: {:?}",
        truth_stats(&board)
    );
    assert!(truth2.terminate().success());
    assert!(logger.terminate().success());
    assert!(
        board
            .wait_until(DEADLINE, |b| b.is_final(Role::Logger))
            .unwrap()
    );
    let (samples, gaps, pubs) = truth_stats(&board).unwrap();
    assert_eq!(
        (gaps, pubs),
        (0, 2),
        "a restart is a new publisher, not a gap"
    );

    let log = read_log(&out).unwrap();
    let info = log.service_info();
    let t = info.iter().find(|i| &*i.service == "sim/truth").unwrap();
    assert_eq!((t.records, t.gaps, t.publishers_seen), (samples, 0, 2));
    let pids: std::collections::BTreeSet<u32> = log
        .samples(&TRUTH)
        .unwrap()
        .iter()
        .map(|g| g.header.producer_pid)
        .collect();
    assert_eq!(pids.len(), 2);
    let _ = std::fs::remove_file(&out);
}
