//! Thin PyO3 binding of `nlwfs-core`: numpy in, numpy out, the GIL released during heavy calls.
//!
//! The public Python API lives in `python/nlwfs/`; this module (`nlwfs._native`) takes
//! C-contiguous float32 arrays whose shapes the Python layer has already checked, and checks them
//! again (the core returns errors; nothing here panics on bad input).

use nlwfs_core::closed_loop::{
    LoopInput, LoopRunner, LoopTrace, OracleReconstructor, Reconstructor,
};
use nlwfs_core::mvm::{Applier, ApplyKind, CalibrationOptions, Precision};
use nlwfs_core::noise::stream_rng;
use nlwfs_core::reconstructor::{
    CnnPrecision, MvmWeights, RealtimeReconstructor, ReconstructorSpec,
};
use nlwfs_core::{Error, SimConfig};
use numpy::ndarray::{Array2, Array3, Array4};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArray4, PyReadonlyArrayDyn, PyUntypedArrayMethods,
};
use pyo3::exceptions::{PyFileNotFoundError, PyOSError, PyValueError};
use pyo3::prelude::*;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

fn to_py(e: Error) -> PyErr {
    match e {
        Error::Io { ref source, .. } if source.kind() == std::io::ErrorKind::NotFound => {
            PyFileNotFoundError::new_err(e.to_string())
        }
        Error::Io { .. } => PyOSError::new_err(e.to_string()),
        Error::Cancelled => pyo3::exceptions::PyKeyboardInterrupt::new_err(e.to_string()),
        _ => PyValueError::new_err(e.to_string()),
    }
}

fn slice<'a, T: numpy::Element>(a: &'a PyReadonlyArrayDyn<'_, T>, name: &str) -> PyResult<&'a [T]> {
    a.as_slice().map_err(|_| {
        PyValueError::new_err(format!(
            "`{name}` must be a C-contiguous {} array",
            std::any::type_name::<T>()
        ))
    })
}

fn check_shape<T: numpy::Element>(
    a: &PyReadonlyArrayDyn<'_, T>,
    name: &str,
    expected: &[usize],
) -> PyResult<()> {
    if a.shape() != expected {
        return Err(PyValueError::new_err(format!(
            "`{name}` must have shape {expected:?}, got {:?}",
            a.shape()
        )));
    }
    Ok(())
}

/// `a` as a slice, after checking that its shape is `expected`.
fn shaped<'a, T: numpy::Element>(
    a: &'a PyReadonlyArrayDyn<'_, T>,
    name: &str,
    expected: &[usize],
) -> PyResult<&'a [T]> {
    check_shape(a, name, expected)?;
    slice(a, name)
}

