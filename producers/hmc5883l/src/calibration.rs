//! Hard- and soft-iron calibration: ellipsoid fit, fit quality, the calibration file, and the
//! level-turn heading check.
//!
//! Model (fusion.md §6): `m = A b + c + n` with |b| = F, so the raw field lies on the ellipsoid
//! `(m − c)ᵀ M (m − c) = 1`, `M = (A Aᵀ)⁻¹ / F²`. Any W with WᵀW = M maps it onto the unit
//! sphere, `w = W (m − c)`; W is unique only up to a rotation. We take the **symmetric** root
//! `W = sqrtm(M)`: for a symmetric soft-iron matrix (the physical case) it is exactly A⁻¹/F, so
//! no rotation enters the calibrated frame. The Cholesky factor the study used differs by a
//! rotation of about half the cross-axis coupling, i.e. a constant heading offset
//! ([`root_rotation_deg_2x2`] reproduces fusion.md's table).
//!
//! The fit is Li & Griffiths (2004), "Least squares ellipsoid specific fitting": the 10-term
//! algebraic conic with the constraint 4J − I² = 1, which guarantees an ellipsoid. The
//! generalised eigenproblem `S̃ v = λ C v` is solved as a symmetric one through the Cholesky
//! factor of S̃. Points are centred and scaled first for conditioning.
//!
//! Calibration is done in **sensor axes** (before the mounting remap), so a file made on the
//! bench stays valid whatever the mounting.

use core::f64::consts::PI;
use std::fmt;
use std::path::Path;

use nalgebra::{Matrix2, Matrix3, SMatrix, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

use crate::decode::{AxisRemap, CalibrationParams, heading_level_rad, heading_true_rad, norm};

type Matrix6 = SMatrix<f64, 6, 6>;
type Matrix4 = SMatrix<f64, 4, 4>;
type Matrix6x4 = SMatrix<f64, 6, 4>;
type Matrix10 = SMatrix<f64, 10, 10>;
type Vector6 = SMatrix<f64, 6, 1>;
type Vector10 = SMatrix<f64, 10, 1>;

/// Which square root of M becomes W.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum MatrixRoot {
    /// `sqrtm(M)`, symmetric: no spurious rotation (the default, and the recommendation).
    #[default]
    Symmetric,
    /// The upper Cholesky factor U (UᵀU = M), as in the study's formula: rotates the frame.
    Cholesky,
}

/// Limits of the fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    pub root: MatrixRoot,
    pub min_points: usize,
    /// One refit without points whose |w| is off by more than max(2 %, 5 robust σ).
    pub reject_outliers: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            root: MatrixRoot::Symmetric,
            min_points: 50,
            reject_outliers: true,
        }
    }
}

/// Acceptance thresholds (fusion.md §6.3).
pub(crate) mod limits {
    /// Smallest / largest spread of the raw points (√ of the covariance eigenvalues) below
    /// which the data count as planar.
    pub(crate) const MIN_THICKNESS: f64 = 0.2;
    /// Largest raw spread (gauss) below which the sensor did not move.
    pub(crate) const MIN_SPREAD_GAUSS: f64 = 0.02;
    /// Per-axis span of the calibrated unit directions (half of max − min): reject below,
    /// warn below the second value.
    pub(crate) const MIN_SPAN: f64 = 0.3;
    pub(crate) const WARN_SPAN: f64 = 0.7;
    /// Octants of the sphere that must hold ≥ 0.5 % of the directions.
    pub(crate) const MIN_OCTANTS: u8 = 6;
    /// Ellipsoid axis ratio: reject above, warn above the second value.
    pub(crate) const MAX_AXIS_RATIO: f64 = 3.0;
    pub(crate) const WARN_AXIS_RATIO: f64 = 1.5;
    /// Radius (gauss): reject outside the first range, warn outside PX4's 0.2..0.7.
    pub(crate) const RADIUS_GAUSS: (f64, f64) = (0.1, 1.5);
    pub(crate) const WARN_RADIUS_GAUSS: (f64, f64) = (0.2, 0.7);
    /// Residual RMS of |w| − 1: "< 1 % excellent, < 5 % fine for a compass".
    pub(crate) const WARN_RESIDUAL_RMS: f64 = 0.05;
    /// Above this the points do not lie on an ellipsoid at all.
    pub(crate) const MAX_RESIDUAL_RMS: f64 = 0.10;
}

/// Why a capture cannot be calibrated.
#[derive(Debug, Clone, PartialEq)]
pub enum CalibrationError {
    TooFewPoints { points: usize, min: usize },
    NoMotion { spread_gauss: f64 },
    Planar { thickness: f64 },
    NotAnEllipsoid { detail: String },
    PoorCoverage { span: [f64; 3], octants: u8 },
    Implausible { detail: String },
}

impl fmt::Display for CalibrationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooFewPoints { points, min } => write!(
                f,
                "too few points for a 3-D fit: {points} usable readings, at least {min} needed (capture longer)"
            ),
            Self::NoMotion { spread_gauss } => write!(
                f,
                "the sensor barely moved (largest spread {:.1} mG): rotate it through all orientations",
                spread_gauss * 1e3
            ),
            Self::Planar { thickness } => write!(
                f,
                "the data are planar (thickness/width {thickness:.3} < {}): a level compass swing only \
                 constrains a 2-D fit; the 3-D ellipsoid fit needs free rotations in all directions \
                 (tilt and roll the sensor through every orientation)",
                limits::MIN_THICKNESS
            ),
            Self::NotAnEllipsoid { detail } => write!(
                f,
                "the fit is not an ellipsoid ({detail}): the data do not cover enough orientations or are corrupt"
            ),
            Self::PoorCoverage { span, octants } => write!(
                f,
                "poor coverage: the calibrated directions span {:.2} / {:.2} / {:.2} of the sphere on X / Y / Z \
                 (each must reach {}) and visit {octants} of 8 octants (at least {} needed): rotate the sensor \
                 through more orientations",
                span[0],
                span[1],
                span[2],
                limits::MIN_SPAN,
                limits::MIN_OCTANTS
            ),
            Self::Implausible { detail } => write!(f, "implausible calibration: {detail}"),
        }
    }
}

impl std::error::Error for CalibrationError {}

