//! Time per closed-loop iteration at paper size on one core, MVM in fp32 and int16:
//! `cargo run --release -p nlwfs-core --example loop_timing`.
use nlwfs_core::closed_loop::{LoopInput, LoopRunner, Reconstructor};
use nlwfs_core::mvm::{simulator_interaction_matrix, FastMvm, FastMvmOptions, Mvm, Precision};
use nlwfs_core::{SimConfig, Simulator};
use std::time::Instant;

struct Fast(FastMvm);
impl Reconstructor for Fast {
    fn reconstruct(&mut self, i: &LoopInput<'_>, out: &mut [f32]) -> nlwfs_core::Result<()> {
        self.0.apply(i.vector, out)
    }
}

fn main() {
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
    for prec in [Precision::F32, Precision::I16] {
        let f = mvm
            .fast(FastMvmOptions {
                precision: prec,
                ..FastMvmOptions::default()
            })
            .unwrap();
        let mut rec = Fast(f);
        let mut atm = nlwfs_core::atmosphere::Atmosphere::new(&cfg, 1).unwrap();
        let t = Instant::now();
        let tr = pool
            .install(|| runner.run_with(&mut atm, &mut rec, 0, 0))
            .unwrap();
        let dt = t.elapsed().as_secs_f64();
        println!(
            "{prec:?}: {:.3} ms per iteration (one core), final Strehl {:.3}",
            1e3 * dt / cfg.iterations as f64,
            tr.strehl.last().unwrap()
        );
    }
}
