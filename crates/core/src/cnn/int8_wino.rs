//! Exact integer Winograd F(2x2, 3x3) for the stride-1, 32-channel int8 convolutions (conv2,
//! conv4, conv5) on the AVX2 path: 16 multiplies per 2x2 output tile and input/output channel
//! pair instead of 36 (2.25x fewer `vpmaddwd`), with the same bytes as the direct convolution.
//!
//! With `B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]]`,
//! `G2 = 2 G = [[2,0,0],[1,1,1],[1,-1,1],[0,0,2]]` and `A^T = [[1,1,1,0],[0,1,-1,-1]]`, the
//! 2x2 outputs of a 4x4 input patch `d` (one channel) and 3x3 kernel `g` are
//! `4 y = A^T [ (G2 g G2^T) . (B^T d B) ] A` (`.`: elementwise). Every quantity is an integer
//! and bounded, so the arithmetic is exact and `y = (4 y) >> 2` is the direct sum, bit for bit:
//!
//! - `V = B^T d B` of u8 inputs: `|V| <= 4 * 255 = 1020` (int16);
//! - `U = G2 g G2^T` of int8 weights in `[-127, 127]`: `|U| <= 9 * 127 = 1143` (int16);
//! - `sum_c U V` over 32 input channels: `<= 32 * 1143 * 1020 < 2^26`, and the output transform
//!   adds 9 such terms: `< 2^30` (int32, no overflow; `vpmaddwd` pairs cannot both be -2^15).
//!
//! Layouts: `U` is `[16 pos][16 channel pairs][32 cout][2]` int16 (`pos = 4 xi + nu`, `xi`
//! along the kernel rows), so that one `vpmaddwd` of a broadcast channel pair of `V` with 8
//! output channels x 2 input channels of `U` adds 16 products into 8 int32 lanes.

use std::arch::x86_64::*;

use super::int8::QConv;
use super::int8_x86::{conv_avx2_region, Region};
use super::CHANNELS;

/// `G2 = 2 G` of F(2, 3).
const G2: [[i32; 3]; 4] = [[2, 0, 0], [1, 1, 1], [1, -1, 1], [0, 0, 2]];
/// Positions of the 4x4 transformed tile.
const POS: usize = 16;
/// Input channel pairs.
const PAIRS: usize = CHANNELS / 2;
/// Tiles per register block of the multiply stage.
const T: usize = 4;

/// The transformed weights `U = G2 g G2^T` of a 32 -> 32 channel 3x3 convolution whose int8
/// weights are `q[o][(ky * 3 + kx) * 32 + c]`, in the layout of the module docs.
pub(super) fn winograd_weights(q: &[Vec<i8>]) -> Vec<i16> {
    assert_eq!(q.len(), CHANNELS);
    let mut u = vec![0i16; POS * PAIRS * CHANNELS * 2];
    for (o, qo) in q.iter().enumerate() {
        assert_eq!(qo.len(), 9 * CHANNELS);
        for c in 0..CHANNELS {
            let g = |ky: usize, kx: usize| i32::from(qo[(ky * 3 + kx) * CHANNELS + c]);
            for xi in 0..4 {
                for nu in 0..4 {
                    let mut s = 0i32;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            s += G2[xi][ky] * G2[nu][kx] * g(ky, kx);
                        }
                    }
                    let pos = 4 * xi + nu;
                    // |s| <= 9 * 127 (module docs).
                    u[((pos * PAIRS + c / 2) * CHANNELS + o) * 2 + c % 2] = s as i16;
                }
            }
        }
    }
    u
}

