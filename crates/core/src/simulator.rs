//! The simulated wavefront-sensing system: deformable mirror + g-ODWFS + photon noise.
//!
//! Measurements are the normalised differences `(I+ - I-) / (I+ + I-)` per direction, a
//! `2 x n_out x n_out` map (x then y), zero outside the valid pixels (output pixel centres within
//! the pupil) and where `I+ + I- = 0`. The measurement *vector* is the valid pixels of the x map
//! followed by those of the y map (row-major), `2 * n_valid` values (6,456 at paper size).

use crate::config::SimConfig;
use crate::dm::DeformableMirror;
use crate::error::{Error, Result};
use crate::frame::{gather_valid, normalized_differences};
use crate::grid::Grid;
use crate::kernels;
use crate::noise::{add_poisson_noise, stream_rng};
use crate::odwfs::{Odwfs, OdwfsWorkspace};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Deformable mirror, sensor and noise model of one configuration. Immutable and `Sync`: share
/// one between threads, each with its own [`Workspace`].
#[derive(Debug)]
pub struct Simulator {
    cfg: SimConfig,
    dm: DeformableMirror,
    wfs: Odwfs,
    pupil_mask: Vec<bool>,
    valid_mask: Vec<bool>,
    valid_idx: Vec<usize>,
}

/// Per-thread buffers: DM phase, the sensor's FFT buffers and the pupil images.
#[derive(Debug, Clone)]
pub struct Workspace {
    /// Pupil phase (rad), `n x n`.
    pub phase: Vec<f32>,
    /// Pupil images (x+, x-, y+, y-), `4 x n_out x n_out`: fractions of the light, or after a
    /// noisy measurement photon counts at the valid pixels and 0 elsewhere.
    pub images: Vec<f32>,
    /// The valid pixels of the four images, gathered (`4 x n_valid`) for the photon noise.
    valid: Vec<f32>,
    wfs: OdwfsWorkspace,
}

impl Simulator {
    /// The valid-pixel mask of `cfg` (`n_out x n_out`, row-major: output pixel centres within
    /// the pupil), what [`Simulator::valid_mask`] returns, without building the simulator.
    pub fn valid_mask_for(cfg: &SimConfig) -> Vec<bool> {
        Grid::new(cfg.output_pixels, cfg.diameter_m).circular_mask(cfg.diameter_m)
    }

