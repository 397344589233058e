//! What the supervisor watches besides health reports: every data stream's liveness and time
//! gaps, and the pose outages (time without a valid pose), each with its cause.
//!
//! The supervisor owns no data path: it only reads the streams (zero copy, one small queue per
//! stream) to notice a producer that still reports health but publishes nothing, and to state in
//! the summary how long each stream went silent, not only how many sequence numbers it skipped.

use serde_json::{Value, json};
use shm_types::msg::FusionStatus;
use shm_types::service::{self, ServiceSpec};
use shm_types::{FusedPose, Ipc, IpcError, Message, Role, SeqTracker, Subscriber};

/// A time gap is a pause longer than this many nominal periods.
pub const GAP_PERIODS: u64 = 3;
/// Intervals used to estimate a stream's nominal period (their median).
const PERIOD_SAMPLES: usize = 63;

/// Time gaps and sequence gaps of one stream, from the samples' publish times.
#[derive(Debug, Clone)]
pub struct StreamGaps {
    pub name: &'static str,
    /// Samples of this stream may legitimately pause (odometer edges: none while standing).
    pub event_driven: bool,
    pub seq: SeqTracker,
    pub last_pub_ns: u64,
    pub last_recv_ns: u64,
    pub last_pid: u32,
    pub max_gap_ns: u64,
    /// Pauses longer than [`GAP_PERIODS`] nominal periods.
    pub time_gaps: u64,
    intervals: [u64; PERIOD_SAMPLES],
    n_intervals: usize,
    period_ns: Option<u64>,
}

impl StreamGaps {
    pub fn new(name: &'static str, event_driven: bool) -> Self {
        Self {
            name,
            event_driven,
            seq: SeqTracker::default(),
            last_pub_ns: 0,
            last_recv_ns: 0,
            last_pid: 0,
            max_gap_ns: 0,
            time_gaps: 0,
            intervals: [0; PERIOD_SAMPLES],
            n_intervals: 0,
            period_ns: None,
        }
    }

    /// The nominal period: the median of the first intervals (robust to the gaps themselves).
    pub fn period_ns(&self) -> Option<u64> {
        self.period_ns
    }

    /// Accounts for one sample published at `t_pub_ns` and received at `t_recv_ns`; returns
    /// the pause before it (0 for the first sample).
    pub fn observe(&mut self, h: &shm_types::msg::SampleHeader, t_recv_ns: u64) -> u64 {
        self.seq.observe(h);
        let gap = if self.last_pub_ns > 0 {
            h.t_pub_ns.saturating_sub(self.last_pub_ns)
        } else {
            0
        };
        if self.last_pub_ns > 0 {
            if self.period_ns.is_none() && gap > 0 {
                self.intervals[self.n_intervals] = gap;
                self.n_intervals += 1;
                if self.n_intervals == PERIOD_SAMPLES {
                    let mut v = self.intervals;
                    v.sort_unstable();
                    self.period_ns = Some(v[PERIOD_SAMPLES / 2].max(1));
                }
            }
            self.max_gap_ns = self.max_gap_ns.max(gap);
            if !self.event_driven
                && let Some(p) = self.period_ns
                && gap > GAP_PERIODS * p
            {
                self.time_gaps += 1;
            }
        }
        self.last_pub_ns = self.last_pub_ns.max(h.t_pub_ns);
        self.last_recv_ns = t_recv_ns;
        self.last_pid = h.producer_pid;
        gap
    }

    pub fn json(&self) -> Value {
        json!({
            "samples": self.seq.samples,
            "seq_gaps": self.seq.gaps,
            "time_gaps": if self.event_driven { Value::Null } else { json!(self.time_gaps) },
            "max_gap_ms": self.max_gap_ns as f64 * 1e-6,
            "period_ms": self.period_ns.map(|p| p as f64 * 1e-6),
            "publishers_seen": self.seq.publishers_seen,
        })
    }
}

