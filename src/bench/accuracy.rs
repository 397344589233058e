//! `agriloc bench accuracy`: the fusion core (and, on straight runs, the study's linear
//! filters) on simulated scenarios, against the simulator's ground truth.

use std::io::Write;
use std::path::Path;

use agriloc_fusion::baseline::{LineKf, ThesisFilter};
use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Sensor};
use agriloc_scenario::{RowLine, Scenario};
use serde_json::{Map, Value, json};

use super::metrics::{Evaluator, Sample};
use super::record::{Recording, record, replay_steps};

/// The default scenarios: the study's straight line, the field, the stress test.
pub const DEFAULT_SCENARIOS: [&str; 3] = ["thesis-straight", "field", "stress"];

/// The scenarios of a `--suite`: `default`, `integrity` (data the filter was not tuned on,
/// issue 11), `all`.
pub fn suite(name: &str) -> Result<Vec<&'static str>, String> {
    match name {
        "default" => Ok(DEFAULT_SCENARIOS.to_vec()),
        "integrity" => Ok(agriloc_scenario::INTEGRITY.to_vec()),
        "all" => Ok(DEFAULT_SCENARIOS
            .iter()
            .chain(agriloc_scenario::INTEGRITY.iter())
            .copied()
            .collect()),
        _ => Err(format!(
            "--suite {name:?}: the suites are default, integrity and all"
        )),
    }
}

/// The filter configuration for a scenario: `base` with the robot's mounting and the site's
/// declination taken from the scenario (they are facts about the robot and the field, which a
/// real deployment configures the same way).
pub fn config_for(base: &FusionConfig, scn: &Scenario) -> FusionConfig {
    let mut c = base.clone();
    c.gnss.lever_arm_m = scn.gnss.lever_arm_m;
    c.flow.position_m = scn.flow.position_m;
    c.wheel.lateral_m = scn.odom.wheel_lateral_m;
    c.mag.declination_deg = scn.mag.declination_deg;
    c
}

fn per_sensor(v: [u32; 4]) -> Value {
    let mut m = Map::new();
    for s in Sensor::ALL {
        let name = match s {
            Sensor::Gnss => "gnss",
            Sensor::Flow => "flow",
            Sensor::Mag => "mag",
            Sensor::Wheel => "wheel",
        };
        m.insert(name.into(), json!(v[s.index()]));
    }
    Value::Object(m)
}

