//! Bad input is refused, counted, never fused, and never a panic.

mod common;

use agriloc_fusion::{
    FlowMeas, Fusion, FusionConfig, GnssMeas, InvalidReason, MagMeas, Measurement, MeasurementKind,
    Rejection, Trigger, WheelMeas,
};
use agriloc_scenario::{Rng, Scenario};
use common::{hash_outputs, run};
use proptest::prelude::*;

/// Corrupted copies of real inputs, each with the rejection it must get.
fn corrupt(x: &Measurement, k: u64) -> (Measurement, Rejection) {
    let mut m = *x;
    let inv = Rejection::Invalid;
    match (&mut m.kind, k % 4) {
        (MeasurementKind::Gnss(g), 0) => {
            g.enu_m[1] = f64::NAN;
            (m, inv(InvalidReason::NotFinite("gnss.enu_m")))
        }
        (MeasurementKind::Gnss(g), 1) => {
            g.h_acc_m = -1.0;
            (m, inv(InvalidReason::OutOfRange("gnss.h_acc_m")))
        }
        (MeasurementKind::Gnss(g), _) => {
            g.carr_soln = 7;
            (m, inv(InvalidReason::OutOfRange("gnss.carr_soln")))
        }
        (MeasurementKind::Flow(f), 0) => {
            f.yaw_rate_rps = f64::INFINITY;
            (m, inv(InvalidReason::NotFinite("flow.yaw_rate_rps")))
        }
        (MeasurementKind::Flow(f), _) => {
            f.velocity_body_mps[0] = 1e6;
            (m, inv(InvalidReason::OutOfRange("flow.velocity_body_mps")))
        }
        (MeasurementKind::Mag(g), _) => {
            g.field_body[2] = f64::NEG_INFINITY;
            (m, inv(InvalidReason::NotFinite("mag.field_body")))
        }
        (MeasurementKind::Wheel(w), _) => {
            w.speed_mps = -3.0;
            (m, inv(InvalidReason::OutOfRange("wheel.speed_mps")))
        }
    }
}

#[test]
fn nan_inf_out_of_range_backwards_and_duplicates_are_refused_counted_and_change_nothing() {
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(40.0));
    let mut clean = Fusion::new(FusionConfig::default()).unwrap();
    let expected = run(&mut clean, &inputs);

    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let mut outs = Vec::new();
    let mut injected = [0u32; 4];
    let mut prev: [Option<Measurement>; 4] = [None; 4];
    for (k, x) in inputs.iter().enumerate() {
        let i = x.m.sensor().index();
        f.push(&x.m)
            .unwrap_or_else(|e| panic!("clean input refused: {e}"));
        if k % 97 == 0 {
            let (bad, why) = corrupt(&x.m, k as u64 / 97);
            // Same identity as the accepted one: refused for its values before its seq.
            assert_eq!(f.push(&bad), Err(why));
            injected[i] += 1;
            // A duplicate of the accepted sample.
            assert_eq!(
                f.push(&x.m),
                Err(Rejection::Invalid(InvalidReason::DuplicateSeq))
            );
            injected[i] += 1;
            if let Some(p) = prev[i] {
                // An older timestamp with a fresh sequence number.
                let back = Measurement {
                    seq: x.m.seq + 1_000_000,
                    t_meas_ns: p.t_meas_ns,
                    ..x.m
                };
                assert_eq!(
                    f.push(&back),
                    Err(Rejection::Invalid(InvalidReason::TimeBackwards))
                );
                injected[i] += 1;
            }
        }
        prev[i] = Some(x.m);
        if matches!(x.m.kind, MeasurementKind::Flow(_)) {
            outs.push(f.step(x.m.t_meas_ns, Trigger::Flow));
        }
    }
    // An unset timestamp and one far in the future.
    let mut zero = inputs[0].m;
    zero.t_meas_ns = 0;
    assert_eq!(
        f.push(&zero),
        Err(Rejection::Invalid(InvalidReason::TimeNotPositive))
    );
    let mut ahead = inputs.last().unwrap().m;
    ahead.t_meas_ns += 3_600_000_000_000;
    ahead.seq += 10_000_000;
    assert_eq!(
        f.push(&ahead),
        Err(Rejection::Invalid(InvalidReason::FromTheFuture))
    );
    injected[zero.sensor().index()] += 1;
    injected[ahead.sensor().index()] += 1;
    // The refused future sample did not poison its stream: the next real one is accepted.
    let mut next = inputs.last().unwrap().m;
    next.t_meas_ns += 4_000_000;
    next.seq += 1;
    assert_eq!(f.push(&next), Ok(()));
    let last = f.step(outs.last().unwrap().t_ns + 4_000_000, Trigger::Flow);
    assert_eq!(last.status.invalid, injected);
    assert!(injected.iter().all(|&n| n > 0), "{injected:?}");
    // Nothing of it reached the filter.
    assert_eq!(hash_outputs(&outs), hash_outputs(&expected));
}

#[test]
fn a_restarted_producer_is_a_new_generation_not_a_duplicate() {
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(5.0));
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let mags: Vec<_> = inputs
        .iter()
        .filter(|x| matches!(x.m.kind, MeasurementKind::Mag(_)))
        .collect();
    f.push(&mags[0].m).unwrap();
    f.push(&mags[1].m).unwrap();
    // The restarted producer counts from 0 again.
    let restarted = Measurement {
        generation: 1,
        seq: 0,
        ..mags[2].m
    };
    assert_eq!(f.push(&restarted), Ok(()));
    let stale = Measurement {
        generation: 0,
        seq: 9,
        ..mags[3].m
    };
    assert_eq!(
        f.push(&stale),
        Err(Rejection::Invalid(InvalidReason::StaleGeneration))
    );
}

