//! Filter configuration: every tunable with its unit in its name.
//!
//! Defaults follow `fusion.md` §8 (PX4 EKF2 / ArduPilot EKF3 values where they fit a 1 m/s
//! ground robot, project proposals where they do not); the reason for each is on the field. A
//! pipeline file's `[fusion]` table deserializes into [`FusionConfig`]; unknown keys are errors,
//! and [`FusionConfig::validate`] names the key of any out-of-range value.

use core::fmt;

use serde::Deserialize;

use crate::input::Sensor;

/// The whole filter configuration.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// Fixed prediction step (µs). 4 ms = the PX4Flow's 250 Hz read rate, the filter's heartbeat.
    pub step_us: u32,
    /// Delayed-fusion horizon (ms): the filter state lives at `t_now − horizon`. Must exceed
    /// the largest input latency (GNSS ≈ 100–120 ms) plus jitter; PX4 `EKF2_DELAY_MAX` = 200 ms.
    /// `agriloc up` sets it from the configured sources' worst delay when the file does not
    /// ([`FusionConfig::horizon_ms_for_delay`]), and records it with the run's configuration.
    pub horizon_ms: u32,
    /// Inputs stamped more than this after the newest step time are refused as "from the
    /// future" (a clock fault); they would otherwise sit in the buffer forever.
    pub max_future_ms: u32,
    /// Time constant (s) over which the output predictor spreads the corrections the delayed
    /// filter makes, so the published pose never jumps by a whole correction (PX4
    /// `EKF2_TAU_POS` = 0.25 s). 0 applies corrections at once.
    pub output_tau_s: f64,
    /// The output predictor moves the published pose towards the filter's by at most this
    /// speed (m/s) while it spreads a correction: 1 m/s is 4 mm between 250 Hz poses, so even
    /// a position reset after a long outage reaches the pose without a step. The offset still
    /// owed is in the published covariance and the protection level.
    pub output_max_correction_mps: f64,
    /// The flow and wheel scales are estimated only while GNSS speed information (an RTK-fixed
    /// position or a GNSS velocity) was fused within this time. Without it only their product
    /// with the speed is observable, and a first-order EKF would drift them; they are then
    /// consider states (carried, not corrected).
    pub scale_estimation_window_s: f64,
    /// … and only above this speed: near standstill the speed estimate is noise around zero,
    /// and a linearisation at that noise would "observe" the scale from nothing.
    pub scale_estimation_min_speed_mps: f64,
    pub init: InitConfig,
    pub process: ProcessNoise,
    pub gnss: GnssConfig,
    pub flow: FlowConfig,
    pub mag: MagConfig,
    pub wheel: WheelConfig,
    pub status: StatusConfig,
    pub integrity: IntegrityConfig,
    pub consistency: ConsistencyConfig,
}

/// Bounds of a horizon chosen from the sources' delays: never below PX4's 200 ms (the default),
/// never above 1 s (the output predictor then extrapolates too far on flow alone).
pub const AUTO_HORIZON_MIN_MS: u32 = 200;
pub const AUTO_HORIZON_MAX_MS: u32 = 1000;
/// Margin over the worst delay: the IPC hop, the fusion loop's wake-up (one 4 ms step) and
/// scheduling jitter on a loaded computer.
pub const AUTO_HORIZON_MARGIN_MS: f64 = 20.0;

impl FusionConfig {
    /// The horizon that covers a source whose samples reach fusion at most `worst_delay_ms`
    /// after their measurement time: the delay plus [`AUTO_HORIZON_MARGIN_MS`], rounded up to
    /// 10 ms, within [`AUTO_HORIZON_MIN_MS`, `AUTO_HORIZON_MAX_MS`]. A pure function of the
    /// configuration (never adapted at run time), so a replay with the recorded configuration
    /// stays bit-identical.
    pub fn horizon_ms_for_delay(worst_delay_ms: f64) -> u32 {
        if !worst_delay_ms.is_finite() {
            return AUTO_HORIZON_MAX_MS;
        }
        let ms = ((worst_delay_ms.max(0.0) + AUTO_HORIZON_MARGIN_MS) / 10.0).ceil() * 10.0;
        (ms.min(f64::from(AUTO_HORIZON_MAX_MS)) as u32).max(AUTO_HORIZON_MIN_MS)
    }
}

impl Default for FusionConfig {
    fn default() -> Self {
        Self {
            step_us: 4000,
            horizon_ms: 200,
            max_future_ms: 1000,
            output_tau_s: 0.25,
            output_max_correction_mps: 1.0,
            scale_estimation_window_s: 2.0,
            scale_estimation_min_speed_mps: 0.1,
            init: InitConfig::default(),
            process: ProcessNoise::default(),
            gnss: GnssConfig::default(),
            flow: FlowConfig::default(),
            mag: MagConfig::default(),
            wheel: WheelConfig::default(),
            status: StatusConfig::default(),
            integrity: IntegrityConfig::default(),
            consistency: ConsistencyConfig::default(),
        }
    }
}

/// Initial 1-σ uncertainties of the states that are not initialised from a measurement.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InitConfig {
    /// Speed and yaw rate start at 0 (the robot may already move).
    pub speed_sigma_mps: f64,
    pub yaw_rate_sigma_rps: f64,
    /// PX4Flow L3GD20 zero-rate offset after its start-up calibration.
    pub gyro_bias_sigma_rps: f64,
    /// Flow scale (lens focal length ±1 %, sonar height ±1 %, lens distortion) before GNSS
    /// motion has calibrated it.
    pub flow_scale_sigma: f64,
    /// Wheel scale (effective radius on this soil).
    pub wheel_scale_sigma: f64,
    /// Magnetometer heading bias: declination from a model (WMM ±0.5°) plus the residual
    /// rotation of a calibration made on the vehicle (≈ 1°): 2°.
    pub mag_bias_sigma_rad: f64,
    /// Heading σ when initialised from an *uncalibrated* magnetometer (coarse alignment only).
    pub uncalibrated_heading_sigma_rad: f64,
    /// Heading σ when initialised from the GNSS course over ground (no magnetometer).
    pub course_heading_sigma_rad: f64,
    /// Minimum antenna speed for a course-over-ground heading initialisation.
    pub course_min_speed_mps: f64,
}

impl Default for InitConfig {
    fn default() -> Self {
        Self {
            speed_sigma_mps: 1.0,
            yaw_rate_sigma_rps: 0.5,
            gyro_bias_sigma_rps: 0.02,
            flow_scale_sigma: 0.03,
            wheel_scale_sigma: 0.03,
            mag_bias_sigma_rad: 0.035,
            uncalibrated_heading_sigma_rad: 0.5,
            course_heading_sigma_rad: 0.2,
            course_min_speed_mps: 0.3,
        }
    }
}

