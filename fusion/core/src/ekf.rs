//! Predict and update, in one place: the unicycle process model with its analytic Jacobian,
//! Joseph-form scalar updates, and the covariance health checks (PX4 ECL pattern: forced
//! symmetry, variance limits, a fault → reset, counted).
//!
//! Everything is static-size and written as explicit loops over `f64`, so the operation order
//! (and with it every rounding) is fixed: bit-identical results on every platform.

use crate::state::{BG, BPSI, KF, KW, Mat9, N, PSI, PX, PY, V, Vec9, W, sin_cos, wrap_pi};

/// Variance limits per state (PX4 clamps variances after every update). Upper limits keep a
/// long dead-reckoning run from overflowing; lower limits keep a state from collapsing to a
/// certainty the model cannot have.
const VAR_MAX: [f64; N] = [1e6, 1e6, 10.0, 100.0, 100.0, 0.01, 0.25, 0.25, 10.0];
const VAR_MIN: [f64; N] = [
    1e-10, 1e-10, 1e-12, 1e-10, 1e-10, 1e-14, 1e-12, 1e-12, 1e-12,
];

/// A numerical fault: the covariance lost symmetry/positivity or something became non-finite.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NumericalFault;

/// The delayed filter: state, covariance and the time they refer to.
#[derive(Debug, Clone, PartialEq)]
pub struct Ekf {
    pub x: Vec9,
    pub p: Mat9,
    pub t_ns: i64,
}

/// The seven non-trivial entries of the process Jacobian F = I + E.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct ProcessJacobian {
    a02: f64,
    a03: f64,
    a04: f64,
    a12: f64,
    a13: f64,
    a14: f64,
    a24: f64,
}

impl ProcessJacobian {
    /// Jacobian of one midpoint unicycle step of `dt` seconds from heading `psi`.
    pub(crate) fn at(psi: f64, v: f64, w: f64, dt: f64) -> Self {
        let (s, c) = sin_cos(psi + 0.5 * w * dt);
        Self::with_midpoint(s, c, v, dt)
    }

    /// The same, from the sine and cosine of the midpoint heading.
    #[inline]
    pub(crate) fn with_midpoint(s: f64, c: f64, v: f64, dt: f64) -> Self {
        Self {
            a02: -v * dt * s,
            a03: dt * c,
            a04: -0.5 * v * dt * dt * s,
            a12: v * dt * c,
            a13: dt * s,
            a14: 0.5 * v * dt * dt * c,
            a24: dt,
        }
    }
}

/// `P ← F P Fᵀ + diag(q)·dt`, exploiting that only rows/columns 0–2 of F differ from I.
pub(crate) fn propagate_covariance(p: &mut Mat9, f: &ProcessJacobian, q: &[f64; N], dt: f64) {
    // F P: rows 0 and 1 use the old row 2, so they go first.
    for j in 0..N {
        let (r2, r3, r4) = (p[(2, j)], p[(3, j)], p[(4, j)]);
        p[(0, j)] += f.a02 * r2 + f.a03 * r3 + f.a04 * r4;
        p[(1, j)] += f.a12 * r2 + f.a13 * r3 + f.a14 * r4;
        p[(2, j)] += f.a24 * r4;
    }
    // (F P) Fᵀ: the same on columns.
    for i in 0..N {
        let (c2, c3, c4) = (p[(i, 2)], p[(i, 3)], p[(i, 4)]);
        p[(i, 0)] += f.a02 * c2 + f.a03 * c3 + f.a04 * c4;
        p[(i, 1)] += f.a12 * c2 + f.a13 * c3 + f.a14 * c4;
        p[(i, 2)] += f.a24 * c4;
    }
    for (i, qi) in q.iter().enumerate() {
        p[(i, i)] += qi * dt;
    }
    symmetrize(p);
}

/// `P ← (P + Pᵀ)/2`.
pub(crate) fn symmetrize(p: &mut Mat9) {
    for i in 0..N {
        for j in (i + 1)..N {
            let m = 0.5 * (p[(i, j)] + p[(j, i)]);
            p[(i, j)] = m;
            p[(j, i)] = m;
        }
    }
}

