//! Consistency across sources, and measurement noise that matches what the innovations show.
//!
//! * **Speed cross-check** ([`SpeedMonitor`]): flow, wheel and GNSS velocity each give the
//!   reference point's forward speed *from their own reading* (not from the filter). Every
//!   `tick_s` the pairwise normalised differences `d = (s_i − s_j)/σ_ij` go into fixed windows;
//!   a pair disagrees when its windowed NIS Σd² exceeds χ²(n, 99.9 %) or its one-signed sum
//!   |Σd|/√n exceeds `one_sided_z` (a small persistent offset). A source that disagrees with
//!   both others while they agree is **isolated** (not fused until it agrees again for
//!   `release_s`); when sources disagree and none can be singled out, that is a **conflict**:
//!   the speed covariance is inflated to cover the disagreement and `INTEGRITY_CONFLICT` is
//!   set. This replaces "whichever arrived first wins" (the wheel's slip test against the
//!   flow speed, which rejected a good wheel against a frozen flow sensor).
//! * **Frozen sensor**: a flow reading bit-identical for `frozen_s` while another source says
//!   the robot moves is isolated at once, even with only two sources: a PX4Flow at rest reads
//!   exact zeros, but not while the wheel turns and GNSS moves.
//! * **Adaptive noise** ([`AdaptiveNoise`], innovation-based adaptive estimation, Mohamed &
//!   Schwarz 1999): over a fixed window, `R̂ = mean(ν²) − mean(h P hᵀ)`; the nominal noise is
//!   multiplied by `R̂ / mean(r)` bounded to [1, `max_factor`]. Used where the noise depends on
//!   what the model cannot see: tilt on the level magnetometer, texture and light on the flow,
//!   soil on the wheel.
//!
//! Everything is fixed-size and allocation-free; sums are recomputed over the window in a fixed
//! order, so the result is bit-identical for the same inputs.

use crate::config::{AdaptiveConfig, ConsistencyConfig, s_to_ns};

/// The sources of the forward speed of the reference point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpeedSource {
    Flow = 0,
    Wheel = 1,
    Gnss = 2,
}

impl SpeedSource {
    pub const ALL: [SpeedSource; 3] = [Self::Flow, Self::Wheel, Self::Gnss];

    pub fn index(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Flow => "flow",
            Self::Wheel => "wheel",
            Self::Gnss => "gnss",
        }
    }
}

/// The pairs compared, and for each source the pair that does not involve it.
const PAIRS: [(usize, usize); 3] = [(0, 1), (0, 2), (1, 2)];
const OTHER_PAIR: [usize; 3] = [2, 1, 0];

/// Entries a pair window can hold.
pub const PAIR_WINDOW_CAP: usize = 32;

/// A single flow comparison this many σ off a trusted source (or a stalled / bit-identical
/// reading while another source moves) is the first sign of a flow fault: long before the
/// window convicts it, the filter may already follow it (a frozen flow drags the state's speed
/// to 0 within one decimation), so no pose is vouched for meanwhile ([`SpeedMonitor::flow_suspect`]).
const SUSPECT_Z: f64 = 4.0;

/// One source's newest speed reading.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Witness {
    t_ns: i64,
    speed_mps: f64,
    var: f64,
    /// Increments with every new reading (a pair is compared only on news).
    serial: u32,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct PairWindow {
    t_ns: [i64; PAIR_WINDOW_CAP],
    d: [f64; PAIR_WINDOW_CAP],
    delta_mps: [f64; PAIR_WINDOW_CAP],
    head: usize,
    len: usize,
    /// Serials of the two witnesses at the last entry.
    serials: (u32, u32),
}

impl Default for PairWindow {
    fn default() -> Self {
        Self {
            t_ns: [i64::MIN; PAIR_WINDOW_CAP],
            d: [0.0; PAIR_WINDOW_CAP],
            delta_mps: [0.0; PAIR_WINDOW_CAP],
            head: 0,
            len: 0,
            serials: (u32::MAX, u32::MAX),
        }
    }
}

/// What a pair window says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairVerdict {
    /// Too few recent comparisons.
    Unknown,
    Agree,
    Disagree,
}

/// χ²(n) quantile at 99.9 %, n = 1..=32 (the standard table).
const CHI2_999: [f64; PAIR_WINDOW_CAP] = [
    10.828, 13.816, 16.266, 18.467, 20.515, 22.458, 24.322, 26.124, 27.877, 29.588, 31.264, 32.909,
    34.528, 36.123, 37.697, 39.252, 40.790, 42.312, 43.820, 45.315, 46.797, 48.268, 49.728, 51.179,
    52.620, 54.052, 55.476, 56.892, 58.301, 59.703, 61.098, 62.487,
];

fn chi2_999(n: usize) -> f64 {
    CHI2_999[n.clamp(1, PAIR_WINDOW_CAP) - 1]
}

impl PairWindow {
    fn push(&mut self, t_ns: i64, d: f64, delta: f64) {
        self.t_ns[self.head] = t_ns;
        self.d[self.head] = d;
        self.delta_mps[self.head] = delta;
        self.head = (self.head + 1) % PAIR_WINDOW_CAP;
        self.len = (self.len + 1).min(PAIR_WINDOW_CAP);
    }

