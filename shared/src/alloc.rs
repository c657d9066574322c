//! A global allocator that counts allocations per thread, so a process can
//! prove its hot loop allocates nothing while it runs (the controller reports
//! the count in its status), and that serves a loop thread's small
//! allocations from a pool the thread reserved before its hot path.
//!
//! The pool is for what the loop cannot avoid: iceoryx2 0.10 allocates one
//! `Arc` per loaned sample. From the pool that is a scan of 16 bitmap words
//! and one atomic or: bounded time, no lock, no system call, no page fault
//! (the pool is touched when reserved). Any thread may free a block of any
//! pool: freeing clears its bit. Counting costs one thread-local increment
//! per allocation; freeing is not counted.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

/// Bytes of one pool block: what iceoryx2's loan allocates fits many times.
pub const BLOCK: usize = 256;
/// Blocks in one thread's pool: a loop thread holds a few at a time.
const BLOCKS: usize = 1024;
const WORDS: usize = BLOCKS / 64;
/// Pools in one process (a loop thread each).
const MAX_POOLS: usize = 8;

struct Pool {
    base: usize,
    used: [AtomicU64; WORDS],
    /// The word the last block came from; only the owner thread takes.
    hint: AtomicUsize,
}

impl Pool {
    fn contains(&self, ptr: usize) -> bool {
        ptr >= self.base && ptr < self.base + BLOCKS * BLOCK
    }

    /// A free block, or none when all are taken. Only the owner thread
    /// sets bits, so a bit seen clear stays clear until it sets it.
    fn take(&self) -> Option<*mut u8> {
        let start = self.hint.load(Ordering::Relaxed);
        for i in 0..WORDS {
            let w = (start + i) % WORDS;
            let bits = self.used[w].load(Ordering::Relaxed);
            if bits != u64::MAX {
                let b = (!bits).trailing_zeros() as usize;
                self.used[w].fetch_or(1 << b, Ordering::Acquire);
                self.hint.store(w, Ordering::Relaxed);
                return Some((self.base + (w * 64 + b) * BLOCK) as *mut u8);
            }
        }
        None
    }

    fn give_back(&self, ptr: usize) {
        let i = (ptr - self.base) / BLOCK;
        self.used[i / 64].fetch_and(!(1 << (i % 64)), Ordering::Release);
    }
}

/// Every pool of the process, leaked: a block may be freed after its
/// thread ended.
static POOLS: [AtomicUsize; MAX_POOLS] = [const { AtomicUsize::new(0) }; MAX_POOLS];

thread_local! {
    static COUNT: Cell<u64> = const { Cell::new(0) };
    static POOLED: Cell<u64> = const { Cell::new(0) };
    static MINE: Cell<usize> = const { Cell::new(0) };
}

/// Install with `#[global_allocator] static A: Counting = Counting;`.
pub struct Counting;

fn bump() {
    // `try_with`: the thread-local may be gone while the thread exits.
    let _ = COUNT.try_with(|c| c.set(c.get() + 1));
}

/// A block of the calling thread's pool for `layout`, if it has a pool,
/// the layout fits and a block is free.
fn from_pool(layout: Layout) -> Option<*mut u8> {
    if layout.size() > BLOCK || layout.align() > BLOCK {
        return None;
    }
    let pool = MINE.try_with(|m| m.get()).ok().filter(|p| *p != 0)?;
    // SAFETY: a nonzero MINE points at a leaked `Pool`.
    let p = unsafe { &*(pool as *const Pool) }.take()?;
    let _ = POOLED.try_with(|c| c.set(c.get() + 1));
    Some(p)
}

/// The pool `ptr` belongs to, if any.
fn pool_of(ptr: *mut u8) -> Option<&'static Pool> {
    let ptr = ptr as usize;
    for slot in &POOLS {
        let p = slot.load(Ordering::Acquire);
        if p == 0 {
            return None;
        }
        // SAFETY: registered pools are leaked and never freed.
        let pool = unsafe { &*(p as *const Pool) };
        if pool.contains(ptr) {
            return Some(pool);
        }
    }
    None
}

// SAFETY: forwards to the system allocator unchanged, except for blocks of a
// pool, which are BLOCK-aligned, BLOCK long, and handed out once until
// freed; counting touches only const-initialised thread-locals without
// destructor, which never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if let Some(p) = from_pool(layout) {
            return p;
        }
        bump();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if let Some(p) = from_pool(layout) {
            // SAFETY: a free block of at least layout.size() bytes.
            unsafe { std::ptr::write_bytes(p, 0, layout.size()) };
            return p;
        }
        bump();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if let Some(pool) = pool_of(ptr) {
            // SAFETY: the caller guarantees a valid layout for new_size.
            let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
            let new = unsafe { self.alloc(new_layout) };
            if !new.is_null() {
                // SAFETY: both blocks hold at least the smaller size.
                unsafe { std::ptr::copy_nonoverlapping(ptr, new, layout.size().min(new_size)) };
                pool.give_back(ptr as usize);
            }
            return new;
        }
        bump();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        match pool_of(ptr) {
            Some(pool) => pool.give_back(ptr as usize),
            None => unsafe { System.dealloc(ptr, layout) },
        }
    }
}

