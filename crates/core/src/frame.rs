//! The measurement frame: what every reconstructor sees, and the contract it implements.
//!
//! The bottom of the data flow config -> simulator -> **frame** -> reconstructor -> commands ->
//! loop: the simulator produces frames (normalised differences of the four pupil images, and
//! their valid-pixel vector), the MVM, the CNN and the real-time reconstructor consume them
//! through [`Reconstructor`], and the closed loop drives any [`Reconstructor`].

use crate::error::Result;

/// What a reconstructor sees at one loop step.
#[derive(Debug, Clone, Copy)]
pub struct LoopInput<'a> {
    /// Normalised differences, `2 x n_out x n_out` (x then y), 0 outside the valid pixels.
    pub map: &'a [f32],
    /// The valid-pixel measurement vector (x then y), `num_measurements`.
    pub vector: &'a [f32],
    /// The true residual phase (rad, `n x n`); only oracles may look at it.
    pub residual_phase: &'a [f32],
}

/// A wavefront reconstructor usable in the loop: measurements in, DM coefficients out.
pub trait Reconstructor: Send {
    /// Write the coefficient estimate (`num_actuators`) into `out`.
    fn reconstruct(&mut self, input: &LoopInput<'_>, out: &mut [f32]) -> Result<()>;
}

/// Normalised differences `(I+ - I-) / (I+ + I-)` of four pupil images (`4 m^2`: x+, x-, y+, y-)
/// into `out` (`2 m^2`, x then y) on the valid pixels `valid_idx` of one `m x m` map; 0 elsewhere
/// and where `I+ + I- = 0`. Lengths must already be checked.
pub(crate) fn normalized_differences(valid_idx: &[usize], images: &[f32], out: &mut [f32]) {
    let no2 = out.len() / 2;
    out.fill(0.0);
    for dir in 0..2 {
        let ip = &images[2 * dir * no2..(2 * dir + 1) * no2];
        let im = &images[(2 * dir + 1) * no2..(2 * dir + 2) * no2];
        let o = &mut out[dir * no2..(dir + 1) * no2];
        for &k in valid_idx {
            let s = ip[k] + im[k];
            o[k] = if s > 0.0 { (ip[k] - im[k]) / s } else { 0.0 };
        }
    }
}

/// The measurement vector (valid pixels of the x map, then of the y map) of `map` (`2 m^2`)
/// into `out` (`2 valid_idx.len()`). Lengths must already be checked.
pub(crate) fn gather_valid(valid_idx: &[usize], map: &[f32], out: &mut [f32]) {
    let no2 = map.len() / 2;
    let nv = valid_idx.len();
    for dir in 0..2 {
        for (o, &k) in out[dir * nv..(dir + 1) * nv].iter_mut().zip(valid_idx) {
            *o = map[dir * no2 + k];
        }
    }
}
