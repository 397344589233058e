//! Warm start: a (re)started filter resumes from a predecessor's delayed-horizon state instead
//! of re-initialising.
//!
//! The state is taken as it was at its own time `t_state_ns`; nothing is assumed about the gap
//! until the first input after it: the filter predicts through the gap with its process model
//! (`P = F P Fᵀ + Q·Δt` on the 4 ms grid), so the covariance grows by exactly the process noise
//! of the time nobody fused anything. Inputs at or before `t_consumed_ns` were already consumed
//! by the predecessor and are refused as late. The aiding sources start over (their hold timers,
//! averages and records are not part of the state), so until a motion source fuses again the
//! output is only "valid" for a short grace period and only if its own σ allows it; poses carry
//! `MODE_WARM_START` during that grace period and until the filter has fused an absolute
//! position of its own.

use crate::config::ConfigInvalid;
use crate::ekf::Ekf;
use crate::state::{Mat9, N, Vec9};
use crate::{Fusion, FusionConfig};

/// A delayed-horizon state to resume from (what the predecessor published).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarmState {
    pub x: [f64; N],
    /// Row-major covariance.
    pub p: [f64; N * N],
    /// The time the state is valid at.
    pub t_state_ns: i64,
    /// Time up to which the predecessor consumed inputs (≥ `t_state_ns`).
    pub t_consumed_ns: i64,
    /// Last fused absolute position (`i64::MIN` if none).
    pub t_last_abs_fix_ns: i64,
    pub yaw_observed: bool,
    /// Initialised from GNSS alone and the heading not known yet.
    pub heading_unknown: bool,
    /// Distance travelled (m) since the last trusted RTK fix, up to output time `t_dr_ns`
    /// (`i64::MIN` if none): the protection level keeps its dead-reckoning allowance, and
    /// counts the gap on top.
    pub dr_dist_m: f64,
    pub t_dr_ns: i64,
    /// An unresolved GNSS disagreement (m, 0 if none) and the output time it was last seen at
    /// (`i64::MIN` if none): the successor goes on withholding `INTEGRITY_OK` and bounding
    /// its protection level by it until `integrity.resolve_s` of trusted fixes settle it.
    pub unresolved_m: f64,
    pub t_unresolved_ns: i64,
}

/// Why a state cannot be resumed from.
#[derive(Debug, Clone, PartialEq)]
pub enum WarmStartRefused {
    Config(ConfigInvalid),
    /// A state or covariance entry is NaN/inf, a variance is not positive, or P is not
    /// symmetric: the filter would refuse it anyway.
    NotAState(&'static str),
}

impl core::fmt::Display for WarmStartRefused {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Config(e) => write!(f, "invalid fusion configuration: {e}"),
            Self::NotAState(why) => write!(f, "not a usable state: {why}"),
        }
    }
}

/// How long after the first step a warm-started output may be valid without a motion source
/// having fused again: one horizon (the first inputs reach the delayed state) plus 0.5 s.
const GRACE_AFTER_HORIZON_NS: i64 = 500_000_000;

/// Input a warm-started filter can take at once on top of its usual window: the sensor
/// streams' history (what was published while no fusion ran, ≤ ~4 s of flow) arrives in one
/// burst and waits in the input buffer for the first step.
pub const CATCH_UP_NS: i64 = 5_000_000_000;

/// Warm-start bookkeeping of a [`Fusion`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct WarmInfo {
    pub t_state_ns: i64,
    /// Until this step time the output may be valid unaided (set at the first step).
    pub grace_until_ns: Option<i64>,
}

