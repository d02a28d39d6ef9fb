//! Image-quality metrics of a residual pupil phase.

use crate::kernels::sincos;

/// Vector lanes of the partial sums (the same on every CPU, so results are the same bits).
const LANES: usize = 16;
/// Values summed in `f32` before the partial sums are added in `f64`.
const BLOCK: usize = 256;

/// Precomputed aperture weights for the on-axis Strehl ratio and the residual RMS.
///
/// Strehl: `|sum_pupil A exp(i phi)|^2 / |sum_pupil A|^2` at the sensing wavelength (what hcipy's
/// Strehl functions compute for an unobstructed pupil). RMS: piston-removed standard deviation
/// of the phase over the pupil (rad), weighted by `A`.
///
/// The pupil is stored as one contiguous span of pixels per grid row (from its first to its
/// last pixel with `A != 0`, widened to a multiple of [`LANES`]), so that the sums read the
/// phase with plain vector loads. Pixels of a span with `A = 0` are masked out (their phase is
/// not used, even if it is not finite).
#[derive(Debug, Clone)]
pub struct PupilMetrics {
    /// `(first flat index, length)` per span; lengths are multiples of [`LANES`].
    spans: Vec<(u32, u32)>,
    /// Amplitudes along the spans, concatenated (0 at the pixels outside the aperture).
    amp: Vec<f32>,
    sum_amp: f64,
    pixels: usize,
    /// Index of the first pixel with a nonzero amplitude.
    first: Option<usize>,
}

impl PupilMetrics {
    /// From an aperture amplitude on the pupil grid (`n * n`; 0 outside).
    pub fn new(amplitude: &[f32]) -> Self {
        let total = amplitude.len();
        let n = (total as f64).sqrt().round() as usize;
        let row = if n * n == total && n > 0 {
            n
        } else {
            total.max(1)
        };
        let (mut spans, mut amp) = (Vec::new(), Vec::new());
        for r0 in (0..total).step_by(row) {
            let r = &amplitude[r0..(r0 + row).min(total)];
            let Some(first) = r.iter().position(|&a| a != 0.0) else {
                continue;
            };
            let last = r.iter().rposition(|&a| a != 0.0).unwrap_or(first);
            let len = (last + 1 - first).div_ceil(LANES) * LANES;
            // Widen to the right, or to the left where the array ends.
            let start = (r0 + first).min(total.saturating_sub(len));
            let len = len.min(total - start);
            spans.push((start as u32, len as u32));
            // Only this row's pixels count (a widened span may reach into the next row).
            let (lo, hi) = (r0 + first, r0 + last);
            amp.extend((start..start + len).map(|k| {
                if (lo..=hi).contains(&k) {
                    amplitude[k]
                } else {
                    0.0
                }
            }));
        }
        let sum_amp = amplitude.iter().map(|&a| a as f64).sum();
        let pixels = amplitude.iter().filter(|&&a| a != 0.0).count();
        let first = amplitude.iter().position(|&a| a != 0.0);
        PupilMetrics {
            first,
            spans,
            amp,
            sum_amp,
            pixels,
        }
    }

    /// Number of pupil pixels.
    pub fn len(&self) -> usize {
        self.pixels
    }

    /// Whether the pupil holds no pixel.
    pub fn is_empty(&self) -> bool {
        self.pixels == 0
    }

    /// On-axis Strehl ratio of the residual phase `phase` (rad, `n * n`).
    pub fn strehl(&self, phase: &[f32]) -> f64 {
        let mut sum = [0f64; 3];
        cis_moment(phase, &self.spans, &self.amp, &mut sum);
        let (re, im) = (sum[0], sum[1]);
        (re * re + im * im) / (self.sum_amp * self.sum_amp)
    }

    /// Piston-removed RMS of `phase` over the pupil (rad), amplitude-weighted. One pass: the
    /// moments are taken about the phase of the first pupil pixel, which lies within a few RMS
    /// of the mean, so that a large piston does not cancel the variance away.
    pub fn rms(&self, phase: &[f32]) -> f64 {
        let shift = self.first.map_or(0.0, |k| phase[k]);
        self.rms_about(phase, shift as f64)
    }

