//! # agriloc-defs — what the fusion core and the wire types share
//!
//! `agriloc-fusion` is a pure library (no shared memory) and `shm-types` is what crosses shared
//! memory; neither depends on the other. What both must mean the same by is defined here, once:
//! the fusion core names it `agriloc_fusion::flags`, the wire types
//! `shm_types::FusionStatus::*`, and both are these constants.
//!
//! The values are wire values (they are in every `agriloc::FusedPose/v3` in shared memory and
//! in every log): never renumber one; a new bit takes a free one.
//!
//! Also here, because every crate needs it the same way and it needs nothing: [`civil`] dates.

#![no_std]

/// The bits of the pose status word (`Status::flags` in the fusion core,
/// `FusionStatus::flags` on the wire), and the per-source states (`source_state`).
pub mod status {
    // `CONTRIB_*`: the source contributed (was fused) within its timeout.
    pub const CONTRIB_GNSS_POS: u32 = 1 << 0;
    pub const CONTRIB_GNSS_VEL: u32 = 1 << 1;
    pub const CONTRIB_FLOW: u32 = 1 << 2;
    pub const CONTRIB_GYRO: u32 = 1 << 3;
    pub const CONTRIB_MAG: u32 = 1 << 4;
    pub const CONTRIB_WHEEL: u32 = 1 << 5;
    /// No absolute position fused within its timeout: the pose is dead-reckoned.
    pub const MODE_DEAD_RECKONING: u32 = 1 << 8;
    /// The heading has been observed since initialisation (a magnetometer heading fused, or
    /// a GNSS velocity at speed), not merely guessed from the initial sample.
    pub const MODE_YAW_ALIGNED: u32 = 1 << 9;
    /// The pose is usable for guidance (initialised, covariance healthy, aiding within
    /// timeout).
    pub const MODE_OUTPUT_VALID: u32 = 1 << 10;
    /// This step was triggered by the 4 ms fallback timer (no flow sample).
    pub const MODE_TIMER_TICK: u32 = 1 << 11;
    /// The output's speed and yaw rate are below the `status.at_rest_*` thresholds.
    pub const MODE_AT_REST: u32 = 1 << 12;
    /// Resumed from a predecessor's state (a warm start: `Fusion::warm_start` from the
    /// published `FusionState`): set for the first horizon + 0.5 s of steps and until an
    /// absolute (GNSS) position of its own has been fused.
    pub const MODE_WARM_START: u32 = 1 << 13;

    /// The filter vouches for this pose: the horizontal error is within `hpl_m` except with
    /// probability `integrity_risk`. Set only when the output is valid and no conflict is
    /// flagged (`INTEGRITY_CONFLICT`); a pose without it must not be steered on.
    pub const INTEGRITY_OK: u32 = 1 << 16;
    /// The position rests on a trusted RTK fixed run (held, consistent over its window).
    pub const INTEGRITY_RTK_TRUSTED: u32 = 1 << 17;
    /// The position rests on degraded GNSS (float, 3-D, or RTK fixed not yet trusted), fused
    /// with bias-inflated noise.
    pub const INTEGRITY_GNSS_DEGRADED: u32 = 1 << 18;
    /// The newest usable GNSS fix disagrees with the filter beyond its own accuracy: one of
    /// them is wrong, and the protection level covers their separation.
    pub const INTEGRITY_GNSS_DISAGREES: u32 = 1 << 19;
    /// Speed sources disagree and none could be isolated (set by the cross-source checks):
    /// the speed covariance is inflated to cover the disagreement, the filter cannot vouch
    /// for the pose, and `INTEGRITY_OK` is never set with it.
    pub const INTEGRITY_CONFLICT: u32 = 1 << 20;

    /// Never seen.
    pub const SOURCE_ABSENT: u8 = 0;
    /// Fusing normally.
    pub const SOURCE_OK: u8 = 1;
    /// Was seen, but nothing arrived within the timeout (producer gone or silent).
    pub const SOURCE_LOST: u8 = 2;
    /// Arriving but rejected (gate, quality).
    pub const SOURCE_REJECTING: u8 = 3;
    /// Arriving, but disagreeing with the other sources: isolated, not fused.
    pub const SOURCE_ISOLATED: u8 = 4;
}

pub mod civil;
