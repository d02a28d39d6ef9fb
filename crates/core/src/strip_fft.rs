//! Batched FFTs over strips of [`LANES`] independent columns.
//!
//! A strip is `n` rows of [`LANES`] complex values in split format ([`Row`]: the real parts,
//! then the imaginary parts); row `r`, lane `l` is sample `r` of column `l`. [`StripFft`]
//! transforms every column of a strip at once, so each butterfly is a handful of vector adds and
//! multiplies across the lanes, with no shuffles and no transposes: the layout for transforming
//! the columns of a row-major array (gather `LANES` neighbouring columns into a strip).
//!
//! Algorithm: in-place radix-2 decimation in frequency, two stages fused per pass (radix 2^2:
//! three complex twiddle multiplications per four points), a final radix-2 pass when
//! `log2 n` is odd. The output is in bit-reversed order: bin `k` is at row
//! [`StripFft::slot`]`(k)`. Unnormalised, like rustfft: forward `X[k] = sum_j x[j] e^{-2 pi i jk/n}`,
//! inverse with `e^{+2 pi i jk/n}`. Explicit AVX-512 (one `__m512` per half row) and AVX2 + FMA
//! kernels chosen at run time, and a portable fallback; the twiddle products are fused
//! multiply-adds in all of them, so they give the same bits. Strips of 256 rows and more (64
//! KiB and more) run depth first after the first pass, so that the later passes stay in L1
//! (`cargo test -p nlwfs-core --release strip_fft_timing -- --ignored --nocapture`).

use crate::kernels::dispatched;

/// Columns per strip.
pub const LANES: usize = 16;

/// One row of a strip: `LANES` complex values, split into real and imaginary parts.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[repr(C, align(64))]
pub struct Row {
    /// Real parts.
    pub re: [f32; LANES],
    /// Imaginary parts.
    pub im: [f32; LANES],
}

/// A planned strip FFT of one power-of-two length and direction (immutable; share it).
#[derive(Debug, Clone)]
pub struct StripFft {
    n: usize,
    inverse: bool,
    /// Per fused pass of block size `s` (n, n/4, ...), for `j < s/4`: `W^j, W^2j, W^3j`
    /// (re, im interleaved), `W = e^{-+2 pi i / s}`.
    tw: Vec<[f32; 6]>,
    bitrev: Vec<u32>,
}

impl StripFft {
    /// Plan a transform of length `n` (a power of two, at least 2).
    ///
    /// # Panics
    /// If `n` is not a power of two of at least 2 (a programming error: lengths come from
    /// validated configurations).
    pub fn new(n: usize, inverse: bool) -> Self {
        assert!(n >= 2 && n.is_power_of_two(), "strip FFT length {n}");
        let sign = if inverse { 1.0 } else { -1.0 };
        let mut tw = Vec::new();
        let mut s = n;
        while s >= 4 {
            for j in 0..s / 4 {
                let mut t = [0f32; 6];
                for (m, pair) in t.chunks_exact_mut(2).enumerate() {
                    let ph = sign * std::f64::consts::TAU * ((m + 1) * j) as f64 / s as f64;
                    pair[0] = ph.cos() as f32;
                    pair[1] = ph.sin() as f32;
                }
                tw.push(t);
            }
            s /= 4;
        }
        let bits = n.trailing_zeros();
        let bitrev = (0..n as u32)
            .map(|k| k.reverse_bits() >> (32 - bits))
            .collect();
        StripFft {
            n,
            inverse,
            tw,
            bitrev,
        }
    }

    /// Transform length.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Always false (a plan has length >= 2).
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Whether this is the inverse (`e^{+...}`) transform.
    pub fn is_inverse(&self) -> bool {
        self.inverse
    }

    /// The row holding output bin `k` after [`StripFft::process`].
    #[inline]
    pub fn slot(&self, k: usize) -> usize {
        self.bitrev[k] as usize
    }

