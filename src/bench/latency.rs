//! `agriloc bench latency`: how old the pose is when guidance gets it, beside what the
//! transport alone costs on this machine, measured in the same run.
//!
//! Three runs, one after the other, each of real processes over real iceoryx2 services opened
//! through `shm_types::Ipc` (so the same QoS, payload types and wake-up mechanism):
//!
//! 1. **raw**: one publisher → one subscriber across two processes (`FlowSample`, 128 B, 250 Hz);
//! 2. **chain**: producer → relay → consumer, three processes, the relay publishing a
//!    `FusedPose` (480 B) per flow sample with no fusion work — the floor for our pipeline;
//! 3. **pipeline**: the full simulated pipeline (`agriloc demo`: four producers, truth, fusion,
//!    guidance, status, logger), whose guidance measures transport per pose.
//!
//! The baseline nodes are hidden subcommands of this binary (`agriloc bench-node source|relay|
//! sink`), so they run the same allocator, tuning and wait code as the pipeline's processes;
//! the sink uses guidance's own [`TransportProbe`] and [`busy_wait`].

use std::io::{BufRead, BufReader, Read};
use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};

use agriloc_consumers::RunControl;
use agriloc_consumers::guidance::{CYCLE_NS, TransportProbe, WAIT_ENV, WaitMode, busy_wait};
use serde_json::{Map, Value, json};
use shm_types::alloc::allocations;
use shm_types::clock::{monotonic_ns, sleep_until_ns, stop_requested};
use shm_types::latency::LatencyHistogram;
use shm_types::msg::LatencyStats;
use shm_types::poller::Poller;
use shm_types::service::{FLOW, POSE};
use shm_types::tuning;
use shm_types::{
    Backend, FlowSample, FusedPose, Ipc, LinkEvent, Message, Namespace, Role, Subscriber,
};

/// `agriloc bench latency`.
#[derive(Debug, Clone, clap::Args)]
pub struct LatencyArgs {
    /// Seconds of the pipeline run (scenario time).
    #[arg(long, default_value_t = 20.0)]
    pub duration: f64,
    /// Seconds of each baseline run (default: the pipeline's, at most 60).
    #[arg(long)]
    pub baseline_duration: Option<f64>,
    /// Print the result as one JSON object on the last line of stdout.
    #[arg(long)]
    pub json: bool,
    /// Guidance (and the baselines' consumers) busy-poll instead of waiting on events.
    #[arg(long)]
    pub busy_poll: bool,
    /// Also run the peer framework chain (dora-rs, peers/dora).
    #[arg(long)]
    pub peers: bool,
    /// Pin a process to CPUs: ROLE=CPUS (roles flow, fusion, guidance, …; baselines use flow,
    /// fusion, guidance for source, relay, sink). Repeatable.
    #[arg(long = "cpu", value_name = "ROLE=CPUS")]
    pub cpu: Vec<String>,
    /// SCHED_FIFO priority for the data path (flow, fusion, guidance and their baselines).
    #[arg(long)]
    pub fifo: Option<i32>,
    /// mlockall in every process.
    #[arg(long)]
    pub mlockall: bool,
    /// Namespace prefix (each run gets its own below it).
    #[arg(long)]
    pub ns: Option<String>,
}

/// `agriloc bench-node` (hidden): one process of a baseline.
#[derive(Debug, Clone, clap::Args)]
pub struct NodeArgs {
    /// source (publishes flow at 250 Hz), relay (flow → pose) or sink (measures).
    pub kind: String,
    /// raw (the sink reads flow) or chain (the sink reads poses).
    #[arg(long, default_value = "chain")]
    pub mode: String,
    #[arg(long)]
    pub ns: String,
    /// Seconds the source publishes.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    #[arg(long)]
    pub busy_poll: bool,
}

/// Percentiles in µs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Pct {
    pub count: u64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
}

