//! The live status view: per-service rate, sample age and publisher; every process's health
//! state, message and latency percentiles; the filter status carried on the pose; guidance's
//! errors; and, on simulated runs, the fused pose's error against ground truth.
//!
//! The view is tick-driven (every 100 ms it drains every subscriber; buffers hold 1 s), renders
//! ~1 Hz to **stderr** (stdout's last line belongs to the supervisor's `--json`), and degrades
//! gracefully: a process or stream that is missing is shown as such, never waited for. Its
//! health report carries the truth evaluation (`pose_err_*_um`, `heading_err_*_mdeg`) and a
//! `services` entry per stream, which the run summary uses.

use std::fmt::Write as _;
use std::io::{IsTerminal, Write as _};

use agriloc_defs::status;
use shm_types::clock::{monotonic_ns, sleep_until_ns};
use shm_types::health::HEALTH_PERIOD_NS;
use shm_types::service::{FLOW, GNSS, MAG, ODOM, POSE, ServiceSpec, TRUTH};
use shm_types::{
    Backend, FlowSample, FusedPose, GnssFix, GroundTruth, Health, HealthReporter, Ipc, MagSample,
    Message, Role, Source, Subscriber, WheelOdom,
};

use crate::RunControl;
use crate::board::{BoardState, HealthBoard, hop_name};
use crate::stream_stats::StreamStats;
use crate::truth_eval::PoseEvaluator;

/// Poll period of the view.
pub const TICK_NS: u64 = 100_000_000;
/// Render period.
pub const RENDER_NS: u64 = 1_000_000_000;

/// Roles a complete pipeline runs (all but the status view and the supervisor); the view lists
/// the ones it has not heard of.
pub fn pipeline_roles() -> impl Iterator<Item = Role> {
    Role::ALL
        .into_iter()
        .filter(|r| !matches!(r, Role::Status | Role::Supervisor))
}

/// Index of each stream in [`StatusView::streams`].
const S_GNSS: usize = 0;
const S_FLOW: usize = 1;
const S_MAG: usize = 2;
const S_ODOM: usize = 3;
const S_POSE: usize = 4;
const S_TRUTH: usize = 5;

/// The status view's state and subscriptions (no rendering target: see [`render`]).
pub struct StatusView {
    pub board: HealthBoard,
    gnss: Subscriber<GnssFix>,
    flow: Subscriber<FlowSample>,
    mag: Subscriber<MagSample>,
    odom: Subscriber<WheelOdom>,
    pose: Subscriber<FusedPose>,
    truth: Subscriber<GroundTruth>,
    /// gnss, flow, mag, odom, pose, truth.
    pub streams: [StreamStats; 6],
    /// The newest pose (a copy: the view keeps it across ticks).
    pub last_pose: Option<FusedPose>,
    pub evaluator: PoseEvaluator,
    pub start_ns: u64,
    /// Failed receives on the stream subscribers (the drain stops; the next poll retries).
    pub receive_errors: u64,
}

fn sub<T: Message>(ipc: &Ipc, spec: &ServiceSpec<T>) -> Result<Subscriber<T>, String> {
    ipc.subscriber(spec, spec.qos.max_buffer)
        .map_err(|e| e.to_string())
}

/// Receives every queued sample of `s`, accounting it in `stats` and handing it to `f`; a
/// failed receive is counted in `errors`.
fn drain<T: Message>(
    s: &Subscriber<T>,
    stats: &mut StreamStats,
    errors: &mut u64,
    mut f: impl FnMut(&T),
) {
    s.drain_events(|_| {});
    crate::receive_all(s, errors, |m: &T, t_recv| {
        stats.observe(m.header(), t_recv);
        f(m);
    });
}

impl StatusView {
    pub fn new(ipc: &Ipc) -> Result<Self, String> {
        let now = monotonic_ns();
        Ok(Self {
            board: HealthBoard::new(ipc)?,
            gnss: sub(ipc, &GNSS)?,
            flow: sub(ipc, &FLOW)?,
            mag: sub(ipc, &MAG)?,
            odom: sub(ipc, &ODOM)?,
            pose: sub(ipc, &POSE)?,
            truth: sub(ipc, &TRUTH)?,
            streams: [
                StreamStats::new(GNSS.path, now),
                StreamStats::new(FLOW.path, now),
                StreamStats::new(MAG.path, now),
                StreamStats::new(ODOM.path, now),
                StreamStats::new(POSE.path, now),
                StreamStats::new(TRUTH.path, now),
            ],
            last_pose: None,
            evaluator: PoseEvaluator::default(),
            start_ns: now,
            receive_errors: 0,
        })
    }

