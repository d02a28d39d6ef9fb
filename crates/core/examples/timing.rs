//! Quick breakdown of one paper-size frame: `cargo run --release --example timing`.
use nlwfs_core::noise::stream_rng;
use nlwfs_core::{SimConfig, Simulator};
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time<F: FnMut()>(mut f: F) -> f64 {
    for _ in 0..20 {
        f();
    }
    median(
        (0..200)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e6
            })
            .collect(),
    )
}

fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let cfg = SimConfig::default();
    let sim = Simulator::new(&cfg).unwrap();
    let mut ws = sim.workspace();
    let coeffs: Vec<f32> = (0..sim.num_actuators())
        .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * 0.4)
        .collect();
    let mut ph = vec![0f32; 256 * 256];
    let mut out = vec![0f32; sim.map_len()];
    println!(
        "dm_phase      {:8.1} us",
        time(|| sim.dm_phase_into(&coeffs, &mut ph).unwrap())
    );
    println!(
        "pupil_images  {:8.1} us",
        time(|| sim.pupil_images(&ph, &mut ws).unwrap())
    );
    let mut rng = stream_rng(1, 0);
    let img = ws.images.clone();
    println!(
        "photon noise  {:8.1} us",
        time(|| {
            ws.images.copy_from_slice(&img);
            sim.add_photon_noise(&mut ws.images, 1e6, &mut rng)
        })
    );
    println!(
        "noiseless     {:8.1} us",
        time(|| sim
            .measure_into(&coeffs, None, None, &mut ws, &mut out)
            .unwrap())
    );
    let mut r2 = stream_rng(2, 0);
    let t = time(|| {
        let mut acc = 0f64;
        for _ in 0..16384 {
            acc += nlwfs_core::noise::uniform(&mut r2);
        }
        std::hint::black_box(acc);
    });
    println!("16k uniforms  {:8.1} us", t);
    let t = time(|| {
        let mut acc = 0f64;
        for i in 0..16384 {
            acc += nlwfs_core::noise::poisson(&mut r2, 60.0 + (i % 40) as f64);
        }
        std::hint::black_box(acc);
    });
    println!("16k poisson   {:8.1} us", t);
    {
        use rustfft::{num_complex::Complex32, FftPlanner};
        let mut pl = FftPlanner::<f32>::new();
        let f512 = pl.plan_fft_forward(512);
        let f128 = pl.plan_fft_inverse(128);
        let mut buf = vec![Complex32::new(0.1, 0.2); 455 * 512];
        let mut scr = vec![Complex32::default(); 4096];
        println!(
            "455 fft512    {:8.1} us",
            time(|| f512.process_with_scratch(&mut buf, &mut scr))
        );
        let mut buf = vec![Complex32::new(0.1, 0.2); 654 * 128];
        println!(
            "654 fft128    {:8.1} us",
            time(|| f128.process_with_scratch(&mut buf, &mut scr))
        );
        let wfs = sim.wfs();
        let mut ws2 = wfs.workspace();
        println!(
            "stage 1       {:8.1} us",
            time(|| {
                wfs.focal_intensity(&ph, &mut ws2).unwrap();
            })
        );
    }
    let x = vec![1.0f32; 1 << 16];
    let mut y = vec![0.0f32; 1 << 16];
    let t = time(|| {
        for _ in 0..20 {
            for (a, b) in y.iter_mut().zip(&x) {
                *a += 0.5 * *b;
            }
        }
    });
    println!("axpy 1.3M     {:8.1} us (baseline SIMD throughput)", t);
}

#[allow(dead_code)]
fn rng_bench() {}
