//! Edge events of the Hall sensor's GPIO line: the [`EdgeEventSource`] trait, the `gpiocdev`
//! (GPIO uAPI v2) backend, and [`ScriptedEdges`], a time-driven source of given events (used by
//! the replay backend and as the fake in tests).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use agriloc_producer_runtime::{Due, ReplayClock};

/// Which transition an event reports (after the line's active-low setting).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EdgeKind {
    Rising,
    Falling,
}

/// One edge as the kernel reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EdgeEvent {
    pub kind: EdgeKind,
    /// Kernel timestamp (CLOCK_MONOTONIC ns). With kernel debounce it is taken when the
    /// debounce period expired, i.e. `debounce` after the last transition.
    pub timestamp_ns: u64,
    /// Position of this event among the line's events, from 1; 0 when the uAPI gives none (v1).
    /// A jump reveals events the kernel dropped (its buffer overflowed).
    pub line_seqno: u32,
    /// Position among all events of the request (one line per request here: equals
    /// `line_seqno`).
    pub seqno: u32,
}

/// Which edges the line reports (and the counter counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EdgeMode {
    /// Rising edges only: one per magnet.
    Rising,
    /// Both edges: two per magnet, double the resolution.
    #[default]
    Both,
}

impl EdgeMode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Rising => "rising",
            Self::Both => "both",
        }
    }
    pub(crate) fn parse(s: &str) -> Option<Self> {
        match s {
            "rising" => Some(Self::Rising),
            "both" => Some(Self::Both),
            _ => None,
        }
    }
    /// Edges per magnet.
    pub(crate) fn edges_per_magnet(self) -> u32 {
        match self {
            Self::Rising => 1,
            Self::Both => 2,
        }
    }
    pub(crate) fn reports(self, kind: EdgeKind) -> bool {
        self == Self::Both || kind == EdgeKind::Rising
    }
}

/// A failed wait or read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EdgeError {
    pub message: String,
}

impl core::fmt::Display for EdgeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.message)
    }
}

/// A source of edge events.
pub trait EdgeEventSource {
    /// Time-driven sources (simulator, replay): when the next event becomes available (absolute
    /// CLOCK_MONOTONIC ns). `None`: I/O-driven, [`EdgeEventSource::next_edge`] blocks instead.
    fn next_due_ns(&self) -> Option<u64>;

    /// The next event available by `now_ns`. An I/O-driven source waits up to `timeout_ns` for
    /// one (a bounded blocking wait); a time-driven one never blocks. `Ok(None)`: none yet.
    fn next_edge(&mut self, now_ns: u64, timeout_ns: u64) -> Result<Option<EdgeEvent>, EdgeError>;

    /// The line is requested at the first poll (`now_ns`). Returns the time from which edges
    /// are watched (the start of the heartbeat clock): `now_ns`, or for a replay the recorded
    /// start mapped onto the replay clock.
    fn request(&mut self, now_ns: u64) -> u64 {
        now_ns
    }

    /// A replay has nothing more to deliver.
    fn finished(&self) -> bool {
        false
    }

    /// Backend counters for the health report.
    fn report(&self, _health: &mut shm_types::Health) {}
}

// ---------------------------------------------------------------------------------------------
// gpiocdev (uAPI v2)
// ---------------------------------------------------------------------------------------------

/// The line to watch: by name (`gpio-line-names` in the device tree, e.g. `GPIO17` on a Pi) or
/// by offset on the chip.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LineSelector {
    Name(String),
    Offset(u32),
}

/// Line bias.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BiasSetting {
    /// Leave as configured by the firmware / device tree.
    #[default]
    AsIs,
    /// Open-collector Hall sensors (A3144, US1881) need a pull-up.
    PullUp,
    PullDown,
    Disabled,
}

/// How to request the line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct GpioConfig {
    /// `gpiochip0` or `/dev/gpiochip0`; with a line name it may be left out (all chips are
    /// searched).
    pub chip: Option<String>,
    pub line: LineSelector,
    pub edges: EdgeMode,
    /// Kernel debounce period (µs); 0 = off.
    pub debounce_us: u32,
    /// Kernel event buffer (events); the kernel drops the oldest when it is full.
    pub event_buffer_size: u32,
    pub bias: BiasSetting,
    /// Report edges of the inverted signal (an open-collector sensor pulls low at a magnet).
    pub active_low: bool,
}

