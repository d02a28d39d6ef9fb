//! AVX2 and AVX-512 VNNI kernels of the int8 network (layouts and arithmetic: `int8.rs`).
//!
//! Convolutions: output channels in the vector lanes (int32 accumulators), one broadcast group
//! of 4 input bytes per step. VNNI: `vpdpbusd` (u8 x s8, 4 products summed into each int32
//! lane, non-saturating), blocks of 8 output pixels = 16 zmm accumulators, the two weight
//! vectors of a group loaded once per block. AVX2 (no VNNI): bytes widened to 16 bit and
//! `vpmaddwd` (exact: 255 * 127 * 2 fits int16 products summed in int32; `vpmaddubsw` would
//! saturate), lanes holding pairs of partial sums that one `vphaddd` per pixel combines (this
//! direct kernel serves the rows and columns that the fast algorithms of `int8_wino.rs` and
//! `int8_wino_s2.rs` leave; conv1 has its own kernel, one broadcast channel pair per tap).
//! Requantisation: `cvtdq2ps`, one `mulps`, clamp to [0, 255], round half to even; the same
//! f32 operations as the portable `requant`, so every ISA gives the same bytes.

use std::arch::x86_64::*;

use super::int8::QConv;
use super::{CHANNELS, HEAD_CHANNELS};

/// Checks the buffer bounds every conv kernel relies on (once per layer).
fn check_conv_bounds<const G: usize>(
    inp: &[u8],
    row_bytes: usize,
    step: usize,
    stride: usize,
    q: &QConv,
    out_len: usize,
    ho: usize,
) {
    assert!(ho >= 1);
    let last_in = (stride * (ho - 1) + 2) * row_bytes + (ho - 1) * step + 4 * G;
    assert!(last_in <= inp.len(), "int8 conv input buffer too small");
    assert!(
        q.w.len() >= 3 * G * CHANNELS * 4,
        "int8 conv weights too small"
    );
    let last_out = (ho * (ho + 2) + ho + 1) * CHANNELS;
    assert!(last_out <= out_len, "int8 conv output buffer too small");
}

/// AVX-512 VNNI 3x3 convolution + requantisation (see `conv_portable` for the arguments).
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn conv_vnni<const G: usize>(
    inp: &[u8],
    row_bytes: usize,
    step: usize,
    stride: usize,
    q: &QConv,
    out: &mut [u8],
    ho: usize,
) {
    // SAFETY: `out` is borrowed mutably for the call; all rows.
    unsafe {
        conv_vnni_rows::<G>(
            inp,
            row_bytes,
            step,
            stride,
            q,
            (out.as_mut_ptr(), out.len()),
            ho,
            0..ho,
        )
    }
}

/// [`conv_vnni`] for the output rows `rows` only, into the output buffer `out` (pointer and
/// length), of which it writes only those rows' pixels.
///
/// # Safety
/// `out` points to `out.1` writable bytes that no one else reads or writes in the rows `rows`
/// during the call; `rows` lies within `0..ho`.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn conv_vnni_rows<const G: usize>(
    inp: &[u8],
    row_bytes: usize,
    step: usize,
    stride: usize,
    q: &QConv,
    out: (*mut u8, usize),
    ho: usize,
    rows: std::ops::Range<usize>,
) {
    assert!(rows.start <= rows.end && rows.end <= ho);
    check_conv_bounds::<G>(inp, row_bytes, step, stride, q, out.1, ho);
    let ip = inp.as_ptr();
    let wp = q.w.as_ptr();
    let op = out.0;
    // SAFETY: every access below stays within the bounds checked by `check_conv_bounds`
    // (unaligned loads/stores only).
    unsafe {
        let b = [
            _mm512_loadu_si512(q.bias.as_ptr() as *const _),
            _mm512_loadu_si512(q.bias.as_ptr().add(16) as *const _),
        ];
        let m = [
            _mm512_loadu_ps(q.mult.as_ptr()),
            _mm512_loadu_ps(q.mult.as_ptr().add(16)),
        ];
        let k = Geom {
            row_bytes,
            step,
            stride,
            out_wp: ho + 2,
        };
        for y in rows {
            let mut x = 0;
            while x + 8 <= ho {
                block_vnni::<8, G>(ip, wp, op, &k, b, m, y, x);
                x += 8;
            }
            while x + 4 <= ho {
                block_vnni::<4, G>(ip, wp, op, &k, b, m, y, x);
                x += 4;
            }
            while x < ho {
                block_vnni::<1, G>(ip, wp, op, &k, b, m, y, x);
                x += 1;
            }
        }
    }
}