impl Pct {
    fn of(l: &LatencyStats) -> Self {
        let us = |ns: u64| ns as f64 / 1000.0;
        Self {
            count: l.count,
            p50: us(l.p50_ns),
            p90: us(l.p90_ns),
            p99: us(l.p99_ns),
            p999: us(l.p999_ns),
            max: us(l.max_ns),
        }
    }
    fn from_json(v: &Value) -> Option<Self> {
        let f = |k: &str| v.get(k).and_then(Value::as_f64);
        Some(Self {
            count: v.get("count").and_then(Value::as_u64)?,
            p50: f("p50")?,
            p90: f("p90")?,
            p99: f("p99")?,
            p999: f("p999")?,
            max: f("max")?,
        })
    }
    fn json(&self) -> Value {
        json!({"count": self.count, "p50": self.p50, "p90": self.p90, "p99": self.p99,
               "p999": self.p999, "max": self.max})
    }
}

fn err<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> String + '_ {
    move |e| format!("{what}: {e}")
}

// ---------------------------------------------------------------------------------------------
// The baseline nodes
// ---------------------------------------------------------------------------------------------

/// Upper bound on a node's life beyond its source's duration (a lost peer never hangs a run).
const NODE_GRACE_NS: u64 = 30_000_000_000;
/// Cycles before allocations are counted (connection set-up allocates inside iceoryx2).
const WARMUP_CYCLES: u64 = 10;

pub fn node(args: &NodeArgs) -> Result<(), String> {
    let ns = Namespace::new(&args.ns)?;
    let raw = match args.mode.as_str() {
        "raw" => true,
        "chain" => false,
        m => return Err(format!("--mode {m:?}: expected raw or chain")),
    };
    let wait = if args.busy_poll {
        WaitMode::BusyPoll
    } else {
        WaitMode::Event
    };
    let deadline = monotonic_ns() + (args.duration * 1e9) as u64 + NODE_GRACE_NS;
    let out = match args.kind.as_str() {
        "source" => source(&ns, args.duration)?,
        "relay" => relay(&ns, deadline)?,
        "sink" => sink(&ns, raw, wait, deadline)?,
        k => return Err(format!("bench-node {k:?}: expected source, relay or sink")),
    };
    println!("{out}");
    Ok(())
}

/// Publishes a flow sample every 4 ms on an absolute grid, like the flow producer.
fn source(ns: &Namespace, duration_s: f64) -> Result<Value, String> {
    let ipc = Ipc::open(ns, Role::Flow).map_err(|e| e.to_string())?;
    let mut publisher = ipc
        .publisher(&FLOW, Backend::Sim)
        .map_err(|e| e.to_string())?;
    println!("ready");
    let start = monotonic_ns() + 20 * CYCLE_NS;
    let n = (duration_s * 1e9 / CYCLE_NS as f64).round() as u64;
    let (mut own, mut ipc_allocs, mut late, mut published) = (0u64, 0u64, 0u64, 0u64);
    let mut sample = FlowSample::zeroed();
    for k in 0..n {
        let due = start + k * CYCLE_NS;
        if !sleep_until_ns(due) {
            break;
        }
        let a0 = allocations();
        let now = monotonic_ns();
        if now > due + 2_000_000 {
            late += 1;
        }
        // A measurement time unique per sample (the sink matches poses by it).
        sample.header.t_meas_ns = now - 2_000_000;
        sample.integration_us = 4000;
        let a1 = allocations();
        let sent = publisher.publish(&sample);
        let a2 = allocations();
        if sent.is_ok() {
            published += 1;
        }
        if k >= WARMUP_CYCLES {
            own += (a1 - a0) + (allocations() - a2);
            ipc_allocs += a2 - a1;
        }
    }
    Ok(
        json!({"kind": "source", "cycles": published, "late_polls": late,
              "loop_allocations": own, "ipc_allocations": ipc_allocs}),
    )
}

/// Drains the listener; true when the stream's publisher went away after samples came.
fn upstream_gone<T: Message>(sub: &Subscriber<T>, seen: u64) -> bool {
    let mut gone = false;
    sub.drain_events(|ev| {
        gone |= matches!(ev, LinkEvent::PublisherDown | LinkEvent::PublisherDead);
    });
    gone && seen > 0
}

