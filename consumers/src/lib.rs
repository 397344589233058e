//! # agriloc-consumers — the reading side of the pipeline
//!
//! * [`guidance`]: cross-track and heading error of the fused pose to the current crop row,
//!   computed on the loaned sample in shared memory (nothing is copied out), event-driven;
//! * [`logger`]: every sample of every service into an MCAP file, losslessly (raw `#[repr(C)]`
//!   bytes), with a writer thread so the receive loop never blocks on I/O; [`logfile`] is the file
//!   format and the reader API ([`logfile::read_log`]) used to replay a log;
//! * [`status`]: the live status view (rates, ages, latencies, filter status) and the evaluation
//!   of the fused pose against ground truth ([`truth_eval`]);
//! * [`board`]: [`board::HealthBoard`], the latest health report of every process, and the run
//!   summary JSON the supervisor prints.

pub mod board;
pub mod guidance;
pub mod layout;
pub mod logfile;
pub mod logger;
pub mod record_queue;
pub mod status;
pub mod stream_stats;
pub mod truth_eval;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use shm_types::clock::{monotonic_ns, stop_requested};

/// Common arguments of the consumer roles.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ConsumerArgs {
    /// Service-name prefix (default: $AGRILOC_NS, else "agriloc").
    #[arg(long)]
    pub ns: Option<String>,
    /// Scenario whose crop rows guidance follows (a built-in name or a TOML file).
    #[arg(long, default_value = "demo")]
    pub scenario: String,
    /// Exit after this many seconds (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// status: do not draw the live view on stderr (evaluation and health reports only).
    #[arg(long)]
    pub quiet: bool,
}

impl ConsumerArgs {
    pub fn namespace(&self) -> Result<shm_types::Namespace, String> {
        shm_types::Namespace::resolve(self.ns.as_deref())
    }
}

/// When a consumer loop stops: SIGINT/SIGTERM (always), an optional deadline, and an optional
/// flag (tests run a loop in a thread and stop it through the flag).
#[derive(Debug, Clone, Default)]
pub struct RunControl {
    stop_at_ns: Option<u64>,
    flag: Option<Arc<AtomicBool>>,
}

impl RunControl {
    /// Stops on a signal only.
    pub fn until_signal() -> Self {
        Self::default()
    }

    /// Stops on a signal or after `duration_s` seconds from now (ignored unless finite and > 0).
    pub fn with_duration(duration_s: Option<f64>) -> Self {
        Self {
            stop_at_ns: duration_s
                .filter(|d| d.is_finite() && *d > 0.0)
                .map(|d| monotonic_ns().saturating_add((d * 1e9) as u64)),
            flag: None,
        }
    }

    /// Also stops once `flag` is set.
    pub fn with_flag(mut self, flag: Arc<AtomicBool>) -> Self {
        self.flag = Some(flag);
        self
    }

    pub fn should_stop(&self) -> bool {
        stop_requested()
            || self.stop_at_ns.is_some_and(|t| monotonic_ns() >= t)
            || self
                .flag
                .as_ref()
                .is_some_and(|f| f.load(Ordering::Relaxed))
    }
}

/// Receives every queued sample of `sub`, handing `f` each one where it lies (the loaned
/// sample in shared memory) with its receive time, and releasing the loan right after. A
/// receive error ends the drain (the next wake-up tries again) and is counted in `errors`, so
/// a failing connection shows in the health report instead of looking like silence. Returns
/// the number of samples received.
pub(crate) fn receive_all<T: shm_types::Message>(
    sub: &shm_types::Subscriber<T>,
    errors: &mut u64,
    mut f: impl FnMut(&T, u64),
) -> u64 {
    let mut n = 0;
    loop {
        match sub.receive() {
            Ok(Some(sample)) => {
                let t_recv = monotonic_ns();
                f(&sample, t_recv);
                n += 1;
            }
            Ok(None) => return n,
            Err(_) => {
                *errors += 1;
                return n;
            }
        }
    }
}

/// Maps an iceoryx2 WaitSet result to "keep going?": a termination signal seen by the WaitSet is
/// latched so every other part of the process sees it too.
pub(crate) fn waitset_continues(
    r: Result<iceoryx2::waitset::WaitSetRunResult, iceoryx2::waitset::WaitSetRunError>,
    what: &str,
) -> Result<bool, String> {
    use iceoryx2::waitset::WaitSetRunResult;
    match r {
        Ok(WaitSetRunResult::TerminationRequest) | Ok(WaitSetRunResult::Interrupt) => {
            shm_types::clock::request_stop();
            Ok(false)
        }
        Ok(_) => Ok(true),
        Err(e) => Err(format!("{what}: waiting on the WaitSet failed: {e:?}")),
    }
}
