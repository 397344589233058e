//! Error metrics against the simulator's ground truth (fusion.md §7).

use agriloc_producer_runtime::SimContext;
use agriloc_scenario::{GnssModel, RtkState, SegmentKind, Trajectory, wrap_pi};
use serde_json::{Value, json};

/// 95 % two-sided χ² bands (2.5 % and 97.5 % quantiles) for 1 and 2 degrees of freedom.
pub const NEES_BAND_1: (f64, f64) = (0.000_982, 5.024);
pub const NEES_BAND_2: (f64, f64) = (0.050_6, 7.378);
/// 99.9 % χ² quantiles for 1 and 2 degrees of freedom: outside this ellipse is misleading.
pub const NEES_999_1: f64 = 10.83;
pub const NEES_999_2: f64 = 13.82;

/// After a window without RTK fixed, the correction the pose undergoes is measured over this
/// long: the filter trusts a new fix only after it held 2 s and stayed steady over its window
/// (longer while a decaying bias moves it), GNSS arrives ~0.1 s late and the output predictor
/// spreads the correction (τ = 0.25 s, ≤ 1 m/s), so 7 s covers the whole pull-in.
const REACQUIRE_CORRECTION_S: f64 = 7.0;
/// Step-to-step discontinuities are looked for this long after a window ends.
const REACQUIRE_STEP_WINDOW_S: f64 = 7.0;
/// "While RTK fixed" = fixed for at least this long (the filter's fixed hold is 1 s).
const FIXED_SETTLED_S: f64 = 3.0;

/// Whether a pose is vouched for: `INTEGRITY_OK` for filters that publish a protection level,
/// otherwise simply flagged valid (the baselines).
fn vouched(s: &Sample) -> bool {
    s.valid && (s.hpl_m.is_none() || s.integrity_ok)
}

/// Outside its own 99.9 % ellipse.
fn outside_ellipse_999(s: &Sample) -> bool {
    s.nees.is_some_and(|(nees, dof)| {
        let limit = if dof == 1 { NEES_999_1 } else { NEES_999_2 };
        // Beyond it, or not comparable (NaN): outside.
        nees.partial_cmp(&limit).is_none_or(|o| o.is_gt())
    })
}

/// A pose that misleads: vouched for while its true error exceeds its protection level or lies
/// outside its own 99.9 % ellipse (issue 11). The one definition every benchmark row counts by.
pub fn is_misleading(s: &Sample, err_m: f64) -> bool {
    vouched(s)
        && (outside_ellipse_999(s)
            || s.hpl_m
                .is_some_and(|pl| err_m.partial_cmp(&pl).is_none_or(|o| o.is_gt())))
}

/// One evaluated output.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    pub t_ns: i64,
    pub x_m: f64,
    pub y_m: f64,
    /// `None` for filters without a heading.
    pub heading_rad: Option<f64>,
    /// Normalised estimation error squared and its degrees of freedom.
    pub nees: Option<(f64, usize)>,
    pub valid: bool,
    /// Horizontal protection level, and whether the filter vouched for it (`INTEGRITY_OK`);
    /// `None` for filters without one.
    pub hpl_m: Option<f64>,
    pub integrity_ok: bool,
    /// The heading has been observed (`MODE_YAW_ALIGNED`; always for filters without one):
    /// before, the antenna's lever arm is unresolved.
    pub yaw_aligned: bool,
}

/// A stretch of the scenario without (true) RTK fixed: adjacent float / no-fix / false-fix
/// windows merged, since the filter sees one contiguous loss of the fix.
#[derive(Debug, Clone)]
struct Window {
    from_s: f64,
    to_s: f64,
    state: &'static str,
    end_err_m: Option<f64>,
    peak_err_m: f64,
    /// Position error vector at the first valid step at or after the window's end.
    err_at_end: Option<(f64, f64)>,
    /// max |e(t) − e(t_end)| for t in [t_end, t_end + 7 s]: the correction on reacquisition.
    jump_m: f64,
    /// Largest change of the error between consecutive valid steps within 7 s after the end.
    step_jump_m: f64,
    /// Seconds after the window until the error is below 2 cm again.
    reconverged_after_s: Option<f64>,
}