/// A pupil phase as given from Python.
enum Phase<'a> {
    F32(&'a [f32]),
    F64(&'a [f64]),
}

/// The simulated DM + g-ODWFS + photon-noise system of one configuration.
#[pyclass(frozen, module = "nlwfs._native")]
struct Simulator {
    sim: nlwfs_core::Simulator,
    ws: Mutex<nlwfs_core::Workspace>,
}

#[pymethods]
impl Simulator {
    #[new]
    fn new(py: Python<'_>, config_json: &str) -> PyResult<Self> {
        let cfg = SimConfig::from_json(config_json).map_err(to_py)?;
        let sim = py
            .detach(|| nlwfs_core::Simulator::new(&cfg))
            .map_err(to_py)?;
        let ws = Mutex::new(sim.workspace());
        Ok(Simulator { sim, ws })
    }

    #[getter]
    fn num_actuators(&self) -> usize {
        self.sim.num_actuators()
    }

    #[getter]
    fn num_measurements(&self) -> usize {
        self.sim.num_measurements()
    }

    #[getter]
    fn config_json(&self) -> String {
        self.sim.config().to_json()
    }

    #[getter]
    fn pupil_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        let n = self.sim.pupil_pixels();
        Array2::from_shape_vec((n, n), self.sim.pupil_mask().to_vec())
            .expect("mask shape")
            .into_pyarray(py)
    }

    #[getter]
    fn valid_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<bool>> {
        let n = self.sim.output_pixels();
        Array2::from_shape_vec((n, n), self.sim.valid_mask().to_vec())
            .expect("mask shape")
            .into_pyarray(py)
    }

    #[getter]
    fn actuator_positions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let p = self.sim.dm().positions();
        let v: Vec<f64> = p.iter().flat_map(|&(x, y)| [x, y]).collect();
        Array2::from_shape_vec((p.len(), 2), v)
            .expect("positions shape")
            .into_pyarray(py)
    }

    /// DM phase (rad) on the pupil grid for coefficients `(n_act,)`.
    fn dm_phase<'py>(
        &self,
        py: Python<'py>,
        coeffs: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        check_shape(&coeffs, "coeffs", &[self.sim.num_actuators()])?;
        let c = slice(&coeffs, "coeffs")?;
        let n = self.sim.pupil_pixels();
        let mut out = vec![0f32; n * n];
        py.detach(|| self.sim.dm_phase_into(c, &mut out))
            .map_err(to_py)?;
        let out: Vec<f64> = out.into_iter().map(f64::from).collect();
        Ok(Array2::from_shape_vec((n, n), out)
            .expect("phase shape")
            .into_pyarray(py))
    }

    /// Pupil images (x+, x-, y+, y-) as fractions of the input light, `(4, n_out, n_out)`.
    fn pupil_images<'py>(
        &self,
        py: Python<'py>,
        phase: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let n = self.sim.pupil_pixels();
        check_shape(&phase, "phase", &[n, n])?;
        let ph = slice(&phase, "phase")?;
        let no = self.sim.output_pixels();
        let img = py.detach(|| -> nlwfs_core::Result<Vec<f64>> {
            let mut ws = self
                .ws
                .lock()
                .map_err(|_| Error::value("workspace", "poisoned"))?;
            self.sim.pupil_images(ph, &mut ws)?;
            Ok(ws.images.iter().map(|&v| v as f64).collect())
        });
        let img = img.map_err(to_py)?;
        Ok(Array3::from_shape_vec((4, no, no), img)
            .expect("images shape")
            .into_pyarray(py))
    }

    /// Normalised differences `(2, n_out, n_out)` of a pupil phase `(n, n)` (rad), float32 or
    /// float64 (converted to float32 in Rust, with the GIL released).
    #[pyo3(signature = (phase, photons=None, seed=0))]
    fn measure_phase<'py>(
        &self,
        py: Python<'py>,
        phase: &Bound<'py, PyAny>,
        photons: Option<f64>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let n = self.sim.pupil_pixels();
        let no = self.sim.output_pixels();
        let mut out = vec![0f32; self.sim.map_len()];
        let run = |ph: Phase<'_>, out: &mut [f32]| -> nlwfs_core::Result<()> {
            let mut ws = self
                .ws
                .lock()
                .map_err(|_| Error::value("workspace", "poisoned"))?;
            let mut rng = stream_rng(seed, 0);
            match ph {
                Phase::F32(p) => {
                    self.sim
                        .measure_phase_into(p, photons, Some(&mut rng), &mut ws, out)
                }
                Phase::F64(p) => {
                    self.sim
                        .measure_phase_f64_into(p, photons, Some(&mut rng), &mut ws, out)
                }
            }
        };
        if let Ok(p) = phase.extract::<PyReadonlyArrayDyn<'py, f64>>() {
            let ph = Phase::F64(shaped(&p, "phase", &[n, n])?);
            py.detach(|| run(ph, &mut out))
        } else {
            let p: PyReadonlyArrayDyn<'py, f32> = phase.extract()?;
            let ph = Phase::F32(shaped(&p, "phase", &[n, n])?);
            py.detach(|| run(ph, &mut out))
        }
        .map_err(to_py)?;
        Ok(Array3::from_shape_vec((2, no, no), out)
            .expect("map shape")
            .into_pyarray(py))
    }

    /// Normalised differences `(2, n_out, n_out)` of the DM shape `coeffs` `(n_act,)`, on the
    /// calling thread with the simulator's workspace (noise stream 0 of `seed`, as sample 0 of
    /// `measure_batch`).
    #[pyo3(signature = (coeffs, photons=None, seed=0))]
    fn measure<'py>(
        &self,
        py: Python<'py>,
        coeffs: PyReadonlyArrayDyn<'py, f32>,
        photons: Option<f64>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let c = shaped(&coeffs, "coeffs", &[self.sim.num_actuators()])?;
        let no = self.sim.output_pixels();
        let mut out = vec![0f32; self.sim.map_len()];
        py.detach(|| -> nlwfs_core::Result<()> {
            let mut ws = self
                .ws
                .lock()
                .map_err(|_| Error::value("workspace", "poisoned"))?;
            let mut rng = stream_rng(seed, 0);
            self.sim
                .measure_into(c, photons, Some(&mut rng), &mut ws, &mut out)
        })
        .map_err(to_py)?;
        Ok(Array3::from_shape_vec((2, no, no), out)
            .expect("map shape")
            .into_pyarray(py))
    }

    /// Normalised differences `(B, 2, n_out, n_out)` for DM coefficients `(B, n_act)`, on all
    /// cores; sample `b` uses noise stream `first_index + b` of `seed`.
    #[pyo3(signature = (coeffs, photons=None, seed=0, first_index=0, extra_phase=None))]
    fn measure_batch<'py>(
        &self,
        py: Python<'py>,
        coeffs: PyReadonlyArrayDyn<'py, f32>,
        photons: Option<f64>,
        seed: u64,
        first_index: u64,
        extra_phase: Option<PyReadonlyArrayDyn<'py, f32>>,
    ) -> PyResult<Bound<'py, PyArray4<f32>>> {
        let na = self.sim.num_actuators();
        let shape = coeffs.shape().to_vec();
        if shape.len() != 2 || shape[1] != na {
            return Err(PyValueError::new_err(format!(
                "`coeffs` must have shape (B, {na}), got {shape:?}"
            )));
        }
        let c = slice(&coeffs, "coeffs")?;
        let b = shape[0];
        let no = self.sim.output_pixels();
        let n = self.sim.pupil_pixels();
        let extra = match &extra_phase {
            Some(e) => {
                check_shape(e, "extra_phase", &[b, n, n])?;
                Some(slice(e, "extra_phase")?)
            }
            None => None,
        };
        let mut out = vec![0f32; b * self.sim.map_len()];
        py.detach(|| {
            self.sim
                .measure_batch_with(c, extra, photons, seed, first_index, &mut out)
        })
        .map_err(to_py)?;
        Ok(Array4::from_shape_vec((b, 2, no, no), out)
            .expect("batch shape")
            .into_pyarray(py))
    }

    /// Measurement vectors `(..., n_meas)` from maps `(..., 2, n_out, n_out)`.
    fn map_to_vector<'py>(
        &self,
        py: Python<'py>,
        maps: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let ml = self.sim.map_len();
        let m = slice(&maps, "maps")?;
        if m.len() % ml != 0 {
            return Err(PyValueError::new_err(format!(
                "`maps` must hold whole (2, n_out, n_out) maps, got shape {:?}",
                maps.shape()
            )));
        }
        let b = m.len() / ml;
        let nm = self.sim.num_measurements();
        let mut out = vec![0f32; b * nm];
        for (src, dst) in m.chunks(ml).zip(out.chunks_mut(nm)) {
            self.sim.map_to_vector(src, dst).map_err(to_py)?;
        }
        Ok(Array2::from_shape_vec((b, nm), out)
            .expect("vector shape")
            .into_pyarray(py))
    }

    /// Maps `(B, 2, n_out, n_out)` from measurement vectors `(B, n_meas)`.
    fn vector_to_map<'py>(
        &self,
        py: Python<'py>,
        vectors: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray4<f32>>> {
        let nm = self.sim.num_measurements();
        let v = slice(&vectors, "vectors")?;
        if v.len() % nm != 0 {
            return Err(PyValueError::new_err(format!(
                "`vectors` must hold whole ({nm},) vectors, got shape {:?}",
                vectors.shape()
            )));
        }
        let b = v.len() / nm;
        let ml = self.sim.map_len();
        let no = self.sim.output_pixels();
        let mut out = vec![0f32; b * ml];
        for (src, dst) in v.chunks(nm).zip(out.chunks_mut(ml)) {
            self.sim.vector_to_map(src, dst).map_err(to_py)?;
        }
        Ok(Array4::from_shape_vec((b, 2, no, no), out)
            .expect("map shape")
            .into_pyarray(py))
    }
}

