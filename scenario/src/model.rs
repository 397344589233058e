//! The scenario schema: trajectory and sensor-model parameters.
//!
//! Every struct has defaults (those of the built-in `demo` scenario), so a scenario file only
//! states what differs. Unknown keys are errors. Units are in the key names.

use serde::Deserialize;

/// Which side of the first row the following rows lie on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TurnSide {
    Left,
    Right,
}

/// A field of straight crop rows driven in a serpentine, joined by headland turns
/// (quarter arc, straight, quarter arc). `rows = 1` is a single straight run.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrajectorySpec {
    pub rows: u32,
    pub row_length_m: f64,
    /// Distance between consecutive driven rows.
    pub row_spacing_m: f64,
    /// Radius of the headland arcs (at most half the row spacing).
    pub turn_radius_m: f64,
    pub row_speed_mps: f64,
    pub turn_speed_mps: f64,
    /// Magnitude of every speed change.
    pub accel_mps2: f64,
    /// Time standing still at the start (lets the filter initialise).
    pub start_wait_s: f64,
    /// Direction of the first row, ENU, counter-clockwise from east.
    pub heading_deg: f64,
    /// Start of the first row in the local ENU frame (origin at the datum / base station).
    pub start_m: [f64; 2],
    pub turn_side: TurnSide,
}

impl Default for TrajectorySpec {
    fn default() -> Self {
        Self {
            rows: 4,
            row_length_m: 25.0,
            row_spacing_m: 3.0,
            turn_radius_m: 1.5,
            row_speed_mps: 0.8,
            turn_speed_mps: 0.5,
            accel_mps2: 0.5,
            start_wait_s: 3.0,
            heading_deg: 0.0,
            start_m: [5.0, 5.0],
            turn_side: TurnSide::Left,
        }
    }
}

/// WGS84 datum of the local ENU frame: the RTK base station's antenna.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Datum {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub height_m: f64,
}

impl Default for Datum {
    fn default() -> Self {
        // A market garden near Freising, Bavaria.
        Self {
            lat_deg: 48.402_315,
            lon_deg: 11.739_812,
            height_m: 486.0,
        }
    }
}

/// Carrier-phase state of the simulated receiver during a window.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum RtkState {
    #[serde(rename = "fixed")]
    Fixed,
    #[serde(rename = "float")]
    Float,
    /// Plain 3-D GNSS, no carrier solution.
    #[serde(rename = "3d")]
    Gnss3d,
    /// No fix (trees, buildings): the receiver still sends epochs, with fixType 0.
    #[serde(rename = "none")]
    NoFix,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GnssWindow {
    pub from_s: f64,
    pub to_s: f64,
    pub state: RtkState,
}

/// A wrong integer ambiguity: during the window the receiver reports RTK *fixed* (flags,
/// hAcc as for a true fix) while its solution is off by `offset_m` (ENU, m), whatever the
/// window's state would be. Real receivers do it, most often right after reacquisition.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FalseFixWindow {
    pub from_s: f64,
    pub to_s: f64,
    pub offset_m: [f64; 2],
}

/// u-blox NEO-M8P rover.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssModel {
    pub enabled: bool,
    pub rate_hz: f64,
    /// True output latency: bytes of an epoch leave the receiver this long after its time of
    /// validity. (The producer is configured with its own estimate of it.)
    pub latency_ms: f64,
    /// Antenna position in the body frame (forward, left) relative to the reference point.
    pub lever_arm_m: [f64; 2],
    /// Antenna height above the ground (m).
    pub antenna_height_m: f64,
    pub num_sv: u8,
    pub default_state: RtkState,
    #[serde(rename = "window")]
    pub windows: Vec<GnssWindow>,
    #[serde(rename = "false_fix")]
    pub false_fixes: Vec<FalseFixWindow>,
    /// When the receiver goes from float to fixed, the float solution's error does not vanish
    /// at once: the first fixed epochs still carry it, decaying with this time constant (s;
    /// 0 = gone at the first fixed epoch).
    pub fix_decay_s: f64,
    /// Real horizontal error per axis (1σ) and its correlation time, per state.
    pub fixed_sigma_m: f64,
    pub fixed_tau_s: f64,
    pub float_sigma_m: f64,
    pub float_tau_s: f64,
    pub gnss3d_sigma_m: f64,
    pub gnss3d_tau_s: f64,
    /// hAcc the receiver *reports* per state (u-blox reports ~3 mm when fixed, optimistic).
    pub fixed_h_acc_m: f64,
    pub float_h_acc_m: f64,
    pub gnss3d_h_acc_m: f64,
    /// Velocity error per axis (1σ) and the sAcc reported.
    pub vel_sigma_mps: f64,
    pub s_acc_mps: f64,
    /// Emit NAV-HPPOSLLH, NAV-RELPOSNED (v0) and NAV-EOE in each epoch, as a configured M8P does.
    pub hppos: bool,
    pub relposned: bool,
    pub eoe: bool,
    /// Emit NAV-SAT (per-satellite C/N0 and use flags) in each epoch.
    pub nav_sat: bool,
    /// Also emit an NMEA GGA sentence per epoch (a receiver with NMEA left on), so the framer's
    /// demultiplexing runs in simulation too.
    pub nmea_gga: bool,
}

