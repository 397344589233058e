//! Guidance: cross-track and heading error of the fused pose to the crop row being driven, and
//! headland detection.
//!
//! **Zero copy.** Guidance never copies a pose out of shared memory: [`Guidance::on_pose`] takes
//! `&FusedPose`, and the loop hands it the reference the loaned iceoryx2 sample derefs to (which
//! points into the publisher's shared-memory segment), then drops the loan. The test
//! `guidance_computes_on_the_loaned_sample_in_shared_memory` checks that the address guidance
//! computed on lies in a `/dev/shm` mapping of the process.
//!
//! **Event-driven.** The pose subscriber's listener sits in an epoll set ([`Poller`], which unlike
//! iceoryx2's WaitSet does not allocate per wait) beside a 100 ms timerfd (health at 2 Hz,
//! staleness); every wake-up drains the listener and then every queued pose, so nothing waits
//! for a tick. Heap allocations during that work are counted (`loop_allocations`, target 0).
//!
//! **Two ways to wait** ([`WaitMode`], `AGRILOC_GUIDANCE_WAIT=event|busy-poll`): event-driven
//! (the default: sleeps in epoll until fusion's notification, ~tens of µs of wake-up), or
//! busy-poll (spins on the subscriber's queue: a few µs, at the price of a whole core; pin it
//! with `AGRILOC_CPU_GUIDANCE`, see `shm_types::tuning`).
//!
//! **Transport latency.** Guidance also reads the flow stream's stamps (without waking on it)
//! to measure, per pose, *flow sample published → pose in guidance's hands* ([`TransportProbe`]).
//!
//! **Robust.** When fusion stops or restarts, guidance keeps running: it reports the pose as
//! stale (health DEGRADED), cleans up a crashed publisher's resources, and the subscriber connects
//! to the new publisher on its own (a new pid counts as a new publisher, not as a gap).

use core::time::Duration;

use agriloc_scenario::{RowRelation, Scenario, Trajectory};
use shm_types::alloc::allocations;
use shm_types::clock::{TimerFd, monotonic_ns};
use shm_types::health::HEALTH_PERIOD_NS;
use shm_types::latency::LatencyHistogram;
use shm_types::poller::Poller;
use shm_types::service::{FLOW, POSE};
use shm_types::{
    Backend, FlowSample, FusedPose, FusionStatus, Health, HealthReporter, Ipc, LinkEvent, Role,
    Subscriber,
};

use crate::RunControl;
use crate::stream_stats::StreamStats;

/// Poses queued for guidance: the QoS maximum, 1 s at 250 Hz. Guidance processes every pose in
/// order, so its gap count measures losses upstream, not its own scheduling hiccups.
pub const POSE_BUFFER: usize = 256;
const TOKEN_POSE: u64 = 0;
const TOKEN_TIMER: u64 = 1;

/// A pose older than this (by receive time) makes guidance report DEGRADED.
pub const POSE_STALE_NS: u64 = 1_000_000_000;

/// One 250 Hz cycle (ns): a pose that reaches guidance later than this after its flow sample
/// was published arrives after the next cycle began (counted `late_cycles`).
pub const CYCLE_NS: u64 = 4_000_000;

/// Environment variable that selects [`WaitMode`] (`event` or `busy-poll`).
pub const WAIT_ENV: &str = "AGRILOC_GUIDANCE_WAIT";

/// How a reader waits for the next sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaitMode {
    /// Sleep in epoll on the listener; fusion's notification wakes it.
    #[default]
    Event,
    /// Spin on the subscriber's queue (no syscall, no wake-up), using a whole core.
    BusyPoll,
}

