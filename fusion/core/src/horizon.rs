//! The delayed horizon: the EKF state lives at `t_now − H` and every measurement is fused
//! there, in the total input order, after predicting exactly to its time.
//!
//! Predictions split at the fixed grid (multiples of the step) and at measurement times only,
//! never at step times, so the delayed state after consuming a set of measurements does not
//! depend on when the steps happened: the same inputs give the same state, bit for bit.

use crate::aid::consistency::{SpeedMonitor, SpeedSource};
use crate::aid::flow::FlowAid;
use crate::aid::gnss::GnssAid;
use crate::aid::mag::MagAid;
use crate::aid::wheel::WheelAid;
use crate::aid::{AidRecord, Unusable};
use crate::buffer::Entry;
use crate::config::{FusionConfig, s_to_ns};
use crate::ekf::Ekf;
use crate::input::{FlowMeas, GnssMeas, MeasurementKind, Sensor};
use crate::state::{BG, BPSI, KF, KW, Mat9, N, PSI, PX, PY, V, Vec9, W, sin_cos, wrap_pi};

/// A single prediction longer than this means the input stopped for a minute: the filter
/// starts over instead of dead-reckoning blind (and instead of spinning through the grid).
const MAX_PREDICT_GAP_NS: i64 = 60_000_000_000;

/// Flow samples consumed at the horizon that the output predictor may still need (those
/// between the state time and the horizon time: at most one step's worth).
pub const RECENT_FLOW: usize = 16;

/// The filter at the horizon and everything that feeds it.
#[derive(Debug, Clone)]
pub struct DelayedFilter {
    step_ns: i64,
    /// Process noise spectral densities squared, per state.
    q: [f64; N],
    /// Magnetometer- and gyro-bias noise per radian turned (rad²/rad, (rad/s)²/rad).
    q_bpsi_turn: f64,
    q_bg_turn: f64,
    /// Variances used when a numerical fault forces a covariance reset.
    fallback_var: [f64; N],
    init_cfg: crate::config::InitConfig,
    mag_noise_rad: f64,
    pub ekf: Ekf,
    pub initialised: bool,
    /// The heading has been observed since initialisation: a magnetometer heading fused, or
    /// a GNSS velocity fused at ≥ `init.course_min_speed_mps` (its course is a heading). The
    /// heading a filter starts with (one magnetometer sample, possibly uncalibrated, or one
    /// course) is a guess until then.
    pub yaw_observed: bool,
    /// Initialised from GNSS alone without a heading (at rest, no magnetometer): the position
    /// follows each fix and the heading is unknown until the course over ground gives one.
    pub heading_unknown: bool,
    /// Time up to which measurements have been consumed (≥ `ekf.t_ns`).
    pub t_consumed_ns: i64,
    pub gnss: GnssAid,
    pub flow: FlowAid,
    pub mag: MagAid,
    pub wheel: WheelAid,
    /// Cross-source speed consistency: isolation and conflict.
    pub consistency: SpeedMonitor,
    /// Change of [x, y, ψ] made by updates since the last [`DelayedFilter::take_correction`].
    correction: [f64; 3],
    /// Position resets since the last take (their jump is reported, not smoothed).
    reset_happened: bool,
    pub cov_resets: u32,
    /// Full restarts (non-finite state, or a minute without input).
    pub restarts: u32,
    pub t_last_abs_fix_ns: i64,
    /// Last fusion of GNSS speed information (fixed position or velocity).
    t_last_gnss_speed_ns: i64,
    scale_window_ns: i64,
    scale_min_speed_mps: f64,
    gnss_speed_ref: Option<(i64, f64)>,
    /// Newest measurement time consumed per sensor.
    pub watermark_ns: [i64; 4],
    recent_flow: [(i64, FlowMeas); RECENT_FLOW],
    recent_len: usize,
    recent_head: usize,
}

