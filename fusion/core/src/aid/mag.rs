//! Magnetometer heading from the calibrated field (fusion.md §2.3d, level-sensor form).
//!
//! `ψ_N = atan2(−w_y, w_x) + declination` (FRD body field, clockwise from north), and
//! `ψ_ENU = π/2 − ψ_N`. The model is `h = ψ + b_ψ`: the bias state takes up the declination
//! error and the residual calibration rotation, so that once RTK motion has fixed the heading
//! the magnetometer only bounds its long-term drift. Field vectors are averaged over
//! `decimation` samples; the average refers to the samples' mean time, so the model is
//! evaluated there (`ψ − ω·Δt`), which matters in a turn. Samples whose calibrated field strength
//! is off by more than `norm_tolerance` (metal nearby) are not used. A metal object can also
//! turn the field without changing its strength much (a trailer 4 m away: −8 % strength, 25°
//! heading); the disturbance detector catches that from the *change* of
//! "magnetic heading − filter heading", which the gyro-driven filter heading keeps nearly
//! constant while the robot turns. The 3 SD gate catches the rest.

use core::f64::consts::FRAC_PI_2;

use crate::aid::consistency::AdaptiveNoise;
use crate::aid::{AidRecord, Outcome, Unusable, fuse_scalar, row};
use crate::config::MagConfig;
use crate::ekf::{Ekf, NumericalFault};
use crate::input::MagMeas;
use crate::state::{BPSI, PSI, PX, PY, W, wrap_pi};

/// ENU heading (CCW from east) of a level sensor's body-frame (FRD) field.
pub fn heading_enu(w: [f64; 3], declination_rad: f64) -> f64 {
    let psi_n = libm::atan2(-w[1], w[0]) + declination_rad;
    wrap_pi(FRAC_PI_2 - psi_n)
}

/// A heading available for initialisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingCandidate {
    pub t_ns: i64,
    pub heading_rad: f64,
    pub calibrated: bool,
}

/// Samples of "magnetic − filter heading" kept for the disturbance detector.
const HISTORY: usize = 64;

#[derive(Debug, Clone)]
pub struct MagAid {
    cfg: MagConfig,
    declination_rad: f64,
    window_ns: i64,
    max_disturbed_ns: i64,
    pub record: AidRecord,
    /// (time, magnetic − filter heading) of the recent undisturbed fused-rate samples.
    history: [(i64, f64); HISTORY],
    history_len: usize,
    history_head: usize,
    /// While disturbed: (start time, the difference before the disturbance).
    disturbed: Option<(i64, f64)>,
    /// Disturbance episodes detected.
    pub disturbances: u32,
    n: u32,
    sum_w: [f64; 3],
    t_first_ns: i64,
    sum_dt_ns: i64,
    /// The last heading seen (for initialisation).
    pub candidate: Option<HeadingCandidate>,
    /// Heading noise from the innovations: tilt on uneven ground (see `MagConfig::adaptive`).
    adaptive: AdaptiveNoise,
}