    /// Transform the columns of `data` (`n` rows) in place; the result is bit-reversed (see
    /// [`StripFft::slot`]). With `upper_zero` the input rows `n/2 ..` are taken as zero and
    /// not read (zero padding to twice the data length costs nothing).
    ///
    /// # Panics
    /// If `data.len() != n`.
    pub fn process(&self, data: &mut [Row], upper_zero: bool) {
        let prune = Prune {
            upper_zero,
            lower_half_out: false,
        };
        self.transform(None, data, prune);
    }

    /// The transform of [`StripFft::process`], read from `src` (`None`: `data` itself) and
    /// written to `data` (`n` rows), pruned as `prune` says. `src` holds the `n` input rows, or
    /// with `prune.upper_zero` only the `n / 2` nonzero ones; the vector kernels' first pass
    /// reads it directly (no copy). The bins computed have the same bits as without pruning.
    ///
    /// # Panics
    /// If `data.len() != n` or `src` has the wrong length.
    pub fn transform(&self, src: Option<&[Row]>, data: &mut [Row], prune: Prune) {
        assert_eq!(data.len(), self.n, "strip length");
        let len = if prune.upper_zero { self.n / 2 } else { self.n };
        if let Some(src) = src {
            assert_eq!(src.len(), len, "strip source length");
        }
        let (tw, inv, zero, half) = (
            &self.tw,
            self.inverse,
            prune.upper_zero,
            prune.lower_half_out,
        );
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::avx512() {
            // SAFETY: the CPU supports AVX-512F (checked just above); lengths checked.
            unsafe { avx512::strip_fft(src, data, tw, inv, zero, half) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::avx2() {
            // SAFETY: the CPU supports AVX2 and FMA (checked just above); lengths checked.
            unsafe { avx::strip_fft(src, data, tw, inv, zero, half) };
            return;
        }
        if let Some(src) = src {
            data[..len].copy_from_slice(src);
        }
        strip_fft(data, tw, inv, zero, half);
    }
}

/// What a [`StripFft::transform`] may skip.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Prune {
    /// The input rows `n/2 ..` are zero (not read).
    pub upper_zero: bool,
    /// Only the bins `k < n/2` are needed: the final radix-2 pass (odd `log2 n`) computes only
    /// them, and the rows of the other bins are left unspecified.
    pub lower_half_out: bool,
}

/// `(x * w)` for one lane, `w = (wr, wi)`, with fused multiply-adds (`fma(xr, wr, -xi wi)`,
/// `fma(xr, wi, xi wr)`): four operations where the vector kernels have FMA units, and the same
/// bits everywhere (a fused multiply-add rounds once, in hardware or in libm).
#[inline(always)]
fn cmul(xr: f32, xi: f32, wr: f32, wi: f32) -> (f32, f32) {
    (xr.mul_add(wr, -(xi * wi)), xr.mul_add(wi, xi * wr))
}

dispatched! {
    /// The portable strip FFT kernel (see [`StripFft::process`]); x86-64 CPUs with AVX run the
    /// explicit `avx` version instead.
    fn strip_fft(
        data: &mut [Row],
        tw: &[[f32; 6]],
        inverse: bool,
        upper_zero: bool,
        half_out: bool,
    ) {
        let n = data.len();
        let mut s = n;
        let mut off = 0;
        let mut first = true;
        while s >= 4 {
            let q = s / 4;
            let tws = &tw[off..off + q];
            match (inverse, first && upper_zero) {
                (false, false) => fused_pass::<false, false>(data, s, tws),
                (false, true) => fused_pass::<false, true>(data, s, tws),
                (true, false) => fused_pass::<true, false>(data, s, tws),
                (true, true) => fused_pass::<true, true>(data, s, tws),
            }
            off += q;
            s = q;
            first = false;
        }
        if s == 2 {
            if first && upper_zero {
                for pair in data.chunks_exact_mut(2) {
                    pair[1] = pair[0];
                }
            } else if half_out {
                for pair in data.chunks_exact_mut(2) {
                    let (x0, x1) = (pair[0], pair[1]);
                    let mut z = Row::default();
                    for l in 0..LANES {
                        z.re[l] = x0.re[l] + x1.re[l];
                        z.im[l] = x0.im[l] + x1.im[l];
                    }
                    pair[0] = z;
                }
            } else {
                for pair in data.chunks_exact_mut(2) {
                    let (x0, x1) = (pair[0], pair[1]);
                    let mut z = [Row::default(); 2];
                    for l in 0..LANES {
                        z[0].re[l] = x0.re[l] + x1.re[l];
                        z[0].im[l] = x0.im[l] + x1.im[l];
                        z[1].re[l] = x0.re[l] - x1.re[l];
                        z[1].im[l] = x0.im[l] - x1.im[l];
                    }
                    pair.copy_from_slice(&z);
                }
            }
        }
    }
}

/// One fused radix-2^2 pass with block size `s` (twiddles `tws`, `s / 4` of them). `INV`: the
/// inverse transform; `ZERO`: the rows `s/2 ..` of the (single) block are zero and not read.
#[inline(always)]
fn fused_pass<const INV: bool, const ZERO: bool>(data: &mut [Row], s: usize, tws: &[[f32; 6]]) {
    let q = s / 4;
    for blk in data.chunks_exact_mut(s) {
        let (h0, h1) = blk.split_at_mut(2 * q);
        let (r0, r1) = h0.split_at_mut(q);
        let (r2, r3) = h1.split_at_mut(q);
        for j in 0..q {
            let w = tws[j];
            // Work on copies (plain arrays), so that LLVM sees no aliasing and vectorises the
            // lane loop.
            let (a0, a1) = (r0[j], r1[j]);
            let (a2, a3) = if ZERO {
                (Row::default(), Row::default())
            } else {
                (r2[j], r3[j])
            };
            let mut z = [Row::default(); 4];
            for l in 0..LANES {
                let (ar, ai) = (a0.re[l] + a2.re[l], a0.im[l] + a2.im[l]);
                let (cr, ci) = (a0.re[l] - a2.re[l], a0.im[l] - a2.im[l]);
                let (br, bi) = (a1.re[l] + a3.re[l], a1.im[l] + a3.im[l]);
                let (dr, di) = (a1.re[l] - a3.re[l], a1.im[l] - a3.im[l]);
                // e = -i d (forward) or +i d (inverse).
                let (er, ei) = if INV { (-di, dr) } else { (di, -dr) };
                z[0].re[l] = ar + br;
                z[0].im[l] = ai + bi;
                (z[1].re[l], z[1].im[l]) = cmul(ar - br, ai - bi, w[2], w[3]);
                (z[2].re[l], z[2].im[l]) = cmul(cr + er, ci + ei, w[0], w[1]);
                (z[3].re[l], z[3].im[l]) = cmul(cr - er, ci - ei, w[4], w[5]);
            }
            r0[j] = z[0];
            r1[j] = z[1];
            r2[j] = z[2];
            r3[j] = z[3];
        }
    }
}

/// Explicit AVX2 + FMA version (`Row` = `LANES / 8` `__m256` of real parts and as many of
/// imaginary parts): the same operations in the same order as the portable code, so
/// bit-identical to it.
#[cfg(target_arch = "x86_64")]
mod avx {
    use super::{Row, LANES};
    use std::arch::x86_64::*;

