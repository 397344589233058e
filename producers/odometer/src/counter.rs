//! Edge events → [`WheelOdom`] samples. Pure: no I/O, no clock; the same events and heartbeat
//! times always give the same samples.
//!
//! * Counting is **direction-less**: a Hall sensor cannot tell forward from backward, so every
//!   edge adds distance (the Rosario dataset's pitfall was taking direction from the motor
//!   command, which turned braking into reversing).
//! * Missed edges come from jumps in the kernel's per-line sequence number (its event buffer
//!   overflowed): they are counted, and added to the distance, since the wheel did turn.
//! * Software debounce (a second line of defence when the kernel's is unavailable): an edge
//!   closer than `sw_debounce_ns` to the last accepted one is a bounce and is dropped, counted.
//! * Kernel debounce stamps an edge when its period expires; that delay is subtracted.
//! * Speed = distance / time over the last edge interval (rising edges), or over the last two
//!   (both edges: one full magnet sector, so an unequal duty cycle does not bias it);
//!   `interval_ns` is the time the speed was measured over (so, with both edges, two edge
//!   intervals: fusion's quantisation noise is `metres_per_edge`-based over that window). The
//!   first edge after the start carries only a bound (`FLAG_SPEED_UPPER_BOUND`).
//! * A heartbeat sample every `heartbeat_ns` without an edge carries an upper bound on the
//!   speed (the next edge has not come yet), so fusion can tell a stopped wheel.

use shm_types::{Message, WheelOdom};

use crate::edges::{EdgeEvent, EdgeKind, EdgeMode};

/// A sequence jump larger than this is a restart of the numbering, not lost edges.
const MAX_PLAUSIBLE_GAP: u32 = 1 << 16;

/// How edges become distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CounterConfig {
    /// Edges the line reports (the counter counts all of them).
    pub edges: EdgeMode,
    pub magnets_per_turn: u32,
    pub wheel_circumference_m: f64,
    /// Software debounce window (ns); 0 = off.
    pub sw_debounce_ns: u64,
    /// Subtracted from kernel timestamps: the kernel debounce period, if it is on.
    pub timestamp_offset_ns: u64,
    /// A heartbeat after this long without an edge, and then every period (ns).
    pub heartbeat_ns: u64,
}

impl CounterConfig {
    /// Distance per counted edge.
    pub(crate) fn metres_per_edge(&self) -> f64 {
        // In f64: magnets × edges per magnet can exceed u32 for a nonsense setting.
        self.wheel_circumference_m
            / (f64::from(self.magnets_per_turn.max(1)) * f64::from(self.edges.edges_per_magnet()))
    }
    /// Distance between two magnets: the most the wheel can roll between two edges.
    pub(crate) fn metres_per_sector(&self) -> f64 {
        self.wheel_circumference_m / self.magnets_per_turn.max(1) as f64
    }
}

/// Counters of the decoding stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct CounterStats {
    /// Events received (accepted or not).
    pub events: u64,
    pub rising: u64,
    pub falling: u64,
    /// Edges lost by the kernel (sequence gaps), included in the distance.
    pub missed: u64,
    /// Events dropped by the software debounce.
    pub debounced: u64,
    /// Both-edge mode: two accepted edges of the same kind in a row without a sequence gap (a
    /// glitch slipped through, or a real edge was debounced away).
    pub kind_repeats: u64,
    /// Events earlier than the last counted one (dropped).
    pub time_backwards: u64,
    /// Sequence numbering restarted or unavailable (no gap detection across it).
    pub seqno_discontinuities: u64,
    pub heartbeats: u64,
}

/// What one event did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgeOutcome {
    /// The counted edge's sample; `None` if it was debounced or out of order.
    pub sample: Option<WheelOdom>,
    /// Edges the kernel dropped just before this event.
    pub missed: u32,
}

/// The edge counter.
#[derive(Debug, Clone)]
pub struct EdgeCounter {
    cfg: CounterConfig,
    metres_per_edge: f64,
    start_ns: Option<u64>,
    last_seqno: Option<u32>,
    /// Time and kind of the last accepted edge.
    last_accepted: Option<(u64, EdgeKind)>,
    /// Counted samples: (time, edges_total) of the last two.
    history: [Option<(u64, u64)>; 2],
    edges_total: u64,
    pending_gap: u64,
    next_heartbeat_ns: Option<u64>,
    stats: CounterStats,
}

