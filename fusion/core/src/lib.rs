//! # agriloc-fusion — the fusion core
//!
//! A pure library: measurements in ([`input`]), poses out ([`output`]). It never reads a clock,
//! a file or shared memory, never iterates a `HashMap`, and uses fixed-size matrices and `libm`
//! transcendentals, so the same ordered inputs give bit-identical poses live, replayed or
//! shuffled within the delay window.
//!
//! ## Use
//! ```
//! use agriloc_fusion::{Fusion, FusionConfig, Trigger};
//! let mut fusion = Fusion::new(FusionConfig::default()).expect("valid config");
//! // for every sample received: fusion.push(&measurement) (refusals are counted, not fatal)
//! // on every flow sample (or the 4 ms fallback timer):
//! let out = fusion.step(1_000_000_000, Trigger::Flow);
//! assert!(!out.is_valid()); // nothing fused yet
//! ```
//!
//! ## Design
//! * **State** `[x, y, ψ, v, ω, b_g, k_f, k_w, b_ψ]` ([`state`]): planar pose, speed and yaw
//!   rate (states, not inputs, so every sensor can be gated against them), plus the slowly
//!   varying terms that decide outage accuracy: flow-gyro bias, flow scale, wheel scale,
//!   magnetometer heading bias.
//! * **Prediction** ([`ekf`]): unicycle with midpoint heading on a fixed 4 ms grid, plus exact
//!   sub-steps to every measurement time; analytic Jacobian; `P = F P Fᵀ + Q·Δt`.
//! * **Update** ([`ekf`]): Joseph form per scalar, forced symmetry, variance limits, and a
//!   covariance reset (counted) on any numerical fault. Because the Joseph form is exact for
//!   any gain, states that are unobservable in a phase are *consider* states there (gain 0,
//!   uncertainty carried): the flow and wheel scales, and the position in their updates,
//!   while no GNSS speed information is fused (otherwise a first-order EKF drifts them).
//! * **Aiding** ([`aid`], one file per source): GNSS position with lever arm and σ floors per
//!   carrier state, degraded solutions fused with bias-inflated noise, RTK fixed trusted only
//!   after a consistent window, plausibility bound and reset, GNSS velocity; PX4Flow velocity at the sensor point (ω × r modelled, noise by
//!   quality and window) and gyro (integral quantisation: a zero reading carries no bias);
//!   magnetometer heading with bias and a disturbance detector; wheel speed at the interval
//!   midpoint with slip detection and heartbeats. The gyro and magnetometer biases may move
//!   while turning (process noise per radian turned), not on a straight row.
//! * **Delayed horizon** ([`horizon`], [`buffer`]): the filter state lives at `t_now − H`;
//!   inputs wait in an ordered buffer and are fused there in the total order
//!   `(t_meas, sensor, generation, seq)`, predicting exactly to each measurement time.
//! * **Output predictor** ([`predictor`]): the delayed state carried to `t_now` with the flow
//!   samples of the last `H`, corrections (resets included) spread over τ = 0.25 s, at most
//!   1 m/s.
//! * **Integrity** (`Fusion::protect`): a horizontal protection level on every pose, and
//!   `INTEGRITY_OK` when the filter vouches for it (README "Integrity").
//!
//! ## Timing contract
//! * [`Fusion::push`] every received measurement, in any interleaving of the streams (each
//!   stream in its own order, as iceoryx2 delivers it).
//! * [`Fusion::step`] at each flow sample with `t_now = its t_meas` ([`Trigger::Flow`]), or from
//!   the 4 ms fallback timer with the clock time ([`Trigger::Timer`]).
//! * The output at a step is a function of the measurements with `t ≤ t_now − H`, the flow
//!   samples in `(t_now − H, t_now]` and the step times. Anything pushed after the horizon
//!   passed its time is refused as late and counted.

// `!(x <= limit)` is deliberate throughout: it is true for NaN, which must be refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod aid;
pub mod baseline;
pub mod buffer;
pub mod config;
pub mod ekf;
pub mod horizon;
pub mod input;
pub mod output;
pub mod predictor;
pub mod state;
pub mod validate;
pub mod warm;

