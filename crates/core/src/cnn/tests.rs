use super::*;

const HASH: &str = "0123456789abcdef";

/// Naive NCHW reference in f64 straight from the file's tensors (original layout).
fn reference(bytes: &[u8], n: usize, input: &[f32]) -> Vec<f64> {
    let st = SafeTensors::deserialize(bytes).unwrap();
    let t = |k: &str| -> Vec<f64> {
        f32s(&st.tensor(k).unwrap())
            .into_iter()
            .map(f64::from)
            .collect()
    };
    let mut x: Vec<f64> = input.iter().map(|&v| f64::from(v)).collect();
    let (mut cin, mut size) = (IN_CHANNELS, n);
    for (name, k, s, p, cout) in CONV_LAYERS {
        let w = t(&format!("{name}.weight"));
        let b = t(&format!("{name}.bias"));
        let so = (size + 2 * p - k) / s + 1;
        let mut y = vec![0f64; cout * so * so];
        for o in 0..cout {
            for yy in 0..so {
                for xx in 0..so {
                    let mut acc = b[o];
                    for i in 0..cin {
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (s * yy + ky) as isize - p as isize;
                                let ix = (s * xx + kx) as isize - p as isize;
                                if iy < 0 || ix < 0 || iy >= size as isize || ix >= size as isize {
                                    continue;
                                }
                                let (iy, ix) = (iy as usize, ix as usize);
                                acc += w[((o * cin + i) * k + ky) * k + kx]
                                    * x[(i * size + iy) * size + ix];
                            }
                        }
                    }
                    y[(o * so + yy) * so + xx] = acc.max(0.0);
                }
            }
        }
        x = y;
        cin = cout;
        size = so;
    }
    let w = t("fc.weight");
    let b = t("fc.bias");
    let k = x.len();
    (0..b.len())
        .map(|m| b[m] + (0..k).map(|j| w[m * k + j] * x[j]).sum::<f64>())
        .collect()
}

