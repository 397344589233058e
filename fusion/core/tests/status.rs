//! What the status says when sources come and go: timer ticks dead-reckon, a silent source
//! becomes lost, contribution flags follow the timeouts.

mod common;

use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Trigger, flags};
use agriloc_scenario::Scenario;

#[test]
fn timer_ticks_dead_reckon_and_a_silent_flow_is_lost() {
    let scn = Scenario::builtin("demo").unwrap();
    let tr = scn.trajectory();
    let inputs = common::generate(&scn, Some(16.0));
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let outs = common::run(&mut f, &inputs);
    let last = *outs.last().unwrap();
    assert!(last.is_valid());
    assert!(last.status.flags & flags::CONTRIB_FLOW != 0);
    assert_eq!(last.status.flags & flags::MODE_TIMER_TICK, 0);
    assert_eq!(last.status.source_state[1], flags::SOURCE_OK);
    // The flow producer dies: only the 4 ms timer steps, for 1.5 s.
    let t0 = last.t_ns;
    let mut tick = last;
    for k in 1..=375 {
        tick = f.step(t0 + k * 4_000_000, Trigger::Timer);
        assert!(tick.status.flags & flags::MODE_TIMER_TICK != 0);
        assert!(tick.x_m.is_finite() && tick.y_m.is_finite());
    }
    // Dead reckoning on the last motion: ~0.8 m/s east for 1.5 s, along the true path.
    let moved = (tick.x_m - last.x_m).hypot(tick.y_m - last.y_m);
    assert!((moved - 1.2).abs() < 0.05, "moved {moved} m");
    let truth = tr.state_at(common::secs(tick.t_ns));
    assert!((tick.x_m - truth.x_m).hypot(tick.y_m - truth.y_m) < 0.05);
    assert_eq!(tick.status.source_state[1], flags::SOURCE_LOST);
    assert_eq!(tick.status.flags & flags::CONTRIB_FLOW, 0);
    assert!(tick.sigma_xy_m() > last.sigma_xy_m(), "uncertainty grows");
    // The horizon still advanced: nothing was left behind in the buffer.
    assert_eq!(
        tick.t_horizon_ns,
        (tick.t_ns - 200_000_000) / 4_000_000 * 4_000_000
    );
}

#[test]
fn sources_absent_before_their_first_sample_and_counted_per_sensor() {
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(8.0));
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    // Everything but the wheel.
    let mut last = None;
    for x in inputs
        .iter()
        .filter(|x| !matches!(x.m.kind, MeasurementKind::Wheel(_)))
    {
        let _ = f.push(&x.m);
        if matches!(x.m.kind, MeasurementKind::Flow(_)) {
            last = Some(f.step(x.m.t_meas_ns, Trigger::Flow));
        }
    }
    let s = last.unwrap().status;
    assert_eq!(s.source_state[3], flags::SOURCE_ABSENT);
    assert_eq!(s.fused[3], 0);
    assert_eq!(s.flags & flags::CONTRIB_WHEEL, 0);
    assert!(
        s.fused[0] > 20 && s.fused[1] > 1000 && s.fused[2] > 20,
        "{:?}",
        s.fused
    );
    assert!(s.flags & flags::MODE_YAW_ALIGNED != 0);
    assert_eq!(s.rtk_state, 2);
    assert!(s.t_last_abs_fix_ns > common::T0_NS);
    assert!(
        s.watermark_ns[1] >= s.watermark_ns[0],
        "flow is consumed up to now"
    );
}
