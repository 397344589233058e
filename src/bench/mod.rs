//! `agriloc bench ...`: localization accuracy on simulated scenarios (beside the study's
//! linear filters), and the cost of a fusion step.
//!
//! Both run offline: the sensor crates' sim sources (device model → bytes → the real driver
//! and decoder) are polled on one virtual timeline ([`record`]), their samples converted with
//! the fusion process's own conversion, stamped with their arrival time, and fed to the fusion
//! core exactly as the process feeds it ([`record::replay`]).

mod accuracy;
mod faults;
pub mod latency;
mod metrics;
mod peers;
mod record;
mod sensors;
mod speed;

use std::path::PathBuf;

use agriloc_fusion::FusionConfig;
use agriloc_scenario::Scenario;

/// Benchmarks.
#[derive(Debug, clap::Subcommand)]
pub enum Command {
    /// Localization accuracy on simulated scenarios, beside the study's linear filters.
    Accuracy(BenchArgs),
    /// Cost of the fusion step: time per step, heap allocations per step, offline replay speed.
    Fusion(BenchArgs),
    /// The fault suite on the running simulated pipeline (kills, hangs, bad samples, floods,
    /// a second logger, a supervisor kill): detections, recovery, pose outages, misleading
    /// poses, lost records, replay check.
    Faults(faults::FaultArgs),
    /// Pose latency of the live pipeline beside raw iceoryx2 and a no-work chain, same run.
    Latency(latency::LatencyArgs),
}

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    /// Scenario: a built-in name (thesis-straight, field, stress, demo, bumpy-outage,
    /// false-fix, frozen-flow, mud) or a TOML file; repeatable. Default: the suite's
    /// (accuracy), field (fusion).
    #[arg(long)]
    pub scenario: Vec<String>,
    /// Accuracy: the built-in set to run when no --scenario is given: default
    /// (thesis-straight, field, stress), integrity (bumpy-outage, false-fix, frozen-flow,
    /// mud: data the filter was not tuned on) or all.
    #[arg(long, default_value = "default")]
    pub suite: String,
    /// One JSON object per line instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Noise seed (default: the scenario's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Run this many seeds (the seed and the ones after it) and summarise mean and worst.
    #[arg(long, default_value_t = 1)]
    pub seeds: u64,
    /// Also print what the simulated sensors deliver against ground truth (error mean and σ
    /// per sensor), to check the filter's noise settings against.
    #[arg(long)]
    pub sensors: bool,
    /// Write the EKF's every step (pose, truth, error, σ, flags) to DIR/<scenario>.csv.
    #[arg(long, value_name = "DIR")]
    pub trace: Option<PathBuf>,
    /// Filter configuration: a TOML file whose `[fusion]` table overrides the defaults (the
    /// robot's mounting and the site's declination always come from the scenario).
    #[arg(long)]
    pub fusion_config: Option<PathBuf>,
    /// Read the simulated PX4Flow's integral frame at this rate (Hz) instead of the
    /// scenario's `flow.read_rate_hz` (25 Hz; the `demo` scenario reads at 250). Each read's
    /// gyro integral loses its sub-1e-4 rad remainder, so at 250 Hz yaw rates below ~1°/s read
    /// 0; at 25 Hz they survive down to 0.2°/s. The filter decimates flow by time, so no
    /// setting of it depends on the read rate.
    #[arg(long, value_name = "HZ")]
    pub flow_read_hz: Option<f64>,
}

fn load_config(path: Option<&PathBuf>) -> Result<FusionConfig, String> {
    match path {
        Some(p) => agriloc_fusion_node::config::fusion_config_file(p, toml::Table::new())
            .map_err(|e| e.to_string()),
        None => Ok(FusionConfig::default()),
    }
}

fn scenarios(names: &[String], default: &[&str]) -> Result<Vec<Scenario>, String> {
    let names: Vec<String> = if names.is_empty() {
        default.iter().map(|s| (*s).to_owned()).collect()
    } else {
        names.to_vec()
    };
    names
        .iter()
        .map(|n| Scenario::load(n).map_err(|e| e.to_string()))
        .collect()
}

pub fn run(cmd: Command) -> Result<(), String> {
    match cmd {
        Command::Accuracy(a) => {
            let base = load_config(a.fusion_config.as_ref())?;
            if a.seeds == 0 {
                return Err("--seeds must be at least 1".into());
            }
            let mut rows = Vec::new();
            let suite = accuracy::suite(&a.suite)?;
            for mut scn in scenarios(&a.scenario, &suite)? {
                if let Some(hz) = a.flow_read_hz {
                    // Windows beyond 0.2 s are not fused; faster than frames, reads are stale.
                    if !(5.0..=scn.flow.frame_rate_hz).contains(&hz) {
                        return Err(format!(
                            "--flow-read-hz {hz}: must be within 5..={} Hz (the flow frame rate)",
                            scn.flow.frame_rate_hz
                        ));
                    }
                    scn.flow.read_rate_hz = hz;
                    scn.validate("--flow-read-hz", None)
                        .map_err(|e| e.to_string())?;
                }
                let first = a.seed.unwrap_or(scn.seed);
                for k in 0..a.seeds {
                    let seed = first.wrapping_add(k);
                    // One trace per scenario: the first seed's.
                    let trace = if k == 0 { a.trace.as_deref() } else { None };
                    let (r, sensors) = accuracy::evaluate(&scn, Some(seed), &base, trace)
                        .map_err(|e| format!("{} (seed {seed}): {e}", scn.name))?;
                    if a.sensors {
                        if a.json {
                            println!("{sensors}");
                        } else {
                            println!("{sensors:#}");
                        }
                    }
                    if a.json {
                        for row in &r {
                            println!("{row}");
                        }
                    }
                    rows.extend(r);
                }
            }
            let summary = accuracy::summarise(&rows);
            if a.json {
                if a.seeds > 1 {
                    for s in &summary {
                        println!("{s}");
                    }
                }
            } else {
                accuracy::print_table(&rows);
                if a.seeds > 1 {
                    println!("\nover {} seeds: mean (worst)", a.seeds);
                    accuracy::print_summary(&summary);
                }
                accuracy::print_targets(if a.seeds > 1 { &summary } else { &rows });
            }
            Ok(())
        }
        Command::Faults(a) => faults::run(&a),
        Command::Latency(a) => latency::run(&a),
        Command::Fusion(a) => {
            let base = load_config(a.fusion_config.as_ref())?;
            for scn in scenarios(&a.scenario, &["field"])? {
                speed::run(&scn, a.seed, &base, a.json)
                    .map_err(|e| format!("{}: {e}", scn.name))?;
            }
            Ok(())
        }
    }
}
