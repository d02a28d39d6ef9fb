//! The machinery shared by the exact fast 3x3 convolutions of the AVX2 int8 path
//! (`int8_wino.rs`: Winograd F(4x4, 3x3), stride 1; `int8_wino_s2.rs`: the stride-2 tiles).
//!
//! Such an algorithm ([`Tiles`]) maps the `K x K` input patch of a `TILE x TILE` output tile,
//! per input channel, to `V = B^T d B`; the weights to `U = G g G^T`; and the channel sums of
//! `U . V` (elementwise, `K * K` positions) back to the tile with `A^T (.) A`, exactly in
//! integers. Here: the weight transform, the row driver (tiles where they fit, the direct
//! kernel elsewhere), the input transform, the multiply stage on `vpmaddwd` and the output
//! transform with bias and requantisation, generic over the algorithm.
//!
//! Layouts: `U` is `[K K pos][16 channel pairs][32 cout][2]` int16 (`pos = K xi + nu`, `xi`
//! along the kernel rows), so that one `vpmaddwd` of a broadcast channel pair of `V` with 8
//! output channels x 2 input channels of `U` adds 16 products into 8 int32 lanes.

use std::arch::x86_64::*;
use std::mem::MaybeUninit;

use super::int8::QConv;
use super::int8_x86::{conv_avx2_region, store_requant, Region};
use super::CHANNELS;

/// Input channel pairs.
const PAIRS: usize = CHANNELS / 2;
/// Tiles per register block of the multiply stage (8 accumulators and 4 weight vectors).
const T: usize = 2;
/// Tiles per block: each position's weights (2 KiB) are loaded once per block from L1, and
/// the block's transformed inputs (at most 18 KiB) stay in L1 too.
const BLOCK: usize = 8;
/// The largest patch (`K = 6`) and tile (`TILE = 4`) of the algorithms, for the scratch.
const MAX_POS: usize = 36;
const MAX_PIXELS: usize = 16;

/// An exact tile algorithm: `K x K` input patches, `TILE x TILE` output tiles.
pub(super) trait Tiles<const K: usize, const TILE: usize> {
    /// The convolution's stride.
    const STRIDE: usize;
    /// `G` (`K x 3`): `U = G g G^T`.
    const G: [[i32; 3]; K];
    /// `B^T d` of `K` int16 vectors.
    ///
    /// # Safety
    /// AVX2.
    unsafe fn bt(d: [__m256i; K]) -> [__m256i; K];
    /// `A^T m` of `K` int32 vectors (wrapping).
    ///
    /// # Safety
    /// AVX2.
    unsafe fn at(m: [__m256i; K]) -> [__m256i; TILE];
    /// The direct sum from the value `A^T (U . V) A` of one output (the identity where `A`
    /// carries no scale).
    ///
    /// # Safety
    /// AVX2.
    unsafe fn finish(w: __m256i) -> __m256i;
}

/// The transformed weights `U = G g G^T` of a 32 -> 32 channel 3x3 convolution whose int8
/// weights are `q[o][(ky * 3 + kx) * 32 + c]`, in the layout of the module docs; every entry
/// must fit int16 (the algorithms' docs bound them).
pub(super) fn transformed_weights<const K: usize>(g: &[[i32; 3]; K], q: &[Vec<i8>]) -> Vec<i16> {
    assert_eq!(q.len(), CHANNELS);
    let mut u = vec![0i16; K * K * PAIRS * CHANNELS * 2];
    for (o, qo) in q.iter().enumerate() {
        assert_eq!(qo.len(), 9 * CHANNELS);
        for c in 0..CHANNELS {
            let w = |ky: usize, kx: usize| i32::from(qo[(ky * 3 + kx) * CHANNELS + c]);
            for xi in 0..K {
                for nu in 0..K {
                    let mut s = 0i32;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            s += g[xi][ky] * g[nu][kx] * w(ky, kx);
                        }
                    }
                    let pos = K * xi + nu;
                    u[((pos * PAIRS + c / 2) * CHANNELS + o) * 2 + c % 2] = s as i16;
                }
            }
        }
    }
    u
}

/// The number of int16 weights of [`transformed_weights`] for `K x K` patches.
pub(super) const fn weights_len(k: usize) -> usize {
    k * k * PAIRS * CHANNELS * 2
}

