//! Helpers of the in-process iceoryx2 tests: unique namespaces, a publisher that chooses its own
//! sequence numbers (to fake losses), and polling with a deadline.

#![allow(dead_code)]

use core::time::Duration;

use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use shm_types::clock::monotonic_ns;
use shm_types::service::{EV_SAMPLE, ServiceSpec};
use shm_types::{Ipc, Message, Namespace};

pub fn ns(tag: &str) -> Namespace {
    Namespace::new(&format!("t-{tag}-{}", std::process::id())).unwrap()
}

/// Generous: the machine is shared.
pub const DEADLINE: Duration = Duration::from_secs(20);

/// Polls `cond` until it holds or the deadline passes (a condition, not a sleep, synchronises).
pub fn eventually(what: &str, mut cond: impl FnMut() -> bool) {
    let end = monotonic_ns() + DEADLINE.as_nanos() as u64;
    while !cond() {
        assert!(monotonic_ns() < end, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// A publisher on an existing service that writes the header as given (the shm-types
/// publisher numbers samples itself, so it cannot skip sequence numbers).
pub struct RawPublisher<T: Message> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    _ps: publish_subscribe::PortFactory<ipc::Service, T, ()>,
    _ev: event::PortFactory<ipc::Service>,
}

impl<T: Message> RawPublisher<T> {
    /// Opens the service (created by the consumer under test) without restating its QoS.
    pub fn open(ipc: &Ipc, spec: &ServiceSpec<T>) -> Self {
        let full = ipc.namespace().service(spec.path);
        let name: ServiceName = full.as_str().try_into().unwrap();
        let ps = ipc
            .node()
            .service_builder(&name)
            .publish_subscribe::<T>()
            .open()
            .unwrap();
        let ev = ipc.node().service_builder(&name).event().open().unwrap();
        let publisher = ps.publisher_builder().create().unwrap();
        let notifier = ev
            .notifier_builder()
            .default_event_id(EventId::new(EV_SAMPLE))
            .create()
            .unwrap();
        use iceoryx2::port::update_connections::UpdateConnections;
        publisher.update_connections().unwrap();
        Self {
            publisher,
            notifier,
            _ps: ps,
            _ev: ev,
        }
    }

    pub fn send(&self, mut msg: T) -> T {
        msg.header_mut().t_pub_ns = monotonic_ns();
        msg.header_mut().producer_pid = std::process::id();
        msg.header_mut().source = T::SOURCE as u8;
        let s = self.publisher.loan_uninit().unwrap();
        s.write_payload(msg).send().unwrap();
        self.notifier.notify().unwrap();
        msg
    }
}

/// Addresses of the process's mappings of files in /dev/shm (iceoryx2's data segments).
pub fn shm_mappings() -> Vec<(usize, usize)> {
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
    maps.lines()
        .filter(|l| l.contains("/dev/shm/"))
        .filter_map(|l| {
            let range = l.split_whitespace().next()?;
            let (a, b) = range.split_once('-')?;
            Some((
                usize::from_str_radix(a, 16).ok()?,
                usize::from_str_radix(b, 16).ok()?,
            ))
        })
        .collect()
}

pub fn in_shared_memory(addr: usize, len: usize) -> bool {
    shm_mappings()
        .iter()
        .any(|(a, b)| addr >= *a && addr + len <= *b)
}
