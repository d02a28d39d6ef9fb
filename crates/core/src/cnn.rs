//! Real-time fp32 inference of the reconstructor CNN of Landman & Haffert 2020 (the network
//! exported by `training/nlwfs_train/export.py`, format `nlwfs-cnn/1`).
//!
//! Network (BatchNorm already folded into the weights), input `[2, n, n]` (NCHW float32):
//! conv1..conv5 3x3, 32 channels, zero padding 1, stride 1 except conv3 (stride 2, giving
//! `h = (n + 1) / 2`), conv6 1x1 to 4 channels, ReLU after every convolution, flatten in
//! (C, H, W) order, then `fc` (`[M, 4 h h]` + bias, linear).
//!
//! [`CnnModel::load`] validates a file; [`CnnForward`] owns every buffer, so
//! [`CnnForward::forward`] performs no heap allocation. Activations are kept channels-last with
//! a one-pixel zero border (`[h + 2][w + 2][c]`); the 3x3 convolutions are direct (no im2col)
//! and vectorised over the 32 output channels, with weights repacked to `[ky][kx][cin][cout]`.
//! Three kernel sets, picked at run time ([`Tier::detect`]): portable (auto-vectorised, no
//! FMA), AVX2+FMA and AVX-512 intrinsics (`cnn/x86.rs`: blocks of 2 resp. 8 output pixels
//! with their 32-channel accumulators in registers). They agree within float rounding.
//! [`CnnInt8Forward`] (`cnn/int8.rs`) is the int8 path (u8/s8 products, int32 sums), with
//! bit-identical portable, AVX2, AVX-512 VNNI and AMX kernels ([`Tier`]); on AVX2 the 3x3
//! convolutions run exact integer fast algorithms (Winograd F(4x4, 3x3) for stride 1,
//! `cnn/int8_wino.rs`; F(2, 2)-based tiles for the stride-2 conv3, `cnn/int8_wino_s2.rs`),
//! which give the direct convolution's int32 sums, hence the same bytes.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde_json::Value;

use crate::cpu;
pub use crate::cpu::Tier;
use crate::error::{Error, Result};

/// Value of the `format` metadata key.
pub const FORMAT: &str = "nlwfs-cnn/1";
/// Channels of conv1..conv5.
pub const CHANNELS: usize = 32;
/// Output channels of the 1x1 conv6.
pub const HEAD_CHANNELS: usize = 4;
/// Input channels (x and y normalised differences).
pub const IN_CHANNELS: usize = 2;
/// Largest accepted input size `n` (keeps buffers bounded for hostile files).
pub const MAX_N: usize = 1024;
/// Largest accepted number of modes.
pub const MAX_MODES: usize = 1 << 16;
/// Largest accepted file size in bytes.
pub const MAX_FILE_BYTES: u64 = 1 << 31;

/// `(name, kernel, stride, padding, out_channels)` of the six convolutions.
const CONV_LAYERS: [(&str, usize, usize, usize, usize); 6] = [
    ("conv1", 3, 1, 1, CHANNELS),
    ("conv2", 3, 1, 1, CHANNELS),
    ("conv3", 3, 2, 1, CHANNELS),
    ("conv4", 3, 1, 1, CHANNELS),
    ("conv5", 3, 1, 1, CHANNELS),
    ("conv6", 1, 1, 0, HEAD_CHANNELS),
];

/// Spatial size after the convolutions: `(n + 1) / 2`.
pub fn feature_size(n: usize) -> usize {
    n.div_ceil(2)
}

/// What the network's output means (metadata `mode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CnnMode {
    /// The output is the coefficient estimate itself.
    Cnn,
    /// The output is the nonlinear correction: add the MVM term `R s`.
    CnnMvm,
}

impl CnnMode {
    /// The metadata string.
    pub fn as_str(self) -> &'static str {
        match self {
            CnnMode::Cnn => "cnn",
            CnnMode::CnnMvm => "cnn+mvm",
        }
    }
}