/// Republishes every flow sample as a pose (trigger stamps filled in as fusion does), no work.
fn relay(ns: &Namespace, deadline: u64) -> Result<Value, String> {
    let ipc = Ipc::open(ns, Role::Fusion).map_err(|e| e.to_string())?;
    let flow = ipc
        .subscriber(&FLOW, shm_types::service::STREAM_QOS.max_buffer)
        .map_err(|e| e.to_string())?;
    let mut pose_pub = ipc
        .publisher(&POSE, Backend::Derived)
        .map_err(|e| e.to_string())?;
    let mut poller = Poller::<1>::new().map_err(err("epoll"))?;
    poller.add(flow.listener(), 0).map_err(err("epoll"))?;
    println!("ready");
    let (mut own, mut ipc_allocs, mut relayed) = (0u64, 0u64, 0u64);
    let mut pose = FusedPose::zeroed();
    while !stop_requested() && monotonic_ns() < deadline {
        let woke = poller.wait(100).count() > 0;
        let a0 = allocations();
        let mut ipc_in_wake = 0;
        loop {
            let r0 = allocations();
            let got = flow.receive();
            ipc_in_wake += allocations() - r0;
            let Ok(Some(s)) = got else { break };
            let t_recv = monotonic_ns();
            pose.header.t_meas_ns = s.header.t_meas_ns;
            pose.t_trigger_meas_ns = s.header.t_meas_ns;
            pose.t_trigger_recv_ns = t_recv;
            drop(s);
            let p0 = allocations();
            let _ = pose_pub.publish(&pose);
            ipc_in_wake += allocations() - p0;
            relayed += 1;
        }
        if relayed > WARMUP_CYCLES {
            own += (allocations() - a0).saturating_sub(ipc_in_wake);
            ipc_allocs += ipc_in_wake;
        }
        let _ = woke;
        if upstream_gone(&flow, relayed) {
            break;
        }
    }
    Ok(
        json!({"kind": "relay", "cycles": relayed, "loop_allocations": own,
              "ipc_allocations": ipc_allocs}),
    )
}

/// Measures publish → receive of flow samples (raw) or flow published → pose received (chain,
/// with guidance's own probe), waiting as guidance does.
fn sink(ns: &Namespace, raw: bool, wait: WaitMode, deadline: u64) -> Result<Value, String> {
    let ipc = Ipc::open(ns, Role::Guidance).map_err(|e| e.to_string())?;
    let ctl = RunControl::until_signal();
    let buffer = shm_types::service::STREAM_QOS.max_buffer;
    let (flow, pose, mut probe) = if raw {
        let f = ipc.subscriber(&FLOW, buffer).map_err(|e| e.to_string())?;
        (Some(f), None, None)
    } else {
        let p = ipc.subscriber(&POSE, buffer).map_err(|e| e.to_string())?;
        (None, Some(p), Some(TransportProbe::new(&ipc)?))
    };
    let mut poller = Poller::<1>::new().map_err(err("epoll"))?;
    match (&flow, &pose) {
        (Some(f), _) => poller.add(f.listener(), 0),
        (_, Some(p)) => poller.add(p.listener(), 0),
        _ => unreachable!("one of the two subscribers exists"),
    }
    .map_err(err("epoll"))?;
    println!("ready");
    let mut hist = LatencyHistogram::new("raw");
    let (mut received, mut own, mut late) = (0u64, 0u64, 0u64);
    while !ctl.should_stop() && monotonic_ns() < deadline {
        let tick = monotonic_ns() + 100_000_000;
        let woke = match wait {
            WaitMode::Event => poller.wait(100).count() > 0,
            WaitMode::BusyPoll => match (&flow, &pose) {
                (Some(f), _) => busy_wait(f, tick, &ctl),
                (_, Some(p)) => busy_wait(p, tick, &ctl),
                _ => false,
            },
        };
        let a0 = allocations();
        let probe_before = probe.as_ref().map_or(0, |p| p.allocations);
        let gone = if let Some(f) = &flow {
            while let Ok(Some(s)) = f.receive() {
                let t = monotonic_ns();
                hist.record_between(s.header.t_pub_ns, t);
                late += (t.saturating_sub(s.header.t_pub_ns) > CYCLE_NS) as u64;
                received += 1;
            }
            upstream_gone(f, received)
        } else if let (Some(p), Some(probe)) = (&pose, probe.as_mut()) {
            while let Ok(Some(s)) = p.receive() {
                let t = monotonic_ns();
                probe.observe(s.t_trigger_meas_ns, t);
                received += 1;
            }
            upstream_gone(p, received)
        } else {
            false
        };
        if received > WARMUP_CYCLES {
            let probe_allocs = probe.as_ref().map_or(0, |p| p.allocations) - probe_before;
            own += (allocations() - a0).saturating_sub(probe_allocs);
        }
        let _ = woke;
        if gone {
            break;
        }
    }
    let (stats, unmatched, late) = match &probe {
        Some(p) => (p.transport.stats(), p.unmatched, p.late_cycles),
        None => (hist.stats(), 0, late),
    };
    Ok(
        json!({"kind": "sink", "cycles": received, "transport": Pct::of(&stats).json(),
              "unmatched": unmatched, "late_cycles": late, "loop_allocations": own}),
    )
}

