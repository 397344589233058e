//! Integrity on adversarial GNSS: the protection level holds (no pose flagged
//! `INTEGRITY_OK` with its error beyond `hpl_m`) and the pose does not step when RTK fixed
//! returns — with a float bias wandering 10–30 cm, fixed epochs still carrying a decaying
//! 20 cm bias after an outage, a false fix 30 cm off for three epochs, and a filter 28 cm
//! wrong when the fix returns. Synthetic generator on the demo scenario (float 20–30 s,
//! no fix 40–55 s).

mod common;

use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Output, flags};
use agriloc_scenario::Scenario;

fn config(scn: &Scenario) -> FusionConfig {
    let mut c = FusionConfig::default();
    c.mag.declination_deg = scn.mag.declination_deg;
    c
}

/// Adds `bias(t_s)` (east, north) to every GNSS position.
fn bias_gnss(inputs: &mut [common::Timed], bias: impl Fn(f64, u8) -> [f64; 2]) {
    for x in inputs {
        let t = common::secs(x.m.t_meas_ns);
        if let MeasurementKind::Gnss(g) = &mut x.m.kind {
            let b = bias(t, g.carr_soln);
            g.enu_m[0] += b[0];
            g.enu_m[1] += b[1];
        }
    }
}

#[derive(Debug, Default)]
struct Judged {
    ok_poses: usize,
    misleading: usize,
    max_ratio: f64,
    /// Largest change of the error vector between consecutive valid poses after `from_s`.
    max_step_m: f64,
    /// Largest |e(t) − e(from_s)| after `from_s`: the correction the pose underwent.
    total_correction_m: f64,
    final_err_m: f64,
}

fn judge(scn: &Scenario, outs: &[Output], from_s: f64) -> Judged {
    let tr = scn.trajectory();
    let mut j = Judged::default();
    let mut prev: Option<(f64, f64)> = None;
    let mut at_from: Option<(f64, f64)> = None;
    for o in outs {
        let t = common::secs(o.t_ns);
        let s = tr.state_at(t);
        let e = (o.x_m - s.x_m, o.y_m - s.y_m);
        let err = e.0.hypot(e.1);
        if !o.is_valid() {
            prev = None;
            continue;
        }
        if t >= from_s {
            if o.integrity_ok() {
                j.ok_poses += 1;
                // The one definition (bench `metrics::is_misleading`): beyond the PL, or
                // outside the pose's own 99.9 % ellipse (χ²₂ 13.82).
                let (a, b, d) = (o.cov[0], o.cov[1], o.cov[6]);
                let det = a * d - b * b;
                let nees = (d * e.0 * e.0 - 2.0 * b * e.0 * e.1 + a * e.1 * e.1) / det;
                j.misleading += usize::from(
                    err > o.hpl_m || nees.partial_cmp(&13.8155).is_none_or(|o| o.is_gt()),
                );
                j.max_ratio = j.max_ratio.max(err / o.hpl_m);
            }
            let e0 = *at_from.get_or_insert(e);
            j.total_correction_m = j.total_correction_m.max((e.0 - e0.0).hypot(e.1 - e0.1));
            if let Some(p) = prev {
                j.max_step_m = j.max_step_m.max((e.0 - p.0).hypot(e.1 - p.1));
            }
        }
        prev = Some(e);
        j.final_err_m = err;
    }
    j
}

fn run(scn: &Scenario, inputs: &[common::Timed]) -> (Vec<Output>, Fusion) {
    let mut f = Fusion::new(config(scn)).unwrap();
    let outs = common::run(&mut f, inputs);
    (outs, f)
}

#[test]
fn wandering_float_and_a_decaying_fixed_bias_never_mislead_nor_step() {
    let scn = Scenario::builtin("demo").unwrap();
    let mut inputs = common::generate(&scn, Some(75.0));
    // Float 20–30 s: a bias wandering between 10 and 30 cm. Fixed after the outage (55 s):
    // 20 cm of the float bias still in it, decaying with τ = 2 s.
    bias_gnss(&mut inputs, |t, carr| match carr {
        1 => [0.20 + 0.10 * (t * 0.7).sin(), 0.05 * (t * 0.3).cos()],
        2 if t >= 55.0 => [0.20 * (-(t - 55.0) / 2.0).exp(), 0.0],
        _ => [0.0; 2],
    });
    let (outs, f) = run(&scn, &inputs);
    let all = judge(&scn, &outs, 0.0);
    let reacq = judge(&scn, &outs, 55.0);
    println!("all {all:?}\nreacquisition {reacq:?}");
    assert!(all.ok_poses > 10_000);
    assert_eq!(all.misleading, 0, "max error/PL {:.2}", all.max_ratio);
    assert!(reacq.max_step_m <= 0.01, "{reacq:?}");
    assert!(reacq.final_err_m < 0.03, "{reacq:?}");
    let st = outs.last().unwrap().status;
    assert!(st.flags & flags::INTEGRITY_RTK_TRUSTED != 0);
    assert_eq!(st.pos_resets, 0);
    // Float epochs were used (10 s at 5 Hz): none left as "not needed".
    let r = f.aid_records().gnss_pos;
    assert_eq!(
        r.unusable_by_reason[agriloc_fusion::aid::Unusable::NotNeeded.index()],
        0
    );
    assert!(r.fused > 5 * 55, "fused {}", r.fused);
}

