//! The peer framework chain for `agriloc bench latency --peers`: the chain baseline's three
//! nodes (source → relay → sink, 250 Hz, a flow-sample-sized then a FusedPose-sized payload)
//! written as dora-rs nodes with `dora-node-api` 1.1.0 in `peers/dora/`, outside the default
//! workspace so CI never builds dora. `--peers` builds them once (cargo, release, target dir
//! inside `peers/dora/`), writes the dataflow with this build's payload sizes and runs it
//! with the `dora` CLI (PyPI `dora-rs-cli==1.1.0`) as `dora run`.
//!
//! The dora configuration is its default data plane: zenoh, node to node, `express` publishes
//! at `Priority::RealTime`, zenoh's shared-memory transport on; payloads at or above
//! `DORA_ZERO_COPY_THRESHOLD` go through zenoh shared memory, smaller ones are copied into the
//! zenoh message. The payloads here (128 and 480 bytes + dora's Arrow IPC framing) are below the
//! default 4096, and forcing them into shared memory was measured slower (README, "Latency"):
//! the default is dora's fastest honest configuration for this chain. Variables set in the
//! environment of `agriloc bench latency` (`DORA_ZERO_COPY_THRESHOLD`, `ZENOH_CONFIG`, …) reach
//! the nodes, as `dora run` passes its environment on, and are reported in the JSON.

use std::fmt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use shm_types::{FlowSample, FusedPose};

/// The CLI version the nodes are built against (`dora-node-api` is pinned to the same).
pub const DORA_VERSION: &str = "1.1.0";
/// The peer's binary, as cargo names it.
const PEER_BIN: &str = "agriloc-dora-peer";
/// 250 Hz.
const CYCLE_S: f64 = 0.004;
/// How long `dora run` may take beyond the run itself (start-up, node exit) before it is
/// killed: generous, the machine is shared.
const GRACE_S: f64 = 180.0;
/// Environment variables of dora and zenoh that change the data path, reported when set.
const DORA_ENV: &[&str] = &[
    "DORA_ZERO_COPY_THRESHOLD",
    "DORA_NODE_SHM_POOL_SIZE",
    "DORA_ZENOH_CONFIG_OVERLAY",
    "ZENOH_CONFIG",
];

/// Why the peer could not run.
#[derive(Debug)]
pub enum PeerError {
    /// The `dora` CLI is missing or not the version the nodes are built for.
    Cli(String),
    /// `peers/dora` is not where this binary was built from.
    NoSource(PathBuf),
    /// The nodes did not build.
    Build(String),
    /// The run directory or a result file could not be written or read.
    Io(String, std::io::Error),
    /// `dora run` failed, hung, or a node left no (valid) result.
    Run(String),
}

impl fmt::Display for PeerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cli(s) => write!(
                f,
                "--peers: {s} (install it with `pip install dora-rs-cli=={DORA_VERSION}`)"
            ),
            Self::NoSource(p) => write!(
                f,
                "--peers: no dora peer sources at {} (set AGRILOC_PEERS_DIR to the repository's peers/ folder)",
                p.display()
            ),
            Self::Build(s) => write!(f, "--peers: building the dora nodes failed: {s}"),
            Self::Io(what, e) => write!(f, "--peers: {what}: {e}"),
            Self::Run(s) => write!(f, "--peers: dora chain: {s}"),
        }
    }
}

impl std::error::Error for PeerError {}

/// `peers/dora` of the repository this binary was built from (or `$AGRILOC_PEERS_DIR/dora`).
fn peer_dir() -> PathBuf {
    match std::env::var_os("AGRILOC_PEERS_DIR") {
        Some(d) => PathBuf::from(d).join("dora"),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("peers/dora"),
    }
}

/// The built peers, ready to run.
pub struct Ready {
    bin: PathBuf,
    cli: String,
}