impl WaitMode {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "event" => Some(Self::Event),
            "busy-poll" | "busy_poll" | "busy" => Some(Self::BusyPoll),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Event => "event",
            Self::BusyPoll => "busy-poll",
        }
    }
    /// From [`WAIT_ENV`] (default event-driven); a value that is neither is an error.
    pub fn from_env() -> Result<Self, String> {
        match std::env::var(WAIT_ENV) {
            Ok(v) if !v.is_empty() => Self::parse(&v)
                .ok_or_else(|| format!("{WAIT_ENV}={v:?}: expected event or busy-poll")),
            _ => Ok(Self::Event),
        }
    }
}

/// Guidance parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuidanceConfig {
    /// Distance before a row's end at which the headland is announced (m).
    pub headland_lookahead_m: f64,
    pub wait: WaitMode,
}

impl Default for GuidanceConfig {
    fn default() -> Self {
        Self {
            headland_lookahead_m: 2.0,
            wait: WaitMode::Event,
        }
    }
}

/// Flow stamps kept to find a pose's trigger sample: 256 ms at 250 Hz.
const FLOW_STAMPS: usize = 64;

/// Measures *transport*: a flow sample published → the pose it triggered in the reader's hands.
/// The pose carries its trigger's measurement time, not its publish time, so the probe reads
/// the flow stream's stamps (it subscribes without a wake-up: the flow is drained only when a
/// pose needs it, after that pose was stamped) and matches them by measurement time.
/// Allocation-free after creation.
pub struct TransportProbe {
    flow: Subscriber<FlowSample>,
    /// (t_meas_ns, t_pub_ns) of the newest flow samples, a ring.
    stamps: [(u64, u64); FLOW_STAMPS],
    next: usize,
    pub transport: LatencyHistogram,
    /// Poses whose flow sample was not found (the probe's queue overflowed).
    pub unmatched: u64,
    /// Poses with a transport above one cycle ([`CYCLE_NS`]).
    pub late_cycles: u64,
    /// Heap allocations inside the probe's flow receives (connecting to a new flow
    /// publisher), kept apart from the reader's own loop.
    pub allocations: u64,
}

impl TransportProbe {
    pub fn new(ipc: &Ipc) -> Result<Self, String> {
        let flow = ipc
            .subscriber(&FLOW, POSE_BUFFER)
            .map_err(|e| e.to_string())?;
        Ok(Self {
            flow,
            stamps: [(0, 0); FLOW_STAMPS],
            next: 0,
            // `flow.pub_to_recv` from guidance is `flow.pub_to_guidance` in the run summary.
            transport: LatencyHistogram::new("flow.pub_to_recv"),
            unmatched: 0,
            late_cycles: 0,
            allocations: 0,
        })
    }

    fn lookup(&self, t_meas_ns: u64) -> Option<u64> {
        self.stamps
            .iter()
            .find(|s| s.0 == t_meas_ns && s.1 != 0)
            .map(|s| s.1)
    }

    fn absorb(&mut self) {
        let a = allocations();
        self.flow.drain_events(|_| {});
        while let Ok(Some(s)) = self.flow.receive() {
            self.stamps[self.next] = (s.header.t_meas_ns, s.header.t_pub_ns);
            self.next = (self.next + 1) % FLOW_STAMPS;
        }
        self.allocations += allocations() - a;
    }

    /// Records the transport of a pose triggered by the flow sample measured at
    /// `t_trigger_meas_ns` and received at `t_recv_ns`.
    pub fn observe(&mut self, t_trigger_meas_ns: u64, t_recv_ns: u64) {
        if t_trigger_meas_ns == 0 {
            return; // a timer-tick pose has no flow sample
        }
        let t_pub = match self.lookup(t_trigger_meas_ns) {
            Some(t) => Some(t),
            None => {
                self.absorb();
                self.lookup(t_trigger_meas_ns)
            }
        };
        match t_pub {
            Some(t_pub) => {
                self.transport.record_between(t_pub, t_recv_ns);
                if t_recv_ns.saturating_sub(t_pub) > CYCLE_NS {
                    self.late_cycles += 1;
                }
            }
            None => self.unmatched += 1,
        }
    }

