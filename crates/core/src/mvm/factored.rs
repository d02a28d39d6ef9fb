//! The MVM in factored form: `out = G^-1 (A^T s)` with `G = A^T A + alpha I`, which equals
//! `R(alpha) s` but streams about two thirds of the bytes of the dense int16 `R` per call.
//!
//! `R = G^-1 A^T` is dense (`G^-1` spreads every actuator's response over the pupil), but `A`
//! is not: the response of one Gaussian actuator is concentrated around it. [`FactoredMvm`]
//! keeps, per actuator `j`, the 16-element chunks of column `j` of `A` (measurements in the
//! order `order`, see below) that hold an entry above `threshold * max_i |A_ij|`, quantised to
//! int16 with one fp32 scale per actuator, plus a chunk index (u16). A chunk whose int16 values
//! all lie in -127..=127 (the response's far tail) is stored as int8 instead: the same integers
//! in half the bytes, so nothing is lost. `y = A^T s` is then a sparse
//! dot product per actuator, and `out = G^-1 y` is a symmetric product that reads the upper
//! triangle of `G^-1` once (`mvm/symmetric.rs`: 1.45 MB instead of 2.9 MB at paper size), in
//! fp32 by default (other precisions: a dense [`FastMvm`]): `G^-1 y` cancels strongly (the poorly sensed modes dominate `G^-1`, the
//! well sensed ones dominate `y`), and int16 `G^-1` costs 5.6e-3 relative error at paper size.
//!
//! Paper size (848 x 6456, beta = 1/3, alpha = 0.55, `threshold = 1e-4`, y map column-major):
//! 36 % of `A` is stored (146 chunks per actuator, about half of them int8), 3.2 MB with the
//! indices plus 1.45 MB of fp32 `G^-1` (its upper triangle), against 11 MB for the dense int16
//! `R`; the result is within 5.3e-4 relative
//! RMS of the fp32 `R s` on noisy frames of 0.05 .. 1 rad RMS (the reduced-precision budget is
//! 1e-3; test `factored_matches_dense_paper_size`, numbers from `examples/mvm_factored.rs`).
//!
//! Measurement order: the x-map response of an actuator is elongated along x and the y-map
//! response along y, so with the y map in column-major order both are contiguous runs of the
//! measurement vector and fewer chunks are needed (at paper size 146 per actuator against 178 in
//! row-major order, a numpy check of this session's calibration).
//! [`FactoredMvm::new`] takes that order as a permutation (`sp[k] = s[order[k]]`); the
//! measurement vector `s` given to [`FactoredMvm::apply`] is in the usual order.
//!
//! Arithmetic (identical on every ISA, so results are bit-identical): per actuator, its int16
//! chunks in index order, chunk `k` (counted among them) accumulated into accumulator `k mod 4`
//! of 16 fp32 lanes, lane `l` with `fma(w_l, x_l, acc_l)`; then its int8 chunks the same way
//! into the same accumulators (`k` counted again from 0); the four accumulators are summed as
//! `(a0 + a1) + (a2 + a3)`, then the 16 lanes by the halving tree 8, 4, 2, 1, then multiplied
//! by the actuator's scale. `G^-1 y` follows the symmetric kernel's order (or [`FastMvm`]'s).

#[cfg(target_arch = "x86_64")]
use super::kernels::reduce8_avx as reduce8;
use super::kernels::{tree16, FastMvm, FastMvmOptions, Precision};
use super::symmetric::{SymMatrix, SymScratch};
use crate::cpu::{self, Tier};
use crate::error::{Error, Result};
use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Elements per chunk.
const CH: usize = 16;
/// Accumulators per actuator.
const NACC: usize = 4;
/// Software prefetch distance of the weight stream, in chunks (32 bytes each).
const PF_CHUNKS: usize = 64;

/// Options of a [`FactoredMvm`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FactoredOptions {
    /// Keep a chunk of column `j` of `A` if one of its entries exceeds `threshold` times the
    /// largest magnitude in that column (0 keeps every chunk: the exact factorisation).
    pub threshold: f64,
    /// Storage of `G^-1` ([`Precision::F32`] or [`Precision::I16`]).
    pub ginv_precision: Precision,
    /// Kernel level; `None` picks [`Tier::detect`]. An unavailable level is an error.
    pub isa: Option<Tier>,
}

impl Default for FactoredOptions {
    fn default() -> Self {
        FactoredOptions {
            threshold: 1e-4,
            ginv_precision: Precision::F32,
            isa: None,
        }
    }
}

/// A 64-byte aligned line of 32 int16 weights.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([i16; 32]);

/// A 64-byte aligned line of 64 int8 weights (four chunks).
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line8([i8; 64]);

/// A 64-byte aligned line of 16 floats.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct FLine([f32; 16]);

