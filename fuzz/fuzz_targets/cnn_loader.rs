//! `CnnModel::from_bytes` on arbitrary bytes: must return Ok or Err, never panic, hang or
//! allocate without bound. A file that loads also goes through both forward passes.
//!
//! Run (nightly + cargo-fuzz): `cd fuzz && cargo +nightly fuzz run cnn_loader`. A valid model
//! file (e.g. one written by `nlwfs_core::cnn::write_random_model`) placed in
//! `fuzz/corpus/cnn_loader/` helps the fuzzer reach the tensor checks.
#![no_main]

use libfuzzer_sys::fuzz_target;
use nlwfs_core::cnn::{CnnForward, CnnInt8Forward, CnnModel};

fuzz_target!(|data: &[u8]| {
    if let Ok(model) = CnnModel::from_bytes(data, "fuzz", None) {
        let n = model.n();
        if n > 64 {
            return; // keep each run short
        }
        let x = vec![0.5f32; 2 * n * n];
        let mut out = vec![0f32; model.num_modes()];
        let _ = CnnForward::new(&model).forward(&x, &mut out);
        if let Ok(mut q) = CnnInt8Forward::new(&model) {
            let _ = q.forward(&x, &mut out);
        }
    }
});
