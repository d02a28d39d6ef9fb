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
//! Layouts: `U` is `[36 pos][16 channel pairs][32 cout][2]` int16 (`pos = 6 xi + nu`, `xi`
//! along the kernel rows), so that one `vpmaddwd` of a broadcast channel pair of `V` with 8
//! output channels x 2 input channels of `U` adds 16 products into 8 int32 lanes.

use std::arch::x86_64::*;
use std::mem::MaybeUninit;

use super::int8::QConv;
use super::int8_x86::{conv_avx2_region, store_requant, Region};
use super::CHANNELS;

/// `G'` (module docs).
const G: [[i32; 3]; 6] = [
    [1, 0, 0],
    [-1, -1, -1],
    [-1, 1, -1],
    [1, 2, 4],
    [1, -2, 4],
    [0, 0, 1],
];
/// Output pixels per tile side.
const TILE: usize = 4;
/// Positions of the 6x6 transformed tile.
const POS: usize = 36;
/// Output pixels per tile.
const PIXELS: usize = TILE * TILE;
/// Input channel pairs.
const PAIRS: usize = CHANNELS / 2;
/// Tiles per register block of the multiply stage (8 accumulators and 4 weight vectors).
const T: usize = 2;
/// Tiles per block: each position's weights (2 KiB) are loaded once per block from L1, and
/// the block's transformed inputs (18 KiB) stay in L1 too.
const BLOCK: usize = 8;
/// `9^-1 mod 2^32`.
const INV9: i32 = 0x38E3_8E39;

/// The transformed weights `U = G' g G'^T` of a 32 -> 32 channel 3x3 convolution whose int8
/// weights are `q[o][(ky * 3 + kx) * 32 + c]`, in the layout of the module docs.
pub(super) fn winograd_weights(q: &[Vec<i8>]) -> Vec<i16> {
    assert_eq!(q.len(), CHANNELS);
    let mut u = vec![0i16; POS * PAIRS * CHANNELS * 2];
    for (o, qo) in q.iter().enumerate() {
        assert_eq!(qo.len(), 9 * CHANNELS);
        for c in 0..CHANNELS {
            let g = |ky: usize, kx: usize| i32::from(qo[(ky * 3 + kx) * CHANNELS + c]);
            for xi in 0..6 {
                for nu in 0..6 {
                    let mut s = 0i32;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            s += G[xi][ky] * G[nu][kx] * g(ky, kx);
                        }
                    }
                    let pos = 6 * xi + nu;
                    // |s| <= 49 * 127 (module docs).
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
    let head = (y.next_multiple_of(TILE)).min(end);
    if y < head {
        // SAFETY: bounds checked above; the rows are ours.
        unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..head, 0..ho) };
        y = head;
    }
    let tiles = ho / TILE;
    while y + TILE <= end {
        let mut tx = 0;
        while tx < tiles {
            let nt = (tiles - tx).min(BLOCK);
            // SAFETY: the tiles' input patches (rows y..y + 6, columns 4 tx .. 4 (tx + nt) + 2,
            // padded coordinates) and output pixels lie within the bounds checked above.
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
            // SAFETY: as above; the last columns of our rows.
            unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..y + TILE, TILE * tiles..ho) };
        }
        y += TILE;
    }
    if y < end {
        // SAFETY: as above.
        unsafe { conv_avx2_region::<24>(inp, &g, q, out, y..end, 0..ho) };
    }
}

