//! The real-time reconstructor: measurements in, DM coefficients out, in one of three modes
//! (Landman & Haffert 2020, sections 2.1-2.3):
//!
//! - [`Mode::Mvm`]: `c_hat = R s` (the Tikhonov MVM of [`crate::mvm`]);
//! - [`Mode::Cnn`]: `c_hat = CNN(s)`;
//! - [`Mode::CnnMvm`]: `c_hat = R s + CNN(s)`, the CNN predicting the nonlinear residual.
//!
//! `s` is the `2 x n x n` map of normalised differences (x then y, 0 outside the valid pixels)
//! or, with [`RealtimeReconstructor::reconstruct_images`], the four raw pupil images
//! (`4 x n x n`, x+, x-, y+, y-, any positive scale such as photon counts), from which the
//! reconstructor forms the normalised differences itself (zero-flux pixels give 0). The MVM
//! acts on the valid-pixel vector (`2 n_valid`, x then y), gathered from the map.
//!
//! A [`ReconstructorSpec`] holds the immutable parts (weights) behind `Arc`s;
//! [`ReconstructorSpec::build`] makes an independent [`RealtimeReconstructor`] that owns every
//! buffer, so a frame costs no heap allocation. Build one per thread (closed-loop runs in
//! parallel each build their own).

use std::sync::Arc;

use crate::cnn::{BlockRunner, CnnForward, CnnInt8Forward, CnnMode, CnnModel};
use crate::error::{Error, Result};
use crate::frame::{gather_valid, normalized_differences, LoopInput, Reconstructor};
use crate::grid::Grid;
use crate::mvm::{FactoredMvm, FastMvm, FastMvmOptions, MvmWorker, Precision as MvmPrecision};

/// What the reconstructor computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// `R s`.
    Mvm,
    /// `CNN(s)`.
    Cnn,
    /// `R s + CNN(s)`.
    CnnMvm,
}

impl Mode {
    /// `"mvm"`, `"cnn"` or `"cnn+mvm"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Mvm => "mvm",
            Mode::Cnn => "cnn",
            Mode::CnnMvm => "cnn+mvm",
        }
    }
}

/// Arithmetic of the CNN.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CnnPrecision {
    /// float32 throughout.
    Fp32,
    /// int8 weights and activations, int32 accumulation ([`CnnInt8Forward`]).
    Int8,
}

impl CnnPrecision {
    /// Parse `"fp32"` / `"int8"`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "fp32" | "f32" => Ok(CnnPrecision::Fp32),
            "int8" | "i8" => Ok(CnnPrecision::Int8),
            other => Err(Error::value(
                "precision",
                format!("expected \"fp32\" or \"int8\", got {other:?}"),
            )),
        }
    }

    /// `"fp32"` or `"int8"`.
    pub fn as_str(self) -> &'static str {
        match self {
            CnnPrecision::Fp32 => "fp32",
            CnnPrecision::Int8 => "int8",
        }
    }
}

/// The MVM half: the row-major reconstruction matrix `R` (`n_act x n_meas`) and how to store it.
#[derive(Debug, Clone)]
pub struct MvmWeights {
    /// Row-major `n_act x n_meas`, acting on the valid-pixel vector.
    pub r: Arc<Vec<f32>>,
    /// Rows (actuators).
    pub n_act: usize,
    /// Columns (measurements).
    pub n_meas: usize,
    /// Storage precision of `R` in the applier.
    pub precision: MvmPrecision,
    /// The factored form of the same `R` ([`FactoredMvm`], from `Mvm::factored`), used instead
    /// of the dense `R` when given (each reconstructor builds its own clone of it; it streams
    /// less than half the bytes of the int16 `R` per frame). With 2 threads it runs on a
    /// persistent worker thread ([`MvmWorker`]) while the calling thread runs the CNN; the
    /// worker then takes blocks of the int8 CNN's conv3..conv5 and fully connected layer
    /// ([`crate::mvm::MvmHelper`], bit-identical to one thread).
    pub factored: Option<Arc<FactoredMvm>>,
}

/// Everything a reconstructor is made of; cheap to clone (weights are shared).
#[derive(Debug, Clone)]
pub struct ReconstructorSpec {
    mode: Mode,
    n: usize,
    num_modes: usize,
    valid_idx: Arc<Vec<usize>>,
    cnn: Option<Arc<CnnModel>>,
    mvm: Option<MvmWeights>,
    precision: CnnPrecision,
    threads: usize,
}