pub use config::{ConfigInvalid, FusionConfig, SourceTimeouts};
pub use horizon::AidRecords;
pub use input::{FlowMeas, GnssMeas, MagMeas, Measurement, MeasurementKind, Sensor, WheelMeas};
pub use output::{Output, Status, flags};
pub use validate::{InvalidReason, Rejection};
pub use warm::{WarmStartRefused, WarmState};

use buffer::{Entry, InputBuffer};
use config::s_to_ns;
use horizon::DelayedFilter;
use predictor::OutputPredictor;
use state::{Mat9, Vec9};
use validate::StreamTracker;

/// The consistency monitor's view (`aid::consistency`), for health and benchmarks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsistencyReport {
    /// Per speed source (flow, wheel, GNSS velocity): isolated now, and how often it was.
    pub isolated: [bool; 3],
    pub isolations: [u32; 3],
    /// The flow reads bit-identical values while another source moves.
    pub flow_frozen: bool,
    /// Conflict episodes, and whether one is on.
    pub conflicts: u32,
    pub in_conflict: bool,
    /// Adaptive noise factor on the nominal variance: flow, wheel, magnetometer.
    pub noise_factor: [f64; 3],
}

/// What triggered a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    /// A flow sample arrived (the 250 Hz heartbeat); `t_now` = its measurement time.
    Flow,
    /// The 4 ms fallback timer fired (no flow): the output is dead-reckoned.
    Timer,
}

/// The fusion core.
#[derive(Debug, Clone)]
pub struct Fusion {
    config: FusionConfig,
    horizon_ns: i64,
    max_future_ns: i64,
    /// Per sensor: contribution and lost timeouts.
    contrib_ns: [i64; 4],
    lost_ns: [i64; 4],
    dead_reckoning_ns: i64,
    buffer: InputBuffer,
    filter: DelayedFilter,
    predictor: OutputPredictor,
    streams: [StreamTracker; 4],
    was_initialised: bool,
    /// Newest step time.
    t_last_step_ns: i64,
    /// Newest measurement time received per sensor (valid inputs, even late ones).
    last_seen_ns: [i64; 4],
    invalid: [u32; 4],
    /// Steps held to `max_future_ms` beyond everything seen ([`Fusion::bounded_step_time`]).
    steps_clamped: u32,
    late: [u32; 4],
    /// How far behind the horizon late inputs were, per sensor (ns): min, max.
    late_by_ns: [(i64, i64); 4],
    overflow: [u32; 4],
    /// √(−2 ln risk): the protection level's multiple of σ_max.
    pl_k: f64,
    /// Distance travelled (m) since the last trusted RTK fix (or initialisation), for the
    /// dead-reckoning fault allowance; the fusion time of that fix; the last output time.
    pl_dr_dist_m: f64,
    pl_ref_fuse_ns: i64,
    pl_t_prev_ns: i64,
    /// Set by [`Fusion::warm_start`].
    warm: Option<warm::WarmInfo>,
    /// The largest GNSS–filter separation seen since the last trusted RTK fix (m): one of the
    /// two was wrong by about that much, and a later reset onto the GNSS (or its rejection)
    /// does not say which. Until a trusted fix settles it the pose is not vouched for.
    pl_unresolved_m: f64,
    /// When a separation was last seen (output time, ns).
    pl_unresolved_t_ns: i64,
    /// `gnss.trust_events` already judged by [`Fusion::protect`].
    pl_trust_events: u32,
}

/// The late inputs of one sensor: how many, and by how much they missed the horizon.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lateness {
    pub count: u32,
    /// Measurement time behind the consumed horizon (ns), smallest and largest seen.
    pub min_ns: i64,
    pub max_ns: i64,
    /// The horizon they missed (ns).
    pub horizon_ns: i64,
}

