//! The logger: every sample of every service into an MCAP file ([`crate::logfile`]), losslessly.
//!
//! The receive loop waits on an epoll set ([`Poller`]: allocation-free, unlike iceoryx2's WaitSet)
//! holding every service's listener plus a 100 ms timerfd, drains each subscriber that fired, stamps the receive time, accounts sequence gaps
//! ([`StreamStats`]) and copies the sample's bytes into a preallocated buffer of the
//! [`RecordQueue`] — the one copy it makes, and it never touches the file. A writer thread pops
//! the records in receive order and writes them to the MCAP file (zstd chunks, flushed every
//! second so a crash loses at most about a second). If the writer falls behind until the queue is
//! full, the samples that do not fit are counted per service (`dropped`) — never silently lost.
//! On SIGINT/SIGTERM (or `--duration`) the loop drains what is queued in shared memory, the writer
//! drains the queue, writes the `agriloc.logger.summary` metadata and finishes the file, and the
//! logger publishes its final health report.
//!
//! The file is a new *segment* ([`crate::logfile::create_segment`]): `--out run.mcap` writes
//! `run.mcap` if it does not exist, else the first free `run.N.mcap`; an existing file is never
//! opened for writing. A logger that is refused (another live logger in the namespace) is refused
//! before it creates anything.
//!
//! Subscribers use the largest buffer the QoS allows (≥ 1 s of every stream; 16 health reports:
//! 8 s at 2 Hz) and request the whole history each service keeps (≥ 4 s of every stream). A
//! logger restarted after a SIGKILL so also records what its predecessor had received but not
//! flushed and what was published while no logger ran; what the run's previous segment already
//! holds of that history is skipped (the newest (pid, seq) per service is read from the
//! segment's tail before subscribing), and what the history does not reach back to is counted
//! (`missed_across_restart`). On a stop signal the logger goes on draining while the processes
//! that got the same signal still publish (at most [`STOP_LINGER_NS`]).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;

use core::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use shm_types::alloc::allocations;
use shm_types::clock::{TimerFd, monotonic_ns, stop_requested};
use shm_types::health::HEALTH_PERIOD_NS;
use shm_types::latency::LatencyHistogram;
use shm_types::msg::LatencyStats;
use shm_types::poller::Poller;
use shm_types::service::{FLOW, FUSION_STATE, GNSS, MAG, ODOM, POSE, ServiceSpec, TRUTH, health};
use shm_types::{Backend, Health, HealthReporter, Ipc, LinkEvent, Message, Role, Subscriber};

use crate::RunControl;
use crate::logfile::{
    LogCompression, LogWriter, LoggedService, NewSegment, create_segment, existing_segments,
    is_finished, logged_services, newest_samples, run_metadata_of,
};
use crate::record_queue::{RecordMeta, RecordQueue};
use crate::stream_stats::StreamStats;

#[derive(Debug, Clone, clap::Args)]
pub struct LoggerArgs {
    #[command(flatten)]
    pub common: super::ConsumerArgs,
    /// MCAP file to write.
    #[arg(long, default_value = "agriloc.mcap")]
    pub out: std::path::PathBuf,
    /// Chunk compression: none, lz4 or zstd.
    #[arg(long, default_value = "zstd")]
    pub compression: LogCompression,
    /// Buffers between the receive loop and the writer thread for stream samples (864 B each;
    /// 4096 ≈ 4 s of the whole pipeline).
    #[arg(long, default_value_t = 4096)]
    pub queue_slots: usize,
    /// Seconds between flushes of the MCAP file (each closes a chunk).
    #[arg(long, default_value_t = 1.0)]
    pub flush_interval: f64,
    /// Extra `key=value` entries for the file's `agriloc.run` metadata (repeatable); the
    /// supervisor records the effective fusion configuration here, so a replay needs nothing else.
    #[arg(long = "meta", value_name = "KEY=VALUE")]
    pub meta: Vec<String>,
    /// The run this logger records (written into each segment; `agriloc replay` and
    /// `agriloc log` merge the segments of one run). Default: the run of the newest existing
    /// segment if a killed logger of the same namespace and parent left it unfinished, else a
    /// new one.
    #[arg(long)]
    pub run_id: Option<String>,
}

