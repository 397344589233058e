//! The hot path (push + step) allocates nothing: counted with a wrapping global allocator.
//! (This file is its own test binary, so the counting allocator affects nothing else.)

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use agriloc_fusion::{Fusion, FusionConfig, MeasurementKind, Trigger};
use agriloc_scenario::Scenario;

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn push_and_step_allocate_nothing() {
    let scn = Scenario::builtin("demo").unwrap();
    // The demo's first minute has RTK fixed, float and no-fix windows, a flow dropout and slip.
    let inputs = common::generate(&scn, Some(70.0));
    let mut f = Fusion::new(FusionConfig::default()).unwrap();
    let mut steps = 0u64;
    let mut valid = 0u64;
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for x in &inputs {
        let _ = f.push(&x.m);
        if matches!(x.m.kind, MeasurementKind::Flow(_)) {
            let out = f.step(x.m.t_meas_ns, Trigger::Flow);
            steps += 1;
            valid += u64::from(out.is_valid());
        }
    }
    // A timer tick and refused inputs take the same path.
    let _ = f.step(
        inputs.last().unwrap().m.t_meas_ns + 400_000_000,
        Trigger::Timer,
    );
    let _ = f.push(&inputs[0].m);
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(steps > 15_000 && valid > steps * 9 / 10);
    assert_eq!(
        after - before,
        0,
        "{} allocations in {steps} steps",
        after - before
    );
}