    /// Half rows per row: the kernel works on one half row (8 lanes) at a time, so that the
    /// four rows of a butterfly fit the 16 ymm registers with their temporaries.
    const HALVES: usize = LANES / 8;

    /// Half `h` of a row as vectors.
    #[derive(Clone, Copy)]
    struct V {
        re: __m256,
        im: __m256,
    }

    /// # Safety
    /// `p` points to a valid `Row` (64-byte aligned), `h < HALVES`; AVX is enabled in the
    /// caller.
    #[inline(always)]
    unsafe fn load(p: *const Row, h: usize) -> V {
        let f = p as *const f32;
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm256_load_ps(f.add(8 * h)),
                im: _mm256_load_ps(f.add(LANES + 8 * h)),
            }
        }
    }

    /// # Safety
    /// As for `load`.
    #[inline(always)]
    unsafe fn store(p: *mut Row, h: usize, v: V) {
        let f = p as *mut f32;
        // SAFETY: see the function's contract.
        unsafe {
            _mm256_store_ps(f.add(8 * h), v.re);
            _mm256_store_ps(f.add(LANES + 8 * h), v.im);
        }
    }

    /// # Safety
    /// AVX is enabled in the caller.
    #[inline(always)]
    unsafe fn add(a: V, b: V) -> V {
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm256_add_ps(a.re, b.re),
                im: _mm256_add_ps(a.im, b.im),
            }
        }
    }

    /// # Safety
    /// AVX is enabled in the caller.
    #[inline(always)]
    unsafe fn sub(a: V, b: V) -> V {
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm256_sub_ps(a.re, b.re),
                im: _mm256_sub_ps(a.im, b.im),
            }
        }
    }

    /// `x * (wr + i wi) = (xr wr - xi wi, xr wi + xi wr)`, as the portable `cmul`.
    ///
    /// # Safety
    /// AVX is enabled in the caller.
    #[inline(always)]
    unsafe fn cmul(x: V, wr: __m256, wi: __m256) -> V {
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm256_fmsub_ps(x.re, wr, _mm256_mul_ps(x.im, wi)),
                im: _mm256_fmadd_ps(x.re, wi, _mm256_mul_ps(x.im, wr)),
            }
        }
    }

    /// `(-i d)` (forward) or `(+i d)` (inverse); negation flips the sign bit, as the portable
    /// `-x`.
    ///
    /// # Safety
    /// AVX is enabled in the caller.
    #[inline(always)]
    unsafe fn rot<const INV: bool>(d: V) -> V {
        // SAFETY: see the function's contract.
        unsafe {
            let sign = _mm256_set1_ps(-0.0);
            if INV {
                V {
                    re: _mm256_xor_ps(d.im, sign),
                    im: d.re,
                }
            } else {
                V {
                    re: d.im,
                    im: _mm256_xor_ps(d.re, sign),
                }
            }
        }
    }

    /// # Safety
    /// AVX is enabled in the caller.
    #[inline(always)]
    unsafe fn zero() -> V {
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm256_setzero_ps(),
                im: _mm256_setzero_ps(),
            }
        }
    }

    /// # Safety
    /// AVX is enabled in the caller.
    #[inline(always)]
    unsafe fn splat(x: &f32) -> __m256 {
        // SAFETY: see the function's contract.
        unsafe { _mm256_broadcast_ss(x) }
    }

    super::strip_kernel!("avx2,fma");
}

