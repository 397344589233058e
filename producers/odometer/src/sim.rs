//! A simulated Hall sensor behind a simulated GPIO line: an [`EdgeEventSource`] whose events
//! come from the true wheel rotation, through a model of what the kernel does with them.
//!
//! * Wheel: the rim distance rolled is `∫ (v − ω·y)(1 + slip) dt` (a wheel `y` to the left of
//!   the reference point; slip windows from the scenario), integrated on a 1 ms grid from the
//!   closed-form truth (`Δdistance − y·Δheading`, exact between grid points), divided by the
//!   **true** circumference. The producer is configured with the nominal one, so the odometer
//!   reads `truth × nominal / true`.
//! * Sensor: `magnets_per_turn` magnets; the output is high for `duty_cycle` of each magnet
//!   sector, so rising and falling edges alternate at unequal spacing; a wheel turning backwards
//!   (possible for a side wheel in a tight turn) still makes edges: the sensor is direction-less.
//!   Edge times get Gaussian jitter; optionally a bounce (a short extra pulse).
//! * Kernel: edges exist only once the line is requested (the first poll); optional debounce
//!   as gpiolib-cdev does it (an edge is reported when the line has been stable for the period,
//!   stamped at that moment); edge-detection filter (rising or both); per-line sequence numbers
//!   from 1; a FIFO of `event_buffer_size` that drops the oldest when a slow reader lets it fill.
//!
//! Time comes from the poll's `now`; every random draw is seeded: the events are a pure function
//! of scenario, seed and poll times.

use std::collections::VecDeque;

use agriloc_producer_runtime::SimContext;
use agriloc_scenario::{OdomModel, Rng, rng::streams, wrap_pi};

use crate::edges::{EdgeError, EdgeEvent, EdgeEventSource, EdgeKind, EdgeMode};

/// Integration step of the wheel rotation.
const STEP_NS: u64 = 1_000_000;

/// What the kernel side of the simulated line is configured to do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct SimLineConfig {
    pub edges: EdgeMode,
    /// Kernel debounce period (ns); 0 = off.
    pub debounce_ns: u64,
    pub event_buffer_size: usize,
}

/// What the simulated sensor did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct SimHallStats {
    /// Transitions of the sensor output (before any kernel filtering).
    pub toggles: u64,
    pub bounces: u64,
    /// Events the kernel FIFO dropped.
    pub kernel_dropped: u64,
    /// Events queued by the kernel (after debounce and edge detection).
    pub kernel_events: u64,
}

/// The simulated Hall sensor on its GPIO line.
pub struct SimHall {
    ctx: SimContext,
    model: OdomModel,
    line: SimLineConfig,
    rng: Rng,
    sectors_per_m: f64,
    duty: f64,
    jitter_ns: f64,
    bounce_ns: f64,
    /// Latest time generated events can still be moved before (jitter, bounce, debounce).
    guard_ns: u64,
    // wheel integration
    t_grid_ns: u64,
    prev_distance_m: f64,
    prev_heading_rad: f64,
    /// Rim position in magnet sectors.
    u: f64,
    /// Zone index: 2·floor(u) + (frac(u) ≥ duty); even = output high.
    zone: i64,
    last_toggle_ns: u64,
    // kernel
    requested: bool,
    request_ns: u64,
    reported_high: bool,
    debounce_pending: Option<(u64, bool)>,
    fifo: VecDeque<EdgeEvent>,
    seqno: u32,
    stats: SimHallStats,
}

