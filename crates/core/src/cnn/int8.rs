//! int8 inference of the reconstructor CNN (same network and I/O contract as
//! [`CnnForward`](super::CnnForward)).
//!
//! Quantisation (all decided in [`CnnInt8Forward::new`]):
//!
//! - weights: symmetric int8 per output channel (conv) or per row (fc), `s_w = max|w| / 127`,
//!   `q = round_half_even(w / s_w)` in `[-127, 127]` (an all-zero channel gets `s_w = 1`);
//! - network input: symmetric int8 with the calibrated `input` clip `c_in`, `s_in = c_in / 127`,
//!   `q = clamp(round_half_even(x / s_in), -127, 127)`, stored as the unsigned byte `q + 128`
//!   (the zero border is 128); the `128 * sum(w)` term this adds is folded into conv1's bias;
//! - activations after conv1..conv6 (non-negative, after ReLU): unsigned 8 bit with the
//!   calibrated clip `c_l` of that layer, `s_l = c_l / 255`, `q in [0, 255]`;
//! - biases: int32, `round_half_even(b / (s_in_layer * s_w))` (clamped to +-2^30);
//! - every conv: int32 accumulation of u8 x s8 products, then the requantisation fused with
//!   bias and ReLU: `q = round_half_even(clamp(f32(acc) * m_o, 0, 255))`, where
//!   `m_o = s_in_layer * s_w[o] / s_out` is an f32 and `f32(acc) * m_o` is a single IEEE
//!   multiplication (no FMA), identical on every ISA;
//! - fc: u8 features x s8 weights, int32 accumulation (wrapping; exact while
//!   `4 h h * 255 * 127 < 2^31`, i.e. `n <= 256`), then `out = f32(acc) * (s_6 * s_w[m]) + b[m]`
//!   (a multiplication and an addition, each rounded, no FMA); by default the weights are two
//!   terms, the per-row int8 weights and their per-row quantised residual in int4 (see
//!   [`FcWeights`]), `out = (f32(acc1) s1 + b) + f32(acc2) s2`. The int4 residual
//!   `q2 in [-7, 7]` is stored as the nibble `q2 + 8`, two per byte, and multiplied as such
//!   (u8 features x 4-bit weights in the same `vpdpbusd`), `acc2 = sum u x - 8 sum x`.
//!
//! Rounding is round-half-to-even everywhere. All integer sums are exact (or wrap identically),
//! so every kernel set ([`Tier`]) gives bit-identical outputs.
//!
//! Layouts: activations are channels-last bytes with a one-pixel border, `[h + 2][w + 2][c]`.
//! A 3x3 convolution reads, per output pixel and kernel row `ky`, the `3 c` contiguous bytes of
//! the three input pixels (`c = 32`: 96 bytes = 24 groups of 4; conv1, `c = 2`: 6 bytes read
//! as 8 = 2 groups, the 2 extra bytes multiplied by zero weights); weights are packed
//! `[ky][group][cout = 32][4]` (the `vpdpbusd` layout: one broadcast group of 4 input bytes
//! times 16 output channels x 4 weights per instruction).
//!
//! [`Tier::Amx`] runs conv2..conv5 as AMX tile products (`cnn/int8_amx.rs`), conv1 and fc
//! on the VNNI kernels; its tiles read up to 32 bytes past a window, so the activation buffers
//! carry `ACT_SLACK` zero bytes at the end (for every ISA).

use serde_json::Value;

use super::{feature_size, CnnModel, CHANNELS, HEAD_CHANNELS, IN_CHANNELS};
use crate::cpu::{self, Tier};
use crate::error::{Error, Result};
use crate::kernels::rne_small;

/// Names of the `int8_calibration` points, in forward order.
pub const CALIBRATION_POINTS: [&str; 8] = [
    "input", "conv1", "conv2", "conv3", "conv4", "conv5", "conv6", "fc",
];

/// Groups of 4 input bytes per kernel row for conv1 (6 bytes used of 8).
const G1: usize = 2;
/// Groups of 4 input bytes per kernel row for conv2..conv5 (3 pixels x 32 channels).
const G32: usize = 3 * CHANNELS / 4;
/// Extra bytes after the conv1 input buffer (its 8-byte reads pass the last pixel by 2).
const INPUT_SLACK: usize = 16;
/// Weights per packed int4 group: byte `i` of a group's 64 bytes holds weight `i` in its low
/// nibble and weight `64 + i` in its high nibble.
pub(super) const FC4_GROUP: usize = 128;
/// Alignment of the fc rows and of the feature vector (bytes): whole int4 groups.
const FC_ALIGN: usize = FC4_GROUP;
/// Zero bytes after each 32-channel activation buffer (the AMX tile rows read 128 bytes from a
/// 96-byte window start).
const ACT_SLACK: usize = 64;
#[cfg(target_arch = "x86_64")]
const _: () = assert!(ACT_SLACK >= super::int8_amx::READ - 3 * CHANNELS);

/// 64 bytes, 64-byte aligned (AMX weight tiles and scratch).
#[derive(Debug, Clone, Copy)]
#[repr(C, align(64))]
pub(super) struct Line64(pub(super) [u8; 64]);

/// A zero-initialised byte buffer starting on a 64-byte boundary (the activations: AMX tile
/// rows that straddle cache lines load markedly slower); derefs to `[u8]`.
#[derive(Debug, Clone)]
pub(super) struct Bytes64 {
    lines: Vec<Line64>,
    len: usize,
}

impl Bytes64 {
    fn zeroed(len: usize) -> Self {
        Bytes64 {
            lines: vec![Line64([0; 64]); len.div_ceil(64)],
            len,
        }
    }

    fn capacity(&self) -> usize {
        64 * self.lines.capacity()
    }
}

impl std::ops::Deref for Bytes64 {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        // SAFETY: `Line64` is `repr(C)` around `[u8; 64]` (no padding) and `len <= 64 lines`.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr() as *const u8, self.len) }
    }
}

impl std::ops::DerefMut for Bytes64 {
    fn deref_mut(&mut self) -> &mut [u8] {
        // SAFETY: as in `deref`, uniquely borrowed.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr() as *mut u8, self.len) }
    }
}

impl PartialEq for Bytes64 {
    fn eq(&self, other: &Self) -> bool {
        **self == **other
    }
}

/// Which calibrated value clips each activation tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Int8Clip {
    /// The `percentile` entry (values beyond it saturate); the export's suggestion.
    Percentile,
    /// The `absmax` entry (no saturation on the calibration data, coarser steps). The default:
    /// with unsigned 8-bit activations (255 steps) it was the more accurate on the trained
    /// quick-size model (4.5 % vs 7.2 % relative RMS).
    #[default]
    Absmax,
}

