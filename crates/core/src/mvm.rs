//! Linear matrix-vector-multiply (MVM) reconstructor: push-pull interaction matrix, Tikhonov
//! regularised inverse with an alpha sweep from one factorisation, a fast real-time applier and
//! safetensors persistence.
//!
//! # Shapes and units
//! - Coefficients `c` (length `n_act`): radians of phase (at the sensing wavelength) per unit
//!   influence function, i.e. the DM command vector.
//! - Measurements `s` (length `n_meas`): dimensionless normalised differences of the valid
//!   pupil pixels, x map first, then y map.
//! - Interaction matrix `A` (`n_meas x n_act`, per radian): `s ~= A c`, column `i` is the
//!   push-pull response `(s(+p e_i) - s(-p e_i)) / (2 p)`.
//! - Reconstructor `R(alpha) = (A^T A + alpha I)^-1 A^T` (`n_act x n_meas`, radians per unit
//!   measurement), `c_hat = R s`. `alpha` has the units of `A^T A` (measurement^2 / rad^2); for
//!   white measurement noise `sigma_n` and i.i.d. coefficients of standard deviation `sigma_c`
//!   the minimum-MSE choice is `alpha = sigma_n^2 / sigma_c^2`.
//!
//! # Factorisation
//! [`Tikhonov`] computes one self-adjoint eigendecomposition `A^T A = V diag(lambda) V^T` (f64)
//! and reuses it for every alpha: `R(alpha) = V diag(1 / (lambda + alpha)) V^T A^T`. The sweep
//! over a validation set (`S`: `n_val x n_meas`, `C`: `n_val x n_act`) computes
//! `Y = S A V` and `Z = C V` once; since `V` is orthogonal the squared coefficient error of
//! sample `v` is `sum_i (Z_vi - Y_vi / (lambda_i + alpha))^2`, so each alpha costs
//! `O(n_val n_act)`.
//!
//! # Real-time path
//! [`FastMvm`] stores `R` in fp32, int16 or int8 (see [`Precision`]) and applies it without
//! heap allocation, with AVX-512 / AVX2 / scalar kernels chosen at run time and an optional
//! persistent worker thread. [`FactoredMvm`] ([`Mvm::factored`]) applies the same `R` as
//! `G^-1 (A^T s)`, `G = A^T A + alpha I`, with the sparse part of `A` in int16 (its far tail in
//! int8, the same integers) and `G^-1` in fp32 (its upper triangle): 4.7 MB per call instead of
//! 11 MB (int16 `R`) at paper size, one thread.
//!
//! Precision budget: `||c_q - c_32|| / ||c_32|| <= 0.1 %` on `s = A c + n`. Measured at paper
//! scale (848 x 6456, gradient-sensor-like `A`, `c ~ N(0, 0.1^2)`, noise 1e-3 .. 1e-2, best
//! alpha; test `mvm_reduced_precision_paper_scale`): int16 per row 1.0e-4 .. 3.6e-4 (meets
//! it); int8 per row 3 % .. 9.7 %, int8 per 32-column block 0.4 % .. 1.4 %, int12 per row
//! 0.2 % .. 0.6 %, bf16 0.09 % .. 0.28 % (all fail). The error of `R s` is set by the
//! relative weight error times the cancellation in `R s`, which is large for the
//! integrating rows of a slope-sensor reconstructor, so about 14 bits per weight are
//! needed: [`Precision::I16`] is the reduced precision that meets the budget.
//! [`Precision::I8`] (exact integer dot products with a 16-bit quantised input, whose own
//! error is negligible) is kept as the fastest, approximate option.

mod applier;
mod calibrate;
mod factored;
mod kernels;
mod symmetric;
mod worker;

pub use crate::cpu::Tier;
pub use applier::{Applier, ApplyKind};
pub use calibrate::{
    calibrate, simulator_interaction_matrix, validation_coefficients, CalibrationOptions,
};
pub use factored::{y_column_major_order, FactoredMvm, FactoredOptions};
pub use kernels::{BlockClaims, FastMvm, FastMvmOptions, Precision};
pub use worker::{MvmHelper, MvmWorker};

use crate::config::SimConfig;
use crate::error::{Error, Result};
use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::HashMap;
use std::path::Path;

/// Default push-pull amplitude of [`interaction_matrix`] (radians).
pub const DEFAULT_PUSH_RAD: f64 = 0.3;
/// Version of the safetensors layout written by [`Mvm::save`].
pub const FORMAT_VERSION: u32 = 1;
/// `"format"` metadata value of files written by [`Mvm::save`].
pub const FORMAT_NAME: &str = "nlwfs-mvm";

/// [`SimConfig`] fields that determine `A` (sensor, DM, telescope) or the noise, hence the
/// best alpha. [`Mvm::load`] refuses a file whose stored config differs from the expected one
/// in any of them; the other fields (turbulence, wind, loop control) do not affect the
/// calibration and are not compared.
pub const CALIBRATION_FIELDS: &[&str] = &[
    "wavelength_m",
    "diameter_m",
    "pupil_pixels",
    "output_pixels",
    "beta",
    "filter_halfwidth_lod",
    "focal_sampling",
    "actuators_across",
    "influence_sigma_pitch",
    "influence_cutoff_pitch",
    "photons",
];

/// Columns per block of [`matmul_det`].
const DET_COLS: usize = 64;

/// `dst = lhs * rhs` with the same bits for any thread count: `dst`'s columns in fixed blocks of
/// [`DET_COLS`], each block a sequential product, the blocks in parallel. (faer's own parallel
/// product splits the work by the thread count, which moves the rounding: a calibration on 1 and
/// 2 threads gave different matrix bytes.)
fn matmul_det(dst: MatMut<'_, f64>, lhs: MatRef<'_, f64>, rhs: MatRef<'_, f64>) {
    dst.par_col_chunks_mut(DET_COLS)
        .zip(rhs.par_col_chunks(DET_COLS))
        .for_each(|(d, r)| matmul(d, Accum::Replace, lhs, r, 1.0, Par::Seq));
}

/// Eigenvalues (ascending) and orthonormal eigenvectors of the symmetric `a` (lower triangle
/// read), sequential so that the bits do not depend on the thread count.
fn symmetric_eigen(a: MatRef<'_, f64>) -> Result<(Diag<f64>, Mat<f64>)> {
    use faer::linalg::evd::{self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors};
    let n = a.nrows();
    let mut u = Mat::<f64>::zeros(n, n);
    let mut s = Diag::<f64>::zeros(n);
    let req = self_adjoint_evd_scratch::<f64>(n, ComputeEigenvectors::Yes, Par::Seq, default());
    self_adjoint_evd(
        a,
        s.as_mut(),
        Some(u.as_mut()),
        Par::Seq,
        MemStack::new(&mut MemBuffer::new(req)),
        default(),
    )
    .map_err(|_| Error::value("a", "the eigendecomposition of A^T A did not converge"))?;
    Ok((s, u))
}

fn default<T: Default>() -> T {
    T::default()
}

/// The default alpha grid: 20 values log-spaced from 1e-5 to 1e5.
pub fn default_alphas() -> Vec<f64> {
    (0..20)
        .map(|i| 10f64.powf(-5.0 + 10.0 * i as f64 / 19.0))
        .collect()
}