impl Fusion {
    /// A filter with `config` resuming from `state` (a warm start). Pure: the same state and
    /// the same inputs give the same poses, so a replay restarts a warm-started process exactly.
    pub fn warm_start(config: FusionConfig, state: &WarmState) -> Result<Self, WarmStartRefused> {
        let mut f = Fusion::new(config).map_err(WarmStartRefused::Config)?;
        if !state.x.iter().chain(state.p.iter()).all(|v| v.is_finite()) {
            return Err(WarmStartRefused::NotAState("non-finite entry"));
        }
        let p = Mat9::from_row_slice(&state.p);
        if (0..N).any(|i| p[(i, i)] <= 0.0) {
            return Err(WarmStartRefused::NotAState("a variance is not positive"));
        }
        if (p - p.transpose()).abs().max() > 1e-9 * p.abs().max() {
            return Err(WarmStartRefused::NotAState("covariance not symmetric"));
        }
        if state.t_consumed_ns < state.t_state_ns || state.t_state_ns == i64::MIN {
            return Err(WarmStartRefused::NotAState(
                "state time after its consumed time",
            ));
        }
        if !(state.dr_dist_m.is_finite() && state.dr_dist_m >= 0.0) {
            return Err(WarmStartRefused::NotAState(
                "dead-reckoning distance not finite and ≥ 0",
            ));
        }
        if !(state.unresolved_m.is_finite() && state.unresolved_m >= 0.0) {
            return Err(WarmStartRefused::NotAState(
                "unresolved GNSS disagreement not finite and ≥ 0",
            ));
        }
        let mut ekf = Ekf::new(Vec9::from_column_slice(&state.x), p, state.t_state_ns);
        if ekf.condition().is_err() {
            return Err(WarmStartRefused::NotAState("covariance out of its limits"));
        }
        // Room for the gap's inputs (allocated here, once, like the usual buffer).
        f.buffer = crate::buffer::InputBuffer::with_capacity(
            crate::buffer::InputBuffer::capacity_for(f.horizon_ns + f.max_future_ns + CATCH_UP_NS),
        );
        let d = &mut f.filter;
        d.ekf = ekf;
        d.initialised = true;
        d.yaw_observed = state.yaw_observed;
        d.heading_unknown = state.heading_unknown;
        d.t_consumed_ns = state.t_consumed_ns;
        d.t_last_abs_fix_ns = state.t_last_abs_fix_ns;
        // Already initialised: the first step must not clear the predictor as for a new fix.
        f.was_initialised = true;
        // The protection level goes on from the predecessor's distance since the last trusted
        // fix; the first output adds the distance over the gap (from its last output time).
        f.pl_dr_dist_m = state.dr_dist_m;
        f.pl_t_prev_ns = if state.t_dr_ns == i64::MIN {
            state.t_state_ns
        } else {
            state.t_dr_ns
        };
        // An unresolved disagreement is not forgotten by a restart.
        f.pl_unresolved_m = state.unresolved_m;
        f.pl_unresolved_t_ns = state.t_unresolved_ns;
        f.warm = Some(WarmInfo {
            t_state_ns: state.t_state_ns,
            grace_until_ns: None,
        });
        Ok(f)
    }

    /// The delayed-horizon state to publish for a successor's warm start (`None` before
    /// initialisation).
    pub fn warm_state(&self) -> Option<WarmState> {
        let d = &self.filter;
        d.initialised.then(|| {
            let mut x = [0.0; N];
            x.copy_from_slice(d.ekf.x.as_slice());
            let mut p = [0.0; N * N];
            // nalgebra is column-major; the wire format is row-major (symmetric anyway).
            for r in 0..N {
                for c in 0..N {
                    p[r * N + c] = d.ekf.p[(r, c)];
                }
            }
            WarmState {
                x,
                p,
                t_state_ns: d.ekf.t_ns,
                t_consumed_ns: d.t_consumed_ns,
                t_last_abs_fix_ns: d.t_last_abs_fix_ns,
                yaw_observed: d.yaw_observed,
                heading_unknown: d.heading_unknown,
                dr_dist_m: self.pl_dr_dist_m,
                t_dr_ns: self.pl_t_prev_ns,
                unresolved_m: self.pl_unresolved_m,
                t_unresolved_ns: self.pl_unresolved_t_ns,
            }
        })
    }

    /// True if this filter was warm-started and has not fused an absolute position since.
    pub fn is_warm_started(&self) -> bool {
        self.warm
            .is_some_and(|w| self.filter.t_last_abs_fix_ns <= w.t_state_ns)
    }