/// How good a fit is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitStats {
    /// Points offered (finite) and used (after outlier rejection).
    pub points: usize,
    pub used: usize,
    pub outliers: usize,
    /// RMS and max of |w| − 1 over the used points (fraction: 0.01 = 1 %).
    pub residual_rms: f64,
    pub residual_max: f64,
    /// Per calibrated axis: (max − min)/2 of the unit directions (1 = full sphere).
    pub coverage_span: [f64; 3],
    /// Octants of the sphere holding ≥ 0.5 % of the points (8 = all).
    pub octants: u8,
    /// √(smallest / largest covariance eigenvalue) of the raw points (1 = isotropic).
    pub thickness_ratio: f64,
    /// Longest / shortest ellipsoid axis.
    pub axis_ratio: f64,
    /// Condition number of M (= axis_ratio²).
    pub condition_number: f64,
    pub warnings: Vec<String>,
}

/// A fitted calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub params: CalibrationParams,
    /// Geometric-mean radius of the raw ellipsoid (gauss): the field strength seen.
    pub field_norm_gauss: f64,
    pub root: MatrixRoot,
    pub stats: FitStats,
}

fn mean_cov(points: &[[f64; 3]]) -> (Vector3<f64>, Matrix3<f64>) {
    let n = points.len().max(1) as f64;
    let mut mu = Vector3::zeros();
    for p in points {
        mu += Vector3::from(*p);
    }
    mu /= n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = Vector3::from(*p) - mu;
        cov += d * d.transpose();
    }
    (mu, cov / n)
}

fn sorted_eigen(m: Matrix3<f64>) -> (Vector3<f64>, Matrix3<f64>) {
    let e = SymmetricEigen::new(m);
    (e.eigenvalues, e.eigenvectors)
}

/// The symmetric square root of a symmetric positive-definite matrix.
pub(crate) fn sqrtm_spd(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let (vals, vecs) = sorted_eigen(*m);
    if vals.iter().any(|&v| v.is_nan() || v <= 0.0) {
        return None;
    }
    let d = Matrix3::from_diagonal(&vals.map(f64::sqrt));
    let s = vecs * d * vecs.transpose();
    // Symmetrise away rounding.
    Some((s + s.transpose()) * 0.5)
}

/// Li & Griffiths on centred, scaled points: (centre, M) in those coordinates.
fn li_griffiths(points: &[Vector3<f64>]) -> Result<(Vector3<f64>, Matrix3<f64>), CalibrationError> {
    let mut s = Matrix10::zeros();
    for p in points {
        let (x, y, z) = (p.x, p.y, p.z);
        let d = Vector10::from([
            x * x,
            y * y,
            z * z,
            2.0 * y * z,
            2.0 * x * z,
            2.0 * x * y,
            2.0 * x,
            2.0 * y,
            2.0 * z,
            1.0,
        ]);
        s += d * d.transpose();
    }
    let s11: Matrix6 = s.fixed_view::<6, 6>(0, 0).into_owned();
    let s12: Matrix6x4 = s.fixed_view::<6, 4>(0, 6).into_owned();
    let s22: Matrix4 = s.fixed_view::<4, 4>(6, 6).into_owned();
    let s22_inv = s22
        .try_inverse()
        .ok_or_else(|| CalibrationError::NotAnEllipsoid {
            detail: "singular linear block".into(),
        })?;
    let s_tilde = s11 - s12 * s22_inv * s12.transpose();
    let s_tilde = (s_tilde + s_tilde.transpose()) * 0.5;
    // Noise-free points on an exact ellipsoid make S̃ singular (zero residual); a ridge far
    // below any noise keeps the factorisation defined without moving the solution.
    let ridge = 1e-12 * s_tilde.trace().abs().max(f64::MIN_POSITIVE);
    let l = nalgebra::Cholesky::new(s_tilde)
        .or_else(|| nalgebra::Cholesky::new(s_tilde + Matrix6::identity() * ridge))
        .ok_or_else(|| CalibrationError::NotAnEllipsoid {
            detail: "the quadratic scatter matrix is not positive definite".into(),
        })?
        .l();
    let mut c = Matrix6::zeros();
    for i in 0..3 {
        for j in 0..3 {
            c[(i, j)] = if i == j { -1.0 } else { 1.0 };
        }
        c[(i + 3, i + 3)] = -4.0;
    }
    // S̃ v = λ C v with S̃ = L Lᵀ  ⇔  (L⁻¹ C L⁻ᵀ) u = (1/λ) u, u = Lᵀ v: symmetric.
    let l_inv = l
        .try_inverse()
        .ok_or_else(|| CalibrationError::NotAnEllipsoid {
            detail: "singular scatter factor".into(),
        })?;
    let k = l_inv * c * l_inv.transpose();
    let k = (k + k.transpose()) * 0.5;
    let e = SymmetricEigen::new(k);
    // Largest positive λ = smallest positive μ.
    let mut best: Option<(f64, usize)> = None;
    for (i, &mu) in e.eigenvalues.iter().enumerate() {
        if mu > 0.0 && best.is_none_or(|(b, _)| mu < b) {
            best = Some((mu, i));
        }
    }
    let (_, idx) = best.ok_or_else(|| CalibrationError::NotAnEllipsoid {
        detail: "no positive eigenvalue of the constrained problem".into(),
    })?;
    let u: Vector6 = e.eigenvectors.column(idx).into_owned();
    let v1: Vector6 = l_inv.transpose() * u;
    let v2 = -(s22_inv * s12.transpose() * v1);
    let (a, b, cc, f, g, h) = (v1[0], v1[1], v1[2], v1[3], v1[4], v1[5]);
    let mut m = Matrix3::new(a, h, g, h, b, f, g, f, cc);
    let mut n = Vector3::new(v2[0], v2[1], v2[2]);
    let mut d = v2[3];
    if m.trace() < 0.0 {
        m = -m;
        n = -n;
        d = -d;
    }
    let m_inv = m
        .try_inverse()
        .ok_or_else(|| CalibrationError::NotAnEllipsoid {
            detail: "singular quadric".into(),
        })?;
    let centre = -(m_inv * n);
    let scale = (centre.transpose() * m * centre)[(0, 0)] - d;
    if scale.is_nan() || scale <= 0.0 {
        return Err(CalibrationError::NotAnEllipsoid {
            detail: format!("imaginary ellipsoid (scale {scale:.3e})"),
        });
    }
    let m = m / scale;
    let (vals, _) = sorted_eigen(m);
    if vals.iter().any(|&v| v.is_nan() || v <= 0.0) {
        return Err(CalibrationError::NotAnEllipsoid {
            detail: format!(
                "matrix not positive definite, eigenvalues {:.3e} {:.3e} {:.3e}",
                vals[0], vals[1], vals[2]
            ),
        });
    }
    Ok((centre, (m + m.transpose()) * 0.5))
}

