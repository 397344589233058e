//! `agriloc bench accuracy --sensors`: what the simulated sensors actually deliver, measured
//! against ground truth through the same decoders (errors per sensor, mean and σ). The filter's
//! noise settings can be checked against these numbers.

use agriloc_fusion::MeasurementKind;
use agriloc_fusion::aid::mag::heading_enu;
use agriloc_scenario::wrap_pi;
use serde_json::{Value, json};

use super::record::Recording;

/// Running mean and standard deviation.
#[derive(Debug, Clone, Copy, Default)]
struct Stat {
    n: u64,
    sum: f64,
    sum2: f64,
}

impl Stat {
    fn add(&mut self, v: f64) {
        if v.is_finite() {
            self.n += 1;
            self.sum += v;
            self.sum2 += v * v;
        }
    }
    fn json(&self) -> Value {
        if self.n == 0 {
            return Value::Null;
        }
        let n = self.n as f64;
        let mean = self.sum / n;
        let var = (self.sum2 / n - mean * mean).max(0.0);
        json!({ "n": self.n, "mean": mean, "sigma": var.sqrt() })
    }
}

/// Per-sensor error statistics of a recording.
pub fn statistics(rec: &Recording) -> Value {
    let ctx = &rec.ctx;
    let scn = &ctx.scenario;
    let truth_at = |t_ns: i64| {
        ctx.trajectory
            .state_at(ctx.scenario_time_s(t_ns.max(0) as u64))
    };
    let decl = scn.mag.declination_deg.to_radians();
    let (mut g_fixed, mut g_float, mut g_3d) = (
        [Stat::default(); 2],
        [Stat::default(); 2],
        [Stat::default(); 2],
    );
    let mut g_hacc = [Stat::default(); 3];
    let mut g_vel = [Stat::default(); 2];
    let mut f_vel = [Stat::default(); 2];
    let mut f_vel_short = Stat::default();
    let mut f_quality = Stat::default();
    let mut f_window = Stat::default();
    let mut gyro = Stat::default();
    let mut mag = Stat::default();
    let mut mag_norm = Stat::default();
    let mut wheel_ratio = Stat::default();
    for x in &rec.inputs {
        let s = truth_at(x.m.t_meas_ns);
        match &x.m.kind {
            MeasurementKind::Gnss(g) if g.gnss_fix_ok && g.fix_type >= 3 => {
                let p = s.point_enu(scn.gnss.lever_arm_m);
                let e = [g.enu_m[0] - p[0], g.enu_m[1] - p[1]];
                let (bucket, hacc) = match g.carr_soln {
                    2 => (&mut g_fixed, &mut g_hacc[0]),
                    1 => (&mut g_float, &mut g_hacc[1]),
                    _ => (&mut g_3d, &mut g_hacc[2]),
                };
                bucket[0].add(e[0]);
                bucket[1].add(e[1]);
                hacc.add(g.h_acc_m);
                if let Some(v) = g.vel_en_mps {
                    let tv = s.point_velocity_enu(scn.gnss.lever_arm_m);
                    g_vel[0].add(v[0] - tv[0]);
                    g_vel[1].add(v[1] - tv[1]);
                }
            }
            MeasurementKind::Flow(f) if !f.stale && !f.sonar_invalid && !f.bad_interval => {
                let tv = s.point_velocity_body(scn.flow.position_m);
                f_vel[0].add(f.velocity_body_mps[0] - tv[0]);
                f_vel[1].add(f.velocity_body_mps[1] - tv[1]);
                if f.integration_s < 0.003 {
                    f_vel_short.add(f.velocity_body_mps[0] - tv[0]);
                }
                f_quality.add(f64::from(f.quality));
                f_window.add(f.integration_s);
                gyro.add(f.yaw_rate_rps - s.yaw_rate_rps);
            }
            MeasurementKind::Mag(m) if m.calibrated && !m.overflow => {
                mag.add(wrap_pi(heading_enu(m.field_body, decl) - s.heading_rad));
                let [a, b, c] = m.field_body;
                mag_norm.add((a * a + b * b + c * c).sqrt());
            }
            MeasurementKind::Wheel(w) if !w.upper_bound && w.interval_s > 0.0 => {
                // The speed averaged over the edge interval is the truth at its midpoint.
                let mid = x.m.t_meas_ns - (w.interval_s * 0.5e9) as i64;
                let t = truth_at(mid);
                let v = (t.speed_mps - t.yaw_rate_rps * scn.odom.wheel_lateral_m).abs();
                if v > 0.1 {
                    wheel_ratio.add(w.speed_mps / v);
                }
            }
            _ => {}
        }
    }
    json!({
        "scenario": scn.name,
        "gnss_pos_error_m": {
            "fixed": { "e": g_fixed[0].json(), "n": g_fixed[1].json(), "h_acc": g_hacc[0].json() },
            "float": { "e": g_float[0].json(), "n": g_float[1].json(), "h_acc": g_hacc[1].json() },
            "3d": { "e": g_3d[0].json(), "n": g_3d[1].json(), "h_acc": g_hacc[2].json() },
        },
        "gnss_vel_error_mps": { "e": g_vel[0].json(), "n": g_vel[1].json() },
        "flow_vel_error_mps": { "forward": f_vel[0].json(), "left": f_vel[1].json(), "forward_one_frame": f_vel_short.json() },
        "flow_quality": f_quality.json(),
        "flow_window_s": f_window.json(),
        "gyro_error_rps": gyro.json(),
        "mag_heading_error_rad": mag.json(),
        "mag_field_norm": mag_norm.json(),
        "wheel_speed_ratio": wheel_ratio.json(),
    })
}
