//! Sequence-gap accounting for one stream, as seen by one subscriber.

use crate::msg::SampleHeader;

/// Counts samples, sequence gaps and publisher changes of one stream.
///
/// A new publisher is recognised by a new `producer_pid` or by a sequence number going back
/// (a restarted producer starts at 0): that is a restart, not a gap.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqTracker {
    pub samples: u64,
    /// Samples missing inside one publisher's stream.
    pub gaps: u64,
    /// Distinct publisher runs seen (1 after the first sample).
    pub publishers_seen: u64,
    /// Samples whose sequence number did not advance (duplicates).
    pub duplicates: u64,
    last: Option<(u32, u64)>,
}

/// What one sample meant for the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqEvent {
    /// The next sample of the same publisher.
    InOrder,
    /// `missing` samples were skipped before this one.
    Gap { missing: u64 },
    /// A new publisher (or a restart of the old one) began.
    NewPublisher,
    /// Same publisher, sequence number not advancing.
    Duplicate,
}

impl SeqTracker {
    pub fn observe(&mut self, h: &SampleHeader) -> SeqEvent {
        self.samples += 1;
        let ev = match self.last {
            None => SeqEvent::NewPublisher,
            Some((pid, _)) if pid != h.producer_pid => SeqEvent::NewPublisher,
            Some((_, last)) if h.seq == last => SeqEvent::Duplicate,
            // A restart under the same pid (pids are reused) shows as the sequence going back to 0.
            Some((_, last)) if h.seq < last => SeqEvent::NewPublisher,
            Some((_, last)) if h.seq == last + 1 => SeqEvent::InOrder,
            Some((_, last)) => SeqEvent::Gap {
                missing: h.seq - last - 1,
            },
        };
        match ev {
            SeqEvent::NewPublisher => self.publishers_seen += 1,
            SeqEvent::Gap { missing } => self.gaps += missing,
            SeqEvent::Duplicate => self.duplicates += 1,
            SeqEvent::InOrder => {}
        }
        if ev != SeqEvent::Duplicate {
            self.last = Some((h.producer_pid, h.seq));
        }
        ev
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(pid: u32, seq: u64) -> SampleHeader {
        SampleHeader {
            seq,
            producer_pid: pid,
            ..Default::default()
        }
    }

    #[test]
    fn gaps_restarts_and_duplicates_are_told_apart() {
        let mut t = SeqTracker::default();
        assert_eq!(t.observe(&h(10, 0)), SeqEvent::NewPublisher);
        assert_eq!(t.observe(&h(10, 1)), SeqEvent::InOrder);
        assert_eq!(t.observe(&h(10, 4)), SeqEvent::Gap { missing: 2 });
        assert_eq!(t.observe(&h(10, 4)), SeqEvent::Duplicate);
        assert_eq!(t.observe(&h(11, 0)), SeqEvent::NewPublisher); // swapped producer
        assert_eq!(t.observe(&h(11, 0)), SeqEvent::Duplicate);
        assert_eq!(t.observe(&h(11, 1)), SeqEvent::InOrder);
        assert_eq!(t.observe(&h(11, 0)), SeqEvent::NewPublisher); // same pid restarted
        assert_eq!(
            (t.samples, t.gaps, t.publishers_seen, t.duplicates),
            (8, 2, 3, 2)
        );
    }
}
