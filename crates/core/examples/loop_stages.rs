//! Median time of each stage of one paper-size closed-loop iteration on one core:
//! `cargo run --release -p nlwfs-core --example loop_stages [iterations] [dense|factored]`
//! (the MVM: dense int16 `R`, default, or the factored `G^-1 (A^T s)`).
use nlwfs_core::atmosphere::Atmosphere;
use nlwfs_core::mvm::{
    simulator_interaction_matrix, y_column_major_order, FactoredOptions, FastMvmOptions, Mvm,
    Precision,
};
use nlwfs_core::noise::stream_rng;
use nlwfs_core::strehl::PupilMetrics;
use nlwfs_core::{SimConfig, Simulator};
use std::time::Instant;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let iters: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(500);
    let factored = std::env::args().nth(2).as_deref() == Some("factored");
    let cfg = SimConfig {
        r0_m: 0.1,
        wind_ms: 10.0,
        ..SimConfig::default()
    };
    let sim = Simulator::new(&cfg).unwrap();
    let a = simulator_interaction_matrix(&sim, 0.3).unwrap();
    let mvm = Mvm::with_alpha(a, 0.55).unwrap();
    let fast = mvm
        .fast(FastMvmOptions {
            precision: Precision::I16,
            ..FastMvmOptions::default()
        })
        .unwrap();
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).unwrap();
    let fact = mvm
        .factored(Some(&order), FactoredOptions::default())
        .unwrap();
    let n = sim.pupil_pixels();
    let amp: Vec<f32> = sim.pupil_mask().iter().map(|&b| b as u8 as f32).collect();
    let metrics = PupilMetrics::new(&amp);
    let mut atm = Atmosphere::new(&cfg, 1).unwrap();
    let mut ws = sim.workspace();
    let mut rng = stream_rng(7, 0);
    let (mut atm_phase, mut dm_phase) = (vec![0f32; n * n], vec![0f32; n * n]);
    let mut map = vec![0f32; sim.map_len()];
    let mut vector = vec![0f32; sim.num_measurements()];
    let mut c = vec![0f32; sim.num_actuators()];
    let mut c_hat = vec![0f32; sim.num_actuators()];
    let names = [
        "atmosphere phase",
        "dm phase",
        "residual",
        "rms (strehl: sensor)",
        "sensor, noiseless",
        "sensor with noise",
        "map to vector",
        if factored {
            "mvm int16-factored"
        } else {
            "mvm int16"
        },
        "integrator",
        "atmosphere step",
    ];
    let mut t = vec![Vec::with_capacity(iters); names.len()];
    let mut stamps = [Instant::now(); 11];
    for _ in 0..iters {
        stamps[0] = Instant::now();
        atm.phase_into(&mut atm_phase).unwrap();
        stamps[1] = Instant::now();
        sim.dm().phase_into(&c, &mut dm_phase).unwrap();
        stamps[2] = Instant::now();
        for (r, a) in dm_phase.iter_mut().zip(&atm_phase) {
            *r = a - *r;
        }
        stamps[3] = Instant::now();
        std::hint::black_box(metrics.rms(&dm_phase));
        stamps[4] = Instant::now();
        sim.measure_phase_into(&dm_phase, None, None, &mut ws, &mut map)
            .unwrap();
        stamps[5] = Instant::now();
        sim.measure_phase_into(&dm_phase, Some(1e6), Some(&mut rng), &mut ws, &mut map)
            .unwrap();
        stamps[6] = Instant::now();
        sim.map_to_vector(&map, &mut vector).unwrap();
        stamps[7] = Instant::now();
        if factored {
            fact.apply(&vector, &mut c_hat).unwrap();
        } else {
            fast.apply(&vector, &mut c_hat).unwrap();
        }
        stamps[8] = Instant::now();
        for (ci, &h) in c.iter_mut().zip(&c_hat) {
            *ci = (0.997 * *ci + 0.3 * h).clamp(-100.0, 100.0);
        }
        stamps[9] = Instant::now();
        atm.step(1e-3).unwrap();
        stamps[10] = Instant::now();
        for (k, v) in t.iter_mut().enumerate() {
            v.push((stamps[k + 1] - stamps[k]).as_secs_f64() * 1e6);
        }
    }
    let mut total = 0.0;
    for (name, v) in names.iter().zip(t.iter_mut()) {
        let m = median(v);
        if !name.ends_with("noiseless") {
            total += m;
        }
        println!("{name:>20}: {m:8.1} us");
    }
    println!(
        "{:>20}: {total:8.1} us (sum of medians; one iteration runs the sensor once, with noise)",
        "total"
    );
}