#[test]
fn a_false_fix_for_three_epochs_is_not_followed() {
    let scn = Scenario::builtin("demo").unwrap();
    let mut inputs = common::generate(&scn, Some(75.0));
    bias_gnss(&mut inputs, |t, carr| {
        if carr == 2 && (68.0..68.6).contains(&t) {
            [0.0, 0.30]
        } else {
            [0.0; 2]
        }
    });
    let (outs, _) = run(&scn, &inputs);
    let j = judge(&scn, &outs, 66.0);
    println!("{j:?}");
    assert_eq!(j.misleading, 0, "max error/PL {:.2}", j.max_ratio);
    assert!(j.total_correction_m < 0.03, "followed the false fix: {j:?}");
    let st = outs.last().unwrap().status;
    assert_eq!(st.pos_resets, 0);
    assert!(
        st.flags & flags::INTEGRITY_RTK_TRUSTED != 0,
        "trusted again"
    );
}

#[test]
fn a_steady_false_fix_after_the_outage_is_not_vouched_for_until_it_is_outlived() {
    let scn = Scenario::builtin("demo").unwrap();
    let mut inputs = common::generate(&scn, Some(80.0));
    // The fix returns at 55 s 25 cm off and holds that for 4 s (20 epochs, steady: it earns
    // trust), then is right again: what a wrong integer fix does.
    bias_gnss(&mut inputs, |t, carr| {
        if carr == 2 && (55.0..59.0).contains(&t) {
            [0.25, 0.0]
        } else {
            [0.0; 2]
        }
    });
    let (outs, _) = run(&scn, &inputs);
    let j = judge(&scn, &outs, 54.0);
    println!("{j:?}");
    assert_eq!(j.misleading, 0, "max error/PL {:.2}", j.max_ratio);
    let last = outs.last().unwrap().status;
    assert!(
        last.flags & flags::INTEGRITY_OK != 0,
        "vouched for again once the fix outlived the move"
    );
}

#[test]
fn a_filter_28_cm_off_is_pulled_in_without_a_step_and_says_so_meanwhile() {
    let scn = Scenario::builtin("demo").unwrap();
    let mut inputs = common::generate(&scn, Some(80.0));
    // Every fix before the outage is 28 cm off: the filter converges there (and is
    // overconfident about it); after the outage the fixes are right.
    bias_gnss(
        &mut inputs,
        |t, _| if t < 40.0 { [0.0, 0.28] } else { [0.0; 2] },
    );
    let (outs, _) = run(&scn, &inputs);
    // Judged from the first fix after the outage on: before it, nothing can reveal a bias
    // every fix shared.
    let j = judge(&scn, &outs, 55.4);
    println!("{j:?}");
    assert_eq!(j.misleading, 0, "max error/PL {:.2}", j.max_ratio);
    assert!(j.max_step_m <= 0.01, "{j:?}");
    assert!(j.total_correction_m > 0.2, "{j:?}");
    assert!(j.final_err_m < 0.03, "{j:?}");
}

#[test]
fn the_protection_level_while_fixed_is_below_10_cm() {
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(20.0));
    let (outs, _) = run(&scn, &inputs);
    let pl: Vec<f64> = outs
        .iter()
        .filter(|o| common::secs(o.t_ns) > 5.0 && o.integrity_ok())
        .map(|o| o.hpl_m)
        .collect();
    assert!(pl.len() > 3000);
    let max = pl.iter().copied().fold(0.0, f64::max);
    let mean = pl.iter().sum::<f64>() / pl.len() as f64;
    println!("PL while fixed: mean {mean:.4} max {max:.4} m");
    assert!(max <= 0.10, "{max}");
    // Every vouched pose is valid; a valid pose is vouched for unless the output predictor
    // refused a flow sample for it (a handful at the start of motion).
    assert!(outs.iter().all(|o| !o.integrity_ok() || o.is_valid()));
    let valid = outs.iter().filter(|o| o.is_valid()).count();
    let unvouched = outs
        .iter()
        .filter(|o| o.is_valid() && !o.integrity_ok())
        .count();
    println!("valid {valid}, of which not vouched for {unvouched}");
    assert!(
        unvouched * 200 <= valid,
        "{unvouched} of {valid} valid poses not vouched for"
    );
}
