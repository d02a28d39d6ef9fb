//! Photon (Poisson) noise and the seeded random streams used throughout.
//!
//! Every random draw comes from a ChaCha8 stream selected by `(seed, stream)`, so that sample `i`
//! of a batch depends only on `(seed, i)`, whatever the thread count or chunking.
//!
//! Poisson variates are exact: inversion by sequential search below a mean of 10, Hormann's
//! transformed rejection with squeeze (PTRS, as in numpy) from 10. An attempt takes one 64-bit
//! random word: one 52-bit uniform for inversion, two 32-bit ones for PTRS.
//!
//! [`add_poisson_noise`] queues the pixels and runs rounds of up to 256 attempts. The words of a
//! round are the ChaCha8 keystream that `ChaCha8Rng` gives, computed here 16 blocks at a time
//! (faster); the squeeze runs on every attempt and the exact test on the third or so that need
//! it, in vectorised passes; rejected pixels wait for the next round. `exp` and `ln` are written
//! out with basic IEEE operations, and the vector variants compute the same operations in the
//! same order, so the output is the same bits on every CPU.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The random stream for sample `stream` of the experiment seeded by `seed`.
pub fn stream_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Uniform in [0, 1) with 53 random bits.
#[inline]
pub fn uniform<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Standard normal (Box-Muller, one value per call).
#[inline]
pub fn normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1 = 1.0 - uniform(rng); // (0, 1]
    let u2 = uniform(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Poisson variates for expected counts `x[i] * scale`, in place (NaN or negative give 0; means
/// are capped at `f32::MAX`). The same bits whichever vector extensions the CPU has.
pub fn add_poisson_noise(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
    // Queued pixels are named by `u32`.
    for part in x.chunks_mut(1 << 31) {
        poisson_fill(rng, scale, part);
    }
}

/// One Poisson variate of mean `lam` (>= 0; NaN or negative give 0), by the algorithms of
/// [`add_poisson_noise`] (one `next_u64` per attempt).
#[inline(always)]
pub fn poisson<R: Rng + ?Sized>(rng: &mut R, lam: f64) -> f64 {
    if lam.is_nan() || lam <= 0.0 {
        return 0.0;
    }
    let lam = lam.min(MAX_MEAN);
    if lam < PTRS_MIN {
        return invert(lam, uniform52(rng.next_u64()));
    }
    loop {
        let a = ptrs_attempt(lam, rng.next_u64());
        if a.accepted(lam) {
            return a.k;
        }
    }
}

/// Means from which PTRS is used (inversion below).
const PTRS_MIN: f64 = 10.0;
/// Means are capped here (the largest `f32`), which keeps every intermediate finite.
const MAX_MEAN: f64 = f32::MAX as f64;
/// Inversion stops counting once a term no longer changes the running CDF (its computed limit
/// can fall a few ulp short of 1, below the largest uniforms).
const TAIL_EPS: f64 = 1e-17;

const ONE_BITS: u64 = 0x3ff0_0000_0000_0000;
const LN2_HI: f64 = 0.693_147_180_369_123_8;
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;

/// Two uniforms in (0, 1) from the halves of `w`, 32 bits each, centred in their cells.
#[inline(always)]
pub(crate) fn uniform_pair(w: u64) -> (f64, f64) {
    const OFF: f64 = 1.0 - 1.0 / (1u64 << 33) as f64;
    let lo = f64::from_bits(ONE_BITS | (w << 32) >> 12) - OFF;
    let hi = f64::from_bits(ONE_BITS | (w >> 32) << 20) - OFF;
    (lo, hi)
}

/// A uniform in (0, 1) from the top 52 bits of `w`, centred in its cell.
#[inline(always)]
fn uniform52(w: u64) -> f64 {
    f64::from_bits(ONE_BITS | w >> 12) - (1.0 - 1.0 / (1u64 << 53) as f64)
}

/// `e^x` for `-708 < x < 709` (branch-free, within about 1 ulp).
#[inline(always)]
pub(crate) fn exp(x: f64) -> f64 {
    // 1/n! for n = 13 down to 0: the Taylor series, |r| <= ln2 / 2, truncation below 1e-17.
    const C: [f64; 14] = [
        1.0 / 6_227_020_800.0,
        1.0 / 479_001_600.0,
        1.0 / 39_916_800.0,
        1.0 / 3_628_800.0,
        1.0 / 362_880.0,
        1.0 / 40_320.0,
        1.0 / 5_040.0,
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ];
    // Adding 1.5 * 2^52 rounds to an integer n, which also lands in the low bits.
    const SHIFT: f64 = 6_755_399_441_055_744.0;
    let t = x * std::f64::consts::LOG2_E + SHIFT;
    let n = t - SHIFT;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let mut p = C[0];
    for &c in &C[1..] {
        p = p * r + c;
    }
    let n_bits = t.to_bits().wrapping_sub(SHIFT.to_bits());
    p * f64::from_bits(n_bits.wrapping_add(1023) << 52)
}

/// Natural logarithm of a positive, normal, finite `x` (fdlibm's reduction and polynomial).
#[inline(always)]
pub(crate) fn ln(x: f64) -> f64 {
    const LG: [f64; 7] = [
        0.666_666_666_666_673_5,
        0.399_999_999_994_094_2,
        0.285_714_287_436_623_9,
        0.222_221_984_321_497_84,
        0.181_835_721_616_180_5,
        0.153_138_376_992_093_73,
        0.147_981_986_051_165_86,
    ];
    // x = 2^e * m with m in [sqrt(1/2), sqrt(2)); e as f64 through the exponent field of 2^52 + e.
    let bits = x.to_bits().wrapping_add((0x3ff0_0000 - 0x3fe6_a09e) << 32);
    let e = f64::from_bits(0x4330_0000_0000_0000 | bits >> 52) - (4_503_599_627_370_496.0 + 1023.0);
    let m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) + (0x3fe6_a09e << 32));
    let f = m - 1.0;
    let hfsq = 0.5 * f * f;
    let s = f / (2.0 + f);
    let z = s * s;
    let w = z * z;
    let t1 = w * (LG[1] + w * (LG[3] + w * LG[5]));
    let t2 = z * (LG[0] + w * (LG[2] + w * (LG[4] + w * LG[6])));
    s * (hfsq + (t2 + t1)) + e * LN2_LO - hfsq + f + e * LN2_HI
}

