//! The flow producer's [`SensorSource`]: integral frames from a bus (the real one or the
//! simulated device) or a capture file, through the plausibility checks and the decoder, into
//! [`FlowSample`]s.
//!
//! Time-driven at the read rate; the source never reads a clock: reads are stamped with the
//! `now_ns` it is polled at, and `t_meas = t_read − T/2`.

use std::path::Path;

use embedded_hal::i2c::I2c;

use agriloc_producer_runtime::SensorSource;
use agriloc_producer_runtime::capture::{
    CaptureError, CaptureEvent, CaptureHeader, CaptureSensor, CaptureWriter, read_capture,
};
use agriloc_producer_runtime::replay_clock::live_t0_ns;
use agriloc_producer_runtime::{ReplayClock, ReplayRecords, SourceError};
use shm_types::{Backend, FlowSample, Health};

use crate::driver::Px4Flow;
use crate::frame::{Corruption, FrameCheck, IntegralFrame};
use crate::registers::INTEGRAL_FRAME_SIZE;
use crate::velocity::FlowDecoder;

/// A raw 28-byte integral frame.
pub(crate) type RawFrame = [u8; INTEGRAL_FRAME_SIZE];

/// Where integral frames come from.
pub trait FrameInput {
    /// Absolute time of the next read.
    fn next_due_ns(&self) -> u64;
    /// Does the reads due at `now_ns`, handing each frame with its read time to `frame`.
    fn read(
        &mut self,
        now_ns: u64,
        frame: &mut dyn FnMut(u64, &RawFrame),
    ) -> Result<(), SourceError>;
    /// Backend-specific counters.
    fn report(&self, health: &mut Health);
    fn finished(&self) -> bool {
        false
    }
}

/// A fixed-rate read schedule. With an anchor (simulation: scenario time 0) the reads sit on
/// the grid `anchor + k·period`; without one the grid starts at the first read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Pacer {
    period_ns: u64,
    anchor_ns: Option<u64>,
    next_due_ns: u64,
    started: bool,
    /// Whole periods skipped because a read came too late.
    pub skipped: u64,
}

impl Pacer {
    pub(crate) fn new(period_ns: u64, anchor_ns: Option<u64>) -> Self {
        Self {
            period_ns: period_ns.max(1),
            anchor_ns,
            next_due_ns: anchor_ns.unwrap_or(0),
            started: false,
            skipped: 0,
        }
    }

    pub(crate) fn due(&self) -> u64 {
        self.next_due_ns
    }

    /// Schedules the read after one done at `now_ns`.
    pub(crate) fn advance(&mut self, now_ns: u64) {
        let p = self.period_ns;
        let mut next = if self.started {
            self.next_due_ns + p
        } else {
            self.started = true;
            match self.anchor_ns {
                Some(a) if now_ns >= a => a + ((now_ns - a) / p + 1) * p,
                Some(a) => a,
                None => now_ns + p,
            }
        };
        if next <= now_ns {
            // More than a period late: skip the missed slots instead of bursting.
            let behind = (now_ns - next) / p + 1;
            self.skipped += behind;
            next += behind * p;
        }
        self.next_due_ns = next;
    }
}

/// Frames read over I2C through the driver (the real bus, or the simulated device).
pub struct I2cInput<I2C> {
    driver: Px4Flow<I2C>,
    pacer: Pacer,
    describe: String,
}

impl<I2C: I2c> I2cInput<I2C> {
    pub(crate) fn new(driver: Px4Flow<I2C>, pacer: Pacer, describe: impl Into<String>) -> Self {
        Self {
            driver,
            pacer,
            describe: describe.into(),
        }
    }
    #[cfg(test)]
    pub(crate) fn driver(&self) -> &Px4Flow<I2C> {
        &self.driver
    }
}

impl<I2C: I2c> FrameInput for I2cInput<I2C> {
    fn next_due_ns(&self) -> u64 {
        self.pacer.due()
    }

    fn read(
        &mut self,
        now_ns: u64,
        frame: &mut dyn FnMut(u64, &RawFrame),
    ) -> Result<(), SourceError> {
        let result = self.driver.read_integral_raw();
        self.pacer.advance(now_ns);
        match result {
            Ok(raw) => {
                frame(now_ns, &raw);
                Ok(())
            }
            Err(e) => Err(SourceError::transient(format!(
                "{}: read failed: {e}",
                self.describe
            ))),
        }
    }

