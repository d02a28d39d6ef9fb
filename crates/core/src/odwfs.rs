//! The generalised Optical Differentiation Wavefront Sensor (g-ODWFS), Haffert 2016, as used in
//! Landman & Haffert 2020 (sections 1 and 3.1).
//!
//! Optics: the pupil field `E0 = A exp(i phi)` (n x n samples across D) is propagated to a focal
//! plane sampled at `q` pixels per lambda/D over the filter square `|u|, |v| < hw lambda/D`, on
//! hcipy's focal grid (`make_focal_grid(q, num_airy = hw)`: a sample on the axis, samples at
//! `u = k / q`; `M = 199` across for the paper's hw = 50, q = 2, see
//! [`SimConfig::focal_pixels`]). The on-axis sample is where `H(0) = 1/2` matters. The light is split in an x and a y beam; the x beam meets the
//! two amplitude filters (normalised focal coordinate `x = u / hw`, filter zero outside the square)
//!
//! `T+(x) = sin[pi/4 ((1 + x)(1 - beta) + 2 beta H(x))] / sqrt(2)`,
//! `T-(x) = cos[pi/4 ((1 + x)(1 - beta) + 2 beta H(x))] / sqrt(2)`, `H(0) = 1/2`,
//!
//! (the factor 2 on beta makes beta = 1 a knife edge, as in Haffert 2016 and hcipy; the paper's
//! printed formula lacks it), the y beam the same filters in `y = v / hw`. `T+^2 + T-^2 = 1/2` per
//! direction, so the four pupils share all the light. Each of the four filtered fields is
//! propagated back to its own pupil image of `n_out x n_out` samples across D (no light leaks
//! between pupils). Pupil images are given as the fraction of the input light per pixel.
//!
//! Orientation: the focal-to-pupil step is the inverse Fourier transform, so pupil images are
//! upright: output pixel (row, col) sees the same pupil position as input pixel (row, col) of the
//! same coordinates. hcipy's `FraunhoferPropagator` used forward twice gives images rotated by 180
//! degrees; rotate them to compare. A positive x-slope of the phase gives a positive x
//! measurement.
//!
//! Algorithm (exact discrete Fourier transforms, no approximation): the pupil-to-focal step is a
//! zero-padded FFT of length `P = q n` pruned to the `M` focal samples, with the half-pixel grid
//! offsets folded into twiddle factors; the focal-to-pupil step exploits that the output sampling
//! `D / n_out` makes the kernel periodic in the focal index with period `Q = q n_out`, so the `M`
//! focal samples are folded modulo `Q` and transformed by an FFT of length `Q`. The x filters are
//! a function of u times a box in v, so the transform along v is shared by x+ and x- (likewise for
//! y). All buffers live in an [`OdwfsWorkspace`] allocated once.
//!
//! Two implementations of the same transforms: when `P` and `Q` are powers of two and `n_out`
//! a multiple of 16 (both presets), the strip path (`images_strips`) runs the transforms on
//! strips of 16 columns at once ([`crate::strip_fft`]: 2.5x and 2.0x rustfft's speed per
//! transform at 128 and 512 with AVX-512, `strip_fft_timing`, 2-core Sapphire Rapids VM,
//! 2026-12-14): the row transforms on strips of 16 pupil rows (the phase read in 16 x 16
//! blocks and transposed in registers, `exp(i phase)` computed in that layout, the needed bins
//! transposed back), the column transforms on strips of 16 focal columns, and the short
//! focal-to-pupil transforms partly on strips, partly by rustfft. Otherwise the general path
//! transposes between rustfft passes. They agree to float rounding (tested); the strip path
//! took under half the general path's time at paper size
//! (`cargo test -p nlwfs-core --release --lib odwfs_paths_timing -- --ignored --nocapture`:
//! 313 vs 711 and 382 vs 863 us, nlwfs 0.5.0, 2-core Sapphire Rapids VM, 2026-12-14). The column
//! transforms of length `P` read the row transforms' strips in place, and every strip transform
//! skips the bins past those it keeps ([`Prune`]).

use crate::config::SimConfig;
use crate::error::{Error, Result};
use crate::kernels;
use crate::strip_fft::{Prune, Row, StripFft, LANES};
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};
use std::f64::consts::{PI, TAU};
use std::sync::Arc;

/// The largest pupil phase magnitude (rad) the sensor accepts. Its sine/cosine kernel
/// ([`kernels::sincos`]) is accurate to a few ulp up to here (tested) and degrades beyond
/// (~8000 rad); there float32 itself resolves the phase only to 2.4e-4 rad. Larger phases
/// are refused, not silently mis-modelled (a constant 5e7 rad once gave 4.8x the input light).
pub const MAX_PHASE_RAD: f32 = 4096.0;

/// The error for a phase that failed [`kernels::all_within`]`(phase, MAX_PHASE_RAD)`.
pub(crate) fn phase_range_error(phase: &[f32]) -> Error {
    if phase.iter().any(|v| !v.is_finite()) {
        return Error::NonFinite("phase");
    }
    let worst = phase.iter().fold(0f32, |m, v| m.max(v.abs()));
    Error::value(
        "phase",
        format!(
            "values up to {worst:e} rad: beyond +-{MAX_PHASE_RAD} rad, the sine/cosine kernel's \
             accurate range (remove the piston, or wrap the phase modulo 2 pi)"
        ),
    )
}

/// The g-ODWFS forward model for one configuration (immutable; share it between threads).
pub struct Odwfs {
    n: usize,
    p: usize,
    m: usize,
    n_out: usize,
    q_out: usize,
    amp: Vec<f32>,
    active_rows: Vec<usize>,
    /// Per active row, the column range `[start, end)` holding the aperture's nonzero samples.
    spans: Vec<(usize, usize)>,
    tw: Vec<f32>,
    w: Vec<Complex32>,
    t_plus: Vec<f32>,
    t_minus: Vec<f32>,
    fft_p: Arc<dyn Fft<f32>>,
    ifft_q: Arc<dyn Fft<f32>>,
    scratch_len: usize,
    /// The strip-FFT path (see [`Odwfs::pupil_images`]); `None`: the general path.
    strips: Option<Strips>,
    /// |E_raw|^2 -> fraction of input light per output pixel.
    scale_out: f32,
    /// |F_raw|^2 -> fraction of input light per focal pixel.
    scale_focal: f32,
    /// `1 / (sum amp)^2`: |F_raw(0, 0)|^2 -> on-axis Strehl ratio.
    inv_sum_amp2: f64,
}

impl std::fmt::Debug for Odwfs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Odwfs")
            .field("n", &self.n)
            .field("p", &self.p)
            .field("m", &self.m)
            .field("n_out", &self.n_out)
            .field("q_out", &self.q_out)
            .finish_non_exhaustive()
    }
}

/// Plans and tables of the strip-FFT path (power-of-two `P` and `Q`, `n_out` and `Q` multiples
/// of [`LANES`]).
#[derive(Debug, Clone)]
struct Strips {
    /// Column FFT of length `P` (forward) and `Q` (inverse).
    col_p: StripFft,
    col_q: StripFft,
    /// Strips of focal columns: `ceil(M / LANES)`.
    nb: usize,
    /// Pupil row `y` -> index in `active_rows`, or `u32::MAX`.
    row_of: Vec<u32>,
    /// Per strip, the stage-2 twiddle `w[u]` of its lanes (0 for `u >= M`).
    w_lane: Vec<Row>,
    /// `T+`, `T-` padded with zeros to `nb * LANES`.
    t_pad: [Vec<f32>; 2],
    /// What the column transforms of length `P` skip: the zero padding (`P >= 2n`), and the
    /// bins from `P/2` when the `M` focal rows lie below.
    prune_p: Prune,
    /// The same for the row transforms ([`RowStrips`]: upper half zero; `nb * LANES` bins).
    prune_rows: Prune,
    /// The transforms of length `Q`: the bins from `Q/2` when the `n_out` outputs lie below.
    prune_q: Prune,
    /// Rows of `ws.cols` per strip: `n` with [`RowStrips`] (every pupil row), else the active
    /// rows.
    nr: usize,
    /// The row transforms on strips of `LANES` pupil rows (when `n` is a multiple of `LANES`
    /// and `P >= 2n`); `None`: one row at a time by rustfft.
    rows: Option<RowStrips>,
}

