//! What the core produces at each step.

/// The status bits (`CONTRIB_*`, `MODE_*`, `INTEGRITY_*`) and per-source states (`SOURCE_*`):
/// defined once, in `agriloc-defs`, which the wire type `shm_types::FusionStatus` names too, so
/// the node copies the bits through unchanged.
pub use agriloc_defs::status as flags;

/// Per-source and whole-filter status (after PX4 EKF2's control / fault / innovation status).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Status {
    /// `flags::CONTRIB_*` | `flags::MODE_*`.
    pub flags: u32,
    /// `flags::SOURCE_*`, indexed by `Sensor::index()`.
    pub source_state: [u8; 4],
    /// The receiver's carrier solution in the newest GNSS epoch the delayed filter has
    /// processed (so ~`horizon_ms` behind the pose), fused or not: 0 no fix (or GNSS absent /
    /// lost), 1 float, 2 fixed. It reports the receiver, not what was fused: a fixed run is
    /// trusted only after `gnss.fixed_hold_s` and its consistency check
    /// (`INTEGRITY_RTK_TRUSTED`); `CONTRIB_GNSS_POS` says whether GNSS position is being fused.
    pub rtk_state: u8,
    /// Innovation-gate, plausibility and slip rejections per sensor (samples).
    pub rejected: [u32; 4],
    /// Inputs refused by `Fusion::push` as invalid: NaN/inf, out of range, time going
    /// backwards, duplicate sequence numbers, older generation, from the future.
    pub invalid: [u32; 4],
    /// Inputs that arrived after the delayed horizon had passed their time (never fused).
    pub late: [u32; 4],
    /// Samples fused per sensor (flow: samples, fused 5 at a time; gnss: epochs).
    pub fused: [u32; 4],
    /// Valid inputs not fused because of their quality (no fix, bad light, stale, sonar,
    /// disturbed field, …) or because the filter was not yet initialised.
    pub unusable: [u32; 4],
    /// Inputs refused because the buffer was full.
    pub overflow: [u32; 4],
    pub cov_resets: u32,
    pub pos_resets: u32,
    /// Steps whose time was held to `max_future_ms` beyond everything seen (a clock fault or
    /// a bogus trigger time).
    pub steps_clamped: u32,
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
    /// Horizontal protection level (m): the radius the position error stays inside except
    /// with probability `integrity_risk` (README "Integrity"); only meaningful with
    /// `flags::INTEGRITY_OK`.
    pub hpl_m: f64,
    /// The per-pose probability `hpl_m` is stated for (`integrity.risk_per_pose`).
    pub integrity_risk: f64,
    pub status: Status,
}

impl Output {
    /// The output before the filter has a position and heading: zero pose, huge covariance,
    /// not valid.
    pub fn uninitialised(t_ns: i64, t_horizon_ns: i64) -> Self {
        let mut cov = [0.0; 25];
        for (k, v) in [1e6, 1e6, 10.0, 100.0, 100.0].into_iter().enumerate() {
            cov[k * 5 + k] = v;
        }
        Self {
            t_ns,
            t_horizon_ns,
            x_m: 0.0,
            y_m: 0.0,
            heading_rad: 0.0,
            speed_mps: 0.0,
            yaw_rate_rps: 0.0,
            cov,
            hpl_m: f64::INFINITY,
            integrity_risk: 0.0,
            status: Status::default(),
        }
    }

    /// `MODE_OUTPUT_VALID` is set.
    pub fn is_valid(&self) -> bool {
        self.status.flags & flags::MODE_OUTPUT_VALID != 0
    }

    /// `INTEGRITY_OK` is set (the filter vouches for `hpl_m`).
    pub fn integrity_ok(&self) -> bool {
        self.status.flags & flags::INTEGRITY_OK != 0
    }

    /// 1-σ horizontal uncertainty (m): sqrt of the larger eigenvalue of the xy block.
    pub fn sigma_xy_m(&self) -> f64 {
        sigma_xy(self.cov[0], self.cov[1], self.cov[6])
    }
}

/// √ of the larger eigenvalue of [[a, b], [b, d]].
pub(crate) fn sigma_xy(a: f64, b: f64, d: f64) -> f64 {
    let tr = 0.5 * (a + d);
    let det = a * d - b * b;
    libm::sqrt((tr + libm::sqrt((tr * tr - det).max(0.0))).max(0.0))
}