/// A precision name parsed by the core (`ApplyKind`'s `FromStr`), as a `ValueError`.
fn precision(name: &str) -> PyResult<ApplyKind> {
    name.parse::<ApplyKind>().map_err(to_py)
}

/// The linear MVM reconstructor (interaction matrix, Tikhonov inverse, fast apply).
#[pyclass(frozen, module = "nlwfs._native")]
struct Mvm {
    mvm: nlwfs_core::mvm::Mvm,
    fast: Applier,
}

impl Mvm {
    fn wrap(mvm: nlwfs_core::mvm::Mvm, kind: ApplyKind, threads: usize) -> PyResult<Self> {
        let fast = Applier::build(&mvm, kind, threads).map_err(to_py)?;
        Ok(Mvm { mvm, fast })
    }
}

#[pymethods]
impl Mvm {
    /// Calibrate against a simulator: push-pull interaction matrix and the alpha sweep.
    #[staticmethod]
    #[pyo3(signature = (sim, photons, seed, n_val, rms_lo, rms_hi, push_rad, alphas=None))]
    fn calibrate(
        py: Python<'_>,
        sim: &Simulator,
        photons: Option<f64>,
        seed: u64,
        n_val: usize,
        rms_lo: f64,
        rms_hi: f64,
        push_rad: f64,
        alphas: Option<Vec<f64>>,
    ) -> PyResult<Self> {
        let opts = CalibrationOptions {
            push_rad,
            photons,
            n_val,
            rms_range: (rms_lo, rms_hi),
            alphas: alphas.unwrap_or_else(nlwfs_core::mvm::default_alphas),
            seed,
        };
        let mvm = py
            .detach(|| nlwfs_core::mvm::calibrate(&sim.sim, &opts))
            .map_err(to_py)?;
        Self::wrap(mvm, ApplyKind::Dense(Precision::F32), 1)
    }

    /// Build from an interaction matrix `(n_meas, n_act)` and a given alpha, applied at
    /// `precision` (as in `load`; one thread).
    #[staticmethod]
    #[pyo3(signature = (a, alpha, config_json, precision="fp32"))]
    fn from_interaction_matrix(
        py: Python<'_>,
        a: PyReadonlyArrayDyn<'_, f32>,
        alpha: f64,
        config_json: &str,
        precision: &str,
    ) -> PyResult<Self> {
        let prec = self::precision(precision)?;
        let cfg = SimConfig::from_json(config_json).map_err(to_py)?;
        let shape = a.shape().to_vec();
        if shape.len() != 2 {
            return Err(PyValueError::new_err(
                "`a` must be a 2-D (n_meas, n_act) array",
            ));
        }
        let v = a
            .as_slice()
            .map_err(|_| PyValueError::new_err("`a` must be C-contiguous"))?;
        let m = nlwfs_core::mvm::mat_from_row_major(v, shape[0], shape[1]).map_err(to_py)?;
        let mvm = py
            .detach(|| nlwfs_core::mvm::Mvm::with_alpha(m, alpha))
            .map_err(to_py)?
            .with_config(&cfg);
        py.detach(|| Self::wrap(mvm, prec, 1))
    }

