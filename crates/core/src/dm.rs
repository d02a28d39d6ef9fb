//! Deformable mirror with Gaussian influence functions.
//!
//! A square grid of `actuators_across` actuators with pitch `D / actuators_across`, centred on
//! the pupil; actuators whose centre lies within `D/2 + pitch/2` of the axis are kept (848 for
//! the paper's 32 across). Influence function, with `sigma = influence_sigma_pitch * pitch` and
//! cut-off radius `rc = influence_cutoff_pitch * pitch`:
//!
//! `f(r) = exp(-r^2 / (2 sigma^2)) - exp(-rc^2 / (2 sigma^2))` for `r < rc`, else 0,
//!
//! so that it is continuous at the cut-off. Coefficients are radians of phase at the sensing
//! wavelength per unit influence function, so the DM phase is `phi = sum_i c_i f_i`.
//!
//! Actuators that share a sub-pixel offset relative to the pupil grid (all of them when the pitch
//! is a whole number of pixels) share one precomputed kernel patch; the phase is built by adding
//! `c_i * patch` row by row (a vectorised axpy), about 2 M multiply-adds at paper size.

use crate::config::SimConfig;
use crate::error::{Error, Result};
use crate::grid::Grid;
use crate::kernels;

#[derive(Debug, Clone)]
struct Kernel {
    /// Patch side (pixels).
    size: usize,
    /// Row-major `size x size` values.
    values: Vec<f32>,
    /// Per patch row, the column range `[start, end)` holding the nonzero values.
    spans: Vec<(usize, usize)>,
}

#[derive(Debug, Clone, Copy)]
struct Placement {
    kernel: usize,
    /// Grid row/col of the patch's (0, 0) pixel (may be negative near the edges).
    row0: isize,
    col0: isize,
}

/// The deformable mirror: actuator positions and influence functions on the pupil grid.
#[derive(Debug, Clone)]
pub struct DeformableMirror {
    grid: Grid,
    /// Actuator centres (x, y) in metres, row-major order over the actuator grid.
    positions: Vec<(f64, f64)>,
    kernels: Vec<Kernel>,
    placements: Vec<Placement>,
}

impl DeformableMirror {
    /// Build the DM of `cfg` on its pupil grid (`pupil_pixels` across `diameter_m`).
    pub fn new(cfg: &SimConfig) -> Result<Self> {
        cfg.validate()?;
        let grid = Grid::new(cfg.pupil_pixels, cfg.diameter_m);
        let d = cfg.diameter_m;
        let pitch = cfg.actuator_pitch_m();
        let na = cfg.actuators_across;
        let keep_r = d / 2.0 + pitch / 2.0;
        let sigma = cfg.influence_sigma_pitch * pitch;
        let rc = cfg.influence_cutoff_pitch * pitch;
        let floor = (-rc * rc / (2.0 * sigma * sigma)).exp();
        let dx = grid.delta();
        let mut positions = Vec::new();
        for iy in 0..na {
            for ix in 0..na {
                let x = -d / 2.0 + (ix as f64 + 0.5) * pitch;
                let y = -d / 2.0 + (iy as f64 + 0.5) * pitch;
                if (x * x + y * y).sqrt() <= keep_r * (1.0 + 1e-12) {
                    positions.push((x, y));
                }
            }
        }
        if positions.is_empty() {
            return Err(Error::config(
                "actuators_across",
                "no actuator lies within the pupil",
            ));
        }
        // Patch: all pixels whose centre is within rc of the actuator, on a square of side
        // `size` starting at the first pixel index >= (centre - rc).
        let mut kernels: Vec<Kernel> = Vec::new();
        let mut keys: Vec<(f64, f64)> = Vec::new();
        let mut placements = Vec::with_capacity(positions.len());
        for &(x, y) in &positions {
            // Continuous pixel index of the actuator centre.
            let px = (x + d / 2.0) / dx - 0.5;
            let py = (y + d / 2.0) / dx - 0.5;
            let r_pix = rc / dx;
            let col0 = (px - r_pix).ceil() as isize;
            let row0 = (py - r_pix).ceil() as isize;
            let fx = px - col0 as f64;
            let fy = py - row0 as f64;
            // Patch side rounded up to a multiple of 8 so that patch rows are whole SIMD vectors
            // (the extra values are zeros).
            let size = ((2.0 * r_pix).floor() as usize + 2).div_ceil(8) * 8;
            let found = keys
                .iter()
                .position(|&(kx, ky)| (kx - fx).abs() < 1e-9 && (ky - fy).abs() < 1e-9);
            let kernel = match found {
                Some(k) => k,
                None => {
                    let mut values = vec![0f32; size * size];
                    for r in 0..size {
                        for c in 0..size {
                            let ddx = (c as f64 - fx) * dx;
                            let ddy = (r as f64 - fy) * dx;
                            let rr = (ddx * ddx + ddy * ddy).sqrt();
                            if rr < rc {
                                let v = (-rr * rr / (2.0 * sigma * sigma)).exp() - floor;
                                values[r * size + c] = v as f32;
                            }
                        }
                    }
                    let spans = (0..size)
                        .map(|r| {
                            let row = &values[r * size..(r + 1) * size];
                            match row.iter().position(|&v| v != 0.0) {
                                Some(a) => {
                                    let b = size
                                        - row.iter().rev().position(|&v| v != 0.0).unwrap_or(0);
                                    // Widen to a multiple of 8 (zeros), inside the patch.
                                    let w = (b - a).div_ceil(8) * 8;
                                    let b2 = (a + w).min(size);
                                    (b2.saturating_sub(w), b2)
                                }
                                None => (0, 0),
                            }
                        })
                        .collect();
                    keys.push((fx, fy));
                    kernels.push(Kernel {
                        size,
                        values,
                        spans,
                    });
                    kernels.len() - 1
                }
            };
            placements.push(Placement { kernel, row0, col0 });
        }
        Ok(DeformableMirror {
            grid,
            positions,
            kernels,
            placements,
        })
    }

