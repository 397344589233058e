//! Fusion warm start across process restarts: the published state ([`FusionState`] on
//! `fusion/state`), the keeper that holds it while no fusion runs (`fusion/state_kept`), and the
//! start-up decision (resume, or start cold and say why).
//!
//! iceoryx2 hands a service's history to a new subscriber from the *publisher's* side, so the
//! state of a fusion that was killed is gone with it. The [`StateKeeper`] (a thread of the
//! supervisor, which outlives its children) republishes the newest state on `fusion/state_kept`
//! and keeps connecting late subscribers; a restarted fusion reads it there.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

use agriloc_fusion::{FusionConfig, WarmState};
use shm_types::clock::monotonic_ns;
use shm_types::service::{FUSION_STATE, FUSION_STATE_KEPT};
use shm_types::{Backend, FusionState, Ipc, Message, Namespace, Role};

/// A state older than this is not resumed from: predicting 10 s without any input is no
/// estimate (and the core restarts after 60 s without input anyway).
pub const MAX_STATE_AGE_NS: u64 = 10_000_000_000;
/// How long a starting fusion waits for the kept state when a keeper is running.
const KEPT_STATE_WAIT_NS: u64 = 300_000_000;
/// Period of the state publication (20 Hz).
pub const STATE_PERIOD_NS: u64 = 50_000_000;

