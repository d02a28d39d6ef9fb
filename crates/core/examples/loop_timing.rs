//! Time per closed-loop iteration at paper size on one core, MVM in fp32, int16 and
//! int16-factored (the best of `reps` runs of 300 iterations each):
//! `cargo run --release -p nlwfs-core --example loop_timing -- [reps]`.
use nlwfs_core::closed_loop::{LoopRunner, Reconstructor};
use nlwfs_core::mvm::{
    simulator_interaction_matrix, y_column_major_order, FactoredOptions, FastMvmOptions, Mvm,
    Precision,
};
use nlwfs_core::{SimConfig, Simulator};
use std::time::Instant;

fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(1);
    let cfg = SimConfig {
        iterations: 300,
        r0_m: 0.1,
        wind_ms: 10.0,
        ..SimConfig::default()
    };
    let sim = Simulator::new(&cfg).unwrap();
    let a = simulator_interaction_matrix(&sim, 0.3).unwrap();
    let mvm = Mvm::with_alpha(a, 0.55).unwrap();
    let runner = LoopRunner::new(&sim, &cfg, Some(1e6)).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).unwrap();
    let mut recs: Vec<(String, Box<dyn Reconstructor>)> = Vec::new();
    for prec in [Precision::F32, Precision::I16] {
        let f = mvm
            .fast(FastMvmOptions {
                precision: prec,
                ..FastMvmOptions::default()
            })
            .unwrap();
        recs.push((format!("{prec:?}"), Box::new(f)));
    }
    let f = mvm
        .factored(Some(&order), FactoredOptions::default())
        .unwrap();
    recs.push(("int16-factored".into(), Box::new(f)));
    for (name, rec) in recs.iter_mut() {
        let mut best = f64::INFINITY;
        let mut strehl = 0.0;
        for _ in 0..reps.max(1) {
            let mut atm = nlwfs_core::atmosphere::Atmosphere::new(&cfg, 1).unwrap();
            let t = Instant::now();
            let tr = pool
                .install(|| runner.run_with(&mut atm, rec.as_mut(), 0, 0))
                .unwrap();
            best = best.min(t.elapsed().as_secs_f64());
            strehl = *tr.strehl.last().unwrap();
        }
        println!(
            "{name}: {:.3} ms per iteration (one core), final Strehl {strehl:.3}",
            1e3 * best / cfg.iterations as f64,
        );
    }
}
