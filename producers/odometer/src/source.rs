//! The odometer producer's [`SensorSource`]: edge events (GPIO line, simulated Hall sensor, or
//! capture) → [`EdgeCounter`] → [`WheelOdom`] samples, with heartbeats, capture and health.
//!
//! Capture format (`agriloc-capture v1 odometer`): one line per event the kernel delivered,
//! `<kernel timestamp ns> rising|falling`, before any software debounce; edges the kernel
//! dropped (sequence gaps) are recorded as a comment line `# missed <n>` before the next event,
//! so a replay reproduces the same sequence numbers, distances and samples. Header keys:
//! `magnets_per_turn`, `wheel_circumference_m`, `edges` (rising|both), `debounce_us` (what the
//! kernel applied), `sw_debounce_us`, `heartbeat_ms`, `t_start_ns` (when the line was
//! requested), plus informative `backend` and `line`.

use std::path::Path;

use agriloc_producer_runtime::capture::{
    CaptureError, CaptureEvent, CaptureHeader, CaptureSensor, CaptureWriter, SegmentError,
    create_capture_file, read_capture,
};
use agriloc_producer_runtime::{ReplayClock, SensorSource, SourceError};
use shm_types::{Backend, Health, WheelOdom};

use crate::counter::EdgeCounter;
use crate::edges::{EdgeEvent, EdgeEventSource, EdgeKind, ScriptedEdges};

/// Longest an I/O-driven poll blocks (so that a stop request is seen).
const MAX_WAIT_NS: u64 = 100_000_000;
/// A heartbeat is published this long after it is due when edges arrive over I/O: an edge
/// just before it may still be on its way from the kernel.
pub(crate) const IO_HEARTBEAT_GUARD_NS: u64 = 5_000_000;
/// Most events handled in one poll.
const MAX_EVENTS_PER_POLL: usize = 256;
/// After this many failed waits in a row the line is considered gone.
const MAX_CONSECUTIVE_ERRORS: u32 = 50;

/// Writes an odometer capture: edges and gap lines through the shared [`CaptureWriter`]. The
/// file is created at once (a bad path fails at start-up) as the next free segment of `path`
/// (an existing capture is never touched: [`create_capture_file`]); the header is written when
/// the line is requested, with its start time.
pub(crate) struct EdgeCapture {
    file: Option<std::fs::File>,
    header: CaptureHeader,
    writer: Option<CaptureWriter>,
}

impl EdgeCapture {
    pub(crate) fn create(path: &Path, header: CaptureHeader) -> Result<Self, SegmentError> {
        let seg = create_capture_file(path)?;
        Ok(Self {
            file: Some(seg.file),
            header,
            writer: None,
        })
    }

    /// Writes the header with the time the line was requested.
    pub(crate) fn begin(&mut self, t_start_ns: u64) -> std::io::Result<()> {
        if let Some(file) = self.file.take() {
            let header = self.header.clone().with("t_start_ns", t_start_ns);
            self.writer = Some(CaptureWriter::new(Box::new(file), &header)?);
        }
        Ok(())
    }

    fn writer(&mut self) -> std::io::Result<&mut CaptureWriter> {
        self.writer
            .as_mut()
            .ok_or_else(|| std::io::Error::other("capture written before its header"))
    }

    pub(crate) fn edge(&mut self, t_ns: u64, kind: EdgeKind) -> std::io::Result<()> {
        self.writer()?.edge(t_ns, kind == EdgeKind::Rising, None)
    }

    pub(crate) fn missed(&mut self, n: u32) -> std::io::Result<()> {
        self.writer()?.missed(n)
    }
}

/// A loaded odometer capture.
pub(crate) struct LoadedCapture {
    pub header: CaptureHeader,
    /// Events with the kernel sequence numbers reconstructed (gaps included).
    pub events: Vec<EdgeEvent>,
    /// Lines that were not an edge (skipped).
    pub bad_records: u64,
    /// A last line cut off by power loss (skipped).
    pub truncated_lines: u64,
}