/// Addressing of one convolution.
struct Geom {
    row_bytes: usize,
    step: usize,
    stride: usize,
    out_wp: usize,
}

/// # Safety
/// AVX-512 VNNI; the pixels `(y, x0 .. x0 + P)` are within the bounds of `check_conv_bounds`.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
#[inline]
unsafe fn block_vnni<const P: usize, const G: usize>(
    ip: *const u8,
    wp: *const i8,
    op: *mut u8,
    k: &Geom,
    bias: [__m512i; 2],
    mult: [__m512; 2],
    y: usize,
    x0: usize,
) {
    let mut acc = [bias; P];
    for ky in 0..3 {
        // SAFETY: in bounds (caller).
        unsafe {
            let rp = ip.add((k.stride * y + ky) * k.row_bytes + x0 * k.step);
            let wk = wp.add(ky * G * CHANNELS * 4);
            for g in 0..G {
                let w0 = _mm512_loadu_si512(wk.add(g * 128) as *const _);
                let w1 = _mm512_loadu_si512(wk.add(g * 128 + 64) as *const _);
                for p in 0..P {
                    let a = (rp.add(p * k.step + 4 * g) as *const i32).read_unaligned();
                    let a = _mm512_set1_epi32(a);
                    acc[p][0] = _mm512_dpbusd_epi32(acc[p][0], a, w0);
                    acc[p][1] = _mm512_dpbusd_epi32(acc[p][1], a, w1);
                }
            }
        }
    }
    let zero = _mm512_setzero_ps();
    let top = _mm512_set1_ps(255.0);
    for p in 0..P {
        // SAFETY: in bounds (caller).
        unsafe {
            let o = op.add(((y + 1) * k.out_wp + x0 + p + 1) * CHANNELS);
            for j in 0..2 {
                let f = _mm512_mul_ps(_mm512_cvtepi32_ps(acc[p][j]), mult[j]);
                let f = _mm512_min_ps(_mm512_max_ps(f, zero), top);
                let i = _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                    f,
                );
                _mm_storeu_si128(o.add(16 * j) as *mut __m128i, _mm512_cvtepi32_epi8(i));
            }
        }
    }
}

/// AVX2 3x3 convolution + requantisation (see `conv_portable` for the arguments; uses the
/// i16 weights `q.w16`) of the output rows `rows` only, into the output buffer `out`
/// (pointer and length), of which it writes only those rows' pixels.
///
/// # Safety
/// `out` points to `out.1` writable bytes that no one else reads or writes in the rows `rows`
/// during the call; `rows` lies within `0..ho`.
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn conv_avx2_rows<const G: usize>(
    inp: &[u8],
    row_bytes: usize,
    step: usize,
    stride: usize,
    q: &QConv,
    out: (*mut u8, usize),
    ho: usize,
    rows: std::ops::Range<usize>,
) {
    assert!(rows.start <= rows.end && rows.end <= ho);
    check_conv_bounds::<G>(inp, row_bytes, step, stride, q, out.1, ho);
    assert!(
        q.w16.len() >= 3 * G * CHANNELS * 4,
        "int8 conv i16 weights missing"
    );
    let g = Region {
        row_bytes,
        step,
        stride,
        ho,
    };
    // SAFETY: bounds checked above; the rows are ours (caller).
    unsafe { conv_avx2_region::<G>(inp, &g, q, out, rows, 0..ho) }
}

