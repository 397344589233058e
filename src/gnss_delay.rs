//! `agriloc gnss delay LOG.mcap`: the GNSS measurement delay left after `receiver_latency_ms`,
//! estimated from a logged run.
//!
//! The receiver's ground speed (NAV-PVT velocity, at each fix's stamped `t_meas`) is compared
//! with a dead-reckoned speed that has no such delay: the wheel odometer's (at the middle of
//! its edge interval, as fusion takes it) or the optical flow's (at the middle of its
//! integration window). For each candidate delay `d` on a 1 ms grid the reference is read at
//! `t_meas − d`, its scale is fitted by least squares (a wheel radius or a flow height that is
//! a few % off does not move the delay), and the residual is summed; the best `d` is refined by
//! a parabola through its neighbours. Its uncertainty is a jackknife over contiguous blocks of
//! the run (the spread of the estimates with one block left out), so a run with too few speed
//! changes says so by a large σ rather than by a confident wrong number.
//!
//! A positive delay means the fixes are stamped later than they were measured: raise
//! `receiver_latency_ms` by that much.

use std::fmt;
use std::path::PathBuf;

use agriloc_consumers::logfile::{LoggedSample, read_run};
use shm_types::{GnssFix, WheelOdom};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Reference {
    /// The wheel odometer if the log has one, else the optical flow.
    Auto,
    Wheel,
    Flow,
    /// The simulator's ground-truth speed (`sim/truth`, simulated runs only): the GNSS stamps'
    /// own offset, to check the method and the other references against.
    Truth,
}

#[derive(Debug, Clone, clap::Args)]
pub struct DelayArgs {
    /// A run's log (any segment).
    pub log: PathBuf,
    /// Dead-reckoned speed to compare with.
    #[arg(long, value_enum, default_value_t = Reference::Auto)]
    pub reference: Reference,
    /// Search delays within ±this (ms).
    #[arg(long, default_value_t = 400.0)]
    pub max_ms: f64,
    /// The GNSS antenna's offset from the reference point, forward,left (m): in a turn the
    /// antenna moves faster than the axle (yaw rate × lever arm), which, uncorrected, biases
    /// the delay by tens of ms on tight headland turns. The yaw rate is the fused pose's.
    #[arg(long, value_delimiter = ',', default_values_t = [0.0, 0.0])]
    pub lever_arm: Vec<f64>,
    /// Print a JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Why no delay could be estimated.
#[derive(Debug, Clone, PartialEq)]
pub enum DelayError {
    /// Too few samples of a kind (`what`) in the log.
    TooFew {
        what: &'static str,
        have: usize,
        need: usize,
    },
    /// The best delay is at the edge of the search range.
    AtLimit {
        delay_ms: f64,
        max_ms: f64,
    },
    /// The speed hardly changes: any delay fits as well.
    NoSpeedChange {
        speed_std_mps: f64,
    },
    BadArgument(String),
}

impl fmt::Display for DelayError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooFew { what, have, need } => {
                write!(f, "{have} {what} in the log, at least {need} needed")
            }
            Self::AtLimit { delay_ms, max_ms } => write!(
                f,
                "the best delay {delay_ms:+.0} ms is at the search limit ±{max_ms} ms: widen --max-ms, or the reference does not match the GNSS speed"
            ),
            Self::NoSpeedChange { speed_std_mps } => write!(
                f,
                "the speed hardly changes in this run (σ {speed_std_mps:.3} m/s while moving): a delay cannot be told apart; record a run with starts, stops or speed changes"
            ),
            Self::BadArgument(s) => f.write_str(s),
        }
    }
}

/// The estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct DelayEstimate {
    /// GNSS stamp − true measurement time (ms): add it to `receiver_latency_ms`.
    pub delay_ms: f64,
    /// 1σ, jackknife over [`BLOCKS`] blocks.
    pub sigma_ms: f64,
    /// GNSS speed / reference speed at the best delay.
    pub scale: f64,
    /// RMS residual at the best delay (m/s) and at zero delay.
    pub rms_mps: f64,
    pub rms_at_zero_mps: f64,
    /// GNSS epochs used (moving, reference available over the whole search range).
    pub epochs: usize,
    pub speed_std_mps: f64,
}

