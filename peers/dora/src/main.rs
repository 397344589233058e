//! The dora-rs peer of `agriloc bench latency`'s chain baseline: producer → relay → consumer,
//! three dora nodes (three processes) at 250 Hz, the producer sending a flow-sample-sized
//! payload and the relay a FusedPose-sized one per input, no work in between.
//!
//! One binary, the role is its first argument (the dataflow yaml that `agriloc bench latency
//! --peers` writes gives it):
//!
//! ```text
//! agriloc-dora-peer source --bytes 128 --cycles 15000 --out DIR
//! agriloc-dora-peer relay  --bytes 480 --out DIR
//! agriloc-dora-peer sink   --cycles 15000 --out DIR
//! ```
//!
//! Latency is measured from the payload: the source writes its CLOCK_MONOTONIC publish time
//! (taken after dora allocated the sample, as iceoryx2's publish stamps after its loan) and a
//! sequence number into the first 16 bytes; the relay copies both into its output; the sink
//! reads CLOCK_MONOTONIC as soon as dora hands it the input. All three processes run on the
//! same machine, so the clock is one clock. Each node writes `DIR/ROLE.json` when it ends.

use std::error::Error;
use std::fmt;
use std::time::Duration;

use dora_node_api::dora_core::config::DataId;
use dora_node_api::{DoraNode, Event, MetadataParameters, TryRecvError};

/// 250 Hz, as the PX4Flow stream.
const CYCLE_NS: u64 = 4_000_000;
/// Bytes at the start of every payload: publish time (ns, CLOCK_MONOTONIC), sequence.
const STAMP_BYTES: usize = 16;
/// The source waits this long after init before its first sample, so every node has joined
/// the dataflow and dora's routes are set up (its start-up is not what is measured).
const SETTLE_NS: u64 = 1_000_000_000;

#[derive(Debug)]
enum PeerError {
    Usage(String),
    Dora(String),
    Io(String, std::io::Error),
    Payload(String),
}

impl fmt::Display for PeerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Usage(s) => write!(f, "usage: {s}"),
            Self::Dora(s) => write!(f, "dora: {s}"),
            Self::Io(what, e) => write!(f, "{what}: {e}"),
            Self::Payload(s) => write!(f, "payload: {s}"),
        }
    }
}

impl Error for PeerError {}

fn dora<E: fmt::Display>(what: &'static str) -> impl FnOnce(E) -> PeerError {
    move |e| PeerError::Dora(format!("{what}: {e}"))
}

struct Args {
    role: String,
    bytes: usize,
    cycles: u64,
    out: std::path::PathBuf,
}

fn parse_args() -> Result<Args, PeerError> {
    let mut it = std::env::args().skip(1);
    let role = it
        .next()
        .ok_or_else(|| PeerError::Usage("agriloc-dora-peer source|relay|sink ...".into()))?;
    let (mut bytes, mut cycles, mut out) = (None, None, None);
    while let Some(flag) = it.next() {
        let value = it
            .next()
            .ok_or_else(|| PeerError::Usage(format!("{flag} needs a value")))?;
        let num = |v: &str| {
            v.parse::<u64>()
                .map_err(|e| PeerError::Usage(format!("{flag} {v:?}: {e}")))
        };
        match flag.as_str() {
            "--bytes" => bytes = Some(num(&value)? as usize),
            "--cycles" => cycles = Some(num(&value)?),
            "--out" => out = Some(std::path::PathBuf::from(value)),
            _ => return Err(PeerError::Usage(format!("unknown flag {flag}"))),
        }
    }
    let bytes = bytes.unwrap_or(STAMP_BYTES);
    if bytes < STAMP_BYTES {
        return Err(PeerError::Usage(format!(
            "--bytes {bytes}: at least {STAMP_BYTES} (publish time and sequence)"
        )));
    }
    Ok(Args {
        role,
        bytes,
        cycles: cycles.unwrap_or(0),
        out: out.ok_or_else(|| PeerError::Usage("--out DIR is required".into()))?,
    })
}