/// `P h` for a measurement row `h`.
#[inline]
pub(crate) fn mat_vec(p: &Mat9, h: &Vec9) -> Vec9 {
    let mut out = Vec9::zeros();
    for i in 0..N {
        let mut acc = 0.0;
        for j in 0..N {
            acc += p[(i, j)] * h[j];
        }
        out[i] = acc;
    }
    out
}

#[inline]
pub(crate) fn dot(a: &Vec9, b: &Vec9) -> f64 {
    let mut acc = 0.0;
    for i in 0..N {
        acc += a[i] * b[i];
    }
    acc
}

/// What a scalar update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScalarUpdate {
    /// Innovation variance S = h P hᵀ + r.
    pub s: f64,
}

impl Ekf {
    pub fn new(x: Vec9, p: Mat9, t_ns: i64) -> Self {
        Self { x, p, t_ns }
    }

    /// One unicycle step of `dt` seconds (fusion.md §2.2, midpoint heading).
    pub fn predict(&mut self, dt: f64, q: &[f64; N]) {
        let (psi, v, w) = (self.x[PSI], self.x[V], self.x[W]);
        let (s, c) = sin_cos(psi + 0.5 * w * dt);
        let f = ProcessJacobian::with_midpoint(s, c, v, dt);
        self.x[PX] += v * dt * c;
        self.x[PY] += v * dt * s;
        self.x[PSI] = wrap_pi(psi + w * dt);
        propagate_covariance(&mut self.p, &f, q, dt);
    }

    /// Innovation variance of a scalar measurement with row `h` and noise variance `r`.
    pub fn innovation_variance(&self, h: &Vec9, r: f64) -> f64 {
        dot(h, &mat_vec(&self.p, h)) + r
    }

    /// Joseph-form scalar update `P⁺ = (I − k hᵀ) P (I − k hᵀ)ᵀ + r k kᵀ`, computed through
    /// the rank-one structure in O(n²), then forced symmetric. `nu` is the innovation z − h(x)
    /// (already wrapped for angles). A negative h P hᵀ (PX4's "S < R") means the covariance is
    /// corrupt: nothing is changed and the fault is returned.
    pub fn scalar_update(
        &mut self,
        h: &Vec9,
        nu: f64,
        r: f64,
    ) -> Result<ScalarUpdate, NumericalFault> {
        self.scalar_update_consider(h, nu, r, &[])
    }

    /// The same with the gain of the `consider` states set to zero (Schmidt–Kalman): they are
    /// not corrected, but their uncertainty still enters the others' update. The Joseph form
    /// gives the exact covariance for any gain, this one included.
    pub fn scalar_update_consider(
        &mut self,
        h: &Vec9,
        nu: f64,
        r: f64,
        consider: &[usize],
    ) -> Result<ScalarUpdate, NumericalFault> {
        let ph = mat_vec(&self.p, h);
        let hph = dot(h, &ph);
        if !(hph.is_finite() && r.is_finite() && r > 0.0 && nu.is_finite()) || hph < -1e-9 * r {
            return Err(NumericalFault);
        }
        let s = hph.max(0.0) + r;
        let mut k = ph / s;
        for &i in consider {
            if i < N {
                k[i] = 0.0;
            }
        }
        // B = (I − k hᵀ) P = P − k (P h)ᵀ   (P symmetric; valid for any k)
        let mut b = self.p;
        for j in 0..N {
            for i in 0..N {
                b[(i, j)] -= k[i] * ph[j];
            }
        }
        // P⁺ = B (I − k hᵀ)ᵀ + r k kᵀ = B − (B h) kᵀ + r k kᵀ
        let bh = mat_vec(&b, h);
        for j in 0..N {
            for i in 0..N {
                b[(i, j)] += (r * k[i] - bh[i]) * k[j];
            }
        }
        symmetrize(&mut b);
        self.p = b;
        for i in 0..N {
            self.x[i] += k[i] * nu;
        }
        self.x[PSI] = wrap_pi(self.x[PSI]);
        self.x[BPSI] = wrap_pi(self.x[BPSI]);
        Ok(ScalarUpdate { s })
    }

