//! Shared-memory samples → fusion-core measurements.
//!
//! The one conversion used by the fusion process, the accuracy benchmark and log replay, so every
//! path feeds the core identically. It maps fields only; validation (NaN, ranges, order,
//! duplicates) is the core's job, in one place.

use agriloc_fusion::{FlowMeas, GnssMeas, MagMeas, Measurement, MeasurementKind, WheelMeas};
use shm_types::{FlowSample, GnssFix, MagSample, SampleHeader, WheelOdom};

/// Tracks publisher runs of one stream: the generation increments whenever the producer changes
/// (a new pid, or a sequence number going back), so a restarted producer's seq 0 is new input,
/// not a duplicate.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GenerationTracker {
    generation: u32,
    last: Option<(u32, u64)>,
}

impl GenerationTracker {
    pub fn generation_of(&mut self, h: &SampleHeader) -> u32 {
        match self.last {
            Some((pid, seq)) if pid == h.producer_pid && h.seq >= seq => {}
            None => {}
            Some(_) => self.generation = self.generation.wrapping_add(1),
        }
        self.last = Some((h.producer_pid, h.seq));
        self.generation
    }

    /// The generation of the newest sample (0 before any): how many times the producer changed.
    pub fn current(&self) -> u32 {
        self.generation
    }
}

fn ns(t: u64) -> i64 {
    i64::try_from(t).unwrap_or(i64::MAX)
}

/// `None` when the fix carries no local-frame position (nothing to fuse).
pub fn gnss(f: &GnssFix, generation: u32) -> Option<Measurement> {
    if !f.has(GnssFix::FLAG_ENU_VALID) {
        return None;
    }
    let vel_en_mps = f
        .has(GnssFix::FLAG_HAS_VELOCITY)
        .then(|| [f.vel_ned_mps[1], f.vel_ned_mps[0]]);
    Some(Measurement {
        t_meas_ns: ns(f.header.t_meas_ns),
        generation,
        seq: f.header.seq,
        kind: MeasurementKind::Gnss(GnssMeas {
            enu_m: f.enu_m,
            h_acc_m: f.h_acc_m,
            v_acc_m: f.v_acc_m,
            fix_type: f.fix_type,
            carr_soln: f.carr_soln,
            gnss_fix_ok: f.has(GnssFix::FLAG_GNSS_FIX_OK),
            num_sv: f.num_sv,
            p_dop: f.p_dop,
            vel_en_mps,
            s_acc_mps: f.s_acc_mps,
        }),
    })
}

pub fn flow(s: &FlowSample, generation: u32) -> Measurement {
    Measurement {
        t_meas_ns: ns(s.header.t_meas_ns),
        generation,
        seq: s.header.seq,
        kind: MeasurementKind::Flow(FlowMeas {
            velocity_body_mps: s.velocity_body_mps,
            yaw_rate_rps: s.yaw_rate_rps,
            quality: s.quality,
            ground_distance_m: s.ground_distance_m,
            integration_s: s.integration_us as f64 * 1e-6,
            stale: s.has(FlowSample::FLAG_STALE),
            sonar_invalid: s.has(FlowSample::FLAG_SONAR_INVALID),
            bad_interval: s.has(FlowSample::FLAG_BAD_INTERVAL),
        }),
    }
}

pub fn mag(s: &MagSample, generation: u32) -> Measurement {
    Measurement {
        t_meas_ns: ns(s.header.t_meas_ns),
        generation,
        seq: s.header.seq,
        kind: MeasurementKind::Mag(MagMeas {
            field_body: s.field_calibrated,
            overflow: s.has(MagSample::FLAG_OVERFLOW),
            calibrated: s.has(MagSample::FLAG_CALIBRATED),
        }),
    }
}

pub fn wheel(s: &WheelOdom, generation: u32) -> Measurement {
    Measurement {
        t_meas_ns: ns(s.header.t_meas_ns),
        generation,
        seq: s.header.seq,
        kind: MeasurementKind::Wheel(WheelMeas {
            speed_mps: s.speed_mps,
            interval_s: s.interval_ns as f64 * 1e-9,
            upper_bound: s.flags & WheelOdom::FLAG_SPEED_UPPER_BOUND != 0,
            metres_per_edge: s.metres_per_edge,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::Message;

    #[test]
    fn generations_change_with_the_publisher() {
        let mut g = GenerationTracker::default();
        let h = |pid, seq| SampleHeader {
            producer_pid: pid,
            seq,
            ..Default::default()
        };
        assert_eq!(g.generation_of(&h(5, 0)), 0);
        assert_eq!(g.generation_of(&h(5, 1)), 0);
        assert_eq!(
            g.generation_of(&h(5, 1)),
            0,
            "a duplicate keeps its generation"
        );
        assert_eq!(g.generation_of(&h(6, 0)), 1, "swapped producer");
        assert_eq!(g.generation_of(&h(6, 7)), 1);
        assert_eq!(g.generation_of(&h(6, 0)), 2, "restart under the same pid");
    }

    #[test]
    fn gnss_without_local_position_is_not_a_measurement() {
        let mut f = GnssFix::zeroed();
        assert!(gnss(&f, 0).is_none());
        f.flags = GnssFix::FLAG_ENU_VALID | GnssFix::FLAG_HAS_VELOCITY | GnssFix::FLAG_GNSS_FIX_OK;
        f.vel_ned_mps = [1.0, 2.0, 3.0];
        f.header.t_meas_ns = 42;
        let m = gnss(&f, 3).unwrap();
        assert_eq!((m.t_meas_ns, m.generation), (42, 3));
        match m.kind {
            MeasurementKind::Gnss(g) => {
                assert_eq!(g.vel_en_mps, Some([2.0, 1.0]), "NED → EN");
                assert!(g.gnss_fix_ok);
            }
            _ => panic!("not gnss"),
        }
    }
}