/// Per-call scratch.
struct Scratch {
    /// The permuted measurements, zero-padded to a whole number of chunks.
    sp: Vec<FLine>,
    /// `A^T s` (`n_act`).
    y: Vec<f32>,
    /// Buffers of the symmetric `G^-1` (fp32).
    sym: Option<SymScratch>,
}

/// The immutable parts, shared by the clones of one applier.
struct Data {
    n_act: usize,
    n_meas: usize,
    order: Vec<u32>,
    /// int16 chunks of actuator `j`: `ofs[j] .. ofs[j + 1]`.
    ofs: Vec<u32>,
    /// Their positions in the permuted measurements (units of 16 elements).
    idx: Vec<u16>,
    /// Their quantised weights, 16 per chunk (two chunks per line).
    vals: Vec<Line>,
    /// int8 chunks of actuator `j` (all values in -127..=127): `ofs8[j] .. ofs8[j + 1]`.
    ofs8: Vec<u32>,
    /// Their positions.
    idx8: Vec<u16>,
    /// Their weights (same scale as the int16 ones), 16 per chunk (four chunks per line).
    vals8: Vec<Line8>,
    /// Per-actuator dequantisation scales.
    scales: Vec<f32>,
    /// `G^-1`, row-major fp32 (to build the int16 appliers of clones).
    ginv: Vec<f32>,
    ginv_precision: Precision,
    isa: Tier,
}

/// Pre-allocated real-time applier of `out = G^-1 (A^T s)` (see the module docs).
pub struct FactoredMvm {
    data: Arc<Data>,
    ginv: Ginv,
    busy: AtomicBool,
    scratch: UnsafeCell<Scratch>,
}

/// The applier of `G^-1`: fp32 as a packed symmetric matrix (half the bytes of the dense
/// one), other precisions as a dense [`FastMvm`].
enum Ginv {
    Sym(SymMatrix),
    Dense(FastMvm),
}

impl Ginv {
    fn weight_bytes(&self) -> usize {
        match self {
            Ginv::Sym(m) => m.weight_bytes(),
            Ginv::Dense(f) => f.weight_bytes(),
        }
    }
}

// SAFETY: `scratch` is only accessed by the holder of `busy` (see `apply`).
unsafe impl Sync for FactoredMvm {}

impl std::fmt::Debug for FactoredMvm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FactoredMvm")
            .field("n_act", &self.data.n_act)
            .field("n_meas", &self.data.n_meas)
            .field("chunks_i16", &self.data.idx.len())
            .field("chunks_i8", &self.data.idx8.len())
            .field("isa", &self.data.isa)
            .finish()
    }
}