/// Process noise as spectral densities (σ per √s); the filter adds `σ²·Δt` per step.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProcessNoise {
    /// Unmodelled position motion (lateral slip, crabbing), m/√s.
    pub position_mps_rthz: f64,
    /// Speed random walk (m/s)/√s: how fast the speed may change unannounced.
    pub accel_mps2_rthz: f64,
    /// Yaw-rate random walk (rad/s)/√s.
    pub yaw_accel_rps2_rthz: f64,
    /// Gyro-bias random walk (rad/s)/√s (fusion.md: 1e-4; PX4 gyro-bias noise 1e-3 rad/s²
    /// is for a flying IMU with temperature swings).
    pub gyro_bias_rps_rthz: f64,
    /// Extra gyro-bias random walk per radian turned ((rad/s)/√rad): the L3GD20's sensitivity
    /// (±2 %) and the integral frame's rounding make the error of the reading depend on the
    /// rate, so the bias learned on one turn need not hold on the next; while turning, the bias
    /// may move and the flow's lateral ω·r_x and the magnetometer can correct it.
    pub gyro_bias_turn_rps_rtrad: f64,
    pub flow_scale_rthz: f64,
    pub wheel_scale_rthz: f64,
    /// Magnetometer-bias random walk rad/√s on a straight line (slow: declination error and
    /// vehicle field hardly change).
    pub mag_bias_rad_rthz: f64,
    /// Extra magnetometer-bias random walk per radian turned (rad/√rad): the residual error
    /// of a hard/soft-iron calibration depends on the heading, so after a headland turn the
    /// bias may take a new value, while on a row it stays put. 0.002 lets it move 0.2° per
    /// 180° turn: a good calibration (the simulated one shows 0.15° σ); raise it for a poorer
    /// one, or the magnetometer pulls the heading by its residual after each turn.
    pub mag_bias_turn_rad_rtrad: f64,
}

impl Default for ProcessNoise {
    fn default() -> Self {
        Self {
            position_mps_rthz: 0.005,
            accel_mps2_rthz: 0.5,
            yaw_accel_rps2_rthz: 0.5,
            gyro_bias_rps_rthz: 1e-4,
            gyro_bias_turn_rps_rtrad: 0.004,
            flow_scale_rthz: 1e-4,
            wheel_scale_rthz: 3e-4,
            mag_bias_rad_rthz: 3e-4,
            mag_bias_turn_rad_rtrad: 0.002,
        }
    }
}

/// u-blox NEO-M8P RTK position (and velocity).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssConfig {
    pub enabled: bool,
    /// "Contributes" while it fused within this time of the horizon (`None`:
    /// `status.contrib_timeout_s` if set, else [`SourceTimeouts::GNSS`]).
    pub contrib_timeout_s: Option<f64>,
    /// "Lost" when nothing arrived for this long (`None`: `status.lost_timeout_s` if set,
    /// else [`SourceTimeouts::GNSS`]).
    pub lost_timeout_s: Option<f64>,
    /// Antenna position in the body frame (forward, left) relative to the reference point.
    /// Default: the scenario's default antenna mounting.
    pub lever_arm_m: [f64; 2],
    /// σ floors per carrier state. u-blox reports hAcc ≈ 3 mm when fixed; a gate on that alone
    /// rejects every fix after 1 cm of drift (fusioncore PR #15), hence 2 cm (C94-M8P guide:
    /// "typically less than 2 cm"). Float ≈ dm; plain 3-D GNSS ≈ m. Never PX4's 0.5 m floor:
    /// it throws RTK away.
    pub fixed_floor_m: f64,
    /// Float: 25 cm. A float solution wanders by 10–30 cm over tens of seconds (the integrity
    /// suite draws σ 10–30 cm, τ 20 s); at 15 cm the fused floats pulled a dead-reckoned pose
    /// 38 cm off inside a σ of 12 cm (bumpy-outage seed 6: 2 597 poses outside their 99.9 %
    /// ellipse). 25 cm: 0 such poses on seeds 1–20, and the end of the 60 s stretch 18 → 11 cm.
    pub float_floor_m: f64,
    pub gnss3d_floor_m: f64,
    /// After any transition into RTK fixed, the fix must stay fixed this long (and pass the
    /// trust check below) before the fixed floor is used: a fresh fix can be a wrong integer
    /// ambiguity or still carry the float bias. Until then it is fused as a degraded fix at
    /// `candidate_floor_m`.
    pub fixed_hold_s: f64,
    /// Degraded fixes (float, 3-D, and RTK fixed not yet trusted) carry a slowly wandering
    /// bias (Gauss–Markov, correlated over tens of seconds), not white noise: fused at 5 Hz
    /// at their σ they would claim √N more information than they hold and collapse the
    /// filter's σ below their bias. So each is gated at its σ but fused with its variance
    /// times `degraded_correlation_s / Δt` (Δt since the previous degraded fusion, ≥ 1): over
    /// one correlation time the filter gains one measurement's worth, whatever its own σ.
    /// 30 s: a float bias wanders over tens of seconds (the integrity suite draws τ = 20 s);
    /// at 10 s the last 5 s of float before reacquisition pulled bumpy-outage seed 2 from 14
    /// to 23 cm. 30 s: end of the 60 s stretch 10.8 → 9.7 cm (seeds 1–10) and 11.3 → 9.6 cm
    /// (seeds 11–20), fixed ATE 2.2 → 2.1 cm, no misleading pose.
    pub degraded_correlation_s: f64,
    /// σ floor of an RTK-fixed epoch that is not yet trusted: right after reacquisition it can
    /// still carry the decaying float bias, or a wrong integer fix (decimetres).
    pub candidate_floor_m: f64,
    /// A run of RTK fixed is trusted (fused at `fixed_floor_m`) only after `fixed_hold_s`
    /// and once its last `trust_epochs` innovations against the filter are consistent: the
    /// newest within the gate at the fix's own σ, and all spread (max − min per axis) at most
    /// `trust_spread_m` — a decaying bias or a wrong fix moves against the dead-reckoned
    /// track, a filter that merely drifted moves slowly. A trusted fix that fails the gate
    /// loses the trust.
    pub trust_epochs: u32,
    pub trust_spread_m: f64,
    /// Quality checks (PX4 EKF2_REQ_*): satellites, PDOP, reported hAcc.
    pub min_num_sv: u8,
    pub max_p_dop: f64,
    pub max_h_acc_m: f64,
    /// 2-D NIS gate (χ²₂ 99.9 %).
    pub pos_gate_nis: f64,
    /// Physical-plausibility bound on the innovation (fusioncore #64):
    /// `max_speed·gap + margin + k·σ_fix + k·σ_filter`; catches spikes the NIS gate passes
    /// when P is large.
    pub plausibility_max_speed_mps: f64,
    pub plausibility_margin_m: f64,
    pub plausibility_k_sigma: f64,
    /// Usable fixes rejected continuously for this long reset the position to GNSS (PX4 7 s;
    /// a 1 m/s robot cannot wait that long) — an RTK fixed run only once it is self-consistent
    /// (spread within `trust_spread_m`). The reset inflates the position covariance to the
    /// disagreement and fuses the fix, so the heading and biases stay; the output predictor
    /// spreads the step. Counted, and the delta is reported.
    pub reset_after_s: f64,
    /// Fuse the receiver's velocity (helps heading observability at speed).
    pub vel_enabled: bool,
    /// Velocity σ floor (PX4's 0.3 m/s floor is for consumer receivers).
    pub vel_floor_mps: f64,
    /// 2-D NIS gate for the velocity.
    pub vel_gate_nis: f64,
    /// Maximum accepted sAcc.
    pub max_s_acc_mps: f64,
}

