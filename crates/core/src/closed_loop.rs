//! Closed-loop AO simulation: frozen-flow atmosphere, DM, g-ODWFS with photon noise, a pluggable
//! reconstructor and a leaky integrator (Landman & Haffert 2020, section 3.4).
//!
//! Step `k` (time `k dt`):
//! 1. residual phase `phi_res = phi_atm(t_k) - phi_DM(c_k)` (rad at the sensing wavelength);
//! 2. record the piston-removed RMS of `phi_res` over the pupil;
//! 3. the sensor measures `phi_res` (photon noise from the run's own stream); its on-axis focal
//!    sample gives the Strehl ratio of `phi_res` (no separate pass over the pupil);
//! 4. the reconstructor returns `c_hat` (DM coefficients, rad per influence function);
//! 5. `c_{k+1} = clip((1 - leakage) c_k + gain c_hat)`, applied at step `k + 1` (one frame of
//!    delay); clipping at `+-stroke_limit_rad` is counted;
//! 6. the atmosphere moves by `v dt`.

use crate::atmosphere::Atmosphere;
use crate::config::SimConfig;
use crate::error::{Error, Result};
pub use crate::frame::{LoopInput, Reconstructor};
pub use crate::noise::run_seed;
use crate::noise::stream_rng;
use crate::simulator::Simulator;
use crate::strehl::PupilMetrics;
use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Side};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};

/// The best a DM can do: the least-squares fit of the true residual phase over the pupil
/// (`c_hat = (F^T W F)^-1 F^T W phi_res`). With it the loop converges to the fitting error.
#[derive(Debug, Clone)]
pub struct OracleReconstructor {
    dm: crate::dm::DeformableMirror,
    weight: Vec<f32>,
    /// `(F^T W F + eps I)^-1`, row-major `n_act x n_act`.
    gram_inv: Vec<f32>,
    proj: Vec<f32>,
    /// `F^T W 1` (`n_act`) and the pupil's weight sum, for [`fit_without_piston`](Self::fit_without_piston).
    ones_proj: Vec<f32>,
    weight_sum: f64,
}

impl OracleReconstructor {
    /// Precompute the fitting matrix of `sim`'s DM over its pupil (regularised by `1e-9` of
    /// its mean diagonal: the plain least-squares fit).
    pub fn new(sim: &Simulator) -> Result<Self> {
        Self::regularised(sim, 1e-9)
    }

    /// As [`new`](Self::new) with the Tikhonov weight `rel` x the mean diagonal of `F^T W F`:
    /// `c_hat = (F^T W F + rel tr/n I)^-1 F^T W phi`. A Gaussian-influence DM has modes that
    /// barely change the pupil phase (eigenvalues down to ~1e-5 of the mean at the quick size:
    /// waffle, the edge), in which the plain fit follows whatever the loop integrated there;
    /// `rel` damps a mode of relative eigenvalue `ev` by `ev / (ev + rel)`. The Python recorder
    /// uses `rel = 1e-2` for the targets of [`LoopRunner::record`]. `rel` must be in
    /// `[1e-12, 1]`.
    pub fn regularised(sim: &Simulator, rel: f64) -> Result<Self> {
        if !(1e-12..=1.0).contains(&rel) {
            return Err(Error::value(
                "regularisation",
                format!("must be in [1e-12, 1], got {rel}"),
            ));
        }
        let dm = sim.dm().clone();
        let n = sim.pupil_pixels();
        let na = dm.num_actuators();
        let weight: Vec<f32> = sim.pupil_mask().iter().map(|&b| b as u8 as f32).collect();
        let cols: Vec<Vec<f32>> = (0..na)
            .into_par_iter()
            .map_init(
                || (vec![0f32; na], vec![0f32; n * n]),
                |(c, ph), i| {
                    c.iter_mut().for_each(|v| *v = 0.0);
                    c[i] = 1.0;
                    let mut col = vec![0f32; na];
                    dm.phase_into(c, ph)
                        .and_then(|_| dm.adjoint_into(ph, &weight, &mut col))
                        .map(|_| col)
                },
            )
            .collect::<Result<_>>()?;
        let trace: f64 = (0..na).map(|i| cols[i][i] as f64).sum::<f64>() / na as f64;
        let g = Mat::<f64>::from_fn(na, na, |i, j| {
            0.5 * (cols[j][i] as f64 + cols[i][j] as f64) + if i == j { rel * trace } else { 0.0 }
        });
        let llt = g.llt(Side::Lower).map_err(|_| {
            Error::value(
                "dm",
                "the DM fitting matrix F^T W F is not positive definite (influence functions \
                     degenerate over this pupil)",
            )
        })?;
        let inv = llt.inverse();
        let gram_inv = (0..na * na).map(|k| inv[(k / na, k % na)] as f32).collect();
        // F^T W 1, for the piston-free fit.
        let mut ones_proj = vec![0f32; na];
        dm.adjoint_into(&vec![1f32; n * n], &weight, &mut ones_proj)?;
        let weight_sum = weight.iter().map(|&w| w as f64).sum::<f64>().max(1.0);
        Ok(OracleReconstructor {
            dm,
            weight,
            gram_inv,
            proj: vec![0f32; na],
            ones_proj,
            weight_sum,
        })
    }