impl DelayedFilter {
    pub fn new(cfg: &FusionConfig) -> Self {
        let p = &cfg.process;
        let sq = |v: f64| v * v;
        let q = [
            sq(p.position_mps_rthz),
            sq(p.position_mps_rthz),
            0.0,
            sq(p.accel_mps2_rthz),
            sq(p.yaw_accel_rps2_rthz),
            sq(p.gyro_bias_rps_rthz),
            sq(p.flow_scale_rthz),
            sq(p.wheel_scale_rthz),
            sq(p.mag_bias_rad_rthz),
        ];
        let i = &cfg.init;
        let fallback_var = [
            1.0,
            1.0,
            sq(i.course_heading_sigma_rad),
            sq(i.speed_sigma_mps),
            sq(i.yaw_rate_sigma_rps),
            sq(i.gyro_bias_sigma_rps),
            sq(i.flow_scale_sigma),
            sq(i.wheel_scale_sigma),
            sq(i.mag_bias_sigma_rad),
        ];
        let idle_flow = FlowMeas {
            velocity_body_mps: [0.0; 2],
            yaw_rate_rps: 0.0,
            quality: 0,
            ground_distance_m: 0.0,
            integration_s: 0.0,
            stale: true,
            sonar_invalid: true,
            bad_interval: false,
        };
        Self {
            step_ns: i64::from(cfg.step_us) * 1000,
            q,
            q_bpsi_turn: sq(p.mag_bias_turn_rad_rtrad),
            q_bg_turn: sq(p.gyro_bias_turn_rps_rtrad),
            fallback_var,
            init_cfg: cfg.init.clone(),
            mag_noise_rad: cfg.mag.heading_noise_rad,
            ekf: Ekf::new(Vec9::zeros(), Mat9::identity(), i64::MIN),
            initialised: false,
            yaw_observed: false,
            heading_unknown: false,
            t_consumed_ns: i64::MIN,
            gnss: GnssAid::new(&cfg.gnss),
            flow: FlowAid::new(&cfg.flow),
            mag: MagAid::new(&cfg.mag),
            wheel: WheelAid::new(&cfg.wheel),
            consistency: SpeedMonitor::new(&cfg.consistency),
            correction: [0.0; 3],
            reset_happened: false,
            cov_resets: 0,
            restarts: 0,
            t_last_abs_fix_ns: i64::MIN,
            t_last_gnss_speed_ns: i64::MIN,
            scale_window_ns: s_to_ns(cfg.scale_estimation_window_s),
            scale_min_speed_mps: cfg.scale_estimation_min_speed_mps,
            gnss_speed_ref: None,
            watermark_ns: [i64::MIN; 4],
            recent_flow: [(i64::MIN, idle_flow); RECENT_FLOW],
            recent_len: 0,
            recent_head: 0,
        }
    }

    /// Process noise spectral densities squared, per state (the output predictor propagates
    /// its covariance with the same values).
    pub fn process_noise(&self) -> &[f64; N] {
        &self.q
    }

    /// The corrections made since the last call, and whether a position reset happened.
    pub fn take_correction(&mut self) -> ([f64; 3], bool) {
        let c = self.correction;
        let r = self.reset_happened;
        self.correction = [0.0; 3];
        self.reset_happened = false;
        (c, r)
    }

    fn add_correction(&mut self, d: [f64; 3]) {
        self.correction[0] += d[0];
        self.correction[1] += d[1];
        self.correction[2] += d[2];
    }

    /// Consumed flow samples newer than the state time, oldest first.
    pub fn recent_flow(&self) -> impl Iterator<Item = &(i64, FlowMeas)> {
        let start = (self.recent_head + RECENT_FLOW - self.recent_len) % RECENT_FLOW;
        let t_state = self.ekf.t_ns;
        (0..self.recent_len)
            .map(move |i| &self.recent_flow[(start + i) % RECENT_FLOW])
            .filter(move |(t, _)| *t > t_state)
    }

    fn remember_flow(&mut self, t_ns: i64, m: &FlowMeas) {
        self.recent_flow[self.recent_head] = (t_ns, *m);
        self.recent_head = (self.recent_head + 1) % RECENT_FLOW;
        self.recent_len = (self.recent_len + 1).min(RECENT_FLOW);
    }

    /// Predicts the state to `t_ns` along the grid (no-op before initialisation).
    pub fn predict_to(&mut self, t_ns: i64) {
        if !self.initialised || t_ns <= self.ekf.t_ns {
            return;
        }
        if t_ns - self.ekf.t_ns > MAX_PREDICT_GAP_NS {
            self.restart();
            return;
        }
        while self.ekf.t_ns < t_ns {
            let next_grid = (self.ekf.t_ns.div_euclid(self.step_ns) + 1) * self.step_ns;
            let end = next_grid.min(t_ns);
            let dt = (end - self.ekf.t_ns) as f64 * 1e-9;
            let mut q = self.q;
            let turn_rate = self.ekf.x[W].abs();
            q[BPSI] += self.q_bpsi_turn * turn_rate;
            q[BG] += self.q_bg_turn * turn_rate;
            self.ekf.predict(dt, &q);
            self.ekf.t_ns = end;
            if self.ekf.condition().is_err() {
                self.numerical_fault();
                if !self.initialised {
                    return;
                }
            }
        }
    }

