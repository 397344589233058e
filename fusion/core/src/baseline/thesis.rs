//! The study's 1-D `[position, velocity]` Kalman filters (constant-velocity model).
//!
//! * `thesis-kf1`: Q = diag(0.001, 0), R = diag(0.2, 0.00005)
//! * `thesis-kf2`: Q = diag(0.05, 0),  R = diag(0.5, 0.5)
//! * `thesis-test3` ("velocity model"): Q = 0.001·I, R = 0.2·I
//!
//! R is diag(σ²_GNSS position, σ²_flow velocity). Q is added once per prediction step (the
//! study's fixed-rate loop), and the filter predicts to every measurement time and updates
//! with whichever measurement is there, Joseph form: the same arithmetic as `adskalman`
//! (checked against it in the tests), so the baseline is the textbook filter with the
//! study's numbers, nothing more.

use nalgebra::{SMatrix, SVector};

pub type V2 = SVector<f64, 2>;
pub type M2 = SMatrix<f64, 2, 2>;

/// One of the study's three published settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ThesisFilter {
    Kf1,
    Kf2,
    Test3,
}

impl ThesisFilter {
    pub const ALL: [ThesisFilter; 3] = [Self::Kf1, Self::Kf2, Self::Test3];

    pub fn name(self) -> &'static str {
        match self {
            Self::Kf1 => "thesis-kf1",
            Self::Kf2 => "thesis-kf2",
            Self::Test3 => "thesis-test3",
        }
    }

    /// (Q diagonal per step, R diagonal [position, velocity]).
    pub fn noise(self) -> ([f64; 2], [f64; 2]) {
        match self {
            Self::Kf1 => ([0.001, 0.0], [0.2, 0.00005]),
            Self::Kf2 => ([0.05, 0.0], [0.5, 0.5]),
            Self::Test3 => ([0.001, 0.001], [0.2, 0.2]),
        }
    }
}

/// A linear constant-velocity filter along a line.
#[derive(Debug, Clone, PartialEq)]
pub struct LineKf {
    pub x: V2,
    pub p: M2,
    q: M2,
    r: [f64; 2],
    pub t_ns: i64,
}

impl LineKf {
    /// Starts at `position` with zero velocity and covariance `p0`.
    pub fn new(kind: ThesisFilter, position: f64, p0: M2, t_ns: i64) -> Self {
        let (q, r) = kind.noise();
        Self {
            x: V2::new(position, 0.0),
            p: p0,
            q: M2::new(q[0], 0.0, 0.0, q[1]),
            r,
            t_ns,
        }
    }

    /// Starts at `position` with zero velocity and variances [position, velocity].
    pub fn with_variances(kind: ThesisFilter, position: f64, var: [f64; 2], t_ns: i64) -> Self {
        Self::new(kind, position, M2::new(var[0], 0.0, 0.0, var[1]), t_ns)
    }

    /// `x ← F x`, `P ← F P Fᵀ + Q` with F = [[1, dt], [0, 1]].
    pub fn predict_to(&mut self, t_ns: i64) {
        if t_ns <= self.t_ns {
            return;
        }
        let dt = (t_ns - self.t_ns) as f64 * 1e-9;
        let f = M2::new(1.0, dt, 0.0, 1.0);
        self.x = f * self.x;
        self.p = f * self.p * f.transpose() + self.q;
        self.t_ns = t_ns;
    }

    fn update(&mut self, h: SMatrix<f64, 1, 2>, z: f64, r: f64) {
        let s = (h * self.p * h.transpose())[(0, 0)] + r;
        let k = self.p * h.transpose() / s;
        let nu = z - (h * self.x)[(0, 0)];
        self.x += k * nu;
        let a = M2::identity() - k * h;
        self.p = a * self.p * a.transpose() + k * r * k.transpose();
    }

    /// Fuses a GNSS position along the line.
    pub fn update_position(&mut self, z: f64) {
        self.update(SMatrix::<f64, 1, 2>::new(1.0, 0.0), z, self.r[0]);
    }