/// 3x3 convolution + requantisation of the output rows `rows` at `W`'s stride, as
/// [`super::int8_x86::conv_avx2_rows`] with `G = 24`, but through `W`'s tiles (weights
/// `q.wino`); the same bytes. Rows and columns that do not fill a tile (`ho` not a multiple
/// of `TILE`, or a range not starting or ending on one) go through the direct kernel.
///
/// # Safety
/// AVX2; the caller checked the bounds of the direct kernel for `g` (whose stride is `W`'s,
/// and `g.step = 32 stride`) and that `q.wino` and `q.w16` are filled; `out` points to `out.1`
/// writable bytes that no one else reads or writes in the rows `rows` during the call; `rows`
/// lies within `0..g.ho`.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn conv_rows<W: Tiles<K, TILE>, const K: usize, const TILE: usize>(
    inp: &[u8],
    g: &Region,
    q: &QConv,
    out: (*mut u8, usize),
    rows: std::ops::Range<usize>,
) {
    let ho = g.ho;
    let (mut y, end) = (rows.start, rows.end);
    let head = y.next_multiple_of(TILE).min(end);
    if y < head {
        // SAFETY: caller; the rows are ours.
        unsafe { conv_avx2_region::<24>(inp, g, q, out, y..head, 0..ho) };
        y = head;
    }
    let tiles = ho / TILE;
    while y + TILE <= end {
        let mut tx = 0;
        while tx < tiles {
            let nt = (tiles - tx).min(BLOCK);
            // SAFETY: the tiles' patches end within the last output pixel's window, and their
            // output pixels are ours (caller).
            unsafe { tile_block::<W, K, TILE>(inp, g.row_bytes, q, out.0, ho, y, tx, nt) };
            tx += nt;
        }
        if !ho.is_multiple_of(TILE) {
            // SAFETY: as above; the last columns of our rows.
            unsafe { conv_avx2_region::<24>(inp, g, q, out, y..y + TILE, TILE * tiles..ho) };
        }
        y += TILE;
    }
    if y < end {
        // SAFETY: as above.
        unsafe { conv_avx2_region::<24>(inp, g, q, out, y..end, 0..ho) };
    }
}

/// `V = B^T d B` of the `K x K` patch whose top-left input pixel starts at `p` (padded
/// channels-last bytes, `row_bytes` apart), into `v[pos][c]` (`K K x 32` int16).
///
/// # Safety
/// AVX2; the patch is readable and `v` points to `K K * 32` writable int16.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn input_transform<W: Tiles<K, TILE>, const K: usize, const TILE: usize>(
    p: *const u8,
    row_bytes: usize,
    v: *mut i16,
) {
    for half in 0..2 {
        // t[r][nu]: the row transform of input row r, 16 channels as int16.
        let mut t = [[_mm256_setzero_si256(); K]; K];
        for (r, tr) in t.iter_mut().enumerate() {
            // SAFETY: caller (the patch is readable); AVX2.
            *tr = unsafe {
                W::bt(std::array::from_fn(|j| {
                    _mm256_cvtepu8_epi16(_mm_loadu_si128(
                        p.add(r * row_bytes + j * CHANNELS + 16 * half) as *const _,
                    ))
                }))
            };
        }
        for nu in 0..K {
            // SAFETY: AVX2.
            let col = unsafe { W::bt(std::array::from_fn(|r| t[r][nu])) };
            for (xi, val) in col.into_iter().enumerate() {
                // SAFETY: pos = K xi + nu < K K, channels 16 half .. + 16 of 32 (caller).
                unsafe {
                    _mm256_storeu_si256(v.add((K * xi + nu) * CHANNELS + 16 * half) as *mut _, val)
                };
            }
        }
    }
}

/// One position of the multiply stage for `R` tiles: `m[t][o] = sum_c u[c][o] v[t][c]` (32
/// output channels, wrapping int32), the tiles `stride` int16 (resp. int32) apart. Each
/// broadcast channel pair meets all 32 output channels (4 vectors): per `vpmaddwd` one
/// `vpaddd` and 1 / 4 broadcast.
///
/// # Safety
/// AVX2; `u` points to one position's `16 * 32 * 2` weights, `v` to `R` tiles' 32 int16 and
/// `m` to `R` tiles' 32 writable int32.
#[target_feature(enable = "avx2")]
#[inline]
unsafe fn gemm_pos<const R: usize>(u: *const i16, v: *const i16, m: *mut i32, stride: usize) {
    let mut acc = [[_mm256_setzero_si256(); 4]; R];
    for k in 0..PAIRS {
        // SAFETY: caller.
        let w = unsafe {
            let wp = u.add(k * CHANNELS * 2);
            [0, 1, 2, 3].map(|j| _mm256_loadu_si256(wp.add(16 * j) as *const _))
        };
        for (t, at) in acc.iter_mut().enumerate() {
            // SAFETY: pair k of tile t (caller).
            let pair = unsafe { (v.add(t * stride + 2 * k) as *const i32).read_unaligned() };
            let b = _mm256_set1_epi32(pair);
            for (a, &wj) in at.iter_mut().zip(&w) {
                *a = _mm256_add_epi32(*a, _mm256_madd_epi16(b, wj));
            }
        }
    }
    for (t, at) in acc.iter().enumerate() {
        for (j, &a) in at.iter().enumerate() {
            // SAFETY: caller.
            unsafe { _mm256_storeu_si256(m.add(t * stride + 8 * j) as *mut _, a) };
        }
    }
}

