//! `y = S x` for a symmetric `n x n` matrix `S` stored as its upper triangle: each stored
//! element is read once and used twice (`y_i += S_ij x_j` and `y_j += S_ij x_i`), so a call
//! streams half the bytes of the dense product. The factored MVM applies `G^-1` with it
//! (1.45 MB instead of 2.9 MB at paper size).
//!
//! Storage: row `i` holds the 16-lane chunks `i / 16 ..` of row `i` of `S`, with the entries
//! left of the diagonal zero and the diagonal halved (the two uses of `S_ii / 2` add up to
//! `S_ii x_i` exactly). Arithmetic (the same on every ISA, so bit-identical): per row, the dot
//! product in 16 lanes with `fma`, summed by the halving tree 8, 4, 2, 1 after the row's
//! `y_j` updates (`y_j = fma(S_ij, x_i, y_j)`), rows in order.

use super::kernels::tree16;
use crate::error::{Error, Result};
use crate::kernels::dispatched;

/// Lanes per chunk.
const L: usize = 16;
/// Software prefetch distance of the AVX-512 kernel, in chunks (64 bytes each).
#[cfg(target_arch = "x86_64")]
const PF: usize = 32;

/// A symmetric matrix in packed upper-triangular chunks (immutable; share it).
#[derive(Debug, Clone)]
pub(crate) struct SymMatrix {
    n: usize,
    /// Start of row `i`'s chunks in `vals` (in chunks).
    ofs: Vec<usize>,
    vals: Vec<[f32; L]>,
}

/// Per-caller buffers of [`SymMatrix::apply`]: `x` and `y` padded to whole chunks.
#[derive(Debug, Clone)]
pub(crate) struct SymScratch {
    x: Vec<[f32; L]>,
    y: Vec<[f32; L]>,
}

impl SymMatrix {
    /// From a row-major `n x n` matrix `s`, symmetrised as `(S_ij + S_ji) / 2` (in f64).
    pub(crate) fn new(s: &[f32], n: usize) -> Result<Self> {
        if s.len() != n * n {
            return Err(Error::shape("symmetric matrix", n * n, s.len()));
        }
        if !crate::kernels::all_finite(s) {
            return Err(Error::NonFinite("symmetric matrix"));
        }
        let nc = n.div_ceil(L);
        let mut ofs = Vec::with_capacity(n + 1);
        let mut vals = Vec::new();
        for i in 0..n {
            ofs.push(vals.len());
            for c in i / L..nc {
                let mut chunk = [0f32; L];
                for (l, v) in chunk.iter_mut().enumerate() {
                    let j = c * L + l;
                    if j < i || j >= n {
                        continue;
                    }
                    let sym = 0.5 * (f64::from(s[i * n + j]) + f64::from(s[j * n + i]));
                    *v = if j == i { 0.5 * sym } else { sym } as f32;
                }
                vals.push(chunk);
            }
        }
        ofs.push(vals.len());
        Ok(SymMatrix { n, ofs, vals })
    }

    /// Order of the matrix.
    pub(crate) fn n(&self) -> usize {
        self.n
    }

    /// Bytes of stored elements read per call.
    pub(crate) fn weight_bytes(&self) -> usize {
        self.vals.len() * L * 4
    }

    /// Buffers for [`SymMatrix::apply`].
    pub(crate) fn scratch(&self) -> SymScratch {
        let nc = self.n.div_ceil(L);
        SymScratch {
            x: vec![[0.0; L]; nc],
            y: vec![[0.0; L]; nc],
        }
    }

    /// `y = S x` (`x`, `y`: length `n`). No allocation.
    ///
    /// # Panics
    /// If the lengths or the scratch do not match (callers check them).
    pub(crate) fn apply(&self, x: &[f32], y: &mut [f32], sc: &mut SymScratch) {
        let n = self.n;
        assert!(x.len() == n && y.len() == n && sc.x.len() == n.div_ceil(L));
        for (c, chunk) in sc.x.iter_mut().enumerate() {
            for (l, v) in chunk.iter_mut().enumerate() {
                *v = x.get(c * L + l).copied().unwrap_or(0.0);
            }
        }
        sym_rows(&self.ofs, &self.vals, &sc.x, &mut sc.y);
        for (i, v) in y.iter_mut().enumerate() {
            *v = sc.y[i / L][i % L];
        }
    }
}