/// Chips on this machine, for error messages.
fn chip_list() -> String {
    match gpiocdev::chip::chips() {
        Ok(c) if !c.is_empty() => c
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        _ => "none: no /dev/gpiochip* on this machine".into(),
    }
}

fn chip_path(chip: &str) -> PathBuf {
    if chip.starts_with('/') {
        PathBuf::from(chip)
    } else {
        Path::new("/dev").join(chip)
    }
}

/// The Hall line requested through the GPIO character device (uAPI v2).
pub(crate) struct GpioCdevEdges {
    req: gpiocdev::Request,
    describe: String,
    kernel_debounce_us: u32,
}

impl GpioCdevEdges {
    /// Requests the line for edge events. Debounce is asked of the kernel; if the request fails
    /// with it (kernel before 5.10), it is made without, and [`Self::kernel_debounce_us`] is 0
    /// so the caller debounces in software.
    pub(crate) fn open(cfg: &GpioConfig) -> Result<Self, String> {
        let (chip, offset) = match (&cfg.chip, &cfg.line) {
            (Some(chip), line) => {
                let path = chip_path(chip);
                if !path.exists() {
                    return Err(format!(
                        "GPIO chip {} not found (chips: {})",
                        path.display(),
                        chip_list()
                    ));
                }
                let offset = match line {
                    LineSelector::Offset(o) => *o,
                    LineSelector::Name(name) => {
                        let c = gpiocdev::Chip::from_path(&path)
                            .map_err(|e| format!("cannot open {}: {e}", path.display()))?;
                        c.find_line_info(name)
                            .ok_or_else(|| {
                                format!("GPIO chip {} has no line named {name:?}", path.display())
                            })?
                            .offset
                    }
                };
                (path, offset)
            }
            (None, LineSelector::Name(name)) => {
                let found = gpiocdev::find_named_line(name).ok_or_else(|| {
                    format!(
                        "no GPIO line named {name:?} on any chip (chips: {})",
                        chip_list()
                    )
                })?;
                (found.chip, found.info.offset)
            }
            (None, LineSelector::Offset(o)) => {
                let path = chip_path("gpiochip0");
                if !path.exists() {
                    return Err(format!(
                        "GPIO chip {} not found (chips: {}); give chip=…",
                        path.display(),
                        chip_list()
                    ));
                }
                (path, *o)
            }
        };
        let build = |debounce_us: u32| {
            let mut b = gpiocdev::Request::builder();
            b.on_chip(&chip)
                .with_consumer("agriloc-odometer")
                .with_line(offset)
                .as_input()
                .with_edge_detection(match cfg.edges {
                    EdgeMode::Rising => gpiocdev::line::EdgeDetection::RisingEdge,
                    EdgeMode::Both => gpiocdev::line::EdgeDetection::BothEdges,
                })
                .with_event_clock(gpiocdev::line::EventClock::Monotonic)
                .with_kernel_event_buffer_size(cfg.event_buffer_size);
            match cfg.bias {
                BiasSetting::AsIs => {}
                BiasSetting::PullUp => {
                    b.with_bias(gpiocdev::line::Bias::PullUp);
                }
                BiasSetting::PullDown => {
                    b.with_bias(gpiocdev::line::Bias::PullDown);
                }
                BiasSetting::Disabled => {
                    b.with_bias(gpiocdev::line::Bias::Disabled);
                }
            }
            if cfg.active_low {
                b.as_active_low();
            }
            if debounce_us > 0 {
                b.with_debounce_period(Duration::from_micros(debounce_us as u64));
            }
            b.request()
        };
        let describe = format!("{}:{offset}", chip.display());
        let (req, kernel_debounce_us) = match build(cfg.debounce_us) {
            Ok(r) => (r, cfg.debounce_us),
            Err(first) if cfg.debounce_us > 0 => match build(0) {
                Ok(r) => (r, 0),
                Err(_) => return Err(format!("cannot request GPIO line {describe}: {first}")),
            },
            Err(e) => return Err(format!("cannot request GPIO line {describe}: {e}")),
        };
        Ok(Self {
            req,
            describe,
            kernel_debounce_us,
        })
    }

