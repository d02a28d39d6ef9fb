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
//! is a whole number of pixels) share one precomputed kernel patch.
//!
//! Two evaluation paths give the same result up to float rounding (~1e-7 relative):
//!
//! * **Regular (polyphase) path**, used when every actuator shares one kernel and the pitch is a
//!   whole number `P` of pixels (both presets: `P = 8`). With `x = c_off + P qx + px`
//!   (`0 <= px < P`) and likewise for rows, each output pixel is
//!   `phi[y][x] = sum_{t, u} C[qy - t][qx - u] * K[P t + py][P u + px]` over a few taps (at
//!   paper size 6 x 6, of which 31.5 per pixel on average are nonzero). The coefficient rows are
//!   upsampled (each value repeated `P` times) into a small aligned stack ring, so that a tap is
//!   one load and one fused multiply-add per vector of output pixels, accumulated in registers
//!   (128 pixels per block with AVX-512) and written once. The adjoint runs the same taps the
//!   other way round, one band of `P` pupil rows at a time. Kernels are compiled portable, AVX2
//!   and AVX-512, all with the same operations in the same order (bit-identical results).
//! * **General path**: adds `c_i * patch` row by row (a vectorised axpy per patch row, about 2 M
//!   multiply-adds at paper size); used for irregular layouts and for sparse coefficient vectors
//!   (single-actuator pokes), where it only touches the nonzero patches.

