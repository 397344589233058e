//! [`HealthBoard`]: the latest health report of every process, and the run summary built from it.
//!
//! The board subscribes to `health/<role>` for every role and keeps the newest report per role
//! (with the number received and whether the final report, [`Health::STATE_FINAL`], arrived). The
//! status view shows it; the supervisor turns it into the run summary with [`summary_json`].
//!
//! # Summary JSON
//! * `services`: service path → `{samples, gaps, publishers_seen, rate_hz, reported_by}`, taken
//!   from the `services` array of the reports, preferring the logger (which sees every service),
//!   then status, fusion, guidance and the rest;
//! * `latency_us`: hop → `{count, min, p50, p90, p99, p999, max}` in µs, from every report's
//!   latencies, named by [`hop_name`];
//! * `final_error_m`, `rms_error_m`, `max_error_m`, `error_samples`, `final_heading_error_deg`,
//!   `rms_heading_error_deg`: fused pose vs ground truth, from the report that carries the
//!   `pose_err_*` counters (the status view; `null` when no such report exists);
//! * `integrity`: `poses_ok` (evaluated poses flagged `INTEGRITY_OK`), `misleading` (of those,
//!   error beyond the protection level), `outside_ellipse_999`, and the protection level while
//!   RTK fixed is trusted, `pl_rtk_fixed_{mean,p95,max}_m`, from the same report;
//! * `processes`: role → `{state, pid, backend, uptime_s, reports, final, message, counters}`;
//! * `complete`: every process that reported has sent its final report.

use core::time::Duration;
use std::collections::BTreeMap;

use iceoryx2::prelude::*;
use serde_json::{Map, Value, json};
use shm_types::clock::monotonic_ns;
use shm_types::msg::{Backend, LatencyStats};
use shm_types::service::health;
use shm_types::{Health, Ipc, Role, Subscriber};

/// What the board knows about one process.
#[derive(Debug, Clone, Copy)]
pub struct BoardEntry {
    pub report: Health,
    /// When the newest report was received (CLOCK_MONOTONIC ns).
    pub t_recv_ns: u64,
    pub reports: u64,
    /// Times the reporting pid changed (the process was restarted or swapped).
    pub restarts: u64,
}

impl BoardEntry {
    pub fn is_final(&self) -> bool {
        self.report.state == Health::STATE_FINAL
    }
    /// Seconds since the newest report.
    pub fn age_s(&self, now_ns: u64) -> f64 {
        now_ns.saturating_sub(self.t_recv_ns) as f64 * 1e-9
    }
}

/// The latest report per role; no I/O (see [`HealthBoard`] for the subscribing side).
#[derive(Debug, Clone, Default)]
pub struct BoardState {
    entries: [Option<BoardEntry>; Role::ALL.len()],
}

fn slot(role: Role) -> usize {
    Role::ALL.iter().position(|r| *r == role).unwrap_or(0)
}

impl BoardState {
    /// Takes a report of `role` received at `t_recv_ns`.
    pub fn ingest(&mut self, role: Role, h: &Health, t_recv_ns: u64) {
        let e = &mut self.entries[slot(role)];
        match e {
            Some(entry) => {
                if entry.report.pid != h.pid {
                    entry.restarts += 1;
                }
                entry.report = *h;
                entry.t_recv_ns = t_recv_ns;
                entry.reports += 1;
            }
            None => {
                *e = Some(BoardEntry {
                    report: *h,
                    t_recv_ns,
                    reports: 1,
                    restarts: 0,
                })
            }
        }
    }

    pub fn get(&self, role: Role) -> Option<&BoardEntry> {
        self.entries[slot(role)].as_ref()
    }

    /// Every role that reported, in [`Role::ALL`] order.
    pub fn iter(&self) -> impl Iterator<Item = (Role, &BoardEntry)> {
        Role::ALL
            .iter()
            .zip(&self.entries)
            .filter_map(|(r, e)| e.as_ref().map(|e| (*r, e)))
    }

    pub fn is_final(&self, role: Role) -> bool {
        self.get(role).is_some_and(|e| e.is_final())
    }

    /// True when every role in `roles` has sent its final report.
    pub fn all_final(&self, roles: &[Role]) -> bool {
        roles.iter().all(|r| self.is_final(*r))
    }

    /// The value of counter `name` in the first report (in [`Role::ALL`] order) that has it.
    pub fn counter(&self, name: &str) -> Option<(Role, i64)> {
        self.iter()
            .find_map(|(r, e)| e.report.counter(name).map(|v| (r, v)))
    }
}

