//! The one replay clock: how every replay backend (flow, mag, odometer, GNSS) maps recorded
//! CLOCK_MONOTONIC times onto the live clock.
//!
//! `t_live = t_rec − t0_rec + t0_live`: `t0_rec` is the recording pipeline's scenario time 0
//! (the capture header's `t0_ns`, which every producer of one recording shares), `t0_live` the
//! replaying pipeline's (`--t0-ns`, which the supervisor gives every process). Captures of one
//! recording therefore come back with their recorded inter-sensor timing, and a replay started
//! into a running pipeline (a restart, a swap) resumes at the current time: records due more
//! than [`CATCH_UP_NS`] before its first poll are skipped and counted, not burst out.
//!
//! A capture without `t0_ns` (older files) or a plain stream maps its first record onto
//! `t0_live` (`replay_t0_in_header` = 0 in health says so). With `restamp = false` the recorded
//! times are kept (offline analysis). Files are parsed before `t0_live`: standalone, `t0_live`
//! defaults to [`REPLAY_LEAD_NS`] after the parse.

use shm_types::Health;
use shm_types::clock::monotonic_ns;

/// Standalone (no `--t0-ns`): scenario time 0 is this long after the file was parsed.
pub const REPLAY_LEAD_NS: u64 = 200_000_000;

/// At its first poll, a replay skips records due longer ago than this (it joined a running
/// pipeline); within it, late records are played at once (the fusion horizon is 200 ms).
pub const CATCH_UP_NS: u64 = 200_000_000;

/// A record played later than this after its due time counts as late.
const LATE_NS: u64 = 1_000_000;

/// The live t0 of a replay: the pipeline's, else [`REPLAY_LEAD_NS`] from now. Call it after
/// parsing the file.
pub fn live_t0_ns(pipeline_t0_ns: Option<u64>) -> u64 {
    pipeline_t0_ns.unwrap_or_else(|| monotonic_ns() + REPLAY_LEAD_NS)
}

/// What happens to a record when the replay is polled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Due {
    /// Not yet: wait for it.
    Later,
    /// Play it now, stamped with this live time.
    Now(u64),
    /// Before the replay joined the pipeline: skipped (counted).
    Skip,
}

/// Maps recorded times onto the live clock and measures how well the replay keeps to it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReplayClock {
    /// `t_live − t_rec`.
    shift_ns: i128,
    /// Where the recording's t0 plays.
    t0_live_ns: u64,
    restamp: bool,
    t0_in_header: bool,
    /// After the first poll, nothing is skipped any more.
    started: bool,
    played: u64,
    late_max_ns: u64,
    late: u64,
    skipped_before_start: u64,
}

impl ReplayClock {
    /// `recorded_t0_ns`: the header's `t0_ns` (`t0_in_header`), else the first record's time.
    /// With `restamp = false` the recorded times are kept.
    pub fn new(recorded_t0_ns: u64, t0_in_header: bool, live_t0_ns: u64, restamp: bool) -> Self {
        Self {
            shift_ns: if restamp {
                live_t0_ns as i128 - recorded_t0_ns as i128
            } else {
                0
            },
            t0_live_ns: if restamp { live_t0_ns } else { recorded_t0_ns },
            restamp,
            t0_in_header,
            started: false,
            played: 0,
            late_max_ns: 0,
            late: 0,
            skipped_before_start: 0,
        }
    }

    /// The live time of a recorded time (saturating: a capture's times are input).
    pub fn live_ns(&self, t_rec_ns: u64) -> u64 {
        (t_rec_ns as i128 + self.shift_ns).clamp(0, u64::MAX as i128) as u64
    }

    /// `t_live − t_rec`: the same for every replay of one recording in one pipeline.
    pub fn shift_ns(&self) -> i128 {
        self.shift_ns
    }

    /// Where the recording's t0 plays on the live clock (a capture of the replay records it).
    pub fn t0_live_ns(&self) -> u64 {
        self.t0_live_ns
    }

