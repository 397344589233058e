//! The 250 Hz path (bus read → checks → decoder → sample) allocates nothing once running:
//! counted with the binary's counting allocator, installed in this test binary only.

use agriloc_producer_runtime::sim::drive_until;
use agriloc_producer_runtime::{SimContext, VirtualClock};
use agriloc_px4flow::{FlowSettings, sim_source};
use agriloc_scenario::Scenario;
use shm_types::alloc::{CountingAllocator, allocations_this_thread, counting_installed};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

#[test]
fn polling_the_sim_source_allocates_nothing_after_warm_up() {
    assert!(
        counting_installed(),
        "the count below would be 0 by construction"
    );
    let ctx = SimContext::new(Scenario::default(), Some(3), 10_000_000_000);
    let clock = VirtualClock::new(0);
    let mut src = sim_source(&ctx, clock.clone(), &FlowSettings::default()).unwrap();
    drive_until(&mut src, Some(&clock), ctx.monotonic_ns(1.0)).unwrap();
    let before = allocations_this_thread();
    let samples = drive_until(&mut src, Some(&clock), ctx.monotonic_ns(21.0)).unwrap();
    let allocated = allocations_this_thread() - before;
    assert_eq!(samples, 5000, "20 s at 250 Hz");
    assert_eq!(allocated, 0, "allocations in 20 s at 250 Hz");
}
