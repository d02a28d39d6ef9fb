//! Latency of one paper-size g-ODWFS frame (noiseless and with photon noise), one core.
use criterion::{criterion_group, criterion_main, Criterion};
use nlwfs_core::noise::stream_rng;
use nlwfs_core::{SimConfig, Simulator};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    for (name, cfg) in [
        ("paper", SimConfig::default()),
        (
            "quick",
            SimConfig {
                pupil_pixels: 128,
                output_pixels: 32,
                actuators_across: 16,
                ..SimConfig::default()
            },
        ),
    ] {
        let sim = Simulator::new(&cfg).unwrap();
        let mut ws = sim.workspace();
        let mut out = vec![0f32; sim.map_len()];
        let coeffs: Vec<f32> = (0..sim.num_actuators())
            .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.4)
            .collect();
        let mut g = c.benchmark_group(format!("sensor_{name}"));
        g.bench_function("dm_phase", |b| {
            let mut ph = vec![0f32; cfg.pupil_pixels * cfg.pupil_pixels];
            b.iter(|| sim.dm_phase_into(black_box(&coeffs), &mut ph).unwrap())
        });
        g.bench_function("frame_noiseless", |b| {
            b.iter(|| {
                sim.measure_into(black_box(&coeffs), None, None, &mut ws, &mut out)
                    .unwrap()
            })
        });
        let mut rng = stream_rng(1, 0);
        g.bench_function("frame_noisy_1e6", |b| {
            b.iter(|| {
                sim.measure_into(
                    black_box(&coeffs),
                    Some(1e6),
                    Some(&mut rng),
                    &mut ws,
                    &mut out,
                )
                .unwrap()
            })
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