impl Default for GnssModel {
    fn default() -> Self {
        Self {
            enabled: true,
            rate_hz: 5.0,
            latency_ms: 100.0,
            lever_arm_m: [0.30, 0.0],
            antenna_height_m: 1.0,
            num_sv: 16,
            default_state: RtkState::Fixed,
            windows: vec![
                GnssWindow {
                    from_s: 20.0,
                    to_s: 30.0,
                    state: RtkState::Float,
                },
                GnssWindow {
                    from_s: 40.0,
                    to_s: 55.0,
                    state: RtkState::NoFix,
                },
            ],
            false_fixes: Vec::new(),
            fix_decay_s: 0.0,
            fixed_sigma_m: 0.007,
            fixed_tau_s: 2.0,
            float_sigma_m: 0.10,
            float_tau_s: 20.0,
            gnss3d_sigma_m: 1.0,
            gnss3d_tau_s: 60.0,
            fixed_h_acc_m: 0.003,
            float_h_acc_m: 0.15,
            gnss3d_h_acc_m: 1.5,
            vel_sigma_mps: 0.02,
            s_acc_mps: 0.05,
            hppos: true,
            relposned: true,
            eoe: true,
            nav_sat: true,
            nmea_gga: false,
        }
    }
}

impl GnssModel {
    /// Receiver state at scenario time `t_s` (the last matching window wins).
    pub fn state_at(&self, t_s: f64) -> RtkState {
        self.windows
            .iter()
            .rev()
            .find(|w| t_s >= w.from_s && t_s < w.to_s)
            .map_or(self.default_state, |w| w.state)
    }

    /// The offset of a false fix at `t_s`, if one is active (the last matching window wins).
    pub fn false_fix_at(&self, t_s: f64) -> Option<[f64; 2]> {
        self.false_fixes
            .iter()
            .rev()
            .find(|w| t_s >= w.from_s && t_s < w.to_s)
            .map(|w| w.offset_m)
    }

