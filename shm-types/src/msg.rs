//! The sample types. Units are in the field names; times are CLOCK_MONOTONIC nanoseconds.
//!
//! Layout rules, checked at compile time for every type:
//! * `#[repr(C)]`, no implicit padding (`PlainOldDataWithoutPadding`), so a sample's bytes are
//!   fully initialised and may be logged and replayed verbatim ([`Message::as_bytes`],
//!   [`Message::from_bytes`]);
//! * no `bool`, `Option` or enum fields (not every bit pattern would be valid): flags are
//!   integers with named bit constants;
//! * the size is pinned by an assert next to the type; changing a layout means bumping the
//!   `/vN` suffix of its type name, which makes old and new processes refuse to connect
//!   (`IncompatibleTypes`) instead of misreading each other.

use core::fmt::Debug;

use iceoryx2::prelude::ZeroCopySend;
use iceoryx2_bb_derive_macros::{PlainOldDataWithoutPadding, Zeroable};
use iceoryx2_bb_elementary_traits::plain_old_data_without_padding::PlainOldDataWithoutPadding;
use iceoryx2_bb_elementary_traits::zeroable::Zeroable;

use crate::names::Source;
use agriloc_defs::status;

/// Who produced the bytes behind a sample.
#[repr(u8)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Backend {
    Unknown = 0,
    /// The real device (serial port, I2C bus, GPIO line).
    Hw = 1,
    /// The simulator's device model, fed by the scenario's ground truth.
    Sim = 2,
    /// A capture file played back through the same decoder.
    Replay = 3,
    /// Computed by a pipeline process (fusion, truth generator).
    Derived = 4,
}

impl Backend {
    pub fn from_u8(v: u8) -> Self {
        match v {
            1 => Self::Hw,
            2 => Self::Sim,
            3 => Self::Replay,
            4 => Self::Derived,
            _ => Self::Unknown,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Unknown => "unknown",
            Self::Hw => "hw",
            Self::Sim => "sim",
            Self::Replay => "replay",
            Self::Derived => "derived",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "hw" => Some(Self::Hw),
            "sim" => Some(Self::Sim),
            "replay" => Some(Self::Replay),
            _ => None,
        }
    }
}

/// Common header of every sample (32 bytes).
#[repr(C)]
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding,
)]
pub struct SampleHeader {
    /// Per-publisher sequence number, 0 for the first sample; a restarted producer starts again
    /// at 0 (with a new `producer_pid`).
    pub seq: u64,
    /// When the quantity was measured (CLOCK_MONOTONIC ns). For a pose: the time it refers to.
    pub t_meas_ns: u64,
    /// Taken just before `send()`.
    pub t_pub_ns: u64,
    /// Process id of the publisher: tells a restarted producer from the old one.
    pub producer_pid: u32,
    /// [`Backend`] as u8.
    pub backend: u8,
    /// [`Source`] as u8.
    pub source: u8,
    pub _reserved: [u8; 2],
}

impl SampleHeader {
    pub fn backend(&self) -> Backend {
        Backend::from_u8(self.backend)
    }
    pub fn source(&self) -> Option<Source> {
        Source::from_u8(self.source)
    }
}

/// Implemented by every sample type.
pub trait Message:
    Debug + Copy + ZeroCopySend + PlainOldDataWithoutPadding + Zeroable + 'static
{
    /// The pinned iceoryx2 type name (also the MCAP schema name).
    const TYPE_NAME: &'static str;
    /// The stream this type belongs to.
    const SOURCE: Source;

    fn header(&self) -> &SampleHeader;
    fn header_mut(&mut self) -> &mut SampleHeader;

    /// An all-zero sample with its header's `source` filled in.
    fn zeroed() -> Self {
        let mut m = Self::new_zeroed();
        m.header_mut().source = Self::SOURCE as u8;
        m
    }

    /// The sample's bytes. Sound because the type has no padding (checked at compile time).
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: `Self: PlainOldDataWithoutPadding` guarantees every byte is initialised.
        unsafe {
            core::slice::from_raw_parts((self as *const Self).cast::<u8>(), size_of::<Self>())
        }
    }

    /// Rebuilds a sample from bytes written by [`Message::as_bytes`]; `None` on a size mismatch.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        if bytes.len() != size_of::<Self>() {
            return None;
        }
        // SAFETY: the length matches, every bit pattern is valid for the POD fields (integers
        // and floats only), and `read_unaligned` tolerates any alignment of `bytes`.
        Some(unsafe { core::ptr::read_unaligned(bytes.as_ptr().cast::<Self>()) })
    }
}

