use super::int8::{fc4_portable, pack_int4_rows, FC4_GROUP};
use super::*;

const HASH: &str = "0123456789abcdef";

fn calibrated(n: usize, m: usize, seed: u64) -> CnnModel {
    let bytes = random_model_bytes_calibrated(n, m, seed, CnnMode::Cnn, HASH, 8).unwrap();
    CnnModel::from_bytes(&bytes, "mem", None).unwrap()
}

fn rel_rms(a: &[f32], b: &[f32]) -> f64 {
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
        .sum();
    let den: f64 = b.iter().map(|&y| f64::from(y).powi(2)).sum();
    (num / den).sqrt()
}

fn all_options() -> Vec<Int8Options> {
    let mut v = Vec::new();
    for clip in [Int8Clip::Absmax, Int8Clip::Percentile] {
        for fc in FcWeights::ALL {
            v.push(Int8Options { clip, fc });
        }
    }
    v
}

/// The int8 kernel sets that run at the selected tier (each once).
fn available_isas() -> Vec<Tier> {
    Tier::all_available()
        .into_iter()
        .filter(|t| crate::cpu::CNN_INT8_TIERS.contains(t))
        .collect()
}

#[test]
fn reference_activations_match_fp32_forward() {
    let model = calibrated(9, 7, 1);
    let x = random_int8_test_input(9, 5);
    let acts = reference_activations(&model, &x).unwrap();
    assert_eq!(acts.len(), CALIBRATION_POINTS.len());
    let mut out = vec![0f32; 7];
    CnnForward::with_isa(&model, Tier::Portable)
        .forward(&x, &mut out)
        .unwrap();
    assert!(rel_rms(&acts[7], &out) < 1e-5, "{:?} {:?}", acts[7], out);
    assert_eq!(acts[1].len(), 9 * 9 * CHANNELS);
    assert_eq!(acts[3].len(), 5 * 5 * CHANNELS);
    assert_eq!(acts[6].len(), 4 * 5 * 5);
}

#[test]
fn isa_detection_is_consistent() {
    let d = Tier::detect();
    assert!(d.available());
    assert!(Tier::Portable.available());
    let model = calibrated(8, 3, 2);
    for isa in Tier::ALL {
        let f = CnnInt8Forward::with_isa(&model, isa).unwrap();
        // The highest int8 kernel set at or below the request and the selected tier.
        let want = crate::cpu::pick(crate::cpu::CNN_INT8_TIERS, isa.min(Tier::detect()));
        assert_eq!(f.isa(), want, "{isa}");
        assert!(crate::cpu::CNN_INT8_TIERS.contains(&f.isa()));
    }
    eprintln!("int8 ISAs available: {:?}", available_isas());
}

#[test]
fn all_isas_bit_identical() {
    let isas = available_isas();
    for (n, m, seed) in [(8, 5, 3), (9, 4, 4), (16, 33, 5), (32, 216, 6), (33, 7, 7)] {
        let model = calibrated(n, m, seed);
        for opts in all_options() {
            let mut fwds: Vec<CnnInt8Forward> = isas
                .iter()
                .map(|&i| CnnInt8Forward::with_options(&model, i, opts).unwrap())
                .collect();
            let mut inputs: Vec<Vec<f32>> =
                (0..4).map(|s| random_int8_test_input(n, 77 + s)).collect();
            // Saturation (beyond the input clip), zeros, extremes.
            inputs.push(inputs[0].iter().map(|v| v * 3.0).collect());
            inputs.push(vec![0.0; 2 * n * n]);
            inputs.push(
                (0..2 * n * n)
                    .map(|i| if i % 3 == 0 { 1e30 } else { -1e30 })
                    .collect(),
            );
            for x in &inputs {
                let outs: Vec<Vec<u32>> = fwds
                    .iter_mut()
                    .map(|f| {
                        let mut o = vec![0f32; m];
                        f.forward(x, &mut o).unwrap();
                        o.iter().map(|v| v.to_bits()).collect()
                    })
                    .collect();
                for (k, o) in outs.iter().enumerate().skip(1) {
                    assert_eq!(
                        o, &outs[0],
                        "n={n} {opts:?}: {:?} differs from portable",
                        isas[k]
                    );
                }
                // Internal activations too.
                for f in &fwds[1..] {
                    assert_eq!(f.a, fwds[0].a);
                    assert_eq!(f.c, fwds[0].c);
                    assert_eq!(f.feat, fwds[0].feat);
                    assert_eq!(f.acc, fwds[0].acc);
                }
            }
        }
    }
}