/// The `architecture` metadata JSON that `model.architecture(n, num_modes)` writes (without the
/// informational keys `trained_with_head_batchnorm` and `trainable_parameters_unfolded`).
pub fn architecture_json(n: usize, num_modes: usize) -> Value {
    let mut layers = Vec::new();
    let (mut cin, mut size) = (IN_CHANNELS, n);
    for (name, k, s, p, cout) in CONV_LAYERS {
        size = (size + 2 * p - k) / s + 1;
        layers.push(serde_json::json!({
            "name": name, "type": "conv2d", "in_channels": cin, "out_channels": cout,
            "kernel": [k, k], "stride": [s, s], "padding": [p, p, p, p],
            "output_shape": [cout, size, size], "activation": "relu",
        }));
        cin = cout;
    }
    let feat = cin * size * size;
    layers.push(serde_json::json!({
        "name": "flatten", "type": "flatten", "order": "CHW", "output": feat,
    }));
    layers.push(serde_json::json!({
        "name": "fc", "type": "linear", "in_features": feat, "out_features": num_modes,
        "activation": null,
    }));
    serde_json::json!({
        "family": "landman-haffert-2020-cnn",
        "input_shape": [IN_CHANNELS, n, n],
        "layers": layers,
        "batchnorm_folded": true,
    })
}

/// A validated network, weights repacked for [`CnnForward`].
#[derive(Debug, Clone)]
pub struct CnnModel {
    n: usize,
    num_modes: usize,
    mode: CnnMode,
    config_hash: String,
    metadata: HashMap<String, String>,
    /// conv1..conv5 weights, `[ky][kx][cin][32]`.
    conv_w: [Vec<f32>; 5],
    conv_b: [[f32; CHANNELS]; 5],
    /// conv6 weights, `[cout = 4][cin = 32]`.
    head_w: [[f32; CHANNELS]; HEAD_CHANNELS],
    head_b: [f32; HEAD_CHANNELS],
    /// `[M][4 h h]` row-major.
    fc_w: Vec<f32>,
    fc_b: Vec<f32>,
}