/// Reserves a pool for the calling thread, touched now so that taking from
/// it never faults; from then on its small allocations come from the pool
/// while blocks are free. Call before the hot path; false when the process
/// has `MAX_POOLS` already or memory is short. A second call keeps the first
/// pool.
pub fn reserve_pool() -> bool {
    if MINE.with(|m| m.get()) != 0 {
        return true;
    }
    let Ok(layout) = Layout::from_size_align(BLOCKS * BLOCK, BLOCK) else {
        return false;
    };
    // SAFETY: a nonzero size; checked for null below.
    let base = unsafe { System.alloc_zeroed(layout) };
    if base.is_null() {
        return false;
    }
    for page in (0..BLOCKS * BLOCK).step_by(4096) {
        // SAFETY: within the allocation just made.
        unsafe { std::ptr::write_volatile(base.add(page), 0) };
    }
    let pool = Box::leak(Box::new(Pool {
        base: base as usize,
        used: [const { AtomicU64::new(0) }; WORDS],
        hint: AtomicUsize::new(0),
    })) as *const Pool as usize;
    for slot in &POOLS {
        if slot
            .compare_exchange(0, pool, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
        {
            MINE.with(|m| m.set(pool));
            return true;
        }
    }
    false
}

/// Heap allocations made by the calling thread so far, pool blocks not
/// included (0 unless `Counting` is the global allocator).
pub fn thread_allocations() -> u64 {
    COUNT.with(|c| c.get())
}

/// Blocks the calling thread took from its pool so far.
pub fn thread_pooled() -> u64 {
    POOLED.with(|c| c.get())
}

/// The calling thread's allocations inside its hot path, over every
/// entry: heap allocations and pool blocks.
#[derive(Debug, Default, Clone, Copy)]
pub struct HotCount {
    heap: u64,
    pooled: u64,
    open: Option<(u64, u64)>,
}

impl HotCount {
    /// The hot path starts (again) on this thread.
    pub fn enter(&mut self) {
        self.open = Some((thread_allocations(), thread_pooled()));
    }

    /// The hot path ends.
    pub fn leave(&mut self) {
        (self.heap, self.pooled) = self.now();
        self.open = None;
    }

    /// Heap allocations and pool blocks so far, the open stretch included;
    /// on the thread that entered.
    pub fn now(&self) -> (u64, u64) {
        match self.open {
            Some((h, p)) => (
                self.heap + thread_allocations() - h,
                self.pooled + thread_pooled() - p,
            ),
            None => (self.heap, self.pooled),
        }
    }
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

    #[test]
    fn a_pool_serves_small_allocations_without_the_heap_and_takes_frees_from_anywhere() {
        std::thread::spawn(|| {
            assert!(reserve_pool());
            let (heap, pooled) = (thread_allocations(), thread_pooled());
            // Small ones, many more than the pool holds over time, one
            // at a time: all from the pool.
            for i in 0..10 * BLOCKS {
                let a = std::sync::Arc::new([i as u8; 100]);
                assert_eq!(std::hint::black_box(&a)[99], i as u8);
            }
            assert_eq!(thread_allocations(), heap);
            assert_eq!(thread_pooled(), pooled + 10 * BLOCKS as u64);
            // A large one from the heap, counted.
            let big = std::hint::black_box(vec![0u8; 4 * BLOCK]);
            assert_eq!(thread_allocations(), heap + 1);
            drop(big);
            // Held by another thread and freed there: the block comes back.
            let held: Vec<Box<[u8; 64]>> = (0..BLOCKS).map(|_| Box::new([7; 64])).collect();
            let (heap, pooled) = (thread_allocations(), thread_pooled());
            // black_box: an allocation nothing reads may be elided.
            let extra = std::hint::black_box(Box::new([1u8; 64]));
            assert_eq!((thread_allocations(), thread_pooled()), (heap + 1, pooled));
            drop(extra);
            std::thread::spawn(move || drop(held)).join().unwrap();
            let pooled = thread_pooled();
            let again = std::hint::black_box(Box::new([2u8; 64]));
            assert_eq!(thread_pooled(), pooled + 1);
            // Grown past a block: moved to the heap with its contents.
            let mut v: Vec<u8> = Vec::with_capacity(8);
            v.extend_from_slice(&[3; 8]);
            v.extend_from_slice(&[4; 2 * BLOCK]);
            assert_eq!((v[7], v[8], v.len()), (3, 4, 8 + 2 * BLOCK));
            drop(again);
        })
        .join()
        .unwrap();
    }
}
