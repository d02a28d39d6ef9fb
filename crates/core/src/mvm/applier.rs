//! One MVM applier chosen by name: a dense `R` at a storage precision, or the factored
//! `G^-1 (A^T s)`. The names (`"fp32"`, `"int16"`, `"int8"`, `"int16-factored"`) are parsed here,
//! once, for the bindings, the loop and the real-time reconstructor alike.

use super::Precision;
use super::{y_column_major_order, FactoredMvm, FactoredOptions, FastMvm, FastMvmOptions, Mvm};
use crate::error::{Error, Result};
use crate::frame::{LoopInput, Reconstructor};
use std::fmt;
use std::str::FromStr;

/// How an [`Mvm`] is applied: a dense `R` at a storage precision, or the factored form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ApplyKind {
    /// Dense `R` stored at this precision.
    Dense(Precision),
    /// `G^-1 (A^T s)`: int16 sparse `A`, fp32 symmetric `G^-1`, one thread.
    Factored,
}

impl ApplyKind {
    /// Every name [`FromStr`] accepts, canonical first.
    pub const NAMES: [&'static str; 4] = ["fp32", "int16", "int16-factored", "int8"];

    /// The canonical name.
    pub fn as_str(self) -> &'static str {
        match self {
            ApplyKind::Dense(Precision::F32) => "fp32",
            ApplyKind::Dense(Precision::I16) => "int16",
            ApplyKind::Dense(Precision::I8) => "int8",
            ApplyKind::Factored => "int16-factored",
        }
    }
}

impl fmt::Display for ApplyKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for ApplyKind {
    type Err = Error;

    /// `"fp32"` (or `"f32"`), `"int16"` (`"i16"`), `"int8"` (`"i8"`), `"int16-factored"`.
    fn from_str(name: &str) -> Result<Self> {
        match name {
            "fp32" | "f32" => Ok(ApplyKind::Dense(Precision::F32)),
            "int16" | "i16" => Ok(ApplyKind::Dense(Precision::I16)),
            "int8" | "i8" => Ok(ApplyKind::Dense(Precision::I8)),
            "int16-factored" => Ok(ApplyKind::Factored),
            other => Err(Error::value(
                "precision",
                format!("must be 'fp32', 'int16', 'int16-factored' or 'int8', got {other:?}"),
            )),
        }
    }
}

/// A built MVM applier (owns its scratch; one per thread of use).
#[derive(Debug)]
pub enum Applier {
    /// Dense `R` (fp32, int16 or int8), one or two threads.
    Dense(FastMvm),
    /// Factored `G^-1 (A^T s)`, one thread.
    Factored(FactoredMvm),
}

impl Applier {
    /// The applier of `mvm` of the given kind on `threads` threads (the factored form runs on
    /// one). The factored form orders the y map column-major when `mvm` knows its geometry.
    pub fn build(mvm: &Mvm, kind: ApplyKind, threads: usize) -> Result<Self> {
        match kind {
            ApplyKind::Dense(precision) => Ok(Applier::Dense(mvm.fast(FastMvmOptions {
                precision,
                threads,
                ..FastMvmOptions::default()
            })?)),
            ApplyKind::Factored => {
                if threads != 1 {
                    return Err(Error::value(
                        "threads",
                        format!("precision 'int16-factored' runs on one thread, got {threads}"),
                    ));
                }
                let order = match mvm.config() {
                    Some(cfg) => {
                        let cfg = cfg?;
                        Some(y_column_major_order(
                            &crate::Simulator::valid_mask_for(&cfg),
                            cfg.output_pixels,
                        )?)
                    }
                    None => None,
                };
                Ok(Applier::Factored(
                    mvm.factored(order.as_deref(), FactoredOptions::default())?,
                ))
            }
        }
    }

    /// An independent applier of the same kind on one thread (one per closed-loop run).
    pub fn for_loop(&self, mvm: &Mvm) -> Result<Self> {
        match self {
            Applier::Dense(f) => Ok(Applier::Dense(mvm.fast(FastMvmOptions {
                precision: f.precision(),
                threads: 1,
                ..FastMvmOptions::default()
            })?)),
            Applier::Factored(f) => Ok(Applier::Factored(f.try_clone()?)),
        }
    }

    /// `out = R s` (`n_act` from `n_meas`).
    pub fn apply(&self, s: &[f32], out: &mut [f32]) -> Result<()> {
        match self {
            Applier::Dense(f) => f.apply(s, out),
            Applier::Factored(f) => f.apply(s, out),
        }
    }

    /// Its kind.
    pub fn kind(&self) -> ApplyKind {
        match self {
            Applier::Dense(f) => ApplyKind::Dense(f.precision()),
            Applier::Factored(_) => ApplyKind::Factored,
        }
    }

    /// Threads it computes on.
    pub fn threads(&self) -> usize {
        match self {
            Applier::Dense(f) => f.threads(),
            Applier::Factored(_) => 1,
        }
    }

    /// Bytes of stored matrices read per call.
    pub fn weight_bytes(&self) -> usize {
        match self {
            Applier::Dense(f) => f.weight_bytes(),
            Applier::Factored(f) => f.weight_bytes(),
        }
    }

    /// The precision of a dense `R` that stands beside it (int16 next to the factored form,
    /// which a real-time reconstructor uses instead when present).
    pub fn dense_precision(&self) -> Precision {
        match self {
            Applier::Dense(f) => f.precision(),
            Applier::Factored(_) => Precision::I16,
        }
    }

    /// The factored form, if this is one.
    pub fn factored(&self) -> Option<&FactoredMvm> {
        match self {
            Applier::Factored(f) => Some(f),
            Applier::Dense(_) => None,
        }
    }
}

/// Any applier as a loop reconstructor: `c_hat = R s` on the measurement vector.
impl Reconstructor for Applier {
    fn reconstruct(&mut self, input: &LoopInput<'_>, out: &mut [f32]) -> Result<()> {
        self.apply(input.vector, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_bad_names_are_named() {
        for name in ApplyKind::NAMES {
            let k: ApplyKind = name.parse().unwrap();
            assert_eq!(k.as_str(), name);
            assert_eq!(k.to_string(), name);
        }
        assert_eq!(
            "f32".parse::<ApplyKind>().unwrap(),
            ApplyKind::Dense(Precision::F32)
        );
        assert_eq!(
            "i8".parse::<ApplyKind>().unwrap(),
            ApplyKind::Dense(Precision::I8)
        );
        let e = "int4".parse::<ApplyKind>().unwrap_err().to_string();
        assert!(e.contains("precision") && e.contains("int4"), "{e}");
    }
}