#[test]
fn amx_bit_identical_to_portable_and_vnni() {
    if !Tier::Amx.available() {
        eprintln!("AMX not available (CPU, OS or permission); amx test skipped");
        return;
    }
    // 64 and 32: full tile blocks; 17 (conv2 blocks overlap, conv3..5 at 9 < 16 rows), 10
    // (5 rows), 33 (odd: a lone last block, the stride-2 reads past the buffer end).
    for (n, m, seed) in [
        (64, 848, 21),
        (32, 216, 22),
        (17, 9, 23),
        (10, 6, 24),
        (33, 5, 25),
    ] {
        let model = calibrated(n, m, seed);
        for fc in FcWeights::ALL {
            let opts = Int8Options {
                fc,
                ..Int8Options::default()
            };
            let mut fwds: Vec<CnnInt8Forward> = [Tier::Portable, Tier::Avx512Vnni, Tier::Amx]
                .into_iter()
                .map(|i| CnnInt8Forward::with_options(&model, i, opts).unwrap())
                .collect();
            assert_eq!(fwds[2].isa(), Tier::Amx);
            let mut inputs: Vec<Vec<f32>> =
                (0..3).map(|s| random_int8_test_input(n, 300 + s)).collect();
            inputs.push(inputs[0].iter().map(|v| v * 4.0).collect());
            for x in &inputs {
                let outs: Vec<Vec<u32>> = fwds
                    .iter_mut()
                    .map(|f| {
                        let mut o = vec![0f32; m];
                        f.forward(x, &mut o).unwrap();
                        o.iter().map(|v| v.to_bits()).collect()
                    })
                    .collect();
                assert_eq!(
                    outs[2], outs[0],
                    "n={n} {opts:?}: amx differs from portable"
                );
                assert_eq!(outs[2], outs[1], "n={n} {opts:?}: amx differs from vnni");
                for f in &fwds[..2] {
                    assert_eq!(f.b, fwds[2].b, "n={n}: conv2 output differs");
                    assert_eq!(f.c, fwds[2].c, "n={n}: conv5 output differs");
                    assert_eq!(f.d, fwds[2].d, "n={n}: conv4 output differs");
                    assert_eq!(f.feat, fwds[2].feat);
                }
            }
        }
    }
}

#[test]
fn amx_requantisation_saturates_like_portable() {
    // Huge multipliers: f32(acc) * m beyond 2^31 or infinite must give 255 (or 0).
    if !Tier::Amx.available() {
        eprintln!("AMX not available (CPU, OS or permission); amx test skipped");
        return;
    }
    let (n, m) = (32, 20);
    let model = calibrated(n, m, 31);
    let mut fwds: Vec<CnnInt8Forward> = [Tier::Portable, Tier::Avx512Vnni, Tier::Amx]
        .into_iter()
        .map(|i| CnnInt8Forward::with_isa(&model, i).unwrap())
        .collect();
    for scale in [None, Some(1e3f32), Some(1e30)] {
        for f in &mut fwds {
            for q in &mut f.conv[1..] {
                if let Some(s) = scale {
                    for (o, v) in q.mult.iter_mut().enumerate() {
                        if o % 3 != 1 {
                            *v *= s;
                        }
                    }
                }
            }
        }
        let x = random_int8_test_input(n, 41);
        let outs: Vec<Vec<u32>> = fwds
            .iter_mut()
            .map(|f| {
                let mut o = vec![0f32; m];
                f.forward(&x, &mut o).unwrap();
                o.iter().map(|v| v.to_bits()).collect()
            })
            .collect();
        assert_eq!(
            outs[2], outs[0],
            "scale {scale:?}: amx differs from portable"
        );
        assert_eq!(
            outs[1], outs[0],
            "scale {scale:?}: vnni differs from portable"
        );
        assert_eq!(fwds[2].b, fwds[0].b);
        assert_eq!(fwds[2].c, fwds[0].c);
        if scale == Some(1e30) {
            assert!(fwds[0].b.contains(&255));
        }
    }
}

