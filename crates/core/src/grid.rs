//! Square sampling grids and the circular telescope aperture.
//!
//! Pixel centres follow hcipy's convention `x_i = -L/2 + (i + 0.5) L / N`, arrays are row-major
//! `[row = y][col = x]`.

/// A square grid of `n x n` pixels spanning `extent` (m) centred on the optical axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// Pixels per side.
    pub n: usize,
    /// Side length (m).
    pub extent: f64,
}

impl Grid {
    /// A grid of `n x n` pixels spanning `extent` metres.
    pub fn new(n: usize, extent: f64) -> Self {
        Grid { n, extent }
    }

    /// Pixel pitch (m).
    pub fn delta(&self) -> f64 {
        self.extent / self.n as f64
    }

    /// Centre coordinate of pixel `i` along one axis (m).
    pub fn coord(&self, i: usize) -> f64 {
        -self.extent / 2.0 + (i as f64 + 0.5) * self.delta()
    }

    /// Centre coordinates of all pixels along one axis (m), length `n`.
    pub fn coords(&self) -> Vec<f64> {
        (0..self.n).map(|i| self.coord(i)).collect()
    }

    /// Circular aperture of diameter `diameter`: true where the pixel centre has r <= D/2.
    /// Row-major `n * n` mask.
    pub fn circular_mask(&self, diameter: f64) -> Vec<bool> {
        let c = self.coords();
        let r2max = (diameter / 2.0) * (diameter / 2.0);
        // A relative tolerance makes centres lying exactly on the rim count as inside
        // regardless of rounding.
        let tol = 1e-12 * r2max;
        let mut m = Vec::with_capacity(self.n * self.n);
        for y in &c {
            for x in &c {
                m.push(x * x + y * y <= r2max + tol);
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn coords_are_centred() {
        let g = Grid::new(4, 8.0);
        assert_eq!(g.coords(), vec![-3.0, -1.0, 1.0, 3.0]);
    }

    #[test]
    fn aperture_pixel_counts_match_hcipy() {
        // hcipy: make_circular_aperture(8)(make_pupil_grid(N, 8)).sum()
        let n256 = Grid::new(256, 8.0).circular_mask(8.0);
        assert_eq!(n256.iter().filter(|&&b| b).count(), 51_468);
        let n64 = Grid::new(64, 8.0).circular_mask(8.0);
        assert_eq!(n64.iter().filter(|&&b| b).count(), 3_228);
    }

    #[test]
    fn aperture_is_symmetric() {
        let n = 37;
        let m = Grid::new(n, 1.0).circular_mask(1.0);
        for y in 0..n {
            for x in 0..n {
                assert_eq!(m[y * n + x], m[(n - 1 - y) * n + x]);
                assert_eq!(m[y * n + x], m[x * n + y]);
            }
        }
    }
}
