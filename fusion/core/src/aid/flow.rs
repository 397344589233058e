//! PX4Flow: metric ground velocity of the sensor point, and its gyro z as yaw rate.
//!
//! * Velocity model (fusion.md §2.3b, metric form): `h = k_f·[v − ω·r_y, ω·r_x]` in FLU: the
//!   `ω × r` term is what makes flow "bad during rotation" when it is ignored.
//! * Noise: `σ_LOS = los_noise·255/quality` (PX4 weights by quality too, linearly), times
//!   the ground distance for the metric form, times √(nominal/window) for the window length.
//! * Checks per sample: stale frame, sonar, quality (bad light), integration window (the
//!   producer's flag), line-of-sight rate. Usable samples are averaged time-weighted
//!   `decimation` at a time (250 → 50 Hz).
//! * Gate: 3 SD per axis on the prior; if either axis fails, both are rejected (PX4). Axes are
//!   fused sequentially, Y re-evaluated after X.
//! * Gyro: `h = ω + b_g` (or `h = ω` for a reading of zero counts, see
//!   `FlowConfig::gyro_quantum_rad`), two samples per update, effectively ungated. The
//!   firmware truncates each read's integral toward zero (i2c.c `update_TX_buffer`, C float
//!   → int16), so a reading of c ≠ 0 counts means |integral| ∈ [|c|, |c|+1) counts: it is
//!   taken at the middle of that interval ([`gyro_rate`]), which removes the ~0.0125 rad/s
//!   pull toward zero a 250 Hz read cadence otherwise gives (7° per 180° headland turn,
//!   `cargo run --release -p agriloc-px4flow --example yaw_rate`).
//! * Without GNSS speed information the scale and the position are consider states in the
//!   velocity update (see `fuse_flow`).

use crate::aid::consistency::AdaptiveNoise;
use crate::aid::{AidRecord, Outcome, Unusable, fuse_scalar, row};
use crate::config::FlowConfig;
use crate::ekf::{Ekf, NumericalFault};
use crate::input::FlowMeas;
use crate::state::{BG, KF, PSI, PX, PY, V, W, wrap_pi};

/// Per-sample flow checks; the velocity σ per axis (m/s) when usable.
pub fn check_flow(cfg: &FlowConfig, m: &FlowMeas) -> Result<f64, Unusable> {
    if m.stale {
        return Err(Unusable::Stale);
    }
    let d = m.ground_distance_m;
    if m.sonar_invalid || !(d >= cfg.min_ground_distance_m && d <= cfg.max_ground_distance_m) {
        return Err(Unusable::Sonar);
    }
    if m.quality < cfg.min_quality {
        return Err(Unusable::LowQuality);
    }
    if m.bad_interval || !(m.integration_s > 0.0 && m.integration_s <= MAX_WINDOW_S) {
        return Err(Unusable::Interval);
    }
    let [vx, vy] = m.velocity_body_mps;
    let v_max = cfg.max_los_rate_rps * d;
    if !(vx * vx + vy * vy <= v_max * v_max) {
        return Err(Unusable::TooFast);
    }
    let sigma_los = cfg.los_noise_rps * 255.0 / f64::from(m.quality.max(cfg.min_quality).max(1));
    Ok(sigma_los * d * window_noise_factor(cfg, m.integration_s))
}

/// ECL's longest accepted integration window.
const MAX_WINDOW_S: f64 = 0.2;

/// Noise of an integral over `window_s` relative to one over the nominal window: per-frame
/// errors add up as √frames, the rate divides by the window, so σ ∝ 1/√window.
fn window_noise_factor(cfg: &FlowConfig, window_s: f64) -> f64 {
    libm::sqrt(cfg.nominal_interval_s / window_s)
}

/// The yaw rate a gyro reading stands for, whether it read zero counts, and the width of the
/// interval the true integral lies in (rad). The firmware's truncation leaves the true
/// integral anywhere in [c, c + 1) counts for c > 0 (mirrored for c < 0): its middle is
/// c + ½·sign(c). Zero counts cover (−1, 1): the rate is taken as 0.
pub fn gyro_rate(cfg: &FlowConfig, m: &FlowMeas) -> (f64, bool, f64) {
    let q = cfg.gyro_quantum_rad;
    let t = m.integration_s;
    if !(q > 0.0 && t > 0.0) {
        return (m.yaw_rate_rps, m.yaw_rate_rps == 0.0, q);
    }
    let counts = libm::round(m.yaw_rate_rps * t / q);
    match (counts == 0.0, cfg.gyro_truncated) {
        (true, true) => (0.0, true, 2.0 * q),
        (false, true) => ((counts + 0.5 * counts.signum()) * q / t, false, q),
        (zero, false) => (m.yaw_rate_rps, zero, q),
    }
}

