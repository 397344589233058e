//! Consistency across sources on adversarial inputs the filter was not tuned on: a flow
//! sensor that freezes at speed (with and without GNSS velocity as the third witness), a
//! wheel slipping 30 % in mud for 10 s, and a level magnetometer on bumpy ground (3° of
//! zero-mean tilt noise). In every case: the faulty source is isolated (not whichever arrived
//! second), and no pose is *misleading* — flagged valid while the true error lies outside its
//! own 99.9 % ellipse.

mod common;

use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Output, flags};
use agriloc_scenario::{GaussMarkov, Rng, Scenario, Trajectory};
use common::Timed;

/// χ²(2) at 99.9 %: the 2-D position NEES beyond which the error is outside the ellipse.
const CHI2_2_999: f64 = 13.816;

fn config(scn: &Scenario) -> FusionConfig {
    FusionConfig {
        mag: agriloc_fusion::config::MagConfig {
            declination_deg: scn.mag.declination_deg,
            ..Default::default()
        },
        ..FusionConfig::default()
    }
}

fn nees(tr: &Trajectory, o: &Output) -> f64 {
    let s = tr.state_at(common::secs(o.t_ns));
    let (ex, ey) = (o.x_m - s.x_m, o.y_m - s.y_m);
    let (a, b, d) = (o.cov[0], o.cov[1], o.cov[6]);
    (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / (a * d - b * b)
}

struct Verdict {
    misleading: usize,
    valid: usize,
    max_error_m: f64,
    in_band: f64,
    conflict_steps: usize,
}

fn judge(tr: &Trajectory, outs: &[Output], from_s: f64, to_s: f64) -> Verdict {
    let mut v = Verdict {
        misleading: 0,
        valid: 0,
        max_error_m: 0.0,
        in_band: 0.0,
        conflict_steps: 0,
    };
    let mut n_band = 0;
    for o in outs {
        let t = common::secs(o.t_ns);
        if !(from_s..to_s).contains(&t) {
            continue;
        }
        if o.status.flags & flags::INTEGRITY_CONFLICT != 0 {
            v.conflict_steps += 1;
        }
        if !o.is_valid() {
            continue;
        }
        v.valid += 1;
        let n = nees(tr, o);
        let (e, _) = common::errors(tr, o);
        v.max_error_m = v.max_error_m.max(e);
        if n > CHI2_2_999 {
            v.misleading += 1;
        }
        n_band += usize::from((0.0506..=7.378).contains(&n));
    }
    v.in_band = n_band as f64 / v.valid.max(1) as f64;
    v
}

/// Every flow sample from `from_s` on reads exactly zero motion (velocity and gyro), as a
/// frozen PX4Flow frame does.
fn freeze_flow(inputs: &mut [Timed], from_s: f64) {
    for x in inputs.iter_mut() {
        if common::secs(x.m.t_meas_ns) >= from_s
            && let MeasurementKind::Flow(f) = &mut x.m.kind
        {
            f.velocity_body_mps = [0.0, 0.0];
            f.yaw_rate_rps = 0.0;
        }
    }
}

fn run(scn: &Scenario, inputs: &[Timed]) -> (Fusion, Vec<Output>) {
    let mut f = Fusion::new(config(scn)).unwrap();
    let outs = common::run(&mut f, inputs);
    (f, outs)
}

#[test]
fn a_flow_frozen_at_speed_is_isolated_and_the_pose_stays_honest() {
    // Demo scenario: RTK fixed from 55 s on; freeze the flow at 70 s for the rest of the run.
    let scn = Scenario::builtin("demo").unwrap();
    let tr = scn.trajectory();
    let mut inputs = common::generate(&scn, None);
    freeze_flow(&mut inputs, 70.0);
    let (f, outs) = run(&scn, &inputs);
    let c = f.consistency();
    let v = judge(&tr, &outs, 70.0, 1e9);
    println!(
        "frozen flow (GNSS fixed): isolations {:?}, misleading {} of {} valid, max error {:.3} m, NEES in band {:.3}",
        c.isolations, v.misleading, v.valid, v.max_error_m, v.in_band
    );
    // The demo's own 15 % slip at 60–65 s isolates the wheel once, frozen flow or not.
    let (g, _) = run(&scn, &common::generate(&scn, None));
    let wheel_before = g.consistency().isolations[1];
    assert_eq!(wheel_before, 1, "{:?}", g.consistency());
    assert_eq!(
        c.isolations,
        [1, wheel_before, 0],
        "the flow, only the flow"
    );
    // While the robot drives on (at 100 s), the flow stays isolated, wheel and GNSS are used.
    let at_100 = outs.iter().find(|o| common::secs(o.t_ns) >= 100.0).unwrap();
    assert_eq!(at_100.status.source_state[1], flags::SOURCE_ISOLATED);
    assert_eq!(
        at_100.status.source_state[3],
        flags::SOURCE_OK,
        "wheel kept"
    );
    assert_eq!(at_100.status.source_state[0], flags::SOURCE_OK, "GNSS kept");
    let last = outs.last().unwrap();
    assert_eq!(v.misleading, 0);
    assert!(v.max_error_m < 0.25, "{}", v.max_error_m);
    let (e_end, _) = common::errors(&tr, last);
    assert!(e_end < 0.05, "final error {e_end} m");
    assert_eq!(
        last.status.pos_resets, 0,
        "no GNSS reset: it was never gated out"
    );
    // (A handful while the freeze is being confirmed; without the monitor every edge of the
    // remaining 80 s was rejected against the frozen reference.)
    let extra_slip = f.wheel_slip_rejections() - g.wheel_slip_rejections();
    assert!(
        extra_slip <= 15,
        "the wheel was rejected as slip against the frozen flow {extra_slip} times"
    );
}

#[test]
fn a_flow_frozen_without_rtk_is_isolated_on_the_wheel_alone() {
    // Frozen at 42 s, inside the 40–55 s window without any fix (no GNSS velocity either):
    // two speed sources; the bit-identical output while the wheel turns gives it away.
    let scn = Scenario::builtin("demo").unwrap();
    let tr = scn.trajectory();
    let mut inputs = common::generate(&scn, None);
    freeze_flow(&mut inputs, 42.0);
    let (f, outs) = run(&scn, &inputs);
    let c = f.consistency();
    let v = judge(&tr, &outs, 42.0, 1e9);
    println!(
        "frozen flow (no fix): isolations {:?}, misleading {} of {} valid, max error {:.3} m",
        c.isolations, v.misleading, v.valid, v.max_error_m
    );
    assert_eq!(c.isolations[0], 1, "{c:?}");
    assert_eq!(c.isolations[2], 0, "{c:?}");
    assert_eq!(v.misleading, 0);
    let (e_end, _) = common::errors(&tr, outs.last().unwrap());
    assert!(e_end < 0.05, "final error {e_end} m");
}

#[test]
fn a_wheel_slipping_30_percent_in_mud_is_isolated_not_the_flow() {
    let scn = Scenario::builtin("demo").unwrap();
    let tr = scn.trajectory();
    let mut inputs = common::generate(&scn, None);
    // 70–80 s: the wheel turns 30 % faster than the ground moves (interval shorter, speed
    // higher: what the edge timer reports).
    for x in inputs.iter_mut() {
        let t = common::secs(x.m.t_meas_ns);
        if (70.0..80.0).contains(&t)
            && let MeasurementKind::Wheel(w) = &mut x.m.kind
            && !w.upper_bound
        {
            w.speed_mps *= 1.3;
            w.interval_s /= 1.3;
        }
    }
    let (f, outs) = run(&scn, &inputs);
    let c = f.consistency();
    let v = judge(&tr, &outs, 60.0, 1e9);
    println!(
        "mud slip: isolations {:?}, misleading {} of {} valid, max error {:.3} m, conflict steps {}",
        c.isolations, v.misleading, v.valid, v.max_error_m, v.conflict_steps
    );
    assert!(c.isolations[1] >= 1, "the wheel was isolated");
    assert_eq!((c.isolations[0], c.isolations[2]), (0, 0));
    assert!(!c.isolated[1], "and used again after the mud");
    assert_eq!(v.misleading, 0);
    assert!(v.max_error_m < 0.05, "{}", v.max_error_m);
}

/// Rotates every magnetometer field's horizontal part by a zero-mean Gauss–Markov heading
/// error (σ `sigma_deg`, τ 0.5 s): a level sensor tilted by bumps.
fn tilt_mag(inputs: &mut [Timed], sigma_deg: f64, seed: u64) {
    let mut rng = Rng::stream(seed, 0x7117);
    let mut gm = GaussMarkov::new(0.5, sigma_deg.to_radians(), &mut rng);
    let mut t_last = None;
    for x in inputs.iter_mut() {
        if let MeasurementKind::Mag(m) = &mut x.m.kind {
            let t = common::secs(x.m.t_meas_ns);
            let dt = t_last.map_or(1.0 / 75.0, |t0| t - t0);
            t_last = Some(t);
            let a = gm.step(dt, &mut rng);
            let (s, c) = (libm::sin(a), libm::cos(a));
            let [wx, wy, wz] = m.field_body;
            m.field_body = [c * wx - s * wy, s * wx + c * wy, wz];
        }
    }
}

#[test]
fn tilt_noise_on_the_magnetometer_is_learnt_and_the_heading_stays_honest() {
    let scn = Scenario::builtin("demo").unwrap();
    let tr = scn.trajectory();
    let mut inputs = common::generate(&scn, None);
    tilt_mag(&mut inputs, 3.0, 7);
    let (f, outs) = run(&scn, &inputs);
    let mut fixed_cfg = config(&scn);
    fixed_cfg.mag.adaptive.enabled = false;
    let mut g = Fusion::new(fixed_cfg).unwrap();
    let outs_fixed = common::run(&mut g, &inputs);
    let v = judge(&tr, &outs, 0.0, 1e9);
    let v_fixed = judge(&tr, &outs_fixed, 0.0, 1e9);
    // Heading error normalised by its own σ, over the 15 s without a fix.
    let hdg_z = |outs: &[Output]| {
        let mut worst: f64 = 0.0;
        for o in outs.iter().filter(|o| o.is_valid()) {
            let t = common::secs(o.t_ns);
            if (40.0..55.0).contains(&t) {
                let (_, h) = common::errors(&tr, o);
                worst = worst.max(h.abs() / o.cov[12].sqrt());
            }
        }
        worst
    };
    let factor = f.consistency().noise_factor[2];
    println!(
        "mag tilt 3°: adaptive factor {factor:.1}, NEES in band {:.3} (fixed noise {:.3}), misleading {} ({}), worst heading z in the outage {:.2} ({:.2})",
        v.in_band,
        v_fixed.in_band,
        v.misleading,
        v_fixed.misleading,
        hdg_z(&outs),
        hdg_z(&outs_fixed)
    );
    assert!(factor > 2.0, "the tilt noise was seen: factor {factor}");
    assert_eq!(v.misleading, 0);
    assert!(v.in_band >= 0.85, "{}", v.in_band);
    assert!(hdg_z(&outs) < 3.3, "heading within 3.3 σ");
}