/// Logger parameters (the library form of [`LoggerArgs`]).
#[derive(Debug, Clone)]
pub struct LoggerConfig {
    pub out: PathBuf,
    pub compression: LogCompression,
    /// Stream-sample buffers (864 B each).
    pub small_slots: usize,
    /// Health-report buffers (4216 B each).
    pub large_slots: usize,
    pub flush_period_ns: u64,
    /// Entries added to the file's `agriloc.run` metadata.
    pub run_metadata: BTreeMap<String, String>,
    /// While set, the writer thread takes nothing from the queue: simulates a stalled disk, to
    /// check the overflow accounting (tests) and the queue's depth in seconds (benchmarks).
    /// Ignored once the logger is stopping.
    pub stall_writer: Option<Arc<AtomicBool>>,
    /// See [`LoggerArgs::run_id`].
    pub run_id: Option<String>,
}

impl LoggerConfig {
    pub fn new(out: impl Into<PathBuf>) -> Self {
        Self {
            out: out.into(),
            compression: LogCompression::Zstd,
            small_slots: 4096,
            large_slots: 256,
            flush_period_ns: 1_000_000_000,
            run_metadata: BTreeMap::new(),
            stall_writer: None,
            run_id: None,
        }
    }
}

/// What the logger did, per service and in total.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoggerSummary {
    /// (service path, received, written, dropped on queue overflow, sequence gaps).
    pub services: Vec<ServiceSummary>,
    pub records_written: u64,
    pub queue_overflow: u64,
    pub write_errors: u64,
    pub file_bytes: u64,
    /// The segment written (`run.mcap`, or `run.N.mcap` when earlier segments exist).
    pub path: PathBuf,
    pub segment: u32,
}

#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ServiceSummary {
    pub service: String,
    pub received: u64,
    pub written: u64,
    pub dropped: u64,
    pub gaps: u64,
    pub publishers_seen: u64,
}

impl LoggerSummary {
    pub fn service(&self, path: &str) -> Option<&ServiceSummary> {
        self.services.iter().find(|s| s.service == path)
    }
}

/// Longest time a logger stopped by a signal goes on recording the processes that got the same
/// signal and are still publishing their last samples.
const STOP_LINGER_NS: u64 = 1_000_000_000;

