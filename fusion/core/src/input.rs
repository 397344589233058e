//! What the core consumes: timestamped measurements, already decoded and in SI units.
//!
//! The process loop converts shared-memory samples into these; the benchmark and replay tools
//! build the same values from the same samples, so every path feeds the core identically.
//! Times are integer nanoseconds on one monotonic clock (`i64`); no floating-point time is ever
//! accumulated.

/// The four aiding sources. The discriminant is the tie-break in the total input order
/// `(t_meas_ns, sensor, generation, seq)` and the index into per-sensor status arrays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Sensor {
    Gnss = 0,
    Flow = 1,
    Mag = 2,
    Wheel = 3,
}

impl Sensor {
    pub const ALL: [Sensor; 4] = [Sensor::Gnss, Sensor::Flow, Sensor::Mag, Sensor::Wheel];
    pub fn index(self) -> usize {
        self as usize
    }
}

/// One measurement with its identity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// When the quantity was measured.
    pub t_meas_ns: i64,
    /// Publisher run: incremented by the caller whenever the producer changes (new pid or a
    /// sequence restart), so a restarted producer's seq 0 is not a duplicate.
    pub generation: u32,
    /// The producer's sequence number within its run.
    pub seq: u64,
    pub kind: MeasurementKind,
}

impl Measurement {
    pub fn sensor(&self) -> Sensor {
        match self.kind {
            MeasurementKind::Gnss(_) => Sensor::Gnss,
            MeasurementKind::Flow(_) => Sensor::Flow,
            MeasurementKind::Mag(_) => Sensor::Mag,
            MeasurementKind::Wheel(_) => Sensor::Wheel,
        }
    }

    /// The total order key.
    pub fn order_key(&self) -> (i64, Sensor, u32, u64) {
        (self.t_meas_ns, self.sensor(), self.generation, self.seq)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MeasurementKind {
    Gnss(GnssMeas),
    Flow(FlowMeas),
    Mag(MagMeas),
    Wheel(WheelMeas),
}

/// One GNSS epoch in the local ENU frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssMeas {
    /// Antenna position east, north, up (m).
    pub enu_m: [f64; 3],
    /// Receiver-reported 1-σ accuracies (m); u-blox hAcc is optimistic when fixed.
    pub h_acc_m: f64,
    pub v_acc_m: f64,
    /// UBX fixType (0 none … 3 3-D, 4 GNSS+DR).
    pub fix_type: u8,
    /// 0 none, 1 RTK float, 2 RTK fixed.
    pub carr_soln: u8,
    pub gnss_fix_ok: bool,
    pub num_sv: u8,
    pub p_dop: f64,
    /// Horizontal velocity east, north (m/s) with its accuracy, when the receiver gave one.
    pub vel_en_mps: Option<[f64; 2]>,
    pub s_acc_mps: f64,
}

/// One PX4Flow integral frame, in the body frame (FLU) at the sensor point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowMeas {
    /// (flow − gyro) × height / T, forward and left (m/s), before scale correction.
    pub velocity_body_mps: [f64; 2],
    /// Gyro z integral / T (rad/s, CCW positive), before bias correction.
    pub yaw_rate_rps: f64,
    /// 0 … 255.
    pub quality: u8,
    pub ground_distance_m: f64,
    /// Integration window T (s).
    pub integration_s: f64,
    /// The frame integrated nothing (frame count 0).
    pub stale: bool,
    /// The sonar reading is outside its valid range.
    pub sonar_invalid: bool,
    /// The integration window is outside what the device produces in normal operation (the
    /// producer knows its read and frame periods).
    pub bad_interval: bool,
}

/// One calibrated magnetometer reading in the body frame (FRD), normalised so that |w| ≈ 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagMeas {
    pub field_body: [f64; 3],
    /// An axis overflowed: never fused.
    pub overflow: bool,
    /// A calibration was applied (an uncalibrated field is only usable for coarse alignment).
    pub calibrated: bool,
}

/// One wheel-odometer report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelMeas {
    /// Wheel surface speed over the last edge interval (m/s), from the nominal circumference.
    pub speed_mps: f64,
    /// The interval the speed was measured over (s); 0 for the first edge.
    pub interval_s: f64,
    /// `speed_mps` is only an upper bound (no edge for a while: the wheel is slow or stopped).
    pub upper_bound: bool,
    /// Metres per counted edge (the quantisation of `speed_mps`).
    pub metres_per_edge: f64,
}
