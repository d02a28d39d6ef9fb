//! Von Karman phase screens with frozen flow (single or multiple layers).
//!
//! # What it produces
//!
//! [`Atmosphere::phase_into`] writes the turbulent phase (radians at the *sensing* wavelength,
//! i.e. with `r0` scaled by [`SimConfig::r0_at_sensing_m`]) on the pupil grid: `N x N` samples
//! (`N = pupil_pixels`) across `D = diameter_m`, pixel centres `x_i = -D/2 + (i + 0.5) D/N`,
//! row-major `[row = y][col = x]`, `f32`. Each layer has the von Karman phase power spectrum
//!
//! `W(f) = 0.023 r0^(-5/3) (f^2 + 1/L0^2)^(-11/6)` (f in cycles/m, `W` in rad^2 m^2),
//!
//! and moves by frozen flow: at time `t` a layer with wind velocity `v` gives
//! `phi_t(x) = phi_0(x - v t)`, so features travel along the wind (direction `theta`, degrees
//! from +x towards +y). Layers add; layer `l` carries the fraction `c_l` of the total `Cn^2`,
//! i.e. `r0_l = r0 c_l^(-3/5)`.
//!
//! # Method, and why
//!
//! Each layer is a *two-scale periodic FFT screen* stored as cubic B-spline coefficients:
//!
//! * **Fine screen**: `M x M` samples with spacing `hs = D / (2 N)` (two samples per pupil
//!   pixel, [`OVERSAMPLE`]), period `L1 = 4 D` ([`FINE_PERIOD_DIAMETERS`]; `M = 8 N`, 2048 at
//!   `N = 256`). It holds every Fourier mode `k / L1` outside the central block
//!   `|kx|, |ky| <= 3` ([`COARSE_BLOCK_HALF_WIDTH`]). The spectrum is *folded* (the power beyond
//!   the screen's Nyquist frequency is added back at its aliases), so that the samples at the
//!   grid nodes have the covariance of a point-sampled continuous von Karman field, and
//!   *prefiltered* (divided by the cubic B-spline transfer function), so that the stored
//!   coefficients define the cubic-spline interpolant through those samples.
//! * **Coarse screen**: the central block `|fx|, |fy| < 7 / (2 L1)` is filled with modes at the
//!   27 times finer frequency spacing `1 / L2`, `L2 = 27 L1` ([`COARSE_PERIOD_RATIO`]; 864 m
//!   at `D = 8 m`), on an 864 x 864 grid of spacing `D / 8`. This does the job of the
//!   subharmonics of Lane et al. (1992) / Johansson & Gavel (1994) -- sampling the steep low
//!   end of the spectrum finely enough for tilt and `D(r ~ D)` -- but stays periodic, so the
//!   summed screen has no seam anywhere. (Leaving only the `k = 0` cell to the coarse screen
//!   is not enough: the coarse `1 / L1` sampling of the next cells makes `D(D)` 6 % low at
//!   `L0 = 200 m`.)
//!
//! Sampling at a displacement `v t` is a separable cubic B-spline evaluation. Because the whole
//! window shifts rigidly, the fine level needs one 4-tap vertical and one 4-tap horizontal pass
//! with the same weights for every pixel; the coarse level is sampled at the pupil columns on
//! the few coarse rows concerned, then combined with 4 taps per pixel. Creation draws two
//! normals per mode (Box-Muller, vectorised), evaluates the spectrum a row at a time in a
//! vector kernel and costs two inverse FFTs, rows by rustfft and columns on strips of 16
//! neighbouring columns (no transposes): 130-140 ms at `N = 256` on one core
//! (`--example atm_create`, 2-core Sapphire Rapids VM, 2026-12-13; 320-450 ms before, with a
//! per-mode `powf` and ziggurat normals); `step` + `phase_into` cost about 16 multiply-adds per pupil
//! pixel, allocate nothing, and take about 60 us at `N = 256` on one core (AVX-512 or AVX2 + FMA
//! kernel chosen at run time, portable fallback otherwise, all bit-identical); hcipy takes 18 ms.
//!
//! Why not an extruded infinite screen (Assemat et al. 2006, hcipy's
//! `InfiniteAtmosphericLayer`)? It needs a new conditional-Gaussian row or column at each pixel
//! crossing (both for oblique winds), it cannot go back in time ([`Atmosphere::set_time`] to
//! any `t` is free and exact here), and its finite stencil misrepresents the low orders unless
//! tuned. The FFT screen has exact, checkable statistics (the expected structure function of
//! the generated field is a finite sum over its modes), any wind direction costs the same, and
//! frozen flow is exact by construction.
//!
//! Accuracy (expected structure function of the generated field against the von Karman
//! integral, `D = 8 m`, `L0` from 10 m to 1 km): within 0.5 % for every lag from one pupil
//! pixel to `D` at the fine nodes (a test checks this exactly from the mode powers). Between
//! fine nodes the interpolation smooths the highest frequencies: in the worst case (half-way
//! between nodes in x and y) `D(1 pixel)` is 3.5 % low and `D(2 pixels)` 1.5 % low; averaged
//! over positions, 2 % and 1 %. At `2 D` the fine period `L1` starts to show (up to 1.5 % low).
//! The folded aliases use the Kolmogorov power law, which assumes `L0 >> hs`.
//!
//! # Periodicity and long runs
//!
//! The screen is periodic with period `L2 = 108 D` (864 m at `D = 8 m`) in x and y, with no
//! discontinuity: `step` can be called forever. The fine (high-order) pattern repeats with
//! period `L1 = 4 D`: no part of the fine screen is seen twice before the layer has travelled
//! `L1 - D = 3 D` (24 m at `D = 8 m`: 2400 steps at 1 kHz and 10 m/s), whatever the wind
//! direction. The default run (1000 steps at up to 10 m/s, 10 m) stays well inside that;
//! longer runs see the small scales repeat on top of still-evolving low orders.
//! [`Atmosphere::repeat_free_travel_m`] returns `L1 - D`.
//!
//! # Cost and determinism
//!
//! Memory per layer: `(M + 514) M + 864^2` floats (24 MB at `N = 256`), plus `8 M^2` bytes
//! (34 MB) while creating it. `N` is limited to `M = 8 N <= 8192` ([`MAX_FINE_SAMPLES`]).
//! Screens are a deterministic function of the seed (`ChaCha8`, one stream per layer and scale):
//! bit-identical on a given machine, and the same at every kernel tier (`NLWFS_ISA`: the
//! sampling kernel uses fused multiply-adds on all of them). Across CPUs the last bits may
//! differ, as the FFT library (rustfft) picks its own SIMD code path at run time.

use crate::config::SimConfig;
use crate::error::{Error, Result};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rustfft::num_complex::Complex;
use rustfft::FftPlanner;
use std::f64::consts::PI;
use std::sync::OnceLock;

/// Fine-screen samples per pupil pixel, per axis.
pub const OVERSAMPLE: usize = 2;
/// Period `L1` of the fine screen, in telescope diameters.
pub const FINE_PERIOD_DIAMETERS: usize = 4;
/// Period `L2` of the coarse screen, in fine periods `L1` (odd, so that its modes tile the
/// central cell of the fine spectrum).
pub const COARSE_PERIOD_RATIO: usize = 27;
/// Largest fine screen side `M = 8 N` (samples) accepted.
pub const MAX_FINE_SAMPLES: usize = 8192;
/// Half-width `K` (in fine modes) of the central block of the fine spectrum,
/// `|kx|, |ky| <= K`, that is left to the coarse screen.
pub const COARSE_BLOCK_HALF_WIDTH: usize = 3;
/// Coarse samples per fine period `L1` (coarse spacing `L1 / 32 = D / 8`: the coarse band,
/// up to `7 / (2 L1)`, is then sampled at 9 points per period or more).
const COARSE_PER_FINE_PERIOD: usize = 32;
/// Coarse rows sampled together (stack buffer).
const COARSE_ROWS: usize = 16;
/// Von Karman spectrum constant (as in the module docs).
const VK_CONSTANT: f64 = 0.023;
/// Most output columns processed together (stack buffers, no heap).
const CHUNK: usize = 256;
/// Fine columns read for one chunk: the 4 taps of `CHUNK` outputs `OVERSAMPLE` apart.
const SPAN: usize = OVERSAMPLE * (CHUNK - 1) + 4;
/// Columns appended to each fine row (copies of its start) so a chunk never wraps.
const PAD: usize = SPAN;
/// Fold table: intervals over `u in [0, 1/2]` and the alias range `|m| <= FOLD_RANGE`.
const FOLD_INTERVALS: usize = 64;
const FOLD_RANGE: i64 = 12;

/// One turbulent layer of an [`Atmosphere`], as requested by the user.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayerSpec {
    /// Share of the total `Cn^2` (> 0; shares are normalised to sum to one).
    pub cn2_fraction: f64,
    /// Wind speed (m/s, >= 0).
    pub wind_ms: f64,
    /// Wind direction (degrees from +x towards +y).
    pub wind_direction_deg: f64,
}

impl LayerSpec {
    /// The single layer described by `cfg` (all of `Cn^2`, the config's wind).
    pub fn from_config(cfg: &SimConfig) -> Self {
        LayerSpec {
            cn2_fraction: 1.0,
            wind_ms: cfg.wind_ms,
            wind_direction_deg: cfg.wind_direction_deg,
        }
    }
}

/// A periodic `n x n` grid of cubic B-spline coefficients, rows padded by `stride - n` columns.
#[derive(Clone)]
struct Grid {
    n: usize,
    stride: usize,
    spacing_m: f64,
    coef: Vec<f32>,
}

impl std::fmt::Debug for Grid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Grid")
            .field("n", &self.n)
            .field("spacing_m", &self.spacing_m)
            .field("period_m", &self.period_m())
            .finish_non_exhaustive()
    }
}

impl Grid {
    fn period_m(&self) -> f64 {
        self.n as f64 * self.spacing_m
    }