    /// As [`fit`](Self::fit) of `phase` minus its mean over the pupil. The sensor is blind to
    /// piston and a loop never corrects it, so a residual carries the atmosphere's drifting
    /// piston (radians at the quick size), which the plain fit turns into a uniform command of
    /// that size; the training targets of [`LoopRunner::record`] leave it out.
    pub fn fit_without_piston(&mut self, phase: &[f32], out: &mut [f32]) -> Result<()> {
        if phase.len() != self.weight.len() {
            return Err(Error::shape("phase", self.weight.len(), phase.len()));
        }
        let mean = phase
            .iter()
            .zip(&self.weight)
            .map(|(&p, &w)| p as f64 * w as f64)
            .sum::<f64>()
            / self.weight_sum;
        self.dm.adjoint_into(phase, &self.weight, &mut self.proj)?;
        for (p, &o) in self.proj.iter_mut().zip(&self.ones_proj) {
            *p = (*p as f64 - mean * o as f64) as f32;
        }
        self.solve(out);
        Ok(())
    }

    fn solve(&self, out: &mut [f32]) {
        let na = self.proj.len();
        for (i, o) in out.iter_mut().enumerate().take(na) {
            let row = &self.gram_inv[i * na..(i + 1) * na];
            *o = row.iter().zip(&self.proj).map(|(a, b)| a * b).sum();
        }
    }

    /// Least-squares DM fit of `phase` (rad, `n x n`) into `out`.
    pub fn fit(&mut self, phase: &[f32], out: &mut [f32]) -> Result<()> {
        self.dm.adjoint_into(phase, &self.weight, &mut self.proj)?;
        self.solve(out);
        Ok(())
    }
}

impl Reconstructor for OracleReconstructor {
    fn reconstruct(&mut self, input: &LoopInput<'_>, out: &mut [f32]) -> Result<()> {
        self.fit(input.residual_phase, out)
    }
}

/// Per-step record of one closed-loop run.
#[derive(Debug, Clone, Default)]
pub struct LoopTrace {
    /// On-axis Strehl ratio at each step.
    pub strehl: Vec<f32>,
    /// Piston-removed residual phase RMS over the pupil (rad) at each step.
    pub residual_rms: Vec<f32>,
    /// Number of actuator updates clipped at the stroke limit.
    pub clipped: u64,
}

/// Closed-loop runner for one configuration (shares the simulator between runs).
#[derive(Debug)]
pub struct LoopRunner<'a> {
    sim: &'a Simulator,
    cfg: SimConfig,
    metrics: PupilMetrics,
    photons: Option<f64>,
    cancel: Option<&'a AtomicBool>,
}

