//! Batch-1 matrix-vector kernels of the real-time MVM path: `out = R s`.
//!
//! Three storage precisions of `R` (row-major, `n_rows x n_cols`, rows padded with zeros to a
//! multiple of 64 elements and aligned to 64 bytes):
//!
//! - [`Precision::F32`]: the fp32 matrix itself.
//! - [`Precision::I16`]: 16-bit integers with one fp32 scale per row (`w = scale_r * q`,
//!   `scale_r = max_j |R_rj| / 32767`). The weights are widened to fp32 in registers and
//!   accumulated with fp32 FMAs against the unquantised fp32 input.
//! - [`Precision::I8`]: 8-bit integers with one scale per row (`scale_r = max_j |R_rj| / 127`);
//!   the input is quantised per call to 16 bits (`x = q_x * max|s| / 32767`) and the dot product
//!   is computed exactly in integers (`vpmovsxbw` + `vpdpwssd`/`vpmaddwd`, int32 lanes widened to
//!   int64 every 8192 columns, so no overflow is possible), then scaled once.
//!
//! Each precision has hand-written kernels for AVX-512 (F, BW, VNNI), AVX2+FMA and a portable
//! scalar fallback, chosen at run time. All variants of one precision return bit-identical
//! results: the integer path is exact, and the float paths all follow one canonical
//! summation order (32 virtual lanes: lane `l` accumulates columns `l, l + 32, ...` with FMAs,
//! then a fixed halving tree `16, 8, 4, 2, 1`), which the scalar fallback emulates.
//!
//! [`FastMvm`] owns the storage, a scratch buffer and (with `threads = 2`) one persistent worker
//! thread. The rows are cut into blocks of 16; the caller takes blocks from one end and the
//! worker from the other through one atomic claim word, so a worker that is slow to wake up
//! (or descheduled on a busy machine) only means the caller does more of the work. The pass
//! order alternates from call to call so that each core starts on the rows it touched last,
//! which are still in its L2 (see `Inner`). [`FastMvm::apply`] does no heap allocation, takes
//! no lock and spawns no thread. The memory the kernels stream per call is the whole matrix
//! (22 MB fp32, 11 MB int16, 5.5 MB int8 at 848 x 6456); they run at the bandwidth of the
//! cache level holding it.

// AVX-512 intrinsics and `target_feature(enable = "avx512*")` are stable since Rust 1.89, the
// workspace's minimum Rust version.

use crate::cpu::{self, Tier};
use crate::error::{Error, Result};
use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// Row padding of the weight storage, in elements (one 64-byte line of int8).
const PAD: usize = 64;
/// Columns after which the int32 lanes of the integer kernels are widened to int64. With
/// `|w| <= 127`, `|x| <= 32767`, every lane of every kernel then adds at most 512 products,
/// `512 * 127 * 32767 = 2_130_641_408 < 2^31`.
const INT_CHUNK_COLS: usize = 8192;
/// Largest input magnitude of the 16-bit input quantiser.
const XQ_MAX: f32 = 32767.0;

/// Storage precision of the reconstruction matrix on the real-time path.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Precision {
    /// fp32 weights, fp32 FMA accumulation (4 bytes per weight).
    F32,
    /// int16 weights with per-row fp32 scales, fp32 input, fp32 FMA accumulation (2 bytes per
    /// weight; result within ~1e-4 .. 4e-4 relative RMS of fp32 on realistic inputs).
    I16,
    /// int8 weights with per-row scales, 16-bit quantised input, exact integer accumulation
    /// (1 byte per weight; result within ~3-10 % relative RMS of fp32 on realistic inputs, see
    /// the module docs of `mvm`: outside the 0.1 % budget).
    I8,
}

impl Precision {
    /// Bytes per stored weight.
    pub fn bytes(self) -> usize {
        match self {
            Precision::F32 => 4,
            Precision::I16 => 2,
            Precision::I8 => 1,
        }
    }
}

/// Options of a [`FastMvm`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FastMvmOptions {
    /// Storage precision of the matrix.
    pub precision: Precision,
    /// 1: the calling thread computes everything. 2: the caller and one persistent worker
    /// thread share the row blocks (about half each when the worker has a core to itself; the
    /// caller does the rest when it has not). Ignored (1) for matrices of at most 16 rows.
    pub threads: usize,
    /// Kernel level; `None` picks [`Tier::detect`]. An unavailable level is an error.
    pub isa: Option<Tier>,
    /// How long the idle worker busy-waits for the next call before it parks (2 threads only).
    /// Calls that come sooner than this after the previous one avoid the wake-up latency
    /// (~10-50 us) of a parked thread, at the price of keeping a core busy meanwhile.
    pub spin: Duration,
    /// Alternate the direction of the pass over the rows from call to call (default true), so
    /// that the part of `R` left in L2 by one call is reused by the next (see the module
    /// docs); results do not depend on it.
    pub alternate: bool,
}

impl Default for FastMvmOptions {
    fn default() -> Self {
        FastMvmOptions {
            precision: Precision::F32,
            threads: 1,
            isa: None,
            spin: Duration::from_millis(2),
            alternate: true,
        }
    }
}

/// A zero-initialised, 64-byte aligned byte buffer.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; 64]);

struct AlignedBuf {
    lines: Vec<Line>,
}

impl AlignedBuf {
    fn zeroed(bytes: usize) -> Result<Self> {
        let n = bytes.div_ceil(64);
        let mut lines = Vec::new();
        lines
            .try_reserve_exact(n)
            .map_err(|e| Error::value("matrix", format!("cannot allocate {bytes} bytes: {e}")))?;
        advise_huge_pages(lines.as_mut_ptr() as *mut u8, n * 64);
        lines.resize(n, Line([0; 64]));
        Ok(AlignedBuf { lines })
    }
    fn bytes(&self) -> usize {
        self.lines.len() * 64
    }
    fn ptr<T>(&self) -> *const T {
        self.lines.as_ptr() as *const T
    }
    fn mut_ptr<T>(&mut self) -> *mut T {
        self.lines.as_mut_ptr() as *mut T
    }
}

/// Asks Linux to back the untouched buffer `[p, p + bytes)` with transparent huge pages
/// (`madvise(MADV_HUGEPAGE)`, as numpy does for its large arrays), where it is at least 4 MiB.
/// A pass over a 22 MB matrix in 4 KiB pages misses the L2 TLB on every page and stops the
/// hardware prefetchers at every page boundary. On the Zen 3 VM the kernel does get 2 MiB
/// pages (`AnonHugePages` ~20 MB per fp32 paper-size matrix) but the fp32 apply timed the same
/// with and without them within that machine's noise; kept as the cheap hint numpy also uses.
/// Purely a performance hint: failures (other systems, THP disabled) are ignored, and the
/// results do not depend on it.
#[allow(unused_variables)]
fn advise_huge_pages(p: *mut u8, bytes: usize) {
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        const MADV_HUGEPAGE: i32 = 14;
        unsafe extern "C" {
            fn madvise(addr: *mut std::ffi::c_void, len: usize, advice: i32) -> i32;
        }
        if bytes < 2 * HUGE {
            return;
        }
        // The 4 KiB pages wholly inside the buffer (madvise wants a page-aligned start).
        let start = (p as usize).next_multiple_of(4096);
        let end = (p as usize + bytes) & !4095;
        if end > start {
            // SAFETY: the range lies inside an allocation we own; MADV_HUGEPAGE changes no
            // contents and no mapping, only how later page faults are served.
            unsafe {
                madvise(start as *mut std::ffi::c_void, end - start, MADV_HUGEPAGE);
            }
        }
    }
}

/// Plain-old-data element types of the weight storage (every bit pattern valid, align <= 64).
trait Pod: Copy + 'static {}
impl Pod for f32 {}
impl Pod for i16 {}
impl Pod for i8 {}

impl AlignedBuf {
    fn as_slice<T: Pod>(&self) -> &[T] {
        // SAFETY: the buffer is 64-byte aligned, initialised, and T is POD with align <= 64.
        unsafe { std::slice::from_raw_parts(self.ptr::<T>(), self.bytes() / size_of::<T>()) }
    }
    fn as_mut_slice<T: Pod>(&mut self) -> &mut [T] {
        let n = self.bytes() / size_of::<T>();
        // SAFETY: as in `as_slice`, and we hold the unique borrow.
        unsafe { std::slice::from_raw_parts_mut(self.mut_ptr::<T>(), n) }
    }
}

/// The stored matrix.
struct Weights {
    precision: Precision,
    n_rows: usize,
    n_cols: usize,
    /// Row stride in elements (multiple of [`PAD`]).
    stride: usize,
    data: AlignedBuf,
    /// Per-row dequantisation scales (1.0 for F32).
    scales: Vec<f32>,
}

fn quantise_row<T: Pod>(row: &[f32], qmax: f64, out: &mut [T], conv: fn(f64) -> T) -> f32 {
    let m = row.iter().fold(0.0f32, |m, &v| m.max(v.abs()));
    if m == 0.0 {
        return 0.0;
    }
    let scale = (m as f64 / qmax) as f32;
    let inv = 1.0 / scale as f64;
    for (o, &v) in out.iter_mut().zip(row) {
        *o = conv((v as f64 * inv).round_ties_even().clamp(-qmax, qmax));
    }
    scale
}