// ---------------------------------------------------------------------------------------------
// Running processes and collecting what they used
// ---------------------------------------------------------------------------------------------

/// What one child used, from `wait4`.
#[derive(Debug, Clone, Copy, Default)]
struct Usage {
    cpu_s: f64,
    rss_mb: f64,
    exit_ok: bool,
}

struct Spawned {
    name: String,
    child: std::process::Child,
    stdout: BufReader<std::process::ChildStdout>,
    stderr: std::thread::JoinHandle<String>,
}

fn spawn(name: &str, args: &[String], env: &[(String, String)]) -> Result<Spawned, String> {
    let exe = std::env::current_exe().map_err(err("cannot find my own executable"))?;
    let mut cmd = Command::new(exe);
    cmd.args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = cmd.spawn().map_err(err(name))?;
    let stdout = BufReader::new(child.stdout.take().ok_or("no stdout pipe")?);
    let mut err_pipe = child.stderr.take().ok_or("no stderr pipe")?;
    let stderr = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err_pipe.read_to_string(&mut s);
        s
    });
    Ok(Spawned {
        name: name.to_owned(),
        child,
        stdout,
        stderr,
    })
}

impl Spawned {
    /// Blocks until the child printed `ready` (or fails if it exited first).
    fn wait_ready(&mut self) -> Result<(), String> {
        let mut line = String::new();
        loop {
            line.clear();
            let n = self.stdout.read_line(&mut line).map_err(err(&self.name))?;
            if n == 0 {
                return Err(format!("{} exited before it was ready", self.name));
            }
            if line.trim() == "ready" {
                return Ok(());
            }
        }
    }

    /// Reads the rest of stdout, reaps the child with its resource usage, and returns the last
    /// stdout line.
    fn finish(mut self) -> Result<(String, Usage), String> {
        let mut rest = String::new();
        let _ = self.stdout.read_to_string(&mut rest);
        let pid = self.child.id() as libc::pid_t;
        let mut status = 0;
        // SAFETY: an all-zero rusage is valid; wait4 fills it for our own child.
        let mut ru: libc::rusage = unsafe { core::mem::zeroed() };
        // SAFETY: valid out-pointers; `pid` is our child, not yet reaped.
        let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
        let stderr = self.stderr.join().unwrap_or_default();
        if r != pid {
            return Err(format!("{}: wait4 failed", self.name));
        }
        let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        let usage = Usage {
            cpu_s: tv(ru.ru_utime) + tv(ru.ru_stime),
            rss_mb: ru.ru_maxrss as f64 / 1024.0,
            exit_ok: libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0,
        };
        let last = rest.lines().last().unwrap_or("").to_owned();
        if !usage.exit_ok {
            let tail: Vec<&str> = stderr.lines().rev().take(5).collect();
            let tail: Vec<&str> = tail.into_iter().rev().collect();
            return Err(format!("{} failed: {}", self.name, tail.join(" | ")));
        }
        Ok((last, usage))
    }
}

fn parse_line(name: &str, line: &str) -> Result<Value, String> {
    serde_json::from_str(line).map_err(|e| format!("{name}: no JSON result ({e}): {line:?}"))
}

/// One baseline run: its transport percentiles and its processes.
struct Baseline {
    transport: Pct,
    cycles: u64,
    missed: u64,
    late: u64,
    processes: Map<String, Value>,
}