/// Copies a row-major f32 buffer (`data[i * ncols + j]`) into an f64 matrix, e.g. a batch of
/// simulated measurements (`n_val x n_meas`) or coefficients (`n_val x n_act`).
pub fn mat_from_row_major(data: &[f32], nrows: usize, ncols: usize) -> Result<Mat<f64>> {
    let len = nrows
        .checked_mul(ncols)
        .ok_or_else(|| Error::value("data", "size overflows"))?;
    if data.len() != len {
        return Err(Error::shape(
            "data",
            format!("{nrows} x {ncols} = {len}"),
            data.len(),
        ));
    }
    Ok(Mat::from_fn(nrows, ncols, |i, j| {
        data[i * ncols + j] as f64
    }))
}

fn check_finite(name: &'static str, m: MatRef<'_, f64>) -> Result<()> {
    for j in 0..m.ncols() {
        if m.col(j).iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite(name));
        }
    }
    Ok(())
}

/// Push-pull interaction matrix `A` (`n_meas x n_act`, per radian), built in parallel.
///
/// `make_measurer` is called once per rayon task (like `map_init`) and returns a measurer
/// `FnMut(coeffs: &[f32] /* n_act, rad */, meas: &mut [f32] /* n_meas */)` that must write
/// the measurements of the given DM coefficients. Column `i` is
/// `(s(+p e_i) - s(-p e_i)) / (2 p)` with `p = push_rad` (see [`DEFAULT_PUSH_RAD`]); the push
/// pull cancels every even-order term of the response.
pub fn interaction_matrix<F, M>(
    n_act: usize,
    n_meas: usize,
    push_rad: f64,
    make_measurer: F,
) -> Result<Mat<f64>>
where
    F: Fn() -> M + Sync,
    M: FnMut(&[f32], &mut [f32]),
{
    if n_act == 0 || n_meas == 0 {
        return Err(Error::shape(
            "interaction matrix",
            "n_act >= 1 and n_meas >= 1",
            format!("{n_act} x {n_meas}"),
        ));
    }
    let p = push_rad as f32;
    if !(push_rad.is_finite() && push_rad > 0.0 && p.is_normal()) {
        return Err(Error::value(
            "push_rad",
            format!("must be a finite number > 0, got {push_rad}"),
        ));
    }
    // The push actually applied (f32), so that the slope is exact for a linear measurer.
    let inv2p = 1.0 / (2.0 * p as f64);
    let cols: Vec<Result<Vec<f64>>> = (0..n_act)
        .into_par_iter()
        .map_init(
            || {
                (
                    make_measurer(),
                    vec![0.0f32; n_act],
                    vec![0.0f32; n_meas],
                    vec![0.0f32; n_meas],
                )
            },
            |(measure, c, sp, sm), i| {
                c[i] = p;
                sp.fill(0.0);
                measure(c, sp);
                c[i] = -p;
                sm.fill(0.0);
                measure(c, sm);
                c[i] = 0.0;
                let col: Vec<f64> = sp
                    .iter()
                    .zip(sm.iter())
                    .map(|(&a, &b)| (a as f64 - b as f64) * inv2p)
                    .collect();
                if col.iter().any(|v| !v.is_finite()) {
                    return Err(Error::value(
                        "measurer",
                        format!("returned a non-finite measurement for actuator {i}"),
                    ));
                }
                Ok(col)
            },
        )
        .collect();
    let mut a = Mat::<f64>::zeros(n_meas, n_act);
    for (j, col) in cols.into_iter().enumerate() {
        let col = col?;
        for (dst, v) in a.col_mut(j).iter_mut().zip(col) {
            *dst = v;
        }
    }
    Ok(a)
}

/// Result of an alpha sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    /// The alphas tried, in the order given.
    pub alphas: Vec<f64>,
    /// Mean squared coefficient error (rad^2, averaged over samples and actuators) per alpha.
    pub mse: Vec<f64>,
    /// Index of the smallest `mse` (the first one on ties).
    pub best: usize,
}

impl Sweep {
    /// The alpha with the smallest validation error.
    pub fn best_alpha(&self) -> f64 {
        self.alphas[self.best]
    }
    /// The smallest validation error (rad^2).
    pub fn best_mse(&self) -> f64 {
        self.mse[self.best]
    }
    /// Whether the best alpha is the smallest or largest one tried (the grid should then be
    /// widened: the optimum may lie outside it).
    pub fn best_is_at_edge(&self) -> bool {
        let (lo, hi) = self
            .alphas
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(l, h), &a| (l.min(a), h.max(a)));
        self.best_alpha() == lo || self.best_alpha() == hi
    }
}

fn check_alpha(alpha: f64) -> Result<()> {
    if alpha.is_finite() && alpha > 0.0 {
        Ok(())
    } else {
        Err(Error::value(
            "alpha",
            format!("must be a finite number > 0, got {alpha}"),
        ))
    }
}

/// One eigendecomposition of `A^T A`, reused for every Tikhonov alpha.
#[derive(Debug)]
pub struct Tikhonov<'a> {
    a: MatRef<'a, f64>,
    /// Eigenvalues of `A^T A`, ascending, clamped at 0.
    lambda: Vec<f64>,
    /// Orthonormal eigenvectors (columns), `n_act x n_act`.
    v: Mat<f64>,
}

impl<'a> Tikhonov<'a> {
    /// Factorises `A^T A` for `A` (`n_meas x n_act`, finite, `n_meas, n_act >= 1`).
    pub fn new(a: MatRef<'a, f64>) -> Result<Self> {
        if a.nrows() == 0 || a.ncols() == 0 {
            return Err(Error::shape(
                "a",
                "n_meas >= 1 and n_act >= 1",
                format!("{} x {}", a.nrows(), a.ncols()),
            ));
        }
        check_finite("a", a)?;
        let n = a.ncols();
        let mut ata = Mat::<f64>::zeros(n, n);
        matmul_det(ata.as_mut(), a.transpose(), a);
        let (s, u) = symmetric_eigen(ata.as_ref())?;
        let lambda: Vec<f64> = s.column_vector().iter().map(|&l| l.max(0.0)).collect();
        if lambda.iter().any(|l| !l.is_finite()) {
            return Err(Error::NonFinite("eigenvalues of A^T A"));
        }
        Ok(Tikhonov { a, lambda, v: u })
    }

    /// Eigenvalues of `A^T A` (ascending; squared singular values of `A`).
    pub fn eigenvalues(&self) -> &[f64] {
        &self.lambda
    }