/// The sensor-point velocity a flow reading stands for (m/s, FLU). The firmware truncates the
/// flow integrals toward zero like the gyro's (`FlowConfig::gyro_truncated`, one count =
/// `gyro_quantum_rad`): an axis reading c ≠ 0 whole counts means |integral| ∈ [|c|, |c|+1)
/// counts, taken at its middle c + ½·sign(c). Uncorrected, a 250 Hz read cadence loses half a
/// count per read (≈ 4 mm/s at 0.3 m): in a headland turn the lateral ω·r_x reads ~0.8°/s
/// slow, which the filter takes as gyro bias and turns into a heading error its σ does not
/// cover. An axis that is not a whole number of counts (the gyro's roll/pitch compensation
/// took part), or zero counts, is taken as it is.
pub fn flow_velocity(cfg: &FlowConfig, m: &FlowMeas) -> [f64; 2] {
    let q = cfg.gyro_quantum_rad;
    let (t, d) = (m.integration_s, m.ground_distance_m);
    let count = q * d / t;
    if !(cfg.gyro_truncated && count > 0.0 && count.is_finite()) {
        return m.velocity_body_mps;
    }
    m.velocity_body_mps.map(|v| {
        let c = v / count;
        let whole = libm::round(c);
        if whole != 0.0 && libm::fabs(c - whole) <= 1e-6 {
            (whole + 0.5 * whole.signum()) * count
        } else {
            v
        }
    })
}

/// Per-sample gyro checks (the gyro integrates even in bad light, but not in a stale frame).
pub fn check_gyro(cfg: &FlowConfig, m: &FlowMeas) -> Result<(), Unusable> {
    if m.stale {
        return Err(Unusable::Stale);
    }
    if m.bad_interval || !(m.integration_s > 0.0 && m.integration_s <= MAX_WINDOW_S) {
        return Err(Unusable::Interval);
    }
    if !(m.yaw_rate_rps.abs() <= cfg.max_yaw_rate_rps) {
        return Err(Unusable::TooFast);
    }
    Ok(())
}

/// Running time-weighted mean of usable samples: each sample is a rate integrated over its
/// window, so Σ(rate·T)/ΣT is the rate over the whole span (the integral's rounding errors
/// then partly cancel between the short and long windows, instead of the short ones counting
/// as much as the long ones).
#[derive(Debug, Clone, Copy, Default)]
struct Accumulator {
    n: u32,
    sum: [f64; 2],
    sum_t: f64,
    /// Σ T²·σ² of the rates.
    sum_var: f64,
    t_last_ns: i64,
}

impl Accumulator {
    fn add(&mut self, z: [f64; 2], var: f64, window_s: f64, t_ns: i64) {
        self.n += 1;
        self.sum[0] += z[0] * window_s;
        self.sum[1] += z[1] * window_s;
        self.sum_t += window_s;
        self.sum_var += var * window_s * window_s;
        self.t_last_ns = t_ns;
    }
    /// Whether `count` samples, or the time they stand for at `nominal_s` each, are gathered:
    /// one setting then fits any read cadence (at 250 Hz, 5 reads of 4 ms; at 25 Hz, every
    /// 40 ms read already integrates more than that).
    fn full(&self, count: u32, nominal_s: f64) -> bool {
        self.n >= count || self.sum_t >= f64::from(count) * nominal_s
    }
    /// Mean and variance of the mean.
    fn take(&mut self) -> ([f64; 2], f64, u32) {
        let t = if self.sum_t > 0.0 { self.sum_t } else { 1.0 };
        let out = (
            [self.sum[0] / t, self.sum[1] / t],
            self.sum_var / (t * t),
            self.n,
        );
        *self = Self::default();
        out
    }
}