    pub fn update_connections(&self) {
        self.flow.update_connections();
    }

    pub fn report(&self, health: &mut Health) {
        health.set_latency(self.transport.stats());
        health.set_counter("transport_unmatched", self.unmatched as i64);
        health.set_counter("late_cycles", self.late_cycles as i64);
        health.set_counter("probe_allocations", self.allocations as i64);
    }
}

/// Waits for the next sample of `sub` by spinning on its queue, until a sample is queued, the
/// monotonic clock reaches `deadline_ns`, or a stop is requested. Returns true on a sample.
pub fn busy_wait<T: shm_types::Message>(
    sub: &Subscriber<T>,
    deadline_ns: u64,
    ctl: &RunControl,
) -> bool {
    let mut k = 0u32;
    loop {
        if sub.has_samples() {
            return true;
        }
        k = k.wrapping_add(1);
        // The clock and the stop flags every 64 spins (a few µs): cheap, yet prompt.
        if k.is_multiple_of(64) && (monotonic_ns() >= deadline_ns || ctl.should_stop()) {
            return false;
        }
        core::hint::spin_loop();
    }
}

/// What guidance concluded from one pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GuidanceOutput {
    /// Driving a crop row: the errors a row-following controller steers on.
    OnRow {
        rel: RowRelation,
        /// Distance left to the row's end (m).
        remaining_m: f64,
        /// The row ends within the look-ahead: prepare the headland turn.
        headland_ahead: bool,
    },
    /// Beyond a row end or turning between rows: no row to follow.
    Headland,
    /// The pose is not usable: not flagged valid, or valid but without `INTEGRITY_OK` (fusion
    /// cannot vouch for it), or not finite.
    InvalidPose,
}

/// Guidance state and counters: pure computation, no I/O (the loop in [`run_loop`] feeds it).
#[derive(Debug, Clone)]
pub struct Guidance {
    trajectory: Trajectory,
    config: GuidanceConfig,
    pub stats: StreamStats,
    pub pub_to_recv: LatencyHistogram,
    pub end_to_end: LatencyHistogram,
    pub invalid_poses: u64,
    pub nonfinite_poses: u64,
    /// Of the invalid poses: flagged valid but without `INTEGRITY_OK`.
    pub no_integrity_poses: u64,
    /// Failed receives on the pose subscriber (the drain stops; the next wake-up retries).
    pub receive_errors: u64,
    pub row_changes: u64,
    pub headland_entries: u64,
    pub xte_abs_max_m: f64,
    /// Heap allocations while processing wake-ups in the steady state (needs the binary's
    /// counting allocator), and in wake-ups that connected to a new publisher.
    pub loop_allocations: u64,
    pub connect_allocations: u64,
    pub wakes_that_allocated: u64,
    /// Last output (None before the first pose).
    pub last: Option<GuidanceOutput>,
    current_row: Option<u32>,
    in_headland: bool,
}

