//! Calibration of the MVM against the simulator (Landman & Haffert 2020, sections 2.1 and 3.2):
//! noiseless push-pull interaction matrix, then the Tikhonov alpha chosen on a noisy validation
//! set of random DM shapes.

use super::{default_alphas, interaction_matrix, Mvm};
use crate::error::{Error, Result};
use crate::noise::run_seed;
use crate::noise::{normal, stream_rng, uniform};
use crate::simulator::Simulator;
use faer::Mat;

/// How the validation set of the alpha sweep is drawn.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationOptions {
    /// Push-pull amplitude (rad).
    pub push_rad: f64,
    /// Photons per validation frame (`None`: noiseless).
    pub photons: Option<f64>,
    /// Validation samples.
    pub n_val: usize,
    /// Per-sample coefficient standard deviation, log-uniform in this range (rad). The paper
    /// keeps the wavefronts with RMS below 0.3 rad, except for beta = 0 where it uses all.
    pub rms_range: (f64, f64),
    /// Alphas to try.
    pub alphas: Vec<f64>,
    /// Seed of the validation draws and their photon noise.
    pub seed: u64,
}

impl CalibrationOptions {
    /// The paper's choice for `sim`: 20 alphas in 1e-5..1e5, RMS up to 0.3 rad (all RMS up to
    /// 5 rad for beta = 0), 1,000 validation frames with the configured photon noise.
    pub fn paper(sim: &Simulator, seed: u64) -> Self {
        let hi = if sim.config().beta == 0.0 { 5.0 } else { 0.3 };
        CalibrationOptions {
            push_rad: 0.3,
            photons: Some(sim.config().photons),
            n_val: 1000,
            rms_range: (0.003, hi),
            alphas: default_alphas(),
            seed,
        }
    }
}

/// Validation coefficients (`n_val x n_act`, row-major f32): sample `i` has a standard deviation
/// drawn log-uniform in `rms_range` and i.i.d. normal coefficients, from stream `i` of `seed`.
pub fn validation_coefficients(n_act: usize, opts: &CalibrationOptions) -> Result<Vec<f32>> {
    let (lo, hi) = opts.rms_range;
    if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && hi >= lo) {
        return Err(Error::value(
            "rms_range",
            format!("must satisfy 0 < lo <= hi, got ({lo}, {hi})"),
        ));
    }
    let mut c = vec![0f32; opts.n_val * n_act];
    for (i, row) in c.chunks_mut(n_act).enumerate() {
        let mut rng = stream_rng(run_seed(opts.seed, i as u64, 3), 0);
        let sigma = (lo.ln() + uniform(&mut rng) * (hi / lo).ln()).exp();
        for v in row.iter_mut() {
            *v = (sigma * normal(&mut rng)) as f32;
        }
    }
    Ok(c)
}

/// Noiseless push-pull interaction matrix of `sim` (`n_meas x n_act`, per radian), on all cores.
pub fn simulator_interaction_matrix(sim: &Simulator, push_rad: f64) -> Result<Mat<f64>> {
    let (na, nm) = (sim.num_actuators(), sim.num_measurements());
    interaction_matrix(na, nm, push_rad, || {
        let mut ws = sim.workspace();
        let mut map = vec![0f32; sim.map_len()];
        move |c: &[f32], s: &mut [f32]| {
            // Noiseless, finite input of the right length: cannot fail.
            if sim.measure_into(c, None, None, &mut ws, &mut map).is_ok() {
                let _ = sim.map_to_vector(&map, s);
            }
        }
    })
}