    /// Random periodic field with mode amplitudes from `amp_row(ky, bhat_r, bhat, out)`:
    /// `out[c] = amplitude(kx, ky) / (bhat_r bhat[c])` for `kx = signed_freq(c, n)` (signed
    /// integer frequencies in units of 1/period; `bhat`: the cubic B-spline transfer function
    /// per index, `bhat_r` that of the row), so that the field is prefiltered into cubic
    /// B-spline coefficients.
    fn generate(
        n: usize,
        spacing_m: f64,
        pad: usize,
        rng: &mut ChaCha8Rng,
        mut amp_row: impl FnMut(i64, f64, &[f64], &mut [f64]),
    ) -> Grid {
        let bhat: Vec<f64> = (0..n)
            .map(|k| bspline_transfer(k as f64 / n as f64))
            .collect();
        let mut buf = vec![Complex::<f32>::new(0.0, 0.0); n * n];
        let mut row_used = vec![false; n];
        let mut amps = vec![0f64; n];
        let mut words = vec![0u64; n];
        let (mut g1, mut g2) = (vec![0f32; n], vec![0f32; n]);
        for r in 0..n {
            let ky = signed_freq(r, n);
            amp_row(ky, bhat[r], &bhat, &mut amps);
            // One random word per mode with power, in row-major order: two normals.
            let k = amps.iter().filter(|&&a| a != 0.0).count();
            if k == 0 {
                continue;
            }
            for w in &mut words[..k] {
                *w = rng.next_u64();
            }
            box_muller(&words[..k], &mut g1[..k], &mut g2[..k]);
            let mut j = 0;
            for (c, &a) in amps.iter().enumerate() {
                if a == 0.0 {
                    continue;
                }
                let a = a as f32;
                buf[r * n + c] = Complex::new(a * g1[j], a * g2[j]);
                j += 1;
            }
            row_used[r] = true;
        }
        let stride = n + pad;
        let mut coef = vec![0.0f32; stride * n];
        ifft2_real_into(&mut buf, n, &row_used, &mut coef, stride);
        for r in 0..n {
            let row = &mut coef[r * stride..(r + 1) * stride];
            for c in 0..pad {
                row[n + c] = row[c % n];
            }
        }
        Grid {
            n,
            stride,
            spacing_m,
            coef,
        }
    }

    #[inline]
    fn at(&self, row: usize, col: usize) -> f32 {
        self.coef[row * self.stride + col]
    }
}

/// Variance (rad^2) of each Fourier mode of the two screens of one layer.
#[derive(Debug, Clone, Copy)]
struct Spectrum {
    /// `0.023 r0^(-5/3)`.
    c0: f64,
    /// `1 / L0^2`.
    kappa2: f64,
    /// Fine screen: `m` samples of `hs` metres (period `L1 = m hs`).
    m: usize,
    hs: f64,
    /// Coarse screen: `nc` samples of `hc` metres (period `L2 = nc hc = 27 L1`).
    nc: usize,
    hc: f64,
    /// `c0 hs^(11/3)`, the scale of the folded aliases.
    alias_c: f64,
}

impl Spectrum {
    fn new(r0_m: f64, outer_scale_m: f64, diameter_m: f64, pupil_pixels: usize) -> Self {
        let m = OVERSAMPLE * FINE_PERIOD_DIAMETERS * pupil_pixels;
        let hs = diameter_m / (OVERSAMPLE * pupil_pixels) as f64;
        let l1 = m as f64 * hs;
        Spectrum {
            c0: VK_CONSTANT * r0_m.powf(-5.0 / 3.0),
            kappa2: 1.0 / (outer_scale_m * outer_scale_m),
            m,
            hs,
            nc: COARSE_PER_FINE_PERIOD * COARSE_PERIOD_RATIO,
            hc: l1 / COARSE_PER_FINE_PERIOD as f64,
            alias_c: VK_CONSTANT * r0_m.powf(-5.0 / 3.0) * hs.powf(11.0 / 3.0),
        }
    }

    /// Von Karman PSD at `|f|^2 = f2` (cycles/m)^2.
    fn psd(&self, f2: f64) -> f64 {
        self.c0 * (f2 + self.kappa2).powf(-11.0 / 6.0)
    }
    /// Fine mode `(kx, ky) / L1`: `W(f) / L1^2` plus the aliases of `W` beyond the sampling
    /// frequency `1 / hs` (folded), for every mode outside the central block
    /// `|kx|, |ky| <= 3`.
    #[cfg_attr(not(test), allow(dead_code))]
    fn fine_power(&self, kx: i64, ky: i64) -> f64 {
        let k = COARSE_BLOCK_HALF_WIDTH as u64;
        if kx.unsigned_abs() <= k && ky.unsigned_abs() <= k {
            return 0.0;
        }
        let df = 1.0 / (self.m as f64 * self.hs);
        let (fx, fy) = (kx as f64 * df, ky as f64 * df);
        let ux = (kx.unsigned_abs() as f64 / self.m as f64).min(0.5);
        let uy = (ky.unsigned_abs() as f64 / self.m as f64).min(0.5);
        let alias = self.alias_c * fold_lookup(fold_table(), ux, uy);
        (self.psd(fx * fx + fy * fy) + alias) * df * df
    }

    /// The per-column parts of the fine modes' powers, the same for every row.
    fn fine_columns(&self) -> FineColumns {
        let m = self.m;
        let df = 1.0 / (m as f64 * self.hs);
        let (mut ix, mut tx, mut fx2) = (vec![0u32; m], vec![0f64; m], vec![0f64; m]);
        for c in 0..m {
            let kx = signed_freq(c, m);
            let fx = kx as f64 * df;
            let (i, t) = fold_cell((kx.unsigned_abs() as f64 / m as f64).min(0.5));
            (ix[c], tx[c], fx2[c]) = (i as u32, t, fx * fx);
        }
        FineColumns { ix, tx, fx2 }
    }

    /// `sqrt(fine_power(kx, ky)) / (bhat_r bhat[c])` for the whole row `ky`: `out[c]` for
    /// `kx = signed_freq(c, m)`, from the columns' parts `cols`. Runs in [`fine_rows`], a vector
    /// loop compiled per ISA: the fine screen has `m^2` (4 M at paper size) modes.
    fn fine_amplitude_row(
        &self,
        ky: i64,
        bhat_r: f64,
        bhat: &[f64],
        cols: &FineColumns,
        out: &mut [f64],
    ) {
        let (k, m) = (COARSE_BLOCK_HALF_WIDTH, self.m);
        let df = 1.0 / (m as f64 * self.hs);
        let fy = ky as f64 * df;
        // The fold table interpolated along y at this row.
        let (iy, ty) = fold_cell((ky.unsigned_abs() as f64 / m as f64).min(0.5));
        let table = fold_table();
        let n = FOLD_INTERVALS + 1;
        let trow: [f64; FOLD_INTERVALS + 1] = std::array::from_fn(|x| {
            self.alias_c * ((1.0 - ty) * table[iy * n + x] + ty * table[(iy + 1) * n + x])
        });
        let consts = [self.c0, self.kappa2 + fy * fy, df * df, bhat_r];
        fine_rows(&trow, &cols.ix, &cols.tx, &cols.fx2, bhat, consts, out);
        // The central block belongs to the coarse screen.
        if ky.unsigned_abs() <= k as u64 {
            out[..=k].fill(0.0);
            out[m - k..].fill(0.0);
        }
    }

    /// Coarse mode `(kx, ky) / L2`: `W(f) / L2^2` inside the central block of the fine
    /// spectrum, `|f| < 7 / (2 L1)`, i.e. `|kx|, |ky| <= 94`, except `k = 0`.
    fn coarse_power(&self, kx: i64, ky: i64) -> f64 {
        let kmax = ((COARSE_PERIOD_RATIO * (2 * COARSE_BLOCK_HALF_WIDTH + 1) - 1) / 2) as u64;
        if (kx == 0 && ky == 0) || kx.unsigned_abs() > kmax || ky.unsigned_abs() > kmax {
            return 0.0;
        }
        let df = 1.0 / (self.nc as f64 * self.hc);
        let (fx, fy) = (kx as f64 * df, ky as f64 * df);
        self.psd(fx * fx + fy * fy) * df * df
    }
}

crate::kernels::dispatched! {
    /// Two independent standard normals per random word (Box-Muller on the word's two 32-bit
    /// halves, `u` in (0, 1): `|g| <= 6.66`, a tail of probability 3e-11 left out), with the
    /// branch-free `ln` of [`crate::noise`] and [`crate::kernels::sincos`]: a vector loop, the
    /// same operations on every CPU.
    fn box_muller(words: &[u64], g1: &mut [f32], g2: &mut [f32]) {
        use crate::kernels::sincos;
        use crate::noise::{ln, uniform_pair};
        let n = words.len().min(g1.len()).min(g2.len());
        for i in 0..n {
            let (u1, u2) = uniform_pair(words[i]);
            let r = (-2.0 * ln(u1)).sqrt() as f32;
            let (s, c) = sincos((std::f64::consts::TAU * u2) as f32);
            g1[i] = r * c;
            g2[i] = r * s;
        }
    }
}

/// Per-column parts of the fine modes (see [`Spectrum::fine_columns`]).
struct FineColumns {
    /// Fold-table cell and position in it, along x.
    ix: Vec<u32>,
    tx: Vec<f64>,
    /// `fx^2` (cycles/m)^2.
    fx2: Vec<f64>,
}

const _: () = assert!(FOLD_INTERVALS.is_power_of_two());