impl Default for GnssConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            contrib_timeout_s: None,
            lost_timeout_s: None,
            lever_arm_m: [0.30, 0.0],
            // 2 cm of the fix itself plus what an unknown receiver latency costs: 10–20 ms off
            // the configured one at up to 1 m/s is up to 2 cm along track, correlated over the
            // whole run, so averaging epochs does not remove it (at 2 cm the integrity suite's
            // fixed σ fell to 0.8 cm beside 3–5 cm errors: outside the 99.9 % ellipse).
            fixed_floor_m: 0.03,
            float_floor_m: 0.25,
            gnss3d_floor_m: 1.5,
            fixed_hold_s: 2.0,
            degraded_correlation_s: 30.0,
            candidate_floor_m: 0.15,
            trust_epochs: 10,
            trust_spread_m: 0.03,
            min_num_sv: 6,
            max_p_dop: 2.5,
            max_h_acc_m: 3.0,
            pos_gate_nis: 13.8,
            plausibility_max_speed_mps: 2.0,
            plausibility_margin_m: 0.1,
            plausibility_k_sigma: 5.0,
            reset_after_s: 3.0,
            vel_enabled: true,
            vel_floor_mps: 0.05,
            vel_gate_nis: 13.8,
            max_s_acc_mps: 0.5,
        }
    }
}

/// PX4Flow metric flow and its gyro z.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowConfig {
    pub enabled: bool,
    /// "Contributes" while it fused within this time of the horizon (`None`:
    /// `status.contrib_timeout_s` if set, else [`SourceTimeouts::FLOW`]).
    pub contrib_timeout_s: Option<f64>,
    /// "Lost" when nothing arrived for this long (`None`: `status.lost_timeout_s` if set,
    /// else [`SourceTimeouts::FLOW`]).
    pub lost_timeout_s: Option<f64>,
    /// Sensor position in the body frame (forward, left); default the scenario's mounting.
    pub position_m: [f64; 2],
    /// Samples averaged into one fused measurement: 250 Hz / 5 = 50 Hz, PX4's aiding rate, so
    /// the white-noise assumption holds; averaging (rather than dropping) keeps the information.
    pub decimation: u32,
    /// Line-of-sight rate noise (rad/s) of one nominal-window sample at full quality (255);
    /// it grows as 255/quality (fewer valid blocks, each with less texture: PX4's
    /// `EKF2_OF_N_MIN/MAX` idea with a shape that also covers bad light). Metric σ = that ×
    /// ground distance. 0.055 gives 0.023 m/s at quality 180 and 0.3 m: what the PX4Flow
    /// delivers at 250 Hz (`agriloc bench accuracy --sensors`).
    pub los_noise_rps: f64,
    /// Quality below this is not fused (bad light, no texture). 75 is PX4 LPE's
    /// `LPE_FLW_QMIN` for the PX4Flow (EKF2's `OF_QMIN` 1 suits sensors that report 0 for
    /// every doubtful frame; the PX4Flow reports a mean block-match quality instead). A
    /// PX4Flow over textured soil in daylight reads ~180, ~150 in a 0.5 rad/s headland turn
    /// (motion blur); in poor light ~40, where the 255/quality noise map no longer covers the
    /// mismatched blocks (fusing it worsens the RTK-fixed error on `stress` from 1.6 to 1.1 cm).
    pub min_quality: u8,
    /// |velocity / ground distance| above this is beyond what the sensor measures (PX4Flow:
    /// 8.5 px search at 400 fps with a 16 mm lens ≈ 3.2 rad/s; PX4's 2.5 would cap a 0.3 m
    /// mounting at 0.75 m/s, below row speed).
    pub max_los_rate_rps: f64,
    /// Sanity bounds on the sonar distance (m); the decoder flags the sensor's own range.
    pub min_ground_distance_m: f64,
    pub max_ground_distance_m: f64,
    /// Integration window the noise figures refer to (s). A read integrates whole firmware
    /// frames (250 Hz reads of 400 Hz frames alternate 2.5 / 5 ms windows): the LOS-rate and
    /// gyro-rate noise scale with √(nominal / window). Windows the producer flags as abnormal
    /// (`bad_interval`), or longer than 0.2 s (ECL), are not fused.
    pub nominal_interval_s: f64,
    /// Per-axis innovation gate in SD; both axes rejected when one fails (PX4 `EKF2_OF_GATE`).
    pub gate_sd: f64,
    /// Gyro samples averaged (time-weighted) into one fused yaw rate. 2: a 2.5 ms and a 5 ms
    /// window together, whose roundings partly cancel, while a yaw-rate step at a turn entry
    /// is still followed within 8 ms.
    pub gyro_decimation: u32,
    /// Gyro z white noise of one nominal-window sample (rad/s); PX4 `EKF2_GYR_NOISE` 0.015
    /// is for a vibrating airframe; the PX4Flow's L3GD20 on a ground robot shows ≈ 0.003.
    pub gyro_noise_rps: f64,
    /// Resolution of the integral frame's gyro integral (rad): the PX4Flow sends rad × 1e4 as
    /// an integer, truncated toward zero. A reading is taken at the middle of its count (noise
    /// quantum/(T·√12)); a rate below one quantum per window reads exactly 0 (noise
    /// 2·quantum/(T·√12)): the gyro bias then vanishes from the reading (a straight row shows
    /// 0, not the bias), so a zero reading is a measurement of the yaw rate alone.
    pub gyro_quantum_rad: f64,
    /// The readings are truncated toward zero (the PX4Flow firmware's float → int16): taken at
    /// the middle of their count. `false`: rounded (a capture from the old simulator), taken as
    /// they are, noise quantum/(T·√12), zero below half a quantum.
    pub gyro_truncated: bool,
    /// The gyro drives the yaw rate, as PX4's IMU drives its prediction (never gated): a
    /// turn entry is a yaw-rate step far beyond any statistical gate on the slowly varying
    /// yaw-rate state. So this gate only refuses physically impossible jumps.
    pub gyro_gate_sd: f64,
    /// L3GD20 at ±250 °/s.
    pub max_yaw_rate_rps: f64,
    /// Velocity noise adapted to the innovations (texture, light, height the quality map
    /// does not see).
    pub adaptive: AdaptiveConfig,
}

