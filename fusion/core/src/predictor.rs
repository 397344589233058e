//! The output predictor: carries the delayed state forward to `t_now` with the flow velocity
//! and gyro samples of the last horizon (PX4's IMU-driven output predictor, with the flow
//! camera as the "IMU"), and publishes the pose at `t_now`.
//!
//! * The forward integration is recomputed from the delayed state at every step (so the output
//!   is a pure function of the delayed state and the flow samples in `(t_state, t_now]`),
//!   trapezoidal in speed and yaw rate, with the current flow-scale and gyro-bias estimates.
//! * Corrections the delayed filter makes are spread over `output_tau_s` (PX4 `EKF2_TAU_POS`):
//!   the output keeps an offset that absorbs each correction and decays exponentially, so the
//!   published pose moves smoothly, and never faster than `output_max_correction_mps`; the
//!   offset is added to the published variances and to the protection level, so both stay
//!   honest. Position resets are spread the same way (their delta is reported).
//! * Without flow (timer tick, dropout) the last speed and yaw rate are held: dead reckoning.

use crate::aid::flow::{check_flow, sample_motion};
use crate::config::FlowConfig;
use crate::ekf::{ProcessJacobian, propagate_covariance};
use crate::horizon::DelayedFilter;
use crate::input::FlowMeas;
use crate::state::{BG, KF, N, PSI, PX, PY, V, W, rotate_small, sin_cos, wrap_pi};

/// Speed and yaw rate are published as the mean of the newest this many flow samples.
const RATE_WINDOW: usize = 5;

/// The pose at `t_now`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PredictedPose {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
    pub speed_mps: f64,
    pub yaw_rate_rps: f64,
    /// Row-major 5×5 over [x, y, ψ, v, ω].
    pub cov: [f64; 25],
    /// Newest flow sample time used.
    pub t_last_flow_ns: i64,
    /// Horizontal size of the correction still being spread (m).
    pub offset_xy_m: f64,
    /// 1-σ horizontal uncertainty of the predicted filter pose, before the offset (m).
    pub filter_sigma_xy_m: f64,
    /// While a flow sample of the window reads a speed the delayed state cannot explain (a
    /// sensor that froze or lies, not fused yet): how far the pose integrated from the flow
    /// and the one the state's own speed gives lie apart (m), else 0. One of the two is
    /// right; the variances (and the protection level) cover the separation.
    pub flow_disagreement_m: f64,
}

#[derive(Debug, Clone)]
pub struct OutputPredictor {
    tau_s: f64,
    max_correction_mps: f64,
    /// Absorbed corrections [x, y, ψ], decaying with τ.
    offset: [f64; 3],
    t_last_ns: i64,
}

/// Integrates the unicycle over `dt` with constant speed and yaw rate.
#[inline]
fn integrate(pose: &mut (f64, f64, f64, f64, f64), v: f64, w: f64, dt: f64) {
    let (x, y, psi, c, s) = pose;
    let d = w * dt;
    let ((cm, sm), (c1, s1)) = if d.abs() <= 0.05 {
        (rotate_small(*c, *s, 0.5 * d), rotate_small(*c, *s, d))
    } else {
        let (sm, cm) = sin_cos(*psi + 0.5 * d);
        let (s1, c1) = sin_cos(*psi + d);
        ((cm, sm), (c1, s1))
    };
    *x += v * dt * cm;
    *y += v * dt * sm;
    *psi += d;
    *c = c1;
    *s = s1;
}

impl OutputPredictor {
    pub fn new(tau_s: f64, max_correction_mps: f64) -> Self {
        Self {
            tau_s,
            max_correction_mps,
            offset: [0.0; 3],
            t_last_ns: i64::MIN,
        }
    }

    /// Drops the offset (after a restart or an initialisation).
    pub fn clear(&mut self) {
        self.offset = [0.0; 3];
    }

    pub fn offset(&self) -> [f64; 3] {
        self.offset
    }