crate::kernels::dispatched! {
    /// The body of [`Spectrum::fine_amplitude_row`] (central block not yet zeroed), with
    /// `consts = [c0, kappa2 + fy^2, df^2, bhat_r]`: the folded aliases interpolated along x in
    /// `trow` (the scaled fold table at this row), and
    /// `sqrt((psd + alias) df^2) / (bhat_r bhat[c])` with the power law as `exp(-11/6 ln x)` by
    /// the branch-free `exp` and `ln` of [`crate::noise`] (within ~1e-15 relative of `powf`).
    /// A loop that vectorises; the same operations on every CPU.
    fn fine_rows(
        trow: &[f64; FOLD_INTERVALS + 1],
        ix: &[u32],
        tx: &[f64],
        fx2: &[f64],
        bhat: &[f64],
        consts: [f64; 4],
        out: &mut [f64],
    ) {
        use crate::noise::{exp, ln};
        let [c0, k2, df2, bhat_r] = consts;
        let n = out.len().min(ix.len()).min(tx.len()).min(fx2.len()).min(bhat.len());
        for c in 0..n {
            // `ix < FOLD_INTERVALS` (a power of two): the mask only lets the compiler see it.
            let i = ix[c] as usize & (FOLD_INTERVALS - 1);
            let t = tx[c];
            let alias = (1.0 - t) * trow[i] + t * trow[i + 1];
            let psd = c0 * exp(-11.0 / 6.0 * ln(fx2[c] + k2));
            out[c] = ((psd + alias) * df2).sqrt() / (bhat_r * bhat[c]);
        }
    }
}

/// One frozen-flow von Karman layer: its `r0`, wind and two-scale screen.
#[derive(Debug, Clone)]
pub struct Layer {
    r0_m: f64,
    cn2_fraction: f64,
    wind_ms: f64,
    wind_direction_deg: f64,
    velocity: (f64, f64),
    fine: Grid,
    coarse: Grid,
}

impl Layer {
    /// Fried parameter of this layer at the sensing wavelength (m).
    pub fn r0_m(&self) -> f64 {
        self.r0_m
    }
    /// Normalised `Cn^2` share of this layer.
    pub fn cn2_fraction(&self) -> f64 {
        self.cn2_fraction
    }
    /// Wind speed (m/s).
    pub fn wind_ms(&self) -> f64 {
        self.wind_ms
    }
    /// Wind direction (degrees from +x towards +y).
    pub fn wind_direction_deg(&self) -> f64 {
        self.wind_direction_deg
    }
    /// Wind velocity `(vx, vy)` (m/s).
    pub fn velocity_ms(&self) -> (f64, f64) {
        self.velocity
    }
    /// Period `L1` of the fine screen (m): the small scales repeat after this much travel.
    pub fn fine_period_m(&self) -> f64 {
        self.fine.period_m()
    }
    /// Period `L2` of the whole screen (m).
    pub fn period_m(&self) -> f64 {
        self.coarse.period_m()
    }

    fn new(
        r0_m: f64,
        outer_scale_m: f64,
        diameter_m: f64,
        pupil_pixels: usize,
        spec: &LayerSpec,
        cn2_fraction: f64,
        seed: u64,
        index: u64,
    ) -> Layer {
        let sp = Spectrum::new(r0_m, outer_scale_m, diameter_m, pupil_pixels);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(2 * index);
        let cols = sp.fine_columns();
        let fine = Grid::generate(sp.m, sp.hs, PAD, &mut rng, |ky, br, bhat, out| {
            sp.fine_amplitude_row(ky, br, bhat, &cols, out)
        });
        rng.set_stream(2 * index + 1);
        rng.set_word_pos(0);
        let coarse = Grid::generate(sp.nc, sp.hc, 0, &mut rng, |ky, br, bhat, out| {
            for (c, o) in out.iter_mut().enumerate() {
                *o = sp.coarse_power(signed_freq(c, sp.nc), ky).sqrt() / (br * bhat[c]);
            }
        });

        let theta = spec.wind_direction_deg.to_radians();
        let snap = |c: f64| if c.abs() < 1e-12 { 0.0 } else { c };
        let velocity = (
            spec.wind_ms * snap(theta.cos()),
            spec.wind_ms * snap(theta.sin()),
        );
        Layer {
            r0_m,
            cn2_fraction,
            wind_ms: spec.wind_ms,
            wind_direction_deg: spec.wind_direction_deg,
            velocity,
            fine,
            coarse,
        }
    }

    /// Write (`add == false`) or add (`add == true`) this layer's phase at time `t_s` on the
    /// `nx x ny` grid with pitch `D / N` whose first pixel centre is at `(x_first, y_first)`.
    /// `out.len()` must be `nx * ny`.
    fn render(
        &self,
        t_s: f64,
        x_first: f64,
        y_first: f64,
        nx: usize,
        ny: usize,
        out: &mut [f32],
        add: bool,
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if crate::cpu::avx512() {
                // SAFETY: the CPU supports AVX-512F, AVX2 and FMA, checked just above.
                unsafe { self.render_avx512(t_s, x_first, y_first, nx, ny, out, add) };
                return;
            }
            if crate::cpu::avx2() {
                // SAFETY: the CPU supports AVX2 and FMA, checked just above.
                unsafe { self.render_avx2_fma(t_s, x_first, y_first, nx, ny, out, add) };
                return;
            }
        }
        self.render_impl(t_s, x_first, y_first, nx, ny, out, add);
    }

    /// [`Layer::render_impl`] compiled for AVX2 and FMA (8-wide vectors, fused multiply-adds).
    ///
    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn render_avx2_fma(
        &self,
        t_s: f64,
        x_first: f64,
        y_first: f64,
        nx: usize,
        ny: usize,
        out: &mut [f32],
        add: bool,
    ) {
        self.render_impl(t_s, x_first, y_first, nx, ny, out, add);
    }

    /// [`Layer::render_impl`] compiled for AVX-512 (16-wide vectors, fused multiply-adds): the
    /// same operations per pixel as the AVX2 version, so the same bits.
    ///
    /// # Safety
    /// The CPU must support AVX-512F, AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn render_avx512(
        &self,
        t_s: f64,
        x_first: f64,
        y_first: f64,
        nx: usize,
        ny: usize,
        out: &mut [f32],
        add: bool,
    ) {
        self.render_impl(t_s, x_first, y_first, nx, ny, out, add);
    }

    /// The sampling kernel: every output pixel goes through the same fused multiply-adds, in
    /// the same order, on every tier (bit-identical variants).
    #[inline(always)]
    fn render_impl(
        &self,
        t_s: f64,
        x_first: f64,
        y_first: f64,
        nx: usize,
        ny: usize,
        out: &mut [f32],
        add: bool,
    ) {
        let (dx, dy) = (self.velocity.0 * t_s, self.velocity.1 * t_s);
        let q = OVERSAMPLE;

        // Fine level: every output pixel has the same fractional offset.
        let f = &self.fine;
        let m = f.n;
        let l1 = f.period_m();
        let (ix0, tx) = split((x_first - dx.rem_euclid(l1)) / f.spacing_m);
        let (iy0, ty) = split((y_first - dy.rem_euclid(l1)) / f.spacing_m);
        let wx = bspline_weights(tx).map(|w| w as f32);
        let wy = bspline_weights(ty).map(|w| w as f32);
        let left0 = (ix0 - 1).rem_euclid(m as i64) as usize;
        let top0 = (iy0 - 1).rem_euclid(m as i64) as usize;

        // Coarse level.
        let c = &self.coarse;
        let nc = c.n as i64;
        let l2 = c.period_m();
        let step_c = (q as f64 * f.spacing_m) / c.spacing_m;
        let gxc0 = (x_first - dx.rem_euclid(l2)) / c.spacing_m;
        let gyc0 = (y_first - dy.rem_euclid(l2)) / c.spacing_m;

        let mut tbuf = [0.0f32; SPAN];
        // Coarse B-spline weights (x) of each chunk pixel and the coarse cell it lies in.
        let mut wxc = [[0.0f32; CHUNK]; 4];
        let mut cellx = [0i64; CHUNK];
        // Coarse rows of a row block, sampled at the chunk's pixels (horizontal coarse pass).
        let mut hc_rows = [[0.0f32; CHUNK]; COARSE_ROWS];
        let mut i0 = 0;
        while i0 < nx {
            let cw = CHUNK.min(nx - i0);
            let span = q * (cw - 1) + 4;
            let s0 = (left0 + q * i0) % m;
            for k in 0..cw {
                let (cell, u) = split(gxc0 + (i0 + k) as f64 * step_c);
                cellx[k] = cell;
                let w = bspline_weights(u);
                for b in 0..4 {
                    wxc[b][k] = w[b] as f32;
                }
            }

            let mut top = top0;
            let mut j0 = 0;
            while j0 < ny {
                // Row block: output rows whose 4 coarse rows are among the `COARSE_ROWS` rows
                // from `cell_y0 - 1`.
                let cell_y0 = split(gyc0 + j0 as f64 * step_c).0;
                let mut j1 = j0 + 1;
                while j1 < ny
                    && split(gyc0 + j1 as f64 * step_c).0 - cell_y0 <= (COARSE_ROWS - 4) as i64
                {
                    j1 += 1;
                }
                let rows_used = (split(gyc0 + (j1 - 1) as f64 * step_c).0 - cell_y0 + 4) as usize;
                // Horizontal coarse pass: those coarse rows at the chunk's pixels, cell by
                // cell (the 4 coarse columns are the same within a cell).
                for (rr, hrow) in hc_rows.iter_mut().enumerate().take(rows_used) {
                    let crow = (cell_y0 - 1 + rr as i64).rem_euclid(nc) as usize;
                    let mut k = 0;
                    while k < cw {
                        let cell = cellx[k];
                        let mut k_end = k + 1;
                        while k_end < cw && cellx[k_end] == cell {
                            k_end += 1;
                        }
                        let col0 = (cell - 1).rem_euclid(nc) as usize;
                        let cv: [f32; 4] = std::array::from_fn(|b| c.at(crow, wrap(col0 + b, c.n)));
                        for kk in k..k_end {
                            hrow[kk] = madd(
                                cv[3],
                                wxc[3][kk],
                                madd(
                                    cv[2],
                                    wxc[2][kk],
                                    madd(cv[1], wxc[1][kk], cv[0] * wxc[0][kk]),
                                ),
                            );
                        }
                        k = k_end;
                    }
                }

                for j in j0..j1 {
                    // Fine: vertical pass over the chunk's source columns...
                    let rows: [&[f32]; 4] = std::array::from_fn(|a| {
                        let r = wrap(top + a, m);
                        &f.coef[r * f.stride + s0..r * f.stride + s0 + span]
                    });
                    top = wrap(top + q, m);
                    for (((t, &r0), (&r1, &r2)), &r3) in tbuf[..span]
                        .iter_mut()
                        .zip(rows[0])
                        .zip(rows[1].iter().zip(rows[2]))
                        .zip(rows[3])
                    {
                        *t = madd(wy[3], r3, madd(wy[2], r2, madd(wy[1], r1, wy[0] * r0)));
                    }
                    // Coarse: this row's vertical weights on 4 of the sampled coarse rows.
                    let (cell_y, v) = split(gyc0 + j as f64 * step_c);
                    let wyc = bspline_weights(v).map(|w| w as f32);
                    let base = (cell_y - cell_y0) as usize;
                    let h0 = &hc_rows[base][..cw];
                    let h1 = &hc_rows[base + 1][..cw];
                    let h2 = &hc_rows[base + 2][..cw];
                    let h3 = &hc_rows[base + 3][..cw];
                    // ...then horizontal pass (one output every `q` source columns) plus coarse.
                    let o = &mut out[j * nx + i0..j * nx + i0 + cw];
                    let value = |k: usize| {
                        let t = &tbuf[q * k..q * k + 4];
                        let fine = madd(
                            wx[3],
                            t[3],
                            madd(wx[2], t[2], madd(wx[1], t[1], wx[0] * t[0])),
                        );
                        let coarse = madd(
                            wyc[3],
                            h3[k],
                            madd(wyc[2], h2[k], madd(wyc[1], h1[k], wyc[0] * h0[k])),
                        );
                        fine + coarse
                    };
                    if add {
                        for (k, v) in o.iter_mut().enumerate() {
                            *v += value(k);
                        }
                    } else {
                        for (k, v) in o.iter_mut().enumerate() {
                            *v = value(k);
                        }
                    }
                }
                j0 = j1;
            }
            i0 += cw;
        }
    }
}

