//! GNSS RTK antenna position (with lever arm) and velocity.
//!
//! * σ = max(hAcc, floor of the carrier state): fixed 2 cm (once trusted), float 25 cm, 3-D
//!   1.5 m.
//! * Degraded solutions (float, 3-D, RTK fixed not yet trusted) are gated at their σ and fused
//!   whenever they agree with the filter, with their variance inflated for their wandering
//!   bias (`degraded_correlation_s`): they bound the dead-reckoning error without ever
//!   collapsing σ below the bias they may carry.
//! * Trust: a run of RTK fixed is fused at its 2 cm floor only after `fixed_hold_s` and
//!   `trust_epochs` consistent epochs (within the gate at the candidate floor, innovations
//!   spread ≤ `trust_spread_m`): a fresh fix still carrying the float bias, or a wrong integer
//!   fix, moves against the dead-reckoned track and is held off.
//! * Gate: 2-D NIS, plus a physical-plausibility bound on the innovation.
//! * Disagreement: the separation between the filter and a usable fix it rejects (or does not
//!   trust yet while they disagree) is kept for the protection level.
//! * Reset: usable fixes rejected for `reset_after_s` (an RTK fixed run only once it is
//!   self-consistent) move the position to GNSS by inflating the position covariance to the
//!   disagreement and fusing the fix (counted, delta reported; the output spreads it).

use crate::aid::{AidRecord, Outcome, Unusable, fuse_scalar, innovation_cov2, nis2, row};
use crate::config::{GnssConfig, s_to_ns};
use crate::ekf::{Ekf, NumericalFault};
use crate::input::GnssMeas;
use crate::state::{PSI, PX, PY, V, W, sin_cos};

/// Longest trust window (epochs) `gnss.trust_epochs` may ask for.
pub const TRUST_WINDOW: usize = 32;
/// A fixed run with no epoch for longer than this (5 missing epochs at 5 Hz) has ended.
const MAX_RUN_GAP_NS: i64 = 1_000_000_000;

/// What the receiver's solution is worth to the filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixClass {
    /// RTK fixed (trusted or not yet: see [`GnssAid::trusted`]).
    Fixed,
    /// RTK float.
    Float,
    /// Plain 3-D GNSS / DGNSS.
    Gnss3d,
}

/// The result of fusing one epoch's position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PositionResult {
    /// Fused; the change of [x, y, ψ] it caused.
    Fused([f64; 3]),
    Rejected,
    /// Position moved to GNSS after a persistent disagreement; the change [Δx, Δy, Δψ].
    Reset([f64; 3]),
    Fault,
}

#[derive(Debug, Clone)]
pub struct GnssAid {
    cfg: GnssConfig,
    hold_ns: i64,
    reset_after_ns: i64,
    degraded_corr_ns: i64,
    /// Position and velocity records.
    pub pos: AidRecord,
    pub vel: AidRecord,
    /// Start of the current run of RTK-fixed epochs (`i64::MIN` if not fixed).
    fixed_since_ns: i64,
    /// Time of the previous epoch seen by `classify` (`i64::MIN` before the first).
    t_prev_epoch_ns: i64,
    /// The current RTK-fixed run is trusted (fused at the fixed floor).
    trusted: bool,
    /// Innovations of the current fixed run's recent epochs (ring), for the trust check.
    window: [[f64; 2]; TRUST_WINDOW],
    window_len: usize,
    window_head: usize,
    /// Sum of the position corrections this run's own degraded fusions made: added back to
    /// the innovations the trust check compares, so that pulling the filter towards the fix
    /// does not read as the fix moving.
    run_shift: [f64; 2],
    /// Last fusion of a degraded (inflated) fix.
    t_last_degraded_ns: i64,
    /// First epoch of the current disagreement at the fixes' own claim (`i64::MIN`: none).
    disagree_since_ns: i64,
    /// Class and trust of the last fused position (`None` before any).
    pub last_fused_trusted: Option<bool>,
    /// |innovation| + the gate radius of the fix's own σ, while the newest usable epoch
    /// disagrees with the filter (0 when they agree): the protection level covers both.
    pub separation_m: f64,
    /// Carrier solution of the last processed epoch (0 without a 3-D fix).
    pub rtk_state: u8,
    pub last_class: Option<FixClass>,
    pub resets: u32,
    pub last_reset_delta: [f64; 3],
    /// Fixed runs trusted by agreeing with the filter, and how far the last one moved the
    /// position from where the filter had it before the run (its degraded pull included).
    pub trust_events: u32,
    pub trust_jump_m: f64,
}

