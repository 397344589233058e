//! The consumers on real iceoryx2 shared memory, in one process: a publisher in the test thread,
//! the consumer's loop in another thread (each with its own node), synchronised on conditions
//! (health reports, received outputs), never on sleeps.

mod common;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread;

use agriloc_consumers::RunControl;
use agriloc_consumers::board::{HealthBoard, summary_json};
use agriloc_consumers::guidance::{self, Guidance, GuidanceConfig, GuidanceOutput};
use agriloc_consumers::logfile::{METADATA_SUMMARY, read_log};
use agriloc_consumers::logger::{self, LoggerConfig};
use agriloc_consumers::status::{self, RenderMode};
use agriloc_scenario::Scenario;
use common::{DEADLINE, RawPublisher, eventually, in_shared_memory, ns};
use shm_types::clock::monotonic_ns;
use shm_types::service::{FLOW, GNSS, POSE, TRUTH};
use shm_types::{
    Backend, FlowSample, FusedPose, FusionStatus, GnssFix, GroundTruth, HealthReporter, Ipc,
    Message, Role,
};

fn service_samples(board: &HealthBoard, role: Role, service: &str) -> Option<(u64, u64)> {
    board.get(role).and_then(|e| {
        e.report
            .services()
            .iter()
            .find(|s| s.name.as_str() == service)
            .map(|s| (s.samples, s.gaps))
    })
}