/// Reads an odometer capture; `# missed <n>` lines advance the sequence numbers.
pub(crate) fn load_capture(path: &Path) -> Result<LoadedCapture, CaptureError> {
    let cap = read_capture(path)?;
    cap.header.expect_sensor(CaptureSensor::Odometer)?;
    let mut events = Vec::with_capacity(cap.records.len());
    let mut seq = 0u32;
    let mut bad = 0;
    for r in &cap.records {
        match r.event {
            CaptureEvent::Edge { rising } => {
                seq = seq.wrapping_add(1);
                events.push(EdgeEvent {
                    kind: if rising {
                        EdgeKind::Rising
                    } else {
                        EdgeKind::Falling
                    },
                    timestamp_ns: r.t_ns,
                    line_seqno: seq,
                    seqno: seq,
                });
            }
            CaptureEvent::Missed(n) => seq = seq.wrapping_add(n),
            CaptureEvent::Bytes(_) => bad += 1,
        }
    }
    Ok(LoadedCapture {
        header: cap.header,
        events,
        bad_records: bad,
        truncated_lines: cap.truncated_lines,
    })
}

/// Counters of the source itself.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct SourceCounters {
    pub samples: u64,
    pub wait_errors: u64,
    pub capture_lines: u64,
    pub capture_errors: u64,
}

/// The odometer source.
pub struct OdomSource<E: EdgeEventSource> {
    edges: E,
    counter: EdgeCounter,
    backend: Backend,
    capture: Option<EdgeCapture>,
    started: bool,
    consecutive_errors: u32,
    counters: SourceCounters,
    capture_error: Option<String>,
    describe: String,
    kernel_debounce_us: u32,
    bad_records: u64,
    truncated_lines: u64,
}

impl<E: EdgeEventSource> OdomSource<E> {
    pub(crate) fn new(
        edges: E,
        counter: EdgeCounter,
        backend: Backend,
        kernel_debounce_us: u32,
        describe: impl Into<String>,
    ) -> Self {
        Self {
            edges,
            counter,
            backend,
            capture: None,
            started: false,
            consecutive_errors: 0,
            counters: SourceCounters::default(),
            capture_error: None,
            describe: describe.into(),
            kernel_debounce_us,
            bad_records: 0,
            truncated_lines: 0,
        }
    }

    pub(crate) fn with_capture(mut self, capture: EdgeCapture) -> Self {
        self.capture = Some(capture);
        self
    }

    /// What a replay's load skipped: lines that were not edges, a cut-off last line.
    pub(crate) fn with_bad_records(mut self, n: u64, truncated_lines: u64) -> Self {
        self.bad_records = n;
        self.truncated_lines = truncated_lines;
        self
    }

    #[cfg(test)]
    pub(crate) fn counter(&self) -> &EdgeCounter {
        &self.counter
    }

    fn capture_result(&mut self, r: std::io::Result<()>) {
        match r {
            Ok(()) => self.counters.capture_lines += 1,
            Err(e) => {
                self.counters.capture_errors += 1;
                if self.capture_error.is_none() {
                    self.capture_error = Some(format!("capture write failed: {e}"));
                }
            }
        }
    }

    fn stamp(&mut self, mut s: WheelOdom, emit: &mut dyn FnMut(WheelOdom)) {
        s.header.backend = self.backend as u8;
        self.counters.samples += 1;
        emit(s);
    }
}

impl<E: EdgeEventSource> SensorSource for OdomSource<E> {
    type Sample = WheelOdom;

