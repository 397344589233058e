//! # agriloc-scenario — the simulated world
//!
//! A scenario describes a field of crop rows, the ground-truth trajectory through it, and the
//! parameters of each simulated sensor (noise, biases, distortions, outages, slip), all seeded
//! and deterministic. The producers' sim models turn it into the bytes each real device sends;
//! guidance uses its rows; the accuracy benchmark uses its ground truth.
//!
//! Scenarios come from TOML files or from the built-ins ([`Scenario::builtin`]): `demo` (the
//! default, ~2.5 min), `field` (≥ 500 m serpentine with float, no-fix, dropout, slip),
//! `stress` (120 s outage, long bad light, magnetic disturbance), `thesis-straight` (4.27 m at
//! 0.2 m/s, GNSS only at start and stop), and the integrity suite ([`INTEGRITY`]: bumpy ground,
//! long degraded-GNSS stretches, false fixes, a frozen flow sensor, mud), whose hard
//! parameters are drawn per seed ([`Scenario::for_seed`]).

pub mod config;
pub mod ground;
pub mod model;
pub mod rng;
pub mod trajectory;

use serde::Deserialize;

pub use config::{ConfigError, parse_toml};
pub use ground::GroundTilt;
pub use model::*;
pub use rng::{GaussMarkov, Rng};
pub use trajectory::{RowLine, RowRelation, SegmentKind, Trajectory, TruthState, wrap_pi};

/// A complete scenario.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Scenario {
    pub name: String,
    /// Seed of every noise stream (the launcher's `--seed` overrides it).
    pub seed: u64,
    /// How long the scenario runs (s); default: until 5 s after the robot stops.
    pub duration_s: Option<f64>,
    pub datum: Datum,
    pub trajectory: TrajectorySpec,
    pub gnss: GnssModel,
    pub flow: FlowModel,
    pub mag: MagModel,
    pub odom: OdomModel,
    pub truth: TruthModel,
    pub ground: GroundModel,
    /// Parameters drawn per seed (applied by [`Scenario::for_seed`]).
    pub vary: VariationSpec,
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            name: "demo".into(),
            seed: 1,
            duration_s: None,
            datum: Datum::default(),
            trajectory: TrajectorySpec::default(),
            gnss: GnssModel::default(),
            flow: FlowModel::default(),
            mag: MagModel::default(),
            odom: OdomModel::default(),
            truth: TruthModel::default(),
            ground: GroundModel::default(),
            vary: VariationSpec::default(),
        }
    }
}

/// Names of the built-in scenarios.
pub const BUILTIN: [&str; 8] = [
    "demo",
    "field",
    "stress",
    "thesis-straight",
    "bumpy-outage",
    "false-fix",
    "frozen-flow",
    "mud",
];

/// The integrity suite: data the filter was not tuned on (issue 11), each varied per seed.
pub const INTEGRITY: [&str; 4] = ["bumpy-outage", "false-fix", "frozen-flow", "mud"];

/// What every integrity scenario shares: three 60 m rows (≈ 260 s), bumpy ground whose tilt
/// gives the level-assumed magnetometer ≈ 3° of zero-mean heading noise (1.5° RMS roll and
/// pitch × tan 64°), and per seed a flow scale error within ±2 %, a gyro z bias of
/// 0.003–0.005 rad/s, a receiver latency 10–20 ms off the configured one, a float solution
/// wandering by 10–30 cm, and every event shifted by up to ±6 s.
fn integrity_base(name: &str) -> Scenario {
    let mut s = Scenario {
        name: name.into(),
        ..Default::default()
    };
    s.trajectory = TrajectorySpec {
        rows: 3,
        row_length_m: 60.0,
        start_wait_s: 5.0,
        ..Default::default()
    };
    s.ground.tilt_sigma_deg = 1.5;
    s.gnss.windows.clear();
    s.flow.windows.clear();
    s.odom.slips.clear();
    s.gnss.fix_decay_s = 3.0;
    s.vary = VariationSpec {
        event_shift_s: Some([-6.0, 6.0]),
        flow_scale: Some([0.98, 1.02]),
        gyro_bias_z_rps: Some([0.003, 0.005]),
        gnss_latency_error_ms: Some([10.0, 20.0]),
        float_sigma_m: Some([0.10, 0.30]),
        false_fix_offset_m: Some([0.20, 0.40]),
    };
    s
}

/// Start time (s) of headland turn `n` of a trajectory (the turn's first segment).
fn turn_start_s(spec: &TrajectorySpec, n: u32) -> f64 {
    Trajectory::new(spec)
        .ok()
        .and_then(|t| {
            t.segments()
                .iter()
                .find(|s| s.kind == SegmentKind::Turn(n))
                .map(|s| s.t0)
        })
        .unwrap_or(0.0)
}

fn gnss(from_s: f64, to_s: f64, state: RtkState) -> GnssWindow {
    GnssWindow {
        from_s,
        to_s,
        state,
    }
}