/// Explicit AVX-512 version (`Row` = one `__m512` of real parts and one of imaginary parts,
/// `LANES = 16`): the same operations in the same order as the portable code, so bit-identical
/// to it.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Row, LANES};
    use std::arch::x86_64::*;

    const _: () = assert!(LANES == 16);

    #[derive(Clone, Copy)]
    struct V {
        re: __m512,
        im: __m512,
    }

    /// A row is one vector of real parts and one of imaginary parts.
    const HALVES: usize = 1;

    /// # Safety
    /// `p` points to a valid `Row` (64-byte aligned); AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn load(p: *const Row, _h: usize) -> V {
        let f = p as *const f32;
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm512_load_ps(f),
                im: _mm512_load_ps(f.add(LANES)),
            }
        }
    }

    /// # Safety
    /// As for `load`.
    #[inline(always)]
    unsafe fn store(p: *mut Row, _h: usize, v: V) {
        let f = p as *mut f32;
        // SAFETY: see the function's contract.
        unsafe {
            _mm512_store_ps(f, v.re);
            _mm512_store_ps(f.add(LANES), v.im);
        }
    }

    /// Lane-wise `f` on the real and on the imaginary parts.
    #[inline(always)]
    fn zip(a: V, b: V, f: impl Fn(__m512, __m512) -> __m512) -> V {
        V {
            re: f(a.re, b.re),
            im: f(a.im, b.im),
        }
    }

    /// # Safety
    /// AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn add(a: V, b: V) -> V {
        // SAFETY: see the function's contract.
        zip(a, b, |x, y| unsafe { _mm512_add_ps(x, y) })
    }

    /// # Safety
    /// AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn sub(a: V, b: V) -> V {
        // SAFETY: see the function's contract.
        zip(a, b, |x, y| unsafe { _mm512_sub_ps(x, y) })
    }

    /// As the portable `cmul`.
    ///
    /// # Safety
    /// AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn cmul(x: V, wr: __m512, wi: __m512) -> V {
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm512_fmsub_ps(x.re, wr, _mm512_mul_ps(x.im, wi)),
                im: _mm512_fmadd_ps(x.re, wi, _mm512_mul_ps(x.im, wr)),
            }
        }
    }

    /// # Safety
    /// AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn neg(x: __m512) -> __m512 {
        // SAFETY: see the function's contract.
        unsafe {
            _mm512_castsi512_ps(_mm512_xor_si512(
                _mm512_castps_si512(x),
                _mm512_set1_epi32(i32::MIN),
            ))
        }
    }

    /// # Safety
    /// AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn rot<const INV: bool>(d: V) -> V {
        // SAFETY: see the function's contract.
        unsafe {
            if INV {
                V {
                    re: neg(d.im),
                    im: d.re,
                }
            } else {
                V {
                    re: d.im,
                    im: neg(d.re),
                }
            }
        }
    }

    /// # Safety
    /// AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn zero() -> V {
        // SAFETY: see the function's contract.
        unsafe {
            V {
                re: _mm512_setzero_ps(),
                im: _mm512_setzero_ps(),
            }
        }
    }

    /// # Safety
    /// AVX-512F is enabled in the caller.
    #[inline(always)]
    unsafe fn splat(x: &f32) -> __m512 {
        // SAFETY: see the function's contract.
        unsafe { _mm512_set1_ps(*x) }
    }

    super::strip_kernel!("avx512f,avx2,fma");
}

