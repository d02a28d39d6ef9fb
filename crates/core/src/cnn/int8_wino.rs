//! Exact integer Winograd F(4x4, 3x3) for the stride-1, 32-channel int8 convolutions (conv2,
//! conv4, conv5) on the AVX2 path: 36 multiplies per 4x4 output tile and input/output channel
//! pair instead of 144 (4x fewer `vpmaddwd`), with the same bytes as the direct convolution.
//!
//! The matrices of Lavin & Gray (2016) with `G` and `A` rescaled to integers: `G' = D G`,
//! `A'' = 24 D^-1 A`, `D = diag(4, 6, 6, 24, 24, 1)`:
//!
//! - `B^T = [[4,0,-5,0,1,0],[0,-4,-4,1,1,0],[0,4,-4,-1,1,0],[0,-2,-1,2,1,0],[0,2,-1,-2,1,0],
//!   [0,4,0,-5,0,1]]`,
//! - `G' = [[1,0,0],[-1,-1,-1],[-1,1,-1],[1,2,4],[1,-2,4],[0,0,1]]`,
//! - `A''^T = [[6,4,4,1,1,0],[0,4,-4,2,-2,0],[0,4,4,4,4,0],[0,4,-4,8,-8,24]]`,
//!
//! so that the 4x4 outputs of a 6x6 input patch `d` (one channel) and 3x3 kernel `g` are
//! `576 y = A''^T [ (G' g G'^T) . (B^T d B) ] A''` (`.`: elementwise). Every quantity is an
//! integer:
//!
//! - `V = B^T d B` of u8 inputs: `|V| <= 10 * 10 * 255 = 25500` (int16);
//! - `U = G' g G'^T` of int8 weights in `[-127, 127]`: `|U| <= 7 * 7 * 127 = 6223` (int16);
//! - `vpmaddwd` adds two products, `< 2 * 25500 * 6223 < 2^31` (exact); the sums over the
//!   channels and the output transform are taken modulo 2^32 (wrapping int32), which gives
//!   `576 y mod 2^32`. Since `|y| <= 288 * 255 * 127 < 2^24`, `y` is recovered exactly:
//!   `(576 y mod 2^32) >> 6` is `9 y mod 2^26` in its low 26 bits, times `9^-1 mod 2^32`
//!   (`0x38E38E39`) it is `y mod 2^26`, and sign extension from bit 25 gives `y`.
//!
//! The driver, the transforms' loops, the multiply stage and the requantisation are shared with
//! the stride-2 tiles (`int8_tiles.rs`); this file holds the matrices ([`F43`]).

use std::arch::x86_64::*;

use super::int8::QConv;
use super::int8_tiles::{conv_rows, transformed_weights, weights_len, Tiles};
use super::int8_x86::Region;
use super::CHANNELS;

/// Output pixels per tile side.
const TILE: usize = 4;
/// `9^-1 mod 2^32`.
const INV9: i32 = 0x38E3_8E39;

/// Winograd F(4x4, 3x3) with the integer `G'`, `B^T` and `A''^T` of the module docs.
pub(super) struct F43;