/// Accumulates the metrics of one filter on one scenario.
pub struct Evaluator {
    ctx: SimContext,
    tr: Trajectory,
    steps: u64,
    valid: u64,
    sum_e2: f64,
    sum_e2_fixed: f64,
    n_fixed: u64,
    max_err: f64,
    sum_h2: f64,
    n_h: u64,
    /// The same in headland turns only (where the gyro's truncation shows).
    sum_h2_turn: f64,
    n_h_turn: u64,
    nees_in: u64,
    /// Steps above the band (overconfident); the rest out of band are below (conservative).
    nees_above: u64,
    n_nees: u64,
    sum_xte2: f64,
    n_xte: u64,
    windows: Vec<Window>,
    prev_err: Option<(f64, f64)>,
    /// Poses vouched for; of those misleading (error > PL) and outside the 99.9 % ellipse;
    /// the worst error / PL; the PL while RTK fixed (settled).
    integrity_ok: u64,
    misleading: u64,
    beyond_pl: u64,
    outside_ellipse: u64,
    max_err_over_pl: f64,
    pl_fixed: Vec<f64>,
    has_pl: bool,
    /// (time, pose) at motion start, at the stop, and at the end (straight runs).
    start: Option<(f64, f64)>,
    stop: Option<(f64, f64)>,
    end: Option<(f64, f64)>,
}

impl Evaluator {
    pub fn new(ctx: &SimContext) -> Self {
        let windows = stretches_without_fix(&ctx.scenario.gnss)
            .into_iter()
            .map(|(from_s, to_s, state)| Window {
                from_s,
                to_s,
                state,
                end_err_m: None,
                peak_err_m: 0.0,
                err_at_end: None,
                jump_m: 0.0,
                step_jump_m: 0.0,
                reconverged_after_s: None,
            })
            .collect();
        Self {
            tr: ctx.scenario.trajectory(),
            ctx: ctx.clone(),
            steps: 0,
            valid: 0,
            sum_e2: 0.0,
            sum_e2_fixed: 0.0,
            n_fixed: 0,
            max_err: 0.0,
            sum_h2: 0.0,
            n_h: 0,
            sum_h2_turn: 0.0,
            n_h_turn: 0,
            nees_in: 0,
            nees_above: 0,
            n_nees: 0,
            sum_xte2: 0.0,
            n_xte: 0,
            windows,
            prev_err: None,
            integrity_ok: 0,
            misleading: 0,
            beyond_pl: 0,
            outside_ellipse: 0,
            max_err_over_pl: 0.0,
            pl_fixed: Vec::new(),
            has_pl: false,
            start: None,
            stop: None,
            end: None,
        }
    }

    /// RTK fixed for the last 3 s — of the run: before it started the receiver was not fixed.
    fn settled_fixed(&self, t_s: f64) -> bool {
        let g = &self.ctx.scenario.gnss;
        t_s >= FIXED_SETTLED_S
            && (0..=(FIXED_SETTLED_S * 10.0) as u32)
                .all(|k| g.truly_fixed_at(t_s - 0.1 * f64::from(k)))
    }

    pub fn observe(&mut self, s: &Sample) {
        self.steps += 1;
        if !s.valid {
            self.prev_err = None;
            return;
        }
        self.valid += 1;
        let t = self.ctx.scenario_time_s(s.t_ns.max(0) as u64);
        let truth = self.tr.state_at(t);
        let (ex, ey) = (s.x_m - truth.x_m, s.y_m - truth.y_m);
        let e = ex.hypot(ey);
        self.sum_e2 += e * e;
        // The largest error of a pose guidance steers on: the first poses, before the heading
        // is observed, sit at the antenna 30 cm ahead of the reference point (lever arm
        // unresolved; honest: σ 22 cm, PL 1.06 m) and would hide the real maximum.
        if vouched(s) && s.yaw_aligned {
            self.max_err = self.max_err.max(e);
        }
        let fixed = self.settled_fixed(t);
        if fixed {
            self.sum_e2_fixed += e * e;
            self.n_fixed += 1;
        }
        self.misleading += u64::from(is_misleading(s, e));
        if vouched(s) {
            self.outside_ellipse += u64::from(outside_ellipse_999(s));
        }
        if let Some(pl) = s.hpl_m {
            self.has_pl = true;
            if s.integrity_ok {
                self.integrity_ok += 1;
                self.beyond_pl += u64::from(e.partial_cmp(&pl).is_none_or(|o| o.is_gt()));
                self.max_err_over_pl = self.max_err_over_pl.max(e / pl);
                if fixed {
                    self.pl_fixed.push(pl);
                }
            }
        }
        if let Some(h) = s.heading_rad {
            let dh = wrap_pi(h - truth.heading_rad);
            self.sum_h2 += dh * dh;
            self.n_h += 1;
            if matches!(truth.kind, SegmentKind::Turn(_)) {
                self.sum_h2_turn += dh * dh;
                self.n_h_turn += 1;
            }
        }
        if let Some((nees, dof)) = s.nees {
            let (lo, hi) = if dof == 1 { NEES_BAND_1 } else { NEES_BAND_2 };
            self.n_nees += 1;
            self.nees_in += u64::from(nees >= lo && nees <= hi);
            self.nees_above += u64::from(nees > hi);
        }
        if let SegmentKind::Row(n) = truth.kind
            && let Some(row) = self.tr.rows().get(n as usize)
        {
            let xte = row.relate(s.x_m, s.y_m, truth.heading_rad).cross_track_m;
            self.sum_xte2 += xte * xte;
            self.n_xte += 1;
        }
        let jump = self
            .prev_err
            .map_or(0.0, |(px, py)| (ex - px).hypot(ey - py));
        self.prev_err = Some((ex, ey));
        for w in &mut self.windows {
            if t >= w.from_s && t < w.to_s {
                w.peak_err_m = w.peak_err_m.max(e);
            }
            if t >= w.to_s && w.end_err_m.is_none() {
                w.end_err_m = Some(e);
                w.err_at_end = Some((ex, ey));
            }
            if let Some((x0, y0)) = w.err_at_end
                && t <= w.to_s + REACQUIRE_CORRECTION_S
            {
                w.jump_m = w.jump_m.max((ex - x0).hypot(ey - y0));
            }
            if t >= w.to_s && t < w.to_s + REACQUIRE_STEP_WINDOW_S {
                w.step_jump_m = w.step_jump_m.max(jump);
            }
            if t >= w.to_s && w.reconverged_after_s.is_none() && e < 0.02 {
                w.reconverged_after_s = Some(t - w.to_s);
            }
        }
        let p = (s.x_m, s.y_m);
        if self.start.is_none() && t >= self.tr.start_wait_s() {
            self.start = Some(p);
        }
        if self.stop.is_none() && t >= self.tr.end_time_s() {
            self.stop = Some(p);
        }
        self.end = Some(p);
    }