/// The fused passes and the strip FFT driver over a module's `V`, `load`, `store`, `add`,
/// `sub`, `cmul`, `rot`, `zero` and `splat`, compiled with the target feature `$feat`.
#[cfg(target_arch = "x86_64")]
macro_rules! strip_kernel {
    ($feat:literal) => {
        /// # Safety
        /// The vector ISA is enabled in the caller; `data.len()` is a multiple of `s`,
        /// `tws.len() >= s / 4`.
        #[inline(always)]
        unsafe fn fused_pass<const INV: bool, const ZERO: bool>(
            data: &mut [Row],
            s: usize,
            tws: &[[f32; 6]],
        ) {
            for blk in data.chunks_exact_mut(s) {
                let p = blk.as_mut_ptr();
                // SAFETY: in place on one block of `s` rows; the ISA is enabled (contract).
                unsafe { butterflies::<INV, ZERO>(p, p, s, tws) };
            }
        }

        /// The butterflies of one block of `s` rows, read from `src` and written to `dst`
        /// (the same block, or disjoint ones); `ZERO`: rows `s/2 ..` of the source are zero
        /// and not read.
        ///
        /// # Safety
        /// The ISA is enabled in the caller; `src` points to `s` rows (`s / 2` with `ZERO`),
        /// `dst` to `s` rows, both valid and 64-byte aligned; `tws.len() >= s / 4`.
        #[inline(always)]
        unsafe fn butterflies<const INV: bool, const ZERO: bool>(
            src: *const Row,
            dst: *mut Row,
            s: usize,
            tws: &[[f32; 6]],
        ) {
            let q = s / 4;
            for (j, w) in tws.iter().enumerate().take(q) {
                // SAFETY: the ISA is enabled (contract).
                let (w0, w1, w2, w3, w4, w5) = unsafe {
                    (
                        splat(&w[0]),
                        splat(&w[1]),
                        splat(&w[2]),
                        splat(&w[3]),
                        splat(&w[4]),
                        splat(&w[5]),
                    )
                };
                for h in 0..HALVES {
                    // SAFETY: rows j + k q < s of the block, half `h`; each row is read
                    // before it is written; the ISA is enabled (contract).
                    unsafe {
                        let x0 = load(src.add(j), h);
                        let x1 = load(src.add(j + q), h);
                        let (x2, x3) = if ZERO {
                            (zero(), zero())
                        } else {
                            (load(src.add(j + 2 * q), h), load(src.add(j + 3 * q), h))
                        };
                        let a = add(x0, x2);
                        let c = sub(x0, x2);
                        let b = add(x1, x3);
                        let d = sub(x1, x3);
                        let e = rot::<INV>(d);
                        store(dst.add(j), h, add(a, b));
                        store(dst.add(j + q), h, cmul(sub(a, b), w2, w3));
                        store(dst.add(j + 2 * q), h, cmul(add(c, e), w0, w1));
                        store(dst.add(j + 3 * q), h, cmul(sub(c, e), w4, w5));
                    }
                }
            }
        }

        /// The passes of block sizes `s0, s0 / 4, ...` (then radix 2 if one is left; with
        /// `half_out` only its sums, the bins `k < n/2`) over the blocks of `data` (a multiple
        /// of `s0`), with the twiddle table `tw` from block size `s0` on, no zero rows.
        ///
        /// # Safety
        /// The ISA is enabled in the caller.
        #[inline(always)]
        unsafe fn rest(
            data: &mut [Row],
            s0: usize,
            tw: &[[f32; 6]],
            inverse: bool,
            half_out: bool,
        ) {
            let mut s = s0;
            let mut off = 0;
            while s >= 4 {
                let q = s / 4;
                let tws = &tw[off..off + q];
                // SAFETY: the ISA is enabled (contract); `s` divides `data.len()`.
                unsafe {
                    if inverse {
                        fused_pass::<true, false>(data, s, tws)
                    } else {
                        fused_pass::<false, false>(data, s, tws)
                    }
                }
                off += q;
                s = q;
            }
            if s == 2 {
                for pair in data.chunks_exact_mut(2) {
                    let p = pair.as_mut_ptr();
                    // SAFETY: rows 0 and 1 of the pair; the ISA is enabled (contract).
                    unsafe {
                        for h in 0..HALVES {
                            let (x0, x1) = (load(p, h), load(p.add(1), h));
                            store(p, h, add(x0, x1));
                            if !half_out {
                                store(p.add(1), h, sub(x0, x1));
                            }
                        }
                    }
                }
            }
        }

        /// The strip FFT kernel (see `StripFft::transform`): the first pass reads `src` (`n`
        /// rows, `n / 2` with `upper_zero`; `None`: `data` itself) and writes `data`.
        ///
        /// # Safety
        /// The CPU supports the ISA; `data.len()` is a power of two and `tw` its twiddle table;
        /// `src` has the length above.
        #[target_feature(enable = $feat)]
        pub(super) unsafe fn strip_fft(
            src: Option<&[Row]>,
            data: &mut [Row],
            tw: &[[f32; 6]],
            inverse: bool,
            upper_zero: bool,
            half_out: bool,
        ) {
            let n = data.len();
            if n == 2 {
                if let Some(src) = src {
                    data[..src.len()].copy_from_slice(src);
                }
                let p = data.as_mut_ptr();
                // SAFETY: rows 0 and 1; the ISA is enabled here.
                unsafe {
                    if upper_zero {
                        for h in 0..HALVES {
                            store(p.add(1), h, load(p, h));
                        }
                    } else {
                        rest(data, 2, tw, inverse, half_out);
                    }
                }
                return;
            }
            let dst = data.as_mut_ptr();
            let src = src.map_or(dst as *const Row, <[Row]>::as_ptr);
            // The first pass over the whole strip (where the zero rows are known), then the
            // later ones: pass by pass, or for long strips (from 256 rows, 64 KiB and more at
            // 16 lanes) on the blocks of `n / 4` rows one at a time, so that they stay in L1.
            // The same operations per element either way.
            let q = n / 4;
            // SAFETY: the ISA is enabled here; `src` and `dst` as in the contract; `n` is a
            // multiple of itself, and the later passes run on blocks that are multiples of `q`.
            unsafe {
                match (inverse, upper_zero) {
                    (false, false) => butterflies::<false, false>(src, dst, n, &tw[..q]),
                    (false, true) => butterflies::<false, true>(src, dst, n, &tw[..q]),
                    (true, false) => butterflies::<true, false>(src, dst, n, &tw[..q]),
                    (true, true) => butterflies::<true, true>(src, dst, n, &tw[..q]),
                }
                if n >= super::DEPTH_FIRST_MIN {
                    for blk in data.chunks_exact_mut(q) {
                        rest(blk, q, &tw[q..], inverse, half_out);
                    }
                } else {
                    rest(data, q, &tw[q..], inverse, half_out);
                }
            }
        }
    };
}
#[cfg(target_arch = "x86_64")]
use strip_kernel;