    /// `(strehl, rms)` of `phase`: one pass for the Strehl and the mean, a short one for the RMS.
    pub fn strehl_and_rms(&self, phase: &[f32]) -> (f64, f64) {
        let mut sum = [0f64; 3];
        cis_moment(phase, &self.spans, &self.amp, &mut sum);
        let (re, im) = (sum[0], sum[1]);
        let strehl = (re * re + im * im) / (self.sum_amp * self.sum_amp);
        (strehl, self.rms_about(phase, sum[2] / self.sum_amp))
    }

    /// Weighted RMS from the moments about `mean` (an estimate of the weighted mean), so that a
    /// large piston does not cancel the variance away.
    fn rms_about(&self, phase: &[f32], mean: f64) -> f64 {
        let mut sum = [0f64; 2];
        moments(phase, &self.spans, &self.amp, mean as f32, &mut sum);
        let (d1, d2) = (sum[0] / self.sum_amp, sum[1] / self.sum_amp);
        (d2 - d1 * d1).max(0.0).sqrt()
    }
}

/// `out = [sum A cos(phi), sum A sin(phi), sum A phi]` over the spans, masked where `A = 0`.
fn cis_moment(phase: &[f32], spans: &[(u32, u32)], amp: &[f32], out: &mut [f64; 3]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx512() {
        // SAFETY: AVX-512F is available (checked just above).
        return unsafe { x86::cis_moment(phase, spans, amp, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2 and FMA are available (checked just above).
        return unsafe { x86::cis_moment_avx2(phase, spans, amp, out) };
    }
    cis_moment_portable(phase, spans, amp, out)
}

/// `out = [sum A d, sum A d^2]` with `d = phi - mean` over the spans, masked where `A = 0`.
fn moments(phase: &[f32], spans: &[(u32, u32)], amp: &[f32], mean: f32, out: &mut [f64; 2]) {
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx512() {
        // SAFETY: AVX-512F is available (checked just above).
        return unsafe { x86::moments(phase, spans, amp, mean, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx2() {
        // SAFETY: AVX2 and FMA are available (checked just above).
        return unsafe { x86::moments_avx2(phase, spans, amp, mean, out) };
    }
    moments_portable(phase, spans, amp, mean, out)
}

/// The summation blocks of every kernel: per span, the phase and the amplitudes in chunks of
/// up to [`BLOCK`] values (partial sums are added in `f64` after each block).
fn blocks<'a>(
    phase: &'a [f32],
    spans: &'a [(u32, u32)],
    amp: &'a [f32],
) -> impl Iterator<Item = (&'a [f32], &'a [f32])> + 'a {
    let mut off = 0;
    spans.iter().flat_map(move |&(start, len)| {
        let (start, len) = (start as usize, len as usize);
        let am = &amp[off..off + len];
        off += len;
        phase[start..start + len]
            .chunks(BLOCK)
            .zip(am.chunks(BLOCK))
    })
}

/// Sum of the lanes in `f64`, in lane order.
#[inline(always)]
fn fold(v: &[f32; LANES]) -> f64 {
    v.iter().map(|&x| x as f64).sum()
}

fn cis_moment_portable(phase: &[f32], spans: &[(u32, u32)], amp: &[f32], out: &mut [f64; 3]) {
    let mut sum = [0f64; 3];
    for (pb, ab) in blocks(phase, spans, amp) {
        let (mut r, mut i, mut m) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
        for (pc, ac) in pb.chunks_exact(LANES).zip(ab.chunks_exact(LANES)) {
            for l in 0..LANES {
                let a = ac[l];
                let v = if a != 0.0 { pc[l] } else { 0.0 };
                let (s, c) = sincos(v);
                r[l] += a * c;
                i[l] += a * s;
                m[l] += a * v;
            }
        }
        sum[0] += fold(&r);
        sum[1] += fold(&i);
        sum[2] += fold(&m);
    }
    *out = sum;
}

fn moments_portable(
    phase: &[f32],
    spans: &[(u32, u32)],
    amp: &[f32],
    mean: f32,
    out: &mut [f64; 2],
) {
    let mut sum = [0f64; 2];
    for (pb, ab) in blocks(phase, spans, amp) {
        let (mut s1, mut s2) = ([0f32; LANES], [0f32; LANES]);
        for (pc, ac) in pb.chunks_exact(LANES).zip(ab.chunks_exact(LANES)) {
            for l in 0..LANES {
                let a = ac[l];
                let d = if a != 0.0 { pc[l] - mean } else { 0.0 };
                s1[l] += a * d;
                s2[l] += a * d * d;
            }
        }
        sum[0] += fold(&s1);
        sum[1] += fold(&s2);
    }
    *out = sum;
}

/// AVX-512 and AVX2 versions: the portable code's operations in the same order, 16 lanes per
/// register (AVX2: two registers of 8; LLVM's auto-vectoriser interleaves the accumulators lane
/// by lane there, which runs at scalar speed).
#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{blocks, fold, LANES};
    use crate::kernels::{sincos_avx2, sincos_avx512};
    use std::arch::x86_64::*;

    #[inline(always)]
    fn lanes(v: __m512) -> [f32; LANES] {
        // SAFETY: `__m512` and `[f32; 16]` have the same size; every bit pattern is valid.
        unsafe { std::mem::transmute::<__m512, [f32; LANES]>(v) }
    }

    /// `(amplitudes, phases)` of one chunk of exactly [`LANES`] values.
    #[target_feature(enable = "avx512f")]
    #[inline]
    fn load(ac: &[f32], pc: &[f32]) -> (__m512, __m512) {
        assert!(ac.len() == LANES && pc.len() == LANES);
        // SAFETY: both slices hold 16 floats (asserted just above).
        unsafe { (_mm512_loadu_ps(ac.as_ptr()), _mm512_loadu_ps(pc.as_ptr())) }
    }

    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn cis_moment(
        phase: &[f32],
        spans: &[(u32, u32)],
        amp: &[f32],
        out: &mut [f64; 3],
    ) {
        let mut sum = [0f64; 3];
        let zero = _mm512_setzero_ps();
        for (pb, ab) in blocks(phase, spans, amp) {
            let (mut r, mut i, mut m) = (zero, zero, zero);
            for (pc, ac) in pb.chunks_exact(LANES).zip(ab.chunks_exact(LANES)) {
                let (a, p) = load(ac, pc);
                let live = _mm512_cmp_ps_mask::<_CMP_NEQ_UQ>(a, zero);
                let v = _mm512_maskz_mov_ps(live, p);
                let (s, c) = sincos_avx512(v);
                r = _mm512_add_ps(r, _mm512_mul_ps(a, c));
                i = _mm512_add_ps(i, _mm512_mul_ps(a, s));
                m = _mm512_add_ps(m, _mm512_mul_ps(a, v));
            }
            sum[0] += fold(&lanes(r));
            sum[1] += fold(&lanes(i));
            sum[2] += fold(&lanes(m));
        }
        *out = sum;
    }

    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn moments(
        phase: &[f32],
        spans: &[(u32, u32)],
        amp: &[f32],
        mean: f32,
        out: &mut [f64; 2],
    ) {
        let mut sum = [0f64; 2];
        let (zero, vmean) = (_mm512_setzero_ps(), _mm512_set1_ps(mean));
        for (pb, ab) in blocks(phase, spans, amp) {
            let (mut s1, mut s2) = (zero, zero);
            for (pc, ac) in pb.chunks_exact(LANES).zip(ab.chunks_exact(LANES)) {
                let (a, p) = load(ac, pc);
                let live = _mm512_cmp_ps_mask::<_CMP_NEQ_UQ>(a, zero);
                let d = _mm512_maskz_sub_ps(live, p, vmean);
                let ad = _mm512_mul_ps(a, d);
                s1 = _mm512_add_ps(s1, ad);
                s2 = _mm512_add_ps(s2, _mm512_mul_ps(ad, d));
            }
            sum[0] += fold(&lanes(s1));
            sum[1] += fold(&lanes(s2));
        }
        *out = sum;
    }

    /// The 16 lanes of two AVX2 registers (lanes 0..8, 8..16).
    #[inline(always)]
    fn lanes2(v: [__m256; 2]) -> [f32; LANES] {
        // SAFETY: `[__m256; 2]` and `[f32; 16]` have the same size; every bit pattern is valid.
        unsafe { std::mem::transmute::<[__m256; 2], [f32; LANES]>(v) }
    }

    /// `(amplitudes, phases)` of one chunk of exactly [`LANES`] values, as two halves.
    #[target_feature(enable = "avx2")]
    #[inline]
    fn load2(ac: &[f32], pc: &[f32]) -> ([__m256; 2], [__m256; 2]) {
        assert!(ac.len() == LANES && pc.len() == LANES);
        // SAFETY: both slices hold 16 floats (asserted just above).
        unsafe {
            (
                [
                    _mm256_loadu_ps(ac.as_ptr()),
                    _mm256_loadu_ps(ac.as_ptr().add(8)),
                ],
                [
                    _mm256_loadu_ps(pc.as_ptr()),
                    _mm256_loadu_ps(pc.as_ptr().add(8)),
                ],
            )
        }
    }

    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn cis_moment_avx2(
        phase: &[f32],
        spans: &[(u32, u32)],
        amp: &[f32],
        out: &mut [f64; 3],
    ) {
        let mut sum = [0f64; 3];
        let zero = _mm256_setzero_ps();
        for (pb, ab) in blocks(phase, spans, amp) {
            let (mut r, mut i, mut m) = ([zero; 2], [zero; 2], [zero; 2]);
            for (pc, ac) in pb.chunks_exact(LANES).zip(ab.chunks_exact(LANES)) {
                let (a, p) = load2(ac, pc);
                for h in 0..2 {
                    let live = _mm256_cmp_ps::<_CMP_NEQ_UQ>(a[h], zero);
                    let v = _mm256_and_ps(live, p[h]);
                    let (s, c) = sincos_avx2(v);
                    r[h] = _mm256_add_ps(r[h], _mm256_mul_ps(a[h], c));
                    i[h] = _mm256_add_ps(i[h], _mm256_mul_ps(a[h], s));
                    m[h] = _mm256_add_ps(m[h], _mm256_mul_ps(a[h], v));
                }
            }
            sum[0] += fold(&lanes2(r));
            sum[1] += fold(&lanes2(i));
            sum[2] += fold(&lanes2(m));
        }
        *out = sum;
    }

    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn moments_avx2(
        phase: &[f32],
        spans: &[(u32, u32)],
        amp: &[f32],
        mean: f32,
        out: &mut [f64; 2],
    ) {
        let mut sum = [0f64; 2];
        let (zero, vmean) = (_mm256_setzero_ps(), _mm256_set1_ps(mean));
        for (pb, ab) in blocks(phase, spans, amp) {
            let (mut s1, mut s2) = ([zero; 2], [zero; 2]);
            for (pc, ac) in pb.chunks_exact(LANES).zip(ab.chunks_exact(LANES)) {
                let (a, p) = load2(ac, pc);
                for h in 0..2 {
                    let live = _mm256_cmp_ps::<_CMP_NEQ_UQ>(a[h], zero);
                    let d = _mm256_and_ps(live, _mm256_sub_ps(p[h], vmean));
                    let ad = _mm256_mul_ps(a[h], d);
                    s1[h] = _mm256_add_ps(s1[h], ad);
                    s2[h] = _mm256_add_ps(s2[h], _mm256_mul_ps(ad, d));
                }
            }
            sum[0] += fold(&lanes2(s1));
            sum[1] += fold(&lanes2(s2));
        }
        *out = sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::Grid;

    fn pupil(n: usize) -> (PupilMetrics, Vec<bool>) {
        let m = Grid::new(n, 8.0).circular_mask(8.0);
        let a: Vec<f32> = m.iter().map(|&b| b as u8 as f32).collect();
        (PupilMetrics::new(&a), m)
    }

    #[test]
    fn strehl_equals_a_direct_f64_sum() {
        let (m, mask) = pupil(256);
        let n = 256;
        let phase: Vec<f32> = (0..n * n)
            .map(|k| ((k * 7919 % 10007) as f32 / 10007.0 - 0.5) * 2.5 + (k % n) as f32 * 0.01)
            .collect();
        let (mut re, mut im, mut w) = (0f64, 0f64, 0f64);
        for (k, &inside) in mask.iter().enumerate() {
            if inside {
                let p = phase[k] as f64;
                re += p.cos();
                im += p.sin();
                w += 1.0;
            }
        }
        let direct = (re * re + im * im) / (w * w);
        let s = m.strehl(&phase);
        assert!(
            (s - direct).abs() < 1e-6 * direct.max(1e-3),
            "{s} vs {direct}"
        );
    }

    #[test]
    fn flat_residual_has_unit_strehl() {
        let (p, _) = pupil(64);
        assert!((p.strehl(&vec![0.0; 64 * 64]) - 1.0).abs() < 1e-12);
        // Piston does not matter.
        assert!((p.strehl(&vec![2.5; 64 * 64]) - 1.0).abs() < 1e-5);
        assert!(p.rms(&vec![2.5; 64 * 64]) < 1e-6);
    }

    #[test]
    fn small_aberration_follows_marechal() {
        // A zero-mean pseudo-random phase of sigma = 0.2 rad: S ~ exp(-sigma^2) (extended
        // Marechal approximation; exact for Gaussian statistics to O(1/N)).
        let (p, mask) = pupil(128);
        let n = 128;
        let mut state = 12345u64;
        let mut ph = vec![0f32; n * n];
        for v in ph.iter_mut() {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u1 = ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u2 = ((state >> 11) as f64) / (1u64 << 53) as f64;
            *v = (0.2 * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32;
        }
        let sigma = p.rms(&ph);
        assert!((sigma - 0.2).abs() < 0.01, "sigma {sigma}");
        let s = p.strehl(&ph);
        let expect = (-sigma * sigma).exp();
        assert!((s - expect).abs() < 0.01 * expect, "strehl {s} vs {expect}");
        // A pure tilt of 1 rad peak over the pupil lowers the Strehl below 1 as predicted by
        // the exact sum.
        let c = Grid::new(n, 8.0).coords();
        let mut tilt = vec![0f32; n * n];
        let (mut re, mut im, mut cnt) = (0f64, 0f64, 0f64);
        for (r, _) in c.iter().enumerate() {
            for (q, x) in c.iter().enumerate() {
                tilt[r * n + q] = (x / 4.0) as f32;
                if mask[r * n + q] {
                    re += (x / 4.0).cos();
                    im += (x / 4.0).sin();
                    cnt += 1.0;
                }
            }
        }
        let exact = (re * re + im * im) / (cnt * cnt);
        assert!((p.strehl(&tilt) - exact).abs() < 1e-6);
    }

    /// Direct f64 sums: (strehl, rms) of `phase` for amplitude `a`.
    fn direct(a: &[f32], phase: &[f32]) -> (f64, f64) {
        let (mut re, mut im, mut w, mut s1) = (0f64, 0f64, 0f64, 0f64);
        for (&a, &p) in a.iter().zip(phase) {
            if a != 0.0 {
                let (a, p) = (a as f64, p as f64);
                re += a * p.cos();
                im += a * p.sin();
                w += a;
                s1 += a * p;
            }
        }
        let m = s1 / w;
        let var: f64 = a
            .iter()
            .zip(phase)
            .filter(|(&a, _)| a != 0.0)
            .map(|(&a, &p)| a as f64 * (p as f64 - m).powi(2))
            .sum::<f64>()
            / w;
        ((re * re + im * im) / (w * w), var.sqrt())
    }

    #[test]
    fn odd_grids_holes_and_pistons_match_direct_sums() {
        // An annulus with a spider-like gap and a tapered amplitude on grids whose rows are not
        // multiples of the vector width; the phase has a large piston and is NaN outside the
        // aperture (which must not matter).
        for n in [50usize, 64, 97, 256] {
            let c = Grid::new(n, 8.0).coords();
            let mut a = vec![0f32; n * n];
            let mut ph = vec![f32::NAN; n * n];
            for (r, y) in c.iter().enumerate() {
                for (q, x) in c.iter().enumerate() {
                    let rad = (x * x + y * y).sqrt();
                    if (1.1..=4.0).contains(&rad) && x.abs() > 0.1 {
                        a[r * n + q] = (1.0 - 0.1 * rad) as f32;
                        ph[r * n + q] = (12.0 + 0.7 * (1.3 * x).sin() + 0.4 * y * x / 8.0) as f32;
                    }
                }
            }
            let m = PupilMetrics::new(&a);
            assert_eq!(m.len(), a.iter().filter(|&&v| v != 0.0).count());
            let (s, r) = m.strehl_and_rms(&ph);
            let (ds, dr) = direct(&a, &ph);
            assert!((s - ds).abs() < 2e-6, "n {n}: strehl {s} vs {ds}");
            assert!((r - dr).abs() < 1e-5 * dr, "n {n}: rms {r} vs {dr}");
            assert_eq!(m.strehl(&ph), s);
            assert!((m.rms(&ph) - r).abs() < 1e-7 * r);
        }
    }

    #[test]
    fn tiny_residual_under_a_large_piston_keeps_its_rms() {
        let (p, mask) = pupil(128);
        let ph: Vec<f32> = (0..128 * 128)
            .map(|k| 30.0 + 1e-3 * ((k * 7919 % 10007) as f32 / 10007.0 - 0.5))
            .collect();
        let a: Vec<f32> = mask.iter().map(|&b| b as u8 as f32).collect();
        let (_, dr) = direct(&a, &ph);
        let r = p.rms(&ph);
        assert!((r - dr).abs() < 0.02 * dr, "{r} vs {dr}");
    }

    #[test]
    fn vector_kernels_equal_the_portable_ones_bit_for_bit() {
        let n = 97;
        let c = Grid::new(n, 8.0).coords();
        let mut a = vec![0f32; n * n];
        for (r, y) in c.iter().enumerate() {
            for (q, x) in c.iter().enumerate() {
                if (x * x + y * y).sqrt() <= 4.0 {
                    a[r * n + q] = 1.0 - ((r * 31 + q * 17) % 7) as f32 * 0.05;
                }
            }
        }
        let m = PupilMetrics::new(&a);
        let mut state = 99u64;
        let ph: Vec<f32> = (0..n * n)
            .map(|k| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
                if a[k] == 0.0 && k % 3 == 0 {
                    f32::NAN
                } else {
                    u * [1e-3, 1.0, 40.0, 3000.0][k % 4]
                }
            })
            .collect();
        let (mut p3, mut v3) = ([0f64; 3], [0f64; 3]);
        cis_moment_portable(&ph, &m.spans, &m.amp, &mut p3);
        cis_moment(&ph, &m.spans, &m.amp, &mut v3);
        assert_eq!(p3, v3);
        assert!(p3.iter().all(|v| v.is_finite()));
        for mean in [0.0f32, 0.37, -12.5] {
            let (mut p2, mut v2) = ([0f64; 2], [0f64; 2]);
            moments_portable(&ph, &m.spans, &m.amp, mean, &mut p2);
            moments(&ph, &m.spans, &m.amp, mean, &mut v2);
            assert_eq!(p2, v2);
            #[cfg(target_arch = "x86_64")]
            if crate::cpu::avx2() {
                // SAFETY: AVX2 and FMA are available (checked just above).
                unsafe { x86::moments_avx2(&ph, &m.spans, &m.amp, mean, &mut v2) };
                assert_eq!(p2, v2, "AVX2");
            }
        }
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::avx2() {
            // SAFETY: AVX2 and FMA are available (checked just above).
            unsafe { x86::cis_moment_avx2(&ph, &m.spans, &m.amp, &mut v3) };
            assert_eq!(p3, v3, "AVX2");
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::grid::Grid;

    /// `cargo test -p nlwfs-core --release --lib strehl_timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn strehl_timing() {
        let n = 256;
        let m = Grid::new(n, 8.0).circular_mask(8.0);
        let a: Vec<f32> = m.iter().map(|&b| b as u8 as f32).collect();
        let p = PupilMetrics::new(&a);
        let ph: Vec<f32> = (0..n * n).map(|k| (k as f32 * 0.001).sin()).collect();
        for _ in 0..3 {
            let t = std::time::Instant::now();
            let mut acc = 0.0;
            for _ in 0..1000 {
                acc += p.strehl_and_rms(std::hint::black_box(&ph)).0;
            }
            println!(
                "strehl_and_rms {:.1} us ({acc})",
                t.elapsed().as_secs_f64() * 1e3
            );
            let t = std::time::Instant::now();
            for _ in 0..1000 {
                acc += p.strehl(std::hint::black_box(&ph));
            }
            println!("strehl {:.1} us ({acc})", t.elapsed().as_secs_f64() * 1e3);
        }
    }
}
