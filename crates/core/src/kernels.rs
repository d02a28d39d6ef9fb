//! Small hot kernels with runtime CPU-feature dispatch.
//!
//! Each kernel has one portable implementation written so that LLVM vectorises it; on x86-64 the
//! same code is also compiled with AVX2 + FMA and with AVX-512 enabled, and the variant of the
//! tier [`crate::cpu::tier`] selects runs. Both variants compute the same operations in the same order, so they give bit-identical
//! results. [`sincos`] uses `mul_add`: one fused multiply-add instruction where FMA is enabled, a
//! libm call (exact, but slow) in the baseline variant, which only CPUs without FMA run.

use rustfft::num_complex::Complex32;

/// Define a kernel once, with a portable version and AVX2 and AVX-512 versions dispatched at
/// run time by [`crate::cpu::tier`] (the same code compiled three times, so the results are
/// bit-identical).
macro_rules! dispatched {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) { imp($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { imp($($arg),*) }
                if $crate::cpu::avx512() {
                    // SAFETY: the CPU supports AVX-512F, AVX2 and FMA (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if $crate::cpu::avx2() {
                    // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}
pub(crate) use dispatched;

/// `x.round_ties_even()` for |x| <= 2^22, as two additions: `(x + 1.5 * 2^23) - 1.5 * 2^23`
/// rounds to an integer in round-to-nearest-even (the sum lies in [2^23, 2^24), where the ulp
/// is 1). Equal to `round_ties_even` there, NaN stays NaN; unlike it, it needs no SSE4.1
/// `roundss` (baseline x86-64 code calls libm's `rintf` instead, a function call per value).
#[inline(always)]
pub(crate) fn rne_small(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    (x + MAGIC) - MAGIC
}

const FRAC_2_PI: f32 = std::f32::consts::FRAC_2_PI;
// pi/2 split in three parts for Cody-Waite range reduction (cephes).
const DP1: f32 = 1.570_312_5;
const DP2: f32 = 4.837_513e-4;
const DP3: f32 = 7.549_79e-8;

/// sin and cos of `x` (radians), accurate to a few ulp for |x| < ~8000. Branch-free so that it
/// vectorises inside loops.
///
/// Range reduction: `n = round(x 2 / pi)` by the `1.5 * 2^23` addition of `rne_small`, whose
/// sum also holds `n mod 4` in its low mantissa bits (the quadrant, read as integer bits: no
/// float-to-int conversion, which LLVM scalarises for its saturating semantics); Cody-Waite
/// reduction with pi/2 in three parts; minimax polynomials on [-pi/4, pi/4]; the quadrant swaps
/// the two (a select) and flips their signs (an XOR of the sign bit). Fused multiply-adds
/// throughout (12 fewer operations per value than separate ones: 0.95x the sensor frame time,
/// `--example sensor_frames` side by side, 2-core Sapphire Rapids VM, 2026-12-14).
#[inline(always)]
pub fn sincos(x: f32) -> (f32, f32) {
    const MAGIC: f32 = 12_582_912.0;
    let t = x.mul_add(FRAC_2_PI, MAGIC);
    let n = t - MAGIC;
    let q = t.to_bits();
    let r = (-n).mul_add(DP3, (-n).mul_add(DP2, (-n).mul_add(DP1, x)));
    let z = r * r;
    let ps = z.mul_add(z.mul_add(-1.951_529_6e-4, 8.332_161e-3), -1.666_665_5e-1);
    let s = (r * z).mul_add(ps, r);
    let pc = z.mul_add(z.mul_add(2.443_315_7e-5, -1.388_731_6e-3), 4.166_664_6e-2);
    let c = (z * z).mul_add(pc, (-0.5f32).mul_add(z, 1.0));
    let swap = q & 1 != 0;
    let (ss, cc) = if swap { (c, s) } else { (s, c) };
    let sin = f32::from_bits(ss.to_bits() ^ ((q & 2) << 30));
    let cos = f32::from_bits(cc.to_bits() ^ ((q.wrapping_add(1) & 2) << 30));
    (sin, cos)
}

/// The range reduction and the two minimax polynomials of [`sincos`] on one vector type, given
/// its splat, fused multiply-add, fused negated multiply-add, subtract and multiply: `(t, s, c)`,
/// `t` the `1.5 * 2^23` sum whose low mantissa bits hold the quadrant, `s` and `c` the sine and
/// cosine of the reduced argument (the same operations in the same order as [`sincos`]).
#[cfg(target_arch = "x86_64")]
macro_rules! sincos_polynomials {
    ($x:expr, $k:ident, $fma:ident, $fnma:ident, $sub:ident, $mul:ident) => {{
        const MAGIC: f32 = 12_582_912.0;
        let x = $x;
        let t = $fma(x, $k(FRAC_2_PI), $k(MAGIC));
        let n = $sub(t, $k(MAGIC));
        let r = $fnma(n, $k(DP3), $fnma(n, $k(DP2), $fnma(n, $k(DP1), x)));
        let z = $mul(r, r);
        let ps = $fma(
            z,
            $fma(z, $k(-1.951_529_6e-4), $k(8.332_161e-3)),
            $k(-1.666_665_5e-1),
        );
        let s = $fma($mul(r, z), ps, r);
        let pc = $fma(
            z,
            $fma(z, $k(2.443_315_7e-5), $k(-1.388_731_6e-3)),
            $k(4.166_664_6e-2),
        );
        let c = $fma($mul(z, z), pc, $fma($k(-0.5), z, $k(1.0)));
        (t, s, c)
    }};
}

/// [`sincos`] of 16 lanes, the same operations in the same order (bit-identical results).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,fma")]
#[inline]
pub(crate) fn sincos_avx512(
    x: std::arch::x86_64::__m512,
) -> (std::arch::x86_64::__m512, std::arch::x86_64::__m512) {
    use std::arch::x86_64::*;
    let (t, s, c) = sincos_polynomials!(
        x,
        _mm512_set1_ps,
        _mm512_fmadd_ps,
        _mm512_fnmadd_ps,
        _mm512_sub_ps,
        _mm512_mul_ps
    );
    let q = _mm512_castps_si512(t);
    let one = _mm512_set1_epi32(1);
    let two = _mm512_set1_epi32(2);
    let swap = _mm512_test_epi32_mask(q, one);
    let ss = _mm512_mask_blend_ps(swap, s, c);
    let cc = _mm512_mask_blend_ps(swap, c, s);
    let sgn_s = _mm512_slli_epi32::<30>(_mm512_and_si512(q, two));
    let sgn_c = _mm512_slli_epi32::<30>(_mm512_and_si512(_mm512_add_epi32(q, one), two));
    let flip =
        |v: __m512, m: __m512i| _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(v), m));
    (flip(ss, sgn_s), flip(cc, sgn_c))
}

/// [`sincos`] of 8 lanes with AVX2 + FMA, the same operations in the same order (bit-identical
/// results).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
pub(crate) fn sincos_avx2(
    x: std::arch::x86_64::__m256,
) -> (std::arch::x86_64::__m256, std::arch::x86_64::__m256) {
    use std::arch::x86_64::*;
    let (t, s, c) = sincos_polynomials!(
        x,
        _mm256_set1_ps,
        _mm256_fmadd_ps,
        _mm256_fnmadd_ps,
        _mm256_sub_ps,
        _mm256_mul_ps
    );
    let q = _mm256_castps_si256(t);
    let one = _mm256_set1_epi32(1);
    let two = _mm256_set1_epi32(2);
    let swap = _mm256_castsi256_ps(_mm256_cmpeq_epi32(_mm256_and_si256(q, one), one));
    let ss = _mm256_blendv_ps(s, c, swap);
    let cc = _mm256_blendv_ps(c, s, swap);
    let sgn_s = _mm256_slli_epi32::<30>(_mm256_and_si256(q, two));
    let sgn_c = _mm256_slli_epi32::<30>(_mm256_and_si256(_mm256_add_epi32(q, one), two));
    let flip =
        |v: __m256, m: __m256i| _mm256_castsi256_ps(_mm256_xor_si256(_mm256_castps_si256(v), m));
    (flip(ss, sgn_s), flip(cc, sgn_c))
}

/// `r[c]` <- column `c` of the 8 x 8 matrix whose rows are `r` (unpack, shuffle within
/// 128-bit lanes, then a 128-bit lane permutation).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) fn transpose8(r: &mut [std::arch::x86_64::__m256; 8]) {
    use std::arch::x86_64::*;
    let mut t = [_mm256_setzero_ps(); 8];
    for i in 0..4 {
        t[2 * i] = _mm256_unpacklo_ps(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm256_unpackhi_ps(r[2 * i], r[2 * i + 1]);
    }
    let mut u = [_mm256_setzero_ps(); 8];
    for i in 0..2 {
        u[4 * i] = _mm256_shuffle_ps::<0x44>(t[4 * i], t[4 * i + 2]);
        u[4 * i + 1] = _mm256_shuffle_ps::<0xEE>(t[4 * i], t[4 * i + 2]);
        u[4 * i + 2] = _mm256_shuffle_ps::<0x44>(t[4 * i + 1], t[4 * i + 3]);
        u[4 * i + 3] = _mm256_shuffle_ps::<0xEE>(t[4 * i + 1], t[4 * i + 3]);
    }
    for j in 0..4 {
        r[j] = _mm256_permute2f128_ps::<0x20>(u[j], u[4 + j]);
        r[4 + j] = _mm256_permute2f128_ps::<0x31>(u[j], u[4 + j]);
    }
}

dispatched! {
    /// `out[i] = amp[i] * exp(i * (phase[i] + tw[i] + tw0))` for one grid row.
    pub fn cis_row(phase: &[f32], tw: &[f32], tw0: f32, amp: &[f32], out: &mut [Complex32]) {
        let n = out.len().min(phase.len()).min(tw.len()).min(amp.len());
        for i in 0..n {
            let (s, c) = sincos(phase[i] + tw[i] + tw0);
            out[i] = Complex32::new(amp[i] * c, amp[i] * s);
        }
    }
}

/// Whether every value of `x` is finite (no early exit, so that it vectorises).
pub fn all_finite(x: &[f32]) -> bool {
    all_within(x, f32::MAX)
}

/// Whether every `|x[i]| <= limit` (false for NaN; one pass).
pub fn all_within(x: &[f32], limit: f32) -> bool {
    let mut ok = true;
    all_within_into(x, limit, std::slice::from_mut(&mut ok));
    ok
}

dispatched! {
    fn all_within_into(x: &[f32], limit: f32, ok: &mut [bool]) {
        // True for NaN, +-inf and values beyond the limit; count the failures in blocks.
        let mut bad = 0u32;
        for c in x.chunks(64) {
            let mut b = 0u32;
            for v in c {
                b += u32::from((v.abs() > limit) | v.is_nan());
            }
            bad += b;
        }
        ok[0] = bad == 0;
    }
}

/// `out[i] = x[i] as f32` (round to nearest; beyond the `f32` range: infinite), and whether
/// every converted value has `|out[i]| <= limit` (false for NaN; one pass).
pub fn f64_to_f32(x: &[f64], out: &mut [f32], limit: f32) -> bool {
    let mut ok = true;
    f64_to_f32_into(x, out, limit, std::slice::from_mut(&mut ok));
    ok
}

dispatched! {
    fn f64_to_f32_into(x: &[f64], out: &mut [f32], limit: f32, ok: &mut [bool]) {
        let mut bad = 0u32;
        for (oc, xc) in out.chunks_mut(64).zip(x.chunks(64)) {
            let mut b = 0u32;
            for (o, &v) in oc.iter_mut().zip(xc) {
                let f = v as f32;
                *o = f;
                b += u32::from((f.abs() > limit) | f.is_nan());
            }
            bad += b;
        }
        ok[0] = bad == 0;
    }
}

dispatched! {
    /// `out[i] = |x[i]|^2 * scale`.
    pub fn abs2_scaled(x: &[Complex32], scale: f32, out: &mut [f32]) {
        for (o, v) in out.iter_mut().zip(x) {
            *o = (v.re * v.re + v.im * v.im) * scale;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_finite_finds_every_bad_value() {
        let mut x = vec![1.5f32; 1000];
        assert!(all_finite(&x));
        assert!(all_finite(&[]));
        for &bad in &[f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            for &i in &[0usize, 63, 64, 999] {
                x[i] = bad;
                assert!(!all_finite(&x), "{bad} at {i}");
                x[i] = f32::MAX;
                assert!(all_finite(&x));
            }
        }
    }

    #[test]
    fn f64_to_f32_converts_and_finds_every_bad_value() {
        let x: Vec<f64> = (0..1000).map(|i| (i as f64 * 0.37).sin() * 1e3).collect();
        let mut out = vec![0f32; 1000];
        assert!(f64_to_f32(&x, &mut out, f32::MAX));
        assert!(out.iter().zip(&x).all(|(&o, &v)| o == v as f32));
        for bad in [f64::NAN, f64::INFINITY, -1e300, 1e39] {
            for i in [0usize, 63, 64, 999] {
                let mut y = x.clone();
                y[i] = bad;
                assert!(!f64_to_f32(&y, &mut out, f32::MAX), "{bad} at {i}");
            }
        }
        // A range limit: |x| <= 1e3 holds, <= 999 does not.
        assert!(f64_to_f32(&x, &mut out, 1e3));
        assert!(!f64_to_f32(&x, &mut out, 999.0));
        assert!(all_within(&out, 1e3) && !all_within(&out, 999.0));
        assert!(!all_within(&[0.0, f32::NAN], 1e3));
    }

    #[test]
    fn rne_small_equals_round_ties_even() {
        // Every quarter from -600 to 600 (ties included), a sweep of random-looking values
        // across the whole range, the range ends and the signed zeros.
        let mut xs: Vec<f32> = (-2400..=2400).map(|i| i as f32 * 0.25).collect();
        let mut u = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..100_000 {
            u = u.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            let e = (u >> 59) as i32 - 8; // 2^-8 .. 2^23
            let m = (u >> 11) as f32 / (1u64 << 53) as f32;
            xs.push((m * 2f32.powi(e)).min(4_194_304.0) * if u & 1 == 0 { 1.0 } else { -1.0 });
        }
        xs.extend([
            4_194_304.0,
            -4_194_304.0,
            4_194_303.5,
            -4_194_303.5,
            0.0,
            -0.0,
        ]);
        for &x in &xs {
            assert_eq!(rne_small(x), x.round_ties_even(), "x = {x}");
        }
        assert_eq!(rne_small(2.5), 2.0);
        assert_eq!(rne_small(-3.5), -4.0);
        assert!(rne_small(f32::NAN).is_nan());
    }

    #[test]
    fn sincos_matches_std() {
        let mut worst = 0f64;
        let mut x = -300.0f64;
        while x < 300.0 {
            let (s, c) = sincos(x as f32);
            let xf = x as f32 as f64;
            worst = worst
                .max((s as f64 - xf.sin()).abs())
                .max((c as f64 - xf.cos()).abs());
            x += 0.0137;
        }
        assert!(worst < 2e-6, "worst abs error {worst}");
    }

    /// Over the whole phase range the sensor accepts ([`crate::odwfs::MAX_PHASE_RAD`]), sin and
    /// cos stay within a few ulp of 1 of the float64 values of the float32 input.
    #[test]
    fn sincos_is_accurate_up_to_the_phase_limit() {
        let lim = crate::odwfs::MAX_PHASE_RAD;
        let mut worst = 0f64;
        let mut k = 0u32;
        loop {
            let x = -lim + k as f32 * 0.0731;
            if x > lim {
                break;
            }
            for v in [x, lim, -lim] {
                let (s, c) = sincos(v);
                let xf = v as f64;
                worst = worst
                    .max((s as f64 - xf.sin()).abs())
                    .max((c as f64 - xf.cos()).abs());
            }
            k += 1;
        }
        assert!(worst < 2e-6, "worst abs error {worst} within +-{lim} rad");
    }

    #[test]
    fn sincos_vector_kernel_is_bit_identical() {
        let mut xs: Vec<f32> = (0..20_000)
            .map(|i| ((i as f32) * 0.618_034).sin() * 10f32.powi(i % 6 - 2))
            .collect();
        xs.extend([
            0.0,
            -0.0,
            1e30,
            -3e37,
            f32::NAN,
            f32::INFINITY,
            8000.0,
            -8000.5,
        ]);
        xs.resize(xs.len().next_multiple_of(16), 0.25);
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::avx512() {
            use std::arch::x86_64::*;
            for c in xs.chunks_exact(16) {
                // SAFETY: AVX-512F is available (checked above); `c` holds 16 values.
                let (s, co) = unsafe { sincos_avx512(_mm512_loadu_ps(c.as_ptr())) };
                let (mut sv, mut cv) = ([0f32; 16], [0f32; 16]);
                // SAFETY: as above; 16 values each.
                unsafe {
                    _mm512_storeu_ps(sv.as_mut_ptr(), s);
                    _mm512_storeu_ps(cv.as_mut_ptr(), co);
                }
                for l in 0..16 {
                    let (a, b) = sincos(c[l]);
                    assert_eq!(a.to_bits(), sv[l].to_bits(), "sin {}", c[l]);
                    assert_eq!(b.to_bits(), cv[l].to_bits(), "cos {}", c[l]);
                }
            }
        }
        #[cfg(target_arch = "x86_64")]
        if crate::cpu::avx2() {
            use std::arch::x86_64::*;
            for c in xs.chunks_exact(8) {
                // SAFETY: AVX2 and FMA are available (checked above); `c` holds 8 values.
                let (s, co) = unsafe { sincos_avx2(_mm256_loadu_ps(c.as_ptr())) };
                let (mut sv, mut cv) = ([0f32; 8], [0f32; 8]);
                // SAFETY: as above; 8 values each.
                unsafe {
                    _mm256_storeu_ps(sv.as_mut_ptr(), s);
                    _mm256_storeu_ps(cv.as_mut_ptr(), co);
                }
                for l in 0..8 {
                    let (a, b) = sincos(c[l]);
                    assert_eq!(a.to_bits(), sv[l].to_bits(), "sin {}", c[l]);
                    assert_eq!(b.to_bits(), cv[l].to_bits(), "cos {}", c[l]);
                }
            }
        }
        // Quadrants and signs at the multiples of pi/4.
        for k in -16i32..16 {
            let x = k as f32 * std::f32::consts::FRAC_PI_4;
            let (s, c) = sincos(x);
            assert!((s as f64 - (x as f64).sin()).abs() < 1e-6, "sin {x}");
            assert!((c as f64 - (x as f64).cos()).abs() < 1e-6, "cos {x}");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn transpose8_transposes() {
        use std::arch::x86_64::*;
        if !crate::cpu::avx2() {
            return;
        }
        let m: Vec<f32> = (0..64).map(|i| i as f32).collect();
        // SAFETY: AVX2 is available (checked above); each row holds 8 values.
        let mut r: [__m256; 8] =
            std::array::from_fn(|i| unsafe { _mm256_loadu_ps(m[8 * i..].as_ptr()) });
        // SAFETY: as above.
        unsafe { transpose8(&mut r) };
        for (c, v) in r.iter().enumerate() {
            let mut out = [0f32; 8];
            // SAFETY: as above.
            unsafe { _mm256_storeu_ps(out.as_mut_ptr(), *v) };
            for i in 0..8 {
                assert_eq!(out[i], m[8 * i + c], "row {i} col {c}");
            }
        }
    }

    #[test]
    fn cis_row_dispatch_equals_portable() {
        let n = 77;
        let ph: Vec<f32> = (0..n).map(|i| (i as f32 * 0.731).sin() * 40.0).collect();
        let tw: Vec<f32> = (0..n).map(|i| i as f32 * 0.1).collect();
        let amp: Vec<f32> = (0..n).map(|i| (i % 3) as f32).collect();
        let mut a = vec![Complex32::default(); n];
        cis_row(&ph, &tw, 0.25, &amp, &mut a);
        for i in 0..n {
            let (s, c) = sincos(ph[i] + tw[i] + 0.25);
            assert_eq!(a[i], Complex32::new(amp[i] * c, amp[i] * s));
        }
    }
}