impl Tiles<6, TILE> for F43 {
    const STRIDE: usize = 1;
    const G: [[i32; 3]; 6] = [
        [1, 0, 0],
        [-1, -1, -1],
        [-1, 1, -1],
        [1, 2, 4],
        [1, -2, 4],
        [0, 0, 1],
    ];

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn bt(d: [__m256i; 6]) -> [__m256i; 6] {
        let sl2 = |x| _mm256_slli_epi16::<2>(x);
        let sl1 = |x| _mm256_slli_epi16::<1>(x);
        let (d0, d1, d2, d3, d4, d5) = (d[0], d[1], d[2], d[3], d[4], d[5]);
        let e = _mm256_sub_epi16(d4, d2);
        let f = sl1(_mm256_sub_epi16(d3, d1));
        [
            _mm256_add_epi16(sl2(_mm256_sub_epi16(d0, d2)), e),
            _mm256_sub_epi16(_mm256_add_epi16(d3, d4), sl2(_mm256_add_epi16(d1, d2))),
            _mm256_add_epi16(_mm256_sub_epi16(d4, d3), sl2(_mm256_sub_epi16(d1, d2))),
            _mm256_add_epi16(e, f),
            _mm256_sub_epi16(e, f),
            _mm256_add_epi16(sl2(_mm256_sub_epi16(d1, d3)), _mm256_sub_epi16(d5, d3)),
        ]
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn at(m: [__m256i; 6]) -> [__m256i; TILE] {
        let sl = |x, k: i32| match k {
            1 => _mm256_slli_epi32::<1>(x),
            2 => _mm256_slli_epi32::<2>(x),
            3 => _mm256_slli_epi32::<3>(x),
            _ => _mm256_slli_epi32::<4>(x),
        };
        let p = _mm256_add_epi32(m[1], m[2]);
        let q = _mm256_sub_epi32(m[1], m[2]);
        let r = _mm256_add_epi32(m[3], m[4]);
        let s = _mm256_sub_epi32(m[3], m[4]);
        let six = _mm256_add_epi32(sl(m[0], 2), sl(m[0], 1));
        let q4 = sl(q, 2);
        [
            _mm256_add_epi32(_mm256_add_epi32(six, sl(p, 2)), r),
            _mm256_add_epi32(q4, sl(s, 1)),
            sl(_mm256_add_epi32(p, r), 2),
            _mm256_add_epi32(
                _mm256_add_epi32(q4, sl(s, 3)),
                _mm256_add_epi32(sl(m[5], 4), sl(m[5], 3)),
            ),
        ]
    }

    /// `w = 576 y mod 2^32 -> y` (module docs).
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn finish(w: __m256i) -> __m256i {
        let u = _mm256_mullo_epi32(_mm256_srai_epi32::<6>(w), _mm256_set1_epi32(INV9));
        _mm256_srai_epi32::<6>(_mm256_slli_epi32::<6>(u))
    }
}

/// The transformed weights `U = G' g G'^T` of a 32 -> 32 channel 3x3 convolution whose int8
/// weights are `q[o][(ky * 3 + kx) * 32 + c]` (`|U| <= 49 * 127`, module docs).
pub(super) fn winograd_weights(q: &[Vec<i8>]) -> Vec<i16> {
    transformed_weights(&F43::G, q)
}

/// Stride-1 3x3 convolution + requantisation of the output rows `rows`, as
/// [`super::int8_x86::conv_avx2_rows`] with `G = 24`, `step = 32`, `stride = 1`, but through
/// Winograd tiles `q.wino` ([`winograd_weights`]); the same bytes. Rows and columns that do
/// not fill a 4x4 tile (`ho` not a multiple of 4, or a range not starting or ending on one)
/// go through the direct kernel.
///
/// # Safety
/// AVX2; `out` points to `out.1` writable bytes that no one else reads or writes in the rows
/// `rows` during the call; `rows` lies within `0..ho`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn conv_wino_avx2_rows(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    out: (*mut u8, usize),
    ho: usize,
    rows: std::ops::Range<usize>,
) {
    assert!(rows.start <= rows.end && rows.end <= ho && ho >= 1);
    assert_eq!(
        row_bytes,
        (ho + 2) * CHANNELS,
        "winograd conv: stride-1 layout only"
    );
    assert!(
        (ho + 2) * row_bytes <= inp.len(),
        "int8 conv input buffer too small"
    );
    assert!(
        ((ho + 1) * (ho + 2) + ho + 1) * CHANNELS <= out.1,
        "int8 conv output buffer too small"
    );
    assert_eq!(q.wino.len(), weights_len(6), "winograd weights missing");
    assert!(
        q.w16.len() >= 3 * 24 * CHANNELS * 4,
        "int8 conv i16 weights missing"
    );
    let g = Region {
        row_bytes,
        step: CHANNELS,
        stride: 1,
        ho,
    };
    // SAFETY: bounds and weights checked above; the rows are ours (caller).
    unsafe { conv_rows::<F43, 6, TILE>(inp, &g, q, out, rows) }
}

#[cfg(test)]
mod tests {
    use super::super::int8::{conv_portable, QConv};
    use super::super::int8_tiles::testing::{input, weights, zero_border};
    use super::super::int8_tiles::{testing, tile_sums};
    use super::*;
    use crate::cpu::Tier;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn layer(q: &[Vec<i8>], bias: [i32; CHANNELS], mult: [f32; CHANNELS]) -> QConv {
        testing::layer(q, winograd_weights(q), bias, mult)
    }

