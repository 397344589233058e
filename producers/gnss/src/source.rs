//! The three `SensorSource<Sample = GnssFix>` backends. They differ only in where the bytes come
//! from; all run the same [`GnssDecoder`].
//!
//! * [`HwSource`]: a serial port (I/O-driven; stamps each read with CLOCK_MONOTONIC when it
//!   returns: the receiver is the clock's only reference, so this is the one place time is read);
//! * [`SimSource`]: the simulated receiver (time-driven: polled when the next epoch's bytes are
//!   due; all time comes from the `now_ns` it is given);
//! * [`ReplaySource`]: a capture or plain UBX stream on the shared replay clock
//!   (`agriloc_producer_runtime::replay_clock`: the recording's t0 at the pipeline's, keeping the
//!   recorded spacing; time-driven, told `now_ns`).

use shm_types::clock::monotonic_ns;
use shm_types::{GnssFix, Health};

use agriloc_producer_runtime::{
    Due, ReplayClock, ReplayRecords, SensorSource, SimContext, SourceError,
};

use crate::capture::{CaptureFile, ReplayFile, ReplayKind, ReplayRecord};
use crate::decoder::GnssDecoder;
use crate::epoch::Epoch;
use crate::serial::{ByteLink, LinkStats, ReadOutcome};
use crate::sim::SimReceiver;

fn emit_fix(emit: &mut dyn FnMut(GnssFix)) -> impl FnMut(&Epoch) + '_ {
    move |e: &Epoch| emit(e.fix)
}

fn record(capture: &mut Option<CaptureFile>, t_ns: u64, bytes: &[u8], errors: &mut u64) {
    if let Some(c) = capture
        && c.record(t_ns, bytes).is_err()
    {
        *errors += 1;
    }
}

fn report_capture(capture: &Option<CaptureFile>, errors: u64, h: &mut Health) {
    if let Some(c) = capture {
        h.set_counter("capture_bytes", c.bytes as i64);
        h.set_counter("capture_errors", errors as i64);
    }
}