fn f32s(t: &TensorView<'_>) -> Vec<f32> {
    t.data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

impl CnnModel {
    /// Reads and validates an exported model. With `expected = Some((n, num_modes,
    /// config_hash))` the file must be for exactly that input size, mode count and config
    /// hash. Every inconsistency (truncation, wrong or missing tensors, dtypes, shapes,
    /// non-finite weights, bad or inconsistent metadata) is an [`Error::Format`].
    pub fn load(path: impl AsRef<Path>, expected: Option<(usize, usize, &str)>) -> Result<Self> {
        let path = path.as_ref();
        let pstr = path.display().to_string();
        let io = |source| Error::Io {
            path: pstr.clone(),
            source,
        };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len > MAX_FILE_BYTES {
            return Err(Error::Format {
                path: pstr.clone(),
                reason: format!("file is {len} bytes, more than the {MAX_FILE_BYTES} accepted"),
            });
        }
        let bytes = std::fs::read(path).map_err(io)?;
        Self::from_bytes(&bytes, &pstr, expected)
    }

    /// [`CnnModel::load`] from the bytes of a file; `name` is used in error messages.
    pub fn from_bytes(
        bytes: &[u8],
        name: &str,
        expected: Option<(usize, usize, &str)>,
    ) -> Result<Self> {
        let bad = |reason: String| Error::Format {
            path: name.to_string(),
            reason,
        };
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
        let empty = HashMap::new();
        let meta = header.metadata().as_ref().unwrap_or(&empty);
        let get = |k: &str| -> Result<&String> {
            meta.get(k)
                .ok_or_else(|| bad(format!("metadata `{k}` is missing")))
        };
        let json = |k: &str| -> Result<Value> {
            serde_json::from_str(get(k)?)
                .map_err(|e| bad(format!("metadata `{k}` is not valid JSON: {e}")))
        };
        if get("format")? != FORMAT {
            return Err(bad(format!("metadata `format` is not `{FORMAT}`")));
        }
        let mode = match get("mode")?.as_str() {
            "cnn" => CnnMode::Cnn,
            "cnn+mvm" => CnnMode::CnnMvm,
            m => {
                return Err(bad(format!(
                    "metadata `mode` = {m:?}, expected cnn or cnn+mvm"
                )))
            }
        };
        // Input shape [2, n, n].
        let shape = json("input_shape")?;
        let dims: Option<Vec<u64>> = shape
            .as_array()
            .and_then(|a| a.iter().map(Value::as_u64).collect());
        let n = match dims.as_deref() {
            Some(&[2, a, b]) if a == b && a >= 2 && a <= MAX_N as u64 => a as usize,
            _ => {
                return Err(bad(format!(
                    "metadata `input_shape` = {shape}, expected [2, n, n] with 2 <= n <= {MAX_N}"
                )))
            }
        };
        let num_modes: usize = get("num_modes")?
            .parse()
            .map_err(|_| bad("metadata `num_modes` is not an integer".into()))?;
        if num_modes == 0 || num_modes > MAX_MODES {
            return Err(bad(format!(
                "metadata `num_modes` = {num_modes} out of 1..={MAX_MODES}"
            )));
        }
        let config_hash = get("config_hash")?.clone();
        if config_hash.is_empty() {
            return Err(bad("metadata `config_hash` is empty".into()));
        }
        if let Some((en, em, eh)) = expected {
            if (en, em) != (n, num_modes) {
                return Err(bad(format!(
                    "model is for n = {n}, {num_modes} modes; expected n = {en}, {em} modes"
                )));
            }
            if config_hash != eh {
                return Err(bad(format!(
                    "config hash mismatch: model {config_hash}, expected {eh}"
                )));
            }
        }
        if let Some(c) = meta.get("int8_calibration") {
            serde_json::from_str::<Value>(c).map_err(|e| {
                bad(format!(
                    "metadata `int8_calibration` is not valid JSON: {e}"
                ))
            })?;
        }
        check_architecture(&json("architecture")?, n, num_modes).map_err(bad)?;

        // Tensors: exactly the expected names.
        let h = feature_size(n);
        let feat = HEAD_CHANNELS * h * h;
        let mut want: Vec<(String, Vec<usize>)> = Vec::new();
        let mut cin = IN_CHANNELS;
        for (lname, k, _, _, cout) in CONV_LAYERS {
            want.push((format!("{lname}.weight"), vec![cout, cin, k, k]));
            want.push((format!("{lname}.bias"), vec![cout]));
            cin = cout;
        }
        want.push(("fc.weight".into(), vec![num_modes, feat]));
        want.push(("fc.bias".into(), vec![num_modes]));
        let names = st.names();
        if let Some(extra) = names.iter().find(|k| !want.iter().any(|(w, _)| w == *k)) {
            return Err(bad(format!("unexpected tensor `{extra}`")));
        }
        let mut data: HashMap<&str, Vec<f32>> = HashMap::new();
        for (tname, tshape) in &want {
            let t = st
                .tensor(tname)
                .map_err(|_| bad(format!("tensor `{tname}` is missing")))?;
            if t.dtype() != Dtype::F32 {
                return Err(bad(format!(
                    "tensor `{tname}` has dtype {:?}, expected F32",
                    t.dtype()
                )));
            }
            if t.shape() != tshape.as_slice() {
                return Err(bad(format!(
                    "tensor `{tname}` has shape {:?}, expected {tshape:?}",
                    t.shape()
                )));
            }
            let nbytes = tshape.iter().try_fold(4usize, |a, &d| a.checked_mul(d));
            if nbytes != Some(t.data().len()) {
                return Err(bad(format!(
                    "tensor `{tname}` has {} bytes, expected {nbytes:?}",
                    t.data().len()
                )));
            }
            let v = f32s(&t);
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad(format!("tensor `{tname}` has non-finite values")));
            }
            data.insert(tname.as_str(), v);
        }
        let mut take = |k: &str| data.remove(k).unwrap_or_default();

        let mut conv_w: [Vec<f32>; 5] = Default::default();
        let mut conv_b = [[0f32; CHANNELS]; 5];
        let mut cin = IN_CHANNELS;
        for l in 0..5 {
            let lname = CONV_LAYERS[l].0;
            let w = take(&format!("{lname}.weight"));
            let mut packed = vec![0f32; 9 * cin * CHANNELS];
            for o in 0..CHANNELS {
                for i in 0..cin {
                    for ky in 0..3 {
                        for kx in 0..3 {
                            packed[((ky * 3 + kx) * cin + i) * CHANNELS + o] =
                                w[((o * cin + i) * 3 + ky) * 3 + kx];
                        }
                    }
                }
            }
            conv_w[l] = packed;
            conv_b[l].copy_from_slice(&take(&format!("{lname}.bias")));
            cin = CHANNELS;
        }
        let w6 = take("conv6.weight");
        let mut head_w = [[0f32; CHANNELS]; HEAD_CHANNELS];
        for (o, row) in head_w.iter_mut().enumerate() {
            row.copy_from_slice(&w6[o * CHANNELS..(o + 1) * CHANNELS]);
        }
        let mut head_b = [0f32; HEAD_CHANNELS];
        head_b.copy_from_slice(&take("conv6.bias"));
        Ok(CnnModel {
            n,
            num_modes,
            mode,
            config_hash,
            metadata: meta.clone(),
            conv_w,
            conv_b,
            head_w,
            head_b,
            fc_w: take("fc.weight"),
            fc_b: take("fc.bias"),
        })
    }

    /// Input size `n` (the input is `2 n n` floats, NCHW).
    pub fn n(&self) -> usize {
        self.n
    }
    /// Number of outputs `M`.
    pub fn num_modes(&self) -> usize {
        self.num_modes
    }
    /// `cnn` or `cnn+mvm` (the output then still lacks the MVM term `R s`).
    pub fn mode(&self) -> CnnMode {
        self.mode
    }
    /// The config hash the model was trained for.
    pub fn config_hash(&self) -> &str {
        &self.config_hash
    }
    /// All metadata strings of the file.
    pub fn metadata(&self) -> &HashMap<String, String> {
        &self.metadata
    }
}