/// Runs the fusion core over a recording; with `trace`, every step goes to that CSV file.
fn run_fusion(rec: &Recording, cfg: &FusionConfig, trace: Option<&Path>) -> Result<Value, String> {
    let mut fusion = Fusion::new(cfg.clone()).map_err(|e| e.to_string())?;
    let mut csv = match trace {
        Some(p) => {
            // A new segment (<scenario>.1.csv, …) beside an earlier trace, never over it.
            let seg = shm_types::segment::create_segment(p).map_err(|e| e.to_string())?;
            let mut w = std::io::BufWriter::new(seg.file);
            writeln!(
                w,
                "t_s,x_m,y_m,heading_rad,speed_mps,yaw_rate_rps,true_x_m,true_y_m,true_heading_rad,err_m,heading_err_deg,sigma_xy_m,flags,rtk_state,true_yaw_rate_rps,delayed_yaw_rate_rps,gyro_bias_rps,flow_scale,wheel_scale,mag_bias_rad,nees_xy,sigma_heading_rad,sigma_speed_mps,sigma_gyro_bias_rps,sigma_flow_scale,sigma_wheel_scale,hpl_m"
            )
            .map_err(|e| e.to_string())?;
            Some(w)
        }
        None => None,
    };
    let mut eval = Evaluator::new(&rec.ctx);
    let mut last = None;
    let mut timer_steps = 0u64;
    replay_steps(&mut fusion, &rec.inputs, |fusion, t_k, trigger| {
        let o = &fusion.step(t_k, trigger);
        timer_steps += u64::from(trigger == agriloc_fusion::Trigger::Timer);
        let (a, b, d) = (o.cov[0], o.cov[1], o.cov[6]);
        let t = rec.ctx.scenario_time_s(o.t_ns.max(0) as u64);
        let truth = rec.ctx.trajectory.state_at(t);
        let (ex, ey) = (o.x_m - truth.x_m, o.y_m - truth.y_m);
        let det = a * d - b * b;
        let nees = (det > 0.0).then(|| ((d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / det, 2));
        eval.observe(&Sample {
            t_ns: o.t_ns,
            x_m: o.x_m,
            y_m: o.y_m,
            heading_rad: Some(o.heading_rad),
            nees,
            valid: o.is_valid(),
            hpl_m: Some(o.hpl_m),
            integrity_ok: o.integrity_ok(),
            yaw_aligned: o.status.flags & agriloc_fusion::flags::MODE_YAW_ALIGNED != 0,
        });
        if let Some(w) = &mut csv {
            let (x, sd) =
                fusion
                    .delayed_state()
                    .map_or(([f64::NAN; 9], [f64::NAN; 9]), |(x, p, _)| {
                        let mut a = [0.0; 9];
                        a.copy_from_slice(x.as_slice());
                        let sd = core::array::from_fn(|i| p[(i, i)].sqrt());
                        (a, sd)
                    });
            let _ = writeln!(
                w,
                "{t:.4},{:.5},{:.5},{:.6},{:.4},{:.5},{:.5},{:.5},{:.6},{:.5},{:.4},{:.5},{:#x},{},{:.5},{:.5},{:.6},{:.5},{:.5},{:.5},{:.3},{:.6},{:.5},{:.6},{:.6},{:.6},{:.5}",
                o.x_m,
                o.y_m,
                o.heading_rad,
                o.speed_mps,
                o.yaw_rate_rps,
                truth.x_m,
                truth.y_m,
                truth.heading_rad,
                ex.hypot(ey),
                agriloc_scenario::wrap_pi(o.heading_rad - truth.heading_rad).to_degrees(),
                o.sigma_xy_m(),
                o.status.flags,
                o.status.rtk_state,
                truth.yaw_rate_rps,
                x[4],
                x[5],
                x[6],
                x[7],
                x[8],
                nees.map_or(f64::NAN, |(n, _)| n),
                sd[2],
                sd[3],
                sd[5],
                sd[6],
                sd[7],
                o.hpl_m
            );
        }
        last = Some(*o);
    });
    let mut v = eval.finish();
    let st = last.map(|o| o.status).unwrap_or_default();
    let obj = v.as_object_mut().ok_or("metrics are not an object")?;
    obj.insert("rejected".into(), per_sensor(st.rejected));
    obj.insert("unusable".into(), per_sensor(st.unusable));
    obj.insert("invalid".into(), per_sensor(st.invalid));
    obj.insert("late".into(), per_sensor(st.late));
    obj.insert("fused".into(), per_sensor(st.fused));
    obj.insert(
        "wheel_slip_rejections".into(),
        json!(fusion.wheel_slip_rejections()),
    );
    obj.insert("cov_resets".into(), json!(st.cov_resets));
    obj.insert("pos_resets".into(), json!(st.pos_resets));
    obj.insert("timer_steps".into(), json!(timer_steps));
    let records = fusion.aid_records();
    let mut reasons = Map::new();
    for (name, r) in [
        ("gnss_pos", records.gnss_pos),
        ("gnss_vel", records.gnss_vel),
        ("flow", records.flow),
        ("gyro", records.gyro),
        ("mag", records.mag),
        ("wheel", records.wheel),
    ] {
        let mut m = Map::new();
        for u in agriloc_fusion::aid::Unusable::ALL {
            let n = r.unusable_by_reason[u.index()];
            if n > 0 {
                m.insert(u.name().into(), json!(n));
            }
        }
        m.insert("fused".into(), json!(r.fused));
        m.insert("rejected".into(), json!(r.rejected));
        reasons.insert(name.into(), Value::Object(m));
    }
    obj.insert("aid_sources".into(), Value::Object(reasons));
    if let Some((x, p, _)) = fusion.delayed_state() {
        // The gyro z bias against the simulator's (FLU, counter-clockwise positive, as the
        // state): how far off the end estimate is in its own σ says whether it is honest.
        let bias_true = rec.ctx.scenario.flow.gyro_bias_rps[2];
        let bias_sd = p[(5, 5)].max(0.0).sqrt();
        obj.insert(
            "gyro_bias_err_sigma".into(),
            json!((bias_sd > 0.0).then(|| (x[5] - bias_true) / bias_sd)),
        );
        obj.insert(
            "final_estimates".into(),
            json!({
                "gyro_bias_true_rps": bias_true,
                "gyro_bias_sigma_rps": bias_sd,
                "gyro_bias_rps": x[5],
                "flow_scale": x[6],
                "wheel_scale": x[7],
                "mag_bias_rad": x[8],
            }),
        );
    }
    Ok(v)
}

/// Runs one of the study's linear filters along the (single) row: GNSS antenna positions
/// projected on the row, flow forward speed, in arrival order (the study compensated no
/// latency), evaluated at every flow sample like the EKF.
fn run_baseline(rec: &Recording, kind: ThesisFilter, row: &RowLine) -> Value {
    let scn = &rec.ctx.scenario;
    let (dir_x, dir_y) = (row.heading_rad.cos(), row.heading_rad.sin());
    let [lx, ly] = scn.gnss.lever_arm_m;
    let r_pos = kind.noise().1[0];
    let mut kf: Option<LineKf> = None;
    let mut eval = Evaluator::new(&rec.ctx);
    for x in &rec.inputs {
        match &x.m.kind {
            MeasurementKind::Gnss(g) if g.gnss_fix_ok && g.fix_type >= 3 => {
                // Reference point under the antenna, with the row's heading.
                let e = g.enu_m[0] - (lx * dir_x - ly * dir_y) - row.start[0];
                let n = g.enu_m[1] - (lx * dir_y + ly * dir_x) - row.start[1];
                let along = e * dir_x + n * dir_y;
                match &mut kf {
                    None => {
                        // Start from the first fix, speed unknown (1 m/s σ).
                        kf = Some(LineKf::with_variances(
                            kind,
                            along,
                            [r_pos, 1.0],
                            x.m.t_meas_ns,
                        ));
                    }
                    Some(k) => {
                        k.predict_to(x.m.t_meas_ns);
                        k.update_position(along);
                    }
                }
            }
            MeasurementKind::Flow(f) => {
                let Some(k) = &mut kf else { continue };
                k.predict_to(x.m.t_meas_ns);
                if !f.stale && f.quality > 0 && !f.sonar_invalid {
                    k.update_velocity(f.velocity_body_mps[0]);
                }
                let s = k.x[0];
                let t = rec.ctx.scenario_time_s(k.t_ns.max(0) as u64);
                let truth = rec.ctx.trajectory.state_at(t);
                let along_truth =
                    (truth.x_m - row.start[0]) * dir_x + (truth.y_m - row.start[1]) * dir_y;
                let e = s - along_truth;
                eval.observe(&Sample {
                    t_ns: k.t_ns,
                    x_m: row.start[0] + s * dir_x,
                    y_m: row.start[1] + s * dir_y,
                    heading_rad: None,
                    nees: (k.p[(0, 0)] > 0.0).then(|| (e * e / k.p[(0, 0)], 1)),
                    valid: true,
                    hpl_m: None,
                    integrity_ok: false,
                    yaw_aligned: true,
                });
            }
            _ => {}
        }
    }
    eval.finish()
}

/// All result rows of one scenario, and the sensors' error statistics. With `trace_dir`, the
/// EKF's every step is written to `<trace_dir>/<scenario>.csv`.
pub fn evaluate(
    scn: &Scenario,
    seed: Option<u64>,
    base: &FusionConfig,
    trace_dir: Option<&Path>,
) -> Result<(Vec<Value>, Value), String> {
    let rec = record(scn, seed)?;
    let mut rows = Vec::new();
    let tag = |mut v: Value, filter: &str| {
        if let Some(o) = v.as_object_mut() {
            let mut m = Map::new();
            m.insert("scenario".into(), json!(scn.name));
            m.insert("filter".into(), json!(filter));
            m.insert("seed".into(), json!(rec.ctx.seed));
            m.append(o);
            v = Value::Object(m);
        }
        v
    };
    if let Some(d) = trace_dir {
        std::fs::create_dir_all(d).map_err(|e| format!("--trace {}: {e}", d.display()))?;
    }
    let trace = trace_dir.map(|d| d.join(format!("{}.csv", scn.name)));
    let mut ekf = run_fusion(&rec, &config_for(base, scn), trace.as_deref())?;
    if let Some(o) = ekf.as_object_mut() {
        o.insert(
            "sensor_samples".into(),
            json!({
                "gnss": rec.samples[0],
                "flow": rec.samples[1],
                "mag": rec.samples[2],
                "wheel": rec.samples[3],
                "gnss_without_position": rec.gnss_without_position,
                "poll_errors": rec.poll_errors,
            }),
        );
    }
    rows.push(tag(ekf, "agriloc-ekf"));
    if scn.trajectory.rows == 1
        && let Some(row) = rec.ctx.trajectory.rows().first().copied()
    {
        let samples = rows[0].get("sensor_samples").cloned();
        for kind in ThesisFilter::ALL {
            let mut b = run_baseline(&rec, kind, &row);
            // The baselines see the same recording.
            if let (Some(o), Some(s)) = (b.as_object_mut(), samples.clone()) {
                o.insert("sensor_samples".into(), s);
            }
            rows.push(tag(b, kind.name()));
        }
    }
    // Every row carries the same keys (`null` where a metric does not apply to a filter), so a
    // consumer of `--json` can read any row the same way.
    let keys: Vec<String> = rows
        .iter()
        .filter_map(Value::as_object)
        .flat_map(|o| o.keys().cloned())
        .collect();
    for r in &mut rows {
        if let Some(o) = r.as_object_mut() {
            for k in &keys {
                o.entry(k.clone()).or_insert(Value::Null);
            }
        }
    }
    Ok((rows, super::sensors::statistics(&rec)))
}

fn num(v: &Value, k: &str) -> Option<f64> {
    v.get(k).and_then(Value::as_f64)
}

fn cell(v: Option<f64>, scale: f64, prec: usize) -> String {
    v.map_or_else(|| "–".into(), |x| format!("{:.*}", prec, x * scale))
}

/// The human-readable table.
pub fn print_table(rows: &[Value]) {
    println!(
        "{:<16} {:<13} {:>7} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>7} {:>7} {:>6} {:>7} {:>7} {:>5} {:>5} {:>6} {:>6}  rejected g/f/m/w",
        "scenario",
        "filter",
        "dist m",
        "ATE cm",
        "fixed cm",
        "max cm",
        "outage",
        "out max",
        "jump",
        "step",
        "hdg °",
        "NEES",
        "dist %",
        "XTE cm",
        "MI",
        "out",
        "PL95",
        "PLmax"
    );
    for r in rows {
        let rej = r.get("rejected").filter(|j| !j.is_null()).map_or_else(
            || "–".into(),
            |j| {
                ["gnss", "flow", "mag", "wheel"]
                    .iter()
                    .map(|k| j.get(*k).and_then(Value::as_u64).unwrap_or(0).to_string())
                    .collect::<Vec<_>>()
                    .join("/")
            },
        );
        println!(
            "{:<16} {:<13} {:>7} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>7} {:>7} {:>6} {:>7} {:>7} {:>5} {:>5} {:>6} {:>6}  {}",
            r.get("scenario").and_then(Value::as_str).unwrap_or(""),
            r.get("filter").and_then(Value::as_str).unwrap_or(""),
            cell(num(r, "distance_m"), 1.0, 1),
            cell(num(r, "ate_rmse_m"), 100.0, 2),
            cell(num(r, "ate_rmse_fixed_m"), 100.0, 2),
            cell(num(r, "max_err_m"), 100.0, 2),
            cell(num(r, "outage_end_err_m"), 100.0, 2),
            cell(num(r, "outage_max_err_m"), 100.0, 2),
            cell(num(r, "jump_on_reacquire_m"), 100.0, 2),
            cell(num(r, "max_step_jump_m"), 100.0, 2),
            cell(num(r, "heading_rmse_deg"), 1.0, 3),
            cell(num(r, "nees_in_band"), 100.0, 1),
            cell(num(r, "distance_err_pct"), 1.0, 3),
            cell(num(r, "xte_rms_m"), 100.0, 2),
            cell(num(r, "misleading_poses"), 1.0, 0),
            cell(num(r, "outside_ellipse_999_poses"), 1.0, 0),
            cell(num(r, "pl_fixed_p95_m"), 100.0, 2),
            cell(num(r, "pl_fixed_max_m"), 100.0, 2),
            rej,
        );
    }
    println!(
        "(ATE = RMSE of all valid steps; fixed = while truly RTK fixed ≥ 3 s; max = largest error \
         of a vouched pose with its heading observed (INTEGRITY_OK, or valid for filters \
         without a PL); outage / out max = \
         error at the end of / largest within the first stretch without RTK fixed that has a \
         no-fix part (adjacent float, no-fix and false-fix windows are one stretch); jump = max \
         |e(t) − e(t_end)| of the error vector over the 7 s after a stretch ends (the correction \
         on reacquisition), worst stretch; step = largest change of the error between \
         consecutive poses within those 7 s; MI = misleading poses (vouched for — INTEGRITY_OK, \
         or valid for filters without a PL — while the error exceeds the PL or lies outside the \
         99.9 % ellipse); out = of those vouched for, outside their 99.9 % ellipse; PL95 / PLmax \
         = protection level while RTK fixed ≥ 3 s, p95 / max; NEES = % of steps inside the 95 % \
         χ² band (NEES hi % = above it: overconfident; the rest are below: conservative); dist % = straight runs only; all in cm unless marked)"
    );
}

/// Metrics summarised over seeds, and whether larger is worse.
const SUMMARISED: [(&str, bool); 22] = [
    ("heading_rmse_turn_deg", true),
    ("ate_rmse_m", true),
    ("ate_rmse_fixed_m", true),
    ("max_err_m", true),
    ("outage_end_err_m", true),
    ("outage_max_err_m", true),
    ("outage30_end_err_m", true),
    ("jump_on_reacquire_m", true),
    ("outage30_jump_m", true),
    ("max_step_jump_m", true),
    ("heading_rmse_deg", true),
    ("nees_in_band", false),
    ("nees_above_band", true),
    ("xte_rms_m", true),
    ("distance_err_pct", true),
    ("dr_distance_err_pct", true),
    ("misleading_poses", true),
    ("outside_ellipse_999_poses", true),
    ("beyond_pl_poses", true),
    ("pl_fixed_mean_m", true),
    ("pl_fixed_p95_m", true),
    ("pl_fixed_max_m", true),
];

/// A metric of the scenario's 30 s no-fix window (`end_err_m`, `jump_m`), if it has one; a
/// summary row carries it under `summary_key`.
fn thirty_second_outage(r: &Value, window_key: &str, summary_key: &str) -> Option<f64> {
    if let Some(v) = num(r, summary_key) {
        return Some(v);
    }
    r.get("outages")?
        .as_array()?
        .iter()
        .find(|w| {
            w.get("state").and_then(Value::as_str) == Some("none")
                && (num(w, "to_s").unwrap_or(0.0) - num(w, "from_s").unwrap_or(0.0) - 30.0).abs()
                    < 1e-6
        })
        .and_then(|w| num(w, window_key))
}

/// The metric `key` of a row; the `outage30_*` keys are read from the 30 s no-fix window.
fn metric(r: &Value, key: &str) -> Option<f64> {
    match key {
        "outage30_end_err_m" => thirty_second_outage(r, "end_err_m", key),
        "outage30_jump_m" => thirty_second_outage(r, "jump_m", key),
        _ => num(r, key),
    }
}

/// One row per (scenario, filter): the mean over seeds, and the worst in `<key>_worst`.
pub fn summarise(rows: &[Value]) -> Vec<Value> {
    let mut groups: Vec<((String, String), Vec<&Value>)> = Vec::new();
    for r in rows {
        let key = (
            r.get("scenario")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_owned(),
            r.get("filter")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_owned(),
        );
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(r),
            None => groups.push((key, vec![r])),
        }
    }
    groups
        .into_iter()
        .map(|((scenario, filter), rs)| {
            let mut m = Map::new();
            m.insert("scenario".into(), json!(scenario));
            m.insert("filter".into(), json!(filter));
            m.insert(
                "summary".into(),
                json!("mean over seeds; worst in <key>_worst"),
            );
            m.insert("seeds".into(), json!(rs.len()));
            m.insert(
                "distance_m".into(),
                rs[0].get("distance_m").cloned().unwrap_or(Value::Null),
            );
            for (k, larger_is_worse) in SUMMARISED {
                let v: Vec<f64> = rs.iter().filter_map(|r| metric(r, k)).collect();
                let Some(&first) = v.first() else {
                    m.insert(k.into(), Value::Null);
                    continue;
                };
                let mean = v.iter().sum::<f64>() / v.len() as f64;
                let worst = v.iter().fold(
                    first,
                    |a, &b| {
                        if larger_is_worse { a.max(b) } else { a.min(b) }
                    },
                );
                m.insert(k.into(), json!(mean));
                m.insert(format!("{k}_worst"), json!(worst));
            }
            Value::Object(m)
        })
        .collect()
}

