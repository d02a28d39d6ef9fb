//! `CnnForward::forward` and `CnnInt8Forward::forward` perform no heap allocation (counting
//! global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use nlwfs_core::cnn::{
    random_model_bytes, random_model_bytes_calibrated, CnnForward, CnnInt8Forward, CnnIsa, CnnMode,
    CnnModel, Int8Isa, Int8Options,
};

struct Counting;

thread_local! {
    /// Counting is per thread: only the thread under test counts its allocations, so the
    /// tests of this binary (and the harness) can run concurrently.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCS.with(|a| a.set(a.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            ALLOCS.with(|a| a.set(a.get() + 1));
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
            ALLOCS.with(|a| a.set(0));
            COUNTING.with(|c| c.set(true));
            let mut ok = true;
            for _ in 0..10 {
                ok &= fwd.forward(&input, &mut out).is_ok();
            }
            let nan_rejected = fwd.forward(&bad, &mut out).is_err();
            COUNTING.with(|c| c.set(false));
            assert!(ok && nan_rejected);
            assert_eq!(ALLOCS.with(Cell::get), 0, "n={n} {:?} allocated", fwd.isa());
        }
    }
}

#[test]
fn cnn_int8_forward_does_not_allocate() {
    for (n, m) in [(8, 5), (32, 216), (33, 7)] {
        let bytes = random_model_bytes_calibrated(n, m, 3, CnnMode::Cnn, "h", 2).unwrap();
        let model = CnnModel::from_bytes(&bytes, "mem", None).unwrap();
        let input: Vec<f32> = (0..2 * n * n)
            .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let mut bad = input.clone();
        bad[3] = f32::NAN;
        let mut out = vec![0f32; m];
        for isa in Int8Isa::ALL {
            for fc_single in [false, true] {
                let opts = Int8Options {
                    fc_single,
                    ..Int8Options::default()
                };
                let mut fwd = CnnInt8Forward::with_options(&model, isa, opts).unwrap();
                fwd.forward(&input, &mut out).unwrap();
                let cap = fwd.buffer_capacity();
                ALLOCS.with(|a| a.set(0));
                COUNTING.with(|c| c.set(true));
                let mut ok = true;
                for _ in 0..10 {
                    ok &= fwd.forward(&input, &mut out).is_ok();
                }
                let nan_rejected = fwd.forward(&bad, &mut out).is_err();
                COUNTING.with(|c| c.set(false));
                // (The shape error's message allocates; checked outside the counted section.)
                let short_rejected = fwd.forward(&input[1..], &mut out).is_err();
                assert!(ok && nan_rejected && short_rejected);
                assert_eq!(
                    ALLOCS.with(Cell::get),
                    0,
                    "n={n} int8 {:?} allocated",
                    fwd.isa()
                );
                assert_eq!(fwd.buffer_capacity(), cap);
            }
        }
    }
}