    /// The newest entry's Δ, if it is within `window_ns` before `t_ns`.
    fn newest(&self, t_ns: i64, window_ns: i64) -> Option<f64> {
        self.newest_entry(t_ns, window_ns).map(|(_, delta)| delta)
    }

    /// The newest entry's (d, Δ), if it is within `window_ns` before `t_ns`.
    fn newest_entry(&self, t_ns: i64, window_ns: i64) -> Option<(f64, f64)> {
        if self.len == 0 {
            return None;
        }
        let k = (self.head + PAIR_WINDOW_CAP - 1) % PAIR_WINDOW_CAP;
        (t_ns - self.t_ns[k] <= window_ns).then_some((self.d[k], self.delta_mps[k]))
    }

    /// (n, Σd², Σd, mean Δ) over the entries within `window_ns` before `t_ns`, oldest first.
    fn stats(&self, t_ns: i64, window_ns: i64) -> (usize, f64, f64, f64) {
        let start = (self.head + PAIR_WINDOW_CAP - self.len) % PAIR_WINDOW_CAP;
        let (mut n, mut s2, mut s1, mut sd) = (0usize, 0.0, 0.0, 0.0);
        for i in 0..self.len {
            let k = (start + i) % PAIR_WINDOW_CAP;
            if t_ns - self.t_ns[k] <= window_ns {
                n += 1;
                s2 += self.d[k] * self.d[k];
                s1 += self.d[k];
                sd += self.delta_mps[k];
            }
        }
        let mean_delta = if n > 0 { sd / n as f64 } else { 0.0 };
        (n, s2, s1, mean_delta)
    }
}

/// What the monitor concluded at a tick, for the filter to act on.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickResult {
    /// A source was isolated at this tick: its index, the speed of the remaining sources it
    /// disagreed with (mean of the trusted witnesses), and how long it had disagreed (s).
    pub newly_isolated: Option<(usize, f64, f64)>,
    /// While in conflict: the speed disagreement to cover (m/s), else 0.
    pub conflict_delta_mps: f64,
}

/// Cross-source speed consistency, isolation and conflict.
#[derive(Debug, Clone)]
pub struct SpeedMonitor {
    cfg: ConsistencyConfig,
    tick_ns: i64,
    window_ns: i64,
    release_ns: i64,
    frozen_ns: i64,
    stall_ns: i64,
    conflict_hold_ns: i64,
    max_age_ns: [i64; 3],
    witness: [Option<Witness>; 3],
    pairs: [PairWindow; 3],
    t_next_tick_ns: i64,
    /// Consecutive ticks each source was the odd one out, and since when.
    outlier_ticks: [u32; 3],
    outlier_since_ns: [i64; 3],
    /// Per source: isolated (not fused), and since when its pairs all agree again.
    pub isolated: [bool; 3],
    agree_since_ns: [i64; 3],
    /// Times each source was isolated.
    pub isolations: [u32; 3],
    /// Flow velocity readings bit-identical since (first time, newest time, the reading);
    /// the same for its gyro. (The newest time, not the tick's: a dropout is no reading, not a
    /// frozen one.)
    flow_same_since: Option<(i64, i64, [u64; 2])>,
    gyro_same_since: Option<(i64, i64, u64)>,
    /// Since when the flow has read a small fraction of what the trusted moving sources read
    /// (a frozen image pair whose gyro compensation still varies).
    flow_stalled_since: Option<i64>,
    /// When each source was last isolated (a frozen flow is released only once its reading
    /// has changed since).
    isolated_at_ns: [i64; 3],
    pub flow_frozen: bool,
    /// The whole PX4Flow frame is frozen (velocity and gyro): its gyro is not used either.
    pub gyro_frozen: bool,
    /// Last tick that found a conflict, and the disagreement then.
    t_last_conflict_ns: i64,
    conflict_delta_mps: f64,
    /// Conflict episodes.
    pub conflicts: u32,
    /// Last tick that saw a sign of a flow fault while the flow was still trusted.
    t_flow_suspect_ns: i64,
    /// The verdict of each pair at the last tick (flow–wheel, flow–gnss, wheel–gnss).
    pub verdicts: [PairVerdict; 3],
}

impl SpeedMonitor {
    pub fn new(cfg: &ConsistencyConfig) -> Self {
        Self {
            tick_ns: s_to_ns(cfg.tick_s),
            window_ns: s_to_ns(cfg.window_s),
            release_ns: s_to_ns(cfg.release_s),
            frozen_ns: s_to_ns(cfg.frozen_s),
            stall_ns: s_to_ns(cfg.stall_s),
            conflict_hold_ns: s_to_ns(cfg.conflict_hold_s),
            max_age_ns: [
                s_to_ns(cfg.flow_max_age_s),
                s_to_ns(cfg.wheel_max_age_s),
                s_to_ns(cfg.gnss_max_age_s),
            ],
            witness: [None; 3],
            pairs: [PairWindow::default(); 3],
            t_next_tick_ns: i64::MIN,
            outlier_ticks: [0; 3],
            outlier_since_ns: [i64::MIN; 3],
            isolated: [false; 3],
            agree_since_ns: [i64::MIN; 3],
            isolated_at_ns: [i64::MIN; 3],
            isolations: [0; 3],
            flow_same_since: None,
            gyro_same_since: None,
            flow_stalled_since: None,
            flow_frozen: false,
            gyro_frozen: false,
            t_last_conflict_ns: i64::MIN,
            conflict_delta_mps: 0.0,
            conflicts: 0,
            t_flow_suspect_ns: i64::MIN,
            verdicts: [PairVerdict::Unknown; 3],
            cfg: cfg.clone(),
        }
    }

