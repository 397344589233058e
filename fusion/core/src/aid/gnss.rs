//! GNSS RTK antenna position (with lever arm) and velocity.
//!
//! * σ = max(hAcc, floor of the carrier state): fixed 2 cm, float 15 cm, 3-D 1.5 m; a fix that
//!   just became fixed counts as float until it has stayed fixed for `fixed_hold_s`.
//! * Degraded solutions (float, 3-D) are fused only while the filter is worse than they are
//!   (their errors are correlated over tens of seconds; see `GnssConfig`).
//! * Gate: 2-D NIS, plus a physical-plausibility bound on the innovation.
//! * Reset: usable fixes rejected for `reset_after_s` reset the position to GNSS (counted, the
//!   delta is reported and not smoothed by the output predictor).

use crate::aid::{AidRecord, Outcome, Unusable, fuse_scalar, innovation_cov2, nis2, row};
use crate::config::{GnssConfig, s_to_ns};
use crate::ekf::{Ekf, NumericalFault};
use crate::input::GnssMeas;
use crate::state::{PSI, PX, PY, V, W, sin_cos};

/// What the receiver's solution is worth to the filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixClass {
    /// RTK fixed, held for `fixed_hold_s`.
    Fixed,
    /// RTK float, or fixed still within its hold time.
    Float,
    /// Plain 3-D GNSS / DGNSS.
    Gnss3d,
}

/// The result of fusing one epoch's position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PositionResult {
    /// Fused; the change of [x, y, ψ] it caused.
    Fused([f64; 3]),
    /// Valid but not fused (degraded solution not needed).
    NotNeeded,
    Rejected,
    /// Position reset to GNSS; the jump [Δx, Δy, Δψ].
    Reset([f64; 3]),
    Fault,
}

#[derive(Debug, Clone)]
pub struct GnssAid {
    cfg: GnssConfig,
    hold_ns: i64,
    reset_after_ns: i64,
    /// Position and velocity records.
    pub pos: AidRecord,
    pub vel: AidRecord,
    /// Start of the current run of RTK-fixed epochs (`i64::MIN` if not fixed).
    fixed_since_ns: i64,
    /// Carrier solution of the last processed epoch (0 without a 3-D fix).
    pub rtk_state: u8,
    pub last_class: Option<FixClass>,
    pub resets: u32,
    pub last_reset_delta: [f64; 3],
}