impl Guidance {
    pub fn new(trajectory: Trajectory, config: GuidanceConfig, now_ns: u64) -> Self {
        Self {
            trajectory,
            config,
            stats: StreamStats::new(POSE.path, now_ns),
            pub_to_recv: LatencyHistogram::new("pose.pub_to_recv"),
            end_to_end: LatencyHistogram::new("end_to_end"),
            invalid_poses: 0,
            nonfinite_poses: 0,
            no_integrity_poses: 0,
            receive_errors: 0,
            row_changes: 0,
            headland_entries: 0,
            xte_abs_max_m: 0.0,
            loop_allocations: 0,
            connect_allocations: 0,
            wakes_that_allocated: 0,
            last: None,
            current_row: None,
            in_headland: false,
        }
    }

    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    /// Processes one pose, read where it lies (shared memory in the live loop). Allocation-free.
    pub fn on_pose(&mut self, pose: &FusedPose, t_recv_ns: u64) -> GuidanceOutput {
        let h = &pose.header;
        self.stats.observe(h, t_recv_ns);
        self.pub_to_recv.record_between(h.t_pub_ns, t_recv_ns);
        if pose.t_trigger_meas_ns != 0 {
            // End to end: flow sample measured → its pose received here.
            self.end_to_end
                .record_between(pose.t_trigger_meas_ns, t_recv_ns);
        }
        let out = self.evaluate(pose);
        match out {
            GuidanceOutput::InvalidPose => {
                self.invalid_poses += 1;
                if !pose_is_finite(pose) {
                    self.nonfinite_poses += 1;
                } else if pose.status.flags & FusionStatus::MODE_OUTPUT_VALID != 0 {
                    self.no_integrity_poses += 1;
                }
            }
            GuidanceOutput::OnRow { rel, .. } => {
                if self.current_row.is_some_and(|r| r != rel.row) {
                    self.row_changes += 1;
                }
                self.current_row = Some(rel.row);
                self.in_headland = false;
                self.xte_abs_max_m = self.xte_abs_max_m.max(rel.cross_track_m.abs());
            }
            GuidanceOutput::Headland => {
                if !self.in_headland {
                    self.headland_entries += 1;
                }
                self.in_headland = true;
            }
        }
        self.last = Some(out);
        out
    }

    /// The guidance quantity for a pose, without touching the counters.
    pub fn evaluate(&self, pose: &FusedPose) -> GuidanceOutput {
        if !pose_is_finite(pose) || !pose.integrity_ok() {
            return GuidanceOutput::InvalidPose;
        }
        match self
            .trajectory
            .locate_row(pose.x_m, pose.y_m, pose.heading_rad)
        {
            Some(rel) => {
                let len = self
                    .trajectory
                    .rows()
                    .get(rel.row as usize)
                    .map(|r| r.length_m())
                    .unwrap_or(0.0);
                if rel.along_m < 0.0 || rel.along_m > len {
                    // Within locate_row's ±1 m end margin, but outside the crop row itself.
                    return GuidanceOutput::Headland;
                }
                let remaining_m = len - rel.along_m;
                GuidanceOutput::OnRow {
                    rel,
                    remaining_m,
                    headland_ahead: remaining_m < self.config.headland_lookahead_m,
                }
            }
            None => GuidanceOutput::Headland,
        }
    }

    /// Writes counters, latencies and the pose stream's statistics into a health report.
    pub fn report(&mut self, health: &mut Health, now_ns: u64) {
        self.stats.update_rate(now_ns);
        health.set_counter("poses", self.stats.seq.samples as i64);
        health.set_counter("gaps", self.stats.seq.gaps as i64);
        health.set_counter("duplicates", self.stats.seq.duplicates as i64);
        health.set_counter("publishers_seen", self.stats.seq.publishers_seen as i64);
        health.set_counter("invalid_poses", self.invalid_poses as i64);
        health.set_counter("no_integrity_poses", self.no_integrity_poses as i64);
        health.set_counter("nonfinite_poses", self.nonfinite_poses as i64);
        health.set_counter("receive_errors", self.receive_errors as i64);
        health.set_counter("row_changes", self.row_changes as i64);
        health.set_counter("headland_entries", self.headland_entries as i64);
        health.set_counter("xte_abs_max_mm", to_milli(self.xte_abs_max_m));
        health.set_counter("loop_allocations", self.loop_allocations as i64);
        health.set_counter("wakes_that_allocated", self.wakes_that_allocated as i64);
        health.set_counter("connect_allocations", self.connect_allocations as i64);
        let (row, xte_mm, head_mdeg, along_mm, remaining_mm, headland, ahead) = match self.last {
            Some(GuidanceOutput::OnRow {
                rel,
                remaining_m,
                headland_ahead,
            }) => (
                rel.row as i64,
                to_milli(rel.cross_track_m),
                to_milli(rel.heading_error_rad.to_degrees()),
                to_milli(rel.along_m),
                to_milli(remaining_m),
                0,
                headland_ahead as i64,
            ),
            Some(GuidanceOutput::Headland) => (-1, 0, 0, 0, 0, 1, 0),
            Some(GuidanceOutput::InvalidPose) | None => (-1, 0, 0, 0, 0, 0, 0),
        };
        health.set_counter("row", row);
        health.set_counter("xte_mm", xte_mm);
        health.set_counter("heading_err_mdeg", head_mdeg);
        health.set_counter("along_mm", along_mm);
        health.set_counter("remaining_mm", remaining_mm);
        health.set_counter("headland", headland);
        health.set_counter("headland_ahead", ahead);
        health.set_latency(self.pub_to_recv.stats());
        health.set_latency(self.end_to_end.stats());
        health.set_counter("busy_poll", (self.config.wait == WaitMode::BusyPoll) as i64);
        health.set_service(self.stats.service_stats(now_ns));
    }
}