impl MagAid {
    pub fn new(cfg: &MagConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            declination_rad: cfg.declination_deg.to_radians(),
            window_ns: crate::config::s_to_ns(cfg.disturbance_window_s),
            max_disturbed_ns: crate::config::s_to_ns(cfg.disturbance_max_s),
            record: AidRecord::default(),
            history: [(i64::MIN, 0.0); HISTORY],
            history_len: 0,
            history_head: 0,
            disturbed: None,
            disturbances: 0,
            n: 0,
            sum_w: [0.0; 3],
            t_first_ns: 0,
            sum_dt_ns: 0,
            candidate: None,
            adaptive: AdaptiveNoise::new(&cfg.adaptive),
        }
    }

    fn check(&self, m: &MagMeas) -> Result<(), Unusable> {
        if !self.cfg.enabled {
            return Err(Unusable::Disabled);
        }
        if m.overflow {
            return Err(Unusable::Overflow);
        }
        if !m.calibrated {
            return Err(Unusable::Uncalibrated);
        }
        let [x, y, z] = m.field_body;
        let norm = libm::sqrt(x * x + y * y + z * z);
        if !((norm - 1.0).abs() <= self.cfg.norm_tolerance) {
            return Err(Unusable::FieldNorm);
        }
        Ok(())
    }

    /// Before initialisation: remember the heading (an uncalibrated field still gives a
    /// coarse one), fuse nothing.
    pub fn observe_for_init(&mut self, m: &MagMeas, t_ns: i64) {
        let usable = match self.check(m) {
            Ok(()) => true,
            Err(Unusable::Uncalibrated) => true,
            Err(_) => false,
        };
        if usable {
            self.candidate = Some(HeadingCandidate {
                t_ns,
                heading_rad: heading_enu(m.field_body, self.declination_rad),
                calibrated: m.calibrated,
            });
        }
        self.record.unusable(Unusable::NotInitialised, 1);
    }

    /// Processes one sample at filter time `t_ns`; returns the change of [x, y, ψ].
    pub fn process(&mut self, ekf: &mut Ekf, m: &MagMeas, t_ns: i64) -> [f64; 3] {
        if let Err(why) = self.check(m) {
            self.record.unusable(why, 1);
            return [0.0; 3];
        }
        if self.n == 0 {
            self.t_first_ns = t_ns;
            self.sum_dt_ns = 0;
            self.sum_w = [0.0; 3];
        }
        self.n += 1;
        for (s, w) in self.sum_w.iter_mut().zip(m.field_body) {
            *s += w;
        }
        self.sum_dt_ns += t_ns - self.t_first_ns;
        if self.n < self.cfg.decimation {
            return [0.0; 3];
        }
        let n = self.n;
        self.n = 0;
        let nf = f64::from(n);
        let mean_w = [self.sum_w[0] / nf, self.sum_w[1] / nf, self.sum_w[2] / nf];
        let z = heading_enu(mean_w, self.declination_rad);
        // Age of the mean sample time relative to the state.
        let age_s = (t_ns - self.t_first_ns) as f64 * 1e-9 - self.sum_dt_ns as f64 * 1e-9 / nf;
        let psi_then = ekf.x[PSI] - ekf.x[W] * age_s;
        let h = row(&[(PSI, 1.0), (W, -age_s), (BPSI, 1.0)]);
        let predicted = psi_then + ekf.x[BPSI];
        let nu = wrap_pi(z - predicted);
        let r_nominal = self.cfg.heading_noise_rad * self.cfg.heading_noise_rad;
        let r = r_nominal * self.adaptive.factor();
        let s = ekf.innovation_variance(&h, r);
        // Every usable heading feeds the noise estimate, disturbed or not: tilt noise on
        // bumps would otherwise look like a disturbance and never be learnt.
        self.adaptive.add(nu, s - r, r_nominal);
        // The detector compares two headings 2 s apart: its threshold must stay above their
        // noise (√2 σ, 3 SD), up to 4× the configured one.
        let thr = self.cfg.disturbance_threshold_rad;
        let thr = (3.0 * libm::sqrt(2.0 * r)).clamp(thr, 4.0 * thr);
        if self.disturbance(wrap_pi(z - psi_then), t_ns, thr) {
            self.record.unusable(Unusable::Disturbance, n);
            return [0.0; 3];
        }
        let g = self.cfg.gate_sd;
        let ratio = nu * nu / (g * g * s);
        self.record
            .tested(t_ns, [z, 0.0], [r, 0.0], [nu, 0.0], [s, 0.0], ratio);
        if !(ratio <= 1.0) {
            self.record.rejected(t_ns, Outcome::Gate, n);
            return [0.0; 3];
        }
        let before = [ekf.x[PX], ekf.x[PY], ekf.x[PSI]];
        match fuse_scalar(ekf, &h, nu, r, &[]) {
            Ok(()) => self.record.fused(t_ns, n),
            Err(NumericalFault) => self.record.fault(),
        }
        [
            ekf.x[PX] - before[0],
            ekf.x[PY] - before[1],
            wrap_pi(ekf.x[PSI] - before[2]),
        ]
    }
}