/// Poisson variate of mean `lam` < 10 by inversion of the uniform `u` (sequential search).
#[inline(always)]
fn invert(lam: f64, u: f64) -> f64 {
    let mut p = exp(-lam);
    let mut f = p;
    let mut k = 0.0;
    while u > f && p > f * TAIL_EPS {
        k += 1.0;
        p = p * lam * (1.0 / k);
        f += p;
    }
    k
}

/// One PTRS attempt: the candidate `k`, whether the squeeze accepts it (`fast`) and whether it
/// needs the exact test (`maybe`), with the inputs of that test.
#[derive(Clone, Copy)]
struct Attempt {
    k: f64,
    b: f64,
    us: f64,
    v: f64,
    fast: bool,
    maybe: bool,
}

impl Attempt {
    /// Whether PTRS accepts the attempt for mean `lam`, by the squeeze or the exact test.
    #[inline(always)]
    fn accepted(&self, lam: f64) -> bool {
        let exact = || {
            ln_pmf_sum(
                self.k,
                ptrs_exact_parts(lam, self.b, self.k, self.us, self.v),
            )
        };
        self.fast || (self.maybe && exact() >= 0.0)
    }
}

/// A PTRS attempt for mean `lam` >= 10 from the random word `w` (branch-free).
#[inline(always)]
fn ptrs_attempt(lam: f64, w: u64) -> Attempt {
    let b = 0.931 + 2.53 * lam.sqrt();
    let a = -0.059 + 0.02483 * b;
    let (u, v) = uniform_pair(w);
    let u = u - 0.5;
    let us = 0.5 - u.abs();
    let k = ((2.0 * a / us + b) * u + lam + 0.43).floor();
    // v <= vr = 0.9277 - 3.6224 / (b - 2), multiplied out.
    let fast = us >= 0.07 && v * (b - 2.0) <= 0.9277 * (b - 2.0) - 3.6224;
    let maybe = !fast && k >= 0.0 && (us >= 0.013 || v <= us);
    Attempt {
        k,
        b,
        us,
        v,
        fast,
        maybe,
    }
}

/// The parts of PTRS's exact test `ln(v * invalpha / (a / us^2 + b)) <= ln pmf(k)`, which holds
/// when [`ln_pmf_sum`] of them is >= 0.
#[inline(always)]
fn ptrs_exact_parts(lam: f64, b: f64, k: f64, us: f64, v: f64) -> (f64, f64, f64) {
    let a = -0.059 + 0.02483 * b;
    let us2 = us * us;
    let c = b - 3.4; // invalpha = 1.1239 + 1.1328 / c
    ln_pmf_parts(lam, k, (a + b * us2) * c, us2 * v * (1.1239 * c + 1.1328))
}

/// `ln(pmf(k; lam) * num / den)` for `k >= 0` as `k ln(y1) + ln(y2) / 2 + y3`, returned as
/// `(y1, y2, y3)`: Stirling's series for `ln k!` at `X = k + 11`, one division, branch-free.
#[inline(always)]
fn ln_pmf_parts(lam: f64, k: f64, num: f64, den: f64) -> (f64, f64, f64) {
    const HALF_LN_TAU: f64 = 0.918_938_533_204_672_8;
    let big_x = k + 11.0;
    let den2 = den * den;
    let inv = 1.0 / (big_x * den2);
    let r = inv * den2; // 1 / X
                        // (k + 1) ... (k + 10) / X^10, with the factors paired: (k + j) (k + 11 - j) = kX + j (11 - j).
    let (y, r2) = (k * big_x, r * r);
    let f = |c: f64| (y + c) * r2;
    let prod = ((f(10.0) * f(18.0)) * (f(24.0) * f(28.0))) * f(30.0);
    let t = prod * num;
    let series = r
        * (1.0 / 12.0
            - r2 * (1.0 / 360.0 - r2 * (1.0 / 1260.0 - r2 * (1.0 / 1680.0 - r2 * (1.0 / 1188.0)))));
    (lam * r, t * t * inv, (big_x - lam) - HALF_LN_TAU - series)
}

/// `k ln(y1) + ln(y2) / 2 + y3`.
#[inline(always)]
fn ln_pmf_sum(k: f64, (y1, y2, y3): (f64, f64, f64)) -> f64 {
    k * ln(y1) + 0.5 * ln(y2) + y3
}