macro_rules! message {
    ($ty:ident, $name:literal, $source:expr, size = $size:literal) => {
        impl Message for $ty {
            const TYPE_NAME: &'static str = $name;
            const SOURCE: Source = $source;
            fn header(&self) -> &SampleHeader {
                &self.header
            }
            fn header_mut(&mut self) -> &mut SampleHeader {
                &mut self.header
            }
        }
        const _: () = assert!(
            size_of::<$ty>() == $size,
            concat!(
                "layout of ",
                stringify!($ty),
                " changed: bump its /vN type name"
            )
        );
        const _: () = assert!(align_of::<$ty>() == 8);
    };
}

// ---------------------------------------------------------------------------------------------
// GNSS
// ---------------------------------------------------------------------------------------------

/// One GNSS epoch (NAV-PVT + NAV-HPPOSLLH + NAV-RELPOSNED of the same iTOW), 208 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::GnssFix/v1")]
pub struct GnssFix {
    /// `t_meas_ns` = host time of the epoch's first byte minus the configured receiver latency.
    pub header: SampleHeader,
    pub itow_ms: u32,
    /// UBX fixType: 0 none, 1 dead reckoning, 2 2-D, 3 3-D, 4 GNSS+DR, 5 time only.
    pub fix_type: u8,
    /// Carrier solution: 0 none, 1 RTK float, 2 RTK fixed ([`GnssFix::CARR_FIXED`]).
    pub carr_soln: u8,
    pub num_sv: u8,
    /// Origin of `enu_m`: [`GnssFix::ENU_NONE`], `ENU_BASE`, `ENU_DATUM`, `ENU_FIRST_FIX`.
    pub enu_origin: u8,
    /// Bit set, see the `FLAG_*` constants.
    pub flags: u32,
    /// RELPOSNED carrSoln (0/1/2), meaningful with `FLAG_RELPOS_VALID`.
    pub relpos_carr_soln: u8,
    pub _reserved: [u8; 3],
    /// WGS84 latitude / longitude (deg, with HPPOSLLH's 1e-9 deg when `FLAG_HIGH_PRECISION`).
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Height above the ellipsoid and above mean sea level (m).
    pub height_m: f64,
    pub hmsl_m: f64,
    /// Antenna position in the local ENU frame (m): east, north, up.
    pub enu_m: [f64; 3],
    /// Velocity north, east, down (m/s).
    pub vel_ned_mps: [f64; 3],
    /// Rover relative to base, north, east, down (m), with 0.1 mm parts.
    pub relpos_ned_m: [f64; 3],
    /// 1-σ accuracy of `relpos_ned_m` (m).
    pub relpos_acc_ned_m: [f64; 3],
    pub h_acc_m: f64,
    pub v_acc_m: f64,
    pub s_acc_mps: f64,
    pub p_dop: f64,
}
message!(GnssFix, "agriloc::GnssFix/v1", Source::Gnss, size = 208);

impl GnssFix {
    pub const FLAG_GNSS_FIX_OK: u32 = 1 << 0;
    pub const FLAG_DIFF_SOLN: u32 = 1 << 1;
    /// lat/lon/height carry NAV-HPPOSLLH's high-precision parts.
    pub const FLAG_HIGH_PRECISION: u32 = 1 << 2;
    /// A NAV-RELPOSNED (v0) of this epoch was decoded.
    pub const FLAG_HAS_RELPOS: u32 = 1 << 3;
    /// RELPOSNED relPosValid.
    pub const FLAG_RELPOS_VALID: u32 = 1 << 4;
    /// `vel_ned_mps` and `s_acc_mps` are valid.
    pub const FLAG_HAS_VELOCITY: u32 = 1 << 5;
    /// `enu_m` is valid.
    pub const FLAG_ENU_VALID: u32 = 1 << 6;
    /// The epoch was closed by NAV-EOE (rather than by a new iTOW or a timeout).
    pub const FLAG_CLOSED_BY_EOE: u32 = 1 << 7;

    pub const CARR_NONE: u8 = 0;
    pub const CARR_FLOAT: u8 = 1;
    pub const CARR_FIXED: u8 = 2;

    pub const ENU_NONE: u8 = 0;
    /// Origin at the RTK base (from RELPOSNED).
    pub const ENU_BASE: u8 = 1;
    /// Origin at a configured datum.
    pub const ENU_DATUM: u8 = 2;
    /// Origin at the first valid fix.
    pub const ENU_FIRST_FIX: u8 = 3;

    pub fn has(&self, flag: u32) -> bool {
        self.flags & flag != 0
    }
}

// ---------------------------------------------------------------------------------------------
// PX4Flow
// ---------------------------------------------------------------------------------------------