#[test]
fn int8_close_to_fp32_on_random_model() {
    for (n, m, seed) in [(16, 40, 11), (32, 216, 12)] {
        let model = calibrated(n, m, seed);
        let mut f32fwd = CnnForward::new(&model);
        for opts in all_options() {
            let mut q = CnnInt8Forward::with_options(&model, Tier::detect(), opts).unwrap();
            let (mut num, mut den) = (0f64, 0f64);
            for s in 0..16 {
                // Not the calibration inputs (seeds 1000..).
                let x = random_int8_test_input(n, 5000 + s);
                let mut a = vec![0f32; m];
                let mut b = vec![0f32; m];
                f32fwd.forward(&x, &mut a).unwrap();
                q.forward(&x, &mut b).unwrap();
                let r = rel_rms(&b, &a);
                num += r * r;
                den += 1.0;
            }
            let r = (num / den).sqrt();
            eprintln!("random model n={n} M={m} {opts:?}: int8 vs fp32 relative RMS {r:.4}");
            // Measured 0.020 (n = 32, absmax) .. 0.041 (n = 16, percentile).
            assert!(r < 0.06, "n={n} {opts:?}: relative RMS {r}");
        }
    }
}

#[test]
fn forward_rejects_bad_input() {
    let model = calibrated(8, 5, 13);
    let mut f = CnnInt8Forward::new(&model).unwrap();
    let mut out = vec![0f32; 5];
    assert!(f.forward(&[0.0; 127], &mut out).is_err());
    assert!(f.forward(&[0.0; 128], &mut [0.0; 4]).is_err());
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut x = vec![0.1; 128];
        x[77] = bad;
        out.fill(42.0);
        assert!(matches!(f.forward(&x, &mut out), Err(Error::NonFinite(_))));
        assert!(out.iter().all(|&v| v == 42.0));
    }
    assert!(f.forward(&[0.1; 128], &mut out).is_ok());
    assert!(out.iter().all(|v| v.is_finite()));
}

#[test]
fn unusable_calibration_is_an_error() {
    let good = calibrated(8, 5, 14);
    let text = good.metadata()["int8_calibration"].clone();
    let with = |calib: Option<&str>| {
        let bytes = random_model_bytes(
            8,
            5,
            14,
            CnnMode::Cnn,
            HASH,
            &[("int8_calibration", calib)],
            &[],
        )
        .unwrap();
        CnnModel::from_bytes(&bytes, "mem", None).unwrap()
    };
    assert!(CnnInt8Forward::new(&with(Some(&text))).is_ok());
    // Missing, empty, no points, a missing point.
    assert!(CnnInt8Forward::new(&with(None)).is_err());
    assert!(CnnInt8Forward::new(&with(Some("{\"points\": []}"))).is_err());
    assert!(CnnInt8Forward::new(&with(Some("{}"))).is_err());
    assert!(CnnInt8Forward::new(&with(Some("[1, 2]"))).is_err());
    let v: Value = serde_json::from_str(&text).unwrap();
    for (point, key, val) in [
        ("conv3", "scale", serde_json::json!(0.0)),
        ("conv3", "scale", serde_json::json!(-1.0)),
        ("input", "scale", serde_json::json!("nan")),
        ("conv6", "percentile", serde_json::json!(-2.0)),
        ("conv1", "percentile", serde_json::json!(null)),
        ("conv2", "name", serde_json::json!("conv7")),
        ("conv5", "percentile", serde_json::json!(1e300)),
        ("conv4", "absmax", serde_json::json!(-3.0)),
        ("conv1", "absmax", serde_json::json!("x")),
    ] {
        let mut w = v.clone();
        for p in w["points"].as_array_mut().unwrap() {
            if p["name"] == point {
                p[key] = val.clone();
            }
        }
        let clip = if key == "percentile" {
            Int8Clip::Percentile
        } else {
            Int8Clip::Absmax
        };
        let opts = Int8Options {
            clip,
            ..Int8Options::default()
        };
        let r = CnnInt8Forward::with_options(&with(Some(&w.to_string())), Tier::Portable, opts);
        assert!(r.is_err(), "{point}.{key} = {val} accepted");
    }
    // Absmax is still fine when only the percentile is bad.
    let mut w = v.clone();
    for p in w["points"].as_array_mut().unwrap() {
        p["percentile"] = serde_json::json!(-1.0);
    }
    let m = with(Some(&w.to_string()));
    assert!(CnnInt8Forward::with_options(&m, Tier::Portable, Int8Options::default()).is_ok());
    assert!(CnnInt8Forward::with_options(
        &m,
        Tier::Portable,
        Int8Options {
            clip: Int8Clip::Percentile,
            ..Int8Options::default()
        }
    )
    .is_err());
}

