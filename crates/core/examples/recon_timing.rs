//! The paper-size int8 CNN+MVM reconstructor (factored MVM) in a loop, for profiling and
//! quick A/B timing: `cargo run --release -p nlwfs-core --example recon_timing -- [threads]
//! [seconds]` prints p50 / p99 / p99.9 in us (random CNN weights; the paper system's MVM).
use nlwfs_core::cnn::{random_model_bytes_calibrated, CnnMode, CnnModel};
use nlwfs_core::mvm::{simulator_interaction_matrix, y_column_major_order, FactoredOptions, Mvm};
use nlwfs_core::reconstructor::{CnnPrecision, MvmWeights, ReconstructorSpec};
use nlwfs_core::{SimConfig, Simulator};
use std::sync::Arc;
use std::time::Instant;

fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let args: Vec<String> = std::env::args().collect();
    let threads: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let secs: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5.0);
    let sim = Simulator::new(&SimConfig::default()).expect("simulator");
    let a = simulator_interaction_matrix(&sim, 0.3).expect("interaction matrix");
    let (n_meas, m) = (sim.num_measurements(), sim.num_actuators());
    let mvm = Mvm::with_alpha(a, 0.55).expect("mvm");
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).expect("order");
    let factored = mvm
        .factored(Some(&order), FactoredOptions::default())
        .expect("factored");
    let n = sim.output_pixels();
    let bytes = random_model_bytes_calibrated(n, m, 1, CnnMode::CnnMvm, "bench", 2).expect("model");
    let model = Arc::new(CnnModel::from_bytes(&bytes, "bench", None).expect("model"));
    let w = MvmWeights {
        r: Arc::new(mvm.r_row_major()),
        n_act: m,
        n_meas,
        precision: nlwfs_core::mvm::Precision::I16,
        factored: Some(Arc::new(factored)),
    };
    let spec =
        ReconstructorSpec::new(n, Some(model), Some(w), CnnPrecision::Int8, threads).expect("spec");
    let mut rec = spec.build().expect("build");
    let mask = sim.valid_mask();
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
    let mut t = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < secs {
        let t0 = Instant::now();
        rec.reconstruct(&map, &mut out).expect("reconstruct");
        t.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    t.sort_by(|a, b| a.total_cmp(b));
    let q = |f: f64| t[((t.len() as f64 * f) as usize).min(t.len() - 1)];
    println!(
        "{threads}t: {} calls, p50 {:.1}  p99 {:.1}  p99.9 {:.1} us",
        t.len(),
        q(0.5),
        q(0.99),
        q(0.999)
    );
}