/// Fits hard and soft iron to raw readings (gauss, sensor axes) from free 3-D rotations.
pub fn fit(points: &[[f64; 3]], opts: &FitOptions) -> Result<Calibration, CalibrationError> {
    let pts: Vec<[f64; 3]> = points
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    fit_points(&pts, opts, pts.len(), 0)
}

fn fit_points(
    pts: &[[f64; 3]],
    opts: &FitOptions,
    offered: usize,
    outliers: usize,
) -> Result<Calibration, CalibrationError> {
    let min = opts.min_points.max(10);
    if pts.len() < min {
        return Err(CalibrationError::TooFewPoints {
            points: pts.len(),
            min,
        });
    }
    let (mu, cov) = mean_cov(pts);
    let (vals, _) = sorted_eigen(cov);
    let (lmin, lmax) = (vals.min().max(0.0), vals.max().max(0.0));
    if lmax.sqrt() < limits::MIN_SPREAD_GAUSS {
        return Err(CalibrationError::NoMotion {
            spread_gauss: lmax.sqrt(),
        });
    }
    let thickness = (lmin / lmax).sqrt();
    if thickness < limits::MIN_THICKNESS {
        return Err(CalibrationError::Planar { thickness });
    }
    let s = cov.trace().sqrt();
    let scaled: Vec<Vector3<f64>> = pts.iter().map(|p| (Vector3::from(*p) - mu) / s).collect();
    let (c_scaled, m_scaled) = li_griffiths(&scaled)?;
    let centre = mu + c_scaled * s;
    let m = m_scaled / (s * s);
    let (mvals, _) = sorted_eigen(m);
    let w = match opts.root {
        MatrixRoot::Symmetric => sqrtm_spd(&m),
        MatrixRoot::Cholesky => nalgebra::Cholesky::new(m).map(|c| c.l().transpose()),
    }
    .ok_or_else(|| CalibrationError::NotAnEllipsoid {
        detail: "no square root of M".into(),
    })?;
    let field_norm_gauss = (mvals[0] * mvals[1] * mvals[2]).powf(-1.0 / 6.0);
    let axis_ratio = (mvals.max() / mvals.min()).sqrt();

    // Residuals and coverage in the calibrated frame.
    let ws: Vec<Vector3<f64>> = pts
        .iter()
        .map(|p| w * (Vector3::from(*p) - centre))
        .collect();
    let resid: Vec<f64> = ws.iter().map(|v| v.norm() - 1.0).collect();

    if opts.reject_outliers && outliers == 0 {
        let mut sorted = resid.clone();
        sorted.sort_by(f64::total_cmp);
        let med = sorted[sorted.len() / 2];
        let mut dev: Vec<f64> = resid.iter().map(|r| (r - med).abs()).collect();
        dev.sort_by(f64::total_cmp);
        let mad = dev[dev.len() / 2];
        let thr = (5.0 * 1.4826 * mad).max(0.02);
        let inliers: Vec<[f64; 3]> = pts
            .iter()
            .zip(&resid)
            .filter(|(_, r)| (**r - med).abs() <= thr)
            .map(|(p, _)| *p)
            .collect();
        let rejected = pts.len() - inliers.len();
        if rejected > 0 && inliers.len() >= min {
            return fit_points(&inliers, opts, offered, rejected);
        }
    }

    let rms = (resid.iter().map(|r| r * r).sum::<f64>() / resid.len() as f64).sqrt();
    let rmax = resid.iter().fold(0.0f64, |a, r| a.max(r.abs()));
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    let mut octant_counts = [0usize; 8];
    for v in &ws {
        let u = v / v.norm().max(1e-12);
        for k in 0..3 {
            lo[k] = lo[k].min(u[k]);
            hi[k] = hi[k].max(u[k]);
        }
        let o = (u.x >= 0.0) as usize | ((u.y >= 0.0) as usize) << 1 | ((u.z >= 0.0) as usize) << 2;
        octant_counts[o] += 1;
    }
    let span = [0, 1, 2].map(|k| ((hi[k] - lo[k]) / 2.0).clamp(0.0, 1.0));
    let need = (ws.len() / 200).max(1);
    let octants = octant_counts.iter().filter(|&&c| c >= need).count() as u8;

    if span.iter().any(|&s| s < limits::MIN_SPAN) || octants < limits::MIN_OCTANTS {
        return Err(CalibrationError::PoorCoverage { span, octants });
    }
    if rms > limits::MAX_RESIDUAL_RMS {
        return Err(CalibrationError::NotAnEllipsoid {
            detail: format!(
                "|w| residual RMS {:.1} % > {:.0} %: strong disturbances, saturation or a magnet moving nearby",
                rms * 100.0,
                limits::MAX_RESIDUAL_RMS * 100.0
            ),
        });
    }
    if axis_ratio > limits::MAX_AXIS_RATIO {
        return Err(CalibrationError::Implausible {
            detail: format!(
                "ellipsoid axis ratio {axis_ratio:.2} > {} (soft iron that strong is not physical: saturation or a bad capture?)",
                limits::MAX_AXIS_RATIO
            ),
        });
    }
    let (rlo, rhi) = limits::RADIUS_GAUSS;
    if !(rlo..=rhi).contains(&field_norm_gauss) {
        return Err(CalibrationError::Implausible {
            detail: format!(
                "field strength {field_norm_gauss:.3} G outside {rlo}..{rhi} G (is the capture's gain right?)"
            ),
        });
    }

    let mut warnings = Vec::new();
    for (k, name) in ["X", "Y", "Z"].iter().enumerate() {
        if span[k] < limits::WARN_SPAN {
            warnings.push(format!(
                "{name} directions only span {:.2} of the sphere: more rotation would constrain the fit better",
                span[k]
            ));
        }
    }
    if octants < 8 {
        warnings.push(format!(
            "only {octants} of 8 octants visited: the fit is extrapolated elsewhere"
        ));
    }
    if axis_ratio > limits::WARN_AXIS_RATIO {
        warnings.push(format!("strong soft iron: axis ratio {axis_ratio:.2}"));
    }
    let (wlo, whi) = limits::WARN_RADIUS_GAUSS;
    if !(wlo..=whi).contains(&field_norm_gauss) {
        warnings.push(format!(
            "field strength {field_norm_gauss:.3} G outside the earth's usual {wlo}..{whi} G"
        ));
    }
    if rms > limits::WARN_RESIDUAL_RMS {
        warnings.push(format!(
            "residual {:.1} % > {:.0} %: distorted, disturbed or saturated data",
            rms * 100.0,
            limits::WARN_RESIDUAL_RMS * 100.0
        ));
    }

    let mut matrix = [[0.0; 3]; 3];
    for (i, row) in matrix.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = w[(i, j)];
        }
    }
    Ok(Calibration {
        params: CalibrationParams {
            centre_gauss: [centre.x, centre.y, centre.z],
            matrix,
        },
        field_norm_gauss,
        root: opts.root,
        stats: FitStats {
            points: offered,
            used: pts.len(),
            outliers,
            residual_rms: rms,
            residual_max: rmax,
            coverage_span: span,
            octants,
            thickness_ratio: thickness,
            axis_ratio,
            condition_number: axis_ratio * axis_ratio,
            warnings,
        },
    })
}