#[derive(Debug, Clone)]
pub struct FlowAid {
    cfg: FlowConfig,
    pub flow: AidRecord,
    pub gyro: AidRecord,
    flow_acc: Accumulator,
    gyro_acc: Accumulator,
    /// Reference-point speed from the last fused flow measurement (time, m/s), the wheel's
    /// slip reference.
    pub speed_ref: Option<(i64, f64)>,
    /// The reference-point speed this sensor reads (time, m/s, variance), fused or not: the
    /// consistency monitor's flow witness.
    pub witness: Option<(i64, f64, f64)>,
    /// Set by the consistency monitor: the velocity disagrees with the other sources and
    /// is not fused (the gyro is unaffected).
    pub isolated: bool,
    /// Extra velocity variance while the sources conflict (m²/s²).
    pub extra_var: f64,
    /// Set by the consistency monitor when the whole frame is frozen (gyro included).
    pub gyro_isolated: bool,
    adaptive: AdaptiveNoise,
}

impl FlowAid {
    pub fn new(cfg: &FlowConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            flow: AidRecord::default(),
            gyro: AidRecord::default(),
            flow_acc: Accumulator::default(),
            gyro_acc: Accumulator::default(),
            speed_ref: None,
            witness: None,
            isolated: false,
            extra_var: 0.0,
            gyro_isolated: false,
            adaptive: AdaptiveNoise::new(&cfg.adaptive),
        }
    }

    pub fn config(&self) -> &FlowConfig {
        &self.cfg
    }

    /// Counts a sample that arrived before the filter was initialised.
    pub fn not_initialised(&mut self) {
        self.flow.unusable(Unusable::NotInitialised, 1);
        self.gyro.unusable(Unusable::NotInitialised, 1);
    }

    /// Processes one sample at the filter time `t_ns` (the state is already predicted there).
    /// Returns the change of [x, y, ψ] caused by what was fused.
    /// `scale_observable`: an independent speed (GNSS) was fused recently, so the flow scale
    /// may be estimated.
    pub fn process(
        &mut self,
        ekf: &mut Ekf,
        m: &FlowMeas,
        t_ns: i64,
        scale_observable: bool,
    ) -> [f64; 3] {
        let before = [ekf.x[PX], ekf.x[PY], ekf.x[PSI]];
        if !self.cfg.enabled {
            self.flow.unusable(Unusable::Disabled, 1);
            self.gyro.unusable(Unusable::Disabled, 1);
            return [0.0; 3];
        }
        match check_gyro(&self.cfg, m) {
            Ok(()) if self.gyro_isolated => {
                self.gyro_acc = Accumulator::default();
                self.gyro.rejected(t_ns, Outcome::Isolated, 1);
            }
            Ok(()) => {
                let t = m.integration_s;
                let white = self.cfg.gyro_noise_rps * window_noise_factor(&self.cfg, t);
                // Truncation leaves the integral uniform over one count ([c, c+1)) or, for a
                // zero reading, over two ((−1, 1)).
                let (rate, zero, width) = gyro_rate(&self.cfg, m);
                let quant = width / (t * libm::sqrt(12.0));
                // Zero counts: the bias is below the resolution and absent from the reading.
                self.gyro_acc.add(
                    [rate, if zero { 0.0 } else { 1.0 }],
                    white * white + quant * quant,
                    t,
                    t_ns,
                );
                if self
                    .gyro_acc
                    .full(self.cfg.gyro_decimation, self.cfg.nominal_interval_s)
                {
                    self.fuse_gyro(ekf, t_ns);
                }
            }
            Err(why) => self.gyro.unusable(why, 1),
        }
        let gap_ns = (3.0 * self.cfg.nominal_interval_s * 1e9) as i64;
        match check_flow(&self.cfg, m) {
            Ok(sigma) => {
                if self.flow_acc.n > 0 && t_ns - self.flow_acc.t_last_ns > gap_ns {
                    self.fuse_flow(ekf, t_ns, scale_observable);
                }
                self.flow_acc.add(
                    flow_velocity(&self.cfg, m),
                    sigma * sigma,
                    m.integration_s,
                    t_ns,
                );
                if self
                    .flow_acc
                    .full(self.cfg.decimation, self.cfg.nominal_interval_s)
                {
                    self.fuse_flow(ekf, t_ns, scale_observable);
                }
            }
            Err(why) => {
                self.flow.unusable(why, 1);
                // Fuse what was gathered before the sample went bad.
                if self.flow_acc.n > 0 {
                    self.fuse_flow(ekf, t_ns, scale_observable);
                }
            }
        }
        [
            ekf.x[PX] - before[0],
            ekf.x[PY] - before[1],
            wrap_pi(ekf.x[PSI] - before[2]),
        ]
    }

    fn fuse_gyro(&mut self, ekf: &mut Ekf, t_ns: i64) {
        let (z, r, n) = self.gyro_acc.take();
        // z[1]: the fraction of the averaged readings in which the bias is visible.
        let bias_share = z[1];
        let h = row(&[(W, 1.0), (BG, bias_share)]);
        let nu = z[0] - (ekf.x[W] + bias_share * ekf.x[BG]);
        let s = ekf.innovation_variance(&h, r);
        let gate = self.cfg.gyro_gate_sd;
        let ratio = nu * nu / (gate * gate * s);
        self.gyro
            .tested(t_ns, [z[0], 0.0], [r, 0.0], [nu, 0.0], [s, 0.0], ratio);
        if !(ratio <= 1.0) {
            self.gyro.rejected(t_ns, Outcome::Gate, n);
            return;
        }
        match fuse_scalar(ekf, &h, nu, r, &[]) {
            Ok(()) => self.gyro.fused(t_ns, n),
            Err(NumericalFault) => self.gyro.fault(),
        }
    }

    fn model(&self, ekf: &Ekf) -> ([f64; 2], crate::state::Vec9, crate::state::Vec9) {
        let [rx, ry] = self.cfg.position_m;
        let (v, w, k) = (ekf.x[V], ekf.x[W], ekf.x[KF]);
        let vs = [v - w * ry, w * rx];
        let hx = row(&[(V, k), (W, -k * ry), (KF, vs[0])]);
        let hy = row(&[(W, k * rx), (KF, vs[1])]);
        ([k * vs[0], k * vs[1]], hx, hy)
    }

    /// The factor the innovations put on the nominal velocity noise variance.
    pub fn noise_factor(&self) -> f64 {
        self.adaptive.factor()
    }

    fn fuse_flow(&mut self, ekf: &mut Ekf, t_ns: i64, scale_observable: bool) {
        let (z, r_nominal, n) = self.flow_acc.take();
        let [_, ry] = self.cfg.position_m;
        let k = ekf.x[KF];
        let speed = z[0] / k + ekf.x[W] * ry;
        let scale_sd = libm::sqrt(ekf.p[(KF, KF)].max(0.0)) / k;
        self.witness = Some((
            t_ns,
            speed,
            r_nominal * self.adaptive.factor() / (k * k) + (speed * scale_sd) * (speed * scale_sd),
        ));
        let r = r_nominal * self.adaptive.factor() + self.extra_var;
        let (h, hx, hy) = self.model(ekf);
        let nu = [z[0] - h[0], z[1] - h[1]];
        let sx = ekf.innovation_variance(&hx, r);
        let sy = ekf.innovation_variance(&hy, r);
        let g2 = self.cfg.gate_sd * self.cfg.gate_sd;
        let ratio = (nu[0] * nu[0] / (g2 * sx)).max(nu[1] * nu[1] / (g2 * sy));
        self.flow.tested(t_ns, z, [r, r], nu, [sx, sy], ratio);
        if self.isolated {
            self.flow.rejected(t_ns, Outcome::Isolated, n);
            return;
        }
        self.adaptive.add(nu[0], sx - r, r_nominal);
        self.adaptive.add(nu[1], sy - r, r_nominal);
        if !(ratio <= 1.0) {
            // Either axis failing rejects both (PX4).
            self.flow.rejected(t_ns, Outcome::Gate, n);
            return;
        }
        // Without an independent speed only the product k_f·v is observable, yet a first-order
        // EKF linearised at the noisy speed estimate "learns" the scale (and, through the
        // position–scale correlation, moves the position) with a bias of the order of the
        // speed variance per update: a drift of cm/s when the scale is uncalibrated. So the
        // scale and the position are then consider states (Schmidt): their uncertainty is
        // carried and updated exactly by the Joseph form, their gain is zero.
        let consider: &[usize] = if scale_observable { &[] } else { &[KF, PX, PY] };
        let fused = fuse_scalar(ekf, &hx, nu[0], r, consider).and_then(|()| {
            let (h, _, hy) = self.model(ekf);
            fuse_scalar(ekf, &hy, z[1] - h[1], r, consider)
        });
        match fused {
            Ok(()) => {
                self.flow.fused(t_ns, n);
                self.speed_ref = Some((t_ns, z[0] / ekf.x[KF] + ekf.x[W] * ry));
            }
            Err(NumericalFault) => self.flow.fault(),
        }
    }
}