    pub fn enabled(&self) -> bool {
        self.cfg.enabled
    }

    /// Whether `s` is isolated (its measurements must not be fused).
    pub fn is_isolated(&self, s: SpeedSource) -> bool {
        self.cfg.enabled && self.isolated[s.index()]
    }

    /// True while a conflict (no source isolable) was found within `conflict_hold_s`.
    pub fn in_conflict(&self, t_ns: i64) -> bool {
        self.t_last_conflict_ns != i64::MIN
            && t_ns.saturating_sub(self.t_last_conflict_ns) <= self.conflict_hold_ns
    }

    /// True within `conflict_hold_s` of a sign that the (still trusted) flow is wrong: one
    /// comparison with a trusted source beyond [`SUSPECT_Z`] σ, or a stalled or bit-identical
    /// reading while another source moves. The filter may already follow it, so the pose is
    /// not vouched for until the window clears or isolates it.
    pub fn flow_suspect(&self, t_ns: i64) -> bool {
        self.cfg.enabled
            && !self.isolated[0]
            && self.t_flow_suspect_ns != i64::MIN
            && t_ns.saturating_sub(self.t_flow_suspect_ns) <= self.conflict_hold_ns
    }

    /// Extra variance (m²/s²) the speed sources get while in conflict: half the disagreement.
    pub fn conflict_var(&self, t_ns: i64) -> f64 {
        if self.in_conflict(t_ns) {
            let h = 0.5 * self.conflict_delta_mps;
            h * h
        } else {
            0.0
        }
    }

    /// A source's own reading of the reference-point speed, with its variance (without
    /// tolerances: those are added here).
    pub fn observe(&mut self, s: SpeedSource, t_ns: i64, speed_mps: f64, var: f64) {
        if !(speed_mps.is_finite() && var.is_finite() && var >= 0.0) {
            return;
        }
        let tol = self.cfg.relative_tolerance * speed_mps;
        let floor = self.cfg.speed_floor_mps;
        let serial = self.witness[s.index()].map_or(0, |w| w.serial.wrapping_add(1));
        self.witness[s.index()] = Some(Witness {
            t_ns,
            speed_mps,
            var: var + tol * tol + floor * floor,
            serial,
        });
    }

    /// One raw flow sample (both axes and the gyro), for the frozen-output test.
    pub fn observe_flow_raw(&mut self, t_ns: i64, v: [f64; 2], yaw_rate_rps: f64) {
        let bits = [v[0].to_bits(), v[1].to_bits()];
        match &mut self.flow_same_since {
            Some((_, last, b)) if *b == bits => *last = t_ns,
            _ => self.flow_same_since = Some((t_ns, t_ns, bits)),
        }
        // A repeat while another source moves is a sign at once, before this sample is fused
        // (the next tick may come after the filter has followed it for 50 ms).
        if self.cfg.enabled
            && !self.isolated[0]
            && self
                .flow_same_since
                .is_some_and(|(since, last, _)| last > since)
            && self.moving_elsewhere(t_ns)
        {
            self.t_flow_suspect_ns = t_ns;
        }
        let g = yaw_rate_rps.to_bits();
        match &mut self.gyro_same_since {
            Some((_, last, b)) if *b == g => *last = t_ns,
            _ => self.gyro_same_since = Some((t_ns, t_ns, g)),
        }
    }

    /// A trusted wheel or GNSS reading says the robot moves (beyond 3 σ of its own noise).
    fn moving_elsewhere(&self, t_ns: i64) -> bool {
        [1, 2].iter().any(|&k| {
            !self.isolated[k]
                && self.fresh(k, t_ns).is_some_and(|w| {
                    let v = w.speed_mps.abs();
                    v >= self.cfg.moving_speed_mps && v * v >= 9.0 * w.var
                })
        })
    }

    fn fresh(&self, i: usize, t_ns: i64) -> Option<Witness> {
        self.witness[i].filter(|w| t_ns - w.t_ns <= self.max_age_ns[i])
    }