/// One ChaCha quarter round on words `a`, `b`, `c`, `d` of 16 blocks side by side.
#[inline(always)]
fn quarter_round(x: &mut [[u32; 16]; 16], a: usize, b: usize, c: usize, d: usize) {
    for l in 0..16 {
        let (mut xa, mut xb, mut xc, mut xd) = (x[a][l], x[b][l], x[c][l], x[d][l]);
        xa = xa.wrapping_add(xb);
        xd = (xd ^ xa).rotate_left(16);
        xc = xc.wrapping_add(xd);
        xb = (xb ^ xc).rotate_left(12);
        xa = xa.wrapping_add(xb);
        xd = (xd ^ xa).rotate_left(8);
        xc = xc.wrapping_add(xd);
        xb = (xb ^ xc).rotate_left(7);
        (x[a][l], x[b][l], x[c][l], x[d][l]) = (xa, xb, xc, xd);
    }
}

/// ChaCha8 blocks `block .. block + 16` of `key` and `stream`, as `rand_chacha` computes them,
/// into `out` (128 words: two 32-bit words each, the first in the low half, as `fill` gives them).
#[inline(always)]
fn chacha8_blocks(key: &[u32; 8], stream: u64, block: u64, out: &mut [u64]) {
    const SIGMA: [u32; 4] = [0x6170_7865, 0x3320_646e, 0x7962_2d32, 0x6b20_6574];
    let mut init = [[0u32; 16]; 16];
    for w in 0..4 {
        init[w] = [SIGMA[w]; 16];
    }
    for w in 0..8 {
        init[4 + w] = [key[w]; 16];
    }
    for l in 0..16 {
        let counter = block.wrapping_add(l as u64);
        (init[12][l], init[13][l]) = (counter as u32, (counter >> 32) as u32);
    }
    (init[14], init[15]) = ([stream as u32; 16], [(stream >> 32) as u32; 16]);
    let mut x = init;
    for _ in 0..4 {
        quarter_round(&mut x, 0, 4, 8, 12);
        quarter_round(&mut x, 1, 5, 9, 13);
        quarter_round(&mut x, 2, 6, 10, 14);
        quarter_round(&mut x, 3, 7, 11, 15);
        quarter_round(&mut x, 0, 5, 10, 15);
        quarter_round(&mut x, 1, 6, 11, 12);
        quarter_round(&mut x, 2, 7, 8, 13);
        quarter_round(&mut x, 3, 4, 9, 14);
    }
    for (l, out) in out.chunks_exact_mut(8).enumerate().take(16) {
        for (j, o) in out.iter_mut().enumerate() {
            let lo = x[2 * j][l].wrapping_add(init[2 * j][l]);
            let hi = x[2 * j + 1][l].wrapping_add(init[2 * j + 1][l]);
            *o = u64::from(lo) | u64::from(hi) << 32;
        }
    }
}

/// The next `n <= LANES` random words of `rng` into `words`, in whole ChaCha blocks of 8 words:
/// from the next block boundary of the stream, skipping the rest of the last block used. These
/// are the words `rng.fill` gives from that boundary, computed 16 blocks at a time.
#[inline(always)]
fn fill_words(rng: &mut ChaCha8Rng, words: &mut [u64; LANES], n: usize) {
    let start = rng.get_word_pos().next_multiple_of(16);
    let seed = rng.get_seed();
    let key: [u32; 8] = std::array::from_fn(|i| {
        u32::from_le_bytes([
            seed[4 * i],
            seed[4 * i + 1],
            seed[4 * i + 2],
            seed[4 * i + 3],
        ])
    });
    let (stream, block) = (rng.get_stream(), (start / 16) as u64);
    let blocks = n.div_ceil(8);
    let batches = words
        .chunks_exact_mut(128)
        .enumerate()
        .take(blocks.div_ceil(16));
    for (c, batch) in batches {
        chacha8_blocks(&key, stream, block.wrapping_add(16 * c as u64), batch);
    }
    rng.set_word_pos(start + 16 * blocks as u128);
}

/// Pixels per round of the queues of [`fill_all`] (a `u8` numbers them).
const LANES: usize = 256;
/// `LANES - 1`: lane numbers masked with it (a no-op) need no bounds checks.
const MASK: usize = LANES - 1;
/// Lanes per group of the vectorised passes, which run over whole groups: the lanes past the
/// last queued one compute on stale values, and their results are ignored.
const WIDTH: usize = 16;
/// Pixels classified at a time; a queue with less room than that runs first.
const STEP: usize = 8;

/// `f(t)` for the lanes `t < n` rounded up to whole groups of `WIDTH` (which the compiler
/// vectorises without a scalar remainder).
#[inline(always)]
fn for_lanes(n: usize, mut f: impl FnMut(usize)) {
    for g in 0..n.div_ceil(WIDTH) {
        for l in 0..WIDTH {
            f((g * WIDTH + l) & MASK);
        }
    }
}

/// Pixels waiting for a PTRS attempt (index in the image, mean), and the buffers of a round.
struct PtrsQueue {
    n: usize,
    idx: [u32; LANES],
    lam: [f64; LANES],
    words: [u64; LANES],
    /// The current attempts: `k`, `b`, `us`, `v`, accepted or not, exact test needed or not.
    k: [f64; LANES],
    b: [f64; LANES],
    us: [f64; LANES],
    v: [f64; LANES],
    done: [bool; LANES],
    maybe: [bool; LANES],
    /// The attempts that need the exact test, packed: lane, inputs (`lam`, `b`, `k`, `us`, `v`),
    /// parts of the test and outcome.
    c_lane: [u8; LANES],
    c_in: [[f64; LANES]; 5],
    c_y: [[f64; LANES]; 3],
    c_ok: [bool; LANES],
}