    /// Number of actuators (848 at paper size).
    pub fn num_actuators(&self) -> usize {
        self.positions.len()
    }

    /// Actuator centres (x, y) in metres.
    pub fn positions(&self) -> &[(f64, f64)] {
        &self.positions
    }

    /// Pixels per side of the pupil grid.
    pub fn grid(&self) -> Grid {
        self.grid
    }

    /// DM phase (radians) on the pupil grid, written into `out` (`n * n`, overwritten).
    pub fn phase_into(&self, coeffs: &[f32], out: &mut [f32]) -> Result<()> {
        let n = self.grid.n;
        if coeffs.len() != self.num_actuators() {
            return Err(Error::shape("coeffs", self.num_actuators(), coeffs.len()));
        }
        if out.len() != n * n {
            return Err(Error::shape("phase", n * n, out.len()));
        }
        out.fill(0.0);
        self.add_phase(coeffs, out);
        Ok(())
    }

    /// `out += sum_i coeffs[i] * f_i` (lengths checked by the caller).
    pub(crate) fn add_phase(&self, coeffs: &[f32], out: &mut [f32]) {
        add_patches(self.grid.n, &self.kernels, &self.placements, coeffs, out);
    }

    /// Adjoint of the DM: `out[i] = sum_pixels f_i * weight * phase` (`out`: `n_act`).
    pub fn adjoint_into(&self, phase: &[f32], weight: &[f32], out: &mut [f32]) -> Result<()> {
        let n = self.grid.n;
        if phase.len() != n * n || weight.len() != n * n {
            return Err(Error::shape("phase", n * n, phase.len().min(weight.len())));
        }
        if out.len() != self.num_actuators() {
            return Err(Error::shape("coeffs", self.num_actuators(), out.len()));
        }
        project_patches(n, &self.kernels, &self.placements, phase, weight, out);
        Ok(())
    }

    /// The influence function of actuator `i` on the pupil grid (`n * n`).
    pub fn influence(&self, i: usize) -> Result<Vec<f32>> {
        if i >= self.num_actuators() {
            return Err(Error::value(
                "actuator",
                format!("index {i} out of range 0..{}", self.num_actuators()),
            ));
        }
        let mut c = vec![0f32; self.num_actuators()];
        c[i] = 1.0;
        let mut out = vec![0f32; self.grid.n * self.grid.n];
        self.phase_into(&c, &mut out)?;
        Ok(out)
    }
}

