//! Loading a policy and running it allocate nothing: counted by a global allocator.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use ilq_core::Policy;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // try_with: thread-locals may be gone while a thread exits.
        let _ = COUNTING.try_with(|c| {
            if c.get() {
                ALLOCS.with(|a| a.set(a.get() + 1))
            }
        });
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn counted<T>(f: impl FnOnce() -> T) -> (T, usize) {
    ALLOCS.with(|a| a.set(0));
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (r, ALLOCS.with(|a| a.get()))
}

#[test]
fn load_1000_forward_passes_and_100_batched_ones_allocate_nothing() {
    let file = common::policy_file(17, &[256, 256, 256], 6, |_, _| {});
    let words = common::aligned(&file);
    let bytes = common::as_bytes(&words, file.len());
    let mut obs = [0.0f32; 17];
    let mut action = [0.0f32; 6];
    let (sum, allocs) = counted(|| {
        let policy = Policy::<256>::load(bytes).unwrap();
        let mut sum = 0.0f32;
        for step in 0..1000 {
            for (i, o) in obs.iter_mut().enumerate() {
                *o = ((step * 17 + i) as f32 * 0.01).sin();
            }
            policy.forward(&obs, &mut action).unwrap();
            sum += action.iter().sum::<f32>();
        }
        sum
    });
    assert!(sum.is_finite());
    assert_eq!(allocs, 0, "allocations during load + 1000 forward passes");
    // Batched, with the caller's scratch.
    let policy = Policy::<256>::load(bytes).unwrap();
    let (obs, mut actions, mut scratch) = (vec![0.5f32; 64 * 17], vec![0.0f32; 64 * 6], vec![0.0f32; policy.scratch_len(64)]);
    let (r, allocs) = counted(|| (0..100).try_for_each(|_| policy.forward_batch(&obs, &mut actions, &mut scratch).map(drop)));
    r.unwrap();
    assert_eq!(allocs, 0, "allocations during 100 batched forward passes of 64 observations");
    // The counter does count: a Vec allocates.
    let (_, n) = counted(|| vec![1u8; 10]);
    assert_eq!(n, 1);
}
