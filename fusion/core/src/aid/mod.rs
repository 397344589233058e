//! Aiding sources, one file each (the PX4 EKF2 `aid_sources/` layout): measurement model,
//! gate, checks and the per-source status record.
//!
//! Every aid fuses through [`crate::ekf::Ekf::scalar_update`]; a vector measurement is gated
//! as a whole on the prior, then fused as sequential scalars with the model re-evaluated in
//! between (exact for the linear parts, PX4's treatment of flow Y for the rest).

pub mod consistency;
pub mod flow;
pub mod gnss;
pub mod mag;
pub mod wheel;

use crate::ekf::{Ekf, NumericalFault};
use crate::state::{Vec9, ns_to_s};

/// Why a measurement was not fused although it was valid input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unusable {
    /// The source is disabled in the configuration.
    Disabled,
    /// The filter has no position and heading yet.
    NotInitialised,
    /// GNSS: no 3-D fix, or gnssFixOK clear.
    NoFix,
    /// GNSS: satellites, PDOP or hAcc / sAcc outside the configured limits.
    QualityChecks,
    /// No longer produced (degraded GNSS is now fused with bias-inflated noise whenever it
    /// agrees); kept so that every other reason keeps its index.
    NotNeeded,
    /// Flow: quality below the minimum (bad light, no texture).
    LowQuality,
    /// Flow: nothing integrated (frame count 0).
    Stale,
    /// Flow: sonar reading invalid or outside the sanity bounds.
    Sonar,
    /// Flow: integration window outside the tolerance around the nominal interval.
    Interval,
    /// Flow: line-of-sight rate beyond what the sensor measures; gyro: beyond its range.
    TooFast,
    /// Mag: an axis overflowed.
    Overflow,
    /// Mag: no calibration loaded.
    Uncalibrated,
    /// Mag: calibrated field strength outside the tolerance (disturbance).
    FieldNorm,
    /// Mag: the field direction moved against the filter heading (a nearby metal object).
    Disturbance,
    /// Wheel: the first edge has no interval.
    FirstEdge,
    /// Wheel: the edge interval (or heartbeat bound) carries no current speed information.
    NoSpeedInformation,
}

impl Unusable {
    pub const COUNT: usize = 16;

    pub const ALL: [Unusable; Self::COUNT] = [
        Self::Disabled,
        Self::NotInitialised,
        Self::NoFix,
        Self::QualityChecks,
        Self::NotNeeded,
        Self::LowQuality,
        Self::Stale,
        Self::Sonar,
        Self::Interval,
        Self::TooFast,
        Self::Overflow,
        Self::Uncalibrated,
        Self::FieldNorm,
        Self::Disturbance,
        Self::FirstEdge,
        Self::NoSpeedInformation,
    ];

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Disabled => "disabled",
            Self::NotInitialised => "not_initialised",
            Self::NoFix => "no_fix",
            Self::QualityChecks => "quality_checks",
            Self::NotNeeded => "not_needed",
            Self::LowQuality => "low_quality",
            Self::Stale => "stale",
            Self::Sonar => "sonar",
            Self::Interval => "interval",
            Self::TooFast => "too_fast",
            Self::Overflow => "overflow",
            Self::Uncalibrated => "uncalibrated",
            Self::FieldNorm => "field_norm",
            Self::Disturbance => "disturbance",
            Self::FirstEdge => "first_edge",
            Self::NoSpeedInformation => "no_speed_information",
        }
    }
}

/// The last thing that happened to a source.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Outcome {
    #[default]
    None,
    Fused,
    /// Innovation gate.
    Gate,
    /// GNSS physical-plausibility bound.
    Plausibility,
    /// Wheel slip ratio against the flow / GNSS speed.
    Slip,
    /// The source disagrees with the others and is isolated (`aid::consistency`).
    Isolated,
    Unusable(Unusable),
    /// The update was refused by the covariance checks.
    Fault,
}