/// The reference-point speed and yaw rate a flow sample implies under the current scale and
/// bias estimates (the output predictor's input): `None` for a part that is not usable.
pub fn sample_motion(
    cfg: &FlowConfig,
    m: &FlowMeas,
    k_f: f64,
    b_g: f64,
) -> (Option<f64>, Option<f64>) {
    let w = check_gyro(cfg, m).ok().map(|()| {
        // A zero reading carries no bias (see `FlowConfig::gyro_quantum_rad`).
        match gyro_rate(cfg, m) {
            (_, true, _) => 0.0,
            (rate, false, _) => rate - b_g,
        }
    });
    let v = check_flow(cfg, m).ok().map(|_| {
        // v_s,x = k_f (v − ω r_y)  ⇒  v = v_s,x / k_f + ω r_y
        let w_for_arm = w.unwrap_or(0.0);
        flow_velocity(cfg, m)[0] / k_f + w_for_arm * cfg.position_m[1]
    });
    (v, w)
}

/// Whether a not-yet-fused flow sample may drive the output predictor: its speed within
/// 4 SD of its own noise plus up to 3 SD (at most 0.2 m/s) of the delayed state's speed, plus
/// what an acceleration of `accel_mps2` changes over `dt_s`. A sensor that freezes or lies
/// would otherwise move the published pose before the filter (200 ms behind) has seen a single
/// one of its samples. (The state's own σ alone is no bound: between speed updates its random
/// walk opens it to tenths of m/s within 0.1 s.)
pub fn plausible_for_output(
    cfg: &FlowConfig,
    m: &FlowMeas,
    k_f: f64,
    v_state: f64,
    var_v: f64,
    dt_s: f64,
    accel_mps2: f64,
) -> bool {
    let Ok(sigma) = check_flow(cfg, m) else {
        return true; // not used for speed by the predictor anyway
    };
    let v = flow_velocity(cfg, m)[0] / k_f;
    let bound = 4.0 * sigma + (3.0 * libm::sqrt(var_v.max(0.0))).min(0.2) + accel_mps2 * dt_s.abs();
    (v - v_state).abs() <= bound
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::{Mat9, Vec9};

    pub(crate) fn sample(v: [f64; 2], w: f64, q: u8) -> FlowMeas {
        FlowMeas {
            velocity_body_mps: v,
            yaw_rate_rps: w,
            quality: q,
            ground_distance_m: 0.3,
            integration_s: 0.004,
            stale: false,
            sonar_invalid: false,
            bad_interval: false,
        }
    }

    fn ekf(v: f64, w: f64) -> Ekf {
        let mut x = Vec9::zeros();
        x[V] = v;
        x[W] = w;
        x[KF] = 1.0;
        x[7] = 1.0;
        let mut p = Mat9::identity() * 1e-4;
        p[(V, V)] = 0.25;
        p[(W, W)] = 0.25;
        p[(KF, KF)] = 0.0025;
        Ekf::new(x, p, 0)
    }

    #[test]
    fn noise_follows_quality_and_bad_samples_are_refused() {
        let cfg = FlowConfig::default();
        let good = check_flow(&cfg, &sample([0.5, 0.0], 0.0, 255)).unwrap();
        let q_min = cfg.min_quality;
        let poor = check_flow(&cfg, &sample([0.5, 0.0], 0.0, q_min)).unwrap();
        assert!((good - cfg.los_noise_rps * 0.3).abs() < 1e-12);
        let expected = cfg.los_noise_rps * 255.0 / f64::from(q_min) * 0.3;
        assert!((poor - expected).abs() < 1e-12);
        for q in [0, q_min - 1] {
            assert_eq!(
                check_flow(&cfg, &sample([0.5, 0.0], 0.0, q)),
                Err(Unusable::LowQuality)
            );
        }
        let mut s = sample([0.5, 0.0], 0.0, 200);
        s.stale = true;
        assert_eq!(check_flow(&cfg, &s), Err(Unusable::Stale));
        assert_eq!(check_gyro(&cfg, &s), Err(Unusable::Stale));
        let mut s = sample([0.5, 0.0], 0.0, 200);
        s.sonar_invalid = true;
        assert_eq!(check_flow(&cfg, &s), Err(Unusable::Sonar));
        assert!(
            check_gyro(&cfg, &s).is_ok(),
            "the gyro does not need the sonar"
        );
        let mut s = sample([0.5, 0.0], 0.0, 200);
        s.bad_interval = true;
        assert_eq!(check_flow(&cfg, &s), Err(Unusable::Interval));
        assert_eq!(check_gyro(&cfg, &s), Err(Unusable::Interval));
        // A one-frame window (2.5 ms) is normal, just noisier.
        let mut s = sample([0.5, 0.0], 0.0, 255);
        s.integration_s = 0.0025;
        let short = check_flow(&cfg, &s).unwrap();
        assert!((short / good - (0.004f64 / 0.0025).sqrt()).abs() < 1e-12);
        assert_eq!(
            check_flow(&cfg, &sample([1.2, 0.0], 0.0, 200)),
            Err(Unusable::TooFast)
        );
    }

    #[test]
    fn rotation_about_an_offset_sensor_is_modelled_not_rejected() {
        // Turning on the spot: the gyro reads 19 counts per 4 ms (0.475 rad/s), which stands
        // for 19.5 (0.4875 rad/s, the truncation's middle); the sensor 0.25 m ahead moves
        // left at 0.4875 × 0.25 m/s.
        let cfg = FlowConfig::default();
        let mut a = FlowAid::new(&cfg);
        let w = 19.5e-4 / 0.004;
        let mut e = ekf(0.0, w);
        for i in 0..cfg.decimation {
            a.process(
                &mut e,
                &sample([0.0, 0.25 * w], 19e-4 / 0.004, 200),
                i64::from(i) * 4_000_000,
                true,
            );
        }
        assert_eq!(a.flow.last_outcome, Outcome::Fused);
        assert_eq!(a.flow.fused, cfg.decimation);
        assert!(a.flow.innovation[1].abs() < 1e-9, "{:?}", a.flow.innovation);
    }

    #[test]
    fn one_bad_axis_rejects_both() {
        let cfg = FlowConfig::default();
        let mut a = FlowAid::new(&cfg);
        let mut e = ekf(0.5, 0.0);
        e.p[(V, V)] = 1e-6;
        e.p[(W, W)] = 1e-6;
        e.p[(KF, KF)] = 1e-8;
        let v_before = e.x[V];
        for i in 0..cfg.decimation {
            // Forward speed right, lateral 0.3 m/s impossible without yaw rate.
            a.process(
                &mut e,
                &sample([0.5, 0.3], 0.0, 255),
                i64::from(i) * 4_000_000,
                true,
            );
        }
        assert_eq!(a.flow.last_outcome, Outcome::Gate);
        assert_eq!(a.flow.rejected, cfg.decimation);
        assert!(a.flow.test_ratio > 1.0);
        assert_eq!(e.x[V], v_before, "the good axis was not fused either");
    }

    #[test]
    fn gyro_estimates_its_bias_against_a_known_rate() {
        let cfg = FlowConfig::default();
        let mut a = FlowAid::new(&cfg);
        let mut e = ekf(0.0, 0.0);
        e.p[(W, W)] = 1e-8; // yaw rate known to be zero
        e.p[(BG, BG)] = 4e-4;
        // Turning at 0.3 rad/s (known from elsewhere; a real turn wobbles by up to ±0.04
        // rad/s around it, spreading the integrals' fractions over the count) with a 0.004 rad/s bias, read in the 2.5 / 5 ms windows of 250 Hz reads:
        // the firmware truncates each integral toward zero (0.304 × 5 ms = 15.2 counts → 15).
        // Read at the middle of their count the bias comes out; taken as they are the
        // readings lose half a count per window (0.013 rad/s) and it would come out negative.
        e.x[W] = 0.3;
        let mut raw_sum = 0.0;
        for i in 0..500 {
            let t = if i % 5 < 3 { 0.005 } else { 0.0025 };
            // An equidistributed (golden-ratio Weyl) sequence, deterministic.
            let u = (i as f64 * 0.618_033_988_749_894_9) % 1.0;
            let wobble = 0.04 * (2.0 * u - 1.0);
            let c = libm::trunc((0.304 + wobble) * t / 1e-4);
            let mut m = sample([0.0, 0.075], c * 1e-4 / t, 200);
            m.integration_s = t;
            raw_sum += m.yaw_rate_rps - 0.3 - wobble;
            // The wobble is known too: the filter's yaw rate follows it.
            e.x[W] = 0.3 + wobble;
            a.process(&mut e, &m, i * 4_000_000, true);
        }
        assert!(raw_sum / 500.0 < -0.005, "{}", raw_sum / 500.0);
        assert!((e.x[BG] - 0.004).abs() < 1e-3, "{}", e.x[BG]);
        // Straight, the bias is below one count per window: the gyro reads 0 and the bias
        // estimate stays, the yaw rate goes to 0.
        let b = e.x[BG];
        e.p[(W, W)] = 1e-2;
        for i in 500..1000 {
            a.process(&mut e, &sample([0.0, 0.0], 0.0, 200), i * 4_000_000, true);
        }
        assert!((e.x[BG] - b).abs() < 2e-4, "{} vs {b}", e.x[BG]);
        assert!(e.x[W].abs() < 2e-3, "{}", e.x[W]);
    }

    #[test]
    fn truncated_readings_are_taken_at_the_middle_of_their_count() {
        let cfg = FlowConfig::default();
        let at = |c: f64| {
            let mut m = sample([0.0; 2], c * 1e-4 / 0.004, 200);
            m.integration_s = 0.004;
            gyro_rate(&cfg, &m)
        };
        assert_eq!(at(0.0), (0.0, true, 2e-4));
        let (w, zero, width) = at(12.0);
        assert!(!zero && (w - 12.5e-4 / 0.004).abs() < 1e-12, "{w}");
        assert_eq!(width, 1e-4);
        let (w, _, _) = at(-3.0);
        assert!((w + 3.5e-4 / 0.004).abs() < 1e-12, "{w}");
        // A rounding source: taken as it is.
        let cfg = FlowConfig {
            gyro_truncated: false,
            ..cfg
        };
        let mut m = sample([0.0; 2], 12e-4 / 0.004, 200);
        m.integration_s = 0.004;
        assert_eq!(gyro_rate(&cfg, &m), (12e-4 / 0.004, false, 1e-4));
    }

    #[test]
    fn sample_motion_undoes_scale_bias_and_lever_arm() {
        let cfg = FlowConfig {
            position_m: [0.25, 0.1],
            ..FlowConfig::default()
        };
        // 8 counts per 4 ms stand for 8.5 (0.2125 rad/s, the truncation's middle).
        let m = sample([0.5 * 1.02 - 0.0, 0.0], 8e-4 / 0.004, 200);
        let (v, w) = sample_motion(&cfg, &m, 1.02, 0.0125);
        assert!((w.unwrap() - 0.2).abs() < 1e-12);
        // 0.51 m/s over 4 ms at 0.3 m is 68 whole counts of 7.5 mm/s: 68.5 of them.
        let v_s = 68.5 * 1e-4 * 0.3 / 0.004;
        assert!((v.unwrap() - (v_s / 1.02 + 0.2 * 0.1)).abs() < 1e-12);
    }

    #[test]
    fn truncated_flow_integrals_are_taken_at_the_middle_of_their_count() {
        // One count of a 4 ms read at 0.3 m is 1e-4 rad × 0.3 m / 4 ms = 7.5 mm/s. The
        // firmware truncates toward zero: 12 counts forward and −3 lateral stand for 12.5 and
        // −3.5 (at 250 Hz the loss is half a count per read: the lateral ω·r_x of a headland
        // turn read ~0.8°/s slow, and the demo's outage drifted 40 cm off its ellipse).
        let cfg = FlowConfig::default();
        let count = 1e-4 * 0.3 / 0.004;
        let m = sample([12.0 * count, -3.0 * count], 0.0, 200);
        let v = flow_velocity(&cfg, &m);
        assert!((v[0] - 12.5 * count).abs() < 1e-12, "{v:?}");
        assert!((v[1] + 3.5 * count).abs() < 1e-12, "{v:?}");
        let (speed, _) = sample_motion(&cfg, &m, 1.0, 0.0);
        assert!((speed.unwrap() - 12.5 * count).abs() < 1e-12, "{speed:?}");
        // Zero counts, and an axis that is not whole counts (the roll/pitch compensation
        // took part), are taken as they are; so is a rounding source.
        let m = sample([0.0, 2.3 * count], 0.0, 200);
        assert_eq!(flow_velocity(&cfg, &m), m.velocity_body_mps);
        let rounding = FlowConfig {
            gyro_truncated: false,
            ..cfg
        };
        let m = sample([12.0 * count, 0.0], 0.0, 200);
        assert_eq!(flow_velocity(&rounding, &m), m.velocity_body_mps);
    }
}