/// One PX4Flow integral frame, decoded and rotated into the body frame (FLU), 128 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::FlowSample/v1")]
pub struct FlowSample {
    /// `t_meas_ns` = host time of the read minus half the integration window.
    pub header: SampleHeader,
    /// Integration window of this frame (µs).
    pub integration_us: u32,
    /// Age of the sonar reading (µs).
    pub sonar_age_us: u32,
    /// Flow frames accumulated since the last readout (0 = stale frame).
    pub frame_count: u16,
    /// Mean quality of the accumulated frames, 0 (bad) .. 255.
    pub quality: u8,
    /// See the `FLAG_*` constants.
    pub flags: u8,
    pub _reserved: u32,
    /// Optical-flow integrals about body x and y (rad), after the mounting rotation (FLU axes,
    /// rotations positive in the gyro's sense).
    pub flow_integral_rad: [f64; 2],
    /// Gyro integrals about body x, y, z (rad).
    pub gyro_integral_rad: [f64; 3],
    /// Sonar ground distance (m).
    pub ground_distance_m: f64,
    pub gyro_temperature_c: f64,
    /// Ground velocity of the sensor point in the body frame, forward and left (m/s):
    /// (flow − gyro) × height / T, before any scale correction.
    pub velocity_body_mps: [f64; 2],
    /// Gyro z integral / T (rad/s, counter-clockwise positive).
    pub yaw_rate_rps: f64,
}
message!(
    FlowSample,
    "agriloc::FlowSample/v1",
    Source::Flow,
    size = 128
);

impl FlowSample {
    /// frame_count_since_last_readout was 0: nothing new was integrated.
    pub const FLAG_STALE: u8 = 1 << 0;
    /// Quality 0: the image gave no usable flow (bad light, no texture).
    pub const FLAG_QUALITY_ZERO: u8 = 1 << 1;
    /// Ground distance outside the sonar's valid range.
    pub const FLAG_SONAR_INVALID: u8 = 1 << 2;
    /// Integration window outside [0.7, 1.3] × expected.
    pub const FLAG_BAD_INTERVAL: u8 = 1 << 3;

    pub fn has(&self, flag: u8) -> bool {
        self.flags & flag != 0
    }
}

// ---------------------------------------------------------------------------------------------
// HMC5883L
// ---------------------------------------------------------------------------------------------

/// One HMC5883L reading, 112 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::MagSample/v1")]
pub struct MagSample {
    /// `t_meas_ns` = host time of the 6-byte data read.
    pub header: SampleHeader,
    /// Raw counts as read, in sensor axes X, Y, Z (the wire order X, Z, Y already undone).
    pub raw_counts: [i16; 3],
    /// See the `FLAG_*` constants.
    pub flags: u8,
    pub _reserved: u8,
    pub gain_lsb_per_gauss: u32,
    pub _reserved2: u32,
    /// Field in the body frame (FRD: x forward, y right, z down) in gauss, uncalibrated.
    pub field_body_gauss: [f64; 3],
    /// Calibrated field w = W (m − c) in the body frame; |w| ≈ 1 when undisturbed.
    pub field_calibrated: [f64; 3],
    /// Magnetic heading, clockwise from magnetic north (rad), level-sensor formula
    /// atan2(−w_y, w_x); NaN-free: 0 with `FLAG_OVERFLOW`.
    pub heading_mag_rad: f64,
    /// |w|, the calibrated field magnitude (≈ 1).
    pub field_norm: f64,
}
message!(MagSample, "agriloc::MagSample/v1", Source::Mag, size = 112);

impl MagSample {
    /// An axis read −4096 (ADC or bias-math overflow): the sample must not be fused.
    pub const FLAG_OVERFLOW: u8 = 1 << 0;
    /// `field_calibrated` used a loaded calibration (otherwise it is the scaled raw field).
    pub const FLAG_CALIBRATED: u8 = 1 << 1;

    pub fn has(&self, flag: u8) -> bool {
        self.flags & flag != 0
    }
}

// ---------------------------------------------------------------------------------------------
// Hall wheel odometer
// ---------------------------------------------------------------------------------------------

/// One counted Hall edge, or a heartbeat while the wheel stands still, 88 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::WheelOdom/v1")]
pub struct WheelOdom {
    /// `t_meas_ns` = kernel timestamp of the edge (CLOCK_MONOTONIC), or the heartbeat time.
    pub header: SampleHeader,
    /// Edges counted since the producer started, including the missed edges recovered from
    /// kernel sequence-number gaps.
    pub edges_total: u64,
    /// Edges the kernel reported lost (sequence-number gaps).
    pub missed_edges: u64,
    /// The time `speed_mps` was measured over (ns): one magnet sector (the last interval when
    /// counting rising edges, the last two when counting both); 0 for the very first edge.
    pub interval_ns: u64,
    /// `EVENT_*`: what this sample reports.
    pub event: u8,
    pub flags: u8,
    pub _reserved: [u8; 2],
    /// Kernel line sequence number of the edge.
    pub line_seqno: u32,
    /// Distance rolled since start (m) = edges_total × metres_per_edge.
    pub distance_m: f64,
    /// Speed over the last edge interval (m/s); on a heartbeat, an upper bound
    /// metres_per_edge / time since the last edge.
    pub speed_mps: f64,
    pub metres_per_edge: f64,
}
message!(WheelOdom, "agriloc::WheelOdom/v1", Source::Odom, size = 88);