/// The rows of [`SymMatrix::apply`] on padded `x` and `y` (`y` overwritten): the explicit
/// AVX-512 kernel where the CPU has it, else the portable one (the same operations in the same
/// order).
fn sym_rows(ofs: &[usize], vals: &[[f32; L]], x: &[[f32; L]], y: &mut [[f32; L]]) {
    assert!(ofs.len() <= x.len().min(y.len()) * L + 1);
    #[cfg(target_arch = "x86_64")]
    if crate::cpu::avx512() {
        // SAFETY: AVX-512F and FMA are available (checked just above).
        return unsafe { sym_rows_avx512(ofs, vals, x, y) };
    }
    sym_rows_portable(ofs, vals, x, y)
}

dispatched! {
    /// Portable [`sym_rows`]: chunk `k` of a row goes to accumulator `k mod 4`; the four are
    /// summed as `(a0 + a1) + (a2 + a3)`, then the lanes by the halving tree.
    fn sym_rows_portable(ofs: &[usize], vals: &[[f32; L]], x: &[[f32; L]], y: &mut [[f32; L]]) {
        for c in y.iter_mut() {
            *c = [0.0; L];
        }
        let n = ofs.len() - 1;
        for i in 0..n {
            let xi = x[i / L][i % L];
            let row = &vals[ofs[i]..ofs[i + 1]];
            let c0 = i / L;
            let mut acc = [[0f32; L]; 4];
            for (k, g) in row.iter().enumerate() {
                let (xc, yc) = (&x[c0 + k], &mut y[c0 + k]);
                let a = &mut acc[k % 4];
                for l in 0..L {
                    a[l] = g[l].mul_add(xc[l], a[l]);
                    yc[l] = g[l].mul_add(xi, yc[l]);
                }
            }
            let mut t = [0f32; L];
            for l in 0..L {
                t[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
            }
            y[c0][i % L] += tree16(&t);
        }
    }
}

/// AVX-512 [`sym_rows`].
///
/// # Safety
/// The CPU supports AVX-512F and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn sym_rows_avx512(ofs: &[usize], vals: &[[f32; L]], x: &[[f32; L]], y: &mut [[f32; L]]) {
    use std::arch::x86_64::*;
    for c in y.iter_mut() {
        *c = [0.0; L];
    }
    let n = ofs.len() - 1;
    for i in 0..n {
        let c0 = i / L;
        let row = &vals[ofs[i]..ofs[i + 1]];
        // The row's chunks c0 .. c0 + len lie within x and y (checked once per row).
        assert!(c0 + row.len() <= x.len() && c0 + row.len() <= y.len());
        // SAFETY: the indices are within the slices (checked above); unaligned loads.
        unsafe {
            let xi = _mm512_set1_ps(x[c0][i % L]);
            let mut acc = [_mm512_setzero_ps(); 4];
            let (xp, yp) = (
                x.as_ptr().add(c0) as *const f32,
                y.as_mut_ptr().add(c0) as *mut f32,
            );
            for (k, g) in row.iter().enumerate() {
                // The stored chunks are one stream across rows: prefetch `PF` chunks ahead.
                _mm_prefetch::<_MM_HINT_T0>(g.as_ptr().wrapping_add(PF * L) as *const i8);
                let gv = _mm512_loadu_ps(g.as_ptr());
                let xv = _mm512_loadu_ps(xp.add(k * L));
                acc[k % 4] = _mm512_fmadd_ps(gv, xv, acc[k % 4]);
                let yv = _mm512_loadu_ps(yp.add(k * L));
                _mm512_storeu_ps(yp.add(k * L), _mm512_fmadd_ps(gv, xi, yv));
            }
            let a = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
            let mut t = [0f32; L];
            _mm512_storeu_ps(t.as_mut_ptr(), a);
            y[c0][i % L] += tree16(&t);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equals_the_dense_product() {
        for n in [1usize, 5, 16, 17, 40, 100] {
            // A symmetric matrix with a dominant diagonal and long-range entries.
            let s: Vec<f32> = (0..n * n)
                .map(|k| {
                    let (i, j) = (k / n, k % n);
                    let d = i.abs_diff(j) as f32;
                    if i == j {
                        3.0 + i as f32 * 0.01
                    } else {
                        ((i + j) as f32 * 0.37).sin() / (1.0 + d)
                    }
                })
                .collect();
            let m = SymMatrix::new(&s, n).unwrap();
            let x: Vec<f32> = (0..n).map(|i| (i as f32 * 0.71).cos() - 0.2).collect();
            let mut y = vec![f32::NAN; n];
            let mut sc = m.scratch();
            m.apply(&x, &mut y, &mut sc);
            for i in 0..n {
                let want: f64 = (0..n)
                    .map(|j| f64::from(s[i * n + j]) * f64::from(x[j]))
                    .sum();
                assert!(
                    (f64::from(y[i]) - want).abs() < 1e-5 * (1.0 + want.abs()),
                    "n {n} i {i}"
                );
            }
            // Twice: the scratch is reset.
            let first = y.clone();
            m.apply(&x, &mut y, &mut sc);
            assert_eq!(first, y);
            assert!(m.weight_bytes() <= 4 * (n * n.div_ceil(L) * L / 2 + L * n));
        }
    }

    /// `cargo test -p nlwfs-core --release --lib sym_timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn sym_timing() {
        let n = 848;
        let s: Vec<f32> = (0..n * n)
            .map(|k| (((k / n) * (k % n)) as f32 * 1e-3).sin())
            .collect();
        let m = SymMatrix::new(&s, n).unwrap();
        let x: Vec<f32> = (0..n).map(|i| i as f32 * 1e-3).collect();
        let mut y = vec![0f32; n];
        let mut sc = m.scratch();
        let mut t: Vec<f64> = (0..2000)
            .map(|_| {
                let t0 = std::time::Instant::now();
                m.apply(std::hint::black_box(&x), &mut y, &mut sc);
                t0.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        t.sort_by(f64::total_cmp);
        println!(
            "symmetric {n}: median {:.1} us, {} bytes",
            t[1000],
            m.weight_bytes()
        );
    }

    #[test]
    fn kernels_are_bit_identical() {
        let n = 150;
        let s: Vec<f32> = (0..n * n)
            .map(|k| (((k / n) + (k % n)) as f32 * 0.13).sin())
            .collect();
        let m = SymMatrix::new(&s, n).unwrap();
        let mut sc = m.scratch();
        for (c, chunk) in sc.x.iter_mut().enumerate() {
            for (l, v) in chunk.iter_mut().enumerate() {
                *v = if c * L + l < n {
                    ((c * L + l) as f32).cos()
                } else {
                    0.0
                };
            }
        }
        let mut a = sc.y.clone();
        sym_rows_portable(&m.ofs, &m.vals, &sc.x, &mut a);
        let mut b = sc.y.clone();
        sym_rows(&m.ofs, &m.vals, &sc.x, &mut b);
        for (p, q) in a.iter().flatten().zip(b.iter().flatten()) {
            assert_eq!(p.to_bits(), q.to_bits());
        }
    }

    #[test]
    fn symmetrises_and_rejects_bad_input() {
        let s = [1.0f32, 2.0, 4.0, 3.0];
        let m = SymMatrix::new(&s, 2).unwrap();
        let mut y = [0f32; 2];
        m.apply(&[1.0, 0.0], &mut y, &mut m.scratch());
        assert_eq!(y, [1.0, 3.0]);
        assert!(SymMatrix::new(&s, 3).is_err());
        assert!(SymMatrix::new(&[f32::NAN, 0.0, 0.0, 1.0], 2).is_err());
    }
}
