//! Simulation configuration: telescope, sensor, deformable mirror, noise, atmosphere and loop.
//!
//! The Python package builds this from `nlwfs.Config` (serialised as JSON); unknown fields are
//! ignored so that the Python side may carry more than the core needs.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};

/// All physical parameters of one simulated AO system. SI units throughout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    /// Sensing wavelength (m).
    pub wavelength_m: f64,
    /// Telescope diameter D (m); circular unobstructed pupil.
    pub diameter_m: f64,
    /// Input wavefront samples across D (pupil grid is `pupil_pixels` x `pupil_pixels`).
    pub pupil_pixels: usize,
    /// Output samples across D per pupil image (each of the 4 images is `n x n`).
    pub output_pixels: usize,
    /// g-ODWFS step parameter beta in [0, 1] (0: linear ramp, 1: knife edge).
    pub beta: f64,
    /// Focal-plane filter half-width, in lambda/D.
    pub filter_halfwidth_lod: f64,
    /// Focal-plane sampling q, in pixels per lambda/D.
    pub focal_sampling: f64,
    /// Actuators across the pupil diameter (square grid, pitch = D / this).
    pub actuators_across: usize,
    /// Gaussian influence-function standard deviation, in actuator pitches.
    pub influence_sigma_pitch: f64,
    /// Influence-function truncation radius, in actuator pitches.
    pub influence_cutoff_pitch: f64,
    /// Photons per frame, shared by the four pupil images.
    pub photons: f64,
    /// Fried parameter r0 (m), given at `r0_wavelength_m`.
    pub r0_m: f64,
    /// Wavelength at which `r0_m` is given (m).
    pub r0_wavelength_m: f64,
    /// Outer scale L0 (m).
    pub outer_scale_m: f64,
    /// Wind speed (m/s).
    pub wind_ms: f64,
    /// Wind direction (degrees from +x towards +y).
    pub wind_direction_deg: f64,
    /// Loop rate (Hz).
    pub loop_hz: f64,
    /// Leaky-integrator gain.
    pub gain: f64,
    /// Leaky-integrator leakage.
    pub leakage: f64,
    /// Closed-loop iterations per run.
    pub iterations: usize,
    /// DM stroke limit per actuator coefficient (radians at the sensing wavelength). The default,
    /// 300 rad (48 um of wavefront at 1 um), is out of reach of the paper's turbulence: the paper
    /// does not clip.
    pub stroke_limit_rad: f64,
}

impl Default for SimConfig {
    /// The paper's system (Landman & Haffert 2020, Table 1) at beta = 1/3.
    fn default() -> Self {
        SimConfig {
            wavelength_m: 1e-6,
            diameter_m: 8.0,
            pupil_pixels: 256,
            output_pixels: 64,
            beta: 1.0 / 3.0,
            filter_halfwidth_lod: 50.0,
            focal_sampling: 2.0,
            actuators_across: 32,
            influence_sigma_pitch: 1.0,
            influence_cutoff_pitch: 3.0,
            photons: 1e6,
            r0_m: 0.2,
            r0_wavelength_m: 550e-9,
            outer_scale_m: 40.0,
            wind_ms: 5.0,
            wind_direction_deg: 0.0,
            loop_hz: 1000.0,
            gain: 0.3,
            leakage: 0.003,
            iterations: 1000,
            stroke_limit_rad: 300.0,
        }
    }
}

/// Largest pupil diameter over Fried parameter (at the sensing wavelength) a config may have
/// (see [`SimConfig::validate`]).
pub const MAX_D_OVER_R0: f64 = 1000.0;

fn positive(field: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::config(
            field,
            format!("must be a finite number > 0, got {v}"),
        ))
    }
}

fn integer_product(field: &'static str, a: f64, b: usize) -> Result<usize> {
    let p = a * b as f64;
    let r = p.round();
    if (p - r).abs() > 1e-9 * p.max(1.0) {
        return Err(Error::config(
            field,
            format!("focal_sampling x {b} = {p} must be an integer"),
        ));
    }
    Ok(r as usize)
}

impl SimConfig {
    /// Parse from JSON (the form the Python package sends); missing fields take paper defaults.
    pub fn from_json(s: &str) -> Result<Self> {
        let c: SimConfig = serde_json::from_str(s)
            .map_err(|e| Error::config("config", format!("cannot parse config JSON: {e}")))?;
        c.validate()?;
        Ok(c)
    }