/// Tables of the row transforms on strips: strip `ys` holds the pupil rows
/// `LANES ys .. LANES (ys + 1)` as lanes and the pupil columns `x` as strip rows.
#[derive(Debug, Clone)]
struct RowStrips {
    /// The aperture transposed: `[ys][x]`, lanes = rows.
    amp_t: Vec<[f32; LANES]>,
    /// The row pre-twiddle `tw[y]` of each strip's lanes.
    tw_y: Vec<[f32; LANES]>,
    /// Per strip, the columns `[lo, hi)` (whole blocks of `LANES`) outside which all its rows
    /// have zero amplitude: zero there, no `exp(i .)` computed.
    span: Vec<(usize, usize)>,
}

/// Per-thread buffers of the sensor model.
#[derive(Debug, Clone)]
pub struct OdwfsWorkspace {
    /// Strip path: one column strip of length `P`, and of length `Q`.
    strip_p: Vec<Row>,
    strip_q: Vec<Row>,
    /// Strip path: x beam after the v transform, `[nb][n_out]` (rows `Y`, lanes `u`).
    gx: Vec<Row>,
    /// Strip path: x beam rows for the u transforms, `[n_out][2][Q]` (Y, filter).
    rowq: Vec<Complex32>,
    /// Strip path: y beam, the focal rows `v` folded along `u`, `[M][Q]`; transformed in place.
    rowy: Vec<Complex32>,
    /// Strip path: the first `nb * LANES` bins of every active row's transform, as strips
    /// `[nb][active row]` (split re/im), what the column transforms read.
    cols: Vec<Row>,
    rows: Vec<Complex32>,
    t: Vec<Complex32>,
    ft: Vec<Complex32>,
    f: Vec<Complex32>,
    fold: Vec<Complex32>,
    g: Vec<Complex32>,
    fold2: Vec<Complex32>,
    scratch: Vec<Complex32>,
    /// `|F_raw|^2` of the on-axis focal sample of the last [`Odwfs::pupil_images`] call.
    on_axis: f64,
}

/// The g-ODWFS amplitude filters `(T+, T-)` at normalised focal coordinate `x` in [-1, 1].
pub fn filter_amplitudes(x: f64, beta: f64) -> (f64, f64) {
    if x.abs() >= 1.0 {
        return (0.0, 0.0);
    }
    let h = if x > 0.0 {
        1.0
    } else if x < 0.0 {
        0.0
    } else {
        0.5
    };
    let arg = PI / 4.0 * ((1.0 + x) * (1.0 - beta) + 2.0 * beta * h);
    (arg.sin() / 2f64.sqrt(), arg.cos() / 2f64.sqrt())
}

/// Focal-plane sample coordinates in lambda/D: `(j - (M - 1)/2) / q` (M odd: one on the axis).
pub fn focal_coords_lod(m: usize, q: f64) -> Vec<f64> {
    (0..m)
        .map(|j| (j as f64 - (m as f64 - 1.0) / 2.0) / q)
        .collect()
}

impl Odwfs {
    /// Build the sensor of `cfg` with the aperture amplitude `amp` (`n * n`, 1 inside, 0 outside
    /// for the unobstructed pupil).
    pub fn new(cfg: &SimConfig, amp: Vec<f32>) -> Result<Self> {
        cfg.validate()?;
        let n = cfg.pupil_pixels;
        if amp.len() != n * n {
            return Err(Error::shape("aperture", n * n, amp.len()));
        }
        let q = cfg.focal_sampling;
        let p = (q * n as f64).round() as usize;
        let m = cfg.focal_pixels()?;
        let n_out = cfg.output_pixels;
        let q_out = (q * n_out as f64).round() as usize;
        if m > p || n_out > q_out {
            return Err(Error::config(
                "focal_sampling",
                "inconsistent focal sampling",
            ));
        }
        let npix: f64 = amp.iter().map(|&a| (a as f64) * (a as f64)).sum();
        let sum_amp: f64 = amp.iter().map(|&a| a as f64).sum();
        if npix <= 0.0 {
            return Err(Error::config("diameter_m", "the aperture holds no pixel"));
        }
        let active_rows: Vec<usize> = (0..n)
            .filter(|&y| amp[y * n..(y + 1) * n].iter().any(|&a| a != 0.0))
            .collect();
        let spans = active_rows
            .iter()
            .map(|&y| {
                let row = &amp[y * n..(y + 1) * n];
                let start = row.iter().position(|&a| a != 0.0).unwrap_or(0);
                let end = n - row.iter().rev().position(|&a| a != 0.0).unwrap_or(0);
                (start, end)
            })
            .collect();
        // Stage-1 pre-twiddle exp(+2 pi i k c_M / P), c_M = (M - 1)/2, reduced exactly.
        let tw: Vec<f32> = (0..n)
            .map(|k| {
                let num = ((k * (m - 1)) % (2 * p)) as f64;
                let mut ph = TAU * num / (2 * p) as f64;
                if ph > PI {
                    ph -= TAU;
                }
                ph as f32
            })
            .collect();
        // Stage-1 post-twiddle exp(+2 pi i c_N j / P) times stage-2 pre-twiddle
        // exp(-2 pi i j c_out / Q); constant phases drop out of the intensities.
        let c_n = (n as f64 - 1.0) / 2.0;
        let c_out = (n_out as f64 - 1.0) / 2.0;
        let w: Vec<Complex32> = (0..m)
            .map(|j| {
                let cycles = j as f64 * (c_n / p as f64 - c_out / q_out as f64);
                let ph = TAU * (cycles - cycles.round());
                Complex32::new(ph.cos() as f32, ph.sin() as f32)
            })
            .collect();
        let coords = focal_coords_lod(m, q);
        let hw = cfg.filter_halfwidth_lod;
        let (t_plus, t_minus): (Vec<f32>, Vec<f32>) = coords
            .iter()
            .map(|&u| {
                let (a, b) = filter_amplitudes(u / hw, cfg.beta);
                (a as f32, b as f32)
            })
            .unzip();
        let mut planner = FftPlanner::<f32>::new();
        let fft_p = planner.plan_fft_forward(p);
        let ifft_q = planner.plan_fft_inverse(q_out);
        let scratch_len = fft_p
            .get_inplace_scratch_len()
            .max(ifft_q.get_inplace_scratch_len());
        let strips = (p.is_power_of_two()
            && q_out.is_power_of_two()
            && q_out.is_multiple_of(LANES)
            && n_out.is_multiple_of(LANES)
            && p >= LANES)
            .then(|| {
                let nb = m.div_ceil(LANES);
                let rows = (n.is_multiple_of(LANES) && p >= 2 * n).then(|| {
                    let mut amp_t = vec![[0f32; LANES]; n / LANES * n];
                    let mut tw_y = vec![[0f32; LANES]; n / LANES];
                    for y in 0..n {
                        let (ys, l) = (y / LANES, y % LANES);
                        tw_y[ys][l] = tw[y];
                        for x in 0..n {
                            amp_t[ys * n + x][l] = amp[y * n + x];
                        }
                    }
                    let span = (0..n / LANES)
                        .map(|ys| {
                            let used = |x: usize| amp_t[ys * n + x].iter().any(|&a| a != 0.0);
                            let lo = (0..n).find(|&x| used(x)).unwrap_or(0) / LANES * LANES;
                            let hi = (0..n).rev().find(|&x| used(x)).map_or(0, |x| x + 1);
                            (lo, hi.next_multiple_of(LANES).max(lo))
                        })
                        .collect();
                    RowStrips { amp_t, tw_y, span }
                });
                let mut row_of = vec![u32::MAX; n];
                let nr = if rows.is_some() {
                    for (y, r) in row_of.iter_mut().enumerate() {
                        *r = y as u32;
                    }
                    n
                } else {
                    for (i, &y) in active_rows.iter().enumerate() {
                        row_of[y] = i as u32;
                    }
                    active_rows.len()
                };
                let w_lane = (0..nb)
                    .map(|b| {
                        let mut r = Row::default();
                        for l in 0..LANES {
                            let u = b * LANES + l;
                            if u < m {
                                r.re[l] = w[u].re;
                                r.im[l] = w[u].im;
                            }
                        }
                        r
                    })
                    .collect();
                let pad = |t: &[f32]| {
                    let mut v = t.to_vec();
                    v.resize(nb * LANES, 0.0);
                    v
                };
                Strips {
                    prune_p: Prune {
                        upper_zero: p >= 2 * n,
                        lower_half_out: 2 * m <= p,
                    },
                    prune_rows: Prune {
                        upper_zero: true,
                        lower_half_out: 2 * nb * LANES <= p,
                    },
                    prune_q: Prune {
                        upper_zero: false,
                        lower_half_out: 2 * n_out <= q_out,
                    },
                    col_p: StripFft::new(p, false),
                    col_q: StripFft::new(q_out, true),
                    nb,
                    row_of,
                    w_lane,
                    t_pad: [pad(&t_plus), pad(&t_minus)],
                    nr,
                    rows,
                }
            });
        // Units: pupil dA = (D/n)^2, focal du = 1/(q D), output dx' = D/n_out; amplitude
        // normalised to unit input power: amp^2 = 1 / (npix dA).
        let d = cfg.diameter_m;
        let da = (d / n as f64).powi(2);
        let du2 = (1.0 / (q * d)).powi(2);
        let dxo2 = (d / n_out as f64).powi(2);
        let scale_focal = da * du2 / npix; // |sum a e dA|^2 du^2 amp^2
        let scale_out = scale_focal * du2 * dxo2;
        Ok(Odwfs {
            n,
            p,
            m,
            n_out,
            q_out,
            amp,
            active_rows,
            spans,
            tw,
            w,
            t_plus,
            t_minus,
            fft_p,
            ifft_q,
            scratch_len,
            strips,
            scale_out: scale_out as f32,
            scale_focal: scale_focal as f32,
            inv_sum_amp2: 1.0 / (sum_amp * sum_amp),
        })
    }