impl Weights {
    fn new(r: &[f32], n_rows: usize, n_cols: usize, precision: Precision) -> Result<Self> {
        if n_rows == 0 || n_cols == 0 {
            return Err(Error::shape(
                "r",
                "n_rows >= 1 and n_cols >= 1",
                format!("{n_rows} x {n_cols}"),
            ));
        }
        let len = n_rows
            .checked_mul(n_cols)
            .ok_or_else(|| Error::value("r", "size overflows"))?;
        if r.len() != len {
            return Err(Error::shape(
                "r",
                format!("{n_rows} x {n_cols} = {len} elements"),
                r.len(),
            ));
        }
        if r.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite("r"));
        }
        let stride = n_cols.next_multiple_of(PAD);
        let bytes = n_rows
            .checked_mul(stride)
            .and_then(|v| v.checked_mul(precision.bytes()))
            .ok_or_else(|| Error::value("r", "size overflows"))?;
        let mut data = AlignedBuf::zeroed(bytes)?;
        let mut scales = vec![1.0f32; n_rows];
        for (i, row) in r.chunks_exact(n_cols).enumerate() {
            let o = i * stride;
            match precision {
                Precision::F32 => {
                    data.as_mut_slice::<f32>()[o..o + n_cols].copy_from_slice(row);
                }
                Precision::I16 => {
                    let dst = &mut data.as_mut_slice::<i16>()[o..o + n_cols];
                    scales[i] = quantise_row(row, 32767.0, dst, |v| v as i16);
                }
                Precision::I8 => {
                    let dst = &mut data.as_mut_slice::<i8>()[o..o + n_cols];
                    scales[i] = quantise_row(row, 127.0, dst, |v| v as i8);
                }
            }
        }
        Ok(Weights {
            precision,
            n_rows,
            n_cols,
            stride,
            data,
            scales,
        })
    }

    /// Dequantised value of one weight.
    fn get(&self, i: usize, j: usize) -> f32 {
        let k = i * self.stride + j;
        match self.precision {
            Precision::F32 => self.data.as_slice::<f32>()[k],
            Precision::I16 => self.data.as_slice::<i16>()[k] as f32 * self.scales[i],
            Precision::I8 => self.data.as_slice::<i8>()[k] as f32 * self.scales[i],
        }
    }
}

// ------------------------------------------------------------------------------------------
// Input scan (finiteness + max |s|) and 16-bit input quantisation.
// ------------------------------------------------------------------------------------------

/// Max over `bits(s_j) & 0x7fff_ffff`. For non-negative floats the integer order is the float
/// order, so this is the bit pattern of `max |s_j|`; it is `>= 0x7f80_0000` iff some element is
/// infinite or NaN. Exact, hence identical in every variant.
fn max_abs_bits(isa: Tier, s: &[f32]) -> u32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Tier::Avx512 | Tier::Avx512Vnni => unsafe { max_abs_bits_avx512(s) },
        #[cfg(target_arch = "x86_64")]
        Tier::Avx2 => unsafe { max_abs_bits_avx2(s) },
        _ => max_abs_bits_scalar(s),
    }
}

fn max_abs_bits_scalar(s: &[f32]) -> u32 {
    s.iter().fold(0u32, |m, v| m.max(v.to_bits() & 0x7fff_ffff))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn max_abs_bits_avx512(s: &[f32]) -> u32 {
    let n = s.len();
    let p = s.as_ptr() as *const i32;
    let mask = _mm512_set1_epi32(0x7fff_ffff);
    let mut m0 = _mm512_setzero_si512();
    let mut m1 = _mm512_setzero_si512();
    let mut j = 0;
    while j + 32 <= n {
        // SAFETY: j + 32 <= n.
        let a = unsafe { _mm512_loadu_si512(p.add(j) as *const _) };
        let b = unsafe { _mm512_loadu_si512(p.add(j + 16) as *const _) };
        m0 = _mm512_max_epu32(m0, _mm512_and_si512(a, mask));
        m1 = _mm512_max_epu32(m1, _mm512_and_si512(b, mask));
        j += 32;
    }
    while j < n {
        let k = (n - j).min(16);
        let km: __mmask16 = ((1u32 << k) - 1) as u16;
        // SAFETY: masked lanes are not accessed.
        let a = unsafe { _mm512_maskz_loadu_epi32(km, p.add(j)) };
        m0 = _mm512_max_epu32(m0, _mm512_and_si512(a, mask));
        j += k;
    }
    _mm512_reduce_max_epu32(_mm512_max_epu32(m0, m1))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn max_abs_bits_avx2(s: &[f32]) -> u32 {
    let n = s.len();
    let p = s.as_ptr() as *const __m256i;
    let mask = _mm256_set1_epi32(0x7fff_ffff);
    let mut m0 = _mm256_setzero_si256();
    let mut m1 = _mm256_setzero_si256();
    let mut j = 0;
    while j + 16 <= n {
        // SAFETY: j + 16 <= n.
        let a = unsafe { _mm256_loadu_si256(p.byte_add(j * 4)) };
        let b = unsafe { _mm256_loadu_si256(p.byte_add(j * 4 + 32)) };
        m0 = _mm256_max_epu32(m0, _mm256_and_si256(a, mask));
        m1 = _mm256_max_epu32(m1, _mm256_and_si256(b, mask));
        j += 16;
    }
    let m = _mm256_max_epu32(m0, m1);
    let mut lanes = [0u32; 8];
    // SAFETY: 32-byte store into an 8 x u32 array.
    unsafe { _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, m) };
    let tail = max_abs_bits_scalar(&s[j..]);
    lanes.iter().fold(tail, |a, &b| a.max(b))
}

/// Quantise `s` to `q_j = clamp(rne(s_j * inv), -32767, 32767)` into `xq[..s.len()]`.
fn quantise_input(isa: Tier, s: &[f32], inv: f32, xq: &mut [i16]) {
    debug_assert!(xq.len() >= s.len());
    match isa {
        #[cfg(target_arch = "x86_64")]
        Tier::Avx512 | Tier::Avx512Vnni => unsafe { quantise_input_avx512(s, inv, xq) },
        #[cfg(target_arch = "x86_64")]
        Tier::Avx2 => unsafe { quantise_input_avx2(s, inv, xq) },
        _ => quantise_input_scalar(s, inv, xq),
    }
}

fn quantise_input_scalar(s: &[f32], inv: f32, xq: &mut [i16]) {
    for (q, &v) in xq.iter_mut().zip(s) {
        *q = ((v * inv).round_ties_even() as i32).clamp(-32767, 32767) as i16;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn quantise_input_avx512(s: &[f32], inv: f32, xq: &mut [i16]) {
    let n = s.len().min(xq.len());
    let vinv = _mm512_set1_ps(inv);
    let lo = _mm512_set1_epi32(-32767);
    let hi = _mm512_set1_epi32(32767);
    let mut j = 0;
    while j < n {
        let k = (n - j).min(16);
        let km: __mmask16 = ((1u32 << k) - 1) as u16;
        // SAFETY: masked lanes are neither read nor written; j + k <= n.
        unsafe {
            let v = _mm512_maskz_loadu_ps(km, s.as_ptr().add(j));
            let q = _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                _mm512_mul_ps(v, vinv),
            );
            let q = _mm512_min_epi32(_mm512_max_epi32(q, lo), hi);
            _mm512_mask_cvtepi32_storeu_epi16(xq.as_mut_ptr().add(j) as *mut _, km, q);
        }
        j += k;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn quantise_input_avx2(s: &[f32], inv: f32, xq: &mut [i16]) {
    let n = s.len().min(xq.len());
    let vinv = _mm256_set1_ps(inv);
    let lo = _mm256_set1_epi32(-32767);
    let hi = _mm256_set1_epi32(32767);
    let mut j = 0;
    while j + 16 <= n {
        // SAFETY: j + 16 <= n for the loads and the 32-byte store.
        unsafe {
            let a = _mm256_loadu_ps(s.as_ptr().add(j));
            let b = _mm256_loadu_ps(s.as_ptr().add(j + 8));
            let ra = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                _mm256_mul_ps(a, vinv),
            );
            let rb = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                _mm256_mul_ps(b, vinv),
            );
            let qa = _mm256_min_epi32(_mm256_max_epi32(_mm256_cvttps_epi32(ra), lo), hi);
            let qb = _mm256_min_epi32(_mm256_max_epi32(_mm256_cvttps_epi32(rb), lo), hi);
            let p = _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(qa, qb));
            _mm256_storeu_si256(xq.as_mut_ptr().add(j) as *mut __m256i, p);
        }
        j += 16;
    }
    quantise_input_scalar(&s[j..n], inv, &mut xq[j..n]);
}

// ------------------------------------------------------------------------------------------
// Float path (F32 and I16 weights): canonical 32-lane FMA order.
// ------------------------------------------------------------------------------------------

/// Canonical reduction of the 32 virtual lanes: halving tree 16, 8, 4, 2, 1.
fn reduce32_scalar(l: &[f32; 32]) -> f32 {
    let mut t = [0.0f32; 16];
    for i in 0..16 {
        t[i] = l[i] + l[i + 16];
    }
    tree16(&t)
}

/// Sum of 16 lanes by the halving tree 8, 4, 2, 1 (also the factored MVM's reduction).
pub(super) fn tree16(t: &[f32; 16]) -> f32 {
    let mut u = [0.0f32; 8];
    for i in 0..8 {
        u[i] = t[i] + t[i + 8];
    }
    let v = [u[0] + u[4], u[1] + u[5], u[2] + u[6], u[3] + u[7]];
    let w = [v[0] + v[2], v[1] + v[3]];
    w[0] + w[1]
}

/// The 8 lanes of `u` summed by the halving tree 4, 2, 1: the tail of [`tree16`] in AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) fn reduce8_avx(u: __m256) -> f32 {
    let v = _mm_add_ps(_mm256_castps256_ps128(u), _mm256_extractf128_ps::<1>(u));
    let w = _mm_add_ps(v, _mm_movehl_ps(v, v));
    _mm_cvtss_f32(_mm_add_ss(w, _mm_shuffle_ps::<1>(w, w)))
}

