//! Service names, QoS, and the one helper every process uses to open a service.
//!
//! Every service is a publish-subscribe service plus a companion *event* service of the same
//! name: a subscriber cannot sit in a WaitSet, its listener can. The publisher notifies
//! [`EV_SAMPLE`] after each send; iceoryx2 itself notifies when a publisher's notifier appears,
//! leaves cleanly, or is found dead ([`LinkEvent`]).
//!
//! QoS is set explicitly and identically by every process (iceoryx2 verifies a setting on open
//! only if it was set, and only as a minimum), so settings never diverge.

use core::fmt;
use core::marker::PhantomData;
use core::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::node::{NodeCreationFailure, NodeView};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher as IoxPublisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};

use crate::clock::monotonic_ns;
use crate::msg::{
    Backend, ControlRequest, ControlResponse, FlowSample, FusedPose, FusionState, GnssFix,
    GroundTruth, Health, MagSample, Message, WheelOdom,
};
use crate::names::{Namespace, Role};

type PubSubFactory<T> = publish_subscribe::PortFactory<ipc::Service, T, ()>;
type EventFactory = event::PortFactory<ipc::Service>;
type ControlFactory =
    request_response::PortFactory<ipc::Service, ControlRequest, (), ControlResponse, ()>;

/// Event ids on every companion event service.
pub const EV_SAMPLE: usize = 1;
pub const EV_PUBLISHER_UP: usize = 2;
pub const EV_PUBLISHER_DOWN: usize = 3;
pub const EV_PUBLISHER_DEAD: usize = 4;

/// Companion event services: notifiers, listeners beyond the stream's subscribers, highest id.
pub const EVENT_MAX_NOTIFIERS: usize = 4;
pub const EVENT_EXTRA_LISTENERS: usize = 4;
pub const EVENT_ID_MAX: usize = 8;

/// Attempts (20 ms apart) to open a service that another process is creating right now.
const OPEN_RETRIES: u32 = 100;

/// Quality of service of one service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Qos {
    /// Samples a late-joining subscriber receives at once (a restarted fusion or logger gets the
    /// last value immediately).
    pub history: usize,
    /// Largest per-subscriber queue a subscriber may request. Sized for the logger, which must be
    /// lossless across a scheduling hiccup: 1 s of the fastest stream.
    pub max_buffer: usize,
    pub max_borrowed: usize,
    /// 1 for every stream: the interlock that makes a swap explicit (a second live producer is
    /// refused instead of interleaving with the first).
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
}

/// Sensor streams, truth and pose: up to 250 Hz.
pub const STREAM_QOS: Qos = Qos {
    history: 1,
    max_buffer: 256,
    max_borrowed: 4,
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
};

/// Health reports: ~2 Hz, 4 KB each. History 16 (8 s): a restarted logger receives the
/// reports published while it was down (ordinary readers still ask for the newest one).
pub const HEALTH_QOS: Qos = Qos {
    history: 16,
    max_buffer: 16,
    max_borrowed: 2,
    max_publishers: 1,
    max_subscribers: 8,
    max_nodes: 16,
};

/// A typed service: path below the namespace plus QoS.
#[derive(Debug)]
pub struct ServiceSpec<T> {
    pub path: &'static str,
    pub qos: Qos,
    _t: PhantomData<fn() -> T>,
}

impl<T> Clone for ServiceSpec<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for ServiceSpec<T> {}

impl<T> ServiceSpec<T> {
    pub const fn new(path: &'static str, qos: Qos) -> Self {
        Self {
            path,
            qos,
            _t: PhantomData,
        }
    }
}

/// A stream keeping `history` samples (≥ 4 s at the rate of the simulated device and of the
/// real one's usual setting) for a restarted process: a warm-started fusion catches up on what
/// it missed while down instead of predicting blind across the gap, and a restarted logger
/// receives what was published while it was down and what its killed predecessor had not
/// flushed (it skips what the run's earlier segment holds). Ordinary subscribers still ask for
/// one sample ([`Ipc::subscriber`]); only fusion's warm start and the logger ask for it all.
const fn sensor_qos(history: usize) -> Qos {
    Qos {
        history,
        max_buffer: if history > STREAM_QOS.max_buffer {
            history
        } else {
            STREAM_QOS.max_buffer
        },
        ..STREAM_QOS
    }
}

