//! The magnetometer's [`SensorSource`]s: the I2C source (real bus or simulated chip, same
//! driver, same decoder) and the capture replay. All are time-driven at the output rate and are
//! told `now_ns`; none reads a clock.

use agriloc_producer_runtime::capture::CaptureWriter;
use agriloc_producer_runtime::producer::stamped;
use agriloc_producer_runtime::{
    ReplayClock, ReplayRecords, SensorSource, SourceError, VirtualClock,
};
use embedded_hal::i2c::I2c;
use shm_types::{Health, MagSample};

use crate::capture::{MagCapture, MagRecord};
use crate::decode::{MagDecoder, MagReading};
use crate::driver::Hmc5883l;
use crate::sim::{MagWorld, SimHmc5883l};

/// Decoded reading → shared-memory sample.
pub(crate) fn to_sample(t_meas_ns: u64, r: &MagReading, gain_lsb_per_gauss: u32) -> MagSample {
    let mut s: MagSample = stamped(t_meas_ns);
    s.raw_counts = r.counts.as_array();
    s.flags = (if r.overflow {
        MagSample::FLAG_OVERFLOW
    } else {
        0
    }) | (if r.calibrated {
        MagSample::FLAG_CALIBRATED
    } else {
        0
    });
    s.gain_lsb_per_gauss = gain_lsb_per_gauss;
    s.field_body_gauss = r.field_body_gauss;
    s.field_calibrated = r.field_calibrated;
    s.heading_mag_rad = r.heading_mag_rad;
    s.field_norm = r.field_norm;
    s
}

/// What a source counted (health counters).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct MagCounters {
    pub reads: u64,
    pub samples: u64,
    pub overflows: u64,
    pub decode_errors: u64,
    pub read_errors: u64,
    /// Output periods that passed without a poll (scheduling hiccups).
    pub missed_periods: u64,
    /// Configuration found lost (brown-out) and written again.
    pub reconfigured: u64,
    pub capture_errors: u64,
    /// Capture lines that were not 6-byte reads (replay).
    pub bad_records: u64,
    /// Capture lines whose time went backwards (replay: skipped).
    pub out_of_order: u64,
}

fn report_counters(c: &MagCounters, health: &mut Health) {
    health.set_counter("reads", c.reads as i64);
    health.set_counter("samples", c.samples as i64);
    health.set_counter("overflows", c.overflows as i64);
    health.set_counter("decode_errors", c.decode_errors as i64);
    health.set_counter("read_errors", c.read_errors as i64);
    health.set_counter("missed_periods", c.missed_periods as i64);
    health.set_counter("reconfigured", c.reconfigured as i64);
    health.set_counter("capture_errors", c.capture_errors as i64);
    health.set_counter("bad_records", c.bad_records as i64);
    health.set_counter("out_of_order", c.out_of_order as i64);
}

/// Reads the chip over I2C once per output period.
pub(crate) struct I2cMagSource<I2C: I2c> {
    driver: Hmc5883l<I2C>,
    decoder: MagDecoder,
    period_ns: u64,
    next_due_ns: u64,
    capture: Option<CaptureWriter>,
    /// For a simulated chip: the world, to put the true heading on capture lines.
    reference: Option<MagWorld>,
    /// Re-read CRA/CRB every this many reads (0 = never).
    config_check_every: u32,
    reads_since_check: u32,
    counters: MagCounters,
    status: String,
}

impl<I2C: I2c> I2cMagSource<I2C> {
    /// `driver` must be initialised; the first read is due at `first_due_ns` (after the
    /// driver's settle time), then every output period.
    pub(crate) fn new(driver: Hmc5883l<I2C>, decoder: MagDecoder, first_due_ns: u64) -> Self {
        let period_ns = driver.config().rate.period_ns();
        let status = format!(
            "{} Hz, {} LSB/G, {}",
            driver.config().rate.hz(),
            driver.config().gain.lsb_per_gauss(),
            if decoder.calibration.is_some() {
                "calibrated"
            } else {
                "UNCALIBRATED: headings carry hard/soft-iron error"
            }
        );
        Self {
            driver,
            decoder,
            period_ns,
            next_due_ns: first_due_ns,
            capture: None,
            reference: None,
            config_check_every: 75,
            reads_since_check: 0,
            counters: MagCounters::default(),
            status,
        }
    }

