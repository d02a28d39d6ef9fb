//! The factored MVM (`G^-1 (A^T s)`) at paper size with the simulator's own interaction
//! matrix: within the 0.1 % budget of the fp32 `R s` on noisy frames, bit-identical across
//! kernel levels, and no heap allocation per call.

use nlwfs_core::mvm::{
    simulator_interaction_matrix, y_column_major_order, FactoredOptions, FastMvmOptions, Mvm, Tier,
};
use nlwfs_core::noise::{normal, stream_rng};
use nlwfs_core::{SimConfig, Simulator};

mod common;
use common::allocations;

#[test]
fn factored_matches_dense_paper_size() {
    let cfg = SimConfig::default();
    let sim = Simulator::new(&cfg).unwrap();
    let a = simulator_interaction_matrix(&sim, 0.3).unwrap();
    let mvm = Mvm::with_alpha(a, 0.55).unwrap();
    let dense = mvm.fast(FastMvmOptions::default()).unwrap();
    let order = y_column_major_order(sim.valid_mask(), sim.output_pixels()).unwrap();
    let (na, nm) = (sim.num_actuators(), sim.num_measurements());
    // Noisy frames of random DM shapes, 0.05 .. 1 rad RMS (the linear range and beyond).
    let nf = 12;
    let mut frames = vec![0f32; nf * nm];
    let mut ws = sim.workspace();
    let mut map = vec![0f32; sim.map_len()];
    for f in 0..nf {
        let mut rng = stream_rng(9, f as u64);
        let rms = 0.05 + 0.95 * f as f32 / (nf - 1) as f32;
        let c: Vec<f32> = (0..na).map(|_| rms * normal(&mut rng) as f32).collect();
        sim.measure_into(&c, Some(1e6), Some(&mut rng), &mut ws, &mut map)
            .unwrap();
        sim.map_to_vector(&map, &mut frames[f * nm..(f + 1) * nm])
            .unwrap();
    }
    let mut want = vec![0f32; nf * na];
    for f in 0..nf {
        dense
            .apply(
                &frames[f * nm..(f + 1) * nm],
                &mut want[f * na..(f + 1) * na],
            )
            .unwrap();
    }
    let mut first: Option<Vec<f32>> = None;
    for isa in Tier::all_available() {
        let fact = mvm
            .factored(
                Some(&order),
                FactoredOptions {
                    isa: Some(isa),
                    ..FactoredOptions::default()
                },
            )
            .unwrap();
        assert!(
            fact.stored_fraction() < 0.45,
            "stored {}",
            fact.stored_fraction()
        );
        let mut got = vec![0f32; nf * na];
        let (ok, allocs) = allocations(|| {
            (0..nf).all(|f| {
                fact.apply(
                    &frames[f * nm..(f + 1) * nm],
                    &mut got[f * na..(f + 1) * na],
                )
                .is_ok()
            })
        });
        assert!(ok);
        assert_eq!(allocs, 0, "{isa:?}: apply allocated");
        let (mut e, mut n) = (0f64, 0f64);
        for (g, w) in got.iter().zip(&want) {
            e += f64::from(g - w).powi(2);
            n += f64::from(*w).powi(2);
        }
        let rel = (e / n).sqrt();
        assert!(rel < 1e-3, "{isa:?}: relative RMS error {rel}");
        match &first {
            None => first = Some(got),
            Some(f) => assert_eq!(&got, f, "{isa:?} differs from the first kernel level"),
        }
    }
    // The clone shares the matrices and gives the same bits.
    let fact = mvm
        .factored(Some(&order), FactoredOptions::default())
        .unwrap();
    let twin = fact.try_clone().unwrap();
    let (mut o1, mut o2) = (vec![0f32; na], vec![0f32; na]);
    fact.apply(&frames[..nm], &mut o1).unwrap();
    twin.apply(&frames[..nm], &mut o2).unwrap();
    assert_eq!(o1, o2);
}
