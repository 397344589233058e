//! An offline run of the four simulated sensors: the sensor crates' sim sources (device model →
//! bytes → the real driver and decoder), polled on one virtual timeline, their samples
//! converted exactly as the fusion process converts them, stamped with the time they would
//! reach the fusion process.

use std::path::PathBuf;

use agriloc_fusion::{Fusion, Measurement, MeasurementKind, Output, Trigger};
use agriloc_fusion_node::convert::{self, GenerationTracker};
use agriloc_producer_runtime::{SensorSource, SimContext, VirtualClock};
use agriloc_scenario::Scenario;
use shm_types::Message;

/// CLOCK_MONOTONIC of scenario time 0 in offline runs (any positive time works).
pub const T0_NS: u64 = 1_000_000_000_000;

/// Publish → fusion receive over iceoryx2 (a few µs to tens of µs on this machine).
const IPC_LATENCY_NS: i64 = 20_000;

/// The fusion process's fallback timer: after this long without flow it ticks every 4 ms
/// (`fusion/node/src/process.rs`: `FLOW_SILENCE_NS`, `TICK`).
const FLOW_SILENCE_NS: i64 = 8_000_000;
const TIMER_PERIOD_NS: i64 = 4_000_000;

/// One measurement with the time it reaches the fusion process.
#[derive(Debug, Clone, Copy)]
pub struct Timed {
    pub t_arrival_ns: i64,
    pub m: Measurement,
}

/// What a run of the sensors produced.
pub struct Recording {
    pub ctx: SimContext,
    /// Arrival order.
    pub inputs: Vec<Timed>,
    /// Samples per sensor (gnss, flow, mag, odom), and GNSS epochs without a local position.
    pub samples: [u64; 4],
    pub gnss_without_position: u64,
    /// Transient poll errors of the sources (simulated bus faults), counted.
    pub poll_errors: u64,
}

/// A sim source and the conversion of its samples.
trait Feed {
    fn due(&self) -> Option<u64>;
    fn poll(&mut self, now_ns: u64, out: &mut Vec<Timed>) -> Result<(), String>;
    fn counts(&self) -> (u64, u64, u64);
}

struct Fed<S: SensorSource> {
    src: S,
    convert: fn(&S::Sample, u32) -> Option<Measurement>,
    /// What the publisher stamps on every sample (`shm_types::Publisher::publish`).
    next_seq: u64,
    pid: u32,
    generations: GenerationTracker,
    samples: u64,
    unconverted: u64,
    poll_errors: u64,
}

impl<S: SensorSource> Fed<S> {
    fn boxed(src: S, pid: u32, convert: fn(&S::Sample, u32) -> Option<Measurement>) -> Box<dyn Feed>
    where
        S: 'static,
    {
        Box::new(Self {
            src,
            convert,
            next_seq: 0,
            pid,
            generations: GenerationTracker::default(),
            samples: 0,
            unconverted: 0,
            poll_errors: 0,
        })
    }
}

impl<S: SensorSource> Feed for Fed<S> {
    fn due(&self) -> Option<u64> {
        if self.src.finished() {
            return None;
        }
        self.src.next_due_ns()
    }

    fn poll(&mut self, now_ns: u64, out: &mut Vec<Timed>) -> Result<(), String> {
        let Self {
            src,
            convert,
            next_seq,
            pid,
            generations,
            samples,
            unconverted,
            ..
        } = self;
        let arrival = i64::try_from(now_ns).unwrap_or(i64::MAX) + IPC_LATENCY_NS;
        let polled = src.poll(now_ns, &mut |mut s: S::Sample| {
            *samples += 1;
            // Published the moment it is emitted.
            let h = s.header_mut();
            h.seq = *next_seq;
            h.producer_pid = *pid;
            h.backend = shm_types::Backend::Sim as u8;
            h.t_pub_ns = now_ns;
            *next_seq += 1;
            let g = generations.generation_of(s.header());
            match convert(&s, g) {
                Some(m) => out.push(Timed {
                    t_arrival_ns: arrival,
                    m,
                }),
                None => *unconverted += 1,
            }
        });
        match polled {
            Ok(()) => Ok(()),
            Err(e) if e.fatal => Err(e.message),
            Err(_) => {
                self.poll_errors += 1;
                Ok(())
            }
        }
    }

    fn counts(&self) -> (u64, u64, u64) {
        (self.samples, self.unconverted, self.poll_errors)
    }
}

/// A calibration file written for one run and removed afterwards.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