    fn report(&self, health: &mut Health) {
        let s = self.driver.stats();
        for (name, v) in [
            ("bus_reads", s.reads),
            ("bus_errors", s.errors),
            ("bus_retries", s.retries),
            ("bus_failed_reads", s.failed_reads),
            ("bus_nack_address", s.nack_address),
            ("bus_nack_data", s.nack_data + s.nack_unknown),
            ("bus_arbitration_loss", s.arbitration_loss),
            ("bus_error_other", s.bus_error + s.overrun + s.other),
            ("skipped_reads", self.pacer.skipped),
        ] {
            health.set_counter(name, v as i64);
        }
    }
}

/// Frames played back from an `agriloc-capture v1` file, on the shared replay clock.
pub(crate) struct ReplayInput {
    records: ReplayRecords<(u64, RawFrame)>,
    clock: ReplayClock,
    /// Lines that were not a 28-byte integral frame (skipped).
    pub bad_records: u64,
    /// A last line cut off by power loss (skipped).
    pub truncated_lines: u64,
}

impl ReplayInput {
    /// Loads a capture (parsed before `t0`); returns it with its header. The recording's t0
    /// plays at `live_t0_ns` (the pipeline's, else shortly after the parse), or with
    /// `restamp = false` every frame at its recorded time.
    pub(crate) fn load(
        path: &Path,
        restamp: bool,
        pipeline_t0_ns: Option<u64>,
    ) -> Result<(Self, CaptureHeader), CaptureError> {
        let cap = read_capture(path)?;
        cap.header.expect_sensor(CaptureSensor::Px4flow)?;
        let mut frames = Vec::with_capacity(cap.records.len());
        let mut bad = 0;
        for r in cap.records {
            match r.event {
                CaptureEvent::Bytes(b) if b.len() == INTEGRAL_FRAME_SIZE => {
                    let mut raw = [0u8; INTEGRAL_FRAME_SIZE];
                    raw.copy_from_slice(&b);
                    frames.push((r.t_ns, raw));
                }
                _ => bad += 1,
            }
        }
        let (t0_rec, in_header) = cap.header.recorded_t0(frames.first().map(|f| f.0))?;
        let clock = ReplayClock::new(t0_rec, in_header, live_t0_ns(pipeline_t0_ns), restamp);
        let mut input = Self::from_records(frames, clock, bad);
        input.truncated_lines = cap.truncated_lines;
        Ok((input, cap.header))
    }

    pub(crate) fn from_records(
        records: Vec<(u64, RawFrame)>,
        clock: ReplayClock,
        bad_records: u64,
    ) -> Self {
        Self {
            records: ReplayRecords::new(records, |r| r.0),
            clock,
            bad_records,
            truncated_lines: 0,
        }
    }

    pub(crate) fn clock(&self) -> &ReplayClock {
        &self.clock
    }

    /// Lines whose time went backwards (an edited or concatenated capture): skipped, so that
    /// `t_meas` never goes backwards downstream.
    pub(crate) fn out_of_order(&self) -> u64 {
        self.records.out_of_order()
    }
}

impl FrameInput for ReplayInput {
    fn next_due_ns(&self) -> u64 {
        self.records
            .next_t_rec_ns()
            .map_or(u64::MAX, |t| self.clock.live_ns(t))
    }

    fn read(
        &mut self,
        now_ns: u64,
        frame: &mut dyn FnMut(u64, &RawFrame),
    ) -> Result<(), SourceError> {
        let clock = &mut self.clock;
        while let Some(((_, raw), t)) = self.records.next_due(|t_rec| clock.due(t_rec, now_ns)) {
            frame(t, raw);
        }
        self.clock.polled();
        Ok(())
    }

    fn report(&self, health: &mut Health) {
        health.set_counter("replay_frames_left", self.records.remaining() as i64);
        health.set_counter("replay_bad_records", self.bad_records as i64);
        health.set_counter("replay_truncated_lines", self.truncated_lines as i64);
        health.set_counter("replay_out_of_order", self.out_of_order() as i64);
        self.clock.report(health);
    }

    fn finished(&self) -> bool {
        self.records.finished()
    }
}

