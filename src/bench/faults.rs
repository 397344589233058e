//! `agriloc bench faults [--json]`: the fault suite on the simulated pipeline with the logger on.
//!
//! It starts `agriloc demo` (a real supervisor with every role as its own process) in its own
//! namespace and watches it from outside like any other reader: health reports (who runs, with
//! which pid), every data stream, the pose against ground truth, and the supervisor's stderr.
//! At seeded random moments it injects, one at a time:
//! * SIGKILL of each producer (`--kills` times), of fusion, guidance and the logger;
//! * SIGSTOP of a producer and of fusion (SIGCONT after a hold longer than the watchdog needs);
//! * a second logger on the same log path;
//! * a frozen magnetometer (the producer killed, its last sample re-published unchanged at its
//!   rate with fresh times) and bad samples on each sensor stream (NaN, inf, huge values, times
//!   1e18 ns ahead or going back), published by this process on the real service;
//! * a flood: the flow service at 10× its rate (2500 Hz) for 2 s, published by this process in
//!   place of the killed flow producer (no setting runs the sensor that fast);
//! * SIGKILL of the supervisor, then a new supervisor on the same namespace and log path (it
//!   resumes the run: detected by that successor's "resuming run" line naming the dead pid).
//!
//! Per fault: whether it was detected (the supervisor's exit / watchdog / refusal line, or fusion
//! counting the bad inputs), the recovery time, the longest pose outage (time between valid
//! poses), misleading poses (valid with the truth outside their own 99.9 % ellipse, or
//! vouched for — `INTEGRITY_OK` — with the error beyond their protection level), and the
//! records lost by the log (samples seen live but absent from the log). At the end: `agriloc
//! replay LOG --check` on the log.

use std::collections::HashSet;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};

use agriloc_scenario::Rng;
use serde_json::{Value, json};
use shm_types::clock::{monotonic_ns, sleep_until_ns};
use shm_types::msg::FusionStatus;
use shm_types::service::{self, ServiceSpec};
use shm_types::{Backend, FusedPose, GroundTruth, Ipc, Message, Namespace, Role, Subscriber};

use crate::supervisor::watch::pose_valid;
use agriloc_consumers::board::HealthBoard;

/// χ² quantile, 2 degrees of freedom, 99.9 %: a valid pose whose error vs truth has a larger
/// Mahalanobis distance (with its own xy covariance) is misleading.
const CHI2_2_999: f64 = 13.815_510_557_964_274;

/// Scenario time the first supervisor runs beyond the planned schedule (see `run`).
const FIRST_RUN_MARGIN_S: f64 = 120.0;

/// The streams the observer reads, in its index order (`Observer::seen`).
const STREAM_NAMES: [&str; 6] = [
    service::GNSS.path,
    service::FLOW.path,
    service::MAG.path,
    service::ODOM.path,
    service::POSE.path,
    service::TRUTH.path,
];

#[derive(Debug, Clone, clap::Args)]
pub struct FaultArgs {
    /// One JSON object on the last line of stdout (rows + totals).
    #[arg(long)]
    pub json: bool,
    /// Seed of the fault moments and order.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// SIGKILLs per producer.
    #[arg(long, default_value_t = 3)]
    pub kills: u32,
    /// The CI-sized suite: one kill per producer, one of each other fault kind, short windows.
    #[arg(long)]
    pub quick: bool,
    /// Namespace (default: agriloc-faults-<pid>).
    #[arg(long)]
    pub ns: Option<String>,
    /// Directory for the log and the supervisor's output (default: a temporary one).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Fault {
    Kill(Role),
    StopCont(Role),
    SecondLogger,
    Frozen(Role),
    Bad(Role),
    Flood,
    KillSupervisor,
}

impl Fault {
    fn name(&self) -> String {
        match self {
            Fault::Kill(r) => format!("kill {r}"),
            Fault::StopCont(r) => format!("stop/cont {r}"),
            Fault::SecondLogger => "second logger".into(),
            Fault::Frozen(r) => format!("frozen {r}"),
            Fault::Bad(r) => format!("bad samples {r}"),
            Fault::Flood => "flood flow 10x".into(),
            Fault::KillSupervisor => "kill supervisor".into(),
        }
    }
    fn role(&self) -> Option<Role> {
        match self {
            Fault::Kill(r) | Fault::StopCont(r) | Fault::Frozen(r) | Fault::Bad(r) => Some(*r),
            Fault::SecondLogger => Some(Role::Logger),
            Fault::Flood => Some(Role::Flow),
            Fault::KillSupervisor => Some(Role::Supervisor),
        }
    }
}

/// What one injection did.
#[derive(Debug, Clone)]
struct Injected {
    fault: Fault,
    t_ns: u64,
    /// The pid hit (0 if none).
    pid: u32,
    /// The window ends here (the next fault's time, or the end).
    until_ns: u64,
    note: String,
    /// Set by the injection itself when it can tell (e.g. a refused second logger).
    detected: Option<bool>,
}

fn sensor_index(r: Role) -> Option<usize> {
    match r {
        Role::Gnss => Some(0),
        Role::Flow => Some(1),
        Role::Mag => Some(2),
        Role::Odom => Some(3),
        _ => None,
    }
}

