//! # shm-types — what crosses agriloc's shared memory
//!
//! This crate is the single source of type identity for the pipeline:
//!
//! * every sample type ([`GnssFix`], [`FlowSample`], [`MagSample`], [`WheelOdom`], [`FusedPose`],
//!   [`GroundTruth`], [`Health`]) is `#[repr(C)]`, `ZeroCopySend`, has a pinned, versioned
//!   iceoryx2 type name (`agriloc::GnssFix/v1`) and is proven free of padding at compile time
//!   (`PlainOldDataWithoutPadding`), so the logger may copy its bytes verbatim;
//! * every sample starts with the same [`SampleHeader`] (sequence number, measurement and publish
//!   time on CLOCK_MONOTONIC, producer pid, backend);
//! * service names and QoS live in [`service`], and [`Ipc`] is the one way every process opens a
//!   service (publish-subscribe plus its companion event service), so QoS never diverges;
//! * [`clock`] holds the CLOCK_MONOTONIC helpers (absolute sleeps, timerfd) every process uses,
//!   and [`latency`] the histogram → percentile summary every process reports identically;
//! * [`segment`] names the segments every file writer creates instead of touching a file that
//!   exists.

pub mod alloc;
pub mod clock;
pub mod health;
pub mod latency;
pub mod msg;
pub mod names;
pub mod poller;
pub mod segment;
pub mod service;
pub mod stream;
pub mod tuning;

pub use health::HealthReporter;
pub use msg::*;
pub use names::{Namespace, Role, Source};
pub use service::{
    ControlClient, ControlServer, Ipc, IpcError, LinkEvent, Publisher, ServiceSpec, Subscriber,
};
pub use stream::{SeqEvent, SeqTracker};

/// Re-exported so that dependants name the same iceoryx2 version.
pub use iceoryx2;