    /// Input samples across D.
    pub fn pupil_pixels(&self) -> usize {
        self.n
    }

    /// Output samples across D per pupil image.
    pub fn output_pixels(&self) -> usize {
        self.n_out
    }

    /// Focal samples across the filter.
    pub fn focal_pixels(&self) -> usize {
        self.m
    }

    /// Allocate the buffers one thread needs.
    pub fn workspace(&self) -> OdwfsWorkspace {
        self.alloc_workspace(self.strips.is_none())
    }

    /// Buffers of the strip path (when planned) and, with `general`, of the general path.
    fn alloc_workspace(&self, general: bool) -> OdwfsWorkspace {
        let z = Complex32::default();
        let r = Row::default();
        let (m, q, no) = (self.m, self.q_out, self.n_out);
        let (sp, sq, gx, rowq, rowy, cols) = match &self.strips {
            Some(st) => (
                vec![r; self.p],
                vec![r; q],
                vec![r; st.nb * no],
                vec![z; 2 * no * q],
                vec![z; m * q],
                vec![r; st.nb * st.nr],
            ),
            None => Default::default(),
        };
        // Without row strips, the strip path transforms one row at a time in the first row
        // of `rows`.
        let nrows = match &self.strips {
            _ if general => self.active_rows.len(),
            Some(st) if st.rows.is_some() => 0,
            _ => 1,
        };
        let g = |len: usize| if general { vec![z; len] } else { Vec::new() };
        OdwfsWorkspace {
            strip_p: sp,
            strip_q: sq,
            gx,
            rowq,
            rowy,
            cols,
            rows: vec![z; nrows * self.row_stride()],
            t: g(m * self.p),
            ft: g(m * m),
            f: g(m * m),
            fold: g(m * q),
            g: g(no * m),
            fold2: g(no * q),
            scratch: vec![z; self.scratch_len],
            on_axis: 0.0,
        }
    }

    /// The same sensor on the general path (transposes and rustfft only), for comparisons.
    #[doc(hidden)]
    pub fn general_path(mut self) -> Self {
        self.strips = None;
        self
    }

    /// Whether this sensor runs the strip-FFT path.
    pub fn uses_strips(&self) -> bool {
        self.strips.is_some()
    }

    fn check_phase(&self, phase: &[f32]) -> Result<()> {
        if phase.len() != self.n * self.n {
            return Err(Error::shape(
                "phase",
                format!("{} x {}", self.n, self.n),
                phase.len(),
            ));
        }
        Ok(())
    }

    /// Stage 1: pupil phase (rad, `n * n`) to the focal field on the filter square, left in
    /// `ws.ft` (`[u][v]`) and `ws.f` (`[v][u]`), with the stage-2 twiddles applied.
    fn focal(&self, phase: &[f32], ws: &mut OdwfsWorkspace) {
        let (n, p, m) = (self.n, self.p, self.m);
        self.row_transforms(phase, ws);
        // Transpose the first M bins of every row into t[u][y]; rows outside the aperture and
        // the padding y >= n stay zero.
        if self.active_rows.len() < n {
            for u in 0..m {
                ws.t[u * p..u * p + n].fill(Complex32::default());
            }
        }
        for u in 0..m {
            ws.t[u * p + n..(u + 1) * p].fill(Complex32::default());
        }
        transpose_rows(
            &ws.rows,
            self.row_stride(),
            &self.active_rows,
            m,
            &mut ws.t,
            p,
        );
        self.fft_p.process_with_scratch(&mut ws.t, &mut ws.scratch);
        for u in 0..m {
            let wu = self.w[u];
            let src = &ws.t[u * p..u * p + m];
            let dst = &mut ws.ft[u * m..(u + 1) * m];
            for v in 0..m {
                dst[v] = src[v] * (self.w[v] * wu);
            }
        }
        transpose_square(&ws.ft, &mut ws.f, m);
        let c = (m - 1) / 2;
        ws.on_axis = abs2_f64(ws.ft[c * m + c]);
    }

    /// `exp(i phase)` on the aperture and the length-`P` transform of every active row, into
    /// `ws.rows` (`[active row][row_stride]`, the first `P` of each row used).
    fn row_transforms(&self, phase: &[f32], ws: &mut OdwfsWorkspace) {
        let (p, rs) = (self.p, self.row_stride());
        for ri in 0..self.active_rows.len() {
            let row = &mut ws.rows[ri * rs..ri * rs + p];
            self.transform_row(ri, phase, row, &mut ws.scratch);
        }
    }

    /// `exp(i phase)` of active row `ri` on the aperture's span (zero elsewhere and in the
    /// padding) and its length-`P` transform, into `row` (`P` values).
    fn transform_row(
        &self,
        ri: usize,
        phase: &[f32],
        row: &mut [Complex32],
        scratch: &mut [Complex32],
    ) {
        let (n, y) = (self.n, self.active_rows[ri]);
        let (a, b) = self.spans[ri];
        row[..a].fill(Complex32::default());
        kernels::cis_row(
            &phase[y * n + a..y * n + b],
            &self.tw[a..b],
            self.tw[y],
            &self.amp[y * n + a..y * n + b],
            &mut row[a..b],
        );
        row[b..].fill(Complex32::default());
        self.fft_p.process_with_scratch(row, scratch);
    }

    /// Strip path: `exp(i phase)` and the length-`P` transform of every pupil row, its first
    /// `nb * LANES` bins kept as strips in `ws.cols` (`[nb][row]`, lanes = bins).
    #[inline(always)]
    fn row_transforms_strips(&self, st: &Strips, phase: &[f32], ws: &mut OdwfsWorkspace) {
        if let Some(rows) = &st.rows {
            #[cfg(target_arch = "x86_64")]
            if crate::cpu::avx512() {
                // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (checked just above).
                unsafe { row_strips_avx512(self, st, rows, phase, ws) };
                return;
            }
            #[cfg(target_arch = "x86_64")]
            if crate::cpu::avx2() {
                // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                unsafe { row_strips_avx2(self, st, rows, phase, ws) };
                return;
            }
            row_strips_portable(self, st, rows, phase, ws);
            return;
        }
        let (p, nr) = (self.p, st.nr);
        for ri in 0..self.active_rows.len() {
            let row = &mut ws.rows[..p];
            self.transform_row(ri, phase, row, &mut ws.scratch);
            for bi in 0..st.nb {
                let u0 = bi * LANES;
                ws.cols[bi * nr + ri] = load_row(&row[u0..(u0 + LANES).min(p)]);
            }
        }
    }

    /// Row stride of `ws.rows` in complex values: `P` plus a cache line, so that a column of
    /// rows does not map to one cache set (`P` = 512 values is exactly 4 KiB).
    fn row_stride(&self) -> usize {
        self.p + LANES
    }

    /// Fold each length-`m` row of `src` modulo `q_out` into `dst`, optionally weighted.
    fn fold_rows(
        m: usize,
        q: usize,
        src: &[Complex32],
        weight: Option<&[f32]>,
        dst: &mut [Complex32],
    ) {
        for (s, d) in src.chunks_exact(m).zip(dst.chunks_exact_mut(q)) {
            d.fill(Complex32::default());
            for (c, chunk) in s.chunks(q).enumerate() {
                let off = c * q;
                match weight {
                    Some(wt) => {
                        for (k, v) in chunk.iter().enumerate() {
                            d[k] += v * wt[off + k];
                        }
                    }
                    None => {
                        for (k, v) in chunk.iter().enumerate() {
                            d[k] += *v;
                        }
                    }
                }
            }
        }
    }

