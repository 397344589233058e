//! `agriloc replay LOG [--check]`: runs the fusion core again on the inputs of a logged run (all
//! its segments) and compares every pose with the one the live process published, bit for bit.
//!
//! Every pose carries, per sensor, how many samples the live process had taken from each stream
//! when it computed the pose (`inputs_received`). The replay pushes, before each logged pose,
//! the next logged samples in log order up to those counts, and steps at the pose's time with
//! the same trigger, so it gives the core the same inputs the live step had — also when a
//! stream is not sorted by time (a bad sample stamped 1e18 ns ahead or 10 s back). A sample the logger missed
//! would show as a difference; the pose's `late` counters show inputs that reached the live
//! process after the horizon had passed them.
//!
//! A run may hold several fusion processes (a killed fusion restarted by the supervisor): the
//! poses are grouped by their publisher pid and each process is replayed on its own, from its
//! own start — cold, or the warm-start state its start record (`fusion/state`,
//! `STATE_START_RECORD`) holds — on each stream from the first sample it received (its published
//! `first_input_ns`). A mismatch names the generation it is in.

use std::path::PathBuf;

use agriloc_consumers::logfile::{LoggedSample, read_run};
use agriloc_fusion::FusionConfig;
use agriloc_fusion_node::runner::{FusionRunner, Trigger};
use shm_types::{FlowSample, FusedPose, FusionState, FusionStatus, GnssFix, MagSample, WheelOdom};

/// `agriloc replay`.
#[derive(Debug, Clone, clap::Args)]
pub struct ReplayArgs {
    /// MCAP log written by `agriloc logger` (or by `agriloc demo --log`).
    pub log: PathBuf,
    /// Fusion configuration (a file with a [fusion] table) instead of the one recorded in the log.
    #[arg(long)]
    pub fusion_config: Option<PathBuf>,
    /// Exit with an error unless every replayed pose is bit-identical to the logged one.
    #[arg(long)]
    pub check: bool,
    /// Print the result as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// One input in replay order.
enum Input {
    Gnss(GnssFix),
    Flow(FlowSample),
    Mag(MagSample),
    Odom(WheelOdom),
}

impl Input {
    fn t_meas(&self) -> u64 {
        match self {
            Input::Gnss(s) => s.header.t_meas_ns,
            Input::Flow(s) => s.header.t_meas_ns,
            Input::Mag(s) => s.header.t_meas_ns,
            Input::Odom(s) => s.header.t_meas_ns,
        }
    }

    fn push(&self, runner: &mut FusionRunner) {
        match self {
            Input::Gnss(s) => runner.push_gnss(s),
            Input::Flow(s) => runner.push_flow(s),
            Input::Mag(s) => runner.push_mag(s),
            Input::Odom(s) => runner.push_odom(s),
        };
    }
}

/// One fusion process of the run (poses of one publisher pid).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GenerationReport {
    pub pid: u32,
    /// From its published state (0 if it published none).
    pub generation: u32,
    /// The pid of the fusion whose state it resumed from (a warm start), if any.
    pub warm_from_pid: Option<u32>,
    pub poses: u64,
    pub identical: u64,
    /// Index (within this generation) and description of the first differing pose.
    pub first_difference: Option<(u64, String)>,
    pub first_late: Option<u64>,
}

/// What the replay found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplayReport {
    pub poses: u64,
    pub identical: u64,
    pub inputs: u64,
    /// Index and description of the first differing pose (over all generations, in order).
    pub first_difference: Option<(u64, String)>,
    /// Index of the first logged pose that counted a late input (replay cannot match from there).
    pub first_late: Option<u64>,
    /// Poses logged twice (same publisher and seq), left out.
    pub duplicate_poses: u64,
    pub generations: Vec<GenerationReport>,
}

