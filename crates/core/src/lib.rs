//! nlwfs-core: the pure-Rust core of nlwfs.
//!
//! Data flows one way: [`config`] -> [`simulator`] (deformable mirror + g-ODWFS + photon noise)
//! -> [`frame`] (the measurement frame and the [`frame::Reconstructor`] contract) ->
//! reconstructors ([`mvm`], [`cnn`], [`reconstructor`]) -> DM commands -> [`closed_loop`].
//!
//! Conventions used everywhere:
//! - Phases are radians at the sensing wavelength; lengths are metres; times are seconds.
//! - 2D arrays are row-major, indexed `[row = y][col = x]`.
//! - Grid pixel centres follow hcipy: `x_i = -L/2 + (i + 0.5) L / N`.

pub mod atmosphere;
pub mod closed_loop;
pub mod cnn;
pub mod config;
pub mod cpu;
pub mod dm;
pub mod error;
pub mod frame;
pub mod grid;
pub mod kernels;
pub mod mvm;
pub mod noise;
pub mod odwfs;
pub mod reconstructor;
pub mod simulator;
pub mod strehl;
pub mod strip_fft;

pub use config::SimConfig;
pub use error::{Error, Result};
pub use simulator::{Simulator, Workspace};