    /// Stage 2 for one direction. `src_is_ft`: the x direction, reading `ws.ft` (`[u][v]`);
    /// otherwise the y direction, reading `ws.f` (`[v][u]`). Rows are indexed by the filter
    /// coordinate. Writes `|E+|^2` and `|E-|^2` (fractions of the light) into `out_p`, `out_m`
    /// (`n_out^2`, `[row = y][col = x]`).
    fn direction(
        &self,
        src_is_ft: bool,
        ws: &mut OdwfsWorkspace,
        out_p: &mut [f32],
        out_m: &mut [f32],
    ) {
        let (m, q, no) = (self.m, self.q_out, self.n_out);
        {
            let src = if src_is_ft { &ws.ft } else { &ws.f };
            Self::fold_rows(m, q, src, None, &mut ws.fold);
        }
        self.ifft_q
            .process_with_scratch(&mut ws.fold, &mut ws.scratch);
        // g[k][j] = fold[j][k] for the first n_out output samples k.
        for j in 0..m {
            let row = &ws.fold[j * q..j * q + no];
            for (k, v) in row.iter().enumerate() {
                ws.g[k * m + j] = *v;
            }
        }
        for (filt, out) in [(&self.t_plus, &mut *out_p), (&self.t_minus, &mut *out_m)] {
            Self::fold_rows(m, q, &ws.g, Some(filt), &mut ws.fold2);
            self.ifft_q
                .process_with_scratch(&mut ws.fold2, &mut ws.scratch);
            for k in 0..no {
                let row = &ws.fold2[k * q..k * q + no];
                if src_is_ft {
                    // x direction: k is the output row (y), the transform index the column.
                    kernels::abs2_scaled(row, self.scale_out, &mut out[k * no..(k + 1) * no]);
                } else {
                    // y direction: k is the output column (x).
                    for (r, v) in row.iter().enumerate() {
                        out[r * no + k] = (v.re * v.re + v.im * v.im) * self.scale_out;
                    }
                }
            }
        }
    }

    /// The four pupil images (x+, x-, y+, y-), each `n_out x n_out`, as fractions of the input
    /// light, for the pupil phase `phase` (radians, `n x n`). `out` has length `4 n_out^2`.
    pub fn pupil_images(
        &self,
        phase: &[f32],
        ws: &mut OdwfsWorkspace,
        out: &mut [f32],
    ) -> Result<()> {
        if !kernels::all_within(phase, MAX_PHASE_RAD) {
            self.check_phase(phase)?;
            return Err(phase_range_error(phase));
        }
        self.pupil_images_of_finite(phase, ws, out)
    }

    /// [`Odwfs::pupil_images`] of a phase already known to be finite (not checked again).
    pub(crate) fn pupil_images_of_finite(
        &self,
        phase: &[f32],
        ws: &mut OdwfsWorkspace,
        out: &mut [f32],
    ) -> Result<()> {
        self.check_phase(phase)?;
        let no2 = self.n_out * self.n_out;
        if out.len() != 4 * no2 {
            return Err(Error::shape("pupil_images", 4 * no2, out.len()));
        }
        let (xp, rest) = out.split_at_mut(no2);
        let (xm, rest) = rest.split_at_mut(no2);
        let (yp, ym) = rest.split_at_mut(no2);
        if let Some(st) = &self.strips {
            self.images_strips(st, phase, ws, [xp, xm, yp, ym]);
        } else {
            self.focal(phase, ws);
            self.direction(true, ws, xp, xm);
            self.direction(false, ws, yp, ym);
        }
        Ok(())
    }

    /// The strip path of [`Odwfs::pupil_images`]: the same transforms as the general path,
    /// with every column transform done on strips of [`LANES`] columns (no transposes).
    ///
    /// 1. `exp(i phase)` and the length-`P` transform of each pupil row (rustfft); then, per
    ///    strip of `LANES` focal columns `u`, the column transform along `y` (strip FFT, the
    ///    zero padding not read), the `M` focal rows `v` kept with their twiddles: `F` as
    ///    strips `fs[b][v]`.
    /// 2. x beam: per strip, `F` folded modulo `Q` along `v` and transformed (strip FFT):
    ///    `gx[b][Y]`; per output row `Y` and filter, `T(u) gx` folded along `u` and
    ///    transformed (rustfft rows): the x images.
    /// 3. y beam: per focal row `v`, `F` folded along `u` and transformed (rustfft rows):
    ///    `hy[v][X]`; per strip of `LANES` output columns `X` and filter, `T(v) hy` folded
    ///    along `v` and transformed (strip FFT): the y images.
    fn images_strips(
        &self,
        st: &Strips,
        phase: &[f32],
        ws: &mut OdwfsWorkspace,
        out: [&mut [f32]; 4],
    ) {
        kernels::dispatched! {
            /// The glue loops between the transforms, compiled for the best vector ISA (the
            /// same operations in the same order on each: bit-identical).
            fn body(
                o: &Odwfs,
                st: &Strips,
                phase: &[f32],
                ws: &mut OdwfsWorkspace,
                out: [&mut [f32]; 4],
            ) {
                o.images_strips_body(st, phase, ws, out)
            }
        }
        body(self, st, phase, ws, out)
    }

    #[inline(always)]
    fn images_strips_body(
        &self,
        st: &Strips,
        phase: &[f32],
        ws: &mut OdwfsWorkspace,
        out: [&mut [f32]; 4],
    ) {
        let (n, p, m, q, no) = (self.n, self.p, self.m, self.q_out, self.n_out);
        let [xp, xm, yp, ym] = out;
        let nb = st.nb;
        let qb = q / LANES;
        self.row_transforms_strips(st, phase, ws);
        let nr = st.nr;
        // Rows below `half` are gathered; the rest is zero padding (not read when `P >= 2n`).
        let half = if st.prune_p.upper_zero { p / 2 } else { p };
        if nb < qb {
            ws.rowy.fill(Complex32::default());
        }
        for b in 0..nb {
            let cols = &ws.cols[b * nr..(b + 1) * nr];
            if nr == half {
                // Every row, in order, and nothing else: the transform reads them in place.
                st.col_p.transform(Some(cols), &mut ws.strip_p, st.prune_p);
            } else {
                for (y, dst) in ws.strip_p[..half].iter_mut().enumerate() {
                    let ri = if y < n { st.row_of[y] } else { u32::MAX };
                    *dst = if ri == u32::MAX {
                        Row::default()
                    } else {
                        cols[ri as usize]
                    };
                }
                st.col_p.transform(None, &mut ws.strip_p, st.prune_p);
            }
            // The focal rows v of this strip, with their twiddles, folded at once for both
            // beams: modulo Q along v (x beam, this strip's lanes u) into `strip_q`, and
            // modulo Q along u (y beam: lanes u land in chunk `b mod Q/LANES` of row v) into
            // `rowy`.
            let wl = st.w_lane[b];
            let (kb, first) = (b % qb, b < qb);
            if m < q {
                ws.strip_q.fill(Row::default());
            }
            for v in 0..m {
                let x = row_mul(row_mul_scalar(ws.strip_p[st.col_p.slot(v)], self.w[v]), wl);
                let k = v % q;
                ws.strip_q[k] = if v < q { x } else { row_add(ws.strip_q[k], x) };
                let dst = &mut ws.rowy[v * q + kb * LANES..v * q + (kb + 1) * LANES];
                if first {
                    store_row(x, dst);
                } else {
                    add_row(x, dst);
                }
            }
            // The on-axis sample (u = v = (M - 1)/2; the twiddles have unit modulus).
            let c = (m - 1) / 2;
            if b == c / LANES {
                let r = ws.strip_p[st.col_p.slot(c)];
                let l = c % LANES;
                ws.on_axis = abs2_f64(Complex32::new(r.re[l], r.im[l]));
            }
            // x beam, v transform: keep the n_out rows Y.
            st.col_q.transform(None, &mut ws.strip_q, st.prune_q);
            for (yo, dst) in ws.gx[b * no..(b + 1) * no].iter_mut().enumerate() {
                *dst = ws.strip_q[st.col_q.slot(yo)];
            }
        }
        // x beam, u transform with the filters, one row per (Y, filter).
        for yo in 0..no {
            for (f, t) in st.t_pad.iter().enumerate() {
                let dst = &mut ws.rowq[(2 * yo + f) * q..(2 * yo + f + 1) * q];
                for kb in 0..qb {
                    let mut acc = Row::default();
                    let mut b = kb;
                    while b < nb {
                        let tl: &[f32; LANES] =
                            t[b * LANES..(b + 1) * LANES].try_into().expect("lanes");
                        acc = row_add(acc, row_scale(ws.gx[b * no + yo], tl));
                        b += qb;
                    }
                    store_row(acc, &mut dst[kb * LANES..(kb + 1) * LANES]);
                }
            }
        }
        self.ifft_q
            .process_with_scratch(&mut ws.rowq[..2 * no * q], &mut ws.scratch);
        for yo in 0..no {
            for (f, img) in [&mut *xp, &mut *xm].into_iter().enumerate() {
                let src = &ws.rowq[(2 * yo + f) * q..(2 * yo + f) * q + no];
                kernels::abs2_scaled(src, self.scale_out, &mut img[yo * no..(yo + 1) * no]);
            }
        }
        // y beam, u transform (box only) of the folded rows v; keep the n_out columns X.
        self.ifft_q
            .process_with_scratch(&mut ws.rowy, &mut ws.scratch);
        // y beam, v transform with the filters, per strip of output columns X.
        for xb in 0..no / LANES {
            for (f, img) in [&mut *yp, &mut *ym].into_iter().enumerate() {
                let t = &st.t_pad[f];
                for (k, dst) in ws.strip_q.iter_mut().enumerate() {
                    let mut acc = Row::default();
                    let mut v = k;
                    while v < m {
                        let base = v * q + xb * LANES;
                        let h = load_row(&ws.rowy[base..base + LANES]);
                        acc = row_add(acc, row_scale(h, &[t[v]; LANES]));
                        v += q;
                    }
                    *dst = acc;
                }
                st.col_q.transform(None, &mut ws.strip_q, st.prune_q);
                for yo in 0..no {
                    let r = &ws.strip_q[st.col_q.slot(yo)];
                    let o = &mut img[yo * no + xb * LANES..yo * no + (xb + 1) * LANES];
                    for l in 0..LANES {
                        o[l] = (r.re[l] * r.re[l] + r.im[l] * r.im[l]) * self.scale_out;
                    }
                }
            }
        }
    }