impl EdgeCounter {
    pub fn new(cfg: CounterConfig) -> Self {
        Self {
            metres_per_edge: cfg.metres_per_edge(),
            cfg,
            start_ns: None,
            last_seqno: None,
            last_accepted: None,
            history: [None; 2],
            edges_total: 0,
            pending_gap: 0,
            next_heartbeat_ns: None,
            stats: CounterStats::default(),
        }
    }

    pub(crate) fn config(&self) -> &CounterConfig {
        &self.cfg
    }
    pub(crate) fn stats(&self) -> &CounterStats {
        &self.stats
    }
    pub(crate) fn edges_total(&self) -> u64 {
        self.edges_total
    }
    pub(crate) fn distance_m(&self) -> f64 {
        self.edges_total as f64 * self.metres_per_edge
    }

    /// Starts the clock of heartbeats (the first poll's time). Idempotent.
    pub(crate) fn start(&mut self, t_ns: u64) {
        if self.start_ns.is_none() {
            self.start_ns = Some(t_ns);
            self.next_heartbeat_ns = Some(t_ns.saturating_add(self.cfg.heartbeat_ns));
        }
    }

    /// When the next heartbeat is due (None before [`EdgeCounter::start`]).
    pub(crate) fn heartbeat_due_ns(&self) -> Option<u64> {
        self.next_heartbeat_ns
    }

    /// The edge's time corrected for the kernel debounce delay.
    pub(crate) fn edge_time_ns(&self, ev: &EdgeEvent) -> u64 {
        ev.timestamp_ns.saturating_sub(self.cfg.timestamp_offset_ns)
    }

    fn base_sample(&self, t_ns: u64) -> WheelOdom {
        let mut s = WheelOdom::zeroed();
        s.header.t_meas_ns = t_ns;
        s.edges_total = self.edges_total;
        s.missed_edges = self.stats.missed;
        s.line_seqno = self.last_seqno.unwrap_or(0);
        s.distance_m = self.edges_total as f64 * self.metres_per_edge;
        s.metres_per_edge = self.metres_per_edge;
        s
    }

    /// Counts one event.
    pub fn on_edge(&mut self, ev: &EdgeEvent) -> EdgeOutcome {
        self.start(ev.timestamp_ns);
        self.stats.events += 1;
        match ev.kind {
            EdgeKind::Rising => self.stats.rising += 1,
            EdgeKind::Falling => self.stats.falling += 1,
        }
        // Sequence gap: the kernel numbers every event it saw; it starts at 1.
        let mut missed = 0u32;
        if ev.line_seqno == 0 {
            self.stats.seqno_discontinuities += (self.last_seqno != Some(0)) as u64;
        } else {
            let expected_prev = self.last_seqno.unwrap_or(0);
            let gap = ev.line_seqno.wrapping_sub(expected_prev).wrapping_sub(1);
            if gap < MAX_PLAUSIBLE_GAP {
                missed = gap;
            } else {
                self.stats.seqno_discontinuities += 1;
            }
        }
        self.last_seqno = Some(ev.line_seqno);
        self.stats.missed += missed as u64;
        self.pending_gap += missed as u64;

        let t = self.edge_time_ns(ev);
        if let Some((t_last, _)) = self.last_accepted {
            if t < t_last {
                self.stats.time_backwards += 1;
                return EdgeOutcome {
                    sample: None,
                    missed,
                };
            }
            if self.cfg.sw_debounce_ns > 0 && t - t_last < self.cfg.sw_debounce_ns {
                self.stats.debounced += 1;
                return EdgeOutcome {
                    sample: None,
                    missed,
                };
            }
        }
        if self.cfg.edges == EdgeMode::Both
            && self.pending_gap == 0
            && let Some((_, k)) = self.last_accepted
        {
            self.stats.kind_repeats += (k == ev.kind) as u64;
        }
        self.last_accepted = Some((t, ev.kind));

        let gap = self.pending_gap;
        self.pending_gap = 0;
        self.edges_total += 1 + gap;
        let mut s = self.base_sample(t);
        s.event = match ev.kind {
            EdgeKind::Rising => WheelOdom::EVENT_RISING,
            EdgeKind::Falling => WheelOdom::EVENT_FALLING,
        };
        if gap > 0 {
            s.flags |= WheelOdom::FLAG_AFTER_GAP;
        }
        // Speed over one sector: the last interval (rising) or the last two (both edges);
        // `interval_ns` is the time the speed was measured over.
        let window = match self.cfg.edges {
            EdgeMode::Rising => self.history[0],
            EdgeMode::Both => self.history[1].or(self.history[0]),
        };
        match window {
            Some((tw, ew)) if t > tw => {
                s.interval_ns = t - tw;
                s.speed_mps = (self.edges_total - ew) as f64 * self.metres_per_edge
                    / (s.interval_ns as f64 * 1e-9);
            }
            Some(_) => {}
            None => {
                // First edge: the wheel rolled at most one sector (plus any missed edges) since
                // the start, so this is only a bound. At the very start nothing is known.
                let since = t.saturating_sub(self.start_ns.unwrap_or(t));
                if since > 0 {
                    s.interval_ns = since;
                    s.speed_mps = (self.cfg.metres_per_sector()
                        + gap as f64 * self.metres_per_edge)
                        / (since as f64 * 1e-9);
                    s.flags |= WheelOdom::FLAG_SPEED_UPPER_BOUND;
                }
            }
        }
        self.history = [Some((t, self.edges_total)), self.history[0]];
        self.next_heartbeat_ns = Some(t.saturating_add(self.cfg.heartbeat_ns));
        EdgeOutcome {
            sample: Some(s),
            missed,
        }
    }