/// 5 Hz: 12.8 s.
pub const GNSS: ServiceSpec<GnssFix> = ServiceSpec::new("sensor/gnss", sensor_qos(64));
/// 250 Hz: 4.1 s.
pub const FLOW: ServiceSpec<FlowSample> = ServiceSpec::new("sensor/flow", sensor_qos(1024));
/// 75 Hz: 6.8 s.
pub const MAG: ServiceSpec<MagSample> = ServiceSpec::new("sensor/mag", sensor_qos(512));
/// 10 Hz (Hall edges, ≤ 26 Hz at 2 m/s): ≥ 9.8 s.
pub const ODOM: ServiceSpec<WheelOdom> = ServiceSpec::new("sensor/odom", sensor_qos(256));
/// Up to 250 Hz (one pose per flow sample): 4.1 s.
pub const POSE: ServiceSpec<FusedPose> = ServiceSpec::new("fusion/pose", sensor_qos(1024));
/// 250 Hz: 4.1 s.
pub const TRUTH: ServiceSpec<GroundTruth> = ServiceSpec::new("sim/truth", sensor_qos(1024));
/// Fusion's delayed-horizon state at 20 Hz (logged: a replay restarts each fusion generation
/// from the state it resumed from): 6.4 s.
pub const FUSION_STATE: ServiceSpec<FusionState> =
    ServiceSpec::new("fusion/state", sensor_qos(128));
/// The newest [`FUSION_STATE`] sample, republished by a keeper that outlives fusion (a dead
/// publisher delivers no history in iceoryx2: the publisher hands history to new subscribers),
/// so that a restarted fusion finds its predecessor's state.
pub const FUSION_STATE_KEPT: ServiceSpec<FusionState> =
    ServiceSpec::new("fusion/state_kept", STREAM_QOS);

/// Path of the supervisor's request-response control service.
pub const CONTROL_PATH: &str = "control/supervisor";

/// `health/<role>`.
pub const fn health(role: Role) -> ServiceSpec<Health> {
    let path = match role {
        Role::Gnss => "health/gnss",
        Role::Flow => "health/flow",
        Role::Mag => "health/mag",
        Role::Odom => "health/odom",
        Role::Truth => "health/truth",
        Role::Fusion => "health/fusion",
        Role::Guidance => "health/guidance",
        Role::Logger => "health/logger",
        Role::Status => "health/status",
        Role::Supervisor => "health/supervisor",
    };
    ServiceSpec::new(path, HEALTH_QOS)
}

/// Everything that can go wrong when talking to shared memory, with a one-line explanation.
#[derive(Debug)]
pub enum IpcError {
    /// Another live process already publishes on this service.
    PublisherExists {
        service: String,
    },
    /// The service exists with another type layout or version (an old binary still running, or
    /// leftovers of a crashed creation).
    Incompatible {
        service: String,
        detail: String,
    },
    Node(String),
    Service {
        service: String,
        detail: String,
    },
    Port {
        service: String,
        detail: String,
    },
    Transfer {
        service: String,
        detail: String,
    },
}

impl fmt::Display for IpcError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::PublisherExists { service } => write!(
                f,
                "service '{service}' already has a live publisher: stop the other producer first (or use `agriloc swap`)"
            ),
            Self::Incompatible { service, detail } => write!(
                f,
                "service '{service}' exists with an incompatible layout ({detail}): is an older agriloc still running? \
                 `agriloc clean` removes leftovers of crashed processes"
            ),
            Self::Node(d) => write!(f, "cannot create the iceoryx2 node: {d}"),
            Self::Service { service, detail } => {
                write!(f, "cannot open service '{service}': {detail}")
            }
            Self::Port { service, detail } => {
                write!(f, "cannot create a port on '{service}': {detail}")
            }
            Self::Transfer { service, detail } => {
                write!(f, "transfer on '{service}' failed: {detail}")
            }
        }
    }
}

impl std::error::Error for IpcError {}

/// The iceoryx2 configuration every agriloc process uses: built in code (not looked up in the
/// working directory, so a process started from anywhere behaves the same), or read from the
/// TOML file `AGRILOC_IOX2_CONFIG` names.
///
/// It is also installed, once per process, as iceoryx2's *global* configuration: iceoryx2 0.10
/// falls back to the global one when it cleans up a dead node whose details file cannot be read
/// (`node/mod.rs`, `remove_stale_resources_impl`). Left alone, that lookup searches the working
/// directory and the user's and system's config paths, warns "No config file was loaded", and
/// may clean up under a different root path than the one agriloc uses.
pub fn iceoryx2_config() -> Result<Config, IpcError> {
    static CONFIG: std::sync::OnceLock<Result<Config, String>> = std::sync::OnceLock::new();
    CONFIG
        .get_or_init(setup_iceoryx2_config)
        .clone()
        .map_err(IpcError::Node)
}