impl<'a> LoopRunner<'a> {
    /// Loop parameters (gain, leakage, iterations, stroke, wind, r0...) come from `cfg`; the
    /// optics from `sim` (whose sensor fields must equal `cfg`'s). `photons = None`: noiseless.
    pub fn new(sim: &'a Simulator, cfg: &SimConfig, photons: Option<f64>) -> Result<Self> {
        cfg.validate()?;
        let s = sim.config();
        if s.pupil_pixels != cfg.pupil_pixels
            || s.output_pixels != cfg.output_pixels
            || s.diameter_m != cfg.diameter_m
            || s.actuators_across != cfg.actuators_across
        {
            return Err(Error::config(
                "config",
                "the loop config and the simulator describe different systems",
            ));
        }
        if let Some(p) = photons {
            if !(p.is_finite() && p > 0.0) {
                return Err(Error::value("photons", format!("must be > 0, got {p}")));
            }
        }
        let amp: Vec<f32> = sim.pupil_mask().iter().map(|&b| b as u8 as f32).collect();
        Ok(LoopRunner {
            sim,
            cfg: cfg.clone(),
            metrics: PupilMetrics::new(&amp),
            photons,
            cancel: None,
        })
    }

    /// The runner with a cancel flag: every iteration of every run first reads `cancel` and,
    /// once it is set (by another thread, e.g. one watching for Ctrl-C), the run stops with
    /// [`Error::Cancelled`] within one iteration. One relaxed atomic load per iteration.
    pub fn with_cancel(mut self, cancel: &'a AtomicBool) -> Self {
        self.cancel = Some(cancel);
        self
    }

    /// Run `cfg.iterations` steps of run number `run` of the experiment seeded by `seed`.
    pub fn run(&self, recon: &mut dyn Reconstructor, seed: u64, run: u64) -> Result<LoopTrace> {
        let mut atm = Atmosphere::new(&self.cfg, run_seed(seed, run, 1))?;
        self.run_with(&mut atm, recon, seed, run)
    }

    /// As [`run`](Self::run) with a given atmosphere (advanced in place).
    pub fn run_with(
        &self,
        atm: &mut Atmosphere,
        recon: &mut dyn Reconstructor,
        seed: u64,
        run: u64,
    ) -> Result<LoopTrace> {
        self.run_observed(atm, recon, seed, run, &mut |_, _| Ok(()))
    }