impl SimHall {
    pub(crate) fn new(ctx: &SimContext, line: SimLineConfig) -> Result<Self, String> {
        let m = &ctx.scenario.odom;
        if !m.enabled {
            return Err(format!(
                "scenario '{}' has no wheel odometer (odom.enabled = false)",
                ctx.scenario.name
            ));
        }
        if !(0.0..=1.0).contains(&m.bounce_probability) {
            return Err(format!(
                "odom.bounce_probability = {} must be within 0..1",
                m.bounce_probability
            ));
        }
        if !(m.bounce_width_us.is_finite() && m.bounce_width_us >= 0.0) {
            return Err("odom.bounce_width_us must be >= 0".into());
        }
        let mut rng = Rng::stream(ctx.seed, streams::ODOM);
        let u = rng.uniform() * 1000.0;
        let duty = m.duty_cycle;
        let zone = zone_of(u, duty);
        let jitter_ns = m.edge_jitter_us * 1e3;
        let bounce_ns = m.bounce_width_us * 1e3;
        let t0 = ctx.truth_at_ns(ctx.t0_ns);
        Ok(Self {
            sectors_per_m: m.magnets_per_turn as f64 / m.true_circumference_m,
            duty,
            jitter_ns,
            bounce_ns,
            guard_ns: STEP_NS + line.debounce_ns + (bounce_ns + 4.0 * jitter_ns) as u64 + 1,
            t_grid_ns: ctx.t0_ns,
            prev_distance_m: t0.distance_m,
            prev_heading_rad: t0.heading_rad,
            u,
            zone,
            last_toggle_ns: 0,
            requested: false,
            request_ns: 0,
            reported_high: zone.rem_euclid(2) == 0,
            debounce_pending: None,
            fifo: VecDeque::with_capacity(line.event_buffer_size.max(1) + 8),
            seqno: 0,
            stats: SimHallStats::default(),
            ctx: ctx.clone(),
            model: m.clone(),
            line,
            rng,
        })
    }

    #[cfg(test)]
    pub(crate) fn stats(&self) -> &SimHallStats {
        &self.stats
    }

    /// Rim distance rolled since scenario time 0 (m), as integrated so far.
    #[cfg(test)]
    pub(crate) fn rim_distance_m(&self) -> f64 {
        self.u / self.sectors_per_m
    }

    /// Threshold between zone `z − 1` and zone `z`, in sectors.
    fn threshold(&self, z: i64) -> f64 {
        let k = z.div_euclid(2) as f64;
        if z.rem_euclid(2) == 0 {
            k
        } else {
            k + self.duty
        }
    }

    /// One grid step of the wheel.
    fn step(&mut self) {
        let t0 = self.t_grid_ns;
        let t1 = t0 + STEP_NS;
        let s1 = self.ctx.truth_at_ns(t1);
        let d_heading = wrap_pi(s1.heading_rad - self.prev_heading_rad);
        let slip = self
            .model
            .slip_at(self.ctx.scenario_time_s(t0 + STEP_NS / 2));
        let ds = (s1.distance_m - self.prev_distance_m - self.model.wheel_lateral_m * d_heading)
            * (1.0 + slip);
        let du = ds * self.sectors_per_m;
        self.prev_distance_m = s1.distance_m;
        self.prev_heading_rad = s1.heading_rad;
        let u0 = self.u;
        let u1 = u0 + du;
        if du > 0.0 {
            while self.threshold(self.zone + 1) <= u1 {
                let th = self.threshold(self.zone + 1);
                self.zone += 1;
                let t = t0 as f64 + STEP_NS as f64 * (th - u0) / du;
                self.toggle(t, self.zone.rem_euclid(2) == 0);
            }
        } else if du < 0.0 {
            while u1 < self.threshold(self.zone) {
                let th = self.threshold(self.zone);
                self.zone -= 1;
                let t = t0 as f64 + STEP_NS as f64 * (th - u0) / du;
                self.toggle(t, self.zone.rem_euclid(2) == 0);
            }
        }
        self.u = u1;
        self.t_grid_ns = t1;
        // A debounce period that expired with no further transition reports now.
        if let Some((deadline, high)) = self.debounce_pending
            && deadline <= t1
        {
            self.debounce_pending = None;
            self.kernel_transition(deadline, high);
        }
    }

