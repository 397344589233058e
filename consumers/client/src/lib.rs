//! # agriloc-client — the fused pose for a guidance stack
//!
//! ```no_run
//! use std::time::Duration;
//! let mut client = agriloc_client::PoseClient::open("agriloc")?;
//! loop {
//!     match client.wait_pose(Duration::from_millis(100))? {
//!         Some(p) if p.is_valid() => {
//!             // p.pose lies in shared memory: steer on p.pose.x_m, p.pose.heading_rad, ...
//!             let _ = (p.pose.x_m, p.age_ns);
//!         }
//!         Some(_) => { /* fusion cannot vouch for this pose: do not steer on it */ }
//!         None => { /* no new pose within 100 ms: fusion stopped? */ }
//!     }
//! }
//! # Ok::<(), agriloc_client::ClientError>(())
//! ```
//!
//! * [`PoseClient::latest_pose`] — the newest pose, **zero copy** (a reference into the
//!   publisher's shared memory, held until the next call), with its age and flags;
//! * [`PoseClient::wait_pose`] — blocks (in epoll, on fusion's notification) until a pose newer
//!   than the one held arrives, or the timeout;
//! * [`PoseClient::is_stale`] — no pose, or the newest is older than a bound.
//!
//! The service is opened through `shm_types::Ipc` with the pipeline's own QoS, so a client can
//! never connect with settings that differ from what fusion publishes with.

use core::fmt;
use core::time::Duration;

use shm_types::clock::monotonic_ns;
use shm_types::poller::Poller;
use shm_types::service::{POSE, Received};
use shm_types::{FusedPose, FusionStatus, Ipc, IpcError, LinkEvent, Namespace, Role, Subscriber};

pub use shm_types::{FusedPose as Pose, FusionStatus as Status};

/// What can go wrong when opening or reading the pose service.
#[derive(Debug)]
pub enum ClientError {
    /// The namespace is not a valid service-name prefix.
    Namespace(String),
    /// Opening or reading the iceoryx2 services failed.
    Ipc(IpcError),
    /// The epoll set the client waits in.
    Wait(std::io::Error),
}

impl fmt::Display for ClientError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Namespace(e) => write!(f, "namespace: {e}"),
            Self::Ipc(e) => write!(f, "{e}"),
            Self::Wait(e) => write!(f, "waiting for a pose: {e}"),
        }
    }
}

impl std::error::Error for ClientError {}

impl From<IpcError> for ClientError {
    fn from(e: IpcError) -> Self {
        Self::Ipc(e)
    }
}

/// The newest pose, where it lies in shared memory, with what a controller must know about it.
#[derive(Debug, Clone, Copy)]
pub struct PoseView<'a> {
    /// The pose itself (no copy: it points into fusion's shared-memory segment).
    pub pose: &'a FusedPose,
    /// Now − the time the pose refers to (`header.t_meas_ns`, the trigger's measurement time).
    pub age_ns: u64,
    /// Now − when fusion published it.
    pub since_publish_ns: u64,
    /// Poses this client received so far (a jump in `pose.header.seq` beyond 1 is a gap; the
    /// client keeps only the newest).
    pub received: u64,
}

impl PoseView<'_> {
    /// Fusion vouches for the pose: flagged valid (initialised, covariance healthy, aiding
    /// within its timeouts) *and* `INTEGRITY_OK` (its error is within [`Self::hpl_m`] except with
    /// probability `pose.integrity_risk`). Steer only on a valid pose.
    pub fn is_valid(&self) -> bool {
        self.pose.integrity_ok()
            && self.pose.x_m.is_finite()
            && self.pose.y_m.is_finite()
            && self.pose.heading_rad.is_finite()
    }
    /// No absolute position fused within its timeout: the pose is dead-reckoned.
    pub fn is_dead_reckoning(&self) -> bool {
        self.pose.status.flags & FusionStatus::MODE_DEAD_RECKONING != 0
    }
    /// All of fusion's status and integrity flags (`FusionStatus::CONTRIB_*`, `MODE_*`,
    /// `INTEGRITY_*`).
    pub fn flags(&self) -> u32 {
        self.pose.status.flags
    }
    /// Horizontal protection level (m), meaningful on a valid pose.
    pub fn hpl_m(&self) -> f64 {
        self.pose.hpl_m
    }
    /// 1-σ horizontal position uncertainty (m).
    pub fn sigma_xy_m(&self) -> f64 {
        self.pose.sigma_xy_m()
    }
}

