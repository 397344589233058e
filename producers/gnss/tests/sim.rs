//! The simulated receiver through the production decoder: RTK state flags per window, fixes
//! equal to the antenna truth within the configured noise, determinism given the poll times.

use agriloc_gnss::{GnssSettings, sim_source};
use agriloc_producer_runtime::{SensorSource, SimContext};
use agriloc_scenario::{GnssWindow, RtkState, Scenario};
use shm_types::{GnssFix, Health, Message};

const T0: u64 = 10_000_000_000;

fn scenario() -> Scenario {
    let mut s = Scenario::default();
    s.gnss.windows = vec![
        GnssWindow {
            from_s: 10.0,
            to_s: 20.0,
            state: RtkState::Float,
        },
        GnssWindow {
            from_s: 20.0,
            to_s: 30.0,
            state: RtkState::Gnss3d,
        },
        GnssWindow {
            from_s: 30.0,
            to_s: 40.0,
            state: RtkState::NoFix,
        },
    ];
    s.gnss.nmea_gga = true;
    s.duration_s = Some(50.0);
    s
}

/// Runs a source at the given poll times (virtual clock: the source reads no clock).
fn run(
    src: &mut impl SensorSource<Sample = GnssFix>,
    polls: impl Iterator<Item = u64>,
) -> Vec<GnssFix> {
    let mut out = Vec::new();
    for t in polls {
        src.poll(t, &mut |f| out.push(f)).unwrap();
    }
    out
}

/// Polls exactly when the source says it is due, up to `end`.
fn run_due(src: &mut impl SensorSource<Sample = GnssFix>, end: u64) -> Vec<GnssFix> {
    let mut out = Vec::new();
    while let Some(due) = src.next_due_ns() {
        if due > end {
            break;
        }
        src.poll(due, &mut |f| out.push(f)).unwrap();
    }
    out
}

#[test]
fn windows_give_the_right_flags_and_fixes_match_the_antenna_truth() {
    let ctx = SimContext::new(scenario(), Some(3), T0);
    let mut src = sim_source(&ctx, &GnssSettings::default()).unwrap();
    let fixes = run_due(&mut src, ctx.monotonic_ns(49.9));
    // 5 Hz, epochs at k·200 ms, the last at 49.8 s arrives at 49.9 s.
    assert_eq!(fixes.len(), 250);
    let m = &ctx.scenario.gnss;
    let (mut se_fixed, mut n_fixed, mut se_float, mut n_float) = (0.0, 0, 0.0, 0);
    for f in &fixes {
        // Receiver latency configured = the sim's: t_meas is the epoch's time of validity.
        let t_s = ctx.scenario_time_s(f.header.t_meas_ns);
        assert!(
            (t_s * 5.0 - (t_s * 5.0).round()).abs() < 1e-9,
            "on the 5 Hz grid: {t_s}"
        );
        assert!(f.has(GnssFix::FLAG_CLOSED_BY_EOE) && f.has(GnssFix::FLAG_HAS_RELPOS));
        let truth = ctx.truth_at_ns(f.header.t_meas_ns).point_enu(m.lever_arm_m);
        let (de, dn) = (f.enu_m[0] - truth[0], f.enu_m[1] - truth[1]);
        match m.state_at(t_s) {
            RtkState::Fixed => {
                assert_eq!(
                    (f.fix_type, f.carr_soln, f.relpos_carr_soln),
                    (3, 2, 2),
                    "t {t_s}"
                );
                assert!(f.has(GnssFix::FLAG_GNSS_FIX_OK) && f.has(GnssFix::FLAG_DIFF_SOLN));
                assert!(f.has(GnssFix::FLAG_RELPOS_VALID) && f.has(GnssFix::FLAG_HIGH_PRECISION));
                assert_eq!(f.enu_origin, GnssFix::ENU_BASE);
                assert!(
                    (f.h_acc_m - m.fixed_h_acc_m).abs() < 1e-9,
                    "reported hAcc (optimistic)"
                );
                assert!(
                    de.abs() < 5.0 * m.fixed_sigma_m && dn.abs() < 5.0 * m.fixed_sigma_m,
                    "{de} {dn}"
                );
                se_fixed += de * de + dn * dn;
                n_fixed += 2;
            }
            RtkState::Float => {
                assert_eq!((f.fix_type, f.carr_soln, f.relpos_carr_soln), (3, 1, 1));
                assert!(f.has(GnssFix::FLAG_RELPOS_VALID));
                assert!((f.h_acc_m - m.float_h_acc_m).abs() < 1e-9);
                assert!(de.abs() < 5.0 * m.float_sigma_m && dn.abs() < 5.0 * m.float_sigma_m);
                se_float += de * de + dn * dn;
                n_float += 2;
            }
            RtkState::Gnss3d => {
                assert_eq!((f.fix_type, f.carr_soln), (3, 0));
                assert!(f.has(GnssFix::FLAG_GNSS_FIX_OK) && !f.has(GnssFix::FLAG_DIFF_SOLN));
                assert!(!f.has(GnssFix::FLAG_RELPOS_VALID));
                // Absolute fix around the base (= datum): same frame, metre-level error.
                assert!(f.has(GnssFix::FLAG_ENU_VALID) && f.enu_origin == GnssFix::ENU_BASE);
                assert!(de.abs() < 5.0 * m.gnss3d_sigma_m && dn.abs() < 5.0 * m.gnss3d_sigma_m);
            }
            RtkState::NoFix => {
                assert_eq!((f.fix_type, f.carr_soln), (0, 0));
                assert!(!f.has(GnssFix::FLAG_GNSS_FIX_OK));
                assert!(!f.has(GnssFix::FLAG_ENU_VALID) && !f.has(GnssFix::FLAG_HAS_VELOCITY));
            }
        }
    }
    // The real error has the configured size (RMS per axis within a factor of 2: the
    // Gauss–Markov processes are correlated over seconds, so a 40 s sample is short).
    let rms_fixed = (se_fixed / n_fixed as f64).sqrt();
    let rms_float = (se_float / n_float as f64).sqrt();
    assert!(
        rms_fixed > 0.3 * m.fixed_sigma_m && rms_fixed < 2.0 * m.fixed_sigma_m,
        "{rms_fixed}"
    );
    assert!(
        rms_float > 0.2 * m.float_sigma_m && rms_float < 2.5 * m.float_sigma_m,
        "{rms_float}"
    );
    // Health: frames per kind (NMEA GGA sprinkled in), satellites above 40 dB-Hz.
    let mut h = Health::zeroed();
    src.report(&mut h);
    assert_eq!(h.counter("epochs"), Some(250));
    assert_eq!(h.counter("nmea_frames"), Some(250));
    assert_eq!(h.counter("ubx_frames"), Some(250 * 5));
    assert_eq!(h.counter("junk_bytes"), Some(0));
    assert!(h.counter("sats_ge40dbhz").is_some());
    assert!(h.message().contains("RTK fixed"), "{}", h.message());
}