impl Lateness {
    /// Why a source is not (fully) fused, in words: `gnss: 233 of 233 late by 25–400 ms past
    /// the 200 ms horizon: ...` with the remedy for that source.
    pub fn explain(&self, sensor: Sensor, received: u64) -> String {
        let ms = |ns: i64| (ns as f64 * 1e-6).round() as i64;
        let remedy = match sensor {
            Sensor::Gnss => "enable NAV-EOE or raise fusion.horizon_ms",
            _ => "raise fusion.horizon_ms",
        };
        let (lo, hi) = (ms(self.min_ns), ms(self.max_ns));
        let range = if lo == hi {
            format!("{lo} ms")
        } else {
            format!("{lo}–{hi} ms")
        };
        format!(
            "{}: {} of {received} late by {range} past the {} ms horizon: {remedy}",
            match sensor {
                Sensor::Gnss => "gnss",
                Sensor::Flow => "flow",
                Sensor::Mag => "mag",
                Sensor::Wheel => "odom",
            },
            self.count,
            ms(self.horizon_ns)
        )
    }
}

impl Fusion {
    /// A filter with `config` (checked: the error names the key).
    pub fn new(config: FusionConfig) -> Result<Self, ConfigInvalid> {
        config.validate()?;
        let horizon_ns = i64::from(config.horizon_ms) * 1_000_000;
        let max_future_ns = i64::from(config.max_future_ms) * 1_000_000;
        Ok(Self {
            horizon_ns,
            max_future_ns,
            contrib_ns: Sensor::ALL.map(|s| s_to_ns(config.source_timeouts(s).contrib_s)),
            lost_ns: Sensor::ALL.map(|s| s_to_ns(config.source_timeouts(s).lost_s)),
            dead_reckoning_ns: s_to_ns(config.status.dead_reckoning_after_s),
            buffer: InputBuffer::with_capacity(InputBuffer::capacity_for(
                horizon_ns + max_future_ns,
            )),
            filter: DelayedFilter::new(&config),
            predictor: OutputPredictor::new(config.output_tau_s, config.output_max_correction_mps),
            streams: [StreamTracker::default(); 4],
            was_initialised: false,
            t_last_step_ns: i64::MIN,
            last_seen_ns: [i64::MIN; 4],
            invalid: [0; 4],
            steps_clamped: 0,
            late: [0; 4],
            late_by_ns: [(i64::MAX, i64::MIN); 4],
            overflow: [0; 4],
            pl_k: libm::sqrt(-2.0 * libm::log(config.integrity.risk_per_pose)),
            pl_dr_dist_m: 0.0,
            pl_ref_fuse_ns: i64::MIN,
            pl_unresolved_m: 0.0,
            pl_unresolved_t_ns: i64::MIN,
            pl_trust_events: 0,
            pl_t_prev_ns: i64::MIN,
            warm: None,
            config,
        })
    }

    pub fn config(&self) -> &FusionConfig {
        &self.config
    }

    /// The time a measurement is fused at: its measurement time, except that a wheel speed
    /// averaged over an edge interval is exact at the interval's midpoint.
    fn fuse_time(&self, m: &Measurement) -> i64 {
        match &m.kind {
            MeasurementKind::Wheel(w) if !w.upper_bound && w.interval_s > 0.0 => {
                let half = s_to_ns(0.5 * w.interval_s)
                    .min(s_to_ns(self.config.wheel.max_midpoint_shift_s));
                m.t_meas_ns - half
            }
            _ => m.t_meas_ns,
        }
    }

    /// Buffers one measurement for fusion at its time. Refusals are counted in the next
    /// output's [`Status`] (`invalid`, `late`, `overflow`) and never reach the filter.
    pub fn push(&mut self, m: &Measurement) -> Result<(), Rejection> {
        let i = m.sensor().index();
        if let Err(why) = validate::check_values(m) {
            self.invalid[i] = self.invalid[i].saturating_add(1);
            return Err(Rejection::Invalid(why));
        }
        if self.t_last_step_ns != i64::MIN
            && m.t_meas_ns > self.t_last_step_ns.saturating_add(self.max_future_ns)
        {
            self.invalid[i] = self.invalid[i].saturating_add(1);
            return Err(Rejection::Invalid(InvalidReason::FromTheFuture));
        }
        // Only samples that pass the value checks advance their stream (a late one does: it
        // is a real sample, just too old to fuse).
        if let Err(why) = self.streams[i].accept(m) {
            self.invalid[i] = self.invalid[i].saturating_add(1);
            return Err(Rejection::Invalid(why));
        }
        self.last_seen_ns[i] = self.last_seen_ns[i].max(m.t_meas_ns);
        let t_fuse = self.fuse_time(m);
        if t_fuse <= self.filter.t_consumed_ns {
            self.late[i] = self.late[i].saturating_add(1);
            let by = self.filter.t_consumed_ns.saturating_sub(t_fuse);
            let (lo, hi) = &mut self.late_by_ns[i];
            *lo = (*lo).min(by);
            *hi = (*hi).max(by);
            return Err(Rejection::Late);
        }
        if self
            .buffer
            .insert(Entry {
                t_fuse_ns: t_fuse,
                m: *m,
            })
            .is_err()
        {
            self.overflow[i] = self.overflow[i].saturating_add(1);
            return Err(Rejection::BufferFull);
        }
        Ok(())
    }