    /// Load a saved MVM; refuses a file made for another config when `config_json` is given.
    #[staticmethod]
    #[pyo3(signature = (path, config_json=None, precision="fp32", threads=1))]
    fn load(
        py: Python<'_>,
        path: &str,
        config_json: Option<&str>,
        precision: &str,
        threads: usize,
    ) -> PyResult<Self> {
        let expected = config_json
            .map(SimConfig::from_json)
            .transpose()
            .map_err(to_py)?;
        let prec = self::precision(precision)?;
        py.detach(|| -> nlwfs_core::Result<Self> {
            let mvm = nlwfs_core::mvm::Mvm::load(path, expected.as_ref())?;
            let fast = Applier::build(&mvm, prec, threads)?;
            Ok(Mvm { mvm, fast })
        })
        .map_err(to_py)
    }

    fn save(&self, py: Python<'_>, path: &str) -> PyResult<()> {
        py.detach(|| self.mvm.save(path)).map_err(to_py)
    }

    #[getter]
    fn alpha(&self) -> f64 {
        self.mvm.alpha()
    }
    #[getter]
    fn num_actuators(&self) -> usize {
        self.mvm.n_act()
    }
    #[getter]
    fn num_measurements(&self) -> usize {
        self.mvm.n_meas()
    }
    #[getter]
    fn config_json(&self) -> Option<String> {
        self.mvm.config_json().map(str::to_string)
    }
    #[getter]
    fn precision(&self) -> &'static str {
        self.fast.kind().as_str()
    }
    #[getter]
    fn threads(&self) -> usize {
        self.fast.threads()
    }
    /// Bytes of stored matrices the applier reads per call.
    #[getter]
    fn weight_bytes(&self) -> usize {
        self.fast.weight_bytes()
    }

    /// Reconstruction matrix R `(n_act, n_meas)` float32 (a copy).
    #[getter]
    fn matrix<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        Array2::from_shape_vec(
            (self.mvm.n_act(), self.mvm.n_meas()),
            self.mvm.r_row_major(),
        )
        .expect("R shape")
        .into_pyarray(py)
    }

    /// Interaction matrix A `(n_meas, n_act)` float64 (a copy).
    #[getter]
    fn interaction_matrix<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let a = self.mvm.a();
        Array2::from_shape_fn((a.nrows(), a.ncols()), |(i, j)| a[(i, j)]).into_pyarray(py)
    }

    /// The alpha sweep: (alphas, mean squared coefficient errors), or None.
    #[getter]
    fn sweep(&self) -> Option<(Vec<f64>, Vec<f64>)> {
        self.mvm.sweep().map(|s| (s.alphas.clone(), s.mse.clone()))
    }

    /// `c_hat = R s` for vectors `(B, n_meas)` float32 -> `(B, n_act)`.
    fn apply<'py>(
        &self,
        py: Python<'py>,
        s: PyReadonlyArrayDyn<'py, f32>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let nm = self.mvm.n_meas();
        let na = self.mvm.n_act();
        let v = slice(&s, "s")?;
        if v.len() % nm != 0 {
            return Err(PyValueError::new_err(format!(
                "`s` must hold whole ({nm},) measurement vectors, got shape {:?}",
                s.shape()
            )));
        }
        let b = v.len() / nm;
        let mut out = vec![0f32; b * na];
        py.detach(|| -> nlwfs_core::Result<()> {
            for (x, o) in v.chunks(nm).zip(out.chunks_mut(na)) {
                self.fast.apply(x, o)?;
            }
            Ok(())
        })
        .map_err(to_py)?;
        Ok(Array2::from_shape_vec((b, na), out)
            .expect("c shape")
            .into_pyarray(py))
    }
}

/// The real-time reconstructor (MVM, CNN or CNN+MVM) of `nlwfs_core::reconstructor`.
#[pyclass(frozen, name = "Reconstructor", module = "nlwfs._native")]
struct PyRealtime {
    spec: ReconstructorSpec,
    rec: Mutex<RealtimeReconstructor>,
    metadata: HashMap<String, String>,
}

#[pymethods]
impl PyRealtime {
    /// `n`: image size; `model_path`: an exported CNN (safetensors) or None; `mvm`: an
    /// `_native.Mvm` or None; `precision`: "fp32" | "int8" (the CNN's); `threads`: 1 or 2.
    #[new]
    #[pyo3(signature = (n, model_path, mvm, precision = "fp32", threads = 1))]
    fn new(
        py: Python<'_>,
        n: usize,
        model_path: Option<std::path::PathBuf>,
        mvm: Option<Bound<'_, Mvm>>,
        precision: &str,
        threads: usize,
    ) -> PyResult<Self> {
        let precision = CnnPrecision::parse(precision).map_err(to_py)?;
        let weights = match mvm {
            Some(m) => {
                let m = m.get();
                let factored = match m.fast.factored() {
                    Some(f) => Some(Arc::new(f.try_clone().map_err(to_py)?)),
                    None => None,
                };
                Some(MvmWeights {
                    r: Arc::new(m.mvm.r_row_major()),
                    n_act: m.mvm.n_act(),
                    n_meas: m.mvm.n_meas(),
                    precision: m.fast.dense_precision(),
                    factored,
                })
            }
            None => None,
        };
        let (spec, metadata) = py
            .detach(|| -> nlwfs_core::Result<_> {
                let model = match model_path {
                    Some(p) => Some(Arc::new(nlwfs_core::cnn::CnnModel::load(p, None)?)),
                    None => None,
                };
                let metadata = model
                    .as_ref()
                    .map(|m| m.metadata().clone())
                    .unwrap_or_default();
                let spec = ReconstructorSpec::new(n, model, weights, precision, threads)?;
                Ok((spec, metadata))
            })
            .map_err(to_py)?;
        let rec = Mutex::new(spec.build().map_err(to_py)?);
        Ok(PyRealtime {
            spec,
            rec,
            metadata,
        })
    }

