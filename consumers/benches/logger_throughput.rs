//! Logger throughput: the receive side's hand-over cost per sample, and the writer's sustained
//! rate into a real file for a pipeline-like mix of samples, per compression.
//!
//! `cargo bench -p agriloc-consumers --bench logger_throughput`

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::time::Instant;

use agriloc_consumers::logfile::{LogCompression, LogWriter, logged_services, read_log};
use agriloc_consumers::record_queue::{RecordMeta, RecordQueue};
use shm_types::{
    FlowSample, FusedPose, FusionStatus, GnssFix, GroundTruth, Health, MagSample, Message,
    WheelOdom,
};

/// One second of the pipeline: (service index, count) — flow, pose and truth at 250 Hz, mag at
/// 75 Hz, odometer ~50 edges/s, GNSS 5 Hz, 8 processes' health at 2 Hz.
const MIX: [(usize, u64); 7] = [
    (1, 250),
    (4, 250),
    (5, 250),
    (2, 75),
    (3, 50),
    (0, 5),
    (6, 16),
];

/// Samples with plausible, slowly varying content (so compression sees realistic data).
fn sample_bytes(service: usize, k: u64) -> Vec<u8> {
    let t = k as f64 * 0.004;
    let (x, y, h) = (
        5.0 + 0.8 * t,
        5.0 + 0.01 * (t * 0.3).sin(),
        0.02 * (t * 0.2).cos(),
    );
    fn stamp<T: Message>(m: &mut T, k: u64) {
        let hd = m.header_mut();
        hd.seq = k;
        hd.t_meas_ns = 1_000_000_000_000 + k * 4_000_000;
        hd.t_pub_ns = hd.t_meas_ns + 180_000 + (k * 7919) % 20_000;
        hd.producer_pid = 4242;
        hd.backend = 2;
    }
    match service {
        0 => {
            let mut g = GnssFix::zeroed();
            stamp(&mut g, k);
            g.lat_deg = 48.1 + y * 9e-6;
            g.lon_deg = 11.5 + x * 1.3e-5;
            g.enu_m = [x, y, 0.3];
            g.h_acc_m = 0.014;
            g.carr_soln = 2;
            g.bytes_of()
        }
        1 => {
            let mut f = FlowSample::zeroed();
            stamp(&mut f, k);
            f.integration_us = 4000;
            f.quality = 200 + (k % 50) as u8;
            f.flow_integral_rad = [0.0114 + 1e-5 * (t * 3.0).sin(), 1e-5 * (t * 5.0).cos()];
            f.gyro_integral_rad = [1e-6, -2e-6, h * 1e-3];
            f.ground_distance_m = 0.28 + 0.002 * (t * 7.0).sin();
            f.velocity_body_mps = [0.8 + 0.01 * (t * 3.0).sin(), 0.001];
            f.bytes_of()
        }
        2 => {
            let mut m = MagSample::zeroed();
            stamp(&mut m, k);
            m.raw_counts = [200, -80, 400];
            m.field_body_gauss = [0.18, -0.07, 0.37];
            m.field_calibrated = [0.95 + 0.01 * t.sin(), 0.02, 0.3];
            m.heading_mag_rad = h;
            m.field_norm = 1.0;
            m.bytes_of()
        }
        3 => {
            let mut o = WheelOdom::zeroed();
            stamp(&mut o, k);
            o.edges_total = k;
            o.interval_ns = 20_000_000;
            o.distance_m = k as f64 * 0.0157;
            o.bytes_of()
        }
        4 => {
            let mut p = FusedPose::zeroed();
            stamp(&mut p, k);
            p.x_m = x;
            p.y_m = y;
            p.heading_rad = h;
            p.speed_mps = 0.8;
            for i in 0..5 {
                p.cov[i * 6] = 1e-4 * (1.0 + 0.1 * (t + i as f64).sin());
            }
            p.status.flags = FusionStatus::MODE_OUTPUT_VALID | FusionStatus::CONTRIB_FLOW;
            p.status.fused = [k as u32 / 50, k as u32, k as u32 / 3, k as u32 / 5];
            p.bytes_of()
        }
        5 => {
            let mut g = GroundTruth::zeroed();
            stamp(&mut g, k);
            g.x_m = x;
            g.y_m = y;
            g.heading_rad = h;
            g.speed_mps = 0.8;
            g.distance_m = 0.8 * t;
            g.bytes_of()
        }
        _ => {
            let mut hr = Health::zeroed();
            stamp(&mut hr, k);
            for i in 0..12 {
                hr.set_counter(&format!("counter_{i}"), (k * i) as i64);
            }
            hr.set_message("running: 1234 samples, 0 errors");
            hr.bytes_of()
        }
    }
}

