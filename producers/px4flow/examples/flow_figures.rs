//! Figures of the PX4Flow path: the simulated device read through the real driver, checks and
//! decoder on a virtual clock.
//!
//! `cargo run --release -p agriloc-px4flow --example flow_figures`

use std::time::Instant;

use agriloc_producer_runtime::{SensorSource, SimContext, VirtualClock};
use agriloc_px4flow::frame::{FrameCheck, IntegralFrame};
use agriloc_px4flow::{FlowSettings, sim_source};
use agriloc_scenario::{Scenario, SegmentKind};
use shm_types::FlowSample;

fn ctx(f: impl FnOnce(&mut Scenario)) -> SimContext {
    let mut s = Scenario::default();
    s.flow.windows.clear();
    f(&mut s);
    SimContext::new(s, Some(1), 10_000_000_000)
}

/// Samples between scenario times [a, b) at `rate_hz`.
fn samples(c: &SimContext, rate_hz: f64, a: f64, b: f64) -> Vec<FlowSample> {
    let clock = VirtualClock::new(0);
    let settings = FlowSettings {
        rate_hz: Some(rate_hz),
        ..FlowSettings::default()
    };
    let mut src = sim_source(c, clock.clone(), &settings).expect("sim source");
    let mut out = Vec::new();
    while let Some(due) = src.next_due_ns() {
        if due > c.monotonic_ns(b) {
            break;
        }
        clock.set(due);
        let _ = src.poll(due, &mut |s| {
            if c.scenario_time_s(s.header.t_meas_ns) >= a {
                out.push(s)
            }
        });
    }
    out
}

fn stats(v: &[f64]) -> (f64, f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n).sqrt();
    let max = v.iter().fold(0.0f64, |a, x| a.max(x.abs()));
    (m, sd, max)
}

fn velocity_errors(c: &SimContext, s: &[FlowSample]) -> (Vec<f64>, Vec<f64>) {
    let r = c.scenario.flow.position_m;
    let mut ex = Vec::new();
    let mut ey = Vec::new();
    for x in s.iter().filter(|x| x.flags == 0) {
        let t = c.truth_at_ns(x.header.t_meas_ns).point_velocity_body(r);
        ex.push(x.velocity_body_mps[0] - t[0]);
        ey.push(x.velocity_body_mps[1] - t[1]);
    }
    (ex, ey)
}