    /// Advances the state to the last grid point at or before `t_ns` (the horizon), so that
    /// the state time never depends on the step times.
    pub fn advance_to_horizon(&mut self, t_ns: i64) {
        self.t_consumed_ns = self.t_consumed_ns.max(t_ns);
        let grid = t_ns.div_euclid(self.step_ns) * self.step_ns;
        self.predict_to(grid);
    }

    fn numerical_fault(&mut self) {
        self.cov_resets = self.cov_resets.saturating_add(1);
        if self.ekf.x.iter().all(|v| v.is_finite()) {
            self.ekf.reset_covariance(&self.fallback_var);
        } else {
            self.restart();
        }
    }

    /// Forgets the state; the next usable GNSS fix initialises again.
    fn restart(&mut self) {
        self.restarts = self.restarts.saturating_add(1);
        self.initialised = false;
        self.yaw_observed = false;
        self.heading_unknown = false;
        self.t_last_abs_fix_ns = i64::MIN;
        self.recent_len = 0;
    }

    fn faults(&self) -> u32 {
        self.gnss.pos.faults
            + self.gnss.vel.faults
            + self.flow.flow.faults
            + self.flow.gyro.faults
            + self.mag.record.faults
            + self.wheel.record.faults
    }

    /// Consumes one measurement: predicts to its fuse time, then fuses it.
    pub fn process(&mut self, e: &Entry) {
        let t = e.t_fuse_ns;
        let sensor = e.m.sensor();
        let w = &mut self.watermark_ns[sensor.index()];
        *w = (*w).max(e.m.t_meas_ns);
        self.t_consumed_ns = self.t_consumed_ns.max(t);
        self.predict_to(t);
        let faults_before = self.faults();
        match &e.m.kind {
            MeasurementKind::Gnss(g) => self.process_gnss(g, t),
            // While the heading is unknown (GNSS alone so far) the filter only holds the fix:
            // the other sources wait as before initialisation, the magnetometer to start the
            // full initialisation at the next fix.
            MeasurementKind::Flow(f) => {
                if self.initialised && !self.heading_unknown {
                    let obs = self.scales_observable(t);
                    self.flow.isolated = self.consistency.is_isolated(SpeedSource::Flow);
                    self.flow.gyro_isolated = self.consistency.gyro_frozen;
                    self.flow.extra_var = self.consistency.conflict_var(t);
                    if crate::aid::flow::check_flow(self.flow.config(), f).is_ok() {
                        self.consistency
                            .observe_flow_raw(t, f.velocity_body_mps, f.yaw_rate_rps);
                    }
                    let d = self.flow.process(&mut self.ekf, f, t, obs);
                    if let Some((tw, v, var)) = self.flow.witness.take() {
                        self.consistency.observe(SpeedSource::Flow, tw, v, var);
                    }
                    self.add_correction(d);
                    self.remember_flow(t, f);
                } else {
                    self.flow.not_initialised();
                }
            }
            MeasurementKind::Mag(m) => {
                if self.initialised && !self.heading_unknown {
                    let fused_before = self.mag.record.fused;
                    let d = self.mag.process(&mut self.ekf, m, t);
                    self.add_correction(d);
                    self.yaw_observed |= self.mag.record.fused != fused_before;
                } else {
                    self.mag.observe_for_init(m, t);
                }
            }
            MeasurementKind::Wheel(wm) => {
                if self.initialised && !self.heading_unknown {
                    let speed_ref = self.speed_ref(t);
                    let obs = self.scales_observable(t);
                    self.wheel.isolated = self.consistency.is_isolated(SpeedSource::Wheel);
                    self.wheel.extra_var = self.consistency.conflict_var(t);
                    let d = self.wheel.process(&mut self.ekf, wm, t, speed_ref, obs);
                    if let Some((tw, v, var)) = self.wheel.witness.take() {
                        self.consistency.observe(SpeedSource::Wheel, tw, v, var);
                    }
                    self.add_correction(d);
                } else {
                    self.wheel.record.unusable(Unusable::NotInitialised, 1);
                }
            }
        }
        if self.faults() != faults_before {
            self.numerical_fault();
        }
        if self.initialised {
            self.cross_check(t);
        }
    }