/// AVX2 conv1 (2 -> 32 channels, 3x3, stride 1) + requantisation from the padded input bytes
/// `x0` (`[n + 2][n + 2][2]`) into `out`: per tap, one broadcast pair of input channels (as
/// int16) and four `vpmaddwd` with the tap's weights `q.pairs` (`[9][32 cout][2]` int16), two
/// output pixels per block; the same int32 sums and requantisation as `conv_portable`.
#[target_feature(enable = "avx2")]
pub(super) fn conv1_avx2(x0: &[u8], q: &QConv, out: &mut [u8], n: usize) {
    use super::{IN_CHANNELS, MAX_N};
    assert!((1..=MAX_N).contains(&n));
    let np = n + 2;
    let row = np * IN_CHANNELS;
    assert!(np * row <= x0.len(), "int8 conv1 input buffer too small");
    assert!(
        ((n + 1) * np + 1) * CHANNELS <= out.len(),
        "int8 conv1 output buffer too small"
    );
    assert_eq!(
        q.pairs.len(),
        9 * CHANNELS * 2,
        "int8 conv1 pair weights missing"
    );
    // A ring of the three input rows of one output row, widened to int16: input row `r` in
    // slot `r % 3`, each row widened once.
    let mut rows = [0i16; 3 * (MAX_N + 2) * IN_CHANNELS];
    let wp = q.pairs.as_ptr();
    for y in 0..n {
        for r in if y == 0 { 0..3 } else { y + 2..y + 3 } {
            let src = &x0[r * row..(r + 1) * row];
            let slot = r % 3 * row;
            for (d, &s) in rows[slot..slot + row].iter_mut().zip(src) {
                *d = i16::from(s);
            }
        }
        let slots = [y % 3 * row, (y + 1) % 3 * row, (y + 2) % 3 * row];
        let block = |x: usize, px: usize, out: &mut [u8]| {
            let mut acc = [[_mm256_setzero_si256(); 4]; 2];
            for ky in 0..3 {
                for kx in 0..3 {
                    // SAFETY: tap ky * 3 + kx < 9 of the 9 * 64 weights.
                    let w = unsafe {
                        let t = wp.add((ky * 3 + kx) * CHANNELS * 2);
                        [0, 1, 2, 3].map(|j| _mm256_loadu_si256(t.add(16 * j) as *const _))
                    };
                    for (p, ap) in acc.iter_mut().enumerate().take(px) {
                        // Input pixel (y + ky, x + p + kx): its two channels, one int32.
                        let i = slots[ky] + (x + p + kx) * IN_CHANNELS;
                        // SAFETY: x + p + kx <= n + 1 < np, so i + 2 <= 3 row.
                        let pair = unsafe { (rows.as_ptr().add(i) as *const i32).read_unaligned() };
                        let b = _mm256_set1_epi32(pair);
                        for (a, &wj) in ap.iter_mut().zip(&w) {
                            *a = _mm256_add_epi32(*a, _mm256_madd_epi16(b, wj));
                        }
                    }
                }
            }
            for (p, ap) in acc.iter().enumerate().take(px) {
                // SAFETY: bias has 32 entries.
                let a = [0, 1, 2, 3].map(|j| {
                    _mm256_add_epi32(ap[j], unsafe {
                        _mm256_loadu_si256(q.bias.as_ptr().add(8 * j) as *const _)
                    })
                });
                let o = ((y + 1) * np + x + p + 1) * CHANNELS;
                // SAFETY: o + 32 <= out.len() (asserted for the last pixel).
                unsafe { store_requant(out.as_mut_ptr().add(o), a, &q.mult) };
            }
        };
        let mut x = 0;
        while x + 2 <= n {
            block(x, 2, out);
            x += 2;
        }
        if x < n {
            block(x, 1, out);
        }
    }
}

