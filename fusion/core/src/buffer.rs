//! The ordered input buffer: every pushed measurement waits here until the delayed horizon
//! reaches it, in the total order `(t_fuse, sensor, generation, seq)`.
//!
//! A `Vec` allocated once with a fixed capacity (sized from the horizon and the devices'
//! maximum rates) and never grown: insertion is a binary search plus a short move (new inputs
//! land near the end), consumption drains a prefix. No allocation after construction.

use crate::input::{Measurement, Sensor};

/// Device maxima used to size the buffer (Hz): PX4Flow read rate, HMC5883L single-shot,
/// NEO-M8P nav rate, Hall edges at 2 m/s with 16 edges per 1.25 m turn (≈ 26 Hz) with margin.
pub const MAX_RATE_HZ: [u32; 4] = [20, 400, 160, 200];

/// One buffered measurement and the time it is fused at (its measurement time, except for
/// interval averages, which are fused at the interval's midpoint).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Entry {
    pub t_fuse_ns: i64,
    pub m: Measurement,
}

impl Entry {
    pub fn key(&self) -> (i64, Sensor, u32, u64) {
        (
            self.t_fuse_ns,
            self.m.sensor(),
            self.m.generation,
            self.m.seq,
        )
    }
}

/// The buffer is full (inputs far ahead of the steps).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Full;

#[derive(Debug, Clone)]
pub struct InputBuffer {
    entries: Vec<Entry>,
}

impl InputBuffer {
    /// Capacity for `window_ns` of input at the devices' maximum rates.
    pub fn capacity_for(window_ns: i64) -> usize {
        let s = (window_ns.max(0) as f64) * 1e-9;
        let per_s: u32 = MAX_RATE_HZ.iter().sum();
        (libm::ceil(s * f64::from(per_s)) as usize).max(64)
    }

    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            entries: Vec::with_capacity(capacity),
        }
    }

    pub fn capacity(&self) -> usize {
        self.entries.capacity()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Inserts in order. Equal keys cannot occur (duplicates are refused before), but if one
    /// did, it would be placed after its twin, deterministically.
    pub fn insert(&mut self, e: Entry) -> Result<(), Full> {
        if self.entries.len() == self.entries.capacity() {
            return Err(Full);
        }
        let key = e.key();
        let at = self.entries.partition_point(|x| x.key() <= key);
        self.entries.insert(at, e);
        Ok(())
    }

    /// Number of entries due at `t_ns` (fuse time ≤ t).
    pub fn due(&self, t_ns: i64) -> usize {
        self.entries.partition_point(|x| x.t_fuse_ns <= t_ns)
    }

    pub fn get(&self, i: usize) -> Option<&Entry> {
        self.entries.get(i)
    }

    /// Removes the first `n` entries (no allocation).
    pub fn consume(&mut self, n: usize) {
        let n = n.min(self.entries.len());
        self.entries.drain(..n);
    }

    pub fn iter(&self) -> core::slice::Iter<'_, Entry> {
        self.entries.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::input::{MeasurementKind, WheelMeas};

    fn e(t: i64, seq: u64) -> Entry {
        Entry {
            t_fuse_ns: t,
            m: Measurement {
                t_meas_ns: t,
                generation: 0,
                seq,
                kind: MeasurementKind::Wheel(WheelMeas {
                    speed_mps: 0.0,
                    interval_s: 0.0,
                    upper_bound: false,
                    metres_per_edge: 0.1,
                }),
            },
        }
    }

    #[test]
    fn keeps_total_order_and_never_grows() {
        let mut b = InputBuffer::with_capacity(4);
        for (t, s) in [(30, 3), (10, 1), (20, 2), (10, 0)] {
            b.insert(e(t, s)).unwrap();
        }
        assert_eq!(b.insert(e(5, 9)), Err(Full));
        let order: Vec<_> = b.iter().map(|x| (x.t_fuse_ns, x.m.seq)).collect();
        assert_eq!(order, [(10, 0), (10, 1), (20, 2), (30, 3)]);
        assert_eq!(b.due(20), 3);
        b.consume(2);
        assert_eq!(b.get(0).unwrap().t_fuse_ns, 20);
        assert_eq!(b.capacity(), 4);
    }

    #[test]
    fn capacity_covers_the_window_at_max_rates() {
        assert_eq!(InputBuffer::capacity_for(1_000_000_000), 780);
        assert_eq!(InputBuffer::capacity_for(0), 64);
    }
}