impl PtrsQueue {
    fn new() -> Self {
        PtrsQueue {
            n: 0,
            idx: [0; LANES],
            lam: [0.0; LANES],
            words: [0; LANES],
            k: [0.0; LANES],
            b: [0.0; LANES],
            us: [0.0; LANES],
            v: [0.0; LANES],
            done: [false; LANES],
            maybe: [false; LANES],
            c_lane: [0; LANES],
            c_in: [[0.0; LANES]; 5],
            c_y: [[0.0; LANES]; 3],
            c_ok: [false; LANES],
        }
    }

    /// Queue pixel `i` of mean `lam` if `lam >= PTRS_MIN` (branch-free; needs room).
    #[inline(always)]
    fn push(&mut self, i: usize, lam: f64) {
        self.idx[self.n & MASK] = i as u32;
        self.lam[self.n & MASK] = lam;
        self.n += usize::from(lam >= PTRS_MIN);
    }

    /// Queue the `STEP` pixels from `start`, all of means `>= PTRS_MIN` (needs room).
    #[inline(always)]
    fn push_all(&mut self, start: usize, mean: &[f64]) {
        for (l, &lam) in mean.iter().enumerate().take(STEP) {
            self.idx[(self.n + l) & MASK] = (start + l) as u32;
            self.lam[(self.n + l) & MASK] = lam;
        }
        self.n += STEP;
    }

    /// One attempt (one random word) for each queued pixel, in queue order: the accepted
    /// variates go to `x`, the other pixels stay queued. `AVX512`: only from [`fill_avx512`].
    #[inline(always)]
    fn round<const AVX512: bool>(&mut self, rng: &mut ChaCha8Rng, x: &mut [f32]) {
        let n = self.n;
        fill_words(rng, &mut self.words, n);
        for_lanes(n, |t| {
            let a = ptrs_attempt(self.lam[t], self.words[t]);
            (self.k[t], self.b[t], self.us[t], self.v[t]) = (a.k, a.b, a.us, a.v);
            (self.done[t], self.maybe[t]) = (a.fast, a.maybe);
        });
        // The exact test where needed: packed, then in two passes (short dependency chains, so
        // that many lanes are in flight).
        let src = [&self.lam, &self.b, &self.k, &self.us, &self.v];
        let m = pack::<AVX512>(n, &self.maybe, src, &mut self.c_lane, &mut self.c_in);
        let [lam, b, k, us, v] = &self.c_in;
        let [y1, y2, y3] = &mut self.c_y;
        for_lanes(m, |c| {
            (y1[c], y2[c], y3[c]) = ptrs_exact_parts(lam[c], b[c], k[c], us[c], v[c]);
        });
        for_lanes(m, |c| {
            self.c_ok[c] = ln_pmf_sum(k[c], (y1[c], y2[c], y3[c])) >= 0.0;
        });
        for c in 0..m {
            self.done[usize::from(self.c_lane[c])] = self.c_ok[c];
        }
        // Write every candidate (rejected ones are overwritten later); keep the rejected pixels.
        for t in 0..n {
            x[self.idx[t] as usize] = self.k[t] as f32;
        }
        self.n = keep_rejected::<AVX512>(n, &self.done, &mut self.idx, &mut self.lam);
    }
}

/// Packs the lanes `t < n` with `keep[t]` of the columns `src` in order into `dst`, and their
/// numbers into `lanes`; returns how many. `AVX512`: only from [`fill_avx512`].
#[inline(always)]
fn pack<const AVX512: bool>(
    n: usize,
    keep: &[bool; LANES],
    src: [&[f64; LANES]; 5],
    lanes: &mut [u8; LANES],
    dst: &mut [[f64; LANES]; 5],
) -> usize {
    #[cfg(target_arch = "x86_64")]
    if AVX512 {
        // SAFETY: `AVX512` code runs only where the CPU has AVX-512 (see `poisson_fill`).
        return unsafe { pack_avx512(n, keep, src, lanes, dst) };
    }
    let mut m = 0;
    for t in 0..n {
        lanes[m & MASK] = t as u8;
        m += usize::from(keep[t]);
    }
    for c in 0..m {
        let t = usize::from(lanes[c]);
        for (col, s) in dst.iter_mut().zip(src) {
            col[c] = s[t];
        }
    }
    m
}

/// [`pack`] 8 lanes at a time with AVX-512's compress.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512bw")]
#[inline]
fn pack_avx512(
    n: usize,
    keep: &[bool; LANES],
    src: [&[f64; LANES]; 5],
    lanes: &mut [u8; LANES],
    dst: &mut [[f64; LANES]; 5],
) -> usize {
    use std::arch::x86_64::*;
    let mut m = 0;
    for base in (0..n).step_by(8) {
        // SAFETY: `m <= base` and `base + 8 <= LANES` (a multiple of 8), so each 8-lane load
        // and store stays inside its array.
        unsafe {
            let flags = _mm_loadl_epi64(keep.as_ptr().add(base).cast());
            let valid = ((1u32 << (n - base).min(8)) - 1) as u8;
            let mask = _mm_test_epi8_mask(flags, flags) as u8 & valid;
            for (col, out) in src.iter().zip(dst.iter_mut()) {
                let v = _mm512_loadu_pd(col.as_ptr().add(base));
                _mm512_storeu_pd(out.as_mut_ptr().add(m), _mm512_maskz_compress_pd(mask, v));
            }
            let ids = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            let ids = _mm256_add_epi32(_mm256_set1_epi32(base as i32), ids);
            let ids = _mm256_cvtepi32_epi8(_mm256_maskz_compress_epi32(mask, ids));
            _mm_storel_epi64(lanes.as_mut_ptr().add(m).cast(), ids);
            m += mask.count_ones() as usize;
        }
    }
    m
}