use crate::config::SimConfig;
use crate::cpu::{self, Tier};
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
    /// Polyphase form of the same operator, when the layout is regular (see the module docs).
    regular: Option<Regular>,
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
        let pitch_px = cfg
            .pupil_pixels
            .is_multiple_of(na)
            .then_some(cfg.pupil_pixels / na);
        let regular = pitch_px.and_then(|p| Regular::new(p, &kernels, &placements));
        Ok(DeformableMirror {
            grid,
            positions,
            kernels,
            placements,
            regular,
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
        self.apply(self.path_for(coeffs), coeffs, out, false);
        Ok(())
    }

    /// `out += sum_i coeffs[i] * f_i` (lengths checked by the caller).
    pub(crate) fn add_phase(&self, coeffs: &[f32], out: &mut [f32]) {
        self.apply(self.path_for(coeffs), coeffs, out, true);
    }

    /// The faster path for this coefficient vector: the regular one unless it does not apply or
    /// fewer than 1/4 of the coefficients are nonzero (the general path skips zero actuators, so
    /// it wins for pokes and other sparse vectors).
    fn path_for(&self, coeffs: &[f32]) -> Path {
        match self.regular {
            Some(_) if coeffs.iter().filter(|&&c| c != 0.0).count() * 4 >= coeffs.len() => {
                Path::Regular(best_isa())
            }
            _ => Path::General,
        }
    }

    /// `out = phi` (or `out += phi` when `accumulate`) on path `path` (lengths already checked;
    /// falls back to the general path when the regular one does not apply).
    fn apply(&self, path: Path, coeffs: &[f32], out: &mut [f32], accumulate: bool) {
        let n = self.grid.n;
        match (path, &self.regular) {
            (Path::Regular(isa), Some(reg)) => {
                regular_phase(isa, vectors(isa), n, reg, coeffs, out, accumulate)
            }
            _ => {
                if !accumulate {
                    out.fill(0.0);
                }
                add_patches(n, &self.kernels, &self.placements, coeffs, out);
            }
        }
    }

    /// Adjoint on path `path` (lengths already checked).
    fn apply_adjoint(&self, path: Path, phase: &[f32], weight: &[f32], out: &mut [f32]) {
        let n = self.grid.n;
        match (path, &self.regular) {
            (Path::Regular(isa), Some(reg)) if reg.adj_strip > 0 => {
                regular_adjoint(isa, vectors(isa), n, reg, phase, weight, out)
            }
            _ => project_patches(n, &self.kernels, &self.placements, phase, weight, out),
        }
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
        let path = match self.regular {
            Some(_) => Path::Regular(best_isa()),
            None => Path::General,
        };
        self.apply_adjoint(path, phase, weight, out);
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

/// Which evaluation path to use (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Path {
    /// Patch-by-patch axpy (any layout).
    General,
    /// Polyphase taps, compiled for the given instruction set.
    Regular(Isa),
}

/// Instruction sets the regular-path kernels are compiled for ([`crate::cpu::FLOAT_TIERS`]).
/// All variants run the same operations in the same order, so they give bit-identical results.
/// A tap is a fused multiply-add (`mul_add`): one instruction with FMA (0.87x the AVX-512 phase
/// time of separate ones, `dm_timing_paper`, 2-core Sapphire Rapids VM, 2026-12-14), a libm call
/// in the portable variant on x86-64 (the forced `NLWFS_ISA=portable` tier, and CPUs without
/// FMA, which predate 2013).
type Isa = Tier;

/// The widest variant the selected tier runs.
fn best_isa() -> Isa {
    cpu::pick(cpu::FLOAT_TIERS, cpu::tier())
}

/// `LANES`-wide vectors per register block: what fits the register file next to the tap vector
/// and temporaries (8 zmm; 8 ymm = 4 x 16 floats; 8 xmm = 2 x 16 floats).
fn vectors(isa: Isa) -> usize {
    match isa {
        Tier::Portable => 2,
        Tier::Avx2 => 4,
        _ => 8,
    }
}

/// Every variant this CPU runs at the selected tier.
#[cfg(test)]
fn available_isas() -> Vec<Isa> {
    Tier::all_available()
        .into_iter()
        .filter(|t| cpu::FLOAT_TIERS.contains(t))
        .collect()
}

/// Like [`kernels::dispatched!`], with an AVX-512F variant as well and the variant chosen by an
/// explicit leading `isa: Isa` argument (falling back to a narrower one when the CPU lacks it).
macro_rules! multiversioned {
    ($(#[$m:meta])* fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        fn $name(isa: Isa, $($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) { imp($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { imp($($arg),*) }
                if isa >= Tier::Avx512 && cpu::avx512() {
                    // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if isa >= Tier::Avx2 && cpu::avx2() {
                    // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            let _ = isa;
            imp($($arg),*)
        }
    };
}

/// Vector width (floats) of one tap load: a 512-bit register.
const LANES: usize = 16;
/// Most `LANES`-wide vectors of output accumulated together in registers.
const MAX_VECTORS: usize = 8;
/// Largest register block (pixels).
const MAX_BLOCK: usize = MAX_VECTORS * LANES;
/// Pupil columns per pass of the phase (a multiple of `MAX_BLOCK`).
const STRIP: usize = 128;
/// Most upsampled columns per pass of the adjoint (a multiple of `MAX_BLOCK`).
const ADJ_STRIP: usize = 256;
/// Largest number of taps per axis (`ceil(kernel width / P)`) the regular path supports.
const MAX_TAPS: usize = 12;
/// Largest `P * (taps - 1)` (pixels) the regular path supports.
const MAX_REACH: usize = 128;
/// Row length of the phase's ring of upsampled coefficient rows (a multiple of `LANES`). The
/// ring, `4 ROW MAX_TAPS` floats, is 48 KiB of stack.
const ROW: usize = STRIP + MAX_REACH;
/// Shift (floats) of the second copy of each phase ring row, which keeps tap loads aligned.
const HALF: usize = LANES / 2;
/// Size (floats) of the adjoint's buffer for one band of `p` weighted phase rows (32 KiB of
/// stack, plus 12 KiB of partial sums).
const ADJ_BAND: usize = 8 * 1024;

/// Cache-line aligned stack buffer (so that aligned offsets give aligned vector loads).
#[repr(align(64))]
struct Aligned<T>(T);

/// One tap of a register block: the tap vectors at `taps[tap..]` times the staged values
/// `shift` floats after the block's start.
#[derive(Debug, Clone, Copy)]
struct Tap {
    shift: u32,
    tap: u32,
}

/// Polyphase description of a DM whose actuators share one kernel on a grid of integer pitch.
///
/// Actuator `(iy, ix)` of the `ny x nx` bounding grid has its (trimmed, `p ty x p tx`) kernel
/// origin at pupil pixel `(r_off + p iy, c_off + p ix)`; its coefficient index is
/// `slots[iy * nx + ix]` (`u32::MAX` for grid points without an actuator).
#[derive(Debug, Clone)]
struct Regular {
    /// Pitch (pixels).
    p: usize,
    ny: usize,
    nx: usize,
    r_off: isize,
    c_off: isize,
    /// Taps per axis: `ceil(trimmed kernel height / p)`, `ceil(width / p)`.
    ty: usize,
    tx: usize,
    /// Row-major `ny x nx` coefficient indices.
    slots: Vec<u32>,
    /// For each kernel row `r = p t + py` and tap column `u < tx` (row-major) the values
    /// `K[r][p u + m % p]` for `m in 0..p + LANES`: the tap vector at phase `m0 < p` is
    /// `[m0..m0 + LANES]`.
    taps: Vec<f32>,
    /// Phase schedule: the nonzero taps `(t, u)` of output row phase `py` are
    /// `fwd[fwd_at[py]..fwd_at[py + 1]]`, `shift` locating (in the phase's ring, see
    /// [`phase_blocks`]) upsampled column `p (tx - 1 - u)` of actuator row `qy - t`.
    fwd: Vec<Tap>,
    fwd_at: Vec<usize>,
    /// Adjoint schedule: the nonzero taps `(r = p t + py, u)` of tap row `t` are
    /// `adj[adj_at[t]..adj_at[t + 1]]`, `shift = py adj_row + p u` (the offset in the
    /// adjoint's band buffer, see [`adjoint_blocks`]).
    adj: Vec<Tap>,
    adj_at: Vec<usize>,
    /// Upsampled columns per adjoint pass (a multiple of `MAX_BLOCK`), 0 when a band does not
    /// fit `ADJ_BAND` (the adjoint then takes the general path).
    adj_strip: usize,
    /// Row length of the adjoint's band buffer (a multiple of `LANES`).
    adj_row: usize,
}

impl Regular {
    /// The polyphase form of `placements` at pitch `p` pixels, or `None` when the layout is not
    /// regular (several kernels, offsets not multiples of `p`) or exceeds the stack buffers.
    fn new(p: usize, kernels: &[Kernel], placements: &[Placement]) -> Option<Regular> {
        let [k] = kernels else { return None };
        if p == 0 || placements.is_empty() {
            return None;
        }
        let s = k.size;
        let nonzero = |r: usize, c: usize| k.values[r * s + c] != 0.0;
        let rows: Vec<usize> = (0..s).filter(|&r| (0..s).any(|c| nonzero(r, c))).collect();
        let cols: Vec<usize> = (0..s).filter(|&c| (0..s).any(|r| nonzero(r, c))).collect();
        let (&ra, &rb) = (rows.first()?, rows.last()?);
        let (&ca, &cb) = (cols.first()?, cols.last()?);
        let (h, w) = (rb + 1 - ra, cb + 1 - ca);
        let (ty, tx) = (h.div_ceil(p), w.div_ceil(p));
        let reach = p * (tx - 1);
        if ty > MAX_TAPS || tx > MAX_TAPS || reach > MAX_REACH {
            return None;
        }
        let base_r = placements.iter().map(|q| q.row0).min()?;
        let base_c = placements.iter().map(|q| q.col0).min()?;
        let pi = p as isize;
        let mut cells = Vec::with_capacity(placements.len());
        for q in placements {
            let (dr, dc) = (q.row0 - base_r, q.col0 - base_c);
            if dr % pi != 0 || dc % pi != 0 {
                return None;
            }
            cells.push(((dr / pi) as usize, (dc / pi) as usize));
        }
        let ny = cells.iter().map(|c| c.0).max()? + 1;
        let nx = cells.iter().map(|c| c.1).max()? + 1;
        let mut slots = vec![u32::MAX; ny * nx];
        for (i, &(iy, ix)) in cells.iter().enumerate() {
            let slot = &mut slots[iy * nx + ix];
            if *slot != u32::MAX {
                return None;
            }
            *slot = u32::try_from(i).ok()?;
        }
        let kv = |r: usize, c: usize| {
            if r < h && c < w {
                k.values[(ra + r) * s + ca + c]
            } else {
                0.0
            }
        };
        let stride = p + LANES;
        let mut taps = Vec::with_capacity(ty * p * tx * stride);
        let mut live = Vec::with_capacity(ty * p);
        for r in 0..ty * p {
            let zero = |t: usize| (0..p).all(|m| kv(r, p * t + m) == 0.0);
            let lo = (0..tx).find(|&t| !zero(t)).unwrap_or(0);
            let hi = (0..tx).rev().find(|&t| !zero(t)).map_or(0, |t| t + 1);
            live.push(lo..hi.max(lo));
            for t in 0..tx {
                taps.extend((0..stride).map(|m| kv(r, p * t + m % p)));
            }
        }
        let tap = |r: usize, u: usize| u32::try_from((r * tx + u) * stride).ok();
        let (mut fwd, mut fwd_at) = (Vec::new(), vec![0]);
        for py in 0..p {
            for t in 0..ty {
                for u in live[t * p + py].clone() {
                    let (row, col) = (2 * ROW * (ty - 1 - t), p * (tx - 1 - u));
                    let shift = if col % LANES >= HALF {
                        row + ROW + col - HALF
                    } else {
                        row + col
                    };
                    let shift = u32::try_from(shift).ok()?;
                    let tap = tap(t * p + py, u)?;
                    fwd.push(Tap { shift, tap });
                }
            }
            fwd_at.push(fwd.len());
        }
        let reach_up = reach.next_multiple_of(LANES);
        let fit = (ADJ_BAND / p).saturating_sub(reach_up);
        let adj_strip = fit.min(ADJ_STRIP) / MAX_BLOCK * MAX_BLOCK;
        let adj_strip = if adj_strip >= p { adj_strip } else { 0 };
        let adj_row = adj_strip + reach_up;
        let (mut adj, mut adj_at) = (Vec::new(), vec![0]);
        for t in 0..ty {
            for py in 0..p {
                for u in live[t * p + py].clone() {
                    let shift = u32::try_from(py * adj_row + p * u).ok()?;
                    adj.push(Tap {
                        shift,
                        tap: tap(t * p + py, u)?,
                    });
                }
            }
            adj_at.push(adj.len());
        }
        Some(Regular {
            p,
            ny,
            nx,
            r_off: base_r + ra as isize,
            c_off: base_c + ca as isize,
            ty,
            tx,
            slots,
            taps,
            fwd,
            fwd_at,
            adj,
            adj_at,
            adj_strip,
            adj_row,
        })
    }

    /// Upsampled coefficient row `iy` into `dst`: `dst[u] = coeffs[slot(iy, ix)]` with
    /// `ix = floor((x0 + u - c_off) / p)`, zero off the grid or where there is no actuator.
    #[inline(always)]
    fn upsample_row(&self, coeffs: &[f32], iy: isize, x0: isize, dst: &mut [f32]) {
        dst.fill(0.0);
        if iy < 0 || iy >= self.ny as isize {
            return;
        }
        let p = self.p as isize;
        let len = dst.len() as isize;
        let row = &self.slots[iy as usize * self.nx..(iy as usize + 1) * self.nx];
        for (ix, &slot) in row.iter().enumerate() {
            let a = self.c_off + p * ix as isize - x0;
            let (lo, hi) = (a.max(0), (a + p).min(len));
            if slot != u32::MAX && lo < hi {
                dst[lo as usize..hi as usize].fill(coeffs[slot as usize]);
            }
        }
    }
}

/// `acc[s][l] += u[s * LANES + l] * k_s[l]` for each listed vector `s`, with tap vector
/// `k_s = taps[tap + phase[s]..][..LANES]` (`phase[0]` for all when `shared`). Written out
/// vector by vector: as a loop over `s`, LLVM would vectorise across `s` (with gathers).
macro_rules! tap_vectors {
    (
        $acc:ident, $u:ident, $taps:ident, $tap:ident, $phase:ident, $shared:expr,
        [$($s:literal)*]
    ) => {{
        let at = $tap + $phase[0];
        let k0: &[f32; LANES] = $taps[at..at + LANES].try_into().expect("tap");
        $({
            let k: &[f32; LANES] = if $shared {
                k0
            } else {
                let at = $tap + $phase[$s];
                $taps[at..at + LANES].try_into().expect("tap")
            };
            let us: &[f32; LANES] = $u[$s * LANES..($s + 1) * LANES].try_into().expect("block");
            let a = &mut $acc[$s];
            for l in 0..LANES {
                a[l] = us[l].mul_add(k[l], a[l]);
            }
        })*
    }};
}

/// One tap on a register block of `NV` (2, 4 or 8) vectors, reading `src[at..at + NV LANES]`
/// and the tap vectors at `taps[tap..]`: see [`tap_vectors!`].
#[inline(always)]
fn tap_block<const NV: usize, const SHARED: bool>(
    acc: &mut [[f32; LANES]; NV],
    src: &[f32],
    at: usize,
    taps: &[f32],
    tap: usize,
    phase: &[usize; NV],
) {
    let u = &src[at..at + NV * LANES];
    match NV {
        8 => tap_vectors!(acc, u, taps, tap, phase, SHARED, [0 1 2 3 4 5 6 7]),
        4 => tap_vectors!(acc, u, taps, tap, phase, SHARED, [0 1 2 3]),
        2 => tap_vectors!(acc, u, taps, tap, phase, SHARED, [0 1]),
        _ => unreachable!("register blocks are 2, 4 or 8 vectors"),
    }
}

/// Tap phases `(m0 + s LANES) mod p` of the `NV` vectors of a block whose first pixel has
/// phase `m0 < p`.
#[inline(always)]
fn block_phases<const NV: usize>(p: usize, m0: usize) -> [usize; NV] {
    let step = LANES % p;
    let mut m = m0;
    std::array::from_fn(|_| {
        let here = m;
        m += step;
        if m >= p {
            m -= p;
        }
        here
    })
}

/// Body of [`regular_phase`] for blocks of `NV` vectors; `SHARED` when `p` divides `LANES`, so
/// that every vector of every block uses the same tap phase.
#[inline(always)]
fn phase_blocks<const NV: usize, const SHARED: bool>(
    n: usize,
    reg: &Regular,
    coeffs: &[f32],
    out: &mut [f32],
    accumulate: bool,
) {
    let block = NV * LANES;
    let (p, ty) = (reg.p, reg.ty);
    let (pi, tyi) = (p as isize, ty as isize);
    let reach = p * (reg.tx - 1);
    // Ring of upsampled coefficient rows, each stored twice: actuator row `iy` is at slots
    // `iy mod ty` and `iy mod ty + ty`, so that for band `qy` the rows `qy - ty + 1 ..= qy`
    // are consecutive from slot `(qy + 1) mod ty`. A slot is two rows of `ROW` floats: the
    // values, then the values shifted left by `HALF`, so that every tap load of `p = 8` or 16
    // is aligned.
    let mut ring = Aligned([0f32; 4 * ROW * MAX_TAPS]);
    let ring = &mut ring.0;
    let qy_lo = (-reg.r_off).div_euclid(pi);
    let qy_hi = (n as isize - 1 - reg.r_off).div_euclid(pi);
    for xs in (0..n).step_by(STRIP) {
        let blocks = (n - xs).min(STRIP).div_ceil(block);
        // Ring rows cover pupil columns `[xs - reach, xs + blocks * block)`.
        let len = blocks * block + reach;
        let x_first = xs as isize - reach as isize;
        // Tap phases of each block of the strip (the same for every row).
        let mut phases = [[0usize; NV]; STRIP / LANES];
        for (b, ph) in phases.iter_mut().enumerate().take(blocks) {
            let m0 = ((xs + b * block) as isize - reg.c_off).rem_euclid(pi) as usize;
            *ph = block_phases(p, m0);
        }
        for qy in qy_lo..=qy_hi {
            // Actuator rows `qy - ty + 1 ..= qy` feed this band of `p` pupil rows.
            let first = if qy == qy_lo { qy - tyi + 1 } else { qy };
            for iy in first..=qy {
                let at = 2 * ROW * iy.rem_euclid(tyi) as usize;
                reg.upsample_row(coeffs, iy, x_first, &mut ring[at..at + len]);
                ring.copy_within(at + HALF..at + len, at + ROW);
                ring.copy_within(at..at + 2 * ROW, at + 2 * ROW * ty);
            }
            // Slot of row `qy - ty + 1` (tap `t = ty - 1`) of this band.
            let base = 2 * ROW * ((qy + 1).rem_euclid(tyi) as usize);
            for py in 0..p {
                let y = reg.r_off + pi * qy + py as isize;
                if y < 0 || y >= n as isize {
                    continue;
                }
                let sched = &reg.fwd[reg.fwd_at[py]..reg.fwd_at[py + 1]];
                let orow = &mut out[y as usize * n..(y as usize + 1) * n];
                for (b, phase) in phases.iter().enumerate().take(blocks) {
                    let mut acc = [[0f32; LANES]; NV];
                    let start = base + b * block;
                    for e in sched {
                        let (at, tap) = (start + e.shift as usize, e.tap as usize);
                        tap_block::<NV, SHARED>(&mut acc, ring, at, &reg.taps, tap, phase);
                    }
                    let x0 = xs + b * block;
                    let m = (n - x0).min(block);
                    let (acc, dst) = (&acc.as_flattened()[..m], &mut orow[x0..x0 + m]);
                    if accumulate {
                        for (o, a) in dst.iter_mut().zip(acc) {
                            *o += *a;
                        }
                    } else {
                        dst.copy_from_slice(acc);
                    }
                }
            }
        }
    }
}

/// Body of [`regular_adjoint`] for blocks of `NV` vectors (`SHARED` as in [`phase_blocks`]).
///
/// With `g = phase * weight`, actuator `(iy, ix)` gets `sum_{p'} A_iy[p ix + p']` over its `p`
/// upsampled columns, where
/// `A_iy[a] = sum_{t, py, u} K[p t + py][p u + a mod p] g[r_off + p (iy + t) + py][xa + a + p u]`.
/// The pupil rows are visited one band of `p` rows at a time (band `qy` feeds the actuator
/// rows `qy - t`); each band's g is staged once and the partial sums of the `ty` actuator rows
/// in progress are kept in a small ring, so that everything stays in L1.
#[inline(always)]
fn adjoint_blocks<const NV: usize, const SHARED: bool>(
    n: usize,
    reg: &Regular,
    phase: &[f32],
    weight: &[f32],
    out: &mut [f32],
) {
    let block = NV * LANES;
    let (p, ty) = (reg.p, reg.ty);
    let pi = p as isize;
    let (strip, row_len) = (reg.adj_strip, reg.adj_row);
    // The `p` rows of g of one band, `row_len` apart, holding pupil columns `xa + [0, row_len)`.
    let mut band = Aligned([0f32; ADJ_BAND]);
    let band = &mut band.0;
    // Partial sums `A_iy` of the actuator rows in progress: row `iy` at `ADJ_STRIP (iy mod ty)`.
    let mut sums = Aligned([0f32; ADJ_STRIP * MAX_TAPS]);
    let sums = &mut sums.0;
    let per_strip = strip / p;
    for ixs in (0..reg.nx).step_by(per_strip) {
        let nxs = (reg.nx - ixs).min(per_strip);
        let blocks = (nxs * p).div_ceil(block);
        // Upsampled column `a` of this strip is pupil column `xa + a`.
        let xa = reg.c_off + pi * ixs as isize;
        let x_lo = xa.clamp(0, n as isize) as usize;
        let x_hi = (xa + row_len as isize).clamp(0, n as isize) as usize;
        let (v0, v1) = ((x_lo as isize - xa) as usize, (x_hi as isize - xa) as usize);
        let mut phases = [[0usize; NV]; ADJ_STRIP / LANES];
        for (b, ph) in phases.iter_mut().enumerate().take(blocks) {
            *ph = block_phases(p, (b * block) % p);
        }
        for qy in 0..reg.ny + ty - 1 {
            // Stage g for the band's pupil rows (zero off the grid).
            let mut any = false;
            for py in 0..p {
                let y = reg.r_off + pi * qy as isize + py as isize;
                let dst = &mut band[py * row_len..(py + 1) * row_len];
                if y < 0 || y >= n as isize || x_lo >= x_hi {
                    dst.fill(0.0);
                    continue;
                }
                any = true;
                dst[..v0].fill(0.0);
                dst[v1..].fill(0.0);
                let at = y as usize * n;
                let (ph, w) = (&phase[at + x_lo..at + x_hi], &weight[at + x_lo..at + x_hi]);
                for ((g, a), b) in dst[v0..v1].iter_mut().zip(ph).zip(w) {
                    *g = *a * *b;
                }
            }
            for t in 0..ty {
                let Some(iy) = qy.checked_sub(t).filter(|&iy| iy < reg.ny) else {
                    continue;
                };
                let row = &mut sums[ADJ_STRIP * (iy % ty)..ADJ_STRIP * (iy % ty + 1)];
                let sched = &reg.adj[reg.adj_at[t]..reg.adj_at[t + 1]];
                if any || t == 0 {
                    for (b, phase) in phases.iter().enumerate().take(blocks) {
                        let dst = &mut row[b * block..(b + 1) * block];
                        // The first band of an actuator row starts its sums.
                        let mut acc: [[f32; LANES]; NV] = if t == 0 {
                            [[0.0; LANES]; NV]
                        } else {
                            std::array::from_fn(|s| {
                                dst[s * LANES..(s + 1) * LANES].try_into().expect("vector")
                            })
                        };
                        if any {
                            for e in sched {
                                let (at, tap) = (b * block + e.shift as usize, e.tap as usize);
                                tap_block::<NV, SHARED>(&mut acc, band, at, &reg.taps, tap, phase);
                            }
                        }
                        dst.copy_from_slice(acc.as_flattened());
                    }
                }
                if t == ty - 1 {
                    // Last band of actuator row `iy`: sum each actuator's `p` columns.
                    let slots = &reg.slots[iy * reg.nx + ixs..iy * reg.nx + ixs + nxs];
                    for (j, &slot) in slots.iter().enumerate() {
                        if slot != u32::MAX {
                            out[slot as usize] = row[j * p..(j + 1) * p].iter().sum();
                        }
                    }
                }
            }
        }
    }
}

multiversioned! {
    /// DM phase on the regular path: `out` (`n x n`, row-major) `=` (or `+=` when `accumulate`)
    /// `sum_i coeffs[i] f_i`, in register blocks of `vectors` x `LANES` pixels. Each output pixel
    /// is written once; its sum runs over the taps in a fixed order whatever the block size.
    fn regular_phase(
        vectors: usize,
        n: usize,
        reg: &Regular,
        coeffs: &[f32],
        out: &mut [f32],
        accumulate: bool,
    ) {
        match (vectors, LANES.is_multiple_of(reg.p)) {
            (8, true) => phase_blocks::<8, true>(n, reg, coeffs, out, accumulate),
            (8, false) => phase_blocks::<8, false>(n, reg, coeffs, out, accumulate),
            (4, true) => phase_blocks::<4, true>(n, reg, coeffs, out, accumulate),
            (4, false) => phase_blocks::<4, false>(n, reg, coeffs, out, accumulate),
            (_, true) => phase_blocks::<2, true>(n, reg, coeffs, out, accumulate),
            (_, false) => phase_blocks::<2, false>(n, reg, coeffs, out, accumulate),
        }
    }
}

multiversioned! {
    /// DM adjoint on the regular path (requires `reg.adj_strip > 0`): `out[i] = sum_pixels f_i *
    /// weight * phase` (`phase`, `weight`: `n x n`; `out`: one value per actuator), in blocks of
    /// `vectors` x `LANES` upsampled columns.
    fn regular_adjoint(
        vectors: usize,
        n: usize,
        reg: &Regular,
        phase: &[f32],
        weight: &[f32],
        out: &mut [f32],
    ) {
        match (vectors, LANES.is_multiple_of(reg.p)) {
            (8, true) => adjoint_blocks::<8, true>(n, reg, phase, weight, out),
            (8, false) => adjoint_blocks::<8, false>(n, reg, phase, weight, out),
            (4, true) => adjoint_blocks::<4, true>(n, reg, phase, weight, out),
            (4, false) => adjoint_blocks::<4, false>(n, reg, phase, weight, out),
            (_, true) => adjoint_blocks::<2, true>(n, reg, phase, weight, out),
            (_, false) => adjoint_blocks::<2, false>(n, reg, phase, weight, out),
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

    /// Deterministic pseudo-random values in `[-1, 1)` (xorshift64*).
    fn noise(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s >> 12;
                s ^= s << 25;
                s ^= s >> 27;
                let r = s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40;
                r as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    fn cfg(pupil_pixels: usize, actuators_across: usize) -> SimConfig {
        SimConfig {
            pupil_pixels,
            actuators_across,
            output_pixels: (pupil_pixels / 4).max(4),
            filter_halfwidth_lod: 16.0,
            ..SimConfig::default()
        }
    }

    /// (relative RMS, max abs relative to max |b|) difference of `a` from the reference `b`.
    fn diff(a: &[f32], b: &[f32]) -> (f64, f64) {
        let (mut e2, mut r2, mut emax, mut peak) = (0f64, 0f64, 0f64, 0f64);
        for (&x, &y) in a.iter().zip(b) {
            let e = (x as f64 - y as f64).abs();
            e2 += e * e;
            r2 += y as f64 * y as f64;
            emax = emax.max(e);
            peak = peak.max((y as f64).abs());
        }
        ((e2 / r2.max(1e-300)).sqrt(), emax / peak.max(1e-300))
    }

    /// Pupil sizes / actuator counts: paper (P = 8), quick (P = 8), P = 16, P = 8 with a partial
    /// last strip (n = 200), P = 12 with a partial block (n = 120), P = 7, and irregular pitches
    /// that use the general path.
    const LAYOUTS: [(usize, usize); 8] = [
        (256, 32),
        (128, 16),
        (256, 16),
        (200, 25),
        (120, 10),
        (112, 16),
        (100, 12),
        (90, 8),
    ];

    #[test]
    fn regular_path_applies_exactly_to_regular_layouts() {
        for (n, na) in [
            (256, 32),
            (128, 16),
            (256, 16),
            (120, 10),
            (112, 16),
            (64, 8),
        ] {
            let dm = DeformableMirror::new(&cfg(n, na)).unwrap();
            let reg = dm.regular.as_ref().expect("regular layout");
            assert!(reg.adj_strip > 0, "{n} px, {na} across: adjoint");
        }
        for (n, na) in [(100, 12), (90, 8)] {
            let dm = DeformableMirror::new(&cfg(n, na)).unwrap();
            assert!(dm.kernels.len() > 1 && dm.regular.is_none(), "{n} px, {na}");
        }
    }

    #[test]
    fn regular_phase_matches_general() {
        for (k, &(n, na)) in LAYOUTS.iter().enumerate() {
            let dm = DeformableMirror::new(&cfg(n, na)).unwrap();
            let mut c = noise(dm.num_actuators(), k as u64);
            c[3] = 0.0;
            let mut reference = vec![0f32; n * n];
            dm.apply(Path::General, &c, &mut reference, false);
            let mut first: Option<Vec<f32>> = None;
            for isa in available_isas() {
                // Stale values in `out` must be overwritten.
                let mut out = noise(n * n, 99);
                dm.apply(Path::Regular(isa), &c, &mut out, false);
                let (rel, max) = diff(&out, &reference);
                assert!(
                    rel <= 1e-6 && max <= 1e-6,
                    "{n}/{na} {isa:?}: {rel:e} {max:e}"
                );
                match &first {
                    Some(f) => assert!(
                        f.iter().zip(&out).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{n}/{na}: {isa:?} not bit-identical to the portable variant"
                    ),
                    None => first = Some(out),
                }
            }
            // Accumulating form: `out += phi`.
            let base = noise(n * n, 7);
            let mut out = base.clone();
            dm.add_phase(&c, &mut out);
            let expect: Vec<f32> = base.iter().zip(&reference).map(|(a, b)| a + b).collect();
            let (rel, _) = diff(&out, &expect);
            assert!(rel < 1e-6, "{n}/{na} add_phase: {rel:e}");
        }
    }

    #[test]
    fn regular_adjoint_matches_general() {
        for (k, &(n, na)) in LAYOUTS.iter().enumerate() {
            let dm = DeformableMirror::new(&cfg(n, na)).unwrap();
            let ph = noise(n * n, 10 + k as u64);
            let w: Vec<f32> = noise(n * n, 20 + k as u64)
                .iter()
                .map(|v| v.abs())
                .collect();
            let mut reference = vec![0f32; dm.num_actuators()];
            dm.apply_adjoint(Path::General, &ph, &w, &mut reference);
            let mut first: Option<Vec<f32>> = None;
            for isa in available_isas() {
                let mut out = vec![f32::NAN; dm.num_actuators()];
                dm.apply_adjoint(Path::Regular(isa), &ph, &w, &mut out);
                let (rel, max) = diff(&out, &reference);
                assert!(
                    rel <= 1e-6 && max <= 1e-6,
                    "{n}/{na} {isa:?}: {rel:e} {max:e}"
                );
                match &first {
                    Some(f) => assert!(
                        f.iter().zip(&out).all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{n}/{na}: {isa:?} not bit-identical to the portable variant"
                    ),
                    None => first = Some(out),
                }
            }
        }
    }

    #[test]
    fn adjoint_is_the_transpose_on_every_layout() {
        for (k, &(n, na)) in LAYOUTS.iter().enumerate() {
            let dm = DeformableMirror::new(&cfg(n, na)).unwrap();
            let c = noise(dm.num_actuators(), 30 + k as u64);
            let ph = noise(n * n, 40 + k as u64);
            let w: Vec<f32> = noise(n * n, 50 + k as u64)
                .iter()
                .map(|v| v.abs())
                .collect();
            let mut fc = vec![0f32; n * n];
            dm.phase_into(&c, &mut fc).unwrap();
            let lhs: f64 = (0..n * n)
                .map(|i| fc[i] as f64 * w[i] as f64 * ph[i] as f64)
                .sum();
            let mut ft = vec![0f32; dm.num_actuators()];
            dm.adjoint_into(&ph, &w, &mut ft).unwrap();
            let rhs: f64 = c.iter().zip(&ft).map(|(a, b)| *a as f64 * *b as f64).sum();
            // Scale: the same sum with absolute values (no cancellation).
            let scale: f64 = c
                .iter()
                .zip(&ft)
                .map(|(a, b)| (*a as f64 * *b as f64).abs())
                .sum();
            assert!(
                (lhs - rhs).abs() <= 1e-6 * scale,
                "{n}/{na}: {lhs} vs {rhs} (scale {scale})"
            );
        }
    }

    #[test]
    fn sparse_coefficients_use_the_general_path() {
        let dm = DeformableMirror::new(&SimConfig::default()).unwrap();
        let mut c = vec![0f32; dm.num_actuators()];
        assert_eq!(dm.path_for(&c), Path::General);
        c[5] = 1.0;
        assert_eq!(dm.path_for(&c), Path::General);
        c.iter_mut().for_each(|v| *v = 0.5);
        assert_eq!(dm.path_for(&c), Path::Regular(best_isa()));
    }

    /// Timings at paper size (`cargo test -p nlwfs-core --release dm_timing -- --ignored
    /// --nocapture`): median and best over short batches, general path vs each regular variant.
    #[test]
    #[ignore]
    fn dm_timing_paper() {
        use std::time::Instant;
        let dm = DeformableMirror::new(&SimConfig::default()).unwrap();
        let n = dm.grid().n;
        let c = noise(dm.num_actuators(), 1);
        let ph = noise(n * n, 2);
        let w = vec![1f32; n * n];
        let mut out = vec![0f32; n * n];
        let mut proj = vec![0f32; dm.num_actuators()];
        let median = |f: &mut dyn FnMut()| {
            let mut t: Vec<f64> = (0..200)
                .map(|_| {
                    let t0 = Instant::now();
                    for _ in 0..5 {
                        f();
                    }
                    t0.elapsed().as_secs_f64() / 5.0 * 1e6
                })
                .collect();
            t.sort_by(f64::total_cmp);
            (t[t.len() / 2], t[0])
        };
        let mut paths = vec![Path::General];
        paths.extend(available_isas().into_iter().map(Path::Regular));
        // Optional filter, e.g. `DM_TIMING=Avx512` (matched against the printed path names).
        let only = std::env::var("DM_TIMING").unwrap_or_default();
        for path in paths
            .into_iter()
            .filter(|p| format!("{p:?}").contains(&only))
        {
            let (fm, fb) = median(&mut || dm.apply(path, &c, &mut out, false));
            let (am, ab) = median(&mut || dm.apply_adjoint(path, &ph, &w, &mut proj));
            println!(
                "{path:?}: phase {fm:.1} us (best {fb:.1}), adjoint {am:.1} us (best {ab:.1}), median"
            );
        }
    }
}