fn check_architecture(arch: &Value, n: usize, num_modes: usize) -> std::result::Result<(), String> {
    let want = architecture_json(n, num_modes);
    if arch.get("input_shape") != want.get("input_shape") {
        return Err(format!(
            "architecture input_shape {:?} disagrees with the input shape [2, {n}, {n}]",
            arch.get("input_shape")
        ));
    }
    if arch.get("batchnorm_folded") != Some(&Value::Bool(true)) {
        return Err("architecture: batchnorm_folded is not true".into());
    }
    let (Some(got), Some(exp)) = (
        arch.get("layers").and_then(Value::as_array),
        want.get("layers").and_then(Value::as_array),
    ) else {
        return Err("architecture has no `layers` list".into());
    };
    if got.len() != exp.len() {
        return Err(format!(
            "architecture has {} layers, expected {}",
            got.len(),
            exp.len()
        ));
    }
    for (g, e) in got.iter().zip(exp) {
        let Some(eo) = e.as_object() else {
            continue;
        };
        for (k, ev) in eo {
            if g.get(k) != Some(ev) {
                return Err(format!(
                    "architecture layer {}: `{k}` is {:?}, expected {ev}",
                    e["name"],
                    g.get(k)
                ));
            }
        }
    }
    Ok(())
}

/// Inference state: the model plus every buffer; [`CnnForward::forward`] does not allocate.
#[derive(Debug, Clone)]
pub struct CnnForward {
    model: CnnModel,
    isa: Tier,
    /// Input, `[n + 2][n + 2][2]` with a zero border.
    x0: Vec<f32>,
    /// Full-size activations, `[n + 2][n + 2][32]`, zero border.
    a: Vec<f32>,
    b: Vec<f32>,
    /// Half-size activations, `[h + 2][h + 2][32]`, zero border.
    c: Vec<f32>,
    d: Vec<f32>,
    /// conv6 output flattened in (C, H, W) order, `4 h h`.
    feat: Vec<f32>,
}

impl CnnForward {
    /// Allocates every buffer, with the fastest kernels of this CPU.
    pub fn new(model: &CnnModel) -> Self {
        Self::with_isa(model, Tier::detect())
    }