impl WheelOdom {
    pub const EVENT_HEARTBEAT: u8 = 0;
    pub const EVENT_RISING: u8 = 1;
    pub const EVENT_FALLING: u8 = 2;
    /// `speed_mps` is only an upper bound (no edge for a while).
    pub const FLAG_SPEED_UPPER_BOUND: u8 = 1 << 0;
    /// Edges were missed just before this one: the interval spans more than one edge.
    pub const FLAG_AFTER_GAP: u8 = 1 << 1;
}

// ---------------------------------------------------------------------------------------------
// Fused pose
// ---------------------------------------------------------------------------------------------

/// Filter status carried on every pose (after PX4 EKF2's control / fault / innovation status).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
pub struct FusionStatus {
    /// Sources that contributed within their timeout, and modes: `CONTRIB_*`, `MODE_*`.
    pub flags: u32,
    /// Resets of the covariance after a numerical fault.
    pub cov_resets: u32,
    /// Per sensor (gnss, flow, mag, odom): `SOURCE_*` state.
    pub source_state: [u8; 4],
    /// The receiver's carrier solution (0 none, 1 float, 2 fixed) in the newest GNSS epoch the
    /// filter processed (on its delayed horizon, ~0.2 s behind the pose); 0 when GNSS is absent
    /// or lost. A fix is not necessarily fused as it claims: float and plain fixes (and RTK
    /// fixed until it is trusted, `INTEGRITY_RTK_TRUSTED`) are fused with bias-inflated noise.
    pub rtk_state: u8,
    pub _reserved: [u8; 3],
    /// Position resets to GNSS (after a long rejection).
    pub pos_resets: u32,
    /// Steps whose time fusion held to `max_future_ms` beyond the newest step and input (a
    /// clock fault or a bogus trigger time; 0 in a healthy run).
    pub steps_clamped: u32,
    /// Innovation-gate rejections per sensor.
    pub rejected: [u32; 4],
    /// Inputs refused before fusion per sensor: NaN/inf, out of range, time going backwards,
    /// duplicate sequence numbers.
    pub invalid: [u32; 4],
    /// Inputs that arrived after the delayed horizon had passed their measurement time.
    pub late: [u32; 4],
    /// Samples fused per sensor.
    pub fused: [u32; 4],
    /// Last position reset: Δx, Δy (m), Δψ (rad), so that a controller can compensate.
    pub last_reset_delta: [f64; 3],
}

/// The status bits and source states are defined once, in [`agriloc_defs::status`] (the
/// fusion core's `flags` are the same constants); see there for what each means.
impl FusionStatus {
    pub const CONTRIB_GNSS_POS: u32 = status::CONTRIB_GNSS_POS;
    pub const CONTRIB_GNSS_VEL: u32 = status::CONTRIB_GNSS_VEL;
    pub const CONTRIB_FLOW: u32 = status::CONTRIB_FLOW;
    pub const CONTRIB_GYRO: u32 = status::CONTRIB_GYRO;
    pub const CONTRIB_MAG: u32 = status::CONTRIB_MAG;
    pub const CONTRIB_WHEEL: u32 = status::CONTRIB_WHEEL;
    pub const MODE_DEAD_RECKONING: u32 = status::MODE_DEAD_RECKONING;
    pub const MODE_YAW_ALIGNED: u32 = status::MODE_YAW_ALIGNED;
    pub const MODE_OUTPUT_VALID: u32 = status::MODE_OUTPUT_VALID;
    pub const MODE_TIMER_TICK: u32 = status::MODE_TIMER_TICK;
    pub const MODE_AT_REST: u32 = status::MODE_AT_REST;
    pub const MODE_WARM_START: u32 = status::MODE_WARM_START;
    pub const INTEGRITY_OK: u32 = status::INTEGRITY_OK;
    pub const INTEGRITY_RTK_TRUSTED: u32 = status::INTEGRITY_RTK_TRUSTED;
    pub const INTEGRITY_GNSS_DEGRADED: u32 = status::INTEGRITY_GNSS_DEGRADED;
    pub const INTEGRITY_GNSS_DISAGREES: u32 = status::INTEGRITY_GNSS_DISAGREES;
    pub const INTEGRITY_CONFLICT: u32 = status::INTEGRITY_CONFLICT;
    pub const SOURCE_ABSENT: u8 = status::SOURCE_ABSENT;
    pub const SOURCE_OK: u8 = status::SOURCE_OK;
    pub const SOURCE_LOST: u8 = status::SOURCE_LOST;
    pub const SOURCE_REJECTING: u8 = status::SOURCE_REJECTING;
    pub const SOURCE_ISOLATED: u8 = status::SOURCE_ISOLATED;
}

