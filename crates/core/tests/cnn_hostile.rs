//! Hostile model files: deterministic mutations of a valid `nlwfs-cnn/1` file (truncations,
//! flipped bytes in the header and the data, huge or wrong header lengths, wrong tensor names,
//! shapes and dtypes, broken metadata) must make `CnnModel::from_bytes` return `Ok` or `Err`,
//! never panic; a file that still loads must run through both forward passes without panic.
//! (The cargo-fuzz target `fuzz/fuzz_targets/cnn_loader.rs` does the same with coverage
//! guidance on nightly.)

use nlwfs_core::cnn::{
    random_model_bytes, random_model_bytes_calibrated, CnnForward, CnnInt8Forward, CnnMode,
    CnnModel, RawTensor,
};
use safetensors::tensor::Dtype;

/// xorshift64*, deterministic.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Parses `bytes`; when it loads, also runs both forward passes once.
fn exercise(bytes: &[u8]) -> bool {
    match CnnModel::from_bytes(bytes, "hostile", None) {
        Ok(model) => {
            let n = model.n();
            let x = vec![0.25f32; 2 * n * n];
            let mut out = vec![0f32; model.num_modes()];
            let _ = CnnForward::new(&model).forward(&x, &mut out);
            if let Ok(mut q) = CnnInt8Forward::new(&model) {
                let _ = q.forward(&x, &mut out);
            }
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

fn header_len(bytes: &[u8]) -> usize {
    u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize
}

#[test]
fn mutated_model_files_never_panic() {
    let valid = random_model_bytes_calibrated(8, 5, 1, CnnMode::CnnMvm, "hash", 2).unwrap();
    assert!(exercise(&valid));
    let hl = header_len(&valid);
    let mut rng = Rng(0x1234_5678_9abc_def1);
    let (mut ok, mut err) = (0usize, 0usize);
    let mut tally = |loaded: bool| {
        if loaded {
            ok += 1
        } else {
            err += 1
        }
    };

    // Truncations: every length inside the header, a spread over the data.
    for len in (0..(8 + hl).min(valid.len())).chain((8 + hl..valid.len()).step_by(97)) {
        tally(exercise(&valid[..len]));
    }
    // One to four flipped bytes in the header.
    for _ in 0..2000 {
        let mut b = valid.clone();
        for _ in 0..1 + rng.below(4) {
            let i = 8 + rng.below(hl);
            b[i] ^= 1 << rng.below(8);
        }
        tally(exercise(&b));
    }
    // Header bytes replaced by JSON-significant characters.
    let specials = b"{}[]\":,0123456789-.eE \\nul";
    for _ in 0..1000 {
        let mut b = valid.clone();
        let i = 8 + rng.below(hl);
        b[i] = specials[rng.below(specials.len())];
        tally(exercise(&b));
    }
    // Data bytes: random values (possibly NaN / inf weights).
    for _ in 0..300 {
        let mut b = valid.clone();
        for _ in 0..1 + rng.below(8) {
            let i = 8 + hl + rng.below(valid.len() - 8 - hl);
            b[i] = rng.next() as u8;
        }
        tally(exercise(&b));
    }
    // Header length field: huge, off by a little, zero, random.
    for v in [
        u64::MAX,
        u64::MAX / 2,
        1 << 40,
        0,
        1,
        7,
        8,
        (hl + 1) as u64,
        (hl - 1) as u64,
    ]
    .into_iter()
    .chain((0..200).map(|_| rng.next() >> rng.below(64)))
    {
        let mut b = valid.clone();
        b[..8].copy_from_slice(&v.to_le_bytes());
        tally(exercise(&b));
    }
    // Garbage of all sizes and a huge header length in front of little data.
    for len in [0, 1, 7, 8, 9, 16, 100] {
        let g: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
        tally(exercise(&g));
    }
    let mut huge = (1u64 << 62).to_le_bytes().to_vec();
    huge.extend_from_slice(b"{\"a\":1}");
    tally(exercise(&huge));
    // Appended bytes.
    let mut b = valid.clone();
    b.extend_from_slice(&[0u8; 13]);
    tally(exercise(&b));

    assert!(ok >= 1 && err > 1000, "ok {ok}, err {err}");
}

#[test]
fn wrong_tensors_and_metadata_are_errors() {
    let f32s = |count: usize, v: f32| -> Vec<u8> {
        (0..count)
            .flat_map(|_| v.to_le_bytes())
            .collect::<Vec<u8>>()
    };
    let t = |name: &str, dtype: Dtype, shape: Vec<usize>, data: Vec<u8>| -> RawTensor {
        (name.to_string(), dtype, shape, data)
    };
    let tensor_cases: Vec<RawTensor> = vec![
        t("conv1.weight", Dtype::F32, vec![32, 2, 3], f32s(192, 0.1)),
        t(
            "conv1.weight",
            Dtype::F64,
            vec![32, 2, 3, 3],
            vec![0; 8 * 576],
        ),
        t(
            "conv1.weight",
            Dtype::F16,
            vec![32, 2, 3, 3],
            vec![0; 2 * 576],
        ),
        t("conv3.bias", Dtype::F32, vec![31], f32s(31, 0.0)),
        t(
            "conv6.weight",
            Dtype::F32,
            vec![4, 32, 3, 3],
            f32s(4 * 32 * 9, 0.0),
        ),
        t("fc.weight", Dtype::F32, vec![5, 255], f32s(5 * 255, 0.0)),
        t("fc.weight", Dtype::I8, vec![5, 256], vec![0; 5 * 256]),
        t("fc.bias", Dtype::F32, vec![5], f32s(5, f32::NAN)),
        t("fc.bias", Dtype::F32, vec![5], f32s(5, f32::INFINITY)),
        t("conv7.weight", Dtype::F32, vec![1], f32s(1, 0.0)),
        t("", Dtype::F32, vec![0], vec![]),
    ];
    for case in &tensor_cases {
        let b = random_model_bytes(8, 5, 2, CnnMode::Cnn, "h", &[], std::slice::from_ref(case))
            .unwrap();
        assert!(
            !exercise(&b),
            "tensor {} {:?} {:?} accepted",
            case.0,
            case.1,
            case.2
        );
    }
    let meta_cases: Vec<(&str, Option<&str>)> = vec![
        ("format", None),
        ("format", Some("nlwfs-cnn/2")),
        ("mode", Some("mvm")),
        ("input_shape", Some("[2, 8]")),
        ("input_shape", Some("[2, 9, 9]")),
        ("input_shape", Some("[2, 100000, 100000]")),
        ("input_shape", Some("not json")),
        ("num_modes", Some("6")),
        ("num_modes", Some("-1")),
        ("num_modes", Some("99999999999999999999999")),
        ("config_hash", Some("")),
        ("architecture", Some("{}")),
        ("architecture", Some("[")),
        ("int8_calibration", Some("{")),
    ];
    for (k, v) in meta_cases {
        let b = random_model_bytes(8, 5, 3, CnnMode::Cnn, "h", &[(k, v)], &[]).unwrap();
        assert!(!exercise(&b), "metadata {k} = {v:?} accepted");
    }
}