    /// What to do with the record recorded at `t_rec_ns` in a poll at `now_ns`.
    pub fn due(&mut self, t_rec_ns: u64, now_ns: u64) -> Due {
        let t = self.live_ns(t_rec_ns);
        if t > now_ns {
            return Due::Later;
        }
        let late = now_ns - t;
        if self.restamp && !self.started && late > CATCH_UP_NS {
            self.skipped_before_start += 1;
            return Due::Skip;
        }
        self.played += 1;
        if self.restamp {
            self.late_max_ns = self.late_max_ns.max(late);
            self.late += (late > LATE_NS) as u64;
        }
        Due::Now(t)
    }

    /// Ends a poll: from now on every record is played, however late.
    pub fn polled(&mut self) {
        self.started = true;
    }

    pub fn skipped_before_start(&self) -> u64 {
        self.skipped_before_start
    }

    pub fn late_max_ns(&self) -> u64 {
        self.late_max_ns
    }

    /// The clock's part of health: the shift (equal across the sensors of one recording: their
    /// inter-sensor offsets), how late records were played, what was skipped. Counter names fit
    /// shm-types' `Name24` (at most 23 bytes; a longer one is cut and never found).
    pub fn report(&self, health: &mut Health) {
        health.set_counter(
            "replay_shift_ns",
            self.shift_ns.clamp(i64::MIN as i128, i64::MAX as i128) as i64,
        );
        health.set_counter("replay_t0_in_header", self.t0_in_header as i64);
        health.set_counter("replay_late_max_us", (self.late_max_ns / 1000) as i64);
        health.set_counter("replay_late_over_1ms", self.late as i64);
        health.set_counter("replay_skipped_at_start", self.skipped_before_start as i64);
    }
}

/// A replay's records, in recorded order, and its place in them: what every replay backend
/// walks through on its [`ReplayClock`]. A record whose recorded time goes backwards (an
/// edited or concatenated capture) is passed over and counted: it must not make `t_meas` go
/// backwards downstream.
#[derive(Debug, Clone)]
pub struct ReplayRecords<R> {
    records: Vec<R>,
    /// The recorded time of a record.
    t_rec_ns: fn(&R) -> u64,
    next: usize,
    last_t_rec_ns: Option<u64>,
    out_of_order: u64,
}

