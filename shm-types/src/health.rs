//! The periodic health report every process publishes on `health/<role>`.

use crate::clock::monotonic_ns;
use crate::latency::LatencyHistogram;
use crate::msg::{Backend, Health, Message, ServiceStats};
use crate::names::Role;
use crate::service::{Ipc, IpcError, Publisher, health};

/// Default report period: 2 Hz.
pub const HEALTH_PERIOD_NS: u64 = 500_000_000;

/// Builds and publishes a process's [`Health`] report. Setting values is cheap and
/// allocation-free; [`HealthReporter::is_due`] says when the next report is due.
pub struct HealthReporter {
    publisher: Publisher<Health>,
    report: Health,
    start_ns: u64,
    last_pub_ns: u64,
    period_ns: u64,
    failed_publishes: u64,
}

impl HealthReporter {
    pub fn new(ipc: &Ipc, backend: Backend) -> Result<Self, IpcError> {
        let role = ipc.role();
        let publisher = ipc.publisher(&health(role), backend)?;
        let mut report = Health::zeroed();
        report.role = role as u8;
        report.backend = backend as u8;
        report.pid = std::process::id();
        report.state = Health::STATE_STARTING;
        // The reporter's own counters take the first slots: a process whose counters fill the
        // report (64 slots, taken in the order they are first set) loses its last ones, never
        // these.
        report.set_counter("cpu_us", 0);
        report.set_counter("maxrss_kb", 0);
        let now = monotonic_ns();
        Ok(Self {
            publisher,
            report,
            start_ns: now,
            last_pub_ns: 0,
            period_ns: HEALTH_PERIOD_NS,
            failed_publishes: 0,
        })
    }

    pub fn role(&self) -> Option<Role> {
        Role::from_u8(self.report.role)
    }

    pub fn report(&mut self) -> &mut Health {
        &mut self.report
    }

    pub fn set_state(&mut self, state: u8) {
        self.report.state = state;
    }
    pub fn set_counter(&mut self, name: &str, value: i64) {
        self.report.set_counter(name, value);
    }
    pub fn set_message(&mut self, msg: &str) {
        self.report.set_message(msg);
    }
    pub fn set_latency(&mut self, h: &LatencyHistogram) {
        self.report.set_latency(h.stats());
    }
    pub fn set_service(&mut self, s: ServiceStats) {
        self.report.set_service(s);
    }

    /// True when a report is due (a period has passed since the last one). Fill the report,
    /// then [`HealthReporter::publish_now`]: filling after publishing would send the previous
    /// period's values.
    pub fn is_due(&self, now_ns: u64) -> bool {
        now_ns.saturating_sub(self.last_pub_ns) >= self.period_ns
    }

    /// Publishes now (a failed send is not an error worth stopping a process for: health is
    /// advisory and the next period retries).
    pub fn publish_now(&mut self, now_ns: u64) {
        if self.report.state == Health::STATE_STARTING && now_ns > self.start_ns {
            self.report.state = Health::STATE_RUNNING;
        }
        self.report.uptime_ns = now_ns.saturating_sub(self.start_ns);
        // CPU time and peak RSS of the process, for `agriloc bench latency` (one syscall).
        let (cpu_ns, maxrss_kb) = crate::tuning::rusage_self();
        self.report.set_counter("cpu_us", (cpu_ns / 1000) as i64);
        self.report.set_counter("maxrss_kb", maxrss_kb as i64);
        self.report.header.t_meas_ns = now_ns;
        if self.publisher.publish(&self.report).is_err() {
            // Reported in the next report that gets through.
            self.failed_publishes += 1;
            self.report
                .set_counter("health_publish_failures", self.failed_publishes as i64);
        }
        self.last_pub_ns = now_ns;
    }

    /// The last report, marked final, before a clean exit.
    pub fn publish_final(&mut self) {
        self.report.state = Health::STATE_FINAL;
        self.publish_now(monotonic_ns());
    }
}