    #[getter]
    fn mode(&self) -> &'static str {
        self.spec.mode().as_str()
    }
    #[getter]
    fn n(&self) -> usize {
        self.spec.n()
    }
    #[getter]
    fn num_modes(&self) -> usize {
        self.spec.num_modes()
    }
    #[getter]
    fn num_measurements(&self) -> usize {
        self.spec.num_measurements()
    }
    #[getter]
    fn precision(&self) -> &'static str {
        self.spec.precision().as_str()
    }
    #[getter]
    fn threads(&self) -> usize {
        self.spec.threads()
    }
    #[getter]
    fn metadata(&self) -> HashMap<String, String> {
        self.metadata.clone()
    }

    /// Coefficients `(B, M)` for `B` frames: normalised differences `(B, 2, n, n)`
    /// (`images=False`) or raw pupil images `(B, 4, n, n)` (`images=True`).
    #[pyo3(signature = (frames, images = false))]
    fn reconstruct<'py>(
        &self,
        py: Python<'py>,
        frames: PyReadonlyArrayDyn<'py, f32>,
        images: bool,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let n = self.spec.n();
        let per = if images { 4 } else { 2 } * n * n;
        let v = slice(&frames, "frames")?;
        if v.len() % per != 0 || v.is_empty() {
            return Err(PyValueError::new_err(format!(
                "`frames` must hold whole ({}, {n}, {n}) frames, got shape {:?}",
                if images { 4 } else { 2 },
                frames.shape()
            )));
        }
        let b = v.len() / per;
        let m = self.spec.num_modes();
        let mut out = vec![0f32; b * m];
        py.detach(|| -> nlwfs_core::Result<()> {
            let mut rec = self
                .rec
                .lock()
                .map_err(|_| Error::value("reconstructor", "poisoned by an earlier panic"))?;
            for (x, o) in v.chunks(per).zip(out.chunks_mut(m)) {
                if images {
                    rec.reconstruct_images(x, o)?;
                } else {
                    rec.reconstruct(x, o)?;
                }
            }
            Ok(())
        })
        .map_err(to_py)?;
        Ok(Array2::from_shape_vec((b, m), out)
            .expect("c shape")
            .into_pyarray(py))
    }
}

/// Validate an exported CNN file and return its metadata.
#[pyfunction]
fn cnn_metadata(py: Python<'_>, path: std::path::PathBuf) -> PyResult<HashMap<String, String>> {
    py.detach(|| nlwfs_core::cnn::CnnModel::load(path, None).map(|m| m.metadata().clone()))
        .map_err(to_py)
}

/// A Python callable `f(map: (2, m, m) float32) -> (n_act,) float32` as a loop reconstructor.
/// The exception it raises is kept in `raised`, so that `closed_loop` re-raises it as it was
/// (a `KeyboardInterrupt` or `SystemExit` stays one; issue #27, item 7).
struct PyReconstructor {
    f: Py<PyAny>,
    n_out: usize,
    raised: Arc<Mutex<Option<PyErr>>>,
}

impl Reconstructor for PyReconstructor {
    fn reconstruct(&mut self, input: &LoopInput<'_>, out: &mut [f32]) -> nlwfs_core::Result<()> {
        Python::attach(|py| -> PyResult<()> {
            let no = self.n_out;
            let arr = Array3::from_shape_vec((2, no, no), input.map.to_vec())
                .expect("map shape")
                .into_pyarray(py);
            let r = self.f.call1(py, (arr,))?;
            let r: PyReadonlyArrayDyn<'_, f32> = r.extract(py)?;
            let v = r.as_slice()?;
            if v.len() != out.len() {
                return Err(PyValueError::new_err(format!(
                    "the reconstructor returned {} coefficients, expected {}",
                    v.len(),
                    out.len()
                )));
            }
            out.copy_from_slice(v);
            Ok(())
        })
        .map_err(|e| {
            let msg = format!("Python reconstructor failed: {e}");
            if let Ok(mut slot) = self.raised.lock() {
                slot.get_or_insert(e);
            }
            Error::value("reconstructor", msg)
        })
    }
}