fn run_baseline(
    ns: &str,
    raw: bool,
    duration_s: f64,
    busy: bool,
    env: &[(String, String)],
) -> Result<Baseline, String> {
    let mode = if raw { "raw" } else { "chain" };
    let node_args = |kind: &str| {
        let mut a = vec![
            "bench-node".to_owned(),
            kind.to_owned(),
            "--mode".into(),
            mode.into(),
            "--ns".into(),
            ns.to_owned(),
            "--duration".into(),
            duration_s.to_string(),
        ];
        if busy && kind == "sink" {
            a.push("--busy-poll".into());
        }
        a
    };
    // Downstream first, so nothing is published before its reader is connected.
    let mut sink = spawn(&format!("{mode} sink"), &node_args("sink"), env)?;
    sink.wait_ready()?;
    let mut relay = None;
    if !raw {
        let mut r = spawn("chain relay", &node_args("relay"), env)?;
        r.wait_ready()?;
        relay = Some(r);
    }
    let mut source = spawn(&format!("{mode} source"), &node_args("source"), env)?;
    source.wait_ready()?;
    let mut processes = Map::new();
    let mut add = |name: &str, v: &Value, u: Usage| {
        let cycles = v["cycles"].as_u64().unwrap_or(0).max(1) as f64;
        let own = v["loop_allocations"].as_u64().unwrap_or(0) as f64;
        let ipc = v["ipc_allocations"].as_u64().unwrap_or(0) as f64;
        processes.insert(
            format!("{mode}.{name}"),
            json!({"cpu_s": u.cpu_s, "rss_mb": u.rss_mb,
                   "allocs_per_cycle": own / cycles, "ipc_allocs_per_cycle": ipc / cycles}),
        );
    };
    let (line, u) = source.finish()?;
    let src = parse_line("source", &line)?;
    add("source", &src, u);
    if let Some(r) = relay {
        let (line, u) = r.finish()?;
        add("relay", &parse_line("relay", &line)?, u);
    }
    let (line, u) = sink.finish()?;
    let s = parse_line("sink", &line)?;
    add("sink", &s, u);
    let transport = Pct::from_json(&s["transport"]).ok_or("sink: no transport")?;
    let cycles = src["cycles"].as_u64().unwrap_or(0);
    Ok(Baseline {
        transport,
        cycles,
        missed: cycles.saturating_sub(transport.count),
        late: s["late_cycles"].as_u64().unwrap_or(0),
        processes,
    })
}

// ---------------------------------------------------------------------------------------------
// The benchmark
// ---------------------------------------------------------------------------------------------

fn load_avg() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().and_then(|v| v.parse().ok()))
        .unwrap_or(f64::NAN)
}

/// The environment every child gets: the tuning knobs, and guidance's wait mode.
fn tuning_env(a: &LatencyArgs) -> Result<Vec<(String, String)>, String> {
    let mut env = vec![(
        WAIT_ENV.to_owned(),
        if a.busy_poll { "busy-poll" } else { "event" }.to_owned(),
    )];
    for spec in &a.cpu {
        let (role, cpus) = spec
            .split_once('=')
            .ok_or_else(|| format!("--cpu {spec:?}: expected ROLE=CPUS, e.g. guidance=1"))?;
        if Role::ALL.iter().all(|r| r.name() != role) {
            return Err(format!(
                "--cpu {spec:?}: unknown role {role:?} (flow, fusion, guidance, gnss, mag, odom, truth, status, logger, supervisor)"
            ));
        }
        let var = format!("{}_{}", tuning::CPU_ENV, role.to_ascii_uppercase());
        let list = tuning::parse_cpus(&var, cpus).map_err(|e| e.to_string())?;
        if let Some(c) = list.iter().find(|&&c| c >= tuning::online_cpus()) {
            return Err(format!(
                "--cpu {spec}: CPU {c} does not exist (this machine has {})",
                tuning::online_cpus()
            ));
        }
        env.push((var, cpus.to_owned()));
    }
    if let Some(p) = a.fifo {
        // Fail here, once, with the reason, rather than in every child.
        tuning::check_fifo(p).map_err(|e| format!("--fifo {p}: {e}"))?;
        for role in ["FLOW", "FUSION", "GUIDANCE"] {
            env.push((format!("{}_{role}", tuning::RT_PRIO_ENV), p.to_string()));
        }
    }
    if a.mlockall {
        env.push((tuning::MLOCKALL_ENV.to_owned(), "1".to_owned()));
    }
    Ok(env)
}