    /// A transition of the sensor output at (fractional) time `t`, to `high`.
    fn toggle(&mut self, t: f64, high: bool) {
        let j = if self.jitter_ns > 0.0 {
            self.rng
                .normal(self.jitter_ns)
                .clamp(-4.0 * self.jitter_ns, 4.0 * self.jitter_ns)
        } else {
            0.0
        };
        let t_ns = ((t + j).round().max(0.0) as u64).max(self.last_toggle_ns + 1);
        self.raw_transition(t_ns, high);
        if self.model.bounce_probability > 0.0 && self.rng.chance(self.model.bounce_probability) {
            self.stats.bounces += 1;
            let a = t_ns + (self.bounce_ns * self.rng.range(0.1, 0.5)) as u64 + 1;
            let b = t_ns + (self.bounce_ns * self.rng.range(0.5, 1.0)) as u64 + 2;
            self.raw_transition(a.max(self.last_toggle_ns + 1), !high);
            self.raw_transition(b.max(self.last_toggle_ns + 1), high);
        }
    }

    fn raw_transition(&mut self, t_ns: u64, high: bool) {
        self.stats.toggles += 1;
        self.last_toggle_ns = t_ns;
        if !self.requested || t_ns <= self.request_ns {
            // Before the line was requested the kernel did not watch it.
            self.reported_high = high;
            return;
        }
        if self.line.debounce_ns == 0 {
            self.kernel_transition(t_ns, high);
            return;
        }
        if let Some((deadline, level)) = self.debounce_pending
            && t_ns >= deadline
        {
            self.kernel_transition(deadline, level);
        }
        self.debounce_pending = Some((t_ns + self.line.debounce_ns, high));
    }

    /// The kernel saw (debounced) the line change to `high` at `t_ns`.
    fn kernel_transition(&mut self, t_ns: u64, high: bool) {
        if high == self.reported_high {
            return; // a bounce that ended where it started
        }
        self.reported_high = high;
        let kind = if high {
            EdgeKind::Rising
        } else {
            EdgeKind::Falling
        };
        if !self.line.edges.reports(kind) {
            return;
        }
        self.seqno = self.seqno.wrapping_add(1);
        self.stats.kernel_events += 1;
        self.fifo.push_back(EdgeEvent {
            kind,
            timestamp_ns: t_ns,
            line_seqno: self.seqno,
            seqno: self.seqno,
        });
    }

    /// Integrates the wheel until `t_ns`.
    fn integrate_until(&mut self, t_ns: u64) {
        while self.t_grid_ns < t_ns {
            self.step();
        }
    }
}

fn zone_of(u: f64, duty: f64) -> i64 {
    let k = libm::floor(u);
    2 * k as i64 + (u - k >= duty) as i64
}

impl EdgeEventSource for SimHall {
    fn next_due_ns(&self) -> Option<u64> {
        if !self.requested {
            return Some(0);
        }
        // The next queued event, or the end of what is integrated (wake up to look further).
        Some(
            self.fifo
                .front()
                .map_or(self.t_grid_ns.saturating_sub(self.guard_ns), |e| {
                    e.timestamp_ns
                }),
        )
    }

    fn request(&mut self, now_ns: u64) -> u64 {
        if !self.requested {
            // The line is requested now: what the wheel did before is not an event.
            self.integrate_until(now_ns);
            self.requested = true;
            self.request_ns = now_ns;
            self.debounce_pending = None;
        }
        self.request_ns
    }

    fn report(&self, health: &mut shm_types::Health) {
        health.set_counter("sim_toggles", self.stats.toggles as i64);
        health.set_counter("sim_bounces", self.stats.bounces as i64);
        health.set_counter("sim_kernel_dropped", self.stats.kernel_dropped as i64);
    }

