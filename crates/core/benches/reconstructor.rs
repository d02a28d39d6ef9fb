//! Latency of the whole real-time reconstructor (normalised differences in, coefficients out)
//! at quick (32 px, 216 modes) and paper (64 px, 848 modes) size: MVM alone and CNN+MVM, fp32
//! and int8 CNN, 1 and 2 threads. Random weights (latency does not depend on their values),
//! except the factored MVM (paper size), built from the paper simulator's interaction matrix.
//!
//! Run: `cargo bench -p nlwfs-core --bench reconstructor`
//! Besides criterion's estimates, prints per-call p50 / p99 / p99.9 over 5000 timed calls.

use criterion::Criterion;
use nlwfs_core::cnn::{random_model_bytes_calibrated, CnnMode, CnnModel};
use nlwfs_core::grid::Grid;
use nlwfs_core::mvm::{
    simulator_interaction_matrix, y_column_major_order, FactoredMvm, FactoredOptions, Mvm,
    Precision,
};
use nlwfs_core::reconstructor::{CnnPrecision, MvmWeights, ReconstructorSpec};
use nlwfs_core::{SimConfig, Simulator};
use std::hint::black_box;
use std::sync::Arc;
use std::time::{Duration, Instant};

fn percentiles(mut f: impl FnMut()) -> [f64; 3] {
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
    [
        t[t.len() / 2],
        t[t.len() * 99 / 100],
        t[t.len() * 999 / 1000],
    ]
}

/// The factored MVM of the paper system (alpha 0.55).
fn paper_factored() -> Arc<FactoredMvm> {
    let sim = Simulator::new(&SimConfig::default()).expect("simulator");
    let a = simulator_interaction_matrix(&sim, 0.3).expect("interaction matrix");
    let mvm = Mvm::with_alpha(a, 0.55).expect("mvm");
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).expect("order");
    Arc::new(
        mvm.factored(Some(&order), FactoredOptions::default())
            .expect("factored"),
    )
}

fn bench(c: &mut Criterion) {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let mut summary = Vec::new();
    let factored = paper_factored();
    for (label, n, m) in [("quick", 32usize, 216usize), ("paper", 64, 848)] {
        let mask = Grid::new(n, 1.0).circular_mask(1.0);
        let nv = mask.iter().filter(|&&b| b).count();
        let n_meas = 2 * nv;
        let r: Vec<f32> = (0..m * n_meas)
            .map(|i| ((i * 2_654_435_761usize) % 1000) as f32 * 2e-5 - 0.01)
            .collect();
        let r = Arc::new(r);
        let bytes = random_model_bytes_calibrated(n, m, 1, CnnMode::CnnMvm, "bench", 2)
            .expect("model bytes");
        let model = Arc::new(CnnModel::from_bytes(&bytes, "bench", None).expect("model"));
        let map: Vec<f32> = (0..2 * n * n)
            .map(|i| {
                if mask[i % (n * n)] {
                    ((i * 37) % 101) as f32 / 250.0 - 0.2
                } else {
                    0.0
                }
            })
            .collect();
        let mut out = vec![0f32; m];
        let mut g = c.benchmark_group(format!("reconstructor_{label}"));
        g.warm_up_time(Duration::from_millis(500))
            .measurement_time(Duration::from_secs(2))
            .sample_size(30);
        let mut variants: Vec<(&str, bool, CnnPrecision, Precision, bool)> = vec![
            ("mvm_f32", false, CnnPrecision::Fp32, Precision::F32, false),
            (
                "cnn_mvm_fp32",
                true,
                CnnPrecision::Fp32,
                Precision::F32,
                false,
            ),
            (
                "cnn_mvm_int8_mvm_i16",
                true,
                CnnPrecision::Int8,
                Precision::I16,
                false,
            ),
            (
                "cnn_mvm_int8_mvm_i8",
                true,
                CnnPrecision::Int8,
                Precision::I8,
                false,
            ),
        ];
        if label == "paper" {
            variants.push((
                "mvm_factored",
                false,
                CnnPrecision::Int8,
                Precision::I16,
                true,
            ));
            variants.push((
                "cnn_mvm_int8_mvm_factored",
                true,
                CnnPrecision::Int8,
                Precision::I16,
                true,
            ));
        }
        for (name, with_cnn, prec, mvm_prec, fact) in variants {
            for threads in [1, 2] {
                let w = MvmWeights {
                    r: r.clone(),
                    n_act: m,
                    n_meas,
                    precision: mvm_prec,
                    factored: fact.then(|| factored.clone()),
                };
                let cnn = with_cnn.then(|| model.clone());
                let spec = match ReconstructorSpec::new(n, cnn, Some(w), prec, threads) {
                    Ok(s) => s,
                    Err(e) => {
                        println!("skipping {label} {name} {threads}t: {e}");
                        continue;
                    }
                };
                let mut rec = spec.build().expect("build");
                let id = format!("{name}_{threads}t");
                let mut run = || {
                    rec.reconstruct(black_box(&map), black_box(&mut out))
                        .expect("reconstruct")
                };
                g.bench_function(&id, |b| b.iter(&mut run));
                summary.push((format!("{label} {id}"), percentiles(&mut run)));
            }
        }
        g.finish();
    }
    println!("\nper-call latency over 5000 calls (us):");
    for (name, [p50, p99, p999]) in summary {
        println!("  {name:40} p50 {p50:8.1}   p99 {p99:8.1}   p99.9 {p999:8.1}");
    }
}

criterion::criterion_group!(benches, bench);
criterion::criterion_main!(benches);