/// Subscribes to every role's health service and keeps the latest report per role.
pub struct HealthBoard {
    subs: Vec<(Role, Subscriber<Health>)>,
    pub state: BoardState,
    /// Failed receives of health reports (the drain stops; the next poll retries).
    pub receive_errors: u64,
}

impl HealthBoard {
    pub fn new(ipc: &Ipc) -> Result<Self, String> {
        let mut subs = Vec::with_capacity(Role::ALL.len());
        for r in Role::ALL {
            let spec = health(r);
            subs.push((
                r,
                ipc.subscriber(&spec, spec.qos.max_buffer)
                    .map_err(|e| e.to_string())?,
            ));
        }
        Ok(Self {
            subs,
            state: BoardState::default(),
            receive_errors: 0,
        })
    }

    /// Takes every queued report; returns how many arrived.
    pub fn poll(&mut self) -> usize {
        poll_subs(&self.subs, &mut self.state, &mut self.receive_errors)
    }

    /// Polls until `done(&state)` holds or `timeout` passes, waking on every report (a WaitSet
    /// on the health listeners, no sleeping). Returns whether `done` held.
    ///
    /// A termination signal arriving meanwhile is latched ([`shm_types::clock::request_stop`])
    /// but does not end the wait: the caller is usually stopping already and waits, bounded by
    /// `timeout`, for the processes' final reports.
    pub fn wait_until(
        &mut self,
        timeout: Duration,
        mut done: impl FnMut(&BoardState) -> bool,
    ) -> Result<bool, String> {
        let deadline = monotonic_ns().saturating_add(timeout.as_nanos() as u64);
        self.poll();
        if done(&self.state) {
            return Ok(true);
        }
        let waitset = WaitSetBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| format!("health board: WaitSet: {e:?}"))?;
        let mut guards = Vec::with_capacity(self.subs.len());
        for (_, s) in &self.subs {
            guards.push(
                waitset
                    .attach_notification(s.listener())
                    .map_err(|e| format!("health board: attach: {e:?}"))?,
            );
        }
        loop {
            let now = monotonic_ns();
            if now >= deadline {
                return Ok(false);
            }
            let left = Duration::from_nanos((deadline - now).min(100_000_000));
            let r =
                waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, left);
            crate::waitset_continues(r, "health board")?;
            // Whatever woke us, every queued report is taken (which also drains the listeners).
            poll_subs(&self.subs, &mut self.state, &mut self.receive_errors);
            if done(&self.state) {
                return Ok(true);
            }
        }
    }
}

fn poll_subs(
    subs: &[(Role, Subscriber<Health>)],
    state: &mut BoardState,
    errors: &mut u64,
) -> usize {
    let mut n = 0;
    for (role, sub) in subs {
        sub.drain_events(|_| {});
        n += crate::receive_all(sub, errors, |h: &Health, t_recv| {
            state.ingest(*role, h, t_recv)
        }) as usize;
    }
    n
}

impl core::ops::Deref for HealthBoard {
    type Target = BoardState;
    fn deref(&self) -> &BoardState {
        &self.state
    }
}

// ---------------------------------------------------------------------------------------------
// Summary
// ---------------------------------------------------------------------------------------------

/// Hops that name the whole pipeline and keep their name whoever reports them.
pub const PIPELINE_HOPS: [&str; 1] = ["end_to_end"];

/// The summary name of latency `name` reported by `role`:
/// * `<x>_to_recv` becomes `<x>_to_<role>` (`flow.pub_to_recv` from fusion →
///   `flow.pub_to_fusion`; `pose.pub_to_recv` from guidance → `pose.pub_to_guidance`);
/// * a name without a `.` is prefixed with the role (`meas_to_pub` from gnss →
///   `gnss.meas_to_pub`, `compute` from fusion → `fusion.compute`), except [`PIPELINE_HOPS`];
/// * anything else is kept.
pub fn hop_name(role: Role, name: &str) -> String {
    if let Some(stem) = name.strip_suffix("_to_recv") {
        return format!("{stem}_to_{}", role.name());
    }
    if !name.contains('.') && !PIPELINE_HOPS.contains(&name) {
        return format!("{}.{name}", role.name());
    }
    name.to_owned()
}

fn us(ns: u64) -> f64 {
    // Three decimals: ns resolution, printed in µs.
    ns as f64 / 1000.0
}

fn latency_json(l: &LatencyStats) -> Value {
    json!({
        "count": l.count,
        "min": us(l.min_ns),
        "p50": us(l.p50_ns),
        "p90": us(l.p90_ns),
        "p99": us(l.p99_ns),
        "p999": us(l.p999_ns),
        "max": us(l.max_ns),
    })
}

