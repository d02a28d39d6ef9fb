//! Photon noise on one paper-size frame (4 pupil images of 64 x 64, one core).
use criterion::{criterion_group, criterion_main, Criterion};
use nlwfs_core::noise::{add_poisson_noise, stream_rng};
use std::hint::black_box;

/// Four 64 x 64 pupil images (about 12,900 lit pixels, zeros outside), as fractions of the light
/// whose expected counts at 1e6 photons lie between 0 (soft pupil edge) and ~100.
fn pupil_frame() -> Vec<f32> {
    let n = 64;
    let mut x = vec![0f32; 4 * n * n];
    for (q, img) in x.chunks_exact_mut(n * n).enumerate() {
        for (i, v) in img.iter_mut().enumerate() {
            let (r, c) = ((i / n) as f32 - 31.5, (i % n) as f32 - 31.5);
            let edge = (32.0 - (r * r + c * c).sqrt()).clamp(0.0, 1.0);
            let mean = 70.0 + 25.0 * (0.13 * r + 0.07 * c + q as f32).sin();
            *v = edge * mean * 1e-6;
        }
    }
    x
}

fn bench(c: &mut Criterion) {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let frame = pupil_frame();
    let mut g = c.benchmark_group("photon_noise");
    for photons in [1e4f32, 1e6, 1e8] {
        let mut rng = stream_rng(1, 0);
        let mut x = frame.clone();
        g.bench_function(format!("frame_{photons:e}"), |b| {
            b.iter(|| {
                x.copy_from_slice(&frame);
                add_poisson_noise(&mut rng, black_box(photons), &mut x);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