impl ReconstructorSpec {
    /// A reconstructor for pupil images of `n x n` pixels (`output_pixels` of the config).
    ///
    /// The mode follows from the parts: no CNN gives [`Mode::Mvm`]; a CNN exported in mode
    /// `cnn` gives [`Mode::Cnn`] (an MVM, if given, is ignored); a `cnn+mvm` CNN needs the MVM
    /// it was trained with. `threads` (1 or 2) is passed to the MVM applier (2 = one persistent
    /// worker thread). Shapes are checked against each other and against `n`'s valid pixels.
    pub fn new(
        n: usize,
        cnn: Option<Arc<CnnModel>>,
        mvm: Option<MvmWeights>,
        precision: CnnPrecision,
        threads: usize,
    ) -> Result<Self> {
        if n == 0 || n > crate::cnn::MAX_N {
            return Err(Error::value("n", format!("image size {n} out of range")));
        }
        if !(1..=2).contains(&threads) {
            return Err(Error::value(
                "threads",
                format!("expected 1 or 2, got {threads}"),
            ));
        }
        let mask = Grid::new(n, 1.0).circular_mask(1.0);
        let valid_idx: Vec<usize> = (0..mask.len()).filter(|&i| mask[i]).collect();
        let n_meas = 2 * valid_idx.len();
        let mode = match (&cnn, &mvm) {
            (None, None) => {
                return Err(Error::value(
                    "reconstructor",
                    "needs a CNN model, an MVM or both",
                ))
            }
            (None, Some(_)) => Mode::Mvm,
            (Some(m), _) if m.mode() == CnnMode::Cnn => Mode::Cnn,
            (Some(_), Some(_)) => Mode::CnnMvm,
            (Some(_), None) => {
                return Err(Error::value(
                    "mvm",
                    "this CNN was trained in mode cnn+mvm: give the MVM it was trained with",
                ))
            }
        };
        let mvm = if mode == Mode::Cnn { None } else { mvm };
        if let Some(m) = &cnn {
            if m.n() != n {
                return Err(Error::shape("cnn input size", n, m.n()));
            }
        }
        if let Some(w) = &mvm {
            if w.r.len() != w.n_act * w.n_meas {
                return Err(Error::shape("mvm matrix", w.n_act * w.n_meas, w.r.len()));
            }
            if w.n_meas != n_meas {
                return Err(Error::shape("mvm columns (measurements)", n_meas, w.n_meas));
            }
            if let Some(m) = &cnn {
                if m.num_modes() != w.n_act {
                    return Err(Error::shape("mvm rows (CNN modes)", m.num_modes(), w.n_act));
                }
            }
        }
        let num_modes = match (&cnn, &mvm) {
            (Some(m), _) => m.num_modes(),
            (None, Some(w)) => w.n_act,
            (None, None) => 0,
        };
        if num_modes == 0 {
            return Err(Error::value("reconstructor", "zero modes"));
        }
        let spec = ReconstructorSpec {
            mode,
            n,
            num_modes,
            valid_idx: Arc::new(valid_idx),
            cnn,
            mvm,
            precision,
            threads,
        };
        // Fail now, not in the first build, if e.g. int8 calibration is missing.
        spec.build()?;
        Ok(spec)
    }

    /// The mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }
    /// Image size `n` (the CNN input is `2 x n x n`).
    pub fn n(&self) -> usize {
        self.n
    }
    /// Number of output coefficients.
    pub fn num_modes(&self) -> usize {
        self.num_modes
    }
    /// Length of the valid-pixel measurement vector (`2 n_valid`).
    pub fn num_measurements(&self) -> usize {
        2 * self.valid_idx.len()
    }
    /// CNN arithmetic.
    pub fn precision(&self) -> CnnPrecision {
        self.precision
    }
    /// MVM threads.
    pub fn threads(&self) -> usize {
        self.threads
    }
    /// The CNN, if any.
    pub fn cnn(&self) -> Option<&CnnModel> {
        self.cnn.as_deref()
    }
    /// The MVM weights, if any.
    pub fn mvm(&self) -> Option<&MvmWeights> {
        self.mvm.as_ref()
    }