    /// Eigenvectors of `A^T A` (columns, `n_act x n_act`).
    pub fn eigenvectors(&self) -> MatRef<'_, f64> {
        self.v.as_ref()
    }

    /// `(A^T A + alpha I)^-1 = V diag(1 / (lambda + alpha)) V^T` (`n_act x n_act`).
    pub fn inverse_gram(&self, alpha: f64) -> Result<Mat<f64>> {
        check_alpha(alpha)?;
        let n = self.v.nrows();
        let vs = Mat::from_fn(n, n, |i, k| self.v[(i, k)] / (self.lambda[k] + alpha));
        let mut p = Mat::<f64>::zeros(n, n);
        matmul_det(p.as_mut(), vs.as_ref(), self.v.transpose());
        Ok(p)
    }

    /// `R(alpha)^T = A (A^T A + alpha I)^-1` (`n_meas x n_act`; column `i` is row `i` of `R`).
    pub fn reconstructor_transposed(&self, alpha: f64) -> Result<Mat<f64>> {
        let p = self.inverse_gram(alpha)?;
        let n = p.nrows();
        let mut rt = Mat::<f64>::zeros(self.a.nrows(), n);
        matmul_det(rt.as_mut(), self.a, p.as_ref());
        Ok(rt)
    }

    /// `R(alpha) = (A^T A + alpha I)^-1 A^T` (`n_act x n_meas`).
    pub fn reconstructor(&self, alpha: f64) -> Result<Mat<f64>> {
        Ok(self.reconstructor_transposed(alpha)?.transpose().to_owned())
    }

    /// `R(alpha)` as row-major fp32 (`r[i * n_meas + j]`).
    pub fn reconstructor_f32(&self, alpha: f64) -> Result<Vec<f32>> {
        let rt = self.reconstructor_transposed(alpha)?;
        let mut r = Vec::with_capacity(rt.nrows() * rt.ncols());
        for i in 0..rt.ncols() {
            r.extend(rt.col(i).iter().map(|&v| v as f32));
        }
        Ok(r)
    }

    /// Mean squared coefficient error of `R(alpha)` on a validation set, for each alpha.
    ///
    /// `val_s`: `n_val x n_meas` measurements; `val_c`: `n_val x n_act` true coefficients (rad).
    pub fn sweep(
        &self,
        val_s: MatRef<'_, f64>,
        val_c: MatRef<'_, f64>,
        alphas: &[f64],
    ) -> Result<Sweep> {
        let (n_meas, n_act) = (self.a.nrows(), self.a.ncols());
        let n_val = val_s.nrows();
        if n_val == 0 || val_s.ncols() != n_meas {
            return Err(Error::shape(
                "val_s",
                format!("n_val x {n_meas} with n_val >= 1"),
                format!("{} x {}", n_val, val_s.ncols()),
            ));
        }
        if val_c.nrows() != n_val || val_c.ncols() != n_act {
            return Err(Error::shape(
                "val_c",
                format!("{n_val} x {n_act}"),
                format!("{} x {}", val_c.nrows(), val_c.ncols()),
            ));
        }
        if alphas.is_empty() {
            return Err(Error::value("alphas", "must not be empty"));
        }
        for &a in alphas {
            check_alpha(a)?;
        }
        check_finite("val_s", val_s)?;
        check_finite("val_c", val_c)?;
        let mut sa = Mat::<f64>::zeros(n_val, n_act);
        matmul_det(sa.as_mut(), val_s, self.a);
        let mut y = Mat::<f64>::zeros(n_val, n_act);
        matmul_det(y.as_mut(), sa.as_ref(), self.v.as_ref());
        let mut z = Mat::<f64>::zeros(n_val, n_act);
        matmul_det(z.as_mut(), val_c, self.v.as_ref());
        let norm = 1.0 / (n_val as f64 * n_act as f64);
        let mse: Vec<f64> = alphas
            .par_iter()
            .map(|&alpha| {
                let mut e = 0.0;
                for i in 0..n_act {
                    let f = 1.0 / (self.lambda[i] + alpha);
                    for (&zv, &yv) in z.col(i).iter().zip(y.col(i).iter()) {
                        let d = zv - yv * f;
                        e += d * d;
                    }
                }
                e * norm
            })
            .collect();
        let mut best = 0;
        for (k, &m) in mse.iter().enumerate() {
            if m < mse[best] {
                best = k;
            }
        }
        Ok(Sweep {
            alphas: alphas.to_vec(),
            mse,
            best,
        })
    }
}

/// The linear MVM reconstructor: `A`, the chosen alpha, `R(alpha)` (fp32, inside a 1-thread
/// [`FastMvm`]), the sweep it was chosen by and the config JSON it was calibrated for.
#[derive(Debug)]
pub struct Mvm {
    a: Mat<f64>,
    alpha: f64,
    sweep: Option<Sweep>,
    config_json: Option<String>,
    fast: FastMvm,
}

impl Mvm {
    /// Calibrates from an interaction matrix `a` (`n_meas x n_act`) and a validation set
    /// (`val_s`: `n_val x n_meas` measurements, `val_c`: `n_val x n_act` true coefficients):
    /// sweeps `alphas` (e.g. [`default_alphas`]) and keeps the best.
    pub fn calibrate_from(
        a: Mat<f64>,
        val_s: MatRef<'_, f64>,
        val_c: MatRef<'_, f64>,
        alphas: &[f64],
    ) -> Result<Self> {
        let (r, sweep) = {
            let t = Tikhonov::new(a.as_ref())?;
            let sweep = t.sweep(val_s, val_c, alphas)?;
            (t.reconstructor_f32(sweep.best_alpha())?, sweep)
        };
        let alpha = sweep.best_alpha();
        Self::from_parts(a, &r, alpha, Some(sweep), None)
    }

    /// Builds the reconstructor for a given alpha (no sweep).
    pub fn with_alpha(a: Mat<f64>, alpha: f64) -> Result<Self> {
        let r = Tikhonov::new(a.as_ref())?.reconstructor_f32(alpha)?;
        Self::from_parts(a, &r, alpha, None, None)
    }

    fn from_parts(
        a: Mat<f64>,
        r: &[f32],
        alpha: f64,
        sweep: Option<Sweep>,
        config_json: Option<String>,
    ) -> Result<Self> {
        check_alpha(alpha)?;
        check_finite("a", a.as_ref())?;
        let fast = FastMvm::new(r, a.ncols(), a.nrows(), FastMvmOptions::default())?;
        Ok(Mvm {
            a,
            alpha,
            sweep,
            config_json,
            fast,
        })
    }

    /// Records the config this calibration was made for (stored by [`Mvm::save`]).
    pub fn with_config(mut self, config: &SimConfig) -> Self {
        self.config_json = Some(config.to_json());
        self
    }

    /// `out = R s` in fp32 (`s`: `n_meas`, `out`: `n_act` radians); no heap allocation.
    pub fn reconstruct(&self, s: &[f32], out: &mut [f32]) -> Result<()> {
        self.fast.apply(s, out)
    }

    /// A separate real-time applier of `R` with other options (precision, threads, kernel).
    pub fn fast(&self, opts: FastMvmOptions) -> Result<FastMvm> {
        let r = self.r_row_major();
        FastMvm::new(&r, self.n_act(), self.n_meas(), opts)
    }

    /// The factored real-time applier of `R(alpha) = G^-1 A^T` (see [`FactoredMvm`]), for
    /// the measurement order `order` (e.g. [`y_column_major_order`]; `None`: as stored).
    /// Computes `G^-1` from one eigendecomposition of `A^T A` (about a second at paper size).
    pub fn factored(&self, order: Option<&[u32]>, opts: FactoredOptions) -> Result<FactoredMvm> {
        let ginv = Tikhonov::new(self.a.as_ref())?.inverse_gram(self.alpha)?;
        let n = self.n_act();
        let g: Vec<f32> = (0..n * n).map(|i| ginv[(i / n, i % n)] as f32).collect();
        let a: Vec<f32> = (0..n)
            .flat_map(|j| self.a.col(j).iter().map(|&v| v as f32))
            .collect();
        FactoredMvm::new(&a, self.n_meas(), n, &g, order, opts)
    }