    pub(crate) fn with_capture(mut self, w: CaptureWriter) -> Self {
        self.capture = Some(w);
        self
    }

    pub(crate) fn with_reference(mut self, world: MagWorld) -> Self {
        self.reference = Some(world);
        self
    }

    pub(crate) fn with_config_check_every(mut self, reads: u32) -> Self {
        self.config_check_every = reads;
        self
    }

    #[cfg(test)]
    pub(crate) fn counters(&self) -> MagCounters {
        self.counters
    }
    #[cfg(test)]
    pub(crate) fn driver_mut(&mut self) -> &mut Hmc5883l<I2C> {
        &mut self.driver
    }

    /// Flushes the capture file (also on drop).
    pub(crate) fn flush_capture(&mut self) {
        if let Some(w) = &mut self.capture
            && w.flush().is_err()
        {
            self.counters.capture_errors += 1;
        }
    }
}

impl<I2C: I2c> Drop for I2cMagSource<I2C> {
    fn drop(&mut self) {
        self.flush_capture();
    }
}

impl<I2C: I2c> SensorSource for I2cMagSource<I2C> {
    type Sample = MagSample;

    fn next_due_ns(&self) -> Option<u64> {
        Some(self.next_due_ns)
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(MagSample)) -> Result<(), SourceError> {
        if now_ns < self.next_due_ns {
            return Ok(());
        }
        // Stay on the grid; count periods nobody polled in.
        let behind = (now_ns - self.next_due_ns) / self.period_ns;
        self.counters.missed_periods += behind;
        self.next_due_ns += (behind + 1) * self.period_ns;

        if self.config_check_every > 0 && self.reads_since_check >= self.config_check_every {
            self.reads_since_check = 0;
            match self.driver.config_intact() {
                Ok(true) => {}
                Ok(false) => {
                    self.driver.restore().map_err(|e| {
                        self.counters.read_errors += 1;
                        SourceError::transient(format!("HMC5883L reconfiguration failed: {e}"))
                    })?;
                    self.counters.reconfigured += 1;
                    // The first data after a gain write are at the old gain: skip until settled.
                    self.next_due_ns = self.next_due_ns.max(now_ns + self.driver.settle_ns());
                    return Ok(());
                }
                Err(e) => {
                    self.counters.read_errors += 1;
                    return Err(SourceError::transient(format!(
                        "HMC5883L configuration check failed: {e}"
                    )));
                }
            }
        }

        let bytes = match self.driver.read_data_registers() {
            Ok(b) => b,
            Err(e) => {
                self.counters.read_errors += 1;
                return Err(SourceError::transient(format!("HMC5883L read failed: {e}")));
            }
        };
        self.counters.reads += 1;
        self.reads_since_check += 1;
        if let Some(w) = &mut self.capture {
            let reference = self
                .reference
                .as_ref()
                .map(|world| (world.true_heading_deg(now_ns) * 1e4).round() / 1e4);
            if w.bytes(now_ns, &bytes, reference).is_err() {
                self.counters.capture_errors += 1;
            }
        }
        match self.decoder.decode(&bytes) {
            Ok(r) => {
                if r.overflow {
                    self.counters.overflows += 1;
                }
                self.counters.samples += 1;
                emit(to_sample(now_ns, &r, self.decoder.gain_lsb_per_gauss));
            }
            // A corrupt read is skipped and counted, not published.
            Err(_) => self.counters.decode_errors += 1,
        }
        Ok(())
    }

