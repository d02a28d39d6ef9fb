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
//! Layouts as in `int8_wino` (`[25 pos][16 channel pairs][32 cout][2]` int16 weights,
//! `pos = 5 xi + nu`), and the same multiply stage ([`super::int8_wino::gemm_pos`]).

use std::arch::x86_64::*;
use std::mem::MaybeUninit;

use super::int8::QConv;
use super::int8_wino::gemm_pos;
use super::int8_x86::{conv_avx2_region, store_requant, Region};
use super::CHANNELS;

/// `G` (module docs).
const G: [[i32; 3]; 5] = [[1, 0, 0], [1, 0, 1], [0, 0, 1], [0, 1, 0], [0, 1, 0]];
/// Output pixels per tile side.
const TILE: usize = 2;
/// Positions of the 5x5 transformed tile.
const POS: usize = 25;
/// Output pixels per tile.
const PIXELS: usize = TILE * TILE;
/// Input channel pairs.
const PAIRS: usize = CHANNELS / 2;
/// Tiles per register block of the multiply stage.
const T: usize = 2;
/// Tiles per block (their transformed inputs, 12.5 KiB, and one position's weights, 2 KiB,
/// stay in L1).
const BLOCK: usize = 8;

/// The transformed weights `U = G g G^T` of a 32 -> 32 channel 3x3 convolution whose int8
/// weights are `q[o][(ky * 3 + kx) * 32 + c]` (layout: module docs).
pub(super) fn stride2_weights(q: &[Vec<i8>]) -> Vec<i16> {
    assert_eq!(q.len(), CHANNELS);
    let mut u = vec![0i16; POS * PAIRS * CHANNELS * 2];
    for (o, qo) in q.iter().enumerate() {
        assert_eq!(qo.len(), 9 * CHANNELS);
        for c in 0..CHANNELS {
            let g = |ky: usize, kx: usize| i32::from(qo[(ky * 3 + kx) * CHANNELS + c]);
            for xi in 0..5 {
                for nu in 0..5 {
                    let mut s = 0i32;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            s += G[xi][ky] * G[nu][kx] * g(ky, kx);
                        }
                    }
                    // |s| <= 4 * 127 (module docs).
                    u[(((5 * xi + nu) * PAIRS + c / 2) * CHANNELS + o) * 2 + c % 2] = s as i16;
                }
            }
        }
    }
    u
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
    assert_eq!(
        q.wino.len(),
        POS * PAIRS * CHANNELS * 2,
        "stride-2 weights missing"
    );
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
    let (mut y, end) = (rows.start, rows.end);
    if y % TILE == 1 && y < end {
        // SAFETY: bounds checked above; the rows are ours.
        unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..y + 1, 0..ho) };
        y += 1;
    }
    let tiles = ho / TILE;
    while y + TILE <= end {
        let mut tx = 0;
        while tx < tiles {
            let nt = (tiles - tx).min(BLOCK);
            // SAFETY: the tiles' 5x5 input patches (rows 2 y .. 2 y + 5, columns 4 tx .. on)
            // end within the last output pixel's window, and their output pixels are ours.
            unsafe {
                let (i, o) = (inp, out.0);
                match nt {
                    8 => tile_block::<8>(i, row_bytes, q, o, ho, y, tx),
                    7 => tile_block::<7>(i, row_bytes, q, o, ho, y, tx),
                    6 => tile_block::<6>(i, row_bytes, q, o, ho, y, tx),
                    5 => tile_block::<5>(i, row_bytes, q, o, ho, y, tx),
                    4 => tile_block::<4>(i, row_bytes, q, o, ho, y, tx),
                    3 => tile_block::<3>(i, row_bytes, q, o, ho, y, tx),
                    2 => tile_block::<2>(i, row_bytes, q, o, ho, y, tx),
                    _ => tile_block::<1>(i, row_bytes, q, o, ho, y, tx),
                }
            }
            tx += nt;
        }
        if !ho.is_multiple_of(TILE) {
            // SAFETY: as above; the last column of our rows.
            unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..y + TILE, ho - 1..ho) };
        }
        y += TILE;
    }
    if y < end {
        // SAFETY: as above.
        unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..end, 0..ho) };
    }
}

/// `B^T d` of five int16 vectors (module docs).
#[target_feature(enable = "avx2")]
#[inline]
fn bt5(d: [__m256i; 5]) -> [__m256i; 5] {
    [
        _mm256_sub_epi16(d[0], d[2]),
        d[2],
        _mm256_sub_epi16(d[4], d[2]),
        d[1],
        d[3],
    ]
}

