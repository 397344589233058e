//! The 75 Hz path (bus read → decoder → sample) allocates nothing once running: counted with
//! the binary's counting allocator, installed in this test binary only.

use agriloc_hmc5883l::{MagSettings, sim_source};
use agriloc_producer_runtime::SimContext;
use agriloc_producer_runtime::sim::count_allocations_driving;
use agriloc_scenario::Scenario;
use shm_types::alloc::CountingAllocator;

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

#[test]
fn polling_the_sim_source_allocates_nothing_after_warm_up() {
    let ctx = SimContext::new(Scenario::default(), Some(3), 10_000_000_000);
    let mut src = sim_source(&ctx, &MagSettings::default()).unwrap();
    let (samples, allocated) = count_allocations_driving(
        &mut src,
        None,
        ctx.monotonic_ns(1.0),
        ctx.monotonic_ns(21.0),
    )
    .unwrap();
    assert_eq!(samples, 1500, "20 s at 75 Hz");
    assert_eq!(allocated, 0, "allocations in 20 s at 75 Hz");
}