/// Quantisation choices of [`CnnInt8Forward::with_options`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Int8Options {
    /// Activation clips from the calibration.
    pub clip: Int8Clip,
    /// Storage of the fc weights (the largest tensor: it is read once per frame).
    pub fc: FcWeights,
}

/// How the fully connected layer's weights are stored. The fc weights dominate the int8
/// error of a trained model with one int8 term (3.5 % of the 4.5 % on the quick-size model),
/// hence the two-term default; its residual in int4 is 14 times finer than one int8 term and
/// reads 1.5 times the bytes of one term instead of 2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FcWeights {
    /// One per-row int8 term, `w ~ s1 q1`, `s1 = max|w| / 127` (8-bit weights).
    Single,
    /// `w ~ s1 q1 + s2 q2` with `q2` the per-row int8 quantised residual `w - s1 q1`
    /// (`s2 = max|r| / 127`): about 15-bit weights, twice the bytes of one term.
    Int8Residual,
    /// As [`FcWeights::Int8Residual`] with `q2` in int4 (`[-7, 7]`, `s2 = max|r| / 7 <= s1 /
    /// 14`): about 12-bit weights, 1.5 times the bytes of one term.
    #[default]
    Int4Residual,
}

impl FcWeights {
    /// Every storage.
    pub const ALL: [FcWeights; 3] = [
        FcWeights::Single,
        FcWeights::Int8Residual,
        FcWeights::Int4Residual,
    ];
}

/// Clip values `[input, conv1, .., conv6]` from the model's `int8_calibration` metadata.
///
/// Errors when the metadata is missing, not JSON, lacks a point, or a needed `scale` or clip
/// value is non-finite or not positive (a clip of 0 with a positive `scale`, the export's
/// convention for an all-zero tensor, gives `127 * scale`).
pub fn calibration_clips(model: &CnnModel, clip: Int8Clip) -> Result<[f64; 7]> {
    let bad = |reason: String| Error::value("int8_calibration", reason);
    let text = model
        .metadata
        .get("int8_calibration")
        .ok_or_else(|| bad("metadata `int8_calibration` is missing".into()))?;
    let v: Value = serde_json::from_str(text).map_err(|e| bad(format!("not JSON: {e}")))?;
    let points = v
        .get("points")
        .and_then(Value::as_array)
        .ok_or_else(|| bad("no `points` list".into()))?;
    let mut out = [0f64; 7];
    for (k, name) in CALIBRATION_POINTS[..7].iter().enumerate() {
        let p = points
            .iter()
            .find(|p| p.get("name").and_then(Value::as_str) == Some(name))
            .ok_or_else(|| bad(format!("point `{name}` is missing")))?;
        let num = |key: &str| -> Result<f64> {
            p.get(key).and_then(Value::as_f64).ok_or_else(|| {
                bad(format!(
                    "point `{name}`: `{key}` is missing or not a number"
                ))
            })
        };
        let scale = num("scale")?;
        if !(scale.is_finite() && scale > 0.0) {
            return Err(bad(format!(
                "point `{name}`: scale {scale} is not positive"
            )));
        }
        let key = match clip {
            Int8Clip::Percentile => "percentile",
            Int8Clip::Absmax => "absmax",
        };
        let mut c = num(key)?;
        if c == 0.0 {
            c = 127.0 * scale;
        }
        if !(c.is_finite() && c > 0.0 && c < 1e30) {
            return Err(bad(format!("point `{name}`: {key} {c} is not positive")));
        }
        out[k] = c;
    }
    Ok(out)
}

/// One quantised 3x3 convolution (32 output channels).
#[derive(Debug, Clone)]
pub(super) struct QConv {
    /// `[3 ky][G][32 cout][4]` int8 weights.
    pub(super) w: Vec<i8>,
    /// The same as i16 (AVX2 kernels only; empty otherwise).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(super) w16: Vec<i16>,
    /// Transformed weights of the fast algorithms, with [`Tier::Avx2`] only (empty otherwise):
    /// Winograd F(4x4, 3x3) for the stride-1 conv2, conv4, conv5
    /// (`int8_wino::winograd_weights`), the stride-2 tiles for conv3
    /// (`int8_wino_s2::stride2_weights`).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(super) wino: Vec<i16>,
    /// conv1's weights as `[9 taps][32 cout][2 cin]` int16 (conv1 with [`Tier::Avx2`] only;
    /// empty otherwise), for `int8_x86::conv1_avx2`.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(super) pairs: Vec<i16>,
    /// AMX B tiles (conv2..conv5 with [`Tier::Amx`] only; empty otherwise), see
    /// `int8_amx::pack_weights`.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(super) wt: Vec<Line64>,
    /// int32 bias per output channel (input offset compensation included for conv1).
    pub(super) bias: [i32; CHANNELS],
    /// Requantisation multiplier per output channel, `s_in * s_w / s_out`.
    pub(super) mult: [f32; CHANNELS],
}

/// int8 inference state; [`CnnInt8Forward::forward`] does not allocate.
#[derive(Debug, Clone)]
pub struct CnnInt8Forward {
    isa: Tier,
    options: Int8Options,
    n: usize,
    num_modes: usize,
    /// Input scale `s_in` (per unit of the normalised differences).
    in_scale: f32,
    pub(super) conv: [QConv; 5],
    head_w: [[i8; CHANNELS]; HEAD_CHANNELS],
    head_bias: [i32; HEAD_CHANNELS],
    head_mult: [f32; HEAD_CHANNELS],
    /// `[R M][kp]` int8 (`R` = 2 with [`FcWeights::Int8Residual`], else 1), rows zero padded
    /// to `kp` (a multiple of [`FC_ALIGN`]); rows `M ..` are the residual term.
    fc_w: Vec<i8>,
    /// With [`FcWeights::Int4Residual`]: the residual term, `[M][kp / 2]` bytes, nibbles
    /// `q2 + 8` packed by groups of [`FC4_GROUP`] (padding: 8, i.e. zero); else empty.
    fc_w4: Vec<u8>,
    /// Dequantisation per row, `s_6 * s_w[m]` (`R M`).
    fc_scale: Vec<f32>,
    fc_b: Vec<f32>,
    /// Input, `[n + 2][n + 2][2]` bytes `q + 128` (border 128), then `INPUT_SLACK` bytes.
    x0: Vec<u8>,
    /// Full-size activations, `[n + 2][n + 2][32]` u8, zero border, then `ACT_SLACK` zeros
    /// (also `b`, `c`, `d`); 64-byte aligned.
    pub(super) a: Bytes64,
    pub(super) b: Bytes64,
    /// Half-size activations, `[h + 2][h + 2][32]` u8, zero border.
    pub(super) c: Bytes64,
    pub(super) d: Bytes64,
    /// conv6 output in (C, H, W) order, `kp` bytes (zero after `4 h h`).
    pub(super) feat: Vec<u8>,
    /// fc accumulators, `R M`.
    pub(super) acc: Vec<i32>,
    /// AMX int32 scratch (`int8_amx::SCRATCH_LINES` lines with [`Tier::Amx`], else empty).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    amx_scratch: Vec<Line64>,
}