/// Counters of the decoding stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FlowCounters {
    /// Samples emitted.
    pub frames: u64,
    pub stale: u64,
    pub quality_zero: u64,
    pub sonar_invalid: u64,
    pub bad_interval: u64,
    /// Frames that failed the plausibility checks (skipped).
    pub corrupt: u64,
    /// Frames identical to the previous read (two reads within one firmware frame).
    pub repeated: u64,
    pub capture_lines: u64,
    pub capture_errors: u64,
}

/// Marks the status line this source writes into the health message.
const STATUS_PREFIX: &str = "status: ";

/// How many frames between capture flushes (≈ 1 s at 250 Hz).
const CAPTURE_FLUSH_EVERY: u64 = 250;

/// The flow source: input → checks → decoder → samples.
pub struct FlowSource<In: FrameInput> {
    input: In,
    decoder: FlowDecoder,
    check: FrameCheck,
    backend: Backend,
    capture: Option<CaptureWriter>,
    counters: FlowCounters,
    last_raw: Option<RawFrame>,
    last_corruption: Option<Corruption>,
    last_sample: Option<FlowSample>,
    capture_error: Option<String>,
    describe: String,
}

impl<In: FrameInput> FlowSource<In> {
    pub(crate) fn new(
        input: In,
        decoder: FlowDecoder,
        check: FrameCheck,
        backend: Backend,
        describe: impl Into<String>,
    ) -> Self {
        Self {
            input,
            decoder,
            check,
            backend,
            capture: None,
            counters: FlowCounters::default(),
            last_raw: None,
            last_corruption: None,
            last_sample: None,
            capture_error: None,
            describe: describe.into(),
        }
    }

    /// Writes every frame read (before any check) to `capture`.
    pub(crate) fn with_capture(mut self, capture: CaptureWriter) -> Self {
        self.capture = Some(capture);
        self
    }

    pub fn counters(&self) -> &FlowCounters {
        &self.counters
    }
    #[cfg(test)]
    pub(crate) fn decoder_config(&self) -> &crate::velocity::DecoderConfig {
        self.decoder.config()
    }
    #[cfg(test)]
    pub(crate) fn input(&self) -> &In {
        &self.input
    }
}

impl<In: FrameInput> SensorSource for FlowSource<In> {
    type Sample = FlowSample;

    fn next_due_ns(&self) -> Option<u64> {
        Some(self.input.next_due_ns())
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(FlowSample)) -> Result<(), SourceError> {
        let Self {
            input,
            decoder,
            check,
            backend,
            capture,
            counters,
            last_raw,
            last_corruption,
            last_sample,
            capture_error,
            ..
        } = self;
        input.read(now_ns, &mut |t_read_ns, raw| {
            if let Some(c) = capture.as_mut() {
                match c.bytes(t_read_ns, raw, None) {
                    Ok(()) => {
                        counters.capture_lines += 1;
                        if counters.capture_lines.is_multiple_of(CAPTURE_FLUSH_EVERY)
                            && let Err(e) = c.flush()
                        {
                            // The buffered lines are where a full disk shows up first.
                            counters.capture_errors += 1;
                            if capture_error.is_none() {
                                *capture_error = Some(format!("capture flush failed: {e}"));
                            }
                        }
                    }
                    Err(e) => {
                        counters.capture_errors += 1;
                        if capture_error.is_none() {
                            *capture_error = Some(format!("capture write failed: {e}"));
                        }
                    }
                }
            }
            let frame = IntegralFrame::from_bytes(raw);
            if let Err(c) = check.check(raw, &frame) {
                counters.corrupt += 1;
                *last_corruption = Some(c);
                return;
            }
            if last_raw.as_ref() == Some(raw) {
                counters.repeated += 1;
            }
            *last_raw = Some(*raw);
            let mut s = decoder.decode(&frame, t_read_ns);
            s.header.backend = *backend as u8;
            counters.frames += 1;
            counters.stale += s.has(FlowSample::FLAG_STALE) as u64;
            counters.quality_zero += s.has(FlowSample::FLAG_QUALITY_ZERO) as u64;
            counters.sonar_invalid += s.has(FlowSample::FLAG_SONAR_INVALID) as u64;
            counters.bad_interval += s.has(FlowSample::FLAG_BAD_INTERVAL) as u64;
            *last_sample = Some(s);
            emit(s);
        })
    }

