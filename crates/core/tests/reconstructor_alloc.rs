//! `RealtimeReconstructor::reconstruct` (MVM, CNN+MVM, raw images; 1 and 2 threads) performs
//! no heap allocation once built (counting global allocator, per thread).

use std::sync::Arc;

use nlwfs_core::cnn::{random_model_bytes, CnnMode, CnnModel};
use nlwfs_core::grid::Grid;
use nlwfs_core::mvm::{FactoredMvm, FactoredOptions, Precision};
use nlwfs_core::reconstructor::{CnnPrecision, Mode, MvmWeights, ReconstructorSpec};

mod common;
use common::allocations;

#[test]
fn reconstruct_does_not_allocate() {
    let n = 16;
    let m = 52;
    let n_valid = Grid::new(n, 1.0)
        .circular_mask(1.0)
        .iter()
        .filter(|&&b| b)
        .count();
    let n_meas = 2 * n_valid;
    let r: Vec<f32> = (0..m * n_meas)
        .map(|i| ((i * 31) % 97) as f32 / 97.0 - 0.5)
        .collect();
    let bytes = random_model_bytes(n, m, 3, CnnMode::CnnMvm, "h", &[], &[]).unwrap();
    let model = Arc::new(CnnModel::from_bytes(&bytes, "mem", None).unwrap());
    let map: Vec<f32> = (0..2 * n * n)
        .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
        .collect();
    let images: Vec<f32> = (0..4 * n * n).map(|i| ((i * 13) % 29) as f32).collect();
    // A factored form of some matrix (allocation does not depend on its values).
    let a: Vec<f32> = (0..n_meas * m)
        .map(|i| {
            if (i % n_meas) / 8 == (i / n_meas) % (n_meas / 8) {
                1.0
            } else {
                1e-9
            }
        })
        .collect();
    let ginv: Vec<f32> = (0..m * m).map(|i| ((i * 7) % 5) as f32 * 0.01).collect();
    let fact = FactoredMvm::new(&a, n_meas, m, &ginv, None, FactoredOptions::default()).unwrap();
    let fact = Arc::new(fact);
    let mut out = vec![0f32; m];
    for threads in [1, 2] {
        for (cnn, factored) in [
            (None, None),
            (Some(model.clone()), None),
            (None, Some(fact.clone())),
            (Some(model.clone()), Some(fact.clone())),
        ] {
            let w_factored = factored.is_some();
            let w = MvmWeights {
                r: Arc::new(r.clone()),
                n_act: m,
                n_meas,
                precision: Precision::F32,
                factored,
            };
            let spec =
                ReconstructorSpec::new(n, cnn, Some(w), CnnPrecision::Fp32, threads).unwrap();
            let mut rec = spec.build().unwrap();
            rec.reconstruct(&map, &mut out).unwrap();
            rec.reconstruct_images(&images, &mut out).unwrap();
            let (ok, allocs) = allocations(|| {
                let mut ok = true;
                for _ in 0..20 {
                    ok &= rec.reconstruct(&map, &mut out).is_ok();
                    ok &= rec.reconstruct_images(&images, &mut out).is_ok();
                }
                ok
            });
            assert!(ok);
            let mode = spec.mode();
            assert!(matches!(mode, Mode::Mvm | Mode::CnnMvm));
            assert_eq!(
                allocs, 0,
                "{mode:?}, {threads} threads, factored {w_factored}: allocated"
            );
        }
    }
}
