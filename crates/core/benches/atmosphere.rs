//! Frozen-flow von Karman screens: one loop step (`step` + `phase_into`) at the paper's
//! pupil sampling (N = 256, D = 8 m, 1 kHz, 10 m/s), one core; and screen creation.
use criterion::{criterion_group, criterion_main, Criterion};
use nlwfs_core::atmosphere::Atmosphere;
use nlwfs_core::SimConfig;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let cfg = SimConfig {
        wind_ms: 10.0,
        wind_direction_deg: 30.0,
        ..SimConfig::default()
    };
    let n = cfg.pupil_pixels;
    let mut g = c.benchmark_group("atmosphere_n256");
    let mut atm = Atmosphere::new(&cfg, 1).unwrap();
    let mut out = vec![0f32; n * n];
    g.bench_function("step_phase_into", |b| {
        b.iter(|| {
            atm.step(black_box(cfg.dt_s())).unwrap();
            atm.phase_into(black_box(&mut out)).unwrap();
        })
    });
    g.sample_size(10);
    g.bench_function("new", |b| {
        b.iter(|| Atmosphere::new(black_box(&cfg), 7).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