    /// Drains every subscriber (truth before poses, so a pose finds its truth).
    pub fn poll(&mut self) {
        self.board.poll();
        let errors = &mut self.receive_errors;
        drain(&self.gnss, &mut self.streams[S_GNSS], errors, |_| {});
        drain(&self.flow, &mut self.streams[S_FLOW], errors, |_| {});
        drain(&self.mag, &mut self.streams[S_MAG], errors, |_| {});
        drain(&self.odom, &mut self.streams[S_ODOM], errors, |_| {});
        let ev = &mut self.evaluator;
        drain(&self.truth, &mut self.streams[S_TRUTH], errors, |t| {
            ev.on_truth(t)
        });
        let last = &mut self.last_pose;
        drain(&self.pose, &mut self.streams[S_POSE], errors, |p| {
            ev.on_pose(p);
            *last = Some(*p);
        });
    }

    /// Closes the rate windows and writes counters and stream statistics into `health`.
    pub fn report(&mut self, health: &mut Health, now: u64) {
        for s in &mut self.streams {
            s.update_rate(now);
            health.set_service(s.service_stats(now));
        }
        self.evaluator.report(health);
        health.set_counter("poses", self.streams[S_POSE].seq.samples as i64);
        health.set_counter("processes_seen", self.board.state.iter().count() as i64);
        health.set_counter(
            "receive_errors",
            (self.receive_errors + self.board.receive_errors) as i64,
        );
    }
}

/// The `agriloc status` role: the view on stderr (unless `--quiet`) and health at 2 Hz.
pub fn run(args: &super::ConsumerArgs) -> Result<(), String> {
    let ns = args.namespace()?;
    let ipc = Ipc::open(&ns, Role::Status).map_err(|e| e.to_string())?;
    let ctl = RunControl::with_duration(args.duration);
    let mode = if args.quiet {
        RenderMode::Off
    } else if std::io::stderr().is_terminal() {
        RenderMode::Screen
    } else {
        RenderMode::Lines
    };
    run_loop(&ipc, &ctl, mode).map(|_| ())
}

/// How the view is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RenderMode {
    Off,
    /// Redraw the whole screen (a terminal).
    Screen,
    /// One summary line per second (a log file or pipe).
    Lines,
}

/// Runs the view until `ctl` says stop; returns it (tests read its state).
pub fn run_loop(ipc: &Ipc, ctl: &RunControl, mode: RenderMode) -> Result<StatusView, String> {
    let mut view = StatusView::new(ipc)?;
    let mut health = HealthReporter::new(ipc, Backend::Derived).map_err(|e| e.to_string())?;
    let mut frame = String::with_capacity(8192);
    let mut next_tick = monotonic_ns();
    let mut last_render = 0u64;
    let mut last_health = 0u64;
    while !ctl.should_stop() {
        view.poll();
        let now = monotonic_ns();
        if now.saturating_sub(last_health) >= HEALTH_PERIOD_NS {
            last_health = now;
            fill_health(&mut view, &mut health, now);
            health.publish_now(now);
        }
        if mode != RenderMode::Off && now.saturating_sub(last_render) >= RENDER_NS {
            last_render = now;
            frame.clear();
            match mode {
                RenderMode::Screen => {
                    frame.push_str("\x1b[H\x1b[2J");
                    render(&view, now, &mut frame);
                }
                _ => {
                    render_line(&view, now, &mut frame);
                    frame.push('\n');
                }
            }
            // A closed stderr must not stop the evaluation.
            let _ = std::io::stderr().write_all(frame.as_bytes());
        }
        next_tick += TICK_NS;
        if next_tick < now {
            next_tick = now + TICK_NS; // fell behind: do not try to catch up
        }
        if !sleep_until_ns(next_tick) {
            break;
        }
    }
    view.poll();
    let now = monotonic_ns();
    fill_health(&mut view, &mut health, now);
    health.publish_final();
    Ok(view)
}