/// `round_half_even(x)` clamped to `[lo, hi]` (x finite or infinite, not NaN).
fn round_clamp(x: f64, lo: f64, hi: f64) -> f64 {
    x.round_ties_even().clamp(lo, hi)
}

/// Per-output-channel symmetric quantisation of `rows` (each a row of one output channel).
fn quantise_rows<'a>(rows: impl Iterator<Item = &'a [f32]>) -> (Vec<Vec<i8>>, Vec<f64>) {
    quantise_rows_to(rows, 127.0)
}

/// As [`quantise_rows`] to `[-qmax, qmax]`: `s = max|w| / qmax` (1 for an all-zero row).
fn quantise_rows_to<'a>(
    rows: impl Iterator<Item = &'a [f32]>,
    qmax: f64,
) -> (Vec<Vec<i8>>, Vec<f64>) {
    let mut q = Vec::new();
    let mut scales = Vec::new();
    for r in rows {
        let amax = r.iter().fold(0f64, |m, &v| m.max(f64::from(v).abs()));
        let s = if amax > 0.0 { amax / qmax } else { 1.0 };
        q.push(
            r.iter()
                .map(|&v| round_clamp(f64::from(v) / s, -qmax, qmax) as i8)
                .collect(),
        );
        scales.push(s);
    }
    (q, scales)
}

/// Packs int4 rows (values in `[-7, 7]`, each at most `kp` long) as `[rows][kp / 2]` bytes of
/// nibbles `q + 8`, by groups of [`FC4_GROUP`] weights (the layout of `CnnInt8Forward::fc_w4`).
pub(super) fn pack_int4_rows(rows: &[Vec<i8>], kp: usize) -> Vec<u8> {
    debug_assert!(kp.is_multiple_of(FC4_GROUP));
    let half = FC4_GROUP / 2;
    let mut out = vec![0u8; rows.len() * kp / 2];
    for (row, dst) in rows.iter().zip(out.chunks_exact_mut(kp / 2)) {
        let nib = |j: usize| (row.get(j).copied().unwrap_or(0) + 8) as u8;
        for (g, bytes) in dst.chunks_exact_mut(half).enumerate() {
            for (i, b) in bytes.iter_mut().enumerate() {
                let j = g * FC4_GROUP + i;
                *b = nib(j) | (nib(j + half) << 4);
            }
        }
    }
    out
}

fn quant_bias(b: f32, s: f64) -> i32 {
    round_clamp(f64::from(b) / s, -1073741824.0, 1073741824.0) as i32
}

fn checked_mult(m: f64) -> Result<f32> {
    let f = m as f32;
    if f.is_finite() && f > 0.0 {
        Ok(f)
    } else {
        Err(Error::value(
            "int8_calibration",
            format!("requantisation multiplier {m} is not a positive finite f32"),
        ))
    }
}

/// Packs the int8 weights `q[o][(ky * 3 + kx) * cin + i]` of a 3x3 convolution with `cin`
/// input channels (2 or 32) into the kernel layout `[3 ky][G][32 cout][4]`.
pub(super) fn pack_conv(q: &[Vec<i8>], cin: usize) -> Vec<i8> {
    let g = if cin == IN_CHANNELS { G1 } else { G32 };
    let mut w = vec![0i8; 3 * g * CHANNELS * 4];
    for (o, qo) in q.iter().enumerate() {
        for ky in 0..3 {
            for kx in 0..3 {
                for i in 0..cin {
                    let r = kx * cin + i; // byte within the kernel row
                    let t = (ky * 3 + kx) * cin + i;
                    w[((ky * g + r / 4) * CHANNELS + o) * 4 + r % 4] = qo[t];
                }
            }
        }
    }
    w
}

/// Quantises conv `l` (0..5) of `model`; `s_in` / `s_out` are its activation scales.
fn quantise_conv(model: &CnnModel, l: usize, s_in: f64, s_out: f64, isa: Tier) -> Result<QConv> {
    let cin = if l == 0 { IN_CHANNELS } else { CHANNELS };
    let src = &model.conv_w[l]; // [ky][kx][cin][32]
    let rows: Vec<Vec<f32>> = (0..CHANNELS)
        .map(|o| {
            (0..9 * cin)
                .map(|t| src[t * CHANNELS + o])
                .collect::<Vec<f32>>()
        })
        .collect();
    let (q, sw) = quantise_rows(rows.iter().map(Vec::as_slice));
    let w = pack_conv(&q, cin);
    let mut bias = [0i32; CHANNELS];
    let mut mult = [0f32; CHANNELS];
    for o in 0..CHANNELS {
        bias[o] = quant_bias(model.conv_b[l][o], s_in * sw[o]);
        if l == 0 {
            // The input bytes are q + 128: remove 128 * sum(w).
            let sum: i32 = q[o].iter().map(|&v| i32::from(v)).sum();
            bias[o] -= 128 * sum;
        }
        mult[o] = checked_mult(s_in * sw[o] / s_out)?;
    }
    let w16 = if isa == Tier::Avx2 {
        w.iter().map(|&v| i16::from(v)).collect()
    } else {
        Vec::new()
    };
    #[cfg(target_arch = "x86_64")]
    let wino = match (isa, l) {
        (Tier::Avx2, 1 | 3 | 4) => super::int8_wino::winograd_weights(&q),
        (Tier::Avx2, 2) => super::int8_wino_s2::stride2_weights(&q),
        _ => Vec::new(),
    };
    #[cfg(not(target_arch = "x86_64"))]
    let wino = Vec::new();
    let pairs = if isa == Tier::Avx2 && l == 0 {
        (0..9 * CHANNELS * IN_CHANNELS)
            .map(|i| {
                let (tap, o, c) = (i / (CHANNELS * 2), (i / 2) % CHANNELS, i % 2);
                i16::from(q[o][tap * IN_CHANNELS + c])
            })
            .collect()
    } else {
        Vec::new()
    };
    #[cfg(target_arch = "x86_64")]
    let wt = if isa == Tier::Amx && l > 0 {
        super::int8_amx::pack_weights(&w, &bias)
    } else {
        Vec::new()
    };
    #[cfg(not(target_arch = "x86_64"))]
    let wt = Vec::new();
    Ok(QConv {
        w,
        w16,
        wino,
        pairs,
        wt,
        bias,
        mult,
    })
}