impl Default for FlowConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            contrib_timeout_s: None,
            lost_timeout_s: None,
            position_m: [0.25, 0.0],
            decimation: 5,
            los_noise_rps: 0.055,
            min_quality: 75,
            max_los_rate_rps: 3.0,
            min_ground_distance_m: 0.1,
            max_ground_distance_m: 4.0,
            nominal_interval_s: 0.004,
            gate_sd: 3.0,
            gyro_decimation: 2,
            gyro_noise_rps: 0.003,
            gyro_quantum_rad: 1e-4,
            gyro_truncated: true,
            gyro_gate_sd: 100.0,
            max_yaw_rate_rps: 4.3,
            adaptive: AdaptiveConfig {
                enabled: true,
                window: 50,
                max_factor: 16.0,
                correlated: false,
            },
        }
    }
}

/// HMC5883L heading from the calibrated field.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MagConfig {
    pub enabled: bool,
    /// "Contributes" while it fused within this time of the horizon (`None`:
    /// `status.contrib_timeout_s` if set, else [`SourceTimeouts::MAG`]).
    pub contrib_timeout_s: Option<f64>,
    /// "Lost" when nothing arrived for this long (`None`: `status.lost_timeout_s` if set,
    /// else [`SourceTimeouts::MAG`]).
    pub lost_timeout_s: Option<f64>,
    /// Magnetic declination, east positive (deg): set it for the site (WMM); the bias state
    /// absorbs what is left.
    pub declination_deg: f64,
    /// Samples whose field vectors are averaged into one heading (75 Hz / 15 = 5 Hz): the
    /// magnetometer's errors are correlated (calibration residual, vehicle field), so fusing
    /// it faster would only overweight them.
    pub decimation: u32,
    /// Heading σ of one fused (averaged) heading, on top of the bias state (fusion.md:
    /// 0.1–0.3 rad for an unmodelled bias; with the bias estimated, what is left is the
    /// calibration's noise and residual, ≈ 1°).
    pub heading_noise_rad: f64,
    /// Gate in SD (PX4 `EKF2_HDG_GATE` 2.6, ArduPilot 3).
    pub gate_sd: f64,
    /// Reject a sample when the calibrated |w| differs from 1 by more than this (a nearby
    /// metal object or motor current changes the field strength).
    pub norm_tolerance: f64,
    /// Disturbance detector: the difference "magnetic heading − filter heading" only changes
    /// slowly (bias, calibration residual); a metal object rotates the field without the robot
    /// rotating. If that difference moves by more than this within `disturbance_window_s`,
    /// the magnetometer is disturbed and not fused until the difference is back within this
    /// of its value before the disturbance (or `disturbance_max_s` passed).
    pub disturbance_threshold_rad: f64,
    pub disturbance_window_s: f64,
    pub disturbance_max_s: f64,
    /// Heading noise adapted to the innovations: on uneven ground a level magnetometer's
    /// heading carries the tilt (no accelerometer to level it), ~3° zero-mean at ±2–3° of
    /// pitch and roll, far above `heading_noise_rad`. 25 fused headings = 5 s; up to 64×
    /// the nominal variance (σ 1.15° → 9°).
    pub adaptive: AdaptiveConfig,
}

impl Default for MagConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            contrib_timeout_s: None,
            lost_timeout_s: None,
            declination_deg: 0.0,
            decimation: 15,
            heading_noise_rad: 0.02,
            gate_sd: 3.0,
            norm_tolerance: 0.15,
            disturbance_threshold_rad: 0.026,
            disturbance_window_s: 2.0,
            disturbance_max_s: 30.0,
            adaptive: AdaptiveConfig {
                enabled: true,
                window: 25,
                max_factor: 64.0,
                correlated: true,
            },
        }
    }
}

/// Hall wheel odometer.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WheelConfig {
    pub enabled: bool,
    /// "Contributes" while it fused within this time of the horizon (`None`:
    /// `status.contrib_timeout_s` if set, else [`SourceTimeouts::WHEEL`]).
    pub contrib_timeout_s: Option<f64>,
    /// "Lost" when nothing arrived for this long (`None`: `status.lost_timeout_s` if set,
    /// else [`SourceTimeouts::WHEEL`]).
    pub lost_timeout_s: Option<f64>,
    /// Wheel position across the body (left positive): it rolls at `v − ω·lateral`.
    pub lateral_m: f64,
    /// σ = base + per_speed·|v| (fusion.md §2.3e proposes 0.02 + 0.05·|v|; ArduPilot 0.1 m/s);
    /// a Hall wheel timed edge by edge shows ≈ 3.5 % at 0.8 m/s.
    pub noise_base_mps: f64,
    pub noise_per_speed: f64,
    /// χ²₁ 99 % gate.
    pub gate_nis: f64,
    /// Slip ratio |v_wheel − v_ref| / max(|v_ref|, min_ref_speed) against the flow (or GNSS)
    /// speed: above `slip_inflate_ratio` the noise is inflated by `slip_inflate_factor`, above
    /// `slip_reject_ratio` the sample is rejected. After the wheel scale is estimated, a
    /// residual of more than 10 % is slip, not scale.
    pub slip_inflate_ratio: f64,
    pub slip_reject_ratio: f64,
    pub slip_inflate_factor: f64,
    pub slip_min_ref_speed_mps: f64,
    /// A speed averaged over an edge interval is exact at the interval's midpoint; it is fused
    /// there, but never more than this before the edge (so it cannot fall behind the horizon).
    pub max_midpoint_shift_s: f64,
    /// Heartbeats ("no edge for a while: speed ≤ bound") are fused as speed uniform in
    /// [0, bound] when the bound is below this.
    pub heartbeat_max_bound_mps: f64,
    /// Edge intervals longer than this carry no current speed information.
    pub max_interval_s: f64,
    /// Speed noise adapted to the innovations (soil, bumps).
    pub adaptive: AdaptiveConfig,
}

impl Default for WheelConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            contrib_timeout_s: None,
            lost_timeout_s: None,
            lateral_m: 0.0,
            noise_base_mps: 0.01,
            noise_per_speed: 0.03,
            gate_nis: 6.63,
            slip_inflate_ratio: 0.05,
            slip_reject_ratio: 0.10,
            slip_inflate_factor: 4.0,
            slip_min_ref_speed_mps: 0.1,
            max_midpoint_shift_s: 0.1,
            heartbeat_max_bound_mps: 0.3,
            max_interval_s: 1.0,
            adaptive: AdaptiveConfig {
                enabled: true,
                window: 20,
                max_factor: 16.0,
                correlated: false,
            },
        }
    }
}

