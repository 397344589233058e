//! The 250 Hz path (bus read → checks → decoder → sample) allocates nothing once running:
//! counted with the binary's counting allocator, installed in this test binary only.

use agriloc_producer_runtime::sim::count_allocations_driving;
use agriloc_producer_runtime::{SimContext, VirtualClock};
use agriloc_px4flow::{FlowSettings, sim_source};
use agriloc_scenario::Scenario;
use shm_types::alloc::CountingAllocator;

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

#[test]
fn polling_the_sim_source_allocates_nothing_after_warm_up() {
    let mut scn = Scenario::default();
    scn.flow.read_rate_hz = 250.0;
    let ctx = SimContext::new(scn, Some(3), 10_000_000_000);
    let clock = VirtualClock::new(0);
    let mut src = sim_source(&ctx, clock.clone(), &FlowSettings::default()).unwrap();
    let (samples, allocated) = count_allocations_driving(
        &mut src,
        Some(&clock),
        ctx.monotonic_ns(1.0),
        ctx.monotonic_ns(21.0),
    )
    .unwrap();
    assert_eq!(samples, 5000, "20 s at 250 Hz");
    assert_eq!(allocated, 0, "allocations in 20 s at 250 Hz");
}