    fn next_due_ns(&self) -> Option<u64> {
        let edge = self.edges.next_due_ns()?;
        if !self.started {
            return Some(edge);
        }
        // A heartbeat waits out the kernel's debounce delay: an edge just before it may still
        // be reported.
        let guard = self.counter.config().timestamp_offset_ns;
        Some(match self.counter.heartbeat_due_ns() {
            Some(h) => h.saturating_add(guard).min(edge),
            None => edge,
        })
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(WheelOdom)) -> Result<(), SourceError> {
        if !self.started {
            let origin = self.edges.request(now_ns);
            self.counter.start(origin);
            self.started = true;
            if let Some(c) = self.capture.as_mut() {
                let r = c.begin(origin);
                if let Err(e) = r {
                    self.counters.capture_errors += 1;
                    self.capture_error = Some(format!("capture header write failed: {e}"));
                }
            }
        }
        let io_driven = self.edges.next_due_ns().is_none();
        let guard = self.counter.config().timestamp_offset_ns
            + if io_driven { IO_HEARTBEAT_GUARD_NS } else { 0 };
        for n in 0..MAX_EVENTS_PER_POLL {
            let timeout = if io_driven && n == 0 {
                // Wake for the next heartbeat, at the latest after MAX_WAIT_NS.
                self.counter
                    .heartbeat_due_ns()
                    .map_or(MAX_WAIT_NS, |h| {
                        h.saturating_add(guard).saturating_sub(now_ns)
                    })
                    .min(MAX_WAIT_NS)
            } else {
                0
            };
            let ev = match self.edges.next_edge(now_ns, timeout) {
                Ok(Some(ev)) => ev,
                Ok(None) => break,
                Err(e) => {
                    self.counters.wait_errors += 1;
                    self.consecutive_errors += 1;
                    let msg = format!("odometer {}: {e}", self.describe);
                    return Err(if self.consecutive_errors >= MAX_CONSECUTIVE_ERRORS {
                        SourceError::fatal(format!(
                            "{msg} ({MAX_CONSECUTIVE_ERRORS} times in a row)"
                        ))
                    } else {
                        SourceError::transient(msg)
                    });
                }
            };
            self.consecutive_errors = 0;
            // Heartbeats due before this edge come first.
            let t_edge = self.counter.edge_time_ns(&ev);
            while let Some(h) = self.counter.heartbeat_due_ns().filter(|&h| h < t_edge) {
                if let Some(s) = self.counter.heartbeat(h) {
                    self.stamp(s, emit);
                }
            }
            let out = self.counter.on_edge(&ev);
            if self.capture.is_some() {
                if out.missed > 0 {
                    let r = self
                        .capture
                        .as_mut()
                        .map_or(Ok(()), |c| c.missed(out.missed));
                    self.capture_result(r);
                }
                let r = self
                    .capture
                    .as_mut()
                    .map_or(Ok(()), |c| c.edge(ev.timestamp_ns, ev.kind));
                self.capture_result(r);
            }
            if let Some(s) = out.sample {
                self.stamp(s, emit);
            }
        }
        while let Some(s) = self.counter.heartbeat(now_ns.saturating_sub(guard)) {
            self.stamp(s, emit);
        }
        Ok(())
    }

    fn report(&self, health: &mut Health) {
        let c = self.counter.stats();
        for (name, v) in [
            ("samples", self.counters.samples as i64),
            ("edges", self.counter.edges_total() as i64),
            ("edges_rising", c.rising as i64),
            ("edges_falling", c.falling as i64),
            ("missed_edges", c.missed as i64),
            ("debounced", c.debounced as i64),
            ("kind_repeats", c.kind_repeats as i64),
            ("time_backwards", c.time_backwards as i64),
            ("seqno_discontinuities", c.seqno_discontinuities as i64),
            ("heartbeats", c.heartbeats as i64),
            ("wait_errors", self.counters.wait_errors as i64),
            ("capture_lines", self.counters.capture_lines as i64),
            ("capture_errors", self.counters.capture_errors as i64),
            ("replay_bad_records", self.bad_records as i64),
            ("replay_truncated_lines", self.truncated_lines as i64),
            ("kernel_debounce_us", self.kernel_debounce_us as i64),
            (
                "sw_debounce_us",
                (self.counter.config().sw_debounce_ns / 1000) as i64,
            ),
            (
                "distance_mm",
                (self.counter.distance_m() * 1000.0).round() as i64,
            ),
        ] {
            health.set_counter(name, v);
        }
        self.edges.report(health);
        let current = health.message();
        if !(current.is_empty() || current.starts_with("status: ")) {
            return; // keep the last error the producer loop put there
        }
        let mut msg = format!(
            "status: {}: {:.2} m, {} edges, {} missed",
            self.describe,
            self.counter.distance_m(),
            self.counter.edges_total(),
            c.missed
        );
        if let Some(e) = &self.capture_error {
            msg.push_str("; ");
            msg.push_str(e);
        }
        health.set_message(&msg);
    }

    fn finished(&self) -> bool {
        self.edges.finished()
    }
}

/// The replay's edge source from a loaded capture, on the shared replay clock (the recording's
/// t0 at `live_t0_ns`; with `restamp = false` at the recorded times).
pub(crate) fn scripted_from(
    cap: &LoadedCapture,
    restamp: bool,
    live_t0_ns: u64,
) -> Result<ScriptedEdges, CaptureError> {
    let origin = cap.header.get::<u64>("t_start_ns")?;
    let first = origin.or_else(|| cap.events.first().map(|e| e.timestamp_ns));
    let (t0_rec, in_header) = cap.header.recorded_t0(first)?;
    let mut s = ScriptedEdges::new(cap.events.iter().copied())
        .with_clock(ReplayClock::new(t0_rec, in_header, live_t0_ns, restamp));
    if let Some(t) = origin {
        s = s.with_origin(t);
    }
    Ok(s)
}