    /// Whether the receiver is really RTK fixed at `t_s`: it says so, and it is not a false fix.
    pub fn truly_fixed_at(&self, t_s: f64) -> bool {
        self.state_at(t_s) == RtkState::Fixed && self.false_fix_at(t_s).is_none()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlowWindowKind {
    /// No usable frames at all (lens covered, camera reset): frame count 0, quality 0.
    Dropout,
    /// Low light / no texture: quality drops and noise rises.
    BadLight,
    /// Shade (a hedge, a tunnel's edge): like `bad_light`, milder (`shade_*`).
    Shade,
    /// A frozen image (stuck camera buffer, a lens caked with mud): the block matcher finds
    /// no displacement with good quality, so the sensor reads zero motion while the robot
    /// drives. Gyro and sonar keep working.
    Frozen,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowWindow {
    pub from_s: f64,
    pub to_s: f64,
    pub kind: FlowWindowKind,
}

/// PX4Flow with sonar.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowModel {
    pub enabled: bool,
    /// Host read rate of the integral frame: 25 Hz, as the real producer's default (each
    /// read's gyro integral loses its sub-1e-4 rad remainder; at 250 Hz slow yaw rates read 0).
    pub read_rate_hz: f64,
    /// Firmware's internal flow frame rate.
    pub frame_rate_hz: f64,
    /// Sensor position in the body frame (forward, left).
    pub position_m: [f64; 2],
    /// True sonar height above the ground.
    pub height_m: f64,
    pub focal_length_px: f64,
    /// Mounting: rotation of the sensor about body z (deg). PX4's default board mounting is 270.
    pub yaw_mount_deg: f64,
    /// Per-frame pixel-flow noise (px, 1σ).
    pub flow_noise_px: f64,
    /// True scale error of the flow (lens focal length / height error): measured = k × true.
    pub scale_true: f64,
    /// Gyro white noise per flow frame (rad/s, 1σ, each axis).
    pub gyro_noise_rps: f64,
    /// Gyro bias about the body axes x, y, z (FLU, rad/s; z positive counter-clockwise).
    pub gyro_bias_rps: [f64; 3],
    pub sonar_noise_m: f64,
    pub sonar_rate_hz: f64,
    /// Quality with good light and no rotation.
    pub quality_nominal: u8,
    /// Quality lost per rad/s of yaw rate (motion blur).
    pub quality_loss_per_rps: f64,
    /// Per-frame quality scatter (1σ, quality units).
    pub quality_jitter: f64,
    /// Mean per-frame quality in a `bad_light` window.
    pub bad_light_quality: u8,
    /// Pixel-noise multiplier in a `bad_light` window.
    pub bad_light_noise_factor: f64,
    /// Fraction of frames in a `bad_light` window whose block matching fails (quality 0).
    pub bad_light_invalid_fraction: f64,
    /// Mean per-frame quality, pixel-noise multiplier and failed-frame fraction in `shade`.
    pub shade_quality: u8,
    pub shade_noise_factor: f64,
    pub shade_invalid_fraction: f64,
    /// Gyro die temperature reported in the integral frame (°C).
    pub gyro_temperature_c: f64,
    /// Probability that a bus transaction is not acknowledged (firmware busy, EMI).
    pub i2c_nack_probability: f64,
    /// Probability that a read returns one flipped bit (the Raspberry Pi clock-stretching bug
    /// corrupts data silently, without a bus error).
    pub i2c_corrupt_probability: f64,
    #[serde(rename = "window")]
    pub windows: Vec<FlowWindow>,
}

impl Default for FlowModel {
    fn default() -> Self {
        Self {
            enabled: true,
            read_rate_hz: 25.0,
            frame_rate_hz: 400.0,
            position_m: [0.25, 0.0],
            height_m: 0.30,
            focal_length_px: 666.7,
            yaw_mount_deg: 0.0,
            flow_noise_px: 0.15,
            scale_true: 1.0,
            gyro_noise_rps: 0.003,
            gyro_bias_rps: [0.0, 0.0, 0.004],
            sonar_noise_m: 0.002,
            sonar_rate_hz: 20.0,
            quality_nominal: 180,
            quality_loss_per_rps: 60.0,
            quality_jitter: 8.0,
            bad_light_quality: 40,
            bad_light_noise_factor: 4.0,
            bad_light_invalid_fraction: 0.25,
            shade_quality: 60,
            shade_noise_factor: 2.0,
            shade_invalid_fraction: 0.05,
            gyro_temperature_c: 32.0,
            i2c_nack_probability: 0.0,
            i2c_corrupt_probability: 0.0,
            windows: vec![FlowWindow::new(25.0, 26.0, FlowWindowKind::Dropout)],
        }
    }
}

impl FlowWindow {
    pub fn new(from_s: f64, to_s: f64, kind: FlowWindowKind) -> Self {
        Self { from_s, to_s, kind }
    }
}

impl FlowModel {
    pub fn window_at(&self, t_s: f64) -> Option<FlowWindowKind> {
        self.windows
            .iter()
            .rev()
            .find(|w| t_s >= w.from_s && t_s < w.to_s)
            .map(|w| w.kind)
    }
}

/// A metal object that adds a local field (ENU, gauss) within `radius_m` of `center_m`,
/// fading linearly to zero at the radius.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagDisturbance {
    pub center_m: [f64; 2],
    pub radius_m: f64,
    pub field_gauss: [f64; 3],
}

/// HMC5883L with hard- and soft-iron distortion.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MagModel {
    pub enabled: bool,
    pub rate_hz: f64,
    /// Earth field: total intensity, inclination (down positive), declination (east positive).
    pub field_gauss: f64,
    pub inclination_deg: f64,
    pub declination_deg: f64,
    /// Hard iron (sensor frame, gauss): m = A b + c.
    pub hard_iron_gauss: [f64; 3],
    /// Soft iron (row-major 3×3, sensor frame).
    pub soft_iron: [[f64; 3]; 3],
    pub noise_gauss: f64,
    /// Configured gain (LSB/gauss): one of the HMC5883L's eight.
    pub gain_lsb_per_gauss: u32,
    #[serde(rename = "disturbance")]
    pub disturbances: Vec<MagDisturbance>,
    /// Probability that one I2C transaction with the simulated chip is not acknowledged (a
    /// flaky bus, long wires): exercises the driver's bounded retries.
    pub nack_probability: f64,
    /// The self-test strap field relative to the datasheet's nominal 1.16 / 1.16 / 1.08 Ga
    /// (a part-to-part spread; a dead strap would be 0).
    pub bias_field_scale: f64,
}