#[test]
fn all_zero_weights_and_dead_layers_work() {
    // conv4 all zero: its output is relu(bias) only; a calibration of 0 with scale 1 (the
    // export's convention for an all-zero tensor) must still quantise.
    let n = 8;
    let zeros = vec![0u8; 32 * 32 * 9 * 4];
    let t = (
        "conv4.weight".to_string(),
        Dtype::F32,
        vec![32, 32, 3, 3],
        zeros,
    );
    let bytes =
        random_model_bytes(n, 3, 15, CnnMode::Cnn, HASH, &[], std::slice::from_ref(&t)).unwrap();
    let model = CnnModel::from_bytes(&bytes, "mem", None).unwrap();
    let calib = calibration_json(&model, [random_int8_test_input(n, 1).as_slice()], 99.99).unwrap();
    let bytes = random_model_bytes(
        n,
        3,
        15,
        CnnMode::Cnn,
        HASH,
        &[("int8_calibration", Some(&calib))],
        &[t],
    )
    .unwrap();
    let model = CnnModel::from_bytes(&bytes, "mem", None).unwrap();
    let mut outs = Vec::new();
    for isa in available_isas() {
        let mut f = CnnInt8Forward::with_isa(&model, isa).unwrap();
        let mut o = vec![0f32; 3];
        f.forward(&random_int8_test_input(n, 2), &mut o).unwrap();
        assert!(o.iter().all(|v| v.is_finite()));
        outs.push(o);
    }
    assert!(outs.windows(2).all(|w| w[0] == w[1]));
}