/// Runs `work` without the GIL on a worker thread while this (the caller's) thread watches for
/// Python signals every 20 ms: a Ctrl-C (or any signal handler that raises) sets the cancel flag
/// that `work` polls, and its exception, e.g. `KeyboardInterrupt`, is what the call raises, within
/// one loop iteration instead of after the whole computation (issue #27, item 3). Only the main
/// thread runs Python's signal handlers; called elsewhere, `work` simply runs to its end. A panic in
/// the worker becomes a `RuntimeError`, never an unwind across the FFI boundary.
fn interruptible<T: Send>(
    py: Python<'_>,
    work: impl FnOnce(&AtomicBool) -> nlwfs_core::Result<T> + Send,
) -> PyResult<T> {
    use std::sync::mpsc;
    use std::time::Duration;
    let cancel = AtomicBool::new(false);
    let mut raised: Option<PyErr> = None;
    let joined = py.detach(|| {
        std::thread::scope(|s| {
            let (tx, rx) = mpsc::channel::<()>();
            let cancel = &cancel;
            let worker = s.spawn(move || {
                let r = work(cancel);
                let _ = tx.send(());
                r
            });
            loop {
                match rx.recv_timeout(Duration::from_millis(20)) {
                    Err(mpsc::RecvTimeoutError::Timeout) if raised.is_none() => {
                        if let Err(e) = Python::attach(|py| py.check_signals()) {
                            raised = Some(e);
                            cancel.store(true, Ordering::Relaxed);
                        }
                    }
                    Err(mpsc::RecvTimeoutError::Timeout) => {}
                    _ => break,
                }
            }
            worker.join()
        })
    });
    match joined {
        Err(_) => Err(pyo3::exceptions::PyRuntimeError::new_err(
            "internal error: the worker thread panicked",
        )),
        Ok(r) => match (r, raised) {
            (_, Some(e)) => Err(e),
            (r, None) => r.map_err(to_py),
        },
    }
}

/// A loop reconstructor that runs without Python: what `closed_loop` and `closed_loop_record`
/// build one of per run (the MVM is borrowed from its frozen, `Sync` Python object).
enum NativeLoop<'a> {
    /// The least-squares DM fit of the true residual.
    Oracle,
    /// An `nlwfs.Mvm` at the precision it was loaded with.
    Mvm(&'a Mvm),
    /// An `nlwfs.Reconstructor` (CNN, CNN+MVM or MVM), one thread per run.
    Realtime(ReconstructorSpec),
}

impl<'a> NativeLoop<'a> {
    fn from_py(kind: &str, obj: Option<&'a Bound<'_, PyAny>>) -> PyResult<Self> {
        match kind {
            "oracle" => Ok(NativeLoop::Oracle),
            "mvm" => {
                let obj = obj.ok_or_else(|| PyValueError::new_err("missing MVM"))?;
                let m = obj.cast::<Mvm>()?.get();
                if m.mvm.n_act() == 0 {
                    return Err(PyValueError::new_err("empty MVM"));
                }
                Ok(NativeLoop::Mvm(m))
            }
            "reconstructor" => {
                let obj = obj.ok_or_else(|| PyValueError::new_err("missing reconstructor"))?;
                let r = obj.cast::<PyRealtime>()?.get();
                Ok(NativeLoop::Realtime(r.spec.with_threads(1).map_err(to_py)?))
            }
            other => Err(PyValueError::new_err(format!(
                "unknown native reconstructor kind {other:?}"
            ))),
        }
    }

    /// Refuse a reconstructor made for another system than `sim`'s.
    fn check(&self, sim: &nlwfs_core::Simulator) -> nlwfs_core::Result<()> {
        match self {
            NativeLoop::Oracle => Ok(()),
            NativeLoop::Mvm(m) => {
                if sim.num_measurements() != m.mvm.n_meas() || sim.num_actuators() != m.mvm.n_act()
                {
                    return Err(Error::shape(
                        "mvm",
                        format!("{} x {}", sim.num_actuators(), sim.num_measurements()),
                        format!("{} x {}", m.mvm.n_act(), m.mvm.n_meas()),
                    ));
                }
                Ok(())
            }
            NativeLoop::Realtime(spec) => {
                if sim.output_pixels() != spec.n()
                    || sim.num_actuators() != spec.num_modes()
                    || sim.num_measurements() != spec.num_measurements()
                {
                    return Err(Error::shape(
                        "reconstructor (modes, image size)",
                        format!("{} modes, {} px", sim.num_actuators(), sim.output_pixels()),
                        format!("{} modes, {} px", spec.num_modes(), spec.n()),
                    ));
                }
                Ok(())
            }
        }
    }

    /// The oracle's fitting matrix when this is the oracle (built once, cloned per run).
    fn oracle(
        &self,
        sim: &nlwfs_core::Simulator,
    ) -> nlwfs_core::Result<Option<OracleReconstructor>> {
        match self {
            NativeLoop::Oracle => OracleReconstructor::new(sim).map(Some),
            _ => Ok(None),
        }
    }

    /// One reconstructor for one run.
    fn make(
        &self,
        oracle: Option<&OracleReconstructor>,
    ) -> nlwfs_core::Result<Box<dyn Reconstructor>> {
        match self {
            NativeLoop::Oracle => Ok(Box::new(
                oracle
                    .ok_or_else(|| Error::value("oracle", "not built"))?
                    .clone(),
            )),
            NativeLoop::Mvm(m) => Ok(Box::new(m.fast.for_loop(&m.mvm)?)),
            NativeLoop::Realtime(spec) => Ok(Box::new(spec.build()?)),
        }
    }
}