/// Weight element types of the float path.
trait FloatWeight: Pod {
    fn widen(self) -> f32;
}
impl FloatWeight for f32 {
    #[inline(always)]
    fn widen(self) -> f32 {
        self
    }
}
impl FloatWeight for i16 {
    #[inline(always)]
    fn widen(self) -> f32 {
        self as f32
    }
}

/// Scalar reference of the float path for rows `r0..r1`.
fn float_rows_scalar<W: FloatWeight>(
    w: &Weights,
    r0: usize,
    r1: usize,
    x: &[f32],
    out: &mut [f32],
) {
    let data = w.data.as_slice::<W>();
    let n = w.n_cols;
    for (r, o) in (r0..r1).zip(out.iter_mut()) {
        let row = &data[r * w.stride..(r + 1) * w.stride];
        let mut lanes = [0.0f32; 32];
        for (b, blk) in row.chunks_exact(32).enumerate() {
            for (l, (&wv, acc)) in blk.iter().zip(lanes.iter_mut()).enumerate() {
                let j = b * 32 + l;
                let xv = if j < n { x[j] } else { 0.0 };
                *acc = wv.widen().mul_add(xv, *acc);
            }
        }
        *o = reduce32_scalar(&lanes) * w.scales[r];
    }
}

#[cfg(target_arch = "x86_64")]
mod x86_float {
    use super::*;

    /// Loads 16 weights widened to fp32 (AVX-512).
    pub(super) trait Load512: FloatWeight {
        /// # Safety
        /// `p` must point to 16 readable elements; the CPU must support AVX-512F.
        unsafe fn load16(p: *const Self) -> __m512;
    }
    impl Load512 for f32 {
        #[inline(always)]
        unsafe fn load16(p: *const f32) -> __m512 {
            // SAFETY: caller contract.
            unsafe { _mm512_load_ps(p) }
        }
    }
    impl Load512 for i16 {
        #[inline(always)]
        unsafe fn load16(p: *const i16) -> __m512 {
            // SAFETY: caller contract.
            unsafe {
                _mm512_cvtepi32_ps(_mm512_cvtepi16_epi32(_mm256_load_si256(
                    p as *const __m256i,
                )))
            }
        }
    }

    /// Loads 8 weights widened to fp32 (AVX2).
    pub(super) trait Load256: FloatWeight {
        /// # Safety
        /// `p` must point to 8 readable elements; the CPU must support AVX2.
        unsafe fn load8(p: *const Self) -> __m256;
    }
    impl Load256 for f32 {
        #[inline(always)]
        unsafe fn load8(p: *const f32) -> __m256 {
            // SAFETY: caller contract.
            unsafe { _mm256_load_ps(p) }
        }
    }
    impl Load256 for i16 {
        #[inline(always)]
        unsafe fn load8(p: *const i16) -> __m256 {
            // SAFETY: caller contract.
            unsafe {
                _mm256_cvtepi32_ps(_mm256_cvtepi16_epi32(_mm_load_si128(p as *const __m128i)))
            }
        }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn reduce32_avx512(a0: __m512, a1: __m512) -> f32 {
        let t = _mm512_add_ps(a0, a1);
        let lo = _mm512_castps512_ps256(t);
        let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(t)));
        reduce8_avx(_mm256_add_ps(lo, hi))
    }

    #[target_feature(enable = "avx2")]
    unsafe fn reduce32_avx2(a0: __m256, a1: __m256, a2: __m256, a3: __m256) -> f32 {
        reduce8_avx(_mm256_add_ps(_mm256_add_ps(a0, a2), _mm256_add_ps(a1, a3)))
    }

    /// AVX-512 float path for rows `r0..r1`; 4 rows x 2 accumulators in flight.
    ///
    /// # Safety
    /// AVX-512F must be available; `x.len() == w.n_cols`; `out.len() == r1 - r0`.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn float_rows_avx512<W: Load512>(
        w: &Weights,
        r0: usize,
        r1: usize,
        x: &[f32],
        out: &mut [f32],
    ) {
        let n = w.n_cols;
        let st = w.stride;
        let base = w.data.ptr::<W>();
        let xp = x.as_ptr();
        let nfull = n / 32;
        let rem = n % 32;
        let m0: __mmask16 = if rem >= 16 {
            0xffff
        } else {
            ((1u32 << rem) - 1) as u16
        };
        let m1: __mmask16 = if rem > 16 {
            ((1u32 << (rem - 16)) - 1) as u16
        } else {
            0
        };
        let mut r = r0;
        // SAFETY (whole body): rows r < n_rows have `stride >= 32 * (nfull + 1)` readable,
        // 64-byte aligned elements; x is read at j < n only (masked tail).
        unsafe {
            while r + 4 <= r1 {
                let p0 = base.add(r * st);
                let p1 = p0.add(st);
                let p2 = p1.add(st);
                let p3 = p2.add(st);
                let z = _mm512_setzero_ps();
                let (mut a00, mut a01, mut a10, mut a11) = (z, z, z, z);
                let (mut a20, mut a21, mut a30, mut a31) = (z, z, z, z);
                for b in 0..=nfull {
                    let c = b * 32;
                    let (x0, x1) = if b < nfull {
                        (_mm512_loadu_ps(xp.add(c)), _mm512_loadu_ps(xp.add(c + 16)))
                    } else if rem > 0 {
                        (
                            _mm512_maskz_loadu_ps(m0, xp.add(c)),
                            _mm512_maskz_loadu_ps(m1, xp.add(c + 16)),
                        )
                    } else {
                        break;
                    };
                    a00 = _mm512_fmadd_ps(W::load16(p0.add(c)), x0, a00);
                    a01 = _mm512_fmadd_ps(W::load16(p0.add(c + 16)), x1, a01);
                    a10 = _mm512_fmadd_ps(W::load16(p1.add(c)), x0, a10);
                    a11 = _mm512_fmadd_ps(W::load16(p1.add(c + 16)), x1, a11);
                    a20 = _mm512_fmadd_ps(W::load16(p2.add(c)), x0, a20);
                    a21 = _mm512_fmadd_ps(W::load16(p2.add(c + 16)), x1, a21);
                    a30 = _mm512_fmadd_ps(W::load16(p3.add(c)), x0, a30);
                    a31 = _mm512_fmadd_ps(W::load16(p3.add(c + 16)), x1, a31);
                }
                let o = r - r0;
                out[o] = reduce32_avx512(a00, a01) * w.scales[r];
                out[o + 1] = reduce32_avx512(a10, a11) * w.scales[r + 1];
                out[o + 2] = reduce32_avx512(a20, a21) * w.scales[r + 2];
                out[o + 3] = reduce32_avx512(a30, a31) * w.scales[r + 3];
                r += 4;
            }
            while r < r1 {
                let p0 = base.add(r * st);
                let (mut a00, mut a01) = (_mm512_setzero_ps(), _mm512_setzero_ps());
                for b in 0..=nfull {
                    let c = b * 32;
                    let (x0, x1) = if b < nfull {
                        (_mm512_loadu_ps(xp.add(c)), _mm512_loadu_ps(xp.add(c + 16)))
                    } else if rem > 0 {
                        (
                            _mm512_maskz_loadu_ps(m0, xp.add(c)),
                            _mm512_maskz_loadu_ps(m1, xp.add(c + 16)),
                        )
                    } else {
                        break;
                    };
                    a00 = _mm512_fmadd_ps(W::load16(p0.add(c)), x0, a00);
                    a01 = _mm512_fmadd_ps(W::load16(p0.add(c + 16)), x1, a01);
                }
                out[r - r0] = reduce32_avx512(a00, a01) * w.scales[r];
                r += 1;
            }
        }
    }

    /// Loads 8 fp32 inputs at `p`, of which only the first `k` (0..=8) are read.
    #[target_feature(enable = "avx2")]
    unsafe fn load_x8_masked(p: *const f32, k: usize) -> __m256 {
        let idx = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let m = _mm256_cmpgt_epi32(_mm256_set1_epi32(k as i32), idx);
        // SAFETY: lanes with a clear mask bit are not accessed.
        unsafe { _mm256_maskload_ps(p, m) }
    }

    /// Bytes ahead of the current column block at which the AVX2 float kernel prefetches
    /// each of its row streams (into L1): 8 blocks of 32 fp32 weights, 16 of int16.
    const PREFETCH_BYTES: usize = 1024;

    /// Rows `r .. r + NR` of the AVX2 float path: `NR` rows x 4 accumulators of 8 lanes (the
    /// canonical 32 virtual lanes of each row), one fp32 input vector load shared by the `NR`
    /// rows, a software prefetch of every row stream `PREFETCH_BYTES` ahead. Returns the
    /// unscaled row sums.
    ///
    /// # Safety
    /// AVX2 and FMA must be available; rows `r .. r + NR` exist; `xp` points to `n` floats,
    /// `n = 32 * nfull + rem`, `rem < 32`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn float_group_avx2<W: Load256, const NR: usize>(
        w: &Weights,
        r: usize,
        xp: *const f32,
        nfull: usize,
        rem: usize,
    ) -> [f32; NR] {
        let st = w.stride;
        let base = w.data.ptr::<W>();
        let lines = (32 * size_of::<W>()).div_ceil(64);
        // SAFETY (whole body): each row has `stride >= 32 * (nfull + 1)` readable, 64-byte
        // aligned elements when `rem > 0` (`32 * nfull` otherwise); x is read at j < n only
        // (masked tail); prefetches never fault.
        unsafe {
            let p: [*const W; NR] = std::array::from_fn(|i| base.add((r + i) * st));
            let z = _mm256_setzero_ps();
            let mut a = [[z; 4]; NR];
            for bl in 0..nfull {
                let c = bl * 32;
                for i in 0..NR {
                    let q = (p[i].add(c) as *const i8).add(PREFETCH_BYTES);
                    for l in 0..lines {
                        _mm_prefetch::<_MM_HINT_T0>(q.add(64 * l));
                    }
                }
                for k in 0..4 {
                    let xk = _mm256_loadu_ps(xp.add(c + 8 * k));
                    for i in 0..NR {
                        a[i][k] = _mm256_fmadd_ps(W::load8(p[i].add(c + 8 * k)), xk, a[i][k]);
                    }
                }
            }
            if rem > 0 {
                let c = nfull * 32;
                for k in 0..4 {
                    let kk = rem.saturating_sub(8 * k).min(8);
                    let xk = load_x8_masked(xp.add(c + 8 * k), kk);
                    for i in 0..NR {
                        a[i][k] = _mm256_fmadd_ps(W::load8(p[i].add(c + 8 * k)), xk, a[i][k]);
                    }
                }
            }
            std::array::from_fn(|i| reduce32_avx2(a[i][0], a[i][1], a[i][2], a[i][3]))
        }
    }

    /// AVX2 float path for rows `r0..r1`: groups of 4 rows x 4 accumulators (16 ymm
    /// accumulators, each fp32 input vector loaded once per 4 rows), then 2- and 1-row tails;
    /// the same per-lane FMA order as the scalar reference, so the results are bit-identical.
    /// At 848 x 6456 fp32 on one Zen 3 core this streams ~16 % faster than 2 rows per pass
    /// (the `mvm_fp32` example); software prefetch adds ~2 % there.
    ///
    /// # Safety
    /// AVX2 and FMA must be available; `x.len() == w.n_cols`; `out.len() == r1 - r0`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn float_rows_avx2<W: Load256>(
        w: &Weights,
        r0: usize,
        r1: usize,
        x: &[f32],
        out: &mut [f32],
    ) {
        const NR: usize = 4;
        let n = w.n_cols;
        let xp = x.as_ptr();
        let nfull = n / 32;
        let rem = n % 32;
        let mut r = r0;
        // SAFETY: rows r0..r1 exist (caller contract), `x` holds n floats.
        unsafe {
            while r + NR <= r1 {
                let v = float_group_avx2::<W, NR>(w, r, xp, nfull, rem);
                for i in 0..NR {
                    out[r - r0 + i] = v[i] * w.scales[r + i];
                }
                r += NR;
            }
            if r + 2 <= r1 {
                let v = float_group_avx2::<W, 2>(w, r, xp, nfull, rem);
                out[r - r0] = v[0] * w.scales[r];
                out[r - r0 + 1] = v[1] * w.scales[r + 1];
                r += 2;
            }
            if r < r1 {
                let v = float_group_avx2::<W, 1>(w, r, xp, nfull, rem);
                out[r - r0] = v[0] * w.scales[r];
            }
        }
    }
}