    /// Runs the cross-check if a tick is due at `t_ns` (filter time).
    pub fn tick(&mut self, t_ns: i64) -> TickResult {
        let mut out = TickResult::default();
        if !self.cfg.enabled {
            return out;
        }
        if self.t_next_tick_ns != i64::MIN && t_ns < self.t_next_tick_ns {
            out.conflict_delta_mps = if self.in_conflict(t_ns) {
                self.conflict_delta_mps
            } else {
                0.0
            };
            return out;
        }
        self.t_next_tick_ns = t_ns + self.tick_ns;
        let fresh = [0, 1, 2].map(|i| self.fresh(i, t_ns));
        for (p, &(i, j)) in PAIRS.iter().enumerate() {
            let (Some(a), Some(b)) = (fresh[i], fresh[j]) else {
                continue;
            };
            if (a.serial, b.serial) == self.pairs[p].serials {
                continue;
            }
            // A speed change between the two reading times is not a disagreement.
            let dt = (a.t_ns - b.t_ns).abs() as f64 * 1e-9;
            let acc = self.cfg.accel_tolerance_mps2 * dt;
            let delta = a.speed_mps - b.speed_mps;
            let d = delta / libm::sqrt(a.var + b.var + acc * acc);
            self.pairs[p].push(t_ns, d, delta);
            self.pairs[p].serials = (a.serial, b.serial);
        }
        let mut deltas = [0.0; 3];
        for (p, delta) in deltas.iter_mut().enumerate() {
            let (n, s2, s1, mean_delta) = self.pairs[p].stats(t_ns, self.window_ns);
            // The mean lags a disagreement that grows (a frozen sensor while the robot speeds
            // up): cover the newest one too.
            let newest = self.pairs[p].newest(t_ns, self.window_ns).unwrap_or(0.0);
            *delta = mean_delta.abs().max(newest.abs());
            self.verdicts[p] = if n < self.cfg.min_comparisons as usize {
                PairVerdict::Unknown
            } else if s2 > chi2_999(n)
                || libm::fabs(s1) / libm::sqrt(n as f64) > self.cfg.one_sided_z
            {
                PairVerdict::Disagree
            } else {
                PairVerdict::Agree
            };
        }
        // Frozen flow: bit-identical readings while a trusted other source says it moves.
        let moving_elsewhere = [1, 2].iter().any(|&k| {
            !self.isolated[k]
                && fresh[k].is_some_and(|w| {
                    let v = w.speed_mps.abs();
                    v >= self.cfg.moving_speed_mps && v * v >= 9.0 * w.var
                })
        });
        // Stalled flow: far below every trusted source that moves (at least one), judged on
        // the readings themselves, so a dropout (no fresh flow) ends the streak.
        let stalled_now = fresh[0].is_some_and(|f| {
            let mut movers = 0;
            let all = [1, 2].iter().all(|&k| {
                if self.isolated[k] {
                    return true;
                }
                let Some(w) = fresh[k] else {
                    return true;
                };
                let v = w.speed_mps.abs();
                let d = w.speed_mps - f.speed_mps;
                let stalled = v >= self.cfg.moving_speed_mps
                    && f.speed_mps.abs() <= self.cfg.stall_ratio * v
                    && d * d >= 9.0 * (w.var + f.var);
                movers += stalled as u32;
                stalled
            });
            all && movers > 0
        });
        self.flow_stalled_since = match (stalled_now, self.flow_stalled_since) {
            (false, _) => None,
            (true, None) => Some(t_ns),
            (true, since) => since,
        };
        let stalled = self
            .flow_stalled_since
            .is_some_and(|since| t_ns - since >= self.stall_ns);
        let identical = moving_elsewhere
            && self
                .flow_same_since
                .is_some_and(|(since, last, _)| last - since >= self.frozen_ns);
        self.flow_frozen = (identical || stalled) && fresh[0].is_some();
        // The first sign, before any window convicts the flow.
        let repeated = moving_elsewhere
            && fresh[0].is_some()
            && self
                .flow_same_since
                .is_some_and(|(since, last, _)| last > since);
        let far_off = [(0usize, 1usize), (1, 2)].iter().any(|&(p, k)| {
            !self.isolated[k]
                && fresh[k].is_some()
                && fresh[0].is_some()
                && self.pairs[p]
                    .newest_entry(t_ns, self.tick_ns)
                    .is_some_and(|(d, _)| !(libm::fabs(d) <= SUSPECT_Z))
        });
        if !self.isolated[0] && (stalled_now || repeated || far_off) {
            self.t_flow_suspect_ns = t_ns;
        }
        self.gyro_frozen = self.flow_frozen
            && self
                .gyro_same_since
                .is_some_and(|(since, last, _)| last - since >= self.frozen_ns);
        let v = self.verdicts;
        let pairs_of = |k: usize| -> [usize; 2] {
            match k {
                0 => [0, 1],
                1 => [0, 2],
                _ => [1, 2],
            }
        };
        // Odd one out: every known pair with it disagrees, the pair without it agrees.
        let mut outlier = [false; 3];
        for (k, o) in outlier.iter_mut().enumerate() {
            let [a, b] = pairs_of(k);
            let mine_bad = v[a] != PairVerdict::Agree
                && v[b] != PairVerdict::Agree
                && (v[a] == PairVerdict::Disagree || v[b] == PairVerdict::Disagree);
            *o = mine_bad && v[OTHER_PAIR[k]] == PairVerdict::Agree;
        }
        if self.flow_frozen {
            outlier[0] = true;
        }
        for (k, &bad) in outlier.iter().enumerate() {
            if !bad {
                self.outlier_ticks[k] = 0;
                continue;
            }
            if self.outlier_ticks[k] == 0 {
                // The disagreement began at the oldest comparison that shows it, at most a
                // window ago (for a frozen flow: when it froze).
                self.outlier_since_ns[k] = match (k, self.flow_same_since, self.flow_stalled_since)
                {
                    (0, Some((since, _, _)), _) if self.flow_frozen && !stalled => since,
                    (0, _, Some(since)) if self.flow_frozen => since,
                    _ => t_ns - self.window_ns,
                };
            }
            self.outlier_ticks[k] = self.outlier_ticks[k].saturating_add(1);
        }
        // Release: an isolated source whose known pairs with trusted sources all agree (and,
        // for the flow, that is not frozen and has read something new since its isolation: a
        // frozen zero agrees with a robot that stops) for `release_s`.
        let flow_changed = self
            .flow_same_since
            .is_some_and(|(since, _, _)| since > self.isolated_at_ns[0]);
        for k in 0..3 {
            if !self.isolated[k] {
                continue;
            }
            let [a, b] = pairs_of(k);
            let agrees = [a, b].iter().all(|&p| v[p] != PairVerdict::Disagree)
                && [a, b].iter().any(|&p| v[p] == PairVerdict::Agree)
                && !(k == 0 && (self.flow_frozen || !flow_changed));
            if !agrees {
                self.agree_since_ns[k] = i64::MIN;
            } else if self.agree_since_ns[k] == i64::MIN {
                self.agree_since_ns[k] = t_ns;
            } else if t_ns - self.agree_since_ns[k] >= self.release_ns {
                self.isolated[k] = false;
                self.agree_since_ns[k] = i64::MIN;
            }
        }
        // Isolate at most one source at a time: with one already out, two remain and a
        // further disagreement cannot say which of them is wrong.
        let any_isolated = self.isolated.iter().any(|&b| b);
        if !any_isolated {
            for k in 0..3 {
                let needed = if k == 0 && self.flow_frozen {
                    1
                } else {
                    self.cfg.isolate_ticks
                };
                if self.outlier_ticks[k] >= needed {
                    self.isolated[k] = true;
                    self.isolated_at_ns[k] = t_ns;
                    self.isolations[k] = self.isolations[k].saturating_add(1);
                    self.agree_since_ns[k] = i64::MIN;
                    let (mut sum, mut n) = (0.0, 0.0);
                    for (j, w) in fresh.iter().enumerate() {
                        if j != k
                            && let Some(w) = w
                        {
                            sum += w.speed_mps;
                            n += 1.0;
                        }
                    }
                    let since = self.outlier_since_ns[k].max(t_ns - self.window_ns);
                    out.newly_isolated = Some((
                        k,
                        if n > 0.0 { sum / n } else { 0.0 },
                        (t_ns - since) as f64 * 1e-9,
                    ));
                    break;
                }
            }
        }
        // Conflict: a disagreement among the trusted sources that no isolation explains.
        let mut conflict_delta: f64 = 0.0;
        for (p, &(i, j)) in PAIRS.iter().enumerate() {
            if v[p] == PairVerdict::Disagree && !self.isolated[i] && !self.isolated[j] {
                conflict_delta = conflict_delta.max(deltas[p]);
            }
        }
        // (Also while a candidate is being confirmed: until it is isolated, the filter is
        // still fusing it.)
        if conflict_delta > 0.0 {
            if !self.in_conflict(t_ns) {
                self.conflicts = self.conflicts.saturating_add(1);
            }
            self.t_last_conflict_ns = t_ns;
            self.conflict_delta_mps = conflict_delta;
        }
        if self.in_conflict(t_ns) {
            out.conflict_delta_mps = self.conflict_delta_mps;
        }
        out
    }
}