/// Strip length from which the vector kernels go depth first (see `strip_kernel`).
#[cfg(target_arch = "x86_64")]
const DEPTH_FIRST_MIN: usize = 256;

#[cfg(test)]
mod tests {
    use super::*;
    use rustfft::num_complex::Complex64;

    fn input(n: usize, seed: usize) -> Vec<Row> {
        (0..n)
            .map(|r| {
                let mut row = Row::default();
                for l in 0..LANES {
                    let k = (r * 31 + l * 17 + seed * 7) as f32;
                    row.re[l] = (k * 0.377).sin();
                    row.im[l] = (k * 0.613).cos() - 0.2;
                }
                row
            })
            .collect()
    }

    /// Direct f64 DFT of lane `l`.
    fn dft(x: &[Row], l: usize, inverse: bool, upper_zero: bool) -> Vec<Complex64> {
        let n = x.len();
        let sign = if inverse { 1.0 } else { -1.0 };
        (0..n)
            .map(|k| {
                let mut acc = Complex64::default();
                for (j, row) in x.iter().enumerate() {
                    if upper_zero && j >= n / 2 {
                        continue;
                    }
                    let ph = sign * std::f64::consts::TAU * ((j * k) % n) as f64 / n as f64;
                    acc += Complex64::new(row.re[l] as f64, row.im[l] as f64)
                        * Complex64::from_polar(1.0, ph);
                }
                acc
            })
            .collect()
    }