fn setup_iceoryx2_config() -> Result<Config, String> {
    if let Ok(path) = std::env::var("AGRILOC_IOX2_CONFIG")
        && !path.is_empty()
    {
        let what = format!("AGRILOC_IOX2_CONFIG={path}");
        let fp = FilePath::new(path.as_bytes()).map_err(|e| format!("{what}: {e:?}"))?;
        if !std::path::Path::new(&path).is_file() {
            return Err(format!("{what}: no such file"));
        }
        let global =
            Config::setup_global_config_from_file(&fp).map_err(|e| format!("{what}: {e:?}"))?;
        return Ok(global.clone());
    }
    let config = Config::default();
    // The only way iceoryx2 0.10 offers to set its global configuration is from a file: write
    // this one to a file of our own, load it, remove it.
    match install_global(&config) {
        Ok(global) if *global == config => {}
        Ok(global) => {
            return Err(format!(
                "iceoryx2's global configuration (root {}) was set up before agriloc's (root {})",
                global.global.root_path(),
                config.global.root_path()
            ));
        }
        // Not fatal: only the dead-node fallback (and its warning) would use another config.
        Err(e) => eprintln!("agriloc: cannot install the iceoryx2 configuration globally: {e}"),
    }
    Ok(config)
}

fn install_global(config: &Config) -> Result<&'static Config, String> {
    let text = toml::to_string(config).map_err(|e| format!("serialising: {e}"))?;
    let path = std::env::temp_dir().join(format!("agriloc-iceoryx2-{}.toml", std::process::id()));
    std::fs::write(&path, text).map_err(|e| format!("{}: {e}", path.display()))?;
    let loaded = FilePath::new(path.as_os_str().as_encoded_bytes())
        .map_err(|e| format!("{}: {e:?}", path.display()))
        .and_then(|fp| {
            Config::setup_global_config_from_file(&fp)
                .map_err(|e| format!("{}: {e:?}", path.display()))
        });
    let _ = std::fs::remove_file(&path);
    loaded
}

/// What [`Ipc::clean_all_dead_nodes`] did.
#[derive(Debug, Default)]
pub struct CleanReport {
    /// Dead nodes whose resources were removed.
    pub removed: usize,
    /// Live nodes (left alone; this process's own node included).
    pub alive: usize,
    /// Nodes that are not alive but could not be removed.
    pub left: Vec<NodeLeft>,
}

/// A node [`Ipc::clean_all_dead_nodes`] could not remove.
#[derive(Debug)]
pub struct NodeLeft {
    /// iceoryx2's node id (the name of its directory under `<root>/nodes`).
    pub id: u128,
    /// `<ns>.<role>` if its details could be read.
    pub name: Option<String>,
    pub pid: Option<i32>,
    pub reason: String,
}

/// A dead node whose clean-up was interrupted after its details file went: iceoryx2 fails on
/// it for ever (`InternalError`). If all it still holds are tags of services that no longer
/// exist, nothing refers to it: its directory and monitor files are removed. Returns whether
/// it was.
fn remove_half_cleaned(config: &Config, id: u128) -> bool {
    let node_dir = config.global.node_dir().to_string();
    let service_dir = config.global.service_dir().to_string();
    let dir = std::path::Path::new(&node_dir).join(id.to_string());
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return false;
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        match name.strip_suffix("_tag") {
            // `<prefix><hash>.service_tag` names the service `<prefix><hash>.service`.
            Some(service) if name.ends_with(".service_tag") => {
                if std::path::Path::new(&service_dir).join(service).exists() {
                    return false;
                }
            }
            _ => return false, // a port tag or anything else: resources may remain
        }
    }
    if std::fs::remove_dir_all(&dir).is_err() {
        return false;
    }
    let monitor = format!("{}{id}.node_monitor", config.global.prefix);
    for suffix in ["", "_context", "_owner_lock"] {
        let _ = std::fs::remove_file(
            std::path::Path::new(&node_dir).join(format!("{monitor}{suffix}")),
        );
    }
    true
}