// ------------------------------------------------------------------------------------------
// Integer path (I8 weights x I16 input), exact.
// ------------------------------------------------------------------------------------------

/// Final scaling of an exact integer dot product (shared by every variant).
#[inline(always)]
fn int_epilogue(acc: i64, row_scale: f32, xdq: f64) -> f32 {
    (acc as f64 * (row_scale as f64 * xdq)) as f32
}

fn i8_rows_scalar(w: &Weights, r0: usize, r1: usize, xq: &[i16], xdq: f64, out: &mut [f32]) {
    let data = w.data.as_slice::<i8>();
    for (r, o) in (r0..r1).zip(out.iter_mut()) {
        let row = &data[r * w.stride..(r + 1) * w.stride];
        let acc: i64 = row.iter().zip(xq).map(|(&a, &b)| a as i64 * b as i64).sum();
        *o = int_epilogue(acc, w.scales[r], xdq);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86_int {
    use super::*;

    #[target_feature(enable = "avx512f")]
    unsafe fn hsum_i32x2_i64(a: __m512i, b: __m512i) -> i64 {
        let lo = _mm512_add_epi64(
            _mm512_cvtepi32_epi64(_mm512_castsi512_si256(a)),
            _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(a)),
        );
        let hi = _mm512_add_epi64(
            _mm512_cvtepi32_epi64(_mm512_castsi512_si256(b)),
            _mm512_cvtepi32_epi64(_mm512_extracti64x4_epi64::<1>(b)),
        );
        _mm512_reduce_add_epi64(_mm512_add_epi64(lo, hi))
    }

    /// One 64-column step of `acc += w(64 x i8) . x(64 x i16)`, 2 accumulators.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn step_bw(p: *const i8, x0: __m512i, x1: __m512i, a0: &mut __m512i, a1: &mut __m512i) {
        // SAFETY: caller guarantees 64 readable, 64-byte aligned bytes at p.
        unsafe {
            let w0 = _mm512_cvtepi8_epi16(_mm256_load_si256(p as *const __m256i));
            let w1 = _mm512_cvtepi8_epi16(_mm256_load_si256(p.add(32) as *const __m256i));
            *a0 = _mm512_add_epi32(*a0, _mm512_madd_epi16(w0, x0));
            *a1 = _mm512_add_epi32(*a1, _mm512_madd_epi16(w1, x1));
        }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    #[inline]
    unsafe fn step_vnni(
        p: *const i8,
        x0: __m512i,
        x1: __m512i,
        a0: &mut __m512i,
        a1: &mut __m512i,
    ) {
        // SAFETY: caller guarantees 64 readable, 64-byte aligned bytes at p.
        unsafe {
            let w0 = _mm512_cvtepi8_epi16(_mm256_load_si256(p as *const __m256i));
            let w1 = _mm512_cvtepi8_epi16(_mm256_load_si256(p.add(32) as *const __m256i));
            *a0 = _mm512_dpwssd_epi32(*a0, w0, x0);
            *a1 = _mm512_dpwssd_epi32(*a1, w1, x1);
        }
    }

    macro_rules! i8_rows_avx512_impl {
        ($name:ident, $feat:literal, $step:ident) => {
            /// AVX-512 integer path for rows `r0..r1`, 4 rows in flight.
            ///
            /// # Safety
            /// The named target features must be available; `xq.len() >= w.stride` with zeros
            /// past `n_cols`; `out.len() == r1 - r0`.
            #[target_feature(enable = $feat)]
            pub(super) unsafe fn $name(
                w: &Weights,
                r0: usize,
                r1: usize,
                xq: &[i16],
                xdq: f64,
                out: &mut [f32],
            ) {
                let st = w.stride;
                let base = w.data.ptr::<i8>();
                let xp = xq.as_ptr();
                let nb = st / 64;
                let chunk = INT_CHUNK_COLS / 64;
                let mut r = r0;
                // SAFETY (whole body): rows have `stride` readable aligned bytes, xq has
                // `stride` readable aligned i16 (it is an AlignedBuf).
                unsafe {
                    while r + 4 <= r1 {
                        let p = [
                            base.add(r * st),
                            base.add((r + 1) * st),
                            base.add((r + 2) * st),
                            base.add((r + 3) * st),
                        ];
                        let mut tot = [0i64; 4];
                        let mut b0 = 0;
                        while b0 < nb {
                            let b1 = (b0 + chunk).min(nb);
                            let z = _mm512_setzero_si512();
                            let mut a = [[z; 2]; 4];
                            for b in b0..b1 {
                                let c = b * 64;
                                let x0 = _mm512_load_si512(xp.add(c) as *const _);
                                let x1 = _mm512_load_si512(xp.add(c + 32) as *const _);
                                for k in 0..4 {
                                    let [ref mut u, ref mut v] = a[k];
                                    $step(p[k].add(c), x0, x1, u, v);
                                }
                            }
                            for k in 0..4 {
                                tot[k] += hsum_i32x2_i64(a[k][0], a[k][1]);
                            }
                            b0 = b1;
                        }
                        for k in 0..4 {
                            out[r - r0 + k] = int_epilogue(tot[k], w.scales[r + k], xdq);
                        }
                        r += 4;
                    }
                    while r < r1 {
                        let p0 = base.add(r * st);
                        let mut tot = 0i64;
                        let mut b0 = 0;
                        while b0 < nb {
                            let b1 = (b0 + chunk).min(nb);
                            let mut u = _mm512_setzero_si512();
                            let mut v = _mm512_setzero_si512();
                            for b in b0..b1 {
                                let c = b * 64;
                                let x0 = _mm512_load_si512(xp.add(c) as *const _);
                                let x1 = _mm512_load_si512(xp.add(c + 32) as *const _);
                                $step(p0.add(c), x0, x1, &mut u, &mut v);
                            }
                            tot += hsum_i32x2_i64(u, v);
                            b0 = b1;
                        }
                        out[r - r0] = int_epilogue(tot, w.scales[r], xdq);
                        r += 1;
                    }
                }
            }
        };
    }

    i8_rows_avx512_impl!(i8_rows_avx512bw, "avx512f,avx512bw", step_bw);
    i8_rows_avx512_impl!(i8_rows_avx512vnni, "avx512f,avx512bw,avx512vnni", step_vnni);

    #[target_feature(enable = "avx2")]
    unsafe fn hsum_i32x2_i64_avx2(a: __m256i, b: __m256i) -> i64 {
        let s = _mm256_add_epi64(
            _mm256_add_epi64(
                _mm256_cvtepi32_epi64(_mm256_castsi256_si128(a)),
                _mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(a)),
            ),
            _mm256_add_epi64(
                _mm256_cvtepi32_epi64(_mm256_castsi256_si128(b)),
                _mm256_cvtepi32_epi64(_mm256_extracti128_si256::<1>(b)),
            ),
        );
        let mut l = [0i64; 4];
        // SAFETY: 32-byte store into a 4 x i64 array.
        unsafe { _mm256_storeu_si256(l.as_mut_ptr() as *mut __m256i, s) };
        l[0] + l[1] + l[2] + l[3]
    }

    /// AVX2 integer path for rows `r0..r1`, 2 rows in flight.
    ///
    /// # Safety
    /// AVX2 must be available; as for the AVX-512 variant otherwise.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn i8_rows_avx2(
        w: &Weights,
        r0: usize,
        r1: usize,
        xq: &[i16],
        xdq: f64,
        out: &mut [f32],
    ) {
        let st = w.stride;
        let base = w.data.ptr::<i8>();
        let xp = xq.as_ptr();
        let nb = st / 64;
        let chunk = INT_CHUNK_COLS / 64;
        let mut r = r0;
        // SAFETY (whole body): as in the AVX-512 variant.
        unsafe {
            let step =
                |p: *const i8, c: usize, xs: &[__m256i; 4], a0: &mut __m256i, a1: &mut __m256i| {
                    let w0 = _mm256_cvtepi8_epi16(_mm_load_si128(p.add(c) as *const __m128i));
                    let w1 = _mm256_cvtepi8_epi16(_mm_load_si128(p.add(c + 16) as *const __m128i));
                    let w2 = _mm256_cvtepi8_epi16(_mm_load_si128(p.add(c + 32) as *const __m128i));
                    let w3 = _mm256_cvtepi8_epi16(_mm_load_si128(p.add(c + 48) as *const __m128i));
                    *a0 = _mm256_add_epi32(*a0, _mm256_madd_epi16(w0, xs[0]));
                    *a1 = _mm256_add_epi32(*a1, _mm256_madd_epi16(w1, xs[1]));
                    *a0 = _mm256_add_epi32(*a0, _mm256_madd_epi16(w2, xs[2]));
                    *a1 = _mm256_add_epi32(*a1, _mm256_madd_epi16(w3, xs[3]));
                };
            let load_x = |c: usize| -> [__m256i; 4] {
                [
                    _mm256_load_si256(xp.add(c) as *const __m256i),
                    _mm256_load_si256(xp.add(c + 16) as *const __m256i),
                    _mm256_load_si256(xp.add(c + 32) as *const __m256i),
                    _mm256_load_si256(xp.add(c + 48) as *const __m256i),
                ]
            };
            while r + 2 <= r1 {
                let p0 = base.add(r * st);
                let p1 = p0.add(st);
                let mut t0 = 0i64;
                let mut t1 = 0i64;
                let mut b0 = 0;
                while b0 < nb {
                    let b1 = (b0 + chunk).min(nb);
                    let z = _mm256_setzero_si256();
                    let (mut a0, mut a1, mut c0, mut c1) = (z, z, z, z);
                    for b in b0..b1 {
                        let c = b * 64;
                        let xs = load_x(c);
                        step(p0, c, &xs, &mut a0, &mut a1);
                        step(p1, c, &xs, &mut c0, &mut c1);
                    }
                    t0 += hsum_i32x2_i64_avx2(a0, a1);
                    t1 += hsum_i32x2_i64_avx2(c0, c1);
                    b0 = b1;
                }
                out[r - r0] = int_epilogue(t0, w.scales[r], xdq);
                out[r - r0 + 1] = int_epilogue(t1, w.scales[r + 1], xdq);
                r += 2;
            }
            while r < r1 {
                let p0 = base.add(r * st);
                let mut t0 = 0i64;
                let mut b0 = 0;
                while b0 < nb {
                    let b1 = (b0 + chunk).min(nb);
                    let (mut a0, mut a1) = (_mm256_setzero_si256(), _mm256_setzero_si256());
                    for b in b0..b1 {
                        let c = b * 64;
                        let xs = load_x(c);
                        step(p0, c, &xs, &mut a0, &mut a1);
                    }
                    t0 += hsum_i32x2_i64_avx2(a0, a1);
                    b0 = b1;
                }
                out[r - r0] = int_epilogue(t0, w.scales[r], xdq);
                r += 1;
            }
        }
    }
}