/// Moves the lanes `t < n` with `!done[t]` of `idx` and `lam` to the front, in order; returns
/// how many. `AVX512`: only from [`fill_avx512`].
#[inline(always)]
fn keep_rejected<const AVX512: bool>(
    n: usize,
    done: &[bool; LANES],
    idx: &mut [u32; LANES],
    lam: &mut [f64; LANES],
) -> usize {
    #[cfg(target_arch = "x86_64")]
    if AVX512 {
        // SAFETY: as in `pack`.
        return unsafe { keep_rejected_avx512(n, done, idx, lam) };
    }
    let mut left = 0;
    for t in 0..n {
        idx[left & MASK] = idx[t];
        lam[left & MASK] = lam[t];
        left += usize::from(!done[t]);
    }
    left
}

/// [`keep_rejected`] 8 lanes at a time with AVX-512's compress.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512bw")]
#[inline]
fn keep_rejected_avx512(
    n: usize,
    done: &[bool; LANES],
    idx: &mut [u32; LANES],
    lam: &mut [f64; LANES],
) -> usize {
    use std::arch::x86_64::*;
    let mut left = 0;
    for base in (0..n).step_by(8) {
        // SAFETY: `left <= base` and `base + 8 <= LANES`, so the accesses stay inside the
        // arrays, and each group is loaded before any store can overwrite it.
        unsafe {
            let flags = _mm_loadl_epi64(done.as_ptr().add(base).cast());
            let valid = ((1u32 << (n - base).min(8)) - 1) as u8;
            let mask = !(_mm_test_epi8_mask(flags, flags) as u8) & valid;
            let i = _mm256_loadu_si256(idx.as_ptr().add(base).cast());
            let l = _mm512_loadu_pd(lam.as_ptr().add(base));
            let i = _mm256_maskz_compress_epi32(mask, i);
            let l = _mm512_maskz_compress_pd(mask, l);
            _mm256_storeu_si256(idx.as_mut_ptr().add(left).cast(), i);
            _mm512_storeu_pd(lam.as_mut_ptr().add(left), l);
            left += mask.count_ones() as usize;
        }
    }
    left
}

/// Pixels waiting for inversion (index in the image, mean), and the buffers of a run.
struct InvQueue {
    n: usize,
    idx: [u32; LANES],
    lam: [f64; LANES],
    words: [u64; LANES],
    /// Uniform, current term, CDF and count of each lane.
    u: [f64; LANES],
    p: [f64; LANES],
    f: [f64; LANES],
    k: [f64; LANES],
}

impl InvQueue {
    fn new() -> Self {
        InvQueue {
            n: 0,
            idx: [0; LANES],
            lam: [0.0; LANES],
            words: [0; LANES],
            u: [0.0; LANES],
            p: [0.0; LANES],
            f: [0.0; LANES],
            k: [0.0; LANES],
        }
    }

    /// Queue pixel `i` of mean `lam` if `0 < lam < PTRS_MIN` (branch-free; needs room).
    #[inline(always)]
    fn push(&mut self, i: usize, lam: f64) {
        self.idx[self.n & MASK] = i as u32;
        self.lam[self.n & MASK] = lam;
        self.n += usize::from(lam > 0.0 && lam < PTRS_MIN);
    }

    /// [`invert`] for all queued pixels (one random word each, in queue order), into `x`.
    #[inline(always)]
    fn run(&mut self, rng: &mut ChaCha8Rng, x: &mut [f32]) {
        let n = self.n;
        fill_words(rng, &mut self.words, n);
        for_lanes(n, |t| {
            // Lanes past the queue get u = 0, so that they never count.
            self.u[t] = if t < n { uniform52(self.words[t]) } else { 0.0 };
            self.p[t] = exp(-self.lam[t]);
            self.f[t] = self.p[t];
            self.k[t] = 0.0;
        });
        // The search of `invert` in step for all lanes, until none moves on.
        let mut j = 0.0;
        loop {
            j += 1.0;
            let rj = 1.0 / j;
            let mut any = 0u8;
            for_lanes(n, |t| {
                let more = self.u[t] > self.f[t] && self.p[t] > self.f[t] * TAIL_EPS;
                self.k[t] += f64::from(u8::from(more));
                self.p[t] = self.p[t] * self.lam[t] * rj;
                self.f[t] += self.p[t];
                any |= u8::from(more);
            });
            if any == 0 {
                break;
            }
        }
        for t in 0..n {
            x[self.idx[t] as usize] = self.k[t] as f32;
        }
        self.n = 0;
    }
}

/// The mean of a pixel: `x * scale` in `f32` (as the images are), NaN and negatives as 0.
#[inline(always)]
fn pixel_mean(x: f32, scale: f32) -> f64 {
    f64::from((x * scale).max(0.0)).min(MAX_MEAN)
}