/// Samples an adaptive-noise window can hold.
pub const ADAPTIVE_CAP: usize = 64;

/// Innovation-based adaptive noise: the factor on the nominal noise variance that makes the
/// windowed innovation covariance match (R̂ = C_ν − h P hᵀ), bounded to [1, max].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptiveNoise {
    window: usize,
    max_factor: f64,
    enabled: bool,
    /// Whether the noise may be correlated between fused samples (see [`AdaptiveNoise::add`]).
    correlated: bool,
    /// ν (clipped), ν², h P hᵀ and the nominal r of the recent tested samples.
    nu: [f64; ADAPTIVE_CAP],
    nu2: [f64; ADAPTIVE_CAP],
    hph: [f64; ADAPTIVE_CAP],
    r: [f64; ADAPTIVE_CAP],
    head: usize,
    len: usize,
    factor: f64,
}

impl AdaptiveNoise {
    pub fn new(cfg: &AdaptiveConfig) -> Self {
        Self {
            window: (cfg.window as usize).clamp(1, ADAPTIVE_CAP),
            max_factor: cfg.max_factor,
            enabled: cfg.enabled,
            correlated: cfg.correlated,
            nu: [0.0; ADAPTIVE_CAP],
            nu2: [0.0; ADAPTIVE_CAP],
            hph: [0.0; ADAPTIVE_CAP],
            r: [0.0; ADAPTIVE_CAP],
            head: 0,
            len: 0,
            factor: 1.0,
        }
    }

