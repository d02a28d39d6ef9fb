//! AVX2+FMA and AVX-512 kernels of the 3x3 convolutions and the fc layer.
//!
//! A block of `P` adjacent output pixels keeps its `P x 32` accumulators in registers; per
//! input value one broadcast times the 32-wide weight row (4 ymm or 2 zmm vectors, loaded once
//! per input channel and reused by the `P` pixels). AVX2: P = 2 (8 accumulators + 4 weights),
//! AVX-512: P = 8 (16 accumulators + 2 weights).

// AVX-512 intrinsics and `target_feature(enable = "avx512*")` need Rust >= 1.89 (the MSRV).

use std::arch::x86_64::*;

use super::CHANNELS;

/// Checks the buffer bounds every kernel relies on (one check per layer, not per access).
fn check_bounds(
    inp: &[f32],
    in_wp: usize,
    stride: usize,
    cin: usize,
    w: &[f32],
    out: &[f32],
    ho: usize,
) {
    assert!(ho >= 1);
    let last_in = ((stride * (ho - 1) + 2) * in_wp + stride * (ho - 1) + 2 + 1) * cin;
    assert!(last_in <= inp.len(), "conv input buffer too small");
    assert!(w.len() >= 9 * cin * CHANNELS, "conv weights too small");
    let last_out = (ho * (ho + 2) + ho + 1) * CHANNELS;
    assert!(last_out <= out.len(), "conv output buffer too small");
}

/// AVX2+FMA 3x3 convolution (padding 1, + ReLU); see `super::conv3x3` for the layouts.
#[target_feature(enable = "avx2,fma")]
pub(super) fn conv3x3_avx2<const CIN: usize>(
    inp: &[f32],
    in_wp: usize,
    stride: usize,
    w: &[f32],
    bias: &[f32; CHANNELS],
    out: &mut [f32],
    ho: usize,
) {
    check_bounds(inp, in_wp, stride, CIN, w, out, ho);
    let ip = inp.as_ptr();
    let wp = w.as_ptr();
    let op = out.as_mut_ptr();
    // SAFETY: all accesses below stay within the bounds checked by `check_bounds`.
    unsafe {
        let b = [
            _mm256_loadu_ps(bias.as_ptr()),
            _mm256_loadu_ps(bias.as_ptr().add(8)),
            _mm256_loadu_ps(bias.as_ptr().add(16)),
            _mm256_loadu_ps(bias.as_ptr().add(24)),
        ];
        for y in 0..ho {
            let mut x = 0;
            while x + 2 <= ho {
                block_avx2::<2, CIN>(ip, in_wp, stride, wp, b, op, ho + 2, y, x);
                x += 2;
            }
            while x < ho {
                block_avx2::<1, CIN>(ip, in_wp, stride, wp, b, op, ho + 2, y, x);
                x += 1;
            }
        }
    }
}

/// # Safety
/// AVX2+FMA; the pixels `(y, x0 .. x0 + P)` are within the bounds of `check_bounds`.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn block_avx2<const P: usize, const CIN: usize>(
    ip: *const f32,
    in_wp: usize,
    stride: usize,
    wp: *const f32,
    bias: [__m256; 4],
    op: *mut f32,
    out_wp: usize,
    y: usize,
    x0: usize,
) {
    let mut acc = [bias; P];
    for ky in 0..3 {
        let row = (stride * y + ky) * in_wp;
        for kx in 0..3 {
            // SAFETY: in bounds (caller).
            unsafe {
                let wk = wp.add((ky * 3 + kx) * CIN * CHANNELS);
                let xb: [*const f32; P] =
                    std::array::from_fn(|p| ip.add((row + stride * (x0 + p) + kx) * CIN));
                for ci in 0..CIN {
                    let wr = wk.add(ci * CHANNELS);
                    let w0 = _mm256_loadu_ps(wr);
                    let w1 = _mm256_loadu_ps(wr.add(8));
                    let w2 = _mm256_loadu_ps(wr.add(16));
                    let w3 = _mm256_loadu_ps(wr.add(24));
                    for p in 0..P {
                        let v = _mm256_broadcast_ss(&*xb[p].add(ci));
                        acc[p][0] = _mm256_fmadd_ps(v, w0, acc[p][0]);
                        acc[p][1] = _mm256_fmadd_ps(v, w1, acc[p][1]);
                        acc[p][2] = _mm256_fmadd_ps(v, w2, acc[p][2]);
                        acc[p][3] = _mm256_fmadd_ps(v, w3, acc[p][3]);
                    }
                }
            }
        }
    }
    let zero = _mm256_setzero_ps();
    for p in 0..P {
        // SAFETY: in bounds (caller).
        unsafe {
            let o = op.add(((y + 1) * out_wp + x0 + p + 1) * CHANNELS);
            for j in 0..4 {
                _mm256_storeu_ps(o.add(8 * j), _mm256_max_ps(acc[p][j], zero));
            }
        }
    }
}