/// Blocks of the jackknife.
pub const BLOCKS: usize = 10;
/// Epochs slower than this are left out (a stopped receiver's speed is noise, biased up).
const MIN_SPEED_MPS: f64 = 0.1;
/// Half-width of the reference's averaging window (symmetric: it does not shift the delay).
/// The mean of the interpolated reference over a window several samples wide has about the
/// same noise wherever the window falls; a plain interpolation is noisier exactly on a sample
/// than between two, which pulls the minimum off a delay that lines the two grids up.
const SMOOTH_HALF_S: f64 = 0.1;
/// The reference is read only where its samples are at most this far apart.
const MAX_GAP_S: f64 = 0.5;

/// A sorted reference with the running integral of its linear interpolant.
struct RefSeries {
    t: Vec<f64>,
    v: Vec<f64>,
    /// ∫ v dt from the first sample to sample i.
    c: Vec<f64>,
    /// t[i] − t[i−1] (0 for the first).
    gap_before: Vec<f64>,
}

impl RefSeries {
    fn new(samples: &[(f64, f64)]) -> Self {
        let t: Vec<f64> = samples.iter().map(|s| s.0).collect();
        let v: Vec<f64> = samples.iter().map(|s| s.1).collect();
        let mut c = vec![0.0; t.len()];
        let mut gap_before = vec![0.0; t.len()];
        for i in 1..t.len() {
            let dt = t[i] - t[i - 1];
            c[i] = c[i - 1] + 0.5 * (v[i] + v[i - 1]) * dt;
            gap_before[i] = dt;
        }
        Self {
            t,
            v,
            c,
            gap_before,
        }
    }

    /// The index i with t[i−1] < x ≤ t[i], if x is inside the samples.
    fn segment(&self, x: f64) -> Option<usize> {
        let i = self.t.partition_point(|&s| s < x);
        (i > 0 && i < self.t.len()).then_some(i)
    }

    /// ∫ v dt from the first sample to `x`, within segment i.
    fn cum(&self, x: f64, i: usize) -> f64 {
        let (t0, t1) = (self.t[i - 1], self.t[i]);
        let (v0, v1) = (self.v[i - 1], self.v[i]);
        let w = if t1 > t0 { (x - t0) / (t1 - t0) } else { 0.0 };
        let vx = v0 + w * (v1 - v0);
        self.c[i - 1] + 0.5 * (v0 + vx) * (x - t0)
    }

    /// The mean of the interpolated reference over `t` ± [`SMOOTH_HALF_S`]; None near a gap
    /// or an end.
    fn at(&self, t: f64) -> Option<f64> {
        let (a, b) = (t - SMOOTH_HALF_S, t + SMOOTH_HALF_S);
        let ia = self.segment(a)?;
        let ib = self.segment(b)?;
        if self.gap_before[ia..=ib].iter().any(|&g| g > MAX_GAP_S) {
            return None;
        }
        Some((self.cum(b, ib) - self.cum(a, ia)) / (b - a))
    }
}

/// Least-squares sums of one block at one delay: Σg², Σgr, Σr².
#[derive(Debug, Clone, Copy, Default)]
struct Sums {
    gg: f64,
    gr: f64,
    rr: f64,
    n: usize,
}

impl Sums {
    fn add(&mut self, o: &Sums) {
        self.gg += o.gg;
        self.gr += o.gr;
        self.rr += o.rr;
        self.n += o.n;
    }
    /// Residual sum of squares after the best scale.
    fn rss(&self) -> f64 {
        if self.rr > 0.0 {
            (self.gg - self.gr * self.gr / self.rr).max(0.0)
        } else {
            self.gg
        }
    }
}