    /// The factor to apply to the nominal noise variance now.
    pub fn factor(&self) -> f64 {
        self.factor
    }

    /// Adds one tested innovation: `nu` with prior `hph` = h P hᵀ, nominal variance `r`.
    /// Outliers are clipped at 5 SD of the inflated innovation variance, so one glitch does
    /// not inflate the window, while a gate that rejects real noise does not hide it.
    ///
    /// With `correlated`, the lag-1 autocorrelation ρ of the innovations is estimated too and
    /// the factor multiplied by (1 + ρ)/(1 − ρ) (ρ within [0, 0.9]): the variance a white
    /// sequence needs to carry the same information as first-order Markov noise sampled at
    /// this rate. Tilt on bumps lasts longer than the 0.2 s between fused headings, and
    /// fusing it as white noise at its true variance is still overconfident.
    pub fn add(&mut self, nu: f64, hph: f64, r: f64) {
        if !(self.enabled && nu.is_finite() && hph.is_finite() && r > 0.0) {
            return;
        }
        let s = hph.max(0.0) + r * self.factor;
        let lim = 5.0 * libm::sqrt(s);
        let nu = nu.clamp(-lim, lim);
        let k = self.head;
        self.nu[k] = nu;
        self.nu2[k] = nu * nu;
        self.hph[k] = hph.max(0.0);
        self.r[k] = r;
        self.head = (self.head + 1) % self.window;
        self.len = (self.len + 1).min(self.window);
        if self.len < self.window {
            return;
        }
        let (mut c, mut h, mut rr) = (0.0, 0.0, 0.0);
        for i in 0..self.len {
            c += self.nu2[i];
            h += self.hph[i];
            rr += self.r[i];
        }
        let mut r_hat = (c - h) / rr;
        if self.correlated && c > 0.0 {
            // Consecutive pairs in time order: the oldest entry is at `head`.
            let mut c1 = 0.0;
            for i in 1..self.len {
                let a = (self.head + i - 1) % self.window;
                let b = (self.head + i) % self.window;
                c1 += self.nu[a] * self.nu[b];
            }
            let rho = (c1 / c).clamp(0.0, 0.9);
            r_hat *= (1.0 + rho) / (1.0 - rho);
        }
        self.factor = r_hat.clamp(1.0, self.max_factor);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> ConsistencyConfig {
        ConsistencyConfig::default()
    }

    /// Feeds the three witnesses at 50 Hz (flow), 10 Hz (wheel), 5 Hz (GNSS) for `secs`.
    fn drive(
        m: &mut SpeedMonitor,
        t0: i64,
        secs: f64,
        speeds: impl Fn(i64) -> [f64; 3],
    ) -> (i64, Vec<TickResult>) {
        let mut out = Vec::new();
        let n = (secs * 50.0) as i64;
        let mut t = t0;
        for k in 0..n {
            t = t0 + k * 20_000_000;
            let s = speeds(t);
            // Small deterministic wobble, as real readings have.
            let wob = 0.005 * (((k * 7919) % 13) as f64 - 6.0) / 6.0;
            m.observe(SpeedSource::Flow, t, s[0] + wob, 0.02 * 0.02);
            m.observe_flow_raw(t, [s[0] + wob, 0.0], wob);
            if k % 5 == 0 {
                m.observe(SpeedSource::Wheel, t, s[1] - wob, 0.035 * 0.035);
            }
            if k % 10 == 0 {
                m.observe(SpeedSource::Gnss, t, s[2] + 0.5 * wob, 0.05 * 0.05);
            }
            out.push(m.tick(t));
        }
        (t, out)
    }

    /// Step `k` of a 50 Hz loop, at `tk`: the wheel (every 5th step, 10 Hz) and, with `gnss`,
    /// the GNSS (every 10th, 5 Hz) read `v`.
    fn feed_others(m: &mut SpeedMonitor, tk: i64, k: i64, v: f64, gnss: bool) {
        if k % 5 == 0 {
            m.observe(SpeedSource::Wheel, tk, v, 0.035 * 0.035);
        }
        if gnss && k % 10 == 0 {
            m.observe(SpeedSource::Gnss, tk, v, 0.05 * 0.05);
        }
    }

    /// Step `k` at `tk` of a flow frozen at exactly 0 (no wobble: bit-identical, velocity and
    /// gyro) while wheel and GNSS read `v`; then the tick.
    fn feed_frozen(m: &mut SpeedMonitor, tk: i64, k: i64, v: f64) -> TickResult {
        m.observe(SpeedSource::Flow, tk, 0.0, 0.02 * 0.02);
        m.observe_flow_raw(tk, [0.0, 0.0], 0.0);
        feed_others(m, tk, k, v, true);
        m.tick(tk)
    }

    #[test]
    fn agreeing_sources_are_neither_isolated_nor_in_conflict() {
        let mut m = SpeedMonitor::new(&cfg());
        let (t, outs) = drive(&mut m, 0, 20.0, |_| [0.8, 0.8 * 1.02, 0.79]);
        assert_eq!(m.isolated, [false; 3]);
        assert!(outs.iter().all(|o| o.conflict_delta_mps == 0.0));
        assert!(!m.in_conflict(t));
        assert_eq!(m.verdicts, [PairVerdict::Agree; 3]);
    }

    #[test]
    fn a_flow_is_suspect_from_its_first_wrong_reading_until_it_is_isolated() {
        let mut m = SpeedMonitor::new(&cfg());
        let (t, _) = drive(&mut m, 0, 5.0, |_| [0.8, 0.8, 0.8]);
        assert!(!m.flow_suspect(t), "agreeing sources are not suspect");
        // Frozen at 0 while wheel and GNSS read 0.8: suspect at the first tick that compares
        // it with the wheel (≤ 0.1 s), long before the window isolates it (live, the state
        // follows the frozen flow meanwhile: fusion vouched for poses 18 cm off).
        let (mut t_suspect, mut t_iso) = (None, None);
        for k in 1..100i64 {
            let tk = t + k * 20_000_000;
            feed_frozen(&mut m, tk, k, 0.8);
            if m.flow_suspect(tk) {
                t_suspect.get_or_insert(tk - t);
            }
            if m.is_isolated(SpeedSource::Flow) {
                t_iso.get_or_insert(tk - t);
                assert!(
                    !m.flow_suspect(tk),
                    "isolated: no longer fused, not suspect"
                );
            }
        }
        let (t_suspect, t_iso) = (t_suspect.expect("suspect"), t_iso.expect("isolated"));
        assert!(t_suspect <= 100_000_000, "suspect after {t_suspect} ns");
        assert!(
            t_suspect < t_iso,
            "suspect {t_suspect} ns, isolated {t_iso} ns"
        );
    }

    #[test]
    fn a_frozen_flow_is_isolated_within_half_a_second_and_released_when_it_reads_again() {
        let mut m = SpeedMonitor::new(&cfg());
        let (t, _) = drive(&mut m, 0, 5.0, |_| [0.8, 0.8, 0.8]);
        // Frozen: exactly 0 from here (no wobble: bit-identical).
        let mut t_iso = None;
        for k in 1..100i64 {
            let tk = t + k * 20_000_000;
            let r = feed_frozen(&mut m, tk, k, 0.8);
            if let Some((k_iso, consensus, _)) = r.newly_isolated {
                assert_eq!(k_iso, SpeedSource::Flow.index());
                assert!((consensus - 0.8).abs() < 0.01, "{consensus}");
                t_iso.get_or_insert(tk - t);
            }
        }
        let t_iso = t_iso.expect("flow isolated");
        assert!(t_iso <= 500_000_000, "isolated after {t_iso} ns");
        assert!(m.is_isolated(SpeedSource::Flow));
        assert!(
            m.flow_frozen && m.gyro_frozen,
            "velocity and gyro both frozen"
        );
        assert!(!m.is_isolated(SpeedSource::Wheel) && !m.is_isolated(SpeedSource::Gnss));
        // It reads again, correctly: released after release_s of agreement.
        let t1 = t + 100 * 20_000_000;
        drive(
            &mut m,
            t1,
            2.0 * cfg().window_s + cfg().release_s + 1.0,
            |_| [0.8, 0.8, 0.8],
        );
        assert!(!m.is_isolated(SpeedSource::Flow));
        assert_eq!(m.isolations[0], 1);
    }

    /// The flow reads ±0.08 m/s around zero (a frozen image pair, gyro compensation still
    /// live: never bit-identical) while the wheel says 0.8 m/s; `gnss` says whether GNSS
    /// speaks too. Returns when the flow was isolated (ns after the freeze), if it was.
    fn stall(
        m: &mut SpeedMonitor,
        t: i64,
        flow_of_wheel: f64,
        gnss: bool,
        ever_frozen: &mut bool,
    ) -> Option<i64> {
        let mut t_iso = None;
        for k in 1..100i64 {
            let tk = t + k * 20_000_000;
            let wob = 0.08 * (((k * 7919) % 13) as f64 - 6.0) / 6.0;
            let v = flow_of_wheel * 0.8 + wob;
            m.observe(SpeedSource::Flow, tk, v, 0.02 * 0.02);
            m.observe_flow_raw(tk, [v, 0.01 * wob], 0.1 * wob);
            feed_others(m, tk, k, 0.8, gnss);
            if let Some((k_iso, _, _)) = m.tick(tk).newly_isolated
                && k_iso == SpeedSource::Flow.index()
            {
                t_iso.get_or_insert(tk - t);
            }
            *ever_frozen |= m.flow_frozen;
        }
        t_iso
    }

    #[test]
    fn a_stalled_flow_that_is_not_bit_identical_is_isolated_even_against_the_wheel_alone() {
        for gnss in [true, false] {
            let mut m = SpeedMonitor::new(&cfg());
            let (t, _) = drive(&mut m, 0, 5.0, |_| [0.8, 0.8, 0.8]);
            let t_iso = stall(&mut m, t, 0.0, gnss, &mut false).expect("stalled flow isolated");
            assert!(
                t_iso <= 600_000_000,
                "gnss {gnss}: isolated after {t_iso} ns"
            );
            assert!(m.flow_frozen && !m.gyro_frozen, "its gyro still reads");
            assert!(!m.is_isolated(SpeedSource::Wheel));
        }
        // A flow at 55 % of a slipping wheel (45 % slip) is no stall (whatever the pairs
        // then make of it).
        let mut m = SpeedMonitor::new(&cfg());
        let (t, _) = drive(&mut m, 0, 5.0, |_| [0.8, 0.8, 0.8]);
        let mut ever_frozen = false;
        stall(&mut m, t, 0.55, true, &mut ever_frozen);
        assert!(!ever_frozen, "a 45 % disagreement taken for a stalled flow");
    }

    #[test]
    fn a_flow_dropout_is_no_frozen_flow_and_a_frozen_one_stays_isolated_when_the_robot_stops() {
        let mut m = SpeedMonitor::new(&cfg());
        let (t, _) = drive(&mut m, 0, 5.0, |_| [0.8, 0.8, 0.8]);
        // 1 s without any flow sample while wheel and GNSS say 0.8 m/s: no reading, not a
        // frozen one.
        for k in 1..50i64 {
            let tk = t + k * 20_000_000;
            feed_others(&mut m, tk, k, 0.8, true);
            m.tick(tk);
            assert!(!m.flow_frozen, "dropout taken for frozen at {k}");
        }
        assert_eq!(m.isolations, [0; 3]);
        // Frozen at speed, then the robot stops: the frozen zero agrees with the others, but
        // it has read nothing new, so it stays isolated.
        let t1 = t + 50 * 20_000_000;
        let (t2, _) = drive(&mut m, t1, 2.0, |_| [0.8, 0.8, 0.8]);
        let mut tk = t2;
        for k in 1..(50 * 10) as i64 {
            tk = t2 + k * 20_000_000;
            let v = if k < 100 { 0.8 } else { 0.0 };
            feed_frozen(&mut m, tk, k, v);
        }
        assert!(m.is_isolated(SpeedSource::Flow), "released at {tk}");
        assert_eq!(m.isolations, [1, 0, 0]);
    }

    #[test]
    fn a_slipping_wheel_is_isolated_not_the_flow() {
        let mut m = SpeedMonitor::new(&cfg());
        let (t, _) = drive(&mut m, 0, 5.0, |_| [0.8, 0.8, 0.8]);
        drive(&mut m, t, 3.0, |_| [0.8, 0.8 * 1.3, 0.8]);
        assert!(m.is_isolated(SpeedSource::Wheel), "{:?}", m.verdicts);
        assert!(!m.is_isolated(SpeedSource::Flow));
    }

    #[test]
    fn two_sources_that_disagree_are_a_conflict_not_an_isolation() {
        let mut m = SpeedMonitor::new(&cfg());
        let (t, outs) = drive(&mut m, 0, 5.0, |_| [0.8, 0.8 * 1.3, f64::NAN]);
        assert_eq!(m.isolated, [false; 3]);
        assert!(m.in_conflict(t));
        let last = outs.last().unwrap();
        assert!((last.conflict_delta_mps - 0.24).abs() < 0.02, "{last:?}");
        assert!((m.conflict_var(t) - 0.12 * 0.12).abs() < 0.005);
        assert_eq!(m.conflicts, 1);
    }

    #[test]
    fn adaptive_noise_matches_the_innovation_spread_within_bounds() {
        let cfg = AdaptiveConfig {
            enabled: true,
            window: 50,
            max_factor: 20.0,
            correlated: false,
        };
        let mut a = AdaptiveNoise::new(&cfg);
        // Nominal r = 1e-4, real noise variance 9e-4, prior h P hᵀ = 1e-4: R̂/r = 9.
        let mut rng = 12345u64;
        let mut normal = || {
            // Sum of 12 uniforms − 6: unit variance, deterministic.
            let mut s = 0.0;
            for _ in 0..12 {
                rng = rng
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                s += (rng >> 11) as f64 / (1u64 << 53) as f64;
            }
            s - 6.0
        };
        let mut sum = 0.0;
        for k in 0..2000 {
            a.add(normal() * (9e-4f64 + 1e-4).sqrt(), 1e-4, 1e-4);
            if k >= 1000 {
                sum += a.factor();
            }
        }
        let mean = sum / 1000.0;
        assert!((mean - 9.0).abs() < 1.5, "{mean}");
        // Noise at the nominal level: the factor stays at its lower bound 1.
        let mut b = AdaptiveNoise::new(&cfg);
        for _ in 0..500 {
            b.add(normal() * (2e-4f64).sqrt() * 0.9, 1e-4, 1e-4);
        }
        assert!(b.factor() < 1.3, "{}", b.factor());
        // Huge noise: capped.
        let mut c = AdaptiveNoise::new(&cfg);
        for _ in 0..500 {
            c.add(normal() * 1.0, 1e-4, 1e-4);
        }
        assert_eq!(c.factor(), 20.0);
    }
}
