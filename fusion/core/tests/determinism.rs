//! Bit-identical outputs: the same inputs twice, and the same inputs arriving in a different
//! interleaving within the delay window.

mod common;

use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Trigger};
use agriloc_scenario::{Rng, Scenario};
use common::{Timed, hash_outputs, run};

fn inputs(duration_s: f64) -> (Scenario, Vec<Timed>) {
    let scn = Scenario::builtin("demo").expect("demo");
    let inputs = common::generate(&scn, Some(duration_s));
    (scn, inputs)
}

#[test]
fn the_same_inputs_give_bit_identical_outputs() {
    let (_, inputs) = inputs(60.0);
    let mut a = Fusion::new(FusionConfig::default()).unwrap();
    let mut b = Fusion::new(FusionConfig::default()).unwrap();
    let oa = run(&mut a, &inputs);
    let ob = run(&mut b, &inputs);
    assert_eq!(oa.len(), ob.len());
    assert!(oa.iter().filter(|o| o.is_valid()).count() > oa.len() * 9 / 10);
    assert_eq!(hash_outputs(&oa), hash_outputs(&ob));
    // The hash does see a one-ulp change.
    let mut oc = ob.clone();
    oc[1000].x_m = f64::from_bits(oc[1000].x_m.to_bits() + 1);
    assert_ne!(hash_outputs(&oa), hash_outputs(&oc));
}

/// Delays every non-flow input by a random amount that still lands before the horizon passes
/// it (each stream keeps its own order, as iceoryx2 delivers it), and breaks arrival ties at
/// random: the interleaving the process sees changes, the outputs must not.
fn reshuffle(inputs: &[Timed], seed: u64, horizon_ns: i64, wheel_shift_max_ns: i64) -> Vec<Timed> {
    let mut rng = Rng::new(seed);
    let mut last_arrival = [i64::MIN; 4];
    let mut out: Vec<(i64, u64, Timed)> = inputs
        .iter()
        .map(|x| {
            let mut y = *x;
            let i = x.m.sensor().index();
            if !matches!(x.m.kind, MeasurementKind::Flow(_)) {
                // The latest safe arrival: before the step whose horizon reaches its time,
                // with one flow period of margin (steps come every 4 ms).
                let t_fuse = match x.m.kind {
                    MeasurementKind::Wheel(w) if !w.upper_bound && w.interval_s > 0.0 => {
                        x.m.t_meas_ns
                            - ((0.5 * w.interval_s * 1e9).round() as i64).min(wheel_shift_max_ns)
                    }
                    _ => x.m.t_meas_ns,
                };
                let latest = t_fuse + horizon_ns - 8_000_000;
                if latest > x.t_arrival_ns {
                    let slack = (latest - x.t_arrival_ns) as f64;
                    y.t_arrival_ns += (rng.uniform() * slack) as i64;
                }
            }
            y.t_arrival_ns = y.t_arrival_ns.max(last_arrival[i]);
            last_arrival[i] = y.t_arrival_ns;
            (y.t_arrival_ns, rng.next_u64(), y)
        })
        .collect();
    // Arrival order; equal arrivals in random order, but each stream keeps its own order.
    out.sort_by_key(|(t, tie, x)| (*t, *tie, x.m.seq));
    let mut per_stream: [Vec<Timed>; 4] = Default::default();
    for (_, _, x) in &out {
        per_stream[x.m.sensor().index()].push(*x);
    }
    for s in &mut per_stream {
        s.sort_by_key(|x| x.m.seq);
    }
    let mut next = [0usize; 4];
    out.iter()
        .map(|(_, _, x)| {
            let i = x.m.sensor().index();
            let y = per_stream[i][next[i]];
            next[i] += 1;
            y
        })
        .collect()
}

#[test]
fn interleaving_within_the_delay_window_does_not_change_a_bit() {
    let (_, inputs) = inputs(60.0);
    let cfg = FusionConfig::default();
    let horizon_ns = i64::from(cfg.horizon_ms) * 1_000_000;
    let shift_ns = (cfg.wheel.max_midpoint_shift_s * 1e9) as i64;
    let mut reference = Fusion::new(cfg.clone()).unwrap();
    let expected = run(&mut reference, &inputs);
    for seed in [1, 2] {
        let shuffled = reshuffle(&inputs, seed, horizon_ns, shift_ns);
        // The interleaving really differs.
        let moved = shuffled
            .iter()
            .zip(&inputs)
            .filter(|(a, b)| a.m.order_key() != b.m.order_key())
            .count();
        assert!(moved > 1000, "seed {seed}: only {moved} moved");
        let mut f = Fusion::new(cfg.clone()).unwrap();
        let got = run(&mut f, &shuffled);
        let last = got.last().unwrap();
        assert_eq!(last.status.late, [0; 4], "nothing may be late in this test");
        assert_eq!(last.status.invalid, [0; 4]);
        assert_eq!(hash_outputs(&got), hash_outputs(&expected), "seed {seed}");
    }
}

#[test]
fn a_late_input_is_the_one_visible_difference_and_it_is_counted() {
    let (_, inputs) = inputs(30.0);
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    // Every GNSS epoch of 10–20 s is held back 400 ms: beyond the 200 ms horizon.
    let mut held = std::collections::VecDeque::new();
    let mut late = 0;
    let mut outs = Vec::new();
    for x in &inputs {
        while held
            .front()
            .is_some_and(|(release, _): &(i64, Timed)| *release <= x.t_arrival_ns)
        {
            let (_, y) = held.pop_front().unwrap();
            assert_eq!(f.push(&y.m), Err(agriloc_fusion::Rejection::Late));
            late += 1;
        }
        let t = common::secs(x.m.t_meas_ns);
        if matches!(x.m.kind, MeasurementKind::Gnss(_)) {
            if (10.0..20.0).contains(&t) {
                held.push_back((x.t_arrival_ns + 400_000_000, *x));
                continue;
            }
            // The stream stays in order: what was held comes first (late).
            while let Some((_, y)) = held.pop_front() {
                assert_eq!(f.push(&y.m), Err(agriloc_fusion::Rejection::Late));
                late += 1;
            }
        }
        let _ = f.push(&x.m);
        if matches!(x.m.kind, MeasurementKind::Flow(_)) {
            outs.push(f.step(x.m.t_meas_ns, Trigger::Flow));
        }
    }
    let last = outs.last().unwrap();
    assert_eq!(late, 50);
    assert_eq!(last.status.late, [50, 0, 0, 0]);
    assert!(last.is_valid(), "dead reckoning bridged the gap");
    // During the gap the pose is dead-reckoned, and says so.
    let mid = outs.iter().find(|o| common::secs(o.t_ns) > 15.0).unwrap();
    assert!(mid.status.flags & agriloc_fusion::flags::MODE_DEAD_RECKONING != 0);
}
