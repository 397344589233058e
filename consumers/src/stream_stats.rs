//! What one subscriber sees of one stream: samples, sequence gaps and publisher changes
//! ([`SeqTracker`]), the newest sample's age, the rate over the last window, and who publishes.

use shm_types::msg::{Backend, Name24, SampleHeader, ServiceStats};
use shm_types::{SeqEvent, SeqTracker};

/// Shortest window over which a rate is computed: 1 s, so that a 2 Hz stream does not read as
/// 0 or 4 Hz from one report to the next.
pub const RATE_WINDOW_NS: u64 = 1_000_000_000;

#[derive(Debug, Clone, Copy)]
pub struct StreamStats {
    /// Service path without the namespace (`sensor/gnss`).
    pub name: &'static str,
    pub seq: SeqTracker,
    /// `t_meas_ns` and receive time of the newest sample (0 before the first).
    pub last_t_meas_ns: u64,
    pub last_recv_ns: u64,
    /// Publisher of the newest sample.
    pub last_pid: u32,
    pub last_backend: Backend,
    window_start_ns: u64,
    window_start_samples: u64,
    rate_mhz: u64,
}

impl StreamStats {
    pub fn new(name: &'static str, now_ns: u64) -> Self {
        Self {
            name,
            seq: SeqTracker::default(),
            last_t_meas_ns: 0,
            last_recv_ns: 0,
            last_pid: 0,
            last_backend: Backend::Unknown,
            window_start_ns: now_ns,
            window_start_samples: 0,
            rate_mhz: 0,
        }
    }

    /// Accounts for one received sample.
    pub fn observe(&mut self, h: &SampleHeader, t_recv_ns: u64) -> SeqEvent {
        let ev = self.seq.observe(h);
        self.last_t_meas_ns = h.t_meas_ns;
        self.last_recv_ns = t_recv_ns;
        self.last_pid = h.producer_pid;
        self.last_backend = h.backend();
        ev
    }

    /// Closes the rate window if it is at least [`RATE_WINDOW_NS`] long.
    pub fn update_rate(&mut self, now_ns: u64) {
        let dt = now_ns.saturating_sub(self.window_start_ns);
        if dt < RATE_WINDOW_NS {
            return;
        }
        let dn = self.seq.samples - self.window_start_samples;
        // samples per 1000 s; u128 so that no realistic count overflows.
        self.rate_mhz = ((dn as u128 * 1_000_000_000_000u128) / dt as u128) as u64;
        self.window_start_ns = now_ns;
        self.window_start_samples = self.seq.samples;
    }

    /// Rate over the last closed window (Hz).
    pub fn rate_hz(&self) -> f64 {
        self.rate_mhz as f64 * 1e-3
    }

    /// Age of the newest sample (now − its `t_meas_ns`), `None` before the first sample.
    pub fn age_ns(&self, now_ns: u64) -> Option<u64> {
        (self.seq.samples > 0).then(|| now_ns.saturating_sub(self.last_t_meas_ns))
    }

    /// Time since the newest sample was received, `None` before the first.
    pub fn silence_ns(&self, now_ns: u64) -> Option<u64> {
        (self.seq.samples > 0).then(|| now_ns.saturating_sub(self.last_recv_ns))
    }

    /// The health-report form.
    pub fn service_stats(&self, now_ns: u64) -> ServiceStats {
        ServiceStats {
            name: Name24::new(self.name),
            samples: self.seq.samples,
            gaps: self.seq.gaps,
            publishers_seen: self.seq.publishers_seen,
            last_age_ns: self.age_ns(now_ns).unwrap_or(0),
            rate_mhz: self.rate_mhz,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(pid: u32, seq: u64, t_meas_ns: u64) -> SampleHeader {
        SampleHeader {
            seq,
            t_meas_ns,
            producer_pid: pid,
            backend: Backend::Sim as u8,
            ..Default::default()
        }
    }

    #[test]
    fn rate_age_and_gaps_follow_the_samples() {
        let t0 = 1_000_000_000;
        let mut s = StreamStats::new("sensor/flow", t0);
        assert_eq!(s.age_ns(t0), None);
        // 250 Hz for 1 s, with seq 100 and 101 missing.
        for k in 0..250u64 {
            if k == 100 || k == 101 {
                continue;
            }
            s.observe(&h(7, k, t0 + k * 4_000_000), t0 + k * 4_000_000 + 50_000);
        }
        s.update_rate(t0 + 1_000_000_000);
        assert_eq!(s.seq.samples, 248);
        assert_eq!(s.seq.gaps, 2);
        assert!((s.rate_hz() - 248.0).abs() < 1e-9, "{}", s.rate_hz());
        let st = s.service_stats(t0 + 1_000_000_000);
        assert_eq!(st.name.as_str(), "sensor/flow");
        assert_eq!(st.last_age_ns, 1_000_000_000 - 249 * 4_000_000);
        assert_eq!(st.publishers_seen, 1);
        assert_eq!(s.last_backend, Backend::Sim);
        // A window shorter than RATE_WINDOW_NS keeps the old rate.
        s.update_rate(t0 + 1_100_000_000);
        assert_eq!(st.rate_mhz, 248_000);
        assert_eq!(s.service_stats(t0 + 1_100_000_000).rate_mhz, 248_000);
    }
}
