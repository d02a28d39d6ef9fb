//! Batch-1 latency of the dense appliers `out = R s` on one thread (`FastMvm`): fp32 and
//! int16 weights at the paper size (`R`: 848 x 6456, 21.9 MB fp32 / 11.0 MB int16) and fp32 at
//! an L2-resident size (16 x 6456, 413 kB), in interleaved rounds (a block of calls each);
//! median and 10th percentile in us per call and the read bandwidth they imply (weight bytes
//! / time at the median, GB/s).
//!
//! The matrices are random (N(0, 1) weights, no calibration needed), so the timing is that of
//! the kernel and its pass over the weights only. Run:
//! `cargo run --release -p nlwfs-core --example mvm_fp32 [rounds]` (`NLWFS_ISA` caps the tier).
use nlwfs_core::mvm::{FastMvm, FastMvmOptions, Precision};
use nlwfs_core::noise::{normal, stream_rng};
use std::time::Instant;

fn build(rows: usize, cols: usize, precision: Precision) -> FastMvm {
    let mut rng = stream_rng(1, rows as u64);
    let r: Vec<f32> = (0..rows * cols).map(|_| normal(&mut rng) as f32).collect();
    FastMvm::new(
        &r,
        rows,
        cols,
        FastMvmOptions {
            precision,
            threads: 1,
            ..FastMvmOptions::default()
        },
    )
    .expect("FastMvm")
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(40);
    let cols = 6456;
    // (name, rows, precision, calls per block)
    let cases = [
        ("fp32  848 x 6456", 848usize, Precision::F32, 50usize),
        ("int16 848 x 6456", 848, Precision::I16, 50),
        ("fp32   16 x 6456", 16, Precision::F32, 500),
    ];
    let ms: Vec<FastMvm> = cases
        .iter()
        .map(|&(_, r, p, _)| build(r, cols, p))
        .collect();
    let mut rng = stream_rng(2, 0);
    let inputs: Vec<Vec<f32>> = (0..16)
        .map(|_| (0..cols).map(|_| normal(&mut rng) as f32).collect())
        .collect();
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); cases.len()];
    let mut out = vec![0f32; 848];
    let mut k = 0;
    for _ in 0..rounds {
        for ((m, t), case) in ms.iter().zip(times.iter_mut()).zip(&cases) {
            let o = &mut out[..m.n_rows()];
            for i in 0..case.3 + 5 {
                let x = &inputs[k % inputs.len()];
                k += 1;
                let t0 = Instant::now();
                m.apply(x, o).expect("apply");
                let dt = t0.elapsed().as_secs_f64() * 1e6;
                if i >= 5 {
                    t.push(dt);
                }
            }
        }
    }
    for (case, (m, t)) in cases.iter().zip(ms.iter().zip(times.iter_mut())) {
        let p50 = pct(t, 0.5);
        let p10 = pct(t, 0.1);
        println!(
            "{}: 1 thread p50 {p50:.1} us, p10 {p10:.1} us ({:.1} GB/s at p50, {} calls)",
            case.0,
            m.weight_bytes() as f64 / (p50 * 1e3),
            t.len()
        );
    }
}
