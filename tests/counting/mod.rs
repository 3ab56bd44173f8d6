//! The counting global allocator of the no-allocation tests: it forwards to the system
//! allocator and calls the test binary's own `bump` on every allocation, free and
//! reallocation, so each binary decides what it counts (one thread, or all of them).

use std::alloc::{GlobalAlloc, Layout, System};

/// Forwards to [`System`], calling `.0` first.
pub struct Counting(pub fn());

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        (self.0)();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        (self.0)();
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        (self.0)();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