    /// PX4-style conditioning after an update or prediction: state bounds, variance limits
    /// (scaling a row and column keeps P positive semi-definite), and the checks that detect a
    /// numerical fault: non-finite values, a non-positive variance, or a correlation beyond ±1.
    pub fn condition(&mut self) -> Result<(), NumericalFault> {
        for i in 0..N {
            if !self.x[i].is_finite() {
                return Err(NumericalFault);
            }
        }
        self.x[V] = self.x[V].clamp(-20.0, 20.0);
        self.x[W] = self.x[W].clamp(-10.0, 10.0);
        self.x[BG] = self.x[BG].clamp(-0.3, 0.3);
        self.x[KF] = self.x[KF].clamp(0.5, 2.0);
        self.x[KW] = self.x[KW].clamp(0.5, 2.0);
        for i in 0..N {
            let d = self.p[(i, i)];
            if !(d.is_finite() && d > 0.0) {
                return Err(NumericalFault);
            }
            if d > VAR_MAX[i] {
                let f = libm::sqrt(VAR_MAX[i] / d);
                for j in 0..N {
                    self.p[(i, j)] *= f;
                    self.p[(j, i)] *= f;
                }
            } else if d < VAR_MIN[i] {
                // Adding to the diagonal keeps P positive semi-definite.
                self.p[(i, i)] = VAR_MIN[i];
            }
        }
        for i in 0..N {
            for j in (i + 1)..N {
                let pij = self.p[(i, j)];
                // |ρ| ≤ 1 (squared, to avoid 36 square roots per check).
                let bound = self.p[(i, i)] * self.p[(j, j)] * (1.0 + 2e-9);
                if !(pij * pij <= bound) {
                    return Err(NumericalFault);
                }
            }
        }
        Ok(())
    }

    /// Replaces P after a numerical fault: the finite, positive variances are kept (clamped
    /// into their limits), the others take `fallback`; all correlations are dropped. A
    /// diagonal matrix is positive definite, so the filter can continue.
    pub fn reset_covariance(&mut self, fallback: &[f64; N]) {
        let mut p = Mat9::zeros();
        for i in 0..N {
            let d = self.p[(i, i)];
            let v = if d.is_finite() && d > 0.0 {
                d.max(fallback[i])
            } else {
                fallback[i]
            };
            p[(i, i)] = v.clamp(VAR_MIN[i], VAR_MAX[i]);
        }
        self.p = p;
    }