/// AVX-512 3x3 convolution (padding 1, + ReLU); see `super::conv3x3` for the layouts.
#[target_feature(enable = "avx512f,fma")]
pub(super) fn conv3x3_avx512<const CIN: usize>(
    inp: &[f32],
    in_wp: usize,
    stride: usize,
    w: &[f32],
    bias: &[f32; CHANNELS],
    out: &mut [f32],
    ho: usize,
) {
    check_bounds(inp, in_wp, stride, CIN, w, out, ho);
    let ip = inp.as_ptr();
    let wp = w.as_ptr();
    let op = out.as_mut_ptr();
    // SAFETY: all accesses below stay within the bounds checked by `check_bounds`.
    unsafe {
        let b = [
            _mm512_loadu_ps(bias.as_ptr()),
            _mm512_loadu_ps(bias.as_ptr().add(16)),
        ];
        for y in 0..ho {
            let mut x = 0;
            while x + 8 <= ho {
                block_avx512::<8, CIN>(ip, in_wp, stride, wp, b, op, ho + 2, y, x);
                x += 8;
            }
            while x + 4 <= ho {
                block_avx512::<4, CIN>(ip, in_wp, stride, wp, b, op, ho + 2, y, x);
                x += 4;
            }
            while x < ho {
                block_avx512::<1, CIN>(ip, in_wp, stride, wp, b, op, ho + 2, y, x);
                x += 1;
            }
        }
    }
}

/// # Safety
/// AVX-512F; the pixels `(y, x0 .. x0 + P)` are within the bounds of `check_bounds`.
#[target_feature(enable = "avx512f,fma")]
#[inline]
unsafe fn block_avx512<const P: usize, const CIN: usize>(
    ip: *const f32,
    in_wp: usize,
    stride: usize,
    wp: *const f32,
    bias: [__m512; 2],
    op: *mut f32,
    out_wp: usize,
    y: usize,
    x0: usize,
) {
    let mut acc = [bias; P];
    for ky in 0..3 {
        let row = (stride * y + ky) * in_wp;
        for kx in 0..3 {
            // SAFETY: in bounds (caller).
            unsafe {
                let wk = wp.add((ky * 3 + kx) * CIN * CHANNELS);
                let xb: [*const f32; P] =
                    std::array::from_fn(|p| ip.add((row + stride * (x0 + p) + kx) * CIN));
                for ci in 0..CIN {
                    let wr = wk.add(ci * CHANNELS);
                    let w0 = _mm512_loadu_ps(wr);
                    let w1 = _mm512_loadu_ps(wr.add(16));
                    for p in 0..P {
                        let v = _mm512_set1_ps(*xb[p].add(ci));
                        acc[p][0] = _mm512_fmadd_ps(v, w0, acc[p][0]);
                        acc[p][1] = _mm512_fmadd_ps(v, w1, acc[p][1]);
                    }
                }
            }
        }
    }
    let zero = _mm512_setzero_ps();
    for p in 0..P {
        // SAFETY: in bounds (caller).
        unsafe {
            let o = op.add(((y + 1) * out_wp + x0 + p + 1) * CHANNELS);
            _mm512_storeu_ps(o, _mm512_max_ps(acc[p][0], zero));
            _mm512_storeu_ps(o.add(16), _mm512_max_ps(acc[p][1], zero));
        }
    }
}