/// FNV-1a of the configuration's debug form: equal configurations give equal hashes.
pub fn config_hash(config: &FusionConfig) -> u64 {
    let text = format!("{config:?}");
    text.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

fn ns_i64(t: u64) -> i64 {
    if t == 0 {
        i64::MIN
    } else {
        i64::try_from(t).unwrap_or(i64::MAX)
    }
}

fn ns_u64(t: i64) -> u64 {
    u64::try_from(t).unwrap_or(0)
}

/// The core's state from a published one (`None` if it holds no initialised state).
pub fn warm_state_of(s: &FusionState) -> Option<WarmState> {
    (s.flags & FusionState::STATE_INITIALISED != 0).then(|| WarmState {
        x: s.x,
        p: s.p,
        t_state_ns: ns_i64(s.header.t_meas_ns),
        t_consumed_ns: ns_i64(s.t_consumed_ns),
        t_last_abs_fix_ns: ns_i64(s.t_last_abs_fix_ns),
        yaw_observed: s.flags & FusionState::STATE_YAW_OBSERVED != 0,
        heading_unknown: s.flags & FusionState::STATE_HEADING_UNKNOWN != 0,
        dr_dist_m: s.dr_dist_m,
        t_dr_ns: ns_i64(s.t_dr_ns),
        unresolved_m: s.unresolved_m,
        t_unresolved_ns: ns_i64(s.t_unresolved_ns),
    })
}

/// Writes the core's state into `out` (leaves the bookkeeping fields alone).
pub fn fill_state(out: &mut FusionState, w: Option<&WarmState>) {
    match w {
        Some(w) => {
            out.header.t_meas_ns = ns_u64(w.t_state_ns);
            out.x = w.x;
            out.p = w.p;
            out.t_consumed_ns = ns_u64(w.t_consumed_ns);
            out.t_last_abs_fix_ns = ns_u64(w.t_last_abs_fix_ns);
            out.dr_dist_m = w.dr_dist_m;
            out.t_dr_ns = ns_u64(w.t_dr_ns);
            out.unresolved_m = w.unresolved_m;
            out.t_unresolved_ns = ns_u64(w.t_unresolved_ns);
            out.flags &= !(FusionState::STATE_YAW_OBSERVED | FusionState::STATE_HEADING_UNKNOWN);
            out.flags |= FusionState::STATE_INITIALISED;
            if w.yaw_observed {
                out.flags |= FusionState::STATE_YAW_OBSERVED;
            }
            if w.heading_unknown {
                out.flags |= FusionState::STATE_HEADING_UNKNOWN;
            }
        }
        None => {
            out.flags &= !(FusionState::STATE_INITIALISED
                | FusionState::STATE_YAW_OBSERVED
                | FusionState::STATE_HEADING_UNKNOWN)
        }
    }
}

/// What a starting fusion does.
#[derive(Debug, Clone)]
pub struct StartDecision {
    /// The state to resume from (a warm start), else a cold start.
    pub resume: Option<(FusionState, WarmState)>,
    /// 0 for the first fusion, the predecessor's generation + 1 after.
    pub generation: u32,
    /// Said in health: "warm start from …" or "cold start: why".
    pub reason: String,
}

/// Reads the kept state (waiting briefly if a keeper runs) and decides.
pub fn decide_start(ipc: &Ipc, config: &FusionConfig) -> StartDecision {
    let cold = |generation, reason: String| StartDecision {
        resume: None,
        generation,
        reason,
    };
    // A keeper of another build holds another message type (size, name): iceoryx2 refuses to
    // open the service, and the state is not used.
    let sub = match ipc.subscriber(&FUSION_STATE_KEPT, 1) {
        Ok(s) => s,
        Err(e) => {
            return cold(
                0,
                format!("cold start: the kept state cannot be read (another layout?): {e}"),
            );
        }
    };
    if sub.publishers() == 0 {
        return cold(0, "cold start: no kept state (no keeper running)".into());
    }
    let deadline = monotonic_ns() + KEPT_STATE_WAIT_NS;
    let kept = loop {
        let mut newest = None;
        while let Ok(Some(s)) = sub.receive() {
            newest = Some(*s);
        }
        if newest.is_some() || monotonic_ns() >= deadline {
            break newest;
        }
        std::thread::sleep(core::time::Duration::from_millis(5));
        sub.update_connections();
    };
    let Some(kept) = kept else {
        return cold(0, "cold start: no fusion state published yet".into());
    };
    judge(&kept, config_hash(config), monotonic_ns())
}

/// Resume from `kept` at monotonic time `now_ns`, or start cold and say why: a state of
/// another layout version, another configuration (`config_hash`), not initialised, or older
/// than [`MAX_STATE_AGE_NS`] is refused.
pub fn judge(kept: &FusionState, config_hash: u64, now_ns: u64) -> StartDecision {
    let cold = |generation, reason: String| StartDecision {
        resume: None,
        generation,
        reason,
    };
    let kept = *kept;
    let generation = kept.generation.saturating_add(1);
    let age_ns = now_ns.saturating_sub(kept.header.t_meas_ns);
    if kept.layout_version != FusionState::LAYOUT_VERSION {
        return cold(
            generation,
            format!(
                "cold start: the kept state has layout version {} (this fusion reads {})",
                kept.layout_version,
                FusionState::LAYOUT_VERSION
            ),
        );
    }
    if kept.config_hash != config_hash {
        return cold(
            generation,
            "cold start: the kept state comes from another fusion configuration".into(),
        );
    }
    let Some(w) = warm_state_of(&kept) else {
        return cold(
            generation,
            "cold start: the predecessor was not initialised".into(),
        );
    };
    if age_ns > MAX_STATE_AGE_NS {
        return cold(
            generation,
            format!(
                "cold start: the kept state is {:.1} s old (max {:.0} s)",
                age_ns as f64 * 1e-9,
                MAX_STATE_AGE_NS as f64 * 1e-9
            ),
        );
    }
    StartDecision {
        resume: Some((kept, w)),
        generation,
        reason: format!(
            "warm start from fusion pid {} (state {:.2} s old)",
            kept.origin_pid,
            age_ns as f64 * 1e-9
        ),
    }
}

/// Republishes the newest `fusion/state` sample on `fusion/state_kept` from a thread that
/// outlives fusion. Stops (and joins) on drop. A supervisor resuming a run its predecessor left
/// (that keeper died with it) seeds it with the newest state of the run's log.
pub struct StateKeeper {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl StateKeeper {
    /// `seed`: the state to keep until fusion publishes one (its `origin_pid`/`origin_seq` name
    /// the fusion that published it, as for a republished state).
    pub fn spawn(ns: &Namespace, seed: Option<FusionState>) -> Result<Self, String> {
        let stop = Arc::new(AtomicBool::new(false));
        let (ns, stop2) = (ns.clone(), stop.clone());
        let (tx, rx) = std::sync::mpsc::channel::<Result<(), String>>();
        let thread = std::thread::Builder::new()
            .name("fusion-state-keeper".into())
            .spawn(move || {
                // iceoryx2 ports are !Send: the keeper opens its own node in its thread.
                let opened = (|| {
                    let ipc = Ipc::open(&ns, Role::Supervisor).map_err(|e| e.to_string())?;
                    let sub = ipc
                        .subscriber(&FUSION_STATE, 16)
                        .map_err(|e| e.to_string())?;
                    let publ = ipc
                        .publisher(&FUSION_STATE_KEPT, Backend::Derived)
                        .map_err(|e| e.to_string())?;
                    Ok::<_, String>((ipc, sub, publ))
                })();
                let (_ipc, sub, mut publ) = match opened {
                    Ok(mut v) => {
                        // Published before the keeper reports ready, so before any fusion of
                        // this supervisor starts: it is in the kept service's history.
                        if let Some(s) = seed {
                            let _ = v.2.publish(&s);
                        }
                        let _ = tx.send(Ok(()));
                        v
                    }
                    Err(e) => {
                        let _ = tx.send(Err(e));
                        return;
                    }
                };
                while !stop2.load(Ordering::Relaxed) {
                    let mut newest: Option<FusionState> = None;
                    while let Ok(Some(s)) = sub.receive() {
                        newest = Some(*s);
                    }
                    if let Some(mut s) = newest {
                        // The header is the keeper's once republished: keep the origin.
                        s.origin_pid = s.header.producer_pid;
                        s.origin_seq = s.header.seq;
                        let _ = publ.publish(&s);
                    }
                    // Hands the kept sample to a fusion that subscribed since.
                    publ.update_connections();
                    sub.update_connections();
                    std::thread::sleep(core::time::Duration::from_millis(10));
                }
            })
            .map_err(|e| format!("cannot start the fusion state keeper: {e}"))?;
        match rx.recv() {
            Ok(Ok(())) => Ok(Self {
                stop,
                thread: Some(thread),
            }),
            Ok(Err(e)) => {
                let _ = thread.join();
                Err(format!("fusion state keeper: {e}"))
            }
            Err(_) => Err("fusion state keeper: its thread ended".into()),
        }
    }
}

impl Drop for StateKeeper {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The fusion process's state publication: a start record on a warm start, then 20 Hz.
pub struct StatePublisher {
    publ: shm_types::Publisher<FusionState>,
    template: FusionState,
    last_ns: u64,
}

impl StatePublisher {
    pub fn new(
        ipc: &Ipc,
        config: &FusionConfig,
        start: &StartDecision,
    ) -> Result<Self, shm_types::IpcError> {
        let publ = ipc.publisher(&FUSION_STATE, Backend::Derived)?;
        let mut template = FusionState::zeroed();
        template.config_hash = config_hash(config);
        template.generation = start.generation;
        template.layout_version = FusionState::LAYOUT_VERSION;
        let mut s = Self {
            publ,
            template,
            last_ns: 0,
        };
        if let Some((kept, w)) = &start.resume {
            s.template.flags |= FusionState::STATE_WARM_STARTED;
            s.template.origin_pid = kept.origin_pid;
            s.template.origin_seq = kept.origin_seq;
            // The start record: exactly the state resumed from, before any step.
            let mut rec = s.template;
            rec.flags |= FusionState::STATE_START_RECORD;
            fill_state(&mut rec, Some(w));
            let _ = s.publ.publish(&rec);
        }
        Ok(s)
    }

    /// Publishes the state if its period has passed (no allocation of its own; iceoryx2's loan
    /// makes one, counted by the caller).
    pub fn maybe_publish(
        &mut self,
        now_ns: u64,
        state: Option<&WarmState>,
        first_input_ns: [u64; 4],
    ) -> bool {
        if now_ns.saturating_sub(self.last_ns) < STATE_PERIOD_NS {
            return false;
        }
        self.last_ns = now_ns;
        let mut s = self.template;
        s.first_input_ns = first_input_ns;
        fill_state(&mut s, state);
        self.publ.publish(&s).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kept(t_state_ns: u64) -> FusionState {
        let mut s = FusionState::zeroed();
        s.header.t_meas_ns = t_state_ns;
        s.t_consumed_ns = t_state_ns + 1_000;
        s.layout_version = FusionState::LAYOUT_VERSION;
        s.config_hash = 42;
        s.generation = 3;
        s.origin_pid = 77;
        for i in 0..9 {
            s.p[i * 9 + i] = 1e-3;
        }
        s.flags = FusionState::STATE_INITIALISED;
        s
    }

    #[test]
    fn a_fresh_state_of_this_configuration_is_resumed_as_the_next_generation() {
        let d = judge(&kept(1_000_000_000), 42, 3_000_000_000);
        assert!(d.resume.is_some(), "{}", d.reason);
        assert_eq!(d.generation, 4);
        assert!(
            d.reason.contains("pid 77") && d.reason.contains("2.00 s old"),
            "{}",
            d.reason
        );
    }

    #[test]
    fn a_state_too_old_from_another_configuration_or_layout_or_uninitialised_is_refused_saying_why()
    {
        let now = 1_000_000_000 + MAX_STATE_AGE_NS + 1;
        let d = judge(&kept(1_000_000_000), 42, now);
        assert!(
            d.resume.is_none() && d.reason.contains("s old (max 10 s)"),
            "{}",
            d.reason
        );
        assert_eq!(
            d.generation, 4,
            "a refused state still numbers the generation"
        );
        let d = judge(&kept(1_000_000_000), 43, 1_100_000_000);
        assert!(d.resume.is_none() && d.reason.contains("another fusion configuration"));
        let mut k = kept(1_000_000_000);
        k.layout_version = 2;
        let d = judge(&k, 42, 1_100_000_000);
        assert!(
            d.resume.is_none() && d.reason.contains("layout version 2"),
            "{}",
            d.reason
        );
        let mut k = kept(1_000_000_000);
        k.flags = 0;
        let d = judge(&k, 42, 1_100_000_000);
        assert!(
            d.resume.is_none() && d.reason.contains("not initialised"),
            "{}",
            d.reason
        );
    }

    #[test]
    fn the_published_state_round_trips() {
        let k = kept(5_000_000_000);
        let w = warm_state_of(&k).unwrap();
        let mut back = FusionState::zeroed();
        fill_state(&mut back, Some(&w));
        assert_eq!(warm_state_of(&back), Some(w));
        assert_eq!(
            config_hash(&FusionConfig::default()),
            config_hash(&FusionConfig::default())
        );
        let mut other = FusionConfig::default();
        other.horizon_ms += 1;
        assert_ne!(config_hash(&other), config_hash(&FusionConfig::default()));
    }
}