fn any_f64() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -2.0f64..2.0,
        1 => any::<u64>().prop_map(f64::from_bits),
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(0.0),
    ]
}

fn any_measurement() -> impl Strategy<Value = Measurement> {
    let gnss = (
        any_f64(),
        any_f64(),
        any_f64(),
        0u8..8,
        0u8..4,
        any::<bool>(),
        any_f64(),
    )
        .prop_map(|(e, n, acc, fix, carr, ok, v)| {
            MeasurementKind::Gnss(GnssMeas {
                enu_m: [e * 10.0, n * 10.0, 0.0],
                h_acc_m: acc.abs(),
                v_acc_m: acc.abs(),
                fix_type: fix,
                carr_soln: carr,
                gnss_fix_ok: ok,
                num_sv: 12,
                p_dop: 1.0,
                vel_en_mps: Some([v, -v]),
                s_acc_mps: 0.05,
            })
        });
    let flow = (
        any_f64(),
        any_f64(),
        any_f64(),
        any::<u8>(),
        any_f64(),
        any::<bool>(),
    )
        .prop_map(|(vx, vy, w, q, d, stale)| {
            MeasurementKind::Flow(FlowMeas {
                velocity_body_mps: [vx, vy],
                yaw_rate_rps: w,
                quality: q,
                ground_distance_m: 0.3 + d * 0.01,
                integration_s: 0.004,
                stale,
                sonar_invalid: false,
                bad_interval: false,
            })
        });
    let mag = (any_f64(), any_f64(), any_f64(), any::<bool>()).prop_map(|(x, y, z, ov)| {
        MeasurementKind::Mag(MagMeas {
            field_body: [x, y, z],
            overflow: ov,
            calibrated: true,
        })
    });
    let wheel = (any_f64(), any_f64(), any::<bool>()).prop_map(|(v, i, ub)| {
        MeasurementKind::Wheel(WheelMeas {
            speed_mps: v,
            interval_s: i,
            upper_bound: ub,
            metres_per_edge: 0.078,
        })
    });
    (
        prop_oneof![gnss, flow, mag, wheel],
        0i64..5_000_000,
        0u32..2,
    )
        .prop_map(|(kind, dt, g)| Measurement {
            t_meas_ns: dt,
            generation: g,
            seq: 0,
            kind,
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Garbage in any order never panics, and the output stays finite.
    #[test]
    fn arbitrary_input_never_panics_and_outputs_stay_finite(
        ms in proptest::collection::vec(any_measurement(), 1..400),
        seed in any::<u64>(),
    ) {
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        let mut rng = Rng::new(seed);
        let mut t = 1_000_000_000i64;
        for (k, mut m) in ms.into_iter().enumerate() {
            t += m.t_meas_ns;
            m.t_meas_ns = t - (rng.uniform() * 3e8) as i64;
            m.seq = k as u64;
            let _ = f.push(&m);
            if k % 2 == 0 {
                let out = f.step(t, if rng.chance(0.2) { Trigger::Timer } else { Trigger::Flow });
                for v in [out.x_m, out.y_m, out.heading_rad, out.speed_mps, out.yaw_rate_rps] {
                    prop_assert!(v.is_finite());
                }
                prop_assert!(out.cov.iter().all(|v| v.is_finite()));
            }
        }
    }
}

/// A step timed 1e18 ns ahead (a bogus trigger, a clock fault) is held to `max_future_ms`
/// beyond everything seen, counted, and fusion goes on: the inputs after it are fused, not
/// refused as late for the rest of the run.
#[test]
fn a_step_far_in_the_future_is_held_and_fusion_goes_on() {
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(20.0));
    let (before, after): (Vec<_>, Vec<_>) = inputs
        .iter()
        .partition(|x| x.m.t_meas_ns < inputs[0].m.t_meas_ns + 10_000_000_000);
    let before: Vec<_> = before.into_iter().copied().collect();
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let last = *run(&mut f, &before).last().unwrap();
    assert!(last.is_valid());
    assert_eq!(last.status.steps_clamped, 0);
    let newest = before.iter().map(|x| x.m.t_meas_ns).max().unwrap();
    let bogus = f.step(last.t_ns + 1_000_000_000_000_000_000, Trigger::Flow);
    let bound = newest.max(last.t_ns) + 1_000_000_000;
    assert_eq!(bogus.t_ns, bound, "held to max_future_ms beyond the newest");
    assert_eq!(bogus.status.steps_clamped, 1);
    // The next 1 s of inputs is behind the held step's horizon (late); then fusion resumes.
    let late_before = bogus.status.late.iter().sum::<u32>();
    let after: Vec<_> = after.into_iter().copied().collect();
    let outs = run(&mut f, &after);
    let end = *outs.last().unwrap();
    let late = end.status.late.iter().sum::<u32>() - late_before;
    let n_after = after.len() as u32;
    assert!(late < n_after / 5, "{late} of {n_after} inputs late");
    assert!(end.is_valid(), "fusion goes on after the bogus step");
    assert!(end.status.fused.iter().sum::<u32>() > last.status.fused.iter().sum::<u32>() + 500);
    assert_eq!(end.status.steps_clamped, 1);
    let truth = scn.trajectory().state_at(common::secs(end.t_ns));
    assert!((end.x_m - truth.x_m).hypot(end.y_m - truth.y_m) < 0.1);
}
