//! Which shared-memory operations allocate on the heap, counted with a counting allocator.
//! The fusion loop runs these at 250 Hz, so each must be zero once connections are set up.

use shm_types::alloc::{CountingAllocator, allocations};
use shm_types::service::{FLOW, POSE};
use shm_types::{Backend, FlowSample, FusedPose, Ipc, Message, Namespace, Role};

#[global_allocator]
static A: CountingAllocator = CountingAllocator;

fn count(f: impl FnOnce()) -> u64 {
    let b = allocations();
    f();
    allocations() - b
}

#[test]
fn steady_state_receive_and_drain_do_not_allocate_and_publish_allocates_once_in_iceoryx2() {
    let ns = Namespace::new(&format!("t-alloc-{}", std::process::id())).unwrap();
    let a = Ipc::open(&ns, Role::Flow).unwrap();
    let b = Ipc::open(&ns, Role::Fusion).unwrap();
    let sub = b.subscriber(&FLOW, 64).unwrap();
    let mut publ = a.publisher(&FLOW, Backend::Sim).unwrap();
    let mut pose_pub = b.publisher(&POSE, Backend::Derived).unwrap();
    let _pose_sub = a.subscriber(&POSE, 64).unwrap();
    let s = FlowSample::zeroed();
    let p = FusedPose::zeroed();
    // Warm up: first sends establish connections.
    for _ in 0..10 {
        publ.publish(&s).unwrap();
        pose_pub.publish(&p).unwrap();
        while sub.receive().unwrap().is_some() {}
        sub.drain_events(|_| {});
    }
    let mut totals = [0u64; 4];
    for _ in 0..200 {
        totals[0] += count(|| {
            publ.publish(&s).unwrap();
        });
        totals[1] += count(|| {
            sub.drain_events(|_| {});
        });
        totals[2] += count(|| {
            while let Ok(Some(x)) = sub.receive() {
                std::hint::black_box(&*x);
            }
        });
        totals[3] += count(|| {
            pose_pub.publish(&p).unwrap();
        });
    }
    // Receiving and draining never allocate. Publishing allocates exactly once per sample, inside
    // iceoryx2 0.10's `loan` (an `Rc` in ChunkMutSharedState::new; eclipse-iceoryx/iceoryx2#101):
    // the fusion process reports it apart from its own (zero) allocations.
    assert_eq!(
        totals,
        [200, 0, 0, 200],
        "allocations per 200 × [publish, drain_events, receive, publish pose]"
    );
}
