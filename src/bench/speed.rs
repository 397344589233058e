//! `agriloc bench fusion`: what one fusion step costs (time, heap allocations) and how fast an
//! offline replay runs, on a recorded scenario.

use std::time::Instant;

use agriloc_fusion::{Fusion, FusionConfig};
use agriloc_scenario::Scenario;
use serde_json::json;

use super::accuracy::config_for;
use super::record::{record, replay, replay_steps};
use shm_types::alloc::{allocations, counting_installed};

fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    sorted[(((sorted.len() - 1) as f64) * p).round() as usize]
}

pub fn run(
    scn: &Scenario,
    seed: Option<u64>,
    base: &FusionConfig,
    json_out: bool,
) -> Result<(), String> {
    if !counting_installed() {
        return Err("the counting allocator is not installed: cannot count allocations".into());
    }
    let t_rec = Instant::now();
    let rec = record(scn, seed)?;
    let record_s = t_rec.elapsed().as_secs_f64();
    let cfg = config_for(base, scn);
    let sim_s = scn.duration_s();

    // Warm-up (caches, branch predictors, lazy statics).
    let mut f = Fusion::new(cfg.clone()).map_err(|e| e.to_string())?;
    replay(&mut f, &rec.inputs, |_, _| {});

    // Replay speed: pushes and steps, nothing else.
    let mut f = Fusion::new(cfg.clone()).map_err(|e| e.to_string())?;
    let mut steps = 0u64;
    let a0 = allocations();
    let t0 = Instant::now();
    replay(&mut f, &rec.inputs, |o, _| {
        steps += 1;
        std::hint::black_box(o);
    });
    let replay_s = t0.elapsed().as_secs_f64();
    let replay_allocs = allocations() - a0;

    // Step time, each step timed on its own (the pushes between steps are not timed).
    let mut f = Fusion::new(cfg).map_err(|e| e.to_string())?;
    let mut times: Vec<u64> = Vec::with_capacity(steps as usize + 16);
    let a1 = allocations();
    replay_steps(&mut f, &rec.inputs, |f, t, trigger| {
        let t0 = Instant::now();
        let o = f.step(t, trigger);
        let dt = t0.elapsed().as_nanos() as u64;
        std::hint::black_box(o);
        if times.len() < times.capacity() {
            times.push(dt);
        }
    });
    let step_allocs = allocations() - a1;
    let n = times.len().max(1) as u64;
    times.sort_unstable();
    let mean = times.iter().sum::<u64>() as f64 / n as f64;
    let (p50, p90, p99, p999, max) = (
        percentile(&times, 0.5),
        percentile(&times, 0.9),
        percentile(&times, 0.99),
        percentile(&times, 0.999),
        times.last().copied().unwrap_or(0),
    );
    let speed = sim_s / replay_s;
    if json_out {
        println!(
            "{}",
            json!({
                "scenario": scn.name,
                "sim_duration_s": sim_s,
                "inputs": rec.inputs.len(),
                "steps": steps,
                "step_ns": { "mean": mean, "p50": p50, "p90": p90, "p99": p99, "p999": p999, "max": max },
                "allocations_per_step": step_allocs as f64 / n as f64,
                "allocations_in_replay": replay_allocs,
                "replay_s": replay_s,
                "replay_speed_x": speed,
                "sensor_recording_s": record_s,
            })
        );
    } else {
        println!(
            "fusion step on {} ({:.0} s simulated, {} inputs, {} steps, release build recommended)",
            scn.name,
            sim_s,
            rec.inputs.len(),
            steps
        );
        println!(
            "  step time   mean {:.2} µs  p50 {:.2} µs  p90 {:.2} µs  p99 {:.2} µs  p99.9 {:.2} µs  max {:.2} µs   (target p99 ≤ 10 µs: {})",
            mean / 1e3,
            p50 as f64 / 1e3,
            p90 as f64 / 1e3,
            p99 as f64 / 1e3,
            p999 as f64 / 1e3,
            max as f64 / 1e3,
            if p99 <= 10_000 { "met" } else { "MISSED" }
        );
        println!(
            "  heap allocations  {} in {} steps = {:.4} per step; {} in the whole replay incl. pushes   (target 0: {})",
            step_allocs,
            n,
            step_allocs as f64 / n as f64,
            replay_allocs,
            if step_allocs == 0 && replay_allocs == 0 {
                "met"
            } else {
                "MISSED"
            }
        );
        println!(
            "  offline replay    {:.3} s for {:.0} s simulated = {:.0}× real time   (target ≥ 1000×: {})",
            replay_s,
            sim_s,
            speed,
            if speed >= 1000.0 { "met" } else { "MISSED" }
        );
        println!(
            "  (recording the four simulated sensors through their drivers and decoders took {:.2} s; not part of the replay)",
            record_s
        );
    }
    Ok(())
}
