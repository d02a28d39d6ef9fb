//! AMX (Intel Advanced Matrix Extensions, `amx-tile` + `amx-int8`) kernels for the 3x3
//! convolutions with 32 input channels (conv2..conv5); layouts and arithmetic: `int8.rs`.
//!
//! Availability (`crate::cpu`, tier `amx`): CPUID leaf 7 EDX bits 24/25 (AMX-TILE, AMX-INT8), XCR0 bits
//! 17/18 (XTILECFG, XTILEDATA enabled by the OS) and, on Linux, the permission to use the tile
//! data state, requested once per process with `arch_prctl(ARCH_REQ_XCOMP_PERM,
//! XFEATURE_XTILEDATA)` (kernel >= 5.16; the permission is process-wide). Other OSes: false.
//!
//! Stable Rust has no AMX intrinsics, so the tile instructions are inline `asm!` with fixed
//! tile registers: `tmm0..tmm3` accumulators (C, 2 pixel blocks x 2 halves of 16 output
//! channels, int32), `tmm4`/`tmm5` activations (A, one per pixel block), `tmm6`/`tmm7` weights
//! (B, one per channel half). `tdpbusd` is u8 x s8 products summed in groups of 4 into int32,
//! the `vpdpbusd` arithmetic, so the sums are exact and equal to every other kernel set's.
//!
//! Convolution: a block is 16 consecutive output pixels `(y, x0 .. x0 + 16)` (`ho` pixels when
//! `ho < 16`; the last block of a row is moved left to end at `ho`, recomputing a few pixels).
//! For kernel row `ky` the A tile row `i` is the window of output pixel `x0 + i`, loaded
//! straight from the padded activations with row stride `step` (32 bytes, 64 for stride 2),
//! in two K chunks of 64 bytes: window bytes 0..64 and 64..128; the bytes 96..128 (next pixel)
//! meet zero weights. Weights are packed per conv as `[ky][chunk 2][half 2][k4 16][16][4]`
//! (one 1 KiB B tile each, 64-byte aligned): `B[k4][n][j]` is the weight of window byte
//! `64 chunk + 4 k4 + j` for output channel `16 half + n`, zero past byte 96; then the bias as
//! two lines of 16 int32, loaded into the C tiles with row stride 0 to start the sums. The C
//! tiles are stored to a double-buffered scratch `[2][2 blocks][16 pixels][32]` int32 and
//! requantised with AVX-512 (the f32 operations of `requant`), two output pixels per 64-byte
//! store.

use std::arch::asm;
use std::arch::x86_64::*;

use super::int8::{Line64, QConv};
use super::CHANNELS;

/// Bytes of the 3 x 3 x 32 window per kernel row (3 input pixels x 32 channels).
const WINDOW: usize = 3 * CHANNELS;
/// Bytes each A tile row reads from the start of a window (2 chunks of 64).
pub(super) const READ: usize = 128;
/// 64-byte lines of the packed weights: 3 ky x 2 chunks x 2 halves x 16 rows, then the bias
/// (2 lines of 16 int32, loaded as C tiles with row stride 0).
pub(super) const W_LINES: usize = 3 * 2 * 2 * 16 + 2;
/// 64-byte lines of the int32 scratch: 2 buffers x 2 blocks x 16 pixels x 32 channels x 4
/// bytes (double-buffered: a pair's sums are requantised while the next pair's tile products
/// run).
pub(super) const SCRATCH_LINES: usize = 2 * 2 * 16 * CHANNELS * 4 / 64;
/// int32 entries of one scratch buffer (2 blocks).
const BUF: usize = 2 * 16 * CHANNELS;

/// Packs the `[3 ky][24 groups][32 cout][4]` conv weights into the B tiles (module docs).
pub(super) fn pack_weights(w: &[i8], bias: &[i32; CHANNELS]) -> Vec<Line64> {
    let g32 = WINDOW / 4;
    assert!(w.len() == 3 * g32 * CHANNELS * 4);
    let mut out = vec![Line64([0; 64]); W_LINES];
    for ky in 0..3 {
        for chunk in 0..2 {
            for half in 0..2 {
                for k4 in 0..16 {
                    let g = 16 * chunk + k4;
                    if g >= g32 {
                        continue;
                    }
                    let line = &mut out[((ky * 2 + chunk) * 2 + half) * 16 + k4].0;
                    for n in 0..16 {
                        for j in 0..4 {
                            let o = 16 * half + n;
                            line[4 * n + j] = w[((ky * g32 + g) * CHANNELS + o) * 4 + j] as u8;
                        }
                    }
                }
            }
        }
    }
    for (k, b) in bias.iter().enumerate() {
        out[W_LINES - 2 + k / 16].0[4 * (k % 16)..4 * (k % 16) + 4]
            .copy_from_slice(&b.to_le_bytes());
    }
    out
}