/// `a * b + c`, fused (one rounding) on every tier: one instruction with FMA, a libm call in
/// the portable variant on x86-64 (the forced portable tier), so that every tier gives the
/// same bits.
#[inline(always)]
fn madd(a: f32, b: f32, c: f32) -> f32 {
    a.mul_add(b, c)
}

/// Frozen-flow von Karman turbulence sampled on the pupil grid.
///
/// Units: phase in radians at `cfg.wavelength_m`, time in seconds, lengths in metres.
/// Shapes: [`phase_into`](Self::phase_into) fills `N * N` floats, row-major `[y][x]`,
/// `N = cfg.pupil_pixels`, pixel centres `x_i = -D/2 + (i + 0.5) D / N`.
#[derive(Debug, Clone)]
pub struct Atmosphere {
    layers: Vec<Layer>,
    pupil_pixels: usize,
    diameter_m: f64,
    r0_m: f64,
    outer_scale_m: f64,
    time_s: f64,
}

fn positive(field: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::config(
            field,
            format!("must be a finite number > 0, got {v}"),
        ))
    }
}

impl Atmosphere {
    /// One layer with the config's `r0` (scaled to the sensing wavelength), `L0` and wind.
    /// Screens depend only on `cfg` and `seed`. Takes about 0.4 s at `N = 256`.
    ///
    /// Errors: `r0_m`, `r0_wavelength_m`, `wavelength_m`, `outer_scale_m`, `diameter_m` not
    /// finite and > 0; `wind_ms` not finite and >= 0; `wind_direction_deg` not finite;
    /// `pupil_pixels` outside `2..=1024`.
    pub fn new(cfg: &SimConfig, seed: u64) -> Result<Self> {
        crate::cpu::selection()?;
        Self::with_layers(cfg, &[LayerSpec::from_config(cfg)], seed)
    }

    /// Several layers sharing `r0` (total, from `cfg`) and `L0`; each has its own `Cn^2`
    /// share, wind and independent screen (the config's own wind fields are not used).
    pub fn with_layers(cfg: &SimConfig, layers: &[LayerSpec], seed: u64) -> Result<Self> {
        positive("r0_m", cfg.r0_m)?;
        positive("r0_wavelength_m", cfg.r0_wavelength_m)?;
        positive("wavelength_m", cfg.wavelength_m)?;
        positive("outer_scale_m", cfg.outer_scale_m)?;
        positive("diameter_m", cfg.diameter_m)?;
        let n = cfg.pupil_pixels;
        let max_n = MAX_FINE_SAMPLES / (OVERSAMPLE * FINE_PERIOD_DIAMETERS);
        if !(2..=max_n).contains(&n) {
            return Err(Error::config(
                "pupil_pixels",
                format!("the atmosphere supports 2..={max_n} pixels, got {n}"),
            ));
        }
        let r0 = cfg.r0_at_sensing_m();
        positive("r0_m", r0)?;
        if layers.is_empty() {
            return Err(Error::value("layers", "at least one layer is needed"));
        }
        let mut total = 0.0;
        for l in layers {
            if !(l.cn2_fraction.is_finite() && l.cn2_fraction > 0.0) {
                return Err(Error::value(
                    "cn2_fraction",
                    format!("must be finite and > 0, got {}", l.cn2_fraction),
                ));
            }
            if !(l.wind_ms.is_finite() && l.wind_ms >= 0.0) {
                return Err(Error::config(
                    "wind_ms",
                    format!("must be finite and >= 0, got {}", l.wind_ms),
                ));
            }
            if !l.wind_direction_deg.is_finite() {
                return Err(Error::config(
                    "wind_direction_deg",
                    format!("must be finite, got {}", l.wind_direction_deg),
                ));
            }
            total += l.cn2_fraction;
        }
        if !total.is_finite() {
            return Err(Error::value(
                "cn2_fraction",
                "the shares must have a finite sum",
            ));
        }
        let built = layers
            .iter()
            .enumerate()
            .map(|(i, spec)| {
                let frac = spec.cn2_fraction / total;
                let r0_l = r0 * frac.powf(-0.6);
                Layer::new(
                    r0_l,
                    cfg.outer_scale_m,
                    cfg.diameter_m,
                    n,
                    spec,
                    frac,
                    seed,
                    i as u64,
                )
            })
            .collect();
        Ok(Atmosphere {
            layers: built,
            pupil_pixels: n,
            diameter_m: cfg.diameter_m,
            r0_m: r0,
            outer_scale_m: cfg.outer_scale_m,
            time_s: 0.0,
        })
    }

    /// The current phase (radians at the sensing wavelength) on the `N x N` pupil grid.
    /// `out.len()` must be `N * N`. Allocates nothing.
    pub fn phase_into(&self, out: &mut [f32]) -> Result<()> {
        let n = self.pupil_pixels;
        if out.len() != n * n {
            return Err(Error::shape("out", n * n, out.len()));
        }
        let first = -self.diameter_m / 2.0 + 0.5 * self.pixel_m();
        self.render(first, first, n, n, out);
        Ok(())
    }

    /// Advance time by `dt_s` seconds (may be negative; must be finite).
    pub fn step(&mut self, dt_s: f64) -> Result<()> {
        if !dt_s.is_finite() {
            return Err(Error::value("dt_s", format!("must be finite, got {dt_s}")));
        }
        self.set_time(self.time_s + dt_s)
    }

    /// Jump to time `t_s` (seconds, finite; any value, also backwards: flow is frozen).
    pub fn set_time(&mut self, t_s: f64) -> Result<()> {
        if !t_s.is_finite() {
            return Err(Error::value("t_s", format!("must be finite, got {t_s}")));
        }
        self.time_s = t_s;
        Ok(())
    }

    /// Current time (s).
    pub fn time_s(&self) -> f64 {
        self.time_s
    }
    /// Pupil samples per side `N`.
    pub fn pupil_pixels(&self) -> usize {
        self.pupil_pixels
    }
    /// Telescope diameter `D` (m).
    pub fn diameter_m(&self) -> f64 {
        self.diameter_m
    }
    /// Pupil pixel pitch `D / N` (m).
    pub fn pixel_m(&self) -> f64 {
        self.diameter_m / self.pupil_pixels as f64
    }
    /// Total Fried parameter at the sensing wavelength (m).
    pub fn r0_m(&self) -> f64 {
        self.r0_m
    }
    /// Outer scale `L0` (m).
    pub fn outer_scale_m(&self) -> f64 {
        self.outer_scale_m
    }
    /// The layers, in the order given.
    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }
    /// Travel (m) a layer can make before any of its small-scale pattern re-enters the pupil:
    /// `L1 - D = 3 D`.
    pub fn repeat_free_travel_m(&self) -> f64 {
        self.layers[0].fine_period_m() - self.diameter_m
    }

    /// Sum of all layers at the current time on an `nx x ny` grid of pitch `D / N` whose first
    /// pixel centre is `(x_first, y_first)` (pupil coordinates, m).
    fn render(&self, x_first: f64, y_first: f64, nx: usize, ny: usize, out: &mut [f32]) {
        for (i, layer) in self.layers.iter().enumerate() {
            layer.render(self.time_s, x_first, y_first, nx, ny, out, i > 0);
        }
    }
}

/// `i mod n` for `i < 2 n`.
#[inline(always)]
fn wrap(i: usize, n: usize) -> usize {
    if i >= n {
        i - n
    } else {
        i
    }
}

/// Integer part and fraction in `[0, 1)` of a grid coordinate.
#[inline]
fn split(g: f64) -> (i64, f64) {
    let i = g.floor();
    let t = g - i;
    // `g - floor(g)` can round to 1 for tiny negative `g`.
    if t >= 1.0 {
        (i as i64 + 1, 0.0)
    } else {
        (i as i64, t)
    }
}