/// Checks the CLI and builds the nodes (cargo is a no-op when they are up to date); fails with
/// what is missing before any benchmark runs.
pub fn prepare() -> Result<Ready, PeerError> {
    let out = Command::new("dora")
        .arg("--version")
        .output()
        .map_err(|e| PeerError::Cli(format!("cannot run `dora --version`: {e}")))?;
    let cli = String::from_utf8_lossy(&out.stdout).trim().to_owned();
    if !out.status.success() || cli.split_whitespace().nth(1) != Some(DORA_VERSION) {
        return Err(PeerError::Cli(format!(
            "`dora --version` says {cli:?}, the nodes need dora-cli {DORA_VERSION}"
        )));
    }
    let dir = peer_dir();
    let manifest = dir.join("Cargo.toml");
    if !manifest.is_file() {
        return Err(PeerError::NoSource(dir));
    }
    let target = dir.join("target");
    eprintln!(
        "[bench] building the dora peer nodes (cargo build --release --manifest-path {})",
        manifest.display()
    );
    // cargo's progress goes to our stderr, so a first (long) build is visible as it goes.
    let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args(["build", "--release", "--locked", "--manifest-path"])
        .arg(&manifest)
        .env("CARGO_TARGET_DIR", &target)
        .stdin(Stdio::null())
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .status()
        .map_err(|e| PeerError::Build(format!("cannot run cargo: {e}")))?;
    if !status.success() {
        return Err(PeerError::Build(format!("cargo exited with {status}")));
    }
    let bin = target.join("release").join(PEER_BIN);
    if !bin.is_file() {
        return Err(PeerError::Build(format!("no binary at {}", bin.display())));
    }
    Ok(Ready { bin, cli })
}

/// The dataflow: three nodes, one process each; sizes are this build's message sizes.
pub fn dataflow_yaml(bin: &str, cycles: u64, out: &str) -> String {
    let flow = size_of::<FlowSample>();
    let pose = size_of::<FusedPose>();
    format!(
        "# The dora-rs peer of `agriloc bench latency`'s chain baseline (written by --peers,\n\
         # which fills in the binary, the cycle count and the result directory).\n\
         # source: {flow} B (FlowSample) at 250 Hz -> relay: {pose} B (FusedPose) per input -> sink\n\
         nodes:\n\
         \x20 - id: source\n\
         \x20   path: {bin}\n\
         \x20   args: source --bytes {flow} --cycles {cycles} --out {out}\n\
         \x20   outputs:\n\
         \x20     - flow\n\
         \x20 - id: relay\n\
         \x20   path: {bin}\n\
         \x20   args: relay --bytes {pose} --out {out}\n\
         \x20   inputs:\n\
         \x20     flow: source/flow\n\
         \x20   outputs:\n\
         \x20     - pose\n\
         \x20 - id: sink\n\
         \x20   path: {bin}\n\
         \x20   args: sink --cycles {cycles} --out {out}\n\
         \x20   inputs:\n\
         \x20     pose: relay/pose\n"
    )
}

/// CPU seconds of every child this process has reaped so far.
fn children_cpu_s() -> f64 {
    // SAFETY: an all-zero rusage is valid; getrusage fills it.
    let mut ru: libc::rusage = unsafe { core::mem::zeroed() };
    // SAFETY: valid out-pointer.
    if unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut ru) } != 0 {
        return 0.0;
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(ru.ru_utime) + tv(ru.ru_stime)
}

fn read_result(dir: &Path, role: &str) -> Result<Value, PeerError> {
    let path = dir.join(format!("{role}.json"));
    let text = std::fs::read_to_string(&path)
        .map_err(|e| PeerError::Io(format!("{role} left no result {}", path.display()), e))?;
    serde_json::from_str(&text)
        .map_err(|e| PeerError::Run(format!("{}: not JSON ({e}): {text:?}", path.display())))
}

fn tail(path: &Path, lines: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let all: Vec<&str> = text.lines().collect();
    all[all.len().saturating_sub(lines)..].join(" | ")
}