    /// JSON form of the config (stable field order).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("config serialises")
    }

    /// Physical ranges where the model is valid (issue #27, items 2, 10, 15).
    ///
    /// * `D / r0` at the sensing wavelength at most [`MAX_D_OVER_R0`]: the phase RMS over the
    ///   pupil then stays below ~330 rad (Kolmogorov, `sqrt(1.03 (D/r0)^(5/3))`), its peaks well
    ///   inside the accurate range of the fast sine/cosine (~8000 rad); `r0 = 1e-9` m gave
    ///   Strehl ratios above 1 before.
    /// * `photons` at most 1e18 per frame: the pupil images' float32 counts stay finite (3.4e38
    ///   gave all-zero frames).
    /// * `influence_sigma_pitch` at most 10 and `influence_cutoff_pitch` at least half of it and
    ///   at most 20: wider Gaussians, or a cut-off far inside one, leave influence functions that
    ///   are zero or constant to float precision (an all-zero MVM before).
    fn validate_ranges(&self) -> Result<()> {
        let d_r0 = self.diameter_m / self.r0_at_sensing_m();
        if d_r0 > MAX_D_OVER_R0 {
            return Err(Error::config(
                "r0_m",
                format!(
                    "gives D / r0 = {d_r0:.3e} at the sensing wavelength, beyond the model's \
                     range (at most {MAX_D_OVER_R0}: r0 >= {:.3e} m at {} m for this D and \
                     wavelength)",
                    self.r0_m * d_r0 / MAX_D_OVER_R0,
                    self.r0_wavelength_m
                ),
            ));
        }
        if self.photons > 1e18 {
            return Err(Error::config(
                "photons",
                format!("must be at most 1e18 per frame, got {}", self.photons),
            ));
        }
        if self.influence_sigma_pitch > 10.0 {
            return Err(Error::config(
                "influence_sigma_pitch",
                format!(
                    "must be at most 10 (pitches), got {}",
                    self.influence_sigma_pitch
                ),
            ));
        }
        if self.influence_cutoff_pitch > 20.0
            || self.influence_cutoff_pitch < 0.5 * self.influence_sigma_pitch
        {
            return Err(Error::config(
                "influence_cutoff_pitch",
                format!(
                    "must be in [0.5 x influence_sigma_pitch, 20] = [{}, 20] pitches, got {}",
                    0.5 * self.influence_sigma_pitch,
                    self.influence_cutoff_pitch
                ),
            ));
        }
        Ok(())
    }

    /// Check every field; the error names the offending field.
    pub fn validate(&self) -> Result<()> {
        positive("wavelength_m", self.wavelength_m)?;
        positive("diameter_m", self.diameter_m)?;
        positive("filter_halfwidth_lod", self.filter_halfwidth_lod)?;
        positive("focal_sampling", self.focal_sampling)?;
        positive("influence_sigma_pitch", self.influence_sigma_pitch)?;
        positive("influence_cutoff_pitch", self.influence_cutoff_pitch)?;
        positive("photons", self.photons)?;
        positive("r0_m", self.r0_m)?;
        positive("r0_wavelength_m", self.r0_wavelength_m)?;
        positive("outer_scale_m", self.outer_scale_m)?;
        positive("loop_hz", self.loop_hz)?;
        self.validate_ranges()?;
        if !(self.beta.is_finite() && (0.0..=1.0).contains(&self.beta)) {
            return Err(Error::config(
                "beta",
                format!("must lie in [0, 1], got {}", self.beta),
            ));
        }
        if self.pupil_pixels < 8 || self.pupil_pixels > 8192 {
            return Err(Error::config(
                "pupil_pixels",
                format!("must be in 8..=8192, got {}", self.pupil_pixels),
            ));
        }
        if self.output_pixels < 4 || self.output_pixels > self.pupil_pixels {
            return Err(Error::config(
                "output_pixels",
                format!(
                    "must be in 4..=pupil_pixels ({}), got {}",
                    self.pupil_pixels, self.output_pixels
                ),
            ));
        }
        if self.actuators_across < 2 || self.actuators_across > self.pupil_pixels {
            return Err(Error::config(
                "actuators_across",
                format!(
                    "must be in 2..=pupil_pixels ({}), got {}",
                    self.pupil_pixels, self.actuators_across
                ),
            ));
        }
        if self.focal_sampling < 1.0 {
            return Err(Error::config(
                "focal_sampling",
                format!(
                    "must be >= 1 pixel per lambda/D, got {}",
                    self.focal_sampling
                ),
            ));
        }
        let m = self.focal_pixels()?;
        let p = integer_product("focal_sampling", self.focal_sampling, self.pupil_pixels)?;
        integer_product("focal_sampling", self.focal_sampling, self.output_pixels)?;
        if m > p {
            return Err(Error::config(
                "filter_halfwidth_lod",
                format!(
                    "the filter ({m} focal pixels across) must not exceed the focal-plane period \
                     focal_sampling x pupil_pixels = {p}"
                ),
            ));
        }
        if !(self.wind_ms.is_finite() && self.wind_ms >= 0.0) {
            return Err(Error::config(
                "wind_ms",
                format!("must be finite and >= 0, got {}", self.wind_ms),
            ));
        }
        if !self.wind_direction_deg.is_finite() {
            return Err(Error::config("wind_direction_deg", "must be finite"));
        }
        if !(self.gain.is_finite() && self.gain > 0.0 && self.gain < 2.0) {
            return Err(Error::config(
                "gain",
                format!("must lie in (0, 2), got {}", self.gain),
            ));
        }
        if !(self.leakage.is_finite() && (0.0..1.0).contains(&self.leakage)) {
            return Err(Error::config(
                "leakage",
                format!("must lie in [0, 1), got {}", self.leakage),
            ));
        }
        positive("stroke_limit_rad", self.stroke_limit_rad)?;
        Ok(())
    }

    /// Focal-plane samples across the filter. The focal grid follows hcipy's
    /// `make_focal_grid(q, num_airy = hw)`: samples at `u = k / q` lambda/D, one on the axis; only
    /// those strictly inside the filter square `|u| < hw` carry light (hcipy's extra sample at
    /// `u = -hw` has zero transmission), so `M = 2 K + 1` with `K = ceil(hw q) - 1` (199 for the
    /// paper's hw = 50, q = 2).
    pub fn focal_pixels(&self) -> Result<usize> {
        let hq = self.filter_halfwidth_lod * self.focal_sampling;
        if !(hq.is_finite() && hq > 1.0) {
            return Err(Error::config(
                "filter_halfwidth_lod",
                format!("filter_halfwidth_lod x focal_sampling = {hq} must be > 1"),
            ));
        }
        // Tolerate rounding: 50.000000001 * 2 is still 100 samples per half-width.
        let k = ((hq - 1e-9 * hq).ceil() as usize).saturating_sub(1);
        Ok(2 * k + 1)
    }

    /// Actuator pitch (m).
    pub fn actuator_pitch_m(&self) -> f64 {
        self.diameter_m / self.actuators_across as f64
    }

    /// r0 scaled to the sensing wavelength: r0 ~ lambda^(6/5) (m).
    pub fn r0_at_sensing_m(&self) -> f64 {
        self.r0_m * (self.wavelength_m / self.r0_wavelength_m).powf(1.2)
    }

    /// Loop period (s).
    pub fn dt_s(&self) -> f64 {
        1.0 / self.loop_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        let c = SimConfig::default();
        c.validate().unwrap();
        assert_eq!(c.focal_pixels().unwrap(), 199);
    }

    #[test]
    fn bad_beta_names_field() {
        let c = SimConfig {
            beta: 1.5,
            ..SimConfig::default()
        };
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("beta"), "{e}");
    }

    #[test]
    fn json_round_trip_and_unknown_fields() {
        let c = SimConfig::default();
        let j = c.to_json();
        assert_eq!(SimConfig::from_json(&j).unwrap(), c);
        let c2 = SimConfig::from_json(r#"{"beta": 0.0, "name": "x"}"#).unwrap();
        assert_eq!(c2.beta, 0.0);
        assert_eq!(c2.pupil_pixels, 256);
    }

    #[test]
    fn physical_ranges_name_their_field() {
        let cases: [(SimConfig, &str); 5] = [
            (
                SimConfig {
                    r0_m: 1e-9,
                    ..SimConfig::default()
                },
                "r0_m",
            ),
            (
                SimConfig {
                    photons: 3.4e38,
                    ..SimConfig::default()
                },
                "photons",
            ),
            (
                SimConfig {
                    influence_sigma_pitch: 1e6,
                    ..SimConfig::default()
                },
                "influence_sigma_pitch",
            ),
            (
                SimConfig {
                    influence_cutoff_pitch: 0.1,
                    ..SimConfig::default()
                },
                "influence_cutoff_pitch",
            ),
            (
                SimConfig {
                    influence_cutoff_pitch: 25.0,
                    ..SimConfig::default()
                },
                "influence_cutoff_pitch",
            ),
        ];
        for (c, field) in cases {
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
        // The edge of the r0 range: D / r0 = 1000 at the sensing wavelength passes.
        let c = SimConfig::default();
        let r0 = c.r0_m * (c.diameter_m / c.r0_at_sensing_m()) / MAX_D_OVER_R0;
        SimConfig {
            r0_m: r0 * 1.0001,
            ..c.clone()
        }
        .validate()
        .unwrap();
        assert!(SimConfig {
            r0_m: r0 * 0.999,
            ..c
        }
        .validate()
        .is_err());
    }

    #[test]
    fn r0_scales_with_wavelength() {
        let c = SimConfig::default();
        let r = c.r0_at_sensing_m();
        assert!((r - 0.2 * (1e-6f64 / 550e-9).powf(1.2)).abs() < 1e-12);
    }
}