/// The fields a replay must reproduce: everything but the publisher's header stamps and the
/// trigger's receive time (which are stamps of the live run, not outputs of the filter).
fn differences(live: &FusedPose, replayed: &FusedPose) -> Option<String> {
    let f = |a: f64, b: f64| a.to_bits() == b.to_bits();
    let checks: [(&str, bool); 15] = [
        (
            "t_meas_ns",
            live.header.t_meas_ns == replayed.header.t_meas_ns,
        ),
        ("x_m", f(live.x_m, replayed.x_m)),
        ("y_m", f(live.y_m, replayed.y_m)),
        ("heading_rad", f(live.heading_rad, replayed.heading_rad)),
        ("speed_mps", f(live.speed_mps, replayed.speed_mps)),
        ("yaw_rate_rps", f(live.yaw_rate_rps, replayed.yaw_rate_rps)),
        (
            "cov",
            live.cov.iter().zip(&replayed.cov).all(|(a, b)| f(*a, *b)),
        ),
        ("t_horizon_ns", live.t_horizon_ns == replayed.t_horizon_ns),
        (
            "t_trigger_meas_ns",
            live.t_trigger_meas_ns == replayed.t_trigger_meas_ns,
        ),
        ("watermark_ns", live.watermark_ns == replayed.watermark_ns),
        (
            "t_last_abs_fix_ns",
            live.t_last_abs_fix_ns == replayed.t_last_abs_fix_ns,
        ),
        ("status", live.status == replayed.status),
        ("hpl_m", f(live.hpl_m, replayed.hpl_m)),
        (
            "integrity_risk",
            f(live.integrity_risk, replayed.integrity_risk),
        ),
        (
            "inputs_received (the log lacks samples the live step had)",
            live.inputs_received == replayed.inputs_received,
        ),
    ];
    let bad: Vec<&str> = checks
        .iter()
        .filter(|(_, ok)| !ok)
        .map(|(n, _)| *n)
        .collect();
    (!bad.is_empty()).then(|| {
        let status = if live.status == replayed.status {
            String::new()
        } else {
            format!(" (status live {:?} replayed {:?})", live.status, replayed.status)
        };
        format!(
            "t={} ns differs in {}{status}: live x={:.9} y={:.9} ψ={:.9}, replayed x={:.9} y={:.9} ψ={:.9}",
            live.header.t_meas_ns,
            bad.join(", "),
            live.x_m,
            live.y_m,
            live.heading_rad,
            replayed.x_m,
            replayed.y_m,
            replayed.heading_rad
        )
    })
}

fn late_total(p: &FusedPose) -> u32 {
    p.status.late.iter().sum()
}

/// A fusion process's poses and what it published about its start.
struct Generation {
    pid: u32,
    poses: Vec<FusedPose>,
    start_record: Option<FusionState>,
    /// Its newest published state (first inputs per stream, generation number).
    last_state: Option<FusionState>,
}