/// The `agriloc logger` role.
pub fn run(args: &LoggerArgs) -> Result<(), String> {
    let ns = args.common.namespace()?;
    let ipc = Ipc::open(&ns, Role::Logger).map_err(|e| e.to_string())?;
    let ctl = RunControl::with_duration(args.common.duration);
    let mut cfg = LoggerConfig::new(&args.out);
    cfg.compression = args.compression;
    cfg.small_slots = args.queue_slots.max(16);
    if args.flush_interval.is_finite() && args.flush_interval > 0.0 {
        cfg.flush_period_ns = (args.flush_interval * 1e9) as u64;
    }
    cfg.run_id = args.run_id.clone();
    cfg.run_metadata
        .insert("scenario".to_owned(), args.common.scenario.clone());
    for kv in &args.meta {
        let (k, v) = kv
            .split_once('=')
            .ok_or_else(|| format!("--meta {kv:?} is not of the form key=value"))?;
        cfg.run_metadata.insert(k.to_owned(), v.to_owned());
    }
    let summary = run_loop(&ipc, &cfg, &ctl)?;
    if summary.write_errors > 0 {
        return Err(format!(
            "{}: {} write errors; the file holds {} of the records received",
            args.out.display(),
            summary.write_errors,
            summary.records_written
        ));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Receive side
// ---------------------------------------------------------------------------------------------

/// One subscribed service, type-erased. Holds no mutable state: the loop keeps the counters
/// beside it.
trait Tap {
    fn listener(&self) -> &Listener<ipc::Service>;
    /// Drains the listener; true if a publisher appeared, left or died (connections are then
    /// updated at once).
    fn drain_events(&self) -> bool;
    /// Receives every queued sample into `queue`; returns how many.
    fn drain(&self, index: u16, queue: &RecordQueue, c: &mut TapCounters) -> u64;
    /// Publishers registered on the service (a SIGKILLed one until its resources are freed).
    fn publishers(&self) -> usize;
}

struct TypedTap<T: Message> {
    sub: Subscriber<T>,
}

#[derive(Debug, Clone, Copy)]
struct TapCounters {
    stats: StreamStats,
    dropped: u64,
    /// Failed receives (the drain stops; the next wake-up retries).
    receive_errors: u64,
    /// The newest sample of this service the run's previous segment holds (producer pid, seq),
    /// until the first newer sample arrived: the history received on connecting repeats it and
    /// what came before, and those are skipped.
    resume_after: Option<(u32, u64)>,
    /// History samples skipped because the previous segment holds them.
    history_duplicates: u64,
    /// Samples of the previous segment's publisher missing between that segment's newest and
    /// this logger's first (published before the oldest history sample: not recoverable).
    missed_across_restart: u64,
}

impl TapCounters {
    /// True if the sample with header `h` is new to the run (not in the previous segment);
    /// accounts the duplicates skipped and the samples missed across the restart.
    fn admit(&mut self, h: &shm_types::SampleHeader) -> bool {
        let Some((pid, seq)) = self.resume_after else {
            return true;
        };
        if h.producer_pid == pid {
            if h.seq <= seq {
                self.history_duplicates += 1;
                return false;
            }
            self.missed_across_restart += h.seq - seq - 1;
        }
        // The first newer sample, or one of another publisher (the segment's publisher is gone,
        // and what it sent after the segment's end cannot be known here).
        self.resume_after = None;
        true
    }
}

impl<T: Message> Tap for TypedTap<T> {
    fn listener(&self) -> &Listener<ipc::Service> {
        self.sub.listener()
    }
    fn drain_events(&self) -> bool {
        let mut link = false;
        self.sub.drain_events(|ev| link |= ev != LinkEvent::Sample);
        if link {
            self.sub.update_connections();
        }
        link
    }
    fn drain(&self, index: u16, queue: &RecordQueue, c: &mut TapCounters) -> u64 {
        let mut receive_errors = c.receive_errors;
        let n = crate::receive_all(&self.sub, &mut receive_errors, |msg: &T, t_recv| {
            let h = msg.header();
            if !c.admit(h) {
                return;
            }
            let TapCounters { stats, dropped, .. } = &mut *c;
            stats.observe(h, t_recv);
            let meta = RecordMeta {
                service: index,
                log_time_ns: t_recv,
                publish_time_ns: h.t_pub_ns,
                seq: h.seq,
            };
            if queue.push(meta, msg.as_bytes()).is_err() {
                *dropped += 1;
            }
        });
        c.receive_errors = receive_errors;
        n
    }
    fn publishers(&self) -> usize {
        self.sub.publishers()
    }
}

/// Subscribes with the largest buffer and the whole history the service keeps: a logger
/// started (or restarted) on a running pipeline also records what was published just before.
fn tap<T: Message>(ipc: &Ipc, spec: &ServiceSpec<T>) -> Result<Box<dyn Tap>, String> {
    let sub = ipc
        .subscriber_with_history(spec, spec.qos.max_buffer, spec.qos.history)
        .map_err(|e| e.to_string())?;
    Ok(Box::new(TypedTap { sub }))
}

/// Subscribes to one logged service (by its path, so the subscriptions follow
/// [`logged_services`] exactly).
fn open_tap(ipc: &Ipc, s: &LoggedService) -> Result<Box<dyn Tap>, String> {
    match s.path {
        p if p == GNSS.path => tap(ipc, &GNSS),
        p if p == FLOW.path => tap(ipc, &FLOW),
        p if p == MAG.path => tap(ipc, &MAG),
        p if p == ODOM.path => tap(ipc, &ODOM),
        p if p == POSE.path => tap(ipc, &POSE),
        p if p == TRUTH.path => tap(ipc, &TRUTH),
        p if p == FUSION_STATE.path => tap(ipc, &FUSION_STATE),
        p => match Role::ALL.into_iter().find(|r| health(*r).path == p) {
            Some(r) => tap(ipc, &health(r)),
            None => Err(format!("logger: no subscriber type for service {p}")),
        },
    }
}

/// Runs the logger until `ctl` says stop, then finishes the file. Publishes health at 2 Hz (with
/// a `services` entry per logged service) and a final report after the file is closed.
pub fn run_loop(ipc: &Ipc, cfg: &LoggerConfig, ctl: &RunControl) -> Result<LoggerSummary, String> {
    let services = logged_services();
    let shared = Arc::new(WriterShared::new(
        RecordQueue::new(cfg.small_slots, cfg.large_slots),
        services.len(),
    ));
    // Everything that can refuse this logger (a second live logger holds `health/logger`)
    // comes before the file is created, and before it subscribes to anything: a refused logger
    // touches no file and takes no history from the publishers.
    let mut health = HealthReporter::new(ipc, Backend::Derived).map_err(|e| e.to_string())?;
    // The run's previous segment (a killed predecessor's): what it holds of each service's
    // history is skipped. Read before subscribing, so the history waits in the queues meanwhile
    // and none of it is overwritten by newer samples.
    let previous = existing_segments(&cfg.out).into_iter().last();
    let run_id = run_id_for(ipc, cfg, previous.as_ref().map(|(_, p)| p.as_path()));
    let resume = previous
        .as_ref()
        .filter(|(_, p)| {
            run_metadata_of(p)
                .and_then(|m| m.get("run_id").cloned())
                .as_deref()
                == Some(run_id.as_str())
        })
        .map(|(_, p)| match newest_samples(p, 16) {
            Ok(m) => m,
            Err(e) => {
                // Not fatal: without it the history is logged twice (readers drop the repeats).
                eprintln!("logger: cannot read {}: {e}", p.display());
                BTreeMap::new()
            }
        })
        .unwrap_or_default();
    let taps = services
        .iter()
        .map(|s| open_tap(ipc, s))
        .collect::<Result<Vec<_>, _>>()?;
    let segment = create_segment(&cfg.out).map_err(|e| e.to_string())?;
    let out = segment.path.clone();
    // Another writer may have created a segment in between: then that one is the previous.
    let resume = if existing_segments(&segment.path)
        .into_iter()
        .rfind(|(k, _)| *k < segment.index)
        == previous
    {
        resume
    } else {
        BTreeMap::new()
    };
    let mut run_metadata = cfg.run_metadata.clone();
    run_metadata.extend(segment_metadata(&segment, run_id));
    let sink = CountingFile::new(segment.file, shared.file_bytes.clone());
    let mut writer = LogWriter::new(
        sink,
        cfg.compression,
        ipc.namespace().as_str(),
        &services,
        &run_metadata,
    )
    .map_err(|e| format!("{}: {e}", out.display()))?;
    // The header, schemas, channels and run metadata reach the disk at once: a logger killed
    // before its first flush still leaves a readable, attributable segment.
    writer
        .flush()
        .map_err(|e| format!("{}: {e}", out.display()))?;
    let now = monotonic_ns();
    let mut counters: Vec<TapCounters> = services
        .iter()
        .map(|s| TapCounters {
            stats: StreamStats::new(s.path, now),
            dropped: 0,
            receive_errors: 0,
            resume_after: resume.get(s.path).copied(),
            history_duplicates: 0,
            missed_across_restart: 0,
        })
        .collect();

    let writer_thread = {
        let shared = shared.clone();
        let path = out.clone();
        let flush = cfg.flush_period_ns;
        let services = services.clone();
        let stall = cfg.stall_writer.clone();
        thread::Builder::new()
            .name("mcap-writer".into())
            .spawn(move || writer_main(writer, &shared, &services, flush, &path, stall))
            .map_err(|e| format!("cannot start the writer thread: {e}"))?
    };

    let timer = TimerFd::periodic(Duration::from_millis(100))
        .map_err(|e| format!("logger: timerfd: {e}"))?;
    // An allocation-free epoll set (iceoryx2's WaitSet allocates on every wait): token i is
    // tap i, the timer comes last.
    let mut poller = Poller::<32>::new().map_err(|e| format!("logger: epoll: {e}"))?;
    for (i, t) in taps.iter().enumerate() {
        poller
            .add(t.listener(), i as u64)
            .map_err(|e| format!("logger: epoll: {e}"))?;
    }
    let token_timer = taps.len() as u64;
    poller
        .add(&timer, token_timer)
        .map_err(|e| format!("logger: epoll: {e}"))?;

    let mut fired = vec![false; taps.len()];
    let mut last_health_ns = 0u64;
    let mut high_water = 0usize;
    let mut loop_allocations = 0u64;
    let mut connect_allocations = 0u64;
    while !ctl.should_stop() {
        // Returns on a notification, the timer, or a signal (then `should_stop` sees it).
        let mut tick = false;
        for token in poller.wait(250) {
            match fired.get_mut(token as usize) {
                Some(f) => *f = true,
                None => tick |= token == token_timer,
            }
        }
        let allocs_before = allocations();
        if tick {
            timer.consume();
        }
        let mut connected = false;
        for (i, t) in taps.iter().enumerate() {
            // On a tick every subscriber is drained (a safety net for a lost notification).
            if fired[i] || tick {
                fired[i] = false;
                connected |= t.drain_events();
                let c = &mut counters[i];
                let publishers_before = c.stats.seq.publishers_seen;
                if t.drain(i as u16, &shared.queue, c) > 0 {
                    shared.wake_writer();
                }
                connected |= c.stats.seq.publishers_seen != publishers_before;
            }
        }
        high_water = high_water.max(shared.queue.len());
        // Connecting to a new publisher maps its segment inside iceoryx2, which allocates; that
        // is counted apart from the steady state. The count is process-wide, so it also holds
        // whatever the writer thread allocated meanwhile (MCAP chunk and index buffers): an upper
        // bound for the receive loop, whose own target is zero.
        let allocs = allocations() - allocs_before;
        if connected {
            connect_allocations += allocs;
        } else {
            loop_allocations += allocs;
        }

        let now = monotonic_ns();
        if now.saturating_sub(last_health_ns) >= HEALTH_PERIOD_NS {
            last_health_ns = now;
            fill_health(&mut health, &mut counters, &shared, high_water, &out, now);
            health.set_counter("loop_allocs_bound", loop_allocations as i64);
            health.set_counter("connect_allocations", connect_allocations as i64);
            health.publish_now(now);
        }
    }
    // What is already queued in shared memory still goes into the file. A signal reaches the
    // whole process group at once (Ctrl-C, or the supervisor's death: every child gets SIGTERM),
    // so the others may still be publishing their last samples while they stop: those go into
    // the file too. The logger drains until no other process publishes (the supervisor's own
    // health aside, and its own), for at most `STOP_LINGER_NS` (a SIGKILLed publisher stays
    // registered until its resources are freed). An orderly stop by the supervisor stops the
    // logger last, when nothing else publishes: no wait.
    let linger_start = monotonic_ns();
    let linger_until =
        linger_start.saturating_add(if stop_requested() { STOP_LINGER_NS } else { 0 });
    let own = [
        shm_types::service::health(Role::Logger).path,
        shm_types::service::health(Role::Supervisor).path,
    ];
    loop {
        for (i, t) in taps.iter().enumerate() {
            t.drain_events();
            t.drain(i as u16, &shared.queue, &mut counters[i]);
        }
        shared.wake_writer();
        let others_publish = taps
            .iter()
            .zip(&services)
            .any(|(t, s)| !own.contains(&s.path) && t.publishers() > 0);
        if !others_publish || monotonic_ns() >= linger_until {
            break;
        }
        // Wakes on a sample or the timer (consumed, so the wait does not spin).
        for token in poller.wait(20) {
            if token == token_timer {
                timer.consume();
            }
        }
    }
    let stop_linger_ms = (monotonic_ns() - linger_start) / 1_000_000;
    let mut summary_meta = summary_metadata(&services, &counters, &shared);
    summary_meta.insert("stop_linger_ms".to_owned(), stop_linger_ms.to_string());
    *lock(&shared.final_summary) = Some(summary_meta);
    shared.done.store(true, Ordering::Release);
    shared.wake_writer();
    let writer_result = writer_thread
        .join()
        .unwrap_or_else(|_| Err("the writer thread panicked".to_owned()));

    let now = monotonic_ns();
    fill_health(&mut health, &mut counters, &shared, high_water, &out, now);
    health.set_counter("stop_linger_ms", stop_linger_ms as i64);
    let mut summary = logger_summary(&services, &counters, &shared);
    summary.path = out.clone();
    summary.segment = segment.index;
    match &writer_result {
        Err(e) => health.set_message(e),
        Ok(()) => health.set_message(&format!(
            "closed {}: {} records, {} bytes",
            out.display(),
            summary.records_written,
            summary.file_bytes
        )),
    }
    health.publish_final();
    writer_result?;
    Ok(summary)
}

/// The run this logger records (see [`LoggerArgs::run_id`]): `--run-id`, else the run of the
/// newest existing segment `previous` if a killed logger of the same namespace and parent left
/// it unfinished, else a new one.
fn run_id_for(ipc: &Ipc, cfg: &LoggerConfig, previous: Option<&Path>) -> String {
    let ns = ipc.namespace().as_str();
    let parent = std::os::unix::process::parent_id().to_string();
    let inherited = previous.and_then(|p| {
        let m = run_metadata_of(p)?;
        let same = m.get("namespace").map(String::as_str) == Some(ns)
            && m.get("parent_pid") == Some(&parent)
            && !is_finished(p).unwrap_or(true);
        same.then(|| m.get("run_id").cloned()).flatten()
    });
    cfg.run_id.clone().or(inherited).unwrap_or_else(|| {
        let unix_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        format!("{ns}-{}-{unix_ns}", std::process::id())
    })
}

/// The segment's place in its run: `segment`, `segment_base`, `run_id`, `parent_pid`.
fn segment_metadata(seg: &NewSegment, run_id: String) -> BTreeMap<String, String> {
    let parent = std::os::unix::process::parent_id().to_string();
    let base = crate::logfile::segment_of(&seg.path).0;
    BTreeMap::from([
        ("segment".to_owned(), seg.index.to_string()),
        (
            "segment_base".to_owned(),
            base.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        ),
        ("run_id".to_owned(), run_id),
        ("parent_pid".to_owned(), parent),
    ])
}

fn fill_health(
    health: &mut HealthReporter,
    counters: &mut [TapCounters],
    shared: &WriterShared,
    high_water: usize,
    out: &Path,
    now: u64,
) {
    let mut received = 0u64;
    let mut dropped = 0u64;
    let mut receive_errors = 0u64;
    let mut duplicates = 0u64;
    let mut missed = 0u64;
    for c in counters.iter_mut() {
        c.stats.update_rate(now);
        received += c.stats.seq.samples;
        dropped += c.dropped;
        receive_errors += c.receive_errors;
        duplicates += c.history_duplicates;
        missed += c.missed_across_restart;
        health.set_service(c.stats.service_stats(now));
    }
    // A restarted logger: history samples its predecessor's segment holds (skipped), and
    // samples neither segment holds (published before the oldest history sample).
    health.set_counter("history_duplicates", duplicates as i64);
    health.set_counter("missed_across_restart", missed as i64);
    let written = shared.records_written.load(Ordering::Relaxed);
    let write_errors = shared.write_errors.load(Ordering::Relaxed);
    let bytes = shared.file_bytes.load(Ordering::Relaxed);
    health.set_counter("records_received", received as i64);
    health.set_counter("records_written", written as i64);
    health.set_counter("queue_overflow", dropped as i64);
    health.set_counter("receive_errors", receive_errors as i64);
    health.set_counter("write_errors", write_errors as i64);
    health.set_counter("file_bytes", bytes as i64);
    health.set_counter("queue_depth", shared.queue.len() as i64);
    health.set_counter("queue_high_water", high_water as i64);
    health.set_counter("flushes", shared.flushes.load(Ordering::Relaxed) as i64);
    health.set_counter(
        "records_flushed",
        shared.records_flushed.load(Ordering::Relaxed) as i64,
    );
    health.report().set_latency(*lock(&shared.recv_to_write));
    if write_errors > 0 {
        health.set_state(Health::STATE_DEGRADED);
        let e = lock(&shared.error).clone().unwrap_or_default();
        health.set_message(&e);
    } else if dropped > 0 {
        health.set_state(Health::STATE_DEGRADED);
        health.set_message(&format!(
            "{dropped} samples dropped: the writer cannot keep up with {}",
            out.display()
        ));
    } else {
        health.set_state(Health::STATE_RUNNING);
        health.set_message(&format!(
            "writing {}: {written} records, {:.1} MB",
            out.display(),
            bytes as f64 * 1e-6
        ));
    }
}

fn summary_metadata(
    services: &[LoggedService],
    counters: &[TapCounters],
    shared: &WriterShared,
) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    let mut overflow = 0;
    for (s, c) in services.iter().zip(counters) {
        // What was handed to the writer; it adds `<service>.written` when it closes the file.
        let handed = c.stats.seq.samples - c.dropped;
        m.insert(
            format!("{}.received", s.path),
            c.stats.seq.samples.to_string(),
        );
        m.insert(format!("{}.queued", s.path), handed.to_string());
        m.insert(format!("{}.dropped", s.path), c.dropped.to_string());
        m.insert(format!("{}.gaps", s.path), c.stats.seq.gaps.to_string());
        m.insert(
            format!("{}.publishers_seen", s.path),
            c.stats.seq.publishers_seen.to_string(),
        );
        m.insert(
            format!("{}.history_duplicates", s.path),
            c.history_duplicates.to_string(),
        );
        m.insert(
            format!("{}.missed_across_restart", s.path),
            c.missed_across_restart.to_string(),
        );
        overflow += c.dropped;
    }
    m.insert("queue_overflow".to_owned(), overflow.to_string());
    m.insert(
        "write_errors_before_close".to_owned(),
        shared.write_errors.load(Ordering::Relaxed).to_string(),
    );
    m.insert("stop_monotonic_ns".to_owned(), monotonic_ns().to_string());
    m
}

fn logger_summary(
    services: &[LoggedService],
    counters: &[TapCounters],
    shared: &WriterShared,
) -> LoggerSummary {
    LoggerSummary {
        services: services
            .iter()
            .zip(counters)
            .zip(&shared.written)
            .map(|((s, c), w)| ServiceSummary {
                service: s.path.to_owned(),
                received: c.stats.seq.samples,
                written: w.load(Ordering::Relaxed),
                dropped: c.dropped,
                gaps: c.stats.seq.gaps,
                publishers_seen: c.stats.seq.publishers_seen,
            })
            .collect(),
        records_written: shared.records_written.load(Ordering::Relaxed),
        queue_overflow: counters.iter().map(|c| c.dropped).sum(),
        write_errors: shared.write_errors.load(Ordering::Relaxed),
        file_bytes: shared.file_bytes.load(Ordering::Relaxed),
        path: PathBuf::new(),
        segment: 0,
    }
}

// ---------------------------------------------------------------------------------------------
// Writer side
// ---------------------------------------------------------------------------------------------

struct WriterShared {
    queue: RecordQueue,
    /// Set by the receive loop once it will push no more.
    done: AtomicBool,
    final_summary: Mutex<Option<BTreeMap<String, String>>>,
    records_written: AtomicU64,
    written: Vec<AtomicU64>,
    write_errors: AtomicU64,
    file_bytes: Arc<AtomicU64>,
    flushes: AtomicU64,
    /// Records written up to the last flush: what a SIGKILL cannot take from the file.
    records_flushed: AtomicU64,
    error: Mutex<Option<String>>,
    recv_to_write: Mutex<LatencyStats>,
    writer_thread: Mutex<Option<thread::Thread>>,
    writer_parked: AtomicBool,
}

impl WriterShared {
    fn new(queue: RecordQueue, services: usize) -> Self {
        Self {
            queue,
            done: AtomicBool::new(false),
            final_summary: Mutex::new(None),
            records_written: AtomicU64::new(0),
            written: (0..services).map(|_| AtomicU64::new(0)).collect(),
            write_errors: AtomicU64::new(0),
            file_bytes: Arc::new(AtomicU64::new(0)),
            flushes: AtomicU64::new(0),
            records_flushed: AtomicU64::new(0),
            error: Mutex::new(None),
            recv_to_write: Mutex::new(LatencyHistogram::new("recv_to_write").stats()),
            writer_thread: Mutex::new(None),
            writer_parked: AtomicBool::new(false),
        }
    }

    /// Wakes the writer if it sleeps (an atomic load when it does not: no syscall per sample).
    fn wake_writer(&self) {
        if self.writer_parked.load(Ordering::SeqCst)
            && let Some(t) = lock(&self.writer_thread).as_ref()
        {
            t.unpark();
        }
    }
}

/// A poisoned lock only means another thread panicked while holding it; the data is counters.
fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn writer_main(
    mut writer: LogWriter<CountingFile>,
    shared: &WriterShared,
    services: &[LoggedService],
    flush_period_ns: u64,
    path: &Path,
    stall: Option<Arc<AtomicBool>>,
) -> Result<(), String> {
    *lock(&shared.writer_thread) = Some(thread::current());
    let mut recv_to_write = LatencyHistogram::new("recv_to_write");
    let mut last_flush = monotonic_ns();
    let mut last_stats = last_flush;
    let mut failed = false;
    loop {
        let mut n = 0u64;
        let stalled = stall.as_ref().is_some_and(|s| s.load(Ordering::Relaxed))
            && !shared.done.load(Ordering::Acquire);
        while let Some(rec) = (!stalled).then(|| shared.queue.pop()).flatten() {
            let m = rec.meta;
            if !failed {
                match writer.write(
                    m.service as usize,
                    m.log_time_ns,
                    m.publish_time_ns,
                    m.seq,
                    rec.bytes(),
                ) {
                    Ok(()) => {
                        shared.records_written.fetch_add(1, Ordering::Relaxed);
                        if let Some(w) = shared.written.get(m.service as usize) {
                            w.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    Err(e) => {
                        // The MCAP writer refuses every write after a failure: stop writing, keep
                        // draining (so the receive side never stalls) and count what is lost.
                        failed = true;
                        *lock(&shared.error) = Some(format!("{}: {e}", path.display()));
                    }
                }
            }
            if failed {
                shared.write_errors.fetch_add(1, Ordering::Relaxed);
            }
            recv_to_write.record_between(m.log_time_ns, monotonic_ns());
            shared.queue.recycle(rec);
            n += 1;
        }
        let now = monotonic_ns();
        if !failed && now.saturating_sub(last_flush) >= flush_period_ns {
            last_flush = now;
            if let Err(e) = writer.flush() {
                failed = true;
                shared.write_errors.fetch_add(1, Ordering::Relaxed);
                *lock(&shared.error) = Some(format!("{}: {e}", path.display()));
            } else {
                shared.flushes.fetch_add(1, Ordering::Relaxed);
                shared.records_flushed.store(
                    shared.records_written.load(Ordering::Relaxed),
                    Ordering::Relaxed,
                );
            }
        }
        if now.saturating_sub(last_stats) >= 250_000_000 {
            last_stats = now;
            *lock(&shared.recv_to_write) = recv_to_write.stats();
        }
        if shared.done.load(Ordering::Acquire) && shared.queue.is_empty() {
            break;
        }
        if n == 0 {
            shared.writer_parked.store(true, Ordering::SeqCst);
            // Re-check after announcing the park, so a push in between is not slept through.
            if shared.queue.is_empty() && !shared.done.load(Ordering::Acquire) {
                thread::park_timeout(Duration::from_millis(20));
            }
            shared.writer_parked.store(false, Ordering::SeqCst);
        }
    }
    *lock(&shared.recv_to_write) = recv_to_write.stats();
    if failed {
        return Err(lock(&shared.error).clone().unwrap_or_default());
    }
    let mut summary = lock(&shared.final_summary).take().unwrap_or_default();
    for (s, w) in services.iter().zip(&shared.written) {
        summary.insert(
            format!("{}.written", s.path),
            w.load(Ordering::Relaxed).to_string(),
        );
    }
    let sink = writer
        .finish(summary)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let file = sink
        .into_file()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    file.sync_all()
        .map_err(|e| format!("{}: sync: {e}", path.display()))?;
    shared.file_bytes.store(
        file.metadata().map(|m| m.len()).unwrap_or(0),
        Ordering::Relaxed,
    );
    Ok(())
}

/// A buffered file that publishes its size (for the health report).
struct CountingFile {
    inner: BufWriter<File>,
    pos: u64,
    size: u64,
    shared_size: Arc<AtomicU64>,
}

impl CountingFile {
    fn new(file: File, shared_size: Arc<AtomicU64>) -> Self {
        Self {
            inner: BufWriter::with_capacity(256 * 1024, file),
            pos: 0,
            size: 0,
            shared_size,
        }
    }

    fn into_file(self) -> std::io::Result<File> {
        self.inner.into_inner().map_err(|e| e.into_error())
    }
}

impl Write for CountingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        if self.pos > self.size {
            self.size = self.pos;
            self.shared_size.store(self.size, Ordering::Relaxed);
        }
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl Seek for CountingFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(pid: u32, seq: u64) -> shm_types::SampleHeader {
        shm_types::SampleHeader {
            seq,
            producer_pid: pid,
            ..Default::default()
        }
    }

    #[test]
    fn the_history_a_restarted_logger_receives_is_skipped_up_to_the_previous_segment() {
        let mut c = TapCounters {
            stats: StreamStats::new("sensor/flow", 0),
            dropped: 0,
            receive_errors: 0,
            resume_after: Some((7, 100)),
            history_duplicates: 0,
            missed_across_restart: 0,
        };
        // History of the same publisher: what the segment holds is skipped, the rest admitted.
        let admitted: Vec<u64> = (90..110).filter(|s| c.admit(&header(7, *s))).collect();
        assert_eq!(admitted, (101..110).collect::<Vec<_>>());
        assert_eq!((c.history_duplicates, c.missed_across_restart), (11, 0));
        // Once past it, even an old number (a restarted producer) is admitted.
        assert!(c.admit(&header(7, 3)));

        // History older than the segment's end is missing: the hole is counted.
        c.resume_after = Some((7, 100));
        assert!(c.admit(&header(7, 105)));
        assert_eq!(c.missed_across_restart, 4);
        // Another publisher: nothing of it is in the segment.
        c.resume_after = Some((7, 100));
        assert!(c.admit(&header(8, 0)));
        assert!(c.admit(&header(7, 50)));
        assert_eq!((c.history_duplicates, c.missed_across_restart), (11, 4));
    }
}
