//! Evaluation of the fused pose against ground truth (simulated runs): truth is interpolated at
//! the pose's `t_meas_ns` from a small ring of `sim/truth` samples, and the position and heading
//! errors are accumulated (RMS, max, latest), with the integrity figures: *misleading* poses
//! (flagged `INTEGRITY_OK` while the error exceeds the protection level), poses outside their
//! own 99.9 % ellipse, and the protection level while RTK fixed is trusted (mean, p95, max).
//! Fixed-size arrays only: allocation-free per sample.

use agriloc_scenario::wrap_pi;
use shm_types::{FusedPose, FusionStatus, GroundTruth, Health};

/// Truth samples kept: 4 s at 250 Hz, far more than the pose's delay behind truth.
pub const TRUTH_RING: usize = 1024;
/// Poses waiting for truth to cover their time: 2 s at 250 Hz.
pub const PENDING_POSES: usize = 512;
/// Truth samples further apart than this are not interpolated across (a gap in truth).
pub const MAX_TRUTH_SPACING_NS: u64 = 100_000_000;
/// χ²₂ 99.9 %: a pose whose NEES exceeds it lies outside its own 99.9 % ellipse.
pub const NEES_999_2D: f64 = 13.82;
/// The protection-level histogram: 1 mm bins up to 0.5 m (above: the last bin).
const PL_BINS: usize = 500;

/// A truth point (m, rad).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TruthPoint {
    pub t_ns: u64,
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
}

/// Where a time falls relative to the ring.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Lookup {
    /// Interpolated (or exact) truth.
    At(TruthPoint),
    /// Older than the oldest sample kept, or inside a gap in truth: cannot be evaluated.
    Unavailable,
    /// Newer than the newest sample: truth has not arrived yet.
    NotYet,
}

/// A ring of truth samples in increasing time order.
#[derive(Debug, Clone)]
pub struct TruthRing<const N: usize> {
    buf: [TruthPoint; N],
    /// Index of the oldest sample.
    head: usize,
    len: usize,
    /// Samples refused because they did not advance in time.
    pub out_of_order: u64,
}

impl<const N: usize> Default for TruthRing<N> {
    fn default() -> Self {
        Self {
            buf: [TruthPoint::default(); N],
            head: 0,
            len: 0,
            out_of_order: 0,
        }
    }
}

impl<const N: usize> TruthRing<N> {
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn at(&self, i: usize) -> &TruthPoint {
        &self.buf[(self.head + i) % N]
    }

    pub fn newest(&self) -> Option<&TruthPoint> {
        (self.len > 0).then(|| self.at(self.len - 1))
    }
    pub fn oldest(&self) -> Option<&TruthPoint> {
        (self.len > 0).then(|| self.at(0))
    }

    /// Appends a sample; one that does not advance in time (or is not finite) is refused and
    /// counted. The oldest sample is overwritten when full.
    pub fn push(&mut self, p: TruthPoint) -> bool {
        let finite = p.x_m.is_finite() && p.y_m.is_finite() && p.heading_rad.is_finite();
        if !finite || self.newest().is_some_and(|n| p.t_ns <= n.t_ns) {
            self.out_of_order += 1;
            return false;
        }
        if self.len == N {
            self.buf[self.head] = p;
            self.head = (self.head + 1) % N;
        } else {
            self.buf[(self.head + self.len) % N] = p;
            self.len += 1;
        }
        true
    }

