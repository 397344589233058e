//! The edge path (line event → counter → sample, heartbeats) allocates nothing once running:
//! counted with the binary's counting allocator, installed in this test binary only.

use agriloc_odometer::{OdomSettings, sim_source};
use agriloc_producer_runtime::SimContext;
use agriloc_producer_runtime::sim::drive_until;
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
    let mut src = sim_source(&ctx, &OdomSettings::default()).unwrap();
    drive_until(&mut src, None, ctx.monotonic_ns(5.0)).unwrap();
    let before = allocations_this_thread();
    let samples = drive_until(&mut src, None, ctx.monotonic_ns(45.0)).unwrap();
    let allocated = allocations_this_thread() - before;
    assert!(samples > 400, "{samples}");
    assert_eq!(allocated, 0, "allocations in 40 s of edges and heartbeats");
}