/// Row `r` of patch `p`, clipped to its nonzero span and to the `n x n` grid: the index ranges
/// into the kernel values and into the grid, or `None` when nothing is left.
#[inline(always)]
fn clipped_row(
    n: usize,
    p: &Placement,
    k: &Kernel,
    r: usize,
) -> Option<(std::ops::Range<usize>, std::ops::Range<usize>)> {
    let n = n as isize;
    let row = p.row0 + r as isize;
    if row < 0 || row >= n {
        return None;
    }
    let (a, b) = k.spans[r];
    let c0 = (p.col0 + a as isize).max(0);
    let c1 = (p.col0 + b as isize).min(n);
    if c1 <= c0 {
        return None;
    }
    let base = (r * k.size) as isize - p.col0;
    Some((
        (base + c0) as usize..(base + c1) as usize,
        (row * n + c0) as usize..(row * n + c1) as usize,
    ))
}

/// `out += c * patch` for a `S x S` patch whose columns lie inside the `n x n` grid (rows
/// outside the grid are skipped).
#[inline(always)]
fn add_fixed<const S: usize>(n: usize, p: &Placement, c: f32, values: &[f32], out: &mut [f32]) {
    let c0 = p.col0 as usize;
    let r_lo = (-p.row0).max(0) as usize;
    let r_hi = (n as isize - p.row0).clamp(0, S as isize) as usize;
    for r in r_lo..r_hi {
        let start = (p.row0 + r as isize) as usize * n + c0;
        let orow: &mut [f32; S] = (&mut out[start..start + S]).try_into().expect("row");
        let krow: &[f32; S] = values[r * S..(r + 1) * S].try_into().expect("row");
        for j in 0..S {
            orow[j] += c * krow[j];
        }
    }
}

kernels::dispatched! {
    /// Add `c_i * patch_i` for every actuator, row by row over each patch's nonzero span.
    fn add_patches(
        n: usize,
        kernels: &[Kernel],
        placements: &[Placement],
        coeffs: &[f32],
        out: &mut [f32],
    ) {
        let n = n as isize;
        for (p, &c) in placements.iter().zip(coeffs) {
            if c == 0.0 {
                continue;
            }
            let k = &kernels[p.kernel];
            let s = k.size as isize;
            let interior = p.col0 >= 0 && p.col0 + s <= n;
            if interior && k.size == 56 {
                // The common case (8 pixels per pitch, 3-pitch cut-off): whole fixed-width rows,
                // zeros included, so that each row is seven unrolled vector operations.
                add_fixed::<56>(n as usize, p, c, &k.values, out);
                continue;
            }
            for r in 0..k.size {
                let Some((kr, g)) = clipped_row(n as usize, p, k, r) else {
                    continue;
                };
                let kr = &k.values[kr];
                let orow = &mut out[g];
                // Spans are whole multiples of 8 except where clipped at the grid edge.
                let mut o8 = orow.chunks_exact_mut(8);
                let mut k8 = kr.chunks_exact(8);
                for (o, v) in (&mut o8).zip(&mut k8) {
                    for j in 0..8 {
                        o[j] += c * v[j];
                    }
                }
                for (o, v) in o8.into_remainder().iter_mut().zip(k8.remainder()) {
                    *o += c * *v;
                }
            }
        }
    }
}