/// The palette-1 tile configuration: C (`tmm0..3`) and A (`tmm4, 5`) `m` rows of 64 bytes,
/// B (`tmm6, 7`) 16 rows of 64 bytes.
fn tile_config(m: usize) -> Line64 {
    let mut c = [0u8; 64];
    c[0] = 1;
    for t in 0..8 {
        c[16 + 2 * t] = 64; // colsb, u16 little endian
        c[48 + t] = if t < 6 { m as u8 } else { 16 };
    }
    Line64(c)
}

/// One kernel row for two pixel blocks: both K chunks, 8 `tdpbusd`; then steps the A pointers
/// by one input row and the weights by 4 tiles.
macro_rules! ky_pair {
    () => {
        concat!(
            "tileloadd tmm6, [{w} + {s64}*1]\n",
            "tileloadd tmm7, [{w} + {s64}*1 + 1024]\n",
            "tileloadd tmm4, [{a0} + {st}*1]\n",
            "tdpbusd tmm0, tmm4, tmm6\n",
            "tdpbusd tmm1, tmm4, tmm7\n",
            "tileloadd tmm5, [{a1} + {st}*1]\n",
            "tdpbusd tmm2, tmm5, tmm6\n",
            "tdpbusd tmm3, tmm5, tmm7\n",
            "tileloadd tmm6, [{w} + {s64}*1 + 2048]\n",
            "tileloadd tmm7, [{w} + {s64}*1 + 3072]\n",
            "tileloadd tmm4, [{a0} + {st}*1 + 64]\n",
            "tdpbusd tmm0, tmm4, tmm6\n",
            "tdpbusd tmm1, tmm4, tmm7\n",
            "tileloadd tmm5, [{a1} + {st}*1 + 64]\n",
            "tdpbusd tmm2, tmm5, tmm6\n",
            "tdpbusd tmm3, tmm5, tmm7\n",
            "add {a0}, {rb}\n",
            "add {a1}, {rb}\n",
            "add {w}, 4096\n",
        )
    };
}

/// `ky_pair` as one `asm!` block after the instructions `$pre`, updating `$a0`, `$a1`, `$w`;
/// with `store $c`: then stores the four C tiles to `$c` (`[2 blocks][16][32]` int32).
macro_rules! ky_asm {
    ($a0:ident, $a1:ident, $w:ident, $st:expr, $rb:expr, bias $b:expr) => {
        asm!(
            "tileloadd tmm0, [{b} + {zero}*1]",
            "tileloadd tmm1, [{b} + {zero}*1 + 64]",
            "tileloadd tmm2, [{b} + {zero}*1]",
            "tileloadd tmm3, [{b} + {zero}*1 + 64]",
            ky_pair!(),
            a0 = inout(reg) $a0,
            a1 = inout(reg) $a1,
            w = inout(reg) $w,
            b = in(reg) $b,
            zero = in(reg) 0usize,
            st = in(reg) $st,
            rb = in(reg) $rb,
            s64 = in(reg) 64usize,
            out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
            out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
            options(nostack),
        )
    };
    ($a0:ident, $a1:ident, $w:ident, $st:expr, $rb:expr) => {
        asm!(
            ky_pair!(),
            a0 = inout(reg) $a0,
            a1 = inout(reg) $a1,
            w = inout(reg) $w,
            st = in(reg) $st,
            rb = in(reg) $rb,
            s64 = in(reg) 64usize,
            out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
            out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
            options(nostack),
        )
    };
    ($a0:ident, $a1:ident, $w:ident, $st:expr, $rb:expr, store $c:expr) => {
        asm!(
            ky_pair!(),
            "tilestored [{c} + {s128}*1], tmm0",
            "tilestored [{c} + {s128}*1 + 64], tmm1",
            "tilestored [{c} + {s128}*1 + 2048], tmm2",
            "tilestored [{c} + {s128}*1 + 2112], tmm3",
            a0 = inout(reg) $a0 => _,
            a1 = inout(reg) $a1 => _,
            w = inout(reg) $w => _,
            c = in(reg) $c,
            st = in(reg) $st,
            rb = in(reg) $rb,
            s64 = in(reg) 64usize,
            s128 = in(reg) 128usize,
            out("tmm0") _, out("tmm1") _, out("tmm2") _, out("tmm3") _,
            out("tmm4") _, out("tmm5") _, out("tmm6") _, out("tmm7") _,
            options(nostack),
        )
    };
}