    /// Number of actuators (coefficients).
    pub fn n_act(&self) -> usize {
        self.a.ncols()
    }
    /// Number of measurements.
    pub fn n_meas(&self) -> usize {
        self.a.nrows()
    }
    /// The Tikhonov alpha of `R`.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }
    /// The sweep that chose alpha, if any.
    pub fn sweep(&self) -> Option<&Sweep> {
        self.sweep.as_ref()
    }
    /// Interaction matrix (`n_meas x n_act`, per radian).
    pub fn a(&self) -> MatRef<'_, f64> {
        self.a.as_ref()
    }
    /// Reconstructor (`n_act x n_meas`, fp32).
    pub fn r(&self) -> MatRef<'_, f32> {
        self.fast
            .as_mat_f32()
            .expect("the Mvm's applier stores fp32")
    }
    /// `R` row-major (`r[i * n_meas + j]`), copied.
    pub fn r_row_major(&self) -> Vec<f32> {
        let mut r = Vec::with_capacity(self.n_act() * self.n_meas());
        for i in 0..self.n_act() {
            r.extend_from_slice(self.fast.row_f32(i).expect("fp32 storage"));
        }
        r
    }
    /// The JSON of the config this calibration was made for, if recorded.
    pub fn config_json(&self) -> Option<&str> {
        self.config_json.as_deref()
    }
    /// The config this calibration was made for, if recorded.
    pub fn config(&self) -> Option<Result<SimConfig>> {
        self.config_json.as_deref().map(SimConfig::from_json)
    }

    /// Writes `A` (F64 `[n_meas, n_act]`), `R` (F32 `[n_act, n_meas]`), the sweep (F64
    /// `sweep_alphas`, `sweep_mse`) and metadata (`format`, `format_version`, `alpha`,
    /// `n_act`, `n_meas`, `sweep_best`, `config`) to one safetensors file (atomically).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let (n_meas, n_act) = (self.n_meas(), self.n_act());
        let mut a_bytes = Vec::with_capacity(n_meas * n_act * 8);
        for i in 0..n_meas {
            for j in 0..n_act {
                a_bytes.extend_from_slice(&self.a[(i, j)].to_le_bytes());
            }
        }
        let mut r_bytes = Vec::with_capacity(n_meas * n_act * 4);
        for i in 0..n_act {
            for v in self.fast.row_f32(i).expect("fp32 storage") {
                r_bytes.extend_from_slice(&v.to_le_bytes());
            }
        }
        let f64_bytes = |v: &[f64]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        let (sa, sm) = match &self.sweep {
            Some(s) => (f64_bytes(&s.alphas), f64_bytes(&s.mse)),
            None => (Vec::new(), Vec::new()),
        };
        let fmt = |e: safetensors::SafeTensorError| match e {
            safetensors::SafeTensorError::IoError(source) => Error::Io {
                path: path.display().to_string(),
                source,
            },
            e => Error::Format {
                path: path.display().to_string(),
                reason: e.to_string(),
            },
        };
        let mut tensors = vec![
            (
                "a",
                TensorView::new(Dtype::F64, vec![n_meas, n_act], &a_bytes).map_err(fmt)?,
            ),
            (
                "r",
                TensorView::new(Dtype::F32, vec![n_act, n_meas], &r_bytes).map_err(fmt)?,
            ),
        ];
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), FORMAT_NAME.to_string());
        meta.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        meta.insert("alpha".to_string(), format!("{:?}", self.alpha));
        meta.insert("n_act".to_string(), n_act.to_string());
        meta.insert("n_meas".to_string(), n_meas.to_string());
        if let Some(s) = &self.sweep {
            let k = s.alphas.len();
            tensors.push((
                "sweep_alphas",
                TensorView::new(Dtype::F64, vec![k], &sa).map_err(fmt)?,
            ));
            tensors.push((
                "sweep_mse",
                TensorView::new(Dtype::F64, vec![k], &sm).map_err(fmt)?,
            ));
            meta.insert("sweep_best".to_string(), s.best.to_string());
        }
        if let Some(c) = &self.config_json {
            meta.insert("config".to_string(), c.clone());
        }
        safetensors::serialize_to_file(tensors, Some(meta), path).map_err(fmt)
    }

    /// Reads a file written by [`Mvm::save`]. With `expected_config`, refuses a file whose
    /// stored config is missing or differs in any of [`CALIBRATION_FIELDS`]. Every
    /// inconsistency of the file (truncation, missing tensors, wrong dtypes or shapes,
    /// non-finite values, bad metadata) is an error.
    pub fn load(path: impl AsRef<Path>, expected_config: Option<&SimConfig>) -> Result<Self> {
        let path = path.as_ref();
        let pstr = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: pstr.clone(),
            source,
        })?;
        Self::from_bytes(&bytes, &pstr, expected_config)
    }

    /// [`Mvm::load`] of a file's bytes; `source` names it in errors. Any byte string gives
    /// `Ok` or `Err`, never a panic (fuzzed: `fuzz/fuzz_targets/mvm_loader.rs`).
    pub fn from_bytes(
        bytes: &[u8],
        source: &str,
        expected_config: Option<&SimConfig>,
    ) -> Result<Self> {
        let pstr = source.to_string();
        let bad = |reason: String| Error::Format {
            path: pstr.clone(),
            reason,
        };
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let empty = HashMap::new();
        let meta = header.metadata().as_ref().unwrap_or(&empty);
        let get = |k: &str| {
            meta.get(k)
                .ok_or_else(|| bad(format!("metadata `{k}` is missing")))
        };
        if get("format")? != FORMAT_NAME {
            return Err(bad(format!("metadata `format` is not `{FORMAT_NAME}`")));
        }
        let ver = get("format_version")?;
        if ver != &FORMAT_VERSION.to_string() {
            return Err(bad(format!(
                "unsupported format_version {ver} (this build reads {FORMAT_VERSION})"
            )));
        }
        let alpha: f64 = get("alpha")?
            .parse()
            .map_err(|_| bad("metadata `alpha` is not a number".into()))?;
        if !(alpha.is_finite() && alpha > 0.0) {
            return Err(bad(format!(
                "metadata `alpha` = {alpha} must be finite and > 0"
            )));
        }
        let parse_usize = |k: &str| -> Result<usize> {
            get(k)?
                .parse()
                .map_err(|_| bad(format!("metadata `{k}` is not an integer")))
        };
        let n_act = parse_usize("n_act")?;
        let n_meas = parse_usize("n_meas")?;
        if n_act == 0 || n_meas == 0 {
            return Err(bad(format!("empty matrices ({n_meas} x {n_act})")));
        }
        let tensor = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<&[u8]> {
            let t = st
                .tensor(name)
                .map_err(|_| bad(format!("tensor `{name}` is missing")))?;
            if t.dtype() != dtype {
                return Err(bad(format!(
                    "tensor `{name}` has dtype {:?}, expected {dtype:?}",
                    t.dtype()
                )));
            }
            if t.shape() != shape {
                return Err(bad(format!(
                    "tensor `{name}` has shape {:?}, expected {shape:?}",
                    t.shape()
                )));
            }
            let n = shape
                .iter()
                .try_fold(dtype.bitsize() / 8, |acc, &d| acc.checked_mul(d));
            if n != Some(t.data().len()) {
                return Err(bad(format!(
                    "tensor `{name}` has {} bytes, expected {n:?}",
                    t.data().len()
                )));
            }
            Ok(t.data())
        };
        let a_bytes = tensor("a", Dtype::F64, &[n_meas, n_act])?;
        let r_bytes = tensor("r", Dtype::F32, &[n_act, n_meas])?;
        let le64 = |b: &[u8]| -> Vec<f64> {
            b.chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
                .collect()
        };
        let av = le64(a_bytes);
        let a = Mat::from_fn(n_meas, n_act, |i, j| av[i * n_act + j]);
        drop(av);
        let r: Vec<f32> = r_bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
            .collect();
        if a.col_iter().any(|c| c.iter().any(|v| !v.is_finite()))
            || r.iter().any(|v| !v.is_finite())
        {
            return Err(bad("non-finite values in `a` or `r`".into()));
        }
        let sweep = match (
            meta.get("sweep_best"),
            st.tensor("sweep_alphas").ok(),
            st.tensor("sweep_mse").ok(),
        ) {
            (None, None, None) => None,
            (Some(best), Some(ta), Some(_)) => {
                let k = ta.shape().first().copied().unwrap_or(0);
                if k == 0 {
                    return Err(bad("empty sweep".into()));
                }
                let alphas = le64(tensor("sweep_alphas", Dtype::F64, &[k])?);
                let mse = le64(tensor("sweep_mse", Dtype::F64, &[k])?);
                let best: usize = best
                    .parse()
                    .map_err(|_| bad("metadata `sweep_best` is not an integer".into()))?;
                if best >= k {
                    return Err(bad(format!("sweep_best {best} out of range 0..{k}")));
                }
                if alphas.iter().any(|&a| !(a.is_finite() && a > 0.0))
                    || mse.iter().any(|m| !m.is_finite())
                {
                    return Err(bad("invalid sweep values".into()));
                }
                Some(Sweep { alphas, mse, best })
            }
            _ => {
                return Err(bad(
                    "incomplete sweep (needs sweep_alphas, sweep_mse and sweep_best)".into(),
                ))
            }
        };
        let config_json = meta.get("config").cloned();
        if let Some(c) = &config_json {
            SimConfig::from_json(c).map_err(|e| bad(format!("stored config is invalid: {e}")))?;
        }
        if let Some(exp) = expected_config {
            let Some(c) = &config_json else {
                return Err(Error::config("config", format!("{pstr} records no config, so it cannot be checked against the expected one")));
            };
            let stored = SimConfig::from_json(c)
                .map_err(|e| bad(format!("stored config is invalid: {e}")))?;
            check_same_calibration(&stored, exp, &pstr)?;
        }
        Self::from_parts(a, &r, alpha, sweep, config_json)
    }
}