    /// The Winograd tile sums are the exact direct int32 sums, at the extremes of every
    /// intermediate range (all-255 and alternating inputs, +-127 weights) and at random.
    #[test]
    fn tile_sums_are_the_exact_direct_sums() {
        if !Tier::Avx2.available() {
            eprintln!("AVX2 not available; winograd test skipped");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let ho = 12;
        let row_bytes = (ho + 2) * CHANNELS;
        for wk in 0..4 {
            let q = weights(wk, &mut rng);
            let mut bias = [0i32; CHANNELS];
            for b in &mut bias {
                *b = rng.random_range(-(1 << 30)..=(1 << 30));
            }
            let l = layer(&q, bias, [1.0; CHANNELS]);
            for ik in 0..4 {
                let inp = input(ik, (ho + 2) * row_bytes, row_bytes, &mut rng);
                for y in (0..ho).step_by(TILE) {
                    let mut sums = vec![[[0i32; CHANNELS]; TILE * TILE]; 3];
                    // SAFETY: AVX2 (checked); 3 tiles of 6x6 patches within the buffer.
                    unsafe {
                        let sp = sums.as_mut_ptr() as *mut i32;
                        tile_sums::<F43, 6, TILE>(&inp, row_bytes, &l, y, 0, 3, sp)
                    };
                    for (t, st) in sums.iter().enumerate() {
                        for (idx, s) in st.iter().enumerate() {
                            let (yy, xx) = (y + idx / TILE, TILE * t + idx % TILE);
                            for o in 0..CHANNELS {
                                let mut want = bias[o];
                                for ky in 0..3 {
                                    for kx in 0..3 {
                                        for c in 0..CHANNELS {
                                            let a = inp
                                                [(yy + ky) * row_bytes + (xx + kx) * CHANNELS + c];
                                            let w = q[o][(ky * 3 + kx) * CHANNELS + c];
                                            want = want.wrapping_add(i32::from(a) * i32::from(w));
                                        }
                                    }
                                }
                                assert_eq!(s[o], want, "w{wk} in{ik} y{yy} x{xx} o{o}");
                            }
                        }
                    }
                }
            }
        }
    }

    /// Whole layers: the same bytes as the portable direct kernel for odd and even sizes
    /// (partial tiles), and for row ranges split at odd and even rows.
    #[test]
    fn winograd_layer_gives_the_portable_bytes() {
        if !Tier::Avx2.available() {
            eprintln!("AVX2 not available; winograd test skipped");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for ho in [1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 13, 16, 17, 20] {
            let row_bytes = (ho + 2) * CHANNELS;
            let len = (ho + 2) * row_bytes;
            for wk in [0, 3] {
                let q = weights(wk, &mut rng);
                let mut bias = [0i32; CHANNELS];
                let mut mult = [0f32; CHANNELS];
                for (b, m) in bias.iter_mut().zip(&mut mult) {
                    *b = rng.random_range(-200_000..=200_000);
                    // Outputs spread over 0..255 (and saturating at both ends).
                    *m = rng.random_range(1e-5..3e-4);
                }
                let l = layer(&q, bias, mult);
                for ik in [0, 2, 3] {
                    // Interior only: the padding border is zero as in the network.
                    let mut inp = input(ik, len, row_bytes, &mut rng);
                    zero_border(&mut inp, ho);
                    let mut want = vec![0u8; len];
                    conv_portable::<24>(&inp, row_bytes, CHANNELS, 1, &l, &mut want, ho);
                    assert!(want.iter().any(|&v| v != 0 && v != 255) || ik == 3);
                    for split in [0, 1, 2, 3, 4, 5, 8, ho] {
                        let split = split.min(ho);
                        let mut got = vec![0u8; len];
                        let o = (got.as_mut_ptr(), got.len());
                        // SAFETY: AVX2 (checked); the two calls write disjoint rows.
                        unsafe {
                            conv_wino_avx2_rows(&inp, row_bytes, &l, o, ho, 0..split);
                            conv_wino_avx2_rows(&inp, row_bytes, &l, o, ho, split..ho);
                        }
                        assert_eq!(got, want, "ho {ho} w{wk} in{ik} split {split}");
                    }
                }
            }
        }
    }
}