/// A node directory with no monitor is invisible to iceoryx2 (it lists nodes by their
/// monitors), so nothing ever removes it: the leftover of a process killed while creating or
/// dropping its node. One that holds only its details file (no service or port tags, so no
/// service refers to it) and is older than a node takes to create is removed; any other is
/// reported.
fn orphan_node_dirs(config: &Config, listed: &[u128], report: &mut CleanReport) {
    const MIN_AGE: Duration = Duration::from_secs(10);
    let dir = config.global.node_dir().to_string();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return;
    };
    for entry in entries.flatten() {
        let path = entry.path();
        let Some(id) = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.parse::<u128>().ok())
        else {
            continue; // monitor files, or not a node
        };
        if !path.is_dir() || listed.contains(&id) {
            continue;
        }
        let files: Vec<String> = std::fs::read_dir(&path)
            .map(|d| {
                d.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        let old_enough = entry
            .metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|age| age >= MIN_AGE);
        let only_details = files.iter().all(|f| f.ends_with(".details"));
        let orphan = |reason: String| NodeLeft {
            id,
            name: None,
            pid: None,
            reason,
        };
        if !old_enough {
            report.left.push(orphan(
                "no node monitor, but younger than 10 s (being created?): left alone".into(),
            ));
        } else if !only_details {
            report.left.push(orphan(format!(
                "no node monitor, and it still holds tags ({}): remove {} by hand once no \
                 process uses those services",
                files.join(", "),
                path.display()
            )));
        } else {
            match std::fs::remove_dir_all(&path) {
                Ok(()) => report.removed += 1,
                Err(e) => report.left.push(orphan(format!(
                    "no node monitor; removing {} failed: {e}",
                    path.display()
                ))),
            }
        }
    }
}

fn cleanup_reason(e: iceoryx2::node::NodeCleanupFailure) -> String {
    use iceoryx2::node::NodeCleanupFailure as F;
    match e {
        F::Interrupt => "interrupted by a signal".into(),
        F::InsufficientPermissions => "no permission to remove its resources".into(),
        F::VersionMismatch => "it was created by another iceoryx2 version".into(),
        F::AnotherInstanceIsCleaningUpTheNode => {
            "another process is cleaning it up right now".into()
        }
        F::ResourcesAlreadyCleanedUp => "already cleaned up by another process".into(),
        F::InternalError => "iceoryx2 internal error while removing its resources".into(),
    }
}

/// Sets iceoryx2's log level from `IOX2_LOG_LEVEL`, defaulting to warnings only.
pub fn init_iceoryx2_logging() {
    set_log_level_from_env_or(LogLevel::Warn);
}

/// One process's handle on the pipeline's shared memory: its node, namespace and role.
pub struct Ipc {
    node: Node<ipc::Service>,
    ns: Namespace,
    role: Role,
    pid: u32,
}

impl fmt::Debug for Ipc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Ipc")
            .field("ns", &self.ns)
            .field("role", &self.role)
            .finish()
    }
}