impl FactoredMvm {
    /// Builds the applier from `A` (`a`, column-major `n_meas x n_act`: `a[j * n_meas + i]` =
    /// `A_ij`), `G^-1` (`ginv`, row-major `n_act x n_act`, `(A^T A + alpha I)^-1`) and the
    /// measurement order (`None`: the identity; else a permutation of `0..n_meas`).
    pub fn new(
        a: &[f32],
        n_meas: usize,
        n_act: usize,
        ginv: &[f32],
        order: Option<&[u32]>,
        opts: FactoredOptions,
    ) -> Result<Self> {
        if n_meas == 0 || n_act == 0 {
            return Err(Error::shape(
                "a",
                "n_meas >= 1 and n_act >= 1",
                format!("{n_meas} x {n_act}"),
            ));
        }
        if a.len() != n_meas * n_act {
            return Err(Error::shape("a", n_meas * n_act, a.len()));
        }
        if ginv.len() != n_act * n_act {
            return Err(Error::shape("ginv", n_act * n_act, ginv.len()));
        }
        if !a.iter().all(|v| v.is_finite()) {
            return Err(Error::NonFinite("a"));
        }
        if !(0.0..1.0).contains(&opts.threshold) {
            return Err(Error::value(
                "threshold",
                format!("expected 0 <= threshold < 1, got {}", opts.threshold),
            ));
        }
        let n_chunks = n_meas.div_ceil(CH);
        if n_chunks > usize::from(u16::MAX) + 1 {
            return Err(Error::value(
                "n_meas",
                format!("at most {} measurements, got {n_meas}", (1 << 16) * CH),
            ));
        }
        let order: Vec<u32> = match order {
            None => (0..n_meas as u32).collect(),
            Some(o) => {
                if o.len() != n_meas {
                    return Err(Error::shape("order", n_meas, o.len()));
                }
                let mut seen = vec![false; n_meas];
                for &k in o {
                    let k = k as usize;
                    if k >= n_meas || seen[k] {
                        return Err(Error::value(
                            "order",
                            format!("not a permutation of 0..{n_meas} (index {k})"),
                        ));
                    }
                    seen[k] = true;
                }
                o.to_vec()
            }
        };
        if opts.ginv_precision == Precision::I8 {
            return Err(Error::value(
                "ginv_precision",
                "G^-1 needs fp32 or int16 (int8 loses the cancellation in G^-1 y)",
            ));
        }
        cpu::selection()?;
        let isa = opts.isa.unwrap_or_else(Tier::detect);
        if !isa.available() {
            return Err(Error::value(
                "isa",
                format!(
                    "{isa} is not available (this CPU and NLWFS_ISA allow up to {})",
                    cpu::tier()
                ),
            ));
        }
        // The highest variant of these kernels at or below the requested tier.
        let isa = cpu::pick(cpu::FLOAT_TIERS, isa);
        let mut ofs = Vec::with_capacity(n_act + 1);
        let mut ofs8 = Vec::with_capacity(n_act + 1);
        let (mut idx, mut idx8) = (Vec::new(), Vec::new());
        let mut kept = Vec::new();
        let mut q: Vec<i16> = Vec::new();
        let mut q8: Vec<i8> = Vec::new();
        let mut scales = Vec::with_capacity(n_act);
        let mut col = vec![0f64; n_chunks * CH];
        ofs.push(0u32);
        ofs8.push(0u32);
        for j in 0..n_act {
            let src = &a[j * n_meas..(j + 1) * n_meas];
            for (c, &k) in col.iter_mut().zip(&order) {
                *c = f64::from(src[k as usize]);
            }
            let peak = col.iter().fold(0f64, |m, v| m.max(v.abs()));
            kept.clear();
            if peak > 0.0 {
                let cut = opts.threshold * peak;
                for (c, chunk) in col.chunks_exact(CH).enumerate() {
                    if chunk.iter().any(|v| v.abs() > cut) {
                        kept.push(c as u16);
                    }
                }
            }
            let m = kept
                .iter()
                .flat_map(|&c| &col[usize::from(c) * CH..(usize::from(c) + 1) * CH])
                .fold(0f64, |m, v| m.max(v.abs()));
            let scale = if m > 0.0 { m / 32767.0 } else { 1.0 };
            for &c in &kept {
                let w: [i16; CH] = std::array::from_fn(|l| {
                    let v = col[usize::from(c) * CH + l] / scale;
                    v.round_ties_even().clamp(-32767.0, 32767.0) as i16
                });
                if w.iter().all(|v| v.unsigned_abs() <= 127) {
                    idx8.push(c);
                    q8.extend(w.iter().map(|&v| v as i8));
                } else {
                    idx.push(c);
                    q.extend_from_slice(&w);
                }
            }
            scales.push(scale as f32);
            ofs.push(idx.len() as u32);
            ofs8.push(idx8.len() as u32);
        }
        let mut vals = vec![Line([0; 32]); q.len().div_ceil(32)];
        for (line, src) in vals.iter_mut().zip(q.chunks(32)) {
            line.0[..src.len()].copy_from_slice(src);
        }
        let mut vals8 = vec![Line8([0; 64]); q8.len().div_ceil(64)];
        for (line, src) in vals8.iter_mut().zip(q8.chunks(64)) {
            line.0[..src.len()].copy_from_slice(src);
        }
        Self::from_data(Arc::new(Data {
            n_act,
            n_meas,
            order,
            ofs,
            idx,
            vals,
            ofs8,
            idx8,
            vals8,
            scales,
            ginv: ginv.to_vec(),
            ginv_precision: opts.ginv_precision,
            isa,
        }))
    }

    fn from_data(data: Arc<Data>) -> Result<Self> {
        let ginv = if data.ginv_precision == Precision::F32 {
            Ginv::Sym(SymMatrix::new(&data.ginv, data.n_act)?)
        } else {
            Ginv::Dense(FastMvm::new(
                &data.ginv,
                data.n_act,
                data.n_act,
                FastMvmOptions {
                    precision: data.ginv_precision,
                    threads: 1,
                    isa: Some(data.isa),
                    ..FastMvmOptions::default()
                },
            )?)
        };
        let sym = match &ginv {
            Ginv::Sym(m) => Some(m.scratch()),
            Ginv::Dense(_) => None,
        };
        let scratch = Scratch {
            sp: vec![FLine([0.0; 16]); data.n_meas.div_ceil(CH)],
            y: vec![0.0; data.n_act],
            sym,
        };
        Ok(FactoredMvm {
            data,
            ginv,
            busy: AtomicBool::new(false),
            scratch: UnsafeCell::new(scratch),
        })
    }

    /// An independent applier of the same matrices (shares them; allocates its own buffers),
    /// e.g. one per closed-loop run.
    pub fn try_clone(&self) -> Result<Self> {
        Self::from_data(self.data.clone())
    }