    /// Runs the speed cross-check and acts on it: an isolated source's pull on the speed and
    /// position is covered by inflating their variances (so that the good sources, GNSS
    /// included, are accepted again instead of gated out); a conflict keeps the speed
    /// variance at least half the disagreement.
    fn cross_check(&mut self, t: i64) {
        let r = self.consistency.tick(t);
        let before = self.ekf.p;
        if let Some((_, consensus, since_s)) = r.newly_isolated {
            let dv = self.ekf.x[V] - consensus;
            self.ekf.p[(V, V)] += dv * dv;
            let dp = dv * since_s;
            self.ekf.p[(PX, PX)] += dp * dp;
            self.ekf.p[(PY, PY)] += dp * dp;
        }
        if r.conflict_delta_mps > 0.0 {
            let h = 0.5 * r.conflict_delta_mps;
            let p = &mut self.ekf.p[(V, V)];
            *p = p.max(h * h);
        }
        if self.ekf.p != before && self.ekf.condition().is_err() {
            self.numerical_fault();
        }
    }

    fn scales_observable(&self, t_ns: i64) -> bool {
        self.t_last_gnss_speed_ns != i64::MIN
            && t_ns - self.t_last_gnss_speed_ns <= self.scale_window_ns
            && self.ekf.x[V].abs() >= self.scale_min_speed_mps
    }

    /// An independent speed of the reference point for the wheel's slip check: the last fused
    /// flow speed (≤ 0.2 s old), else the last GNSS velocity (≤ 0.5 s old).
    fn speed_ref(&self, t_ns: i64) -> Option<f64> {
        let fresh = |r: Option<(i64, f64)>, max_ns: i64| {
            r.filter(|(tr, _)| t_ns - tr <= max_ns).map(|(_, v)| v)
        };
        let flow = fresh(self.flow.speed_ref, 200_000_000)
            .filter(|_| !self.consistency.is_isolated(SpeedSource::Flow));
        let gnss = fresh(self.gnss_speed_ref, 500_000_000)
            .filter(|_| !self.consistency.is_isolated(SpeedSource::Gnss));
        flow.or(gnss)
    }

    fn process_gnss(&mut self, g: &GnssMeas, t: i64) {
        let class = self.gnss.classify(g, t);
        if !self.initialised || self.heading_unknown {
            match class {
                // A heading source (magnetometer, course at speed) initialises fully; without
                // one, GNSS alone gives a position with an unknown heading.
                Ok((_, sigma)) => {
                    if !self.try_initialise(g, sigma, t)
                        && !self.initialise_without_heading(g, sigma, t)
                    {
                        self.gnss.pos.unusable(Unusable::NotInitialised, 1);
                    }
                }
                Err(why) => self.gnss.pos.unusable(why, 1),
            }
            return;
        }
        let (class, sigma) = match class {
            Ok(c) => c,
            Err(why) => {
                self.gnss.pos.unusable(why, 1);
                return;
            }
        };
        use crate::aid::gnss::PositionResult as R;
        match self.gnss.fuse_position(&mut self.ekf, g, class, sigma, t) {
            R::Fused(d) => {
                self.add_correction(d);
                self.t_last_abs_fix_ns = t;
                if class == crate::aid::gnss::FixClass::Fixed
                    && self.gnss.trusted()
                    && self.ekf.x[V].abs() >= self.scale_min_speed_mps
                {
                    self.t_last_gnss_speed_ns = t;
                }
            }
            R::Reset(d) => {
                // Spread by the output predictor like any correction (its delta is reported).
                self.add_correction(d);
                self.reset_happened = true;
                self.t_last_abs_fix_ns = t;
            }
            R::Rejected | R::Fault => {}
        }
        // The receiver's own forward speed, fused or not: the monitor's GNSS witness.
        if let Some(ve) = g.vel_en_mps
            && g.gnss_fix_ok
        {
            let (s, c) = sin_cos(self.ekf.x[PSI]);
            let ly = self.gnss.lever_arm_m()[1];
            let fwd = c * ve[0] + s * ve[1] + self.ekf.x[W] * ly;
            self.consistency
                .observe(SpeedSource::Gnss, t, fwd, g.s_acc_mps * g.s_acc_mps);
        }
        if self.consistency.is_isolated(SpeedSource::Gnss) {
            return;
        }
        if let Some(d) = self.gnss.fuse_velocity(&mut self.ekf, g, t) {
            self.add_correction(d);
            if self.ekf.x[V].abs() >= self.scale_min_speed_mps {
                self.t_last_gnss_speed_ns = t;
            }
            if let Some(ve) = g.vel_en_mps {
                self.yaw_observed |=
                    libm::hypot(ve[0], ve[1]) >= self.init_cfg.course_min_speed_mps;
                // Forward speed of the reference point: R(ψ)ᵀ v_antenna, plus ω·l_y.
                let (s, c) = sin_cos(self.ekf.x[PSI]);
                let ly = self.gnss.lever_arm_m()[1];
                let fwd = c * ve[0] + s * ve[1] + self.ekf.x[W] * ly;
                self.gnss_speed_ref = Some((t, fwd));
            }
        }
    }

