//! Latency histograms (hdrhistogram) and their fixed-size summary for the health service.
//!
//! Every process records its hops in ns through this one type, so percentiles are computed the
//! same way everywhere. Recording never allocates: the histogram's range is fixed at creation
//! (1 ns .. 60 s, 3 significant digits) and out-of-range values saturate.

use hdrhistogram::Histogram;

use crate::msg::{LatencyStats, Name24};

/// Highest value tracked (ns); larger values are clamped to it.
pub const MAX_TRACKED_NS: u64 = 60_000_000_000;

#[derive(Debug, Clone)]
pub struct LatencyHistogram {
    name: Name24,
    hist: Histogram<u64>,
}

impl LatencyHistogram {
    pub fn new(name: &str) -> Self {
        let mut hist = Histogram::new_with_bounds(1, MAX_TRACKED_NS, 3)
            .expect("static bounds 1..60 s with 3 digits are valid");
        hist.auto(false);
        Self {
            name: Name24::new(name),
            hist,
        }
    }

    pub fn name(&self) -> &str {
        self.name.as_str()
    }

    /// Records one latency in ns (0 is stored as 1, the lowest trackable value).
    pub fn record_ns(&mut self, ns: u64) {
        self.hist.saturating_record(ns.clamp(1, MAX_TRACKED_NS));
    }

    /// Records `later − earlier` if it is not negative; returns false (and records nothing) when
    /// the clock stamps are out of order, which means a stamp is wrong.
    pub fn record_between(&mut self, earlier_ns: u64, later_ns: u64) -> bool {
        match later_ns.checked_sub(earlier_ns) {
            Some(d) => {
                self.record_ns(d);
                true
            }
            None => false,
        }
    }

    pub fn count(&self) -> u64 {
        self.hist.len()
    }

    pub fn stats(&self) -> LatencyStats {
        let h = &self.hist;
        let q = |p: f64| {
            if h.is_empty() {
                0
            } else {
                h.value_at_quantile(p)
            }
        };
        LatencyStats {
            name: self.name,
            count: h.len(),
            min_ns: if h.is_empty() { 0 } else { h.min() },
            p50_ns: q(0.50),
            p90_ns: q(0.90),
            p99_ns: q(0.99),
            p999_ns: q(0.999),
            max_ns: if h.is_empty() { 0 } else { h.max() },
        }
    }

    /// Adds every value of `other` into `self` (same bounds, so this cannot fail).
    pub fn merge(&mut self, other: &LatencyHistogram) {
        // Both histograms have identical bounds, which is the only failure condition of `add`.
        let _ = self.hist.add(&other.hist);
    }

    pub fn reset(&mut self) {
        self.hist.reset();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_follow_the_recorded_distribution() {
        let mut h = LatencyHistogram::new("flow.pub_to_recv");
        for v in 1..=1000u64 {
            h.record_ns(v * 1000); // 1 .. 1000 µs
        }
        let s = h.stats();
        assert_eq!(s.count, 1000);
        assert_eq!(s.name.as_str(), "flow.pub_to_recv");
        // 3 significant digits: within 0.1 %.
        assert!((s.p50_ns as f64 - 500_000.0).abs() <= 500.0, "{}", s.p50_ns);
        assert!(
            (s.p99_ns as f64 - 990_000.0).abs() <= 1000.0,
            "{}",
            s.p99_ns
        );
        assert!((s.max_ns as f64 - 1_000_000.0).abs() <= 1000.0);
        assert!(s.min_ns >= 999 && s.min_ns <= 1000);
    }

    #[test]
    fn out_of_order_stamps_are_refused_and_huge_values_saturate() {
        let mut h = LatencyHistogram::new("x");
        assert!(!h.record_between(10, 5));
        assert_eq!(h.count(), 0);
        h.record_ns(u64::MAX);
        assert_eq!(h.count(), 1);
        assert!(h.stats().max_ns >= MAX_TRACKED_NS / 2);
        assert_eq!(LatencyHistogram::new("e").stats().p99_ns, 0);
    }
}