    /// `out = G^-1 (A^T s)` (`s`: `n_meas`, `out`: `n_act`). No heap allocation, no lock.
    ///
    /// Errors: wrong lengths, a non-finite element in `s`, or a concurrent call on the same
    /// applier from another thread.
    pub fn apply(&self, s: &[f32], out: &mut [f32]) -> Result<()> {
        if s.len() != self.data.n_meas {
            return Err(Error::shape("s", self.data.n_meas, s.len()));
        }
        if out.len() != self.data.n_act {
            return Err(Error::shape("out", self.data.n_act, out.len()));
        }
        if !crate::kernels::all_finite(s) {
            return Err(Error::NonFinite("s"));
        }
        if self
            .busy
            .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
            .is_err()
        {
            return Err(Error::value(
                "apply",
                "called concurrently on one FactoredMvm",
            ));
        }
        // SAFETY: we hold `busy`, so this is the only access to the scratch.
        let sc = unsafe { &mut *self.scratch.get() };
        let sp = flat_mut(&mut sc.sp);
        for (d, &k) in sp.iter_mut().zip(&self.data.order) {
            *d = s[k as usize];
        }
        self.sparse_dots(sp, &mut sc.y);
        let r = match &self.ginv {
            Ginv::Sym(m) => {
                debug_assert_eq!(m.n(), self.data.n_act);
                let sym = sc.sym.as_mut().expect("symmetric scratch");
                m.apply(&sc.y, out, sym);
                Ok(())
            }
            Ginv::Dense(f) => f.apply(&sc.y, out),
        };
        self.busy.store(false, Ordering::Release);
        r
    }

    /// `y_j = scale_j * sum over the chunks of j of w . sp[chunk]`, for every actuator.
    fn sparse_dots(&self, sp: &[f32], y: &mut [f32]) {
        let d = &self.data;
        let ch = Chunks {
            ofs: &d.ofs,
            idx: &d.idx,
            vals: flat(&d.vals),
            ofs8: &d.ofs8,
            idx8: &d.idx8,
            vals8: flat8(&d.vals8),
            scales: &d.scales,
        };
        match d.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the ISA was checked in `new`; the chunk indices are below
            // `sp.len() / 16` and the value buffers hold 16 values per chunk (by construction).
            Tier::Avx512 | Tier::Avx512Vnni => unsafe { dots_avx512(&ch, sp, y) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Tier::Avx2 => unsafe { dots_avx2(&ch, sp, y) },
            _ => dots_portable(&ch, sp, y),
        }
    }

    /// Actuators (outputs).
    pub fn n_rows(&self) -> usize {
        self.data.n_act
    }
    /// Measurements (inputs).
    pub fn n_cols(&self) -> usize {
        self.data.n_meas
    }
    /// Kernel level.
    pub fn isa(&self) -> Tier {
        self.data.isa
    }
    /// Fraction of the entries of `A` stored (whole chunks).
    pub fn stored_fraction(&self) -> f64 {
        ((self.data.idx.len() + self.data.idx8.len()) * CH) as f64
            / (self.data.n_act * self.data.n_meas) as f64
    }
    /// Fraction of the stored chunks kept as int8.
    pub fn int8_fraction(&self) -> f64 {
        let n8 = self.data.idx8.len();
        n8 as f64 / (self.data.idx.len() + n8).max(1) as f64
    }
    /// Bytes read per call from the stored matrices (sparse `A`, chunk indices, `G^-1`).
    pub fn weight_bytes(&self) -> usize {
        self.data.idx.len() * (2 * CH + 2)
            + self.data.idx8.len() * (CH + 2)
            + self.ginv.weight_bytes()
    }
}

/// The measurement order of the module docs for the usual measurement vector (x-map valid
/// pixels in row-major order, then the y-map ones): the x map as it is, then the y map's valid
/// pixels in column-major order. `valid`: the `n x n` valid-pixel mask, row-major.
pub fn y_column_major_order(valid: &[bool], n: usize) -> Result<Vec<u32>> {
    if valid.len() != n * n {
        return Err(Error::shape("valid mask", n * n, valid.len()));
    }
    let mut rank = vec![u32::MAX; n * n];
    let mut nv = 0u32;
    for (r, &v) in rank.iter_mut().zip(valid) {
        if v {
            *r = nv;
            nv += 1;
        }
    }
    let mut order: Vec<u32> = (0..nv).collect();
    for col in 0..n {
        for row in 0..n {
            if valid[row * n + col] {
                order.push(nv + rank[row * n + col]);
            }
        }
    }
    Ok(order)
}

fn flat(v: &[Line]) -> &[i16] {
    // SAFETY: `Line` is `repr(C)` of 32 i16 (no padding: 64 bytes, align 64).
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const i16, v.len() * 32) }
}