    /// On-axis Strehl ratio `|sum A exp(i phi)|^2 / |sum A|^2` of the phase of the last
    /// [`Odwfs::pupil_images`] call on `ws` (the on-axis focal sample, which the sensor computes
    /// anyway: `M` is odd). Agrees with [`crate::strehl::PupilMetrics::strehl`] to float
    /// rounding of the transforms (tested).
    pub fn last_strehl(&self, ws: &OdwfsWorkspace) -> f64 {
        ws.on_axis * self.inv_sum_amp2
    }

    /// Focal-plane intensity on the filter square (`M x M`, `[v][u]`), as fractions of the
    /// input light per focal pixel (before the filters and the beam split).
    pub fn focal_intensity(&self, phase: &[f32], ws: &mut OdwfsWorkspace) -> Result<Vec<f32>> {
        self.check_phase(phase)?;
        if !kernels::all_within(phase, MAX_PHASE_RAD) {
            return Err(phase_range_error(phase));
        }
        // Diagnostics only: the strip path's workspace lacks the general path's buffers, so
        // allocate them here (this function allocates anyway).
        let mut tmp;
        let ws = if self.strips.is_some() {
            tmp = self.alloc_workspace(true);
            &mut tmp
        } else {
            ws
        };
        self.focal(phase, ws);
        let mut out = vec![0f32; self.m * self.m];
        kernels::abs2_scaled(&ws.f, self.scale_focal, &mut out);
        Ok(out)
    }
}

/// The row transforms on strips of `LANES` pupil rows ([`RowStrips`]), portable version: per
/// strip, `amp exp(i (phase + tw[x] + tw[y]))` with the rows as lanes (`exp(i 0)` where the
/// amplitude is 0; zero outside the strip's span), the strip FFT of length `P` (upper half zero), and the first `nb` blocks of
/// `LANES` bins transposed into `ws.cols[b][y]` (lanes = bins). The AVX-512 version computes the
/// same operations in the same order (bit-identical).
fn row_strips_portable(
    o: &Odwfs,
    st: &Strips,
    rows: &RowStrips,
    phase: &[f32],
    ws: &mut OdwfsWorkspace,
) {
    let (n, p) = (o.n, o.p);
    for ys in 0..n / LANES {
        let y0 = ys * LANES;
        let strip = &mut ws.strip_p;
        let (lo, hi) = rows.span[ys];
        strip[..lo].fill(Row::default());
        strip[hi..p / 2].fill(Row::default());
        for (x, dst) in strip.iter_mut().enumerate().take(hi).skip(lo) {
            let a = &rows.amp_t[ys * n + x];
            for l in 0..LANES {
                let v = if a[l] != 0.0 {
                    phase[(y0 + l) * n + x]
                } else {
                    0.0
                };
                let (sn, cs) = kernels::sincos(v + o.tw[x] + rows.tw_y[ys][l]);
                dst.re[l] = a[l] * cs;
                dst.im[l] = a[l] * sn;
            }
        }
        st.col_p.transform(None, strip, st.prune_rows);
        for b in 0..st.nb {
            for k in 0..LANES {
                let r = strip[st.col_p.slot(b * LANES + k)];
                for l in 0..LANES {
                    let d = &mut ws.cols[b * n + y0 + l];
                    d.re[k] = r.re[l];
                    d.im[k] = r.im[l];
                }
            }
        }
    }
}

/// [`row_strips_portable`] with AVX2 + FMA: the phase is read in 16 x 8 blocks and transposed
/// in registers (two 8 x 8 transposes), `exp(i .)` by [`kernels::sincos_avx2`] on the two
/// halves of each strip row, the bins transposed back in 8 x 8 blocks. The same operations in
/// the same order as the portable code (bit-identical).
///
/// # Safety
/// The CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn row_strips_avx2(
    o: &Odwfs,
    st: &Strips,
    rows: &RowStrips,
    phase: &[f32],
    ws: &mut OdwfsWorkspace,
) {
    use std::arch::x86_64::*;
    const _: () = assert!(LANES == 16);
    let (n, p) = (o.n, o.p);
    assert!(phase.len() == n * n && ws.cols.len() >= st.nb * n && ws.strip_p.len() == p);
    for ys in 0..n / LANES {
        let y0 = ys * LANES;
        let strip = &mut ws.strip_p;
        let (lo, hi) = rows.span[ys];
        strip[..lo].fill(Row::default());
        strip[hi..p / 2].fill(Row::default());
        // SAFETY: `tw_y[ys]` holds 16 values.
        let twy = unsafe {
            [
                _mm256_loadu_ps(rows.tw_y[ys].as_ptr()),
                _mm256_loadu_ps(rows.tw_y[ys].as_ptr().add(8)),
            ]
        };
        for x0 in (lo..hi).step_by(8) {
            // Rows y0 .. y0 + 8 and y0 + 8 .. y0 + 16 of columns x0 .. x0 + 8.
            // SAFETY: rows y0 .. y0 + 16 < n, columns x0 .. x0 + 8 <= n of `phase`
            // (length n * n, checked above; the spans are multiples of 16).
            let mut v: [[__m256; 8]; 2] = std::array::from_fn(|h| {
                std::array::from_fn(|l| unsafe {
                    _mm256_loadu_ps(phase.as_ptr().add((y0 + 8 * h + l) * n + x0))
                })
            });
            kernels::transpose8(&mut v[0]);
            kernels::transpose8(&mut v[1]);
            for k in 0..8 {
                let x = x0 + k;
                let twx = _mm256_set1_ps(o.tw[x]);
                let dst = (&mut strip[x]) as *mut Row as *mut f32;
                for h in 0..2 {
                    // SAFETY: `amp_t[ys * n + x]` holds 16 values; `strip[x]` is a 64-byte
                    // aligned Row of 32 floats.
                    unsafe {
                        let a = _mm256_loadu_ps(rows.amp_t[ys * n + x].as_ptr().add(8 * h));
                        let on = _mm256_cmp_ps::<_CMP_NEQ_OQ>(a, _mm256_setzero_ps());
                        let ph = _mm256_and_ps(on, v[h][k]);
                        let arg = _mm256_add_ps(_mm256_add_ps(ph, twx), twy[h]);
                        let (sn, cs) = kernels::sincos_avx2(arg);
                        _mm256_store_ps(dst.add(8 * h), _mm256_mul_ps(a, cs));
                        _mm256_store_ps(dst.add(LANES + 8 * h), _mm256_mul_ps(a, sn));
                    }
                }
            }
        }
        st.col_p.transform(None, strip, st.prune_rows);
        for b in 0..st.nb {
            for part in [0, LANES] {
                for kh in 0..2 {
                    for lh in 0..2 {
                        // SAFETY: rows `slot(b * 16 + k) < p` of the strip, Rows of 32
                        // aligned floats.
                        let mut t: [__m256; 8] = std::array::from_fn(|i| unsafe {
                            let r = &strip[st.col_p.slot(b * LANES + 8 * kh + i)] as *const Row
                                as *const f32;
                            _mm256_load_ps(r.add(part + 8 * lh))
                        });
                        kernels::transpose8(&mut t);
                        for (j, tj) in t.iter().enumerate() {
                            let d = (&mut ws.cols[b * n + y0 + 8 * lh + j]) as *mut Row as *mut f32;
                            // SAFETY: an aligned Row of 32 floats.
                            unsafe { _mm256_store_ps(d.add(part + 8 * kh), *tj) };
                        }
                    }
                }
            }
        }
    }
}