/// The live view from outside: health, every stream, pose and truth.
struct Observer {
    board: HealthBoard,
    gnss: Subscriber<shm_types::GnssFix>,
    flow: Subscriber<shm_types::FlowSample>,
    mag: Subscriber<shm_types::MagSample>,
    odom: Subscriber<shm_types::WheelOdom>,
    pose: Subscriber<FusedPose>,
    truth: Subscriber<GroundTruth>,
    /// (stream index, pid, seq, t_pub) of every sample seen (stream order gnss, flow, mag,
    /// odom, pose, truth).
    seen: Vec<(u8, u32, u64, u64)>,
    /// (stream index, pid, seq) already taken: a sample delivered twice is counted in
    /// `duplicates` and evaluated once (a second copy with an old `t_pub` would read as a
    /// pause between valid poses).
    keys: HashSet<(u8, u32, u64)>,
    /// Per stream (same order): samples delivered again.
    duplicates: [u64; 6],
    /// (t_pub, t_meas, valid, x, y, cov xx, xy, yy, invalid counters) per pose.
    poses: Vec<PoseRow>,
    truth_rows: Vec<(u64, f64, f64)>,
    last_mag: Option<shm_types::MagSample>,
    last: [Option<Vec<u8>>; 4],
}

#[derive(Debug, Clone, Copy)]
struct PoseRow {
    pid: u32,
    t_pub: u64,
    t_meas: u64,
    valid: bool,
    /// Valid and `INTEGRITY_OK`.
    vouched: bool,
    hpl_m: f64,
    x: f64,
    y: f64,
    cov: [f64; 3],
    invalid: [u32; 4],
    rejected: [u32; 4],
}

fn sub<T: Message>(ipc: &Ipc, spec: &ServiceSpec<T>) -> Result<Subscriber<T>, String> {
    ipc.subscriber(spec, spec.qos.max_buffer)
        .map_err(|e| e.to_string())
}

impl Observer {
    fn new(ipc: &Ipc) -> Result<Self, String> {
        Ok(Self {
            board: HealthBoard::new(ipc)?,
            gnss: sub(ipc, &service::GNSS)?,
            flow: sub(ipc, &service::FLOW)?,
            mag: sub(ipc, &service::MAG)?,
            odom: sub(ipc, &service::ODOM)?,
            pose: sub(ipc, &service::POSE)?,
            truth: sub(ipc, &service::TRUTH)?,
            seen: Vec::with_capacity(200_000),
            keys: HashSet::with_capacity(200_000),
            duplicates: [0; 6],
            poses: Vec::with_capacity(60_000),
            truth_rows: Vec::with_capacity(60_000),
            last_mag: None,
            last: [None, None, None, None],
        })
    }

    fn poll(&mut self) {
        self.board.poll();
        fn take<T: Message>(
            s: &Subscriber<T>,
            idx: u8,
            (seen, keys, dups): Seen<'_>,
            mut f: impl FnMut(&T),
        ) {
            s.drain_events(|_| {});
            while let Ok(Some(x)) = s.receive() {
                let h = Message::header(&*x);
                if !keys.insert((idx, h.producer_pid, h.seq)) {
                    dups[usize::from(idx)] += 1;
                    continue;
                }
                seen.push((idx, h.producer_pid, h.seq, h.t_pub_ns));
                f(&x);
            }
        }
        type Seen<'a> = (
            &'a mut Vec<(u8, u32, u64, u64)>,
            &'a mut HashSet<(u8, u32, u64)>,
            &'a mut [u64; 6],
        );
        let (seen, keys, dups) = (&mut self.seen, &mut self.keys, &mut self.duplicates);
        let last = &mut self.last;
        take(&self.gnss, 0, (&mut *seen, &mut *keys, &mut *dups), |x| {
            last[0] = Some(x.as_bytes().to_vec())
        });
        take(&self.flow, 1, (&mut *seen, &mut *keys, &mut *dups), |x| {
            last[1] = Some(x.as_bytes().to_vec())
        });
        let last_mag = &mut self.last_mag;
        take(&self.mag, 2, (&mut *seen, &mut *keys, &mut *dups), |x| {
            last[2] = Some(x.as_bytes().to_vec());
            *last_mag = Some(*x);
        });
        take(&self.odom, 3, (&mut *seen, &mut *keys, &mut *dups), |x| {
            last[3] = Some(x.as_bytes().to_vec())
        });
        let truth = &mut self.truth_rows;
        take(&self.truth, 5, (&mut *seen, &mut *keys, &mut *dups), |t| {
            truth.push((t.header.t_meas_ns, t.x_m, t.y_m))
        });
        let poses = &mut self.poses;
        take(&self.pose, 4, (&mut *seen, &mut *keys, &mut *dups), |p| {
            poses.push(PoseRow {
                pid: p.header.producer_pid,
                t_pub: p.header.t_pub_ns,
                t_meas: p.header.t_meas_ns,
                valid: pose_valid(p),
                vouched: pose_valid(p) && p.status.flags & FusionStatus::INTEGRITY_OK != 0,
                hpl_m: p.hpl_m,
                x: p.x_m,
                y: p.y_m,
                cov: [p.cov[0], p.cov[1], p.cov[6]],
                invalid: p.status.invalid,
                rejected: p.status.rejected,
            })
        });
    }

    fn pid(&self, role: Role) -> Option<u32> {
        self.board
            .get(role)
            .filter(|e| !e.is_final())
            .map(|e| e.report.pid)
    }

    /// Polls for `dt_ns`, every 5 ms.
    fn run_for(&mut self, dt_ns: u64) {
        let end = monotonic_ns() + dt_ns;
        while monotonic_ns() < end {
            self.poll();
            sleep_until_ns((monotonic_ns() + 5_000_000).min(end));
        }
    }

    /// Truth position at `t_ns` (linear between the two samples around it), if covered.
    fn truth_at(&self, t_ns: u64) -> Option<(f64, f64)> {
        let rows = &self.truth_rows;
        let i = rows.partition_point(|r| r.0 < t_ns);
        let b = rows.get(i)?;
        if b.0 == t_ns {
            return Some((b.1, b.2));
        }
        let a = rows.get(i.checked_sub(1)?)?;
        if b.0 - a.0 > 20_000_000 {
            return None; // a truth gap (its producer restarting): do not guess
        }
        let f = (t_ns - a.0) as f64 / (b.0 - a.0) as f64;
        Some((a.1 + f * (b.1 - a.1), a.2 + f * (b.2 - a.2)))
    }
}