/// A stretch without a valid pose after the first one.
#[derive(Debug, Clone, PartialEq)]
pub struct Outage {
    /// Publish time of the last valid pose before it (CLOCK_MONOTONIC ns).
    pub from_ns: u64,
    /// Publish time of the first valid pose after it (or when the run ended).
    pub to_ns: u64,
    /// False when the run ended before a valid pose came back.
    pub closed: bool,
}

impl Outage {
    pub fn ms(&self) -> f64 {
        self.to_ns.saturating_sub(self.from_ns) as f64 * 1e-6
    }
}

/// The pose stream's outages: pauses between valid poses longer than [`GAP_PERIODS`] periods
/// (or than `min_ns`, whichever is longer).
#[derive(Debug, Clone, Default)]
pub struct PoseOutages {
    pub last_valid_ns: u64,
    pub outages: Vec<Outage>,
    /// Outages beyond the kept list (it keeps the first [`MAX_OUTAGES`]).
    pub more: u64,
    pub longest_ns: u64,
}

pub const MAX_OUTAGES: usize = 200;

impl PoseOutages {
    pub fn observe(&mut self, valid: bool, t_pub_ns: u64, threshold_ns: u64) {
        if !valid {
            return;
        }
        if self.last_valid_ns > 0 && t_pub_ns > self.last_valid_ns + threshold_ns {
            self.push(Outage {
                from_ns: self.last_valid_ns,
                to_ns: t_pub_ns,
                closed: true,
            });
        }
        self.last_valid_ns = self.last_valid_ns.max(t_pub_ns);
    }

    /// At the end of the run: a pose outage still open is listed too.
    pub fn close(&mut self, now_ns: u64, threshold_ns: u64) {
        if self.last_valid_ns > 0 && now_ns > self.last_valid_ns + threshold_ns {
            self.push(Outage {
                from_ns: self.last_valid_ns,
                to_ns: now_ns,
                closed: false,
            });
            self.last_valid_ns = now_ns;
        }
    }

    fn push(&mut self, o: Outage) {
        self.longest_ns = self.longest_ns.max(o.to_ns - o.from_ns);
        if self.outages.len() < MAX_OUTAGES {
            self.outages.push(o);
        } else {
            self.more += 1;
        }
    }
}

/// True when fusion vouches for this pose.
pub fn pose_valid(p: &FusedPose) -> bool {
    p.status.flags & FusionStatus::MODE_OUTPUT_VALID != 0
}

/// Subscriptions to every data stream of the pipeline.
pub struct StreamWatch {
    gnss: Subscriber<shm_types::GnssFix>,
    flow: Subscriber<shm_types::FlowSample>,
    mag: Subscriber<shm_types::MagSample>,
    odom: Subscriber<shm_types::WheelOdom>,
    pose: Subscriber<FusedPose>,
    truth: Subscriber<shm_types::GroundTruth>,
    /// In the order gnss, flow, mag, odom, pose, truth.
    pub streams: [StreamGaps; 6],
    pub pose_outages: PoseOutages,
    pub receive_errors: u64,
}

const STREAM_ROLES: [Role; 6] = [
    Role::Gnss,
    Role::Flow,
    Role::Mag,
    Role::Odom,
    Role::Fusion,
    Role::Truth,
];

fn sub<T: Message>(ipc: &Ipc, spec: &ServiceSpec<T>) -> Result<Subscriber<T>, IpcError> {
    ipc.subscriber(spec, spec.qos.max_buffer)
}