    /// As [`run_with`](Self::run_with), calling `observe(k, input)` at every step `k` with what
    /// the reconstructor is about to see (an error from it stops the run). Observing changes
    /// nothing in the run: the trace has the same bits as without it.
    pub fn run_observed(
        &self,
        atm: &mut Atmosphere,
        recon: &mut dyn Reconstructor,
        seed: u64,
        run: u64,
        observe: &mut dyn FnMut(usize, &LoopInput<'_>) -> Result<()>,
    ) -> Result<LoopTrace> {
        let sim = self.sim;
        let n = sim.pupil_pixels();
        let na = sim.num_actuators();
        let iters = self.cfg.iterations;
        let dt = self.cfg.dt_s();
        let (gain, leak) = (self.cfg.gain as f32, self.cfg.leakage as f32);
        let stroke = self.cfg.stroke_limit_rad as f32;
        let mut ws = sim.workspace();
        let mut rng = stream_rng(run_seed(seed, run, 2), 0);
        // The residual `atm - DM(c)`, computed as `atm + DM(-c)` in place (the same bits on the
        // regular DM path: negation is exact), so the DM phase is never stored on its own.
        let mut residual = vec![0f32; n * n];
        let mut neg_c = vec![0f32; na];
        let mut map = vec![0f32; sim.map_len()];
        let mut vector = vec![0f32; sim.num_measurements()];
        let mut c = vec![0f32; na];
        let mut c_hat = vec![0f32; na];
        let mut trace = LoopTrace {
            strehl: Vec::with_capacity(iters),
            residual_rms: Vec::with_capacity(iters),
            clipped: 0,
        };
        for k in 0..iters {
            if self.cancel.is_some_and(|f| f.load(Ordering::Relaxed)) {
                return Err(Error::Cancelled);
            }
            atm.phase_into(&mut residual)?;
            for (m, &v) in neg_c.iter_mut().zip(&c) {
                *m = -v;
            }
            sim.dm().add_phase(&neg_c, &mut residual);
            let residual = &residual;
            trace.residual_rms.push(self.metrics.rms(residual) as f32);
            sim.measure_phase_into(residual, self.photons, Some(&mut rng), &mut ws, &mut map)?;
            // The sensor computes the on-axis focal sample of the residual anyway.
            trace.strehl.push(sim.last_strehl(&ws) as f32);
            sim.map_to_vector(&map, &mut vector)?;
            let input = LoopInput {
                map: &map,
                vector: &vector,
                residual_phase: residual,
            };
            observe(k, &input)?;
            recon.reconstruct(&input, &mut c_hat)?;
            if let Some(bad) = c_hat.iter().position(|v| !v.is_finite()) {
                return Err(Error::value(
                    "reconstructor",
                    format!("returned a non-finite coefficient (index {bad}) at step {k}"),
                ));
            }
            for (ci, &h) in c.iter_mut().zip(&c_hat) {
                let v = (1.0 - leak) * *ci + gain * h;
                *ci = if v > stroke {
                    trace.clipped += 1;
                    stroke
                } else if v < -stroke {
                    trace.clipped += 1;
                    -stroke
                } else {
                    v
                };
            }
            atm.step(dt)?;
        }
        Ok(trace)
    }

    /// Runs `first_run .. first_run + runs` in parallel (one reconstructor per task from
    /// `make`); results in run order, independent of the thread count.
    pub fn run_many<F>(
        &self,
        make: F,
        seed: u64,
        first_run: u64,
        runs: usize,
    ) -> Result<Vec<LoopTrace>>
    where
        F: Fn() -> Result<Box<dyn Reconstructor>> + Sync,
    {
        (0..runs as u64)
            .into_par_iter()
            .map(|r| {
                let mut rec = make()?;
                self.run(rec.as_mut(), seed, first_run + r)
            })
            .collect()
    }

    /// Run number `run` (as [`run`](Self::run): the same atmosphere, noise and trace) and record
    /// the steps `skip, skip + every, ...` for training: each step's sensor map (what `recon`
    /// saw) and, as its target, the least-squares DM fit of that step's piston-free residual
    /// phase by `oracle` ([`OracleReconstructor::fit_without_piston`]: the best DM command for
    /// that frame; Landman & Haffert's targets are DM coefficients too; build `oracle` with
    /// [`OracleReconstructor::regularised`]). `every >= 1`; `skip` may exceed the run (nothing recorded).
    pub fn record(
        &self,
        recon: &mut dyn Reconstructor,
        oracle: &OracleReconstructor,
        seed: u64,
        run: u64,
        skip: usize,
        every: usize,
    ) -> Result<LoopRecording> {
        if every == 0 {
            return Err(Error::value("every", "must be >= 1"));
        }
        let na = self.sim.num_actuators();
        let want = self.cfg.iterations.saturating_sub(skip).div_ceil(every);
        let mut out = LoopRecording {
            steps: Vec::with_capacity(want),
            maps: Vec::with_capacity(want * self.sim.map_len()),
            targets: Vec::with_capacity(want * na),
            residual_rms: Vec::with_capacity(want),
            trace: LoopTrace::default(),
        };
        let mut fit = oracle.clone();
        let mut atm = Atmosphere::new(&self.cfg, run_seed(seed, run, 1))?;
        let mut observe = |k: usize, input: &LoopInput<'_>| -> Result<()> {
            if k < skip || !(k - skip).is_multiple_of(every) {
                return Ok(());
            }
            out.steps.push(k);
            out.maps.extend_from_slice(input.map);
            let t = out.targets.len();
            out.targets.resize(t + na, 0.0);
            fit.fit_without_piston(input.residual_phase, &mut out.targets[t..])?;
            out.residual_rms
                .push(self.metrics.rms(input.residual_phase) as f32);
            Ok(())
        };
        let trace = self.run_observed(&mut atm, recon, seed, run, &mut observe)?;
        out.trace = trace;
        Ok(out)
    }

