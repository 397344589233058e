//! Heading observability through the PX4Flow gyro: what each way of reading it loses to the
//! firmware's float → int16 truncation (i2c.c `update_TX_buffer`). The simulated device is
//! read through the real driver on a virtual clock over the demo's four rows and three
//! headland turns; the heading a reader would integrate from the gyro alone is compared with
//! the truth per turn and per row. Gyro bias 0 (so only the conversion shows) and 0.004 rad/s
//! (not subtracted: at ≤ 50 Hz the bias becomes visible in the readings, which is what lets the
//! filter estimate it). First, the recovered / true rate for constant slow rates.
//!
//! `cargo run --release -p agriloc-px4flow --example yaw_rate`

use agriloc_producer_runtime::{SimContext, VirtualClock};
use agriloc_px4flow::driver::{Config, Px4Flow};
use agriloc_px4flow::sim::SimPx4Flow;
use agriloc_scenario::{Scenario, SegmentKind};

/// How the gyro is read.
#[derive(Clone, Copy)]
enum Method {
    /// Integral frame (0x16) every `period` ms, counts × 1e-4 rad.
    Integral { period_ms: u64, midpoint: bool },
    /// `i2c_frame` (0x00, 50-byte read with the integral frame) every 4 ms: gyro_z_rate / 8
    /// (the ±250 °/s default) held over the read interval.
    FrameRate,
}

fn name(m: Method) -> String {
    match m {
        Method::Integral {
            period_ms,
            midpoint,
        } => format!(
            "integral {:>3} Hz{}",
            1000 / period_ms,
            if midpoint { " + midpoint" } else { "" }
        ),
        Method::FrameRate => "i2c_frame gyro_z_rate 250 Hz".into(),
    }
}

/// (turn heading errors, row heading errors) in degrees.
fn run(m: Method, bias: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut s = Scenario::default();
    s.flow.windows.clear();
    s.flow.gyro_bias_rps = [0.0, 0.0, bias];
    let ctx = SimContext::new(s, Some(seed), 10_000_000_000);
    let clock = VirtualClock::new(ctx.monotonic_ns(0.0));
    let dev = SimPx4Flow::new(&ctx, clock.clone(), 0x42).expect("sim");
    let mut drv = Px4Flow::new(dev, Config::default()).expect("driver");
    let period_ms = match m {
        Method::Integral { period_ms, .. } => period_ms,
        Method::FrameRate => 4,
    };
    // Heading integrated from the gyro (board z is down: negate) at each read time.
    let mut t = ctx.monotonic_ns(1.0);
    let end = ctx.monotonic_ns(ctx.trajectory.end_time_s() + 1.0);
    let mut psi = 0.0;
    // (time, gyro heading, true heading unwrapped)
    let mut track: Vec<(f64, f64, f64)> = Vec::new();
    let mut true_prev = ctx.truth_at_ns(t).heading_rad;
    let mut true_psi = 0.0;
    while t < end {
        clock.set(t);
        let dpsi = match m {
            Method::Integral { midpoint, .. } => {
                let f = drv.read_integral_frame().expect("read");
                let c = f.gyro_z_rate_integral as f64;
                let c = if midpoint && c != 0.0 {
                    c + 0.5 * c.signum()
                } else {
                    c
                };
                -c * 1e-4
            }
            Method::FrameRate => {
                let (f, _) = drv.read_frames().expect("read");
                -(f.gyro_z_rate as f64 / 8.0) * period_ms as f64 * 1e-3
            }
        };
        psi += dpsi;
        let h = ctx.truth_at_ns(t).heading_rad;
        true_psi += agriloc_scenario::wrap_pi(h - true_prev);
        true_prev = h;
        track.push((ctx.scenario_time_s(t), psi, true_psi));
        t += period_ms * 1_000_000;
    }
    let at = |ts: f64| {
        let i = track
            .partition_point(|(t, _, _)| *t < ts)
            .min(track.len() - 1);
        (track[i].1, track[i].2)
    };
    let err = |a: f64, b: f64| {
        let ((ga, ta), (gb, tb)) = (at(a), at(b));
        ((gb - ga) - (tb - ta)).to_degrees()
    };
    let (mut turns, mut rows) = (Vec::new(), Vec::new());
    let segs = ctx.trajectory.segments();
    let mut kinds: Vec<SegmentKind> = segs.iter().map(|s| s.kind).collect();
    kinds.dedup();
    for kind in kinds {
        let span: Vec<_> = segs.iter().filter(|s| s.kind == kind).collect();
        let (a, b) = (span[0].t0, span.last().map_or(0.0, |s| s.t0 + s.duration));
        match kind {
            SegmentKind::Turn(_) => turns.push(err(a - 0.5, b + 0.5)),
            SegmentKind::Row(_) => rows.push(err(a + 0.5, b - 0.5)),
            SegmentKind::Stopped => {}
        }
    }
    (turns, rows)
}

