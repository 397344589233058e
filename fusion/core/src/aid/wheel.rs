//! Hall wheel odometer: wheel surface speed `h = k_w·|v − ω·y_wheel|`.
//!
//! * The producer times single edges, so the speed is an average over one edge interval; it
//!   is attributed to the interval's midpoint (done when it is buffered, see `Fusion::push`).
//!   Quantisation of a *timed* edge is the edge-time jitter (µs): negligible; the noise model
//!   `σ = base + per_speed·|v|` covers magnet-spacing, duty-cycle and vibration errors.
//! * Slip: the ratio `|v_wheel/k_w − v_ref| / max(|v_ref|, min)` against the last fused flow
//!   (or GNSS) speed inflates the noise above `slip_inflate_ratio` and rejects above
//!   `slip_reject_ratio`; then the χ²₁ gate.
//! * Heartbeats ("no edge for a while: speed ≤ bound") say the wheel is slow or stopped: fused
//!   as a speed uniform in [0, bound] while the bound is tight.
//! * Hall pulses carry no direction: the model uses |·|.

use crate::aid::consistency::AdaptiveNoise;
use crate::aid::{AidRecord, Outcome, Unusable, fuse_scalar, row};
use crate::config::WheelConfig;
use crate::ekf::{Ekf, NumericalFault};
use crate::input::WheelMeas;
use crate::state::{KW, PSI, PX, PY, V, W, wrap_pi};

#[derive(Debug, Clone)]
pub struct WheelAid {
    cfg: WheelConfig,
    pub record: AidRecord,
    /// Slip rejections (a subset of `record.rejected`).
    pub slip_rejections: u32,
    /// The reference-point speed this wheel reads (time, m/s, variance), fused or not: the
    /// consistency monitor's wheel witness.
    pub witness: Option<(i64, f64, f64)>,
    /// Set by the consistency monitor: the wheel disagrees with the others, not fused.
    pub isolated: bool,
    /// Extra variance while the sources conflict (m²/s²). The slip test stays: with two
    /// sources that disagree and no third, the flow (which reads the ground, not the wheel's
    /// grip) stays the reference, and the conflict inflation keeps the speed honest.
    pub extra_var: f64,
    adaptive: AdaptiveNoise,
}