/// The fusion filter's delayed-horizon state, published at 20 Hz on `fusion/state` (and kept
/// alive for a restarted fusion on `fusion/state_kept`): what a (re)started fusion resumes from
/// instead of re-initialising (a warm start). 864 bytes.
/// v2: `unresolved_m` and `t_unresolved_ns` appended (an unresolved GNSS disagreement carries
/// over a restart).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::FusionState/v2")]
pub struct FusionState {
    /// `t_meas_ns` = the time the state is valid at (the delayed horizon); `producer_pid` = the
    /// fusion process that published it.
    pub header: SampleHeader,
    /// `[x, y, ψ, v, ω, b_g, k_f, k_w, b_ψ]` (m, m, rad, m/s, rad/s, rad/s, –, –, rad).
    pub x: [f64; 9],
    /// Row-major 9×9 covariance of `x`.
    pub p: [f64; 81],
    /// Time up to which inputs were consumed (≥ the state time).
    pub t_consumed_ns: u64,
    /// Time of the last fused absolute (GNSS) position, 0 if none.
    pub t_last_abs_fix_ns: u64,
    /// Per sensor (gnss, flow, mag, odom): measurement time of the first sample this fusion
    /// process received (0 until one arrived) — where its replay starts each stream.
    pub first_input_ns: [u64; 4],
    /// FNV-1a hash of the effective fusion configuration: a state from another configuration
    /// is refused.
    pub config_hash: u64,
    /// Fusion generation: 0 for a cold start, the predecessor's + 1 for a warm start.
    pub generation: u32,
    /// `STATE_*` bits.
    pub flags: u32,
    /// For a warm-started process: pid and seq of the state it started from (0 otherwise).
    pub origin_pid: u32,
    /// [`FusionState::LAYOUT_VERSION`] of the publisher: the meaning of `x` and `p` (state
    /// order and units). A state of another version is refused.
    pub layout_version: u32,
    pub origin_seq: u64,
    /// Distance travelled (m) since the last trusted RTK fix, counted up to `t_dr_ns` (the
    /// protection level's dead-reckoning allowance carries over a restart).
    pub dr_dist_m: f64,
    pub t_dr_ns: u64,
    /// An unresolved disagreement between the filter and a GNSS fix (m, 0 if none) and the
    /// output time it was last seen at (0 if none): a restarted fusion keeps withholding
    /// `INTEGRITY_OK` and bounding its protection level by it until it is resolved.
    pub unresolved_m: f64,
    pub t_unresolved_ns: u64,
}
message!(
    FusionState,
    "agriloc::FusionState/v2",
    Source::Pose,
    size = 864
);

impl FusionState {
    /// The filter is initialised: `x`/`p` hold a state (else only the generation bookkeeping).
    pub const STATE_INITIALISED: u32 = 1 << 0;
    /// The heading has been observed since initialisation (see `MODE_YAW_ALIGNED`).
    pub const STATE_YAW_OBSERVED: u32 = 1 << 1;
    /// This process was warm-started (from `origin_pid`/`origin_seq`).
    pub const STATE_WARM_STARTED: u32 = 1 << 2;
    /// The process's start record: the state exactly as it resumed from it, published once
    /// before its first step (what `agriloc replay` restarts the generation from).
    pub const STATE_START_RECORD: u32 = 1 << 3;
    /// Initialised from GNSS alone, heading not known yet.
    pub const STATE_HEADING_UNKNOWN: u32 = 1 << 4;
    /// Version of the state vector's layout (`x`, `p`); bump it when the filter's state changes.
    pub const LAYOUT_VERSION: u32 = 1;
}