/// `B^T d` of six int16 vectors (module docs).
#[target_feature(enable = "avx2")]
#[inline]
fn bt6(d: [__m256i; 6]) -> [__m256i; 6] {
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

/// `A''^T m` of six int32 vectors (module docs), wrapping.
#[target_feature(enable = "avx2")]
#[inline]
fn at6(m: [__m256i; 6]) -> [__m256i; 4] {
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

/// `V = B^T d B` of the 6x6 patch whose top-left input pixel starts at `p` (padded
/// channels-last bytes, `row_bytes` apart), into `v[pos][c]` (`36 x 32` int16).
///
/// # Safety
/// AVX2; the patch (6 pixels of 32 bytes in each of 6 rows) is readable and `v` points to
/// `36 * 32` writable int16.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn input_transform(p: *const u8, row_bytes: usize, v: *mut i16) {
    for half in 0..2 {
        // t[r][nu]: the row transform of input row r, 16 channels as int16.
        let mut t = [[_mm256_setzero_si256(); 6]; 6];
        for (r, tr) in t.iter_mut().enumerate() {
            // SAFETY: caller (the patch is readable).
            let d = |j: usize| unsafe {
                _mm256_cvtepu8_epi16(_mm_loadu_si128(
                    p.add(r * row_bytes + j * CHANNELS + 16 * half) as *const _,
                ))
            };
            *tr = bt6([d(0), d(1), d(2), d(3), d(4), d(5)]);
        }
        for nu in 0..6 {
            let col = bt6([t[0][nu], t[1][nu], t[2][nu], t[3][nu], t[4][nu], t[5][nu]]);
            for (xi, val) in col.into_iter().enumerate() {
                // SAFETY: pos = 6 xi + nu < 36, channels 16 half .. + 16 of 32 (caller).
                unsafe {
                    _mm256_storeu_si256(v.add((6 * xi + nu) * CHANNELS + 16 * half) as *mut _, val)
                };
            }
        }
    }
}

/// One position of the multiply stage for `R` tiles: `m[t][o] = sum_c u[c][o] v[t][c]` (32
/// output channels, wrapping int32), the tiles `P * 32` int16 (resp. int32) apart (`P`: the
/// positions per tile). Each
/// broadcast channel pair meets all 32 output channels (4 vectors): per `vpmaddwd` one
/// `vpaddd` and 1 / 4 broadcast.
///
/// # Safety
/// AVX2; `u` points to one position's `16 * 32 * 2` weights, `v` to `R` tiles' 32 int16 and
/// `m` to `R` tiles' 32 writable int32 (tile stride `P * 32`).
#[target_feature(enable = "avx2")]
#[inline]
pub(super) unsafe fn gemm_pos<const R: usize, const P: usize>(
    u: *const i16,
    v: *const i16,
    m: *mut i32,
) {
    let mut acc = [[_mm256_setzero_si256(); 4]; R];
    for k in 0..PAIRS {
        // SAFETY: caller.
        let w = unsafe {
            let wp = u.add(k * CHANNELS * 2);
            [0, 1, 2, 3].map(|j| _mm256_loadu_si256(wp.add(16 * j) as *const _))
        };
        for (t, at) in acc.iter_mut().enumerate() {
            // SAFETY: pair k of tile t (caller).
            let pair = unsafe { (v.add(t * P * CHANNELS + 2 * k) as *const i32).read_unaligned() };
            let b = _mm256_set1_epi32(pair);
            for (a, &wj) in at.iter_mut().zip(&w) {
                *a = _mm256_add_epi32(*a, _mm256_madd_epi16(b, wj));
            }
        }
    }
    for (t, at) in acc.iter().enumerate() {
        for (j, &a) in at.iter().enumerate() {
            // SAFETY: caller.
            unsafe { _mm256_storeu_si256(m.add(t * P * CHANNELS + 8 * j) as *mut _, a) };
        }
    }
}

/// `N` tiles of the tile row starting at output row `y` (a multiple of 4), tile columns
/// `tx .. tx + N`: the int32 sums `bias + conv` of their output pixels (Winograd, exact),
/// then the requantisation into the padded output.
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

/// The int32 sums `bias[o] + sum_{ky, kx, c} w[o][ky][kx][c] in[y + i + ky][x + j + kx][c]`
/// (padded coordinates, `x = 4 (tx + t)`) of the 4x4 output pixels `(i, j)` (index `4 i + j`)
/// of `N` tiles: input transform, 36 channel-pair GEMMs on `vpmaddwd`, output transform and
/// the exact recovery of the module docs.
///
/// # Safety
/// AVX2; the 6x6 input patches of the tiles are in bounds and `q.wino` is filled.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn tile_sums<const N: usize>(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    y: usize,
    tx: usize,
) -> [[[i32; CHANNELS]; PIXELS]; N] {
    // Every entry of v, m and sums is written before it is read (zeroing them cost 8 % of
    // the network's time as memset).
    let mut v = MaybeUninit::<[[[i16; CHANNELS]; POS]; N]>::uninit();
    let vp = v.as_mut_ptr() as *mut i16;
    for t in 0..N {
        // SAFETY: caller: the patch of tile tx + t is in bounds; tile t's 36 x 32 entries.
        unsafe {
            input_transform(
                inp.as_ptr().add(y * row_bytes + TILE * (tx + t) * CHANNELS),
                row_bytes,
                vp.add(t * POS * CHANNELS),
            )
        };
    }
    // (v is read through `vp` only, after every entry was written just above.)
    // m[t][pos][o]: the channel sums of the elementwise products (wrapping).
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
                    vp.add((t * POS + pos) * CHANNELS),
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
    // SAFETY: every (t, pos, half) written in the loop above.
    let m = unsafe { m.assume_init() };
    let mut sums = MaybeUninit::<[[[i32; CHANNELS]; PIXELS]; N]>::uninit();
    let sp = sums.as_mut_ptr() as *mut i32;
    let inv9 = _mm256_set1_epi32(INV9);
    for (t, mt) in m.iter().enumerate() {
        for c8 in 0..4 {
            // SAFETY: 8 c8 + 8 <= 32 entries of every m[t][pos].
            let ld = |pos: usize| unsafe {
                _mm256_loadu_si256(mt[pos].as_ptr().add(8 * c8) as *const _)
            };
            // Along nu (kernel columns) for each xi, then along xi.
            let mut s = [[_mm256_setzero_si256(); TILE]; 6];
            for (xi, sx) in s.iter_mut().enumerate() {
                *sx = at6([0, 1, 2, 3, 4, 5].map(|nu| ld(6 * xi + nu)));
            }
            // SAFETY: bias has 32 entries.
            let bias = unsafe { _mm256_loadu_si256(q.bias.as_ptr().add(8 * c8) as *const _) };
            for j in 0..TILE {
                let col = at6([s[0][j], s[1][j], s[2][j], s[3][j], s[4][j], s[5][j]]);
                for (i, w) in col.into_iter().enumerate() {
                    // w = 576 y mod 2^32 -> y (module docs).
                    let u = _mm256_mullo_epi32(_mm256_srai_epi32::<6>(w), inv9);
                    let yv = _mm256_srai_epi32::<6>(_mm256_slli_epi32::<6>(u));
                    let a = _mm256_add_epi32(bias, yv);
                    // SAFETY: pixel 4 i + j < 16, 8 c8 + 8 <= 32.
                    unsafe {
                        _mm256_storeu_si256(
                            sp.add((t * TILE * TILE + TILE * i + j) * CHANNELS + 8 * c8) as *mut _,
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
            pairs: Vec::new(),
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
                    // SAFETY: AVX2 (checked); 3 tiles of 6x6 patches within the buffer.
                    let sums = unsafe { tile_sums::<3>(&inp, row_bytes, &l, y, 0) };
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
                    for (i, v) in inp.iter_mut().enumerate() {
                        let (r, c) = (i / row_bytes, (i % row_bytes) / CHANNELS);
                        if r == 0 || c == 0 || r == ho + 1 || c == ho + 1 {
                            *v = 0;
                        }
                    }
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