/// Size bounds of a scenario, checked before anything is built from it: crop rows, any length
/// (row, spacing, turn radius), and any duration (scenario length, start wait).
pub const MAX_ROWS: u32 = 10_000;
pub const MAX_LENGTH_M: f64 = 10_000.0;
pub const MAX_DURATION_S: f64 = 1e6;

impl Scenario {
    /// A built-in scenario by name.
    pub fn builtin(name: &str) -> Option<Self> {
        let mut s = Self::default();
        match name {
            // The transport showcase: the PX4Flow read at the design's 250 Hz, one fused step
            // per read (`agriloc demo`, `bench latency`, the pipeline tests). Every other
            // scenario reads it at 25 Hz, as a robot should (FlowModel::read_rate_hz).
            "demo" => s.flow.read_rate_hz = 250.0,
            "field" => {
                s.name = "field".into();
                s.trajectory = TrajectorySpec {
                    rows: 6,
                    row_length_m: 90.0,
                    start_wait_s: 5.0,
                    ..Default::default()
                };
                // Row i starts at ≈ 5 + 121.9·i s; turn i spans ≈ [117.5, 126.9] + 121.9·i s.
                s.gnss.windows = vec![
                    GnssWindow {
                        from_s: 150.0,
                        to_s: 180.0,
                        state: RtkState::Float,
                    },
                    // 30 s without a fix, straddling the headland turn after row 2.
                    GnssWindow {
                        from_s: 350.0,
                        to_s: 380.0,
                        state: RtkState::NoFix,
                    },
                ];
                s.flow.windows = vec![
                    FlowWindow {
                        from_s: 200.0,
                        to_s: 203.0,
                        kind: FlowWindowKind::Dropout,
                    },
                    FlowWindow {
                        from_s: 450.0,
                        to_s: 452.0,
                        kind: FlowWindowKind::Dropout,
                    },
                ];
                s.odom.slips = vec![SlipWindow {
                    from_s: 420.0,
                    to_s: 440.0,
                    slip_ratio: 0.20,
                }];
            }
            "stress" => {
                s.name = "stress".into();
                s.trajectory = TrajectorySpec {
                    rows: 3,
                    row_length_m: 90.0,
                    start_wait_s: 5.0,
                    ..Default::default()
                };
                s.gnss.windows = vec![GnssWindow {
                    from_s: 60.0,
                    to_s: 180.0,
                    state: RtkState::NoFix,
                }];
                s.flow.windows = vec![FlowWindow {
                    from_s: 200.0,
                    to_s: 260.0,
                    kind: FlowWindowKind::BadLight,
                }];
                // A parked trailer beside row 2.
                s.mag.disturbances = vec![MagDisturbance {
                    center_m: [50.0, 12.0],
                    radius_m: 8.0,
                    field_gauss: [0.15, -0.10, 0.05],
                }];
                s.odom.slips = vec![SlipWindow {
                    from_s: 100.0,
                    to_s: 110.0,
                    slip_ratio: 0.25,
                }];
            }
            "thesis-straight" => {
                s.name = "thesis-straight".into();
                s.trajectory = TrajectorySpec {
                    rows: 1,
                    row_length_m: 4.27,
                    row_speed_mps: 0.2,
                    start_wait_s: 5.0,
                    ..Default::default()
                };
                // GNSS only while standing at the start and at the stop; flow is the only
                // velocity source (no wheel odometer), as in the study.
                let t_move = 5.0;
                let t_stop = Trajectory::new(&s.trajectory)
                    .map(|t| t.end_time_s())
                    .unwrap_or(27.0);
                s.gnss.windows = vec![GnssWindow {
                    from_s: t_move,
                    to_s: t_stop,
                    state: RtkState::NoFix,
                }];
                s.flow.windows.clear();
                // The study's PX4Flow was not calibrated against GNSS motion (its speed error
                // was the point of its 20 % experiment): a 1 % scale error, the lens
                // focal-length tolerance the filter's 3 % prior is made of. With GNSS only at
                // the ends, nothing calibrates it on this run.
                s.flow.scale_true = 1.01;
                s.odom.enabled = false;
                s.odom.slips.clear();
                s.duration_s = Some(t_stop + 5.0);
            }
            "bumpy-outage" => {
                // The 60 s without RTK fixed: 30 s float, 25 s none, 5 s float, then
                // fixed while the float error decays; 15 s of shade inside the no-fix part;
                // the second headland turn inside it too.
                s = integrity_base(name);
                let t = turn_start_s(&s.trajectory, 1) - 38.0;
                s.gnss.windows = vec![
                    gnss(t, t + 30.0, RtkState::Float),
                    gnss(t + 30.0, t + 55.0, RtkState::NoFix),
                    gnss(t + 55.0, t + 60.0, RtkState::Float),
                ];
                s.flow.windows = vec![FlowWindow::new(t + 33.0, t + 48.0, FlowWindowKind::Shade)];
            }
            "false-fix" => {
                // A wrong integer fix right after reacquisition (20 s without a fix, then
                // 4 s = 20 epochs of "fixed" 20–40 cm off), and one after a short float spell
                // in the middle of a row.
                s = integrity_base(name);
                let t = turn_start_s(&s.trajectory, 0) - 10.0;
                s.gnss.windows = vec![
                    gnss(t, t + 20.0, RtkState::NoFix),
                    gnss(t + 110.0, t + 115.0, RtkState::Float),
                ];
                s.gnss.false_fixes = vec![
                    FalseFixWindow {
                        from_s: t + 20.0,
                        to_s: t + 24.0,
                        offset_m: [0.3, 0.0],
                    },
                    FalseFixWindow {
                        from_s: t + 115.0,
                        to_s: t + 118.0,
                        offset_m: [0.0, 0.3],
                    },
                ];
            }
            "frozen-flow" => {
                // The flow sensor reads zero motion while the robot drives: 20 s with RTK
                // fixed (mid-row), then 10 s inside a 30 s outage across a turn.
                s = integrity_base(name);
                let t = turn_start_s(&s.trajectory, 1);
                s.flow.windows = vec![
                    FlowWindow::new(30.0, 50.0, FlowWindowKind::Frozen),
                    FlowWindow::new(t - 5.0, t + 5.0, FlowWindowKind::Frozen),
                ];
                s.gnss.windows = vec![gnss(t - 15.0, t + 15.0, RtkState::NoFix)];
            }
            "mud" => {
                // A wet headland: the wheel spins (30–45 % slip) for 20 s inside a 30 s
                // outage across the first turn, and slips 25 % for 15 s with RTK fixed.
                s = integrity_base(name);
                let t = turn_start_s(&s.trajectory, 0);
                s.gnss.windows = vec![gnss(t - 15.0, t + 15.0, RtkState::NoFix)];
                s.odom.slips = vec![
                    SlipWindow {
                        from_s: t - 10.0,
                        to_s: t,
                        slip_ratio: 0.30,
                    },
                    SlipWindow {
                        from_s: t,
                        to_s: t + 10.0,
                        slip_ratio: 0.45,
                    },
                    SlipWindow {
                        from_s: t + 80.0,
                        to_s: t + 95.0,
                        slip_ratio: 0.25,
                    },
                ];
            }
            _ => return None,
        }
        Some(s)
    }