// ------------------------------------------------------------------------------------------
// Dispatch.
// ------------------------------------------------------------------------------------------

/// Computes rows `r0..r1` into `out` (`out.len() == r1 - r0`). `x` is the fp32 input,
/// `xq`/`xdq` the quantised input and its dequantisation step (I8 only).
fn compute_rows(
    w: &Weights,
    isa: Tier,
    r0: usize,
    r1: usize,
    x: &[f32],
    xq: &[i16],
    xdq: f64,
    out: &mut [f32],
) {
    debug_assert!(r0 <= r1 && r1 <= w.n_rows && out.len() == r1 - r0 && x.len() == w.n_cols);
    debug_assert!(xq.len() >= w.stride);
    match (w.precision, isa) {
        #[cfg(target_arch = "x86_64")]
        (Precision::F32, Tier::Avx512 | Tier::Avx512Vnni) => unsafe {
            x86_float::float_rows_avx512::<f32>(w, r0, r1, x, out)
        },
        #[cfg(target_arch = "x86_64")]
        (Precision::I16, Tier::Avx512 | Tier::Avx512Vnni) => unsafe {
            x86_float::float_rows_avx512::<i16>(w, r0, r1, x, out)
        },
        #[cfg(target_arch = "x86_64")]
        (Precision::F32, Tier::Avx2) => unsafe {
            x86_float::float_rows_avx2::<f32>(w, r0, r1, x, out)
        },
        #[cfg(target_arch = "x86_64")]
        (Precision::I16, Tier::Avx2) => unsafe {
            x86_float::float_rows_avx2::<i16>(w, r0, r1, x, out)
        },
        #[cfg(target_arch = "x86_64")]
        (Precision::I8, Tier::Avx512Vnni) => unsafe {
            x86_int::i8_rows_avx512vnni(w, r0, r1, xq, xdq, out)
        },
        #[cfg(target_arch = "x86_64")]
        (Precision::I8, Tier::Avx512) => unsafe {
            x86_int::i8_rows_avx512bw(w, r0, r1, xq, xdq, out)
        },
        #[cfg(target_arch = "x86_64")]
        (Precision::I8, Tier::Avx2) => unsafe { x86_int::i8_rows_avx2(w, r0, r1, xq, xdq, out) },
        (Precision::F32, _) => float_rows_scalar::<f32>(w, r0, r1, x, out),
        (Precision::I16, _) => float_rows_scalar::<i16>(w, r0, r1, x, out),
        (Precision::I8, _) => i8_rows_scalar(w, r0, r1, xq, xdq, out),
    }
}

// ------------------------------------------------------------------------------------------
// FastMvm: storage + scratch + optional persistent worker.
// ------------------------------------------------------------------------------------------

/// Rows per work block (the unit of work sharing and of the pass order).
const BLK: usize = 16;
/// Bits of the block indices in the packed claim word (`gen:20 | front:22 | back:22`).
const CLAIM_BITS: u32 = 22;
const CLAIM_MASK: u64 = (1 << CLAIM_BITS) - 1;
const GEN_MASK: u64 = (1 << (64 - 2 * CLAIM_BITS)) - 1;