/// The fused pose, 480 bytes. Guidance reads it in place in shared memory.
/// v2: `hpl_m` and `integrity_risk` appended (the `INTEGRITY_*` flags are in `status.flags`).
/// v3: `inputs_received` appended (what the step had, by count: the replay's schedule).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::FusedPose/v3")]
pub struct FusedPose {
    /// `t_meas_ns` = the time the pose refers to (t_k, the trigger time).
    pub header: SampleHeader,
    /// Reference point (rear axle / rotation centre) in the local ENU frame (m).
    pub x_m: f64,
    pub y_m: f64,
    /// Heading counter-clockwise from east (rad), wrapped to (−π, π].
    pub heading_rad: f64,
    pub speed_mps: f64,
    pub yaw_rate_rps: f64,
    /// Row-major 5×5 covariance over [x, y, heading, speed, yaw rate].
    pub cov: [f64; 25],
    /// Time of the delayed filter state the output was predicted from.
    pub t_horizon_ns: u64,
    /// `t_meas_ns` of the flow sample that triggered this step (0 on a timer tick).
    pub t_trigger_meas_ns: u64,
    /// When fusion received that trigger sample.
    pub t_trigger_recv_ns: u64,
    /// Input watermark: newest measurement time *received* per sensor (gnss, flow, mag, odom)
    /// when this step ran. Everything at or before `t_horizon_ns` was fused; the watermark
    /// says how fresh the inputs were (`inputs_received` says which they were).
    pub watermark_ns: [u64; 4],
    /// Time of the last fused absolute (GNSS) position, 0 if none yet.
    pub t_last_abs_fix_ns: u64,
    pub status: FusionStatus,
    /// Horizontal protection level (m): the radius the position error stays inside except
    /// with probability `integrity_risk`; meaningful only with `FusionStatus::INTEGRITY_OK`
    /// (README "Integrity"). Infinite before initialisation.
    pub hpl_m: f64,
    /// The per-pose probability `hpl_m` is stated for (e.g. 1e-4).
    pub integrity_risk: f64,
    /// Per sensor (gnss, flow, mag, odom): samples this fusion process had taken from the
    /// stream when the step ran, refused ones included (a warm start's already-consumed
    /// history excluded). Exact where the watermark cannot be: a sample stamped out of order
    /// (1e18 ns ahead, 10 s back) moves a time watermark but not the count, so a replay pushes
    /// exactly these samples, in log order, before the step.
    pub inputs_received: [u32; 4],
}
message!(FusedPose, "agriloc::FusedPose/v3", Source::Pose, size = 480);

impl FusedPose {
    /// `MODE_OUTPUT_VALID` and `INTEGRITY_OK` are set: the pose may be steered on.
    pub fn integrity_ok(&self) -> bool {
        let need = FusionStatus::MODE_OUTPUT_VALID | FusionStatus::INTEGRITY_OK;
        self.status.flags & need == need
    }

    /// 1-σ horizontal position uncertainty (m): sqrt of the larger eigenvalue of the xy block.
    pub fn sigma_xy_m(&self) -> f64 {
        let (a, b, d) = (self.cov[0], self.cov[1], self.cov[6]);
        let tr = 0.5 * (a + d);
        let det = a * d - b * b;
        (tr + (tr * tr - det).max(0.0).sqrt()).max(0.0).sqrt()
    }
}

// ---------------------------------------------------------------------------------------------
// Ground truth (simulation only)
// ---------------------------------------------------------------------------------------------

/// The simulated robot's true state, 88 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::GroundTruth/v1")]
pub struct GroundTruth {
    pub header: SampleHeader,
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
    pub speed_mps: f64,
    pub yaw_rate_rps: f64,
    /// Path length travelled since the start (m).
    pub distance_m: f64,
    /// Crop row being driven (−1 on a headland turn).
    pub row_index: i32,
    /// 0 row, 1 headland turn, 2 stopped (before start / after the end).
    pub segment: u32,
}
message!(
    GroundTruth,
    "agriloc::GroundTruth/v1",
    Source::Truth,
    size = 88
);

// ---------------------------------------------------------------------------------------------
// Health
// ---------------------------------------------------------------------------------------------

/// A fixed-size, NUL-padded UTF-8 name.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Eq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
pub struct Name24 {
    pub bytes: [u8; 24],
}

impl Name24 {
    /// Truncates at 24 bytes (on a char boundary).
    pub fn new(s: &str) -> Self {
        let mut bytes = [0u8; 24];
        copy_str(&mut bytes, s);
        Self { bytes }
    }
    pub fn as_str(&self) -> &str {
        str_of(&self.bytes)
    }
}

impl Debug for Name24 {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        Debug::fmt(self.as_str(), f)
    }
}

/// Copies `s` into `dst`, truncated on a char boundary, NUL-padded.
pub fn copy_str(dst: &mut [u8], s: &str) {
    let mut n = s.len().min(dst.len());
    while !s.is_char_boundary(n) {
        n -= 1;
    }
    dst[..n].copy_from_slice(&s.as_bytes()[..n]);
    dst[n..].fill(0);
}

/// The string stored by [`copy_str`] (up to the first NUL; invalid UTF-8 ends the string).
pub fn str_of(bytes: &[u8]) -> &str {
    let n = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    match core::str::from_utf8(&bytes[..n]) {
        Ok(s) => s,
        Err(e) => core::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or(""),
    }
}

/// A named counter or gauge (units in the name, e.g. `svin_mean_acc_mm`).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
pub struct Counter {
    pub name: Name24,
    pub value: i64,
}

/// Percentiles of one latency hop (ns), from an hdrhistogram.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
pub struct LatencyStats {
    pub name: Name24,
    pub count: u64,
    pub min_ns: u64,
    pub p50_ns: u64,
    pub p90_ns: u64,
    pub p99_ns: u64,
    pub p999_ns: u64,
    pub max_ns: u64,
}