/// `A^T m` of five int32 vectors (module docs).
#[target_feature(enable = "avx2")]
#[inline]
fn at5(m: [__m256i; 5]) -> [__m256i; 2] {
    [
        _mm256_add_epi32(_mm256_add_epi32(m[0], m[1]), m[3]),
        _mm256_add_epi32(_mm256_add_epi32(m[1], m[2]), m[4]),
    ]
}

/// `V = B^T d B` of the 5x5 patch whose top-left input pixel starts at `p` into `v[pos][c]`
/// (`25 x 32` int16).
///
/// # Safety
/// AVX2; the patch (5 pixels of 32 bytes in each of 5 rows, `row_bytes` apart) is readable
/// and `v` points to `25 * 32` writable int16.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn input_transform(p: *const u8, row_bytes: usize, v: *mut i16) {
    for half in 0..2 {
        let mut t = [[_mm256_setzero_si256(); 5]; 5];
        for (r, tr) in t.iter_mut().enumerate() {
            // SAFETY: caller (the patch is readable).
            let d = |j: usize| unsafe {
                _mm256_cvtepu8_epi16(_mm_loadu_si128(
                    p.add(r * row_bytes + j * CHANNELS + 16 * half) as *const _,
                ))
            };
            *tr = bt5([d(0), d(1), d(2), d(3), d(4)]);
        }
        for nu in 0..5 {
            let col = bt5([t[0][nu], t[1][nu], t[2][nu], t[3][nu], t[4][nu]]);
            for (xi, val) in col.into_iter().enumerate() {
                // SAFETY: pos = 5 xi + nu < 25, channels 16 half .. + 16 of 32 (caller).
                unsafe {
                    _mm256_storeu_si256(v.add((5 * xi + nu) * CHANNELS + 16 * half) as *mut _, val)
                };
            }
        }
    }
}

/// `N` tiles of the tile row starting at output row `y` (even), tile columns `tx .. tx + N`:
/// their int32 sums ([`tile_sums`]), requantised into the padded output.
///
/// # Safety
/// AVX2; the patches and output pixels are in bounds (see `conv_s2_avx2_rows`), and no one
/// else touches those output pixels.
#[target_feature(enable = "avx2")]
unsafe fn tile_block<const N: usize>(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    out: *mut u8,
    ho: usize,
    y: usize,
    tx: usize,
) {
    // SAFETY: caller.
    let sums = unsafe { tile_sums::<N>(inp, row_bytes, q, y, tx) };
    let out_wp = ho + 2;
    for (t, st) in sums.iter().enumerate() {
        let x0 = TILE * (tx + t);
        for (idx, acc) in st.iter().enumerate() {
            let (i, j) = (idx / TILE, idx % TILE);
            let o = ((y + i + 1) * out_wp + x0 + j + 1) * CHANNELS;
            // SAFETY: 8 c + 8 <= 32 entries of acc; output pixel (y + i, x0 + j) is in bounds
            // and ours (caller).
            unsafe {
                let a =
                    [0, 1, 2, 3].map(|c| _mm256_loadu_si256(acc.as_ptr().add(8 * c) as *const _));
                store_requant(out.add(o), a, &q.mult);
            }
        }
    }
}