/// Stride-1 3x3 convolution + requantisation of the output rows `rows`, as
/// [`super::int8_x86::conv_avx2_rows`] with `G = 24`, `step = 32`, `stride = 1`, but through
/// Winograd tiles `q.wino` ([`winograd_weights`]); the same bytes. Rows and columns that do
/// not fill a 2x2 tile (odd `ho`, or a range starting or ending on an odd row) go through the
/// direct kernel.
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
    assert_eq!(
        q.wino.len(),
        POS * PAIRS * CHANNELS * 2,
        "winograd weights missing"
    );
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
    let (mut y, end) = (rows.start, rows.end);
    if y % 2 == 1 && y < end {
        // SAFETY: bounds checked above; row `y` is ours.
        unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..y + 1, 0..ho) };
        y += 1;
    }
    let tiles = ho / 2;
    while y + 2 <= end {
        let mut tx = 0;
        while tx < tiles {
            let nt = (tiles - tx).min(T);
            // SAFETY: the tiles' input patches (rows y..y + 4, columns 2 tx .. 2 (tx + nt) + 2,
            // padded coordinates) and output pixels lie within the bounds checked above.
            unsafe {
                match nt {
                    4 => tile_block::<4>(inp, row_bytes, q, out.0, ho, y, tx),
                    3 => tile_block::<3>(inp, row_bytes, q, out.0, ho, y, tx),
                    2 => tile_block::<2>(inp, row_bytes, q, out.0, ho, y, tx),
                    _ => tile_block::<1>(inp, row_bytes, q, out.0, ho, y, tx),
                }
            }
            tx += nt;
        }
        if ho % 2 == 1 {
            // SAFETY: as above; the last column of our rows.
            unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..y + 2, ho - 1..ho) };
        }
        y += 2;
    }
    if y < end {
        // SAFETY: as above.
        unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..end, 0..ho) };
    }
}

/// `V = B^T d B` of the 4x4 patch whose top-left input pixel starts at `p` (padded
/// channels-last bytes, `row_bytes` apart), into `v[pos][c]` (`16 x 32` int16).
///
/// # Safety
/// AVX2; the patch (4 pixels of 32 bytes in each of 4 rows) is readable and `v` points to
/// `16 * 32` writable int16.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn input_transform(p: *const u8, row_bytes: usize, v: *mut i16) {
    for half in 0..2 {
        // t[r][nu]: the row transform of input row r, 16 channels as int16.
        let mut t = [[_mm256_setzero_si256(); 4]; 4];
        for (r, tr) in t.iter_mut().enumerate() {
            // SAFETY: caller (the patch is readable).
            let d = |j: usize| unsafe {
                _mm256_cvtepu8_epi16(_mm_loadu_si128(
                    p.add(r * row_bytes + j * CHANNELS + 16 * half) as *const _,
                ))
            };
            let (d0, d1, d2, d3) = (d(0), d(1), d(2), d(3));
            tr[0] = _mm256_sub_epi16(d0, d2);
            tr[1] = _mm256_add_epi16(d1, d2);
            tr[2] = _mm256_sub_epi16(d2, d1);
            tr[3] = _mm256_sub_epi16(d1, d3);
        }
        for nu in 0..4 {
            let (a, b, e, f) = (t[0][nu], t[1][nu], t[2][nu], t[3][nu]);
            let vals = [
                _mm256_sub_epi16(a, e),
                _mm256_add_epi16(b, e),
                _mm256_sub_epi16(e, b),
                _mm256_sub_epi16(b, f),
            ];
            for (xi, val) in vals.into_iter().enumerate() {
                // SAFETY: pos = 4 xi + nu < 16, channels 16 half .. + 16 of 32 (caller).
                unsafe {
                    _mm256_storeu_si256(v.add((4 * xi + nu) * CHANNELS + 16 * half) as *mut _, val)
                };
            }
        }
    }
}

/// `N` tiles of the tile row starting at output row `y` (even), tile columns `tx .. tx + N`:
/// the int32 sums `bias + conv` of their output pixels (Winograd, exact), then the
/// requantisation into the padded output.
///
/// # Safety
/// AVX2; the patches and output pixels are in bounds (see `conv_wino_avx2_rows`), and no one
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
    let zero = _mm256_setzero_ps();
    let top = _mm256_set1_ps(255.0);
    let out_wp = ho + 2;
    for (t, st) in sums.iter().enumerate() {
        let x0 = 2 * (tx + t);
        for (idx, acc) in st.iter().enumerate() {
            let mut res = [0i32; CHANNELS];
            for c8 in 0..4 {
                // SAFETY: 8 c8 + 8 <= 32 entries of acc, mult and res.
                unsafe {
                    let a = _mm256_loadu_si256(acc.as_ptr().add(8 * c8) as *const _);
                    let f = _mm256_mul_ps(
                        _mm256_cvtepi32_ps(a),
                        _mm256_loadu_ps(q.mult.as_ptr().add(8 * c8)),
                    );
                    let f = _mm256_min_ps(_mm256_max_ps(f, zero), top);
                    let f = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(f);
                    _mm256_storeu_si256(
                        res.as_mut_ptr().add(8 * c8) as *mut _,
                        _mm256_cvttps_epi32(f),
                    );
                }
            }
            let (i, j) = (idx / 2, idx % 2);
            let o = ((y + i + 1) * out_wp + x0 + j + 1) * CHANNELS;
            // SAFETY: output pixel (y + i, x0 + j) is in bounds and ours (caller).
            let dst = unsafe { std::slice::from_raw_parts_mut(out.add(o), CHANNELS) };
            for (d, &v) in dst.iter_mut().zip(&res) {
                *d = v as u8;
            }
        }
    }
}

