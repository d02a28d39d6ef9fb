//! Median time of one paper-size noiseless sensor frame (pupil phase to the four pupil
//! images), one thread: `cargo run --release --example sensor_frames -- 2000`.
use nlwfs_core::{SimConfig, Simulator};
fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(2000);
    let sim = Simulator::new(&SimConfig::default()).unwrap();
    let mut ws = sim.workspace();
    let coeffs: Vec<f32> = (0..sim.num_actuators())
        .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.4)
        .collect();
    let mut ph = vec![0f32; 256 * 256];
    sim.dm_phase_into(&coeffs, &mut ph).unwrap();
    let mut ts = Vec::new();
    for _ in 0..n {
        let t = std::time::Instant::now();
        sim.pupil_images(&ph, &mut ws).unwrap();
        ts.push(t.elapsed().as_secs_f64() * 1e6);
    }
    ts.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("pupil images: median {:.1} us", ts[n / 2]);
}