/// `nt <= 8` tiles of the tile row starting at output row `y` (a multiple of `TILE`), tile
/// columns `tx .. tx + nt`: their int32 sums ([`tile_sums`]), requantised into the padded
/// output (`ho + 2` pixels per row).
///
/// # Safety
/// AVX2; the patches and output pixels are in bounds, and no one else touches those output
/// pixels.
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_block<W: Tiles<K, TILE>, const K: usize, const TILE: usize>(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    out: *mut u8,
    ho: usize,
    y: usize,
    tx: usize,
    nt: usize,
) {
    let px = TILE * TILE;
    let mut sums = MaybeUninit::<[[i32; CHANNELS]; BLOCK * MAX_PIXELS]>::uninit();
    let sp = sums.as_mut_ptr() as *mut [i32; CHANNELS];
    // SAFETY: caller; room for nt <= BLOCK tiles of px <= MAX_PIXELS pixels.
    unsafe { tile_sums::<W, K, TILE>(inp, row_bytes, q, y, tx, nt, sp as *mut i32) };
    let out_wp = ho + 2;
    for t in 0..nt {
        let x0 = TILE * (tx + t);
        for idx in 0..px {
            let (i, j) = (idx / TILE, idx % TILE);
            let o = ((y + i + 1) * out_wp + x0 + j + 1) * CHANNELS;
            // SAFETY: sums (t, idx) was written by tile_sums; output pixel (y + i, x0 + j) is
            // in bounds and ours (caller).
            unsafe {
                let acc = &*sp.add(t * px + idx);
                let a =
                    [0, 1, 2, 3].map(|c| _mm256_loadu_si256(acc.as_ptr().add(8 * c) as *const _));
                store_requant(out.add(o), a, &q.mult);
            }
        }
    }
}

/// The int32 sums `bias[o] + sum_{ky, kx, c} w[o][ky][kx][c] in[s (y + i) + ky][s (x + j) +
/// kx][c]` (padded input coordinates, `s` the stride, `x = TILE (tx + t)`) of the output
/// pixels `(i, j)` of the `nt <= 8` tiles `t`, into `sums[(t TILE TILE + TILE i + j) 32 + o]`:
/// input transform, `K K` channel-pair GEMMs on `vpmaddwd`, output transform, [`Tiles::finish`].
///
/// # Safety
/// AVX2; the tiles' input patches are in bounds, `q.wino` is filled, and `sums` points to
/// `nt TILE TILE 32` writable int32.
#[target_feature(enable = "avx2")]
pub(super) unsafe fn tile_sums<W: Tiles<K, TILE>, const K: usize, const TILE: usize>(
    inp: &[u8],
    row_bytes: usize,
    q: &QConv,
    y: usize,
    tx: usize,
    nt: usize,
    sums: *mut i32,
) {
    assert!(nt <= BLOCK && K * K <= MAX_POS && TILE * TILE <= MAX_PIXELS);
    let (pos_n, s) = (K * K, W::STRIDE);
    let tile_v = pos_n * CHANNELS;
    // Every entry of v and m that is read was written first.
    let mut v = MaybeUninit::<[i16; BLOCK * MAX_POS * CHANNELS]>::uninit();
    let vp = v.as_mut_ptr() as *mut i16;
    for t in 0..nt {
        // SAFETY: caller: the patch of tile tx + t (input row s y, column s TILE (tx + t)).
        unsafe {
            input_transform::<W, K, TILE>(
                inp.as_ptr()
                    .add(s * y * row_bytes + s * TILE * (tx + t) * CHANNELS),
                row_bytes,
                vp.add(t * tile_v),
            )
        };
    }
    // m[t][pos][o]: the channel sums of the elementwise products (wrapping).
    let mut m = MaybeUninit::<[i32; BLOCK * MAX_POS * CHANNELS]>::uninit();
    let mptr = m.as_mut_ptr() as *mut i32;
    for pos in 0..pos_n {
        // SAFETY: `q.wino` has K K * 16 * 32 * 2 entries (caller); tiles within the scratch.
        unsafe {
            let up = q.wino.as_ptr().add(pos * PAIRS * CHANNELS * 2);
            let mut t = 0;
            while t < nt {
                let at = t * tile_v + pos * CHANNELS;
                if nt - t >= T {
                    gemm_pos::<T>(up, vp.add(at), mptr.add(at), tile_v);
                } else {
                    gemm_pos::<1>(up, vp.add(at), mptr.add(at), tile_v);
                }
                t += T.min(nt - t);
            }
        }
    }
    for t in 0..nt {
        for c8 in 0..4 {
            // SAFETY: entry (t, pos, 8 c8 .. + 8) of m, written above.
            let ld = |pos: usize| unsafe {
                _mm256_loadu_si256(mptr.add(t * tile_v + pos * CHANNELS + 8 * c8) as *const _)
            };
            // Along nu (kernel columns) for each xi, then along xi.
            // SAFETY (all `W::` calls): AVX2.
            let rows: [[__m256i; TILE]; K] = std::array::from_fn(|xi| unsafe {
                W::at(std::array::from_fn(|nu| ld(K * xi + nu)))
            });
            // SAFETY: bias has 32 entries.
            let bias = unsafe { _mm256_loadu_si256(q.bias.as_ptr().add(8 * c8) as *const _) };
            for j in 0..TILE {
                let col = unsafe { W::at(std::array::from_fn(|xi| rows[xi][j])) };
                for (i, w) in col.into_iter().enumerate() {
                    let a = _mm256_add_epi32(bias, unsafe { W::finish(w) });
                    // SAFETY: pixel TILE i + j of tile t < nt (caller), 8 c8 + 8 <= 32.
                    unsafe {
                        _mm256_storeu_si256(
                            sums.add((t * TILE * TILE + TILE * i + j) * CHANNELS + 8 * c8)
                                as *mut _,
                            a,
                        )
                    };
                }
            }
        }
    }
}