/// Replays the inputs of a log through the core with `config`: every fusion process (publisher
/// pid of the poses) separately, each from its own start (cold, or the warm-start state it
/// recorded), on the inputs it received (each stream from the first sample it got).
pub fn replay(
    records: &[agriloc_consumers::logfile::LogRecord],
    config: FusionConfig,
) -> Result<ReplayReport, String> {
    // Per stream in log order (= the order each publisher sent, one publisher at a time).
    let mut streams: [Vec<Input>; 4] = Default::default();
    let mut gens: Vec<Generation> = Vec::new();
    let gen_of = |pid: u32, gens: &mut Vec<Generation>| -> usize {
        match gens.iter().position(|g| g.pid == pid) {
            Some(i) => i,
            None => {
                gens.push(Generation {
                    pid,
                    poses: Vec::new(),
                    start_record: None,
                    last_state: None,
                });
                gens.len() - 1
            }
        }
    };
    for r in records {
        match r.typed() {
            Some(LoggedSample::Gnss(s)) => streams[0].push(Input::Gnss(s)),
            Some(LoggedSample::Flow(s)) => streams[1].push(Input::Flow(s)),
            Some(LoggedSample::Mag(s)) => streams[2].push(Input::Mag(s)),
            Some(LoggedSample::Odom(s)) => streams[3].push(Input::Odom(s)),
            Some(LoggedSample::Pose(p)) => {
                let i = gen_of(p.header.producer_pid, &mut gens);
                gens[i].poses.push(p);
            }
            Some(LoggedSample::State(st)) => {
                let i = gen_of(st.header.producer_pid, &mut gens);
                if st.flags & FusionState::STATE_START_RECORD != 0 {
                    gens[i].start_record.get_or_insert(st);
                } else {
                    gens[i].last_state = Some(st);
                }
            }
            _ => {}
        }
    }
    gens.retain(|g| !g.poses.is_empty());
    let mut report = ReplayReport {
        inputs: streams.iter().map(|s| s.len() as u64).sum(),
        ..Default::default()
    };
    for g in &mut gens {
        g.poses.sort_by_key(|p| p.header.seq);
        let n = g.poses.len();
        g.poses.dedup_by_key(|p| p.header.seq);
        report.duplicate_poses += (n - g.poses.len()) as u64;
    }
    let mut offset = 0u64;
    for g in &gens {
        let gr = replay_generation(g, &streams, &config)?;
        report.poses += gr.poses;
        report.identical += gr.identical;
        if report.first_late.is_none() {
            report.first_late = gr.first_late.map(|k| offset + k);
        }
        if report.first_difference.is_none()
            && let Some((k, d)) = &gr.first_difference
        {
            let start = match gr.warm_from_pid {
                Some(p) => format!("warm-started from pid {p}"),
                None => "cold start".to_owned(),
            };
            report.first_difference = Some((
                offset + k,
                format!(
                    "fusion generation {} (pid {}, {start}), its pose {k}: {d}",
                    gr.generation, gr.pid
                ),
            ));
        }
        offset += gr.poses;
        report.generations.push(gr);
    }
    Ok(report)
}

fn replay_generation(
    g: &Generation,
    streams: &[Vec<Input>; 4],
    config: &FusionConfig,
) -> Result<GenerationReport, String> {
    let warm = g
        .start_record
        .as_ref()
        .and_then(agriloc_fusion_node::warm::warm_state_of);
    let mut runner = match &warm {
        Some(w) => FusionRunner::warm_start(config.clone(), w)
            .map_err(|e| format!("fusion pid {}: its start state: {e}", g.pid))?,
        None => FusionRunner::new(config.clone())?,
    };
    let mut report = GenerationReport {
        pid: g.pid,
        generation: g.last_state.or(g.start_record).map_or(0, |s| s.generation),
        warm_from_pid: warm.and(g.start_record).map(|s| s.origin_pid),
        ..Default::default()
    };
    // Each stream from the first sample this process received (all of it if unknown). That
    // sample is found by its exact time: a stream need not be sorted by time (a sample stamped
    // 1e18 ns ahead, a replayed capture), so "the first at or after" could be an earlier one.
    let first = g.last_state.map(|s| s.first_input_ns).unwrap_or([0; 4]);
    let mut cursor: [usize; 4] = [0; 4];
    for (i, c) in cursor.iter_mut().enumerate() {
        if first[i] > 0 {
            let stream = &streams[i];
            *c = stream
                .iter()
                .position(|s| s.t_meas().max(1) == first[i])
                .or_else(|| stream.iter().position(|s| s.t_meas() >= first[i]))
                .unwrap_or(stream.len());
        }
    }
    for (k, live) in g.poses.iter().enumerate() {
        // Push what the live step had taken: per sensor, the next samples in log order until
        // as many were taken as the pose says (`inputs_received`; the counts wrap at 2³²).
        for (i, stream) in streams.iter().enumerate() {
            while live.inputs_received[i].wrapping_sub(runner.inputs_received()[i]) as i32 > 0 {
                let Some(s) = stream.get(cursor[i]) else {
                    break;
                };
                s.push(&mut runner);
                cursor[i] += 1;
            }
        }
        let trigger = if live.status.flags & FusionStatus::MODE_TIMER_TICK != 0 {
            Trigger::Timer
        } else {
            Trigger::Flow {
                t_meas_ns: live.t_trigger_meas_ns,
                t_recv_ns: live.t_trigger_recv_ns,
            }
        };
        let replayed = runner.step(live.header.t_meas_ns, trigger);
        report.poses += 1;
        if report.first_late.is_none() && late_total(live) > 0 {
            report.first_late = Some(k as u64);
        }
        match differences(live, &replayed) {
            None => report.identical += 1,
            Some(d) => {
                if report.first_difference.is_none() {
                    report.first_difference = Some((k as u64, d));
                }
            }
        }
    }
    Ok(report)
}