impl<R> ReplayRecords<R> {
    pub fn new(records: Vec<R>, t_rec_ns: fn(&R) -> u64) -> Self {
        Self {
            records,
            t_rec_ns,
            next: 0,
            last_t_rec_ns: None,
            out_of_order: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.records.len()
    }

    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Records not yet played (nor passed over).
    pub fn remaining(&self) -> usize {
        self.records.len() - self.next
    }

    /// Every record has been played or passed over.
    pub fn finished(&self) -> bool {
        self.next >= self.records.len()
    }

    /// Records passed over because their recorded time went backwards.
    pub fn out_of_order(&self) -> u64 {
        self.out_of_order
    }

    /// The recorded time of the next record, `None` when none is left.
    pub fn next_t_rec_ns(&self) -> Option<u64> {
        self.records.get(self.next).map(self.t_rec_ns)
    }

    /// The next record to play and its live time: `due` decides from the recorded time (for a
    /// real-time replay, [`ReplayClock::due`]). Records it skips and records out of order are
    /// passed over; `None` when the next record is not due yet ([`Due::Later`]) or none is left.
    pub fn next_due(&mut self, mut due: impl FnMut(u64) -> Due) -> Option<(&R, u64)> {
        while let Some(r) = self.records.get(self.next) {
            let t_rec = (self.t_rec_ns)(r);
            let t = match due(t_rec) {
                Due::Later => return None,
                Due::Skip => {
                    self.next += 1;
                    continue;
                }
                Due::Now(t) => t,
            };
            self.next += 1;
            if self.last_t_rec_ns.is_some_and(|last| t_rec < last) {
                self.out_of_order += 1;
                continue;
            }
            self.last_t_rec_ns = Some(t_rec);
            return Some((r, t));
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::Message;

    const MS: u64 = 1_000_000;

    #[test]
    fn recorded_times_move_by_the_difference_of_the_two_t0s() {
        // Two captures of one recording (t0 = 1000 ms) with different first records.
        let mut flow = ReplayClock::new(1000 * MS, true, 50_000 * MS, true);
        let mut gnss = ReplayClock::new(1000 * MS, true, 50_000 * MS, true);
        assert_eq!(flow.shift_ns(), gnss.shift_ns());
        assert_eq!(flow.due(1000 * MS, 50_000 * MS), Due::Now(50_000 * MS));
        assert_eq!(gnss.due(1100 * MS, 50_000 * MS), Due::Later);
        assert_eq!(gnss.due(1100 * MS, 50_100 * MS), Due::Now(50_100 * MS));
        // Kept times.
        let mut kept = ReplayClock::new(1000 * MS, true, 50_000 * MS, false);
        assert_eq!(kept.live_ns(7), 7);
        assert_eq!(kept.due(7, 8), Due::Now(7));
        // Far-future or far-past stamps saturate instead of wrapping.
        let c = ReplayClock::new(u64::MAX, false, 0, true);
        assert_eq!(c.live_ns(5), 0);
        let c = ReplayClock::new(0, false, u64::MAX - 1, true);
        assert_eq!(c.live_ns(u64::MAX), u64::MAX);
    }

    #[test]
    fn records_out_of_order_and_skipped_ones_are_passed_over() {
        let mut clock = ReplayClock::new(0, true, 1000 * MS, true);
        let mut r = ReplayRecords::new(vec![0, 500 * MS, 400 * MS, 600 * MS, 900 * MS], |t| *t);
        assert_eq!(r.len(), 5);
        // Polled 1.6 s in: the first record is skipped (joined late), 400 ms is out of order,
        // 900 ms is not due yet.
        let now = 1600 * MS;
        let mut played = Vec::new();
        while let Some((&t_rec, t)) = r.next_due(|t_rec| clock.due(t_rec, now)) {
            played.push((t_rec, t));
        }
        clock.polled();
        assert_eq!(played, [(500 * MS, 1500 * MS), (600 * MS, 1600 * MS)]);
        assert_eq!(r.out_of_order(), 1);
        assert_eq!(clock.skipped_before_start(), 1);
        assert_eq!(r.next_t_rec_ns(), Some(900 * MS));
        assert_eq!((r.remaining(), r.finished()), (1, false));
        assert_eq!(
            r.next_due(|t_rec| clock.due(t_rec, 2000 * MS)),
            Some((&(900 * MS), 1900 * MS))
        );
        assert!(r.finished());
        assert_eq!(r.next_due(|_| Due::Now(0)), None);
    }

    #[test]
    fn a_replay_that_joins_late_resumes_at_the_current_time_and_says_how_late_it_plays() {
        let mut c = ReplayClock::new(0, true, 1000 * MS, true);
        // Started 10 s into the run: the first 9.8 s are skipped, the last 200 ms played late.
        let now = 11_000 * MS;
        assert_eq!(c.due(0, now), Due::Skip);
        assert_eq!(c.due(9_700 * MS, now), Due::Skip);
        assert_eq!(c.due(9_900 * MS, now), Due::Now(10_900 * MS));
        c.polled();
        // Later polls never skip.
        assert_eq!(c.due(9_950 * MS, now + 500 * MS), Due::Now(10_950 * MS));
        assert_eq!(c.skipped_before_start(), 2);
        assert_eq!(c.late_max_ns(), 550 * MS);
        let mut h = Health::zeroed();
        c.report(&mut h);
        assert_eq!(h.counter("replay_skipped_at_start"), Some(2));
        assert_eq!(h.counter("replay_late_over_1ms"), Some(2));
        assert_eq!(h.counter("replay_late_max_us"), Some(550_000));
        assert_eq!(h.counter("replay_shift_ns"), Some(1000 * MS as i64));
    }
}