/// Per-source status record (PX4 `estimator_aid_source*`): the last test and its history.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AidRecord {
    pub observation: [f64; 2],
    pub observation_variance: [f64; 2],
    pub innovation: [f64; 2],
    pub innovation_variance: [f64; 2],
    /// NIS / gate of the last test: > 1 means rejected (MAVLink ESTIMATOR_STATUS convention).
    pub test_ratio: f64,
    /// `test_ratio` low-pass filtered with τ = 0.5 s, clipped at 4 (PX4).
    pub test_ratio_filtered: f64,
    pub last_outcome: Outcome,
    /// Measurement time of the last fusion / of the last test (`i64::MIN` if none).
    pub t_last_fuse_ns: i64,
    pub t_last_test_ns: i64,
    /// Measurement time of the first rejection of the current run of rejections.
    pub t_rejecting_since_ns: i64,
    pub consecutive_rejections: u32,
    /// Samples fused, rejected by a gate / plausibility / slip, and not usable.
    pub fused: u32,
    pub rejected: u32,
    pub unusable: u32,
    /// `unusable` broken down by [`Unusable::index`].
    pub unusable_by_reason: [u32; Unusable::COUNT],
    pub faults: u32,
}

impl Default for AidRecord {
    fn default() -> Self {
        Self {
            observation: [0.0; 2],
            observation_variance: [0.0; 2],
            innovation: [0.0; 2],
            innovation_variance: [0.0; 2],
            test_ratio: 0.0,
            test_ratio_filtered: 0.0,
            last_outcome: Outcome::None,
            t_last_fuse_ns: i64::MIN,
            t_last_test_ns: i64::MIN,
            t_rejecting_since_ns: i64::MIN,
            consecutive_rejections: 0,
            fused: 0,
            rejected: 0,
            unusable: 0,
            unusable_by_reason: [0; Unusable::COUNT],
            faults: 0,
        }
    }
}

impl AidRecord {
    /// Records a gate test (before the decision).
    pub(crate) fn tested(
        &mut self,
        t_ns: i64,
        observation: [f64; 2],
        observation_variance: [f64; 2],
        innovation: [f64; 2],
        innovation_variance: [f64; 2],
        test_ratio: f64,
    ) {
        self.observation = observation;
        self.observation_variance = observation_variance;
        self.innovation = innovation;
        self.innovation_variance = innovation_variance;
        self.test_ratio = test_ratio;
        let dt = if self.t_last_test_ns == i64::MIN {
            1.0
        } else {
            ns_to_s(t_ns - self.t_last_test_ns).clamp(0.0, 1.0)
        };
        let alpha = 1.0 - libm::exp(-dt / 0.5);
        let r = if test_ratio.is_finite() {
            test_ratio.min(4.0)
        } else {
            4.0
        };
        self.test_ratio_filtered += alpha * (r - self.test_ratio_filtered);
        self.t_last_test_ns = t_ns;
    }

    pub(crate) fn fused(&mut self, t_ns: i64, n: u32) {
        self.last_outcome = Outcome::Fused;
        self.t_last_fuse_ns = t_ns;
        self.consecutive_rejections = 0;
        self.t_rejecting_since_ns = i64::MIN;
        self.fused = self.fused.saturating_add(n);
    }

    pub(crate) fn rejected(&mut self, t_ns: i64, why: Outcome, n: u32) {
        self.last_outcome = why;
        if self.consecutive_rejections == 0 {
            self.t_rejecting_since_ns = t_ns;
        }
        self.consecutive_rejections = self.consecutive_rejections.saturating_add(1);
        self.rejected = self.rejected.saturating_add(n);
    }

    pub(crate) fn unusable(&mut self, why: Unusable, n: u32) {
        self.last_outcome = Outcome::Unusable(why);
        self.unusable = self.unusable.saturating_add(n);
        let r = &mut self.unusable_by_reason[why.index()];
        *r = r.saturating_add(n);
    }

    pub(crate) fn fault(&mut self) {
        self.last_outcome = Outcome::Fault;
        self.faults = self.faults.saturating_add(1);
    }