fn fill_health(view: &mut StatusView, health: &mut HealthReporter, now: u64) {
    view.report(health.report(), now);
    let mut line = String::new();
    render_line(view, now, &mut line);
    health.set_message(&line);
    let pose_live = view.streams[S_POSE]
        .silence_ns(now)
        .is_some_and(|s| s < 1_000_000_000);
    health.set_state(if pose_live {
        Health::STATE_RUNNING
    } else {
        Health::STATE_DEGRADED
    });
}

// ---------------------------------------------------------------------------------------------
// Rendering
// ---------------------------------------------------------------------------------------------

/// [`Health::state_name`], with a degraded process in capitals (like `SILENT`, `LOST`).
fn state_name(s: u8) -> &'static str {
    match s {
        Health::STATE_DEGRADED => "DEGRADED",
        _ => Health::state_name(s),
    }
}

fn source_state_name(s: u8) -> &'static str {
    status::source_state(s).map_or("?", |n| n.label)
}

fn rtk_name(s: u8) -> &'static str {
    match s {
        1 => "float",
        2 => "fixed",
        _ => "none",
    }
}

/// Names of the set status bits (`CONTRIB_*`, `MODE_*`, `INTEGRITY_*`), lowest first.
pub fn flag_names(flags: u32, out: &mut String) {
    let mut first = true;
    for n in status::FLAGS {
        if flags & n.value != 0 {
            if !first {
                out.push(' ');
            }
            out.push_str(n.label);
            first = false;
        }
    }
    if first {
        out.push('-');
    }
}

/// The protection level, or "none" when fusion does not vouch for the pose.
fn pl_text(p: &FusedPose) -> String {
    if p.integrity_ok() {
        format!("{:.3}", p.hpl_m)
    } else {
        "none".into()
    }
}

fn ms(ns: u64) -> f64 {
    ns as f64 * 1e-6
}