/// Innovation-based adaptive measurement noise (`aid::consistency::AdaptiveNoise`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdaptiveConfig {
    pub enabled: bool,
    /// Tested innovations in the window (fused-rate samples, at most 64).
    pub window: u32,
    /// Upper bound on the factor applied to the nominal noise variance (the lower bound is 1:
    /// the nominal noise is what the sensor delivers at its best).
    pub max_factor: f64,
    /// The noise may be correlated between fused samples (tilt on bumps): the factor also
    /// covers the innovations' lag-1 autocorrelation.
    pub correlated: bool,
}

impl Default for AdaptiveConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            window: 25,
            max_factor: 16.0,
            correlated: false,
        }
    }
}

/// Cross-source speed consistency (`aid::consistency::SpeedMonitor`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConsistencyConfig {
    pub enabled: bool,
    /// Cross-check period (s) on the filter's time.
    pub tick_s: f64,
    /// Comparisons older than this leave a pair's window (s).
    pub window_s: f64,
    /// A pair needs this many comparisons in its window before it says anything.
    pub min_comparisons: u32,
    /// One-signed test: |Σd|/√n above this is a persistent offset (z; 3.3 is 99.9 %, more
    /// because readings a tick apart are not independent).
    pub one_sided_z: f64,
    /// Consecutive ticks a source must be the odd one out before it is isolated.
    pub isolate_ticks: u32,
    /// An isolated source is used again after its pairs agreed for this long (s).
    pub release_s: f64,
    /// Flow readings bit-identical this long while another source moves: frozen (s).
    pub frozen_s: f64,
    /// "Moves": a trusted source's speed at least this (m/s) and 3 σ of its reading. (A
    /// PX4Flow at 0.3 m reads ≥ 13 counts per 4 ms read at 0.1 m/s: 25 identical zeros are
    /// not a live sensor.)
    pub moving_speed_mps: f64,
    /// Stalled flow: its speed below `stall_ratio` of every trusted moving source's (and
    /// 3 σ apart) for `stall_s`. A frozen image pair matches at zero displacement, but the
    /// gyro compensation (flow − gyro)·h still varies with the body rates, so the readings
    /// are not bit-identical: on bumpy ground they wander by ~0.1 m/s around zero. A flow
    /// scale error or a 45 % wheel slip stays far above a ratio of 0.25.
    pub stall_ratio: f64,
    pub stall_s: f64,
    /// The conflict flag and inflation stay this long after the last conflicting tick (s).
    pub conflict_hold_s: f64,
    /// Tolerances added to each reading's own variance: a relative one (scale factors not yet
    /// calibrated: flow ±2 % per unit, wheel radius on soil), a floor, and the speed change
    /// allowed between two readings' times (m/s²).
    pub relative_tolerance: f64,
    pub speed_floor_mps: f64,
    pub accel_tolerance_mps2: f64,
    /// A reading is fresh for a tick while younger than this (s): flow is fused at 50 Hz,
    /// the wheel reports an edge every ~0.1 s at row speed, GNSS at 5 Hz.
    pub flow_max_age_s: f64,
    pub wheel_max_age_s: f64,
    pub gnss_max_age_s: f64,
}

impl Default for ConsistencyConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            tick_s: 0.05,
            window_s: 1.5,
            min_comparisons: 2,
            one_sided_z: 4.0,
            isolate_ticks: 2,
            release_s: 3.0,
            frozen_s: 0.06,
            moving_speed_mps: 0.1,
            stall_ratio: 0.25,
            stall_s: 0.3,
            conflict_hold_s: 1.0,
            relative_tolerance: 0.03,
            speed_floor_mps: 0.01,
            accel_tolerance_mps2: 1.0,
            flow_max_age_s: 0.1,
            wheel_max_age_s: 0.3,
            gnss_max_age_s: 0.3,
        }
    }
}

/// The horizontal protection level published on every pose (README "Integrity"):
/// `hpl = k(risk)·σ_max + |output offset| + fault allowance`, with k = √(−2 ln risk) (the
/// Rayleigh quantile of the larger axis: conservative for an elongated ellipse).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IntegrityConfig {
    /// Probability per pose that the horizontal error exceeds the protection level while the
    /// pose is flagged `INTEGRITY_OK` (1e-4 → k = 4.29).
    pub risk_per_pose: f64,
    /// Allowance for an undetected fault of a trusted RTK fix: an epoch just inside the gate
    /// (√13.8 · √(1² + 2²) cm ≈ 8 cm off) moves a converged filter by its gain (≈ 0.2) — 1.7 cm;
    /// a persistent one fails the gate within an epoch or two and ends the trust.
    pub rtk_fault_m: f64,
    /// Allowance while the position rests on degraded fixes (float, 3-D, untrusted fixed):
    /// their bias beyond the σ they are gated at (float hAcc is optimistic).
    pub degraded_fault_m: f64,
    /// Allowance per metre travelled since the last fused absolute position: what dead
    /// reckoning can err beyond its model (tilt on the magnetometer, a scale error beyond
    /// its prior, an unmodelled gyro bias change).
    pub dead_reckoning_fault_per_m: f64,
    /// A GNSS–filter disagreement is settled by a trusted RTK fix only this long after it was
    /// last seen (s): a run trusted by overruling the filter can be a wrong integer fix that
    /// holds steady for seconds (the integrity suite's false fixes last 3–4 s).
    pub resolve_s: f64,
    /// A fixed run trusted after dead reckoning that moves the position by more than this
    /// (m) from where dead reckoning had it is unresolved for `resolve_s` like an overruling
    /// one: a wrong integer fix holding steady is indistinguishable from drift until the fix
    /// has outlived it (the integrity suite's 30 cm false fix after a 20 s outage passes the
    /// 99.9 % gate against a dead-reckoned σ of 8 cm). Smaller moves are what a good fix
    /// corrects after an outage (the default suite's 30 s outage: 2–4 cm).
    pub confirm_jump_m: f64,
}

impl Default for IntegrityConfig {
    fn default() -> Self {
        Self {
            risk_per_pose: 1e-4,
            rtk_fault_m: 0.02,
            degraded_fault_m: 0.10,
            // Bumpy ground: the level magnetometer heading carries ~3° of tilt noise and leaves a
            // 1.2–1.4° heading error in an outage; tan(1.3°) ≈ 2.3 cm of cross-track error per
            // metre, mostly unseen by the covariance (issue 11).
            dead_reckoning_fault_per_m: 0.023,
            resolve_s: 10.0,
            confirm_jump_m: 0.05,
        }
    }
}