/// `out[m] = bias[m] + w[m, :] . x` (AVX2+FMA), 4 rows at a time sharing the loads of `x`.
#[target_feature(enable = "avx2,fma")]
pub(super) fn fc_avx2(w: &[f32], bias: &[f32], x: &[f32], out: &mut [f32]) {
    let (k, m) = (x.len(), out.len());
    assert!(bias.len() == m && w.len() == m * k);
    let mut r = 0;
    while r + 4 <= m {
        fc_rows_avx2::<4>(w, bias, x, out, r);
        r += 4;
    }
    while r < m {
        fc_rows_avx2::<1>(w, bias, x, out, r);
        r += 1;
    }
}

#[target_feature(enable = "avx2,fma")]
#[inline]
fn hsum256(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_movehdup_ps(s));
    _mm_cvtss_f32(s)
}

#[target_feature(enable = "avx2,fma")]
#[inline]
fn fc_rows_avx2<const R: usize>(w: &[f32], bias: &[f32], x: &[f32], out: &mut [f32], r: usize) {
    let k = x.len();
    assert!((r + R) * k <= w.len() && r + R <= out.len() && r + R <= bias.len());
    let k8 = k / 8 * 8;
    let mut acc = [_mm256_setzero_ps(); R];
    let mut j = 0;
    while j < k8 {
        // SAFETY: j + 8 <= k and rows r .. r + R are within w (checked above).
        unsafe {
            let xv = _mm256_loadu_ps(x.as_ptr().add(j));
            for q in 0..R {
                let wv = _mm256_loadu_ps(w.as_ptr().add((r + q) * k + j));
                acc[q] = _mm256_fmadd_ps(wv, xv, acc[q]);
            }
        }
        j += 8;
    }
    for q in 0..R {
        let row = &w[(r + q) * k..(r + q + 1) * k];
        let mut s = hsum256(acc[q]);
        for jj in k8..k {
            s = row[jj].mul_add(x[jj], s);
        }
        out[r + q] = bias[r + q] + s;
    }
}

/// `out[m] = bias[m] + w[m, :] . x` (AVX-512), 4 rows at a time sharing the loads of `x`.
#[target_feature(enable = "avx512f,fma")]
pub(super) fn fc_avx512(w: &[f32], bias: &[f32], x: &[f32], out: &mut [f32]) {
    let (k, m) = (x.len(), out.len());
    assert!(bias.len() == m && w.len() == m * k);
    let mut r = 0;
    while r + 4 <= m {
        fc_rows_avx512::<4>(w, bias, x, out, r);
        r += 4;
    }
    while r < m {
        fc_rows_avx512::<1>(w, bias, x, out, r);
        r += 1;
    }
}

#[target_feature(enable = "avx512f,fma")]
#[inline]
fn fc_rows_avx512<const R: usize>(w: &[f32], bias: &[f32], x: &[f32], out: &mut [f32], r: usize) {
    let k = x.len();
    assert!((r + R) * k <= w.len() && r + R <= out.len() && r + R <= bias.len());
    let k16 = k / 16 * 16;
    let mut acc = [_mm512_setzero_ps(); R];
    let mut j = 0;
    while j < k16 {
        // SAFETY: j + 16 <= k and rows r .. r + R are within w (checked above).
        unsafe {
            let xv = _mm512_loadu_ps(x.as_ptr().add(j));
            for q in 0..R {
                let wv = _mm512_loadu_ps(w.as_ptr().add((r + q) * k + j));
                acc[q] = _mm512_fmadd_ps(wv, xv, acc[q]);
            }
        }
        j += 16;
    }
    for q in 0..R {
        let row = &w[(r + q) * k..(r + q + 1) * k];
        let mut s = _mm512_reduce_add_ps(acc[q]);
        for jj in k16..k {
            s = row[jj].mul_add(x[jj], s);
        }
        out[r + q] = bias[r + q] + s;
    }
}