    /// At a step: opens the grace window on the first one; true while an unaided output may
    /// still be valid.
    pub(crate) fn warm_grace(&mut self, t_now_ns: i64) -> bool {
        let horizon = self.horizon_ns;
        match &mut self.warm {
            Some(w) => {
                let until = *w
                    .grace_until_ns
                    .get_or_insert(t_now_ns.saturating_add(horizon + GRACE_AFTER_HORIZON_NS));
                t_now_ns <= until
            }
            None => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Trigger;
    use crate::input::{FlowMeas, Measurement, MeasurementKind};

    fn state() -> WarmState {
        let mut p = [0.0; N * N];
        for i in 0..N {
            p[i * N + i] = 1e-4;
        }
        let mut x = [0.0; N];
        x[0] = 10.0;
        x[1] = -3.0;
        x[3] = 0.5; // 0.5 m/s east
        x[6] = 1.0;
        x[7] = 1.0;
        WarmState {
            x,
            p,
            t_state_ns: 10_000_000_000,
            t_consumed_ns: 10_001_000_000,
            t_last_abs_fix_ns: 9_900_000_000,
            yaw_observed: true,
            heading_unknown: false,
            dr_dist_m: 1.5,
            t_dr_ns: 10_150_000_000,
            unresolved_m: 0.0,
            t_unresolved_ns: i64::MIN,
        }
    }

    fn flow(t: i64, seq: u64) -> Measurement {
        Measurement {
            t_meas_ns: t,
            generation: 0,
            seq,
            kind: MeasurementKind::Flow(FlowMeas {
                velocity_body_mps: [0.5, 0.0],
                yaw_rate_rps: 0.0,
                quality: 200,
                ground_distance_m: 0.3,
                integration_s: 0.004,
                stale: false,
                sonar_invalid: false,
                bad_interval: false,
            }),
        }
    }

    #[test]
    fn an_unresolved_gnss_disagreement_survives_a_warm_start() {
        // The predecessor was killed 2 s after a trusted fix moved it 60 cm: the successor
        // must neither vouch for its poses nor state a protection level below the move.
        let mut s = state();
        s.unresolved_m = 0.60;
        s.t_unresolved_ns = s.t_dr_ns;
        let mut a = Fusion::warm_start(FusionConfig::default(), &s).unwrap();
        assert_eq!(a.warm_state().unwrap(), s, "the state round-trips");
        let t0 = s.t_state_ns + 300_000_000;
        for k in 0..200 {
            a.push(&flow(t0 + k * 4_000_000, 1 + k as u64)).unwrap();
        }
        let out = a.step(t0 + 100 * 4_000_000, Trigger::Flow);
        assert!(out.is_valid(), "{:?}", out.status);
        assert_eq!(
            out.status.flags & crate::flags::INTEGRITY_OK,
            0,
            "vouched for"
        );
        assert!(out.hpl_m >= 0.60, "hpl {} m", out.hpl_m);
        // Without the disagreement the same start vouches for its pose.
        let mut b = Fusion::warm_start(FusionConfig::default(), &state()).unwrap();
        for k in 0..200 {
            b.push(&flow(t0 + k * 4_000_000, 1 + k as u64)).unwrap();
        }
        let out = b.step(t0 + 100 * 4_000_000, Trigger::Flow);
        assert_ne!(
            out.status.flags & crate::flags::INTEGRITY_OK,
            0,
            "{:?}",
            out.status
        );
        assert!(out.hpl_m < 0.60, "hpl {} m", out.hpl_m);
        // A non-finite disagreement is not a state.
        s.unresolved_m = f64::NAN;
        assert!(Fusion::warm_start(FusionConfig::default(), &s).is_err());
    }

    #[test]
    fn a_warm_start_resumes_the_state_inflates_it_over_the_gap_and_is_pure() {
        let s = state();
        let mut a = Fusion::warm_start(FusionConfig::default(), &s).unwrap();
        assert_eq!(a.warm_state().unwrap(), s, "the state round-trips");
        // Inputs consumed by the predecessor are late; newer ones are taken.
        assert!(a.push(&flow(s.t_consumed_ns, 0)).is_err());
        let t0 = s.t_state_ns + 300_000_000; // 0.3 s gap
        for k in 0..200 {
            a.push(&flow(t0 + k * 4_000_000, 1 + k as u64)).unwrap();
        }
        let mut b = a.clone();
        let out = a.step(t0 + 100 * 4_000_000, Trigger::Flow);
        assert!(out.is_valid(), "{:?}", out.status);
        assert_ne!(out.status.flags & crate::flags::MODE_WARM_START, 0);
        // Moved on from x = 10 at 0.5 m/s over ~0.5 s; covariance grew by the gap's noise.
        assert!(out.x_m > 10.1 && out.x_m < 10.4, "{}", out.x_m);
        assert!(out.cov[0] > 1e-4);
        // Pure: the same state and inputs give the same output, bit for bit.
        let out_b = b.step(t0 + 100 * 4_000_000, Trigger::Flow);
        assert_eq!(out.x_m.to_bits(), out_b.x_m.to_bits());
        assert_eq!(out.cov, out_b.cov);
    }

    #[test]
    fn a_state_that_is_not_one_is_refused_with_the_reason() {
        let mut s = state();
        s.p[0] = f64::NAN;
        assert!(matches!(
            Fusion::warm_start(FusionConfig::default(), &s),
            Err(WarmStartRefused::NotAState("non-finite entry"))
        ));
        let mut s = state();
        s.p[1] = 0.5;
        assert!(Fusion::warm_start(FusionConfig::default(), &s).is_err());
        let mut s = state();
        s.t_consumed_ns = s.t_state_ns - 1;
        assert!(Fusion::warm_start(FusionConfig::default(), &s).is_err());
    }
}