fn pose_is_finite(p: &FusedPose) -> bool {
    p.x_m.is_finite() && p.y_m.is_finite() && p.heading_rad.is_finite()
}

/// Rounds to thousandths as an integer (m → mm, deg → mdeg); non-finite → 0.
fn to_milli(v: f64) -> i64 {
    if v.is_finite() {
        (v * 1000.0).round() as i64
    } else {
        0
    }
}

/// The `agriloc guidance` role.
pub fn run(args: &super::ConsumerArgs) -> Result<(), String> {
    let ns = args.namespace()?;
    let scenario = Scenario::load(&args.scenario).map_err(|e| e.to_string())?;
    let ipc = Ipc::open(&ns, Role::Guidance).map_err(|e| e.to_string())?;
    let ctl = RunControl::with_duration(args.duration);
    let config = GuidanceConfig {
        wait: WaitMode::from_env()?,
        ..GuidanceConfig::default()
    };
    let guidance = Guidance::new(scenario.trajectory(), config, monotonic_ns());
    run_loop(&ipc, guidance, &ctl, |_, _| {}).map(|_| ())
}

/// Runs guidance until `ctl` says stop; `observe` sees every pose (in shared memory) and its
/// output. Publishes health at 2 Hz and a final report. Returns the final state.
pub fn run_loop(
    ipc: &Ipc,
    mut guidance: Guidance,
    ctl: &RunControl,
    mut observe: impl FnMut(&FusedPose, &GuidanceOutput),
) -> Result<Guidance, String> {
    let sub: Subscriber<FusedPose> = ipc
        .subscriber(&POSE, POSE_BUFFER)
        .map_err(|e| e.to_string())?;
    let mut probe = TransportProbe::new(ipc)?;
    let busy = guidance.config.wait == WaitMode::BusyPoll;
    let mut next_tick_ns = monotonic_ns() + 100_000_000;
    let mut health = HealthReporter::new(ipc, Backend::Derived).map_err(|e| e.to_string())?;
    health.set_message("waiting for fusion/pose");
    let timer = TimerFd::periodic(Duration::from_millis(100))
        .map_err(|e| format!("guidance: timerfd: {e}"))?;
    // An allocation-free epoll set (iceoryx2's WaitSet allocates on every wait).
    let mut poller = Poller::<2>::new().map_err(|e| format!("guidance: epoll: {e}"))?;
    poller
        .add(sub.listener(), TOKEN_POSE)
        .map_err(|e| format!("guidance: epoll: {e}"))?;
    poller
        .add(&timer, TOKEN_TIMER)
        .map_err(|e| format!("guidance: epoll: {e}"))?;

    let mut last_cleanup_ns = 0u64;
    let mut last_health_ns = 0u64;
    let mut publisher_dead = false;
    let mut stale_reported = false;
    while !ctl.should_stop() {
        // Returns on a pose, the timer, or a signal (then `should_stop` sees it).
        let mut tick = false;
        if busy {
            if !busy_wait(&sub, next_tick_ns, ctl) && monotonic_ns() >= next_tick_ns {
                tick = true;
                next_tick_ns = monotonic_ns() + 100_000_000;
            }
        } else {
            for token in poller.wait(250) {
                tick |= token == TOKEN_TIMER;
            }
            if tick {
                timer.consume();
            }
        }
        if tick {
            // Connection upkeep (which allocates when a publisher appeared) outside the
            // measured window below.
            sub.update_connections();
            probe.update_connections();
        }
        let allocs_before = allocations();
        let probe_allocs_before = probe.allocations;
        let publishers_before = guidance.stats.seq.publishers_seen;
        let mut link_event = false;
        // Every queued pose first (each stamped as it is taken), then the listener (else it
        // stays readable).
        drain_poses(&sub, &mut guidance, &mut probe, &mut observe);
        sub.drain_events(|ev| match ev {
            LinkEvent::PublisherDead | LinkEvent::PublisherDown => {
                publisher_dead |= ev == LinkEvent::PublisherDead;
                link_event = true;
            }
            LinkEvent::PublisherUp => {
                publisher_dead = false;
                link_event = true;
                sub.update_connections();
            }
            _ => {}
        });
        let allocs =
            (allocations() - allocs_before).saturating_sub(probe.allocations - probe_allocs_before);
        // Connecting to a new publisher maps its segment inside iceoryx2, which allocates; that
        // is counted apart from the steady state, whose target is zero.
        if link_event || guidance.stats.seq.publishers_seen != publishers_before {
            guidance.connect_allocations += allocs;
        } else if allocs > 0 {
            guidance.loop_allocations += allocs;
            guidance.wakes_that_allocated += 1;
        }

        let now = monotonic_ns();
        let stale = guidance
            .stats
            .silence_ns(now)
            .is_none_or(|s| s > POSE_STALE_NS);
        if stale
            && (publisher_dead || guidance.stats.seq.samples > 0)
            && now.saturating_sub(last_cleanup_ns) > 1_000_000_000
        {
            // A killed fusion leaves its port behind until someone cleans up; its successor
            // would otherwise wait for that in `Ipc::publisher`.
            ipc.cleanup_dead_nodes();
            last_cleanup_ns = now;
        }
        if stale != stale_reported || now.saturating_sub(last_health_ns) >= HEALTH_PERIOD_NS {
            stale_reported = stale;
            last_health_ns = now;
            fill_health(&mut health, &mut guidance, &probe, stale, now);
            health.publish_now(now);
        }
    }
    // Poses already queued are still processed before the final report.
    drain_poses(&sub, &mut guidance, &mut probe, &mut observe);
    let now = monotonic_ns();
    fill_health(&mut health, &mut guidance, &probe, false, now);
    health.publish_final();
    Ok(guidance)
}

