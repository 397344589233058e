//! The client against a real publisher on real iceoryx2 services (one process, two nodes).

use std::time::Duration;

// The consumers' test helpers (shared-memory mappings of this process).
#[path = "../../tests/common/mod.rs"]
mod common;

use agriloc_client::PoseClient;
use shm_types::clock::monotonic_ns;
use shm_types::service::POSE;
use shm_types::{Backend, FusedPose, FusionStatus, Ipc, Message, Namespace, Role};

fn ns(tag: &str) -> String {
    format!("client-{tag}-{}", std::process::id())
}

fn pose(x: f64, valid: bool, age_ns: u64) -> FusedPose {
    let mut p = FusedPose::zeroed();
    p.x_m = x;
    p.header.t_meas_ns = monotonic_ns() - age_ns;
    if valid {
        p.status.flags = FusionStatus::MODE_OUTPUT_VALID | FusionStatus::INTEGRITY_OK;
    }
    p
}

#[test]
fn latest_wait_and_staleness_against_a_live_publisher() {
    let ns = ns("live");
    let mut client = PoseClient::open(&ns).unwrap();
    assert!(client.latest_pose().unwrap().is_none());
    assert!(client.is_stale(Duration::from_secs(10)));
    let t0 = monotonic_ns();
    assert!(
        client
            .wait_pose(Duration::from_millis(30))
            .unwrap()
            .is_none()
    );
    assert!(
        monotonic_ns() - t0 >= 30_000_000,
        "wait_pose returned before its timeout"
    );

    let fusion = Ipc::open(&Namespace::new(&ns).unwrap(), Role::Fusion).unwrap();
    let mut publisher = fusion.publisher(&POSE, Backend::Derived).unwrap();
    // Three poses before the client looks: it keeps the newest only.
    for k in 0..3 {
        publisher
            .publish(&pose(k as f64, k == 2, 1_000_000))
            .unwrap();
    }
    let v = client
        .wait_pose(Duration::from_secs(10))
        .unwrap()
        .expect("a pose");
    assert_eq!(v.pose.x_m, 2.0);
    assert!(v.is_valid());
    assert!(
        v.age_ns >= 1_000_000 && v.age_ns < 5_000_000_000,
        "{}",
        v.age_ns
    );
    // Zero copy: the pose the client hands out lies in a /dev/shm mapping (the loan).
    let addr = v.pose as *const FusedPose as usize;
    assert!(
        common::in_shared_memory(addr, size_of::<FusedPose>()),
        "the pose is a copy, not the loaned sample"
    );
    assert!(!client.is_stale(Duration::from_secs(5)));

    // Nothing new: latest_pose returns the held pose, wait_pose times out.
    assert_eq!(client.latest_pose().unwrap().unwrap().pose.x_m, 2.0);
    assert!(
        client
            .wait_pose(Duration::from_millis(20))
            .unwrap()
            .is_none()
    );

    // Valid but without INTEGRITY_OK: fusion cannot vouch for it, so not valid.
    let mut p = pose(3.0, true, 1_000_000);
    p.status.flags = FusionStatus::MODE_OUTPUT_VALID;
    publisher.publish(&p).unwrap();
    assert!(
        !client
            .wait_pose(Duration::from_secs(10))
            .unwrap()
            .unwrap()
            .is_valid()
    );

    // An invalid, old pose: flagged, and stale against a tight bound.
    publisher.publish(&pose(7.0, false, 2_000_000_000)).unwrap();
    let v = client.wait_pose(Duration::from_secs(10)).unwrap().unwrap();
    assert_eq!(v.pose.x_m, 7.0);
    assert!(!v.is_valid());
    assert!(client.is_stale(Duration::from_secs(1)));
    assert!(!client.is_stale(Duration::from_secs(60)));
}

#[test]
fn a_bad_namespace_is_refused_by_name() {
    let e = PoseClient::open("no spaces").err().unwrap();
    assert!(e.to_string().contains("namespace"), "{e}");
}