/// Whose `services` entries win when several processes report the same service.
const SERVICE_PRIORITY: [Role; 4] = [Role::Logger, Role::Status, Role::Fusion, Role::Guidance];

/// The run summary (see the module documentation for the fields).
pub fn summary_json(board: &BoardState) -> Value {
    let now = monotonic_ns();
    // services
    let mut services: BTreeMap<String, Value> = BTreeMap::new();
    let order = SERVICE_PRIORITY.iter().copied().chain(
        Role::ALL
            .iter()
            .copied()
            .filter(|r| !SERVICE_PRIORITY.contains(r)),
    );
    for role in order {
        let Some(e) = board.get(role) else { continue };
        for s in e.report.services() {
            let name = s.name.as_str();
            if name.is_empty() || services.contains_key(name) {
                continue;
            }
            services.insert(
                name.to_owned(),
                json!({
                    "samples": s.samples,
                    "gaps": s.gaps,
                    "publishers_seen": s.publishers_seen,
                    "rate_hz": s.rate_mhz as f64 / 1000.0,
                    "reported_by": role.name(),
                }),
            );
        }
    }
    // latencies
    let mut latency = Map::new();
    for (role, e) in board.iter() {
        for l in e.report.latencies() {
            if l.count == 0 {
                continue;
            }
            let mut name = hop_name(role, l.name.as_str());
            if latency.contains_key(&name) {
                name = format!("{name}@{}", role.name());
            }
            latency.insert(name, latency_json(l));
        }
    }
    // errors vs truth
    let errors = board
        .iter()
        .find(|(_, e)| e.report.counter("pose_err_samples").is_some_and(|n| n > 0))
        .map(|(_, e)| e.report);
    let c = |name: &str, scale: f64| -> Value {
        match errors.as_ref().and_then(|h| h.counter(name)) {
            Some(v) => json!(v as f64 * scale),
            None => Value::Null,
        }
    };
    // processes
    let mut processes = Map::new();
    let mut complete = true;
    for (role, e) in board.iter() {
        let h = &e.report;
        complete &= e.is_final();
        let counters: Map<String, Value> = h
            .counters()
            .iter()
            .map(|c| (c.name.as_str().to_owned(), json!(c.value)))
            .collect();
        processes.insert(
            role.name().to_owned(),
            json!({
                "state": Health::state_name(h.state),
                "final": e.is_final(),
                "pid": h.pid,
                "backend": Backend::from_u8(h.backend).name(),
                "uptime_s": h.uptime_ns as f64 * 1e-9,
                "reports": e.reports,
                "restarts": e.restarts,
                "last_report_age_s": e.age_s(now),
                "message": h.message(),
                "counters": counters,
            }),
        );
    }
    json!({
        "services": services,
        "latency_us": latency,
        "final_error_m": c("pose_err_final_um", 1e-6),
        "rms_error_m": c("pose_err_rms_um", 1e-6),
        "max_error_m": c("pose_err_max_um", 1e-6),
        "error_samples": errors.as_ref().and_then(|h| h.counter("pose_err_samples")),
        "error_poses_seen": errors.as_ref().and_then(|h| h.counter("pose_err_poses_seen")),
        "error_skipped": {
            "startup": errors.as_ref().and_then(|h| h.counter("pose_err_startup")),
            "not_valid": errors.as_ref().and_then(|h| h.counter("pose_err_not_valid")),
            "nonfinite": errors.as_ref().and_then(|h| h.counter("pose_err_nonfinite")),
        },
        "integrity": {
            "poses_ok": errors.as_ref().and_then(|h| h.counter("pose_integrity_ok")),
            "misleading": errors.as_ref().and_then(|h| h.counter("pose_misleading")),
            "outside_ellipse_999": errors
                .as_ref()
                .and_then(|h| h.counter("pose_outside_ellipse_999")),
            "pl_rtk_fixed_mean_m": c("pl_rtk_fixed_mean_um", 1e-6),
            "pl_rtk_fixed_p95_m": c("pl_rtk_fixed_p95_um", 1e-6),
            "pl_rtk_fixed_max_m": c("pl_rtk_fixed_max_um", 1e-6),
        },
        "final_heading_error_deg": c("heading_err_final_mdeg", 1e-3),
        "rms_heading_error_deg": c("heading_err_rms_mdeg", 1e-3),
        "processes": processes,
        "complete": complete && board.iter().next().is_some(),
    })
}