    /// The same spec with another thread count (closed-loop runs use 1 per run).
    pub fn with_threads(&self, threads: usize) -> Result<Self> {
        if !(1..=2).contains(&threads) {
            return Err(Error::value(
                "threads",
                format!("expected 1 or 2, got {threads}"),
            ));
        }
        let mut s = self.clone();
        s.threads = threads;
        Ok(s)
    }

    /// An independent reconstructor owning all its buffers (allocates; call once per thread).
    pub fn build(&self) -> Result<RealtimeReconstructor> {
        let mvm = match &self.mvm {
            Some(w) => Some(match (&w.factored, self.threads) {
                (Some(f), 1) => MvmEngine::Factored(f.try_clone()?),
                (Some(f), _) => MvmEngine::Worker(Box::new(MvmWorker::new(
                    f.try_clone()?,
                    FastMvmOptions::default().spin,
                )?)),
                (None, _) => MvmEngine::Dense(FastMvm::new(
                    &w.r,
                    w.n_act,
                    w.n_meas,
                    FastMvmOptions {
                        precision: w.precision,
                        threads: self.threads,
                        ..FastMvmOptions::default()
                    },
                )?),
            }),
            None => None,
        };
        let cnn = match (&self.cnn, self.precision) {
            (Some(m), CnnPrecision::Fp32) => Some(Engine::Fp32(Box::new(CnnForward::new(m)))),
            (Some(m), CnnPrecision::Int8) => Some(Engine::Int8(Box::new(CnnInt8Forward::new(m)?))),
            (None, _) => None,
        };
        let n2 = self.n * self.n;
        Ok(RealtimeReconstructor {
            spec: self.clone(),
            mvm,
            cnn,
            map: vec![0.0; 2 * n2],
            vector: vec![0.0; 2 * self.valid_idx.len()],
            cnn_out: vec![0.0; self.num_modes],
        })
    }
}

/// The MVM applier of a reconstructor.
enum MvmEngine {
    Dense(FastMvm),
    Factored(FactoredMvm),
    /// The factored form on a worker thread (2 threads).
    Worker(Box<MvmWorker>),
}

impl MvmEngine {
    fn apply(&mut self, s: &[f32], out: &mut [f32]) -> Result<()> {
        match self {
            MvmEngine::Dense(f) => f.apply(s, out),
            MvmEngine::Factored(f) => f.apply(s, out),
            MvmEngine::Worker(w) => w.apply(s, out),
        }
    }

    /// `apply`, with `work` overlapped by a worker thread (2 threads), else first.
    fn apply_overlapped<T>(
        &mut self,
        s: &[f32],
        out: &mut [f32],
        work: impl FnOnce() -> T,
    ) -> Result<T> {
        match self {
            MvmEngine::Dense(f) => f.apply_overlapped(s, out, work),
            MvmEngine::Factored(f) => {
                let t = work();
                f.apply(s, out).map(|()| t)
            }
            MvmEngine::Worker(w) => w.apply_overlapped(s, out, work),
        }
    }
}

enum Engine {
    Fp32(Box<CnnForward>),
    Int8(Box<CnnInt8Forward>),
}

impl Engine {
    fn forward(&mut self, input: &[f32], out: &mut [f32]) -> Result<()> {
        self.forward_with(input, out, None)
    }

    /// The int8 network shares its fully connected layer through `runner` (fp32: not used).
    fn forward_with(
        &mut self,
        input: &[f32],
        out: &mut [f32],
        runner: Option<&dyn BlockRunner>,
    ) -> Result<()> {
        match self {
            Engine::Fp32(f) => f.forward(input, out),
            Engine::Int8(f) => f.forward_with(input, out, runner),
        }
    }
}

/// A ready-to-run reconstructor; [`RealtimeReconstructor::reconstruct`] allocates nothing.
pub struct RealtimeReconstructor {
    spec: ReconstructorSpec,
    mvm: Option<MvmEngine>,
    cnn: Option<Engine>,
    /// `2 n n` normalised differences (from raw images).
    map: Vec<f32>,
    /// `n_meas` valid-pixel vector.
    vector: Vec<f32>,
    /// `num_modes` CNN output (CNN+MVM).
    cnn_out: Vec<f32>,
}