/// The int32 sums `bias[o] + sum_{ky, kx, c} w[o][ky][kx][c] in[2 (y + i) + ky][2 (x + j) +
/// kx][c]` (padded input coordinates, `x = 2 (tx + t)`) of the 2x2 output pixels `(i, j)`
/// (index `2 i + j`) of `N` tiles.
///
/// # Safety
/// AVX2; the 5x5 input patches of the tiles are in bounds and `q.wino` is filled.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn tile_sums<const N: usize>(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    y: usize,
    tx: usize,
) -> [[[i32; CHANNELS]; PIXELS]; N] {
    // Every entry of v, m and sums is written before it is read.
    let mut v = MaybeUninit::<[[[i16; CHANNELS]; POS]; N]>::uninit();
    let vp = v.as_mut_ptr() as *mut i16;
    for t in 0..N {
        // SAFETY: caller: the patch of tile tx + t (input row 2 y, column 4 (tx + t)).
        unsafe {
            input_transform(
                inp.as_ptr()
                    .add(2 * y * row_bytes + 2 * TILE * (tx + t) * CHANNELS),
                row_bytes,
                vp.add(t * POS * CHANNELS),
            )
        };
    }
    let mut m = MaybeUninit::<[[[i32; CHANNELS]; POS]; N]>::uninit();
    let mptr = m.as_mut_ptr() as *mut i32;
    let up = q.wino.as_ptr();
    for pos in 0..POS {
        // SAFETY: `q.wino` has POS * PAIRS * 32 * 2 entries (caller); tiles in bounds.
        unsafe {
            let up = up.add(pos * PAIRS * CHANNELS * 2);
            let mut t = 0;
            while t < N {
                let (vt, mt) = (
                    vp.add((t * POS + pos) * CHANNELS) as *const i16,
                    mptr.add((t * POS + pos) * CHANNELS),
                );
                if N - t >= T {
                    gemm_pos::<T, POS>(up, vt, mt);
                } else {
                    gemm_pos::<1, POS>(up, vt, mt);
                }
                t += T.min(N - t);
            }
        }
    }
    // SAFETY: every (t, pos) written in the loop above.
    let m = unsafe { m.assume_init() };
    let mut sums = MaybeUninit::<[[[i32; CHANNELS]; PIXELS]; N]>::uninit();
    let sp = sums.as_mut_ptr() as *mut i32;
    for (t, mt) in m.iter().enumerate() {
        for c8 in 0..4 {
            // SAFETY: 8 c8 + 8 <= 32 entries of every m[t][pos].
            let ld = |pos: usize| unsafe {
                _mm256_loadu_si256(mt[pos].as_ptr().add(8 * c8) as *const _)
            };
            let mut s = [[_mm256_setzero_si256(); TILE]; 5];
            for (xi, sx) in s.iter_mut().enumerate() {
                *sx = at5([0, 1, 2, 3, 4].map(|nu| ld(5 * xi + nu)));
            }
            // SAFETY: bias has 32 entries.
            let bias = unsafe { _mm256_loadu_si256(q.bias.as_ptr().add(8 * c8) as *const _) };
            for j in 0..TILE {
                let col = at5([s[0][j], s[1][j], s[2][j], s[3][j], s[4][j]]);
                for (i, yv) in col.into_iter().enumerate() {
                    // SAFETY: pixel 2 i + j < 4, 8 c8 + 8 <= 32.
                    unsafe {
                        _mm256_storeu_si256(
                            sp.add((t * PIXELS + TILE * i + j) * CHANNELS + 8 * c8) as *mut _,
                            _mm256_add_epi32(bias, yv),
                        )
                    };
                }
            }
        }
    }
    // SAFETY: every (t, pixel, c8) written in the loop above.
    unsafe { sums.assume_init() }
}

#[cfg(test)]
mod tests {
    use super::super::int8::{conv_portable, pack_conv, QConv};
    use super::*;
    use crate::cpu::Tier;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn layer(q: &[Vec<i8>], bias: [i32; CHANNELS], mult: [f32; CHANNELS]) -> QConv {
        let w = pack_conv(q, CHANNELS);
        QConv {
            w16: w.iter().map(|&v| i16::from(v)).collect(),
            w,
            wino: stride2_weights(q),
            pairs: Vec::new(),
            wt: Vec::new(),
            bias,
            mult,
        }
    }

    /// Random weights in [-127, 127] (`kind` 0) or random signs of 127 (the range extremes).
    fn weights(kind: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<i8>> {
        (0..CHANNELS)
            .map(|_| {
                (0..9 * CHANNELS)
                    .map(|_| match kind {
                        0 => rng.random_range(-127..=127),
                        _ => {
                            if rng.random::<bool>() {
                                127
                            } else {
                                -127
                            }
                        }
                    })
                    .collect()
            })
            .collect()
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
            for wk in 0..2 {
                let q = weights(wk, &mut rng);
                let mut bias = [0i32; CHANNELS];
                let mut mult = [0f32; CHANNELS];
                for (b, m) in bias.iter_mut().zip(&mut mult) {
                    *b = rng.random_range(-200_000..=200_000);
                    *m = rng.random_range(1e-5..3e-4);
                }
                let l = layer(&q, bias, mult);
                for ik in 0..2 {
                    let mut inp: Vec<u8> = (0..len)
                        .map(|_| match ik {
                            0 => rng.random(),
                            _ => {
                                if rng.random::<bool>() {
                                    255
                                } else {
                                    0
                                }
                            }
                        })
                        .collect();
                    // Exact sums, border included (any bytes).
                    for y in (0..ho.saturating_sub(1)).step_by(2) {
                        // SAFETY: AVX2 (checked); tile 0 of the full tile rows is in bounds.
                        let sums = unsafe { tile_sums::<1>(&inp, row_bytes, &l, y, 0) };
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
                    for (i, v) in inp.iter_mut().enumerate() {
                        let (r, c) = (i / row_bytes, (i % row_bytes) / CHANNELS);
                        if r == 0 || c == 0 || r == n + 1 || c == n + 1 {
                            *v = 0;
                        }
                    }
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