fn drain_poses(
    sub: &Subscriber<FusedPose>,
    guidance: &mut Guidance,
    probe: &mut TransportProbe,
    observe: &mut impl FnMut(&FusedPose, &GuidanceOutput),
) {
    // `pose` points into the shared-memory segment the sample borrows; no copy is made, and
    // the loan is released as soon as guidance is done with it. A receive error (a corrupted
    // connection) is counted, not fatal: the next wake-up tries again.
    let mut errors = 0;
    crate::receive_all(sub, &mut errors, |pose, t_recv| {
        let out = guidance.on_pose(pose, t_recv);
        probe.observe(pose.t_trigger_meas_ns, t_recv);
        observe(pose, &out);
    });
    guidance.receive_errors += errors;
}

fn fill_health(
    health: &mut HealthReporter,
    g: &mut Guidance,
    probe: &TransportProbe,
    stale: bool,
    now: u64,
) {
    g.report(health.report(), now);
    probe.report(health.report());
    let msg_state = if g.stats.seq.samples == 0 {
        (Health::STATE_DEGRADED, "waiting for fusion/pose".to_owned())
    } else if stale {
        let s = g.stats.silence_ns(now).unwrap_or(0) as f64 * 1e-9;
        (
            Health::STATE_DEGRADED,
            format!("no pose for {s:.1} s (fusion stopped?)"),
        )
    } else {
        let text = match g.last {
            Some(GuidanceOutput::OnRow {
                rel, remaining_m, ..
            }) => format!(
                "row {} xte {:+.3} m heading {:+.2} deg, {:.1} m to the headland",
                rel.row,
                rel.cross_track_m,
                rel.heading_error_rad.to_degrees(),
                remaining_m
            ),
            Some(GuidanceOutput::Headland) => "headland".to_owned(),
            Some(GuidanceOutput::InvalidPose) => "pose not valid (fusion initialising?)".to_owned(),
            None => String::new(),
        };
        (Health::STATE_RUNNING, text)
    };
    health.set_state(msg_state.0);
    health.set_message(&msg_state.1);
}