    /// `chip:offset` of the requested line.
    pub(crate) fn describe(&self) -> &str {
        &self.describe
    }

    /// The debounce the kernel applies (0 if it refused it).
    pub(crate) fn kernel_debounce_us(&self) -> u32 {
        self.kernel_debounce_us
    }
}

impl EdgeEventSource for GpioCdevEdges {
    fn next_due_ns(&self) -> Option<u64> {
        None
    }

    fn next_edge(&mut self, _now_ns: u64, timeout_ns: u64) -> Result<Option<EdgeEvent>, EdgeError> {
        let err = |e: gpiocdev::Error| EdgeError {
            message: format!("GPIO line {}: {e}", self.describe),
        };
        let ready = if timeout_ns == 0 {
            self.req.has_edge_event().map_err(err)?
        } else {
            self.req
                .wait_edge_event(Duration::from_nanos(timeout_ns))
                .map_err(err)?
        };
        if !ready {
            return Ok(None);
        }
        let ev = self.req.read_edge_event().map_err(err)?;
        Ok(Some(EdgeEvent {
            kind: match ev.kind {
                gpiocdev::line::EdgeKind::Rising => EdgeKind::Rising,
                gpiocdev::line::EdgeKind::Falling => EdgeKind::Falling,
            },
            timestamp_ns: ev.timestamp_ns,
            line_seqno: ev.line_seqno,
            seqno: ev.seqno,
        }))
    }
}

// ---------------------------------------------------------------------------------------------
// Scripted events (replay, tests)
// ---------------------------------------------------------------------------------------------

/// A time-driven source of given events, on a [`ReplayClock`]: by default at their own
/// timestamps; a replay gives it the shared clock (the recording's t0 at the pipeline's).
#[derive(Debug, Clone)]
pub(crate) struct ScriptedEdges {
    events: VecDeque<EdgeEvent>,
    /// When the recording requested the line (recorded clock).
    origin_ns: Option<u64>,
    clock: ReplayClock,
    /// Sequence number of the last event skipped before the replay joined: later ones are
    /// numbered from it, so skipped edges are not counted as missed ones.
    seq_base: u32,
    requested: bool,
    /// A replay (its clock goes into health).
    replay: bool,
}

impl ScriptedEdges {
    /// Events in delivery order, delivered at their own timestamps.
    pub(crate) fn new(events: impl IntoIterator<Item = EdgeEvent>) -> Self {
        Self {
            events: events.into_iter().collect(),
            origin_ns: None,
            clock: ReplayClock::new(0, false, 0, false),
            seq_base: 0,
            requested: false,
            replay: false,
        }
    }

    /// Events with consecutive sequence numbers from 1.
    #[cfg(test)]
    pub(crate) fn from_edges(edges: impl IntoIterator<Item = (u64, EdgeKind)>) -> Self {
        Self::new(
            edges
                .into_iter()
                .zip(1u32..)
                .map(|((t, kind), n)| EdgeEvent {
                    kind,
                    timestamp_ns: t,
                    line_seqno: n,
                    seqno: n,
                }),
        )
    }

    /// The time the recording started (the line was requested).
    pub(crate) fn with_origin(mut self, origin_ns: u64) -> Self {
        self.origin_ns = Some(origin_ns);
        self
    }

    /// Plays the events on `clock`.
    pub(crate) fn with_clock(mut self, clock: ReplayClock) -> Self {
        self.clock = clock;
        self.replay = true;
        self
    }

    pub(crate) fn clock(&self) -> &ReplayClock {
        &self.clock
    }

    fn origin(&self) -> Option<u64> {
        self.origin_ns
            .or_else(|| self.events.front().map(|e| e.timestamp_ns))
    }
}

impl EdgeEventSource for ScriptedEdges {
    fn next_due_ns(&self) -> Option<u64> {
        let t = if self.requested {
            self.events.front().map(|e| e.timestamp_ns)
        } else {
            self.origin()
        };
        Some(t.map_or(u64::MAX, |t| self.clock.live_ns(t)))
    }

    fn request(&mut self, now_ns: u64) -> u64 {
        self.requested = true;
        self.origin().map_or(now_ns, |o| self.clock.live_ns(o))
    }