fn counter(p: &Value, name: &str) -> f64 {
    p["counters"][name].as_f64().unwrap_or(0.0)
}

/// Per pipeline process: CPU, peak RSS (from its own final health report, getrusage) and
/// allocations per cycle of its hot loop (its own work, and iceoryx2's apart).
fn pipeline_processes(summary: &Value, supervisor: Usage) -> Map<String, Value> {
    let mut out = Map::new();
    if let Some(procs) = summary["processes"].as_object() {
        for (name, p) in procs {
            let (cycles, own, ipc) = match name.as_str() {
                "fusion" => (
                    counter(p, "steps"),
                    counter(p, "loop_allocations"),
                    counter(p, "ipc_loan_allocations"),
                ),
                "guidance" => (counter(p, "poses"), counter(p, "loop_allocations"), 0.0),
                _ => (
                    counter(p, "polls"),
                    counter(p, "loop_allocations"),
                    counter(p, "ipc_allocations"),
                ),
            };
            let per = |n: f64| {
                if cycles > 0.0 {
                    json!(n / cycles)
                } else {
                    Value::Null
                }
            };
            out.insert(
                name.clone(),
                json!({
                    "cpu_s": counter(p, "cpu_us") * 1e-6,
                    "rss_mb": counter(p, "maxrss_kb") / 1024.0,
                    "allocs_per_cycle": per(own),
                    "ipc_allocs_per_cycle": per(ipc),
                    "cycles": cycles,
                }),
            );
        }
    }
    // wait4 on the supervisor counts it and every child it reaped: its own CPU is the rest
    // (its own peak RSS is not separable there, so it is not claimed).
    let children_cpu: f64 = out.values().filter_map(|p| p["cpu_s"].as_f64()).sum();
    out.insert(
        "supervisor".into(),
        json!({"cpu_s": (supervisor.cpu_s - children_cpu).max(0.0), "rss_mb": Value::Null,
               "allocs_per_cycle": Value::Null, "ipc_allocs_per_cycle": Value::Null}),
    );
    out.insert(
        "pipeline_total".into(),
        json!({"cpu_s": supervisor.cpu_s, "rss_mb": supervisor.rss_mb,
               "allocs_per_cycle": Value::Null, "ipc_allocs_per_cycle": Value::Null}),
    );
    out
}

/// The full pipeline, via `agriloc demo`.
fn run_pipeline(
    ns: &str,
    duration_s: f64,
    env: &[(String, String)],
) -> Result<(Value, Usage), String> {
    let log = std::env::temp_dir().join(format!("agriloc-bench-{ns}.mcap"));
    let args: Vec<String> = [
        "demo",
        "--ns",
        ns,
        "--duration",
        &duration_s.to_string(),
        "--json",
        "--quiet",
        "--log",
        &log.display().to_string(),
    ]
    .iter()
    .map(|s| (*s).to_owned())
    .collect();
    let demo = spawn("demo", &args, env)?;
    let result = demo.finish();
    // The log only served to run the logger as in production; it is this run's own file.
    let _ = std::fs::remove_file(&log);
    let _ = std::fs::remove_file(log.with_extension("fusion.toml"));
    let _ = std::fs::remove_file(log.with_extension("mag-cal.toml"));
    let (line, usage) = result?;
    Ok((parse_line("demo", &line)?, usage))
}

fn ratio(a: f64, b: f64) -> Value {
    if b > 0.0 { json!(a / b) } else { Value::Null }
}

/// `{p50, p99}` of the dora chain's latency over `ours` (null without `--peers`).
fn dora_ratios(peers: &Value, ours: &Pct) -> Value {
    match Pct::from_json(&peers["dora"]) {
        Some(d) => json!({"p50": ratio(d.p50, ours.p50), "p99": ratio(d.p99, ours.p99)}),
        None => Value::Null,
    }
}