    /// As [`CnnForward::new`] with the given kernels: the highest fp32 variant at or below both
    /// `isa` and the selected tier ([`crate::cpu::tier`]).
    pub fn with_isa(model: &CnnModel, isa: Tier) -> Self {
        let n = model.n;
        let h = feature_size(n);
        // The highest variant of these kernels at or below both the request and the selected
        // tier (`crate::cpu::tier`).
        let isa = cpu::pick(cpu::FLOAT_TIERS, isa.min(cpu::tier()));
        CnnForward {
            model: model.clone(),
            isa,
            x0: vec![0.0; (n + 2) * (n + 2) * IN_CHANNELS],
            a: vec![0.0; (n + 2) * (n + 2) * CHANNELS],
            b: vec![0.0; (n + 2) * (n + 2) * CHANNELS],
            c: vec![0.0; (h + 2) * (h + 2) * CHANNELS],
            d: vec![0.0; (h + 2) * (h + 2) * CHANNELS],
            feat: vec![0.0; HEAD_CHANNELS * h * h],
        }
    }

    /// The kernels in use.
    pub fn isa(&self) -> Tier {
        self.isa
    }

    /// The model.
    pub fn model(&self) -> &CnnModel {
        &self.model
    }

    /// Total capacity (floats) of the internal buffers; constant over the object's life.
    pub fn buffer_capacity(&self) -> usize {
        self.x0.capacity()
            + self.a.capacity()
            + self.b.capacity()
            + self.c.capacity()
            + self.d.capacity()
            + self.feat.capacity()
    }

    /// Runs the network on `input` (`[2][n][n]`, NCHW: channel 0 = x, 1 = y differences) into
    /// `out` (`M` floats). No heap allocation. Non-finite input is an error (`out` untouched).
    pub fn forward(&mut self, input: &[f32], out: &mut [f32]) -> Result<()> {
        let n = self.model.n;
        if input.len() != IN_CHANNELS * n * n {
            return Err(Error::shape("cnn input", IN_CHANNELS * n * n, input.len()));
        }
        if out.len() != self.model.num_modes {
            return Err(Error::shape("cnn output", self.model.num_modes, out.len()));
        }
        if input.iter().any(|v| !v.is_finite()) {
            return Err(Error::NonFinite("cnn input"));
        }
        self.load_input(input);
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `with_isa` only keeps an ISA the CPU supports.
            Tier::Avx512 => unsafe { self.layers_avx512(out) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Tier::Avx2 => unsafe { self.layers_avx2(out) },
            _ => self.layers_portable(out),
        }
        Ok(())
    }

    /// NCHW input -> padded channels-last `x0` (the border stays zero).
    fn load_input(&mut self, input: &[f32]) {
        let n = self.model.n;
        let np = n + 2;
        let (cx, cy) = input.split_at(n * n);
        for y in 0..n {
            let dst = &mut self.x0
                [((y + 1) * np + 1) * IN_CHANNELS..((y + 1) * np + 1 + n) * IN_CHANNELS];
            for ((d, &vx), &vy) in dst
                .chunks_exact_mut(IN_CHANNELS)
                .zip(&cx[y * n..(y + 1) * n])
                .zip(&cy[y * n..(y + 1) * n])
            {
                d[0] = vx;
                d[1] = vy;
            }
        }
    }