/// Names of the [`CALIBRATION_FIELDS`] in which two configs differ.
pub fn calibration_differences(a: &SimConfig, b: &SimConfig) -> Vec<&'static str> {
    let (ja, jb) = (serde_json::to_value(a).ok(), serde_json::to_value(b).ok());
    CALIBRATION_FIELDS
        .iter()
        .copied()
        .filter(|f| ja.as_ref().and_then(|v| v.get(f)) != jb.as_ref().and_then(|v| v.get(f)))
        .collect()
}

fn check_same_calibration(stored: &SimConfig, expected: &SimConfig, path: &str) -> Result<()> {
    let diff = calibration_differences(stored, expected);
    let Some(&first) = diff.first() else {
        return Ok(());
    };
    let (js, je) = (
        serde_json::to_value(stored).unwrap_or_default(),
        serde_json::to_value(expected).unwrap_or_default(),
    );
    let detail: Vec<String> = diff
        .iter()
        .map(|f| format!("{f}: stored {} vs expected {}", js[f], je[f]))
        .collect();
    Err(Error::config(
        first,
        format!(
            "the MVM in {path} was calibrated for another config ({})",
            detail.join(", ")
        ),
    ))
}

/// The dense MVM applier as a loop reconstructor: `c_hat = R s` on the measurement vector.
impl crate::frame::Reconstructor for crate::mvm::FastMvm {
    fn reconstruct(
        &mut self,
        input: &crate::frame::LoopInput<'_>,
        out: &mut [f32],
    ) -> crate::Result<()> {
        self.apply(input.vector, out)
    }
}

/// The factored MVM as a loop reconstructor: `c_hat = G^-1 (A^T s)` on the measurement vector.
impl crate::frame::Reconstructor for crate::mvm::FactoredMvm {
    fn reconstruct(
        &mut self,
        input: &crate::frame::LoopInput<'_>,
        out: &mut [f32],
    ) -> crate::Result<()> {
        self.apply(input.vector, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        rng.sample::<f64, _>(StandardNormal)
    }

    /// Random `A = U diag(sigma) V^T` with sigma log-spaced from 1 down to `1 / cond`.
    fn random_spectrum_a(n_meas: usize, n_act: usize, cond: f64, seed: u64) -> Mat<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let g1 = Mat::from_fn(n_meas, n_act, |_, _| gauss(&mut rng));
        let g2 = Mat::from_fn(n_act, n_act, |_, _| gauss(&mut rng));
        let u = g1.qr().compute_thin_Q();
        let v = g2.qr().compute_thin_Q();
        let us = Mat::from_fn(n_meas, n_act, |i, k| {
            u[(i, k)] * cond.powf(-(k as f64) / (n_act as f64 - 1.0))
        });
        &us * v.transpose()
    }