pub fn run(a: &LatencyArgs) -> Result<(), String> {
    if !(a.duration.is_finite() && a.duration > 0.0) {
        return Err(format!("--duration {}: must be > 0 seconds", a.duration));
    }
    let base_s = a.baseline_duration.unwrap_or(a.duration.min(60.0));
    if !(base_s.is_finite() && base_s > 0.0) {
        return Err(format!("--baseline-duration {base_s}: must be > 0 seconds"));
    }
    // Built (and the CLI checked) before anything runs, so a missing dora fails in seconds.
    let peer = if a.peers {
        Some(crate::bench::peers::prepare().map_err(|e| e.to_string())?)
    } else {
        None
    };
    let env = tuning_env(a)?;
    let prefix = match &a.ns {
        Some(n) => n.clone(),
        None => format!("lat{}", std::process::id()),
    };
    let load_before = load_avg();
    let mode = if a.busy_poll { "busy-poll" } else { "event" };
    eprintln!(
        "[bench] baselines {base_s} s each, pipeline {} s, guidance {mode}, load average {load_before:.1} on {} CPUs",
        a.duration,
        tuning::online_cpus()
    );
    let raw = run_baseline(&format!("{prefix}r"), true, base_s, a.busy_poll, &env)
        .map_err(|e| format!("raw baseline: {e}"))?;
    let chain = run_baseline(&format!("{prefix}c"), false, base_s, a.busy_poll, &env)
        .map_err(|e| format!("chain baseline: {e}"))?;
    let (summary, sup) = run_pipeline(&format!("{prefix}p"), a.duration, &env)
        .map_err(|e| format!("pipeline: {e}"))?;
    let peers = match &peer {
        Some(p) => crate::bench::peers::run(p, base_s).map_err(|e| e.to_string())?,
        None => Value::Null,
    };
    let load_after = load_avg();

    let lat = &summary["latency_us"];
    let transport = Pct::from_json(&lat["flow.pub_to_guidance"])
        .ok_or("pipeline: guidance reported no transport (flow.pub_to_guidance)")?;
    let end_to_end = Pct::from_json(&lat["end_to_end"]).ok_or("pipeline: no end_to_end")?;
    let mut hops = Map::new();
    if let Some(m) = lat.as_object() {
        for (k, v) in m {
            if let Some(p) = Pct::from_json(v) {
                hops.insert(k.clone(), p.json());
            }
        }
    }
    let procs = &summary["processes"];
    let cycles = counter(&procs["flow"], "published") as u64;
    let unmatched = counter(&procs["guidance"], "transport_unmatched") as u64;
    let missed = cycles.saturating_sub(transport.count + unmatched);
    let late = counter(&procs["guidance"], "late_cycles") as u64;
    let late_polls = counter(&procs["flow"], "late_polls") as u64;
    let processes = pipeline_processes(&summary, sup);
    let out = json!({
        "mode": mode,
        "duration_s": a.duration,
        "baseline_duration_s": base_s,
        "tuning": env.iter().map(|(k, v)| format!("{k}={v}")).collect::<Vec<_>>(),
        "load_avg": [load_before, load_after],
        "cpus": tuning::online_cpus(),
        "transport_us": transport.json(),
        "end_to_end_us": end_to_end.json(),
        "hops_us": hops,
        "baseline_raw_us": raw.transport.json(),
        "baseline_chain_us": chain.transport.json(),
        "ratio_p99_vs_chain": ratio(transport.p99, chain.transport.p99),
        "ratio_p50_vs_chain": ratio(transport.p50, chain.transport.p50),
        "ratio_p99_vs_raw": ratio(transport.p99, raw.transport.p99),
        // How far ahead of the peer: its latency over ours (> 1 means we are faster).
        "ratio_dora_vs_transport": dora_ratios(&peers, &transport),
        "ratio_dora_vs_chain": dora_ratios(&peers, &chain.transport),
        "peers": peers,
        "missed_cycles": missed,
        "transport_unmatched": unmatched,
        "late_cycles": late,
        "late_polls": late_polls,
        "cycles": cycles,
        "baseline_cycles": {"raw": [raw.cycles, raw.missed, raw.late],
                            "chain": [chain.cycles, chain.missed, chain.late]},
        "processes": processes,
        "baseline_processes": {"raw": raw.processes, "chain": chain.processes},
        "pipeline_complete": summary["complete"],
    });
    print_table(&out, &raw, &chain, transport, end_to_end);
    if a.json {
        println!("{out}");
    }
    Ok(())
}