impl WheelAid {
    pub fn new(cfg: &WheelConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            record: AidRecord::default(),
            slip_rejections: 0,
            witness: None,
            isolated: false,
            extra_var: 0.0,
            adaptive: AdaptiveNoise::new(&cfg.adaptive),
        }
    }

    /// Processes one report at filter time `t_ns`. `speed_ref` is an independent speed of the
    /// reference point (flow or GNSS), if a recent one exists. Returns the change of [x, y, ψ].
    pub fn process(
        &mut self,
        ekf: &mut Ekf,
        m: &WheelMeas,
        t_ns: i64,
        speed_ref: Option<f64>,
        scale_observable: bool,
    ) -> [f64; 3] {
        if !self.cfg.enabled {
            self.record.unusable(Unusable::Disabled, 1);
            return [0.0; 3];
        }
        let (z, mut r, heartbeat) = if m.upper_bound {
            let bound = m.speed_mps;
            if !(bound <= self.cfg.heartbeat_max_bound_mps) {
                self.record.unusable(Unusable::NoSpeedInformation, 1);
                return [0.0; 3];
            }
            let floor = 0.1 * self.cfg.noise_base_mps;
            (0.5 * bound, bound * bound / 12.0 + floor * floor, true)
        } else {
            if m.interval_s <= 0.0 {
                self.record.unusable(Unusable::FirstEdge, 1);
                return [0.0; 3];
            }
            if m.interval_s > self.cfg.max_interval_s {
                self.record.unusable(Unusable::NoSpeedInformation, 1);
                return [0.0; 3];
            }
            let sigma = self.cfg.noise_base_mps + self.cfg.noise_per_speed * m.speed_mps.abs();
            (m.speed_mps, sigma * sigma, false)
        };
        let y = self.cfg.lateral_m;
        let (v, w, k) = (ekf.x[V], ekf.x[W], ekf.x[KW]);
        // The wheel's own reading of the reference-point speed (forward motion assumed:
        // Hall pulses carry no direction).
        let scale_sd = libm::sqrt(ekf.p[(KW, KW)].max(0.0)) / k;
        let speed = z / k + w * y;
        // The mean over the edge interval refers to the interval's middle: dated there, the
        // monitor's acceleration allowance covers the lag while the robot speeds up. A
        // heartbeat (no edge for a while) is only an upper bound, no witness: compared as a
        // reading it disagrees with every source while the robot drives off.
        self.witness = (!heartbeat).then_some((
            t_ns - crate::config::s_to_ns(0.5 * m.interval_s),
            speed,
            r / (k * k) + (speed * scale_sd) * (speed * scale_sd),
        ));
        let r_nominal = r;
        if !heartbeat {
            r = r * self.adaptive.factor() + self.extra_var;
        }
        let vw = v - w * y;
        // Pulses carry no direction: the wheel reads forward unless the filter is sure the
        // robot reverses. Taking the sign of an uncertain estimate near zero (a frozen flow
        // sensor dragged the speed to 0) lets the wheel push the speed to −|v| and hold it
        // there, a mirror solution no gate catches.
        let var_vw = ekf.p[(V, V)] - 2.0 * y * ekf.p[(V, W)] + y * y * ekf.p[(W, W)];
        let reversing = vw < 0.0 && vw * vw > 9.0 * var_vw.max(0.0);
        let sgn = if reversing { -1.0 } else { 1.0 };
        let h = row(&[(V, sgn * k), (W, -sgn * k * y), (KW, sgn * vw)]);
        let nu = z - sgn * k * vw;
        if self.isolated {
            let s = ekf.innovation_variance(&h, r);
            self.record
                .tested(t_ns, [z, 0.0], [r, 0.0], [nu, 0.0], [s, 0.0], f64::INFINITY);
            self.record.rejected(t_ns, Outcome::Isolated, 1);
            return [0.0; 3];
        }
        if !heartbeat && let Some(v_ref) = speed_ref {
            let v_ref_w = (v_ref - w * y).abs();
            let slip = (z / k - v_ref_w).abs() / v_ref_w.max(self.cfg.slip_min_ref_speed_mps);
            if slip > self.cfg.slip_reject_ratio {
                self.record.tested(
                    t_ns,
                    [z, slip],
                    [r, 0.0],
                    [nu, 0.0],
                    [0.0, 0.0],
                    f64::INFINITY,
                );
                self.record.rejected(t_ns, Outcome::Slip, 1);
                self.slip_rejections = self.slip_rejections.saturating_add(1);
                return [0.0; 3];
            }
            if slip > self.cfg.slip_inflate_ratio {
                r *= self.cfg.slip_inflate_factor;
            }
        }
        let s = ekf.innovation_variance(&h, r);
        if !heartbeat {
            self.adaptive.add(nu, s - r, r_nominal);
        }
        let ratio = nu * nu / (self.cfg.gate_nis * s);
        self.record
            .tested(t_ns, [z, 0.0], [r, 0.0], [nu, 0.0], [s, 0.0], ratio);
        if !(ratio <= 1.0) {
            self.record.rejected(t_ns, Outcome::Gate, 1);
            return [0.0; 3];
        }
        let before = [ekf.x[PX], ekf.x[PY], ekf.x[PSI]];
        // As for the flow scale: without an independent speed, k_w is a consider state.
        let consider: &[usize] = if scale_observable { &[] } else { &[KW, PX, PY] };
        match fuse_scalar(ekf, &h, nu, r, consider) {
            Ok(()) => self.record.fused(t_ns, 1),
            Err(NumericalFault) => self.record.fault(),
        }
        [
            ekf.x[PX] - before[0],
            ekf.x[PY] - before[1],
            wrap_pi(ekf.x[PSI] - before[2]),
        ]
    }
}

