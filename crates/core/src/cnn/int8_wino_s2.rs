//! Exact fast algorithm for the stride-2 3x3 int8 convolution (conv3) on the AVX2 path: 25
//! multiplies per 2x2 output tile and input/output channel pair instead of 36 (1.44x fewer
//! `vpmaddwd`), with the same bytes as the direct convolution.
//!
//! In 1D, two outputs of a stride-2 3-tap correlation, `y0 = d0 g0 + d1 g1 + d2 g2` and
//! `y1 = d2 g0 + d3 g1 + d4 g2`, split into the even inputs (taps `g0`, `g2`: a 2-tap
//! correlation of `d0, d2, d4`, done with Winograd F(2, 2), 3 products) and the odd ones (tap
//! `g1`, 2 products): 5 products. With
//!
//! - `B^T = [[1,0,-1,0,0],[0,0,1,0,0],[0,0,-1,0,1],[0,1,0,0,0],[0,0,0,1,0]]` (5 inputs),
//! - `G = [[1,0,0],[1,0,1],[0,0,1],[0,1,0],[0,1,0]]`,
//! - `A^T = [[1,1,0,1,0],[0,1,1,0,1]]`,
//!
//! `y = A^T [ (G g) . (B^T d) ]`, and in 2D (the tensor product) the 2x2 outputs of a 5x5
//! input patch are `y = A^T [ (G g G^T) . (B^T d B) ] A`. No division anywhere, and small
//! ranges: `|V| <= 4 * 255`, `|U| <= 4 * 127`, channel sums `< 32 * 1020 * 508 < 2^24`, the
//! output transform adds 9 of them: exact in int32.
//!
//! The driver, layouts, multiply stage and requantisation are `int8_tiles.rs`'s, shared with
//! Winograd F(4x4, 3x3); this file holds the matrices ([`S2`]).

use std::arch::x86_64::*;

use super::int8::QConv;
use super::int8_tiles::{conv_rows, transformed_weights, weights_len, Tiles};
use super::int8_x86::Region;
use super::CHANNELS;

/// Output pixels per tile side.
const TILE: usize = 2;

/// The stride-2 tiles with the `G`, `B^T` and `A^T` of the module docs.
pub(super) struct S2;

impl Tiles<5, TILE> for S2 {
    const STRIDE: usize = 2;
    const G: [[i32; 3]; 5] = [[1, 0, 0], [1, 0, 1], [0, 0, 1], [0, 1, 0], [0, 1, 0]];

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn bt(d: [__m256i; 5]) -> [__m256i; 5] {
        [
            _mm256_sub_epi16(d[0], d[2]),
            d[2],
            _mm256_sub_epi16(d[4], d[2]),
            d[1],
            d[3],
        ]
    }

    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn at(m: [__m256i; 5]) -> [__m256i; TILE] {
        [
            _mm256_add_epi32(_mm256_add_epi32(m[0], m[1]), m[3]),
            _mm256_add_epi32(_mm256_add_epi32(m[1], m[2]), m[4]),
        ]
    }

    /// `A` carries no scale: the value is the sum.
    #[inline]
    unsafe fn finish(w: __m256i) -> __m256i {
        w
    }
}

/// The transformed weights `U = G g G^T` of a 32 -> 32 channel 3x3 convolution whose int8
/// weights are `q[o][(ky * 3 + kx) * 32 + c]` (`|U| <= 4 * 127`, module docs).
pub(super) fn stride2_weights(q: &[Vec<i8>]) -> Vec<i16> {
    transformed_weights(&S2::G, q)
}