    fn layers_portable(&mut self, out: &mut [f32]) {
        let n = self.model.n;
        let h = feature_size(n);
        let np = n + 2;
        let m = &self.model;
        conv3x3::<Plain, 1, IN_CHANNELS>(
            &self.x0,
            np,
            1,
            &m.conv_w[0],
            &m.conv_b[0],
            &mut self.a,
            n,
        );
        conv3x3::<Plain, 1, CHANNELS>(&self.a, np, 1, &m.conv_w[1], &m.conv_b[1], &mut self.b, n);
        conv3x3::<Plain, 1, CHANNELS>(&self.b, np, 2, &m.conv_w[2], &m.conv_b[2], &mut self.c, h);
        conv3x3::<Plain, 1, CHANNELS>(
            &self.c,
            h + 2,
            1,
            &m.conv_w[3],
            &m.conv_b[3],
            &mut self.d,
            h,
        );
        conv3x3::<Plain, 1, CHANNELS>(
            &self.d,
            h + 2,
            1,
            &m.conv_w[4],
            &m.conv_b[4],
            &mut self.c,
            h,
        );
        head::<Plain>(m, &self.c, h, &mut self.feat);
        let k = self.feat.len();
        for (mi, o) in out.iter_mut().enumerate() {
            *o = m.fc_b[mi] + dot::<Plain>(&m.fc_w[mi * k..(mi + 1) * k], &self.feat);
        }
    }

    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn layers_avx2(&mut self, out: &mut [f32]) {
        use x86::conv3x3_avx2 as conv;
        let n = self.model.n;
        let h = feature_size(n);
        let np = n + 2;
        let m = &self.model;
        conv::<IN_CHANNELS>(&self.x0, np, 1, &m.conv_w[0], &m.conv_b[0], &mut self.a, n);
        conv::<CHANNELS>(&self.a, np, 1, &m.conv_w[1], &m.conv_b[1], &mut self.b, n);
        conv::<CHANNELS>(&self.b, np, 2, &m.conv_w[2], &m.conv_b[2], &mut self.c, h);
        conv::<CHANNELS>(
            &self.c,
            h + 2,
            1,
            &m.conv_w[3],
            &m.conv_b[3],
            &mut self.d,
            h,
        );
        conv::<CHANNELS>(
            &self.d,
            h + 2,
            1,
            &m.conv_w[4],
            &m.conv_b[4],
            &mut self.c,
            h,
        );
        head::<Fused>(m, &self.c, h, &mut self.feat);
        x86::fc_avx2(&m.fc_w, &m.fc_b, &self.feat, out);
    }

    /// # Safety
    /// The CPU must support AVX-512F and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,fma")]
    unsafe fn layers_avx512(&mut self, out: &mut [f32]) {
        use x86::conv3x3_avx512 as conv;
        let n = self.model.n;
        let h = feature_size(n);
        let np = n + 2;
        let m = &self.model;
        conv::<IN_CHANNELS>(&self.x0, np, 1, &m.conv_w[0], &m.conv_b[0], &mut self.a, n);
        conv::<CHANNELS>(&self.a, np, 1, &m.conv_w[1], &m.conv_b[1], &mut self.b, n);
        conv::<CHANNELS>(&self.b, np, 2, &m.conv_w[2], &m.conv_b[2], &mut self.c, h);
        conv::<CHANNELS>(
            &self.c,
            h + 2,
            1,
            &m.conv_w[3],
            &m.conv_b[3],
            &mut self.d,
            h,
        );
        conv::<CHANNELS>(
            &self.d,
            h + 2,
            1,
            &m.conv_w[4],
            &m.conv_b[4],
            &mut self.c,
            h,
        );
        head::<Fused>(m, &self.c, h, &mut self.feat);
        x86::fc_avx512(&m.fc_w, &m.fc_b, &self.feat, out);
    }
}

/// conv6 (1x1, 32 -> 4) + ReLU from the padded `[h + 2][h + 2][32]` buffer into `feat`,
/// flattened in (C, H, W) order.
#[inline(always)]
fn head<F: Madd>(m: &CnnModel, c: &[f32], h: usize, feat: &mut [f32]) {
    let hh = h * h;
    for y in 0..h {
        for x in 0..h {
            let o = ((y + 1) * (h + 2) + x + 1) * CHANNELS;
            let px = &c[o..o + CHANNELS];
            for (co, wrow) in m.head_w.iter().enumerate() {
                let mut s = [0f32; 8];
                for j in 0..CHANNELS {
                    s[j % 8] = F::madd(px[j], wrow[j], s[j % 8]);
                }
                let v = m.head_b[co] + s.iter().sum::<f32>();
                feat[co * hh + y * h + x] = v.max(0.0);
            }
        }
    }
}

/// Multiply-add flavour of the kernels.
trait Madd {
    fn madd(a: f32, b: f32, c: f32) -> f32;
}

