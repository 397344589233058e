//! Input validation, in one place: a measurement is refused (and counted) before it can reach
//! the filter when a value is NaN/inf or physically impossible, its timestamp is not a
//! monotonic-clock time or goes backwards within its stream, or its sequence number repeats.

use core::fmt;

use crate::input::{Measurement, MeasurementKind};

/// Why a measurement was refused as invalid.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InvalidReason {
    /// A value is NaN or infinite; names the field.
    NotFinite(&'static str),
    /// A value is outside what the device can report; names the field.
    OutOfRange(&'static str),
    /// `t_meas_ns` ≤ 0: an unset timestamp (CLOCK_MONOTONIC is positive).
    TimeNotPositive,
    /// Not later than the previous measurement of the same stream (sensor, generation).
    TimeBackwards,
    /// A sequence number not above the previous one of the same stream.
    DuplicateSeq,
    /// From a publisher generation older than one already seen.
    StaleGeneration,
    /// Stamped further ahead of the newest step than `max_future_ms` (a clock fault).
    FromTheFuture,
}

/// Why `Fusion::push` refused a measurement. Each is counted in the step's `Status`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// Counted in `Status::invalid`.
    Invalid(InvalidReason),
    /// Older than the horizon already processed: counted in `Status::late`, never fused.
    Late,
    /// The input buffer is full: counted in `Status::overflow`.
    BufferFull,
}

impl fmt::Display for Rejection {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Invalid(InvalidReason::NotFinite(k)) => write!(f, "{k} is not finite"),
            Self::Invalid(InvalidReason::OutOfRange(k)) => write!(f, "{k} is out of range"),
            Self::Invalid(InvalidReason::TimeNotPositive) => f.write_str("timestamp not set"),
            Self::Invalid(InvalidReason::TimeBackwards) => {
                f.write_str("timestamp not after the previous sample of its stream")
            }
            Self::Invalid(InvalidReason::DuplicateSeq) => f.write_str("duplicate sequence number"),
            Self::Invalid(InvalidReason::StaleGeneration) => {
                f.write_str("from an older publisher generation")
            }
            Self::Invalid(InvalidReason::FromTheFuture) => {
                f.write_str("timestamp too far ahead of the newest step")
            }
            Self::Late => f.write_str("arrived after the delayed horizon passed its time"),
            Self::BufferFull => f.write_str("input buffer full"),
        }
    }
}

fn finite(v: f64, field: &'static str) -> Result<f64, InvalidReason> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(InvalidReason::NotFinite(field))
    }
}

fn within(v: f64, lo: f64, hi: f64, field: &'static str) -> Result<(), InvalidReason> {
    let v = finite(v, field)?;
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(InvalidReason::OutOfRange(field))
    }
}

/// Value checks (finite, device range).
pub fn check_values(m: &Measurement) -> Result<(), InvalidReason> {
    if m.t_meas_ns <= 0 {
        return Err(InvalidReason::TimeNotPositive);
    }
    match &m.kind {
        MeasurementKind::Gnss(g) => {
            for v in g.enu_m {
                within(v, -1e5, 1e5, "gnss.enu_m")?;
            }
            within(g.h_acc_m, 0.0, 1e5, "gnss.h_acc_m")?;
            within(g.v_acc_m, 0.0, 1e5, "gnss.v_acc_m")?;
            within(g.p_dop, 0.0, 100.0, "gnss.p_dop")?;
            within(g.s_acc_mps, 0.0, 1e3, "gnss.s_acc_mps")?;
            if g.fix_type > 5 {
                return Err(InvalidReason::OutOfRange("gnss.fix_type"));
            }
            if g.carr_soln > 2 {
                return Err(InvalidReason::OutOfRange("gnss.carr_soln"));
            }
            if let Some(v) = g.vel_en_mps {
                for c in v {
                    within(c, -100.0, 100.0, "gnss.vel_en_mps")?;
                }
            }
        }
        MeasurementKind::Flow(f) => {
            for v in f.velocity_body_mps {
                within(v, -20.0, 20.0, "flow.velocity_body_mps")?;
            }
            within(f.yaw_rate_rps, -40.0, 40.0, "flow.yaw_rate_rps")?;
            within(f.ground_distance_m, 0.0, 100.0, "flow.ground_distance_m")?;
            within(f.integration_s, 0.0, 4300.0, "flow.integration_s")?;
        }
        MeasurementKind::Mag(mg) => {
            for v in mg.field_body {
                within(v, -100.0, 100.0, "mag.field_body")?;
            }
        }
        MeasurementKind::Wheel(w) => {
            within(w.speed_mps, 0.0, 50.0, "wheel.speed_mps")?;
            within(w.interval_s, 0.0, 3600.0, "wheel.interval_s")?;
            within(w.metres_per_edge, 1e-4, 10.0, "wheel.metres_per_edge")?;
        }
    }
    Ok(())
}

