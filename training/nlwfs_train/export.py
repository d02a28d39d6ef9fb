"""Export of a trained model: BatchNorm-folded safetensors (+ int8 calibration) and ONNX.

Safetensors file (``NAME.safetensors``), float32 little-endian tensors:

====================  ==================  =================================================
name                  shape               meaning
====================  ==================  =================================================
``conv1.weight``      [32, 2, 3, 3]       [out, in, kh, kw]; BatchNorm folded in
``conv1.bias``        [32]
``conv2..5.weight``   [32, 32, 3, 3]      conv3 has stride 2; all 3x3 use zero padding 1
``conv2..5.bias``     [32]
``conv6.weight``      [4, 32, 1, 1]       1x1, no padding
``conv6.bias``        [4]
``fc.weight``         [M, 4*h*h]          h = (n + 1) // 2; columns in (C, H, W) order:
                                          column c*h*h + y*h + x
``fc.bias``           [M]
====================  ==================  =================================================

Every convolution is followed by ReLU; fc is linear. Output: the coefficients ``c_hat`` (mode
``cnn``) or the nonlinear correction, ``c_hat = R s + CNN(s)`` (mode ``cnn+mvm``).

Metadata (all values str; JSON where structured):

- ``format``: ``nlwfs-cnn/1``; ``architecture``: JSON (``model.architecture``: layers, kernels,
  strides, paddings [top, bottom, left, right], output shapes, flatten order, weight layouts);
- ``mode``; ``input_shape`` (JSON ``[2, n, n]``); ``num_modes``; ``num_measurements``;
- ``config_hash`` (equal to the dataset's and, for cnn+mvm, the MVM's; checked); ``config``
  (the nlwfs.Config JSON); ``eps`` (loss epsilon);
- ``training``: JSON summary (epochs, best epoch, best validation J, time, optimiser, seed ...);
- ``mvm``: JSON identity of the MVM (``source``, ``file_sha256``, ``matrix_sha256`` = SHA-256 of
  the C-order float32 matrix bytes, ``shape``, ``config_hash``), ``"null"`` for mode cnn;
- ``int8_calibration``: JSON, per-tensor activation ranges measured on validation data with the
  folded fp32 network: ``points`` in forward order, ``input`` (the normalised differences),
  ``conv1`` .. ``conv6`` (after each ReLU, i.e. the inputs of the next layer) and ``fc`` (the
  output), each with ``absmax`` and ``percentile`` (the ``percentile_q`` quantile of
  |activation|) and ``scale`` = percentile / 127 (the suggested symmetric int8 scale; values
  beyond the percentile saturate). Weights are not quantised here; derive their scales from
  the tensors (per output channel recommended).
"""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from nlwfs._io import replace_synced

from .data import TrainingData
from .model import FoldedCNN, ReconstructorCNN, architecture, fold_batchnorm
from .mvm import check_config_hash

__all__ = [
    "EXPORT_FORMAT",
    "calibrate_int8",
    "export_checkpoint",
    "export_model",
    "export_onnx",
    "load_exported",
]

EXPORT_FORMAT = "nlwfs-cnn/1"
CALIBRATION_POINTS = ("input", "conv1", "conv2", "conv3", "conv4", "conv5", "conv6", "fc")


def _noop(msg: str) -> None:
    pass


def _replace_atomic(tmp: Path, path: Path) -> None:
    """fsync ``tmp``, give it the usual file mode (safetensors creates 0600), rename it."""
    umask = os.umask(0o022)
    os.umask(umask)
    replace_synced(tmp, path, mode=0o666 & ~umask)


def calibration_indices(val_indices: np.ndarray, samples: int) -> np.ndarray:
    """An evenly spaced, sorted subset of at most ``samples`` validation indices."""
    k = min(int(samples), val_indices.size)
    pick = np.unique(np.linspace(0, val_indices.size - 1, k).round().astype(np.int64))
    return val_indices[pick]


def calibrate_int8(
    net: FoldedCNN,
    data: TrainingData,
    samples: int = 2048,
    percentile: float = 99.99,
    batch_size: int = 256,
    bins: int = 8192,
) -> dict[str, Any]:
    """Per-tensor activation ranges (see the module docstring) from validation samples; two
    passes: max |a|, then a histogram of |a| on [0, max] for the percentile."""
    idx = calibration_indices(data.val_indices, samples)
    absmax = np.zeros(len(CALIBRATION_POINTS))
    hist = np.zeros((len(CALIBRATION_POINTS), bins))
    with torch.inference_mode():
        for pass_ in (0, 1):
            for b in data.eval_batches(idx, batch_size):
                acts = net.activations(torch.from_numpy(b.x))
                for k, (_, a) in enumerate(acts):
                    a = a.abs()
                    if pass_ == 0:
                        absmax[k] = max(absmax[k], float(a.max()))
                    elif absmax[k] > 0:
                        hist[k] += torch.histc(a, bins=bins, min=0.0, max=absmax[k]).numpy()
    q = float(percentile) / 100.0
    points = []
    for k, name in enumerate(CALIBRATION_POINTS):
        total = hist[k].sum()
        if total > 0 and absmax[k] > 0:
            cdf = np.cumsum(hist[k]) / total
            j = int(np.searchsorted(cdf, q))
            value = min(absmax[k], (j + 1) * absmax[k] / bins)
        else:
            value = float(absmax[k])
        points.append(
            {
                "name": name,
                "absmax": float(absmax[k]),
                "percentile": float(value),
                "scale": float(value) / 127.0 if value > 0 else 1.0,
            }
        )
    return {
        "method": "symmetric per-tensor int8, zero point 0; scale = percentile / 127",
        "source": "validation split",
        "samples": int(idx.size),
        "percentile_q": float(percentile),
        "histogram_bins": bins,
        "points": points,
    }