/// Runs `work` without the GIL, interruptibly (see [`interruptible`]), on the simulator and
/// loop runner of `cfg` with a factory of the native loop reconstructor `kind` / `obj` (one per
/// run), after checking that it was made for this system.
fn with_native_loop<T: Send>(
    py: Python<'_>,
    cfg: &SimConfig,
    kind: &str,
    obj: Option<&Py<PyAny>>,
    photons: Option<f64>,
    work: impl FnOnce(
            &nlwfs_core::Simulator,
            &LoopRunner<'_>,
            &(dyn Fn() -> nlwfs_core::Result<Box<dyn Reconstructor>> + Sync),
        ) -> nlwfs_core::Result<T>
        + Send,
) -> PyResult<T> {
    let bound = obj.map(|o| o.bind(py).clone());
    let native = NativeLoop::from_py(kind, bound.as_ref())?;
    let native = &native;
    interruptible(py, |cancel| {
        let sim = nlwfs_core::Simulator::new(cfg)?;
        native.check(&sim)?;
        let runner = LoopRunner::new(&sim, cfg, photons)?.with_cancel(cancel);
        let oracle = native.oracle(&sim)?;
        work(&sim, &runner, &|| native.make(oracle.as_ref()))
    })
}

type LoopArrays<'py> = (
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray1<u64>>,
);

/// Runs `first_run .. first_run + runs` of the closed loop described by `config_json`, in
/// parallel; returns (strehl (runs, iters), residual_rms (runs, iters), clipped (runs,)).
#[pyfunction]
#[pyo3(signature = (config_json, kind, obj, seed, first_run, runs, photons=None))]
fn closed_loop_runs<'py>(
    py: Python<'py>,
    config_json: &str,
    kind: &str,
    obj: Option<Py<PyAny>>,
    seed: u64,
    first_run: u64,
    runs: usize,
    photons: Option<f64>,
) -> PyResult<LoopArrays<'py>> {
    let cfg = SimConfig::from_json(config_json).map_err(to_py)?;
    let iters = cfg.iterations;
    let no = cfg.output_pixels;
    let traces = match kind {
        "oracle" | "mvm" | "reconstructor" => {
            with_native_loop(py, &cfg, kind, obj.as_ref(), photons, |_, runner, make| {
                runner.run_many(make, seed, first_run, runs)
            })
        }
        "python" => {
            let f = obj.ok_or_else(|| PyValueError::new_err("missing Python reconstructor"))?;
            let raised: Arc<Mutex<Option<PyErr>>> = Arc::new(Mutex::new(None));
            let res = py.detach(|| -> nlwfs_core::Result<Vec<LoopTrace>> {
                let sim = nlwfs_core::Simulator::new(&cfg)?;
                let runner = LoopRunner::new(&sim, &cfg, photons)?;
                (0..runs as u64)
                    .map(|r| {
                        let fr = Python::attach(|py| f.clone_ref(py));
                        let mut rec = PyReconstructor {
                            f: fr,
                            n_out: no,
                            raised: Arc::clone(&raised),
                        };
                        runner.run(&mut rec, seed, first_run + r)
                    })
                    .collect()
            });
            if res.is_err() {
                // The callable's own exception, unchanged (KeyboardInterrupt stays one).
                if let Some(e) = raised.lock().ok().and_then(|mut s| s.take()) {
                    return Err(e);
                }
            }
            res.map_err(to_py)
        }
        other => {
            return Err(PyValueError::new_err(format!(
                "unknown reconstructor kind {other:?}"
            )))
        }
    }?;
    // A Ctrl-C that arrived after the runs' last poll is raised here, as a KeyboardInterrupt,
    // before any NumPy call: left pending, it broke NumPy's first C-API import in a fresh
    // process into a PanicException (issue #27, item 3). During the runs `interruptible` polls
    // every 20 ms and stops them within one loop iteration.
    py.check_signals()?;
    let mut strehl = Vec::with_capacity(runs * iters);
    let mut rms = Vec::with_capacity(runs * iters);
    let mut clipped = Vec::with_capacity(runs);
    for t in &traces {
        strehl.extend_from_slice(&t.strehl);
        rms.extend_from_slice(&t.residual_rms);
        clipped.push(t.clipped);
    }
    Ok((
        Array2::from_shape_vec((runs, iters), strehl)
            .expect("trace shape")
            .into_pyarray(py),
        Array2::from_shape_vec((runs, iters), rms)
            .expect("trace shape")
            .into_pyarray(py),
        numpy::ndarray::Array1::from_vec(clipped).into_pyarray(py),
    ))
}

type RecordArrays<'py> = (
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray1<u64>>,
    Bound<'py, PyArray1<u64>>,
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray2<f32>>,
);