    /// Fused within `timeout_ns` before `t_ns`.
    pub fn contributing(&self, t_ns: i64, timeout_ns: i64) -> bool {
        self.t_last_fuse_ns != i64::MIN && t_ns.saturating_sub(self.t_last_fuse_ns) <= timeout_ns
    }
}

/// A scalar measurement row: `h(x)`'s gradient.
pub(crate) fn row(entries: &[(usize, f64)]) -> Vec9 {
    let mut h = Vec9::zeros();
    for &(i, v) in entries {
        h[i] = v;
    }
    h
}

/// Fuses one scalar (the `consider` states get no gain) and applies the covariance checks;
/// a fault is reported, never a panic.
pub(crate) fn fuse_scalar(
    ekf: &mut Ekf,
    h: &Vec9,
    nu: f64,
    r: f64,
    consider: &[usize],
) -> Result<(), NumericalFault> {
    ekf.scalar_update_consider(h, nu, r, consider)?;
    ekf.condition()
}

/// 2×2 NIS νᵀ S⁻¹ ν for S = [[a, b], [b, d]]; infinite if S is not positive definite.
pub(crate) fn nis2(nu: [f64; 2], a: f64, b: f64, d: f64) -> f64 {
    let det = a * d - b * b;
    if !(det > 0.0 && a > 0.0) {
        return f64::INFINITY;
    }
    (d * nu[0] * nu[0] - 2.0 * b * nu[0] * nu[1] + a * nu[1] * nu[1]) / det
}

/// Innovation covariance entries of two rows: (h₁ P h₁ᵀ + r₁, h₁ P h₂ᵀ, h₂ P h₂ᵀ + r₂).
pub(crate) fn innovation_cov2(
    ekf: &Ekf,
    h1: &Vec9,
    h2: &Vec9,
    r1: f64,
    r2: f64,
) -> (f64, f64, f64) {
    let p1 = crate::ekf::mat_vec(&ekf.p, h1);
    let p2 = crate::ekf::mat_vec(&ekf.p, h2);
    (
        crate::ekf::dot(h1, &p1) + r1,
        crate::ekf::dot(h2, &p1),
        crate::ekf::dot(h2, &p2) + r2,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_unusable_reason_has_its_own_slot() {
        for (i, u) in Unusable::ALL.iter().enumerate() {
            assert_eq!(u.index(), i);
        }
        let mut r = AidRecord::default();
        r.unusable(Unusable::Interval, 3);
        r.unusable(Unusable::Stale, 1);
        assert_eq!(r.unusable, 4);
        assert_eq!(r.unusable_by_reason[Unusable::Interval.index()], 3);
    }

    #[test]
    fn nis_of_identity_is_the_squared_norm() {
        assert!((nis2([3.0, 4.0], 1.0, 0.0, 1.0) - 25.0).abs() < 1e-12);
        assert!(nis2([1.0, 0.0], 1.0, 1.0, 1.0).is_infinite());
    }

    #[test]
    fn filtered_ratio_follows_with_half_second_constant() {
        let mut r = AidRecord::default();
        r.tested(0, [0.0; 2], [0.0; 2], [0.0; 2], [0.0; 2], 0.0);
        r.tested(500_000_000, [0.0; 2], [0.0; 2], [0.0; 2], [0.0; 2], 10.0);
        // Clipped at 4, one time constant: 4·(1 − e⁻¹).
        assert!((r.test_ratio_filtered - 4.0 * (1.0 - (-1.0f64).exp())).abs() < 1e-12);
        r.rejected(7, Outcome::Gate, 1);
        r.rejected(9, Outcome::Gate, 1);
        assert_eq!((r.consecutive_rejections, r.t_rejecting_since_ns), (2, 7));
        r.fused(11, 5);
        assert_eq!((r.consecutive_rejections, r.fused), (0, 5));
        assert!(r.contributing(11 + 1000, 1000));
        assert!(!r.contributing(11 + 1001, 1000));
    }
}