    fn next_edge(&mut self, now_ns: u64, _timeout_ns: u64) -> Result<Option<EdgeEvent>, EdgeError> {
        self.request(now_ns);
        // Integrate far enough that no event due by `now` can still appear.
        self.integrate_until(now_ns + self.guard_ns);
        let ready = self
            .fifo
            .iter()
            .take_while(|e| e.timestamp_ns <= now_ns)
            .count();
        let capacity = self.line.event_buffer_size.max(1);
        if ready > capacity {
            // The reader was too slow: the kernel FIFO kept only the newest events.
            for _ in 0..ready - capacity {
                self.fifo.pop_front();
                self.stats.kernel_dropped += 1;
            }
        }
        let ev = match self.fifo.front() {
            Some(e) if e.timestamp_ns <= now_ns => self.fifo.pop_front(),
            _ => None,
        };
        if self.fifo.is_empty() {
            // Look ahead so that `next_due_ns` can name the next event (bounded: 200 ms).
            let horizon = now_ns + self.guard_ns + 200 * STEP_NS;
            while self.fifo.is_empty() && self.t_grid_ns < horizon {
                self.step();
            }
        }
        Ok(ev)
    }
}

/// The segments of the trajectory's first turn, with the scenario times it starts and ends.
#[cfg(test)]
pub(crate) fn first_turn(c: &SimContext) -> (Vec<agriloc_scenario::trajectory::Segment>, f64, f64) {
    let turn: Vec<_> = c
        .trajectory
        .segments()
        .iter()
        .filter(|s| s.kind == agriloc_scenario::SegmentKind::Turn(0))
        .cloned()
        .collect();
    let (t_a, t_b) = (turn[0].t0, turn.last().map(|s| s.t0 + s.duration).unwrap());
    (turn, t_a, t_b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_scenario::Scenario;

    const T0: u64 = 1_000_000_000;

    fn ctx(f: impl FnOnce(&mut Scenario)) -> SimContext {
        let mut s = Scenario::default();
        s.odom.slips.clear();
        f(&mut s);
        SimContext::new(s, Some(11), T0)
    }

    fn line(edges: EdgeMode) -> SimLineConfig {
        SimLineConfig {
            edges,
            debounce_ns: 0,
            event_buffer_size: 64,
        }
    }

    /// All events between `from_s` and `to_s`, polled at their due times.
    fn events(
        ctx: &SimContext,
        line: SimLineConfig,
        from_s: f64,
        to_s: f64,
    ) -> (Vec<EdgeEvent>, SimHall) {
        let mut h = SimHall::new(ctx, line).unwrap();
        let mut out = Vec::new();
        let end = ctx.monotonic_ns(to_s);
        let mut now = ctx.monotonic_ns(from_s);
        assert_eq!(
            h.next_edge(now, 0).unwrap(),
            None,
            "nothing before the request"
        );
        loop {
            now = h.next_due_ns().unwrap().max(now);
            if now > end {
                break;
            }
            while let Some(e) = h.next_edge(now, 0).unwrap() {
                out.push(e);
            }
        }
        (out, h)
    }

    #[test]
    fn edges_follow_the_true_wheel_with_its_true_circumference() {
        let c = ctx(|s| s.odom.edge_jitter_us = 0.0);
        let t_end = c.trajectory.end_time_s() + 1.0;
        let (ev, h) = events(&c, line(EdgeMode::Both), 0.0, t_end);
        let m = &c.scenario.odom;
        // 2 edges per magnet per true circumference of path.
        let expected =
            c.trajectory.length_m() / m.true_circumference_m * m.magnets_per_turn as f64 * 2.0;
        assert!(
            (ev.len() as f64 - expected).abs() <= 1.0,
            "{} vs {expected}",
            ev.len()
        );
        // Without slip or lateral offset the rim rolls exactly the path.
        let u0 = SimHall::new(&c, line(EdgeMode::Both))
            .unwrap()
            .rim_distance_m();
        assert!((h.rim_distance_m() - u0 - c.trajectory.length_m()).abs() < 1e-6);
        // Sequence numbers from 1, no gaps, kinds alternate, times increase.
        for (i, e) in ev.iter().enumerate() {
            assert_eq!(e.line_seqno, i as u32 + 1);
        }
        assert!(
            ev.windows(2)
                .all(|w| w[0].kind != w[1].kind && w[1].timestamp_ns > w[0].timestamp_ns)
        );
        // Duty 0.5 at 0.8 m/s: 1.2475 / 8 / 2 m per edge → 97.5 ms apart on the rows.
        let row = c.trajectory.segments()[0].clone();
        let on_row: Vec<_> = ev
            .iter()
            .filter(|e| {
                let t = c.scenario_time_s(e.timestamp_ns);
                t > row.t0 + 2.0 && t < row.t0 + row.duration - 2.0
            })
            .collect();
        for w in on_row.windows(2) {
            let dt = (w[1].timestamp_ns - w[0].timestamp_ns) as f64 * 1e-9;
            assert!((dt - 1.2475 / 16.0 / 0.8).abs() < 1e-5, "{dt}");
        }
        assert_eq!(h.stats().kernel_dropped, 0);
    }

    #[test]
    fn rising_only_duty_cycle_and_jitter() {
        let c = ctx(|s| {
            s.odom.duty_cycle = 0.3;
            s.odom.edge_jitter_us = 30.0;
        });
        let (both, _) = events(&c, line(EdgeMode::Both), 0.0, 20.0);
        let (rising, _) = events(&c, line(EdgeMode::Rising), 0.0, 20.0);
        assert!(rising.iter().all(|e| e.kind == EdgeKind::Rising));
        assert_eq!(
            rising.len(),
            both.iter().filter(|e| e.kind == EdgeKind::Rising).count()
        );
        assert_eq!(rising.last().unwrap().line_seqno as usize, rising.len());
        // At cruise the high part is 30 % of a sector: rising→falling 29 ms, falling→rising 68 ms.
        let sector_s = 1.2475 / 8.0 / 0.8;
        let hi: Vec<f64> = both
            .windows(2)
            .filter(|w| w[0].kind == EdgeKind::Rising && c.scenario_time_s(w[0].timestamp_ns) > 6.0)
            .map(|w| (w[1].timestamp_ns - w[0].timestamp_ns) as f64 * 1e-9)
            .collect();
        let mean = hi.iter().sum::<f64>() / hi.len() as f64;
        assert!((mean - 0.3 * sector_s).abs() < 2e-5, "{mean}");
        let sd = (hi.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / hi.len() as f64).sqrt();
        // Two independent 30 µs jitters: ≈ 42 µs.
        assert!(sd > 30e-6 && sd < 60e-6, "{sd}");
    }

    #[test]
    fn a_side_wheel_rolls_v_minus_omega_y_in_a_turn() {
        let y = 0.4;
        let c = ctx(|s| {
            s.odom.wheel_lateral_m = y;
            s.odom.edge_jitter_us = 0.0;
        });
        let (turn, t_a, t_b) = crate::sim::first_turn(&c);
        let path: f64 = turn.iter().map(|s| s.length).sum();
        let (ev, _) = events(&c, line(EdgeMode::Both), t_a - 0.05, t_b + 0.05);
        let per_edge = 1.2475 / 16.0;
        let rim = ev.len() as f64 * per_edge;
        // A left U-turn (Δψ = π): the left wheel rolls y·π less than the reference point.
        let expected = path - y * core::f64::consts::PI;
        assert!(
            (rim - expected).abs() < 2.0 * per_edge,
            "{rim} vs {expected}"
        );
    }

    #[test]
    fn slip_kernel_debounce_bounces_and_fifo_overflow() {
        // Slip: 20 % more rim distance in the window.
        let c = ctx(|s| {
            s.odom.slips = vec![agriloc_scenario::SlipWindow {
                from_s: 6.0,
                to_s: 16.0,
                slip_ratio: 0.2,
            }];
            s.odom.edge_jitter_us = 0.0;
        });
        let (slip, _) = events(&c, line(EdgeMode::Both), 6.0, 16.0);
        let (plain, _) = events(
            &ctx(|s| s.odom.edge_jitter_us = 0.0),
            line(EdgeMode::Both),
            6.0,
            16.0,
        );
        let ratio = slip.len() as f64 / plain.len() as f64;
        assert!((ratio - 1.2).abs() < 0.02, "{ratio}");

        // Bounces reach the reader without debounce and are removed by the kernel's.
        let bouncy = ctx(|s| {
            s.odom.bounce_probability = 0.5;
            s.odom.bounce_width_us = 80.0;
        });
        let (raw, h) = events(&bouncy, line(EdgeMode::Both), 0.0, 20.0);
        let debounce = SimLineConfig {
            debounce_ns: 500_000,
            ..line(EdgeMode::Both)
        };
        let (clean, hd) = events(&bouncy, debounce, 0.0, 20.0);
        assert!(h.stats().bounces > 50);
        // Each bounce adds two events less than 100 µs apart; the debounce removes both.
        let short = raw
            .windows(2)
            .filter(|w| w[1].timestamp_ns - w[0].timestamp_ns < 100_000)
            .count();
        assert!(short > 100, "{short}");
        assert_eq!(raw.len(), clean.len() + short);
        assert!(clean.windows(2).all(|w| w[0].kind != w[1].kind));
        assert_eq!(
            hd.stats().bounces,
            h.stats().bounces,
            "same seed, same bounces"
        );
        // Debounced events are stamped when the period expires.
        let steady = ctx(|s| s.odom.edge_jitter_us = 0.0);
        let (a, _) = events(&steady, line(EdgeMode::Both), 0.0, 20.0);
        let (b, _) = events(&steady, debounce, 0.0, 20.0);
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert_eq!((x.kind, x.line_seqno), (y.kind, y.line_seqno));
            assert_eq!(y.timestamp_ns, x.timestamp_ns + 500_000);
        }

        // A reader that polls only every 2 s loses the oldest events beyond the FIFO's 16.
        let c = ctx(|_| {});
        let small = SimLineConfig {
            event_buffer_size: 16,
            ..line(EdgeMode::Both)
        };
        let mut h = SimHall::new(&c, small).unwrap();
        let mut got = Vec::new();
        for k in 0..10 {
            let now = c.monotonic_ns(5.0 + 2.0 * k as f64);
            while let Some(e) = h.next_edge(now, 0).unwrap() {
                got.push(e);
            }
        }
        let dropped = h.stats().kernel_dropped;
        // ≈ 20.5 edges per 2 s at 0.8 m/s, 16 kept: ≈ 4.5 lost per poll.
        assert!((30..60).contains(&dropped), "{dropped}");
        assert!(got.len() <= 16 * 10);
        // Every dropped event left a hole in the sequence numbers.
        let holes: u64 = (got[0].line_seqno as u64 - 1)
            + got
                .windows(2)
                .map(|w| (w[1].line_seqno - w[0].line_seqno - 1) as u64)
                .sum::<u64>();
        assert_eq!(holes, dropped);
        assert_eq!(
            got.last().unwrap().line_seqno as u64,
            got.len() as u64 + dropped
        );
    }

    #[test]
    fn same_seed_and_poll_times_give_the_same_events() {
        let c = ctx(|s| s.odom.bounce_probability = 0.1);
        let (a, _) = events(&c, line(EdgeMode::Both), 0.0, 15.0);
        let (b, _) = events(&c, line(EdgeMode::Both), 0.0, 15.0);
        assert_eq!(a, b);
        let mut other = c.clone();
        other.seed = 12;
        let (d, _) = events(&other, line(EdgeMode::Both), 0.0, 15.0);
        assert_ne!(a, d);
    }
}