impl StreamWatch {
    pub fn new(ipc: &Ipc) -> Result<Self, IpcError> {
        Ok(Self {
            gnss: sub(ipc, &service::GNSS)?,
            flow: sub(ipc, &service::FLOW)?,
            mag: sub(ipc, &service::MAG)?,
            odom: sub(ipc, &service::ODOM)?,
            pose: sub(ipc, &service::POSE)?,
            truth: sub(ipc, &service::TRUTH)?,
            streams: [
                StreamGaps::new(service::GNSS.path, false),
                StreamGaps::new(service::FLOW.path, false),
                StreamGaps::new(service::MAG.path, false),
                StreamGaps::new(service::ODOM.path, true),
                StreamGaps::new(service::POSE.path, false),
                StreamGaps::new(service::TRUTH.path, false),
            ],
            pose_outages: PoseOutages::default(),
            receive_errors: 0,
        })
    }

    /// The pose outage threshold: [`GAP_PERIODS`] pose periods (4 ms until the period is known).
    pub fn outage_threshold_ns(&self) -> u64 {
        GAP_PERIODS * self.streams[4].period_ns().unwrap_or(4_000_000)
    }

    /// Takes every queued sample of every stream.
    pub fn poll(&mut self, now_ns: u64) {
        fn take<T: Message>(
            s: &Subscriber<T>,
            g: &mut StreamGaps,
            errors: &mut u64,
            now: u64,
            mut f: impl FnMut(&T),
        ) {
            s.drain_events(|_| {});
            loop {
                match s.receive() {
                    Ok(Some(x)) => {
                        g.observe(Message::header(&*x), now);
                        f(&x);
                    }
                    Ok(None) => break,
                    Err(_) => {
                        *errors += 1;
                        break;
                    }
                }
            }
        }
        let [g_gnss, g_flow, g_mag, g_odom, g_pose, g_truth] = &mut self.streams;
        let e = &mut self.receive_errors;
        take(&self.gnss, g_gnss, e, now_ns, |_| {});
        take(&self.flow, g_flow, e, now_ns, |_| {});
        take(&self.mag, g_mag, e, now_ns, |_| {});
        take(&self.odom, g_odom, e, now_ns, |_| {});
        take(&self.truth, g_truth, e, now_ns, |_| {});
        let threshold = GAP_PERIODS * g_pose.period_ns().unwrap_or(4_000_000);
        let outages = &mut self.pose_outages;
        take(&self.pose, g_pose, e, now_ns, |p| {
            outages.observe(pose_valid(p), p.header.t_pub_ns, threshold)
        });
    }

    /// The stream a role publishes, if it publishes one.
    pub fn stream_of(&self, role: Role) -> Option<&StreamGaps> {
        STREAM_ROLES
            .iter()
            .position(|r| *r == role)
            .map(|i| &self.streams[i])
    }
}