/// The delay of `gnss` (time s, speed m/s) against `reference` (time s, speed m/s, sorted or
/// not), searched within ±`max_ms`.
pub fn estimate(
    gnss: &[(f64, f64)],
    reference: &[(f64, f64)],
    max_ms: f64,
) -> Result<DelayEstimate, DelayError> {
    if !(max_ms.is_finite() && (5.0..=2000.0).contains(&max_ms)) {
        return Err(DelayError::BadArgument(
            "--max-ms: must be within 5..2000".into(),
        ));
    }
    let mut r: Vec<(f64, f64)> = reference
        .iter()
        .copied()
        .filter(|s| s.0.is_finite() && s.1.is_finite())
        .collect();
    r.sort_by(|a, b| a.0.total_cmp(&b.0));
    if r.len() < 50 {
        return Err(DelayError::TooFew {
            what: "reference speed samples",
            have: r.len(),
            need: 50,
        });
    }
    let r = RefSeries::new(&r);
    let steps = max_ms.round() as i64;
    let delays: Vec<f64> = (-steps..=steps).map(|k| k as f64 * 1e-3).collect();
    // Epochs usable at every candidate delay, each with its reference speeds.
    let mut rows: Vec<(f64, Vec<f64>)> = Vec::new();
    for &(t, g) in gnss {
        if !(t.is_finite() && g.is_finite()) || g < MIN_SPEED_MPS {
            continue;
        }
        let refs: Option<Vec<f64>> = delays.iter().map(|d| r.at(t - d)).collect();
        if let Some(refs) = refs {
            rows.push((g, refs));
        }
    }
    let need = 5 * BLOCKS;
    if rows.len() < need {
        return Err(DelayError::TooFew {
            what: "moving GNSS epochs with a reference",
            have: rows.len(),
            need,
        });
    }
    let mean = rows.iter().map(|r| r.0).sum::<f64>() / rows.len() as f64;
    let speed_std_mps =
        (rows.iter().map(|r| (r.0 - mean).powi(2)).sum::<f64>() / rows.len() as f64).sqrt();
    if speed_std_mps < 0.02 {
        return Err(DelayError::NoSpeedChange { speed_std_mps });
    }
    // Per block and delay, the sums; contiguous blocks in time (the input order).
    let nd = delays.len();
    let mut blocks = vec![vec![Sums::default(); nd]; BLOCKS];
    for (i, (g, refs)) in rows.iter().enumerate() {
        let b = i * BLOCKS / rows.len();
        for (k, &rv) in refs.iter().enumerate() {
            let s = &mut blocks[b][k];
            s.gg += g * g;
            s.gr += g * rv;
            s.rr += rv * rv;
            s.n += 1;
        }
    }
    let best = |skip: Option<usize>| -> (f64, Sums) {
        let mut tot = vec![Sums::default(); nd];
        for (b, bl) in blocks.iter().enumerate() {
            if Some(b) == skip {
                continue;
            }
            for (t, s) in tot.iter_mut().zip(bl) {
                t.add(s);
            }
        }
        let (k, _) = tot
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.rss().total_cmp(&b.1.rss()))
            .unwrap_or((0, &tot[0]));
        // Parabola through the neighbours.
        let mut d = delays[k];
        if k > 0 && k + 1 < nd {
            let (y0, y1, y2) = (tot[k - 1].rss(), tot[k].rss(), tot[k + 1].rss());
            let den = y0 - 2.0 * y1 + y2;
            if den > 0.0 {
                d += 1e-3 * (0.5 * (y0 - y2) / den).clamp(-1.0, 1.0);
            }
        }
        (d, tot[k])
    };
    let (d_best, at_best) = best(None);
    let delay_ms = d_best * 1e3;
    if delay_ms.abs() >= max_ms - 1.0 {
        return Err(DelayError::AtLimit { delay_ms, max_ms });
    }
    let loo: Vec<f64> = (0..BLOCKS).map(|b| best(Some(b)).0 * 1e3).collect();
    let m = loo.iter().sum::<f64>() / BLOCKS as f64;
    let n = BLOCKS as f64;
    let sigma_ms = ((n - 1.0) / n * loo.iter().map(|x| (x - m).powi(2)).sum::<f64>()).sqrt();
    let mut zero = Sums::default();
    for bl in &blocks {
        zero.add(&bl[steps as usize]);
    }
    Ok(DelayEstimate {
        delay_ms,
        sigma_ms,
        scale: if at_best.rr > 0.0 {
            at_best.gr / at_best.rr
        } else {
            f64::NAN
        },
        rms_mps: (at_best.rss() / at_best.n.max(1) as f64).sqrt(),
        rms_at_zero_mps: (zero.rss() / zero.n.max(1) as f64).sqrt(),
        epochs: rows.len(),
        speed_std_mps,
    })
}

/// Speeds (time s, m/s) of a log per source.
#[derive(Debug, Default)]
pub struct LogSpeeds {
    pub gnss: Vec<(f64, f64)>,
    pub wheel: Vec<(f64, f64)>,
    pub flow: Vec<(f64, f64)>,
    pub truth: Vec<(f64, f64)>,
    /// Yaw rate of the fused poses (rad/s).
    pub yaw_rate: Vec<(f64, f64)>,
}