/// The summary table: mean (worst) per metric.
pub fn print_summary(rows: &[Value]) {
    println!(
        "{:<16} {:<13} {:>15} {:>15} {:>15} {:>15} {:>15} {:>15} {:>13} {:>15} {:>13} {:>15} {:>15} {:>13} {:>15} {:>15}",
        "scenario",
        "filter",
        "ATE cm",
        "fixed cm",
        "outage cm",
        "out max cm",
        "jump cm",
        "step cm",
        "hdg °",
        "NEES %",
        "NEES hi %",
        "dist %",
        "DR dist %",
        "MI",
        "PL p95 cm",
        "PL max cm"
    );
    let pair = |r: &Value, k: &str, scale: f64, prec: usize| match (
        num(r, k),
        num(r, &format!("{k}_worst")),
    ) {
        (Some(m), Some(w)) => format!("{:.*} ({:.*})", prec, m * scale, prec, w * scale),
        _ => "–".into(),
    };
    for r in rows {
        println!(
            "{:<16} {:<13} {:>15} {:>15} {:>15} {:>15} {:>15} {:>15} {:>13} {:>15} {:>13} {:>15} {:>15} {:>13} {:>15} {:>15}",
            r.get("scenario").and_then(Value::as_str).unwrap_or(""),
            r.get("filter").and_then(Value::as_str).unwrap_or(""),
            pair(r, "ate_rmse_m", 100.0, 2),
            pair(r, "ate_rmse_fixed_m", 100.0, 2),
            pair(r, "outage_end_err_m", 100.0, 2),
            pair(r, "outage_max_err_m", 100.0, 2),
            pair(r, "jump_on_reacquire_m", 100.0, 2),
            pair(r, "max_step_jump_m", 100.0, 2),
            pair(r, "heading_rmse_deg", 1.0, 2),
            pair(r, "nees_in_band", 100.0, 1),
            pair(r, "nees_above_band", 100.0, 1),
            pair(r, "distance_err_pct", 1.0, 3),
            pair(r, "dr_distance_err_pct", 1.0, 3),
            pair(r, "misleading_poses", 1.0, 0),
            pair(r, "pl_fixed_p95_m", 100.0, 2),
            pair(r, "pl_fixed_max_m", 100.0, 2),
        );
    }
}

