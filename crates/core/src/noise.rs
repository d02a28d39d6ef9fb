//! Photon (Poisson) noise and the seeded random streams used throughout.
//!
//! Every random draw comes from a ChaCha8 stream selected by `(seed, stream)`, so that sample `i`
//! of a batch depends only on `(seed, i)`, whatever the thread count or chunking.
//! Poisson variates use the same algorithms as numpy: multiplication for `lambda < 10`, and
//! Hormann's transformed rejection with squeeze (PTRS) above.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The random stream for sample `stream` of the experiment seeded by `seed`.
pub fn stream_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Uniform in [0, 1) with 53 random bits.
#[inline]
pub fn uniform<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Standard normal (Box-Muller, one value per call).
#[inline]
pub fn normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1 = 1.0 - uniform(rng); // (0, 1]
    let u2 = uniform(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// log(k!) (exact table for k < 10, Stirling series above).
fn log_factorial(k: f64) -> f64 {
    const TABLE: [f64; 10] = [
        0.0,
        0.0,
        std::f64::consts::LN_2,
        1.791_759_469_228_055,
        3.178_053_830_347_146,
        4.787_491_742_782_046,
        6.579_251_212_010_101,
        8.525_161_361_065_415,
        10.604_602_902_745_25,
        12.801_827_480_081_469,
    ];
    if k < 10.0 {
        return TABLE[k as usize];
    }
    let x = k + 1.0;
    let x2 = 1.0 / (x * x);
    let series = (((-1.0 / 1680.0 * x2 + 1.0 / 1260.0) * x2 - 1.0 / 360.0) * x2 + 1.0 / 12.0) / x;
    (x - 0.5) * x.ln() - x + 0.5 * (std::f64::consts::TAU).ln() + series
}

crate::kernels::dispatched! {
    /// Replace each expected count `x[i] * scale` by a Poisson variate of that mean.
    fn poisson_fill(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = poisson(rng, (*v * scale).max(0.0) as f64) as f32;
        }
    }
}

/// Poisson variates for expected counts `x[i] * scale`, in place (vectorised build where the CPU
/// allows; the same values either way).
pub fn add_poisson_noise(rng: &mut ChaCha8Rng, scale: f32, x: &mut [f32]) {
    poisson_fill(rng, scale, x)
}

/// One Poisson variate of mean `lam` (>= 0; NaN or negative give 0).
#[inline(always)]
pub fn poisson<R: Rng + ?Sized>(rng: &mut R, lam: f64) -> f64 {
    if lam.is_nan() || lam <= 0.0 {
        return 0.0;
    }
    if lam < 10.0 {
        let enlam = (-lam).exp();
        let mut x = 0.0;
        let mut prod = 1.0;
        loop {
            prod *= uniform(rng);
            if prod > enlam {
                x += 1.0;
            } else {
                return x;
            }
        }
    }
    // PTRS; the logarithms are only needed on the (rare) slow path, and folded into two.
    let slam = lam.sqrt();
    let b = 0.931 + 2.53 * slam;
    let a = -0.059 + 0.02483 * b;
    let vr = 0.9277 - 3.6224 / (b - 2.0);
    let mut loglam = f64::NAN;
    loop {
        let u = uniform(rng) - 0.5;
        let v = uniform(rng);
        let us = 0.5 - u.abs();
        let k = ((2.0 * a / us + b) * u + lam + 0.43).floor();
        if us >= 0.07 && v <= vr {
            return k;
        }
        if k < 0.0 || (us < 0.013 && v > us) {
            continue;
        }
        if loglam.is_nan() {
            loglam = lam.ln();
        }
        let invalpha = 1.1239 + 1.1328 / (b - 3.4);
        if (v * invalpha / (a / (us * us) + b)).ln() <= -lam + k * loglam - log_factorial(k) {
            return k;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moments(lam: f64, n: usize) -> (f64, f64) {
        let mut rng = stream_rng(7, lam.to_bits());
        let xs: Vec<f64> = (0..n).map(|_| poisson(&mut rng, lam)).collect();
        let m = xs.iter().sum::<f64>() / n as f64;
        let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64;
        (m, v)
    }

    #[test]
    fn poisson_mean_and_variance() {
        for &lam in &[0.3, 3.0, 9.9, 10.0, 77.0, 1e4] {
            let n = 200_000;
            let (m, v) = moments(lam, n);
            // 5 sigma bounds on the sample mean and variance.
            let sm = 5.0 * (lam / n as f64).sqrt();
            let sv = 5.0 * lam * (2.0 / n as f64 + 1.0 / (lam * n as f64)).sqrt();
            assert!((m - lam).abs() < sm, "lam {lam}: mean {m}");
            assert!((v - lam).abs() < sv, "lam {lam}: var {v}");
        }
    }

    #[test]
    fn poisson_pmf_matches_at_small_k() {
        // P(k = 70) for lam = 77 from the exact pmf.
        let lam: f64 = 77.0;
        let n = 400_000;
        let mut rng = stream_rng(3, 0);
        let hits = (0..n).filter(|_| poisson(&mut rng, lam) == 70.0).count() as f64 / n as f64;
        let p = (-lam + 70.0 * lam.ln() - log_factorial(70.0)).exp();
        assert!(
            (hits - p).abs() < 5.0 * (p / n as f64).sqrt(),
            "{hits} vs {p}"
        );
    }

    #[test]
    fn log_factorial_is_accurate() {
        let mut acc = 0f64;
        for k in 1..60 {
            acc += (k as f64).ln();
            assert!((log_factorial(k as f64) - acc).abs() < 1e-10 * acc.max(1.0));
        }
    }

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4).map(|_| stream_rng(1, 2).next_u64()).collect();
        assert!(a.iter().all(|&x| x == a[0]));
        assert_ne!(stream_rng(1, 2).next_u64(), stream_rng(1, 3).next_u64());
        assert_ne!(stream_rng(1, 2).next_u64(), stream_rng(2, 2).next_u64());
    }
}
