//! The ground-truth publisher of simulated runs (`sim/truth`).

use shm_types::GroundTruth;
use shm_types::Health;

use crate::producer::stamped;
use crate::sim::SimContext;
use crate::source::{SensorSource, SourceError};

/// Publishes the scenario's true state at `truth.rate_hz`, on the same grid as scenario time.
pub struct TruthSource {
    ctx: SimContext,
    period_ns: u64,
    k: u64,
}

impl TruthSource {
    pub fn new(ctx: SimContext) -> Self {
        let period_ns = (1e9 / ctx.scenario.truth.rate_hz).round().max(1.0) as u64;
        Self {
            ctx,
            period_ns,
            k: 0,
        }
    }

    /// The sample at scenario step `k` (also used offline).
    pub fn sample_at(ctx: &SimContext, t_ns: u64) -> GroundTruth {
        let s = ctx.truth_at_ns(t_ns);
        let mut g: GroundTruth = stamped(t_ns);
        g.x_m = s.x_m;
        g.y_m = s.y_m;
        g.heading_rad = s.heading_rad;
        g.speed_mps = s.speed_mps;
        g.yaw_rate_rps = s.yaw_rate_rps;
        g.distance_m = s.distance_m;
        g.row_index = s.kind.row_index();
        g.segment = s.kind.code();
        g
    }

    fn due(&self) -> u64 {
        self.ctx
            .t0_ns
            .saturating_add(self.k.saturating_mul(self.period_ns))
    }
}

impl SensorSource for TruthSource {
    type Sample = GroundTruth;

    fn next_due_ns(&self) -> Option<u64> {
        Some(self.due())
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(GroundTruth)) -> Result<(), SourceError> {
        // Publish every grid point up to now (catches up after a scheduling hiccup).
        while self.due() <= now_ns {
            emit(Self::sample_at(&self.ctx, self.due()));
            self.k += 1;
        }
        Ok(())
    }

    fn resume_at(&mut self, now_ns: u64) {
        // The first grid point at or after now; truth has no noise state to advance.
        let since = now_ns.saturating_sub(self.ctx.t0_ns);
        self.k = self.k.max(since.div_ceil(self.period_ns));
    }

    fn report(&self, health: &mut Health) {
        health.set_counter("step", self.k as i64);
        health.set_counter("rate_hz", self.ctx.scenario.truth.rate_hz as i64);
    }
}

/// The `agriloc producer truth` role: publishes `sim/truth` for a simulated run.
pub fn run(args: &crate::ProducerArgs) -> Result<(), String> {
    if args.capture.is_some() {
        return Err(
            "truth --capture: the truth producer has no device bytes to capture (capture is for \
             gnss, flow, mag and odom)"
                .into(),
        );
    }
    let ctx = args.sim_context().map_err(|e| e.to_string())?;
    let mut src = TruthSource::new(ctx);
    crate::producer::publish(
        args,
        shm_types::Role::Truth,
        &shm_types::service::TRUTH,
        shm_types::Backend::Sim,
        &mut src,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_scenario::Scenario;

    #[test]
    fn truth_is_on_the_scenario_grid_and_catches_up() {
        let ctx = SimContext::new(Scenario::default(), None, 1_000_000_000);
        let mut src = TruthSource::new(ctx);
        assert_eq!(src.next_due_ns(), Some(1_000_000_000));
        let mut got = Vec::new();
        src.poll(1_000_000_000 + 10_000_000, &mut |g| got.push(g))
            .unwrap();
        // 0, 4, 8 ms
        assert_eq!(got.len(), 3);
        assert_eq!(got[2].header.t_meas_ns, 1_008_000_000);
        assert_eq!(got[0].segment, 2, "standing still at the start");
        assert_eq!(src.next_due_ns(), Some(1_012_000_000));
    }

    #[test]
    fn a_restarted_truth_resumes_at_now_without_a_burst() {
        let ctx = SimContext::new(Scenario::default(), None, 1_000_000_000);
        let mut src = TruthSource::new(ctx);
        // Restarted 30 s into the run, between two grid points.
        let now = 31_000_000_000 + 1_000_000;
        src.resume_at(now);
        let mut got = Vec::new();
        src.poll(now, &mut |g| got.push(g)).unwrap();
        assert!(got.is_empty(), "{} stale samples", got.len());
        assert_eq!(src.next_due_ns(), Some(31_004_000_000));
        // Before t0 (the first start) nothing is skipped.
        let mut first = TruthSource::new(SimContext::new(Scenario::default(), None, 1_000_000_000));
        first.resume_at(500_000_000);
        assert_eq!(first.next_due_ns(), Some(1_000_000_000));
    }
}