fn random_input(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    (0..2 * n * n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn check_against_reference(n: usize, m: usize) {
    let bytes = random_model_bytes(n, m, 7 + n as u64, CnnMode::CnnMvm, HASH, &[], &[]).unwrap();
    let model = CnnModel::from_bytes(&bytes, "mem", Some((n, m, HASH))).unwrap();
    assert_eq!(model.mode(), CnnMode::CnnMvm);
    let input = random_input(n, 3);
    let want = reference(&bytes, n, &input);
    let scale = want.iter().fold(0f64, |a, v| a.max(v.abs()));
    assert!(
        scale > 1e-3,
        "degenerate test network (output scale {scale})"
    );
    for isa in [Tier::Portable, Tier::Avx2, Tier::Avx512] {
        let mut fwd = CnnForward::with_isa(&model, isa);
        let mut out = vec![0f32; m];
        // Twice: buffers are reused and must give the same result.
        for _ in 0..2 {
            fwd.forward(&input, &mut out).unwrap();
            let err = out
                .iter()
                .zip(&want)
                .fold(0f64, |a, (g, w)| a.max((f64::from(*g) - w).abs()));
            assert!(
                err <= 1e-5 * scale,
                "n={n} isa={:?}: max error {err:e}, scale {scale}",
                fwd.isa()
            );
        }
    }
}

#[test]
fn cnn_forward_matches_reference_n8() {
    check_against_reference(8, 11);
}

#[test]
fn cnn_forward_matches_reference_odd_n() {
    check_against_reference(7, 5);
}

#[test]
fn cnn_forward_matches_reference_n32() {
    check_against_reference(32, 216);
}

#[test]
fn cnn_forward_rejects_bad_input() {
    let bytes = random_model_bytes(8, 3, 1, CnnMode::Cnn, HASH, &[], &[]).unwrap();
    let model = CnnModel::from_bytes(&bytes, "mem", None).unwrap();
    let mut fwd = CnnForward::new(&model);
    let mut out = vec![0f32; 3];
    let mut input = random_input(8, 1);
    assert!(fwd.forward(&input[1..], &mut out).is_err());
    assert!(fwd.forward(&input, &mut out[1..]).is_err());
    input[17] = f32::NAN;
    assert!(matches!(
        fwd.forward(&input, &mut out),
        Err(Error::NonFinite(_))
    ));
    input[17] = f32::INFINITY;
    assert!(fwd.forward(&input, &mut out).is_err());
}

#[test]
fn cnn_forward_buffers_stable() {
    let bytes = random_model_bytes(16, 9, 1, CnnMode::Cnn, HASH, &[], &[]).unwrap();
    let model = CnnModel::from_bytes(&bytes, "mem", None).unwrap();
    let mut fwd = CnnForward::new(&model);
    let cap = fwd.buffer_capacity();
    let input = random_input(16, 2);
    let mut out = vec![0f32; 9];
    for _ in 0..3 {
        fwd.forward(&input, &mut out).unwrap();
    }
    assert_eq!(fwd.buffer_capacity(), cap);
    assert!(out.iter().all(|v| v.is_finite()));
}

fn expect_err(meta: &[(&str, Option<&str>)], tensors: &[RawTensor], what: &str) {
    let bytes = random_model_bytes(8, 3, 1, CnnMode::Cnn, HASH, meta, tensors).unwrap();
    match CnnModel::from_bytes(&bytes, "mem", Some((8, 3, HASH))) {
        Ok(_) => panic!("{what}: accepted"),
        Err(e) => {
            assert!(matches!(e, Error::Format { .. }), "{what}: {e}");
        }
    }
}

fn f32_tensor(name: &str, shape: &[usize]) -> RawTensor {
    let count: usize = shape.iter().product();
    (
        name.into(),
        Dtype::F32,
        shape.to_vec(),
        vec![0u8; count * 4],
    )
}

#[test]
fn cnn_load_rejects_bad_files() {
    // Baseline is accepted.
    let good = random_model_bytes(8, 3, 1, CnnMode::Cnn, HASH, &[], &[]).unwrap();
    CnnModel::from_bytes(&good, "mem", Some((8, 3, HASH))).unwrap();
    // Expectations.
    for exp in [(8, 4, HASH), (16, 3, HASH), (8, 3, "other")] {
        assert!(CnnModel::from_bytes(&good, "mem", Some(exp)).is_err());
    }
    // Truncation at many points, and garbage.
    for cut in [0, 1, 7, 8, 9, 50, good.len() / 2, good.len() - 1] {
        assert!(
            CnnModel::from_bytes(&good[..cut], "mem", None).is_err(),
            "cut {cut}"
        );
    }
    let mut hostile = good.clone();
    hostile[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(CnnModel::from_bytes(&hostile, "mem", None).is_err());
    // Metadata.
    expect_err(&[("format", Some("nlwfs-cnn/2"))], &[], "format");
    expect_err(&[("format", None)], &[], "no format");
    expect_err(&[("mode", Some("mvm"))], &[], "mode");
    expect_err(&[("num_modes", Some("4"))], &[], "num_modes");
    expect_err(&[("num_modes", Some("x"))], &[], "num_modes text");
    expect_err(&[("num_modes", Some("0"))], &[], "num_modes 0");
    expect_err(&[("input_shape", Some("[2, 8, 9]"))], &[], "input_shape");
    expect_err(&[("input_shape", Some("[3, 8, 8]"))], &[], "input_shape ch");
    expect_err(
        &[("input_shape", Some("[2, 9999999, 9999999]"))],
        &[],
        "huge n",
    );
    expect_err(&[("input_shape", Some("nope"))], &[], "input_shape json");
    expect_err(&[("config_hash", None)], &[], "no hash");
    expect_err(&[("config_hash", Some("ffff"))], &[], "hash");
    expect_err(&[("int8_calibration", Some("{"))], &[], "calibration json");
    expect_err(&[("architecture", Some("{}"))], &[], "arch empty");
    expect_err(&[("architecture", None)], &[], "arch missing");
    let arch16 = architecture_json(16, 3).to_string();
    expect_err(&[("architecture", Some(&arch16))], &[], "arch other n");
    let mut a = architecture_json(8, 3);
    a["layers"][2]["stride"] = serde_json::json!([1, 1]);
    let s = a.to_string();
    expect_err(&[("architecture", Some(&s))], &[], "arch stride");
    let mut a = architecture_json(8, 3);
    a["layers"][6]["order"] = serde_json::json!("HWC");
    let s = a.to_string();
    expect_err(&[("architecture", Some(&s))], &[], "arch flatten order");
    // Tensors.
    expect_err(
        &[],
        &[f32_tensor("conv1.weight", &[32, 3, 3, 3])],
        "conv1 shape",
    );
    expect_err(&[], &[f32_tensor("fc.weight", &[3, 65])], "fc shape");
    expect_err(&[], &[f32_tensor("conv6.bias", &[5])], "conv6 bias");
    expect_err(&[], &[f32_tensor("extra", &[1])], "extra tensor");
    expect_err(
        &[],
        &[("conv2.bias".into(), Dtype::F64, vec![32], vec![0u8; 32 * 8])],
        "dtype",
    );
    expect_err(
        &[],
        &[("conv2.bias".into(), Dtype::F16, vec![32], vec![0u8; 32 * 2])],
        "dtype f16",
    );
    let mut nan = f32_tensor("fc.bias", &[3]);
    nan.3[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    expect_err(&[], &[nan], "nan weight");
    // Missing tensor: rebuild without conv4.bias.
    let st = SafeTensors::deserialize(&good).unwrap();
    let (_, header) = SafeTensors::read_metadata(&good).unwrap();
    let views: Vec<(String, TensorView<'_>)> = st
        .tensors()
        .into_iter()
        .filter(|(k, _)| k != "conv4.bias")
        .collect();
    let bytes = safetensors::serialize(views, header.metadata().clone()).unwrap();
    assert!(CnnModel::from_bytes(&bytes, "mem", None).is_err());
    // Missing file.
    assert!(matches!(
        CnnModel::load("/nonexistent/cnn.safetensors", None),
        Err(Error::Io { .. })
    ));
}

#[test]
fn cnn_load_roundtrip_file() {
    let dir = std::env::temp_dir().join(format!("nlwfs_cnn_test_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    write_random_model(&path, 8, 3, 5, CnnMode::Cnn, HASH).unwrap();
    let m = CnnModel::load(&path, Some((8, 3, HASH))).unwrap();
    assert_eq!((m.n(), m.num_modes(), m.config_hash()), (8, 3, HASH));
    assert_eq!(m.metadata()["format"], FORMAT);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cnn_exported_quick_model() {
    let path = "/tmp/nlwfs_quick/models/cnn_mvm.safetensors";
    if !Path::new(path).exists() {
        eprintln!("skipped: {path} not present");
        return;
    }
    let m = CnnModel::load(path, None).unwrap();
    assert_eq!(m.mode(), CnnMode::CnnMvm);
    let (n, nm) = (m.n(), m.num_modes());
    // The expected form of the check passes with the file's own values.
    let hash = m.config_hash().to_string();
    CnnModel::load(path, Some((n, nm, &hash))).unwrap();
    let mut fwd = CnnForward::new(&m);
    let input: Vec<f32> = random_input(n, 9).iter().map(|v| v * 0.5).collect();
    let mut out = vec![0f32; nm];
    fwd.forward(&input, &mut out).unwrap();
    assert!(out.iter().all(|v| v.is_finite()));
    // Exact f64 reference on the real weights.
    let bytes = std::fs::read(path).unwrap();
    let want = reference(&bytes, n, &input);
    let scale = want.iter().fold(1e-6f64, |a, v| a.max(v.abs()));
    let err = out
        .iter()
        .zip(&want)
        .fold(0f64, |a, (g, w)| a.max((f64::from(*g) - w).abs()));
    assert!(err <= 1e-5 * scale, "err {err:e} scale {scale}");
}

/// `cargo test -p nlwfs-core --release cnn_latency -- --ignored --nocapture`
#[test]
#[ignore]
fn cnn_latency_paper_size() {
    let (n, m) = (64, 848);
    let bytes = random_model_bytes(n, m, 1, CnnMode::CnnMvm, HASH, &[], &[]).unwrap();
    let model = CnnModel::from_bytes(&bytes, "mem", None).unwrap();
    let input = random_input(n, 4);
    let mut out = vec![0f32; m];
    for isa in [Tier::Portable, Tier::Avx2, Tier::Avx512] {
        if !isa.available() {
            continue;
        }
        let mut fwd = CnnForward::with_isa(&model, isa);
        for _ in 0..50 {
            fwd.forward(&input, &mut out).unwrap();
        }
        let mut t: Vec<f64> = (0..500)
            .map(|_| {
                let t0 = std::time::Instant::now();
                fwd.forward(&input, &mut out).unwrap();
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(|a, b| a.total_cmp(b));
        println!(
            "cnn forward n={n} M={m} {isa:?}: p50 {:.0} us, p99 {:.0} us, min {:.0} us",
            t[t.len() / 2],
            t[t.len() * 99 / 100],
            t[0]
        );
    }
}
