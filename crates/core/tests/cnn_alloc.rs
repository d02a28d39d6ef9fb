//! `CnnForward::forward` and `CnnInt8Forward::forward` perform no heap allocation (counting
//! global allocator).

use nlwfs_core::cnn::{
    random_model_bytes, random_model_bytes_calibrated, CnnForward, CnnInt8Forward, CnnMode,
    CnnModel, FcWeights, Int8Options, Tier,
};

mod common;
use common::allocations;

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
        for isa in [Tier::Portable, Tier::Avx2, Tier::Avx512] {
            let mut fwd = CnnForward::with_isa(&model, isa);
            fwd.forward(&input, &mut out).unwrap();
            let ((ok, nan_rejected), allocs) = allocations(|| {
                let mut ok = true;
                for _ in 0..10 {
                    ok &= fwd.forward(&input, &mut out).is_ok();
                }
                (ok, fwd.forward(&bad, &mut out).is_err())
            });
            assert!(ok && nan_rejected);
            assert_eq!(allocs, 0, "n={n} {:?} allocated", fwd.isa());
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
        for isa in Tier::ALL {
            for fc in FcWeights::ALL {
                let opts = Int8Options {
                    fc,
                    ..Int8Options::default()
                };
                let mut fwd = CnnInt8Forward::with_options(&model, isa, opts).unwrap();
                fwd.forward(&input, &mut out).unwrap();
                let cap = fwd.buffer_capacity();
                let ((ok, nan_rejected), allocs) = allocations(|| {
                    let mut ok = true;
                    for _ in 0..10 {
                        ok &= fwd.forward(&input, &mut out).is_ok();
                    }
                    (ok, fwd.forward(&bad, &mut out).is_err())
                });
                // (The shape error's message allocates; checked outside the counted section.)
                let short_rejected = fwd.forward(&input[1..], &mut out).is_err();
                assert!(ok && nan_rejected && short_rejected);
                assert_eq!(allocs, 0, "n={n} int8 {:?} allocated", fwd.isa());
                assert_eq!(fwd.buffer_capacity(), cap);
            }
        }
    }
}