    /// Advances the delayed horizon to `t_now − H`, fusing everything due, and publishes the
    /// pose predicted to `t_now`. Step times should not go backwards; if they do, the horizon
    /// stays where it is.
    pub fn step(&mut self, t_now_ns: i64, trigger: Trigger) -> Output {
        let t_now_ns = self.bounded_step_time(t_now_ns);
        let t_h = t_now_ns.saturating_sub(self.horizon_ns);
        let due = self.buffer.due(t_h);
        for k in 0..due {
            if let Some(e) = self.buffer.get(k).copied() {
                self.filter.process(&e);
            }
        }
        self.buffer.consume(due);
        self.filter.advance_to_horizon(t_h);
        self.t_last_step_ns = self.t_last_step_ns.max(t_now_ns);
        let (correction, _reset) = self.filter.take_correction();
        if self.filter.initialised && !self.was_initialised {
            self.predictor.clear();
            self.pl_dr_dist_m = 0.0;
            self.pl_unresolved_m = 0.0;
        }
        self.was_initialised = self.filter.initialised;
        let t_out = t_now_ns.max(self.filter.ekf.t_ns);
        let (mut offset_xy_m, mut filter_sigma_m) = (0.0, f64::INFINITY);
        // Flow samples the output predictor refused as implausible for the delayed state.
        let refused = core::cell::Cell::new(0u32);
        let mut out = if self.filter.initialised {
            // An isolated flow does not drive the output either (the delayed state's speed
            // and yaw rate are then held over the horizon), nor does a sample whose speed the
            // delayed state cannot explain (a sensor that froze a moment ago).
            let flow_isolated = self.filter.is_isolated(Sensor::Flow);
            let (x, p, t_state) = (&self.filter.ekf.x, &self.filter.ekf.p, self.filter.ekf.t_ns);
            let flow_cfg = self.filter.flow.config();
            let accel = self.config.consistency.accel_tolerance_mps2;
            let usable = |t: i64, m: &FlowMeas| {
                let ok = !flow_isolated
                    && aid::flow::plausible_for_output(
                        flow_cfg,
                        m,
                        x[state::KF],
                        x[state::V],
                        p[(state::V, state::V)],
                        (t - t_state) as f64 * 1e-9,
                        accel,
                    );
                // Refused while not isolated: the pose was predicted without what the flow
                // says, and either may be wrong until the monitor decides.
                refused.set(refused.get() + u32::from(!ok && !flow_isolated));
                ok
            };
            // A velocity bit-identical to the previous sample's while the delayed state moves
            // is a frozen frame (a live PX4Flow's integrals never repeat exactly at speed):
            // not used before the monitor has seen enough of it to isolate the flow (its zero
            // gyro would turn the published heading off in a turn within the horizon).
            let moving = libm::fabs(x[state::V]) >= self.config.consistency.moving_speed_mps;
            let mut prev_bits: Option<[u64; 2]> = None;
            let mut not_repeated = |m: &FlowMeas| {
                let bits = m.velocity_body_mps.map(f64::to_bits);
                let repeated = prev_bits == Some(bits);
                prev_bits = Some(bits);
                !(moving && repeated)
            };
            let recent = self.filter.recent_flow().map(|(t, m)| (*t, m));
            let buffered = self.buffer.iter().filter_map(|e| match &e.m.kind {
                MeasurementKind::Flow(f) => Some((e.t_fuse_ns, f)),
                _ => None,
            });
            let flows = recent
                .chain(buffered)
                .filter(|(t, m)| not_repeated(m) && usable(*t, m));
            let pose = self.predictor.predict(
                &self.filter,
                self.filter.flow.config(),
                self.filter.process_noise(),
                flows,
                t_out,
                correction,
                accel,
            );
            if pose.t_last_flow_ns != i64::MIN {
                let w = &mut self.filter.watermark_ns[Sensor::Flow.index()];
                *w = (*w).max(pose.t_last_flow_ns);
            }
            // A flow sample the delayed state cannot explain counts like a correction still
            // being spread: the protection level covers how far the two poses lie apart.
            offset_xy_m = pose.offset_xy_m + pose.flow_disagreement_m;
            filter_sigma_m = pose.filter_sigma_xy_m;
            Output {
                t_ns: t_out,
                t_horizon_ns: self.filter.ekf.t_ns,
                x_m: pose.x_m,
                y_m: pose.y_m,
                heading_rad: pose.heading_rad,
                speed_mps: pose.speed_mps,
                yaw_rate_rps: pose.yaw_rate_rps,
                cov: pose.cov,
                hpl_m: f64::INFINITY,
                integrity_risk: self.config.integrity.risk_per_pose,
                status: Status::default(),
            }
        } else {
            Output::uninitialised(t_now_ns, self.filter.t_consumed_ns)
        };
        let warm_grace = self.warm_grace(t_now_ns);
        out.status = self.status(t_now_ns, trigger, &out, warm_grace);
        self.protect(&mut out, filter_sigma_m, offset_xy_m, refused.get() > 0);
        out
    }

