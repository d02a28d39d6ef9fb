"""The exported (BatchNorm-folded) CNN evaluated with plain numpy: an independent oracle for
``nlwfs.Reconstructor`` (formerly the reproduce pipeline's fallback, ``nlwfs.reproduce``; moved
here when the Rust reconstructor became always present, issue #24)."""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
from nlwfs.mvm import Mvm
from numpy.typing import NDArray

CNN, CNN_MVM = "CNN", "CNN+MVM"  # the display names of nlwfs.reproduce


def _read_safetensors(path: str | os.PathLike[str]) -> tuple[dict[str, NDArray[Any]], dict]:
    """Tensors and metadata of a safetensors file (little-endian F32/F64/I64 only)."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        data = f.read()
    meta = header.pop("__metadata__", {}) or {}
    dtypes = {"F32": "<f4", "F64": "<f8", "I64": "<i8", "I32": "<i4"}
    out = {}
    for name, h in header.items():
        a, b = h["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=dtypes[h["dtype"]]).reshape(h["shape"])
    return out, meta


class NumpyCNN:
    """The exported (BatchNorm-folded) CNN evaluated with numpy. Slow but exact (fp32 math in
    float32, float64 accumulation by BLAS); a Python callable for :func:`nlwfs.closed_loop`."""

    def __init__(self, model_path: str | os.PathLike[str], mvm: Any = None) -> None:
        t, meta = _read_safetensors(model_path)
        self._t = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in t.items()}
        self.meta = meta
        self.mode = meta.get("mode", "cnn")
        self.num_modes = int(self._t["fc.bias"].shape[0])
        self.config_hash = meta.get("config_hash")
        self.name = {"cnn": CNN, "cnn+mvm": CNN_MVM}.get(self.mode, self.mode)
        self.mvm = None
        if self.mode == "cnn+mvm":
            if mvm is None:
                raise ValueError("a cnn+mvm model needs its MVM (mvm=...)")
            self.mvm = mvm if isinstance(mvm, Mvm) else Mvm.load(mvm)
        arch = json.loads(meta["architecture"]) if "architecture" in meta else None
        self._strides = {"conv1": 1, "conv2": 1, "conv3": 2, "conv4": 1, "conv5": 1, "conv6": 1}
        if isinstance(arch, dict):
            for layer in arch.get("layers", []):
                if isinstance(layer, dict) and layer.get("name") in self._strides:
                    s = layer.get("stride", 1)
                    self._strides[layer["name"]] = int(s[0] if isinstance(s, list) else s)

    @staticmethod
    def _conv(
        x: NDArray[np.float32], w: NDArray[np.float32], b: NDArray[np.float32], stride: int
    ) -> NDArray[np.float32]:
        """``relu(conv2d(x, w, stride, zero padding k // 2) + b)``, ``x`` ``(B, C, H, W)``, as
        one matrix product per kernel tap (channels-last inside)."""
        k = w.shape[-1]
        pad = k // 2
        bsz, _c, h, wd = x.shape
        ho, wo = (h + 2 * pad - k) // stride + 1, (wd + 2 * pad - k) // stride + 1
        xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad))).transpose(0, 2, 3, 1)
        y = np.zeros((bsz, ho, wo, w.shape[0]), np.float32)
        for i in range(k):
            for j in range(k):
                tap = xp[:, i : i + stride * ho : stride, j : j + stride * wo : stride, :]
                y += tap @ w[:, :, i, j].T
        y += b
        np.maximum(y, 0.0, out=y)
        return y.transpose(0, 3, 1, 2)

    def _cnn(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        t = self._t
        for i in range(1, 7):
            n = f"conv{i}"
            x = self._conv(x, t[f"{n}.weight"], t[f"{n}.bias"], self._strides[n])
        flat = x.reshape(x.shape[0], -1)
        return (flat @ t["fc.weight"].T + t["fc.bias"]).astype(np.float32)

    def reconstruct_batch(self, frames: Any) -> NDArray[np.float32]:
        x = np.ascontiguousarray(frames, dtype=np.float32)
        out = self._cnn(x)
        if self.mvm is not None:
            out = out + self.mvm.reconstruct_batch(x)
        return out

    def reconstruct(self, frame: Any) -> NDArray[np.float32]:
        return self.reconstruct_batch(np.asarray(frame, dtype=np.float32)[None])[0]

    def __call__(self, frame: NDArray[np.float32]) -> NDArray[np.float32]:
        return self.reconstruct(frame)