    /// This scenario as run with `seed`: every range of [`VariationSpec`] drawn (stream
    /// `VARIATION`, in a fixed order whatever is set, so adding a range does not move the
    /// others) and applied; `vary` is then empty, so resolving again changes nothing.
    pub fn for_seed(&self, seed: u64) -> Self {
        let mut s = self.clone();
        let v = std::mem::take(&mut s.vary);
        let mut rng = Rng::stream(seed, rng::streams::VARIATION);
        let mut draw = |r: Option<[f64; 2]>| {
            let u = rng.uniform();
            let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
            let dir = rng.range(0.0, 2.0 * core::f64::consts::PI);
            r.map(|[lo, hi]| (lo + (hi - lo) * u, sign, dir))
        };
        if let Some((shift, _, _)) = draw(v.event_shift_s) {
            for w in &mut s.gnss.windows {
                w.from_s += shift;
                w.to_s += shift;
            }
            for w in &mut s.gnss.false_fixes {
                w.from_s += shift;
                w.to_s += shift;
            }
            for w in &mut s.flow.windows {
                w.from_s += shift;
                w.to_s += shift;
            }
            for w in &mut s.odom.slips {
                w.from_s += shift;
                w.to_s += shift;
            }
        }
        if let Some((k, _, _)) = draw(v.flow_scale) {
            s.flow.scale_true = k;
        }
        if let Some((b, sign, _)) = draw(v.gyro_bias_z_rps) {
            s.flow.gyro_bias_rps[2] = sign * b;
        }
        if let Some((ms, sign, _)) = draw(v.gnss_latency_error_ms) {
            s.gnss.latency_ms = (s.gnss.latency_ms + sign * ms).max(0.0);
        }
        if let Some((sigma, _, _)) = draw(v.float_sigma_m) {
            s.gnss.float_sigma_m = sigma;
        }
        for w in &mut s.gnss.false_fixes {
            if let Some((m, _, dir)) = draw(v.false_fix_offset_m) {
                w.offset_m = [m * libm::cos(dir), m * libm::sin(dir)];
            }
        }
        s
    }

    /// Loads `spec`: a built-in name, or a path to a TOML file.
    pub fn load(spec: &str) -> Result<Self, ConfigError> {
        if let Some(s) = Self::builtin(spec) {
            return Ok(s);
        }
        let text = std::fs::read_to_string(spec).map_err(|e| ConfigError {
            file: spec.to_owned(),
            line: None,
            column: None,
            field: None,
            message: format!(
                "cannot read scenario ({e}); built-in scenarios are: {}",
                BUILTIN.join(", ")
            ),
        })?;
        Self::from_toml(spec, &text)
    }

