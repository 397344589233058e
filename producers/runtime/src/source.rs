//! The one abstraction every backend of every sensor implements.

use core::fmt;

use shm_types::{Health, Message};

/// A sensor backend together with its decoder: turns bytes from a bus, a device model or a
/// capture file into samples.
///
/// Two kinds exist:
/// * **time-driven** (I2C polling, sim models, replays): [`SensorSource::next_due_ns`] returns
///   the absolute CLOCK_MONOTONIC time of the next poll, and the loop sleeps until then;
/// * **I/O-driven** (a serial port, GPIO edge events): it returns `None` and
///   [`SensorSource::poll`] blocks on the device for a bounded time (≤ 100 ms, so that a stop
///   request is noticed).
///
/// The same source runs in the producer process (real clock) and in offline tools such as the
/// accuracy benchmark (virtual clock): it never reads the clock itself, it is told `now_ns`.
pub trait SensorSource {
    type Sample: Message;

    /// When the next poll is due, or `None` for an I/O-driven source.
    fn next_due_ns(&self) -> Option<u64>;

    /// Does one unit of work at `now_ns` and hands every finished sample to `emit`.
    ///
    /// Bad input is not an error here: a corrupt frame is skipped and counted, a NACK retried
    /// and counted. An `Err` means the poll as a whole failed (device gone, read error); the loop
    /// counts it and continues unless [`SourceError::fatal`] is set.
    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(Self::Sample)) -> Result<(), SourceError>;

    /// Writes the source's counters (frames, decode errors, bus retries, gaps, …) into the
    /// health report (`Health::set_counter`), and optionally a status line. The loop has set
    /// the state from the poll results just before; a source whose device is absent although
    /// its polls succeed (waiting to reopen it) sets `STATE_DEGRADED` here.
    fn report(&self, health: &mut Health);

    /// True when a replay has nothing more to play (the producer then exits cleanly).
    fn finished(&self) -> bool {
        false
    }

    /// Called once, before the first poll, with the current time. A simulated source started
    /// after scenario time 0 (a restart) continues at `now_ns` as if it had never stopped —
    /// same grid, same noise — instead of emitting every sample since t0 as a stale burst.
    fn resume_at(&mut self, _now_ns: u64) {}
}

/// A failed poll.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceError {
    /// Stop the producer (e.g. the device cannot be opened at all, or a wrong chip answers).
    pub fatal: bool,
    pub message: String,
}

impl SourceError {
    pub fn transient(message: impl Into<String>) -> Self {
        Self {
            fatal: false,
            message: message.into(),
        }
    }
    pub fn fatal(message: impl Into<String>) -> Self {
        Self {
            fatal: true,
            message: message.into(),
        }
    }
}

impl fmt::Display for SourceError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for SourceError {}