/// Records training data from runs `first_run .. first_run + runs` of the closed loop described
/// by `config_json` (a native reconstructor: oracle, mvm or reconstructor), steps `skip, skip +
/// every, ...` of each; returns (maps (N, map_len), targets (N, n_act): the least-squares DM fit
/// of each step's residual phase (Tikhonov weight `regularisation` x the mean diagonal, see
/// `OracleReconstructor::regularised`), run (N,), step (N,), residual_rms (N,), strehl (runs,
/// iters)).
#[pyfunction]
#[pyo3(signature = (config_json, kind, obj, seed, first_run, runs, skip, every, photons=None, regularisation=1e-2))]
#[allow(clippy::too_many_arguments)]
fn closed_loop_record<'py>(
    py: Python<'py>,
    config_json: &str,
    kind: &str,
    obj: Option<Py<PyAny>>,
    seed: u64,
    first_run: u64,
    runs: usize,
    skip: usize,
    every: usize,
    photons: Option<f64>,
    regularisation: f64,
) -> PyResult<RecordArrays<'py>> {
    let cfg = SimConfig::from_json(config_json).map_err(to_py)?;
    if every == 0 {
        return Err(PyValueError::new_err("`every` must be >= 1"));
    }
    let (recs, map_len, na) = with_native_loop(
        py,
        &cfg,
        kind,
        obj.as_ref(),
        photons,
        |sim, runner, make| {
            let fit = OracleReconstructor::regularised(sim, regularisation)?;
            let recs = runner.record_many(make, &fit, seed, first_run, runs, skip, every)?;
            Ok((recs, sim.map_len(), sim.num_actuators()))
        },
    )?;
    py.check_signals()?;
    let total: usize = recs.iter().map(|r| r.steps.len()).sum();
    let iters = cfg.iterations;
    let mut maps = Vec::with_capacity(total * map_len);
    let mut targets = Vec::with_capacity(total * na);
    let (mut run, mut step, mut rms) = (
        Vec::with_capacity(total),
        Vec::with_capacity(total),
        Vec::with_capacity(total),
    );
    let mut strehl = Vec::with_capacity(runs * iters);
    for (r, rec) in recs.iter().enumerate() {
        maps.extend_from_slice(&rec.maps);
        targets.extend_from_slice(&rec.targets);
        run.extend(std::iter::repeat_n(first_run + r as u64, rec.steps.len()));
        step.extend(rec.steps.iter().map(|&k| k as u64));
        rms.extend_from_slice(&rec.residual_rms);
        strehl.extend_from_slice(&rec.trace.strehl);
    }
    let shape_err = |_| pyo3::exceptions::PyRuntimeError::new_err("internal error: record shape");
    Ok((
        Array2::from_shape_vec((total, map_len), maps)
            .map_err(shape_err)?
            .into_pyarray(py),
        Array2::from_shape_vec((total, na), targets)
            .map_err(shape_err)?
            .into_pyarray(py),
        numpy::ndarray::Array1::from_vec(run).into_pyarray(py),
        numpy::ndarray::Array1::from_vec(step).into_pyarray(py),
        numpy::ndarray::Array1::from_vec(rms).into_pyarray(py),
        Array2::from_shape_vec((runs, iters), strehl)
            .map_err(shape_err)?
            .into_pyarray(py),
    ))
}

/// Validate a config JSON with the core's rules; raises ValueError naming the field.
#[pyfunction]
fn validate_config(config_json: &str) -> PyResult<()> {
    SimConfig::from_json(config_json).map(|_| ()).map_err(to_py)
}

/// What the CPU has and which kernel tier each component runs (see `nlwfs_core::cpu`): a dict
/// with `features` (name -> bool), `best` (the CPU's highest tier), `requested` (`NLWFS_ISA`, or
/// None), `tier` (what runs) and `components` (kernel family -> tier).
#[pyfunction]
fn cpu_features(py: Python<'_>) -> PyResult<Bound<'_, pyo3::types::PyDict>> {
    use nlwfs_core::cpu;
    use pyo3::types::PyDict;
    let s = cpu::selection().map_err(to_py)?;
    let f = &s.features;
    let feats = PyDict::new(py);
    for (k, v) in [
        ("avx2", f.avx2),
        ("fma", f.fma),
        ("avx512f", f.avx512f),
        ("avx512bw", f.avx512bw),
        ("avx512vl", f.avx512vl),
        ("avx512dq", f.avx512dq),
        ("avx512vnni", f.avx512vnni),
        ("avx_vnni", f.avx_vnni),
        ("amx_tile", f.amx_tile),
        ("amx_int8", f.amx_int8),
        ("amx_permitted", f.amx_permitted),
    ] {
        feats.set_item(k, v)?;
    }
    let comps = PyDict::new(py);
    for (name, t) in cpu::components() {
        comps.set_item(name, t.name())?;
    }
    let d = PyDict::new(py);
    d.set_item("arch", std::env::consts::ARCH)?;
    d.set_item("features", feats)?;
    d.set_item("best", s.best.name())?;
    d.set_item("requested", s.requested.map(|t| t.name()))?;
    d.set_item("tier", s.tier.name())?;
    d.set_item("components", comps)?;
    Ok(d)
}

/// Number of threads of the global rayon pool.
#[pyfunction]
fn num_threads() -> usize {
    rayon::current_num_threads()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // An unknown NLWFS_ISA is a ValueError at import, before any kernel runs.
    nlwfs_core::cpu::selection().map_err(to_py)?;
    m.add_class::<Simulator>()?;
    m.add_class::<Mvm>()?;
    m.add_class::<PyRealtime>()?;
    m.add_function(wrap_pyfunction!(validate_config, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(cpu_features, m)?)?;
    m.add_function(wrap_pyfunction!(cnn_metadata, m)?)?;
    m.add_function(wrap_pyfunction!(closed_loop_runs, m)?)?;
    m.add_function(wrap_pyfunction!(closed_loop_record, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