    /// The protection level and the integrity flags (README "Integrity"):
    /// `hpl = k·σ_max + |offset| + fault`, k = √(−2 ln risk), σ_max of the filter's predicted
    /// pose, the offset still being spread (the published pose is the filter's plus it) as a
    /// bias, and the fault allowance of what the position rests on — a trusted RTK
    /// fix (`rtk_fault_m`) or degraded GNSS / nothing (`degraded_fault_m`) — plus
    /// `dead_reckoning_fault_per_m` per metre since the last trusted fix. While a usable fix
    /// disagrees with the filter, the level also covers their separation (one of the two is
    /// right). `INTEGRITY_OK` = valid output, no conflict flagged, finite level.
    fn protect(
        &mut self,
        out: &mut Output,
        filter_sigma_m: f64,
        offset_xy_m: f64,
        flow_refused: bool,
    ) {
        let f = &self.filter;
        if !f.initialised {
            self.pl_t_prev_ns = i64::MIN;
            return;
        }
        let ic = &self.config.integrity;
        let g = &f.gnss;
        let trusted_fuse = g.last_fused_trusted == Some(true);
        if g.trust_events != self.pl_trust_events {
            self.pl_trust_events = g.trust_events;
            // A run that agreed with the filter but moved it far: a drift corrected, or a
            // wrong fix holding steady. Only time tells; until then the move bounds the error.
            if g.trust_jump_m > ic.confirm_jump_m {
                self.pl_unresolved_m = self.pl_unresolved_m.max(g.trust_jump_m);
                self.pl_unresolved_t_ns = out.t_ns;
            }
        }
        if trusted_fuse && g.pos.t_last_fuse_ns != self.pl_ref_fuse_ns {
            self.pl_ref_fuse_ns = g.pos.t_last_fuse_ns;
            self.pl_dr_dist_m = 0.0;
            // A fix trusted by overruling the filter (a steady run it disagreed with) may be
            // a wrong integer fix holding steady: it settles the disagreement only after
            // `resolve_s` without one.
            if out.t_ns.saturating_sub(self.pl_unresolved_t_ns) >= s_to_ns(ic.resolve_s) {
                self.pl_unresolved_m = 0.0;
            }
        } else if self.pl_t_prev_ns != i64::MIN {
            let dt = (out.t_ns - self.pl_t_prev_ns).max(0) as f64 * 1e-9;
            self.pl_dr_dist_m += out.speed_mps.abs() * dt;
        }
        self.pl_t_prev_ns = out.t_ns;
        let base = if trusted_fuse {
            ic.rtk_fault_m
        } else {
            ic.degraded_fault_m
        };
        let fault = base + ic.dead_reckoning_fault_per_m * self.pl_dr_dist_m;
        let mut hpl = self.pl_k * filter_sigma_m + offset_xy_m + fault;
        let st = &mut out.status;
        if g.separation_m > 0.0 {
            hpl = hpl.max(g.separation_m + offset_xy_m);
            st.flags |= flags::INTEGRITY_GNSS_DISAGREES;
            self.pl_unresolved_m = self.pl_unresolved_m.max(g.separation_m);
            self.pl_unresolved_t_ns = out.t_ns;
        }
        // An unresolved disagreement bounds the error from below, whichever side was wrong.
        if self.pl_unresolved_m > 0.0 {
            hpl = hpl.max(self.pl_unresolved_m + self.pl_k * filter_sigma_m + offset_xy_m);
        }
        if st.flags & flags::CONTRIB_GNSS_POS != 0 {
            st.flags |= if trusted_fuse && g.trusted() {
                flags::INTEGRITY_RTK_TRUSTED
            } else {
                flags::INTEGRITY_GNSS_DEGRADED
            };
        }
        out.hpl_m = hpl;
        if st.flags & flags::MODE_OUTPUT_VALID != 0
            && st.flags & flags::INTEGRITY_CONFLICT == 0
            && self.pl_unresolved_m == 0.0
            && !flow_refused
            && !f.consistency.flow_suspect(f.ekf.t_ns)
            && hpl.is_finite()
        {
            st.flags |= flags::INTEGRITY_OK;
        }
    }