impl Ipc {
    /// Creates this process's node (named `<ns>.<role>`). Creating a node also removes the
    /// resources of dead nodes (a crashed producer), per iceoryx2's default configuration.
    pub fn open(ns: &Namespace, role: Role) -> Result<Self, IpcError> {
        init_iceoryx2_logging();
        let config = iceoryx2_config()?;
        let name = format!("{}.{}", ns.as_str(), role.name());
        let node_name: NodeName = name
            .as_str()
            .try_into()
            .map_err(|e| IpcError::Node(format!("node name {name:?}: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e: NodeCreationFailure| IpcError::Node(format!("{e:?}")))?;
        Ok(Self {
            node,
            ns: ns.clone(),
            role,
            pid: std::process::id(),
        })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }
    pub fn namespace(&self) -> &Namespace {
        &self.ns
    }
    pub fn role(&self) -> Role {
        self.role
    }

    /// Removes the resources of crashed processes; returns how many nodes were cleaned up.
    pub fn cleanup_dead_nodes(&self) -> usize {
        self.node.try_cleanup_dead_nodes().cleanups as usize
    }

    /// Visits every iceoryx2 node under this process's root path (every namespace): removes
    /// the resources of the dead ones, and reports each node it could not remove with the
    /// reason, so that nothing is left behind silently.
    pub fn clean_all_dead_nodes(&self) -> Result<CleanReport, IpcError> {
        let config = self.node.config();
        let mut states = Vec::new();
        Node::<ipc::Service>::list(config, |s| {
            states.push(s);
            CallbackProgression::Continue
        })
        .map_err(|e| IpcError::Node(format!("listing the nodes: {e:?}")))?;
        let mut report = CleanReport::default();
        let listed: Vec<u128> = states.iter().map(|s| s.node_id().value()).collect();
        for state in states {
            let id = *state.node_id();
            let pid = id.pid::<ipc::Service>().ok().map(|p| p.value());
            let left = |name: Option<&NodeName>, reason: String| NodeLeft {
                id: id.value(),
                name: name.map(|n| n.as_str().to_owned()),
                pid,
                reason,
            };
            match state {
                NodeState::Alive(_) => report.alive += 1,
                NodeState::Dead(view) => {
                    let name = view.details().as_ref().map(|d| d.name().clone());
                    let missing = view.details().is_none();
                    match view.blocking_remove_stale_resources(Duration::from_secs(1)) {
                        Ok(()) => report.removed += 1,
                        Err(_) if missing && remove_half_cleaned(config, id.value()) => {
                            report.removed += 1;
                        }
                        Err(e) => {
                            let mut reason = cleanup_reason(e);
                            if missing {
                                reason.push_str(&format!(
                                    " (its details file is missing and it holds tags of live \
                                     services or ports: see {}/{})",
                                    config.global.node_dir(),
                                    id.value()
                                ));
                            }
                            report.left.push(left(name.as_ref(), reason));
                        }
                    }
                }
                NodeState::Inaccessible(_) => report.left.push(left(
                    None,
                    "no permission to tell whether its process is alive (another user's?)".into(),
                )),
                NodeState::Undefined(_) => report.left.push(left(
                    None,
                    "its node files are incomplete or inconsistent (a process killed while \
                     creating or removing its node?); iceoryx2 cannot remove such a node"
                        .into(),
                )),
            }
        }
        orphan_node_dirs(config, &listed, &mut report);
        Ok(report)
    }

    fn service_name(&self, path: &str) -> Result<(String, ServiceName), IpcError> {
        let full = self.ns.service(path);
        let name: ServiceName = full.as_str().try_into().map_err(|e| IpcError::Service {
            service: full.clone(),
            detail: format!("{e:?}"),
        })?;
        Ok((full, name))
    }

    /// Runs `open` until it succeeds, retrying for up to 2 s when another process is creating the
    /// same service right now (`HangsInCreation`, `IsBeingCreatedByAnotherInstance`), and once
    /// after cleaning up dead nodes (leftovers of a crashed creator).
    fn retry_open<F, E: fmt::Debug>(
        &self,
        service: &str,
        open: impl Fn() -> Result<F, E>,
    ) -> Result<F, IpcError> {
        let mut attempt = 0;
        loop {
            match open() {
                Ok(f) => return Ok(f),
                Err(e) => {
                    let detail = format!("{e:?}");
                    let transient = detail.contains("HangsInCreation")
                        || detail.contains("BeingCreated")
                        || detail.contains("InternalFailure")
                        || detail.contains("ServiceInCorruptedState");
                    if attempt < OPEN_RETRIES && (transient || attempt == 0) {
                        attempt += 1;
                        self.cleanup_dead_nodes();
                        std::thread::sleep(Duration::from_millis(20));
                        continue;
                    }
                    let detail = format!("{detail} (after {attempt} retries)");
                    return Err(
                        if detail.contains("Incompatible") || detail.contains("VersionMismatch") {
                            IpcError::Incompatible {
                                service: service.to_owned(),
                                detail,
                            }
                        } else {
                            IpcError::Service {
                                service: service.to_owned(),
                                detail,
                            }
                        },
                    );
                }
            }
        }
    }

    fn open_pair<T: Message>(
        &self,
        spec: &ServiceSpec<T>,
    ) -> Result<(String, PubSubFactory<T>, EventFactory), IpcError> {
        let (full, name) = self.service_name(spec.path)?;
        let q = spec.qos;
        let open_ps = || {
            self.node
                .service_builder(&name)
                .publish_subscribe::<T>()
                .history_size(q.history)
                .subscriber_max_buffer_size(q.max_buffer)
                .subscriber_max_borrowed_samples(q.max_borrowed)
                .enable_safe_overflow(true)
                .max_publishers(q.max_publishers)
                .max_subscribers(q.max_subscribers)
                .max_nodes(q.max_nodes)
                .open_or_create()
        };
        let ps = self.retry_open(&full, open_ps)?;
        let open_ev = || {
            self.node
                .service_builder(&name)
                .event()
                .max_notifiers(EVENT_MAX_NOTIFIERS)
                .max_listeners(q.max_subscribers + EVENT_EXTRA_LISTENERS)
                .max_nodes(q.max_nodes)
                .event_id_max_value(EVENT_ID_MAX)
                .notifier_created_event(EventId::new(EV_PUBLISHER_UP))
                .notifier_dropped_event(EventId::new(EV_PUBLISHER_DOWN))
                .notifier_dead_event(EventId::new(EV_PUBLISHER_DEAD))
                .open_or_create()
        };
        let ev = self.retry_open(&full, open_ev)?;
        Ok((full, ps, ev))
    }

    /// The publisher of a stream. Fails with [`IpcError::PublisherExists`] while another live
    /// process publishes on it; a crashed predecessor is cleaned up and does not count.
    pub fn publisher<T: Message>(
        &self,
        spec: &ServiceSpec<T>,
        backend: Backend,
    ) -> Result<Publisher<T>, IpcError> {
        let (service, ps, ev) = self.open_pair(spec)?;
        let mut attempt = 0;
        let publisher = loop {
            match ps
                .publisher_builder()
                .max_loaned_samples(2)
                .backpressure_strategy(BackpressureStrategy::DiscardData)
                .create()
            {
                Ok(p) => break p,
                Err(PublisherCreateError::ExceedsMaxSupportedPublishers) if attempt < 20 => {
                    // A killed predecessor is only detected dead once its parent reaped it; give
                    // that a moment (bounded), cleaning up on every try.
                    attempt += 1;
                    self.node
                        .blocking_cleanup_dead_nodes(Duration::from_millis(50));
                    std::thread::sleep(Duration::from_millis(50));
                }
                Err(PublisherCreateError::ExceedsMaxSupportedPublishers) => {
                    return Err(IpcError::PublisherExists { service });
                }
                Err(e) => {
                    return Err(IpcError::Port {
                        service,
                        detail: format!("{e:?}"),
                    });
                }
            }
        };
        let notifier = ev
            .notifier_builder()
            .default_event_id(EventId::new(EV_SAMPLE))
            .create()
            .map_err(|e| IpcError::Port {
                service: service.clone(),
                detail: format!("notifier: {e:?}"),
            })?;
        // Connect to existing subscribers now so the first sample is not missed.
        let _ = publisher.update_connections();
        Ok(Publisher {
            service,
            publisher,
            notifier,
            next_seq: 0,
            pid: self.pid,
            backend: backend as u8,
            _ps: ps,
            _ev: ev,
        })
    }

    /// A subscriber with a queue of `buffer` samples (≤ the service's maximum) and its listener.
    pub fn subscriber<T: Message>(
        &self,
        spec: &ServiceSpec<T>,
        buffer: usize,
    ) -> Result<Subscriber<T>, IpcError> {
        self.subscriber_with_history(spec, buffer, 1)
    }

    /// A subscriber that receives up to `history` past samples on connecting (at most the
    /// service's history and its own buffer).
    pub fn subscriber_with_history<T: Message>(
        &self,
        spec: &ServiceSpec<T>,
        buffer: usize,
        history: usize,
    ) -> Result<Subscriber<T>, IpcError> {
        let (service, ps, ev) = self.open_pair(spec)?;
        let buffer = buffer.clamp(1, spec.qos.max_buffer);
        let history = history.min(spec.qos.history).min(buffer);
        let subscriber = ps
            .subscriber_builder()
            .buffer_size(buffer)
            .history_request(history)
            .create()
            .map_err(|e| IpcError::Port {
                service: service.clone(),
                detail: format!("{e:?}"),
            })?;
        let listener = ev.listener_builder().create().map_err(|e| IpcError::Port {
            service: service.clone(),
            detail: format!("listener: {e:?}"),
        })?;
        let _ = subscriber.update_connections();
        Ok(Subscriber {
            service,
            path: spec.path,
            subscriber,
            listener,
            link_errors: core::cell::Cell::new(0),
            _ps: ps,
            _ev: ev,
        })
    }

    fn control_factory(&self) -> Result<(String, ControlFactory), IpcError> {
        let (full, name) = self.service_name(CONTROL_PATH)?;
        let f = self
            .node
            .service_builder(&name)
            .request_response::<ControlRequest, ControlResponse>()
            .max_servers(1)
            .max_clients(4)
            .max_active_requests_per_client(1)
            .max_response_buffer_size(1)
            .max_nodes(8)
            .open_or_create()
            .map_err(|e| IpcError::Service {
                service: full.clone(),
                detail: format!("{e:?}"),
            })?;
        Ok((full, f))
    }

    /// The supervisor's side of the control channel.
    pub fn control_server(&self) -> Result<ControlServer, IpcError> {
        let (service, f) = self.control_factory()?;
        let server = f.server_builder().create().map_err(|e| {
            let detail = format!("{e:?}");
            if detail.contains("ExceedsMaxSupportedServers") {
                IpcError::PublisherExists {
                    service: service.clone(),
                }
            } else {
                IpcError::Port {
                    service: service.clone(),
                    detail,
                }
            }
        })?;
        Ok(ControlServer {
            service,
            server,
            _f: f,
        })
    }

    /// A client of the running supervisor (`agriloc swap`).
    pub fn control_client(&self) -> Result<ControlClient, IpcError> {
        let (service, f) = self.control_factory()?;
        let client = f.client_builder().create().map_err(|e| IpcError::Port {
            service: service.clone(),
            detail: format!("{e:?}"),
        })?;
        Ok(ControlClient {
            service,
            client,
            _f: f,
        })
    }
}

/// Publishes samples of one stream: fills the header (sequence, publish time, pid, backend,
/// source), writes the sample into a loaned shared-memory slot, sends it and notifies.
pub struct Publisher<T: Message> {
    service: String,
    publisher: IoxPublisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    next_seq: u64,
    pid: u32,
    backend: u8,
    _ps: publish_subscribe::PortFactory<ipc::Service, T, ()>,
    _ev: event::PortFactory<ipc::Service>,
}

/// What one send achieved.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sent {
    pub seq: u64,
    pub t_pub_ns: u64,
    /// Subscribers the sample reached.
    pub subscribers: usize,
}

impl<T: Message> Publisher<T> {
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Sequence number the next sample will carry.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Connects new subscribers and hands them the history (iceoryx2 delivers history from the
    /// publisher's side: a publisher that sends nothing new must call this for late joiners).
    pub fn update_connections(&self) {
        let _ = self.publisher.update_connections();
    }

    /// Publishes `msg`. Header fields `seq`, `t_pub_ns`, `producer_pid`, `backend` and `source`
    /// are overwritten; `t_meas_ns` is the caller's.
    pub fn publish(&mut self, msg: &T) -> Result<Sent, IpcError> {
        let sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| IpcError::Transfer {
                service: self.service.clone(),
                detail: format!("loan: {e:?}"),
            })?;
        let seq = self.next_seq;
        let mut value = *msg;
        let h = value.header_mut();
        h.seq = seq;
        h.producer_pid = self.pid;
        h.backend = self.backend;
        h.source = T::SOURCE as u8;
        let t_pub_ns = monotonic_ns();
        h.t_pub_ns = t_pub_ns;
        let sample = sample.write_payload(value);
        let subscribers = sample.send().map_err(|e| IpcError::Transfer {
            service: self.service.clone(),
            detail: format!("send: {e:?}"),
        })?;
        self.next_seq += 1;
        // A failed notify only delays a listener until its next wake-up; the sample is sent.
        let _ = self.notifier.notify();
        Ok(Sent {
            seq,
            t_pub_ns,
            subscribers,
        })
    }
}

/// What a listener reports about the stream's publisher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkEvent {
    Sample,
    PublisherUp,
    PublisherDown,
    PublisherDead,
    Other(usize),
}

/// Subscribes to one stream; samples are read in place in shared memory.
pub struct Subscriber<T: Message> {
    service: String,
    path: &'static str,
    subscriber: IoxSubscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    /// Failed listener drains and connection updates (see [`Subscriber::link_errors`]).
    link_errors: core::cell::Cell<u64>,
    _ps: publish_subscribe::PortFactory<ipc::Service, T, ()>,
    _ev: event::PortFactory<ipc::Service>,
}

/// A received sample: derefs to the payload, which stays in shared memory until dropped.
pub type Received<T> = Sample<ipc::Service, T, ()>;

impl<T: Message> Subscriber<T> {
    pub fn service(&self) -> &str {
        &self.service
    }
    /// Service path without the namespace (`sensor/gnss`).
    pub fn path(&self) -> &'static str {
        self.path
    }