fn flat8(v: &[Line8]) -> &[i8] {
    // SAFETY: `Line8` is `repr(C)` of 64 i8 (64 bytes, align 64).
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const i8, v.len() * 64) }
}

fn flat_mut(v: &mut [FLine]) -> &mut [f32] {
    // SAFETY: `FLine` is `repr(C)` of 16 f32 (64 bytes, align 64), uniquely borrowed.
    unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr() as *mut f32, v.len() * 16) }
}

/// The stored sparse `A` as the kernels read it (see [`Data`]).
struct Chunks<'a> {
    ofs: &'a [u32],
    idx: &'a [u16],
    vals: &'a [i16],
    ofs8: &'a [u32],
    idx8: &'a [u16],
    vals8: &'a [i8],
    scales: &'a [f32],
}

/// The reference kernel (the canonical order of the module docs).
fn dots_portable(ch: &Chunks<'_>, sp: &[f32], y: &mut [f32]) {
    /// Chunks `c0 .. c1` (weights `vals`, positions `idx`), chunk `k - c0` into accumulator
    /// `(k - c0) mod 4`.
    fn run<W: Copy>(
        acc: &mut [[f32; CH]; NACC],
        (c0, c1): (usize, usize),
        idx: &[u16],
        vals: &[W],
        sp: &[f32],
    ) where
        f32: From<W>,
    {
        for k in c0..c1 {
            let x = &sp[usize::from(idx[k]) * CH..][..CH];
            let w = &vals[k * CH..][..CH];
            let a = &mut acc[(k - c0) % NACC];
            for l in 0..CH {
                a[l] = f32::from(w[l]).mul_add(x[l], a[l]);
            }
        }
    }
    for (j, o) in y.iter_mut().enumerate() {
        let mut acc = [[0f32; CH]; NACC];
        let range = |ofs: &[u32]| (ofs[j] as usize, ofs[j + 1] as usize);
        run(&mut acc, range(ch.ofs), ch.idx, ch.vals, sp);
        run(&mut acc, range(ch.ofs8), ch.idx8, ch.vals8, sp);
        let mut t = [0f32; CH];
        for l in 0..CH {
            t[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
        }
        *o = tree16(&t) * ch.scales[j];
    }
}

/// # Safety
/// AVX-512F/BW; every index below `sp.len() / 16`; 16 values per chunk in `vals` / `vals8`;
/// `ofs` and `ofs8` have `y.len() + 1` non-decreasing entries up to `idx.len()` /
/// `idx8.len()`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn dots_avx512(ch: &Chunks<'_>, sp: &[f32], y: &mut [f32]) {
    let spp = sp.as_ptr();
    let (ip, ip8) = (ch.idx.as_ptr(), ch.idx8.as_ptr());
    let (vp, vp8) = (ch.vals.as_ptr(), ch.vals8.as_ptr());
    // One chunk into accumulator `$a`: `$w` loads its 16 weights as int32.
    macro_rules! step {
        ($a:ident, $ip:ident, $k:expr, $w:expr) => {{
            let k: usize = $k;
            // A volatile (scalar) index load: LLVM otherwise gathers four indices into a
            // vector and extracts them with `vpextrd`, which competes with the widening for
            // port 5.
            let x = _mm512_load_ps(spp.add(usize::from($ip.add(k).read_volatile()) * CH));
            $a = _mm512_fmadd_ps(_mm512_cvtepi32_ps($w(k)), x, $a);
        }};
    }
    // SAFETY (both): the caller's contract; int16 chunks are 32-byte aligned, int8 ones
    // 16-byte aligned (64-byte aligned buffers).
    let w16 = |k: usize| unsafe {
        _mm512_cvtepi16_epi32(_mm256_load_si256(vp.add(k * CH) as *const __m256i))
    };
    let w8 = |k: usize| unsafe {
        _mm512_cvtepi8_epi32(_mm_load_si128(vp8.add(k * CH) as *const __m128i))
    };
    // All of one kind of chunk of an actuator into `a0..a3` (`$pf`: prefetch for 4 chunks).
    macro_rules! run {
        ($a0:ident, $a1:ident, $a2:ident, $a3:ident, $ip:ident, $w:ident, $c0:expr, $c1:expr, $pf:expr) => {{
            let (c0, c1): (usize, usize) = ($c0, $c1);
            let mut k = c0;
            while k + NACC <= c1 {
                $pf(k);
                step!($a0, $ip, k, $w);
                step!($a1, $ip, k + 1, $w);
                step!($a2, $ip, k + 2, $w);
                step!($a3, $ip, k + 3, $w);
                k += NACC;
            }
            if k < c1 {
                step!($a0, $ip, k, $w);
            }
            if k + 1 < c1 {
                step!($a1, $ip, k + 1, $w);
            }
            if k + 2 < c1 {
                step!($a2, $ip, k + 2, $w);
            }
        }};
    }
    let pf16 = |k: usize| {
        let pf = vp.wrapping_add((k + PF_CHUNKS) * CH) as *const i8;
        _mm_prefetch::<_MM_HINT_T0>(pf);
        _mm_prefetch::<_MM_HINT_T0>(pf.wrapping_add(64));
    };
    let pf8 = |k: usize| {
        _mm_prefetch::<_MM_HINT_T0>(vp8.wrapping_add((k + 2 * PF_CHUNKS) * CH));
    };
    for (j, o) in y.iter_mut().enumerate() {
        let mut a0 = _mm512_setzero_ps();
        let mut a1 = _mm512_setzero_ps();
        let mut a2 = _mm512_setzero_ps();
        let mut a3 = _mm512_setzero_ps();
        // SAFETY: the caller's contract.
        unsafe {
            run!(
                a0,
                a1,
                a2,
                a3,
                ip,
                w16,
                ch.ofs[j] as usize,
                ch.ofs[j + 1] as usize,
                pf16
            );
            run!(
                a0,
                a1,
                a2,
                a3,
                ip8,
                w8,
                ch.ofs8[j] as usize,
                ch.ofs8[j + 1] as usize,
                pf8
            );
        }
        let t = _mm512_add_ps(_mm512_add_ps(a0, a1), _mm512_add_ps(a2, a3));
        let u = _mm256_add_ps(
            _mm512_castps512_ps256(t),
            _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(t))),
        );
        *o = reduce8(u) * ch.scales[j];
    }
}