/// What happened to a child, with its time, for the summary and for naming outage causes.
#[derive(Debug, Clone)]
pub struct Event {
    pub t_ns: u64,
    pub role: Option<Role>,
    pub kind: EventKind,
    pub text: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EventKind {
    Exit,
    Restart,
    Hang,
    Recovered,
    Swap,
    Info,
    /// This supervisor resumed an interrupted run (its predecessor died).
    Resume,
}

/// Sensor producers and the ground-truth producer.
pub fn is_producer(r: Role) -> bool {
    matches!(
        r,
        Role::Gnss | Role::Flow | Role::Mag | Role::Odom | Role::Truth
    )
}

/// The causes of an outage: the exits, restarts, hangs and swaps from shortly before it began
/// until it ended.
pub fn outage_cause(o: &Outage, events: &[Event]) -> String {
    const BEFORE_NS: u64 = 1_000_000_000;
    let mut causes: Vec<String> = Vec::new();
    for e in events {
        if e.t_ns + BEFORE_NS < o.from_ns || e.t_ns > o.to_ns {
            continue;
        }
        let Some(role) = e.role else { continue };
        let what = match (e.kind, role) {
            (EventKind::Hang, r) => format!("hang ({r})"),
            (EventKind::Exit | EventKind::Restart, Role::Fusion) => "fusion restart".into(),
            (EventKind::Exit | EventKind::Restart, r) if is_producer(r) => {
                format!("producer restart ({r})")
            }
            (EventKind::Exit | EventKind::Restart, r) => format!("{r} restart"),
            (EventKind::Swap, r) => format!("swap ({r})"),
            (EventKind::Resume, _) => "supervisor restart (run resumed)".into(),
            _ => continue,
        };
        if !causes.contains(&what) {
            causes.push(what);
        }
    }
    if causes.is_empty() {
        "no process event (a scheduling stall or the filter itself)".into()
    } else {
        causes.join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_types::msg::SampleHeader;

    fn h(pid: u32, seq: u64, t_pub_ns: u64) -> SampleHeader {
        SampleHeader {
            seq,
            t_pub_ns,
            producer_pid: pid,
            ..Default::default()
        }
    }

    #[test]
    fn time_gaps_and_max_gap_come_from_publish_times() {
        let mut g = StreamGaps::new("sensor/flow", false);
        let ms = 1_000_000;
        let mut t = 1_000 * ms;
        for k in 0..100 {
            g.observe(&h(1, k, t), t);
            t += 4 * ms;
        }
        assert_eq!(g.period_ns(), Some(4 * ms));
        // The producer is killed: 2 s of silence, then its restart (new pid, seq from 0).
        t += 2_000 * ms;
        for k in 0..10 {
            g.observe(&h(2, k, t), t);
            t += 4 * ms;
        }
        // A 13 ms hiccup is a time gap too (> 3 periods), a 12 ms one is not.
        g.observe(&h(2, 10, t + 8 * ms), t);
        t += 8 * ms;
        g.observe(&h(2, 11, t + 13 * ms), t);
        assert_eq!(g.time_gaps, 2);
        assert_eq!(g.seq.gaps, 0, "a restart is not a sequence gap");
        assert_eq!(g.max_gap_ns, 2_004 * ms);
        let j = g.json();
        assert_eq!(j["max_gap_ms"], 2004.0);
        assert_eq!(j["time_gaps"], 2);
        assert_eq!(j["publishers_seen"], 2);
    }

    #[test]
    fn pose_outages_are_pauses_between_valid_poses_with_their_cause() {
        let ms = 1_000_000;
        let mut o = PoseOutages::default();
        o.observe(false, 100 * ms, 12 * ms); // before the first valid pose: start-up
        o.observe(true, 1_000 * ms, 12 * ms);
        o.observe(true, 1_004 * ms, 12 * ms);
        o.observe(false, 1_008 * ms, 12 * ms); // invalid poses count as missing
        o.observe(true, 3_100 * ms, 12 * ms);
        o.observe(true, 3_104 * ms, 12 * ms);
        assert_eq!(o.outages.len(), 1);
        assert_eq!(o.outages[0].ms(), 2_096.0);
        o.observe(true, 5_000 * ms, 12 * ms);
        o.close(8_000 * ms, 12 * ms);
        assert_eq!(o.outages.len(), 3);
        assert!(!o.outages[2].closed);
        let events = [
            Event {
                t_ns: 900 * ms,
                role: Some(Role::Fusion),
                kind: EventKind::Exit,
                text: "fusion exited".into(),
            },
            Event {
                t_ns: 2_900 * ms,
                role: Some(Role::Fusion),
                kind: EventKind::Restart,
                text: "restarted fusion".into(),
            },
            Event {
                t_ns: 2_950 * ms,
                role: Some(Role::Gnss),
                kind: EventKind::Exit,
                text: "gnss exited".into(),
            },
        ];
        assert_eq!(
            outage_cause(&o.outages[0], &events),
            "fusion restart, producer restart (gnss)"
        );
        // 1.9 s without a valid pose, the restart and the gnss exit less than 1 s before it.
        assert_eq!(
            outage_cause(&o.outages[1], &events),
            "fusion restart, producer restart (gnss)"
        );
        assert!(outage_cause(&o.outages[2], &events).starts_with("no process event"));
    }
}