/// The int32 sums `bias[o] + sum_{ky, kx, c} w[o][ky][kx][c] in[y + i + ky][x + j + kx][c]`
/// (padded coordinates, `x = 2 (tx + t)`) of the 2x2 output pixels `(i, j)` (index `2 i + j`)
/// of `N` tiles: input transform, 16 channel-pair GEMMs on `vpmaddwd`, output transform.
///
/// # Safety
/// AVX2; the 4x4 input patches of the tiles are in bounds and `q.wino` is filled.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn tile_sums<const N: usize>(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    y: usize,
    tx: usize,
) -> [[[i32; CHANNELS]; 4]; N] {
    use std::mem::MaybeUninit;
    // Every entry of v, m and sums is written before it is read (no zeroing: it cost 8 % of
    // the network's time as memset).
    let mut v = MaybeUninit::<[[[i16; CHANNELS]; POS]; N]>::uninit();
    let vp = v.as_mut_ptr() as *mut i16;
    for t in 0..N {
        // SAFETY: caller: the patch of tile tx + t is in bounds; tile t's 16 x 32 entries.
        unsafe {
            input_transform(
                inp.as_ptr().add(y * row_bytes + 2 * (tx + t) * CHANNELS),
                row_bytes,
                vp.add(t * POS * CHANNELS),
            )
        };
    }
    // SAFETY: every entry written just above.
    let v = unsafe { v.assume_init() };
    // m[t][pos][o]: the channel sums of the elementwise products.
    let mut m = MaybeUninit::<[[[i32; CHANNELS]; POS]; N]>::uninit();
    let mptr = m.as_mut_ptr() as *mut i32;
    let up = q.wino.as_ptr();
    for pos in 0..POS {
        for half in 0..2 {
            let mut acc = [[_mm256_setzero_si256(); 2]; N];
            for k in 0..PAIRS {
                // SAFETY: `q.wino` has POS * PAIRS * 32 * 2 entries (caller).
                let (w0, w1) = unsafe {
                    let wp = up.add(((pos * PAIRS + k) * CHANNELS + 16 * half) * 2);
                    (
                        _mm256_loadu_si256(wp as *const _),
                        _mm256_loadu_si256(wp.add(16) as *const _),
                    )
                };
                for t in 0..N {
                    // SAFETY: pair k of v[t][pos] (2 k + 1 < 32).
                    let pair =
                        unsafe { (v[t][pos].as_ptr().add(2 * k) as *const i32).read_unaligned() };
                    let b = _mm256_set1_epi32(pair);
                    acc[t][0] = _mm256_add_epi32(acc[t][0], _mm256_madd_epi16(b, w0));
                    acc[t][1] = _mm256_add_epi32(acc[t][1], _mm256_madd_epi16(b, w1));
                }
            }
            for t in 0..N {
                // SAFETY: 16 half + 16 <= 32 entries of m[t][pos].
                unsafe {
                    let mp = mptr.add((t * POS + pos) * CHANNELS + 16 * half);
                    _mm256_storeu_si256(mp as *mut _, acc[t][0]);
                    _mm256_storeu_si256(mp.add(8) as *mut _, acc[t][1]);
                }
            }
        }
    }
    // SAFETY: every (t, pos, half) written in the loop above.
    let m = unsafe { m.assume_init() };
    let mut sums = MaybeUninit::<[[[i32; CHANNELS]; 4]; N]>::uninit();
    let sp = sums.as_mut_ptr() as *mut i32;
    for (t, mt) in m.iter().enumerate() {
        for c8 in 0..4 {
            // SAFETY: 8 c8 + 8 <= 32 entries of every m[t][pos].
            let ld = |pos: usize| unsafe {
                _mm256_loadu_si256(mt[pos].as_ptr().add(8 * c8) as *const _)
            };
            // Along nu (kernel columns), for each xi: s[xi][0] = m0 + m1 + m2, s[xi][1] =
            // m1 - m2 - m3; then the same along xi.
            let mut s = [[_mm256_setzero_si256(); 2]; 4];
            for (xi, sx) in s.iter_mut().enumerate() {
                let (a, b, c, d) = (ld(4 * xi), ld(4 * xi + 1), ld(4 * xi + 2), ld(4 * xi + 3));
                sx[0] = _mm256_add_epi32(_mm256_add_epi32(a, b), c);
                sx[1] = _mm256_sub_epi32(_mm256_sub_epi32(b, c), d);
            }
            // SAFETY: bias has 32 entries.
            let bias = unsafe { _mm256_loadu_si256(q.bias.as_ptr().add(8 * c8) as *const _) };
            for j in 0..2 {
                let y0 = _mm256_add_epi32(_mm256_add_epi32(s[0][j], s[1][j]), s[2][j]);
                let y1 = _mm256_sub_epi32(_mm256_sub_epi32(s[1][j], s[2][j]), s[3][j]);
                for (i, yi) in [y0, y1].into_iter().enumerate() {
                    // 4 y is exact: shift back and add the bias (wrapping, as the direct sum).
                    let a = _mm256_add_epi32(bias, _mm256_srai_epi32::<2>(yi));
                    // SAFETY: 8 c8 + 8 <= 32.
                    unsafe {
                        _mm256_storeu_si256(
                            sp.add((t * 4 + 2 * i + j) * CHANNELS + 8 * c8) as *mut _,
                            a,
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

    /// A 32 -> 32 layer from int8 weights `q[o][(ky * 3 + kx) * 32 + c]`, with every kernel
    /// layout the AVX2 path uses.
    fn layer(q: &[Vec<i8>], bias: [i32; CHANNELS], mult: [f32; CHANNELS]) -> QConv {
        let w = pack_conv(q, CHANNELS);
        QConv {
            w16: w.iter().map(|&v| i16::from(v)).collect(),
            w,
            wino: winograd_weights(q),
            wt: Vec::new(),
            bias,
            mult,
        }
    }

    /// Weight patterns: random in [-127, 127], all +127, all -127, random signs of 127.
    fn weights(kind: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<i8>> {
        (0..CHANNELS)
            .map(|_| {
                (0..9 * CHANNELS)
                    .map(|_| match kind {
                        0 => rng.random_range(-127..=127),
                        1 => 127,
                        2 => -127,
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

    /// Input patterns over a whole padded buffer: random bytes, all 255, random {0, 255}, and
    /// the worst case for `B^T d B` (255 where `(row + col) % 2 == 0`, else 0).
    fn input(kind: usize, len: usize, row_bytes: usize, rng: &mut ChaCha8Rng) -> Vec<u8> {
        (0..len)
            .map(|i| {
                let (r, c) = (i / row_bytes, (i % row_bytes) / CHANNELS);
                match kind {
                    0 => rng.random(),
                    1 => 255,
                    2 => {
                        if rng.random::<bool>() {
                            255
                        } else {
                            0
                        }
                    }
                    _ => {
                        if (r + c) % 2 == 0 {
                            255
                        } else {
                            0
                        }
                    }
                }
            })
            .collect()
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
        let ho = 8;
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
                for y in (0..ho).step_by(2) {
                    // SAFETY: AVX2 (checked); 4 tiles of 4x4 patches within the buffer.
                    let sums = unsafe { tile_sums::<4>(&inp, row_bytes, &l, y, 0) };
                    for (t, st) in sums.iter().enumerate() {
                        for (idx, s) in st.iter().enumerate() {
                            let (yy, xx) = (y + idx / 2, 2 * t + idx % 2);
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
        for ho in [1, 2, 3, 4, 5, 7, 8, 9, 16, 17] {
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
                    for (i, v) in inp.iter_mut().enumerate() {
                        let (r, c) = (i / row_bytes, (i % row_bytes) / CHANNELS);
                        if r == 0 || c == 0 || r == ho + 1 || c == ho + 1 {
                            *v = 0;
                        }
                    }
                    let mut want = vec![0u8; len];
                    conv_portable::<24>(&inp, row_bytes, CHANNELS, 1, &l, &mut want, ho);
                    assert!(want.iter().any(|&v| v != 0 && v != 255) || ik == 3);
                    for split in [0, 1, 2, 3, ho] {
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