/// The targets, achieved vs target, for the EKF rows (with several seeds: the mean,
/// and the worst seed).
pub fn print_targets(rows: &[Value]) {
    println!("\ntargets (agriloc-ekf)");
    let name = |r: &Value| {
        r.get("scenario")
            .and_then(Value::as_str)
            .unwrap_or("")
            .to_owned()
    };
    let line = |what: &str, r: &Value, key: &str, target: f64, le: bool, unit: &str, scale: f64| {
        let Some(v) = metric(r, key) else { return };
        let worst = num(r, &format!("{key}_worst"));
        let ok = |x: f64| if le { x <= target } else { x >= target };
        let verdict = match worst {
            Some(w) if ok(v) && !ok(w) => "met on average, MISSED by the worst seed",
            Some(_) | None if ok(v) => "met",
            _ => "MISSED",
        };
        let worst_txt = worst.map_or(String::new(), |w| format!(" (worst {:.3})", w * scale));
        println!(
            "  {:<38} {:<16} {:>8.3} {unit:<3}{worst_txt} target {} {:.3}: {verdict}",
            what,
            name(r),
            v * scale,
            if le { "≤" } else { "≥" },
            target * scale,
        );
    };
    for r in rows
        .iter()
        .filter(|r| r.get("filter").and_then(Value::as_str) == Some("agriloc-ekf"))
    {
        line(
            "ATE RMSE while RTK fixed",
            r,
            "ate_rmse_fixed_m",
            0.02,
            true,
            "cm",
            100.0,
        );
        line(
            "error at the end of a 30 s outage",
            r,
            "outage30_end_err_m",
            0.10,
            true,
            "cm",
            100.0,
        );
        line(
            "jump on reacquisition, 30 s outage",
            r,
            "outage30_jump_m",
            0.03,
            true,
            "cm",
            100.0,
        );
        line(
            "jump on reacquisition, any window",
            r,
            "jump_on_reacquire_m",
            0.03,
            true,
            "cm",
            100.0,
        );
        line("heading RMSE", r, "heading_rmse_deg", 1.0, true, "°", 1.0);
        line(
            "misleading poses (error > PL, vouched)",
            r,
            "misleading_poses",
            0.0,
            true,
            "",
            1.0,
        );
        line(
            "protection level while RTK fixed, p95",
            r,
            "pl_fixed_p95_m",
            0.10,
            true,
            "cm",
            100.0,
        );
        line(
            "protection level while RTK fixed, max",
            r,
            "pl_fixed_max_m",
            0.10,
            true,
            "cm",
            100.0,
        );
        line(
            "largest pose step after a window",
            r,
            "max_step_jump_m",
            0.01,
            true,
            "cm",
            100.0,
        );
        line(
            "distance error, fused (straight run)",
            r,
            "distance_err_pct",
            0.1,
            true,
            "%",
            1.0,
        );
        line(
            "distance error, dead-reckoned",
            r,
            "dr_distance_err_pct",
            0.1,
            true,
            "%",
            1.0,
        );
        line(
            "NEES inside its 95 % band",
            r,
            "nees_in_band",
            0.90,
            false,
            "%",
            100.0,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The filter's row of one scenario and seed.
    fn ekf_row(name: &str, seed: u64) -> Value {
        let scn = Scenario::load(name).unwrap();
        let (rows, _) = evaluate(&scn, Some(seed), &FusionConfig::default(), None).unwrap();
        rows.into_iter()
            .find(|r| r["filter"] == "agriloc-ekf")
            .unwrap()
    }

    /// The integrity-suite runs that once vouched for wrong poses (issue 11), each for its own
    /// reason: a frozen flow that flipped the speed sign through the wheel (frozen-flow seed 14,
    /// 30 m off), a steady 30 cm false fix trusted after an outage (false-fix seed 4), a float
    /// bias pulling the pose out of its ellipse (bumpy-outage seed 6), an output step that
    /// held a zero speed at the start of motion (mud seed 11).
    #[test]
    fn the_integrity_runs_that_once_misled_vouch_for_no_wrong_pose() {
        for (name, seed) in [
            ("frozen-flow", 14),
            ("false-fix", 4),
            ("bumpy-outage", 6),
            ("mud", 11),
        ] {
            let r = ekf_row(name, seed);
            let mi = r["misleading_poses"].as_u64().unwrap();
            let ate = r["ate_rmse_m"].as_f64().unwrap();
            println!("{name} seed {seed}: misleading {mi}, ATE {ate:.3} m");
            assert_eq!(mi, 0, "{name} seed {seed}: {r}");
            assert!(ate < 0.10, "{name} seed {seed}: ATE {ate} m");
        }
    }
}