impl Default for MagModel {
    fn default() -> Self {
        Self {
            enabled: true,
            rate_hz: 75.0,
            field_gauss: 0.48,
            inclination_deg: 64.0,
            declination_deg: 3.5,
            hard_iron_gauss: [0.12, -0.09, 0.05],
            soft_iron: [[1.06, 0.04, 0.01], [0.04, 0.94, 0.02], [0.01, 0.02, 1.01]],
            noise_gauss: 0.0015,
            gain_lsb_per_gauss: 1090,
            disturbances: Vec::new(),
            nack_probability: 0.0,
            bias_field_scale: 1.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlipWindow {
    pub from_s: f64,
    pub to_s: f64,
    /// Wheel surface speed = true speed × (1 + slip_ratio).
    pub slip_ratio: f64,
}

/// Hall sensor on one wheel with magnets around the rim.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdomModel {
    pub enabled: bool,
    pub magnets_per_turn: u32,
    /// Nominal circumference (what the producer is configured with).
    pub wheel_circumference_m: f64,
    /// Real circumference on this soil (tyre compression): the wheel-scale error.
    pub true_circumference_m: f64,
    /// Wheel position across the body (left positive): a side wheel sees v − ω·y.
    pub wheel_lateral_m: f64,
    /// Fraction of each magnet sector during which the sensor output is high.
    pub duty_cycle: f64,
    pub edge_jitter_us: f64,
    /// Probability that an edge bounces (a short extra pulse right after it: a weak magnet at the
    /// switching threshold, vibration).
    pub bounce_probability: f64,
    /// How long after the edge a bounce ends (µs).
    pub bounce_width_us: f64,
    #[serde(rename = "slip")]
    pub slips: Vec<SlipWindow>,
}

impl Default for OdomModel {
    fn default() -> Self {
        Self {
            enabled: true,
            magnets_per_turn: 8,
            wheel_circumference_m: 1.25,
            true_circumference_m: 1.2475,
            wheel_lateral_m: 0.0,
            duty_cycle: 0.5,
            edge_jitter_us: 30.0,
            bounce_probability: 0.0,
            bounce_width_us: 60.0,
            slips: vec![SlipWindow {
                from_s: 60.0,
                to_s: 65.0,
                slip_ratio: 0.15,
            }],
        }
    }
}

impl OdomModel {
    pub fn slip_at(&self, t_s: f64) -> f64 {
        self.slips
            .iter()
            .rev()
            .find(|w| t_s >= w.from_s && t_s < w.to_s)
            .map_or(0.0, |w| w.slip_ratio)
    }
}

/// Ground-truth publication.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TruthModel {
    pub rate_hz: f64,
}

impl Default for TruthModel {
    fn default() -> Self {
        Self { rate_hz: 250.0 }
    }
}

/// Uneven ground: the body's roll and pitch as a function of the distance driven (a bump
/// profile, so the tilt is the same wherever the robot stands and stays put while it stands).
/// Every sensor sees the same tilt: the magnetometer's field is rotated by it (a level-assumed
/// heading carries ≈ tilt·tan(inclination) of error), the sonar measures the slant range,
/// and the flow sensor and its gyro both see the roll and pitch rates.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GroundModel {
    /// RMS roll and RMS pitch (deg, each); 0 = level ground.
    pub tilt_sigma_deg: f64,
    /// Shortest and longest wavelength of the bumps (m of travel).
    pub bump_wavelength_m: [f64; 2],
}

impl Default for GroundModel {
    fn default() -> Self {
        Self {
            tilt_sigma_deg: 0.0,
            bump_wavelength_m: [0.8, 4.0],
        }
    }
}

/// Per-seed variation of a scenario: each range present is drawn (uniformly) once per seed,
/// so a scenario is judged on a family of runs, not tuned to one. See [`crate::Scenario::for_seed`].
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VariationSpec {
    /// Every GNSS, false-fix, flow and slip window moves by the same shift (s).
    pub event_shift_s: Option<[f64; 2]>,
    /// `flow.scale_true` (lens focal-length and sonar-height error).
    pub flow_scale: Option<[f64; 2]>,
    /// Magnitude of the gyro's z bias (rad/s), sign drawn too.
    pub gyro_bias_z_rps: Option<[f64; 2]>,
    /// How far the receiver's true latency is from the configured one (ms), sign drawn too:
    /// `gnss.latency_ms` += ±U.
    pub gnss_latency_error_ms: Option<[f64; 2]>,
    /// `gnss.float_sigma_m`: how far the float solution wanders.
    pub float_sigma_m: Option<[f64; 2]>,
    /// Magnitude of every false fix's offset (m); its direction is drawn too.
    pub false_fix_offset_m: Option<[f64; 2]>,
}

impl VariationSpec {
    /// The ranges by key, for validation.
    pub fn ranges(&self) -> [(&'static str, Option<[f64; 2]>); 6] {
        [
            ("vary.event_shift_s", self.event_shift_s),
            ("vary.flow_scale", self.flow_scale),
            ("vary.gyro_bias_z_rps", self.gyro_bias_z_rps),
            ("vary.gnss_latency_error_ms", self.gnss_latency_error_ms),
            ("vary.float_sigma_m", self.float_sigma_m),
            ("vary.false_fix_offset_m", self.false_fix_offset_m),
        ]
    }

    pub fn is_empty(&self) -> bool {
        self.ranges().iter().all(|(_, r)| r.is_none())
    }
}