/// The full view.
pub fn render(view: &StatusView, now: u64, out: &mut String) {
    let up = ms(now.saturating_sub(view.start_ns)) * 1e-3;
    let _ = writeln!(out, "agriloc status — up {up:.1} s");
    // Streams.
    let _ = writeln!(
        out,
        "\n{:<14} {:>8} {:>9} {:>9} {:>6} {:>4} {:>8} {:>8}",
        "SERVICE", "RATE Hz", "AGE ms", "SAMPLES", "GAPS", "PUBS", "BACKEND", "PID"
    );
    for s in &view.streams {
        match s.age_ns(now) {
            Some(age) => {
                let _ = writeln!(
                    out,
                    "{:<14} {:>8.1} {:>9.1} {:>9} {:>6} {:>4} {:>8} {:>8}",
                    s.name,
                    s.rate_hz(),
                    ms(age),
                    s.seq.samples,
                    s.seq.gaps,
                    s.seq.publishers_seen,
                    s.last_backend.name(),
                    s.last_pid
                );
            }
            None => {
                let _ = writeln!(out, "{:<14} {:>8} no samples yet", s.name, "—");
            }
        }
    }
    render_processes(&view.board.state, now, out);
    render_latencies(&view.board.state, out);
    // Filter status.
    let _ = writeln!(out, "\nFILTER");
    match &view.last_pose {
        Some(p) => {
            let st = &p.status;
            out.push_str("  flags: ");
            flag_names(st.flags, out);
            let _ = writeln!(
                out,
                "\n  RTK {}  σxy {:.3} m  PL {} m  cov resets {}  pos resets {}",
                rtk_name(st.rtk_state),
                p.sigma_xy_m(),
                pl_text(p),
                st.cov_resets,
                st.pos_resets
            );
            let _ = writeln!(
                out,
                "  {:<6} {:>10} {:>8} {:>8} {:>8} {:>8}",
                "source", "state", "fused", "reject", "invalid", "late"
            );
            for src in Source::SENSORS {
                let i = src.sensor_index().unwrap_or(0);
                let _ = writeln!(
                    out,
                    "  {:<6} {:>10} {:>8} {:>8} {:>8} {:>8}",
                    src.name(),
                    source_state_name(st.source_state[i]),
                    st.fused[i],
                    st.rejected[i],
                    st.invalid[i],
                    st.late[i]
                );
            }
            // Late inputs are never fused: say why, with fusion's own words (how late, the
            // horizon, the remedy), from its health report.
            if st.late.iter().any(|&n| n > 0)
                && let Some(f) = view.board.state.get(Role::Fusion)
                && !f.report.message().is_empty()
            {
                let _ = writeln!(out, "  not fused: {}", f.report.message());
            }
            let _ = writeln!(
                out,
                "  pose x {:.3} m  y {:.3} m  heading {:.2}°  speed {:.2} m/s  yaw rate {:.2}°/s",
                p.x_m,
                p.y_m,
                p.heading_rad.to_degrees(),
                p.speed_mps,
                p.yaw_rate_rps.to_degrees()
            );
        }
        None => {
            let _ = writeln!(out, "  no pose yet (is fusion running?)");
        }
    }
    // Guidance (from its health report).
    if let Some(g) = view.board.state.get(Role::Guidance) {
        let h = &g.report;
        let c = |n: &str| h.counter(n).unwrap_or(0);
        if c("headland") == 1 {
            let _ = writeln!(out, "\nGUIDANCE headland (turning between rows)");
        } else if c("row") >= 0 {
            let _ = writeln!(
                out,
                "\nGUIDANCE row {}  xte {:+.3} m  heading error {:+.2}°  {:.1} m to the headland{}",
                c("row"),
                c("xte_mm") as f64 * 1e-3,
                c("heading_err_mdeg") as f64 * 1e-3,
                c("remaining_mm") as f64 * 1e-3,
                if c("headland_ahead") == 1 {
                    " (ahead)"
                } else {
                    ""
                }
            );
        } else {
            let _ = writeln!(out, "\nGUIDANCE {}", h.message());
        }
    }
    // Truth.
    let ev = &view.evaluator;
    if ev.position.count > 0 {
        let _ = writeln!(
            out,
            "\nVS TRUTH position now {:.3} m  rms {:.3} m  max {:.3} m  heading now {:.2}°  rms {:.2}°  ({} poses, {} unmatched, skipped: {} start-up, {} not valid, {} non-finite)",
            ev.position.last,
            ev.position.rms(),
            ev.position.max,
            ev.heading.last.to_degrees(),
            ev.heading.rms().to_degrees(),
            ev.position.count,
            ev.unmatched,
            ev.skipped_startup,
            ev.skipped_not_valid,
            ev.skipped_nonfinite
        );
    } else if view.streams[S_TRUTH].seq.samples == 0 {
        let _ = writeln!(out, "\nVS TRUTH no sim/truth (not a simulated run)");
    } else {
        let _ = writeln!(
            out,
            "\nVS TRUTH waiting for valid poses ({} start-up, {} not valid, {} non-finite)",
            ev.skipped_startup, ev.skipped_not_valid, ev.skipped_nonfinite
        );
    }
}

fn render_processes(board: &BoardState, now: u64, out: &mut String) {
    let _ = writeln!(
        out,
        "\n{:<10} {:>8} {:>8} {:>8} {:>7} {:>4}  MESSAGE",
        "PROCESS", "STATE", "PID", "BACKEND", "AGE s", "RST"
    );
    for (role, e) in board.iter() {
        let h = &e.report;
        // A report older than 3 periods means the process stopped reporting.
        let state = if !e.is_final() && e.age_s(now) > 1.5 {
            "SILENT"
        } else {
            state_name(h.state)
        };
        let _ = writeln!(
            out,
            "{:<10} {:>8} {:>8} {:>8} {:>7.1} {:>4}  {}",
            role.name(),
            state,
            h.pid,
            Backend::from_u8(h.backend).name(),
            e.age_s(now),
            e.restarts,
            h.message()
        );
    }
    let missing: Vec<&str> = pipeline_roles()
        .filter(|r| board.get(*r).is_none())
        .map(|r| r.name())
        .collect();
    if !missing.is_empty() {
        let _ = writeln!(out, "not running: {}", missing.join(", "));
    }
}

