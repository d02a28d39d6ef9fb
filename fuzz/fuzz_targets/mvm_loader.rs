//! `Mvm::from_bytes` (the reader behind `Mvm::load`) on arbitrary bytes: must return Ok or Err,
//! never panic, hang or allocate without bound. A file that loads is also applied once.
//!
//! Run: `cd fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run -s none mvm_loader` (stable toolchain). A
//! valid small MVM file in `fuzz/corpus/mvm_loader/` helps the fuzzer reach the tensor checks.
#![no_main]

use libfuzzer_sys::fuzz_target;
use nlwfs_core::mvm::Mvm;

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = Mvm::from_bytes(data, "fuzz", None) {
        if m.n_meas() <= 1 << 16 {
            let s = vec![0.1f32; m.n_meas()];
            let mut out = vec![0f32; m.n_act()];
            let _ = m.reconstruct(&s, &mut out);
        }
    }
});
