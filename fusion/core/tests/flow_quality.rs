//! Bad light: PX4Flow samples below `flow.min_quality` are counted as `low_quality` and never
//! fused, while good-light samples (including headland turns) pass.

mod common;

use agriloc_fusion::aid::Unusable;
use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Trigger};
use agriloc_scenario::{FlowWindow, FlowWindowKind, Scenario};

const BAD_FROM_S: f64 = 10.0;
const BAD_TO_S: f64 = 20.0;

/// Flow counters (fused, low-quality) after every step, with the delayed horizon's time.
fn run(cfg: FusionConfig) -> (Vec<(i64, u32, u32)>, u32) {
    let mut scn = Scenario::builtin("demo").unwrap();
    scn.flow.windows = vec![FlowWindow {
        from_s: BAD_FROM_S,
        to_s: BAD_TO_S,
        kind: FlowWindowKind::BadLight,
    }];
    let inputs = common::generate(&scn, Some(26.0));
    let min_q = cfg.flow.min_quality;
    let below = inputs
        .iter()
        .filter(|x| matches!(x.m.kind, MeasurementKind::Flow(f) if f.quality < min_q))
        .count() as u32;
    let mut f = Fusion::new(cfg).unwrap();
    let mut trace = Vec::new();
    for x in &inputs {
        let _ = f.push(&x.m);
        if matches!(x.m.kind, MeasurementKind::Flow(_)) {
            let o = f.step(x.m.t_meas_ns, Trigger::Flow);
            let r = f.aid_records().flow;
            trace.push((
                o.t_horizon_ns,
                r.fused,
                r.unusable_by_reason[Unusable::LowQuality.index()],
            ));
        }
    }
    (trace, below)
}

/// Flow fusions while the delayed horizon is inside the bad-light window (a 0.1 s margin at
/// its start for the one average that straddles it).
fn fused_in_window(trace: &[(i64, u32, u32)]) -> u32 {
    let inside = |t: i64| t >= common::ns(BAD_FROM_S + 0.1) && t <= common::ns(BAD_TO_S);
    let counts: Vec<u32> = trace
        .iter()
        .filter(|(t, ..)| inside(*t))
        .map(|&(_, n, _)| n)
        .collect();
    counts.last().unwrap() - counts.first().unwrap()
}

#[test]
fn bad_light_is_counted_as_low_quality_and_never_fused() {
    let cfg = FusionConfig::default();
    let (trace, below) = run(cfg);
    let &(_, fused, low_quality) = trace.last().unwrap();
    // 10 s at 250 Hz of quality ~40 ± 8: essentially all of it is below the default 75 …
    assert!(below > 2400, "{below} samples below min_quality");
    // … every one of them is counted, and none is fused.
    assert_eq!(low_quality, below);
    assert_eq!(fused_in_window(&trace), 0);
    // Good light before and after (demo has headland turns) is fused: 50 Hz for ~16 s.
    assert!(fused > 700, "{fused} flow fusions");
}

#[test]
fn with_the_threshold_at_one_bad_light_is_fused() {
    // The control: the same data with PX4 EKF2's `OF_QMIN` 1 fuses the bad-light window, so
    // the test above can tell the two apart.
    let mut cfg = FusionConfig::default();
    cfg.flow.min_quality = 1;
    let (trace, below) = run(cfg);
    assert_eq!(below, 0);
    assert_eq!(trace.last().unwrap().2, 0);
    assert!(fused_in_window(&trace) > 400, "{}", fused_in_window(&trace));
}