fn monotonic_ns() -> u64 {
    let mut ts = Timespec::default();
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { clock_gettime(CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until `t_ns` on CLOCK_MONOTONIC (absolute, so the grid does not drift).
fn sleep_until_ns(t_ns: u64) {
    let ts = Timespec {
        tv_sec: (t_ns / 1_000_000_000) as i64,
        tv_nsec: (t_ns % 1_000_000_000) as i64,
    };
    // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME. EINTR only
    // wakes us early, and the caller checks the time again.
    while unsafe { clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, core::ptr::null_mut()) }
        != 0
    {
        if monotonic_ns() >= t_ns {
            break;
        }
    }
}

// The two libc calls needed, declared here rather than adding a crate to the peer's build.
#[repr(C)]
#[derive(Default)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}
const CLOCK_MONOTONIC: i32 = 1;
const TIMER_ABSTIME: i32 = 1;
const RUSAGE_SELF: i32 = 0;
#[repr(C)]
struct Rusage {
    ru_utime: [i64; 2],
    ru_stime: [i64; 2],
    ru_maxrss: i64,
    rest: [i64; 13],
}
unsafe extern "C" {
    fn clock_gettime(clk: i32, ts: *mut Timespec) -> i32;
    fn clock_nanosleep(clk: i32, flags: i32, req: *const Timespec, rem: *mut Timespec) -> i32;
    fn getrusage(who: i32, usage: *mut Rusage) -> i32;
}

/// This process's CPU seconds and peak RSS (MB).
fn usage() -> (f64, f64) {
    let mut ru = Rusage {
        ru_utime: [0; 2],
        ru_stime: [0; 2],
        ru_maxrss: 0,
        rest: [0; 13],
    };
    // SAFETY: valid out-pointer of the kernel's struct rusage layout on 64-bit Linux.
    if unsafe { getrusage(RUSAGE_SELF, &mut ru) } != 0 {
        return (f64::NAN, f64::NAN);
    }
    let tv = |t: [i64; 2]| t[0] as f64 + t[1] as f64 * 1e-6;
    (
        tv(ru.ru_utime) + tv(ru.ru_stime),
        ru.ru_maxrss as f64 / 1024.0,
    )
}

fn read_stamp(data: &[u8]) -> Result<(u64, u64), PeerError> {
    if data.len() < STAMP_BYTES {
        return Err(PeerError::Payload(format!(
            "{} bytes, expected at least {STAMP_BYTES}",
            data.len()
        )));
    }
    let word = |i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&data[i..i + 8]);
        u64::from_le_bytes(b)
    };
    Ok((word(0), word(8)))
}

fn write_stamp(out: &mut [u8], t_pub_ns: u64, seq: u64) {
    out[0..8].copy_from_slice(&t_pub_ns.to_le_bytes());
    out[8..16].copy_from_slice(&seq.to_le_bytes());
}

fn input_bytes(data: &dora_node_api::DoraArray) -> Result<&[u8], PeerError> {
    <&[u8]>::try_from(data).map_err(|e| PeerError::Payload(format!("not a UInt8 array ({e})")))
}

fn write_result(args: &Args, body: String) -> Result<(), PeerError> {
    let (cpu_s, rss_mb) = usage();
    std::fs::create_dir_all(&args.out)
        .map_err(|e| PeerError::Io(args.out.display().to_string(), e))?;
    let path = args.out.join(format!("{}.json", args.role));
    let num = |v: f64| {
        if v.is_finite() {
            v.to_string()
        } else {
            "null".into()
        }
    };
    let text = format!(
        "{{{body}, \"cpu_s\": {}, \"rss_mb\": {}}}\n",
        num(cpu_s),
        num(rss_mb)
    );
    std::fs::write(&path, text).map_err(|e| PeerError::Io(path.display().to_string(), e))
}

/// Publishes `cycles` samples of `bytes` on an absolute 4 ms grid, like the flow producer.
fn source(args: &Args) -> Result<(), PeerError> {
    let (mut node, mut events) = DoraNode::init_from_env().map_err(dora("init"))?;
    let output = DataId::from("flow".to_owned());
    let start = monotonic_ns() + SETTLE_NS;
    let (mut published, mut late, mut stopped) = (0u64, 0u64, false);
    for k in 0..args.cycles {
        let due = start + k * CYCLE_NS;
        sleep_until_ns(due);
        // A stop from dora (Ctrl-C, --stop-after) ends the run early; anything else is ignored.
        loop {
            match events.try_recv() {
                Ok(Event::Stop(_)) | Err(TryRecvError::Closed) => stopped = true,
                Ok(_) => continue,
                Err(TryRecvError::Empty) => {}
            }
            break;
        }
        if stopped {
            break;
        }
        if monotonic_ns() > due + 2_000_000 {
            late += 1;
        }
        node.send_output_raw(
            output.clone(),
            MetadataParameters::default(),
            args.bytes,
            |out| {
                out.fill(0);
                write_stamp(out, monotonic_ns(), k);
            },
        )
        .map_err(dora("send flow"))?;
        published += 1;
    }
    write_result(
        args,
        format!("\"role\": \"source\", \"cycles\": {published}, \"late_polls\": {late}"),
    )
}