impl CnnInt8Forward {
    /// Quantises `model` (default [`Int8Options`]) and allocates every buffer, with the
    /// fastest kernels of this CPU. Errors when the model has no usable `int8_calibration`.
    pub fn new(model: &CnnModel) -> Result<Self> {
        Self::with_options(model, Tier::detect(), Int8Options::default())
    }

    /// As [`CnnInt8Forward::new`] with the given kernels: the highest int8 variant
    /// ([`crate::cpu::CNN_INT8_TIERS`]) at or below both `isa` and the selected tier
    /// ([`crate::cpu::tier`]).
    pub fn with_isa(model: &CnnModel, isa: Tier) -> Result<Self> {
        Self::with_options(model, isa, Int8Options::default())
    }

    /// As [`CnnInt8Forward::with_isa`] with the given quantisation choices.
    pub fn with_options(model: &CnnModel, isa: Tier, options: Int8Options) -> Result<Self> {
        cpu::selection()?;
        // The highest variant of these kernels at or below both the request and the selected
        // tier (`crate::cpu::tier`).
        let isa = cpu::pick(cpu::CNN_INT8_TIERS, isa.min(cpu::tier()));
        let clips = calibration_clips(model, options.clip)?;
        // Activation scales: input symmetric int8, the rest unsigned 8 bit.
        let mut s = [0f64; 7];
        s[0] = clips[0] / 127.0;
        for k in 1..7 {
            s[k] = clips[k] / 255.0;
        }
        let conv = [
            quantise_conv(model, 0, s[0], s[1], isa)?,
            quantise_conv(model, 1, s[1], s[2], isa)?,
            quantise_conv(model, 2, s[2], s[3], isa)?,
            quantise_conv(model, 3, s[3], s[4], isa)?,
            quantise_conv(model, 4, s[4], s[5], isa)?,
        ];
        let (hq, hs) = quantise_rows(model.head_w.iter().map(|r| r.as_slice()));
        let mut head_w = [[0i8; CHANNELS]; HEAD_CHANNELS];
        let mut head_bias = [0i32; HEAD_CHANNELS];
        let mut head_mult = [0f32; HEAD_CHANNELS];
        for o in 0..HEAD_CHANNELS {
            head_w[o].copy_from_slice(&hq[o]);
            head_bias[o] = quant_bias(model.head_b[o], s[5] * hs[o]);
            head_mult[o] = checked_mult(s[5] * hs[o] / s[6])?;
        }
        let n = model.n;
        let m = model.num_modes;
        let h = feature_size(n);
        let k = HEAD_CHANNELS * h * h;
        let kp = k.div_ceil(FC_ALIGN) * FC_ALIGN;
        let (mut fq, mut fs) = quantise_rows(model.fc_w.chunks_exact(k));
        let mut fc_w4 = Vec::new();
        if options.fc != FcWeights::Single {
            let resid: Vec<f32> = model
                .fc_w
                .chunks_exact(k)
                .zip(fq.iter().zip(&fs))
                .flat_map(|(w, (q, &sw))| {
                    w.iter()
                        .zip(q)
                        .map(move |(&w, &q)| (f64::from(w) - f64::from(q) * sw) as f32)
                })
                .collect();
            if options.fc == FcWeights::Int8Residual {
                let (rq, rs) = quantise_rows(resid.chunks_exact(k));
                fq.extend(rq);
                fs.extend(rs);
            } else {
                let (rq, rs) = quantise_rows_to(resid.chunks_exact(k), 7.0);
                fc_w4 = pack_int4_rows(&rq, kp);
                fs.extend(rs);
            }
        }
        let mut fc_w = vec![0i8; fq.len() * kp];
        for (r, row) in fq.iter().enumerate() {
            fc_w[r * kp..r * kp + k].copy_from_slice(row);
        }
        let fc_scale: Vec<f32> = fs.iter().map(|&w| (s[6] * w) as f32).collect();
        let np = n + 2;
        let mut x0 = vec![128u8; np * np * IN_CHANNELS + INPUT_SLACK];
        for v in &mut x0[np * np * IN_CHANNELS..] {
            *v = 0;
        }
        Ok(CnnInt8Forward {
            isa,
            options,
            n,
            num_modes: m,
            in_scale: s[0] as f32,
            conv,
            head_w,
            head_bias,
            head_mult,
            fc_w,
            fc_w4,
            fc_scale,
            fc_b: model.fc_b.clone(),
            x0,
            a: Bytes64::zeroed(np * np * CHANNELS + ACT_SLACK),
            b: Bytes64::zeroed(np * np * CHANNELS + ACT_SLACK),
            c: Bytes64::zeroed((h + 2) * (h + 2) * CHANNELS + ACT_SLACK),
            d: Bytes64::zeroed((h + 2) * (h + 2) * CHANNELS + ACT_SLACK),
            feat: vec![0; kp],
            acc: vec![0; fs.len()],
            amx_scratch: Self::amx_scratch(isa),
        })
    }

