//! A counting global allocator, so a process can measure — and report in its health — how many
//! heap allocations its hot loop performs (the target is zero per step).
//!
//! The `agriloc` binary installs it (`#[global_allocator]`); libraries read the count with
//! [`allocations`]. Cost: one relaxed atomic increment per allocation.

use core::sync::atomic::{AtomicU64, Ordering};
use std::alloc::{GlobalAlloc, Layout, System};

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

std::thread_local! {
    // Const-initialised and without a destructor, so reading it never allocates (safe inside
    // the allocator itself).
    static THREAD_ALLOCATIONS: core::cell::Cell<u64> = const { core::cell::Cell::new(0) };
}

std::thread_local! {
    static ARMED: core::cell::Cell<bool> = const { core::cell::Cell::new(false) };
}

/// Set from `AGRILOC_ALLOC_TRACE` by [`enable_trace_from_env`].
static TRACE: core::sync::atomic::AtomicBool = core::sync::atomic::AtomicBool::new(false);

fn count_one() {
    ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    // `try_with` fails only during thread teardown; that allocation is then not counted per thread.
    let _ = THREAD_ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
    if TRACE.load(Ordering::Relaxed) && ARMED.try_with(|a| a.replace(false)).unwrap_or(false) {
        // Disarmed while capturing: the backtrace's own allocations are not traced.
        let bt = std::backtrace::Backtrace::force_capture();
        eprintln!("agriloc: heap allocation in an allocation-free region:\n{bt}");
        let _ = ARMED.try_with(|a| a.set(true));
    }
}

/// With `AGRILOC_ALLOC_TRACE` set, every allocation inside an [`arm`]ed region prints its
/// backtrace on stderr: how to find the call that broke a hot loop's zero-allocation promise.
pub fn enable_trace_from_env() {
    if std::env::var_os("AGRILOC_ALLOC_TRACE").is_some() {
        TRACE.store(true, Ordering::Relaxed);
    }
}

/// Marks the calling thread as inside (`true`) or outside an allocation-free region.
pub fn arm(on: bool) {
    let _ = ARMED.try_with(|a| a.set(on));
}

/// The system allocator, counting every allocation and reallocation.
pub struct CountingAllocator;

// SAFETY: delegates every call to `System` unchanged; only counts.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count_one();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count_one();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count_one();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Allocations so far in this process (0 forever if the counting allocator is not installed;
/// see [`counting_installed`]).
pub fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations so far by the calling thread (for a loop that shares its process with other
/// threads, e.g. the logger's receive loop beside its writer thread).
pub fn allocations_this_thread() -> u64 {
    THREAD_ALLOCATIONS.try_with(|c| c.get()).unwrap_or(0)
}

/// True when the running binary installed [`CountingAllocator`] (checked by allocating once).
pub fn counting_installed() -> bool {
    let before = allocations();
    let v = std::hint::black_box(Box::new(0u64));
    drop(v);
    allocations() > before
}
