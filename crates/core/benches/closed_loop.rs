//! One full closed-loop iteration at paper size on one core: atmosphere step and render, DM,
//! residual RMS, sensor with photon noise (1e6 photons), Strehl, MVM, leaky integrator
//! (r0 = 10 cm, v = 5 m/s, alpha 0.55), with the MVM in fp32 (dense `R`), int16 (dense `R`)
//! and int16-factored (`G^-1 (A^T s)`, what `nlwfs reproduce` uses).
//!
//! Run: `cargo bench -p nlwfs-core --bench closed_loop`. Each criterion iteration is one loop
//! iteration: a sample of `k` iterations is a `run_with` of `k + FIXED` steps minus one of
//! `FIXED` steps, on a screen that keeps flowing (criterion's fit has no intercept, so the
//! per-run setup must cancel in the sample itself).

use criterion::{criterion_group, criterion_main, Criterion};
use nlwfs_core::atmosphere::Atmosphere;
use nlwfs_core::closed_loop::{LoopRunner, Reconstructor};
use nlwfs_core::mvm::{
    simulator_interaction_matrix, y_column_major_order, FactoredOptions, FastMvmOptions, Mvm,
    Precision,
};
use nlwfs_core::{SimConfig, Simulator};
use std::time::{Duration, Instant};

/// Steps of the run subtracted from every sample.
const FIXED: usize = 20;

fn bench(c: &mut Criterion) {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let base = SimConfig {
        r0_m: 0.1,
        wind_ms: 5.0,
        ..SimConfig::default()
    };
    let sim = Simulator::new(&base).expect("simulator");
    let a = simulator_interaction_matrix(&sim, 0.3).expect("interaction matrix");
    let mvm = Mvm::with_alpha(a, 0.55).expect("mvm");
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).expect("order");
    let mut recs: Vec<(&str, Box<dyn Reconstructor>)> = Vec::new();
    for (name, precision) in [("mvm_f32", Precision::F32), ("mvm_i16", Precision::I16)] {
        let opts = FastMvmOptions {
            precision,
            ..FastMvmOptions::default()
        };
        recs.push((name, Box::new(mvm.fast(opts).expect("fast mvm"))));
    }
    let f = mvm
        .factored(Some(&order), FactoredOptions::default())
        .expect("factored");
    recs.push(("mvm_int16_factored", Box::new(f)));
    // One core, as the target (rayon is not used inside one iteration, but be sure).
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let mut g = c.benchmark_group("closed_loop_paper");
    g.warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(5))
        .sample_size(20);
    for (name, rec) in recs.iter_mut() {
        // Every sample restarts the integrator from a flat DM on the flowing screen; the work
        // per step does not depend on how far the loop has closed.
        let mut atm = Atmosphere::new(&base, 1).expect("atmosphere");
        g.bench_function(format!("iteration_{name}"), |b| {
            b.iter_custom(|iters| {
                let mut run = |steps: usize| {
                    let cfg = SimConfig {
                        iterations: steps,
                        ..base.clone()
                    };
                    let runner = LoopRunner::new(&sim, &cfg, Some(1e6)).expect("runner");
                    let t0 = Instant::now();
                    pool.install(|| runner.run_with(&mut atm, rec.as_mut(), 0, 0))
                        .expect("loop");
                    t0.elapsed()
                };
                // The marginal cost of `iters` steps: a run of `iters + FIXED` steps minus one
                // of `FIXED`, so that the per-run setup (buffers, first touches) cancels.
                let long = run(iters as usize + FIXED);
                long.saturating_sub(run(FIXED))
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