/// Order and duplicate checks of one sensor's stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamTracker {
    /// (generation, last seq, last t_meas) of the newest accepted sample.
    last: Option<(u32, u64, i64)>,
}

impl StreamTracker {
    /// Checks `m` against its stream and, if it passes, records it.
    pub fn accept(&mut self, m: &Measurement) -> Result<(), InvalidReason> {
        if let Some((generation, seq, t)) = self.last {
            if m.generation < generation {
                return Err(InvalidReason::StaleGeneration);
            }
            if m.generation == generation {
                if m.seq <= seq {
                    return Err(InvalidReason::DuplicateSeq);
                }
                if m.t_meas_ns <= t {
                    return Err(InvalidReason::TimeBackwards);
                }
            }
        }
        self.last = Some((m.generation, m.seq, m.t_meas_ns));
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::{FlowMeas, MagMeas};

    fn mag(t: i64, generation: u32, seq: u64, w: [f64; 3]) -> Measurement {
        Measurement {
            t_meas_ns: t,
            generation,
            seq,
            kind: MeasurementKind::Mag(MagMeas {
                field_body: w,
                overflow: false,
                calibrated: true,
            }),
        }
    }

    #[test]
    fn values_are_checked_and_named() {
        assert_eq!(check_values(&mag(1, 0, 0, [0.5, 0.1, 0.8])), Ok(()));
        assert_eq!(
            check_values(&mag(1, 0, 0, [f64::NAN, 0.1, 0.8])),
            Err(InvalidReason::NotFinite("mag.field_body"))
        );
        assert_eq!(
            check_values(&mag(0, 0, 0, [0.5, 0.1, 0.8])),
            Err(InvalidReason::TimeNotPositive)
        );
        let f = Measurement {
            t_meas_ns: 5,
            generation: 0,
            seq: 0,
            kind: MeasurementKind::Flow(FlowMeas {
                velocity_body_mps: [0.1, f64::INFINITY],
                yaw_rate_rps: 0.0,
                quality: 100,
                ground_distance_m: 0.3,
                integration_s: 0.004,
                stale: false,
                sonar_invalid: false,
                bad_interval: false,
            }),
        };
        assert_eq!(
            check_values(&f),
            Err(InvalidReason::NotFinite("flow.velocity_body_mps"))
        );
        let mut g = f;
        if let MeasurementKind::Flow(x) = &mut g.kind {
            x.velocity_body_mps = [0.1, 0.0];
            x.ground_distance_m = -1.0;
        }
        assert_eq!(
            check_values(&g),
            Err(InvalidReason::OutOfRange("flow.ground_distance_m"))
        );
    }

    #[test]
    fn streams_refuse_duplicates_backwards_times_and_old_generations() {
        let mut s = StreamTracker::default();
        let w = [0.5, 0.0, 0.8];
        assert_eq!(s.accept(&mag(100, 0, 0, w)), Ok(()));
        assert_eq!(
            s.accept(&mag(200, 0, 0, w)),
            Err(InvalidReason::DuplicateSeq)
        );
        assert_eq!(
            s.accept(&mag(50, 0, 1, w)),
            Err(InvalidReason::TimeBackwards)
        );
        assert_eq!(s.accept(&mag(200, 0, 2, w)), Ok(()), "gaps in seq are fine");
        // A restarted producer starts again at seq 0 with a new generation.
        assert_eq!(s.accept(&mag(210, 1, 0, w)), Ok(()));
        assert_eq!(
            s.accept(&mag(220, 0, 3, w)),
            Err(InvalidReason::StaleGeneration)
        );
    }
}