/// A copy of `good` made bad in the `k`-th way: every float NaN, every float +inf, every float
/// 1e300, a measurement time 1e18 ns ahead, or a time 10 s back.
fn corrupt<T: Message>(good: &[u8], k: u64, now_ns: u64) -> Option<T> {
    let mut bytes = good.to_vec();
    let hdr = size_of::<shm_types::SampleHeader>();
    let fill = |bytes: &mut Vec<u8>, v: f64| {
        // Every 8-byte word after the header (floats and integers alike).
        for w in bytes[hdr..].chunks_exact_mut(8) {
            w.copy_from_slice(&v.to_le_bytes());
        }
    };
    match k % 5 {
        0 => fill(&mut bytes, f64::NAN),
        1 => fill(&mut bytes, f64::INFINITY),
        2 => fill(&mut bytes, 1e300),
        _ => {}
    }
    let mut m = T::from_bytes(&bytes)?;
    m.header_mut().t_meas_ns = match k % 5 {
        3 => now_ns.saturating_add(1_000_000_000_000_000_000),
        4 => now_ns.saturating_sub(10_000_000_000),
        _ => now_ns,
    };
    Some(m)
}

/// Publishes on a sensor service in place of its producer (killed just before): `bad` samples
/// of every kind, or the last good one unchanged (`frozen`), at `rate_hz` for `dt_ns`.
fn inject<T: Message>(
    obs: &mut Observer,
    ipc: &Ipc,
    spec: &ServiceSpec<T>,
    good: &[u8],
    frozen: bool,
    rate_hz: f64,
    dt_ns: u64,
) -> Result<u64, String> {
    let mut publisher = ipc
        .publisher(spec, Backend::Replay)
        .map_err(|e| e.to_string())?;
    let period = (1e9 / rate_hz) as u64;
    let end = monotonic_ns() + dt_ns;
    let mut k = 0u64;
    while monotonic_ns() < end {
        let now = monotonic_ns();
        let msg = if frozen {
            T::from_bytes(good).map(|mut m| {
                m.header_mut().t_meas_ns = now;
                m
            })
        } else {
            corrupt::<T>(good, k, now)
        };
        if let Some(m) = msg {
            let _ = publisher.publish(&m);
        }
        k += 1;
        obs.poll();
        sleep_until_ns(now + period);
    }
    Ok(k)
}

fn signal(pid: u32, sig: libc::c_int) {
    if pid > 1 {
        // SAFETY: kill(2) on a pid read from a health report of our own pipeline.
        unsafe {
            libc::kill(pid as libc::pid_t, sig);
        }
    }
}

/// True while process `pid` exists (a stopped child of a dead supervisor is reaped by init).
fn alive(pid: u32) -> bool {
    // SAFETY: kill(2) with signal 0 only checks that the process exists.
    pid > 1 && unsafe { libc::kill(pid as libc::pid_t, 0) } == 0
}

/// The supervisor under test and the lines it prints, with their times.
struct Demo {
    child: Child,
    lines: Arc<Mutex<Vec<(u64, String)>>>,
    stdout: Arc<Mutex<String>>,
}

fn start_demo(exe: &Path, ns: &str, log: &Path, duration_s: f64) -> Result<Demo, String> {
    use std::os::unix::process::CommandExt;
    let mut cmd = Command::new(exe);
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            // The pipeline under test ends with the bench, whatever ends the bench.
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = cmd
        .args([
            "demo",
            "--ns",
            ns,
            "--duration",
            &format!("{duration_s}"),
            "--json",
            "--quiet",
            "--log",
            &log.display().to_string(),
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("cannot start agriloc demo: {e}"))?;
    let lines = Arc::new(Mutex::new(Vec::new()));
    let stdout = Arc::new(Mutex::new(String::new()));
    if let Some(err) = child.stderr.take() {
        let lines = lines.clone();
        std::thread::spawn(move || {
            for l in BufReader::new(err).lines().map_while(Result::ok) {
                if let Ok(mut v) = lines.lock() {
                    v.push((monotonic_ns(), l));
                }
            }
        });
    }
    if let Some(out) = child.stdout.take() {
        let stdout = stdout.clone();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                if let Ok(mut s) = stdout.lock() {
                    *s = l;
                }
            }
        });
    }
    Ok(Demo {
        child,
        lines,
        stdout,
    })
}

/// Every segment of a log: `run.mcap`, then `run.1.mcap`, `run.2.mcap`, … if they exist.
fn log_segments(log: &Path) -> Vec<PathBuf> {
    let mut v = vec![log.to_path_buf()];
    let stem = log.with_extension("");
    for k in 1..1000 {
        let p = PathBuf::from(format!("{}.{k}.mcap", stem.display()));
        if !p.exists() {
            break;
        }
        v.push(p);
    }
    v
}