fn main() {
    let c = ctx(|_| {});
    let arc = c
        .trajectory
        .segments()
        .iter()
        .filter(|s| s.kind == SegmentKind::Turn(0) && s.curvature != 0.0)
        .nth(1)
        .cloned()
        .expect("a turn");

    println!("# velocity error vs true sensor-point velocity (demo scenario, seed 1)");
    println!("case              rate_hz  n      fwd mean/sd (m/s)    left mean/sd (m/s)");
    for (name, a, b) in [
        ("row, 0.8 m/s", 6.0, 30.0),
        (
            "turn arc, ω=0.33",
            arc.t0 + 0.2,
            arc.t0 + arc.duration - 0.2,
        ),
    ] {
        for rate in [250.0, 50.0] {
            let s = samples(&c, rate, a, b);
            let (ex, ey) = velocity_errors(&c, &s);
            let (mx, sx, _) = stats(&ex);
            let (my, sy, _) = stats(&ey);
            println!(
                "{name:<17} {rate:>5}  {:>5}  {mx:+.4} / {sx:.4}      {my:+.4} / {sy:.4}",
                ex.len()
            );
        }
    }

    println!();
    println!("# yaw rate from the 1e-4 rad integral steps (true rate + 0.004 rad/s gyro bias)");
    println!("case              rate_hz  seen Σθ/ΣT (rad/s)   expected    lost");
    for (name, a, b) in [
        ("row (ω = 0)", 6.0, 30.0),
        ("turn arc", arc.t0 + 0.2, arc.t0 + arc.duration - 0.2),
    ] {
        for rate in [250.0, 100.0, 50.0, 20.0] {
            let s = samples(&c, rate, a, b);
            let (th, t) = s.iter().fold((0.0, 0.0), |(th, t), x| {
                (
                    th + x.gyro_integral_rad[2],
                    t + x.integration_us as f64 * 1e-6,
                )
            });
            let truth = s
                .iter()
                .map(|x| c.truth_at_ns(x.header.t_meas_ns).yaw_rate_rps)
                .sum::<f64>()
                / s.len() as f64
                + 0.004;
            println!(
                "{name:<17} {rate:>5}    {:+.5}             {truth:+.5}    {:+.5}",
                th / t,
                truth - th / t
            );
        }
    }

    println!();
    println!("# one flipped bit per read (i2c_corrupt_probability = 1): caught by the checks?");
    let bad = ctx(|s| s.flow.i2c_corrupt_probability = 1.0);
    let clock = VirtualClock::new(0);
    let mut src = sim_source(&bad, clock.clone(), &FlowSettings::default()).expect("sim");
    let mut kept = Vec::new();
    while let Some(due) = src.next_due_ns() {
        if due > bad.monotonic_ns(40.0) {
            break;
        }
        clock.set(due);
        let _ = src.poll(due, &mut |s| kept.push(s));
    }
    let n = src.counters();
    let reads = n.frames + n.corrupt;
    let (ex, ey) = velocity_errors(&bad, &kept);
    let big = ex
        .iter()
        .zip(&ey)
        .filter(|(x, y)| x.abs() > 0.2 || y.abs() > 0.2)
        .count();
    println!(
        "reads {reads}, rejected {} ({:.1} %), passed {}; of the passed, unflagged with |error| > 0.2 m/s: {big} ({:.1} % of reads)",
        n.corrupt,
        100.0 * n.corrupt as f64 / reads as f64,
        n.frames,
        100.0 * big as f64 / reads as f64
    );

    println!();
    println!("# cost per read (release build)");
    let c = ctx(|_| {});
    let clock = VirtualClock::new(0);
    let mut src = sim_source(&c, clock.clone(), &FlowSettings::default()).expect("sim");
    let mut raws = Vec::new();
    let t = Instant::now();
    let mut count = 0u64;
    while let Some(due) = src.next_due_ns() {
        if due > c.monotonic_ns(120.0) {
            break;
        }
        clock.set(due);
        let _ = src.poll(due, &mut |s| {
            count += 1;
            if raws.len() < 4096 {
                raws.push(s);
            }
        });
    }
    let el = t.elapsed();
    println!(
        "simulated device + driver + checks + decoder: {count} reads in {:.1} ms = {:.2} µs per read",
        el.as_secs_f64() * 1e3,
        el.as_secs_f64() * 1e6 / count as f64
    );
    let frame = IntegralFrame {
        frame_count_since_last_readout: 2,
        pixel_flow_x_integral: -80,
        pixel_flow_y_integral: 3,
        gyro_x_rate_integral: 0,
        gyro_y_rate_integral: 1,
        gyro_z_rate_integral: -9,
        integration_timespan_us: 5000,
        sonar_timestamp_us: 20_000,
        ground_distance_mm: 300,
        gyro_temperature_centi_c: 3200,
        quality: 170,
    }
    .to_bytes();
    let check = FrameCheck::new(666.7);
    let decoder =
        agriloc_px4flow::velocity::FlowDecoder::new(agriloc_px4flow::velocity::DecoderConfig {
            mounting: agriloc_px4flow::velocity::Mounting::new(270.0),
            read_period_us: 4000.0,
            frame_period_us: 2500.0,
            sonar_min_m: 0.12,
            sonar_max_m: 3.5,
            sonar_max_age_us: 500_000,
        });
    let n = 10_000_000u64;
    let t = Instant::now();
    let mut acc = 0.0;
    for k in 0..n {
        let raw = std::hint::black_box(&frame);
        let f = IntegralFrame::from_bytes(raw);
        if check.check(raw, &f).is_ok() {
            acc += decoder.decode(&f, k).velocity_body_mps[0];
        }
    }
    let el = t.elapsed();
    println!(
        "parse + checks + decode alone: {:.1} ns per frame (checksum {acc:.1})",
        el.as_secs_f64() * 1e9 / n as f64
    );
}