/// The rotation (degrees) between the upper Cholesky factor and the symmetric square root of
/// the 2-D block `[[1, e], [e, 1.1]]` (fusion.md §6.2): U = Q · sqrtm(M), angle of Q.
pub fn root_rotation_deg_2x2(e: f64) -> f64 {
    let m = Matrix2::new(1.0, e, e, 1.1);
    let u = nalgebra::Cholesky::new(m)
        .map(|c| c.l().transpose())
        .unwrap_or_else(Matrix2::identity);
    let eig = SymmetricEigen::new(m);
    let s = eig.eigenvectors
        * Matrix2::from_diagonal(&eig.eigenvalues.map(f64::sqrt))
        * eig.eigenvectors.transpose();
    let q = u * s.try_inverse().unwrap_or_else(Matrix2::identity);
    q[(1, 0)].atan2(q[(0, 0)]).to_degrees().abs()
}

// ---------------------------------------------------------------------------------------------
// The calibration file
// ---------------------------------------------------------------------------------------------

/// Format tag on the first key of every calibration file.
pub(crate) const FILE_FORMAT: &str = "agriloc-mag-calibration v1";

/// The calibration file (TOML). `w = matrix · (m − centre_gauss)` with m the raw field in
/// gauss in **sensor** axes; the producer then applies its axis remap.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub format: String,
    /// UTC date and time of the fit, ISO 8601.
    pub created_utc: String,
    /// Where the data came from (capture file, or the simulated device and its seed).
    pub source: String,
    pub method: String,
    pub root: MatrixRoot,
    /// Always "sensor": the frame the centre and matrix apply in.
    pub frame: String,
    /// Gain of the capture (informational: the calibration is in gauss).
    pub gain_lsb_per_gauss: u32,
    pub centre_gauss: [f64; 3],
    pub matrix: [[f64; 3]; 3],
    pub field_norm_gauss: f64,
    pub fit: FitStats,
}

/// ISO 8601 UTC of a Unix time.
pub(crate) fn utc_iso8601(unix_s: u64) -> String {
    format!("{}Z", agriloc_defs::civil::UtcTime::of_unix_s(unix_s))
}

fn now_utc() -> String {
    let s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    utc_iso8601(s)
}

impl Calibration {
    pub(crate) fn to_file(&self, source: &str, gain_lsb_per_gauss: u32) -> CalibrationFile {
        CalibrationFile {
            format: FILE_FORMAT.into(),
            created_utc: now_utc(),
            source: source.into(),
            method: format!(
                "Li & Griffiths 2004 ellipsoid-specific least squares, {} root",
                match self.root {
                    MatrixRoot::Symmetric => "symmetric (sqrtm)",
                    MatrixRoot::Cholesky => "Cholesky",
                }
            ),
            root: self.root,
            frame: "sensor".into(),
            gain_lsb_per_gauss,
            centre_gauss: self.params.centre_gauss,
            matrix: self.params.matrix,
            field_norm_gauss: self.field_norm_gauss,
            fit: self.stats.clone(),
        }
    }
}

impl CalibrationFile {
    /// The file's text. A serialisation error is returned, not replaced by an empty body (a
    /// calibration file with only its comment line would fail later, far from the cause).
    pub(crate) fn to_toml(&self) -> Result<String, String> {
        let body = toml::to_string(self).map_err(|e| format!("calibration to TOML: {e}"))?;
        Ok(format!(
            "# agriloc magnetometer calibration: w = matrix · (m − centre_gauss), m = raw field in gauss, sensor axes\n{body}"
        ))
    }