pub fn run(args: &FaultArgs) -> Result<(), String> {
    let exe = std::env::current_exe().map_err(|e| format!("cannot find my executable: {e}"))?;
    let ns_name = args
        .ns
        .clone()
        .unwrap_or_else(|| format!("agriloc-faults-{}", std::process::id()));
    let ns = Namespace::new(&ns_name).map_err(|e| e.to_string())?;
    let dir = args.out.clone().unwrap_or_else(|| {
        std::env::temp_dir().join(format!("agriloc-faults-{}", std::process::id()))
    });
    std::fs::create_dir_all(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let log = dir.join("faults.mcap");
    if log.exists() {
        return Err(format!(
            "{} exists: give a fresh --out directory (a log is never overwritten)",
            log.display()
        ));
    }

    // The schedule: seeded order (the supervisor kill last), seeded moments in each slot.
    let mut rng = Rng::new(args.seed);
    let producers = [Role::Gnss, Role::Flow, Role::Mag, Role::Odom, Role::Truth];
    let mut faults = Vec::new();
    let kills = if args.quick { 1 } else { args.kills.max(1) };
    for _ in 0..kills {
        faults.extend(producers.iter().map(|r| Fault::Kill(*r)));
    }
    let others = if args.quick { 1 } else { 2 };
    for _ in 0..others {
        faults.extend([
            Fault::Kill(Role::Fusion),
            Fault::Kill(Role::Guidance),
            Fault::Kill(Role::Logger),
        ]);
    }
    faults.push(Fault::StopCont(Role::Mag));
    faults.push(Fault::SecondLogger);
    faults.push(Fault::Bad(Role::Gnss));
    // Bad flow samples in the quick suite too: one 1e18 ns ahead once timed a fusion step and
    // left fusion stepping at that time, every later input late, for the rest of the run.
    faults.push(Fault::Bad(Role::Flow));
    if !args.quick {
        faults.push(Fault::StopCont(Role::Fusion));
        faults.push(Fault::Frozen(Role::Mag));
        faults.push(Fault::Flood);
        faults.extend([Role::Mag, Role::Odom].map(Fault::Bad));
    }
    for i in (1..faults.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        faults.swap(i, j);
    }
    faults.push(Fault::KillSupervisor);
    let slot_ns: u64 = if args.quick {
        3_000_000_000
    } else {
        5_000_000_000
    };
    let after_restart_ns: u64 = 6_000_000_000;
    let warmup_ns: u64 = if args.quick {
        4_000_000_000
    } else {
        8_000_000_000
    };
    // The first supervisor must still be running when the schedule reaches its kill: the slots
    // do not include the injections' own time (SIGSTOP holds, frozen and flood publishing) nor
    // the wait for the first valid pose, so it gets a wide margin (a full run once reached its
    // end just before the kill, and that orderly stop is not resumed). The supervisor started
    // after the kill resumes the run and ends `after_restart_ns` later (see below).
    let duration_s = (warmup_ns + slot_ns * faults.len() as u64 + after_restart_ns) as f64 * 1e-9
        + FIRST_RUN_MARGIN_S;

    let ipc = Ipc::open(&ns, Role::Supervisor).map_err(|e| e.to_string())?;
    let mut obs = Observer::new(&ipc)?;
    let t_start = monotonic_ns();
    let mut demo = start_demo(&exe, ns.as_str(), &log, duration_s)?;
    eprintln!(
        "bench faults: {} faults in namespace {ns_name}, log {}",
        faults.len(),
        log.display()
    );
    // Wait for the pipeline (a valid pose), bounded.
    let deadline = monotonic_ns() + 120_000_000_000;
    while !obs.poses.iter().any(|p| p.valid) {
        if monotonic_ns() > deadline {
            let _ = demo.child.kill();
            let _ = demo.child.wait();
            return Err("no valid pose within 120 s of starting the pipeline".into());
        }
        if let Ok(Some(st)) = demo.child.try_wait() {
            return Err(format!("agriloc demo exited during start-up: {st}"));
        }
        obs.run_for(20_000_000);
    }
    obs.run_for(warmup_ns);

    let mut done: Vec<Injected> = Vec::new();
    let mut first_demo: Option<Demo> = None;
    for fault in &faults {
        let jitter = rng.next_u64() % (slot_ns / 3);
        obs.run_for(jitter);
        let t = monotonic_ns();
        let mut inj = Injected {
            fault: *fault,
            t_ns: t,
            pid: 0,
            until_ns: 0,
            note: String::new(),
            detected: None,
        };
        match *fault {
            Fault::Kill(r) => {
                inj.pid = obs.pid(r).unwrap_or(0);
                signal(inj.pid, libc::SIGKILL);
            }
            Fault::StopCont(r) => {
                inj.pid = obs.pid(r).unwrap_or(0);
                signal(inj.pid, libc::SIGSTOP);
                // Longer than the watchdog needs to notice (≤ 2 s) and to act (grace 2 s).
                obs.run_for(if r == Role::Fusion {
                    1_800_000_000
                } else {
                    4_500_000_000
                });
                signal(inj.pid, libc::SIGCONT);
            }
            Fault::SecondLogger => {
                let before = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
                let out = Command::new(&exe)
                    .args(["logger", "--ns", ns.as_str(), "--out"])
                    .arg(&log)
                    .args(["--duration", "1"])
                    .stdin(Stdio::null())
                    .output();
                obs.poll();
                let after = std::fs::metadata(&log).map(|m| m.len()).unwrap_or(0);
                let (ok, msg) = match &out {
                    Ok(o) => (
                        o.status.success(),
                        String::from_utf8_lossy(&o.stderr)
                            .lines()
                            .last()
                            .unwrap_or("")
                            .to_owned(),
                    ),
                    Err(e) => (false, e.to_string()),
                };
                inj.note = format!(
                    "second logger {}: {msg}; log {before} → {after} bytes{}",
                    if ok { "ran" } else { "refused" },
                    if after < before { " (TRUNCATED)" } else { "" }
                );
                inj.detected = Some(after >= before);
            }
            Fault::Frozen(r) | Fault::Bad(r) => {
                let idx = sensor_index(r).unwrap_or(0);
                inj.pid = obs.pid(r).unwrap_or(0);
                let good = obs.last[idx].clone();
                signal(inj.pid, libc::SIGKILL);
                let frozen = matches!(fault, Fault::Frozen(_));
                let (rate, dt) = if frozen {
                    (75.0, 4_000_000_000)
                } else {
                    (100.0, 400_000_000)
                };
                let sent = match (good, r) {
                    (None, _) => Err("no sample of it seen yet".to_owned()),
                    (Some(g), Role::Gnss) => {
                        inject(&mut obs, &ipc, &service::GNSS, &g, frozen, rate, dt)
                    }
                    (Some(g), Role::Flow) => {
                        inject(&mut obs, &ipc, &service::FLOW, &g, frozen, rate, dt)
                    }
                    (Some(g), Role::Mag) => {
                        inject(&mut obs, &ipc, &service::MAG, &g, frozen, rate, dt)
                    }
                    (Some(g), _) => inject(&mut obs, &ipc, &service::ODOM, &g, frozen, rate, dt),
                };
                inj.note = match sent {
                    Ok(n) => format!("{n} samples published in place of {r}"),
                    Err(e) => format!("could not publish: {e}"),
                };
            }
            Fault::Flood => {
                // No setting runs a sensor at 10x (flow's read rate is at most 1000 Hz): the
                // flow producer is killed and its last sample re-published at 2500 Hz with
                // fresh times for 2 s, then the supervisor restarts the real one.
                inj.pid = obs.pid(Role::Flow).unwrap_or(0);
                let good = obs.last[1].clone();
                signal(inj.pid, libc::SIGKILL);
                let sent = match good {
                    Some(g) => inject(
                        &mut obs,
                        &ipc,
                        &service::FLOW,
                        &g,
                        true,
                        2500.0,
                        2_000_000_000,
                    ),
                    None => Err("no flow sample seen yet".to_owned()),
                };
                inj.note = match sent {
                    Ok(n) => format!("{n} flow samples in 2 s (2500 Hz, 10x) in place of flow"),
                    Err(e) => format!("could not publish: {e}"),
                };
            }
            Fault::KillSupervisor => {
                inj.pid = demo.child.id();
                signal(inj.pid, libc::SIGKILL);
                let _ = demo.child.wait();
                // Its children get SIGTERM (PR_SET_PDEATHSIG) and stop; wait until they did. A
                // role whose last report is not final may be one this bench killed just before
                // (its restart was pending): only a live process counts.
                let wait_end = monotonic_ns() + 15_000_000_000;
                while monotonic_ns() < wait_end
                    && Role::ALL
                        .iter()
                        .filter(|r| **r != Role::Supervisor)
                        .any(|r| {
                            obs.board
                                .get(*r)
                                .is_some_and(|e| !e.is_final() && alive(e.report.pid))
                        })
                {
                    obs.run_for(50_000_000);
                }
                // The new supervisor resumes the run, so its --duration is the run's scenario
                // time: at least what ran since this bench started, plus the time after.
                let resumed_duration_s =
                    (monotonic_ns() - t_start + after_restart_ns) as f64 * 1e-9;
                match start_demo(&exe, ns.as_str(), &log, resumed_duration_s) {
                    Ok(d) => first_demo = Some(std::mem::replace(&mut demo, d)),
                    Err(e) => inj.note = e,
                }
            }
        }
        obs.run_for(if matches!(fault, Fault::KillSupervisor) {
            after_restart_ns
        } else {
            slot_ns - jitter.min(slot_ns)
        });
        done.push(inj);
    }
    // Let the (new) supervisor end its run and print its summary.
    let end = monotonic_ns() + 60_000_000_000;
    loop {
        obs.poll();
        if let Ok(Some(_)) = demo.child.try_wait() {
            break;
        }
        if monotonic_ns() > end {
            signal(demo.child.id(), libc::SIGTERM);
            let _ = demo.child.wait();
            break;
        }
        sleep_until_ns(monotonic_ns() + 10_000_000);
    }
    obs.poll();
    let t_end = monotonic_ns();
    // The last window ends with the last pose (the orderly stop after it is no outage).
    let last_pose = obs.poses.last().map_or(t_end, |p| p.t_pub + 1);
    for i in 0..done.len() {
        done[i].until_ns = done.get(i + 1).map_or(last_pose, |n| n.t_ns);
    }
    std::thread::sleep(std::time::Duration::from_millis(200));

    // The log, read back (every segment).
    let mut logged: HashSet<(u8, u32, u32)> = HashSet::new();
    let mut log_errors = Vec::new();
    let names = STREAM_NAMES;
    for seg in log_segments(&log) {
        match agriloc_consumers::logfile::read_log_recover(&seg) {
            Ok((r, note)) => {
                if let Some(n) = note {
                    log_errors.push(format!("{}: {n}", seg.display()));
                }
                for (i, name) in names.iter().enumerate() {
                    for rec in r.records_of(name) {
                        if let Some(h) = agriloc_consumers::logfile::header_of(&rec.bytes) {
                            logged.insert((i as u8, h.producer_pid, h.seq as u32));
                        }
                    }
                }
            }
            Err(e) => log_errors.push(format!("{}: {e}", seg.display())),
        }
    }
    let replay = Command::new(&exe)
        .args(["replay", "--check", "--json"])
        .arg(&log)
        .stdin(Stdio::null())
        .output();
    let replay_json: Value = match &replay {
        Ok(o) => String::from_utf8_lossy(&o.stdout)
            .lines()
            .last()
            .and_then(|l| serde_json::from_str(l).ok())
            .unwrap_or_else(
                || json!({"verdict": String::from_utf8_lossy(&o.stderr).trim().to_owned()}),
            ),
        Err(e) => json!({"verdict": e.to_string()}),
    };

    let lines: Vec<(u64, String)> = {
        let mut v = first_demo
            .as_ref()
            .map(|d| d.lines.lock().map(|l| l.clone()).unwrap_or_default())
            .unwrap_or_default();
        v.extend(demo.lines.lock().map(|l| l.clone()).unwrap_or_default());
        v
    };
    std::fs::write(
        dir.join("supervisor.stderr"),
        lines
            .iter()
            .map(|(_, l)| format!("{l}\n"))
            .collect::<String>(),
    )
    .ok();
    let summary: Value = demo
        .stdout
        .lock()
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(Value::Null);

    // Per fault.
    let mut rows = Vec::new();
    for inj in &done {
        rows.push(evaluate(inj, t_start, &obs, &lines, &logged));
    }
    let totals = totals(&rows, &obs, &logged, &replay_json, &log_errors);
    let baseline = baseline_outage_ms(&obs, t_start, done.first().map_or(t_end, |d| d.t_ns));
    print_table(&rows, &totals);
    eprintln!(
        "baseline: longest pause between valid poses before the first fault (no fault, same load): {baseline:.1} ms"
    );
    if args.json {
        println!(
            "{}",
            json!({
                "namespace": ns_name,
                "seed": args.seed,
                "quick": args.quick,
                "log": log.display().to_string(),
                "faults": rows,
                "totals": totals,
                "baseline_pose_gap_ms": baseline,
                "replay": replay_json,
                "supervisor_summary": {
                    "complete": summary.get("complete"),
                    "hangs": summary.get("hangs"),
                    "pose_outages": summary.get("pose_outages").map(|p| json!({"count": p["count"], "longest_ms": p["longest_ms"]})),
                },
            })
        );
    }
    Ok(())
}

fn evaluate(
    inj: &Injected,
    t_start: u64,
    obs: &Observer,
    lines: &[(u64, String)],
    logged: &HashSet<(u8, u32, u32)>,
) -> Value {
    let (a, b) = (inj.t_ns, inj.until_ns);
    let role = inj.fault.role();
    // Detection: the supervisor's line about that role in the window, or fusion counting the
    // bad inputs of that sensor.
    let mut detect_ns = None;
    if matches!(inj.fault, Fault::KillSupervisor) {
        // Detected by the successor: the supervisor started on the same log names the dead one
        // as it resumes the run.
        let tag = format!("previous supervisor (pid {}) gone", inj.pid);
        detect_ns = lines
            .iter()
            .find(|(t, l)| {
                *t >= a && *t < b && l.starts_with("[supervisor] resuming run") && l.contains(&tag)
            })
            .map(|(t, _)| *t);
    } else if let Some(r) = role {
        let tag = format!("{r} (pid");
        for (t, l) in lines {
            if *t >= a
                && *t < b
                && l.starts_with("[supervisor]")
                && (l.contains(&tag) || l.contains(&format!("swap: {r}")))
            {
                detect_ns = Some(*t);
                break;
            }
        }
    }
    let sensor = role.and_then(sensor_index);
    if matches!(inj.fault, Fault::Bad(_) | Fault::Frozen(_))
        && let Some(i) = sensor
    {
        let before = obs
            .poses
            .iter()
            .rev()
            .find(|p| p.t_pub < a)
            .map(|p| p.invalid[i] + p.rejected[i]);
        let flagged = obs
            .poses
            .iter()
            .find(|p| p.t_pub >= a && p.t_pub < b && Some(p.invalid[i] + p.rejected[i]) > before);
        if let Some(p) = flagged {
            detect_ns = Some(detect_ns.map_or(p.t_pub, |d: u64| d.min(p.t_pub)));
        }
    }
    let detected = json!(inj.detected.unwrap_or(detect_ns.is_some()));
    // Recovery: the role reports again from a live process (a new pid after a kill), and for
    // fusion and the supervisor a valid pose follows.
    let fusion_pid = obs
        .poses
        .iter()
        .rev()
        .find(|p| p.t_pub <= a)
        .map_or(0, |p| p.pid);
    let recovered_ns = match inj.fault {
        // A valid pose from a new fusion process.
        Fault::KillSupervisor | Fault::Kill(Role::Fusion) => obs
            .poses
            .iter()
            .find(|p| p.t_pub > a && p.t_pub < b && p.valid && p.pid != fusion_pid)
            .map(|p| p.t_pub),
        // Valid poses again, from whichever fusion process.
        Fault::StopCont(Role::Fusion) => {
            let resumed = obs
                .poses
                .iter()
                .find(|p| p.t_pub > a + 100_000_000 && p.t_pub < b && p.valid);
            resumed.map(|p| p.t_pub)
        }
        Fault::SecondLogger => Some(a),
        _ => {
            let idx = match role {
                Some(Role::Gnss) => Some(0u8),
                Some(Role::Flow) => Some(1),
                Some(Role::Mag) => Some(2),
                Some(Role::Odom) => Some(3),
                Some(Role::Truth) => Some(5),
                _ => None,
            };
            match idx {
                // The stream comes back from a new publisher.
                Some(i) if i != 3 => obs
                    .seen
                    .iter()
                    .find(|s| {
                        s.0 == i
                            && s.3 > a
                            && s.3 < b
                            && s.1 != inj.pid
                            && s.1 != std::process::id()
                    })
                    .map(|s| s.3),
                _ => lines
                    .iter()
                    .find(|(t, l)| *t >= a && *t < b && l.contains("restarted"))
                    .map(|(t, _)| *t),
            }
        }
    };
    // Pose outage: the longest pause between valid poses from the last one before the fault to
    // the end of the window.
    let mut last_valid = obs
        .poses
        .iter()
        .rev()
        .find(|p| p.t_pub <= a && p.valid)
        .map(|p| p.t_pub);
    let mut outage_ns = 0u64;
    let mut misleading = 0u64;
    let mut evaluated = 0u64;
    for p in obs.poses.iter().filter(|p| p.t_pub > a && p.t_pub < b) {
        if !p.valid {
            continue;
        }
        if let Some(l) = last_valid {
            outage_ns = outage_ns.max(p.t_pub.saturating_sub(l));
        }
        last_valid = Some(p.t_pub);
        if let Some((tx, ty)) = obs.truth_at(p.t_meas) {
            evaluated += 1;
            if misleads(p, tx, ty) {
                misleading += 1;
            }
        }
    }
    if let Some(l) = last_valid {
        outage_ns = outage_ns.max(b.saturating_sub(l).saturating_sub(slot_tail_allowance()));
    }
    let own = std::process::id();
    let lost_rows: Vec<&(u8, u32, u64, u64)> = obs
        .seen
        .iter()
        .filter(|s| s.3 >= a && s.3 < b && s.1 != own)
        .filter(|s| !logged.contains(&(s.0, s.1, s.2 as u32)))
        .collect();
    let lost = lost_rows.len();
    // Where the lost records are: per stream, how many and their publish times (ms after the
    // fault), so a loss can be told apart (a logger's down time, a stall, one publisher).
    let mut lost_by_stream = serde_json::Map::new();
    for (i, name) in STREAM_NAMES.iter().enumerate() {
        let v: Vec<&&(u8, u32, u64, u64)> =
            lost_rows.iter().filter(|s| s.0 as usize == i).collect();
        if let (Some(f), Some(l)) = (v.first(), v.last()) {
            let pids: std::collections::BTreeSet<u32> = v.iter().map(|s| s.1).collect();
            lost_by_stream.insert(
                (*name).to_owned(),
                json!({
                    "n": v.len(),
                    "from_ms": f.3.saturating_sub(a) as f64 * 1e-6,
                    "to_ms": l.3.saturating_sub(a) as f64 * 1e-6,
                    "pids": pids,
                }),
            );
        }
    }
    let ms = |t: Option<u64>| t.map(|t| t.saturating_sub(a) as f64 * 1e-6);
    json!({
        "fault": inj.fault.name(),
        "at_s": a.saturating_sub(t_start) as f64 * 1e-9,
        "pid": inj.pid,
        "detected": detected,
        "detect_ms": ms(detect_ns),
        "recovery_ms": ms(recovered_ns),
        "pose_outage_ms": outage_ns as f64 * 1e-6,
        "valid_poses_evaluated": evaluated,
        "misleading_poses": misleading,
        "lost_records": lost,
        "lost_by_stream": lost_by_stream,
        "note": inj.note,
    })
}

/// The longest pause between valid poses from the first valid pose to `until_ns`, without any
/// fault: what the machine's load alone does to the pose stream.
fn baseline_outage_ms(obs: &Observer, _t_start: u64, until_ns: u64) -> f64 {
    let mut last = None;
    let mut worst = 0u64;
    for p in obs.poses.iter().filter(|p| p.valid && p.t_pub < until_ns) {
        if let Some(l) = last {
            worst = worst.max(p.t_pub.saturating_sub(l));
        }
        last = Some(p.t_pub);
    }
    worst as f64 * 1e-6
}

/// The window's end is the next fault: the pause since the last valid pose counts up to there
/// only if it exceeds normal pose spacing.
fn slot_tail_allowance() -> u64 {
    12_000_000
}

/// Issue 9's definition (valid, the truth outside its own 99.9 % ellipse) and issue 11's (vouched
/// for while the error exceeds the protection level) together: either one misleads.
fn misleads(p: &PoseRow, tx: f64, ty: f64) -> bool {
    let beyond_pl = (p.x - tx)
        .hypot(p.y - ty)
        .partial_cmp(&p.hpl_m)
        .is_none_or(|o| o.is_gt());
    (p.valid && mahalanobis2(p, tx, ty) > CHI2_2_999) || (p.vouched && beyond_pl)
}

fn mahalanobis2(p: &PoseRow, tx: f64, ty: f64) -> f64 {
    let (ex, ey) = (p.x - tx, p.y - ty);
    let [a, b, d] = p.cov;
    let det = a * d - b * b;
    if det <= 0.0 || !det.is_finite() {
        return f64::INFINITY;
    }
    (d * ex * ex - 2.0 * b * ex * ey + a * ey * ey) / det
}

fn percentile(v: &mut [f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).round() as usize;
    Some(v[i])
}

fn totals(
    rows: &[Value],
    obs: &Observer,
    logged: &HashSet<(u8, u32, u32)>,
    replay: &Value,
    log_errors: &[String],
) -> Value {
    // Per fault kind: detections, recovery p50/max, outage max, misleading, lost.
    let mut kinds: Vec<String> = Vec::new();
    for r in rows {
        let k = r["fault"].as_str().unwrap_or("").to_owned();
        if !kinds.contains(&k) {
            kinds.push(k);
        }
    }
    let mut by_kind = serde_json::Map::new();
    for k in &kinds {
        let rs: Vec<&Value> = rows.iter().filter(|r| r["fault"] == k.as_str()).collect();
        let mut rec: Vec<f64> = rs
            .iter()
            .filter_map(|r| r["recovery_ms"].as_f64())
            .collect();
        let n = rs.len();
        let p50 = percentile(&mut rec, 0.5);
        let max = rec.last().copied();
        by_kind.insert(
            k.clone(),
            json!({
                "n": n,
                "detected": if rs.iter().all(|r| r["detected"].is_null()) { Value::Null } else { json!(rs.iter().filter(|r| r["detected"] == true).count()) },
                "recovered": rec.len(),
                "recovery_p50_ms": p50,
                "recovery_max_ms": max,
                "pose_outage_max_ms": rs.iter().filter_map(|r| r["pose_outage_ms"].as_f64()).fold(0.0, f64::max),
                "misleading_poses": rs.iter().filter_map(|r| r["misleading_poses"].as_u64()).sum::<u64>(),
                "lost_records": rs.iter().filter_map(|r| r["lost_records"].as_u64()).sum::<u64>(),
            }),
        );
    }
    let own = std::process::id();
    let seen_total = obs.seen.iter().filter(|s| s.1 != own).count();
    let lost_total = obs
        .seen
        .iter()
        .filter(|s| s.1 != own)
        .filter(|s| !logged.contains(&(s.0, s.1, s.2 as u32)))
        .count();
    let mut misleading_all = 0u64;
    let mut evaluated_all = 0u64;
    for p in obs.poses.iter().filter(|p| p.valid) {
        if let Some((tx, ty)) = obs.truth_at(p.t_meas) {
            evaluated_all += 1;
            if misleads(p, tx, ty) {
                misleading_all += 1;
            }
        }
    }
    json!({
        "by_kind": by_kind,
        "faults": rows.len(),
        "detected": rows.iter().filter(|r| r["detected"] == true).count(),
        "records_seen_live": seen_total,
        "records_missing_from_log": lost_total,
        "valid_poses_evaluated": evaluated_all,
        "misleading_poses": misleading_all,
        "poses_seen": obs.poses.len(),
        // Samples the bench's own subscriptions received twice (same publisher and seq), per
        // stream gnss, flow, mag, odom, pose, truth: evaluated once.
        "duplicates_seen_live": obs.duplicates,
        "replay_identical": replay.get("identical"),
        "replay_poses": replay.get("poses"),
        "replay_verdict": replay.get("verdict"),
        "log_errors": log_errors,
        "fusion_invalid_inputs": obs.poses.last().map(|p| p.invalid),
        "valid_status_bit": FusionStatus::MODE_OUTPUT_VALID,
    })
}

fn print_table(rows: &[Value], totals: &Value) {
    eprintln!(
        "{:<20} {:>3} {:>5} {:>10} {:>10} {:>10} {:>10} {:>6}",
        "fault", "n", "det", "rec p50 ms", "rec max ms", "outage ms", "misleading", "lost"
    );
    if let Some(m) = totals["by_kind"].as_object() {
        for (k, v) in m {
            let f = |x: &Value| x.as_f64().map_or("-".to_owned(), |v| format!("{v:.0}"));
            eprintln!(
                "{:<20} {:>3} {:>5} {:>10} {:>10} {:>10} {:>10} {:>6}",
                k,
                v["n"].to_string(),
                v["detected"].to_string(),
                f(&v["recovery_p50_ms"]),
                f(&v["recovery_max_ms"]),
                f(&v["pose_outage_max_ms"]),
                v["misleading_poses"].to_string(),
                v["lost_records"].to_string()
            );
        }
    }
    for r in rows {
        if !r["note"].as_str().unwrap_or("").is_empty() {
            eprintln!(
                "  {} at {:.1} s: {}",
                r["fault"].as_str().unwrap_or(""),
                r["at_s"].as_f64().unwrap_or(0.0),
                r["note"].as_str().unwrap_or("")
            );
        }
    }
    eprintln!(
        "records missing from the log: {} of {}; misleading poses {} of {} valid; replay: {}",
        totals["records_missing_from_log"],
        totals["records_seen_live"],
        totals["misleading_poses"],
        totals["valid_poses_evaluated"],
        totals["replay_verdict"]
    );
}