impl std::fmt::Debug for RealtimeReconstructor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RealtimeReconstructor")
            .field("mode", &self.spec.mode)
            .field("n", &self.spec.n)
            .field("num_modes", &self.spec.num_modes)
            .field("precision", &self.spec.precision)
            .field("threads", &self.spec.threads)
            .finish()
    }
}

impl RealtimeReconstructor {
    /// Its spec.
    pub fn spec(&self) -> &ReconstructorSpec {
        &self.spec
    }

    /// Coefficients (`num_modes`, rad per influence function) from the normalised-difference
    /// map `s` (`2 x n x n`). Non-finite input is an error. No heap allocation.
    pub fn reconstruct(&mut self, s: &[f32], out: &mut [f32]) -> Result<()> {
        let n2 = self.spec.n * self.spec.n;
        if s.len() != 2 * n2 {
            return Err(Error::shape("measurement map", 2 * n2, s.len()));
        }
        if out.len() != self.spec.num_modes {
            return Err(Error::shape("coefficients", self.spec.num_modes, out.len()));
        }
        if s.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite("measurement map"));
        }
        let mut vector = std::mem::take(&mut self.vector);
        if self.mvm.is_some() {
            gather_valid(&self.spec.valid_idx, s, &mut vector);
        }
        let r = self.run(s, &vector, out);
        self.vector = vector;
        r
    }

    /// Coefficients from the four raw pupil images `images` (`4 x n x n`: x+, x-, y+, y-;
    /// intensities or photon counts, finite and >= 0). Pixels outside the valid pupil or with
    /// `I+ + I- = 0` give 0. No heap allocation.
    pub fn reconstruct_images(&mut self, images: &[f32], out: &mut [f32]) -> Result<()> {
        let n2 = self.spec.n * self.spec.n;
        if images.len() != 4 * n2 {
            return Err(Error::shape("pupil images", 4 * n2, images.len()));
        }
        if images.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite("pupil images"));
        }
        if images.iter().any(|&v| v < 0.0) {
            return Err(Error::value("pupil images", "negative intensity"));
        }
        let mut map = std::mem::take(&mut self.map);
        normalized_differences(&self.spec.valid_idx, images, &mut map);
        let r = self.reconstruct(&map, out);
        self.map = map;
        r
    }

    /// The mode-specific arithmetic on a checked map `s` and its valid-pixel vector.
    fn run(&mut self, s: &[f32], vector: &[f32], out: &mut [f32]) -> Result<()> {
        match self.spec.mode {
            Mode::Mvm => self.mvm_apply(vector, out),
            Mode::Cnn => self.cnn_forward(s, out),
            Mode::CnnMvm => {
                let mut nl = std::mem::take(&mut self.cnn_out);
                // With 2 threads the MVM's worker computes `R s` while this thread runs the CNN;
                // the factored MVM's worker then takes blocks of the int8 CNN's fc as well.
                let r = match (&mut self.mvm, &mut self.cnn) {
                    (Some(MvmEngine::Worker(w)), Some(c)) => {
                        let h = w.helper();
                        w.apply_overlapped(vector, out, || c.forward_with(s, &mut nl, Some(&h)))
                            .and_then(|r| r)
                    }
                    (Some(m), Some(c)) => m
                        .apply_overlapped(vector, out, || c.forward(s, &mut nl))
                        .and_then(|r| r),
                    _ => Err(Error::value("reconstructor", "CNN+MVM needs both parts")),
                };
                if r.is_ok() {
                    out.iter_mut().zip(&nl).for_each(|(o, &c)| *o += c);
                }
                self.cnn_out = nl;
                r
            }
        }
    }

    fn mvm_apply(&mut self, vector: &[f32], out: &mut [f32]) -> Result<()> {
        match &mut self.mvm {
            Some(m) => m.apply(vector, out),
            None => Err(Error::value("mvm", "reconstructor has no MVM")),
        }
    }

    fn cnn_forward(&mut self, s: &[f32], out: &mut [f32]) -> Result<()> {
        match &mut self.cnn {
            Some(c) => c.forward(s, out),
            None => Err(Error::value("cnn", "reconstructor has no CNN")),
        }
    }
}