trait BytesOf {
    fn bytes_of(&self) -> Vec<u8>;
}
impl<T: Message> BytesOf for T {
    fn bytes_of(&self) -> Vec<u8> {
        self.as_bytes().to_vec()
    }
}

fn main() {
    let seconds = 60u64;
    println!("logger throughput benchmark ({seconds} s of a 250 Hz pipeline per run)");

    // 1. Receive-side hand-over, single thread: push (copy into a preallocated buffer) + pop +
    //    recycle.
    let q = RecordQueue::new(4096, 256);
    let pose = sample_bytes(4, 1);
    let health = sample_bytes(6, 1);
    let n = 2_000_000u64;
    for (what, bytes) in [("pose 480 B", &pose), ("health 4216 B", &health)] {
        let t0 = Instant::now();
        for k in 0..n {
            let meta = RecordMeta {
                service: 4,
                log_time_ns: k,
                publish_time_ns: k,
                seq: k,
            };
            q.push(meta, bytes).unwrap();
            let r = q.pop().unwrap();
            std::hint::black_box(r.bytes()[0]);
            q.recycle(r);
        }
        let ns = t0.elapsed().as_nanos() as f64 / n as f64;
        println!("  queue push+pop+recycle, {what}: {ns:.0} ns per sample");
    }

    // 2. The writer into a real file, per compression.
    let mut records: Vec<(usize, u64, u64, u64, Vec<u8>)> = Vec::new();
    let mut seq = [0u64; 16];
    for s in 0..seconds {
        for (svc, count) in MIX {
            for i in 0..count {
                let k = seq[svc];
                seq[svc] += 1;
                let t = s * 1_000_000_000 + i * (1_000_000_000 / count);
                records.push((svc, t, t, k, sample_bytes(svc, k)));
            }
        }
    }
    records.sort_by_key(|r| r.1);
    let raw: usize = records.iter().map(|r| r.4.len()).sum();
    println!(
        "  {} records, {:.1} MB of sample bytes ({:.0} records/s of pipeline)",
        records.len(),
        raw as f64 * 1e-6,
        records.len() as f64 / seconds as f64
    );
    let services = logged_services();
    let dir = std::env::temp_dir();
    for compression in [
        LogCompression::None,
        LogCompression::Lz4,
        LogCompression::Zstd,
    ] {
        let path = dir.join(format!("agriloc-bench-{compression:?}.mcap"));
        let file = std::fs::File::create(&path).unwrap();
        let t0 = Instant::now();
        let mut w = LogWriter::new(
            BufWriter::with_capacity(256 * 1024, file),
            compression,
            "bench",
            &services,
            &BTreeMap::new(),
        )
        .unwrap();
        let mut last_flush = 0;
        for (svc, log_time, pub_time, k, bytes) in &records {
            w.write(*svc, *log_time, *pub_time, *k, bytes).unwrap();
            if log_time - last_flush >= 1_000_000_000 {
                last_flush = *log_time;
                w.flush().unwrap(); // the logger flushes every second
            }
        }
        let mut sink = w.finish(BTreeMap::new()).unwrap();
        sink.flush().unwrap();
        let size = sink.stream_position().unwrap();
        let dt = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let back = read_log(&path).unwrap();
        let rt = t1.elapsed().as_secs_f64();
        assert_eq!(back.records.len(), records.len());
        println!(
            "  write {compression:?}: {:.0} records/s, {:.1} MB/s of samples, {:.2} s for {} s of pipeline ({:.2} % of one core), file {:.2} MB ({:.1}:1); read back {:.0} records/s",
            records.len() as f64 / dt,
            raw as f64 * 1e-6 / dt,
            dt,
            seconds,
            dt / seconds as f64 * 100.0,
            size as f64 * 1e-6,
            raw as f64 / size as f64,
            records.len() as f64 / rt
        );
        let _ = std::fs::remove_file(&path);
    }
}