/// `a * b + c` rounded twice (portable).
struct Plain;
impl Madd for Plain {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// Fused multiply-add (only used where the CPU has FMA).
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
struct Fused;
impl Madd for Fused {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

#[inline(always)]
fn dot<F: Madd>(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 32;
    let mut acc = [0f32; L];
    let mut ca = a.chunks_exact(L);
    let mut cb = b.chunks_exact(L);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for j in 0..L {
            acc[j] = F::madd(x[j], y[j], acc[j]);
        }
    }
    let mut s = 0f32;
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        s = F::madd(*x, *y, s);
    }
    // Pairwise reduction of the lanes.
    let mut w = L;
    while w > 1 {
        w /= 2;
        for j in 0..w {
            acc[j] += acc[j + w];
        }
    }
    acc[0] + s
}

/// 3x3 convolution, padding 1, `CIN` -> 32 channels, + ReLU. `inp` is `[..][in_wp][CIN]` with a
/// zero border; `out` is `[ho + 2][ho + 2][32]` (square output `ho x ho`), interior written.
#[inline(always)]
fn conv3x3<F: Madd, const P: usize, const CIN: usize>(
    inp: &[f32],
    in_wp: usize,
    stride: usize,
    w: &[f32],
    bias: &[f32; CHANNELS],
    out: &mut [f32],
    ho: usize,
) {
    let out_wp = ho + 2;
    let w = &w[..9 * CIN * CHANNELS];
    for y in 0..ho {
        let mut x = 0;
        while x + P <= ho {
            conv_block::<F, P, CIN>(inp, in_wp, stride, w, bias, out, out_wp, y, x);
            x += P;
        }
        while x < ho {
            conv_block::<F, 1, CIN>(inp, in_wp, stride, w, bias, out, out_wp, y, x);
            x += 1;
        }
    }
}

/// `P` adjacent output pixels of row `y` from column `x0`.
#[inline(always)]
fn conv_block<F: Madd, const P: usize, const CIN: usize>(
    inp: &[f32],
    in_wp: usize,
    stride: usize,
    w: &[f32],
    bias: &[f32; CHANNELS],
    out: &mut [f32],
    out_wp: usize,
    y: usize,
    x0: usize,
) {
    let mut acc = [*bias; P];
    for ky in 0..3 {
        let row = (stride * y + ky) * in_wp;
        for kx in 0..3 {
            let wk = &w[(ky * 3 + kx) * CIN * CHANNELS..(ky * 3 + kx + 1) * CIN * CHANNELS];
            let xs: [&[f32]; P] = std::array::from_fn(|p| {
                let o = (row + stride * (x0 + p) + kx) * CIN;
                &inp[o..o + CIN]
            });
            for (ci, wrow) in wk.chunks_exact(CHANNELS).enumerate() {
                for p in 0..P {
                    let v = xs[p][ci];
                    for j in 0..CHANNELS {
                        acc[p][j] = F::madd(v, wrow[j], acc[p][j]);
                    }
                }
            }
        }
    }
    for p in 0..P {
        let o = ((y + 1) * out_wp + x0 + p + 1) * CHANNELS;
        let dst = &mut out[o..o + CHANNELS];
        for j in 0..CHANNELS {
            dst[j] = acc[p][j].max(0.0);
        }
    }
}

/// Writes a model with random weights (uniform, Glorot-like scale) in the export format, with
/// a consistent metadata set (mirroring `export.py`); for tests and benchmarks.
pub fn write_random_model(
    path: impl AsRef<Path>,
    n: usize,
    num_modes: usize,
    seed: u64,
    mode: CnnMode,
    config_hash: &str,
) -> Result<()> {
    let bytes = random_model_bytes(n, num_modes, seed, mode, config_hash, &[], &[])?;
    let path = path.as_ref();
    std::fs::write(path, bytes).map_err(|source| Error::Io {
        path: path.display().to_string(),
        source,
    })
}

/// A tensor to add to or replace in [`random_model_bytes`]: name, dtype, shape, raw bytes.
pub type RawTensor = (String, Dtype, Vec<usize>, Vec<u8>);