    /// Initialises position and heading from a usable fix plus a heading source: the
    /// magnetometer if it was seen within 2 s, else the course over ground at speed.
    fn try_initialise(&mut self, g: &GnssMeas, sigma: f64, t: i64) -> bool {
        let ic = self.init_cfg.clone();
        let sq = |v: f64| v * v;
        let mag = self.mag.candidate.filter(|c| t - c.t_ns <= 2_000_000_000);
        let (psi, var_psi, cov_psi_bpsi) = if let Some(c) = mag {
            let n = if c.calibrated {
                self.mag_noise_rad
            } else {
                ic.uncalibrated_heading_sigma_rad
            };
            let b = sq(ic.mag_bias_sigma_rad);
            // ψ̂ = ψ_mag − b̂_ψ with b̂_ψ = 0: its error is b_ψ + noise, anti-correlated with
            // the bias estimate's error −b_ψ.
            (c.heading_rad, b + sq(n), -b)
        } else if let Some(ve) = g.vel_en_mps {
            if libm::hypot(ve[0], ve[1]) < ic.course_min_speed_mps {
                return false;
            }
            (
                libm::atan2(ve[1], ve[0]),
                sq(ic.course_heading_sigma_rad),
                0.0,
            )
        } else {
            return false;
        };
        let z = [g.enu_m[0], g.enu_m[1]];
        let p0 = self.gnss.reference_point(z, psi);
        let mut x = Vec9::zeros();
        x[PX] = p0[0];
        x[PY] = p0[1];
        x[PSI] = wrap_pi(psi);
        x[KF] = 1.0;
        x[KW] = 1.0;
        let mut p = Mat9::zeros();
        // p = z − R(ψ) l: the heading uncertainty leaks into the position through the lever arm.
        let (s, c) = sin_cos(psi);
        let [lx, ly] = self.gnss.lever_arm_m();
        let j = [-lx * s - ly * c, lx * c - ly * s];
        let r = sq(sigma);
        p[(PX, PX)] = r + j[0] * j[0] * var_psi;
        p[(PY, PY)] = r + j[1] * j[1] * var_psi;
        p[(PX, PY)] = j[0] * j[1] * var_psi;
        p[(PY, PX)] = p[(PX, PY)];
        p[(PSI, PSI)] = var_psi;
        for (k, jk) in [(PX, j[0]), (PY, j[1])] {
            p[(k, PSI)] = -jk * var_psi;
            p[(PSI, k)] = -jk * var_psi;
            p[(k, BPSI)] = -jk * cov_psi_bpsi;
            p[(BPSI, k)] = -jk * cov_psi_bpsi;
        }
        p[(PSI, BPSI)] = cov_psi_bpsi;
        p[(BPSI, PSI)] = cov_psi_bpsi;
        p[(V, V)] = sq(ic.speed_sigma_mps);
        p[(W, W)] = sq(ic.yaw_rate_sigma_rps);
        p[(BG, BG)] = sq(ic.gyro_bias_sigma_rps);
        p[(KF, KF)] = sq(ic.flow_scale_sigma);
        p[(KW, KW)] = sq(ic.wheel_scale_sigma);
        p[(BPSI, BPSI)] = sq(ic.mag_bias_sigma_rad);
        self.ekf = Ekf::new(x, p, t);
        if self.ekf.condition().is_err() {
            return false;
        }
        self.initialised = true;
        self.heading_unknown = false;
        self.yaw_observed = false;
        self.t_last_abs_fix_ns = t;
        self.gnss.pos.fused(t, 1);
        self.recent_len = 0;
        true
    }

