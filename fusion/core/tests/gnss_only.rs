//! GNSS as the only sensor (a bench user with a receiver), and late inputs explained.

use agriloc_fusion::{
    Fusion, FusionConfig, GnssMeas, Measurement, MeasurementKind, Rejection, Sensor, Trigger, flags,
};

const MS: i64 = 1_000_000;

fn fix(k: u64, t_ns: i64, e: f64, n: f64, vel: [f64; 2], carr: u8, h_acc: f64) -> Measurement {
    Measurement {
        t_meas_ns: t_ns,
        generation: 0,
        seq: k,
        kind: MeasurementKind::Gnss(GnssMeas {
            enu_m: [e, n, 0.0],
            h_acc_m: h_acc,
            v_acc_m: 2.0 * h_acc,
            fix_type: 3,
            carr_soln: carr,
            gnss_fix_ok: true,
            num_sv: 18,
            p_dop: 1.3,
            vel_en_mps: Some(vel),
            s_acc_mps: 0.05,
        }),
    }
}

/// A receiver alone, RTK fixed, 5 Hz, 100 ms latency, stepped by the 4 ms timer: at rest for
/// 10 s (the pose is valid from the first fix on, its heading unknown and said to be), then driving
/// north-east at 1 m/s: the heading is taken from the course and the pose stays valid, with
/// its error inside its covariance throughout.
#[test]
fn gnss_alone_initialises_at_rest_and_takes_its_heading_from_the_course() {
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let course = 45f64.to_radians();
    let (ve, vn) = (course.cos(), course.sin());
    let start = 11_000 * MS;
    let antenna = |t: i64| -> [f64; 2] {
        let s = ((t - start).max(0) as f64) * 1e-9;
        [10.0 + ve * s, 20.0 + vn * s]
    };
    let mut first_valid = None;
    let mut k = 0u64;
    let mut next_fix = 1000 * MS;
    let mut t = 0i64;
    let mut worst_ratio = 0f64;
    while t <= 30_000 * MS {
        // Fixes arrive 100 ms after their time.
        while next_fix + 100 * MS <= t {
            let p = antenna(next_fix);
            let moving = next_fix >= start;
            let vel = if moving { [ve, vn] } else { [0.0, 0.0] };
            f.push(&fix(k, next_fix, p[0], p[1], vel, 2, 0.003))
                .unwrap();
            k += 1;
            next_fix += 200 * MS;
        }
        let out = f.step(t, Trigger::Timer);
        if out.is_valid() {
            first_valid.get_or_insert(t);
            // The reference point with the default lever arm (0.30 m forward of it): with an
            // unknown heading it is anywhere on that circle around the antenna.
            let t_out = out.t_ns;
            let a = antenna(t_out);
            let truth = if t_out - 200 * MS >= start {
                [a[0] - 0.30 * ve, a[1] - 0.30 * vn]
            } else {
                a
            };
            let err = ((out.x_m - truth[0]).powi(2) + (out.y_m - truth[1]).powi(2)).sqrt();
            if t_out < start {
                // At rest, heading unknown: the truth is 0.30 m from the antenna, direction
                // unknown: the error is at most that, and the stated σ covers it.
                assert!(err <= 0.30 + 0.02, "t {t}: error {err}");
                assert_eq!(out.status.flags & flags::MODE_YAW_ALIGNED, 0);
                assert!(out.sigma_xy_m() >= 0.2, "σ {}", out.sigma_xy_m());
            } else if t_out > start + 3000 * MS {
                assert_ne!(out.status.flags & flags::MODE_YAW_ALIGNED, 0, "t {t}");
                let dh = (out.heading_rad - course + std::f64::consts::PI)
                    .rem_euclid(2.0 * std::f64::consts::PI)
                    - std::f64::consts::PI;
                assert!(dh.abs() < 3f64.to_radians(), "t {t}: heading off by {dh}");
                worst_ratio = worst_ratio.max(err / (3.0 * out.sigma_xy_m()));
            }
            assert_ne!(out.status.flags & flags::CONTRIB_GNSS_POS, 0);
        } else if t > 2500 * MS {
            panic!("t {t}: pose not valid ({:#x})", out.status.flags);
        }
        t += 4 * MS;
    }
    let first = first_valid.expect("never valid");
    assert!(first <= 1200 * MS, "first valid pose at {} ms", first / MS);
    assert!(worst_ratio <= 1.0, "error / 3σ reached {worst_ratio}");
    let s = f.step(t, Trigger::Timer).status;
    assert_eq!(s.late, [0; 4]);
    assert!(s.fused[Sensor::Gnss.index()] > 100);
}

/// Inputs that reach fusion after the horizon passed their time are refused, counted, and
/// explained with how late they were (min–max), the horizon and the remedy.
#[test]
fn late_inputs_are_counted_with_how_late_and_explained() {
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    assert_eq!(f.lateness(Sensor::Gnss), None);
    // The horizon is at 1000 − 200 ms.
    f.step(1000 * MS, Trigger::Timer);
    for (k, t_ms) in [(0, 400), (1, 775), (2, 790)] {
        assert_eq!(
            f.push(&fix(k, t_ms * MS, 0.0, 0.0, [0.0, 0.0], 2, 0.003)),
            Err(Rejection::Late)
        );
    }
    let l = f.lateness(Sensor::Gnss).unwrap();
    assert_eq!((l.count, l.min_ns, l.max_ns), (3, 10 * MS, 400 * MS));
    assert_eq!(
        l.explain(Sensor::Gnss, 3),
        "gnss: 3 of 3 late by 10–400 ms past the 200 ms horizon: enable NAV-EOE or raise fusion.horizon_ms"
    );
    assert_eq!(f.lateness(Sensor::Flow), None);
    // The horizon chosen for the receiver's worst delay takes the same fixes.
    let h = FusionConfig::horizon_ms_for_delay(300.0);
    let mut f = Fusion::new(FusionConfig {
        horizon_ms: h,
        ..FusionConfig::default()
    })
    .unwrap();
    f.step(1000 * MS, Trigger::Timer);
    assert_eq!(
        f.push(&fix(0, 700 * MS, 0.0, 0.0, [0.0, 0.0], 2, 0.003)),
        Ok(())
    );
}