/// Bytes of a random model file (see [`write_random_model`]). `meta_overrides` replaces
/// (`Some`) or removes (`None`) metadata keys; `tensor_overrides` replaces tensors of the same
/// name or adds new ones (for loader tests).
pub fn random_model_bytes(
    n: usize,
    num_modes: usize,
    seed: u64,
    mode: CnnMode,
    config_hash: &str,
    meta_overrides: &[(&str, Option<&str>)],
    tensor_overrides: &[RawTensor],
) -> Result<Vec<u8>> {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut rnd = move || {
        // xorshift64*
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        let r = state.wrapping_mul(0x2545_F491_4F6C_DD1D);
        ((r >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let h = feature_size(n);
    let mut tensors: Vec<RawTensor> = Vec::new();
    let mut push = |name: String, shape: Vec<usize>, scale: f32, rnd: &mut dyn FnMut() -> f32| {
        let count: usize = shape.iter().product();
        let mut b = Vec::with_capacity(count * 4);
        for _ in 0..count {
            b.extend_from_slice(&(rnd() * scale).to_le_bytes());
        }
        tensors.push((name, Dtype::F32, shape, b));
    };
    let mut cin = IN_CHANNELS;
    for (name, k, _, _, cout) in CONV_LAYERS {
        let fan = (cin * k * k) as f32;
        push(
            format!("{name}.weight"),
            vec![cout, cin, k, k],
            (3.0 / fan).sqrt() * 1.4,
            &mut rnd,
        );
        push(format!("{name}.bias"), vec![cout], 0.1, &mut rnd);
        cin = cout;
    }
    let feat = HEAD_CHANNELS * h * h;
    push(
        "fc.weight".into(),
        vec![num_modes, feat],
        (3.0 / feat as f32).sqrt(),
        &mut rnd,
    );
    push("fc.bias".into(), vec![num_modes], 0.1, &mut rnd);
    for t in tensor_overrides {
        match tensors.iter_mut().find(|x| x.0 == t.0) {
            Some(x) => *x = t.clone(),
            None => tensors.push(t.clone()),
        }
    }
    let mut meta: HashMap<String, String> = HashMap::new();
    meta.insert("format".into(), FORMAT.into());
    meta.insert(
        "architecture".into(),
        architecture_json(n, num_modes).to_string(),
    );
    meta.insert("mode".into(), mode.as_str().into());
    meta.insert("input_shape".into(), format!("[2, {n}, {n}]"));
    meta.insert("num_modes".into(), num_modes.to_string());
    meta.insert("config_hash".into(), config_hash.into());
    meta.insert("int8_calibration".into(), "{\"points\": []}".into());
    for (k, v) in meta_overrides {
        match v {
            Some(v) => {
                meta.insert((*k).into(), (*v).into());
            }
            None => {
                meta.remove(*k);
            }
        }
    }
    let mut views = Vec::new();
    for (name, dtype, shape, data) in &tensors {
        let v = TensorView::new(*dtype, shape.clone(), data)
            .map_err(|e| Error::value("random_model_bytes", format!("tensor {name}: {e}")))?;
        views.push((name.clone(), v));
    }
    safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::value("random_model_bytes", format!("serialize: {e}")))
}

#[cfg(target_arch = "x86_64")]
mod x86;

mod int8;
#[cfg(target_arch = "x86_64")]
mod int8_amx;
#[cfg(target_arch = "x86_64")]
mod int8_tiles;
#[cfg(target_arch = "x86_64")]
mod int8_wino;
#[cfg(target_arch = "x86_64")]
mod int8_wino_s2;
#[cfg(target_arch = "x86_64")]
mod int8_x86;
pub use int8::{
    calibration_clips, calibration_json, random_int8_test_input, random_model_bytes_calibrated,
    reference_activations, BlockRunner, CnnInt8Forward, FcWeights, Int8Clip, Int8Options,
    CALIBRATION_POINTS, FC_BLOCK_ROWS,
};

#[cfg(test)]
mod tests;

#[cfg(test)]
mod int8_tests;
