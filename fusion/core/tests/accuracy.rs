//! End-to-end behaviour on the demo scenario with the synthetic generator: centimetres while
//! RTK is fixed, bridging a 15 s outage, honest covariance, slip and dropouts handled.
//! (The benchmark `agriloc bench accuracy` measures the same with the real device models.)

mod common;

use agriloc_fusion::{Fusion, FusionConfig, flags};
use agriloc_scenario::{RtkState, Scenario};

#[test]
fn demo_scenario_holds_centimetres_through_outage_turns_and_slip() {
    let scn = Scenario::builtin("demo").unwrap();
    let tr = scn.trajectory();
    let inputs = common::generate(&scn, None);
    let cfg = FusionConfig {
        mag: agriloc_fusion::config::MagConfig {
            declination_deg: scn.mag.declination_deg,
            ..Default::default()
        },
        ..FusionConfig::default()
    };
    let mut f = Fusion::new(cfg).unwrap();
    let outs = common::run(&mut f, &inputs);
    let fixed_for =
        |t: f64| (0..=30).all(|k| scn.gnss.state_at(t - 0.1 * k as f64) == RtkState::Fixed);
    let (mut se, mut n, mut sh, mut nh, mut max_fixed) = (0.0, 0, 0.0, 0, 0.0f64);
    let (mut in_band, mut n_nees) = (0, 0);
    let mut outage_end = None;
    for o in outs.iter().filter(|o| o.is_valid()) {
        let t = common::secs(o.t_ns);
        let (e, h) = common::errors(&tr, o);
        if fixed_for(t) {
            se += e * e;
            n += 1;
            max_fixed = max_fixed.max(e);
        }
        sh += h * h;
        nh += 1;
        let s = tr.state_at(t);
        let (ex, ey) = (o.x_m - s.x_m, o.y_m - s.y_m);
        let (a, b, d) = (o.cov[0], o.cov[1], o.cov[6]);
        let nees = (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / (a * d - b * b);
        n_nees += 1;
        in_band += usize::from((0.0506..=7.378).contains(&nees));
        if outage_end.is_none() && t >= 55.0 {
            outage_end = Some(e);
            assert!(o.status.flags & flags::MODE_DEAD_RECKONING != 0, "{t}");
        }
    }
    let ate_fixed = (se / n as f64).sqrt();
    let heading_rmse = (sh / nh as f64).sqrt().to_degrees();
    let nees = in_band as f64 / n_nees as f64;
    let outage_end = outage_end.unwrap();
    println!(
        "ATE fixed {ate_fixed:.4} m (max {max_fixed:.4}), heading {heading_rmse:.3}°, NEES in band {nees:.3}, outage end {outage_end:.4} m"
    );
    assert!(ate_fixed < 0.02, "{ate_fixed}");
    assert!(heading_rmse < 1.0, "{heading_rmse}");
    assert!(outage_end < 0.10, "{outage_end}");
    assert!(nees > 0.8, "{nees}");
    let last = outs.last().unwrap();
    assert!(
        f.wheel_slip_rejections() > 10,
        "the 15 % slip window is rejected"
    );
    assert!(
        last.status.unusable[1] > 100,
        "the flow dropout is not fused"
    );
    assert_eq!(last.status.cov_resets, 0);
    assert_eq!(last.status.pos_resets, 0);
    assert_eq!(last.status.source_state, [flags::SOURCE_OK; 4]);
    assert_eq!(last.status.rtk_state, 2);
}
