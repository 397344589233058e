//! What the core produces at each step.

/// Status bit constants. Identical in value to `shm_types::FusionStatus`'s (the process loop
/// copies the bits through, and a test there checks that they agree).
pub mod flags {
    pub const CONTRIB_GNSS_POS: u32 = 1 << 0;
    pub const CONTRIB_GNSS_VEL: u32 = 1 << 1;
    pub const CONTRIB_FLOW: u32 = 1 << 2;
    pub const CONTRIB_GYRO: u32 = 1 << 3;
    pub const CONTRIB_MAG: u32 = 1 << 4;
    pub const CONTRIB_WHEEL: u32 = 1 << 5;
    pub const MODE_DEAD_RECKONING: u32 = 1 << 8;
    pub const MODE_YAW_ALIGNED: u32 = 1 << 9;
    pub const MODE_OUTPUT_VALID: u32 = 1 << 10;
    pub const MODE_TIMER_TICK: u32 = 1 << 11;
    pub const MODE_AT_REST: u32 = 1 << 12;

    pub const SOURCE_ABSENT: u8 = 0;
    pub const SOURCE_OK: u8 = 1;
    pub const SOURCE_LOST: u8 = 2;
    pub const SOURCE_REJECTING: u8 = 3;
}

/// Per-source and whole-filter status (after PX4 EKF2's control / fault / innovation status).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Status {
    /// `flags::CONTRIB_*` | `flags::MODE_*`.
    pub flags: u32,
    /// `flags::SOURCE_*`, indexed by `Sensor::index()`.
    pub source_state: [u8; 4],
    /// Carrier solution of the last fused GNSS fix.
    pub rtk_state: u8,
    pub rejected: [u32; 4],
    pub invalid: [u32; 4],
    pub late: [u32; 4],
    pub fused: [u32; 4],
    pub cov_resets: u32,
    pub pos_resets: u32,
    /// Δx, Δy (m), Δψ (rad) of the last reset.
    pub last_reset_delta: [f64; 3],
    /// Time of the last fused absolute position (`i64::MIN` if none yet).
    pub t_last_abs_fix_ns: i64,
    /// Newest measurement time consumed per sensor (`i64::MIN` if none).
    pub watermark_ns: [i64; 4],
}

/// The pose published at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Output {
    /// The time the pose refers to (the step time).
    pub t_ns: i64,
    /// Time of the delayed filter state it was predicted from.
    pub t_horizon_ns: i64,
    /// Reference point in the local ENU frame (m).
    pub x_m: f64,
    pub y_m: f64,
    /// Counter-clockwise from east (rad), wrapped to (−π, π].
    pub heading_rad: f64,
    pub speed_mps: f64,
    pub yaw_rate_rps: f64,
    /// Row-major 5×5 covariance over [x, y, ψ, v, ω].
    pub cov: [f64; 25],
    pub status: Status,
}