    fn report(&self, health: &mut Health) {
        let c = &self.counters;
        for (name, v) in [
            ("frames", c.frames),
            ("stale_frames", c.stale),
            ("quality_zero", c.quality_zero),
            ("sonar_invalid", c.sonar_invalid),
            ("bad_interval", c.bad_interval),
            ("corrupt_frames", c.corrupt),
            ("repeated_frames", c.repeated),
            ("capture_lines", c.capture_lines),
            ("capture_errors", c.capture_errors),
        ] {
            health.set_counter(name, v as i64);
        }
        self.input.report(health);
        // The producer loop puts the last poll error in the message; do not hide it.
        let current = health.message();
        if !(current.is_empty() || current.starts_with(STATUS_PREFIX)) {
            return;
        }
        let mut msg = format!("{STATUS_PREFIX}{}", self.describe);
        if let Some(s) = &self.last_sample {
            msg.push_str(&format!(
                ": q {} h {:.3} m v {:+.2} {:+.2} m/s",
                s.quality, s.ground_distance_m, s.velocity_body_mps[0], s.velocity_body_mps[1]
            ));
        }
        if let Some(c) = self.last_corruption {
            msg.push_str(&format!("; last corrupt frame: {}", c.as_str()));
        }
        if let Some(e) = &self.capture_error {
            msg.push_str("; ");
            msg.push_str(e);
        }
        health.set_message(&msg);
    }

    fn finished(&self) -> bool {
        self.input.finished()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::velocity::{DecoderConfig, Mounting};
    use shm_types::Message;

    fn raw(frames: u16) -> RawFrame {
        IntegralFrame {
            frame_count_since_last_readout: frames,
            integration_timespan_us: u32::from(frames) * 2500,
            quality: if frames > 0 { 150 } else { 0 },
            ground_distance_mm: 300,
            gyro_temperature_centi_c: 3000,
            ..IntegralFrame::default()
        }
        .to_bytes()
    }

    fn source(records: Vec<(u64, RawFrame)>) -> FlowSource<ReplayInput> {
        let decoder = FlowDecoder::new(DecoderConfig {
            mounting: Mounting::new(270.0),
            read_period_us: 4000.0,
            frame_period_us: 2500.0,
            sonar_min_m: 0.12,
            sonar_max_m: 3.5,
            sonar_max_age_us: 500_000,
        });
        FlowSource::new(
            ReplayInput::from_records(records, ReplayClock::new(0, true, 0, false), 0),
            decoder,
            FrameCheck::new(666.7),
            Backend::Replay,
            "test",
        )
    }

    #[test]
    fn replayed_time_going_backwards_is_skipped_and_counted() {
        let recs = [4, 8, 6, 12]
            .map(|ms| (1_000_000_000 + ms * 1_000_000, raw(2)))
            .to_vec();
        let mut src = source(recs);
        let mut out = Vec::new();
        src.poll(u64::MAX, &mut |s| out.push(s.header.t_meas_ns))
            .unwrap();
        assert_eq!(out.len(), 3);
        assert!(out.windows(2).all(|w| w[1] > w[0]), "{out:?}");
        assert_eq!(src.input().out_of_order(), 1);
        let mut h = Health::zeroed();
        src.report(&mut h);
        assert_eq!(h.counter("replay_out_of_order"), Some(1));
    }

    /// Takes every byte, but cannot flush them to the device.
    struct FlushFails;
    impl std::io::Write for FlushFails {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Err(std::io::Error::other("disk full"))
        }
    }

    #[test]
    fn a_failed_capture_flush_is_counted() {
        let recs = (0..CAPTURE_FLUSH_EVERY)
            .map(|k| (1_000 + 4_000 * k, raw(2)))
            .collect();
        let header = CaptureHeader::new(CaptureSensor::Px4flow);
        let w = CaptureWriter::new(Box::new(FlushFails), &header).unwrap();
        let mut src = source(recs).with_capture(w);
        src.poll(u64::MAX, &mut |_| {}).unwrap();
        assert_eq!(src.counters().capture_lines, CAPTURE_FLUSH_EVERY);
        assert_eq!(src.counters().capture_errors, 1);
        let mut h = Health::zeroed();
        src.report(&mut h);
        assert!(
            h.message().contains("capture flush failed"),
            "{}",
            h.message()
        );
    }
}