/// The yaw rate a reader recovers from a constant `rate` seen by the gyro (rad/s): the robot
/// drives row 0 straight while the gyro's z bias is `rate`, default gyro noise; Σ Δθ / Σ T
/// over 20 s (what a filter summing the readings gets).
fn recovered(m: Method, rate: f64, seed: u64) -> f64 {
    let mut s = Scenario::default();
    s.flow.windows.clear();
    s.flow.gyro_bias_rps = [0.0, 0.0, rate];
    let ctx = SimContext::new(s, Some(seed), 10_000_000_000);
    let clock = VirtualClock::new(ctx.monotonic_ns(0.0));
    let dev = SimPx4Flow::new(&ctx, clock.clone(), 0x42).expect("sim");
    let mut drv = Px4Flow::new(dev, Config::default()).expect("driver");
    let period_ms = match m {
        Method::Integral { period_ms, .. } => period_ms,
        Method::FrameRate => 4,
    };
    let mut t = ctx.monotonic_ns(5.0);
    // The first read ends the window the power-on started.
    clock.set(t);
    drv.read_frames().expect("read");
    let (mut theta, mut span) = (0.0, 0.0);
    while t < ctx.monotonic_ns(25.0) {
        t += period_ms * 1_000_000;
        clock.set(t);
        let (f, i) = drv.read_frames().expect("read");
        let c = i.gyro_z_rate_integral as f64;
        theta += match m {
            Method::Integral { midpoint, .. } => {
                -(if midpoint && c != 0.0 {
                    c + 0.5 * c.signum()
                } else {
                    c
                }) * 1e-4
            }
            Method::FrameRate => -(f.gyro_z_rate as f64 / 8.0) * period_ms as f64 * 1e-3,
        };
        span += i.integration_timespan_us as f64 * 1e-6;
    }
    theta / span
}

fn main() {
    let slow = [
        Method::Integral {
            period_ms: 4,
            midpoint: false,
        },
        Method::Integral {
            period_ms: 4,
            midpoint: true,
        },
        Method::Integral {
            period_ms: 20,
            midpoint: false,
        },
        Method::Integral {
            period_ms: 20,
            midpoint: true,
        },
        Method::Integral {
            period_ms: 40,
            midpoint: true,
        },
        Method::Integral {
            period_ms: 100,
            midpoint: true,
        },
        Method::FrameRate,
    ];
    let rates_dps: [f64; 8] = [0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 2.0, 5.0];
    println!("recovered / true yaw rate for a constant rate seen by the gyro (20 s, 3 seeds)");
    print!("{:<34}", "method / true rate °/s");
    for r in rates_dps {
        print!(" {r:>6}");
    }
    println!();
    for m in slow {
        print!("{:<34}", name(m));
        for r in rates_dps {
            let w = r.to_radians();
            let mean = (1..=3).map(|seed| recovered(m, w, seed)).sum::<f64>() / 3.0;
            print!(" {:>6.2}", mean / w);
        }
        println!();
    }
    println!();
    let methods = [
        Method::Integral {
            period_ms: 4,
            midpoint: false,
        },
        Method::Integral {
            period_ms: 4,
            midpoint: true,
        },
        Method::Integral {
            period_ms: 8,
            midpoint: false,
        },
        Method::Integral {
            period_ms: 20,
            midpoint: false,
        },
        Method::Integral {
            period_ms: 20,
            midpoint: true,
        },
        Method::Integral {
            period_ms: 40,
            midpoint: true,
        },
        Method::Integral {
            period_ms: 100,
            midpoint: true,
        },
        Method::FrameRate,
    ];
    println!(
        "heading error from the gyro alone, 5 seeds × demo (3 headland turns of 180°, 4 rows of 25 m)"
    );
    println!(
        "{:<34} {:>9} {:>22} {:>22}",
        "method", "bias", "per turn ° mean (max)", "per row ° mean (max)"
    );
    for bias in [0.0, 0.004] {
        for m in methods {
            let (mut t, mut r) = (Vec::new(), Vec::new());
            for seed in 1..=5 {
                let (a, b) = run(m, bias, seed);
                t.extend(a);
                r.extend(b);
            }
            let s = |v: &[f64]| {
                let mean = v.iter().map(|x| x.abs()).sum::<f64>() / v.len() as f64;
                let max = v.iter().fold(0.0f64, |a, x| a.max(x.abs()));
                format!("{mean:.2} ({max:.2})")
            };
            println!("{:<34} {:>9} {:>22} {:>22}", name(m), bias, s(&t), s(&r));
        }
    }
}
