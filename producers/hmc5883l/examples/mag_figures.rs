//! Prints the magnetometer calibration figures (reproducible: fixed seeds, virtual clock).
//!
//! `cargo run --release -p agriloc-hmc5883l --example mag_figures`

use std::time::Instant;

use agriloc_hmc5883l::calibration::{
    CheckPoint, FitOptions, MatrixRoot, check_level_turn, fit, root_rotation_deg_2x2,
    sphere_directions, tilt_heading_error_max_deg,
};
use agriloc_hmc5883l::capture::{SimCaptureKind, scenario_config, simulate_capture};
use agriloc_hmc5883l::decode::{AxisRemap, MagDecoder};
use agriloc_hmc5883l::{MagSettings, calibrate_sim, decode_capture, sim_source};
use agriloc_producer_runtime::{SensorSource, SimContext};
use agriloc_scenario::{BUILTIN, Rng, Scenario};

fn apply(a: &[[f64; 3]; 3], c: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    let m = a.map(|r| r[0] * b[0] + r[1] * b[1] + r[2] * b[2]);
    [m[0] + c[0], m[1] + c[1], m[2] + c[2]]
}

/// A random symmetric soft iron (scales 0.8–1.2, cross-axis ±5 %) and hard iron (±0.3 G).
fn random_distortion(rng: &mut Rng) -> ([[f64; 3]; 3], [f64; 3]) {
    let mut a = [[0.0; 3]; 3];
    for (i, j) in [(0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2)] {
        let v = if i == j {
            rng.range(0.8, 1.2)
        } else {
            rng.range(-0.05, 0.05)
        };
        a[i][j] = v;
        a[j][i] = v;
    }
    let c = [0; 3].map(|_| rng.range(-0.3, 0.3));
    (a, c)
}

fn synthetic_case(seed: u64, root: MatrixRoot) -> (f64, f64, f64) {
    let mut rng = Rng::new(seed);
    let (a, c) = random_distortion(&mut rng);
    let f = 0.48;
    let incl = 65f64.to_radians();
    let pts: Vec<[f64; 3]> = sphere_directions(400)
        .into_iter()
        .map(|d| apply(&a, c, d.map(|v| v * f)).map(|v| v + rng.normal(0.002)))
        .collect();
    let cal = fit(
        &pts,
        &FitOptions {
            root,
            ..FitOptions::default()
        },
    )
    .expect("synthetic fit");
    let turn: Vec<CheckPoint> = (0..360)
        .map(|k| {
            let h = (k as f64).to_radians();
            let b = [h.cos() * incl.cos(), -h.sin() * incl.cos(), incl.sin()].map(|v| v * f);
            CheckPoint {
                field_sensor_gauss: apply(&a, c, b).map(|v| v + rng.normal(0.002)),
                reference_deg: k as f64,
            }
        })
        .collect();
    let r = check_level_turn(&turn, &cal.params, &AxisRemap::IDENTITY, 0.0).expect("check");
    (
        r.heading_err_before_deg,
        r.heading_err_after_deg,
        r.heading_offset_after_deg,
    )
}

