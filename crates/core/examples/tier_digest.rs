//! Digests (FNV-1a of the exact bits) of end-to-end outputs at the kernel tier this process runs,
//! one line per output, for comparing tiers: `.ci/run` runs it once per tier the machine has
//! (`NLWFS_ISA=portable|avx2|avx512|...`) and requires every line but the tier itself to agree.
//!
//! `cargo run --release -p nlwfs-core --example tier_digest`
//!
//! Outputs (quick-size system, 128 px pupil, 216 actuators, so that the portable tier takes a
//! few seconds; the kernels are the paper system's, per-size tests cover 256 px):
//! - `sensor`: pupil images of DM shapes and of von Karman screens, noiseless and with photon
//!   noise (the noise stream is seeded);
//! - `calibration`: the interaction matrix and the Tikhonov MVM `R`;
//! - `loop_*`: the Strehl and RMS series of closed loops with the fp32 MVM, the int16 MVM and the
//!   int16-factored MVM (atmosphere, DM, sensor, noise, Strehl, MVM, integrator);
//! - `recon_int8`: the int8 CNN + factored MVM reconstructor on 1 and 2 threads (random
//!   calibrated weights);
//! - `recon_fp32_cnn`: the fp32 CNN, reported but not compared (its portable tier has no fused
//!   multiply-add, so it differs from the vector tiers by rounding, and its AVX2 and AVX-512
//!   kernels promise agreement to rounding only).
use nlwfs_core::atmosphere::Atmosphere;
use nlwfs_core::closed_loop::{LoopRunner, Reconstructor};
use nlwfs_core::cnn::{random_model_bytes_calibrated, CnnMode, CnnModel};
use nlwfs_core::mvm::{
    simulator_interaction_matrix, y_column_major_order, FactoredOptions, FastMvmOptions, Mvm,
    Precision,
};
use nlwfs_core::noise::stream_rng;
use nlwfs_core::reconstructor::{CnnPrecision, MvmWeights, ReconstructorSpec};
use nlwfs_core::{cpu, SimConfig, Simulator};
use std::sync::Arc;

/// FNV-1a over the bits of a sequence of `f32`.
#[derive(Debug)]
struct Fnv(u64);

impl Fnv {
    fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
    fn f32s(&mut self, v: &[f32]) -> &mut Self {
        for x in v {
            for b in x.to_bits().to_le_bytes() {
                self.0 ^= b as u64;
                self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
            }
        }
        self
    }
}

fn main() -> nlwfs_core::Result<()> {
    let sel = cpu::selection()?;
    println!("tier {} (CPU best {})", sel.tier, sel.best);
    let cfg = SimConfig {
        pupil_pixels: 128,
        output_pixels: 32,
        actuators_across: 16,
        r0_m: 0.1,
        wind_ms: 10.0,
        iterations: 60,
        ..SimConfig::default()
    };
    let sim = Simulator::new(&cfg)?;
    let (n, na) = (sim.pupil_pixels(), sim.num_actuators());

    // Phase screens, then the sensor on DM shapes and on the screens, noiseless and with noise.
    let (mut hp, mut h0, mut h1) = (Fnv::new(), Fnv::new(), Fnv::new());
    let mut ws = sim.workspace();
    let mut map = vec![0f32; sim.map_len()];
    let mut phase = vec![0f32; n * n];
    let mut rng = stream_rng(11, 0);
    let mut atm = Atmosphere::new(&cfg, 5)?;
    for k in 0..6 {
        if k < 3 {
            let c: Vec<f32> = (0..na)
                .map(|i| (((i * 7919 + k * 104_729) % 1000) as f32 / 1000.0 - 0.5) * 0.6)
                .collect();
            sim.dm().phase_into(&c, &mut phase)?;
        } else {
            atm.phase_into(&mut phase)?;
            atm.step(0.01)?;
        }
        hp.f32s(&phase);
        sim.measure_phase_into(&phase, None, None, &mut ws, &mut map)?;
        h0.f32s(&map);
        sim.measure_phase_into(&phase, Some(1e5), Some(&mut rng), &mut ws, &mut map)?;
        h1.f32s(&map);
    }
    println!("phase_dm_atmosphere {:016x}", hp.0);
    println!("sensor_noiseless {:016x}", h0.0);
    println!("sensor_photon_noise {:016x}", h1.0);

    // Calibration.
    let mvm = Mvm::with_alpha(simulator_interaction_matrix(&sim, 0.3)?, 0.2)?;
    let a = mvm.a();
    let a32: Vec<f32> = (0..a.ncols())
        .flat_map(|j| (0..a.nrows()).map(move |i| (i, j)))
        .map(|(i, j)| a[(i, j)] as f32)
        .collect();
    let r = mvm.r_row_major();
    let mut h = Fnv::new();
    h.f32s(&a32).f32s(&r);
    println!("calibration {:016x}", h.0);

    // Closed loops.
    let runner = LoopRunner::new(&sim, &cfg, Some(1e6))?;
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels())?;
    let mut recs: Vec<(&str, Box<dyn Reconstructor>)> = Vec::new();
    for (name, precision) in [
        ("loop_fp32", Precision::F32),
        ("loop_int16", Precision::I16),
    ] {
        let opts = FastMvmOptions {
            precision,
            ..FastMvmOptions::default()
        };
        recs.push((name, Box::new(mvm.fast(opts)?)));
    }
    let factored = Arc::new(mvm.factored(Some(&order), FactoredOptions::default())?);
    recs.push(("loop_int16_factored", Box::new(factored.try_clone()?)));
    for (name, rec) in recs.iter_mut() {
        let mut h = Fnv::new();
        for run in 0..2 {
            let t = runner.run(rec.as_mut(), 3, run)?;
            h.f32s(&t.strehl).f32s(&t.residual_rms);
        }
        println!("{name} {:016x}", h.0);
    }

    // Real-time reconstructors on the 32 px images (random calibrated CNN weights).
    let no = sim.output_pixels();
    let bytes = random_model_bytes_calibrated(no, na, 1, CnnMode::CnnMvm, "digest", 2)?;
    let model = Arc::new(CnnModel::from_bytes(&bytes, "digest", None)?);
    let weights = MvmWeights {
        r: Arc::new(r),
        n_act: na,
        n_meas: sim.num_measurements(),
        precision: Precision::I16,
        factored: Some(factored),
    };
    let mut maps = Vec::new();
    for k in 0..4 {
        atm.phase_into(&mut phase)?;
        atm.step(0.02 * (k + 1) as f64)?;
        sim.measure_phase_into(&phase, None, None, &mut ws, &mut map)?;
        maps.push(map.clone());
    }
    let mut out = vec![0f32; na];
    for (name, precision, threads) in [
        ("recon_int8_1t", CnnPrecision::Int8, 1),
        ("recon_int8_2t", CnnPrecision::Int8, 2),
        ("recon_fp32_cnn", CnnPrecision::Fp32, 1),
    ] {
        let spec = ReconstructorSpec::new(
            no,
            Some(model.clone()),
            Some(weights.clone()),
            precision,
            threads,
        )?;
        let mut rec = spec.build()?;
        let mut h = Fnv::new();
        for v in &maps {
            rec.reconstruct(v, &mut out)?;
            h.f32s(&out);
        }
        println!("{name} {:016x}", h.0);
    }
    Ok(())
}