    fn next_edge(&mut self, now_ns: u64, _timeout_ns: u64) -> Result<Option<EdgeEvent>, EdgeError> {
        self.requested = true;
        while let Some(e) = self.events.front() {
            match self.clock.due(e.timestamp_ns, now_ns) {
                Due::Later => break,
                Due::Skip => {
                    self.seq_base = e.line_seqno;
                    self.events.pop_front();
                }
                Due::Now(t) => {
                    let mut e = *e;
                    e.timestamp_ns = t;
                    e.line_seqno = e.line_seqno.wrapping_sub(self.seq_base);
                    e.seqno = e.seqno.wrapping_sub(self.seq_base);
                    self.events.pop_front();
                    return Ok(Some(e));
                }
            }
        }
        // Caught up with the clock: from here on nothing is skipped.
        self.clock.polled();
        Ok(None)
    }

    fn finished(&self) -> bool {
        self.events.is_empty()
    }

    fn report(&self, health: &mut shm_types::Health) {
        if self.replay {
            self.clock.report(health);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scripted_events_come_at_their_time_or_on_the_replay_clock() {
        let mut s = ScriptedEdges::from_edges([(100, EdgeKind::Rising), (250, EdgeKind::Falling)]);
        assert_eq!(s.next_due_ns(), Some(100));
        assert_eq!(s.next_edge(99, 0), Ok(None));
        let e = s.next_edge(100, 0).unwrap().unwrap();
        assert_eq!(
            (e.kind, e.timestamp_ns, e.line_seqno),
            (EdgeKind::Rising, 100, 1)
        );
        assert_eq!(s.next_due_ns(), Some(250));
        assert_eq!(s.next_edge(300, 0).unwrap().unwrap().line_seqno, 2);
        assert!(s.finished());

        // The recording's t0 (40) at the live t0 (10 000).
        let mut r = ScriptedEdges::from_edges([(100, EdgeKind::Rising), (250, EdgeKind::Falling)])
            .with_origin(60)
            .with_clock(ReplayClock::new(40, true, 10_000, true));
        assert_eq!(
            r.next_due_ns(),
            Some(10_020),
            "first poll at the recorded start"
        );
        assert_eq!(r.request(10_020), 10_020);
        assert_eq!(r.next_due_ns(), Some(10_060));
        assert_eq!(
            r.next_edge(10_060, 0).unwrap().unwrap().timestamp_ns,
            10_060
        );
        assert_eq!(r.next_due_ns(), Some(10_210));
        let mut p = ScriptedEdges::from_edges([(100, EdgeKind::Rising)]).with_origin(60);
        assert_eq!(
            p.next_due_ns(),
            Some(60),
            "first poll at the recorded start"
        );
        assert_eq!(p.request(5_000), 60);

        // Joined 1 s late: the old edges are skipped, the rest numbered on from them.
        let ms = 1_000_000;
        let mut j = ScriptedEdges::from_edges((0..20).map(|k| (k * 100 * ms, EdgeKind::Rising)))
            .with_clock(ReplayClock::new(0, true, 0, true));
        let e = j.next_edge(1_050 * ms, 0).unwrap().unwrap();
        assert_eq!((e.timestamp_ns, e.line_seqno), (900 * ms, 1));
        assert_eq!(j.clock().skipped_before_start(), 9);
    }

    #[test]
    fn a_missing_chip_is_a_clear_one_line_error() {
        for cfg in [
            GpioConfig {
                chip: Some("gpiochip-agriloc-none".into()),
                line: LineSelector::Offset(17),
                edges: EdgeMode::Both,
                debounce_us: 500,
                event_buffer_size: 64,
                bias: BiasSetting::PullUp,
                active_low: false,
            },
            GpioConfig {
                chip: None,
                line: LineSelector::Name("agriloc-no-such-line-7f3a".into()),
                edges: EdgeMode::Rising,
                debounce_us: 0,
                event_buffer_size: 16,
                bias: BiasSetting::AsIs,
                active_low: true,
            },
        ] {
            let Err(e) = GpioCdevEdges::open(&cfg) else {
                panic!("requested a line that does not exist: {cfg:?}");
            };
            assert!(!e.contains('\n'), "{e}");
            assert!(
                e.contains("/dev/gpiochip-agriloc-none not found")
                    || e.contains("no GPIO line named \"agriloc-no-such-line-7f3a\""),
                "{e}"
            );
        }
    }
}