/// The reference point's speed carried to the antenna at `lever` = (forward, left): the
/// antenna's velocity is (v − ω·left, ω·forward) in the body frame. ω is interpolated from
/// `yaw_rate` (time-sorted); a sample without a yaw rate nearby is dropped.
pub fn to_antenna(
    reference: &[(f64, f64)],
    yaw_rate: &[(f64, f64)],
    lever: [f64; 2],
) -> Vec<(f64, f64)> {
    if lever == [0.0, 0.0] {
        return reference.to_vec();
    }
    reference
        .iter()
        .filter_map(|&(t, v)| {
            let i = yaw_rate.partition_point(|s| s.0 < t);
            let (a, b) = (yaw_rate.get(i.checked_sub(1)?)?, yaw_rate.get(i)?);
            if b.0 - a.0 > MAX_GAP_S {
                return None;
            }
            let w = if b.0 > a.0 {
                (t - a.0) / (b.0 - a.0)
            } else {
                0.0
            };
            let omega = a.1 + w * (b.1 - a.1);
            Some((t, (v - omega * lever[1]).hypot(omega * lever[0])))
        })
        .collect()
}

pub fn speeds_of_log(log: &std::path::Path) -> Result<LogSpeeds, String> {
    let run = read_run(log)?;
    let (mut gnss, mut wheel, mut flow, mut truth, mut yaw_rate) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for rec in &run.log.records {
        match rec.typed() {
            Some(LoggedSample::Gnss(f)) if f.fix_type >= 3 && f.has(GnssFix::FLAG_GNSS_FIX_OK) => {
                let v = f.vel_ned_mps;
                gnss.push((f.header.t_meas_ns as f64 * 1e-9, v[0].hypot(v[1])));
            }
            Some(LoggedSample::Odom(o))
                if o.event != WheelOdom::EVENT_HEARTBEAT && o.interval_ns > 0 =>
            {
                // The speed over the last edge interval holds at its middle.
                let t = o.header.t_meas_ns as f64 * 1e-9 - o.interval_ns as f64 * 0.5e-9;
                wheel.push((t, o.speed_mps));
            }
            Some(LoggedSample::Flow(s)) if s.frame_count > 0 && s.quality >= 100 => {
                let v = s.velocity_body_mps;
                flow.push((s.header.t_meas_ns as f64 * 1e-9, v[0].hypot(v[1])));
            }
            Some(LoggedSample::Pose(p)) => {
                yaw_rate.push((p.header.t_meas_ns as f64 * 1e-9, p.yaw_rate_rps));
            }
            Some(LoggedSample::Truth(t)) => {
                truth.push((t.header.t_meas_ns as f64 * 1e-9, t.speed_mps.abs()));
            }
            _ => {}
        }
    }
    gnss.sort_by(|a, b| a.0.total_cmp(&b.0));
    yaw_rate.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(LogSpeeds {
        gnss,
        wheel,
        flow,
        truth,
        yaw_rate,
    })
}