    /// Truth at `t_ns`: linear in position, along the shorter arc in heading.
    pub fn lookup(&self, t_ns: u64) -> Lookup {
        let (Some(old), Some(new)) = (self.oldest(), self.newest()) else {
            return Lookup::NotYet;
        };
        if t_ns > new.t_ns {
            return Lookup::NotYet;
        }
        if t_ns < old.t_ns {
            return Lookup::Unavailable;
        }
        // First index with t >= t_ns (exists: t_ns <= newest).
        let (mut lo, mut hi) = (0usize, self.len - 1);
        while lo < hi {
            let mid = (lo + hi) / 2;
            if self.at(mid).t_ns < t_ns {
                lo = mid + 1;
            } else {
                hi = mid;
            }
        }
        let b = *self.at(lo);
        if b.t_ns == t_ns {
            return Lookup::At(b);
        }
        let a = *self.at(lo - 1); // lo > 0 because t_ns > oldest here
        let span = b.t_ns - a.t_ns;
        if span > MAX_TRUTH_SPACING_NS {
            return Lookup::Unavailable;
        }
        let f = (t_ns - a.t_ns) as f64 / span as f64;
        Lookup::At(TruthPoint {
            t_ns,
            x_m: a.x_m + f * (b.x_m - a.x_m),
            y_m: a.y_m + f * (b.y_m - a.y_m),
            heading_rad: wrap_pi(a.heading_rad + f * wrap_pi(b.heading_rad - a.heading_rad)),
        })
    }
}

/// Running statistics of an error magnitude.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ErrorStats {
    pub count: u64,
    sum_sq: f64,
    pub max: f64,
    /// The most recent error.
    pub last: f64,
}

impl ErrorStats {
    pub fn record(&mut self, e: f64) {
        let e = e.abs();
        self.count += 1;
        self.sum_sq += e * e;
        self.max = self.max.max(e);
        self.last = e;
    }
    pub fn rms(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            (self.sum_sq / self.count as f64).sqrt()
        }
    }
}

/// A pose waiting for truth.
#[derive(Debug, Clone, Copy, Default)]
struct PendingPose {
    t_ns: u64,
    x_m: f64,
    y_m: f64,
    heading_rad: f64,
    /// xx, xy, yy of the position covariance.
    cov_xy: [f64; 3],
    hpl_m: f64,
    integrity_ok: bool,
    rtk_trusted: bool,
}

/// The protection level while RTK fixed is trusted: mean, p95 (1 mm histogram) and max.
#[derive(Debug, Clone)]
pub struct PlStats {
    pub count: u64,
    sum: f64,
    pub max: f64,
    bins: [u32; PL_BINS],
}

impl Default for PlStats {
    fn default() -> Self {
        Self {
            count: 0,
            sum: 0.0,
            max: 0.0,
            bins: [0; PL_BINS],
        }
    }
}

impl PlStats {
    pub fn record(&mut self, pl_m: f64) {
        self.count += 1;
        self.sum += pl_m;
        self.max = self.max.max(pl_m);
        let bin = ((pl_m * 1000.0) as usize).min(PL_BINS - 1);
        self.bins[bin] = self.bins[bin].saturating_add(1);
    }
    pub fn mean(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum / self.count as f64
        }
    }
    /// The upper edge of the bin holding the 95th percentile (m).
    pub fn p95(&self) -> f64 {
        let need = (self.count as f64 * 0.95).ceil() as u64;
        let mut seen = 0u64;
        for (k, n) in self.bins.iter().enumerate() {
            seen += u64::from(*n);
            if seen >= need && need > 0 {
                return (k + 1) as f64 * 1e-3;
            }
        }
        0.0
    }
}

/// Fused pose vs ground truth.
#[derive(Debug, Clone)]
pub struct PoseEvaluator {
    pub truth: TruthRing<TRUTH_RING>,
    pending: [PendingPose; PENDING_POSES],
    pending_head: usize,
    pending_len: usize,
    /// Horizontal position error (m).
    pub position: ErrorStats,
    /// Heading error (rad).
    pub heading: ErrorStats,
    /// Poses that could not be matched with truth (older than the ring, in a truth gap, or
    /// pushed out of the pending queue while truth was missing).
    pub unmatched: u64,
    /// Every pose handed to [`Self::on_pose`].
    pub poses_seen: u64,
    /// Poses with a non-finite position, heading, speed or yaw rate: a broken filter, never
    /// start-up. Counted apart so a test can demand zero.
    pub skipped_nonfinite: u64,
    /// Finite poses fusion did not flag `MODE_OUTPUT_VALID` before its first valid one
    /// (start-up: the filter is not initialised yet).
    pub skipped_startup: u64,
    /// Finite poses not flagged valid after a valid one had been seen (the output was lost).
    pub skipped_not_valid: u64,
    /// Evaluated poses fusion vouched for (`INTEGRITY_OK`), and of those: misleading (error
    /// beyond the protection level) and outside their own 99.9 % ellipse.
    pub integrity_ok: u64,
    pub misleading: u64,
    pub outside_ellipse_999: u64,
    /// Protection level of the poses vouched for while RTK fixed is trusted.
    pub pl_rtk_fixed: PlStats,
    seen_valid: bool,
}