    /// Largest eigenvalue of the horizontal position block (m²).
    pub fn sigma_xy_sq(&self) -> f64 {
        let (a, b, d) = (self.p[(PX, PX)], self.p[(PX, PY)], self.p[(PY, PY)]);
        let tr = 0.5 * (a + d);
        let det = a * d - b * b;
        (tr + libm::sqrt((tr * tr - det).max(0.0))).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::SMatrix;

    fn sample_p() -> Mat9 {
        // A dense SPD matrix: A Aᵀ + I·1e-3.
        let mut a = SMatrix::<f64, 9, 9>::zeros();
        for i in 0..9 {
            for j in 0..9 {
                a[(i, j)] = libm::sin((i * 9 + j) as f64 * 0.37) * 0.1;
            }
        }
        a * a.transpose() + Mat9::identity() * 1e-3
    }

    #[test]
    fn sparse_propagation_equals_dense_f_p_ft() {
        let p0 = sample_p();
        let (psi, v, w, dt) = (0.7, 0.8, 0.3, 0.004);
        let f = ProcessJacobian::at(psi, v, w, dt);
        let mut dense_f = Mat9::identity();
        dense_f[(0, 2)] = f.a02;
        dense_f[(0, 3)] = f.a03;
        dense_f[(0, 4)] = f.a04;
        dense_f[(1, 2)] = f.a12;
        dense_f[(1, 3)] = f.a13;
        dense_f[(1, 4)] = f.a14;
        dense_f[(2, 4)] = f.a24;
        let q = [0.1; 9];
        let mut expected = dense_f * p0 * dense_f.transpose();
        for i in 0..9 {
            expected[(i, i)] += 0.1 * dt;
        }
        let mut p = p0;
        propagate_covariance(&mut p, &f, &q, dt);
        assert!(
            (p - expected).abs().max() < 1e-15,
            "{}",
            (p - expected).abs().max()
        );
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let q = [0.0; 9];
        let x0 = Vec9::from_column_slice(&[1.0, 2.0, 0.9, 0.8, 0.4, 0.0, 1.0, 1.0, 0.0]);
        let dt = 0.004;
        let f = ProcessJacobian::at(x0[PSI], x0[V], x0[W], dt);
        let step = |x: Vec9| {
            let mut e = Ekf::new(x, Mat9::identity(), 0);
            e.predict(dt, &q);
            e.x
        };
        let base = step(x0);
        for (col, expect) in [
            (PSI, [f.a02, f.a12, 1.0]),
            (V, [f.a03, f.a13, 0.0]),
            (W, [f.a04, f.a14, f.a24]),
        ] {
            let mut x = x0;
            x[col] += 1e-6;
            let d = (step(x) - base) / 1e-6;
            for (row, e) in expect.iter().enumerate() {
                assert!(
                    (d[row] - e).abs() < 1e-6,
                    "d{row}/d{col}: {} vs {e}",
                    d[row]
                );
            }
        }
    }

    #[test]
    fn joseph_update_equals_the_textbook_form() {
        let p0 = sample_p();
        let mut e = Ekf::new(Vec9::zeros(), p0, 0);
        let mut h = Vec9::zeros();
        h[PX] = 1.0;
        h[PSI] = -0.3;
        let r = 0.02;
        e.scalar_update(&h, 0.5, r).unwrap();
        let hm = h.transpose();
        let s = (hm * p0 * h)[(0, 0)] + r;
        let k = p0 * h / s;
        let a = Mat9::identity() - k * hm;
        let expected = a * p0 * a.transpose() + k * r * k.transpose();
        assert!((e.p - expected).abs().max() < 1e-15);
        assert!((e.x - k * 0.5).abs().max() < 1e-15);
        e.condition().unwrap();
    }

    #[test]
    fn consider_states_keep_their_estimate_and_the_joseph_covariance_is_exact() {
        let p0 = sample_p();
        let mut e = Ekf::new(Vec9::zeros(), p0, 0);
        let mut h = Vec9::zeros();
        h[V] = 1.0;
        h[KF] = 0.8;
        let r = 0.001;
        e.scalar_update_consider(&h, 0.3, r, &[KF]).unwrap();
        assert_eq!(e.x[KF], 0.0, "the consider state is not corrected");
        assert!(e.x[V] != 0.0);
        let hm = h.transpose();
        let s = (hm * p0 * h)[(0, 0)] + r;
        let mut k = p0 * h / s;
        k[KF] = 0.0;
        let a = Mat9::identity() - k * hm;
        let expected = a * p0 * a.transpose() + k * r * k.transpose();
        assert!((e.p - expected).abs().max() < 1e-15);
        // A suboptimal gain loses less uncertainty than the optimal one.
        let mut opt = Ekf::new(Vec9::zeros(), p0, 0);
        opt.scalar_update(&h, 0.3, r).unwrap();
        assert!(e.p[(KF, KF)] > opt.p[(KF, KF)]);
        e.condition().unwrap();
    }

    #[test]
    fn corrupt_covariance_is_a_fault_not_a_panic() {
        let mut e = Ekf::new(Vec9::zeros(), Mat9::identity(), 0);
        e.p[(0, 0)] = -1.0;
        let mut h = Vec9::zeros();
        h[0] = 1.0;
        assert_eq!(e.scalar_update(&h, 1.0, 0.01), Err(NumericalFault));
        assert_eq!(e.condition(), Err(NumericalFault));
        e.reset_covariance(&[1.0; 9]);
        assert!(e.condition().is_ok());
        e.p[(0, 1)] = 5.0;
        e.p[(1, 0)] = 5.0;
        assert_eq!(e.condition(), Err(NumericalFault), "correlation beyond 1");
        e.p[(3, 3)] = f64::NAN;
        e.reset_covariance(&[2.0; 9]);
        assert_eq!(e.p[(3, 3)], 2.0);
        assert_eq!(e.p[(0, 1)], 0.0);
    }

    #[test]
    fn variance_limits_scale_rows_and_columns() {
        let mut e = Ekf::new(Vec9::zeros(), Mat9::identity(), 0);
        e.p[(BG, BG)] = 1.0; // above the 0.01 limit
        e.p[(BG, PX)] = 0.5;
        e.p[(PX, BG)] = 0.5;
        e.condition().unwrap();
        assert!((e.p[(BG, BG)] - 0.01).abs() < 1e-15);
        assert!((e.p[(BG, PX)] - 0.05).abs() < 1e-15);
    }
}