/// Runs the chain for `duration_s` and returns `{"dora": {p50, p90, p99, p999, max, count,
/// cycles, missed_cycles, processes, ...}}`.
pub fn run(ready: &Ready, duration_s: f64) -> Result<Value, PeerError> {
    let dir = std::env::temp_dir().join(format!("agriloc-dora-{}", std::process::id()));
    let io = |what: &str| {
        let what = format!("{what} {}", dir.display());
        move |e| PeerError::Io(what, e)
    };
    std::fs::create_dir_all(&dir).map_err(io("cannot create"))?;
    let cycles = (duration_s / CYCLE_S).round() as u64;
    let yaml = dataflow_yaml(
        &ready.bin.display().to_string(),
        cycles,
        &dir.display().to_string(),
    );
    let flow_path = dir.join("dataflow.yml");
    std::fs::write(&flow_path, yaml).map_err(io("cannot write the dataflow in"))?;
    let log_path = dir.join("dora-run.log");
    let log = std::fs::File::create(&log_path).map_err(io("cannot create the log in"))?;
    let log2 = log.try_clone().map_err(io("cannot share the log in"))?;
    let env: Vec<String> = DORA_ENV
        .iter()
        .filter_map(|k| std::env::var(k).ok().map(|v| format!("{k}={v}")))
        .collect();
    eprintln!(
        "[bench] dora-rs chain: {duration_s} s ({cycles} cycles), `dora run {}`{}",
        flow_path.display(),
        if env.is_empty() {
            String::new()
        } else {
            format!(" with {}", env.join(" "))
        }
    );
    let cpu_before = children_cpu_s();
    let started = Instant::now();
    let mut child = Command::new("dora")
        .arg("run")
        .arg(&flow_path)
        .current_dir(&dir)
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(log2)
        .spawn()
        .map_err(|e| PeerError::Run(format!("cannot start `dora run`: {e}")))?;
    let limit = Duration::from_secs_f64(duration_s + GRACE_S);
    // Polled with a timeout so a hung dataflow cannot hang the benchmark; the poll interval is
    // not a synchronisation, only how soon we notice the exit.
    loop {
        match child.try_wait() {
            Ok(Some(_)) => break,
            Ok(None) if started.elapsed() > limit => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(PeerError::Run(format!(
                    "`dora run` still running after {:.0} s, killed; log {}: {}",
                    limit.as_secs_f64(),
                    log_path.display(),
                    tail(&log_path, 8)
                )));
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(100)),
            Err(e) => return Err(PeerError::Run(format!("waiting for `dora run`: {e}"))),
        }
    }
    let status = child.wait().map_err(|e| PeerError::Run(e.to_string()))?;
    // Reaped: its CPU (the CLI with its in-process daemon, plus the nodes it reaped) is now in
    // our children's rusage.
    let dora_cpu_s = children_cpu_s() - cpu_before;
    if !status.success() {
        return Err(PeerError::Run(format!(
            "`dora run` exited with {status}; log {}: {}",
            log_path.display(),
            tail(&log_path, 8)
        )));
    }
    let mut nodes = serde_json::Map::new();
    for role in ["source", "relay", "sink"] {
        nodes.insert(role.to_owned(), read_result(&dir, role)?);
    }
    let sink = &nodes["sink"];
    let t = &sink["transport"];
    let count = t["count"].as_u64().unwrap_or(0);
    if count == 0 {
        return Err(PeerError::Run(format!(
            "the sink received nothing; log {}: {}",
            log_path.display(),
            tail(&log_path, 8)
        )));
    }
    let published = nodes["source"]["cycles"].as_u64().unwrap_or(0);
    let mut processes = serde_json::Map::new();
    for (role, v) in &nodes {
        processes.insert(
            format!("dora.{role}"),
            json!({"cpu_s": v["cpu_s"], "rss_mb": v["rss_mb"], "cycles": v["cycles"]}),
        );
    }
    let nodes_cpu_s: f64 = nodes.values().filter_map(|v| v["cpu_s"].as_f64()).sum();
    processes.insert(
        "dora.daemon".into(),
        json!({"cpu_s": (dora_cpu_s - nodes_cpu_s).max(0.0), "rss_mb": Value::Null,
               "what": "`dora run`: the CLI and its in-process daemon"}),
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(json!({"dora": {
        "count": count,
        "p50": t["p50"], "p90": t["p90"], "p99": t["p99"], "p999": t["p999"], "max": t["max"],
        "cycles": published,
        "missed_cycles": published.saturating_sub(count),
        "seq_gaps": sink["seq_gaps"],
        "late_cycles": sink["late_cycles"],
        "late_polls": nodes["source"]["late_polls"],
        "wall_s": started.elapsed().as_secs_f64(),
        "cli": ready.cli,
        "env": env,
        "wait": "event (EventStream::recv)",
        "processes": processes,
    }}))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The committed `peers/dora/dataflow.yml` (to run the chain by hand) is what --peers
    /// writes, for the by-hand binary path, 60 s and `out/`.
    #[test]
    fn committed_dataflow_matches_the_generated_one() {
        let committed = std::fs::read_to_string(peer_dir().join("dataflow.yml")).unwrap();
        let generated = dataflow_yaml("target/release/agriloc-dora-peer", 15000, "out");
        assert_eq!(committed, generated);
    }
}