/// What one process sees of one service.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
pub struct ServiceStats {
    /// Service path without the namespace, e.g. `sensor/gnss`.
    pub name: Name24,
    pub samples: u64,
    /// Sequence numbers skipped within one publisher's stream.
    pub gaps: u64,
    /// Times a new publisher (new pid or sequence restart) appeared.
    pub publishers_seen: u64,
    /// Age of the newest sample at report time (now − its t_meas), ns; 0 if none.
    pub last_age_ns: u64,
    /// Sample rate over the last report interval (mHz).
    pub rate_mhz: u64,
}

/// A process's periodic health and statistics report (~2 Hz), 4216 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::Health/v2")]
pub struct Health {
    pub header: SampleHeader,
    /// [`crate::Role`] as u8.
    pub role: u8,
    /// `STATE_*`.
    pub state: u8,
    /// [`Backend`] of a producer.
    pub backend: u8,
    pub n_counters: u8,
    pub n_latencies: u8,
    pub n_services: u8,
    pub _reserved: [u8; 2],
    pub pid: u32,
    pub _reserved2: u32,
    pub uptime_ns: u64,
    /// Latest status line or last error, NUL-padded UTF-8.
    pub message: [u8; 128],
    pub counters: [Counter; 64],
    pub latencies: [LatencyStats; 12],
    pub services: [ServiceStats; 16],
}
message!(Health, "agriloc::Health/v2", Source::Health, size = 4216);

impl Health {
    pub const STATE_STARTING: u8 = 0;
    pub const STATE_RUNNING: u8 = 1;
    /// Running, but a source or device is missing or failing.
    pub const STATE_DEGRADED: u8 = 2;
    /// The last report before a clean exit.
    pub const STATE_FINAL: u8 = 3;

    /// The name of a `STATE_*` value, the one every report uses (the run summary's `state`,
    /// the status display): `starting`, `running`, `degraded`, `final`, else `unknown`.
    pub fn state_name(state: u8) -> &'static str {
        match state {
            Self::STATE_STARTING => "starting",
            Self::STATE_RUNNING => "running",
            Self::STATE_DEGRADED => "degraded",
            Self::STATE_FINAL => "final",
            _ => "unknown",
        }
    }

    pub fn message(&self) -> &str {
        str_of(&self.message)
    }
    pub fn set_message(&mut self, s: &str) {
        copy_str(&mut self.message, s);
    }
    pub fn counters(&self) -> &[Counter] {
        &self.counters[..(self.n_counters as usize).min(self.counters.len())]
    }
    pub fn latencies(&self) -> &[LatencyStats] {
        &self.latencies[..(self.n_latencies as usize).min(self.latencies.len())]
    }
    pub fn services(&self) -> &[ServiceStats] {
        &self.services[..(self.n_services as usize).min(self.services.len())]
    }
    pub fn counter(&self, name: &str) -> Option<i64> {
        self.counters()
            .iter()
            .find(|c| c.name.as_str() == name)
            .map(|c| c.value)
    }
    pub fn latency(&self, name: &str) -> Option<&LatencyStats> {
        self.latencies().iter().find(|l| l.name.as_str() == name)
    }

    /// Sets (or adds) a counter; returns false when the report is full.
    pub fn set_counter(&mut self, name: &str, value: i64) -> bool {
        let n = self.n_counters as usize;
        if let Some(c) = self.counters[..n]
            .iter_mut()
            .find(|c| c.name.as_str() == name)
        {
            c.value = value;
            return true;
        }
        if n + 1 >= self.counters.len() {
            // Full: the last slot counts the names that did not fit, so a short report is
            // visible rather than silent.
            const DROPPED: &str = "counters_dropped";
            if n + 1 == self.counters.len() {
                self.counters[n] = Counter {
                    name: Name24::new(DROPPED),
                    value: 0,
                };
                self.n_counters += 1;
            }
            if let Some(c) = self
                .counters
                .iter_mut()
                .rev()
                .find(|c| c.name.as_str() == DROPPED)
            {
                c.value += 1;
            }
            return false;
        }
        self.counters[n] = Counter {
            name: Name24::new(name),
            value,
        };
        self.n_counters += 1;
        true
    }

    /// Sets (or adds) latency statistics; returns false when all slots are used.
    pub fn set_latency(&mut self, stats: LatencyStats) -> bool {
        let n = self.n_latencies as usize;
        if let Some(l) = self.latencies[..n]
            .iter_mut()
            .find(|l| l.name == stats.name)
        {
            *l = stats;
            return true;
        }
        if n == self.latencies.len() {
            return false;
        }
        self.latencies[n] = stats;
        self.n_latencies += 1;
        true
    }

    /// Sets (or adds) service statistics; returns false when all slots are used.
    pub fn set_service(&mut self, stats: ServiceStats) -> bool {
        let n = self.n_services as usize;
        if let Some(s) = self.services[..n].iter_mut().find(|s| s.name == stats.name) {
            *s = stats;
            return true;
        }
        if n == self.services.len() {
            return false;
        }
        self.services[n] = stats;
        self.n_services += 1;
        true
    }
}

