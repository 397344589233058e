//! The simulation context shared by every sim backend, and a virtual clock for offline runs.
//!
//! No central simulator process exists: the launcher hands every producer the same scenario,
//! seed and start time `t0` (CLOCK_MONOTONIC ns); each sim backend computes its own sensor from
//! the shared trajectory, so all sensors agree on where the robot is.

use std::cell::Cell;
use std::rc::Rc;

use agriloc_scenario::{GroundTilt, Scenario, Trajectory, TruthState};
use shm_types::clock::Clock;

/// Scenario, seed and start time of a simulated run.
#[derive(Debug, Clone)]
pub struct SimContext {
    /// The scenario as run with `seed` ([`Scenario::for_seed`]: its per-seed variation drawn).
    pub scenario: Scenario,
    pub trajectory: Trajectory,
    /// Roll and pitch over the distance driven (level unless `ground.tilt_sigma_deg` > 0).
    pub ground: GroundTilt,
    /// Seed of every noise stream (overrides the scenario's).
    pub seed: u64,
    /// CLOCK_MONOTONIC time of scenario time 0.
    pub t0_ns: u64,
}

impl SimContext {
    pub fn new(scenario: Scenario, seed: Option<u64>, t0_ns: u64) -> Self {
        let seed = seed.unwrap_or(scenario.seed);
        // Every process of a run resolves the same scenario with the same seed, so all
        // sensors (and the evaluation) agree on the drawn parameters.
        let scenario = scenario.for_seed(seed);
        let trajectory = scenario.trajectory();
        let ground = GroundTilt::new(&scenario.ground, seed);
        Self {
            scenario,
            trajectory,
            ground,
            seed,
            t0_ns,
        }
    }

    /// [roll, pitch] (rad, FRD) and their rates (rad/s) of the body at a CLOCK_MONOTONIC stamp.
    pub fn tilt_at_ns(&self, t_ns: u64) -> ([f64; 2], [f64; 2]) {
        let s = self.truth_at_ns(t_ns);
        (
            self.ground.tilt_rad(s.distance_m),
            self.ground.tilt_rate_rps(s.distance_m, s.speed_mps),
        )
    }

    /// Scenario time (s) of a CLOCK_MONOTONIC stamp (negative before `t0`).
    pub fn scenario_time_s(&self, t_ns: u64) -> f64 {
        (t_ns as i128 - self.t0_ns as i128) as f64 * 1e-9
    }

    /// CLOCK_MONOTONIC stamp of a scenario time.
    pub fn monotonic_ns(&self, t_s: f64) -> u64 {
        let off = (t_s * 1e9).round() as i128;
        (self.t0_ns as i128 + off).max(0) as u64
    }

    /// True state at a CLOCK_MONOTONIC stamp.
    pub fn truth_at_ns(&self, t_ns: u64) -> TruthState {
        self.trajectory.state_at(self.scenario_time_s(t_ns))
    }

    /// CLOCK_MONOTONIC stamp at which the scenario ends.
    pub fn end_ns(&self) -> u64 {
        self.monotonic_ns(self.scenario.duration_s())
    }
}

/// A clock an offline driver (benchmark, tests) sets by hand. Cloning shares the same time, so a
/// simulated device and the loop driving it agree on "now".
#[derive(Debug, Clone, Default)]
pub struct VirtualClock(Rc<Cell<u64>>);

impl VirtualClock {
    pub fn new(t_ns: u64) -> Self {
        Self(Rc::new(Cell::new(t_ns)))
    }
    pub fn set(&self, t_ns: u64) {
        self.0.set(t_ns);
    }
    pub fn advance(&self, dt_ns: u64) {
        self.0.set(self.0.get() + dt_ns);
    }
}

impl Clock for VirtualClock {
    fn now_ns(&self) -> u64 {
        self.0.get()
    }
}

/// Polls a time-driven source at its due times up to `until_ns`, as the producer loop does but
/// on a virtual timeline (offline tools, tests): `clock`, if given, is set to each poll time
/// first (for a simulated device that reads it); poll times never go backwards. Returns how
/// many samples the source emitted; stops at the first failed poll and returns it.
pub fn drive_until<S: crate::SensorSource>(
    src: &mut S,
    clock: Option<&VirtualClock>,
    until_ns: u64,
) -> Result<u64, crate::SourceError> {
    let mut samples = 0u64;
    let mut now = 0u64;
    while let Some(due) = src.next_due_ns() {
        now = now.max(due);
        if now > until_ns || src.finished() {
            break;
        }
        if let Some(c) = clock {
            c.set(now);
        }
        src.poll(now, &mut |_| samples += 1)?;
    }
    Ok(samples)
}

/// Drives `src` to `warm_up_ns` (first reads, buffers sized), then to `until_ns` while counting
/// this thread's heap allocations: the hot-path allocation tests of every sensor crate. Returns
/// (samples, allocations) of the second stretch. Panics (it is a test helper) if the calling
/// binary has not installed `shm_types::alloc::CountingAllocator`, whose count would otherwise
/// be 0 by construction.
pub fn count_allocations_driving<S: crate::SensorSource>(
    src: &mut S,
    clock: Option<&VirtualClock>,
    warm_up_ns: u64,
    until_ns: u64,
) -> Result<(u64, u64), crate::SourceError> {
    use shm_types::alloc::{allocations_this_thread, counting_installed};
    assert!(
        counting_installed(),
        "install shm_types::alloc::CountingAllocator as the global allocator first"
    );
    drive_until(src, clock, warm_up_ns)?;
    let before = allocations_this_thread();
    let samples = drive_until(src, clock, until_ns)?;
    Ok((samples, allocations_this_thread() - before))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenario_time_maps_both_ways() {
        let ctx = SimContext::new(Scenario::default(), Some(9), 5_000_000_000);
        assert_eq!(ctx.seed, 9);
        assert_eq!(ctx.scenario_time_s(5_500_000_000), 0.5);
        assert_eq!(ctx.scenario_time_s(4_000_000_000), -1.0);
        assert_eq!(ctx.monotonic_ns(0.25), 5_250_000_000);
        let c = VirtualClock::new(10);
        let c2 = c.clone();
        c.advance(5);
        assert_eq!(c2.now_ns(), 15);
    }
}