#[cfg(test)]
mod tests {
    use super::*;
    use agriloc_scenario::Scenario;
    use shm_types::Message;

    fn pose_at(x: f64, y: f64, heading: f64) -> FusedPose {
        let mut p = FusedPose::zeroed();
        p.x_m = x;
        p.y_m = y;
        p.heading_rad = heading;
        p.status.flags = FusionStatus::MODE_OUTPUT_VALID | FusionStatus::INTEGRITY_OK;
        p
    }

    fn demo() -> Guidance {
        Guidance::new(
            Scenario::default().trajectory(),
            GuidanceConfig::default(),
            0,
        )
    }

    #[test]
    fn cross_track_and_heading_error_at_known_offsets() {
        let mut g = demo();
        let rows = g.trajectory().rows().to_vec();
        // Row 0 of the demo runs east from (5, 5); row 1 west at y = 8.
        let r0 = rows[0];
        assert!((r0.start[0] - 5.0).abs() < 1e-12 && (r0.start[1] - 5.0).abs() < 1e-12);
        for (dy, dpsi_deg) in [(0.05, 2.0f64), (-0.123, -1.5), (0.0, 0.0), (0.4, 10.0)] {
            let p = pose_at(15.0, 5.0 + dy, dpsi_deg.to_radians());
            match g.on_pose(&p, 1) {
                GuidanceOutput::OnRow {
                    rel,
                    remaining_m,
                    headland_ahead,
                } => {
                    assert_eq!(rel.row, 0);
                    assert!((rel.cross_track_m - dy).abs() < 1e-12, "{rel:?}");
                    assert!((rel.heading_error_rad.to_degrees() - dpsi_deg).abs() < 1e-9);
                    assert!((rel.along_m - 10.0).abs() < 1e-12);
                    assert!((remaining_m - 15.0).abs() < 1e-12);
                    assert!(!headland_ahead);
                }
                o => panic!("{o:?}"),
            }
        }
        // Row 1 is driven west: north of it (y > 8) is to the robot's right, negative.
        let r1 = rows[1];
        let p = pose_at(10.0, r1.start[1] + 0.07, core::f64::consts::PI - 0.01);
        match g.on_pose(&p, 2) {
            GuidanceOutput::OnRow { rel, .. } => {
                assert_eq!(rel.row, 1);
                assert!((rel.cross_track_m + 0.07).abs() < 1e-12);
                assert!((rel.heading_error_rad + 0.01).abs() < 1e-12);
            }
            o => panic!("{o:?}"),
        }
        assert_eq!(g.row_changes, 1);
        assert!((g.xte_abs_max_m - 0.4).abs() < 1e-12);
    }