/// A human-readable rendering of [`summary_json`]'s object (for the supervisor's stderr).
pub fn summary_text(summary: &Value) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<22} {:>9} {:>6} {:>9}",
        "service", "samples", "gaps", "rate Hz"
    );
    if let Some(m) = summary["services"].as_object() {
        for (name, v) in m {
            let _ = writeln!(
                s,
                "{:<22} {:>9} {:>6} {:>9.1}",
                name,
                v["samples"].as_u64().unwrap_or(0),
                v["gaps"].as_u64().unwrap_or(0),
                v["rate_hz"].as_f64().unwrap_or(0.0)
            );
        }
    }
    let _ = writeln!(
        s,
        "{:<26} {:>8} {:>9} {:>9} {:>9} {:>9}",
        "latency (µs)", "count", "p50", "p99", "p99.9", "max"
    );
    if let Some(m) = summary["latency_us"].as_object() {
        for (name, v) in m {
            let _ = writeln!(
                s,
                "{:<26} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
                name,
                v["count"].as_u64().unwrap_or(0),
                v["p50"].as_f64().unwrap_or(0.0),
                v["p99"].as_f64().unwrap_or(0.0),
                v["p999"].as_f64().unwrap_or(0.0),
                v["max"].as_f64().unwrap_or(0.0)
            );
        }
    }
    match (
        summary["final_error_m"].as_f64(),
        summary["rms_error_m"].as_f64(),
    ) {
        (Some(f), Some(r)) => {
            let _ = writeln!(
                s,
                "pose vs truth: final {:.3} m, rms {:.3} m, max {:.3} m over {} poses",
                f,
                r,
                summary["max_error_m"].as_f64().unwrap_or(0.0),
                summary["error_samples"].as_i64().unwrap_or(0)
            );
        }
        _ => {
            let _ = writeln!(
                s,
                "pose vs truth: not evaluated (no status report with truth)"
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::Message;
    use shm_types::msg::{Name24, ServiceStats};

    fn lat(name: &str, count: u64, p50_ns: u64) -> LatencyStats {
        LatencyStats {
            name: Name24::new(name),
            count,
            min_ns: p50_ns / 2,
            p50_ns,
            p90_ns: p50_ns * 2,
            p99_ns: p50_ns * 3,
            p999_ns: p50_ns * 4,
            max_ns: p50_ns * 10,
        }
    }

    fn svc(name: &str, samples: u64, gaps: u64) -> ServiceStats {
        ServiceStats {
            name: Name24::new(name),
            samples,
            gaps,
            publishers_seen: 1,
            last_age_ns: 0,
            rate_mhz: 250_000,
        }
    }

    fn report(role: Role, pid: u32, state: u8) -> Health {
        let mut h = Health::zeroed();
        h.role = role as u8;
        h.pid = pid;
        h.state = state;
        h
    }

    #[test]
    fn hop_names_come_from_the_reports() {
        assert_eq!(hop_name(Role::Gnss, "meas_to_pub"), "gnss.meas_to_pub");
        assert_eq!(
            hop_name(Role::Fusion, "flow.pub_to_recv"),
            "flow.pub_to_fusion"
        );
        assert_eq!(
            hop_name(Role::Fusion, "gnss.meas_to_recv"),
            "gnss.meas_to_fusion"
        );
        assert_eq!(hop_name(Role::Fusion, "compute"), "fusion.compute");
        assert_eq!(
            hop_name(Role::Guidance, "pose.pub_to_recv"),
            "pose.pub_to_guidance"
        );
        assert_eq!(hop_name(Role::Guidance, "end_to_end"), "end_to_end");
        assert_eq!(
            hop_name(Role::Logger, "recv_to_write"),
            "logger.recv_to_write"
        );
        assert_eq!(hop_name(Role::Fusion, "flow.queue"), "flow.queue");
    }

    #[test]
    fn summary_has_the_required_shape_and_numbers() {
        let mut b = BoardState::default();
        let mut gnss = report(Role::Gnss, 11, Health::STATE_FINAL);
        gnss.backend = Backend::Sim as u8;
        gnss.set_latency(lat("meas_to_pub", 300, 120_000));
        b.ingest(Role::Gnss, &gnss, 1);

        let mut fusion = report(Role::Fusion, 12, Health::STATE_FINAL);
        fusion.set_latency(lat("flow.pub_to_recv", 15_000, 25_000));
        fusion.set_latency(lat("compute", 15_000, 8_000));
        fusion.set_latency(lat("mag.pub_to_recv", 0, 0)); // empty: left out
        fusion.set_service(svc("sensor/flow", 14_990, 99)); // loses to the logger's view
        b.ingest(Role::Fusion, &fusion, 1);

        let mut guidance = report(Role::Guidance, 13, Health::STATE_FINAL);
        guidance.set_latency(lat("pose.pub_to_recv", 15_000, 22_000));
        guidance.set_latency(lat("end_to_end", 14_000, 2_500_000));
        b.ingest(Role::Guidance, &guidance, 1);

        let mut logger = report(Role::Logger, 14, Health::STATE_FINAL);
        logger.set_service(svc("sensor/flow", 15_000, 2));
        logger.set_service(svc("sensor/gnss", 300, 0));
        logger.set_counter("queue_overflow", 0);
        b.ingest(Role::Logger, &logger, 1);

        let mut status = report(Role::Status, 15, Health::STATE_RUNNING);
        status.set_counter("pose_err_samples", 14_000);
        status.set_counter("pose_err_final_um", 12_345);
        status.set_counter("pose_err_rms_um", 20_000);
        status.set_counter("pose_err_max_um", 80_000);
        status.set_counter("heading_err_rms_mdeg", 1_500);
        status.set_service(svc("sim/truth", 15_000, 0));
        b.ingest(Role::Status, &status, 1);

        let s = summary_json(&b);
        assert_eq!(s["services"]["sensor/flow"]["samples"], 15_000);
        assert_eq!(s["services"]["sensor/flow"]["gaps"], 2);
        assert_eq!(s["services"]["sensor/flow"]["reported_by"], "logger");
        assert_eq!(s["services"]["sim/truth"]["reported_by"], "status");
        assert_eq!(s["services"]["sensor/gnss"]["rate_hz"], 250.0);
        let l = &s["latency_us"];
        assert_eq!(l["gnss.meas_to_pub"]["p50"], 120.0);
        assert_eq!(l["gnss.meas_to_pub"]["p99"], 360.0);
        assert_eq!(l["gnss.meas_to_pub"]["p999"], 480.0);
        assert_eq!(l["gnss.meas_to_pub"]["max"], 1200.0);
        assert_eq!(l["flow.pub_to_fusion"]["count"], 15_000);
        assert_eq!(l["fusion.compute"]["p50"], 8.0);
        assert_eq!(l["pose.pub_to_guidance"]["p50"], 22.0);
        assert_eq!(l["end_to_end"]["p50"], 2500.0);
        assert!(l.get("mag.pub_to_fusion").is_none());
        assert!((s["final_error_m"].as_f64().unwrap() - 0.012345).abs() < 1e-12);
        assert!((s["rms_error_m"].as_f64().unwrap() - 0.02).abs() < 1e-12);
        assert!((s["max_error_m"].as_f64().unwrap() - 0.08).abs() < 1e-12);
        assert!((s["rms_heading_error_deg"].as_f64().unwrap() - 1.5).abs() < 1e-12);
        assert_eq!(s["error_samples"], 14_000);
        assert_eq!(s["processes"]["gnss"]["backend"], "sim");
        assert_eq!(s["processes"]["gnss"]["final"], true);
        assert_eq!(s["processes"]["status"]["state"], "running");
        assert_eq!(s["complete"], false, "status has not sent its final report");
        // One line of JSON.
        let line = serde_json::to_string(&s).unwrap();
        assert!(!line.contains('\n'));
        let text = summary_text(&s);
        assert!(text.contains("flow.pub_to_fusion"), "{text}");
        assert!(text.contains("final 0.012 m"), "{text}");
    }

    #[test]
    fn missing_truth_gives_null_errors_and_restarts_are_counted() {
        let mut b = BoardState::default();
        b.ingest(
            Role::Fusion,
            &report(Role::Fusion, 1, Health::STATE_RUNNING),
            1,
        );
        b.ingest(
            Role::Fusion,
            &report(Role::Fusion, 2, Health::STATE_FINAL),
            2,
        );
        let s = summary_json(&b);
        assert!(s["final_error_m"].is_null());
        assert!(s["rms_error_m"].is_null());
        assert_eq!(s["processes"]["fusion"]["restarts"], 1);
        assert_eq!(s["processes"]["fusion"]["reports"], 2);
        assert_eq!(s["complete"], true);
        assert!(b.all_final(&[Role::Fusion]));
        assert!(!b.all_final(&[Role::Fusion, Role::Gnss]));
        assert_eq!(summary_json(&BoardState::default())["complete"], false);
    }
}