/// The NTRIP client thread as the hw backend sees it.
pub struct NtripLink {
    pub shared: std::sync::Arc<crate::ntrip::NtripShared>,
    /// Frames for the producer's own port (None: the thread writes a port of its own).
    pub queue: Option<std::sync::Arc<crate::ntrip::CorrectionQueue>>,
    pub thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for NtripLink {
    fn drop(&mut self) {
        self.shared
            .stop
            .store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The hardware backend over any [`ByteLink`] (a [`crate::serial::SerialLink`] in production).
pub struct HwSource<L: ByteLink> {
    link: L,
    link_stats: fn(&L) -> LinkStats,
    decoder: GnssDecoder,
    capture: Option<CaptureFile>,
    capture_errors: u64,
    buf: Box<[u8; 4096]>,
    lost: Option<String>,
    ntrip: Option<NtripLink>,
    /// Correction bytes written to the receiver, and failed writes.
    corr_written: u64,
    corr_write_errors: u64,
}

impl<L: ByteLink> HwSource<L> {
    /// Corrections from an NTRIP client go to this receiver; its counters join the health.
    pub fn set_ntrip(&mut self, n: NtripLink) {
        self.ntrip = Some(n);
    }

    /// Writes queued corrections (whole frames, in order) to the receiver.
    fn write_corrections(&mut self) {
        let Some(q) = self.ntrip.as_ref().and_then(|n| n.queue.as_ref()) else {
            return;
        };
        let mut tmp = [0u8; 1024];
        loop {
            let n = q.pop(&mut tmp);
            if n == 0 {
                return;
            }
            match self.link.write_all(&tmp[..n]) {
                Ok(()) => self.corr_written += n as u64,
                Err(_) => self.corr_write_errors += 1,
            }
        }
    }

    pub fn new(
        link: L,
        link_stats: fn(&L) -> LinkStats,
        decoder: GnssDecoder,
        capture: Option<CaptureFile>,
    ) -> Self {
        Self {
            link,
            link_stats,
            decoder,
            capture,
            capture_errors: 0,
            buf: Box::new([0; 4096]),
            lost: None,
            ntrip: None,
            corr_written: 0,
            corr_write_errors: 0,
        }
    }
}

impl<L: ByteLink> SensorSource for HwSource<L> {
    type Sample = GnssFix;

    fn next_due_ns(&self) -> Option<u64> {
        None
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(GnssFix)) -> Result<(), SourceError> {
        // An open epoch's idle gap or timeout ends the wait early (1 s bounds a far deadline).
        let wait_ns = self.decoder.deadline_ns().map_or(1_000_000_000, |d| {
            d.saturating_sub(now_ns.max(monotonic_ns()))
        });
        self.link
            .limit_read_wait(std::time::Duration::from_nanos(wait_ns.min(1_000_000_000)));
        self.write_corrections();
        let out = self.link.read_chunk(&mut self.buf[..]);
        let t = monotonic_ns();
        let shared = self.ntrip.as_ref().map(|n| &*n.shared);
        let mut emit = |f: GnssFix| {
            if let Some(s) = &shared {
                s.set_fix(&f);
            }
            emit(f)
        };
        let emit: &mut dyn FnMut(GnssFix) = &mut emit;
        match out {
            ReadOutcome::Data(n) => {
                self.lost = None;
                let bytes = &self.buf[..n.min(4096)];
                record(&mut self.capture, t, bytes, &mut self.capture_errors);
                self.decoder
                    .feed(t, bytes, &mut emit_fix(emit), &mut |_| {});
            }
            ReadOutcome::Idle => {}
            ReadOutcome::Reopened => {
                self.lost = None;
                self.decoder.reset_stream();
            }
            ReadOutcome::Lost(msg) => {
                self.decoder.reset_stream();
                self.lost = Some(msg.clone());
                return Err(SourceError::transient(msg));
            }
        }
        self.decoder.poll(t, &mut emit_fix(emit));
        Ok(())
    }

    fn report(&self, h: &mut Health) {
        self.decoder.report(h);
        let s = (self.link_stats)(&self.link);
        h.set_counter("reopens", s.reopens as i64);
        h.set_counter("open_failures", s.open_failures as i64);
        h.set_counter("disconnects", s.disconnects as i64);
        h.set_counter("read_errors", s.read_errors as i64);
        report_capture(&self.capture, self.capture_errors, h);
        let mut ntrip_down = false;
        if let Some(n) = &self.ntrip {
            ntrip_down = n.shared.report(monotonic_ns(), h);
            h.set_counter("ntrip_written_bytes", self.corr_written as i64);
            h.set_counter("ntrip_write_errors", self.corr_write_errors as i64);
        }
        match &self.lost {
            // The NTRIP error is the message while it lasts (RTK needs the corrections).
            None if ntrip_down => {}
            Some(m) => {
                // Only the read that lost the device fails; the polls while it is reopened are
                // idle. Without this the producer loop reports RUNNING again 5 s after the
                // unplug while no receiver is there.
                h.state = Health::STATE_DEGRADED;
                h.set_message(m);
            }
            None => h.set_message(&self.decoder.status_line()),
        }
    }
}

/// The simulated receiver through the production decoder.
pub struct SimSource {
    rx: SimReceiver,
    decoder: GnssDecoder,
    bytes: Vec<u8>,
    capture: Option<CaptureFile>,
    capture_errors: u64,
    enabled: bool,
    /// Epochs passed over because the producer (re)started after them.
    skipped_epochs: u64,
}

impl SimSource {
    pub fn new(ctx: &SimContext, decoder: GnssDecoder, capture: Option<CaptureFile>) -> Self {
        Self {
            rx: SimReceiver::new(ctx),
            decoder,
            bytes: Vec::with_capacity(4096),
            capture,
            capture_errors: 0,
            enabled: ctx.scenario.gnss.enabled,
            skipped_epochs: 0,
        }
    }
}

impl SensorSource for SimSource {
    type Sample = GnssFix;

    fn next_due_ns(&self) -> Option<u64> {
        if !self.enabled {
            return None;
        }
        let next = self.rx.next_available_ns();
        Some(self.decoder.deadline_ns().map_or(next, |d| d.min(next)))
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(GnssFix)) -> Result<(), SourceError> {
        if !self.enabled {
            // A disabled receiver: nothing on the wire; the loop still polls (I/O-driven).
            std::thread::sleep(std::time::Duration::from_millis(100));
            return Ok(());
        }
        while self.rx.next_available_ns() <= now_ns {
            self.bytes.clear();
            let (t_avail, _) = self.rx.produce(&mut self.bytes);
            record(
                &mut self.capture,
                t_avail,
                &self.bytes,
                &mut self.capture_errors,
            );
            // Timeouts due before these bytes arrived close first.
            self.decoder.poll(t_avail, &mut emit_fix(emit));
            self.decoder
                .feed(t_avail, &self.bytes, &mut emit_fix(emit), &mut |_| {});
        }
        self.decoder.poll(now_ns, &mut emit_fix(emit));
        Ok(())
    }

    fn resume_at(&mut self, now_ns: u64) {
        self.skipped_epochs += self.rx.skip_until(now_ns);
    }

    fn report(&self, h: &mut Health) {
        self.decoder.report(h);
        h.set_counter("sim_epochs", self.rx.epochs() as i64);
        h.set_counter("sim_resumed_epochs", self.skipped_epochs as i64);
        report_capture(&self.capture, self.capture_errors, h);
        h.set_message(&self.decoder.status_line());
    }
}

/// Replay pacing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Speed {
    /// Each piece at its recorded time after the start.
    Real,
    /// As fast as possible (stamps still keep the recorded spacing).
    Max,
}

/// Pieces fed per poll at `speed=max`, so health keeps being reported.
const MAX_SPEED_BATCH: usize = 32;

/// Plays a capture or a plain stream on the shared replay clock.
pub struct ReplaySource {
    /// Pieces whose time went backwards (an edited capture) are skipped and counted.
    records: ReplayRecords<ReplayRecord>,
    kind: ReplayKind,
    speed: Speed,
    clock: ReplayClock,
    last_poll_ns: u64,
    truncated_lines: u64,
    bad_records: u64,
    decoder: GnssDecoder,
    done: bool,
}

impl ReplaySource {
    /// `clock` maps the file's times onto the live clock (for a plain stream: the first epoch
    /// measured at the live t0, delivered the receiver latency later).
    pub fn new(file: ReplayFile, clock: ReplayClock, speed: Speed, decoder: GnssDecoder) -> Self {
        Self {
            records: ReplayRecords::new(file.records, |r| r.t_ns),
            kind: file.kind,
            speed,
            clock,
            last_poll_ns: 0,
            truncated_lines: file.truncated_lines,
            bad_records: file.bad_records,
            decoder,
            done: false,
        }
    }
}

impl SensorSource for ReplaySource {
    type Sample = GnssFix;

    fn next_due_ns(&self) -> Option<u64> {
        match (self.speed, self.records.next_t_rec_ns()) {
            (Speed::Max, _) | (_, None) => Some(self.last_poll_ns),
            (Speed::Real, Some(t_rec)) => {
                let due = self.clock.live_ns(t_rec);
                Some(self.decoder.deadline_ns().map_or(due, |d| d.min(due)))
            }
        }
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(GnssFix)) -> Result<(), SourceError> {
        self.last_poll_ns = now_ns;
        let mut fed = 0;
        let (speed, clock) = (self.speed, &mut self.clock);
        while let Some((r, t)) = self.records.next_due(|t_rec| match speed {
            Speed::Max if fed == MAX_SPEED_BATCH => Due::Later,
            // As fast as possible; the stamps still keep the recorded spacing.
            Speed::Max => Due::Now(clock.live_ns(t_rec)),
            Speed::Real => clock.due(t_rec, now_ns),
        }) {
            self.decoder.poll(t, &mut emit_fix(emit));
            self.decoder
                .feed(t, &r.bytes, &mut emit_fix(emit), &mut |_| {});
            fed += 1;
        }
        self.clock.polled();
        if self.records.finished() && !self.done {
            self.decoder.flush(&mut emit_fix(emit));
            self.done = true;
        } else if self.speed == Speed::Real {
            self.decoder.poll(now_ns, &mut emit_fix(emit));
        }
        Ok(())
    }

    fn report(&self, h: &mut Health) {
        self.decoder.report(h);
        h.set_counter("replay_pieces", self.records.len() as i64);
        h.set_counter(
            "replay_played",
            (self.records.len() - self.records.remaining()) as i64,
        );
        h.set_counter(
            "replay_is_capture",
            (self.kind == ReplayKind::Capture) as i64,
        );
        h.set_counter("replay_out_of_order", self.records.out_of_order() as i64);
        h.set_counter("replay_bad_records", self.bad_records as i64);
        h.set_counter("replay_truncated_lines", self.truncated_lines as i64);
        self.clock.report(h);
        h.set_message(&self.decoder.status_line());
    }

    fn finished(&self) -> bool {
        self.done
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::epoch::EpochConfig;
    use crate::geodesy::{EnuResolver, OriginMode};
    use shm_types::Message;

    fn decoder() -> GnssDecoder {
        GnssDecoder::new(
            EpochConfig::default(),
            EnuResolver::new(OriginMode::FirstFix),
        )
    }

    /// A receiver unplugged once: the read that notices fails, every later one is idle.
    struct Unplugged {
        reads: u32,
    }

    impl ByteLink for Unplugged {
        fn read_chunk(&mut self, _buf: &mut [u8]) -> ReadOutcome {
            self.reads += 1;
            if self.reads == 1 {
                ReadOutcome::Lost("/dev/ttyFAKE: end of file; reopening in 100 ms".into())
            } else {
                ReadOutcome::Idle
            }
        }
        fn write_all(&mut self, _data: &[u8]) -> Result<(), String> {
            Err("unplugged".into())
        }
    }

    #[test]
    fn a_lost_receiver_stays_degraded_while_it_is_away() {
        let mut src = HwSource::new(
            Unplugged { reads: 0 },
            |_| LinkStats::default(),
            decoder(),
            None,
        );
        assert!(src.poll(0, &mut |_| {}).is_err());
        for _ in 0..200 {
            src.poll(0, &mut |_| {}).unwrap();
        }
        let mut h = Health::zeroed();
        h.state = Health::STATE_RUNNING; // what the producer loop sets 5 s after the error
        src.report(&mut h);
        assert_eq!(h.state, Health::STATE_DEGRADED);
        assert!(h.message().contains("end of file"), "{}", h.message());
    }

    /// The fullest report there is (hw link, capture, satellites, survey-in, a fix) beside the
    /// producer loop's own counters still fits the health message's 64 counter slots
    /// (`Health::set_counter` drops what does not fit).
    #[test]
    fn every_counter_fits_the_health_report() {
        use crate::framer::write_ubx;
        use crate::nav::{CLASS_NAV, ID_NAV_PVT, ID_NAV_SAT, ID_NAV_SVIN, NavPvt};
        let mut bytes = Vec::new();
        let mut f = [0u8; 256];
        let pvt = NavPvt {
            itow_ms: 1000,
            fix_type: 3,
            flags: 0x01,
            h_acc_mm: 1500,
            ..Default::default()
        };
        let mut sat = [0u8; 8 + 12 * 2];
        sat[0..4].copy_from_slice(&1000u32.to_le_bytes());
        sat[5] = 2;
        for (class, id, payload) in [
            (CLASS_NAV, ID_NAV_PVT, &pvt.to_payload()[..]),
            (CLASS_NAV, ID_NAV_SAT, &sat[..]),
            (CLASS_NAV, ID_NAV_SVIN, &[0u8; 40][..]),
        ] {
            let n = write_ubx(&mut f, class, id, payload).unwrap();
            bytes.extend_from_slice(&f[..n]);
        }
        let path =
            std::env::temp_dir().join(format!("agriloc-gnss-cap-{}.txt", std::process::id()));
        let capture = CaptureFile::create(&path, &[]).unwrap();
        let mut src = HwSource::new(
            Unplugged { reads: 1 },
            |_| LinkStats::default(),
            decoder(),
            Some(capture),
        );
        src.decoder.feed(0, &bytes, &mut |_| {}, &mut |_| {});
        src.decoder.flush(&mut |_| {});
        let mut h = Health::zeroed();
        for name in ["published", "poll_errors", "publish_errors", "late_polls"] {
            assert!(h.set_counter(name, 0));
        }
        src.report(&mut h);
        for name in [
            "sats_used_ge40dbhz",
            "rtk_ready",
            "svin_active",
            "capture_errors",
            "read_errors",
        ] {
            assert!(h.counter(name).is_some(), "{name} was dropped");
        }
        assert!(
            usize::from(h.n_counters) < h.counters.len(),
            "{} slots used",
            h.n_counters
        );
        std::fs::remove_file(&path).ok();
    }

    /// A link that plays a script of read outcomes, then stays idle.
    struct Scripted {
        script: std::collections::VecDeque<(ReadOutcome, Vec<u8>)>,
    }

    impl ByteLink for Scripted {
        fn read_chunk(&mut self, buf: &mut [u8]) -> ReadOutcome {
            match self.script.pop_front() {
                Some((ReadOutcome::Data(_), bytes)) => {
                    buf[..bytes.len()].copy_from_slice(&bytes);
                    ReadOutcome::Data(bytes.len())
                }
                Some((other, _)) => other,
                None => ReadOutcome::Idle,
            }
        }
        fn write_all(&mut self, _data: &[u8]) -> Result<(), String> {
            Ok(())
        }
    }

    fn epoch_bytes(itow_ms: u32) -> Vec<u8> {
        use crate::framer::write_ubx;
        use crate::nav::{CLASS_NAV, ID_NAV_EOE, ID_NAV_PVT, NavPvt};
        let pvt = NavPvt {
            itow_ms,
            fix_type: 3,
            flags: 0x01,
            num_sv: 9,
            h_acc_mm: 1500,
            ..Default::default()
        };
        let mut f = [0u8; 128];
        let n = write_ubx(&mut f, CLASS_NAV, ID_NAV_PVT, &pvt.to_payload()).unwrap();
        let mut out = f[..n].to_vec();
        let n = write_ubx(&mut f, CLASS_NAV, ID_NAV_EOE, &itow_ms.to_le_bytes()).unwrap();
        out.extend_from_slice(&f[..n]);
        out
    }

    /// Unplugged mid-epoch, then plugged in again: the half epoch before the loss is dropped
    /// (it must not join the bytes after the reopen), the error is transient, health is
    /// degraded only until the reopen, and the first whole epoch after it is published.
    #[test]
    fn a_lost_then_reopened_link_resumes_with_whole_epochs_only() {
        let before = epoch_bytes(1000);
        let after = epoch_bytes(1200);
        let script = [
            (ReadOutcome::Data(0), before[..40].to_vec()),
            (
                ReadOutcome::Lost("/dev/ttyFAKE: end of file".into()),
                vec![],
            ),
            (ReadOutcome::Idle, vec![]),
            (ReadOutcome::Reopened, vec![]),
            (ReadOutcome::Data(0), before[40..].to_vec()),
            (ReadOutcome::Data(0), after.clone()),
        ];
        let mut src = HwSource::new(
            Scripted {
                script: script.into_iter().collect(),
            },
            |_| LinkStats::default(),
            decoder(),
            None,
        );
        let mut fixes = Vec::new();
        let mut results = Vec::new();
        let mut h = Health::zeroed();
        for i in 0..6 {
            results.push(src.poll(0, &mut |f| fixes.push(f)).is_ok());
            if i == 2 {
                src.report(&mut h);
                assert_eq!(h.state, Health::STATE_DEGRADED, "away until the reopen");
            }
        }
        assert_eq!(results, [true, false, true, true, true, true]);
        let mut h = Health::zeroed();
        h.state = Health::STATE_RUNNING;
        src.report(&mut h);
        assert_eq!(h.state, Health::STATE_RUNNING, "{}", h.message());
        // The tail of epoch 1000 is junk after the reopen; epoch 1200 closes by its EOE.
        let itows: Vec<u32> = fixes.iter().map(|f| f.itow_ms).collect();
        assert_eq!(itows, [1200]);
        assert!(src.decoder.framer_stats().junk_bytes > 0);
    }

    #[test]
    fn a_far_future_capture_time_does_not_wrap() {
        let records = vec![
            ReplayRecord {
                t_ns: 0,
                bytes: vec![0x00],
            },
            ReplayRecord {
                t_ns: u64::MAX - 10,
                bytes: vec![0x00],
            },
        ];
        let file = ReplayFile {
            kind: ReplayKind::Capture,
            header: None,
            records,
            truncated_lines: 0,
            bad_records: 0,
            segments: 1,
        };
        let clock = ReplayClock::new(0, true, 1_000_000, true);
        let mut src = ReplaySource::new(file, clock, Speed::Real, decoder());
        src.poll(1_000_000, &mut |_| {}).unwrap();
        assert_eq!(src.next_due_ns(), Some(u64::MAX));
        src.poll(2_000_000, &mut |_| {}).unwrap();
        assert!(!src.finished(), "the far-future piece is not played early");
    }
}