impl Default for PoseEvaluator {
    fn default() -> Self {
        Self {
            truth: TruthRing::default(),
            pending: [PendingPose::default(); PENDING_POSES],
            pending_head: 0,
            pending_len: 0,
            position: ErrorStats::default(),
            heading: ErrorStats::default(),
            unmatched: 0,
            poses_seen: 0,
            skipped_nonfinite: 0,
            skipped_startup: 0,
            skipped_not_valid: 0,
            integrity_ok: 0,
            misleading: 0,
            outside_ellipse_999: 0,
            pl_rtk_fixed: PlStats::default(),
            seen_valid: false,
        }
    }
}

impl PoseEvaluator {
    pub fn on_truth(&mut self, g: &GroundTruth) {
        self.truth.push(TruthPoint {
            t_ns: g.header.t_meas_ns,
            x_m: g.x_m,
            y_m: g.y_m,
            heading_rad: g.heading_rad,
        });
        self.evaluate_pending();
    }

    /// Evaluates a pose now, or once truth covers its time.
    pub fn on_pose(&mut self, p: &FusedPose) {
        self.poses_seen += 1;
        let finite = [p.x_m, p.y_m, p.heading_rad, p.speed_mps, p.yaw_rate_rps]
            .iter()
            .all(|v| v.is_finite());
        if !finite {
            self.skipped_nonfinite += 1;
            return;
        }
        if p.status.flags & FusionStatus::MODE_OUTPUT_VALID == 0 {
            if self.seen_valid {
                self.skipped_not_valid += 1;
            } else {
                self.skipped_startup += 1;
            }
            return;
        }
        self.seen_valid = true;
        let pp = PendingPose {
            t_ns: p.header.t_meas_ns,
            x_m: p.x_m,
            y_m: p.y_m,
            heading_rad: p.heading_rad,
            cov_xy: [p.cov[0], p.cov[1], p.cov[6]],
            hpl_m: p.hpl_m,
            integrity_ok: p.integrity_ok(),
            rtk_trusted: p.status.flags & FusionStatus::INTEGRITY_RTK_TRUSTED != 0,
        };
        if self.pending_len == 0 && self.try_evaluate(&pp) {
            return;
        }
        if self.pending_len == PENDING_POSES {
            // Truth has been missing for 2 s: the oldest pose will never be matched.
            self.pending_head = (self.pending_head + 1) % PENDING_POSES;
            self.pending_len -= 1;
            self.unmatched += 1;
        }
        self.pending[(self.pending_head + self.pending_len) % PENDING_POSES] = pp;
        self.pending_len += 1;
    }

    /// Poses skipped for any reason (non-finite, start-up, not valid).
    pub fn skipped(&self) -> u64 {
        self.skipped_nonfinite + self.skipped_startup + self.skipped_not_valid
    }

    /// Poses waiting for truth.
    pub fn pending(&self) -> usize {
        self.pending_len
    }

    fn evaluate_pending(&mut self) {
        while self.pending_len > 0 {
            let pp = self.pending[self.pending_head];
            if !self.try_evaluate(&pp) {
                break;
            }
            self.pending_head = (self.pending_head + 1) % PENDING_POSES;
            self.pending_len -= 1;
        }
    }

