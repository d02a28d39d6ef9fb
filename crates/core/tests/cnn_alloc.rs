//! `CnnForward::forward` performs no heap allocation (counting global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use nlwfs_core::cnn::{random_model_bytes, CnnForward, CnnIsa, CnnMode, CnnModel};

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::SeqCst) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::SeqCst) {
            ALLOCS.fetch_add(1, Ordering::SeqCst);
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn cnn_forward_does_not_allocate() {
    for (n, m) in [(8, 5), (32, 216), (33, 7)] {
        let bytes = random_model_bytes(n, m, 3, CnnMode::Cnn, "h", &[], &[]).unwrap();
        let model = CnnModel::from_bytes(&bytes, "mem", None).unwrap();
        let input: Vec<f32> = (0..2 * n * n)
            .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let mut bad = input.clone();
        bad[3] = f32::NAN;
        let mut out = vec![0f32; m];
        for isa in [CnnIsa::Portable, CnnIsa::Avx2, CnnIsa::Avx512] {
            let mut fwd = CnnForward::with_isa(&model, isa);
            fwd.forward(&input, &mut out).unwrap();
            // This test is the only one in its binary, so no other thread allocates meanwhile.
            ALLOCS.store(0, Ordering::SeqCst);
            COUNTING.store(true, Ordering::SeqCst);
            let mut ok = true;
            for _ in 0..10 {
                ok &= fwd.forward(&input, &mut out).is_ok();
            }
            let nan_rejected = fwd.forward(&bad, &mut out).is_err();
            COUNTING.store(false, Ordering::SeqCst);
            assert!(ok && nan_rejected);
            assert_eq!(
                ALLOCS.load(Ordering::SeqCst),
                0,
                "n={n} {:?} allocated",
                fwd.isa()
            );
        }
    }
}