fn render_latencies(board: &BoardState, out: &mut String) {
    let _ = writeln!(
        out,
        "\n{:<24} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "LATENCY µs", "count", "p50", "p99", "p99.9", "max"
    );
    let mut any = false;
    for (role, e) in board.iter() {
        for l in e.report.latencies() {
            if l.count == 0 {
                continue;
            }
            any = true;
            let _ = writeln!(
                out,
                "{:<24} {:>9} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                hop_name(role, l.name.as_str()),
                l.count,
                l.p50_ns as f64 * 1e-3,
                l.p99_ns as f64 * 1e-3,
                l.p999_ns as f64 * 1e-3,
                l.max_ns as f64 * 1e-3
            );
        }
    }
    if !any {
        let _ = writeln!(out, "(no latency reported yet)");
    }
}

/// One line: pose rate, truth error, the state of each process.
pub fn render_line(view: &StatusView, now: u64, out: &mut String) {
    let up = now.saturating_sub(view.start_ns) as f64 * 1e-9;
    let pose = &view.streams[S_POSE];
    let _ = write!(out, "status {up:.0}s pose {:.0}Hz", pose.rate_hz());
    let ev = &view.evaluator;
    if ev.position.count > 0 {
        let _ = write!(
            out,
            " err {:.3}m rms {:.3}m",
            ev.position.last,
            ev.position.rms()
        );
    }
    if let Some(p) = &view.last_pose {
        let _ = write!(
            out,
            " rtk {} σ {:.3}m PL {}m",
            rtk_name(p.status.rtk_state),
            p.sigma_xy_m(),
            pl_text(p)
        );
    }
    out.push_str(" |");
    for (role, e) in view.board.state.iter() {
        if role == Role::Status {
            continue;
        }
        let _ = write!(out, " {}:{}", role.name(), state_name(e.report.state));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::FusionStatus;

    #[test]
    fn flag_names_list_set_bits() {
        let mut s = String::new();
        flag_names(
            FusionStatus::CONTRIB_FLOW | FusionStatus::MODE_DEAD_RECKONING,
            &mut s,
        );
        assert_eq!(s, "flow DEAD-RECKONING");
        s.clear();
        flag_names(0, &mut s);
        assert_eq!(s, "-");
        s.clear();
        flag_names(FusionStatus::MODE_WARM_START, &mut s);
        assert_eq!(s, "warm-start");
        assert_eq!(source_state_name(FusionStatus::SOURCE_ISOLATED), "ISOLATED");
        assert_eq!(source_state_name(200), "?");
    }

    #[test]
    fn processes_and_latencies_render_with_missing_roles() {
        let mut b = BoardState::default();
        let mut h = Health::zeroed();
        h.pid = 77;
        h.state = Health::STATE_RUNNING;
        h.backend = Backend::Sim as u8;
        h.set_message("hello");
        h.set_latency(shm_types::latency::LatencyHistogram::new("meas_to_pub").stats());
        let mut l = shm_types::latency::LatencyHistogram::new("flow.pub_to_recv");
        l.record_ns(25_000);
        let mut f = Health::zeroed();
        f.set_latency(l.stats());
        let now = 10_000_000_000;
        b.ingest(Role::Gnss, &h, now);
        b.ingest(Role::Fusion, &f, now - 5_000_000_000);
        let mut out = String::new();
        render_processes(&b, now, &mut out);
        assert!(out.contains("gnss"), "{out}");
        assert!(
            out.contains("77") && out.contains("sim") && out.contains("hello"),
            "{out}"
        );
        assert!(out.contains("SILENT"), "fusion's report is 5 s old: {out}");
        assert!(
            out.contains("not running: flow, mag, odom, truth, guidance, logger"),
            "{out}"
        );
        out.clear();
        render_latencies(&b, &mut out);
        assert!(out.contains("flow.pub_to_fusion"), "{out}");
        assert!(
            !out.contains("gnss.meas_to_pub"),
            "empty histograms are not listed: {out}"
        );
        out.clear();
        render_latencies(&BoardState::default(), &mut out);
        assert!(out.contains("no latency reported yet"));
    }
}
