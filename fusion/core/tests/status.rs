//! What the status says when sources come and go: timer ticks dead-reckon, a silent source
//! becomes lost, contribution flags follow the timeouts.

mod common;

use agriloc_fusion::{Fusion, FusionConfig, Measurement, MeasurementKind, Trigger, flags};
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
    let no_wheel = inputs
        .iter()
        .map(|x| x.m)
        .filter(|m| !matches!(m.kind, MeasurementKind::Wheel(_)));
    common::run_each(&mut f, no_wheel, |_, o| last = Some(o));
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

/// GNSS goes silent at 10 s; the GNSS source state at `t_now` = 10.6 s and 11.5 s.
fn gnss_state_after_silence(cfg: FusionConfig) -> [u8; 2] {
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(13.0));
    let cut = common::ns(10.0);
    let probes = [common::ns(10.6), common::ns(11.5)];
    let mut f = Fusion::new(cfg).unwrap();
    let mut states = [flags::SOURCE_ABSENT; 2];
    common::run_each(&mut f, gnss_until(&inputs, cut), |_, o| {
        for (s, &t) in states.iter_mut().zip(&probes) {
            if o.t_ns <= t {
                *s = o.status.source_state[0];
            }
        }
        // Flow, mag and wheel keep arriving: none of them is lost meanwhile.
        assert!(
            o.status.source_state[1..]
                .iter()
                .all(|&s| s == flags::SOURCE_OK
                    || s == flags::SOURCE_REJECTING
                    || o.t_ns < common::ns(2.0))
        );
    });
    states
}

/// The inputs with the GNSS silent after `cut`.
fn gnss_until(inputs: &[common::Timed], cut: i64) -> impl Iterator<Item = Measurement> + '_ {
    inputs
        .iter()
        .map(|x| x.m)
        .filter(move |m| !(matches!(m.kind, MeasurementKind::Gnss(_)) && m.t_meas_ns > cut))
}

#[test]
fn each_source_has_its_own_timeouts() {
    use agriloc_fusion::{Sensor, SourceTimeouts};
    let d = FusionConfig::default();
    assert_eq!(d.source_timeouts(Sensor::Gnss), SourceTimeouts::GNSS);
    assert_eq!(d.source_timeouts(Sensor::Flow), SourceTimeouts::FLOW);
    // A 5 Hz receiver silent for 0.6 s (3 epochs) is not lost yet — a flow sensor silent
    // that long would be (0.25 s) — after 1.5 s it is.
    const { assert!(SourceTimeouts::FLOW.lost_s < 0.6) };
    assert_eq!(
        gnss_state_after_silence(d.clone()),
        [flags::SOURCE_OK, flags::SOURCE_LOST]
    );
    // Its own key shortens it; `status.*` is the default for sources without their own key.
    let mut own = d.clone();
    own.gnss.lost_timeout_s = Some(0.3);
    own.status.lost_timeout_s = Some(3.0);
    assert_eq!(own.source_timeouts(Sensor::Gnss).lost_s, 0.3);
    assert_eq!(own.source_timeouts(Sensor::Mag).lost_s, 3.0);
    assert_eq!(gnss_state_after_silence(own)[0], flags::SOURCE_LOST);
    let mut global = d.clone();
    global.status.lost_timeout_s = Some(3.0);
    assert_eq!(
        gnss_state_after_silence(global),
        [flags::SOURCE_OK, flags::SOURCE_REJECTING]
    );
    // Out of range names the key.
    let mut bad = d;
    bad.wheel.contrib_timeout_s = Some(0.0);
    assert_eq!(bad.validate().unwrap_err().key, "wheel.contrib_timeout_s");
}

#[test]
fn yaw_aligned_only_once_the_heading_is_observed() {
    // An uncalibrated magnetometer gives the initial heading but is never fused; without GNSS
    // velocity until 6 s nothing observes the heading before then.
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(10.0));
    let vel_from = common::ns(6.0);
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let (mut initialised_unaligned, mut aligned_at) = (0u32, None);
    let altered = inputs.iter().map(|x| {
        let mut m = x.m;
        match &mut m.kind {
            MeasurementKind::Mag(mg) => mg.calibrated = false,
            MeasurementKind::Gnss(g) if m.t_meas_ns < vel_from => g.vel_en_mps = None,
            _ => {}
        }
        m
    });
    common::run_each(&mut f, altered, |f, o| {
        let aligned = o.status.flags & flags::MODE_YAW_ALIGNED != 0;
        if f.delayed_state().is_some() && !aligned {
            initialised_unaligned += 1;
        }
        if aligned && aligned_at.is_none() {
            aligned_at = Some(o.t_horizon_ns);
        }
    });
    assert_eq!(f.aid_records().mag.fused, 0);
    assert!(initialised_unaligned > 250, "{initialised_unaligned} steps");
    // The first GNSS velocity at speed after 6 s aligns it.
    let t = aligned_at.expect("aligned once GNSS velocity is fused");
    assert!(
        t >= vel_from && t < vel_from + 1_000_000_000,
        "{}",
        common::secs(t)
    );
}

#[test]
fn rtk_state_is_zero_once_the_receiver_is_lost() {
    let scn = Scenario::builtin("demo").unwrap();
    let inputs = common::generate(&scn, Some(12.0));
    let cut = common::ns(8.0);
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let (mut at_cut, mut last) = (None, None);
    common::run_each(&mut f, gnss_until(&inputs, cut), |_, o| {
        if o.t_ns <= cut {
            at_cut = Some(o.status);
        }
        last = Some(o.status);
    });
    assert_eq!(at_cut.unwrap().rtk_state, 2, "demo is RTK fixed");
    let last = last.unwrap();
    assert_eq!(last.source_state[0], flags::SOURCE_LOST);
    assert_eq!(last.rtk_state, 0);
}