/// Timeouts behind the status flags.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StatusConfig {
    /// If set, the contribution timeout (s) of every source that does not set its own
    /// (`gnss.contrib_timeout_s`, …); unset, each source has its own default
    /// ([`SourceTimeouts`]).
    pub contrib_timeout_s: Option<f64>,
    /// If set, the lost timeout (s) of every source that does not set its own.
    pub lost_timeout_s: Option<f64>,
    /// Without a fused absolute position for this long the pose is dead-reckoned.
    pub dead_reckoning_after_s: f64,
    /// The output is valid while the horizontal 1-σ stays below this.
    pub valid_max_sigma_xy_m: f64,
    /// At rest: |speed| and |yaw rate| below these.
    pub at_rest_speed_mps: f64,
    pub at_rest_yaw_rate_rps: f64,
}

impl Default for StatusConfig {
    fn default() -> Self {
        Self {
            contrib_timeout_s: None,
            lost_timeout_s: None,
            dead_reckoning_after_s: 1.0,
            valid_max_sigma_xy_m: 0.5,
            at_rest_speed_mps: 0.02,
            at_rest_yaw_rate_rps: 0.01,
        }
    }
}

/// When a source counts as contributing (it fused within `contrib_s` of the horizon) and as
/// lost (nothing arrived for `lost_s`). Each sensor's rate sets its own: a timeout is a number
/// of missed samples, not one figure for a 5 Hz receiver and a 250 Hz flow sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SourceTimeouts {
    pub contrib_s: f64,
    pub lost_s: f64,
}

impl SourceTimeouts {
    /// GNSS at 5 Hz: contributing within 1 s (5 epochs; PX4 `no_aid_timeout_max` 1 s), lost
    /// after 1 s (5 epochs in a row missing is a dead link or receiver, not a skipped epoch;
    /// raise it for a receiver at 1 Hz).
    pub const GNSS: Self = Self {
        contrib_s: 1.0,
        lost_s: 1.0,
    };
    /// PX4Flow read at 250 Hz, fused at 50 Hz: contributing within 0.5 s (25 fused averages),
    /// lost after 0.25 s (~60 reads: beyond any I2C retry burst, soon enough that a dead
    /// sensor shows within a few poses of the timer taking over).
    pub const FLOW: Self = Self {
        contrib_s: 0.5,
        lost_s: 0.25,
    };
    /// HMC5883L at 75 Hz, fused at 5 Hz: contributing within 1 s (5 headings), lost after
    /// 0.5 s (~37 reads).
    pub const MAG: Self = Self {
        contrib_s: 1.0,
        lost_s: 0.5,
    };
    /// Odometer: an edge or a 100 ms heartbeat at least; contributing within 1 s, lost after
    /// 0.5 s (5 heartbeats).
    pub const WHEEL: Self = Self {
        contrib_s: 1.0,
        lost_s: 0.5,
    };
}

/// A configuration value out of range; `key` is the dotted key in the `[fusion]` table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigInvalid {
    pub key: &'static str,
    pub message: &'static str,
}

impl fmt::Display for ConfigInvalid {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "fusion.{}: {}", self.key, self.message)
    }
}

impl std::error::Error for ConfigInvalid {}

impl FusionConfig {
    /// The effective timeouts of `sensor`: its own keys, else `status.*`, else its default.
    pub fn source_timeouts(&self, sensor: Sensor) -> SourceTimeouts {
        let (own_c, own_l, d) = match sensor {
            Sensor::Gnss => (
                self.gnss.contrib_timeout_s,
                self.gnss.lost_timeout_s,
                SourceTimeouts::GNSS,
            ),
            Sensor::Flow => (
                self.flow.contrib_timeout_s,
                self.flow.lost_timeout_s,
                SourceTimeouts::FLOW,
            ),
            Sensor::Mag => (
                self.mag.contrib_timeout_s,
                self.mag.lost_timeout_s,
                SourceTimeouts::MAG,
            ),
            Sensor::Wheel => (
                self.wheel.contrib_timeout_s,
                self.wheel.lost_timeout_s,
                SourceTimeouts::WHEEL,
            ),
        };
        SourceTimeouts {
            contrib_s: own_c
                .or(self.status.contrib_timeout_s)
                .unwrap_or(d.contrib_s),
            lost_s: own_l.or(self.status.lost_timeout_s).unwrap_or(d.lost_s),
        }
    }