    /// Fuses a flow velocity along the line.
    pub fn update_velocity(&mut self, z: f64) {
        self.update(SMatrix::<f64, 1, 2>::new(0.0, 1.0), z, self.r[1]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use adskalman::{
        CovarianceUpdateMethod, ObservationModel, StateAndCovariance,
        TransitionModelLinearNoControl,
    };
    use nalgebra::{OMatrix, U1, U2};

    struct Cv {
        f: M2,
        ft: M2,
        q: M2,
    }
    impl TransitionModelLinearNoControl<f64, U2> for Cv {
        fn F(&self) -> &OMatrix<f64, U2, U2> {
            &self.f
        }
        fn FT(&self) -> &OMatrix<f64, U2, U2> {
            &self.ft
        }
        fn Q(&self) -> &OMatrix<f64, U2, U2> {
            &self.q
        }
    }
    struct Obs {
        h: OMatrix<f64, U1, U2>,
        ht: OMatrix<f64, U2, U1>,
        r: OMatrix<f64, U1, U1>,
    }
    impl ObservationModel<f64, U2, U1> for Obs {
        fn H(&self) -> &OMatrix<f64, U1, U2> {
            &self.h
        }
        fn HT(&self) -> &OMatrix<f64, U2, U1> {
            &self.ht
        }
        fn R(&self) -> &OMatrix<f64, U1, U1> {
            &self.r
        }
    }

    /// Deterministic pseudo-measurements of a robot accelerating along a line at 250 Hz with
    /// a 5 Hz GNSS: the same stream goes into both implementations.
    fn stream() -> Vec<(i64, bool, f64)> {
        let mut out = Vec::new();
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut noise = |s: f64| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * s
        };
        for k in 1..2500i64 {
            let t = k * 4_000_000;
            let ts = t as f64 * 1e-9;
            let v = (0.2 * ts).min(0.2);
            out.push((t, false, v + noise(0.02)));
            if k % 50 == 0 {
                let p = if ts < 1.0 {
                    0.1 * ts * ts
                } else {
                    0.1 + 0.2 * (ts - 1.0)
                };
                out.push((t + 1, true, p + noise(0.01)));
            }
        }
        out
    }

    #[test]
    fn baselines_match_adskalman_on_identical_inputs() {
        for kind in ThesisFilter::ALL {
            let (q, r) = kind.noise();
            let p0 = M2::new(0.01, 0.0, 0.0, 0.01);
            let mut ours = LineKf::new(kind, 0.0, p0, 0);
            let mut theirs = StateAndCovariance::new(V2::new(0.0, 0.0), p0);
            let mut t_prev = 0i64;
            let obs = |h: [f64; 2], r: f64| Obs {
                h: OMatrix::<f64, U1, U2>::new(h[0], h[1]),
                ht: OMatrix::<f64, U2, U1>::new(h[0], h[1]),
                r: OMatrix::<f64, U1, U1>::new(r),
            };
            let pos = obs([1.0, 0.0], r[0]);
            let vel = obs([0.0, 1.0], r[1]);
            for (t, is_pos, z) in stream() {
                ours.predict_to(t);
                let dt = (t - t_prev) as f64 * 1e-9;
                let f = M2::new(1.0, dt, 0.0, 1.0);
                let model = Cv {
                    f,
                    ft: f.transpose(),
                    q: M2::new(q[0], 0.0, 0.0, q[1]),
                };
                theirs = model.predict(&theirs);
                t_prev = t;
                let zv = OMatrix::<f64, U1, U1>::new(z);
                let m = if is_pos { &pos } else { &vel };
                theirs = m
                    .update(&theirs, &zv, CovarianceUpdateMethod::JosephForm)
                    .expect("positive definite");
                if is_pos {
                    ours.update_position(z);
                } else {
                    ours.update_velocity(z);
                }
                let dx = (ours.x - theirs.state()).abs().max();
                let dp = (ours.p - theirs.covariance()).abs().max();
                let scale = 1.0 + theirs.covariance().abs().max();
                assert!(
                    dx < 1e-9 && dp < 1e-9 * scale,
                    "{}: dx {dx} dp {dp} at {t}",
                    kind.name()
                );
            }
            // The filters did track the line.
            assert!(
                (ours.x[0] - (0.1 + 0.2 * 8.996)).abs() < 0.2,
                "{}: {}",
                kind.name(),
                ours.x[0]
            );
        }
    }

    #[test]
    fn kf1_trusts_flow_and_kf2_does_not() {
        let p0 = M2::new(0.01, 0.0, 0.0, 1.0);
        let mut a = LineKf::new(ThesisFilter::Kf1, 0.0, p0, 0);
        let mut b = LineKf::new(ThesisFilter::Kf2, 0.0, p0, 0);
        a.predict_to(4_000_000);
        b.predict_to(4_000_000);
        a.update_velocity(0.2);
        b.update_velocity(0.2);
        assert!((a.x[1] - 0.2).abs() < 1e-4);
        assert!(b.x[1] < 0.2 * 0.75);
    }
}