/// Addressing of one convolution for [`conv_avx2_region`].
pub(super) struct Region {
    /// Bytes per padded input row.
    pub(super) row_bytes: usize,
    /// Bytes between the input windows of neighbouring output pixels.
    pub(super) step: usize,
    /// Convolution stride.
    pub(super) stride: usize,
    /// Output size (`ho x ho`).
    pub(super) ho: usize,
}

/// The direct AVX2 kernel of [`conv_avx2_rows`] for the output pixels `rows x cols`.
///
/// # Safety
/// AVX2; the bounds of `check_conv_bounds` hold for `g` and `q` (and `q.w16` is filled);
/// `out` points to `out.1` writable bytes of which no one else reads or writes the pixels
/// `rows x cols` during the call; `rows` and `cols` lie within `0..g.ho`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn conv_avx2_region<const G: usize>(
    inp: &[u8],
    g: &Region,
    q: &QConv,
    out: (*mut u8, usize),
    rows: std::ops::Range<usize>,
    cols: std::ops::Range<usize>,
) {
    let ip = inp.as_ptr();
    let wp = q.w16.as_ptr();
    let k = Geom {
        row_bytes: g.row_bytes,
        step: g.step,
        stride: g.stride,
        out_wp: g.ho + 2,
    };
    for y in rows {
        for x in cols.clone() {
            let mut acc = [_mm256_setzero_si256(); 8];
            for ky in 0..3 {
                // SAFETY: in bounds (`check_conv_bounds`; w16 has the length of w).
                unsafe {
                    let rp = ip.add((k.stride * y + ky) * k.row_bytes + x * k.step);
                    let wk = wp.add(ky * G * CHANNELS * 4);
                    for g in 0..G {
                        let a = (rp.add(4 * g) as *const i32).read_unaligned();
                        // [a0 a1 a2 a3] repeated, as i16.
                        let a = _mm256_cvtepu8_epi16(_mm_set1_epi32(a));
                        for (c, acc) in acc.iter_mut().enumerate() {
                            let w = _mm256_loadu_si256(wk.add(g * 128 + 16 * c) as *const _);
                            *acc = _mm256_add_epi32(*acc, _mm256_madd_epi16(a, w));
                        }
                    }
                }
            }
            // acc[c] lane pairs (2i, 2i + 1) are the two halves of output channel 4c + i.
            let sums = [0, 1, 2, 3].map(|c2| {
                let hsum = _mm256_hadd_epi32(acc[2 * c2], acc[2 * c2 + 1]);
                let v = _mm256_permute4x64_epi64::<0b11_01_10_00>(hsum);
                // SAFETY: bias has 32 entries; 8 c2 + 8 <= 32.
                _mm256_add_epi32(v, unsafe {
                    _mm256_loadu_si256(q.bias.as_ptr().add(8 * c2) as *const _)
                })
            });
            let o = ((y + 1) * k.out_wp + x + 1) * CHANNELS;
            // SAFETY: `o + CHANNELS <= out.1` (`check_conv_bounds`); pixel `(y, x)` is ours.
            unsafe { store_requant(out.0.add(o), sums, &q.mult) };
        }
    }
}

/// Requantises the 32 int32 sums `acc` (channels `8 i .. 8 i + 8` in `acc[i]`, bias included)
/// with the multipliers `mult` and stores the 32 bytes at `dst`: `cvtdq2ps`, one `mulps`,
/// clamp to [0, 255], round half to even (the portable `requant`), then two saturating packs
/// (no-ops on [0, 255]) and one lane permutation into channel order.
///
/// # Safety
/// AVX2; `dst` points to 32 writable bytes.
#[target_feature(enable = "avx2")]
#[inline]
pub(super) unsafe fn store_requant(dst: *mut u8, acc: [__m256i; 4], mult: &[f32; CHANNELS]) {
    let zero = _mm256_setzero_ps();
    let top = _mm256_set1_ps(255.0);
    let r = [0, 1, 2, 3].map(|i| {
        // SAFETY: 8 i + 8 <= 32.
        let m = unsafe { _mm256_loadu_ps(mult.as_ptr().add(8 * i)) };
        let f = _mm256_mul_ps(_mm256_cvtepi32_ps(acc[i]), m);
        let f = _mm256_min_ps(_mm256_max_ps(f, zero), top);
        _mm256_cvttps_epi32(_mm256_round_ps::<
            { _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC },
        >(f))
    });
    // Per 128-bit lane: dwords r0[0..4] r1[0..4] r2[0..4] r3[0..4] | r0[4..8] ... r3[4..8].
    let b = _mm256_packus_epi16(
        _mm256_packus_epi32(r[0], r[1]),
        _mm256_packus_epi32(r[2], r[3]),
    );
    let b = _mm256_permutevar8x32_epi32(b, _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7));
    // SAFETY: caller.
    unsafe { _mm256_storeu_si256(dst as *mut _, b) };
}