/// Stride-2 3x3 convolution + requantisation of the output rows `rows`, as
/// [`super::int8_x86::conv_avx2_rows`] with `G = 24`, `step = 64`, `stride = 2`, but through
/// the tiles of the module docs (`q.wino` from [`stride2_weights`]); the same bytes. Rows and
/// columns that do not fill a 2x2 tile go through the direct kernel.
///
/// # Safety
/// AVX2; `out` points to `out.1` writable bytes that no one else reads or writes in the rows
/// `rows` during the call; `rows` lies within `0..ho`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn conv_s2_avx2_rows(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    out: (*mut u8, usize),
    ho: usize,
    rows: std::ops::Range<usize>,
) {
    assert!(rows.start <= rows.end && rows.end <= ho && ho >= 1);
    // The last output pixel's window ends at input row 2 (ho - 1) + 2, byte
    // (2 (ho - 1)) * 32 + 96 of it.
    assert!(
        (2 * ho + 1) * row_bytes <= inp.len() && 2 * (ho - 1) * CHANNELS + 96 <= row_bytes,
        "int8 conv input buffer too small"
    );
    assert!(
        ((ho + 1) * (ho + 2) + ho + 1) * CHANNELS <= out.1,
        "int8 conv output buffer too small"
    );
    assert_eq!(q.wino.len(), weights_len(5), "stride-2 weights missing");
    assert!(
        q.w16.len() >= 3 * 24 * CHANNELS * 4,
        "int8 conv i16 weights missing"
    );
    let g = Region {
        row_bytes,
        step: 2 * CHANNELS,
        stride: 2,
        ho,
    };
    // SAFETY: bounds and weights checked above; the rows are ours (caller).
    unsafe { conv_rows::<S2, 5, TILE>(inp, &g, q, out, rows) }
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
        testing::layer(q, stride2_weights(q), bias, mult)
    }

    /// Tile sums against the direct int32 sums (whole buffer random or {0, 255}), and whole
    /// layers against the portable kernel for even and odd input sizes and split row ranges.
    #[test]
    fn stride2_tiles_give_the_direct_sums_and_bytes() {
        if !Tier::Avx2.available() {
            eprintln!("AVX2 not available; stride-2 test skipped");
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        for n in [1usize, 2, 3, 4, 5, 7, 8, 9, 16, 17, 20] {
            let ho = n.div_ceil(2);
            let row_bytes = (n + 2) * CHANNELS;
            let len = (n + 2) * row_bytes;
            // Random weights in [-127, 127], or random signs of 127 (the range extremes).
            for wk in [0, 3] {
                let q = weights(wk, &mut rng);
                let mut bias = [0i32; CHANNELS];
                let mut mult = [0f32; CHANNELS];
                for (b, m) in bias.iter_mut().zip(&mut mult) {
                    *b = rng.random_range(-200_000..=200_000);
                    *m = rng.random_range(1e-5..3e-4);
                }
                let l = layer(&q, bias, mult);
                // Random bytes, or random {0, 255}.
                for ik in [0, 2] {
                    let mut inp = input(ik, len, row_bytes, &mut rng);
                    // Exact sums, border included (any bytes).
                    for y in (0..ho.saturating_sub(1)).step_by(2) {
                        let mut sums = vec![[[0i32; CHANNELS]; TILE * TILE]; 1];
                        // SAFETY: AVX2 (checked); tile 0 of the full tile rows is in bounds.
                        unsafe {
                            let sp = sums.as_mut_ptr() as *mut i32;
                            tile_sums::<S2, 5, TILE>(&inp, row_bytes, &l, y, 0, 1, sp)
                        };
                        for (idx, s) in sums[0].iter().enumerate() {
                            let (yy, xx) = (y + idx / 2, idx % 2);
                            for o in 0..CHANNELS {
                                let mut want = bias[o];
                                for ky in 0..3 {
                                    for kx in 0..3 {
                                        for c in 0..CHANNELS {
                                            let a = inp[(2 * yy + ky) * row_bytes
                                                + (2 * xx + kx) * CHANNELS
                                                + c];
                                            let w = q[o][(ky * 3 + kx) * CHANNELS + c];
                                            want += i32::from(a) * i32::from(w);
                                        }
                                    }
                                }
                                assert_eq!(s[o], want, "n {n} y{yy} x{xx} o{o}");
                            }
                        }
                    }
                    // Whole layers: the padding border is zero as in the network.
                    zero_border(&mut inp, n);
                    let olen = (ho + 2) * (ho + 2) * CHANNELS;
                    let mut want = vec![0u8; olen];
                    conv_portable::<24>(&inp, row_bytes, 2 * CHANNELS, 2, &l, &mut want, ho);
                    for split in [0, 1, 2, 3, ho] {
                        let split = split.min(ho);
                        let mut got = vec![0u8; olen];
                        let o = (got.as_mut_ptr(), got.len());
                        // SAFETY: AVX2 (checked); the two calls write disjoint rows.
                        unsafe {
                            conv_s2_avx2_rows(&inp, row_bytes, &l, o, ho, 0..split);
                            conv_s2_avx2_rows(&inp, row_bytes, &l, o, ho, split..ho);
                        }
                        assert_eq!(got, want, "n {n} w{wk} in{ik} split {split}");
                    }
                }
            }
        }
    }
}