/// Poisson variates for expected counts `x[i] * scale` (`x.len() <= 2^32`), in place. Pixels are
/// queued in order for inversion or PTRS (zero means give 0); a queue without room for `STEP`
/// more runs a round first, and at the end the PTRS queue runs until empty, then the inversion
/// queue. The draws thus depend only on the input and the state of `rng`.
#[inline(always)]
fn fill_all<const AVX512: bool>(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
    let mut ptrs = PtrsQueue::new();
    let mut inv = InvQueue::new();
    let mut mean = [0.0; STEP];
    for start in (0..x.len()).step_by(STEP) {
        if ptrs.n > LANES - STEP {
            ptrs.round::<AVX512>(rng, x);
        }
        if inv.n > LANES - STEP {
            inv.run(rng, x);
        }
        let end = (start + STEP).min(x.len());
        let xs = &mut x[start..end];
        for (m, v) in mean.iter_mut().zip(xs.iter_mut()) {
            *m = pixel_mean(*v, scale);
            *v = 0.0;
        }
        let mean = &mean[..xs.len()];
        if xs.len() == STEP && mean.iter().fold(true, |all, &m| all & (m >= PTRS_MIN)) {
            ptrs.push_all(start, mean);
        } else if mean.iter().fold(false, |any, &m| any | (m > 0.0)) {
            for (i, &lam) in mean.iter().enumerate() {
                inv.push(start + i, lam);
                ptrs.push(start + i, lam);
            }
        }
    }
    while ptrs.n > 0 {
        ptrs.round::<AVX512>(rng, x);
    }
    if inv.n > 0 {
        inv.run(rng, x);
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn fill_avx2(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
    fill_all::<false>(rng, scale, x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma")]
fn fill_avx512(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
    fill_all::<true>(rng, scale, x)
}

/// [`fill_all`] compiled for the widest vector extension the CPU has. The variants compute the
/// same operations in the same order (no fused multiply-add; AVX-512's compress only moves
/// data), so they give the same bits.
fn poisson_fill(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::cpu::avx512() {
            // SAFETY: the CPU has these features (the AVX-512 tier needs F, VL, DQ, BW, AVX2
            // and FMA; checked just above).
            return unsafe { fill_avx512(rng, scale, x) };
        }
        if crate::cpu::avx2() {
            // SAFETY: as above.
            return unsafe { fill_avx2(rng, scale, x) };
        }
    }
    fill_all::<false>(rng, scale, x)
}

/// Seed of one of the independent random streams of run `run` of an experiment.
pub fn run_seed(seed: u64, run: u64, purpose: u64) -> u64 {
    // SplitMix64 finaliser over the three words.
    let mut z = seed
        .wrapping_add(run.wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(purpose.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moments(lam: f64, n: usize) -> (f64, f64) {
        let mut rng = stream_rng(7, lam.to_bits());
        let xs: Vec<f64> = (0..n).map(|_| poisson(&mut rng, lam)).collect();
        mean_var(&xs)
    }

    fn mean_var(xs: &[f64]) -> (f64, f64) {
        let n = xs.len() as f64;
        let m = xs.iter().sum::<f64>() / n;
        let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
        (m, v)
    }

    /// 5 sigma check of the sample mean and variance of `n` Poisson(lam) variates.
    fn check_moments(lam: f64, n: usize, (m, v): (f64, f64)) {
        let sm = 5.0 * (lam / n as f64).sqrt();
        let sv = 5.0 * lam * (2.0 / n as f64 + 1.0 / (lam * n as f64)).sqrt();
        assert!((m - lam).abs() < sm, "lam {lam}: mean {m}");
        assert!((v - lam).abs() < sv, "lam {lam}: var {v}");
    }

    /// Exact Poisson pmf for k = 0..len by recursion in f64.
    fn pmf(lam: f64, len: usize) -> Vec<f64> {
        let mut p = vec![(-lam).exp()];
        for k in 1..len {
            p.push(p[k - 1] * lam / k as f64);
        }
        p
    }

    /// A pupil-like frame: 4 x 64 x 64, zeros outside a disc, fractions for means up to ~100 at
    /// scale 1e6.
    fn pupil_frame() -> Vec<f32> {
        let n = 64;
        (0..4 * n * n)
            .map(|i| {
                let (q, p) = (i / (n * n), i % (n * n));
                let (r, c) = ((p / n) as f32 - 31.5, (p % n) as f32 - 31.5);
                let edge = (32.0 - (r * r + c * c).sqrt()).clamp(0.0, 1.0);
                edge * (70.0 + 25.0 * (0.13 * r + 0.07 * c + q as f32).sin()) * 1e-6
            })
            .collect()
    }

    #[test]
    fn poisson_mean_and_variance() {
        for &lam in &[0.3, 3.0, 9.9, 10.0, 77.0, 1e4] {
            let n = 200_000;
            check_moments(lam, n, moments(lam, n));
        }
    }

    #[test]
    fn noise_mean_and_variance() {
        for &lam in &[0.3f32, 3.0, 9.9, 10.0, 77.0, 1e4] {
            let n = 200_000;
            let mut x = vec![lam; n];
            add_poisson_noise(&mut stream_rng(11, u64::from(lam.to_bits())), 1.0, &mut x);
            let xs: Vec<f64> = x.iter().map(|&v| f64::from(v)).collect();
            check_moments(f64::from(lam), n, mean_var(&xs));
        }
    }

    #[test]
    fn noise_histogram_fits_the_pmf() {
        /// Chi-square of `counts` against the pmf over bins with >= 10 expected, the tails pooled
        /// into the outer ones; returns (statistic, degrees of freedom).
        fn chi2(lam: f64, counts: &[u64], n: f64) -> (f64, f64) {
            let p = pmf(lam, counts.len());
            let lo = p.iter().position(|&q| q * n >= 10.0).unwrap();
            let hi = p.iter().rposition(|&q| q * n >= 10.0).unwrap();
            let bin = |r: std::ops::Range<usize>| {
                let c = r.clone().map(|k| counts[k] as f64).sum::<f64>();
                (c, r.map(|k| p[k]).sum::<f64>())
            };
            let mut bins = vec![bin(0..lo + 1)];
            bins.extend((lo + 1..hi).map(|k| bin(k..k + 1)));
            bins.push(bin(hi..counts.len()));
            let stat = bins
                .iter()
                .map(|&(c, q)| (c - n * q).powi(2) / (n * q))
                .sum();
            (stat, (bins.len() - 1) as f64)
        }
        let n = 300_000;
        for &lam in &[2.5f32, 30.0, 77.0] {
            let lam64 = f64::from(lam);
            let len = (lam64 + 20.0 * lam64.sqrt() + 20.0) as usize;
            let hist = |xs: &mut dyn Iterator<Item = f64>| {
                let mut c = vec![0u64; len];
                for v in xs {
                    c[(v.max(0.0) as usize).min(len - 1)] += 1;
                }
                c
            };
            let mut x = vec![lam; n];
            add_poisson_noise(&mut stream_rng(5, u64::from(lam.to_bits())), 1.0, &mut x);
            let (stat, dof) = chi2(lam64, &hist(&mut x.iter().map(|&v| f64::from(v))), n as f64);
            // About 1e-6 false alarms: mean dof, standard deviation sqrt(2 dof).
            let limit = dof + 6.0 * (2.0 * dof).sqrt();
            assert!(stat < limit, "lam {lam}: chi2 {stat} over {dof} dof");
            // The rounded normal approximation fails the same test.
            let mut rng = stream_rng(6, 0);
            let mut approx = (0..n).map(|_| (lam64 + lam64.sqrt() * normal(&mut rng)).round());
            let (bad, _) = chi2(lam64, &hist(&mut approx), n as f64);
            assert!(
                bad > 2.0 * limit,
                "lam {lam}: normal approximation chi2 {bad}"
            );
        }
    }

    #[test]
    fn poisson_pmf_matches_at_small_k() {
        // P(k = 70) for lam = 77 from the exact pmf.
        let lam: f64 = 77.0;
        let n = 400_000;
        let mut rng = stream_rng(3, 0);
        let hits = (0..n).filter(|_| poisson(&mut rng, lam) == 70.0).count() as f64 / n as f64;
        let p = pmf(lam, 71)[70];
        assert!(
            (hits - p).abs() < 5.0 * (p / n as f64).sqrt(),
            "{hits} vs {p}"
        );
    }

    #[test]
    fn exp_and_ln_match_std() {
        let mut x = 1e-300f64;
        while x < 1e300 {
            assert!(
                (ln(x) - x.ln()).abs() <= 2.0 * f64::EPSILON * x.ln().abs().max(1.0),
                "{x}"
            );
            x *= 1.0137;
        }
        let mut x = -700.0f64;
        while x < 700.0 {
            assert!((exp(x) / x.exp() - 1.0).abs() <= 3.0 * f64::EPSILON, "{x}");
            x += 0.0173;
        }
    }

    #[test]
    fn ln_pmf_is_accurate() {
        for &lam in &[10.0, 77.0, 1e4] {
            // ln k! by compensated summation.
            let (mut ln_fact, mut carry) = (0f64, 0f64);
            for k in 0..30_000 {
                if k > 0 {
                    let y = (k as f64).ln() - carry;
                    let t = ln_fact + y;
                    carry = (t - ln_fact) - y;
                    ln_fact = t;
                }
                let exact = -lam + k as f64 * f64::ln(lam) - ln_fact;
                let got = ln_pmf_sum(k as f64, ln_pmf_parts(lam, k as f64, 3.0, 3.0));
                // The rounding of the terms of `exact`, and 1e-13 relative.
                let tol = 4.0 * f64::EPSILON * (lam + ln_fact) + 1e-13 * exact.abs().max(1.0);
                assert!((got - exact).abs() < tol, "{lam} {k}: {got} vs {exact}");
            }
        }
    }

    #[test]
    fn noise_is_deterministic() {
        let frame = pupil_frame();
        let run = |seed: u64, scale: f32| {
            let mut x = frame.clone();
            add_poisson_noise(&mut stream_rng(seed, 9), scale, &mut x);
            x.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        };
        for scale in [1e4, 1e6, 1e8] {
            assert_eq!(run(1, scale), run(1, scale));
            assert_ne!(run(1, scale), run(2, scale));
        }
    }

    /// The words that `fill_words` gives, drawn from `rng.fill` itself.
    fn reference_words(rng: &mut ChaCha8Rng, n: usize) -> Vec<u64> {
        use rand::RngExt;
        let start = rng.get_word_pos().next_multiple_of(16);
        rng.set_word_pos(start);
        let mut words = vec![0; n];
        rng.fill(&mut words[..]);
        rng.set_word_pos(start + 16 * n.div_ceil(8) as u128);
        words
    }

    #[test]
    fn fill_words_matches_rand_chacha() {
        for (skip, n) in [
            (0, 1),
            (0, 8),
            (3, 7),
            (16, 100),
            (5, 128),
            (0, 129),
            (31, 256),
        ] {
            let mut rng = stream_rng(9, 77);
            rng.set_word_pos(u128::from(u64::MAX) * 16 - 40); // across the counter's carry
            let mut want_rng = rng.clone();
            for _ in 0..skip {
                rng.next_u32();
                want_rng.next_u32();
            }
            let mut words = [0; LANES];
            fill_words(&mut rng, &mut words, n);
            assert_eq!(
                words[..n],
                reference_words(&mut want_rng, n)[..],
                "{skip} {n}"
            );
            assert_eq!(rng.get_word_pos(), want_rng.get_word_pos());
            assert_eq!(rng.next_u64(), want_rng.next_u64());
        }
    }

    /// A scalar transcription of `fill_all`: the queues, the rounds and the draws.
    fn reference_noise(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
        fn round(rng: &mut ChaCha8Rng, x: &mut [f32], queue: &mut Vec<(usize, f64)>) {
            let words = reference_words(rng, queue.len());
            let mut w = words.iter();
            queue.retain(|&(i, lam)| {
                let a = ptrs_attempt(lam, *w.next().unwrap());
                x[i] = a.k as f32;
                !a.accepted(lam)
            });
        }
        fn run(rng: &mut ChaCha8Rng, x: &mut [f32], queue: &mut Vec<(usize, f64)>) {
            let words = reference_words(rng, queue.len());
            for (&(i, lam), &w) in queue.iter().zip(&words) {
                x[i] = invert(lam, uniform52(w)) as f32;
            }
            queue.clear();
        }
        let (mut ptrs, mut inv) = (Vec::new(), Vec::new());
        for start in (0..x.len()).step_by(STEP) {
            if ptrs.len() > LANES - STEP {
                round(rng, x, &mut ptrs);
            }
            if inv.len() > LANES - STEP {
                run(rng, x, &mut inv);
            }
            for i in start..(start + STEP).min(x.len()) {
                let lam = pixel_mean(x[i], scale);
                x[i] = 0.0;
                if lam >= PTRS_MIN {
                    ptrs.push((i, lam));
                } else if lam > 0.0 {
                    inv.push((i, lam));
                }
            }
        }
        while !ptrs.is_empty() {
            round(rng, x, &mut ptrs);
        }
        if !inv.is_empty() {
            run(rng, x, &mut inv);
        }
    }

    /// Every compiled variant this CPU runs against the scalar transcription, bit for bit.
    #[test]
    fn noise_matches_scalar_reference() {
        type Fill = fn(&mut ChaCha8Rng, f32, &mut [f32]);
        let mut variants: Vec<(&str, Fill)> = vec![("portable", fill_all::<false>)];
        #[cfg(target_arch = "x86_64")]
        {
            if crate::cpu::avx2() {
                // SAFETY: the CPU has these features.
                variants.push(("avx2", |r, s, x| unsafe { fill_avx2(r, s, x) }));
            }
            if crate::cpu::avx512() {
                // SAFETY: as above.
                variants.push(("avx512", |r, s, x| unsafe { fill_avx512(r, s, x) }));
            }
        }
        let mut frame = pupil_frame();
        frame[100] = f32::NAN;
        frame[5000] = -1.0;
        frame.truncate(16_381); // a partial last step
        for scale in [1e4f32, 1.3e5, 1e6, 1e8] {
            let mut want = frame.clone();
            let mut rng = stream_rng(4, 1);
            reference_noise(&mut rng, scale, &mut want);
            let after = rng.next_u64();
            for &(name, fill) in &variants {
                let mut x = frame.clone();
                let mut rng = stream_rng(4, 1);
                fill(&mut rng, scale, &mut x);
                let same = x.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(same, "{name} at {scale}");
                assert_eq!(rng.next_u64(), after, "{name} at {scale}");
            }
        }
    }

    #[test]
    fn noise_edge_cases() {
        let mut x = [0.0, -3.0, f32::NAN, -0.0, f32::NEG_INFINITY];
        add_poisson_noise(&mut stream_rng(1, 1), 1e6, &mut x);
        assert!(x.iter().all(|&v| v.to_bits() == 0), "{x:?}");
        // Huge means: finite, no NaN, and the right mean.
        let n = 50_000;
        let mut x = vec![1.0f32; n];
        add_poisson_noise(&mut stream_rng(1, 2), 1e9, &mut x);
        assert!(x.iter().all(|v| v.is_finite()));
        let m = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n as f64;
        assert!(
            (m - 1e9).abs() < 5.0 * (1e9 / n as f64).sqrt() + 64.0,
            "{m}"
        );
        let mut x = [f32::MAX, f32::INFINITY, 1e30];
        add_poisson_noise(&mut stream_rng(1, 3), 1.0, &mut x);
        assert!(x.iter().all(|v| v.is_finite() && *v > 0.0), "{x:?}");
        assert_eq!(poisson(&mut stream_rng(1, 4), f64::NAN), 0.0);
        assert_eq!(poisson(&mut stream_rng(1, 4), -2.0), 0.0);
        assert!(poisson(&mut stream_rng(1, 4), f64::INFINITY).is_finite());
    }

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4).map(|_| stream_rng(1, 2).next_u64()).collect();
        assert!(a.iter().all(|&x| x == a[0]));
        assert_ne!(stream_rng(1, 2).next_u64(), stream_rng(1, 3).next_u64());
        assert_ne!(stream_rng(1, 2).next_u64(), stream_rng(2, 2).next_u64());
    }

    /// Median time of `add_poisson_noise` on [`pupil_frame`] (one core), per photon count:
    /// `cargo test -p nlwfs-core --release --lib noise_timing -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn noise_timing() {
        let frame = pupil_frame();
        let mut rng = stream_rng(1, 0);
        for scale in [1e4f32, 1e5, 1e6, 1e8] {
            let mut x = frame.clone();
            let mut t: Vec<f64> = (0..4000)
                .map(|_| {
                    x.copy_from_slice(&frame);
                    let t0 = std::time::Instant::now();
                    add_poisson_noise(&mut rng, scale, &mut x);
                    t0.elapsed().as_secs_f64() * 1e6
                })
                .collect();
            t.sort_by(f64::total_cmp);
            let q = |f: f64| t[(f * (t.len() - 1) as f64) as usize];
            println!(
                "photons {scale:e}: median {:.1} us (10% {:.1}, 90% {:.1})",
                q(0.5),
                q(0.1),
                q(0.9)
            );
        }
    }
}
