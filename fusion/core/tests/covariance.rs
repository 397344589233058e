//! The covariance stays symmetric and positive semi-definite through every predict and update,
//! whatever the mix of sources, dropouts and noise.

mod common;

use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Trigger};
use agriloc_scenario::{Rng, Scenario};
use proptest::prelude::*;

/// `a`: an n×n matrix (n ≤ 9), either storage order; checked embedded in a zero 9×9 (the
/// padding adds zero eigenvalues only).
fn check_psd(n: usize, a: &[f64]) -> Result<(), String> {
    let mut p = nalgebra::SMatrix::<f64, 9, 9>::zeros();
    for i in 0..n {
        for j in 0..n {
            p[(i, j)] = a[i * n + j];
        }
    }
    for i in 0..n {
        for j in 0..n {
            if p[(i, j)].to_bits() != p[(j, i)].to_bits() {
                return Err(format!("asymmetric at ({i}, {j})"));
            }
        }
    }
    let eig = p.symmetric_eigen().eigenvalues;
    let max = eig.iter().cloned().fold(0.0f64, f64::max);
    let min = eig.iter().cloned().fold(f64::INFINITY, f64::min);
    if min < -1e-12 * max.max(1e-12) {
        return Err(format!("eigenvalue {min} (max {max})"));
    }
    Ok(())
}

/// Every step in an optimised build; every 3rd in a debug build (an eigen-decomposition per
/// step is slow there).
const CHECK_EVERY: u32 = if cfg!(debug_assertions) { 3 } else { 1 };

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn covariance_stays_symmetric_psd(
        seed in any::<u64>(),
        drop_gnss in 0.0f64..0.9,
        drop_flow in 0.0f64..0.5,
        drop_mag in 0.0f64..0.9,
        drop_wheel in 0.0f64..0.9,
        kick in 0.0f64..0.5,
        timer_ticks in any::<bool>(),
    ) {
        let mut scn = Scenario::builtin("demo").unwrap();
        scn.seed = seed;
        let inputs = common::generate(&scn, Some(12.0));
        let mut rng = Rng::new(seed ^ 0x5eed);
        let mut f = Fusion::new(FusionConfig::default()).unwrap();
        let mut checked = 0;
        let mut steps = 0u32;
        for x in &inputs {
            let drop = match x.m.kind {
                MeasurementKind::Gnss(_) => drop_gnss,
                MeasurementKind::Flow(_) => drop_flow,
                MeasurementKind::Mag(_) => drop_mag,
                MeasurementKind::Wheel(_) => drop_wheel,
            };
            let mut m = x.m;
            // Occasional gross outliers on top of the scenario's noise.
            if rng.chance(0.02) {
                match &mut m.kind {
                    MeasurementKind::Gnss(g) => g.enu_m[0] += kick * 20.0,
                    MeasurementKind::Flow(fl) => fl.velocity_body_mps[1] += kick,
                    MeasurementKind::Mag(mg) => mg.field_body[1] += kick,
                    MeasurementKind::Wheel(w) => w.speed_mps += kick,
                }
            }
            let is_flow = matches!(m.kind, MeasurementKind::Flow(_));
            // Dropouts start once the filter is initialised, so every case checks a run.
            if f.delayed_state().is_none() || !rng.chance(drop) {
                let _ = f.push(&m);
            }
            if is_flow {
                let trigger = if timer_ticks && rng.chance(0.3) { Trigger::Timer } else { Trigger::Flow };
                let out = f.step(m.t_meas_ns, trigger);
                prop_assert!(out.cov.iter().all(|v| v.is_finite()));
                steps += 1;
                if !steps.is_multiple_of(CHECK_EVERY) {
                    continue;
                }
                if let Some((_, p, _)) = f.delayed_state() {
                    check_psd(9, p.as_slice()).map_err(|e| TestCaseError::fail(format!("delayed P: {e}")))?;
                    // The published pose covariance (predicted forward, plus the output
                    // predictor's pending correction) too.
                    check_psd(5, &out.cov)
                        .map_err(|e| TestCaseError::fail(format!("published cov: {e}")))?;
                    checked += 1;
                }
            }
        }
        // 12 s of demo at 250 Hz, initialised within a few seconds: thousands of checks.
        let min_checked = 1500 / CHECK_EVERY;
        prop_assert!(checked >= min_checked, "{} covariances checked", checked);
    }
}