    /// Returns false if truth has not reached the pose's time yet.
    fn try_evaluate(&mut self, pp: &PendingPose) -> bool {
        match self.truth.lookup(pp.t_ns) {
            Lookup::At(t) => {
                let (ex, ey) = (pp.x_m - t.x_m, pp.y_m - t.y_m);
                let e = ex.hypot(ey);
                self.position.record(e);
                self.heading.record(wrap_pi(pp.heading_rad - t.heading_rad));
                if pp.integrity_ok {
                    self.integrity_ok += 1;
                    self.misleading +=
                        u64::from(e.partial_cmp(&pp.hpl_m).is_none_or(|o| o.is_gt()));
                    let [a, b, d] = pp.cov_xy;
                    let det = a * d - b * b;
                    let nees = (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / det;
                    self.outside_ellipse_999 += u64::from(!(det > 0.0 && nees <= NEES_999_2D));
                    if pp.rtk_trusted {
                        self.pl_rtk_fixed.record(pp.hpl_m);
                    }
                }
                true
            }
            Lookup::Unavailable => {
                self.unmatched += 1;
                true
            }
            Lookup::NotYet => false,
        }
    }

    /// Writes the error counters (integers with their unit in the name).
    pub fn report(&self, health: &mut Health) {
        let um = |m: f64| (m * 1e6).round() as i64;
        let mdeg = |r: f64| (r.to_degrees() * 1e3).round() as i64;
        health.set_counter("pose_err_samples", self.position.count as i64);
        health.set_counter("pose_err_rms_um", um(self.position.rms()));
        health.set_counter("pose_err_max_um", um(self.position.max));
        health.set_counter("pose_err_final_um", um(self.position.last));
        health.set_counter("heading_err_rms_mdeg", mdeg(self.heading.rms()));
        health.set_counter("heading_err_max_mdeg", mdeg(self.heading.max));
        health.set_counter("heading_err_final_mdeg", mdeg(self.heading.last));
        health.set_counter("pose_err_unmatched", self.unmatched as i64);
        health.set_counter("pose_err_poses_seen", self.poses_seen as i64);
        health.set_counter("pose_err_nonfinite", self.skipped_nonfinite as i64);
        health.set_counter("pose_err_startup", self.skipped_startup as i64);
        health.set_counter("pose_err_not_valid", self.skipped_not_valid as i64);
        health.set_counter("pose_integrity_ok", self.integrity_ok as i64);
        health.set_counter("pose_misleading", self.misleading as i64);
        health.set_counter("pose_outside_ellipse_999", self.outside_ellipse_999 as i64);
        let pl = &self.pl_rtk_fixed;
        health.set_counter("pl_rtk_fixed_samples", pl.count as i64);
        health.set_counter("pl_rtk_fixed_mean_um", um(pl.mean()));
        health.set_counter("pl_rtk_fixed_p95_um", um(pl.p95()));
        health.set_counter("pl_rtk_fixed_max_um", um(pl.max));
        health.set_counter("truth_samples_kept", self.truth.len() as i64);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::Message;

    fn tp(t_ms: u64, x: f64, y: f64, h: f64) -> TruthPoint {
        TruthPoint {
            t_ns: t_ms * 1_000_000,
            x_m: x,
            y_m: y,
            heading_rad: h,
        }
    }

    #[test]
    fn interpolates_position_linearly_and_heading_across_pi() {
        let mut r: TruthRing<8> = TruthRing::default();
        assert_eq!(r.lookup(5), Lookup::NotYet);
        r.push(tp(0, 0.0, 0.0, 3.10));
        r.push(tp(4, 0.004, 0.008, -3.10)); // heading crossed ±π
        r.push(tp(8, 0.008, 0.016, -3.00));
        match r.lookup(1_000_000) {
            Lookup::At(p) => {
                assert!((p.x_m - 0.001).abs() < 1e-15);
                assert!((p.y_m - 0.002).abs() < 1e-15);
                // 3.10 + 0.25 · (2π − 6.20) = 3.10 + 0.0208…, wrapped near π, not near 0.
                let expect = wrap_pi(3.10 + 0.25 * wrap_pi(-3.10 - 3.10));
                assert!((p.heading_rad - expect).abs() < 1e-12);
                assert!(p.heading_rad.abs() > 3.1);
            }
            o => panic!("{o:?}"),
        }
        assert_eq!(r.lookup(4_000_000), Lookup::At(tp(4, 0.004, 0.008, -3.10)));
        assert_eq!(r.lookup(8_000_001), Lookup::NotYet);
        // Not advancing: refused.
        assert!(!r.push(tp(8, 1.0, 1.0, 0.0)));
        assert_eq!(r.out_of_order, 1);
    }

    #[test]
    fn ring_keeps_the_newest_and_refuses_gaps() {
        let mut r: TruthRing<4> = TruthRing::default();
        for k in 0..6u64 {
            r.push(tp(k * 4, k as f64, 0.0, 0.0));
        }
        assert_eq!(r.len(), 4);
        assert_eq!(r.oldest().unwrap().t_ns, 8_000_000);
        assert_eq!(r.lookup(7_000_000), Lookup::Unavailable);
        match r.lookup(18_000_000) {
            Lookup::At(p) => assert!((p.x_m - 4.5).abs() < 1e-12),
            o => panic!("{o:?}"),
        }
        r.push(tp(20 + 500, 0.0, 0.0, 0.0)); // 500 ms gap
        assert_eq!(r.lookup(300_000_000), Lookup::Unavailable);
    }

    fn pose(t_ms: u64, x: f64, y: f64, h: f64) -> FusedPose {
        let mut p = FusedPose::zeroed();
        p.header.t_meas_ns = t_ms * 1_000_000;
        p.x_m = x;
        p.y_m = y;
        p.heading_rad = h;
        p.status.flags = FusionStatus::MODE_OUTPUT_VALID
            | FusionStatus::INTEGRITY_OK
            | FusionStatus::INTEGRITY_RTK_TRUSTED;
        p.cov[0] = 0.01f64.powi(2);
        p.cov[6] = 0.01f64.powi(2);
        p.hpl_m = 0.035;
        p
    }

    fn truth(t_ms: u64, x: f64, y: f64, h: f64) -> GroundTruth {
        let mut g = GroundTruth::zeroed();
        g.header.t_meas_ns = t_ms * 1_000_000;
        g.x_m = x;
        g.y_m = y;
        g.heading_rad = h;
        g
    }

    #[test]
    fn error_statistics_over_a_straight_run() {
        let mut ev = PoseEvaluator::default();
        // Truth at 250 Hz along x at 1 m/s; poses at t = 2 ms + 4k (between truth samples),
        // 3 cm left of and then 4 cm ahead of truth, heading off by 1°.
        for k in 0..100u64 {
            ev.on_truth(&truth(4 * k, 0.004 * k as f64, 0.0, 0.0));
        }
        let mut expect_sq = 0.0;
        for k in 0..50u64 {
            let t = 4 * k + 2;
            let xt = 0.001 * t as f64;
            let (dx, dy) = if k < 25 { (0.0, 0.03) } else { (0.04, 0.0) };
            ev.on_pose(&pose(t, xt + dx, dy, 1f64.to_radians()));
            expect_sq += dx * dx + dy * dy;
        }
        assert_eq!(ev.position.count, 50);
        assert!((ev.position.rms() - (expect_sq / 50.0f64).sqrt()).abs() < 1e-9);
        assert!((ev.position.max - 0.04).abs() < 1e-9);
        assert!((ev.position.last - 0.04).abs() < 1e-9);
        assert!((ev.heading.rms() - 1f64.to_radians()).abs() < 1e-12);

        let mut h = Health::zeroed();
        ev.report(&mut h);
        assert_eq!(h.counter("pose_err_samples"), Some(50));
        assert_eq!(h.counter("pose_err_max_um"), Some(40_000));
        assert_eq!(h.counter("pose_err_final_um"), Some(40_000));
        assert_eq!(h.counter("pose_err_rms_um"), Some(35_355)); // sqrt((25·9 + 25·16)/50) cm
        assert_eq!(h.counter("heading_err_final_mdeg"), Some(1000));
        // σ 1 cm, PL 3.5 cm: the 4 cm errors are misleading and outside the 99.9 % ellipse
        // (NEES 16 > 13.82); the 3 cm ones are neither (NEES 9).
        assert_eq!(ev.integrity_ok, 50);
        assert_eq!(ev.misleading, 25);
        assert_eq!(ev.outside_ellipse_999, 25);
        assert_eq!(h.counter("pose_misleading"), Some(25));
        assert_eq!(h.counter("pl_rtk_fixed_samples"), Some(50));
        assert_eq!(h.counter("pl_rtk_fixed_max_um"), Some(35_000));
        assert_eq!(h.counter("pl_rtk_fixed_p95_um"), Some(36_000));
    }

    #[test]
    fn poses_ahead_of_truth_wait_and_invalid_ones_are_skipped() {
        let mut ev = PoseEvaluator::default();
        ev.on_truth(&truth(0, 0.0, 0.0, 0.0));
        ev.on_pose(&pose(2, 0.05, 0.0, 0.0)); // truth up to 0 ms only
        let mut invalid = pose(3, 9.0, 9.0, 0.0);
        invalid.status.flags = 0;
        ev.on_pose(&invalid);
        assert_eq!(
            (ev.pending(), ev.position.count, ev.skipped_not_valid),
            (1, 0, 1)
        );
        ev.on_truth(&truth(4, 0.0, 0.0, 0.0));
        assert_eq!((ev.pending(), ev.position.count), (0, 1));
        assert!((ev.position.last - 0.05).abs() < 1e-12);
        // A pose older than every truth sample kept cannot be matched.
        let mut ev2 = PoseEvaluator::default();
        ev2.on_truth(&truth(100, 0.0, 0.0, 0.0));
        ev2.on_pose(&pose(50, 0.0, 0.0, 0.0));
        assert_eq!(ev2.unmatched, 1);
    }

    #[test]
    fn skipped_poses_are_counted_by_reason() {
        let mut ev = PoseEvaluator::default();
        ev.on_truth(&truth(0, 0.0, 0.0, 0.0));
        ev.on_truth(&truth(100, 0.0, 0.0, 0.0));
        let mut startup = pose(1, 0.0, 0.0, 0.0);
        startup.status.flags = 0;
        ev.on_pose(&startup);
        ev.on_pose(&startup);
        ev.on_pose(&pose(2, 0.0, 0.0, 0.0)); // first valid pose
        ev.on_pose(&startup); // valid output lost later: not start-up
        let mut nan = pose(3, f64::NAN, 0.0, 0.0);
        ev.on_pose(&nan);
        nan.x_m = 0.0;
        nan.speed_mps = f64::INFINITY; // valid flag set, but a non-finite speed
        ev.on_pose(&nan);
        assert_eq!(ev.poses_seen, 6);
        assert_eq!(ev.position.count, 1);
        assert_eq!(
            (
                ev.skipped_startup,
                ev.skipped_not_valid,
                ev.skipped_nonfinite
            ),
            (2, 1, 2)
        );
        assert_eq!(ev.skipped(), 5);
        let mut h = Health::zeroed();
        ev.report(&mut h);
        assert_eq!(h.counter("pose_err_poses_seen"), Some(6));
        assert_eq!(h.counter("pose_err_nonfinite"), Some(2));
        assert_eq!(h.counter("pose_err_startup"), Some(2));
        assert_eq!(h.counter("pose_err_not_valid"), Some(1));
    }
}