/// Cubic B-spline weights of nodes `i - 1, i, i + 1, i + 2` at position `i + t`.
#[inline]
fn bspline_weights(t: f64) -> [f64; 4] {
    let s = 1.0 - t;
    let t2 = t * t;
    let t3 = t2 * t;
    [
        s * s * s / 6.0,
        (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t3 / 6.0,
    ]
}

/// Transfer function of cubic B-spline interpolation at integer nodes, `u` in cycles/sample.
fn bspline_transfer(u: f64) -> f64 {
    (2.0 + (2.0 * PI * u).cos()) / 3.0
}

#[inline(always)]
fn signed_freq(k: usize, n: usize) -> i64 {
    if 2 * k < n {
        k as i64
    } else {
        k as i64 - n as i64
    }
}

/// `G(ux, uy) = sum_{m != 0} |u + m|^(-11/3)`: the aliases of a power-law spectrum, tabulated
/// on `[0, 1/2]^2` (frequencies in cycles per sample).
fn fold_table() -> &'static [f64] {
    static TABLE: OnceLock<Vec<f64>> = OnceLock::new();
    TABLE.get_or_init(|| {
        let n = FOLD_INTERVALS + 1;
        // Aliases beyond |m| > FOLD_RANGE, as a continuum outside the square of half-width
        // FOLD_RANGE + 1/2 (replaced by the disc of the same area).
        let radius = (2.0 * FOLD_RANGE as f64 + 1.0) / PI.sqrt();
        let tail = 2.0 * PI * 0.6 * radius.powf(-5.0 / 3.0);
        let mut t = vec![0.0; n * n];
        for iy in 0..n {
            for ix in 0..n {
                let ux = 0.5 * ix as f64 / FOLD_INTERVALS as f64;
                let uy = 0.5 * iy as f64 / FOLD_INTERVALS as f64;
                let mut s = tail;
                for my in -FOLD_RANGE..=FOLD_RANGE {
                    for mx in -FOLD_RANGE..=FOLD_RANGE {
                        if mx == 0 && my == 0 {
                            continue;
                        }
                        let (a, b) = (ux + mx as f64, uy + my as f64);
                        s += (a * a + b * b).powf(-11.0 / 6.0);
                    }
                }
                t[iy * n + ix] = s;
            }
        }
        t
    })
}

/// The [`fold_table`] interval of `u` in `[0, 1/2]` and the position in it, in `[0, 1]`.
fn fold_cell(u: f64) -> (usize, f64) {
    let g = u * 2.0 * FOLD_INTERVALS as f64;
    let i = (g.floor() as usize).min(FOLD_INTERVALS - 1);
    (i, g - i as f64)
}

/// Bilinear lookup in [`fold_table`], `ux, uy` in `[0, 1/2]`.
#[cfg_attr(not(test), allow(dead_code))]
fn fold_lookup(table: &[f64], ux: f64, uy: f64) -> f64 {
    let n = FOLD_INTERVALS + 1;
    let (ix, tx) = fold_cell(ux);
    let (iy, ty) = fold_cell(uy);
    let v = |x: usize, y: usize| table[y * n + x];
    (1.0 - ty) * ((1.0 - tx) * v(ix, iy) + tx * v(ix + 1, iy))
        + ty * ((1.0 - tx) * v(ix, iy + 1) + tx * v(ix + 1, iy + 1))
}

/// The real part of the unnormalised inverse 2D FFT of a square `n x n` row-major buffer
/// whose rows `r` with `!row_used[r]` are zero, into the first `n` columns of the rows of
/// `out` (row stride `stride`); `buf` is overwritten. Rows by rustfft; columns, when `n` is a
/// power of two and a multiple of the strip width, by [`StripFft`] on strips of neighbouring
/// columns (no transposes, and only the real parts are written back), else by transposing.
fn ifft2_real_into(
    buf: &mut [Complex<f32>],
    n: usize,
    row_used: &[bool],
    out: &mut [f32],
    stride: usize,
) {
    use crate::strip_fft::{Row, StripFft, LANES as SL};
    if !(n.is_power_of_two() && n.is_multiple_of(SL)) {
        ifft2(buf, n, row_used);
        for r in 0..n {
            for c in 0..n {
                out[r * stride + c] = buf[r * n + c].re;
            }
        }
        return;
    }
    let fft = FftPlanner::<f32>::new().plan_fft_inverse(n);
    for (row, &used) in buf.chunks_exact_mut(n).zip(row_used) {
        if used {
            fft.process(row);
        }
    }
    let cols = StripFft::new(n, true);
    let mut strip = vec![Row::default(); n];
    for c0 in (0..n).step_by(SL) {
        for (r, s) in strip.iter_mut().enumerate() {
            let src = &buf[r * n + c0..r * n + c0 + SL];
            for l in 0..SL {
                s.re[l] = src[l].re;
                s.im[l] = src[l].im;
            }
        }
        cols.process(&mut strip, false);
        for k in 0..n {
            let s = &strip[cols.slot(k)];
            out[k * stride + c0..k * stride + c0 + SL].copy_from_slice(&s.re);
        }
    }
}

/// In-place unnormalised inverse 2D FFT of a square `n x n` row-major buffer whose rows
/// `r` with `!row_used[r]` are zero.
fn ifft2(buf: &mut [Complex<f32>], n: usize, row_used: &[bool]) {
    let fft = FftPlanner::<f32>::new().plan_fft_inverse(n);
    for (row, &used) in buf.chunks_exact_mut(n).zip(row_used) {
        if used {
            fft.process(row);
        }
    }
    transpose(buf, n);
    fft.process(buf);
    transpose(buf, n);
}