    /// Build the system described by `cfg`.
    pub fn new(cfg: &SimConfig) -> Result<Self> {
        cfg.validate()?;
        crate::cpu::selection()?;
        let grid = Grid::new(cfg.pupil_pixels, cfg.diameter_m);
        let pupil_mask = grid.circular_mask(cfg.diameter_m);
        let amp = pupil_mask.iter().map(|&b| b as u8 as f32).collect();
        let wfs = Odwfs::new(cfg, amp)?;
        let dm = DeformableMirror::new(cfg)?;
        let valid_mask = Self::valid_mask_for(cfg);
        let valid_idx = (0..valid_mask.len()).filter(|&i| valid_mask[i]).collect();
        Ok(Simulator {
            cfg: cfg.clone(),
            dm,
            wfs,
            pupil_mask,
            valid_mask,
            valid_idx,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
    /// The deformable mirror.
    pub fn dm(&self) -> &DeformableMirror {
        &self.dm
    }
    /// The sensor model.
    pub fn wfs(&self) -> &Odwfs {
        &self.wfs
    }
    /// Number of DM actuators (848 at paper size).
    pub fn num_actuators(&self) -> usize {
        self.dm.num_actuators()
    }
    /// Length of the measurement vector: `2 x` valid pixels (6,456 at paper size).
    pub fn num_measurements(&self) -> usize {
        2 * self.valid_idx.len()
    }
    /// Pupil samples across D.
    pub fn pupil_pixels(&self) -> usize {
        self.cfg.pupil_pixels
    }
    /// Output samples across D per pupil image.
    pub fn output_pixels(&self) -> usize {
        self.cfg.output_pixels
    }
    /// Aperture on the pupil grid (`n x n`).
    pub fn pupil_mask(&self) -> &[bool] {
        &self.pupil_mask
    }
    /// Valid pixels of the pupil images (`n_out x n_out`).
    pub fn valid_mask(&self) -> &[bool] {
        &self.valid_mask
    }
    /// Flat indices of the valid pixels in one `n_out x n_out` map.
    pub fn valid_indices(&self) -> &[usize] {
        &self.valid_idx
    }
    /// Size of one measurement map: `2 * n_out^2`.
    pub fn map_len(&self) -> usize {
        2 * self.cfg.output_pixels * self.cfg.output_pixels
    }

    /// Allocate one thread's buffers.
    pub fn workspace(&self) -> Workspace {
        let n = self.cfg.pupil_pixels;
        let no = self.cfg.output_pixels;
        Workspace {
            phase: vec![0.0; n * n],
            images: vec![0.0; 4 * no * no],
            valid: vec![0.0; 4 * self.valid_idx.len()],
            wfs: self.wfs.workspace(),
        }
    }

    fn check_coeffs(&self, coeffs: &[f32]) -> Result<()> {
        if coeffs.len() != self.num_actuators() {
            return Err(Error::shape("coeffs", self.num_actuators(), coeffs.len()));
        }
        if coeffs.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite("coeffs"));
        }
        Ok(())
    }

    /// DM phase (rad, `n x n`) for `coeffs` (rad per influence function).
    pub fn dm_phase_into(&self, coeffs: &[f32], out: &mut [f32]) -> Result<()> {
        self.check_coeffs(coeffs)?;
        self.dm.phase_into(coeffs, out)
    }

    /// Pupil images (x+, x-, y+, y-) for a pupil phase, into `ws.images`.
    pub fn pupil_images(&self, phase: &[f32], ws: &mut Workspace) -> Result<()> {
        self.wfs.pupil_images(phase, &mut ws.wfs, &mut ws.images)
    }

    /// Normalised differences from four pupil images (`4 n_out^2`, any positive scale) into
    /// `out` (`2 n_out^2`).
    pub fn normalized_differences(&self, images: &[f32], out: &mut [f32]) -> Result<()> {
        let no2 = self.cfg.output_pixels * self.cfg.output_pixels;
        if images.len() != 4 * no2 {
            return Err(Error::shape("images", 4 * no2, images.len()));
        }
        if out.len() != 2 * no2 {
            return Err(Error::shape("measurement", 2 * no2, out.len()));
        }
        normalized_differences(&self.valid_idx, images, out);
        Ok(())
    }

    /// On-axis Strehl ratio of the phase of the last measurement made with `ws` (the sensor's
    /// on-axis focal sample, free: see [`Odwfs::last_strehl`]).
    pub fn last_strehl(&self, ws: &Workspace) -> f64 {
        self.wfs.last_strehl(&ws.wfs)
    }

    /// Replace `images` (fractions of the light) by Poisson photon counts for `photons` in total.
    pub fn add_photon_noise(&self, images: &mut [f32], photons: f64, rng: &mut ChaCha8Rng) {
        add_poisson_noise(rng, photons as f32, images);
    }

    /// Measurement map (`2 n_out^2`) of a pupil phase (rad, `n x n`). `photons = None`: noiseless;
    /// otherwise Poisson noise drawn from `rng` (required then).
    pub fn measure_phase_into(
        &self,
        phase: &[f32],
        photons: Option<f64>,
        rng: Option<&mut ChaCha8Rng>,
        ws: &mut Workspace,
        out: &mut [f32],
    ) -> Result<()> {
        self.wfs.pupil_images(phase, &mut ws.wfs, &mut ws.images)?;
        self.noise_and_differences(photons, rng, ws, out)
    }

    /// The photon noise (if `photons`) and the normalised differences of `ws.images`.
    fn noise_and_differences(
        &self,
        photons: Option<f64>,
        rng: Option<&mut ChaCha8Rng>,
        ws: &mut Workspace,
        out: &mut [f32],
    ) -> Result<()> {
        if let Some(ph) = photons {
            if !(ph.is_finite() && ph > 0.0) {
                return Err(Error::value(
                    "photons",
                    format!("must be finite and > 0, got {ph}"),
                ));
            }
            let rng =
                rng.ok_or_else(|| Error::value("seed", "photon noise needs a random stream"))?;
            // Only the valid pixels are read out: the noise is drawn for them alone (in the order
            // x+, x-, y+, y-, pixels in `valid_indices` order), the rest of the images is 0.
            let no2 = ws.images.len() / 4;
            let nv = self.valid_idx.len();
            for (img, v) in ws
                .images
                .chunks_exact(no2)
                .zip(ws.valid.chunks_exact_mut(nv))
            {
                for (o, &k) in v.iter_mut().zip(&self.valid_idx) {
                    *o = img[k];
                }
            }
            add_poisson_noise(rng, ph as f32, &mut ws.valid);
            ws.images.fill(0.0);
            for (img, v) in ws
                .images
                .chunks_exact_mut(no2)
                .zip(ws.valid.chunks_exact(nv))
            {
                for (&x, &k) in v.iter().zip(&self.valid_idx) {
                    img[k] = x;
                }
            }
        }
        let images = std::mem::take(&mut ws.images);
        let r = self.normalized_differences(&images, out);
        ws.images = images;
        r
    }

    /// [`Simulator::measure_phase_into`] of a float64 phase (rad, `n x n`), converted to
    /// float32 into `ws.phase` first.
    pub fn measure_phase_f64_into(
        &self,
        phase: &[f64],
        photons: Option<f64>,
        rng: Option<&mut ChaCha8Rng>,
        ws: &mut Workspace,
        out: &mut [f32],
    ) -> Result<()> {
        let n2 = self.cfg.pupil_pixels * self.cfg.pupil_pixels;
        if phase.len() != n2 {
            return Err(Error::shape("phase", n2, phase.len()));
        }
        // One pass converts and checks the range (then not checked again by the sensor).
        if !kernels::f64_to_f32(phase, &mut ws.phase, crate::odwfs::MAX_PHASE_RAD) {
            return Err(crate::odwfs::phase_range_error(&ws.phase));
        }
        self.wfs
            .pupil_images_of_finite(&ws.phase, &mut ws.wfs, &mut ws.images)?;
        self.noise_and_differences(photons, rng, ws, out)
    }

    /// Measurement map of the DM shape `coeffs`; the DM phase is left in `ws.phase`.
    pub fn measure_into(
        &self,
        coeffs: &[f32],
        photons: Option<f64>,
        rng: Option<&mut ChaCha8Rng>,
        ws: &mut Workspace,
        out: &mut [f32],
    ) -> Result<()> {
        self.measure_with_into(coeffs, None, photons, rng, ws, out)
    }

    /// [`Simulator::measure_into`] of the DM phase plus `extra` (rad, `n x n`), if given.
    fn measure_with_into(
        &self,
        coeffs: &[f32],
        extra: Option<&[f32]>,
        photons: Option<f64>,
        rng: Option<&mut ChaCha8Rng>,
        ws: &mut Workspace,
        out: &mut [f32],
    ) -> Result<()> {
        self.check_coeffs(coeffs)?;
        let mut phase = std::mem::take(&mut ws.phase);
        let r = self.dm.phase_into(coeffs, &mut phase).and_then(|_| {
            if let Some(e) = extra {
                phase.iter_mut().zip(e).for_each(|(p, &x)| *p += x);
            }
            self.measure_phase_into(&phase, photons, rng, ws, out)
        });
        ws.phase = phase;
        r
    }

    /// Measurement maps for a batch of DM shapes (`coeffs`: `B x n_act`, `out`: `B x 2 n_out^2`),
    /// in parallel on all rayon threads. Sample `b` draws its noise from stream `b` of `seed`
    /// (offset by `first_index`), so results do not depend on the thread count.
    pub fn measure_batch(
        &self,
        coeffs: &[f32],
        photons: Option<f64>,
        seed: u64,
        first_index: u64,
        out: &mut [f32],
    ) -> Result<()> {
        self.measure_batch_with(coeffs, None, photons, seed, first_index, out)
    }

    /// [`Simulator::measure_batch`] of the DM shapes plus, for each sample, an extra pupil phase
    /// (`extra`: `B x n x n` rad, e.g. turbulence the DM cannot fit) added before the sensor.
    pub fn measure_batch_with(
        &self,
        coeffs: &[f32],
        extra: Option<&[f32]>,
        photons: Option<f64>,
        seed: u64,
        first_index: u64,
        out: &mut [f32],
    ) -> Result<()> {
        let na = self.num_actuators();
        let ml = self.map_len();
        if !coeffs.len().is_multiple_of(na) {
            return Err(Error::shape(
                "coeffs",
                format!("B x {na}"),
                format!("{} values", coeffs.len()),
            ));
        }
        let b = coeffs.len() / na;
        if out.len() != b * ml {
            return Err(Error::shape("out", b * ml, out.len()));
        }
        let np = self.cfg.pupil_pixels * self.cfg.pupil_pixels;
        if let Some(e) = extra {
            if e.len() != b * np {
                return Err(Error::shape("extra phase", b * np, e.len()));
            }
            if e.iter().any(|v| !v.is_finite()) {
                return Err(Error::NonFinite("extra phase"));
            }
        }
        coeffs
            .par_chunks(na)
            .zip(out.par_chunks_mut(ml))
            .enumerate()
            .map_init(
                || self.workspace(),
                |ws, (i, (c, o))| {
                    let mut rng = stream_rng(seed, first_index + i as u64);
                    let e = extra.map(|e| &e[i * np..(i + 1) * np]);
                    self.measure_with_into(c, e, photons, Some(&mut rng), ws, o)
                },
            )
            .collect::<Result<()>>()
    }

    /// Measurement vector (valid pixels, x then y) from a measurement map.
    pub fn map_to_vector(&self, map: &[f32], out: &mut [f32]) -> Result<()> {
        let no2 = self.cfg.output_pixels * self.cfg.output_pixels;
        if map.len() != 2 * no2 {
            return Err(Error::shape("measurement map", 2 * no2, map.len()));
        }
        if out.len() != self.num_measurements() {
            return Err(Error::shape(
                "measurement vector",
                self.num_measurements(),
                out.len(),
            ));
        }
        gather_valid(&self.valid_idx, map, out);
        Ok(())
    }

    /// Measurement map from a measurement vector (invalid pixels set to 0).
    pub fn vector_to_map(&self, vector: &[f32], out: &mut [f32]) -> Result<()> {
        let no2 = self.cfg.output_pixels * self.cfg.output_pixels;
        if vector.len() != self.num_measurements() {
            return Err(Error::shape(
                "measurement vector",
                self.num_measurements(),
                vector.len(),
            ));
        }
        if out.len() != 2 * no2 {
            return Err(Error::shape("measurement map", 2 * no2, out.len()));
        }
        out.fill(0.0);
        let nv = self.valid_idx.len();
        for dir in 0..2 {
            for (j, &k) in self.valid_idx.iter().enumerate() {
                out[dir * no2 + k] = vector[dir * nv + j];
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sim(beta: f64) -> Simulator {
        Simulator::new(&SimConfig {
            beta,
            ..SimConfig::default()
        })
        .unwrap()
    }

    fn measure(s: &Simulator, phase: &[f32]) -> Vec<f32> {
        let mut ws = s.workspace();
        let mut out = vec![0f32; s.map_len()];
        s.measure_phase_into(phase, None, None, &mut ws, &mut out)
            .unwrap();
        out
    }

    fn tilt_phase(s: &Simulator, ax: f64, ay: f64) -> Vec<f32> {
        // Phase = ax * x/D + ay * y/D (rad), x, y pixel centres.
        let g = Grid::new(s.pupil_pixels(), s.config().diameter_m);
        let c = g.coords();
        let d = s.config().diameter_m;
        let mut p = Vec::with_capacity(c.len() * c.len());
        for y in &c {
            for x in &c {
                p.push((ax * x / d + ay * y / d) as f32);
            }
        }
        p
    }

    #[test]
    fn paper_sizes() {
        let s = sim(1.0 / 3.0);
        assert_eq!(s.num_actuators(), 848);
        assert_eq!(s.num_measurements(), 6456);
        assert_eq!(s.pupil_mask().iter().filter(|&&b| b).count(), 51_468);
    }

    #[test]
    fn flat_wavefront_gives_zero() {
        for &beta in &[0.0, 1.0 / 3.0, 1.0] {
            let s = sim(beta);
            let m = measure(&s, &vec![0.0; 256 * 256]);
            let worst = m.iter().map(|v| v.abs()).fold(0.0, f32::max);
            assert!(worst < 1e-6, "beta {beta}: {worst}");
        }
    }

    #[test]
    fn tip_tilt_sign_per_direction() {
        for &beta in &[0.0, 1.0 / 3.0, 1.0] {
            let s = sim(beta);
            let nv = s.num_measurements() / 2;
            let mut v = vec![0f32; s.num_measurements()];
            // +10 rad of x-tilt across D (1.6 lambda/D): positive x signal, no mean y signal.
            s.map_to_vector(&measure(&s, &tilt_phase(&s, 10.0, 0.0)), &mut v)
                .unwrap();
            let mx: f32 = v[..nv].iter().sum::<f32>() / nv as f32;
            let my: f32 = v[nv..].iter().sum::<f32>() / nv as f32;
            assert!(mx > 0.01, "beta {beta}: mean x {mx}");
            assert!(my.abs() < 1e-3 * mx, "beta {beta}: mean y {my}");
            s.map_to_vector(&measure(&s, &tilt_phase(&s, 0.0, -10.0)), &mut v)
                .unwrap();
            let mx: f32 = v[..nv].iter().sum::<f32>() / nv as f32;
            let my: f32 = v[nv..].iter().sum::<f32>() / nv as f32;
            assert!(my < -0.01, "beta {beta}: mean y {my}");
            assert!(mx.abs() < 1e-3 * my.abs(), "beta {beta}: mean x {mx}");
        }
    }

    #[test]
    fn beta0_is_odd_and_linear_at_small_phase() {
        let s = sim(0.0);
        let na = s.num_actuators();
        let c: Vec<f32> = (0..na)
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        // Scale to 0.01 rad RMS phase over the pupil.
        let mut ws = s.workspace();
        let mut ph = vec![0f32; 256 * 256];
        s.dm_phase_into(&c, &mut ph).unwrap();
        let inside: Vec<f32> = ph
            .iter()
            .zip(s.pupil_mask())
            .filter(|(_, &m)| m)
            .map(|(v, _)| *v)
            .collect();
        let mean = inside.iter().sum::<f32>() / inside.len() as f32;
        let rms =
            (inside.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / inside.len() as f32).sqrt();
        let scale = 0.01 / rms;
        let meas = |k: f32, ws: &mut Workspace| {
            let ck: Vec<f32> = c.iter().map(|v| v * scale * k).collect();
            let mut out = vec![0f32; s.map_len()];
            s.measure_into(&ck, None, None, ws, &mut out).unwrap();
            out
        };
        let s1 = meas(1.0, &mut ws);
        let s2 = meas(2.0, &mut ws);
        let sm = meas(-1.0, &mut ws);
        let norm = |v: &[f32]| v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        let lin: Vec<f32> = s2.iter().zip(&s1).map(|(a, b)| a - 2.0 * b).collect();
        assert!(
            norm(&lin) < 0.01 * norm(&s2),
            "linearity {}",
            norm(&lin) / norm(&s2)
        );
        let odd: Vec<f32> = s1.iter().zip(&sm).map(|(a, b)| a + b).collect();
        assert!(
            norm(&odd) < 0.01 * norm(&s1),
            "oddness {}",
            norm(&odd) / norm(&s1)
        );
    }

    #[test]
    fn batch_is_deterministic_and_thread_independent() {
        let s = Simulator::new(&SimConfig {
            pupil_pixels: 64,
            output_pixels: 16,
            actuators_across: 8,
            filter_halfwidth_lod: 16.0,
            ..SimConfig::default()
        })
        .unwrap();
        let na = s.num_actuators();
        let b = 7;
        let coeffs: Vec<f32> = (0..b * na)
            .map(|i| ((i % 13) as f32 - 6.0) * 0.05)
            .collect();
        let mut a = vec![0f32; b * s.map_len()];
        let mut c = vec![0f32; b * s.map_len()];
        s.measure_batch(&coeffs, Some(1e6), 42, 0, &mut a).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        pool.install(|| s.measure_batch(&coeffs, Some(1e6), 42, 0, &mut c))
            .unwrap();
        assert_eq!(a, c);
        // Sample 3 alone, with index offset 3, gives the same bytes.
        let mut one = vec![0f32; s.map_len()];
        s.measure_batch(&coeffs[3 * na..4 * na], Some(1e6), 42, 3, &mut one)
            .unwrap();
        assert_eq!(&a[3 * s.map_len()..4 * s.map_len()], &one[..]);
        let mut d = vec![0f32; b * s.map_len()];
        s.measure_batch(&coeffs, Some(1e6), 43, 0, &mut d).unwrap();
        assert_ne!(a, d);
    }

    #[test]
    fn photon_noise_statistics() {
        // Mean of the noisy normalised difference -> noiseless; variance ~ (1 - s^2) / N.
        let s = Simulator::new(&SimConfig {
            pupil_pixels: 64,
            output_pixels: 16,
            actuators_across: 8,
            filter_halfwidth_lod: 16.0,
            ..SimConfig::default()
        })
        .unwrap();
        let ph = tilt_phase(&s, 0.7, 0.3);
        let mut ws = s.workspace();
        s.pupil_images(&ph, &mut ws).unwrap();
        let clean_img = ws.images.clone();
        let clean = measure(&s, &ph);
        let photons = 1e5;
        let trials = 400;
        let ml = s.map_len();
        let mut mean = vec![0f64; ml];
        let mut var = vec![0f64; ml];
        let mut out = vec![0f32; ml];
        let mut counts = 0f64;
        for t in 0..trials {
            let mut rng = stream_rng(5, t);
            s.measure_phase_into(&ph, Some(photons), Some(&mut rng), &mut ws, &mut out)
                .unwrap();
            counts += ws.images.iter().map(|&v| v as f64).sum::<f64>();
            for k in 0..ml {
                mean[k] += out[k] as f64;
                var[k] += (out[k] as f64).powi(2);
            }
        }
        // Counts are drawn at the valid pixels alone.
        let no2 = ml / 2;
        let expect_total = photons
            * (0..4)
                .flat_map(|b| s.valid_indices().iter().map(move |&k| b * no2 + k))
                .map(|k| clean_img[k] as f64)
                .sum::<f64>();
        let got_total = counts / trials as f64;
        assert!((got_total - expect_total).abs() < 5.0 * (expect_total / trials as f64).sqrt());
        let mut zs = Vec::new();
        for dir in 0..2 {
            for &k in s.valid_indices() {
                let idx = dir * no2 + k;
                let m = mean[idx] / trials as f64;
                let v = var[idx] / trials as f64 - m * m;
                let n = photons
                    * (clean_img[2 * dir * no2 + k] + clean_img[(2 * dir + 1) * no2 + k]) as f64;
                let sd = clean[idx] as f64;
                let theory = (1.0 - sd * sd) / n;
                zs.push(v / theory);
                assert!((m - sd).abs() < 6.0 * (theory / trials as f64).sqrt() + 1e-3);
            }
        }
        let ratio = zs.iter().sum::<f64>() / zs.len() as f64;
        assert!((ratio - 1.0).abs() < 0.05, "variance ratio {ratio}");
    }

    #[test]
    fn bad_inputs_are_errors() {
        let s = sim(0.0);
        let mut ws = s.workspace();
        let mut out = vec![0f32; s.map_len()];
        let mut c = vec![0f32; s.num_actuators()];
        c[0] = f32::NAN;
        assert!(s.measure_into(&c, None, None, &mut ws, &mut out).is_err());
        assert!(s
            .measure_into(&[0.0; 3], None, None, &mut ws, &mut out)
            .is_err());
        let c = vec![0f32; s.num_actuators()];
        let mut rng = stream_rng(0, 0);
        assert!(s
            .measure_into(&c, Some(-1.0), Some(&mut rng), &mut ws, &mut out)
            .is_err());
    }
}
