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

/// A named constant: the status bit or source state, its constant's name (what the generated
/// Python and C carry), and the short label `agriloc status` shows (in capitals: a condition to
/// look at).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Named<T: 'static> {
    pub value: T,
    pub name: &'static str,
    pub label: &'static str,
}

/// Defines each constant and, from the same lines, the table that names them all: a constant
/// cannot be added without its name.
macro_rules! named {
    ($ty:ty, $(#[$tm:meta])* $table:ident; $($(#[$m:meta])* $name:ident = $v:expr, $label:literal;)*) => {
        $($(#[$m])* pub const $name: $ty = $v;)*
        $(#[$tm])*
        pub const $table: &[Named<$ty>] = &[$(Named {
            value: $name,
            name: stringify!($name),
            label: $label,
        }),*];
    };
}

/// The bits of the pose status word (`Status::flags` in the fusion core,
/// `FusionStatus::flags` on the wire), and the per-source states (`source_state`), each with
/// its names ([`FLAGS`], [`SOURCE_STATES`]). Define a new one inside its `named!` list, never
/// as a bare `const`: only there does it get a name.
pub mod status {
    use super::Named;

    named! { u32,
        /// Every status bit, lowest first, with its names.
        FLAGS;

        // `CONTRIB_*`: the source contributed (was fused) within its timeout.
        CONTRIB_GNSS_POS = 1 << 0, "gnss-pos";
        CONTRIB_GNSS_VEL = 1 << 1, "gnss-vel";
        CONTRIB_FLOW = 1 << 2, "flow";
        CONTRIB_GYRO = 1 << 3, "gyro";
        CONTRIB_MAG = 1 << 4, "mag";
        CONTRIB_WHEEL = 1 << 5, "wheel";
        /// No absolute position fused within its timeout: the pose is dead-reckoned.
        MODE_DEAD_RECKONING = 1 << 8, "DEAD-RECKONING";
        /// The heading has been observed since initialisation (a magnetometer heading fused, or
        /// a GNSS velocity at speed), not merely guessed from the initial sample.
        MODE_YAW_ALIGNED = 1 << 9, "yaw-aligned";
        /// The pose is usable for guidance (initialised, covariance healthy, aiding within
        /// timeout).
        MODE_OUTPUT_VALID = 1 << 10, "valid";
        /// This step was triggered by the 4 ms fallback timer (no flow sample).
        MODE_TIMER_TICK = 1 << 11, "timer-tick";
        /// The output's speed and yaw rate are below the `status.at_rest_*` thresholds.
        MODE_AT_REST = 1 << 12, "at-rest";
        /// Resumed from a predecessor's state (a warm start: `Fusion::warm_start` from the
        /// published `FusionState`): set for the first horizon + 0.5 s of steps and until an
        /// absolute (GNSS) position of its own has been fused.
        MODE_WARM_START = 1 << 13, "warm-start";

        /// The filter vouches for this pose: the horizontal error is within `hpl_m` except with
        /// probability `integrity_risk`. Set only when the output is valid and no conflict is
        /// flagged (`INTEGRITY_CONFLICT`); a pose without it must not be steered on.
        INTEGRITY_OK = 1 << 16, "INTEGRITY-OK";
        /// The position rests on a trusted RTK fixed run (held, consistent over its window).
        INTEGRITY_RTK_TRUSTED = 1 << 17, "rtk-trusted";
        /// The position rests on degraded GNSS (float, 3-D, or RTK fixed not yet trusted), fused
        /// with bias-inflated noise.
        INTEGRITY_GNSS_DEGRADED = 1 << 18, "gnss-degraded";
        /// The newest usable GNSS fix disagrees with the filter beyond its own accuracy: one of
        /// them is wrong, and the protection level covers their separation.
        INTEGRITY_GNSS_DISAGREES = 1 << 19, "GNSS-DISAGREES";
        /// Speed sources disagree and none could be isolated (set by the cross-source checks):
        /// the speed covariance is inflated to cover the disagreement, the filter cannot vouch
        /// for the pose, and `INTEGRITY_OK` is never set with it.
        INTEGRITY_CONFLICT = 1 << 20, "CONFLICT";
    }

    named! { u8,
        /// Every source state, in value order, with its names.
        SOURCE_STATES;
        /// Never seen.
        SOURCE_ABSENT = 0, "absent";
        /// Fusing normally.
        SOURCE_OK = 1, "ok";
        /// Was seen, but nothing arrived within the timeout (producer gone or silent).
        SOURCE_LOST = 2, "LOST";
        /// Arriving but rejected (gate, quality).
        SOURCE_REJECTING = 3, "REJECTING";
        /// Arriving, but disagreeing with the other sources: isolated, not fused.
        SOURCE_ISOLATED = 4, "ISOLATED";
    }

    /// The names of the status bit `bit` (one bit); `None` for a bit no constant defines.
    pub fn flag(bit: u32) -> Option<&'static Named<u32>> {
        FLAGS.iter().find(|n| n.value == bit)
    }

    /// The names of the source state `s`; `None` for a value no constant defines.
    pub fn source_state(s: u8) -> Option<&'static Named<u8>> {
        SOURCE_STATES.iter().find(|n| n.value == s)
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn every_bit_is_one_distinct_bit_with_its_own_names() {
            let mut seen = 0u32;
            for n in FLAGS {
                assert_eq!(n.value.count_ones(), 1, "{}", n.name);
                assert_eq!(seen & n.value, 0, "{} reuses a bit", n.name);
                seen |= n.value;
                assert!(
                    ["CONTRIB_", "MODE_", "INTEGRITY_"]
                        .iter()
                        .any(|p| n.name.starts_with(p)),
                    "{}",
                    n.name
                );
                assert!(!n.label.is_empty(), "{}", n.name);
                assert_eq!(flag(n.value), Some(n));
            }
            // Every defined bit has a name, and no other bit does.
            for b in 0..32 {
                assert_eq!(flag(1 << b).is_some(), seen & (1 << b) != 0, "bit {b}");
            }
            // The ones added last are there (the lists this replaced had lost them).
            assert_eq!(flag(MODE_WARM_START).unwrap().name, "MODE_WARM_START");
            for (i, a) in FLAGS.iter().enumerate() {
                for b in &FLAGS[i + 1..] {
                    assert!(
                        a.name != b.name && a.label != b.label,
                        "{} {}",
                        a.name,
                        b.name
                    );
                }
            }
        }

        #[test]
        fn every_source_state_has_its_names_in_value_order() {
            for (i, n) in SOURCE_STATES.iter().enumerate() {
                assert_eq!(usize::from(n.value), i, "{}", n.name);
                assert!(n.name.starts_with("SOURCE_") && !n.label.is_empty());
                assert_eq!(source_state(n.value), Some(n));
            }
            assert_eq!(source_state(SOURCE_ISOLATED).unwrap().label, "ISOLATED");
            assert_eq!(source_state(SOURCE_STATES.len() as u8), None);
        }
    }
}

pub mod civil;