/// Republishes every input as a `bytes` payload carrying the input's stamp, no work.
fn relay(args: &Args) -> Result<(), PeerError> {
    let (mut node, mut events) = DoraNode::init_from_env().map_err(dora("init"))?;
    let output = DataId::from("pose".to_owned());
    let mut relayed = 0u64;
    while let Some(event) = events.recv() {
        match event {
            Event::Input { data, .. } => {
                let (t_pub_ns, seq) = read_stamp(input_bytes(&data)?)?;
                node.send_output_raw(
                    output.clone(),
                    MetadataParameters::default(),
                    args.bytes,
                    |out| {
                        out.fill(0);
                        write_stamp(out, t_pub_ns, seq);
                    },
                )
                .map_err(dora("send pose"))?;
                relayed += 1;
            }
            Event::Stop(_) => break,
            Event::Error(e) => return Err(PeerError::Dora(e)),
            _ => {}
        }
    }
    write_result(args, format!("\"role\": \"relay\", \"cycles\": {relayed}"))
}

/// Percentile by rank over sorted samples, in µs as JSON (`null` when nothing came), the
/// nearest-rank definition.
fn pct(sorted_ns: &[u64], q: f64) -> String {
    if sorted_ns.is_empty() {
        return "null".into();
    }
    let rank = ((q * sorted_ns.len() as f64).ceil() as usize).clamp(1, sorted_ns.len());
    format!("{}", sorted_ns[rank - 1] as f64 / 1000.0)
}

/// Measures source publish → input in the sink's hands, per sample.
fn sink(args: &Args) -> Result<(), PeerError> {
    let (_node, mut events) = DoraNode::init_from_env().map_err(dora("init"))?;
    // Sized up front, so recording never allocates.
    let mut lat_ns: Vec<u64> = Vec::with_capacity(args.cycles as usize + 16);
    let (mut received, mut late, mut gaps, mut next_seq) = (0u64, 0u64, 0u64, 0u64);
    let mut idle_timeouts = 0u64;
    loop {
        let Some(event) = events.recv_timeout(Duration::from_secs(5)) else {
            break;
        };
        match event {
            Event::Input { data, .. } => {
                let t_recv = monotonic_ns();
                let (t_pub_ns, seq) = read_stamp(input_bytes(&data)?)?;
                let d = t_recv.saturating_sub(t_pub_ns);
                if lat_ns.len() < lat_ns.capacity() {
                    lat_ns.push(d);
                }
                late += (d > CYCLE_NS) as u64;
                gaps += seq.saturating_sub(next_seq);
                next_seq = seq + 1;
                received += 1;
            }
            Event::Stop(_) => break,
            // recv_timeout reports a timeout as an error event: the source is done or gone.
            Event::Error(_) if received >= args.cycles || idle_timeouts > 24 => break,
            Event::Error(_) => idle_timeouts += 1,
            _ => {}
        }
        if received >= args.cycles {
            break;
        }
    }
    lat_ns.sort_unstable();
    let body = format!(
        "\"role\": \"sink\", \"cycles\": {received}, \"seq_gaps\": {gaps}, \
         \"late_cycles\": {late}, \"transport\": {{\"count\": {}, \"p50\": {}, \"p90\": {}, \
         \"p99\": {}, \"p999\": {}, \"max\": {}}}",
        lat_ns.len(),
        pct(&lat_ns, 0.50),
        pct(&lat_ns, 0.90),
        pct(&lat_ns, 0.99),
        pct(&lat_ns, 0.999),
        pct(&lat_ns, 1.0),
    );
    write_result(args, body)
}

fn main() {
    let result = parse_args().and_then(|a| match a.role.as_str() {
        "source" => source(&a),
        "relay" => relay(&a),
        "sink" => sink(&a),
        r => Err(PeerError::Usage(format!(
            "role {r:?}: expected source, relay or sink"
        ))),
    });
    if let Err(e) = result {
        eprintln!("agriloc-dora-peer: {e}");
        std::process::exit(1);
    }
}