def _str_metadata(meta: dict[str, Any]) -> dict[str, str]:
    out = {}
    for k, v in meta.items():
        out[k] = v if isinstance(v, str) else json.dumps(v, sort_keys=True)
    return out


def export_model(
    model: ReconstructorCNN,
    data: TrainingData,
    path: str | os.PathLike,
    *,
    onnx_path: str | os.PathLike | None = None,
    eps: float,
    summary: dict[str, Any] | None = None,
    config_hash: str | None = None,
    calibration_samples: int = 2048,
    calibration_percentile: float = 99.99,
    log: Callable[[str], None] = _noop,
) -> dict[str, Any]:
    """Fold, calibrate and write ``path`` (safetensors) and optionally ``onnx_path``.

    ``config_hash`` (default: the data's) must equal the dataset's and, when ``data.mvm`` is
    set, the MVM's, else ValueError. Returns ``{"metadata": ..., "max_fold_error": ...}``."""
    mode = data.mode
    h = data.config_hash if config_hash is None else str(config_hash)
    if h != data.config_hash:
        raise ValueError(f"config hash mismatch: model {h}, dataset {data.config_hash}")
    check_config_hash(h, data.mvm, what="model")
    if mode == "cnn+mvm" and data.mvm is None:
        raise ValueError("mode cnn+mvm needs the MVM it was trained with")
    if (model.n, model.num_modes) != (data.n, data.num_modes):
        raise ValueError(
            f"model is for {model.n} px / {model.num_modes} modes, the data "
            f"{data.n} px / {data.num_modes} modes"
        )

    model.eval()
    tensors = fold_batchnorm(model)
    folded = FoldedCNN(tensors)
    # The folded network must reproduce the eval-mode network.
    gen = torch.Generator().manual_seed(1234)
    x = torch.randn(8, 2, data.n, data.n, generator=gen) * 0.5
    with torch.inference_mode():
        ref, got = model(x), folded(x)
    err = float((ref - got).abs().max() / max(1.0, float(ref.abs().max())))
    if not err < 1e-4:
        raise RuntimeError(f"BatchNorm folding check failed: relative error {err:.3g}")
    log(f"folded BatchNorm: max relative deviation {err:.2e} on random inputs")

    t0 = time.perf_counter()
    calib = calibrate_int8(folded, data, calibration_samples, calibration_percentile)
    log(
        f"int8 calibration on {calib['samples']} validation samples in "
        f"{time.perf_counter() - t0:.1f} s"
    )
    from nlwfs import Simulator

    meta = {
        "format": EXPORT_FORMAT,
        "architecture": architecture(data.n, data.num_modes, model.head_batchnorm),
        "mode": mode,
        "input_shape": [2, data.n, data.n],
        "num_modes": str(data.num_modes),
        "num_measurements": str(Simulator(data.config).num_measurements),
        "config_hash": h,
        "config": data.config.to_json(),
        "eps": repr(float(eps)),
        "training": summary or {},
        "mvm": data.mvm.identity() if (data.mvm is not None and mode == "cnn+mvm") else None,
        "int8_calibration": calib,
        "output": "c_hat" if mode == "cnn" else "c_hat - R s (add the MVM term R s)",
        "dataset": data.identity(),
    }
    str_meta = _str_metadata(meta)

    from safetensors.numpy import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        save_file(tensors, str(tmp), metadata=str_meta)
        _replace_atomic(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    log(f"wrote {path}")
    result: dict[str, Any] = {"metadata": str_meta, "max_fold_error": err, "path": str(path)}
    if onnx_path is not None:
        try:
            result["onnx"] = export_onnx(tensors, data.n, onnx_path, str_meta, log=log)
        except Exception as e:  # the safetensors file is the primary artefact; keep it
            log(f"WARNING: ONNX export to {onnx_path} failed ({type(e).__name__}: {e})")
            result["onnx"] = {"path": str(onnx_path), "error": f"{type(e).__name__}: {e}"}
    return result


def export_onnx(
    tensors: dict[str, np.ndarray],
    n: int,
    path: str | os.PathLike,
    metadata: dict[str, str] | None = None,
    opset: int = 17,
    log: Callable[[str], None] = _noop,
) -> dict[str, Any]:
    """``torch.onnx.export`` of the folded fp32 network (input ``measurements`` [batch, 2, n, n],
    output ``coefficients`` [batch, M], dynamic batch), the metadata copied into the model's
    ``metadata_props``; checked against onnxruntime when it is installed. Returns a report."""
    import onnx

    net = FoldedCNN(tensors)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    x = torch.zeros(1, 2, n, n)
    report: dict[str, Any] = {"path": str(path), "opset": opset}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                net,
                (x,),
                str(tmp),
                dynamo=False,
                opset_version=opset,
                input_names=["measurements"],
                output_names=["coefficients"],
                dynamic_axes={"measurements": {0: "batch"}, "coefficients": {0: "batch"}},
            )
        m = onnx.load(str(tmp))
        for k, v in (metadata or {}).items():
            p = m.metadata_props.add()
            p.key, p.value = k, v
        onnx.checker.check_model(m)
        onnx.save(m, str(tmp))
        _replace_atomic(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    try:
        import onnxruntime as ort
    except ImportError:
        log(f"wrote {path} (onnxruntime not installed: not checked)")
        return report
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    xr = torch.randn(4, 2, n, n, generator=torch.Generator().manual_seed(7)) * 0.5
    with torch.inference_mode():
        ref = net(xr).numpy()
    got = sess.run(None, {"measurements": xr.numpy()})[0]
    report["onnxruntime_max_abs_error"] = float(np.abs(got - ref).max())
    log(f"wrote {path} (onnxruntime agrees to {report['onnxruntime_max_abs_error']:.1e})")
    return report


def load_exported(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Tensors and metadata (JSON fields decoded) of an exported model."""
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        meta = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("format") != EXPORT_FORMAT:
        raise ValueError(f"{path} is not an {EXPORT_FORMAT} file")
    decoded: dict[str, Any] = {}
    for k, v in meta.items():
        try:
            decoded[k] = json.loads(v)
        except json.JSONDecodeError:
            decoded[k] = v
    decoded["config"] = meta["config"]
    decoded["config_hash"] = meta["config_hash"]
    decoded["mode"] = meta["mode"]
    return tensors, decoded


def export_checkpoint(
    checkpoint: str | os.PathLike,
    data: TrainingData,
    path: str | os.PathLike,
    onnx_path: str | os.PathLike | None = None,
    calibration_samples: int = 2048,
    calibration_percentile: float = 99.99,
    log: Callable[[str], None] = _noop,
) -> dict[str, Any]:
    """Export the best model of a checkpoint (e.g. of a run stopped early)."""
    from .train import load_checkpoint

    ck = load_checkpoint(checkpoint)
    cfg = ck["train_config"]
    if cfg["mode"] != data.mode:
        raise ValueError(f"checkpoint is for mode {cfg['mode']}, the data for {data.mode}")
    if ck["data"]["config_hash"] != data.config_hash:
        raise ValueError(
            f"config hash mismatch: checkpoint {ck['data']['config_hash']}, "
            f"dataset {data.config_hash}"
        )
    ck_mvm = (ck.get("mvm") or {}).get("matrix_sha256")
    data_mvm = data.mvm.identity()["matrix_sha256"] if data.mvm is not None else None
    if data.mode == "cnn+mvm" and ck_mvm != data_mvm:
        raise ValueError(f"MVM mismatch: checkpoint trained with {ck_mvm}, given {data_mvm}")
    if ck["best_model"] is None:
        raise ValueError(f"{checkpoint} has no best model yet")
    model = ReconstructorCNN(data.n, data.num_modes, cfg["head_batchnorm"], seed=0)
    model.load_state_dict(ck["best_model"])
    h = ck["history"]
    summary = {
        "epochs": ck["epoch"],
        "best_epoch": ck["best_epoch"],
        "best_val_loss": ck["best_val_loss"],
        "zero_cnn_val_loss": ck["baseline"].get("zero_val_loss"),
        "train_time_s": round(float(ck["elapsed_s"]), 3),
        "batch_size": cfg["batch_size"],
        "seed": cfg["seed"],
        "precision": h[-1].get("precision", "bf16" if cfg.get("bf16") else "fp32") if h else None,
        "device": h[-1].get("device", "cpu") if h else None,
        "val_loss": [round(x["val_loss"], 6) for x in h],
        "exported_from_checkpoint": True,
    }
    return export_model(
        model,
        data,
        path,
        onnx_path=onnx_path,
        eps=cfg["eps"],
        summary=summary,
        config_hash=ck["data"]["config_hash"],
        calibration_samples=calibration_samples,
        calibration_percentile=calibration_percentile,
        log=log,
    )