    #[test]
    fn headland_is_detected_ahead_and_beyond_the_row_end() {
        let mut g = demo();
        // 1.5 m before the end of row 0 (x = 30): announced.
        match g.on_pose(&pose_at(28.5, 5.0, 0.0), 1) {
            GuidanceOutput::OnRow {
                headland_ahead,
                remaining_m,
                ..
            } => {
                assert!(headland_ahead);
                assert!((remaining_m - 1.5).abs() < 1e-12);
            }
            o => panic!("{o:?}"),
        }
        // 0.5 m beyond the end: headland, though locate_row still matches within its margin.
        assert_eq!(
            g.on_pose(&pose_at(30.5, 5.0, 0.0), 2),
            GuidanceOutput::Headland
        );
        // Turning north in the headland: no row within 60°.
        assert_eq!(
            g.on_pose(&pose_at(31.4, 6.5, core::f64::consts::FRAC_PI_2), 3),
            GuidanceOutput::Headland
        );
        assert_eq!(g.headland_entries, 1);
        let mut h = Health::zeroed();
        g.report(&mut h, 10);
        assert_eq!(h.counter("headland"), Some(1));
        assert_eq!(h.counter("row"), Some(-1));
        assert_eq!(h.counter("headland_entries"), Some(1));
    }

    #[test]
    fn invalid_poses_are_counted_not_guided() {
        let mut g = demo();
        let mut p = pose_at(15.0, 5.0, 0.0);
        p.status.flags = 0;
        assert_eq!(g.on_pose(&p, 1), GuidanceOutput::InvalidPose);
        let mut p = pose_at(f64::NAN, 5.0, 0.0);
        p.header.seq = 1;
        assert_eq!(g.on_pose(&p, 2), GuidanceOutput::InvalidPose);
        // Valid, but fusion cannot vouch for it: not guided either.
        let mut p = pose_at(15.0, 5.0, 0.0);
        p.header.seq = 2;
        p.status.flags = FusionStatus::MODE_OUTPUT_VALID | FusionStatus::INTEGRITY_CONFLICT;
        assert_eq!(g.on_pose(&p, 3), GuidanceOutput::InvalidPose);
        assert_eq!(
            (g.invalid_poses, g.nonfinite_poses, g.no_integrity_poses),
            (3, 1, 1)
        );
        let mut h = Health::zeroed();
        g.report(&mut h, 4);
        assert_eq!(h.counter("invalid_poses"), Some(3));
        assert_eq!(h.counter("no_integrity_poses"), Some(1));
        assert_eq!(h.counter("poses"), Some(3));
    }

    #[test]
    fn latencies_and_counters_reach_the_health_report() {
        let mut g = demo();
        for k in 0..10u64 {
            let mut p = pose_at(15.0, 5.012, 0.0);
            p.header.seq = if k < 5 { k } else { k + 3 }; // 3 missing after seq 4
            p.header.producer_pid = 42;
            p.header.t_pub_ns = 10_000_000 * (k + 1);
            // Every other pose was triggered by a flow sample measured 2 ms before publish.
            p.t_trigger_meas_ns = if k % 2 == 0 {
                p.header.t_pub_ns - 2_000_000
            } else {
                0
            };
            g.on_pose(&p, p.header.t_pub_ns + 30_000);
        }
        let mut h = Health::zeroed();
        g.report(&mut h, 20_000_000);
        assert_eq!(h.counter("poses"), Some(10));
        assert_eq!(h.counter("gaps"), Some(3));
        assert_eq!(h.counter("xte_mm"), Some(12));
        assert_eq!(h.counter("row"), Some(0));
        let l = h.latency("pose.pub_to_recv").unwrap();
        assert_eq!(l.count, 10);
        assert!((l.p50_ns as i64 - 30_000).abs() <= 30, "{l:?}");
        let e = h.latency("end_to_end").unwrap();
        assert_eq!(e.count, 5, "timer-tick poses (trigger 0) are skipped");
        assert!((e.max_ns as i64 - 2_030_000).abs() <= 2_100, "{e:?}");
        let s = &h.services()[0];
        assert_eq!((s.name.as_str(), s.samples, s.gaps), ("fusion/pose", 10, 3));
    }
}
