//! The open-a-service helper's contract, checked on real iceoryx2 shared memory.

use shm_types::service::{GNSS, health};
use shm_types::{Backend, GnssFix, Health, Ipc, IpcError, LinkEvent, Message, Namespace, Role};

fn ns(tag: &str) -> Namespace {
    Namespace::new(&format!("t-{tag}-{}", std::process::id())).unwrap()
}

#[test]
fn a_sample_round_trips_with_its_header_filled_in() {
    let ns = ns("rt");
    let sub_side = Ipc::open(&ns, Role::Fusion).unwrap();
    let sub = sub_side.subscriber(&GNSS, 16).unwrap();
    let pub_side = Ipc::open(&ns, Role::Gnss).unwrap();
    let mut publ = pub_side.publisher(&GNSS, Backend::Sim).unwrap();

    let mut fix = GnssFix::zeroed();
    fix.header.t_meas_ns = 123;
    fix.lat_deg = 48.5;
    let sent = publ.publish(&fix).unwrap();
    assert_eq!(sent.seq, 0);
    assert_eq!(sent.subscribers, 1);
    publ.publish(&fix).unwrap();

    let s = sub.receive().unwrap().expect("first sample");
    assert_eq!(s.header.seq, 0);
    assert_eq!(s.header.t_meas_ns, 123);
    assert_eq!(s.header.backend(), Backend::Sim);
    assert_eq!(s.header.producer_pid, std::process::id());
    assert!(s.header.t_pub_ns >= 123);
    assert_eq!(s.lat_deg, 48.5);
    drop(s);
    assert_eq!(sub.receive().unwrap().unwrap().header.seq, 1);
    assert!(sub.receive().unwrap().is_none());

    let mut events = Vec::new();
    sub.drain_events(|e| events.push(e));
    assert!(events.contains(&LinkEvent::Sample), "{events:?}");
}

#[test]
fn a_second_live_publisher_is_refused() {
    let ns = ns("excl");
    let a = Ipc::open(&ns, Role::Gnss).unwrap();
    let _p1 = a.publisher(&GNSS, Backend::Sim).unwrap();
    let b = Ipc::open(&ns, Role::Gnss).unwrap();
    match b.publisher(&GNSS, Backend::Replay) {
        Err(IpcError::PublisherExists { service }) => {
            assert!(service.ends_with("/sensor/gnss"), "{service}")
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("two live publishers on one sensor service"),
    }
    // Once the first is gone, the replacement gets the service.
    drop(_p1);
    assert!(b.publisher(&GNSS, Backend::Replay).is_ok());
}

#[test]
fn a_late_subscriber_gets_the_last_sample_from_history() {
    let ns = ns("hist");
    let p = Ipc::open(&ns, Role::Fusion).unwrap();
    let mut publ = p
        .publisher(&health(Role::Fusion), Backend::Derived)
        .unwrap();
    let mut h = Health::zeroed();
    h.set_counter("steps", 41);
    publ.publish(&h).unwrap();
    h.set_counter("steps", 42);
    publ.publish(&h).unwrap();
    let s = Ipc::open(&ns, Role::Status).unwrap();
    let sub = s.subscriber(&health(Role::Fusion), 4).unwrap();
    // History is delivered on connection, which happens on the publisher's next send or update.
    publ.publish(&h).unwrap();
    let mut last = None;
    while let Some(x) = sub.receive().unwrap() {
        last = Some((x.header.seq, x.counter("steps")));
    }
    assert_eq!(last, Some((2, Some(42))));
}

#[test]
fn iceoryx2s_global_configuration_is_the_one_agriloc_uses() {
    // iceoryx2 falls back to its global configuration when it cleans up a dead node whose
    // details cannot be read; it must be agriloc's, not one looked up (with a warning) on disk.
    let ns = ns("globalcfg");
    let ipc = Ipc::open(&ns, Role::Status).unwrap();
    let ours = shm_types::service::iceoryx2_config().unwrap();
    assert_eq!(shm_types::iceoryx2::config::Config::global_config(), &ours);
    assert_eq!(ipc.node().config(), &ours);
    let report = ipc.clean_all_dead_nodes().unwrap();
    assert!(report.alive >= 1, "{report:?}");
}