fn print_table(out: &Value, raw: &Baseline, chain: &Baseline, transport: Pct, e2e: Pct) {
    let row = |name: &str, p: &Pct| {
        eprintln!(
            "{name:<44} {:>7} {:>8.1} {:>8.1} {:>8.1} {:>8.1} {:>9.1}",
            p.count, p.p50, p.p90, p.p99, p.p999, p.max
        );
    };
    eprintln!(
        "\n{:<44} {:>7} {:>8} {:>8} {:>8} {:>8} {:>9}",
        "latency (µs)", "count", "p50", "p90", "p99", "p99.9", "max"
    );
    row("transport: flow published → pose in guidance", &transport);
    row("end to end: flow measured → pose in guidance", &e2e);
    if let Some(h) = out["hops_us"].as_object() {
        for k in [
            "flow.meas_to_pub",
            "flow.pub_to_fusion",
            "fusion.compute",
            "pose.meas_to_pub",
            "pose.pub_to_guidance",
        ] {
            if let Some(p) = h.get(k).and_then(Pct::from_json) {
                row(&format!("  hop {k}"), &p);
            }
        }
    }
    row("baseline raw: 1 hop, 2 processes", &raw.transport);
    row("baseline chain: 2 hops, 3 processes", &chain.transport);
    if let Some(d) = out["peers"]["dora"].as_object()
        && let Some(p) = Pct::from_json(&Value::Object(d.clone()))
    {
        row("peer dora-rs chain: 2 hops, 3 nodes", &p);
    }
    eprintln!(
        "ratio transport / chain: p99 {:.2} (target ≤ 1.5, goal 1.2), p50 {:.2}; vs raw p99 {:.2}",
        out["ratio_p99_vs_chain"].as_f64().unwrap_or(f64::NAN),
        out["ratio_p50_vs_chain"].as_f64().unwrap_or(f64::NAN),
        out["ratio_p99_vs_raw"].as_f64().unwrap_or(f64::NAN),
    );
    if let Some(r) = out["ratio_dora_vs_transport"].as_object() {
        eprintln!(
            "dora-rs chain / transport: p99 {:.1}×, p50 {:.1}× (goal ≥ 10×); dora / chain baseline: p99 {:.1}×, p50 {:.1}×; dora missed {}",
            r["p99"].as_f64().unwrap_or(f64::NAN),
            r["p50"].as_f64().unwrap_or(f64::NAN),
            out["ratio_dora_vs_chain"]["p99"]
                .as_f64()
                .unwrap_or(f64::NAN),
            out["ratio_dora_vs_chain"]["p50"]
                .as_f64()
                .unwrap_or(f64::NAN),
            out["peers"]["dora"]["missed_cycles"],
        );
    }
    eprintln!(
        "cycles {} (250 Hz): missed {}, late (> 4 ms) {}, flow polls > 2 ms late {}; chain: missed {}, late {}",
        out["cycles"],
        out["missed_cycles"],
        out["late_cycles"],
        out["late_polls"],
        chain.missed,
        chain.late
    );
    eprintln!(
        "\n{:<12} {:>8} {:>8} {:>14} {:>14}",
        "process", "cpu s", "rss MB", "allocs/cycle", "iceoryx2/cycle"
    );
    let procs = out["processes"].as_object().cloned().unwrap_or_default();
    let dora = out["peers"]["dora"]["processes"]
        .as_object()
        .cloned()
        .unwrap_or_default();
    for (name, p) in procs
        .iter()
        .chain(raw.processes.iter())
        .chain(chain.processes.iter())
        .chain(dora.iter())
    {
        let f = |k: &str| {
            p[k].as_f64()
                .map_or_else(|| "-".to_owned(), |v| format!("{v:.3}"))
        };
        eprintln!(
            "{name:<12} {:>8} {:>8} {:>14} {:>14}",
            f("cpu_s"),
            f("rss_mb"),
            f("allocs_per_cycle"),
            f("ipc_allocs_per_cycle")
        );
    }
    eprintln!(
        "load average {:.1} → {:.1}",
        out["load_avg"][0].as_f64().unwrap_or(f64::NAN),
        out["load_avg"][1].as_f64().unwrap_or(f64::NAN)
    );
}