/// Runs the scenario's sensors from scenario time 0 to its end.
pub fn record(scenario: &Scenario, seed: Option<u64>) -> Result<Recording, String> {
    let ctx = SimContext::new(scenario.clone(), seed, T0_NS);
    let clock = VirtualClock::new(T0_NS);
    let mut feeds: Vec<(usize, Box<dyn Feed>)> = Vec::new();
    let s = &ctx.scenario;
    if s.gnss.enabled {
        let src = agriloc_gnss::sim_source(&ctx, &agriloc_gnss::GnssSettings::default())
            .map_err(|e| format!("gnss: {e}"))?;
        feeds.push((0, Fed::boxed(src, 1, convert::gnss)));
    }
    if s.flow.enabled {
        let src = agriloc_px4flow::sim_source(
            &ctx,
            clock.clone(),
            &agriloc_px4flow::FlowSettings::default(),
        )
        .map_err(|e| format!("flow: {e}"))?;
        feeds.push((1, Fed::boxed(src, 2, |f, g| Some(convert::flow(f, g)))));
    }
    // The magnetometer is calibrated the way the launcher does it: a simulated free-rotation
    // capture of the same chip, fitted, written to a file the source loads.
    let _calibration;
    if s.mag.enabled {
        let path = std::env::temp_dir().join(format!(
            "agriloc-bench-mag-{}-{}.toml",
            std::process::id(),
            s.name
        ));
        _calibration = TempFile(path.clone());
        agriloc_hmc5883l::calibrate_sim(&ctx, &path)
            .map_err(|e| format!("mag calibration: {e}"))?;
        let settings = agriloc_hmc5883l::MagSettings {
            calibration: Some(path),
            ..Default::default()
        };
        let src = agriloc_hmc5883l::sim_source(&ctx, &settings).map_err(|e| format!("mag: {e}"))?;
        feeds.push((2, Fed::boxed(src, 3, |m, g| Some(convert::mag(m, g)))));
    }
    if s.odom.enabled {
        let src = agriloc_odometer::sim_source(&ctx, &agriloc_odometer::OdomSettings::default())
            .map_err(|e| format!("odom: {e}"))?;
        feeds.push((3, Fed::boxed(src, 4, |w, g| Some(convert::wheel(w, g)))));
    }
    let end = ctx.end_ns();
    let mut inputs = Vec::new();
    let mut last = (u64::MAX, usize::MAX, 0u32);
    loop {
        let mut next: Option<(u64, usize)> = None;
        for (k, (_, f)) in feeds.iter().enumerate() {
            if let Some(d) = f.due()
                && next.is_none_or(|(best, _)| d < best)
            {
                next = Some((d, k));
            }
        }
        let Some((due, k)) = next else { break };
        if due > end {
            break;
        }
        // A source that does not advance would spin forever: refuse it clearly.
        if (due, k) == (last.0, last.1) {
            last.2 += 1;
            if last.2 > 10_000 {
                return Err(format!(
                    "sensor {} does not advance at t = {due} ns",
                    feeds[k].0
                ));
            }
        } else {
            last = (due, k, 0);
        }
        clock.set(due);
        feeds[k].1.poll(due, &mut inputs)?;
    }
    let mut samples = [0u64; 4];
    let (mut unconverted, mut poll_errors) = (0, 0);
    for (i, f) in &feeds {
        let (n, u, e) = f.counts();
        samples[*i] = n;
        if *i == 0 {
            unconverted += u;
        }
        poll_errors += e;
    }
    // Arrival order; ties broken by the total input order, so the order is a pure function
    // of the scenario and seed.
    inputs.sort_by_key(|x| (x.t_arrival_ns, x.m.order_key()));
    Ok(Recording {
        ctx,
        inputs,
        samples,
        gnss_without_position: unconverted,
        poll_errors,
    })
}

/// Feeds a recording to the core exactly as the fusion process does (`process.rs`): every
/// sample is pushed when it arrives; every flow sample triggers a step at its measurement time
/// (unless that is not after the last step); after 8 ms without a flow-triggered step a 4 ms
/// timer steps at the clock time (dead reckoning, or a flow read slower than the timer). `step` performs each step (so a benchmark can time it).
pub fn replay_steps(
    fusion: &mut Fusion,
    inputs: &[Timed],
    mut step: impl FnMut(&mut Fusion, i64, Trigger),
) {
    let mut timer_due: Option<i64> = None;
    let mut last_step = i64::MIN;
    for x in inputs {
        while let Some(t) = timer_due
            && t < x.t_arrival_ns
        {
            let t_k = t.max(last_step.saturating_add(1));
            step(fusion, t_k, Trigger::Timer);
            last_step = t_k;
            timer_due = Some(t + TIMER_PERIOD_NS);
        }
        let _ = fusion.push(&x.m);
        if matches!(x.m.kind, MeasurementKind::Flow(_)) && x.m.t_meas_ns > last_step {
            step(fusion, x.m.t_meas_ns, Trigger::Flow);
            last_step = x.m.t_meas_ns;
            timer_due = Some(x.t_arrival_ns + FLOW_SILENCE_NS);
        }
    }
}

/// [`replay_steps`] handing every output to `on_step`.
pub fn replay(fusion: &mut Fusion, inputs: &[Timed], mut on_step: impl FnMut(&Output, Trigger)) {
    replay_steps(fusion, inputs, |f, t, trigger| {
        let out = f.step(t, trigger);
        on_step(&out, trigger);
    });
}