    /// The next queued sample, borrowed from shared memory (zero copy).
    pub fn receive(&self) -> Result<Option<Received<T>>, IpcError> {
        self.subscriber.receive().map_err(|e| IpcError::Transfer {
            service: self.service.clone(),
            detail: format!("receive: {e:?}"),
        })
    }

    /// Whether a sample is queued (for a busy-polling reader: no syscall, no wake-up).
    pub fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }

    /// The listener to attach to a WaitSet.
    pub fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// Drains pending events without blocking (must be called after every wake-up, otherwise the
    /// WaitSet fires again at once).
    pub fn drain_events(&self, mut f: impl FnMut(LinkEvent)) {
        let r = self.listener.try_wait(|ev| {
            let id = ev.id.as_value();
            f(match id {
                EV_SAMPLE => LinkEvent::Sample,
                EV_PUBLISHER_UP => LinkEvent::PublisherUp,
                EV_PUBLISHER_DOWN => LinkEvent::PublisherDown,
                EV_PUBLISHER_DEAD => LinkEvent::PublisherDead,
                other => LinkEvent::Other(other),
            })
        });
        if r.is_err() {
            self.link_errors.set(self.link_errors.get() + 1);
        }
    }

    /// Listener drains and connection updates that failed so far (for the health report: the
    /// stream itself may still flow, but its publisher events could be missed).
    pub fn link_errors(&self) -> u64 {
        self.link_errors.get()
    }

    /// Re-reads the service's port list (picks up a restarted publisher at once).
    pub fn update_connections(&self) {
        if self.subscriber.update_connections().is_err() {
            self.link_errors.set(self.link_errors.get() + 1);
        }
    }

    /// Live publishers on the service right now.
    pub fn publishers(&self) -> usize {
        use iceoryx2::service::port_factory::PortFactory as _;
        self._ps.dynamic_config().number_of_publishers()
    }
}