/// AMX 3x3 convolution, 32 input channels, + requantisation (arguments as `conv_portable`
/// with `G = 24`); `inp` must extend `READ - 96` bytes past the last window (zero slack),
/// `scratch` has `SCRATCH_LINES` lines. The tile state is configured on entry and released on
/// exit (per call, on the calling thread).
///
/// Blocks go in pairs, in row-major order (the last one paired with itself when their number
/// is odd); the sums of a pair are requantised in three parts between the kernel rows of the
/// next pair, leaving the out-of-order core room to overlap them with the tile products.
///
/// # Safety
/// [`available`] must be true and the CPU must support AVX-512F/BW.
#[target_feature(enable = "avx512f,avx512bw")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn conv_amx(
    inp: &[u8],
    row_bytes: usize,
    step: usize,
    stride: usize,
    q: &QConv,
    out: &mut [u8],
    ho: usize,
    scratch: &mut [Line64],
) {
    // SAFETY: the caller's contract; `out` is borrowed mutably for the call.
    unsafe {
        conv_amx_rows(
            inp,
            row_bytes,
            step,
            stride,
            q,
            (out.as_mut_ptr(), out.len()),
            ho,
            0..ho,
            scratch,
        )
    }
}

/// [`conv_amx`] for the output rows `rows` only, into the output buffer `out` (pointer and
/// length), of which it writes only those rows' pixels: blocks of one call may run on several
/// threads at once on disjoint row ranges.
///
/// # Safety
/// As [`conv_amx`]; `out` points to `out.1` writable bytes that no one else reads or writes
/// in the rows `rows` during the call; `rows` lies within `0..ho`.
#[target_feature(enable = "avx512f,avx512bw")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn conv_amx_rows(
    inp: &[u8],
    row_bytes: usize,
    step: usize,
    stride: usize,
    q: &QConv,
    out: (*mut u8, usize),
    ho: usize,
    rows: std::ops::Range<usize>,
    scratch: &mut [Line64],
) {
    assert!(ho >= 1 && rows.start < rows.end && rows.end <= ho);
    let last_in = (stride * (ho - 1) + 2) * row_bytes + (ho - 1) * step + READ;
    assert!(last_in <= inp.len(), "int8 amx conv input buffer too small");
    assert!(q.wt.len() == W_LINES, "int8 amx weights missing");
    assert!(scratch.len() >= SCRATCH_LINES, "int8 amx scratch too small");
    let last_out = (ho * (ho + 2) + ho + 1) * CHANNELS;
    assert!(last_out <= out.1, "int8 conv output buffer too small");
    let m = ho.min(16);
    let per_row = ho.div_ceil(16);
    let blocks = (rows.end - rows.start) * per_row;
    // Block j of output row y starts at pixel min(16 j, ho - m); `next` steps (y, j).
    let next = |(y, j): (usize, usize)| {
        if j + 1 == per_row {
            (y + 1, 0)
        } else {
            (y, j + 1)
        }
    };
    let pos = |(y, j): (usize, usize)| (y, (16 * j).min(ho - m));
    let mut nb = (rows.start, 0);
    let cfg = tile_config(m);
    let ip = inp.as_ptr();
    let wp0 = q.wt.as_ptr() as *const u8;
    let bp = q.wt[W_LINES - 2..].as_ptr() as *const u8;
    let sp0 = scratch.as_mut_ptr() as *mut i32;
    let rq = Requant::new(q, out.0, ho + 2, m);
    // Requantisation units (pixel pairs) of a pair of blocks, and the three parts.
    let units = 2 * m.div_ceil(2);
    let (u1, u2) = (units / 3, 2 * units / 3);
    // SAFETY: AMX is usable (caller); the configuration is valid for palette 1.
    unsafe {
        asm!("ldtilecfg [{}]", in(reg) cfg.0.as_ptr(), options(nostack));
    }
    // The pair whose sums are in scratch buffer `1 - cur`, not yet requantised.
    let mut pending: Option<[(usize, usize); 2]> = None;
    let mut cur = 0;
    let mut t = 0;
    while t < blocks {
        let b0 = pos(nb);
        nb = next(nb);
        let b1 = if t + 1 < blocks {
            let b = pos(nb);
            nb = next(nb);
            b
        } else {
            b0
        };
        let mut a0 = ip.wrapping_add(stride * b0.0 * row_bytes + b0.1 * step);
        let mut a1 = ip.wrapping_add(stride * b1.0 * row_bytes + b1.1 * step);
        let mut wp = wp0;
        let c = sp0.wrapping_add(cur * BUF);
        let prev = sp0.wrapping_add((1 - cur) * BUF);
        // SAFETY: the A tiles read rows `x .. x + m` (x + m <= ho) of the windows, `READ`
        // bytes from each window start, in input rows stride y + ky: within `last_in`; B
        // reads the W_LINES packed lines, C writes one 4 KiB scratch buffer. The requantised
        // pixels are inside `out` (checked above); `prev` holds the sums of `pending`.
        unsafe {
            ky_asm!(a0, a1, wp, step, row_bytes, bias bp);
            if let Some(p) = &pending {
                rq.units(prev, p, 0, u1);
            }
            ky_asm!(a0, a1, wp, step, row_bytes);
            if let Some(p) = &pending {
                rq.units(prev, p, u1, u2);
            }
            ky_asm!(a0, a1, wp, step, row_bytes, store c);
            if let Some(p) = &pending {
                rq.units(prev, p, u2, units);
            }
        }
        pending = Some([b0, b1]);
        cur = 1 - cur;
        t += 2;
    }
    // SAFETY: AMX is usable; releases the tile state of this thread. Then as above.
    unsafe {
        asm!("tilerelease", options(nostack));
        if let Some(p) = &pending {
            rq.units(sp0.wrapping_add((1 - cur) * BUF), p, 0, units);
        }
    }
}