#[test]
fn logger_records_exactly_what_was_published_and_counts_gaps() {
    let ns = ns("logger");
    let out = std::env::temp_dir().join(format!("agriloc-test-logger-{}.mcap", std::process::id()));
    let stop = Arc::new(AtomicBool::new(false));
    let logger_thread = {
        let (ns, out, stop) = (ns.clone(), out.clone(), stop.clone());
        thread::spawn(move || {
            let ipc = Ipc::open(&ns, Role::Logger).map_err(|e| e.to_string())?;
            logger::run_loop(
                &ipc,
                &LoggerConfig::new(out),
                &RunControl::until_signal().with_flag(stop),
            )
        })
    };

    let ipc = Ipc::open(&ns, Role::Gnss).unwrap();
    let mut board = HealthBoard::new(&ipc).unwrap();
    // The logger reports health once its subscribers exist.
    assert!(
        board
            .wait_until(DEADLINE, |b| b.get(Role::Logger).is_some())
            .unwrap()
    );

    // GNSS with sequence numbers 10, 11 and 30 missing: 50 samples, 3 gaps.
    let gnss = RawPublisher::<GnssFix>::open(&ipc, &GNSS);
    let mut sent_gnss = Vec::new();
    for seq in (0..53u64).filter(|s| ![10, 11, 30].contains(s)) {
        let mut f = GnssFix::zeroed();
        f.header.seq = seq;
        f.header.t_meas_ns = monotonic_ns();
        f.lat_deg = 48.0 + seq as f64 * 1e-7;
        f.carr_soln = GnssFix::CARR_FIXED;
        sent_gnss.push(gnss.send(f));
    }
    // Flow through the regular publisher, without losses (fewer than a subscriber buffer).
    let mut flow = ipc.publisher(&FLOW, Backend::Sim).unwrap();
    let mut sent_flow = Vec::new();
    for k in 0..200u64 {
        let mut s = FlowSample::zeroed();
        s.header.t_meas_ns = monotonic_ns();
        s.quality = (k % 256) as u8;
        s.velocity_body_mps = [0.5, k as f64 * 1e-3];
        let sent = flow.publish(&s).unwrap();
        let h = &mut s.header;
        h.seq = sent.seq;
        h.t_pub_ns = sent.t_pub_ns;
        h.producer_pid = std::process::id();
        h.backend = Backend::Sim as u8;
        h.source = FlowSample::SOURCE as u8;
        sent_flow.push(s);
    }

    // The logger's health shows when everything arrived.
    assert!(
        board
            .wait_until(DEADLINE, |b| {
                let svc = |name: &str| {
                    b.get(Role::Logger).and_then(|e| {
                        e.report
                            .services()
                            .iter()
                            .find(|s| s.name.as_str() == name)
                            .map(|s| s.samples)
                    })
                };
                svc("sensor/gnss") == Some(50) && svc("sensor/flow") == Some(200)
            })
            .unwrap(),
        "logger did not report all samples: {:?}",
        service_samples(&board, Role::Logger, "sensor/gnss")
    );
    stop.store(true, Ordering::Relaxed);
    let summary = logger_thread.join().unwrap().unwrap();

    let g = summary.service("sensor/gnss").unwrap();
    assert_eq!((g.received, g.written, g.dropped, g.gaps), (50, 50, 0, 3));
    let f = summary.service("sensor/flow").unwrap();
    assert_eq!((f.received, f.written, f.dropped, f.gaps), (200, 200, 0, 0));
    assert_eq!(summary.queue_overflow, 0);
    assert_eq!(summary.write_errors, 0);

    // The file: exactly the published bytes, in order, with the MCAP header fields mapped.
    let log = read_log(&out).unwrap();
    let gnss_recs: Vec<_> = log.records_of("sensor/gnss").collect();
    assert_eq!(gnss_recs.len(), 50);
    for (r, s) in gnss_recs.iter().zip(&sent_gnss) {
        assert_eq!(r.bytes, s.as_bytes(), "gnss seq {}", s.header.seq);
        assert_eq!(r.sequence as u64, s.header.seq);
        assert_eq!(r.publish_time_ns, s.header.t_pub_ns);
        assert!(r.log_time_ns >= r.publish_time_ns);
    }
    let flows = log.samples(&FLOW).unwrap();
    assert_eq!(flows, sent_flow);
    assert_eq!(log.records_of("fusion/pose").count(), 0);
    let meta = log.metadata(METADATA_SUMMARY).unwrap();
    assert_eq!(meta["sensor/gnss.gaps"], "3");
    assert_eq!(meta["sensor/gnss.written"], "50");
    assert_eq!(meta["sensor/flow.received"], "200");
    assert_eq!(meta["queue_overflow"], "0");
    // Its own health reports were logged too (every health/<role> is a service).
    assert!(log.records_of("health/logger").count() >= 1);

    // And the final health report says the same.
    assert!(
        board
            .wait_until(DEADLINE, |b| b.is_final(Role::Logger))
            .unwrap()
    );
    assert_eq!(
        service_samples(&board, Role::Logger, "sensor/gnss"),
        Some((50, 3))
    );
    let s = summary_json(&board.state);
    assert_eq!(s["services"]["sensor/gnss"]["samples"], 50);
    assert_eq!(s["services"]["sensor/gnss"]["gaps"], 3);
    assert!(
        s["latency_us"]["logger.recv_to_write"]["count"]
            .as_u64()
            .unwrap()
            >= 250
    );
    let _ = std::fs::remove_file(&out);
}