    #[cfg(target_arch = "x86_64")]
    fn amx_scratch(isa: Tier) -> Vec<Line64> {
        if isa == Tier::Amx {
            vec![Line64([0; 64]); super::int8_amx::SCRATCH_LINES]
        } else {
            Vec::new()
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    fn amx_scratch(_isa: Tier) -> Vec<Line64> {
        Vec::new()
    }

    /// The kernels in use.
    pub fn isa(&self) -> Tier {
        self.isa
    }

    /// The quantisation choices in use.
    pub fn options(&self) -> Int8Options {
        self.options
    }

    /// Input size `n` (the input is `2 n n` floats, NCHW).
    pub fn n(&self) -> usize {
        self.n
    }

    /// Number of outputs `M`.
    pub fn num_modes(&self) -> usize {
        self.num_modes
    }

    /// Total capacity (bytes) of the activation buffers; constant over the object's life.
    pub fn buffer_capacity(&self) -> usize {
        self.x0.capacity()
            + self.a.capacity()
            + self.b.capacity()
            + self.c.capacity()
            + self.d.capacity()
            + self.feat.capacity()
            + 4 * self.acc.capacity()
            + 64 * self.amx_scratch.capacity()
    }

    /// Runs the network on `input` (`[2][n][n]`, NCHW: channel 0 = x, 1 = y normalised
    /// differences) into `out` (`M` floats, the same units as [`CnnForward`](super::CnnForward)).
    /// No heap allocation. Wrong lengths or non-finite input are errors (`out` untouched).
    pub fn forward(&mut self, input: &[f32], out: &mut [f32]) -> Result<()> {
        self.forward_with(input, out, None)
    }

    /// [`Self::forward`] with layers run in blocks through `runner` (which may share them with
    /// another thread): the fully connected layer in blocks of [`FC_BLOCK_ROWS`] rows and, on
    /// the VNNI and AMX paths, conv3..conv5 in blocks of 4 output rows. The same bits either
    /// way: every output is the same exact int32 sum and requantisation whichever thread and
    /// kernel computes it. No heap allocation.
    pub fn forward_with(
        &mut self,
        input: &[f32],
        out: &mut [f32],
        runner: Option<&dyn BlockRunner>,
    ) -> Result<()> {
        let n = self.n;
        if input.len() != IN_CHANNELS * n * n {
            return Err(Error::shape("cnn input", IN_CHANNELS * n * n, input.len()));
        }
        if out.len() != self.num_modes {
            return Err(Error::shape("cnn output", self.num_modes, out.len()));
        }
        if !crate::kernels::all_finite(input) {
            return Err(Error::NonFinite("cnn input"));
        }
        self.load_input(input);
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `with_options` only keeps an ISA the CPU supports.
            Tier::Avx512Vnni => unsafe { self.layers_vnni(runner) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Tier::Avx2 => unsafe { self.layers_avx2(runner) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above (AMX usable, with AVX-512 VNNI).
            Tier::Amx => unsafe { self.layers_amx(runner) },
            _ => self.layers_portable(),
        }
        self.fc(runner);
        let m = self.num_modes;
        let (acc1, acc2) = self.acc.split_at(m);
        let (sc1, sc2) = self.fc_scale.split_at(m);
        for (((o, &a), &s), &b) in out.iter_mut().zip(acc1).zip(sc1).zip(&self.fc_b) {
            let p = a as f32 * s;
            *o = p + b;
        }
        // Residual term (empty with `FcWeights::Single`): `(a1 s1 + b) + a2 s2`, each rounded.
        for ((o, &a), &s) in out.iter_mut().zip(acc2).zip(sc2) {
            let p = a as f32 * s;
            *o += p;
        }
        Ok(())
    }

    /// Quantises the NCHW input into the padded channels-last `x0` (border stays 128).
    fn load_input(&mut self, input: &[f32]) {
        let n = self.n;
        let np = n + 2;
        let s = self.in_scale;
        let (cx, cy) = input.split_at(n * n);
        let q = |v: f32| quantise_input(v, s);
        for y in 0..n {
            let dst = &mut self.x0
                [((y + 1) * np + 1) * IN_CHANNELS..((y + 1) * np + 1 + n) * IN_CHANNELS];
            let (rx, ry) = (&cx[y * n..(y + 1) * n], &cy[y * n..(y + 1) * n]);
            #[cfg(target_arch = "x86_64")]
            if matches!(self.isa, Tier::Avx512Vnni | Tier::Amx) {
                // SAFETY: these ISAs are only kept where the CPU has AVX-512F/BW.
                unsafe { super::int8_x86::quantise_row_avx512(rx, ry, s, dst) };
                continue;
            }
            for ((d, &vx), &vy) in dst.chunks_exact_mut(IN_CHANNELS).zip(rx).zip(ry) {
                d[0] = q(vx);
                d[1] = q(vy);
            }
        }
    }

    /// `acc = fc_w feat` (int32), in blocks of [`FC_BLOCK_ROWS`] rows through `runner` if
    /// given, else in one go.
    fn fc(&mut self, runner: Option<&dyn BlockRunner>) {
        let isa = self.isa;
        let kp = self.feat.len();
        let rows = self.acc.len();
        // Rows `n8 ..` are the packed int4 residual (if any).
        let n8 = self.fc_w.len() / kp;
        // One block of rows; `acc` is only written through disjoint row ranges.
        let acc = SyncPtr(self.acc.as_mut_ptr());
        let (w, w4, x) = (&self.fc_w[..], &self.fc_w4[..], &self.feat[..]);
        // The int4 nibbles carry an offset of 8: `sum (u - 8) x = sum u x - 8 sum x`.
        let offset = if w4.is_empty() {
            0
        } else {
            x.iter()
                .fold(0i32, |s, &v| s.wrapping_add(i32::from(v)))
                .wrapping_mul(8)
        };
        // SAFETY (for every caller below): `a .. b` lies within `acc`, and the row ranges of
        // the blocks of one call are disjoint.
        let rows_of =
            |a: usize, b: usize| unsafe { std::slice::from_raw_parts_mut(acc.get().add(a), b - a) };
        let block = |r0: usize, r1: usize| {
            let (a0, a1) = (r0.min(n8), r1.min(n8));
            if a0 < a1 {
                let w = &w[a0 * kp..a1 * kp];
                let acc = rows_of(a0, a1);
                match isa {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: `with_options` only keeps an ISA the CPU supports.
                    Tier::Avx512Vnni | Tier::Amx => unsafe { super::int8_x86::fc_vnni(w, x, acc) },
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: as above.
                    Tier::Avx2 => unsafe { super::int8_x86::fc_avx2(w, x, acc) },
                    _ => fc_portable(w, x, acc),
                }
            }
            let (b0, b1) = (r0.max(n8), r1.max(n8));
            if b0 < b1 {
                let w4 = &w4[(b0 - n8) * kp / 2..(b1 - n8) * kp / 2];
                let acc = rows_of(b0, b1);
                match isa {
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: as above.
                    Tier::Avx512Vnni | Tier::Amx => unsafe {
                        super::int8_x86::fc4_vnni(w4, x, offset, acc)
                    },
                    #[cfg(target_arch = "x86_64")]
                    // SAFETY: as above.
                    Tier::Avx2 => unsafe { super::int8_x86::fc4_avx2(w4, x, offset, acc) },
                    _ => fc4_portable(w4, x, offset, acc),
                }
            }
        };
        match runner {
            Some(r) => r.run(rows.div_ceil(FC_BLOCK_ROWS), &|b| {
                block(b * FC_BLOCK_ROWS, ((b + 1) * FC_BLOCK_ROWS).min(rows))
            }),
            None => block(0, rows),
        }
    }

    /// conv2 (`layer` 1, AVX2 path only), conv3 (2), conv4 (3) or conv5 (4) on the AVX2, VNNI
    /// or AMX path: in blocks of [`CONV_BLOCK_ROWS`] output rows through `runner`, or without
    /// one as a single block of every row. A block runs on AMX tiles if the ISA has them and
    /// the one AMX scratch is free (whichever thread takes it first), else with VNNI (AVX2 on
    /// the AVX2 path, through the tiles of `int8_wino` / `int8_wino_s2`): the same bytes
    /// either way.
    #[cfg(target_arch = "x86_64")]
    fn conv_shared(&mut self, layer: usize, runner: Option<&dyn BlockRunner>) {
        use super::int8_amx::conv_amx_rows;
        use super::int8_wino::conv_wino_avx2_rows;
        use super::int8_wino_s2::conv_s2_avx2_rows;
        use super::int8_x86::{conv_avx2_rows, conv_vnni_rows};
        use std::sync::atomic::{AtomicBool, Ordering};
        debug_assert!(matches!(
            self.isa,
            Tier::Avx2 | Tier::Avx512Vnni | Tier::Amx
        ));
        debug_assert!(layer >= 2 || self.isa == Tier::Avx2);
        let use_avx2 = self.isa == Tier::Avx2;
        let n = self.n;
        let h = feature_size(n);
        let (np, hp, s32) = (n + 2, h + 2, CHANNELS);
        // Input, output, input row bytes, window step, stride, output size.
        let (inp, out, row_bytes, step, stride, ho): (&[u8], &mut [u8], _, _, _, _) = match layer {
            1 => (&self.a, &mut self.b, np * s32, s32, 1, n),
            2 => (&self.b, &mut self.c, np * s32, 2 * s32, 2, h),
            3 => (&self.c, &mut self.d, hp * s32, s32, 1, h),
            _ => (&self.d, &mut self.c, hp * s32, s32, 1, h),
        };
        let q = &self.conv[layer];
        let fast = use_avx2 && !q.wino.is_empty();
        let out = (SyncPtr(out.as_mut_ptr()), out.len());
        let use_amx = self.isa == Tier::Amx;
        let scratch = (
            SyncPtr(self.amx_scratch.as_mut_ptr()),
            self.amx_scratch.len(),
        );
        let amx_free = AtomicBool::new(true);
        let block = |rows: std::ops::Range<usize>| {
            let o = (out.0.get(), out.1);
            if use_amx
                && amx_free
                    .compare_exchange(true, false, Ordering::Acquire, Ordering::Relaxed)
                    .is_ok()
            {
                // SAFETY: AMX is available (`use_amx`); this block alone holds the scratch
                // (the flag) and alone writes output rows `rows` (blocks are disjoint, the
                // runner returns after all of them); the buffers carry their zero slack.
                unsafe {
                    let sc = std::slice::from_raw_parts_mut(scratch.0.get(), scratch.1);
                    conv_amx_rows(inp, row_bytes, step, stride, q, o, ho, rows, sc);
                }
                amx_free.store(true, Ordering::Release);
            } else if fast && stride == 1 {
                // SAFETY: the ISA has AVX2; the rows as above.
                unsafe { conv_wino_avx2_rows(inp, row_bytes, q, o, ho, rows) };
            } else if fast {
                // SAFETY: as above.
                unsafe { conv_s2_avx2_rows(inp, row_bytes, q, o, ho, rows) };
            } else if use_avx2 {
                // SAFETY: the ISA has AVX2; the rows as above.
                unsafe { conv_avx2_rows::<G32>(inp, row_bytes, step, stride, q, o, ho, rows) };
            } else {
                // SAFETY: the ISA has AVX-512 VNNI; the rows as above.
                unsafe { conv_vnni_rows::<G32>(inp, row_bytes, step, stride, q, o, ho, rows) };
            }
        };
        match runner {
            Some(r) => r.run(ho.div_ceil(CONV_BLOCK_ROWS), &|b| {
                block(b * CONV_BLOCK_ROWS..((b + 1) * CONV_BLOCK_ROWS).min(ho))
            }),
            None => block(0..ho),
        }
    }

    fn layers_portable(&mut self) {
        let n = self.n;
        let h = feature_size(n);
        let np = n + 2;
        let hp = h + 2;
        let cc = &self.conv;
        let s2 = IN_CHANNELS;
        let s32 = CHANNELS;
        conv_portable::<G1>(&self.x0, np * s2, s2, 1, &cc[0], &mut self.a, n);
        conv_portable::<G32>(&self.a, np * s32, s32, 1, &cc[1], &mut self.b, n);
        conv_portable::<G32>(&self.b, np * s32, 2 * s32, 2, &cc[2], &mut self.c, h);
        conv_portable::<G32>(&self.c, hp * s32, s32, 1, &cc[3], &mut self.d, h);
        conv_portable::<G32>(&self.d, hp * s32, s32, 1, &cc[4], &mut self.c, h);
        head(
            &self.head_w,
            &self.head_bias,
            &self.head_mult,
            &self.c,
            h,
            &mut self.feat,
        );
    }

    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn layers_avx2(&mut self, runner: Option<&dyn BlockRunner>) {
        let n = self.n;
        let h = feature_size(n);
        super::int8_x86::conv1_avx2(&self.x0, &self.conv[0], &mut self.a, n);
        for layer in 1..5 {
            self.conv_shared(layer, runner);
        }
        head(
            &self.head_w,
            &self.head_bias,
            &self.head_mult,
            &self.c,
            h,
            &mut self.feat,
        );
    }

    /// # Safety
    /// The CPU must support AVX-512F, AVX-512BW and AVX-512 VNNI.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn layers_vnni(&mut self, runner: Option<&dyn BlockRunner>) {
        use super::int8_x86::conv_vnni as conv;
        let n = self.n;
        let h = feature_size(n);
        let np = n + 2;
        let cc = &self.conv;
        let s2 = IN_CHANNELS;
        let s32 = CHANNELS;
        conv::<G1>(&self.x0, np * s2, s2, 1, &cc[0], &mut self.a, n);
        conv::<G32>(&self.a, np * s32, s32, 1, &cc[1], &mut self.b, n);
        for layer in 2..5 {
            self.conv_shared(layer, runner);
        }
        super::int8_x86::head_vnni(
            &self.head_w,
            &self.head_bias,
            &self.head_mult,
            &self.c,
            h,
            &mut self.feat,
        );
    }

    /// conv1 as [`Self::layers_vnni`], conv2..conv5 on AMX tiles (the fc: VNNI).
    ///
    /// # Safety
    /// [`Tier::Amx`] must be available.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    unsafe fn layers_amx(&mut self, runner: Option<&dyn BlockRunner>) {
        use super::int8_amx::conv_amx as conv;
        use super::int8_x86::conv_vnni;
        let n = self.n;
        let h = feature_size(n);
        let np = n + 2;
        let cc = &self.conv;
        let s2 = IN_CHANNELS;
        let s32 = CHANNELS;
        let sc = &mut self.amx_scratch;
        conv_vnni::<G1>(&self.x0, np * s2, s2, 1, &cc[0], &mut self.a, n);
        // SAFETY: AMX is available (caller); the buffers carry `ACT_SLACK` zero bytes.
        unsafe { conv(&self.a, np * s32, s32, 1, &cc[1], &mut self.b, n, sc) };
        for layer in 2..5 {
            self.conv_shared(layer, runner);
        }
        super::int8_x86::head_vnni(
            &self.head_w,
            &self.head_bias,
            &self.head_mult,
            &self.c,
            h,
            &mut self.feat,
        );
    }
}

/// Rows of the fully connected layer per block of [`CnnInt8Forward::forward_with`].
pub const FC_BLOCK_ROWS: usize = 64;

/// Runs blocks of work, possibly on several threads (e.g. [`crate::mvm::MvmHelper`]).
pub trait BlockRunner {
    /// Calls `f(b)` once for every `b < blocks`, in any order and on any of its threads, and
    /// returns when all calls have returned.
    fn run(&self, blocks: usize, f: &(dyn Fn(usize) + Sync));
}

/// A pointer that may be shared between the threads of a [`BlockRunner`] (each block writes
/// its own part of the buffer).
struct SyncPtr<T>(*mut T);
impl<T> Clone for SyncPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SyncPtr<T> {}
// SAFETY: used only for disjoint writes by the blocks of one `run`, which returns after them
// (and, for the AMX scratch, by one block at a time: see `conv_shared`).
unsafe impl<T> Sync for SyncPtr<T> {}
// SAFETY: as above.
unsafe impl<T> Send for SyncPtr<T> {}

impl<T> SyncPtr<T> {
    /// The pointer (a method, so that closures capture the `Sync` wrapper, not its field).
    fn get(self) -> *mut T {
        self.0
    }
}

/// Output rows per block of the convolutions shared through a [`BlockRunner`].
const CONV_BLOCK_ROWS: usize = 4;

/// The portable fc: `acc[r] = sum_j w[r][j] x[j]` (int32, exact).
fn fc_portable(w: &[i8], x: &[u8], acc: &mut [i32]) {
    let kp = x.len();
    for (r, a) in acc.iter_mut().enumerate() {
        let row = &w[r * kp..(r + 1) * kp];
        *a = row.iter().zip(x).fold(0i32, |s, (&w, &x)| {
            s.wrapping_add(i32::from(w) * i32::from(x))
        });
    }
}

/// int4 fc accumulators `acc[m] = sum_j u[m, j] x[j] - offset` (wrapping int32), `u` the
/// nibbles of the packed rows `w4` (`[M][kp / 2]`, see [`pack_int4_rows`]), `offset = 8 sum x`.
pub(super) fn fc4_portable(w4: &[u8], x: &[u8], offset: i32, acc: &mut [i32]) {
    let kp = x.len();
    let half = FC4_GROUP / 2;
    for (r, a) in acc.iter_mut().enumerate() {
        let row = &w4[r * kp / 2..(r + 1) * kp / 2];
        let mut s = 0i32;
        for (wg, xg) in row.chunks_exact(half).zip(x.chunks_exact(FC4_GROUP)) {
            for (i, &b) in wg.iter().enumerate() {
                let lo = i32::from(b & 15) * i32::from(xg[i]);
                let hi = i32::from(b >> 4) * i32::from(xg[half + i]);
                s = s.wrapping_add(lo).wrapping_add(hi);
            }
        }
        *a = s.wrapping_sub(offset);
    }
}

/// The requantisation shared by every kernel: `round_half_even(clamp(f32(acc) * m, 0, 255))`.
#[inline(always)]
pub(super) fn requant(acc: i32, m: f32) -> u8 {
    rne_small((acc as f32 * m).clamp(0.0, 255.0)) as u8
}

/// conv6 (1x1, 32 -> 4) + ReLU from the padded `[h + 2][h + 2][32]` bytes into `feat`
/// (C, H, W order; the padding after `4 h h` is left zero). Shared by every ISA.
fn head(
    w: &[[i8; CHANNELS]; HEAD_CHANNELS],
    bias: &[i32; HEAD_CHANNELS],
    mult: &[f32; HEAD_CHANNELS],
    c: &[u8],
    h: usize,
    feat: &mut [u8],
) {
    for y in 0..h {
        for x in 0..h {
            head_pixel(w, bias, mult, c, h, y, x, feat);
        }
    }
}

/// The head's 4 outputs of pixel `(y, x)` (see [`head`]).
#[inline]
#[allow(clippy::too_many_arguments)]
pub(super) fn head_pixel(
    w: &[[i8; CHANNELS]; HEAD_CHANNELS],
    bias: &[i32; HEAD_CHANNELS],
    mult: &[f32; HEAD_CHANNELS],
    c: &[u8],
    h: usize,
    y: usize,
    x: usize,
    feat: &mut [u8],
) {
    let o = ((y + 1) * (h + 2) + x + 1) * CHANNELS;
    let px = &c[o..o + CHANNELS];
    for co in 0..HEAD_CHANNELS {
        let mut acc = bias[co];
        for j in 0..CHANNELS {
            acc = acc.wrapping_add(i32::from(px[j]) * i32::from(w[co][j]));
        }
        feat[co * h * h + y * h + x] = requant(acc, mult[co]);
    }
}

/// The input byte of the normalised difference `v` at input scale `s`:
/// `round_half_even(clamp(v / s, -127, 127)) + 128`.
#[inline(always)]
pub(super) fn quantise_input(v: f32, s: f32) -> u8 {
    (rne_small((v / s).clamp(-127.0, 127.0)) as i32 + 128) as u8
}

/// Portable 3x3 convolution (padding 1) + requantisation. `inp` is padded channels-last
/// bytes with rows of `row_bytes`; output pixel `(y, x)` reads, for `ky` in 0..3, the `4 G`
/// bytes from `(stride y + ky) row_bytes + x step`. `out` is `[ho + 2][ho + 2][32]`.
pub(super) fn conv_portable<const G: usize>(
    inp: &[u8],
    row_bytes: usize,
    step: usize,
    stride: usize,
    q: &QConv,
    out: &mut [u8],
    ho: usize,
) {
    let out_wp = ho + 2;
    for y in 0..ho {
        for x in 0..ho {
            let mut acc = q.bias;
            for ky in 0..3 {
                let base = (stride * y + ky) * row_bytes + x * step;
                let row = &inp[base..base + 4 * G];
                let wk = &q.w[ky * G * CHANNELS * 4..(ky + 1) * G * CHANNELS * 4];
                for (a, wg) in row.chunks_exact(4).zip(wk.chunks_exact(CHANNELS * 4)) {
                    for (acc, w) in acc.iter_mut().zip(wg.chunks_exact(4)) {
                        let mut s = 0i32;
                        for t in 0..4 {
                            s += i32::from(a[t]) * i32::from(w[t]);
                        }
                        *acc = acc.wrapping_add(s);
                    }
                }
            }
            let o = ((y + 1) * out_wp + x + 1) * CHANNELS;
            for (d, (&a, &m)) in out[o..o + CHANNELS].iter_mut().zip(acc.iter().zip(&q.mult)) {
                *d = requant(a, m);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Calibration helpers (fp32 reference activations), for tests, benchmarks and tools.

/// fp32 activations of `model` on `input` (`[2, n, n]`) at the calibration points
/// [`CALIBRATION_POINTS`]: the input, conv1..conv6 after ReLU (channels-last, interior only)
/// and the fc output. A plain reference implementation (slow; not for real time).
pub fn reference_activations(model: &CnnModel, input: &[f32]) -> Result<Vec<Vec<f32>>> {
    let n = model.n;
    if input.len() != IN_CHANNELS * n * n {
        return Err(Error::shape("cnn input", IN_CHANNELS * n * n, input.len()));
    }
    let mut acts = vec![input.to_vec()];
    // Channels-last, no padding: [size][size][c].
    let mut x: Vec<f32> = (0..n * n)
        .flat_map(|p| [input[p], input[n * n + p]])
        .collect();
    let (mut size, mut cin) = (n, IN_CHANNELS);
    for l in 0..5 {
        let stride = if l == 2 { 2 } else { 1 };
        let so = if stride == 1 {
            size
        } else {
            feature_size(size)
        };
        let w = &model.conv_w[l];
        let mut y = vec![0f32; so * so * CHANNELS];
        for oy in 0..so {
            for ox in 0..so {
                let mut acc = [0f32; CHANNELS];
                acc.copy_from_slice(&model.conv_b[l]);
                for ky in 0..3 {
                    for kx in 0..3 {
                        let iy = (stride * oy + ky) as isize - 1;
                        let ix = (stride * ox + kx) as isize - 1;
                        if iy < 0 || ix < 0 || iy >= size as isize || ix >= size as isize {
                            continue;
                        }
                        let p = (iy as usize * size + ix as usize) * cin;
                        for i in 0..cin {
                            let v = x[p + i];
                            let wr = &w[((ky * 3 + kx) * cin + i) * CHANNELS..][..CHANNELS];
                            for o in 0..CHANNELS {
                                acc[o] += v * wr[o];
                            }
                        }
                    }
                }
                for o in 0..CHANNELS {
                    y[(oy * so + ox) * CHANNELS + o] = acc[o].max(0.0);
                }
            }
        }
        acts.push(y.clone());
        x = y;
        size = so;
        cin = CHANNELS;
    }
    let hh = size * size;
    let mut feat = vec![0f32; HEAD_CHANNELS * hh];
    for p in 0..hh {
        for co in 0..HEAD_CHANNELS {
            let mut s = model.head_b[co];
            for j in 0..CHANNELS {
                s += x[p * CHANNELS + j] * model.head_w[co][j];
            }
            feat[co * hh + p] = s.max(0.0);
        }
    }
    acts.push(feat.clone());
    let k = feat.len();
    let out = (0..model.num_modes)
        .map(|m| {
            model.fc_b[m]
                + model.fc_w[m * k..(m + 1) * k]
                    .iter()
                    .zip(&feat)
                    .map(|(a, b)| a * b)
                    .sum::<f32>()
        })
        .collect();
    acts.push(out);
    Ok(acts)
}

/// The `int8_calibration` JSON (as `export.py` writes it) measured with the fp32 reference on
/// `inputs` (each `[2, n, n]`), `percentile` in per cent (e.g. 99.99; exact order statistic
/// of |a| instead of the export's histogram).
pub fn calibration_json<'a>(
    model: &CnnModel,
    inputs: impl IntoIterator<Item = &'a [f32]>,
    percentile: f64,
) -> Result<String> {
    let mut all: Vec<Vec<f32>> = vec![Vec::new(); CALIBRATION_POINTS.len()];
    let mut count = 0usize;
    for x in inputs {
        for (k, a) in reference_activations(model, x)?.into_iter().enumerate() {
            all[k].extend(a.into_iter().map(f32::abs));
        }
        count += 1;
    }
    let q = (percentile / 100.0).clamp(0.0, 1.0);
    let points: Vec<Value> = CALIBRATION_POINTS
        .iter()
        .zip(all.iter_mut())
        .map(|(name, v)| {
            v.sort_by(f32::total_cmp);
            let absmax = v.last().copied().unwrap_or(0.0) as f64;
            let pv = if v.is_empty() {
                0.0
            } else {
                let i = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
                v[i] as f64
            };
            serde_json::json!({
                "name": name, "absmax": absmax, "percentile": pv,
                "scale": if pv > 0.0 { pv / 127.0 } else { 1.0 },
            })
        })
        .collect();
    Ok(serde_json::json!({
        "method": "symmetric per-tensor int8, zero point 0; scale = percentile / 127",
        "source": "nlwfs_core::cnn::calibration_json",
        "samples": count,
        "percentile_q": percentile,
        "points": points,
    })
    .to_string())
}

/// Deterministic test input `[2, n, n]` in [-1, 1]: a smooth random pattern plus noise,
/// roughly like normalised differences.
pub fn random_int8_test_input(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    let (fx, fy, ph, amp) = (rnd() * 0.4, rnd() * 0.4, rnd() * 3.0, 0.5 + 0.3 * rnd());
    (0..2 * n * n)
        .map(|i| {
            let (c, p) = (i / (n * n), i % (n * n));
            let (y, x) = ((p / n) as f32, (p % n) as f32);
            let v = amp * (fx * x + fy * y + ph + c as f32).sin() + 0.3 * rnd();
            v.clamp(-1.0, 1.0)
        })
        .collect()
}

/// Bytes of [`random_model_bytes`](super::random_model_bytes) with an `int8_calibration`
/// measured (percentile 99.99) on `samples` inputs from [`random_int8_test_input`] (seeds
/// `1000 ..`), for tests and benchmarks.
pub fn random_model_bytes_calibrated(
    n: usize,
    num_modes: usize,
    seed: u64,
    mode: super::CnnMode,
    config_hash: &str,
    samples: usize,
) -> Result<Vec<u8>> {
    let bytes = super::random_model_bytes(n, num_modes, seed, mode, config_hash, &[], &[])?;
    let model = CnnModel::from_bytes(&bytes, "random", None)?;
    let inputs: Vec<Vec<f32>> = (0..samples as u64)
        .map(|i| random_int8_test_input(n, 1000 + i))
        .collect();
    let calib = calibration_json(&model, inputs.iter().map(Vec::as_slice), 99.99)?;
    super::random_model_bytes(
        n,
        num_modes,
        seed,
        mode,
        config_hash,
        &[("int8_calibration", Some(&calib))],
        &[],
    )
}