// ---------------------------------------------------------------------------------------------
// Supervisor control (request-response)
// ---------------------------------------------------------------------------------------------

/// A request to the running supervisor (`agriloc swap`), 1032 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::ControlRequest/v1")]
pub struct ControlRequest {
    /// `OP_*`.
    pub op: u32,
    /// [`Source`] of the sensor concerned.
    pub sensor: u32,
    /// NUL-padded UTF-8: backend and `key=value` settings separated by '\n'.
    pub args: [u8; 1024],
}

impl ControlRequest {
    /// Replace one producer with another backend while the rest keeps running.
    pub const OP_SWAP: u32 = 1;
    /// Ask for a one-line status.
    pub const OP_PING: u32 = 2;
}

/// The supervisor's answer, 264 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, ZeroCopySend, Zeroable, PlainOldDataWithoutPadding)]
#[type_name("agriloc::ControlResponse/v1")]
pub struct ControlResponse {
    /// 1 on success.
    pub ok: u32,
    /// pid of the new producer after a swap.
    pub pid: u32,
    pub message: [u8; 256],
}

// The control types cross shared memory too: a layout change must bump their /vN type name.
const _: () = assert!(
    size_of::<ControlRequest>() == 1032,
    "layout of ControlRequest changed: bump its /vN type name"
);
const _: () = assert!(align_of::<ControlRequest>() == 4);
const _: () = assert!(
    size_of::<ControlResponse>() == 264,
    "layout of ControlResponse changed: bump its /vN type name"
);
const _: () = assert!(align_of::<ControlResponse>() == 4);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bytes_round_trip_is_exact() {
        let mut f = GnssFix::zeroed();
        f.header.seq = 7;
        f.lat_deg = 48.123_456_789_1;
        f.enu_m = [1.0, -2.5, f64::MIN_POSITIVE];
        f.flags = GnssFix::FLAG_GNSS_FIX_OK | GnssFix::FLAG_ENU_VALID;
        let b = f.as_bytes();
        assert_eq!(b.len(), 208);
        let g = GnssFix::from_bytes(b).unwrap();
        assert_eq!(f, g);
        assert_eq!(g.header.source(), Some(Source::Gnss));
        assert!(GnssFix::from_bytes(&b[1..]).is_none());
    }

    #[test]
    fn health_slots_update_in_place_and_fill_up() {
        let mut h = Health::zeroed();
        assert!(h.set_counter("decode_errors", 1));
        assert!(h.set_counter("decode_errors", 5));
        assert_eq!(h.n_counters, 1);
        assert_eq!(h.counter("decode_errors"), Some(5));
        // 64 slots: the last is kept for `counters_dropped` once the report is full.
        for i in 0..62 {
            assert!(h.set_counter(&format!("c{i}"), i));
        }
        assert!(!h.set_counter("one_too_many", 0));
        assert!(!h.set_counter("two_too_many", 0));
        assert_eq!(
            h.counter("counters_dropped"),
            Some(2),
            "a full report says so"
        );
        assert!(h.set_counter("c3", 33), "existing counters still update");
        h.set_message("survey-in 42 s, 1.3 m");
        assert_eq!(h.message(), "survey-in 42 s, 1.3 m");
    }

    #[test]
    fn names_truncate_on_char_boundaries() {
        let n = Name24::new("ééééééééééééé"); // 26 bytes
        assert_eq!(n.as_str().len(), 24);
        assert_eq!(str_of(&[b'a', 0xff, b'b']), "a");
    }

    #[test]
    fn sigma_xy_is_the_larger_axis() {
        let mut p = FusedPose::zeroed();
        p.cov[0] = 4e-4; // σx = 2 cm
        p.cov[6] = 1e-4; // σy = 1 cm
        assert!((p.sigma_xy_m() - 0.02).abs() < 1e-12);
    }

    #[test]
    fn type_names_are_pinned_and_versioned() {
        // SAFETY: type_name is only unsafe to implement, not to call.
        let n = unsafe { <GnssFix as ZeroCopySend>::type_name() };
        assert_eq!(n, "agriloc::GnssFix/v1");
        assert_eq!(n, GnssFix::TYPE_NAME);
        assert_eq!(
            unsafe { <FusedPose as ZeroCopySend>::type_name() },
            FusedPose::TYPE_NAME
        );
        assert_eq!(
            unsafe { <Health as ZeroCopySend>::type_name() },
            Health::TYPE_NAME
        );
    }
}
