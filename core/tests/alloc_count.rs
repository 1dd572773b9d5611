//! The allocation counter sees allocations on the calling thread only.

use awm_core::alloc_count::{CountingAlloc, count};

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

#[test]
fn counts_this_threads_allocations_and_not_others() {
    let (v, n) = count(|| vec![1u8; 100]);
    assert_eq!(n, 1);
    let ((), n) = count(|| {
        let mut s = String::new();
        for _ in 0..100 {
            s.push_str("grow");
        }
        std::hint::black_box(&s);
    });
    assert!(n >= 2, "growing a string reallocates: {n}");
    let ((), n) = count(|| {
        std::thread::spawn(|| vec![0u8; 10]).join().unwrap();
    });
    // Spawning allocates on this thread (the handle), but the child's vec is not counted here.
    assert!(n >= 1);
    let ((), n) = count(|| {
        let x = [0u8; 64];
        std::hint::black_box(x);
    });
    assert_eq!(n, 0);
    drop(v);
}