/// `r[c]` <- column `c` of the 16 x 16 matrix whose rows are `r` (unpack, shuffle within
/// 128-bit lanes, then two rounds of 128-bit lane shuffles).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
fn transpose16(r: &mut [std::arch::x86_64::__m512; 16]) {
    use std::arch::x86_64::*;
    let mut t = [_mm512_setzero_ps(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    // r[4 i + j], 128-bit lane L: column 4 L + j of rows 4 i .. 4 i + 3.
    for i in 0..4 {
        r[4 * i] = _mm512_shuffle_ps::<0x44>(t[4 * i], t[4 * i + 2]);
        r[4 * i + 1] = _mm512_shuffle_ps::<0xEE>(t[4 * i], t[4 * i + 2]);
        r[4 * i + 2] = _mm512_shuffle_ps::<0x44>(t[4 * i + 1], t[4 * i + 3]);
        r[4 * i + 3] = _mm512_shuffle_ps::<0xEE>(t[4 * i + 1], t[4 * i + 3]);
    }
    for i in 0..2 {
        for j in 0..4 {
            t[8 * i + j] = _mm512_shuffle_f32x4::<0x88>(r[8 * i + j], r[8 * i + 4 + j]);
            t[8 * i + 4 + j] = _mm512_shuffle_f32x4::<0xDD>(r[8 * i + j], r[8 * i + 4 + j]);
        }
    }
    for j in 0..8 {
        r[j] = _mm512_shuffle_f32x4::<0x88>(t[j], t[8 + j]);
        r[8 + j] = _mm512_shuffle_f32x4::<0xDD>(t[j], t[8 + j]);
    }
}

/// [`row_strips_portable`] with AVX-512: the phase is read in 16 x 16 blocks and transposed in
/// registers, `exp(i .)` by [`kernels::sincos_avx512`], the bins transposed back in registers.
///
/// # Safety
/// The CPU supports AVX-512F, AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn row_strips_avx512(
    o: &Odwfs,
    st: &Strips,
    rows: &RowStrips,
    phase: &[f32],
    ws: &mut OdwfsWorkspace,
) {
    use std::arch::x86_64::*;
    const _: () = assert!(LANES == 16);
    let (n, p) = (o.n, o.p);
    assert!(phase.len() == n * n && ws.cols.len() >= st.nb * n && ws.strip_p.len() == p);
    for ys in 0..n / LANES {
        let y0 = ys * LANES;
        let strip = &mut ws.strip_p;
        let (lo, hi) = rows.span[ys];
        strip[..lo].fill(Row::default());
        strip[hi..p / 2].fill(Row::default());
        // SAFETY: `tw_y[ys]` holds 16 values.
        let twy = unsafe { _mm512_loadu_ps(rows.tw_y[ys].as_ptr()) };
        for x0 in (lo..hi).step_by(LANES) {
            // SAFETY: rows y0 .. y0 + 16 < n, columns x0 .. x0 + 16 <= n of `phase`
            // (length n * n, checked above).
            let mut v: [__m512; 16] = std::array::from_fn(|l| unsafe {
                _mm512_loadu_ps(phase.as_ptr().add((y0 + l) * n + x0))
            });
            transpose16(&mut v);
            for (k, vk) in v.iter().enumerate() {
                let x = x0 + k;
                // SAFETY: `amp_t[ys * n + x]` holds 16 values; `strip[x]` is a 64-byte
                // aligned Row of 32 floats.
                unsafe {
                    let a = _mm512_loadu_ps(rows.amp_t[ys * n + x].as_ptr());
                    let on = _mm512_cmp_ps_mask::<_CMP_NEQ_OQ>(a, _mm512_setzero_ps());
                    let ph = _mm512_maskz_mov_ps(on, *vk);
                    let arg = _mm512_add_ps(_mm512_add_ps(ph, _mm512_set1_ps(o.tw[x])), twy);
                    let (sn, cs) = kernels::sincos_avx512(arg);
                    let dst = (&mut strip[x]) as *mut Row as *mut f32;
                    _mm512_store_ps(dst, _mm512_mul_ps(a, cs));
                    _mm512_store_ps(dst.add(LANES), _mm512_mul_ps(a, sn));
                }
            }
        }
        st.col_p.transform(None, strip, st.prune_rows);
        for b in 0..st.nb {
            // SAFETY: rows `slot(b * 16 + k) < p` of the strip, Rows of 32 aligned floats.
            let load = |k: usize, off: usize| unsafe {
                let r = &strip[st.col_p.slot(b * LANES + k)] as *const Row as *const f32;
                _mm512_load_ps(r.add(off))
            };
            let mut re: [__m512; 16] = std::array::from_fn(|k| load(k, 0));
            let mut im: [__m512; 16] = std::array::from_fn(|k| load(k, LANES));
            transpose16(&mut re);
            transpose16(&mut im);
            for l in 0..LANES {
                let d = (&mut ws.cols[b * n + y0 + l]) as *mut Row as *mut f32;
                // SAFETY: an aligned Row of 32 floats.
                unsafe {
                    _mm512_store_ps(d, re[l]);
                    _mm512_store_ps(d.add(LANES), im[l]);
                }
            }
        }
    }
}

/// `|z|^2` in double precision.
#[inline(always)]
fn abs2_f64(z: Complex32) -> f64 {
    let (re, im) = (z.re as f64, z.im as f64);
    re * re + im * im
}

/// `LANES` interleaved complex values (fewer: the rest zero) as a split [`Row`].
#[inline(always)]
fn load_row(src: &[Complex32]) -> Row {
    let mut r = Row::default();
    if let Ok(full) = <&[Complex32; LANES]>::try_from(src) {
        for l in 0..LANES {
            r.re[l] = full[l].re;
            r.im[l] = full[l].im;
        }
    } else {
        for (l, v) in src.iter().take(LANES).enumerate() {
            r.re[l] = v.re;
            r.im[l] = v.im;
        }
    }
    r
}

/// A [`Row`] as `LANES` interleaved complex values.
#[inline(always)]
fn store_row(r: Row, dst: &mut [Complex32]) {
    for (l, d) in dst.iter_mut().take(LANES).enumerate() {
        *d = Complex32::new(r.re[l], r.im[l]);
    }
}

/// `dst += r` for `LANES` interleaved complex values.
#[inline(always)]
fn add_row(r: Row, dst: &mut [Complex32]) {
    for (l, d) in dst.iter_mut().take(LANES).enumerate() {
        d.re += r.re[l];
        d.im += r.im[l];
    }
}

#[inline(always)]
fn row_add(a: Row, b: Row) -> Row {
    let mut z = a;
    for l in 0..LANES {
        z.re[l] += b.re[l];
        z.im[l] += b.im[l];
    }
    z
}

/// Lane-wise complex product.
#[inline(always)]
fn row_mul(a: Row, b: Row) -> Row {
    let mut z = Row::default();
    for l in 0..LANES {
        z.re[l] = a.re[l] * b.re[l] - a.im[l] * b.im[l];
        z.im[l] = a.re[l] * b.im[l] + a.im[l] * b.re[l];
    }
    z
}

/// Every lane times the complex `w`.
#[inline(always)]
fn row_mul_scalar(a: Row, w: Complex32) -> Row {
    let mut z = Row::default();
    for l in 0..LANES {
        z.re[l] = a.re[l] * w.re - a.im[l] * w.im;
        z.im[l] = a.re[l] * w.im + a.im[l] * w.re;
    }
    z
}

/// Lane-wise real scaling.
#[inline(always)]
fn row_scale(a: Row, t: &[f32; LANES]) -> Row {
    let mut z = a;
    for l in 0..LANES {
        z.re[l] *= t[l];
        z.im[l] *= t[l];
    }
    z
}

/// `dst[j * dst_stride + rows[i]] = src[i * src_stride + j]` for `j < m`: the first `m` columns of
/// the rows of `src`, written as columns `rows[i]` of `dst`. Tiled for the caches.
fn transpose_rows(
    src: &[Complex32],
    src_stride: usize,
    rows: &[usize],
    m: usize,
    dst: &mut [Complex32],
    dst_stride: usize,
) {
    const T: usize = 8;
    for i0 in (0..rows.len()).step_by(T) {
        let i1 = (i0 + T).min(rows.len());
        for j0 in (0..m).step_by(T) {
            let j1 = (j0 + T).min(m);
            for i in i0..i1 {
                let y = rows[i];
                let s = &src[i * src_stride + j0..i * src_stride + j1];
                for (dj, v) in s.iter().enumerate() {
                    dst[(j0 + dj) * dst_stride + y] = *v;
                }
            }
        }
    }
}

/// `dst[c][r] = src[r][c]` for an `m x m` row-major matrix. Tiled for the caches.
fn transpose_square(src: &[Complex32], dst: &mut [Complex32], m: usize) {
    const T: usize = 8;
    for r0 in (0..m).step_by(T) {
        let r1 = (r0 + T).min(m);
        for c0 in (0..m).step_by(T) {
            let c1 = (c0 + T).min(m);
            for r in r0..r1 {
                let s = &src[r * m + c0..r * m + c1];
                for (dc, v) in s.iter().enumerate() {
                    dst[(c0 + dc) * m + r] = *v;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;

    fn small_cfg() -> SimConfig {
        SimConfig {
            pupil_pixels: 32,
            output_pixels: 16,
            filter_halfwidth_lod: 8.0,
            actuators_across: 8,
            ..SimConfig::default()
        }
    }

    fn aperture(cfg: &SimConfig) -> Vec<f32> {
        Grid::new(cfg.pupil_pixels, cfg.diameter_m)
            .circular_mask(cfg.diameter_m)
            .iter()
            .map(|&b| b as u8 as f32)
            .collect()
    }

    /// Direct (slow, f64) matrix Fourier transforms of the same optics.
    fn direct_images(cfg: &SimConfig, phase: &[f32]) -> Vec<f64> {
        let n = cfg.pupil_pixels;
        let d = cfg.diameter_m;
        let q = cfg.focal_sampling;
        let m = cfg.focal_pixels().unwrap();
        let no = cfg.output_pixels;
        let xs = Grid::new(n, d).coords();
        let xo = Grid::new(no, d).coords();
        let amp = aperture(cfg);
        let npix: f64 = amp.iter().map(|&a| a as f64).sum();
        let us: Vec<f64> = focal_coords_lod(m, q).iter().map(|u| u / d).collect();
        let da = (d / n as f64).powi(2);
        let du = 1.0 / (q * d);
        let a0 = 1.0 / (npix * da).sqrt();
        // Focal field F[v][u].
        let mut f = vec![(0f64, 0f64); m * m];
        for (iv, v) in us.iter().enumerate() {
            for (iu, u) in us.iter().enumerate() {
                let mut acc = (0.0, 0.0);
                for (iy, y) in xs.iter().enumerate() {
                    for (ix, x) in xs.iter().enumerate() {
                        let a = amp[iy * n + ix] as f64;
                        if a == 0.0 {
                            continue;
                        }
                        let ph = phase[iy * n + ix] as f64 - TAU * (u * x + v * y);
                        acc.0 += a * ph.cos();
                        acc.1 += a * ph.sin();
                    }
                }
                f[iv * m + iu] = (acc.0 * da * a0, acc.1 * da * a0);
            }
        }
        let coords = focal_coords_lod(m, q);
        let mut out = vec![0f64; 4 * no * no];
        for img in 0..4 {
            for (iy, y) in xo.iter().enumerate() {
                for (ix, x) in xo.iter().enumerate() {
                    let mut acc = (0.0, 0.0);
                    for iv in 0..m {
                        for iu in 0..m {
                            let (tp_u, tm_u) =
                                filter_amplitudes(coords[iu] / cfg.filter_halfwidth_lod, cfg.beta);
                            let (tp_v, tm_v) =
                                filter_amplitudes(coords[iv] / cfg.filter_halfwidth_lod, cfg.beta);
                            let t = [tp_u, tm_u, tp_v, tm_v][img];
                            let (re, im) = f[iv * m + iu];
                            let ph = TAU * (us[iu] * x + us[iv] * y);
                            let (s, c) = ph.sin_cos();
                            acc.0 += t * (re * c - im * s);
                            acc.1 += t * (re * s + im * c);
                        }
                    }
                    let e2 = (acc.0 * acc.0 + acc.1 * acc.1) * du.powi(4);
                    out[img * no * no + iy * no + ix] = e2 * (d / no as f64).powi(2);
                }
            }
        }
        out
    }

    #[test]
    fn strip_path_equals_general_path() {
        for cfg in [
            small_cfg(),
            SimConfig::default(),
            SimConfig {
                pupil_pixels: 64,
                output_pixels: 16,
                filter_halfwidth_lod: 12.0,
                focal_sampling: 4.0,
                actuators_across: 8,
                ..SimConfig::default()
            },
        ] {
            let amp = aperture(&cfg);
            let fast = Odwfs::new(&cfg, amp.clone()).unwrap();
            assert!(fast.uses_strips());
            let slow = Odwfs::new(&cfg, amp).unwrap().general_path();
            assert!(!slow.uses_strips());
            let n = cfg.pupil_pixels;
            let phase: Vec<f32> = (0..n * n)
                .map(|i| ((i % n) as f32 * 0.09).sin() * 1.7 + ((i / n) as f32 * 0.05).cos())
                .collect();
            let no2 = cfg.output_pixels.pow(2);
            let (mut a, mut b) = (vec![0f32; 4 * no2], vec![0f32; 4 * no2]);
            fast.pupil_images(&phase, &mut fast.workspace(), &mut a)
                .unwrap();
            slow.pupil_images(&phase, &mut slow.workspace(), &mut b)
                .unwrap();
            let peak = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            let worst = a
                .iter()
                .zip(&b)
                .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(peak > 0.0);
            assert!(
                worst <= 2e-5 * peak,
                "n {n}: worst {worst:e} of peak {peak:e}"
            );
        }
    }

    /// Paper size, strip path against the general path, interleaved (medians, us):
    /// `cargo test -p nlwfs-core --release odwfs_paths_timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn odwfs_paths_timing() {
        let cfg = SimConfig::default();
        let amp = aperture(&cfg);
        let fast = Odwfs::new(&cfg, amp.clone()).unwrap();
        let slow = Odwfs::new(&cfg, amp).unwrap().general_path();
        let n = cfg.pupil_pixels;
        let phase: Vec<f32> = (0..n * n)
            .map(|i| ((i * 7919) % 1000) as f32 * 1e-3)
            .collect();
        let mut out = vec![0f32; 4 * cfg.output_pixels.pow(2)];
        let (mut wf, mut wsl) = (fast.workspace(), slow.workspace());
        let (mut tf, mut ts) = (Vec::new(), Vec::new());
        for _ in 0..1500 {
            let t = std::time::Instant::now();
            fast.pupil_images(&phase, &mut wf, &mut out).unwrap();
            tf.push(t.elapsed().as_secs_f64() * 1e6);
            let t = std::time::Instant::now();
            slow.pupil_images(&phase, &mut wsl, &mut out).unwrap();
            ts.push(t.elapsed().as_secs_f64() * 1e6);
        }
        tf.sort_by(f64::total_cmp);
        ts.sort_by(f64::total_cmp);
        println!(
            "strip path {:.1} us, general path {:.1} us (medians)",
            tf[tf.len() / 2],
            ts[ts.len() / 2]
        );
    }

    #[test]
    fn filters_sum_to_half() {
        for &beta in &[0.0, 1.0 / 3.0, 1.0] {
            for i in 0..41 {
                let x = -0.999 + i as f64 * 0.04995;
                let (a, b) = filter_amplitudes(x, beta);
                assert!((a * a + b * b - 0.5).abs() < 1e-12);
            }
        }
        // beta = 1 is a knife edge, beta = 0 a linear ramp of the rotation angle.
        assert!(filter_amplitudes(-0.5, 1.0).0.abs() < 1e-12);
        assert!((filter_amplitudes(0.5, 1.0).0 - 0.5f64.sqrt()).abs() < 1e-12);
        assert!((filter_amplitudes(0.0, 0.0).0 - (PI / 4.0).sin() / 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(filter_amplitudes(1.0, 0.3), (0.0, 0.0));
    }

    #[test]
    fn matches_direct_fourier_transforms() {
        for &beta in &[0.0, 1.0 / 3.0, 1.0] {
            let cfg = SimConfig {
                beta,
                ..small_cfg()
            };
            let n = cfg.pupil_pixels;
            let phase: Vec<f32> = (0..n * n)
                .map(|k| {
                    let (y, x) = ((k / n) as f32, (k % n) as f32);
                    0.8 * (0.31 * x + 0.17 * y).sin() + 0.5 * (0.07 * x * y / 8.0).cos() + 0.02 * x
                })
                .collect();
            let wfs = Odwfs::new(&cfg, aperture(&cfg)).unwrap();
            let mut ws = wfs.workspace();
            let no = cfg.output_pixels;
            let mut fast = vec![0f32; 4 * no * no];
            wfs.pupil_images(&phase, &mut ws, &mut fast).unwrap();
            let slow = direct_images(&cfg, &phase);
            let peak = slow.iter().cloned().fold(0.0, f64::max);
            let err = fast
                .iter()
                .zip(&slow)
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max);
            assert!(
                err < 1e-5 * peak,
                "beta {beta}: max err {err} vs peak {peak}"
            );
        }
    }

    #[test]
    fn focal_energy_is_conserved() {
        // hw q = P/2: the focal square is the whole period of the pupil sampling but for its
        // Nyquist row and column, so Parseval holds up to the (tiny) light there.
        let cfg = SimConfig {
            pupil_pixels: 64,
            output_pixels: 16,
            filter_halfwidth_lod: 32.0,
            actuators_across: 8,
            ..SimConfig::default()
        };
        let wfs = Odwfs::new(&cfg, aperture(&cfg)).unwrap();
        assert_eq!(wfs.focal_pixels(), 127);
        let mut ws = wfs.workspace();
        let n = 64;
        let phase: Vec<f32> = (0..n * n)
            .map(|k| {
                let (y, x) = ((k / n) as f32, (k % n) as f32);
                1.5 * (0.2 * x).sin() * (0.13 * y).cos() + 0.01 * x * y / 8.0
            })
            .collect();
        let fi = wfs.focal_intensity(&phase, &mut ws).unwrap();
        let total: f64 = fi.iter().map(|&v| v as f64).sum();
        assert!(total > 0.999 && total < 1.0 + 1e-5, "focal power {total}");
    }

    #[test]
    fn pupil_images_hold_all_the_light() {
        let cfg = SimConfig::default();
        let amp = aperture(&cfg);
        let wfs = Odwfs::new(&cfg, amp).unwrap();
        let mut ws = wfs.workspace();
        let phase = vec![0f32; 256 * 256];
        let fi = wfs.focal_intensity(&phase, &mut ws).unwrap();
        let focal: f64 = fi.iter().map(|&v| v as f64).sum();
        // Airy pattern: ~0.3 % of the light falls outside +-50 lambda/D.
        assert!(focal > 0.995 && focal < 1.0, "focal {focal}");
        let mut img = vec![0f32; 4 * 64 * 64];
        wfs.pupil_images(&phase, &mut ws, &mut img).unwrap();
        let sums: Vec<f64> = img
            .chunks(64 * 64)
            .map(|c| c.iter().map(|&v| v as f64).sum())
            .collect();
        let total: f64 = sums.iter().sum();
        // The pupil images are sampled on D x D only: the light diffracted beyond the pupil
        // rim by the filter edges (a few per cent) is not counted.
        assert!(
            total > 0.95 && total < focal,
            "pupil total {total} vs focal {focal}"
        );
        assert!((sums[0] + sums[1] - 0.5 * total).abs() < 1e-3 * total);
        // Flat wavefront: x+ and x- are mirror images of y+ and y- (transposed).
        let peak = img.iter().cloned().fold(0f32, f32::max);
        for r in 0..64 {
            for c in 0..64 {
                let a = img[r * 64 + c];
                let b = img[2 * 4096 + c * 64 + r];
                assert!((a - b).abs() < 1e-5 * peak, "{a} {b}");
            }
        }
    }

    #[test]
    fn on_axis_sample_is_the_strehl_ratio() {
        // The sensor's on-axis focal sample against the direct f64 sum of PupilMetrics, on both
        // paths, at paper size and on a small grid, flat and aberrated (Strehl 1 down to ~0.05).
        use crate::strehl::PupilMetrics;
        for cfg in [SimConfig::default(), small_cfg()] {
            let n = cfg.pupil_pixels;
            let amp = aperture(&cfg);
            let metrics = PupilMetrics::new(&amp);
            let strip = Odwfs::new(&cfg, amp.clone()).unwrap();
            let general = Odwfs::new(&cfg, amp).unwrap().general_path();
            let no = cfg.output_pixels;
            let mut img = vec![0f32; 4 * no * no];
            for (k, rms) in [0.0f32, 0.3, 1.0, 1.7].into_iter().enumerate() {
                let phase: Vec<f32> = (0..n * n)
                    .map(|i| {
                        let (y, x) = ((i / n) as f32, (i % n) as f32);
                        rms * ((0.37 * x + 0.11 * y + k as f32).sin()
                            + (0.05 * x * y / n as f32).cos()
                            + 0.2 * x / n as f32)
                    })
                    .collect();
                let direct = metrics.strehl(&phase);
                for wfs in [&strip, &general] {
                    let mut ws = wfs.workspace();
                    wfs.pupil_images(&phase, &mut ws, &mut img).unwrap();
                    let s = wfs.last_strehl(&ws);
                    assert!(
                        (s - direct).abs() <= 2e-6 * direct.max(1e-3),
                        "n {n} rms {rms} strips {}: {s} vs {direct}",
                        wfs.uses_strips()
                    );
                }
                if rms == 0.0 {
                    assert!((direct - 1.0).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn row_strip_kernels_are_bit_identical() {
        // The AVX-512 row stage (register transposes, vector sincos) against the portable one,
        // on a phase with values outside the pupil that must not matter (huge, but finite).
        let cfg = SimConfig::default();
        let n = cfg.pupil_pixels;
        let amp = aperture(&cfg);
        let wfs = Odwfs::new(&cfg, amp.clone()).unwrap();
        let st = wfs.strips.as_ref().unwrap();
        let rows = st.rows.as_ref().expect("row strips at paper size");
        let phase: Vec<f32> = (0..n * n)
            .map(|i| {
                if amp[i] == 0.0 {
                    3e37
                } else {
                    ((i * 7919 % 10007) as f32 / 10007.0 - 0.5) * 20.0
                }
            })
            .collect();
        let mut a = wfs.workspace();
        row_strips_portable(&wfs, st, rows, &phase, &mut a);
        assert!(a
            .cols
            .iter()
            .all(|r| r.re.iter().chain(&r.im).all(|v| v.is_finite())));
        let same = |b: &OdwfsWorkspace| {
            for (x, y) in a.cols.iter().zip(&b.cols) {
                for l in 0..LANES {
                    assert_eq!(x.re[l].to_bits(), y.re[l].to_bits());
                    assert_eq!(x.im[l].to_bits(), y.im[l].to_bits());
                }
            }
        };
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::avx2() {
            let mut b = wfs.workspace();
            // SAFETY: AVX2 and FMA are available (checked just above).
            unsafe { row_strips_avx2(&wfs, st, rows, &phase, &mut b) };
            same(&b);
        }
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::avx512() {
            let mut b = wfs.workspace();
            // SAFETY: AVX-512F, AVX2 and FMA are available (checked just above).
            unsafe { row_strips_avx512(&wfs, st, rows, &phase, &mut b) };
            same(&b);
        }
    }

    #[test]
    fn bad_phase_shape_is_an_error() {
        let cfg = small_cfg();
        let wfs = Odwfs::new(&cfg, aperture(&cfg)).unwrap();
        let mut ws = wfs.workspace();
        let mut out = vec![0f32; 4 * 16 * 16];
        assert!(wfs.pupil_images(&[0.0; 10], &mut ws, &mut out).is_err());
        let mut ph = vec![0f32; 32 * 32];
        ph[5] = f32::NAN;
        assert!(wfs.pupil_images(&ph, &mut ws, &mut out).is_err());
    }
}