    /// GNSS alone, at rest (no magnetometer, no course yet): the filter starts from the fix
    /// with an unknown heading, and follows every later fix the same way until a heading source
    /// appears. The antenna is somewhere on the lever-arm circle around the reference point, so
    /// the reference point is the fix with the circle's exact second moment (|l|²/2 per axis)
    /// added to the fix's variance, plus the motion allowed below the course speed within one
    /// 0.2 s epoch; the heading is uniform (variance π²/3), uncorrelated, and speed and yaw rate
    /// are held at 0 (an unknown heading gives a motion no direction). Not `yaw_observed`.
    fn initialise_without_heading(&mut self, g: &GnssMeas, sigma: f64, t: i64) -> bool {
        let ic = self.init_cfg.clone();
        let sq = |v: f64| v * v;
        let [lx, ly] = self.gnss.lever_arm_m();
        let var_pos = sq(sigma) + 0.5 * (sq(lx) + sq(ly)) + sq(ic.course_min_speed_mps * 0.2);
        let mut x = Vec9::zeros();
        x[PX] = g.enu_m[0];
        x[PY] = g.enu_m[1];
        x[KF] = 1.0;
        x[KW] = 1.0;
        let mut p = Mat9::zeros();
        p[(PX, PX)] = var_pos;
        p[(PY, PY)] = var_pos;
        p[(PSI, PSI)] = sq(core::f64::consts::PI) / 3.0;
        // Below the course speed (else the course would have initialised fully): uniform in
        // [0, course_min_speed].
        p[(V, V)] = sq(ic.course_min_speed_mps) / 3.0;
        p[(W, W)] = sq(ic.yaw_rate_sigma_rps);
        p[(BG, BG)] = sq(ic.gyro_bias_sigma_rps);
        p[(KF, KF)] = sq(ic.flow_scale_sigma);
        p[(KW, KW)] = sq(ic.wheel_scale_sigma);
        p[(BPSI, BPSI)] = sq(ic.mag_bias_sigma_rad);
        if self.initialised {
            // Keep the learned biases and scales; only the pose starts over.
            for k in [BG, KF, KW, BPSI] {
                x[k] = self.ekf.x[k];
                p[(k, k)] = self.ekf.p[(k, k)];
            }
        }
        let mut ekf = Ekf::new(x, p, t);
        if ekf.condition().is_err() {
            return false;
        }
        let first = !self.initialised;
        self.ekf = ekf;
        self.initialised = true;
        self.heading_unknown = true;
        self.yaw_observed = false;
        self.t_last_abs_fix_ns = t;
        self.gnss.pos.fused(t, 1);
        if first {
            self.recent_len = 0;
        }
        true
    }

    /// Records of every aiding source.
    pub fn records(&self) -> AidRecords {
        AidRecords {
            gnss_pos: self.gnss.pos,
            gnss_vel: self.gnss.vel,
            flow: self.flow.flow,
            gyro: self.flow.gyro,
            mag: self.mag.record,
            wheel: self.wheel.record,
        }
    }

    /// The sensor's speed is isolated by the consistency monitor (the magnetometer has no
    /// speed; GNSS only its velocity).
    pub fn is_isolated(&self, s: Sensor) -> bool {
        match s {
            Sensor::Gnss => self.consistency.is_isolated(SpeedSource::Gnss),
            Sensor::Flow => self.consistency.is_isolated(SpeedSource::Flow),
            Sensor::Wheel => self.consistency.is_isolated(SpeedSource::Wheel),
            Sensor::Mag => false,
        }
    }

    /// The record that stands for a sensor in the per-sensor counters.
    pub fn primary_record(&self, s: Sensor) -> &AidRecord {
        match s {
            Sensor::Gnss => &self.gnss.pos,
            Sensor::Flow => &self.flow.flow,
            Sensor::Mag => &self.mag.record,
            Sensor::Wheel => &self.wheel.record,
        }
    }
}

/// Every aiding source's status record (PX4 `estimator_aid_src_*`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AidRecords {
    pub gnss_pos: AidRecord,
    pub gnss_vel: AidRecord,
    pub flow: AidRecord,
    pub gyro: AidRecord,
    pub mag: AidRecord,
    pub wheel: AidRecord,
}