    /// Ages the offset to `t_now` and absorbs this step's corrections.
    fn absorb(&mut self, t_now_ns: i64, correction: [f64; 3]) {
        if self.tau_s <= 0.0 {
            self.offset = [0.0; 3];
        } else {
            let dt = if self.t_last_ns == i64::MIN {
                0.0
            } else {
                ((t_now_ns - self.t_last_ns).max(0) as f64) * 1e-9
            };
            let keep = libm::exp(-dt / self.tau_s);
            // The horizontal part of the decay is rate-limited: a large correction (a reset)
            // is paid out at most `max_correction_mps`, so no pose steps by more than that.
            let (dx, dy) = (self.offset[0] * (1.0 - keep), self.offset[1] * (1.0 - keep));
            let paid = libm::hypot(dx, dy);
            let max = self.max_correction_mps * dt;
            let f = if paid > max { max / paid } else { 1.0 };
            self.offset[0] -= dx * f;
            self.offset[1] -= dy * f;
            self.offset[2] *= keep;
            for (o, c) in self.offset.iter_mut().zip(correction) {
                *o -= c;
            }
            self.offset[2] = wrap_pi(self.offset[2]);
        }
        self.t_last_ns = t_now_ns;
    }

    /// The pose at `t_now` from the delayed filter and the flow samples after its state time
    /// (`flows`: oldest first, times > the state time; later ones than `t_now` are ignored).
    // The per-pose kernel: its inputs are distinct and a struct of them would only be unpacked.
    #[allow(clippy::too_many_arguments)]
    pub fn predict<'a>(
        &mut self,
        f: &DelayedFilter,
        flow_cfg: &FlowConfig,
        q: &[f64; N],
        flows: impl Iterator<Item = (i64, &'a FlowMeas)>,
        t_now_ns: i64,
        correction: [f64; 3],
        accel_mps2: f64,
    ) -> PredictedPose {
        self.absorb(t_now_ns, correction);
        let e = &f.ekf;
        let (k_f, b_g) = (e.x[KF], e.x[BG]);
        let (s0, c0) = sin_cos(e.x[PSI]);
        let mut pose = (e.x[PX], e.x[PY], e.x[PSI], c0, s0);
        let (mut v, mut w) = (e.x[V], e.x[W]);
        let mut t = e.t_ns;
        let mut recent = [(e.x[V], e.x[W]); RATE_WINDOW];
        let mut n_recent = 0usize;
        let mut t_last_flow = i64::MIN;
        // Flow speed samples integrated in the window, and the newest one's ground distance.
        let (mut n_speed, mut h_m) = (0u32, 0.0);
        // The flow's displacement beyond the delayed state's speed, and whether a sample is
        // beyond what its noise (3 σ) and an acceleration since the state allow (the state's
        // own σ_v is no bound: its random walk opens it to tenths of m/s between updates).
        let v_state = e.x[V];
        let (mut apart_m, mut suspect) = (0.0, false);
        for (ti, m) in flows {
            if ti <= t || ti > t_now_ns {
                continue;
            }
            let (vi, wi) = sample_motion(flow_cfg, m, k_f, b_g);
            if let (Some(vs), Ok(sigma)) = (vi, check_flow(flow_cfg, m)) {
                let ahead_s = (ti - e.t_ns) as f64 * 1e-9;
                let tol = 3.0 * sigma / k_f + accel_mps2 * ahead_s;
                suspect |= !(libm::fabs(vs - v_state) <= tol);
            }
            if vi.is_some() {
                n_speed += 1;
                h_m = m.ground_distance_m;
            }
            let (vi, wi) = (vi.unwrap_or(v), wi.unwrap_or(w));
            let dt = (ti - t) as f64 * 1e-9;
            apart_m += (0.5 * (v + vi) - v_state) * dt;
            integrate(&mut pose, 0.5 * (v + vi), 0.5 * (w + wi), dt);
            v = vi;
            w = wi;
            t = ti;
            t_last_flow = ti;
            recent[n_recent % RATE_WINDOW] = (vi, wi);
            n_recent += 1;
        }
        if t_now_ns > t {
            integrate(&mut pose, v, w, (t_now_ns - t) as f64 * 1e-9);
            apart_m += (v - v_state) * (t_now_ns - t) as f64 * 1e-9;
        }
        let flow_disagreement_m = if suspect { libm::fabs(apart_m) } else { 0.0 };
        let n = n_recent.clamp(1, RATE_WINDOW);
        let (mut sv, mut sw) = (0.0, 0.0);
        for &(a, b) in recent.iter().take(n) {
            sv += a;
            sw += b;
        }
        // Covariance: one process step over the whole window (it is short) from the state.
        let dt_win = ((t_now_ns - e.t_ns).max(0) as f64) * 1e-9;
        let mut p = e.p;
        if n_speed > 0 {
            // The window's displacement is integrated from measured flow speeds, so its speed
            // error is the flow's (noise and scale), not the random walk the delayed state's
            // speed has grown since its last flow fusion: cap σ_v there (scaling the row and
            // column keeps P positive semi-definite).
            let cap = (flow_cfg.los_noise_rps * h_m).powi(2) + p[(KF, KF)] * v * v;
            if p[(V, V)] > cap && cap > 0.0 {
                let f = libm::sqrt(cap / p[(V, V)]);
                for j in 0..N {
                    p[(V, j)] *= f;
                    p[(j, V)] *= f;
                }
            }
        }
        if dt_win > 0.0 {
            let jac = ProcessJacobian::at(e.x[PSI], e.x[V], e.x[W], dt_win);
            propagate_covariance(&mut p, &jac, q, dt_win);
        }
        let mut cov = [0.0; 25];
        for i in 0..5 {
            for j in 0..5 {
                cov[i * 5 + j] = p[(i, j)];
            }
        }
        let filter_sigma_xy_m = crate::output::sigma_xy(cov[0], cov[1], cov[6]);
        for k in 0..3 {
            cov[k * 5 + k] += self.offset[k] * self.offset[k];
        }
        let d2 = flow_disagreement_m * flow_disagreement_m;
        cov[0] += d2;
        cov[6] += d2;
        PredictedPose {
            x_m: pose.0 + self.offset[0],
            y_m: pose.1 + self.offset[1],
            heading_rad: wrap_pi(pose.2 + self.offset[2]),
            speed_mps: sv / n as f64,
            yaw_rate_rps: sw / n as f64,
            cov,
            t_last_flow_ns: t_last_flow,
            offset_xy_m: libm::hypot(self.offset[0], self.offset[1]),
            filter_sigma_xy_m,
            flow_disagreement_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integration_of_a_circle_is_exact_to_rounding() {
        // 1 rad/s at 1 m/s for π/2 s in 4 ms steps: a quarter circle of radius 1.
        let mut pose = (0.0, 0.0, 0.0, 1.0, 0.0);
        let n = 1000;
        let dt = core::f64::consts::FRAC_PI_2 / n as f64;
        for _ in 0..n {
            integrate(&mut pose, 1.0, 1.0, dt);
        }
        assert!((pose.0 - 1.0).abs() < 1e-6, "{:?}", pose);
        assert!((pose.1 - 1.0).abs() < 1e-6);
        assert!((pose.2 - core::f64::consts::FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn corrections_are_absorbed_then_decay() {
        let mut o = OutputPredictor::new(0.25, 1.0);
        o.absorb(0, [0.0; 3]);
        o.absorb(4_000_000, [0.08, 0.0, 0.0]);
        assert!((o.offset()[0] + 0.08).abs() < 1e-15);
        o.absorb(254_000_000, [0.0; 3]);
        assert!((o.offset()[0] + 0.08 * (-1.0f64).exp()).abs() < 1e-12);
        let mut none = OutputPredictor::new(0.0, 1.0);
        none.absorb(0, [0.5, 0.5, 0.5]);
        assert_eq!(none.offset(), [0.0; 3]);
    }

    #[test]
    fn a_large_correction_is_paid_out_at_the_rate_limit() {
        // A 2 m reset: τ alone would pay 3.2 cm in the first 4 ms; the limit pays 4 mm.
        let mut o = OutputPredictor::new(0.25, 1.0);
        o.absorb(0, [0.0; 3]);
        o.absorb(4_000_000, [2.0, 0.0, 0.0]);
        let mut prev = o.offset()[0];
        let mut max_step = 0.0f64;
        for k in 2..2000 {
            o.absorb(k * 4_000_000, [0.0; 3]);
            max_step = max_step.max((o.offset()[0] - prev).abs());
            prev = o.offset()[0];
        }
        assert!((max_step - 0.004).abs() < 1e-12, "{max_step}");
        assert!(prev.abs() < 1e-3, "paid out within 8 s: {prev}");
    }
}