    /// A step time far ahead of everything the core has seen (the last step and every input
    /// it took) is a clock fault or a bogus trigger — a flow sample stamped 1e18 ns ahead once
    /// timed a step. Stepping there would move the horizon past every later input, and the
    /// core would refuse them all as late for the rest of the run. Such a step is held to
    /// `max_future_ms` beyond the newest of them, and counted (`Status::steps_clamped`).
    fn bounded_step_time(&mut self, t_now_ns: i64) -> i64 {
        let newest = self
            .last_seen_ns
            .iter()
            .copied()
            .fold(self.t_last_step_ns, i64::max);
        if newest == i64::MIN {
            return t_now_ns;
        }
        let bound = newest.saturating_add(self.max_future_ns);
        if t_now_ns > bound {
            self.steps_clamped = self.steps_clamped.saturating_add(1);
            bound
        } else {
            t_now_ns
        }
    }

    fn status(&self, t_now_ns: i64, trigger: Trigger, out: &Output, warm_grace: bool) -> Status {
        let f = &self.filter;
        let t_state = f.ekf.t_ns;
        let mut s = Status {
            rtk_state: f.gnss.rtk_state,
            invalid: self.invalid,
            steps_clamped: self.steps_clamped,
            late: self.late,
            overflow: self.overflow,
            cov_resets: f.cov_resets,
            pos_resets: f.gnss.resets,
            last_reset_delta: f.gnss.last_reset_delta,
            t_last_abs_fix_ns: f.t_last_abs_fix_ns,
            watermark_ns: f.watermark_ns,
            ..Status::default()
        };
        for sensor in Sensor::ALL {
            let r = f.primary_record(sensor);
            let i = sensor.index();
            s.fused[i] = r.fused;
            s.rejected[i] = r.rejected;
            s.unusable[i] = r.unusable;
            s.source_state[i] = if self.last_seen_ns[i] == i64::MIN {
                flags::SOURCE_ABSENT
            } else if t_now_ns.saturating_sub(self.last_seen_ns[i]) > self.lost_ns[i] {
                flags::SOURCE_LOST
            } else if f.is_isolated(sensor) {
                flags::SOURCE_ISOLATED
            } else if f.initialised && r.contributing(t_state, self.contrib_ns[i]) {
                flags::SOURCE_OK
            } else {
                flags::SOURCE_REJECTING
            };
        }
        // A silent or absent receiver has no carrier solution to report.
        if matches!(
            s.source_state[Sensor::Gnss.index()],
            flags::SOURCE_ABSENT | flags::SOURCE_LOST
        ) {
            s.rtk_state = 0;
        }
        if !f.initialised {
            if trigger == Trigger::Timer {
                s.flags |= flags::MODE_TIMER_TICK;
            }
            return s;
        }
        for (record, sensor, bit) in [
            (&f.gnss.pos, Sensor::Gnss, flags::CONTRIB_GNSS_POS),
            (&f.gnss.vel, Sensor::Gnss, flags::CONTRIB_GNSS_VEL),
            (&f.flow.flow, Sensor::Flow, flags::CONTRIB_FLOW),
            (&f.flow.gyro, Sensor::Flow, flags::CONTRIB_GYRO),
            (&f.mag.record, Sensor::Mag, flags::CONTRIB_MAG),
            (&f.wheel.record, Sensor::Wheel, flags::CONTRIB_WHEEL),
        ] {
            if record.contributing(t_state, self.contrib_ns[sensor.index()]) {
                s.flags |= bit;
            }
        }
        let abs_recent = f.t_last_abs_fix_ns != i64::MIN
            && t_state.saturating_sub(f.t_last_abs_fix_ns) <= self.dead_reckoning_ns;
        if !abs_recent {
            s.flags |= flags::MODE_DEAD_RECKONING;
        }
        if f.yaw_observed {
            s.flags |= flags::MODE_YAW_ALIGNED;
        }
        if f.consistency.in_conflict(t_state) {
            s.flags |= flags::INTEGRITY_CONFLICT;
        }
        // Right after a warm start no source has fused yet: the resumed state (its covariance
        // grown over the gap) may stand for a short grace period, if its σ allows.
        let motion_aided = warm_grace
            || s.flags & (flags::CONTRIB_FLOW | flags::CONTRIB_WHEEL | flags::CONTRIB_GNSS_POS)
                != 0;
        if warm_grace || self.is_warm_started() {
            s.flags |= flags::MODE_WARM_START;
        }
        if motion_aided && out.sigma_xy_m() <= self.config.status.valid_max_sigma_xy_m {
            s.flags |= flags::MODE_OUTPUT_VALID;
        }
        if trigger == Trigger::Timer {
            s.flags |= flags::MODE_TIMER_TICK;
        }
        if out.speed_mps.abs() < self.config.status.at_rest_speed_mps
            && out.yaw_rate_rps.abs() < self.config.status.at_rest_yaw_rate_rps
        {
            s.flags |= flags::MODE_AT_REST;
        }
        s
    }