impl GnssAid {
    pub fn new(cfg: &GnssConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            hold_ns: s_to_ns(cfg.fixed_hold_s),
            reset_after_ns: s_to_ns(cfg.reset_after_s),
            pos: AidRecord::default(),
            vel: AidRecord::default(),
            fixed_since_ns: i64::MIN,
            rtk_state: 0,
            last_class: None,
            resets: 0,
            last_reset_delta: [0.0; 3],
        }
    }

    pub fn lever_arm_m(&self) -> [f64; 2] {
        self.cfg.lever_arm_m
    }

    /// Quality checks and carrier class of one epoch, with its position σ; tracks the
    /// fixed hold. Every epoch must pass through here, in time order.
    pub fn classify(&mut self, m: &GnssMeas, t_ns: i64) -> Result<(FixClass, f64), Unusable> {
        let has_fix = m.gnss_fix_ok && (3..=4).contains(&m.fix_type);
        if has_fix && m.carr_soln == 2 {
            if self.fixed_since_ns == i64::MIN {
                self.fixed_since_ns = t_ns;
            }
        } else {
            self.fixed_since_ns = i64::MIN;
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
            2 if t_ns - self.fixed_since_ns >= self.hold_ns => FixClass::Fixed,
            1 | 2 => FixClass::Float,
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
        let r = sigma_m * sigma_m;
        let sigma_filter = libm::sqrt(ekf.sigma_xy_sq());
        if class != FixClass::Fixed && sigma_filter < sigma_m * self.cfg.degraded_fuse_sigma_ratio {
            self.pos.unusable(Unusable::NotNeeded, 1);
            return PositionResult::NotNeeded;
        }
        let (h, hx, hy) = self.model(ekf);
        let nu = [z[0] - h[0], z[1] - h[1]];
        let (a, b, d) = innovation_cov2(ekf, &hx, &hy, r, r);
        let nis = nis2(nu, a, b, d);
        self.pos
            .tested(t_ns, z, [r, r], nu, [a, d], nis / self.cfg.pos_gate_nis);
        let mut why = None;
        if !(nis <= self.cfg.pos_gate_nis) {
            why = Some(Outcome::Gate);
        }
        if self.pos.t_last_fuse_ns != i64::MIN {
            let gap_s = (t_ns - self.pos.t_last_fuse_ns) as f64 * 1e-9;
            let k = self.cfg.plausibility_k_sigma;
            let bound = self.cfg.plausibility_max_speed_mps * gap_s
                + self.cfg.plausibility_margin_m
                + k * sigma_m
                + k * libm::sqrt(ekf.p[(PX, PX)] + ekf.p[(PY, PY)]);
            if !(libm::hypot(nu[0], nu[1]) <= bound) {
                why = Some(Outcome::Plausibility);
            }
        }
        if let Some(why) = why {
            self.pos.rejected(t_ns, why, 1);
            let resettable = matches!(class, FixClass::Fixed | FixClass::Float);
            if resettable && t_ns - self.pos.t_rejecting_since_ns >= self.reset_after_ns {
                return self.reset_position(ekf, z, r, t_ns);
            }
            return PositionResult::Rejected;
        }
        let before = [ekf.x[PX], ekf.x[PY], ekf.x[PSI]];
        let fused = fuse_scalar(ekf, &hx, nu[0], r, &[]).and_then(|()| {
            // Re-evaluate y after the x update (the lever-arm term is nonlinear in ψ).
            let (h, _, hy) = self.model(ekf);
            fuse_scalar(ekf, &hy, z[1] - h[1], r, &[])
        });
        match fused {
            Ok(()) => {
                self.pos.fused(t_ns, 1);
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

    fn reset_position(&mut self, ekf: &mut Ekf, z: [f64; 2], r: f64, t_ns: i64) -> PositionResult {
        let p = self.reference_point(z, ekf.x[PSI]);
        let delta = [p[0] - ekf.x[PX], p[1] - ekf.x[PY], 0.0];
        ekf.x[PX] = p[0];
        ekf.x[PY] = p[1];
        for i in 0..crate::state::N {
            for j in [PX, PY] {
                ekf.p[(i, j)] = 0.0;
                ekf.p[(j, i)] = 0.0;
            }
        }
        ekf.p[(PX, PX)] = r;
        ekf.p[(PY, PY)] = r;
        self.resets = self.resets.saturating_add(1);
        self.last_reset_delta = delta;
        // The reset is the fusion of this fix.
        self.pos.fused(t_ns, 0);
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
    fn fixed_needs_its_hold_time_and_hacc_is_floored() {
        let mut g = GnssAid::new(&GnssConfig::default());
        let m = fix(2, 0.003, 0.0, 0.0);
        assert_eq!(g.classify(&m, 0), Ok((FixClass::Float, 0.15)));
        assert_eq!(g.classify(&m, 999_000_000).unwrap().0, FixClass::Float);
        assert_eq!(g.classify(&m, 1_000_000_000), Ok((FixClass::Fixed, 0.02)));
        // Float resets the hold.
        assert_eq!(
            g.classify(&fix(1, 0.2, 0.0, 0.0), 1_200_000_000),
            Ok((FixClass::Float, 0.2))
        );
        assert_eq!(g.classify(&m, 1_400_000_000).unwrap().0, FixClass::Float);
        let mut no = m;
        no.fix_type = 0;
        assert_eq!(g.classify(&no, 1_600_000_000), Err(Unusable::NoFix));
        assert_eq!(g.rtk_state, 0);
        let mut few = m;
        few.num_sv = 4;
        assert_eq!(
            g.classify(&few, 1_800_000_000),
            Err(Unusable::QualityChecks)
        );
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
    fn degraded_fixes_only_bound_a_worse_filter() {
        let mut g = GnssAid::new(&GnssConfig::default());
        let mut good = ekf_at(0.0, 0.0, 0.0, 0.03);
        let m = fix(1, 0.12, 0.5, 0.0);
        assert_eq!(
            g.fuse_position(&mut good, &m, FixClass::Float, 0.15, 1),
            PositionResult::NotNeeded
        );
        let mut poor = ekf_at(0.0, 0.0, 0.0, 0.4);
        assert!(matches!(
            g.fuse_position(&mut poor, &m, FixClass::Float, 0.15, 2),
            PositionResult::Fused(_)
        ));
    }

    #[test]
    fn a_glitch_is_rejected_then_a_persistent_offset_resets_the_position() {
        let cfg = GnssConfig::default();
        let mut g = GnssAid::new(&cfg);
        let mut ekf = ekf_at(0.0, 0.0, 0.0, 0.02);
        let ok = fix(2, 0.003, 0.30, 0.0);
        assert!(matches!(
            g.fuse_position(&mut ekf, &ok, FixClass::Fixed, 0.02, 0),
            PositionResult::Fused(_)
        ));
        // 2 m off: rejected by the gate, and by the plausibility bound.
        let far = fix(2, 0.003, 2.30, 0.0);
        let mut t = 200_000_000;
        assert_eq!(
            g.fuse_position(&mut ekf, &far, FixClass::Fixed, 0.02, t),
            PositionResult::Rejected
        );
        assert_eq!(g.pos.last_outcome, Outcome::Plausibility);
        let mut last = PositionResult::Rejected;
        while t < 200_000_000 + s_to_ns(cfg.reset_after_s) {
            t += 200_000_000;
            last = g.fuse_position(&mut ekf, &far, FixClass::Fixed, 0.02, t);
        }
        match last {
            PositionResult::Reset(d) => assert!((d[0] - 2.0).abs() < 0.01, "{d:?}"),
            other => panic!("expected a reset, got {other:?}"),
        }
        assert_eq!(g.resets, 1);
        assert!((ekf.x[PX] - 2.0).abs() < 1e-9);
        assert!((ekf.p[(PX, PX)] - 0.0004).abs() < 1e-12);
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