#[test]
fn logger_counts_what_a_stalled_writer_could_not_take() {
    let ns = ns("overflow");
    let out =
        std::env::temp_dir().join(format!("agriloc-test-overflow-{}.mcap", std::process::id()));
    let stop = Arc::new(AtomicBool::new(false));
    let stall = Arc::new(AtomicBool::new(true));
    let logger_thread = {
        let (ns, out, stop, stall) = (ns.clone(), out.clone(), stop.clone(), stall.clone());
        thread::spawn(move || {
            let ipc = Ipc::open(&ns, Role::Logger).map_err(|e| e.to_string())?;
            let mut cfg = LoggerConfig::new(out);
            cfg.small_slots = 50;
            cfg.stall_writer = Some(stall);
            logger::run_loop(&ipc, &cfg, &RunControl::until_signal().with_flag(stop))
        })
    };
    let ipc = Ipc::open(&ns, Role::Flow).unwrap();
    let mut board = HealthBoard::new(&ipc).unwrap();
    assert!(
        board
            .wait_until(DEADLINE, |b| b.get(Role::Logger).is_some())
            .unwrap()
    );
    let mut flow = ipc.publisher(&FLOW, Backend::Sim).unwrap();
    for _ in 0..200 {
        flow.publish(&FlowSample::zeroed()).unwrap();
    }
    // The receive side took all 200; only 50 buffers exist while the writer is stalled.
    assert!(
        board
            .wait_until(DEADLINE, |b| b
                .get(Role::Logger)
                .and_then(|e| e.report.counter("queue_overflow"))
                == Some(150))
            .unwrap()
    );
    let h = board.get(Role::Logger).unwrap().report;
    assert_eq!(h.state, shm_types::Health::STATE_DEGRADED);
    assert!(
        h.message().contains("150 samples dropped"),
        "{}",
        h.message()
    );
    stall.store(false, Ordering::Relaxed);
    stop.store(true, Ordering::Relaxed);
    let summary = logger_thread.join().unwrap().unwrap();
    let f = summary.service("sensor/flow").unwrap();
    assert_eq!(
        (f.received, f.written, f.dropped, f.gaps),
        (200, 50, 150, 0)
    );
    assert_eq!(summary.queue_overflow, 150);
    let log = read_log(&out).unwrap();
    let flows = log.samples(&FLOW).unwrap();
    assert_eq!(flows.len(), 50);
    assert!(
        flows
            .iter()
            .enumerate()
            .all(|(i, s)| s.header.seq == i as u64)
    );
    let meta = log.metadata(METADATA_SUMMARY).unwrap();
    assert_eq!(meta["sensor/flow.dropped"], "150");
    assert_eq!(meta["sensor/flow.written"], "50");
    let _ = std::fs::remove_file(&out);
}

fn pose_at(x: f64, y: f64, heading: f64) -> FusedPose {
    let mut p = FusedPose::zeroed();
    p.header.t_meas_ns = monotonic_ns();
    p.t_trigger_meas_ns = p.header.t_meas_ns.saturating_sub(1_000_000);
    p.x_m = x;
    p.y_m = y;
    p.heading_rad = heading;
    p.status.flags =
        FusionStatus::MODE_OUTPUT_VALID | FusionStatus::INTEGRITY_OK | FusionStatus::CONTRIB_FLOW;
    p
}