/// The supervisor's side of `control/supervisor`.
pub struct ControlServer {
    service: String,
    server: iceoryx2::port::server::Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    _f: request_response::PortFactory<ipc::Service, ControlRequest, (), ControlResponse, ()>,
}

impl ControlServer {
    /// Answers every pending request with `handle`. Returns the number handled.
    pub fn poll(
        &self,
        mut handle: impl FnMut(&ControlRequest) -> ControlResponse,
    ) -> Result<usize, IpcError> {
        let mut n = 0;
        loop {
            let req = self.server.receive().map_err(|e| IpcError::Transfer {
                service: self.service.clone(),
                detail: format!("receive: {e:?}"),
            })?;
            let Some(active) = req else { return Ok(n) };
            let resp = handle(active.payload());
            if let Ok(slot) = active.loan_uninit() {
                let _ = slot.write_payload(resp).send();
            }
            n += 1;
        }
    }
}

/// A client of `control/supervisor`.
pub struct ControlClient {
    service: String,
    client: iceoryx2::port::client::Client<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    _f: request_response::PortFactory<ipc::Service, ControlRequest, (), ControlResponse, ()>,
}

impl ControlClient {
    /// Sends a request and waits up to `timeout` for the answer (polling every 5 ms: the
    /// request-response API has no blocking receive).
    pub fn request(
        &self,
        req: &ControlRequest,
        timeout: Duration,
    ) -> Result<ControlResponse, IpcError> {
        let pending = self
            .client
            .send_copy(*req)
            .map_err(|e| IpcError::Transfer {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })?;
        if pending.number_of_server_connections() == 0 {
            return Err(IpcError::Transfer {
                service: self.service.clone(),
                detail: "no supervisor is running in this namespace (start one with `agriloc demo` or `agriloc up`)".into(),
            });
        }
        let deadline = monotonic_ns() + timeout.as_nanos() as u64;
        loop {
            if let Some(resp) = pending.receive().map_err(|e| IpcError::Transfer {
                service: self.service.clone(),
                detail: format!("{e:?}"),
            })? {
                return Ok(*resp.payload());
            }
            if monotonic_ns() > deadline {
                return Err(IpcError::Transfer {
                    service: self.service.clone(),
                    detail: format!(
                        "the supervisor did not answer within {} s",
                        timeout.as_secs()
                    ),
                });
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}