#[cfg(test)]
pub(super) mod testing {
    //! Layers and range-extreme patterns for the tests of the tile algorithms.
    use super::super::int8::{pack_conv, QConv};
    use super::CHANNELS;
    use rand::RngExt;
    use rand_chacha::ChaCha8Rng;

    /// A 32 -> 32 layer from int8 weights `q[o][(ky * 3 + kx) * 32 + c]`, with every kernel
    /// layout the AVX2 path uses (`wino`: the algorithm's transformed weights).
    pub(in super::super) fn layer(
        q: &[Vec<i8>],
        wino: Vec<i16>,
        bias: [i32; CHANNELS],
        mult: [f32; CHANNELS],
    ) -> QConv {
        let w = pack_conv(q, CHANNELS);
        QConv {
            w16: w.iter().map(|&v| i16::from(v)).collect(),
            w,
            wino,
            pairs: Vec::new(),
            wt: Vec::new(),
            bias,
            mult,
        }
    }

    /// `hi` or `lo`, at random.
    pub(in super::super) fn either<V>(rng: &mut ChaCha8Rng, hi: V, lo: V) -> V {
        if rng.random::<bool>() {
            hi
        } else {
            lo
        }
    }

    /// Weight patterns: random in [-127, 127], all +127, all -127, random signs of 127.
    pub(in super::super) fn weights(kind: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<i8>> {
        (0..CHANNELS)
            .map(|_| {
                (0..9 * CHANNELS)
                    .map(|_| match kind {
                        0 => rng.random_range(-127..=127),
                        1 => 127,
                        2 => -127,
                        _ => either(rng, 127, -127),
                    })
                    .collect()
            })
            .collect()
    }

    /// Input patterns over a whole padded buffer: random bytes, all 255, random {0, 255}, and
    /// the worst case for `B^T d B` (255 where `(row + col) % 2 == 0`, else 0).
    pub(in super::super) fn input(
        kind: usize,
        len: usize,
        row_bytes: usize,
        rng: &mut ChaCha8Rng,
    ) -> Vec<u8> {
        (0..len)
            .map(|i| {
                let (r, c) = (i / row_bytes, (i % row_bytes) / CHANNELS);
                match kind {
                    0 => rng.random(),
                    1 => 255,
                    2 => either(rng, 255, 0),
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

    /// The padding border of a padded `[(n + 2)][(n + 2)][32]` buffer set to zero, as in the
    /// network.
    pub(in super::super) fn zero_border(inp: &mut [u8], n: usize) {
        let row_bytes = (n + 2) * CHANNELS;
        for (i, v) in inp.iter_mut().enumerate() {
            let (r, c) = (i / row_bytes, (i % row_bytes) / CHANNELS);
            if r == 0 || c == 0 || r == n + 1 || c == n + 1 {
                *v = 0;
            }
        }
    }
}