    /// Checks every range; the error names the key.
    pub fn validate(&self) -> Result<(), ConfigInvalid> {
        fn bad(key: &'static str, message: &'static str) -> Result<(), ConfigInvalid> {
            Err(ConfigInvalid { key, message })
        }
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        if !(500..=100_000).contains(&self.step_us) {
            return bad("step_us", "must be within 500..=100000 µs");
        }
        if u64::from(self.horizon_ms) * 1000 < u64::from(self.step_us) || self.horizon_ms > 2000 {
            return bad(
                "horizon_ms",
                "must be at least one step and at most 2000 ms",
            );
        }
        if self.max_future_ms == 0 || self.max_future_ms > 10_000 {
            return bad("max_future_ms", "must be within 1..=10000 ms");
        }
        if !nonneg(self.output_tau_s) || self.output_tau_s > 10.0 {
            return bad("output_tau_s", "must be within 0..=10 s");
        }
        if !nonneg(self.scale_estimation_window_s) {
            return bad("scale_estimation_window_s", "must be >= 0");
        }
        if !nonneg(self.scale_estimation_min_speed_mps) {
            return bad("scale_estimation_min_speed_mps", "must be >= 0");
        }
        let i = &self.init;
        for (k, v) in [
            ("init.speed_sigma_mps", i.speed_sigma_mps),
            ("init.yaw_rate_sigma_rps", i.yaw_rate_sigma_rps),
            ("init.gyro_bias_sigma_rps", i.gyro_bias_sigma_rps),
            ("init.flow_scale_sigma", i.flow_scale_sigma),
            ("init.wheel_scale_sigma", i.wheel_scale_sigma),
            ("init.mag_bias_sigma_rad", i.mag_bias_sigma_rad),
            (
                "init.uncalibrated_heading_sigma_rad",
                i.uncalibrated_heading_sigma_rad,
            ),
            ("init.course_heading_sigma_rad", i.course_heading_sigma_rad),
            ("init.course_min_speed_mps", i.course_min_speed_mps),
        ] {
            if !pos(v) {
                return bad(k, "must be > 0");
            }
        }
        let p = &self.process;
        for (k, v) in [
            ("process.position_mps_rthz", p.position_mps_rthz),
            ("process.accel_mps2_rthz", p.accel_mps2_rthz),
            ("process.yaw_accel_rps2_rthz", p.yaw_accel_rps2_rthz),
            ("process.gyro_bias_rps_rthz", p.gyro_bias_rps_rthz),
            (
                "process.gyro_bias_turn_rps_rtrad",
                p.gyro_bias_turn_rps_rtrad,
            ),
            ("process.flow_scale_rthz", p.flow_scale_rthz),
            ("process.wheel_scale_rthz", p.wheel_scale_rthz),
            ("process.mag_bias_rad_rthz", p.mag_bias_rad_rthz),
            ("process.mag_bias_turn_rad_rtrad", p.mag_bias_turn_rad_rtrad),
        ] {
            if !nonneg(v) {
                return bad(k, "must be >= 0");
            }
        }
        let g = &self.gnss;
        if !(g
            .lever_arm_m
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 10.0))
        {
            return bad("gnss.lever_arm_m", "must be finite and within ±10 m");
        }
        for (k, v) in [
            ("gnss.fixed_floor_m", g.fixed_floor_m),
            ("gnss.float_floor_m", g.float_floor_m),
            ("gnss.gnss3d_floor_m", g.gnss3d_floor_m),
            ("gnss.max_p_dop", g.max_p_dop),
            ("gnss.max_h_acc_m", g.max_h_acc_m),
            ("gnss.pos_gate_nis", g.pos_gate_nis),
            (
                "gnss.plausibility_max_speed_mps",
                g.plausibility_max_speed_mps,
            ),
            ("gnss.plausibility_k_sigma", g.plausibility_k_sigma),
            ("gnss.reset_after_s", g.reset_after_s),
            ("gnss.vel_floor_mps", g.vel_floor_mps),
            ("gnss.vel_gate_nis", g.vel_gate_nis),
            ("gnss.max_s_acc_mps", g.max_s_acc_mps),
            ("gnss.degraded_correlation_s", g.degraded_correlation_s),
            ("gnss.candidate_floor_m", g.candidate_floor_m),
            ("gnss.trust_spread_m", g.trust_spread_m),
        ] {
            if !pos(v) {
                return bad(k, "must be > 0");
            }
        }
        if !nonneg(g.fixed_hold_s) {
            return bad("gnss.fixed_hold_s", "must be >= 0");
        }
        let i = &self.integrity;
        if !(i.risk_per_pose > 0.0 && i.risk_per_pose < 0.5) {
            return bad("integrity.risk_per_pose", "must be within (0, 0.5)");
        }
        for (k, v) in [
            ("integrity.rtk_fault_m", i.rtk_fault_m),
            ("integrity.degraded_fault_m", i.degraded_fault_m),
            (
                "integrity.dead_reckoning_fault_per_m",
                i.dead_reckoning_fault_per_m,
            ),
            ("integrity.resolve_s", i.resolve_s),
            ("integrity.confirm_jump_m", i.confirm_jump_m),
        ] {
            if !nonneg(v) {
                return bad(k, "must be >= 0");
            }
        }
        if !pos(self.output_max_correction_mps) {
            return bad("output_max_correction_mps", "must be > 0");
        }
        if !(1..=crate::aid::gnss::TRUST_WINDOW as u32).contains(&g.trust_epochs) {
            return bad("gnss.trust_epochs", "must be within 1..=32");
        }
        if !nonneg(g.plausibility_margin_m) {
            return bad("gnss.plausibility_margin_m", "must be >= 0");
        }
        let f = &self.flow;
        if !(f
            .position_m
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 10.0))
        {
            return bad("flow.position_m", "must be finite and within ±10 m");
        }
        if !(1..=50).contains(&f.decimation) {
            return bad("flow.decimation", "must be within 1..=50");
        }
        if !(1..=50).contains(&f.gyro_decimation) {
            return bad("flow.gyro_decimation", "must be within 1..=50");
        }
        for (k, v) in [
            ("flow.los_noise_rps", f.los_noise_rps),
            ("flow.max_los_rate_rps", f.max_los_rate_rps),
            ("flow.max_ground_distance_m", f.max_ground_distance_m),
            ("flow.nominal_interval_s", f.nominal_interval_s),
            ("flow.gate_sd", f.gate_sd),
            ("flow.gyro_noise_rps", f.gyro_noise_rps),
            ("flow.gyro_quantum_rad", f.gyro_quantum_rad),
            ("flow.gyro_gate_sd", f.gyro_gate_sd),
            ("flow.max_yaw_rate_rps", f.max_yaw_rate_rps),
        ] {
            if !pos(v) {
                return bad(k, "must be > 0");
            }
        }
        if !nonneg(f.min_ground_distance_m) || f.min_ground_distance_m >= f.max_ground_distance_m {
            return bad(
                "flow.min_ground_distance_m",
                "must be >= 0 and below flow.max_ground_distance_m",
            );
        }
        let m = &self.mag;
        if !(m.declination_deg.is_finite() && m.declination_deg.abs() <= 180.0) {
            return bad("mag.declination_deg", "must be within ±180°");
        }
        if !(1..=50).contains(&m.decimation) {
            return bad("mag.decimation", "must be within 1..=50");
        }
        if !pos(m.heading_noise_rad) {
            return bad("mag.heading_noise_rad", "must be > 0");
        }
        if !pos(m.gate_sd) {
            return bad("mag.gate_sd", "must be > 0");
        }
        if !(pos(m.norm_tolerance) && m.norm_tolerance < 1.0) {
            return bad("mag.norm_tolerance", "must be within (0, 1)");
        }
        for (k, v) in [
            ("mag.disturbance_threshold_rad", m.disturbance_threshold_rad),
            ("mag.disturbance_window_s", m.disturbance_window_s),
            ("mag.disturbance_max_s", m.disturbance_max_s),
        ] {
            if !pos(v) {
                return bad(k, "must be > 0");
            }
        }
        let w = &self.wheel;
        if !(w.lateral_m.is_finite() && w.lateral_m.abs() <= 10.0) {
            return bad("wheel.lateral_m", "must be finite and within ±10 m");
        }
        for (k, v) in [
            ("wheel.noise_base_mps", w.noise_base_mps),
            ("wheel.gate_nis", w.gate_nis),
            ("wheel.slip_reject_ratio", w.slip_reject_ratio),
            ("wheel.slip_min_ref_speed_mps", w.slip_min_ref_speed_mps),
            ("wheel.heartbeat_max_bound_mps", w.heartbeat_max_bound_mps),
            ("wheel.max_interval_s", w.max_interval_s),
        ] {
            if !pos(v) {
                return bad(k, "must be > 0");
            }
        }
        if !nonneg(w.noise_per_speed) {
            return bad("wheel.noise_per_speed", "must be >= 0");
        }
        if !nonneg(w.slip_inflate_ratio) || w.slip_inflate_ratio > w.slip_reject_ratio {
            return bad(
                "wheel.slip_inflate_ratio",
                "must be >= 0 and at most wheel.slip_reject_ratio",
            );
        }
        if !(w.slip_inflate_factor.is_finite() && w.slip_inflate_factor >= 1.0) {
            return bad("wheel.slip_inflate_factor", "must be >= 1");
        }
        if !nonneg(w.max_midpoint_shift_s)
            || w.max_midpoint_shift_s * 1000.0 >= f64::from(self.horizon_ms)
        {
            return bad(
                "wheel.max_midpoint_shift_s",
                "must be >= 0 and shorter than the horizon",
            );
        }
        for (k, a) in [
            ("flow.adaptive", &self.flow.adaptive),
            ("mag.adaptive", &self.mag.adaptive),
            ("wheel.adaptive", &self.wheel.adaptive),
        ] {
            if !(1..=crate::aid::consistency::ADAPTIVE_CAP as u32).contains(&a.window) {
                return bad(
                    match k {
                        "flow.adaptive" => "flow.adaptive.window",
                        "mag.adaptive" => "mag.adaptive.window",
                        _ => "wheel.adaptive.window",
                    },
                    "must be within 1..=64",
                );
            }
            if !(a.max_factor.is_finite() && a.max_factor >= 1.0) {
                return bad(
                    match k {
                        "flow.adaptive" => "flow.adaptive.max_factor",
                        "mag.adaptive" => "mag.adaptive.max_factor",
                        _ => "wheel.adaptive.max_factor",
                    },
                    "must be >= 1",
                );
            }
        }
        let c = &self.consistency;
        for (k, v) in [
            ("consistency.tick_s", c.tick_s),
            ("consistency.window_s", c.window_s),
            ("consistency.one_sided_z", c.one_sided_z),
            ("consistency.release_s", c.release_s),
            ("consistency.frozen_s", c.frozen_s),
            ("consistency.moving_speed_mps", c.moving_speed_mps),
            ("consistency.stall_ratio", c.stall_ratio),
            ("consistency.stall_s", c.stall_s),
            ("consistency.flow_max_age_s", c.flow_max_age_s),
            ("consistency.wheel_max_age_s", c.wheel_max_age_s),
            ("consistency.gnss_max_age_s", c.gnss_max_age_s),
        ] {
            if !pos(v) {
                return bad(k, "must be > 0");
            }
        }
        for (k, v) in [
            ("consistency.conflict_hold_s", c.conflict_hold_s),
            ("consistency.relative_tolerance", c.relative_tolerance),
            ("consistency.speed_floor_mps", c.speed_floor_mps),
            ("consistency.accel_tolerance_mps2", c.accel_tolerance_mps2),
        ] {
            if !nonneg(v) {
                return bad(k, "must be >= 0");
            }
        }
        if c.min_comparisons == 0
            || c.min_comparisons as usize > crate::aid::consistency::PAIR_WINDOW_CAP
        {
            return bad("consistency.min_comparisons", "must be within 1..=32");
        }
        if c.isolate_ticks == 0 {
            return bad("consistency.isolate_ticks", "must be >= 1");
        }
        // A pair compared every tick must fit its window in the fixed buffer.
        if c.window_s / c.tick_s > crate::aid::consistency::PAIR_WINDOW_CAP as f64 {
            return bad(
                "consistency.window_s",
                "must be at most 32 ticks (consistency.tick_s)",
            );
        }
        let s = &self.status;
        for (k, v) in [
            ("status.contrib_timeout_s", s.contrib_timeout_s),
            ("status.lost_timeout_s", s.lost_timeout_s),
            ("gnss.contrib_timeout_s", self.gnss.contrib_timeout_s),
            ("gnss.lost_timeout_s", self.gnss.lost_timeout_s),
            ("flow.contrib_timeout_s", self.flow.contrib_timeout_s),
            ("flow.lost_timeout_s", self.flow.lost_timeout_s),
            ("mag.contrib_timeout_s", self.mag.contrib_timeout_s),
            ("mag.lost_timeout_s", self.mag.lost_timeout_s),
            ("wheel.contrib_timeout_s", self.wheel.contrib_timeout_s),
            ("wheel.lost_timeout_s", self.wheel.lost_timeout_s),
        ] {
            if let Some(v) = v
                && !pos(v)
            {
                return bad(k, "must be > 0");
            }
        }
        for (k, v) in [
            ("status.dead_reckoning_after_s", s.dead_reckoning_after_s),
            ("status.valid_max_sigma_xy_m", s.valid_max_sigma_xy_m),
            ("status.at_rest_speed_mps", s.at_rest_speed_mps),
            ("status.at_rest_yaw_rate_rps", s.at_rest_yaw_rate_rps),
        ] {
            if !pos(v) {
                return bad(k, "must be > 0");
            }
        }
        Ok(())
    }
}

