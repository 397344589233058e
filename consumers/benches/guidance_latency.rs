//! Guidance's pose publish → receive latency and its per-pose compute time, with poses published
//! at 250 Hz by this process and guidance's loop (event-driven, epoll) in another thread.
//!
//! `cargo bench -p agriloc-consumers --bench guidance_latency`

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use agriloc_consumers::RunControl;
use agriloc_consumers::guidance::{self, Guidance, GuidanceConfig};
use agriloc_scenario::Scenario;
use shm_types::clock::{monotonic_ns, sleep_until_ns};
use shm_types::service::POSE;
use shm_types::{Backend, FusedPose, FusionStatus, Ipc, Message, Namespace, Role};

fn main() {
    let seconds = 10u64;
    let ns = Namespace::new(&format!("bench-guidance-{}", std::process::id())).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let worker = {
        let (ns, stop) = (ns.clone(), stop.clone());
        std::thread::spawn(move || {
            let ipc = Ipc::open(&ns, Role::Guidance).unwrap();
            let g = Guidance::new(
                Scenario::default().trajectory(),
                GuidanceConfig::default(),
                0,
            );
            let mut first = true;
            guidance::run_loop(
                &ipc,
                g,
                &RunControl::until_signal().with_flag(stop),
                |_, _| {
                    if first {
                        first = false;
                        let _ = ready_tx.send(());
                    }
                },
            )
            .unwrap()
        })
    };
    let ipc = Ipc::open(&ns, Role::Fusion).unwrap();
    let mut publisher = ipc.publisher(&POSE, Backend::Derived).unwrap();
    let mut pose = FusedPose::zeroed();
    pose.status.flags = FusionStatus::MODE_OUTPUT_VALID | FusionStatus::INTEGRITY_OK;
    pose.y_m = 5.01;
    // One pose until guidance answers (it is connected), then 250 Hz.
    while ready_rx.try_recv().is_err() {
        pose.x_m = 10.0;
        publisher.publish(&pose).unwrap();
        sleep_until_ns(monotonic_ns() + 4_000_000);
    }
    let t0 = monotonic_ns();
    let n = seconds * 250;
    for k in 0..n {
        let t = t0 + k * 4_000_000;
        sleep_until_ns(t);
        pose.header.t_meas_ns = t;
        pose.t_trigger_meas_ns = t;
        pose.x_m = 6.0 + 0.0032 * k as f64;
        publisher.publish(&pose).unwrap();
    }
    stop.store(true, Ordering::Relaxed);
    let g = worker.join().unwrap();
    // On-pose compute, measured offline on the same trajectory (the loop's cost per pose).
    let mut g2 = Guidance::new(
        Scenario::default().trajectory(),
        GuidanceConfig::default(),
        0,
    );
    let t = std::time::Instant::now();
    let m = 1_000_000u64;
    for k in 0..m {
        pose.header.seq = k;
        pose.x_m = 6.0 + 0.000_02 * k as f64;
        std::hint::black_box(g2.on_pose(&pose, pose.header.t_pub_ns));
    }
    let per = t.elapsed().as_nanos() as f64 / m as f64;
    let l = g.pub_to_recv.stats();
    let e = g.end_to_end.stats();
    println!(
        "guidance at 250 Hz for {seconds} s ({} poses, {} gaps):",
        g.stats.seq.samples, g.stats.seq.gaps
    );
    println!(
        "  pose publish → guidance receive: p50 {:.1} µs, p90 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs",
        l.p50_ns as f64 * 1e-3,
        l.p90_ns as f64 * 1e-3,
        l.p99_ns as f64 * 1e-3,
        l.p999_ns as f64 * 1e-3,
        l.max_ns as f64 * 1e-3
    );
    println!(
        "  trigger measurement → guidance receive (here = publish → receive + publisher delay): p50 {:.1} µs, p99 {:.1} µs",
        e.p50_ns as f64 * 1e-3,
        e.p99_ns as f64 * 1e-3
    );
    println!(
        "  Guidance::on_pose: {per:.0} ns per pose (4 rows, locate_row + counters + 2 histograms)"
    );
}
