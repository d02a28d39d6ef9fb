//! Latency of one batch-1 CNN forward pass, fp32 ([`CnnForward`]) vs int8
//! ([`CnnInt8Forward`], every available kernel set), at quick size (n = 32, M = 216) and paper
//! size (n = 64, M = 848), on random models (int8 calibration measured on random inputs).
//!
//! Run: `cargo bench -p nlwfs-core --bench cnn` (a filter such as `-- int8` selects variants).
//! Besides criterion's estimates, prints per-call p50 / p99 over 1000 timed calls per variant.

mod imp {
    use criterion::Criterion;
    use nlwfs_core::cnn::{
        random_int8_test_input, random_model_bytes_calibrated, CnnForward, CnnInt8Forward, CnnMode,
        CnnModel, FcWeights, Int8Options, Tier,
    };
    use std::hint::black_box;
    use std::time::{Duration, Instant};

    fn percentiles(mut f: impl FnMut()) -> (f64, f64) {
        for _ in 0..100 {
            f();
        }
        let mut t: Vec<f64> = (0..1000)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(|a, b| a.total_cmp(b));
        (t[t.len() / 2], t[t.len() * 99 / 100])
    }

    pub fn bench_cnn(c: &mut Criterion) {
        eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
        let mut summary = Vec::new();
        for (label, n, m) in [("quick_n32_m216", 32, 216), ("paper_n64_m848", 64, 848)] {
            let bytes = random_model_bytes_calibrated(n, m, 1, CnnMode::Cnn, "bench", 4)
                .expect("random model");
            let model = CnnModel::from_bytes(&bytes, "bench", None).expect("model");
            let x = random_int8_test_input(n, 7);
            let mut out = vec![0f32; m];
            let mut g = c.benchmark_group(format!("cnn_{label}"));
            g.warm_up_time(Duration::from_millis(300))
                .measurement_time(Duration::from_secs(2))
                .sample_size(30);

            let best = nlwfs_core::cpu::pick(nlwfs_core::cpu::FLOAT_TIERS, Tier::detect());
            let mut fp32 = vec![best];
            if best != Tier::Avx2 && Tier::Avx2.available() {
                fp32.push(Tier::Avx2);
            }
            for isa in fp32 {
                let mut f = CnnForward::with_isa(&model, isa);
                let name = format!("fp32_{isa:?}");
                let mut run = || f.forward(black_box(&x), black_box(&mut out)).expect("fwd");
                g.bench_function(&name, |b| b.iter(&mut run));
                summary.push((format!("{label} {name}"), percentiles(&mut run)));
            }
            let mut variants = Vec::new();
            for isa in [Tier::Amx, Tier::Avx512Vnni, Tier::Avx2] {
                if isa.available() {
                    for fc in FcWeights::ALL {
                        variants.push((isa, fc));
                    }
                }
            }
            // Portable only at quick size (slow).
            if n == 32 {
                variants.push((Tier::Portable, FcWeights::default()));
            }
            for (isa, fc) in variants {
                let opts = Int8Options {
                    fc,
                    ..Int8Options::default()
                };
                let mut f = CnnInt8Forward::with_options(&model, isa, opts).expect("int8");
                let fc = match fc {
                    FcWeights::Single => "fc1",
                    FcWeights::Int8Residual => "fc2",
                    FcWeights::Int4Residual => "fc84",
                };
                let name = format!("int8_{isa:?}_{fc}");
                let mut run = || f.forward(black_box(&x), black_box(&mut out)).expect("fwd");
                g.bench_function(&name, |b| b.iter(&mut run));
                summary.push((format!("{label} {name}"), percentiles(&mut run)));
            }
            g.finish();
        }
        println!("\nper-call latency over 1000 calls (us):");
        for (name, (p50, p99)) in summary {
            println!("  {name:44} p50 {p50:8.1}   p99 {p99:8.1}");
        }
    }

    criterion::criterion_group!(benches, bench_cnn);
}

criterion::criterion_main!(imp::benches);