    fn report(&self, health: &mut Health) {
        report_counters(&self.counters, health);
        let s = self.driver.stats();
        health.set_counter("i2c_transactions", s.transactions as i64);
        health.set_counter("i2c_retries", s.retries as i64);
        health.set_counter("i2c_failures", s.failures as i64);
        health.set_counter("i2c_errors_nack", s.errors_nack as i64);
        health.set_counter("i2c_errors_other", s.errors_other as i64);
        if health.message().is_empty() {
            health.set_message(&self.status);
        }
    }
}

/// The simulated chip on a virtual clock that follows the times it is polled at: the offline
/// form of the sim backend (accuracy benchmark, tests).
pub(crate) struct VirtualSimSource {
    clock: VirtualClock,
    inner: I2cMagSource<SimHmc5883l<VirtualClock>>,
}

impl VirtualSimSource {
    pub(crate) fn new(clock: VirtualClock, inner: I2cMagSource<SimHmc5883l<VirtualClock>>) -> Self {
        Self { clock, inner }
    }
    #[cfg(test)]
    pub(crate) fn inner_mut(&mut self) -> &mut I2cMagSource<SimHmc5883l<VirtualClock>> {
        &mut self.inner
    }
}

impl SensorSource for VirtualSimSource {
    type Sample = MagSample;

    fn next_due_ns(&self) -> Option<u64> {
        self.inner.next_due_ns()
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(MagSample)) -> Result<(), SourceError> {
        // The device's "now" is the poll time; the source itself still reads no clock.
        self.clock.set(now_ns);
        self.inner.poll(now_ns, emit)
    }

    fn report(&self, health: &mut Health) {
        self.inner.report(health);
    }
}

/// Plays a capture through the decoder on the shared replay clock (the recording's t0 at the
/// pipeline's), keeping the recorded spacing.
pub(crate) struct ReplayMagSource {
    records: ReplayRecords<MagRecord>,
    clock: ReplayClock,
    decoder: MagDecoder,
    counters: MagCounters,
    truncated_lines: u64,
    status: String,
}

impl ReplayMagSource {
    pub(crate) fn new(
        capture: MagCapture,
        decoder: MagDecoder,
        clock: ReplayClock,
        file: &str,
    ) -> Self {
        let counters = MagCounters {
            bad_records: capture.bad_records as u64,
            ..MagCounters::default()
        };
        Self {
            status: format!("replay {file}: {} reads", capture.records.len()),
            records: ReplayRecords::new(capture.records, |r| r.t_ns),
            clock,
            decoder,
            counters,
            truncated_lines: capture.truncated_lines,
        }
    }

    #[cfg(test)]
    pub(crate) fn counters(&self) -> MagCounters {
        self.counters
    }
}

impl SensorSource for ReplayMagSource {
    type Sample = MagSample;

    fn next_due_ns(&self) -> Option<u64> {
        Some(
            self.records
                .next_t_rec_ns()
                .map_or(u64::MAX, |t| self.clock.live_ns(t)),
        )
    }

    fn poll(&mut self, now_ns: u64, emit: &mut dyn FnMut(MagSample)) -> Result<(), SourceError> {
        let clock = &mut self.clock;
        while let Some((r, t)) = self.records.next_due(|t_rec| clock.due(t_rec, now_ns)) {
            self.counters.reads += 1;
            match self.decoder.decode(&r.bytes) {
                Ok(d) => {
                    if d.overflow {
                        self.counters.overflows += 1;
                    }
                    self.counters.samples += 1;
                    emit(to_sample(t, &d, self.decoder.gain_lsb_per_gauss));
                }
                Err(_) => self.counters.decode_errors += 1,
            }
        }
        // A capture whose time goes backwards (edited, concatenated): skipped and counted.
        self.counters.out_of_order = self.records.out_of_order();
        self.clock.polled();
        Ok(())
    }

    fn report(&self, health: &mut Health) {
        report_counters(&self.counters, health);
        health.set_counter("replay_remaining", self.records.remaining() as i64);
        health.set_counter("replay_truncated_lines", self.truncated_lines as i64);
        self.clock.report(health);
        if health.message().is_empty() {
            health.set_message(&self.status);
        }
    }

    fn finished(&self) -> bool {
        self.records.finished()
    }
}