    /// The metrics as JSON fields (units in the names; `null` where a metric does not apply).
    pub fn finish(&self) -> Value {
        let rms = |s: f64, n: u64| (n > 0).then(|| (s / n as f64).sqrt());
        let nofix: Vec<&Window> = self.windows.iter().filter(|w| w.state == "none").collect();
        let outage_end = nofix.first().and_then(|w| w.end_err_m);
        let outage_peak = nofix.first().map(|w| w.peak_err_m);
        let max_of = |f: fn(&Window) -> f64| {
            self.windows
                .iter()
                .map(f)
                .fold(None, |a: Option<f64>, j| Some(a.map_or(j, |a| a.max(j))))
        };
        let jump = max_of(|w| w.jump_m);
        let step_jump = max_of(|w| w.step_jump_m);
        let straight = self.ctx.scenario.trajectory.rows == 1;
        let mut pl = self.pl_fixed.clone();
        pl.sort_by(f64::total_cmp);
        let pl_at =
            |q: f64| (!pl.is_empty()).then(|| pl[((pl.len() - 1) as f64 * q).round() as usize]);
        let has = |v: u64| self.has_pl.then_some(v);
        let distance = self.tr.length_m();
        let pct = |a: Option<(f64, f64)>, b: Option<(f64, f64)>| match (a, b) {
            (Some(a), Some(b)) if straight => {
                let d = (b.0 - a.0).hypot(b.1 - a.1);
                Some(100.0 * (d - distance).abs() / distance)
            }
            _ => None,
        };
        json!({
            "distance_m": distance,
            "steps": self.steps,
            "excluded_steps": self.steps - self.valid,
            "nees_excluded_steps": self.steps - self.n_nees,
            "valid_fraction": if self.steps > 0 { self.valid as f64 / self.steps as f64 } else { 0.0 },
            "ate_rmse_m": rms(self.sum_e2, self.valid),
            "ate_rmse_fixed_m": rms(self.sum_e2_fixed, self.n_fixed),
            "max_err_m": (self.valid > 0).then_some(self.max_err),
            "outage_end_err_m": outage_end,
            "outage_max_err_m": outage_peak,
            "jump_on_reacquire_m": jump,
            "max_step_jump_m": step_jump,
            "heading_rmse_deg": rms(self.sum_h2, self.n_h).map(f64::to_degrees),
            "heading_rmse_turn_deg": rms(self.sum_h2_turn, self.n_h_turn).map(f64::to_degrees),
            "nees_in_band": (self.n_nees > 0).then(|| self.nees_in as f64 / self.n_nees as f64),
            "nees_above_band": (self.n_nees > 0).then(|| self.nees_above as f64 / self.n_nees as f64),
            "xte_rms_m": rms(self.sum_xte2, self.n_xte),
            "integrity_ok_poses": has(self.integrity_ok),
            "misleading_poses": self.misleading,
            "beyond_pl_poses": has(self.beyond_pl),
            "outside_ellipse_999_poses": self.outside_ellipse,
            "max_err_over_pl": (self.has_pl && self.integrity_ok > 0).then_some(self.max_err_over_pl),
            "pl_fixed_mean_m": (!pl.is_empty()).then(|| pl.iter().sum::<f64>() / pl.len() as f64),
            "pl_fixed_p95_m": pl_at(0.95),
            "pl_fixed_max_m": pl.last().copied(),
            "distance_err_pct": pct(self.start, self.end),
            "dr_distance_err_pct": pct(self.start, self.stop),
            "outages": self.windows.iter().map(|w| json!({
                "from_s": w.from_s,
                "to_s": w.to_s,
                "state": w.state,
                "end_err_m": w.end_err_m,
                "peak_err_m": w.peak_err_m,
                "jump_m": w.jump_m,
                "step_jump_m": w.step_jump_m,
                "reconverged_after_s": w.reconverged_after_s,
            })).collect::<Vec<_>>(),
        })
    }
}

