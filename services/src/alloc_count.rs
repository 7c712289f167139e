//! A counting global allocator for the force-synthesis binary: counts allocations made by a
//! thread while it has marked itself as inside a [`Scope`], so the running loop itself proves
//! that its hot path allocates nothing (counter `hot_path_allocations` in the report).
//!
//! The iceoryx2 0.10 publisher allocates one small `Rc` (48 B) per loaned sample; that call is
//! counted apart (`transport_send_allocations`), so the report says exactly what allocates.
//! Receiving allocates nothing in steady state; when a producer's new process appears (a
//! restart), iceoryx2 connects the loop's subscriber to its publisher inside the next receive,
//! which allocates: that is counted apart too (`transport_receive_allocations`, 0 in a run
//! without restarts).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

/// Wraps the system allocator; see the module docs.
pub struct CountingAllocator;

/// What the calling thread is doing, for attributing its allocations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Not counted.
    Outside,
    /// The force loop's own hot path.
    HotPath,
    /// Inside the transport's send (iceoryx2's loan).
    TransportSend,
    /// Inside the transport's receive (iceoryx2 connecting to a new publisher).
    TransportReceive,
}

static HOT_PATH_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static TRANSPORT_SEND_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static TRANSPORT_RECEIVE_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static SCOPE: Cell<Scope> = const { Cell::new(Scope::Outside) };
}

// SAFETY: delegates every call to `System`; the bookkeeping neither allocates nor unwinds.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

fn count() {
    match SCOPE.try_with(Cell::get).unwrap_or(Scope::Outside) {
        Scope::Outside => {}
        Scope::HotPath => {
            HOT_PATH_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        Scope::TransportSend => {
            TRANSPORT_SEND_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        Scope::TransportReceive => {
            TRANSPORT_RECEIVE_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Sets what the calling thread is doing; returns what it was doing before.
pub fn enter(scope: Scope) -> Scope {
    SCOPE.try_with(|c| c.replace(scope)).unwrap_or(Scope::Outside)
}

/// Allocations counted on the hot path so far (0 unless the binary installs [`CountingAllocator`]).
pub fn hot_path_allocations() -> u64 {
    HOT_PATH_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations counted inside transport sends on the hot path.
pub fn transport_send_allocations() -> u64 {
    TRANSPORT_SEND_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations counted inside transport receives on the hot path.
pub fn transport_receive_allocations() -> u64 {
    TRANSPORT_RECEIVE_ALLOCATIONS.load(Ordering::Relaxed)
}