/// A reader of `<ns>/fusion/pose`.
pub struct PoseClient {
    sub: Subscriber<FusedPose>,
    poller: Poller<1>,
    latest: Option<Received<FusedPose>>,
    received: u64,
    // Dropped last: the ports above live on its node.
    _ipc: Ipc,
}

impl PoseClient {
    /// Connects to the pose service of the pipeline running in namespace `ns` (`agriloc` by
    /// default in the pipeline). Works before fusion starts: poses arrive once it publishes.
    pub fn open(ns: &str) -> Result<Self, ClientError> {
        let ns = Namespace::new(ns).map_err(ClientError::Namespace)?;
        let ipc = Ipc::open(&ns, Role::Guidance)?;
        // Queue of one: only the newest pose matters to a controller (safe overflow replaces
        // the older one); history 1 gives the last pose at once on connect.
        let sub = ipc.subscriber(&POSE, 1)?;
        let poller = Poller::<1>::new().map_err(ClientError::Wait)?;
        poller.add(sub.listener(), 0).map_err(ClientError::Wait)?;
        Ok(Self {
            sub,
            poller,
            latest: None,
            received: 0,
            _ipc: ipc,
        })
    }

    /// Takes every queued pose, keeps the newest; true if a new one came.
    fn take_newest(&mut self) -> Result<bool, ClientError> {
        let mut got = false;
        while let Some(s) = self.sub.receive()? {
            self.received += 1;
            // The previous loan goes back to the publisher here.
            self.latest = Some(s);
            got = true;
        }
        let mut publisher_up = false;
        self.sub
            .drain_events(|ev| publisher_up |= ev == LinkEvent::PublisherUp);
        if publisher_up {
            // A restarted fusion: connect at once rather than on the next send.
            self.sub.update_connections();
        }
        Ok(got)
    }

    fn view(&self) -> Option<PoseView<'_>> {
        let pose: &FusedPose = self.latest.as_ref()?;
        let now = monotonic_ns();
        Some(PoseView {
            pose,
            age_ns: now.saturating_sub(pose.header.t_meas_ns),
            since_publish_ns: now.saturating_sub(pose.header.t_pub_ns),
            received: self.received,
        })
    }

    /// The newest pose (received now, or the one held from before), or `None` if no pose has
    /// arrived yet. Never blocks.
    pub fn latest_pose(&mut self) -> Result<Option<PoseView<'_>>, ClientError> {
        self.take_newest()?;
        Ok(self.view())
    }

    /// Waits up to `timeout` for a pose newer than the one held; `None` on timeout.
    pub fn wait_pose(&mut self, timeout: Duration) -> Result<Option<PoseView<'_>>, ClientError> {
        let deadline = monotonic_ns().saturating_add(timeout.as_nanos() as u64);
        loop {
            if self.take_newest()? {
                return Ok(self.view());
            }
            let now = monotonic_ns();
            if now >= deadline {
                return Ok(None);
            }
            // epoll's timeout is in ms: round up so a short timeout still waits.
            let ms = (deadline - now).div_ceil(1_000_000).min(i32::MAX as u64) as i32;
            let _ = self.poller.wait(ms).count();
        }
    }

    /// True when no pose arrived yet or the newest refers to a time older than `max_age`.
    pub fn is_stale(&self, max_age: Duration) -> bool {
        self.view()
            .is_none_or(|v| v.age_ns > max_age.as_nanos() as u64)
    }
}