fn load_config(
    args: &ReplayArgs,
    metadata: Option<&std::collections::BTreeMap<String, String>>,
) -> Result<(FusionConfig, String), String> {
    let (text, origin) = match &args.fusion_config {
        Some(p) => (
            std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?,
            p.display().to_string(),
        ),
        None => match metadata.and_then(|m| m.get("fusion_config")) {
            Some(t) => (t.clone(), "the log's agriloc.run metadata".to_owned()),
            None => (
                String::new(),
                "defaults (the log records no fusion configuration)".to_owned(),
            ),
        },
    };
    let cfg = agriloc_fusion_node::config::fusion_config(&origin, Some(&text), toml::Table::new())
        .map_err(|e| e.to_string())?;
    Ok((cfg, origin))
}

pub fn run(args: &ReplayArgs) -> Result<(), String> {
    // Every segment of the run (one per logger generation), each up to its last closed chunk.
    let run = read_run(&args.log)?;
    for g in &run.segments {
        if let Some(w) = &g.damage {
            eprintln!("agriloc replay: {}: {w}", g.path.display());
        }
    }
    let log = run.log;
    let meta = log.metadata(agriloc_consumers::logfile::METADATA_RUN);
    let (config, origin) = load_config(args, meta)?;
    let r = replay(&log.records, config)?;
    let verdict = match (&r.first_difference, r.first_late) {
        (None, _) if r.poses > 0 => "bit-identical".to_owned(),
        (None, _) => "no poses in the log".to_owned(),
        (Some((k, d)), Some(late)) if late <= *k => {
            format!(
                "differs from pose {k} on, after live pose {late} counted a late input (expected): {d}"
            )
        }
        (Some((k, d)), _) => format!("differs from pose {k} on: {d}"),
    };
    if args.json {
        println!(
            "{}",
            serde_json::json!({
                "log": args.log.display().to_string(),
                "fusion_config": origin,
                "inputs": r.inputs,
                "poses": r.poses,
                "identical": r.identical,
                "first_difference": r.first_difference.as_ref().map(|(k, d)| serde_json::json!({"pose": k, "detail": d})),
                "first_late": r.first_late,
                "duplicate_poses": r.duplicate_poses,
                "generations": r.generations.iter().map(|g| serde_json::json!({
                    "pid": g.pid,
                    "generation": g.generation,
                    "warm_from_pid": g.warm_from_pid,
                    "poses": g.poses,
                    "identical": g.identical,
                    "first_difference": g.first_difference.as_ref().map(|(k, d)| serde_json::json!({"pose": k, "detail": d})),
                })).collect::<Vec<_>>(),
                "verdict": verdict,
            })
        );
    } else {
        println!(
            "replayed {} inputs, {} poses with the fusion configuration from {origin}: {} of {} bit-identical ({verdict})",
            r.inputs, r.poses, r.identical, r.poses
        );
        if r.generations.len() > 1 {
            for g in &r.generations {
                println!(
                    "  fusion generation {} (pid {}, {}): {} of {} bit-identical",
                    g.generation,
                    g.pid,
                    g.warm_from_pid
                        .map_or("cold start".to_owned(), |p| format!("warm from pid {p}")),
                    g.identical,
                    g.poses
                );
            }
        }
    }
    if args.check && (r.poses == 0 || r.identical != r.poses) {
        return Err(format!("replay check failed: {verdict}"));
    }
    Ok(())
}