    /// Writes a new calibration file; an existing one (a calibration fitted from a capture) is
    /// never overwritten.
    pub(crate) fn write(&self, path: &Path) -> Result<(), String> {
        use std::io::Write;
        let text = self.to_toml()?;
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|e| match e.kind() {
                std::io::ErrorKind::AlreadyExists => format!(
                    "calibration {} already exists and is never overwritten: give another --out or remove it",
                    path.display()
                ),
                _ => format!("cannot write calibration {}: {e}", path.display()),
            })?;
        f.write_all(text.as_bytes())
            .map_err(|e| format!("cannot write calibration {}: {e}", path.display()))
    }

    /// Parses and validates a calibration file's text.
    pub(crate) fn parse(file: &str, text: &str) -> Result<Self, String> {
        let c: Self = agriloc_scenario::parse_toml(file, text).map_err(|e| e.to_string())?;
        if c.format != FILE_FORMAT {
            return Err(format!(
                "{file}: format {:?} is not {FILE_FORMAT:?}",
                c.format
            ));
        }
        if c.frame != "sensor" {
            return Err(format!(
                "{file}: frame {:?}: only \"sensor\" calibrations exist",
                c.frame
            ));
        }
        let p = c.params();
        if !p.is_finite() || !c.field_norm_gauss.is_finite() {
            return Err(format!("{file}: non-finite centre or matrix"));
        }
        let w = Matrix3::from_fn(|i, j| p.matrix[i][j]);
        let det = w.determinant();
        if det.is_nan() || det <= 0.0 {
            return Err(format!(
                "{file}: matrix determinant {det:.3e} is not positive: not a calibration"
            ));
        }
        Ok(c)
    }

    pub(crate) fn load(path: &Path) -> Result<Self, String> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("cannot read calibration {file}: {e}"))?;
        Self::parse(&file, &text)
    }

    pub(crate) fn params(&self) -> CalibrationParams {
        CalibrationParams {
            centre_gauss: self.centre_gauss,
            matrix: self.matrix,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// The level-turn check
// ---------------------------------------------------------------------------------------------

/// One reading of a check capture: raw field (gauss, sensor axes) and the reference heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CheckPoint {
    pub field_sensor_gauss: [f64; 3],
    /// Reference heading, clockwise from true north (degrees).
    pub reference_deg: f64,
}

/// Heading error of a level 360° turn before and after calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CheckReport {
    pub samples: usize,
    /// Heading range the references cover (degrees).
    pub reference_span_deg: f64,
    /// Mean |error| after removing the mean offset, and the max: raw field.
    pub heading_err_before_deg: f64,
    pub heading_err_before_max_deg: f64,
    /// The removed mean offset (raw field − reference).
    pub heading_offset_before_deg: f64,
    /// The same with the calibration applied.
    pub heading_err_after_deg: f64,
    pub heading_err_after_max_deg: f64,
    pub heading_offset_after_deg: f64,
    /// |w| over the turn: mean, and RMS / max of |w| − 1.
    pub field_norm_mean: f64,
    pub field_norm_residual_rms: f64,
    pub field_norm_residual_max: f64,
    /// Raw |m| spread over the turn (std / mean): what the calibration removes.
    pub raw_field_norm_spread: f64,
    pub declination_deg: f64,
}

fn wrap180(d: f64) -> f64 {
    (d + 180.0).rem_euclid(360.0) - 180.0
}

/// (mean |e − offset|, max |e − offset|, offset) with a circular mean offset.
fn offset_removed(errors_deg: &[f64]) -> (f64, f64, f64) {
    let (s, c) = errors_deg.iter().fold((0.0, 0.0), |(s, c), e| {
        let r = e.to_radians();
        (s + r.sin(), c + r.cos())
    });
    let offset = s.atan2(c).to_degrees();
    let res: Vec<f64> = errors_deg
        .iter()
        .map(|e| wrap180(e - offset).abs())
        .collect();
    let mean = res.iter().sum::<f64>() / res.len().max(1) as f64;
    let max = res.iter().fold(0.0f64, |a, &r| a.max(r));
    (mean, max, offset)
}