/// The requantisation of one conv (the `block_vnni` arithmetic), output pixels in pairs.
struct Requant {
    mult: [__m512; 2],
    top: __m512,
    /// dword order after `packus(packus(p0 lo, p0 hi), packus(p1 lo, p1 hi))`.
    perm: __m512i,
    out: *mut u8,
    out_wp: usize,
    /// Pixels per block.
    m: usize,
}

impl Requant {
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    fn new(q: &QConv, out: *mut u8, out_wp: usize, m: usize) -> Self {
        // SAFETY: mult has 32 entries.
        unsafe {
            Requant {
                mult: [
                    _mm512_loadu_ps(q.mult.as_ptr()),
                    _mm512_loadu_ps(q.mult.as_ptr().add(16)),
                ],
                top: _mm512_set1_ps(255.0),
                perm: _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15),
                out,
                out_wp,
                m,
            }
        }
    }

    /// `round_half_even(min(f32(acc) * mult, 255))` as int32 (the `max(0)` comes from the
    /// unsigned saturation of the packs; equal to the clamp-then-round of `requant`, since 0
    /// and 255 are integers; a conversion overflow (`i32::MIN`) can only come from `f < 0`).
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    fn half(&self, acc: __m512i, j: usize) -> __m512i {
        let f = _mm512_mul_ps(_mm512_cvtepi32_ps(acc), self.mult[j]);
        _mm512_cvt_roundps_epi32::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_min_ps(f, self.top),
        )
    }

    /// Requantises units `u0 .. u1` of the pair `blocks` from the sums at `buf` (`[2][16][32]`
    /// int32): unit `u` is pixels `2k, 2k + 1` (only `2k` when `2k + 1 = m`) of block
    /// `u / ceil(m / 2)`, `k = u % ceil(m / 2)`.
    ///
    /// # Safety
    /// AVX-512F/BW; `buf` holds the sums of `blocks`, whose pixels lie inside the output.
    #[target_feature(enable = "avx512f,avx512bw")]
    #[inline]
    unsafe fn units(&self, buf: *const i32, blocks: &[(usize, usize); 2], u0: usize, u1: usize) {
        let per = self.m.div_ceil(2);
        for (b, &(y, x0)) in blocks.iter().enumerate() {
            let (k0, k1) = (
                (u0.max(b * per) - b * per).min(per),
                (u1.max(b * per) - b * per).min(per),
            );
            // SAFETY: the caller's guarantee.
            unsafe {
                let sums = buf.add(b * 16 * CHANNELS);
                let row = self.out.add(((y + 1) * self.out_wp + x0 + 1) * CHANNELS);
                for k in k0..k1 {
                    let p = 2 * k;
                    let acc = sums.add(p * CHANNELS);
                    let o = row.add(p * CHANNELS);
                    let ld = |j: usize| _mm512_loadu_si512(acc.add(16 * j) as *const _);
                    let lo = _mm512_packus_epi32(self.half(ld(0), 0), self.half(ld(1), 1));
                    if p + 1 < self.m {
                        let hi = _mm512_packus_epi32(self.half(ld(2), 0), self.half(ld(3), 1));
                        let v = _mm512_permutexvar_epi32(self.perm, _mm512_packus_epi16(lo, hi));
                        _mm512_storeu_si512(o as *mut _, v);
                    } else {
                        let v = _mm512_permutexvar_epi32(self.perm, _mm512_packus_epi16(lo, lo));
                        _mm512_mask_storeu_epi8(o as *mut _, 0xffff_ffff, v);
                    }
                }
            }
        }
    }
}
