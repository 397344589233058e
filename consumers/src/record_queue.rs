//! The hand-over between the logger's receive loop and its writer thread: preallocated,
//! lock-free, allocation-free after construction, and never blocking.
//!
//! Every buffer is allocated up front and circulates: the receive loop takes a free buffer,
//! copies the sample's bytes into it (the one copy the logger makes) and pushes it onto the
//! `filled` queue; the writer thread pops it, writes it to the file and returns it to its free
//! pool. Two size classes keep memory proportional to what is logged: stream samples and fusion states (≤ 864 bytes,
//! [`SMALL_BYTES`]) and health reports (4216 bytes, [`LARGE_BYTES`]). One `filled` queue keeps the
//! records in receive order. When a pool is empty the sample is refused and the caller counts it
//! ([`Overflow`]): nothing is dropped silently.

use crossbeam::queue::ArrayQueue;
use shm_types::{
    FlowSample, FusedPose, FusionState, GnssFix, GroundTruth, Health, MagSample, WheelOdom,
};

/// Capacity of a small buffer: the largest stream sample.
pub const SMALL_BYTES: usize = max_of(&[
    size_of::<GnssFix>(),
    size_of::<FlowSample>(),
    size_of::<MagSample>(),
    size_of::<WheelOdom>(),
    size_of::<FusedPose>(),
    size_of::<GroundTruth>(),
    size_of::<FusionState>(),
]);
/// Capacity of a large buffer: a health report.
pub const LARGE_BYTES: usize = size_of::<Health>();

const fn max_of(v: &[usize]) -> usize {
    let mut m = 0;
    let mut i = 0;
    while i < v.len() {
        if v[i] > m {
            m = v[i];
        }
        i += 1;
    }
    m
}

/// Where a record goes and its MCAP message header fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordMeta {
    /// Index of the logged service (the writer maps it to its MCAP channel).
    pub service: u16,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub seq: u64,
}

#[derive(Debug)]
enum Buf {
    Small(Box<[u8; SMALL_BYTES]>),
    Large(Box<[u8; LARGE_BYTES]>),
}

/// One sample on its way to the file.
#[derive(Debug)]
pub struct Record {
    pub meta: RecordMeta,
    len: usize,
    buf: Buf,
}

impl Record {
    /// The sample's bytes.
    pub fn bytes(&self) -> &[u8] {
        match &self.buf {
            Buf::Small(b) => &b[..self.len],
            Buf::Large(b) => &b[..self.len],
        }
    }
}

/// Why a sample was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Overflow {
    /// No free buffer of the needed size: the writer is behind (counted by the caller).
    QueueFull,
    /// The sample is larger than any buffer (cannot happen for the pipeline's types).
    TooLarge,
}

#[derive(Debug)]
pub struct RecordQueue {
    filled: ArrayQueue<Record>,
    free_small: ArrayQueue<Box<[u8; SMALL_BYTES]>>,
    free_large: ArrayQueue<Box<[u8; LARGE_BYTES]>>,
}

impl RecordQueue {
    /// Allocates every buffer now: `small` stream buffers and `large` health buffers (each ≥ 1).
    pub fn new(small: usize, large: usize) -> Self {
        let (small, large) = (small.max(1), large.max(1));
        let free_small = ArrayQueue::new(small);
        for _ in 0..small {
            let _ = free_small.push(Box::new([0u8; SMALL_BYTES]));
        }
        let free_large = ArrayQueue::new(large);
        for _ in 0..large {
            let _ = free_large.push(Box::new([0u8; LARGE_BYTES]));
        }
        Self {
            filled: ArrayQueue::new(small + large),
            free_small,
            free_large,
        }
    }

    /// Copies `bytes` into a free buffer and queues it (receive side; never blocks).
    pub fn push(&self, meta: RecordMeta, bytes: &[u8]) -> Result<(), Overflow> {
        let len = bytes.len();
        let buf = if len <= SMALL_BYTES {
            let mut b = self.free_small.pop().ok_or(Overflow::QueueFull)?;
            b[..len].copy_from_slice(bytes);
            Buf::Small(b)
        } else if len <= LARGE_BYTES {
            let mut b = self.free_large.pop().ok_or(Overflow::QueueFull)?;
            b[..len].copy_from_slice(bytes);
            Buf::Large(b)
        } else {
            return Err(Overflow::TooLarge);
        };
        // `filled` holds every buffer there is, so this push cannot fail; should it, the buffer
        // goes back to its pool and the sample is reported as an overflow.
        self.filled.push(Record { meta, len, buf }).map_err(|r| {
            self.recycle(r);
            Overflow::QueueFull
        })
    }

    /// The oldest queued record (writer side).
    pub fn pop(&self) -> Option<Record> {
        self.filled.pop()
    }

    /// Returns a written record's buffer to its pool.
    pub fn recycle(&self, r: Record) {
        match r.buf {
            Buf::Small(b) => {
                let _ = self.free_small.push(b);
            }
            Buf::Large(b) => {
                let _ = self.free_large.push(b);
            }
        }
    }

    /// Records waiting for the writer.
    pub fn len(&self) -> usize {
        self.filled.len()
    }

    pub fn is_empty(&self) -> bool {
        self.filled.is_empty()
    }

    /// (small, large) buffer capacity.
    pub fn capacity(&self) -> (usize, usize) {
        (self.free_small.capacity(), self.free_large.capacity())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(service: u16, seq: u64) -> RecordMeta {
        RecordMeta {
            service,
            log_time_ns: seq * 10,
            publish_time_ns: seq * 10 - 1,
            seq,
        }
    }

    #[test]
    fn sizes_cover_every_type() {
        assert_eq!(SMALL_BYTES, 864);
        assert_eq!(LARGE_BYTES, 4216);
    }

    #[test]
    fn overflow_is_refused_per_size_class_and_recovers_after_the_writer_drains() {
        let q = RecordQueue::new(3, 1);
        let small = [7u8; 128];
        let large = [9u8; LARGE_BYTES];
        let mut overflows = 0u64;
        for seq in 1..=5 {
            if q.push(meta(0, seq), &small).is_err() {
                overflows += 1;
            }
        }
        assert_eq!(overflows, 2, "3 buffers: samples 4 and 5 are refused");
        // The large pool is independent.
        assert_eq!(q.push(meta(1, 1), &large), Ok(()));
        assert_eq!(q.push(meta(1, 2), &large), Err(Overflow::QueueFull));
        assert_eq!(
            q.push(meta(1, 3), &[0u8; LARGE_BYTES + 1]),
            Err(Overflow::TooLarge)
        );
        assert_eq!(q.len(), 4);

        // In receive order, bytes intact.
        let mut got = Vec::new();
        while let Some(r) = q.pop() {
            got.push((r.meta.service, r.meta.seq, r.bytes().len(), r.bytes()[0]));
            q.recycle(r);
        }
        assert_eq!(
            got,
            vec![
                (0, 1, 128, 7),
                (0, 2, 128, 7),
                (0, 3, 128, 7),
                (1, 1, LARGE_BYTES, 9)
            ]
        );
        // Buffers are back: pushing works again, a shorter sample after a longer one reads
        // back only its own bytes.
        q.push(meta(0, 6), &[1, 2, 3]).unwrap();
        let r = q.pop().unwrap();
        assert_eq!(r.bytes(), &[1, 2, 3]);
        assert_eq!(r.meta, meta(0, 6));
    }
}