/// Evaluates a level turn: heading from the raw field and from the calibrated field, both with
/// the level formula and the declination, against the reference.
pub fn check_level_turn(
    points: &[CheckPoint],
    cal: &CalibrationParams,
    remap: &AxisRemap,
    declination_deg: f64,
) -> Result<CheckReport, String> {
    if points.len() < 20 {
        return Err(format!(
            "only {} readings with a reference heading: a check needs a level 360° turn whose lines carry the reference",
            points.len()
        ));
    }
    // Coverage of the references: the largest gap on the circle.
    let mut refs: Vec<f64> = points
        .iter()
        .map(|p| p.reference_deg.rem_euclid(360.0))
        .collect();
    refs.sort_by(f64::total_cmp);
    let mut gap = 360.0 - (refs[refs.len() - 1] - refs[0]);
    for w in refs.windows(2) {
        gap = f64::max(gap, w[1] - w[0]);
    }
    let span = 360.0 - gap;
    if span < 300.0 {
        return Err(format!(
            "the reference headings cover only {span:.0}°: a check needs a full 360° turn"
        ));
    }
    let decl = declination_deg.to_radians();
    let mut before = Vec::with_capacity(points.len());
    let mut after = Vec::with_capacity(points.len());
    let mut norms = Vec::with_capacity(points.len());
    let mut raw_norms = Vec::with_capacity(points.len());
    for p in points {
        let body_raw = remap.to_body(p.field_sensor_gauss);
        let w = remap.to_body(cal.apply(p.field_sensor_gauss));
        let h_raw = heading_true_rad(heading_level_rad(body_raw), decl).to_degrees();
        let h_cal = heading_true_rad(heading_level_rad(w), decl).to_degrees();
        before.push(wrap180(h_raw - p.reference_deg));
        after.push(wrap180(h_cal - p.reference_deg));
        norms.push(norm(w));
        raw_norms.push(norm(body_raw));
    }
    let (b_mean, b_max, b_off) = offset_removed(&before);
    let (a_mean, a_max, a_off) = offset_removed(&after);
    let n = norms.len() as f64;
    let norm_mean = norms.iter().sum::<f64>() / n;
    let rms = (norms.iter().map(|v| (v - 1.0).powi(2)).sum::<f64>() / n).sqrt();
    let rmax = norms.iter().fold(0.0f64, |a, v| a.max((v - 1.0).abs()));
    let raw_mean = raw_norms.iter().sum::<f64>() / n;
    let raw_sd = (raw_norms
        .iter()
        .map(|v| (v - raw_mean).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    Ok(CheckReport {
        samples: points.len(),
        reference_span_deg: span,
        heading_err_before_deg: b_mean,
        heading_err_before_max_deg: b_max,
        heading_offset_before_deg: b_off,
        heading_err_after_deg: a_mean,
        heading_err_after_max_deg: a_max,
        heading_offset_after_deg: a_off,
        field_norm_mean: norm_mean,
        field_norm_residual_rms: rms,
        field_norm_residual_max: rmax,
        raw_field_norm_spread: raw_sd / raw_mean.max(1e-12),
        declination_deg,
    })
}

/// Heading error (degrees) a level-formula compass makes when pitched by `pitch_deg` while
/// heading `heading_deg`, at inclination `inclination_deg` (exact, no small-angle step).
#[cfg(test)]
pub(crate) fn tilt_heading_error_deg(
    heading_deg: f64,
    pitch_deg: f64,
    inclination_deg: f64,
) -> f64 {
    let (i, p, h) = (
        inclination_deg.to_radians(),
        pitch_deg.to_radians(),
        heading_deg.to_radians(),
    );
    let (bh, bz) = (i.cos(), i.sin());
    // Level-frame field for heading h, then pitch about body y.
    let (xl, yl, zl) = (h.cos() * bh, -h.sin() * bh, bz);
    let w = [p.cos() * xl - p.sin() * zl, yl, p.sin() * xl + p.cos() * zl];
    wrap180(heading_level_rad(w).to_degrees() - heading_deg)
}

/// Largest heading error over all headings for a pitch (or roll) of `tilt_deg`:
/// atan(tan I · sin θ) ≈ θ · tan I.
pub fn tilt_heading_error_max_deg(tilt_deg: f64, inclination_deg: f64) -> f64 {
    (inclination_deg.to_radians().tan() * tilt_deg.to_radians().sin())
        .atan()
        .to_degrees()
}

/// Unit directions spread evenly over the sphere (Fibonacci lattice).
pub fn sphere_directions(n: usize) -> Vec<[f64; 3]> {
    let golden = PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            let t = golden * i as f64;
            [r * t.cos(), r * t.sin(), z]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_scenario::{MagModel, Rng};

    const F: f64 = 0.48;

    fn apply_a(a: &[[f64; 3]; 3], c: [f64; 3], b: [f64; 3]) -> [f64; 3] {
        let m = a.map(|r| r[0] * b[0] + r[1] * b[1] + r[2] * b[2]);
        [m[0] + c[0], m[1] + c[1], m[2] + c[2]]
    }

    /// ≥ 200 directions on the sphere, F = 0.48 G, known A and c, 2 mG noise.
    fn synthetic(a: &[[f64; 3]; 3], c: [f64; 3], n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut rng = Rng::new(seed);
        sphere_directions(n)
            .into_iter()
            .map(|d| {
                let m = apply_a(a, c, d.map(|v| v * F));
                m.map(|v| v + rng.normal(0.002))
            })
            .collect()
    }

    fn level_turn(
        a: &[[f64; 3]; 3],
        c: [f64; 3],
        incl_deg: f64,
        tilt_amp_deg: f64,
        seed: u64,
    ) -> Vec<CheckPoint> {
        let mut rng = Rng::new(seed);
        let i = incl_deg.to_radians();
        (0..360)
            .map(|k| {
                let h = k as f64;
                let hr = h.to_radians();
                // Small wobble in pitch (the synthetic 2-D sweep of fusion.md §6.4 has ±10°;
                // the heading check itself must be level, so keep it small here).
                let p = (tilt_amp_deg * (3.0 * hr).sin()).to_radians();
                let (xl, yl, zl) = (hr.cos() * i.cos(), -hr.sin() * i.cos(), i.sin());
                let b =
                    [p.cos() * xl - p.sin() * zl, yl, p.sin() * xl + p.cos() * zl].map(|v| v * F);
                let m = apply_a(a, c, b).map(|v| v + rng.normal(0.002));
                CheckPoint {
                    field_sensor_gauss: m,
                    reference_deg: h,
                }
            })
            .collect()
    }

    fn general_a() -> [[f64; 3]; 3] {
        // Scales 0.8–1.2, cross-axis ±5 %, not symmetric.
        [
            [1.15, 0.05, -0.03],
            [-0.02, 0.85, 0.04],
            [0.05, -0.04, 1.02],
        ]
    }

    #[test]
    fn recovers_a_known_distortion() {
        let a = MagModel::default().soft_iron; // symmetric
        let c = [0.12, -0.09, 0.05];
        let n = 500;
        let pts = synthetic(&a, c, n, 1);
        let cal = fit(&pts, &FitOptions::default()).unwrap();
        let ce = cal.params.centre_gauss;
        let err = ((ce[0] - c[0]).powi(2) + (ce[1] - c[1]).powi(2) + (ce[2] - c[2]).powi(2)).sqrt();
        // σ/√N = 0.09 mG; allow a few of them plus the fit's own small bias.
        assert!(err < 5e-4, "centre error {err}");
        // F · W · A = I for a symmetric A with the symmetric root (no rotation at all).
        let w = Matrix3::from_fn(|i, j| cal.params.matrix[i][j]);
        let am = Matrix3::from_fn(|i, j| a[i][j]);
        let q = w * am * F;
        let dev = (q - Matrix3::identity()).abs().max();
        assert!(dev < 0.01, "F·W·A deviates from I by {dev}: {q}");
        assert!(cal.stats.residual_rms < 0.01, "{:?}", cal.stats);
        assert!((cal.field_norm_gauss - F).abs() / F < 0.1);
        assert_eq!(cal.stats.octants, 8);
        assert!(cal.stats.warnings.is_empty(), "{:?}", cal.stats.warnings);
    }

    #[test]
    fn a_general_distortion_is_recovered_up_to_a_rotation() {
        let a = general_a();
        let c = [-0.3, 0.25, 0.1];
        let pts = synthetic(&a, c, 400, 2);
        let cal = fit(&pts, &FitOptions::default()).unwrap();
        let w = Matrix3::from_fn(|i, j| cal.params.matrix[i][j]);
        let am = Matrix3::from_fn(|i, j| a[i][j]);
        let q = w * am * F;
        // (W A F)ᵀ (W A F) ≈ I: orthogonal.
        let dev = (q.transpose() * q - Matrix3::identity()).abs().max();
        assert!(dev < 0.02, "{dev}");
        let ce = cal.params.centre_gauss;
        for k in 0..3 {
            assert!((ce[k] - c[k]).abs() < 1e-3, "{ce:?} vs {c:?}");
        }
        // |w| RMS error < 1 %.
        assert!(cal.stats.residual_rms < 0.01);
    }

    /// A symmetric soft iron (the physical case): scales 0.8–1.2, cross-axis ±5 %.
    fn symmetric_a() -> [[f64; 3]; 3] {
        [[1.18, 0.05, -0.03], [0.05, 0.83, 0.04], [-0.03, 0.04, 1.02]]
    }

    #[test]
    fn heading_error_drops_below_one_degree() {
        for (a, c) in [
            (MagModel::default().soft_iron, [0.12, -0.09, 0.05]),
            (symmetric_a(), [0.3, -0.2, 0.15]),
        ] {
            let cal = fit(&synthetic(&a, c, 600, 3), &FitOptions::default()).unwrap();
            let turn = level_turn(&a, c, 65.0, 0.0, 4);
            let r = check_level_turn(&turn, &cal.params, &AxisRemap::IDENTITY, 0.0).unwrap();
            assert!(
                r.heading_err_before_deg > 10.0,
                "raw error should be tens of degrees: {r:?}"
            );
            assert!(r.heading_err_after_deg < 1.0, "{r:?}");
            assert!(r.heading_offset_after_deg.abs() < 0.5, "{r:?}");
            assert!(r.field_norm_residual_rms < 0.02, "{r:?}");
        }
    }

    #[test]
    fn a_non_symmetric_distortion_leaves_exactly_its_polar_rotation() {
        // A = P·U (P symmetric, U a rotation: axis misalignment). The field alone cannot see U;
        // the symmetric root removes P and leaves U, the smallest rotation possible.
        let a = general_a();
        let c = [-0.3, 0.25, 0.1];
        let cal = fit(&synthetic(&a, c, 600, 14), &FitOptions::default()).unwrap();
        let am = Matrix3::from_fn(|i, j| a[i][j]);
        let svd = am.svd(true, true);
        let (Some(x), Some(yt)) = (svd.u, svd.v_t) else {
            panic!("svd")
        };
        let u = x * yt;
        let w = Matrix3::from_fn(|i, j| cal.params.matrix[i][j]);
        let q = w * am * F;
        assert!(
            (q - u).abs().max() < 0.01,
            "W·A·F = {q}, polar rotation {u}"
        );
        // That rotation tilts the frame by a few degrees, and a tilt costs ≈ θ·tan I of
        // heading: the level-turn error is then well above 1° (a mounting error to align).
        let angle = nalgebra::Rotation3::from_matrix(&u).angle().to_degrees();
        assert!(angle > 2.0, "{angle}");
        let turn = level_turn(&a, c, 65.0, 0.0, 4);
        let r = check_level_turn(&turn, &cal.params, &AxisRemap::IDENTITY, 0.0).unwrap();
        assert!(r.heading_err_after_deg > 1.0, "{r:?}");
    }

    #[test]
    fn the_symmetric_root_leaves_no_heading_offset_the_cholesky_one_does() {
        let a = MagModel::default().soft_iron;
        let c = [0.12, -0.09, 0.05];
        let pts = synthetic(&a, c, 600, 5);
        let turn = level_turn(&a, c, 64.0, 0.0, 6);
        let sym = fit(&pts, &FitOptions::default()).unwrap();
        let chol = fit(
            &pts,
            &FitOptions {
                root: MatrixRoot::Cholesky,
                ..FitOptions::default()
            },
        )
        .unwrap();
        let rs = check_level_turn(&turn, &sym.params, &AxisRemap::IDENTITY, 0.0).unwrap();
        let rc = check_level_turn(&turn, &chol.params, &AxisRemap::IDENTITY, 0.0).unwrap();
        assert!(rs.heading_offset_after_deg.abs() < 0.2, "{rs:?}");
        // The default soft iron's xy coupling 0.04 → about a degree of constant offset.
        assert!(rc.heading_offset_after_deg.abs() > 0.8, "{rc:?}");
        // Both fit the sphere equally well: the offset is invisible in |w|.
        assert!((rs.field_norm_residual_rms - rc.field_norm_residual_rms).abs() < 1e-6);
    }

    #[test]
    fn cholesky_vs_sqrtm_rotation_table() {
        // fusion.md §6.2: e = 0.02 → 0.56°, 0.05 → 1.40°, 0.10 → 2.80°.
        for (e, deg) in [(0.02, 0.56), (0.05, 1.40), (0.10, 2.80)] {
            let got = root_rotation_deg_2x2(e);
            assert!((got - deg).abs() < 0.01, "e = {e}: {got:.3}° vs {deg}°");
        }
    }

    #[test]
    fn planar_data_are_rejected_with_a_message() {
        let a = MagModel::default().soft_iron;
        let c = [0.12, -0.09, 0.05];
        let pts: Vec<[f64; 3]> = level_turn(&a, c, 64.0, 0.0, 7)
            .into_iter()
            .map(|p| p.field_sensor_gauss)
            .collect();
        let e = fit(&pts, &FitOptions::default()).unwrap_err();
        assert!(matches!(e, CalibrationError::Planar { .. }), "{e}");
        assert!(e.to_string().contains("planar"), "{e}");
        // A ±10° wobble is still too flat for a 3-D fit.
        let pts: Vec<[f64; 3]> = level_turn(&a, c, 64.0, 10.0, 7)
            .into_iter()
            .map(|p| p.field_sensor_gauss)
            .collect();
        assert!(fit(&pts, &FitOptions::default()).is_err());
    }

    #[test]
    fn other_degenerate_data_are_rejected() {
        let a = MagModel::default().soft_iron;
        let c = [0.12, -0.09, 0.05];
        let few = synthetic(&a, c, 30, 8);
        let e = fit(&few, &FitOptions::default()).unwrap_err();
        assert_eq!(
            e,
            CalibrationError::TooFewPoints {
                points: 30,
                min: 50
            }
        );
        assert!(e.to_string().contains("too few points"));
        // At rest: noise only.
        let mut rng = Rng::new(9);
        let rest: Vec<[f64; 3]> = (0..300)
            .map(|_| [0.2, 0.0, 0.4].map(|v: f64| v + rng.normal(0.001)))
            .collect();
        let e = fit(&rest, &FitOptions::default()).unwrap_err();
        assert!(matches!(e, CalibrationError::NoMotion { .. }), "{e}");
        // Caps of the sphere: a hemisphere or less is refused for coverage, noisy or not.
        let mut rng = Rng::new(15);
        for zmin in [0.3, 0.0] {
            let cap: Vec<[f64; 3]> = sphere_directions(600)
                .into_iter()
                .filter(|d| d[2] > zmin)
                .map(|d| apply_a(&a, c, d.map(|v| v * F)).map(|v| v + rng.normal(0.002)))
                .collect();
            let e = fit(&cap, &FitOptions::default()).unwrap_err();
            assert!(
                matches!(e, CalibrationError::PoorCoverage { octants: 4, .. }),
                "z > {zmin}: {e}"
            );
            assert!(e.to_string().contains("4 of 8 octants"), "{e}");
        }
        // Points on a hyperboloid are no ellipsoid.
        let hyp: Vec<[f64; 3]> = (0..400)
            .map(|i| {
                let t = i as f64 * 0.1;
                let z = ((i % 20) as f64 - 10.0) / 10.0;
                let r = (1.0 + z * z).sqrt();
                [0.3 * r * t.cos(), 0.3 * r * t.sin(), 0.3 * z]
            })
            .collect();
        let e = fit(&hyp, &FitOptions::default()).unwrap_err();
        assert!(matches!(e, CalibrationError::NotAnEllipsoid { .. }), "{e}");
        assert!(e.to_string().contains("residual"), "{e}");
        // NaNs are dropped, not fitted.
        let mut with_nan = synthetic(&a, c, 300, 10);
        with_nan.push([f64::NAN, 0.0, 0.0]);
        let cal = fit(&with_nan, &FitOptions::default()).unwrap();
        assert_eq!(cal.stats.points, 300);
    }

    #[test]
    fn rotating_the_inputs_changes_nothing_but_the_frame() {
        let a = general_a();
        let c = [0.1, 0.2, -0.1];
        let pts = synthetic(&a, c, 400, 11);
        let base = fit(&pts, &FitOptions::default()).unwrap();
        // A random rotation R of the raw data.
        let r = nalgebra::Rotation3::from_euler_angles(0.7, -0.4, 2.1);
        let rotated: Vec<[f64; 3]> = pts
            .iter()
            .map(|p| {
                let v = r * Vector3::from(*p);
                [v.x, v.y, v.z]
            })
            .collect();
        let rot = fit(&rotated, &FitOptions::default()).unwrap();
        assert!((base.stats.residual_rms - rot.stats.residual_rms).abs() < 1e-6);
        assert!((base.field_norm_gauss - rot.field_norm_gauss).abs() < 1e-9);
        // The centre rotates with the data, and |w| is the same for every point.
        let cb = Vector3::from(base.params.centre_gauss);
        let cr = Vector3::from(rot.params.centre_gauss);
        assert!((r * cb - cr).norm() < 1e-9);
        for (p, q) in pts.iter().zip(&rotated).take(50) {
            let nb = norm(base.params.apply(*p));
            let nr = norm(rot.params.apply(*q));
            assert!((nb - nr).abs() < 1e-9);
        }
    }

    #[test]
    fn round_trip_from_a_known_u_and_c() {
        // Data generated from a known symmetric W and c: m = W⁻¹ u + c for unit u.
        let w = Matrix3::new(2.2, 0.1, -0.05, 0.1, 1.9, 0.08, -0.05, 0.08, 2.05);
        let w_inv = w.try_inverse().unwrap();
        let c = Vector3::new(0.05, -0.2, 0.3);
        let pts: Vec<[f64; 3]> = sphere_directions(300)
            .into_iter()
            .map(|u| {
                let m = w_inv * Vector3::from(u) + c;
                [m.x, m.y, m.z]
            })
            .collect();
        let cal = fit(&pts, &FitOptions::default()).unwrap();
        let we = Matrix3::from_fn(|i, j| cal.params.matrix[i][j]);
        assert!((we - w).abs().max() < 1e-6, "{we} vs {w}");
        assert!((Vector3::from(cal.params.centre_gauss) - c).norm() < 1e-9);
        assert!(cal.stats.residual_rms < 1e-9);
    }

    #[test]
    fn outliers_are_rejected_and_counted() {
        let a = MagModel::default().soft_iron;
        let c = [0.12, -0.09, 0.05];
        let mut pts = synthetic(&a, c, 500, 12);
        // 10 readings next to a steel tool: +0.2 G.
        for p in pts.iter_mut().step_by(50) {
            p[0] += 0.2;
        }
        let cal = fit(&pts, &FitOptions::default()).unwrap();
        assert_eq!(cal.stats.outliers, 10);
        assert!(cal.stats.residual_rms < 0.01);
    }

    #[test]
    fn calibration_files_round_trip_and_bad_ones_are_refused() {
        let a = MagModel::default().soft_iron;
        let cal = fit(
            &synthetic(&a, [0.1, 0.0, 0.0], 300, 13),
            &FitOptions::default(),
        )
        .unwrap();
        let file = cal.to_file("unit test", 1090);
        let text = file.to_toml().unwrap();
        assert!(text.starts_with("# agriloc magnetometer calibration"));
        let back = CalibrationFile::parse("t.toml", &text).unwrap();
        assert_eq!(back, file);
        assert_eq!(back.params(), cal.params);
        let bad = text.replace("format = \"agriloc-mag-calibration v1\"", "format = \"x\"");
        assert!(
            CalibrationFile::parse("t.toml", &bad)
                .unwrap_err()
                .contains("format")
        );
        let bad = format!("{text}\nextra = 1\n");
        let e = CalibrationFile::parse("t.toml", &bad).unwrap_err();
        assert!(e.contains("unknown field"), "{e}");
        let mut neg = file.clone();
        neg.matrix[0][0] = -neg.matrix[0][0];
        let e = CalibrationFile::parse("t.toml", &neg.to_toml().unwrap()).unwrap_err();
        assert!(e.contains("determinant"), "{e}");
    }

    #[test]
    fn utc_dates() {
        assert_eq!(utc_iso8601(0), "1970-01-01T00:00:00Z");
        assert_eq!(utc_iso8601(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(utc_iso8601(1_735_689_599), "2024-12-31T23:59:59Z");
    }

    #[test]
    fn tilt_error_is_about_theta_tan_i() {
        // I = 64°: tan I = 2.05, so 1° of pitch costs ≈ 2° of heading at east/west.
        let i = 64.0;
        for tilt in [1.0, 2.0, 5.0, 10.0] {
            let max = tilt_heading_error_max_deg(tilt, i);
            let at_east = tilt_heading_error_deg(90.0, tilt, i).abs();
            assert!((max - at_east).abs() < 1e-9, "{tilt}: {max} vs {at_east}");
            let approx = tilt * i.to_radians().tan();
            assert!(
                (max - approx).abs() / approx < 0.08,
                "{tilt}: {max} vs {approx}"
            );
            // Facing north or south, a pitch changes nothing.
            assert!(tilt_heading_error_deg(0.0, tilt, i).abs() < 1e-9);
        }
        assert!((tilt_heading_error_max_deg(1.0, 64.0) - 2.05).abs() < 0.01);
    }
}