impl MagAid {
    /// The factor the innovations put on the nominal heading noise variance.
    pub fn noise_factor(&self) -> f64 {
        self.adaptive.factor()
    }

    fn push_history(&mut self, t_ns: i64, d: f64) {
        self.history[self.history_head] = (t_ns, d);
        self.history_head = (self.history_head + 1) % HISTORY;
        self.history_len = (self.history_len + 1).min(HISTORY);
    }

    /// The oldest recorded difference within the window before `t_ns`.
    fn reference(&self, t_ns: i64) -> Option<f64> {
        let start = (self.history_head + HISTORY - self.history_len) % HISTORY;
        (0..self.history_len)
            .map(|i| self.history[(start + i) % HISTORY])
            .find(|(t, _)| t_ns - t <= self.window_ns)
            .map(|(_, d)| d)
    }

    /// Updates the disturbance detector with the difference `d` = magnetic − filter heading;
    /// true while the magnetometer is disturbed.
    fn disturbance(&mut self, d: f64, t_ns: i64, thr: f64) -> bool {
        if let Some((since, d_before)) = self.disturbed {
            let back = wrap_pi(d - d_before).abs() <= thr;
            if !back && t_ns - since <= self.max_disturbed_ns {
                return true;
            }
            // Over (or given up waiting: the new relationship is accepted).
            self.disturbed = None;
            self.history_len = 0;
            self.push_history(t_ns, d);
            return false;
        }
        if let Some(d_ref) = self.reference(t_ns)
            && wrap_pi(d - d_ref).abs() > thr
        {
            self.disturbed = Some((t_ns, d_ref));
            self.disturbances = self.disturbances.saturating_add(1);
            return true;
        }
        self.push_history(t_ns, d);
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::{Mat9, Vec9};

    /// The calibrated FRD body field of a level robot with ENU heading `psi` (unit horizontal
    /// strength, inclination `inc`), magnetic north `decl` east of true north.
    fn field(psi: f64, decl: f64, inc: f64) -> [f64; 3] {
        // Magnetic north in ENU: azimuth decl clockwise from north.
        let (hn, he) = (
            libm::cos(decl) * libm::cos(inc),
            libm::sin(decl) * libm::cos(inc),
        );
        // Body FRD: x forward = (cos ψ, sin ψ) in EN; y right = (sin ψ, −cos ψ).
        let (s, c) = (libm::sin(psi), libm::cos(psi));
        [he * c + hn * s, he * s - hn * c, libm::sin(inc)]
    }

    #[test]
    fn heading_formula_recovers_enu_heading() {
        let decl = 3.5f64.to_radians();
        for &psi in &[0.0, 0.5, 1.6, -2.0, 3.1] {
            let w = field(psi, decl, 64f64.to_radians());
            let got = heading_enu(w, decl);
            assert!(wrap_pi(got - psi).abs() < 1e-12, "{psi}: {got}");
        }
        // Facing north: ψ_ENU = π/2.
        assert!((heading_enu([1.0, 0.0, 0.0], 0.0) - FRAC_PI_2).abs() < 1e-15);
    }

    #[test]
    fn disturbed_field_strength_is_not_used_and_gate_rejects_outliers() {
        let cfg = MagConfig::default();
        let mut a = MagAid::new(&cfg);
        let mut x = Vec9::zeros();
        x[PSI] = 0.3;
        let mut p = Mat9::identity() * 1e-6;
        p[(BPSI, BPSI)] = 1e-6;
        let mut e = Ekf::new(x, p, 0);
        let inc: f64 = 64f64.to_radians();
        let mut w = field(0.3, 0.0, inc);
        let k = 1.0 / libm::sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
        w.iter_mut().for_each(|v| *v *= k);
        let strong = MagMeas {
            field_body: [w[0] * 1.3, w[1] * 1.3, w[2] * 1.3],
            overflow: false,
            calibrated: true,
        };
        a.process(&mut e, &strong, 0);
        assert_eq!(
            a.record.last_outcome,
            Outcome::Unusable(Unusable::FieldNorm)
        );
        // 40° off with the right strength: the gate.
        let mut off = field(0.3 + 0.7, 0.0, inc);
        let k = 1.0 / libm::sqrt(off.iter().map(|v| v * v).sum::<f64>());
        off.iter_mut().for_each(|v| *v *= k);
        for i in 0..cfg.decimation {
            a.process(
                &mut e,
                &MagMeas {
                    field_body: off,
                    overflow: false,
                    calibrated: true,
                },
                i64::from(i) * 13_333_333,
            );
        }
        assert_eq!(a.record.last_outcome, Outcome::Gate);
        assert_eq!(e.x[PSI], 0.3);
    }

    #[test]
    fn a_field_rotated_by_metal_is_detected_and_released() {
        let cfg = MagConfig::default();
        let mut a = MagAid::new(&cfg);
        let period = 200_000_000i64;
        // 5 s undisturbed, then the difference ramps by 1°/s for 10 s, then back.
        let mut flagged = Vec::new();
        for k in 0..100i64 {
            let t = k * period;
            let ts = t as f64 * 1e-9;
            let ramp = if (5.0..15.0).contains(&ts) {
                (ts - 5.0).to_radians()
            } else {
                0.0
            };
            let d = 0.01 + ramp;
            flagged.push(a.disturbance(d, t, cfg.disturbance_threshold_rad));
        }
        let first = flagged.iter().position(|&f| f).unwrap();
        // 1.5° after the onset at 1°/s, inside the 2 s window: ≈ 1.6 s after 5 s.
        assert!(
            (6..=8).contains(&(first as i64 * period / 1_000_000_000)),
            "{first}"
        );
        assert!(
            flagged[60..74].iter().all(|&f| f),
            "stays disturbed while rotated"
        );
        assert!(!flagged[80], "released when the difference is back");
        assert_eq!(a.disturbances, 1);
        // A slow drift (gyro-bias-like, 0.1°/s) is never a disturbance.
        let mut b = MagAid::new(&cfg);
        let thr = cfg.disturbance_threshold_rad;
        assert!((0..200).all(|k| !b.disturbance(
            (0.1 * k as f64 * 0.2).to_radians(),
            k * period,
            thr
        )));
    }

    #[test]
    fn averaged_heading_in_a_turn_is_referred_to_its_mean_time() {
        let cfg = MagConfig::default();
        let mut a = MagAid::new(&cfg);
        let inc: f64 = 64f64.to_radians();
        let omega = 0.5;
        let dt_ns = 13_333_333i64;
        let n = cfg.decimation as i64;
        let t_end = (n - 1) * dt_ns;
        let psi_end = 1.0;
        let mut x = Vec9::zeros();
        x[PSI] = psi_end;
        x[W] = omega;
        let mut p = Mat9::identity() * 1e-8;
        p[(BPSI, BPSI)] = 1e-2;
        let mut e = Ekf::new(x, p, t_end);
        for i in 0..n {
            let psi = psi_end - omega * (t_end - i * dt_ns) as f64 * 1e-9;
            let w = field(psi, 0.0, inc);
            let k = 1.0 / libm::sqrt(w.iter().map(|v| v * v).sum::<f64>());
            let w = [w[0] * k, w[1] * k, w[2] * k];
            a.process(
                &mut e,
                &MagMeas {
                    field_body: w,
                    overflow: false,
                    calibrated: true,
                },
                i * dt_ns,
            );
        }
        assert_eq!(a.record.last_outcome, Outcome::Fused);
        // Without the mean-time model the innovation would be ω·26.7 ms ≈ 0.013 rad.
        assert!(
            a.record.innovation[0].abs() < 2e-4,
            "{}",
            a.record.innovation[0]
        );
    }
}
