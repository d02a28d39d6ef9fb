//! Latency of the batch-1 MVM `c = R s` at paper scale (848 x 6456), random R.
//!
//! Run: `cargo bench -p nlwfs-core --bench mvm`
//! Besides criterion's estimates, prints per-call p50 / p99 over 5000 timed calls per variant.

mod imp {
    use criterion::Criterion;
    use nlwfs_core::mvm::{FastMvm, FastMvmOptions, Isa, Precision};
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::hint::black_box;
    use std::time::{Duration, Instant};

    const N_ACT: usize = 848;
    const N_MEAS: usize = 6456;

    fn data() -> (Vec<f32>, Vec<f32>) {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let r = (0..N_ACT * N_MEAS)
            .map(|_| rng.random::<f32>() * 0.02 - 0.01)
            .collect();
        let s = (0..N_MEAS)
            .map(|_| rng.random::<f32>() * 0.2 - 0.1)
            .collect();
        (r, s)
    }

    fn percentiles(mut f: impl FnMut()) -> (f64, f64) {
        for _ in 0..500 {
            f();
        }
        let mut t: Vec<f64> = (0..5000)
            .map(|_| {
                let t0 = Instant::now();
                f();
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(|a, b| a.total_cmp(b));
        (t[t.len() / 2], t[t.len() * 99 / 100])
    }

    pub fn bench_mvm(c: &mut Criterion) {
        let (r, s) = data();
        let mut out = vec![0.0f32; N_ACT];
        let mut g = c.benchmark_group("mvm_848x6456");
        g.warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(2))
            .sample_size(50);
        let mut summary = Vec::new();

        // Baseline: faer's GEMV on the same fp32 matrix.
        let rm = faer::MatRef::from_row_major_slice(&r, N_ACT, N_MEAS);
        let sm = faer::MatRef::from_column_major_slice(&s, N_MEAS, 1);
        let mut om = faer::Mat::<f32>::zeros(N_ACT, 1);
        for (name, par) in [
            ("faer_f32_seq", faer::Par::Seq),
            ("faer_f32_rayon2", faer::Par::rayon(2)),
        ] {
            let mut run = || {
                faer::linalg::matmul::matmul(
                    om.as_mut(),
                    faer::Accum::Replace,
                    rm,
                    black_box(sm),
                    1.0,
                    par,
                )
            };
            g.bench_function(name, |b| b.iter(&mut run));
            summary.push((name.to_string(), percentiles(&mut run)));
        }

        let best = Isa::detect();
        let mut variants = vec![];
        for p in [Precision::F32, Precision::I16, Precision::I8] {
            for threads in [1, 2] {
                variants.push((p, threads, best, true));
                // Same, with a fixed pass direction (no L2 reuse from call to call).
                variants.push((p, threads, best, false));
            }
        }
        if best != Isa::Avx2 && Isa::Avx2.available() {
            for p in [Precision::F32, Precision::I16, Precision::I8] {
                variants.push((p, 1, Isa::Avx2, true));
            }
        }
        for (p, threads, isa, alternate) in variants {
            let opts = FastMvmOptions {
                precision: p,
                threads,
                isa: Some(isa),
                alternate,
                ..FastMvmOptions::default()
            };
            let m = FastMvm::new(&r, N_ACT, N_MEAS, opts).expect("applier");
            let dir = if alternate { "" } else { "_fixeddir" };
            let name = format!("{p:?}_{isa:?}_{threads}t{dir}");
            let mut run = || m.apply(black_box(&s), black_box(&mut out)).expect("apply");
            g.bench_function(&name, |b| b.iter(&mut run));
            let pct = percentiles(&mut run);
            let share = if threads == 2 {
                format!(", worker share {:.2}", m.worker_share())
            } else {
                String::new()
            };
            summary.push((
                format!("{name} ({:.1} MB{share})", m.weight_bytes() as f64 / 1e6),
                pct,
            ));
        }
        g.finish();
        println!("\nper-call latency over 5000 calls (us):");
        for (name, (p50, p99)) in summary {
            println!("  {name:58} p50 {p50:8.1}   p99 {p99:8.1}");
        }
    }

    criterion::criterion_group!(benches, bench_mvm);
}

criterion::criterion_main!(imp::benches);