#[test]
fn guidance_computes_on_the_loaned_sample_in_shared_memory() {
    let ns = ns("guidance");
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = mpsc::channel::<(bool, GuidanceOutput, u64)>();
    let guidance_thread = {
        let (ns, stop) = (ns.clone(), stop.clone());
        thread::spawn(move || {
            let ipc = Ipc::open(&ns, Role::Guidance).map_err(|e| e.to_string())?;
            let g = Guidance::new(
                Scenario::default().trajectory(),
                GuidanceConfig::default(),
                monotonic_ns(),
            );
            guidance::run_loop(
                &ipc,
                g,
                &RunControl::until_signal().with_flag(stop),
                move |pose, out| {
                    // Where is the pose guidance computes on? It must be the loaned sample.
                    let addr = pose as *const FusedPose as usize;
                    let in_shm = in_shared_memory(addr, size_of::<FusedPose>());
                    let _ = tx.send((in_shm, *out, pose.header.seq));
                },
            )
        })
    };

    let fusion = Ipc::open(&ns, Role::Fusion).unwrap();
    let mut board = HealthBoard::new(&fusion).unwrap();
    assert!(
        board
            .wait_until(DEADLINE, |b| b.get(Role::Guidance).is_some())
            .unwrap()
    );

    // Demo row 0 runs east along y = 5 from x = 5 to 30; row 1 west along y = 8.
    let cases = [
        (12.0, 5.0 + 0.05, 0.02, 0u32, 0.05),
        (20.0, 5.0 - 0.137, -0.05, 0, -0.137),
        (15.0, 8.0 + 0.021, core::f64::consts::PI, 1, -0.021),
    ];
    let mut publisher = fusion.publisher(&POSE, Backend::Derived).unwrap();
    for (x, y, psi, row, xte) in cases {
        publisher.publish(&pose_at(x, y, psi)).unwrap();
        let (in_shm, out, _) = rx.recv_timeout(DEADLINE).expect("guidance output");
        assert!(in_shm, "guidance computed on a copy, not on shared memory");
        match out {
            GuidanceOutput::OnRow { rel, .. } => {
                assert_eq!(rel.row, row);
                assert!((rel.cross_track_m - xte).abs() < 1e-9, "{rel:?} vs {xte}");
                let expect_psi = agriloc_scenario::wrap_pi(
                    psi - Scenario::default().trajectory().rows()[row as usize].heading_rad,
                );
                assert!((rel.heading_error_rad - expect_psi).abs() < 1e-12);
            }
            o => panic!("expected a row, got {o:?}"),
        }
    }
    // Beyond the end of row 0: headland.
    publisher.publish(&pose_at(30.6, 5.0, 0.0)).unwrap();
    assert_eq!(
        rx.recv_timeout(DEADLINE).unwrap().1,
        GuidanceOutput::Headland
    );

    // Fusion restarts: a new node and publisher; guidance keeps running and picks it up.
    drop(publisher);
    drop(board);
    drop(fusion);
    let fusion2 = Ipc::open(&ns, Role::Fusion).unwrap();
    let mut publisher2 = fusion2.publisher(&POSE, Backend::Derived).unwrap();
    for k in 0..3 {
        publisher2
            .publish(&pose_at(10.0 + k as f64, 5.01, 0.0))
            .unwrap();
        let (in_shm, out, seq) = rx.recv_timeout(DEADLINE).expect("pose of the new fusion");
        assert!(in_shm);
        assert_eq!(seq, k as u64, "the new publisher numbers from 0");
        assert!(
            matches!(out, GuidanceOutput::OnRow { rel, .. } if (rel.cross_track_m - 0.01).abs() < 1e-9)
        );
    }
    stop.store(true, Ordering::Relaxed);
    let g = guidance_thread.join().unwrap().unwrap();
    assert_eq!(g.stats.seq.samples, 7);
    assert_eq!(
        g.stats.seq.publishers_seen, 2,
        "a restart is a new publisher"
    );
    assert_eq!(g.stats.seq.gaps, 0, "a restart is not a gap");
    assert_eq!(g.pub_to_recv.count(), 7);
    assert_eq!(g.end_to_end.count(), 7);
    assert_eq!(g.headland_entries, 1);
}