/// fc accumulators `acc[m] = sum_j w[m, j] x[j]` (wrapping int32), VNNI; `w` is `[M][kp]`,
/// `x` has `kp` bytes, `kp` a multiple of 64. Four rows at a time share the loads of `x`.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn fc_vnni(w: &[i8], x: &[u8], acc: &mut [i32]) {
    let (kp, m) = (x.len(), acc.len());
    assert!(kp % 64 == 0 && w.len() == m * kp);
    let mut r = 0;
    while r + 4 <= m {
        fc_rows_vnni::<4>(w, x, acc, r);
        r += 4;
    }
    while r < m {
        fc_rows_vnni::<1>(w, x, acc, r);
        r += 1;
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
#[inline]
fn fc_rows_vnni<const R: usize>(w: &[i8], x: &[u8], acc: &mut [i32], r: usize) {
    let kp = x.len();
    assert!((r + R) * kp <= w.len() && r + R <= acc.len());
    let mut s = [_mm512_setzero_si512(); R];
    let mut j = 0;
    while j < kp {
        // SAFETY: j + 64 <= kp (kp is a multiple of 64) and rows r .. r + R are within w.
        unsafe {
            let xv = _mm512_loadu_si512(x.as_ptr().add(j) as *const _);
            for q in 0..R {
                let wv = _mm512_loadu_si512(w.as_ptr().add((r + q) * kp + j) as *const _);
                s[q] = _mm512_dpbusd_epi32(s[q], xv, wv);
            }
        }
        j += 64;
    }
    for q in 0..R {
        acc[r + q] = _mm512_reduce_add_epi32(s[q]);
    }
}

/// int4 fc accumulators `acc[m] = sum_j u[m, j] x[j] - offset` (wrapping int32), VNNI; `w4`
/// is `[M][kp / 2]` packed nibbles (groups of `FC4_GROUP` weights: byte `i` holds weights `i`
/// and `64 + i`), `kp` a multiple of 128. Four rows at a time share the loads of `x`; the low
/// and high nibbles feed separate accumulators.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn fc4_vnni(w4: &[u8], x: &[u8], offset: i32, acc: &mut [i32]) {
    let (kp, m) = (x.len(), acc.len());
    assert!(kp.is_multiple_of(super::int8::FC4_GROUP) && w4.len() == m * kp / 2);
    let mut r = 0;
    while r + 4 <= m {
        fc4_rows_vnni::<4>(w4, x, offset, acc, r);
        r += 4;
    }
    while r < m {
        fc4_rows_vnni::<1>(w4, x, offset, acc, r);
        r += 1;
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
#[inline]
fn fc4_rows_vnni<const R: usize>(w4: &[u8], x: &[u8], offset: i32, acc: &mut [i32], r: usize) {
    let kp = x.len();
    let half = kp / 2;
    assert!((r + R) * half <= w4.len() && r + R <= acc.len());
    let mask = _mm512_set1_epi8(0x0f);
    let mut lo = [_mm512_setzero_si512(); R];
    let mut hi = [_mm512_setzero_si512(); R];
    let mut j = 0;
    while j < kp {
        // SAFETY: j + 128 <= kp (kp is a multiple of 128); row bytes (r + q) * half + j / 2
        // .. + 64 are within w4 (rows r .. r + R).
        unsafe {
            let x0 = _mm512_loadu_si512(x.as_ptr().add(j) as *const _);
            let x1 = _mm512_loadu_si512(x.as_ptr().add(j + 64) as *const _);
            for q in 0..R {
                let v = _mm512_loadu_si512(w4.as_ptr().add((r + q) * half + j / 2) as *const _);
                let l = _mm512_and_si512(v, mask);
                let h = _mm512_and_si512(_mm512_srli_epi16::<4>(v), mask);
                lo[q] = _mm512_dpbusd_epi32(lo[q], x0, l);
                hi[q] = _mm512_dpbusd_epi32(hi[q], x1, h);
            }
        }
        j += 128;
    }
    for q in 0..R {
        let s = _mm512_reduce_add_epi32(_mm512_add_epi32(lo[q], hi[q]));
        acc[r + q] = s.wrapping_sub(offset);
    }
}

/// As [`fc4_vnni`] with AVX2.
#[target_feature(enable = "avx2")]
pub(super) fn fc4_avx2(w4: &[u8], x: &[u8], offset: i32, acc: &mut [i32]) {
    let (kp, m) = (x.len(), acc.len());
    assert!(kp.is_multiple_of(super::int8::FC4_GROUP) && w4.len() == m * kp / 2);
    let mut r = 0;
    while r + 4 <= m {
        fc4_rows_avx2::<4>(w4, x, offset, acc, r);
        r += 4;
    }
    while r < m {
        fc4_rows_avx2::<1>(w4, x, offset, acc, r);
        r += 1;
    }
}

#[target_feature(enable = "avx2")]
#[inline]
fn fc4_rows_avx2<const R: usize>(w4: &[u8], x: &[u8], offset: i32, acc: &mut [i32], r: usize) {
    let kp = x.len();
    let half = kp / 2;
    assert!((r + R) * half <= w4.len() && r + R <= acc.len());
    let mask = _mm_set1_epi8(0x0f);
    let mut s = [_mm256_setzero_si256(); R];
    let mut j = 0;
    while j < kp {
        // 16 packed bytes at a time: weights j .. j + 16 and j + 64 .. j + 80 of a group.
        for c in 0..4 {
            let k = j + 16 * c;
            // SAFETY: k + 80 <= j + 128 <= kp; row bytes (r + q) * half + k - j / 2 + 16 are
            // within the row's group (rows r .. r + R within w4).
            unsafe {
                let x0 = _mm256_cvtepu8_epi16(_mm_loadu_si128(x.as_ptr().add(k) as *const _));
                let x1 = _mm256_cvtepu8_epi16(_mm_loadu_si128(x.as_ptr().add(k + 64) as *const _));
                for q in 0..R {
                    let p = w4.as_ptr().add((r + q) * half + j / 2 + 16 * c);
                    let v = _mm_loadu_si128(p as *const _);
                    let l = _mm256_cvtepu8_epi16(_mm_and_si128(v, mask));
                    let h = _mm256_cvtepu8_epi16(_mm_and_si128(_mm_srli_epi16::<4>(v), mask));
                    let t = _mm256_add_epi32(_mm256_madd_epi16(x0, l), _mm256_madd_epi16(x1, h));
                    s[q] = _mm256_add_epi32(s[q], t);
                }
            }
        }
        j += 128;
    }
    for q in 0..R {
        let v = _mm_add_epi32(
            _mm256_castsi256_si128(s[q]),
            _mm256_extracti128_si256::<1>(s[q]),
        );
        let v = _mm_add_epi32(v, _mm_shuffle_epi32::<0b01_00_11_10>(v));
        let v = _mm_add_epi32(v, _mm_shuffle_epi32::<0b10_11_00_01>(v));
        acc[r + q] = _mm_cvtsi128_si32(v).wrapping_sub(offset);
    }
}

/// As [`fc_vnni`] with AVX2 (`kp` a multiple of 16).
#[target_feature(enable = "avx2")]
pub(super) fn fc_avx2(w: &[i8], x: &[u8], acc: &mut [i32]) {
    let (kp, m) = (x.len(), acc.len());
    assert!(kp % 16 == 0 && w.len() == m * kp);
    let mut r = 0;
    while r + 4 <= m {
        fc_rows_avx2::<4>(w, x, acc, r);
        r += 4;
    }
    while r < m {
        fc_rows_avx2::<1>(w, x, acc, r);
        r += 1;
    }
}

#[target_feature(enable = "avx2")]
#[inline]
fn fc_rows_avx2<const R: usize>(w: &[i8], x: &[u8], acc: &mut [i32], r: usize) {
    let kp = x.len();
    assert!((r + R) * kp <= w.len() && r + R <= acc.len());
    let mut s = [_mm256_setzero_si256(); R];
    let mut j = 0;
    while j < kp {
        // SAFETY: j + 16 <= kp (kp is a multiple of 16) and rows r .. r + R are within w.
        unsafe {
            let xv = _mm256_cvtepu8_epi16(_mm_loadu_si128(x.as_ptr().add(j) as *const _));
            for q in 0..R {
                let wv = _mm_loadu_si128(w.as_ptr().add((r + q) * kp + j) as *const _);
                s[q] = _mm256_add_epi32(s[q], _mm256_madd_epi16(xv, _mm256_cvtepi8_epi16(wv)));
            }
        }
        j += 16;
    }
    for q in 0..R {
        let v = _mm_add_epi32(
            _mm256_castsi256_si128(s[q]),
            _mm256_extracti128_si256::<1>(s[q]),
        );
        let v = _mm_add_epi32(v, _mm_shuffle_epi32::<0b01_00_11_10>(v));
        let v = _mm_add_epi32(v, _mm_shuffle_epi32::<0b10_11_00_01>(v));
        acc[r + q] = _mm_cvtsi128_si32(v);
    }
}

/// AVX-512 VNNI head (conv6: 1x1, 32 -> 4 channels, + ReLU) from the padded
/// `[h + 2][h + 2][32]` bytes `c` into `feat` (C, H, W): groups of 4 pixels of a row, the 16
/// int32 lanes holding (channel, pixel); the remaining pixels of a row by `int8::head_pixel`.
/// The exact int32 sums and the f32 requantisation of the portable `head` (same bytes).
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub(super) fn head_vnni(
    w: &[[i8; CHANNELS]; HEAD_CHANNELS],
    bias: &[i32; HEAD_CHANNELS],
    mult: &[f32; HEAD_CHANNELS],
    c: &[u8],
    h: usize,
    feat: &mut [u8],
) {
    let hh = h * h;
    assert!(c.len() >= (h + 2) * (h + 2) * CHANNELS && feat.len() >= HEAD_CHANNELS * hh);
    // Lane i = 4 co + p: weights of channel co, dword group g; bias and multiplier of co.
    let wv: [__m512i; 8] = std::array::from_fn(|g| {
        let d: [i32; 16] = std::array::from_fn(|i| {
            let r = &w[i / 4][4 * g..4 * g + 4];
            i32::from_le_bytes([r[0] as u8, r[1] as u8, r[2] as u8, r[3] as u8])
        });
        // SAFETY: 16 i32 = 64 bytes.
        unsafe { _mm512_loadu_si512(d.as_ptr() as *const _) }
    });
    // Lane i reads dword 8 p + g of the 4 pixels (32 dwords: 0..16 `lo`, 16..32 `hi`).
    let idx: [__m512i; 8] = std::array::from_fn(|g| {
        let d: [i32; 16] = std::array::from_fn(|i| (8 * (i % 4) + g) as i32);
        // SAFETY: as above.
        unsafe { _mm512_loadu_si512(d.as_ptr() as *const _) }
    });
    let bv = {
        let d: [i32; 16] = std::array::from_fn(|i| bias[i / 4]);
        // SAFETY: as above.
        unsafe { _mm512_loadu_si512(d.as_ptr() as *const _) }
    };
    let mv = {
        let d: [f32; 16] = std::array::from_fn(|i| mult[i / 4]);
        // SAFETY: 16 f32.
        unsafe { _mm512_loadu_ps(d.as_ptr()) }
    };
    let (zero, top) = (_mm512_setzero_ps(), _mm512_set1_ps(255.0));
    for y in 0..h {
        let mut x = 0;
        while x + 4 <= h {
            let o = ((y + 1) * (h + 2) + x + 1) * CHANNELS;
            // SAFETY: pixels x .. x + 4 of row y: 128 bytes from `o` lie within `c` (x + 4 <=
            // h < h + 2, asserted length); the 4 stores of 4 bytes lie within plane co's row
            // y (x + 4 <= h).
            unsafe {
                let lo = _mm512_loadu_si512(c.as_ptr().add(o) as *const _);
                let hi = _mm512_loadu_si512(c.as_ptr().add(o + 64) as *const _);
                let mut acc = bv;
                for g in 0..8 {
                    let a = _mm512_permutex2var_epi32(lo, idx[g], hi);
                    acc = _mm512_dpbusd_epi32(acc, a, wv[g]);
                }
                let f = _mm512_mul_ps(_mm512_cvtepi32_ps(acc), mv);
                let f = _mm512_min_ps(_mm512_max_ps(f, zero), top);
                let i = _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                    f,
                );
                let b = _mm512_cvtepi32_epi8(i);
                let bytes: [u32; 4] = std::mem::transmute(b);
                for (co, &v) in bytes.iter().enumerate() {
                    (feat.as_mut_ptr().add(co * hh + y * h + x) as *mut u32).write_unaligned(v);
                }
            }
            x += 4;
        }
        while x < h {
            super::int8::head_pixel(w, bias, mult, c, h, y, x, feat);
            x += 1;
        }
    }
}

/// AVX-512 input quantisation of `load_input`, `round_half_even(clamp(v / s, -127, 127))`
/// plus 128, of the x and y differences of one row (`n` each), interleaved into `dst` (`2 n`
/// bytes); the same f32 operations as the portable code (same bytes).
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) fn quantise_row_avx512(cx: &[f32], cy: &[f32], s: f32, dst: &mut [u8]) {
    let n = cx.len();
    assert!(cy.len() == n && dst.len() == 2 * n);
    let (sv, lo, hi) = (
        _mm512_set1_ps(s),
        _mm512_set1_ps(-127.0),
        _mm512_set1_ps(127.0),
    );
    let off = _mm512_set1_epi32(128);
    let q = |v: __m512| {
        let f = _mm512_min_ps(_mm512_max_ps(_mm512_div_ps(v, sv), lo), hi);
        let i = _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(f);
        _mm512_cvtepi32_epi8(_mm512_add_epi32(i, off))
    };
    let mut k = 0;
    while k + 16 <= n {
        // SAFETY: elements k .. k + 16 of cx and cy, bytes 2 k .. 2 k + 32 of dst.
        unsafe {
            let bx = q(_mm512_loadu_ps(cx.as_ptr().add(k)));
            let by = q(_mm512_loadu_ps(cy.as_ptr().add(k)));
            _mm_storeu_si128(
                dst.as_mut_ptr().add(2 * k) as *mut __m128i,
                _mm_unpacklo_epi8(bx, by),
            );
            _mm_storeu_si128(
                dst.as_mut_ptr().add(2 * k + 16) as *mut __m128i,
                _mm_unpackhi_epi8(bx, by),
            );
        }
        k += 16;
    }
    for k in k..n {
        dst[2 * k] = super::int8::quantise_input(cx[k], s);
        dst[2 * k + 1] = super::int8::quantise_input(cy[k], s);
    }
}