    /// The heartbeat due at [`EdgeCounter::heartbeat_due_ns`], if that is ≤ `now_ns`; schedules
    /// the next one.
    pub(crate) fn heartbeat(&mut self, now_ns: u64) -> Option<WheelOdom> {
        let t = self.next_heartbeat_ns.filter(|&t| t <= now_ns)?;
        let since_ns = self.history[0]
            .map(|(tl, _)| tl)
            .or(self.start_ns)
            .map_or(0, |t0| t.saturating_sub(t0));
        let mut s = self.base_sample(t);
        s.event = WheelOdom::EVENT_HEARTBEAT;
        s.flags = WheelOdom::FLAG_SPEED_UPPER_BOUND;
        s.interval_ns = since_ns;
        if since_ns > 0 {
            s.speed_mps = self.cfg.metres_per_sector() / (since_ns as f64 * 1e-9);
        }
        self.stats.heartbeats += 1;
        // At the end of the clock's range the next heartbeat never comes (instead of wrapping
        // into the past and repeating forever).
        self.next_heartbeat_ns = t.checked_add(self.cfg.heartbeat_ns);
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn cfg(edges: EdgeMode) -> CounterConfig {
        CounterConfig {
            edges,
            magnets_per_turn: 4,
            wheel_circumference_m: 1.2,
            sw_debounce_ns: 0,
            timestamp_offset_ns: 0,
            heartbeat_ns: 100 * MS,
        }
    }

    fn ev(kind: EdgeKind, t_ms: f64, seq: u32) -> EdgeEvent {
        EdgeEvent {
            kind,
            timestamp_ns: (t_ms * 1e6) as u64,
            line_seqno: seq,
            seqno: seq,
        }
    }

    use EdgeKind::{Falling as F, Rising as R};

    #[test]
    fn input_at_the_ends_of_the_ranges_neither_wraps_nor_spins() {
        // A nonsense magnet count from a capture header: magnets × 2 edges exceeds u32.
        let huge = CounterConfig {
            magnets_per_turn: u32::MAX,
            ..cfg(EdgeMode::Both)
        };
        let expect = 1.2 / (2.0 * f64::from(u32::MAX));
        assert!((huge.metres_per_edge() / expect - 1.0).abs() < 1e-12);
        // A capture stamp at the end of the clock: the heartbeat after it saturates, and once
        // it is published there is no next one (instead of one wrapped into the past).
        let mut c = EdgeCounter::new(cfg(EdgeMode::Rising));
        c.start(0);
        let last = EdgeEvent {
            kind: R,
            timestamp_ns: u64::MAX - 10,
            line_seqno: 1,
            seqno: 1,
        };
        assert!(c.on_edge(&last).sample.is_some());
        assert_eq!(c.heartbeat_due_ns(), Some(u64::MAX));
        assert!(c.heartbeat(u64::MAX).is_some());
        assert_eq!(c.heartbeat_due_ns(), None);
        assert!(c.heartbeat(u64::MAX).is_none());
    }

    #[test]
    fn both_edges_count_direction_less_with_sector_speed() {
        let mut c = EdgeCounter::new(cfg(EdgeMode::Both));
        c.start(0);
        assert!((c.config().metres_per_edge() - 0.15).abs() < 1e-15);
        // Duty 0.3 at a steady 1.5 m/s: a sector (0.3 m) takes 200 ms; high 60 ms, low 140 ms.
        let times = [50.0, 110.0, 250.0, 310.0, 450.0, 510.0];
        let kinds = [R, F, R, F, R, F];
        let mut out = Vec::new();
        for (i, (&t, &k)) in times.iter().zip(&kinds).enumerate() {
            out.push(c.on_edge(&ev(k, t, i as u32 + 1)).sample.unwrap());
        }
        assert_eq!(out[0].event, WheelOdom::EVENT_RISING);
        assert!(out[0].flags & WheelOdom::FLAG_SPEED_UPPER_BOUND != 0);
        assert!(
            (out[0].speed_mps - 0.3 / 0.05).abs() < 1e-9,
            "first edge: sector / 50 ms"
        );
        assert_eq!(out[0].interval_ns, 50 * MS);
        assert_eq!(out[1].event, WheelOdom::EVENT_FALLING);
        assert_eq!(out[1].interval_ns, 60 * MS);
        // From the third edge on: two edges (one sector, 0.3 m) per 200 ms whatever the duty.
        for s in &out[2..] {
            assert!((s.speed_mps - 1.5).abs() < 1e-9, "{s:?}");
            assert_eq!((s.flags, s.interval_ns), (0, 200 * MS));
        }
        assert_eq!(out[5].edges_total, 6);
        assert!((out[5].distance_m - 0.9).abs() < 1e-12);
        assert_eq!(c.stats().kind_repeats, 0);
    }

    #[test]
    fn rising_mode_counts_one_edge_per_magnet() {
        let mut c = EdgeCounter::new(cfg(EdgeMode::Rising));
        c.start(0);
        let a = c.on_edge(&ev(R, 100.0, 1)).sample.unwrap();
        let b = c.on_edge(&ev(R, 400.0, 2)).sample.unwrap();
        assert!((a.metres_per_edge - 0.3).abs() < 1e-15);
        assert!((b.speed_mps - 1.0).abs() < 1e-12);
        assert_eq!(b.interval_ns, 300 * MS);
        assert!((b.distance_m - 0.6).abs() < 1e-12);
    }

    #[test]
    fn sequence_gaps_are_missed_edges_that_still_count() {
        let mut c = EdgeCounter::new(cfg(EdgeMode::Both));
        c.start(0);
        c.on_edge(&ev(R, 100.0, 1));
        c.on_edge(&ev(F, 200.0, 2));
        // Events 3..5 were dropped by the kernel.
        let out = c.on_edge(&ev(R, 600.0, 6));
        assert_eq!(out.missed, 3);
        let s = out.sample.unwrap();
        assert!(s.flags & WheelOdom::FLAG_AFTER_GAP != 0);
        assert_eq!((s.edges_total, s.missed_edges, s.line_seqno), (6, 3, 6));
        // Five edges (this one, three missed, the one before) = 0.75 m over the 500 ms since
        // the edge two samples back.
        assert!((s.speed_mps - 0.75 / 0.5).abs() < 1e-9, "{s:?}");
        assert_eq!(s.interval_ns, 500 * MS);
        // No kind check across a gap.
        assert_eq!(c.stats().kind_repeats, 0);
        // A first event that is not number 1: events before it were lost too.
        let mut c = EdgeCounter::new(cfg(EdgeMode::Rising));
        assert_eq!(c.on_edge(&ev(R, 10.0, 3)).missed, 2);
        assert_eq!(c.edges_total(), 3);
        // A jump backwards is a renumbering, not four billion lost edges.
        assert_eq!(c.on_edge(&ev(R, 20.0, 1)).missed, 0);
        assert_eq!(c.stats().seqno_discontinuities, 1);
    }

    #[test]
    fn software_debounce_drops_bounces() {
        let mut c = EdgeCounter::new(CounterConfig {
            sw_debounce_ns: MS,
            ..cfg(EdgeMode::Both)
        });
        c.start(0);
        let mut counted = 0;
        // A rising edge that bounces (falling 0.2 ms later, rising again 0.5 ms later), then a
        // clean falling edge.
        for (k, t, n) in [(R, 100.0, 1), (F, 100.2, 2), (R, 100.5, 3), (F, 160.0, 4)] {
            counted += c.on_edge(&ev(k, t, n)).sample.is_some() as u32;
        }
        assert_eq!(counted, 2);
        assert_eq!(c.stats().debounced, 2);
        assert_eq!(
            c.stats().missed,
            0,
            "bounces use sequence numbers but are not gaps"
        );
        assert_eq!(c.stats().kind_repeats, 0);
        assert_eq!(c.edges_total(), 2);

        // Without debounce the same burst counts 4 edges and the kinds still alternate.
        let mut c = EdgeCounter::new(cfg(EdgeMode::Both));
        for (k, t, n) in [(R, 100.0, 1), (F, 100.2, 2), (R, 100.5, 3), (F, 160.0, 4)] {
            c.on_edge(&ev(k, t, n));
        }
        assert_eq!(c.edges_total(), 4);
    }

    #[test]
    fn kernel_debounce_delay_is_taken_off_the_timestamp() {
        let mut c = EdgeCounter::new(CounterConfig {
            timestamp_offset_ns: 500_000,
            ..cfg(EdgeMode::Rising)
        });
        c.start(0);
        let s = c.on_edge(&ev(R, 100.5, 1)).sample.unwrap();
        assert_eq!(s.header.t_meas_ns, 100 * MS);
    }

    #[test]
    fn heartbeats_every_100_ms_without_an_edge_bound_the_speed() {
        let mut c = EdgeCounter::new(cfg(EdgeMode::Both));
        assert_eq!(c.heartbeat(10 * MS), None, "not started");
        c.start(1_000 * MS);
        assert_eq!(c.heartbeat_due_ns(), Some(1_100 * MS));
        assert_eq!(c.heartbeat(1_099 * MS), None);
        let h = c.heartbeat(1_250 * MS).unwrap();
        assert_eq!(h.event, WheelOdom::EVENT_HEARTBEAT);
        assert_eq!(h.flags, WheelOdom::FLAG_SPEED_UPPER_BOUND);
        assert_eq!(h.header.t_meas_ns, 1_100 * MS);
        // At most one sector (0.3 m) in 100 ms.
        assert!((h.speed_mps - 3.0).abs() < 1e-9);
        let h2 = c.heartbeat(1_250 * MS).unwrap();
        assert_eq!(h2.header.t_meas_ns, 1_200 * MS);
        assert!((h2.speed_mps - 1.5).abs() < 1e-9);
        assert_eq!(c.heartbeat(1_250 * MS), None);
        // An edge restarts the heartbeat grid.
        c.on_edge(&ev(R, 1_260.0, 1));
        assert_eq!(c.heartbeat_due_ns(), Some(1_360 * MS));
        let h3 = c.heartbeat(2_000 * MS).unwrap();
        assert_eq!(
            (h3.header.t_meas_ns, h3.edges_total, h3.line_seqno),
            (1_360 * MS, 1, 1)
        );
        assert_eq!(h3.interval_ns, 100 * MS);
        assert_eq!(c.stats().heartbeats, 3);
    }

    #[test]
    fn out_of_order_events_are_dropped_and_counted() {
        let mut c = EdgeCounter::new(cfg(EdgeMode::Both));
        c.on_edge(&ev(R, 100.0, 1));
        assert!(c.on_edge(&ev(F, 90.0, 2)).sample.is_none());
        assert_eq!(c.stats().time_backwards, 1);
        assert_eq!(c.edges_total(), 1);
    }
}