impl Reconstructor for RealtimeReconstructor {
    fn reconstruct(&mut self, input: &LoopInput<'_>, out: &mut [f32]) -> Result<()> {
        if input.vector.len() != self.spec.num_measurements() {
            return Err(Error::shape(
                "measurement vector",
                self.spec.num_measurements(),
                input.vector.len(),
            ));
        }
        let n2 = self.spec.n * self.spec.n;
        if input.map.len() != 2 * n2 {
            return Err(Error::shape("measurement map", 2 * n2, input.map.len()));
        }
        if out.len() != self.spec.num_modes {
            return Err(Error::shape("coefficients", self.spec.num_modes, out.len()));
        }
        self.run(input.map, input.vector, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cnn::random_model_bytes;
    use crate::config::SimConfig;
    use crate::noise::stream_rng;
    use crate::simulator::Simulator;
    use rand::Rng;

    fn small_config() -> SimConfig {
        SimConfig {
            pupil_pixels: 128,
            output_pixels: 16,
            actuators_across: 8,
            ..SimConfig::default()
        }
    }

    fn random_matrix(rows: usize, cols: usize, seed: u64) -> Vec<f32> {
        let mut rng = stream_rng(seed, 0);
        (0..rows * cols)
            .map(|_| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
            .collect()
    }

    fn model(n: usize, m: usize, mode: CnnMode, seed: u64) -> Arc<CnnModel> {
        let bytes = random_model_bytes(n, m, seed, mode, "h", &[], &[]).expect("model bytes");
        Arc::new(CnnModel::from_bytes(&bytes, "test", None).expect("model"))
    }

    fn weights(sim: &Simulator, seed: u64) -> MvmWeights {
        let (na, nm) = (sim.num_actuators(), sim.num_measurements());
        MvmWeights {
            r: Arc::new(random_matrix(na, nm, seed)),
            n_act: na,
            n_meas: nm,
            precision: MvmPrecision::F32,
            factored: None,
        }
    }

    #[test]
    fn modes_combine_as_documented() {
        let sim = Simulator::new(&small_config()).unwrap();
        let n = sim.output_pixels();
        let na = sim.num_actuators();
        let w = weights(&sim, 1);
        let cnn = model(n, na, CnnMode::CnnMvm, 2);
        let spec_mvm =
            ReconstructorSpec::new(n, None, Some(w.clone()), CnnPrecision::Fp32, 1).unwrap();
        assert_eq!(spec_mvm.mode(), Mode::Mvm);
        let spec_both =
            ReconstructorSpec::new(n, Some(cnn.clone()), Some(w.clone()), CnnPrecision::Fp32, 1)
                .unwrap();
        assert_eq!(spec_both.mode(), Mode::CnnMvm);

        let c: Vec<f32> = random_matrix(1, na, 7).iter().map(|v| 0.4 * v).collect();
        let mut ws = sim.workspace();
        let mut map = vec![0f32; sim.map_len()];
        sim.measure_into(&c, None, None, &mut ws, &mut map).unwrap();
        let mut vec_ = vec![0f32; sim.num_measurements()];
        sim.map_to_vector(&map, &mut vec_).unwrap();

        // MVM mode = R s on the valid-pixel vector (f64 reference).
        let mut out = vec![0f32; na];
        spec_mvm
            .build()
            .unwrap()
            .reconstruct(&map, &mut out)
            .unwrap();
        for (i, &o) in out.iter().enumerate() {
            let row = &w.r[i * vec_.len()..(i + 1) * vec_.len()];
            let want: f64 = row
                .iter()
                .zip(&vec_)
                .map(|(&a, &b)| a as f64 * b as f64)
                .sum();
            assert!(
                (o as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()),
                "{i}: {o} vs {want}"
            );
        }
        // CNN+MVM = MVM + CNN forward.
        let mut nl = vec![0f32; na];
        CnnForward::new(&cnn).forward(&map, &mut nl).unwrap();
        let mut both = vec![0f32; na];
        spec_both
            .build()
            .unwrap()
            .reconstruct(&map, &mut both)
            .unwrap();
        for i in 0..na {
            assert!((both[i] - out[i] - nl[i]).abs() <= 1e-5 * (1.0 + both[i].abs()));
        }
        // CNN-only ignores the MVM.
        let cnn_only = model(n, na, CnnMode::Cnn, 2);
        let spec_cnn =
            ReconstructorSpec::new(n, Some(cnn_only), Some(w), CnnPrecision::Fp32, 1).unwrap();
        assert_eq!(spec_cnn.mode(), Mode::Cnn);
        let mut o2 = vec![0f32; na];
        spec_cnn
            .build()
            .unwrap()
            .reconstruct(&map, &mut o2)
            .unwrap();
        assert_eq!(
            o2, nl,
            "same weights (seed 2) in cnn mode give the CNN output alone"
        );
    }

    #[test]
    fn int8_and_two_threads_agree_with_fp32() {
        use crate::cnn::random_model_bytes_calibrated;
        let sim = Simulator::new(&small_config()).unwrap();
        let n = sim.output_pixels();
        let na = sim.num_actuators();
        let bytes = random_model_bytes_calibrated(n, na, 4, CnnMode::CnnMvm, "h", 8).unwrap();
        let cnn = Arc::new(CnnModel::from_bytes(&bytes, "test", None).unwrap());
        let w = weights(&sim, 5);
        let c: Vec<f32> = random_matrix(1, na, 8).iter().map(|v| 0.6 * v).collect();
        let mut ws = sim.workspace();
        let mut map = vec![0f32; sim.map_len()];
        sim.measure_into(&c, None, None, &mut ws, &mut map).unwrap();
        let run = |prec, threads| {
            let spec = ReconstructorSpec::new(n, Some(cnn.clone()), Some(w.clone()), prec, threads)
                .unwrap();
            let mut rec = spec.build().unwrap();
            let mut out = vec![0f32; na];
            // Several calls: the 2-thread worker must give the same result every time.
            for _ in 0..3 {
                rec.reconstruct(&map, &mut out).unwrap();
            }
            out
        };
        let f1 = run(CnnPrecision::Fp32, 1);
        let f2 = run(CnnPrecision::Fp32, 2);
        assert_eq!(
            f1, f2,
            "the overlapped 2-thread CNN+MVM is the same arithmetic"
        );
        let i1 = run(CnnPrecision::Int8, 1);
        assert_eq!(i1, run(CnnPrecision::Int8, 2));
        let err: f64 = f1
            .iter()
            .zip(&i1)
            .map(|(&a, &b)| ((a - b) as f64).powi(2))
            .sum();
        let pow: f64 = f1.iter().map(|&a| (a as f64).powi(2)).sum();
        let rel = (err / pow).sqrt();
        assert!(rel < 0.05 && rel > 0.0, "int8 vs fp32 relative RMS {rel}");
        // No calibration in the file: int8 is refused at construction.
        let plain = model(n, na, CnnMode::CnnMvm, 4);
        assert!(ReconstructorSpec::new(n, Some(plain), Some(w), CnnPrecision::Int8, 1).is_err());
    }

    #[test]
    fn raw_images_give_the_simulators_differences() {
        let sim = Simulator::new(&small_config()).unwrap();
        let n = sim.output_pixels();
        let spec =
            ReconstructorSpec::new(n, None, Some(weights(&sim, 3)), CnnPrecision::Fp32, 1).unwrap();
        let mut rec = spec.build().unwrap();
        let c: Vec<f32> = random_matrix(1, sim.num_actuators(), 9)
            .iter()
            .map(|v| 0.8 * v)
            .collect();
        let mut ws = sim.workspace();
        let mut phase = vec![0f32; sim.pupil_pixels() * sim.pupil_pixels()];
        sim.dm_phase_into(&c, &mut phase).unwrap();
        sim.pupil_images(&phase, &mut ws).unwrap();
        let mut images = ws.images.clone();
        let mut rng = stream_rng(5, 1);
        sim.add_photon_noise(&mut images, 1e5, &mut rng);
        let mut map = vec![0f32; sim.map_len()];
        sim.normalized_differences(&images, &mut map).unwrap();
        let (mut a, mut b) = (
            vec![0f32; sim.num_actuators()],
            vec![0f32; sim.num_actuators()],
        );
        rec.reconstruct(&map, &mut a).unwrap();
        rec.reconstruct_images(&images, &mut b).unwrap();
        assert_eq!(a, b);
        // Dark frame: zero flux everywhere gives zero differences, hence zero output.
        let dark = vec![0f32; images.len()];
        rec.reconstruct_images(&dark, &mut b).unwrap();
        assert!(b.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn bad_input_is_an_error() {
        let sim = Simulator::new(&small_config()).unwrap();
        let n = sim.output_pixels();
        let na = sim.num_actuators();
        let w = weights(&sim, 4);
        assert!(ReconstructorSpec::new(n, None, None, CnnPrecision::Fp32, 1).is_err());
        assert!(ReconstructorSpec::new(n, None, Some(w.clone()), CnnPrecision::Fp32, 3).is_err());
        assert!(
            ReconstructorSpec::new(n + 2, None, Some(w.clone()), CnnPrecision::Fp32, 1).is_err()
        );
        let cnn = model(n, na, CnnMode::CnnMvm, 2);
        assert!(ReconstructorSpec::new(n, Some(cnn.clone()), None, CnnPrecision::Fp32, 1).is_err());
        let wrong_modes = model(n, na + 1, CnnMode::CnnMvm, 2);
        assert!(ReconstructorSpec::new(
            n,
            Some(wrong_modes),
            Some(w.clone()),
            CnnPrecision::Fp32,
            1
        )
        .is_err());
        let spec = ReconstructorSpec::new(n, Some(cnn), Some(w), CnnPrecision::Fp32, 1).unwrap();
        let mut rec = spec.build().unwrap();
        let mut out = vec![0f32; na];
        let mut map = vec![0f32; 2 * n * n];
        assert!(rec.reconstruct(&map[1..], &mut out).is_err());
        assert!(rec.reconstruct(&map, &mut out[1..]).is_err());
        map[7] = f32::NAN;
        assert!(matches!(
            rec.reconstruct(&map, &mut out),
            Err(Error::NonFinite(_))
        ));
        let mut images = vec![1f32; 4 * n * n];
        images[3] = -1.0;
        assert!(rec.reconstruct_images(&images, &mut out).is_err());
        images[3] = f32::INFINITY;
        assert!(rec.reconstruct_images(&images, &mut out).is_err());
    }

    /// The small simulator's MVM (alpha 0.1) and its weights with the factored form.
    fn factored_weights(sim: &Simulator) -> (crate::mvm::Mvm, Arc<FactoredMvm>, MvmWeights) {
        use crate::mvm::{simulator_interaction_matrix, FactoredOptions, Mvm};
        let mvm = Mvm::with_alpha(simulator_interaction_matrix(sim, 0.3).unwrap(), 0.1).unwrap();
        let fact = Arc::new(mvm.factored(None, FactoredOptions::default()).unwrap());
        let w = MvmWeights {
            r: Arc::new(mvm.r_row_major()),
            n_act: sim.num_actuators(),
            n_meas: sim.num_measurements(),
            precision: MvmPrecision::F32,
            factored: Some(fact.clone()),
        };
        (mvm, fact, w)
    }

    #[test]
    fn factored_mvm_is_used_on_one_and_two_threads() {
        let sim = Simulator::new(&small_config()).unwrap();
        let (n, na, nm) = (
            sim.output_pixels(),
            sim.num_actuators(),
            sim.num_measurements(),
        );
        let (mvm, fact, w) = factored_weights(&sim);
        let c: Vec<f32> = (0..na).map(|i| 0.05 * ((i * 7) % 5) as f32 - 0.1).collect();
        let mut ws = sim.workspace();
        let mut map = vec![0f32; sim.map_len()];
        sim.measure_into(&c, None, None, &mut ws, &mut map).unwrap();
        let mut v = vec![0f32; nm];
        sim.map_to_vector(&map, &mut v).unwrap();
        let (mut want_f, mut want_d) = (vec![0f32; na], vec![0f32; na]);
        fact.apply(&v, &mut want_f).unwrap();
        mvm.reconstruct(&v, &mut want_d).unwrap();
        let cnn = model(n, na, CnnMode::CnnMvm, 3);
        let mut cnn_out = vec![0f32; na];
        CnnForward::new(&cnn).forward(&map, &mut cnn_out).unwrap();
        for (threads, want) in [(1, &want_f), (2, &want_f)] {
            let spec =
                ReconstructorSpec::new(n, None, Some(w.clone()), CnnPrecision::Fp32, threads)
                    .unwrap();
            let mut out = vec![0f32; na];
            spec.build().unwrap().reconstruct(&map, &mut out).unwrap();
            assert_eq!(&out, want, "MVM, {threads} threads");
            let spec = ReconstructorSpec::new(
                n,
                Some(cnn.clone()),
                Some(w.clone()),
                CnnPrecision::Fp32,
                threads,
            )
            .unwrap();
            spec.build().unwrap().reconstruct(&map, &mut out).unwrap();
            let sum: Vec<f32> = want.iter().zip(&cnn_out).map(|(a, b)| a + b).collect();
            assert_eq!(out, sum, "CNN+MVM, {threads} threads");
        }
        // The two forms agree to the factored form's tolerance.
        let e: f32 = want_f
            .iter()
            .zip(&want_d)
            .map(|(a, b)| (a - b).powi(2))
            .sum();
        let nrm: f32 = want_d.iter().map(|b| b * b).sum();
        assert!((e / nrm).sqrt() < 1e-3);
    }

    /// int8 CNN+MVM with the factored MVM: on 2 threads the worker computes the MVM and takes
    /// blocks of conv3..conv5 and the fc; the result has the bits of the 1-thread one, call
    /// after call.
    #[test]
    fn int8_cnn_mvm_shares_layers_with_the_worker_bit_identically() {
        use crate::cnn::random_model_bytes_calibrated;
        let sim = Simulator::new(&small_config()).unwrap();
        let (n, na) = (sim.output_pixels(), sim.num_actuators());
        let (_, _, w) = factored_weights(&sim);
        let bytes = random_model_bytes_calibrated(n, na, 4, CnnMode::CnnMvm, "h", 8).unwrap();
        let cnn = Arc::new(CnnModel::from_bytes(&bytes, "test", None).unwrap());
        let build = |threads| {
            ReconstructorSpec::new(
                n,
                Some(cnn.clone()),
                Some(w.clone()),
                CnnPrecision::Int8,
                threads,
            )
            .unwrap()
            .build()
            .unwrap()
        };
        let (mut r1, mut r2) = (build(1), build(2));
        assert!(matches!(r2.mvm, Some(MvmEngine::Worker(_))));
        let mut ws = sim.workspace();
        let mut map = vec![0f32; sim.map_len()];
        let (mut o1, mut o2) = (vec![0f32; na], vec![0f32; na]);
        for k in 0..40 {
            let c: Vec<f32> = random_matrix(1, na, 100 + k)
                .iter()
                .map(|v| 0.6 * v)
                .collect();
            sim.measure_into(&c, None, None, &mut ws, &mut map).unwrap();
            r1.reconstruct(&map, &mut o1).unwrap();
            r2.reconstruct(&map, &mut o2).unwrap();
            assert_eq!(o1, o2, "frame {k}");
            if k % 10 == 9 {
                // Let the worker park: the caller then does everything.
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
        }
    }

    #[test]
    fn loop_with_mvm_spec_matches_the_plain_mvm_loop() {
        use crate::closed_loop::LoopRunner;
        let cfg = SimConfig {
            iterations: 20,
            ..small_config()
        };
        let sim = Simulator::new(&cfg).unwrap();
        let w = weights(&sim, 6);
        let w = MvmWeights {
            r: Arc::new(w.r.iter().map(|v| v * 1e-3).collect()),
            ..w
        };
        let runner = LoopRunner::new(&sim, &cfg, Some(1e6)).unwrap();
        let spec = ReconstructorSpec::new(
            cfg.output_pixels,
            None,
            Some(w.clone()),
            CnnPrecision::Fp32,
            1,
        )
        .unwrap();
        let mut rec = spec.build().unwrap();
        let a = runner.run(&mut rec, 3, 0).unwrap();
        struct Plain(FastMvm);
        impl Reconstructor for Plain {
            fn reconstruct(&mut self, i: &LoopInput<'_>, out: &mut [f32]) -> Result<()> {
                self.0.apply(i.vector, out)
            }
        }
        let mut plain =
            Plain(FastMvm::new(&w.r, w.n_act, w.n_meas, FastMvmOptions::default()).unwrap());
        let b = runner.run(&mut plain, 3, 0).unwrap();
        assert_eq!(a.strehl, b.strehl);
    }
}