fn pack(gen: u64, front: usize, back: usize) -> u64 {
    ((gen & GEN_MASK) << (2 * CLAIM_BITS)) | ((front as u64) << CLAIM_BITS) | back as u64
}

fn unpack(v: u64) -> (u64, usize, usize) {
    (
        v >> (2 * CLAIM_BITS),
        ((v >> CLAIM_BITS) & CLAIM_MASK) as usize,
        (v & CLAIM_MASK) as usize,
    )
}

/// The work-sharing word of one call of `nb` blocks: its generation and the range
/// `front..back` of blocks not yet claimed, packed in one atomic. The caller claims from the
/// front, the worker from the back; a claim of another generation fails, so a late thread
/// never takes part in a call other than the one it read. Public for the MVM benches (which
/// share their passes the same way); not part of the reconstructor's API.
#[doc(hidden)]
#[derive(Debug)]
pub struct BlockClaims(AtomicU64);

impl Default for BlockClaims {
    fn default() -> Self {
        BlockClaims(AtomicU64::new(pack(0, 0, 0)))
    }
}

impl BlockClaims {
    /// Opens call `gen` with blocks `0..nb` unclaimed.
    pub fn open(&self, gen: u64, nb: usize) {
        self.0.store(pack(gen, 0, nb), Ordering::SeqCst);
    }

    /// Claims the next block of call `gen` from the front or the back, if one is left.
    pub fn claim(&self, gen: u64, front: bool) -> Option<usize> {
        let mut cur = self.0.load(Ordering::Acquire);
        loop {
            let (g, f, b) = unpack(cur);
            if g != gen & GEN_MASK || f >= b {
                return None;
            }
            let (next, k) = if front {
                (pack(gen, f + 1, b), f)
            } else {
                (pack(gen, f, b - 1), b - 1)
            };
            match self
                .0
                .compare_exchange_weak(cur, next, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => return Some(k),
                Err(v) => cur = v,
            }
        }
    }

    /// Makes every unclaimed block of call `gen` (of `nb` blocks) unclaimable; returns the
    /// number of blocks claimed from the back.
    pub fn close(&self, gen: u64, nb: usize) -> usize {
        let mut cur = self.0.load(Ordering::Acquire);
        loop {
            let (g, f, b) = unpack(cur);
            if g != gen & GEN_MASK {
                return 0;
            }
            if f >= b {
                return nb - b;
            }
            match self.0.compare_exchange_weak(
                cur,
                pack(gen, b, b),
                Ordering::AcqRel,
                Ordering::Acquire,
            ) {
                Ok(_) => return nb - b,
                Err(v) => cur = v,
            }
        }
    }
}

/// State shared with the worker thread.
///
/// Work sharing: the `nb` blocks of `BLK` rows of one call are numbered logically `0..nb`; the
/// caller claims logical blocks from the front, the worker from the back, through one packed
/// atomic word that also carries the call's generation, so a late worker can never claim
/// (hence never touch the buffers of) a call other than the one it read. If the worker is
/// slow to wake up or descheduled, the caller simply computes more blocks itself.
///
/// Pass order: even calls map logical block `k` to physical block `k`; odd calls to
/// `(m - 1 - k) mod nb`, `m` being the number of blocks the caller took in the last even call.
/// Each thread thus starts a call where it ended the previous one, on the rows it touched last,
/// and reuses the part of `R` that is still in its core's L2 cache (with a fixed order an
/// LRU-like cache smaller than the data never hits). Results do not depend on the order.
struct Inner {
    w: Weights,
    isa: Tier,
    /// Number of blocks.
    nb: usize,
    /// Quantised input (I8), `stride` elements, zero past `n_cols`. Written only by the caller
    /// of `apply` while it holds `busy` and the worker has no claim; read by both during a call.
    xq: UnsafeCell<AlignedBuf>,
    /// Held by the one `apply` in progress.
    busy: AtomicBool,
    alternate: bool,
    /// Generation of the current call (written by the caller of `apply` only).
    seq: AtomicU64,
    /// Claim word of the current call.
    claims: BlockClaims,
    /// Blocks completed by the worker in the current call.
    worker_done: AtomicUsize,
    /// Blocks the caller took in the last even call (`m` above).
    meet: AtomicUsize,
    stop: AtomicBool,
    sleeping: AtomicBool,
    job_x: AtomicPtr<f32>,
    job_out: AtomicPtr<f32>,
    job_xdq: AtomicU64,
    job_m: AtomicUsize,
    spin: Duration,
    /// Statistics: blocks computed in all calls, by the worker / by both threads.
    stat_worker_blocks: AtomicU64,
    stat_blocks: AtomicU64,
}

// SAFETY: the only non-Sync field is `xq`, whose accesses are serialised by `busy` and the
// claim protocol (written only while the worker holds no claim of a live call).
unsafe impl Sync for Inner {}

/// One call's parameters, as read by a thread that holds a claim of it.
#[derive(Clone, Copy)]
struct Job {
    x: *const f32,
    out: *mut f32,
    xdq: f64,
    odd: bool,
    m: usize,
}

impl Inner {
    /// Computes logical block `k` of `job`.
    ///
    /// # Safety
    /// `job.x` must point to `n_cols` readable floats and `job.out` to `n_rows` writable ones
    /// of which no one else accesses the rows of this block; `xq` must be stable.
    unsafe fn run_block(&self, k: usize, job: &Job) {
        let nb = self.nb;
        let p = if job.odd {
            (job.m + nb - 1 - k) % nb
        } else {
            k
        };
        let r0 = p * BLK;
        let r1 = (r0 + BLK).min(self.w.n_rows);
        // SAFETY: caller contract; the block's rows are disjoint from every other block's.
        unsafe {
            let x = std::slice::from_raw_parts(job.x, self.w.n_cols);
            let out = std::slice::from_raw_parts_mut(job.out.add(r0), r1 - r0);
            let xq = (*self.xq.get()).as_slice::<i16>();
            compute_rows(&self.w, self.isa, r0, r1, x, xq, job.xdq, out);
        }
    }

    fn worker_loop(self: Arc<Self>) {
        let mut last = 0u64;
        loop {
            let mut t0 = Instant::now();
            let mut spins = 0u32;
            let gen = loop {
                let s = self.seq.load(Ordering::Acquire);
                if s != last || self.stop.load(Ordering::Relaxed) {
                    break s;
                }
                std::hint::spin_loop();
                spins = spins.wrapping_add(1);
                if spins.is_multiple_of(4096) {
                    // Every ~10-20 us of spinning, give the core away if anything else is
                    // runnable on it (a no-op on an idle machine): on an oversubscribed machine
                    // a spinning worker would otherwise steal time from the caller.
                    std::thread::yield_now();
                }
                if spins.is_multiple_of(256) && t0.elapsed() >= self.spin {
                    self.sleeping.store(true, Ordering::SeqCst);
                    if self.seq.load(Ordering::SeqCst) == last && !self.stop.load(Ordering::SeqCst)
                    {
                        std::thread::park();
                    }
                    self.sleeping.store(false, Ordering::SeqCst);
                    t0 = Instant::now();
                }
            };
            if self.stop.load(Ordering::Acquire) {
                return;
            }
            last = gen;
            let mut job: Option<Job> = None;
            while let Some(k) = self.claims.claim(gen, false) {
                // A successful claim of `gen` proves that the caller of call `gen` has not
                // returned (it waits for every claimed block), so the job fields, published
                // before `seq`, are those of `gen`.
                let j = *job.get_or_insert_with(|| {
                    let m = self.job_m.load(Ordering::Acquire);
                    Job {
                        x: self.job_x.load(Ordering::Acquire),
                        out: self.job_out.load(Ordering::Acquire),
                        xdq: f64::from_bits(self.job_xdq.load(Ordering::Acquire)),
                        odd: m != 0,
                        m,
                    }
                });
                // SAFETY: see above; the claimed block is ours alone.
                unsafe { self.run_block(k, &j) };
                self.worker_done.fetch_add(1, Ordering::Release);
            }
        }
    }
}

struct Worker {
    handle: Option<JoinHandle<()>>,
}

/// Pre-allocated real-time applier of `out = R s` (see the module docs).
pub struct FastMvm {
    inner: Arc<Inner>,
    worker: Option<Worker>,
    threads: usize,
}

impl std::fmt::Debug for FastMvm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FastMvm")
            .field("n_rows", &self.inner.w.n_rows)
            .field("n_cols", &self.inner.w.n_cols)
            .field("precision", &self.inner.w.precision)
            .field("isa", &self.inner.isa)
            .field("threads", &self.threads)
            .finish()
    }
}

/// Ends a call on every exit path (panics included): closes the claims of the call, waits
/// for the worker's claimed blocks (so that it never outlives the borrows of `s` and `out`),
/// and releases `busy`.
struct CallGuard<'a> {
    inner: &'a Inner,
    worker: Option<&'a JoinHandle<()>>,
    gen: Option<u64>,
}