pub fn run(a: &DelayArgs) -> Result<(), String> {
    let sp = speeds_of_log(&a.log)?;
    let (name, reference) = match a.reference {
        Reference::Wheel => ("wheel", &sp.wheel),
        Reference::Flow => ("flow", &sp.flow),
        Reference::Truth => ("ground-truth", &sp.truth),
        Reference::Auto if sp.wheel.len() >= 50 => ("wheel", &sp.wheel),
        Reference::Auto => ("flow", &sp.flow),
    };
    let lever = match a.lever_arm[..] {
        [f, l] if f.is_finite() && l.is_finite() && f.abs() <= 5.0 && l.abs() <= 5.0 => [f, l],
        _ => return Err("--lever-arm: forward,left in metres, each within ±5".into()),
    };
    if lever != [0.0, 0.0] && sp.yaw_rate.len() < 50 {
        return Err(format!(
            "{}: --lever-arm needs the fused poses' yaw rate, and the log has {} poses",
            a.log.display(),
            sp.yaw_rate.len()
        ));
    }
    let reference = to_antenna(reference, &sp.yaw_rate, lever);
    let e = estimate(&sp.gnss, &reference, a.max_ms).map_err(|e| {
        format!(
            "{}: gnss delay against the {name} speed: {e}",
            a.log.display()
        )
    })?;
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "log": a.log.display().to_string(),
                "reference": name,
                "lever_arm_m": lever,
                "delay_ms": e.delay_ms,
                "sigma_ms": e.sigma_ms,
                "scale": e.scale,
                "rms_mps": e.rms_mps,
                "rms_at_zero_mps": e.rms_at_zero_mps,
                "epochs": e.epochs,
                "speed_std_mps": e.speed_std_mps,
            })
        );
    } else {
        println!(
            "{}: GNSS delay against the {name} speed: {:+.1} ms ± {:.1} ms (1σ, jackknife over {BLOCKS} blocks; {} moving epochs, speed σ {:.2} m/s, scale {:.4}, residual {:.4} m/s, {:.4} m/s at 0 ms)",
            a.log.display(),
            e.delay_ms,
            e.sigma_ms,
            e.epochs,
            e.speed_std_mps,
            e.scale,
            e.rms_mps,
            e.rms_at_zero_mps
        );
        println!(
            "{}",
            if e.delay_ms.abs() <= 2.0 * e.sigma_ms.max(1.0) {
                "receiver_latency_ms matches this run (within 2σ)".to_owned()
            } else if e.delay_ms > 0.0 {
                format!(
                    "fixes are stamped {:.0} ms late: raise receiver_latency_ms by {:.0}",
                    e.delay_ms, e.delay_ms
                )
            } else {
                format!(
                    "fixes are stamped {:.0} ms early: lower receiver_latency_ms by {:.0}",
                    -e.delay_ms, -e.delay_ms
                )
            }
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (time s, speed m/s) samples.
    type Series = Vec<(f64, f64)>;

    /// A speed profile with ramps, a wheel reference at 20 Hz with quantisation-like noise and
    /// a 5 Hz GNSS speed stamped `delay` late with 0.02 m/s noise: the delay is recovered.
    fn synthetic(delay_s: f64, seed: u64) -> (Series, Series) {
        let speed = |t: f64| 0.6 + 0.4 * (t * 0.7).sin() + 0.2 * (t * 2.1).sin().max(0.0);
        let mut x = seed;
        let mut noise = |s: f64| {
            // xorshift → uniform → sum of 4 (≈ normal)
            let mut u = 0.0;
            for _ in 0..4 {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                u += (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            }
            u * s * (12.0f64 / 4.0).sqrt()
        };
        let wheel = (0..2400).map(|i| {
            let t = i as f64 * 0.05;
            (t, speed(t) + noise(0.01))
        });
        let wheel: Vec<_> = wheel.collect();
        let gnss = (0..600)
            .map(|i| {
                let t = i as f64 * 0.2;
                (t + delay_s, speed(t) + noise(0.02))
            })
            .collect();
        (gnss, wheel)
    }

    #[test]
    fn a_known_delay_is_recovered_with_its_uncertainty() {
        for (delay_ms, seed) in [(0.0, 1), (60.0, 2), (-45.0, 3), (137.0, 4)] {
            let (g, w) = synthetic(delay_ms * 1e-3, seed);
            let e = estimate(&g, &w, 400.0).unwrap();
            assert!(
                (e.delay_ms - delay_ms).abs() < 6.0,
                "true {delay_ms} ms, estimated {:.2} ± {:.2}",
                e.delay_ms,
                e.sigma_ms
            );
            // The σ is honest: the error is within 3σ, and 120 s of this profile gives a few ms.
            assert!(e.sigma_ms > 0.3 && e.sigma_ms < 5.0, "{e:?}");
            assert!((e.delay_ms - delay_ms).abs() < 3.0 * e.sigma_ms, "{e:?}");
            assert!((e.scale - 1.0).abs() < 0.01, "{e:?}");
            if delay_ms != 0.0 {
                assert!(e.rms_at_zero_mps > e.rms_mps);
            }
        }
    }

    #[test]
    fn unobservable_cases_are_refused_with_a_reason() {
        let flat_w: Vec<_> = (0..2000).map(|i| (i as f64 * 0.05, 0.8)).collect();
        let flat_g: Vec<_> = (0..400).map(|i| (i as f64 * 0.2, 0.8)).collect();
        let e = estimate(&flat_g, &flat_w, 300.0).unwrap_err();
        assert!(matches!(e, DelayError::NoSpeedChange { .. }), "{e}");
        let e = estimate(&flat_g[..10], &flat_w, 300.0).unwrap_err();
        assert!(e.to_string().contains("moving GNSS epochs"), "{e}");
        let (g, w) = synthetic(0.35, 9);
        let e = estimate(&g, &w, 200.0).unwrap_err();
        assert!(matches!(e, DelayError::AtLimit { .. }), "{e}");
    }
}