/// # Safety
/// AVX2 and FMA; as [`dots_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dots_avx2(ch: &Chunks<'_>, sp: &[f32], y: &mut [f32]) {
    let spp = sp.as_ptr();
    for (j, o) in y.iter_mut().enumerate() {
        // Accumulator a: lanes 0..8 in lo[a], 8..16 in hi[a].
        let mut lo = [_mm256_setzero_ps(); NACC];
        let mut hi = [_mm256_setzero_ps(); NACC];
        let (c0, c1) = (ch.ofs[j] as usize, ch.ofs[j + 1] as usize);
        for k in c0..c1 {
            let a = (k - c0) % NACC;
            // SAFETY: the caller's contract.
            unsafe {
                let x = spp.add(usize::from(*ch.idx.as_ptr().add(k)) * CH);
                let w = ch.vals.as_ptr().add(k * CH);
                let wl =
                    _mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(_mm_load_si128(w as *const __m128i)));
                let wh = _mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(_mm_load_si128(
                    w.add(8) as *const __m128i
                )));
                lo[a] = _mm256_fmadd_ps(wl, _mm256_loadu_ps(x), lo[a]);
                hi[a] = _mm256_fmadd_ps(wh, _mm256_loadu_ps(x.add(8)), hi[a]);
            }
        }
        let (c0, c1) = (ch.ofs8[j] as usize, ch.ofs8[j + 1] as usize);
        for k in c0..c1 {
            let a = (k - c0) % NACC;
            // SAFETY: the caller's contract.
            unsafe {
                let x = spp.add(usize::from(*ch.idx8.as_ptr().add(k)) * CH);
                let w = _mm_load_si128(ch.vals8.as_ptr().add(k * CH) as *const __m128i);
                let wl = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(w));
                let wh = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_srli_si128::<8>(w)));
                lo[a] = _mm256_fmadd_ps(wl, _mm256_loadu_ps(x), lo[a]);
                hi[a] = _mm256_fmadd_ps(wh, _mm256_loadu_ps(x.add(8)), hi[a]);
            }
        }
        let tl = _mm256_add_ps(_mm256_add_ps(lo[0], lo[1]), _mm256_add_ps(lo[2], lo[3]));
        let th = _mm256_add_ps(_mm256_add_ps(hi[0], hi[1]), _mm256_add_ps(hi[2], hi[3]));
        *o = reduce8(_mm256_add_ps(tl, th)) * ch.scales[j];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A banded test problem: `n_act` actuators whose responses are Gaussian bumps along the
    /// measurement vector, with a small dense floor below the threshold.
    fn problem(n_meas: usize, n_act: usize) -> (Vec<f32>, Vec<f32>) {
        let mut a = vec![0f32; n_meas * n_act];
        for j in 0..n_act {
            let c = (j as f64 + 0.5) * n_meas as f64 / n_act as f64;
            for i in 0..n_meas {
                let d = (i as f64 - c) / 9.0;
                let floor = 1e-7 * ((i * 31 + j * 17) % 13) as f64;
                a[j * n_meas + i] = ((-0.5 * d * d).exp() * (1.0 + 0.1 * d) + floor) as f32;
            }
        }
        // G^-1 for alpha = 0.3, by Gauss-Jordan in f64 (small n_act).
        let alpha = 0.3;
        let n = n_act;
        let mut g = vec![0f64; n * 2 * n];
        for p in 0..n {
            for q in 0..n {
                let mut s = 0.0;
                for i in 0..n_meas {
                    s += f64::from(a[p * n_meas + i]) * f64::from(a[q * n_meas + i]);
                }
                g[p * 2 * n + q] = s + if p == q { alpha } else { 0.0 };
            }
            g[p * 2 * n + n + p] = 1.0;
        }
        for c in 0..n {
            let piv = g[c * 2 * n + c];
            for v in &mut g[c * 2 * n..(c + 1) * 2 * n] {
                *v /= piv;
            }
            for r in 0..n {
                if r != c {
                    let f = g[r * 2 * n + c];
                    for k in 0..2 * n {
                        g[r * 2 * n + k] -= f * g[c * 2 * n + k];
                    }
                }
            }
        }
        let ginv = (0..n * n)
            .map(|i| g[(i / n) * 2 * n + n + i % n] as f32)
            .collect();
        (a, ginv)
    }

    fn dense(a: &[f32], ginv: &[f32], n_meas: usize, n_act: usize, s: &[f32]) -> Vec<f64> {
        let y: Vec<f64> = (0..n_act)
            .map(|j| {
                (0..n_meas)
                    .map(|i| f64::from(a[j * n_meas + i]) * f64::from(s[i]))
                    .sum()
            })
            .collect();
        (0..n_act)
            .map(|p| {
                (0..n_act)
                    .map(|q| f64::from(ginv[p * n_act + q]) * y[q])
                    .sum()
            })
            .collect()
    }

    fn rel(a: &[f32], b: &[f64]) -> f64 {
        let e: f64 = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (f64::from(x) - y).powi(2))
            .sum();
        let n: f64 = b.iter().map(|y| y * y).sum();
        (e / n).sqrt()
    }

    #[test]
    fn matches_dense_and_is_bit_identical_across_isas() {
        let (n_meas, n_act) = (1003, 40);
        let (a, ginv) = problem(n_meas, n_act);
        let s: Vec<f32> = (0..n_meas)
            .map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5)
            .collect();
        let want = dense(&a, &ginv, n_meas, n_act, &s);
        let mut outs = Vec::new();
        for isa in Tier::all_available() {
            let f = FactoredMvm::new(
                &a,
                n_meas,
                n_act,
                &ginv,
                None,
                FactoredOptions {
                    threshold: 1e-4,
                    isa: Some(isa),
                    ..FactoredOptions::default()
                },
            )
            .unwrap();
            assert!(f.stored_fraction() < 0.15, "{}", f.stored_fraction());
            let mut out = vec![0f32; n_act];
            f.apply(&s, &mut out).unwrap();
            let e = rel(&out, &want);
            assert!(e < 1e-3, "{isa:?}: rel err {e}");
            outs.push((isa, out));
        }
        for (isa, o) in &outs[1..] {
            assert_eq!(o, &outs[0].1, "{isa:?} differs from {:?}", outs[0].0);
        }
        // threshold 0 keeps everything: the factorisation itself, int16 only.
        let f = FactoredMvm::new(
            &a,
            n_meas,
            n_act,
            &ginv,
            None,
            FactoredOptions {
                threshold: 0.0,
                ..FactoredOptions::default()
            },
        )
        .unwrap();
        assert_eq!(
            f.data.idx.len() + f.data.idx8.len(),
            n_act * n_meas.div_ceil(CH)
        );
        let mut out = vec![0f32; n_act];
        f.apply(&s, &mut out).unwrap();
        assert!(rel(&out, &want) < 2e-4);
    }

    /// The int8 chunks lose nothing: every stored entry, int16 or int8, is the int16
    /// quantisation `round(A_ij / scale_j)` of the module docs, and each int8 chunk is one whose
    /// int16 values all fit in -127..=127 (every int16 chunk has one that does not).
    #[test]
    fn int8_chunks_hold_the_int16_values() {
        let (n_meas, n_act) = (1003, 40);
        let (a, ginv) = problem(n_meas, n_act);
        let f =
            FactoredMvm::new(&a, n_meas, n_act, &ginv, None, FactoredOptions::default()).unwrap();
        let d = &f.data;
        let frac = f.int8_fraction();
        assert!(frac > 0.1 && frac < 0.9, "int8 fraction {frac}");
        let (v16, v8) = (flat(&d.vals), flat8(&d.vals8));
        for j in 0..n_act {
            // The scale as `new` computes it: the largest stored magnitude / 32767, in f64.
            let stored = d.idx[d.ofs[j] as usize..d.ofs[j + 1] as usize]
                .iter()
                .chain(&d.idx8[d.ofs8[j] as usize..d.ofs8[j + 1] as usize]);
            let peak = stored
                .flat_map(|&c| (0..CH).map(move |l| usize::from(c) * CH + l))
                .filter(|&i| i < n_meas)
                .fold(0f64, |m, i| m.max(f64::from(a[j * n_meas + i]).abs()));
            let sc = peak / 32767.0;
            assert_eq!(sc as f32, d.scales[j]);
            let want = |c: u16, l: usize| {
                let v = f64::from(a[j * n_meas + usize::from(c) * CH + l]);
                (v / sc).round_ties_even() as i32
            };
            let mut seen = std::collections::BTreeSet::new();
            for k in d.ofs[j] as usize..d.ofs[j + 1] as usize {
                let c = d.idx[k];
                assert!(seen.insert(c));
                let w = &v16[k * CH..(k + 1) * CH];
                for (l, &q) in w.iter().enumerate() {
                    // The padding past n_meas is stored as 0.
                    if usize::from(c) * CH + l < n_meas {
                        assert_eq!(i32::from(q), want(c, l), "int16 {j} {c} {l}");
                    }
                }
                assert!(w.iter().any(|v| v.unsigned_abs() > 127));
            }
            for k in d.ofs8[j] as usize..d.ofs8[j + 1] as usize {
                let c = d.idx8[k];
                assert!(seen.insert(c), "chunk {c} of actuator {j} stored twice");
                for l in 0..CH {
                    if usize::from(c) * CH + l < n_meas {
                        assert_eq!(i32::from(v8[k * CH + l]), want(c, l), "int8 {j} {c} {l}");
                    }
                }
            }
        }
    }

    #[test]
    fn order_is_applied_and_does_not_change_the_result() {
        let (n_meas, n_act) = (300, 12);
        let (a, ginv) = problem(n_meas, n_act);
        let s: Vec<f32> = (0..n_meas).map(|i| (i as f32 * 0.37).sin()).collect();
        let order: Vec<u32> = (0..n_meas as u32).rev().collect();
        let opts = FactoredOptions {
            threshold: 0.0,
            ..FactoredOptions::default()
        };
        let f1 = FactoredMvm::new(&a, n_meas, n_act, &ginv, None, opts).unwrap();
        let f2 = FactoredMvm::new(&a, n_meas, n_act, &ginv, Some(&order), opts).unwrap();
        let (mut o1, mut o2) = (vec![0f32; n_act], vec![0f32; n_act]);
        f1.apply(&s, &mut o1).unwrap();
        f2.apply(&s, &mut o2).unwrap();
        let want = dense(&a, &ginv, n_meas, n_act, &s);
        assert!(rel(&o1, &want) < 2e-4);
        assert!(rel(&o2, &want) < 2e-4);
        assert_ne!(o1, o2, "the order changes the summation order");
    }

    #[test]
    fn bad_input_is_an_error() {
        let (n_meas, n_act) = (100, 5);
        let (a, ginv) = problem(n_meas, n_act);
        let o = FactoredOptions::default();
        assert!(FactoredMvm::new(&a[1..], n_meas, n_act, &ginv, None, o).is_err());
        assert!(FactoredMvm::new(&a, n_meas, n_act, &ginv[1..], None, o).is_err());
        let dup = vec![0u32; n_meas];
        assert!(FactoredMvm::new(&a, n_meas, n_act, &ginv, Some(&dup), o).is_err());
        let bad = FactoredOptions {
            threshold: 1.0,
            ..o
        };
        assert!(FactoredMvm::new(&a, n_meas, n_act, &ginv, None, bad).is_err());
        let i8g = FactoredOptions {
            ginv_precision: Precision::I8,
            ..o
        };
        assert!(FactoredMvm::new(&a, n_meas, n_act, &ginv, None, i8g).is_err());
        let i16g = FactoredOptions {
            ginv_precision: Precision::I16,
            ..o
        };
        assert!(FactoredMvm::new(&a, n_meas, n_act, &ginv, None, i16g).is_ok());
        let mut an = a.clone();
        an[7] = f32::NAN;
        assert!(FactoredMvm::new(&an, n_meas, n_act, &ginv, None, o).is_err());
        let f = FactoredMvm::new(&a, n_meas, n_act, &ginv, None, o).unwrap();
        let mut out = vec![0f32; n_act];
        let mut s = vec![0.1f32; n_meas];
        assert!(f.apply(&s[1..], &mut out).is_err());
        assert!(f.apply(&s, &mut out[1..]).is_err());
        s[50] = f32::INFINITY;
        assert!(f.apply(&s, &mut out).is_err());
        s[50] = 0.0;
        f.apply(&s, &mut out).unwrap();
    }
}