    /// [`record`](Self::record) for runs `first_run .. first_run + runs` in parallel (one
    /// reconstructor per task from `make`); results in run order, independent of the thread
    /// count.
    #[allow(clippy::too_many_arguments)]
    pub fn record_many<F>(
        &self,
        make: F,
        oracle: &OracleReconstructor,
        seed: u64,
        first_run: u64,
        runs: usize,
        skip: usize,
        every: usize,
    ) -> Result<Vec<LoopRecording>>
    where
        F: Fn() -> Result<Box<dyn Reconstructor>> + Sync,
    {
        (0..runs as u64)
            .into_par_iter()
            .map(|r| {
                let mut rec = make()?;
                self.record(rec.as_mut(), oracle, seed, first_run + r, skip, every)
            })
            .collect()
    }
}

/// Training data recorded in one closed-loop run ([`LoopRunner::record`]).
#[derive(Debug, Clone, Default)]
pub struct LoopRecording {
    /// The recorded steps, ascending.
    pub steps: Vec<usize>,
    /// The sensor map of each recorded step, `steps.len() x map_len` (the simulator's map
    /// layout, `(2, m, m)` per step: what the reconstructor saw, photon noise included).
    pub maps: Vec<f32>,
    /// The target of each recorded step, `steps.len() x n_act` (rad per influence function):
    /// the least-squares DM fit of the step's residual phase less its pupil mean (piston).
    pub targets: Vec<f32>,
    /// The piston-removed RMS of each recorded step's residual phase over the pupil (rad).
    pub residual_rms: Vec<f32>,
    /// The whole run's trace, the same as [`LoopRunner::run`] gives.
    pub trace: LoopTrace,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> SimConfig {
        SimConfig {
            pupil_pixels: 64,
            output_pixels: 16,
            actuators_across: 8,
            filter_halfwidth_lod: 16.0,
            iterations: 60,
            r0_m: 0.2,
            wind_ms: 10.0,
            ..SimConfig::default()
        }
    }

    /// A reconstructor that returns zero: the loop is open and the DM stays flat.
    struct Zero;
    impl Reconstructor for Zero {
        fn reconstruct(&mut self, _: &LoopInput<'_>, out: &mut [f32]) -> Result<()> {
            out.fill(0.0);
            Ok(())
        }
    }

    #[test]
    fn open_loop_strehl_is_that_of_the_atmosphere() {
        let cfg = small();
        let sim = Simulator::new(&cfg).unwrap();
        let runner = LoopRunner::new(&sim, &cfg, None).unwrap();
        let t = runner.run(&mut Zero, 3, 0).unwrap();
        let mut atm = Atmosphere::new(&cfg, run_seed(3, 0, 1)).unwrap();
        let mut ph = vec![0f32; 64 * 64];
        let amp: Vec<f32> = sim.pupil_mask().iter().map(|&b| b as u8 as f32).collect();
        let m = PupilMetrics::new(&amp);
        for k in 0..cfg.iterations {
            atm.phase_into(&mut ph).unwrap();
            // The loop's Strehl is the sensor's on-axis focal sample (fp32 transforms).
            let s = m.strehl(&ph);
            assert!(
                (t.strehl[k] as f64 - s).abs() < 2e-6 * s.max(1e-3),
                "step {k}"
            );
            assert!((t.residual_rms[k] as f64 - m.rms(&ph)).abs() < 1e-6);
            atm.step(cfg.dt_s()).unwrap();
        }
    }