/// The stretches of `gnss` without true RTK fixed, as (from, to, worst state): adjacent
/// windows merged, a false fix counted as not fixed, the state the worst inside ("none" if any
/// part had no fix or plain 3-D, else "false_fix" if any, else "float").
fn stretches_without_fix(gnss: &GnssModel) -> Vec<(f64, f64, &'static str)> {
    let mut edges: Vec<f64> = gnss
        .windows
        .iter()
        .flat_map(|w| [w.from_s, w.to_s])
        .chain(gnss.false_fixes.iter().flat_map(|w| [w.from_s, w.to_s]))
        .filter(|t| t.is_finite())
        .collect();
    edges.sort_by(f64::total_cmp);
    edges.dedup();
    let rank = |t: f64| {
        if gnss.truly_fixed_at(t) {
            0
        } else if gnss.false_fix_at(t).is_some() {
            2
        } else {
            match gnss.state_at(t) {
                RtkState::Float => 1,
                _ => 3,
            }
        }
    };
    let mut out: Vec<(f64, f64, u8)> = Vec::new();
    for pair in edges.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        let r = rank(0.5 * (a + b));
        if r == 0 {
            continue;
        }
        match out.last_mut() {
            Some(last) if last.1 == a => {
                last.1 = b;
                last.2 = last.2.max(r);
            }
            _ => out.push((a, b, r)),
        }
    }
    out.into_iter()
        .map(|(a, b, r)| {
            let state = match r {
                1 => "float",
                2 => "false_fix",
                _ => "none",
            };
            (a, b, state)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_scenario::{FalseFixWindow, GnssWindow};

    fn w(from_s: f64, to_s: f64, state: RtkState) -> GnssWindow {
        GnssWindow {
            from_s,
            to_s,
            state,
        }
    }

    #[test]
    fn adjacent_windows_merge_and_a_false_fix_is_not_a_fix() {
        let g = GnssModel {
            windows: vec![
                w(10.0, 40.0, RtkState::Float),
                w(40.0, 65.0, RtkState::NoFix),
                w(65.0, 70.0, RtkState::Float),
                w(100.0, 110.0, RtkState::Float),
            ],
            false_fixes: vec![FalseFixWindow {
                from_s: 70.0,
                to_s: 73.0,
                offset_m: [0.3, 0.0],
            }],
            ..Default::default()
        };
        assert_eq!(
            stretches_without_fix(&g),
            vec![(10.0, 73.0, "none"), (100.0, 110.0, "float")]
        );
    }

    #[test]
    fn misleading_is_outside_the_999_ellipse_or_beyond_the_protection_level() {
        let s = |nees: f64, hpl_m: Option<f64>, valid: bool| Sample {
            t_ns: 0,
            x_m: 0.0,
            y_m: 0.0,
            heading_rad: None,
            nees: Some((nees, 2)),
            hpl_m,
            valid,
            integrity_ok: valid,
            yaw_aligned: true,
        };
        assert!(!is_misleading(&s(13.0, None, true), 0.5));
        assert!(is_misleading(&s(14.0, None, true), 0.01));
        assert!(
            !is_misleading(&s(14.0, None, false), 0.5),
            "invalid poses never mislead"
        );
        assert!(is_misleading(&s(1.0, Some(0.05), true), 0.06));
        assert!(!is_misleading(&s(1.0, Some(0.05), true), 0.04));
    }
}