/// Seconds → integer nanoseconds (rounded), the only place f64 time becomes `i64`.
pub(crate) fn s_to_ns(s: f64) -> i64 {
    libm::round(s * 1e9) as i64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_match_the_scenario_mounting() {
        let c = FusionConfig::default();
        c.validate().unwrap();
        assert_eq!(c.gnss.lever_arm_m, [0.30, 0.0]);
        assert_eq!(c.flow.position_m, [0.25, 0.0]);
        assert_eq!((c.step_us, c.horizon_ms), (4000, 200));
        // The horizon from a source's worst delay: margin, 10 ms steps, bounds.
        assert_eq!(FusionConfig::horizon_ms_for_delay(100.0), 200);
        assert_eq!(FusionConfig::horizon_ms_for_delay(189.6), 210);
        assert_eq!(FusionConfig::horizon_ms_for_delay(400.0), 420);
        assert_eq!(FusionConfig::horizon_ms_for_delay(5000.0), 1000);
        assert_eq!(FusionConfig::horizon_ms_for_delay(f64::NAN), 1000);
    }

    #[test]
    fn bad_values_name_their_key() {
        let mut c = FusionConfig::default();
        c.gnss.fixed_floor_m = 0.0;
        assert_eq!(c.validate().unwrap_err().key, "gnss.fixed_floor_m");
        let c = FusionConfig {
            horizon_ms: 0,
            ..FusionConfig::default()
        };
        assert_eq!(c.validate().unwrap_err().key, "horizon_ms");
        let mut c = FusionConfig::default();
        c.flow.los_noise_rps = -0.01;
        let e = c.validate().unwrap_err();
        assert_eq!(e.to_string(), "fusion.flow.los_noise_rps: must be > 0");
        let mut c = FusionConfig::default();
        c.wheel.max_midpoint_shift_s = 0.5;
        assert_eq!(c.validate().unwrap_err().key, "wheel.max_midpoint_shift_s");
        let mut c = FusionConfig::default();
        c.mag.declination_deg = f64::NAN;
        assert_eq!(c.validate().unwrap_err().key, "mag.declination_deg");
    }
}