impl WheelAid {
    /// The factor the innovations put on the nominal speed noise variance.
    pub fn noise_factor(&self) -> f64 {
        self.adaptive.factor()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::{Mat9, Vec9};

    fn ekf(v: f64) -> Ekf {
        let mut x = Vec9::zeros();
        x[V] = v;
        x[KW] = 1.0;
        let mut p = Mat9::identity() * 1e-6;
        p[(V, V)] = 1e-3;
        p[(KW, KW)] = 1e-4;
        Ekf::new(x, p, 0)
    }

    fn edge(speed: f64) -> WheelMeas {
        WheelMeas {
            speed_mps: speed,
            interval_s: 0.078 / speed.max(1e-3),
            upper_bound: false,
            metres_per_edge: 0.078,
        }
    }

    #[test]
    fn an_uncertain_speed_near_zero_is_pulled_forward_not_mirrored() {
        // A frozen flow sensor dragged the speed to −1 cm/s, then a conflict inflated its σ to
        // 0.5 m/s, while the wheel reads 0.5 m/s: pulses carry no direction, and the robot is
        // not known to reverse.
        let mut a = WheelAid::new(&WheelConfig::default());
        let mut e = ekf(-0.01);
        e.p[(V, V)] = 0.25;
        a.process(&mut e, &edge(0.5), 0, None, true);
        assert!(e.x[V] > 0.1, "mirrored to {}", e.x[V]);
        // Known to reverse (−0.5 ± 0.03 m/s): the reading is a backward speed.
        let mut a = WheelAid::new(&WheelConfig::default());
        let mut e = ekf(-0.5);
        e.p[(V, V)] = 0.03 * 0.03;
        a.process(&mut e, &edge(0.45), 0, None, true);
        assert!(e.x[V] < -0.4, "flipped to {}", e.x[V]);
    }

    #[test]
    fn slip_against_the_flow_speed_is_rejected_and_counted() {
        let mut a = WheelAid::new(&WheelConfig::default());
        let mut e = ekf(0.8);
        a.process(&mut e, &edge(0.8 * 1.2), 0, Some(0.8), true);
        assert_eq!(a.record.last_outcome, Outcome::Slip);
        assert_eq!((a.slip_rejections, a.record.rejected), (1, 1));
        assert_eq!(e.x[V], 0.8);
        // 2 % is scale, not slip: fused.
        a.process(&mut e, &edge(0.8 * 1.02), 1, Some(0.8), true);
        assert_eq!(a.record.last_outcome, Outcome::Fused);
    }

    #[test]
    fn without_a_reference_the_gate_still_catches_gross_slip() {
        let mut a = WheelAid::new(&WheelConfig::default());
        let mut e = ekf(0.8);
        e.p[(V, V)] = 1e-5;
        a.process(&mut e, &edge(1.2), 0, None, true);
        assert_eq!(a.record.last_outcome, Outcome::Gate);
    }

    #[test]
    fn heartbeats_pull_a_standing_robot_to_zero_speed() {
        let mut a = WheelAid::new(&WheelConfig::default());
        let mut e = ekf(0.05);
        e.p[(V, V)] = 0.01;
        let hb = WheelMeas {
            speed_mps: 0.01,
            interval_s: 0.0,
            upper_bound: true,
            metres_per_edge: 0.078,
        };
        for i in 0..20 {
            a.process(&mut e, &hb, i, Some(0.3), true);
        }
        assert!(e.x[V].abs() < 0.01, "{}", e.x[V]);
        let loose = WheelMeas {
            speed_mps: 0.5,
            ..hb
        };
        a.process(&mut e, &loose, 21, None, true);
        assert_eq!(
            a.record.last_outcome,
            Outcome::Unusable(Unusable::NoSpeedInformation)
        );
        let first = WheelMeas {
            interval_s: 0.0,
            upper_bound: false,
            ..hb
        };
        a.process(&mut e, &first, 22, None, true);
        assert_eq!(
            a.record.last_outcome,
            Outcome::Unusable(Unusable::FirstEdge)
        );
    }

    #[test]
    fn a_side_wheel_sees_the_yaw_rate() {
        let cfg = WheelConfig {
            lateral_m: 0.4,
            ..WheelConfig::default()
        };
        let mut a = WheelAid::new(&cfg);
        let mut e = ekf(0.5);
        e.x[W] = 0.5; // left wheel is slower: 0.5 − 0.5·0.4 = 0.3
        a.process(&mut e, &edge(0.3), 0, Some(0.5), true);
        assert_eq!(a.record.last_outcome, Outcome::Fused);
        assert!(a.record.innovation[0].abs() < 1e-12);
    }
}