    #[test]
    fn oracle_loop_reaches_fitting_error() {
        // Static turbulence, no leakage: the integrator converges to the DM fit of the screen.
        let cfg = SimConfig {
            wind_ms: 0.0,
            leakage: 0.0,
            iterations: 80,
            stroke_limit_rad: 1e4,
            ..small()
        };
        let sim = Simulator::new(&cfg).unwrap();
        let runner = LoopRunner::new(&sim, &cfg, None).unwrap();
        let mut oracle = OracleReconstructor::new(&sim).unwrap();
        let t = runner.run(&mut oracle, 11, 0).unwrap();
        // Fitting error: the screen minus its least-squares DM fit.
        let atm = Atmosphere::new(&cfg, run_seed(11, 0, 1)).unwrap();
        let mut ph = vec![0f32; 64 * 64];
        atm.phase_into(&mut ph).unwrap();
        let mut c = vec![0f32; sim.num_actuators()];
        oracle.fit(&ph, &mut c).unwrap();
        let mut fitted = vec![0f32; 64 * 64];
        sim.dm().phase_into(&c, &mut fitted).unwrap();
        let res: Vec<f32> = ph.iter().zip(&fitted).map(|(a, b)| a - b).collect();
        let amp: Vec<f32> = sim.pupil_mask().iter().map(|&b| b as u8 as f32).collect();
        let s_fit = PupilMetrics::new(&amp).strehl(&res);
        let s_end = *t.strehl.last().unwrap() as f64;
        assert!(t.strehl[0] < 0.2, "uncorrected Strehl {}", t.strehl[0]);
        assert_eq!(t.clipped, 0);
        assert!(
            (s_end - s_fit).abs() < 0.01,
            "loop {s_end} vs fitting {s_fit}"
        );
    }

    #[test]
    fn mvm_appliers_close_the_loop() {
        // The dense and the factored MVM used directly as loop reconstructors: both lift the
        // Strehl far above the open loop's, and agree with each other.
        use crate::mvm::{simulator_interaction_matrix, FactoredOptions, FastMvmOptions, Mvm};
        let cfg = SimConfig {
            r0_m: 0.3,
            iterations: 60,
            ..small()
        };
        let sim = Simulator::new(&cfg).unwrap();
        let runner = LoopRunner::new(&sim, &cfg, None).unwrap();
        let mvm = Mvm::with_alpha(simulator_interaction_matrix(&sim, 0.3).unwrap(), 0.1).unwrap();
        let mut fast = mvm.fast(FastMvmOptions::default()).unwrap();
        let mut fact = mvm.factored(None, FactoredOptions::default()).unwrap();
        let open = runner.run(&mut Zero, 5, 0).unwrap();
        let a = runner.run(&mut fast, 5, 0).unwrap();
        let b = runner.run(&mut fact, 5, 0).unwrap();
        let tail = |t: &LoopTrace| t.strehl[40..].iter().sum::<f32>() / 20.0;
        let (so, sa, sb) = (tail(&open), tail(&a), tail(&b));
        assert!(sa > so + 0.2, "dense MVM {sa} vs open loop {so}");
        assert!((sa - sb).abs() < 0.01, "dense {sa} vs factored {sb}");
    }