kernels::dispatched! {
    /// `out[i] = sum over patch i of kernel * weight * phase`.
    fn project_patches(
        n: usize,
        kernels: &[Kernel],
        placements: &[Placement],
        phase: &[f32],
        weight: &[f32],
        out: &mut [f32],
    ) {
        for (p, o) in placements.iter().zip(out.iter_mut()) {
            let k = &kernels[p.kernel];
            let mut acc = 0f32;
            for r in 0..k.size {
                let Some((kr, g)) = clipped_row(n, p, k, r) else {
                    continue;
                };
                let kr = &k.values[kr];
                let (lo, hi) = (g.start, g.end);
                let mut part = 0f32;
                for ((v, ph), w) in kr.iter().zip(&phase[lo..hi]).zip(&weight[lo..hi]) {
                    part += *v * *ph * *w;
                }
                acc += part;
            }
            *o = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_dm_has_848_actuators() {
        let dm = DeformableMirror::new(&SimConfig::default()).unwrap();
        assert_eq!(dm.num_actuators(), 848);
        assert_eq!(dm.kernels.len(), 1, "integer pitch: one shared kernel");
    }

    #[test]
    fn quick_dm_has_216_actuators() {
        let cfg = SimConfig {
            actuators_across: 16,
            pupil_pixels: 128,
            output_pixels: 32,
            ..SimConfig::default()
        };
        assert_eq!(DeformableMirror::new(&cfg).unwrap().num_actuators(), 216);
    }

    #[test]
    fn influence_function_shape() {
        let cfg = SimConfig::default();
        let dm = DeformableMirror::new(&cfg).unwrap();
        let g = dm.grid();
        let pitch = cfg.actuator_pitch_m();
        let floor = (-4.5f64).exp();
        // Pick an actuator in the middle of the pupil.
        let i = dm
            .positions()
            .iter()
            .position(|&(x, y)| (x - pitch / 2.0).abs() < 1e-9 && (y - pitch / 2.0).abs() < 1e-9)
            .unwrap();
        let (ax, ay) = dm.positions()[i];
        let f = dm.influence(i).unwrap();
        let c = g.coords();
        let mut max_err = 0f64;
        for (row, y) in c.iter().enumerate() {
            for (col, x) in c.iter().enumerate() {
                let r = ((x - ax).powi(2) + (y - ay).powi(2)).sqrt();
                let expect = if r < 3.0 * pitch {
                    (-r * r / (2.0 * pitch * pitch)).exp() - floor
                } else {
                    0.0
                };
                max_err = max_err.max((f[row * g.n + col] as f64 - expect).abs());
            }
        }
        assert!(max_err < 1e-6, "max error {max_err}");
        // Peak value: nearest pixels are (0.5, 0.5) pixels away from the centre.
        let peak = f.iter().cloned().fold(0f32, f32::max) as f64;
        let d = g.delta() * 0.5f64.sqrt();
        assert!((peak - ((-d * d / (2.0 * pitch * pitch)).exp() - floor)).abs() < 1e-6);
    }

    #[test]
    fn phase_is_linear_in_coefficients() {
        let dm = DeformableMirror::new(&SimConfig::default()).unwrap();
        let n = dm.grid().n;
        let na = dm.num_actuators();
        let c1: Vec<f32> = (0..na)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.1)
            .collect();
        let c2: Vec<f32> = (0..na)
            .map(|i| ((i * 13 % 7) as f32 - 3.0) * 0.05)
            .collect();
        let sum: Vec<f32> = c1.iter().zip(&c2).map(|(a, b)| a + b).collect();
        let mut p1 = vec![0f32; n * n];
        let mut p2 = vec![0f32; n * n];
        let mut p12 = vec![0f32; n * n];
        dm.phase_into(&c1, &mut p1).unwrap();
        dm.phase_into(&c2, &mut p2).unwrap();
        dm.phase_into(&sum, &mut p12).unwrap();
        for k in 0..n * n {
            assert!((p12[k] - p1[k] - p2[k]).abs() < 1e-5);
        }
    }

    #[test]
    fn adjoint_is_the_transpose() {
        // <F c, w phi> == <c, F^T w phi> for random c and phi.
        let cfg = SimConfig {
            pupil_pixels: 64,
            output_pixels: 16,
            actuators_across: 8,
            filter_halfwidth_lod: 16.0,
            ..SimConfig::default()
        };
        let dm = DeformableMirror::new(&cfg).unwrap();
        let n = 64;
        let na = dm.num_actuators();
        let c: Vec<f32> = (0..na)
            .map(|i| ((i * 31 % 17) as f32 - 8.0) * 0.1)
            .collect();
        let ph: Vec<f32> = (0..n * n)
            .map(|k| ((k * 7 % 23) as f32 - 11.0) * 0.05)
            .collect();
        let w: Vec<f32> = (0..n * n).map(|k| (k % 3) as f32).collect();
        let mut fc = vec![0f32; n * n];
        dm.phase_into(&c, &mut fc).unwrap();
        let lhs: f64 = (0..n * n)
            .map(|k| fc[k] as f64 * w[k] as f64 * ph[k] as f64)
            .sum();
        let mut ft = vec![0f32; na];
        dm.adjoint_into(&ph, &w, &mut ft).unwrap();
        let rhs: f64 = (0..na).map(|i| c[i] as f64 * ft[i] as f64).sum();
        assert!(
            (lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0),
            "{lhs} vs {rhs}"
        );
    }

    #[test]
    fn wrong_length_is_an_error() {
        let dm = DeformableMirror::new(&SimConfig::default()).unwrap();
        let mut out = vec![0f32; 256 * 256];
        assert!(dm.phase_into(&[0.0; 3], &mut out).is_err());
    }
}