    /// Gradient-sensor-like `A` of a g-ODWFS: Gaussian influence functions (sigma = 1 pitch) on
    /// an `n_across` grid, x and y derivatives sampled on the valid pixels of an `n_pix` grid,
    /// ~0.03 per radian at most, plus 2 % localised random perturbations.
    fn gradient_a(n_across: usize, n_pix: usize, seed: u64) -> Mat<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let pitch = 1.0 / n_across as f64;
        let mut acts = Vec::new();
        for i in 0..n_across {
            for j in 0..n_across {
                let (x, y) = (
                    -0.5 + (j as f64 + 0.5) * pitch,
                    -0.5 + (i as f64 + 0.5) * pitch,
                );
                if (x * x + y * y).sqrt() <= 0.5 + 0.5 * pitch {
                    acts.push((x, y));
                }
            }
        }
        let mut pix = Vec::new();
        for i in 0..n_pix {
            for j in 0..n_pix {
                let (x, y) = (
                    -0.5 + (j as f64 + 0.5) / n_pix as f64,
                    -0.5 + (i as f64 + 0.5) / n_pix as f64,
                );
                if (x * x + y * y).sqrt() <= 0.5 {
                    pix.push((x, y));
                }
            }
        }
        let np = pix.len();
        let gain = 0.05;
        Mat::from_fn(2 * np, acts.len(), |m, a| {
            let (px, py) = pix[m % np];
            let (ax, ay) = acts[a];
            let (dx, dy) = ((px - ax) / pitch, (py - ay) / pitch);
            let f = (-(dx * dx + dy * dy) / 2.0).exp();
            let d = if m < np { -dx * f } else { -dy * f };
            gain * d + 0.02 * gain * f * gauss(&mut rng)
        })
    }

    /// Validation set: `c ~ N(0, sigma_c^2)`, `s = A c + N(0, sigma_n^2)`; rows are samples.
    fn validation(
        a: MatRef<'_, f64>,
        n_val: usize,
        sigma_c: f64,
        sigma_n: f64,
        seed: u64,
    ) -> (Mat<f64>, Mat<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let c = Mat::from_fn(n_val, a.ncols(), |_, _| sigma_c * gauss(&mut rng));
        let mut s = &c * a.transpose();
        for j in 0..s.ncols() {
            for v in s.col_mut(j).iter_mut() {
                *v += sigma_n * gauss(&mut rng);
            }
        }
        (s, c)
    }

    fn rel_err(a: &[f64], b: &[f64]) -> f64 {
        let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum();
        let den: f64 = b.iter().map(|y| y * y).sum();
        (num / den).sqrt()
    }

    fn row(m: MatRef<'_, f64>, i: usize) -> Vec<f64> {
        (0..m.ncols()).map(|j| m[(i, j)]).collect()
    }

    /// `(A^T A + alpha I) \ A^T s` by Cholesky.
    fn direct_solve(a: MatRef<'_, f64>, alpha: f64, s: &[f64]) -> Vec<f64> {
        let n = a.ncols();
        let mut m = a.transpose() * a;
        for i in 0..n {
            m[(i, i)] += alpha;
        }
        let sv = Mat::from_fn(s.len(), 1, |i, _| s[i]);
        let rhs = a.transpose() * &sv;
        let llt = m.llt(faer::Side::Lower).unwrap();
        use faer::linalg::solvers::Solve;
        let x = llt.solve(&rhs);
        (0..n).map(|i| x[(i, 0)]).collect()
    }

    #[test]
    fn mvm_pseudo_inverse_recovers_coefficients() {
        let a = random_spectrum_a(1200, 200, 100.0, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let c: Vec<f64> = (0..200).map(|_| 0.1 * gauss(&mut rng)).collect();
        let cm = Mat::from_fn(200, 1, |i, _| c[i]);
        let s = &a * &cm;
        let s32: Vec<f32> = (0..1200).map(|i| s[(i, 0)] as f32).collect();
        let mvm = Mvm::with_alpha(a, 1e-9).unwrap();
        let mut out = vec![0.0f32; 200];
        mvm.reconstruct(&s32, &mut out).unwrap();
        let got: Vec<f64> = out.iter().map(|&v| v as f64).collect();
        let e = rel_err(&got, &c);
        eprintln!("pseudo-inverse relative error {e:.3e}");
        assert!(e < 1e-2, "relative error {e}");
        assert!(e < 1e-3, "relative error {e} (expected ~1e-5)");
    }

    #[test]
    fn mvm_sweep_equals_direct_solves() {
        let a = random_spectrum_a(600, 120, 1e3, 3);
        let (s, c) = validation(a.as_ref(), 40, 0.1, 1e-3, 4);
        let t = Tikhonov::new(a.as_ref()).unwrap();
        let alphas = [1e-6, 1e-4, 1e-2, 1.0];
        let sw = t.sweep(s.as_ref(), c.as_ref(), &alphas).unwrap();
        for (k, &alpha) in alphas.iter().enumerate() {
            let r = t.reconstructor(alpha).unwrap();
            let mut mse = 0.0;
            let mut worst: f64 = 0.0;
            for v in 0..s.nrows() {
                let sv = row(s.as_ref(), v);
                let direct = direct_solve(a.as_ref(), alpha, &sv);
                let svm = Mat::from_fn(sv.len(), 1, |i, _| sv[i]);
                let fact = &r * &svm;
                let fact: Vec<f64> = (0..fact.nrows()).map(|i| fact[(i, 0)]).collect();
                worst = worst.max(rel_err(&fact, &direct));
                mse += direct
                    .iter()
                    .zip(row(c.as_ref(), v))
                    .map(|(x, y)| (x - y) * (x - y))
                    .sum::<f64>();
            }
            mse /= (s.nrows() * a.ncols()) as f64;
            let dm = (sw.mse[k] - mse).abs() / mse;
            eprintln!("alpha {alpha:e}: R s vs direct {worst:.2e}, sweep mse {:.6e} vs direct {mse:.6e} ({dm:.1e})", sw.mse[k]);
            assert!(
                worst < 1e-5,
                "alpha {alpha}: R s differs from the direct solve by {worst}"
            );
            assert!(
                dm < 1e-5,
                "alpha {alpha}: sweep mse {} vs direct {mse}",
                sw.mse[k]
            );
        }
    }

    /// The calibration's linear algebra gives the same bits on any number of threads (a
    /// shipped CNN+MVM model records its MVM's matrix hash; a calibration on another machine
    /// must reproduce it).
    #[test]
    fn mvm_tikhonov_bits_do_not_depend_on_threads() {
        // Large enough for faer to split its own products and eigensolver by thread (at
        // 700 x 200 they were sequential anyway).
        let a = random_spectrum_a(3000, 600, 1e3, 5);
        let (s, c) = validation(a.as_ref(), 70, 0.1, 1e-3, 6);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let t = Tikhonov::new(a.as_ref()).unwrap();
                let sw = t.sweep(s.as_ref(), c.as_ref(), &[1e-4, 1e-2]).unwrap();
                (t.reconstructor_f32(1e-3).unwrap(), sw.mse)
            })
        };
        let (r1, m1) = run(1);
        for threads in [2, 3] {
            let (r, m) = run(threads);
            assert!(
                r.iter().zip(&r1).all(|(x, y)| x.to_bits() == y.to_bits()),
                "R differs between 1 and {threads} threads"
            );
            assert_eq!(m, m1, "sweep differs between 1 and {threads} threads");
        }
    }

    #[test]
    fn mvm_sweep_alpha_grows_with_noise() {
        let a = gradient_a(16, 28, 5);
        eprintln!("gradient A: {} x {}", a.nrows(), a.ncols());
        let t = Tikhonov::new(a.as_ref()).unwrap();
        let l = t.eigenvalues();
        eprintln!(
            "eigenvalues of A^T A: {:.2e} .. {:.2e}",
            l[0],
            l[l.len() - 1]
        );
        let sigma_c = 0.1;
        let mut best = Vec::new();
        for (k, &sigma_n) in [1e-3, 1e-2, 1e-1].iter().enumerate() {
            let (s, c) = validation(a.as_ref(), 300, sigma_c, sigma_n, 10 + k as u64);
            let sw = t.sweep(s.as_ref(), c.as_ref(), &default_alphas()).unwrap();
            let map = sigma_n * sigma_n / (sigma_c * sigma_c);
            eprintln!(
                "sigma_n {sigma_n:e}: best alpha {:.3e} (MMSE alpha {map:.1e}), mse {:.3e}",
                sw.best_alpha(),
                sw.best_mse()
            );
            assert!(!sw.best_is_at_edge());
            assert!(
                sw.best_alpha() / map < 4.0 && map / sw.best_alpha() < 4.0,
                "best alpha {} far from {map}",
                sw.best_alpha()
            );
            best.push(sw.best_alpha());
        }
        assert!(best[0] < best[1] && best[1] < best[2], "{best:?}");
    }

    #[test]
    fn mvm_calibrate_save_load_round_trip() {
        let a = gradient_a(8, 14, 6);
        let (s, c) = validation(a.as_ref(), 100, 0.1, 1e-2, 7);
        let cfg = SimConfig::default();
        let mvm = Mvm::calibrate_from(a, s.as_ref(), c.as_ref(), &default_alphas())
            .unwrap()
            .with_config(&cfg);
        let dir = std::env::temp_dir().join(format!("nlwfs-mvm-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("mvm.safetensors");
        mvm.save(&path).unwrap();

        let back = Mvm::load(&path, Some(&cfg)).unwrap();
        assert_eq!(back.alpha().to_bits(), mvm.alpha().to_bits());
        assert_eq!(back.sweep(), mvm.sweep());
        assert_eq!(back.config_json(), mvm.config_json());
        let (r0, r1) = (mvm.r_row_major(), back.r_row_major());
        assert!(
            r0.iter().zip(&r1).all(|(x, y)| x.to_bits() == y.to_bits()) && r0.len() == r1.len()
        );
        assert_eq!(mvm.a(), back.a());
        assert!(Mvm::load(&path, None).is_ok());
        // A loop-control field does not matter, a sensor field does.
        let gain = SimConfig {
            gain: 0.5,
            ..cfg.clone()
        };
        assert!(Mvm::load(&path, Some(&gain)).is_ok());
        let beta = SimConfig {
            beta: 0.5,
            ..cfg.clone()
        };
        let e = Mvm::load(&path, Some(&beta)).unwrap_err();
        assert!(matches!(e, Error::Config { field: "beta", .. }), "{e}");
        eprintln!("mismatch: {e}");

        // Truncated, garbage, missing file.
        let bytes = std::fs::read(&path).unwrap();
        let bad = dir.join("bad.safetensors");
        for cut in [0, 4, 8, 100, bytes.len() / 2, bytes.len() - 1] {
            std::fs::write(&bad, &bytes[..cut]).unwrap();
            assert!(
                matches!(Mvm::load(&bad, None), Err(Error::Format { .. })),
                "cut at {cut}"
            );
        }
        std::fs::write(&bad, b"\xff\xff\xff\xff\xff\xff\xff\x7f garbage").unwrap();
        assert!(Mvm::load(&bad, None).is_err());
        assert!(matches!(
            Mvm::load(dir.join("missing"), None),
            Err(Error::Io { .. })
        ));

        // Hostile but well-formed safetensors: wrong dtype, wrong shape, missing tensor,
        // missing or mismatching metadata.
        let (n_act, n_meas) = (mvm.n_act(), mvm.n_meas());
        let good_meta = || -> HashMap<String, String> {
            [
                ("format", FORMAT_NAME.to_string()),
                ("format_version", "1".into()),
                ("alpha", "0.01".into()),
                ("n_act", n_act.to_string()),
                ("n_meas", n_meas.to_string()),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
        };
        let a8 = vec![0u8; n_meas * n_act * 8];
        let r4 = vec![0u8; n_meas * n_act * 4];
        let r8 = vec![0u8; n_meas * n_act * 8];
        let write = |tensors: Vec<(&str, TensorView<'_>)>, meta: HashMap<String, String>| {
            safetensors::serialize_to_file(tensors, Some(meta), &bad).unwrap();
            Mvm::load(&bad, None)
        };
        let ta = || TensorView::new(Dtype::F64, vec![n_meas, n_act], &a8).unwrap();
        let tr = || TensorView::new(Dtype::F32, vec![n_act, n_meas], &r4).unwrap();
        assert!(write(vec![("a", ta()), ("r", tr())], good_meta()).is_ok());
        let wrong_dtype = TensorView::new(Dtype::F64, vec![n_act, n_meas], &r8).unwrap();
        assert!(write(vec![("a", ta()), ("r", wrong_dtype)], good_meta()).is_err());
        let wrong_shape = TensorView::new(Dtype::F32, vec![n_meas, n_act], &r4).unwrap();
        assert!(write(vec![("a", ta()), ("r", wrong_shape)], good_meta()).is_err());
        let flat = TensorView::new(Dtype::F32, vec![n_act * n_meas], &r4).unwrap();
        assert!(write(vec![("a", ta()), ("r", flat)], good_meta()).is_err());
        assert!(write(vec![("a", ta())], good_meta()).is_err());
        let mut m = good_meta();
        m.insert("n_act".into(), (n_act + 1).to_string());
        assert!(write(vec![("a", ta()), ("r", tr())], m).is_err());
        let mut m = good_meta();
        m.insert("alpha".into(), "NaN".into());
        assert!(write(vec![("a", ta()), ("r", tr())], m).is_err());
        let mut m = good_meta();
        m.remove("format");
        assert!(write(vec![("a", ta()), ("r", tr())], m).is_err());
        let mut m = good_meta();
        m.insert("sweep_best".into(), "0".into());
        assert!(write(vec![("a", ta()), ("r", tr())], m).is_err());
        let mut m = good_meta();
        m.insert("config".into(), "{\"beta\": 7}".into());
        assert!(write(vec![("a", ta()), ("r", tr())], m).is_err());
        // No stored config but one is expected.
        safetensors::serialize_to_file(vec![("a", ta()), ("r", tr())], Some(good_meta()), &bad)
            .unwrap();
        assert!(matches!(
            Mvm::load(&bad, Some(&cfg)),
            Err(Error::Config { .. })
        ));
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Relative RMS difference of the reduced-precision result from fp32 on `s = A c + n`.
    fn precision_errors(
        mvm: &Mvm,
        a: MatRef<'_, f64>,
        sigma_n: f64,
        n: usize,
        seed: u64,
    ) -> Vec<(Precision, f64)> {
        let (s, _) = validation(a, n, 0.1, sigma_n, seed);
        let mut out = Vec::new();
        let f32m = mvm.fast(FastMvmOptions::default()).unwrap();
        for p in [Precision::I16, Precision::I8] {
            let q = mvm
                .fast(FastMvmOptions {
                    precision: p,
                    ..FastMvmOptions::default()
                })
                .unwrap();
            let (mut num, mut den) = (0.0f64, 0.0f64);
            let mut c32 = vec![0.0f32; mvm.n_act()];
            let mut cq = vec![0.0f32; mvm.n_act()];
            for v in 0..n {
                let sv: Vec<f32> = (0..s.ncols()).map(|j| s[(v, j)] as f32).collect();
                f32m.apply(&sv, &mut c32).unwrap();
                q.apply(&sv, &mut cq).unwrap();
                num += c32
                    .iter()
                    .zip(&cq)
                    .map(|(x, y)| ((x - y) as f64).powi(2))
                    .sum::<f64>();
                den += c32.iter().map(|x| (*x as f64).powi(2)).sum::<f64>();
            }
            out.push((p, (num / den).sqrt()));
        }
        out
    }

    #[test]
    fn mvm_reduced_precision_within_budget() {
        let a = gradient_a(16, 28, 8);
        for (k, &sigma_n) in [1e-3, 1e-2].iter().enumerate() {
            let (s, c) = validation(a.as_ref(), 200, 0.1, sigma_n, 20 + k as u64);
            let mvm =
                Mvm::calibrate_from(a.clone(), s.as_ref(), c.as_ref(), &default_alphas()).unwrap();
            for (p, e) in precision_errors(&mvm, a.as_ref(), sigma_n, 50, 30 + k as u64) {
                eprintln!("{} x {}, sigma_n {sigma_n:e}, alpha {:.2e}: {p:?} relative RMS vs fp32 = {e:.3e}", mvm.n_act(), mvm.n_meas(), mvm.alpha());
                match p {
                    Precision::I16 => assert!(e <= 1e-3, "{p:?}: {e}"),
                    _ => assert!(e < 5e-2, "{p:?}: {e}"),
                }
            }
        }
    }

    /// Relative RMS error, against the f64 product with the fp32 weights, of simulated weight
    /// codings (fp32 input, f64 accumulation): what each storage format costs by itself.
    fn simulated_coding_errors(mvm: &Mvm, s: MatRef<'_, f64>) -> Vec<(&'static str, f64)> {
        fn uniform(row: &[f32], block: usize, qmax: f32) -> Vec<f64> {
            let mut out = Vec::with_capacity(row.len());
            for b in row.chunks(block) {
                let m = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let sc = if m > 0.0 { m / qmax } else { 1.0 };
                out.extend(
                    b.iter()
                        .map(|&v| (v / sc).round_ties_even() as f64 * sc as f64),
                );
            }
            out
        }
        let n = mvm.n_meas();
        type Coding<'a> = (&'static str, &'a dyn Fn(&[f32]) -> Vec<f64>);
        let codings: [Coding<'_>; 6] = [
            ("int8 per-row", &|r| uniform(r, n, 127.0)),
            ("int8 per-32-block", &|r| uniform(r, 32, 127.0)),
            ("bf16", &|r| {
                r.iter()
                    .map(|&v| half::bf16::from_f32(v).to_f64())
                    .collect()
            }),
            ("int12 per-row", &|r| uniform(r, n, 2047.0)),
            ("fp16 per-row scaled", &|r| {
                let m = r
                    .iter()
                    .fold(0.0f32, |m, v| m.max(v.abs()))
                    .max(f32::MIN_POSITIVE);
                r.iter()
                    .map(|&v| half::f16::from_f32(v / m).to_f64() * m as f64)
                    .collect()
            }),
            ("int16 per-row", &|r| uniform(r, n, 32767.0)),
        ];
        let rows: Vec<Vec<f32>> = (0..mvm.n_act())
            .map(|i| mvm.fast.row_f32(i).unwrap().to_vec())
            .collect();
        let sv: Vec<Vec<f64>> = (0..s.nrows()).map(|v| row(s, v)).collect();
        let exact: Vec<Vec<f64>> = rows
            .iter()
            .map(|r| {
                sv.iter()
                    .map(|x| r.iter().zip(x).map(|(&w, &x)| w as f64 * x).sum())
                    .collect()
            })
            .collect();
        codings
            .iter()
            .map(|(name, code)| {
                let (mut num, mut den) = (0.0, 0.0);
                for (r, ex) in rows.iter().zip(&exact) {
                    let q = code(r);
                    for (x, &e) in sv.iter().zip(ex) {
                        let y: f64 = q.iter().zip(x).map(|(w, x)| w * x).sum();
                        num += (y - e) * (y - e);
                        den += e * e;
                    }
                }
                (*name, (num / den).sqrt())
            })
            .collect()
    }

    /// Paper-scale (848 x 6456) version of the precision check, with the realistic-geometry A,
    /// plus the cost of other weight codings (printed; int8 is far outside the budget).
    #[test]
    fn mvm_reduced_precision_paper_scale() {
        let a = gradient_a(32, 64, 9);
        assert_eq!((a.nrows(), a.ncols()), (6456, 848));
        for (k, &sigma_n) in [1e-3, 1e-2].iter().enumerate() {
            let (s, c) = validation(a.as_ref(), 200, 0.1, sigma_n, 40 + k as u64);
            let mvm =
                Mvm::calibrate_from(a.clone(), s.as_ref(), c.as_ref(), &default_alphas()).unwrap();
            let tag = format!(
                "paper scale, sigma_n {sigma_n:e}, alpha {:.2e}",
                mvm.alpha()
            );
            for (p, e) in precision_errors(&mvm, a.as_ref(), sigma_n, 20, 50 + k as u64) {
                eprintln!("{tag}: FastMvm {p:?} relative RMS vs fp32 = {e:.3e}");
                match p {
                    Precision::I16 => assert!(e <= 1e-3, "{p:?}: {e}"),
                    _ => assert!(e > 1e-3, "{p:?}: {e} (int8 would meet the budget?)"),
                }
            }
            let (s, _) = validation(a.as_ref(), 10, 0.1, sigma_n, 60 + k as u64);
            for (name, e) in simulated_coding_errors(&mvm, s.as_ref()) {
                eprintln!("{tag}: simulated {name:20} relative RMS = {e:.3e}");
            }
        }
    }

    #[test]
    fn mvm_interaction_matrix_reproduces_linear_model() {
        let (n_meas, n_act) = (300, 40);
        let a = random_spectrum_a(n_meas, n_act, 10.0, 11);
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let b = Mat::from_fn(n_meas, n_act, |_, _| 0.2 * gauss(&mut rng));
        let a32: Vec<f32> = (0..n_meas * n_act)
            .map(|k| a[(k / n_act, k % n_act)] as f32)
            .collect();
        let b32: Vec<f32> = (0..n_meas * n_act)
            .map(|k| b[(k / n_act, k % n_act)] as f32)
            .collect();
        let created = std::sync::atomic::AtomicUsize::new(0);
        // Linear response plus an even (quadratic) term, which push-pull must cancel.
        let make = || {
            created.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            |c: &[f32], s: &mut [f32]| {
                for (m, o) in s.iter_mut().enumerate() {
                    let lin: f64 = (0..n_act)
                        .map(|i| a32[m * n_act + i] as f64 * c[i] as f64)
                        .sum();
                    let q: f64 = (0..n_act)
                        .map(|i| b32[m * n_act + i] as f64 * c[i] as f64)
                        .sum();
                    *o = (lin + q * q) as f32;
                }
            }
        };
        let got = interaction_matrix(n_act, n_meas, DEFAULT_PUSH_RAD, make).unwrap();
        let a32m = Mat::from_fn(n_meas, n_act, |i, j| a32[i * n_act + j] as f64);
        let e = (&got - &a32m).norm_l2() / a32m.norm_l2();
        eprintln!(
            "interaction matrix relative error {e:.2e}, measurers created: {}",
            created.load(std::sync::atomic::Ordering::Relaxed)
        );
        assert!(e < 1e-5, "relative error {e}");
        assert!(created.load(std::sync::atomic::Ordering::Relaxed) <= n_act);

        assert!(interaction_matrix(0, 3, 0.3, || |_: &[f32], _: &mut [f32]| {}).is_err());
        assert!(interaction_matrix(3, 3, 0.0, || |_: &[f32], _: &mut [f32]| {}).is_err());
        assert!(interaction_matrix(3, 3, f64::NAN, || |_: &[f32], _: &mut [f32]| {}).is_err());
        let nan = interaction_matrix(3, 3, 0.3, || |_: &[f32], s: &mut [f32]| s[1] = f32::NAN);
        assert!(nan.is_err());
    }

    #[test]
    fn mvm_rejects_bad_calibration_input() {
        let a = random_spectrum_a(50, 10, 10.0, 13);
        let (s, c) = validation(a.as_ref(), 5, 0.1, 1e-3, 14);
        assert!(Mvm::with_alpha(a.clone(), 0.0).is_err());
        assert!(Mvm::with_alpha(a.clone(), f64::NAN).is_err());
        assert!(Mvm::calibrate_from(a.clone(), s.as_ref(), c.as_ref(), &[]).is_err());
        assert!(Mvm::calibrate_from(a.clone(), c.as_ref(), c.as_ref(), &[1.0]).is_err());
        assert!(Mvm::calibrate_from(a.clone(), s.as_ref(), s.as_ref(), &[1.0]).is_err());
        assert!(Mvm::calibrate_from(a.clone(), s.as_ref(), c.as_ref(), &[1.0, -1.0]).is_err());
        let mut an = a.clone();
        an[(3, 4)] = f64::INFINITY;
        assert!(Mvm::with_alpha(an, 1.0).is_err());
        assert!(Mvm::with_alpha(Mat::zeros(0, 3), 1.0).is_err());
        let mvm = Mvm::with_alpha(a, 1e-3).unwrap();
        let mut out = vec![0.0; 10];
        assert!(mvm.reconstruct(&[0.0; 49], &mut out).is_err());
        assert!(mvm.reconstruct(&[0.0; 50], &mut out[..9]).is_err());
        assert!(mat_from_row_major(&[1.0; 5], 2, 3).is_err());
        assert_eq!(
            mat_from_row_major(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2, 3).unwrap()[(1, 0)],
            4.0
        );
    }
}