    /// The late inputs of `sensor` so far, `None` if there were none.
    pub fn lateness(&self, sensor: Sensor) -> Option<Lateness> {
        let i = sensor.index();
        (self.late[i] > 0).then(|| Lateness {
            count: self.late[i],
            min_ns: self.late_by_ns[i].0,
            max_ns: self.late_by_ns[i].1,
            horizon_ns: self.horizon_ns,
        })
    }

    /// Every aiding source's record (innovations, test ratios, counts), for health reports.
    pub fn aid_records(&self) -> AidRecords {
        self.filter.records()
    }

    /// The delayed state, its covariance and its time (`None` before initialisation).
    pub fn delayed_state(&self) -> Option<(Vec9, Mat9, i64)> {
        let e = &self.filter.ekf;
        self.filter.initialised.then_some((e.x, e.p, e.t_ns))
    }

    /// Cross-source consistency and adaptive noise, for health reports.
    pub fn consistency(&self) -> ConsistencyReport {
        let f = &self.filter;
        let m = &f.consistency;
        ConsistencyReport {
            isolated: m.isolated,
            isolations: m.isolations,
            flow_frozen: m.flow_frozen,
            conflicts: m.conflicts,
            in_conflict: m.in_conflict(f.ekf.t_ns),
            noise_factor: [
                f.flow.noise_factor(),
                f.wheel.noise_factor(),
                f.mag.noise_factor(),
            ],
        }
    }

    /// Slip rejections of the wheel (a subset of its `rejected` count).
    pub fn wheel_slip_rejections(&self) -> u32 {
        self.filter.wheel.slip_rejections
    }

    /// Full restarts (non-finite state, or a minute without input).
    pub fn restarts(&self) -> u32 {
        self.filter.restarts
    }

    /// Measurements waiting in the buffer.
    pub fn buffered(&self) -> usize {
        self.buffer.len()
    }
}