fn main() {
    println!("== Cholesky vs symmetric square root, 2-D block [[1, e], [e, 1.1]] (fusion.md §6.2)");
    for e in [0.02, 0.05, 0.10] {
        println!("  e = {e:.2}: rotation {:.2}°", root_rotation_deg_2x2(e));
    }

    println!(
        "\n== Synthetic distortions: 20 random symmetric soft irons (0.8–1.2, ±5 %), hard iron ±0.3 G,"
    );
    println!(
        "   F = 0.48 G, I = 65°, 2 mG noise, 400 sphere directions; level 360° check (mean |err| after mean-offset removal)"
    );
    for root in [MatrixRoot::Symmetric, MatrixRoot::Cholesky] {
        let (mut b, mut a, mut worst, mut off) = (0.0, 0.0, 0.0f64, 0.0f64);
        for seed in 0..20 {
            let (before, after, offset) = synthetic_case(100 + seed, root);
            b += before / 20.0;
            a += after / 20.0;
            worst = worst.max(after);
            off = off.max(offset.abs());
        }
        println!(
            "  {root:?}: before {b:.2}°, after {a:.3}° (worst of 20: {worst:.3}°), largest removed offset {off:.2}°"
        );
    }

    println!(
        "\n== Simulated chip (scenario MagModel defaults, shared by every built-in scenario), calibrate_sim:"
    );
    println!("   60 s free rotations at 75 Hz → fit → simulated level 360° turn at 10°/s");
    {
        let name = "demo";
        let sc = Scenario::builtin(name).expect("builtin");
        for seed in 1u64..=5 {
            let ctx = SimContext::new(sc.clone(), Some(seed), 1_000_000_000);
            let out = std::env::temp_dir().join(format!("mag-fig-{name}-{seed}.toml"));
            let r = calibrate_sim(&ctx, &out).expect("calibrate_sim");
            let _ = std::fs::remove_file(&out);
            let c = &r.check;
            println!(
                "  {name:16} seed {seed}: before {:6.2}° (max {:6.2}°)  after {:.3}° (max {:.3}°, offset {:+.3}°)  |w|-1 RMS {:.2} %  fit RMS {:.2} %",
                c.heading_err_before_deg,
                c.heading_err_before_max_deg,
                c.heading_err_after_deg,
                c.heading_err_after_max_deg,
                c.heading_offset_after_deg,
                c.field_norm_residual_rms * 100.0,
                r.calibration.fit.residual_rms * 100.0
            );
        }
    }

    println!(
        "\n== Published samples of the sim backend over whole scenario runs (absolute error vs truth, no offset removed)"
    );
    for name in BUILTIN {
        let sc = Scenario::builtin(name).expect("builtin");
        let decl = sc.mag.declination_deg;
        let ctx = SimContext::new(sc, Some(1), 1_000_000_000);
        let cal = std::env::temp_dir().join(format!("mag-fig-run-{name}.toml"));
        calibrate_sim(&ctx, &cal).expect("calibrate_sim");
        for (label, settings) in [
            ("uncalibrated", MagSettings::default()),
            (
                "calibrated",
                MagSettings {
                    calibration: Some(cal.clone()),
                    ..MagSettings::default()
                },
            ),
        ] {
            let mut src = sim_source(&ctx, &settings).expect("sim source");
            let end = ctx.end_ns();
            let mut errs = Vec::new();
            let mut gated = Vec::new();
            while let Some(due) = src.next_due_ns() {
                if due > end {
                    break;
                }
                let _ = src.poll(due, &mut |s| {
                    let t = ctx.truth_at_ns(s.header.t_meas_ns);
                    let truth = (90.0 - t.heading_rad.to_degrees()).rem_euclid(360.0);
                    let h = (s.heading_mag_rad.to_degrees() + decl).rem_euclid(360.0);
                    let e = ((h - truth + 540.0).rem_euclid(360.0) - 180.0).abs();
                    errs.push(e);
                    // What the fusion's |w| gate (±15 %) would let through.
                    if (s.field_norm - 1.0).abs() <= 0.15 {
                        gated.push(e);
                    }
                });
            }
            let stats = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
                (mean, v[(v.len() * 95) / 100], v[v.len() - 1])
            };
            let n = errs.len();
            let (mean, p95, max) = stats(&mut errs);
            println!(
                "  {name:16} {label:12}: {n} samples, mean |err| {mean:.3}°, p95 {p95:.3}°, max {max:.3}°"
            );
            if label == "calibrated" {
                let g = gated.len();
                let (mean, p95, max) = stats(&mut gated);
                println!(
                    "  {name:16} {:12}  a ±15 % |w| gate rejects {}; the other {g}: mean {mean:.3}°, p95 {p95:.3}°, max {max:.3}°",
                    "",
                    n - g
                );
            }
        }
        let _ = std::fs::remove_file(&cal);
    }

    println!(
        "\n== Tilt without an accelerometer, I = 64° (level formula): largest error atan(tan I · sin θ)"
    );
    for t in [0.5, 1.0, 2.0, 3.0, 5.0, 10.0] {
        let max = tilt_heading_error_max_deg(t, 64.0);
        println!(
            "  θ = {t:4.1}°: max {max:5.2}° (θ·tan I = {:5.2}°), mean over a turn ≈ {:5.2}°",
            t * 64f64.to_radians().tan(),
            max * 2.0 / std::f64::consts::PI
        );
    }

    println!("\n== Cost");
    let ctx = SimContext::new(Scenario::default(), Some(1), 1_000_000_000);
    let cfg = scenario_config(&ctx).expect("config");
    let rot = simulate_capture(
        &ctx,
        SimCaptureKind::Rotations { duration_s: 60.0 },
        cfg,
        AxisRemap::IDENTITY,
    )
    .expect("capture");
    let pts = decode_capture(&rot).fields_gauss;
    let t = Instant::now();
    let n_fit = 20;
    for _ in 0..n_fit {
        std::hint::black_box(fit(&pts, &FitOptions::default()).expect("fit"));
    }
    println!(
        "  fit of {} points: {:.2} ms",
        pts.len(),
        t.elapsed().as_secs_f64() * 1e3 / n_fit as f64
    );
    let dec = MagDecoder::new(1090, AxisRemap::IDENTITY);
    let bytes: Vec<[u8; 6]> = rot.records.iter().map(|r| r.bytes).collect();
    let t = Instant::now();
    let reps = 200;
    let mut acc = 0.0;
    for _ in 0..reps {
        for b in &bytes {
            if let Ok(r) = dec.decode(std::hint::black_box(b)) {
                acc += r.heading_mag_rad;
            }
        }
    }
    std::hint::black_box(acc);
    println!(
        "  decode: {:.1} ns per 6-byte read",
        t.elapsed().as_secs_f64() * 1e9 / (reps * bytes.len()) as f64
    );
}