/// int8 vs fp32 on a trained model and real frames. Run with
/// `NLWFS_INT8_MODEL=model.safetensors NLWFS_INT8_FRAMES=frames.f32 [NLWFS_INT8_LINEAR=rs.f32]
/// cargo test --release -p nlwfs-core int8_trained -- --ignored --nocapture`; `frames.f32` is
/// raw little-endian f32 frames `[2, n, n]`, the optional `rs.f32` the MVM term `R s` (`M`
/// floats per frame) for the error relative to the full cnn+mvm estimate.
#[test]
#[ignore]
fn int8_trained_model_accuracy() {
    let (Ok(mp), Ok(fp)) = (
        std::env::var("NLWFS_INT8_MODEL"),
        std::env::var("NLWFS_INT8_FRAMES"),
    ) else {
        eprintln!("NLWFS_INT8_MODEL / NLWFS_INT8_FRAMES not set; skipped");
        return;
    };
    let model = CnnModel::load(&mp, None).unwrap();
    let (n, m) = (model.n(), model.num_modes());
    let read = |p: &str| -> Vec<f32> {
        std::fs::read(p)
            .unwrap()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    let frames = read(&fp);
    let lin = std::env::var("NLWFS_INT8_LINEAR").ok().map(|p| read(&p));
    let count = frames.len() / (2 * n * n);
    let mut fwd = CnnForward::new(&model);
    {
        // Error from the input quantisation alone (fp32 network on dequantised input).
        let sin = calibration_clips(&model, Int8Clip::Percentile).unwrap()[0] as f32 / 127.0;
        let (mut e2, mut r2) = (0f64, 0f64);
        for i in 0..count {
            let x = &frames[i * 2 * n * n..(i + 1) * 2 * n * n];
            let xq: Vec<f32> = x
                .iter()
                .map(|v| (v / sin).clamp(-127.0, 127.0).round_ties_even() * sin)
                .collect();
            let mut a = vec![0f32; m];
            let mut b = vec![0f32; m];
            fwd.forward(x, &mut a).unwrap();
            fwd.forward(&xq, &mut b).unwrap();
            for j in 0..m {
                e2 += (f64::from(b[j]) - f64::from(a[j])).powi(2);
                r2 += f64::from(a[j]).powi(2);
            }
        }
        eprintln!(
            "input quantisation alone: relative RMS {:.4}",
            (e2 / r2).sqrt()
        );
    }
    for opts in all_options() {
        let mut q = CnnInt8Forward::with_options(&model, Tier::detect(), opts).unwrap();
        let (mut e2, mut r2, mut t2, mut per) = (0f64, 0f64, 0f64, Vec::new());
        for i in 0..count {
            let x = &frames[i * 2 * n * n..(i + 1) * 2 * n * n];
            let mut a = vec![0f32; m];
            let mut b = vec![0f32; m];
            fwd.forward(x, &mut a).unwrap();
            q.forward(x, &mut b).unwrap();
            per.push(rel_rms(&b, &a));
            for j in 0..m {
                let d = f64::from(b[j]) - f64::from(a[j]);
                e2 += d * d;
                r2 += f64::from(a[j]).powi(2);
                if let Some(l) = &lin {
                    t2 += (f64::from(a[j]) + f64::from(l[i * m + j])).powi(2);
                }
            }
        }
        per.sort_by(f64::total_cmp);
        eprintln!(
            "{opts:?} ({:?}): {count} frames, int8 vs fp32 relative RMS of the CNN output \
             {:.4} (per-frame median {:.4}, p90 {:.4}){}",
            q.isa(),
            (e2 / r2).sqrt(),
            per[per.len() / 2],
            per[per.len() * 9 / 10],
            if lin.is_some() {
                format!(
                    ", relative to the full cnn+mvm estimate {:.4}",
                    (e2 / t2).sqrt()
                )
            } else {
                String::new()
            }
        );
    }
}

/// Runs the blocks in reverse order on scoped threads, several at once.
struct ScopedReverse;

impl BlockRunner for ScopedReverse {
    fn run(&self, blocks: usize, f: &(dyn Fn(usize) + Sync)) {
        std::thread::scope(|s| {
            for b in (0..blocks).rev() {
                s.spawn(move || f(b));
            }
        });
    }
}

/// The layers a runner shares (the fc; with VNNI or AMX also conv3..conv5, AMX tiles or VNNI
/// per block) give the bits of one thread, however the blocks are spread.
#[test]
fn shared_layers_on_other_threads_give_the_same_bits() {
    // 216 modes, two-term fc: 432 rows, 7 blocks of FC_BLOCK_ROWS (the last one partial);
    // n = 33: 17 feature rows, 5 conv blocks (the last one partial).
    for (n, m) in [(32, 216), (33, 7)] {
        let model = calibrated(n, m, 9);
        let x = random_int8_test_input(n, 3);
        for isa in available_isas() {
            for opts in all_options() {
                let mut f = CnnInt8Forward::with_options(&model, isa, opts).unwrap();
                let mut g = f.clone();
                let (mut a, mut b) = (vec![0f32; m], vec![0f32; m]);
                f.forward(&x, &mut a).unwrap();
                g.forward_with(&x, &mut b, Some(&ScopedReverse)).unwrap();
                assert_eq!(a, b, "{isa:?} {opts:?}");
                assert_eq!(f.c, g.c);
                assert_eq!(f.d, g.d);
                assert_eq!(f.feat, g.feat);
                assert!(a.iter().any(|&v| v != 0.0));
            }
        }
    }
}

/// The AVX-512 input quantisation gives the portable bytes, ties and clamping included.
#[cfg(target_arch = "x86_64")]
#[test]
fn vector_input_quantisation_matches_portable() {
    if !Tier::Avx512Vnni.available() {
        return;
    }
    let s = 0.0123f32;
    // Every half step from -140 to 140 (ties), a sweep between them, extremes, signed zeros;
    // 37 values per row so that the scalar remainder runs too.
    let mut v: Vec<f32> = (-280..=280).map(|k| k as f32 * 0.5 * s).collect();
    v.extend((0..500).map(|k| (k as f32 * 0.7331).sin() * 130.0 * s));
    v.extend([
        0.0,
        -0.0,
        1e30,
        -1e30,
        f32::MAX,
        -f32::MAX,
        1e-30,
        s * 127.5,
        -s * 127.5,
    ]);
    for row in v.chunks(37) {
        let ry: Vec<f32> = row.iter().rev().map(|x| -x).collect();
        let mut got = vec![0u8; 2 * row.len()];
        // SAFETY: AVX-512 VNNI (hence F/BW) is available (checked above).
        unsafe { super::int8_x86::quantise_row_avx512(row, &ry, s, &mut got) };
        for (k, (&a, &b)) in row.iter().zip(&ry).enumerate() {
            assert_eq!(got[2 * k], super::int8::quantise_input(a, s), "{a}");
            assert_eq!(got[2 * k + 1], super::int8::quantise_input(b, s), "{b}");
        }
    }
}

/// The fc output error of each weight storage, against the exact fc of the same int8
/// features: about the weight step, `s1 / 2` (one int8 term), `s1 / 28` (int4 residual),
/// `s1 / 508` (int8 residual), relative to the step of one term.
#[test]
fn fc_storage_error_follows_its_weight_step() {
    let (n, m) = (32, 216);
    let model = calibrated(n, m, 31);
    let h = feature_size(n);
    let k = HEAD_CHANNELS * h * h;
    let mut err = Vec::new();
    for fc in FcWeights::ALL {
        let opts = Int8Options {
            fc,
            ..Int8Options::default()
        };
        let s6 = calibration_clips(&model, opts.clip).unwrap()[6] / 255.0;
        let mut q = CnnInt8Forward::with_options(&model, Tier::detect(), opts).unwrap();
        let (mut e2, mut r2) = (0f64, 0f64);
        for s in 0..8 {
            let x = random_int8_test_input(n, 7000 + s);
            let mut out = vec![0f32; m];
            q.forward(&x, &mut out).unwrap();
            assert!(q.feat[..k].iter().any(|&v| v > 0), "dead features");
            for (r, &o) in out.iter().enumerate() {
                let w = &model.fc_w[r * k..(r + 1) * k];
                let dot: f64 = w
                    .iter()
                    .zip(&q.feat)
                    .map(|(&w, &f)| f64::from(w) * f64::from(f))
                    .sum();
                let exact = s6 * dot + f64::from(model.fc_b[r]);
                e2 += (f64::from(o) - exact).powi(2);
                r2 += exact * exact;
            }
        }
        let e = (e2 / r2).sqrt();
        eprintln!("{fc:?}: fc relative RMS error {e:.3e}");
        err.push(e);
    }
    let [single, int8r, int4r] = [err[0], err[1], err[2]];
    // Expected ratio single / int4 residual: about 14 (the ratio of their steps).
    assert!(
        int4r < single / 8.0,
        "int4 residual {int4r:e} vs single {single:e}"
    );
    assert!(
        int4r > single / 30.0,
        "int4 residual {int4r:e} suspiciously small"
    );
    assert!(
        int8r < int4r / 4.0,
        "int8 residual {int8r:e} vs int4 {int4r:e}"
    );
}

/// The packed int4 rows hold every value of `[-7, 7]` at its place (nibble `q + 8`), and the
/// padding reads as zero.
#[test]
fn int4_rows_pack_every_value_in_place() {
    let kp = 2 * FC4_GROUP;
    let row: Vec<i8> = (0..kp - 5).map(|j| (j % 15) as i8 - 7).collect();
    let packed = pack_int4_rows(std::slice::from_ref(&row), kp);
    assert_eq!(packed.len(), kp / 2);
    for j in 0..kp {
        let (g, i) = (j / FC4_GROUP, j % FC4_GROUP);
        let byte = packed[g * FC4_GROUP / 2 + i % (FC4_GROUP / 2)];
        let nib = if i < FC4_GROUP / 2 {
            byte & 15
        } else {
            byte >> 4
        };
        let want = row.get(j).copied().unwrap_or(0);
        assert_eq!(nib as i8 - 8, want, "weight {j}");
    }
    // The kernels agree with the unpacked dot product, offset included.
    let x: Vec<u8> = (0..kp).map(|j| ((j * 97) % 256) as u8).collect();
    let offset = 8 * x.iter().map(|&v| i32::from(v)).sum::<i32>();
    let want: i32 = row
        .iter()
        .zip(&x)
        .map(|(&w, &v)| i32::from(w) * i32::from(v))
        .sum();
    let mut acc = [0i32];
    fc4_portable(&packed, &x, offset, &mut acc);
    assert_eq!(acc[0], want);
    #[cfg(target_arch = "x86_64")]
    {
        if Tier::Avx2.available() {
            let mut a = [0i32];
            // SAFETY: AVX2 is available.
            unsafe { super::int8_x86::fc4_avx2(&packed, &x, offset, &mut a) };
            assert_eq!(a[0], want);
        }
        if Tier::Avx512Vnni.available() {
            let mut a = [0i32];
            // SAFETY: AVX-512 VNNI is available.
            unsafe { super::int8_x86::fc4_vnni(&packed, &x, offset, &mut a) };
            assert_eq!(a[0], want);
        }
    }
}
