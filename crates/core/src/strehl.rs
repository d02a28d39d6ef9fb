//! Image-quality metrics of a residual pupil phase.

/// Precomputed aperture weights for the on-axis Strehl ratio and the residual RMS.
///
/// Strehl: `|sum_pupil A exp(i phi)|^2 / |sum_pupil A|^2` at the sensing wavelength (what hcipy's
/// Strehl functions compute for an unobstructed pupil). RMS: piston-removed standard deviation
/// of the phase over the pupil (rad).
#[derive(Debug, Clone)]
pub struct PupilMetrics {
    /// Flat indices of the pupil pixels.
    idx: Vec<u32>,
    /// Their amplitudes.
    amp: Vec<f32>,
    sum_amp: f64,
}

impl PupilMetrics {
    /// From an aperture amplitude on the pupil grid (`n * n`; 0 outside).
    pub fn new(amplitude: &[f32]) -> Self {
        let idx: Vec<u32> = (0..amplitude.len() as u32)
            .filter(|&i| amplitude[i as usize] != 0.0)
            .collect();
        let amp: Vec<f32> = idx.iter().map(|&i| amplitude[i as usize]).collect();
        let sum_amp = amp.iter().map(|&a| a as f64).sum();
        PupilMetrics { idx, amp, sum_amp }
    }

    /// Number of pupil pixels.
    pub fn len(&self) -> usize {
        self.idx.len()
    }

    /// Whether the pupil holds no pixel.
    pub fn is_empty(&self) -> bool {
        self.idx.is_empty()
    }

    /// On-axis Strehl ratio of the residual phase `phase` (rad, `n * n`).
    pub fn strehl(&self, phase: &[f32]) -> f64 {
        let mut sum = [0f64; 2];
        crate::kernels::cis_sum(phase, &self.idx, &self.amp, &mut sum);
        let (re, im) = (sum[0], sum[1]);
        (re * re + im * im) / (self.sum_amp * self.sum_amp)
    }

    /// Piston-removed RMS of `phase` over the pupil (rad), amplitude-weighted.
    pub fn rms(&self, phase: &[f32]) -> f64 {
        let (mut s1, mut s2, mut w) = (0f64, 0f64, 0f64);
        for (&k, &a) in self.idx.iter().zip(&self.amp) {
            let v = phase[k as usize] as f64;
            let a = a as f64;
            s1 += a * v;
            s2 += a * v * v;
            w += a;
        }
        let m = s1 / w;
        (s2 / w - m * m).max(0.0).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;

    fn pupil(n: usize) -> (PupilMetrics, Vec<bool>) {
        let m = Grid::new(n, 8.0).circular_mask(8.0);
        let a: Vec<f32> = m.iter().map(|&b| b as u8 as f32).collect();
        (PupilMetrics::new(&a), m)
    }

    #[test]
    fn strehl_equals_a_direct_f64_sum() {
        let (m, mask) = pupil(256);
        let n = 256;
        let phase: Vec<f32> = (0..n * n)
            .map(|k| ((k * 7919 % 10007) as f32 / 10007.0 - 0.5) * 2.5 + (k % n) as f32 * 0.01)
            .collect();
        let (mut re, mut im, mut w) = (0f64, 0f64, 0f64);
        for (k, &inside) in mask.iter().enumerate() {
            if inside {
                let p = phase[k] as f64;
                re += p.cos();
                im += p.sin();
                w += 1.0;
            }
        }
        let direct = (re * re + im * im) / (w * w);
        let s = m.strehl(&phase);
        assert!(
            (s - direct).abs() < 1e-6 * direct.max(1e-3),
            "{s} vs {direct}"
        );
    }

    #[test]
    fn flat_residual_has_unit_strehl() {
        let (p, _) = pupil(64);
        assert!((p.strehl(&vec![0.0; 64 * 64]) - 1.0).abs() < 1e-12);
        // Piston does not matter.
        assert!((p.strehl(&vec![2.5; 64 * 64]) - 1.0).abs() < 1e-5);
        assert!(p.rms(&vec![2.5; 64 * 64]) < 1e-6);
    }

    #[test]
    fn small_aberration_follows_marechal() {
        // A zero-mean pseudo-random phase of sigma = 0.2 rad: S ~ exp(-sigma^2) (extended
        // Marechal approximation; exact for Gaussian statistics to O(1/N)).
        let (p, mask) = pupil(128);
        let n = 128;
        let mut state = 12345u64;
        let mut ph = vec![0f32; n * n];
        for v in ph.iter_mut() {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u1 = ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u2 = ((state >> 11) as f64) / (1u64 << 53) as f64;
            *v = (0.2 * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32;
        }
        let sigma = p.rms(&ph);
        assert!((sigma - 0.2).abs() < 0.01, "sigma {sigma}");
        let s = p.strehl(&ph);
        let expect = (-sigma * sigma).exp();
        assert!((s - expect).abs() < 0.01 * expect, "strehl {s} vs {expect}");
        // A pure tilt of 1 rad peak over the pupil lowers the Strehl below 1 as predicted by
        // the exact sum.
        let c = Grid::new(n, 8.0).coords();
        let mut tilt = vec![0f32; n * n];
        let (mut re, mut im, mut cnt) = (0f64, 0f64, 0f64);
        for (r, _) in c.iter().enumerate() {
            for (q, x) in c.iter().enumerate() {
                tilt[r * n + q] = (x / 4.0) as f32;
                if mask[r * n + q] {
                    re += (x / 4.0).cos();
                    im += (x / 4.0).sin();
                    cnt += 1.0;
                }
            }
        }
        let exact = (re * re + im * im) / (cnt * cnt);
        assert!((p.strehl(&tilt) - exact).abs() < 1e-6);
    }
}
