//! Loading a policy and running it allocate nothing: counted by a global allocator.

mod common;

use ilq_core::Policy;

/// Runs `f` and returns its result and the heap allocations it made on this thread
/// (`allocation_counter` is this test's global allocator).
fn counted<T>(f: impl FnOnce() -> T) -> (T, u64) {
    let mut out = None;
    let info = allocation_counter::measure(|| out = Some(f()));
    (out.expect("measure runs the closure"), info.count_total)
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
