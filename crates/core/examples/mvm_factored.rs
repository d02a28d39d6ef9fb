//! Paper-size MVM: the dense appliers (fp32, int16) against the factored one
//! (`G^-1 (A^T s)`, int16, threshold 1e-4 and 3e-5), error against fp32 `R s` on noisy
//! frames and batch-1 latency on one thread, interleaved in one run.
//!
//! Run: `cargo run --release --example mvm_factored` (calibration takes a few seconds).
use nlwfs_core::mvm::{
    calibrate, y_column_major_order, CalibrationOptions, FactoredOptions, FastMvmOptions, Precision,
};
use nlwfs_core::noise::stream_rng;
use nlwfs_core::{SimConfig, Simulator};
use std::time::Instant;

fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let cfg = SimConfig::default();
    let sim = Simulator::new(&cfg).expect("simulator");
    let t0 = Instant::now();
    let mvm = calibrate(&sim, &CalibrationOptions::paper(&sim, 1)).expect("calibration");
    println!(
        "calibrated in {:.1} s, alpha {:.3e}",
        t0.elapsed().as_secs_f64(),
        mvm.alpha()
    );
    let (na, nm) = (sim.num_actuators(), sim.num_measurements());
    // Noisy frames of random DM shapes, RMS 0.05 .. 1 rad.
    let nf = 64;
    let mut frames = vec![0f32; nf * nm];
    let mut ws = sim.workspace();
    let mut map = vec![0f32; sim.map_len()];
    for f in 0..nf {
        let mut rng = stream_rng(5, f as u64);
        let rms = 0.05 + 0.95 * f as f32 / (nf - 1) as f32;
        let c: Vec<f32> = (0..na)
            .map(|_| rms * nlwfs_core::noise::normal(&mut rng) as f32)
            .collect();
        sim.measure_into(&c, Some(1e6), Some(&mut rng), &mut ws, &mut map)
            .expect("measure");
        sim.map_to_vector(&map, &mut frames[f * nm..(f + 1) * nm])
            .expect("vector");
    }
    let dense = |p: Precision| {
        mvm.fast(FastMvmOptions {
            precision: p,
            ..FastMvmOptions::default()
        })
        .expect("fast")
    };
    let f32m = dense(Precision::F32);
    let i16m = dense(Precision::I16);
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).expect("order");
    let t0 = Instant::now();
    let fa = mvm
        .factored(Some(&order), FactoredOptions::default())
        .expect("factored");
    println!("factored built in {:.2} s", t0.elapsed().as_secs_f64());
    let fb = mvm
        .factored(
            Some(&order),
            FactoredOptions {
                threshold: 3e-5,
                ..FactoredOptions::default()
            },
        )
        .expect("factored");
    let fc = mvm
        .factored(
            Some(&order),
            FactoredOptions {
                ginv_precision: Precision::I16,
                ..FactoredOptions::default()
            },
        )
        .expect("factored");
    let gm = |p: Precision| {
        let g: Vec<f32> = (0..na * na)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3)
            .collect();
        nlwfs_core::mvm::FastMvm::new(
            &g,
            na,
            na,
            FastMvmOptions {
                precision: p,
                ..FastMvmOptions::default()
            },
        )
        .expect("g")
    };
    let (g32, g16) = (gm(Precision::F32), gm(Precision::I16));
    let mut ybuf = vec![0f32; na];
    type Apply<'a> = Box<dyn Fn(&[f32], &mut [f32]) + 'a>;
    let variants: Vec<(String, usize, Apply)> = vec![
        (
            "dense fp32".into(),
            f32m.weight_bytes(),
            Box::new(|s, o| f32m.apply(s, o).unwrap()),
        ),
        (
            "dense int16".into(),
            i16m.weight_bytes(),
            Box::new(|s, o| i16m.apply(s, o).unwrap()),
        ),
        (
            format!(
                "factored 1e-4 ({:.1} % of A, {:.0} % int8)",
                100.0 * fa.stored_fraction(),
                100.0 * fa.int8_fraction()
            ),
            fa.weight_bytes(),
            Box::new(|s, o| fa.apply(s, o).unwrap()),
        ),
        (
            format!("factored 3e-5 ({:.1} % of A)", 100.0 * fb.stored_fraction()),
            fb.weight_bytes(),
            Box::new(|s, o| fb.apply(s, o).unwrap()),
        ),
        (
            "factored 1e-4, G^-1 int16".to_string(),
            fc.weight_bytes(),
            Box::new(|s, o| fc.apply(s, o).unwrap()),
        ),
        (
            "(part) dense G^-1 alone, fp32".into(),
            g32.weight_bytes(),
            Box::new(|s, o| g32.apply(&s[..na], o).unwrap()),
        ),
        (
            "(part) dense G^-1 alone, int16".into(),
            g16.weight_bytes(),
            Box::new(|s, o| g16.apply(&s[..na], o).unwrap()),
        ),
    ];
    let _ = &mut ybuf;
    let mut reference = vec![0f32; nf * na];
    for f in 0..nf {
        f32m.apply(
            &frames[f * nm..(f + 1) * nm],
            &mut reference[f * na..(f + 1) * na],
        )
        .unwrap();
    }
    let mut out = vec![0f32; na];
    // Each variant alone for 200 calls (its matrices stay as warm as in a loop), 3 rounds.
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); variants.len()];
    for _ in 0..3 {
        for (v, (_, _, f)) in variants.iter().enumerate() {
            for call in 0..220 {
                let s = &frames[(call % nf) * nm..(call % nf + 1) * nm];
                let t = Instant::now();
                f(s, &mut out);
                if call >= 20 {
                    times[v].push(t.elapsed().as_secs_f64() * 1e6);
                }
            }
        }
    }
    println!(
        "\n{:44} {:>9} {:>9} {:>9} {:>12}",
        "variant", "MB", "p50 us", "p99 us", "rel err"
    );
    for ((name, bytes, f), t) in variants.iter().zip(&mut times) {
        let (mut e, mut n) = (0f64, 0f64);
        for fr in 0..nf {
            f(&frames[fr * nm..(fr + 1) * nm], &mut out);
            for (a, b) in out.iter().zip(&reference[fr * na..(fr + 1) * na]) {
                e += f64::from(a - b).powi(2);
                n += f64::from(*b).powi(2);
            }
        }
        t.sort_by(|a, b| a.total_cmp(b));
        println!(
            "{name:44} {:9.2} {:9.1} {:9.1} {:12.2e}",
            *bytes as f64 / 1e6,
            t[t.len() / 2],
            t[t.len() * 99 / 100],
            (e / n).sqrt()
        );
    }
}