impl GnssAid {
    pub fn new(cfg: &GnssConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            hold_ns: s_to_ns(cfg.fixed_hold_s),
            reset_after_ns: s_to_ns(cfg.reset_after_s),
            degraded_corr_ns: s_to_ns(cfg.degraded_correlation_s),
            pos: AidRecord::default(),
            vel: AidRecord::default(),
            fixed_since_ns: i64::MIN,
            t_prev_epoch_ns: i64::MIN,
            trusted: false,
            window: [[0.0; 2]; TRUST_WINDOW],
            window_len: 0,
            window_head: 0,
            run_shift: [0.0; 2],
            t_last_degraded_ns: i64::MIN,
            disagree_since_ns: i64::MIN,
            last_fused_trusted: None,
            separation_m: 0.0,
            rtk_state: 0,
            last_class: None,
            resets: 0,
            last_reset_delta: [0.0; 3],
            trust_events: 0,
            trust_jump_m: 0.0,
        }
    }

    pub fn lever_arm_m(&self) -> [f64; 2] {
        self.cfg.lever_arm_m
    }

    /// The current RTK-fixed run is trusted.
    pub fn trusted(&self) -> bool {
        self.trusted
    }

    fn end_fixed_run(&mut self) {
        self.fixed_since_ns = i64::MIN;
        self.trusted = false;
        self.clear_window();
    }

    fn clear_window(&mut self) {
        self.window_len = 0;
        self.run_shift = [0.0; 2];
    }

    /// Quality checks and carrier class of one epoch, with its position σ; tracks the
    /// fixed hold. Every epoch must pass through here, in time order.
    pub fn classify(&mut self, m: &GnssMeas, t_ns: i64) -> Result<(FixClass, f64), Unusable> {
        let has_fix = m.gnss_fix_ok && (3..=4).contains(&m.fix_type);
        // Epochs missing for a while (the receiver silent, or epochs without a position)
        // break a fixed run as a no-fix epoch would: what returns must earn its trust again.
        let gap = self.t_prev_epoch_ns != i64::MIN
            && t_ns.saturating_sub(self.t_prev_epoch_ns) > MAX_RUN_GAP_NS;
        self.t_prev_epoch_ns = t_ns;
        if gap {
            self.end_fixed_run();
        }
        if has_fix && m.carr_soln == 2 {
            if self.fixed_since_ns == i64::MIN {
                self.fixed_since_ns = t_ns;
            }
        } else {
            self.end_fixed_run();
        }
        self.rtk_state = if has_fix { m.carr_soln.min(2) } else { 0 };
        if !self.cfg.enabled {
            return Err(Unusable::Disabled);
        }
        if !has_fix {
            self.last_class = None;
            return Err(Unusable::NoFix);
        }
        if m.num_sv < self.cfg.min_num_sv
            || m.p_dop > self.cfg.max_p_dop
            || m.h_acc_m > self.cfg.max_h_acc_m
        {
            self.last_class = None;
            return Err(Unusable::QualityChecks);
        }
        let class = match m.carr_soln {
            2 => FixClass::Fixed,
            1 => FixClass::Float,
            _ => FixClass::Gnss3d,
        };
        let floor = match class {
            FixClass::Fixed => self.cfg.fixed_floor_m,
            FixClass::Float => self.cfg.float_floor_m,
            FixClass::Gnss3d => self.cfg.gnss3d_floor_m,
        };
        self.last_class = Some(class);
        Ok((class, m.h_acc_m.max(floor)))
    }

    /// The reference point under an antenna at `z` for heading `psi`.
    pub fn reference_point(&self, z: [f64; 2], psi: f64) -> [f64; 2] {
        let (s, c) = sin_cos(psi);
        let [lx, ly] = self.cfg.lever_arm_m;
        [z[0] - (lx * c - ly * s), z[1] - (lx * s + ly * c)]
    }

    /// Antenna position model and its two rows.
    fn model(&self, ekf: &Ekf) -> ([f64; 2], crate::state::Vec9, crate::state::Vec9) {
        let (s, c) = sin_cos(ekf.x[PSI]);
        let [lx, ly] = self.cfg.lever_arm_m;
        let h = [ekf.x[PX] + lx * c - ly * s, ekf.x[PY] + lx * s + ly * c];
        let hx = row(&[(PX, 1.0), (PSI, -lx * s - ly * c)]);
        let hy = row(&[(PY, 1.0), (PSI, lx * c - ly * s)]);
        (h, hx, hy)
    }

    fn remember(&mut self, nu: [f64; 2]) {
        self.window[self.window_head] = [nu[0] + self.run_shift[0], nu[1] + self.run_shift[1]];
        self.window_head = (self.window_head + 1) % TRUST_WINDOW;
        self.window_len = (self.window_len + 1).min(TRUST_WINDOW);
    }

    /// The last `trust_epochs` innovations of this fixed run are all there and spread at most
    /// `trust_spread_m` per axis.
    fn run_is_steady(&self) -> bool {
        let n = self.cfg.trust_epochs as usize;
        if self.window_len < n {
            return false;
        }
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for k in 0..n {
            let nu = self.window[(self.window_head + TRUST_WINDOW - 1 - k) % TRUST_WINDOW];
            for a in 0..2 {
                lo[a] = lo[a].min(nu[a]);
                hi[a] = hi[a].max(nu[a]);
            }
        }
        (0..2).all(|a| hi[a] - lo[a] <= self.cfg.trust_spread_m)
    }

    /// Fuses the antenna position of a classified epoch.
    pub fn fuse_position(
        &mut self,
        ekf: &mut Ekf,
        m: &GnssMeas,
        class: FixClass,
        sigma_m: f64,
        t_ns: i64,
    ) -> PositionResult {
        let z = [m.enu_m[0], m.enu_m[1]];
        let (h, hx, hy) = self.model(ekf);
        let nu = [z[0] - h[0], z[1] - h[1]];
        let gate = self.cfg.pos_gate_nis;
        // The fix at the σ it claims, and (for RTK fixed not yet trusted) at the candidate floor.
        let r_claim = sigma_m * sigma_m;
        let (a, b, d) = innovation_cov2(ekf, &hx, &hy, r_claim, r_claim);
        let nis_claim = nis2(nu, a, b, d);
        let sigma_test = if class == FixClass::Fixed && !self.trusted {
            sigma_m.max(self.cfg.candidate_floor_m)
        } else {
            sigma_m
        };
        let r_test = sigma_test * sigma_test;
        let (a, b, d) = innovation_cov2(ekf, &hx, &hy, r_test, r_test);
        let nis = nis2(nu, a, b, d);
        self.pos
            .tested(t_ns, z, [r_test, r_test], nu, [a, d], nis / gate);
        let mut why = None;
        if !(nis <= gate) {
            why = Some(Outcome::Gate);
        }
        if self.pos.t_last_fuse_ns != i64::MIN {
            let gap_s = (t_ns - self.pos.t_last_fuse_ns) as f64 * 1e-9;
            let k = self.cfg.plausibility_k_sigma;
            let bound = self.cfg.plausibility_max_speed_mps * gap_s
                + self.cfg.plausibility_margin_m
                + k * sigma_test
                + k * libm::sqrt(ekf.p[(PX, PX)] + ekf.p[(PY, PY)]);
            if !(libm::hypot(nu[0], nu[1]) <= bound) {
                why = Some(Outcome::Plausibility);
            }
        }
        // Disagreeing at the fix's own claim: one of the two is wrong, the PL covers both.
        self.separation_m = if nis_claim <= gate {
            0.0
        } else {
            libm::hypot(nu[0], nu[1]) + libm::sqrt(gate) * sigma_m
        };
        if self.separation_m == 0.0 {
            self.disagree_since_ns = i64::MIN;
        } else if self.disagree_since_ns == i64::MIN {
            self.disagree_since_ns = t_ns;
        }
        if class == FixClass::Fixed {
            if self.trusted && why.is_some() {
                // A trusted fix the filter cannot follow: the run must earn its trust again.
                self.trusted = false;
                self.clear_window();
            }
            self.remember(nu);
            if !self.trusted
                && why.is_none()
                && t_ns.saturating_sub(self.fixed_since_ns) >= self.hold_ns
                && self.run_is_steady()
            {
                if nis_claim <= gate {
                    self.trusted = true;
                    self.separation_m = 0.0;
                    self.trust_events = self.trust_events.wrapping_add(1);
                    self.trust_jump_m =
                        libm::hypot(nu[0] + self.run_shift[0], nu[1] + self.run_shift[1]);
                } else if self.pos.t_last_fuse_ns != i64::MIN
                    && self.t_disagreeing_since(t_ns) >= self.reset_after_ns
                {
                    // Steady for its whole window, and the filter has disagreed with it for
                    // `reset_after_s`: the filter is the one that is wrong.
                    self.trusted = true;
                    self.separation_m = 0.0;
                    return self.reset_position(ekf, m, r_claim, t_ns);
                }
            }
        }
        if let Some(why) = why {
            self.pos.rejected(t_ns, why, 1);
            let resettable = match class {
                FixClass::Fixed => self.run_is_steady(),
                FixClass::Float => true,
                FixClass::Gnss3d => false,
            };
            if resettable
                && t_ns.saturating_sub(self.pos.t_rejecting_since_ns) >= self.reset_after_ns
            {
                let fixed = class == FixClass::Fixed;
                self.trusted = fixed;
                self.separation_m = 0.0;
                return self.reset_position(ekf, m, if fixed { r_claim } else { r_test }, t_ns);
            }
            return PositionResult::Rejected;
        }
        let trusted = class == FixClass::Fixed && self.trusted;
        let r = if trusted {
            r_claim
        } else {
            // Degraded: one correlation time's worth of information, whatever the rate.
            let dt = if self.t_last_degraded_ns == i64::MIN {
                self.degraded_corr_ns
            } else {
                (t_ns - self.t_last_degraded_ns).max(1)
            };
            r_test * (self.degraded_corr_ns as f64 / dt as f64).max(1.0)
        };
        let before = [ekf.x[PX], ekf.x[PY], ekf.x[PSI]];
        let fused = fuse_scalar(ekf, &hx, nu[0], r, &[]).and_then(|()| {
            // Re-evaluate y after the x update (the lever-arm term is nonlinear in ψ).
            let (h, _, hy) = self.model(ekf);
            fuse_scalar(ekf, &hy, z[1] - h[1], r, &[])
        });
        match fused {
            Ok(()) => {
                self.pos.fused(t_ns, 1);
                self.last_fused_trusted = Some(trusted);
                if !trusted {
                    self.t_last_degraded_ns = t_ns;
                    if class == FixClass::Fixed {
                        self.run_shift[0] += ekf.x[PX] - before[0];
                        self.run_shift[1] += ekf.x[PY] - before[1];
                    }
                }
                PositionResult::Fused([
                    ekf.x[PX] - before[0],
                    ekf.x[PY] - before[1],
                    crate::state::wrap_pi(ekf.x[PSI] - before[2]),
                ])
            }
            Err(NumericalFault) => {
                self.pos.fault();
                PositionResult::Fault
            }
        }
    }

    /// How long the current disagreement (fixes at their claim vs the filter) has lasted.
    fn t_disagreeing_since(&self, t_ns: i64) -> i64 {
        if self.disagree_since_ns == i64::MIN {
            0
        } else {
            t_ns - self.disagree_since_ns
        }
    }

    /// Moves the filter to the fix: the position covariance is inflated by the disagreement
    /// (so P covers it honestly, and the heading, speed and biases keep their estimates and
    /// correlations), then the fix is fused.
    fn reset_position(&mut self, ekf: &mut Ekf, m: &GnssMeas, r: f64, t_ns: i64) -> PositionResult {
        let (h, hx, _) = self.model(ekf);
        let nu = [m.enu_m[0] - h[0], m.enu_m[1] - h[1]];
        let before = [ekf.x[PX], ekf.x[PY], ekf.x[PSI]];
        let grow = nu[0] * nu[0] + nu[1] * nu[1];
        ekf.p[(PX, PX)] += grow;
        ekf.p[(PY, PY)] += grow;
        let fused = fuse_scalar(ekf, &hx, nu[0], r, &[]).and_then(|()| {
            let (h, _, hy) = self.model(ekf);
            fuse_scalar(ekf, &hy, m.enu_m[1] - h[1], r, &[])
        });
        if fused.is_err() {
            self.pos.fault();
            return PositionResult::Fault;
        }
        let delta = [
            ekf.x[PX] - before[0],
            ekf.x[PY] - before[1],
            crate::state::wrap_pi(ekf.x[PSI] - before[2]),
        ];
        self.resets = self.resets.saturating_add(1);
        self.last_reset_delta = delta;
        self.disagree_since_ns = i64::MIN;
        self.clear_window();
        // The reset is the fusion of this fix.
        self.pos.fused(t_ns, 0);
        self.last_fused_trusted = Some(self.trusted);
        PositionResult::Reset(delta)
    }

    /// Fuses the antenna velocity (east, north) when the epoch has one.
    /// Returns the change of [x, y, ψ] it caused, `None` if nothing was fused.
    pub fn fuse_velocity(&mut self, ekf: &mut Ekf, m: &GnssMeas, t_ns: i64) -> Option<[f64; 3]> {
        let ve = m.vel_en_mps?;
        if !self.cfg.vel_enabled {
            return None;
        }
        if !(m.s_acc_mps <= self.cfg.max_s_acc_mps) {
            self.vel.unusable(Unusable::QualityChecks, 1);
            return None;
        }
        let sigma = m.s_acc_mps.max(self.cfg.vel_floor_mps);
        let r = sigma * sigma;
        let model = |ekf: &Ekf| {
            let (s, c) = sin_cos(ekf.x[PSI]);
            let [lx, ly] = self.cfg.lever_arm_m;
            let (v, w) = (ekf.x[V], ekf.x[W]);
            let (b0, b1) = (v - w * ly, w * lx);
            let h = [c * b0 - s * b1, s * b0 + c * b1];
            let he = row(&[(PSI, -h[1]), (V, c), (W, -c * ly - s * lx)]);
            let hn = row(&[(PSI, h[0]), (V, s), (W, -s * ly + c * lx)]);
            (h, he, hn)
        };
        let (h, he, hn) = model(ekf);
        let nu = [ve[0] - h[0], ve[1] - h[1]];
        let (a, b, d) = innovation_cov2(ekf, &he, &hn, r, r);
        let nis = nis2(nu, a, b, d);
        self.vel
            .tested(t_ns, ve, [r, r], nu, [a, d], nis / self.cfg.vel_gate_nis);
        if !(nis <= self.cfg.vel_gate_nis) {
            self.vel.rejected(t_ns, Outcome::Gate, 1);
            return None;
        }
        let before = [ekf.x[PX], ekf.x[PY], ekf.x[PSI]];
        let fused = fuse_scalar(ekf, &he, nu[0], r, &[]).and_then(|()| {
            let (h, _, hn) = model(ekf);
            fuse_scalar(ekf, &hn, ve[1] - h[1], r, &[])
        });
        match fused {
            Ok(()) => {
                self.vel.fused(t_ns, 1);
                Some([
                    ekf.x[PX] - before[0],
                    ekf.x[PY] - before[1],
                    crate::state::wrap_pi(ekf.x[PSI] - before[2]),
                ])
            }
            Err(NumericalFault) => {
                self.vel.fault();
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::{Mat9, Vec9};

    fn fix(carr: u8, h_acc: f64, e: f64, n: f64) -> GnssMeas {
        GnssMeas {
            enu_m: [e, n, 0.0],
            h_acc_m: h_acc,
            v_acc_m: 0.01,
            fix_type: 3,
            carr_soln: carr,
            gnss_fix_ok: true,
            num_sv: 16,
            p_dop: 1.2,
            vel_en_mps: None,
            s_acc_mps: 0.05,
        }
    }

    fn ekf_at(x: f64, y: f64, psi: f64, sigma: f64) -> Ekf {
        let mut xs = Vec9::zeros();
        xs[PX] = x;
        xs[PY] = y;
        xs[PSI] = psi;
        xs[6] = 1.0;
        xs[7] = 1.0;
        let mut p = Mat9::identity() * 1e-4;
        p[(PX, PX)] = sigma * sigma;
        p[(PY, PY)] = sigma * sigma;
        Ekf::new(xs, p, 0)
    }

    #[test]
    fn fixed_is_trusted_only_after_its_hold_and_a_steady_window() {
        let cfg = GnssConfig::default();
        let mut g = GnssAid::new(&cfg);
        let mut ekf = ekf_at(0.0, 0.0, 0.0, 0.05);
        let m = fix(2, 0.003, 0.30, 0.0);
        assert_eq!(g.classify(&m, 0), Ok((FixClass::Fixed, cfg.fixed_floor_m)));
        let mut t = 0;
        while t < s_to_ns(cfg.fixed_hold_s) {
            assert!(g.classify(&m, t).is_ok());
            assert!(matches!(
                g.fuse_position(&mut ekf, &m, FixClass::Fixed, 0.02, t),
                PositionResult::Fused(_)
            ));
            assert!(!g.trusted(), "trusted at {t}");
            t += 200_000_000;
        }
        assert!(
            ekf.p[(PX, PX)].sqrt() > 0.02,
            "untrusted epochs are fused with bias-inflated noise: σ {}",
            ekf.p[(PX, PX)].sqrt()
        );
        g.classify(&m, t).unwrap();
        g.fuse_position(&mut ekf, &m, FixClass::Fixed, 0.02, t);
        assert!(g.trusted());
        assert!(ekf.p[(PX, PX)].sqrt() < 0.02);
        // Float ends the run; the next fixed run starts over.
        assert_eq!(
            g.classify(&fix(1, 0.2, 0.0, 0.0), t + 200_000_000),
            Ok((FixClass::Float, 0.25))
        );
        assert!(!g.trusted());
        let mut no = m;
        no.fix_type = 0;
        assert_eq!(g.classify(&no, t + 400_000_000), Err(Unusable::NoFix));
        assert_eq!(g.rtk_state, 0);
        let mut few = m;
        few.num_sv = 4;
        assert_eq!(
            g.classify(&few, t + 600_000_000),
            Err(Unusable::QualityChecks)
        );
    }

    #[test]
    fn a_silent_receiver_ends_the_fixed_run() {
        // No epochs at all through an outage (not even no-fix ones): the run still ends.
        let mut g = GnssAid::new(&GnssConfig::default());
        let mut ekf = ekf_at(0.0, 0.0, 0.0, 0.05);
        let m = fix(2, 0.003, 0.30, 0.0);
        let mut t = 0;
        while !g.trusted() {
            g.classify(&m, t).unwrap();
            g.fuse_position(&mut ekf, &m, FixClass::Fixed, 0.02, t);
            t += 200_000_000;
            assert!(t < 10_000_000_000);
        }
        t += 30_000_000_000;
        g.classify(&m, t).unwrap();
        assert!(!g.trusted());
        g.fuse_position(&mut ekf, &m, FixClass::Fixed, 0.02, t);
        assert!(!g.trusted(), "a returning fix must hold again");
    }

    #[test]
    fn a_fix_whose_bias_still_decays_is_not_trusted() {
        // 20 cm decaying with τ = 2 s: its innovations move 4 cm over the 2 s window at first.
        let cfg = GnssConfig::default();
        let mut g = GnssAid::new(&cfg);
        let mut ekf = ekf_at(0.0, 0.0, 0.0, 0.10);
        let mut trusted_at = None;
        for k in 0..60 {
            let t = k * 200_000_000;
            let bias = 0.20 * (-(t as f64 * 1e-9) / 2.0).exp();
            let m = fix(2, 0.003, 0.30 + bias, 0.0);
            g.classify(&m, t).unwrap();
            g.fuse_position(&mut ekf, &m, FixClass::Fixed, 0.02, t);
            if g.trusted() && trusted_at.is_none() {
                trusted_at = Some((t as f64 * 1e-9, bias, ekf.x[PX]));
            }
        }
        let (t, bias, x) = trusted_at.expect("trusted once the bias has decayed");
        assert!(bias < 0.03, "trusted at {t} s with {bias} m of bias left");
        assert!(
            x.abs() < 0.05,
            "the untrusted epochs did not drag the filter: {x}"
        );
    }

    #[test]
    fn degraded_fixes_are_fused_with_bias_inflated_noise() {
        let cfg = GnssConfig::default();
        let mut g = GnssAid::new(&cfg);
        let mut ekf = ekf_at(0.0, 0.0, 0.0, 0.03);
        // 10 s of float at 5 Hz, 20 cm off: consistent with the gate, fused every epoch, but
        // worth one measurement per correlation time — σ does not collapse to 15/√50 cm.
        for k in 0..50 {
            let t = k * 200_000_000;
            let m = fix(1, 0.12, 0.5, 0.0);
            let (class, sigma) = g.classify(&m, t).unwrap();
            assert!(matches!(
                g.fuse_position(&mut ekf, &m, class, sigma, t),
                PositionResult::Fused(_)
            ));
        }
        let sigma = ekf.p[(PX, PX)].sqrt();
        assert!(sigma > 0.025, "σ {sigma}");
        assert!(
            ekf.x[PX] < 0.10,
            "pulled {} m towards a 20 cm bias",
            ekf.x[PX]
        );
        assert_eq!(g.last_fused_trusted, Some(false));
    }

    #[test]
    fn a_one_centimetre_drift_is_not_rejected_with_a_3_mm_hacc() {
        // fusioncore PR #15: with σ = hAcc = 3 mm and a converged filter (σ 1 mm), the 2-D
        // gate rejects 1.5 cm of drift, and keeps rejecting as the drift grows.
        let mut g = GnssAid::new(&GnssConfig::default());
        let mut ekf = ekf_at(0.0, 0.0, 0.0, 0.001);
        let m = fix(2, 0.003, 0.30 + 0.015, 0.0);
        let r = g.fuse_position(&mut ekf, &m, FixClass::Fixed, 0.02, 1_000);
        assert!(matches!(r, PositionResult::Fused(_)), "{r:?}");
        let naive_nis = 0.015f64.powi(2) / (0.001f64.powi(2) + 0.003f64.powi(2));
        assert!(
            naive_nis > 13.8,
            "the unfloored gate would have rejected it"
        );
    }

    #[test]
    fn lever_arm_is_applied_in_the_body_frame() {
        let mut g = GnssAid::new(&GnssConfig::default());
        // Heading north: an antenna 0.30 m forward sits 0.30 m north of the reference point.
        let mut ekf = ekf_at(10.0, 20.0, core::f64::consts::FRAC_PI_2, 0.05);
        let m = fix(2, 0.003, 10.0, 20.30);
        g.fuse_position(&mut ekf, &m, FixClass::Fixed, 0.02, 1_000);
        assert!((ekf.x[PX] - 10.0).abs() < 1e-9 && (ekf.x[PY] - 20.0).abs() < 1e-9);
        assert_eq!(
            g.reference_point([10.0, 20.3], core::f64::consts::FRAC_PI_2)[1],
            20.0
        );
    }

    #[test]
    fn a_glitch_is_rejected_then_a_persistent_offset_resets_the_position() {
        let cfg = GnssConfig::default();
        let mut g = GnssAid::new(&cfg);
        let mut ekf = ekf_at(0.0, 0.0, 0.0, 0.02);
        let ok = fix(2, 0.003, 0.30, 0.0);
        g.classify(&ok, 0).unwrap();
        assert!(matches!(
            g.fuse_position(&mut ekf, &ok, FixClass::Fixed, 0.02, 0),
            PositionResult::Fused(_)
        ));
        // 2 m off: rejected by the gate, and by the plausibility bound.
        let far = fix(2, 0.003, 2.30, 0.0);
        let mut t = 200_000_000;
        g.classify(&far, t).unwrap();
        assert_eq!(
            g.fuse_position(&mut ekf, &far, FixClass::Fixed, 0.02, t),
            PositionResult::Rejected
        );
        assert_eq!(g.pos.last_outcome, Outcome::Plausibility);
        assert!(g.separation_m > 1.9, "the PL must cover the disagreement");
        let mut last = PositionResult::Rejected;
        while t < 200_000_000 + s_to_ns(cfg.reset_after_s) {
            t += 200_000_000;
            g.classify(&far, t).unwrap();
            last = g.fuse_position(&mut ekf, &far, FixClass::Fixed, 0.02, t);
        }
        match last {
            PositionResult::Reset(d) => assert!((d[0] - 2.0).abs() < 0.01, "{d:?}"),
            other => panic!("expected a reset, got {other:?}"),
        }
        assert_eq!(g.resets, 1);
        assert!((ekf.x[PX] - 2.0).abs() < 1e-3);
        // The covariance was inflated to the disagreement, then the fix fused: σ ≈ its 2 cm.
        assert!((ekf.p[(PX, PX)].sqrt() - 0.02).abs() < 1e-3);
        assert!(
            g.trusted(),
            "a steady run that outlived the filter is trusted"
        );
    }

    #[test]
    fn velocity_observes_heading_at_speed() {
        let mut g = GnssAid::new(&GnssConfig::default());
        let mut ekf = ekf_at(0.0, 0.0, 0.1, 0.02);
        ekf.x[V] = 1.0;
        ekf.p[(PSI, PSI)] = 0.01;
        let mut m = fix(2, 0.003, 0.3, 0.0);
        m.vel_en_mps = Some([1.0, 0.0]); // really heading east
        m.s_acc_mps = 0.05;
        let before = ekf.p[(PSI, PSI)];
        assert!(g.fuse_velocity(&mut ekf, &m, 5).is_some());
        assert!(ekf.x[PSI].abs() < 0.1 && ekf.p[(PSI, PSI)] < before);
    }
}
