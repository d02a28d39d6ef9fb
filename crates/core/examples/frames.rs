//! Run a few paper-size noisy frames (for profilers): `cargo run --release --example frames`.
use nlwfs_core::noise::stream_rng;
use nlwfs_core::{SimConfig, Simulator};

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(20);
    let sim = Simulator::new(&SimConfig::default()).unwrap();
    let mut ws = sim.workspace();
    let mut out = vec![0f32; sim.map_len()];
    let coeffs: Vec<f32> = (0..sim.num_actuators())
        .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.4)
        .collect();
    let mut rng = stream_rng(1, 0);
    for _ in 0..n {
        sim.measure_into(&coeffs, Some(1e6), Some(&mut rng), &mut ws, &mut out)
            .unwrap();
    }
    println!("{}", out[1000]);
}