    #[test]
    fn runs_are_deterministic_and_distinct() {
        let cfg = SimConfig {
            iterations: 20,
            ..small()
        };
        let sim = Simulator::new(&cfg).unwrap();
        let runner = LoopRunner::new(&sim, &cfg, Some(1e5)).unwrap();
        let make =
            || -> Result<Box<dyn Reconstructor>> { Ok(Box::new(OracleReconstructor::new(&sim)?)) };
        let a = runner.run_many(make, 5, 0, 3).unwrap();
        let b = runner.run_many(make, 5, 0, 3).unwrap();
        let c = runner.run_many(make, 5, 1, 1).unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.strehl, y.strehl);
        }
        assert_eq!(a[1].strehl, c[0].strehl);
        assert_ne!(a[0].strehl, a[1].strehl);
    }

    #[test]
    fn nan_from_reconstructor_stops_the_run() {
        struct Bad;
        impl Reconstructor for Bad {
            fn reconstruct(&mut self, _: &LoopInput<'_>, out: &mut [f32]) -> Result<()> {
                out.fill(f32::NAN);
                Ok(())
            }
        }
        let cfg = small();
        let sim = Simulator::new(&cfg).unwrap();
        let runner = LoopRunner::new(&sim, &cfg, None).unwrap();
        let e = runner.run(&mut Bad, 0, 0).unwrap_err().to_string();
        assert!(e.contains("non-finite"), "{e}");
    }

    #[test]
    fn clipping_is_counted() {
        struct Big;
        impl Reconstructor for Big {
            fn reconstruct(&mut self, _: &LoopInput<'_>, out: &mut [f32]) -> Result<()> {
                out.fill(100.0);
                Ok(())
            }
        }
        let cfg = SimConfig {
            iterations: 5,
            stroke_limit_rad: 1.0,
            ..small()
        };
        let sim = Simulator::new(&cfg).unwrap();
        let runner = LoopRunner::new(&sim, &cfg, None).unwrap();
        let t = runner.run(&mut Big, 0, 0).unwrap();
        assert_eq!(t.clipped, 5 * sim.num_actuators() as u64);
    }

    #[test]
    fn a_set_cancel_flag_stops_every_run_within_one_iteration() {
        let cfg = SimConfig {
            iterations: 1_000_000,
            ..small()
        };
        let sim = Simulator::new(&cfg).unwrap();
        let cancel = AtomicBool::new(true);
        let runner = LoopRunner::new(&sim, &cfg, None)
            .unwrap()
            .with_cancel(&cancel);
        // A million iterations would take minutes: the set flag must stop the run at once.
        let t = std::time::Instant::now();
        assert!(matches!(runner.run(&mut Zero, 0, 0), Err(Error::Cancelled)));
        assert!(t.elapsed().as_secs_f64() < 5.0);
        // Set from another thread while the runs compute.
        let cancel = AtomicBool::new(false);
        let runner = LoopRunner::new(&sim, &cfg, None)
            .unwrap()
            .with_cancel(&cancel);
        let res = std::thread::scope(|s| {
            s.spawn(|| {
                std::thread::sleep(std::time::Duration::from_millis(100));
                cancel.store(true, Ordering::Relaxed);
            });
            runner.run_many(|| Ok(Box::new(Zero)), 0, 0, 2)
        });
        assert!(matches!(res, Err(Error::Cancelled)));
        // An unset flag changes nothing: the same bits as a runner without one.
        let cfg = small();
        let flag = AtomicBool::new(false);
        let a = LoopRunner::new(&sim, &cfg, None)
            .unwrap()
            .run(&mut Zero, 3, 1)
            .unwrap();
        let b = LoopRunner::new(&sim, &cfg, None)
            .unwrap()
            .with_cancel(&flag)
            .run(&mut Zero, 3, 1)
            .unwrap();
        assert_eq!(a.strehl, b.strehl);
    }

    #[test]
    fn recording_leaves_the_run_unchanged_and_its_targets_are_least_squares_fits() {
        let cfg = SimConfig {
            iterations: 40,
            ..small()
        };
        let sim = Simulator::new(&cfg).unwrap();
        let runner = LoopRunner::new(&sim, &cfg, Some(1e5)).unwrap();
        let oracle = OracleReconstructor::new(&sim).unwrap();
        use crate::mvm::{simulator_interaction_matrix, FastMvmOptions, Mvm};
        let mvm = Mvm::with_alpha(simulator_interaction_matrix(&sim, 0.3).unwrap(), 0.1).unwrap();
        let make = || -> Result<Box<dyn Reconstructor>> {
            Ok(Box::new(mvm.fast(FastMvmOptions::default())?))
        };
        let plain = runner.run(make().unwrap().as_mut(), 5, 2).unwrap();
        let rec = runner
            .record(make().unwrap().as_mut(), &oracle, 5, 2, 3, 7)
            .unwrap();
        // Observing does not perturb the run.
        assert_eq!(plain.strehl, rec.trace.strehl);
        assert_eq!(plain.residual_rms, rec.trace.residual_rms);
        assert_eq!(rec.steps, vec![3, 10, 17, 24, 31, 38]);
        let (na, n) = (sim.num_actuators(), sim.pupil_pixels());
        assert_eq!(rec.maps.len(), rec.steps.len() * sim.map_len());
        assert_eq!(rec.targets.len(), rec.steps.len() * na);
        for (j, &k) in rec.steps.iter().enumerate() {
            assert_eq!(rec.residual_rms[j], plain.residual_rms[k]);
        }
        // The targets are the least-squares DM fits of the residuals: replay the run with an
        // observer that keeps the residual phases, then check the normal equations
        // F^T W (phi - F t) = 0 (relative to F^T W phi: 1 for t = 0, ~0.1 for 0.9 t; the fit's
        // fp32 Gram inverse leaves ~2e-3) and that the fit removes variance.
        let mut phases = Vec::new();
        let mut atm = Atmosphere::new(&cfg, run_seed(5, 2, 1)).unwrap();
        runner
            .run_observed(&mut atm, make().unwrap().as_mut(), 5, 2, &mut |k, inp| {
                if rec.steps.contains(&k) {
                    phases.push(inp.residual_phase.to_vec());
                }
                Ok(())
            })
            .unwrap();
        let w: Vec<f32> = sim.pupil_mask().iter().map(|&b| b as u8 as f32).collect();
        let metrics = PupilMetrics::new(&w);
        let wsum: f32 = w.iter().sum();
        for (j, phi) in phases.iter().enumerate() {
            // The target fits the residual less its pupil mean (the sensor cannot see piston).
            let mean = phi.iter().zip(&w).map(|(p, w)| p * w).sum::<f32>() / wsum;
            let phi: Vec<f32> = phi.iter().map(|p| p - mean).collect();
            let phi = &phi;
            let t = &rec.targets[j * na..(j + 1) * na];
            let mut fit = vec![0f32; n * n];
            sim.dm().phase_into(t, &mut fit).unwrap();
            let resid: Vec<f32> = phi.iter().zip(&fit).map(|(p, f)| p - f).collect();
            let (mut g_res, mut g_phi) = (vec![0f32; na], vec![0f32; na]);
            sim.dm().adjoint_into(&resid, &w, &mut g_res).unwrap();
            sim.dm().adjoint_into(phi, &w, &mut g_phi).unwrap();
            let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
            assert!(
                norm(&g_res) < 1e-2 * norm(&g_phi),
                "{} vs {}",
                norm(&g_res),
                norm(&g_phi)
            );
            assert!(metrics.rms(&resid) < metrics.rms(phi));
        }
        // The same bytes from one thread or two.
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        let r1 = one
            .install(|| runner.record_many(make, &oracle, 9, 0, 3, 0, 5))
            .unwrap();
        let r2 = two
            .install(|| runner.record_many(make, &oracle, 9, 0, 3, 0, 5))
            .unwrap();
        for (x, y) in r1.iter().zip(&r2) {
            assert_eq!(x.maps, y.maps);
            assert_eq!(x.targets, y.targets);
        }
        assert_ne!(r1[0].maps, r1[1].maps);
        assert!(runner
            .record(make().unwrap().as_mut(), &oracle, 5, 2, 0, 0)
            .is_err());
        let none = runner
            .record(make().unwrap().as_mut(), &oracle, 5, 2, 1000, 1)
            .unwrap();
        assert!(none.steps.is_empty() && none.trace.strehl.len() == 40);
    }
}