    #[test]
    fn matches_direct_dft_every_length_and_direction() {
        for bits in 1..=10 {
            let n = 1usize << bits;
            for inverse in [false, true] {
                for upper_zero in [false, true] {
                    let plan = StripFft::new(n, inverse);
                    let x = input(n, bits);
                    let mut y = x.clone();
                    if upper_zero {
                        // Garbage that must not be read.
                        for row in &mut y[n / 2..] {
                            row.re = [f32::NAN; LANES];
                        }
                    }
                    plan.process(&mut y, upper_zero);
                    for l in 0..LANES {
                        let want = dft(&x, l, inverse, upper_zero);
                        let norm = want.iter().map(|v| v.norm_sqr()).sum::<f64>().sqrt();
                        let err = want
                            .iter()
                            .enumerate()
                            .map(|(k, w)| {
                                let r = &y[plan.slot(k)];
                                (Complex64::new(r.re[l] as f64, r.im[l] as f64) - w).norm_sqr()
                            })
                            .sum::<f64>()
                            .sqrt();
                        assert!(
                            err <= 2e-7 * norm * (bits as f64).max(1.0),
                            "n {n} inverse {inverse} upper_zero {upper_zero} lane {l}: \
                             error {err:e} of {norm:e}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn forward_then_inverse_is_n_times_identity() {
        let n = 512;
        let x = input(n, 3);
        let mut y = x.clone();
        StripFft::new(n, false).process(&mut y, false);
        let fwd = StripFft::new(n, false);
        let mut nat: Vec<Row> = (0..n).map(|k| y[fwd.slot(k)]).collect();
        let inv = StripFft::new(n, true);
        inv.process(&mut nat, false);
        for k in 0..n {
            let r = &nat[inv.slot(k)];
            for l in 0..LANES {
                assert!((r.re[l] / n as f32 - x[k].re[l]).abs() < 1e-5);
                assert!((r.im[l] / n as f32 - x[k].im[l]).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn dispatched_kernel_is_bit_identical_to_portable() {
        for n in [2usize, 4, 8, 128, 256, 512] {
            for inverse in [false, true] {
                for upper_zero in [false, true] {
                    let plan = StripFft::new(n, inverse);
                    let x = input(n, 5);
                    let (mut a, mut b) = (x.clone(), x.clone());
                    plan.process(&mut a, upper_zero);
                    strip_fft(&mut b, &plan.tw, inverse, upper_zero, false);
                    for (ra, rb) in a.iter().zip(&b) {
                        for l in 0..LANES {
                            assert_eq!(ra.re[l].to_bits(), rb.re[l].to_bits(), "n {n}");
                            assert_eq!(ra.im[l].to_bits(), rb.im[l].to_bits(), "n {n}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn transform_from_a_source_and_pruned_gives_the_same_bins() {
        // Read from a separate source, and with only the lower half of the bins wanted: those
        // bins have the same bits as the full in-place transform, on the dispatched kernel and
        // on the portable one, whatever `data` held before.
        for n in [2usize, 4, 8, 32, 128, 256, 512] {
            for inverse in [false, true] {
                for upper_zero in [false, true] {
                    for lower_half_out in [false, true] {
                        let plan = StripFft::new(n, inverse);
                        let len = if upper_zero { n / 2 } else { n };
                        let x = input(n, 9);
                        let mut want = x.clone();
                        plan.process(&mut want, upper_zero);
                        let prune = Prune {
                            upper_zero,
                            lower_half_out,
                        };
                        let mut got = input(n, 11);
                        for r in got.iter_mut() {
                            r.re[3] = f32::NAN;
                        }
                        plan.transform(Some(&x[..len]), &mut got, prune);
                        let mut port = x.clone();
                        strip_fft(&mut port, &plan.tw, inverse, upper_zero, lower_half_out);
                        let kmax = if lower_half_out { n / 2 } else { n };
                        for k in 0..kmax {
                            let (w, g, p) =
                                (want[plan.slot(k)], got[plan.slot(k)], port[plan.slot(k)]);
                            for l in 0..LANES {
                                let tag = format!("n {n} inv {inverse} {prune:?} bin {k}");
                                assert_eq!(w.re[l].to_bits(), g.re[l].to_bits(), "{tag}");
                                assert_eq!(w.im[l].to_bits(), g.im[l].to_bits(), "{tag}");
                                assert_eq!(w.re[l].to_bits(), p.re[l].to_bits(), "{tag}");
                                assert_eq!(w.im[l].to_bits(), p.im[l].to_bits(), "{tag}");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn slot_is_the_bit_reversal() {
        let p = StripFft::new(8, false);
        let s: Vec<usize> = (0..8).map(|k| p.slot(k)).collect();
        assert_eq!(s, vec![0, 4, 2, 6, 1, 5, 3, 7]);
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use rustfft::num_complex::Complex32;

    /// `cargo test -p nlwfs-core --release strip_fft_timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn strip_fft_timing() {
        for n in [128usize, 512] {
            let plan = StripFft::new(n, false);
            let mut x = vec![Row::default(); n];
            for (r, row) in x.iter_mut().enumerate() {
                row.re = [r as f32 * 1e-3; LANES];
            }
            let reps = 20000;
            let mut best = f64::MAX;
            for _ in 0..5 {
                let t = std::time::Instant::now();
                for _ in 0..reps {
                    plan.process(std::hint::black_box(&mut x), n == 512);
                }
                best = best.min(t.elapsed().as_secs_f64() / reps as f64);
            }
            let fft = rustfft::FftPlanner::<f32>::new().plan_fft_forward(n);
            let mut y = vec![Complex32::new(0.1, 0.0); n * LANES];
            let mut scratch = vec![Complex32::default(); fft.get_inplace_scratch_len()];
            let mut best_r = f64::MAX;
            for _ in 0..5 {
                let t = std::time::Instant::now();
                for _ in 0..reps {
                    fft.process_with_scratch(std::hint::black_box(&mut y), &mut scratch);
                }
                best_r = best_r.min(t.elapsed().as_secs_f64() / reps as f64);
            }
            println!(
                "n {n}: strip {:.3} us per column, rustfft {:.3} us per transform",
                best * 1e6 / LANES as f64,
                best_r * 1e6 / LANES as f64
            );
        }
    }
}