#[test]
fn status_evaluates_the_pose_against_interpolated_truth() {
    let ns = ns("status");
    let stop = Arc::new(AtomicBool::new(false));
    let status_thread = {
        let (ns, stop) = (ns.clone(), stop.clone());
        thread::spawn(move || {
            let ipc = Ipc::open(&ns, Role::Status).map_err(|e| e.to_string())?;
            status::run_loop(
                &ipc,
                &RunControl::until_signal().with_flag(stop),
                RenderMode::Off,
            )
            .map(|v| {
                (
                    v.evaluator.position.count,
                    v.evaluator.position.rms(),
                    v.evaluator.skipped(),
                    v.streams[5].seq.samples,
                )
            })
        })
    };
    let ipc = Ipc::open(&ns, Role::Truth).unwrap();
    let mut board = HealthBoard::new(&ipc).unwrap();
    assert!(
        board
            .wait_until(DEADLINE, |b| b.get(Role::Status).is_some())
            .unwrap()
    );

    // Truth at 250 Hz moving east at 1 m/s; poses halfway between truth samples, 3 cm north of
    // the interpolated truth, plus 5 poses not flagged valid.
    let base = monotonic_ns();
    let mut truth = ipc.publisher(&TRUTH, Backend::Sim).unwrap();
    for k in 0..200u64 {
        let mut t = GroundTruth::zeroed();
        t.header.t_meas_ns = base + k * 4_000_000;
        t.x_m = 0.004 * k as f64;
        truth.publish(&t).unwrap();
    }
    let mut poses = ipc.publisher(&POSE, Backend::Derived).unwrap();
    for k in 0..100u64 {
        let mut p = pose_at(0.004 * k as f64 + 0.002, 0.03, 0.0);
        p.header.t_meas_ns = base + k * 4_000_000 + 2_000_000;
        poses.publish(&p).unwrap();
    }
    for _ in 0..5 {
        let mut p = pose_at(0.1, 0.0, 0.0);
        p.status.flags = 0;
        poses.publish(&p).unwrap();
    }
    assert!(
        board
            .wait_until(DEADLINE, |b| b
                .get(Role::Status)
                .and_then(|e| e.report.counter("pose_err_samples"))
                == Some(100))
            .unwrap()
    );
    let h = board.get(Role::Status).unwrap().report;
    assert_eq!(h.counter("pose_err_rms_um"), Some(30_000));
    assert_eq!(h.counter("pose_err_max_um"), Some(30_000));
    assert_eq!(h.counter("pose_err_final_um"), Some(30_000));
    assert_eq!(h.counter("heading_err_final_mdeg"), Some(0));
    stop.store(true, Ordering::Relaxed);
    let (n, rms, skipped, truth_samples) = status_thread.join().unwrap().unwrap();
    assert_eq!((n, skipped, truth_samples), (100, 5, 200));
    assert!((rms - 0.03).abs() < 1e-9);
    assert!(
        board
            .wait_until(DEADLINE, |b| b.is_final(Role::Status))
            .unwrap()
    );
    let s = summary_json(&board.state);
    assert!((s["final_error_m"].as_f64().unwrap() - 0.03).abs() < 1e-9);
    assert!((s["rms_error_m"].as_f64().unwrap() - 0.03).abs() < 1e-9);
    assert_eq!(s["services"]["sim/truth"]["samples"], 200);
}

#[test]
fn health_board_keeps_the_latest_report_and_sees_the_final_one() {
    let ns = ns("board");
    let reader = Ipc::open(&ns, Role::Supervisor).unwrap();
    let mut board = HealthBoard::new(&reader).unwrap();
    let fusion = Ipc::open(&ns, Role::Fusion).unwrap();
    let mut rep = HealthReporter::new(&fusion, Backend::Derived).unwrap();
    for k in 0..3 {
        rep.set_counter("steps", k);
        rep.publish_now(monotonic_ns());
    }
    assert!(
        board
            .wait_until(DEADLINE, |b| b
                .get(Role::Fusion)
                .and_then(|e| e.report.counter("steps"))
                == Some(2))
            .unwrap()
    );
    assert!(!board.is_final(Role::Fusion));
    rep.publish_final();
    drop(rep);
    drop(fusion); // the process is gone; its last report stays readable
    assert!(
        board
            .wait_until(DEADLINE, |b| b.is_final(Role::Fusion))
            .unwrap()
    );
    let e = board.get(Role::Fusion).unwrap();
    assert_eq!(e.reports, 4);
    assert_eq!(e.report.counter("steps"), Some(2));
    let s = summary_json(&board.state);
    assert_eq!(s["processes"]["fusion"]["final"], true);
    assert_eq!(s["complete"], true);
    // Nothing else arrives: waiting for an absent role times out cleanly.
    assert!(
        !board
            .wait_until(core::time::Duration::from_millis(300), |b| b
                .get(Role::Gnss)
                .is_some())
            .unwrap()
    );
    eventually("board stays consistent", || board.get(Role::Gnss).is_none());
}