    /// Parses and validates a scenario file's text.
    pub fn from_toml(file: &str, text: &str) -> Result<Self, ConfigError> {
        let s: Scenario = parse_toml(file, text)?;
        s.validate(file, Some(text))?;
        Ok(s)
    }

    /// Checks ranges and consistency; errors name the field (and its line when `text` is given).
    pub fn validate(&self, file: &str, text: Option<&str>) -> Result<(), ConfigError> {
        let bad = |field: &str, msg: &str| Err(config::invalid(file, text, field, msg));
        let positive = |v: f64| v.is_finite() && v > 0.0;
        // Sizes first: the trajectory is built from them (rows = 4e9 would take > 8 GB).
        let t = &self.trajectory;
        if !(1..=MAX_ROWS).contains(&t.rows) {
            return bad(
                "trajectory.rows",
                &format!("{} is outside 1..={MAX_ROWS}", t.rows),
            );
        }
        for (name, v, hi) in [
            ("trajectory.row_length_m", t.row_length_m, MAX_LENGTH_M),
            ("trajectory.row_spacing_m", t.row_spacing_m, MAX_LENGTH_M),
            ("trajectory.turn_radius_m", t.turn_radius_m, MAX_LENGTH_M),
            ("trajectory.start_wait_s", t.start_wait_s, MAX_DURATION_S),
        ] {
            if let Err(m) = config::check_range(v, 0.0, hi) {
                return bad(name, &m);
            }
        }
        // Values that no other check covers must at least be numbers (NaN in a file is refused
        // by the parser already; this covers scenarios built in code).
        for (name, vs) in [
            ("trajectory.heading_deg", &[t.heading_deg][..]),
            ("trajectory.start_m", &t.start_m[..]),
            ("gnss.lever_arm_m", &self.gnss.lever_arm_m[..]),
            ("gnss.antenna_height_m", &[self.gnss.antenna_height_m][..]),
            ("flow.position_m", &self.flow.position_m[..]),
            ("flow.yaw_mount_deg", &[self.flow.yaw_mount_deg][..]),
            ("flow.gyro_bias_rps", &self.flow.gyro_bias_rps[..]),
            (
                "flow.gyro_temperature_c",
                &[self.flow.gyro_temperature_c][..],
            ),
            ("mag.hard_iron_gauss", &self.mag.hard_iron_gauss[..]),
            ("mag.declination_deg", &[self.mag.declination_deg][..]),
            ("odom.wheel_lateral_m", &[self.odom.wheel_lateral_m][..]),
        ] {
            if let Err(m) = config::check_finite(vs) {
                return bad(name, &m);
            }
        }
        if let Err(m) = config::check_range(self.mag.inclination_deg, -90.0, 90.0) {
            return bad("mag.inclination_deg", &m);
        }
        for (name, p) in [
            ("flow.i2c_nack_probability", self.flow.i2c_nack_probability),
            (
                "flow.i2c_corrupt_probability",
                self.flow.i2c_corrupt_probability,
            ),
            (
                "flow.bad_light_invalid_fraction",
                self.flow.bad_light_invalid_fraction,
            ),
            ("mag.nack_probability", self.mag.nack_probability),
            ("odom.bounce_probability", self.odom.bounce_probability),
        ] {
            if let Err(m) = config::check_range(p, 0.0, 1.0) {
                return bad(name, &format!("a probability: {m}"));
            }
        }
        if let Some(d) = self.duration_s
            && let Err(m) = config::check_range(d, 0.0, MAX_DURATION_S)
        {
            return bad("duration_s", &m);
        }
        if let Err(e) = Trajectory::new(&self.trajectory) {
            return bad(e.field, &e.message);
        }
        if let Some(d) = self.duration_s
            && !positive(d)
        {
            return bad("duration_s", "must be > 0");
        }
        if !(self.datum.lat_deg.abs() <= 90.0
            && self.datum.lon_deg.abs() <= 180.0
            && self.datum.height_m.is_finite())
        {
            return bad(
                "datum",
                "latitude must be within ±90°, longitude within ±180°",
            );
        }
        if !positive(self.gnss.rate_hz) || self.gnss.rate_hz > 20.0 {
            return bad("gnss.rate_hz", "must be in (0, 20] Hz");
        }
        if !(self.gnss.latency_ms.is_finite() && (0.0..=1000.0).contains(&self.gnss.latency_ms)) {
            return bad("gnss.latency_ms", "must be within 0..1000 ms");
        }
        for (i, w) in self.gnss.windows.iter().enumerate() {
            if !(w.from_s.is_finite() && w.to_s.is_finite() && w.to_s > w.from_s) {
                return bad(&format!("gnss.window[{i}].to_s"), "must be after from_s");
            }
        }
        for (name, v) in [
            ("gnss.fixed_sigma_m", self.gnss.fixed_sigma_m),
            ("gnss.float_sigma_m", self.gnss.float_sigma_m),
            ("gnss.gnss3d_sigma_m", self.gnss.gnss3d_sigma_m),
            ("gnss.fixed_h_acc_m", self.gnss.fixed_h_acc_m),
            ("gnss.float_h_acc_m", self.gnss.float_h_acc_m),
            ("gnss.gnss3d_h_acc_m", self.gnss.gnss3d_h_acc_m),
            ("gnss.s_acc_mps", self.gnss.s_acc_mps),
            ("flow.height_m", self.flow.height_m),
            ("flow.focal_length_px", self.flow.focal_length_px),
            ("flow.read_rate_hz", self.flow.read_rate_hz),
            ("flow.frame_rate_hz", self.flow.frame_rate_hz),
            ("flow.scale_true", self.flow.scale_true),
            ("flow.sonar_rate_hz", self.flow.sonar_rate_hz),
            ("mag.rate_hz", self.mag.rate_hz),
            ("mag.field_gauss", self.mag.field_gauss),
            (
                "odom.wheel_circumference_m",
                self.odom.wheel_circumference_m,
            ),
            ("odom.true_circumference_m", self.odom.true_circumference_m),
            ("truth.rate_hz", self.truth.rate_hz),
        ] {
            if !positive(v) {
                return bad(name, "must be > 0");
            }
        }
        for (name, v) in [
            ("gnss.vel_sigma_mps", self.gnss.vel_sigma_mps),
            ("flow.flow_noise_px", self.flow.flow_noise_px),
            ("flow.gyro_noise_rps", self.flow.gyro_noise_rps),
            ("flow.sonar_noise_m", self.flow.sonar_noise_m),
            ("mag.noise_gauss", self.mag.noise_gauss),
            ("odom.edge_jitter_us", self.odom.edge_jitter_us),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(name, "must be >= 0");
            }
        }
        for (i, w) in self.flow.windows.iter().enumerate() {
            if !(w.from_s.is_finite() && w.to_s.is_finite() && w.to_s > w.from_s) {
                return bad(&format!("flow.window[{i}].to_s"), "must be after from_s");
            }
        }
        let within = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !within(self.gnss.fix_decay_s, 0.0, 600.0) {
            return bad("gnss.fix_decay_s", "must be within 0..600 s");
        }
        for (i, w) in self.gnss.false_fixes.iter().enumerate() {
            if !(w.from_s.is_finite() && w.to_s.is_finite() && w.to_s > w.from_s) {
                return bad(&format!("gnss.false_fix[{i}].to_s"), "must be after from_s");
            }
            if !w.offset_m.iter().all(|v| within(*v, -100.0, 100.0)) {
                return bad(
                    &format!("gnss.false_fix[{i}].offset_m"),
                    "must be two finite numbers within ±100 m",
                );
            }
        }
        if self.flow.shade_quality == 0 {
            return bad("flow.shade_quality", "must be within 1..=255");
        }
        if !within(self.flow.shade_noise_factor, 0.0, 100.0) {
            return bad("flow.shade_noise_factor", "must be within 0..100");
        }
        if !within(self.flow.shade_invalid_fraction, 0.0, 1.0) {
            return bad("flow.shade_invalid_fraction", "must be within 0..1");
        }
        if !within(self.ground.tilt_sigma_deg, 0.0, 15.0) {
            return bad("ground.tilt_sigma_deg", "must be within 0..15°");
        }
        let [lo, hi] = self.ground.bump_wavelength_m;
        if !(within(lo, 0.01, 1000.0) && within(hi, lo, 1000.0)) {
            return bad(
                "ground.bump_wavelength_m",
                "must be [shortest, longest] with 0.01 <= shortest <= longest <= 1000 m",
            );
        }
        for ((key, range), (lo, hi, what)) in self.vary.ranges().into_iter().zip([
            (-3600.0, 3600.0, "within ±3600 s"),
            (0.5, 1.5, "within 0.5..1.5"),
            (0.0, 0.5, "within 0..0.5 rad/s"),
            (0.0, 500.0, "within 0..500 ms"),
            (1e-4, 10.0, "within 0.0001..10 m"),
            (0.0, 100.0, "within 0..100 m"),
        ]) {
            if let Some([a, b]) = range
                && !(within(a, lo, hi) && within(b, a, hi))
            {
                return bad(
                    key,
                    &format!("must be [low, high] with low <= high, {what}"),
                );
            }
        }
        if ![1370, 1090, 820, 660, 440, 390, 330, 230].contains(&self.mag.gain_lsb_per_gauss) {
            return bad(
                "mag.gain_lsb_per_gauss",
                "must be one of the HMC5883L gains 1370, 1090, 820, 660, 440, 390, 330, 230",
            );
        }
        if self.mag.rate_hz > 160.0 {
            return bad("mag.rate_hz", "the HMC5883L delivers at most 160 Hz");
        }
        if self.odom.magnets_per_turn == 0 {
            return bad("odom.magnets_per_turn", "must be at least 1");
        }
        if !(self.odom.duty_cycle > 0.0 && self.odom.duty_cycle < 1.0) {
            return bad("odom.duty_cycle", "must be strictly between 0 and 1");
        }
        for (i, w) in self.odom.slips.iter().enumerate() {
            if !(w.to_s > w.from_s && w.slip_ratio.is_finite() && w.slip_ratio > -1.0) {
                return bad(
                    &format!("odom.slip[{i}]"),
                    "needs to_s > from_s and slip_ratio > -1",
                );
            }
        }
        Ok(())
    }

    /// The ground-truth trajectory (validated scenarios always have one).
    pub fn trajectory(&self) -> Trajectory {
        Trajectory::new(&self.trajectory).unwrap_or_else(|_| {
            Trajectory::new(&TrajectorySpec::default()).expect("the default trajectory is valid")
        })
    }

    /// Scenario length in seconds.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
            .unwrap_or_else(|| self.trajectory().end_time_s() + 5.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_is_valid() {
        for name in BUILTIN {
            let s = Scenario::builtin(name).unwrap();
            s.validate("<built-in>", None)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(s.duration_s() > 10.0);
        }
    }

    #[test]
    fn field_is_long_enough_and_its_outage_straddles_a_turn() {
        let s = Scenario::builtin("field").unwrap();
        let tr = s.trajectory();
        assert!(tr.length_m() >= 500.0, "{}", tr.length_m());
        let nofix = s
            .gnss
            .windows
            .iter()
            .find(|w| w.state == RtkState::NoFix)
            .unwrap();
        assert_eq!(nofix.to_s - nofix.from_s, 30.0);
        let turning = (0..300)
            .map(|i| nofix.from_s + i as f64 * 0.1)
            .any(|t| matches!(tr.state_at(t).kind, SegmentKind::Turn(_)));
        assert!(turning, "the no-fix window should include a headland turn");
        for t in [10.0, 100.0, 300.0] {
            let v = tr.state_at(t).speed_mps;
            assert!((0.5..=1.0).contains(&v), "speed {v} at {t}");
        }
    }

    #[test]
    fn thesis_straight_has_gnss_only_at_rest() {
        let s = Scenario::builtin("thesis-straight").unwrap();
        let tr = s.trajectory();
        assert!((tr.length_m() - 4.27).abs() < 1e-12);
        assert_eq!(s.gnss.state_at(1.0), RtkState::Fixed);
        assert_eq!(s.gnss.state_at(10.0), RtkState::NoFix);
        assert_eq!(s.gnss.state_at(tr.end_time_s() + 0.1), RtkState::Fixed);
        assert!(!s.odom.enabled);
    }

    #[test]
    fn partial_file_overrides_defaults() {
        let s = Scenario::from_toml(
            "x.toml",
            "name = \"mine\"\n[trajectory]\nrows = 2\n[gnss]\nrate_hz = 8.0\n",
        )
        .unwrap();
        assert_eq!(s.name, "mine");
        assert_eq!(s.trajectory.rows, 2);
        assert_eq!(s.gnss.rate_hz, 8.0);
        assert_eq!(s.flow, FlowModel::default());
    }

    #[test]
    fn bad_files_name_file_line_and_field() {
        let text = "[gnss]\nrate_hz = 5.0\n\n[[gnss.window]]\nfrom_s = 10.0\nto_s = 5.0\nstate = \"fixed\"\n";
        let e = Scenario::from_toml("bad.toml", text).unwrap_err();
        assert_eq!(
            e.to_string(),
            "bad.toml:6: gnss.window[0].to_s: must be after from_s"
        );

        let e = Scenario::from_toml("bad.toml", "[gnss.window]\n").unwrap_err();
        assert_eq!(e.file, "bad.toml");
        assert!(e.line.is_some(), "{e}");

        let e = Scenario::from_toml("bad.toml", "[mag]\ngain_lsb_per_gauss = 1000\n").unwrap_err();
        assert_eq!(e.line, Some(2));
        assert_eq!(e.field.as_deref(), Some("mag.gain_lsb_per_gauss"));

        let e = Scenario::from_toml(
            "bad.toml",
            "[gnss]\nwindow = [{ from_s = 1, to_s = 2, state = \"rtk\" }]\n",
        )
        .unwrap_err();
        assert_eq!(e.line, Some(2), "{e}");
        assert!(e.message.contains("unknown variant"), "{e}");

        let e = Scenario::load("/nonexistent/s.toml").unwrap_err();
        assert!(
            e.to_string().contains("built-in scenarios are: demo"),
            "{e}"
        );
    }

    #[test]
    fn integrity_scenarios_have_their_events() {
        for name in INTEGRITY {
            let s = Scenario::builtin(name).unwrap();
            assert!(BUILTIN.contains(&name));
            assert_eq!(s.ground.tilt_sigma_deg, 1.5, "{name}");
            assert!(!s.vary.is_empty(), "{name}");
            let tr = s.trajectory();
            assert!(s.duration_s() > 250.0 && s.duration_s() < 300.0, "{name}");
            // Every event happens while the robot drives.
            for (from, to) in s
                .gnss
                .windows
                .iter()
                .map(|w| (w.from_s, w.to_s))
                .chain(s.flow.windows.iter().map(|w| (w.from_s, w.to_s)))
                .chain(s.odom.slips.iter().map(|w| (w.from_s, w.to_s)))
            {
                assert!(
                    from > 6.0 + 6.0 && to < tr.end_time_s() - 6.0,
                    "{name}: {from}..{to}"
                );
            }
        }
        let b = Scenario::builtin("bumpy-outage").unwrap();
        let w = &b.gnss.windows;
        assert_eq!(
            w.iter()
                .map(|w| (w.to_s - w.from_s, w.state))
                .collect::<Vec<_>>(),
            vec![
                (30.0, RtkState::Float),
                (25.0, RtkState::NoFix),
                (5.0, RtkState::Float)
            ]
        );
        assert_eq!(w[0].to_s, w[1].from_s);
        assert_eq!(w[1].to_s, w[2].from_s);
        let shade = b.flow.windows[0];
        assert_eq!(shade.kind, FlowWindowKind::Shade);
        assert!(shade.from_s >= w[1].from_s && shade.to_s <= w[1].to_s);
        assert_eq!(shade.to_s - shade.from_s, 15.0);
        let tr = b.trajectory();
        assert!(
            (0..250).any(|i| matches!(
                tr.state_at(w[1].from_s + 0.1 * i as f64).kind,
                SegmentKind::Turn(_)
            )),
            "a headland turn inside the no-fix part"
        );
        let f = Scenario::builtin("false-fix").unwrap();
        assert_eq!(
            f.gnss.false_fixes[0].from_s, f.gnss.windows[0].to_s,
            "right after reacquisition"
        );
        assert!(!f.gnss.truly_fixed_at(f.gnss.false_fixes[0].from_s + 1.0));
        assert_eq!(
            f.gnss.state_at(f.gnss.false_fixes[0].from_s + 1.0),
            RtkState::Fixed
        );
    }

    #[test]
    fn for_seed_draws_the_variation_within_its_ranges() {
        let base = Scenario::builtin("false-fix").unwrap();
        let mut scales = Vec::new();
        for seed in 1..=40 {
            let s = base.for_seed(seed);
            assert!(s.vary.is_empty());
            assert_eq!(s.for_seed(seed + 1), s, "resolving twice changes nothing");
            assert_eq!(base.for_seed(seed), s, "deterministic");
            let k = s.flow.scale_true;
            assert!((0.98..=1.02).contains(&k), "{k}");
            scales.push(k);
            let b = s.flow.gyro_bias_rps[2].abs();
            assert!((0.003..=0.005).contains(&b), "{b}");
            let dl = (s.gnss.latency_ms - base.gnss.latency_ms).abs();
            assert!((10.0..=20.0).contains(&dl), "{dl}");
            assert!((0.10..=0.30).contains(&s.gnss.float_sigma_m));
            for w in &s.gnss.false_fixes {
                let m = w.offset_m[0].hypot(w.offset_m[1]);
                assert!((0.20..=0.40).contains(&m), "{m}");
            }
            let shift = s.gnss.windows[0].from_s - base.gnss.windows[0].from_s;
            assert!(shift.abs() <= 6.0);
            assert!(
                (s.gnss.false_fixes[0].from_s - base.gnss.false_fixes[0].from_s - shift).abs()
                    < 1e-9,
                "every event moves together"
            );
            s.validate("<seeded>", None).unwrap();
        }
        // Both signs of the bias and the latency error, and a spread of scales.
        let signs = |f: &dyn Fn(&Scenario) -> f64| {
            let v: Vec<f64> = (1..=40).map(|k| f(&base.for_seed(k))).collect();
            v.iter().any(|x| *x > 0.0) && v.iter().any(|x| *x < 0.0)
        };
        assert!(signs(&|s| s.flow.gyro_bias_rps[2]));
        assert!(signs(&|s| s.gnss.latency_ms - 100.0));
        let (lo, hi) = scales
            .iter()
            .fold((2.0f64, 0.0f64), |(a, b), &k| (a.min(k), b.max(k)));
        assert!(lo < 0.99 && hi > 1.01, "{lo} {hi}");
        // Without a [vary] table a scenario is the same for every seed.
        let demo = Scenario::default();
        assert_eq!(demo.for_seed(5), demo);
    }

    #[test]
    fn new_keys_are_validated_with_their_line() {
        for (text, line, field) in [
            (
                "[ground]\ntilt_sigma_deg = nan\n",
                2,
                "ground.tilt_sigma_deg",
            ),
            (
                "[ground]\nbump_wavelength_m = [4.0, 1.0]\n",
                2,
                "ground.bump_wavelength_m",
            ),
            ("[gnss]\nfix_decay_s = -1\n", 2, "gnss.fix_decay_s"),
            (
                "[[gnss.false_fix]]\nfrom_s = 5\nto_s = 4\noffset_m = [0.3, 0]\n",
                3,
                "gnss.false_fix[0].to_s",
            ),
            (
                "[[gnss.false_fix]]\nfrom_s = 5\nto_s = 6\noffset_m = [inf, 0]\n",
                4,
                "gnss.false_fix[0].offset_m",
            ),
            ("[flow]\nshade_quality = 0\n", 2, "flow.shade_quality"),
            (
                "[flow]\nshade_noise_factor = -2\n",
                2,
                "flow.shade_noise_factor",
            ),
            (
                "[flow]\nshade_invalid_fraction = 1.5\n",
                2,
                "flow.shade_invalid_fraction",
            ),
            (
                "\n[vary]\nflow_scale = [1.02, 0.98]\n",
                3,
                "vary.flow_scale",
            ),
            (
                "[vary]\ngyro_bias_z_rps = [0.0, nan]\n",
                2,
                "vary.gyro_bias_z_rps",
            ),
            (
                "[vary]\ngnss_latency_error_ms = [10, 900]\n",
                2,
                "vary.gnss_latency_error_ms",
            ),
            (
                "[vary]\nfloat_sigma_m = [0, 0.3]\n",
                2,
                "vary.float_sigma_m",
            ),
            (
                "[vary]\nfalse_fix_offset_m = [-1, 0.3]\n",
                2,
                "vary.false_fix_offset_m",
            ),
            (
                "[vary]\nevent_shift_s = [-1e9, 0]\n",
                2,
                "vary.event_shift_s",
            ),
        ] {
            let e = Scenario::from_toml("s.toml", text).unwrap_err();
            assert_eq!(e.line, Some(line), "{text}: {e}");
            assert_eq!(e.field.as_deref(), Some(field), "{text}: {e}");
        }
        let e = Scenario::from_toml("s.toml", "[vary]\nflow_scales = [1, 1]\n").unwrap_err();
        assert!(e.message.contains("unknown field"), "{e}");
        let e = Scenario::from_toml(
            "s.toml",
            "[[flow.window]]\nfrom_s = 1\nto_s = 2\nkind = \"frozen\"\n",
        )
        .map(|s| s.flow.windows[0].kind);
        assert_eq!(e, Ok(FlowWindowKind::Frozen));
    }

    #[test]
    fn bad_values_are_refused_before_anything_is_built() {
        let err = |text: &str| Scenario::from_toml("s.toml", text).unwrap_err().to_string();
        // Sizes (rows = 4e9 took > 8 GB): refused before the trajectory is built.
        assert_eq!(
            err("[trajectory]\nrows = 4000000000\n"),
            "s.toml:2: trajectory.rows: 4000000000 is outside 1..=10000"
        );
        assert_eq!(
            err("[trajectory]\nrow_length_m = 1e9\n"),
            "s.toml:2: trajectory.row_length_m: 1000000000 is outside 0..=10000"
        );
        assert!(err("duration_s = 1e11\n").starts_with("s.toml:1: duration_s: "));
        // NaN / inf anywhere.
        for (text, line, key) in [
            (
                "[trajectory]\nheading_deg = nan\n",
                2,
                "trajectory.heading_deg",
            ),
            (
                "[trajectory]\nstart_m = [0.0, inf]\n",
                2,
                "trajectory.start_m",
            ),
            (
                "[flow]\ngyro_bias_rps = [0.0, nan, 0.0]\n",
                2,
                "flow.gyro_bias_rps",
            ),
            (
                "[mag]\nhard_iron_gauss = [inf, 0.0, 0.0]\n",
                2,
                "mag.hard_iron_gauss",
            ),
            ("[mag]\ninclination_deg = nan\n", 2, "mag.inclination_deg"),
        ] {
            let e = Scenario::from_toml("s.toml", text).unwrap_err();
            assert_eq!((e.line, e.field.as_deref()), (Some(line), Some(key)), "{e}");
        }
        // Probabilities outside 0..1.
        for key in [
            "[flow]\ni2c_nack_probability = 1.5\n",
            "[flow]\ni2c_corrupt_probability = -0.1\n",
            "[mag]\nnack_probability = 2\n",
            "[odom]\nbounce_probability = 1.01\n",
        ] {
            let e = err(key);
            assert!(e.contains(":2: ") && e.contains("a probability"), "{e}");
        }
        // Built in code (no text): still refused, without a line.
        let mut s = Scenario::default();
        s.mag.inclination_deg = f64::NAN;
        assert!(s.validate("<built-in>", None).is_err());
        s = Scenario::default();
        s.trajectory.heading_deg = f64::INFINITY;
        assert!(s.validate("<built-in>", None).is_err());
    }

    #[test]
    fn shipped_scenario_files_parse() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/scenarios");
        let mut n = 0;
        for entry in std::fs::read_dir(dir).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "toml") {
                Scenario::load(p.to_str().unwrap()).unwrap_or_else(|e| panic!("{e}"));
                n += 1;
            }
        }
        assert!(n >= 1);
    }
}