impl CallGuard<'_> {
    fn finish(&mut self) -> Result<()> {
        let Some(gen) = self.gen.take() else {
            return Ok(());
        };
        let claimed = self.inner.claims.close(gen, self.inner.nb);
        let st = &self.inner;
        st.stat_worker_blocks
            .fetch_add(claimed as u64, Ordering::Relaxed);
        st.stat_blocks.fetch_add(st.nb as u64, Ordering::Relaxed);
        let t0 = Instant::now();
        let mut spins = 0u32;
        while self.inner.worker_done.load(Ordering::Acquire) < claimed {
            std::hint::spin_loop();
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && t0.elapsed() > Duration::from_micros(50) {
                if self.worker.is_none_or(|h| h.is_finished()) {
                    // The worker died inside a block (a bug): do not wait forever.
                    return Err(Error::value("threads", "the MVM worker thread has exited"));
                }
                std::thread::yield_now();
            }
        }
        Ok(())
    }
}

impl Drop for CallGuard<'_> {
    fn drop(&mut self) {
        let _ = self.finish();
        self.inner.busy.store(false, Ordering::Release);
    }
}

impl FastMvm {
    /// Builds the applier for `R` given row-major (`n_rows x n_cols`, `r[i * n_cols + j]`).
    /// Allocates everything `apply` needs.
    pub fn new(r: &[f32], n_rows: usize, n_cols: usize, opts: FastMvmOptions) -> Result<Self> {
        if !(opts.threads == 1 || opts.threads == 2) {
            return Err(Error::value(
                "threads",
                format!("must be 1 or 2, got {}", opts.threads),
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
        let isa = cpu::pick(cpu::VNNI_TIERS, isa);
        if n_rows.div_ceil(BLK) as u64 > CLAIM_MASK {
            return Err(Error::shape(
                "r",
                format!("at most {} rows", CLAIM_MASK as usize * BLK),
                n_rows,
            ));
        }
        let w = Weights::new(r, n_rows, n_cols, opts.precision)?;
        let xq = AlignedBuf::zeroed(w.stride * 2)?;
        let nb = n_rows.div_ceil(BLK);
        let threads = if nb >= 2 { opts.threads } else { 1 };
        let inner = Arc::new(Inner {
            w,
            isa,
            nb,
            xq: UnsafeCell::new(xq),
            busy: AtomicBool::new(false),
            alternate: opts.alternate,
            seq: AtomicU64::new(0),
            claims: BlockClaims::default(),
            worker_done: AtomicUsize::new(0),
            meet: AtomicUsize::new(nb.div_ceil(2)),
            stop: AtomicBool::new(false),
            sleeping: AtomicBool::new(false),
            job_x: AtomicPtr::new(std::ptr::null_mut()),
            job_out: AtomicPtr::new(std::ptr::null_mut()),
            job_xdq: AtomicU64::new(0),
            job_m: AtomicUsize::new(0),
            spin: opts.spin,
            stat_worker_blocks: AtomicU64::new(0),
            stat_blocks: AtomicU64::new(0),
        });
        let worker = if threads == 2 {
            let inn = Arc::clone(&inner);
            let handle = std::thread::Builder::new()
                .name("nlwfs-mvm-worker".into())
                .spawn(move || inn.worker_loop())
                .map_err(|e| {
                    Error::value("threads", format!("cannot spawn the worker thread: {e}"))
                })?;
            Some(Worker {
                handle: Some(handle),
            })
        } else {
            None
        };
        Ok(FastMvm {
            inner,
            worker,
            threads,
        })
    }

    /// `out = R s`. `s.len() == n_cols`, `out.len() == n_rows`. No heap allocation, no
    /// thread spawn, no lock.
    ///
    /// Errors: wrong lengths, a non-finite element in `s`, or a concurrent call on the same
    /// applier from another thread (one call at a time; build one applier per thread).
    pub fn apply(&self, s: &[f32], out: &mut [f32]) -> Result<()> {
        self.apply_overlapped(s, out, || ())
    }

    /// [`FastMvm::apply`], running `work` on the calling thread while the persistent worker
    /// (2 threads) already computes rows of `R s`; the caller joins in once `work` returns.
    /// With one thread `work` simply runs first. Use it to overlap the MVM with independent
    /// work of the same frame (the CNN of CNN+MVM). `work` runs only if the inputs are valid.
    pub fn apply_overlapped<T>(
        &self,
        s: &[f32],
        out: &mut [f32],
        work: impl FnOnce() -> T,
    ) -> Result<T> {
        let inner = &*self.inner;
        let w = &inner.w;
        if s.len() != w.n_cols {
            return Err(Error::shape("s", w.n_cols, s.len()));
        }
        if out.len() != w.n_rows {
            return Err(Error::shape("out", w.n_rows, out.len()));
        }
        if inner
            .busy
            .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
            .is_err()
        {
            return Err(Error::value("apply", "called concurrently on one FastMvm"));
        }
        let handle = self.worker.as_ref().and_then(|w| w.handle.as_ref());
        let mut guard = CallGuard {
            inner,
            worker: handle,
            gen: None,
        };
        let bits = max_abs_bits(inner.isa, s);
        if bits >= 0x7f80_0000 {
            return Err(Error::NonFinite("s"));
        }
        let mut xdq = 0.0f64;
        if w.precision == Precision::I8 {
            let maxabs = f32::from_bits(bits);
            let inv = XQ_MAX / maxabs;
            // SAFETY: we hold `busy` and the worker holds no claim of a live call (the previous
            // call waited for its claimed blocks), so this is the only access to `xq`.
            let xq = unsafe { (*inner.xq.get()).as_mut_slice::<i16>() };
            if maxabs > 0.0 && inv.is_finite() {
                quantise_input(inner.isa, s, inv, &mut xq[..w.n_cols]);
                xdq = 1.0 / inv as f64;
            } else {
                // All-zero (or below ~1e-34) input: the result is 0 to f32 precision.
                xq[..w.n_cols].fill(0);
            }
        }
        let nb = inner.nb;
        // Only the holder of `busy` writes `seq` and `meet`.
        let gen = inner.seq.load(Ordering::Relaxed).wrapping_add(1);
        let odd = inner.alternate && gen % 2 == 1;
        let m = if self.worker.is_some() {
            inner.meet.load(Ordering::Relaxed).clamp(1, nb)
        } else {
            nb
        };
        let job = Job {
            x: s.as_ptr(),
            out: out.as_mut_ptr(),
            xdq,
            odd,
            m,
        };
        if let Some(h) = handle {
            inner.worker_done.store(0, Ordering::Relaxed);
            inner.job_x.store(job.x as *mut f32, Ordering::Relaxed);
            inner.job_out.store(job.out, Ordering::Relaxed);
            inner.job_xdq.store(xdq.to_bits(), Ordering::Relaxed);
            // 0 (never a valid `m`) marks an even-order call.
            inner
                .job_m
                .store(if odd { m } else { 0 }, Ordering::Relaxed);
            inner.claims.open(gen, nb);
            guard.gen = Some(gen);
            inner.seq.store(gen, Ordering::SeqCst);
            if inner.sleeping.load(Ordering::SeqCst) {
                h.thread().unpark();
            }
            let t = work();
            let mut mine = 0;
            while let Some(k) = inner.claims.claim(gen, true) {
                // SAFETY: `s` and `out` are borrowed for the whole call and only accessed
                // through `job` from here on; the claimed block is ours alone.
                unsafe { inner.run_block(k, &job) };
                mine += 1;
            }
            if !odd {
                inner.meet.store(mine.clamp(1, nb), Ordering::Relaxed);
            }
            guard.finish()?;
            drop(guard);
            Ok(t)
        } else {
            let t = work();
            inner.seq.store(gen, Ordering::Relaxed);
            for k in 0..nb {
                // SAFETY: as above, single-threaded.
                unsafe { inner.run_block(k, &job) };
            }
            drop(guard);
            Ok(t)
        }
    }

    /// Rows of `R` (outputs).
    pub fn n_rows(&self) -> usize {
        self.inner.w.n_rows
    }
    /// Columns of `R` (inputs).
    pub fn n_cols(&self) -> usize {
        self.inner.w.n_cols
    }
    /// Storage precision.
    pub fn precision(&self) -> Precision {
        self.inner.w.precision
    }
    /// Kernel level in use.
    pub fn isa(&self) -> Tier {
        self.inner.isa
    }
    /// 1 or 2 (2 only when asked for and `n_rows > 16`).
    pub fn threads(&self) -> usize {
        self.threads
    }
    /// With 2 threads, the fraction of all row blocks so far computed by the worker thread
    /// (about 0.5 when it keeps up; lower when it is slow to wake or descheduled).
    pub fn worker_share(&self) -> f64 {
        let total = self.inner.stat_blocks.load(Ordering::Relaxed);
        let w = self.inner.stat_worker_blocks.load(Ordering::Relaxed);
        if total == 0 {
            0.0
        } else {
            w as f64 / total as f64
        }
    }
    /// Bytes of weight storage (padded rows).
    pub fn weight_bytes(&self) -> usize {
        self.inner.w.n_rows * self.inner.w.stride * self.inner.w.precision.bytes()
    }
    /// Per-row dequantisation scales (all 1 for F32).
    pub fn row_scales(&self) -> &[f32] {
        &self.inner.w.scales
    }
    /// The stored (dequantised) weight `R[i, j]`; `None` out of range.
    pub fn weight(&self, i: usize, j: usize) -> Option<f32> {
        let w = &self.inner.w;
        (i < w.n_rows && j < w.n_cols).then(|| w.get(i, j))
    }
    /// For F32 storage, row `i` of `R` (`n_cols` values); `None` otherwise or out of range.
    pub fn row_f32(&self, i: usize) -> Option<&[f32]> {
        let w = &self.inner.w;
        (w.precision == Precision::F32 && i < w.n_rows)
            .then(|| &w.data.as_slice::<f32>()[i * w.stride..i * w.stride + w.n_cols])
    }
    /// For F32 storage, `R` as a faer view (`n_rows x n_cols`, row stride = padded stride).
    pub fn as_mat_f32(&self) -> Option<faer::MatRef<'_, f32>> {
        let w = &self.inner.w;
        if w.precision != Precision::F32 {
            return None;
        }
        let data = &w.data.as_slice::<f32>()[..w.n_rows * w.stride];
        Some(faer::MatRef::from_row_major_slice_with_stride(
            &data[..(w.n_rows - 1) * w.stride + w.n_cols],
            w.n_rows,
            w.n_cols,
            w.stride,
        ))
    }
}

impl Drop for FastMvm {
    fn drop(&mut self) {
        if let Some(worker) = &mut self.worker {
            self.inner.stop.store(true, Ordering::SeqCst);
            if let Some(h) = worker.handle.take() {
                h.thread().unpark();
                let _ = h.join();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn rand_vec(rng: &mut ChaCha8Rng, n: usize, scale: f32) -> Vec<f32> {
        (0..n)
            .map(|_| (rng.random::<f32>() * 2.0 - 1.0) * scale)
            .collect()
    }

    fn opts(precision: Precision, isa: Tier, threads: usize) -> FastMvmOptions {
        FastMvmOptions {
            precision,
            threads,
            isa: Some(isa),
            ..FastMvmOptions::default()
        }
    }

    #[test]
    fn mvm_kernels_equal_scalar_fallback() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let isas = Tier::all_available();
        eprintln!("available kernel levels: {isas:?}");
        let shapes = [
            (1, 1),
            (3, 31),
            (5, 32),
            (7, 33),
            (9, 64),
            (13, 100),
            (17, 1000),
            (6, 8200),
            (40, 6456),
        ];
        for &(nr, nc) in &shapes {
            let r = rand_vec(&mut rng, nr * nc, 0.3);
            let mut s = rand_vec(&mut rng, nc, 2.0);
            // Exercise exact ties and extreme values of the input quantiser.
            s[0] = 2.0;
            if nc > 2 {
                s[1] = -2.0;
                s[2] = 2.0 * 0.5 / 32767.0;
            }
            for p in [Precision::F32, Precision::I16, Precision::I8] {
                let reference = FastMvm::new(&r, nr, nc, opts(p, Tier::Portable, 1)).unwrap();
                let mut want = vec![0.0f32; nr];
                reference.apply(&s, &mut want).unwrap();
                // Sanity of the reference itself against an f64 dot with the stored weights.
                for i in 0..nr {
                    let d: f64 = (0..nc)
                        .map(|j| reference.weight(i, j).unwrap() as f64 * s[j] as f64)
                        .sum();
                    let tol = 1e-5
                        * (0..nc)
                            .map(|j| (r[i * nc + j] * s[j]).abs() as f64)
                            .sum::<f64>()
                        + 1e-30;
                    let tol = if p == Precision::I8 { tol * 20.0 } else { tol };
                    assert!(
                        (want[i] as f64 - d).abs() <= tol,
                        "{p:?} {nr}x{nc} row {i}: {} vs {d}",
                        want[i]
                    );
                }
                for &isa in &isas {
                    for threads in [1, 2] {
                        let m = FastMvm::new(&r, nr, nc, opts(p, isa, threads)).unwrap();
                        let mut got = vec![f32::NAN; nr];
                        for _ in 0..2 {
                            m.apply(&s, &mut got).unwrap();
                            let same = got
                                .iter()
                                .zip(&want)
                                .all(|(a, b)| a.to_bits() == b.to_bits());
                            assert!(
                                same,
                                "{p:?} {isa:?} x{threads} {nr}x{nc}: {got:?} vs {want:?}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn mvm_input_scan_and_quantiser_equal_scalar() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        for n in [0usize, 1, 7, 15, 16, 17, 33, 1000] {
            let mut s = rand_vec(&mut rng, n, 5.0);
            if n > 3 {
                s[3] = -7.5;
            }
            let want = max_abs_bits_scalar(&s);
            let inv = if want == 0 {
                1.0
            } else {
                XQ_MAX / f32::from_bits(want)
            };
            let mut qw = vec![0i16; n];
            quantise_input_scalar(&s, inv, &mut qw);
            for isa in Tier::all_available() {
                assert_eq!(max_abs_bits(isa, &s), want, "{isa:?} n={n}");
                let mut q = vec![0i16; n];
                quantise_input(isa, &s, inv, &mut q);
                assert_eq!(q, qw, "{isa:?} n={n}");
            }
            if n > 3 {
                assert_eq!(f32::from_bits(want), 7.5);
                assert_eq!(qw[3], -32767);
            }
        }
    }

    #[test]
    fn mvm_apply_rejects_bad_input() {
        let r = vec![1.0f32; 12 * 5];
        for p in [Precision::F32, Precision::I16, Precision::I8] {
            for isa in Tier::all_available() {
                for threads in [1, 2] {
                    let m = FastMvm::new(&r, 12, 5, opts(p, isa, threads)).unwrap();
                    let mut out = vec![0.0; 12];
                    assert!(m.apply(&[1.0; 4], &mut out).is_err());
                    assert!(m.apply(&[1.0; 5], &mut out[..11]).is_err());
                    assert!(matches!(
                        m.apply(&[1.0, f32::NAN, 0.0, 0.0, 0.0], &mut out),
                        Err(Error::NonFinite(_))
                    ));
                    assert!(m
                        .apply(&[0.0, f32::INFINITY, 0.0, 0.0, 0.0], &mut out)
                        .is_err());
                    m.apply(&[0.0; 5], &mut out).unwrap();
                    assert!(out.iter().all(|&v| v == 0.0));
                    m.apply(&[1.0, 2.0, 0.0, 0.0, -1.0], &mut out).unwrap();
                    assert!(out.iter().all(|&v| (v - 2.0).abs() < 1e-3), "{p:?} {out:?}");
                }
            }
        }
        assert!(FastMvm::new(&r, 12, 4, FastMvmOptions::default()).is_err());
        assert!(FastMvm::new(&r, 0, 5, FastMvmOptions::default()).is_err());
        let mut bad = r.clone();
        bad[3] = f32::NAN;
        assert!(FastMvm::new(&bad, 12, 5, FastMvmOptions::default()).is_err());
        let o = FastMvmOptions {
            threads: 3,
            ..FastMvmOptions::default()
        };
        assert!(FastMvm::new(&r, 12, 5, o).is_err());
    }

    #[test]
    fn mvm_worker_stress_bit_identical() {
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let (nr, nc) = (100, 257);
        let r = rand_vec(&mut rng, nr * nc, 1.0);
        for p in [Precision::F32, Precision::I8] {
            let one = FastMvm::new(&r, nr, nc, opts(p, Tier::detect(), 1)).unwrap();
            for (spin_us, alternate) in [(0u64, true), (20, true), (2000, false)] {
                let o = FastMvmOptions {
                    precision: p,
                    threads: 2,
                    spin: Duration::from_micros(spin_us),
                    alternate,
                    ..FastMvmOptions::default()
                };
                let two = FastMvm::new(&r, nr, nc, o).unwrap();
                let mut a = vec![0.0; nr];
                let mut b = vec![0.0; nr];
                for call in 0..300 {
                    let s = rand_vec(&mut rng, nc, 1.0);
                    one.apply(&s, &mut a).unwrap();
                    b.fill(f32::NAN);
                    two.apply(&s, &mut b).unwrap();
                    let same = a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits());
                    assert!(same, "{p:?} spin {spin_us} call {call}");
                    if call % 50 == 7 {
                        std::thread::sleep(Duration::from_micros(200));
                    }
                }
                eprintln!(
                    "{p:?} spin {spin_us} us: worker share {:.2}",
                    two.worker_share()
                );
            }
        }
    }

    #[test]
    fn mvm_worker_parks_and_wakes() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let (nr, nc) = (64, 300);
        let r = rand_vec(&mut rng, nr * nc, 1.0);
        let s = rand_vec(&mut rng, nc, 1.0);
        let one = FastMvm::new(&r, nr, nc, FastMvmOptions::default()).unwrap();
        let o = FastMvmOptions {
            threads: 2,
            spin: Duration::from_micros(50),
            ..FastMvmOptions::default()
        };
        let two = FastMvm::new(&r, nr, nc, o).unwrap();
        assert_eq!(two.threads(), 2);
        let mut a = vec![0.0; nr];
        let mut b = vec![0.0; nr];
        one.apply(&s, &mut a).unwrap();
        for _ in 0..5 {
            std::thread::sleep(Duration::from_millis(3));
            b.fill(0.0);
            two.apply(&s, &mut b).unwrap();
            assert_eq!(a, b);
        }
    }
}
