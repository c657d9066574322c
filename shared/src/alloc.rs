//! A global allocator that counts allocations per thread, so a process can
//! prove its hot loop allocates nothing while it runs (the controller reports
//! the count in its status). Counting costs one thread-local increment per
//! allocation; freeing is not counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

/// Install with `#[global_allocator] static A: Counting = Counting;`.
pub struct Counting;

fn bump() {
    // `try_with`: the thread-local may be gone while the thread exits.
    let _ = COUNT.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: forwards to the system allocator unchanged; counting touches only a
// const-initialised thread-local without destructor, which never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        bump();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        bump();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        bump();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Allocations made by the calling thread so far (0 unless `Counting` is the
/// global allocator).
pub fn thread_allocations() -> u64 {
    COUNT.with(|c| c.get())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[global_allocator]
    static GLOBAL: Counting = Counting;

    #[test]
    fn counts_this_threads_allocations_only() {
        let before = thread_allocations();
        let v = std::hint::black_box(vec![1u8; 64]);
        assert_eq!(thread_allocations(), before + 1);
        drop(v);
        // Another thread's allocations land in its own count, not in ours
        // (spawn and join allocate a few times on this thread themselves).
        let start = thread_allocations();
        let theirs = std::thread::spawn(|| {
            for i in 0..1000 {
                std::hint::black_box(vec![i as u8; 8]);
            }
            thread_allocations()
        })
        .join()
        .unwrap();
        assert!(theirs >= 1000, "{theirs}");
        assert!(thread_allocations() - start < 100);
    }
}