fn transpose(buf: &mut [Complex<f32>], n: usize) {
    const B: usize = 32;
    for bi in (0..n).step_by(B) {
        for bj in (bi..n).step_by(B) {
            for i in bi..(bi + B).min(n) {
                let j_start = if bi == bj { i + 1 } else { bj };
                for j in j_start..(bj + B).min(n) {
                    buf.swap(i * n + j, j * n + i);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngExt;
    use std::time::Instant;

    #[test]
    fn box_muller_gives_independent_standard_normals() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 1 << 20;
        let words: Vec<u64> = (0..n).map(|_| rng.next_u64()).collect();
        let (mut a, mut b) = (vec![0f32; n], vec![0f32; n]);
        box_muller(&words, &mut a, &mut b);
        let m = |f: &dyn Fn(f64, f64) -> f64| {
            a.iter()
                .zip(&b)
                .map(|(&x, &y)| f(x as f64, y as f64))
                .sum::<f64>()
                / n as f64
        };
        let se = 1.0 / (n as f64).sqrt();
        assert!(m(&|x, _| x).abs() < 5.0 * se && m(&|_, y| y).abs() < 5.0 * se);
        assert!((m(&|x, _| x * x) - 1.0).abs() < 5.0 * 2f64.sqrt() * se);
        assert!((m(&|_, y| y * y) - 1.0).abs() < 5.0 * 2f64.sqrt() * se);
        assert!(m(&|x, y| x * y).abs() < 5.0 * se, "correlated");
        // Fourth moment 3 (standard error sqrt(96 / n)); the 3-sigma tail fraction.
        assert!((m(&|x, _| x.powi(4)) - 3.0).abs() < 5.0 * 96f64.sqrt() * se);
        let tail = m(&|x, y| ((x.abs() > 3.0) as u8 + (y.abs() > 3.0) as u8) as f64) / 2.0;
        assert!((tail - 2.6998e-3).abs() < 5.0 * (2.7e-3f64 / (2 * n) as f64).sqrt());
    }

    #[test]
    fn strip_column_transforms_equal_the_transposing_ifft2() {
        for n in [16usize, 256, 2048] {
            let mut state = 5u64;
            let mut buf: Vec<Complex<f32>> = (0..n * n)
                .map(|_| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    let a = (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
                    let b = (state >> 16 & 0xff_ffff) as f32 / (1u64 << 24) as f32 - 0.5;
                    Complex::new(a, b)
                })
                .collect();
            let used: Vec<bool> = (0..n).map(|r| r % 5 != 3).collect();
            for (r, row) in buf.chunks_exact_mut(n).enumerate() {
                if !used[r] {
                    row.fill(Complex::new(0.0, 0.0));
                }
            }
            let mut reference = buf.clone();
            ifft2(&mut reference, n, &used);
            let stride = n + 3;
            let mut out = vec![f32::NAN; n * stride];
            ifft2_real_into(&mut buf, n, &used, &mut out, stride);
            let peak = reference.iter().map(|v| v.re.abs()).fold(0.0, f32::max);
            for r in 0..n {
                for c in 0..n {
                    let (a, b) = (out[r * stride + c], reference[r * n + c].re);
                    assert!((a - b).abs() <= 2e-6 * peak, "n {n} ({r}, {c}): {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn vectorised_fine_rows_equal_the_mode_powers() {
        let sp = Spectrum::new(0.1, 40.0, 8.0, 64);
        let m = sp.m;
        let (cols, mut out) = (sp.fine_columns(), vec![0.0; m]);
        let bhat: Vec<f64> = (0..m)
            .map(|k| bspline_transfer(k as f64 / m as f64))
            .collect();
        for ky in [0i64, 1, -3, 4, 17, -(m as i64 / 2)] {
            let br = bhat[ky.rem_euclid(m as i64) as usize];
            sp.fine_amplitude_row(ky, br, &bhat, &cols, &mut out);
            for (c, &o) in out.iter().enumerate() {
                let want = sp.fine_power(signed_freq(c, m), ky).sqrt() / (br * bhat[c]);
                assert!(
                    (o - want).abs() <= 1e-13 * want,
                    "ky {ky}, c {c}: {o} vs {want}"
                );
            }
        }
    }

    /// Centred cubic B-spline.
    #[inline]
    fn bspline(x: f64) -> f64 {
        let a = x.abs();
        if a < 1.0 {
            2.0 / 3.0 - a * a + 0.5 * a * a * a
        } else if a < 2.0 {
            let b = 2.0 - a;
            b * b * b / 6.0
        } else {
            0.0
        }
    }

    fn cfg(n: usize) -> SimConfig {
        SimConfig {
            pupil_pixels: n,
            wind_ms: 0.0,
            ..SimConfig::default()
        }
    }

    fn windy(n: usize, wind_ms: f64, deg: f64) -> SimConfig {
        SimConfig {
            pupil_pixels: n,
            wind_ms,
            wind_direction_deg: deg,
            ..SimConfig::default()
        }
    }

    fn phase(a: &Atmosphere) -> Vec<f32> {
        let n = a.pupil_pixels();
        let mut out = vec![0.0f32; n * n];
        a.phase_into(&mut out).unwrap();
        out
    }

    // ---- von Karman theory, computed independently of the screen code ----

    /// Bessel J0 (Numerical Recipes rational approximations, |error| < 1e-8).
    fn j0(x: f64) -> f64 {
        let ax = x.abs();
        if ax < 8.0 {
            let y = x * x;
            let a1 = 57568490574.0
                + y * (-13362590354.0
                    + y * (651619640.7
                        + y * (-11214424.18 + y * (77392.33017 + y * -184.9052456))));
            let a2 = 57568490411.0
                + y * (1029532985.0
                    + y * (9494680.718 + y * (59272.64853 + y * (267.8532712 + y))));
            a1 / a2
        } else {
            let z = 8.0 / ax;
            let y = z * z;
            let xx = ax - std::f64::consts::FRAC_PI_4;
            let a1 = 1.0
                + y * (-0.1098628627e-2
                    + y * (0.2734510407e-4 + y * (-0.2073370639e-5 + y * 0.2093887211e-6)));
            let a2 = -0.1562499995e-1
                + y * (0.1430488765e-3
                    + y * (-0.6911147651e-5 + y * (0.7621095161e-6 - y * 0.934935152e-7)));
            (std::f64::consts::FRAC_2_PI / ax).sqrt() * (xx.cos() * a1 - z * xx.sin() * a2)
        }
    }

    fn one_minus_j0(x: f64) -> f64 {
        if x < 0.5 {
            let y = x * x / 4.0;
            y * (1.0 - y / 4.0 * (1.0 - y / 9.0 * (1.0 - y / 16.0)))
        } else {
            1.0 - j0(x)
        }
    }

    #[test]
    fn atmosphere_j0_reference_values() {
        // Abramowitz & Stegun table 9.1.
        assert!((j0(1.0) - 0.765_197_686_6).abs() < 1e-8);
        assert!((j0(5.0) + 0.177_596_771_3).abs() < 1e-8);
        assert!((j0(10.0) + 0.245_935_764_5).abs() < 1e-8);
        assert!((one_minus_j0(0.3) - (1.0 - 0.977_626_246_2)).abs() < 1e-9);
    }

    fn vk_psd(f: f64, r0: f64, l0: f64) -> f64 {
        0.023 * r0.powf(-5.0 / 3.0) * (f * f + 1.0 / (l0 * l0)).powf(-11.0 / 6.0)
    }

    /// `D(r) = 4 pi int_0^inf (1 - J0(2 pi f r)) W(f) f df`, Simpson's rule in `ln f`, with the
    /// analytic tail `int_F^inf W f df` beyond `F = 200 / r` (where `J0` is negligible).
    fn d_theory(r: f64, r0: f64, l0: f64, steps: usize) -> f64 {
        let kappa = 1.0 / l0;
        let f_lo = 1e-4 * kappa.min(1.0 / r);
        let f_hi = 200.0 / r;
        let (a, b) = (f_lo.ln(), f_hi.ln());
        let du = (b - a) / steps as f64;
        let mut s = 0.0;
        for i in 0..=steps {
            let f = (a + i as f64 * du).exp();
            let g = one_minus_j0(2.0 * PI * f * r) * vk_psd(f, r0, l0) * f * f;
            let w = if i == 0 || i == steps {
                1.0
            } else if i % 2 == 1 {
                4.0
            } else {
                2.0
            };
            s += w * g;
        }
        s *= du / 3.0;
        // Below f_lo: (1 - J0) = (pi f r)^2, W = W(0).
        s += (PI * r).powi(2) * vk_psd(0.0, r0, l0) * f_lo.powi(4) / 4.0;
        let tail =
            0.023 * r0.powf(-5.0 / 3.0) * 0.6 * (f_hi * f_hi + kappa * kappa).powf(-5.0 / 6.0);
        4.0 * PI * (s + tail)
    }

    #[test]
    fn atmosphere_theory_matches_kolmogorov_limit() {
        // For r << L0, D(r) -> K (r / r0)^(5/3) with, for the constant 0.023,
        // K = 4 pi 0.023 (2 pi)^(5/3) int_0^inf (1 - J0(x)) x^(-8/3) dx
        //   = 4 pi 0.023 (2 pi)^(5/3) 2^(-5/3) Gamma(1/6) / ((5/3) Gamma(11/6)) = 6.91527
        // (6.88 for the exact constant 0.02290). The von Karman correction is
        // -1.485 (r / L0)^(1/3), negligible for L0 = 1e12 m.
        let r0: f64 = 0.1;
        let d = d_theory(0.01, r0, 1e12, 20000);
        let k = 6.91527 * (0.1f64).powf(5.0 / 3.0);
        assert!((d / k - 1.0).abs() < 2e-4, "{d} vs {k}");
        // Saturation for r >> L0: D -> 2 sigma^2, sigma^2 = 2 pi 0.023 r0^(-5/3) (3/5) L0^(5/3).
        let l0: f64 = 1.0;
        let var = 2.0 * PI * 0.023 * r0.powf(-5.0 / 3.0) * 0.6 * l0.powf(5.0 / 3.0);
        let d_far = d_theory(1e3, r0, l0, 200000);
        assert!(
            (d_far / (2.0 * var) - 1.0).abs() < 1e-3,
            "{d_far} vs {}",
            2.0 * var
        );
    }

    #[test]
    fn atmosphere_expected_structure_function_of_the_spectrum() {
        // The screen is a finite sum of Fourier modes, so its expected structure function at
        // the fine nodes is exactly D(r) = 2 sum_k P_k (1 - cos(2 pi k_x r / L)). Check that
        // the fine and coarse spectra tile the plane (no mode missing or counted twice) and
        // reproduce the continuous von Karman D(r) from one pupil pixel to D.
        for (n, l0) in [
            (32usize, 40.0),
            (32, 200.0),
            (64, 20.0),
            (32, 1000.0),
            (32, 10.0),
        ] {
            let c = SimConfig {
                pupil_pixels: n,
                outer_scale_m: l0,
                ..SimConfig::default()
            };
            let r0 = c.r0_at_sensing_m();
            let sp = Spectrum::new(r0, l0, c.diameter_m, n);
            let h = c.diameter_m / n as f64;
            let lags: Vec<f64> = (0..=6)
                .map(|i| h * (1u64 << i) as f64)
                .filter(|&r| r <= c.diameter_m)
                .collect();
            let mut d = vec![0.0; lags.len()];
            let l1 = sp.m as f64 * sp.hs;
            for ky in -(sp.m as i64) / 2..(sp.m as i64) / 2 {
                for kx in -(sp.m as i64) / 2..(sp.m as i64) / 2 {
                    let p = sp.fine_power(kx, ky);
                    for (di, &r) in d.iter_mut().zip(&lags) {
                        *di += 2.0 * p * (1.0 - (2.0 * PI * kx as f64 * r / l1).cos());
                    }
                }
            }
            let l2 = sp.nc as f64 * sp.hc;
            for ky in -(sp.nc as i64) / 2..(sp.nc as i64) / 2 {
                for kx in -(sp.nc as i64) / 2..(sp.nc as i64) / 2 {
                    let p = sp.coarse_power(kx, ky);
                    for (di, &r) in d.iter_mut().zip(&lags) {
                        *di += 2.0 * p * (1.0 - (2.0 * PI * kx as f64 * r / l2).cos());
                    }
                }
            }
            for (&r, &dm) in lags.iter().zip(&d) {
                let th = d_theory(r, r0, l0, 20000);
                println!(
                    "N = {n}, L0 = {l0}: r = {r:6.3} m, expected D / theory = {:.4}",
                    dm / th
                );
                assert!(
                    (dm / th - 1.0).abs() < 0.01,
                    "N = {n}, L0 = {l0}, r = {r}: {}",
                    dm / th
                );
            }
        }
    }

    #[test]
    fn atmosphere_portable_kernel_matches_simd_kernel() {
        // The portable kernel has the bits of the one `render` dispatches to, and both match
        // the reference interpolation.
        let atm = Atmosphere::new(&windy(32, 9.0, 37.0), 21).unwrap();
        let layer = &atm.layers()[0];
        for (t, x0, y0, nx, ny) in [(0.0, -4.0, -4.0, 32, 32), (1.234, 3.3, -17.1, 70, 9)] {
            let mut a = vec![0.0f32; nx * ny];
            let mut b = vec![0.0f32; nx * ny];
            layer.render(t, x0, y0, nx, ny, &mut a, false);
            layer.render_impl(t, x0, y0, nx, ny, &mut b, false);
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
            for (i, &v) in a.iter().enumerate() {
                let (px, py) = (
                    x0 + (i % nx) as f64 * atm.pixel_m(),
                    y0 + (i / nx) as f64 * atm.pixel_m(),
                );
                let r = reference_value(layer, t, px, py);
                assert!((v as f64 - r).abs() < 1e-4, "{v} vs {r}");
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn atmosphere_avx512_kernel_is_bit_identical_to_avx2() {
        if !crate::cpu::avx512() {
            return;
        }
        let atm = Atmosphere::new(&windy(64, 9.0, 37.0), 22).unwrap();
        let layer = &atm.layers()[0];
        for (t, x0, y0, nx, ny) in [(0.0, -4.0, -4.0, 64, 64), (1.234, 3.3, -17.1, 70, 9)] {
            for add in [false, true] {
                let mut a = vec![0.25f32; nx * ny];
                let mut b = a.clone();
                // SAFETY: the CPU has AVX-512F, AVX2 and FMA (checked above).
                unsafe {
                    layer.render_avx512(t, x0, y0, nx, ny, &mut a, add);
                    layer.render_avx2_fma(t, x0, y0, nx, ny, &mut b, add);
                }
                assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
            }
        }
    }

    // ---- statistics ----

    #[test]
    fn atmosphere_structure_function_matches_von_karman() {
        let n = 32;
        let c = cfg(n);
        let r0 = c.r0_at_sensing_m();
        let h = c.diameter_m / n as f64;
        let lags = [1usize, 2, 4, 8, 16, 32];
        let theory: Vec<f64> = lags
            .iter()
            .map(|&k| d_theory(k as f64 * h, r0, c.outer_scale_m, 20000))
            .collect();
        let win = 2 * n;
        let screens: usize = std::env::var("ATM_SCREENS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(600);
        let seed0: u64 = std::env::var("ATM_SEED0")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(1000);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        // [case][lag] per-screen means; case 0: random offsets, case 1: half-sample offsets.
        let mut per_screen = vec![vec![Vec::new(); lags.len()]; 2];
        let mut buf = vec![0.0f32; win * win];
        for s in 0..screens {
            let atm = Atmosphere::new(&c, seed0 + s as u64).unwrap();
            let l2 = atm.layers()[0].period_m();
            let hs = atm.layers()[0].fine.spacing_m;
            for case in 0..2 {
                let mut sums = vec![0.0f64; lags.len()];
                let mut counts = vec![0usize; lags.len()];
                for _ in 0..8 {
                    // Windows anywhere in the full period; case 1: half-way between fine
                    // samples in x and y (the worst case for interpolation).
                    let (x0, y0) = if case == 0 {
                        (rng.random::<f64>() * l2, rng.random::<f64>() * l2)
                    } else {
                        let nodes = (l2 / hs).round() as usize;
                        let qx = rng.random_range(0..nodes);
                        let qy = rng.random_range(0..nodes);
                        ((qx as f64 + 0.5) * hs, (qy as f64 + 0.5) * hs)
                    };
                    atm.render(x0, y0, win, win, &mut buf);
                    for (li, &k) in lags.iter().enumerate() {
                        for j in 0..win {
                            for i in 0..win - k {
                                let dx = (buf[j * win + i + k] - buf[j * win + i]) as f64;
                                let dy = (buf[(i + k) * win + j] - buf[i * win + j]) as f64;
                                sums[li] += dx * dx + dy * dy;
                            }
                        }
                        counts[li] += 2 * win * (win - k);
                    }
                }
                for li in 0..lags.len() {
                    per_screen[case][li].push(sums[li] / counts[li] as f64);
                }
            }
        }
        let mut worst = 0.0f64;
        for (case, name) in ["random offsets", "half-sample offsets"].iter().enumerate() {
            println!("structure function, {name} ({screens} screens):");
            for (li, &k) in lags.iter().enumerate() {
                let v = &per_screen[case][li];
                let mean = v.iter().sum::<f64>() / v.len() as f64;
                let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
                let sem = (var / v.len() as f64).sqrt();
                let ratio = mean / theory[li];
                println!(
                    "  r = {:6.3} m: D = {:9.4} rad^2, theory {:9.4}, ratio {:.4} +- {:.4}",
                    k as f64 * h,
                    mean,
                    theory[li],
                    ratio,
                    sem / theory[li]
                );
                worst = worst.max((ratio - 1.0).abs());
                assert!(
                    (ratio - 1.0).abs() < 0.05,
                    "{name}: D({}) ratio {ratio}",
                    k as f64 * h
                );
            }
        }
        println!("worst |ratio - 1| = {worst:.4}");
    }

    /// Least-squares tilt (rad/m) of the x slope over the circular pupil: `b = sum w_i phi_i`.
    fn tilt_weights(n: usize, d: f64) -> (Vec<f64>, Vec<f64>) {
        let h = d / n as f64;
        let mut wx = vec![0.0; n * n];
        let mut wy = vec![0.0; n * n];
        let (mut sxx, mut syy) = (0.0, 0.0);
        for j in 0..n {
            for i in 0..n {
                let x = -d / 2.0 + (i as f64 + 0.5) * h;
                let y = -d / 2.0 + (j as f64 + 0.5) * h;
                if x * x + y * y <= d * d / 4.0 {
                    wx[j * n + i] = x;
                    wy[j * n + i] = y;
                    sxx += x * x;
                    syy += y * y;
                }
            }
        }
        wx.iter_mut().for_each(|w| *w /= sxx);
        wy.iter_mut().for_each(|w| *w /= syy);
        (wx, wy)
    }

    #[test]
    fn atmosphere_tilt_variance_matches_von_karman() {
        let n = 16;
        let c = windy(n, 8.0, 0.0);
        let r0 = c.r0_at_sensing_m();
        let h = c.diameter_m / n as f64;
        let (wx, wy) = tilt_weights(n, c.diameter_m);
        // The pupil is symmetric, so the plane fit decouples and `b = sum w phi` exactly.
        // Theory: Var(b) = sum_ij w_i w_j C(x_i - x_j) = -1/2 sum_ij w_i w_j D(|x_i - x_j|)
        // (since sum w = 0), with D the von Karman structure function.
        let mut d_cache = vec![f64::NAN; 2 * n * n];
        let mut var_theory = 0.0;
        for j1 in 0..n {
            for i1 in 0..n {
                let a = wx[j1 * n + i1];
                if a == 0.0 {
                    continue;
                }
                for j2 in 0..n {
                    for i2 in 0..n {
                        let b = wx[j2 * n + i2];
                        if b == 0.0 {
                            continue;
                        }
                        let (di, dj) = (i1.abs_diff(i2), j1.abs_diff(j2));
                        let d2 = di * di + dj * dj;
                        if d2 == 0 {
                            continue;
                        }
                        if d_cache[d2].is_nan() {
                            d_cache[d2] =
                                d_theory((d2 as f64).sqrt() * h, r0, c.outer_scale_m, 4000);
                        }
                        var_theory -= 0.5 * a * b * d_cache[d2];
                    }
                }
            }
        }
        let screens: usize = std::env::var("ATM_SCREENS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(1000);
        let seed0: u64 = std::env::var("ATM_SEED0")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(5000);
        let mut per_screen = Vec::with_capacity(screens);
        let mut out = vec![0.0f32; n * n];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let first = -c.diameter_m / 2.0 + 0.5 * h;
        for s in 0..screens {
            let mut atm = Atmosphere::new(&c, seed0 + s as u64).unwrap();
            let mut acc = 0.0;
            // 16 pupils 54 m apart in x and y (1/16 of the full period L2 = 864 m, and at
            // different places of the fine period L1 = 32 m), at a random sub-pixel offset;
            // then one through `phase_into` after frozen-flow travel. x and y tilts.
            let (ox, oy) = (rng.random::<f64>() * 32.0, rng.random::<f64>() * 32.0);
            for w in 0..17 {
                if w < 16 {
                    let (px, py) = ((w % 4) as f64 * 54.0 + ox, (w / 4) as f64 * 54.0 + oy);
                    atm.render(first + px, first + py, n, n, &mut out);
                } else {
                    atm.set_time(40.0).unwrap(); // 320 m downwind
                    atm.phase_into(&mut out).unwrap();
                }
                let bx: f64 = out.iter().zip(&wx).map(|(&p, &w)| p as f64 * w).sum();
                let by: f64 = out.iter().zip(&wy).map(|(&p, &w)| p as f64 * w).sum();
                acc += bx * bx + by * by;
            }
            per_screen.push(acc / 34.0);
        }
        let mean = per_screen.iter().sum::<f64>() / screens as f64;
        let var = per_screen.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (screens - 1) as f64;
        let sem = (var / screens as f64).sqrt();
        let ratio = mean / var_theory;
        println!(
            "tilt variance per axis: {mean:.5} (rad/m)^2, theory {var_theory:.5}, ratio {ratio:.4} +- {:.4}",
            sem / var_theory
        );
        assert!((ratio - 1.0).abs() < 0.10, "tilt variance ratio {ratio}");
    }

    // ---- frozen flow ----

    #[test]
    fn atmosphere_integer_pixel_shift_is_exact_and_follows_the_wind() {
        let n = 32;
        // v dt = 8 m/s * 1/32 s = 0.25 m = one pixel; all values dyadic, hence exact.
        for (deg, di, dj) in [
            (0.0, 1i64, 0i64),
            (90.0, 0, 1),
            (180.0, -1, 0),
            (270.0, 0, -1),
            (-90.0, 0, -1),
        ] {
            let mut atm = Atmosphere::new(&windy(n, 8.0, deg), 3).unwrap();
            atm.set_time(0.5).unwrap();
            let old = phase(&atm);
            atm.step(1.0 / 32.0).unwrap();
            let new = phase(&atm);
            let mut checked = 0;
            for j in 0..n as i64 {
                for i in 0..n as i64 {
                    let (io, jo) = (i - di, j - dj);
                    if io < 0 || jo < 0 || io >= n as i64 || jo >= n as i64 {
                        continue;
                    }
                    let a = new[(j * n as i64 + i) as usize];
                    let b = old[(jo * n as i64 + io) as usize];
                    assert_eq!(a.to_bits(), b.to_bits(), "dir {deg}: ({i}, {j}) {a} vs {b}");
                    checked += 1;
                }
            }
            assert_eq!(checked, n * (n - 1));
            assert_ne!(old, new);
        }
    }

    /// Direct (scalar, f64) evaluation of a layer's continuous field at pupil point `(x, y)`.
    fn reference_value(layer: &Layer, t: f64, x: f64, y: f64) -> f64 {
        let mut v = 0.0;
        for g in [&layer.fine, &layer.coarse] {
            let px = (x - layer.velocity.0 * t) / g.spacing_m;
            let py = (y - layer.velocity.1 * t) / g.spacing_m;
            let (ix, iy) = (px.floor() as i64, py.floor() as i64);
            for b in -1..=2 {
                for a in -1..=2 {
                    let r = (iy + b).rem_euclid(g.n as i64) as usize;
                    let col = (ix + a).rem_euclid(g.n as i64) as usize;
                    v += bspline(px - (ix + a) as f64)
                        * bspline(py - (iy + b) as f64)
                        * g.at(r, col) as f64;
                }
            }
        }
        v
    }

    #[test]
    fn atmosphere_subpixel_shift_matches_interpolated_field() {
        let n = 32;
        let mut atm = Atmosphere::new(&windy(n, 7.3, 30.0), 11).unwrap();
        atm.set_time(0.37).unwrap();
        let old = phase(&atm);
        atm.step(0.003).unwrap(); // 0.0219 m = 0.088 pixel
        let new = phase(&atm);
        let h = atm.pixel_m();
        let layer = &atm.layers()[0];
        let mut max_err = 0.0f64;
        let mut max_change = 0.0f64;
        for j in 0..n {
            for i in 0..n {
                let x = -atm.diameter_m() / 2.0 + (i as f64 + 0.5) * h;
                let y = -atm.diameter_m() / 2.0 + (j as f64 + 0.5) * h;
                let r = reference_value(layer, atm.time_s(), x, y);
                max_err = max_err.max((new[j * n + i] as f64 - r).abs());
                // Frozen flow: phi_new(x) = phi_old(x - v dt), both from the same field.
                let (vx, vy) = layer.velocity_ms();
                let r_old = reference_value(layer, 0.37, x - vx * 0.003, y - vy * 0.003);
                max_err = max_err.max((r - r_old).abs());
                max_change = max_change.max((new[j * n + i] - old[j * n + i]).abs() as f64);
            }
        }
        println!("sub-pixel shift: max |error| {max_err:.2e} rad, max change {max_change:.3} rad");
        assert!(max_err < 1e-4, "{max_err}");
        assert!(max_change > 1e-2, "the screen did not move");
    }

    #[test]
    fn atmosphere_small_and_odd_pupils() {
        for n in [2usize, 3, 5, 8, 33] {
            let mut a = Atmosphere::new(&windy(n, 10.0, 200.0), 1).unwrap();
            let mut out = vec![0.0f32; n * n];
            for _ in 0..3 {
                a.step(0.1).unwrap();
                a.phase_into(&mut out).unwrap();
                assert!(out.iter().all(|v| v.is_finite()));
            }
            let rms =
                (out.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / out.len() as f64).sqrt();
            assert!(rms > 0.1 && rms < 100.0, "N = {n}: rms {rms}");
        }
    }

    #[test]
    fn atmosphere_no_wind_is_static() {
        let mut atm = Atmosphere::new(&cfg(32), 5).unwrap();
        let a = phase(&atm);
        for _ in 0..10 {
            atm.step(1e-3).unwrap();
        }
        atm.set_time(1234.5).unwrap();
        let b = phase(&atm);
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    }

    #[test]
    fn atmosphere_long_runs_are_seamless() {
        // Crossing the fine period and the full period: a one-pixel shift stays exact, and the
        // full period L2 brings the screen back.
        let n = 16;
        let c = windy(n, 8.0, 0.0);
        let mut atm = Atmosphere::new(&c, 9).unwrap();
        let l2 = atm.layers()[0].period_m();
        let h = atm.pixel_m();
        let a = phase(&atm);
        atm.set_time(l2 / 8.0).unwrap();
        let b = phase(&atm);
        let diff: f32 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-4, "period {l2} m: {diff}");
        for k in 0..40 {
            // Windows around the wrap of the fine screen (L1 = 32 m) and beyond.
            let t = (28.0 + k as f64 * h) / 8.0;
            atm.set_time(t).unwrap();
            let p = phase(&atm);
            atm.set_time(t + h / 8.0).unwrap();
            let q = phase(&atm);
            for j in 0..n {
                for i in 1..n {
                    assert_eq!(q[j * n + i].to_bits(), p[j * n + i - 1].to_bits());
                }
            }
        }
    }

    #[test]
    fn atmosphere_is_deterministic() {
        let c = windy(32, 10.0, 17.0);
        let mut a = Atmosphere::new(&c, 42).unwrap();
        let mut b = Atmosphere::new(&c, 42).unwrap();
        let d = Atmosphere::new(&c, 43).unwrap();
        for atm in [&mut a, &mut b] {
            atm.step(0.0123).unwrap();
        }
        let (pa, pb, pd) = (phase(&a), phase(&b), phase(&d));
        assert!(pa.iter().zip(&pb).all(|(x, y)| x.to_bits() == y.to_bits()));
        let same = pa.iter().zip(&pd).filter(|(x, y)| x == y).count();
        assert!(
            same < pa.len() / 100,
            "{same} equal pixels for different seeds"
        );
    }

    #[test]
    fn atmosphere_layers_add_up() {
        let c = cfg(32);
        let specs = [
            LayerSpec {
                cn2_fraction: 3.0,
                wind_ms: 10.0,
                wind_direction_deg: 0.0,
            },
            LayerSpec {
                cn2_fraction: 1.0,
                wind_ms: 20.0,
                wind_direction_deg: 120.0,
            },
        ];
        let mut atm = Atmosphere::with_layers(&c, &specs, 1).unwrap();
        atm.set_time(0.2).unwrap();
        let r0 = c.r0_at_sensing_m();
        assert!((atm.layers()[0].r0_m() - r0 * 0.75f64.powf(-0.6)).abs() < 1e-12);
        assert!((atm.layers()[1].r0_m() - r0 * 0.25f64.powf(-0.6)).abs() < 1e-12);
        let total = phase(&atm);
        let n = 32;
        let first = -c.diameter_m / 2.0 + 0.5 * atm.pixel_m();
        let mut sum = vec![0.0f32; n * n];
        for l in atm.layers() {
            let mut one = vec![0.0f32; n * n];
            l.render(atm.time_s(), first, first, n, n, &mut one, false);
            sum.iter_mut().zip(&one).for_each(|(s, o)| *s += o);
        }
        let diff = total
            .iter()
            .zip(&sum)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-4, "{diff}");
        // The two layers are independent screens.
        assert_ne!(
            atm.layers()[0].fine.coef[..100],
            atm.layers()[1].fine.coef[..100]
        );
    }

    #[test]
    fn atmosphere_rejects_bad_input() {
        let good = cfg(16);
        let bad = [
            SimConfig {
                r0_m: 0.0,
                ..good.clone()
            },
            SimConfig {
                r0_m: -0.1,
                ..good.clone()
            },
            SimConfig {
                r0_m: f64::NAN,
                ..good.clone()
            },
            SimConfig {
                outer_scale_m: 0.0,
                ..good.clone()
            },
            SimConfig {
                outer_scale_m: f64::INFINITY,
                ..good.clone()
            },
            SimConfig {
                wind_ms: -1.0,
                ..good.clone()
            },
            SimConfig {
                wind_ms: f64::NAN,
                ..good.clone()
            },
            SimConfig {
                wind_ms: f64::INFINITY,
                ..good.clone()
            },
            SimConfig {
                wind_direction_deg: f64::NAN,
                ..good.clone()
            },
            SimConfig {
                wavelength_m: 0.0,
                ..good.clone()
            },
            SimConfig {
                diameter_m: -8.0,
                ..good.clone()
            },
            SimConfig {
                pupil_pixels: 1,
                ..good.clone()
            },
            SimConfig {
                pupil_pixels: 4096,
                ..good.clone()
            },
        ];
        for c in &bad {
            assert!(Atmosphere::new(c, 0).is_err(), "{c:?}");
        }
        let e = Atmosphere::new(&bad[0], 0).unwrap_err().to_string();
        assert!(e.contains("r0_m"), "{e}");
        let e = Atmosphere::new(&bad[5], 0).unwrap_err().to_string();
        assert!(e.contains("wind_ms"), "{e}");

        assert!(Atmosphere::with_layers(&good, &[], 0).is_err());
        let zero = LayerSpec {
            cn2_fraction: 0.0,
            ..LayerSpec::from_config(&good)
        };
        assert!(Atmosphere::with_layers(&good, &[zero], 0).is_err());

        let mut atm = Atmosphere::new(&good, 0).unwrap();
        assert!(atm.phase_into(&mut [0.0; 10]).is_err());
        assert!(atm.step(f64::NAN).is_err());
        assert!(atm.set_time(f64::INFINITY).is_err());
        assert_eq!(atm.time_s(), 0.0);
    }

    #[test]
    fn atmosphere_timing_n256() {
        let c = windy(256, 10.0, 30.0);
        let t0 = Instant::now();
        let mut atm = Atmosphere::new(&c, 1).unwrap();
        let create = t0.elapsed();
        let mut out = vec![0.0f32; 256 * 256];
        atm.phase_into(&mut out).unwrap();
        // Many short batches, the machine may be shared: report the best and the median.
        let batches: usize = std::env::var("ATM_BATCHES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(300);
        let iters = 10;
        let mut times: Vec<f64> = (0..batches)
            .map(|_| {
                let t1 = Instant::now();
                for _ in 0..iters {
                    atm.step(1e-3).unwrap();
                    atm.phase_into(&mut out).unwrap();
                }
                t1.elapsed().as_secs_f64() / iters as f64
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let per = times[0];
        let median = times[times.len() / 2];
        println!(
            "N = 256: creation {:.3} s, step + phase_into {:.1} us (best), {:.1} us (median)",
            create.as_secs_f64(),
            per * 1e6,
            median * 1e6
        );
        assert!(out.iter().all(|v| v.is_finite()));
    }
}