/// Interaction matrix of `sim` (noiseless push-pull) and the alpha sweep on a validation set.
pub fn calibrate(sim: &Simulator, opts: &CalibrationOptions) -> Result<Mvm> {
    if opts.n_val == 0 {
        return Err(Error::value(
            "n_val",
            "needs at least one validation sample",
        ));
    }
    let (na, nm) = (sim.num_actuators(), sim.num_measurements());
    let a = simulator_interaction_matrix(sim, opts.push_rad)?;
    let c = validation_coefficients(na, opts)?;
    let mut maps = vec![0f32; opts.n_val * sim.map_len()];
    sim.measure_batch(&c, opts.photons, run_seed(opts.seed, 0, 4), 0, &mut maps)?;
    let mut s = vec![0f32; nm];
    let mut val_s = Mat::<f64>::zeros(opts.n_val, nm);
    for (i, m) in maps.chunks(sim.map_len()).enumerate() {
        sim.map_to_vector(m, &mut s)?;
        for (j, v) in s.iter().enumerate() {
            val_s[(i, j)] = *v as f64;
        }
    }
    let val_c = Mat::<f64>::from_fn(opts.n_val, na, |i, j| c[i * na + j] as f64);
    Ok(
        Mvm::calibrate_from(a, val_s.as_ref(), val_c.as_ref(), &opts.alphas)?
            .with_config(sim.config()),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;

    fn small(beta: f64) -> Simulator {
        Simulator::new(&SimConfig {
            pupil_pixels: 64,
            output_pixels: 16,
            actuators_across: 8,
            filter_halfwidth_lod: 16.0,
            beta,
            ..SimConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn pseudo_inverse_recovers_linear_regime_coefficients() {
        // beta = 0, RMS 0.05 rad, noiseless: c_hat = R s recovers c to < 1 % (in the phase
        // space the DM spans, i.e. relative error of the DM phase).
        let sim = small(0.0);
        let a = simulator_interaction_matrix(&sim, 0.3).unwrap();
        let mvm = Mvm::with_alpha(a, 1e-9).unwrap();
        let na = sim.num_actuators();
        let mut rng = stream_rng(99, 0);
        let c: Vec<f32> = (0..na).map(|_| (0.05 * normal(&mut rng)) as f32).collect();
        let mut ws = sim.workspace();
        let mut map = vec![0f32; sim.map_len()];
        sim.measure_into(&c, None, None, &mut ws, &mut map).unwrap();
        let mut s = vec![0f32; sim.num_measurements()];
        sim.map_to_vector(&map, &mut s).unwrap();
        let mut c_hat = vec![0f32; na];
        mvm.reconstruct(&s, &mut c_hat).unwrap();
        let n = sim.pupil_pixels();
        let (mut p, mut q) = (vec![0f32; n * n], vec![0f32; n * n]);
        sim.dm().phase_into(&c, &mut p).unwrap();
        sim.dm().phase_into(&c_hat, &mut q).unwrap();
        let (mut num, mut den) = (0f64, 0f64);
        for k in 0..n * n {
            if sim.pupil_mask()[k] {
                num += ((p[k] - q[k]) as f64).powi(2);
                den += (p[k] as f64).powi(2);
            }
        }
        let rel = (num / den).sqrt();
        assert!(
            rel < 0.01,
            "relative phase error {rel}, alpha {}",
            mvm.alpha()
        );
    }

    #[test]
    fn sweep_picks_larger_alpha_with_more_noise() {
        let sim = small(1.0 / 3.0);
        let run = |photons| {
            let opts = CalibrationOptions {
                photons: Some(photons),
                n_val: 300,
                ..CalibrationOptions::paper(&sim, 2)
            };
            calibrate(&sim, &opts).unwrap().alpha()
        };
        let bright = run(1e8);
        let faint = run(1e4);
        assert!(
            faint > bright,
            "alpha at 1e4 photons {faint} vs 1e8 {bright}"
        );
    }

    #[test]
    fn validation_draws_are_seeded() {
        let sim = small(0.5);
        let o = CalibrationOptions::paper(&sim, 5);
        let a = validation_coefficients(sim.num_actuators(), &o).unwrap();
        let b = validation_coefficients(sim.num_actuators(), &o).unwrap();
        assert_eq!(a, b);
        let o2 = CalibrationOptions { seed: 6, ..o };
        assert_ne!(
            a,
            validation_coefficients(sim.num_actuators(), &o2).unwrap()
        );
    }
}
