//! Figures of the odometer path: the simulated Hall sensor through the real counter.
//!
//! `cargo run --release -p agriloc-odometer --example odom_figures`

use std::time::Instant;

use agriloc_odometer::counter::{CounterConfig, EdgeCounter};
use agriloc_odometer::edges::{EdgeEvent, EdgeKind, EdgeMode};
use agriloc_odometer::{OdomSettings, sim_source};
use agriloc_producer_runtime::{SensorSource, SimContext};
use agriloc_scenario::Scenario;
use shm_types::WheelOdom;

fn run(c: &SimContext, settings: &OdomSettings) -> (Vec<WheelOdom>, f64) {
    let mut src = sim_source(c, settings).expect("sim source");
    let end = c.end_ns();
    let mut out = Vec::new();
    let mut now = c.t0_ns;
    let t = Instant::now();
    while let Some(due) = src.next_due_ns() {
        now = now.max(due);
        if now > end {
            break;
        }
        let _ = src.poll(now, &mut |s| out.push(s));
    }
    (out, t.elapsed().as_secs_f64())
}

fn main() {
    println!("# odometer distance vs truth (1 wheel, 8 magnets, nominal 1.25 m, true 1.2475 m)");
    println!(
        "scenario  edges  truth_m   truth×nom/true   odometer_m   error_m  missed  heartbeats  run_ms"
    );
    for name in ["demo", "field"] {
        for (label, slips) in [("no slip", false), ("slip windows", true)] {
            let mut s = Scenario::builtin(name).expect("built-in");
            if !slips {
                s.odom.slips.clear();
            }
            let c = SimContext::new(s, Some(1), 10_000_000_000);
            let m = &c.scenario.odom;
            let ratio = m.wheel_circumference_m / m.true_circumference_m;
            for edges in [EdgeMode::Both, EdgeMode::Rising] {
                let (out, secs) = run(
                    &c,
                    &OdomSettings {
                        edges: Some(edges),
                        ..OdomSettings::default()
                    },
                );
                let last = out.last().expect("samples");
                let truth = c.trajectory.length_m();
                println!(
                    "{name:<6} {label:<12} {:<6} {truth:>8.3}  {:>10.3}   {:>10.3}   {:+.3}   {:>4}   {:>6}   {:.1}",
                    edges.name(),
                    truth * ratio,
                    last.distance_m,
                    last.distance_m - truth * ratio,
                    last.missed_edges,
                    out.iter()
                        .filter(|s| s.event == WheelOdom::EVENT_HEARTBEAT)
                        .count(),
                    secs * 1e3
                );
            }
        }
    }

    println!();
    println!("# speed over one magnet sector vs truth at cruise, duty cycle 0.3 (demo, row 0)");
    let mut s = Scenario::default();
    s.odom.slips.clear();
    s.odom.duty_cycle = 0.3;
    let c = SimContext::new(s, Some(1), 10_000_000_000);
    let ratio = 1.25 / 1.2475;
    for edges in [EdgeMode::Both, EdgeMode::Rising] {
        let (out, _) = run(
            &c,
            &OdomSettings {
                edges: Some(edges),
                ..OdomSettings::default()
            },
        );
        let errs: Vec<f64> = out
            .iter()
            .filter(|s| s.event != WheelOdom::EVENT_HEARTBEAT && s.flags == 0)
            .filter(|s| {
                let t = c.scenario_time_s(s.header.t_meas_ns);
                t > 6.0 && t < 30.0
            })
            .map(|s| s.speed_mps - c.truth_at_ns(s.header.t_meas_ns).speed_mps * ratio)
            .collect();
        let n = errs.len() as f64;
        let mean = errs.iter().sum::<f64>() / n;
        let sd = (errs.iter().map(|e| (e - mean) * (e - mean)).sum::<f64>() / n).sqrt();
        println!(
            "{:<6} n {:>4}  speed error mean {mean:+.5} m/s  sd {sd:.5} m/s (30 µs edge jitter)",
            edges.name(),
            errs.len()
        );
    }

    println!();
    println!("# counter cost (release)");
    let mut counter = EdgeCounter::new(CounterConfig {
        edges: EdgeMode::Both,
        magnets_per_turn: 8,
        wheel_circumference_m: 1.25,
        sw_debounce_ns: 200_000,
        timestamp_offset_ns: 0,
        heartbeat_ns: 100_000_000,
    });
    let n = 10_000_000u32;
    let t = Instant::now();
    let mut acc = 0.0;
    for k in 1..=n {
        let ev = EdgeEvent {
            kind: if k % 2 == 0 {
                EdgeKind::Falling
            } else {
                EdgeKind::Rising
            },
            timestamp_ns: k as u64 * 50_000_000,
            line_seqno: k,
            seqno: k,
        };
        if let Some(s) = counter.on_edge(std::hint::black_box(&ev)).sample {
            acc += s.speed_mps;
        }
    }
    println!(
        "on_edge: {:.1} ns per edge (checksum {acc:.0})",
        t.elapsed().as_secs_f64() * 1e9 / n as f64
    );
}