#[test]
fn fixes_are_a_pure_function_of_seed_and_poll_times() {
    let ctx = SimContext::new(scenario(), Some(11), T0);
    let polls = || (0..400u64).map(|i| T0 + i * 123_456_789);
    let a = run(
        &mut sim_source(&ctx, &GnssSettings::default()).unwrap(),
        polls(),
    );
    let b = run(
        &mut sim_source(&ctx, &GnssSettings::default()).unwrap(),
        polls(),
    );
    assert!(a.len() > 200);
    assert_eq!(
        a.iter().map(|f| f.as_bytes().to_vec()).collect::<Vec<_>>(),
        b.iter().map(|f| f.as_bytes().to_vec()).collect::<Vec<_>>()
    );
    // Other poll times give the same fixes (only the catch-up grouping differs).
    let c = run_due(
        &mut sim_source(&ctx, &GnssSettings::default()).unwrap(),
        T0 + 399 * 123_456_789,
    );
    assert_eq!(a.len(), c.len());
    assert!(a.iter().zip(&c).all(|(x, y)| x.as_bytes() == y.as_bytes()));
    let other = SimContext::new(scenario(), Some(12), T0);
    let d = run(
        &mut sim_source(&other, &GnssSettings::default()).unwrap(),
        polls(),
    );
    assert_ne!(a[100].enu_m, d[100].enu_m, "another seed, other noise");
}

#[test]
fn without_eoe_epochs_close_on_the_timeout_deadline() {
    let mut s = scenario();
    s.gnss.eoe = false;
    let ctx = SimContext::new(s, Some(3), T0);
    let mut src = sim_source(
        &ctx,
        &GnssSettings {
            epoch_timeout_ms: 50.0,
            ..Default::default()
        },
    )
    .unwrap();
    let fixes = run_due(&mut src, ctx.monotonic_ns(5.0));
    assert!(fixes.len() >= 24, "{}", fixes.len());
    assert!(fixes.iter().all(|f| !f.has(GnssFix::FLAG_CLOSED_BY_EOE)));
    // Published 50 ms after the bytes arrived, not one epoch later.
    let first = fixes[0].header.t_meas_ns;
    assert_eq!(first, T0);
}
